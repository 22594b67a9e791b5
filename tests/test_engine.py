"""recon.stratified_reconstruction: scenarios, accuracy, refusals, and the simulate CLI."""

import json

import numpy as np
import pytest

from recon import ReconError, stratified_reconstruction
from recon.linalg import project
from recon.simulate import make_scene, perpendicular_angles, random_scene, run_simulation

from .conftest import EXACT_ANGLE_TOL, EXACT_K_TOL, noisy


def _run(scene, obs=None, **kw):
    return stratified_reconstruction(
        scene.observations if obs is None else obs, scene.correspondences,
        at_infinity=scene.at_infinity, rng=0, **kw,
    )


def _assert_within_sigmas(res, K, k: float) -> None:
    """fu, fv, u0 and v0 of the result within ``k`` of its own 1 σ of the true K (3, 3)."""
    std = res.diagnostics["metric"]["intrinsics_std"]
    for name, (i, j) in {"fu": (0, 0), "fv": (1, 1), "u0": (0, 2), "v0": (1, 2)}.items():
        assert abs(res.K[i, j] - K[i, j]) <= k * std[name], (name, res.K[i, j], K[i, j], std[name])


class TestScenarios:
    def test_exact_data_recovers_K(self, paper_scene):
        res = _run(paper_scene)
        np.testing.assert_allclose(res.K, paper_scene.K, atol=EXACT_K_TOL)
        assert res.K[2, 2] == 1.0

    def test_output_contract(self, paper_scene):
        res = _run(paper_scene)
        M, N = paper_scene.observations.shape[:2]
        assert res.cameras.shape == (M, 3, 4) and res.points.shape == (N, 4)
        np.testing.assert_allclose(res.cameras[0], res.K @ np.eye(3, 4), atol=1e-9)
        fin = ~paper_scene.at_infinity
        np.testing.assert_allclose(res.points[fin, 3], 1.0)
        d = res.diagnostics
        for key in ("projective", "quasi_affine", "affine", "metric", "timings", "scale_gauge"):
            assert key in d
        assert {"eigenvalues", "candidates", "rule", "modulus_residuals"} <= set(d["affine"])
        json.dumps(d)  # JSON-ready

    def test_right_angles_after_metric_upgrade(self, paper_scene):
        res = _run(paper_scene)
        P = res.points[paper_scene.faces_x.reshape(-1)]
        faces = (P[:, :3] / P[:, 3:]).reshape(3, 5, 5, 3)
        np.testing.assert_allclose(perpendicular_angles(faces), 90.0, atol=EXACT_ANGLE_TOL)

    def test_metric_structure_is_a_similarity_of_the_truth(self, affine_scene):
        res = _run(affine_scene)
        X = res.points[:, :3]
        Xt = affine_scene.points[:, :3] / affine_scene.points[:, 3:]
        # camera 0 is the world frame in both, so the map is a pure scale
        s = np.linalg.norm(Xt) / np.linalg.norm(X)
        np.testing.assert_allclose(X * s, Xt, atol=1e-8)

    def test_noisy_accuracy(self):
        # 1 px of noise: every entry of K within 4 of its own reported σ (a two-sided 6e-5
        # chance each if the σ is right, which test_intrinsics_std_matches_the_spread_of_the_errors
        # checks), and the RMS of 2-D residuals near sqrt(2) px (minus the parameters' share)
        scene = make_scene("affine", rng=11)
        res = _run(scene, noisy(scene, 1.0, seed=4))
        std = res.diagnostics["metric"]["intrinsics_std"]
        err = (res.K - scene.K)[[0, 1, 0, 1, 0], [0, 1, 2, 2, 1]]
        sigma = np.array([std["fu"], std["fv"], std["u0"], std["v0"], std["skew"]])
        assert np.all(np.abs(err) < 4.0 * sigma), (err, sigma)
        assert np.all(sigma < 3.0)  # 225 points in 3 views pin K to a few px at 1 px noise
        assert 1.0 < res.diagnostics["metric"]["rms_px"] < 1.45

    def test_refinement_removes_error_of_linear_chain(self):
        errs_lin, errs_ref = [], []
        for k in range(6):
            scene = make_scene("affine", rng=100 + k)
            obs = noisy(scene, 1.5, seed=k)
            lin = _run(scene, obs, refine=False)
            ref = _run(scene, obs)
            errs_lin.append(np.abs(lin.K - scene.K)[:2].sum())
            errs_ref.append(np.abs(ref.K - scene.K)[:2].sum())
        assert np.mean(errs_ref) < np.mean(errs_lin)

    def test_intrinsics_std_matches_the_spread_of_the_errors(self):
        # 16 scenes with 1 px Gaussian noise: each error over its reported σ is a draw of unit
        # variance if the covariance is right; the RMS of 16 such draws lies in [0.5, 1.6] with
        # probability > 99.8 % (χ²₁₆). A σ off by a factor of 2.5 either way fails.
        z = []
        for k in range(16):
            scene = make_scene("affine", rng=k)
            res = _run(scene, noisy(scene, 1.0, seed=100 + k))
            std = res.diagnostics["metric"]["intrinsics_std"]
            err = res.K[[0, 1, 0, 1], [0, 1, 2, 2]] - scene.K[[0, 1, 0, 1], [0, 1, 2, 2]]
            z.append(err / np.array([std["fu"], std["fv"], std["u0"], std["v0"]]))
        rms = np.sqrt(np.mean(np.square(z), axis=0))
        assert np.all((rms > 0.5) & (rms < 1.6)), rms

    def test_the_robust_std_agrees_with_the_model_on_independent_errors(self):
        # 1 px Gaussian noise on every observation, alike everywhere: the sandwich estimates the
        # same covariance as σ̂² S⁺. Over 8 scenes the geometric mean of their ratio per entry
        # of K lies within [0.8, 1.25] (its own spread is about 5 % a scene).
        ratios = []
        for k in range(8):
            scene = make_scene("affine", rng=k)
            m = _run(scene, noisy(scene, 1.0, seed=100 + k)).diagnostics["metric"]
            model, robust = m["intrinsics_std_model"], m["intrinsics_std_robust"]
            ratios.append([robust[n] / model[n] for n in ("fu", "fv", "u0", "v0")])
            assert all(m["intrinsics_std"][n] == max(model[n], robust[n]) for n in model)
        mean = np.exp(np.mean(np.log(ratios), axis=0))
        assert np.all((mean > 0.8) & (mean < 1.25)), mean

    def test_intrinsics_std_holds_when_the_pairs_are_noisier_than_the_tracks(self):
        # 40 pairs carry the calibration, and each pair's B point sits 1 cm (about 1.5 px) off
        # A's image of it, as a feature found at a slightly different place on a second print;
        # 400 tracks have 0.2 px of noise. The model's σ̂ is the tracks' and its σ of K is about
        # 2x too small (RMS of error/σ 1.7-2.1 here); the reported σ must hold: the RMS of 16
        # error/σ draws in [0.5, 1.6] (χ²₁₆ at > 99.8 %).
        z, z_model = [], []
        for k in range(16):
            scene = random_scene(400, 4, rng=k)
            rng = np.random.default_rng(100 + k)
            pairs = scene.correspondences[rng.choice(len(scene.correspondences), 40, replace=False)]
            pts = scene.points.copy()
            pts[pairs[:, 1], :3] += rng.normal(0.0, 0.01, (len(pairs), 3))
            obs = project(scene.cameras(), pts) + rng.normal(0.0, 0.2, scene.observations.shape)
            res = stratified_reconstruction(obs, pairs, at_infinity=scene.at_infinity, rng=0)
            err = res.K[[0, 1, 0, 1], [0, 1, 2, 2]] - scene.K[[0, 1, 0, 1], [0, 1, 2, 2]]
            for key, out in (("intrinsics_std", z), ("intrinsics_std_model", z_model)):
                std = res.diagnostics["metric"][key]
                out.append(err / np.array([std["fu"], std["fv"], std["u0"], std["v0"]]))
        rms = np.sqrt(np.mean(np.square(z), axis=0))
        assert np.all((rms > 0.5) & (rms < 1.6)), rms
        assert np.sqrt(np.mean(np.square(z_model))) > 1.6  # the case the sandwich is for

    def test_reuse_keeps_the_projective_strata_and_starts_from_the_metric_result(self):
        scene = make_scene("affine", rng=11)
        obs = noisy(scene, 0.5, seed=3)
        first = stratified_reconstruction(obs, scene.correspondences[::2], at_infinity=scene.at_infinity, rng=0)
        cold = _run(scene, obs)
        warm = stratified_reconstruction(obs, scene.correspondences, at_infinity=scene.at_infinity, rng=0,
                                         reuse=first)
        assert warm.projective is first.projective and warm.quasi_affine is first.quasi_affine
        assert warm.diagnostics["metric"]["started_from"] == "reused_metric"
        assert cold.diagnostics["metric"]["started_from"] == "linear"
        # the same minimum from either start (all pairs, the same observations)
        np.testing.assert_allclose(warm.K, cold.K, atol=0.05)
        N = obs.shape[1]
        kept = scene.correspondences[(scene.correspondences < N - 1).all(axis=1)]
        with pytest.raises(ReconError) as e:  # other observations: refused
            stratified_reconstruction(obs[:, :-1], kept, rng=0, reuse=first)
        assert e.value.reason == "bad_shape"

    def test_strata_reused_cold_give_the_fresh_solve_of_another_model(self):
        # the square-pixel fallback of the photo pipeline: the general solve's strata and the
        # stream where its projective stratum left it give what a fresh square solve gives
        scene = random_scene(300, 4, rng=12, scenario="similar")
        obs = noisy(scene, 0.5, seed=5)
        kw = dict(huber=2.0, reject_outliers=True, max_outlier_fraction=0.05, similarity=True)
        general = _run(scene, obs, **kw)
        fresh = _run(scene, obs, intrinsics="square_pixels", **kw)
        again = stratified_reconstruction(obs, scene.correspondences, at_infinity=scene.at_infinity,
                                          intrinsics="square_pixels", rng=general.stream_after_projective(),
                                          reuse=general, warm_start=False, **kw)
        assert again.projective is general.projective and again.projective_stream is None
        assert again.diagnostics["metric"]["started_from"] == "linear"
        np.testing.assert_array_equal(again.affine.inliers, fresh.affine.inliers)
        np.testing.assert_allclose(again.K, fresh.K, rtol=1e-12)
        np.testing.assert_allclose(again.points, fresh.points, rtol=1e-9, atol=1e-12)
        # the stream matters: reused strata from the call's own seed draw other samples
        assert not np.array_equal(general.stream_after_projective().integers(1 << 62, size=4),
                                  np.random.default_rng(0).integers(1 << 62, size=4))
        with pytest.raises(ReconError) as e:
            again.stream_after_projective()
        assert e.value.reason == "bad_argument"

    def test_intrinsics_std_follows_the_model(self):
        scene = random_scene(200, 2, rng=4, K=np.array([[1000.0, 0, 512], [0, 1000, 384], [0, 0, 1]]),
                             scenario="similar")
        res = _run(scene, noisy(scene, 0.5, seed=1), intrinsics="square_pixels")
        std = res.diagnostics["metric"]["intrinsics_std"]
        assert std["fu"] == std["fv"] > 0 and std["skew"] == 0.0 and std["u0"] > 0
        assert "intrinsics_std" not in _run(scene, intrinsics="square_pixels", refine=False).diagnostics["metric"]

    def test_metric_adjustment_drops_what_the_projective_one_let_through(self):
        """15 observations of one view moved 2.5 px (under the projective stage's 3 px floor) on
        0.25 px noise: the metric stage finds most of them and K is as good as without them."""
        scene = make_scene("affine", rng=11)
        obs = noisy(scene, 0.25, seed=4)
        clean = _run(scene, obs, huber=2.0, reject_outliers=True)
        rng = np.random.default_rng(0)
        cols = rng.choice(obs.shape[1], 15, replace=False)
        d = rng.normal(size=(15, 2))
        bad = obs.copy()
        bad[2, cols] += 2.5 * d / np.linalg.norm(d, axis=1, keepdims=True)
        kept = _run(scene, bad, huber=2.0, reject_outliers=False)
        dropped = _run(scene, bad, huber=2.0, reject_outliers=True)
        assert dropped.diagnostics["projective"]["outlier_observations"] < 5
        assert dropped.diagnostics["metric"]["outlier_observations"] >= 12
        mask = dropped.metric.outliers
        assert mask[2, cols].sum() >= 12 and mask.sum() == dropped.diagnostics["metric"]["outlier_observations"]
        assert np.isnan(dropped.metric_observations(bad)[mask]).all()
        assert kept.metric.outliers is None

        def err(r):
            return np.abs(r.K - scene.K).max()

        assert err(dropped) < 1.25 * err(clean) + 0.1 < err(kept)

    def test_far_vanishing_points_are_not_judged_in_pixels(self):
        """Vanishing points 150 px off along their lines (their covariance says so): the metric
        result is not refused for their pixel residuals, and K is right."""
        scene = make_scene("vanishing", rng=0)
        obs = noisy(scene, 0.3, seed=1)
        inf = np.flatnonzero(scene.at_infinity)
        M, N = obs.shape[:2]
        cov = np.full((M, N, 2, 2), np.nan)
        rng = np.random.default_rng(2)
        for v in inf:
            along = obs[:, v] - scene.K[:2, 2]
            along /= np.linalg.norm(along, axis=1, keepdims=True)
            across = np.c_[-along[:, 1], along[:, 0]]
            cov[:, v] = 150.0**2 * np.einsum("mi,mj->mij", along, along) + 0.3**2 * np.einsum("mi,mj->mij", across, across)
            obs[:, v] += 150.0 * rng.choice([-1.0, 1.0], (M, 1)) * along
        res = _run(scene, obs, huber=2.0, reject_outliers=True, observation_covariance=cov)
        assert res.diagnostics["metric"]["rms_px"] < 1.0
        assert np.abs(res.K - scene.K).max() < 0.02 * scene.K[0, 0]

    def test_many_views_with_missing_data(self, multiview_scene):
        res = _run(multiview_scene, noisy(multiview_scene, 0.5))
        np.testing.assert_allclose(res.K, multiview_scene.K, atol=15)
        assert res.diagnostics["metric"]["rms_px"] < 0.5 * 1.45

    @pytest.mark.parametrize("model", ["zero_skew", "square_pixels"])
    def test_two_views_with_constrained_intrinsics(self, model):
        K = np.array([[1000.0, 0, 512], [0, 1000, 384], [0, 0, 1]])
        scene = random_scene(200, 2, rng=4, K=K, scenario="similar")
        res = _run(scene, intrinsics=model)
        np.testing.assert_allclose(res.K, K, atol=1e-5)


