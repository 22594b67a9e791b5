"""The dense stage (issue 23) on the rendered scenes against their true surfaces, and on the
real Herz-Jesu photos with their ground-truth cameras.

Every rendered scene (recon.photos.render, 1600×1200, k1 = -0.06) is run twice: through
``recon run --dense --no-colmap`` (recon's own K, k1 and poses; the cloud aligned on the truth
by the similarity of the camera centres) and through the same dense code fed the true
cameras. The table gives the pairs matched, the points, the accuracy (median distance to the
true surface, in mm and as a share of the scene's extent: the bounding-box diagonal of the
true surface seen by two cameras or more), the completeness (the share of the objects'
faces seen by two cameras within 1 % of the extent of a dense point, and within 0.25 %; then
of all the visible surface, the table's flat paint included) and the seconds of the dense
stage (recon's run: as report.json times it).

Herz-Jesu-P8 (8 photos, 3072×2048, a calibrated K, ground-truth poses, no distortion) has no
true surface: its row gives the points, their median spacing and the seconds, and the cloud
is written to OUT/herzjesu_dense.ply (and read back with Open3D).

    python scripts/bench_dense.py [--out out/bench] [--scenes block_box mirror building facade herzjesu]
                                  [--size PX] [--herz-size PX] [--data DIR]
"""

import argparse
import json
import os
import tempfile
import time

import cv2
import numpy as np
from benchlib import emit_table, real_data

from recon import ReconError
from recon.photos.dense import DenseOptions, DenseRequest, dense_cloud, write_cloud
from recon.photos.dense_truth import dense_against_truth, true_scene
from recon.photos.pipeline import run
from recon.photos.render import make_block_box, make_mirror, make_vanishing

#: the rendered scenes by name: how to make them at 1600×1200
SCENES = {
    "block_box": lambda d: make_block_box(d, (1600, 1200), 5, 0),
    "mirror": lambda d: make_mirror(d, (1600, 1200), 5, 0),
    "building": lambda d: make_vanishing(d, (1600, 1200), 3, 0, k1=-0.06),
    "facade": lambda d: make_vanishing(d, (1600, 1200), 3, 0, facade=True, draw_lines=False, k1=-0.06),
}


def truth_row(name: str, who: str, views: int, d: dict, acc: dict | None) -> str:
    """One table row: the dense summary ``d`` (pairs, num_points, seconds) and its accuracy."""
    if acc is None:
        return f"| {name} | {who} | {views} | {len(d['pairs'])} | {d['num_points']} | – | – | – | – | {d['seconds']:.1f} |"
    return (f"| {name} | {who} | {views} | {len(d['pairs'])} | {d['num_points']} | "
            f"{1000 * acc['median_distance']:.2f} mm ({100 * acc['accuracy_rel']:.3f} % of {acc['extent']:.2f} m) | "
            f"{100 * acc['completeness']:.1f} % | {100 * acc['completeness_strict']:.1f} % | "
            f"{100 * acc['completeness_all']:.1f} % | {d['seconds']:.1f} |")


def rendered(name: str, options: DenseOptions) -> list[str]:
    """The two rows (recon's cameras, the true cameras) of a rendered scene."""
    d = tempfile.mkdtemp()
    scene = os.path.join(d, "scene")
    SCENES[name](scene)
    gt = json.load(open(os.path.join(scene, "ground_truth.json")))
    names = [c["name"] for c in gt["cameras"]]
    rows = []
    try:
        rep = run(os.path.join(scene, "images"), os.path.join(scene, "labels.json"), os.path.join(d, "out"),
                  colmap=False, dense=DenseRequest(options=options))
        rows.append(truth_row(name, "recon", len(names), rep["dense"], rep["dense"]["accuracy"]))
    except ReconError as e:
        rows.append(f"| {name} | recon | {len(names)} | refused: {e.reason} | | | | | | |")
    ts = true_scene(gt, names)
    images = [cv2.imread(os.path.join(scene, "images", n)) for n in names]
    t = time.perf_counter()
    cloud, diag = dense_cloud(images, ts.K, (ts.k1, 0.0), ts.rotations, ts.translations, options=options)
    summary = {"pairs": diag["pairs"], "num_points": len(cloud.points), "seconds": time.perf_counter() - t}
    rows.append(truth_row(name, "true cameras", len(names), summary, dense_against_truth(cloud.points, ts)))
    return rows


