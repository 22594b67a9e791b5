"""Line segments and vanishing points found in the photos, for ``vanishing`` without drawn lines.

When labels.json gives no ``lines``, recon finds them itself inside each image's polygon A:

1. **Segments.** OpenCV's line segment detector (LSD); pieces inside the polygon (a little
   dilated: the outline runs along the building's own edges), each moved onto the image's edge
   (:func:`refine_to_edges`), then merged where they lie on one line (LSD breaks an edge
   wherever texture crosses it).
2. **Vanishing points per image.** Sequential RANSAC on pairs of segments, a hypothesis scored by
   the length of the segments whose line passes through it (end points within a tolerance);
   the best supported hypotheses are refitted (weighted least squares,
   :func:`recon.photos.vanishing.vanishing_point`), the best after refitting is kept, fitted
   again without what is 3 robust σ off, and its segments leave the search. A few more
   candidates than three are kept; points inside the outline are dropped, and candidates
   within half a degree of a stronger one are merged into it.
3. **The same direction in every image.** A vanishing point is the image of a point at infinity,
   so the candidates of one direction in two images satisfy their epipolar constraint
   ṽ_jᵀ F_ij ṽ_i = 0 (F of every pair from the tracks' projective reconstruction, whose
   cameras agree with one another; without one, each pair's own from OpenCV's USAC/MAGSAC).
   Three times, the chain of one
   candidate per image whose pairs all satisfy it (chi² with the points' covariances, and an
   angle test in a nominal camera) with the most segment length is found by a beam search over
   the images, and its candidates leave the search: directions 1..3.

The end-point noise of the segments (``line_sigma_px``) is estimated from their scatter about
the fitted vanishing points, pooled over all images and directions, and scaled up by the
points' epipolar residuals. With a lens, segments and tracks are undistorted (``undistort``)
before any point is fitted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ReconError
from .vanishing import vanishing_point, vanishing_point_covariance

#: the scale LSD first resamples the image by (its default is 0.8)
LSD_SCALE = 0.8
#: LSD pieces shorter than this fraction of the image diagonal are ignored
MIN_PIECE = 0.006
#: merged segments shorter than this fraction of the diagonal do not vote for vanishing points
MIN_SEGMENT = 0.012
#: how far (fraction of the diagonal) outside polygon A a segment may reach
POLYGON_MARGIN = 0.01
#: how far (px) a piece's end points may be from a longer piece's line to join it (after both
#: are moved onto the image's edges): tight, or window edges one above another would join
MERGE_TOL_PX = 0.6
#: RANSAC hypotheses (the best supported) refitted before one is kept: the first alone can be
#: pulled off by one long stray segment that its refit then keeps
LOCAL_OPTIMIZATIONS = 8
#: candidates kept per image
CANDIDATES = 6
#: partial chains kept by the beam search that joins one direction across the images
BEAM = 64
#: candidates of one image closer than this (degrees, nominal camera) are one direction
DUPLICATE_DEG = 0.5
#: directions closer than this (degrees, nominal camera) in one image are one direction twice
DISTINCT_DEG = 10.0
#: chi-square (1 dof) under which two images' candidates satisfy their epipolar constraint
EPIPOLAR_CHI2 = 16.0


@dataclass(frozen=True)
class DetectedLines:
    """lines {image index: [segments (S_k, 4) x1 y1 x2 y2 px, k = 1..3]}; sigma_px the
    end-point noise (px per coordinate) the points' covariances take: sigma_scatter_px, from
    the segments' scatter about their points, times covariance_scale, from the points'
    epipolar residuals; points (M, 3, 2) the vanishing points found (NaN where an image has
    none for a direction)."""

    lines: dict
    sigma_px: float
    points: np.ndarray
    sigma_scatter_px: float
    covariance_scale: float


def _lengths(seg: np.ndarray) -> np.ndarray:
    return np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])


def _inside(polygon: np.ndarray, pts: np.ndarray, margin: float) -> np.ndarray:
    """(N,) bool: points (N, 2) within ``margin`` px of polygon (V, 2) or inside it."""
    p = np.asarray(polygon, np.float32).reshape(-1, 1, 2)
    return np.array([cv2.pointPolygonTest(p, (float(x), float(y)), True) >= -margin for x, y in pts], bool)


def merge_collinear(segments: np.ndarray, tol_px: float, max_angle_deg: float = 1.0) -> np.ndarray:
    """Segments (S, 4) merged where they lie on one line: pieces within ``max_angle_deg`` of a
    longer segment's direction with both end points within ``tol_px`` of its line join it; the
    group's line is refitted (total least squares over the end points, weighed by length) and
    spans its pieces' extent. Returns (S', 4), longest first."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    seg = seg[np.argsort(-_lengths(seg))]
    d = seg[:, 2:] - seg[:, :2]
    u_all = d / np.maximum(np.linalg.norm(d, axis=1, keepdims=True), 1e-12)
    free = np.ones(len(seg), bool)
    out = []
    sin_max = np.sin(np.deg2rad(max_angle_deg))
    for i in range(len(seg)):
        if not free[i]:
            continue
        free[i] = False
        group = np.array([i])
        c, u = 0.5 * (seg[i, :2] + seg[i, 2:]), u_all[i]
        for _ in range(2):  # join, refit, join again with the refitted line
            n = np.array([-u[1], u[0]])
            cand = np.flatnonzero(free)
            ok = ((np.abs(u_all[cand] @ n) < sin_max)
                  & (np.abs((seg[cand, :2] - c) @ n) < tol_px) & (np.abs((seg[cand, 2:] - c) @ n) < tol_px))
            if not ok.any():
                break
            free[cand[ok]] = False
            group = np.r_[group, cand[ok]]
            pts = seg[group].reshape(-1, 2)
            w = np.repeat(_lengths(seg[group]), 2)
            c = (pts * w[:, None]).sum(0) / w.sum()
            u = np.linalg.eigh(((pts - c).T * w) @ (pts - c))[1][:, 1]
        s = (seg[group].reshape(-1, 2) - c) @ u
        out.append(np.r_[c + s.min() * u, c + s.max() * u])
    out = np.array(out).reshape(-1, 4)
    return out[np.argsort(-_lengths(out))]


