"""The dense stage: pair selection, rectification, fusion, the measure against the truth, and
`recon dense` end to end on the rendered scene (recon's own cameras), with its refusals."""

import json
import os
import shutil

import numpy as np
import pytest

from recon import ReconError
from recon.cli import build_parser, main

#: the issue's targets on a rendered scene, after the similarity alignment: median distance to
#: the true surface over the scene's extent, and the share of the objects' faces that two cameras
#: see within 1 % of the extent of a dense point
ACCURACY_REL = 0.005
COMPLETENESS = 0.80
#: SGBM's sub-pixel disparities on the JPEG renders: the median distance must not exceed the
#: depth error this much disparity makes (z² σ_d / (f B)), so a wrong lens or scale (errors of
#: centimetres) cannot hide inside the issue's looser 0.5 %
DISPARITY_SIGMA_PX = 0.5
#: float32 maps: photo pixels (up to ~1000) to ~1e-4 px; rows of a rectified pair to 1e-6 px
MAP_TOL_PX = 2e-3
ROW_TOL_PX = 1e-6


def _ring(n: int, step_deg: float, radius: float = 2.0, height: float = 0.8):
    """cam_from_world (n, 3, 3), (n, 3) of cameras on a circle about the origin, ``step_deg``
    apart, at ``height``, all looking at the origin."""
    from recon.photos.render import look_at

    Rs, ts = [], []
    for k in range(n):
        a = np.radians(step_deg * k)
        R, t = look_at(np.array([radius * np.cos(a), radius * np.sin(a), height]), np.zeros(3), 0.0)
        Rs.append(R)
        ts.append(t)
    return np.array(Rs), np.array(ts)


class TestViewPairs:
    def test_neighbours_with_a_cap_per_view(self):
        from recon.photos.view_pairs import select_pairs

        Rs, ts = _ring(8, 15.0)
        sel = select_pairs(Rs, ts, max_per_view=2)
        pairs = {tuple(p) for p in sel.pairs.tolist()}
        # 15° apart triangulates at about 15° (the preferred angle), 30° apart at the limit
        assert {(k, k + 1) for k in range(7)} <= pairs
        assert np.bincount(sel.pairs.ravel(), minlength=8).max() <= 2
        assert (sel.triangulation_deg >= 4).all() and (sel.triangulation_deg <= 30).all()

    def test_a_step_towards_the_scene_is_no_pair(self):
        from recon.photos.render import look_at
        from recon.photos.view_pairs import select_pairs

        poses = [look_at(np.array([0.0, -d, 0.5]), np.zeros(3), 0.0) for d in (3.0, 2.5, 2.0)]
        with pytest.raises(ReconError) as e:
            select_pairs(np.array([p[0] for p in poses]), np.array([p[1] for p in poses]))
        assert e.value.reason == "dense_no_pairs"


class TestRectification:
    @pytest.fixture
    def rect(self):
        from recon.photos.stereo import rectification

        Rs, ts = _ring(2, 18.0)
        Rs[1] = Rs[1] @ np.array([[1, 0, 0], [0, np.cos(0.2), -np.sin(0.2)], [0, np.sin(0.2), np.cos(0.2)]])
        K = np.array([[700.0, 0.3, 330.0], [0.0, 705.0, 236.0], [0.0, 0.0, 1.0]])
        dist = (-0.08, 0.01)
        return rectification(K, dist, (640, 480), ((Rs[0], ts[0]), (Rs[1], ts[1])), (0, 1)), K, dist, Rs, ts

    @staticmethod
    def _photo_pixel(K, dist, R, t, X):
        y = X @ R.T + t
        x = y[:, :2] / y[:, 2:]
        r2 = np.sum(x**2, axis=1, keepdims=True)
        xd = x * (1 + dist[0] * r2 + dist[1] * r2 * r2)
        return np.c_[K[0, 0] * xd[:, 0] + K[0, 1] * xd[:, 1] + K[0, 2], K[1, 1] * xd[:, 1] + K[1, 2]]

    def test_maps_follow_the_lens_and_the_rectified_cameras(self, rect):
        """Behind random pixels of either rectified image, at random depths: the maps hold the
        point's photo pixel (recon's lens, with K's skew). The rectified right camera is the left
        one moved along its rows by the baseline, its principal point ``disparity_offset`` to the
        left: the two share rows, and depth = focal_baseline / (disparity - offset)."""
        r, K, dist, Rs, ts = rect
        rng = np.random.default_rng(0)
        w, h = r.size
        B = r.focal_baseline / r.K[0, 0]
        K_right = r.K - np.array([[0, 0, r.disparity_offset], [0, 0, 0], [0, 0, 0]])
        for side, (Kr, shift, view) in enumerate(((r.K, 0.0, r.left), (K_right, B, r.right))):
            u, v = rng.integers(0, w, 300), rng.integers(0, h, 300)
            Z = rng.uniform(1.5, 3.0, 300)
            Y = np.c_[(u - Kr[0, 2]) / Kr[0, 0] * Z + shift, (v - Kr[1, 2]) / Kr[1, 1] * Z, Z]  # left rect frame
            X = (Y - r.t) @ r.R
            px = self._photo_pixel(K, dist, Rs[view], ts[view], X)
            in_photo = (px[:, 0] > 0) & (px[:, 0] < 639) & (px[:, 1] > 0) & (px[:, 1] < 479)
            assert in_photo.sum() > 50
            mapped = np.c_[r.maps[side][0][v, u], r.maps[side][1][v, u]]
            assert np.abs(mapped - px)[in_photo].max() < MAP_TOL_PX
        # one point in both: the same row, and its depth from the disparity
        Y = np.array([[0.1, -0.2, 2.2]])
        ul, vl = (Y[0, :2] / Y[0, 2]) * r.K[0, 0] + r.K[:2, 2]
        ur, vr = ((Y[0, :2] - [B, 0.0]) / Y[0, 2]) * r.K[0, 0] + K_right[:2, 2]
        assert abs(vl - vr) < ROW_TOL_PX
        assert r.focal_baseline / ((ul - ur) - r.disparity_offset) == pytest.approx(2.2)

    def test_the_right_view_is_on_the_positive_side(self, rect):
        r, *_ = rect
        assert r.focal_baseline > 0
        from recon.photos.stereo import rectification

        r, K, dist, Rs, ts = rect
        swapped = rectification(K, dist, (640, 480), ((Rs[1], ts[1]), (Rs[0], ts[0])), (1, 0))
        assert (swapped.left, swapped.right) == (r.left, r.right)


