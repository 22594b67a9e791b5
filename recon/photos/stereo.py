"""One stereo pair to a depth map: undistort and rectify from the metric poses, match with
OpenCV's semi-global block matcher, check left against right, triangulate.

The rectifying rotations come from ``cv2.stereoRectify``; the maps from
rectified to photo pixels are computed here from recon's lens model, x_d = x_n (1 + k1 r² +
k2 r⁴) and u = K x_d with K's skew, which OpenCV's own undistortion maps leave out. The search
range comes from a matching of the pair at a quarter of the size, so that no sparse points are
needed (the benchmark feeds ground-truth cameras alone).
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Rectification:
    """A rectified pair: views ``left`` and ``right`` (indices; ``left`` holds the depth map);
    ``K`` (3, 3) the rectified left camera, ``R`` (3, 3), ``t`` (3,) its cam_from_world;
    disparities (x_left - x_right) run along the rows, and depth = ``focal_baseline`` /
    (disparity - ``disparity_offset``) (pixels × scene units; the offset is the difference of
    the two rectified principal points, the disparity of a point at infinity); ``size``
    (width, height) of both rectified images; ``maps`` ((map_x, map_y) of the left, of the
    right), float32 (height, width) photo pixels of every rectified pixel."""

    left: int
    right: int
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    focal_baseline: float
    disparity_offset: float
    size: tuple
    maps: tuple


@dataclass(frozen=True)
class DepthMap:
    """Depth seen from a rectified left camera: ``depth`` (H, W) float32 scene units along its
    axis, NaN where the pair gave no match; ``colors`` (H, W, 3) uint8 RGB of the rectified left
    image; ``K`` (3, 3), ``R`` (3, 3), ``t`` (3,) the pinhole camera (cam_from_world);
    ``focal_baseline`` as in :class:`Rectification`; ``views`` (left, right)."""

    depth: np.ndarray
    colors: np.ndarray
    K: np.ndarray
    R: np.ndarray
    t: np.ndarray
    focal_baseline: float
    views: tuple


#: the mean |∂I/∂x| (grey levels per pixel, after a Gaussian of σ = 1 px, over a block) below
#: which a pixel has nothing to match along its row: flat paint, or lines along the epipolar
#: lines. On the rendered scenes 0.75 keeps 90 % of the pixels SGBM matches right and drops
#: 85 % of those it matches wrong (flat parts of the table's print)
TEXTURE_MIN = 0.75

@dataclass(frozen=True, kw_only=True)
class MatcherSettings:
    """cv2.StereoSGBM's settings for images of a given size (:func:`matcher_settings`)."""

    block: int
    speckle_window: int
    speckle_range: int = 2
    uniqueness: int = 10
    lr_tolerance_px: float = 1.0  # left-right check: |d_left - d_right| at most this
    texture_min: float = TEXTURE_MIN


#: rectified image pixels mapped outside the photo get this value in the maps (remap's border)
OUTSIDE = -1.0e4


def matcher_settings(size: tuple) -> MatcherSettings:
    """SGBM settings scaled with the image ``size`` (width, height): the block (odd) grows
    with the width, 5 px at 1600 (a texture grain of the photo, whatever its resolution), and
    speckles (isolated patches of disparities) are judged by area, 100 px² at 1600×1200."""
    s = max(size) / 1600.0
    block = max(3, 2 * int(round(2.0 * s)) + 1)
    return MatcherSettings(block=block, speckle_window=max(20, int(round(100 * s * s))))


def row_texture(gray: np.ndarray, block: int) -> np.ndarray:
    """(H, W) float32: the mean |∂I/∂x| of ``gray`` (H, W) uint8 over ``block`` × ``block``
    pixels, after a Gaussian of σ = 1 px (what a matcher along the rows has to go on)."""
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3) / 8.0
    return cv2.boxFilter(np.abs(gx), -1, (block, block))


#: a rectified image may be at most this many times the photo's width and height (more: the
#: pair's rectification turns a view nearly sideways, and the pair is left out)
MAX_STRETCH = 2.5


