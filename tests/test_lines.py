"""Line segments and vanishing points found in the photos (``vanishing`` without drawn lines)."""

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from recon import ReconError
from recon.photos.lines import BEAM, Candidate, associate, rays_fundamental, vanishing_candidates
from recon.photos.pipeline import run
from recon.photos.segments import merge_collinear, refine_to_edges
from recon.photos.vanishing import direction_covariance, nominal_frame, vanishing_point_covariance

FACADE = Path(__file__).resolve().parents[1] / "sample_data" / "facade"

#: the rendered facade, 1600×1200, three views, general K, k1 = -0.06, lines found by recon;
#: the vanishing points come from lines undistorted with one λ about the image centre, which
#: leaves up to a pixel of the lens near the corners: the worst point is off by up to 0.6°
FOCAL_REL_TOL = 0.01
PRINCIPAL_POINT_TOL_PX = 15.0
K1_REL_TOL = 0.15
VANISHING_ANGLE_TOL_DEG = 0.6
VANISHING_ANGLE_MEDIAN_TOL_DEG = 0.2


def test_merge_joins_the_pieces_of_one_line_and_keeps_near_parallels_apart():
    # a line broken into four pieces (0.08 px of noise, as refined LSD pieces), and a parallel line 2 px beside it
    rng = np.random.default_rng(3)
    u = np.array([np.cos(0.3), np.sin(0.3)])
    n = np.array([-u[1], u[0]])
    pieces = [np.r_[t0 * u, t1 * u] + rng.normal(0, 0.08, 4) for t0, t1 in ((0, 40), (45, 90), (96, 150), (160, 200))]
    beside = np.r_[20 * u + 2 * n, 180 * u + 2 * n]
    merged = merge_collinear(np.array(pieces + [beside]), tol_px=0.6, max_angle_deg=2.0)
    assert len(merged) == 2
    longest = merged[0]
    assert abs(np.hypot(*(longest[2:] - longest[:2])) - 200) < 1.0
    assert abs(longest[:2] @ n) < 0.3 and abs(longest[2:] @ n) < 0.3


def test_refined_segments_lie_on_the_edge():
    # a dark/bright edge through (200, 150) at 20° (anti-aliased by a 4× supersampled render),
    # found by a segment 0.6 px off it and 0.3° turned: refined to within 0.05 px at both ends
    th = np.deg2rad(20.0)
    u, n = np.array([np.cos(th), np.sin(th)]), np.array([-np.sin(th), np.cos(th)])
    c = np.array([200.0, 150.0])
    ys, xs = np.mgrid[0:1200, 0:1600] / 4.0 - 0.375
    big = (((np.dstack([xs, ys]) - c) @ n) > 0).astype(np.float32)
    img = cv2.resize(big, (400, 300), interpolation=cv2.INTER_AREA)
    img = (60 + 140 * img + np.random.default_rng(0).normal(0, 2, img.shape)).clip(0, 255).astype(np.uint8)
    a, b = c - 80 * u, c + 80 * u
    rot = np.deg2rad(0.3)
    off = 0.6 * n + rot * 80 * n * np.array([[-1], [1]])
    seg = np.r_[a + off[0], b + off[1]]
    out = refine_to_edges(img, seg[None])[0]
    for p in (out[:2], out[2:]):
        assert abs((p - c) @ n) < 0.05


def _segments_towards(v, rng, count, noise=0.15):
    """``count`` segments (S, 4) inside an 800×600 image whose lines meet at v (2,)."""
    out = []
    for _ in range(count):
        a = rng.uniform([100, 100], [700, 500])
        d = (v - a) / np.linalg.norm(v - a)
        out.append(np.r_[a, a + rng.uniform(40, 120) * d] + rng.normal(0, noise, 4))
    return np.array(out)


def test_candidates_find_three_directions_among_clutter():
    rng = np.random.default_rng(11)
    truth = np.array([[-1500.0, 250.0], [2400.0, 180.0], [420.0, 3900.0]])
    # clutter: 40 texture edges as long as the true segments, any direction
    a = rng.uniform(100, 700, (40, 2))
    th = rng.uniform(0, np.pi, 40)
    clutter = np.c_[a, a + rng.uniform(40, 120, (40, 1)) * np.c_[np.cos(th), np.sin(th)]]
    seg = np.vstack([_segments_towards(v, rng, 25) for v in truth] + [clutter])
    found = [(h[:2] / h[2], m) for h, m, _ in vanishing_candidates(seg, tol_px=1.0, rng=np.random.default_rng(0))[:3]]
    for v in truth:
        # the nearest of the three strongest, within 4 σ of its covariance (its lines' noise)
        c = min(found, key=lambda c: np.linalg.norm(c[0] - v))
        e = c[0] - v
        C = vanishing_point_covariance(seg[c[1]], c[0], 0.15)
        assert np.sqrt(e @ np.linalg.solve(C, e)) < 4.0
        assert len(c[1]) >= 20  # most of its 25 segments, few of the clutter


