"""Properties of each stratum on seeded synthetic scenes (exact data unless stated)."""

import pickle

import numpy as np
import pytest

from recon import ReconError
from recon.affine import affine_from_quasi_affine
from recon.homography3d import homography3d_dlt
from recon.linalg import reprojection_rms, unit_rows
from recon.metric import iac_from_infinite_homographies, intrinsics_from_iac
from recon.plane_at_infinity import plane_induced_homographies
from recon.projective import fundamental_from_points, projective_reconstruction
from recon.quasi_affine import projective_depths, quasi_affine_from_projective
from recon.simulate import make_scene, parallel_angles, random_scene

from .conftest import EXACT_ANGLE_TOL, EXACT_RMS_TOL, noisy


def _chain(scene, rng=0):
    rng = np.random.default_rng(rng)
    obs = scene.observations
    proj = projective_reconstruction(obs, rng=rng, at_infinity=scene.at_infinity)
    qa = quasi_affine_from_projective(proj, obs, at_infinity=scene.at_infinity)
    aff, diag = affine_from_quasi_affine(qa, obs, scene.correspondences, at_infinity=scene.at_infinity, rng=rng)
    return proj, qa, aff, diag


class TestProjective:
    def test_fundamental_from_cameras_holds_for_their_projections(self, affine_scene):
        from recon.projective import fundamental_from_cameras

        cams = np.random.default_rng(2).normal(size=(2, 3, 4))
        X = np.c_[np.random.default_rng(3).normal(size=(40, 3)), np.ones(40)]
        x = np.einsum("mij,nj->mni", cams, X)
        F = fundamental_from_cameras(cams[0], cams[1])
        e = np.einsum("ni,ij,nj->n", x[1], F, x[0]) / (np.linalg.norm(x[0], axis=1) * np.linalg.norm(x[1], axis=1))
        assert np.abs(e).max() < 1e-12 and abs(np.linalg.norm(F) - 1) < 1e-12
        assert np.linalg.matrix_rank(F, tol=1e-9) == 2

    def test_triangulation_is_the_dlt_systems_least_singular_vector(self):
        """triangulate solves each point's DLT system through its Gram matrix: in pixels (cameras
        of norm ~1500, the worst conditioned frame it sees) it agrees with the SVD of the
        system, view by view, and recovers noise-free points; squaring the system costs
        eps (σ1/σ3)², 1e-14 measured here, so 1e-11 leaves a margin of 1000. A point seen
        nowhere is (0, 0, 0, 1)."""
        from recon.projective import triangulate

        scene = random_scene(300, 6, rng=4, missing=0.3)
        cams = scene.cameras()
        obs = noisy(scene, 0.5, seed=4)
        obs[:, -1] = np.nan
        seen = np.isfinite(obs[..., 0])
        X = triangulate(cams, obs)
        for n in np.flatnonzero(seen.sum(axis=0) >= 2):
            o, c = obs[seen[:, n], n], cams[seen[:, n]]
            ref = np.linalg.svd(np.concatenate([o[:, :1] * c[:, 2] - c[:, 0], o[:, 1:] * c[:, 2] - c[:, 1]]))[2][-1]
            assert np.abs(X[n] - np.sign(X[n] @ ref) * ref).max() < 1e-11
        two = np.isfinite(scene.observations[..., 0]).sum(axis=0) >= 2
        exact = triangulate(cams, scene.observations)[two]
        truth = unit_rows(scene.points[two])
        assert np.abs(exact - np.sign(np.sum(exact * truth, axis=1))[:, None] * truth).max() < 1e-11
        np.testing.assert_array_equal(X[-1], [0.0, 0.0, 0.0, 1.0])

    def test_listed_triangulation_and_pair_errors_agree_with_the_dense_arrays(self, monkeypatch):
        """For many views sparsely seen, points are triangulated, pairs scored and the RMS taken
        from each point's own views: the same points (up to sign), per-pair RMS and RMS as the
        dense (M, N) arrays, to rounding, for a right map and a wrong one, with pairs seen
        nowhere on one side; a point seen nowhere is (0, 0, 0, 1)."""
        import recon.homography3d as h3
        import recon.linalg as la
        from recon.projective import triangulate

        scene = random_scene(600, 40, rng=9, missing=0.85)
        cams = scene.cameras()
        obs = noisy(scene, 0.5, seed=9)
        obs[:, -1] = np.nan
        i, j = scene.correspondences[:, 0], scene.correspondences[:, 1]
        ox, oy = obs[:, i], obs[:, j]
        oy[:, :5] = np.nan  # these pairs' B sides are seen nowhere
        wrong = scene.affine.copy()
        wrong[:3, 3] += 0.05
        assert la.listed_is_faster(np.isfinite(obs[..., 0]))

        def computed():
            return (triangulate(cams, obs), la.reprojection_rms(cams, scene.points, obs),
                    [(h3.triangulate_pairs(H, cams, ox, oy), h3.pair_reprojection_errors(H, cams, ox, oy))
                     for H in (scene.affine, wrong)])

        listed = computed()
        monkeypatch.setattr(la, "LISTED_FROM_VIEWS", 10**9)  # the dense arrays
        dense = computed()

        def same_points(X, Y):
            return np.abs(X - np.sign(np.sum(X * Y, axis=1))[:, None] * Y).max() < 1e-9

        assert same_points(listed[0], dense[0])
        np.testing.assert_array_equal(listed[0][-1], [0.0, 0.0, 0.0, 1.0])
        assert abs(listed[1] - dense[1]) <= 1e-12 * dense[1] and 0.6 < dense[1] < 0.8  # 0.5 px a coordinate: 0.71
        for (X, err), (Xd, err_d) in zip(listed[2], dense[2]):
            assert same_points(X, Xd)
            np.testing.assert_allclose(err, err_d, rtol=1e-8, atol=1e-9)
        right, off = np.median(listed[2][0][1]), np.median(listed[2][1][1])
        assert right < 1.0 and off > 4 * right
        import warnings

        with warnings.catch_warnings():  # no columns: nothing to average, and no warning about it
            warnings.simplefilter("error")
            assert triangulate(cams, obs[:, :0]).shape == (0, 4) and not la.listed_is_faster(np.zeros((40, 0), bool))

    def test_weighted_triangulation_of_a_vanishing_point_uses_its_covariance(self):
        """A point at infinity seen with 150 px of noise along the line to the image centre and
        1 px across: weighing by the covariance finds its direction several times better than
        the linear triangulation, which takes both coordinates as equally good."""
        from recon.projective import triangulate, weighted_triangulation

        scene = make_scene("vanishing", rng=0)
        cams = scene.K @ np.concatenate([scene.rotations, scene.translations[:, :, None]], axis=2)
        v = np.flatnonzero(scene.at_infinity)[0]
        X = scene.points[v] / np.linalg.norm(scene.points[v])
        x = scene.observations[:, v]  # (M, 2)
        along = (x - scene.K[:2, 2]) / np.linalg.norm(x - scene.K[:2, 2], axis=1, keepdims=True)
        across = np.c_[-along[:, 1], along[:, 0]]
        cov = 150.0**2 * np.einsum("mi,mj->mij", along, along) + np.einsum("mi,mj->mij", across, across)
        rng = np.random.default_rng(7)
        err = {"linear": [], "weighted": []}
        for _ in range(40):
            noisy_x = x + 150.0 * rng.normal(size=(len(x), 1)) * along + rng.normal(size=(len(x), 1)) * across
            obs = noisy_x[:, None]
            lin = triangulate(cams, obs)
            wt = weighted_triangulation(cams, obs, cov[:, None], lin)
            for name, Y in (("linear", lin[0]), ("weighted", wt[0])):
                err[name].append(np.degrees(np.arccos(min(1.0, abs(Y @ X)))))
        assert np.median(err["weighted"]) < 0.3 * np.median(err["linear"])

    def test_fundamental_rank_two_and_epipolar(self, affine_scene):
        x1, x2 = affine_scene.observations[0], affine_scene.observations[1]
        F = fundamental_from_points(x1, x2)
        assert np.linalg.matrix_rank(F, tol=1e-9 * np.linalg.norm(F)) == 2
        h1 = np.c_[x1, np.ones(len(x1))]
        h2 = np.c_[x2, np.ones(len(x2))]
        F = F / np.linalg.norm(F)
        assert np.abs(np.sum(h2 * (h1 @ F.T), axis=1)).max() < 1e-6

    def test_exact_data_reprojects_exactly(self, affine_scene):
        proj = projective_reconstruction(affine_scene.observations, rng=np.random.default_rng(0))
        assert proj.rms < EXACT_RMS_TOL
        np.testing.assert_allclose(proj.cameras[0], np.eye(3, 4), atol=1e-12)

    def test_an_int_seed_is_the_stream_of_its_generator(self, affine_scene):
        """rng=0 draws what rng=np.random.default_rng(0) draws: the same cameras and points."""
        seeded = projective_reconstruction(affine_scene.observations, rng=0)
        stream = projective_reconstruction(affine_scene.observations, rng=np.random.default_rng(0))
        np.testing.assert_array_equal(seeded.cameras, stream.cameras)
        np.testing.assert_array_equal(seeded.points, stream.points)

    def test_missing_observations(self, multiview_scene):
        obs = multiview_scene.observations
        assert np.isnan(obs).any()
        proj = projective_reconstruction(obs, rng=np.random.default_rng(0))
        assert proj.rms < 1e-5

    def test_a_view_that_cannot_be_placed_is_named(self, affine_scene):
        """A view that sees only 5 of the points the others reconstruct is refused by index
        (``ReconError.views``), so that the photo pipeline can name its image."""
        obs = affine_scene.observations.copy()
        obs[2, 5:] = np.nan  # view 2 keeps 5 points
        with pytest.raises(ReconError, match="View 2 sees only 5 points") as e:
            projective_reconstruction(obs, rng=np.random.default_rng(0))
        assert e.value.reason == "too_few_points" and e.value.views == (2,)
        assert pickle.loads(pickle.dumps(e.value)).views == (2,)  # as from a child process

    def test_consistent_triangulation_leaves_out_the_view_that_disagrees(self):
        """Tracks (0.5 px noise) whose fourth view sees another point: that observation alone is
        set aside, and the point is the one its other three views give."""
        from recon.projective import consistent_triangulation, triangulate

        scene = random_scene(200, 4, rng=5)
        rng = np.random.default_rng(5)
        obs = scene.observations + rng.normal(0, 0.5, scene.observations.shape)
        bad = rng.choice(200, 40, replace=False)
        obs[3, bad] = obs[3, rng.permutation(bad)] + 30.0
        X, agree = consistent_triangulation(scene.cameras(), obs, 3.0)
        assert not agree[3, bad].any() and agree[:3, bad].all()
        assert agree[:, np.setdiff1d(np.arange(200), bad)].all()
        np.testing.assert_allclose(unit_rows(X[bad]) * np.sign(X[bad, 3:]),
                                   unit_rows(triangulate(scene.cameras()[:3], obs[:3, bad])) *
                                   np.sign(triangulate(scene.cameras()[:3], obs[:3, bad])[:, 3:]), atol=1e-9)

    def test_a_look_alike_copy_seen_in_two_views_spoils_no_other_observation(self):
        """35 % of A's tracks are seen as B's matching points in views 2 and 3 (look-alike prints
        matched across views: a coherent wrong group that a camera P T explains, as the
        robustness benchmark's seed 33 has). The observations the registration's fundamental
        matrix and resections set aside sit out the first round of the adjustment, which then
        judges them: every such track ends with one of its two halves an outlier, at most 1 % of
        the other tracks' observations are lost and the RMS is the noise's (0.5 px). Before,
        the adjustment started from points triangulated through them (RMS 40-57 px) and lost
        48-111 clean observations in each of these four scenes, one ending at 5.2 px RMS."""
        for seed in range(4):
            scene = random_scene(400, 4, rng=seed)
            rng = np.random.default_rng(seed)
            obs = scene.observations + rng.normal(0, 0.5, scene.observations.shape)
            bad = rng.choice(200, 70, replace=False)
            obs[2:, bad] = obs[2:, 200 + bad]
            proj = projective_reconstruction(obs, rng=np.random.default_rng(seed), huber=2.0, reject_outliers=True)
            out = proj.outliers
            assert (out[2:, bad].all(axis=0) | out[:2, bad].all(axis=0)).all(), seed
            assert out[:, np.setdiff1d(np.arange(400), bad)].sum() <= 0.01 * 4 * 330, seed
            assert proj.rms < 0.6, seed

    def test_far_vanishing_points_take_no_part_in_the_registration(self):
        """A facade walked past (5 views 0.3 rad apart, 1.45 m away, as the rendered facade
        sample): ~360 tracks with 0.5 px noise on two walls, the roof and the table, and four
        points at infinity (the three edge directions and one almost parallel to the image
        planes, 10^3-10^5 px out) observed 30 % of their distance from the centre off along
        their lines and 1 px across, with those covariances, as far vanishing points of
        detected lines are. The registration and the adjustment are those of the tracks alone:
        the same outliers, both RMS to 1e-9 px and the tracks' reprojections to 1e-6 px (the
        points at infinity are triangulated afterwards). Before, they entered the fundamental
        matrix's RANSAC, the resections and the noise estimate of the outlier test (here the
        registration's RMS moved by up to 0.002 px); on the rendered 5-view facade the linear
        resection of the third view through two vanishing points 10^4 px out (whose rows
        outweigh a keypoint's tens of times) left 0.3 % of its tracks within the threshold
        (6 % after its RANSAC) against 92 % without them, half of the observations were then
        dropped as outliers and the scene was refused (too_few_correspondences)."""
        from recon.linalg import project
        from recon.photos.render import look_at

        K = np.array([[1500.0, 0.0, 817.0], [0.0, 1500.0, 589.0], [0.0, 0.0, 1.0]])
        size = np.array([1600.0, 1200.0])
        target = np.array([0.0, 0.0, 0.12])
        poses = []
        for v in range(5):
            az, el = -np.pi / 2 + 0.75 + (v - 2) * 0.3, 0.55 + 0.08 * ((v % 2) * 2 - 1)
            C = target + 1.45 * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            poses.append(look_at(C, target, roll=0.05 * (v - 1)))
        lo, extent = np.array([-0.27, -0.20, 0.0]), np.array([0.55, 0.40, 0.32])
        for seed in range(4):
            rng = np.random.default_rng(seed)
            face = rng.integers(0, 4, 400)  # the two walls facing the cameras, the roof, the table
            X = lo + rng.uniform(0, 1, (400, 3)) * extent
            X[face == 0, 1], X[face == 1, 0], X[face == 2, 2] = lo[1], lo[0] + extent[0], lo[2] + extent[2]
            t = face == 3
            X[t] = np.c_[rng.uniform(-0.8, 0.8, t.sum()), rng.uniform(-0.9, -0.2, t.sum()), np.zeros(t.sum())]
            dirs = np.r_[np.eye(3), (poses[2][0].T @ [1.0, 0.0, 0.02])[None]]
            tracks, vp, cov = np.full((5, 400, 2), np.nan), np.zeros((5, 4, 2)), np.zeros((5, 4, 2, 2))
            for m, (R, tr) in enumerate(poses):
                x = project((K @ np.c_[R, tr])[None], np.c_[X, np.ones(400)])[0]
                ok = np.all((x > 0) & (x < size), axis=1)
                tracks[m, ok] = x[ok] + rng.normal(0, 0.5, (ok.sum(), 2))
                v = (K @ R @ dirs.T).T
                r = v[:, :2] / v[:, 2:] - K[:2, 2]
                along = r / np.linalg.norm(r, axis=1, keepdims=True)
                across = np.c_[-along[:, 1], along[:, 0]]
                s = 0.3 * np.linalg.norm(r, axis=1, keepdims=True)
                vp[m] = K[:2, 2] + r + s * rng.normal(size=(4, 1)) * along + rng.normal(size=(4, 1)) * across
                cov[m] = s[:, :, None] ** 2 * np.einsum("di,dj->dij", along, along) + np.einsum(
                    "di,dj->dij", across, across)
            tracks = tracks[:, np.isfinite(tracks[..., 0]).sum(axis=0) >= 2]
            N = tracks.shape[1]
            inf = np.r_[np.zeros(N, bool), np.ones(4, bool)]
            kw = dict(huber=2.0, reject_outliers=True, radial_center=(size - 1) / 2,
                      radial_scale=0.5 * float(np.hypot(*size)))
            alone = projective_reconstruction(tracks, rng=np.random.default_rng(seed), **kw)
            both = projective_reconstruction(
                np.concatenate([tracks, vp], axis=1), rng=np.random.default_rng(seed), at_infinity=inf,
                covariance=np.concatenate([np.full((5, N, 2, 2), np.nan), cov], axis=1), undistorted=inf, **kw)
            assert abs(both.rms_initial - alone.rms_initial) < 1e-9, seed
            assert abs(both.rms - alone.rms) < 1e-9 and alone.rms < 0.7, seed
            np.testing.assert_array_equal(both.outliers[:, :N], alone.outliers, err_msg=str(seed))
            shown = np.abs(project(both.cameras, both.points[:N]) - project(alone.cameras, alone.points)) / \
                both.normalized_from_pixel[0, 0]
            assert np.nanmax(shown) < 1e-6, seed

    def test_bundle_adjustment_reaches_noise_level(self, affine_scene):
        sigma = 1.0
        obs = noisy(affine_scene, sigma)
        proj = projective_reconstruction(obs, rng=np.random.default_rng(0))
        # 2-D RMS of the residual: sqrt(2) sigma less the fitted degrees of freedom
        assert proj.rms < proj.rms_initial + 1e-9
        assert 0.8 * sigma < proj.rms < 1.45 * sigma


