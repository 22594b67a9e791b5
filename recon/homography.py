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

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from .errors import ReconError
from .linalg import (
    apply_homography,
    homogeneous,
    normalizing_transform_2d,
    null_vector,
    projection_jacobian,
    ransac_iterations,
)
from .plane_family import (
    common_normalization,
    fit_static_family,
    own_homography_rss,
    static_family_from_points,
)
from .plane_search import Judge, sampled_families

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


def _pack(H0, e, a):
    return np.concatenate([H0.reshape(9), e, a.reshape(-1)])


def _unpack(x, k):
    return x[:9].reshape(3, 3), x[9:12], x[12:].reshape(k, 3)


class _FamilyResiduals:
    """The symmetric transfer residuals of the family H_p = H0 + e a_pᵀ on normalised point
    pairs x1, x2 (n, 2) of the planes ``plane`` (n,) (k planes), as functions of the packed
    parameters x (:func:`_pack`): ``residuals(x)`` (4 n,), the forward π(H h1) - x2 then the
    backward π(H⁻¹ h2) - x1, and ``jacobian(x)`` (4 n, 12 + 3 k) (:func:`_family_jacobian`).
    The transfers of the last x are kept: the solver asks for the Jacobian where it has just
    evaluated the residuals."""

    def __init__(self, plane: np.ndarray, k: int, x1: np.ndarray, x2: np.ndarray):
        self.plane, self.k, self.x1, self.x2 = plane, k, x1, x2
        self.h1, self.h2 = homogeneous(x1), homogeneous(x2)
        self._at = self._transfers = None

    def transfers(self, x: np.ndarray) -> tuple:
        """a (k, 3), e (3,), the planes' H⁻¹ (k, 3, 3), H h1 and H⁻¹ h2 (n, 3) at x."""
        if self._at is None or not np.array_equal(x, self._at):
            H0_, e_, a_ = _unpack(x, self.k)
            Hs = H0_[None] + e_[None, :, None] * a_[:, None, :]  # (k, 3, 3)
            G = np.linalg.inv(Hs)
            self._transfers = (a_, e_, G, np.einsum("nij,nj->ni", Hs[self.plane], self.h1),
                               np.einsum("nij,nj->ni", G[self.plane], self.h2))
            self._at = np.array(x, copy=True)
        return self._transfers

    def residuals(self, x: np.ndarray) -> np.ndarray:
        _, _, _, f, b = self.transfers(x)
        r1 = f[:, :2] / f[:, 2:] - self.x2
        r2 = b[:, :2] / b[:, 2:] - self.x1
        return np.concatenate([r1.reshape(-1), r2.reshape(-1)])

    def jacobian(self, x: np.ndarray) -> np.ndarray:
        a_, e_, G, f, b = self.transfers(x)
        return _family_jacobian(self.plane, self.k, self.h1, f, b, G[self.plane], a_[self.plane], e_)


def _fit_family(pairs_n, H0, e, a):
    """Least-squares (H0, e, a) of the family on normalised pairs, from an initial value
    (Levenberg–Marquardt with the residuals' analytic Jacobian, :class:`_FamilyResiduals`)."""
    k = len(pairs_n)
    plane = np.repeat(np.arange(k), [len(p[0]) for p in pairs_n])
    family = _FamilyResiduals(plane, k, np.vstack([p[0] for p in pairs_n]), np.vstack([p[1] for p in pairs_n]))
    x0 = _pack(H0 / np.linalg.norm(H0), e / np.linalg.norm(H0), a)
    res = least_squares(family.residuals, x0, jac=family.jacobian, method="lm", xtol=1e-12, ftol=1e-12)
    return _unpack(res.x, k)


def _family_jacobian(plane, k, h1, f, b, G, a, e):
    """d residuals / d (H0 (9), e (3), a (k, 3)) of :func:`_fit_family`'s symmetric transfer
    residuals, (4 n, 12 + 3 k): the forward ones r1 = π(H h1) - x2 (n, 2) first, then the
    backward r2 = π(H⁻¹ h2) - x1, with H = H0 + e a_pᵀ of each point's plane (``plane`` (n,)).
    ``f`` = H h1 and ``b`` = H⁻¹ h2 (n, 3), ``G`` (n, 3, 3) each point's H⁻¹, ``a`` (n, 3) its
    plane's a_p. dH = E_ij for H0[i, j], e_i a_pᵀ's row i for e_i, e's column j for a_p[j];
    dH⁻¹ = -H⁻¹ dH H⁻¹, so d b = -H⁻¹ dH b."""
    n = len(plane)
    Jf = projection_jacobian(f)  # (n, 2, 3)
    Jb = -projection_jacobian(b) @ G  # d r2 / d (dH b)
    J = np.zeros((2, n, 2, 12 + 3 * k))
    cols = 12 + 3 * plane[:, None] + np.arange(3)  # (n, 3) each point's a_p columns
    for side, (Jx, x) in enumerate(((Jf, h1), (Jb, b))):
        J[side, :, :, :9] = (Jx[:, :, :, None] * x[:, None, None, :]).reshape(n, 2, 9)
        J[side, :, :, 9:12] = Jx * np.einsum("nj,nj->n", a, x)[:, None, None]
        J[side, np.arange(n)[:, None, None], np.arange(2)[None, :, None], cols[:, None, :]] = \
            (Jx @ e)[:, :, None] * x[:, None, :]
    return J.reshape(4 * n, 12 + 3 * k)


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
    H0, e, a = _fit_family(pairs_n, *static_family_from_points(pairs_n))
    out = []
    for Hn in H0[None] + e[None, :, None] * a[:, None, :]:
        H = np.linalg.inv(T2) @ Hn @ T1
        out.append(H / np.linalg.norm(H))
    return out


