"""Scene directions across views from found segments (:mod:`recon.photos.directions`), on an exact
scene: a facade photographed by a camera walking along it, the worst case for pairwise epipolar
tests (every horizontal direction's vanishing point lies on the horizon, near the epipolar lines)."""

import numpy as np
import pytest

from recon import ReconError
from recon.photos.directions import (Direction, _refuse_missing, choose_three, consistent_subset, grow,
                                     off_side_fraction, triangulate_direction)
from recon.photos.lines import candidate, residuals
from recon.photos.vanishing import nominal_frame

K = np.array([[800.0, 0, 400], [0, 800, 300], [0, 0, 1]])
SIZE = (800, 600)
FRAME = nominal_frame(np.array([400.0, 300.0]))
#: end-point noise of the synthetic segments (px per coordinate), and the tolerance the detector
#: would use at this image size (max(1, 5e-4 × diagonal))
NOISE_PX = 0.2
TOL_PX = 1.0
#: the facade's directions: along it, vertical (image y down), into depth
DIRECTIONS = np.eye(3)


def _rot(axis, angle):
    import cv2

    return cv2.Rodrigues(np.asarray(axis, float) * angle)[0]


@pytest.fixture(scope="module")
def scene():
    return _make_scene()


def _make_scene():
    """Four cameras 2 m apart along a facade about 10 m away (z = 10), on a path that bends (the
    centres are not on one line, as people walk), turned towards its middle and tilted up a
    little; a projective frame H applied to cameras and points (the directions'
    code may not rely on a metric one). Tracks on the facade, on steps in front of it and in
    door recesses behind it."""
    rng = np.random.default_rng(4)
    cams = []
    for x, y, z in ((-3.0, 0.3, 0.0), (-1.0, 0.1, 1.0), (1.0, 0.4, 0.4), (3.0, 0.0, 1.5)):
        R = _rot([1, 0, 0], 0.08) @ _rot([0, 1, 0], np.arctan2(x, 10.0 - z) * 0.8)
        cams.append(K @ np.c_[R, -R @ np.array([x, y, z])])
    cams = np.array(cams)
    facade = np.c_[rng.uniform(-4, 4, 300), rng.uniform(-3, 2, 300), np.full(300, 10.0)]
    steps = np.c_[rng.uniform(-3, 3, 100), rng.uniform(2, 3, 100), rng.uniform(8.5, 9.8, 100)]
    recess = np.c_[rng.uniform(-1, 1, 60), rng.uniform(-1, 2, 60), rng.uniform(10.3, 10.8, 60)]
    X = np.c_[np.vstack([facade, steps, recess]), np.ones(460)]
    H = np.eye(4) + 0.05 * rng.normal(size=(4, 4))
    return {"cams": cams @ np.linalg.inv(H), "points": X @ H.T, "H": H, "rng": rng,
            "seen": np.ones((4, 460), bool), "metric": cams}


def _segments(P, direction, count, rng, lengths=(1.0, 2.5)):
    """``count`` segments (S, 4) px in camera P (3, 4) of 3-D lines along ``direction`` on and in
    front of the facade, inside the image, end points with ``NOISE_PX`` of noise."""
    out = []
    while len(out) < count:
        a = np.array([rng.uniform(-4, 4), rng.uniform(-3, 3), rng.uniform(9, 10)])
        b = a + rng.uniform(*lengths) * direction
        x = (P @ np.r_[a, 1.0], P @ np.r_[b, 1.0])
        if min(x[0][2], x[1][2]) <= 0:
            continue
        s = np.r_[x[0][:2] / x[0][2], x[1][:2] / x[1][2]]
        if (s[[0, 2]].min() < 0 or s[[0, 2]].max() > SIZE[0] or s[[1, 3]].min() < 0 or s[[1, 3]].max() > SIZE[1]
                or np.hypot(*(s[2:] - s[:2])) < 40):
            continue
        out.append(s + rng.normal(0, NOISE_PX, 4))
    return np.array(out)


def _ray_cameras(scene):
    return FRAME @ scene["cams"]


def _at_infinity(scene, d):
    """The projective point of direction d (3,) in the scene's frame, unit."""
    D = scene["H"] @ np.r_[d, 0.0]
    return D / np.linalg.norm(D)


def _view_segments(scene, counts):
    """Per view: segments (S, 4) of the three directions, ``counts[k]`` each, and their labels (S,)."""
    out = []
    for P in scene["metric"]:
        segs = [_segments(P, d, n, scene["rng"]) for d, n in zip(DIRECTIONS, counts, strict=True)]
        out.append((np.vstack(segs), np.repeat([0, 1, 2], counts)))
    return out


def test_a_chain_of_two_directions_keeps_the_views_of_one(scene):
    # the chain joins direction 0 in views 0, 1 and direction 2 in views 2, 3 (both on the horizon,
    # so the pairs pass epipolar tests); one point at infinity explains only one of the halves
    views = _view_segments(scene, (30, 30, 30))
    cands = []
    for m, (seg, lab) in enumerate(views):
        k = 0 if m < 2 else 2
        cands.append([candidate(seg, np.flatnonzero(lab == k), FRAME, NOISE_PX)])
    kept = consistent_subset({m: cands[m][0] for m in range(4)}, _ray_cameras(scene), np.radians(0.1))
    assert sorted(kept) in ([0, 1], [2, 3])