class TestQuasiAffine:
    def test_upgrade_keeps_reprojection_and_makes_depths_positive(self, affine_scene):
        proj, qa, _, _ = _chain(affine_scene)
        obs = affine_scene.observations
        assert reprojection_rms(qa.pixel_cameras(), qa.points, obs) < EXACT_RMS_TOL
        assert np.all(qa.points[:, 3] > 0)
        assert np.all(projective_depths(qa.cameras, qa.points) > 0)
        assert np.all(np.linalg.det(qa.cameras[:, :, :3]) > 0)
        assert qa.margin > 0

    def test_inconsistent_depth_signs_are_refused(self, affine_scene):
        """View 1 sees half the points 'behind' it and half in front: no signs fix that."""
        from dataclasses import replace

        from recon import ReconError

        proj, _, _, _ = _chain(affine_scene)
        X = proj.points
        cams = proj.cameras.copy()
        d = projective_depths(cams, X)[1]
        split = np.median(X[:, 0] / X[:, 3])
        # a third row for view 1 whose depth sign follows the side of x = split
        cams[1, 2] = np.array([1.0, 0, 0, -split]) * np.abs(d).mean() / np.abs(X[:, 0] / X[:, 3] - split).mean()
        with pytest.raises(ReconError) as e:
            quasi_affine_from_projective(replace(proj, cameras=cams), affine_scene.observations)
        assert e.value.reason == "cheirality_infeasible"

    def test_points_left_in_one_view_are_untrusted_not_a_refusal(self, affine_scene):
        """Two outlier points (in front of one camera, behind another) are within the 5 %
        tolerated; a quarter of the others lose all but one observation (the projective stage
        dropped them): those leave the inequalities too, but are not sign violations, so the
        data are not refused.

        The outliers are made in the true metric scene, where "behind a camera" is geometry,
        and carried into the projective frame by the 4×4 map between the two. Their raw
        projective depth signs would say nothing: each camera and point of a projective
        reconstruction has an arbitrary sign (whatever the SVD returned)."""
        from dataclasses import replace

        proj, _, _, _ = _chain(affine_scene)
        obs = affine_scene.observations.copy()
        N = obs.shape[1]
        rng = np.random.default_rng(3)
        proj_from_world = homography3d_dlt(affine_scene.points, proj.points)
        X = proj.points.copy()
        wrong = [0, 1]
        for j in wrong:  # in front of some true cameras and behind others
            while True:
                Y = np.r_[rng.normal(0.0, 5.0, 3), 1.0]
                depth = (affine_scene.rotations @ Y[:3] + affine_scene.translations)[:, 2]
                if (depth > 0).any() and (depth < 0).any():
                    X[j] = proj_from_world @ Y
                    break
        lost = rng.choice(np.arange(2, N), N // 4, replace=False)
        obs[1:, lost] = np.nan
        qa = quasi_affine_from_projective(replace(proj, points=X), obs, max_outlier_fraction=0.05)
        assert set(lost.tolist()) | set(wrong) <= set(qa.outliers.tolist())
        rest = np.setdiff1d(np.arange(N), np.r_[lost, wrong])
        assert np.all(projective_depths(qa.cameras, qa.points)[:, rest] > 0)

    def test_outliers_do_not_depend_on_the_sign_of_cameras_and_points(self, affine_scene):
        """The quasi-affine stratum is the same whichever sign each projective camera and
        point has (the SVD's choice): flipping them leaves the same outliers and a
        reconstruction in front of every camera."""
        from dataclasses import replace

        proj, _, _, _ = _chain(affine_scene)
        obs = affine_scene.observations
        base = quasi_affine_from_projective(proj, obs)
        rng = np.random.default_rng(11)
        for _ in range(3):
            cam_sign = rng.choice([-1.0, 1.0], size=len(proj.cameras))
            point_sign = rng.choice([-1.0, 1.0], size=len(proj.points))
            flipped = replace(proj, cameras=proj.cameras * cam_sign[:, None, None],
                              points=proj.points * point_sign[:, None])
            qa = quasi_affine_from_projective(flipped, obs)
            assert qa.outliers.tolist() == base.outliers.tolist()
            assert np.all(projective_depths(qa.cameras, qa.points) > 0)


class TestAffine:
    def test_plane_at_infinity_maps_to_infinity(self, paper_scene):
        _, qa, aff, diag = _chain(paper_scene)
        # (a) the plane the eigen-analysis chose is where the true plane at infinity lies
        G = homography3d_dlt(paper_scene.points[~paper_scene.at_infinity], qa.points[~paper_scene.at_infinity])
        true_plane = np.linalg.inv(G).T @ np.array([0, 0, 0, 1.0])
        c = abs(true_plane @ aff.plane_at_infinity) / np.linalg.norm(true_plane)
        assert c > 1 - 1e-9, diag["rule"]
        # (b) after the upgrade that plane is (0, 0, 0, 1)
        plane_a = np.linalg.inv(aff.affine_from_quasi_affine).T @ aff.plane_at_infinity
        np.testing.assert_allclose(plane_a / plane_a[3], [0, 0, 0, 1], atol=1e-9)

    def test_reprojection_unchanged(self, affine_scene):
        _, _, aff, _ = _chain(affine_scene)
        assert reprojection_rms(aff.pixel_cameras(), aff.points, affine_scene.observations) < EXACT_RMS_TOL

    def test_parallel_lines_stay_parallel(self, affine_scene):
        _, _, aff, _ = _chain(affine_scene)
        P = aff.points[affine_scene.faces_x.reshape(-1)]
        faces = (P[:, :3] / P[:, 3:]).reshape(3, 5, 5, 3)
        assert parallel_angles(faces).max() < EXACT_ANGLE_TOL

    def test_eigenvalue_of_plane_is_positive_real(self, paper_scene):
        _, _, aff, diag = _chain(paper_scene)
        chosen = [c for c in diag["candidates"] if c["chosen"]]
        assert len(chosen) == 1 and chosen[0]["eigenvalue"] > 0

    def test_rules_by_scenario(self):
        rules = {}
        for sc in ("similar", "moving", "vanishing"):
            _, _, _, diag = _chain(make_scene(sc, rng=3))
            rules[sc] = diag["rule"]
        assert rules["moving"] == "defective_double_eigenvalue"
        assert rules["vanishing"] == "contains_points_at_infinity"
        assert rules["similar"] in ("similarity_distinct_modulus", "unique_positive_real")

    def test_wrong_pairs_rejected_by_ransac(self, affine_scene):
        scene = affine_scene
        corr = scene.correspondences.copy()
        rng = np.random.default_rng(1)
        bad = rng.choice(len(corr), 10, replace=False)
        corr[bad, 1] = corr[rng.permutation(bad), 1]
        moved = (corr[:, 1] != scene.correspondences[:, 1])
        _, qa, aff, diag = _chain_with(scene, corr)
        assert not aff.inliers[moved].any()
        assert aff.inliers[~moved].all()


def _chain_with(scene, corr):
    rng = np.random.default_rng(0)
    obs = scene.observations
    proj = projective_reconstruction(obs, rng=rng)
    qa = quasi_affine_from_projective(proj, obs)
    aff, diag = affine_from_quasi_affine(qa, obs, corr, rng=rng)
    return proj, qa, aff, diag


class TestMetric:
    def test_iac_from_true_infinite_homographies(self):
        scene = make_scene("affine", rng=1)
        K = scene.K
        H = np.einsum("ij,mjk,kl->mil", K, scene.rotations[1:], np.linalg.inv(K))
        omega, _ = iac_from_infinite_homographies(H * 3.7)  # any scale
        np.testing.assert_allclose(intrinsics_from_iac(omega), K, atol=1e-8)

    @pytest.mark.parametrize("model", ["zero_skew", "square_pixels"])
    def test_constrained_models_from_two_views(self, model):
        K = np.array([[900.0, 0, 500], [0, 900, 400], [0, 0, 1]])
        scene = make_scene("affine", rng=1)
        H = K @ scene.rotations[1] @ np.linalg.inv(K)
        omega, _ = iac_from_infinite_homographies(H[None], model)
        np.testing.assert_allclose(intrinsics_from_iac(omega), K, atol=1e-6)

    def test_plane_induced_homography_of_true_plane_is_KRK(self):
        scene = make_scene("affine", rng=1)
        Hs = plane_induced_homographies(scene.cameras(), np.array([0, 0, 0, 1.0]))
        for H, R in zip(Hs, scene.rotations[1:]):
            ref = scene.K @ R @ np.linalg.inv(scene.K)
            np.testing.assert_allclose(H / H[2, 2], ref / ref[2, 2], atol=1e-9)


def test_fix_signs_on_sparse_visibility():
    """Chains of two-view points (0-1, 1-2, ..., 5-6) with random true signs: exact recovery.

    The alternating majority vote this replaced stalled on such chains (ties between a signed
    and an unsigned camera).
    """
    from recon.quasi_affine import fix_signs

    rng = np.random.default_rng(0)
    M, per = 7, 30
    seen = np.zeros((M, per * (M - 1)), bool)
    for m in range(M - 1):
        seen[m : m + 2, m * per : (m + 1) * per] = True
    cam = rng.choice([-1.0, 1.0], M)
    cam[0] = 1.0
    pts = rng.choice([-1.0, 1.0], seen.shape[1])
    depths = cam[:, None] * pts[None, :] * rng.uniform(0.5, 2.0, seen.shape)
    c, p, violations = fix_signs(depths, seen)
    assert violations == 0
    np.testing.assert_array_equal(c, cam)
    np.testing.assert_array_equal(p, pts)


def test_a_dominant_face_does_not_hide_the_pairs_off_it():
    """25 pairs on one face of the object and 9 on another (0.5 px noise; the image test of
    coplanarity needs 6 off the plane, and the pairs near the shared edge lie within its 3 px of
    the face's image homography): four pairs of the face and one off it make a map exact
    on the face and arbitrary elsewhere, whose consensus is the face; such samples are skipped,
    and a consensus on one plane is completed from pairs off it. Every one of eight random
    streams finds the map of all 34 pairs (without the skip and the completion, two of the
    eight end as coplanar_group)."""
    from recon import stratified_reconstruction
    from recon.simulate import make_scene

    from .conftest import noisy

    scene = make_scene("similar", rng=2)
    corr = scene.correspondences
    on_face = np.isin(corr[:, 0], scene.faces_x[0])
    other = np.flatnonzero(np.isin(corr[:, 0], scene.faces_x[1]))[[0, 3, 6, 9, 12, 15, 18, 21, 24]]
    pairs = np.vstack([corr[on_face], corr[other]])
    obs = noisy(scene, 0.5, seed=3)
    for seed in range(8):
        res = stratified_reconstruction(obs, pairs, rng=seed, similarity=True)
        assert res.affine.inliers.sum() == len(pairs), seed
        assert np.abs(res.K - scene.K).max() < 0.02 * scene.K[0, 0]


def _thin_facade(rng, relief=0.01, n=40, outliers=35, noise=0.5):
    """A mirror-symmetric facade (relief ``relief`` of its width) in front of a deeper scene,
    seen by five cameras, in a random projective frame: n true pairs (X on the left half,
    Y = its mirror image) then ``outliers`` pairs to points off the facade. Returns the pairs'
    points X, Y (P, 4), cameras (5, 3, 4), their observations (5, P, 2) twice, and all the
    frame's points (N, 4)."""
    from recon.projective import triangulate

    K = np.array([[1500.0, 0, 960], [0, 1500, 640], [0, 0, 1]])
    left = np.c_[rng.uniform(-1.0, -0.1, n), rng.uniform(-0.7, 0.7, n), rng.normal(0, relief, n)]
    cams = []
    for _ in range(5):
        c = np.array([rng.uniform(-1.5, 1.5), rng.uniform(-0.3, 0.3), -4.0])
        z = -c / np.linalg.norm(c)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(K @ np.c_[R, -R @ c])
    cams = np.array(cams)
    pts = np.vstack([left, left * [-1, 1, 1], rng.uniform([-1, -0.7, -0.05], [1, 0.7, 0.05], (outliers, 3)),
                     rng.uniform([-1.5, -1, 0], [1.5, 1, 0.6], (200, 3))])  # the rest of the scene, behind
    x = np.einsum("mij,nj->mni", cams, np.c_[pts, np.ones(len(pts))])
    obs = x[..., :2] / x[..., 2:] + rng.normal(0, noise, x[..., :2].shape)
    cams_p = cams @ np.linalg.inv(np.eye(4) + 0.3 * rng.normal(size=(4, 4)))
    P = triangulate(cams_p, obs)
    i = np.r_[np.arange(n), rng.choice(n, outliers)]
    j = np.r_[np.arange(n, 2 * n), 2 * n + np.arange(outliers)]
    return P[i], P[j], cams_p, obs[:, i], obs[:, j], P


def test_a_thin_facade_keeps_its_relief():
    """A mirror facade whose relief is 1 % of its width, in a deeper scene (the Sceaux case):
    whitened by the whole scene's spread, four of the five pairs of nearly every sample lie
    within the coplanarity tolerance, and skipping such samples leaves only samples with an
    outlier (before the search also ran without skipping, 9 of 12 streams ended as
    no_acceptable_model and one kept 4 outliers and 1 true pair). Every one of eight streams keeps at least 38
    of the 40 true pairs and no outlier."""
    from recon.homography3d import homography3d_ransac

    for seed in range(8):
        X, Y, cams, ox, oy, frame = _thin_facade(np.random.default_rng(100 + seed))
        _, inl = homography3d_ransac(X, Y, cams, ox, oy, 3.0, np.random.default_rng(seed), frame_points=frame,
                                     similarity=True)
        assert inl[:40].sum() >= 38 and not inl[40:].any(), (seed, inl[:40].sum(), inl[40:].sum())


def _two_faces_seen_apart(rng, flat=False, n=40, noise=0.5):
    """Points on two faces of a box (z = 0 and x = 0, 0.4 m across), the first seen by views
    0 and 1 only, the second by views 2 and 3 only (a face of a box in some photos, its side in
    others), in a random projective frame. ``flat`` puts both sets on z = 0. Returns cameras
    (4, 3, 4), the points (2n, 4) and their observations (4, 2n, 2) px, NaN where unseen."""
    K = np.array([[1500.0, 0, 800], [0, 1500, 600], [0, 0, 1]])
    a = np.c_[rng.uniform(0, 0.4, n), rng.uniform(0, 0.4, n), np.zeros(n)]
    b = np.c_[np.zeros(n), rng.uniform(0, 0.4, n), rng.uniform(0, 0.4, n)]
    if flat:
        b = b[:, [2, 1, 0]]
    cams = []
    for k in range(4):
        angle = np.radians(-60 + 40 * k)
        c = np.array([1.5 * np.cos(angle), -0.4 + 0.1 * k, 1.5 * np.sin(angle) + 1.8])
        z = (np.array([0.2, 0.2, 0.2]) - c) / np.linalg.norm(np.array([0.2, 0.2, 0.2]) - c)
        x = np.cross([0, 1, 0], z)
        x /= np.linalg.norm(x)
        R = np.stack([x, np.cross(z, x), z])
        cams.append(K @ np.c_[R, -R @ c])
    cams = np.array(cams)
    pts = np.c_[np.vstack([a, b]), np.ones(2 * n)]
    x = np.einsum("mij,nj->mni", cams, pts)
    obs = x[..., :2] / x[..., 2:] + rng.normal(0, noise, x[..., :2].shape)
    obs[2:, :n] = np.nan
    obs[:2, n:] = np.nan
    T = np.eye(4) + 0.3 * rng.normal(size=(4, 4))
    return cams @ np.linalg.inv(T), pts @ T.T, obs


def test_relief_that_no_pair_of_views_shows_is_not_coplanar():
    """Two faces of a group, each seen by its own two views: every pair of views sees one face
    only, so the image test alone read the group as one plane (seed 32 of the robustness
    benchmark: 107 correct pairs on two faces refused as coplanar_group). Triangulated on the
    best plane, the other face's points miss their observations by tens of pixels: the group is
    not coplanar in space, in any projective frame. Points truly on one plane (0.5 px noise) are."""
    from recon.affine import _coplanar_in_images, _coplanar_in_space

    for seed in range(4):
        cams, X, obs = _two_faces_seen_apart(np.random.default_rng(seed))
        assert _coplanar_in_images(obs, 3.0), seed  # the case in point: no view pair sees both faces
        assert not _coplanar_in_space(cams, X, obs, 3.0), seed
        cams, X, obs = _two_faces_seen_apart(np.random.default_rng(seed), flat=True)
        assert _coplanar_in_space(cams, X, obs, 3.0), seed


def _look_alike_face_scene(rng):
    """The paper's similar scene (three faces of a cube, z = 3, x = -2, y = -2) with the pairs
    a print repeated on two faces gives: 24 right pairs on two faces (z = 3 and y = -2), and 30
    wrong ones: all 25 points of the face x = -2 paired with the look-alike points of B's face
    y = -2 (A S X, S swapping x and y), and 5 of the face z = 3 that a map agreeing with A S on
    the plane x = -2 explains (A S T X, T a shear fixing that plane: a map no other right pair
    fits). Five of the 25 lie where A S and A agree (x = y = -2) and are right after all.
    Returns the scene, its observations (0.5 px noise) with the wrong pairs' B points appended,
    the pairs (54, 2) and which are right (54,) bool (Y = A X)."""
    from dataclasses import replace

    from recon.linalg import project
    from recon.simulate import make_scene

    scene = make_scene("similar", rng=rng)
    n = scene.faces_x.size
    g = np.random.default_rng(rng)
    top, side, front = scene.faces_x
    right = np.r_[g.choice(top, 12, replace=False), g.choice(front, 12, replace=False)]
    wrong = np.r_[side, g.choice(np.setdiff1d(top, right), 5, replace=False)]
    S = np.eye(4)[[1, 0, 2, 3]]
    T = np.eye(4)
    T[1, 0], T[1, 3] = 0.5, 1.0  # y + 0.5 (x + 2): the identity on x = -2
    Yw = np.vstack([scene.points[side] @ (scene.affine @ S).T, scene.points[wrong[25:]] @ (scene.affine @ S @ T).T])
    pts = np.vstack([scene.points, Yw])
    obs = project(scene.cameras(), pts) + g.normal(0, 0.5, (3, len(pts), 2))
    pairs = np.r_[np.c_[right, n + right], np.c_[wrong, 2 * n + np.arange(len(wrong))]]
    true = np.linalg.norm(pts[pairs[:, 1]] - pts[pairs[:, 0]] @ scene.affine.T, axis=1) < 1e-9
    return replace(scene, points=pts), obs, pairs, true


def test_a_wrong_face_consensus_on_one_plane_is_set_aside():
    """A print repeated on two faces: the wrong pairs of one face with its look-alike (25, and 5
    off its plane that the same wrong map explains) outnumber the right pairs of two faces (24).
    The largest consensus is the wrong face, all but 5 of its points on one plane: it fixes no
    3-D map, and before it was set aside the run ended as coplanar_group. Each of eight random
    streams now keeps every right pair and no wrong one, and K within 2 % of its focal length.
    (One stream also needs the flattening maps refused, MIN_EIGENVALUE_RATIO: without, its
    consensus joins the right pairs of B's face y = -2 with the wrong ones onto it.)"""
    from recon import stratified_reconstruction

    for seed in range(8):
        scene, obs, pairs, true = _look_alike_face_scene(seed)
        res = stratified_reconstruction(obs, pairs, rng=seed, similarity=True)
        inl = res.affine.inliers
        assert inl[true].all() and not inl[~true].any(), (seed, inl[true].sum(), inl[~true].sum())
        assert np.abs(res.K - scene.K).max() < 0.02 * scene.K[0, 0], seed



def _a_face_map_and_pairs(seed, wrong=200, off=10):
    """The paper's similar scene in a random projective frame with the pairs of one face (all 25
    of z = 3), ``off`` right pairs off it (the face x = -2) and ``wrong`` pairs joining A's
    points to random points in B's box; and a map exact on the face and wrong elsewhere (the
    true one plus v πᵀ, π the face's plane), as a planar consensus gives. Returns (that map, the
    pairs' points X, Y (P, 4), cameras (3, 3, 4), their observations (3, P, 2) twice, which pairs
    are right (P,) bool)."""
    from recon.linalg import project
    from recon.simulate import make_scene

    scene = make_scene("similar", rng=seed)
    g = np.random.default_rng(seed)
    n = scene.faces_x.size
    top, side, _ = scene.faces_x
    right = np.r_[top, g.choice(side, off, replace=False)]
    B = scene.points[n:, :3] / scene.points[n:, 3:]
    fake = np.c_[g.uniform(B.min(axis=0), B.max(axis=0), (wrong, 3)), np.ones(wrong)]
    X = np.vstack([scene.points[right], scene.points[g.choice(scene.faces_x.ravel(), wrong)]])
    Y = np.vstack([scene.points[n + right], fake])
    cams = scene.cameras()
    ox = project(cams, X) + g.normal(0, 0.5, (len(cams), len(X), 2))
    oy = project(cams, Y) + g.normal(0, 0.5, (len(cams), len(Y), 2))
    T = np.eye(4) + 0.3 * g.normal(size=(4, 4))  # frame_from_metric
    plane = np.linalg.svd(scene.points[top])[2][-1]
    H = scene.affine + np.outer(g.normal(size=4), plane) * np.linalg.norm(scene.affine)
    Ti = np.linalg.inv(T)
    return T @ H @ Ti, X @ T.T, Y @ T.T, cams @ Ti, ox, oy, np.r_[np.ones(len(right), bool), np.zeros(wrong, bool)]


def test_a_face_is_completed_by_the_few_right_pairs_off_it():
    """A map exact on one face (25 pairs) and 10 right pairs off it among 200 wrong ones: the
    face's map with every two pairs off it solved at once (completed_off_plane) finds the 10,
    in each of eight random streams, and no wrong pair. Samples of three pairs on the face and
    two off it (the RANSAC's own completion, 1000 of them) draw two of the 10 once in about 460
    samples, and found them in 5 of these 8 streams."""
    from recon.homography3d import completed_off_plane, pair_reprojection_errors

    for seed in range(8):
        H, X, Y, cams, ox, oy, true = _a_face_map_and_pairs(seed)
        on = pair_reprojection_errors(H, cams, ox, oy) < 3.0
        assert on[:25].all() and on[25:35].sum() < 6 and not on[35:].any(), seed  # the face, a few near its edge
        _, got = completed_off_plane(H, on, X, Y, cams, ox, oy, 3.0, np.random.default_rng(seed), similarity=True)
        assert got[true].all() and not got[~true].any(), (seed, got[true].sum(), got[~true].sum())


def test_one_face_among_wrong_pairs_is_refused_as_one_face():
    """25 right pairs on one face and 30 wrong ones to random points of B's box: nothing fixes
    the 3-D map, and no stream may give a result. Past the planar consensus of the face, the
    exact map of a 5-pair sample gathers 5-9 pairs by chance, five of them off any one plane:
    taken as relief (the minimum was 5), it ended in refusals that blame the metric upgrade or
    the eigenvalues (0 of these 12 streams named the face); with MIN_SET_ASIDE_CONSENSUS (10)
    the face's refusal stands in 5 of the 12, and the others end where the RANSAC's own first
    consensus is such a chance map."""
    from dataclasses import replace

    from recon import ReconError, stratified_reconstruction
    from recon.linalg import project

    named = 0
    for seed in range(12):
        scene = make_scene("similar", rng=seed)
        n = scene.faces_x.size
        g = np.random.default_rng(seed)
        top = scene.faces_x[0]
        B = scene.points[n:, :3] / scene.points[n:, 3:]
        fake = np.c_[g.uniform(B.min(axis=0), B.max(axis=0), (30, 3)), np.ones(30)]
        pts = np.vstack([scene.points, fake])
        obs = project(scene.cameras(), pts) + g.normal(0, 0.5, (3, len(pts), 2))
        pairs = np.r_[np.c_[top, n + top], np.c_[g.choice(scene.faces_x.ravel(), 30), 2 * n + np.arange(30)]]
        with pytest.raises(ReconError) as refusal:
            stratified_reconstruction(obs, pairs, rng=seed, similarity=True)
        named += refusal.value.reason == "coplanar_group"
    assert named >= 4, named