def _plane_map(K, R, t, size, plane_z=0.0):
    """DepthMap of camera (K, R, t) seeing the plane z = plane_z (world), size (w, h)."""
    from recon.photos.stereo import DepthMap

    w, h = size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1) @ R  # world
    C = -R.T @ t
    s = (plane_z - C[2]) / rays[..., 2]  # along the ray to the plane; depth = s (the ray's z is 1)
    depth = np.where(s > 0, s, np.nan).astype(np.float32)
    return DepthMap(depth, np.full((h, w, 3), 128, np.uint8), K, R, t, 0.3 * K[0, 0], (0, 1))


def test_fusion_keeps_what_two_maps_agree_on(tmp_path):
    """Three depth maps of a plane, one with a patch 10 % too deep: the patch is left out (no
    other map confirms it), the plane is kept, the normals face the cameras."""
    from dataclasses import replace

    from recon.photos.fusion import DepthMapStore, FusionSettings, fuse

    Rs, ts = _ring(3, 12.0, radius=2.0, height=1.5)
    K = np.array([[300.0, 0, 80], [0, 300.0, 60], [0, 0, 1]])
    store = DepthMapStore(str(tmp_path / "maps"))
    for m in range(3):
        dm = _plane_map(K, Rs[m], ts[m], (160, 120))
        if m == 2:
            depth = np.array(dm.depth)
            depth[40:80, 50:110] *= 1.10
            dm = replace(dm, depth=depth)
        store.add(dm)
    cloud = fuse(store, FusionSettings(voxel=0.01))
    assert len(cloud.points) > 1000
    # δz = z² δd / (f B) = 7 cm at one pixel of disparity and z ≈ 2.5: the patch's 25 cm are outside
    assert np.abs(cloud.points[:, 2]).max() < 0.02
    assert (cloud.normals[:, 2] > 0.99).all()  # the plane's normal, towards the cameras above it


def test_object_masks_fill_the_polygons():
    from recon.photos.dense import object_masks

    (m,) = object_masks({"a.jpg": {"A": [[10, 10], [50, 10], [50, 30], [10, 30]]}}, ["a.jpg"], (64, 48))
    assert m.shape == (48, 64) and int(m.sum()) == 41 * 21  # both edges filled
    with pytest.raises(ReconError) as e:
        object_masks({}, ["a.jpg"], (64, 48))
    assert e.value.reason == "dense_no_mask"


@pytest.fixture(scope="module")
def truth(scene):
    """The rendered scene's ground truth and its TrueScene."""
    from recon.photos.dense_truth import true_scene

    gt = json.loads((scene / "ground_truth.json").read_text())
    return gt, true_scene(gt)


def test_the_measure_of_the_true_surface_itself(truth):
    """The visible true surface itself: no distance, all of it complete. Its table part lifted
    by 1 % of the extent: a median distance of 1 % of the extent (the nearest surface is the
    table below), and the objects' faces not complete."""
    from recon.photos.dense_truth import dense_against_truth, visible_surface

    _, ts = truth
    surface = X, on, extent = visible_surface(ts)
    exact = dense_against_truth(X, ts, surface)
    assert exact["median_distance"] < 1e-6 and exact["completeness"] == 1.0 and exact["completeness_all"] == 1.0
    lifted = X[on == "table"] + np.array([0.0, 0.0, 0.01 * extent])  # above the table, nowhere near the rest
    far = dense_against_truth(lifted, ts, surface)
    assert far["median_distance"] == pytest.approx(0.01 * extent, rel=0.05)
    assert far["completeness"] < 0.2  # the objects' faces are not the table


