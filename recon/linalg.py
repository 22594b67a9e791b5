"""Homogeneous-coordinate helpers, normalisation, rotations and null spaces.

Shapes follow one convention everywhere in recon: points (N, 2) / (N, 3), homogeneous
points (N, 3) / (N, 4), cameras (M, 3, 4), transforms named ``b_from_a``.
"""

from __future__ import annotations

import numpy as np

from .errors import ReconError


def homogeneous(x: np.ndarray) -> np.ndarray:
    """Append a 1 to every row: (N, d) -> (N, d + 1)."""
    return np.concatenate([x, np.ones(x.shape[:-1] + (1,), dtype=float)], axis=-1)


def dehomogeneous(x: np.ndarray) -> np.ndarray:
    """Divide by the last entry: (N, d + 1) -> (N, d)."""
    return x[..., :-1] / x[..., -1:]


def unit_rows(x: np.ndarray) -> np.ndarray:
    """Scale each row (..., d) to unit Euclidean length."""
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def normalizing_transform_2d(points: np.ndarray) -> np.ndarray:
    """Similarity (3, 3) taking points (N, 2) to centroid 0 and mean distance sqrt(2).

    Hartley's normalisation (H&Z §4.4.4). NaN rows are ignored.
    """
    pts = points[np.all(np.isfinite(points), axis=1)]
    if len(pts) < 2:
        raise ReconError("too_few_points", "Fewer than two finite image points to normalise.")
    c = pts.mean(axis=0)
    d = np.linalg.norm(pts - c, axis=1).mean()
    s = np.sqrt(2.0) / max(d, 1e-12)
    return np.array([[s, 0.0, -s * c[0]], [0.0, s, -s * c[1]], [0.0, 0.0, 1.0]])


def normalizing_transform_3d(points: np.ndarray) -> np.ndarray:
    """Similarity (4, 4) taking points (N, 3) to centroid 0 and mean distance sqrt(3)."""
    c = points.mean(axis=0)
    d = np.linalg.norm(points - c, axis=1).mean()
    s = np.sqrt(3.0) / max(d, 1e-12)
    T = np.eye(4) * s
    T[3, 3] = 1.0
    T[:3, 3] = -s * c
    return T


