"""Levenberg–Marquardt for bundle adjustment, with the Schur complement on point blocks.

Every observation depends on a few *global* parameters (a camera, the shared intrinsics, the
affine map between the two objects) and on one *point block*. A group of observations is laid
out either densely as (S, N, 2): S *slots* (a view, or a view seen through the affine map A) by
N point blocks, with a mask for the missing ones (the cheaper layout when most points are seen
in most slots); or by observation as (K, 2), with each observation's slot and point block
(photos, where a point is seen in a few of many views: the dense layout would spend most of its
work on unseen entries). The normal equations are reduced to the global parameters by the
Schur complement (H&Z §A6.3), so the cost of an iteration is linear in the number of
observations and the solve is a dense system of the global parameters (6 a view). Their
coupling to the points is dense for tens of views and sparse for hundreds (a point seen in a
few of them touches a few tens of columns: :class:`_CouplingPattern`). The models
(the projective and metric adjustments, the gold-standard 3-D homography) are
:class:`BundleProblem` s built elsewhere.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Callable, NamedTuple

import numpy as np
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse import csr_matrix

log = logging.getLogger(__name__)

#: the damping at the start, relative to the Gauss-Newton matrix's diagonal; and the most an
#: accepted step lowers it (Nielsen's rule lowers it by 3 at best). The adjustments start from
#: linear estimates where the Gauss-Newton model is good: with H&Z's 1e-3 and a factor 3 the
#: damping, not the model, set the pace of the last iterations (11 of them on a 20k-point
#: metric adjustment, 5 without), and a step that the damping lets fail costs one evaluation
LAMBDA_START = 1e-5
LAMBDA_MAX_DECREASE = 10.0
#: the stall test's absolute floor (squared nominal pixels, summed over the last k steps): a
#: cost lower by 0.01 moves the parameters by about 0.1 of their σ
STALL_ABS = 1e-2
#: the point-to-parameter coupling W is kept sparse (:class:`_CouplingPattern`) from this many
#: global parameters (about 30 views) when the dense Schur product's p² per point row is over
#: ``SPARSE_GAIN`` times the sparse one's (the columns a point touches, squared): BLAS on a
#: dense (N d, p) W does some 25 multiply-adds in the time scipy.sparse does one
SPARSE_FROM_PARAMS = 200
SPARSE_GAIN = 25.0


@dataclass(frozen=True)
class LMResult:
    """Outcome of :func:`schur_levenberg_marquardt`.

    ``initial_cost`` and ``cost`` are sums of (robustified) squared residuals;
    ``iterations`` counts accepted and rejected steps; ``covariance`` and
    ``robust_covariance`` (p, p), when asked for, are those of the global parameters at the
    solution, the model's and the point-robust one (see :func:`schur_levenberg_marquardt`).
    """

    theta: object
    points: np.ndarray
    initial_cost: float
    cost: float
    iterations: int
    converged: bool
    covariance: np.ndarray | None = None
    robust_covariance: np.ndarray | None = None


@dataclass(frozen=True)
class BundleProblem:
    """A bundle-adjustment cost in the form :func:`schur_levenberg_marquardt` minimises.

    Every observation depends on a few global parameters and on one *point block*; the
    observations come in groups of slots (views, or views through a map). A dense group's arrays
    cover the first N_g point blocks only (points seen in few slots first: a slot need not carry
    the points it never sees); a group by observation lists its K_g observations, each with its
    slot and point block (``observations``).

    Attributes
    ----------
    evaluate : callable
        ``evaluate(theta, points, jacobians) -> [(r, A, B, mask), ...]``, one tuple per group:
        residuals r (S_g, N_g, 2), global Jacobians A (S_g, N_g, 2, q_g) in each slot's
        *local* column order, point Jacobians B (S_g, N_g, 2, d) and mask (S_g, N_g) bool,
        with r = 0 and A, B finite outside the mask. With ``jacobians=False`` A and B may be
        None. A group by observation has (K_g, ...) where a dense one has (S_g, N_g, ...).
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
    whitening : list of (S_g, N_g, 2, 2) or (K_g, 2, 2) arrays, optional
        L per observation with Lᵀ L its information relative to a nominal observation (the
        identity): residuals and Jacobians are multiplied by it, so the cost and a Huber
        threshold are in nominal units.
    observations : list, optional
        Per group, None for a dense one, or (slot (K_g,), point (K_g,)) int arrays of a group
        by observation, sorted by slot, a point block at most once in a slot.
    """

    evaluate: Callable
    update: Callable
    theta: object
    points: np.ndarray
    slot_index: list
    num_params: int
    point_dim: int
    whitening: list | None = None
    observations: list | None = None

    def group_observations(self, g: int, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Slot, point block and position in the group's flattened arrays (each (K,)) of group
        g's observations where ``mask`` (its (S_g, N_g) or (K_g,) mask) is set."""
        if self.observations is None or self.observations[g] is None:
            s_idx, k_idx = np.nonzero(mask)
            return s_idx, k_idx, s_idx * mask.shape[1] + k_idx
        slot, point = self.observations[g]
        at = np.flatnonzero(mask)
        return slot[at], point[at], at

    def groups(self, theta, points, jacobians: bool) -> list:
        """``evaluate`` with each group's residuals and Jacobians whitened."""
        groups = self.evaluate(theta, points, jacobians)
        if self.whitening is None:
            return groups
        return [_whiten(g, L, jacobians) for g, L in zip(groups, self.whitening)]

    def residuals(self, theta, points) -> np.ndarray:
        """All (whitened) residuals as one vector (R,), R = Σ_g 2 S_g N_g (dense groups) or
        2 K_g (by observation); 0 where unseen."""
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
        for g, ((_, _, _, mask), si) in enumerate(zip(self.groups(self.theta, self.points, False), self.slot_index)):
            s_idx, k_idx, at = self.group_observations(g, mask)
            first = offset + 2 * at  # each observation's u row; v is the next
            for s in range(len(si)):
                own = si[s][si[s] >= 0]
                r = (first[s_idx == s][:, None] + np.arange(2)).reshape(-1)
                rows.append(np.repeat(r, len(own)))
                cols.append(np.tile(own, len(r)))
            point_cols = p + d * k_idx[:, None] + np.arange(d)  # (K, d)
            for c in range(2):
                rows.append(np.repeat(first + c, d))
                cols.append(point_cols.reshape(-1))
            offset += 2 * mask.size
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        return csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(offset, p + d * len(self.points)))


