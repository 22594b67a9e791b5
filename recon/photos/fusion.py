"""Depth maps to one cloud: keep what two or more depth maps agree on, then Open3D's voxel
down-sampling, statistical outlier removal and normals; optionally a Poisson mesh.

The depth maps wait on disk (:class:`DepthMapStore`), one pair's map written as it is made, so
that a scene of many pairs holds two maps in memory at a time, not all of them. A pixel of one
map is confirmed by another map when it projects into that map's image at the depth that map
saw there (within what one pixel of disparity means at that depth) with a normal that agrees.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from .stereo import DepthMap


@dataclass(frozen=True)
class Cloud:
    """Points (N, 3), colors (N, 3) uint8 RGB, normals (N, 3) unit; ``diagnostics`` for
    report.json."""

    points: np.ndarray
    colors: np.ndarray
    normals: np.ndarray
    diagnostics: dict


@dataclass(frozen=True, kw_only=True)
class FusionSettings:
    """How depth maps are fused: ``min_maps`` depth maps (the pixel's own included) must agree,
    within ``disparity_tol_px`` of disparity and ``normal_tol_deg`` of normal; ``voxel`` the
    down-sampling size (scene units); the statistical outlier removal's ``outlier_neighbors``
    and ``outlier_std_ratio``."""

    voxel: float
    min_maps: int = 2
    disparity_tol_px: float = 1.0
    normal_tol_deg: float = 30.0
    outlier_neighbors: int = 20
    outlier_std_ratio: float = 2.0


class DepthMapStore:
    """Depth maps (:class:`~recon.photos.stereo.DepthMap`) in a folder: ``add`` writes one
    with its normals, ``load`` reads one back (the arrays memory-mapped)."""

    def __init__(self, folder: str):
        self.folder = folder
        self.cameras: list[tuple] = []  # (K, R, t, focal_baseline, views, (width, height)) per map
        os.makedirs(folder, exist_ok=True)

    def __len__(self) -> int:
        return len(self.cameras)

    def _path(self, i: int, what: str) -> str:
        return os.path.join(self.folder, f"{i:04d}_{what}.npy")

    def add(self, dm: DepthMap) -> None:
        i = len(self.cameras)
        np.save(self._path(i, "depth"), dm.depth)
        np.save(self._path(i, "colors"), dm.colors)
        np.save(self._path(i, "normals"), depth_normals(dm.depth, dm.K).astype(np.float16))
        self.cameras.append((dm.K, dm.R, dm.t, dm.focal_baseline, dm.views, dm.depth.shape[::-1]))

    def load(self, i: int) -> tuple[DepthMap, np.ndarray]:
        """The i-th map and its normals (H, W, 3) in its camera's frame (float16, NaN where
        unknown)."""
        K, R, t, fb, views, _ = self.cameras[i]
        depth = np.load(self._path(i, "depth"), mmap_mode="r")
        colors = np.load(self._path(i, "colors"), mmap_mode="r")
        return DepthMap(depth, colors, K, R, t, fb, views), np.load(self._path(i, "normals"), mmap_mode="r")


def camera_points(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W, 3) points in the camera frame of a pinhole K (3, 3, no skew) seeing ``depth``
    (H, W) along its axis (NaN stays NaN)."""
    h, w = depth.shape
    u, v = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    z = np.asarray(depth, np.float32)
    x = (u - K[0, 2]) / K[0, 0] * z
    y = (v - K[1, 2]) / K[1, 1] * z
    return np.stack([x, y, z], -1)


#: normals from differences over this many pixels either side (one pixel's would be noise)
NORMAL_STEP = 2


def depth_normals(depth: np.ndarray, K: np.ndarray, step: int = NORMAL_STEP) -> np.ndarray:
    """Unit normals (H, W, 3) of a depth map (H, W) of camera K (3, 3), in its frame, facing
    the camera; NaN where a neighbour ``step`` pixels away is unknown."""
    P = camera_points(depth, K)
    n = np.full(P.shape, np.nan, np.float32)
    s = step
    du = P[s:-s, 2 * s:] - P[s:-s, : -2 * s]
    dv = P[2 * s:, s:-s] - P[: -2 * s, s:-s]
    c = np.cross(du, dv)
    with np.errstate(invalid="ignore", divide="ignore"):
        c /= np.linalg.norm(c, axis=-1, keepdims=True)
        c *= -np.sign(np.sum(c * P[s:-s, s:-s], axis=-1, keepdims=True))  # towards the camera
    n[s:-s, s:-s] = c
    return n


