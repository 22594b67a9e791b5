"""Matches inside each object between views (recon.photos.object_matches): what a copy of the
object hides from a whole-image ratio test."""

import numpy as np

from recon.photos.colmap_db import Features
from recon.photos.descriptors import ratio_matches
from recon.photos.labels import Labels
from recon.photos.object_matches import with_object_matches
from recon.projective import sampson_distance

SIZE = (1600, 1200)
K = np.array([[1500.0, 0, 800], [0, 1500.0, 600], [0, 0, 1]])


def _project(R, t, X):
    x = (K @ (R @ X.T + t[:, None])).T
    return x[:, :2] / x[:, 2:]


def _rot(axis, deg):
    a = np.radians(deg)
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    S = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(a) * S + (1 - np.cos(a)) * S @ S


def _copies_scene(seed):
    """Two views of a textured table with box A and its copy B (1.4 times larger, turned 15°):
    B's features carry A's descriptors (one print), so a whole-image ratio test cannot tell
    them apart. The verified matches are the table's only, as COLMAP leaves them."""
    rng = np.random.default_rng(seed)
    table = np.c_[rng.uniform(-2, 2, (300, 2)), rng.uniform(0, 0.5, 300)]  # a table with props: not one plane
    A = rng.uniform(-0.25, 0.25, (80, 3)) + [-0.6, 0, 0.3]
    B = (A - A.mean(0)) @ (1.4 * _rot([0, 0, 1], 15)).T + [0.6, 0.1, 0.4]
    X = np.vstack([table, A, B])
    poses = [(_rot([1, 0, 0], -120), np.array([0.0, 0.5, 4.0])),
             (_rot([0, 1, 0], 15) @ _rot([1, 0, 0], -120), np.array([-0.5, 0.5, 4.2]))]
    d_table = rng.integers(0, 255, (300, 128))
    d_print = rng.integers(0, 255, (80, 128))
    keypoints, descriptors = [], []
    for R, t in poses:
        keypoints.append(_project(R, t, X) + rng.normal(0, 0.3, (len(X), 2)))
        noise = rng.integers(-3, 4, (460, 128))
        descriptors.append(np.clip(np.vstack([d_table, d_print, d_print]) + noise, 0, 255).astype(np.uint8))
    table_matches = np.c_[np.arange(300), np.arange(300)]
    features = Features(["v0.jpg", "v1.jpg"], keypoints, descriptors, {(0, 1): table_matches}, SIZE)
    polygons = {}
    for m, name in enumerate(features.names):
        polygons[name] = {}
        for g, cols in (("A", np.arange(300, 380)), ("B", np.arange(380, 460))):
            x = keypoints[m][cols]
            lo, hi = x.min(0) - 5, x.max(0) + 5
            polygons[name][g] = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    return features, Labels("similar", polygons)


def test_a_copy_hides_the_object_from_a_whole_image_ratio_test():
    """The premise: matching view 0 against all of view 1, A's features find their copy on B as
    near as themselves, and Lowe's test (0.8) keeps almost none of A's 80."""
    features, _ = _copies_scene(0)
    qa, qb = ratio_matches(features.descriptors[0][300:380].astype(np.float32),
                           features.descriptors[1].astype(np.float32), 0.8)
    assert len(qa) < 10


def test_object_matches_restore_each_object_and_never_join_them():
    """Inside each polygon alone the copy is no competitor: at least 90 % of A's and of B's 80
    points are matched to themselves in the other view (the descriptors' noise leaves a few
    ambiguous), none joins A to B or is a wrong point, and the table's verified matches stay
    first and unchanged."""
    for seed in range(3):
        features, labels = _copies_scene(seed)
        out = with_object_matches(features, labels)
        m = out.matches[(0, 1)]
        np.testing.assert_array_equal(m[:300], features.matches[(0, 1)])
        new = m[300:]
        assert np.all(new[:, 0] == new[:, 1]), "a keypoint matched to another point"
        in_a = (new[:, 0] >= 300) & (new[:, 0] < 380)
        in_b = new[:, 0] >= 380
        assert in_a.sum() >= 72 and in_b.sum() >= 72
        assert np.all(in_a | in_b)


