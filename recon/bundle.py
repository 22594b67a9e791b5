"""Sparse bundle adjustment: projective and metric, on one Schur-complement Levenberg–Marquardt.

Every observation depends on a few *global* parameters (a camera, the shared intrinsics,
the affine map between the two objects) and on one *point block*. Observations are laid out
densely as (S, N, 2): S *slots* (a view, or a view seen through the affine map A) by N point
blocks, with a mask for the missing ones. The normal equations are reduced to the global
parameters by the Schur complement (H&Z §A6.3), so the cost of an iteration is linear in
the number of points and the solve is a dense system of at most a few hundred unknowns.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable

import numpy as np
from scipy.sparse import csr_matrix

from .linalg import orthogonal_complement, rotation_from_axis_angle, skew, undistort_radial, unit_rows  # noqa: F401

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LMResult:
    """Outcome of :func:`schur_levenberg_marquardt`.

    ``initial_cost`` and ``cost`` are sums of (robustified) squared residuals;
    ``iterations`` counts accepted and rejected steps; ``covariance`` (p, p), when asked for,
    is that of the global parameters at the solution (see :func:`schur_levenberg_marquardt`).
    """

    theta: object
    points: np.ndarray
    initial_cost: float
    cost: float
    iterations: int
    converged: bool
    covariance: np.ndarray | None = None


@dataclass(frozen=True)
class BundleProblem:
    """A bundle-adjustment cost in the form :func:`schur_levenberg_marquardt` minimises.

    Every observation depends on a few global parameters and on one *point block*; the
    observations come in groups of slots (views, or views through a map), group g's arrays
    covering the first N_g point blocks only (points seen in few slots first: a slot need not
    carry the points it never sees).

    Attributes
    ----------
    evaluate : callable
        ``evaluate(theta, points, jacobians) -> [(r, A, B, mask), ...]``, one tuple per group:
        residuals r (S_g, N_g, 2), global Jacobians A (S_g, N_g, 2, q_g) in each slot's
        *local* column order, point Jacobians B (S_g, N_g, 2, d) and mask (S_g, N_g) bool,
        with r = 0 and A, B finite outside the mask. With ``jacobians=False`` A and B may be
        None.
    update : callable
        ``update(theta, points, dtheta (p,), dpoints (N, d)) -> (theta, points)``: the local
        parametrisation (a retraction: cameras and points move on their manifolds).
    theta : object
        The global parameters at the start, opaque to the solver.
    points : (N, ...) array
        The point blocks at the start, opaque to the solver apart from their count.
    slot_index : list of (S_g, q_g) int arrays
        Global index of each local column of group g's A; -1 for a column that slot does not
        have.
    num_params : int
        Number of global parameters p.
    point_dim : int
        Local parameters d of a point block.
    whitening : list of (S_g, N_g, 2, 2) arrays, optional
        L per observation with Lᵀ L its information relative to a nominal observation (the
        identity): residuals and Jacobians are multiplied by it, so the cost and a Huber
        threshold are in nominal units.
    """

    evaluate: Callable
    update: Callable
    theta: object
    points: np.ndarray
    slot_index: list
    num_params: int
    point_dim: int
    whitening: list | None = None

    def groups(self, theta, points, jacobians: bool) -> list:
        """``evaluate`` with each group's residuals and Jacobians whitened."""
        groups = self.evaluate(theta, points, jacobians)
        if self.whitening is None:
            return groups
        return [_whiten(g, L, jacobians) for g, L in zip(groups, self.whitening)]

    def residuals(self, theta, points) -> np.ndarray:
        """All (whitened) residuals as one vector (R,), R = Σ_g 2 S_g N_g; 0 where unseen."""
        return np.concatenate([g[0].reshape(-1) for g in self.groups(theta, points, False)])

    def residuals_of_step(self, x: np.ndarray) -> np.ndarray:
        """:meth:`residuals` at ``update(theta, points, x[:p], x[p:].reshape(N, d))``: the cost
        as a function of one parameter vector x (p + N d,), x = 0 at the start."""
        p, N = self.num_params, len(self.points)
        theta, points = self.update(self.theta, self.points, x[:p], x[p:].reshape(N, self.point_dim))
        return self.residuals(theta, points)

    def jacobian_sparsity(self) -> csr_matrix:
        """Sparsity (R, p + N d) of the Jacobian of :meth:`residuals_of_step`: an observed
        residual depends on its slot's global parameters and on its point block."""
        p, d = self.num_params, self.point_dim
        rows, cols, offset = [], [], 0
        for (_, _, _, mask), si in zip(self.groups(self.theta, self.points, False), self.slot_index):
            S, n = mask.shape
            s_idx, k_idx = np.nonzero(mask)
            first = offset + 2 * (s_idx * n + k_idx)  # each observation's u row; v is the next
            for s in range(S):
                own = si[s][si[s] >= 0]
                r = (first[s_idx == s][:, None] + np.arange(2)).reshape(-1)
                rows.append(np.repeat(r, len(own)))
                cols.append(np.tile(own, len(r)))
            point_cols = p + d * k_idx[:, None] + np.arange(d)  # (K, d)
            for c in range(2):
                rows.append(np.repeat(first + c, d))
                cols.append(point_cols.reshape(-1))
            offset += 2 * S * n
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        return csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(offset, p + d * len(self.points)))


