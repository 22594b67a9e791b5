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
from .homography import plane_consensus
from .homography3d import (
    completed_off_plane, homography3d_dlt, homography3d_ransac, normalize_homography3d, pair_reprojection_errors, refine_homography3d,
)
from .linalg import normalizing_transform_3d, null_vector, orthogonal_complement, project, ransac_iterations, unit_rows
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
    finite = ~inf[i] & ~inf[j]
    _refuse_coplanar_group(cams, rec.points, obs_n, i, j, finite, thr)  # all on one plane: no sample can do
    if len(correspondences) > 5:
        H, inl = homography3d_ransac(X, Y, cams, obs_n[:, i], obs_n[:, j], thr, rng, frame_points=rec.points,
                                     similarity=similarity)
        H, inl, relief = _past_planar_consensus(H, inl, rec.points, cams, obs_n, i, j, finite, thr, rng, similarity)
    else:
        H, inl, relief = homography3d_dlt(X, Y), np.ones(len(correspondences), bool), False
    if inl.sum() < 5:
        raise ReconError(
            "too_few_correspondences",
            f"Only {int(inl.sum())} of {len(correspondences)} pairs agree on one 3-D homography; at "
            "least 5 are needed. Check the pairs or add more.",
        )
    fin_pairs = inl & ~inf[i] & ~inf[j]
    _check_not_coplanar(X[fin_pairs], Y[fin_pairs])
    if not relief and not np.array_equal(fin_pairs, finite):  # the test is a function of the pairs: asked already
        _refuse_coplanar_group(cams, rec.points, obs_n, i, j, fin_pairs, thr)  # the inliers alone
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


#: planar consensuses set aside, at most, in search of one with relief (:func:`_past_planar_consensus`)
MAX_PLANAR_CONSENSUSES = 3


#: the least consensus the search past a planar one takes: fewer is what the exact map of a
#: 5-pair sample gathers by chance among wrong pairs, which its relief (five points off any one
#: plane) does not tell from a true map (a synthetic face of 25 right pairs among 30 wrong ones:
#: with 5, none of 12 random streams was refused as coplanar_group; with 10, five were)
MIN_SET_ASIDE_CONSENSUS = 10


def _past_planar_consensus(H: np.ndarray, inl: np.ndarray, points: np.ndarray, cams: np.ndarray, obs_n: np.ndarray,
                           i: np.ndarray, j: np.ndarray, finite: np.ndarray, thr: float, rng: np.random.Generator,
                           similarity: bool) -> tuple[np.ndarray, np.ndarray, bool]:
    """The RANSAC's Ĥ (4, 4) and inliers (K,) bool, or, when those inliers lie on one plane, the
    consensus of the other pairs if it has relief; and whether the inliers returned were found
    off one plane (the coplanar-group refusal's own test, which need not be asked again).

    A consensus on one plane fixes no 3-D map: it is what the pairs of one face give, right or
    wrong. A print repeated on several faces makes wrong pairs of a face of A with the look-alike
    face of B, and those can outnumber the right pairs of every face: the largest consensus is
    then that wrong face, and :func:`homography3d_ransac`'s completion (three pairs on its plane,
    two off it) cannot leave it. Were its pairs right, the completion would have found the true
    map (it holds them and the right pairs off the plane); so the pairs off the plane are
    searched again on their own, up to ``MAX_PLANAR_CONSENSUSES`` planes set aside, and the first
    consensus with relief is the one kept (all pairs scored against its Ĥ). None: the planar
    consensus stays, and the caller refuses it (``coplanar_group``) as before.

    Each planar consensus is first completed off its plane
    (:func:`recon.homography3d.completed_off_plane`): a right face with a few right pairs off it
    that the RANSAC's completion did not draw together (a benchmark mirror scene: 115 right pairs
    on the top faces, 5 on the right faces among 216 pairs off the top) is then kept, not set
    aside. The RANSAC completes only consensuses whose points' spread is flat; this test of the
    images also calls one with fewer than six points off its plane planar."""
    def relief(use):  # tested, and neither group on one plane
        fin = use & finite
        return fin.sum() >= 5 and not any(_on_one_plane(cams, points, obs_n, cols, thr) for cols in (i[fin], j[fin]))

    if (inl & finite).sum() < 5:  # (as with vanishing points: left to the caller)
        return H, inl, False
    if relief(inl):
        return H, inl, True

    def completed(H, on):  # the plane's map with two pairs off it (the RANSAC's own completion
        # runs only where its test of the points' spread finds them on one plane)
        return completed_off_plane(H, on, points[i], points[j], cams, obs_n[:, i], obs_n[:, j], thr, rng,
                                   similarity=similarity)

    H2, got = completed(H, inl)
    if relief(got):
        return H2, got, True
    aside = inl.copy()
    for _ in range(MAX_PLANAR_CONSENSUSES):
        rest = np.flatnonzero(~aside)
        if len(rest) < 6:
            break
        try:
            H2, _ = homography3d_ransac(points[i[rest]], points[j[rest]], cams, obs_n[:, i[rest]], obs_n[:, j[rest]],
                                        thr, rng, frame_points=points, similarity=similarity)
        except ReconError:
            break
        got = pair_reprojection_errors(H2, cams, obs_n[:, i], obs_n[:, j]) < thr
        if got.sum() < MIN_SET_ASIDE_CONSENSUS:
            break
        if relief(got):
            return H2, got, True
        H3, full = completed(H2, got)
        if relief(full):
            return H3, full, True
        aside |= got
    return H, inl, False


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


