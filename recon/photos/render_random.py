"""Render a randomised scene (:class:`recon.photos.random_scenes.SceneSpec`) into a folder that
``recon run`` takes, with the drawing of :mod:`recon.photos.render`:

- ``images/``: JPEG photos through the scene's lens (off-centre principal point, radial
  distortion), with sensor noise; ``images/before/`` and ``images/after/`` for ``moving``;
- ``labels.json`` as a user would draw it: a rough outline of each object (its true outline
  with a margin of 8-20 px, a few corners clicked with 2 px of jitter), the visible edges for
  ``vanishing_lines`` (end points clicked to 0.5 px), nine clicked pairs on the top faces for
  ``issue_top_pairs``;
- ``ground_truth.json``: K, the distortion, the poses, the corners and B_from_A;
- ``scene.json``: what the scene is and the outcome recon must give (``SceneSpec.summary``).

The folder is written under a temporary name and moved into place, so a folder that exists is
complete.
"""

from __future__ import annotations

import json
import os
import shutil

import cv2
import numpy as np

from .labels import parse_labels
from .random_scenes import TOP, Box, SceneSpec, face_visibility, hull_px, visible_edges
from .render import FACES, distort_image, distort_points, draw_quad, facade_print, project, texture

#: in scene.json with the scene's digest: a change to how a scene is drawn or labelled bumps
#: it, so that the benchmark's cached renders are redone
RENDER_VERSION = 1

#: the end-point noise of drawn edges (px per coordinate): a user clicking corners zoomed in;
#: recon's default line_sigma_px, so labels.json need not say it
LINE_CLICK_PX = 0.5
#: a user's click on a manual pair's point (px per coordinate)
PAIR_CLICK_PX = 0.7


def render_scene(spec: SceneSpec, folder: str) -> None:
    """Write the scene ``spec`` into ``folder`` (replacing what is there)."""
    tmp = folder.rstrip("/") + ".tmp"
    shutil.rmtree(tmp, ignore_errors=True)
    rng = np.random.default_rng([spec.seed, 1])  # noise, outline jitter, clicks
    textures = _Textures(spec.seed)
    backdrop = _backdrop(spec.seed)
    moving = spec.scenario == "moving"
    entries, names = [], []
    for v, pose in enumerate(spec.poses):
        shots = ([("before", "A"), ("after", "B")] if moving else [(None, None)])
        for sub, who in shots:
            name = f"{sub}/cam{v + 1}.jpg" if moving else f"view{v + 1:02d}.jpg"
            shown = {who: spec.objects[who]} if moving else spec.objects
            img = _photo(spec, textures, backdrop, pose, list(spec.props) + list(shown.values()), rng)
            path = os.path.join(tmp, "images", name)
            os.makedirs(os.path.dirname(path), exist_ok=True)
            cv2.imwrite(path, img, [cv2.IMWRITE_JPEG_QUALITY, spec.jpeg])
            entry = {"name": name, "polygons": {k: user_outline(box.corners, spec, pose, rng).tolist()
                                                for k, box in shown.items()}}
            if spec.lines:
                entry["lines"] = _drawn_lines(spec, pose, rng)
            entries.append(entry)
        names.append(f"before/cam{v + 1}.jpg" if moving else f"view{v + 1:02d}.jpg")
    labels = {"$schema": "https://recon.invalid/labels.schema.json", "version": 1, "scenario": spec.scenario,
              "images": entries}
    if spec.manual_pairs:
        labels["pairs"] = _clicked_pairs(spec, names, rng)
    parse_labels(labels, {e["name"]: spec.size for e in entries})  # a generator bug, not recon's, if refused
    _write_json(os.path.join(tmp, "labels.json"), labels)
    _write_json(os.path.join(tmp, "ground_truth.json"), _ground_truth(spec, names))
    _write_json(os.path.join(tmp, "scene.json"), {**spec.summary(), "render_version": RENDER_VERSION})
    if os.path.isdir(folder):
        shutil.rmtree(folder)
    os.replace(tmp, folder)