def _robust_weights(r: np.ndarray, mask: np.ndarray, huber: float | None) -> tuple[np.ndarray, float]:
    """Per-observation IRLS weights (S, N) and the robust cost for residuals r (S, N, 2)."""
    e2 = np.sum(r**2, axis=-1) * mask
    if huber is None:
        return mask.astype(float), float(e2.sum())
    e = np.sqrt(e2)
    w = np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-300)) * mask
    cost = np.where(e <= huber, e2, 2.0 * huber * e - huber**2) * mask
    return w, float(cost.sum())


def _whiten(group: tuple, L: np.ndarray, jac: bool) -> tuple:
    """(r, A, B, mask) with each observation's residual (2,) and Jacobian rows multiplied by L
    (S, N, 2, 2)."""
    r, A, B, mask = group
    r = np.einsum("snij,snj->sni", L, r)
    if jac:
        A = L @ A
        B = L @ B
    return r, A, B, mask


def _contiguous_runs(slot_index: np.ndarray) -> list[tuple[int, int, int, int]]:
    """(slot, local start, global start, length) of each run of consecutive global columns.

    Slices over these runs scatter a slot's columns into the global ones without fancy
    indexing; columns with index -1 belong to no parameter and are skipped.
    """
    runs = []
    for s, row in enumerate(slot_index):
        start = None
        for c in range(len(row) + 1):
            if start is not None and (c == len(row) or row[c] != row[c - 1] + 1 or row[c] < 0):
                runs.append((s, start, int(row[start]), c - start))
                start = None
            if c < len(row) and row[c] >= 0 and start is None:
                start = c
    return runs


#: the stall test's absolute floor (squared nominal pixels, summed over the last k steps): a
#: cost lower by 0.01 moves the parameters by about 0.1 of their σ
STALL_ABS = 1e-2