def _candidate(v, seg, frame, score):
    """A Candidate at pixel v (2,) with the covariance of segments (S, 4) towards it (0.3 px)."""
    r = frame @ np.r_[v, 1.0]
    r /= np.linalg.norm(r)
    return Candidate(r, direction_covariance(seg, r, frame, 0.3), np.arange(len(seg)), score)


def _camera(R, t, K):
    return K @ np.c_[R, t]


def _fundamental(P1, P2):
    """x2ᵀ F x1 = 0 for cameras P1, P2 (3, 4)."""
    C = np.linalg.svd(P1)[2][-1]
    e2 = P2 @ C
    ex = np.array([[0, -e2[2], e2[1]], [e2[2], 0, -e2[0]], [-e2[1], e2[0], 0]])
    return ex @ P2 @ np.linalg.pinv(P1)


def test_association_matches_directions_across_images_whatever_their_order():
    # three cameras see three directions; each image lists its candidates in its own order,
    # with one false candidate; the chains join the images of one direction
    rng = np.random.default_rng(5)
    K = np.array([[800.0, 0, 400], [0, 800, 300], [0, 0, 1]])
    dirs = np.array([[1.0, 0, 0], [0, 1, 0], [0, 0, 1]])
    cams = []
    for az in (-0.4, 0.1, 0.35):
        R = cv2.Rodrigues(np.array([0.9, 0.3 + az, 0.2 + 0.3 * az]))[0]
        cams.append(_camera(R, np.array([0.1 * az, 0.0, 5.0]), K))
    F = {}
    for i in range(3):
        for j in range(3):
            if i != j:
                F[(i, j)] = _fundamental(cams[i], cams[j])
    orders = [[0, 1, 2], [2, 0, 1], [1, 2, 0]]
    frame = nominal_frame(np.array([400.0, 300.0]))
    candidates = []
    for m, P in enumerate(cams):
        cands = []
        for k in orders[m]:
            h = P @ np.r_[dirs[k], 0]
            v = h[:2] / h[2]
            seg = _segments_towards(v, rng, 12)
            cands.append(_candidate(v + rng.normal(0, 1, 2), seg, frame, 1000.0 - 10 * k))
        false = np.array([rng.uniform(-2000, 2000), rng.uniform(-2000, 2000)])
        cands.append(_candidate(false, _segments_towards(false, rng, 5), frame, 300.0))
        candidates.append(cands)
    chains = associate(candidates, rays_fundamental(F, frame)).chains
    assert len(chains) == 3
    for chain in chains:
        directions = {orders[m][c] for m, c in chain.items()}
        assert len(chain) == 3 and len(directions) == 1


def test_epipolar_geometry_from_the_projective_cameras_covers_every_pair():
    """F from a projective reconstruction's cameras (in its normalised frame) is, in pixels, the
    cameras' own F for every pair, also for two views that share no track (a pair's own F
    cannot be estimated there, and is far off where they share a few on one plane)."""
    from recon.photos.lines import fundamental_matrices

    K = np.array([[800.0, 0, 400], [0, 800, 300], [0, 0, 1]])
    cams = [_camera(cv2.Rodrigues(np.array([0.9, 0.3 + az, 0.2]))[0], np.array([az, 0.0, 5.0]), K)
            for az in (-0.6, 0.0, 0.6)]
    T = np.array([[0.004, 0, -1.6], [0, 0.004, -1.2], [0, 0, 1]])
    F = fundamental_matrices(np.zeros((3, 0, 2)), np.array([T @ P for P in cams]), T)
    assert len(F) == 6
    for (i, j), Fij in F.items():
        G = _fundamental(cams[i], cams[j])
        G = G / np.linalg.norm(G)
        assert min(np.abs(Fij - G).max(), np.abs(Fij + G).max()) < 1e-9


@pytest.fixture(scope="module")
def facade_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("facade") / "out"
    run(str(FACADE / "images"), str(FACADE / "labels.json"), str(out), colmap=False)
    return out


