"""Straight edges of a photo inside an outline: LSD's segments, moved onto the edge, merged.

1. **Detection on a reduced copy.** OpenCV's line segment detector (LSD) runs on a copy of the
   grey image whose longer side is at most ``DETECT_SIDE`` px (INTER_AREA): a 3072×2048 photo
   is detected at 1600×1067, four times fewer pixels, and the rendered samples (1600 wide and
   less) as they are. Detection only has to find the edges; their position comes from step 2.
2. **Refinement at full resolution** (:func:`refine_to_edges`): along each piece the intensity
   profile across it is sampled in the full-resolution image and the line is refitted through
   the peaks of its derivative. LSD's lines are fitted to regions of pixels and lean by a
   fraction of a degree where texture touches an edge; at a vanishing point thousands of px
   away that is tens of px.
3. **Outline and merging.** Pieces outside the outline (dilated: it runs along the building's
   own edges) are dropped, and pieces of one line are merged (:func:`merge_collinear`): LSD
   breaks an edge wherever texture crosses it.
"""

from __future__ import annotations

import cv2
import numpy as np

#: the longest side (px) of the copy LSD runs on
DETECT_SIDE = 1600
#: the scale LSD first resamples that copy by (its default is 0.8)
LSD_SCALE = 0.8
#: LSD pieces shorter than this fraction of the image diagonal are ignored
MIN_PIECE = 0.006
#: merged segments shorter than this fraction of the diagonal are not returned
MIN_SEGMENT = 0.012
#: how far (fraction of the diagonal) outside the outline a segment may reach
POLYGON_MARGIN = 0.01
#: how far (px) a piece's end points may be from a longer piece's line to join it (after both
#: are moved onto the image's edges): tight, or window edges one above another would join
MERGE_TOL_PX = 0.6
#: how far (px of the detection copy) refinement looks for the edge on either side of a piece
REACH_DETECTED_PX = 1.5


def lengths(segments: np.ndarray) -> np.ndarray:
    """(S,) lengths of segments (S, 4) x1 y1 x2 y2."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    return np.hypot(seg[:, 2] - seg[:, 0], seg[:, 3] - seg[:, 1])


def inside(polygon: np.ndarray, points: np.ndarray, margin: float) -> np.ndarray:
    """(N,) bool: points (N, 2) inside polygon (V, 2) or within ``margin`` px of it."""
    p = np.asarray(polygon, np.float32).reshape(-1, 1, 2)
    return np.array([cv2.pointPolygonTest(p, (float(x), float(y)), True) >= -margin
                     for x, y in np.asarray(points, float).reshape(-1, 2)], bool)


def merge_collinear(segments: np.ndarray, tol_px: float, max_angle_deg: float = 1.0) -> np.ndarray:
    """Segments (S, 4) merged where they lie on one line: pieces within ``max_angle_deg`` of a
    longer segment's direction with both end points within ``tol_px`` of its line join it; the
    group's line is refitted (total least squares over the end points, weighed by length) and
    spans its pieces' extent. Returns (S', 4), longest first."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    seg = seg[np.argsort(-lengths(seg))]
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
            w = np.repeat(lengths(seg[group]), 2)
            c = (pts * w[:, None]).sum(0) / w.sum()
            u = np.linalg.eigh(((pts - c).T * w) @ (pts - c))[1][:, 1]
        s = (seg[group].reshape(-1, 2) - c) @ u
        out.append(np.r_[c + s.min() * u, c + s.max() * u])
    out = np.array(out).reshape(-1, 4)
    return out[np.argsort(-lengths(out))]


