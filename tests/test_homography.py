"""WH02: Propositions 1–7 and the corollaries on seeded random scenes; joint estimation."""

import numpy as np
import pytest
from scipy import stats

from recon import ReconError
from recon import homography as hg
from recon import plane_family as pf
from recon.linalg import apply_homography
from recon.plane_search import Found, Judge
from recon.simulate import moved_patch_scene, planar_patch_scene, random_motion, random_planes, random_rotation

#: σ recovery from exact pure-translation homographies
SIGMA_TOL = 1e-9

K = np.array([[900.0, 0.5, 500.0], [0.0, 880.0, 380.0], [0.0, 0.0, 1.0]])


def _planes(rng, k):
    return random_planes(rng, k)


def _motion(rng, pure_translation=False):
    return random_motion(rng, pure_translation)


class TestStandardHomography:
    def test_maps_plane_points(self):
        rng = np.random.default_rng(0)
        n = _planes(rng, 1)[0]
        R, t = _motion(rng)
        H = hg.standard_homography(K, R, t, n)
        # points on the plane nᵀx = 1
        X = rng.normal(size=(20, 3)) + np.array([0, 0, 6.0])
        X = X / (X @ n)[:, None]
        x1 = (X @ K.T)[:, :2] / (X @ K.T)[:, 2:]
        Y = X @ R.T + t
        x2 = (Y @ K.T)[:, :2] / (Y @ K.T)[:, 2:]
        np.testing.assert_allclose(apply_homography(H, x1), x2, atol=1e-8)

    def test_sigma_from_pure_translation(self):
        rng = np.random.default_rng(1)
        for _ in range(20):
            n = _planes(rng, 1)[0]
            _, t = _motion(rng, pure_translation=True)
            H = hg.standard_homography(K, np.eye(3), t, n)
            sigma = rng.uniform(-5, 5)
            s = hg.scale_from_pure_translation(sigma * H)
            assert abs(s - sigma) < SIGMA_TOL * max(1, abs(sigma))
            np.testing.assert_allclose(sigma * H / s, H, atol=1e-9)

    def test_sigma_refuses_identity(self):
        with pytest.raises(ReconError) as e:
            hg.scale_from_pure_translation(2.0 * np.eye(3))
        assert e.value.reason == "degenerate_homography"


