"""Constraints on the homographies of several planes across several views [WH02] (DESIGN.md §5).

A plane nᵀx = 1 (n in the reference camera's frame: unit normal over distance) induces between
the reference view and a view with motion (R, t) the *standard homography* H = K (R + t nᵀ) K⁻¹.
With e = K t and a = nᵀK⁻¹, every plane's homography of one view pair lies in the family
H_∞ + e aᵀ (Proposition 5), so the 9-vectors of all planes span at most four dimensions.

Conventions: a homography's 9-vector is its entries row by row (``H.reshape(9)``);
:func:`stack` puts them as columns. The rotations R_x, R_y, R_z of the paper's examples are
right-handed rotations about the camera's x, y, z axes (``rotation_x(θ) @ X`` turns X by θ).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

from .errors import ReconError
from .linalg import apply_homography, homogeneous, normalizing_transform_2d, null_vector, skew
from .projective import fundamental_from_points

#: Relative singular-value threshold of :func:`numerical_rank` on exact data.
RANK_TOL = 1e-9


def rotation_x(theta: float) -> np.ndarray:
    """Right-handed rotation (3, 3) by theta about the camera's x axis."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def rotation_y(theta: float) -> np.ndarray:
    """Right-handed rotation (3, 3) by theta about the camera's y axis."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def rotation_z(theta: float) -> np.ndarray:
    """Right-handed rotation (3, 3) by theta about the camera's z axis."""
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def standard_homography(K: np.ndarray, R: np.ndarray, t: np.ndarray, n: np.ndarray) -> np.ndarray:
    """H = K (R + t nᵀ) K⁻¹ (3, 3) of the plane nᵀx = 1 (reference camera frame).

    Parameters
    ----------
    K : (3, 3) intrinsics; R : (3, 3), t : (3,) the motion x' = R x + t; n : (3,) the plane.
    """
    K = np.asarray(K, float)
    return K @ (np.asarray(R, float) + np.outer(t, n)) @ np.linalg.inv(K)


def stack(Hs) -> np.ndarray:
    """(9, k) matrix whose column p is H_p's entries row by row; Hs is (k, 3, 3) or a list."""
    Hs = np.asarray(Hs, float)
    return Hs.reshape(len(Hs), 9).T


def relative_homography(H_ref: np.ndarray, H_p: np.ndarray) -> np.ndarray:
    """H_ref⁻¹ H_p (3, 3): under any motion it behaves like a pure-translation homography."""
    return np.linalg.solve(H_ref, H_p)


def _linear_minors():
    """The six 2×2 minors of a 3×3 matrix that contain exactly one diagonal entry."""
    out = []
    for i, j in ((0, 1), (0, 2), (1, 2)):
        for k, l in ((0, 1), (0, 2), (1, 2)):
            entries = ((i, k), (j, l), (i, l), (j, k))
            if sum(a == b for a, b in entries) == 1:
                out.append((i, j, k, l))
    return out


_MINORS = _linear_minors()


def scale_from_pure_translation(H: np.ndarray) -> float:
    """σ with H/σ = I + K t nᵀ K⁻¹, from the six 2×2 minors of H - σI linear in σ.

    H - σI has rank 1 for a pure-translation homography, so every minor vanishes; the six
    that hold exactly one diagonal entry are linear in σ and are solved by least squares.

    Raises ``degenerate_homography`` when those minors do not determine σ (H ≃ I).
    """
    H = np.asarray(H, float)

    def minor(M, i, j, k, l):
        return M[i, k] * M[j, l] - M[i, l] * M[j, k]

    f0 = np.array([minor(H, *m) for m in _MINORS])
    f1 = np.array([minor(H - np.eye(3), *m) for m in _MINORS])
    slope = f1 - f0  # each minor is f0 + slope * σ, exactly
    den = float(slope @ slope)
    if den <= 1e-24 * max(np.abs(H).max() ** 4, 1e-300):
        raise ReconError(
            "degenerate_homography",
            "The homography is a multiple of the identity (no translation, or the plane at infinity): "
            "its scale cannot be read from the minors.",
        )
    return float(-(f0 @ slope) / den)


