"""The simulation of [ZWH05] (DESIGN.md §6), for every scenario of DESIGN.md §1.

A scene is three views of object 𝒳 (25 lattice points on each of three adjacent faces of a cube)
and 𝒴 = A 𝒳; image points get Gaussian noise; the metrics are the angles between lines that
should be parallel (affine stratum) and perpendicular (metric stratum), and the intrinsics.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field

import numpy as np

from .bundle import MetricModel, metric_bundle_adjustment
from .errors import ReconError
from .homography import standard_homography
from .linalg import apply_homography, homogeneous, project, rotation_from_axis_angle, unit_rows
from .stratify import stratified_reconstruction

PAPER_K = np.array([[1000.0, 0.1, 512.0], [0.0, 1000.0, 384.0], [0.0, 0.0, 1.0]])
IMAGE_SIZE = (1024, 768)
NOISE_LEVELS = (0.1, 0.2, 0.5, 0.8, 1.0, 1.2, 1.5)
SCENARIOS = ("affine", "similar", "mirror", "moving", "vanishing")
FACE_NAMES = ("z=3", "x=-2", "y=-2")


def _axis(v) -> np.ndarray:
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


def paper_poses() -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera rotations (3, 3, 3) and centres (3, 3) of the paper's three views."""
    R = np.stack([
        np.eye(3),
        rotation_from_axis_angle(_axis([0.316, 0.949, 0.0]) * (-np.pi / 4)),
        rotation_from_axis_angle(_axis([0.943, 0.236, 0.236]) * (np.pi / 4)),
    ])
    C = np.array([[0.0, 0.0, 0.0], [-4.0, 2.0, 1.0], [1.0, -6.5, -1.0]])
    return R, C


def cube_faces() -> np.ndarray:
    """Lattice points (3, 5, 5, 3) of the faces z = 3, x = -2, y = -2 of the cube.

    ``faces[f, a, b]``: lines of constant a run along direction 1 of face f, lines of constant
    b along direction 0.
    """
    g = np.arange(-2.0, 3.0)
    a, b = np.meshgrid(g, g, indexing="ij")
    return np.stack([
        np.stack([a, b, np.full_like(a, 3.0)], -1),
        np.stack([np.full_like(a, -2.0), a, b + 5.0], -1),
        np.stack([a, np.full_like(a, -2.0), b + 5.0], -1),
    ])


@dataclass(frozen=True)
class Scene:
    """A synthetic scene: ground truth and clean observations.

    K (3, 3); rotations (M, 3, 3), translations (M, 3) (cam_from_world); points (N, 4)
    homogeneous (the 75 face points of 𝒳, then those of 𝒴, then any points at infinity);
    observations (M, N, 2) noise-free pixels; correspondences (P, 2); at_infinity (N,);
    affine (4, 4) the true A; faces_x (3, 25) column indices of 𝒳's face points.
    """

    K: np.ndarray
    rotations: np.ndarray
    translations: np.ndarray
    points: np.ndarray
    observations: np.ndarray
    correspondences: np.ndarray
    at_infinity: np.ndarray
    affine: np.ndarray
    faces_x: np.ndarray
    scenario: str = "affine"
    intrinsics: str = "general"
    meta: dict = field(default_factory=dict)

    def cameras(self) -> np.ndarray:
        """(M, 3, 4) = K [R | t]."""
        return self.K @ np.concatenate([self.rotations, self.translations[:, :, None]], axis=2)


def random_rotation(rng: np.random.Generator) -> np.ndarray:
    """Uniform random rotation (3, 3)."""
    q = unit_rows(rng.normal(size=4))
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _linear_part(scenario: str, rng: np.random.Generator) -> np.ndarray:
    if scenario == "affine":
        return rng.uniform(-1.0, 1.0, (3, 3))
    if scenario == "similar":
        return rng.uniform(0.5, 0.8) * random_rotation(rng)
    if scenario == "mirror":  # improper orthogonal: a reflection composed with a rotation
        return random_rotation(rng) @ np.diag([1.0, 1.0, -1.0]) @ random_rotation(rng)
    if scenario == "moving":
        return random_rotation(rng)
    raise ReconError("bad_scenario", f"scenario={scenario!r} is not one of {SCENARIOS}.")


