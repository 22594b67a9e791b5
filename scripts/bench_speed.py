"""Speed of recon against the targets of issue 20, printed as one Markdown table.

    python scripts/bench_speed.py [--repeat N] [--photos] [--scaling] [--out out/bench]

Every measurement runs in a fresh process (its start-up not counted for the engine rows, whose
seconds are taken around the call); peak memory is the operating system's account of that
process (``ru_maxrss`` from ``wait4``); with ``--repeat N`` the median of N runs is printed.

- ``stratified_reconstruction`` on ``recon.simulate.random_scene`` (seeded, 0.5 px Gaussian
  noise, general K) with 20k points (10k pairs) in 10 views, and 100k points in 10 views with
  its peak memory; each with the seconds of its four stages.
- ``recon simulate``: the paper's experiment, 7 noise levels × 100 trials on all cores (the
  whole command).
- ``--photos`` (minutes): ``recon run`` on the rendered block-and-box scene at 1600×1200 with 3
  views, and with 4 views of another seed, against COLMAP's own pipeline on the same images in
  the same run (recon's report times both; ``timings`` per stage). The two share one
  extraction (COLMAP's defaults, recon's features stage), whose seconds count in both.
- ``--scaling`` (minutes): the seconds of each engine stage against views (3, 10, 30, 100 at
  2000 points) and points (1k to 100k at 10 views), as tables and a PNG plot
  (``OUT/speed_scaling.png``); then many views of short tracks (20k points in 50 views, 50k in
  200, each point seen in about 12), with peak memory.

The machine must be quiet for figures worth quoting: two machines of one kind differ by 1.5×,
and other work inflates timings several times; a ratio is only meaningful within one run.
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time

import numpy as np
from benchlib import emit_table

HERE = os.path.dirname(os.path.abspath(__file__))
STAGES = ("projective", "quasi_affine", "affine", "metric")
#: the issue's targets, printed beside the figures
TARGETS = {"20k": "≤ 5 s", "100k": "≤ 30 s, ≤ 4 GB", "simulate": "≤ 30 s", "photos": "≤ 1.0×"}


def engine_child(points: int, views: int, noise: float, seed: int, missing: float = 0.0) -> None:
    """One stratified_reconstruction in this process (each observation dropped with
    probability ``missing``): prints its seconds, stage timings, the largest intrinsics error
    and the mean number of views that see a point as one JSON line."""
    from recon import stratified_reconstruction
    from recon.simulate import random_scene

    scene = random_scene(points, views, rng=seed, missing=missing)
    obs = scene.observations + np.random.default_rng(seed + 1).normal(0.0, noise, scene.observations.shape)
    t = time.perf_counter()
    res = stratified_reconstruction(obs, scene.correspondences, rng=seed)
    seconds = time.perf_counter() - t
    print(json.dumps({"seconds": seconds, "timings": res.diagnostics["timings"],
                      "K_error_px": float(np.abs(res.K - scene.K).max()),
                      "views_a_point": float(np.isfinite(obs[..., 0]).sum(axis=0).mean())}))


def measured(cmd: list[str], env: dict | None = None) -> tuple[float, float, str]:
    """Run ``cmd``: (wall seconds, peak resident memory of the process in MB, its stdout)."""
    with tempfile.TemporaryFile("w+") as out:
        t = time.perf_counter()
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.DEVNULL, env=env)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - t
        proc.returncode = os.waitstatus_to_exitcode(status)
        out.seek(0)
        text = out.read()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited with {proc.returncode}")
    return wall, usage.ru_maxrss / 1024.0, text  # ru_maxrss is in KiB on Linux


def _env() -> dict:
    """The environment with this checkout first on the import path."""
    env = dict(os.environ)
    root = os.path.dirname(HERE)
    env["PYTHONPATH"] = root + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def engine_runs(points: int, views: int, repeat: int, noise: float = 0.5, seed: int = 0,
                missing: float = 0.0) -> dict:
    """Median over ``repeat`` fresh processes of one stratified_reconstruction: seconds, stage
    seconds, peak MB, K error, views a point."""
    runs = []
    for _ in range(repeat):
        _, peak, text = measured([sys.executable, __file__, "--child", str(points), str(views), str(noise),
                                  str(seed), str(missing)], _env())
        runs.append(json.loads(text.strip().splitlines()[-1]) | {"peak_mb": peak})
    med = {k: statistics.median(r[k] for r in runs) for k in ("seconds", "peak_mb", "K_error_px", "views_a_point")}
    med["timings"] = {s: statistics.median(r["timings"][s] for r in runs) for s in STAGES}
    med["runs"] = [r["seconds"] for r in runs]
    return med


def simulate_runs(repeat: int, out_dir: str) -> dict:
    """Median wall seconds of the whole ``recon simulate`` command (7 levels × 100 trials)."""
    walls = []
    for k in range(repeat):
        path = os.path.join(out_dir, f"simulate_{k}.json")
        wall, peak, _ = measured([sys.executable, "-m", "recon.cli", "simulate", "--quiet", "--json", path], _env())
        walls.append(wall)
    return {"seconds": statistics.median(walls), "runs": walls, "peak_mb": peak}


def photo_runs(out_dir: str) -> list[tuple[str, dict]]:
    """recon run (with COLMAP's reference) on rendered block-and-box scenes: (label, timings)."""
    from recon.photos.pipeline import run
    from recon.photos.render import make_block_box

    rows = []
    for views, seed in ((3, 0), (4, 1)):
        d = tempfile.mkdtemp(prefix="bench_speed_")
        scene = os.path.join(d, "scene")
        make_block_box(scene, (1600, 1200), views, seed)
        rep = run(os.path.join(scene, "images"), os.path.join(scene, "labels.json"), os.path.join(d, "out"))
        rows.append((f"{views} views (seed {seed})", rep["timings"]))
        with open(os.path.join(out_dir, f"speed_photos_{views}views.json"), "w") as f:
            json.dump(rep["timings"], f, indent=1)
    return rows


def _stage_cells(r: dict, sep: str = " | ") -> str:
    """The stages' seconds of an engine run: table cells of their own, or one cell (``sep`` ", ")."""
    return sep.join(f"{r['timings'][s]:.2f}" for s in STAGES)


def main_table(a) -> list[str]:
    """The issue's table: the engine at 20k and 100k points, simulate, and with --photos the
    photo pipeline against COLMAP."""
    rows = ["| work | seconds (median) | target | peak MB | stages s: projective, quasi-affine, affine, metric "
            "| max K error px |",
            "|---|---|---|---|---|---|"]
    for label, n, key in (("20k points × 10 views", 20000, "20k"), ("100k points × 10 views", 100000, "100k")):
        r = engine_runs(n, 10, a.repeat)
        rows.append(f"| stratified_reconstruction, {label}, 0.5 px | {r['seconds']:.2f} | {TARGETS[key]} | "
                    f"{r['peak_mb']:.0f} | {_stage_cells(r, ', ')} | {r['K_error_px']:.2f} |")
        print(rows[-1], flush=True)
    s = simulate_runs(a.repeat, a.out)
    rows.append(f"| recon simulate (7 noise levels × 100 trials, {os.cpu_count()} cores) | {s['seconds']:.1f} | "
                f"{TARGETS['simulate']} | {s['peak_mb']:.0f} | | |")
    print(rows[-1], flush=True)
    if a.photos:
        for label, t in photo_runs(a.out):
            own = {k: v for k, v in t.items() if k in ("features", "match", "reconstruct", "export")}
            stages = ", ".join(f"{k} {v:.1f}" for k, v in own.items())
            rows.append(f"| recon run / COLMAP, rendered 1600×1200, {label} | {t['recon_total']:.1f} / "
                        f"{t['colmap']:.1f} = {t['recon_total'] / t['colmap']:.2f}× | {TARGETS['photos']} | | "
                        f"{stages} | |")
            print(rows[-1], flush=True)
    return rows


#: the scaling measurements: (points, views)
VIEW_CASES = [(2000, 3), (2000, 10), (2000, 30), (2000, 100)]
POINT_CASES = [(1000, 10), (5000, 10), (20000, 10), (50000, 10), (100000, 10)]
#: many views, each point seen in about 12 of them (a walk around a building): (points, views,
#: the share of observations dropped)
SHORT_TRACK_CASES = [(20000, 50, 0.8), (50000, 200, 0.95)]


def scaling(a) -> list[str]:
    """Stage seconds against views and points (engine, random scenes), and the plot."""
    rows = ["| points | views | total s | projective | quasi-affine | affine | metric | peak MB |",
            "|---|---|---|---|---|---|---|---|"]
    results = {}
    for n, m in VIEW_CASES + POINT_CASES:
        if (n, m) in results:
            continue
        r = engine_runs(n, m, 1)
        results[(n, m)] = r
        rows.append(f"| {n} | {m} | {r['seconds']:.2f} | {_stage_cells(r)} | {r['peak_mb']:.0f} |")
        print(rows[-1], flush=True)
    plot_scaling(results, os.path.join(a.out, "speed_scaling.png"))
    rows += ["", "| points | views | views a point | total s | projective | quasi-affine | affine | metric | "
             "peak MB | max K error px |", "|---|---|---|---|---|---|---|---|---|---|"]
    for n, m, missing in SHORT_TRACK_CASES:
        r = engine_runs(n, m, 1, missing=missing)
        rows.append(f"| {n} | {m} | {r['views_a_point']:.1f} | {r['seconds']:.2f} | {_stage_cells(r)} | "
                    f"{r['peak_mb']:.0f} | {r['K_error_px']:.2f} |")
        print(rows[-1], flush=True)
    return rows


def plot_scaling(results: dict, path: str) -> None:
    """Log-log plot of each stage's seconds against views (:data:`VIEW_CASES`) and points
    (:data:`POINT_CASES`), from ``results`` {(points, views): engine_runs(...)}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.6))
    for ax, cases, x, label in ((axes[0], VIEW_CASES, 1, f"views ({VIEW_CASES[0][0]} points)"),
                                (axes[1], POINT_CASES, 0, f"points ({POINT_CASES[0][1]} views)")):
        xs = [c[x] for c in cases]
        for stage in STAGES:
            ax.plot(xs, [results[c]["timings"][stage] for c in cases], "o-", label=stage)
        ax.plot(xs, [results[c]["seconds"] for c in cases], "k--", label="total")
        ax.set(xscale="log", yscale="log", xlabel=label, ylabel="seconds")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].legend(fontsize=7)
    fig.suptitle("stratified_reconstruction, random scenes, 0.5 px")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"plot: {path}")


def main():
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        n, m, noise, seed, missing = sys.argv[2:7]
        engine_child(int(n), int(m), float(noise), int(seed), float(missing))
        return
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="out/bench")
    ap.add_argument("--repeat", type=int, default=1, metavar="N", help="runs of each row; the median is printed")
    ap.add_argument("--photos", action="store_true", help="also recon run against COLMAP on rendered scenes")
    ap.add_argument("--scaling", action="store_true", help="also stage seconds against views and points, and a plot")
    a = ap.parse_args()
    if a.repeat < 1:
        ap.error("--repeat must be at least 1")
    os.makedirs(a.out, exist_ok=True)
    emit_table(main_table(a), a.out, "speed.md")
    if a.scaling:
        emit_table(scaling(a), a.out, "speed_scaling.md")


if __name__ == "__main__":
    main()
