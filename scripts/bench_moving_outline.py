"""How close recon's proposed outline of the moved object is to the true one (``moving`` scenes).

For each scene folder (images/before, images/after, labels.json and ground_truth.json as
:func:`recon.photos.render.make_moving` writes them): the features and matches of ``recon run``
(reused from SCENE/out when there), :func:`recon.photos.moving.propose_outlines`, and per photo
the share of the object's keypoints inside the proposal and of the static keypoints outside it.
The true outline is the object's convex hull in the photo: the rendered labels.json outline
without the 4 % the renderer adds (:mod:`recon.photos.render`). Prints a Markdown table.

    python scripts/bench_moving_outline.py sample_data/moving_block [more scene folders] [--out DIR]
"""

import argparse
import os

import numpy as np
from benchlib import emit_table

from recon.photos.colmap_db import read_features
from recon.photos.labels import load_labels
from recon.photos.moving import BEFORE, missing_outlines, propose_outlines
from recon.photos.photoset import list_images
from recon.photos.pairs import inside
from recon.photos.pipeline import stage_features, stage_match
from recon.photos.workspace import Workspace

#: the renderer draws the user's outline this much larger than the object (about its centre)
RENDER_MARGIN = 1.04


def true_outline(rendered: np.ndarray) -> np.ndarray:
    """The object's convex hull (V, 2) px from the renderer's generous outline."""
    c = rendered.mean(axis=0)
    return c + (rendered - c) / RENDER_MARGIN


def measure(scene: str, work: str | None) -> list[str]:
    names, _, size = list_images(os.path.join(scene, "images"), read=False)
    labels = load_labels(os.path.join(scene, "labels.json"), {n: size for n in names})
    if missing_outlines(labels, names):
        raise SystemExit(f"{scene}: labels.json must outline the object in every photo (the ground truth)")
    ws = Workspace(image_dir=os.path.join(scene, "images"), labels_path=os.path.join(scene, "labels.json"),
                   out=work or os.path.join(scene, "out"))
    stage_features(ws)
    stage_match(ws)
    features = read_features(ws.work_path("database.db"), names)
    proposal = propose_outlines(features)
    rows = []
    for m, name in enumerate(names):
        group = "A" if name.startswith(f"{BEFORE}/") else "B"
        kp = features.keypoints[m]
        on_object = inside(true_outline(labels.polygons[name][group]), kp)
        if name not in proposal.polygons:
            rows.append(f"| {os.path.basename(scene)} | {name} | {on_object.sum()} | – | – | no proposal |")
            continue
        proposed = inside(proposal.polygons[name][group], kp)
        rows.append(f"| {os.path.basename(scene)} | {name} | {on_object.sum()} | {np.mean(proposed[on_object]):.1%} "
                    f"| {np.mean(~proposed[~on_object]):.2%} | {len(proposal.features[name])} |")
        print(rows[-1], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("scenes", nargs="+")
    ap.add_argument("--work", help="workspace for a single scene (default SCENE/out)")
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    rows = ["| scene | photo | object keypoints | object keypoints inside the proposal "
            "| static keypoints outside it | features on moved planes |", "|---|---|---|---|---|---|"]
    for scene in a.scenes:
        rows += measure(scene, a.work if len(a.scenes) == 1 else None)
    emit_table(rows, a.out, "moving_outline.md")


if __name__ == "__main__":
    main()