def thin(pair, max_points: int = 60):
    """A plane's point pairs (x1, x2) cut to at most ``max_points``, evenly spaced (no
    randomness): a joint homography fit gains little from more, and costs in proportion."""
    x1, x2 = pair
    if len(x1) <= max_points:
        return x1, x2
    k = np.linspace(0, len(x1) - 1, max_points).round().astype(int)
    return x1[k], x2[k]


def pure_translation_homographies(pairs) -> list[dict]:
    """Standard homographies of planes seen by two views that differ by a pure translation.

    For each plane's point pairs, the homography H (normalised DLT, arbitrary scale), its σ
    (:func:`scale_from_pure_translation`) and the standard homography H/σ = I + K t nᵀ K⁻¹.
    ``rank1_residual`` is the second singular value of H/σ - I over its first: 0 for an exact
    pure translation, so it also tells whether the two views really are one.

    Parameters
    ----------
    pairs : list of (x1 (N_p, 2), x2 (N_p, 2)), N_p >= 4, pixels of the same two views

    Returns
    -------
    list of {"sigma", "standard_homography" (3, 3) list, "rank1_residual", "points"}
    """
    out = []
    for x1, x2 in pairs:
        H = homography_dlt(np.asarray(x1, float), np.asarray(x2, float))
        sigma = scale_from_pure_translation(H)
        S = H / sigma
        sv = np.linalg.svd(S - np.eye(3), compute_uv=False)
        out.append({"sigma": float(sigma), "standard_homography": S.tolist(),
                    "rank1_residual": float(sv[1] / sv[0]) if sv[0] > 0 else 0.0, "points": int(len(x1))})
    return out


def numerical_rank(M: np.ndarray, tol: float = RANK_TOL) -> int:
    """Number of singular values of M above ``tol`` times the largest."""
    s = np.linalg.svd(M, compute_uv=False)
    return int(np.sum(s > tol * s[0])) if s.size and s[0] > 0 else 0


def singular_values(M: np.ndarray) -> np.ndarray:
    """Singular values of M, largest first, divided by the largest."""
    s = np.linalg.svd(M, compute_uv=False)
    return s / s[0]


def rank4_subspace(Hs) -> np.ndarray:
    """Orthonormal basis (9, 4) of the best 4-D subspace of the homographies' 9-vectors."""
    return np.linalg.svd(stack([H / np.linalg.norm(H) for H in Hs]), full_matrices=False)[0][:, :4]


def subspace_residual(H: np.ndarray, basis: np.ndarray) -> float:
    """Relative distance of H's 9-vector (any scale) from the span of ``basis`` (9, r)."""
    h = np.asarray(H, float).reshape(9)
    h = h / np.linalg.norm(h)
    return float(np.linalg.norm(h - basis @ (basis.T @ h)))


def homography_dlt(x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Normalised DLT homography (3, 3) with x2 ≃ H x1, from N >= 4 points (N, 2) each."""
    if len(x1) < 4:
        raise ReconError("too_few_points", f"A homography needs 4 point pairs, got {len(x1)}.")
    T1, T2 = normalizing_transform_2d(x1), normalizing_transform_2d(x2)
    a = homogeneous(x1) @ T1.T
    b = homogeneous(x2) @ T2.T
    n = len(a)
    A = np.zeros((2 * n, 9))
    A[0::2, 3:6] = -b[:, 2:3] * a
    A[0::2, 6:9] = b[:, 1:2] * a
    A[1::2, 0:3] = b[:, 2:3] * a
    A[1::2, 6:9] = -b[:, 0:1] * a
    H = np.linalg.inv(T2) @ null_vector(A).reshape(3, 3) @ T1
    return H / np.linalg.norm(H)


def transfer_errors(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Symmetric transfer error (N,) in pixels: |x2 - H x1| and |x1 - H⁻¹ x2|, RMS of the two."""
    e1 = np.sum((apply_homography(H, x1) - x2) ** 2, axis=1)
    e2 = np.sum((apply_homography(np.linalg.inv(H), x2) - x1) ** 2, axis=1)
    return np.sqrt(0.5 * (e1 + e2))


def image_transfer_error(H: np.ndarray, H_ref: np.ndarray, width: float = 1024, height: float = 768) -> float:
    """RMS distance (px) between where H and H_ref map an 11 × 9 grid over the whole image."""
    g = np.stack(np.meshgrid(np.linspace(0, width, 11), np.linspace(0, height, 9)), -1).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((apply_homography(H, g) - apply_homography(H_ref, g)) ** 2, -1))))


