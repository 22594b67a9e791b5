"""The robustness benchmark (issue 17): `recon run --no-colmap` on randomised rendered scenes,
each with the outcome recon must give, and a table of how often it did.

Scene i is drawn from seed i (recon.photos.random_scenes) and is of kind SCHEDULE[i % 16]:
similar, affine, mirror, moving and vanishing scenes (with drawn lines and without), issue 17's
own scene (two boxes printed alike, the second smaller and turned 60-90° about a tilted axis;
alone and with nine manual pairs on the top faces), and four kinds that must be refused:
planar motion, all pairs on one plane, two views with a general K, one print on every face.
Each scene is rendered once per seed and size into OUT/scenes/WxH/ (a scene folder `recon run`
takes, with ground_truth.json and scene.json) and reused while its description is unchanged;
recon itself runs afresh every time, one subprocess per scene (a crash or a traceback is caught
and classified), --jobs at a time, each within --timeout seconds.

Outcomes:
- correct: a solvable scene solved with K within the bounds (focal error <= 1 %, principal
  point error <= 12 px), or a must-refuse scene refused (exit 2 with a ReconError);
- refused: a solvable scene refused with a ReconError (safe, but not a result);
- WRONG: a result written whose K misses the bounds, or any result on a must-refuse scene
  (but the repeated print's, where a result within the bounds is correct: see
  recon.photos.random_scenes);
- traceback: anything else (an uncaught exception, another exit status, a missing report);
- timeout: still running after --timeout seconds (killed).
The focal error is the largest of |fu - f|, |fv - f| and |skew| over the true f: a K whose
aspect or skew is off is as wrong as one whose focal length is.

Writes OUT/robustness.md (per kind: correct / refused / WRONG / traceback / timeout, the
refusal reasons, recon's seconds), OUT/scenes.csv and OUT/scenes.json (per scene: seed, kind,
scenario, parameters, outcome, focal and principal point errors, refusal reason, the last line
of stderr; the names end in -quick, -holdout or -only for those selections) and each run's
stdout, stderr and report.json under OUT/runs/WxH/seed-NNNNNNN/.

    python scripts/bench_robustness.py [--scenes 64] [--quick] [--holdout] [--only I ...]
        [--size 1600x1200] [--jobs N] [--timeout 1800] [--out out/robustness] [--keep-workspaces]

--quick runs scenes 0-15, one of each kind (the slow test's subset). --holdout runs the same
number of scenes from a disjoint seed range (HOLDOUT_START + i) that exists for exactly one
purpose: to check that what was tuned on the ordinary seeds holds on scenes nobody has looked
at. Do not debug or tune on holdout scenes; once one has been looked at to fix it, the range
is spent: move HOLDOUT_START on. The machine's load changes the seconds: they are not speed
results.
"""

from __future__ import annotations

import argparse
import csv
import json
import multiprocessing
import os
import re
import resource
import shutil
import signal
import subprocess
import sys
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed

import numpy as np

from benchlib import emit_table

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from recon.photos.random_scenes import (  # noqa: E402
    KINDS, MATCHABLE_AREA, MATCHABLE_INCIDENCE_DEG, SCHEDULE, Box, matchable_faces_in_view)

#: the first seed of the holdout range (a multiple of len(SCHEDULE): holdout scene i is of the
#: same kind as scene i). 1 000 000 was run once (README) and its failures then looked at: spent;
#: 2 000 000 was run once (6e77916) and one of its refusals is of the kind fixed since: spent;
#: 3 000 000 was run in four parts of 16 (README), 3 000 000-063 all seen: spent; 4 000 000-015
#: was run twice (README: before and after one session's changes, no scene looked at), its
#: outcomes known: spent; 4 000 016-031 up to 4 000 080-095 (16 each) and 4 000 096-159 (64)
#: were each run once (README), no scene looked at before: spent.
HOLDOUT_START = 4_000_160
#: bounds of a correct K: focal error (relative) and principal point error (px), issue 17
FOCAL_BOUND = 0.01
PRINCIPAL_POINT_BOUND_PX = 12.0
OUTCOMES = ("correct", "refused", "WRONG", "traceback", "timeout")
REFUSAL = re.compile(r"^recon: error: (.*) \[([a-z0-9_]+)\]\s*$")


