"""Accuracy benchmark on the paper's simulation (DESIGN.md §6).

Runs the full experiment (7 noise levels × 100 trials by default) with the paper's linear chain
(--linear in the CLI) and with recon's final metric bundle adjustment, and a bundle adjustment
started from the ground truth at 1 px (the best any method can do on that data). Writes
out/bench/simulation.json and prints a Markdown table for the README.

    python scripts/bench_simulation.py [--trials 100] [--seed 0]
"""

import argparse
import json
import os
import time

import numpy as np

from recon.simulate import NOISE_LEVELS, ground_truth_bundle_adjustment, run_simulation


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--trials", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--scenario", default="affine")
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    ref = run_simulation(NOISE_LEVELS, a.trials, a.seed, a.scenario, refine=True, progress=True)
    lin = run_simulation(NOISE_LEVELS, a.trials, a.seed, a.scenario, refine=False, progress=True)
    li = list(NOISE_LEVELS).index(1.0)
    time.perf_counter()
    gt = np.array([ground_truth_bundle_adjustment(a.scenario, 1.0, [a.seed, li, k]) for k in range(a.trials)])
    gt_std = dict(zip(("fu", "fv", "u0", "v0", "s"), gt.std(0).tolist()))
    truth = ref["truth"]
    rows = ["| noise px | method | fail | fu | fv | u0 | v0 | s | mean abs err fu,fv,u0,v0 | s/trial |",
            "|---|---|---|---|---|---|---|---|---|---|"]
    for L_ref, L_lin in zip(ref["levels"], lin["levels"]):
        for name, L in (("linear (paper)", L_lin), ("recon (+metric BA)", L_ref)):
            I = L.get("intrinsics")
            if I is None:
                rows.append(f"| {L['noise']} | {name} | {L['failures']} | – | – | – | – | – | – | – |")
                continue
            cells = [f"{I[k]['mean']:.2f} ± {I[k]['std']:.2f}" for k in ("fu", "fv", "u0", "v0", "s")]
            err = np.mean([abs(I[k]["mean"] - truth[k]) for k in ("fu", "fv", "u0", "v0")])
            rows.append(f"| {L['noise']} | {name} | {L['failures']} | " + " | ".join(cells)
                        + f" | {err:.2f} | {L['seconds_per_trial']:.3f} |")
    L1 = ref["levels"][li]["intrinsics"]
    eff = ["| at 1 px | fu | fv | u0 | v0 |", "|---|---|---|---|---|",
           "| std, recon | " + " | ".join(f"{L1[k]['std']:.3f}" for k in ("fu", "fv", "u0", "v0")) + " |",
           "| std, BA from ground truth | " + " | ".join(f"{gt_std[k]:.3f}" for k in ("fu", "fv", "u0", "v0")) + " |",
           "| ratio | " + " | ".join(f"{L1[k]['std'] / gt_std[k]:.3f}" for k in ("fu", "fv", "u0", "v0")) + " |"]
    text = "\n".join(rows) + "\n\n" + "\n".join(eff)
    text += (f"\n\nFull experiment ({len(NOISE_LEVELS)} levels × {a.trials} trials): recon {ref['seconds']:.1f} s, "
             f"linear {lin['seconds']:.1f} s wall on {os.cpu_count()} cores.\n")
    print(text)
    os.makedirs(a.out, exist_ok=True)
    with open(os.path.join(a.out, "simulation.json"), "w") as f:
        json.dump({"recon": ref, "linear": lin, "ground_truth_ba_std_1px": gt_std}, f, indent=2)
    with open(os.path.join(a.out, "simulation.md"), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