def _check_pairs(pairs):
    if len(pairs) < 2:
        raise ReconError("too_few_planes", f"{len(pairs)} plane(s) given; the joint model needs at least 2.")
    out = []
    for p, (x1, x2) in enumerate(pairs):
        x1, x2 = np.asarray(x1, float), np.asarray(x2, float)
        if x1.ndim != 2 or x1.shape[1] != 2 or x1.shape != x2.shape:
            raise ReconError("bad_shape", f"plane {p}: x1.shape={x1.shape}, x2.shape={x2.shape} but expected two (N, 2).")
        if not (np.isfinite(x1).all() and np.isfinite(x2).all()):
            raise ReconError("non_finite", f"plane {p} has NaN or inf points.")
        if len(x1) < 3:
            raise ReconError(
                "too_few_points",
                f"plane {p} has {len(x1)} point pair(s); at least 3 are needed (given the motion, each "
                "pair fixes the plane only along its epipolar line).",
            )
        out.append((x1, x2))
    return out


def _family_init(pairs_n):
    """H0 (3, 3), e (3,), a (k, 3) of the family H_p = H0 + e a_pᵀ from normalised pairs.

    All points of all planes share one fundamental matrix F (8-point, on every point at
    once); with e the epipole of the second image, [e]ₓF is a member of the family, and each
    plane's a_p is then linear in its points (DESIGN.md §5, Prop. 5).
    """
    x1 = np.vstack([p[0] for p in pairs_n])
    x2 = np.vstack([p[1] for p in pairs_n])
    if len(x1) < 8:
        raise ReconError("too_few_points", f"The planes hold {len(x1)} point pairs; the joint model needs 8.")
    F = fundamental_from_points(x1, x2)
    e = null_vector(F.T)
    H0 = skew(e) @ F
    H0 = H0 / np.linalg.norm(H0)
    a = np.array([_a_from_points(H0, e, p1, p2) for p1, p2 in pairs_n])
    return H0, e, a


def _a_from_points(H0, e, x1, x2):
    """Least-squares a (3,) with x2 × (H0 + e aᵀ) x1 = 0 (linear in a)."""
    h1, h2 = homogeneous(x1), homogeneous(x2)
    c = np.cross(h2, h1 @ H0.T)  # (N, 3): x2 × H0 x1
    d = np.cross(h2, np.broadcast_to(e, h2.shape))  # (N, 3): x2 × e ; times (aᵀ x1)
    A = (d[:, :, None] * h1[:, None, :]).reshape(-1, 3)
    sol, *_ = np.linalg.lstsq(A, -c.reshape(-1), rcond=None)
    return sol


def _pack(H0, e, a):
    return np.concatenate([H0.reshape(9), e, a.reshape(-1)])


def _unpack(x, k):
    return x[:9].reshape(3, 3), x[9:12], x[12:].reshape(k, 3)


def _fit_family(pairs_n, H0, e, a):
    """Least-squares (H0, e, a) of the family on normalised pairs, from an initial value."""
    k = len(pairs_n)
    sizes = [len(p[0]) for p in pairs_n]
    x1s = np.vstack([p[0] for p in pairs_n])
    x2s = np.vstack([p[1] for p in pairs_n])
    plane = np.repeat(np.arange(k), sizes)
    h1, h2 = homogeneous(x1s), homogeneous(x2s)

    def fun(x):
        H0_, e_, a_ = _unpack(x, k)
        Hs = H0_[None] + e_[None, :, None] * a_[:, None, :]  # (k, 3, 3)
        f = np.einsum("nij,nj->ni", Hs[plane], h1)
        b = np.einsum("nij,nj->ni", np.linalg.inv(Hs)[plane], h2)
        r1 = f[:, :2] / f[:, 2:] - x2s
        r2 = b[:, :2] / b[:, 2:] - x1s
        return np.concatenate([r1.reshape(-1), r2.reshape(-1)])

    x0 = _pack(H0 / np.linalg.norm(H0), e / np.linalg.norm(H0), a)
    res = least_squares(fun, x0, method="lm", xtol=1e-12, ftol=1e-12)
    return _unpack(res.x, k)


