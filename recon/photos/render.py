"""Deterministic, photo-like renders of a calibration block and a box with known ground truth.

The ``block_box`` scene: a calibration block (a cube) and a box (the block under a 3-D affine
map: stretched, turned and moved) carrying the same non-repetitive print, on a textured table
in front of a textured wall; views from a fixed-zoom camera with an off-centre principal point
and mild barrel distortion, per-face shading, sensor noise and JPEG compression. Used by
``scripts/make_sample_data.py`` and the tests.
"""

from __future__ import annotations

import json
import os

import cv2
import numpy as np

# Cube corners and faces (corner indices counter-clockwise seen from outside).
CUBE = np.array([[x, y, z] for z in (0, 1) for y in (0, 1) for x in (0, 1)], float)
FACES = [(0, 2, 3, 1), (4, 5, 7, 6), (0, 1, 5, 4), (2, 6, 7, 3), (0, 4, 6, 2), (1, 3, 7, 5)]


def texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A non-repetitive colour print (size, size, 3) uint8: blobs, lines and text-like marks."""
    img = np.zeros((size, size, 3), np.uint8)
    img[:] = rng.integers(150, 230, 3)
    for _ in range(220):
        c = tuple(int(v) for v in rng.integers(0, 255, 3))
        kind = rng.integers(0, 3)
        p = tuple(int(v) for v in rng.integers(0, size, 2))
        if kind == 0:
            cv2.circle(img, p, int(rng.integers(3, 25)), c, -1, cv2.LINE_AA)
        elif kind == 1:
            q = tuple(int(v) for v in rng.integers(0, size, 2))
            cv2.line(img, p, q, c, int(rng.integers(1, 5)), cv2.LINE_AA)
        else:
            s = "".join(chr(int(v)) for v in rng.integers(65, 91, 3))
            cv2.putText(img, s, p, cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.5, 1.5)), c, 2, cv2.LINE_AA)
    return img


def facade_print(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A building's face (size, size, 3) uint8: the non-repetitive print of :func:`texture` under
    a grid of framed windows and floor bands, whose edges run along the face's two axes (what
    line detection finds the vanishing points from on a real building). Window sizes and colours
    vary so that features stay distinctive."""
    img = texture(rng, size)
    rows, cols = 4, 5
    frame = tuple(int(v) for v in rng.integers(20, 70, 3))
    for r in range(rows):
        y0 = int(size * (r + 0.22) / rows)
        cv2.rectangle(img, (0, y0 - 12), (size - 1, y0 - 6), frame, -1)  # a floor band
        for c in range(cols):
            x0 = int(size * (c + rng.uniform(0.15, 0.3)) / cols)
            x1 = int(size * (c + rng.uniform(0.7, 0.85)) / cols)
            y1 = int(size * (r + rng.uniform(0.75, 0.9)) / rows)
            glass = tuple(int(v) for v in rng.integers(120, 250, 3))
            cv2.rectangle(img, (x0, y0), (x1, y1), frame, -1)
            cv2.rectangle(img, (x0 + 5, y0 + 5), (x1 - 5, y1 - 5), glass, -1)
            xm = (x0 + x1) // 2
            cv2.line(img, (xm, y0 + 5), (xm, y1 - 5), frame, 3)  # the mullion
    return img


