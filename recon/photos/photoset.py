"""The photos a run uses: the image folder's photos checked (every problem at once), the same
file twice kept once, near-identical shots found from their matches, and the photos written
upright into the workspace, where every stage reads them (the ``photos`` stage).

Why a copy in the workspace: COLMAP reads a photo's stored pixels and ignores its EXIF
orientation, a browser and OpenCV apply it, and neither COLMAP nor a browser reads HEIC. A
phone photo held upright is stored sideways with orientation 6 or 8, so its features, its
labels and its exported colours were of three different pictures. ``.work/photos/`` holds each
photo as COLMAP, OpenCV and ``recon label`` all see it: an upright 8-bit JPEG or PNG as it is
(a hard link where the file system allows), anything else (a turned, HEIC, TIFF, 16-bit or
CMYK photo) as a PNG of its upright pixels under the same name (COLMAP and OpenCV read a file
by its content; the name stays what labels.json calls it), with its EXIF but an upright
orientation (COLMAP's focal prior reads the camera's focal length there).
"""

from __future__ import annotations

import json
import os
import shutil
from collections import Counter
from dataclasses import dataclass, field

import numpy as np

from ..errors import ReconError
from .images import LazyImages, encode_png, inspect_photo, is_before_after, list_photos, read_photo, upright_exif

#: the version of what the photos stage writes: a change redoes it (and what follows) everywhere
NORMALISED_VERSION = 1
#: near-identical shots: two photos whose verified matches moved under this fraction of the
#: image diagonal (median), with at least NEAR_DUPLICATE_MIN_MATCHES of them. The closest
#: distinct views of the rendered scenes and of Herz-Jesu move theirs by 3.0-3.2 % of the
#: diagonal (six times this); a second shot from the same place, by a few pixels.
NEAR_DUPLICATE_SHIFT = 0.005
NEAR_DUPLICATE_MIN_MATCHES = 50


@dataclass(frozen=True)
class PhotoSet:
    """The photos of ``image_dir`` a run uses. ``names`` kept photos in listing order;
    ``size`` (width, height) upright, shared by the kept photos (None if none decodes);
    ``files`` {name: :class:`~recon.photos.images.PhotoFile`} of the kept photos that decode;
    ``digests`` {name: SHA-256} of every photo listed; ``duplicates`` {dropped name: the kept
    photo with the same bytes}; ``ignored`` subfolders left out; ``problems`` ReconErrors
    (photos that do not decode, of another size, too few left)."""

    image_dir: str
    names: list
    size: tuple | None
    files: dict
    digests: dict
    duplicates: dict = field(default_factory=dict)
    ignored: list = field(default_factory=list)
    problems: list = field(default_factory=list)

    def warnings(self) -> list[str]:
        """What the user should know about the photos left out."""
        return left_out_warnings(self.ignored, self.duplicates)

    def inputs(self) -> dict:
        """What the photos stage makes ``.work/photos/`` from: the kept photos' names and
        contents."""
        return {"photos": [[n, self.digests[n]] for n in self.names], "version": NORMALISED_VERSION}


def left_out_warnings(ignored: list, duplicates: dict, near_duplicates: dict | None = None) -> list[str]:
    """One sentence per subfolder ``ignored``, photo left out as the same file as another
    (``duplicates`` {left out: kept}) or as a near-identical shot (``near_duplicates``)."""
    out = [f"images/{d} is ignored: recon reads the photos directly in images/ (or images/before/ and "
           f"images/after/ for a moving scene), not in subfolders." for d in ignored]
    out += [f"{n} is the same file as {k}: left out." for n, k in duplicates.items()]
    out += [f"{n} is a near-identical shot of {k} (their matches barely move): left out."
            for n, k in (near_duplicates or {}).items()]
    return out


#: {(path, inode, size, mtime, ctime): SHA-256} and {SHA-256: PhotoFile} of this process: the
#: stages of one run (and recon label) hash and decode each photo once. The change time cannot
#: be set back by a copy, so a replaced file always misses.
_digest_cache: dict = {}
_inspected: dict = {}


