"""The hand-written Schur-complement Levenberg–Marquardt (recon.lm) against an oracle.

Each bundle adjustment exposes its cost as a function of one parameter vector
(:meth:`recon.lm.BundleProblem.residuals_of_step`: the same residuals, the same local
parametrisation, from the same start), which scipy's trust-region reflective solver minimises
with the same sparsity pattern. Both must reach the same minimum: the same final cost and, for
the metric adjustment, the same K. The metric model's analytic Jacobians, which the solver
alone uses, are checked against central differences of those residuals for every model.
"""

import dataclasses

import numpy as np
import pytest
from scipy.optimize import least_squares

from recon.bundle import (
    MetricModel,
    MetricOptions,
    metric_bundle_adjustment,
    metric_problem,
    projective_bundle_adjustment,
    projective_problem,
)
from recon.linalg import normalizing_transform_2d, project, unit_rows
from recon.lm import schur_levenberg_marquardt
from recon.simulate import random_scene

from .conftest import noisy

#: relative agreement of the two solvers' final costs, and of their K (relative to the focal
#: length, 1e-3 px at f = 1000): both must stop at the same stationary point of the same cost,
#: far closer than the noise moves that minimum (σ_K ~ 1 px here)
COST_RTOL = 1e-6
K_RTOL = 1e-6
#: k1 has no pixel scale: the same agreement in units of its σ (K_RTOL is ~1e-4 of σ_K here)
K1_TOL_STD = 1e-3
#: image noise (px) of the oracle's scenes
NOISE_PX = 0.5


def _oracle(problem):
    """scipy's least_squares on the problem's cost: (theta, points, cost as a sum of squares) at
    its minimum.

    The Jacobian is scipy's own (central differences on the sparsity pattern), independent of
    recon's analytic one. Its tolerances are far below the ones compared: ftol = xtol = gtol =
    1e-12, and LSMR's (1e-6 by default) at 1e-10, since an inexact trust-region step makes trf
    converge only linearly, and the scale of a metric frame (the gauge) is a null direction.
    """
    p, N, d = problem.num_params, len(problem.points), problem.point_dim
    sol = least_squares(
        problem.residuals_of_step, np.zeros(p + N * d), jac="3-point", jac_sparsity=problem.jacobian_sparsity(),
        method="trf", x_scale="jac", ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=200,
        tr_options={"atol": 1e-10, "btol": 1e-10},
    )
    assert sol.status > 0, sol.message
    theta, points = problem.update(problem.theta, problem.points, sol.x[:p], sol.x[p:].reshape(N, d))
    return theta, points, 2.0 * sol.cost  # scipy's cost is half the sum of squares


def _scene(missing, seed, scenario="affine"):
    """4 views of 100 points (50 pairs), 0.5 px noise; ``missing`` of the observations of views
    2 and 3 dropped."""
    scene = random_scene(100, 4, rng=seed, missing=missing, scenario=scenario)
    return scene, noisy(scene, NOISE_PX, seed=seed)


@pytest.mark.parametrize("missing", [0.0, 0.3])
def test_projective_adjustment_reaches_the_oracle_minimum(missing):
    scene, obs = _scene(missing, seed=1)
    T = normalizing_transform_2d(obs.reshape(-1, 2))  # the frame the engine adjusts in
    obs_n = obs * T[0, 0] + T[:2, 2]
    cams = T @ scene.cameras()
    W = np.vstack([cams[0], [0, 0, 0, 1.0]])  # camera 0 = [I | 0], as the engine has it
    rng = np.random.default_rng(0)  # a start off the minimum: cameras by 1e-3, points by 1 % of the scene
    start = scene.points.copy()
    start[:, :3] += rng.normal(0.0, 0.02, (len(start), 3))
    cams, points = cams @ np.linalg.inv(W), unit_rows(start @ W.T)
    cams[1:] *= 1.0 + rng.normal(0.0, 1e-3, cams[1:].shape)
    cams_lm, X_lm, res, _ = projective_bundle_adjustment(cams, points, obs_n)
    theta, X_ref, cost_ref = _oracle(projective_problem(cams, points, obs_n))
    assert res.converged
    assert res.cost == pytest.approx(cost_ref, rel=COST_RTOL)
    assert res.cost < 0.1 * res.initial_cost  # the start is off the minimum: there was work to do
    # the images of the minimum are gauge-free: equal to well within the noise (1e-3 of it)
    seen = np.isfinite(obs_n[..., 0])
    diff = project(cams_lm, X_lm)[seen] - project(theta[0], X_ref)[seen]
    assert np.abs(diff).max() < 1e-3 * NOISE_PX * T[0, 0]


