"""The ``mirror`` scenario end to end: a block and its image in a plane mirror (pure reflection)."""

import pytest

from recon.photos.render import make_mirror

from .conftest import render_scene, run_scene

#: 800×600, five views, general K: what recon must reach
FOCAL_REL_TOL = 0.02
PRINCIPAL_POINT_TOL_PX = 8.0
K1_REL_TOL = 0.25
CAMERA_CENTER_REL_TOL = 0.01


@pytest.fixture(scope="module")
def mirror_report(tmp_path_factory):
    return run_scene(render_scene(tmp_path_factory, "mirror_block", make_mirror, (800, 600), 5, 0), colmap=False)[0]


def test_mirror_against_ground_truth(mirror_report):
    rep = mirror_report
    assert rep["scenario"] == "mirror"
    # a pure reflection: the plane at infinity is searched in the 3-D eigenspace
    assert rep["diagnostics"]["affine"]["rule"] == "eigenspace_modulus_search"
    g = rep["ground_truth"]["recon"]
    assert g["focal_rel_error"] < FOCAL_REL_TOL
    assert g["principal_point_error_px"] < PRINCIPAL_POINT_TOL_PX
    assert g["k1_rel_error"] < K1_REL_TOL
    assert max(g["camera_center_rel_error"]) < CAMERA_CENTER_REL_TOL


def test_mirrored_descriptors_give_the_pairs(mirror_report):
    """Ordinary descriptors do not match a mirror image; the mirrored ones do, on its faces."""
    rep = mirror_report
    assert rep["num_correspondences_used"] >= 50
    assert rep["num_correspondences_used"] >= 0.8 * rep["num_correspondences"]


def test_a_mirrored_face_is_found_by_its_reflected_homography():
    """A face of A and the same face of its mirror image B are related, between two photos, by a
    homography that reverses orientation, and OpenCV's USAC rejects every sample whose
    orientation flips: the face is fitted on B's pixels reflected (x -> -x), which keeps the
    transfer errors. 60 matches of one face (0.5 px noise) among 40 wrong ones: at least 57 of
    the 60 vote for their pair of tracks, at most 2 wrong ones do."""
    import numpy as np

    from recon.photos.pairs import _vote_face_matches

    rng = np.random.default_rng(0)
    H = np.array([[-0.9, 0.1, 1400.0], [0.05, 1.0, 30.0], [1e-4, 0.0, 1.0]])  # det < 0: a mirror
    xa = rng.uniform(100, 900, (100, 2))
    y = np.c_[xa, np.ones(100)] @ H.T
    xb = y[:, :2] / y[:, 2:] + rng.normal(0, 0.5, (100, 2))
    xb[60:] = rng.uniform(100, 1500, (40, 2))  # wrong matches
    da = rng.normal(size=(100, 128)).astype(np.float32)
    db = da + 0.01 * rng.normal(size=(100, 128)).astype(np.float32)
    votes, groups = {}, []
    _vote_face_matches([(xa, da, np.arange(100), xb, db, 1000 + np.arange(100))], votes, groups, ratio=0.9,
                       threshold=4.0, min_matches=8, max_faces=2, mirrored=True)
    right = sum((k, 1000 + k) in votes for k in range(60))
    wrong = sum((k, 1000 + k) in votes for k in range(60, 100))
    assert right >= 57 and wrong <= 2, (right, wrong)


def _textured(rng, shape, sigma):
    """A grey texture (H, W) uint8: Gaussian noise blurred by ``sigma`` px, full contrast."""
    import cv2
    import numpy as np

    t = cv2.GaussianBlur(rng.normal(size=shape), (0, 0), sigma)
    return np.uint8(np.clip(128 + 127 * t / (3 * t.std()), 0, 255))


def test_mirrored_regions_see_each_polygon_alone_and_b_unmirrored():
    """What a polygon's SIFT holds does not depend on the photo outside it (a cluttered rest
    of the photo gives the same keypoints and descriptors), and B, searched in the photo
    flipped, describes its un-mirrored texture: with B the mirror of A about x = 600, A's and
    B's descriptors match, each A keypoint (x, y) with B's at (1200 - x, y)."""
    import types

    import cv2
    import numpy as np

    from recon.photos.descriptors import mutual_ratio_matches
    from recon.photos.pairs import mirrored_regions

    rng = np.random.default_rng(0)
    grey = _textured(rng, (900, 1201), 2.0)
    grey[:, 700:1101] = grey[:, 500:99:-1]  # column c of B is column 1200 - c of A
    polys = {"A": [[100, 200], [500, 200], [500, 700], [100, 700]],
             "B": [[700, 200], [1100, 200], [1100, 700], [700, 700]]}
    labels = types.SimpleNamespace(polygons={"v": polys})
    cluttered = _textured(rng, grey.shape, 0.8)  # finer and busier than the objects
    cluttered[150:751, 50:1151] = grey[150:751, 50:1151]  # the polygons' boxes and their margins

    def regions(img):
        bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        return mirrored_regions([bgr], ["v"], np.full((1, 0, 2), np.nan), labels)

    plain, busy = regions(grey), regions(cluttered)
    for key in ((0, "A"), (0, "B")):
        assert len(plain[key][0]) > 200
        assert np.array_equal(plain[key][0], busy[key][0]) and np.array_equal(plain[key][1], busy[key][1])
    (xa, da, _), (xb, db, _) = plain[(0, "A")], plain[(0, "B")]
    assert xa[:, 0].min() >= 99 and xa[:, 0].max() <= 501 and xb[:, 0].min() >= 699 and xb[:, 0].max() <= 1101
    qa, qb = mutual_ratio_matches(da, db, 0.8)
    err = np.linalg.norm(xb[qb] - np.c_[1200 - xa[qa, 0], xa[qa, 1]], axis=1)
    assert len(qa) >= 100 and np.mean(err < 1.0) >= 0.9, (len(qa), np.mean(err < 1.0))
