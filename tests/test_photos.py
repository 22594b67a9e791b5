"""The photo pipeline end to end on a small rendered scene, its exports, and its refusals."""

import json
import os
import shutil

import numpy as np
import pytest

from recon import ReconError
from recon.cli import main
from recon.photos.labels import load_labels, parse_labels, schema
from recon.photos.pipeline import run
from recon.photos.report import PHOTO_SIGMA_FACTOR

#: rendered 800×600 scene (half the sample's resolution): what recon must reach
FOCAL_REL_TOL = 0.01
PRINCIPAL_POINT_TOL_PX = 6.0
K1_REL_TOL = 0.25
CAMERA_CENTER_REL_TOL = 0.01


def test_against_ground_truth(report):
    rep, _ = report
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < FOCAL_REL_TOL
    assert g["principal_point_error_px"] < PRINCIPAL_POINT_TOL_PX
    assert g["k1_rel_error"] < K1_REL_TOL
    assert max(g["camera_center_rel_error"]) < CAMERA_CENTER_REL_TOL
    # recon can move the principal point; COLMAP's default run cannot
    assert g["principal_point_error_px"] < rep["ground_truth"]["colmap"]["principal_point_error_px"]


def test_report_contract(report):
    rep, _ = report
    for key in ("K", "distortion", "scenario", "num_images_used", "num_points", "num_correspondences", "timings"):
        assert key in rep
    assert np.array(rep["K"]).shape == (3, 3) and rep["num_images_used"] == 5
    for key in ("K", "distortion", "num_images_registered"):
        assert key in rep["colmap"]
    for key in ("rotation_deg", "center_rel", "point_rel_rmse"):
        assert key in rep["comparison"] and key in rep["comparison_pp_refined"]
    for key in ("K", "distortion", "num_images_registered"):  # the second reference
        assert key in rep["colmap_pp_refined"]
    assert rep["colmap_pp_refined"]["K"][0][2] != rep["colmap"]["K"][0][2]  # its principal point moved
    assert set(rep["timings"]) >= {"features", "match", "reconstruct", "colmap", "compare", "export", "recon_total"}
    assert rep["diagnostics"]["pure_translation"] == []  # every view turns: no standard homographies


def _images_by_name(path) -> dict:
    """{name: (image id, frame id, keypoints (K, 6), descriptors (K, 128))} of a COLMAP database."""
    import pycolmap

    with pycolmap.Database.open(str(path)) as db:
        frames = {d.id: f.frame_id for f in db.read_all_frames() for d in f.data_ids}
        return {im.name: (im.image_id, frames[im.image_id], np.asarray(db.read_keypoints(im.image_id)),
                          np.asarray(db.read_descriptors(im.image_id).data)) for im in db.read_all_images()}


def test_the_reference_shares_recons_extraction(report):
    """COLMAP's reference is made from the features stage's database (COLMAP's default
    extraction, run once): the same keypoints and descriptors for every image, matched again
    with COLMAP's defaults; its time counts that extraction as its own pipeline's."""
    rep, out = report
    ours, theirs = (_images_by_name(out / p / "database.db") for p in (".work", "colmap"))
    assert sorted(ours) == sorted(theirs) and len(ours) == rep["num_images_used"]
    for name, (image_id, _, kp, desc) in ours.items():
        assert image_id == theirs[name][0]
        assert np.array_equal(kp, theirs[name][2]) and np.array_equal(desc, theirs[name][3])
    assert rep["timings"]["colmap"] > rep["timings"]["features"]


def test_image_ids_follow_the_names_whatever_order_the_extraction_finished(report, tmp_path):
    """COLMAP's extraction threads number the images as they finish; recon renumbers them in
    name order (their frames, keypoints and descriptors with them), so the matching, and the
    result, are the same on every run. A scrambled numbering is restored."""
    from recon.photos.colmap_db import clear_matches, ids_in_name_order, renumber_images

    _, out = report
    images = _images_by_name(out / ".work" / "database.db")
    names = sorted(images)
    assert [images[n][:2] for n in names] == [(k + 1, k + 1) for k in range(len(names))]
    db = tmp_path / "database.db"
    shutil.copyfile(out / ".work" / "database.db", db)
    with pytest.raises(ReconError, match="holds matches"):
        renumber_images(str(db), {k + 1: len(names) - k for k in range(len(names))})
    clear_matches(str(db))
    renumber_images(str(db), {k + 1: len(names) - k for k in range(len(names))})  # reversed
    scrambled = _images_by_name(db)
    assert [scrambled[n][:2] for n in names] == [(len(names) - k, len(names) - k) for k in range(len(names))]
    ids_in_name_order(str(db))
    for name, (image_id, frame_id, kp, desc) in _images_by_name(db).items():
        assert (image_id, frame_id) == images[name][:2]
        assert np.array_equal(kp, images[name][2]) and np.array_equal(desc, images[name][3])


