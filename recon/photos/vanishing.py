"""The ``vanishing`` scenario: three vanishing directions (a building's edges) and four tracks.

The user draws two or more line segments along each of three directions in every image
(``lines`` in labels.json), or leaves them out and recon finds them
(:mod:`recon.photos.directions`). Each direction's vanishing point in an image is the weighted
least-squares intersection of its segments (each line weighed by its σ at the point), with a
covariance from the segments' lengths and distances; the metric adjustment weighs it against
the keypoints' noise.

**Homogeneous throughout.** A direction nearly parallel to the image plane (a facade seen
face-on) has its vanishing point far outside the image, or at infinity in it: its lines are
parallel. The point is therefore fitted and its covariance computed as a unit 3-vector
(:func:`direction_of_segments`, :func:`direction_covariance`), never by dividing by its third
coordinate, and made a pixel only where the line at infinity is ``FINITE_SIGMAS`` of its σ away
(:func:`pixel_from_direction`). A far point that passes has a covariance of thousands of px along
its lines and weighs little; one that does not is left out in that image (an image whose lines
of a direction are parallel says nothing about where they meet), and a direction left in fewer
than two images is refused, saying where and why.

The three vanishing points V_1..V_3 are points at infinity seen in the images; with two pairs of
ordinary tracks (p4 ↔ p6, p5 ↔ p7) they make the five correspondences
𝒳 = {V1, V2, V3, p4, p5} ↔ 𝒴 = {V1, V2, V3, p6, p7} (DESIGN.md §1). The 3-D homography of five
pairs fixes V1..V3, so it fixes the plane through them: the plane at infinity, whichever ordinary
tracks are chosen (the engine's rule ``contains_points_at_infinity``).

Lens distortion: a radial model would move a vanishing point far outside the image arbitrarily,
so the lines are undistorted instead (with λ of the tracks alone, about the image centre) and
their vanishing points enter the engine as observations free of distortion
(``stratified_reconstruction(undistorted=...)``); k1 is refined on the tracks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ReconError
from .labels import Labels

#: how far (px, per coordinate) a drawn segment's end points are taken to be off the true edge,
#: unless labels.json says (``line_sigma_px``)
LINE_ENDPOINT_SIGMA_PX = 0.5
#: a vanishing point is given to the engine as a pixel only when the line at infinity is at
#: least this many of its σ away: nearer, its position along its lines is not even known to be
#: on one side of the image or the other, and no Gaussian in pixels describes it
FINITE_SIGMAS = 3.0


def segment_frame(segments: np.ndarray) -> np.ndarray:
    """T (3, 3), a similarity taking pixels to coordinates conditioned for segments (S, 4): their
    end points' centroid to the origin, mean distance √2 (Hartley's normalisation)."""
    pts = np.asarray(segments, float).reshape(-1, 2)
    c = pts.mean(0)
    s = np.sqrt(2) / max(np.mean(np.linalg.norm(pts - c, axis=1)), 1e-12)
    return np.array([[s, 0, -s * c[0]], [0, s, -s * c[1]], [0, 0, 1.0]])


def nominal_frame(centre: np.ndarray) -> np.ndarray:
    """K⁻¹ (3, 3) of a nominal camera for images centred on ``centre`` (2,) px: focal length
    2 |centre| (the image diagonal), principal point ``centre``. A vanishing point in this
    frame is a unit ray; angles between rays mean about what they do in the real camera, and a
    point at infinity in the image is a ray like any other (third coordinate 0)."""
    centre = np.asarray(centre, float)
    f = 2.0 * np.linalg.norm(centre)
    return np.array([[1 / f, 0, -centre[0] / f], [0, 1 / f, -centre[1] / f], [0, 0, 1.0]])


def _segment_lines(segments: np.ndarray, frame: np.ndarray):
    """The segments (S, 4) px in ``frame`` (3, 3): lines (S, 3) scaled to unit normals (L·p is a
    point's signed distance), midpoints (S, 2), unit directions (S, 2) and lengths (S,)."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    a = np.c_[seg[:, :2], np.ones(len(seg))] @ frame.T
    b = np.c_[seg[:, 2:], np.ones(len(seg))] @ frame.T
    a, b = a[:, :2] / a[:, 2:], b[:, :2] / b[:, 2:]
    d = b - a
    length = np.linalg.norm(d, axis=1)
    u = d / np.maximum(length, 1e-300)[:, None]
    n = np.c_[-u[:, 1], u[:, 0]]
    mid = 0.5 * (a + b)
    return np.c_[n, -np.einsum("si,si->s", n, mid)], mid, u, length


def _line_variance(v: np.ndarray, mid: np.ndarray, u: np.ndarray, length: np.ndarray) -> np.ndarray:
    """(S,) variance of L_s·v, in units of the end points' variance per coordinate, for the
    homogeneous point v (3,) (unit or not) and segments given by midpoints (S, 2), unit
    directions (S, 2) and lengths (S,): v₃² (1/2 + 2 D²/ℓ²) with D the distance along the segment
    from its midpoint to v, written without dividing by v₃ so that it holds at infinity too
    (there it is 2 (u·v₁₂)²/ℓ², the variance of the segment's angle)."""
    along = u @ v[:2] - v[2] * np.einsum("si,si->s", u, mid)
    return 0.5 * v[2] ** 2 + 2.0 * along**2 / length**2


def direction_of_segments(segments: np.ndarray, frame: np.ndarray | None = None, weighted: bool = True) -> np.ndarray:
    """The point v (3,), unit, in ``frame`` (3, 3) coordinates (default :func:`segment_frame`)
    where the lines of segments (S, 4) px meet in least squares: the null vector of their stacked
    unit normals, each (``weighted``) divided by its σ at the point (:func:`_line_variance`: a
    short segment far from the point counts less), re-weighted three times from the unweighted
    start. Homogeneous throughout: parallel segments give a point at infinity (v₃ = 0), not a
    division by zero. For many segments of mixed lengths (detected ones) the weighted point is
    the maximum-likelihood one."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    if len(seg) < 2:
        raise ReconError("too_few_lines", "A vanishing point needs two or more line segments.")
    T = segment_frame(seg) if frame is None else np.asarray(frame, float)
    L, mid, u, length = _segment_lines(seg, T)
    # (S, 3): no S × S U; but with two segments the thin SVD has two right vectors, and its
    # last is not the null vector (a building's direction drawn with two lines was then a
    # point on neither: its covariance came out indefinite and the run was refused)
    thin = len(L) >= 3
    v = np.linalg.svd(L, full_matrices=not thin)[2][-1]
    for _ in range(3 if weighted else 0):
        var = np.maximum(_line_variance(v, mid, u, length), 1e-300)
        v = np.linalg.svd(L / np.sqrt(var)[:, None], full_matrices=not thin)[2][-1]
    return v / np.linalg.norm(v)


def direction_covariance(segments: np.ndarray, v: np.ndarray, frame: np.ndarray,
                         endpoint_sigma: float = LINE_ENDPOINT_SIGMA_PX) -> np.ndarray:
    """Covariance (3, 3), rank 2, of the unit point v (3,) in ``frame`` (3, 3) coordinates where
    the lines of segments (S, 4) px meet, their end points off the true edges by independent
    errors of ``endpoint_sigma`` px per coordinate: the inverse of the information Σ L Lᵀ / var
    in the plane tangent to the unit sphere at v (the scale of v is no unknown)."""
    L, mid, u, length = _segment_lines(segments, frame)
    scale = float(np.sqrt(abs(np.linalg.det(frame[:2, :2]))))  # the frame is a similarity
    var = (endpoint_sigma * scale) ** 2 * np.maximum(_line_variance(v, mid, u, length), 1e-300)
    info = np.einsum("si,sj,s->ij", L, L, 1.0 / var)
    P = np.eye(3) - np.outer(v, v)
    return np.linalg.pinv(P @ info @ P, rcond=1e-12, hermitian=True)


def pixel_from_direction(v: np.ndarray, covariance: np.ndarray, frame: np.ndarray,
                         finite_sigmas: float = FINITE_SIGMAS) -> tuple[np.ndarray, np.ndarray]:
    """The pixel (2,) of the unit point v (3,) of ``frame`` (3, 3) coordinates and its covariance
    (2, 2) px² (first order, from ``covariance`` (3, 3)); NaN for both when the line at infinity
    lies within ``finite_sigmas`` σ of v: such a point is not known to be on one side of the
    image or the other, and dividing by its third coordinate would give a pixel position (and
    a Gaussian about it) the segments do not support. A far point that passes has a covariance
    of tens to thousands of px along its lines: it weighs little, as it should."""
    v = np.asarray(v, float) / np.linalg.norm(v)
    n = np.array([0.0, 0.0, 1.0]) - v[2] * v  # towards the line at infinity, in the tangent plane
    sigma_n = np.sqrt(max(n @ covariance @ n, 0.0)) / max(np.linalg.norm(n), 1e-300)
    if not abs(np.arcsin(np.clip(v[2], -1, 1))) > finite_sigmas * sigma_n:
        return np.full(2, np.nan), np.full((2, 2), np.nan)
    x = np.linalg.solve(frame, v)
    p = x[:2] / x[2]
    J = (np.c_[np.eye(2), -p] / x[2]) @ np.linalg.inv(frame)
    return p, J @ covariance @ J.T


def vanishing_point(segments: np.ndarray, weighted: bool = False) -> np.ndarray:
    """Least-squares intersection (3,) homogeneous pixels, unit norm, of line segments (S, 4) as
    (x1, y1, x2, y2) pixels (:func:`direction_of_segments` in the segments' conditioned frame)."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    if len(seg) < 2:
        raise ReconError("too_few_lines", "A vanishing point needs two or more line segments.")
    T = segment_frame(seg)
    v = np.linalg.solve(T, direction_of_segments(seg, T, weighted))
    return v / np.linalg.norm(v)


def vanishing_point_covariance(segments: np.ndarray, point: np.ndarray,
                               endpoint_sigma: float = LINE_ENDPOINT_SIGMA_PX) -> np.ndarray:
    """Covariance (2, 2), pixels², of the vanishing point ``point`` (2,) of segments (S, 4) whose
    end points are off the true edge by independent errors of ``endpoint_sigma`` px per coordinate.

    A segment of length ℓ then has a line whose offset normal to itself, at a distance D along
    it from the segment's midpoint, has variance σ² (1/2 + 2 D² / ℓ²): the midpoint's error
    plus the angle's, D times larger. The point is where the lines meet in least squares; its
    information is Σ n nᵀ / var, n the unit normals, each var taken at the point. Far outside
    the image this is tens to thousands of px along the lines' direction and a few across
    (:func:`direction_covariance` is the same without dividing by the third coordinate).
    """
    seg = np.asarray(segments, float).reshape(-1, 4)
    a, b = seg[:, :2], seg[:, 2:]
    d = b - a
    length = np.linalg.norm(d, axis=1)
    u = d / length[:, None]
    n = np.c_[-u[:, 1], u[:, 0]]
    D = np.einsum("si,si->s", np.asarray(point, float) - 0.5 * (a + b), u)
    var = endpoint_sigma**2 * (0.5 + 2.0 * D**2 / length**2)
    info = np.einsum("si,sj,s->ij", n, n, 1.0 / var)
    return np.linalg.inv(info)


@dataclass(frozen=True)
class VanishingObservations:
    """The three directions' vanishing points in M images: ``points`` (M, 3, 2) px and their
    ``covariance`` (M, 3, 2, 2) px², NaN where an image gives none; ``segments`` (M, 3) the
    number of segments each had; ``at_infinity`` (M, 3) bool where segments were given but
    meet at infinity within their precision (left out: :func:`pixel_from_direction`)."""

    points: np.ndarray
    covariance: np.ndarray
    segments: np.ndarray
    at_infinity: np.ndarray


def observations_from_lines(labels: Labels, names: list[str], undistort=None) -> VanishingObservations:
    """The vanishing points of the lines in ``labels`` (drawn, or found by recon) for the images
    ``names`` (M,): per image and direction with two or more segments, the weighted point
    (:func:`direction_of_segments`, homogeneous) with its covariance at end-point noise
    ``labels.line_sigma_px``, in pixels where it is finite within its precision. ``undistort``
    (pixels (..., 2) -> (..., 2)), when given, takes the segments' end points out of the lens's
    distortion first: a straight edge is straight between its undistorted end points.

    Raises ``too_few_lines`` when a direction is left with a vanishing point in fewer than two
    images, saying in which images it is missing or at infinity and what to draw."""
    M = len(names)
    out = VanishingObservations(np.full((M, 3, 2), np.nan), np.full((M, 3, 2, 2), np.nan),
                                np.zeros((M, 3), int), np.zeros((M, 3), bool))
    view = {n: m for m, n in enumerate(names)}
    for name, dirs in labels.lines.items():
        for k, seg in enumerate(dirs):
            seg = np.asarray(seg, float).reshape(-1, 4)
            out.segments[view[name], k] = len(seg)
            if len(seg) < 2:
                continue
            if undistort is not None:
                seg = undistort(seg.reshape(-1, 2)).reshape(-1, 4)
            T = segment_frame(seg)
            v = direction_of_segments(seg, T)
            p, C = pixel_from_direction(v, direction_covariance(seg, v, T, labels.line_sigma_px), T)
            out.points[view[name], k], out.covariance[view[name], k] = p, C
            out.at_infinity[view[name], k] = not np.isfinite(p[0])
    seen = np.isfinite(out.points[..., 0]).sum(axis=0)
    if (seen < 2).any():
        k = int(np.argmin(seen))
        raise ReconError("too_few_lines", _missing_direction_message(k, names, out))
    return out


def _missing_direction_message(k: int, names: list[str], obs: VanishingObservations) -> str:
    """What a refusal of direction k (0-based) for want of vanishing points says: where it has
    one, where its lines are too few or meet at infinity, and what to draw."""
    have = [n for m, n in enumerate(names) if np.isfinite(obs.points[m, k, 0])]
    parallel = [f"{n} ({obs.segments[m, k]} segments, parallel within their precision)"
                for m, n in enumerate(names) if obs.at_infinity[m, k]]
    few = [f"{n} ({obs.segments[m, k]})" for m, n in enumerate(names)
           if not obs.at_infinity[m, k] and not np.isfinite(obs.points[m, k, 0])]
    where = "; ".join(x for x in (", ".join(parallel), ("too few segments in " + ", ".join(few)) if few else "") if x)
    listed = f" ({', '.join(have)})" if have else ""
    return (f"Direction {k + 1} has a vanishing point in {len(have)} image(s){listed}, "
            f"two are needed: {where or 'no segments'}. Draw two or more segments along direction {k + 1} in "
            f"{'another' if have else 'two or more'} of those images, on edges that converge there (seen in "
            "perspective, not face-on), or leave out the views that cannot show it.")


def vanishing_observations(labels: Labels, names: list[str], undistort=None) -> tuple[np.ndarray, np.ndarray]:
    """(M, 3, 2) pixels of the three vanishing points in each image and their covariances
    (M, 3, 2, 2), NaN where an image gives none (:func:`observations_from_lines`)."""
    obs = observations_from_lines(labels, names, undistort)
    return obs.points, obs.covariance


def ordinary_tracks(observations: np.ndarray, k: int = 4, image_size: tuple | None = None,
                    inner: float = 0.8) -> np.ndarray:
    """``k`` tracks (indices) for the ordinary points: among those seen in the most views, far
    apart in the first image that sees them all (farthest-point sampling, deterministic). With
    ``image_size`` (width, height), tracks seen outside the central ``inner`` of the image (by
    width and height) are left out while enough remain: farthest-point sampling otherwise goes
    for the corners, where the lens bends most and a track is likeliest to be an outlier."""
    seen = np.isfinite(observations[..., 0])
    if image_size is not None:
        w, h = image_size
        lo, hi = (1 - inner) / 2 * np.array([w, h]), (1 + inner) / 2 * np.array([w, h])
        with np.errstate(invalid="ignore"):
            out = (seen & ((observations < lo) | (observations > hi)).any(axis=-1)).any(axis=0)
        central = seen & ~out[None]
        if (central.sum(axis=0) == central.sum(axis=0).max()).sum() >= 4 * k:
            seen = central
    count = seen.sum(axis=0)
    best = np.flatnonzero(count == count.max())
    if len(best) < k:
        best = np.argsort(-count)[: max(k, 4 * k)]
    m = int(np.argmax(seen[:, best].all(axis=1))) if seen[:, best].all(axis=1).any() else 0
    cand = best[seen[m, best]]
    if len(cand) < k:
        raise ReconError("too_few_tracks", f"Only {len(cand)} tracks are seen in enough views; recon needs {k}.")
    x = observations[m, cand]
    chosen = [int(np.argmax(np.linalg.norm(x - x.mean(0), axis=1)))]
    while len(chosen) < k:
        d = np.min(np.linalg.norm(x[:, None] - x[chosen][None], axis=-1), axis=1)
        chosen.append(int(np.argmax(d)))
    return cand[chosen]
