"""recon run on real photographs, against COLMAP's own pipeline (and the ground truth where known).

**Herz-Jesu-P8** (``vanishing``; Strecha et al. 2008: a calibrated K and ground-truth poses): views
0000-0003 (the portals seen obliquely), all 8 views, and 0004-0007 (nearly face-on) alone, each
with the lines found by recon (polygon A only) and with the shipped drawn lines
(``tests/data/strecha_herzjesu_p8/labels.json``, ``labels_all.json``); COLMAP's
self-calibration of the same images beside them. Focal length and principal point against
K.txt, camera rotations against the ground truth after the rotation that best aligns the two
worlds (``report.json`` ``ground_truth.*.rotation_error_deg``). The ground truth is read from
the data set's ``cameras/`` into a temporary scene folder; images are linked, never copied.

**Sceaux castle** (``mirror``): the 11 Sceaux photos (2832×2128, one fixed zoom) with the
labels in ``tests/data/sceaux_castle/labels.json`` (left and right halves of the facade), run
once with each intrinsics model recon offers, and once more with square pixels and the
principal point held at the image centre (``--principal-point centre``: COLMAP's default camera
model, so that the difference from COLMAP's default run is the method's alone). A Markdown
table: focal length against K.txt (a nominal K) and against COLMAP's self-calibration,
principal point, camera rotation and centre differences from COLMAP after a similarity
alignment, and the time of recon's own stages against COLMAP's whole pipeline (extraction,
matching, mapping) in the same run.

The photos are read where they are (``$RECON_REAL_DATA``, else ``../shared/data/real``); they
are never copied.

    python scripts/bench_real.py [--out out/bench] [--data DIR] [--only herzjesu|sceaux]
"""

import argparse
import json
import os
import shutil
import tempfile

import numpy as np
from benchlib import emit_table

from recon import ReconError
from recon.photos.ground_truth import strecha_ground_truth
from recon.photos.pipeline import run

HERE = os.path.dirname(os.path.abspath(__file__))


def std_text(rep: dict) -> str:
    """recon's 1 σ of f (the mean of fu and fv), u0 and v0, from report.json's K_std."""
    std = rep.get("K_std")
    return f"{0.5 * (std['fu'] + std['fv']):.1f}, {std['u0']:.1f}, {std['v0']:.1f}" if std else "–"


HERZJESU = "strecha_herzjesu_p8"
HERZJESU_LABELS = os.path.join(HERE, "..", "tests", "data", HERZJESU)
#: the Herz-Jesu image sets: (name, views, the shipped labels holding them)
HERZJESU_SETS = (("0000-0003", range(0, 4), "labels.json"), ("all 8", range(0, 8), "labels_all.json"),
                 ("0004-0007", range(4, 8), "labels_all.json"))


def herzjesu_scene(root: str, data: str, views, labels_file: str, found: bool) -> tuple[str, str]:
    """A scene folder under ``root`` for the Herz-Jesu ``views``: images/ (links to the data
    set's photos), labels.json (the shipped labels of those views; without their lines when
    recon is to find them) and ground_truth.json. Returns (images folder, labels path)."""
    names = [f"{v:04d}.jpg" for v in views]
    d = os.path.join(root, f"{names[0][:4]}-{names[-1][:4]}-{'found' if found else 'drawn'}")
    os.makedirs(os.path.join(d, "images"), exist_ok=True)
    for n in names:
        link = os.path.join(d, "images", n)
        if not os.path.exists(link):
            os.symlink(os.path.abspath(os.path.join(data, "images", n)), link)
    doc = json.load(open(os.path.join(HERZJESU_LABELS, labels_file)))
    doc["images"] = [e for e in doc["images"] if e["name"] in names]
    if found:
        for e in doc["images"]:
            e.pop("lines", None)
    with open(os.path.join(d, "labels.json"), "w") as f:
        json.dump(doc, f)
    with open(os.path.join(d, "ground_truth.json"), "w") as f:
        json.dump(strecha_ground_truth(data, names), f)
    return os.path.join(d, "images"), os.path.join(d, "labels.json")


def _reuse(first: str, out: str) -> None:
    """``out`` starts as a copy of the workspace ``first`` (the same features, matches and COLMAP
    runs) without its reconstruction."""
    if os.path.isdir(first) and not os.path.isdir(out):
        shutil.copytree(first, out)
        for stale in ("reconstruction.npz", "comparison.json"):
            p = os.path.join(out, ".work", stale)
            if os.path.exists(p):
                os.remove(p)