def test_object_matches_keep_only_epipolar_ones():
    """A match inside the polygons that breaks the view pair's epipolar geometry is left out:
    B's descriptors shuffled in view 1 (each B point now looks like another B point) give
    matches between different points, which the 4 px epipolar test rejects but for the few
    that happen to lie near their epipolar line."""
    features, labels = _copies_scene(1)
    rng = np.random.default_rng(5)
    d1 = features.descriptors[1].copy()
    d1[380:460] = d1[380 + rng.permutation(80)]
    shuffled = Features(features.names, features.keypoints, [features.descriptors[0], d1], features.matches,
                        features.image_size)
    new = with_object_matches(shuffled, labels).matches[(0, 1)][300:]
    wrong = new[new[:, 0] >= 380]
    x0, x1 = features.keypoints[0][wrong[:, 0]], features.keypoints[1][wrong[:, 1]]
    F_true = _fundamental(features)
    assert np.all(sampson_distance(F_true, x0, x1) < 6.0)  # what passed lies near its epipolar line
    assert len(wrong) < 16  # of 80 shuffled


def _fundamental(features):
    """F of the two views from the table's matches (8-point, all of them: noise 0.3 px)."""
    import cv2

    m = features.matches[(0, 1)]
    F, _ = cv2.findFundamentalMat(features.keypoints[0][m[:, 0]], features.keypoints[1][m[:, 1]], cv2.FM_8POINT)
    return F


def _box_with_a_face_two_views_see(seed=0):
    """Two faces of a box (60 tracks each, 0.3 px), the first seen by views 0 and 1, the second
    by views 2 and 3 only (test_strata's scene: a box's right face that the first photo does
    not show), and labels with A's polygon the whole of every image."""
    from .test_strata import _two_faces_seen_apart

    _, _, obs = _two_faces_seen_apart(np.random.default_rng(seed), n=60, noise=0.3)
    names = [f"v{m}.jpg" for m in range(len(obs))]
    whole = [[-1e4, -1e4], [1e4, -1e4], [1e4, 1e4], [-1e4, 1e4]]
    return obs, names, Labels("similar", {n: {"A": whole} for n in names})


def test_a_face_the_first_view_does_not_show_is_found():
    """Faces were searched between view 0 and each other view: a face that view 0 does not
    show was never found (a benchmark mirror scene: the box's right face, 212 tracks in views
    3 and 4, and the pairs on it then had no face mates to start their alignment from). Each
    view is now paired with the view sharing most of its tracks too."""
    from recon.photos.pairs import object_faces

    for seed in range(3):
        obs, names, labels = _box_with_a_face_two_views_see(seed)
        faces = object_faces(obs, names, labels)
        for face in (np.arange(60), np.arange(60, 120)):
            assert max(np.isin(face, f).mean() for f in faces) > 0.9, seed


def test_the_sequential_faces_stay_when_the_joint_homographies_lose_them(monkeypatch):
    """When the joint rank-4 homographies keep under JOINT_FACES_MIN_SHARE of the tracks that the
    faces found one at a time hold (their fit pulled off by a group that is no plane of the
    scene), those faces are kept as found."""
    import recon.homography as hg
    from recon.photos import pairs as pr

    obs, names, labels = _box_with_a_face_two_views_see()
    objects = {"A": np.ones(obs.shape[1], bool)}
    both = obs.copy()
    both[:2, 60:120] = np.stack([obs[0, :60] + [300.0, 0.0], obs[1, :60] + [300.0, 0.0]])  # a second plane in 0, 1
    seen = np.isfinite(both[..., 0])
    found = pr._faces_of_pair(both, seen, objects, 0, 1, 2.0, 12, 4)
    assert sorted(map(len, found)) == [60, 60]
    monkeypatch.setattr(hg, "refine_two_view_homographies", lambda pairs: [np.diag([1.0, 1.0, 1.0])] * len(pairs))
    kept = pr._faces_of_pair(both, seen, objects, 0, 1, 2.0, 12, 4)
    assert sorted(map(len, kept)) == [60, 60]
