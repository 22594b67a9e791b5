"""The robustness benchmark (issue 17): its randomised scenes, how it judges a run, and the slow
test that runs its quick subset through ``recon run``."""

import importlib.util
import json
import os
import subprocess
import sys

import cv2
import numpy as np
import pytest

from recon.photos.labels import load_labels
from recon.photos.random_scenes import KINDS, OPPOSITE, SCHEDULE, face_visibility, hull_px, scene_spec
from recon.photos.render import FACES, distort_points, project
from recon.photos.render_random import render_scene

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SCRIPT = os.path.join(REPO, "scripts", "bench_robustness.py")

#: corners (metres) of B against b_from_a applied to A's: the map is built from them in floats
MAP_TOL = 1e-9


def bench():
    """scripts/bench_robustness.py as a module (scripts/ is not a package)."""
    sys.path.insert(0, os.path.dirname(SCRIPT))
    try:
        spec = importlib.util.spec_from_file_location("bench_robustness", SCRIPT)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(os.path.dirname(SCRIPT))
    return module


def test_one_cycle_of_the_schedule_holds_every_kind():
    """--quick runs one cycle (scenes 0-15): it must cover every scenario and every kind."""
    assert set(SCHEDULE) == set(KINDS)
    assert len(SCHEDULE) >= 12
    assert {k.scenario for k in KINDS.values()} == {"similar", "affine", "mirror", "moving", "vanishing"}
    assert {k for k, v in KINDS.items() if v.expect == "refuse"} == {
        "planar_motion", "one_plane", "two_views_general", "repeated_print"}