class TestKnownPrincipalPoint:
    """``principal_point``: a known principal point held in the linear K and the adjustment."""

    @pytest.mark.parametrize("model,views", [("general", 3), ("zero_skew", 2), ("square_pixels", 2)])
    @pytest.mark.parametrize("refine", [False, True])
    def test_exact_data_give_exact_k(self, model, views, refine):
        K = np.array([[1000.0, 0, 530], [0, 1000, 370], [0, 0, 1]])
        scene = random_scene(200, views, rng=4, K=K, scenario="similar")
        res = _run(scene, intrinsics=model, refine=refine, principal_point=(530.0, 370.0))
        np.testing.assert_allclose(res.K, K, atol=1e-5)

    def test_the_given_point_is_held_and_has_no_std(self):
        scene = make_scene("affine", rng=11)  # principal point (512, 384)
        obs = noisy(scene, 0.5, seed=2)
        free = _run(scene, obs)
        held = _run(scene, obs, principal_point=(512.0, 384.0))
        wrong = _run(scene, obs, principal_point=(532.0, 384.0))
        np.testing.assert_allclose(held.K[:2, 2], [512, 384], atol=1e-9)
        np.testing.assert_allclose(wrong.K[:2, 2], [532, 384], atol=1e-9)
        std_free, std_held = (r.diagnostics["metric"]["intrinsics_std"] for r in (free, held))
        assert std_held["u0"] == std_held["v0"] == 0.0 and std_free["u0"] > 0
        # knowing two parameters can only sharpen the focal length
        assert std_held["fu"] < std_free["fu"] and std_held["fv"] < std_free["fv"]
        assert abs(held.K[0, 0] - 1000) < 4 * std_held["fu"] + 1
        assert held.diagnostics["metric"]["principal_point_fixed"] == [512.0, 384.0]
        assert free.diagnostics["metric"]["principal_point_fixed"] is None

    @pytest.mark.parametrize("bad", [(1.0,), (np.nan, 2.0), "centre"])
    def test_bad_principal_point(self, affine_scene, bad):
        with pytest.raises(ReconError) as e:
            _run(affine_scene, principal_point=bad)
        assert e.value.reason == "bad_argument"


