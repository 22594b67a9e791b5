"""Shared fixtures and the tolerances of the test suite, kept in one place."""

import numpy as np
import pytest

from recon.simulate import make_scene, random_scene

#: K recovered from exact data (pixels)
EXACT_K_TOL = 1e-6
#: reprojection RMS (pixels) that counts as "unchanged" / exact
EXACT_RMS_TOL = 1e-6
#: angle (degrees) that counts as exactly parallel / perpendicular on exact data
EXACT_ANGLE_TOL = 1e-5


@pytest.fixture(params=["affine", "similar", "mirror", "moving", "vanishing"])
def paper_scene(request):
    return make_scene(request.param, rng=3)


@pytest.fixture
def affine_scene():
    return make_scene("affine", rng=5)


@pytest.fixture
def multiview_scene():
    return random_scene(300, 6, rng=2, missing=0.2)


def noisy(scene, sigma, seed=0):
    rng = np.random.default_rng(seed)
    return scene.observations + rng.normal(0.0, sigma, scene.observations.shape)