def refine_two_view_homographies(pairs) -> list[np.ndarray]:
    """All planes' homographies of one view pair, estimated jointly under the rank-4 constraint.

    Fits the exact static-scene family H_p = H_∞ + e a_pᵀ (Proposition 5): one H_∞ and e
    shared by all planes, three parameters a_p per plane, by minimising the symmetric transfer
    error of every point (Levenberg–Marquardt, in normalised image coordinates), started from
    the fundamental matrix of all points. A plane needs only 3 point pairs (an independent
    homography needs 4), and the planes together at least 8.

    Parameters
    ----------
    pairs : list of (x1 (N_p, 2), x2 (N_p, 2))
        One entry per plane, the same two views.

    Returns
    -------
    list of (3, 3) homographies with x2 ≃ H_p x1, unit Frobenius norm.
    """
    pairs = _check_pairs(pairs)
    T1 = normalizing_transform_2d(np.vstack([p[0] for p in pairs]))
    T2 = normalizing_transform_2d(np.vstack([p[1] for p in pairs]))
    pairs_n = [(apply_homography(T1, x1), apply_homography(T2, x2)) for x1, x2 in pairs]
    H0, e, a = _fit_family(pairs_n, *_family_init(pairs_n))
    out = []
    for Hn in H0[None] + e[None, :, None] * a[:, None, :]:
        H = np.linalg.inv(T2) @ Hn @ T1
        out.append(H / np.linalg.norm(H))
    return out


def _rms_transfer(H, x1, x2) -> float:
    return float(np.sqrt(np.mean(transfer_errors(H, x1, x2) ** 2)))


def find_moving_planes(pairs, *, threshold: float = 2.0) -> list[int]:
    """Indices of planes whose homography leaves the static scene's rank-4 family.

    Two planes fix the family H_∞ + e aᵀ; every pair of planes proposes one, each other plane
    gets its a_p by linear least squares and counts as static when its RMS transfer error
    exceeds that of its own homography by at most ``threshold`` pixels. The largest consistent
    set (ties: least error) is refitted jointly, and the planes outside it are returned.

    Parameters
    ----------
    pairs : list of (x1 (N_p, 2), x2 (N_p, 2)), at least 3 planes of >= 4 points
    threshold : float
        Pixels of transfer error above a plane's own fit that count as "moved".

    Returns
    -------
    sorted list of plane indices (empty when all are static)
    """
    pairs = _check_pairs(pairs)
    k = len(pairs)
    if k < 3 or min(len(p[0]) for p in pairs) < 4:
        raise ReconError("too_few_planes", "Finding moved planes needs 3 or more planes of 4 or more points each.")
    own = np.array([_rms_transfer(homography_dlt(x1, x2), x1, x2) for x1, x2 in pairs])
    T1 = normalizing_transform_2d(np.vstack([p[0] for p in pairs]))
    T2 = normalizing_transform_2d(np.vstack([p[1] for p in pairs]))
    pairs_n = [(apply_homography(T1, x1), apply_homography(T2, x2)) for x1, x2 in pairs]
    back = np.linalg.inv(T2)

    def excess_for(H0, e):
        out = []
        for p, ((x1n, x2n), (x1, x2)) in enumerate(zip(pairs_n, pairs)):
            Hp = back @ (H0 + np.outer(e, _a_from_points(H0, e, x1n, x2n))) @ T1
            out.append(_rms_transfer(Hp, x1, x2) - own[p])
        return np.array(out)

    best = None
    for i in range(k):
        for j in range(i + 1, k):
            try:
                H0, e, _ = _family_init([pairs_n[i], pairs_n[j]])
            except ReconError:
                continue
            ex = excess_for(H0, e)
            static = ex <= threshold
            key = (int(static.sum()), -float(np.sum(np.minimum(ex, threshold))))
            if best is None or key > best[0]:
                best = (key, static)
    if best is None:
        raise ReconError("degenerate_homography", "No two planes define a camera motion.")
    static = best[1]
    idx = np.flatnonzero(static)
    if len(idx) >= 2:  # refit the family on every static plane, then judge all planes again
        subset = [pairs_n[p] for p in idx]
        H0, e, _ = _fit_family(subset, *_family_init(subset))
        static = excess_for(H0, e) <= threshold
    return [int(p) for p in np.flatnonzero(~static)]


