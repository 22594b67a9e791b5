"""Exports: a coloured PLY point cloud, and recon's result as a COLMAP model.

:func:`exported_model` chooses what the exports hold from the saved reconstruction;
:func:`write_exports` writes points.ply, model/ and model_text/. A new export format is a
writer here called from :func:`write_exports` (and its file name in the export stage's list).
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ..linalg import undistort_radial

#: what :func:`write_exports` writes into its folder
EXPORTS = ("points.ply", "model", "model_text")


@dataclass(frozen=True)
class ExportedModel:
    """recon's result as the exports hold it: views ``names`` (M,) of ``size`` (width, height);
    ``K`` (3, 3); ``distortion`` OpenCV's (k1, k2); ``rotations`` (M, 3, 3) and ``translations``
    (M, 3) cam_from_world; ``keep`` (N,) bool the reconstructed points exported (finite, seen by
    two or more of the observations used); ``used`` (M, N) bool the observations recon's
    result explains; ``points`` (N', 4), ``observations`` (M, N', 2) (NaN where unseen or not
    used) and ``colors`` (N', 3) uint8 of the exported points."""

    names: list
    size: tuple
    K: np.ndarray
    distortion: tuple[float, float]
    rotations: np.ndarray
    translations: np.ndarray
    keep: np.ndarray
    used: np.ndarray
    points: np.ndarray
    observations: np.ndarray
    colors: np.ndarray


def exported_model(rec, images: list[np.ndarray]) -> ExportedModel:
    """The exports of ``rec`` (the arrays of ``.work/reconstruction.npz``, keys as
    :func:`recon.photos.solve.save_solution` writes them), coloured from ``images`` (BGR, one
    per view)."""
    import json

    names = [str(n) for n in rec["names"]]
    size = tuple(int(v) for v in rec["size"])
    K, points, obs = rec["K"], rec["points"], rec["observations"]
    distortion = opencv_k1_k2(K, size, json.loads(str(rec["diagnostics"]))["distortion"])
    used = rec["used"] if "used" in rec.files else np.isfinite(obs[..., 0])
    keep = (np.abs(points[:, 3]) > 1e-12) & (used.sum(axis=0) >= 2)
    obs_kept = np.where(used[..., None], obs, np.nan)[:, keep]
    return ExportedModel(names, size, K, distortion, rec["rotations"], rec["translations"], keep, used,
                         points[keep], obs_kept, point_colors(images, obs_kept))


def opencv_k1_k2(K: np.ndarray, size, d: dict) -> tuple[float, float]:
    """OpenCV's (k1, k2) of recon's lens model ``d`` (the ``distortion`` diagnostics) for K (3, 3)
    and images of ``size`` (width, height)."""
    if d.get("metric_on_raw_pixels"):  # recon's model is OpenCV's with k2 = 0
        return float(d["metric_k1"]), 0.0
    return opencv_distortion(K, size, d["projective_lambda"], d["center_px"], d["radius_scale_px"], d["metric_k1"])


def write_exports(folder: str, model: ExportedModel) -> None:
    """:data:`EXPORTS` of ``model`` into ``folder``: points.ply, model/ (COLMAP binary)
    and model_text/ (COLMAP text)."""
    p = model.points
    write_ply(os.path.join(folder, "points.ply"), p[:, :3] / p[:, 3:], model.colors)
    rec = to_colmap_model(model.K, model.rotations, model.translations, p, model.names, model.size,
                          model.observations, model.colors, model.distortion)
    for sub, binary in (("model", True), ("model_text", False)):
        os.makedirs(os.path.join(folder, sub))
        (rec.write if binary else rec.write_text)(os.path.join(folder, sub))


def point_colors(images: list[np.ndarray], observations: np.ndarray) -> np.ndarray:
    """RGB (N, 3) uint8 of each track: the mean colour at its observations (BGR images)."""
    M, N = observations.shape[:2]
    acc = np.zeros((N, 3))
    cnt = np.zeros(N)
    for m, img in enumerate(images):
        seen = np.isfinite(observations[m, :, 0])
        xy = np.round(observations[m, seen]).astype(int)
        h, w = img.shape[:2]
        xy[:, 0] = np.clip(xy[:, 0], 0, w - 1)
        xy[:, 1] = np.clip(xy[:, 1], 0, h - 1)
        acc[seen] += img[xy[:, 1], xy[:, 0], ::-1]
        cnt[seen] += 1
    return (acc / np.maximum(cnt, 1)[:, None]).astype(np.uint8)


def write_ply(path: str, points: np.ndarray, colors: np.ndarray) -> None:
    """A coloured point cloud (points (N, 3), colors (N, 3) uint8) as a binary little-endian PLY:
    ``x y z`` doubles and ``red green blue`` bytes per vertex, the layout Open3D, MeshLab and
    CloudCompare read.

    Written here rather than through Open3D: the file is a ten-line header and one array, and
    importing Open3D (its web visualiser, plotly and dash) took seconds of every run and left
    threads that could crash the interpreter as it exited, turning a clean exit code into 1 or
    139. Nothing else in ``recon run`` needs Open3D.
    """
    points = np.asarray(points, float).reshape(-1, 3)
    colors = np.asarray(colors, np.uint8).reshape(-1, 3)
    if len(points) != len(colors):
        raise ValueError(f"{points.shape=} but {colors.shape=}: one colour per point")
    vertex = np.empty(len(points), dtype=[("x", "<f8"), ("y", "<f8"), ("z", "<f8"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1")])
    for k, axis in enumerate("xyz"):
        vertex[axis] = points[:, k]
    for k, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colors[:, k]
    header = ("ply\nformat binary_little_endian 1.0\ncomment recon\n"
              f"element vertex {len(points)}\n"
              "property double x\nproperty double y\nproperty double z\n"
              "property uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n")
    with open(path, "wb") as f:
        f.write(header.encode("ascii"))
        f.write(vertex.tobytes())


def opencv_distortion(K: np.ndarray, image_size, proj_radial: float, center, scale: float,
                      metric_k1: float) -> tuple[float, float]:
    """OpenCV/COLMAP (k1, k2) closest to recon's model over the image.

    recon's model: x_n → d = x_n (1 + k1 |x_n|²) → u = K d (pixels) → the observed pixel m
    with u = c + (m - c)(1 + λ |m - c|² / scale²). Fitted: m ≈ K x_n (1 + k1' r² + k2' r⁴).
    """
    w, h = image_size
    g = np.stack(np.meshgrid(np.linspace(0, w - 1, 25), np.linspace(0, h - 1, 19)), -1).reshape(-1, 2)
    m = g  # observed pixels on a grid
    u = undistort_radial(m, proj_radial, np.asarray(center, float), scale) if center is not None else m
    d = (np.c_[u, np.ones(len(u))] @ np.linalg.inv(K).T)[:, :2]
    x = d.copy()
    for _ in range(20):  # invert d = x (1 + k1 |x|²)
        x = d / (1 + metric_k1 * np.sum(x**2, axis=1, keepdims=True))
    r2 = np.sum(x**2, axis=1)
    lin = (np.c_[x, np.ones(len(x))] @ K.T)[:, :2]
    A = np.concatenate([(x @ K[:2, :2].T) * r2[:, None], (x @ K[:2, :2].T) * (r2**2)[:, None]], axis=0)
    A = np.stack([A[: len(x)].reshape(-1), A[len(x):].reshape(-1)], axis=1)
    sol, *_ = np.linalg.lstsq(A, (m - lin).reshape(-1), rcond=None)
    return float(sol[0]), float(sol[1])


def to_colmap_model(K, rotations, translations, points, names, image_size, observations, colors, distortion):
    """recon's metric result as a pycolmap.Reconstruction (one OPENCV camera; skew dropped).

    K (3, 3); rotations (M, 3, 3), translations (M, 3) cam_from_world; points (N, 4);
    observations (M, N, 2) pixels (OpenCV convention; +0.5 for COLMAP's); colors (N, 3) uint8;
    distortion (k1, k2). Points carry their tracks.
    """
    import pycolmap

    k1, k2 = distortion
    w, h = image_size
    cam = pycolmap.Camera(
        model="OPENCV", width=int(w), height=int(h), camera_id=1,
        params=np.array([K[0, 0], K[1, 1], K[0, 2] + 0.5, K[1, 2] + 0.5, k1, k2, 0.0, 0.0]),
    )
    rec = pycolmap.Reconstruction()
    rec.add_camera_with_trivial_rig(cam)
    M, N = observations.shape[:2]
    index = -np.ones((M, N), int)
    for m, name in enumerate(names):
        seen = np.flatnonzero(np.isfinite(observations[m, :, 0]))
        index[m, seen] = np.arange(len(seen))
        im = pycolmap.Image(name=name, keypoints=observations[m, seen] + 0.5, camera_id=1, image_id=m + 1)
        Rt = np.c_[rotations[m], translations[m]]
        rec.add_image_with_trivial_frame(im, pycolmap.Rigid3d(Rt))
    for n in range(N):
        X = points[n]
        if abs(X[3]) < 1e-12:
            continue
        track = pycolmap.Track()
        for m in range(M):
            if index[m, n] >= 0:
                track.add_element(m + 1, int(index[m, n]))
        if track.length() >= 2:
            rec.add_point3D(X[:3] / X[3], track, colors[n])
    return rec
