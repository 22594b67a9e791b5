"""Affine stratum from affine point correspondences [ZWH05 §4].

Two groups of reconstructed points with Y_j = A X_j for an unknown 3-D affine map A are related
in the quasi-affine frame by a 4×4 homography Ĥ_P = μ H⁻¹ A H (:mod:`recon.homography3d`), whose
transpose has the plane at infinity as an eigenvector (:mod:`recon.plane_at_infinity`). This
module cleans the pairs, refuses groups on one plane, and upgrades the frame to an affine one.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .errors import ReconError
from .homography3d import (
    homography3d_dlt, homography3d_ransac, normalize_homography3d, pair_reprojection_errors, refine_homography3d,
)
from .linalg import homogeneous, normalizing_transform_3d, ransac_iterations, unit_rows
from .plane_at_infinity import plane_at_infinity_from_homography3d
from .types import AffineReconstruction, QuasiAffineReconstruction


def affine_from_quasi_affine(
    rec: QuasiAffineReconstruction,
    observations: np.ndarray,
    correspondences: np.ndarray,
    *,
    at_infinity: np.ndarray | None = None,
    rng: np.random.Generator,
    pair_threshold: float = 3.0,
    intrinsics: str = "general",
    max_refine_pairs: int = 2000,
    similarity: bool = False,
) -> tuple[AffineReconstruction, dict]:
    """Affine reconstruction from affine point correspondences.

    Parameters
    ----------
    rec : QuasiAffineReconstruction
    observations : (M, N, 2) pixels, NaN where not seen
    correspondences : (P, 2) int, rows (i, j) with Y_j = A X_i
    at_infinity : (N,) bool, optional
    rng : numpy Generator, for the RANSAC
    pair_threshold : float
        Inlier threshold (pixels) on each pair's reprojection RMS when Y = Ĥ X is imposed.
    intrinsics : str
        The intrinsics model, for telling candidate planes apart.
    max_refine_pairs : int
        Ĥ_P is refined on at most this many inlier pairs (a seeded random subset).
    similarity : bool
        A is a similarity, reflection or rigid motion (see
        :func:`recon.homography3d.homography3d_ransac`).

    Returns
    -------
    AffineReconstruction, diagnostics dict
        ``inliers`` (P,) marks the correspondences Ĥ was fitted on; pairs one static point
        explains (``num_same_point_pairs``) are not among them.
    """
    N = rec.points.shape[0]
    inf = np.zeros(N, bool) if at_infinity is None else np.asarray(at_infinity, bool)
    T2 = rec.normalized_from_pixel
    s = T2[0, 0]
    obs_n = observations * s + T2[:2, 2]
    thr = pair_threshold * s
    pairs = _usable_pairs(rec.cameras, obs_n, correspondences, inf, thr)
    fit = _fit_homography(rec, obs_n, pairs.correspondences, inf, thr, rng, similarity=similarity,
                          max_refine_pairs=max_refine_pairs)
    plane, diag = _plane_at_infinity(rec, fit, inf, intrinsics)
    H_a = np.eye(4)
    H_a[3, :3] = plane[:3] / plane[3]
    diag["num_inliers"] = int(fit.inliers.sum())
    diag["num_correspondences"] = int(len(pairs.same))
    diag["num_same_point_pairs"] = int(pairs.same.sum())
    diag["num_pairs_unseen"] = int(pairs.unseen.sum())
    out = AffineReconstruction(
        cameras=rec.cameras @ np.linalg.inv(H_a),
        points=_affine_points(rec.points @ H_a.T, inf),
        normalized_from_pixel=T2,
        affine_from_quasi_affine=H_a,
        plane_at_infinity=plane,
        homography=fit.H,
        inliers=np.isin(np.arange(len(pairs.same)), pairs.kept[fit.inliers]),
    )
    return out, diag


class _Pairs(NamedTuple):
    """The correspondences (K, 2) kept, their rows ``kept`` (K,) among the given (P, 2), and
    (P,) bool the pairs of one static point (``same``) and those with a side seen in fewer than
    two views (``unseen``)."""

    correspondences: np.ndarray
    kept: np.ndarray
    same: np.ndarray
    unseen: np.ndarray


def _usable_pairs(cams: np.ndarray, obs_n: np.ndarray, correspondences: np.ndarray, inf: np.ndarray,
                  thr: float) -> _Pairs:
    """The pairs that can be affine correspondences, from cameras (M, 3, 4) and normalised
    observations (M, N, 2); refuses fewer than 5.

    A pair that one static point explains (Y = X) is the same scene point twice (a track split
    between the two labelled regions), not an affine correspondence. A side seen in fewer than
    two views (its observations dropped as outliers) cannot tell a static point from a pair,
    nor place one: such pairs are left out too, and not counted as static points.
    """
    i, j = correspondences[:, 0], correspondences[:, 1]
    finite_pair = ~inf[i] & ~inf[j]
    same = finite_pair & (pair_reprojection_errors(np.eye(4), cams, obs_n[:, i], obs_n[:, j]) < thr)
    unseen = (np.isfinite(obs_n[:, i, 0]).sum(0) < 2) | (np.isfinite(obs_n[:, j, 0]).sum(0) < 2)
    same &= ~unseen
    kept = np.flatnonzero(~same & ~unseen)
    if len(kept) < 5:
        raise ReconError(
            "too_few_correspondences",
            f"{len(kept)} pairs are left once {int(same.sum())} pairs of one static point "
            f"(the same scene point in both regions) and {int(unseen.sum())} with a side seen in fewer than two "
            "views are removed; at least 5 are needed.",
        )
    return _Pairs(correspondences[kept], kept, same, unseen)


class _Fit(NamedTuple):
    """Ĥ_P (4, 4), sign-normalised, fitted on the ``inliers`` (K,) bool of the pairs, the
    pairs' points X, Y (K, 4), and the inliers of finite points ``finite`` (K,) bool."""

    H: np.ndarray
    inliers: np.ndarray
    X: np.ndarray
    Y: np.ndarray
    finite: np.ndarray


