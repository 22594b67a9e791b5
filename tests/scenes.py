"""Degenerate scenes for the refusal tests."""

from dataclasses import replace

import numpy as np

from recon.linalg import homogeneous, project, rotation_from_axis_angle
from recon.simulate import make_scene, random_scene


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


def planar_motion_views(num_views: int, rng=0):
    """Y = R X + b with b orthogonal to R's axis (a planar motion: every plane orthogonal to the
    axis maps to itself, as the plane at infinity does, so the 3-D homography's double
    eigenvalue has a 2-D eigenspace), seen by ``num_views`` cameras on a ring (random_scene's)."""
    rng = np.random.default_rng(rng)
    for _ in range(1000):
        base = random_scene(150, num_views, rng, scenario="affine")
        X3, Y3 = base.points[:75, :3], base.points[75:, :3]
        w = rng.normal(size=3)
        w /= np.linalg.norm(w)
        R = rotation_from_axis_angle(w * rng.uniform(0.4, 1.0))
        b = Y3.mean(0) - R @ X3.mean(0)  # the copy about where random_scene put Y
        sc = _with_motion(base, R, b - w * (w @ b))
        depth = np.einsum("mj,nj->mn", sc.cameras()[:, 2], sc.points)
        if (depth > 0.5).all() and np.abs(sc.observations - sc.K[:2, 2]).max() < 2 * sc.K[0, 0]:
            return sc
    raise RuntimeError("no planar motion found")


def scaled_rotation_scene(scale: float, num_views: int = 3, rng=0):
    """Y = s R X + b: a similarity about a random axis with a generic translation, seen by
    ``num_views`` cameras on a ring (random_scene's). For s near 1 the plane at infinity's
    eigenvalue 1 and the similarity's s are close but distinct: a simple eigenvalue."""
    rng = np.random.default_rng(rng)
    base = random_scene(150, num_views, rng, scenario="affine")
    X3, Y3 = base.points[:75, :3], base.points[75:, :3]
    w = rng.normal(size=3)
    B = scale * rotation_from_axis_angle(w / np.linalg.norm(w) * rng.uniform(0.6, 1.2))
    return _with_motion(base, B, Y3.mean(0) - B @ X3.mean(0))
