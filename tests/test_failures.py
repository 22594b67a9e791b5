"""How a run ends when something goes wrong: a refusal with its reason or one line for an internal
error (never a traceback), the self-check before anything is written, COLMAP's reference failing
without costing recon's result, and manual pairs the final model does not explain."""

import json
import os
import shutil

import numpy as np
import pytest

from recon import ReconError
from recon.cli import main
from recon.selfcheck import Limits


def _copy_run(report, tmp_path, name="s"):
    """The session scene's images, labels and finished workspace, copied: stages are current."""
    _, out = report
    d = tmp_path / name
    shutil.copytree(out.parent / "images", d / "images")
    shutil.copy(out.parent / "labels.json", d / "labels.json")
    shutil.copytree(out, d / "out")
    return d


def test_verbose_is_accepted_after_the_subcommand(report, tmp_path, capsys):
    d = _copy_run(report, tmp_path)
    assert main(["run", str(d), "--no-colmap", "-v"]) == 0
    assert main(["-v", "export", str(d)]) == 0
    assert main(["export", str(d), "--verbose"]) == 0


def test_an_internal_error_is_one_line_naming_the_stage(report, tmp_path, capsys, monkeypatch):
    import recon.photos.export as export

    d = _copy_run(report, tmp_path)
    for name in ("report.json", "points.ply"):
        os.remove(d / "out" / name)

    def broken(*args, **kwargs):
        raise RuntimeError("disk on fire")

    monkeypatch.setattr(export, "exported_model", broken)
    assert main(["run", str(d), "--no-colmap"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == ("recon: internal error in stage export: RuntimeError: disk on fire; rerun with -v for the "
                       "traceback")
    assert not any("Traceback" in line for line in err)
    assert not (d / "out" / "report.json").exists() and not (d / "out" / "points.ply").exists()
    assert not [n for n in os.listdir(d / "out" / ".work") if n.startswith("export")]  # no temporary left
    assert main(["export", str(d), "-v"]) == 1
    assert "Traceback" in capsys.readouterr().err  # with -v, for the bug report


def test_colmap_failing_keeps_recons_result(report, tmp_path, capsys, monkeypatch):
    """COLMAP's reference raising (here before anything is registered) no longer aborts the run:
    recon's result and exports are written, report.json says why the comparison is missing."""
    import recon.photos.colmap_db as colmap_db

    d = _copy_run(report, tmp_path)
    shutil.rmtree(d / "out" / "colmap")

    def fails(*args, **kwargs):
        raise ReconError("colmap_failed", "COLMAP registered 1 of 5 images")

    monkeypatch.setattr(colmap_db, "default_matches", fails)
    assert main(["run", str(d)]) == 0
    assert "the reference failed" in capsys.readouterr().err
    rep = json.loads((d / "out" / "report.json").read_text())
    assert rep["colmap"] == {"error": "COLMAP registered 1 of 5 images"}
    assert "comparison" not in rep and rep["K"] == report[0]["K"]
    assert "The comparison is missing" in (d / "out" / "report.html").read_text()
    assert (d / "out" / "points.ply").exists()


def test_no_points_to_export_is_refused_before_writing(report, tmp_path, capsys):
    d = _copy_run(report, tmp_path)
    rec_path = d / "out" / ".work" / "reconstruction.npz"
    rec = dict(np.load(rec_path))
    rec["used"] = np.zeros_like(rec["used"])  # the model explains no observation
    np.savez(str(rec_path), **rec)
    for name in ("report.json", "points.ply"):
        os.remove(d / "out" / name)
    assert main(["export", str(d)]) == 2
    assert "[no_points]" in capsys.readouterr().err
    assert not (d / "out" / "report.json").exists() and not (d / "out" / "points.ply").exists()


def test_an_implausible_result_is_refused_unless_accepted(report, tmp_path, capsys, monkeypatch):
    """With limits no real result meets (fv/fu in [1.5, 2]), the reconstruct stage refuses after
    its three random streams and writes nothing; --accept-implausible writes the result with the
    warning in report.json and report.html, and every check's value either way."""
    import recon.photos.solve as solve

    real = solve._self_check

    def strict(res, obs, size, scenario):
        from recon.selfcheck import self_check

        return self_check(res, obs, size, limits=Limits(aspect=(1.5, 2.0)))

    monkeypatch.setattr(solve, "_self_check", strict)
    d = _copy_run(report, tmp_path)
    assert main(["reconstruct", str(d), "--force"]) == 2
    err = capsys.readouterr().err
    assert "[implausible_calibration]" in err and "fv/fu = 1" in err and "--accept-implausible" in err
    assert err.count("refused (implausible_calibration)") == 2  # streams 0 and 1, then 2 refused too
    before = json.loads((d / "out" / "report.json").read_text())
    assert main(["run", str(d), "--no-colmap", "--accept-implausible"]) == 0
    rep = json.loads((d / "out" / "report.json").read_text())
    assert rep["self_check"]["aspect"] == {"value": pytest.approx(rep["K"][1][1] / rep["K"][0][0]),
                                           "limit": [1.5, 2.0], "ok": False}
    assert all(c["ok"] for name, c in rep["self_check"].items() if name != "aspect")
    assert rep["warnings"] and "--accept-implausible" in rep["warnings"][0]
    assert rep["diagnostics"]["attempts"][-1] == "accepted_implausible"
    assert "Warning:" in (d / "out" / "report.html").read_text()
    monkeypatch.setattr(solve, "_self_check", real)
    assert all(c["ok"] for c in before["self_check"].values())  # the normal run passes every check


def test_a_wrong_manual_pair_is_named(report, tmp_path):
    """One manual pair joins the right points, one clicks B 40 px off: the report names the
    second as an outlier of the final model, with its error per image, and keeps the first."""
    from recon.photos.pipeline import run

    rep, out = report
    d = _copy_run(report, tmp_path)
    rec = np.load(out / ".work" / "reconstruction.npz")
    names = [str(n) for n in rec["names"]]
    obs, corr = rec["observations"], rec["correspondences"][rec["inliers"]]
    seen = np.isfinite(obs[..., 0])
    i, j = next((i, j) for i, j in corr if (seen[:, i] & seen[:, j]).sum() >= 3)
    views = np.flatnonzero(seen[:, i] & seen[:, j])[:3]
    good = {"A": {names[v]: obs[v, i].tolist() for v in views}, "B": {names[v]: obs[v, j].tolist() for v in views}}
    bad = {"A": good["A"], "B": {n: [x + 40.0, y] for n, (x, y) in good["B"].items()}}
    labels = json.loads((d / "labels.json").read_text())
    labels["pairs"] = [good, bad]
    (d / "labels.json").write_text(json.dumps(labels))
    rep2 = run(str(d / "images"), str(d / "labels.json"), str(d / "out"), colmap=False)
    manual = rep2["diagnostics"]["manual_pairs"]
    assert [m["pair"] for m in manual] == [0, 1]
    assert manual[0]["inlier"] and max(manual[0]["errors_px"].values()) < 2.0
    assert not manual[1]["inlier"]
    assert sorted(manual[1]["errors_px"]) == sorted(names[v] for v in views)
    assert all(35.0 < e < 45.0 for e in manual[1]["errors_px"].values())


def test_restarts_return_an_implausible_result_only_when_accepted():
    from recon.photos.solve import Implausible, solve_with_restarts

    def implausible(corr, seed):
        raise Implausible("fv/fu = 0.2", result=f"result {seed}")

    with pytest.raises(ReconError) as e:
        solve_with_restarts(implausible, None)
    assert e.value.reason == "implausible_calibration"
    res, attempts = solve_with_restarts(implausible, None, accept_implausible=True)
    assert res == "result 2" and attempts == ["implausible_calibration"] * 3 + ["accepted_implausible"]


def test_a_photo_that_cannot_be_placed_is_named_by_its_file():
    """The engine refuses a view it cannot place by index; the photo solve's refusal names the
    image file, which is what the user can leave out."""
    from recon.photos.scenarios import ScenarioInputs
    from recon.photos.solve import solve_scene
    from recon.simulate import random_scene

    scene = random_scene(300, 4, rng=5, scenario="affine", K=np.array([[1500.0, 0, 800], [0, 1500, 600], [0, 0, 1]]))
    obs = scene.observations.copy()
    obs[2, 5:] = np.nan  # the third photo sees 5 of the points
    names = ["left.jpg", "centre.jpg", "far.jpg", "right.jpg"]
    sc = ScenarioInputs(names, {n: m for m, n in enumerate(names)}, obs, scene.correspondences, [],
                        -np.ones(obs.shape[:2], int), scene.at_infinity, {})
    labels = type("Labels", (), {"scenario": "affine", "pairs": [], "polygons": {}, "excluded": []})()
    with pytest.raises(ReconError) as e:
        solve_scene(sc, labels, (1600, 1200))
    assert e.value.reason == "too_few_points" and e.value.views == (2,)
    assert e.value.message.startswith("View 2 sees only 5 points") and e.value.message.endswith("(View 2 is far.jpg.)")


def test_a_photo_the_others_cannot_place_is_left_out_with_a_warning(report, tmp_path, monkeypatch, capsys):
    """When the registration cannot place one photo (too_few_points naming its view), the run
    leaves that photo out, solves with the others and says so in its warnings; the solution is
    the one the other photos give. The session scene's five photos all register, so the first
    solve is made to refuse its fourth view as the registration would."""
    import recon.photos.pipeline as pipeline

    real, calls = pipeline._solve, []

    def refusing(ws, sc, labels, names, size, pp):
        calls.append(list(sc.names))
        if len(calls) == 1:
            raise ReconError("too_few_points", "View 3 sees only 5 points that other views reconstruct. (View 3 is "
                             f"{sc.names[3]}.)", views=(3,))
        return real(ws, sc, labels, names, size, pp)

    monkeypatch.setattr(pipeline, "_solve", refusing)
    d = _copy_run(report, tmp_path)
    assert main(["reconstruct", str(d), "--force"]) == 0
    left = calls[0][3]
    assert calls[1] == [n for n in calls[0] if n != left]
    assert f"WARNING: {left} cannot be placed among the other photos" in capsys.readouterr().err
    assert main(["export", str(d)]) == 0
    rep = json.loads((d / "out" / "report.json").read_text())
    assert rep["num_images_used"] == 4 and os.path.basename(left) not in (d / "out" / "model_text" / "images.txt").read_text()
    assert list(rep["diagnostics"]["unplaced_photos"]) == [left]
    assert any(w.startswith(f"{left} was left out") for w in rep["warnings"])
    full = np.array(report[0]["K"])  # all five photos' K: the other four give nearly the same
    assert abs(rep["K"][0][0] / full[0, 0] - 1) < 0.01
    # when the others are refused too, the refusal is the photo's, and names the second reason
    calls.clear()

    def refusing_all(ws, sc, *args):
        calls.append(sc.names)
        if len(calls) == 1:
            raise ReconError("too_few_points", "View 3 sees only 5 points.", views=(3,))
        raise ReconError("pairs_not_verified", "The features inside A and B do not look alike.")

    monkeypatch.setattr(pipeline, "_solve", refusing_all)
    assert main(["reconstruct", str(d), "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert err.startswith("recon: error: View 3 sees only 5 points.") and err.endswith("[too_few_points]")
    assert f"Without {left} the other 4 photos were refused too (pairs_not_verified)" in err
