"""Every input of ``recon run`` checked before any work, every problem reported at once.

:func:`check_inputs` reads the labels file, lists and decodes the photos, checks the labels
against them and the settings against COLMAP and the file system, and raises one ReconError:
the problem itself when there is one, ``bad_inputs`` listing them all when there are more. It
writes nothing, so a refused run leaves no output folder behind.
"""

from __future__ import annotations

import os
import tempfile

from ..errors import ReconError
from .labels import labels_problems, parse_labels, read_labels_document, restricted
from .photoset import photo_set, raise_problems
from .workspace import Workspace, principal_point_pixels


def _collect(problems: list, fn, *args):
    """``fn(*args)``, or None with its ReconError appended to ``problems``."""
    try:
        return fn(*args)
    except ReconError as e:
        problems.append(e)
        return None


def labelled_names(document) -> list[str]:
    """The images a labels document names (it prefers them among identical photos)."""
    if not isinstance(document, dict) or not isinstance(document.get("images"), list):
        return []
    return [e["name"] for e in document["images"] if isinstance(e, dict) and isinstance(e.get("name"), str)]


def check_inputs(ws: Workspace) -> None:
    """Refuse the workspace's photos, labels and settings before anything is written: photos
    that do not decode or differ in size, a labels file that is missing, a folder, not UTF-8,
    not JSON, against the schema, with points that are not numbers or outside their image or on
    an image that is not there, a scenario the photos' layout does not fit, an unknown camera
    model or matcher, a principal point outside the image, and an output folder that is a file
    or cannot be written."""
    from .scenarios import check_scenario

    problems: list[ReconError] = []
    document = _collect(problems, read_labels_document, ws.labels_path)
    photos = _collect(problems, photo_set, ws.image_dir, labelled_names(document))
    sizes = None
    if photos is not None:
        problems += photos.problems
        if photos.size is not None:  # every photo listed: a broken one is reported as such, not as unknown
            sizes = {n: photos.size for n in photos.digests}
    if document is not None:
        found = labels_problems(document, sizes)
        problems += found
        if not found and photos is not None and sizes is not None:
            labels = restricted(parse_labels(document, sizes), photos.names)
            _collect(problems, check_scenario, labels, photos.names)
    problems += settings_problems(ws, None if photos is None else photos.size)
    raise_problems(problems)


def settings_problems(ws: Workspace, size: tuple | None) -> list[ReconError]:
    """The problems of the workspace's settings: camera model, matcher, principal point (inside
    images of ``size``, when known) and the output folder."""
    from .colmap_db import check_matcher

    problems: list[ReconError] = []
    _collect(problems, check_camera_model, ws.camera_model)
    _collect(problems, check_matcher, ws.matcher, ws.vocab_tree)
    if size is not None:
        _collect(problems, principal_point_pixels, ws.principal_point, size)
    _collect(problems, check_output_folder, ws.out)
    return problems


def camera_models() -> list[str]:
    """COLMAP's camera model names (pycolmap's)."""
    import pycolmap

    return [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]


def check_camera_model(name: str) -> None:
    """Refuse a ``--camera-model`` COLMAP does not have."""
    models = camera_models()
    if name not in models:
        raise ReconError("bad_argument", f"--camera-model {name!r} is not a COLMAP camera model; give one of "
                                         f"{', '.join(models)} (default SIMPLE_RADIAL).")


def check_output_folder(out: str) -> None:
    """Refuse an output folder that is a file, lies under a file, or cannot be written (tried
    with an unnamed temporary file, which leaves nothing behind)."""
    if os.path.exists(out) and not os.path.isdir(out):
        raise ReconError("bad_output", f"--out {out} is a file; give a folder (it is made when missing).")
    target = os.path.abspath(out)
    while not os.path.exists(target):
        target = os.path.dirname(target)
    if not os.path.isdir(target):
        raise ReconError("bad_output", f"--out {out} cannot be made: {target} is a file.")
    for folder in (target, os.path.join(target, ".work")):
        if not os.path.isdir(folder):
            continue
        try:
            with tempfile.TemporaryFile(dir=folder):
                pass
        except OSError as e:
            raise ReconError("bad_output", f"--out {out} cannot be written ({folder}: {e.strerror}); give a folder "
                                           "you can write to.") from None


def checked_labels(ws: Workspace, names: list, size: tuple, duplicates=()):
    """The labels for the photos ``names`` (and their dropped ``duplicates``, which labels.json
    may name) of ``size``, restricted to ``names``; raises the labels' problems."""
    sizes = {n: tuple(size) for n in [*names, *duplicates]}
    document = read_labels_document(ws.labels_path)
    raise_problems(labels_problems(document, sizes))
    return restricted(parse_labels(document, sizes), names)
