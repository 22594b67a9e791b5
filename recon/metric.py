"""Metric stratum: K from the infinite homographies, and the metric upgrade [ZWH05 §5].

With constant intrinsics the image of the absolute conic ω = K⁻ᵀK⁻¹ satisfies
ω = (H^{0i})⁻ᵀ ω (H^{0i})⁻¹ for every infinite homography scaled to det 1 (H&Z §19.5); this is
linear in ω's six entries, and the constraints of the intrinsics model (zero skew, square
pixels) are linear too.
"""

from __future__ import annotations

import numpy as np

from .errors import ReconError
from .linalg import nearest_rotation

#: Symmetric basis matrices for each intrinsics model (ω = Σ c_k B_k).
_SYM = [(0, 0), (0, 1), (0, 2), (1, 1), (1, 2), (2, 2)]


def _basis(intrinsics: str, principal_point=None) -> list[np.ndarray]:
    """Basis of ω under an intrinsics model; with a known ``principal_point`` (2,) c,
    ω = C⁻ᵀ ω₀ C⁻¹ with C = [[1, 0, c_x], [0, 1, c_y], [0, 0, 1]] and ω₀ free of its (0, 2) and
    (1, 2) entries (the IAC of K with its principal point at the origin)."""
    E = []
    for a, b in _SYM:
        B = np.zeros((3, 3))
        B[a, b] = B[b, a] = 1.0
        E.append(B)
    if intrinsics == "general":
        basis = E
    elif intrinsics == "zero_skew":  # ω_12 = 0  <=>  s = 0
        basis = [E[0], E[2], E[3], E[4], E[5]]
    elif intrinsics == "square_pixels":  # and ω_11 = ω_22  <=>  f_u = f_v
        basis = [E[0] + E[3], E[2], E[4], E[5]]
    else:
        raise ReconError(
            "bad_intrinsics_model",
            f"intrinsics={intrinsics!r} is not one of 'general', 'zero_skew', 'square_pixels'.",
        )
    if principal_point is None:
        return basis
    C_inv = np.eye(3)
    C_inv[:2, 2] = -np.asarray(principal_point, float)
    centred = [B for B in basis if B[0, 2] == 0 and B[1, 2] == 0]
    return [C_inv.T @ B @ C_inv for B in centred]