@pytest.mark.parametrize("seed", range(len(SCHEDULE)))
def test_scene_is_its_seed_and_holds_its_premise(seed):
    """The same seed gives the same scene; B is b_from_a A; every view shows the objects whole,
    their outlines apart; and the kind's premise holds: the motion's screw pitch is 0 for
    planar motion and a quarter of the box or more for the moving kind, the mirror map is a
    reflection, the objects share two adjacent faces seen twice (one for one_plane)."""
    kind = SCHEDULE[seed]
    spec, again = scene_spec(seed, kind, (800, 600)), scene_spec(seed, kind, (800, 600))
    assert spec.parameters == again.parameters
    for (R, t), (R2, t2) in zip(spec.poses, again.poses, strict=True):
        np.testing.assert_array_equal(R, R2)
        np.testing.assert_array_equal(t, t2)
    W, H = spec.size
    for R, t in spec.poses:
        for box in spec.objects.values():
            x = hull_px(box.corners, spec.K, R, t, spec.k1)
            assert (x >= 0).all() and (x[:, 0] <= W - 1).all() and (x[:, 1] <= H - 1).all()
    if spec.b_from_a is None:
        assert spec.scenario == "vanishing"
        return
    A, B = spec.objects["A"], spec.objects["B"]
    M, b = spec.b_from_a[:3, :3], spec.b_from_a[:3, 3]
    np.testing.assert_allclose(A.corners @ M.T + b, B.corners, atol=MAP_TOL)
    if spec.scenario in ("mirror", "moving"):
        np.testing.assert_allclose(M @ M.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(M) == pytest.approx(-1.0 if spec.scenario == "mirror" else 1.0)
    if spec.scenario == "moving":
        w, V = np.linalg.eig(M)
        axis = np.real(V[:, np.argmin(np.abs(w - 1))])
        pitch = abs(b @ axis)
        if kind == "planar_motion":
            assert pitch < 1e-12
        else:
            dims = np.linalg.norm(A.corners[[1, 2, 4]] - A.corners[0], axis=1)  # its three edges
            assert pitch >= 0.25 * dims.mean()
    shared = spec.parameters["shared_faces"]
    assert (shared == [1]) if kind == "one_plane" else len(shared) >= 2
    for f in shared:  # each shared face: in two views or more of each copy, ≤ 70° from its normal
        for box in (A, B):
            face = box.corners[list(FACES[f])]
            n = np.cross(face[1] - face[0], face[3] - face[0]) * (-1.0 if box.mirrored else 1.0)
            seen = 0
            for R, t in spec.poses:
                d = -R.T @ t - face.mean(0)
                seen += n @ d >= np.cos(np.radians(70.0)) * np.linalg.norm(n) * np.linalg.norm(d)
            assert seen >= 2, (f, seen)
    if kind != "one_plane":  # and two of them adjacent: the pairs span 3-D
        assert any(OPPOSITE[f] != g for f in shared for g in shared if f != g)


def test_rendered_scene_is_what_a_user_gives_recon(tmp_path):
    """A rendered scene: photos of the given size, labels.json that recon accepts with a rough
    outline around each object (every true corner inside it, none far outside: a margin of
    8-20 px plus jitter), nine manual pairs that land on the true points, and ground_truth.json
    with the spec's K."""
    seed = SCHEDULE.index("issue_top_pairs")
    spec = scene_spec(seed, "issue_top_pairs", (800, 600))
    render_scene(spec, str(tmp_path / "s"))
    names = sorted(os.listdir(tmp_path / "s" / "images"))
    assert len(names) == len(spec.poses)
    for n in names:
        assert cv2.imread(str(tmp_path / "s" / "images" / n)).shape == (600, 800, 3)
    labels = load_labels(str(tmp_path / "s" / "labels.json"), {n: (800, 600) for n in names})
    assert labels.scenario == "similar" and len(labels.pairs) == 9
    for m, n in enumerate(names):
        R, t = spec.poses[m]
        for key, box in spec.objects.items():
            poly = labels.polygons[n][key].astype(np.float32)
            for x in hull_px(box.corners, spec.K, R, t, spec.k1):
                # inside, or within the jitter (2 px per vertex, 3 σ, at 800 px: 0.5 scale) of the edge
                assert cv2.pointPolygonTest(poly, (float(x[0]), float(x[1])), True) > -3.0
            # and no vertex beyond the margin's 20 px (10 at this size) + the mitre (3×) + jitter
            hull = hull_px(box.corners, spec.K, R, t, spec.k1).astype(np.float32)
            assert all(cv2.pointPolygonTest(hull, (float(p[0]), float(p[1])), True) > -35.0 for p in poly)
    for a, _ in labels.pairs:  # A's clicks lie on A's top face in each view
        for n, xy in a.items():
            R, t = spec.poses[names.index(n)]
            assert face_visibility(spec.objects["A"], R, t)[1]
            corners = spec.objects["A"].corners[[4, 5, 7, 6]]  # the top face, in order
            top = distort_points(project(spec.K, R, t, corners)[0], spec.K, spec.k1).astype(np.float32)
            assert cv2.pointPolygonTest(top, (float(xy[0]), float(xy[1])), True) > 0
    gt = json.loads((tmp_path / "s" / "ground_truth.json").read_text())
    np.testing.assert_array_equal(np.array(gt["K"]), spec.K)
    assert json.loads((tmp_path / "s" / "scene.json").read_text())["expect"] == "solve"


def _run(stderr="", returncode=0, timed_out=False):
    return {"stderr": stderr, "returncode": returncode, "timed_out": timed_out}


K_TRUE = np.array([[1500.0, 0, 810], [0, 1500.0, 590], [0, 0, 1]])


@pytest.mark.parametrize("expect, run, K, outcome", [
    ("solve", _run(), K_TRUE + [[14, 0, 8], [0, -14, -8], [0, 0, 0]], "correct"),  # 0.93 %, 11.3 px
    ("solve", _run(), K_TRUE + [[0, 16, 0], [0, 0, 0], [0, 0, 0]], "WRONG"),  # skew 1.07 % of f
    ("solve", _run(), K_TRUE + [[0, 0, 9], [0, 0, 9], [0, 0, 0]], "WRONG"),  # principal point 12.7 px off
    ("solve", _run(), K_TRUE * [[1, 1, 1], [1, 0.17, 1], [1, 1, 1]], "WRONG"),  # issue 17's fv/fu
    ("refuse", _run(), K_TRUE, "WRONG"),  # any result on a must-refuse scene
    ("solve", _run("recon: error: Only 3 pairs. [too_few_correspondences]\n", 2), None, "refused"),
    ("refuse", _run("x\nrecon: error: The motion is planar. [planar_motion]\n", 2), None, "correct"),
    ("solve", _run("Traceback (most recent call last):\n  ...\nOSError: 0 points\n", 1), None, "traceback"),
    ("refuse", _run("recon: internal error in stage export: ...\n", 1), None, "traceback"),
    ("refuse", _run("usage: recon ...\nrecon: error: unrecognized arguments: --x\n", 2), None, "traceback"),
    ("solve", _run("", 0), None, "traceback"),  # exit 0 and no report.json
    ("solve", _run("features ...\n", -9, timed_out=True), None, "timeout"),
])
def test_classify(expect, run, K, outcome):
    b = bench()
    summary = {"expect": expect, "expected_reasons": ["planar_motion"] if expect == "refuse" else []}
    report = None if K is None else {"K": np.asarray(K).tolist()}
    got = b.classify(summary, run, report, K_TRUE)
    assert got["outcome"] == outcome
    if got["reason"] == "planar_motion":
        assert got["reason_expected"] is True


def test_a_repeated_print_result_is_judged_by_its_K():
    """On the repeated print a result within the bounds is right (the pairing a symmetry of the
    boxes makes is an affine map too), one outside them WRONG, and a refusal right; on the other
    must-refuse kinds any result is WRONG."""
    from recon.photos.random_scenes import KINDS

    b = bench()
    assert [k for k, v in KINDS.items() if v.result_may_be_right] == ["repeated_print"]
    summary = {"expect": "refuse", "expected_reasons": [], "result_may_be_right": True}
    off = K_TRUE + [[0, 0, 9], [0, 0, 9], [0, 0, 0]]
    for K, outcome in ((K_TRUE, "correct"), (off, "WRONG")):
        assert b.classify(summary, _run(), {"K": K.tolist()}, K_TRUE)["outcome"] == outcome
    refused = _run("recon: error: One plane. [coplanar_group]\n", 2)
    assert b.classify(summary, refused, None, K_TRUE)["outcome"] == "correct"


@pytest.mark.slow
def test_quick_subset_has_no_wrong_result_and_no_traceback(request, tmp_path):
    """scripts/bench_robustness.py --quick (scenes 0-15, every kind) through `recon run`: no
    result whose K misses the bounds, no result on a must-refuse scene, no crash (issue 17).
    Refusals of solvable scenes are counted by the benchmark's table, not failed here. No
    timeout: a hang shows as a hanging test rather than a wall-clock bound. The renders are
    kept in pytest's cache between runs (the script redoes a render whose description changed)."""
    cache = getattr(request.config, "cache", None)
    out = str(cache.mkdir("robustness")) if cache is not None else str(tmp_path)
    if os.path.exists(os.path.join(out, "scenes-quick.json")):
        os.remove(os.path.join(out, "scenes-quick.json"))  # an earlier run's
    env = dict(os.environ, PYTHONPATH=REPO + os.pathsep + os.environ.get("PYTHONPATH", ""))
    subprocess.run([sys.executable, SCRIPT, "--quick", "--jobs", "2", "--timeout", "0", "--out", out],
                   env=env, cwd=REPO, check=False)
    with open(os.path.join(out, "scenes-quick.json")) as f:
        records = json.load(f)
    assert len(records) == len(SCHEDULE)
    bad = [f"seed {r['seed']} {r['kind']}: {r['outcome']} ({r['reason'] or r['stderr_last_line']}; focal "
           f"{r['focal_error']}, pp {r['principal_point_error_px']} px)"
           for r in records if r["outcome"] in ("WRONG", "traceback", "timeout")]
    assert not bad, "\n".join(bad)