def schur_levenberg_marquardt(
    problem: BundleProblem,
    *,
    max_iterations: int = 100,
    ftol: float = 1e-8,
    huber: float | None = None,
    stall: tuple[int, float] = (5, 5e-6),
    covariance: bool = False,
) -> LMResult:
    """Minimise a bundle-adjustment cost with the Schur complement on point blocks.

    Parameters
    ----------
    problem : BundleProblem
        The residuals, their Jacobians, the local parametrisation and the start.
    huber : float, optional
        Huber threshold on each observation's (whitened) 2-D residual, by reweighting (IRLS).
    stall : (k, tol)
        With ``huber``, also stop when the last k accepted steps together lowered the cost
        by less than ``tol`` of it, or by less than ``STALL_ABS`` (squared nominal pixels:
        parameters moving by a small fraction of their σ): reweighted Huber converges
        linearly and would otherwise creep on for many iterations of no statistical
        consequence.
    covariance : bool
        Also return the covariance of the global parameters: σ̂² S⁺, with S the Schur
        complement of the point blocks in the Gauss-Newton matrix at the solution (IRLS
        weights included) and σ̂² the cost over its degrees of freedom. The pseudo-inverse
        leaves the gauge freedoms out; parameters they do not touch (the intrinsics) are
        unaffected by them.

    Returns
    -------
    LMResult
    """
    p = problem.num_params
    slot_indices = problem.slot_index
    ev = problem.groups
    update = problem.update
    theta, points = problem.theta, problem.points
    idxs = [np.where(si < 0, p, si) for si in slot_indices]  # dummy column p, dropped before the solve
    runs = [_contiguous_runs(si) for si in slot_indices]

    def weighted(groups):
        out = [_robust_weights(g[0], g[3], huber) for g in groups]
        return [w for w, _ in out], float(sum(c for _, c in out))

    def normal_equations(groups, ws):
        """The groups' normal equations summed; group g's blocks are the first N_g points."""
        N, d = len(points), groups[0][2].shape[-1]
        Ug, gag = np.zeros((p, p)), np.zeros(p)
        V, gb, Wg = np.zeros((N, d, d)), np.zeros((N, d)), np.zeros((N, p, d))
        for (r_, A_, B_, _), w_, idx, run in zip(groups, ws, idxs, runs):
            U1, g1, V1, gb1, W1 = _normal_equations(r_, A_, B_, w_, idx, run, p)
            n = len(V1)
            Ug += U1
            gag += g1
            V[:n] += V1
            gb[:n] += gb1
            Wg[:n] += W1
        return Ug, gag, V, gb, Wg

    lam, nu = 1e-3, 2.0
    groups = ev(theta, points, True)
    w, cost = weighted(groups)
    initial_cost = cost
    history = [cost]
    converged = False
    it = 0
    while it < max_iterations:
        it += 1
        Ug, gag, V, gb, Wg = normal_equations(groups, w)
        N, d = V.shape[0], V.shape[-1]
        diagV = np.einsum("nii->ni", V)
        scaleV = max(float(diagV.mean()), 1e-12)
        diagU = np.diag(Ug).copy()
        scaleU = max(float(diagU.mean()), 1e-12)
        Wf = np.transpose(Wg, (1, 0, 2)).reshape(p, N * d)
        accepted = False
        while not accepted:
            Vd = V + (lam * (diagV + 1e-9 * scaleV))[:, :, None] * np.eye(d)
            try:
                Vinv = np.linalg.inv(Vd)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            Yg = Wg @ Vinv  # (N, p, d)
            Sg = Ug - np.transpose(Yg, (1, 0, 2)).reshape(p, N * d) @ Wf.T
            Sg[np.diag_indices(p)] += lam * (diagU + 1e-9 * scaleU)
            rhs = gag - np.transpose(Yg, (1, 0, 2)).reshape(p, N * d) @ gb.reshape(N * d)
            try:
                dtheta = -np.linalg.solve(Sg, rhs) if p else np.zeros(0)
            except np.linalg.LinAlgError:
                lam *= 10.0
                continue
            dpoints = -(Vinv @ (gb + (dtheta @ Wf).reshape(N, d))[..., None])[..., 0]
            theta_new, points_new = update(theta, points, dtheta, dpoints)
            _, cost_new = weighted(ev(theta_new, points_new, False))
            # the decrease the damped Gauss-Newton model predicts for the squared residuals
            damping = lam * (dtheta @ ((diagU + 1e-9 * scaleU) * dtheta)
                             + np.sum((diagV + 1e-9 * scaleV) * dpoints**2))
            predicted = -(dtheta @ gag + np.sum(dpoints * gb)) + damping
            log.debug("LM it %d lambda %.3g cost %.6g -> %.6g", it, lam, cost, cost_new)
            if np.isfinite(cost_new) and cost_new < cost:
                accepted = True
                rel = (cost - cost_new) / max(cost, 1e-300)
                gain = (cost - cost_new) / max(predicted, 1e-300)  # Nielsen's update of λ
                lam = max(lam * max(1.0 / 3.0, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3), 1e-12)
                nu = 2.0
                theta, points = theta_new, points_new
                cost = cost_new
                history.append(cost)
                k, tol = stall
                if rel < ftol or (huber is not None and len(history) > k
                                  and history[-k - 1] - cost < max(tol * cost, STALL_ABS)):
                    converged = True
            else:
                lam *= nu
                nu *= 2.0
                it += 1
                if lam > 1e12 or it >= max_iterations:
                    converged = lam > 1e12
                    break
        if converged or not accepted:
            break
        groups = ev(theta, points, True)
        w, cost = weighted(groups)
    cov = None
    if covariance:
        groups = ev(theta, points, True)
        w, cost = weighted(groups)
        Ug, _, V, _, Wg = normal_equations(groups, w)
        Vinv = np.linalg.pinv(V)  # a point seen once has a singular block: it carries no information
        N, d = V.shape[0], V.shape[-1]
        Yg = np.transpose(Wg @ Vinv, (1, 0, 2)).reshape(p, N * d)
        reduced = Ug - Yg @ np.transpose(Wg, (1, 0, 2)).reshape(p, N * d).T
        dof = max(2 * sum(int(g[3].sum()) for g in groups) - p - d * N, 1)
        # Jacobi scaling first: pixels, radians and unit-sphere steps differ by orders of magnitude,
        # and the cut-off must only drop the gauge directions.
        D = 1.0 / np.sqrt(np.maximum(np.diag(reduced), 1e-300))
        cov = (cost / dof) * D[:, None] * np.linalg.pinv(D[:, None] * reduced * D, rcond=1e-10, hermitian=True) * D
    return LMResult(theta, points, initial_cost, cost, it, converged, cov)


def _normal_equations(r, A, B, w, idx, runs, p):
    """Gauss-Newton normal equations of weighted residuals, split for the Schur complement.

    r (S, N, 2), A (S, N, 2, q), B (S, N, 2, d), IRLS weights w (S, N); ``idx`` (S, q) global
    column of each local one (p for none) and ``runs`` from :func:`_contiguous_runs`.
    Returns Ug (p, p), gag (p,) for the global parameters, V (N, d, d), gb (N, d) for the
    point blocks and their coupling Wg (N, p, d).
    """
    S, _, _, q = A.shape
    # w is 0 outside the mask and evaluate() keeps A, B finite there, so a product masks.
    sw = np.sqrt(w)[..., None]
    rw = r * sw
    Aw = A * sw[..., None]
    Bw = B * sw[..., None]
    N, d = Bw.shape[1], Bw.shape[-1]
    Af = Aw.reshape(S, N * 2, q)  # BLAS-friendly layouts of the same numbers
    Ft = np.swapaxes(Af, 1, 2)
    U = Ft @ Af  # (S, q, q)
    ga = (Ft @ rw.reshape(S, N * 2, 1))[..., 0]  # (S, q)
    Bn = np.transpose(Bw, (1, 0, 2, 3)).reshape(N, S * 2, d)
    V = np.swapaxes(Bn, 1, 2) @ Bn  # (N, d, d)
    gb = (np.swapaxes(Bn, 1, 2) @ np.transpose(rw, (1, 0, 2)).reshape(N, S * 2, 1))[..., 0]  # (N, d)
    W = np.swapaxes(Aw, -1, -2) @ Bw  # (S, N, q, d)
    # Point-to-global coupling in global coordinates: Wg[n] = sum_s G_s^T W[s, n].
    Wg = np.zeros((N, p, d))
    for s_, local, glob, length in runs:
        Wg[:, glob : glob + length] += W[s_, :, local : local + length]
    Ug = np.zeros((p + 1, p + 1))
    np.add.at(Ug, (idx[:, :, None], idx[:, None, :]), U)
    gag = np.zeros(p + 1)
    np.add.at(gag, idx, ga)
    return Ug[:p, :p], gag[:p], V, gb, Wg


