"""Sub-pixel refinement by patch alignment (recon.photos.refine) on seeded synthetic textures."""

import cv2
import numpy as np
import pytest

from recon.photos.refine import align_patches, refine_observations


def _texture(rng, shape=(420, 640)):
    """A float32 grey texture with detail at a few pixels, like a print."""
    t = cv2.GaussianBlur(rng.normal(0, 1, shape).astype(np.float32), (0, 0), 1.6)
    return cv2.normalize(t, None, 0, 255, cv2.NORM_MINMAX)


def _warp(img, target_from_source, shape):
    """img seen through the affine map (2, 3) from its pixels to the output's."""
    return cv2.warpAffine(img, target_from_source.astype(np.float32), shape[::-1], flags=cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_REFLECT)


def _apply(W, x):
    return x @ W[:, :2].T + W[:, 2]


@pytest.fixture
def rng():
    return np.random.default_rng(7)


def test_align_patches_recovers_an_affine_offset(rng):
    img = _texture(rng)
    W = np.array([[1.12, 0.18, 6.3], [-0.07, 0.95, -4.1]])
    warped = _warp(img, W, img.shape)
    x = np.array([300.0, 200.0])
    start = _apply(W, x) + [0.9, -0.7]  # a keypoint about a pixel off
    got, rho = align_patches([img], x, [warped], start, np.eye(2), [10])  # started from no stretch at all
    assert rho[0] > 0.95
    assert np.linalg.norm(got[0] - _apply(W, x)) < 0.05
    # off the image: NaN (nothing compared), no exception
    got, rho = align_patches([img], np.array([3.0, 3.0]), [warped], start, np.eye(2), [10])
    assert np.isnan(got).all() and np.isnan(rho[0])


def test_tracks_are_made_consistent_and_strays_dropped(rng):
    img0 = _texture(rng)
    W = np.array([[1.08, 0.12, 9.4], [-0.1, 1.02, 3.7]])  # view 1 sees the texture stretched
    img1 = _warp(img0, W, img0.shape)
    x0 = np.stack(np.meshgrid(np.linspace(80, 540, 8), np.linspace(80, 330, 5)), -1).reshape(-1, 2)
    x1 = _apply(W, x0)
    N = len(x0)
    obs = np.stack([x0 + rng.normal(0, 0.3, x0.shape), x1 + rng.normal(0, 0.3, x0.shape)])
    obs[1, 0] += [25.0, -18.0]  # not the same point: a wrong match
    frames = np.empty((2, N, 2, 2))
    frames[0] = 2.0 * np.eye(2)
    frames[1] = 2.2 * np.eye(2)  # SIFT's frame: scale only, no shear
    ref = refine_observations([img0, img1], np.array([[0] * N, [1] * N]), obs, frames)
    # every surviving track now projects one texture point: x1 = W x0 to a few hundredths
    err = np.linalg.norm(ref.observations[1] - _apply(W, ref.observations[0]), axis=1)
    assert ref.rejected[1, 0] and np.isnan(err[0])
    moved = ref.refined.any(axis=0)
    assert moved.sum() >= N - 3  # the stray, and tracks whose patch leaves view 1 (kept as they were)
    assert np.all(np.isfinite(err[1:]))
    assert np.max(err[moved]) < 0.05, err[moved].max()
    before = np.linalg.norm(obs[1] - _apply(W, obs[0]), axis=1)[1:]
    assert np.median(before) > 0.25  # the test starts from keypoint-sized errors
    assert ref.diagnostics()["num_rejected"] == ref.rejected.sum()