def herzjesu_row(who: str, views: str, lines: str, K: np.ndarray, K_true: np.ndarray, g: dict, std: str,
                 result: str) -> str:
    """One table row: focal (fu, fv) against K.txt, principal point and its error, the largest
    rotation and camera centre errors against the ground truth."""
    def rel(f, t):
        return f"{100 * (f / t - 1):+.2f} %"

    rot, cc = g.get("rotation_error_deg"), g.get("camera_center_rel_error")
    return (f"| {who} | {views} | {lines} | {K[0, 0]:.0f} ({rel(K[0, 0], K_true[0, 0])}), {K[1, 1]:.0f} "
            f"({rel(K[1, 1], K_true[1, 1])}) | ({K[0, 2]:.0f}, {K[1, 2]:.0f}): {g['principal_point_error_px']:.1f} px | "
            f"{max(rot):.2f}° | {100 * max(cc):.2f} % | {std} | {result} |" if rot and cc else
            f"| {who} | {views} | {lines} | {K[0, 0]:.0f} ({rel(K[0, 0], K_true[0, 0])}) | "
            f"{g['principal_point_error_px']:.1f} px | – | – | {std} | {result} |")


def _cell(text: str) -> str:
    """``text`` as one Markdown table cell."""
    return text.replace("|", "/").replace("\n", " ")


def herzjesu_rows(data: str, out_dir: str, tmp: str) -> list[str]:
    """The Herz-Jesu table (see the module docstring)."""
    K_true = np.loadtxt(os.path.join(data, "K.txt"))
    rows = ["| Herz-Jesu-P8 | views | lines | fu, fv (vs K.txt) | principal point: error | max rotation error "
            "(aligned) | max centre error (of spread) | recon's 1 σ: f, u0, v0 px | result |",
            "|---|---|---|---|---|---|---|---|---|"]
    for views_name, views, labels_file in HERZJESU_SETS:
        first = None
        for found in (True, False):
            lines = "found by recon" if found else "drawn"
            images, labels = herzjesu_scene(tmp, data, views, labels_file, found)
            out = os.path.join(os.path.dirname(labels), "out")
            if first is not None:
                _reuse(first, out)
            try:
                rep = run(images, labels, out, intrinsics="general")
            except ReconError as e:
                rows.append(f"| recon | {views_name} | {lines} | refused: {e.reason} | | | | | {_cell(e.message)} |")
                print(rows[-1], flush=True)
                first = first or out
                continue
            first = first or out
            g = rep["ground_truth"]
            rows.append(herzjesu_row("recon", views_name, lines, np.array(rep["K"]), K_true, g["recon"], std_text(rep),
                                     "solved"))
            if found:
                for key, what in (("colmap", "COLMAP (focal, k refined)"),
                                  ("colmap_pp_refined", "COLMAP (focal, k, principal point refined)")):
                    if key in g and "K" in rep.get(key, {}):
                        rows.append(herzjesu_row(what, views_name, "–", np.array(rep[key]["K"]), K_true, g[key], "–",
                                                 f"{rep[key]['num_images_registered']} images registered"))
            print("\n".join(rows[2:]), flush=True)
            with open(os.path.join(out_dir, f"real_herzjesu_{views_name.replace(' ', '')}_{lines.split()[0]}.json"),
                      "w") as f:
                json.dump(rep, f, indent=1)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--data", default=os.environ.get("RECON_REAL_DATA", os.path.join(HERE, "..", "..", "shared",
                                                                                        "data", "real")))
    ap.add_argument("--only", choices=("herzjesu", "sceaux"), help="one data set only (default: both)")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    if a.only != "sceaux":
        data = os.path.join(a.data, HERZJESU)
        if not os.path.isdir(data):
            raise SystemExit(f"{data} not found: pass --data DIR holding {HERZJESU}/")
        tmp = tempfile.mkdtemp()
        emit_table(herzjesu_rows(data, a.out, tmp), a.out, "real_herzjesu.md")
        shutil.rmtree(tmp, ignore_errors=True)
    if a.only != "herzjesu":
        sceaux(a)