def _edge_points(img: np.ndarray, a: np.ndarray, b: np.ndarray, reach_px: float, step_px: float):
    """Sub-pixel points (T, 2) on the edge near segment a -> b (2,) in the blurred image: where
    the derivative of the profile across it peaks within ``reach_px`` (of the segment's own
    polarity, parabolic sub-pixel), every ``step_px`` along it, its end tenths left out. None
    when fewer than six are found."""
    offsets = np.arange(-(reach_px + 1.0), reach_px + 1.0 + 1e-9, 0.25)
    cols = np.flatnonzero(np.abs(offsets[1:-1]) <= reach_px)
    length = np.linalg.norm(b - a)
    u = (b - a) / length
    n = np.array([-u[1], u[0]])
    t = np.arange(0.1 * length, 0.9 * length + 1e-9, step_px)
    if len(t) < 6:
        return None
    p = a + t[:, None, None] * u + offsets[None, :, None] * n  # (T, O, 2)
    prof = cv2.remap(img, p[..., 0].astype(np.float32), p[..., 1].astype(np.float32), cv2.INTER_LINEAR)
    d = np.gradient(prof, axis=1)[:, 1:-1]  # (T, O-2), derivative across the segment
    d *= np.sign(np.sum(d[:, cols]))  # the segment's polarity made positive
    k = cols[np.argmax(d[:, cols], axis=1)]  # the peak within reach (never at the border)
    rows = np.arange(len(t))
    dm, d0, dp = d[rows, k - 1], d[rows, k], d[rows, k + 1]
    ok = (d0 > 0) & (d0 >= dm) & (d0 >= dp)
    if ok.sum() < 6:
        return None
    dm, d0, dp, k = dm[ok], d0[ok], dp[ok], k[ok]
    den = dm - 2 * d0 + dp
    frac = np.where(den < 0, 0.5 * (dm - dp) / np.where(den < 0, den, -1.0), 0.0)
    s_edge = offsets[1:-1][k] + 0.25 * np.clip(frac, -0.5, 0.5)
    return a + t[ok, None] * u + s_edge[:, None] * n


def refine_to_edges(gray: np.ndarray, segments: np.ndarray, reach_px: float = 1.5, step_px: float = 1.5) -> np.ndarray:
    """Segments (S, 4) moved onto the edge of the grey image (H, W): the edge points of
    :func:`_edge_points` (within ``reach_px`` of the segment, every ``step_px``) are fitted by
    total least squares, then again without those more than 0.5 px off. A segment with fewer
    than six edge points stays as it is. Returns (S, 4), the end points projected onto the
    refitted lines."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    img = cv2.GaussianBlur(np.asarray(gray, np.float32), (0, 0), 0.7)
    out = seg.copy()
    for i, (x1, y1, x2, y2) in enumerate(seg):
        a, b = np.array([x1, y1]), np.array([x2, y2])
        pts = _edge_points(img, a, b, reach_px, step_px)
        if pts is None:
            continue
        keep = np.ones(len(pts), bool)
        for _ in range(2):  # total least squares, then without the points more than 0.5 px off
            c = pts[keep].mean(0)
            nn = np.linalg.eigh(np.cov((pts[keep] - c).T))[1][:, 0]
            keep = np.abs((pts - c) @ nn) < 0.5
            if keep.sum() < 6:
                break
        if keep.sum() < 6:
            continue
        uu = np.array([nn[1], -nn[0]])
        out[i] = np.r_[c + ((a - c) @ uu) * uu, c + ((b - c) @ uu) * uu]
    return out


def detected_pieces(gray: np.ndarray, detect_side: int = DETECT_SIDE) -> tuple[np.ndarray, float]:
    """LSD's pieces (S, 4) in full-resolution pixels of the grey image (H, W) uint8, found on a
    copy whose longer side is at most ``detect_side`` px, and that copy's scale (<= 1)."""
    h, w = gray.shape[:2]
    scale = min(1.0, detect_side / max(h, w))
    small = gray if scale == 1.0 else cv2.resize(gray, (round(w * scale), round(h * scale)),
                                                  interpolation=cv2.INTER_AREA)
    found = cv2.createLineSegmentDetector(cv2.LSD_REFINE_STD, LSD_SCALE).detect(small)[0]
    if found is None:
        return np.zeros((0, 4)), scale
    seg = found.reshape(-1, 4).astype(float)
    if scale != 1.0:  # pixel centres: x_full + 0.5 = (x_small + 0.5) / scale
        seg = (seg + 0.5) / scale - 0.5
    return seg, scale


def detect_segments(gray: np.ndarray, polygon: np.ndarray, detect_side: int = DETECT_SIDE) -> np.ndarray:
    """Line segments (S, 4) px of a grey image (H, W) uint8 inside ``polygon`` (V, 2): LSD's
    pieces (:func:`detected_pieces`), those inside the (dilated) polygon moved onto the edges at
    full resolution (:func:`refine_to_edges`), collinear pieces merged, the short dropped.
    Longest first."""
    diag = float(np.hypot(*gray.shape[:2]))
    seg, scale = detected_pieces(gray, detect_side)
    seg = seg[lengths(seg) >= MIN_PIECE * diag]
    margin = POLYGON_MARGIN * diag
    seg = seg[inside(polygon, seg[:, :2], margin) & inside(polygon, seg[:, 2:], margin)]
    seg = refine_to_edges(gray, seg, reach_px=REACH_DETECTED_PX / scale)
    merged = merge_collinear(seg, tol_px=MERGE_TOL_PX, max_angle_deg=2.0)
    return merged[lengths(merged) >= MIN_SEGMENT * diag]