def test_loosely_matching_observations_stay_at_their_keypoint_as_less_certain(rng):
    """Noise over half of view 1 (correlation about 0.8 there): those observations are of their
    tracks' points, and are kept where their keypoints are, marked uncertain, instead of being
    dropped with the tracks they end (what the 0.9 test alone does: the last assertion); the
    scene's inputs give the uncertain ones a covariance."""
    from recon.photos.scenarios import UNCERTAIN_VARIANCE, _with_uncertain

    img0 = _texture(rng)
    W = np.array([[1.08, 0.12, 9.4], [-0.1, 1.02, 3.7]])
    img1 = _warp(img0, W, img0.shape)
    noisy = np.zeros(img1.shape, bool)
    noisy[:, 320:] = True
    img1 = np.where(noisy, img1 + rng.normal(0, 0.75 * img0.std(), img1.shape), img1).astype(np.float32)
    x0 = np.stack(np.meshgrid(np.linspace(80, 540, 8), np.linspace(80, 330, 5)), -1).reshape(-1, 2)
    x1 = _apply(W, x0)
    N = len(x0)
    obs = np.stack([x0 + rng.normal(0, 0.3, x0.shape), x1 + rng.normal(0, 0.3, x0.shape)])
    obs[1, 0] += [25.0, -18.0]  # a wrong match (in the clean half)
    frames = np.empty((2, N, 2, 2))
    frames[0] = 2.0 * np.eye(2)
    frames[1] = 2.2 * np.eye(2)
    photo = np.array([[0] * N, [1] * N])
    ref = refine_observations([img0, img1], photo, obs, frames)
    in_noise = (x1[:, 0] > 340) & (x1[:, 0] < 600)
    in_noise[0] = False
    assert in_noise.sum() >= 10
    # the wrong match is never moved onto a point: dropped, or (correlating loosely somewhere
    # near) kept uncertain where its keypoint is, for the engine's outlier tests
    assert not ref.refined[1, 0] and (ref.rejected[1, 0] or ref.uncertain[1, 0])
    kept = ~ref.rejected[1, in_noise]
    assert kept.mean() >= 0.9, kept.mean()
    loose = ref.uncertain[1, in_noise]
    assert loose.sum() >= 0.5 * in_noise.sum(), loose.sum()  # the noise matters: not all aligned
    np.testing.assert_array_equal(ref.observations[1, in_noise][loose], obs[1, in_noise][loose])
    assert not ref.uncertain[0].any() and not (ref.uncertain & ref.refined).any()
    assert ref.diagnostics()["num_uncertain"] == ref.uncertain.sum()
    cov = _with_uncertain(None, ref.uncertain)
    np.testing.assert_array_equal(cov[ref.uncertain], np.broadcast_to(UNCERTAIN_VARIANCE * np.eye(2),
                                                                      (int(ref.uncertain.sum()), 2, 2)))
    assert np.isnan(cov[~ref.uncertain]).all()
    strict = refine_observations([img0, img1], photo, obs, frames, keep_correlation=0.9)
    assert strict.rejected[1, in_noise].sum() >= 0.5 * in_noise.sum()  # what the loose test keeps


def test_pairs_are_aligned_through_the_stretch_between_the_objects(rng):
    # one photo holds A (left half) and B, a stretched, sheared copy of A (right half); a second
    # photo is the first moved by a sub-pixel shift
    tex = _texture(rng, (400, 300))
    canvas = np.zeros((400, 700), np.float32)
    canvas[:, :300] = tex
    B_from_A = np.array([[1.25, 0.15, 330.0], [0.05, 0.9, 20.0]])
    b = _warp(tex, B_from_A, (400, 700))
    canvas[:, 340:] = b[:, 340:]
    shift = np.array([[1, 0, 2.3], [0, 1, -1.6]])
    img1 = _warp(canvas, shift, canvas.shape)
    xa = np.stack(np.meshgrid(np.linspace(40, 250, 6), np.linspace(60, 300, 5)), -1).reshape(-1, 2)
    xb = _apply(B_from_A, xa)
    P = len(xa)
    # columns: A points, then B points; B's keypoints are up to 1.5 px off their partner
    obs0 = np.vstack([xa, xb + rng.uniform(-1.5, 1.5, xb.shape)])
    obs = np.stack([obs0, _apply(shift, obs0)])
    frames = np.broadcast_to(2.0 * np.eye(2), (2, 2 * P, 2, 2)).copy()
    pairs = np.c_[np.arange(P), P + np.arange(P)]
    ref = refine_observations([canvas, img1], np.array([[0] * 2 * P, [1] * 2 * P]), obs, frames, pairs)
    assert ref.pairs_refined.sum() >= P - 3
    for m, W in ((0, B_from_A), (1, None)):
        A_pts = ref.observations[m, :P]
        want = _apply(B_from_A, A_pts) if W is not None else _apply(shift, _apply(B_from_A, ref.observations[0, :P]))
        err = np.linalg.norm(ref.observations[m, P:] - want, axis=1)[ref.pairs_refined]
        assert np.max(err) < 0.15, (m, err.max())  # the test's own warps interpolate
    before = np.linalg.norm(obs[0, P:] - xb, axis=1)
    assert np.median(before) > 0.6


