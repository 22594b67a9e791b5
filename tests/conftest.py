"""Shared fixtures and the tolerances of the test suite, kept in one place."""

import json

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


def real_data() -> str:
    """The real photo sets: $RECON_REAL_DATA, else ../shared/data/real beside the repo."""
    import os

    here = os.path.dirname(os.path.abspath(__file__))
    for d in (os.environ.get("RECON_REAL_DATA"), os.path.join(here, "..", "..", "shared", "data", "real"),
              "/work/shared/data/real"):
        if d and os.path.isdir(d):
            return d
    return os.path.join(here, "..", "..", "shared", "data", "real")


def render_scene(tmp_path_factory, name: str, make, *args):
    """A scene rendered by ``make(folder, *args)`` (a :mod:`recon.photos.render` maker) into a
    fresh temporary folder ``name``."""
    d = tmp_path_factory.mktemp(name) / name
    make(str(d), *args)
    return d


def run_scene(d, **kwargs):
    """`recon run` on a rendered scene folder ``d`` (images/, labels.json) into ``d/out``:
    (report.json as a dict, the output folder)."""
    from recon.photos.pipeline import run

    out = d / "out"
    run(str(d / "images"), str(d / "labels.json"), str(out), **kwargs)
    return json.loads((out / "report.json").read_text()), out


@pytest.fixture(scope="session")
def scene(tmp_path_factory):
    """The block-and-box scene rendered at 800×600 (half the sample's resolution), 5 views."""
    from recon.photos.render import make_block_box

    return render_scene(tmp_path_factory, "block_box", make_block_box, (800, 600), 5, 0)


@pytest.fixture(scope="session")
def report(scene):
    """`recon run` on :func:`scene` (with COLMAP's reference): report.json and the output folder."""
    return run_scene(scene)
