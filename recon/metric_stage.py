"""The metric stratum of :func:`recon.stratified_reconstruction`: the linear K and metric frame
from the affine stratum [ZWH05 §5], then the metric bundle adjustment (from that solution or an
earlier result) with its outlier rejection, in the scale gauge :data:`SCALE_GAUGE`."""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .bundle import MetricModel, MetricOptions, distorted_projection, metric_bundle_adjustment
from .linalg import reprojection_rms, rms_px, unit_rows
from .lm import LMResult
from .metric import (
    affine_map_from_points,
    fix_scale_gauge,
    free_intrinsics,
    iac_from_infinite_homographies,
    intrinsics_from_iac,
    metric_from_affine,
    nearest_positive_definite,
)
from .types import AffineReconstruction, MetricReconstruction, ProjectiveReconstruction

log = logging.getLogger(__name__)

#: with ``reject_outliers``, the metric adjustment is run again without the observations more than
#: this many robust σ (and this many px) off: a cheirality outlier reprojects tens of px off, and
#: a wrong two-view match a few, at the image's edge where it pulls on k1 and the principal point
METRIC_OUTLIER_SIGMAS, METRIC_OUTLIER_FLOOR_PX = 4.0, 1.0
SCALE_GAUGE = "camera 0 at the origin looking down +z, unit distance between the centres of cameras 0 and 1"


@dataclass(frozen=True)
class MetricInputs:
    """What the metric stage fits, for N columns seen in M views.

    obs (M, N, 2): the undistorted pixels, outliers NaN; raw (M, N, 2): the observed pixels
    (outliers NaN), or None without the projective distortion model; at_infinity (N,) bool;
    undistorted (N,) bool or None: the columns the distortion leaves alone; covariance
    (M, N, 2, 2) relative to a keypoint's, or None; correspondences (P, 2) int.
    """

    obs: np.ndarray
    raw: np.ndarray | None
    at_infinity: np.ndarray
    undistorted: np.ndarray | None
    covariance: np.ndarray | None
    correspondences: np.ndarray


@dataclass(frozen=True)
class MetricStageOptions:
    """How the metric stage runs: the adjustment's model, whether to refine at all, its Huber
    threshold (px), whether to drop the observations far off its first fit, and whom to tell of
    the adjustment's steps (``progress(iteration, cost)``)."""

    model: MetricOptions = MetricOptions()
    refine: bool = True
    huber: float | None = None
    reject_outliers: bool = False
    progress: object = None


class _Metric(NamedTuple):
    """A metric solution: K (3, 3), rotations (M, 3, 3), translations (M, 3), points (N, 4)
    (finite ones with last entry 1), A (4, 4) or None, and k1."""

    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    X: np.ndarray
    A: np.ndarray | None
    radial: float = 0.0


