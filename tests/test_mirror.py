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
