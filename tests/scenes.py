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


def two_d_eigenspace_scene(kind: str, num_views: int, rng=0):
    """Y = B X + b whose 3-D homography has a double eigenvalue at the plane at infinity's with a
    2-D eigenspace, seen by ``num_views`` cameras on a ring (random_scene's): B has an
    eigenvalue 1 with left eigenvector w, and b ⊥ w, so that the planes wᵀx = c all map to
    themselves, as the plane at infinity does. ``"planar"``: B a rotation (w its axis: a planar
    motion); ``"affine"``: B a general linear map with eigenvalues 1, 0.5-0.7 and 1.3-1.6."""
    rng = np.random.default_rng(rng)
    for _ in range(1000):
        base = random_scene(150, num_views, rng, scenario="affine")
        X3, Y3 = base.points[:75, :3], base.points[75:, :3]
        if kind == "planar":
            w = rng.normal(size=3)
            w /= np.linalg.norm(w)
            B = rotation_from_axis_angle(w * rng.uniform(0.4, 1.0))
        else:
            Q = rng.normal(size=(3, 3)) + 2 * np.eye(3)
            B = Q @ np.diag([1.0, rng.uniform(0.5, 0.7), rng.uniform(1.3, 1.6)]) @ np.linalg.inv(Q)
            w = np.linalg.inv(Q)[0]  # wᵀ B = wᵀ
        b = Y3.mean(0) - B @ X3.mean(0)  # B's copy about where random_scene put Y
        b = b - w * (w @ b) / (w @ w)
        sc = _with_motion(base, B, b)
        depth = np.einsum("mj,nj->mn", sc.cameras()[:, 2], sc.points)
        if (depth > 0.5).all() and np.abs(sc.observations - sc.K[:2, 2]).max() < 2 * sc.K[0, 0]:
            return sc
    raise RuntimeError(f"no {kind} scene found")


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
