"""Projective stratum: fundamental matrix, triangulation, resection, projective bundle adjustment.

All functions take image points already in well-conditioned (normalised) coordinates unless
they say otherwise; :func:`projective_reconstruction` does the normalisation itself.
References: H&Z ch. 9–11 (two views), §7.1 (resection), §12.2 (triangulation), §18.1 (BA).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from .bundle import projective_bundle_adjustment
from .errors import ReconError
from .linalg import (
    camera_centers, homogeneous, listed_is_faster, normalizing_transform_2d, null_vector, orthogonal_complement,
    project, projection_jacobian, ransac, reprojection_rms, skew, undistort_radial, unit_rows,
    whitening_from_covariance,
)
from .types import ProjectiveReconstruction

log = logging.getLogger(__name__)


def fundamental_from_points(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Linear 8-point fundamental matrix with rank 2 enforced (H&Z Alg. 11.1).

    Parameters
    ----------
    x1, x2 : (N, 2)
        Matching points, N >= 8, ideally normalised.

    Returns
    -------
    F : (3, 3)
        Unit Frobenius norm, rank 2, with ``x2ᵀ F x1 = 0``.
    """
    h1, h2 = homogeneous(x1), homogeneous(x2)
    A = np.einsum("ni,nj->nij", h2, h1).reshape(len(x1), 9)
    F = null_vector(A).reshape(3, 3)
    U, s, Vt = np.linalg.svd(F)
    F = U @ np.diag([s[0], s[1], 0.0]) @ Vt
    return F / np.linalg.norm(F)


