"""A dense cloud against the true surfaces of a rendered scene: accuracy and completeness.

- *Accuracy*: the median distance of the dense points (in the truth's frame, after the
  similarity that maps recon's camera centres onto the true ones) to the nearest true surface.
- *Completeness*: the share of the true surface that two or more cameras see (inside their
  photos, unoccluded) lying within a distance of a dense point; for the objects' faces (the
  printed, textured ones; the table and the wall carry the same print stretched over metres,
  flat paint at the cameras' resolution but for a few strokes), for each surface, and for all.

Both are given as a share of the *scene extent*: the diagonal of the bounding box of the true
surface seen by two cameras or more. The surface is sampled on a grid of a thousandth of the
extent; visibility comes from casting rays at Open3D's ``RaycastingScene``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class TrueScene:
    """``quads`` {name: (Q, 4, 3)} the scene's surfaces (corners in order round each quad);
    the cameras: ``K`` (3, 3), radial ``k1`` (x_d = x_n (1 + k1 r²)), ``rotations`` (M, 3, 3)
    and ``translations`` (M, 3) cam_from_world, ``size`` (width, height)."""

    quads: dict
    K: np.ndarray
    k1: float
    rotations: np.ndarray
    translations: np.ndarray
    size: tuple


#: the surfaces of a rendered scene that are not objects (see the module docstring)
BACKGROUND = ("table", "wall")


def true_scene(ground_truth: dict, names: list | None = None) -> TrueScene:
    """The :class:`TrueScene` of a rendered scene's ground_truth.json (``names``: the cameras to
    use, in this order; default all)."""
    from .render import textured_surfaces

    cams = {c["name"]: c for c in ground_truth["cameras"]}
    names = names or list(cams)
    return TrueScene(textured_surfaces(ground_truth), np.array(ground_truth["K"], float),
                     float((ground_truth.get("distortion") or {}).get("k1", 0.0)),
                     np.array([cams[n]["cam_from_world_R"] for n in names], float),
                     np.array([cams[n]["cam_from_world_t"] for n in names], float),
                     tuple(ground_truth["image_size"]))


def _raycaster(quads: dict):
    import open3d as o3d

    q = np.concatenate(list(quads.values()))
    tri = np.concatenate([q[:, [0, 1, 2]], q[:, [0, 2, 3]]]).reshape(-1, 3).astype(np.float32)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(tri, np.arange(len(tri), dtype=np.uint32).reshape(-1, 3))
    return scene


def _project(ts: TrueScene, m: int, X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of X (N, 3) in the (distorted) photo of camera m, and their depth (N,);
    NaN pixels beyond the radius where barrel distortion (k1 < 0) turns back, 1 / √(3 |k1|),
    whose images would fold back into the photo."""
    y = X @ ts.rotations[m].T + ts.translations[m]
    with np.errstate(divide="ignore", invalid="ignore"):
        n = y[:, :2] / y[:, 2:]
    r2 = np.sum(n**2, axis=1, keepdims=True)
    d = n * (1 + ts.k1 * r2)
    if ts.k1 < 0:
        d[r2[:, 0] >= 1 / (3 * -ts.k1)] = np.nan
    return d @ ts.K[:2, :2].T + ts.K[:2, 2], y[:, 2]


def _visible(ts: TrueScene, scene, X: np.ndarray) -> np.ndarray:
    """(M, N) bool: X (N, 3) on the surfaces, inside photo m and not hidden from camera m."""
    import open3d as o3d

    w, h = ts.size
    out = np.zeros((len(ts.rotations), len(X)), bool)
    for m in range(len(ts.rotations)):
        px, z = _project(ts, m, X)
        inside = (z > 0) & (px[:, 0] >= 0) & (px[:, 0] <= w - 1) & (px[:, 1] >= 0) & (px[:, 1] <= h - 1)
        idx = np.flatnonzero(inside)
        C = -ts.rotations[m].T @ ts.translations[m]
        ray = X[idx] - C
        dist = np.linalg.norm(ray, axis=1)
        rays = np.c_[np.broadcast_to(C, ray.shape), ray / dist[:, None]].astype(np.float32)
        hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
        out[m, idx] = hit >= dist * (1 - 1e-4) - 1e-6
    return out


def _samples(quads: dict, lo: np.ndarray, hi: np.ndarray, spacing: float) -> np.ndarray:
    """Points (N, 3) on a grid of ``spacing`` over every quad (a parallelogram from its first
    corner along its two edges), inside the box [lo, hi]."""
    out = []
    for q in np.concatenate(list(quads.values())):
        e1, e2 = q[1] - q[0], q[3] - q[0]
        n1, n2 = (max(1, int(np.ceil(np.linalg.norm(e) / spacing))) for e in (e1, e2))
        a, b = np.meshgrid((np.arange(n1) + 0.5) / n1, (np.arange(n2) + 0.5) / n2)
        X = q[0] + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2
        out.append(X[np.all((X >= lo) & (X <= hi), axis=1)])
    return np.concatenate(out)


