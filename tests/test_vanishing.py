"""The ``vanishing`` scenario: three vanishing directions from drawn line segments, four tracks,
through a lens with barrel distortion."""

import functools
import json
import os
import shutil

import numpy as np
import pytest

from recon import ReconError
from recon.photos.pipeline import run
from recon.photos.render import make_vanishing
from recon.photos.report import PHOTO_SIGMA_FACTOR
from recon.photos.vanishing import (direction_covariance, direction_of_segments, nominal_frame, pixel_from_direction,
                                    segment_frame, vanishing_point, vanishing_point_covariance)

from .conftest import real_data, render_scene

#: 800×600, three views, general K (skew free) and k1: what recon must reach (the adjustment's own
#: 1 σ of the principal point is about 4.5 px here, report.json's K_std 1.4 times that)
FOCAL_REL_TOL = 0.02
PRINCIPAL_POINT_TOL_PX = 9.0
#: bounds in σ are of the metric adjustment's σ (report.json's K_std over its factor)
PRINCIPAL_POINT_TOL_SIGMA = 3.0
SKEW_TOL_SIGMA = 4.0
CAMERA_CENTER_REL_TOL = 0.05


def test_vanishing_point_of_noisy_segments():
    rng = np.random.default_rng(4)
    v = np.array([2500.0, -700.0])
    segs = []
    for _ in range(4):
        a = rng.uniform(0, 800, 2)
        b = a + 0.3 * (v - a)
        segs.append(np.r_[a, b] + rng.normal(0, 0.1, 4))
    h = vanishing_point(np.array(segs))
    assert np.linalg.norm(h[:2] / h[2] - v) < 0.01 * np.linalg.norm(v)
    with pytest.raises(ReconError):
        vanishing_point(np.array(segs[:1]))


def test_two_segments_meet_at_their_vanishing_point():
    """Two exact segments towards one point, weighted or not: their point, exactly. With two
    lines the (2, 3) system's thin SVD has two right vectors, and the last of them is no null
    vector (the 5-view rendered building of scripts/bench_photos.py, a direction drawn with two
    lines, was refused as bad_covariance)."""
    v = np.array([2500.0, -700.0])
    segs = np.array([np.r_[a, a + 0.3 * (v - a)] for a in ([100.0, 200.0], [600.0, 500.0])])
    for weighted in (False, True):
        T = segment_frame(segs)
        d = np.linalg.solve(T, direction_of_segments(segs, T, weighted))
        np.testing.assert_allclose(d[:2] / d[2], v, rtol=1e-9)


def test_vanishing_point_covariance_matches_the_spread_of_noisy_segments():
    # three segments towards a point far outside an 800×600 image, end points with 0.5 px noise:
    # the predicted covariance against 3000 noisy draws (both axes of its ellipse within 10 %)
    rng = np.random.default_rng(7)
    v = np.array([2600.0, -500.0])
    starts = np.array([[100.0, 200.0], [150.0, 500.0], [60.0, 350.0]])
    segs = np.array([np.r_[a, a + 300.0 * (v - a) / np.linalg.norm(v - a)] for a in starts])
    predicted = vanishing_point_covariance(segs, v, 0.5)
    draws = []
    for _ in range(3000):
        h = vanishing_point(segs + rng.normal(0, 0.5, segs.shape))
        draws.append(h[:2] / h[2])
    measured = np.cov(np.array(draws).T)
    w_pred, w_meas = np.linalg.eigvalsh(predicted), np.linalg.eigvalsh(measured)
    np.testing.assert_allclose(np.sqrt(w_meas), np.sqrt(w_pred), rtol=0.1)
    assert np.sqrt(w_pred[1]) > 20 * np.sqrt(w_pred[0])  # long along the lines, short across


def _towards(v, starts, length=300.0):
    """Segments (S, 4) from the points ``starts`` (S, 2) towards the homogeneous point v (3,)."""
    d = v[:2] - starts * v[2]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return np.c_[starts, starts + length * d]


