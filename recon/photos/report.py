"""report.json: what a run found, its diagnostics, COLMAP's comparison, the ground truth where known.

The keys are a contract (scripts, the tests and users read them); add, never rename. The
page report.html (:mod:`recon.photos.report_html`) is drawn from the same dict.
"""

from __future__ import annotations

import json

import numpy as np

from .export import ExportedModel

#: report.json's ``K_std`` is the metric adjustment's 1 σ of K times this. The adjustment's σ
#: (kept as ``K_std_adjustment``) assumes that the keypoints' errors are independent from point
#: to point; in photos they are not quite (one print rendered, filtered and compressed the same
#: way on every face), and on rendered scenes with a known K its errors over that σ have an RMS
#: of 1.39 (the 44 correct scenes of seeds 0-63 of ``scripts/bench_robustness.py``: 81 % of
#: |error| / σ within 1.96, not 95 %). Over 1.4 times it they have an RMS of 0.99 there (98 %
#: within 1.96), 0.90 (98 %) on the 39 correct scenes of four holdout ranges run before, and
#: 0.98 (95 %) on the 39 of a new holdout of 64 scenes run with it (README).
PHOTO_SIGMA_FACTOR = 1.4


def report_json(rec, model: ExportedModel, comparison: dict | None = None) -> dict:
    """report.json of ``rec`` (the arrays of ``.work/reconstruction.npz``) as exported in
    ``model``, with the COLMAP ``comparison`` (``.work/comparison.json``) when there is one;
    the caller adds ``timings`` and ``ground_truth``."""
    diagnostics = json.loads(str(rec["diagnostics"]))
    d = diagnostics["distortion"]
    k1, k2 = model.distortion
    K = rec["K"]
    report = {
        "scenario": str(rec["scenario"]),
        "intrinsics_model": str(rec["intrinsics_model"]),
        "K": K.tolist(),
        "distortion": {"model": "OPENCV (k1, k2)" + ("" if d.get("metric_on_raw_pixels") else ", fitted to recon's model"),
                       "k1": k1, "k2": k2, **{k: v for k, v in d.items() if k != "model"}, "recon_model": d["model"]},
        "principal_point": K[:2, 2].tolist(),
        "principal_point_fixed": diagnostics["metric"].get("principal_point_fixed"),  # None: estimated
        "num_images_used": len(model.names),
        "num_points": int(model.keep.sum()),
        "num_points_reconstructed": int(rec["points"].shape[0]),
        "num_observations_used": int(model.used[:, model.keep].sum()),
        "num_correspondences": int(len(rec["correspondences"])),
        "num_correspondences_used": int(rec["inliers"].sum()),
        "scale_gauge": diagnostics["scale_gauge"],
        "reprojection_rms_px": diagnostics["metric"]["rms_px"],
        "diagnostics": diagnostics,
    }
    if "intrinsics_std" in diagnostics["metric"]:  # the precision the images allow (1 σ)
        report["K_std"] = calibrated_std(diagnostics["metric"]["intrinsics_std"])
        report["K_std_adjustment"] = diagnostics["metric"]["intrinsics_std"]
        report["K_std_factor"] = PHOTO_SIGMA_FACTOR
    if "self_check" in diagnostics:  # every check, passed or not (recon.selfcheck)
        report["self_check"] = diagnostics["self_check"]
    if diagnostics.get("warnings"):
        report["warnings"] = diagnostics["warnings"]
    if comparison:
        report.update(comparison)
    return report


def calibrated_std(adjustment_std: dict) -> dict:
    """report.json's ``K_std`` from the metric adjustment's 1 σ {parameter: σ} of K
    (``diagnostics.metric.intrinsics_std``): each times ``PHOTO_SIGMA_FACTOR``."""
    return {k: PHOTO_SIGMA_FACTOR * float(v) for k, v in adjustment_std.items()}


