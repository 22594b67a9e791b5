"""Three directions of a building in every view, from the segments recon finds.

``vanishing`` without drawn lines: :func:`detect_vanishing_lines` finds the segments in each
image's outline (:mod:`recon.photos.segments`), each image's candidate vanishing points and
their chains across the images (:mod:`recon.photos.lines`). With the tracks' projective
reconstruction (cameras P_i, points X_j) it then works with scene directions, not image points:

1. **A chain is a point at infinity.** Its rays are triangulated (weighted by their covariances)
   into one projective point D, which every camera sees, whether or not the image had a
   candidate for it: P_i D predicts the vanishing point with a covariance.
2. **Grown in every view.** In each image, the segments whose lines pass through the prediction
   (within their own noise plus the prediction's uncertainty) are gathered, the image's own point
   is fitted to them alone, and the segments within tolerance of that (and still of the
   prediction) kept. D is triangulated again from these points and the gathering repeated. A
   direction that was too weak to be a candidate in an image (a facade seen face-on, whose depth
   edges are a few steps and jambs) is found there all the same, and a wrong candidate is left out.
3. **Three that can be the plane at infinity.** Among the grown directions (the same one found
   twice merged), the three with the most segment length that are distinct in every image and
   whose plane leaves the reconstructed points on one side (after their signs are fixed so that
   every depth is positive, as the quasi-affine stratum does, H&Z §21.7). The plane at infinity
   does; a plane through a point of the object does not: lines radiating from a point of the
   texture (the joints of an arch) meet consistently across views too, but at a finite point.
4. **Each image's points and what is missing.** Segments claimed by two directions go to the
   nearer; each image's point of each direction is fitted to its segments (homogeneous,
   :mod:`recon.photos.vanishing`); an image with fewer than three for a direction has none
   for it. A direction left in fewer than two images is refused, naming it, the images and the
   number of segments that supported it there.

The end-point noise of the segments (``sigma_px``) is estimated from their scatter about the
fitted points, pooled over all images and directions, and scaled up by the points' epipolar
residuals. Without a projective reconstruction (the library called without cameras) the chains
are used as they are, with each pair's own F, and candidates inside the outline are dropped.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import combinations

import numpy as np

from ..errors import ReconError
from ..linalg import orthogonal_complement
from .lines import (Candidate, angle_deg, associate, candidate, epipolar_chi2, fundamental_matrices, image_candidates,
                    point_of, rays_fundamental, residuals, robust_core)
from .segments import detect_segments, inside, lengths
from .vanishing import direction_of_segments, nominal_frame, pixel_from_direction

#: chains the beam search looks for before three are chosen among them
CHAINS = 6
#: the fewest segments of a direction that give an image a vanishing point for it (two always
#: meet somewhere; three that do it within tolerance are evidence)
MIN_SEGMENTS = 3
#: isotropic slack (degrees) on a direction's predicted ray: what its covariance leaves out (the
#: projective cameras' own error, the bias of detected segments)
PREDICTION_SLACK_DEG = 0.1
#: chi-square (2 dof, 99.9 %) under which a candidate agrees with a direction's predicted ray
AGREE_CHI2 = 13.8
#: directions closer than this (degrees, nominal camera) in one image are one direction twice
DISTINCT_DEG = 10.0
#: two grown directions sharing this fraction of the weaker one's segment length are one
SHARED = 0.5
#: the largest fraction of the reconstructed points that may lie on the other side of the
#: plane at infinity (outlier tracks); a plane through the object splits far more
OFF_SIDE = 0.02


@dataclass(frozen=True)
class DetectedLines:
    """lines {image index: [segments (S_k, 4) x1 y1 x2 y2 px, k = 1..3]} as found in the images;
    sigma_px the end-point noise (px per coordinate) the points' covariances take:
    sigma_scatter_px, from the segments' scatter about their points, times covariance_scale, from
    the points' epipolar residuals; points (M, 3, 2) the vanishing points found (undistorted
    pixels, NaN where an image has none for a direction or it is at infinity); support (M, 3)
    the segments of each direction near its predicted point in each image (those an image
    without a point had: the refusal's count); directions [{...}] per direction what
    report.json says of it."""

    lines: dict
    sigma_px: float
    points: np.ndarray
    sigma_scatter_px: float
    covariance_scale: float
    support: np.ndarray
    directions: list


@dataclass(frozen=True)
class Direction:
    """A scene direction in M views: ``point`` (4,) unit, projective (None without cameras);
    ``members`` [(I_m,) segment indices per view]; ``support`` (M,) segments near its
    prediction in each view; ``score`` the members' total length (px)."""

    point: np.ndarray | None
    members: list
    support: np.ndarray
    score: float


def _tangent(r: np.ndarray) -> np.ndarray:
    """(3, 2) orthonormal basis of the plane tangent to the unit sphere at r (3,)."""
    return orthogonal_complement(r[None] / np.linalg.norm(r))[0]


def triangulate_direction(ray_cameras: np.ndarray, cands: dict, slack_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """The projective point D (4,), unit, whose images best match the candidates {view: Candidate}
    through ``ray_cameras`` (M, 3, 4) (cameras mapping to rays of the nominal frame): each view's
    two angular residuals whitened by its covariance (plus ``slack_rad`` isotropic), three
    reweighted rounds of the linear system. Returns D and its information matrix (4, 4)."""
    D = None
    for _ in range(3):
        rows = []
        for m, c in cands.items():
            Q = ray_cameras[m]
            scale = np.linalg.norm(Q @ D) if D is not None else np.linalg.norm(Q)
            E = _tangent(c.ray)
            Ct = E.T @ c.covariance @ E + slack_rad**2 * np.eye(2)
            W = np.linalg.cholesky(np.linalg.inv(Ct)).T  # W Ct Wᵀ = I
            rows.append(W @ E.T @ Q / scale)
        A = np.vstack(rows)
        D = np.linalg.svd(A)[2][-1]
    return D, A.T @ A


def predicted_ray(ray_camera: np.ndarray, D: np.ndarray, info: np.ndarray, slack_rad: float):
    """The ray q (3,), unit, of the point D (4,) in the camera ``ray_camera`` (3, 4) and its
    covariance (3, 3) from D's information (4, 4), plus ``slack_rad`` isotropic."""
    x = ray_camera @ D
    q = x / np.linalg.norm(x)
    P = np.eye(4) - np.outer(D, D)
    cov_D = np.linalg.pinv(P @ info @ P, rcond=1e-12, hermitian=True)
    Pq = np.eye(3) - np.outer(q, q)
    J = Pq @ ray_camera / np.linalg.norm(x)
    return q, J @ cov_D @ J.T + slack_rad**2 * Pq


def _signed_residuals(seg: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(S,) signed distance (px) of each segment's first end point from the line through its
    midpoint and v (3,) homogeneous pixels (the second is as far on the other side)."""
    mid = np.c_[0.5 * (seg[:, :2] + seg[:, 2:]), np.ones(len(seg))]
    lines = np.cross(mid, v)
    return np.einsum("sk,sk->s", lines, np.c_[seg[:, :2], np.ones(len(seg))]) / np.maximum(
        np.linalg.norm(lines[:, :2], axis=1), 1e-12)


def _gate(seg: np.ndarray, q: np.ndarray, cov: np.ndarray, frame: np.ndarray, tol_px: float) -> np.ndarray:
    """(S,) bool: segments (S, 4) px whose lines pass through the predicted ray q (3,) of
    ``frame`` (3, 3) within tol_px plus 3 σ of what the prediction's covariance (3, 3) moves
    their residual by (first order, along the two tangent directions)."""
    Finv = np.linalg.inv(frame)
    r0 = _signed_residuals(seg, Finv @ q)
    E = _tangent(q)
    eps = 1e-7
    g = np.stack([(_signed_residuals(seg, Finv @ (q + eps * E[:, k])) - r0) / eps for k in range(2)], axis=1)
    var = np.einsum("si,ij,sj->s", g, E.T @ cov @ E, g)
    return np.abs(r0) <= np.sqrt(tol_px**2 + 9.0 * var)


def _grow_in_view(seg: np.ndarray, q: np.ndarray, cov: np.ndarray, frame: np.ndarray, tol_px: float):
    """One view's members (indices) of the direction predicted at ray q (3,) with covariance
    (3, 3): the segments (S, 4) near the prediction (:func:`_gate`), the view's own point fitted
    to them, then those within tol_px of it (and near the prediction) twice, then its robust
    core. Returns (members, number near the prediction)."""
    near = _gate(seg, q, cov, frame, tol_px)
    members = np.flatnonzero(near)
    if len(members) < 2:
        return np.zeros(0, int), int(near.sum())
    for _ in range(2):
        v = point_of(seg[members])
        m = np.flatnonzero(near & (residuals(seg, v[None])[0] < tol_px))
        if len(m) < 2:
            return np.zeros(0, int), int(near.sum())
        members = m
    core = robust_core(seg, members, point_of(seg[members]), tol_px)
    return (core if len(core) >= MIN_SEGMENTS else np.zeros(0, int)), int(near.sum())


def _ray_chi2(c: Candidate, q: np.ndarray, cov: np.ndarray) -> float:
    """chi² (2 dof) of candidate c's ray against the predicted ray q (3,) with covariance
    (3, 3), both in the tangent plane at q (sign of the rays ignored)."""
    E = _tangent(q)
    r = c.ray * np.sign(c.ray @ q)
    e = E.T @ r
    return float(e @ np.linalg.solve(E.T @ (cov + c.covariance) @ E, e))


def consistent_subset(seeds: dict, ray_cameras: np.ndarray, slack_rad: float) -> dict:
    """The largest-scoring subset of candidates {view: Candidate} that one point at infinity
    explains: the point of each two of their views, and the other views whose candidates it
    predicts within chi² ``AGREE_CHI2``. Pairwise epipolar tests cannot tell: with a camera
    walking along a facade every horizontal direction's vanishing point lies on the epipolar
    lines (the horizon), and a chain can join different directions."""
    if len(seeds) < 3:
        return dict(seeds)
    best, best_score = dict(seeds), -1.0
    for i, j in combinations(sorted(seeds), 2):
        D, info = triangulate_direction(ray_cameras, {i: seeds[i], j: seeds[j]}, slack_rad)
        agree = {m: c for m, c in seeds.items()
                 if m in (i, j) or _ray_chi2(c, *predicted_ray(ray_cameras[m], D, info, slack_rad)) < AGREE_CHI2}
        score = sum(c.score for c in agree.values())
        if score > best_score:
            best, best_score = agree, score
    return best


def grow(chain: dict, cands: list, segments: list, ray_cameras: np.ndarray, frame: np.ndarray, tol_px: float,
         sigma_px: float) -> Direction:
    """The chain {view: candidate index} as a scene direction seen by every view: the point of
    its consistent candidates (:func:`consistent_subset`), then in every view the segments
    through its prediction (:func:`_grow_in_view`), and the point of the views that agree
    again, twice. Views that do not agree keep no segments."""
    slack = np.radians(PREDICTION_SLACK_DEG)
    seeds = consistent_subset({m: cands[m][c] for m, c in chain.items()}, ray_cameras, slack)
    M = len(segments)
    for _ in range(2):
        D, info = triangulate_direction(ray_cameras, seeds, slack)
        members, support = [], np.zeros(M, int)
        for m in range(M):
            q, cov = predicted_ray(ray_cameras[m], D, info, slack)
            mem, support[m] = _grow_in_view(segments[m], q, cov, frame, tol_px)
            members.append(mem)
        grown = {m: candidate(segments[m], mem, frame, sigma_px) for m, mem in enumerate(members) if len(mem)}
        if len(grown) < 2:
            break
        seeds = consistent_subset(grown, ray_cameras, slack)
    members = [mem if m in seeds else np.zeros(0, int) for m, mem in enumerate(members)]
    D, _ = triangulate_direction(ray_cameras, seeds, slack)
    score = float(sum(lengths(segments[m][mem]).sum() for m, mem in enumerate(members)))
    return Direction(D, members, support, score)


def _same(a: Direction, b: Direction, segments: list) -> bool:
    """Directions a and b share ``SHARED`` of the weaker one's segment length."""
    shared = sum(lengths(segments[m][np.intersect1d(a.members[m], b.members[m])]).sum() for m in range(len(segments)))
    return shared >= SHARED * min(a.score, b.score)


def _rays(d: Direction, segments: list, frame: np.ndarray) -> dict:
    """{view: ray (3,)} of the direction's members in the views it has three or more."""
    return {m: direction_of_segments(segments[m][mem], frame) for m, mem in enumerate(d.members)
            if len(mem) >= MIN_SEGMENTS}


def _distinct(a: dict, b: dict) -> bool:
    """Rays {view: (3,)} of two directions are ``DISTINCT_DEG`` apart in every view both have."""
    return all(angle_deg(a[m], b[m]) >= DISTINCT_DEG for m in set(a) & set(b))


def off_side_fraction(points_at_infinity: np.ndarray, cameras: np.ndarray, points: np.ndarray,
                      seen: np.ndarray) -> float:
    """The fraction of the reconstructed points (N, 4) (seen (M, N) bool by cameras (M, 3, 4))
    on the minority side of the plane through three points at infinity (3, 4), after the points'
    and cameras' signs are fixed so that every depth is positive (H&Z §21.7): about 0 for the
    plane at infinity, a large share for a plane through the object."""
    from ..quasi_affine import fix_signs, projective_depths

    keep = seen.sum(axis=0) >= 2
    X, vis = points[keep], seen[:, keep]
    depths = projective_depths(cameras, X)
    cam_s, pt_s, _ = fix_signs(depths, vis)
    ok = ~np.any((cam_s[:, None] * pt_s[None, :] * depths <= 0) & vis, axis=0)  # sign-consistent points
    plane = np.linalg.svd(points_at_infinity)[2][-1]
    side = np.sign((X[ok] * pt_s[ok, None]) @ plane)
    if not len(side):
        return 1.0
    return float(min(np.mean(side > 0), np.mean(side < 0)))


def choose_three(directions: list, segments: list, frame: np.ndarray, cameras=None, points=None, seen=None) -> list:
    """Indices of the three directions (strongest first) with the most total score that are
    distinct in every image (:func:`_distinct`) and, with the projective ``cameras``
    (M, 3, 4), ``points`` (N, 4) and ``seen`` (M, N), span a plane that leaves the points on one
    side (:func:`off_side_fraction` <= ``OFF_SIDE``). Empty when no three qualify."""
    rays = [_rays(d, segments, frame) for d in directions]
    best, best_score = [], -1.0
    for trio in combinations(range(len(directions)), 3):
        pairs = combinations(trio, 2)
        if any(len(rays[i]) < 2 for i in trio) or not all(_distinct(rays[i], rays[j]) for i, j in pairs):
            continue
        score = sum(directions[i].score for i in trio)
        if score <= best_score:
            continue
        if cameras is not None and directions[trio[0]].point is not None:
            Ds = np.array([directions[i].point for i in trio])
            if off_side_fraction(Ds, cameras, points, seen) > OFF_SIDE:
                continue
        best, best_score = sorted(trio, key=lambda i: -directions[i].score), score
    return best


def _exclusive(chosen: list, segments: list, frame: np.ndarray) -> list:
    """The chosen directions' members [[(I,) per view] per direction] with every segment kept by
    one direction only, the one whose point (fitted to all its members) its line passes nearest,
    and a view's direction left with fewer than ``MIN_SEGMENTS`` emptied."""
    out = [list(d.members) for d in chosen]
    for m in range(len(segments)):
        seg = segments[m]
        have = [k for k in range(len(chosen)) if len(out[k][m]) >= MIN_SEGMENTS]
        if len(have) < 2:
            continue
        r = np.full((len(chosen), len(seg)), np.inf)
        for k in have:
            r[k, out[k][m]] = residuals(seg[out[k][m]], point_of(seg[out[k][m]])[None])[0]
        owner = np.argmin(r, axis=0)
        for k in have:
            mem = out[k][m][owner[out[k][m]] == k]
            out[k][m] = mem if len(mem) >= MIN_SEGMENTS else np.zeros(0, int)
    return out


def _scatter_sigma(members: list, segments: list) -> float:
    """End-point noise (px) from the members' residuals about each view's fitted point (one dof
    per segment, two per point; the larger of two end points' distances is about twice one's
    share), at least 0.05 px."""
    r2, dof = 0.0, 0
    for per_view in members:
        for m, mem in enumerate(per_view):
            if len(mem) < MIN_SEGMENTS:
                continue
            r = residuals(segments[m][mem], point_of(segments[m][mem])[None])[0]
            r2 += float(np.sum(r**2)) / 2
            dof += len(mem) - 2
    return float(max(np.sqrt(r2 / max(dof, 1)), 0.05))


def _epipolar_scale(cands: list, F_rays: dict) -> float:
    """√(mean chi²) (at least 1) of the epipolar constraints between the views' points of each
    direction (cands [{view: Candidate}] per direction, covariances at the scatter's noise),
    over the pairs with an F: segments of one direction share errors (an edge's texture, a
    lean) that their scatter does not show."""
    chi2 = [epipolar_chi2(F_rays[(i, j)], c[i], c[j], 0.0)
            for c in cands for i, j in combinations(sorted(c), 2) if (i, j) in F_rays]
    return float(max(np.sqrt(np.mean(chi2)), 1.0)) if chi2 else 1.0


def describe(ray: np.ndarray) -> str:
    """Words for the edges of a direction whose vanishing point is the nominal ray (3,)."""
    r = np.abs(ray) / np.linalg.norm(ray)
    if r[1] >= 0.9:
        return "near-vertical edges"
    if r[2] >= 0.9:
        return "edges going into depth (the vanishing point near the image centre)"
    return "near-horizontal edges" if abs(ray[1]) < abs(ray[0]) else "slanted edges"


def _inside_outline(ray: np.ndarray, polygon: np.ndarray, frame: np.ndarray) -> bool:
    """The vanishing point of the nominal ray (3,) of ``frame`` (3, 3) lies inside ``polygon``
    (V, 2) px (never for a point at infinity)."""
    x = np.linalg.solve(frame, ray)
    return abs(x[2]) > 1e-12 * np.linalg.norm(x) and bool(inside(polygon, (x[:2] / x[2])[None], 0.0)[0])


def _directions_without_cameras(chains: list, cands: list, M: int) -> list:
    """The chains as :class:`Direction` s without a point (no projective cameras to see it)."""
    out = []
    for chain in chains:
        members = [cands[m][chain[m]].members if m in chain else np.zeros(0, int) for m in range(M)]
        out.append(Direction(None, members, np.array([len(x) for x in members]),
                             float(sum(cands[m][c].score for m, c in chain.items()))))
    return out


def _without_repeats(dirs: list, segments: list) -> list:
    """Grown directions, strongest first, without those that are a stronger one again."""
    out = []
    for d in sorted(dirs, key=lambda d: -d.score):
        if not any(_same(d, o, segments) for o in out):
            out.append(d)
    return out


def _found_text(dirs: list, segments: list, frame: np.ndarray, names: list) -> str:
    """' (1: near-vertical edges, 420 segments in 4 images; ...)' for the directions found."""
    parts = []
    for k, d in enumerate(dirs):
        rays = _rays(d, segments, frame)
        if not rays:
            continue
        count = sum(len(d.members[m]) for m in rays)
        parts.append(f"{k + 1}: {describe(next(iter(rays.values())))}, {count} segments in "
                     f"{', '.join(names[m] for m in sorted(rays))}")
    return f" ({'; '.join(parts)})" if parts else ""


def _refuse_fewer_than_three(dirs: list, segments: list, frame: np.ndarray, names: list) -> None:
    """The refusal when no three directions qualify (:func:`choose_three`): those found, in which
    images, and what to draw."""
    found = [d for d in dirs if len(_rays(d, segments, frame)) >= 2]
    where = ", ".join(names)
    if len(found) >= 3:
        why = ("and no three of them span a plane with the whole scene on one side, as the plane at infinity must: "
               "one is probably where lines of the building's texture meet (the joints of an arch)")
        todo = "Draw the lines of the three directions in labels.json ('lines', two or more segments each)"
    else:
        missing = ", ".join(str(k + 1) for k in range(len(found), 3))
        why = (f"and no direction {missing}: in none of {where} do {MIN_SEGMENTS} or more segments meet at a further "
               "point that one direction of the scene explains in two views or more")
        todo = (f"Draw two or more segments along direction {missing} (on a facade seen face-on: the edges going into "
                f"depth, such as the sides of steps, door jambs and window reveals) in two or more of {where} "
                "(labels.json 'lines'), or add photos that see those edges obliquely")
    raise ReconError(
        "vanishing_points_not_found",
        f"recon found {len(found)} vanishing direction(s) that agree across the images"
        f"{_found_text(found, segments, frame, names)}, {why}. {todo}.",
    )


def _refuse_missing(k: int, ray: np.ndarray, points: np.ndarray, support: np.ndarray, names: list) -> None:
    """The refusal of direction k (0-based), left with a vanishing point in fewer than two
    images: where it has one, and how many segments supported it elsewhere."""
    have = [names[m] for m in range(len(names)) if np.isfinite(points[m, k, 0])]
    lack = [f"{names[m]} ({support[m]} segment{'s' if support[m] != 1 else ''} near it)"
            for m in range(len(names)) if not np.isfinite(points[m, k, 0])]
    raise ReconError(
        "vanishing_direction_missing",
        f"Direction {k + 1} ({describe(ray)}) has a vanishing point in {len(have)} image(s)"
        f"{' (' + ', '.join(have) + ')' if have else ''}; two or more are needed, and recon found too few of its "
        f"segments (under {MIN_SEGMENTS}, or meeting at infinity) in {', '.join(lack)}. Draw two or more segments "
        f"along direction {k + 1} in {lack[0].split(' ')[0]} (labels.json 'lines'), outline (A) a region that shows "
        "such edges in perspective, or leave that view out.",
    )


def detect_vanishing_lines(grays: list, polygons: list, observations: np.ndarray, rng: np.random.Generator,
                           undistort=None, cameras: np.ndarray | None = None,
                           normalized_from_pixel: np.ndarray | None = None, points: np.ndarray | None = None,
                           seen: np.ndarray | None = None, names: list | None = None) -> DetectedLines:
    """The three directions' segments in each image, found rather than drawn.

    grays: M grey images (H, W) uint8; polygons: M polygons A (V, 2) px (the region to look
    in); observations (M, N, 2) px of the tracks (NaN where unseen), for the epipolar geometry
    when there are no ``cameras``. The directions are numbered by total segment length,
    strongest first. ``undistort`` (pixels (..., 2) -> (..., 2)), when given, takes segments
    and tracks out of the lens's distortion before the vanishing points are fitted; the
    segments returned are as found in the images, the points are undistorted. ``cameras``
    (M, 3, 4), ``points`` (N, 4) and ``seen`` (M, N) bool: a projective reconstruction of the
    (undistorted) tracks in the frame ``normalized_from_pixel`` (3, 3) takes pixels to, whose
    epipolar geometry joins the directions and in which they are points at infinity (the
    module docstring). ``names`` (M,) name the images in refusals.
    """
    M = len(grays)
    names = names or [f"image {m + 1}" for m in range(M)]
    h, w = grays[0].shape[:2]
    frame = nominal_frame(np.array([w / 2.0, h / 2.0]))
    tol = max(1.0, 5e-4 * float(np.hypot(h, w)))
    found = [detect_segments(g, p) for g, p in zip(grays, polygons, strict=True)]
    undistort = undistort or (lambda x: x)
    segments = [undistort(f.reshape(-1, 2)).reshape(-1, 4) for f in found]
    cands = [image_candidates(seg, tol, rng, frame, tol / 2) for seg in segments]
    if cameras is None:  # lines meeting inside the outline radiate from a point of the texture
        cands = [[c for c in cs if not _inside_outline(c.ray, poly, frame)]
                 for cs, poly in zip(cands, polygons, strict=True)]
    F_rays = rays_fundamental(fundamental_matrices(undistort(observations), cameras, normalized_from_pixel), frame)
    chains = associate(cands, F_rays, rounds=CHAINS).chains
    if cameras is not None:
        T = np.eye(3) if normalized_from_pixel is None else np.asarray(normalized_from_pixel, float)
        ray_cameras = frame @ np.linalg.inv(T) @ cameras
        dirs = _without_repeats([grow(c, cands, segments, ray_cameras, frame, tol, tol / 2) for c in chains], segments)
    else:
        dirs = _directions_without_cameras(chains, cands, M)
    trio = choose_three(dirs, segments, frame, cameras, points, seen)
    if not trio:
        _refuse_fewer_than_three(dirs, segments, frame, names)
    chosen = [dirs[i] for i in trio]
    first_ray = [next(iter(_rays(d, segments, frame).values())) for d in chosen]
    members = _exclusive(chosen, segments, frame)
    sigma = _scatter_sigma(members, segments)
    fitted = [{m: candidate(segments[m], mem, frame, sigma) for m, mem in enumerate(per) if len(mem) >= MIN_SEGMENTS}
              for per in members]
    scale = _epipolar_scale(fitted, F_rays)
    pts = np.full((M, 3, 2), np.nan)
    for k, per in enumerate(fitted):
        for m, c in per.items():
            pts[m, k] = pixel_from_direction(c.ray, c.covariance * scale**2, frame)[0]
    support = np.array([d.support for d in chosen]).T
    for k in range(3):
        if np.isfinite(pts[:, k, 0]).sum() < 2:
            _refuse_missing(k, first_ray[k], pts, support[:, k], names)
    lines = {m: [found[m][members[k][m]] if len(members[k][m]) >= MIN_SEGMENTS else np.zeros((0, 4))
                 for k in range(3)] for m in range(M)}
    directions = [{"edges": describe(r), "images": len(f), "segments": int(sum(len(c.members) for c in f.values()))}
                  for r, f in zip(first_ray, fitted, strict=True)]
    return DetectedLines(lines, sigma * scale, pts, sigma, scale, support, directions)
