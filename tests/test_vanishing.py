"""The ``vanishing`` scenario: three vanishing directions from drawn line segments, four tracks,
through a lens with barrel distortion."""

import functools
import json
import shutil

import numpy as np
import pytest

from recon import ReconError
from recon.photos.pipeline import run
from recon.photos.render import make_vanishing
from recon.photos.vanishing import vanishing_point, vanishing_point_covariance

from .conftest import render_scene

#: 800×600, three views, general K (skew free) and k1: what recon must reach (recon's own 1 σ
#: of the principal point is about 4.5 px here)
FOCAL_REL_TOL = 0.02
PRINCIPAL_POINT_TOL_PX = 9.0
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
    rep = run(str(building / "images"), str(building / "labels.json"), str(building / "out"), colmap=False)
    assert rep["scenario"] == "vanishing"
    assert rep["diagnostics"]["affine"]["rule"] == "contains_points_at_infinity"
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < FOCAL_REL_TOL
    assert g["principal_point_error_px"] < PRINCIPAL_POINT_TOL_PX
    assert g["principal_point_error_sigma"] < PRINCIPAL_POINT_TOL_SIGMA
    assert abs(rep["K"][0][1]) < SKEW_TOL_SIGMA * rep["K_std"]["skew"]  # the truth has none
    assert max(g["camera_center_rel_error"]) < CAMERA_CENTER_REL_TOL
    # the lens is modelled: k1 from the tracks, the lines undistorted with the tracks' λ
    k1, k1_std = rep["distortion"]["k1"], rep["K_std"]["k1"]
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