def matchable_faces(truth: dict) -> list[int] | None:
    """The faces (FACES order, recon.photos.render) whose print can be matched between A and B:
    each of the two copies seen in two views or more as
    recon.photos.random_scenes.matchable_faces_in_view says (the sampler's own test: it draws
    solvable scenes so; scenes rendered before it did may not be). Pairs on fewer than two faces
    lie on one plane, which does not determine the 3-D map (ZWH05 needs points in general
    position). None for scenes without boxes (vanishing)."""
    if "A_corners" not in truth or "B_corners" not in truth:
        return None
    K = np.array(truth["K"], float)
    size, k1 = tuple(truth["image_size"]), float(truth["distortion"]["k1"])
    mirrored = np.linalg.det(np.array(truth["B_from_A"], float)[:3, :3]) < 0
    boxes = (Box(np.array(truth["A_corners"], float), ("p",) * 6),
             Box(np.array(truth["B_corners"], float), ("p",) * 6, mirrored=bool(mirrored)))
    seen = [sum(matchable_faces_in_view(box, np.array(c["cam_from_world_R"], float),
                                        np.array(c["cam_from_world_t"], float), K, k1, size)
                for c in truth["cameras"]) for box in boxes]
    return [f for f in range(6) if seen[0][f] >= 2 and seen[1][f] >= 2]


def scene_folder(out: str, size, seed: int) -> str:
    return os.path.join(out, "scenes", f"{size[0]}x{size[1]}", f"seed-{seed:07d}")


def prepared_scene(out: str, seed: int, kind: str, size) -> str:
    """The scene folder of ``seed``, rendered unless a render of the same description is there."""
    from recon.photos.random_scenes import scene_spec
    from recon.photos.render_random import RENDER_VERSION, render_scene

    spec = scene_spec(seed, kind, size)
    folder = scene_folder(out, size, seed)
    keys = ("seed", "kind", "size", "digest", "render_version")  # what makes the photos and labels
    want = json.loads(json.dumps({**spec.summary(), "render_version": RENDER_VERSION}))
    try:
        with open(os.path.join(folder, "scene.json")) as f:
            have = json.load(f)
        if all(have.get(k) == want[k] for k in keys):
            if have != want:  # the same photos, described differently (expected reasons, ...)
                with open(os.path.join(folder, "scene.json.tmp"), "w") as f:
                    json.dump(want, f, indent=1)
                os.replace(os.path.join(folder, "scene.json.tmp"), os.path.join(folder, "scene.json"))
            return folder
    except (OSError, ValueError):
        pass
    render_scene(spec, folder)
    return folder


def run_recon(scene: str, run_dir: str, recon_args: list, timeout: float | None) -> dict:
    """`recon run SCENE --out RUN_DIR --no-colmap ARGS` in a subprocess of this checkout's recon:
    its exit status, stdout, stderr, seconds (wall and CPU, all its threads), and whether it was
    killed at ``timeout``."""
    shutil.rmtree(run_dir, ignore_errors=True)
    os.makedirs(run_dir)
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "recon.cli", "run", scene, "--out", os.path.join(run_dir, "out"), "--no-colmap",
           *recon_args]
    t = time.perf_counter()
    used = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO,
                            start_new_session=True)
    try:
        stdout, stderr = proc.communicate(timeout=timeout)
        timed_out = False
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)  # recon and anything it started, nothing else
        stdout, stderr = proc.communicate()
        timed_out = True
    seconds = time.perf_counter() - t
    now = resource.getrusage(resource.RUSAGE_CHILDREN)  # this worker runs one recon at a time
    cpu = now.ru_utime + now.ru_stime - used.ru_utime - used.ru_stime
    for name, text in (("stdout.txt", stdout), ("stderr.txt", stderr)):
        with open(os.path.join(run_dir, name), "w") as f:
            f.write(text)
    return {"returncode": proc.returncode, "stdout": stdout, "stderr": stderr, "seconds": seconds,
            "cpu_seconds": cpu, "timed_out": timed_out}


def k_errors(K: np.ndarray, K_true: np.ndarray) -> tuple[float, float]:
    """(focal error, principal point error px) of K (3, 3) against the true K (square pixels,
    no skew): the largest of |fu - f|, |fv - f|, |s| over f, and the distance of the
    principal points."""
    f = 0.5 * (K_true[0, 0] + K_true[1, 1])
    focal = max(abs(K[0, 0] - K_true[0, 0]), abs(K[1, 1] - K_true[1, 1]), abs(K[0, 1] - K_true[0, 1])) / f
    return float(focal), float(np.linalg.norm(K[:2, 2] - K_true[:2, 2]))


