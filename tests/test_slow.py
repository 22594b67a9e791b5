"""Slower end-to-end checks (run by `make test-slow` and in CI)."""

import pytest

from recon.simulate import run_simulation

from .conftest import real_data


@pytest.mark.slow
@pytest.mark.parametrize("scenario", ["affine", "moving"])
def test_no_failures_and_no_skew_bias_at_1_5_px(scenario):
    summary = run_simulation([1.5], trials=100, seed=0, scenario=scenario)
    (L,) = summary["levels"]
    assert L["failures"] == 0, L["failure_reasons"]
    # no bias: each mean within 4 standard errors of the truth (std / sqrt(trials), the std of
    # the trials themselves, which equals that of the ML estimate: the bundle adjustment from
    # the ground truth gives the same spread, scripts/bench_simulation.py); at 1.5 px that is
    # about 1.3 px on the skew and 0.7-1.4 px on f and the principal point
    n = L["trials"] - L["failures"]
    for k, truth in (("fu", 1000), ("fv", 1000), ("u0", 512), ("v0", 384), ("s", 0.1)):
        mean, std = L["intrinsics"][k]["mean"], L["intrinsics"][k]["std"]
        assert abs(mean - truth) < 4.0 * std / n**0.5, (k, mean, std)


SCEAUX = __import__("os").path.join(real_data(), "sceaux_castle", "images")


@pytest.mark.slow
def test_sceaux_mirror_agrees_with_colmap_and_nominal_K(tmp_path):
    """The bundled Sceaux labels (a bilateral facade, ``mirror``) on the 11 real photos: every
    image used; with square pixels (a consumer camera) the focal length within 3 % of K.txt and
    of COLMAP's self-calibration; after a similarity alignment every camera within 1° of
    COLMAP's in rotation and within 2 % of the scene's extent in position (issue 3's targets).
    The symmetry homologies and the second, predicted round of pairs are what solve it.

    Rotations are compared with COLMAP's second reference, the principal point refined too:
    recon estimates the principal point, and COLMAP's default run holds it at the image
    centre, about 70 px from where both recon and COLMAP-refined put it (1.4° of rotation at
    f = 2970). Against the default run the bound is 2°; positions are within 2 % of both. With
    the principal point held at the centre too (``--principal-point centre``, COLMAP's default
    camera model) recon's cameras are within 1° of COLMAP's default run."""
    import os

    import numpy as np

    from recon.photos.labels import load_labels
    from recon.photos.photoset import list_images
    from recon.photos.pipeline import run

    if not os.path.isdir(SCEAUX):
        pytest.skip(f"{SCEAUX} is not on this machine")
    labels_path = os.path.join(os.path.dirname(__file__), "data", "sceaux_castle", "labels.json")
    names, _, size = list_images(SCEAUX, read=False)
    labels = load_labels(labels_path, {n: size for n in names})
    assert len(names) == 11 and set(labels.polygons) == set(names)
    K_nominal = np.loadtxt(os.path.join(SCEAUX, "K.txt"))
    rep = run(SCEAUX, labels_path, str(tmp_path / "out"), intrinsics="square_pixels")
    assert rep["num_images_used"] == 11
    f = np.array(rep["K"])[0, 0]
    f_colmap = np.array(rep["colmap"]["K"])[0, 0]
    assert abs(f / K_nominal[0, 0] - 1) < 0.03
    assert abs(f / f_colmap - 1) < 0.03
    cmp, cmp_pp = rep["comparison"], rep["comparison_pp_refined"]
    assert len(cmp["rotation_deg"]) == 11 and len(cmp_pp["rotation_deg"]) == 11
    assert max(cmp_pp["rotation_deg"]) < 1.0
    assert max(cmp["rotation_deg"]) < 2.0
    assert max(cmp["center_rel"]) < 0.02 and max(cmp_pp["center_rel"]) < 0.02
    # recon's principal point agrees with COLMAP's when COLMAP may move it too
    pp, pp_colmap = np.array(rep["K"])[:2, 2], np.array(rep["colmap_pp_refined"]["K"])[:2, 2]
    assert np.linalg.norm(pp - pp_colmap) < 0.01 * f
    assert rep["diagnostics"]["guided_pairs"]["used"]

    # COLMAP's default camera model (the principal point at the image centre): the same
    # features, matches and COLMAP runs; only recon's reconstruction is redone
    import shutil

    shutil.copytree(tmp_path / "out", tmp_path / "centre")
    held = run(SCEAUX, labels_path, str(tmp_path / "centre"), intrinsics="square_pixels", principal_point="centre")
    assert held["num_images_used"] == 11
    np.testing.assert_allclose(held["principal_point"], [(size[0] - 1) / 2, (size[1] - 1) / 2])
    assert abs(np.array(held["K"])[0, 0] / f_colmap - 1) < 0.01
    assert max(held["comparison"]["rotation_deg"]) < 1.0
    assert max(held["comparison"]["center_rel"]) < 0.02