def schur_levenberg_marquardt(
    problem: BundleProblem,
    *,
    max_iterations: int = 100,
    ftol: float = 1e-8,
    huber: float | None = None,
    stall: tuple[int, float] = (5, 5e-6),
    covariance: bool = False,
    progress: Callable[[int, float], None] | None = None,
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
        unaffected by them. ``robust_covariance`` is the sandwich S⁺ (Σ_n s_n s_nᵀ) S⁺ with s_n
        point n's share of the reduced gradient (a point's observations are one cluster): it
        holds when a point's errors are correlated across its views or their size varies from
        point to point, and agrees with the first when they are independent and alike.
    progress : callable, optional
        ``progress(iteration, cost)`` after every accepted step (a long adjustment's sign of
        life).

    Returns
    -------
    LMResult
    """
    layout = _Layout.of(problem)
    theta, points = problem.theta, problem.points
    lam, nu = LAMBDA_START, 2.0
    groups = problem.groups(theta, points, True)
    w, cost = _robust_weights(groups, huber)
    initial_cost = cost
    history = [cost]
    converged = False
    it = 0
    while it < max_iterations:
        it += 1
        system = _DampedSystem.of(layout.normal_equations(groups, w))
        accepted = False
        while not accepted:
            step = system.solve(lam)
            if step is None:  # singular at this damping
                lam *= 10.0
                continue
            dtheta, dpoints = step
            theta_new, points_new = problem.update(theta, points, dtheta, dpoints)
            _, cost_new = _robust_weights(problem.groups(theta_new, points_new, False), huber)
            predicted = system.predicted_decrease(lam, dtheta, dpoints)
            log.debug("LM it %d lambda %.3g cost %.6g -> %.6g", it, lam, cost, cost_new)
            if np.isfinite(cost_new) and cost_new < cost:
                accepted = True
                rel = (cost - cost_new) / max(cost, 1e-300)
                lam = _nielsen_damping(lam, (cost - cost_new) / max(predicted, 1e-300))
                nu = 2.0
                theta, points = theta_new, points_new
                cost = cost_new
                history.append(cost)
                if progress is not None:
                    progress(it, cost)
                converged = rel < ftol or (huber is not None and _stalled(history, stall))
            else:
                lam *= nu
                nu *= 2.0
                it += 1
                if lam > 1e12 or it >= max_iterations:
                    converged = lam > 1e12
                    break
        if converged or not accepted:
            break
        groups = problem.groups(theta, points, True)
        w, cost = _robust_weights(groups, huber)
    cov = robust = None
    if covariance:
        cov, robust, cost = _covariance(problem, layout, theta, points, huber)
    return LMResult(theta, points, initial_cost, cost, it, converged, cov, robust)


def _nielsen_damping(lam: float, gain: float) -> float:
    """λ after an accepted step whose decrease was ``gain`` times the one the damped model
    predicted (Nielsen's update, down by up to :data:`LAMBDA_MAX_DECREASE` when the model is
    good)."""
    return max(lam * max(1.0 / LAMBDA_MAX_DECREASE, 1.0 - (2.0 * min(gain, 1.0) - 1.0) ** 3), 1e-12)


def _stalled(history: list, stall: tuple[int, float]) -> bool:
    """The last k accepted steps together lowered the cost by less than ``tol`` of it or than
    :data:`STALL_ABS` (``stall`` = (k, tol); ``history`` the costs after each step)."""
    k, tol = stall
    return len(history) > k and history[-k - 1] - history[-1] < max(tol * history[-1], STALL_ABS)


def _robust_weights(groups: list, huber: float | None) -> tuple[list, float]:
    """Per-observation IRLS weights (S_g, N_g) of each group (r, A, B, mask) and the total
    robust cost: squared residuals, or Huber's with threshold ``huber`` on each 2-D residual."""
    weights, cost = [], 0.0
    for r, _, _, mask in groups:
        e2 = np.sum(r**2, axis=-1) * mask
        if huber is None:
            w, c = mask.astype(float), float(e2.sum())
        else:
            e = np.sqrt(e2)
            w = np.where(e <= huber, 1.0, huber / np.maximum(e, 1e-300)) * mask
            c = float((np.where(e <= huber, e2, 2.0 * huber * e - huber**2) * mask).sum())
        weights.append(w)
        cost += c
    return weights, float(cost)


