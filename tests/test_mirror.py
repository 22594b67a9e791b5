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
    _vote_face_matches(xa, da, np.arange(100), xb, db, 1000 + np.arange(100), votes, groups, ratio=0.9,
                       threshold=4.0, min_matches=8, max_faces=2, mirrored=True)
    right = sum((k, 1000 + k) in votes for k in range(60))
    wrong = sum((k, 1000 + k) in votes for k in range(60, 100))
    assert right >= 57 and wrong <= 2, (right, wrong)