def _digest(path: str) -> str:
    from .workspace import file_digest

    st = os.stat(path)
    key = (os.path.abspath(path), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
    if key not in _digest_cache:
        _digest_cache[key] = file_digest(path)
    return _digest_cache[key]


def photo_set(image_dir: str, prefer=()) -> PhotoSet:
    """The checked photos of ``image_dir``. Of photos with the same bytes the first named in
    ``prefer`` (the photos labels.json names), else the first listed, is kept. Raises only
    when there is no set at all (no folder, fewer than two photos, before/ and after/
    differing); every other problem is in ``problems``."""
    listing = list_photos(image_dir)
    digests = {n: _digest(os.path.join(image_dir, n)) for n in listing.names}
    duplicates = _same_files(listing.names, digests, set(prefer))
    names = [n for n in listing.names if n not in duplicates]
    files, problems = {}, []
    for n in names:
        if digests[n] not in _inspected:
            try:
                _inspected[digests[n]] = inspect_photo(os.path.join(image_dir, n), n)
            except ReconError as e:
                problems.append(e)
                continue
        files[n] = _inspected[digests[n]]
    size = _common_size(names, files, problems)
    cams = len(names) // 2 if is_before_after(names) else len(names)
    if cams < 2:
        problems.append(ReconError("too_few_images", f"{image_dir} holds {cams} distinct photo(s) once the same "
                                                     "files are left out; recon needs at least 2."))
    return PhotoSet(image_dir, names, size, files, digests, duplicates, listing.ignored, problems)


def _same_files(names: list, digests: dict, prefer: set) -> dict:
    """{dropped: kept} among photos of identical bytes (within before/ and within after/ for a
    moving scene: a camera dropped there is dropped from both)."""
    moving = is_before_after(names)
    groups: dict = {}
    for n in names:
        groups.setdefault((n.split("/", 1)[0] if moving else "", digests[n]), []).append(n)
    dropped = {}
    for same in groups.values():
        if len(same) > 1:
            keep = next((n for n in same if n in prefer), same[0])
            dropped.update({n: keep for n in same if n != keep})
    if moving:  # one camera: its before and after photos go together
        for n, k in list(dropped.items()):
            phase, cam = n.split("/", 1)
            other = "after" if phase == "before" else "before"
            dropped.setdefault(f"{other}/{cam}", f"{other}/{k.split('/', 1)[1]}")
    return dropped


def _common_size(names: list, files: dict, problems: list):
    """The size most kept photos have; a problem for each photo of another size."""
    if not files:
        return None
    size = Counter(f.size for f in files.values()).most_common(1)[0][0]
    ref = next(n for n in names if n in files and files[n].size == size)
    for n in names:
        if n in files and files[n].size != size:
            s = files[n].size
            problems.append(ReconError(
                "mixed_image_sizes",
                f"{n} is {s[0]}×{s[1]} (upright) but {ref} is {size[0]}×{size[1]}: one fixed-zoom camera, one "
                "size, held the same way (landscape or portrait); remove or replace it.",
            ))
    return size


def raise_problems(problems: list) -> None:
    """Raise the one problem, or one ReconError (``bad_inputs``) listing them all."""
    if len(problems) == 1:
        raise problems[0]
    if problems:
        listed = "; ".join(f"({k}) {p.message} [{p.reason}]" for k, p in enumerate(problems, 1))
        raise ReconError("bad_inputs", f"{len(problems)} problems, fix them all before running: {listed}")


def write_photos(ps: PhotoSet, folder: str) -> None:
    """Each kept photo of ``ps`` into ``folder`` (new), upright under its own name: a plain file
    linked or copied, any other decoded and written as PNG (see the module's docstring)."""
    for n in ps.names:
        src, dst = os.path.join(ps.image_dir, n), os.path.join(folder, n)
        os.makedirs(os.path.dirname(dst), exist_ok=True)
        if ps.files[n].plain:
            try:
                os.link(src, dst)
            except OSError:  # another file system, or links refused
                shutil.copyfile(src, dst)
        else:
            with open(dst, "wb") as f:
                f.write(encode_png(read_photo(src, n), upright_exif(src)))


def served_image(image_dir: str, name: str) -> bytes | None:
    """What ``recon label`` shows for photo ``name``: None when the file itself is what the
    workspace holds (an upright JPEG or PNG: send it as it is), else the PNG the photos stage
    writes for it (upright; HEIC and TIFF, which browsers do not show, converted), so the page
    labels the pixels the features are found in."""
    path = os.path.join(image_dir, name)
    d = _digest(path)
    if d not in _inspected:
        _inspected[d] = inspect_photo(path, name)
    if _inspected[d].plain:
        return None
    return encode_png(read_photo(path, name))


def manifest(ps: PhotoSet) -> dict:
    """``.work/photos.json``: the kept photos' names, size and digests, and what was left out."""
    return {"names": ps.names, "size": list(ps.size), "digests": {n: ps.digests[n] for n in ps.names},
            "duplicates": ps.duplicates, "ignored": ps.ignored}


def read_manifest(path: str) -> dict:
    """:func:`manifest` as the photos stage wrote it; refuses a workspace without one."""
    try:
        with open(path) as f:
            return json.load(f)
    except FileNotFoundError:
        raise ReconError("missing_stage", f"{path} does not exist; run `recon photos` (or `recon run`) first.") from None


def near_duplicates(features, groups: list | None = None) -> dict:
    """{dropped view index: kept view index} of near-identical shots in ``features``
    (:class:`~recon.photos.colmap_db.Features`): pairs whose verified matches moved by under
    :data:`NEAR_DUPLICATE_SHIFT` of the image diagonal (median, at least
    :data:`NEAR_DUPLICATE_MIN_MATCHES` matches); the later one of a pair is dropped, unless
    the earlier one already is. ``groups`` (M,) labels the photos that can be compared (a
    moving scene's before and after photos of one camera show the same static scene and are
    not shots of one view); None compares all."""
    w, h = features.image_size
    limit = NEAR_DUPLICATE_SHIFT * float(np.hypot(w, h))
    dropped = {}
    for (i, j), m in sorted(features.matches.items()):
        if len(m) < NEAR_DUPLICATE_MIN_MATCHES or i in dropped or j in dropped:
            continue
        if groups is not None and groups[i] != groups[j]:
            continue
        moved = np.linalg.norm(features.keypoints[i][m[:, 0]] - features.keypoints[j][m[:, 1]], axis=1)
        if np.median(moved) < limit:
            dropped[j] = i
    return dropped


def list_images(image_dir: str, *, read: bool = True):
    """The photos a run uses (:func:`photo_set`: the same file once):
    sorted names, the images (BGR upright, decoded when used; None each when ``read`` is
    False) and their common size (width, height). Refuses photos that do not decode or differ
    in size."""
    ps = photo_set(image_dir)
    raise_problems(ps.problems)
    images = LazyImages(image_dir, ps.names, as_taken=True) if read else [None] * len(ps.names)
    return ps.names, images, ps.size
