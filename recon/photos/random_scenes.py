"""Randomised scenes for the robustness benchmark (``scripts/bench_robustness.py``): what each
scene holds, drawn from its seed, and the outcome recon must give on it.

A :class:`SceneSpec` is a scene before rendering: one camera (K with an off-centre principal
point, radial distortion, sensor noise, JPEG quality), the poses of 3-6 views (2-3 fixed
cameras for ``moving``), the objects' corners with the print on each face, clutter on the
table, and the expected outcome (:data:`KINDS`):

- ``solve``: the photos determine K; recon must get it right, or refuse (safe, but it counts
  against it);
- ``refuse``: they do not (planar motion, all pairs on one plane, a general K from two views,
  pairs a repeated print makes ambiguous); any result is a wrong result, but for the repeated
  print: a pairing it makes that one 3-D affine map explains (a symmetry of the boxes taking
  faces to look-alike faces) is an affine map between the two groups of points as much as the
  true one is, and gives the true K (the method needs Y = A X for some affine A, not for the
  A the scene was built with); so there a refusal is right, and so is a result within the
  bounds. ``Kind.result_may_be_right`` marks it.

:func:`scene_spec` draws the scene of a seed and kind; :mod:`recon.photos.render_random`
renders it. Every choice comes from ``numpy.random.default_rng(seed)``: scene i of the
benchmark is the same on every machine. A layout that breaks a kind's premise (an object out
of frame, the two outlines overlapping, fewer than two adjacent faces that A and B both show
in two views each, seen at most 70° from their normal and large enough to match:
:data:`MATCHABLE_INCIDENCE_DEG`) is drawn again from the same stream, so what a seed gives is
decided by the sampling alone.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..linalg import rotation_from_axis_angle
from .render import CUBE, FACES, distort_points, look_at, project

#: the top face's index in FACES (bottom, top, front (-y), back, left (-x), right)
TOP = 1
OPPOSITE = {0: 1, 1: 0, 2: 3, 3: 2, 4: 5, 5: 4}
#: the box edges (corner index pairs of CUBE), by direction x, y, z
EDGES = {0: [(0, 1), (2, 3), (4, 5), (6, 7)], 1: [(0, 2), (1, 3), (4, 6), (5, 7)], 2: [(0, 4), (1, 5), (2, 6), (3, 7)]}


@dataclass(frozen=True)
class Kind:
    """A kind of scene: the labels' ``scenario``, the outcome recon must give (``solve`` or
    ``refuse``), the refusal reasons that name the degeneracy (empty: any refusal is right,
    no reason code names it yet), the extra ``recon run`` arguments, what it is, and whether
    on a ``refuse`` scene a result within the bounds is right as well (see the module's text)."""

    scenario: str
    expect: str
    reasons: tuple = ()
    recon_args: tuple = ()
    about: str = ""
    result_may_be_right: bool = False


#: the kinds of scene. Issue 17's own scene is solvable (two boxes, 3-D, seen from 3-4 views):
#: today's recon finds wrong pairs on it, so a refusal is the safe answer (counted as refused),
#: and a result must be right; with its nine top-face pairs too (those alone are coplanar: the
#: automatic pairs must be right for a result)
KINDS = {
    "similar": Kind("similar", "solve", about="a box and a copy scaled 0.5-1.5, turned up to 90° about a random axis"),
    "affine": Kind("affine", "solve", about="a box and a stretched, scaled, turned copy"),
    "mirror": Kind("mirror", "solve", about="a box and its image in a vertical plane mirror, 4-6 views"),
    "moving": Kind("moving", "solve", about="a box before and after a rigid motion about a tilted axis, 2-3 cameras"),
    "vanishing_lines": Kind("vanishing", "solve", about="a printed box seen corner-on, its edges drawn"),
    "vanishing_found": Kind("vanishing", "solve", about="a box with windows seen corner-on, no lines drawn"),
    "issue": Kind("similar", "solve", about="issue 17's scene: the copy 0.55-0.8 the size, turned 60-90° about an "
                                            "axis 30-60° from vertical, 3-4 views"),
    "issue_top_pairs": Kind("similar", "solve", about="issue 17's scene with nine manual pairs on the top faces"),
    "planar_motion": Kind("moving", "refuse", ("planar_motion", "plane_at_infinity_undetermined"),
                          about="the box turned about the vertical and slid on the table"),
    "one_plane": Kind("affine", "refuse", ("coplanar_group",), about="only the face of B that is A's top is printed"),
    "two_views_general": Kind("affine", "refuse", ("too_few_views_for_intrinsics",), ("--intrinsics", "general"),
                              about="two views with --intrinsics general"),
    "repeated_print": Kind("similar", "refuse", about="one print on every face of both boxes: any face pairs with any",
                           result_may_be_right=True),
}

#: the kinds of benchmark scenes 0, 1, 2, ... in turn: scene i is of kind SCHEDULE[i % 16]
SCHEDULE = ("similar", "affine", "moving", "vanishing_lines", "mirror", "planar_motion", "issue", "one_plane",
            "similar", "affine", "moving", "vanishing_found", "mirror", "two_views_general", "issue_top_pairs",
            "repeated_print")


@dataclass(frozen=True)
class Box:
    """A box: corners (8, 3) world metres in CUBE's order; the print of each face in FACES
    order (``"pK"`` print K, ``"wK"`` print K with windows, ``""`` plain card); ``mirrored``
    for a mirror image (its faces' winding is reversed, so are their normals)."""

    corners: np.ndarray
    prints: tuple
    mirrored: bool = False


@dataclass(frozen=True)
class SceneSpec:
    """One scene of ``kind`` drawn from ``seed``, for images of ``size`` (width, height).

    ``K`` (3, 3), ``k1`` the radial distortion of normalised coordinates (render's model),
    ``noise`` the sensor noise σ (grey levels), ``jpeg`` the quality; ``light`` (3,) a unit
    direction; ``poses`` ((R (3, 3), t (3,)), ...) cam_from_world per view (``moving``: per
    fixed camera); ``objects`` {"A": Box, "B": Box} (``vanishing``: A only; ``moving``: A
    before, B after); ``props`` clutter Boxes, not outlined; ``b_from_a`` (4, 4) the affine
    map with B = b_from_a A (None for ``vanishing``); ``lines`` whether labels.json gives the
    edges; ``manual_pairs`` how many pairs on A's top face the user clicks; ``parameters``
    what was drawn, for the benchmark's table (JSON-able).
    """

    seed: int
    kind: str
    size: tuple
    K: np.ndarray
    k1: float
    noise: float
    jpeg: int
    light: np.ndarray
    poses: tuple
    objects: dict
    props: tuple = ()
    b_from_a: np.ndarray | None = None
    lines: bool = False
    manual_pairs: int = 0
    parameters: dict = field(default_factory=dict)

    @property
    def scenario(self) -> str:
        return KINDS[self.kind].scenario

    @property
    def expect(self) -> str:
        return KINDS[self.kind].expect

    def summary(self) -> dict:
        """What the scene is and what recon must do on it (JSON-able; scene.json). ``digest``
        changes with anything drawn (a cached render of another digest is stale)."""
        k = KINDS[self.kind]
        return {"seed": self.seed, "kind": self.kind, "scenario": k.scenario, "expect": k.expect,
                "expected_reasons": list(k.reasons), "recon_args": list(k.recon_args), "about": k.about,
                "result_may_be_right": k.result_may_be_right,
                "size": list(self.size), "digest": self.digest(), "parameters": self.parameters}

    def digest(self) -> str:
        """A hash of everything the photos and labels are made from (to 1e-9)."""
        boxes = [*self.objects.values(), *self.props]
        arrays = [self.K, self.light, *(a for pose in self.poses for a in pose), *(b.corners for b in boxes)]
        text = json.dumps([[np.round(a, 9).tolist() for a in arrays], [(b.prints, b.mirrored) for b in boxes],
                           self.seed, self.kind, list(self.size), round(self.k1, 12), round(self.noise, 12),
                           self.jpeg, self.lines, self.manual_pairs])
        return hashlib.sha256(text.encode()).hexdigest()[:16]


def scene_spec(seed: int, kind: str, size: tuple = (1600, 1200)) -> SceneSpec:
    """The scene of ``kind`` (a key of :data:`KINDS`) drawn from ``seed``."""
    if kind not in KINDS:
        raise ValueError(f"unknown scene kind {kind!r}; one of {sorted(KINDS)}")
    rng = np.random.default_rng(seed)
    sampler = {"mirror": _mirror_scene, "moving": _moving_scene, "planar_motion": _moving_scene,
               "vanishing_lines": _vanishing_scene, "vanishing_found": _vanishing_scene}.get(kind, _pair_scene)
    return sampler(rng, seed, kind, tuple(int(v) for v in size))


# ---------------------------------------------------------------- geometry helpers


def _rotation(axis, angle: float) -> np.ndarray:
    axis = np.asarray(axis, float)
    return rotation_from_axis_angle(axis / np.linalg.norm(axis) * angle)


def _axis(rng, tilt_deg: tuple = (0.0, 180.0)) -> np.ndarray:
    """A unit axis (3,) at a tilt from the vertical drawn from ``tilt_deg`` (uniform on the
    sphere for (0, 180)), at a random azimuth."""
    lo, hi = np.cos(np.radians(tilt_deg))
    z = rng.uniform(hi, lo)
    a = rng.uniform(-np.pi, np.pi)
    r = np.sqrt(1 - z * z)
    return np.array([r * np.cos(a), r * np.sin(a), z])


def _resting(corners: np.ndarray, xy) -> np.ndarray:
    """``corners`` (8, 3) moved so that their centroid is above ``xy`` and they touch the table."""
    c = corners.mean(0)
    out = corners + np.array([xy[0] - c[0], xy[1] - c[1], 0.0])
    out[:, 2] -= out[:, 2].min()
    return out


def _box(dims, yaw: float, xy=(0.0, 0.0)) -> np.ndarray:
    """Corners (8, 3) of a box of ``dims`` (3,) metres turned by ``yaw`` on the table at ``xy``."""
    return _resting((CUBE * dims) @ _rotation([0, 0, 1], yaw).T, xy)


def _affine_map(M: np.ndarray, X: np.ndarray, Y: np.ndarray) -> np.ndarray:
    """The 4×4 map [[M, b], [0, 1]] taking corners X (8, 3) to Y (8, 3) (Y = X M^T + b)."""
    A = np.eye(4)
    A[:3, :3] = M
    A[:3, 3] = (Y - X @ M.T).mean(0)
    return A


def _radius_xy(corners: np.ndarray) -> float:
    return float(np.max(np.linalg.norm(corners[:, :2] - corners[:, :2].mean(0), axis=1)))


def _pixels(K, R, t, k1, X):
    """Distorted pixels (N, 2) and depths (N,) of points X (N, 3)."""
    x, z = project(K, R, t, X)
    return distort_points(x, K, k1), z


def face_visibility(box: Box, R, t, min_cos: float = 0.25) -> np.ndarray:
    """(6,) bool: the faces of ``box`` turned towards the camera (R, t) by more than
    ``min_cos`` (cos of the angle between the outward normal and the direction to the camera):
    a face seen at more than ~75° from its normal gives SIFT too little to match."""
    C = -R.T @ t
    out = np.zeros(6, bool)
    for f, face in enumerate(FACES):
        P = box.corners[list(face)]
        n = np.cross(P[1] - P[0], P[3] - P[0]) * (-1.0 if box.mirrored else 1.0)
        d = C - P.mean(0)
        out[f] = n @ d > min_cos * np.linalg.norm(n) * np.linalg.norm(d)
    return out


#: a face can give pairs in a view when it is seen at an incidence of at most
#: MATCHABLE_INCIDENCE_DEG (affine-invariant matching simulates tilts to about 80°; the renders'
#: prints blur past 70°) and its image covers at least MATCHABLE_AREA of the image with its
#: centre inside it. A solvable scene needs two adjacent faces that A and B both show so in two
#: views or more: pairs on one face lie on one plane, which does not determine the 3-D map.
MATCHABLE_INCIDENCE_DEG = 70.0
MATCHABLE_AREA = 0.005


def matchable_faces_in_view(box: Box, R, t, K, k1, size) -> np.ndarray:
    """(6,) bool, FACES order: the faces of ``box`` that can give pairs in the view (R, t) with
    camera K (3, 3), distortion k1, image ``size`` (width, height) (see MATCHABLE_INCIDENCE_DEG)."""
    W, H = size
    facing = face_visibility(box, R, t, min_cos=float(np.cos(np.radians(MATCHABLE_INCIDENCE_DEG))))
    out = np.zeros(6, bool)
    for f, face in enumerate(FACES):
        if not facing[f]:
            continue
        q, z = _pixels(K, R, t, k1, box.corners[list(face)])
        area = 0.5 * abs(q[:, 0] @ np.roll(q[:, 1], 1) - q[:, 1] @ np.roll(q[:, 0], 1))
        c = q.mean(0)
        out[f] = bool((z > 0).all() and area >= MATCHABLE_AREA * W * H and 0 <= c[0] < W and 0 <= c[1] < H)
    return out


def _shared_faces(a: Box, b: Box, poses_a, poses_b, K, k1, size) -> set:
    """Faces f whose print A shows in two views or more and B in two views or more, each such
    that it can give pairs (:func:`matchable_faces_in_view`)."""
    va = sum(matchable_faces_in_view(a, R, t, K, k1, size) for R, t in poses_a)
    vb = sum(matchable_faces_in_view(b, R, t, K, k1, size) for R, t in poses_b)
    return {f for f in range(6) if va[f] >= 2 and vb[f] >= 2 and a.prints[f] and b.prints[f]}


def _two_adjacent(faces: set) -> bool:
    """At least two shared faces that are not opposite: the pairs then span 3-D."""
    return any(OPPOSITE[f] != g for f in faces for g in faces if f != g)


def hull_px(corners: np.ndarray, K, R, t, k1) -> np.ndarray:
    """The convex outline (V, 2) pixels of a box's image: its edges sampled and distorted (a
    straight edge bends through the lens), then their convex hull."""
    s = np.linspace(0, 1, 12)[:, None]
    pts = np.vstack([corners[i] + s * (corners[j] - corners[i]) for d in EDGES.values() for i, j in d])
    x, _ = _pixels(K, R, t, k1, pts)
    return cv2.convexHull(np.float32(x))[:, 0, :].astype(float)


def _overlap(p: np.ndarray, q: np.ndarray) -> float:
    """Area (px²) common to two convex polygons (V, 2)."""
    area, _ = cv2.intersectConvexConvex(np.float32(p), np.float32(q))
    return float(area)


# ---------------------------------------------------------------- the camera and its views


def _camera(rng, size):
    """K (3, 3) (square pixels, focal 0.8-1.4 image widths, principal point up to 3 % of the
    image off its centre), k1 (barrel to mild pincushion), sensor noise σ and JPEG quality."""
    W, H = size
    f = W * rng.uniform(0.8, 1.4)
    u0 = (W - 1) / 2 + W * rng.uniform(-0.03, 0.03)
    v0 = (H - 1) / 2 + H * rng.uniform(-0.03, 0.03)
    K = np.array([[f, 0.0, u0], [0.0, f, v0], [0.0, 0.0, 1.0]])
    return K, float(rng.uniform(-0.10, 0.02)), float(rng.uniform(1.0, 3.5)), int(rng.integers(75, 96))


def _light(rng) -> np.ndarray:
    v = np.array([rng.uniform(-0.6, 0.6), rng.uniform(-0.8, -0.2), rng.uniform(0.6, 1.0)])
    return v / np.linalg.norm(v)


def _in_frame(x: np.ndarray, z: np.ndarray, size, margin: float) -> bool:
    W, H = size
    return bool((z > 0.05).all() and (x >= margin).all() and (x[:, 0] <= W - 1 - margin).all()
                and (x[:, 1] <= H - 1 - margin).all())


def _views(rng, K, k1, size, images: list, n: int, azimuth: float, spread: float, elevation: tuple,
           fits=None, tries: int = 60):
    """``n`` poses (R, t) spread over ``spread`` radians of azimuth about ``azimuth``, each
    showing every image's boxes whole (``images``: a list of lists of corner arrays (8, 3),
    the boxes photographed together: [[A, B]], or [[A], [B]] for one fixed camera before and
    after), the two outlines of an image apart, and ``fits(centre)`` true. The elevation
    (drawn from ``elevation``) and the distance (the boxes' bounding sphere 75-100 % of the
    image's height) are drawn for the scene, and vary by ±0.1 rad and ±10 % between views: a
    user walking round the table holds the camera at about one height and distance. None
    when a view cannot be placed."""
    W, H = size
    every = np.vstack([c for image in images for c in image])
    target = every.mean(0)
    r = float(np.max(np.linalg.norm(every - target, axis=1)))
    margin = 0.015 * W
    poses = []
    height, fill = rng.uniform(*elevation), rng.uniform(0.75, 1.0)
    for v in range(n):
        for _ in range(tries):
            az = azimuth + spread * ((v / (n - 1) if n > 1 else 0.5) - 0.5) + rng.normal(0, 0.04)
            el = height + rng.uniform(-0.1, 0.1)
            dist = K[0, 0] * r / (fill * rng.uniform(0.9, 1.1) * H / 2)
            C = target + dist * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
            R, t = look_at(C, target + rng.normal(0, 0.05 * r, 3), roll=rng.uniform(-0.08, 0.08))
            if fits is not None and not fits(C):
                continue
            ok = all(_in_frame(*_pixels(K, R, t, k1, c), size, margin) for image in images for c in image)
            if ok and all(len(image) < 2 or _overlap(hull_px(image[0], K, R, t, k1), hull_px(image[1], K, R, t, k1))
                          == 0.0 for image in images):
                poses.append((R, t))
                break
        else:
            return None
    return tuple(poses)


def _clutter(rng, avoid: list, poses, K, k1, size) -> tuple:
    """1-4 printed boxes and cards on the table around the boxes ``avoid`` (corner arrays), none
    in front of them in any view (clutter may hide behind an object, not cover it)."""
    centre = np.vstack(avoid).mean(0)
    props = []
    for k in range(int(rng.integers(1, 5))):
        dims = np.array([rng.uniform(0.06, 0.25), rng.uniform(0.06, 0.25), rng.choice([0.008, rng.uniform(0.05, 0.2)])])
        for _ in range(20):
            xy = centre[:2] + np.array([rng.uniform(-1.0, 1.0), rng.uniform(-0.4, 0.8)])
            corners = _box(dims, rng.uniform(-np.pi, np.pi), xy)
            if all(np.linalg.norm(xy - c[:, :2].mean(0)) > _radius_xy(c) + _radius_xy(corners) + 0.05 for c in avoid):
                break
        else:
            continue
        if not any(_covers(corners, c, R, t, K, k1) for c in avoid for R, t in poses):
            props.append(Box(corners, tuple(f"p{100 + 6 * k + f}" for f in range(6))))
    return tuple(props)


def _covers(front: np.ndarray, back: np.ndarray, R, t, K, k1) -> bool:
    """True when box ``front`` is nearer the camera than ``back`` and their images overlap."""
    C = -R.T @ t
    if np.linalg.norm(front.mean(0) - C) >= np.linalg.norm(back.mean(0) - C):
        return False
    return _overlap(hull_px(front, K, R, t, k1), hull_px(back, K, R, t, k1)) > 0.0


def _prints(rng, mode: str) -> tuple:
    """Six face prints: ``distinct`` (one each), ``shared`` (2-4 prints over the six faces, so
    some faces of a box carry the same print) or ``single`` (one print on every face)."""
    if mode == "distinct":
        return tuple(f"p{f}" for f in range(6))
    if mode == "single":
        return ("p0",) * 6
    n = int(rng.integers(2, 5))
    return tuple(f"p{int(rng.integers(0, n))}" for _ in range(6))


def _base_parameters(K, k1, noise, jpeg, size, poses) -> dict:
    W, H = size
    offset = [round(float(K[0, 2]) - (W - 1) / 2, 1), round(float(K[1, 2]) - (H - 1) / 2, 1)]
    return {"views": len(poses), "focal_over_width": round(float(K[0, 0]) / W, 4), "principal_point_offset_px": offset,
            "k1": round(k1, 4), "noise": round(noise, 2), "jpeg": jpeg}


def visible_edges(box: Box, R, t, K, k1, size) -> dict:
    """{direction 0, 1, 2: [(i, j) corner pairs]}: the box's edges on a face turned towards the
    camera (R, t) whose two ends are inside the image: the edges a user can draw."""
    W, H = size
    seen = face_visibility(box, R, t, min_cos=0.0)
    on_seen = {tuple(sorted((face[k], face[(k + 1) % 4]))) for f, face in enumerate(FACES) if seen[f] for k in range(4)}
    out = {}
    for d, edges in EDGES.items():
        out[d] = []
        for i, j in edges:
            x, z = _pixels(K, R, t, k1, box.corners[[i, j]])
            if (i, j) in on_seen and _in_frame(x, z, size, 1.0):
                out[d].append((i, j))
    return out


# ---------------------------------------------------------------- the kinds


def _relation(rng, kind: str, yaw: float):
    """The linear part M (3, 3) of B = M A + b for a kind of two boxes, and what was drawn.
    ``similar``: the scale keeps 0.1 from 1 (s = 1 makes the map a rigid motion: the moving
    kinds test that, and near it the plane at infinity is barely determined); ``affine``: B is
    A stretched along A's own axes (so still a box) by factors 1.2 or more apart."""
    stretch = np.ones(3)
    if kind in ("issue", "issue_top_pairs"):
        s, axis = rng.uniform(0.55, 0.8), _axis(rng, (30.0, 60.0))
        angle = np.radians(rng.uniform(60.0, 90.0)) * rng.choice([-1.0, 1.0])
    elif kind in ("similar", "repeated_print"):
        s = rng.uniform(0.5, 1.5)
        while abs(s - 1) < 0.1:
            s = rng.uniform(0.5, 1.5)
        axis, angle = _axis(rng), np.radians(rng.uniform(0.0, 90.0))
    else:  # affine, one_plane, two_views_general
        s = rng.uniform(0.5, 1.5)
        while True:
            stretch = rng.uniform(0.6, 1.6, 3)
            if stretch.max() / stretch.min() >= 1.2:
                break
        # one_plane: B's printed face (the image of A's top) must stay in view; two views: as
        # mild as the sample block + box (turned about a near-vertical axis), a scene that
        # square pixels would solve, so that only the general K makes it degenerate
        turn = {"one_plane": 45.0, "two_views_general": 25.0}.get(kind, 90.0)
        axis = _axis(rng, (0.0, 20.0)) if kind == "two_views_general" else _axis(rng)
        angle = np.radians(rng.uniform(0.0, turn))
    Ra = _rotation([0, 0, 1], yaw)
    M = s * _rotation(axis, angle) @ Ra @ np.diag(stretch) @ Ra.T
    return M, {"scale": round(float(s), 3), "rotation_deg": round(float(np.degrees(abs(angle))), 1),
               "axis_tilt_deg": round(float(np.degrees(np.arccos(abs(axis[2])))), 1),
               "stretch": [round(float(v), 3) for v in stretch]}


def _pair_scene(rng, seed: int, kind: str, size) -> SceneSpec:
    """Two boxes side by side on the table (the similar and affine kinds and their refusals)."""
    K, k1, noise, jpeg = _camera(rng, size)
    light = _light(rng)
    issue = kind in ("issue", "issue_top_pairs")
    n = 2 if kind == "two_views_general" else int(rng.integers(3, 5) if issue else rng.integers(3, 7))
    plain = issue or kind == "two_views_general"  # one print per face
    mode = "single" if kind == "repeated_print" else "distinct" if plain else str(rng.choice(["distinct", "shared"]))
    prints = _prints(rng, mode)
    prints_b = tuple(p if f == TOP else "" for f, p in enumerate(prints)) if kind == "one_plane" else prints
    for _ in range(500):
        dims = 0.3 * rng.uniform(0.6, 1.4, 3)
        yaw = rng.uniform(-np.pi, np.pi)
        M, drawn = _relation(rng, kind, yaw)
        A0 = _box(dims, yaw)
        B0 = (A0 - A0.mean(0)) @ M.T
        gap = (_radius_xy(A0) + _radius_xy(B0)) * rng.uniform(1.25, 1.7)
        side = rng.choice([-1.0, 1.0])
        a = Box(_resting(A0, (-side * gap / 2, rng.uniform(-0.1, 0.1))), prints)
        b = Box(_resting(B0, (side * gap / 2, rng.uniform(-0.1, 0.1))), prints_b)
        spread = rng.uniform(0.3, 0.5) if n == 2 else rng.uniform(0.5, 1.3)
        poses = _views(rng, K, k1, size, [[a.corners, b.corners]], n, -np.pi / 2 + rng.uniform(-0.35, 0.35), spread,
                       (0.45, 0.95))
        if poses is None:
            continue
        shared = _shared_faces(a, b, poses, poses, K, k1, size)
        if kind == "one_plane":
            ok = TOP in shared
        else:  # the pairs of the true map span 3-D; issue_top_pairs: and the top faces show
            ok = _two_adjacent(shared) and (kind != "issue_top_pairs" or TOP in shared)
        if ok:
            break
    else:
        raise RuntimeError(f"seed {seed}: no {kind} layout found")
    props = _clutter(rng, [a.corners, b.corners], poses, K, k1, size)
    return SceneSpec(seed, kind, size, K, k1, noise, jpeg, light, poses, {"A": a, "B": b}, props,
                     _affine_map(M, a.corners, b.corners), manual_pairs=9 if kind == "issue_top_pairs" else 0,
                     parameters={**_base_parameters(K, k1, noise, jpeg, size, poses), **drawn, "prints": mode,
                                 "shared_faces": sorted(shared), "props": len(props)})


def _mirror_scene(rng, seed: int, kind: str, size) -> SceneSpec:
    """A box and its image in a vertical plane mirror, photographed from the box's side of the
    mirror (as a real one must be)."""
    K, k1, noise, jpeg = _camera(rng, size)
    light = _light(rng)
    n = int(rng.integers(4, 7))  # a pure reflection needs four views (README, mirror)
    mode = str(rng.choice(["distinct", "shared"]))
    prints = _prints(rng, mode)
    for _ in range(500):
        dims = 0.3 * rng.uniform(0.6, 1.4, 3)
        a = Box(_box(dims, rng.uniform(-np.pi, np.pi)), prints)
        phi = rng.uniform(-0.5, 0.5) + rng.choice([0.0, np.pi])
        normal = np.array([np.cos(phi), np.sin(phi), 0.0])
        d = float(normal @ a.corners.mean(0)) + _radius_xy(a.corners) * rng.uniform(1.3, 1.8)
        S = np.eye(3) - 2.0 * np.outer(normal, normal)
        b = Box(a.corners @ S.T + 2.0 * d * normal, prints, mirrored=True)
        towards = np.array([0.0, -1.0, 0.0]) - 0.7 * normal  # in front, on the box's side
        poses = _views(rng, K, k1, size, [[a.corners, b.corners]], n, float(np.arctan2(towards[1], towards[0])),
                       rng.uniform(0.4, 0.9), (0.45, 0.9), fits=lambda C: normal @ C < d - 0.05)
        if poses is not None and _two_adjacent(shared := _shared_faces(a, b, poses, poses, K, k1, size)):
            break
    else:
        raise RuntimeError(f"seed {seed}: no mirror layout found")
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = S, 2.0 * d * normal
    props = _clutter(rng, [a.corners, b.corners], poses, K, k1, size)
    return SceneSpec(seed, kind, size, K, k1, noise, jpeg, light, poses, {"A": a, "B": b}, props, A,
                     parameters={**_base_parameters(K, k1, noise, jpeg, size, poses), "prints": mode,
                                 "mirror_normal_deg": round(float(np.degrees(phi)), 1), "shared_faces": sorted(shared),
                                 "props": len(props)})


def _moving_scene(rng, seed: int, kind: str, size) -> SceneSpec:
    """A box before (A) and after (B) a rigid motion, 2-3 fixed cameras. ``moving``: turned
    25-80° about an axis 15-60° from vertical and moved, with a translation along the axis of a
    quarter of the box's size or more (the screw's pitch: at 0 the motion is planar, the plane
    at infinity undetermined). ``planar_motion``: turned about the vertical and slid on the
    table, pitch 0."""
    planar = kind == "planar_motion"
    K, k1, noise, jpeg = _camera(rng, size)
    light = _light(rng)
    n = int(rng.integers(2, 4))
    mode = str(rng.choice(["distinct", "shared"]))
    prints = _prints(rng, mode)
    for _ in range(500):
        dims = 0.3 * rng.uniform(0.6, 1.4, 3)
        A = _box(dims, rng.uniform(-np.pi, np.pi))
        axis = np.array([0.0, 0.0, 1.0]) if planar else _axis(rng, (15.0, 60.0))
        Rm = _rotation(axis, np.radians(rng.uniform(25.0, 80.0)) * rng.choice([-1.0, 1.0]))
        heading = rng.uniform(-np.pi, np.pi)
        c = A.mean(0)
        moved = (A - c) @ Rm.T + c + rng.uniform(0.15, 0.4) * np.array([np.cos(heading), np.sin(heading), 0.0])
        B = _resting(moved, moved.mean(0)[:2])
        motion = _affine_map(Rm, A, B)
        pitch = abs(float(motion[:3, 3] @ axis))
        if not planar and pitch < 0.25 * dims.mean():
            continue
        a, b = Box(A, prints), Box(B, prints)
        poses = _views(rng, K, k1, size, [[A], [B]], n, -np.pi / 2 + rng.uniform(-0.4, 0.4), rng.uniform(0.3, 0.6),
                       (0.45, 0.9))
        if poses is not None and _two_adjacent(shared := _shared_faces(a, b, poses, poses, K, k1, size)):
            break
    else:
        raise RuntimeError(f"seed {seed}: no {kind} layout found")
    props = _clutter(rng, [A, B], poses, K, k1, size)
    angle = np.degrees(np.arccos(np.clip((np.trace(Rm) - 1) / 2, -1, 1)))
    return SceneSpec(seed, kind, size, K, k1, noise, jpeg, light, poses, {"A": a, "B": b}, props, motion,
                     parameters={**_base_parameters(K, k1, noise, jpeg, size, poses), "prints": mode,
                                 "rotation_deg": round(float(angle), 1),
                                 "axis_tilt_deg": round(float(np.degrees(np.arccos(abs(axis[2])))), 1),
                                 "pitch_m": round(pitch, 3), "shared_faces": sorted(shared), "props": len(props)})


def _vanishing_scene(rng, seed: int, kind: str, size) -> SceneSpec:
    """A "building" (a printed box) seen corner-on from above, so that its three edge
    directions converge: ``vanishing_lines`` draws its visible edges (two or more per
    direction in every view); ``vanishing_found`` gives its walls windows and no lines."""
    lines = kind == "vanishing_lines"
    K, k1, noise, jpeg = _camera(rng, size)
    light = _light(rng)
    n = int(rng.integers(3, 7))
    prints = tuple(f"p{f}" if lines or f < 2 else f"w{f}" for f in range(6))
    for _ in range(500):
        dims = np.array([0.55, 0.40, 0.32]) * rng.uniform(0.5, 1.5) * rng.uniform(0.75, 1.25, 3)
        yaw = rng.uniform(-0.4, 0.4)
        a = Box(_box(dims, yaw), prints)
        corner = yaw - np.pi / 2 + rng.choice([-1.0, 1.0]) * rng.uniform(0.55, 1.0)
        poses = _views(rng, K, k1, size, [[a.corners]], n, corner, rng.uniform(0.25, 0.6), (0.4, 0.75))
        if poses is not None and all(min(len(e) for e in visible_edges(a, R, t, K, k1, size).values()) >= 2
                                     for R, t in poses):
            break
    else:
        raise RuntimeError(f"seed {seed}: no {kind} layout found")
    props = _clutter(rng, [a.corners], poses, K, k1, size)
    return SceneSpec(seed, kind, size, K, k1, noise, jpeg, light, poses, {"A": a}, props, None, lines=lines,
                     parameters={**_base_parameters(K, k1, noise, jpeg, size, poses),
                                 "dims_m": [round(float(v), 3) for v in dims], "lines_drawn": lines,
                                 "props": len(props)})