def _inside(cams: np.ndarray, X3: np.ndarray) -> np.ndarray:
    """Whether each of C placements of n points, X3 (C, n, 3), is in front of all cameras
    (M, 3, 4) and projects inside all images -> (C,) bool."""
    x = X3[:, None] @ np.swapaxes(cams[:, :, :3], 1, 2) + cams[None, :, None, :, 3]  # (C, M, n, 3)
    front = (x[..., 2] > 0.1).all(axis=(1, 2))
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = x[..., :2] / x[..., 2:]
    W, H = IMAGE_SIZE
    inside = (uv[..., 0] >= 0) & (uv[..., 0] < W) & (uv[..., 1] >= 0) & (uv[..., 1] < H)
    return front & inside.all(axis=(1, 2))


def _placement(cams: np.ndarray, Yc: np.ndarray, centre_offset: np.ndarray, rng: np.random.Generator,
               moving_axis: np.ndarray | None, tries: int = 200) -> np.ndarray | None:
    """The first of ``tries`` random centres c that puts the centred points Yc (n, 3) inside
    every image, as b = c - ``centre_offset``; None when none does. With ``moving_axis`` a
    translation b too close to orthogonal to it is skipped (the motion must stay non-planar).

    The candidates are tested together, and the stream ``rng`` is left as drawing them one at a
    time until the first that fits would leave it.
    """
    state = rng.bit_generator.state
    lo, hi = [-3.0, -3.0, 6.0], [3.0, 3.0, 16.0]
    c = rng.uniform(lo, hi, (tries, 3))
    b = c - centre_offset
    ok = np.ones(tries, bool)
    if moving_axis is not None:
        ok = np.abs(b @ moving_axis) >= 0.3 * np.linalg.norm(b, axis=1)
    # Most candidates put a point outside; the points extreme along an axis show it at a
    # fraction of the cost of all of them, and only the candidates that keep those inside are
    # tested on every point (the same decisions, taken on fewer points).
    probe = np.unique(np.concatenate([Yc.argmin(axis=0), Yc.argmax(axis=0)]))
    ok[ok] = _inside(cams, Yc[probe][None] + c[ok, None, :])
    ok[ok] = _inside(cams, Yc[None] + c[ok, None, :])
    if not ok.any():
        return None
    k = int(np.argmax(ok))
    rng.bit_generator.state = state
    rng.uniform(lo, hi, (k + 1, 3))
    return b[k]


def make_scene(scenario: str = "affine", rng: np.random.Generator | int | None = 0) -> Scene:
    """The paper's scene for one scenario, with a random A (or vanishing points).

    ``affine``: B uniform in [-1, 1]; ``similar``: scale 0.5–0.8 times a rotation;
    ``mirror``: an improper orthogonal B; ``moving``: a rotation (a rigid motion whose
    translation is not orthogonal to the axis); ``vanishing``: 𝒳 = three vanishing points and
    two cube points, 𝒴 = the same vanishing points and two other cube points. In every case
    the translation is drawn until all of 𝒴 projects inside all three images.
    """
    rng = np.random.default_rng(rng)
    R, C = paper_poses()
    t = -np.einsum("mij,mj->mi", R, C)
    K = PAPER_K.copy()
    cams = K @ np.concatenate([R, t[:, :, None]], axis=2)
    faces = cube_faces().reshape(3, 25, 3)
    X3 = faces.reshape(-1, 3)
    n = len(X3)
    if scenario == "vanishing":
        dirs = unit_rows(np.array([[1.0, 0.2, 2.0], [-0.3, 1.0, 2.0], [-0.6, -0.5, 2.0]]))
        pts = np.vstack([homogeneous(X3), np.hstack([dirs, np.zeros((3, 1))])])
        inf = np.zeros(len(pts), bool)
        inf[n:] = True
        v = n + np.arange(3)
        # X = {v1, v2, v3, p4, p5}, Y = {v1, v2, v3, p6, p7}: four cube corners off one plane
        p = [0, 24, 25 + 24, 50 + 20]
        corr = np.array([[v[0], v[0]], [v[1], v[1]], [v[2], v[2]], [p[0], p[2]], [p[1], p[3]]])
        A = np.eye(4)
        obs = project(cams, pts)
        return Scene(K, R, t, pts, obs, corr, inf, A, np.arange(n).reshape(3, 25), scenario)
    for _ in range(1000):
        B = _linear_part(scenario, rng)
        if abs(np.linalg.det(B)) < 0.05:
            continue
        if scenario == "moving":
            axis = _axis(np.real(np.linalg.eig(B)[1][:, np.argmin(np.abs(np.linalg.eigvals(B) - 1))]))
        Yc = (X3 - X3.mean(0)) @ B.T
        b = _placement(cams, Yc, B @ X3.mean(0), rng, axis if scenario == "moving" else None)
        if b is not None:
            A = np.eye(4)
            A[:3, :3], A[:3, 3] = B, b
            Y3 = X3 @ B.T + b
            pts = homogeneous(np.vstack([X3, Y3]))
            corr = np.stack([np.arange(n), n + np.arange(n)], axis=1)
            obs = project(cams, pts)
            return Scene(
                K, R, t, pts, obs, corr, np.zeros(2 * n, bool), A,
                np.arange(n).reshape(3, 25), scenario,
            )
    raise ReconError("scene_not_found", "Could not place 𝒴 inside all three images; try another seed.")