class TestRefusals:
    def test_bad_shape(self, affine_scene):
        with pytest.raises(ReconError) as e:
            stratified_reconstruction(affine_scene.observations[..., :1], affine_scene.correspondences)
        assert e.value.reason == "bad_shape"
        assert isinstance(e.value, ValueError)

    def test_inf(self, affine_scene):
        obs = affine_scene.observations.copy()
        obs[1, 3, 0] = np.inf
        with pytest.raises(ReconError, match="inf") as e:
            stratified_reconstruction(obs, affine_scene.correspondences)
        assert e.value.reason == "non_finite"

    def test_too_few_correspondences(self, affine_scene):
        with pytest.raises(ReconError) as e:
            stratified_reconstruction(affine_scene.observations, affine_scene.correspondences[:4])
        assert e.value.reason == "too_few_correspondences"

    def test_coplanar_group(self, affine_scene):
        corr = affine_scene.correspondences[:25]  # the face z = 3 only
        with pytest.raises(ReconError) as e:
            stratified_reconstruction(affine_scene.observations, corr, rng=0)
        assert e.value.reason == "coplanar_group"

    def test_too_few_views_for_general_K(self):
        scene = random_scene(100, 2, rng=1)
        with pytest.raises(ReconError, match="zero_skew") as e:
            stratified_reconstruction(scene.observations, scene.correspondences)
        assert e.value.reason == "too_few_views_for_intrinsics"

    def test_bad_observation_covariance(self, affine_scene):
        M, N = affine_scene.observations.shape[:2]
        with pytest.raises(ReconError) as e:
            _run(affine_scene, observation_covariance=np.full((M, N, 2), np.nan))
        assert e.value.reason == "bad_shape"
        cov = np.full((M, N, 2, 2), np.nan)
        cov[0, 0] = [[1.0, 2.0], [2.0, 1.0]]  # symmetric, not positive definite
        with pytest.raises(ReconError) as e:
            _run(affine_scene, observation_covariance=cov)
        assert e.value.reason == "bad_covariance"

    def test_uncertain_observations_weigh_less(self, affine_scene):
        # a few observations moved 30 px: given a matching covariance they barely move K
        obs = affine_scene.observations.copy()
        M, N = obs.shape[:2]
        cols = np.arange(0, N, 7)[:12]
        obs[1, cols] += 30.0
        cov = np.full((M, N, 2, 2), np.nan)
        cov[1, cols] = np.eye(2) * 30.0**2
        err_plain = np.abs(_run(affine_scene, obs, huber=None).K - affine_scene.K).max()
        err_weighted = np.abs(_run(affine_scene, obs, huber=None, observation_covariance=cov).K - affine_scene.K).max()
        assert err_weighted < 0.1 * err_plain

    def test_unknown_intrinsics_model(self, affine_scene):
        with pytest.raises(ReconError) as e:
            stratified_reconstruction(affine_scene.observations, affine_scene.correspondences, intrinsics="pinhole")
        assert e.value.reason == "bad_intrinsics_model"

    def test_index_out_of_range(self, affine_scene):
        corr = affine_scene.correspondences.copy()
        corr[0, 1] = 10_000
        with pytest.raises(ReconError) as e:
            stratified_reconstruction(affine_scene.observations, corr)
        assert e.value.reason == "bad_index"

    def test_planar_motion(self):
        """Refused as planar motion with noise and without, on several scenes: on exact data the
        two eigenvectors of the double eigenvalue are any two planes of its pencil, which rounding
        picks, and two of them can tie under the modulus constraint; the 2-D eigenspace is the
        reason they do, and the one given."""
        from tests.scenes import planar_motion_scene

        for seed, noise in [(2, 1.0)] + [(seed, 0.0) for seed in range(8)]:
            scene = planar_motion_scene(rng=seed)
            with pytest.raises(ReconError) as e:
                _run(scene, noisy(scene, noise) if noise else None)
            assert e.value.reason == "planar_motion", (seed, noise)

    def test_pure_translation(self):
        from tests.scenes import translated_scene

        with pytest.raises(ReconError) as e:
            _run(translated_scene(rng=2))
        assert e.value.reason == "plane_at_infinity_undetermined"

    def test_indefinite_conic_is_refused(self):
        """The metric stratum refuses an indefinite image of the absolute conic, with its reason."""
        from recon.metric import intrinsics_from_iac

        with pytest.raises(ReconError, match="positive definite") as e:
            intrinsics_from_iac(np.diag([1.0, 1.0, -1.0]))
        assert e.value.reason == "conic_not_positive_definite"