def _sleep(seconds: float) -> float:
    """A child's work for :func:`test_a_long_child_call_is_polled_for_progress`."""
    import time

    time.sleep(seconds)
    return seconds


def test_a_long_child_call_is_polled_for_progress(monkeypatch):
    """While COLMAP works in its child process, recon's process reads its progress: poll() is
    called every POLL_EVERY_S seconds until the child ends, and the child's result still
    comes back."""
    import time

    from recon.photos import interrupts

    monkeypatch.setattr(interrupts, "POLL_EVERY_S", 0.05)
    calls = []
    start = time.monotonic()
    assert interrupts.in_child(_sleep, 1.0, poll=lambda: calls.append(1)) == 1.0
    elapsed = time.monotonic() - start  # the child's 1 s and the fork server's start
    assert 5 <= len(calls) <= elapsed / 0.05 + 1, (len(calls), elapsed)
    assert interrupts.in_child(_sleep, 0.0) == 0.0  # no poll: waits as before


def test_a_script_without_a_main_guard_gets_a_reason_not_a_pipe_error(tmp_path):
    """A script that calls the photo pipeline at its top level (no ``if __name__ ==
    "__main__":``) makes each child process run it again on import, and the child dies before
    its work: the caller gets a RuntimeError that says what to change, not an EOFError from
    the pipe, and a guarded script gets its result."""
    import subprocess
    import sys

    import recon

    root = os.path.dirname(os.path.dirname(os.path.abspath(recon.__file__)))
    body = "from recon.photos.interrupts import in_child\nfrom os import getpid\n"
    for guarded in (False, True):
        script = tmp_path / f"script_{guarded}.py"
        call = "print('result', in_child(getpid) > 0)"
        script.write_text(body + ("if __name__ == '__main__':\n    " + call if guarded else call) + "\n")
        run = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120,
                             env={**os.environ, "PYTHONPATH": root})
        if guarded:
            assert run.returncode == 0 and "result True" in run.stdout, run.stderr
        else:
            assert run.returncode != 0
            last = run.stderr.strip().splitlines()[-1]
            assert last.startswith("RuntimeError: getpid ended its process without a result"), last
            assert "__main__" in last and "EOFError" not in run.stderr


def test_progress_counts_what_colmap_has_written(report, tmp_path):
    """The features and match stages' progress counts rows of the database as COLMAP writes
    them: every photo's keypoints and every verified pair when done, 0 before the database or
    its tables exist; any other table is refused."""
    import pycolmap

    from recon.photos.colmap_db import rows_written

    _, out = report
    db = out / ".work" / "database.db"
    with pycolmap.Database.open(str(db)) as d:
        n_images, n_pairs = len(d.read_all_images()), len(d.read_two_view_geometries()[0])
    assert rows_written(str(db), "keypoints") == n_images == 5
    assert rows_written(str(db), "two_view_geometries") == n_pairs > 0
    assert rows_written(str(tmp_path / "none.db"), "keypoints") == 0
    (tmp_path / "empty.db").write_bytes(b"")
    assert rows_written(str(tmp_path / "empty.db"), "keypoints") == 0
    with pytest.raises(ReconError, match="rows_written counts"):
        rows_written(str(db), "images; DROP TABLE images")