#: Significance level of :func:`find_moving_planes` per plane: on static scenes of 12 planes
#: about one scene in a hundred then has a plane flagged.
MOVED_LEVEL = 1e-3


@dataclass(frozen=True)
class MovedPlanes:
    """The test of k planes against the static family (:func:`find_moving_planes`).

    moved : tuple of the indices of planes with ``p_value < level``, ascending
    statistic : (k,) the increase of the summed squared Sampson error (px²) when the plane
        joins the static family, less what its own homography would remove, over σ² (the
        ``sigma`` it was judged with)
    dof : (k,) int, its degrees of freedom min(5, 2N_p − 3)
    p_value : (k,) its p-value: χ²(dof) when σ was given, F(dof, sigma_dof) when estimated;
        NaN for the two planes given as static when only two are
    sigma : (k,) px, the image noise each plane was judged with (given, or estimated from the
        consensus without that plane)
    sigma_dof : (k,) degrees of freedom of that estimate (inf when σ was given)
    consensus : (k,) bool, the planes the static family was finally fitted on
    level : the significance level
    """

    moved: tuple
    statistic: np.ndarray
    dof: np.ndarray
    p_value: np.ndarray
    sigma: np.ndarray
    sigma_dof: np.ndarray
    consensus: np.ndarray
    level: float