def test_simulate_summary_shape():
    summary = run_simulation([0.5], trials=3, seed=1, workers=1)
    (L,) = summary["levels"]
    assert L["trials"] == 3 and L["failures"] == 0
    assert set(L["intrinsics"]) == {"fu", "fv", "u0", "v0", "s"}
    assert len(L["parallel_deg"]["mean"]) == 6 and len(L["perpendicular_deg"]["std"]) == 6
    assert abs(L["intrinsics"]["fu"]["mean"] - 1000) < 10


def test_simulate_is_reproducible():
    a = run_simulation([1.0], trials=2, seed=7, workers=1)
    b = run_simulation([1.0], trials=2, seed=7, workers=1)
    assert a["levels"][0]["intrinsics"] == b["levels"][0]["intrinsics"]


def test_simulate_does_not_depend_on_the_number_of_workers():
    """Trial k at level l draws from the seed sequence (seed, l, k) with one BLAS thread
    wherever it runs: one process and two give the same numbers, to the last bit."""
    a = run_simulation([0.5, 1.5], trials=3, seed=4, workers=1)
    b = run_simulation([0.5, 1.5], trials=3, seed=4, workers=2)
    for La, Lb in zip(a["levels"], b["levels"]):
        for key in ("failures", "failure_reasons", "intrinsics", "parallel_deg", "perpendicular_deg"):
            assert La[key] == Lb[key], key


