"""The strata chained: projective → quasi-affine → affine → metric, with diagnostics."""

from __future__ import annotations

import dataclasses
import logging
import time

import numpy as np

from .affine import affine_from_quasi_affine
from .bundle import MetricModel, distorted_projection, free_intrinsics, metric_bundle_adjustment
from .errors import ReconError
from .homography import infinite_homography_check, plane_spans
from .linalg import reprojection_rms, rms_px, unit_rows
from .metric import (
    affine_map_from_points,
    fix_scale_gauge,
    iac_from_infinite_homographies,
    intrinsics_from_iac,
    metric_from_affine,
    nearest_positive_definite,
)
from .projective import projective_reconstruction
from .quasi_affine import quasi_affine_from_projective
from .types import MetricReconstruction, StratifiedReconstruction

log = logging.getLogger(__name__)

INTRINSICS_MODELS = ("general", "zero_skew", "square_pixels")
#: Relative distance of H^{0i} from the planes' homography span above which recon warns. Seen:
#: <= 7e-4 on synthetic faces at 1.5 px noise, 0.02–0.11 with the faces found on the rendered
#: photos, 0.85+ for homographies the cameras do not support.
METRIC_RMS_LIMIT_PX = 5.0  # a refined metric result worse than this (and 5x the projective RMS) is refused
METRIC_RMS_LIMIT_RATIO = 5.0
PLANE_SPAN_WARNING = 0.3
#: with ``reject_outliers``, the metric adjustment is run again without the observations more than
#: this many robust σ (and this many px) off: a cheirality outlier reprojects tens of px off, and
#: a wrong two-view match a few, at the image's edge where it pulls on k1 and the principal point
METRIC_OUTLIER_SIGMAS, METRIC_OUTLIER_FLOOR_PX = 4.0, 1.0
SCALE_GAUGE = "camera 0 at the origin looking down +z, unit distance between the centres of cameras 0 and 1"


def _validate(observations, correspondences, intrinsics, at_infinity):
    obs = np.asarray(observations, dtype=float)
    if obs.ndim != 3 or obs.shape[2] != 2:
        raise ReconError("bad_shape", f"observations.shape={obs.shape} but expected (M, N, 2).")
    M, N = obs.shape[:2]
    if M < 2:
        raise ReconError("too_few_views", f"observations has {M} view(s); at least 2 are needed.")
    if np.isinf(obs).any():
        raise ReconError("non_finite", "observations contain inf; mark unseen points with NaN only.")
    half = np.isnan(obs).any(-1) & ~np.isnan(obs).all(-1)
    if half.any():
        m, n = np.argwhere(half)[0]
        raise ReconError("non_finite", f"observations[{m}, {n}] has one NaN coordinate; use NaN for both or neither.")
    corr = np.asarray(correspondences)
    if corr.ndim != 2 or corr.shape[1] != 2:
        raise ReconError("bad_shape", f"correspondences.shape={corr.shape} but expected (P, 2).")
    if corr.size and not np.issubdtype(corr.dtype, np.integer):
        if not np.all(np.isfinite(corr)) or not np.all(corr == np.round(corr)):
            raise ReconError("bad_shape", "correspondences must hold integer column indices.")
    corr = corr.astype(int)
    if corr.size and (corr.min() < 0 or corr.max() >= N):
        raise ReconError("bad_index", f"correspondences index columns outside 0..{N - 1}.")
    if len(corr) < 5:
        raise ReconError(
            "too_few_correspondences",
            f"{len(corr)} correspondences given; the 3-D homography needs at least 5 pairs of points "
            "(not all coplanar).",
        )
    if intrinsics not in INTRINSICS_MODELS:
        raise ReconError("bad_intrinsics_model", f"intrinsics={intrinsics!r} is not one of {INTRINSICS_MODELS}.")
    if intrinsics == "general" and M < 3:
        raise ReconError(
            "too_few_views_for_intrinsics",
            f"A general K (5 parameters) needs at least 3 views, got {M}; pass intrinsics='zero_skew' or "
            "'square_pixels' for two views.",
        )
    if at_infinity is None:
        inf = np.zeros(N, bool)
    else:
        inf = np.asarray(at_infinity)
        if inf.shape != (N,):
            raise ReconError("bad_shape", f"at_infinity.shape={inf.shape} but expected ({N},).")
        inf = inf.astype(bool)
    same = corr[:, 0] == corr[:, 1]
    if (same & ~inf[corr[:, 0]]).any():
        raise ReconError(
            "bad_index",
            "A correspondence pairs a finite point with itself; only points at infinity may map to themselves.",
        )
    return obs, corr, inf


