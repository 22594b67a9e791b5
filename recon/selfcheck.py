"""The self-check: is a metric result something a real camera and a real scene can be?

A wrong K looks like a right one to a user. Before recon writes a result it checks it against
what cameras are (square-ish pixels, no skew, the optical axis through the sensor, a focal
length a lens can have) and against its own evidence (enough agreeing pairs, a metric model
that fits the images about as well as the projective one, a K that the images pin down, points
in front of the cameras). :func:`self_check` returns every check with its value and limit,
passed or not; the photo pipeline refuses a result that fails one (``implausible_calibration``)
unless the user accepts it explicitly.

Why each limit is what it is (:class:`Limits`):

- ``aspect`` fv/fu in [0.75, 1.33]: digital sensors have square pixels (1.00); anamorphic
  video formats stretch by at most 4:3. A general K from views turning about one axis only
  drifts to 1.01-1.03 (Sceaux); 0.17 means the upgrade went wrong.
- ``skew`` |s| / fu <= 0.05: sensors have no skew; estimated skews of correct results are a
  few 1e-3 of fu (0.1 px at f = 1000 in the paper's simulation).
- ``skew_sigmas`` |s| <= 8 σ of s (σ floored at 1e-3 of the focal length), when the model
  estimates a skew: a sensor has none, so an estimated skew is noise, within a few σ of 0
  (at most 4.4 σ over the 27 correct general-K results of the robustness benchmark). A skew
  13.5 σ off came with fu 11 σ off (a focal length 1.5 % wrong, reported as 0.14 % certain):
  a systematic error the covariance does not describe, so the σ that recon would report are
  not true. The floor keeps a very precise K from failing on a fraction of a pixel.
- ``principal_point`` inside the image: the optical axis passes through the sensor; shift
  lenses move it by a fraction of the image, never outside.
- ``focal_widths`` f / width in [0.2, 20]: 0.2 widths is a 136° horizontal field of view,
  beyond which a lens is a fisheye that a pinhole with one k1 cannot model; 20 widths is 2.9°,
  where the views are nearly affine and the projective upgrade is ill-conditioned.
- ``pair_inliers`` >= max(12, 30 % of the pairs): the 3-D map has 12 parameters, so fewer
  agreeing pairs do not over-determine it; and when 70 % of the pairs disagree with the model,
  the model is more likely a coincidence than the two objects' map.
- ``rms_ratio`` metric RMS <= 3 × projective RMS + 0.5 px: the metric model (one K, rigid
  cameras) has fewer parameters than the projective one and fits the same observations, so a
  right one reprojects nearly as well (within the keypoints' noise); a wrong plane at infinity
  or K cannot.
- ``k_sigma`` the largest 1 σ of fu, fv, u0, v0 below 5 % of the focal length, and finite: a K
  the images leave that uncertain is not a calibration.
- ``in_front`` >= 95 % of the points in front of every camera that sees them: a metric
  reconstruction of a real scene has every point in front of its cameras; a few outlier tracks
  may not be.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .types import StratifiedReconstruction


@dataclass(frozen=True, kw_only=True)
class Limits:
    """The self-check's limits (see the module docstring for why each is what it is)."""

    aspect: tuple[float, float] = (0.75, 1.33)
    skew: float = 0.05
    skew_sigmas: float = 8.0
    skew_sigma_floor: float = 1e-3
    focal_widths: tuple[float, float] = (0.2, 20.0)
    min_pairs: int = 12
    min_pair_share: float = 0.3
    rms_factor: float = 3.0
    rms_slack_px: float = 0.5
    k_sigma: float = 0.05
    in_front: float = 0.95


@dataclass(frozen=True)
class Check:
    """One check: its ``value``, its ``limit`` (a bound, or (low, high)) and whether it passed;
    ``what`` says in words what failed."""

    name: str
    value: float | list
    limit: float | list
    ok: bool
    what: str


@dataclass(frozen=True)
class SelfCheck:
    """Every check of :func:`self_check`, in a fixed order."""

    checks: tuple[Check, ...] = field(default_factory=tuple)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)

    @property
    def failed(self) -> list[Check]:
        return [c for c in self.checks if not c.ok]

    def as_json(self) -> dict:
        """{name: {"value", "limit", "ok"}} for report.json (JSON-ready; NaN as None)."""
        def clean(v):
            if isinstance(v, (list, tuple)):
                return [clean(x) for x in v]
            return None if v is None or not math.isfinite(v) else float(v)

        return {c.name: {"value": clean(c.value), "limit": clean(c.limit), "ok": bool(c.ok)} for c in self.checks}

    def summary(self) -> str:
        """The failed checks in one sentence ("" when all passed)."""
        return "; ".join(c.what for c in self.failed)


