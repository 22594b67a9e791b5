"""Speed of one recon.stratified_reconstruction call against points and views.

Random scenes (recon.simulate.random_scene, 1 px noise, seeded) from 1k to 50k points in 10
views, and 3 to 20 views at 5k points. Prints a Markdown table with the seconds per stage.

    python scripts/bench_speed.py
"""

import argparse
import time

import numpy as np
from benchlib import emit_table

from recon import stratified_reconstruction
from recon.simulate import random_scene


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    cases = [(1000, 10), (5000, 10), (10000, 10), (20000, 10), (50000, 10), (5000, 3), (5000, 5), (5000, 20)]
    rows = ["| points | views | total s | projective | quasi-affine | affine | metric | max abs K error px |",
            "|---|---|---|---|---|---|---|---|"]
    for n, m in cases:
        sc = random_scene(n, m, rng=0)
        obs = sc.observations + np.random.default_rng(1).normal(0, 1.0, sc.observations.shape)
        t = time.perf_counter()
        r = stratified_reconstruction(obs, sc.correspondences, rng=0)
        total = time.perf_counter() - t
        T = r.diagnostics["timings"]
        rows.append(f"| {n} | {m} | {total:.2f} | {T['projective']:.2f} | {T['quasi_affine']:.2f} | "
                    f"{T['affine']:.2f} | {T['metric']:.2f} | {np.abs(r.K - sc.K).max():.2f} |")
        print(rows[-1], flush=True)
    emit_table(rows, a.out, "speed.md")


if __name__ == "__main__":
    main()