def test_the_alignment_shows_in_the_run_and_switching_it_redoes_the_reconstruction(report, scene, tmp_path, capsys):
    """On the rendered block + box the run reports its alignment; a workspace made with it is
    not 'current' for a run without it (and is, once redone)."""
    import json
    import shutil

    from recon.photos.pipeline import stage_reconstruct
    from recon.photos.workspace import Workspace

    d = report[0]["diagnostics"]["refinement"]
    # 800×600: 24 % of the aligned count dropped (1600×1200: 6 %), the small patches see more slant
    assert d["num_refined"] > 500 and 0 < d["num_rejected"] < 0.35 * d["num_refined"]
    assert d["num_pairs_refined"] > 0.4 * d["num_pairs"]  # 51 of 82 (most A and B not seen in one view)
    assert d["median_shift_px"] < 1.0
    out = tmp_path / "out"
    shutil.copytree(report[1] / ".work", out / ".work")
    ws = Workspace(image_dir=str(scene / "images"), labels_path=str(scene / "labels.json"), out=str(out), refine=False)
    path = stage_reconstruct(ws)
    assert "current, skipped" not in capsys.readouterr().err
    z = np.load(path)
    assert not bool(z["refined"]) and "refinement" not in json.loads(str(z["diagnostics"]))
    stage_reconstruct(ws)
    assert "current, skipped" in capsys.readouterr().err


def _copy_pairs(rng):
    """A grid of 30 pairs between A (left) and B = B_from_A A (right) in one photo, B's points
    up to 1.5 px off: (B_from_A (2, 3), observations (1, 60, 2), frames (1, 60, 2, 2), pairs (30, 2))."""
    B_from_A = np.array([[1.25, 0.15, 330.0], [0.05, 0.9, 20.0]])
    xa = np.stack(np.meshgrid(np.linspace(40, 250, 6), np.linspace(60, 300, 5)), -1).reshape(-1, 2)
    xb = _apply(B_from_A, xa)
    P = len(xa)
    obs = np.vstack([xa, xb + rng.uniform(-1.5, 1.5, xb.shape)])[None]
    frames = np.broadcast_to(2.0 * np.eye(2), (1, 2 * P, 2, 2)).copy()
    return B_from_A, obs, frames, np.c_[np.arange(P), P + np.arange(P)]


def test_the_appearance_test_tells_a_copy_from_another_print(rng):
    """B a stretched copy of A's print: every pair compared looks alike. B another print with the
    same layout of pairs (a face of A paired with a different face of B): none does, although
    the pairs' positions fit one affine map as well."""
    from recon.photos.refine import verify_pairs

    tex, other = _texture(rng, (400, 300)), _texture(np.random.default_rng(99), (400, 300))
    B_from_A, obs, frames, pairs = _copy_pairs(rng)
    P = len(pairs)
    for print_b, alike in ((tex, True), (other, False)):
        canvas = np.zeros((400, 700), np.float32)
        canvas[:, :300] = tex
        canvas[:, 340:] = _warp(print_b, B_from_A, (400, 700))[:, 340:]
        first = verify_pairs([canvas], np.zeros((1, 2 * P), int), obs, frames, pairs)
        assert first.tried.sum() >= P - 4  # all but pairs whose patch leaves the image
        if alike:
            assert first.alike[first.tried].all()
        else:
            assert not first.alike.any()


def _inputs_with_appearance(appearance):
    """ScenarioInputs of P pairs (i, P + i) in one view with the given appearance codes (P,)."""
    from recon.photos.scenarios import ScenarioInputs

    P = len(appearance)
    return ScenarioInputs(["a.jpg"], {"a.jpg": 0}, np.zeros((1, 2 * P, 2)), np.c_[np.arange(P), P + np.arange(P)],
                          [], np.zeros((1, 2 * P), int), np.zeros(2 * P, bool), {},
                          appearance=np.array(appearance, np.int8))