def strecha_cameras(folder: str) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Photo names, K (3, 3) and cam_from_world rotations (M, 3, 3), translations (M, 3) of a
    Strecha benchmark set: cameras/NAME.camera holds K (3 lines), the distortion (1), R (3) and
    the centre C (1) with P = K [Rᵀ | -Rᵀ C]."""
    names = sorted(n for n in os.listdir(os.path.join(folder, "images")) if n.lower().endswith(".jpg"))
    Rs, ts = [], []
    for n in names:
        rows = [[float(v) for v in line.split()] for line in open(os.path.join(folder, "cameras", n + ".camera"))
                if line.strip()]
        K, R, C = np.array(rows[0:3]), np.array(rows[4:7]), np.array(rows[7])
        Rs.append(R.T)
        ts.append(-R.T @ C)
    return names, K, np.array(Rs), np.array(ts)


def herzjesu(data: str, size: int, out: str) -> str:
    """The Herz-Jesu row: dense with the ground-truth cameras, the cloud written to OUT."""
    import open3d as o3d
    from scipy.spatial import cKDTree

    folder = os.path.join(data, "strecha_herzjesu_p8")
    names, K, Rs, ts = strecha_cameras(folder)
    images = [cv2.imread(os.path.join(folder, "images", n)) for n in names]
    t = time.perf_counter()
    cloud, diag = dense_cloud(images, K, (0.0, 0.0), Rs, ts, options=DenseOptions(max_image_size=size))
    seconds = time.perf_counter() - t
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "herzjesu_dense.ply")
    write_cloud(path, cloud)
    back = o3d.io.read_point_cloud(path)
    spacing, _ = cKDTree(cloud.points).query(cloud.points, k=2)
    return (f"| Herz-Jesu-P8, true cameras | {len(names)} | {len(diag['pairs'])} | {diag['matched_size'][0]}×"
            f"{diag['matched_size'][1]} | {len(back.points)} (Open3D reads {path}) | "
            f"{1000 * np.median(spacing[:, 1]):.0f} mm | {seconds:.1f} |")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--scenes", nargs="+", default=[*SCENES, "herzjesu"], choices=[*SCENES, "herzjesu"])
    ap.add_argument("--size", type=int, default=DenseOptions().max_image_size,
                    help="rendered scenes: the longer side matched (default %(default)s)")
    ap.add_argument("--herz-size", type=int, default=1536, help="Herz-Jesu: the longer side matched (default 1536)")
    ap.add_argument("--data", default=real_data(), help="the folder holding strecha_herzjesu_p8/ (default %(default)s)")
    a = ap.parse_args()
    rows = ["| scene | cameras | views | pairs | points | accuracy: median distance | completeness, objects "
            "(1 %) | (0.25 %) | all visible | seconds |", "|---|---|---|---|---|---|---|---|---|---|"]
    for name in (s for s in a.scenes if s in SCENES):
        rows += rendered(name, DenseOptions(max_image_size=a.size))
        print("\n".join(rows[-2:]), flush=True)  # the table again at the end
    text = emit_table(rows, a.out, "dense.md") if len(rows) > 2 else ""
    if "herzjesu" in a.scenes:
        herz = ["| real photos | views | pairs | matched at | points | median spacing | seconds |",
                "|---|---|---|---|---|---|---|", herzjesu(a.data, a.herz_size, a.out)]
        text += "\n" + emit_table(herz, a.out, "dense_real.md")
    return text


if __name__ == "__main__":
    main()