def _agreement(X: np.ndarray, n: np.ndarray, other: DepthMap, other_normals: np.ndarray,
               settings: FusionSettings) -> np.ndarray:
    """(N,) bool: world points X (N, 3) with world normals n (N, 3) that ``other`` saw at the
    same depth (within ``settings.disparity_tol_px`` of its disparity) and orientation."""
    y = X @ other.R.T + other.t
    z = y[:, 2]
    h, w = other.depth.shape
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.round(other.K[0, 0] * y[:, 0] / z + other.K[0, 2])
        v = np.round(other.K[1, 1] * y[:, 1] / z + other.K[1, 2])
    inside = (z > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    ok = np.zeros(len(X), bool)
    idx = np.flatnonzero(inside)
    ui, vi = u[idx].astype(int), v[idx].astype(int)
    d = np.asarray(other.depth[vi, ui], np.float64)
    tol = settings.disparity_tol_px * d * d / other.focal_baseline  # δz = z² δd / (f B)
    nj = np.asarray(other_normals[vi, ui], np.float64) @ other.R  # its normals in the world
    cos = np.sum(nj * n[idx], axis=1)
    with np.errstate(invalid="ignore"):
        ok[idx] = (np.abs(z[idx] - d) <= tol) & (cos >= np.cos(np.radians(settings.normal_tol_deg)))
    return ok


#: a map is compared with another only when this many of its points, evenly drawn, show that
#: the other's camera sees some of them (so that many views do not cost every map against every one)
PROBE_POINTS = 2000


def _sees(camera: tuple, X: np.ndarray, share: float = 0.01) -> bool:
    """Whether at least ``share`` of the points X (N, 3) fall in front of a stored map's camera
    and inside its image (``camera`` as :attr:`DepthMapStore.cameras` holds it)."""
    K, R, t, _, _, (w, h) = camera
    if not len(X):
        return False
    y = X @ R.T + t
    with np.errstate(divide="ignore", invalid="ignore"):
        u, v = K[0, 0] * y[:, 0] / y[:, 2] + K[0, 2], K[1, 1] * y[:, 1] / y[:, 2] + K[1, 2]
    return bool(np.mean((y[:, 2] > 0) & (u >= 0) & (u < w) & (v >= 0) & (v < h)) >= share)


def confirmed_points(store: DepthMapStore, i: int, settings: FusionSettings) -> tuple[np.ndarray, ...]:
    """The points of map ``i`` that ``settings.min_maps - 1`` other maps of ``store`` confirm:
    world points (K, 3), colours (K, 3) uint8, world normals (K, 3), and the number of its
    pixels with a depth (for the diagnostics)."""
    dm, normals = store.load(i)
    P = camera_points(dm.depth, dm.K)
    valid = np.isfinite(P[..., 2]) & np.isfinite(normals[..., 0])
    X = (P[valid].astype(np.float64) - dm.t) @ dm.R
    n = np.asarray(normals[valid], np.float64) @ dm.R
    votes = np.zeros(len(X), np.int32)
    probe = X[:: max(1, len(X) // PROBE_POINTS)]
    for j in range(len(store)):
        if j != i and _sees(store.cameras[j], probe):
            other, other_normals = store.load(j)
            votes += _agreement(X, n, other, other_normals, settings)
    keep = votes >= settings.min_maps - 1
    return X[keep], np.asarray(dm.colors)[valid][keep], n[keep], int(valid.sum())


def open3d_cloud(points: np.ndarray, colors: np.ndarray, normals: np.ndarray):
    """An open3d.geometry.PointCloud of points (N, 3), colours (N, 3) uint8, normals (N, 3)."""
    import open3d as o3d

    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(np.asarray(points, np.float64))
    pcd.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64) / 255.0)
    pcd.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pcd


def fuse(store: DepthMapStore, settings: FusionSettings, progress=None) -> Cloud:
    """The maps of ``store`` fused into one cloud: each map's confirmed points
    (:func:`confirmed_points`), voxel down-sampled map by map (what is kept stays bounded by the
    surface's area, not the pixels) and then together (positions, colours and normals averaged
    per voxel), statistical outliers removed, normals re-estimated from the neighbours and
    turned to the side the depth maps saw. ``progress(text)`` hears of every map."""
    parts, diag = [], []
    for i in range(len(store)):
        X, c, n, seen = confirmed_points(store, i, settings)
        parts.append(open3d_cloud(X, c, n).voxel_down_sample(settings.voxel))
        diag.append({"pixels_with_depth": seen, "confirmed": int(len(X))})
        if progress:
            progress(f"fusion: depth map {i + 1}/{len(store)}: {len(X)} of {seen} points confirmed by "
                     f"{settings.min_maps - 1} other map(s) or more")
    pcd = parts[0]
    for p in parts[1:]:
        pcd += p
    pcd = pcd.voxel_down_sample(settings.voxel)
    before = len(pcd.points)
    if before > settings.outlier_neighbors:
        pcd, _ = pcd.remove_statistical_outlier(settings.outlier_neighbors, settings.outlier_std_ratio)
    _estimate_normals(pcd, settings.voxel)
    return Cloud(np.asarray(pcd.points), np.round(np.asarray(pcd.colors) * 255).astype(np.uint8),
                 np.asarray(pcd.normals), {"depth_maps": diag, "voxel_points": before,
                                           "outliers_removed": before - len(pcd.points)})


def _estimate_normals(pcd, voxel: float) -> None:
    """Normals from the neighbours within a few voxels; Open3D turns each to the side of the
    normal the point already has (the depth maps' average), so they face the cameras."""
    import open3d as o3d

    if len(pcd.points) >= 3:
        pcd.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=4 * voxel, max_nn=30))
        pcd.normalize_normals()


#: Poisson vertices supported by fewer points than this share of them are trimmed
MESH_TRIM_QUANTILE = 0.05


def poisson_mesh(cloud: Cloud, depth: int = 10):
    """Open3D's screened Poisson surface of ``cloud`` (octree ``depth``), trimmed: the
    vertices of least density (``MESH_TRIM_QUANTILE``, where the surface was extrapolated over
    holes) dropped, and what lies outside the cloud's bounding box cut. Returns an
    open3d.geometry.TriangleMesh with vertex colours."""
    import open3d as o3d

    pcd = open3d_cloud(cloud.points, cloud.colors, cloud.normals)
    mesh, density = o3d.geometry.TriangleMesh.create_from_point_cloud_poisson(pcd, depth=depth)
    density = np.asarray(density)
    mesh.remove_vertices_by_mask(density < np.quantile(density, MESH_TRIM_QUANTILE))
    mesh = mesh.crop(pcd.get_axis_aligned_bounding_box())
    mesh.remove_unreferenced_vertices()
    mesh.compute_vertex_normals()
    return mesh