def test_a_loosely_correlating_pair_is_not_called_unlike(rng, monkeypatch):
    """B a copy of A's print seen through heavy noise (correlation about 0.8, as a face seen far
    more obliquely in B than in A): its pairs are flagged loose, not unlike, and the scene's
    inputs keep them as not compared when the pairs are trusted (or count them unlike, as a
    mirror scene does); another print's pairs stay unlike (the test above)."""
    from recon.photos.refine import PAIR_INCONCLUSIVE_CORRELATION, verify_pairs

    tex = _texture(rng, (400, 300))
    B_from_A, obs, frames, pairs = _copy_pairs(rng)
    P = len(pairs)
    canvas = np.zeros((400, 700), np.float32)
    canvas[:, :300] = tex
    b = _warp(tex, B_from_A, (400, 700))
    grain = _texture(rng, b.shape)  # noise at the print's own scale: smoothing does not remove it
    canvas[:, 340:] = (b + (grain - grain.mean()) * (0.75 * tex.std() / grain.std()))[:, 340:]
    first = verify_pairs([canvas], np.zeros((1, 2 * P), int), obs, frames, pairs)
    assert 0.5 < PAIR_INCONCLUSIVE_CORRELATION < 0.9
    loose = first.loose
    assert loose.sum() >= P // 4, loose.sum()  # the noise matters
    assert np.all(first.tried[loose]) and not first.alike[loose].any()
    monkeypatch.setattr("recon.photos.refine.PAIR_INCONCLUSIVE_CORRELATION", 0.9)  # no loose class
    strict = verify_pairs([canvas], np.zeros((1, 2 * P), int), obs, frames, pairs)
    assert not strict.loose.any()  # the same alignments, the loose ones unlike
    np.testing.assert_array_equal(strict.alike, first.alike)
    np.testing.assert_array_equal(strict.tried, first.tried)
    # the scene's inputs: kept as not compared when the pairs are trusted, or counted unlike
    from recon.photos.scenarios import _appearance, verified_pairs

    a = _appearance(first.tried, first.alike, first.loose)
    assert np.all(a[loose] == 2)
    sc = _inputs_with_appearance(np.r_[a, np.ones(10, np.int8)])  # and 10 alike pairs: trusted
    kept = verified_pairs(sc, num_manual=0)
    dropped = verified_pairs(sc, num_manual=0, keep_loose=False)
    assert len(kept.pairs) == len(dropped.pairs) + loose.sum()
    assert kept.diagnostics["pair_appearance"]["num_compared"] == dropped.diagnostics["pair_appearance"][
        "num_compared"] - loose.sum()


def test_untrusted_pairs_are_dropped_and_without_manual_pairs_refused():
    from recon import ReconError
    from recon.photos.scenarios import verified_pairs

    inputs = _inputs_with_appearance
    good = verified_pairs(inputs([1] * 8 + [0] * 4 + [-1] * 3), num_manual=0)  # 8 of 12 compared agree
    assert len(good.pairs) == 11 and good.diagnostics["pair_appearance"]["trusted"]  # the 4 that differ go
    bad = inputs([1] * 2 + [0] * 20 + [-1] * 5)  # 2 of 22: nothing to trust
    with pytest.raises(ReconError) as e:
        verified_pairs(bad, num_manual=3)
    assert e.value.reason == "pairs_not_verified" and "2 of 22" in e.value.message
    manual = verified_pairs(bad, num_manual=5)  # the clicked pairs carry the scene alone
    assert len(manual.pairs) == 0 and not manual.diagnostics["pair_appearance"]["trusted"]


def test_a_widened_search_does_not_untrust_the_first_matching():
    """12 of the first matching's 15 pairs look alike; the affine-invariant search adds 34, none
    alike (12 of 49 in all, under the 25 % share): the first matching's verdict stands, its 12
    alike pairs are kept and the 34 dropped. The same 49 pairs without the widening's mark are
    not trusted."""
    from recon import ReconError
    from recon.photos.scenarios import ScenarioInputs, verified_pairs

    a = np.array([1] * 12 + [0] * 3 + [0] * 34, np.int8)
    P = len(a)

    def inputs(diagnostics):
        return ScenarioInputs(["a.jpg"], {"a.jpg": 0}, np.zeros((1, 2 * P, 2)), np.c_[np.arange(P), P + np.arange(P)],
                              [], np.zeros((1, 2 * P), int), np.zeros(2 * P, bool), diagnostics, appearance=a)

    wide = verified_pairs(inputs({"affine_invariant_pairs": 34}), num_manual=0)
    d = wide.diagnostics["pair_appearance"]
    assert d["trusted"] and d["alike_share"] < 0.25 and d["first_matching_alike_share"] == 0.8
    np.testing.assert_array_equal(wide.pairs[:, 0], np.arange(12))
    with pytest.raises(ReconError) as e:
        verified_pairs(inputs({}), num_manual=0)
    assert e.value.reason == "pairs_not_verified"


