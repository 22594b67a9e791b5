"""The self-check (recon.selfcheck): a correct result passes every check, and a scene or a
result built to fail one check fails that check."""

from dataclasses import replace

import numpy as np
import pytest

from recon import stratified_reconstruction
from recon.selfcheck import self_check
from recon.simulate import IMAGE_SIZE, make_scene, random_scene

from .conftest import noisy

CHECKS = ["aspect", "skew", "skew_sigmas", "principal_point", "focal_widths", "pair_inliers", "rms_ratio", "k_sigma", "in_front"]


def _solve(scene, obs=None, **kw):
    obs = scene.observations if obs is None else obs
    res = stratified_reconstruction(obs, scene.correspondences, at_infinity=scene.at_infinity, rng=0, **kw)
    return res, obs


def _failed(check) -> list[str]:
    return [c.name for c in check.failed]


@pytest.mark.parametrize("scenario", ["affine", "similar", "moving", "mirror", "vanishing"])
def test_correct_results_pass_every_check(scenario):
    scene = make_scene(scenario, rng=3)
    res, obs = _solve(scene, noisy(scene, 0.5, seed=1), similarity=scenario in ("similar", "moving", "mirror"))
    pairs = len(scene.correspondences) if scenario == "vanishing" else None
    check = self_check(res, obs, IMAGE_SIZE, min_inliers=pairs)
    assert check.ok, check.summary()
    assert [c.name for c in check.checks] == CHECKS
    report = check.as_json()
    assert set(report) == set(CHECKS) and all(v["ok"] for v in report.values())
    assert report["in_front"]["value"] == 1.0 and check.summary() == ""


def _camera_scene(K, views=3, rng=5):
    """A random scene seen by a camera with intrinsics K (3, 3), and its exact solution."""
    scene = random_scene(200, views, rng=rng, K=np.asarray(K, float), scenario="affine")
    return _solve(scene)


@pytest.mark.parametrize("K, name", [
    ([[1000.0, 0, 512], [0, 500, 384], [0, 0, 1]], "aspect"),  # fv/fu = 0.5
    ([[1000.0, 120, 512], [0, 1000, 384], [0, 0, 1]], ["skew", "skew_sigmas"]),  # 12 % of fu, exact data
    ([[1000.0, 0, -300], [0, 1000, 384], [0, 0, 1]], "principal_point"),  # left of the image
    ([[100.0, 0, 512], [0, 100, 384], [0, 0, 1]], "focal_widths"),  # 0.1 image widths: 157° wide
    ([[30000.0, 0, 512], [0, 30000, 384], [0, 0, 1]], "focal_widths"),  # 29 widths: 2° wide
])
def test_a_camera_no_lens_has_is_flagged(K, name):
    """The data are exact and the solution is right; the camera is what no real one is."""
    res, obs = _camera_scene(K)
    np.testing.assert_allclose(res.K, K, rtol=1e-4, atol=1e-3)  # recon found it exactly
    assert _failed(self_check(res, obs, IMAGE_SIZE)) == (name if isinstance(name, list) else [name])


def test_few_agreeing_pairs_are_flagged():
    """72 % of 200 pairs replaced by random ones: the 3-D map found is right (exact data) and
    rests on the 56 pairs left intact, under the 30 % (60) required."""
    scene = random_scene(400, 3, rng=5, scenario="affine")
    corr = scene.correspondences.copy()
    rng = np.random.default_rng(0)
    wrong = rng.choice(len(corr), int(0.72 * len(corr)), replace=False)
    corr[wrong, 1] = rng.permutation(corr[wrong, 1])
    res = stratified_reconstruction(scene.observations, corr, rng=0)
    np.testing.assert_allclose(res.K, scene.K, atol=1e-6)
    assert int(res.affine.inliers.sum()) == len(corr) - len(wrong)
    check = self_check(res, scene.observations, IMAGE_SIZE)
    assert _failed(check) == ["pair_inliers"]
    inliers = int(res.affine.inliers.sum())
    assert check.as_json()["pair_inliers"] == {"value": inliers, "limit": 60, "ok": False}


def test_the_vanishing_scenario_needs_all_of_its_constructed_pairs():
    scene = make_scene("vanishing", rng=0)
    res, obs = _solve(scene)
    P = len(scene.correspondences)
    assert self_check(res, obs, IMAGE_SIZE, min_inliers=P).ok
    assert "pair_inliers" in _failed(self_check(res, obs, IMAGE_SIZE))  # 5 pairs are under 12


def test_a_metric_model_far_worse_than_the_projective_one_is_flagged():
    scene = make_scene("affine", rng=5)
    res, obs = _solve(scene, noisy(scene, 0.5, seed=2))
    assert self_check(res, obs, IMAGE_SIZE).ok
    bad = replace(res, metric=replace(res.metric, rms=3.0 * res.projective.rms + 0.6))
    assert _failed(self_check(bad, obs, IMAGE_SIZE)) == ["rms_ratio"]


def test_a_k_the_images_do_not_pin_down_is_flagged():
    """100 points per object seen with 8 px of noise in three views: K's σ is over 5 % of the
    focal length (and its error of the same size: the σ is honest, the K useless)."""
    scene = random_scene(200, 3, rng=5, scenario="affine")
    res, obs = _solve(scene, noisy(scene, 8.0, seed=3))
    check = self_check(res, obs, IMAGE_SIZE)
    assert "k_sigma" in _failed(check)
    assert check.as_json()["k_sigma"]["value"] > 0.05
    unrefined, _ = _solve(scene, refine=False)
    assert "k_sigma" in _failed(self_check(unrefined, scene.observations, IMAGE_SIZE))  # no covariance


def test_points_behind_the_cameras_are_flagged():
    scene = make_scene("affine", rng=5)
    res, obs = _solve(scene)
    X = res.metric.points.copy()
    behind = np.arange(0, len(X), 10)  # 10 % of the points mirrored through camera 0's centre
    X[behind, :3] *= -1.0
    bad = replace(res, metric=replace(res.metric, points=X))
    check = self_check(bad, obs, IMAGE_SIZE)
    assert _failed(check) == ["in_front"]
    assert check.as_json()["in_front"]["value"] == pytest.approx(1 - len(behind) / len(X))


def test_a_skew_many_sigmas_from_zero_is_flagged():
    """A general K from noisy data: its skew lies within a few σ of 0 and passes; the same
    result with the skew moved to 10 σ (at least 10 floors of 1e-3 f) fails skew_sigmas alone
    (|skew|/fu stays far under 0.05)."""
    scene = make_scene("affine", rng=5)
    res, obs = _solve(scene, noisy(scene, 0.5, seed=2))
    check = self_check(res, obs, IMAGE_SIZE)
    assert check.ok, check.summary()
    sd = res.diagnostics["metric"]["intrinsics_std_model"]["skew"]  # the σ the check measures in
    f = float(np.sqrt(res.K[0, 0] * res.K[1, 1]))
    assert abs(res.K[0, 1]) <= 8 * max(sd, 1e-3 * f)
    K = res.K.copy()
    K[0, 1] = 10 * max(sd, 1e-3 * f)
    bad = replace(res, K=K)
    check = self_check(bad, obs, IMAGE_SIZE)
    assert _failed(check) == ["skew_sigmas"]
    assert check.as_json()["skew_sigmas"]["value"] == pytest.approx(10.0)
