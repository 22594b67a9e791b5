"""Symmetry-guided mirror pairs, predicted pairs from a first solution, and LO-RANSAC."""

import numpy as np
import pytest

from recon import ReconError, stratified_reconstruction
from recon.homography3d import homography3d_ransac, pair_reprojection_errors
from recon.photos.pairs import guided_pairs
from recon.photos.symmetry import (
    fit_symmetry_homology,
    harmonic_homologies,
    harmonic_homology,
    transfer,
)
from recon.simulate import random_scene

#: transfer error (px) that counts as exact for a homology fitted on exact pairs
EXACT_PX = 1e-6


def _facade(rng, n=60):
    """A facade z = 8 symmetric about x = 0 seen by an oblique camera: pixels of points (n, 2)
    on the left half, of their mirrors (n, 2), and of the axis line x = 0 (5, 2)."""
    K = np.array([[1200.0, 0, 640], [0, 1200.0, 480], [0, 0, 1]])
    a = np.radians(25.0)
    R = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    t = np.array([0.5, 0.2, 1.0])
    left = np.c_[rng.uniform(-4, -0.3, n), rng.uniform(-2, 2, n), np.full(n, 8.0)]
    right = left * np.array([-1.0, 1.0, 1.0])
    axis = np.c_[np.zeros(5), np.linspace(-2, 2, 5), np.full(5, 8.0)]

    def project(P):
        p = (P @ R.T + t) @ K.T
        return p[:, :2] / p[:, 2:]

    return project(left), project(right), project(axis)


def test_harmonic_homology_is_the_involution_of_the_pairs():
    xa, xb, axis = _facade(np.random.default_rng(0))
    H = harmonic_homology(xa[:2], xb[:2])
    assert np.max(np.linalg.norm(transfer(H, xa) - xb, axis=1)) < EXACT_PX
    assert np.max(np.linalg.norm(transfer(H, xb) - xa, axis=1)) < EXACT_PX  # H² ≃ I
    HH = H @ H
    assert np.allclose(HH / HH[2, 2], np.eye(3), atol=1e-9)
    assert np.max(np.linalg.norm(transfer(H, axis) - axis, axis=1)) < EXACT_PX  # the axis is fixed


def test_a_batch_of_homologies_fits_every_sample_and_flags_the_degenerate_ones():
    """harmonic_homologies on 200 random two-pair samples of the facade, with repeated pairs
    among them: each fitted one maps the whole facade (exact data), the repeats are flagged."""
    rng = np.random.default_rng(2)
    xa, xb, _ = _facade(rng)
    s = np.array([rng.choice(len(xa), 2, replace=False) for _ in range(200)])
    s[::7, 1] = s[::7, 0]  # one pair twice: the lines coincide
    H, ok = harmonic_homologies(xa[s], xb[s])
    assert np.array_equal(ok, s[:, 0] != s[:, 1])
    for Hk in H[ok]:
        assert np.max(np.linalg.norm(transfer(Hk, xa) - xb, axis=1)) < EXACT_PX
    assert np.all(np.isnan(H[~ok]))


def test_harmonic_homology_refuses_one_repeated_pair():
    xa, xb, _ = _facade(np.random.default_rng(1))
    with pytest.raises(ReconError) as e:
        harmonic_homology(xa[[0, 0]], xb[[0, 0]])
    assert e.value.reason == "degenerate_homology"


def test_symmetry_homology_found_among_two_thirds_wrong_seeds():
    rng = np.random.default_rng(2)
    xa, xb, _ = _facade(rng)
    # every A point matched to its mirror and to two other "windows"
    seeds_a = np.r_[xa, xa, xa]
    seeds_b = np.r_[xb, xb[rng.permutation(len(xb))], xb[rng.permutation(len(xb))]]
    noisy_b = seeds_b + rng.normal(0, 0.5, seeds_b.shape)
    pad = 50.0
    poly_a = np.array([xa.min(0) - pad, [xa[:, 0].max() + pad, xa[:, 1].min() - pad], xa.max(0) + pad,
                       [xa[:, 0].min() - pad, xa[:, 1].max() + pad]])
    poly_b = np.array([xb.min(0) - pad, [xb[:, 0].max() + pad, xb[:, 1].min() - pad], xb.max(0) + pad,
                       [xb[:, 0].min() - pad, xb[:, 1].max() + pad]])
    H, score = fit_symmetry_homology(seeds_a, noisy_b, poly_a, poly_b, threshold=3.0, rng=np.random.default_rng(0))
    err = np.linalg.norm(transfer(H, xa) - xb, axis=1)
    assert np.mean(err < 3.0) >= 0.95
    assert score >= 0.9 * len(xa)