def _fit_homography(rec: QuasiAffineReconstruction, obs_n: np.ndarray, correspondences: np.ndarray,
                    inf: np.ndarray, thr: float, rng: np.random.Generator, *, similarity: bool,
                    max_refine_pairs: int) -> _Fit:
    """Ĥ_P between the groups: RANSAC (a DLT with exactly 5 pairs), refusals of coplanar
    groups before and after it, the gold-standard refinement on the inliers, and its sign."""
    cams = rec.cameras
    i, j = correspondences[:, 0], correspondences[:, 1]
    X, Y = rec.points[i], rec.points[j]
    _refuse_coplanar_group(obs_n, i, j, ~inf[i] & ~inf[j], thr)  # all on one plane: no sample can do
    if len(correspondences) > 5:
        H, inl = homography3d_ransac(X, Y, cams, obs_n[:, i], obs_n[:, j], thr, rng, frame_points=rec.points,
                                     similarity=similarity)
    else:
        H, inl = homography3d_dlt(X, Y), np.ones(len(correspondences), bool)
    if inl.sum() < 5:
        raise ReconError(
            "too_few_correspondences",
            f"Only {int(inl.sum())} of {len(correspondences)} pairs agree on one 3-D homography; at "
            "least 5 are needed. Check the pairs or add more.",
        )
    fin_pairs = inl & ~inf[i] & ~inf[j]
    _check_not_coplanar(X[fin_pairs], Y[fin_pairs])
    _refuse_coplanar_group(obs_n, i, j, fin_pairs, thr)  # the inliers alone
    if inl.sum() > 5:
        # The plane at infinity needs a good Ĥ, not the last digit: refine on at most
        # max_refine_pairs inliers (the metric bundle adjustment later uses every pair).
        use = np.flatnonzero(inl)
        if len(use) > max_refine_pairs:
            use = np.sort(rng.choice(use, max_refine_pairs, replace=False))
        H = refine_homography3d(H, cams, obs_n[:, i[use]], obs_n[:, j[use]])
    if fin_pairs.sum() == 0:
        raise ReconError("too_few_correspondences", "No pair of finite points to fix the homography's sign.")
    return _Fit(normalize_homography3d(H, X[fin_pairs], Y[fin_pairs]), inl, X, Y, fin_pairs)


def _plane_at_infinity(rec: QuasiAffineReconstruction, fit: _Fit, inf: np.ndarray, intrinsics: str) -> tuple[np.ndarray, dict]:
    """The plane at infinity (4,) in the quasi-affine frame and the reasons for the choice
    (:func:`recon.plane_at_infinity.plane_at_infinity_from_homography3d`)."""
    # The eigen-analysis runs in the frame of the paired points themselves: normalised by the
    # whole scene (a large table around a small moved object), a screw motion's Jordan block
    # shrinks below planar_tol and reads as a planar motion.
    fin_pts = np.vstack([fit.X[fit.finite], fit.Y[fit.finite]])
    T3 = normalizing_transform_3d(fin_pts[:, :3] / fin_pts[:, 3:])
    plane, diag = plane_at_infinity_from_homography3d(
        fit.H, rec.cameras, points_at_infinity=rec.points[inf] if inf.any() else None, normalization=T3,
        intrinsics=intrinsics, pair_points=fin_pts, frame_points=rec.points[~inf],
    )
    if abs(plane[3]) < 1e-9:
        raise ReconError(
            "plane_at_infinity_through_camera",
            "The plane at infinity found passes through the first camera's centre: the data are inconsistent.",
        )
    return plane, diag