def projection_jacobian(x: np.ndarray) -> np.ndarray:
    """d pi(x) / d x for pi(x) = x[:2] / x[2]: x (..., 3) -> (..., 2, 3)."""
    inv = 1.0 / x[..., 2]
    J = np.zeros(x.shape[:-1] + (2, 3))
    J[..., 0, 0] = inv
    J[..., 1, 1] = inv
    J[..., 0, 2] = -x[..., 0] * inv**2
    J[..., 1, 2] = -x[..., 1] * inv**2
    return J


def projective_problem(
    cameras: np.ndarray,
    points: np.ndarray,
    observations: np.ndarray,
    *,
    radial_center: np.ndarray | None = None,
    radial_scale: float = 1.0,
    undistorted: np.ndarray | None = None,
) -> BundleProblem:
    """The cost of :func:`projective_bundle_adjustment` (same arguments) as a
    :class:`BundleProblem`: theta = (cameras (M, 3, 4) of unit norm, λ), points (N, 4) unit;
    camera 0's 11 local parameters map to none (-1 in the slot index), so it stays fixed."""
    M = cameras.shape[0]
    mask = np.all(np.isfinite(observations), axis=-1)
    obs = np.where(mask[..., None], observations, 0.0)
    scale = np.linalg.norm(cameras.reshape(M, 12), axis=1)
    cams0 = cameras / scale[:, None, None]

    use_radial = radial_center is not None
    if use_radial:
        d = obs - radial_center
        d_rho2 = d * (np.sum(d**2, axis=-1, keepdims=True) / radial_scale**2)  # du/dλ
        if undistorted is not None:
            d_rho2[:, np.asarray(undistorted, bool)] = 0.0

    def evaluate(theta, X, jac):
        cams, lam = theta
        x = np.einsum("mij,nj->mni", cams, X)
        target = obs + lam * d_rho2 if use_radial else obs
        with np.errstate(divide="ignore", invalid="ignore"):
            r = x[..., :2] / x[..., 2:3] - target
        ok = mask & np.isfinite(r).all(-1)
        r = np.where(ok[..., None], r, 0.0)
        if not jac:
            return r, None, None, ok
        Jp = projection_jacobian(np.where(ok[..., None], x, 1.0))  # (M, N, 2, 3)
        Uc = orthogonal_complement(cams.reshape(M, 12)).reshape(M, 3, 4, 11)
        dx_dc = np.einsum("nc,mrck->mnrk", X, Uc)  # (M, N, 3, 11)
        A = Jp @ dx_dc
        if use_radial:
            A = np.concatenate([A, -np.where(ok[..., None], d_rho2, 0.0)[..., None]], axis=-1)
        Bp = orthogonal_complement(X)  # (N, 4, 3)
        dx_dX = np.einsum("mrc,ncd->mnrd", cams, Bp)
        B = Jp @ dx_dX
        return r, A, B, ok

    def update(theta, X, dtheta, dX):
        cams, lam = theta
        Uc = orthogonal_complement(cams.reshape(M, 12))  # (M, 12, 11)
        step = np.zeros((M, 11))
        step[1:] = dtheta[: 11 * (M - 1)].reshape(M - 1, 11)
        new = cams.reshape(M, 12) + np.einsum("mck,mk->mc", Uc, step)
        new[0] = cams.reshape(M, 12)[0]
        new = unit_rows(new).reshape(M, 3, 4)
        Bp = orthogonal_complement(X)
        Xn = unit_rows(X + np.einsum("ncd,nd->nc", Bp, dX))
        return (new, lam + (dtheta[-1] if use_radial else 0.0)), Xn

    q = 12 if use_radial else 11
    p = 11 * (M - 1) + (1 if use_radial else 0)
    slot_index = np.full((M, q), -1)
    for m in range(1, M):
        slot_index[m, :11] = (m - 1) * 11 + np.arange(11)
    if use_radial:
        slot_index[:, 11] = p - 1
    return BundleProblem(
        evaluate=lambda theta, X, jac: [evaluate(theta, X, jac)], update=update, theta=(cams0, 0.0),
        points=unit_rows(points), slot_index=[slot_index], num_params=p, point_dim=3,
    )