def _whiten(group: tuple, L: np.ndarray, jac: bool) -> tuple:
    """(r, A, B, mask) with each observation's residual (2,) and Jacobian rows multiplied by L
    (S, N, 2, 2), or (K, 2, 2) by observation."""
    r, A, B, mask = group
    r = np.einsum("...ij,...j->...i", L, r)
    if jac:
        A = L @ A
        B = L @ B
    return r, A, B, mask


class _Normal(NamedTuple):
    """Gauss-Newton normal equations split for the Schur complement: U (p, p), g_a (p,) of the
    global parameters, V (N, d, d), g_b (N, d) of the point blocks, and their coupling W
    (N, d, p) = (∂r/∂point)ᵀ ∂r/∂theta per block. That layout makes W.reshape(N d, p) a view,
    so the Schur complement is one matrix product with no transposed copy. With many global
    parameters and points that each touch a few of them, W is the sparse (N d, p) matrix of the
    same numbers instead (:class:`_CouplingPattern`)."""

    U: np.ndarray
    g_a: np.ndarray
    V: np.ndarray
    g_b: np.ndarray
    W: np.ndarray | csr_matrix


@dataclass(frozen=True)
class _Layout:
    """Where each group's local Jacobian columns go among the p global parameters: ``idxs``
    the slot indices with p (a dummy column, dropped) for none, ``blocks`` their contiguous
    runs grouped by block type (:func:`_column_blocks`); ``by_obs`` per group None (dense) or
    its :class:`_Observations`; ``pattern`` the sparse coupling's, or None for a dense W."""

    p: int
    num_points: int
    idxs: list
    blocks: list
    by_obs: list
    pattern: _CouplingPattern | None = None

    @classmethod
    def of(cls, problem: BundleProblem) -> _Layout:
        p, N = problem.num_params, len(problem.points)
        listed = problem.observations or [None] * len(problem.slot_index)
        by_obs = [None if o is None else _Observations.of(*o, len(si), N) for o, si in zip(listed, problem.slot_index)]
        idxs = [np.where(si < 0, p, si) for si in problem.slot_index]
        pattern = None
        if p >= SPARSE_FROM_PARAMS and all(o is not None for o in by_obs):
            pattern = _CouplingPattern.of(by_obs, idxs, N, problem.point_dim, p, SPARSE_GAIN)
        return cls(p, N, idxs, [_column_blocks(_contiguous_runs(si)) for si in problem.slot_index], by_obs, pattern)

    def normal_equations(self, groups: list, weights: list) -> _Normal:
        """The groups' normal equations summed; a dense group's blocks are the first N_g
        points."""
        p, N, d = self.p, self.num_points, groups[0][2].shape[-1]
        Ug, gag = np.zeros((p, p)), np.zeros(p)
        V, gb = np.zeros((N, d, d)), np.zeros((N, d))
        Wt = np.zeros((N, p, d)) if self.pattern is None else None
        couplings = []
        for (r_, A_, B_, _), w_, idx, blocks, obs in zip(groups, weights, self.idxs, self.blocks, self.by_obs):
            if obs is not None:
                U1, g1, V1, gb1, W1 = _listed_normal_equations(r_, A_, B_, w_, idx, obs, p)
                if Wt is None:
                    couplings.append(W1)
                else:
                    _scatter_listed(W1, blocks, obs, Wt)
                n = N
            else:
                n = B_.shape[1]
                U1, g1, V1, gb1 = _normal_equations(r_, A_, B_, w_, idx, blocks, Wt[:n])
            Ug += U1
            gag += g1
            V[:n] += V1
            gb[:n] += gb1
        if Wt is None:
            return _Normal(Ug, gag, V, gb, self.pattern.assembled(couplings))
        # assembled as (N, p, d), where a block type's columns are one run of length x d numbers
        # per point (the cheaper scatter), then laid out once as (N, d, p) for the solves
        return _Normal(Ug, gag, V, gb, np.ascontiguousarray(np.swapaxes(Wt, 1, 2)))