def against_ground_truth(path: str, report: dict, names, rotations, translations) -> dict:
    """K, principal point, camera centres and rotations of recon (and COLMAP) against
    ground_truth.json.

    Camera centre errors are after a similarity alignment of the centres, over the RMS spread of
    the true centres; rotation errors (degrees) after the rotation that best aligns the two
    worlds (the chordal mean of R_trueᵀ R over the views), so that they do not depend on how
    well the centres fix the alignment (a camera walking along a line leaves its roll free).
    ``names`` (M,) recon's views; ``rotations`` (M, 3, 3), ``translations`` (M, 3) recon's
    cam_from_world.
    """
    with open(path) as f:
        gt = json.load(f)
    K = np.array(gt["K"])
    C_true = {c["name"]: -np.array(c["cam_from_world_R"]).T @ np.array(c["cam_from_world_t"]) for c in gt["cameras"]}
    R_true = {c["name"]: np.array(c["cam_from_world_R"]) for c in gt["cameras"]}
    out = {"K": gt["K"], "distortion": gt.get("distortion")}
    Ks, centres, Rs = _cameras_of_each(report, names, rotations, translations)
    for who, Kx in Ks.items():
        out[who] = _errors_of(Kx, centres[who], K, C_true, names)
        out[who].update(_rotation_errors(Rs[who], R_true, names))
    std = report.get("K_std")
    if std and std["u0"] > 0 and std["v0"] > 0:
        out["recon"].update(_errors_in_sigma(Ks["recon"], K, std))
    if gt.get("distortion") and "k1" in gt["distortion"]:
        k1_true = float(gt["distortion"]["k1"])
        out["recon"]["k1_abs_error"] = float(abs(report["distortion"]["k1"] - k1_true))
        if k1_true != 0.0:
            out["recon"]["k1_rel_error"] = float(abs(report["distortion"]["k1"] / k1_true - 1))
    return out


def _cameras_of_each(report: dict, names, rotations, translations) -> tuple[dict, dict, dict]:
    """{who: K (3, 3)}, {who: {image: camera centre (3,)}} and {who: {image: cam_from_world
    rotation (3, 3)}} of recon and of the COLMAP references in ``report``."""
    centres = {"recon": {n: -rotations[m].T @ translations[m] for m, n in enumerate(names)}}
    Rs = {"recon": {n: np.asarray(rotations[m]) for m, n in enumerate(names)}}
    Ks = {"recon": np.array(report["K"])}
    for who in ("colmap", "colmap_pp_refined"):
        if "K" in report.get(who, {}):  # not when COLMAP's reference failed ({"error": ...})
            Ks[who] = np.array(report[who]["K"])
            centres[who], Rs[who] = {}, {}
            for name, P in report[who].get("cameras", {}).items():
                P = np.array(P)
                centres[who][name] = -P[:, :3].T @ P[:, 3]
                Rs[who][name] = P[:, :3]
    return Ks, centres, Rs


def _rotation_errors(R: dict, R_true: dict, names) -> dict:
    """{"rotation_error_deg": [per common view]} of rotations R {image: (3, 3)} against R_true,
    after the best rotation between the worlds; empty with fewer than two common views."""
    from ..linalg import nearest_rotation

    common = [n for n in names if n in R and n in R_true]
    if len(common) < 2:
        return {}
    G = [R_true[n].T @ R[n] for n in common]  # true world from this world, per view
    mean = nearest_rotation(sum(G))
    cos = [(np.trace(g.T @ mean) - 1) / 2 for g in G]
    return {"rotation_error_deg": [float(np.degrees(np.arccos(np.clip(c, -1, 1)))) for c in cos]}


def _errors_of(Kx: np.ndarray, centres: dict, K: np.ndarray, C_true: dict, names) -> dict:
    """Focal, principal point and (with three common views or more) camera centre errors of
    one reconstruction (K ``Kx``, ``centres`` {image: (3,)}) against the truth (``K``,
    ``C_true``)."""
    from .compare import similarity_from_points

    entry = {
        "focal_rel_error": float(abs(0.5 * (Kx[0, 0] + Kx[1, 1]) / (0.5 * (K[0, 0] + K[1, 1])) - 1)),
        "principal_point_error_px": float(np.linalg.norm(Kx[:2, 2] - K[:2, 2])),
    }
    common = [n for n in names if n in centres and n in C_true]
    if len(common) >= 3:
        A = np.array([centres[n] for n in common])
        B = np.array([C_true[n] for n in common])
        s, Q, q = similarity_from_points(A, B)
        spread = np.sqrt(np.mean(np.sum((B - B.mean(0)) ** 2, axis=1)))
        entry["camera_center_rel_error"] = (np.linalg.norm(s * A @ Q.T + q - B, axis=1) / spread).tolist()
    return entry


def _errors_in_sigma(Kr: np.ndarray, K: np.ndarray, std: dict) -> dict:
    """recon's principal point and focal errors in units of its own 1 σ (``std``, the
    ``K_std`` of report.json)."""
    out = {}
    du, dv = (Kr[:2, 2] - K[:2, 2]) / np.array([std["u0"], std["v0"]])
    out["principal_point_error_sigma"] = float(np.hypot(du, dv))
    f_std = 0.5 * (std["fu"] + std["fv"])  # exact for square pixels (one f); fu, fv correlate otherwise
    if f_std > 0:
        out["focal_error_sigma"] = float(abs(0.5 * (Kr[0, 0] + Kr[1, 1] - K[0, 0] - K[1, 1])) / f_std)
    return out