def metric_stage(
    aff: AffineReconstruction, inputs: MetricInputs, options: MetricStageOptions, *,
    proj: ProjectiveReconstruction, warm: MetricReconstruction | None = None,
) -> tuple[MetricReconstruction, dict]:
    """The linear K and metric frame from the undistorted observations, then (``refine``) the
    metric bundle adjustment, and the stage's diagnostics.

    With ``inputs.raw`` and ``refine_radial`` it adjusts on the observed pixels, with the whole
    distortion as k1 about the principal point, started from the projective λ about the image
    centre (k1 ≈ -λ f² / scale²): a λ fixed about the image centre plus a k1 about the
    principal point cannot hold a lens's distortion exactly, and the misfit moves the principal
    point. ``warm``, an earlier metric result on the same observations, is where the adjustment
    starts instead of the linear solution (which is still reported). ``reject_outliers``: the
    adjustment is run again, from where it ended, without the observations of the finite points
    more than ``METRIC_OUTLIER_SIGMAS`` robust σ off (and ``METRIC_OUTLIER_FLOOR_PX``), and
    without the points then left in fewer than two views. A known principal point is held in
    both the linear K and the adjustment.
    """
    model = options.model
    inf = inputs.at_infinity
    lin, diag = _linear_metric(aff, inputs, model, options.refine)
    inl = inputs.correspondences[aff.inliers]
    diag["refined"] = False
    on_raw = bool(options.refine and inputs.raw is not None and model.refine_radial)
    data = inputs.raw if on_raw else inputs.obs  # what the adjustment fits (outliers dropped below)
    und = inputs.undistorted if on_raw else None  # the columns k1 leaves alone
    sol, outliers = lin, None
    if options.refine:
        start = _adjustment_start(lin, inl, inf, warm, proj, on_raw, diag)
        out, res, data, outliers = _adjusted(start, data, inl, inputs, und, options, diag)
        X = out.points.copy()
        X[~inf] = X[~inf] / X[~inf, 3:]
        t, X, A = fix_scale_gauge(out.rotations, out.translations, X, out.affine)
        sol = _Metric(out.K, out.rotations, t, X, A, out.radial)
        diag["refined"] = True
        diag["iterations"] = res.iterations
        fixed_pp = model.principal_point is not None
        diag["intrinsics_std_model"] = intrinsics_std(res.covariance, model.intrinsics, model.refine_radial, fixed_pp)
        diag["intrinsics_std_robust"] = intrinsics_std(res.robust_covariance, model.intrinsics, model.refine_radial,
                                                       fixed_pp)
        # the larger of the two per parameter: the sandwich holds when the model's error
        # assumptions do not, and the model's is the steadier estimate when they do
        diag["intrinsics_std"] = {k: max(v, diag["intrinsics_std_robust"][k])
                                  for k, v in diag["intrinsics_std_model"].items()}
    K, R, t, X = sol.K, sol.R, sol.t, sol.X
    fin_cols = ~inf  # a vanishing point is known to hundreds of px along its lines: not judged in px
    diag["rms_px"] = rms_px(distorted_projection(K, sol.radial, R, t, X[fin_cols],
                                                 None if und is None else und[fin_cols]), data[:, fin_cols])
    diag["on_raw_pixels"] = on_raw
    diag["principal_point_fixed"] = None if model.principal_point is None else model.principal_point.tolist()
    diag["K"] = K.tolist()
    diag["radial"] = float(sol.radial)
    metric = MetricReconstruction(
        K=K, cameras=K @ np.concatenate([R, t[:, :, None]], axis=2), rotations=R, translations=t, points=X,
        affine=sol.A, radial=float(sol.radial), rms=diag["rms_px"], scale_gauge=SCALE_GAUGE, raw_pixels=on_raw,
        outliers=outliers,
    )
    return metric, diag


def _linear_metric(aff: AffineReconstruction, inputs: MetricInputs, model: MetricOptions,
                   refine: bool) -> tuple[_Metric, dict]:
    """K from the image of the absolute conic of the infinite homographies (the nearest
    positive-definite one when it is not, and ``refine`` will correct it), the metric frame,
    and A from the pairs; diagnostics of the conic and of this solution."""
    T = aff.normalized_from_pixel
    inf = inputs.at_infinity
    H_inf = aff.cameras[1:, :, :3]  # camera 0 is [I | 0]: these are the infinite homographies
    c_n = None
    if model.principal_point is not None:  # in the normalised frame of the cameras
        c = T @ np.append(model.principal_point, 1.0)
        c_n = c[:2] / c[2]
    omega, sv = iac_from_infinite_homographies(H_inf, model.intrinsics, c_n)
    eig = np.linalg.eigvalsh(omega)
    positive = bool(eig.min() > 0)
    diag = {
        "iac_singular_values": sv.tolist(),
        "iac_eigenvalues": eig.tolist(),
        "conic_positive_definite": positive,
    }
    if not positive:
        if not refine:
            intrinsics_from_iac(omega)  # raises conic_not_positive_definite with the reason
        log.warning("image of the absolute conic not positive definite; refining from the nearest one")
        omega = nearest_positive_definite(omega)
    K_n = intrinsics_from_iac(omega)
    R, t, X, _ = metric_from_affine(aff.cameras, aff.points, K_n, inf)
    K = np.linalg.inv(T) @ K_n
    K = K / K[2, 2]
    cams = K @ np.concatenate([R, t[:, :, None]], axis=2)
    diag["K_linear"] = K.tolist()
    fin_cols = ~inf  # a vanishing point is known to hundreds of px along its lines: not judged in px
    diag["rms_px_linear"] = reprojection_rms(cams, X[fin_cols], inputs.obs[:, fin_cols])
    inl = inputs.correspondences[aff.inliers]
    fin = ~inf[inl[:, 0]] & ~inf[inl[:, 1]]
    A = affine_map_from_points(X[inl[fin, 0]], X[inl[fin, 1]]) if fin.sum() >= 4 else None
    return _Metric(K, R, t, X, A), diag