def refine_to_edges(gray: np.ndarray, segments: np.ndarray, reach_px: float = 1.5, step_px: float = 1.5) -> np.ndarray:
    """Segments (S, 4) moved onto the image's edge: along each, every ``step_px`` (its end
    tenths left out), the intensity profile across it is sampled (bilinear, every 0.25 px
    within ``reach_px`` + 1), the edge is where its derivative peaks (of the segment's own
    polarity, parabolic sub-pixel), and the line is refitted through these points by least
    squares, dropping those more than 0.5 px off. LSD's lines are fitted to regions of pixels
    and lean by a fraction of a degree where texture touches an edge; at a vanishing point
    thousands of px away that is tens of px. A segment with too few edge points stays as it is.
    Returns (S, 4), the end points projected onto the refitted lines."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    img = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 0.7)
    out = seg.copy()
    offsets = np.arange(-(reach_px + 1.0), reach_px + 1.0 + 1e-9, 0.25)
    cols = np.flatnonzero(np.abs(offsets[1:-1]) <= reach_px)
    for i, (x1, y1, x2, y2) in enumerate(seg):
        a, b = np.array([x1, y1]), np.array([x2, y2])
        length = np.linalg.norm(b - a)
        u = (b - a) / length
        n = np.array([-u[1], u[0]])
        t = np.arange(0.1 * length, 0.9 * length + 1e-9, step_px)
        if len(t) < 6:
            continue
        p = a + t[:, None, None] * u + offsets[None, :, None] * n  # (T, O, 2)
        prof = cv2.remap(img, p[..., 0].astype(np.float32), p[..., 1].astype(np.float32), cv2.INTER_LINEAR)
        d = np.gradient(prof, axis=1)[:, 1:-1]  # (T, O-2), derivative across the segment
        d *= np.sign(np.sum(d[:, cols]))  # the segment's polarity made positive
        k = cols[np.argmax(d[:, cols], axis=1)]  # the peak within reach (never at the border)
        rows = np.arange(len(t))
        dm, d0, dp = d[rows, k - 1], d[rows, k], d[rows, k + 1]
        ok = (d0 > 0) & (d0 >= dm) & (d0 >= dp)
        if ok.sum() < 6:
            continue
        dm, d0, dp, k = dm[ok], d0[ok], dp[ok], k[ok]
        den = dm - 2 * d0 + dp
        frac = np.where(den < 0, 0.5 * (dm - dp) / np.where(den < 0, den, -1.0), 0.0)
        s_edge = offsets[1:-1][k] + 0.25 * np.clip(frac, -0.5, 0.5)
        pts = a + t[ok, None] * u + s_edge[:, None] * n
        keep = np.ones(len(pts), bool)
        for _ in range(2):  # total least squares, then without the points more than 0.5 px off
            c = pts[keep].mean(0)
            w, V = np.linalg.eigh(np.cov((pts[keep] - c).T))
            nn = V[:, 0]
            keep = np.abs((pts - c) @ nn) < 0.5
            if keep.sum() < 6:
                break
        if keep.sum() < 6:
            continue
        uu = np.array([nn[1], -nn[0]])
        out[i] = np.r_[c + ((a - c) @ uu) * uu, c + ((b - c) @ uu) * uu]
    return out


def detect_segments(gray: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Line segments (S, 4) px of a grayscale image (H, W) uint8 inside ``polygon`` (V, 2):
    LSD, pieces kept inside the (dilated) polygon and moved onto the edges
    (:func:`refine_to_edges`), collinear pieces merged, the short dropped."""
    diag = float(np.hypot(*gray.shape[:2]))
    lsd = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD, LSD_SCALE)
    found = lsd.detect(gray)[0]
    if found is None:
        return np.zeros((0, 4))
    seg = found.reshape(-1, 4).astype(float)
    seg = seg[_lengths(seg) >= MIN_PIECE * diag]
    margin = POLYGON_MARGIN * diag
    seg = seg[_inside(polygon, seg[:, :2], margin) & _inside(polygon, seg[:, 2:], margin)]
    seg = refine_to_edges(gray, seg)
    merged = merge_collinear(seg, tol_px=MERGE_TOL_PX, max_angle_deg=2.0)
    return merged[_lengths(merged) >= MIN_SEGMENT * diag]