def apply_homography(H: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Map inhomogeneous points x (N, d) by H (d + 1, d + 1) -> (N, d)."""
    return dehomogeneous(homogeneous(x) @ H.T)


def null_vector(A: np.ndarray) -> np.ndarray:
    """Unit right singular vector of A (R, C) for its smallest singular value -> (C,).

    For R < C this is a null vector; the full V is only formed when A is wide. A tall A is
    reduced to its triangular factor (C, C) first: it has the same right singular vectors, and
    its QR costs a fraction of the SVD of A, which forms the R x C left factor.
    """
    if A.shape[0] > A.shape[1]:
        A = np.linalg.qr(A, mode="r")
    return np.linalg.svd(A, full_matrices=A.shape[0] < A.shape[1])[2][-1]


def orthogonal_complement(v: np.ndarray) -> np.ndarray:
    """Orthonormal bases of the complement of each row of v (N, d) -> (N, d, d - 1).

    Column k of ``out[n]`` is orthogonal to ``v[n]``; used as a local parametrisation of
    unit vectors (points on the sphere, projective cameras up to scale).
    """
    v = np.atleast_2d(v)
    q = np.linalg.qr(v[..., :, None], mode="complete")[0]  # (N, d, d), q[:, :, 0] ∝ v
    return q[:, :, 1:]


def skew(w: np.ndarray) -> np.ndarray:
    """Cross-product matrices of w (..., 3) -> (..., 3, 3), skew(w) @ x = w × x."""
    w = np.asarray(w, dtype=float)
    z = np.zeros(w.shape[:-1])
    return np.stack(
        [
            np.stack([z, -w[..., 2], w[..., 1]], -1),
            np.stack([w[..., 2], z, -w[..., 0]], -1),
            np.stack([-w[..., 1], w[..., 0], z], -1),
        ],
        -2,
    )


def rotation_from_axis_angle(w: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (..., 3) -> rotation matrices (..., 3, 3)."""
    w = np.asarray(w, dtype=float)
    theta = np.linalg.norm(w, axis=-1)[..., None, None]
    K = skew(w)
    small = theta < 1e-8
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta**2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta**2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    return np.eye(3) + a * K + b * (K @ K)


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """Closest rotation (Frobenius) to M (..., 3, 3), with det +1."""
    U, _, Vt = np.linalg.svd(M)
    D = np.ones(M.shape[:-2] + (3,))
    D[..., 2] = np.sign(np.linalg.det(U @ Vt))
    return (U * D[..., None, :]) @ Vt


def camera_centers(cameras: np.ndarray) -> np.ndarray:
    """Oriented homogeneous centres (M, 4) of cameras (M, 3, 4).

    ``C_i = (-1)^i det(P without column i)`` (1-based), so that P C = 0 and C[3] = det of
    the left 3×3 block; for P = [I | 0] this is (0, 0, 0, 1). Used by the cheiral
    inequalities (H&Z §21.7), where the sign matters.
    """
    out = np.empty(cameras.shape[:-2] + (4,))
    for i in range(4):
        cols = [c for c in range(4) if c != i]
        out[..., i] = (-1) ** (i + 1) * np.linalg.det(cameras[..., :, cols])
    return out


def project(cameras: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Project homogeneous points (N, 4) with cameras (M, 3, 4) -> pixels (M, N, 2)."""
    x = np.einsum("mij,nj->mni", cameras, points)
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[..., :2] / x[..., 2:3]


def project_listed(cameras: np.ndarray, points: np.ndarray, view: np.ndarray, point: np.ndarray) -> np.ndarray:
    """:func:`project` of the (view, point) cells listed (K,) only -> pixels (K, 2)."""
    x = np.einsum("kij,kj->ki", cameras[view], points[point])
    with np.errstate(divide="ignore", invalid="ignore"):
        return x[:, :2] / x[:, 2:3]


def projection_jacobian(x: np.ndarray) -> np.ndarray:
    """d pi(x) / d x for pi(x) = x[:2] / x[2]: x (..., 3) -> (..., 2, 3)."""
    inv = 1.0 / x[..., 2]
    J = np.zeros(x.shape[:-1] + (2, 3))
    J[..., 0, 0] = inv
    J[..., 1, 1] = inv
    J[..., 0, 2] = -x[..., 0] * inv**2
    J[..., 1, 2] = -x[..., 1] * inv**2
    return J


def whitening_from_covariance(cov: np.ndarray) -> np.ndarray:
    """L (..., 2, 2) with Lᵀ L = cov⁻¹ for covariances (..., 2, 2); the identity where cov is
    not finite (an observation of nominal precision)."""
    cov = np.asarray(cov, float)
    ok = np.all(np.isfinite(cov), axis=(-2, -1))
    safe = np.where(ok[..., None, None], cov, np.eye(2))
    # cov = C Cᵀ (Cholesky), so L = C⁻¹ has Lᵀ L = C⁻ᵀ C⁻¹ = cov⁻¹
    return np.linalg.inv(np.linalg.cholesky(safe))


def rms_px(predicted: np.ndarray, observations: np.ndarray) -> float:
    """RMS of the 2-D error between (..., 2) arrays (M, N, 2, or K listed cells) over the observed
    (finite) entries."""
    seen = np.all(np.isfinite(observations), axis=-1)
    return float(np.sqrt(np.mean(np.sum((predicted[seen] - observations[seen]) ** 2, axis=-1))))


#: views from which a point is triangulated and reprojected from the views that see it, listed,
#: rather than over every view as dense (M, N) arrays, when most points are seen in few of them
#: (:func:`listed_is_faster`): 400 views of 50 000 points each seen in 20 took 8.0 s dense and
#: 0.4 s listed. Fewer views keep the dense arrays, and their results to the bit.
LISTED_FROM_VIEWS, LISTED_BELOW_DENSITY = 32, 0.25


def listed_is_faster(seen: np.ndarray) -> bool:
    """Whether the (M, N) bool observations are many views sparsely seen (see
    :data:`LISTED_FROM_VIEWS`)."""
    return len(seen) >= LISTED_FROM_VIEWS and seen.size > 0 and float(seen.mean()) < LISTED_BELOW_DENSITY


def reprojection_rms(cameras: np.ndarray, points: np.ndarray, observations: np.ndarray) -> float:
    """RMS (pixels) of the 2-D reprojection error over observed entries of (M, N, 2)."""
    seen = np.all(np.isfinite(observations), axis=-1)
    if not listed_is_faster(seen):
        return rms_px(project(cameras, points), observations)
    view, point = np.nonzero(seen)
    return rms_px(project_listed(cameras, points, view, point), observations[view, point])


def ransac_iterations(inlier_fraction: float, sample_size: int, confidence: float) -> int:
    """Samples needed to draw one all-inlier sample with the given confidence."""
    p_good = min(max(inlier_fraction**sample_size, 1e-12), 1.0 - 1e-12)
    return int(np.ceil(np.log(1.0 - confidence) / np.log(1.0 - p_good)))


def ransac(
    num: int,
    sample_size: int,
    fit,
    errors,
    threshold: float,
    rng: np.random.Generator,
    *,
    confidence: float = 0.999,
    max_iterations: int = 1000,
    refits: int = 3,
    min_iterations: int = 0,
    local_refits: int = 0,
    accept=None,
    batch=None,
):
    """RANSAC with adaptive stopping and a final refit-on-inliers loop.

    Parameters
    ----------
    num : int
        Number of data items.
    sample_size : int
        Items in a minimal sample.
    fit : callable
        ``fit(indices or mask) -> model``, or None when the sample is degenerate.
    errors : callable
        ``errors(model) -> (num,)`` residuals.
    threshold : float
        Inlier threshold on the residuals.
    rng : numpy Generator
    refits : int
        Times the model is refitted on its inliers (stops when the inliers stop changing).
    min_iterations : int
        Samples drawn at least, whatever the adaptive count says: where a wrong model can win
        a large consensus (weak scoring), stopping at the first big one would keep it.
    local_refits : int
        Local optimisation (Chum, Matas & Kittler, LO-RANSAC 2003): each new best model is
        refitted up to this many times on its inliers under twice the threshold, and the refit
        kept when it gathers more. Where minimal samples fit badly (a thin or nearly planar
        point set) the consensus of the true model is found only this way.
    accept : callable, optional
        ``accept(model) -> bool``: a model (after its local refits) that fails it never becomes
        the best one, e.g. one outside a known family. Judged after the refits, because a
        minimal sample's exact fit can fail it where its refit passes.
    batch : callable, optional
        ``batch(samples (B, sample_size) int) -> (models, residuals (B, num))``: the fits of
        many minimal samples at once (None where degenerate; then any row of residuals), the
        very numbers ``fit`` and ``errors`` give one at a time. The samples are then fitted
        and scored ahead in batches (:class:`_Samples`), with the same stream and result.

    Returns
    -------
    model, inliers (num,) bool
        With ``num == sample_size`` the model is fitted on everything.
    """
    def local_optimisation(model, inl, c):
        """Refit a new best model on its inliers under twice the threshold while that gathers
        more (the LO step)."""
        for _ in range(local_refits if c > sample_size else 0):
            wide = errors(model) < 2.0 * threshold
            refit = fit(wide) if wide.sum() > sample_size else None
            if refit is None:
                break
            inl_r = errors(refit) < threshold
            if inl_r.sum() <= c:
                break
            model, inl, c = refit, inl_r, int(inl_r.sum())
        return model, inl, c

    def best_sample():
        """The best consensus (num,) of the samples and its model (None if none was
        acceptable), sampling until the adaptive count says the best is found."""
        best, best_count, best_model, needed, it = np.ones(num, bool), -1, None, max_iterations, 0
        samples = _Samples(rng, num, sample_size, fit, errors, batch)
        while (left := min(max(needed, min_iterations), max_iterations) - it) > 0:
            model, residuals = samples.next(left)
            it += 1
            if model is None:
                continue
            inl = residuals < threshold
            c = int(inl.sum())
            if c > best_count:
                model, inl, c = local_optimisation(model, inl, c)
                if accept is not None and not accept(model):
                    continue
                best, best_count, best_model = inl, c, model
                if c == num:
                    break
                needed = ransac_iterations(c / num, sample_size, confidence)
        samples.finish()
        return best, best_model

    def acceptable(model):
        return model is not None and (accept is None or accept(model))

    best, best_model = np.ones(num, bool), None
    if num > sample_size:
        best, best_model = best_sample()
        if accept is not None and best_model is None:
            raise ReconError("no_acceptable_model", "No sample of the data gave a model of the expected kind.")
    model = fit(best) if best.sum() >= sample_size else None
    model = model if acceptable(model) else best_model
    if model is None:
        raise ReconError("degenerate_data", "Every sample of the data is degenerate; nothing can be fitted.")
    for _ in range(refits):  # refit on the inliers while they change
        inl = errors(model) < threshold
        refit = fit(inl) if inl.sum() >= sample_size and not np.array_equal(inl, best) else None
        if not acceptable(refit):
            break
        best, model = inl, refit
    return model, best


class _Samples:
    """The minimal samples of :func:`ransac` with their models and residuals, drawn from
    ``rng`` one at a time as ``rng.choice(num, size, replace=False)``.

    With ``batch`` they are drawn, fitted and scored ``ahead`` at a time (never more than the
    iterations left), a batched SVD instead of one small decomposition per numpy call;
    :meth:`finish` then rewinds the stream to just after the last sample used, so the stream
    is left as drawing them one by one leaves it.
    """

    def __init__(self, rng, num: int, size: int, fit, errors, batch, ahead: int = 32):
        self.rng, self.num, self.size, self.fit, self.errors, self.batch = rng, num, size, fit, errors, batch
        self.ahead, self.models, self.residuals, self.used, self.state = ahead, [], None, 0, None

    def _draw(self) -> np.ndarray:
        return self.rng.choice(self.num, self.size, replace=False)

    def next(self, left: int):
        """(model or None, residuals (num,) or None) of the next sample; ``left`` >= 1 samples
        at most are still wanted."""
        if self.batch is None:
            model = self.fit(self._draw())
            return model, None if model is None else self.errors(model)
        if self.used == len(self.models):
            self.state = self.rng.bit_generator.state
            self.models, self.residuals = self.batch(np.stack([self._draw() for _ in range(min(self.ahead, left))]))
            self.used = 0
        self.used += 1
        return self.models[self.used - 1], self.residuals[self.used - 1]

    def finish(self) -> None:
        """Rewind the stream to just after the last sample :meth:`next` returned."""
        if self.batch is not None and self.used < len(self.models):
            self.rng.bit_generator.state = self.state
            for _ in range(self.used):
                self._draw()


def undistort_radial(observations: np.ndarray, radial: float, center: np.ndarray, scale: float,
                     undistorted: np.ndarray | None = None) -> np.ndarray:
    """u = c + (m - c)(1 + λ ρ²), ρ = |m - c| / scale: one radial coefficient about a centre.

    observations (..., 2); the inverse of the lens's radial distortion to first order, applied
    to the measurements so that the projective model x ≃ P X holds for u. ``undistorted``
    (N,) bool, for observations (M, N, 2): columns left as they are (observed free of
    distortion already, such as vanishing points of undistorted lines).
    """
    d = observations - center
    rho2 = np.sum(d**2, axis=-1, keepdims=True) / scale**2
    out = center + d * (1.0 + radial * rho2)
    if undistorted is not None:
        out[:, undistorted] = observations[:, undistorted]
    return out