def stratified_reconstruction(
    observations: np.ndarray,
    correspondences: np.ndarray,
    *,
    intrinsics: str = "general",
    at_infinity: np.ndarray | None = None,
    refine: bool = True,
    rng: np.random.Generator | int | None = None,
    pair_threshold: float | None = None,
    huber: float | None = None,
    refine_radial: bool = False,
    planes=None,
    distortion: bool = False,
    image_size: tuple[int, int] | None = None,
    max_outlier_fraction: float = 0.0,
    reject_outliers: bool = False,
    similarity: bool = False,
    reuse: StratifiedReconstruction | None = None,
    observation_covariance: np.ndarray | None = None,
    undistorted: np.ndarray | None = None,
    rigid: bool = False,
    principal_point: tuple[float, float] | None = None,
) -> StratifiedReconstruction:
    """Metric reconstruction and K from images of two objects related by a 3-D affine map.

    Parameters
    ----------
    observations : (M, N, 2) float
        Pixels, NaN where point n is not seen in view m. Every point needs two views.
    correspondences : (P, 2) int
        Rows (i, j): Y_j = A X_i for one unknown affine A; i and j index columns of
        ``observations``. P >= 5, not all coplanar.
    intrinsics : {"general", "zero_skew", "square_pixels"}
        "general" (5 parameters) needs M >= 3; the constrained models work from 2 views.
    at_infinity : (N,) bool, optional
        Points known to be at infinity (vanishing points): they take part in the homography but
        not in the cheiral inequalities.
    refine : bool
        Finish with a metric bundle adjustment of K, cameras, points and A (beyond the paper's
        linear chain; removes its bias). Without it an indefinite conic is an error.
    rng : Generator, int or None
        Seeds the RANSACs.
    pair_threshold : float, optional
        Pixel threshold on each pair's reprojection RMS under Y = Ĥ X (RANSAC over 5-pair
        samples); default max(3 px, 4 × the projective RMS).
    reuse : StratifiedReconstruction, optional
        An earlier result on the same observations with the same projective options: its
        projective and quasi-affine strata are taken as they are (the pairs do not enter them),
        and only the affine and metric strata run, on this call's ``correspondences``; the
        metric adjustment starts from its metric result (``diagnostics["metric"]["started_from"]``),
        and the WH02 check takes its ``plane_spans`` (the same ``planes``).
    similarity : bool
        A is known to be a similarity, a reflection or a rigid motion (scenarios similar,
        mirror, moving): RANSAC then drops samples whose Ĥ cannot be one (see
        :func:`recon.affine.homography3d_ransac`). On a thin scene such as a facade, a wrong
        Ĥ that is right on the dominant plane gathers as large a consensus as the true one.
        The metric adjustment then adjusts A as a similarity (7 parameters, not 12).
    rigid : bool
        With ``similarity``: A is a rigid motion or a mirror reflection (scale 1: moving,
        mirror), and the metric adjustment holds its scale at 1 (6 parameters).
    huber : float, optional
        Huber threshold (px) for both bundle adjustments; None for plain least squares.
    observation_covariance : (M, N, 2, 2) float, optional
        Covariance (pixels²) of the observations that are less certain than a keypoint, NaN
        for the others (keypoints). The metric adjustment weighs them by it, against the
        keypoints' own noise (the projective RMS); vanishing points, intersections of a few
        drawn lines far outside the image, are the case in point. The other strata ignore it.
    refine_radial : bool
        Also estimate one radial distortion coefficient in the metric adjustment.
    distortion : bool
        Estimate one radial distortion coefficient λ about the image centre inside the
        projective bundle adjustment (needs ``image_size``); the later strata use the
        undistorted observations. With ``refine_radial`` the metric adjustment then works on
        the observed pixels with the whole distortion as k1 about the principal point (the
        model of COLMAP's SIMPLE_RADIAL camera), started from λ; without it, its k1 stays 0 on
        the undistorted observations. ``diagnostics["distortion"]`` reports both, and
        :meth:`StratifiedReconstruction.metric_observations` gives the observations the metric
        model reprojects into.
    undistorted : (N,) bool, optional
        With ``distortion``: columns observed free of lens distortion already, such as
        vanishing points of lines undistorted with the λ of the tracks alone. Neither λ nor k1
        applies to them, and they do not enter λ's estimate.
    max_outlier_fraction : float
        Fraction of points whose depths cannot be signed consistently (outlier tracks) that is
        tolerated: they are left out of the cheiral inequalities and listed in
        ``diagnostics["quasi_affine"]["outliers"]``. 0 (the default) refuses any.
    reject_outliers : bool
        Drop observations far from their projective reprojection (see
        :func:`recon.projective.projective_reconstruction`) before the later strata, and run
        the metric bundle adjustment again without those far off its first fit (more than
        ``METRIC_OUTLIER_SIGMAS`` robust σ and ``METRIC_OUTLIER_FLOOR_PX``); they are
        ``metric.outliers`` and ``diagnostics["metric"]["outlier_observations"]``.
    image_size : (width, height), optional
        Pixels; the centre of the distortion is ((width - 1) / 2, (height - 1) / 2).
    principal_point : (u0, v0), optional
        A known principal point (pixels), such as the image centre that COLMAP's default
        self-calibration assumes: the linear K is solved with it (one or two unknowns fewer)
        and the metric adjustment holds it there. None (the default) estimates it.
    planes : list of int arrays, optional
        Columns of ``observations`` known to lie on one plane each (faces of the objects). With
        4 or more, ``diagnostics["affine"]["infinite_homography_in_plane_span"]`` gives, per
        view i, how far the affine stratum's H^{0i} is from the span of the planes' homographies
        (WH02 Prop. 5; 0 = in the span): an independent check that the reconstruction agrees
        with the images' plane homographies (it cannot single out the plane at infinity).

    Returns
    -------
    StratifiedReconstruction
        ``K`` (3, 3), ``cameras`` (M, 3, 4) with camera 0 = K [I | 0], ``points`` (N, 4) and
        ``diagnostics``: a JSON-ready dict with, per stratum, ``projective`` (RMS px,
        iterations), ``quasi_affine`` (LP margin), ``affine`` (``eigenvalues``, ``candidates``,
        ``rule`` that chose the plane, ``modulus_residuals``, inlier count), ``metric``
        (conic singular values, whether it was positive definite, linear and refined K and
        RMS), ``scale_gauge`` and ``timings`` (seconds per stage).

    Raises
    ------
    ReconError
        With ``reason`` one of ``bad_shape``, ``non_finite``, ``bad_index``, ``too_few_views``,
        ``too_few_correspondences``, ``coplanar_group``, ``planar_motion``,
        ``cheirality_infeasible``, ``conic_not_positive_definite``,
        ``too_few_views_for_intrinsics``, ``plane_at_infinity_ambiguous``, ...
    """
    obs, corr, inf = _validate(observations, correspondences, intrinsics, at_infinity)
    obs_cov = _validate_covariance(observation_covariance, obs)
    pp = _principal_point(principal_point)
    if undistorted is not None:
        undistorted = np.asarray(undistorted, bool)
        if undistorted.shape != (obs.shape[1],):
            raise ReconError("bad_shape", f"undistorted must be ({obs.shape[1]},) bool, one per column.")
    rng = np.random.default_rng(rng)
    timings = {}
    t = time.perf_counter()
    radial_center = radial_scale = None
    if distortion:
        if image_size is None:
            raise ReconError("bad_argument", "distortion=True needs image_size=(width, height).")
        w, h = image_size
        radial_center = np.array([(w - 1) / 2.0, (h - 1) / 2.0])
        radial_scale = 0.5 * float(np.hypot(w, h))
    if reuse is not None and reuse.projective.points.shape[0] != obs.shape[1]:
        raise ReconError("bad_shape", "`reuse` is a reconstruction of other observations.")
    if reuse is not None:
        proj = reuse.projective
    else:
        proj = projective_reconstruction(
            obs, rng=rng, at_infinity=inf, huber=huber, radial_center=radial_center,
            radial_scale=radial_scale if radial_scale else 1.0, reject_outliers=reject_outliers,
            undistorted=undistorted if distortion else None, covariance=obs_cov,
        )
    raw = proj.without_outliers(obs)  # the observed pixels
    obs = proj.undistort(obs)
    timings["projective"] = time.perf_counter() - t
    t = time.perf_counter()
    qa = (reuse.quasi_affine if reuse is not None else
          quasi_affine_from_projective(proj, obs, at_infinity=inf, max_outlier_fraction=max_outlier_fraction))
    timings["quasi_affine"] = time.perf_counter() - t
    t = time.perf_counter()
    if pair_threshold is None:
        pair_threshold = max(3.0, 4.0 * proj.rms)
    aff, aff_diag = affine_from_quasi_affine(
        qa, obs, corr, at_infinity=inf, rng=rng, pair_threshold=pair_threshold,
        intrinsics=intrinsics, similarity=similarity,
    )
    spans = None
    if planes is not None and len(planes) >= 4:
        T = aff.normalized_from_pixel
        H_inf = np.linalg.inv(T) @ aff.cameras[1:, :, :3] @ T  # in pixels
        spans = reuse.plane_spans if reuse is not None and reuse.plane_spans is not None else \
            plane_spans(obs, planes, len(obs))  # of the same observations when reused
        residuals = infinite_homography_check(H_inf, obs, planes, spans=spans)
        aff_diag["infinite_homography_in_plane_span"] = residuals
        if np.nanmax(residuals) > PLANE_SPAN_WARNING:
            log.warning(
                "the infinite homography is %.3g away from the span of the plane homographies "
                "(WH02 Prop. 5): the reconstruction disagrees with the images' plane homographies",
                np.nanmax(residuals),
            )
    timings["affine"] = time.perf_counter() - t
    t = time.perf_counter()
    metric, metric_diag = _metric_stage(
        aff, obs, corr, inf, intrinsics, refine, huber, refine_radial,
        obs_cov=_relative_covariance(obs_cov, proj.rms), raw=raw if distortion else None, proj=proj,
        warm=None if reuse is None else reuse.metric, undistorted=undistorted if distortion else None,
        affine_model=("rigid" if rigid else "similarity") if similarity else "affine", reject_outliers=reject_outliers,
        principal_point=pp,
    )
    timings["metric"] = time.perf_counter() - t
    limit = max(METRIC_RMS_LIMIT_PX, METRIC_RMS_LIMIT_RATIO * proj.rms)
    if refine and not metric.rms <= limit:
        raise ReconError(
            "metric_upgrade_failed",
            f"The metric reconstruction reprojects with {metric.rms:.3g} px RMS where the projective one "
            f"had {proj.rms:.3g} px: the plane at infinity or K found does not fit the images (chosen by "
            f"rule {aff_diag.get('rule')!r} from {aff_diag.get('num_inliers')} pairs). Add correct pairs "
            "(manual ones in recon label), more views, or pairs on more faces.",
        )
    diagnostics = {
        "projective": {
            "rms_px_initial": proj.rms_initial, "rms_px": proj.rms, "iterations": proj.iterations,
            "outlier_observations": int(proj.outliers.sum()) if proj.outliers is not None else 0,
            "single_view_points": int(proj.single_view.sum()) if proj.single_view is not None else 0,
        },
        "quasi_affine": {
            "margin": qa.margin, "cameras_in_hull": qa.cameras_in_hull, "outliers": qa.outliers.tolist(),
        },
        "affine": aff_diag | {"homography": aff.homography.tolist()},
        "metric": metric_diag,
        "distortion": {
            "projective_lambda": proj.radial,
            "center_px": None if proj.radial_center is None else proj.radial_center.tolist(),
            "radius_scale_px": proj.radial_scale,
            "metric_k1": metric.radial,
            "metric_on_raw_pixels": metric.raw_pixels,
            "model": ("x_d = x_n (1 + k1 |x_n|²) about the principal point, on the observed pixels "
                      "(λ about the image centre, u = c + (m - c)(1 + λ |m - c|² / scale²), only seeds k1)"
                      if metric.raw_pixels else
                      "u = c + (m - c)(1 + λ |m - c|² / scale²), then x_d = x_n (1 + k1 |x_n|²)"),
        },
        "scale_gauge": metric.scale_gauge,
        "timings": timings,
    }
    return StratifiedReconstruction(
        K=metric.K, cameras=metric.cameras, points=metric.points, diagnostics=diagnostics,
        projective=proj, quasi_affine=qa, affine=aff, metric=metric, plane_spans=spans,
    )