def _grazing_print(seed: int, mirrored: bool):
    """One grey photo (420, 900): a random print as A, and beside it as B the same print
    (reflected u -> 299 - u when ``mirrored``) seen at a grazing angle (foreshortened about 4×
    across, in perspective). Returns the image, the print-to-B homography H (3, 3), B's quad
    (4, 2), the tracks' observations (1, 2n, 2) (every other pixel of A, then where B shows
    the same print point), n, and the labels."""
    from recon.photos.labels import parse_labels

    rng = np.random.default_rng(seed)
    tex = cv2.cvtColor(cv2.GaussianBlur(rng.uniform(0, 255, (300, 300, 3)).astype(np.uint8), (0, 0), 2.0),
                       cv2.COLOR_BGR2GRAY)
    tex = cv2.equalizeHist(tex)
    img = np.full((420, 900), 128, np.uint8)
    img[60:360, 40:340] = tex
    corners = np.float32([[0, 0], [300, 0], [300, 300], [0, 300]])
    quad = np.float32([[600, 100], [690, 60], [690, 300], [600, 360]])
    H = cv2.getPerspectiveTransform(corners, quad)
    printed = np.ascontiguousarray(tex[:, ::-1]) if mirrored else tex
    warped = cv2.warpPerspective(printed, H, (900, 420), flags=cv2.INTER_AREA)
    mask = cv2.warpPerspective(np.full((300, 300), 255, np.uint8), H, (900, 420)) > 0
    img[mask] = warped[mask]
    xa = np.stack(np.meshgrid(np.arange(50.0, 330, 2), np.arange(70.0, 350, 2)), -1).reshape(-1, 2)
    ta = xa - [40, 60]
    if mirrored:
        ta = np.c_[299 - ta[:, 0], ta[:, 1]]
    xb = cv2.perspectiveTransform(ta.reshape(-1, 1, 2), H).reshape(-1, 2)
    labels = parse_labels({"version": 1, "scenario": "mirror" if mirrored else "similar", "images": [
        {"name": "v.jpg", "polygons": {"A": [[38, 58], [342, 58], [342, 362], [38, 362]], "B": quad.tolist()}}]})
    return img, H, quad, np.concatenate([xa, xb])[None], len(xa), labels


def _true_pairs(found, obs: np.ndarray, n: int) -> np.ndarray:
    """(P,) bool: pairs joining an A track to the B track where its print point shows (within
    3 px: the tracks are 2 px apart, so a keypoint may join a neighbour)."""
    i, j = found.pairs.T
    err = np.linalg.norm(obs[0, j] - obs[0, np.clip(i, 0, n - 1) + n], axis=1)
    return (i < n) & (j >= n) & (err < 3.0)


def test_affine_invariant_matching_pairs_a_face_seen_at_a_grazing_angle():
    """B is A's print seen at a grazing angle beside A in one photo: plain SIFT matches find
    none of its points, the simulated views of ASIFT find many, nearly all true. They are the
    fallback when the plain search's pairs are refused."""
    from recon.photos.descriptors import ratio_matches
    from recon.photos.pairs import affine_invariant_pairs

    img, H, quad, obs, n, labels = _grazing_print(3, mirrored=False)
    found = affine_invariant_pairs([cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)], ["v.jpg"], obs, labels)
    true = _true_pairs(found, obs, n)
    assert len(found.pairs) >= 30 and true.mean() > 0.9, (len(found.pairs), true.mean())
    sift = cv2.SIFT_create()  # the plain search's descriptors, in the same polygons
    ka, da = sift.detectAndCompute(img, cv2.fillPoly(np.zeros_like(img), [np.int32(labels.polygons["v.jpg"]["A"])], 255))
    kb, db = sift.detectAndCompute(img, cv2.fillPoly(np.zeros_like(img), [np.int32(quad)], 255))
    qa, qb = ratio_matches(da, db, 0.85)
    xa_m = np.array([ka[q].pt for q in qa]) - [40, 60]
    xb_m = np.array([kb[q].pt for q in qb])
    plain_true = np.linalg.norm(cv2.perspectiveTransform(xa_m.reshape(-1, 1, 2), H).reshape(-1, 2) - xb_m, axis=1) < 3
    assert plain_true.sum() < 5