class TestPropositions:
    def test_prop1_pure_translation_two_views_many_planes(self):
        rng = np.random.default_rng(2)
        _, t = _motion(rng, pure_translation=True)
        Hs = [rng.uniform(0.2, 5) * hg.standard_homography(K, np.eye(3), t, n) for n in _planes(rng, 8)]
        assert hg.numerical_rank(hg.stack(Hs)) == 4  # any scales

    def test_prop2_pure_translation_one_plane_many_views(self):
        rng = np.random.default_rng(3)
        n = _planes(rng, 1)[0]
        Hs = [rng.uniform(0.2, 5) * hg.standard_homography(K, np.eye(3), rng.normal(size=3), n) for _ in range(8)]
        assert hg.numerical_rank(hg.stack(Hs)) == 4

    def test_props3_4_stacked_need_standard_scales(self):
        """9l × k (views stacked, a column per plane) and 9k × l: rank 4 for standard homographies."""
        rng = np.random.default_rng(4)
        planes = _planes(rng, 6)
        ts = [rng.normal(size=3) for _ in range(5)]
        H = np.array([[hg.standard_homography(K, np.eye(3), t, n) for n in planes] for t in ts])  # (l, k, 3, 3)
        l, k = H.shape[:2]
        views_stacked = H.transpose(0, 2, 3, 1).reshape(9 * l, k)
        planes_stacked = H.transpose(1, 2, 3, 0).reshape(9 * k, l)
        assert hg.numerical_rank(views_stacked) == 4
        assert hg.numerical_rank(planes_stacked) == 4
        scaled = H * rng.uniform(0.2, 5, (l, k, 1, 1))
        assert hg.numerical_rank(scaled.transpose(0, 2, 3, 1).reshape(9 * l, k)) > 4
        assert hg.numerical_rank(scaled.transpose(1, 2, 3, 0).reshape(9 * k, l)) > 4

    def test_prop5_general_motion_two_views(self):
        rng = np.random.default_rng(5)
        R, t = _motion(rng)
        Hs = [rng.uniform(0.2, 5) * hg.standard_homography(K, R, t, n) for n in _planes(rng, 8)]
        assert hg.numerical_rank(hg.stack(Hs)) == 4
        # the infinite homography K R K⁻¹ lies in their span
        basis = hg.rank4_subspace(Hs)
        assert hg.subspace_residual(K @ R @ np.linalg.inv(K), basis) < 1e-9
        assert hg.subspace_residual(K @ random_rotation(rng) @ np.linalg.inv(K), basis) > 1e-3

    def test_prop6_paper_nine_views_one_plane(self):
        K9 = np.diag([1000.0, 1000.0, 1.0])
        n = np.array([50.0, 50.0, 50.0])
        motions = [
            (hg.rotation_z(np.pi / 3), (10, 10, 10)), (hg.rotation_y(np.pi / 4), (10, 0, 0)),
            (hg.rotation_x(np.pi / 6), (0, 10, 0)), (hg.rotation_z(-np.pi / 3), (0, 0, 10)),
            (hg.rotation_y(np.pi / 2), (10, 10, 0)), (hg.rotation_x(-np.pi / 6), (10, 0, 10)),
            (hg.rotation_z(-np.pi / 6), (0, 10, 10)), (hg.rotation_y(np.pi / 6), (10, -10, 10)),
            (hg.rotation_x(-np.pi / 4), (-10, 10, 10)),
        ]
        Hs = [hg.standard_homography(K9, R, np.array(t, float), n) for R, t in motions]
        M = hg.stack(Hs)
        assert M.shape == (9, 9) and abs(np.linalg.det(M)) > 0
        # The rank of the stack is invariant under H -> K⁻¹ H K (an invertible map of the
        # 9-vectors); there the entries are of one order and the rank is read reliably.
        Kinv = np.linalg.inv(K9)
        assert hg.numerical_rank(hg.stack([Kinv @ H @ K9 for H in Hs])) == 9

    def test_prop7_general_motion_many_views_planes_up_to_nine(self):
        rng = np.random.default_rng(7)
        planes = _planes(rng, 3)
        Hs = []
        for _ in range(4):
            R, t = _motion(rng)
            Hs += [hg.standard_homography(K, R, t, n) for n in planes]
        assert hg.numerical_rank(hg.stack(Hs)) == 9

    def test_corollaries_relative_homographies_general_motion(self):
        rng = np.random.default_rng(8)
        planes = _planes(rng, 7)
        # Corollary 1: one view pair, many planes, relative to plane 0
        R, t = _motion(rng)
        Hs = [hg.standard_homography(K, R, t, n) for n in planes]
        rel = [hg.relative_homography(Hs[0], H) for H in Hs[1:]]
        assert hg.numerical_rank(hg.stack(rel)) <= 4
        # ... and each is a pure-translation homography: σ recovers I + e a form
        for G in rel:
            s = hg.scale_from_pure_translation(G)
            assert np.linalg.matrix_rank(G / s - np.eye(3), tol=1e-8) == 1
        # Corollary 2: one plane pair, many views
        rel_views = []
        for _ in range(7):
            R, t = _motion(rng)
            rel_views.append(hg.relative_homography(
                hg.standard_homography(K, R, t, planes[0]), hg.standard_homography(K, R, t, planes[1])))
        assert hg.numerical_rank(hg.stack(rel_views)) <= 4


def _patch_scene(rng, k=8, points=12, radius=30.0, noise=1.0):
    return planar_patch_scene(rng, K=K, k=k, points=points, radius=radius, noise=noise)


def _whole_image_error(H, H_true):
    return hg.image_transfer_error(H, H_true)