def infinite_homography_check(
    infinite: np.ndarray, observations: np.ndarray, planes, *, spans: list | None = None, min_points: int = 12
) -> list[float]:
    """Distance of each infinite homography from the span of the planes' homographies.

    Proposition 5: for views 0 and i, the infinite homography H^{0i} lies (up to scale) in the
    4-D span of every plane's homography of the same two views, measured here from the image
    points alone. A large residual means the reconstruction's cameras disagree with the images'
    plane homographies (a bad projective reconstruction or wrong tracks). Every plane's
    homography through consistent cameras is in that span, so the check cannot tell which
    plane is the plane at infinity: that is the eigenvector rules' and modulus constraint's job.

    Parameters
    ----------
    infinite : (M - 1, 3, 3)
        H^{0i} in pixels, i = 1..M-1.
    observations : (M, N, 2)
        Pixels, NaN where not seen.
    planes : list of (n_p,) int arrays
        Columns of ``observations`` that lie on one plane each; at least 4 planes (their
        normals not all parallel to one plane) make the span 4-D.
    spans : list, optional
        :func:`plane_spans` of these observations and planes, computed before (a second solve
        of the same photos with other pairs); computed here otherwise.
    min_points : int
        A plane counts for a view pair when this many of its points are seen in both. A
        homography from 4 or 5 points tilts the span: on the block-and-box sample one view
        read 0.32 (a false warning) from such planes, 0.004–0.009 for the others.

    Returns
    -------
    list of M - 1 residuals (:func:`subspace_residual`, 0 = in the span); NaN for a view that
    sees fewer than 4 usable planes.
    """
    if spans is None:
        spans = plane_spans(observations, planes, len(infinite) + 1, min_points=min_points)
    return [float("nan") if sp is None else subspace_residual(sp[1] @ H @ np.linalg.inv(sp[0]), sp[2])
            for H, sp in zip(infinite, spans[1:], strict=True)]


def plane_spans(observations: np.ndarray, planes, num_views: int, *, min_points: int = 12) -> list:
    """For views i = 1..M-1 (index 0: None): the normalising transforms (3, 3) of views 0 and i
    and the rank-4 span of the planes' homographies between them (:func:`rank4_subspace`, in
    normalised image coordinates: in pixels the translation entries dominate), or None for a
    view with fewer than 4 planes of ``min_points`` points seen in both. Observations (M, N, 2)
    px, planes as for :func:`infinite_homography_check`. From the images alone: a second solve
    of the same photos passes them back (``spans``)."""
    out = [None]
    for i in range(1, num_views):
        pairs = []
        for cols in planes:
            cols = np.asarray(cols, int)
            seen = np.isfinite(observations[0, cols, 0]) & np.isfinite(observations[i, cols, 0])
            if seen.sum() >= min_points:
                pairs.append((observations[0, cols[seen]], observations[i, cols[seen]]))
        if len(pairs) < 4:
            out.append(None)
            continue
        T0 = normalizing_transform_2d(np.vstack([p[0] for p in pairs]))
        Ti = normalizing_transform_2d(np.vstack([p[1] for p in pairs]))
        Hs = [Ti @ Hp @ np.linalg.inv(T0) for Hp in refine_two_view_homographies([thin(p) for p in pairs])]
        out.append((T0, Ti, rank4_subspace(Hs)))
    return out
