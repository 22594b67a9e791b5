"""Degenerate scenes for the refusal tests."""

from dataclasses import replace

import numpy as np

from recon.linalg import homogeneous, project, rotation_from_axis_angle
from recon.simulate import make_scene


def _with_motion(base, R, b):
    n = 75
    X3 = base.points[:n, :3]
    Y3 = X3 @ R.T + b
    pts = homogeneous(np.vstack([X3, Y3]))
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = R, b
    return replace(base, points=pts, observations=project(base.cameras(), pts), affine=A)


def planar_motion_scene(rng=0):
    """Rigid motion whose translation is orthogonal to the rotation axis."""
    rng = np.random.default_rng(rng)
    base = make_scene("moving", rng)
    X3 = base.points[:75, :3]
    for _ in range(1000):
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        R = rotation_from_axis_angle(ax * rng.uniform(0.3, 1.0))
        c = rng.uniform([-3, -3, 6], [3, 3, 16])
        m = R @ X3.mean(0)
        c = c - ax * (ax @ (c - m))
        sc = _with_motion(base, R, c - m)
        depth = np.einsum("mj,nj->mn", sc.cameras()[:, 2], sc.points)
        if (depth > 0.5).all():
            return sc
    raise RuntimeError("no planar motion found")


def translated_scene(rng=0):
    """Y = X + t: a pure translation."""
    rng = np.random.default_rng(rng)
    base = make_scene("moving", rng)
    return _with_motion(base, np.eye(3), np.array([0.5, 0.3, 4.0]))