def test_cli_simulate_end_to_end(tmp_path, capsys):
    from recon.cli import main

    out = tmp_path / "sim.json"
    code = main(["simulate", "--noise", "0.5,1.0", "--trials", "4", "--seed", "3", "--json", str(out),
                 "--plots", str(tmp_path / "plots"), "--quiet", "--workers", "2"])
    assert code == 0
    data = json.loads(out.read_text())
    assert [L["noise"] for L in data["levels"]] == [0.5, 1.0]
    for L in data["levels"]:
        for key in ("noise", "trials", "failures", "seconds_per_trial", "intrinsics", "parallel_deg", "perpendicular_deg"):
            assert key in L
    assert (tmp_path / "plots" / "intrinsics_std.png").stat().st_size > 1000
    assert "Intrinsics" in capsys.readouterr().out


def test_cli_rejects_bad_noise(capsys):
    from recon.cli import main

    with pytest.raises(SystemExit) as e:
        main(["simulate", "--noise", "a,b"])
    assert e.value.code == 2


def test_infinite_homography_lies_in_the_span_of_face_homographies():
    scene = make_scene("affine", rng=5)
    faces = list(scene.faces_x) + [scene.correspondences[f, 1] for f in scene.faces_x]
    res = _run(scene, planes=faces)
    resid = res.diagnostics["affine"]["infinite_homography_in_plane_span"]
    assert len(resid) == 2 and max(resid) < 1e-6
    noisy_res = _run(scene, noisy(scene, 1.0), planes=faces)
    resid = noisy_res.diagnostics["affine"]["infinite_homography_in_plane_span"]
    assert max(resid) < 0.05
    # a homography the cameras do not support (another rotation) is well outside the span
    from recon.homography import infinite_homography_check
    from recon.simulate import random_rotation

    K = scene.K
    other = np.stack([K @ random_rotation(np.random.default_rng(k)) @ np.linalg.inv(K) for k in range(2)])
    assert min(infinite_homography_check(other, scene.observations, faces)) > 1e-2


