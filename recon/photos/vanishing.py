"""The ``vanishing`` scenario: three vanishing directions (a building's edges) and four tracks.

The user draws two or more line segments along each of three directions in every image
(``lines`` in labels.json), or leaves them out and recon finds them (:mod:`recon.photos.lines`). Each direction's vanishing point in an image is the weighted least-squares
intersection of its segments (each line weighed by its σ at the point), with a covariance from the segments' lengths and distances (the
metric adjustment weighs it against the keypoints' noise). The three vanishing points V_1..V_3 are points at infinity seen in
the images; with two pairs of ordinary tracks (p4 ↔ p6, p5 ↔ p7) they make the five
correspondences 𝒳 = {V1, V2, V3, p4, p5} ↔ 𝒴 = {V1, V2, V3, p6, p7} (DESIGN.md §1). The 3-D
homography of five pairs fixes V1..V3, so it fixes the plane through them: the plane at
infinity, whichever ordinary tracks are chosen (the engine's rule ``contains_points_at_infinity``).

Lens distortion: a radial model would move a vanishing point far outside the image arbitrarily,
so the lines are undistorted instead (with λ of the tracks alone, about the image centre) and
their vanishing points enter the engine as observations free of distortion
(``stratified_reconstruction(undistorted=...)``); k1 is refined on the tracks.
"""

from __future__ import annotations

import numpy as np

from ..errors import ReconError
from .labels import Labels

#: how far (px, per coordinate) a drawn segment's end points are taken to be off the true edge,
#: unless labels.json says (``line_sigma_px``)
LINE_ENDPOINT_SIGMA_PX = 0.5


def vanishing_point(segments: np.ndarray, weighted: bool = False) -> np.ndarray:
    """Least-squares intersection (3,) homogeneous, unit norm, of line segments (S, 4) as
    (x1, y1, x2, y2) pixels: the null vector of the stacked unit line normals (conditioned by
    the segments' centroid and spread).

    ``weighted``: each line's residual is then divided by its standard deviation at the point
    (:func:`vanishing_point_covariance`'s model: a short segment far from the point counts
    less), re-weighted three times from the unweighted start. For many segments of mixed
    lengths (detected ones) this is the maximum-likelihood point."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    if len(seg) < 2:
        raise ReconError("too_few_lines", "A vanishing point needs two or more line segments.")
    pts = seg.reshape(-1, 2)
    c = pts.mean(0)
    s = np.sqrt(2) / max(np.mean(np.linalg.norm(pts - c, axis=1)), 1e-12)
    T = np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])
    a = np.c_[seg[:, :2], np.ones(len(seg))] @ T.T
    b = np.c_[seg[:, 2:], np.ones(len(seg))] @ T.T
    L = np.cross(a, b)
    L /= np.linalg.norm(L[:, :2], axis=1, keepdims=True)
    v = np.linalg.svd(L)[2][-1]
    if weighted:
        mid, d = 0.5 * (a + b)[:, :2], (b - a)[:, :2]
        length2 = np.sum(d**2, axis=1)
        for _ in range(3):
            if abs(v[2]) < 1e-12:
                break  # parallel in the image: no distance to weigh by
            D2 = np.einsum("si,si->s", v[:2] / v[2] - mid, d) ** 2 / length2
            v = np.linalg.svd(L / np.sqrt(0.5 + 2.0 * D2 / length2)[:, None])[2][-1]
    v = np.linalg.solve(T, v)
    return v / np.linalg.norm(v)


def vanishing_point_covariance(segments: np.ndarray, point: np.ndarray,
                               endpoint_sigma: float = LINE_ENDPOINT_SIGMA_PX) -> np.ndarray:
    """Covariance (2, 2), pixels², of the vanishing point ``point`` (2,) of segments (S, 4) whose
    end points are off the true edge by independent errors of ``endpoint_sigma`` px per coordinate.

    A segment of length ℓ then has a line whose offset normal to itself, at a distance D along
    it from the segment's midpoint, has variance σ² (1/2 + 2 D² / ℓ²): the midpoint's error
    plus the angle's, D times larger. The point is where the lines meet in least squares; its
    information is Σ n nᵀ / var, n the unit normals, each var taken at the point. Far outside
    the image this is tens to thousands of px along the lines' direction and a few across.
    """
    seg = np.asarray(segments, float).reshape(-1, 4)
    a, b = seg[:, :2], seg[:, 2:]
    d = b - a
    length = np.linalg.norm(d, axis=1)
    u = d / length[:, None]
    n = np.c_[-u[:, 1], u[:, 0]]
    D = np.einsum("si,si->s", np.asarray(point, float) - 0.5 * (a + b), u)
    var = endpoint_sigma**2 * (0.5 + 2.0 * D**2 / length**2)
    info = np.einsum("si,sj,s->ij", n, n, 1.0 / var)
    return np.linalg.inv(info)


def vanishing_observations(labels: Labels, names: list[str], undistort=None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 2) pixels of the three vanishing points in each image (:func:`vanishing_point`,
    weighted), NaN where the image has no lines for a direction, and their covariances (M, 3, 2, 2) (:func:`vanishing_point_covariance`,
    NaN where there is no point; end points off by ``labels.line_sigma_px``). A vanishing point at infinity in the image (parallel
    segments) is refused: recon works with finite image points. ``undistort`` (pixels (..., 2)
    -> (..., 2)), when given, takes the segments' end points out of the lens's distortion
    first: a straight edge is straight between its undistorted end points."""
    obs = np.full((len(names), 3, 2), np.nan)
    cov = np.full((len(names), 3, 2, 2), np.nan)
    view = {n: m for m, n in enumerate(names)}
    for name, dirs in labels.lines.items():
        for k, seg in enumerate(dirs):
            if len(seg) == 0:
                continue
            if undistort is not None:
                seg = undistort(np.asarray(seg, float).reshape(-1, 2)).reshape(-1, 4)
            v = vanishing_point(seg, weighted=True)
            if abs(v[2]) < 1e-9:
                raise ReconError(
                    "vanishing_point_at_infinity",
                    f"labels.json: the lines of direction {k + 1} in {name} are parallel in the image; "
                    "photograph that direction in perspective (not face-on).",
                )
            obs[view[name], k] = v[:2] / v[2]
            cov[view[name], k] = vanishing_point_covariance(seg, v[:2] / v[2], labels.line_sigma_px)
    seen = np.isfinite(obs[..., 0]).sum(axis=0)
    if (seen < 2).any():
        k = int(np.argmin(seen))
        raise ReconError(
            "too_few_lines",
            f"Direction {k + 1} has lines in {int(seen[k])} image(s); draw two or more segments per "
            "direction in at least two images (better: in all).",
        )
    return obs, cov