def projective_bundle_adjustment(
    cameras: np.ndarray,
    points: np.ndarray,
    observations: np.ndarray,
    *,
    max_iterations: int = 100,
    huber: float | None = None,
    radial_center: np.ndarray | None = None,
    radial_scale: float = 1.0,
    undistorted: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, LMResult, float]:
    """Projective bundle adjustment with the gauge P_0 fixed.

    Cameras and points are kept as unit vectors and moved on their spheres (11 and 3
    local parameters), so neither has a free scale.

    Parameters
    ----------
    cameras : (M, 3, 4)
        Initial cameras; camera 0 is held fixed.
    points : (N, 4)
        Initial homogeneous points.
    observations : (M, N, 2)
        Image points, NaN where not seen (in the coordinates the cameras map to).
    huber : float, optional
        Huber threshold in the units of ``observations``.
    radial_center : (2,), optional
        Also estimate one radial coefficient λ shared by all views, about this centre (see
        :func:`undistort_radial`; ``radial_scale`` normalises the radius), in the units of
        ``observations``.
    undistorted : (N,) bool, optional
        Columns observed free of distortion (vanishing points of undistorted lines): λ does
        not apply to them.

    Returns
    -------
    cameras (M, 3, 4), points (N, 4), LMResult, λ (0 when not estimated)
    """
    M = cameras.shape[0]
    scale = np.linalg.norm(cameras.reshape(M, 12), axis=1)
    problem = projective_problem(cameras, points, observations, radial_center=radial_center,
                                 radial_scale=radial_scale, undistorted=undistorted)
    res = schur_levenberg_marquardt(problem, max_iterations=max_iterations, huber=huber)
    cams, lam = res.theta
    cams = cams * scale[:, None, None]
    cams[0] = cameras[0]
    return cams, res.points, res, float(lam)


INTRINSICS_PARAMS = {
    "general": ("fu", "fv", "u0", "v0", "s"),
    "zero_skew": ("fu", "fv", "u0", "v0"),
    "square_pixels": ("f", "u0", "v0"),
}


