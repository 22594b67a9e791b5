"""The ``moving`` scenario end to end: fixed cameras, an object before and after a rigid motion."""

import json
import os
import shutil

import numpy as np
import pytest

from recon import ReconError
from recon.photos.photoset import list_images
from recon.photos.pipeline import run
from recon.photos.render import make_moving
from recon.photos.report import PHOTO_SIGMA_FACTOR

from .conftest import render_scene, run_scene

#: 800×600, three fixed cameras (full K): what recon must reach. The weakest geometry of the
#: suite; with A adjusted as a rigid motion recon gets 0.8 % and 1.2 px here (with a general
#: affine A it was 3.1 % and 27 px, and these bounds were 4 % and 30 px)
FOCAL_REL_TOL = 0.02
PRINCIPAL_POINT_TOL_PX = 8.0
#: bounds in σ are of the metric adjustment's σ (report.json's K_std over its factor)
PRINCIPAL_POINT_MAX_SIGMA = 4.0
K1_REL_TOL = 0.15
CAMERA_CENTER_REL_TOL = 0.01


@pytest.fixture(scope="module")
def moving_scene(tmp_path_factory):
    return render_scene(tmp_path_factory, "moving_block", make_moving, (800, 600), 3, 0)


@pytest.fixture(scope="module")
def moving_report(moving_scene):
    return run_scene(moving_scene, colmap=False)


def test_layout_lists_before_then_after(moving_scene):
    names, _, size = list_images(str(moving_scene / "images"), read=False)
    assert names == [f"before/cam{k}.jpg" for k in (1, 2, 3)] + [f"after/cam{k}.jpg" for k in (1, 2, 3)]
    assert size == (800, 600)


def test_moving_against_ground_truth(moving_report):
    rep, out = moving_report
    assert rep["scenario"] == "moving" and rep["num_images_used"] == 3  # one view per camera
    assert rep["intrinsics_model"] == "general"
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < FOCAL_REL_TOL
    assert g["principal_point_error_px"] < PRINCIPAL_POINT_TOL_PX
    assert g["principal_point_error_sigma"] < PRINCIPAL_POINT_MAX_SIGMA / PHOTO_SIGMA_FACTOR  # in K_std's σ
    assert g["k1_rel_error"] < K1_REL_TOL
    assert max(g["camera_center_rel_error"]) < CAMERA_CENTER_REL_TOL
    # a rigid motion: Ĥ has the defective double eigenvalue of DESIGN.md's lemma (noise splits it
    # into a close pair), and the plane at infinity is the least singular vector there
    affine = rep["diagnostics"]["affine"]
    assert affine["rule"] == "defective_double_eigenvalue"
    moduli = sorted(abs(complex(*e)) for e in affine["eigenvalues"])
    assert moduli[-1] / moduli[0] - 1 < 0.05  # a similarity's equal moduli (noise: a few 1e-3)


def test_moving_exports_open(moving_report):
    import open3d as o3d
    import pycolmap

    _, out = moving_report
    assert len(o3d.io.read_point_cloud(str(out / "points.ply")).points) > 200
    rec = pycolmap.Reconstruction(str(out / "model"))
    assert sorted(im.name for im in rec.images.values()) == [f"before/cam{k}.jpg" for k in (1, 2, 3)]
    rec.update_point_3d_errors()
    assert rec.compute_mean_reprojection_error() < 2.0


def test_static_points_inside_a_rough_outline_are_not_paired(moving_report, moving_scene):
    """Every pair is on the block: the static table inside the generous outline is merged, not paired."""
    from recon.photos.colmap_db import read_features
    from recon.photos.labels import load_labels
    from recon.photos.moving import moving_scene as scene_of
    from recon.photos.workspace import Workspace

    names, _, size = list_images(str(moving_scene / "images"), read=False)
    labels = load_labels(str(moving_scene / "labels.json"), {n: size for n in names})
    ws = Workspace(image_dir=str(moving_scene / "images"), labels_path=str(moving_scene / "labels.json"),
                   out=str(moving_scene / "out"))
    ms = scene_of(read_features(ws.work_path("database.db"), names), labels)
    assert ms.static.sum() > 20  # table and wall points tracked before and after, found in place
    # pairs join different points: the after point moved in every camera that sees both
    i, j = ms.pairs.T
    both = np.isfinite(ms.observations[:, i, 0]) & np.isfinite(ms.observations[:, j, 0])
    moved = np.linalg.norm(ms.observations[:, i] - ms.observations[:, j], axis=-1)
    assert np.all(moved[both] > 1.5)
    assert not ms.static[i].any() and not ms.static[j].any()