def iac_from_infinite_homographies(
    homographies: np.ndarray, intrinsics: str = "general", principal_point: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Linear least-squares image of the absolute conic.

    Parameters
    ----------
    homographies : (K, 3, 3)
        Infinite homographies H^{0i} (any scale; each is scaled to det 1 here).
    intrinsics : {"general", "zero_skew", "square_pixels"}
    principal_point : (2,), optional
        A known principal point, in the homographies' frame: ω then has the principal point
        exactly there (one or two fewer unknowns than the model alone).

    Returns
    -------
    omega (3, 3) symmetric, with positive trace (not necessarily positive definite);
    singular values (n,) of the stacked system, smallest last.
    """
    basis = _basis(intrinsics, principal_point)
    rows = []
    for H in homographies:
        d = np.linalg.det(H)
        if abs(d) < 1e-300:
            raise ReconError("degenerate_homography", "An infinite homography is singular.")
        Hs = H / np.cbrt(d)
        cols = [(Hs.T @ B @ Hs - B)[tuple(np.array(_SYM).T)] for B in basis]
        rows.append(np.stack(cols, axis=1))
    A = np.vstack(rows)
    _, s, Vt = np.linalg.svd(A)
    c = Vt[-1]
    omega = sum(ci * B for ci, B in zip(c, basis))
    if np.trace(omega) < 0:
        omega = -omega
    return omega, s


def nearest_positive_definite(omega: np.ndarray, floor: float = 1e-6) -> np.ndarray:
    """Clip the eigenvalues of a symmetric (3, 3) matrix to at least ``floor`` × the largest."""
    w, V = np.linalg.eigh(0.5 * (omega + omega.T))
    w = np.maximum(w, floor * w.max())
    return (V * w) @ V.T


def intrinsics_from_iac(omega: np.ndarray) -> np.ndarray:
    """K (3, 3), upper triangular with K[2, 2] = 1 and positive diagonal, from ω = K⁻ᵀK⁻¹.

    Raises ``conic_not_positive_definite`` when ω has a non-positive eigenvalue.
    """
    w = np.linalg.eigvalsh(0.5 * (omega + omega.T))
    if w.min() <= 0:
        raise ReconError(
            "conic_not_positive_definite",
            "The image of the absolute conic from the infinite homographies is not positive definite "
            f"(eigenvalues {np.array2string(w, precision=3)}): the plane at infinity is wrong or the "
            "data too noisy. Add views, constrain the intrinsics (--intrinsics zero_skew or "
            "square_pixels) or enable refinement.",
        )
    L = np.linalg.cholesky(0.5 * (omega + omega.T))
    K = np.linalg.inv(L.T)  # upper triangular with a positive diagonal
    return K / K[2, 2]


def metric_from_affine(
    cameras: np.ndarray, points: np.ndarray, K: np.ndarray, at_infinity: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Euclidean cameras and points from affine ones and K.

    Parameters
    ----------
    cameras : (M, 3, 4)
        Affine cameras, camera 0 = [I | 0], mapping to the same image frame as K.
    points : (N, 4)
        Affine points (finite ones with last entry 1, at infinity with 0).
    K : (3, 3)
    at_infinity : (N,) bool, optional

    Returns
    -------
    rotations (M, 3, 3), translations (M, 3), points (N, 4), scale (M,)
        ``cam_from_world = [R_i | t_i]`` with camera 0 at the origin and unit baseline
        |C_1 - C_0| = 1; finite points with last entry 1, points at infinity unit 3-vectors
        with last entry 0. ``scale[i]`` is how far P_i K⁻¹ was from a rotation's scale
        (1 when the data are exact).
    """
    N = points.shape[0]
    inf = np.zeros(N, bool) if at_infinity is None else np.asarray(at_infinity, bool)
    H = np.eye(4)
    H[:3, :3] = K
    cams_e = cameras @ H
    X = points @ np.linalg.inv(H).T
    Kinv = np.linalg.inv(K)
    Mi = np.einsum("ij,mjk->mik", Kinv, cams_e[:, :, :3])
    lam = np.cbrt(np.linalg.det(Mi))
    R = nearest_rotation(Mi / lam[:, None, None])
    t = np.einsum("ij,mj->mi", Kinv, cams_e[:, :, 3]) / lam[:, None]
    R[0], t[0] = np.eye(3), np.zeros(3)
    X = X.copy()
    X[~inf] = X[~inf] / X[~inf, 3:]
    if inf.any():
        X[inf, 3] = 0.0
        X[inf, :3] /= np.linalg.norm(X[inf, :3], axis=1, keepdims=True)
    # The affine frame fixes the cameras only up to one common sign: a reconstruction with the
    # points behind every camera reprojects as well. Reflecting points and centres through the
    # origin (X -> -X, t -> -t, R kept) puts them in front; camera 0 = [I | 0] sees depth z.
    if (~inf).any() and np.median(X[~inf, 2]) < 0:
        X[:, :3] *= -1.0
        t = -t
    t, X, _ = fix_scale_gauge(R, t, X)
    return R, t, X, lam


def fix_scale_gauge(
    rotations: np.ndarray, translations: np.ndarray, points: np.ndarray, affine: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Scale a metric reconstruction to unit distance between the centres of cameras 0 and 1.

    Parameters
    ----------
    rotations (M, 3, 3), translations (M, 3)
        ``cam_from_world``; camera 0 at the origin.
    points : (N, 4)
        Finite points with last entry 1 (points at infinity, last entry 0, are unchanged).
    affine : (4, 4), optional
        A map between points of this frame (its translation scales too).

    Returns
    -------
    translations (M, 3), points (N, 4), affine (4, 4) or None
    """
    centers = -np.einsum("mji,mj->mi", rotations, translations)
    baseline = np.linalg.norm(centers[1] - centers[0]) if len(rotations) > 1 else 1.0
    if baseline <= 1e-12:
        raise ReconError("zero_baseline", "The first two cameras have the same centre; the scene has no depth.")
    X = points.copy()
    finite = X[:, 3] != 0
    X[finite, :3] /= baseline
    if affine is not None:
        affine = affine.copy()
        affine[:3, 3] /= baseline
    return translations / baseline, X, affine


def affine_map_from_points(X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """Least-squares affine map A (4, 4) with Y ≈ A X for finite points X, Y (P, 4) (w = 1)."""
    Xh = X / X[:, 3:]
    Yh = Y / Y[:, 3:]
    sol, *_ = np.linalg.lstsq(Xh, Yh[:, :3], rcond=None)
    A = np.eye(4)
    A[:3] = sol.T
    return A


def nearest_similarity(A: np.ndarray, rigid: bool = False) -> np.ndarray:
    """The similarity (4, 4) nearest an affine map A (4, 4): its linear part's polar factor Q
    (orthogonal, a reflection where det < 0) times the mean singular value (1 when ``rigid``),
    A's translation."""
    A = np.asarray(A, float)
    U, S, Vt = np.linalg.svd(A[:3, :3])
    out = np.eye(4)
    out[:3, :3] = (1.0 if rigid else S.mean()) * (U @ Vt)
    out[:3, 3] = A[:3, 3]
    return out


#: each intrinsics model's parameters, in the order the metric bundle adjustment keeps them
INTRINSICS_PARAMS = {
    "general": ("fu", "fv", "u0", "v0", "s"),
    "zero_skew": ("fu", "fv", "u0", "v0"),
    "square_pixels": ("f", "u0", "v0"),
}


def free_intrinsics(model: str, fixed_principal_point: bool = False) -> tuple[str, ...]:
    """The intrinsics the metric bundle adjustment estimates under ``model``
    (:data:`INTRINSICS_PARAMS`, less u0 and v0 when the principal point is known), in the
    order of its parameters and covariance rows."""
    names = INTRINSICS_PARAMS[model]
    return tuple(n for n in names if not (fixed_principal_point and n in ("u0", "v0")))


def intrinsics_vector(K: np.ndarray, model: str) -> np.ndarray:
    """Parameters of K (3, 3) under an intrinsics model -> (n,)."""
    fu, s, u0, fv, v0 = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    if model == "general":
        return np.array([fu, fv, u0, v0, s])
    if model == "zero_skew":
        return np.array([fu, fv, u0, v0])
    return np.array([(fu + fv) / 2.0, u0, v0])


def intrinsics_matrix(k: np.ndarray, model: str) -> np.ndarray:
    """K (3, 3) from the parameters (n,) of an intrinsics model."""
    if model == "general":
        fu, fv, u0, v0, s = k
    elif model == "zero_skew":
        (fu, fv, u0, v0), s = k, 0.0
    else:
        (fu, u0, v0), s = k, 0.0
        fv = fu
    return np.array([[fu, s, u0], [0.0, fv, v0], [0.0, 0.0, 1.0]])