def test_parallel_segments_meet_at_infinity_without_a_division():
    # segments parallel in the image: their point is at infinity (third coordinate zero within
    # its σ), it has a finite covariance, and no pixel is made of it
    rng = np.random.default_rng(3)
    starts = np.array([[100.0, 200.0], [150.0, 420.0], [80.0, 330.0], [120.0, 520.0]])
    seg = _towards(np.array([1.0, 0.2, 0.0]), starts) + rng.normal(0, 0.3, (4, 4))
    T = nominal_frame(np.array([400.0, 300.0]))
    v = direction_of_segments(seg, T)
    C = direction_covariance(seg, v, T, 0.3)
    assert np.all(np.isfinite(C)) and abs(v[2]) < 3 * np.sqrt(C[2, 2])
    p, Cp = pixel_from_direction(v, C, T)
    assert np.isnan(p).all() and np.isnan(Cp).all()


def test_homogeneous_covariance_matches_the_spread_near_infinity():
    # four segments towards a point 40 000 px out (a facade seen nearly face-on), 0.5 px end-point
    # noise: the rank-2 covariance of the unit point against 3000 noisy draws (both axes within 10 %)
    rng = np.random.default_rng(8)
    T = nominal_frame(np.array([400.0, 300.0]))
    truth = np.array([40000.0, 900.0, 1.0])
    seg = _towards(truth, np.array([[100.0, 150.0], [120.0, 450.0], [60.0, 300.0], [200.0, 560.0]]), 500.0)
    v0 = T @ truth
    v0 /= np.linalg.norm(v0)
    predicted = direction_covariance(seg, v0, T, 0.5)
    draws = []
    for _ in range(3000):
        v = direction_of_segments(seg + rng.normal(0, 0.5, seg.shape), T)
        draws.append(v * np.sign(v @ v0))
    measured = np.cov(np.array(draws).T)
    E = np.linalg.svd(np.eye(3) - np.outer(v0, v0))[0][:, :2]  # the tangent plane at the point
    np.testing.assert_allclose(np.sqrt(np.linalg.eigvalsh(E.T @ measured @ E)),
                               np.sqrt(np.linalg.eigvalsh(E.T @ predicted @ E)), rtol=0.1)
    # finite within its precision: a pixel, with the covariance the pixel formula gives
    p, Cp = pixel_from_direction(v0, predicted, T)
    np.testing.assert_allclose(p, truth[:2], rtol=1e-9)
    np.testing.assert_allclose(Cp, vanishing_point_covariance(seg, truth[:2], 0.5), rtol=1e-6)


def test_drawn_lines_parallel_in_one_image_are_left_out_there():
    from recon.photos.labels import Labels
    from recon.photos.vanishing import observations_from_lines

    rng = np.random.default_rng(2)
    starts = np.array([[100.0, 200.0], [150.0, 420.0], [80.0, 330.0]])

    def direction(v):
        return _towards(np.asarray(v, float), starts) + rng.normal(0, 0.2, (3, 4))

    far, up, side = [3000.0, 250.0, 1.0], [380.0, -5000.0, 1.0], [-2000.0, 300.0, 1.0]
    lines = {"a.jpg": [direction(far), direction(up), direction(side)],
             "b.jpg": [direction([1.0, 0.05, 0.0]), direction(up), direction(side)],  # face-on: parallel
             "c.jpg": [direction(far), direction(up), np.zeros((0, 4))]}
    obs = observations_from_lines(Labels("vanishing", {}, lines=lines), ["a.jpg", "b.jpg", "c.jpg"])
    assert obs.at_infinity[1, 0] and np.isnan(obs.points[1, 0]).all()
    assert np.isfinite(obs.points[[0, 2], 0]).all() and np.isfinite(obs.points[:, 1]).all()
    assert np.isnan(obs.points[2, 2]).all() and not obs.at_infinity[2, 2]
    # with direction 1 parallel in c.jpg too it is left in one image: refused, saying where and why
    lines["c.jpg"][0] = direction([1.0, 0.05, 0.0])
    lines["a.jpg"][2] = np.zeros((0, 4))
    with pytest.raises(ReconError) as e:
        observations_from_lines(Labels("vanishing", {}, lines=lines), ["a.jpg", "b.jpg", "c.jpg"])
    assert e.value.reason == "too_few_lines"
    msg = e.value.message
    assert "Direction 1 has a vanishing point in 1 image(s) (a.jpg)" in msg
    assert "b.jpg (3 segments, parallel within their precision)" in msg and "c.jpg (3 segments" in msg


