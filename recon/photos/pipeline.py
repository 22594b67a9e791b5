"""`recon run`: photos and labels → metric point cloud, K, COLMAP comparison, exports."""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import tempfile
import time

import numpy as np

from ..errors import ReconError
from ..stratify import stratified_reconstruction
from .labels import load_labels

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
SUPPORTED_SCENARIOS = ("similar", "affine")


def list_images(image_dir: str) -> tuple[list[str], list[np.ndarray], tuple[int, int]]:
    """Sorted image names, the images (BGR) and their common size; refuses bad folders."""
    import cv2

    if not os.path.isdir(image_dir):
        raise ReconError("missing_images", f"{image_dir} is not a folder of photos.")
    names = sorted(n for n in os.listdir(image_dir) if n.lower().endswith(IMAGE_EXTENSIONS))
    if len(names) < 2:
        raise ReconError("too_few_images", f"{image_dir} holds {len(names)} image(s); recon needs at least 2.")
    images, size = [], None
    for n in names:
        img = cv2.imread(os.path.join(image_dir, n), cv2.IMREAD_COLOR)
        if img is None:
            raise ReconError("bad_image", f"{n} cannot be read as an image (corrupt or not an image file).")
        s = (img.shape[1], img.shape[0])
        if size is not None and s != size:
            raise ReconError(
                "mixed_image_sizes",
                f"{n} is {s[0]}×{s[1]} but {names[0]} is {size[0]}×{size[1]}: one fixed-zoom camera, one size.",
            )
        size = s
        images.append(img)
    return names, images, size


def _manual_pairs(labels, names, observations):
    """Append each manual pair's two points as new tracks; return observations and their pairs."""
    view = {n: m for m, n in enumerate(names)}
    cols, pairs = [], []
    N = observations.shape[1]
    for a_clicks, b_clicks in labels.pairs:
        new = []
        for clicks in (a_clicks, b_clicks):
            col = np.full((len(names), 2), np.nan)
            for name, xy in clicks.items():
                if name not in view:
                    raise ReconError("bad_labels", f"labels.json: a manual pair names image {name!r}, not in images/.")
                col[view[name]] = xy
            new.append(N + len(cols))
            cols.append(col)
        pairs.append(new)
    if not cols:
        return observations, np.zeros((0, 2), int)
    return np.concatenate([observations, np.stack(cols, axis=1)], axis=1), np.array(pairs, int)


def _stage(n: int, total: int, name: str) -> None:
    print(f"[{n}/{total}] {name} ...", file=sys.stderr, flush=True)