def test_grow_finds_a_direction_in_views_without_a_candidate(scene):
    # direction 2 (depth, few segments) has candidates in views 0 and 1 only; growing the chain
    # gathers its segments in views 2 and 3 too (and a few of the others' whose lines pass through
    # its vanishing point, near the image centre on the horizon: which direction keeps those is
    # decided once all three are known)
    views = _view_segments(scene, (40, 40, 8))
    segments = [s for s, _ in views]
    cands = [[candidate(s, np.flatnonzero(lab == 2), FRAME, NOISE_PX)] for s, lab in views[:2]] + [[], []]
    d = grow({0: 0, 1: 0}, cands, segments, _ray_cameras(scene), FRAME, TOL_PX, NOISE_PX)
    for m, (seg, lab) in enumerate(views):
        assert np.sum(lab[d.members[m]] == 2) >= 6  # of 8: a segment may be left out as off by 3 robust σ
    # the grown point is the direction's point at infinity (to the angle its segments allow)
    D = _at_infinity(scene, DIRECTIONS[2])
    assert abs(d.point @ D) > np.cos(np.radians(0.5))


def test_the_plane_at_infinity_leaves_the_points_on_one_side(scene):
    Ds = np.array([_at_infinity(scene, d) for d in DIRECTIONS])
    assert off_side_fraction(Ds, scene["cams"], scene["points"], scene["seen"]) == 0.0
    # a point of the facade (where an arch's joints meet) with two directions: a plane through the
    # object, with points on both sides (the steps below it, the facade above)
    P = scene["H"] @ np.array([0.0, 1.0, 10.0, 1.0])
    Ds[1] = P / np.linalg.norm(P)
    assert off_side_fraction(Ds, scene["cams"], scene["points"], scene["seen"]) > 0.2


def test_three_directions_are_chosen_over_a_point_of_the_texture(scene):
    # the strongest "direction" is a finite point (lines radiating from a point of the facade);
    # the weakest true one (depth) is chosen instead of it, because its plane is the plane at infinity
    rng = np.random.default_rng(1)
    views = _view_segments(scene, (30, 30, 8))
    segments = [s for s, _ in views]
    P = np.array([0.5, 0.5, 10.0])
    radial = []
    for cam in scene["metric"]:
        seg = []
        for th in rng.uniform(0, np.pi, 20):
            a, b = P + 0.3 * np.array([np.cos(th), np.sin(th), 0]), P + 1.5 * np.array([np.cos(th), np.sin(th), 0])
            x, y = cam @ np.r_[a, 1], cam @ np.r_[b, 1]
            seg.append(np.r_[x[:2] / x[2], y[:2] / y[2]])
        radial.append(np.array(seg))
    segments = [np.vstack([s, r]) for s, r in zip(segments, radial, strict=True)]
    dirs = []
    for k in range(3):
        members = [np.flatnonzero(lab == k) for _, lab in views]
        dirs.append(Direction(_at_infinity(scene, DIRECTIONS[k]), members, np.array([len(m) for m in members]),
                              float(100 * (3 - k))))
    n = [len(s) for s, _ in views]
    point = scene["H"] @ np.r_[P, 1.0]
    dirs.append(Direction(point / np.linalg.norm(point), [np.arange(n[m], n[m] + 20) for m in range(4)],
                          np.full(4, 20), 1000.0))
    chosen = choose_three(dirs, segments, FRAME, scene["cams"], scene["points"], scene["seen"])
    assert chosen == [0, 1, 2]


def test_triangulated_direction_predicts_every_view(scene):
    views = _view_segments(scene, (30, 30, 30))
    seeds = {m: candidate(s, np.flatnonzero(lab == 1), FRAME, NOISE_PX) for m, (s, lab) in enumerate(views[:2])}
    D, _ = triangulate_direction(_ray_cameras(scene), seeds, np.radians(0.1))
    for m, (s, lab) in enumerate(views):
        x = scene["cams"][m] @ D
        r = residuals(s[lab == 1], x[None])[0]
        # from two views the point predicts the others' vertical segments within a few noise σ
        assert np.median(r) < 4 * NOISE_PX


def test_a_missing_direction_is_refused_by_view_and_count():
    points = np.full((3, 3, 2), np.nan)
    points[0, 2] = [100.0, 200.0]
    with pytest.raises(ReconError) as e:
        _refuse_missing(2, np.array([0.0, 0.99, 0.1]), points, np.array([12, 1, 0]), ["a.jpg", "b.jpg", "c.jpg"])
    assert e.value.reason == "vanishing_direction_missing"
    msg = e.value.message
    assert "Direction 3 (near-vertical edges)" in msg and "1 image(s) (a.jpg)" in msg
    assert "b.jpg (1 segment near it)" in msg and "c.jpg (0 segments near it)" in msg
    assert "Draw two or more segments along direction 3 in b.jpg" in msg and "leave that view out" in msg
