"""The scene's photos: which files they are, decoded once per run, checked to be one camera's."""

from __future__ import annotations

import os

from ..errors import ReconError

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")

#: the photos last decoded, {folder: (their (path, mtime, size) stamp, BGR images, size)}: the
#: stages of one run read them once
_DECODED: dict = {}


def list_images(image_dir: str, *, read: bool = True):
    """Sorted image names, the images (BGR, or None when ``read`` is False) and their common size.

    A folder with ``before/`` and ``after/`` (the ``moving`` scenario) gives
    ``before/NAME`` for every camera, then ``after/NAME`` (the same names in both). The photos
    are decoded once while their files are unchanged (the stages of one run share them), so
    the arrays are read-only.
    """
    if not os.path.isdir(image_dir):
        raise ReconError("missing_images", f"{image_dir} is not a folder of photos.")
    names = _photo_names(image_dir)
    paths = [os.path.join(image_dir, n) for n in names]
    stamp = [(p, st.st_mtime_ns, st.st_size) for p, st in ((p, os.stat(p)) for p in paths)]
    cached = _DECODED.get(os.path.abspath(image_dir))
    if cached is None or cached[0] != stamp:
        decoded, size = _decode(names, paths)
        _DECODED.clear()  # one scene's photos at a time
        _DECODED[os.path.abspath(image_dir)] = (stamp, decoded, size)
    _, decoded, size = _DECODED[os.path.abspath(image_dir)]
    return names, (list(decoded) if read else [None] * len(names)), size


def _photos_in(folder: str) -> list[str]:
    return sorted(n for n in os.listdir(folder) if n.lower().endswith(IMAGE_EXTENSIONS))


def _photo_names(image_dir: str) -> list[str]:
    """The photos' names in ``image_dir`` (``before/NAME``..., ``after/NAME``... for a moving
    scene); refuses a folder with fewer than two, or before/ and after/ that differ."""
    from .moving import AFTER, BEFORE, photo_names

    names = _photos_in(image_dir)
    b, a = os.path.join(image_dir, BEFORE), os.path.join(image_dir, AFTER)
    if not names and os.path.isdir(b) and os.path.isdir(a):
        cams, after = _photos_in(b), _photos_in(a)
        if cams != after:
            raise ReconError(
                "bad_layout",
                f"{b} and {a} must hold the same file names, one per fixed camera; they differ in "
                f"{sorted(set(cams) ^ set(after))[:5]}.",
            )
        if len(cams) < 2:
            raise ReconError("too_few_images", f"{b} holds {len(cams)} photo(s); the moving scenario needs 2 cameras or more.")
        names = photo_names(cams)
    if len(names) < 2:
        raise ReconError("too_few_images", f"{image_dir} holds {len(names)} image(s); recon needs at least 2.")
    return names


def _decode(names: list[str], paths: list[str]):
    """The photos at ``paths`` decoded (BGR (H, W, 3) uint8, read-only) and their common size
    (width, height); refuses an unreadable or truncated file and mixed sizes."""
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    with ThreadPoolExecutor() as pool:  # OpenCV decodes without the GIL
        decoded = list(pool.map(lambda p: cv2.imread(p, cv2.IMREAD_COLOR), paths))
    size = None
    for n, path, img in zip(names, paths, decoded, strict=True):
        if img is None:
            raise ReconError("bad_image", f"{n} cannot be read as an image (corrupt or not an image file).")
        if _truncated_jpeg(path):  # OpenCV decodes what there is and fills the rest with grey
            raise ReconError("bad_image", f"{n} is a truncated JPEG (no end-of-image marker): copy it again "
                                          "from the camera.")
        s = (img.shape[1], img.shape[0])
        if size is not None and s != size:
            raise ReconError(
                "mixed_image_sizes",
                f"{n} is {s[0]}×{s[1]} but {names[0]} is {size[0]}×{size[1]}: one fixed-zoom camera, one size.",
            )
        size = s
        img.setflags(write=False)  # shared by the stages of this process
    return decoded, size


def _truncated_jpeg(path: str, tail: int = 4096) -> bool:
    """True for a JPEG file whose last ``tail`` bytes hold no end-of-image marker (FF D9)."""
    if not path.lower().endswith((".jpg", ".jpeg")):
        return False
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - tail))
        return b"\xff\xd9" not in f.read()


def is_before_after(names: list[str]) -> bool:
    """True for the photos of a before/after scene (:func:`list_images`)."""
    from .moving import BEFORE

    return bool(names) and names[0].startswith(BEFORE + "/")
