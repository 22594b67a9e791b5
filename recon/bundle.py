"""Bundle adjustment models: projective, and metric with one shared camera and the affine map.

Each model is a :class:`recon.lm.BundleProblem` (its residuals, Jacobians and local
parametrisation) solved by the Schur-complement Levenberg–Marquardt of :mod:`recon.lm`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .linalg import (
    orthogonal_complement, projection_jacobian, rotation_from_axis_angle, skew, unit_rows, whitening_from_covariance,
)
from .lm import BundleProblem, LMResult, schur_levenberg_marquardt
from .metric import INTRINSICS_PARAMS, free_intrinsics, intrinsics_matrix, intrinsics_vector, nearest_similarity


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
    camera 0's 11 local parameters map to none (-1 in the slot index), so it stays fixed. The
    observations are laid out by observation (a photo's point is seen in a few of its views)."""
    M = cameras.shape[0]
    view, point = np.nonzero(np.all(np.isfinite(observations), axis=-1))  # sorted by view
    obs = observations[view, point]  # (K, 2)
    starts = np.searchsorted(view, np.arange(M + 1))
    scale = np.linalg.norm(cameras.reshape(M, 12), axis=1)
    cams0 = cameras / scale[:, None, None]

    use_radial = radial_center is not None
    if use_radial:
        d = obs - radial_center
        d_rho2 = d * (np.sum(d**2, axis=-1, keepdims=True) / radial_scale**2)  # du/dλ
        if undistorted is not None:
            d_rho2[np.asarray(undistorted, bool)[point]] = 0.0

    def evaluate(theta, X, jac):
        cams, lam = theta
        Xk = X[point]
        x = np.einsum("kij,kj->ki", cams[view], Xk)  # (K, 3)
        target = obs + lam * d_rho2 if use_radial else obs
        with np.errstate(divide="ignore", invalid="ignore"):
            r = x[:, :2] / x[:, 2:3] - target
        ok = np.isfinite(r).all(-1)
        r = np.where(ok[:, None], r, 0.0)
        if not jac:
            return r, None, None, ok
        Jp = projection_jacobian(np.where(ok[:, None], x, 1.0))  # (K, 2, 3)
        Uc = orthogonal_complement(cams.reshape(M, 12)).reshape(M, 3, 4, 11)
        dx_dc = np.empty((len(Xk), 3, 11))
        for m in range(M):  # one product per view on its run of observations
            dx_dc[starts[m] : starts[m + 1]] = np.tensordot(Xk[starts[m] : starts[m + 1]], Uc[m], axes=([1], [1]))
        A = Jp @ dx_dc
        if use_radial:
            A = np.concatenate([A, -np.where(ok[:, None], d_rho2, 0.0)[..., None]], axis=-1)
        Bp = orthogonal_complement(X)  # (N, 4, 3)
        B = Jp @ (cams[view] @ Bp[point])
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
        points=unit_rows(points), slot_index=[slot_index], num_params=p, point_dim=3, observations=[(view, point)],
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
    progress=None,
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
        :func:`recon.linalg.undistort_radial`; ``radial_scale`` normalises the radius), in the units of
        ``observations``.
    undistorted : (N,) bool, optional
        Columns observed free of distortion (vanishing points of undistorted lines): λ does
        not apply to them.
    progress : callable, optional
        ``progress(iteration, cost)`` after every accepted step.

    Returns
    -------
    cameras (M, 3, 4), points (N, 4), LMResult, λ (0 when not estimated)
    """
    M = cameras.shape[0]
    scale = np.linalg.norm(cameras.reshape(M, 12), axis=1)
    problem = projective_problem(cameras, points, observations, radial_center=radial_center,
                                 radial_scale=radial_scale, undistorted=undistorted)
    res = schur_levenberg_marquardt(problem, max_iterations=max_iterations, huber=huber, progress=progress)
    cams, lam = res.theta
    cams = cams * scale[:, None, None]
    cams[0] = cameras[0]
    return cams, res.points, res, float(lam)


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
class MetricOptions:
    """What the metric adjustment estimates besides the poses and points.

    intrinsics : {"general", "zero_skew", "square_pixels"}
    refine_radial : bool
        Estimate the radial coefficient k1 too.
    affine_model : {"affine", "similarity", "rigid"}
        "similarity": A is known to be a similarity (s Q, t with Q orthogonal: a copy, a
        reflection or a rigid motion) and is adjusted as one, 7 parameters instead of 12,
        started from the similarity nearest the given A (polar decomposition). "rigid": the
        same with s = 1 (a rigid motion or a mirror reflection; the metric frame's own scale
        does not change that), 6 parameters.
    principal_point : (2,), optional
        A known principal point (pixels): u0 and v0 are held there, and are not parameters
        (nor rows of the covariance, see :func:`recon.metric.free_intrinsics`).
    """

    intrinsics: str = "general"
    refine_radial: bool = False
    affine_model: str = "affine"
    principal_point: np.ndarray | None = None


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
    options: MetricOptions = MetricOptions(),
    observation_covariance: np.ndarray | None = None,
    undistorted: np.ndarray | None = None,
) -> MetricProblem:
    """The cost :func:`metric_bundle_adjustment` minimises (the same arguments, less the
    solver's), as a :class:`MetricProblem`."""
    M, N = observations.shape[:2]
    inf = np.zeros(N, bool) if at_infinity is None else np.asarray(at_infinity, bool)
    merged = _merged_pairs(pairs if model.affine is not None else None, inf)
    block_cols = _point_blocks(N, merged)
    data = _MetricObservations.of(observations, block_cols, merged, inf, undistorted, observation_covariance)
    layout = _MetricLayout.of(options, M, use_affine=len(merged) > 0)
    residuals = _MetricResiduals(layout, data)
    theta0, X0 = _metric_start(model, layout, block_cols, data.block_inf, options.principal_point)
    problem = BundleProblem(
        evaluate=residuals.evaluate, update=residuals.update, theta=theta0, points=X0,
        slot_index=layout.slot_index(len(data.obs)), num_params=layout.p, point_dim=3, whitening=data.whitening,
        observations=list(zip(data.slot, data.point)),
    )
    return MetricProblem(problem=problem, num_columns=N, block_cols=block_cols, merged=merged,
                         intrinsics=options.intrinsics, initial_affine=model.affine)


def _merged_pairs(pairs: np.ndarray | None, inf: np.ndarray) -> np.ndarray:
    """The pairs (P, 2) adjusted as one point block each: finite, i != j, no column in two of
    them; none when fewer than 5 remain (A would not be determined)."""
    merged = []
    used = set()
    if pairs is not None:
        for i, j in np.asarray(pairs, int):
            if i == j or inf[i] or inf[j] or i in used or j in used:
                continue
            merged.append((i, j))
            used.update((i, j))
    merged = np.array(merged, int).reshape(-1, 2)
    return merged if len(merged) >= 5 else merged[:0]


def _point_blocks(num_columns: int, merged: np.ndarray) -> np.ndarray:
    """Columns (B,) adjusted as point blocks: every column that is not a Y of a merged pair,
    the merged X columns first."""
    is_y = np.zeros(num_columns, bool)
    is_y[merged[:, 1]] = True
    rest = np.flatnonzero(~is_y)
    rest = rest[~np.isin(rest, merged[:, 0])]
    return np.concatenate([merged[:, 0], rest]).astype(int)


@dataclass(frozen=True)
class _MetricObservations:
    """The observations as the slot groups see them, laid out by observation (a photo's point
    is seen in a few of its views): group 0 the M views of every block, group 1 (with A) the M
    views of the Y points through A, which only the first P blocks (the merged pairs) have. Per
    group: ``slot`` and ``point`` (K_g,) of each observation (sorted by view), pixels (K_g, 2),
    ``pinhole`` (K_g, 1) what k1 leaves alone (never a Y point), and whitening L (K_g, 2, 2) or
    None."""

    slot: list
    point: list
    obs: list
    pinhole: list
    whitening: list | None
    block_inf: np.ndarray
    num_merged: int

    @classmethod
    def of(cls, observations, block_cols, merged, inf, undistorted, observation_covariance) -> _MetricObservations:
        use_affine = len(merged) > 0
        cols = [block_cols] + ([merged[:, 1]] if use_affine else [])
        seen = [np.nonzero(np.all(np.isfinite(observations[:, c]), axis=-1)) for c in cols]  # sorted by view
        obs = [observations[s, c[n]] for c, (s, n) in zip(cols, seen)]
        pinhole = [np.zeros((len(o), 1), bool) for o in obs]
        if undistorted is not None:
            pinhole[0][:, 0] = np.asarray(undistorted, bool)[block_cols[seen[0][1]]]
        L = None
        if observation_covariance is not None:  # of the seen observations only
            L = [whitening_from_covariance(observation_covariance[s, c[n]]) for c, (s, n) in zip(cols, seen)]
        return cls([s for s, _ in seen], [n for _, n in seen], obs, pinhole, L, inf[block_cols], len(merged))


@dataclass(frozen=True)
class _MetricLayout:
    """The metric parameters: per slot, local columns [intrinsics (nk, all of the model's), k1
    (nr), pose (6), A (na, only in group 1's slots: a point seen directly does not depend on
    A)]; globally, the nf free intrinsics, k1, the poses of views 1..M-1, then A."""

    intrinsics: str
    refine_radial: bool
    num_views: int
    nk: int
    free: np.ndarray
    nr: int
    na: int
    similarity: bool
    use_affine: bool

    @classmethod
    def of(cls, options: MetricOptions, num_views: int, use_affine: bool) -> _MetricLayout:
        names = INTRINSICS_PARAMS[options.intrinsics]
        free = np.array([names.index(n) for n in free_intrinsics(options.intrinsics,
                                                                  options.principal_point is not None)], int)
        if options.affine_model not in ("affine", "similarity", "rigid"):
            raise ValueError(f"affine_model must be 'affine', 'similarity' or 'rigid', not {options.affine_model!r}")
        na = ({"similarity": 7, "rigid": 6}.get(options.affine_model, 12)) if use_affine else 0
        return cls(options.intrinsics, options.refine_radial, num_views, len(names), free,
                   1 if options.refine_radial else 0, na, use_affine and options.affine_model != "affine", use_affine)

    @property
    def nf(self) -> int:
        """The intrinsics that are parameters; the local columns keep all nk."""
        return len(self.free)

    def q(self, group: int) -> int:
        """Local columns of a slot of group 0 (the views) or 1 (the views through A)."""
        return self.nk + self.nr + 6 + (self.na if group == 1 else 0)

    @property
    def p(self) -> int:
        return self.nf + self.nr + 6 * (self.num_views - 1) + self.na

    def slot_index(self, num_groups: int) -> list:
        """(M, q(g)) slot index per group g: a fixed intrinsic's column and camera 0's pose map
        to no parameter."""
        M, nk, nr, nf = self.num_views, self.nk, self.nr, self.nf
        slot_index = [np.full((M, self.q(g)), -1) for g in range(num_groups)]
        for g, si in enumerate(slot_index):
            for m in range(M):
                si[m, self.free] = np.arange(nf)
                if self.refine_radial:
                    si[m, nk] = nf
                if m > 0:
                    si[m, nk + nr : nk + nr + 6] = nf + nr + 6 * (m - 1) + np.arange(6)
                if g == 1:
                    si[m, nk + nr + 6 :] = nf + nr + 6 * (M - 1) + np.arange(self.na)
        return slot_index


class _Projection(NamedTuple):
    """One group's projection, per observation (K of them): its points Xg (K, 4), their rotated
    part Y3 and camera coordinates y (K, 3), normalised and distorted image points nrm, dist
    (K, 2), the k1 of each observation k1s (K, 1) and the observations that count, ok (K,)."""

    Xg: np.ndarray
    Y3: np.ndarray
    y: np.ndarray
    nrm: np.ndarray
    dist: np.ndarray
    k1s: np.ndarray
    ok: np.ndarray


@dataclass(frozen=True)
class _MetricResiduals:
    """Reprojection residuals of the metric model, their Jacobians and its retraction."""

    layout: _MetricLayout
    data: _MetricObservations

    def local_basis(self, X: np.ndarray) -> np.ndarray:
        """(B, 4, 3) local bases of the point blocks (B, 4) on the sphere; points at infinity
        move on the plane at infinity."""
        Bp = orthogonal_complement(X)  # (nb, 4, 3)
        block_inf = self.data.block_inf
        if block_inf.any():
            V = X[block_inf, :3]
            Bi = np.zeros((len(V), 4, 3))
            Bi[:, :3, :2] = orthogonal_complement(V)
            Bp[block_inf] = Bi
        return Bp

    def evaluate(self, theta, X, jac):
        k, k1, R, t, Aff = theta
        K = intrinsics_matrix(k, self.layout.intrinsics)
        Bp = self.local_basis(X) if jac else None
        return [self.project_group(g, K, k1, R, t, Aff, X, Bp) for g in range(len(self.data.obs))]

    def project_group(self, g, K, k1, R, t, Aff, X, Bp):
        """r, A, B, ok (K_g, ...) of group g's observations: of blocks seen directly (g = 0), or
        of the first P blocks' Y = A X (g = 1); A and B None without the blocks' local bases Bp
        (nb, 4, 3)."""
        view, block = self.data.slot[g], self.data.point[g]
        Xg = (X if g == 0 else X[: self.data.num_merged] @ Aff.T)[block]  # (K, 4)
        Rk = R[view]  # (K, 3, 3)
        Y3 = np.einsum("kij,kj->ki", Rk, Xg[:, :3])
        y = Y3 + t[view] * Xg[:, 3:4]
        with np.errstate(divide="ignore", invalid="ignore"):
            nrm = y[:, :2] / y[:, 2:3]
        rho = np.sum(nrm**2, axis=-1, keepdims=True)
        k1s = np.where(self.data.pinhole[g], 0.0, k1)
        dist = nrm * (1.0 + k1s * rho)
        Kd = K[:2, :2]
        r = dist @ Kd.T + K[:2, 2] - self.data.obs[g]
        ok = np.isfinite(r).all(-1)  # no depth test: it would let points hide behind cameras
        r = np.where(ok[:, None], r, 0.0)
        if Bp is None:
            return r, None, None, ok
        A, B = self._jacobians(g, Kd, Rk, R, t, Aff, X, _Projection(Xg, Y3, y, nrm, dist, k1s, ok), Bp)
        return r, A, B, ok

    def _jacobians(self, g, Kd, Rk, R, t, Aff, X, pr: _Projection, Bp):
        """A (K, 2, q(g)) and B (K, 2, 3) of group g at its projection ``pr``; Rk (K, 3, 3)
        each observation's rotation."""
        L = self.layout
        view, block = self.data.slot[g], self.data.point[g]
        ok = pr.ok
        Jn = projection_jacobian(np.where(ok[:, None], pr.y, 1.0))  # dn/dy (K, 2, 3)
        ns = np.where(ok[:, None], pr.nrm, 0.0)
        rs = np.sum(ns**2, axis=-1)
        k1m = pr.k1s[:, 0]
        if k1m.any():
            Jd = ((1.0 + k1m * rs)[:, None, None] * np.eye(2)
                  + 2.0 * k1m[:, None, None] * ns[:, :, None] * ns[:, None, :])
            Jy = Kd @ Jd @ Jn  # dpix/dy (K, 2, 3)
        else:  # no distortion: Jd is the identity
            Jy = Kd @ Jn
        # The column blocks are made apart and joined once: writing them one by one into A
        # passes over all of it (tens of MB) once per block.
        cols = [_intrinsics_columns(np.where(ok[:, None], pr.dist, 0.0), L.intrinsics)]
        if L.refine_radial:
            cols.append((np.where(self.data.pinhole[g], 0.0, ns * rs[:, None]) @ Kd.T)[..., None])
        # rotation: Jy (-[Y3]x), whose rows are Y3 x (each row of Jy); translation: Jy w.
        # Camera 0's pose columns map to no parameter (slot_index -1): their values are unused.
        cols += [np.cross(pr.Y3[:, None, :], Jy), Jy * pr.Xg[:, 3][:, None, None]]
        if g == 1:
            cols.append(self._affine_columns(Jy, Rk, Aff, X[: self.data.num_merged], block))
        RtT = np.concatenate([R, t[:, :, None]], axis=2)  # (M, 3, 4)
        if g == 1:
            RtT = RtT @ Aff
        B = Jy @ (RtT[view] @ Bp[block])  # (K, 2, 3)
        return np.concatenate(cols, axis=-1), B

    def _affine_columns(self, Jy, Rk, Aff, Xp, block):
        """d pixel / d(A's parameters) (K, 2, na) for the points Y = A Xp, Xp (n, 4), observed
        as ``block`` (K,), from Jy = d pixel / d y (K, 2, 3) and their rotations Rk (K, 3, 3)."""
        na = self.layout.na
        Xk = Xp[block]
        if self.layout.similarity:  # Y3 = L X3 + t w with L = s Q: a rotation, a translation, log s
            LX = Xk[:, :3] @ Aff[:3, :3].T
            dY = np.zeros((len(Xk), 3, na))
            dY[:, :, :3] = -skew(LX)
            dY[:, :, 3:6] = Xk[:, 3][:, None, None] * np.eye(3)
            if na == 7:
                dY[:, :, 6] = LX
            return Jy @ (Rk @ dY)
        # y = R (A X)[:3] + ...: d y / d A[r, c] = R[:, r] X_c, so the column (r, c) is (Jy R)[:, r] X_c
        return ((Jy @ Rk)[..., :, None] * Xk[:, None, None, :]).reshape(len(Xk), 2, 12)

    def update(self, theta, X, dtheta, dX):
        L = self.layout
        M, nf, nr = L.num_views, L.nf, L.nr
        k, k1, R, t, Aff = theta
        k = k.copy()
        k[L.free] += dtheta[:nf]
        if L.refine_radial:
            k1 = k1 + dtheta[nf]
        o = nf + nr
        dc = dtheta[o : o + 6 * (M - 1)].reshape(M - 1, 6)
        R = R.copy()
        t = t.copy()
        R[1:] = rotation_from_axis_angle(dc[:, :3]) @ R[1:]
        t[1:] = t[1:] + dc[:, 3:]
        if L.similarity:
            da = dtheta[o + 6 * (M - 1) :]
            Aff = Aff.copy()
            scale = np.exp(da[6]) if L.na == 7 else 1.0
            Aff[:3, :3] = scale * rotation_from_axis_angle(da[None, :3])[0] @ Aff[:3, :3]
            Aff[:3, 3] = Aff[:3, 3] + da[3:6]
        elif L.use_affine:
            Aff = Aff.copy()
            Aff[:3] += dtheta[o + 6 * (M - 1) :].reshape(3, 4)
        Xn = unit_rows(X + np.einsum("ncd,nd->nc", self.local_basis(X), dX))
        return (k, k1, R, t, Aff), Xn


def _intrinsics_columns(ds: np.ndarray, intrinsics: str) -> np.ndarray:
    """d pixel / d intrinsics (M, n, 2, nk) from the distorted normalised points ds (M, n, 2) (0
    where not seen): u = fu d1 + s d2 + u0, v = fv d2 + v0 (square pixels: f for both)."""
    d1, d2 = ds[..., 0], ds[..., 1]
    zero, one = np.zeros_like(d1), np.ones_like(d1)
    if intrinsics == "general":  # fu, fv, u0, v0, s
        rows = [(d1, zero, one, zero, d2), (zero, d2, zero, one, zero)]
    elif intrinsics == "zero_skew":  # fu, fv, u0, v0
        rows = [(d1, zero, one, zero), (zero, d2, zero, one)]
    else:  # f, u0, v0
        rows = [(d1, one, zero), (d2, zero, one)]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _metric_start(model: MetricModel, layout: _MetricLayout, block_cols: np.ndarray, block_inf: np.ndarray,
                  principal_point) -> tuple[tuple, np.ndarray]:
    """theta and the point blocks (B, 4) at the start: the model's, with the principal point
    held where known, points at infinity on the plane at infinity and A a similarity when it
    is adjusted as one."""
    X0 = unit_rows(model.points[block_cols])
    if block_inf.any():
        X0[block_inf, 3] = 0.0
        X0 = unit_rows(X0)
    k0 = intrinsics_vector(model.K, layout.intrinsics)
    if principal_point is not None:
        k0[[INTRINSICS_PARAMS[layout.intrinsics].index(c) for c in ("u0", "v0")]] = np.asarray(principal_point, float)
    theta0 = (
        k0,
        float(model.radial),
        model.rotations.copy(),
        model.translations.copy(),
        None if not layout.use_affine else (nearest_similarity(model.affine, rigid=layout.na == 6)
                                            if layout.similarity else np.asarray(model.affine, float).copy()),
    )
    return theta0, X0


def metric_bundle_adjustment(
    model: MetricModel,
    observations: np.ndarray,
    *,
    pairs: np.ndarray | None = None,
    at_infinity: np.ndarray | None = None,
    options: MetricOptions = MetricOptions(),
    huber: float | None = None,
    covariance: bool = False,
    observation_covariance: np.ndarray | None = None,
    undistorted: np.ndarray | None = None,
    max_iterations: int = 100,
    progress=None,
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
    options : MetricOptions
        The intrinsics model, k1, A's family and a known principal point.
    huber : float, optional
        Huber threshold in pixels.
    covariance : bool
        Also return the covariance of the global parameters in ``LMResult.covariance``; its
        first rows are the intrinsics (``free_intrinsics(options.intrinsics, ...)``, then k1
        with ``options.refine_radial``), in pixels.
    observation_covariance : (M, N, 2, 2), optional
        Covariance of each observation relative to a nominal one (the identity, used where not
        given); ``huber`` is in pixels of a nominal observation.
    undistorted : (N,) bool, optional
        Columns observed free of distortion (vanishing points of undistorted lines): k1 does
        not apply to them.
    progress : callable, optional
        ``progress(iteration, cost)`` after every accepted step.

    Returns
    -------
    MetricModel, LMResult
    """
    mp = metric_problem(model, observations, pairs=pairs, at_infinity=at_infinity, options=options,
                        observation_covariance=observation_covariance, undistorted=undistorted)
    res = schur_levenberg_marquardt(mp.problem, max_iterations=max_iterations, huber=huber, covariance=covariance,
                                    progress=progress)
    return mp.model(res.theta, res.points), res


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
