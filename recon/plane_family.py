"""Least-squares fits of the static family H_p = H_∞ + e a_pᵀ to planes' point pairs (WH02 Prop. 5).

The two views of a static scene share one fundamental matrix F = [e]ₓH_∞; every plane's
homography is a member H_∞ + e a_pᵀ of the family F fixes, with three parameters a_p of its
own. This module fits that family by the first-order geometric (Sampson) error, whose minimum
is σ² times a χ² variable under Gaussian image noise of σ px in both images, and measures what
a plane's own homography would explain beyond it: the error model that
:func:`recon.homography.find_moving_planes` tests against.

Points are given in coordinates normalised by :func:`common_normalization`: the two images
share one scale, so a residual in normalised units is the pixel residual times that scale.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from .errors import ReconError
from .linalg import homogeneous, null_vector, skew
from .projective import fundamental_from_points

#: Forward-difference step of the Jacobian, relative to the norm of each point's homography.
_FD_STEP = 1e-7


@dataclass(frozen=True)
class FamilyFit:
    """The static family fitted to k planes (normalised coordinates): ``H0`` (3, 3) and ``e``
    (3,) shared, ``a`` (k, 3) one row per plane, ``rss`` the sum of squared Sampson errors
    (normalised units²)."""

    H0: np.ndarray
    e: np.ndarray
    a: np.ndarray
    rss: float

    def fundamental(self) -> np.ndarray:
        """(3, 3) F = [e]ₓ H0 of the family (normalised coordinates)."""
        return skew(self.e) @ self.H0


def common_normalization(pairs) -> tuple[np.ndarray, np.ndarray, float]:
    """Similarities T1, T2 (3, 3) centring each image's points, with one scale s for both.

    Hartley's normalisation (H&Z §4.4.4) with the geometric mean of the two images' scales,
    so isotropic noise of σ px in both images is isotropic noise of s σ in both normalised ones.
    pairs: list of (x1 (N_p, 2), x2 (N_p, 2)). Returns (T1, T2, s).
    """
    x1 = np.vstack([p[0] for p in pairs])
    x2 = np.vstack([p[1] for p in pairs])
    c1, c2 = x1.mean(axis=0), x2.mean(axis=0)
    d = np.sqrt(np.linalg.norm(x1 - c1, axis=1).mean() * np.linalg.norm(x2 - c2, axis=1).mean())
    s = np.sqrt(2.0) / max(d, 1e-12)

    def similarity(c):
        return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])

    return similarity(c1), similarity(c2), float(s)


def sampson_residuals(Hs: np.ndarray, h1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Whitened transfer residuals (..., n, 2) of x2 ≃ H x1, one homography per point.

    With f = π(H x1) − x2 and A the 2×2 derivative of π(H x) at x1, noise of σ in both images
    gives f the covariance σ²(I + A Aᵀ) to first order; L⁻¹f with L Lᵀ = I + A Aᵀ has the
    covariance σ² I, and its squared norm is the first-order geometric (Sampson) error
    (H&Z §4.2.6). Hs (..., n, 3, 3), h1 (n, 3) homogeneous x1, x2 (n, 2).
    """
    y = np.einsum("...nij,nj->...ni", Hs, h1)
    w = y[..., 2]
    p = y[..., :2] / w[..., None]
    f = p - x2
    A = (Hs[..., :2, :2] - p[..., :, None] * Hs[..., 2:3, :2]) / w[..., None, None]
    S00 = 1.0 + A[..., 0, 0] ** 2 + A[..., 0, 1] ** 2
    S10 = A[..., 1, 0] * A[..., 0, 0] + A[..., 1, 1] * A[..., 0, 1]
    # det(I + A Aᵀ) = 1 + |A|² + det(A)² >= 1, free of the cancellation in S00 S11 - S10²
    det = 1.0 + np.sum(A ** 2, axis=(-2, -1)) + (A[..., 0, 0] * A[..., 1, 1] - A[..., 0, 1] * A[..., 1, 0]) ** 2
    r0 = f[..., 0] / np.sqrt(S00)
    r1 = (S00 * f[..., 1] - S10 * f[..., 0]) / np.sqrt(S00 * det)
    return np.stack([r0, r1], axis=-1)