def rectification(K: np.ndarray, dist: tuple, size: tuple, poses: tuple, views: tuple) -> Rectification | None:
    """Rectify views ``views`` (a, b) with cam_from_world ``poses`` ((R_a, t_a), (R_b, t_b)),
    intrinsics K (3, 3) and OpenCV distortion ``dist`` (k1, k2), photos of ``size``
    (width, height).

    The rotations are ``cv2.stereoRectify``'s (turned a quarter when it rectifies along the
    columns, so that disparities always run along the rows), and the views are ordered so that
    the right one sits on the positive side of the baseline (positive disparities). The
    rectified cameras keep the photos' focal length; their principal points and the common
    image size frame the whole of each photo over the rows the two share (views turned about
    their axes, as when the camera's height changes between them, give rectified images
    turned by as much: OpenCV's own framing, one rectangle inside both, then shrinks to a
    sliver). None when the rectified images would exceed ``MAX_STRETCH`` times the photos' size,
    or the two share no rows.
    """
    (Ra, ta), (Rb, tb) = poses
    R = Rb @ Ra.T  # b_from_a
    T = tb - R @ ta
    d = np.array([dist[0], dist[1], 0.0, 0.0])
    K0 = K.copy()
    K0[0, 1] = 0.0  # OpenCV's rectification takes no skew; the maps below do
    R1, R2, *_ = cv2.stereoRectify(K0, d, K0, d, tuple(int(v) for v in size), R, T.reshape(3, 1),
                                   flags=cv2.CALIB_ZERO_DISPARITY, alpha=-1)
    baseline = R1 @ (-R.T @ T)  # b's centre in the rectified frame of a: (±B, 0, 0) or (0, ±B, 0)
    if abs(baseline[1]) > abs(baseline[0]):  # rectified along the columns: turn x onto the baseline
        quarter = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
        R1, R2, baseline = quarter @ R1, quarter @ R2, quarter @ baseline
    if baseline[0] < 0:  # b is on the negative side: match it as the left view
        return rectification(K, dist, size, poses[::-1], views[::-1])
    f = 0.5 * (K[0, 0] + K[1, 1])
    (x0l, x1l, y0l, y1l), (x0r, x1r, y0r, y1r) = (_rectified_extent(K0, d, size, Ri) for Ri in (R1, R2))
    y0, y1 = max(y0l, y0r), min(y1l, y1r)
    width = int(np.ceil(f * max(x1l - x0l, x1r - x0r))) + 1
    height = int(np.ceil(f * max(y1 - y0, 0.0))) + 1
    if width > MAX_STRETCH * size[0] or height > MAX_STRETCH * size[1] or height < 2:
        return None
    Kl = np.array([[f, 0.0, -f * x0l], [0.0, f, -f * y0], [0.0, 0.0, 1.0]])
    Kr = np.array([[f, 0.0, -f * x0r], [0.0, f, -f * y0], [0.0, 0.0, 1.0]])
    maps = (rectify_maps(K, dist, R1, Kl, (width, height)), rectify_maps(K, dist, R2, Kr, (width, height)))
    return Rectification(int(views[0]), int(views[1]), Kl, R1 @ Ra, R1 @ ta, float(f * baseline[0]),
                         float(Kl[0, 2] - Kr[0, 2]), (width, height), maps)


def _rectified_extent(K: np.ndarray, dist: np.ndarray, size: tuple, rect_from_cam: np.ndarray,
                      step: int = 8) -> tuple[float, float, float, float]:
    """(x_min, x_max, y_min, y_max) of a photo's border (pixels every ``step``) in normalised
    coordinates of a rectified camera turned by ``rect_from_cam`` (3, 3); K (3, 3) without
    skew, dist (4,) OpenCV's."""
    w, h = size
    xs, ys = np.arange(0, w, step, dtype=float), np.arange(0, h, step, dtype=float)
    border = np.concatenate([np.c_[xs, np.zeros_like(xs)], np.c_[xs, np.full_like(xs, h - 1)],
                             np.c_[np.zeros_like(ys), ys], np.c_[np.full_like(ys, w - 1), ys]])
    n = cv2.undistortPoints(border.reshape(-1, 1, 2), K, dist).reshape(-1, 2)
    r = np.c_[n, np.ones(len(n))] @ rect_from_cam.T
    r = r[r[:, 2] > 1e-6]
    x, y = r[:, 0] / r[:, 2], r[:, 1] / r[:, 2]
    return float(x.min()), float(x.max()), float(y.min()), float(y.max())


