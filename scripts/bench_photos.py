"""recon run on rendered scenes with ground truth, against COLMAP's own pipeline.

Renders the block-and-box scene (recon.photos.render) at 1600×1200 with 3 and 5 views, the
moving-block scene (fixed cameras, before/after) with 2 and 3 cameras, the building
(vanishing, drawn lines), the facade (vanishing, lines found by recon) and the mirror scene
(5 views), all with k1 = -0.06, runs
the full pipeline (with COLMAP's reference) and prints a Markdown table: focal, principal point
and distortion errors of recon and COLMAP against the truth (recon's principal point error also
in units of its own 1 σ, report.json's ``K_std``: the metric adjustment's times ``K_std_factor``), camera centre errors, and the time
of recon's own stages against COLMAP's whole pipeline (extraction, matching, mapping) in the
same run.

    python scripts/bench_photos.py [--out out/bench] [--scenes 3 facade-3 ...] [--repeat N]

With ``--repeat N`` every scene runs N times (each run in a fresh workspace, recon and COLMAP
timed in that run): the table is the first run's, and the ratio of recon's time to COLMAP's
is printed for every run with their median (``speed.md``), this machine being noisy.
"""

import argparse
import json
import os
import statistics
import tempfile

from benchlib import emit_table
from recon import ReconError
from recon.photos.pipeline import run
from recon.photos.render import make_block_box, make_mirror, make_moving, make_vanishing


def scene_rows(views, rep: dict) -> list[str]:
    """The table's rows of one scene's report.json: recon, COLMAP (principal point fixed at the
    centre) and COLMAP with the principal point refined (its mapping's extra seconds)."""
    g = rep["ground_truth"]
    t = rep["timings"]
    ours = t["recon_total"]
    k1_true = (g["distortion"] or {}).get("k1", 0.0)
    std = rep.get("K_std") or {}
    sigma = g["recon"].get("principal_point_error_sigma")
    rows = [f"| {views} | recon | {100 * g['recon']['focal_rel_error']:.2f} % | "
            f"{g['recon']['principal_point_error_px']:.1f}" + (f" ({sigma:.1f} σ)" if sigma is not None else "")
            + f" | {rep['distortion']['k1']:.4f} (true {k1_true}) | "
            f"{100 * max(g['recon'].get('camera_center_rel_error', [float('nan')])):.3f} % | {ours:.1f} | "
            + (f"{0.5 * (std['fu'] + std['fv']):.1f}, {std['u0']:.1f}, {std['v0']:.1f} |" if std else "– |")]
    for who, label, seconds in (("colmap", "COLMAP", f"{t['colmap']:.1f}"),
                                ("colmap_pp_refined", "COLMAP, pp refined", f"+{t.get('colmap_pp_refined', float('nan')):.1f}")):
        c = g.get(who)
        if c is None:
            continue
        rows.append(f"| {views} | {label} | {100 * c['focal_rel_error']:.2f} % | {c['principal_point_error_px']:.1f} | "
                    f"{rep[who]['distortion'].get('k', float('nan')):.4f} | "
                    f"{100 * max(c.get('camera_center_rel_error', [float('nan')])):.3f} % | {seconds} | |")
    return rows


#: the scenes by name (--scenes): an int is the block + box with that many views
SCENES = {"3": 3, "5": 5, "moving-2": "moving 2", "moving-3": "moving 3", "vanishing-3": "vanishing 3",
          "vanishing-5": "vanishing 5", "facade-3": "facade 3", "facade-5": "facade 5", "mirror-5": "mirror 5"}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--scenes", nargs="+", default=list(SCENES), choices=list(SCENES), metavar="SCENE",
                    help=f"which scenes to run (default all: {', '.join(SCENES)})")
    ap.add_argument("--repeat", type=int, default=1, metavar="N",
                    help="runs of every scene, for the spread of the speed ratio (default 1)")
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error("--repeat must be at least 1")
    speed = ["| scene | recon s / COLMAP s per run | median ratio |", "|---|---|---|"]
    rows = ["| views | who | focal err | principal point err px | k1 | max camera centre err (of spread) | seconds "
            "| recon's 1 σ: f, u0, v0 px |",
            "|---|---|---|---|---|---|---|---|"]
    for views in (SCENES[name] for name in a.scenes):
        d = tempfile.mkdtemp()
        scene = os.path.join(d, "scene")
        if isinstance(views, str) and views.startswith("mirror"):  # a block and its mirror image
            make_mirror(scene, (1600, 1200), int(views.split()[1]), 0)
        elif isinstance(views, str) and views.startswith("vanishing"):  # drawn edges, three directions
            make_vanishing(scene, (1600, 1200), int(views.split()[1]), 0, k1=-0.06)
        elif isinstance(views, str) and views.startswith("facade"):  # windows, lines found by recon
            make_vanishing(scene, (1600, 1200), int(views.split()[1]), 0, facade=True, draw_lines=False, k1=-0.06)
        elif isinstance(views, str):  # fixed cameras, the block before and after a rigid motion
            make_moving(scene, (1600, 1200), int(views.split()[1]), 0)
        else:
            make_block_box(scene, (1600, 1200), views, 0)
        try:
            reps = [run(os.path.join(scene, "images"), os.path.join(scene, "labels.json"), os.path.join(d, f"out{k}"))
                    for k in range(a.repeat)]
        except ReconError as e:
            rows.append(f"| {views} | recon | refused: {e.reason} | | | | | |")
            print(rows[-1], flush=True)
            continue
        rep = reps[0]
        times = [(r["timings"]["recon_total"], r["timings"]["colmap"]) for r in reps]
        ratios = [ours / theirs for ours, theirs in times]
        speed.append(f"| {views} | " + ", ".join(f"{o:.1f} / {c:.1f} ({o / c:.2f}×)" for o, c in times)
                     + f" | {statistics.median(ratios):.2f}× |")
        if a.repeat > 1:
            print(speed[-1], flush=True)
        rows += scene_rows(views, rep)
        print("\n".join(rows[-3:]), flush=True)
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, f"photos_{str(views).replace(' ', '_')}views.json"), "w") as f:
            json.dump(rep, f, indent=1)
    emit_table(rows, a.out, "photos.md")
    if a.repeat > 1:
        emit_table(speed, a.out, "speed.md")


if __name__ == "__main__":
    main()