def test_report_gives_k_with_its_uncertainty(report):
    rep, out = report
    std = rep["K_std"]
    assert set(std) == {"fu", "fv", "u0", "v0", "skew", "k1"}
    # 5 views of 800×600: f to a fraction of a percent, the principal point to a few pixels
    assert 0 < std["fu"] < 0.01 * rep["K"][0][0] and 0 < std["u0"] < 5 and 0 < std["v0"] < 5
    g = rep["ground_truth"]["recon"]
    pp = np.array(rep["K"])[:2, 2] - np.array(rep["ground_truth"]["K"])[:2, 2]
    assert g["principal_point_error_sigma"] == pytest.approx(np.hypot(pp[0] / std["u0"], pp[1] / std["v0"]))
    # the reported σ is the adjustment's times the factor fitted on the robustness scenes
    raw = rep["K_std_adjustment"]
    assert raw == rep["diagnostics"]["metric"]["intrinsics_std"]
    assert rep["K_std_factor"] == PHOTO_SIGMA_FACTOR > 1
    assert std == pytest.approx({k: PHOTO_SIGMA_FACTOR * v for k, v in raw.items()}, rel=1e-12)
    assert f"recon, 1 σ (the adjustment&#x27;s × {PHOTO_SIGMA_FACTOR:g})" in (out / "report.html").read_text()


def test_exports_open_in_their_tools(report):
    import open3d as o3d
    import pycolmap

    rep, out = report
    pcd = o3d.io.read_point_cloud(str(out / "points.ply"))
    assert len(pcd.points) > 100 and pcd.has_colors()
    for sub in ("model", "model_text"):
        rec = pycolmap.Reconstruction(str(out / sub))
        assert rec.num_reg_images() == 5 and rec.num_points3D() > 100
        rec.update_point_3d_errors()
        assert rec.compute_mean_reprojection_error() < 2.0
    assert pycolmap.Reconstruction(str(out / "colmap")).num_reg_images() >= 2
    assert not [n for n in os.listdir(out.parent) if n.startswith(".recon-")]


def _copy_scene(scene, tmp_path):
    d = tmp_path / "s"
    shutil.copytree(scene / "images", d / "images")
    shutil.copy(scene / "labels.json", d / "labels.json")
    return d


def _refused(d, reason, capsys=None):
    out = d / "out"
    with pytest.raises(ReconError) as e:
        run(str(d / "images"), str(d / "labels.json"), str(out), colmap=False)
    assert e.value.reason == reason
    assert not out.exists()
    assert not [n for n in os.listdir(d) if n.startswith(".recon-")]
    return e.value