def rectify_maps(K: np.ndarray, dist: tuple, rect_from_cam: np.ndarray, K_rect: np.ndarray,
                 size: tuple) -> tuple[np.ndarray, np.ndarray]:
    """(map_x, map_y), float32 (height, width): the photo pixel (K (3, 3) with skew, distortion
    ``dist`` (k1, k2)) seen at each pixel of a rectified camera K_rect (3, 3) turned by
    ``rect_from_cam`` (3, 3); ``OUTSIDE`` where the ray points away from the photo's camera."""
    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    rays = np.stack([u, v, np.ones_like(u)], -1) @ (rect_from_cam.T @ np.linalg.inv(K_rect)).T
    with np.errstate(divide="ignore", invalid="ignore"):
        x = rays[..., :2] / rays[..., 2:]
    r2 = np.sum(x**2, axis=-1, keepdims=True)
    xd = x * (1 + dist[0] * r2 + dist[1] * r2 * r2)
    mx = K[0, 0] * xd[..., 0] + K[0, 1] * xd[..., 1] + K[0, 2]
    my = K[1, 1] * xd[..., 1] + K[1, 2]
    behind = ~(rays[..., 2] > 0)
    mx[behind] = OUTSIDE
    my[behind] = OUTSIDE
    return mx.astype(np.float32), my.astype(np.float32)


