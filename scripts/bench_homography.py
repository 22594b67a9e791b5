"""Homographies of small noisy planar patches (WH02): joint estimation and moved-plane detection.

``joint``: two views of 8 planes, each seen as a square patch of 12 matches; the error of each
estimated homography is its transfer error over the whole 1024×768 image against the true one
(median over planes and 20 seeded scenes per cell), independent DLT against the rank-4 family.

``moved``: scenes of 6–12 planes, each a patch of 5–12 matches spanning 30–60 px, of which 0, 1
or 2 planes moved between the views (turned 10–30° about a point of the patch and shifted by
5–20 % of its depth); :func:`recon.homography.find_moving_planes` at its default level. Rates
over seeded trials; ``--seed-base`` picks the seeds (the README's table is from seeds the
detector was not tuned on). "bound" is the share of moved planes the same test flags when it is
told which planes are static; "exact, told the static planes" the exact-set rate of the detector
given them (the consensus search aside); "exact, oracle" that of the same test given the TRUE
static family and σ, which no detector has: the gap between the two is what estimating the
family from the patches costs.

``--motion-scale 2`` draws the moved planes' turn and shift twice as large (20–60°, 10–40 %), a
separate table: what motion the target needs.

    python scripts/bench_homography.py [--tables joint moved] [--trials 50] [--seed-base 1000]
        [--motion-scale 2]
"""

import argparse
import time

import numpy as np
from benchlib import emit_table
from scipy import stats
from scipy.optimize import least_squares

from recon import homography as hg
from recon import plane_family as pf
from recon.linalg import apply_homography, normalizing_transform_2d
from recon.projective import fundamental_from_points, sampson_distance
from recon.simulate import moved_patch_scene, planar_patch_scene

K = np.array([[1000.0, 0.0, 512.0], [0.0, 1000.0, 384.0], [0.0, 0.0, 1.0]])
NOISES = (0.5, 1.0, 2.0)


def joint_table(scenes: int) -> list[str]:
    rows = ["| patch half-size px | noise px | independent DLT px | joint px | ratio | joint ms |",
            "|---|---|---|---|---|---|"]
    for radius in (15, 30, 60, 120):
        for noise in NOISES:
            rng = np.random.default_rng([radius, int(noise * 10)])
            ind, joint, secs = [], [], []
            for _ in range(scenes):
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
    return rows


def moved_scene(rng, noise: float, moved: int, motion: float = 1.0):
    """One scene of the ``moved`` table: (true homographies, pairs, moved indices). ``motion``
    scales the moved planes' turn (10–30°) and shift (5–20 % of the depth): 1 is the issue's
    scene, larger values are a separate, easier table (``--motion-scale``)."""
    k = int(rng.integers(6, 13))
    return moved_patch_scene(rng, K=K, k=k, points=rng.integers(5, 13, k), radius=rng.uniform(15, 30), noise=noise,
                             moved=moved, turn_deg=(10 * motion, 30 * motion), shift=(0.05 * motion, 0.2 * motion))


def epipolar_px(true, pairs, moved) -> list[float]:
    """RMS distance (px, both images) of each moved plane's exact matches from the static
    scene's epipolar lines: how far it left the static family."""
    static = [p for p in range(len(pairs)) if p not in moved]
    x1 = np.vstack([pairs[p][0] for p in static])
    x2 = np.vstack([apply_homography(true[p], pairs[p][0]) for p in static])
    T1, T2 = normalizing_transform_2d(x1), normalizing_transform_2d(x2)
    F = T2.T @ fundamental_from_points(apply_homography(T1, x1), apply_homography(T2, x2)) @ T1
    return [float(np.sqrt(2 * np.mean(sampson_distance(F, pairs[q][0], apply_homography(true[q], pairs[q][0])) ** 2)))
            for q in moved]


def flagged_given_static(pairs, moved, level: float) -> int:
    """How many moved planes :func:`find_moving_planes`' test flags against the family of the
    true static planes (the detector's F-test on a consensus it did not have to find)."""
    T1, T2, s = pf.common_normalization(pairs)
    pn = [(apply_homography(T1, a), apply_homography(T2, b)) for a, b in pairs]
    sizes = np.array([len(p[0]) for p in pairs])
    static = [p for p in range(len(pairs)) if p not in moved]
    sub = [pn[p] for p in static]
    fit = pf.fit_static_family(sub, *pf.static_family_from_points(sub))
    nu = np.sum(2 * sizes[static] - 3) - 7
    out = 0
    for q in moved:
        a_q = pf.plane_vector_from_points(fit.H0, fit.e, *pn[q])
        with_q = pf.fit_static_family(sub + [pn[q]], fit.H0, fit.e, np.vstack([fit.a, a_q]))
        own = pf.residual_beyond_homography(with_q.H0 + np.outer(with_q.e, with_q.a[-1]), *pn[q])
        d = min(5, 2 * sizes[q] - 3)
        out += stats.f.sf((with_q.rss - fit.rss - own) / d / (fit.rss / nu), d, nu) < level
    return out