class TestPureReflection:
    """A plane mirror: A is a pure reflection, eigenvalue 1 of Ĥᵀ has a 3-D eigenspace holding
    the plane at infinity. With 4+ views it is searched there with the modulus constraint."""

    #: K's entries at 0.5 px noise (6 views, 200 points), in units of their own reported σ
    #: (4-7 px on f, 3-4 px on the principal point here): a two-sided 6e-5 chance each
    NOISY_K_TOL_SIGMA = 4.0

    def test_three_views_are_refused(self):
        from recon.simulate import random_scene

        scene = random_scene(200, 3, rng=0, scenario="reflection")
        with pytest.raises(ReconError) as e:
            stratified_reconstruction(scene.observations, scene.correspondences, rng=0)
        assert e.value.reason == "plane_at_infinity_undetermined" and "4 or more views" in e.value.message

    @pytest.mark.parametrize("seed", [0, 1, 2, 3])
    def test_exact_data_give_exact_k(self, seed):
        from recon.simulate import random_scene

        scene = random_scene(200, 6, rng=seed, scenario="reflection")
        res = stratified_reconstruction(scene.observations, scene.correspondences, rng=0)
        assert res.diagnostics["affine"]["rule"] == "eigenspace_modulus_search"
        assert np.abs(res.K - scene.K).max() < EXACT_K_TOL * 1e3  # search tolerance, not round-off

    @pytest.mark.parametrize("seed", [0, 1, 2, 3])
    def test_noisy_data(self, seed):
        from recon.simulate import random_scene

        scene = random_scene(200, 6, rng=seed, scenario="reflection")
        res = stratified_reconstruction(noisy(scene, 0.5, seed), scene.correspondences, rng=0)
        std = res.diagnostics["metric"]["intrinsics_std"]
        err = (res.K - scene.K)[[0, 1, 0, 1, 0], [0, 1, 2, 2, 1]]
        sigma = np.array([std["fu"], std["fv"], std["u0"], std["v0"], std["skew"]])
        assert np.all(np.abs(err) < self.NOISY_K_TOL_SIGMA * sigma), (err, sigma)
        assert np.all(sigma[:4] < 0.01 * scene.K[0, 0])  # and the σ itself is not a free pass