def _affine_points(X_a: np.ndarray, inf: np.ndarray) -> np.ndarray:
    """Points (N, 4) in the affine frame: finite ones with last entry 1, those at infinity
    unit vectors on the plane at infinity."""
    finite = ~inf
    X_a[finite] = X_a[finite] / X_a[finite, 3:]
    X_a[inf, 3] = 0.0
    X_a[inf] = unit_rows(X_a[inf]) if inf.any() else X_a[inf]
    return X_a


def _refuse_coplanar_group(obs_n: np.ndarray, i: np.ndarray, j: np.ndarray, use: np.ndarray, threshold: float) -> None:
    """Raise ``coplanar_group`` when the pairs ``use`` (P,) bool of (i, j) have either group's
    points on one plane in the images (:func:`_coplanar_in_images` of obs_n (M, N, 2))."""
    for name, cols in (("first (A)", i[use]), ("second (B)", j[use])):
        if _coplanar_in_images(obs_n[:, cols], threshold):
            raise ReconError(
                "coplanar_group",
                f"The {int(use.sum())} pairs' points of the {name} group lie on one plane (one homography "
                "maps them between the images): a planar object such as a chessboard or a wall does not "
                "determine the 3-D map between the groups. Photograph an object with depth, or add pairs on "
                "another face of it.",
            )


#: the image-coplanarity test draws from a stream of its own: a fixed seed makes it a function of
#: the points alone, and it leaves the solve's stream (the strata's RANSACs) as it is
COPLANARITY_SEED = 0


def _coplanar_in_images(obs: np.ndarray, threshold: float, *, min_points: int = 8,
                        min_off_plane: int = 6) -> bool:
    """True when, in every pair of views sharing ``min_points`` of the points (M, P, 2), one
    homography maps all but fewer than ``min_off_plane`` of them (within ``threshold``): the
    points lie on one plane, whatever the frame of their reconstruction. One view pair that
    shows enough points off the plane is evidence enough against it."""
    seen = np.isfinite(obs[..., 0])
    tested = False
    for a in range(len(obs)):
        for b in range(a + 1, len(obs)):
            both = seen[a] & seen[b]
            if both.sum() < min_points:
                continue
            on_plane = _plane_consensus(obs[a, both], obs[b, both], threshold,
                                        np.random.default_rng(COPLANARITY_SEED),
                                        decisive=int(both.sum()) - min_off_plane + 1)
            if on_plane is None or both.sum() - on_plane >= min_off_plane:
                return False
            tested = True
    return tested