#: the rendered building's lens (the other scenes' mild barrel distortion)
K1 = -0.06
K1_REL_TOL = 0.15
#: the 800×600 building has few tracks: its k1 is known to about ±0.009 (15 %) from the
#: adjustment's covariance, so the end-to-end check is in units of that σ (and a loose cap)
K1_TOL_SIGMA = 2.5
K1_REL_CAP = 0.3


def test_engine_takes_vanishing_points_as_undistorted_observations():
    # the paper's vanishing scene through a lens (k1 = -0.05) seen by the tracks only: the
    # vanishing points are where undistorted lines meet, and the engine leaves them so
    from recon import stratified_reconstruction
    from recon.bundle import distorted_projection
    from recon.simulate import IMAGE_SIZE, make_scene

    rng = np.random.default_rng(2)
    sc = make_scene("vanishing", 0)
    k1 = -0.05
    obs = distorted_projection(sc.K, k1, sc.rotations, sc.translations, sc.points, undistorted=sc.at_infinity)
    pinhole = distorted_projection(sc.K, 0.0, sc.rotations, sc.translations, sc.points)
    np.testing.assert_allclose(obs[:, sc.at_infinity], pinhole[:, sc.at_infinity])
    assert np.abs(obs[:, ~sc.at_infinity] - pinhole[:, ~sc.at_infinity]).max() > 5.0  # the lens shows
    obs[:, ~sc.at_infinity] += rng.normal(0, 0.3, obs[:, ~sc.at_infinity].shape)
    res = stratified_reconstruction(obs, sc.correspondences, at_infinity=sc.at_infinity, distortion=True,
                                    refine_radial=True, undistorted=sc.at_infinity, image_size=IMAGE_SIZE, rng=0)
    assert abs(res.K[0, 0] / sc.K[0, 0] - 1) < 0.005
    assert np.linalg.norm(res.K[:2, 2] - sc.K[:2, 2]) < 3.0
    assert abs(res.metric.radial / k1 - 1) < 0.05
    with pytest.raises(ReconError):
        stratified_reconstruction(obs, sc.correspondences, undistorted=sc.at_infinity[:-1])


@pytest.fixture(scope="module")
def building(tmp_path_factory):
    return render_scene(tmp_path_factory, "building", functools.partial(make_vanishing, k1=K1), (800, 600), 3, 0)


def test_vanishing_against_ground_truth(building):
    # the general K, asked for: its skew is tested against its σ (by default this facade's
    # general K can draw the square-pixel hint and be solved again with square pixels)
    rep = run(str(building / "images"), str(building / "labels.json"), str(building / "out"), colmap=False,
              intrinsics="general")
    assert rep["scenario"] == "vanishing"
    assert rep["diagnostics"]["affine"]["rule"] == "contains_points_at_infinity"
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < FOCAL_REL_TOL
    assert g["principal_point_error_px"] < PRINCIPAL_POINT_TOL_PX
    assert g["principal_point_error_sigma"] < PRINCIPAL_POINT_TOL_SIGMA / PHOTO_SIGMA_FACTOR  # in K_std's σ
    adjustment_std = rep["K_std_adjustment"]  # the other bounds in σ are of the adjustment's σ
    assert abs(rep["K"][0][1]) < SKEW_TOL_SIGMA * adjustment_std["skew"]  # the truth has none
    assert max(g["camera_center_rel_error"]) < CAMERA_CENTER_REL_TOL
    # the lens is modelled: k1 from the tracks, the lines undistorted with the tracks' λ
    k1, k1_std = rep["distortion"]["k1"], adjustment_std["k1"]
    assert abs(k1 - K1) < K1_TOL_SIGMA * k1_std and abs(k1 / K1 - 1) < K1_REL_CAP
    assert k1_std < 0.25 * abs(K1)  # the σ itself is not a free pass
    assert rep["diagnostics"]["lines_undistorted_with"]["lambda"] > 0  # barrel: λ > 0 undistorts outwards