def _angle(u: np.ndarray, v: np.ndarray) -> float:
    """Unsigned angle (degrees, 0..90) between line directions u, v (3,)."""
    c = abs(float(u @ v) / (np.linalg.norm(u) * np.linalg.norm(v)))
    return float(np.degrees(np.arccos(min(c, 1.0))))


def _direction(P: np.ndarray) -> np.ndarray:
    """Principal direction (3,) of points (k, 3)."""
    return np.linalg.svd(P - P.mean(0))[2][0]


def parallel_angles(face_points: np.ndarray) -> np.ndarray:
    """Mean angle (6,) between lines of one direction on one face; 0 when parallel.

    ``face_points`` (3, 5, 5, 3): for each face f and direction d, the 5 lattice lines of
    that direction, and the mean of the 10 pairwise angles between them.
    """
    out = []
    for f in range(3):
        for d in range(2):
            lines = face_points[f] if d == 0 else np.swapaxes(face_points[f], 0, 1)
            dirs = [_direction(line) for line in lines]
            out.append(np.mean([_angle(dirs[a], dirs[b]) for a in range(5) for b in range(a + 1, 5)]))
    return np.array(out)


def perpendicular_angles(face_points: np.ndarray) -> np.ndarray:
    """Angles (6,): the two line directions on each face, then the three pairs of faces; 90°."""
    out, normals = [], []
    for f in range(3):
        d = []
        for dd in range(2):
            lines = face_points[f] if dd == 0 else np.swapaxes(face_points[f], 0, 1)
            dirs = [_direction(line) for line in lines]
            dirs = [u * np.sign(u @ dirs[0]) for u in dirs]
            d.append(np.mean(dirs, axis=0))
        out.append(_angle(d[0], d[1]))
        P = face_points[f].reshape(-1, 3)
        normals.append(np.linalg.svd(P - P.mean(0))[2][2])
    for a, b in ((0, 1), (0, 2), (1, 2)):
        out.append(_angle(normals[a], normals[b]))
    return np.array(out)


def _face_points(points: np.ndarray, scene: Scene) -> np.ndarray:
    P = points[scene.faces_x.reshape(-1)]
    return (P[:, :3] / P[:, 3:]).reshape(3, 5, 5, 3)


@dataclass(frozen=True)
class TrialResult:
    """One trial: ``ok`` False with ``reason`` on a ReconError."""

    ok: bool
    reason: str = ""
    intrinsics: np.ndarray | None = None  # (5,) fu, fv, u0, v0, s
    parallel: np.ndarray | None = None  # (6,)
    perpendicular: np.ndarray | None = None  # (6,)
    seconds: float = 0.0


def run_trial(scenario: str, noise: float, seed, *, refine: bool = True) -> TrialResult:
    """Make a scene, add noise, reconstruct, and measure; seeds are fully determined by ``seed``."""
    ss = np.random.SeedSequence(seed)
    scene_rng, noise_rng, algo_rng = (np.random.default_rng(s) for s in ss.spawn(3))
    scene = make_scene(scenario, scene_rng)
    obs = scene.observations + noise_rng.normal(0.0, noise, scene.observations.shape)
    t0 = time.perf_counter()
    try:
        res = stratified_reconstruction(
            obs, scene.correspondences, at_infinity=scene.at_infinity, refine=refine, rng=algo_rng,
        )
    except ReconError as e:
        return TrialResult(False, e.reason, seconds=time.perf_counter() - t0)
    seconds = time.perf_counter() - t0
    K = res.K
    # Affine stratum seen through the true K: only its affine errors remain.
    aff = res.affine
    Kn = aff.normalized_from_pixel @ scene.K
    H = np.eye(4)
    H[:3, :3] = np.linalg.inv(Kn)
    pa = _face_points(aff.points @ H.T, scene)
    pm = _face_points(res.points, scene)
    return TrialResult(
        True,
        intrinsics=np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]]),
        parallel=parallel_angles(pa),
        perpendicular=perpendicular_angles(pm),
        seconds=seconds,
    )