class TestRefusals:
    def test_missing_folder(self, scene, tmp_path):
        shutil.copy(scene / "labels.json", tmp_path / "labels.json")  # good labels: the one problem is the folder
        _refused(tmp_path, "missing_images")

    def test_too_few_images(self, scene, tmp_path):
        d = _copy_scene(scene, tmp_path)
        for n in sorted(os.listdir(d / "images"))[1:]:
            os.remove(d / "images" / n)
        _refused(d, "too_few_images")

    def test_corrupt_image(self, scene, tmp_path):
        d = _copy_scene(scene, tmp_path)
        (d / "images" / "view02.jpg").write_bytes(b"not a jpeg")
        assert "view02.jpg" in _refused(d, "bad_image").message

    def test_truncated_jpeg(self, scene, tmp_path):
        d = _copy_scene(scene, tmp_path)
        jpeg = (d / "images" / "view03.jpg").read_bytes()
        (d / "images" / "view03.jpg").write_bytes(jpeg[: len(jpeg) // 2])  # OpenCV still decodes it
        assert "truncated" in _refused(d, "bad_image").message

    def test_mixed_sizes(self, scene, tmp_path):
        import cv2

        d = _copy_scene(scene, tmp_path)
        img = cv2.imread(str(d / "images" / "view03.jpg"))
        cv2.imwrite(str(d / "images" / "view03.jpg"), cv2.resize(img, (400, 300)))
        _refused(d, "mixed_image_sizes")

    @pytest.mark.parametrize("edit, field", [
        (lambda L: L["images"][0]["polygons"]["A"].__setitem__(0, [5000.0, 10.0]), "outside"),
        (lambda L: L["images"][0]["polygons"].__setitem__("A", [[1, 1], [5, 5]]), "images/0/polygons/A"),
        (lambda L: L.__setitem__("scenario", "teleport"), "scenario"),
        (lambda L: L.__setitem__("colour", "red"), "colour"),
    ])
    def test_bad_labels(self, scene, tmp_path, edit, field):
        d = _copy_scene(scene, tmp_path)
        L = json.loads((d / "labels.json").read_text())
        edit(L)
        (d / "labels.json").write_text(json.dumps(L))
        assert field in _refused(d, "bad_labels").message

    def test_cli_exit_code_and_message(self, scene, tmp_path, capsys):
        d = _copy_scene(scene, tmp_path)
        (d / "images" / "view02.jpg").write_bytes(b"")
        assert main(["run", str(d), "--no-colmap"]) == 2
        assert "view02.jpg" in capsys.readouterr().err


def test_a_planar_object_is_refused_with_the_reason(tmp_path, capsys):
    """The real chessboard set as a ``moving`` scene (the stereo rig fixed, the board moved
    between two shots, its corners clicked as manual pairs): a planar object does not determine
    the 3-D map between the groups, and recon says so (exit code 2, nothing written)."""
    import cv2

    from .conftest import real_data

    src = os.path.join(real_data(), "opencv_stereo_chessboard")
    if not os.path.isdir(src):
        pytest.skip(f"{src} is not on this machine")
    d = tmp_path / "board"
    labels = {"version": 1, "scenario": "moving", "images": [], "pairs": []}
    corners = {}
    for phase, shot, group in (("before", "01", "A"), ("after", "02", "B")):
        os.makedirs(d / "images" / phase)
        for cam, side in (("cam1", "left"), ("cam2", "right")):
            name = f"{phase}/{cam}.jpg"
            shutil.copy(os.path.join(src, f"{side}{shot}.jpg"), d / "images" / name)
            grey = cv2.imread(str(d / "images" / name), cv2.IMREAD_GRAYSCALE)
            found, c = cv2.findChessboardCorners(grey, (9, 6))
            assert found
            c = c.reshape(-1, 2)
            hull = cv2.convexHull(c).reshape(-1, 2)
            hull = np.clip(hull.mean(0) + 1.15 * (hull - hull.mean(0)), 1, [grey.shape[1] - 2, grey.shape[0] - 2])
            labels["images"].append({"name": name, "polygons": {group: hull.round(1).tolist()}})
            corners[(phase, cam)] = c
    labels["pairs"] = [{g: {f"{ph}/{cam}.jpg": corners[(ph, cam)][k].round(2).tolist() for cam in ("cam1", "cam2")}
                        for g, ph in (("A", "before"), ("B", "after"))} for k in range(0, 54, 3)]
    (d / "labels.json").write_text(json.dumps(labels))
    assert main(["run", str(d), "--no-colmap"]) == 2
    err = capsys.readouterr().err
    assert "[coplanar_group]" in err and "planar object" in err and "second face of both objects" in err
    assert not (d / "out" / "report.json").exists() and not (d / "out" / "points.ply").exists()


def test_labels_schema_validates_the_sample():
    here = os.path.dirname(__file__)
    labels = load_labels(os.path.join(here, "..", "sample_data", "block_box", "labels.json"))
    assert labels.scenario == "affine" and len(labels.polygons) == 5
    assert schema()["properties"]["scenario"]["enum"] == ["similar", "affine", "mirror", "moving", "vanishing"]
    with pytest.raises(ReconError, match="version"):
        parse_labels({"scenario": "affine", "images": []})


def test_stages_skip_when_current_and_redo_when_inputs_change(report, tmp_path, capsys):
    rep, out = report
    scene = _copy_scene(out.parent, tmp_path)
    shutil.copy(out.parent / "ground_truth.json", scene / "ground_truth.json")  # the export's input too
    shutil.copytree(out, scene / "out")
    out = scene / "out"
    assert main(["run", str(scene)]) == 0
    err = capsys.readouterr().err
    for stage in ("photos", "features", "match", "reconstruct", "colmap", "compare", "export"):
        assert f"{stage}: current, skipped" in err
    labels = json.loads((scene / "labels.json").read_text())
    labels["$schema"] = "labels.schema.json"  # other content, the same labels: the reconstruction and what follows redo
    (scene / "labels.json").write_text(json.dumps(labels))
    assert main(["reconstruct", str(scene)]) == 0
    assert "reconstruct: current" not in capsys.readouterr().err
    assert main(["export", str(scene)]) == 0
    err = capsys.readouterr().err
    assert "export: PLY" in err
    redone = json.loads((out / "report.json").read_text())
    assert redone["K"] == rep["K"]  # same data, same result
    # the comparison was of the earlier reconstruction: left out until compare runs again
    assert "comparison" not in redone and "older than the reconstruction" in err
    assert main(["compare", str(scene)]) == 0 and main(["export", str(scene)]) == 0
    assert json.loads((out / "report.json").read_text())["comparison"] == rep["comparison"]


def test_known_principal_point_is_held_and_a_changed_setting_redoes_the_stage(report, tmp_path, capsys):
    """--principal-point centre: the reconstruction is redone (not skipped as current), K's
    principal point is the image centre exactly, and the report says it was held."""
    rep, out = report
    d = tmp_path / "scene"
    shutil.copytree(out.parent / "images", d / "images")
    shutil.copy(out.parent / "labels.json", d / "labels.json")
    shutil.copytree(out, d / "out")
    assert main(["reconstruct", str(d), "--principal-point", "centre"]) == 0
    assert "reconstruct: current" not in capsys.readouterr().err
    assert main(["export", str(d), "--principal-point", "centre"]) == 0
    held = json.loads((d / "out" / "report.json").read_text())
    w, h = 800, 600
    assert held["principal_point_fixed"] == [(w - 1) / 2, (h - 1) / 2] == held["principal_point"]
    assert held["K_std"]["u0"] == held["K_std"]["v0"] == 0.0
    # the rendered principal point is (408.5, 294.5): held 9 px off, the focal length stays within 1 %
    assert abs(held["K"][0][0] / rep["ground_truth"]["K"][0][0] - 1) < 0.01
    assert main(["reconstruct", str(d)]) == 0  # estimated again: the setting changed back
    assert "reconstruct: current" not in capsys.readouterr().err
    assert rep["principal_point_fixed"] is None


def test_bad_principal_point_is_refused_before_anything_is_written(scene, tmp_path):
    with pytest.raises(ReconError) as e:
        run(str(scene / "images"), str(scene / "labels.json"), str(tmp_path / "out"), colmap=False,
            principal_point="9000,1")
    assert e.value.reason == "bad_argument" and "9000,1" in e.value.message
    assert not (tmp_path / "out").exists()


def test_stage_needs_its_input(tmp_path, scene):
    d = _copy_scene(scene, tmp_path)
    assert main(["match", str(d)]) == 2
    assert main(["export", str(d)]) == 2


def test_report_html_is_self_contained(report):
    import re

    _, out = report
    page = (out / "report.html").read_text()
    assert 'class="k-table"' in page and 'id="scene3d"' in page
    assert page.count("<figure>") == 5  # every image, with its polygons and pairs
    # nothing is fetched: no external scripts, styles or images
    assert not re.search(r'<(script|link|img)[^>]+(src|href)="https?://', page)
    data = json.loads(__import__("html").unescape(re.search(r'id="report-data">(.*?)</script>', page).group(1)))
    assert np.allclose(data["K"], json.loads((out / "report.json").read_text())["K"])


def test_infinite_homography_span_check_reported(report):
    """WH02 Prop. 5 on the faces the A/B search found: reported per view, in report.json."""
    rep, _ = report
    span = rep["diagnostics"]["affine"]["infinite_homography_in_plane_span"]
    assert len(span) == rep["num_images_used"] - 1
    finite = [v for v in span if v == v]  # NaN: a view that does not share 4 faces with view 0
    # every view's H^{0i} in the span: the faces the rendered photos give put it 0.02-0.11 from
    # it (1.5 px-noise synthetic faces: under 1e-3), homographies the cameras do not support
    # 0.85+ (test_engine); 0.2 separates the two
    assert len(finite) >= 1 and all(v < 0.2 for v in finite), span


def test_sequential_matching_redoes_the_match_stage(report, tmp_path, capsys):
    """Changing --matcher invalidates the verified matches; the stamp records the setting."""
    _, out = report
    d = tmp_path / "seq"
    shutil.copytree(out.parent / "images", d / "images")
    shutil.copy(out.parent / "labels.json", d / "labels.json")
    assert main(["features", str(d)]) == 0
    assert main(["match", str(d), "--matcher", "sequential", "--overlap", "2"]) == 0
    assert (d / "out" / ".work" / "matched").read_text() == "sequential overlap=2\n"
    assert main(["match", str(d), "--matcher", "sequential", "--overlap", "2"]) == 0
    assert "match: current, skipped" in capsys.readouterr().err
    from recon.photos.colmap_db import read_features

    names = sorted(os.listdir(d / "images"))
    pairs = set(read_features(str(d / "out" / ".work" / "database.db"), names).matches)
    assert pairs and all(j - i <= 2 for i, j in pairs)  # only neighbours in name order
    assert main(["match", str(d)]) == 0  # back to exhaustive: redone
    assert "match: exhaustive, verified" in capsys.readouterr().err
    pairs = set(read_features(str(d / "out" / ".work" / "database.db"), names).matches)
    assert any(j - i > 2 for i, j in pairs)


def test_vocab_tree_needs_a_tree_file(scene, tmp_path):
    with pytest.raises(ReconError) as e:
        run(str(scene / "images"), str(scene / "labels.json"), str(tmp_path / "out"), colmap=False,
            matcher="vocab_tree", vocab_tree=str(tmp_path / "none.bin"))
    assert e.value.reason == "missing_vocab_tree"
    assert not (tmp_path / "out").exists()  # refused before anything is written


def test_ground_truth_without_distortion_reports_absolute_k1_error(tmp_path):
    from recon.photos.report import against_ground_truth

    gt = {"K": [[1000, 0, 500], [0, 1000, 400], [0, 0, 1]], "distortion": {"k1": 0.0},
          "cameras": [{"name": "a.jpg", "cam_from_world_R": np.eye(3).tolist(), "cam_from_world_t": [0, 0, 0]}]}
    (tmp_path / "gt.json").write_text(json.dumps(gt))
    report = {"K": [[1010, 0, 503], [0, 1010, 404], [0, 0, 1]], "distortion": {"k1": 0.002}}
    out = against_ground_truth(str(tmp_path / "gt.json"), report, ["a.jpg"], np.eye(3)[None], np.zeros((1, 3)))
    assert abs(out["recon"]["focal_rel_error"] - 0.01) < 1e-12
    assert abs(out["recon"]["principal_point_error_px"] - 5.0) < 1e-12
    assert out["recon"]["k1_abs_error"] == 0.002 and "k1_rel_error" not in out["recon"]


def test_alignment_with_colmap_ignores_a_few_wild_points():
    """2 % of the points thrown 100× the scene's size away do not move the similarity."""
    from recon.photos.compare import robust_similarity
    from recon.simulate import random_rotation

    rng = np.random.default_rng(4)
    src = rng.normal(size=(500, 3))
    Q = random_rotation(rng)
    dst = 2.5 * src @ Q.T + np.array([1.0, -2.0, 3.0]) + rng.normal(0, 0.01, (500, 3))
    wild = rng.choice(500, 10, replace=False)
    dst[wild] += rng.normal(0, 100.0, (10, 3))
    s, Qe, _, agree = robust_similarity(src, dst)
    assert abs(s - 2.5) < 0.01
    assert np.degrees(np.arccos(np.clip((np.trace(Qe @ Q.T) - 1) / 2, -1, 1))) < 0.1
    assert not agree[wild].any() and agree.sum() >= 480


def test_alignment_with_colmap_ignores_a_point_far_out_on_recons_side():
    """One of recon's points 5000× the scene's size away (a track of nearly parallel rays; seen
    on Sceaux) collapsed the first fit's scale to 0.0006 and every camera read 11° off."""
    from recon.photos.compare import robust_similarity
    from recon.simulate import random_rotation

    rng = np.random.default_rng(5)
    src = rng.normal(size=(2000, 3))
    Q = random_rotation(rng)
    dst = 0.4 * src @ Q.T + np.array([3.0, 0.5, -1.0]) + rng.normal(0, 0.005, (2000, 3))
    src[7] = [5000.0, -3000.0, 2000.0]
    s, Qe, _, agree = robust_similarity(src, dst)
    assert abs(s - 0.4) < 0.004
    assert np.degrees(np.arccos(np.clip((np.trace(Qe @ Q.T) - 1) / 2, -1, 1))) < 0.1
    assert not agree[7] and agree.sum() >= 1950


def test_restarts_only_for_refusals_a_ransac_draw_can_cause():
    from recon.photos.solve import ATTEMPTS, solve_with_restarts

    seeds = []

    def flaky(corr, seed):
        seeds.append(seed)
        if seed == 0:
            raise ReconError("metric_upgrade_failed", "wrong plane")
        return "result"

    assert solve_with_restarts(flaky, None) == ("result", ["metric_upgrade_failed", "solved"])
    assert seeds == [0, 1]

    def refuses(corr, seed):
        seeds.append(seed)
        raise ReconError("planar_motion" if seed == 0 else "metric_upgrade_failed", f"seed {seed}")

    seeds.clear()
    with pytest.raises(ReconError) as e:
        solve_with_restarts(refuses, None)
    assert e.value.reason == "planar_motion" and seeds == list(range(ATTEMPTS))  # the first refusal

    def bad_input(corr, seed):
        seeds.append(seed)
        raise ReconError("bad_index", "column out of range")

    seeds.clear()
    with pytest.raises(ReconError) as e:
        solve_with_restarts(bad_input, None)
    assert e.value.reason == "bad_index" and seeds == [0]


def test_a_result_short_only_of_agreeing_pairs_is_rescued_by_what_it_predicts():
    """Every stream refused as implausible: a result that failed pair_inliers alone goes to the
    rescue (the pairs it predicts, solved and self-checked again); one that failed another check
    too never does, and a rescue that refuses leaves the first refusal standing."""
    from recon.photos.solve import Implausible, solve_with_restarts

    def implausible(*failed):
        def solve(corr, seed):
            raise Implausible(f"seed {seed}", f"result {seed}", failed)
        return solve

    handed = []

    def rescue(res):
        handed.append(res)
        return "rescued"

    got = solve_with_restarts(implausible("pair_inliers"), None, rescue=rescue)
    assert got == ("rescued", ["implausible_calibration"] * 3 + ["solved_from_predicted_pairs"])
    assert handed == ["result 0"]
    handed.clear()
    with pytest.raises(Implausible) as e:
        solve_with_restarts(implausible("pair_inliers", "rms_ratio"), None, rescue=rescue)
    assert handed == [] and e.value.message == "seed 0"

    def refusing(res):
        raise ReconError("implausible_calibration", "predicted pairs implausible too")

    with pytest.raises(Implausible) as e:
        solve_with_restarts(implausible("pair_inliers"), None, rescue=refusing)
    assert e.value.message == "seed 0"


def test_a_general_k_unlike_a_camera_is_solved_again_with_square_pixels_unless_chosen():
    """The default general K with a skew of 0.6 % of fu (the views do not fix it) is solved again
    with square pixels and that result kept; not when the user chose general, nor when the
    general K looks like a camera's; a refused second solve, or one that reprojects worse, keeps
    the first with its hint."""
    from types import SimpleNamespace

    from recon.photos.solve import with_square_pixels_fallback

    skewed = np.array([[1800.0, 10.8, 800], [0, 1802.5, 600], [0, 0, 1]])
    camera = np.array([[1800.0, 0.0, 800], [0, 1800.0, 600], [0, 0, 1]])
    calls = []

    def solving(K_general, refuse_square=False, square_rms=0.31):
        def solve_model(model):
            calls.append(model)
            if model == "square_pixels" and refuse_square:
                raise ReconError("metric_upgrade_failed", "no")
            rms = 0.3 if model == "general" else square_rms
            return SimpleNamespace(K=K_general if model == "general" else camera,
                                   diagnostics={"metric": {"rms_px": rms}}), model, {}
        return solve_model

    res, corr, extra, model, hint = with_square_pixels_fallback(solving(skewed), "general", chosen=False)
    assert calls == ["general", "square_pixels"] and model == "square_pixels" and hint is None
    assert corr == "square_pixels" and extra["intrinsics_fallback"]["used"]
    assert extra["intrinsics_fallback"]["general_K"] == skewed.tolist()
    calls.clear()
    res, _, extra, model, hint = with_square_pixels_fallback(solving(skewed), "general", chosen=True)
    assert calls == ["general"] and model == "general" and "square_pixels" in hint and not extra
    calls.clear()
    res, _, extra, model, hint = with_square_pixels_fallback(solving(camera), "general", chosen=False)
    assert calls == ["general"] and model == "general" and hint is None
    calls.clear()
    res, _, extra, model, hint = with_square_pixels_fallback(solving(skewed, True), "general", chosen=False)
    assert calls == ["general", "square_pixels"] and model == "general" and res.K is skewed
    assert extra["intrinsics_fallback"] == {"from": "general", "general_K": skewed.tolist(), "general_rms_px": 0.3,
                                            "hint": hint, "used": False, "refused": "metric_upgrade_failed"}
    # non-square pixels: square ones reproject at 0.6 px where the general K does at 0.3 px
    res, _, extra, model, hint = with_square_pixels_fallback(solving(skewed, square_rms=0.6), "general", chosen=False)
    assert model == "general" and res.K is skewed and hint and not extra["intrinsics_fallback"]["used"]


def test_the_square_pixel_solve_takes_the_general_solve_s_strata_and_gives_its_own_result():
    """The models' solvers of one scene share each random stream's strata: the square-pixel
    solve after the general one computes no projective stratum and gives what it gives alone."""
    from recon.photos.solve import EngineInputs, _solver
    from recon.simulate import random_scene

    scene = random_scene(300, 4, rng=21, scenario="similar", K=np.array([[1500.0, 0, 800], [0, 1500, 600], [0, 0, 1]]))
    obs = scene.observations + np.random.default_rng(2).normal(0.0, 0.5, scene.observations.shape)
    inp = EngineInputs(obs, scene.correspondences, 0, None, scene.at_infinity, None)
    strata = {}
    general = _solver(inp, [], "similar", (1600, 1200), "general", None, strata)(inp.pairs, 0)
    assert list(strata) == [0] and strata[0] is general
    square = _solver(inp, [], "similar", (1600, 1200), "square_pixels", None, strata)(inp.pairs, 0)
    alone = _solver(inp, [], "similar", (1600, 1200), "square_pixels", None)(inp.pairs, 0)
    assert square.projective is general.projective and alone.projective is not general.projective
    np.testing.assert_allclose(square.K, alone.K, rtol=1e-12)
    np.testing.assert_array_equal(square.affine.inliers, alone.affine.inliers)
    assert square.K[0, 1] == 0.0 and square.K[0, 0] == square.K[1, 1]


def test_intrinsics_hint_only_for_a_general_k_unlike_a_camera():
    from recon.photos.solve import intrinsics_hint

    sceaux = np.array([[2974.1, -3.6, 1461.8], [0, 3018.3, 1057.0], [0, 0, 1]])  # fv/fu = 1.015
    demo = np.array([[1500.0, -0.14, 815.5], [0, 1500.26, 586.4], [0, 0, 1]])
    assert "square_pixels" in intrinsics_hint(sceaux, "general")
    assert intrinsics_hint(sceaux, "zero_skew") is None  # the user chose the model
    assert intrinsics_hint(demo, "general") is None


def test_extraction_threads_balance_the_cores_within_memory():
    from recon.photos.colmap_db import SIFT_BYTES_PER_MEGAPIXEL, extraction_threads

    size, plenty = (1600, 1200), 1e12
    # 3 photos on 2 cores: three threads share the cores (1.5 photos' time, not 2)
    assert extraction_threads(3, size, cores=2, available_bytes=plenty) == 3
    for m in range(1, 30):
        for cores in (1, 2, 4, 8):
            n = extraction_threads(m, size, cores=cores, available_bytes=plenty)
            assert min(m, cores) <= n <= min(m, 2 * cores)
    # memory for two threads only: never more, whatever the cores
    two = 2.5 * SIFT_BYTES_PER_MEGAPIXEL * 1.92
    assert extraction_threads(8, size, cores=8, available_bytes=two) == 2
    assert extraction_threads(8, size, cores=8, available_bytes=0.0) == 1
