"""recon's metric result against COLMAP's reconstruction of the same photos."""

from __future__ import annotations

import numpy as np


def similarity_from_points(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Umeyama: (s, Q, q) with dst ≈ s Q src + q, for points (N, 3) each (N >= 3)."""
    ms, md = src.mean(0), dst.mean(0)
    a, b = src - ms, dst - md
    U, S, Vt = np.linalg.svd(b.T @ a / len(src))
    D = np.eye(3)
    D[2, 2] = np.sign(np.linalg.det(U @ Vt))
    Q = U @ D @ Vt
    s = np.trace(np.diag(S) @ D) / np.mean(np.sum(a**2, axis=1))
    return float(s), Q, md - s * Q @ ms


def robust_similarity(src: np.ndarray, dst: np.ndarray, *, iterations: int = 10,
                      factor: float = 5.0) -> tuple[float, np.ndarray, np.ndarray, np.ndarray]:
    """Umeyama on the points that agree: (s, Q, q, inliers (N,) bool) with dst ≈ s Q src + q.

    The first round fits the points within ``factor`` times the median distance from the
    median point in both sets; each round refits on the points whose residual is under
    ``factor`` times the median one, so a few badly triangulated points (a track through the
    sky, a point near a camera's horizon) do not drag the alignment of thousands. Started from
    all points, one point a thousand times the scene's size away would shrink the first fit's
    scale to nothing, and the residuals of that fit could not tell it apart.
    ``src``, ``dst`` (N, 3), N >= 3.
    """
    def central(x):
        d = np.linalg.norm(x - np.median(x, axis=0), axis=1)
        return d <= factor * np.median(d)

    keep = central(src) & central(dst)
    if keep.sum() < 3:
        keep = np.ones(len(src), bool)
    for _ in range(iterations):
        s, Q, q = similarity_from_points(src[keep], dst[keep])
        r = np.linalg.norm(dst - (s * src @ Q.T + q), axis=1)
        new = r <= factor * np.median(r[keep])
        if new.sum() < 3 or np.array_equal(new, keep):
            break
        keep = new
    return s, Q, q, keep


def colmap_intrinsics(camera) -> tuple[np.ndarray, dict]:
    """K (3, 3) in OpenCV's pixel convention (COLMAP's principal point minus 0.5) and distortion."""
    K = np.array(camera.calibration_matrix(), float)
    K[0, 2] -= 0.5
    K[1, 2] -= 0.5
    names = list(camera.params_info.split(", ")) if hasattr(camera, "params_info") else []
    params = dict(zip(names, np.asarray(camera.params, float).tolist(), strict=False))
    dist = {k: v for k, v in params.items() if k.startswith(("k", "p"))}
    return K, {"model": camera.model.name if hasattr(camera.model, "name") else str(camera.model), **dist}


def compare_with_colmap(
    points: np.ndarray, rotations: np.ndarray, translations: np.ndarray, names: list[str],
    track_of: list[np.ndarray], colmap,
) -> dict:
    """Cameras and points of recon against a pycolmap.Reconstruction after a similarity alignment.

    Parameters
    ----------
    points : (N, 4) recon's metric points (one per track)
    rotations (M, 3, 3), translations (M, 3) : recon's cam_from_world
    names : (M,) image names in view order
    track_of : per view, keypoint index -> recon track id (-1 none)
    colmap : pycolmap.Reconstruction of the same database

    Returns
    -------
    dict with ``rotation_deg`` and ``center_rel`` per image registered by both (camera centre
    error over the RMS spread of the aligned points), ``point_rel_rmse`` (the aligned common
    tracks, same normalisation), ``num_common_points``, ``num_points_aligned`` (the common
    points :func:`robust_similarity` kept), ``scale`` of the alignment.
    """
    view = {n: m for m, n in enumerate(names)}
    ours, theirs = [], []
    for p in colmap.points3D.values():
        ids = set()
        for el in p.track.elements:
            im = colmap.images[el.image_id]
            m = view.get(im.name)
            if m is not None and el.point2D_idx < len(track_of[m]):
                ids.add(int(track_of[m][el.point2D_idx]))
        ids.discard(-1)
        if len(ids) == 1:
            t = ids.pop()
            X = points[t]
            if abs(X[3]) > 1e-12:
                ours.append(X[:3] / X[3])
                theirs.append(np.asarray(p.xyz, float))
    out = {"num_common_points": len(ours)}
    if len(ours) < 3:
        return out
    ours, theirs = np.array(ours), np.array(theirs)
    s, Q, q, agree = robust_similarity(ours, theirs)
    spread = float(np.sqrt(np.mean(np.sum((theirs[agree] - theirs[agree].mean(0)) ** 2, axis=1))))
    resid = theirs[agree] - (s * ours[agree] @ Q.T + q)
    out["point_rel_rmse"] = float(np.sqrt(np.mean(np.sum(resid**2, axis=1)))) / spread
    out["num_points_aligned"] = int(agree.sum())
    out["scale"] = s
    rot, cen, imgs = [], [], []
    R, t = rotations, translations
    for im in colmap.images.values():
        m = view.get(im.name)
        if m is None:
            continue
        T = im.cam_from_world()
        Rc, tc = np.asarray(T.rotation.matrix()), np.asarray(T.translation)
        Rr = R[m] @ Q.T  # recon camera in COLMAP's world
        dR = Rc @ Rr.T
        rot.append(float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))))
        Cr = s * Q @ (-R[m].T @ t[m]) + q
        Cc = -Rc.T @ tc
        cen.append(float(np.linalg.norm(Cr - Cc) / spread))
        imgs.append(im.name)
    out.update({"images": imgs, "rotation_deg": rot, "center_rel": cen})
    return out


def against_colmap(model, rec, track_of: list[np.ndarray] | None) -> tuple[dict, dict]:
    """COLMAP's ``model`` (a pycolmap.Reconstruction) summarised for report.json, and recon's
    result ``rec`` (the arrays of ``.work/reconstruction.npz``) compared with it
    (:func:`compare_with_colmap`; empty without ``track_of``, see :func:`track_of_keypoints`)."""
    model.update_point_3d_errors()
    Kc, dc = colmap_intrinsics(model.cameras[next(iter(model.cameras))])
    summary = {
        "K": Kc.tolist(), "distortion": dc, "num_images_registered": int(model.num_reg_images()),
        "num_points": int(model.num_points3D()),
        "reprojection_rms_px": float(model.compute_mean_reprojection_error()),
        "cameras": {im.name: np.asarray(im.cam_from_world().matrix()).tolist() for im in model.images.values()},
    }
    names = [str(n) for n in rec["names"]]
    comparison = ({} if track_of is None else
                  compare_with_colmap(rec["points"], rec["rotations"], rec["translations"], names, track_of, model))
    return summary, comparison


def track_of_keypoints(features, observations: np.ndarray, tol: float = 0.5) -> list[np.ndarray]:
    """Per view, keypoint index of ``features`` (a :class:`recon.photos.colmap_db.Features`) ->
    recon track id observed within ``tol`` px (-1 none). ``observations`` (M, N, 2) pixels."""
    from scipy.spatial import cKDTree

    out = []
    for m, kp in enumerate(features.keypoints):
        seen = np.flatnonzero(np.isfinite(observations[m, :, 0]))
        tof = -np.ones(len(kp), int)
        if len(seen) and len(kp):
            d, j = cKDTree(observations[m, seen]).query(kp, distance_upper_bound=tol)
            ok = np.isfinite(d)
            tof[ok] = seen[j[ok]]
        out.append(tof)
    return out