def ground_truth_bundle_adjustment(scenario: str, noise: float, seed) -> np.ndarray:
    """Intrinsics (5,) of the metric bundle adjustment started from the ground truth.

    Same scene and noise as :func:`run_trial` with the same seed: the reference for
    statistical efficiency (the best any method can do on that data).
    """
    ss = np.random.SeedSequence(seed)
    scene_rng, noise_rng, _ = (np.random.default_rng(s) for s in ss.spawn(3))
    scene = make_scene(scenario, scene_rng)
    obs = scene.observations + noise_rng.normal(0.0, noise, scene.observations.shape)
    model = MetricModel(
        K=scene.K, radial=0.0, rotations=scene.rotations, translations=scene.translations,
        affine=scene.affine, points=unit_rows(scene.points),
    )
    out, _ = metric_bundle_adjustment(model, obs, pairs=scene.correspondences, at_infinity=scene.at_infinity)
    K = out.K
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]])


def _task(args):
    scenario, noise, seed, refine = args
    return run_trial(scenario, noise, seed, refine=refine)


def run_simulation(
    noise_levels=NOISE_LEVELS, trials: int = 100, seed: int = 0, scenario: str = "affine", *,
    refine: bool = True, workers: int | None = None, progress: bool = False,
) -> dict:
    """All trials at all noise levels, in parallel over the cores.

    Returns
    -------
    dict
        ``{"scenario", "seed", "refine", "levels": [{"noise", "trials", "failures",
        "failure_reasons", "seconds_per_trial", "intrinsics": {"fu"|"fv"|"u0"|"v0"|"s":
        {"mean", "std"}}, "parallel_deg": {"mean": [6], "std": [6]}, "perpendicular_deg":
        {"mean": [6], "std": [6]}}], "truth": {...}, "seconds": total}``. Trial k at level l uses
        the seed sequence (seed, l, k).
    """
    if scenario not in SCENARIOS:
        raise ReconError("bad_scenario", f"scenario={scenario!r} is not one of {SCENARIOS}.")
    if trials < 1:
        raise ReconError("bad_trials", f"trials={trials} but at least 1 is needed.")
    tasks = [(scenario, float(s), [seed, li, k], refine) for li, s in enumerate(noise_levels) for k in range(trials)]
    t0 = time.perf_counter()
    workers = workers or os.cpu_count() or 1
    results = _map(tasks, workers, progress)
    levels = []
    for li, s in enumerate(noise_levels):
        rs = results[li * trials : (li + 1) * trials]
        good = [r for r in rs if r.ok]
        reasons: dict[str, int] = {}
        for r in rs:
            if not r.ok:
                reasons[r.reason] = reasons.get(r.reason, 0) + 1
        entry = {
            "noise": float(s),
            "trials": trials,
            "failures": trials - len(good),
            "failure_reasons": reasons,
            "seconds_per_trial": float(np.mean([r.seconds for r in rs])),
        }
        if good:
            I = np.array([r.intrinsics for r in good])
            entry["intrinsics"] = {
                k: {"mean": float(I[:, c].mean()), "std": float(I[:, c].std())}
                for c, k in enumerate(("fu", "fv", "u0", "v0", "s"))
            }
            for key, attr in (("parallel_deg", "parallel"), ("perpendicular_deg", "perpendicular")):
                V = np.array([getattr(r, attr) for r in good])
                entry[key] = {"mean": V.mean(0).tolist(), "std": V.std(0).tolist()}
        levels.append(entry)
    K = PAPER_K
    return {
        "scenario": scenario,
        "seed": seed,
        "refine": refine,
        "truth": {"fu": K[0, 0], "fv": K[1, 1], "u0": K[0, 2], "v0": K[1, 2], "s": K[0, 1]},
        "levels": levels,
        "seconds": time.perf_counter() - t0,
    }