def _residuals(seg: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(H, S) largest distance (px) of each segment's end points (S, 4) from the line through
    its midpoint and each vanishing point v (H, 3) homogeneous."""
    mid = np.c_[0.5 * (seg[:, :2] + seg[:, 2:]), np.ones(len(seg))]
    lines = np.cross(mid[None], v[:, None])  # (H, S, 3)
    norm = np.maximum(np.linalg.norm(lines[..., :2], axis=-1), 1e-12)
    a = np.abs(np.einsum("hsk,sk->hs", lines, np.c_[seg[:, :2], np.ones(len(seg))]))
    return a / norm


def _robust_core(seg: np.ndarray, members: np.ndarray, v: np.ndarray, tol_px: float) -> np.ndarray:
    """The members (indices into segments (S, 4)) whose lines pass within 3 robust σ of the
    point v (3,) homogeneous (σ from their median residual; never under a quarter of tol_px)."""
    r = _residuals(seg[members], v[None])[0]
    return members[r < max(3.0 * 1.4826 * np.median(r), 0.25 * tol_px)]


def vanishing_candidates(segments: np.ndarray, tol_px: float, rng: np.random.Generator,
                         count: int = CANDIDATES, samples: int = 600) -> list:
    """Up to ``count`` vanishing points of segments (S, 4), strongest first, by sequential RANSAC
    (pairs drawn with probability ∝ length). Returns [(v (2,) px, inlier indices (I,), score =
    their total length)]; a candidate has three or more segments and is finite in the image.
    The segments within ``tol_px`` of a candidate are taken out of the search; its point is
    fitted to those within 3 robust σ of it."""
    seg = np.asarray(segments, float)
    length = _lengths(seg)
    lines = np.cross(np.c_[seg[:, :2], np.ones(len(seg))], np.c_[seg[:, 2:], np.ones(len(seg))])
    free = np.ones(len(seg), bool)
    out = []
    while len(out) < count and free.sum() >= 3:
        idx = np.flatnonzero(free)
        p = length[idx] / length[idx].sum()
        pairs = rng.choice(idx, (samples, 2), p=p)
        pairs = pairs[pairs[:, 0] != pairs[:, 1]]
        v = np.cross(lines[pairs[:, 0]], lines[pairs[:, 1]])
        v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
        inl = _residuals(seg[idx], v) < tol_px
        support = inl @ length[idx]
        members, best_support = np.zeros(0, int), -1.0
        for h in np.argsort(-support)[:LOCAL_OPTIMIZATIONS]:  # each refitted, the best support kept
            m = idx[inl[h]]
            for _ in range(3):  # refit by least squares and take the inliers again
                if len(m) < 2:
                    break
                w = vanishing_point(seg[m], weighted=True)
                m = idx[_residuals(seg[idx], w[None])[0] < tol_px]
            if length[m].sum() > best_support:
                members, best_support = m, float(length[m].sum())
        if len(members) < 3:
            break
        free[members] = False  # all of them: none starts another candidate
        core, w = members, vanishing_point(seg[members], weighted=True)
        for _ in range(2):  # the final fit without what is off by more than 3 robust σ
            keep = _robust_core(seg, members, w, tol_px)
            if len(keep) < 3:
                break
            core, w = keep, vanishing_point(seg[keep], weighted=True)
        if abs(w[2]) < 1e-9:
            continue
        out.append((w[:2] / w[2], core, float(length[core].sum())))
    return out


def _epipolar_chi2(F: np.ndarray, vi: np.ndarray, ci: np.ndarray, vj: np.ndarray, cj: np.ndarray,
                   slack_i: float, slack_j: float) -> float:
    """chi² of ṽ_jᵀ F ṽ_i = 0 for points vi, vj (2,) with covariances ci, cj (2, 2), each with
    isotropic slack (px) for what the covariance leaves out: F's own error and the bias of
    detected segments."""
    hi, hj = np.r_[vi, 1.0], np.r_[vj, 1.0]
    gi, gj = (F.T @ hj)[:2], (F @ hi)[:2]
    e = float(hj @ F @ hi)
    var = gi @ (ci + slack_i**2 * np.eye(2)) @ gi + gj @ (cj + slack_j**2 * np.eye(2)) @ gj
    return e * e / max(var, 1e-300)


def fundamental_matrices(observations: np.ndarray, cameras: np.ndarray | None = None,
                         normalized_from_pixel: np.ndarray | None = None) -> dict:
    """{(i, j): F (3, 3) with x_jᵀ F x_i = 0}.

    With ``cameras`` (M, 3, 4), a projective reconstruction of the tracks mapping to the frame
    ``normalized_from_pixel`` (3, 3) takes pixels to: F of every pair from them. They come from a
    bundle adjustment over all views, so they agree with one another; a pair's own F can be
    far off where the two views share few tracks, or tracks near one plane (a wall and the
    ground, seen from far apart). Otherwise from the observations (M, N, 2) px (NaN where
    unseen), for the pairs sharing 16 tracks or more, by OpenCV's USAC/MAGSAC."""
    M = observations.shape[0]
    F = {}
    if cameras is not None:
        from ..projective import fundamental_from_cameras

        T = np.eye(3) if normalized_from_pixel is None else np.asarray(normalized_from_pixel, float)
        for i in range(M):
            for j in range(i + 1, M):
                Fij = T.T @ fundamental_from_cameras(cameras[i], cameras[j]) @ T
                Fij /= np.linalg.norm(Fij)
                F[(i, j)], F[(j, i)] = Fij, Fij.T
        return F
    seen = np.isfinite(observations[..., 0])
    for i in range(M):
        for j in range(i + 1, M):
            both = seen[i] & seen[j]
            if both.sum() < 16:
                continue
            Fij, mask = cv2.findFundamentalMat(observations[i, both], observations[j, both], cv2.USAC_MAGSAC,
                                               1.0, 0.9999, 10000)
            if Fij is None or Fij.shape != (3, 3):
                continue
            F[(i, j)] = Fij
            F[(j, i)] = Fij.T
    return F


#: slack (px) on a candidate in the epipolar test: this much plus this fraction of its distance
#: from the image centre, up to two image diagonals (detected vanishing points far out are off
#: by a percent or two; a point almost at infinity would otherwise agree with anything)
SLACK_PX, SLACK_REL = 2.0, 0.03


#: the most (degrees) a candidate's ray may be off the other's epipolar plane, in a nominal
#: camera whose focal length is the image diagonal: the test that still means something for a
#: point almost at infinity, whose position (and so chi²) says little
EPIPOLAR_ANGLE_DEG = 5.0


def _epipolar_angle(F: np.ndarray, vi: np.ndarray, vj: np.ndarray, centre: np.ndarray) -> float:
    """The larger of the two angles (degrees) of vi (2,) from vj's epipolar plane and of vj
    from vi's, as rays of a camera with focal length 2 |centre| and principal point centre."""
    T = _nominal_camera(centre)
    Fn = np.linalg.inv(T).T @ F @ np.linalg.inv(T)
    ri, rj = T @ np.r_[vi, 1.0], T @ np.r_[vj, 1.0]
    ri, rj = ri / np.linalg.norm(ri), rj / np.linalg.norm(rj)
    li, lj = Fn.T @ rj, Fn @ ri  # epipolar planes' normals in image i and in image j
    s = max(abs(ri @ li) / max(np.linalg.norm(li), 1e-300), abs(rj @ lj) / max(np.linalg.norm(lj), 1e-300))
    return float(np.degrees(np.arcsin(min(s, 1.0))))


def _compatible(F: dict, i, a, j, b, centre) -> bool:
    """Candidates a of image i and b of image j can be one direction: their epipolar constraint
    holds within their covariances and slack (chi²) and within ``EPIPOLAR_ANGLE_DEG``."""
    if (i, j) not in F:
        return True  # no epipolar geometry between them: no constraint
    reach = 4.0 * np.linalg.norm(centre)  # beyond about two diagonals the slack stops growing
    slack = [SLACK_PX + SLACK_REL * min(np.linalg.norm(c[0] - centre), reach) for c in (a, b)]
    return (_epipolar_chi2(F[(i, j)], a[0], a[3], b[0], b[3], *slack) < EPIPOLAR_CHI2
            and _epipolar_angle(F[(i, j)], a[0], b[0], centre) < EPIPOLAR_ANGLE_DEG)


def associate(candidates: list, F: dict, centre: np.ndarray, beam: int = BEAM) -> list:
    """Three directions from per-image candidates [[(v (2,), members, score, cov (2, 2)), ...]
    per image]. Three rounds: the chain of at most one candidate per image (two images or more)
    whose every pair satisfies the epipolar constraint (``centre`` (2,) the image centre, px,
    for the slack) and whose candidates have the most score, by a beam search over the images
    (the ``beam`` best partial chains kept); its candidates then leave the search. Returns
    [{image index: candidate index}] × 3. Raises ReconError when fewer than three such
    directions are found."""
    M = len(candidates)
    ok = {}
    for i in range(M):
        for j in range(i + 1, M):
            ok[i, j] = np.array([[_compatible(F, i, a, j, b, centre) for b in candidates[j]]
                                 for a in candidates[i]], bool).reshape(len(candidates[i]), len(candidates[j]))
    used = [set() for _ in range(M)]
    chosen = []
    for _ in range(3):
        states = [(0.0, {})]
        for m in range(M):
            grown = list(states)
            for score, chain in states:
                for c in range(len(candidates[m])):
                    if c not in used[m] and all(ok[k, m][kc, c] for k, kc in chain.items()):
                        grown.append((score + candidates[m][c][2], {**chain, m: c}))
            grown.sort(key=lambda sc: (-sc[0], -len(sc[1])))
            states = [(0.0, {})] + [sc for sc in grown if sc[1]][: beam - 1]  # the empty chain stays
        best = next((c for _, c in states if len(c) >= 2), None)
        if best is None:
            break
        chosen.append(best)
        for m, c in best.items():
            used[m].add(c)
    if len(chosen) < 3:
        raise ReconError(
            "vanishing_points_not_found",
            f"recon found {len(chosen)} vanishing direction(s) that agree across the images, not three. Draw the "
            "lines in labels.json ('lines': two or more segments per direction in each image), or outline (A) "
            "a region whose edges run along the three directions.",
        )
    return chosen


def _distinct(chains: list, cands: list, centre: np.ndarray) -> list:
    """The chains without members that another, stronger chain's point in the same image is
    within ``DISTINCT_DEG`` of (nominal camera): two directions of a building are tens of
    degrees apart. Near an epipole (a camera moving along a facade) the epipolar test passes
    almost anything, and a copy of a strong direction can join a weak chain there. Raises
    ReconError when a direction is then left in fewer than two images."""
    out = []
    for chain in chains:
        kept = {m: c for m, c in chain.items()
                if all(m not in o or _nominal_angle_deg(cands[m][c][0], cands[m][o[m]][0], centre) >= DISTINCT_DEG
                       for o in out)}
        if len(kept) < 2:
            raise ReconError(
                "vanishing_points_not_found",
                f"recon found {len(out)} distinct vanishing direction(s) across the images, not three (another "
                "was a copy of one of them). Draw the lines in labels.json ('lines': two or more segments per "
                "direction in each image), or photograph the three directions more obliquely.",
            )
        out.append(kept)
    return out


def _nominal_camera(centre: np.ndarray) -> np.ndarray:
    """K⁻¹ (3, 3) of the nominal camera the angle tests use: focal 2 |centre| (about the image
    diagonal), principal point ``centre`` (2,)."""
    f = 2.0 * np.linalg.norm(centre)
    return np.array([[1 / f, 0, -centre[0] / f], [0, 1 / f, -centre[1] / f], [0, 0, 1.0]])


def _nominal_angle_deg(v: np.ndarray, w: np.ndarray, centre: np.ndarray) -> float:
    """Angle (degrees) between the rays of pixels v and w (2,) in the nominal camera."""
    rv, rw = (_nominal_camera(centre) @ np.r_[x, 1.0] for x in (v, w))
    c = abs(rv @ rw) / (np.linalg.norm(rv) * np.linalg.norm(rw))
    return float(np.degrees(np.arccos(min(c, 1.0))))


def _merge_duplicates(cands: list, seg: np.ndarray, tol_px: float, centre: np.ndarray) -> list:
    """Candidates [(v (2,), members, score)] of one image with those within ``DUPLICATE_DEG`` of a
    stronger one (nominal camera) merged into it: the union of their segments refitted. A group
    of parallel edges that sequential RANSAC split (a lens, a stepped facade) is one direction."""
    out = []
    for v, members, score in sorted(cands, key=lambda c: -c[2]):
        for k, (w, wm, _) in enumerate(out):
            if _nominal_angle_deg(v, w, centre) < DUPLICATE_DEG:
                union = np.union1d(wm, members)
                core = _robust_core(seg, union, vanishing_point(seg[union], weighted=True), tol_px)
                if len(core) >= 3:
                    p = vanishing_point(seg[core], weighted=True)
                    if abs(p[2]) > 1e-9:
                        out[k] = (p[:2] / p[2], core, float(_lengths(seg[core]).sum()))
                break
        else:
            out.append((v, members, score))
    return sorted(out, key=lambda c: -c[2])


def detect_vanishing_lines(grays: list, polygons: list, observations: np.ndarray,
                           rng: np.random.Generator, undistort=None, cameras: np.ndarray | None = None,
                           normalized_from_pixel: np.ndarray | None = None) -> DetectedLines:
    """The three directions' segments in each image, found rather than drawn.

    grays: M grayscale images (H, W) uint8; polygons: M polygons A (V, 2) px (the region to look
    in); observations (M, N, 2) px of the tracks (NaN where unseen), for the epipolar geometry.
    The directions are numbered by total segment length, strongest first. ``undistort``
    (pixels (..., 2) -> (..., 2)), when given, takes segments and tracks out of the lens's
    distortion before the vanishing points are fitted; the segments returned are as found in
    the images, the points are undistorted. ``cameras`` (M, 3, 4) and ``normalized_from_pixel``
    (3, 3): a projective reconstruction of the (undistorted) tracks, whose epipolar geometry
    the directions are then joined by (:func:`fundamental_matrices`).
    """
    h, w = grays[0].shape[:2]
    centre = np.array([w / 2, h / 2])
    tol = max(1.0, 5e-4 * float(np.hypot(h, w)))
    found = [detect_segments(g, p) for g, p in zip(grays, polygons)]
    if undistort is None:
        undistort = lambda x: x  # noqa: E731
    segments = [undistort(f.reshape(-1, 2)).reshape(-1, 4) for f in found]
    observations = undistort(observations)
    cands = []
    for seg, poly in zip(segments, polygons):
        cs = vanishing_candidates(seg, tol, rng) if len(seg) >= 3 else []
        # lines meeting inside the outline radiate from a point of the object (texture), they
        # are not parallel edges seen in perspective
        cs = [c for c in cs if not _inside(poly, c[0][None], 0.0)[0]]
        cs = _merge_duplicates(cs, seg, tol, centre)
        cands.append([(v, m, s, vanishing_point_covariance(seg[m], v, tol / 2)) for v, m, s in cs])
    F = fundamental_matrices(observations, cameras, normalized_from_pixel)
    chains = _distinct(associate(cands, F, centre), cands, centre)
    # the end-point noise from the residuals about each fitted point (one dof per segment, two per point)
    r2, dof = 0.0, 0
    for chain in chains:
        for m, c in chain.items():
            v, members = cands[m][c][0], cands[m][c][1]
            r = _residuals(segments[m][members], np.r_[v, 1.0][None])[0]
            r2 += float(np.sum(r**2)) / 2  # the largest of two end points ≈ twice one's share
            dof += max(len(members) - 2, 0)
    sigma = float(max(np.sqrt(r2 / max(dof, 1)), 0.05))
    # segments of one direction share errors (an edge's texture, a lean) that their scatter
    # does not show: scale σ so the points' epipolar residuals are as large as they claim
    scale = _epipolar_scale(chains, cands, segments, F, sigma)
    M = len(grays)
    points = np.full((M, 3, 2), np.nan)
    lines = {}
    for m in range(M):
        lines[m] = []
        for k, chain in enumerate(chains):
            if m in chain:
                v, members = cands[m][chain[m]][:2]
                points[m, k] = v
                lines[m].append(found[m][members])
            else:
                lines[m].append(np.zeros((0, 4)))
    return DetectedLines(lines, sigma * scale, points, sigma, scale)


def _epipolar_scale(chains: list, cands: list, segments: list, F: dict, sigma: float) -> float:
    """√(mean chi²) (at least 1) of the chosen points' epipolar constraints over the image pairs
    with an F, their covariances at end-point noise ``sigma``, without slack."""
    chi2 = []
    for chain in chains:
        items = sorted(chain.items())
        for a in range(len(items)):
            for b in range(a + 1, len(items)):
                (i, ci), (j, cj) = items[a], items[b]
                if (i, j) not in F:
                    continue
                vi, vj = cands[i][ci][0], cands[j][cj][0]
                Ci = vanishing_point_covariance(segments[i][cands[i][ci][1]], vi, sigma)
                Cj = vanishing_point_covariance(segments[j][cands[j][cj][1]], vj, sigma)
                chi2.append(_epipolar_chi2(F[(i, j)], vi, Ci, vj, Cj, 0.0, 0.0))
    return float(max(np.sqrt(np.mean(chi2)), 1.0)) if chi2 else 1.0