def run(
    image_dir: str, labels_path: str, out: str, *, colmap: bool = True,
    camera_model: str = "SIMPLE_RADIAL", intrinsics: str | None = None, verbose: bool = False,
    ground_truth: str | None = None,
) -> dict:
    """The whole pipeline; writes OUT/points.ply, model/, model_text/, colmap/, report.json.

    Everything is written into a temporary folder beside OUT and moved into place at the end:
    on any error nothing is left half-written.

    Returns
    -------
    the report dict (also OUT/report.json)
    """
    from .colmap_db import extract_and_match, read_features
    from .compare import colmap_intrinsics, compare_with_colmap
    from .export import opencv_distortion, point_colors, to_colmap_model, write_ply
    from .pairs import correspondences_from_polygons, split_cross_object_matches
    from .reference import colmap_reconstruction
    from .tracks import build_tracks

    t_all = time.perf_counter()
    timings = {}
    names, images, size = list_images(image_dir)
    labels = load_labels(labels_path, {n: size for n in names})
    if labels.scenario not in SUPPORTED_SCENARIOS:
        raise ReconError(
            "unsupported_scenario",
            f"recon run handles the scenarios {SUPPORTED_SCENARIOS} so far; {labels.scenario!r} works "
            "through the library (recon.stratified_reconstruction) with your own correspondences.",
        )
    parent = os.path.dirname(os.path.abspath(out)) or "."
    os.makedirs(parent, exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=".recon-", dir=parent)
    total = 6 if colmap else 5
    try:
        _stage(1, total, "features and matches (COLMAP SIFT)")
        t = time.perf_counter()
        db = os.path.join(tmp, "database.db")
        extract_and_match(image_dir, db, camera_model=camera_model, verbose=verbose)
        features = read_features(db, names)
        timings["features"] = time.perf_counter() - t

        _stage(2, total, "tracks and A/B correspondences")
        t = time.perf_counter()
        scene_features, cross = split_cross_object_matches(features, labels)
        tracks = build_tracks(scene_features)
        corr = correspondences_from_polygons(scene_features, tracks, labels, cross_matches=cross)
        obs, manual = _manual_pairs(labels, names, tracks.observations)
        corr = np.vstack([corr, manual])
        timings["tracks"] = time.perf_counter() - t
        if len(corr) < 5:
            raise ReconError(
                "too_few_correspondences",
                f"Only {len(corr)} point pairs were found between objects A and B; outline both objects in "
                "more images, photograph them with more texture, or click manual pairs.",
            )

        _stage(3, total, f"stratified reconstruction ({tracks.observations.shape[1]} tracks, {len(corr)} pairs)")
        t = time.perf_counter()
        model = intrinsics or ("general" if len(names) >= 3 else "square_pixels")
        res = stratified_reconstruction(
            obs, corr, intrinsics=model, rng=0, huber=2.0, refine_radial=True, distortion=True,
            image_size=size, max_outlier_fraction=0.05, reject_outliers=True,
        )
        timings["reconstruct"] = time.perf_counter() - t
        d = res.diagnostics["distortion"]
        k1, k2 = opencv_distortion(res.K, size, d["projective_lambda"], d["center_px"], d["radius_scale_px"], d["metric_k1"])

        report = {
            "scenario": labels.scenario,
            "intrinsics_model": model,
            "K": res.K.tolist(),
            "distortion": {"model": "OPENCV (k1, k2), fitted to recon's model", "k1": k1, "k2": k2, **d},
            "principal_point": res.K[:2, 2].tolist(),
            "num_images_used": len(names),
            "num_points": int(res.points.shape[0]),
            "num_correspondences": int(len(corr)),
            "num_correspondences_used": int(res.affine.inliers.sum()),
            "scale_gauge": res.diagnostics["scale_gauge"],
            "reprojection_rms_px": res.diagnostics["metric"]["rms_px"],
            "diagnostics": res.diagnostics,
        }

        step = 4
        if colmap:
            _stage(step, total, "COLMAP's own reconstruction (reference)")
            # COLMAP's own pipeline, defaults and its own database: the fair reference (and the
            # time recon is measured against)
            t = time.perf_counter()
            ref_db = os.path.join(tmp, "colmap_database.db")
            extract_and_match(image_dir, ref_db, camera_model=camera_model, verbose=verbose, multiple_models=False)
            ref = colmap_reconstruction(ref_db, image_dir, os.path.join(tmp, "colmap"), verbose=verbose)
            timings["colmap"] = time.perf_counter() - t
            ref_features = read_features(ref_db, names)
            Kc, dc = colmap_intrinsics(ref.cameras[next(iter(ref.cameras))])
            ref.update_point_3d_errors()
            report["colmap"] = {
                "K": Kc.tolist(), "distortion": dc, "num_images_registered": int(ref.num_reg_images()),
                "num_points": int(ref.num_points3D()),
                "reprojection_rms_px": float(ref.compute_mean_reprojection_error()),
            }
            t = time.perf_counter()
            # COLMAP's keypoints are its own (same SIFT, same images): map them to recon's tracks
            # by position.
            track_of = _track_of_keypoints(ref_features, tracks)
            report["comparison"] = compare_with_colmap(res, names, track_of, ref)
            timings["compare"] = time.perf_counter() - t
            step += 1

        _stage(step, total, "exports (PLY, COLMAP model, report)")
        t = time.perf_counter()
        colors = point_colors(images, obs)
        fin = np.abs(res.points[:, 3]) > 1e-12
        write_ply(os.path.join(tmp, "points.ply"), res.points[fin, :3] / res.points[fin, 3:], colors[fin])
        rec = to_colmap_model(res, names, size, obs, colors, (k1, k2))
        for sub, binary in (("model", True), ("model_text", False)):
            os.makedirs(os.path.join(tmp, sub))
            (rec.write if binary else rec.write_text)(os.path.join(tmp, sub))
        timings["export"] = time.perf_counter() - t
        timings["total"] = time.perf_counter() - t_all
        report["timings"] = timings
        gt_path = ground_truth or os.path.join(os.path.dirname(os.path.abspath(labels_path)), "ground_truth.json")
        if os.path.exists(gt_path):
            report["ground_truth"] = _against_ground_truth(
                gt_path, report, names, res, ref if colmap else None
            )
        for f in (db, os.path.join(tmp, "colmap_database.db")):
            if os.path.exists(f):
                os.remove(f)
        with open(os.path.join(tmp, "report.json"), "w") as f:
            json.dump(report, f, indent=2)
        _move_into_place(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return report


def _track_of_keypoints(features, tracks, tol: float = 0.5) -> list[np.ndarray]:
    """Per view, keypoint index of ``features`` -> recon track id whose observation is within
    ``tol`` px (-1 none)."""
    from scipy.spatial import cKDTree

    out = []
    for m, kp in enumerate(features.keypoints):
        seen = np.flatnonzero(np.isfinite(tracks.observations[m, :, 0]))
        tof = -np.ones(len(kp), int)
        if len(seen) and len(kp):
            d, j = cKDTree(tracks.observations[m, seen]).query(kp, distance_upper_bound=tol)
            ok = np.isfinite(d)
            tof[ok] = seen[j[ok]]
        out.append(tof)
    return out


def _against_ground_truth(path: str, report: dict, names, res, colmap_rec) -> dict:
    """K, principal point and camera centres of recon (and COLMAP) against ground_truth.json.

    Camera centre errors are after a similarity alignment of the centres, over the RMS spread of
    the true centres.
    """
    from .compare import similarity_from_points

    with open(path) as f:
        gt = json.load(f)
    K = np.array(gt["K"])
    C_true = {c["name"]: -np.array(c["cam_from_world_R"]).T @ np.array(c["cam_from_world_t"]) for c in gt["cameras"]}
    out = {"K": gt["K"], "distortion": gt.get("distortion")}
    centres = {"recon": {n: -res.metric.rotations[m].T @ res.metric.translations[m] for m, n in enumerate(names)}}
    Ks = {"recon": np.array(report["K"])}
    if colmap_rec is not None:
        Ks["colmap"] = np.array(report["colmap"]["K"])
        centres["colmap"] = {
            im.name: -np.asarray(im.cam_from_world().rotation.matrix()).T @ np.asarray(im.cam_from_world().translation)
            for im in colmap_rec.images.values()
        }
    for who, Kx in Ks.items():
        entry = {
            "focal_rel_error": float(abs(0.5 * (Kx[0, 0] + Kx[1, 1]) / (0.5 * (K[0, 0] + K[1, 1])) - 1)),
            "principal_point_error_px": float(np.linalg.norm(Kx[:2, 2] - K[:2, 2])),
        }
        common = [n for n in names if n in centres[who] and n in C_true]
        if len(common) >= 3:
            A = np.array([centres[who][n] for n in common])
            B = np.array([C_true[n] for n in common])
            s, Q, q = similarity_from_points(A, B)
            spread = np.sqrt(np.mean(np.sum((B - B.mean(0)) ** 2, axis=1)))
            entry["camera_center_rel_error"] = (np.linalg.norm(s * A @ Q.T + q - B, axis=1) / spread).tolist()
        out[who] = entry
    if gt.get("distortion") and "k1" in gt["distortion"]:
        out["recon"]["k1_rel_error"] = float(abs(report["distortion"]["k1"] / gt["distortion"]["k1"] - 1))
    return out


def _move_into_place(tmp: str, out: str) -> None:
    old = None
    if os.path.exists(out):
        old = out + ".old-" + str(os.getpid())
        os.replace(out, old)
    os.replace(tmp, out)
    if old:
        shutil.rmtree(old, ignore_errors=True)