#: the first, coarse sampling (a share of the largest quad's diagonal) that finds the region the
#: cameras see; the second samples that region at a thousandth of its extent
COARSE_SHARE = 1 / 400
FINE_SHARE = 1 / 1000


def visible_surface(ts: TrueScene) -> tuple[np.ndarray, np.ndarray, float]:
    """Samples (N, 3) of the true surface that two or more cameras see, the name of the
    surface each lies on (N,) str, and the scene extent (the diagonal of their bounding box)."""
    scene = _raycaster(ts.quads)
    q = np.concatenate(list(ts.quads.values())).reshape(-1, 3)
    big = float(np.linalg.norm(q.max(0) - q.min(0)))
    X = _samples(ts.quads, q.min(0), q.max(0), big * COARSE_SHARE)
    X = X[_visible(ts, scene, X).sum(0) >= 2]
    lo, hi = X.min(0), X.max(0)
    pad = (hi - lo) * 0.02 + big * COARSE_SHARE
    spacing = float(np.linalg.norm(hi - lo)) * FINE_SHARE
    Xs, on = [], []
    for name, quads in ts.quads.items():
        Xn = _samples({name: quads}, lo - pad, hi + pad, spacing)
        Xn = Xn[_visible(ts, scene, Xn).sum(0) >= 2]
        Xs.append(Xn)
        on += [name] * len(Xn)
    X = np.concatenate(Xs)
    return X, np.array(on), float(np.linalg.norm(X.max(0) - X.min(0)))


#: completeness counts the true surface within this share of the extent of a dense point (and,
#: the stricter figure, within a quarter of it)
COMPLETENESS_SHARE = 0.01


def dense_against_truth(points: np.ndarray, ts: TrueScene, surface: tuple | None = None) -> dict:
    """Accuracy and completeness of ``points`` (N, 3), already in the truth's frame.

    Returns {"extent", "median_distance", "accuracy_rel" (median distance / extent),
    "distance_p90", "completeness" (share of the objects' visible faces within
    ``COMPLETENESS_SHARE`` × extent of a point), "completeness_strict" (the same within a
    quarter of that), "completeness_all" (all of the visible surface, the table's flat paint
    too), "completeness_of" {surface name: share}, "num_samples"}. ``surface``: what
    :func:`visible_surface` gives for ``ts``, when already known.
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(1, user_api="blas"):  # skinny products, as in recon.photos.dense.dense_cloud
        return _against_truth(points, ts, surface or visible_surface(ts))


def _against_truth(points: np.ndarray, ts: TrueScene, surface: tuple) -> dict:
    import open3d as o3d
    from scipy.spatial import cKDTree

    dist = _raycaster(ts.quads).compute_distance(o3d.core.Tensor(np.asarray(points, np.float32))).numpy()
    X, on, extent = surface
    tree = cKDTree(points)
    near, _ = tree.query(X, distance_upper_bound=COMPLETENESS_SHARE * extent)
    strict, _ = tree.query(X, distance_upper_bound=COMPLETENESS_SHARE * extent / 4)
    covered, covered_strict = np.isfinite(near), np.isfinite(strict)
    objects = ~np.isin(on, BACKGROUND)
    return {
        "extent": extent, "median_distance": float(np.median(dist)), "accuracy_rel": float(np.median(dist) / extent),
        "distance_p90": float(np.percentile(dist, 90)),
        "completeness": float(covered[objects].mean()) if objects.any() else None,
        "completeness_strict": float(covered_strict[objects].mean()) if objects.any() else None,
        "completeness_all": float(covered.mean()),
        "completeness_of": {n: float(covered[on == n].mean()) for n in ts.quads if (on == n).any()},
        "num_samples": int(len(X)),
    }


def dense_accuracy(ground_truth: dict, names: list, rotations: np.ndarray, translations: np.ndarray,
                   points: np.ndarray) -> dict | None:
    """:func:`dense_against_truth` of recon's dense ``points`` (N, 3) in recon's frame, moved into
    the truth's by the similarity that takes recon's camera centres (cam_from_world rotations
    (M, 3, 3), translations (M, 3) of views ``names``) onto the true ones (as report.json's
    ground-truth comparison aligns them). None when fewer than three of the views have a true
    camera, or the truth lists no surfaces."""
    from .compare import similarity_from_points

    true = {c["name"] for c in ground_truth.get("cameras", [])}
    common = [m for m, n in enumerate(names) if n in true]
    if len(common) < 3 or not any(k.endswith("_corners") for k in ground_truth):
        return None
    ts = true_scene(ground_truth, [names[m] for m in common])
    C = -np.einsum("mji,mj->mi", rotations[common], translations[common])
    C_true = -np.einsum("mji,mj->mi", ts.rotations, ts.translations)
    s, Q, q = similarity_from_points(C, C_true)
    return {**dense_against_truth(s * np.asarray(points) @ Q.T + q, ts), "scale": s}