def ordinary_tracks(observations: np.ndarray, k: int = 4, image_size: tuple | None = None,
                    inner: float = 0.8) -> np.ndarray:
    """``k`` tracks (indices) for the ordinary points: among those seen in the most views, far
    apart in the first image that sees them all (farthest-point sampling, deterministic). With
    ``image_size`` (width, height), tracks seen outside the central ``inner`` of the image (by
    width and height) are left out while enough remain: farthest-point sampling otherwise goes
    for the corners, where the lens bends most and a track is likeliest to be an outlier."""
    seen = np.isfinite(observations[..., 0])
    if image_size is not None:
        w, h = image_size
        lo, hi = (1 - inner) / 2 * np.array([w, h]), (1 + inner) / 2 * np.array([w, h])
        with np.errstate(invalid="ignore"):
            out = (seen & ((observations < lo) | (observations > hi)).any(axis=-1)).any(axis=0)
        central = seen & ~out[None]
        if (central.sum(axis=0) == central.sum(axis=0).max()).sum() >= 4 * k:
            seen = central
    count = seen.sum(axis=0)
    best = np.flatnonzero(count == count.max())
    if len(best) < k:
        best = np.argsort(-count)[: max(k, 4 * k)]
    m = int(np.argmax(seen[:, best].all(axis=1))) if seen[:, best].all(axis=1).any() else 0
    cand = best[seen[m, best]]
    if len(cand) < k:
        raise ReconError("too_few_tracks", f"Only {len(cand)} tracks are seen in enough views; recon needs {k}.")
    x = observations[m, cand]
    chosen = [int(np.argmax(np.linalg.norm(x - x.mean(0), axis=1)))]
    while len(chosen) < k:
        d = np.min(np.linalg.norm(x[:, None] - x[chosen][None], axis=-1), axis=1)
        chosen.append(int(np.argmax(d)))
    return cand[chosen]