def _map(tasks, workers, progress):
    """The trials' results in the order of ``tasks``, over ``workers`` processes.

    Every trial draws from its own seed sequence and runs with one BLAS thread, in the parent
    or in a worker alike, so its sums are taken in one order: the results do not depend on
    the number of workers.
    """
    from threadpoolctl import threadpool_limits

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(tasks), unit="trial", desc="simulate")
    out = []
    if workers == 1:
        with threadpool_limits(1):
            for t in tasks:
                out.append(_task(t))
                if bar:
                    bar.update()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("fork"), initializer=_single_thread) as pool:
            for r in pool.map(_task, tasks, chunksize=4):
                out.append(r)
                if bar:
                    bar.update()
    if bar:
        bar.close()
    return out


def _single_thread():
    """Worker initialiser: one BLAS thread per process (the parallelism is over trials)."""
    from threadpoolctl import threadpool_limits

    threadpool_limits(1)


def format_tables(summary: dict) -> str:
    """The three tables of the paper's experiment as text."""
    lines = []
    truth = summary["truth"]
    lines.append(f"scenario: {summary['scenario']}   refine: {summary['refine']}   truth: "
                 + ", ".join(f"{k}={v:g}" for k, v in truth.items()))
    lines.append("")
    lines.append("Affine stratum: angle (deg) between lines that should be parallel, mean ± std")
    groups = [f"{f} d{d}" for f in FACE_NAMES for d in (0, 1)]
    lines.append("noise  fail  " + "  ".join(f"{g:>14}" for g in groups))
    for L in summary["levels"]:
        row = f"{L['noise']:5.2f}  {L['failures']:4d}  "
        if "parallel_deg" in L:
            row += "  ".join(f"{m:6.3f} ± {s:5.3f}" for m, s in zip(L["parallel_deg"]["mean"], L["parallel_deg"]["std"]))
        lines.append(row)
    lines.append("")
    lines.append("Metric stratum: angle (deg) that should be 90, mean ± std")
    names = [f"in {f}" for f in FACE_NAMES] + ["z3/x-2", "z3/y-2", "x-2/y-2"]
    lines.append("noise  " + "  ".join(f"{g:>15}" for g in names))
    for L in summary["levels"]:
        row = f"{L['noise']:5.2f}  "
        if "perpendicular_deg" in L:
            row += "  ".join(f"{m:7.3f} ± {s:5.3f}" for m, s in zip(L["perpendicular_deg"]["mean"], L["perpendicular_deg"]["std"]))
        lines.append(row)
    lines.append("")
    lines.append("Intrinsics, mean ± std")
    lines.append("noise  " + "  ".join(f"{k:>18}" for k in ("fu", "fv", "u0", "v0", "s")) + "   s/trial")
    for L in summary["levels"]:
        row = f"{L['noise']:5.2f}  "
        if "intrinsics" in L:
            row += "  ".join(f"{L['intrinsics'][k]['mean']:9.2f} ± {L['intrinsics'][k]['std']:6.2f}" for k in ("fu", "fv", "u0", "v0", "s"))
        row += f"   {L['seconds_per_trial']:.3f}"
        lines.append(row)
    return "\n".join(lines)