def self_check(
    result: StratifiedReconstruction,
    observations: np.ndarray,
    image_size: tuple[int, int],
    *,
    min_inliers: int | None = None,
    limits: Limits = Limits(),
) -> SelfCheck:
    """Check a metric result against what a real camera and scene can be.

    Parameters
    ----------
    result : StratifiedReconstruction
        From :func:`recon.stratified_reconstruction` (refined: the K covariance comes from the
        metric adjustment; without it ``k_sigma`` fails).
    observations : (M, N, 2) float
        The observations the result was computed from (pixels, NaN where unseen).
    image_size : (width, height)
        Pixels.
    min_inliers : int, optional
        Agreeing pairs required; default max(``limits.min_pairs``, ``limits.min_pair_share`` ×
        the number of pairs). A scene whose pairs are constructed rather than matched (the
        vanishing scenario's five) passes the number of pairs: all of them must agree.

    Returns
    -------
    SelfCheck
        The checks ``aspect``, ``skew``, ``skew_sigmas``, ``principal_point``, ``focal_widths``,
        ``pair_inliers``, ``rms_ratio``, ``k_sigma``, ``in_front``.
    """
    w, h = image_size
    K = np.asarray(result.K, float)
    fu, fv, s, u0, v0 = K[0, 0], K[1, 1], K[0, 1], K[0, 2], K[1, 2]
    f = math.sqrt(abs(fu * fv))
    checks = [
        _range("aspect", fv / fu, limits.aspect, "fv/fu"),
        _at_most("skew", abs(s) / abs(fu), limits.skew, "|skew|/fu"),
        _skew_sigmas(result, s, f, limits),
        _inside_image(u0, v0, w, h),
        _range("focal_widths", f / w, limits.focal_widths, "focal length / image width"),
        _pair_inliers(result, min_inliers, limits),
        _rms_ratio(result, limits),
        _k_sigma(result, f, limits),
        _in_front(result, observations, limits),
    ]
    return SelfCheck(tuple(checks))


def _range(name: str, value: float, bounds: tuple[float, float], label: str) -> Check:
    lo, hi = bounds
    ok = bool(lo <= value <= hi)
    return Check(name, float(value), [lo, hi], ok, f"{label} = {value:.3g}, outside [{lo:g}, {hi:g}]")


def _at_most(name: str, value: float, limit: float, label: str) -> Check:
    ok = bool(value <= limit)
    return Check(name, float(value), limit, ok, f"{label} = {value:.3g}, above {limit:g}")


def _skew_sigmas(result: StratifiedReconstruction, skew: float, focal: float, limits: Limits) -> Check:
    """|skew| in σ of the skew (floored); passes when the model fixes the skew (σ 0) or has no
    covariance (``k_sigma`` fails then). The σ is the model's (``intrinsics_std_model``, the
    one the limit was set on), not the larger robust one that K reports: the check looks for
    a skew the model's own error assumptions cannot explain."""
    metric = result.diagnostics.get("metric", {})
    std = metric.get("intrinsics_std_model") or {}
    sd = float(std.get("skew", 0.0) or 0.0)
    if not sd > 0.0:
        return Check("skew_sigmas", 0.0, limits.skew_sigmas, True, "")
    z = abs(skew) / max(sd, limits.skew_sigma_floor * focal)
    return Check("skew_sigmas", float(z), limits.skew_sigmas, bool(z <= limits.skew_sigmas),
                 f"the skew is {z:.3g} σ from 0, which no sensor has: K is off by more than its σ say")


def _inside_image(u0: float, v0: float, w: int, h: int) -> Check:
    ok = bool(0 <= u0 <= w - 1 and 0 <= v0 <= h - 1)
    return Check("principal_point", [float(u0), float(v0)], [[0.0, w - 1.0], [0.0, h - 1.0]], ok,
                 f"the principal point ({u0:.0f}, {v0:.0f}) lies outside the {w}×{h} image")


def _pair_inliers(result: StratifiedReconstruction, min_inliers: int | None, limits: Limits) -> Check:
    pairs = int(len(result.affine.inliers))
    inliers = int(np.sum(result.affine.inliers))
    need = min_inliers if min_inliers is not None else max(limits.min_pairs, math.ceil(limits.min_pair_share * pairs))
    return Check("pair_inliers", inliers, need, inliers >= need,
                 f"only {inliers} of {pairs} pairs agree with the 3-D map (at least {need} needed)")


def _rms_ratio(result: StratifiedReconstruction, limits: Limits) -> Check:
    metric, projective = float(result.metric.rms), float(result.projective.rms)
    limit = limits.rms_factor * projective + limits.rms_slack_px
    ok = bool(metric <= limit)
    return Check("rms_ratio", metric, limit, ok,
                 f"the metric model reprojects with {metric:.3g} px RMS where the projective one has {projective:.3g} px")


def _k_sigma(result: StratifiedReconstruction, focal: float, limits: Limits) -> Check:
    std = result.diagnostics.get("metric", {}).get("intrinsics_std")
    if std is None:
        worst = float("nan")
    else:
        worst = max(float(std[k]) for k in ("fu", "fv", "u0", "v0")) / focal
    ok = bool(math.isfinite(worst) and worst <= limits.k_sigma)
    what = ("K has no covariance (the metric adjustment did not run)" if std is None else
            f"K is uncertain by {100 * worst:.3g} % of the focal length (1 σ)")
    return Check("k_sigma", worst, limits.k_sigma, ok, what)


def _in_front(result: StratifiedReconstruction, observations: np.ndarray, limits: Limits) -> Check:
    m = result.metric
    seen = np.isfinite(result.metric_observations(np.asarray(observations, float))[..., 0])  # (M, N)
    finite = np.abs(m.points[:, 3]) > 1e-12
    X = m.points[finite, :3] / m.points[finite, 3:]
    depth = np.einsum("mij,nj->mni", m.rotations, X)[..., 2] + m.translations[:, None, 2]  # (M, N')
    seen = seen[:, finite]
    counted = seen.sum(axis=0) >= 1
    good = np.all((depth > 0) | ~seen, axis=0)[counted]
    share = float(good.mean()) if good.size else float("nan")
    ok = bool(math.isfinite(share) and share >= limits.in_front)
    return Check("in_front", share, limits.in_front, ok,
                 f"only {100 * share:.3g} % of the points are in front of every camera that sees them")