def _per_point_jacobian(Hs, h1, x2):
    """Residuals r (n, 2) and their derivatives G (n, 2, 9) with respect to each point's
    homography entries, by forward differences batched over the nine entries."""
    step = _FD_STEP * np.linalg.norm(Hs, axis=(1, 2))  # (n,)
    bumped = np.broadcast_to(Hs, (10, *Hs.shape)).copy()
    for m in range(9):
        bumped[m + 1, :, m // 3, m % 3] += step
    r = sampson_residuals(bumped, h1, x2)  # (10, n, 2)
    G = (r[1:] - r[0]) / step[None, :, None]  # (9, n, 2)
    return r[0], G.transpose(1, 2, 0)


def static_family_from_points(pairs_n) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial H0 (3, 3), e (3,), a (k, 3) of the family H_p = H0 + e a_pᵀ from normalised pairs.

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
    a = np.array([plane_vector_from_points(H0, e, p1, p2) for p1, p2 in pairs_n])
    return H0, e, a


def plane_vector_from_points(H0: np.ndarray, e: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> np.ndarray:
    """Least-squares a (3,) with x2 × (H0 + e aᵀ) x1 = 0 (linear in a); x1, x2 (N, 2)."""
    h1, h2 = homogeneous(x1), homogeneous(x2)
    c = np.cross(h2, h1 @ H0.T)  # (N, 3): x2 × H0 x1
    d = np.cross(h2, np.broadcast_to(e, h2.shape))  # (N, 3): x2 × e ; times (aᵀ x1)
    A = (d[:, :, None] * h1[:, None, :]).reshape(-1, 3)
    sol, *_ = np.linalg.lstsq(A, -c.reshape(-1), rcond=None)
    return sol


def fit_static_family(pairs_n, H0: np.ndarray, e: np.ndarray, a: np.ndarray, *, max_nfev: int | None = None
                      ) -> FamilyFit:
    """Least-squares family (Sampson error of every point) on normalised pairs, from (H0, e, a).

    Levenberg–Marquardt over H0, e and every a_p. The parametrisation has five gauge
    directions (H0 → H0 + e cᵀ with a_p → a_p − c, the scale of e against the a_p, the
    overall scale), which leave every H_p and so every residual unchanged: the fit has
    7 + 3k effective parameters, the fundamental matrix's 7 and three per plane.

    pairs_n: list of k (x1 (N_p, 2), x2 (N_p, 2)); a (k, 3). ``max_nfev`` bounds the
    iterations (the consensus search uses it on its samples).
    """
    k = len(pairs_n)
    sizes = [len(p[0]) for p in pairs_n]
    h1 = homogeneous(np.vstack([p[0] for p in pairs_n]))
    x2 = np.vstack([p[1] for p in pairs_n])
    plane = np.repeat(np.arange(k), sizes)

    def split(x):
        return x[:9].reshape(3, 3), x[9:12], x[12:].reshape(k, 3)

    def members(x):
        H0_, e_, a_ = split(x)
        return (H0_[None] + e_[None, :, None] * a_[:, None, :])[plane]

    def fun(x):
        return sampson_residuals(members(x), h1, x2).reshape(-1)

    def jac(x):
        _, e_, a_ = split(x)
        _, G = _per_point_jacobian(members(x), h1, x2)  # (n, 2, 9), entry 3j + l is H[j, l]
        Gm = G.reshape(len(plane), 2, 3, 3)
        J = np.zeros((len(plane), 2, 12 + 3 * k))
        J[:, :, :9] = G
        J[:, :, 9:12] = np.einsum("nrjl,nl->nrj", Gm, a_[plane])
        Ja = np.einsum("nrjl,j->nrl", Gm, e_)
        for p in range(k):
            J[plane == p, :, 12 + 3 * p:15 + 3 * p] = Ja[plane == p]
        return J.reshape(-1, 12 + 3 * k)

    scale = np.linalg.norm(H0)
    x0 = np.concatenate([H0.reshape(9) / scale, e / scale, np.asarray(a, float).reshape(-1)])
    res = least_squares(fun, x0, jac=jac, method="lm", xtol=1e-8, ftol=1e-8, max_nfev=max_nfev)
    H0_, e_, a_ = split(res.x)
    return FamilyFit(H0_, e_, a_, float(res.fun @ res.fun))



def residual_beyond_homography(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> float:
    """The part of the pairs' squared Sampson error under H (3, 3) that no homography near H
    explains: the residual of one Gauss–Newton step of their own homography fit from H.

    The whitened residuals (2N,) are projected off the 8-D tangent space of homographies at H
    (the nine entries' derivatives, H's own scale direction removed). Under noise of σ with H
    near the truth this is σ² χ²(max(2N − 8, 0)), as in a linear model; an own fit run to its
    minimum is not: on a small patch the perspective part of a homography is so loosely fixed
    that the fit bends to absorb noise. x1, x2 (N, 2) normalised, as for :func:`sampson_residuals`.
    """
    Hs = np.broadcast_to(H, (len(x1), 3, 3)).copy()
    r, G = _per_point_jacobian(Hs, homogeneous(x1), x2)
    h = H.reshape(9) / np.linalg.norm(H)
    tangent = np.linalg.svd(np.eye(9) - np.outer(h, h))[0][:, :8]  # orthonormal basis of h⊥
    J = G.reshape(-1, 9) @ tangent
    r = r.reshape(-1)
    step, *_ = np.linalg.lstsq(J, r, rcond=None)
    rest = r - J @ step
    return float(rest @ rest)


def own_homography_rss(H: np.ndarray, x1: np.ndarray, x2: np.ndarray) -> float:
    """Minimum squared Sampson error of the pairs x1, x2 (N, 2) (normalised) under a homography
    of their own, refined by Levenberg–Marquardt over its nine entries from H (3, 3), e.g. their
    DLT (the scale is a gauge direction the damping leaves alone). 0 for N <= 4, which a
    homography through the points fits exactly. Under noise of σ it is about σ² χ²(2N − 8) (a
    little less: on a small patch the fit bends to absorb noise); what matters to its use,
    comparing which planes a family leaves out, is that it is the same whatever the family."""
    if len(x1) <= 4:
        return 0.0
    h1 = homogeneous(x1)

    def fun(h):
        return sampson_residuals(np.broadcast_to(h.reshape(3, 3), (len(x1), 3, 3)), h1, x2).reshape(-1)

    h0 = np.reshape(H, 9) / np.linalg.norm(H)
    with np.errstate(divide="ignore", invalid="ignore"):  # a trial step may send a point to infinity
        start = fun(h0)
        res = least_squares(fun, h0, method="lm", xtol=1e-10, ftol=1e-10)
    # the better of the start and the fit: LM only returns finite steps, but a start that is
    # not finite (H sends a point to infinity) leaves nothing to compare
    best = min((float(r @ r) for r in (start, res.fun) if np.isfinite(r).all()), default=np.inf)
    return best