def _refuse_coplanar_group(cams: np.ndarray, points: np.ndarray, obs_n: np.ndarray, i: np.ndarray, j: np.ndarray,
                           use: np.ndarray, threshold: float) -> None:
    """Raise ``coplanar_group`` when the pairs ``use`` (P,) bool of (i, j) have either group's
    points on one plane: in the images (:func:`_coplanar_in_images` of obs_n (M, N, 2)), and
    in space too (:func:`_coplanar_in_space`, cameras (M, 3, 4), points (N, 4)). The image test
    asks one pair of views to show the relief; the space test lets all the views together show
    it, which is what a group seen by different views on each face needs: one face of a box in
    views 1 and 2, its top in views 2 to 6, and no pair of views sees both well."""
    for name, cols in (("first (A)", i[use]), ("second (B)", j[use])):
        if _on_one_plane(cams, points, obs_n, cols, threshold):
            raise ReconError(
                "coplanar_group",
                f"The {int(use.sum())} pairs' points of the {name} group lie on one plane (one homography "
                "maps them between the images): a planar object such as a chessboard or a wall does not "
                "determine the 3-D map between the groups, and neither does one face of an object with "
                "depth when its other faces gave no pairs. Photograph an object with depth, and show a "
                "second face of both objects in two or more images, not far from face-on (or add 4 or "
                "more pairs on another face of it: manual pairs in recon label).",
            )


def _on_one_plane(cams: np.ndarray, points: np.ndarray, obs_n: np.ndarray, cols: np.ndarray, threshold: float) -> bool:
    """Whether the points ``cols`` of points (N, 4), seen at obs_n (M, N, 2) by cameras (M, 3, 4),
    lie on one plane in the images and in space (:func:`_refuse_coplanar_group`'s test)."""
    return _coplanar_in_images(obs_n[:, cols], threshold) and _coplanar_in_space(cams, points[cols], obs_n[:, cols],
                                                                                 threshold)


def _coplanar_in_space(cams: np.ndarray, X: np.ndarray, obs: np.ndarray, threshold: float, *,
                       min_off_plane: int = 6, max_samples: int = 500) -> bool:
    """True when one plane holds all but fewer than ``min_off_plane`` of the points X (P, 4)
    seen by cameras (M, 3, 4) at obs (M, P, 2) (NaN unseen): a point is on a plane when,
    triangulated on it, it reprojects within ``threshold`` (RMS over its views) or within twice
    its own free reprojection error. That is a statement about the images (how much worse the
    observations fit once the points are made coplanar), so it does not depend on the frame of
    the reconstruction. Planes are drawn through three points (a fixed seed, as the image
    test), each best refitted to its consensus; a large group is tested on a subset first, as
    :func:`_coplanar_in_images` does."""
    P = len(X)
    if P < min_off_plane + 3:
        return True
    if P > COPLANARITY_SUBSET:
        sub = np.sort(np.random.default_rng(COPLANARITY_SEED).choice(P, COPLANARITY_SUBSET, replace=False))
        if not _coplanar_in_space(cams, X[sub], obs[:, sub], threshold, min_off_plane=min_off_plane,
                                  max_samples=max_samples):
            return False
    free = _rms_reprojection(cams, X, obs)
    allowed = np.maximum(threshold, 2.0 * np.nan_to_num(free, nan=np.inf))
    rng = np.random.default_rng(COPLANARITY_SEED)
    scale = np.linalg.norm(X, axis=1, keepdims=True)
    Xn = X / np.where(scale > 0, scale, 1.0)
    best = 0
    needed = max_samples
    for k in range(max_samples):
        if k >= needed:
            break
        plane = null_vector(Xn[rng.choice(P, 3, replace=False)])
        for _ in range(2):  # refit on the consensus while it grows
            on = _rms_on_plane(cams, plane, obs) <= allowed
            if on.sum() <= best or on.sum() < 3:
                break
            best = int(on.sum())
            if P - best < min_off_plane:
                return True
            plane = null_vector(Xn[on])
        needed = min(needed, ransac_iterations(best / P, 3, 0.999))
    return False


