"""The dense stage of a workspace: recon's metric result and the photos in, OUT/dense.ply (and
OUT/mesh.ply) and ``.work/dense.json`` out (:mod:`recon.photos.dense` does the work).

``.work/dense.json`` is what report.json's ``"dense"`` shows: the points, the pairs (by photo
name), the seconds, the matching per pair, the fusion's counts, the mesh, and the accuracy
against ground_truth.json when the scene has one (:func:`recon.photos.dense_truth.dense_accuracy`).
"""

from __future__ import annotations

import json
import os
import shutil
import time

import numpy as np

from ..errors import ReconError
from .images import LazyImages
from .labels import load_labels
from .workspace import Workspace, commit, file_digest, is_current, read_stamp, record_time, say, stage, stamp_key

#: the dense points report.html shows at most (a seeded random choice)
PREVIEW_POINTS = 30000


@stage("dense")
def stage_dense(ws: Workspace, force: bool = False, request=None, ground_truth: str | None = None) -> str:
    """The dense cloud of recon's metric cameras (``request``, a
    :class:`~recon.photos.dense.DenseRequest`: the options, the masks, the mesh) into
    OUT/dense.ply, its summary into ``.work/dense.json``; skipped when its stamp is of this
    reconstruction, these photos, the same request and ground truth. Returns dense.ply's path."""
    from .dense import DenseRequest
    from .photos_stage import stage_photos

    request = request or DenseRequest()
    stage_photos(ws, quiet=True)  # the photos as they are now, upright in the workspace
    rec_path, summary_path = ws.work_path("reconstruction.npz"), ws.work_path("dense.json")
    if not os.path.exists(rec_path):
        raise ReconError("missing_stage", f"{rec_path} does not exist; run `recon reconstruct` first.")
    outputs = [summary_path, ws.path("dense.ply")] + ([ws.path("mesh.ply")] if request.mesh else [])
    gt_path = _truth_path(ws, ground_truth)
    inputs = {"reconstruct": stamp_key(ws, "reconstruct"), "photos": stamp_key(ws, "photos"),
              "request": request.settings(), "ground_truth": file_digest(gt_path) if os.path.exists(gt_path) else None}
    if not force and is_current(ws, "dense", inputs, outputs):
        say("dense: current, skipped")
        return ws.path("dense.ply")
    t = time.perf_counter()
    rec = np.load(rec_path)
    tmp = ws.work_path("dense.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    try:
        summary, points = _dense_into(tmp, ws, rec, request)
        summary.update(seconds=time.perf_counter() - t, settings=request.settings())
        summary["accuracy"] = _accuracy(ws, ground_truth, rec, points)
        with open(os.path.join(tmp, "dense.json"), "w") as f:
            json.dump(summary, f, indent=1)
    except BaseException:  # a refusal, an error or an interruption: nothing half-written
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    commit(ws, "dense", inputs, [(os.path.join(tmp, name), ws.path(name)) for name in summary["files"]]
           + [(os.path.join(tmp, "dense.json"), summary_path)])
    shutil.rmtree(tmp, ignore_errors=True)
    record_time(ws, "dense", summary["seconds"])
    a = summary["accuracy"]
    say(f"dense: {summary['num_points']} points from {len(summary['pairs'])} pairs in {summary['seconds']:.1f} s"
        + (f"; against the truth: median distance {100 * a['accuracy_rel']:.3f} % of the scene, the objects "
           f"{100 * a['completeness']:.1f} % complete" if a and a.get("completeness") is not None else ""))
    return ws.path("dense.ply")


def _dense_into(folder: str, ws: Workspace, rec, request) -> tuple[dict, np.ndarray]:
    """The dense cloud of the reconstruction ``rec`` (reconstruction.npz) written into
    ``folder`` (dense.ply, and mesh.ply when asked); returns its summary and points (N, 3)."""
    from .dense import dense_cloud, object_masks, write_cloud, write_mesh
    from .export import opencv_k1_k2
    from .fusion import poisson_mesh

    names, size, K = [str(n) for n in rec["names"]], tuple(int(v) for v in rec["size"]), rec["K"]
    dist = opencv_k1_k2(K, size, json.loads(str(rec["diagnostics"]))["distortion"])
    images = LazyImages(ws.photo_dir, names)  # the workspace's upright photos, decoded when used
    masks = object_masks(load_labels(ws.labels_path).polygons, names, size) if request.mask == "objects" else None
    say(f"dense: {len(names)} views, matching at most {request.options.max_image_size} px ...")
    cloud, diag = dense_cloud(images, K, dist, rec["rotations"], rec["translations"], masks,
                              options=request.options, workdir=ws.work, progress=say)
    write_cloud(os.path.join(folder, "dense.ply"), cloud)
    summary = {"num_points": len(cloud.points), "pairs": [[names[a], names[b]] for a, b in diag.pop("pairs")],
               "mask": request.mask, "files": ["dense.ply"], **diag}
    if request.mesh:
        say("dense: Poisson mesh ...")
        mesh = poisson_mesh(cloud)
        write_mesh(os.path.join(folder, "mesh.ply"), mesh)
        summary.update(files=["dense.ply", "mesh.ply"],
                       mesh={"num_vertices": len(mesh.vertices), "num_triangles": len(mesh.triangles)})
    return summary, cloud.points


def _accuracy(ws: Workspace, ground_truth: str | None, rec, points: np.ndarray) -> dict | None:
    """The cloud against ground_truth.json (``ground_truth``, else beside the labels), or None."""
    from .dense_truth import dense_accuracy

    path = _truth_path(ws, ground_truth)
    if not os.path.exists(path):
        return None
    say("dense: against the ground truth's surfaces ...")
    return dense_accuracy(json.load(open(path)), [str(n) for n in rec["names"]], rec["rotations"],
                          rec["translations"], points)


def _truth_path(ws: Workspace, ground_truth: str | None) -> str:
    return ground_truth or os.path.join(os.path.dirname(os.path.abspath(ws.labels_path)), "ground_truth.json")


def dense_summary(ws: Workspace) -> dict | None:
    """``.work/dense.json`` when it is of the workspace's current reconstruction, else None."""
    path, stamp = ws.work_path("dense.json"), read_stamp(ws, "dense")
    if os.path.exists(path) and stamp is not None and stamp["inputs"].get("reconstruct") == stamp_key(ws, "reconstruct"):
        return json.load(open(path))
    return None


def dense_preview(ws: Workspace) -> tuple[np.ndarray, np.ndarray] | None:
    """Points (K, 3) and colours (K, 3) uint8 of at most PREVIEW_POINTS of OUT/dense.ply (None
    when there is none)."""
    import open3d as o3d

    path = ws.path("dense.ply")
    if not os.path.exists(path):
        return None
    pcd = o3d.io.read_point_cloud(path)
    P, C = np.asarray(pcd.points), np.asarray(pcd.colors)
    if len(P) > PREVIEW_POINTS:
        pick = np.random.default_rng(0).choice(len(P), PREVIEW_POINTS, replace=False)
        P, C = P[pick], C[pick]
    return P, np.round(C * 255).astype(np.uint8)
