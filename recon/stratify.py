"""The strata chained: projective → quasi-affine → affine → metric, with diagnostics."""

from __future__ import annotations

import logging
import time
from contextlib import contextmanager
from typing import Callable

import numpy as np

from .affine import affine_from_quasi_affine
from .bundle import MetricOptions
from .errors import ReconError
from .homography import infinite_homography_check, plane_spans
from .metric_stage import MetricInputs, MetricStageOptions, metric_stage
from .projective import projective_reconstruction
from .quasi_affine import quasi_affine_from_projective
from .types import (
    AffineReconstruction, MetricReconstruction, ProjectiveReconstruction, QuasiAffineReconstruction,
    StratifiedReconstruction,
)

log = logging.getLogger(__name__)

INTRINSICS_MODELS = ("general", "zero_skew", "square_pixels")
#: a refined metric result reprojecting worse than this (px), and than this many times the
#: projective RMS, is refused: the plane at infinity or K found does not fit the images
METRIC_RMS_LIMIT_PX = 5.0
METRIC_RMS_LIMIT_RATIO = 5.0
#: relative distance of H^{0i} from the span of the planes' homographies above which recon
#: warns: consistent data stay near 1e-3 on exact faces at 1.5 px noise and near 0.1 with faces
#: found automatically on photos, where homographies the cameras do not support are 0.85 or more
PLANE_SPAN_WARNING = 0.3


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
    warm_start: bool = True,
    observation_covariance: np.ndarray | None = None,
    undistorted: np.ndarray | None = None,
    rigid: bool = False,
    principal_point: tuple[float, float] | None = None,
    progress: Callable[[str], None] | None = None,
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
        metric adjustment starts from its metric result (``diagnostics["metric"]["started_from"]``)
        unless ``warm_start`` is False, and the WH02 check takes its ``plane_spans`` (the same
        ``planes``). With ``warm_start=False`` and ``rng=reuse.stream_after_projective()`` the
        result is the one a fresh call with ``reuse``'s seed gives (with this call's intrinsics,
        pairs and affine options), without the projective stratum's work.
    similarity : bool
        A is known to be a similarity, a reflection or a rigid motion (scenarios similar,
        mirror, moving): RANSAC then drops samples whose Ĥ cannot be one (see
        :func:`recon.homography3d.homography3d_ransac`). On a thin scene such as a facade, a wrong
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
    progress : callable, optional
        ``progress(message)`` at the start of every stratum and after every step of the two
        bundle adjustments (the metric one takes seconds on tens of thousands of points): one
        line of text each, such as ``"metric adjustment: step 3, RMS 0.68 px"``.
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
    undistorted = _validate_undistorted(undistorted, obs)
    rng = np.random.default_rng(rng)
    timings = {}
    tell = _Progress(progress, obs)
    with _timed(timings, "projective", tell):
        radial_center, radial_scale = _lens_centre(distortion, image_size)
        if reuse is not None and reuse.projective.points.shape[0] != obs.shape[1]:
            raise ReconError("bad_shape", "`reuse` is a reconstruction of other observations.")
        if reuse is not None:
            proj = reuse.projective
        else:
            proj = projective_reconstruction(
                obs, rng=rng, at_infinity=inf, huber=huber, radial_center=radial_center,
                radial_scale=radial_scale if radial_scale else 1.0, reject_outliers=reject_outliers,
                undistorted=undistorted if distortion else None, covariance=obs_cov,
                progress=tell.adjustment("projective adjustment", proj_scale=True),
            )
        stream = None if reuse is not None else rng.bit_generator.state  # where the affine draws start
        raw = proj.without_outliers(obs)  # the observed pixels
        obs = proj.undistort(obs)
    with _timed(timings, "quasi_affine", tell):
        qa = (reuse.quasi_affine if reuse is not None else
              quasi_affine_from_projective(proj, obs, at_infinity=inf, max_outlier_fraction=max_outlier_fraction))
    with _timed(timings, "affine", tell):
        aff, aff_diag = affine_from_quasi_affine(
            qa, obs, corr, at_infinity=inf, rng=rng,
            pair_threshold=max(3.0, 4.0 * proj.rms) if pair_threshold is None else pair_threshold,
            intrinsics=intrinsics, similarity=similarity,
        )
        spans = _plane_span_check(aff, obs, planes, reuse, aff_diag)
    with _timed(timings, "metric", tell):
        metric, metric_diag = metric_stage(
            aff,
            MetricInputs(obs=obs, raw=raw if distortion else None, at_infinity=inf,
                         undistorted=undistorted if distortion else None,
                         covariance=_relative_covariance(obs_cov, proj.rms), correspondences=corr),
            MetricStageOptions(
                model=MetricOptions(intrinsics=intrinsics, refine_radial=refine_radial, principal_point=pp,
                                    affine_model=("rigid" if rigid else "similarity") if similarity else "affine"),
                refine=refine, huber=huber, reject_outliers=reject_outliers,
                progress=tell.adjustment("metric adjustment"),
            ),
            proj=proj, warm=reuse.metric if reuse is not None and warm_start else None,
        )
    if refine:
        _refuse_failed_upgrade(metric, proj, aff_diag)
    return StratifiedReconstruction(
        K=metric.K, cameras=metric.cameras, points=metric.points,
        diagnostics=_diagnostics(proj, qa, aff, aff_diag, metric, metric_diag, timings),
        projective=proj, quasi_affine=qa, affine=aff, metric=metric, plane_spans=spans, projective_stream=stream,
    )