def sceaux(a) -> None:
    """The Sceaux table (see the module docstring)."""
    images = os.path.join(a.data, "sceaux_castle", "images")
    if not os.path.isdir(images):
        raise SystemExit(f"{images} not found: pass --data DIR holding sceaux_castle/")
    labels = os.path.join(HERE, "..", "tests", "data", "sceaux_castle", "labels.json")
    K_nominal = np.loadtxt(os.path.join(images, "K.txt"))
    header = ("| Sceaux, 11 photos | intrinsics | fu, fv (vs K.txt / vs COLMAP) | principal point | k1 "
              "| recon's 1 σ: f, u0, v0 px | max rotation diff from COLMAP (default / pp refined) "
              "| max centre diff of extent (default / pp refined) | points RMSE (default / pp refined) "
              "| images | seconds |")
    rows = [header, "|---|---|---|---|---|---|---|---|---|---|---|"]
    d = tempfile.mkdtemp()
    first = os.path.join(d, "general")
    for model, pp in (("general", None), ("square_pixels", None), ("square_pixels", "centre")):
        name = model + ("_pp_centre" if pp else "")
        label = model + (", principal point at the centre" if pp else "")
        out = os.path.join(d, name)
        if model != "general":
            _reuse(first, out)
        try:
            rep = run(images, labels, out, intrinsics=model, principal_point=pp)
        except ReconError as e:
            rows.append(f"| recon | {label} | refused: {e.reason} | | | | | | | | |")
            print(rows[-1], flush=True)
            continue
        K, Kc = np.array(rep["K"]), np.array(rep["colmap"]["K"])
        c, cp = rep["comparison"], rep.get("comparison_pp_refined") or {}
        t = rep["timings"]

        def both(key, scale=1.0, unit=" %", nd=2, reduce=max):
            one = f"{scale * reduce(c[key]):.{nd}f}{unit}"
            return one + (f" / {scale * reduce(cp[key]):.{nd}f}{unit}" if key in cp else "")

        fu, fv = K[0, 0], K[1, 1]
        def rel(f, g):
            return 100 * (f / g - 1)

        rows.append(
            f"| recon | {label} | {fu:.0f} ({rel(fu, K_nominal[0, 0]):+.1f} % / {rel(fu, Kc[0, 0]):+.1f} %), "
            f"{fv:.0f} ({rel(fv, K_nominal[1, 1]):+.1f} % / {rel(fv, Kc[1, 1]):+.1f} %) | "
            f"({K[0, 2]:.0f}, {K[1, 2]:.0f}){' held' if pp else ''} | {rep['distortion']['k1']:.3f} | {std_text(rep)} | "
            f"{both('rotation_deg', unit='°')} | {both('center_rel', 100)} | "
            f"{both('point_rel_rmse', 100, reduce=lambda x: x)} | {rep['num_images_used']} | "
            f"{t['recon_total']:.0f} |")
        if model == "general":
            rows.append(
                f"| COLMAP | focal, k refined | {Kc[0, 0]:.0f} ({rel(Kc[0, 0], K_nominal[0, 0]):+.1f} % / –) | "
                f"({Kc[0, 2]:.0f}, {Kc[1, 2]:.0f}) fixed | {rep['colmap']['distortion'].get('k', float('nan')):.3f} "
                f"(SIMPLE_RADIAL k) | – | – | – | – | {rep['colmap']['num_images_registered']} | {t['colmap']:.0f} |")
            if rep.get("colmap_pp_refined"):
                Kp = np.array(rep["colmap_pp_refined"]["K"])
                rows.append(
                    f"| COLMAP | focal, k, principal point refined | {Kp[0, 0]:.0f} ({rel(Kp[0, 0], K_nominal[0, 0]):+.1f} % / "
                    f"{rel(Kp[0, 0], Kc[0, 0]):+.1f} %) | ({Kp[0, 2]:.0f}, {Kp[1, 2]:.0f}) | "
                    f"{rep['colmap_pp_refined']['distortion'].get('k', float('nan')):.3f} | – | – | – | – | "
                    f"{rep['colmap_pp_refined']['num_images_registered']} | +{t.get('colmap_pp_refined', float('nan')):.0f} |")
        print("\n".join(rows[2:]), flush=True)
        os.makedirs(a.out, exist_ok=True)
        with open(os.path.join(a.out, f"real_sceaux_{name}.json"), "w") as f:
            json.dump(rep, f, indent=1)
    emit_table(rows, a.out, "real.md")
    shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()