@pytest.fixture(scope="module")
def dense_run(scene, report, tmp_path_factory):
    """`recon dense` on a copy of the rendered scene's `recon run` output (recon's own cameras):
    report.json and the output folder."""
    _, out = report
    out2 = tmp_path_factory.mktemp("dense") / "out"
    shutil.copytree(out, out2)
    assert main(["dense", str(scene), "--out", str(out2)]) == 0
    return json.loads((out2 / "report.json").read_text()), out2


def test_recon_dense_against_the_truth(dense_run, truth):
    rep, out = dense_run
    d = rep["dense"]
    assert {"num_points", "pairs", "seconds", "accuracy"} <= set(d)
    a = d["accuracy"]
    assert a["accuracy_rel"] <= ACCURACY_REL and a["completeness"] >= COMPLETENESS
    # the depth error of DISPARITY_SIGMA_PX at the scene's depth over the pairs' baseline
    gt, ts = truth
    C = -np.einsum("mji,mj->mi", ts.rotations, ts.translations)
    view = {c["name"]: m for m, c in enumerate(gt["cameras"])}
    base = np.median([np.linalg.norm(C[view[a]] - C[view[b]]) for a, b in d["pairs"]])
    z = np.median(np.linalg.norm(C, axis=1))
    f = ts.K[0, 0] * d["image_scale"]
    assert a["median_distance"] <= z * z * DISPARITY_SIGMA_PX / (f * base)


def test_dense_ply_opens_with_colours_and_normals_facing_the_cameras(dense_run):
    import open3d as o3d

    rep, out = dense_run
    pcd = o3d.io.read_point_cloud(str(out / "dense.ply"))
    assert len(pcd.points) == rep["dense"]["num_points"] and pcd.has_colors() and pcd.has_normals()
    P, n = np.asarray(pcd.points), np.asarray(pcd.normals)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-6)
    r = np.load(out / ".work" / "reconstruction.npz")
    C = -np.einsum("mji,mj->mi", r["rotations"], r["translations"])
    facing = np.einsum("nk,mnk->mn", n, C[:, None, :] - P[None]) > 0  # (M, N): camera m in front
    assert facing.any(axis=0).mean() > 0.99  # a surface is seen from the side its normal faces
    assert "dense points" in (out / "report.html").read_text()


def test_recon_dense_is_skipped_when_current(dense_run, scene, capsys):
    _, out = dense_run
    before = os.path.getmtime(out / "dense.ply")
    assert main(["dense", str(scene), "--out", str(out)]) == 0
    assert "dense: current, skipped" in capsys.readouterr().err
    assert os.path.getmtime(out / "dense.ply") == before


def test_a_scene_without_texture_is_refused(scene, report, tmp_path, capsys):
    """Plain photos (one grey, sensor noise) behind recon's cameras: refused with the reason,
    and no dense.ply, no summary, nothing half-written."""
    import cv2

    _, out = report
    d = tmp_path / "plain"
    shutil.copytree(scene / "images", d / "images")
    shutil.copy(scene / "labels.json", d / "labels.json")
    shutil.copytree(out, d / "out")
    rng = np.random.default_rng(0)
    for n in os.listdir(d / "images"):
        h, w = cv2.imread(str(d / "images" / n)).shape[:2]
        plain = np.clip(140 + rng.normal(0, 2.0, (h, w, 3)), 0, 255).astype(np.uint8)
        cv2.imwrite(str(d / "images" / n), plain, [cv2.IMWRITE_JPEG_QUALITY, 92])
    assert main(["dense", str(d)]) == 2
    assert "[dense_no_texture]" in capsys.readouterr().err
    assert not (d / "out" / "dense.ply").exists() and not (d / "out" / ".work" / "dense.json").exists()
    assert not [n for n in os.listdir(d / "out" / ".work") if n.startswith(("dense", "depth-maps"))]


def test_masks_keep_the_objects_only(scene, truth):
    """--dense-mask objects: with the labelled polygons as masks the points lie on the objects
    (within the polygons' 4 % margin, a little table shows round them)."""
    import cv2
    import open3d as o3d

    from recon.photos.dense import DenseOptions, dense_cloud, object_masks
    from recon.photos.dense_truth import BACKGROUND, _raycaster
    from recon.photos.labels import load_labels

    gt, ts = truth
    names = [c["name"] for c in gt["cameras"]]
    images = [cv2.imread(str(scene / "images" / n)) for n in names]
    masks = object_masks(load_labels(str(scene / "labels.json")).polygons, names, tuple(gt["image_size"]))
    cloud, _ = dense_cloud(images, ts.K, (ts.k1, 0.0), ts.rotations, ts.translations, masks,
                           options=DenseOptions(max_image_size=400))
    objects = {k: v for k, v in ts.quads.items() if k not in BACKGROUND}
    dist = _raycaster(objects).compute_distance(o3d.core.Tensor(cloud.points.astype(np.float32))).numpy()
    assert np.median(dist) < 0.002 and (dist < 0.02).mean() > 0.9


def test_run_takes_the_dense_flags():
    a = build_parser().parse_args(["run", "scene", "--dense", "--dense-mask", "objects", "--mesh"])
    assert a.dense and a.dense_mask == "objects" and a.mesh