class _Textures:
    """The scene's prints by name (``pK``, ``wK``, ``""``; see random_scenes.Box), made once."""

    def __init__(self, seed: int):
        self.seed = seed
        self.made: dict = {}

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self.made:
            if not name:  # a plain card: one light colour
                colour = np.random.default_rng([self.seed, 997]).integers(150, 220, 3)
                self.made[name] = np.full((64, 64, 3), colour, np.uint8)
            elif name[0] == "w":
                self.made[name] = facade_print(np.random.default_rng([self.seed, 50 + int(name[1:])]))
            else:
                self.made[name] = texture(np.random.default_rng([self.seed, int(name[1:])]))
        return self.made[name]


def _backdrop(seed: int) -> list:
    """The table (z = 0, 20 × 12.5 m) and the wall behind it (y = 2.5): [(origin (3,), u axis
    (3,), v axis (3,), texture, shade)], each plane spanned by origin + a u + b v for a, b in
    [0, 1]. A texture covers BACKDROP_TEXTURE_M, mirrored beyond."""
    table = (np.array([-10.0, -10.0, 0.0]), np.array([20.0, 0, 0]), np.array([0, 12.5, 0]))
    wall = (np.array([-12.0, 2.5, -0.5]), np.array([24.0, 0, 0]), np.array([0, 0, 8.0]))
    return [(*wall, _mosaic(seed, 98), 0.7), (*table, _mosaic(seed, 99), 0.9)]


def _mosaic(seed: int, which: int, n: int = 4) -> np.ndarray:
    """A (1024 n, 1024 n, 3) print of n × n independent 1024-px prints: over BACKDROP_TEXTURE_M
    a table with n² times the marks of render.py's, at n times its resolution (a table seen at
    a focal length of 1.4 image widths from 2 m is still sharp)."""
    tiles = [texture(np.random.default_rng([seed, which, k]), 1024) for k in range(n * n)]
    ground = _ground(tiles[0])
    for tile in tiles[1:]:  # one ground colour, so that the tiles' borders are not lines
        flat = tile.reshape(-1, 3)
        flat[np.all(flat == _ground(tile), axis=1)] = ground
    return np.vstack([np.hstack(tiles[r * n:(r + 1) * n]) for r in range(n)])


def _ground(tile: np.ndarray) -> np.ndarray:
    """The ground colour (3,) of a print: its commonest colour."""
    colours, counts = np.unique(tile.reshape(-1, 3)[::97], axis=0, return_counts=True)
    return colours[np.argmax(counts)]


#: metres of table or wall one texture covers (then it repeats, mirrored)
BACKDROP_TEXTURE_M = 8.0


def _draw_plane(canvas, depth, rays, R, t, origin, u, v, tex, shade) -> None:
    """Draw the textured rectangle origin + a u + b v (a, b in [0, 1]) where it is nearer than
    ``depth``: every pixel's ray (``rays``: its camera-frame direction (x, y, 1) as two (H, W)
    grids) met with the plane, in front of the camera only, and the texture sampled there. One
    remap per plane, and nothing to skip near the camera. With d = x, y, 1 the ray, a point of
    the plane at depth s is C + s R^T d, so s and a, b are ratios of linear forms in x, y."""
    x, y = rays
    C = -R.T @ t
    n = np.cross(u, v)

    def form(w):  # w . (R^T d) for every pixel's ray d
        m = (R @ w).astype(np.float32)
        return m[0] * x + m[1] * y + m[2]

    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.float32((origin - C) @ n) / form(n)  # the point's depth (camera z)
        a = (np.float32((C - origin) @ u) + s * form(u)) / np.float32(u @ u)
        b = (np.float32((C - origin) @ v) + s * form(v)) / np.float32(v @ v)
    hit = (s > 0.05) & (a >= 0) & (a <= 1) & (b >= 0) & (b <= 1) & (s < depth)
    scale = tex.shape[0] / BACKDROP_TEXTURE_M
    mx = np.where(hit, a * np.float32(np.linalg.norm(u) * scale), 0).astype(np.float32)
    my = np.where(hit, b * np.float32(np.linalg.norm(v) * scale), 0).astype(np.float32)
    img = cv2.remap(tex, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT_101)
    canvas[hit] = (img[hit] * np.float32(shade)).clip(0, 255).astype(np.uint8)
    depth[hit] = s[hit]


