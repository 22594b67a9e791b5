"""The 3-D homography between the two groups of points [ZWH05 §4]: Y ≃ Ĥ X in a projective frame.

Normalised DLT, RANSAC over 5-pair samples scored by each pair's reprojection error, and the
gold-standard refinement over Ĥ and one point per pair (a :class:`recon.lm.BundleProblem`).
"""

from __future__ import annotations

import functools

import numpy as np

from .linalg import (
    listed_is_faster, normalizing_transform_3d, null_vector, orthogonal_complement, project, project_listed,
    projection_jacobian, ransac, ransac_iterations, unit_rows,
)
from .errors import ReconError
from .lm import BundleProblem, schur_levenberg_marquardt
from .projective import triangulate, triangulate_listed


def homography3d_dlt(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Normalised DLT for the 4×4 homography with Y ≃ H X.

    Parameters
    ----------
    X, Y : (P, 4)
        Homogeneous points, P >= 5, not all on one plane.

    Returns
    -------
    H : (4, 4), unit Frobenius norm.
    """
    pts = np.vstack([X, Y])
    fin = np.abs(pts[:, 3]) > 1e-9 * np.linalg.norm(pts, axis=1)
    T = normalizing_transform_3d(pts[fin, :3] / pts[fin, 3:]) if fin.sum() >= 2 else np.eye(4)
    Xn = unit_rows(X @ T.T)
    Yn = unit_rows(Y @ T.T)
    P = len(X)
    l = np.argmax(np.abs(Yn), axis=1)
    rows = []
    for k in range(4):
        use = l != k
        if not use.any():
            continue
        r = np.zeros((P, 16))
        ar = np.arange(P)
        # Y_l (H X)_k - Y_k (H X)_l = 0
        r[:, 4 * k : 4 * k + 4] = Yn[ar, l][:, None] * Xn
        for ll in range(4):
            sel = use & (l == ll)
            r[sel, 4 * ll : 4 * ll + 4] -= Yn[sel, k][:, None] * Xn[sel]
        rows.append(r[use])
    Hn = null_vector(np.vstack(rows)).reshape(4, 4)
    H = np.linalg.inv(T) @ Hn @ T
    return H / np.linalg.norm(H)


def _pair_cameras(H: np.ndarray, cameras: np.ndarray) -> np.ndarray:
    """Cameras (2M, 3, 4) seeing a pair's point X directly and through H: [P_m; P_m H]."""
    return np.concatenate([cameras, cameras @ H], axis=0)


def _listed(obs: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(view, pair) (K,) int of the finite observations (2M, P, 2) of many views sparsely seen
    (:func:`recon.linalg.listed_is_faster`), else None: the pairs' points are then
    triangulated and reprojected in the views that see them only."""
    seen = np.all(np.isfinite(obs), axis=-1)
    return np.nonzero(seen) if listed_is_faster(seen) else None


def triangulate_pairs(H: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray) -> np.ndarray:
    """One point X̂_p (P, 4) per pair, from its x observations and its y = H X observations."""
    return triangulate(_pair_cameras(H, cameras), np.concatenate([obs_x, obs_y], axis=0))


def pair_reprojection_errors(
    H: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray,
    points: np.ndarray | None = None,
) -> np.ndarray:
    """Per-pair RMS reprojection error (P,) when Y = H X holds exactly.

    Each pair is triangulated as one point seen in 2M views (its x observations through P_m, its
    y observations through P_m H), and the error is the RMS of its reprojections: a consistent
    score whatever the conditioning of H (unlike the transfer error, which H⁻¹ can magnify).

    Parameters
    ----------
    H : (4, 4) with Y ≃ H X
    cameras : (M, 3, 4)
    obs_x, obs_y : (M, P, 2) observations of the pairs' two points, NaN where not seen
    points : (P, 4), optional
        The pairs' points; triangulated when not given.
    """
    cams, obs = _pair_cameras(H, cameras), np.concatenate([obs_x, obs_y], axis=0)
    listed = _listed(obs)
    if listed is None:
        if points is None:
            points = triangulate(cams, obs)
        e2 = np.sum((project(cams, points) - obs) ** 2, axis=-1)
        seen = np.isfinite(e2)
        return np.sqrt(np.where(seen, e2, 0.0).sum(0) / np.maximum(seen.sum(0), 1))
    view, pair = listed
    if points is None:
        points = triangulate_listed(cams, obs, view, pair)
    with np.errstate(invalid="ignore"):  # inf - inf where a point projects to infinity
        e2 = np.sum((project_listed(cams, points, view, pair) - obs[view, pair]) ** 2, axis=-1)
    seen = np.isfinite(e2)  # a point projected to infinity counts as unseen, as in the dense arrays
    P = obs.shape[1]
    total = np.bincount(pair[seen], weights=e2[seen], minlength=P)
    return np.sqrt(total / np.maximum(np.bincount(pair[seen], minlength=P), 1))


#: share of random 5-pair samples with four nearly coplanar above which the scene counts as
#: thin and the search runs again without skipping. Five of a general scene's points often hold
#: four within the tolerance of a plane (72-86 % on the simulated boxes and random scenes);
#: the Sceaux facade and a 1 %-relief facade reach 99-100 %.
THIN_SKIPPED = 0.95


def homography3d_ransac(
    X: np.ndarray, Y: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray,
    threshold: float, rng: np.random.Generator, *, confidence: float = 0.999,
    max_iterations: int = 1000, coplanar_tol: float = 0.05, min_iterations: int | None = None,
    frame_points: np.ndarray | None = None, local_refits: int = 4, similarity: bool = False,
    similarity_tol: float = 1.5,
) -> tuple[np.ndarray, np.ndarray]:
    """RANSAC over 5-pair samples scored by :func:`pair_reprojection_errors`.

    With two views a pair's four image points leave only one constraint on Ĥ, so a wrong
    (near-singular) Ĥ can gather a large consensus early: ``min_iterations`` (default 300
    with two views, 0 otherwise) keeps sampling past it.

    Samples with four points of the first group nearly coplanar (third singular value of the
    centred points below ``coplanar_tol`` of the first) are skipped: a 3-D homography needs five
    points no four of which are coplanar, and from four on one face of an object the DLT returns
    some map that is exact on that face and arbitrary elsewhere, whose consensus is the face.

    When the best consensus still lies on one plane (a dominant face: most pairs there, a few on
    another), a second search draws three pairs from that plane and two from off it (the
    plane-and-parallax completion of DEGENSAC, Chum, Werner & Matas 2005): the true map gathers
    the face and the pairs off it, a map of the face alone only the face.

    On a thin scene (a facade, its relief the whole signal) four pairs of nearly every sample
    lie within ``coplanar_tol`` of a plane, and skipping them leaves only samples with an
    outlier. So where more than :data:`THIN_SKIPPED` of random samples would be skipped (or
    no sample gave an acceptable map), the search runs again without skipping (completed the
    same way), and the larger consensus is kept, the skipping one on a tie: the true map
    gathers at least the face that a map of the face alone gathers.

    Parameters
    ----------
    X, Y : (P, 4) the pairs' reconstructed points
    cameras : (M, 3, 4)
    obs_x, obs_y : (M, P, 2)
    threshold : float, in the units of the observations
    frame_points : (N, 4), optional
        All the reconstruction's points: coplanarity of a sample is judged after whitening by
        their spread, which undoes a projective frame's squashing of depth (two views) while a
        truly flat sample stays flat.
    local_refits : int
        LO-RANSAC refits of each new best Ĥ (:func:`recon.linalg.ransac`): a 5-pair DLT is an
        exact fit, far off when the sample is thin, and its consensus alone undercounts.
    similarity : bool
        A is a similarity, reflection or rigid motion: its eigenvalues, which Ĥ shares up to
        scale in any frame (Ĥ = μ H⁻¹ A H), have moduli (1, s, s, s). An Ĥ (after its local
        refits) with no three eigenvalue moduli within a factor ``similarity_tol`` of each
        other is never kept. In every case an Ĥ whose eigenvalue moduli span more than
        1 / ``MIN_EIGENVALUE_RATIO`` (a flattening map) is never kept.

    Returns
    -------
    H (4, 4) fitted by DLT on the inliers, inliers (P,) bool
    """
    fin = np.abs(X[:, 3]) > 1e-9 * np.linalg.norm(X, axis=1)
    X3 = np.where(fin[:, None], X[:, :3] / np.where(fin, X[:, 3], 1.0)[:, None], 0.0)
    if frame_points is not None:
        F = frame_points[np.abs(frame_points[:, 3]) > 1e-9 * np.linalg.norm(frame_points, axis=1)]
        if len(F) >= 4:
            F3 = F[:, :3] / F[:, 3:]
            w, V = np.linalg.eigh(np.cov(F3.T))
            X3 = X3 @ V / np.sqrt(np.maximum(w, 1e-12 * w.max()))

    def fitter(skip_tol):
        def fit(sel):
            sel = np.asarray(sel)
            if sel.dtype == bool:
                sel = np.flatnonzero(sel)
            if len(sel) == 5 and skip_tol > 0 and _four_coplanar(X3[sel[fin[sel]]], skip_tol):
                return None  # four on one plane: the DLT is exact there and arbitrary elsewhere
            H = homography3d_dlt(X[sel], Y[sel])
            return None if abs(np.linalg.det(H)) < 1e-12 else H  # unit-norm H: a degenerate sample
        return fit

    def errors(H):
        return pair_reprojection_errors(H, cameras, obs_x, obs_y)

    accept = _acceptable(similarity, similarity_tol)
    if min_iterations is None:
        min_iterations = 300 if len(cameras) == 2 else 0

    refusals = []

    def search(skip_tol):
        """The RANSAC with samples within ``skip_tol`` of four-coplanar skipped, then
        completed off the plane; [] (its refusal kept) when no sample gave an acceptable map."""
        try:
            H, inl = ransac(len(X), 5, fitter(skip_tol), errors, threshold, rng, confidence=confidence,
                            max_iterations=max_iterations, min_iterations=min_iterations,
                            local_refits=local_refits, accept=accept)
        except ReconError as e:
            if e.reason != "no_acceptable_model":
                raise
            refusals.append(e)
            return []
        return [_complete_off_plane(H, inl, X3, fin, fitter(coplanar_tol), errors, threshold, rng,
                                    coplanar_tol, max_iterations, accept)]

    found = search(coplanar_tol)
    if not found or _coplanar_share(X3[fin], coplanar_tol) > THIN_SKIPPED:  # a thin scene
        found += search(0.0)
    if not found:
        raise refusals[0]
    return max(found, key=lambda r: int(r[1].sum()))  # the first (samples skipped) on a tie


def _coplanar_share(P: np.ndarray, tol: float, samples: int = 200) -> float:
    """Share of random 5-point samples of P (K, 3) with four nearly coplanar
    (:func:`_four_coplanar`): how many samples the search skips. The samples come from a fixed
    seed, apart from the caller's random stream, which this must not move."""
    if len(P) < 5:
        return 0.0
    return float(np.mean(_four_coplanar(P[_probe_samples(len(P), samples)], tol)))


@functools.lru_cache(maxsize=16)
def _probe_samples(n: int, samples: int) -> np.ndarray:
    """Index samples (samples, 5) of 5 distinct points of n, from the fixed seed of
    :func:`_coplanar_share`: a function of n alone, kept because drawing them one at a time
    costs as much as the test (the simulation asks for the same n hundreds of times)."""
    rng = np.random.default_rng(0)
    S = np.stack([rng.choice(n, 5, replace=False) for _ in range(samples)])
    S.setflags(write=False)
    return S


#: the four of five points left when each one is dropped in turn, in their order
_FOURS_OF_FIVE = np.array([[k for k in range(5) if k != drop] for drop in range(5)])


def _four_coplanar(P: np.ndarray, tol: float) -> np.ndarray:
    """Whether some four of the points of each sample P (..., K, 3) (K <= 5) lie nearly on one
    plane (third singular value of the centred four under ``tol`` of the first) -> (...) bool.

    All fours of all samples go to one batched SVD: a Python loop over them costs more in
    calls than the 4×3 decompositions themselves.
    """
    P = np.asarray(P)
    if P.shape[-2] < 4:
        return np.zeros(P.shape[:-2], bool)
    Q = P[..., _FOURS_OF_FIVE, :] if P.shape[-2] == 5 else P[..., None, :, :]  # (..., F, 4, 3)
    sv = np.linalg.svd(Q - Q.mean(axis=-2, keepdims=True), compute_uv=False)
    return np.any(sv[..., 2] < tol * sv[..., 0], axis=-1)


def _complete_off_plane(H, inl, X3, fin, fit, errors, threshold, rng, coplanar_tol, iterations, accept):
    """The RANSAC result (H, inliers (P,) bool), or, when its inliers lie on one plane and other
    pairs are off it, the best map from samples of three pairs on the plane and two off it, if
    that gathers more (see :func:`homography3d_ransac`)."""
    on = np.flatnonzero(inl & fin)
    if len(on) < 3:
        return H, inl
    P = X3[on]
    sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
    off = np.flatnonzero(~inl & fin)
    if sv[2] >= coplanar_tol * sv[0] or len(off) < 2:
        return H, inl
    best, best_count = (H, inl), int(inl.sum())
    needed, it = iterations, 0
    while it < min(needed, iterations):
        it += 1
        model = fit(np.r_[rng.choice(on, 3, replace=False), rng.choice(off, 2, replace=False)])
        if model is None:
            continue
        model, got = _refitted(model, fit, errors, threshold)
        if int(got.sum()) > best_count and (accept is None or accept(model)):
            best, best_count = (model, got), int(got.sum())
            share_off = np.clip(got[off].mean(), 1e-3, 1.0)  # two of the off-plane pairs must be right
            needed = ransac_iterations(share_off, 2, 0.999)
    return best


def _refitted(model: np.ndarray, fit, errors, threshold: float, rounds: int = 2) -> tuple:
    """``model`` and its consensus (P,) bool, refitted on the consensus while it grows (LO-RANSAC)."""
    got = errors(model) < threshold
    for _ in range(rounds):
        refit = fit(got) if got.sum() > 5 else None
        if refit is None or (errors(refit) < threshold).sum() <= got.sum():
            break
        model, got = refit, errors(refit) < threshold
    return model, got


def _best_scored(models: list, best: tuple, fit, errors, threshold: float, accept) -> tuple:
    """Of ``best`` (H, inliers) and the ``models``, each refitted on its consensus
    (:func:`_refitted`), the (H, inliers) with the largest acceptable consensus."""
    best_count = int(best[1].sum())
    for model in models:
        model, got = _refitted(model, fit, errors, threshold)
        if int(got.sum()) > best_count and (accept is None or accept(model)):
            best, best_count = (model, got), int(got.sum())
    return best


def completed_off_plane(H: np.ndarray, on: np.ndarray, X: np.ndarray, Y: np.ndarray, cameras: np.ndarray,
                        obs_x: np.ndarray, obs_y: np.ndarray, threshold: float, rng: np.random.Generator, *,
                        similarity: bool = False, similarity_tol: float = 1.5) -> tuple[np.ndarray, np.ndarray]:
    """A consensus ``on`` (P,) bool on one plane, completed off it: of the maps that agree with H
    (4, 4) on that plane and take two other pairs exactly (:func:`_off_plane_pairs`), each
    refitted on its consensus, the one gathering most pairs, if more than ``on``; else H and
    ``on``. Arguments as :func:`homography3d_ransac`'s; returns H (4, 4) and its inliers (P,)
    bool. For a caller whose own test finds the consensus on one plane where the RANSAC's
    (its points' spread) does not: a face and a few pairs off it by chance."""
    fin = np.abs(X[:, 3]) > 1e-9 * np.linalg.norm(X, axis=1)

    def errors(Hc):
        return pair_reprojection_errors(Hc, cameras, obs_x, obs_y)

    def fit(sel):
        Hc = homography3d_dlt(X[sel], Y[sel])
        return None if abs(np.linalg.det(Hc)) < 1e-12 else Hc

    on = np.asarray(on, bool)
    models = _off_plane_pairs(H, np.flatnonzero(on & fin), np.flatnonzero(~on & fin), X, Y, rng)
    return _best_scored(models, (H, on), fit, errors, threshold, _acceptable(similarity, similarity_tol))


def _acceptable(similarity: bool, similarity_tol: float):
    """``accept(H) -> bool`` of :func:`homography3d_ransac` and :func:`completed_off_plane`: an
    invertible map (:func:`_invertible_map`), and like a similarity when ``similarity``."""
    if similarity:
        return lambda H: _similarity_like(H, similarity_tol) and _invertible_map(H)
    return _invertible_map


#: :func:`_off_plane_pairs`: the two-pair candidates solved (all of them up to this many, a seeded
#: sample beyond), and the most consistent of them scored as maps
MAX_OFF_PLANE_CANDIDATES = 60000
OFF_PLANE_SCORED = 60


def _dominant_plane(P: np.ndarray, rounds: int = 3) -> np.ndarray:
    """The plane (4,) through most of the unit homogeneous points P (K, 4): the least-squares
    plane refitted on the points within three times the median residual, so that the few pairs
    off a face that a consensus holds do not tilt the face's plane."""
    keep = np.ones(len(P), bool)
    for _ in range(rounds):
        plane = np.linalg.svd(P[keep])[2][-1]
        r = np.abs(P @ plane)
        new = r <= 3.0 * np.median(r) + 1e-15
        if new.sum() < 4 or np.array_equal(new, keep):
            break
        keep = new
    return np.linalg.svd(P[keep])[2][-1]


def _off_plane_pairs(H: np.ndarray, on: np.ndarray, off: np.ndarray, X: np.ndarray, Y: np.ndarray,
                     rng: np.random.Generator) -> list:
    """Maps (4, 4) that agree with H on the plane of the pairs ``on`` and take two pairs of
    ``off`` exactly, for the two-pair candidates most consistent algebraically.

    Every map agreeing with H on the plane π is H + v πᵀ (v (4,): four unknowns), and a pair
    (X, Y) off it asks λ Y = H X + (πᵀ X) v, three equations. Two pairs over-determine v; the
    least-squares residual of the eight equations in (v, λ_1, λ_2) is small only when both pairs
    are right (or wrong alike). All the pairs of ``off`` are solved at once (a dominant face's
    completion: 5 right pairs among 216 off it, which samples of three on the plane and two off
    it draw together once in 2300), and the :data:`OFF_PLANE_SCORED` best are returned for the
    caller to score by their reprojection errors."""
    if len(on) < 4 or len(off) < 2:
        return []
    Xh = X / np.linalg.norm(X, axis=1, keepdims=True)
    Yh = Y / np.linalg.norm(Y, axis=1, keepdims=True)
    plane = _dominant_plane(Xh[on])
    H0 = H / np.linalg.norm(H)
    s, a, y = Xh[off] @ plane, Xh[off] @ H0.T, Yh[off]
    Q = len(off)
    if Q * (Q - 1) // 2 <= MAX_OFF_PLANE_CANDIDATES:
        q, r = np.triu_indices(Q, 1)
    else:
        q, r = rng.integers(0, Q, (2, MAX_OFF_PLANE_CANDIDATES))
    # two pairs of one point (a track paired twice) fit v = -H X / πᵀX with λ = 0: a map
    # sending X to zero, which explains both whatever their other points
    distinct = (np.abs(Xh[off[q]] - Xh[off[r]]).max(axis=1) > 1e-12) & (np.abs(Yh[off[q]] - Yh[off[r]]).max(axis=1) > 1e-12)
    q, r = q[distinct], r[distinct]
    B = len(q)
    A = np.zeros((B, 8, 6))
    eye = np.eye(4)
    A[:, :4, :4] = s[q, None, None] * eye
    A[:, 4:, :4] = s[r, None, None] * eye
    A[:, :4, 4] = -y[q]
    A[:, 4:, 5] = -y[r]
    b = -np.concatenate([a[q], a[r]], axis=1)
    AtA = np.einsum("bki,bkj->bij", A, A)
    AtA += 1e-12 * np.trace(AtA, axis1=1, axis2=2)[:, None, None] * np.eye(6)
    x = np.linalg.solve(AtA, np.einsum("bki,bk->bi", A, b)[..., None])[..., 0]
    # relative to the smaller λ: a map nearly sending a point to zero fits anything there
    resid = np.linalg.norm(np.einsum("bij,bj->bi", A, x) - b, axis=1) / np.maximum(
        np.minimum(np.abs(x[:, 4]), np.abs(x[:, 5])), 1e-300)
    best = np.argsort(resid)[:OFF_PLANE_SCORED]
    return [H0 + np.outer(x[k, :4], plane) for k in best]


#: an Ĥ whose eigenvalue moduli (A's, up to scale, in any frame) span more than this ratio maps A
#: onto a flattened copy, which no second object is: it is what wrong pairs joining two faces of
#: A to one face of B fit (a benchmark scene: 1e-5 to 3e-4, every pair within the threshold).
#: The paper's affine A (entries uniform in [-1, 1], |det| >= 0.05) keeps above 2e-3.
MIN_EIGENVALUE_RATIO = 1e-3


def _invertible_map(H: np.ndarray) -> bool:
    """The smallest eigenvalue modulus of H (4, 4) over the largest at least MIN_EIGENVALUE_RATIO."""
    mods = np.abs(np.linalg.eigvals(H))
    return bool(mods.min() >= MIN_EIGENVALUE_RATIO * mods.max())


def _similarity_like(H: np.ndarray, tol: float) -> bool:
    """Three of the eigenvalue moduli of H (4, 4) within a factor ``tol`` of each other."""
    mods = np.sort(np.abs(np.linalg.eigvals(H)))
    return bool(min(mods[2] / max(mods[0], 1e-300), mods[3] / max(mods[1], 1e-300)) <= tol)


def refine_homography3d(
    H: np.ndarray, cameras: np.ndarray, obs_x: np.ndarray, obs_y: np.ndarray,
    *, max_iterations: int = 50,
) -> np.ndarray:
    """Gold-standard Ĥ_P: minimise the pairs' reprojection error over H and one point per pair.

    The cameras stay fixed; H moves on the sphere (15 d.o.f.) and the pair points with it, by
    the Schur-complement Levenberg–Marquardt of :mod:`recon.bundle`.

    Parameters
    ----------
    H : (4, 4) initial homography
    cameras : (M, 3, 4)
    obs_x, obs_y : (M, P, 2)

    Returns
    -------
    H (4, 4), unit Frobenius norm
    """
    M = cameras.shape[0]
    obs = np.concatenate([obs_x, obs_y], axis=0)
    mask = np.all(np.isfinite(obs), axis=-1)
    obs0 = np.where(mask[..., None], obs, 0.0)
    H0 = H / np.linalg.norm(H)
    X0 = triangulate_pairs(H0, cameras, obs_x, obs_y)

    def evaluate(Hc, X, jac):
        cams = _pair_cameras(Hc, cameras)
        x = X @ np.swapaxes(cams, 1, 2)  # (2M, P, 3); a matrix product, not a (slower) einsum
        with np.errstate(divide="ignore", invalid="ignore"):
            r = x[..., :2] / x[..., 2:3] - obs0
        ok = mask & np.isfinite(r).all(-1)
        r = np.where(ok[..., None], r, 0.0)
        if not jac:
            return r, None, None, ok
        Jp = projection_jacobian(np.where(ok[..., None], x, 1.0))
        UH = orthogonal_complement(Hc.reshape(1, 16))[0].reshape(4, 4, 15)
        # d(P H X)/dH_rc = P[:, r] X_c, for the through-H slots only: X @ (Σ_r P[:, r] UH[r])
        PU = np.einsum("mir,rck->mcik", cameras, UH).reshape(M, 4, 3 * 15)  # (M, 4, 45), small
        dx = (X @ PU).reshape(M, len(X), 3, 15)
        A = np.zeros(x.shape[:2] + (2, 15))
        A[M:] = Jp[M:] @ dx
        Bp = orthogonal_complement(X)
        B = Jp @ (cams[:, None] @ Bp[None])  # (2M, P, 2, 3)
        return r, A, B, ok

    def update(Hc, X, dh, dX):
        UH = orthogonal_complement(Hc.reshape(1, 16))[0]
        Hn = unit_rows((Hc.reshape(16) + UH @ dh)[None])[0].reshape(4, 4)
        Xn = unit_rows(X + np.einsum("ncd,nd->nc", orthogonal_complement(X), dX))
        return Hn, Xn

    slot_index = np.full((2 * M, 15), -1)
    slot_index[M:] = np.arange(15)
    problem = BundleProblem(evaluate=lambda Hc, X, jac: [evaluate(Hc, X, jac)], update=update, theta=H0, points=X0,
                            slot_index=[slot_index], num_params=15, point_dim=3)
    res = schur_levenberg_marquardt(problem, max_iterations=max_iterations)
    return res.theta


def normalize_homography3d(H: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Ĥ_P: scale and sign of H with (Ĥ X̂_j)_4 = Ŷ_j4 = 1 for the median finite pair.

    ``X``, ``Y`` (P, 4) are hat-normalised finite points (last entry 1). The sign fixed this
    way decides which eigenvalues count as positive (DESIGN.md §7).
    """
    w = (X @ H.T)[:, 3] / Y[:, 3]
    return H / np.median(w)
