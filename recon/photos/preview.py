"""Down-scaled JPEG copies of a photo, for a page that shows many (``recon label``'s thumbnails
and the preview it draws until the user zooms in past it)."""

from __future__ import annotations

from ..errors import ReconError


def jpeg_preview(path: str, size: tuple[int, int], max_side: int, quality: int = 85) -> bytes:
    """The photo at ``path``, of ``size`` (width, height), scaled by one factor to fit
    ``max_side`` × ``max_side`` (never enlarged), as JPEG bytes.

    ``size`` is the upright size, and the copy shows the upright pixels the pipeline's features
    see (:func:`recon.photos.images.read_photo`: EXIF orientation applied, HEIC and TIFF read).
    An upright JPEG is decoded at 1/2, 1/4 or 1/8 of its size where that still leaves
    ``max_side`` pixels (libjpeg scales while decoding, several times faster than decoding all),
    then area-averaged to the final size (width and height rounded).
    """
    import os

    import cv2

    from .images import inspect_photo, read_photo

    w, h = size
    f = min(1.0, max_side / max(w, h))
    if inspect_photo(path, os.path.basename(path)).plain:
        reduce = next((r for r in (8, 4, 2) if max(w, h) / r >= max_side), 1)
        flag = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
                8: cv2.IMREAD_REDUCED_COLOR_8}[reduce]
        img = cv2.imread(path, flag)
        if img is None:
            raise ReconError("bad_image", f"{path} cannot be read as an image (corrupt or not an image file).")
    else:  # turned, HEIC, TIFF, 16-bit: Pillow's decoder, upright
        img = read_photo(path)
    target = (max(1, round(w * f)), max(1, round(h * f)))
    if (img.shape[1], img.shape[0]) != target:
        img = cv2.resize(img, target, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ReconError("bad_image", f"{path}: its preview could not be encoded as JPEG.")
    return buf.tobytes()