@pytest.mark.parametrize("scenario, rigid", [("moving", True), ("mirror", True), ("similar", False)])
def test_a_known_to_be_a_similarity_is_adjusted_as_one(scenario, rigid):
    # 8 paper scenes with 1 px of noise: told that A is a similarity (rigid: of scale 1), the
    # metric adjustment returns one (Aᵀ A = s² I, s = 1 when rigid), and K is on average at
    # least as close to the truth as with a general affine A
    err = {False: [], True: []}
    for k in range(8):
        scene = make_scene(scenario, rng=20 + k)
        obs = noisy(scene, 1.0, seed=k)
        for known in (False, True):
            res = _run(scene, obs, similarity=known, rigid=rigid and known)
            err[known].append(np.abs(res.K - scene.K).max())
            if known:
                L = res.metric.affine[:3, :3]
                s2 = np.trace(L.T @ L) / 3
                np.testing.assert_allclose(L.T @ L, s2 * np.eye(3), atol=1e-9 * max(s2, 1.0))
                if rigid:
                    assert abs(s2 - 1.0) < 1e-9
    assert np.mean(err[True]) <= np.mean(err[False])


def test_a_simple_eigenvalue_is_never_taken_for_planar_motion():
    """A general affine A whose complex eigenvalues have nearly the modulus of its real positive
    one (0.93, 1.01 e^{±37° i} and the plane at infinity's 1): the chosen eigenvalue is simple,
    so its eigenspace is a line, whatever the singular values of the non-normal Ĥᵀ - λI. It used
    to be refused as planar_motion on exact data."""
    scene = random_scene(200, 3, rng=4, scenario="affine")
    moduli = np.sort(np.abs(np.linalg.eigvals(scene.affine[:3, :3])))
    assert moduli[-1] - moduli[0] < 0.1  # the case in point: moduli alike, A far from a similarity
    res = _run(scene)
    assert res.diagnostics["affine"]["rule"] == "unique_positive_real"
    np.testing.assert_allclose(res.K, scene.K, atol=EXACT_K_TOL * 1e3)