class TestJointEstimation:
    def test_exact_data_recovered(self):
        rng = np.random.default_rng(9)
        true, pairs = _patch_scene(rng, noise=0.0)
        for H, Ht in zip(hg.refine_two_view_homographies(pairs), true):
            assert _whole_image_error(H, Ht) < 1e-6
        assert hg.numerical_rank(hg.stack(hg.refine_two_view_homographies(pairs)), 1e-8) == 4

    def test_beats_independent_on_small_patches(self):
        rng = np.random.default_rng(10)
        ind, joint = [], []
        for _ in range(5):
            true, pairs = _patch_scene(rng, radius=25.0, noise=1.0)
            Hj = hg.refine_two_view_homographies(pairs)
            for (x1, x2), H, Ht in zip(pairs, Hj, true):
                ind.append(_whole_image_error(hg.homography_dlt(x1, x2), Ht))
                joint.append(_whole_image_error(H, Ht))
        assert np.median(joint) < 0.5 * np.median(ind)

    def test_planes_with_three_points(self):
        rng = np.random.default_rng(11)
        true, pairs = _patch_scene(rng, noise=0.0)
        pairs[3] = (pairs[3][0][:3], pairs[3][1][:3])
        Hj = hg.refine_two_view_homographies(pairs)
        assert _whole_image_error(Hj[3], true[3]) < 1e-6

    def test_bad_input(self):
        with pytest.raises(ReconError) as e:
            hg.refine_two_view_homographies([(np.zeros((5, 2)), np.zeros((5, 2)))])
        assert e.value.reason == "too_few_planes"
        with pytest.raises(ReconError) as e:
            hg.refine_two_view_homographies([(np.zeros((5, 2)), np.zeros((4, 2)))] * 2)
        assert e.value.reason == "bad_shape"


#: Seeded trials per rate of find_moving_planes. The targets are 95 % of static scenes with no
#: plane flagged and 90 % of scenes with the moved set found exactly; with 20 trials the tests
#: ask for 18 and 16: a detector at the targets passes them with probability 0.92 and 0.96
#: (binomial), one at 80 % and 70 % with 0.21 and 0.24.
TRIALS = 20
MIN_CLEAN = 18
MIN_EXACT = 16


def _moved_scene(rng, noise=1.0, moved=1):
    """6–9 planes, 5–12 matches each in a patch spanning 30–60 px, ``moved`` of them moved
    (turned 10–30°, shifted 5–20 % of their depth): the benchmark's scenes, fewer planes."""
    k = int(rng.integers(6, 10))
    return moved_patch_scene(rng, K=K, k=k, points=rng.integers(5, 13, k), radius=rng.uniform(15, 30), noise=noise,
                             moved=moved, turn_deg=(10, 30), shift=(0.05, 0.2))


@pytest.fixture(scope="module")
def static_results():
    rng = np.random.default_rng(12)
    return [hg.find_moving_planes(_moved_scene(rng, moved=0)[1], rng=t) for t in range(TRIALS)]