@dataclass(frozen=True)
class _DampedSystem:
    """The normal equations of one linearisation, ready for damped solves: diagonals and their
    means (the damping is λ (diag + 1e-9 mean)), and W as (N d, p) (a view, or the sparse W)."""

    eq: _Normal
    diagU: np.ndarray
    scaleU: float
    diagV: np.ndarray
    scaleV: float
    Wf: np.ndarray

    @classmethod
    def of(cls, eq: _Normal) -> _DampedSystem:
        N, d, _ = eq.V.shape
        diagV = np.einsum("nii->ni", eq.V)
        diagU = np.diag(eq.U).copy()
        return cls(eq, diagU, max(float(diagU.mean()), 1e-12), diagV, max(float(diagV.mean()), 1e-12),
                   eq.W if isinstance(eq.W, csr_matrix) else eq.W.reshape(N * d, len(eq.U)))

    def solve(self, lam: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The damped Gauss-Newton step (dtheta (p,), dpoints (N, d)) by the Schur complement of
        the point blocks, or None when a system is singular at this λ."""
        Ug, gag, V, gb, W = self.eq
        N, d, _ = V.shape
        p = len(Ug)
        Vd = V + (lam * (self.diagV + 1e-9 * self.scaleV))[:, :, None] * np.eye(d)
        try:
            Vinv = np.linalg.inv(Vd)
        except np.linalg.LinAlgError:
            return None
        Yf, Sg = _reduced(Ug, Vinv, W)
        Sg[np.diag_indices(p)] += lam * (self.diagU + 1e-9 * self.scaleU)
        rhs = gag - Yf.T @ gb.reshape(N * d)
        dtheta = _solve_reduced(Sg, rhs)
        if dtheta is None:
            return None
        dpoints = -(Vinv @ (gb + (self.Wf @ dtheta).reshape(N, d))[..., None])[..., 0]
        return dtheta, dpoints

    def predicted_decrease(self, lam: float, dtheta: np.ndarray, dpoints: np.ndarray) -> float:
        """The decrease of the squared residuals that the damped Gauss-Newton model predicts."""
        damping = lam * (dtheta @ ((self.diagU + 1e-9 * self.scaleU) * dtheta)
                         + np.sum((self.diagV + 1e-9 * self.scaleV) * dpoints**2))
        return -(dtheta @ self.eq.g_a + np.sum(dpoints * self.eq.g_b)) + damping


def _reduced(U: np.ndarray, Vinv: np.ndarray, W: np.ndarray | csr_matrix) -> tuple:
    """V⁻¹ W and the Schur complement U - Wᵀ V⁻¹ W (p, p) of the point blocks, from Vinv (N, d, d)
    and W, dense (N, d, p) or sparse (N d, p): V⁻¹ W as (N d, p), dense or sparse like W."""
    if isinstance(W, csr_matrix):
        return _sparse_reduced(U, Vinv, W)
    N, d, p = W.shape
    Y = (Vinv @ W).reshape(N * d, p)  # V⁻¹ W per block (V symmetric)
    return Y, U - Y.T @ W.reshape(N * d, p)


#: entries of the points' (w, w) Schur blocks summed in one pass of :func:`_sparse_reduced`
SCHUR_CHUNK = 1 << 23


def _sparse_reduced(U: np.ndarray, Vinv: np.ndarray, W: csr_matrix) -> tuple:
    """:func:`_reduced` of a sparse W (N d, p) laid out by :class:`_CouplingPattern`: point n's d
    rows are one run of its w_n columns each, so V⁻¹ W is each point's (d, d) V⁻¹ times its
    (d, w_n) block Wₙ, and Wᵀ V⁻¹ W the sum of the points' (w_n, w_n) blocks Yₙᵀ Wₙ scattered to
    their columns, made in batches of points of one width. scipy's sparse-by-sparse product
    made the same after a symbolic pass of its own: 1.4x the time."""
    N, d, _ = Vinv.shape
    p = W.shape[1]
    start = W.indptr[0 : N * d : d].astype(np.int64)  # each point's first entry (its rows follow)
    width = (W.indptr[1 : N * d + 1 : d] - W.indptr[0 : N * d : d]).astype(np.int64)  # its first row's
    data, cols = W.data, W.indices
    ydata = np.empty_like(data)
    S = np.zeros(p * p)
    for w in np.unique(width[width > 0]):
        of_width = np.flatnonzero(width == w)
        for pts in np.array_split(of_width, -(-len(of_width) * int(w) * int(w) // SCHUR_CHUNK)):
            at = start[pts, None] + np.arange(d * w)  # (B, d w): the points' entries, row by row
            Wb = data[at].reshape(-1, d, w)
            Yb = Vinv[pts] @ Wb
            ydata[at] = Yb.reshape(len(pts), -1)
            c = cols[at[:, :w]].astype(np.int64)  # (B, w) the points' columns
            S += np.bincount((c[:, :, None] * p + c[:, None, :]).reshape(-1),
                             weights=(np.swapaxes(Yb, 1, 2) @ Wb).reshape(-1), minlength=p * p)
    return csr_matrix((ydata, W.indices, W.indptr), shape=W.shape), U - S.reshape(p, p)


def _solve_reduced(S: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
    """-S⁻¹ rhs for the damped reduced camera system S (p, p): dense Cholesky (S is symmetric
    positive definite with λ > 0, and cameras are few), LU where rounding leaves it indefinite
    (a gauge direction at a tiny λ); None when it is singular."""
    if not len(S):
        return np.zeros(0)
    try:
        return -cho_solve(cho_factor(S, check_finite=False), rhs, check_finite=False)
    except np.linalg.LinAlgError:
        pass
    try:
        return -np.linalg.solve(S, rhs)
    except np.linalg.LinAlgError:
        return None


def _covariance(problem: BundleProblem, layout: _Layout, theta, points, huber) -> tuple[np.ndarray, np.ndarray, float]:
    """Covariances (p, p) of the global parameters at (theta, points): the model's σ̂² S⁺ and
    the point-robust sandwich S⁺ M S⁺ (see :func:`schur_levenberg_marquardt`); and the cost
    there."""
    groups = problem.groups(theta, points, True)
    w, cost = _robust_weights(groups, huber)
    Ug, _, V, gb, W = layout.normal_equations(groups, w)
    p = layout.p
    # a point seen once has a singular block: it carries no information (V is symmetric
    # positive semi-definite, so its eigen-decomposition gives the pseudo-inverse, faster)
    Vinv = np.linalg.pinv(V, hermitian=True)
    N, d = V.shape[0], V.shape[-1]
    VinvW, reduced = _reduced(Ug, Vinv, W)
    dof = max(2 * sum(int(g[3].sum()) for g in groups) - p - d * N, 1)
    # Jacobi scaling first: pixels, radians and unit-sphere steps differ by orders of magnitude,
    # and the cut-off must only drop the gauge directions.
    D = 1.0 / np.sqrt(np.maximum(np.diag(reduced), 1e-300))
    bread = D[:, None] * np.linalg.pinv(D[:, None] * reduced * D, rcond=1e-10, hermitian=True) * D
    # Each point's share of the reduced gradient (its own block eliminated): with independent
    # errors of one size, Σ_n s_n s_nᵀ estimates σ² S, and the sandwich equals σ̂² S⁺; when a
    # point's errors are alike in all its views (one feature found at a slightly different place
    # of a print in every photo) or differ in size from point to point, only the sandwich holds.
    if isinstance(W, csr_matrix):  # (N, p) sparse: each point's own columns
        scores = (_sparse_point_gradients(groups, w, layout) - _rows_of_points(gb) @ VinvW).tocsr()
        scores.eliminate_zeros()
        used = int(np.count_nonzero(np.diff(scores.indptr)))
        meat = (scores.T @ scores).toarray() * (used / max(used - 1, 1))
    else:
        scores = _point_gradients(groups, w, layout) - np.einsum("ndp,nd->np", VinvW.reshape(N, d, p), gb)
        used = int(np.count_nonzero(np.any(scores != 0.0, axis=1)))
        meat = (scores.T @ scores) * (used / max(used - 1, 1))
    return (cost / dof) * bread, bread @ meat @ bread, cost


def _point_gradients(groups: list, weights: list, layout: _Layout) -> np.ndarray:
    """Each point block's gradient of the (IRLS-weighted) cost in the global parameters, Aᵀ w r
    summed over that point's observations: (N, p)."""
    p = layout.p
    out = np.zeros((layout.num_points, p + 1))
    for (r, A, _, _), w, idx, obs in zip(groups, weights, layout.idxs, layout.by_obs):
        local = np.einsum("...ic,...i->...c", A, r * w[..., None])  # (S, n, q) or (K, q)
        for s in range(len(idx)):  # a slot's columns are distinct, but for the dummy one (dropped)
            if obs is None:
                out[: r.shape[1], idx[s]] += local[s]
            else:  # a point block at most once in a slot
                a, b = obs.starts[s], obs.starts[s + 1]
                out[obs.point[a:b, None], idx[s][None]] += local[a:b]
    return out[:, :p]


def _sparse_point_gradients(groups: list, weights: list, layout: _Layout) -> csr_matrix:
    """:func:`_point_gradients` as a sparse (N, p) matrix (groups by observation only)."""
    p = layout.p
    rows, cols, vals = [], [], []
    for (r, A, _, _), w, idx, obs in zip(groups, weights, layout.idxs, layout.by_obs):
        local = np.einsum("kic,ki->kc", A, r * w[:, None])  # (K, q)
        cols_g = idx[obs.slot]
        has = cols_g < p
        rows.append(np.broadcast_to(obs.point[:, None], cols_g.shape)[has])
        cols.append(cols_g[has])
        vals.append(local[has])
    return csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                      shape=(layout.num_points, p))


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