def sigma_scores(K: np.ndarray, K_true: np.ndarray, K_std: dict | None) -> dict | None:
    """K's errors in units of recon's own σ (report.json ``K_std``): {fu, fv, u0, v0: (K - K_true) / σ},
    or None without a finite positive σ for each."""
    if not K_std:
        return None
    where = {"fu": (0, 0), "fv": (1, 1), "u0": (0, 2), "v0": (1, 2)}
    sig = {k: K_std.get(k) for k in where}
    if not all(isinstance(v, (int, float)) and np.isfinite(v) and v > 0 for v in sig.values()):
        return None
    return {k: round(float((K[i, j] - K_true[i, j]) / sig[k]), 2) for k, (i, j) in where.items()}


def classify(summary: dict, run: dict, report: dict | None, K_true: np.ndarray) -> dict:
    """The outcome of one run (see the module's docstring) and what it is based on."""
    lines = [ln for ln in run["stderr"].splitlines() if ln.strip()]
    out = {"outcome": None, "reason": None, "message": None, "focal_error": None, "principal_point_error_px": None,
           "K": None, "z": None, "stderr_last_line": lines[-1] if lines else ""}
    refusal = next((m for m in map(REFUSAL.match, reversed(lines)) if m), None)
    solve = summary["expect"] == "solve"
    if run["timed_out"]:
        out["outcome"] = "timeout"
    elif "Traceback (most recent call last)" in run["stderr"]:
        out["outcome"] = "traceback"
    elif run["returncode"] == 2 and refusal:
        out["message"], out["reason"] = refusal.groups()
        out["outcome"] = "refused" if solve else "correct"
    elif run["returncode"] == 0 and report is not None:
        K = np.array(report["K"], float)
        out["K"] = K.tolist()
        out["focal_error"], out["principal_point_error_px"] = k_errors(K, K_true)
        out["z"] = sigma_scores(K, K_true, report.get("K_std"))
        good = out["focal_error"] <= FOCAL_BOUND and out["principal_point_error_px"] <= PRINCIPAL_POINT_BOUND_PX
        out["outcome"] = "correct" if (solve or summary.get("result_may_be_right")) and good else "WRONG"
    else:  # exit 1 (an internal error said in one line), a signal, exit 0 without report.json
        out["outcome"] = "traceback"
    reasons = summary["expected_reasons"]
    out["reason_expected"] = (None if solve or out["reason"] is None or not reasons else out["reason"] in reasons)
    return out


def bench_scene(out: str, seed: int, kind: str, size, timeout: float | None, keep: bool) -> dict:
    """Render (or reuse) scene ``seed`` and run recon on it: its record for the table."""
    scene = prepared_scene(out, seed, kind, size)
    with open(os.path.join(scene, "scene.json")) as f:
        summary = json.load(f)
    with open(os.path.join(scene, "ground_truth.json")) as f:
        truth = json.load(f)
    K_true = np.array(truth["K"], float)
    run_dir = os.path.join(out, "runs", f"{size[0]}x{size[1]}", f"seed-{seed:07d}")
    run = run_recon(scene, run_dir, summary["recon_args"], timeout)
    report_path = os.path.join(run_dir, "out", "report.json")
    report = None
    if os.path.exists(report_path):
        with open(report_path) as f:
            report = json.load(f)
        shutil.copy(report_path, os.path.join(run_dir, "report.json"))
    if not keep:
        shutil.rmtree(os.path.join(run_dir, "out"), ignore_errors=True)
    return {"seed": seed, "kind": kind, "scenario": summary["scenario"], "expect": summary["expect"],
            "expected_reasons": summary["expected_reasons"], "parameters": summary["parameters"],
            "seconds": round(run["seconds"], 1), "cpu_seconds": round(run["cpu_seconds"], 1),
            "returncode": run["returncode"], "scene": scene, "matchable_faces": matchable_faces(truth),
            **classify(summary, run, report, K_true)}