class TestLayoutRefusals:
    def _copy(self, scene, tmp_path):
        d = tmp_path / "m"
        shutil.copytree(scene / "images", d / "images")
        shutil.copy(scene / "labels.json", d / "labels.json")
        return d

    def _refused(self, d, reason):
        with pytest.raises(ReconError) as e:
            run(str(d / "images"), str(d / "labels.json"), str(d / "out"), colmap=False)
        assert e.value.reason == reason
        assert not (d / "out").exists()
        return e.value

    def test_names_must_match(self, moving_scene, tmp_path):
        d = self._copy(moving_scene, tmp_path)
        os.rename(d / "images" / "after" / "cam3.jpg", d / "images" / "after" / "cam9.jpg")
        assert "cam9.jpg" in self._refused(d, "bad_layout").message

    def test_moving_labels_need_before_after(self, moving_scene, scene, tmp_path):
        d = self._copy(scene, tmp_path)  # the flat block_box photos
        L = json.loads((d / "labels.json").read_text())
        L["scenario"] = "moving"
        (d / "labels.json").write_text(json.dumps(L))
        assert "before/" in self._refused(d, "bad_layout").message

    def test_before_after_needs_moving_labels(self, moving_scene, tmp_path):
        d = self._copy(moving_scene, tmp_path)
        L = json.loads((d / "labels.json").read_text())
        L["scenario"] = "affine"
        (d / "labels.json").write_text(json.dumps(L))
        assert "moving" in self._refused(d, "bad_layout").message


def test_moved_planes_split_static_from_object(moving_report):
    """WH02: between a before and an after photo the static planes share one rank-4 family and
    the object's planes another; find_moving_planes must split them as the pixel test does."""
    rep, _ = moving_report
    mp = rep["diagnostics"]["moved_planes"]
    if "error" in mp:  # too few planes in this render: say so, do not pass silently
        pytest.fail(mp["error"])
    assert mp["photos"][0].startswith("before/") and mp["photos"][1].startswith("after/")
    assert mp["split_matches"]
    assert {p["kind"] for p in mp["planes"]} == {"static", "object"}


#: The outline recon proposes on this render (README: 61–92 % of the object's keypoints inside
#: it per photo, no static keypoint): at least half of the object's keypoints inside in every
#: photo, and 99 % of the static keypoints outside (a stray plane would take in thousands).
MIN_OBJECT_INSIDE = 0.5
MIN_STATIC_OUTSIDE = 0.99


def _true_outline(rendered):
    """The object's convex hull: the renderer draws the labels' outline 4 % larger about its centre."""
    c = rendered.mean(axis=0)
    return c + (rendered - c) / 1.04


def test_proposed_outline_holds_the_object(moving_report, moving_scene):
    from recon.photos.colmap_db import read_features
    from recon.photos.labels import load_labels
    from recon.photos.moving import propose_outlines
    from recon.photos.pairs import inside

    names, _, _ = list_images(str(moving_scene / "images"), read=False)
    labels = load_labels(str(moving_scene / "labels.json"))
    features = read_features(str(moving_scene / "out" / ".work" / "database.db"), names)
    proposal = propose_outlines(features)
    assert sorted(proposal.polygons) == sorted(names)
    for m, name in enumerate(names):
        group = "A" if name.startswith("before/") else "B"
        on_object = inside(_true_outline(labels.polygons[name][group]), features.keypoints[m])
        proposed = inside(proposal.polygons[name][group], features.keypoints[m])
        assert np.mean(proposed[on_object]) >= MIN_OBJECT_INSIDE, name
        assert np.mean(~proposed[~on_object]) >= MIN_STATIC_OUTSIDE, name


def test_labels_may_leave_the_moving_object_unoutlined():
    from recon.photos.labels import parse_labels

    assert parse_labels({"version": 1, "scenario": "moving", "images": []}).polygons == {}
    with pytest.raises(ReconError) as e:
        parse_labels({"version": 1, "scenario": "affine", "images": []})
    assert e.value.reason == "bad_labels" and "images" in e.value.message


@pytest.mark.slow
def test_run_says_it_used_a_proposal(moving_report, moving_scene, tmp_path, capsys):
    """After photos without polygon B: recon proposes it, says so on stderr and in report.json,
    and the reconstruction still meets the scene's targets."""
    d = tmp_path / "m"
    shutil.copytree(moving_scene / "images", d / "images")
    shutil.copytree(moving_scene / "out" / ".work", d / "out" / ".work")  # the features and matches, current
    L = json.loads((moving_scene / "labels.json").read_text())
    L["images"] = [e for e in L["images"] if e["name"].startswith("before/")]
    (d / "labels.json").write_text(json.dumps(L))
    capsys.readouterr()
    rep = run(str(d / "images"), str(d / "labels.json"), str(d / "out"), colmap=False,
              ground_truth=str(moving_scene / "ground_truth.json"))
    assert "using recon's proposal" in capsys.readouterr().err
    proposed = rep["diagnostics"]["proposed_outlines"]
    assert proposed["photos"] == [f"after/cam{k}.jpg" for k in (1, 2, 3)]
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < FOCAL_REL_TOL
    assert max(g["camera_center_rel_error"]) < CAMERA_CENTER_REL_TOL