def find_moving_planes(pairs, *, level: float = MOVED_LEVEL, sigma: float | None = None, static=None, rng=0,
                       max_samples: int = 60, starts: int = 3) -> MovedPlanes:
    """Test each plane's point pairs against the static scene's family H_∞ + e a_pᵀ (WH02 Prop. 5).

    Model: the points of both images carry independent isotropic Gaussian noise of σ px. A
    plane that stayed put maps its points by a member H_∞ + e a_pᵀ of the family that the
    static scene's fundamental matrix fixes; a plane that moved follows a homography outside
    it. Fits minimise the Sampson error (:func:`recon.plane_family.sampson_residuals`), the
    first-order gold-standard error, whose minimum is σ² times a χ² variable.

    Degrees of freedom. Of a plane's N pairs (4N coordinates) the true points take 2N, so a
    plane fitted with the family known leaves 2N − 3 (its own a_p takes 3), and with its own
    homography 2N − 8 (none below 4 points). The family fitted on a consensus C of static
    planes leaves ν_C = Σ_C (2N_p − 3) − 7 (F's 7 are shared). Adding plane q to the family,
    refitted, raises the minimum by Δ_q ~ σ² χ²(2N_q − 3): the nested models differ by 2N_q
    observations and 3 parameters, and Δ_q is independent of the residual of C without q
    (Cochran, to first order in the noise). Of Δ_q, the part ρ_q that q's own homography would
    remove too is noise whatever q did (2N_q − 8 degrees of freedom), so the statistic is
    Δ_q − ρ_q ~ σ² χ²(d_q), d_q = (2N_q − 3) − max(2N_q − 8, 0) = min(5, 2N_q − 3): the
    likelihood ratio against q's own homography. ρ_q is taken in the tangent space of the
    homographies at q's family member (one Gauss–Newton step,
    :func:`recon.plane_family.residual_beyond_homography`), not from an own fit run to its
    minimum: the perspective part of a small patch's homography is so loosely fixed that
    the full fit bends to absorb noise (40-px patches of 6 points at 2 px: residual 3.2 σ²
    on average where 2N − 8 = 4, and the ratio passed its 10⁻³ quantile 6 times too often).
    The linearised ratio keeps its level about as well as Δ_q against χ²(2N_q − 3) and flags
    more moved planes (at 2 px, 5–12 points spanning 30–60 px: 88 % against 79 % of them).
    A plane needs 3 pairs; with 3 the test has 3 degrees of freedom and little power.

    σ. Given by the caller, q is tested by χ²(d_q). Otherwise σ̂_q² = RSS(C∖q) / ν_{C∖q}
    from the consensus without q, and (Δ_q − ρ_q) / (d_q σ̂_q²) ~ F(d_q, ν_{C∖q}), which
    carries σ̂'s own uncertainty (6 planes of 5 points leave ν = 28, far from ∞). A moved
    plane inside the consensus would inflate σ̂ and hide itself and the others, so no plane
    is judged by a σ̂ its own residual entered, and the consensus is built to keep moved
    planes out: each triple of planes fixes a family, ranked without σ by least trimmed
    squares of the planes' epipolar errors (two small patches fix F poorly); from the best
    ``starts`` the consensus grows one plane at a time while the next passes the test, every
    family refitted (a forward search: each plane added fixes F better, so a moved plane a
    small consensus would accept is refused by the grown one), members that fail are dropped,
    and the largest consensus wins. Of consensuses of one size the one that explains the
    whole scene best wins: the least squared error of the family on the consensus plus every
    other plane's under its own homography (:func:`recon.plane_family.own_homography_rss`),
    the likelihood of the split, since all splits of one size have as many parameters. A
    forward search that took a moved plane in while the family was loose drops a static plane
    in its place; so the winner is then offered every swap of an outside plane for a member
    (not of the planes given as ``static``), and the best swap, grown and tested again, is kept
    while the scene's error falls. Up to k − ⌊k/2⌋ − 1 moved planes are tolerated.

    What the data allow. Two views of a few small patches fix the static family loosely: the
    family can bend to take in a moved plane at a small cost to the static ones (a plane 3000
    σ² off the family fitted on the static planes alone, refitted with them: 13 σ² more), so
    the test cannot flag what a family fitted to the data can explain, though the TRUE family
    would (``scripts/bench_homography.py --tables moved`` reports both rates).

    Parameters
    ----------
    pairs : list of k >= 4 (x1 (N_p, 2), x2 (N_p, 2)), pixels of the same two views, N_p >= 3
    level : per-plane significance level; a plane with a p-value below it moved
    sigma : image noise in px (per coordinate, both images), or None to estimate it
    static : (k,) bool, optional: two or more planes known to be static (other evidence); the
        consensus starts from them instead of from the sampled triples (``max_samples``,
        ``starts``); with two, they are not tested (NaN)
    rng : seed or Generator for the triples sampled when there are more than ``max_samples``
    max_samples, starts : triples ranked (all when there are fewer), and the best ones the
        consensus is grown from

    Returns
    -------
    :class:`MovedPlanes`

    Raises ``too_few_planes`` for fewer than 4 planes, ``no_static_family`` when no three
    planes define a motion, ``bad_argument`` for a level outside (0, 1), σ <= 0 or fewer than
    two static planes given.
    """
    pairs = _check_pairs(pairs)
    k = len(pairs)
    if k < 4:
        raise ReconError("too_few_planes", f"{k} planes given; testing planes against the static family needs 4 "
                         "(one moved plane of 3 leaves two, which cannot test each other).")
    if not 0 < level < 1 or (sigma is not None and not sigma > 0):
        raise ReconError("bad_argument", f"level={level} must lie in (0, 1) and sigma={sigma} be positive or None.")
    T1, T2, s = common_normalization(pairs)
    pairs_n = [(apply_homography(T1, x1), apply_homography(T2, x2)) for x1, x2 in pairs]
    judge = Judge(pairs_n, np.array([len(p[0]) for p in pairs]), s, sigma, level)
    if static is None:
        seeds = sampled_families(pairs_n, np.random.default_rng(rng), max_samples, starts)
    else:
        known = np.flatnonzero(np.asarray(static, bool))
        if len(known) < 2 or len(np.asarray(static)) != k or np.sum(2 * judge.sizes[known] - 3) <= 7:
            raise ReconError("bad_argument", f"static must flag 2 or more of the {k} planes as known to be static, "
                             "with more than the 7 degrees of freedom of the camera motion between them.")
        sub = [pairs_n[p] for p in known]
        seeds = [(tuple(known), fit_static_family(sub, *static_family_from_points(sub)))]
    own = np.array([own_homography_rss(homography_dlt(x1, x2), x1, x2) if len(x1) >= 4 else 0.0
                    for x1, x2 in pairs_n])
    own[~np.isfinite(own)] = 0.0  # no finite own fit: ranked as if its homography explained it all
    best = None
    for triple, fit in seeds:
        found = judge.forward_search(triple, fit)
        if best is None or judge.key(found, own) > judge.key(best, own):
            best = found
        if found.consensus.all():  # no other start can find a larger consensus
            break
    fixed = np.zeros(k, bool) if static is None else np.asarray(static, bool)
    best = judge.exchange(best, own, fixed)
    return MovedPlanes(tuple(int(q) for q in np.flatnonzero(best.p_value < level)), best.statistic,
                       np.minimum(5, 2 * judge.sizes - 3), best.p_value, best.sigma, best.sigma_dof, best.consensus,
                       float(level))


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


def plane_consensus(x1: np.ndarray, x2: np.ndarray, threshold: float, rng: np.random.Generator, *,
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