def test_affine_invariant_matching_of_a_mirror_image_searches_b_flipped():
    """B is the mirror image of A's print at a grazing angle: the affine-invariant search of a
    mirror scene (B's texture flipped before ASIFT, the face homography orientation-reversing)
    pairs many of its points, nearly all true; the same search without the flip pairs none
    of them truly."""
    from recon.photos.pairs import affine_invariant_pairs

    img, _, _, obs, n, labels = _grazing_print(4, mirrored=True)
    image = [cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)]
    found = affine_invariant_pairs(image, ["v.jpg"], obs, labels, mirrored=True)
    true = _true_pairs(found, obs, n)
    assert len(found.pairs) >= 30 and true.mean() > 0.9, (len(found.pairs), true.mean())
    assert _true_pairs(affine_invariant_pairs(image, ["v.jpg"], obs, labels), obs, n).sum() < 5


def _print_with_a_turned_part(rng, right_rows):
    """A print whose left part (32 pairs) B shows through one affine map and whose right part
    (2 × len(right_rows) pairs, beside it) through another, turned 60° (two faces of an object,
    one oblique). Returns the canvas, observations (1, 2P, 2), frames (1, 2P, 2, 2), pairs
    (P, 2), faces (the columns of each part, on A and on B) and L, the left part's pairs."""
    tex = _texture(rng, (400, 300))
    M1 = np.array([[1.25, 0.15, 330.0], [0.05, 0.9, 20.0]])
    c, s = 0.9 * np.cos(np.radians(60)), 0.9 * np.sin(np.radians(60))
    M2 = np.array([[c, -s, 0.0], [s, c, 0.0]])
    M2[:, 2] = [1100.0, 200.0] - M2[:, :2] @ [225.0, 210.0]  # the right part's centre to (1100, 200)
    canvas = np.zeros((400, 1500), np.float32)
    canvas[:, :300] = tex
    canvas[:, 340:720] = _warp(tex, M1, (400, 1500))[:, 340:720]
    canvas[:, 800:] = _warp(tex, M2, (400, 1500))[:, 800:]
    left = np.stack(np.meshgrid(np.linspace(30, 140, 4), np.linspace(40, 360, 8)), -1).reshape(-1, 2)
    right = np.stack(np.meshgrid([175.0, 245.0], right_rows), -1).reshape(-1, 2)
    xa = np.vstack([left, right])
    xb = np.vstack([_apply(M1, left), _apply(M2, right)]) + rng.uniform(-1.5, 1.5, (len(xa), 2))
    P, L = len(xa), len(left)
    obs = np.vstack([xa, xb])[None]
    frames = np.broadcast_to(2.0 * np.eye(2), (1, 2 * P, 2, 2)).copy()
    pairs = np.c_[np.arange(P), P + np.arange(P)]
    faces = [np.arange(L), np.arange(L, P), P + np.arange(L), P + np.arange(L, P)]
    return canvas, obs, frames, pairs, faces, L


def test_a_pair_is_compared_through_the_map_of_its_own_faces(rng):
    """The print of :func:`_print_with_a_turned_part` with 8 pairs on its turned part. Most of
    the right part's nearest pairs are of the left part, and through their map its patches do
    not agree: at most 2 of its 8 pairs look alike. Told the faces, every right-part pair
    compared is taken through its own face's map and looks alike; the left part is alike
    either way."""
    from recon.photos.refine import verify_pairs

    canvas, obs, frames, pairs, faces, L = _print_with_a_turned_part(rng, [90.0, 170.0, 250.0, 330.0])
    photo = np.zeros((1, obs.shape[1]), int)
    plain = verify_pairs([canvas], photo, obs, frames, pairs)
    told = verify_pairs([canvas], photo, obs, frames, pairs, faces=faces)
    assert plain.alike[L:].sum() <= 2 and told.tried[L:].sum() >= 6
    assert told.alike[L:][told.tried[L:]].all()
    assert plain.alike[:L][plain.tried[:L]].all() and told.alike[:L][told.tried[:L]].all()


def test_three_mates_on_a_face_give_its_pairs_their_map(rng):
    """The same print with 4 pairs on its turned part: each has 3 mates on its faces, which fix
    an affine map (MIN_FACE_MATES). Before, with fewer than 7 mates a pair took its 12 nearest
    pairs of any face, here the left part's, and none of the 4 looked alike; now each does."""
    from recon.photos.refine import verify_pairs

    canvas, obs, frames, pairs, faces, L = _print_with_a_turned_part(rng, [130.0, 290.0])
    photo = np.zeros((1, obs.shape[1]), int)
    told = verify_pairs([canvas], photo, obs, frames, pairs, faces=faces)
    assert told.tried[L:].sum() == 4 and told.alike[L:].all()