def intrinsics_std(covariance: np.ndarray, intrinsics: str, radial: bool, fixed_principal_point: bool = False) -> dict:
    """Standard deviations {fu, fv, u0, v0, skew[, k1]} (pixels; k1 unitless) from the metric
    adjustment's covariance (p, p), whose first rows are the intrinsics it estimates
    (:func:`recon.bundle.free_intrinsics`): a parameter the model fixes has 0, and under
    square pixels fu and fv share the std of f. This is the precision the images allow,
    assuming independent errors of the size the residuals show; correlated keypoint errors
    (systematic misplacement) come on top."""
    names = free_intrinsics(intrinsics, fixed_principal_point) + (("k1",) if radial else ())
    std = np.sqrt(np.clip(np.diag(covariance)[: len(names)], 0.0, None))
    got = dict(zip(names, std.tolist(), strict=True))
    out = {"fu": got.get("fu", got.get("f")), "fv": got.get("fv", got.get("f")), "u0": got.get("u0", 0.0),
           "v0": got.get("v0", 0.0), "skew": got.get("s", 0.0)}
    if radial:
        out["k1"] = got["k1"]
    return out


def _validate_covariance(cov, obs: np.ndarray) -> np.ndarray | None:
    """``observation_covariance`` as a float (M, N, 2, 2) array, or None."""
    if cov is None:
        return None
    cov = np.asarray(cov, float)
    if cov.shape != obs.shape[:2] + (2, 2):
        raise ReconError("bad_shape", f"observation_covariance has shape {cov.shape}; it must be (M, N, 2, 2) = "
                                      f"{obs.shape[:2] + (2, 2)}, NaN where an observation is a keypoint.")
    given = np.all(np.isfinite(cov), axis=(-2, -1))
    sym = np.allclose(cov[given], np.swapaxes(cov[given], -1, -2))
    if not sym or (len(cov[given]) and np.linalg.eigvalsh(cov[given]).min() <= 0):
        raise ReconError("bad_covariance", "observation_covariance must be symmetric positive definite where given.")
    return cov