class TestMovingPlanes:
    def test_static_scenes_flag_nothing(self, static_results):
        clean = sum(not r.moved for r in static_results)
        assert clean >= MIN_CLEAN, f"{clean} of {TRIALS} static scenes with no plane flagged"

    def test_moved_planes_found_exactly(self):
        rng = np.random.default_rng(13)
        exact = 0
        for t in range(TRIALS):
            _, pairs, moved = _moved_scene(rng, moved=1 + t % 2)
            exact += hg.find_moving_planes(pairs, rng=t).moved == moved
        assert exact >= MIN_EXACT, f"{exact} of {TRIALS} scenes with the moved set found exactly"

    def test_p_values_uniform_on_static_scenes(self, static_results):
        """Calibration: on static scenes every plane's p-value is uniform on (0, 1)."""
        p = np.concatenate([r.p_value for r in static_results])
        ks = stats.kstest(p, "uniform")
        # 1 % critical value of Kolmogorov–Smirnov's statistic, about 1.63 / sqrt(n)
        assert ks.statistic < 1.63 / np.sqrt(len(p)), (ks, len(p))

    def test_sigma_estimated_from_the_consensus(self, static_results):
        """σ̂² has ν degrees of freedom: its relative error is about 1/sqrt(2ν); 4 of those."""
        for r in static_results:
            assert np.all(np.abs(r.sigma / 1.0 - 1) < 4 / np.sqrt(2 * r.sigma_dof)), (r.sigma, r.sigma_dof)

    def test_moved_plane_does_not_inflate_sigma(self):
        rng = np.random.default_rng(14)
        _, pairs, moved = _moved_scene(rng, moved=2)
        r = hg.find_moving_planes(pairs)
        assert r.moved == moved and not r.consensus[list(moved)].any()
        assert np.all(np.abs(r.sigma - 1.0) < 4 / np.sqrt(2 * r.sigma_dof))

    def test_given_sigma_and_degrees_of_freedom(self):
        rng = np.random.default_rng(15)
        _, pairs, _ = _moved_scene(rng, moved=1)
        pairs[0] = (pairs[0][0][:3], pairs[0][1][:3])  # a plane of 3 points: 2N - 3 = 3 degrees of freedom
        r = hg.find_moving_planes(pairs, sigma=1.0)
        assert r.dof[0] == 3 and np.all(r.dof[1:] == 5) and np.all(np.isinf(r.sigma_dof))
        np.testing.assert_allclose(r.p_value, stats.chi2.sf(r.statistic, r.dof))

    def test_static_planes_given(self):
        """Planes known to be static seed the consensus, which grows from them; two planes that
        no other joins cannot be tested (NaN), the others are."""
        rng = np.random.default_rng(17)
        _, pairs, moved = _moved_scene(rng, moved=1)
        known = np.zeros(len(pairs), bool)
        known[[p for p in range(len(pairs)) if p not in moved][:2]] = True
        r = hg.find_moving_planes(pairs, static=known)
        assert np.all(r.consensus[known]) and r.consensus.sum() > 2 and np.all(np.isfinite(r.p_value))
        _, pairs, moved = moved_patch_scene(rng, K=K, k=4, points=12, radius=25, noise=1.0, moved=2)
        known = np.isin(np.arange(4), moved, invert=True)
        r = hg.find_moving_planes(pairs, static=known)
        assert np.all(np.isnan(r.p_value[known])) and np.all(np.isfinite(r.p_value[~known]))

    def test_refusals(self):
        rng = np.random.default_rng(16)
        _, pairs, _ = _moved_scene(rng, moved=0)
        with pytest.raises(ReconError) as e:
            hg.find_moving_planes(pairs[:3])
        assert e.value.reason == "too_few_planes"
        for kw in ({"level": 0.0}, {"level": 1.5}, {"sigma": -1.0}, {"static": [True] + [False] * (len(pairs) - 1)}):
            with pytest.raises(ReconError) as e:
                hg.find_moving_planes(pairs, **kw)
            assert e.value.reason == "bad_argument"


def test_own_homography_rss_is_a_minimum_and_chi2():
    """A plane's own-homography residual, which ranks the splits of find_moving_planes: no
    more than the error of the true homography (it is a minimum), and σ² χ²(2N − 8) on
    average: 200 planes of 12 points at 1 px, so the mean of own / (2N − 8) σ² is 1 with a
    standard error of √(2/16)/√200 = 0.025; 4 of those allowed."""
    rng = np.random.default_rng(19)
    ratios = []
    for _ in range(25):
        true, pairs = planar_patch_scene(rng, K=K, radius=25, noise=1.0)
        for H, (x1, x2) in zip(true, pairs):
            own = pf.own_homography_rss(hg.homography_dlt(x1, x2), x1, x2)
            at_true = pf.sampson_residuals(np.broadcast_to(H, (len(x1), 3, 3)), np.c_[x1, np.ones(len(x1))], x2)
            assert own <= float(np.sum(at_true ** 2)) * (1 + 1e-9)
            ratios.append(own / (2 * len(x1) - 8))
    assert len(ratios) == 200 and abs(np.mean(ratios) - 1.0) < 4 * np.sqrt(2 / 16) / np.sqrt(200), np.mean(ratios)
    x = pairs[0][0][:4]
    assert pf.own_homography_rss(np.eye(3), x, x + 1.0) == 0.0  # a homography through 4 points fits them exactly