@pytest.mark.parametrize("seed", range(6))
def test_a_planar_motion_is_searched_from_five_views(seed):
    """A planar motion's double eigenvalue has a 2-D eigenspace, a pencil of planes: with three
    views that is refused (test_planar_motion), with five the modulus constraint of four view
    pairs picks the plane at infinity in it. Exact data give K to the exact-data tolerance;
    0.5 px noise gives K within 4 of its own σ per entry (a correct σ is exceeded so with
    probability 6e-5). (A general affine map with such an eigenspace is solved on 7 of 10 seeds
    of exact data and refused on the rest: the candidates compared before the search are
    arbitrary planes of the pencil, README "Robustness".)"""
    from tests.scenes import planar_motion_views

    scene = planar_motion_views(5, rng=seed)
    res = _run(scene)
    assert res.diagnostics["affine"]["rule"] == "eigenspace_modulus_search"
    np.testing.assert_allclose(res.K, scene.K, atol=EXACT_K_TOL * 1e3)
    _assert_within_sigmas(_run(scene, noisy(scene, 0.5)), scene.K, 4.0)


@pytest.mark.parametrize("seed", [1, 6, 9])
def test_a_similarity_close_to_rigid_is_not_a_planar_motion(seed):
    """Three views of a copy 1.12 times the size, turned about a random axis: the plane at
    infinity's eigenvalue and the similarity's are 0.11 apart, far more than noise splits a
    planar motion's double root (0.0045 per px), so the eigenvalue is simple. These seeds were
    refused as planar_motion when any eigenvalue within 0.25 counted as a double root. Exact
    data give K to the exact-data tolerance, 1 px noise K within 4 of its own σ per entry."""
    from tests.scenes import scaled_rotation_scene

    scene = scaled_rotation_scene(1.12, rng=seed)
    np.testing.assert_allclose(_run(scene).K, scene.K, atol=EXACT_K_TOL * 1e3)
    _assert_within_sigmas(_run(scene, noisy(scene, 1.0)), scene.K, 4.0)


def test_points_seen_in_one_view_are_dropped_not_refused():
    """A fifth of the points keep one observation (users' tracks and clicks have them): they and
    the pairs that use them are left out, counted, and K is as exact as from the rest."""
    scene = make_scene("affine", rng=5)
    obs = scene.observations.copy()
    rng = np.random.default_rng(1)
    N = obs.shape[1]
    lonely = rng.choice(N, N // 5, replace=False)
    obs[1:, lonely] = np.nan
    res = _run(scene, obs)
    d = res.diagnostics
    assert d["projective"]["single_view_points"] == len(lonely)
    uses = np.isin(scene.correspondences, lonely).any(axis=1)
    assert d["affine"]["num_pairs_unseen"] == uses.sum() and not res.affine.inliers[uses].any()
    np.testing.assert_allclose(res.K, scene.K, atol=1e-5)
    assert np.isnan(res.metric_observations(obs)[:, lonely]).all()  # not explained, not exported


def test_progress_hears_of_every_stratum_and_adjustment_step():
    """``progress`` is told of the four strata in order and of every accepted step of the metric
    adjustment, whose last RMS is the result's (the cost over the observations, no Huber)."""
    scene = make_scene("affine", rng=5)
    obs = scene.observations + np.random.default_rng(0).normal(0.0, 0.5, scene.observations.shape)
    messages = []
    res = stratified_reconstruction(obs, scene.correspondences, rng=0, progress=messages.append)
    strata = [m for m in messages if m.endswith("stratum")]
    assert strata == ["projective stratum", "quasi-affine stratum", "affine stratum", "metric stratum"]
    steps = [m for m in messages if m.startswith("metric adjustment: step")]
    assert len(steps) >= 1 and messages.index(steps[0]) > messages.index("metric stratum")
    assert steps[-1].endswith(f"RMS {res.diagnostics['metric']['rms_px']:.3g} px")
