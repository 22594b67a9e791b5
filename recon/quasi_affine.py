"""Quasi-affine stratum: the cheiral inequalities as a linear programme (H&Z §21.6–21.7).

A projective reconstruction is quasi-affine when the plane at infinity does not cut the convex
hull of the points (and camera centres). After fixing the signs of cameras and points so that
every projective depth is positive, any plane v with vᵀX_j > 0 for every point and vᵀC_i of one
sign for every camera centre may serve as the plane at infinity; the projective map whose last
row is vᵀ takes the reconstruction to a quasi-affine one.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linprog

from .errors import ReconError
from .linalg import camera_centers, orthogonal_complement, unit_rows
from .types import ProjectiveReconstruction, QuasiAffineReconstruction


def projective_depths(cameras: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Third coordinate of P_i X_j: cameras (M, 3, 4), points (N, 4) -> (M, N)."""
    return np.einsum("mj,nj->mn", cameras[:, 2, :], points)


def fix_signs(depths: np.ndarray, seen: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Signs of cameras (M,) and points (N,) making the observed depths positive.

    Propagates over the bipartite visibility graph from camera 0 (positive): a camera of known
    sign fixes the sign of every point it sees, and a point every camera that sees it, each
    decided by the majority of the already-signed neighbours. Exact when a consistent pattern
    exists; points not connected to camera 0 stay positive.

    Parameters
    ----------
    depths : (M, N)
    seen : (M, N) bool

    Returns
    -------
    camera_signs (M,), point_signs (N,), violations (number of observed depths still <= 0)
    """
    M, N = depths.shape
    sd = np.sign(depths) * seen
    cam = np.zeros(M)
    pts = np.zeros(N)
    cam[0] = 1.0
    while True:
        new_pts = (pts == 0) & ((seen & (cam[:, None] != 0)).any(axis=0))
        if new_pts.any():
            v = np.sign(cam @ sd)[new_pts]
            pts[new_pts] = np.where(v == 0, 1.0, v)
        new_cams = (cam == 0) & ((seen & (pts[None, :] != 0)).any(axis=1))
        if new_cams.any():
            v = np.sign(sd @ pts)[new_cams]
            cam[new_cams] = np.where(v == 0, 1.0, v)
        if not new_pts.any() and not new_cams.any():
            break
    cam[cam == 0] = 1.0
    pts[pts == 0] = 1.0
    violations = int(np.sum((cam[:, None] * pts[None, :] * depths <= 0) & seen))
    return cam, pts, violations


def cheiral_plane(
    points: np.ndarray, centers: np.ndarray | None
) -> tuple[np.ndarray, float, int]:
    """Plane v (4,) with max margin δ: vᵀX_j >= δ, and ε vᵀC_i >= δ for one sign ε.

    Parameters
    ----------
    points : (N, 4)
        Sign-corrected homogeneous points.
    centers : (M, 4) or None
        Oriented camera centres (:func:`recon.linalg.camera_centers`); None for points only.

    Returns
    -------
    v (4,), margin δ, ε (+1 or -1; +1 when centres are None). δ <= 0 means infeasible.
    """
    X = unit_rows(points)
    best = (np.zeros(4), -np.inf, 1)
    for eps in ((1, -1) if centers is not None else (1,)):
        rows = X if centers is None else np.vstack([X, eps * unit_rows(centers)])
        A_ub = np.hstack([-rows, np.ones((len(rows), 1))])
        res = linprog(
            c=np.array([0, 0, 0, 0, -1.0]),
            A_ub=A_ub,
            b_ub=np.zeros(len(rows)),
            bounds=[(-1, 1)] * 4 + [(None, 1)],
            method="highs",
        )
        if res.status == 0 and -res.fun > best[1]:
            best = (res.x[:4], -res.fun, eps)
    return best


def _points_off_any_plane(points: np.ndarray, margin: float = 1e-3) -> np.ndarray:
    """Indices of the fewest points (N, 4) to drop so that a plane has all others on one side.

    L1 relaxation: minimise the total slack ξ with X̂_jᵀ v >= margin - ξ_j, |v| <= 1.
    """
    X = unit_rows(points)
    n = len(X)
    A_ub = np.hstack([-X, -np.eye(n)])
    res = linprog(
        c=np.concatenate([np.zeros(4), np.ones(n)]), A_ub=A_ub, b_ub=-margin * np.ones(n),
        bounds=[(-1, 1)] * 4 + [(0, None)] * n, method="highs",
    )
    if res.status != 0:
        return np.zeros(0, int)
    return np.flatnonzero(res.x[4:] > 1e-9)


def quasi_affine_from_projective(
    rec: ProjectiveReconstruction,
    observations: np.ndarray,
    *,
    at_infinity: np.ndarray | None = None,
    include_cameras: bool = True,
    margin_tol: float = 1e-9,
    max_outlier_fraction: float = 0.0,
) -> QuasiAffineReconstruction:
    """Upgrade a projective reconstruction to a quasi-affine one.

    Parameters
    ----------
    rec : ProjectiveReconstruction
    observations : (M, N, 2)
        The observations it was made from (NaN where not seen).
    at_infinity : (N,) bool, optional
        Points known to lie on the plane at infinity; they take no part in the inequalities.
    max_outlier_fraction : float
        Up to this fraction of the points may have depths no sign pattern makes positive
        (outlier tracks): they are kept but left out of the inequalities and listed in
        ``outliers``. Above it, the data are refused.
    include_cameras : bool
        Keep the camera centres on the same side too (falls back to points only, with
        ``cameras_in_hull=False``, when that is infeasible).

    Returns
    -------
    QuasiAffineReconstruction
        Finite points have a positive last coordinate; cameras have det of their left 3×3
        block positive; camera 0 is [I | 0] again.

    Raises
    ------
    ReconError
        ``cheirality_infeasible``: no sign pattern or no plane satisfies the inequalities,
        which means inconsistent data (outliers, points behind cameras).
    """
    M, N = observations.shape[:2]
    given_inf = np.zeros(N, bool) if at_infinity is None else np.asarray(at_infinity, bool)
    cams, X, inf = _signed(rec, observations, given_inf, max_outlier_fraction)
    v, margin, in_hull, inf = _cheiral_plane_or_refuse(cams, X, inf, include_cameras=include_cameras,
                                                       margin_tol=margin_tol, max_outlier_fraction=max_outlier_fraction)
    H = np.vstack([orthogonal_complement(v[None])[0].T, v[None]])  # last row v
    Hinv = np.linalg.inv(H)
    cams_q = cams @ Hinv
    X_q = X @ H.T
    if np.sum(np.linalg.det(cams_q[:, :, :3]) < 0) > M / 2:
        flip = np.diag([-1.0, 1, 1, 1])
        H = flip @ H
        cams_q = cams_q @ flip
        X_q = X_q @ flip
    outliers = np.flatnonzero(inf & ~given_inf)
    H, cams_q, X_q = _camera0_affine_gauge(H, cams_q, X_q, ~given_inf, outliers)
    return QuasiAffineReconstruction(
        cameras=cams_q,
        points=X_q,
        normalized_from_pixel=rec.normalized_from_pixel,
        quasi_affine_from_projective=H,
        margin=float(margin),
        cameras_in_hull=in_hull,
        outliers=outliers,
    )


def _signed(rec: ProjectiveReconstruction, observations: np.ndarray, inf: np.ndarray,
            max_outlier_fraction: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Cameras (M, 3, 4) and points (N, 4) with signs that put every observed depth positive,
    and the columns (N,) left out of the inequalities: ``inf`` and the outlier points no sign
    pattern puts in front (up to ``max_outlier_fraction`` of them, else refused)."""
    seen = np.all(np.isfinite(observations), axis=-1) & ~inf[None]
    depths = projective_depths(rec.cameras, rec.points)
    cam_s, pt_s, violations = fix_signs(depths, seen)
    bad = np.any((cam_s[:, None] * pt_s[None, :] * depths <= 0) & seen, axis=0)
    if violations and bad.sum() <= max_outlier_fraction * (~inf).sum():
        violations = 0
    if max_outlier_fraction > 0:
        # not reconstructed from two views (the projective stage dropped their other observations):
        # not trusted, but not evidence of inconsistent data either
        bad |= ~inf & (seen.sum(axis=0) < 2)
    if violations:
        raise ReconError(
            "cheirality_infeasible",
            f"{violations} observation(s) cannot be put in front of their camera by any choice of "
            "signs: the tracks contain outliers or points behind a camera; clean them and retry.",
        )
    return rec.cameras * cam_s[:, None, None], rec.points * pt_s[:, None], inf | bad


def _cheiral_plane_or_refuse(cams: np.ndarray, X: np.ndarray, inf: np.ndarray, *, include_cameras: bool,
                             margin_tol: float, max_outlier_fraction: float) -> tuple:
    """The plane v (4,) of largest margin with the finite points (and, when feasible, the
    camera centres) on one side; failing that, without up to ``max_outlier_fraction`` of the
    points (L1 relaxation); refused when none leaves a margin. Returns v, the margin, whether
    the cameras are on that side, and the columns (N,) left out."""
    finite = ~inf
    centers = camera_centers(cams) if include_cameras else None
    v, margin, eps = cheiral_plane(X[finite], centers)
    in_hull = include_cameras
    if margin <= margin_tol and include_cameras:
        v, margin, eps = cheiral_plane(X[finite], None)
        in_hull = False
    if margin <= margin_tol and max_outlier_fraction > 0:
        extra = _points_off_any_plane(X[finite])
        if 0 < len(extra) <= max_outlier_fraction * finite.sum():
            idx = np.flatnonzero(finite)[extra]
            inf = inf.copy()
            inf[idx] = True
            finite = ~inf
            v, margin, eps = cheiral_plane(X[finite], None)
            in_hull = False
    if margin <= margin_tol:
        raise ReconError(
            "cheirality_infeasible",
            "No plane leaves all reconstructed points on one side (the cheiral inequalities are "
            "infeasible): the tracks are inconsistent; remove outliers and retry.",
        )
    return v, margin, in_hull, inf


def _camera0_affine_gauge(H: np.ndarray, cams_q: np.ndarray, X_q: np.ndarray, finite: np.ndarray,
                          outliers: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Back to camera 0 = [I | 0] with an affine map, which keeps the plane at infinity: H
    (4, 4), cameras (M, 3, 4) and points (N, 4) with finite ones (and the ``outliers``, finite
    points all the same) of last entry 1."""
    G = np.eye(4)
    G[:3, :3] = cams_q[0, :, :3]
    G[:3, 3] = cams_q[0, :, 3]
    scale = np.cbrt(np.linalg.det(G[:3, :3]))
    G[:3] /= scale
    cams_q = cams_q @ np.linalg.inv(G) / scale
    cams_q[0] = np.eye(3, 4)
    X_q = X_q @ G.T
    H = G @ H
    X_q = X_q / np.where(finite, X_q[:, 3], np.linalg.norm(X_q, axis=1))[:, None]
    X_q[outliers] = X_q[outliers] / np.where(np.abs(X_q[outliers, 3:]) > 1e-12, X_q[outliers, 3:], 1.0)
    return H, cams_q, X_q