def _column_blocks(runs: list) -> list[tuple[slice, int, int, int]]:
    """The runs of :func:`_contiguous_runs` grouped by block type: (slots, local start, global
    start, length), ``slots`` a slice of consecutive slots that share those columns (the
    intrinsics, or the affine map, of every view; a pose is one slot's own)."""
    merged: dict = {}
    for s, local, glob, length in runs:  # slot by slot
        sls = merged.setdefault((local, glob, length), [])
        if sls and sls[-1].stop == s:
            sls[-1] = slice(sls[-1].start, s + 1)
        else:
            sls.append(slice(s, s + 1))
    return [(sl, local, glob, length) for (local, glob, length), sls in merged.items() for sl in sls]


def _normal_equations(r, A, B, w, idx, blocks, W_out):
    """Gauss-Newton normal equations of weighted residuals, split for the Schur complement.

    r (S, N, 2), A (S, N, 2, q), B (S, N, 2, d), IRLS weights w (S, N); ``idx`` (S, q) global
    column of each local one (p for none) and ``blocks`` from :func:`_column_blocks`.
    Returns Ug (p, p), gag (p,) for the global parameters and V (N, d, d), gb (N, d) for the
    point blocks; their coupling is added into ``W_out`` (N, p, d).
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
    # Point-to-global coupling in global coordinates, W_out[n] += sum_s G_s^T W[s, n]: one add
    # per block type, the slots that share its columns summed first (one pass over W_out each,
    # not one per slot).
    for slots, local, glob, length in blocks:
        part = W[slots, :, local : local + length]
        W_out[:, glob : glob + length] += part[0] if len(part) == 1 else part.sum(axis=0)
    return (*_in_global_columns(U, ga, idx, W_out.shape[1]), V, gb)


@dataclass(frozen=True)
class _Observations:
    """A group laid out by observation: ``slot`` and ``point`` (K,) of each (sorted by slot),
    ``starts`` (S + 1,) where each slot's run begins, and ``to_points`` (N, K), the sparse sum
    of each point block's observations."""

    slot: np.ndarray
    point: np.ndarray
    starts: np.ndarray
    to_points: csr_matrix

    @classmethod
    def of(cls, slot: np.ndarray, point: np.ndarray, num_slots: int, num_points: int) -> _Observations:
        slot, point = np.asarray(slot, np.intp), np.asarray(point, np.intp)
        if np.any(np.diff(slot) < 0):
            raise ValueError("observations must be sorted by slot")
        K = len(slot)
        starts = np.searchsorted(slot, np.arange(num_slots + 1))
        to_points = csr_matrix((np.ones(K), (point, np.arange(K))), shape=(num_points, K))
        return cls(slot, point, starts, to_points)