def free_intrinsics(model: str, fixed_principal_point: bool = False) -> tuple[str, ...]:
    """The intrinsics the metric adjustment estimates under ``model``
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


@dataclass(frozen=True)
class MetricModel:
    """Parameters of a metric reconstruction with one shared camera.

    K (3, 3); radial (scalar k1 of x_d = x_n (1 + k1 |x_n|²) on normalised coordinates);
    rotations (M, 3, 3) and translations (M, 3) with ``cam_from_world = [R | t]`` and
    camera 0 = [I | 0]; affine (4, 4) or None, the map with Y = affine @ X for paired points;
    points (N, 4) unit homogeneous.
    """

    K: np.ndarray
    radial: float
    rotations: np.ndarray
    translations: np.ndarray
    affine: np.ndarray | None
    points: np.ndarray


@dataclass(frozen=True)
class MetricProblem:
    """The cost of :func:`metric_bundle_adjustment` as a :class:`BundleProblem`, and how its
    parameters map back to a :class:`MetricModel`.

    theta = (intrinsics vector (n,), k1, rotations (M, 3, 3), translations (M, 3), A (4, 4) or
    None); the point blocks (B, 4) are the columns ``block_cols`` (B,) of the observations,
    the X columns of the ``merged`` (P, 2) pairs first, whose Y columns are A X.
    """

    problem: BundleProblem
    num_columns: int
    block_cols: np.ndarray
    merged: np.ndarray
    intrinsics: str
    initial_affine: np.ndarray | None

    def model(self, theta, points: np.ndarray) -> MetricModel:
        """The :class:`MetricModel` of parameters ``theta`` and point blocks (B, 4)."""
        k, k1, R, t, Aff = theta
        use_affine = len(self.merged) > 0
        out = np.empty((self.num_columns, 4))
        out[self.block_cols] = points
        if use_affine:
            col_to_block = -np.ones(self.num_columns, int)
            col_to_block[self.block_cols] = np.arange(len(self.block_cols))
            out[self.merged[:, 1]] = unit_rows(points[col_to_block[self.merged[:, 0]]] @ Aff.T)
        return MetricModel(
            K=intrinsics_matrix(k, self.intrinsics),
            radial=float(k1),
            rotations=R,
            translations=t,
            affine=Aff if use_affine else self.initial_affine,
            points=out,
        )


def metric_problem(
    model: MetricModel,
    observations: np.ndarray,
    *,
    pairs: np.ndarray | None = None,
    at_infinity: np.ndarray | None = None,
    intrinsics: str = "general",
    refine_radial: bool = False,
    observation_covariance: np.ndarray | None = None,
    undistorted: np.ndarray | None = None,
    affine_model: str = "affine",
    principal_point: np.ndarray | None = None,
) -> MetricProblem:
    """The cost :func:`metric_bundle_adjustment` minimises (the same arguments, less the
    solver's), as a :class:`MetricProblem`."""
    M, N = observations.shape[:2]
    inf = np.zeros(N, bool) if at_infinity is None else np.asarray(at_infinity, bool)
    merged = []
    used = set()
    if pairs is not None and model.affine is not None:
        for i, j in np.asarray(pairs, int):
            if i == j or inf[i] or inf[j] or i in used or j in used:
                continue
            merged.append((i, j))
            used.update((i, j))
    merged = np.array(merged, int).reshape(-1, 2)
    use_affine = len(merged) >= 5
    if not use_affine:
        merged = merged[:0]
    # Point blocks: every column that is not a Y of a merged pair, the merged X columns first.
    # Two groups of slots: the M views of every block, and (with A) the M views of the Y
    # points through A, which only the first P blocks (the merged pairs) have.
    is_y = np.zeros(N, bool)
    is_y[merged[:, 1]] = True
    rest = np.flatnonzero(~is_y)
    rest = rest[~np.isin(rest, merged[:, 0])]
    block_cols = np.concatenate([merged[:, 0], rest]).astype(int)
    P = len(merged)
    obs = [observations[:, block_cols]] + ([observations[:, merged[:, 1]]] if use_affine else [])
    masks = [np.all(np.isfinite(o), axis=-1) for o in obs]
    obs = [np.where(m[..., None], o, 0.0) for o, m in zip(obs, masks)]
    block_inf = inf[block_cols]
    pinhole = [np.zeros(o.shape[:2] + (1,), bool) for o in obs]  # what k1 leaves alone (never a Y point)
    if undistorted is not None:
        pinhole[0][:, :, 0] = np.asarray(undistorted, bool)[block_cols][None]
    L = None
    if observation_covariance is not None:
        Lobs = whitening_from_covariance(observation_covariance)
        L = [Lobs[:, block_cols]] + ([Lobs[:, merged[:, 1]]] if use_affine else [])

    names = INTRINSICS_PARAMS[intrinsics]
    nk = len(names)
    free = np.array([names.index(n) for n in free_intrinsics(intrinsics, principal_point is not None)], int)
    nf = len(free)  # the intrinsics that are parameters; the local columns keep all nk
    nr = 1 if refine_radial else 0
    if affine_model not in ("affine", "similarity", "rigid"):
        raise ValueError(f"affine_model must be 'affine', 'similarity' or 'rigid', not {affine_model!r}")
    similarity = use_affine and affine_model != "affine"
    na = ({"similarity": 7, "rigid": 6}.get(affine_model, 12)) if use_affine else 0
    q = nk + nr + 6 + na
    p = nf + nr + 6 * (M - 1) + na
    slot_index = [np.full((M, q), -1) for _ in obs]
    for g, si in enumerate(slot_index):
        for m in range(M):
            si[m, free] = np.arange(nf)  # a fixed intrinsic's column maps to no parameter
            if refine_radial:
                si[m, nk] = nf
            if m > 0:
                si[m, nk + nr : nk + nr + 6] = nf + nr + 6 * (m - 1) + np.arange(6)
            if g == 1:
                si[m, nk + nr + 6 :] = nf + nr + 6 * (M - 1) + np.arange(na)

    def local_basis(X):
        Bp = orthogonal_complement(X)  # (nb, 4, 3)
        if block_inf.any():
            V = X[block_inf, :3]
            Bi = np.zeros((len(V), 4, 3))
            Bi[:, :3, :2] = orthogonal_complement(V)
            Bp[block_inf] = Bi
        return Bp

    def unpack(theta):
        k, radial, R, t, Aff = theta
        return intrinsics_matrix(k, intrinsics), radial, R, t, Aff

    def project_group(g, K, k1, R, t, Aff, X, Bp):
        """r, A, B, ok (M, n, ...) of group g: every block seen directly (g = 0), or the first P
        blocks' Y = A X (g = 1); A and B None without the blocks' local bases Bp (nb, 4, 3)."""
        Xg = X if g == 0 else X[:P] @ Aff.T
        n_g = len(Xg)
        Y3 = Xg[None, :, :3] @ np.swapaxes(R, 1, 2)  # (M, n, 3)
        y = Y3 + t[:, None, :] * Xg[None, :, 3:4]
        with np.errstate(divide="ignore", invalid="ignore"):
            nrm = y[..., :2] / y[..., 2:3]
        rho = np.sum(nrm**2, axis=-1, keepdims=True)
        k1s = np.where(pinhole[g], 0.0, k1)
        dist = nrm * (1.0 + k1s * rho)
        Kd = K[:2, :2]
        r = dist @ Kd.T + K[:2, 2] - obs[g]
        ok = masks[g] & np.isfinite(r).all(-1)  # no depth test: it would let points hide behind cameras
        r = np.where(ok[..., None], r, 0.0)
        if Bp is None:
            return r, None, None, ok
        Jn = projection_jacobian(np.where(ok[..., None], y, 1.0))  # dn/dy (M, n, 2, 3)
        ns = np.where(ok[..., None], nrm, 0.0)
        rs = np.sum(ns**2, axis=-1)
        k1m = k1s[..., 0]
        Jd = (1.0 + k1m * rs)[..., None, None] * np.eye(2) + 2.0 * k1m[..., None, None] * ns[..., :, None] * ns[..., None, :]
        Jy = Kd @ Jd @ Jn  # dpix/dy (M, n, 2, 3)
        ds = np.where(ok[..., None], dist, 0.0)
        A = np.zeros((M, n_g, 2, q))
        d1, d2 = ds[..., 0], ds[..., 1]
        one = np.ones_like(d1)
        if intrinsics == "general":
            cols = [(d1, 0), (d2, 1), (one, 0), (one, 1), (d2, 0)]
        elif intrinsics == "zero_skew":
            cols = [(d1, 0), (d2, 1), (one, 0), (one, 1)]
        else:
            cols = [None, (one, 0), (one, 1)]
            A[..., 0, 0] = d1
            A[..., 1, 0] = d2
        for c, entry in enumerate(cols):
            if entry is not None:
                A[..., entry[1], c] = entry[0]
        if refine_radial:
            A[..., nk] = np.where(pinhole[g], 0.0, ns * rs[..., None]) @ Kd.T
        o = nk + nr
        A[..., o : o + 3] = Jy @ (-skew(Y3))
        A[..., o + 3 : o + 6] = Jy * Xg[None, :, 3][..., None, None]
        # Camera 0's pose columns map to no parameter (slot_index -1): their values are unused.
        Xp = X[:n_g]
        if g == 1 and similarity:  # Y3 = L X3 + t w with L = s Q: a rotation, a translation, log s
            LX = Xp[:, :3] @ Aff[:3, :3].T
            dY = np.zeros((n_g, 3, na))
            dY[:, :, :3] = -skew(LX)
            dY[:, :, 3:6] = Xp[:, 3][:, None, None] * np.eye(3)
            if na == 7:
                dY[:, :, 6] = LX
            A[..., o + 6 :] = Jy @ np.einsum("sij,njk->snik", R, dY)
        elif g == 1:
            dy_da = np.einsum("sir,nc->snirc", R, Xp).reshape(M, n_g, 3, 12)
            A[..., o + 6 :] = Jy @ dy_da
        RtT = np.concatenate([R, t[:, :, None]], axis=2)  # (M, 3, 4)
        if g == 1:
            RtT = RtT @ Aff
        B = Jy @ (RtT[:, None] @ Bp[None, :n_g])  # (M, n, 2, 3)
        return r, A, B, ok

    def evaluate(theta, X, jac):
        K, k1, R, t, Aff = unpack(theta)
        Bp = local_basis(X) if jac else None
        return [project_group(g, K, k1, R, t, Aff, X, Bp) for g in range(len(obs))]

    def update(theta, X, dtheta, dX):
        k, k1, R, t, Aff = theta
        k = k.copy()
        k[free] += dtheta[:nf]
        if refine_radial:
            k1 = k1 + dtheta[nf]
        o = nf + nr
        dc = dtheta[o : o + 6 * (M - 1)].reshape(M - 1, 6)
        R = R.copy()
        t = t.copy()
        R[1:] = rotation_from_axis_angle(dc[:, :3]) @ R[1:]
        t[1:] = t[1:] + dc[:, 3:]
        if similarity:
            da = dtheta[o + 6 * (M - 1) :]
            Aff = Aff.copy()
            scale = np.exp(da[6]) if na == 7 else 1.0
            Aff[:3, :3] = scale * rotation_from_axis_angle(da[None, :3])[0] @ Aff[:3, :3]
            Aff[:3, 3] = Aff[:3, 3] + da[3:6]
        elif use_affine:
            Aff = Aff.copy()
            Aff[:3] += dtheta[o + 6 * (M - 1) :].reshape(3, 4)
        Xn = unit_rows(X + np.einsum("ncd,nd->nc", local_basis(X), dX))
        return (k, k1, R, t, Aff), Xn

    X0 = unit_rows(model.points[block_cols])
    if block_inf.any():
        X0[block_inf, 3] = 0.0
        X0 = unit_rows(X0)
    k0 = intrinsics_vector(model.K, intrinsics)
    if principal_point is not None:
        k0[[names.index("u0"), names.index("v0")]] = np.asarray(principal_point, float)
    theta0 = (
        k0,
        float(model.radial),
        model.rotations.copy(),
        model.translations.copy(),
        None if not use_affine else (_nearest_similarity(model.affine, rigid=na == 6) if similarity
                                     else np.asarray(model.affine, float).copy()),
    )
    problem = BundleProblem(
        evaluate=evaluate, update=update, theta=theta0, points=X0, slot_index=slot_index, num_params=p,
        point_dim=3, whitening=None if L is None else [np.asarray(Lg, float) for Lg in L],
    )
    return MetricProblem(problem=problem, num_columns=N, block_cols=block_cols, merged=merged,
                         intrinsics=intrinsics, initial_affine=model.affine)


def metric_bundle_adjustment(
    model: MetricModel,
    observations: np.ndarray,
    *,
    pairs: np.ndarray | None = None,
    at_infinity: np.ndarray | None = None,
    intrinsics: str = "general",
    refine_radial: bool = False,
    max_iterations: int = 100,
    huber: float | None = None,
    covariance: bool = False,
    observation_covariance: np.ndarray | None = None,
    undistorted: np.ndarray | None = None,
    affine_model: str = "affine",
    principal_point: np.ndarray | None = None,
) -> tuple[MetricModel, LMResult]:
    """Metric bundle adjustment with one shared K and, optionally, the affine constraint.

    Paired points ``pairs[k] = (i, j)`` are one point block: X_i is observed directly and
    Y_j = A X_i through the affine map A, so A (12 parameters) is estimated with K, the
    cameras and the points; this is the maximum-likelihood estimate under Gaussian image
    noise when Y = A X holds exactly. Points at infinity stay on the plane at infinity.

    Parameters
    ----------
    model : MetricModel
        Initial values; ``model.points`` is (N, 4) with a row for every column of
        ``observations``. Camera 0 stays [I | 0].
    observations : (M, N, 2)
        Pixels, NaN where not seen.
    pairs : (P, 2) int, optional
        Correspondences (i, j), Y_j = A X_i. Rows with i == j or a point at infinity are
        not merged. When given, ``model.affine`` must hold the initial A.
    at_infinity : (N,) bool, optional
    intrinsics : {"general", "zero_skew", "square_pixels"}
    refine_radial : bool
        Estimate the radial coefficient k1 too.
    huber : float, optional
        Huber threshold in pixels.
    covariance : bool
        Also return the covariance of the global parameters in ``LMResult.covariance``; its
        first rows are the intrinsics (``free_intrinsics(intrinsics, ...)``, then k1 with
        ``refine_radial``), in pixels.
    observation_covariance : (M, N, 2, 2), optional
        Covariance of each observation relative to a nominal one (the identity, used where not
        given); ``huber`` is in pixels of a nominal observation.
    undistorted : (N,) bool, optional
        Columns observed free of distortion (vanishing points of undistorted lines): k1 does
        not apply to them.
    affine_model : {"affine", "similarity", "rigid"}
        "similarity": A is known to be a similarity (s Q, t with Q orthogonal: a copy, a
        reflection or a rigid motion) and is adjusted as one, 7 parameters instead of 12,
        started from the similarity nearest the given A (polar decomposition). "rigid": the
        same with s = 1 (a rigid motion or a mirror reflection; the metric frame's own scale
        does not change that), 6 parameters.
    principal_point : (2,), optional
        A known principal point (pixels): u0 and v0 are held there, and are not parameters
        (nor rows of the covariance, see :func:`free_intrinsics`).

    Returns
    -------
    MetricModel, LMResult
    """
    mp = metric_problem(
        model, observations, pairs=pairs, at_infinity=at_infinity, intrinsics=intrinsics,
        refine_radial=refine_radial, observation_covariance=observation_covariance, undistorted=undistorted,
        affine_model=affine_model, principal_point=principal_point,
    )
    res = schur_levenberg_marquardt(mp.problem, max_iterations=max_iterations, huber=huber, covariance=covariance)
    return mp.model(res.theta, res.points), res


def _nearest_similarity(A: np.ndarray, rigid: bool = False) -> np.ndarray:
    """The similarity (4, 4) nearest an affine map A (4, 4): its linear part's polar factor Q
    (orthogonal, a reflection where det < 0) times the mean singular value (1 when ``rigid``),
    A's translation."""
    A = np.asarray(A, float)
    U, S, Vt = np.linalg.svd(A[:3, :3])
    out = np.eye(4)
    out[:3, :3] = (1.0 if rigid else S.mean()) * (U @ Vt)
    out[:3, 3] = A[:3, 3]
    return out


def whitening_from_covariance(cov: np.ndarray) -> np.ndarray:
    """L (..., 2, 2) with Lᵀ L = cov⁻¹ for covariances (..., 2, 2); the identity where cov is
    not finite (an observation of nominal precision)."""
    cov = np.asarray(cov, float)
    ok = np.all(np.isfinite(cov), axis=(-2, -1))
    safe = np.where(ok[..., None, None], cov, np.eye(2))
    # cov = C Cᵀ (Cholesky), so L = C⁻¹ has Lᵀ L = C⁻ᵀ C⁻¹ = cov⁻¹
    return np.linalg.inv(np.linalg.cholesky(safe))


def distorted_projection(
    K: np.ndarray, radial: float, rotations: np.ndarray, translations: np.ndarray, points: np.ndarray,
    undistorted: np.ndarray | None = None,
) -> np.ndarray:
    """Pixels (M, N, 2) of points (N, 4) through K, radial k1 and poses (M, 3, 3), (M, 3).

    The model of :func:`metric_bundle_adjustment`: x_n = y[:2] / y[2] with y = R X + t w,
    x_d = x_n (1 + k1 |x_n|²), pixel = K[:2, :2] x_d + K[:2, 2]; without k1 for the
    ``undistorted`` (N,) columns.
    """
    y = np.einsum("mij,nj->mni", rotations, points[:, :3]) + translations[:, None, :] * points[None, :, 3:]
    with np.errstate(divide="ignore", invalid="ignore"):
        n = y[..., :2] / y[..., 2:3]
    k1 = np.full((1, len(points), 1), radial)
    if undistorted is not None:
        k1[0, np.asarray(undistorted, bool)] = 0.0
    d = n * (1.0 + k1 * np.sum(n**2, axis=-1, keepdims=True))
    return d @ K[:2, :2].T + K[:2, 2]