@pytest.mark.parametrize("missing", [0.0, 0.3])
@pytest.mark.parametrize("scenario, options", [
    ("affine", {}),
    ("similar", {"intrinsics": "zero_skew", "refine_radial": True, "affine_model": "similarity"}),
])
def test_metric_adjustment_reaches_the_oracle_minimum(missing, scenario, options):
    scene, obs = _scene(missing, seed=2, scenario=scenario)
    K0 = scene.K + np.array([[8.0, 1.0, -6.0], [0.0, -5.0, 4.0], [0.0, 0.0, 0.0]])  # a few px off
    model = MetricModel(K=K0, radial=0.0, rotations=scene.rotations, translations=scene.translations,
                        affine=scene.affine, points=unit_rows(scene.points))
    kw = dict(pairs=scene.correspondences, options=MetricOptions(**options))
    out, res = metric_bundle_adjustment(model, obs, covariance=True, **kw)
    mp = metric_problem(model, obs, **kw)
    theta, points, cost_ref = _oracle(mp.problem)
    ref = mp.model(theta, points)
    assert res.converged
    assert res.cost == pytest.approx(cost_ref, rel=COST_RTOL)
    assert res.cost < 0.5 * res.initial_cost
    np.testing.assert_allclose(out.K, ref.K, rtol=0, atol=K_RTOL * ref.K[0, 0])
    if options.get("refine_radial"):  # k1's row follows the intrinsics' in the covariance
        std_k1 = np.sqrt(res.covariance[4, 4])
        assert abs(out.radial - ref.radial) < K1_TOL_STD * std_k1


def _as_listed(mask, A, B, d):
    """A dense group's (S, n) cells as a list: slot, point (S n,), A (S n, 2, q), B (S n, 2, d)
    and mask (S n,)."""
    S, n = mask.shape
    return (np.repeat(np.arange(S), n), np.tile(np.arange(n), S), A.reshape(S * n, 2, -1), B.reshape(S * n, 2, d),
            mask.reshape(-1))


def _assembled_jacobian(problem):
    """The Jacobian (R, p + N d) of :meth:`residuals_of_step` at 0 as the solver sees it: each
    group's global columns A scattered by its slot index, its point columns B, row by row in
    the order of the residuals (a dense group's cells, or a listed group's observations)."""
    p, N, d = problem.num_params, len(problem.points), problem.point_dim
    listed = problem.observations or [None] * len(problem.slot_index)
    blocks = []
    for (_, A, B, mask), si, obs in zip(problem.groups(problem.theta, problem.points, True), problem.slot_index,
                                        listed):
        if obs is None:
            slot, point, A, B, mask = _as_listed(mask, A, B, d)
        else:
            slot, point = obs
        J = np.zeros((len(slot), 2, p + N * d))
        for k, (s, n) in enumerate(zip(slot, point)):
            own = si[s] >= 0
            J[k][:, si[s][own]] += A[k][:, own]
            J[k][:, p + d * n : p + d * (n + 1)] = B[k]
        blocks.append(np.where(mask[:, None, None], J, 0.0).reshape(2 * len(slot), -1))
    return np.concatenate(blocks)


def _dense_copy(problem):
    """The same cost with every listed group laid out densely, (M, N, ...) with a mask: the
    solver's two layouts must give the same steps."""
    N = len(problem.points)

    def dense(g, group, obs):
        r, A, B, ok = group
        slot, point = obs
        S = len(problem.slot_index[g])
        out = [np.zeros((S, N) + x.shape[1:]) if x is not None else None for x in (r, A, B)]
        mask = np.zeros((S, N), bool)
        mask[slot, point] = ok
        for o, x in zip(out, (r, A, B)):
            if x is not None:
                o[slot, point] = x
        return (*out, mask)

    def evaluate(theta, X, jac):
        groups = problem.evaluate(theta, X, jac)
        return [dense(g, grp, obs) for g, (grp, obs) in enumerate(zip(groups, problem.observations))]

    whitening = None
    if problem.whitening is not None:
        whitening = []
        for g, (L, (slot, point)) in enumerate(zip(problem.whitening, problem.observations)):
            Ld = np.broadcast_to(np.eye(2), (len(problem.slot_index[g]), N, 2, 2)).copy()
            Ld[slot, point] = L
            whitening.append(Ld)
    return dataclasses.replace(problem, evaluate=evaluate, observations=None, whitening=whitening)