def sampson_distance(F: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """First-order geometric error (N,) of matches x1, x2 (N, 2) under F (3, 3)."""
    h1, h2 = homogeneous(x1), homogeneous(x2)
    Fx1 = h1 @ F.T
    Ftx2 = h2 @ F
    num = np.sum(h2 * Fx1, axis=1) ** 2
    den = Fx1[:, 0] ** 2 + Fx1[:, 1] ** 2 + Ftx2[:, 0] ** 2 + Ftx2[:, 1] ** 2
    return np.sqrt(num / np.maximum(den, 1e-300))


def robust_fundamental(
    x1: np.ndarray, x2: np.ndarray, threshold: float, rng: np.random.Generator, *,
    confidence: float = 0.999, max_iterations: int = 2000,
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC over 8-point samples on the Sampson distance, then refits on the inliers.

    Parameters
    ----------
    x1, x2 : (N, 2)
        Normalised matching points.
    threshold : float
        Inlier threshold on the Sampson distance, same units as the points.
    rng : numpy Generator

    Returns
    -------
    F (3, 3), inliers (N,) bool
    """
    n = len(x1)
    if n < 8:
        raise ReconError("too_few_points", f"The first two views share {n} points; at least 8 are needed.")
    F, inliers = ransac(
        n, 8, lambda sel: fundamental_from_points(x1[sel], x2[sel]),
        lambda F: sampson_distance(F, x1, x2), threshold, rng,
        confidence=confidence, max_iterations=max_iterations,
    )
    if inliers.sum() < 8:
        raise ReconError("too_few_points", "No fundamental matrix fits 8 or more of the first two views' points.")
    return F, inliers


def cameras_from_fundamental(F: np.ndarray) -> np.ndarray:
    """Canonical camera pair (2, 3, 4): P_0 = [I | 0], P_1 = [[e']ₓ F | e'] (H&Z Res. 9.14)."""
    e2 = null_vector(F.T)
    P1 = np.concatenate([skew(e2) @ F, e2[:, None]], axis=1)
    return np.stack([np.eye(3, 4), P1])


def fundamental_from_cameras(P1: np.ndarray, P2: np.ndarray) -> np.ndarray:
    """F (3, 3), unit Frobenius norm, with x2ᵀ F x1 = 0 for cameras P1, P2 (3, 4):
    F = [e2]ₓ P2 P1⁺, e2 = P2 C1 (H&Z Result 9.1)."""
    C1 = null_vector(P1)
    F = skew(P2 @ C1) @ P2 @ np.linalg.pinv(P1)
    return F / np.linalg.norm(F)


def triangulate(cameras: np.ndarray, observations: np.ndarray) -> np.ndarray:
    """Linear (DLT) triangulation of every point from the views that see it (for many views
    sparsely seen, :func:`~recon.linalg.listed_is_faster`, by :func:`triangulate_listed`).

    Parameters
    ----------
    cameras : (M, 3, 4)
    observations : (M, N, 2)
        NaN where not seen; a point needs two views.

    Returns
    -------
    points : (N, 4)
        Unit homogeneous points.
    """
    seen = np.all(np.isfinite(observations), axis=-1)
    if listed_is_faster(seen):
        return triangulate_listed(cameras, observations, *np.nonzero(seen))
    u, v = (np.where(seen, observations[..., k], 0.0) for k in (0, 1))  # (M, N)
    weights = np.concatenate([u * u + v * v, u, v, seen.astype(float)]).T
    return _points_of_gram(weights @ _dlt_products(cameras), ~seen.any(axis=0))


def _dlt_products(cameras: np.ndarray) -> np.ndarray:
    """(4M, 16) per view of cameras (M, 3, 4): P2 P2ᵀ, -(P2 P0ᵀ + P0 P2ᵀ), -(P2 P1ᵀ + P1 P2ᵀ),
    P0 P0ᵀ + P1 P1ᵀ. Each view adds the rows u P2 - P0 and v P2 - P1 of the DLT system A X = 0;
    their Gram matrix Aᵀ A (N, 4, 4) is these weighted by (u² + v², u, v, 1) summed over the
    views that see the point: one product of (N, 4M) weights with them, not an (N, 2M, 4)
    system."""
    P0, P1, P2 = cameras[:, 0], cameras[:, 1], cameras[:, 2]

    def outer(a, b):
        return a[:, :, None] * b[:, None, :]

    return np.concatenate([outer(P2, P2), -(outer(P2, P0) + outer(P0, P2)), -(outer(P2, P1) + outer(P1, P2)),
                           outer(P0, P0) + outer(P1, P1)]).reshape(-1, 16)


def _points_of_gram(gram: np.ndarray, nowhere: np.ndarray) -> np.ndarray:
    """Unit points (N, 4) from the DLT Gram matrices (N, 16) (:func:`_dlt_products`); the points
    seen ``nowhere`` (N,) bool are (0, 0, 0, 1).

    A's last right singular vector is the eigenvector of the smallest eigenvalue of Aᵀ A: one
    4 x 4 symmetric eigenproblem per point costs a third of an SVD of (2M, 4). Squaring A
    squares its condition, but the vector's error is eps (σ1 / σ3)², and σ3 (the second
    smallest) is of the order of σ1 for a point that two distinct views see."""
    X = np.linalg.eigh(gram.reshape(-1, 4, 4))[1][..., 0].copy()  # a strided view otherwise
    X[nowhere] = (0.0, 0.0, 0.0, 1.0)  # seen nowhere: the SVD's choice (A = 0), not eigh's
    return X


def triangulate_listed(cameras: np.ndarray, observations: np.ndarray, view: np.ndarray,
                       point: np.ndarray) -> np.ndarray:
    """:func:`triangulate` from the observations listed by ``view`` and ``point`` (K,) int (the
    finite ones of ``observations`` (M, N, 2)): the same Gram matrices, with the (N, 4M) weights
    a sparse matrix of each point's own views, for many views of which each point is seen in
    few. Cameras (M, 3, 4); returns unit points (N, 4), those seen nowhere (0, 0, 0, 1)."""
    return _triangulate_list(cameras, observations[view, point], view, point, observations.shape[1])


def _triangulate_list(cameras: np.ndarray, xy: np.ndarray, view: np.ndarray, point: np.ndarray, N: int) -> np.ndarray:
    """:func:`triangulate_listed` of the pixels xy (K, 2) seen in ``view`` of ``point`` (K,),
    N points."""
    from scipy.sparse import csr_matrix

    M = len(cameras)
    u, v = xy[:, 0], xy[:, 1]
    weights = csr_matrix((np.concatenate([u * u + v * v, u, v, np.ones(len(u))]),
                          (np.tile(point, 4), (view[None] + M * np.arange(4)[:, None]).reshape(-1))), shape=(N, 4 * M))
    return _points_of_gram(weights @ _dlt_products(cameras), np.bincount(point, minlength=N) == 0)


def weighted_triangulation(cameras: np.ndarray, observations: np.ndarray, covariance: np.ndarray,
                           points: np.ndarray, iterations: int = 10) -> np.ndarray:
    """Points (N, 4) that minimise the whitened reprojection error Σ_m |L_m (π(P_m X) - x_m)|²,
    Lᵀ L the inverse of each observation's covariance (observations (M, N, 2), covariance
    (M, N, 2, 2), both NaN where not seen; cameras (M, 3, 4)), by Gauss–Newton from ``points``
    (N, 4), moved on the unit sphere. A vanishing point far outside the image is known to a few
    px across its lines and to hundreds along them: the linear triangulation, which takes every
    coordinate as equally good, is pulled along them; this one is not. Returns unit points."""
    seen = np.all(np.isfinite(observations), axis=-1)
    obs = np.where(seen[..., None], observations, 0.0)
    L = np.where(seen[..., None, None], whitening_from_covariance(covariance), 0.0)  # (M, N, 2, 2)
    X = unit_rows(np.asarray(points, float))
    for _ in range(iterations):
        x = np.einsum("mij,nj->mni", cameras, X)
        r = np.einsum("mnij,mnj->mni", L, np.where(seen[..., None], x[..., :2] / x[..., 2:3] - obs, 0.0))
        B = orthogonal_complement(X)  # (N, 4, 3)
        J = np.einsum("mnij,mnjk,mkl,nlp->mnip", L, projection_jacobian(np.where(seen[..., None], x, 1.0)),
                      cameras, B)  # (M, N, 2, 3)
        H = np.einsum("mnip,mniq->npq", J, J) + 1e-9 * np.eye(3)
        g = np.einsum("mnip,mni->np", J, r)
        X = unit_rows(X - np.einsum("npq,nq->np", B, np.linalg.solve(H, g[..., None])[..., 0]))
    return X


def resection(points: np.ndarray, image_points: np.ndarray) -> np.ndarray:
    """Linear camera (3, 4) from homogeneous points (N, 4) and image points (N, 2), N >= 6."""
    n = len(points)
    A = np.zeros((2 * n, 12))
    u, v = image_points[:, 0:1], image_points[:, 1:2]
    A[0::2, 0:4] = points
    A[0::2, 8:12] = -u * points
    A[1::2, 4:8] = points
    A[1::2, 8:12] = -v * points
    return null_vector(A).reshape(3, 4)


def _minimal_resections(points: np.ndarray, image_points: np.ndarray) -> np.ndarray:
    """:func:`resection` of B samples of 6 points at once: points (B, 6, 4), image points
    (B, 6, 2) -> cameras (B, 3, 4). The DLT matrix of 6 points is square, so its null vector is
    the last right singular vector, as :func:`recon.linalg.null_vector` takes it (the same
    LAPACK call per matrix: the same numbers)."""
    B, n, _ = points.shape
    A = np.zeros((B, 2 * n, 12))
    u, v = image_points[..., 0:1], image_points[..., 1:2]
    A[:, 0::2, 0:4] = points
    A[:, 0::2, 8:12] = -u * points
    A[:, 1::2, 4:8] = points
    A[:, 1::2, 8:12] = -v * points
    return np.linalg.svd(A, full_matrices=False)[2][:, -1].reshape(B, 3, 4)


def projective_reconstruction(
    observations: np.ndarray,
    *,
    rng: np.random.Generator | int,
    at_infinity: np.ndarray | None = None,
    refine: bool = True,
    huber: float | None = None,
    outlier_threshold: float | None = None,
    max_ba_points: int = 4000,
    radial_center: np.ndarray | None = None,
    radial_scale: float = 1.0,
    reject_outliers: bool = False,
    undistorted: np.ndarray | None = None,
    covariance: np.ndarray | None = None,
    progress=None,
) -> ProjectiveReconstruction:
    """Projective cameras and points from M >= 2 views with missing observations.

    The points are normalised once, by one similarity shared by all views (so that a
    constant K stays constant), the first two views' fundamental matrix is found by
    RANSAC, further views are resected in order of overlap, points are triangulated and
    everything is refined by a sparse projective bundle adjustment with P_0 fixed. The
    points ``at_infinity`` take no part in any of it (the cameras are those of the other
    points alone); they are triangulated with the cameras found.

    Parameters
    ----------
    observations : (M, N, 2)
        Pixels, NaN where not seen. A point needs two views to be reconstructed.
    rng : numpy Generator or int seed
        The random stream of the RANSACs and of the adjusted subset (a Generator is drawn
        from, and so advanced).
    at_infinity : (N,) bool, optional
        Points at infinity (vanishing points), left out of the image normalisation.
    refine : bool
        Run the bundle adjustment.
    huber : float, optional
        Huber threshold in pixels for the bundle adjustment.
    outlier_threshold : float, optional
        Sampson threshold (pixels) for the RANSAC; defaults to 3 px.
    max_ba_points : int
        The bundle adjustment refines the cameras on at most this many points (a seeded
        random subset); the others are then triangulated with the refined cameras.
    radial_center : (2,), optional
        Pixels: estimate one radial distortion coefficient about this centre (usually the
        image centre) in the bundle adjustment, with radii divided by ``radial_scale`` pixels
        (:func:`recon.linalg.undistort_radial`); the points and RMS are then those of the
        undistorted observations.
    reject_outliers : bool
        After a first adjustment, drop observations more than max(3 px, 4 σ̂) from their
        reprojection (σ̂ from the median error) and adjust again; they are marked in
        ``outliers`` (M, N).
    undistorted : (N,) bool, optional
        Columns observed free of lens distortion (vanishing points of undistorted lines): the
        radial model leaves them as they are.
    covariance : (M, N, 2, 2), optional
        Pixels²; NaN where an observation has nominal precision. The points at infinity with
        covariances are triangulated by :func:`weighted_triangulation`.
    progress : callable, optional
        ``progress(iteration, cost)`` after every accepted step of the bundle adjustment.

    Returns
    -------
    ProjectiveReconstruction
        Cameras map to the normalised image frame ``normalized_from_pixel``; camera 0 is
        [I | 0] there. A point seen in one view only is left out (``single_view``), its
        observation among the ``outliers``.
    """
    rng = np.random.default_rng(rng)  # a Generator is returned as it is
    M, N = observations.shape[:2]
    seen = np.all(np.isfinite(observations), axis=-1)
    # a point seen in one view cannot be placed (users' tracks and clicks have them): its
    # observation is dropped as an outlier would be, and the point is left out of the estimate
    single = seen.sum(axis=0) == 1
    seen &= ~single[None]
    finite = np.ones(N, bool) if at_infinity is None else ~np.asarray(at_infinity, bool)
    T = normalizing_transform_2d(observations[:, finite & ~single].reshape(-1, 2))
    s = T[0, 0]
    obs_n = np.where(seen[..., None], observations, np.nan) * s + T[:2, 2]
    thr = (outlier_threshold if outlier_threshold is not None else 3.0) * s
    cams, suspect = _registered_cameras(obs_n, seen, thr, rng, finite)
    cams = _camera0_gauge(cams)
    if reject_outliers:
        # the tracks' observations that the registration, or the views' agreement on a point,
        # set aside: left out of the first round of the adjustment, whose fit then judges them
        # as it judges every observation
        X, agree = consistent_triangulation(cams, np.where(suspect[..., None], np.nan, obs_n), thr)
        suspect = seen & ~agree & finite[None]
        X[~finite] = triangulate(cams, obs_n[:, ~finite])  # points at infinity: from all their views
    else:
        suspect = np.zeros_like(seen)
        X = triangulate(cams, obs_n)  # all views, now that all are known (a point seen nowhere: any unit vector)
    start = np.where(suspect[..., None], np.nan, obs_n)
    rms_init = reprojection_rms(cams, X[finite], start[:, finite]) / s
    iterations = 0
    radial = 0.0
    outlier_mask = np.zeros((M, N), bool)
    if refine:
        settings = _Refinement(
            huber=None if huber is None else huber * s,
            center=None if radial_center is None else np.asarray(radial_center, float) * s + T[:2, 2],
            scale=radial_scale * s, undistorted=undistorted, reject_outliers=reject_outliers,
            max_points=max_ba_points, pixel=s, progress=progress,
        )
        cands = np.flatnonzero(finite & ~single & ((seen & ~suspect).sum(axis=0) >= 2))
        cams, X, obs_n, seen, outlier_mask, radial, iterations = _bundle_adjusted(
            cams, X, obs_n, seen, finite, cands, rng, settings, suspect)
    if covariance is not None and not finite.all():
        X = _weighted_points_at_infinity(cams, X, obs_n, seen, finite, np.asarray(covariance, float), s)
    rms = reprojection_rms(cams, X[finite], obs_n[:, finite]) / s  # the keypoints' (not the vanishing points')
    return ProjectiveReconstruction(
        cameras=cams,
        points=X,
        normalized_from_pixel=T,
        rms_initial=float(rms_init),
        rms=float(rms),
        iterations=iterations,
        radial=float(radial),
        radial_center=None if radial_center is None else np.asarray(radial_center, float),
        radial_scale=float(radial_scale),
        outliers=outlier_mask | (single[None] & np.all(np.isfinite(observations), axis=-1)),
        single_view=single,
        undistorted=None if undistorted is None else np.asarray(undistorted, bool),
    )


def _registered_cameras(obs_n: np.ndarray, seen: np.ndarray, thr: float, rng: np.random.Generator,
                        finite: np.ndarray) -> tuple:
    """Cameras (M, 3, 4) of every view: the pair of views sharing most points from their
    fundamental matrix (RANSAC), then each further view, the one seeing most reconstructed
    points first, resected against the points triangulated so far. Also the observations
    (M, N) bool of the ``finite`` columns (N,) that disagree with the geometry as it grew: the
    fundamental matrix's outliers (both views), and each resection's (the new view's). Those
    are left out of the points triangulated for the next resections: a look-alike feature
    matched in one pair of views (two copies of one print) joins two points into one track,
    and a point triangulated through it misplaces every view resected on it.

    The columns that are not ``finite`` (points at infinity: vanishing points) take no part:
    the RANSACs here judge every point by one isotropic pixel threshold, and the rows of the
    linear resection grow with a point's image coordinates, while a vanishing point far
    outside the image lies tens of image widths out and is known to hundreds of px along its
    lines (and, seen by two views only, has no depth at all). On the rendered 5-view facade
    two of them pulled the linear resection of the third view off its tracks: 0.3 % of them
    within the threshold against 92 % without them, and the RANSAC after it no better (6 %).
    They are triangulated once the cameras are known, as in the bundle adjustment."""
    seen = seen & np.asarray(finite, bool)[None]
    M, N = seen.shape
    # the counts as a BLAS product: integers under 2^24 are exact in float32 (NumPy's integer
    # product has no BLAS: 2.7 s at 200 views of 50 000 points, against 0.3 s)
    seen_f = seen.astype(np.float32 if N < 2**24 else float)
    shared = (seen_f @ seen_f.T).astype(int)
    np.fill_diagonal(shared, -1)
    a, b = np.unravel_index(np.argmax(shared), shared.shape)
    common = seen[a] & seen[b]
    if common.sum() < 8:
        raise ReconError(
            "too_few_points",
            f"No two views share 8 points (the best pair, views {a} and {b}, shares {int(common.sum())}); the "
            "projective reconstruction cannot start. Add overlapping photos.", views=(a, b),
        )
    F, inl = robust_fundamental(obs_n[a, common], obs_n[b, common], thr, rng)
    pair = cameras_from_fundamental(F)
    cams = np.full((M, 3, 4), np.nan)
    cams[a], cams[b] = pair
    registered = np.zeros(M, bool)
    registered[[a, b]] = True
    suspect = np.zeros((M, N), bool)
    off = np.flatnonzero(common)[~inl]
    suspect[np.ix_([a, b], off[finite[off]])] = True
    X = np.full((N, 4), np.nan)
    two = np.flatnonzero(common)[inl]
    X[two] = triangulate(cams[[a, b]], obs_n[[a, b]][:, two])
    while not registered.all():
        known = np.isfinite(X[:, 0])
        counts = np.where(registered, -1, (seen_f @ known.astype(seen_f.dtype)).astype(int))
        m = int(np.argmax(counts))
        if counts[m] < 6:
            raise ReconError(
                "too_few_points",
                f"View {m} sees only {int(counts[m])} points that other views reconstruct; at least 6 "
                "are needed to place it: leave it out, or add views that share more of what it and the "
                "others see.", views=(m,),
            )
        sel = np.flatnonzero(seen[m] & known)
        cams[m] = _robust_resection(X[sel], obs_n[m, sel], thr, rng)
        far = np.linalg.norm(project(cams[m][None], X[sel])[0] - obs_n[m, sel], axis=1) >= thr
        suspect[m, sel[far & finite[sel]]] = True
        registered[m] = True
        # the points view m sees gain a view: triangulated again with all registered views, they
        # place the next view better than their first two-view estimates, whose depth error
        # along a short baseline shows as pixels of error in a new view
        # (only its columns: over all of them every view would cost O(M N), O(M² N) in all)
        cols = np.flatnonzero(seen[m])
        usable = seen[:, cols] & ~suspect[:, cols]
        again = np.flatnonzero((usable & registered[:, None]).sum(axis=0) >= 2)
        if len(again):
            views, redo = np.flatnonzero(registered), cols[again]
            use = usable[np.ix_(views, again)]
            if listed_is_faster(use):  # what triangulate would do, without the dense (views, redo) pixels
                vi, pi = np.nonzero(use)
                X[redo] = _triangulate_list(cams[views], obs_n[views[vi], redo[pi]], vi, pi, len(redo))
            else:
                X[redo] = triangulate(cams[views], np.where(use[..., None], obs_n[np.ix_(views, redo)], np.nan))
    return cams, suspect


def consistent_triangulation(cameras: np.ndarray, observations: np.ndarray, threshold: float) -> tuple:
    """Points triangulated from the views that agree on them: a track whose linear triangulation
    leaves an observation ``threshold`` or more from its reprojection is triangulated from the
    pair of its views that most of its other views agree with (RANSAC over the track's view
    pairs, as COLMAP's triangulator does), then from all the views that agree.

    Parameters
    ----------
    cameras : (M, 3, 4)
    observations : (M, N, 2)
        NaN where not seen.
    threshold : float
        In the observations' units.

    Returns
    -------
    points : (N, 4)
        As :func:`triangulate`'s.
    agree : (M, N) bool
        The observations within ``threshold`` of their point (none of a track that no two of
        its views agree on).
    """
    seen = np.all(np.isfinite(observations), axis=-1)
    M, N = seen.shape
    X = triangulate(cameras, observations)
    err = np.linalg.norm(project(cameras, X) - observations, axis=-1)
    agree = seen & (err < threshold)
    tracks = np.flatnonzero((seen.sum(axis=0) >= 2) & np.any(seen & ~agree, axis=0))
    if not len(tracks):
        return X, agree
    best = np.full(len(tracks), -1)
    best_err = np.full(len(tracks), np.inf)
    best_ok = np.zeros((M, len(tracks)), bool)
    sub = observations[:, tracks]
    for a in range(M):
        for b in range(a + 1, M):
            both = np.flatnonzero(seen[a, tracks] & seen[b, tracks])
            if not len(both):
                continue
            Xab = triangulate(cameras[[a, b]], sub[[a, b]][:, both])
            e = np.linalg.norm(project(cameras, Xab) - sub[:, both], axis=-1)
            ok = seen[:, tracks[both]] & (e < threshold)
            count, total = ok.sum(axis=0), np.where(ok, e, 0.0).sum(axis=0)
            better = (count > best[both]) | ((count == best[both]) & (total < best_err[both]))
            pick = both[better]
            best[pick], best_err[pick] = count[better], total[better]
            best_ok[:, pick] = ok[:, better]
    fit = best >= 2
    X_fit = triangulate(cameras, np.where(best_ok[:, fit, None], sub[:, fit], np.nan))
    ok = best_ok[:, fit] & (np.linalg.norm(project(cameras, X_fit) - sub[:, fit], axis=-1) < threshold)
    X[tracks[fit]] = X_fit
    agree[:, tracks] = False
    agree[:, tracks[fit]] = ok
    return X, agree


def _camera0_gauge(cams: np.ndarray) -> np.ndarray:
    """Cameras (M, 3, 4) in the projective frame where camera 0 is [I | 0]: W = [P_0; C_0ᵀ] is
    invertible, and P_0 W⁻¹ = [I | 0]."""
    W = np.vstack([cams[0], camera_centers(cams[:1])])
    cams = cams @ np.linalg.inv(W)
    cams[0] = np.eye(3, 4)
    return cams


@dataclass(frozen=True)
class _Refinement:
    """How the projective bundle adjustment runs, in the normalised image frame (``pixel``
    normalised units per pixel): the Huber threshold, the radial model (centre (2,) or None,
    radius scale, the columns it leaves alone), a first round that finds outliers, at most
    ``max_points`` points, and whom to tell of its steps (``progress(iteration, cost)``)."""

    huber: float | None
    center: np.ndarray | None
    scale: float
    undistorted: np.ndarray | None
    reject_outliers: bool
    max_points: int
    pixel: float
    progress: object = None

    def undistort(self, obs_n: np.ndarray, radial: float) -> np.ndarray:
        """Observations (M, N, 2) with the radial model λ = ``radial`` removed."""
        if self.center is None:
            return obs_n
        return undistort_radial(obs_n, radial, self.center, self.scale, self.undistorted)


def _bundle_adjusted(cams, X, obs_n, seen, finite, cands, rng, settings: _Refinement, suspect=None) -> tuple:
    """The cameras from a bundle adjustment of a seeded subset of the candidate points
    ``cands``, then every point triangulated with them: the metric bundle adjustment at the end
    is the estimate over all points. Points at infinity (vanishing points, intersections of
    lines far outside the image, tens of px off along their lines) are triangulated with the
    cameras, not adjusted with them, nor judged by the keypoints' noise. With
    ``reject_outliers`` a short first round finds the observations far off its fit, which the
    second leaves out; the first round leaves out the ``suspect`` (M, N) observations too, and
    then judges them with the rest. Returns cameras (M, 3, 4), points (N, 4), the observations (M, N, 2)
    undistorted with outliers NaN, what is still seen (M, N), the outliers (M, N), λ and the
    iterations of the last round."""
    sub = cands if len(cands) <= settings.max_points else np.sort(rng.choice(cands, settings.max_points, replace=False))
    outlier_mask = np.zeros(seen.shape, bool)
    undistorted = settings.undistorted
    suspect = np.zeros(seen.shape, bool) if suspect is None or not settings.reject_outliers else suspect
    for round_ in range(2 if settings.reject_outliers else 1):
        used = np.where(suspect[..., None], np.nan, obs_n) if round_ == 0 else obs_n
        cams, X_sub, res, radial = projective_bundle_adjustment(
            cams, X[sub], used[:, sub], huber=settings.huber, radial_center=settings.center,
            radial_scale=settings.scale, undistorted=None if undistorted is None else np.asarray(undistorted, bool)[sub],
            max_iterations=20 if round_ == 0 and settings.reject_outliers else 100,  # round 0 finds outliers
            progress=settings.progress,
        )
        X[sub] = X_sub
        if round_ == 0 and settings.reject_outliers:
            u = settings.undistort(obs_n, radial)
            X = _retriangulate(cams, settings.undistort(used, radial), X, sub)
            alone = (np.isfinite(used[..., 0]).sum(axis=0) < 2) & (seen.sum(axis=0) >= 2)  # all its views suspect
            X[alone] = triangulate(cams, u[:, alone])
            err = np.linalg.norm(project(cams, X) - u, axis=-1) / settings.pixel
            # the keypoints' noise, from the keypoints alone (median of a 2-D Gaussian norm)
            sigma = 1.4826 * np.nanmedian(err[seen & ~suspect & finite[None]]) / 1.1774
            bad = seen & (err > max(3.0, 4.0 * sigma)) & finite[None]
            obs_n[bad] = np.nan
            seen = seen & ~bad
            outlier_mask = bad
    obs_n = settings.undistort(obs_n, radial)
    X = _retriangulate(cams, obs_n, X, sub)
    return cams, X, obs_n, seen, outlier_mask, radial, res.iterations


def _weighted_points_at_infinity(cams, X, obs_n, seen, finite, cov, s) -> np.ndarray:
    """Points (N, 4) with those at infinity whose every observation has a covariance (M, N, 2, 2,
    pixels²) triangulated by :func:`weighted_triangulation` (``s`` normalised units per pixel)."""
    weighted = ~finite & np.all(np.isfinite(cov) | ~seen[..., None, None], axis=(0, 2, 3)) \
        & np.isfinite(cov[..., 0, 0]).any(axis=0)
    if weighted.any():
        X[weighted] = weighted_triangulation(cams, obs_n[:, weighted], cov[:, weighted] * s**2, X[weighted])
    return X


def _retriangulate(cams: np.ndarray, obs: np.ndarray, X: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """Points (N, 4) triangulated from all their views, except ``keep`` (indices) kept as they are;
    points seen in fewer than two views keep their old value."""
    out = triangulate(cams, obs)
    few = np.isfinite(obs[..., 0]).sum(axis=0) < 2
    out[few] = X[few]
    out[keep] = X[keep]
    return out


def _robust_resection(X: np.ndarray, x: np.ndarray, threshold: float, rng: np.random.Generator,
                      *, max_score_points: int = 1000) -> np.ndarray:
    """Camera (3, 4) from points (N, 4) and image points (N, 2), robust to outlier tracks.

    The linear resection of all points is kept when 80 % of them reproject within
    ``threshold``; otherwise RANSAC over 6-point samples (at most 300, scored on at most
    ``max_score_points`` points) and a refit on the inliers of all points.
    """

    def errors(P, idx=slice(None)):
        return np.linalg.norm(project(P[None], X[idx])[0] - x[idx], axis=1)

    P = resection(X, x)
    if np.mean(errors(P) < threshold) >= 0.8:
        return P
    score = np.arange(len(X)) if len(X) <= max_score_points else rng.choice(len(X), max_score_points, replace=False)

    def batch(samples):  # (B, 6) -> cameras (B, 3, 4), errors (B, len(score)): as resection and errors
        Ps = _minimal_resections(X[score[samples]], x[score[samples]])
        return Ps, np.linalg.norm(project(Ps, X[score]) - x[score], axis=-1)

    P, _ = ransac(
        len(score), 6, lambda k: resection(X[score[k]], x[score[k]]), lambda P: errors(P, score),
        threshold, rng, max_iterations=300, batch=batch,
    )
    inl = errors(P) < threshold
    return resection(X[inl], x[inl]) if inl.sum() >= 6 else P