def _rms_on_plane(cams: np.ndarray, plane: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """(P,) RMS reprojection error over its views of each point of obs (M, P, 2) triangulated
    on ``plane`` (4,) (linear: the plane's homographies to each image, cameras (M, 3, 4))."""
    basis = orthogonal_complement(plane[None])[0]  # (4, 3): points of the plane are basis @ u
    Hm = cams @ basis  # (M, 3, 3)
    seen = np.isfinite(obs[..., 0])
    o = np.where(seen[..., None], obs, 0.0)
    rows = np.concatenate([o[..., :1, None] * Hm[:, None, 2:3, :] - Hm[:, None, 0:1, :],
                           o[..., 1:2, None] * Hm[:, None, 2:3, :] - Hm[:, None, 1:2, :]], axis=2)  # (M, P, 2, 3)
    rows = rows * seen[..., None, None]
    A = np.transpose(rows, (1, 0, 2, 3)).reshape(obs.shape[1], -1, 3)
    u = np.linalg.svd(A)[2][:, -1]  # (P, 3)
    return _rms_reprojection(cams, u @ basis.T, obs)


def _rms_reprojection(cams: np.ndarray, X: np.ndarray, obs: np.ndarray) -> np.ndarray:
    """(P,) RMS over the views that see it of each point's (P, 4) reprojection error against
    obs (M, P, 2) (NaN unseen); inf for a point projected to infinity."""
    e = np.sum((project(cams, X) - obs) ** 2, axis=-1)
    seen = np.isfinite(obs[..., 0])
    e = np.where(seen, np.nan_to_num(e, nan=np.inf), 0.0)
    return np.sqrt(e.sum(0) / np.maximum(seen.sum(0), 1))


#: the image-coplanarity test draws from a stream of its own: a fixed seed makes it a function of
#: the points alone, and it leaves the solve's stream (the strata's RANSACs) as it is
COPLANARITY_SEED = 0
#: points a coplanarity test looks at first (all of them only when these lie on one plane)
COPLANARITY_SUBSET = 300


def _coplanar_in_images(obs: np.ndarray, threshold: float, *, min_points: int = 8,
                        min_off_plane: int = 6) -> bool:
    """True when, in every pair of views sharing ``min_points`` of the points (M, P, 2), one
    homography maps all but fewer than ``min_off_plane`` of them (within ``threshold``): the
    points lie on one plane, whatever the frame of their reconstruction. One view pair that
    shows enough points off the plane is evidence enough against it.

    A view pair sharing thousands of points is first tested on ``COPLANARITY_SUBSET`` of them:
    a subset with ``min_off_plane`` points off every plane shows the relief as well (a plane
    holding all but a few of the points holds all but a few of any subset), on a fraction of
    the points; only when it does not are all of them tested."""
    seen = np.isfinite(obs[..., 0])
    tested = False
    for a in range(len(obs)):
        for b in range(a + 1, len(obs)):
            both = np.flatnonzero(seen[a] & seen[b])
            if len(both) < min_points:
                continue
            if len(both) > COPLANARITY_SUBSET:
                sub = np.sort(np.random.default_rng(COPLANARITY_SEED).choice(both, COPLANARITY_SUBSET, replace=False))
                on_sub = plane_consensus(obs[a, sub], obs[b, sub], threshold, np.random.default_rng(COPLANARITY_SEED),
                                          decisive=len(sub) - min_off_plane + 1)
                if on_sub is not None and len(sub) - on_sub >= min_off_plane:
                    return False
            on_plane = plane_consensus(obs[a, both], obs[b, both], threshold,
                                        np.random.default_rng(COPLANARITY_SEED),
                                        decisive=len(both) - min_off_plane + 1)
            if on_plane is None or len(both) - on_plane >= min_off_plane:
                return False
            tested = True
    return tested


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
