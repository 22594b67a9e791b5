"""The randomised scenes of the robustness benchmark (issue 17)."""

import json
import os

import cv2
import numpy as np
import pytest

from recon.photos.labels import load_labels
from recon.photos.random_scenes import KINDS, SCHEDULE, face_visibility, hull_px, scene_spec
from recon.photos.render import distort_points, project
from recon.photos.render_random import render_scene

#: corners (metres) of B against b_from_a applied to A's: the map is built from them in floats
MAP_TOL = 1e-9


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
