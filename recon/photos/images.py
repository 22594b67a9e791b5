"""The scene's photo files: which they are, and their pixels decoded upright.

Decoding is Pillow's (with pillow-heif for HEIC/HEIF when installed): it says when a file is
truncated (a byte test would refuse a phone's Motion Photo, a JPEG with a video after its end
marker), and :func:`read_photo` applies the EXIF orientation, so a phone photo stored sideways
is seen as it was taken, by every stage and by ``recon label`` alike.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

from ..errors import ReconError

HEIF_EXTENSIONS = (".heic", ".heif")
IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp") + HEIF_EXTENSIONS
#: EXIF's orientation tag
ORIENTATION = 0x0112


@dataclass(frozen=True)
class Listing:
    """The photos of an image folder: ``names`` (``before/NAME``..., ``after/NAME``... for a
    moving scene) and the subfolders left out (``ignored``, each ``NAME/``)."""

    names: list
    ignored: list


def list_photos(image_dir: str) -> Listing:
    """The photo files of ``image_dir`` by name; refuses a missing folder, a moving scene whose
    before/ and after/ differ, and fewer than two photos. Subfolders other than a moving
    scene's before/ and after/ are listed as ``ignored``; hidden ones (``.name``) are not
    mentioned."""
    from .moving import AFTER, BEFORE

    if not os.path.isdir(image_dir):
        raise ReconError("missing_images", f"{image_dir} is not a folder of photos.")
    names, ignored = _photos_in(image_dir)
    b, a = os.path.join(image_dir, BEFORE), os.path.join(image_dir, AFTER)
    if not names and os.path.isdir(b) and os.path.isdir(a):
        (cams, ign_b), (after, ign_a) = _photos_in(b), _photos_in(a)
        if cams != after:
            raise ReconError(
                "bad_layout",
                f"{b} and {a} must hold the same file names, one per fixed camera; they differ in "
                f"{sorted(set(cams) ^ set(after))[:5]}.",
            )
        if len(cams) < 2:
            raise ReconError("too_few_images", f"{b} holds {len(cams)} photo(s); the moving scenario needs 2 cameras or more.")
        ignored = [i for i in ignored if i not in (BEFORE + "/", AFTER + "/")]
        ignored += [f"{BEFORE}/{i}" for i in ign_b] + [f"{AFTER}/{i}" for i in ign_a]
        names = [f"{BEFORE}/{c}" for c in cams] + [f"{AFTER}/{c}" for c in cams]
    if len(names) < 2:
        raise ReconError("too_few_images", f"{image_dir} holds {len(names)} image(s); recon needs at least 2.")
    return Listing(names, ignored)


def _photos_in(folder: str) -> tuple[list, list]:
    """(photo file names, non-hidden subfolder names with a trailing /) directly in ``folder``."""
    photos, folders = [], []
    for entry in sorted(os.scandir(folder), key=lambda e: e.name):
        if entry.is_dir():
            if not entry.name.startswith("."):
                folders.append(entry.name + "/")
        elif entry.name.lower().endswith(IMAGE_EXTENSIONS) and not entry.name.startswith("."):
            photos.append(entry.name)
    return photos, folders


def is_before_after(names: list[str]) -> bool:
    """True for the photos of a before/after scene (:func:`list_photos`)."""
    from .moving import BEFORE

    return bool(names) and names[0].startswith(BEFORE + "/")


@dataclass(frozen=True)
class PhotoFile:
    """What decoding a photo file told: ``size`` (width, height) upright; EXIF ``orientation``
    (1 upright, 6 and 8 a phone held sideways, ...); Pillow's ``format`` and ``mode``; ``plain``
    True when COLMAP and a browser read the file as it is (an upright 8-bit JPEG or PNG)."""

    size: tuple
    orientation: int
    format: str
    mode: str

    @property
    def plain(self) -> bool:
        return self.orientation == 1 and self.format in ("JPEG", "PNG") and self.mode in ("RGB", "L")


def _heif_support() -> bool:
    """Register pillow-heif's HEIC/HEIF opener with Pillow; False when it is not installed."""
    try:
        import pillow_heif
    except ImportError:
        return False
    pillow_heif.register_heif_opener()
    return True


def _open(path: str, name: str):
    """Pillow's image of ``path`` (lazy), or the ReconError saying why it cannot be one."""
    from PIL import Image, UnidentifiedImageError

    if name.lower().endswith(HEIF_EXTENSIONS) and not _heif_support():
        raise ReconError("unsupported_image", f"{name} is HEIC/HEIF, which this installation cannot read (pillow-heif "
                                              "is missing): install pillow-heif, or convert the photo to JPEG, for "
                                              "example with `heif-convert -q 95 IN.heic OUT.jpg`.")
    _heif_support()  # a HEIF photo under another extension
    try:
        return Image.open(path)
    except UnidentifiedImageError:
        raise ReconError("bad_image", f"{name} cannot be read as an image (corrupt or not an image file): replace "
                                      "or remove it.") from None
    except OSError as e:
        raise ReconError("bad_image", f"{name} cannot be read ({e}): replace or remove it.") from None