def test_exchange_repairs_a_consensus_that_took_a_moved_plane():
    """A consensus that took the moved plane in and left a static one out (what a forward
    search from a loose family can do) is repaired by the swaps of Judge.exchange: 8 planes of
    10 points at 1 px, one moved. The dropped static plane is back in every scene (the true
    split explains the scene far better); the moved plane is out unless it passes the test
    even against the true static planes, which at this size it does in about 1 scene of 10
    (2 of 20 here): ask for 16 of 20, which a rate of 0.9 meets with probability 0.96."""
    rng = np.random.default_rng(20)
    back = out = 0
    for _ in range(TRIALS):
        _, pairs, moved = moved_patch_scene(rng, K=K, k=8, points=10, radius=25, noise=1.0, moved=1,
                                            turn_deg=(10, 30), shift=(0.05, 0.2))
        T1, T2, s = pf.common_normalization(pairs)
        pn = [(apply_homography(T1, a), apply_homography(T2, b)) for a, b in pairs]
        own = np.array([pf.own_homography_rss(hg.homography_dlt(*p), *p) for p in pn])
        judge = Judge(pn, np.array([len(p[0]) for p in pn]), s, None, hg.MOVED_LEVEL)
        dropped = min(p for p in range(8) if p not in moved)
        wrong = np.arange(8) != dropped  # the moved plane in, a static one out
        sub = [pn[p] for p in np.flatnonzero(wrong)]
        fit = pf.fit_static_family(sub, *pf.static_family_from_points(sub))
        got = judge.exchange(Found(wrong, *np.zeros((4, 8)), fit), own, np.zeros(8, bool))
        back += bool(got.consensus[dropped])
        out += not got.consensus[list(moved)].any()
    assert back == TRIALS and out >= MIN_EXACT, (back, out)


def test_pure_translation_standard_homographies_recover_sigma():
    """Planes seen under a pure translation: σ and H/σ = K (I + t nᵀ) K⁻¹ from noisy points."""
    rng = np.random.default_rng(11)
    K = np.array([[900.0, 0.5, 320.0], [0.0, 880.0, 240.0], [0.0, 0.0, 1.0]])
    t = np.array([0.3, -0.1, 0.05])
    pairs, truth = [], []
    for _ in range(3):
        n = rng.normal(size=3)
        n = n / np.linalg.norm(n) * rng.uniform(0.2, 0.5)
        n[2] = -abs(n[2]) - 0.2  # plane n.x = 1 in front of the camera
        H = hg.standard_homography(K, np.eye(3), t, n)
        x1 = rng.uniform([0, 0], [640, 480], (60, 2))
        x2h = np.c_[x1, np.ones(60)] @ H.T
        x2 = x2h[:, :2] / x2h[:, 2:] + rng.normal(0, 0.2, (60, 2))
        pairs.append((x1, x2))
        truth.append(H)
    for got, H in zip(hg.pure_translation_homographies(pairs), truth):
        S = np.array(got["standard_homography"])
        assert np.linalg.norm(S - H) < 5e-3 * np.linalg.norm(H)  # DLT scale is arbitrary; 0.2 px noise
        assert got["rank1_residual"] < 1e-2


def test_the_family_fit_s_jacobian_is_the_derivative_of_its_residuals():
    """The rank-4 family's fit uses the analytic Jacobian of its symmetric transfer residuals:
    it must match central differences in every parameter (H0, e and each plane's a_p)."""
    from scipy.optimize._numdiff import approx_derivative

    rng = np.random.default_rng(3)
    k = 4
    plane = np.repeat(np.arange(k), [5, 7, 6, 4])
    H0 = np.eye(3) + 0.1 * rng.normal(size=(3, 3))
    e, a = 0.3 * rng.normal(size=3), 0.3 * rng.normal(size=(k, 3))
    x1, x2 = rng.normal(size=(len(plane), 2)), rng.normal(size=(len(plane), 2))
    family = hg._FamilyResiduals(plane, k, x1, x2)
    x = hg._pack(H0, e, a)
    J = family.jacobian(x)
    numeric = approx_derivative(family.residuals, x, method="3-point")  # each call a new x: none cached
    assert J.shape == numeric.shape == (4 * len(plane), 12 + 3 * k)
    np.testing.assert_allclose(J, numeric, rtol=0, atol=1e-7 * np.abs(numeric).max())