def _adjustment_start(lin: _Metric, inl: np.ndarray, inf: np.ndarray, warm: MetricReconstruction | None,
                      proj: ProjectiveReconstruction, on_raw: bool, diag: dict) -> MetricModel:
    """Where the adjustment starts: the linear solution (k1 from the projective λ on the raw
    pixels), or ``warm``, the same observations solved before with other pairs."""
    k1 = 0.0
    if on_raw:
        k1 = -proj.radial * float(np.sqrt(abs(lin.K[0, 0] * lin.K[1, 1]))) ** 2 / proj.radial_scale**2
    diag["started_from"] = "linear"
    fin = ~inf[inl[:, 0]] & ~inf[inl[:, 1]]
    if warm is not None and warm.raw_pixels == on_raw and fin.sum() >= 4:
        Xw = warm.points
        diag["started_from"] = "reused_metric"
        return MetricModel(K=warm.K, radial=warm.radial, rotations=warm.rotations, translations=warm.translations,
                           points=unit_rows(Xw), affine=affine_map_from_points(Xw[inl[fin, 0]], Xw[inl[fin, 1]]))
    return MetricModel(K=lin.K, radial=k1, rotations=lin.R, translations=lin.t, affine=lin.A, points=unit_rows(lin.X))


def _adjusted(start: MetricModel, data: np.ndarray, inl: np.ndarray, inputs: MetricInputs, und, options, diag: dict
              ) -> tuple[MetricModel, LMResult, np.ndarray, np.ndarray | None]:
    """The metric bundle adjustment of ``data`` (M, N, 2) from ``start``, and with
    ``reject_outliers`` once more without the observations far off its fit: the model, the
    adjustment's result (iterations of both runs), the data it fitted last and the (M, N)
    observations it dropped (None without ``reject_outliers``)."""
    inf = inputs.at_infinity

    def adjust(model, data):
        return metric_bundle_adjustment(
            model, data, pairs=inl, at_infinity=inf, options=options.model, huber=options.huber, covariance=True,
            observation_covariance=inputs.covariance, undistorted=und, progress=options.progress,
        )

    observed = data
    out, res = adjust(start, data)
    if not options.reject_outliers:
        return out, res, data, None
    err = np.linalg.norm(distorted_projection(out.K, out.radial, out.rotations, out.translations, out.points,
                                              und) - data, axis=-1)
    seen = np.isfinite(err) & ~inf[None]
    sigma = 1.4826 * float(np.median(err[seen])) / 1.1774  # median of a 2-D Gaussian norm
    bad = seen & (err > max(METRIC_OUTLIER_FLOOR_PX, METRIC_OUTLIER_SIGMAS * sigma))
    if bad.any():
        data = data.copy()
        data[bad] = np.nan
        few = ~inf & (np.isfinite(data[..., 0]).sum(axis=0) < 2)
        data[:, few] = np.nan
        iterations = res.iterations
        out, res = adjust(out, data)
        res = dataclasses.replace(res, iterations=iterations + res.iterations)
    outliers = np.isfinite(observed[..., 0]) & ~np.isfinite(data[..., 0])
    diag["outlier_observations"] = int(outliers.sum())
    diag["outlier_points"] = int((outliers.any(axis=0) & ~np.isfinite(data[..., 0]).any(axis=0)).sum())
    return out, res, data, outliers


def intrinsics_std(covariance: np.ndarray, intrinsics: str, radial: bool, fixed_principal_point: bool = False) -> dict:
    """Standard deviations {fu, fv, u0, v0, skew[, k1]} (pixels; k1 unitless) from the metric
    adjustment's covariance (p, p), whose first rows are the intrinsics it estimates
    (:func:`recon.metric.free_intrinsics`): a parameter the model fixes has 0, and under
    square pixels fu and fv share the std of f. From the model's covariance this is the
    precision the images allow if the errors are independent and of the size the residuals
    show; from the robust one (a sandwich, a point's observations one cluster) also when a
    point's errors are alike in its views or larger on some points, as a pair's across two
    prints are. Errors shared by many points (a systematic misplacement) come on top."""
    names = free_intrinsics(intrinsics, fixed_principal_point) + (("k1",) if radial else ())
    std = np.sqrt(np.clip(np.diag(covariance)[: len(names)], 0.0, None))
    got = dict(zip(names, std.tolist(), strict=True))
    out = {"fu": got.get("fu", got.get("f")), "fv": got.get("fv", got.get("f")), "u0": got.get("u0", 0.0),
           "v0": got.get("v0", 0.0), "skew": got.get("s", 0.0)}
    if radial:
        out["k1"] = got["k1"]
    return out
