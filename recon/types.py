"""Frozen dataclasses passed between the strata.

Every stratum keeps its cameras in the *normalised* image frame (one similarity T =
``normalized_from_pixel`` shared by all views, so a constant K stays constant); camera 0 is
[I | 0] there through the projective, quasi-affine and affine strata. ``pixel_cameras``
gives them in pixels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .errors import ReconError
from .linalg import undistort_radial


@dataclass(frozen=True)
class _Stratum:
    cameras: np.ndarray  # (M, 3, 4), normalised image frame
    points: np.ndarray  # (N, 4) homogeneous
    normalized_from_pixel: np.ndarray  # (3, 3)

    def pixel_cameras(self) -> np.ndarray:
        """Cameras (M, 3, 4) that map to pixels."""
        return np.linalg.inv(self.normalized_from_pixel) @ self.cameras


@dataclass(frozen=True)
class ProjectiveReconstruction(_Stratum):
    """Projective cameras and points; ``rms`` is the reprojection RMS in pixels.

    ``radial`` is the coefficient λ estimated about ``radial_center`` (pixels) with radii over
    ``radial_scale`` pixels (0 and None when not estimated); :meth:`undistort` applies it,
    except to the ``undistorted`` columns (observed free of distortion).
    """

    rms_initial: float = float("nan")
    rms: float = float("nan")
    iterations: int = 0
    radial: float = 0.0
    radial_center: np.ndarray | None = None
    radial_scale: float = 1.0
    undistorted: np.ndarray | None = None  # (N,) bool columns the radial model leaves alone
    outliers: np.ndarray | None = None  # (M, N) bool: observations dropped as outliers
    single_view: np.ndarray | None = None  # (N,) bool: points seen in one view only, left out

    def without_outliers(self, observations: np.ndarray) -> np.ndarray:
        """Observations (M, N, 2), a copy with those rejected as outliers set to NaN."""
        out = observations.copy()
        if self.outliers is not None:
            out[self.outliers] = np.nan
        return out

    def undistort(self, observations: np.ndarray) -> np.ndarray:
        """Observations (M, N, 2) in pixels with the estimated radial distortion removed and the
        observations rejected as outliers set to NaN."""
        out = self.without_outliers(observations)
        if self.radial_center is None:
            return out
        return undistort_radial(out, self.radial, self.radial_center, self.radial_scale, self.undistorted)


@dataclass(frozen=True)
class QuasiAffineReconstruction(_Stratum):
    """Cameras and points with the plane at infinity outside the points' convex hull.

    ``quasi_affine_from_projective`` (4, 4) maps the projective points to these;
    ``margin`` is the LP's optimal margin (> 0); ``cameras_in_hull`` says whether the
    camera centres were included in the cheiral inequalities; ``outliers`` (K,) the points left
    out of them because no sign pattern puts them in front of their cameras.
    """

    quasi_affine_from_projective: np.ndarray = field(default_factory=lambda: np.eye(4))
    margin: float = 0.0
    cameras_in_hull: bool = True
    outliers: np.ndarray = field(default_factory=lambda: np.zeros(0, int))


@dataclass(frozen=True)
class AffineReconstruction(_Stratum):
    """Affine cameras and points: the plane at infinity is (0, 0, 0, 1).

    ``plane_at_infinity`` (4,) is the plane in the quasi-affine frame;
    ``affine_from_quasi_affine`` (4, 4); ``homography`` (4, 4) the normalised 3-D
    homography Ĥ_P between the groups in the quasi-affine frame; ``inliers`` (P,) bool
    marks the correspondences it was fitted on.
    """

    affine_from_quasi_affine: np.ndarray = field(default_factory=lambda: np.eye(4))
    plane_at_infinity: np.ndarray = field(default_factory=lambda: np.array([0, 0, 0, 1.0]))
    homography: np.ndarray = field(default_factory=lambda: np.eye(4))
    inliers: np.ndarray = field(default_factory=lambda: np.zeros(0, bool))


@dataclass(frozen=True)
class MetricReconstruction:
    """The metric result, in pixels.

    K (3, 3) with K[2, 2] = 1; cameras (M, 3, 4) = K [R_i | t_i], camera 0 = K [I | 0];
    rotations (M, 3, 3) and translations (M, 3) (``cam_from_world``); points (N, 4)
    homogeneous, finite ones with last entry 1; affine (4, 4) the map Y = A X between the
    groups in this frame (None if not estimated); radial the k1 of the distortion model
    (0 unless estimated); rms (px) the reprojection RMS of the finite points' observations (a
    vanishing point, known to hundreds of px along its lines, is left out); ``scale_gauge``
    says how the similarity ambiguity was fixed; ``outliers`` (M, N) bool the observations the
    metric adjustment left out (far off its first fit), or None.
    ``raw_pixels``: the model (K, k1, poses, points) reprojects into the observed pixels, the
    whole lens distortion being k1 about the principal point; otherwise into the projective
    stratum's undistorted observations (see :meth:`StratifiedReconstruction.metric_observations`).
    """

    K: np.ndarray
    cameras: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    points: np.ndarray
    affine: np.ndarray | None
    radial: float
    rms: float
    scale_gauge: str
    raw_pixels: bool = False
    outliers: np.ndarray | None = None


@dataclass(frozen=True)
class StratifiedReconstruction:
    """What :func:`recon.stratified_reconstruction` returns.

    K (3, 3); cameras (M, 3, 4) metric, camera 0 = K [I | 0]; points (N, 4) homogeneous
    metric points (finite ones with last entry 1); diagnostics a JSON-ready dict (see
    :func:`recon.stratified_reconstruction`); plus each stratum's own result, and the planes'
    homography spans of the WH02 check (:func:`recon.homography.plane_spans`, None without
    planes), which a solve that reuses this one takes as they are; ``projective_stream`` the
    state of the random stream (its bit generator's) where the projective stratum left it, None
    when this solve reused another's strata.
    """

    K: np.ndarray
    cameras: np.ndarray
    points: np.ndarray
    diagnostics: dict
    projective: ProjectiveReconstruction
    quasi_affine: QuasiAffineReconstruction
    affine: AffineReconstruction
    metric: MetricReconstruction
    plane_spans: list | None = None
    projective_stream: dict | None = None

    def stream_after_projective(self) -> np.random.Generator:
        """A random stream at the state this solve's projective stratum left its own in: a solve
        that reuses this one's strata (``reuse=self, warm_start=False``) with it draws in the
        affine stratum what a fresh solve with this one's seed draws, so it gives that solve's
        result (another intrinsics model, say) without computing the strata again."""
        if self.projective_stream is None:
            raise ReconError("bad_argument", "This solve reused another's strata: continue from that one's stream.")
        bits = getattr(np.random, self.projective_stream["bit_generator"])()
        bits.state = self.projective_stream
        return np.random.Generator(bits)

    def metric_observations(self, observations: np.ndarray) -> np.ndarray:
        """Observations (M, N, 2) as the metric model reprojects them (with
        :func:`recon.bundle.distorted_projection` of ``metric``): the outliers the projective
        stratum and the metric adjustment rejected set to NaN, and the projective distortion
        removed unless the metric model holds all of it (``metric.raw_pixels``)."""
        if self.metric.raw_pixels:
            out = self.projective.without_outliers(observations)
        else:
            out = self.projective.undistort(observations)
        if self.metric.outliers is not None:
            out[self.metric.outliers] = np.nan
        return out