def _photo(spec: SceneSpec, textures: _Textures, backdrop: list, pose, boxes: list, rng) -> np.ndarray:
    """The photo (H, W, 3) uint8 BGR of ``boxes`` on the table from ``pose`` (R, t): drawn
    through the pinhole, then distorted, then noise."""
    W, H = spec.size
    R, t = pose
    canvas = np.full((H, W, 3), 90, np.uint8)
    depth = np.full((H, W), np.inf, np.float32)
    Kinv = np.linalg.inv(spec.K)
    px, py = np.meshgrid(np.arange(W, dtype=np.float32), np.arange(H, dtype=np.float32))
    rays = (np.float32(Kinv[0, 0]) * px + np.float32(Kinv[0, 1]) * py + np.float32(Kinv[0, 2]),
            np.float32(Kinv[1, 1]) * py + np.float32(Kinv[1, 2]))
    for origin, u, v, tex, shade in backdrop:
        _draw_plane(canvas, depth, rays, R, t, origin, u, v, tex, shade)
    # the boxes stand on the table in front of the wall: they hide the backdrop wherever they
    # are, and are drawn against one another only (draw_quad's depth is a face's mean depth)
    depth = np.full((H, W), np.inf)
    for box in boxes:
        _draw_box(canvas, depth, spec, textures, box, R, t)
    img = distort_image(canvas, spec.K, spec.k1)
    return np.clip(img + rng.normal(0, spec.noise, img.shape), 0, 255).astype(np.uint8)


def _draw_box(canvas, depth, spec: SceneSpec, textures: _Textures, box: Box, R, t) -> None:
    """The faces of ``box`` turned towards the camera, each shaded by the light."""
    H, W = canvas.shape[:2]
    seen = face_visibility(box, R, t, min_cos=0.0)
    for f, face in enumerate(FACES):
        if not seen[f]:
            continue
        P = box.corners[list(face)]
        n = np.cross(P[1] - P[0], P[3] - P[0]) * (-1.0 if box.mirrored else 1.0)
        x, z = project(spec.K, R, t, P)
        shade = 0.55 + 0.45 * max(0.0, float(n / np.linalg.norm(n) @ spec.light))
        draw_quad(canvas, depth, textures[box.prints[f]], x, np.full((H, W), z.mean()), shade)


def user_outline(corners: np.ndarray, spec: SceneSpec, pose, rng) -> np.ndarray:
    """A rough outline (V, 2) pixels of a box, as a user clicks one: a few corners of its true
    outline (convex, through the lens), pushed out by a margin of 8-20 px and clicked with 2 px
    of jitter (both in 1600-px-wide units), kept inside the image."""
    W, H = spec.size
    px = W / 1600.0
    hull = hull_px(corners, spec.K, *pose, spec.k1)
    poly = cv2.approxPolyDP(np.float32(hull), 3.0 * px, True)[:, 0, :].astype(float)
    if len(poly) < 3:
        poly = hull
    poly = _pushed_out(poly, rng.uniform(8.0, 20.0) * px) + rng.normal(0, 2.0 * px, poly.shape)
    return np.clip(poly, 0, [W - 1, H - 1]).round(1)