def rectify_image(image: np.ndarray, maps: tuple, nearest: bool = False) -> np.ndarray:
    """``image`` (H, W[, C]) resampled through ``maps`` (:func:`rectify_maps`); zero outside."""
    return cv2.remap(image, maps[0], maps[1], cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


def _sgbm(left: np.ndarray, right: np.ndarray, first: int, count: int, settings: MatcherSettings,
          channels: int) -> cv2.StereoSGBM:
    b = settings.block
    return cv2.StereoSGBM.create(
        minDisparity=int(first), numDisparities=int(count), blockSize=b,
        P1=8 * channels * b * b, P2=32 * channels * b * b, disp12MaxDiff=-1,
        uniquenessRatio=settings.uniqueness, speckleWindowSize=settings.speckle_window,
        speckleRange=settings.speckle_range, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)


def checked_disparity(left: np.ndarray, right: np.ndarray, first: int, count: int,
                      settings: MatcherSettings) -> np.ndarray:
    """Disparities (H, W) float32 of the left image (x_left - x_right, pixels), NaN where SGBM
    found none or the right image's own matching (of the mirrored pair) disagrees by more than
    ``settings.lr_tolerance_px``. ``left``, ``right`` (H, W) uint8 rectified along the rows;
    disparities searched in [first, first + count), count a multiple of 16."""
    channels = 1 if left.ndim == 2 else left.shape[2]
    m = _sgbm(left, right, first, count, settings, channels)
    dl = m.compute(left, right).astype(np.float32) / 16.0
    # the right view's disparities: the same matcher on the mirrored pair, mirrored back
    dr = m.compute(np.ascontiguousarray(right[:, ::-1]), np.ascontiguousarray(left[:, ::-1]))
    dr = dr[:, ::-1].astype(np.float32) / 16.0
    invalid = dl < first
    h, w = dl.shape
    xr = np.round(np.arange(w)[None, :] - dl).astype(int)
    inside = (xr >= 0) & (xr < w) & ~invalid
    back = np.full_like(dl, np.nan)
    rows = np.broadcast_to(np.arange(h)[:, None], dl.shape)
    back[inside] = dr[rows[inside], xr[inside]]
    ok = inside & (back >= first) & (np.abs(back - dl) <= settings.lr_tolerance_px)
    return np.where(ok, dl, np.nan).astype(np.float32)


#: the coarse matching that finds the search range runs this many halvings below the images
RANGE_LEVELS = 2
#: the coarse search covers disparities up to this share of the (coarse) width
RANGE_WIDTH_SHARE = 0.6
#: share of the coarse disparities left out at either end of the range (on Herz-Jesu 1 % of
#: them are stray matches far off the facade's), and the margin added (a share of the range)
RANGE_PERCENTILE = 2.0
RANGE_MARGIN = 0.25


def disparity_range(left: np.ndarray, right: np.ndarray, settings: MatcherSettings,
                    offset: float = 0.0, keep: np.ndarray | None = None) -> tuple[int, int] | None:
    """(first, count) disparities worth searching on the rectified pair (H, W) uint8 whose
    points at infinity have disparity ``offset`` (every point in front of the cameras has more):
    a left-right checked matching at 1/2^RANGE_LEVELS of the size over RANGE_WIDTH_SHARE of the
    width above the offset, its central disparities (RANGE_PERCENTILE % cut at either end, over
    the pixels ``keep`` (H, W) bool) widened by RANGE_MARGIN and scaled back; count a multiple of
    16. None when the coarse matching finds under 0.5 % of the pixels (nothing to match)."""
    small_l, small_r = left, right
    for _ in range(RANGE_LEVELS):
        small_l, small_r = cv2.pyrDown(small_l), cv2.pyrDown(small_r)
    scale = 2**RANGE_LEVELS
    w = small_l.shape[1]
    count = 16 * max(1, int(np.ceil(RANGE_WIDTH_SHARE * w / 16)))
    coarse = MatcherSettings(block=5, speckle_window=settings.speckle_window // 16 + 4)
    d = checked_disparity(small_l, small_r, int(np.floor(offset / scale)), count, coarse)
    if keep is not None:  # off the photo (black in both) every disparity matches
        d[cv2.resize(keep.astype(np.uint8), (w, small_l.shape[0]), interpolation=cv2.INTER_AREA) == 0] = np.nan
    d = d[np.isfinite(d)]
    if d.size < 0.005 * small_l.size:
        return None
    lo, hi = np.percentile(d, [RANGE_PERCENTILE, 100 - RANGE_PERCENTILE])
    span = (hi - lo) * scale
    first = max(int(np.floor(offset)), int(np.floor(lo * scale - RANGE_MARGIN * span - 2 * scale)))
    last = int(np.ceil(hi * scale + RANGE_MARGIN * span + 2 * scale))
    return first, 16 * max(1, int(np.ceil((last - first) / 16)))


def depth_map(images: tuple, rect: Rectification, settings: MatcherSettings,
              mask: np.ndarray | None = None) -> tuple[DepthMap | None, dict]:
    """The depth map of the rectified pair ``rect`` from its two photos ``images`` (H, W, 3)
    BGR uint8 (left view first, as ``rect`` orders them); ``mask`` (H, W) bool, optional, the
    pixels of the left photo to keep. Returns (the map, or None when the pair has nothing to
    match; diagnostics: the disparities searched and the share of pixels matched)."""
    rect_l, rect_r = (rectify_image(im, mp) for im, mp in zip(images, rect.maps, strict=True))
    gray_l, gray_r = (cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in (rect_l, rect_r))
    h, w = images[0].shape[:2]
    mx, my = rect.maps[0]
    keep = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)
    if mask is not None:
        keep &= rectify_image(mask.astype(np.uint8), rect.maps[0], nearest=True) > 0
    window = 2 * settings.block + 1
    keep = cv2.erode(keep.astype(np.uint8), np.ones((window, window), np.uint8)) > 0  # off the photo's edge
    keep &= row_texture(gray_l, window) >= settings.texture_min
    search = disparity_range(gray_l, gray_r, settings, rect.disparity_offset, keep)
    if search is None:
        return None, {"matched_share": 0.0, "reason": "no_texture"}
    disp = checked_disparity(gray_l, gray_r, *search, settings) - rect.disparity_offset
    with np.errstate(divide="ignore", invalid="ignore"):
        depth = np.where(keep & (disp > 0), rect.focal_baseline / disp, np.nan).astype(np.float32)
    colors = np.ascontiguousarray(rect_l[..., ::-1])
    dm = DepthMap(depth, colors, rect.K, rect.R, rect.t, rect.focal_baseline, (rect.left, rect.right))
    return dm, {"search": [int(search[0]), int(search[0] + search[1])],
                "matched_share": float(np.isfinite(depth).sum() / max(1, keep.sum()))}
