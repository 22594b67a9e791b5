"""recon run on real photographs (Sceaux castle, ``mirror``), against COLMAP's own pipeline.

The 11 Sceaux photos (2832×2128, one fixed zoom) with the labels in
``tests/data/sceaux_castle/labels.json`` (left and right halves of the facade), run once with
each intrinsics model recon offers, and once more with square pixels and the principal point
held at the image centre (``--principal-point centre``: COLMAP's default camera model, so that
the difference from COLMAP's default run is the method's alone). Prints a Markdown table: focal length against K.txt (a
nominal K) and against COLMAP's self-calibration, principal point, camera rotation and centre
differences from COLMAP after a similarity alignment, and the time of recon's own stages
against COLMAP's whole pipeline (extraction, matching, mapping) in the same run. The photos
are read where they are (``$RECON_REAL_DATA``, else ``../shared/data/real``); they are never
copied.

    python scripts/bench_real.py [--out out/bench] [--data DIR]
"""

import argparse
import json
import os
import shutil
import tempfile

import numpy as np
from benchlib import emit_table

from recon import ReconError
from recon.photos.pipeline import run

HERE = os.path.dirname(os.path.abspath(__file__))


def std_text(rep: dict) -> str:
    """recon's 1 σ of f (the mean of fu and fv), u0 and v0, from report.json's K_std."""
    std = rep.get("K_std")
    return f"{0.5 * (std['fu'] + std['fv']):.1f}, {std['u0']:.1f}, {std['v0']:.1f}" if std else "–"


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--data", default=os.environ.get("RECON_REAL_DATA", os.path.join(HERE, "..", "..", "shared",
                                                                                        "data", "real")))
    a = ap.parse_args()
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
        if model != "general" and os.path.isdir(first):  # the same features, matches and COLMAP run
            shutil.copytree(first, out)
            for stale in ("reconstruction.npz", "comparison.json"):
                p = os.path.join(out, ".work", stale)
                if os.path.exists(p):
                    os.remove(p)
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