@dataclass(frozen=True)
class _CouplingPattern:
    """Where the coupling W of the point blocks to the p global parameters can be non-zero, to
    hold it as a sparse (N d, p) CSR matrix: row n d + i (point n, its local parameter i) has
    the point's columns, those of every slot that observes it (the shared intrinsics once,
    each view's pose). With hundreds of views a point touches a few tens of the p columns, and
    the dense (N, d, p) W would be gigabytes (200 views, 50 000 points: 1.5 GB a copy).

    ``indptr`` (N d + 1,) and ``indices`` (nnz,) the CSR structure, ``maps`` per group the
    position in the CSR data of each observation's (K_g, d, q_g) coupling entries (flattened,
    only the columns that map to a parameter) and ``picks`` which of those entries they are;
    ``mean_square_width`` the mean over points of the squared number of columns each touches.
    """

    shape: tuple
    indptr: np.ndarray
    indices: np.ndarray
    maps: list
    picks: list
    mean_square_width: float

    @classmethod
    def of(cls, by_obs: list, idxs: list, N: int, d: int, p: int, gain: float = 0.0) -> _CouplingPattern | None:
        """The pattern of groups by observation ``by_obs`` (:class:`_Observations`) whose slots
        map local columns to global ones by ``idxs`` (S_g, q_g), p for none; None, before the
        rest is built, when the points' mean squared width times ``gain`` reaches p² (points
        that touch most parameters: the dense product is faster)."""
        keys = [(obs.point[:, None] * (p + 1) + idx[obs.slot]).reshape(-1) for obs, idx in zip(by_obs, idxs)]
        cells = np.sort(np.concatenate(keys))  # a sort, then the runs' firsts: np.unique hashes, 5x slower
        cells = cells[np.r_[True, cells[1:] != cells[:-1]]]
        cells = cells[cells % (p + 1) < p]  # (point, column) touched, sorted by point then column
        point, column = cells // (p + 1), cells % (p + 1)
        width = np.bincount(point, minlength=N)
        mean_square_width = float(np.mean(width.astype(float) ** 2))
        if mean_square_width * gain >= p * p:
            return None
        first = np.concatenate([[0], np.cumsum(width)])  # each point's first cell
        pos = np.arange(len(cells)) - first[point]
        row_start = d * first[:-1, None] + np.arange(d) * width[:, None]  # (N, d)
        itype = np.int32 if d * len(cells) < 2**31 else np.int64
        indices = np.empty(d * len(cells), itype)
        for i in range(d):
            indices[d * first[point] + i * width[point] + pos] = column
        maps, picks = [], []
        for obs, idx, key in zip(by_obs, idxs, keys):
            key = key.reshape(len(obs.point), -1)  # (K, q)
            has = idx[obs.slot] < p
            cell = np.searchsorted(cells, key)
            at = np.where(has, d * first[obs.point, None] + (cell - first[obs.point, None]), 0)
            w = width[obs.point, None]
            full = at[:, None, :] + np.arange(d)[None, :, None] * w[:, None, :]  # (K, d, q)
            pick = np.broadcast_to(has[:, None, :], full.shape).reshape(-1)
            maps.append(full.reshape(-1)[pick].astype(np.int64))
            picks.append(np.flatnonzero(pick))
        indptr = np.append(row_start.reshape(-1), d * len(cells)).astype(itype)
        return cls((N * d, p), indptr, indices, maps, picks, mean_square_width)

    def assembled(self, couplings: list) -> csr_matrix:
        """The sparse W (N d, p) of each group's couplings by observation (K_g, q_g, d)."""
        data = np.zeros(len(self.indices))
        for W, at, pick in zip(couplings, self.maps, self.picks):
            data += np.bincount(at, weights=np.swapaxes(W, 1, 2).reshape(-1)[pick], minlength=len(data))
        return csr_matrix((data, self.indices, self.indptr), shape=self.shape)