def look_at(center: np.ndarray, target: np.ndarray, roll: float) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R, t) of a camera at ``center`` looking at ``target`` (world z up)."""
    z = target - center
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    c, s = np.cos(roll), np.sin(roll)
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ R
    return R, -R @ center


def project(K, R, t, X):
    y = X @ R.T + t
    return (y @ K.T)[:, :2] / (y @ K.T)[:, 2:], y[:, 2]


def draw_quad(canvas, depth, tex, corners_img, z, shade):
    """Warp a texture onto a convex image quad, where it is nearer than what is drawn."""
    h, w = canvas.shape[:2]
    s = tex.shape[0] - 1
    src = np.float32([[0, 0], [s, 0], [s, s], [0, s]])
    H = cv2.getPerspectiveTransform(src, np.float32(corners_img))
    warped = cv2.warpPerspective(tex, H, (w, h), flags=cv2.INTER_LINEAR)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillConvexPoly(mask, np.int32(np.round(corners_img * 16)), 255, cv2.LINE_AA, shift=4)
    m = (mask > 127) & (z < depth)
    canvas[m] = np.clip(warped[m].astype(float) * shade, 0, 255).astype(np.uint8)
    depth[m] = z[m]


def draw_tiled(canvas, depth, tex, quad, K, R, t, shade, tiles=8):
    """A large textured quad as tiles, skipping tiles that reach behind the camera."""
    h, w = canvas.shape[:2]
    n = tex.shape[0] // tiles
    for i in range(tiles):
        for j in range(tiles):
            u0, u1, v0, v1 = i / tiles, (i + 1) / tiles, j / tiles, (j + 1) / tiles
            P = np.array([quad[0] + (quad[1] - quad[0]) * u + (quad[3] - quad[0]) * v
                          for u, v in ((u0, v0), (u1, v0), (u1, v1), (u0, v1))])
            x, z = project(K, R, t, P)
            if (z < 0.05).any() or (np.abs(x) > 4 * max(h, w)).any():
                continue
            sub = tex[j * n : (j + 1) * n, i * n : (i + 1) * n]
            draw_quad(canvas, depth, np.ascontiguousarray(sub), x, np.full((h, w), z.max()), shade)


def distort_image(img: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """Image seen through radial distortion x_d = x_n (1 + k1 |x_n|²) (K maps x_d to pixels)."""
    h, w = img.shape[:2]
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    Kinv = np.linalg.inv(K)
    xd = Kinv[0, 0] * u + Kinv[0, 1] * v + Kinv[0, 2]
    yd = Kinv[1, 1] * v + Kinv[1, 2]
    xu, yu = xd.copy(), yd.copy()
    for _ in range(8):  # invert the distortion by fixed-point iteration
        f = 1 + k1 * (xu**2 + yu**2)
        xu, yu = xd / f, yd / f
    mx = (K[0, 0] * xu + K[0, 1] * yu + K[0, 2]).astype(np.float32)
    my = (K[1, 1] * yu + K[1, 2]).astype(np.float32)
    return cv2.remap(img, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def distort_points(x: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """Pixels (N, 2) of the pinhole image -> pixels of the distorted image."""
    n = (np.c_[x, np.ones(len(x))] @ np.linalg.inv(K).T)[:, :2]
    d = n * (1 + k1 * np.sum(n**2, axis=1, keepdims=True))
    return d @ K[:2, :2].T + K[:2, 2]


#: the table and the wall every rendered scene stands in, corners (4, 3) in order round the quad
TABLE_CORNERS = np.array([[-4.0, -4.0, 0], [4.0, -4.0, 0], [4.0, 2.5, 0], [-4.0, 2.5, 0]])
WALL_CORNERS = np.array([[-6, 2.5, -0.5], [6, 2.5, -0.5], [6, 2.5, 4.0], [-6, 2.5, 4.0]])


def textured_surfaces(ground_truth: dict) -> dict[str, np.ndarray]:
    """The textured surfaces of a rendered scene as quads {name: (Q, 4, 3)}, corners in order
    round each quad: the table and the wall, and the six faces of every cuboid that
    ground_truth.json lists (its keys ending in ``_corners``, corners (8, 3) as :data:`CUBE`
    orders them). Where objects touch the table or one another, the hidden parts stay in; what
    the cameras can see is for the caller to work out."""
    out = {"table": TABLE_CORNERS[None], "wall": WALL_CORNERS[None]}
    for key, corners in ground_truth.items():
        if key.endswith("_corners"):
            c = np.asarray(corners, float)
            out[key[: -len("_corners")]] = np.stack([c[list(face)] for face in FACES])
    return out


class _Stage:
    """What every rendered scene shares: the prints, a table, a wall, the light."""

    def __init__(self, seed: int):
        self.prints = [texture(np.random.default_rng([seed, f])) for f in range(6)]
        self.table_tex = texture(np.random.default_rng([seed, 99]), 1024)
        self.wall_tex = texture(np.random.default_rng([seed, 98]), 1024)
        self.table = TABLE_CORNERS.copy()
        self.wall = WALL_CORNERS.copy()
        light = np.array([0.4, -0.5, 0.8])
        self.light = light / np.linalg.norm(light)

    def view(self, K, R, t, objects: dict, size, k1: float, rng: np.random.Generator, props: dict | None = None,
             mirrored: tuple = ()):
        """The image (H, W, 3) uint8 of ``objects`` {name: corners (8, 3)} and the user's outline
        of each object (a slightly generous convex hull, pixels). ``props`` {name: (corners,
        prints)} are drawn too (with their own prints) but not outlined. Objects named in
        ``mirrored`` are mirror images (their corner order is reversed, and so are their normals)."""
        W, H = size
        canvas = np.full((H, W, 3), 90, np.uint8)
        depth = np.full((H, W), np.inf)
        for quad, tex, shade in ((self.wall, self.wall_tex, 0.7), (self.table, self.table_tex, 0.9)):
            draw_tiled(canvas, depth, tex, quad, K, R, t, shade)
        for corners, prints in (props or {}).values():
            self._draw_box(canvas, depth, K, R, t, corners, prints, size)
        polys = {}
        for name, corners in objects.items():
            hull = []
            for f, face in enumerate(FACES):
                P = corners[list(face)]
                normal = np.cross(P[1] - P[0], P[3] - P[0]) * (-1.0 if name in mirrored else 1.0)
                centre = P.mean(0)
                cam = -R.T @ t
                if normal @ (cam - centre) <= 0:
                    continue  # back face
                x, z = project(K, R, t, P)
                shade = 0.55 + 0.45 * max(0.0, float(normal / np.linalg.norm(normal) @ self.light))
                draw_quad(canvas, depth, self.prints[f], x, np.full((H, W), z.mean()), shade)
                hull.append(x)
            pts = distort_points(np.vstack(hull), K, k1)
            hull = cv2.convexHull(np.float32(pts))[:, 0, :]
            centre = hull.mean(0)
            hull = centre + (hull - centre) * 1.04  # the user's outline is a little generous
            polys[name] = np.clip(hull, 0, [W - 1, H - 1]).round(1).tolist()
        img = distort_image(canvas, K, k1)
        img = np.clip(img.astype(float) + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)
        return img, polys


    def _draw_box(self, canvas, depth, K, R, t, corners, prints, size):
        W, H = size
        for f, face in enumerate(FACES):
            P = corners[list(face)]
            normal = np.cross(P[1] - P[0], P[3] - P[0])
            if normal @ (-R.T @ t - P.mean(0)) <= 0:
                continue
            x, z = project(K, R, t, P)
            shade = 0.55 + 0.45 * max(0.0, float(normal / np.linalg.norm(normal) @ self.light))
            draw_quad(canvas, depth, prints[f], x, np.full((H, W), z.mean()), shade)


def _camera(size):
    W, H = size
    s = W / 1600.0
    return np.array([[1500.0 * s, 0.0, W / 2 + 17 * s], [0.0, 1500.0 * s, H / 2 - 11 * s], [0.0, 0.0, 1.0]])


def _write_json(path: str, data: dict) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=1)


def _write_scene(out: str, scenario: str, labels_images: list, K: np.ndarray, size, k1: float | None,
                 cameras: list, labels_extra: dict | None = None, **objects) -> None:
    """labels.json (the outlines as a user would draw them) and ground_truth.json: K, distortion
    (None when ``k1`` is None), the image size, ``cameras`` [(name, R, t)] cam_from_world and
    ``objects`` (arrays, listed as they are)."""
    _write_json(os.path.join(out, "labels.json"), {
        "$schema": "https://recon.invalid/labels.schema.json", "version": 1, "scenario": scenario,
        "images": labels_images, **(labels_extra or {}),
    })
    _write_json(os.path.join(out, "ground_truth.json"), {
        "K": K.tolist(),
        "distortion": None if k1 is None else {"model": "radial_k1_normalized", "k1": k1},
        "image_size": list(size),
        "pixel_convention": "OpenCV: the centre of the top-left pixel is (0, 0)",
        "cameras": [{"name": n, "cam_from_world_R": R.tolist(), "cam_from_world_t": t.tolist()} for n, R, t in cameras],
        **{k: np.asarray(v).tolist() for k, v in objects.items()},
    })


def _orbit_pose(target: np.ndarray, radius: float, az: float, el: float, shift: float = 0.0,
                roll: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """cam_from_world (R (3, 3), t (3,)) of a camera at azimuth ``az`` and elevation ``el``
    (radians) on a sphere of ``radius`` about ``target`` (3,), looking at target + (shift, 0, 0)."""
    C = target + radius * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    return look_at(C, target + np.array([shift, 0, 0]), roll=roll)


def _photograph(stage: "_Stage", path: str, K, R, t, objects: dict, size, k1: float, rng, jpeg: int, **view) -> list:
    """Render ``objects`` through (K, R, t) into the JPEG ``path``; returns their outlines."""
    img, polys = stage.view(K, R, t, objects, size, k1, rng, **view)
    cv2.imwrite(path, img, [cv2.IMWRITE_JPEG_QUALITY, jpeg])
    return polys


def make_block_box(out: str, size=(1600, 1200), views: int = 3, seed: int = 0, jpeg: int = 92, k1: float = -0.06) -> None:
    """The ``block_box`` scene (``affine``): ``views`` photos of a block and an affinely
    stretched box, with labels.json and ground_truth.json."""
    rng = np.random.default_rng(seed)
    K = _camera(size)
    block = CUBE * 0.30 + np.array([-0.45, -0.15, 0.0])
    B = np.diag([1.3, 1.2, 1.25])
    th = 0.3
    Rz = np.array([[np.cos(th), -np.sin(th), 0], [np.sin(th), np.cos(th), 0], [0, 0, 1]])
    A = np.eye(4)
    A[:3, :3] = Rz @ B
    A[:3, 3] = [0.25, 0.05, 0.0] - Rz @ B @ np.array([-0.45, -0.15, 0.0])
    box = block @ A[:3, :3].T + A[:3, 3]
    stage = _Stage(seed)
    target = np.array([0.0, 0.0, 0.15])
    img_dir = os.path.join(out, "images")
    os.makedirs(img_dir, exist_ok=True)
    poses, labels_images = [], []
    for v in range(views):
        R, t = _orbit_pose(target, 1.35, -np.pi / 2 + 0.6 + (v - (views - 1) / 2) * 0.35,
                           0.75 + 0.1 * ((v % 2) * 2 - 1), 0.05 * v, 0.08 * (v - 1))
        poses.append((R, t))
        name = f"view{v + 1:02d}.jpg"
        polys = _photograph(stage, os.path.join(img_dir, name), K, R, t, {"A": block, "B": box}, size, k1, rng, jpeg)
        labels_images.append({"name": name, "polygons": polys})
    _write_scene(out, "affine", labels_images, K, size, k1,
                 [(f"view{v + 1:02d}.jpg", R, t) for v, (R, t) in enumerate(poses)],
                 block_corners=block, box_corners=box, box_from_block=A)


def make_moving(out: str, size=(1600, 1200), cameras: int = 2, seed: int = 0, jpeg: int = 92,
                k1: float = -0.06, distance: float = 1.1, spread: float = 0.45) -> None:
    """The ``moving`` scene: ``cameras`` fixed cameras photograph a block, then the block after a
    rigid motion (turned about a tilted axis and moved: not a planar motion), in front of the
    same static table and wall. Writes ``images/before/camK.jpg``, ``images/after/camK.jpg``,
    labels.json (A outlined in the before images, B in the after images) and ground_truth.json.
    """
    rng = np.random.default_rng(seed)
    K = _camera(size)
    block = CUBE * 0.30 + np.array([-0.30, -0.20, 0.0])
    axis = np.array([0.3, -0.2, 1.0])
    axis /= np.linalg.norm(axis)
    th = -0.55
    Kx = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    Rm = np.eye(3) + np.sin(th) * Kx + (1 - np.cos(th)) * Kx @ Kx  # Rodrigues
    c = block.mean(0)
    motion = np.eye(4)
    motion[:3, :3] = Rm
    motion[:3, 3] = c + np.array([0.42, 0.12, 0.10]) - Rm @ c
    after = block @ Rm.T + motion[:3, 3]
    stage = _Stage(seed)
    # a static box with its own prints: more static planes than the table, as in a real room
    crate = CUBE * np.array([0.22, 0.18, 0.16]) + np.array([-0.62, 0.02, 0.0])
    props = {"crate": (crate, [texture(np.random.default_rng([seed, 50 + f])) for f in range(6)])}
    target = np.array([0.06, -0.04, 0.2])
    poses, labels_images = [], []
    for d in ("before", "after"):
        os.makedirs(os.path.join(out, "images", d), exist_ok=True)
    for v in range(cameras):
        R, t = _orbit_pose(target, distance, -np.pi / 2 + 0.35 + (v - (cameras - 1) / 2) * spread, 0.7 + 0.08 * v,
                           0.04 * v, 0.06 * (v - 0.5))
        poses.append((R, t))
        name = f"cam{v + 1}.jpg"
        for d, corners, g in (("before", block, "A"), ("after", after, "B")):
            polys = _photograph(stage, os.path.join(out, "images", d, name), K, R, t, {g: corners}, size, k1, rng,
                                jpeg, props=props)
            labels_images.append({"name": f"{d}/{name}", "polygons": polys})
    _write_scene(out, "moving", labels_images, K, size, k1,
                 [(f"before/cam{v + 1}.jpg", R, t) for v, (R, t) in enumerate(poses)],
                 block_corners=block, after_corners=after, after_from_before=motion, static_box_corners=crate)


#: the noise (px, per coordinate) on the drawn edges' end points of the vanishing scene
LINE_SIGMA_PX = 0.3


def make_vanishing(out: str, size=(1600, 1200), views: int = 3, seed: int = 0, jpeg: int = 92,
                   facade: bool = False, draw_lines: bool = True, k1: float = 0.0) -> None:
    """The ``vanishing`` scene: ``views`` photos of a printed box (a "building") on the table,
    seen corner-on so that its three edge directions converge. labels.json outlines the box (A)
    and, with ``draw_lines``, gives per image its visible edges grouped by direction (with
    ``LINE_SIGMA_PX`` of noise on the end points, said in ``line_sigma_px``), as a user would
    draw them; without, recon has to find the lines. ``facade``: the four walls carry windows
    and floor bands (:func:`facade_print`), lines along the directions as on a real building. ``k1``:
    the lens's radial distortion (0: none; the drawn end points are where the distorted image
    shows the corners).
    """
    rng = np.random.default_rng(seed)
    W, H = size
    K = _camera(size)
    building = CUBE * np.array([0.55, 0.40, 0.32]) + np.array([-0.27, -0.20, 0.0])
    stage = _Stage(seed)
    if facade:
        stage.prints = [facade_print(np.random.default_rng([seed, 50 + f])) if f >= 2 else p
                        for f, p in enumerate(stage.prints)]
    target = np.array([0.0, 0.0, 0.12])
    img_dir = os.path.join(out, "images")
    os.makedirs(img_dir, exist_ok=True)
    edges = {0: [(0, 1), (2, 3), (4, 5), (6, 7)], 1: [(0, 2), (1, 3), (4, 6), (5, 7)], 2: [(0, 4), (1, 5), (2, 6), (3, 7)]}
    poses, labels_images = [], []
    for v in range(views):
        R, t = _orbit_pose(target, 1.45, -np.pi / 2 + 0.75 + (v - (views - 1) / 2) * 0.3,
                           0.55 + 0.08 * ((v % 2) * 2 - 1), roll=0.05 * (v - 1))
        poses.append((R, t))
        name = f"view{v + 1:02d}.jpg"
        polys = _photograph(stage, os.path.join(img_dir, name), K, R, t, {"A": building}, size, k1, rng, jpeg)
        cam = -R.T @ t
        visible = set()
        for face in FACES:
            P = building[list(face)]
            if np.cross(P[1] - P[0], P[3] - P[0]) @ (cam - P.mean(0)) > 0:
                visible |= {tuple(sorted((face[k], face[(k + 1) % 4]))) for k in range(4)}
        lines = []
        for d in range(3):
            segs = []
            for a, b in edges[d]:
                if (a, b) not in visible:
                    continue
                x, _ = project(K, R, t, building[[a, b]])
                x = distort_points(x, K, k1) + rng.normal(0, LINE_SIGMA_PX, x.shape)
                if (x >= 1).all() and (x[:, 0] <= W - 2).all() and (x[:, 1] <= H - 2).all():
                    segs.append(np.round(x.reshape(-1), 2).tolist())
            lines.append(segs)
        labels_images.append({"name": name, "polygons": polys, **({"lines": lines} if draw_lines else {})})
    _write_scene(out, "vanishing", labels_images, K, size, k1 if k1 else None,
                 [(f"view{v + 1:02d}.jpg", R, t) for v, (R, t) in enumerate(poses)],
                 labels_extra={"line_sigma_px": LINE_SIGMA_PX} if draw_lines else None, building_corners=building)


def make_mirror(out: str, size=(1600, 1200), views: int = 5, seed: int = 0, jpeg: int = 92, k1: float = -0.06) -> None:
    """The ``mirror`` scene: a block and its mirror image in a vertical plane mirror (the image
    is drawn as an object behind the mirror's plane, with mirrored prints; the mirror's frame is
    left out). A is the block, B its image; A = reflection, a pure one, so the plane at infinity
    is searched in a 3-D eigenspace: four views or more."""
    rng = np.random.default_rng(seed)
    K = _camera(size)
    block = CUBE * 0.30 + np.array([-0.50, -0.10, 0.0])
    n = np.array([np.cos(0.25), np.sin(0.25), 0.0])  # the mirror plane n.x = d, vertical
    d = -0.02
    S = np.eye(3) - 2.0 * np.outer(n, n)
    A = np.eye(4)
    A[:3, :3], A[:3, 3] = S, 2.0 * d * n
    image = block @ S.T + A[:3, 3]
    stage = _Stage(seed)
    target = np.array([0.0, 0.05, 0.15])
    img_dir = os.path.join(out, "images")
    os.makedirs(img_dir, exist_ok=True)
    poses, labels_images = [], []
    for v in range(views):
        R, t = _orbit_pose(target, 1.4, -np.pi / 2 + 0.15 + (v - (views - 1) / 2) * 0.22,
                           0.7 + 0.12 * ((v % 2) * 2 - 1), 0.03 * v, 0.07 * (v - 1))
        poses.append((R, t))
        name = f"view{v + 1:02d}.jpg"
        polys = _photograph(stage, os.path.join(img_dir, name), K, R, t, {"A": block, "B": image}, size, k1, rng,
                            jpeg, mirrored=("B",))
        labels_images.append({"name": name, "polygons": polys})
    _write_scene(out, "mirror", labels_images, K, size, k1,
                 [(f"view{v + 1:02d}.jpg", R, t) for v, (R, t) in enumerate(poses)],
                 block_corners=block, image_corners=image, image_from_block=A)