def write_plots(summary: dict, directory: str) -> list[str]:
    """PNG plots of standard deviation against noise, like the paper's figures."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(directory, exist_ok=True)
    levels = [L for L in summary["levels"] if "intrinsics" in L]
    noise = [L["noise"] for L in levels]
    paths = []
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for k in ("fu", "fv", "u0", "v0", "s"):
        ax.plot(noise, [L["intrinsics"][k]["std"] for L in levels], "o-", label=k)
    ax.set(xlabel="noise (px)", ylabel="std (px)", title=f"Intrinsics ({summary['scenario']})")
    ax.legend()
    fig.tight_layout()
    paths.append(os.path.join(directory, "intrinsics_std.png"))
    fig.savefig(paths[-1], dpi=120)
    plt.close(fig)
    for key, title in (("parallel_deg", "Parallel lines (affine)"), ("perpendicular_deg", "Right angles (metric)")):
        fig, ax = plt.subplots(figsize=(5, 3.5))
        for g in range(6):
            ax.plot(noise, [L[key]["std"][g] for L in levels], "o-", label=f"group {g + 1}")
        ax.set(xlabel="noise (px)", ylabel="std (deg)", title=title)
        ax.legend(fontsize=7)
        fig.tight_layout()
        paths.append(os.path.join(directory, f"{key}_std.png"))
        fig.savefig(paths[-1], dpi=120)
        plt.close(fig)
    return paths


def random_scene(
    num_points: int = 200,
    num_views: int = 5,
    rng: np.random.Generator | int | None = 0,
    *,
    scenario: str = "affine",
    missing: float = 0.0,
    K: np.ndarray | None = None,
) -> Scene:
    """A random scene: two groups of ``num_points // 2`` points, Y = A X, seen by M cameras.

    Cameras look at the origin from a ring of radius 10 (heights and roll varied); X is a
    random cloud in a 2-unit box left of the origin, Y = A X placed right of it.
    ``scenario="reflection"`` (not one of the paper's) makes A a pure reflection in a plane
    through the origin, as a plane mirror gives. ``missing``
    is the probability that an observation is dropped (NaN); every point keeps at least two
    views. No noise is added.
    """
    rng = np.random.default_rng(rng)
    K = PAPER_K.copy() if K is None else K
    half = num_points // 2
    X3 = rng.uniform(-1.0, 1.0, (half, 3)) + np.array([-1.2, 0.0, 0.0])
    B, b = _random_affine_map(scenario, X3, rng)
    Y3 = X3 @ B.T + b
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = B, b
    pts = homogeneous(np.vstack([X3, Y3]))
    R, t = _ring_poses(num_views, rng)
    pts, A, R, t = _in_camera0_frame(pts, A, R, t)
    obs = project(K @ np.concatenate([R, t[:, :, None]], axis=2), pts)
    if missing > 0:
        drop = rng.random(obs.shape[:2]) < missing
        drop[:2] = False  # views 0 and 1 see everything: the start pair always exists
        obs[drop] = np.nan
    corr = np.stack([np.arange(half), half + np.arange(half)], axis=1)
    return Scene(K, R, t, pts, obs, corr, np.zeros(len(pts), bool), A, np.zeros((0, 25), int), scenario)


def _random_affine_map(scenario: str, X3: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The linear part B (3, 3) and translation b (3,) of a random A of the scenario that
    places Y = B X + b (X3 (n, 3)) right of the origin; for ``"reflection"``, a pure
    reflection in a plane through the origin."""
    if scenario == "reflection":  # a pure reflection in a plane through the origin (a plane mirror)
        n = np.array([1.0, rng.normal(0, 0.2), rng.normal(0, 0.2)])
        n /= np.linalg.norm(n)
        B = np.eye(3) - 2.0 * np.outer(n, n)
        b = np.zeros(3)
    else:
        B = _linear_part(scenario, rng) if scenario != "vanishing" else np.eye(3)
        while abs(np.linalg.det(B)) < 0.2:
            B = _linear_part(scenario, rng)
        b = np.array([1.2, 0.0, 0.0]) - B @ X3.mean(0)
    return B, b


def _ring_poses(num_views: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (M, 3, 3) and translations (M, 3) of cameras on a ring of radius 10 looking at
    the origin. Azimuth, elevation and roll all vary, so that the rotation axes differ:
    rotations about one axis only are a critical motion for self-calibration."""
    R, t = [], []
    for m in range(num_views):
        az = -0.6 + 1.2 * m / max(num_views - 1, 1) + rng.normal(0, 0.05)
        el = rng.uniform(-0.5, 0.5) if m else 0.0
        C = 10.0 * np.array([np.sin(az) * np.cos(el), np.sin(el), -np.cos(az) * np.cos(el)])
        z = -C / np.linalg.norm(C)
        roll = rng.uniform(-0.6, 0.6) if m else 0.0
        up = np.array([np.sin(roll), np.cos(roll), 0.0])
        x = np.cross(up, z)
        x /= np.linalg.norm(x)
        y = np.cross(z, x)
        Rm = np.stack([x, y, z])
        R.append(Rm)
        t.append(-Rm @ C)
    return np.array(R), np.array(t)


def _in_camera0_frame(pts: np.ndarray, A: np.ndarray, R: np.ndarray, t: np.ndarray) -> tuple:
    """Points (N, 4), A (4, 4) and poses (M, 3, 3), (M, 3) with camera 0's frame as the world."""
    G = np.eye(4)
    G[:3, :3], G[:3, 3] = R[0], t[0]  # cam0_from_world
    Ginv = np.linalg.inv(G)
    R0, t0 = R[0], t[0]
    return pts @ G.T, G @ A @ Ginv, R @ R0.T, t - np.einsum("mij,j->mi", R @ R0.T, t0)


def random_planes(rng: np.random.Generator, k: int) -> np.ndarray:
    """k planes n (k, 3), nᵀx = 1, facing the reference camera at distances 4–10."""
    normals = rng.normal(size=(k, 3)) * 0.3 + np.array([0, 0, 1.0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / rng.uniform(4, 10, (k, 1))


def random_motion(rng: np.random.Generator, pure_translation: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """(R, t): identity or a rotation of 0.1–0.5 rad about a random axis; t standard normal."""
    if pure_translation:
        return np.eye(3), rng.normal(size=3)
    w = rng.normal(size=3)
    w *= rng.uniform(0.1, 0.5) / np.linalg.norm(w)
    return rotation_from_axis_angle(w), rng.normal(size=3)


def planar_patch_scene(
    rng: np.random.Generator, *, K: np.ndarray, k: int = 8, points: int = 12,
    radius: float = 30.0, noise: float = 1.0,
) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]]]:
    """Two views of k planes, each seen as a small square patch (half-size ``radius`` px).

    Returns the true homographies (k of (3, 3)) and the noisy matches, one (x1, x2) pair of
    (points, 2) arrays per plane, for :mod:`recon.homography`.
    """
    R, t = random_motion(rng)
    t = t / np.linalg.norm(t)
    true, pairs = [], []
    for n in random_planes(rng, k):
        H = standard_homography(K, R, t, n)
        c = rng.uniform([150, 150], [850, 600])
        x1 = c + rng.uniform(-radius, radius, (points, 2))
        x2 = apply_homography(H, x1)
        pairs.append((x1 + rng.normal(0, noise, x1.shape), x2 + rng.normal(0, noise, x2.shape)))
        true.append(H)
    return true, pairs


def moved_patch_scene(
    rng: np.random.Generator, *, K: np.ndarray, k: int = 8, points=12, radius: float = 30.0,
    noise: float = 1.0, moved: int = 1, turn_deg=(2.0, 10.0), shift=(0.02, 0.1),
) -> tuple[list[np.ndarray], list[tuple[np.ndarray, np.ndarray]], tuple]:
    """:func:`planar_patch_scene` where ``moved`` of the k planes moved between the two views.

    A moved plane turned by ``turn_deg`` (uniform, degrees) about a random axis through its
    patch's centre on the plane and shifted by ``shift`` (uniform) times that point's depth in
    a random direction; its homography is still a standard one, of the motion composed with
    its own. ``points`` is one count or k counts (one per plane).

    Returns the true homographies (k of (3, 3)), the noisy matches (k (x1, x2) pairs of
    (points_p, 2)) and the moved planes' indices (ascending).
    """
    R, t = random_motion(rng)
    t = t / np.linalg.norm(t)
    counts = np.broadcast_to(np.asarray(points, int), (k,))
    which = tuple(sorted(int(p) for p in rng.choice(k, moved, replace=False)))
    true, pairs = [], []
    for p, n in enumerate(random_planes(rng, k)):
        c = rng.uniform([150, 150], [850, 600])
        Rp, tp = R, t
        if p in which:
            ray = np.linalg.solve(K, np.array([c[0], c[1], 1.0]))
            X = ray / (n @ ray)  # the patch centre on the plane, camera-1 frame
            w = rng.normal(size=3)
            turn = rotation_from_axis_angle(w * np.deg2rad(rng.uniform(*turn_deg)) / np.linalg.norm(w))
            step = unit_rows(rng.normal(size=3)) * rng.uniform(*shift) * X[2]
            Rp, tp = R @ turn, R @ (X - turn @ X + step) + t  # X' = turn (X - Xc) + Xc + step
        H = standard_homography(K, Rp, tp, n)
        x1 = c + rng.uniform(-radius, radius, (counts[p], 2))
        x2 = apply_homography(H, x1)
        pairs.append((x1 + rng.normal(0, noise, x1.shape), x2 + rng.normal(0, noise, x2.shape)))
        true.append(H)
    return true, pairs, which