def test_listed_and_dense_layouts_take_the_same_steps():
    """The metric adjustment lays its observations out by observation; the same problem laid out
    densely must reach the same parameters, cost and covariances (to rounding: 1e-9 relative),
    with whitening and Huber weights, and points seen in some views only."""
    scene, obs = _scene(0.3, seed=4, scenario="similar")
    K0 = scene.K + np.array([[8.0, 1.0, -6.0], [0.0, -5.0, 4.0], [0.0, 0.0, 0.0]])
    model = MetricModel(K=K0, radial=0.0, rotations=scene.rotations, translations=scene.translations,
                        affine=scene.affine, points=unit_rows(scene.points))
    rng = np.random.default_rng(4)
    cov = np.einsum("mnij,mnkj->mnik", *2 * [rng.normal(0.0, 0.6, obs.shape[:2] + (2, 2))]) + 0.2 * np.eye(2)
    problem = metric_problem(model, obs, pairs=scene.correspondences, observation_covariance=cov,
                             options=MetricOptions("zero_skew", True, "similarity")).problem
    assert problem.observations is not None and all(o is not None for o in problem.observations)
    listed = schur_levenberg_marquardt(problem, huber=1.0, covariance=True)
    dense = schur_levenberg_marquardt(_dense_copy(problem), huber=1.0, covariance=True)
    assert listed.iterations == dense.iterations
    assert listed.cost == pytest.approx(dense.cost, rel=1e-9)
    assert listed.cost < 0.5 * listed.initial_cost
    np.testing.assert_allclose(listed.theta[0], dense.theta[0], rtol=1e-9)
    # the residuals are gauge-free (the metric frame's scale is not: rounding moves it by 1e-9)
    np.testing.assert_allclose(problem.residuals(listed.theta, listed.points),
                               problem.residuals(dense.theta, dense.points), rtol=0, atol=1e-7)
    for a, b in ((listed.covariance, dense.covariance), (listed.robust_covariance, dense.robust_covariance)):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9 * np.abs(b).max())


def _many_views_problem(views=60, points=600, missing=0.93, seed=6):
    """A metric problem of many views whose points are each seen in a few of them (p = 6 M + 13
    parameters): where the solver keeps the coupling sparse."""
    scene = random_scene(points, views, rng=seed, scenario="similar", missing=missing)
    obs = noisy(scene, 0.5, seed=seed)
    K0 = scene.K + np.array([[8.0, 1.0, -6.0], [0.0, -5.0, 4.0], [0.0, 0.0, 0.0]])
    model = MetricModel(K=K0, radial=0.0, rotations=scene.rotations, translations=scene.translations,
                        affine=scene.affine, points=unit_rows(scene.points))
    return metric_problem(model, obs, pairs=scene.correspondences,
                          options=MetricOptions("general", True, "similarity")).problem


def test_the_coupling_is_sparse_for_many_views_of_short_tracks_and_dense_for_few_views():
    from recon.lm import _Layout

    sparse = _Layout.of(_many_views_problem())
    assert sparse.p >= 200 and sparse.pattern is not None
    # each point's columns: the shared ones and the poses of the few views that see it
    assert 20 < sparse.pattern.mean_square_width ** 0.5 < 0.25 * sparse.p
    assert _Layout.of(_many_views_problem(missing=0.0)).pattern is None  # every point in every view
    assert _Layout.of(_many_views_problem(views=10, missing=0.5)).pattern is None  # few parameters


def test_sparse_and_dense_couplings_take_the_same_steps(monkeypatch):
    """The same many-view problem solved with the sparse (N d, p) coupling and with the dense
    (N, d, p) one: the same W entry for entry, the same steps, cost and covariances (rounding:
    1e-9)."""
    import recon.lm as lm

    problem = _many_views_problem()
    layout = lm._Layout.of(problem)
    groups = problem.groups(problem.theta, problem.points, True)
    w, _ = lm._robust_weights(groups, 1.0)
    W_sparse = layout.normal_equations(groups, w).W
    dense_layout = dataclasses.replace(layout, pattern=None)
    W_dense = dense_layout.normal_equations(groups, w).W
    np.testing.assert_allclose(W_sparse.toarray(), W_dense.reshape(-1, layout.p), rtol=1e-12, atol=0)
    assert W_sparse.nnz < 0.3 * W_dense.size
    sparse = schur_levenberg_marquardt(problem, huber=1.0, covariance=True)
    monkeypatch.setattr(lm, "SPARSE_FROM_PARAMS", 10**9)
    dense = schur_levenberg_marquardt(problem, huber=1.0, covariance=True)
    assert sparse.iterations == dense.iterations
    assert sparse.cost == pytest.approx(dense.cost, rel=1e-9) and sparse.cost < 0.5 * sparse.initial_cost
    np.testing.assert_allclose(sparse.theta[0], dense.theta[0], rtol=1e-9)
    for a, b in ((sparse.covariance, dense.covariance), (sparse.robust_covariance, dense.robust_covariance)):
        np.testing.assert_allclose(a, b, rtol=1e-7, atol=1e-9 * np.abs(b).max())


