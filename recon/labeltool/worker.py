"""The page's pipeline searches, run as a child process of ``recon label`` (see :mod:`.jobs`).

    python -m recon.labeltool.worker pairs|lines|outlines --images DIR --labels FILE --out OUT \\
        --document DOC.json --result RESULT.json

runs the ``features`` and ``match`` stages in the workspace OUT (the one ``recon run`` uses,
so each reuses the other's), then the automatic A/B pair search (``pairs``), the line search
of the vanishing scenario (``lines``) or the moving scenario's proposal of the moved object's
outline (``outlines``) on the labels document DOC.json (the page's, not yet saved as FILE), and
writes what the page draws to RESULT.json (atomically). Progress goes to stderr as ``recon run``
prints it; a refusal is one line ``recon: error: MESSAGE [reason]`` and exit status 2, as from
the CLI.

A child process, not a thread: COLMAP cannot be interrupted from Python, and a thread inside it
when the server stops aborts the interpreter with a C++ stack trace. A process is killed
whole, and every stage moves its artefact into place only when complete.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from ..errors import ReconError


def say(line: str) -> None:
    """One line of progress, on stderr as the pipeline's stages print theirs."""
    print(line, file=sys.stderr, flush=True)


def find_lines(ws, labels, names: list) -> dict:
    """The lines ``recon reconstruct`` would find for the vanishing scenario (drawn lines
    ignored; polygon A in every image is the region), as the page draws them.

    ``ws`` a :class:`recon.photos.workspace.Workspace`; runs (or reuses) its ``features`` and
    ``match`` stages (the tracks give the epipolar geometry that joins one direction across the
    images).

    Returns
    -------
    {image: [[[x1, y1, x2, y2], ...] per direction, three directions]}
    """
    import dataclasses

    from ..photos.colmap_db import read_features
    from ..photos.pipeline import stage_features, stage_match
    from ..photos.scenarios import detect_lines
    from ..photos.tracks import build_tracks

    stage_features(ws)
    stage_match(ws)
    tracks = build_tracks(read_features(ws.work_path("database.db"), names))
    _, found = detect_lines(ws, dataclasses.replace(labels, lines={}), names, tracks.observations)
    return found["lines"]


def find_outlines(ws, labels, names: list) -> dict:
    """moving: recon's proposed outline of the moved object in each photo ``labels`` leave
    without one (:func:`recon.photos.moving.propose_outlines`, what ``recon run`` would use).

    Runs (or reuses) the ``features`` and ``match`` stages of the workspace ``ws``.

    Returns
    -------
    {photo: {"A" (before photos) | "B" (after photos): [[x, y], ...]}}; a photo where no plane
    left the static scene's family is missing.
    """
    from ..photos.colmap_db import read_features
    from ..photos.moving import missing_outlines, propose_outlines
    from ..photos.pipeline import stage_features, stage_match

    stage_features(ws)
    stage_match(ws)
    say("outlines: planes that left the static scene ...")
    proposal = propose_outlines(read_features(ws.work_path("database.db"), list(names)))
    found = {n: {g: P.round(1).tolist() for g, P in proposal.polygons[n].items()}
             for n in missing_outlines(labels, list(names)) if n in proposal.polygons}
    say(f"outlines: proposed in {len(found)} photos")
    return found


def find_pairs(ws, labels, names: list) -> list[dict]:
    """The pipeline's automatic A/B pairs for ``labels``, as the page draws them.

    Runs (or reuses) the ``features`` and ``match`` stages of the workspace ``ws``, then the
    same search ``recon reconstruct`` does, with the user's exclusions applied.

    Returns
    -------
    list of {"tracks": [i, j], "A": {image: [x, y]}, "B": {image: [x, y]}}: where track i (on A)
    and track j (on B) are seen.
    """
    import numpy as np

    from ..photos.pipeline import stage_features, stage_match
    from ..photos.scenarios import scenario_inputs

    stage_features(ws)
    stage_match(ws)
    if labels.scenario == "vanishing":
        return []  # no A/B pairs: vanishing points and four tracks (see find_lines)
    say("pairs: A/B pair search ...")
    sc = scenario_inputs(ws, labels, list(names))
    # the photo each view's A and B points are seen in (moving: before and after photos)
    photo = {"A": {m: n for n, m in reversed(list(sc.view_of.items()))}, "B": {m: n for n, m in sc.view_of.items()}}
    obs = sc.observations
    out = []
    for i, j in sc.pairs:
        seen = {}
        for g, t in (("A", i), ("B", j)):
            seen[g] = {photo[g][m]: [round(float(obs[m, t, 0]), 2), round(float(obs[m, t, 1]), 2)]
                       for m in range(obs.shape[0]) if np.isfinite(obs[m, t, 0])}
        out.append({"tracks": [int(i), int(j)], **seen})
    say(f"pairs: {len(out)} automatic pairs")
    return out


def _write_atomic(path: str, data) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f)
    os.replace(tmp, path)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m recon.labeltool.worker")
    p.add_argument("search", choices=("pairs", "lines", "outlines"))
    for flag in ("--images", "--labels", "--out", "--document", "--result"):
        p.add_argument(flag, required=True)
    args = p.parse_args(argv)
    from ..photos.labels import parse_labels
    from ..photos.photoset import list_images
    from ..photos.workspace import Workspace

    try:
        names, _, size = list_images(args.images, read=False)
        with open(args.document) as f:
            labels = parse_labels(json.load(f), {n: size for n in names})
        ws = Workspace(image_dir=args.images, labels_path=args.labels, out=args.out)
        if args.search == "lines":
            result = {"pairs": [], "lines": find_lines(ws, labels, names)}
        elif args.search == "outlines":
            result = {"outlines": find_outlines(ws, labels, names)}
        else:
            result = {"pairs": find_pairs(ws, labels, names)}
    except ReconError as e:
        print(f"recon: error: {e.message} [{e.reason}]", file=sys.stderr, flush=True)
        return 2
    _write_atomic(args.result, result)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