def test_guided_pairs_recover_the_pairs_a_first_solution_did_not_use():
    """Ten true pairs solve the scene; the pairs predicted from that solution are the true
    ones (recall and precision at least 95 %), with 0.2 px noise."""
    scene = random_scene(240, 5, rng=7, scenario="similar")
    obs = scene.observations + np.random.default_rng(0).normal(0, 0.2, scene.observations.shape)
    corr = scene.correspondences
    rng = np.random.default_rng(3)
    few = corr[rng.choice(len(corr), 12, replace=False)]
    res = stratified_reconstruction(obs, few, intrinsics="general", rng=0)
    N = obs.shape[1]
    in_a = np.zeros(N, bool)
    in_b = np.zeros(N, bool)
    in_a[corr[:, 0]] = True
    in_b[corr[:, 1]] = True
    found = guided_pairs(res, obs, in_a, in_b, tol=2.0)
    truth = set(map(tuple, corr.tolist()))
    hits = sum(tuple(p) in truth for p in found.tolist())
    assert hits >= 0.95 * len(corr)
    assert hits >= 0.95 * len(found)


def test_homography_ransac_keeps_the_true_pairs_and_drops_the_wrong_third():
    """A third of the pairs re-paired at random, 0.5 px noise: the 3-D homography RANSAC (with
    its local optimisation) keeps at least 95 % of the true pairs and at most 5 % of the wrong."""
    scene = random_scene(300, 3, rng=11, scenario="similar")
    obs = scene.observations + np.random.default_rng(1).normal(0, 0.5, scene.observations.shape)
    res = stratified_reconstruction(obs, scene.correspondences, intrinsics="general", rng=0)
    qa = res.quasi_affine
    corr = scene.correspondences.copy()
    rng = np.random.default_rng(5)
    bad = rng.choice(len(corr), len(corr) // 3, replace=False)
    corr[bad, 1] = corr[rng.permutation(bad), 1]
    s = qa.normalized_from_pixel[0, 0]
    obs_n = obs * s + qa.normalized_from_pixel[:2, 2]
    i, j = corr[:, 0], corr[:, 1]
    args = (qa.points[i], qa.points[j], qa.cameras, obs_n[:, i], obs_n[:, j], 2.0 * s)
    H, inl = homography3d_ransac(*args, np.random.default_rng(0))
    good = np.ones(len(corr), bool)
    good[bad] = False
    good |= corr[:, 1] == scene.correspondences[:, 1]  # a permutation can fix some pairs
    assert np.mean(inl[good]) >= 0.95
    assert np.mean(inl[~good]) <= 0.05
    assert np.median(pair_reprojection_errors(H, qa.cameras, obs_n[:, i[good]], obs_n[:, j[good]]) / s) < 1.0


def test_similarity_prior_tells_a_similarity_from_a_general_affine_map_in_any_frame():
    """Ĥ = μ G⁻¹ A G shares A's eigenvalues: three equal moduli for a similarity, a reflection
    or a rigid motion, whatever the projective frame G."""
    from recon.homography3d import _similarity_like
    from recon.simulate import random_rotation

    rng = np.random.default_rng(8)
    for _ in range(20):
        G = rng.normal(size=(4, 4))
        mu = rng.uniform(0.1, 10) * rng.choice([-1, 1])
        for U in (0.7 * random_rotation(rng), random_rotation(rng) @ np.diag([1, 1, -1.0])):
            A = np.eye(4)
            A[:3, :3], A[:3, 3] = U, rng.normal(size=3)
            assert _similarity_like(mu * np.linalg.inv(G) @ A @ G, 1.5)
        A = np.eye(4)  # an affine map with eigenvalues 0.3, 2.5, 6 (and 1 for the plane at infinity)
        S = rng.normal(size=(3, 3))
        A[:3, :3], A[:3, 3] = S @ np.diag([0.3, 2.5, 6.0]) @ np.linalg.inv(S), rng.normal(size=3)
        assert not _similarity_like(mu * np.linalg.inv(G) @ A @ G, 1.5)


def _facade_descriptors(rng, n):
    """:func:`_facade`'s points and mirrors (n, 2) with descriptors (n, 128) float32: A's random
    unit-length x 512, B's those with noise of 20 (their un-mirrored texture)."""
    xa, xb, _ = _facade(rng, n)
    da = rng.normal(size=(len(xa), 128)).astype(np.float32)
    da *= 512 / np.linalg.norm(da, axis=1, keepdims=True)
    return xa, xb, da, da + rng.normal(0, 20, da.shape).astype(np.float32)


def _box(x, pad=80.0):
    """The polygon (4 corners) of the bounding box of pixels x (K, 2) widened by ``pad``."""
    lo, hi = x.min(0) - pad, x.max(0) + pad
    return np.array([lo, [hi[0], lo[1]], hi, [lo[0], hi[1]]]).tolist()


def test_symmetry_votes_pair_repeated_windows_the_ratio_test_rejects():
    """Half of A's keypoints look exactly like a second B keypoint 150 px from their mirror (a
    repeated window): the ratio test cannot pair those, the symmetry homology can. At least
    90 % of the true pairs get a vote, and no more than 5 % of the votes are wrong."""
    from types import SimpleNamespace

    from recon.photos.symmetry import symmetry_votes

    rng = np.random.default_rng(6)
    xa, xb, da, db = _facade_descriptors(rng, 80)
    n = len(xa)
    rep = np.arange(n // 2)  # these windows repeat 150 px to the right of their mirror
    xb_all = np.r_[xb + rng.normal(0, 0.3, xb.shape), xb[rep] + [150.0, 0.0]]
    db_all = np.r_[db, da[rep] + rng.normal(0, 20, (len(rep), 128)).astype(np.float32)]
    tb = np.r_[np.arange(n) + 1000, np.arange(len(rep)) + 5000]  # track ids: true mirrors 1000 + i

    labels = SimpleNamespace(polygons={"v.jpg": {"A": _box(xa), "B": _box(xb_all)}})
    regions = {(0, "A"): (xa, da, np.arange(n)), (0, "B"): (xb_all, db_all, tb)}
    votes, diag = symmetry_votes(regions, labels, ["v.jpg"], rng=0)
    right = sum(1 for (a, b) in votes if b == 1000 + a)
    assert right >= 0.9 * n
    assert len(votes) - right <= 0.05 * len(votes)
    assert diag["v.jpg"]["agreeing"] and diag["v.jpg"]["agreeing"][0] >= n // 2


def test_mirror_pairs_take_the_symmetry_votes_searched_in_a_child_as_searched_in_turn(monkeypatch):
    """mirror_pairs runs the symmetry search in a child process beside the face matches: the
    pairs and diagnostics are those of the search run in this process, and hold its votes."""
    from types import SimpleNamespace

    import recon.photos.pairs as pairs_module
    from recon.photos.parallel import Ahead

    rng = np.random.default_rng(6)
    xa, xb, da, db = _facade_descriptors(rng, 80)
    n = len(xa)

    labels = SimpleNamespace(polygons={"v.jpg": {"A": _box(xa), "B": _box(xb)}}, excluded=[])
    regions = {(0, "A"): (xa, da, np.arange(n)), (0, "B"): (xb, db, np.arange(n) + 1000)}
    monkeypatch.setattr(pairs_module, "mirrored_regions", lambda *a, **k: regions)
    tracks = SimpleNamespace(observations=np.full((1, 1000 + n, 2), np.nan))
    got, started = {}, []
    for fork in (True, False):
        def make(task, fork=None, _mine=fork):
            started.append(Ahead(task, fork=_mine if fork is None else fork))
            return started[-1]
        monkeypatch.setattr(pairs_module, "Ahead", make)
        got[fork] = pairs_module.mirror_pairs([None], ["v.jpg"], tracks, labels)
    assert [a.forked for a in started] == [True, False]
    (forked, diag_f), (in_turn, diag_t) = got[True], got[False]
    np.testing.assert_array_equal(forked.pairs, in_turn.pairs)
    assert diag_f == diag_t and diag_f["symmetry_votes"] >= 0.9 * n
    assert np.mean(forked.pairs[:, 1] == forked.pairs[:, 0] + 1000) >= 0.95