def _rows_of_points(g: np.ndarray) -> csr_matrix:
    """The (N, N d) sparse matrix whose row n holds g[n] (N, d) at columns n d ... n d + d - 1:
    it sums each point's d rows of a (N d, p) matrix, weighted by g."""
    N, d = g.shape
    return csr_matrix((g.reshape(-1), np.arange(N * d), np.arange(0, N * d + 1, d)), shape=(N, N * d))


def _listed_normal_equations(r, A, B, w, idx, obs: _Observations, p: int):
    """:func:`_normal_equations` of a group by observation: r (K, 2), A (K, 2, q), B (K, 2, d),
    IRLS weights w (K,), laid out by ``obs``; ``idx`` (S, q) as there, p the global
    parameters. Returns Ug (p, p), gag (p,) and V (N, d, d), gb (N, d) over all N point blocks,
    and each observation's coupling W (K, q, d) in its slot's local columns
    (:func:`_scatter_listed` adds them into a dense W, :class:`_CouplingPattern` a sparse one)."""
    q, d = A.shape[-1], B.shape[-1]
    S, N = len(idx), obs.to_points.shape[0]
    sw = np.sqrt(w)[:, None]
    rw = r * sw
    Aw = A * sw[..., None]
    Bw = B * sw[..., None]
    Bt = np.swapaxes(Bw, 1, 2)
    V = (obs.to_points @ (Bt @ Bw).reshape(-1, d * d)).reshape(N, d, d)
    gb = obs.to_points @ (Bt @ rw[..., None])[..., 0]  # (N, d)
    W = np.swapaxes(Aw, 1, 2) @ Bw  # (K, q, d)
    U, ga = np.zeros((S, q, q)), np.zeros((S, q))
    for s in range(S):  # each slot's observations are one run: BLAS on (2 K_s, q)
        a, b = obs.starts[s], obs.starts[s + 1]
        Af = Aw[a:b].reshape(-1, q)
        U[s] = Af.T @ Af
        ga[s] = Af.T @ rw[a:b].reshape(-1)
    return (*_in_global_columns(U, ga, idx, p), V, gb, W)


def _scatter_listed(W: np.ndarray, blocks: list, obs: _Observations, W_out: np.ndarray) -> None:
    """Add a group's couplings by observation W (K, q, d) into the dense ``W_out`` (N, p, d),
    one block type's columns at a time (``blocks`` from :func:`_column_blocks`)."""
    # a slot sees a point block at most once, so a fancy-indexed add does not lose repeats
    for slots, local, glob, length in blocks:
        for s in range(slots.start, slots.stop):
            a, b = obs.starts[s], obs.starts[s + 1]
            W_out[obs.point[a:b], glob : glob + length] += W[a:b, local : local + length]


def _in_global_columns(U: np.ndarray, ga: np.ndarray, idx: np.ndarray, p: int) -> tuple[np.ndarray, np.ndarray]:
    """The slots' U (S, q, q) and gradients ga (S, q) summed into the p global parameters, Ug
    (p, p) and gag (p,); ``idx`` (S, q) each local column's global one (p: none, dropped)."""
    Ug = np.zeros((p + 1, p + 1))
    np.add.at(Ug, (idx[:, :, None], idx[:, None, :]), U)
    gag = np.zeros(p + 1)
    np.add.at(gag, idx, ga)
    return Ug[:p, :p], gag[:p]
