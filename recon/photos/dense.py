"""Dense metric point cloud from the photos and recon's calibrated cameras (issue 23).

:func:`dense_cloud` is a function of the photos, K, the lens's distortion and the
cam_from_world poses (optionally masks), so that recon's own result and ground-truth cameras
go through the same code. Its steps, a module each:

- :mod:`recon.photos.view_pairs`: which views to match (baseline and viewing angle, a cap
  per view);
- :mod:`recon.photos.stereo`: per pair, undistortion and rectification, ``cv2.StereoSGBM``
  with a left-right check, depth;
- :mod:`recon.photos.fusion`: the depth maps confirmed by one another, Open3D's voxel
  down-sampling, outlier removal and normals; optionally a Poisson mesh.

Pairs are matched one at a time and their depth maps spooled to disk, so memory stays bounded
by two depth maps and the fused cloud whatever the number of pairs.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass

import numpy as np

from ..errors import ReconError

# the steps (OpenCV, Open3D) are imported where they run: the command line builds its options
# from this module without loading them


@dataclass(frozen=True, kw_only=True)
class DenseOptions:
    """``max_image_size``: photos whose longer side exceeds it (pixels) are reduced to it
    before matching (the depth maps' resolution, hence the time and the cloud's density);
    ``max_pairs_per_view``: the cap per view of :func:`~recon.photos.view_pairs.select_pairs`;
    ``voxel_footprints``: the down-sampling voxel in pixel footprints (the scene size one
    matched pixel covers at the typical depth); ``min_maps``: depth maps that must agree on a
    point (the point's own included)."""

    max_image_size: int = 800
    max_pairs_per_view: int = 2
    voxel_footprints: float = 1.0
    min_maps: int = 2


#: what ``--dense-mask`` can say: match everything, or only inside the labelled polygons
MASKS = ("none", "objects")


@dataclass(frozen=True, kw_only=True)
class DenseRequest:
    """What ``recon dense`` (and ``recon run --dense``) is asked for: the matching ``options``;
    ``mask`` one of :data:`MASKS` ("objects": only the pixels inside each photo's labelled
    polygons); ``mesh`` a Poisson mesh too (OUT/mesh.ply)."""

    options: DenseOptions = DenseOptions()
    mask: str = "none"
    mesh: bool = False

    def settings(self) -> str:
        """What, besides its inputs, makes the dense stage's result: one changed redoes it."""
        return f"{self.options} mask={self.mask} mesh={self.mesh}"


def object_masks(polygons: dict, names: list, size: tuple) -> list:
    """Per view (``names``) an (H, W) bool mask of the inside of its labelled polygons
    (``polygons`` {name: {"A": (V, 2), "B": (V, 2)}} pixels, as labels.json holds them) in
    photos of ``size`` (width, height). Raises ``ReconError`` for a view with none."""
    import cv2

    w, h = size
    out = []
    for n in names:
        polys = polygons.get(n, {})
        if not polys:
            raise ReconError("dense_no_mask", f"--dense-mask objects: {n} has no polygon in labels.json; outline "
                                              "the objects in every photo, or match the whole photos (--dense-mask none).")
        m = np.zeros((h, w), np.uint8)
        for xy in polys.values():
            cv2.fillPoly(m, [np.round(np.asarray(xy, float)).astype(np.int32)], 1)
        out.append(m > 0)
    return out


#: fewer points than this after fusion is no cloud
MIN_POINTS = 1000
#: a photo with a smaller share of textured pixels (:func:`texture_map`) has nothing to match
MIN_TEXTURE_SHARE = 0.02


def texture_map(image: np.ndarray, block: int = 7) -> np.ndarray:
    """(H, W) bool: the pixels of ``image`` (H, W, 3) BGR uint8 whose neighbourhood (``block``²)
    holds texture, a mean gradient of at least :data:`~recon.photos.stereo.TEXTURE_MIN` grey
    levels per pixel along the rows or the columns."""
    import cv2

    from .stereo import TEXTURE_MIN, row_texture

    gray = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    along = np.maximum(row_texture(gray, block), row_texture(np.ascontiguousarray(gray.T), block).T)
    return along >= TEXTURE_MIN


def scaled_intrinsics(K: np.ndarray, scale: float) -> np.ndarray:
    """K (3, 3) of the photos resized by ``scale`` (OpenCV's pixel centres: x' + ½ = s (x + ½))."""
    S = np.array([[scale, 0.0, (scale - 1) / 2], [0.0, scale, (scale - 1) / 2], [0.0, 0.0, 1.0]])
    return S @ K


def _reduced(images: list, K: np.ndarray, masks: list | None, max_size: int):
    """The photos (and masks) reduced so that their longer side is at most ``max_size``, their K
    and the scale."""
    import cv2

    h, w = images[0].shape[:2]
    s = min(1.0, max_size / max(w, h))
    if s == 1.0:
        return images, K, masks, 1.0
    size = (int(round(w * s)), int(round(h * s)))
    small = [cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in images]
    small_masks = None if masks is None else [
        cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0 for m in masks]
    return small, scaled_intrinsics(K, size[0] / w), small_masks, size[0] / w


def _check_inputs(images: list, K: np.ndarray, rotations: np.ndarray, translations: np.ndarray,
                  masks: list | None) -> None:
    M = len(images)
    if rotations.shape != (M, 3, 3) or translations.shape != (M, 3) or K.shape != (3, 3):
        raise ValueError(f"{len(images)=}, {rotations.shape=}, {translations.shape=}, {K.shape=} but expected "
                         "M images, (M, 3, 3), (M, 3) and (3, 3).")
    if masks is not None and len(masks) != M:
        raise ValueError(f"{len(masks)=} but expected one mask per image ({M}).")
    if M < 3:
        raise ReconError("dense_too_few_views", f"Dense matching needs 3 views or more (it keeps what two stereo "
                                                f"pairs agree on); this scene has {M}.")
    shares = [float(texture_map(im).mean()) for im in images]
    if max(shares) < MIN_TEXTURE_SHARE:
        raise ReconError(
            "dense_no_texture",
            f"The photos hold almost no texture to match (at most {100 * max(shares):.1f} % of the pixels of one "
            "photo): plain, uniformly lit surfaces give stereo matching nothing to go on. Photograph surfaces "
            "with print, grain or pattern, in focus.")


def dense_cloud(images: list, K: np.ndarray, dist: tuple, rotations: np.ndarray, translations: np.ndarray,
                masks: list | None = None, *, options: DenseOptions = DenseOptions(), workdir: str | None = None,
                progress=None) -> tuple["Cloud", dict]:
    """The dense cloud of M calibrated photos.

    Parameters
    ----------
    images : M photos (H, W, 3) BGR uint8 of one camera
    K : (3, 3) intrinsics; dist : OpenCV (k1, k2) of x_d = x_n (1 + k1 r² + k2 r⁴)
    rotations (M, 3, 3), translations (M, 3) : cam_from_world
    masks : optional M (H, W) bool, the pixels to reconstruct (e.g. the labelled objects)
    options : :class:`DenseOptions`
    workdir : folder for the depth maps while they wait for the fusion (default: a temporary one)
    progress : optional callable(str) told of each pair and depth map

    Returns
    -------
    (:class:`~recon.photos.fusion.Cloud` in the cameras' frame, diagnostics: pairs (view indices), per-pair matching,
    voxel size, image scale, seconds)

    Raises ReconError when there are fewer than 3 views, no texture, no stereo pair, or fewer
    than MIN_POINTS confirmed points.
    """
    from threadpoolctl import threadpool_limits

    # one BLAS thread: the products here are skinny, (N, 3) @ (3, 3) for millions of points,
    # which OpenBLAS splits over its threads for no gain; on a busy two-core machine their
    # waiting made one such product 30 times slower than on one thread
    with threadpool_limits(1, user_api="blas"):
        return _dense_cloud(images, K, dist, rotations, translations, masks, options, workdir, progress)


def _dense_cloud(images, K, dist, rotations, translations, masks, options, workdir, progress):
    from .fusion import DepthMapStore, FusionSettings, fuse
    from .stereo import depth_map, matcher_settings, rectification
    from .view_pairs import select_pairs

    t0 = time.perf_counter()
    rotations, translations = np.asarray(rotations, float), np.asarray(translations, float)
    _check_inputs(images, K, rotations, translations, masks)
    images, Ks, masks, scale = _reduced(images, K, masks, options.max_image_size)
    size = (images[0].shape[1], images[0].shape[0])
    selection = select_pairs(rotations, translations, max_per_view=options.max_pairs_per_view)
    settings = matcher_settings(size)
    footprint = float(np.median(selection.depths)) / Ks[0, 0]
    fusion = FusionSettings(voxel=options.voxel_footprints * footprint, min_maps=options.min_maps)
    pair_diag = []
    with tempfile.TemporaryDirectory(dir=workdir, prefix="depth-maps-") as spool:
        store = DepthMapStore(spool)
        for k, (a, b) in enumerate(selection.pairs):
            t = time.perf_counter()
            rect = rectification(Ks, dist, size, ((rotations[a], translations[a]), (rotations[b], translations[b])),
                                 (a, b))
            if rect is None:
                dm, diag = None, {"matched_share": 0.0, "reason": "rectification_stretched"}
            else:
                dm, diag = depth_map((images[rect.left], images[rect.right]), rect, settings,
                                     None if masks is None else masks[rect.left])
                a, b = rect.left, rect.right
            if dm is not None:
                store.add(dm)
            diag.update(views=[int(a), int(b)], triangulation_deg=float(selection.triangulation_deg[k]),
                        seconds=time.perf_counter() - t)
            pair_diag.append(diag)
            if progress:
                progress(f"dense: pair {k + 1}/{len(selection.pairs)} (views {a + 1}, {b + 1}): " + (
                    f"{100 * diag['matched_share']:.0f} % of the pixels matched" if dm is not None else
                    f"left out ({diag['reason']})") + f" in {diag['seconds']:.1f} s")
        if len(store) < options.min_maps:
            raise ReconError("dense_no_texture", f"Only {len(store)} of {len(selection.pairs)} stereo pairs found "
                                                 "anything to match: the photos hold too little texture.")
        cloud = fuse(store, fusion, progress)
    if len(cloud.points) < MIN_POINTS:
        raise ReconError(
            "dense_too_few_points",
            f"Only {len(cloud.points)} points were seen alike by {options.min_maps} depth maps: too little texture, "
            "or cameras that do not fit the photos (a wrong calibration).")
    diagnostics = {"pairs": selection.pairs.tolist(), "matching": pair_diag, "voxel_size": fusion.voxel,
                   "image_scale": scale, "matched_size": list(size), "block_size": settings.block,
                   "fusion": cloud.diagnostics, "seconds": time.perf_counter() - t0}
    return cloud, diagnostics


def write_cloud(path: str, cloud) -> None:
    """``cloud`` (:class:`~recon.photos.fusion.Cloud`) as a binary PLY (points, normals,
    colours) with Open3D."""
    import open3d as o3d

    from .fusion import open3d_cloud

    if not o3d.io.write_point_cloud(path, open3d_cloud(cloud.points, cloud.colors, cloud.normals)):
        raise OSError(f"Open3D could not write {path}")


def write_mesh(path: str, mesh) -> None:
    """An open3d.geometry.TriangleMesh as a binary PLY."""
    import open3d as o3d

    if not o3d.io.write_triangle_mesh(path, mesh):
        raise OSError(f"Open3D could not write {path}")