def table(records: list[dict]) -> list[str]:
    """The Markdown table: one row per kind, then the solvable and must-refuse totals."""
    rows = ["| kind | scenario | expected | scenes | correct | refused | WRONG | traceback | timeout "
            "| refusal reasons | median s | max s |",
            "|---|---|---|---|---|---|---|---|---|---|---|---|"]

    def row(name, scenario, expect, recs):
        n = Counter(r["outcome"] for r in recs)
        reasons = Counter(r["reason"] for r in recs if r["reason"])
        secs = [r["seconds"] for r in recs]
        return (f"| {name} | {scenario} | {expect} | {len(recs)} | " + " | ".join(str(n[o]) for o in OUTCOMES)
                + " | " + (", ".join(f"{k} ×{v}" for k, v in reasons.most_common()) or "–")
                + f" | {np.median(secs):.0f} | {max(secs):.0f} |")

    for kind in KINDS:
        recs = [r for r in records if r["kind"] == kind]
        if recs:
            rows.append(row(kind, KINDS[kind].scenario, "refuse" if KINDS[kind].expect == "refuse" else "solve", recs))
    for expect, label in (("solve", "**all solvable**"), ("refuse", "**all must-refuse**")):
        recs = [r for r in records if r["expect"] == expect]
        if recs:
            rows.append(row(label, "", expect, recs))
    solvable = [r for r in records if r["expect"] == "solve"]
    n = Counter(r["outcome"] for r in records)
    if solvable:
        good = sum(r["outcome"] == "correct" for r in solvable)
        rows.append("")
        rows.append(f"Correct on {good} of {len(solvable)} solvable scenes ({100 * good / len(solvable):.0f} %; "
                    f"target ≥ 90 %); WRONG {n['WRONG']} (target 0); traceback {n['traceback']} (target 0); "
                    f"timeout {n['timeout']}.")
    two = [r for r in solvable if r.get("matchable_faces") is None or len(r["matchable_faces"]) >= 2]
    if solvable:
        good = sum(r["outcome"] == "correct" for r in two)
        one = Counter(r["outcome"] for r in solvable if r not in two)
        rows.append(f"Of the solvable scenes, {len(two)} show two faces or more that can be matched between A and B "
                    f"(each copy seen in two views at ≤ {MATCHABLE_INCIDENCE_DEG:.0f}° incidence and ≥ "
                    f"{100 * MATCHABLE_AREA:.1f} % of the image; vanishing scenes counted): correct on {good} of "
                    f"{len(two)} ({100 * good / max(len(two), 1):.0f} %). In the other {len(solvable) - len(two)} "
                    f"every pair lies on one face in practice (correct {one['correct']}, refused "
                    f"{one['refused']}, WRONG {one['WRONG']}).")
    z = np.abs([list(r["z"].values()) for r in solvable if r["outcome"] == "correct" and r.get("z")])
    if len(z):
        # |z| of a Gaussian: median 0.674, 95 % below 1.96: a σ that is right gives about those
        rows.append(f"recon's σ of K on the {len(z)} correct results: |error| / σ over fu, fv, u0, v0 has median "
                    f"{np.median(z):.2f} (0.67 if σ were exact), {100 * np.mean(z <= 1.96):.0f} % within 1.96 σ "
                    f"(95 %), {100 * np.mean(z <= 3):.0f} % within 3 σ, largest {z.max():.1f}; their RMS "
                    f"{np.sqrt(np.mean(z**2)):.2f} (1 if σ were exact: report.json's K_std_factor times this "
                    "would make it so).")
    rows.append(f"recon's CPU time over all scenes: {sum(r['cpu_seconds'] for r in records) / 60:.0f} min (all "
                "threads; on N idle cores the set takes about that over N).")
    return rows