def _plane_consensus(x1: np.ndarray, x2: np.ndarray, threshold: float, rng: np.random.Generator, *,
                     confidence: float = 0.999, max_samples: int = 2000, batch: int = 64,
                     decisive: int | None = None, min_samples: int = 100) -> int | None:
    """The most matches (x1, x2 (n, 2)) one homography maps within ``threshold`` (x2 against
    H x1), or None when no sample can come from a plane.

    LO-RANSAC (as :func:`recon.linalg.ransac`) over 4-point samples, each fitted by the
    normalised DLT, with the adaptive sample count of the best consensus so far: every new
    best is refitted on the matches within twice the threshold while that gathers more. A
    minimal sample of noisy matches fits far from itself badly, so a plane's full consensus
    is found only this way. Samples are drawn in batches and counted in order, one by one.

    With ``decisive`` the caller only asks whether a consensus of that many exists: the search
    then stops once one is found, and after the samples that would find one with the given
    confidence (at least ``min_samples``, a margin for noisy minimal samples), however small
    the best so far. On a scene of thousands of matches off any one plane this is a hundred
    samples instead of ``max_samples``, each scored on every match.
    """
    n = len(x1)
    best, drawn, needed = 0, 0, max_samples
    if decisive is not None:
        needed = min(max_samples, max(min_samples, ransac_iterations(min(decisive / n, 1.0), 4, confidence)))
    for _ in range(100 * max_samples // batch):  # bounded even if nearly every sample is degenerate
        if drawn >= needed:
            break
        S = rng.integers(0, n, (batch, 4))
        S = S[_plane_samples(x1[S], x2[S])][: needed - drawn]
        if not len(S):
            continue
        H = _homographies_dlt(x1[S], x2[S])
        for k, count in enumerate(np.sum(_transfer_errors_sq(H, x1, x2) <= threshold**2, axis=1)):
            drawn += 1
            if count > max(best, 3):
                best = _refitted_consensus(H[k], x1, x2, threshold, int(count))
                needed = min(needed, ransac_iterations(best / n, 4, confidence))
                if decisive is not None and best >= decisive:
                    needed = drawn
            if drawn >= needed:
                break
    return best if best > 0 else None


def _refitted_consensus(H: np.ndarray, x1: np.ndarray, x2: np.ndarray, threshold: float, count: int,
                        refits: int = 4) -> int:
    """The consensus (within ``threshold``) of H (3, 3) after up to ``refits`` refits on the
    matches x1, x2 (n, 2) it maps within twice the threshold, each kept while it gathers more."""
    for _ in range(refits):
        wide = _transfer_errors_sq(H[None], x1, x2)[0] <= (2.0 * threshold) ** 2
        if wide.sum() <= 4:
            break
        refit = _homographies_dlt(x1[wide][None], x2[wide][None])
        c = int(np.sum(_transfer_errors_sq(refit, x1, x2)[0] <= threshold**2))
        if c <= count:
            break
        H, count = refit[0], c
    return count


def _plane_samples(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """(B,) bool: 4-point samples x1, x2 (B, 4, 2) that can come from a plane seen by two
    cameras: four distinct points, no three on a line, and the four triangles' orientations
    all kept or all reversed between the images."""
    o1, thin1 = _triangle_orientations(x1)
    o2, thin2 = _triangle_orientations(x2)
    reversed_ = np.sum(o1 * o2 < 0, axis=1)
    return ~thin1 & ~thin2 & ((reversed_ == 0) | (reversed_ == 4))


def _triangle_orientations(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed areas (B, 4) of the four triangles of samples x (B, 4, 2), and (B,) whether one
    of them is degenerate (two points equal, or three on a line)."""
    areas, thin = [], np.zeros(len(x), bool)
    for i, j, k in ((0, 1, 2), (1, 2, 3), (0, 2, 3), (0, 1, 3)):
        u, v = x[:, j] - x[:, i], x[:, k] - x[:, i]
        area = u[:, 0] * v[:, 1] - u[:, 1] * v[:, 0]
        thin |= np.abs(area) <= 1e-7 * (np.abs(u).sum(1) + np.abs(v).sum(1)) ** 2
        areas.append(area)
    return np.stack(areas, axis=1), thin


def _homographies_dlt(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Homographies (B, 3, 3) with x2 ≃ H x1 from B sets of k >= 4 matches x1, x2 (B, k, 2): the
    DLT on each set normalised to centroid 0 and mean distance √2 (H&Z Alg. 4.2)."""

    def normalising(x):
        c = x.mean(axis=1)
        s = np.sqrt(2.0) / np.maximum(np.linalg.norm(x - c[:, None], axis=-1).mean(axis=1), 1e-300)
        T = np.zeros((len(x), 3, 3))
        T[:, 0, 0] = T[:, 1, 1] = s
        T[:, :2, 2] = -s[:, None] * c
        T[:, 2, 2] = 1.0
        return T

    T1, T2 = normalising(x1), normalising(x2)
    a = homogeneous(x1) @ np.swapaxes(T1, 1, 2)
    b = homogeneous(x2) @ np.swapaxes(T2, 1, 2)
    A = np.zeros((x1.shape[0], 2 * x1.shape[1], 9))
    A[:, 0::2, 3:6] = -b[:, :, 2:3] * a
    A[:, 0::2, 6:9] = b[:, :, 1:2] * a
    A[:, 1::2, 0:3] = b[:, :, 2:3] * a
    A[:, 1::2, 6:9] = -b[:, :, 0:1] * a
    # Only V is wanted: the full U of a refit on thousands of matches would be (2k, 2k).
    Hn = np.linalg.svd(A, full_matrices=A.shape[1] < 9)[2][:, -1].reshape(-1, 3, 3)
    return np.linalg.inv(T2) @ Hn @ T1


def _transfer_errors_sq(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Squared distances (B, n) of x2 (n, 2) from H x1 for homographies H (B, 3, 3); inf where
    H sends a point to infinity."""
    y = homogeneous(x1) @ np.swapaxes(H, 1, 2)
    with np.errstate(divide="ignore", invalid="ignore"):
        e = y[..., :2] / y[..., 2:3] - x2
    return np.where(np.isfinite(e).all(axis=-1), np.sum(e**2, axis=-1), np.inf)


def _check_not_coplanar(X: np.ndarray, Y: np.ndarray) -> None:
    """Raise ``coplanar_group`` when either group's finite points (P, 4) lie on one plane."""
    for name, G in (("first (X)", X), ("second (Y)", Y)):
        if len(G) < 4:
            continue
        P = G[:, :3] / G[:, 3:]
        c = P - P.mean(0)
        s = np.linalg.svd(c, compute_uv=False)
        if s[2] < 1e-4 * s[0]:
            raise ReconError(
                "coplanar_group",
                f"The {name} group's points lie on one plane, so the 3-D homography between the groups "
                "is not determined; add pairs off that plane (another face of the object).",
            )