def _relative_covariance(cov: np.ndarray | None, keypoint_rms: float) -> np.ndarray | None:
    """Covariances (M, N, 2, 2) over a keypoint's (per coordinate, from the projective RMS of
    2-D errors, at least 0.1 px): the metric adjustment's nominal observation is a keypoint."""
    if cov is None:
        return None
    var = max(float(keypoint_rms) ** 2 / 2.0, 0.01)
    return cov / var


def _principal_point(principal_point) -> np.ndarray | None:
    """``principal_point`` as a finite (2,) array, or None."""
    if principal_point is None:
        return None
    try:
        c = np.asarray(principal_point, float)
    except (TypeError, ValueError):
        c = np.full(0, np.nan)
    if c.shape != (2,) or not np.all(np.isfinite(c)):
        raise ReconError("bad_argument", f"principal_point must be two finite pixel coordinates (u0, v0), "
                                         f"not {principal_point!r}.")
    return c


def _metric_stage(aff, obs, corr, inf, intrinsics, refine, huber, refine_radial, obs_cov=None, raw=None, proj=None,
                  warm=None, undistorted=None, affine_model="affine", reject_outliers=False, principal_point=None):
    """The linear K and metric frame from the undistorted ``obs``, then (``refine``) the metric
    bundle adjustment. With ``raw`` (the observed pixels, outliers NaN) it adjusts on those,
    with the whole distortion as k1 about the principal point, started from the projective
    λ about the image centre (k1 ≈ -λ f² / scale²): a λ fixed about the image centre plus a
    k1 about the principal point cannot hold a lens's distortion exactly, and the misfit
    moves the principal point. ``warm``, an earlier metric result on the same observations,
    is where the adjustment starts instead of the linear solution (which is still reported).
    ``reject_outliers``: the adjustment is run again, from where it ended, without the
    observations of the finite points more than ``METRIC_OUTLIER_SIGMAS`` robust σ off (and
    ``METRIC_OUTLIER_FLOOR_PX``), and without the points then left in fewer than two views.
    ``principal_point`` (2,) pixels, when known, is held in both the linear K and the adjustment."""
    T = aff.normalized_from_pixel
    pixel_from_normalized = np.linalg.inv(T)
    H_inf = aff.cameras[1:, :, :3]  # camera 0 is [I | 0]: these are the infinite homographies
    c_n = None
    if principal_point is not None:  # in the normalised frame of the cameras
        c = T @ np.append(principal_point, 1.0)
        c_n = c[:2] / c[2]
    omega, sv = iac_from_infinite_homographies(H_inf, intrinsics, c_n)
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
    K = pixel_from_normalized @ K_n
    K = K / K[2, 2]
    cams = K @ np.concatenate([R, t[:, :, None]], axis=2)
    diag["K_linear"] = K.tolist()
    fin_cols = ~inf  # a vanishing point is known to hundreds of px along its lines: not judged in px
    diag["rms_px_linear"] = reprojection_rms(cams, X[fin_cols], obs[:, fin_cols])
    inl = corr[aff.inliers]
    fin = ~inf[inl[:, 0]] & ~inf[inl[:, 1]]
    A = affine_map_from_points(X[inl[fin, 0]], X[inl[fin, 1]]) if fin.sum() >= 4 else None
    radial = 0.0
    diag["refined"] = False
    on_raw = bool(refine and raw is not None and refine_radial)
    data = raw if on_raw else obs  # what the adjustment fits (outliers dropped below)
    observed = data
    und = undistorted if on_raw else None  # the columns k1 leaves alone
    outliers = None
    if refine:
        k1 = 0.0
        if on_raw:
            k1 = -proj.radial * float(np.sqrt(abs(K[0, 0] * K[1, 1]))) ** 2 / proj.radial_scale**2
        model = MetricModel(K=K, radial=k1, rotations=R, translations=t, affine=A, points=unit_rows(X))
        diag["started_from"] = "linear"
        if warm is not None and warm.raw_pixels == on_raw and fin.sum() >= 4:
            # the same observations solved before (with other pairs): start where that ended
            Xw = warm.points
            model = MetricModel(K=warm.K, radial=warm.radial, rotations=warm.rotations,
                                translations=warm.translations, points=unit_rows(Xw),
                                affine=affine_map_from_points(Xw[inl[fin, 0]], Xw[inl[fin, 1]]))
            diag["started_from"] = "reused_metric"

        def adjust(start, data):
            return metric_bundle_adjustment(
                start, data, pairs=inl, at_infinity=inf, intrinsics=intrinsics,
                refine_radial=refine_radial, huber=huber, covariance=True, observation_covariance=obs_cov,
                undistorted=und, affine_model=affine_model,
                principal_point=principal_point,
            )

        out, res = adjust(model, data)
        if reject_outliers:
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
        K, R, t, A, radial = out.K, out.rotations, out.translations, out.affine, out.radial
        X = out.points.copy()
        X[~inf] = X[~inf] / X[~inf, 3:]
        t, X, A = fix_scale_gauge(R, t, X, A)
        cams = K @ np.concatenate([R, t[:, :, None]], axis=2)
        diag["refined"] = True
        diag["iterations"] = res.iterations
        diag["intrinsics_std"] = intrinsics_std(res.covariance, intrinsics, refine_radial,
                                                principal_point is not None)
    diag["rms_px"] = rms_px(distorted_projection(K, radial, R, t, X[fin_cols], None if und is None else und[fin_cols]),
                            data[:, fin_cols])
    diag["on_raw_pixels"] = on_raw
    diag["principal_point_fixed"] = None if principal_point is None else principal_point.tolist()
    diag["K"] = K.tolist()
    diag["radial"] = float(radial)
    metric = MetricReconstruction(
        K=K, cameras=cams, rotations=R, translations=t, points=X, affine=A, radial=float(radial),
        rms=diag["rms_px"], scale_gauge=SCALE_GAUGE, raw_pixels=on_raw,
        outliers=outliers,
    )
    return metric, diag