def test_too_few_lines_are_refused(building, tmp_path):
    d = tmp_path / "b"
    shutil.copytree(building / "images", d / "images")
    L = json.loads((building / "labels.json").read_text())
    for e in L["images"][1:]:
        e["lines"][2] = []  # direction 3 drawn in one image only
    (d / "labels.json").write_text(json.dumps(L))
    with pytest.raises(ReconError) as e:
        run(str(d / "images"), str(d / "labels.json"), str(d / "out"), colmap=False)
    assert e.value.reason == "too_few_lines" and "Direction 3" in e.value.message
    assert not (d / "out").exists()  # refused before anything is written


HERZJESU = os.path.join(real_data(), "strecha_herzjesu_p8")
HERZJESU_LABELS = os.path.join(os.path.dirname(__file__), "data", "strecha_herzjesu_p8", "labels.json")
#: issue 19's targets on Herz-Jesu-P8 views 0000-0003 (3072×2048, K.txt calibrated to a fraction
#: of a pixel), lines found by recon inside polygon A / the shipped drawn lines; measured: 0.24 %,
#: 4.8 px and 0.30 %, 5.6 px, rotations within 0.06° (recon's own 1 σ of the principal point is
#: 1.2 px, the adjustment's σ assumes independent keypoint errors)
HERZJESU_FOUND = {"focal": 0.01, "principal_point_px": 12.0}
HERZJESU_DRAWN = {"focal": 0.005, "principal_point_px": 8.0}
HERZJESU_ROTATION_DEG = 1.0


def _herzjesu_scene(d, views, keep_lines: bool):
    """A scene folder ``d`` of Herz-Jesu ``views``: images/ linked to the data set's photos, the
    shipped labels of those views (without their lines unless ``keep_lines``), ground_truth.json
    from the data set's cameras/."""
    from recon.photos.ground_truth import strecha_ground_truth

    names = [f"{v:04d}.jpg" for v in views]
    (d / "images").mkdir(parents=True)
    for n in names:
        (d / "images" / n).symlink_to(os.path.join(HERZJESU, "images", n))
    doc = json.loads(open(HERZJESU_LABELS).read())
    doc["images"] = [e for e in doc["images"] if e["name"] in names]
    for e in doc["images"]:
        if not keep_lines:
            e.pop("lines")
    (d / "labels.json").write_text(json.dumps(doc))
    (d / "ground_truth.json").write_text(json.dumps(strecha_ground_truth(HERZJESU, names)))
    return d


@pytest.mark.slow
def test_herzjesu_views_0_to_3_reach_the_targets(tmp_path):
    """Real calibrated photos of a church facade (Strecha's Herz-Jesu-P8), views 0000-0003: the
    three directions found by recon inside polygon A give K within 1 % and 12 px of K.txt, the
    drawn lines within 0.5 % and 8 px, and every camera's rotation is within 1° of the ground
    truth after the worlds are aligned."""
    if not os.path.isdir(HERZJESU):
        pytest.skip(f"{HERZJESU} is not on this machine")
    found = _herzjesu_scene(tmp_path / "found", range(4), keep_lines=False)
    rep = run(str(found / "images"), str(found / "labels.json"), str(found / "out"), colmap=False)
    assert rep["num_images_used"] == 4
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < HERZJESU_FOUND["focal"]
    assert g["principal_point_error_px"] < HERZJESU_FOUND["principal_point_px"]
    assert max(g["rotation_error_deg"]) < HERZJESU_ROTATION_DEG
    # every image has a point of every direction: the depth direction too, whose point lies in
    # the image in 0002 and 0003 (it used to be dropped as "inside the outline")
    assert all(v is not None for vps in rep["diagnostics"]["vanishing_points"].values() for v in vps)

    drawn = _herzjesu_scene(tmp_path / "drawn", range(4), keep_lines=True)
    shutil.copytree(found / "out", drawn / "out")  # the same features and matches
    (drawn / "out" / ".work" / "reconstruction.npz").unlink()
    rep = run(str(drawn / "images"), str(drawn / "labels.json"), str(drawn / "out"), colmap=False)
    assert "detected_lines" not in rep["diagnostics"]
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < HERZJESU_DRAWN["focal"]
    assert g["principal_point_error_px"] < HERZJESU_DRAWN["principal_point_px"]
    assert max(g["rotation_error_deg"]) < HERZJESU_ROTATION_DEG