def _decoded(im, name: str):
    """Decode ``im`` fully (Pillow decodes lazily); a truncated or corrupt file is refused with
    what the decoder said."""
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            im.load()
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombWarning, Image.DecompressionBombError) as e:
        what = "is truncated" if "truncated" in str(e) else f"does not decode ({e})"
        raise ReconError("bad_image", f"{name} {what}: copy it again from the camera, or remove it.") from None
    return im


def inspect_photo(path: str, name: str) -> PhotoFile:
    """Decode the photo at ``path`` (JPEGs at 1/8 scale: the decoder still reads every byte, so
    truncation shows) and say what it is; raises ReconError (``bad_image``,
    ``unsupported_image``) with what to do."""
    with _open(path, name) as im:
        size, fmt, mode = im.size, im.format or "?", im.mode
        orientation = _orientation(im)
        if fmt == "JPEG":
            im.draft(im.mode, (max(1, size[0] // 8), max(1, size[1] // 8)))
        _decoded(im, name)
    if orientation in (5, 6, 7, 8):  # a quarter turn: width and height swap
        size = (size[1], size[0])
    return PhotoFile((int(size[0]), int(size[1])), orientation, fmt, mode)


def _orientation(im) -> int:
    try:
        value = int(im.getexif().get(ORIENTATION, 1))
    except (TypeError, ValueError, SyntaxError, OSError):  # an unreadable EXIF block: taken as upright
        return 1
    return value if 1 <= value <= 8 else 1


def read_photo(path: str, name: str | None = None) -> np.ndarray:
    """The photo's pixels upright (EXIF orientation applied): BGR (H, W, 3) uint8, OpenCV's
    layout. 16-bit photos are scaled to 8 bits."""
    from PIL import ImageOps

    with _open(path, name or os.path.basename(path)) as im:
        _decoded(im, name or os.path.basename(path))
        im = ImageOps.exif_transpose(im)
        rgb = _rgb8(im)
    return np.ascontiguousarray(rgb[:, :, ::-1])


def _rgb8(im) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a Pillow image of any mode (16-bit grey scaled by 1/256)."""
    if im.mode in ("I;16", "I;16B", "I;16L", "I"):
        grey = (np.asarray(im, np.uint32) >> 8).clip(0, 255).astype(np.uint8)
        return np.repeat(grey[:, :, None], 3, axis=2)
    return np.asarray(im.convert("RGB"))


def encode_png(bgr: np.ndarray, exif: bytes | None = None) -> bytes:
    """A BGR (H, W, 3) uint8 image as PNG bytes (fast, lossless compression), with ``exif``
    (without an orientation: the pixels are upright) when given."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    kwargs = {"exif": exif} if exif else {}
    Image.fromarray(np.ascontiguousarray(bgr[:, :, ::-1])).save(buf, format="PNG", compress_level=1, **kwargs)
    return buf.getvalue()


def upright_exif(path: str) -> bytes | None:
    """The photo's EXIF block with its orientation set to upright (the camera's focal length
    and model stay, for COLMAP's focal prior), or None."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            exif = im.getexif()
            if not exif:
                return None
            exif[ORIENTATION] = 1
            return exif.tobytes()
    except Exception:  # noqa: BLE001  EXIF is a convenience: without it COLMAP assumes 1.2 max(w, h)
        return None


class LazyImages:
    """The photos ``names`` of ``folder`` as a sequence of BGR (H, W, 3) uint8 arrays, each
    decoded when it is indexed or iterated to, none kept: a run over 50 photos of 24 MP holds
    one at a time, not 3.6 GB. ``folder`` holds upright photos (the workspace's, see
    :mod:`recon.photos.photoset`), read with OpenCV; ``as_taken`` reads photos as the user has
    them (EXIF orientation, HEIC) with :func:`read_photo`."""

    def __init__(self, folder: str, names: list, *, as_taken: bool = False):
        self.folder, self.names, self.as_taken = folder, list(names), as_taken

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, k: int) -> np.ndarray:
        import cv2

        path = os.path.join(self.folder, self.names[k])
        if self.as_taken:
            return read_photo(path, self.names[k])
        img = cv2.imread(path, cv2.IMREAD_COLOR)
        if img is None:
            raise ReconError("bad_image", f"{path} cannot be read any more: run again to rebuild the workspace.")
        return img

    def __iter__(self):
        return (self[k] for k in range(len(self)))