@pytest.mark.parametrize("intrinsics", ["general", "zero_skew", "square_pixels"])
@pytest.mark.parametrize("refine_radial", [False, True])
@pytest.mark.parametrize("affine_model", ["affine", "similarity", "rigid"])
def test_metric_jacobians_are_the_derivatives_of_the_residuals(intrinsics, refine_radial, affine_model):
    scene, obs = _scene(0.3, seed=3)
    model = MetricModel(K=scene.K, radial=-0.05 if refine_radial else 0.0, rotations=scene.rotations,
                        translations=scene.translations, affine=scene.affine, points=unit_rows(scene.points))
    problem = metric_problem(model, obs, pairs=scene.correspondences,
                             options=MetricOptions(intrinsics, refine_radial, affine_model)).problem
    J = _assembled_jacobian(problem)
    x0, h = np.zeros(J.shape[1]), 1e-6
    numeric = np.stack([(problem.residuals_of_step(x0 + h * e) - problem.residuals_of_step(x0 - h * e)) / (2 * h)
                        for e in np.eye(len(x0))], axis=1)
    # central differences err by ~h² f''' plus rounding ~1e-13 px / h = 1e-7 px per unit: far
    # below 1e-5 of any column's largest entry (a wrong column is off by its whole size)
    scale = np.abs(numeric).max(axis=0)
    assert np.all(scale > 0)
    assert np.all(np.abs(J - numeric).max(axis=0) <= 1e-5 * scale)


@pytest.mark.parametrize("radial", [False, True])
def test_projective_jacobians_are_the_derivatives_of_the_residuals(radial):
    """The projective adjustment's analytic Jacobians (its cameras on their spheres, λ, the
    points) against central differences, with 30 % of the observations unseen and, with λ,
    some columns free of distortion."""
    scene, obs = _scene(0.3, seed=5)
    T = normalizing_transform_2d(obs.reshape(-1, 2))
    obs_n = obs * T[0, 0] + T[:2, 2]
    kw = {}
    if radial:
        undistorted = np.zeros(obs.shape[1], bool)
        undistorted[::7] = True
        kw = dict(radial_center=np.array([0.1, -0.05]), radial_scale=1.3, undistorted=undistorted)
    problem = projective_problem(T @ scene.cameras(), scene.points, obs_n, **kw)
    x0, h = np.zeros(problem.num_params + 3 * len(problem.points)), 1e-6
    x0[problem.num_params - 1] = 0.02 if radial else 0.0  # λ away from 0: its column must not vanish
    numeric = np.stack([(problem.residuals_of_step(x0 + h * e) - problem.residuals_of_step(x0 - h * e)) / (2 * h)
                        for e in np.eye(len(x0))], axis=1)
    problem_at = dataclasses.replace(problem, theta=problem.update(problem.theta, problem.points,
                                                                   x0[:problem.num_params],
                                                                   np.zeros((len(problem.points), 3)))[0])
    J = _assembled_jacobian(problem_at)
    scale = np.abs(numeric).max(axis=0)
    assert np.all(scale > 0)
    assert np.all(np.abs(J - numeric).max(axis=0) <= 1e-5 * scale)


def test_the_sparse_schur_complement_is_the_dense_one():
    """lm._sparse_reduced on couplings laid out as the pattern lays them (each point's d rows one
    run of its columns, 0 to 8 of them): V⁻¹ W and U - Wᵀ V⁻¹ W as the dense products give them,
    for point blocks of 1, 2 and 3."""
    from scipy.sparse import csr_matrix

    from recon import lm

    rng = np.random.default_rng(1)
    for d in (1, 2, 3):
        N, p = 300, 40
        indptr, indices = [0], []
        for _ in range(N):
            cols = np.sort(rng.choice(p, rng.integers(0, 9), replace=False))
            for _ in range(d):
                indices.append(cols)
                indptr.append(indptr[-1] + len(cols))
        W = csr_matrix((rng.normal(size=indptr[-1]), np.concatenate(indices).astype(np.int32),
                        np.array(indptr, np.int32)), shape=(N * d, p))
        A = rng.normal(size=(N, d, d))
        Vinv = A @ np.swapaxes(A, 1, 2)
        U = rng.normal(size=(p, p))
        Y, S = lm._sparse_reduced(U, Vinv, W)
        Yd = (Vinv @ W.toarray().reshape(N, d, p)).reshape(N * d, p)
        np.testing.assert_allclose(Y.toarray(), Yd, atol=1e-12)
        np.testing.assert_allclose(S, U - Yd.T @ W.toarray(), atol=1e-10)
