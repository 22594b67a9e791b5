"""Independent vs joint (rank-4, WH02 Prop. 5) homographies of small noisy planar patches.

Two views of 8 planes, each seen as a square patch of 12 matches; the error of each estimated
homography is its transfer error over the whole 1024×768 image against the true one (median
over planes and 20 seeded scenes per cell). Prints a Markdown table for the README.

    python scripts/bench_homography.py
"""

import argparse
import time

import numpy as np
from benchlib import emit_table

from recon import homography as hg
from recon.simulate import planar_patch_scene

K = np.array([[1000.0, 0.0, 512.0], [0.0, 1000.0, 384.0], [0.0, 0.0, 1.0]])


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=20)
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    rows = ["| patch half-size px | noise px | independent DLT px | joint px | ratio | joint ms |",
            "|---|---|---|---|---|---|"]
    for radius in (15, 30, 60, 120):
        for noise in (0.5, 1.0, 2.0):
            rng = np.random.default_rng([radius, int(noise * 10)])
            ind, joint, secs = [], [], []
            for _ in range(a.scenes):
                true, pairs = planar_patch_scene(rng, K=K, radius=radius, noise=noise)
                t = time.perf_counter()
                Hj = hg.refine_two_view_homographies(pairs)
                secs.append(time.perf_counter() - t)
                for (x1, x2), H, Ht in zip(pairs, Hj, true):
                    ind.append(hg.image_transfer_error(hg.homography_dlt(x1, x2), Ht))
                    joint.append(hg.image_transfer_error(H, Ht))
            mi, mj = np.median(ind), np.median(joint)
            rows.append(f"| {radius} | {noise} | {mi:.2f} | {mj:.2f} | {mj / mi:.3f} | {1000 * np.mean(secs):.1f} |")
            print(rows[-1], flush=True)
    emit_table(rows, a.out, "homography.md")


if __name__ == "__main__":
    main()