@contextmanager
def _timed(timings: dict, stage: str, tell: _Progress):
    """Seconds spent in the block, as ``timings[stage]``; ``tell`` hears of its start."""
    tell(f"{stage.replace('_', '-')} stratum")
    t = time.perf_counter()
    yield
    timings[stage] = time.perf_counter() - t


class _Progress:
    """The ``progress`` callable of :func:`stratified_reconstruction` (or None), and the
    per-step callbacks of its bundle adjustments, which turn a cost into an RMS over the
    observations (M, N, 2)."""

    def __init__(self, progress, obs: np.ndarray):
        self.progress = progress
        self.num_observations = max(int(np.isfinite(obs[..., 0]).sum()), 1)

    def __call__(self, message: str) -> None:
        if self.progress is not None:
            self.progress(message)

    def adjustment(self, name: str, proj_scale: bool = False):
        """``step(iteration, cost)`` for one adjustment, or None without ``progress``; the
        projective one's cost is in normalised image units, so it reports the cost only."""
        if self.progress is None:
            return None

        def step(iteration: int, cost: float) -> None:
            if proj_scale:
                self.progress(f"{name}: step {iteration}")
            else:
                self.progress(f"{name}: step {iteration}, RMS {np.sqrt(cost / self.num_observations):.3g} px")

        return step


def _lens_centre(distortion: bool, image_size) -> tuple[np.ndarray | None, float | None]:
    """The centre (2,) and radius scale (px) of the projective distortion model: the image
    centre and half its diagonal; (None, None) without ``distortion``."""
    if not distortion:
        return None, None
    if image_size is None:
        raise ReconError("bad_argument", "distortion=True needs image_size=(width, height).")
    w, h = image_size
    return np.array([(w - 1) / 2.0, (h - 1) / 2.0]), 0.5 * float(np.hypot(w, h))


def _plane_span_check(aff: AffineReconstruction, obs: np.ndarray, planes, reuse: StratifiedReconstruction | None,
                      aff_diag: dict) -> list | None:
    """WH02 Prop. 5 with 4 or more ``planes``: each view's distance of H^{0i} from the span of
    the planes' homographies, into ``aff_diag`` (a warning when far); the spans, reused from
    ``reuse`` (the same observations) when it has them, or None without the planes."""
    if planes is None or len(planes) < 4:
        return None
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
    return spans


def _refuse_failed_upgrade(metric: MetricReconstruction, proj: ProjectiveReconstruction, aff_diag: dict) -> None:
    """Raise ``metric_upgrade_failed`` when the refined metric result reprojects far worse than
    the projective one (:data:`METRIC_RMS_LIMIT_PX`, :data:`METRIC_RMS_LIMIT_RATIO`)."""
    limit = max(METRIC_RMS_LIMIT_PX, METRIC_RMS_LIMIT_RATIO * proj.rms)
    if not metric.rms <= limit:
        raise ReconError(
            "metric_upgrade_failed",
            f"The metric reconstruction reprojects with {metric.rms:.3g} px RMS where the projective one "
            f"had {proj.rms:.3g} px: the plane at infinity or K found does not fit the images (chosen by "
            f"rule {aff_diag.get('rule')!r} from {aff_diag.get('num_inliers')} pairs). Add correct pairs "
            "(manual ones in recon label), more views, or pairs on more faces.",
        )


def _diagnostics(proj: ProjectiveReconstruction, qa: QuasiAffineReconstruction, aff: AffineReconstruction,
                 aff_diag: dict, metric: MetricReconstruction, metric_diag: dict, timings: dict) -> dict:
    """The JSON-ready diagnostics of :func:`stratified_reconstruction`, per stratum."""
    return {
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


def _validate_undistorted(undistorted, obs: np.ndarray) -> np.ndarray | None:
    """``undistorted`` as an (N,) bool array, or None."""
    if undistorted is None:
        return None
    undistorted = np.asarray(undistorted, bool)
    if undistorted.shape != (obs.shape[1],):
        raise ReconError("bad_shape", f"undistorted must be ({obs.shape[1]},) bool, one per column.")
    return undistorted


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