@pytest.fixture(scope="module")
def facade(facade_out):
    return json.loads((facade_out / "report.json").read_text())


def test_found_lines_give_k_and_the_vanishing_points(facade):
    g = facade["ground_truth"]["recon"]
    assert g["focal_rel_error"] < FOCAL_REL_TOL
    assert g["principal_point_error_px"] < PRINCIPAL_POINT_TOL_PX
    found = facade["diagnostics"]["detected_lines"]
    truth = json.loads((FACADE / "ground_truth.json").read_text())
    K = np.array(truth["K"])
    assert abs(facade["distortion"]["k1"] / truth["distortion"]["k1"] - 1) < K1_REL_TOL
    angles = []
    for cam in truth["cameras"]:
        R = np.array(cam["cam_from_world_R"])
        rays = (np.linalg.inv(K) @ np.c_[np.array(found["vanishing_points_px"][cam["name"]]), np.ones(3)].T).T
        for r, seg_count in zip(rays, found["segments"][cam["name"]]):
            if seg_count == 0:
                continue
            r /= np.linalg.norm(r)
            angles.append(np.degrees(np.arccos(min(np.max(np.abs(R.T @ r)), 1.0))))  # to the nearest axis
    assert len(angles) >= 7 and max(angles) < VANISHING_ANGLE_TOL_DEG
    assert np.median(angles) < VANISHING_ANGLE_MEDIAN_TOL_DEG
    assert found["covariance_scale"] >= 1.0 and found["sigma_px"] > 0


def test_found_lines_need_polygon_a_in_every_image(tmp_path):
    d = tmp_path / "f"
    shutil.copytree(FACADE / "images", d / "images")
    L = json.loads((FACADE / "labels.json").read_text())
    L["images"][1]["polygons"]["B"] = L["images"][1]["polygons"].pop("A")
    (d / "labels.json").write_text(json.dumps(L))
    with pytest.raises(ReconError) as e:
        run(str(d / "images"), str(d / "labels.json"), str(d / "out"), colmap=False)
    assert e.value.reason == "too_few_lines" and "polygon A" in e.value.message
    assert not (d / "out").exists()


def test_found_lines_are_in_the_report_in_the_labels_layout(facade, facade_out):
    from recon.photos.labels import parse_labels

    found = facade["diagnostics"]["detected_lines"]
    labels = json.loads((FACADE / "labels.json").read_text())
    for entry in labels["images"]:
        entry["lines"] = found["lines"][entry["name"]]
        assert [len(d) for d in entry["lines"]] == found["segments"][entry["name"]]
    parse_labels(labels)  # what the user can copy into labels.json to edit
    page = (facade_out / "report.html").read_text()
    assert page.count("(found by recon)") == len(labels["images"])


def test_association_is_a_beam_search_when_everything_agrees():
    # ten images of six candidates each and no epipolar geometry to tell them apart: every chain
    # is admissible (7¹⁰ of them); the beam search scores at most rounds × images × beam ×
    # candidates of them (a search that tried them all would score 2.8e8), and still returns
    # three disjoint chains, of the strongest candidates
    rng = np.random.default_rng(0)
    frame = nominal_frame(np.array([400.0, 300.0]))
    candidates = [[_candidate(rng.uniform(-3000, 3000, 2), _segments_towards(rng.uniform(-3000, 3000, 2), rng, 5),
                              frame, float(rng.uniform(100, 1000))) for _ in range(6)] for _ in range(10)]
    found = associate(candidates, {})
    assert 0 < found.scored <= 3 * 10 * BEAM * 6
    chains = found.chains
    assert len(chains) == 3 and all(len(c) == 10 for c in chains)
    for m in range(10):
        assert len({c[m] for c in chains}) == 3
        best3 = sorted(range(6), key=lambda k: -candidates[m][k].score)[:3]
        assert {c[m] for c in chains} == set(best3)  # the strongest candidates, one per chain


def test_ordinary_tracks_keep_off_the_corners():
    from recon.photos.vanishing import ordinary_tracks

    rng = np.random.default_rng(1)
    obs = np.stack([rng.uniform([0, 0], [800, 600], (200, 2)) for _ in range(3)])
    chosen = ordinary_tracks(obs, image_size=(800, 600))
    assert len(set(chosen.tolist())) == 4
    assert ((obs[:, chosen] >= [40, 30]) & (obs[:, chosen] <= [760, 570])).all()
    anywhere = ordinary_tracks(obs)
    assert not ((obs[:, anywhere] >= [40, 30]) & (obs[:, anywhere] <= [760, 570])).all()
