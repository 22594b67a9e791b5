"""report.html: a self-contained page (no network) of one `recon run`.

The images with the labelled objects and the pairs used, K and distortion of recon next to
COLMAP's (and the ground truth where known), the comparison, a rotatable 3-D view of the metric
points and cameras (plotly, its JavaScript embedded), each stratum's diagnostics, and timings.
"""

from __future__ import annotations

import base64
import html
import json
from dataclasses import dataclass

import numpy as np


#: the reconstructions a report compares, as the tables name them
WHO = {"recon": "recon", "colmap": "COLMAP", "colmap_pp_refined": "COLMAP, principal point refined"}


def _table(rows: list[list], header: list[str], cls: str = "") -> str:
    head = "".join(f"<th>{html.escape(str(h))}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(str(c))}</td>" for c in r) + "</tr>" for r in rows)
    return f'<table class="{cls}"><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table>'


def _fmt(x, nd=2):
    if x is None:
        return "–"
    if isinstance(x, float):
        return f"{x:.{nd}f}"
    return str(x)


#: BGR colours of the vanishing directions 1..3 on the thumbnails (yellow, magenta, cyan)
DIRECTION_COLOURS = ((0, 215, 255), (200, 60, 220), (230, 200, 0))


def _vanishing_marks(im: np.ndarray, points: list, scale: float) -> None:
    """Draw each direction's vanishing point (pixels (2,) of the full image, None or NaN where an
    image has none) onto the thumbnail ``im`` (scaled by ``scale``) in its colour: a ringed dot
    with its number where it falls inside, else an arrow at the border pointing towards it, with
    its number and how far out it is (px of the full image)."""
    import cv2

    h, w = im.shape[:2]
    c = np.array([w / 2.0, h / 2.0])
    for k, (v, colour) in enumerate(zip(points, DIRECTION_COLOURS)):
        if v is None or not np.all(np.isfinite(v)):
            continue
        p = np.asarray(v, float) * scale
        if 0 <= p[0] < w and 0 <= p[1] < h:
            cv2.circle(im, (int(p[0]), int(p[1])), 6, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.circle(im, (int(p[0]), int(p[1])), 6, colour, 2, cv2.LINE_AA)
            cv2.putText(im, str(k + 1), (int(p[0]) + 8, int(p[1]) - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1,
                        cv2.LINE_AA)
            continue
        u = (p - c) / np.linalg.norm(p - c)
        margin = 14.0
        t = min((w / 2 - margin) / max(abs(u[0]), 1e-12), (h / 2 - margin) / max(abs(u[1]), 1e-12))
        tip = c + t * u
        tail = tip - 40.0 * u
        cv2.arrowedLine(im, (int(tail[0]), int(tail[1])), (int(tip[0]), int(tip[1])), colour, 2, cv2.LINE_AA,
                        tipLength=0.3)
        away = np.linalg.norm(p - c) / scale
        text = f"{k + 1}: {away:,.0f} px"
        org = tail - 40.0 * u + np.array([-30.0, 4.0])
        org = np.clip(org, [2, 12], [w - 90, h - 4])
        cv2.putText(im, text, (int(org[0]), int(org[1])), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)


def _thumbnail(img: np.ndarray, polygons: dict, pair_lines: list, width: int = 480,
               segments: list | None = None, vanishing: list | None = None) -> str:
    """JPEG data URL of an image with polygon A (red), B (blue), pair lines (green), the
    vanishing directions' segments [(S_k, 4) px per direction] in ``DIRECTION_COLOURS`` and
    their ``vanishing`` points [(2,) px or None per direction] (:func:`_vanishing_marks`)."""
    import cv2

    s = width / img.shape[1]
    im = cv2.resize(img, (width, int(round(img.shape[0] * s))), interpolation=cv2.INTER_AREA)
    for name, colour in (("A", (40, 40, 230)), ("B", (230, 90, 30))):
        if name in polygons:
            cv2.polylines(im, [np.int32(np.asarray(polygons[name]) * s)], True, colour, 2, cv2.LINE_AA)
    for a, b in pair_lines:
        cv2.line(im, tuple(int(v) for v in np.asarray(a) * s), tuple(int(v) for v in np.asarray(b) * s),
                 (60, 200, 60), 1, cv2.LINE_AA)
    for segs, colour in zip(segments or [], DIRECTION_COLOURS):
        for x1, y1, x2, y2 in np.asarray(segs, float).reshape(-1, 4) * s:
            cv2.line(im, (int(x1), int(y1)), (int(x2), int(y2)), colour, 1, cv2.LINE_AA)
    _vanishing_marks(im, vanishing or [], s)
    ok, buf = cv2.imencode(".jpg", im, [cv2.IMWRITE_JPEG_QUALITY, 85])
    return "data:image/jpeg;base64," + base64.b64encode(buf.tobytes()).decode()


def _scene_3d(points: np.ndarray, colors: np.ndarray, centers: np.ndarray, names: list[str],
              max_points: int = 20000, dense: tuple | None = None) -> str:
    """The plotly 3-D view (an HTML fragment with plotly.js inlined). The figure is given to
    plotly as a plain dict without validation: building graph objects costs more than the page.
    ``dense`` (points (K, 3), colours (K, 3) uint8), already down-sampled, is drawn too, the
    sparse points then left to the legend."""
    import plotly.io as pio

    rng = np.random.default_rng(0)
    idx = np.arange(len(points)) if len(points) <= max_points else rng.choice(len(points), max_points, replace=False)
    P, C = points[idx], colors[idx]
    lo, hi = np.percentile(P, 2, axis=0), np.percentile(P, 98, axis=0)
    lo, hi = np.minimum(lo, centers.min(0)), np.maximum(hi, centers.max(0))
    dense_trace = []
    if dense is not None and len(dense[0]):
        D, DC = dense
        dense_trace = [{"type": "scatter3d", "x": D[:, 0].tolist(), "y": D[:, 1].tolist(), "z": D[:, 2].tolist(),
                        "mode": "markers", "name": "dense points",
                        "marker": {"size": 1.2, "color": [f"rgb({r},{g},{b})" for r, g, b in DC]}}]
    fig = {
        "data": [
            *dense_trace,
            {"type": "scatter3d", "x": P[:, 0].tolist(), "y": P[:, 1].tolist(), "z": P[:, 2].tolist(),
             "mode": "markers", "name": "points", **({"visible": "legendonly"} if dense_trace else {}),
             "marker": {"size": 1.5, "color": [f"rgb({r},{g},{b})" for r, g, b in C]}},
            {"type": "scatter3d", "x": centers[:, 0].tolist(), "y": centers[:, 1].tolist(),
             "z": centers[:, 2].tolist(), "mode": "markers+text", "name": "cameras", "text": list(names),
             "marker": {"size": 5, "color": "black", "symbol": "diamond"}},
        ],
        "layout": {
            "height": 560, "margin": {"l": 0, "r": 0, "t": 0, "b": 0},
            "scene": {"aspectmode": "data", "xaxis": {"range": [lo[0], hi[0]]}, "yaxis": {"range": [lo[1], hi[1]]},
                      "zaxis": {"range": [lo[2], hi[2]]}},
        },
    }
    return pio.to_html(fig, include_plotlyjs=True, full_html=False, div_id="scene3d", validate=False)


@dataclass(frozen=True)
class PageScene:
    """What the page draws besides report.json: ``images`` BGR (H, W, 3), one per view ``names``
    (M,); ``observations`` (M, N, 2) the reconstruction's observations and ``pairs_used`` (P, 2)
    the A/B pairs it kept (drawn on the thumbnails); ``points`` (N', 4) and ``colors`` (N', 3)
    uint8 the exported points; ``rotations`` (M, 3, 3), ``translations`` (M, 3) cam_from_world;
    ``dense`` (points (K, 3), colours (K, 3) uint8) a down-sampling of the dense cloud, or None."""

    images: list
    names: list
    observations: np.ndarray
    pairs_used: np.ndarray
    points: np.ndarray
    colors: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    dense: tuple | None = None


def write_report_html(path: str, report: dict, labels, scene: PageScene) -> None:
    """Write report.html (see the module docstring) of ``report`` (report.json as a dict), the
    run's ``labels`` and ``scene``."""
    gt = report.get("ground_truth")
    gt_html = _ground_truth_table(gt) if gt else ""
    centers = -np.einsum("mji,mj->mi", scene.rotations, scene.translations)
    fin = np.abs(scene.points[:, 3]) > 1e-12
    page = _PAGE.format(
        scenario=html.escape(report["scenario"]), intrinsics_model=html.escape(report["intrinsics_model"]),
        num_images_used=report["num_images_used"], num_points=report["num_points"],
        num_correspondences_used=report["num_correspondences_used"],
        num_correspondences=report["num_correspondences"], rms=f"{report['reprojection_rms_px']:.3f}",
        scale_gauge=html.escape(report["scale_gauge"]), k_table=_camera_table(report),
        ground_truth="<h2>Against the ground truth</h2>" + gt_html if gt_html else "",
        comparison=_comparison(report.get("comparison", {}), report.get("colmap", {}).get("error")),
        self_check=_self_check(report), warnings=_warnings(report),
        scene=_scene_3d(scene.points[fin, :3] / scene.points[fin, 3:], scene.colors[fin], centers, scene.names,
                        dense=scene.dense),
        dense=_dense(report["dense"], 0 if scene.dense is None else len(scene.dense[0])) if "dense" in report else "",
        thumbnails=(_VANISHING_NOTE if report.get("scenario") == "vanishing" else "")
        + "".join(_thumbnails(report, labels, scene)), strata=_strata(report["diagnostics"]),
        timings=_table([[k, _fmt(v, 2)] for k, v in report.get("timings", {}).items()], ["stage", "seconds"]),
        data=html.escape(json.dumps({k: report[k] for k in ("K", "distortion")})),
    )
    with open(path, "w") as f:
        f.write(page)


def _dense(d: dict, shown: int) -> str:
    """The dense stage's summary (report.json's "dense") as a paragraph, and a table of its
    accuracy against the ground truth when known."""
    text = (f"<p>Dense cloud (dense.ply{', mesh.ply' if d.get('mesh') else ''}): {d['num_points']} points from "
            f"{len(d['pairs'])} stereo pairs in {d['seconds']:.1f} s, matched at {d['matched_size'][0]}×"
            f"{d['matched_size'][1]} px, voxel {d['voxel_size']:.4g}; {shown} of them shown below (the sparse "
            "points are in the legend).</p>")
    a = d.get("accuracy")
    if a:
        rows = [["median distance to the true surface", f"{a['median_distance']:.4g} ({100 * a['accuracy_rel']:.3f} % "
                 f"of the extent {a['extent']:.3g})"],
                ["completeness of the objects' faces (within 1 % of the extent)",
                 _fmt(100 * a["completeness"], 1) + " %" if a.get("completeness") is not None else "–"],
                ["completeness of all the visible surface", _fmt(100 * a["completeness_all"], 1) + " %"]]
        text += _table(rows, ["dense cloud against the ground truth (after the similarity alignment)", ""])
    return text


def _camera_table(report: dict) -> str:
    """K and k1 of recon (and its 1 σ), of COLMAP's references and of the ground truth."""
    K = np.array(report["K"])
    cols = ["", "f_u", "f_v", "u_0", "v_0", "skew", "k1 (OpenCV)"]
    held = " (principal point held)" if report.get("principal_point_fixed") else ""
    rows = [["recon" + held, *(_fmt(v, 1) for v in (K[0, 0], K[1, 1], K[0, 2], K[1, 2])), _fmt(K[0, 1], 3),
             _fmt(report["distortion"]["k1"], 4)]]
    std = report.get("K_std")
    if std:
        factor = report.get("K_std_factor")
        label = "recon, 1 σ" + (f" (the adjustment's × {factor:g})" if factor and factor != 1 else "")
        rows.append([label, *(_fmt(std[k], 1) for k in ("fu", "fv", "u0", "v0")), _fmt(std["skew"], 3),
                     _fmt(std.get("k1"), 4)])
    for key in ("colmap", "colmap_pp_refined"):
        if "K" in report.get(key, {}):
            Kc, dc = np.array(report[key]["K"]), report[key]["distortion"]
            rows.append([WHO[key], *(_fmt(v, 1) for v in (Kc[0, 0], Kc[1, 1], Kc[0, 2], Kc[1, 2])), "0",
                         _fmt(dc.get("k", dc.get("k1")), 4)])
    gt = report.get("ground_truth")
    if gt:
        Kg = np.array(gt["K"])
        rows.append(["ground truth", *(_fmt(v, 1) for v in (Kg[0, 0], Kg[1, 1], Kg[0, 2], Kg[1, 2])),
                     _fmt(Kg[0, 1], 3), _fmt((gt.get("distortion") or {}).get("k1"), 4)])
    return _table(rows, cols, "k-table")


def _comparison(comp: dict, error: str | None = None) -> str:
    """recon's cameras (and points) against COLMAP's, per image; or why there is no comparison."""
    if error:
        return f'<p class="warning">The comparison is missing: COLMAP\'s reference failed ({html.escape(error)}).</p>'
    comp_rows = [[n, _fmt(r, 3), _fmt(100 * c, 2) + " %"]
                 for n, r, c in zip(comp.get("images", []), comp.get("rotation_deg", []), comp.get("center_rel", []), strict=False)]
    comp_html = _table(comp_rows, ["image", "rotation difference (deg)", "centre difference (of scene spread)"])
    if "point_rel_rmse" in comp:
        comp_html += f"<p>Points of common tracks ({comp['num_common_points']}): RMSE {100 * comp['point_rel_rmse']:.2f} % of the scene spread, after a similarity alignment.</p>"
    return comp_html


def _self_check(report: dict) -> str:
    """The self-check's table (recon.selfcheck): every check with its value and limit."""
    checks = report.get("self_check") or {}
    rows = [[name, _fmt(c["value"], 4), _fmt(c["limit"], 4), "passed" if c["ok"] else "FAILED"]
            for name, c in checks.items()]
    return _table(rows, ["check", "value", "limit", ""]) if rows else ""


def _warnings(report: dict) -> str:
    """The run's warnings (a result kept although it failed the self-check), in red at the top."""
    return "".join(f'<p class="warning"><b>Warning:</b> {html.escape(w)}</p>' for w in report.get("warnings", []))


def _ground_truth_table(gt: dict) -> str:
    """Focal, principal point and camera centre errors of each reconstruction against the truth."""
    gt_rows = []
    for who in WHO:
        if who in gt:
            g = gt[who]
            cc, rot = g.get("camera_center_rel_error"), g.get("rotation_error_deg")
            gt_rows.append([WHO[who], _fmt(100 * g["focal_rel_error"], 3) + " %", _fmt(g["principal_point_error_px"], 1),
                            _fmt(100 * max(cc), 3) + " %" if cc else "–", _fmt(max(rot), 3) + "°" if rot else "–"])
    return _table(gt_rows, ["", "focal error", "principal point error (px)", "max camera centre error",
                            "max rotation error (aligned)"])


_VANISHING_NOTE = """<p class="note">The segments of the vanishing directions 1, 2, 3 (yellow, magenta, cyan)
that recon used, and their vanishing points: a ringed dot where one falls inside the image, else an arrow
at the border pointing towards it, with how far from the image centre it is.</p>"""


def _thumbnails(report: dict, labels, scene: PageScene) -> list[str]:
    """One figure per view: the photo with A, B, the pairs used and the vanishing lines."""
    view = {n: m for m, n in enumerate(scene.names)}
    found_lines = report.get("diagnostics", {}).get("detected_lines", {}).get("lines", {})
    points = report.get("diagnostics", {}).get("vanishing_points", {})
    thumbs = []
    for name, img in zip(scene.names, scene.images, strict=True):
        m = view[name]
        lines = []
        for i, j in scene.pairs_used:
            a, b = scene.observations[m, i], scene.observations[m, j]
            if np.isfinite(a).all() and np.isfinite(b).all():
                lines.append((a, b))
        polys = {k: v.tolist() for k, v in labels.polygons.get(name, {}).items()}
        segs = found_lines.get(name) or labels.lines.get(name)
        what = f"{len(lines)} pairs drawn"
        if segs:
            counts = "/".join(str(len(np.asarray(d).reshape(-1, 4))) for d in segs)
            what += f", segments per direction {counts} ({'found by recon' if found_lines else 'drawn'})"
        vps = points.get(name)
        if vps is not None:
            missing = [str(k + 1) for k, v in enumerate(vps) if v is None]
            if missing:
                what += f"; no vanishing point of direction {', '.join(missing)} here"
        thumb = _thumbnail(img, polys, lines, segments=segs, vanishing=vps)
        thumbs.append(f'<figure><img src="{thumb}" alt="{html.escape(name)}">'
                      f"<figcaption>{html.escape(name)}: {what}</figcaption></figure>")
    return thumbs


def _strata(diag: dict) -> str:
    """Each stratum's diagnostics, the eigenvalues of Ĥ_Pᵀ and the plane at infinity's candidates."""
    aff = diag["affine"]
    eig_rows = [[_fmt(re, 4), _fmt(im, 4)] for re, im in aff["eigenvalues"]]
    cand_rows = [[_fmt(c["eigenvalue"], 4), c["kind"], _fmt(c["modulus_residual"], 4),
                  _fmt(c["second_singular_ratio"], 4), "chosen" if c["chosen"] else ""] for c in aff["candidates"]]
    strata = _table([
        ["projective", f"RMS {diag['projective']['rms_px']:.3f} px after {diag['projective']['iterations']} iterations; "
                       f"{diag['projective'].get('outlier_observations', 0)} outlier observations dropped"],
        ["quasi-affine", f"LP margin {diag['quasi_affine']['margin']:.3g}; cameras in the hull: {diag['quasi_affine']['cameras_in_hull']}; "
                         f"{len(diag['quasi_affine'].get('outliers', []))} outlier points"],
        ["affine", f"rule: {aff['rule']}; {aff['num_inliers']} of {aff['num_correspondences']} pairs; "
                   f"modulus residuals {', '.join(f'{v:.3g}' for v in aff['modulus_residuals'])}"],
        ["metric", f"linear RMS {diag['metric']['rms_px_linear']:.2f} px; refined RMS {diag['metric']['rms_px']:.3f} px; "
                   f"conic positive definite: {diag['metric']['conic_positive_definite']}"],
    ], ["stratum", "diagnostics"])
    return (f"{strata}\n<h3>Eigenvalues of Ĥ<sub>P</sub>ᵀ (real, imaginary)</h3>{_table(eig_rows, ['real', 'imaginary'])}\n"
            "<h3>Candidates for the plane at infinity</h3>"
            f"{_table(cand_rows, ['eigenvalue', 'kind', 'modulus residual', 'σ₃/σ₁', ''])}")


_PAGE = """<!doctype html>
<html lang="en"><head><meta charset="utf-8"><title>recon report</title>
<style>
body {{ font-family: system-ui, sans-serif; margin: 1.5em; color: #222; max-width: 1300px; }}
table {{ border-collapse: collapse; margin: 0.6em 0; }} th, td {{ border: 1px solid #ccc; padding: 3px 8px; text-align: right; }}
th {{ background: #f3f3f3; }} td:first-child {{ text-align: left; }}
figure {{ display: inline-block; margin: 4px; }} figcaption {{ font-size: 0.85em; color: #555; }}
.note {{ color: #555; font-size: 0.9em; }} .warning {{ color: #b00; }}
</style></head><body>
<h1>recon report</h1>
{warnings}
<p>Scenario <b>{scenario}</b>, intrinsics model <b>{intrinsics_model}</b>;
{num_images_used} images, {num_points} points, {num_correspondences_used} of
{num_correspondences} A/B pairs used; reprojection RMS {rms} px.
Frame: {scale_gauge}.</p>
<h2>Camera</h2>{k_table}
<h3>Self-check</h3>{self_check}
<p class="note">Pixel convention: OpenCV's (the centre of the top-left pixel is (0, 0)); COLMAP's principal point converted.</p>
{ground_truth}
<h2>Against COLMAP (after a similarity alignment)</h2>{comparison}
<h2>Metric point cloud and cameras</h2>{dense}{scene}
<h2>Images: object A (red), object B (blue), pairs used (green)</h2>{thumbnails}
<h2>Strata</h2>{strata}
<h2>Timings (s)</h2>{timings}
<script type="application/json" id="report-data">{data}</script>
</body></html>
"""