def _pushed_out(poly: np.ndarray, margin: float) -> np.ndarray:
    """The convex polygon (V, 2) with every edge moved ``margin`` outwards (each vertex along
    its bisector, the mitre capped at 3 margins)."""
    area2 = np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1])
    e = np.roll(poly, -1, axis=0) - poly  # edge k from vertex k to k + 1
    n = np.stack([e[:, 1], -e[:, 0]], axis=1) * np.sign(area2)  # outward for either winding
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    m = n + np.roll(n, 1, axis=0)  # the bisector at vertex k, of edges k - 1 and k
    scale = margin / np.maximum(np.sum(m * n, axis=1), 1e-9)
    step = m * np.minimum(scale, 3 * margin / np.maximum(np.linalg.norm(m, axis=1), 1e-9))[:, None]
    return poly + step


def _drawn_lines(spec: SceneSpec, pose, rng) -> list:
    """labels.json ``lines``: per direction the visible edges [x1, y1, x2, y2] (end points
    through the lens, clicked to LINE_CLICK_PX); a direction with fewer than two left empty
    (one segment makes no vanishing point)."""
    R, t = pose
    box = spec.objects["A"]
    out = []
    for d, edges in visible_edges(box, R, t, spec.K, spec.k1, spec.size).items():
        segs = []
        for i, j in edges:
            x = distort_points(project(spec.K, R, t, box.corners[[i, j]])[0], spec.K, spec.k1)
            segs.append(np.round(x.reshape(-1) + rng.normal(0, LINE_CLICK_PX, 4), 2).tolist())
        out.append(segs if len(segs) >= 2 else [])
    return out


def _clicked_pairs(spec: SceneSpec, names: list, rng) -> list:
    """``spec.manual_pairs`` pairs on A's top face and the face of B it maps to: a 3×3 grid of
    points clicked (PAIR_CLICK_PX) in every view that shows the face well."""
    a, b = spec.objects["A"], spec.objects["B"]
    P = a.corners[list(FACES[TOP])]
    grid = [(u, v) for v in (0.2, 0.5, 0.8) for u in (0.2, 0.5, 0.8)][: spec.manual_pairs]
    X = np.array([P[0] + u * (P[1] - P[0]) + v * (P[3] - P[0]) for u, v in grid])
    Y = X @ spec.b_from_a[:3, :3].T + spec.b_from_a[:3, 3]
    pairs = []
    for x3, y3 in zip(X, Y, strict=True):
        pair = {}
        for key, box, p3 in (("A", a, x3), ("B", b, y3)):
            clicks = {}
            for name, (R, t) in zip(names, spec.poses, strict=True):
                if face_visibility(box, R, t)[TOP]:
                    x = distort_points(project(spec.K, R, t, p3[None])[0], spec.K, spec.k1)[0]
                    clicks[name] = np.round(x + rng.normal(0, PAIR_CLICK_PX, 2), 2).tolist()
            pair[key] = clicks
        if len(pair["A"]) >= 2 and len(pair["B"]) >= 2:
            pairs.append(pair)
    return pairs


def _ground_truth(spec: SceneSpec, names: list) -> dict:
    out = {
        "K": spec.K.tolist(),
        "distortion": {"model": "radial_k1_normalized", "k1": spec.k1},
        "image_size": list(spec.size),
        "pixel_convention": "OpenCV: the centre of the top-left pixel is (0, 0)",
        "cameras": [{"name": n, "cam_from_world_R": R.tolist(), "cam_from_world_t": t.tolist()}
                    for n, (R, t) in zip(names, spec.poses, strict=True)],
        **{f"{k}_corners": box.corners.tolist() for k, box in spec.objects.items()},
        "props_corners": [p.corners.tolist() for p in spec.props],
    }
    if spec.b_from_a is not None:
        out["B_from_A"] = spec.b_from_a.tolist()
    return out


def _write_json(path: str, data: dict) -> None:
    with open(path, "w") as f:
        json.dump(data, f, indent=1)