def write_records(records: list[dict], out: str, suffix: str = "") -> None:
    with open(os.path.join(out, f"scenes{suffix}.json"), "w") as f:
        json.dump(records, f, indent=1)
    cols = ["seed", "kind", "scenario", "expect", "matchable_faces", "outcome", "seconds", "cpu_seconds", "returncode", "focal_error",
            "principal_point_error_px", "reason", "reason_expected", "stderr_last_line", "parameters"]
    with open(os.path.join(out, f"scenes{suffix}.csv"), "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for r in records:
            w.writerow([json.dumps(r[c]) if c == "parameters" else r[c] for c in cols])


def parse_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not WIDTHxHEIGHT") from None
    if w < 320 or h < 240:
        raise argparse.ArgumentTypeError(f"{text!r}: at least 320x240")
    return w, h


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenes", type=int, default=4 * len(SCHEDULE), help="scenes 0 .. N-1 (default %(default)s)")
    ap.add_argument("--quick", action="store_true", help=f"scenes 0-{len(SCHEDULE) - 1} only: one of each kind")
    ap.add_argument("--holdout", action="store_true", help=f"seeds {HOLDOUT_START} + i: scenes nobody tunes on")
    ap.add_argument("--only", type=int, nargs="+", metavar="I", help="these scene numbers only")
    ap.add_argument("--size", type=parse_size, default=(1600, 1200), help="WIDTHxHEIGHT (default 1600x1200)")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1, help="scenes at a time (default: the cores)")
    ap.add_argument("--timeout", type=float, default=1800.0, help="seconds per recon run, 0 for none (default 1800)")
    ap.add_argument("--out", default="out/robustness", help="output folder (default out/robustness)")
    ap.add_argument("--keep-workspaces", action="store_true", help="keep each run's recon output folder")
    ap.add_argument("--tabulate", nargs="+", metavar="JSON",
                    help="no runs: the table of these scenes*.json records together (the last record of a seed wins)")
    a = ap.parse_args(argv)
    if a.tabulate:
        return tabulate(a.tabulate, a.out, a.size)
    if a.scenes < 1 or a.jobs < 1:
        ap.error("--scenes and --jobs must be at least 1")
    numbers = a.only if a.only else range(len(SCHEDULE) if a.quick else a.scenes)
    base = HOLDOUT_START if a.holdout else 0
    todo = [(base + i, SCHEDULE[i % len(SCHEDULE)]) for i in numbers]
    suffix = "-only" if a.only else "-quick" if a.quick else ""
    suffix = "-holdout" + suffix if a.holdout else suffix
    from recon.photos.random_scenes import scene_spec

    for seed, kind in todo:  # a seed the sampler cannot place fails here, before hours of runs
        scene_spec(seed, kind, a.size)
    os.makedirs(a.out, exist_ok=True)
    records = []
    # spawn, not fork: a forked OpenCV (its thread pool) can hang in the child
    with ProcessPoolExecutor(a.jobs, mp_context=multiprocessing.get_context("spawn")) as pool:
        futures = {pool.submit(bench_scene, a.out, seed, kind, a.size, a.timeout or None, a.keep_workspaces): seed
                   for seed, kind in todo}
        for fut in as_completed(futures):
            r = fut.result()
            records.append(r)
            errs = (f" f {100 * r['focal_error']:.2f} %, pp {r['principal_point_error_px']:.1f} px"
                    if r["focal_error"] is not None else "")
            print(f"[{len(records)}/{len(todo)}] seed {r['seed']} {r['kind']}: {r['outcome']}"
                  f"{' (' + r['reason'] + ')' if r['reason'] else ''}{errs} in {r['seconds']:.0f} s"
                  + ("" if r["outcome"] in ("correct", "refused") else f" | {r['stderr_last_line'][:160]}"), flush=True)
    records.sort(key=lambda r: r["seed"])
    write_records(records, a.out, suffix)
    rows = table(records)
    title = (f"Robustness benchmark, {len(records)} scenes ({'holdout seeds' if a.holdout else 'seeds'} "
             f"{records[0]['seed']}-{records[-1]['seed']}), {a.size[0]}×{a.size[1]}")
    emit_table([title, "", *rows], a.out, f"robustness{suffix}.md")
    bad = sum(r["outcome"] in ("WRONG", "traceback") for r in records)
    return 1 if bad else 0


def tabulate(paths: list[str], out: str, size) -> int:
    """The table of earlier runs' records (``scenes*.json``), later files overriding earlier
    ones seed by seed, into OUT/robustness-combined.md; exit status as a run's."""
    by_seed = {}
    for path in paths:
        with open(path) as f:
            for r in json.load(f):
                # the scene beside the records (their paths are relative to where that run started)
                r["scene"] = os.path.join(os.path.dirname(os.path.abspath(path)), "scenes",
                                          *os.path.normpath(r["scene"]).split(os.sep)[-2:])
                by_seed[r["seed"]] = r
    records = [by_seed[k] for k in sorted(by_seed)]
    for r in records:
        with open(os.path.join(r["scene"], "ground_truth.json")) as f:
            truth = json.load(f)
        if "matchable_faces" not in r:
            r["matchable_faces"] = matchable_faces(truth)
        scenes, size_dir = os.path.split(os.path.dirname(r["scene"]))  # OUT/scenes/WxH/seed-N
        report = os.path.join(os.path.dirname(scenes), "runs", size_dir, os.path.basename(r["scene"]), "report.json")
        if r.get("z") is None and r.get("K") and os.path.exists(report):  # records from before the σ scores
            with open(report) as f:
                r["z"] = sigma_scores(np.array(r["K"], float), np.array(truth["K"], float), json.load(f).get("K_std"))
    os.makedirs(out, exist_ok=True)
    write_records(records, out, "-combined")
    title = f"Robustness benchmark, {len(records)} scenes (seeds {records[0]['seed']}-{records[-1]['seed']}), " \
            f"{size[0]}×{size[1]}"
    emit_table([title, "", *table(records)], out, "robustness-combined.md")
    return 1 if any(r["outcome"] in ("WRONG", "traceback") for r in records) else 0


if __name__ == "__main__":
    sys.exit(main())
