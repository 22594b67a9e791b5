"""The photos stage: the scene's photos upright into the workspace, each file once.

Every later stage reads the photos from ``.work/photos/`` (:attr:`Workspace.photo_dir`), so the
stages that need them (features, colmap, dense) run this one first; it lives apart from
:mod:`~recon.photos.pipeline` so that they can without importing the pipeline that chains them.
"""

from __future__ import annotations

import json
import os
import shutil

from ..errors import ReconError
from .inputs import labelled_names
from .labels import read_labels_document
from .photoset import manifest, photo_set, raise_problems, write_photos
from .workspace import Workspace, commit, is_current, say, stage

__all__ = ["stage_photos"]


@stage("photos")
def stage_photos(ws: Workspace, force: bool = False, *, quiet: bool = False) -> str:
    """The photos upright into ``.work/photos/`` (each file once; subfolders left out) and
    ``.work/photos.json``; returns the folder. Every later stage reads the photos there; the
    features and colmap stages run this one first, ``quiet`` (no lines when it is current)."""
    document = None
    try:
        document = read_labels_document(ws.labels_path)
    except ReconError:  # the photos do not need labels (recon label runs this before there are any)
        pass
    ps = photo_set(ws.image_dir, labelled_names(document))
    raise_problems(ps.problems)
    inputs = ps.inputs()
    listed = ws.work_path("photos.json")
    current = not force and is_current(ws, "photos", inputs, [ws.photo_dir, listed])
    if not (current and quiet):
        for warning in ps.warnings():
            say(f"photos: WARNING: {warning}")
    if current:
        if not quiet:
            say("photos: current, skipped")
        return ws.photo_dir
    say(f"photos: {len(ps.names)} photos into the workspace, upright ...")
    os.makedirs(ws.work, exist_ok=True)
    tmp = ws.photo_dir + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    write_photos(ps, tmp)
    with open(listed + ".tmp", "w") as f:
        json.dump(manifest(ps), f, indent=1)
    commit(ws, "photos", inputs, [(tmp, ws.photo_dir), (listed + ".tmp", listed)])
    return ws.photo_dir