def true_family(true, static) -> tuple[np.ndarray, np.ndarray]:
    """H_∞-like H0 (3, 3) and e (3,) of the static scene's family from the true standard
    homographies (one scale for all: the differences of two are e times a row vector)."""
    H0 = true[static[0]]
    e = np.linalg.svd(true[static[1]] - H0)[0][:, 0]
    return H0, e


def oracle_flags(true, pairs, moved, sigma: float, level: float) -> tuple:
    """The planes :func:`find_moving_planes`' test flags when it is given the TRUE static family
    and the true σ: each plane's a_p fitted with the family held (Sampson error), less what its
    own homography would remove (linearised, as the detector does), against χ²(min(5, 2N − 3)).
    The most powerful form of the test; the detector has to estimate the family from the data."""
    T1, T2, s = pf.common_normalization(pairs)
    H0, e = true_family(true, [p for p in range(len(pairs)) if p not in moved])
    H0, e = T2 @ H0 @ np.linalg.inv(T1), T2 @ e
    out = []
    for q, (x1, x2) in enumerate(pairs):
        a1, a2 = apply_homography(T1, x1), apply_homography(T2, x2)
        h1 = np.c_[a1, np.ones(len(a1))]

        def fun(a):
            H = np.broadcast_to(H0 + np.outer(e, a), (len(a1), 3, 3))
            return pf.sampson_residuals(H, h1, a2).reshape(-1)

        fit = least_squares(fun, pf.plane_vector_from_points(H0, e, a1, a2), method="lm")
        own = pf.residual_beyond_homography(H0 + np.outer(e, fit.x), a1, a2)
        stat = max(2 * fit.cost - own, 0.0) / (s * sigma) ** 2
        if stats.chi2.sf(stat, min(5, 2 * len(x1) - 3)) < level:
            out.append(q)
    return tuple(out)


def moved_table(trials: int, seed_base: int, noises=NOISES, motion: float = 1.0) -> list[str]:
    rows = ["| noise px | moved planes | trials | moved set found exactly | no plane flagged | static planes flagged "
            "| moved planes missed | bound | moved planes' epipolar distance px (median) "
            "| exact, told the static planes | exact, oracle (true family and σ) |",
            "|---|---|---|---|---|---|---|---|---|---|---|"]
    for noise in noises:
        for moved in (0, 1, 2):
            exact = clean = false_alarms = missed = bound = told = oracle = 0
            epi = []
            for trial in range(trials):
                rng = np.random.default_rng([seed_base, int(noise * 10), moved, trial])
                true, pairs, which = moved_scene(rng, noise, moved, motion)
                res = hg.find_moving_planes(pairs, rng=trial)
                exact += res.moved == which
                clean += not res.moved
                false_alarms += len(set(res.moved) - set(which))
                missed += len(set(which) - set(res.moved))
                oracle += oracle_flags(true, pairs, which, noise, res.level) == which
                if moved:
                    bound += flagged_given_static(pairs, which, res.level)
                    epi += epipolar_px(true, pairs, which)
                    static = np.isin(np.arange(len(pairs)), which, invert=True)
                    told += hg.find_moving_planes(pairs, static=static).moved == which
            n_moved = moved * trials
            flagged_none = f"{clean / trials:.0%}" if moved == 0 else "–"
            tail = (f"{bound / n_moved:.0%} | {np.median(epi):.0f} | {told / trials:.0%} |" if moved
                    else "– | – | – |")
            rows.append(f"| {noise} | {moved} | {trials} | {exact / trials:.0%} | {flagged_none} | {false_alarms} "
                        f"| {missed} of {n_moved} | {tail} {oracle / trials:.0%} |")
            print(rows[-1], flush=True)
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tables", nargs="+", choices=("joint", "moved"), default=["joint", "moved"])
    ap.add_argument("--scenes", type=int, default=20, help="scenes per cell of the joint table")
    ap.add_argument("--trials", type=int, default=50, help="trials per cell of the moved table")
    ap.add_argument("--seed-base", type=int, default=1000, help="seeds of the moved table (tuned on 0)")
    ap.add_argument("--noise", type=float, nargs="+", default=list(NOISES), help="noise levels of the moved table")
    ap.add_argument("--motion-scale", type=float, default=1.0,
                    help="scale of the moved planes' turn and shift (1: the issue's scenes; the table of another "
                         "scale is written to moved_planes_motion<scale>.md)")
    ap.add_argument("--out", default="out/bench")
    a = ap.parse_args()
    if "joint" in a.tables:
        emit_table(joint_table(a.scenes), a.out, "homography.md")
    if "moved" in a.tables:
        name = "moved_planes.md" if a.motion_scale == 1 else f"moved_planes_motion{a.motion_scale:g}.md"
        emit_table(moved_table(a.trials, a.seed_base, a.noise, a.motion_scale), a.out, name)


if __name__ == "__main__":
    main()
