"""The ``moving`` scenario: fixed cameras photograph an object, then the object after it moved.

``images/before/`` and ``images/after/`` hold one photo per camera under the same file names.
Each camera is one view of the engine. The static scene is the same 3-D points before and after;
the object before (A, outlined in the before photos) and after (B, in the after photos) are
two point sets related by the rigid motion, a 3-D affine map like any other:

1. tracks are built within the before photos and within the after photos (verified matches
   between a before and an after photo are not scene tracks: they join A to B or a static point
   to itself);
2. an after track that lies within ``static_px`` of a before track in every camera that sees
   both is the same static point, and is merged into it;
3. A ↔ B pairs come from the pipeline's search (COLMAP's verified A ↔ B matches and descriptor
   matches between the outlines that fit one face homography), on the tracks of step 1.

A rough outline is enough: static points inside an outline are merged in step 2 and so take
no part in the pairs.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ReconError
from .colmap_db import Features
from .labels import Labels
from .tracks import build_tracks

log = logging.getLogger(__name__)

BEFORE, AFTER = "before", "after"

#: Level of the moved-plane test on photos (outline proposals, the split check). Matches in
#: photos are not Gaussian (MAGSAC keeps errors up to its threshold, SIFT's precision follows
#: the keypoint's scale): on the rendered moving scenes static planes reach p-values of 1e-10
#: where the moved object's faces are below 1e-30.
PROPOSAL_LEVEL = 1e-20


@dataclass(frozen=True)
class MovingScene:
    """observations (M, N, 2) pixels per camera (NaN unseen); pairs (P, 2) columns (i on A
    before, j on B after); static (N,) bool: points seen before and after in place;
    faces: lists of column indices on one plane each; keypoint (2M, N) keypoint of column n in
    photo k (before photos first), -1 where none."""

    observations: np.ndarray
    pairs: np.ndarray
    static: np.ndarray
    faces: list
    keypoint: np.ndarray


def photo_names(cameras: list[str]) -> list[str]:
    """The photos of ``cameras`` (file names), before ones first: ``before/NAME``, ``after/NAME``."""
    return [f"{BEFORE}/{c}" for c in cameras] + [f"{AFTER}/{c}" for c in cameras]


def moving_scene(features: Features, labels: Labels, *, static_px: float = 1.5) -> MovingScene:
    """Per-camera observations and A ↔ B pairs of a before/after scene.

    ``features`` holds the 2M photos in :func:`photo_names` order.
    """
    from .pairs import correspondences_from_polygons, drop_excluded, object_faces, split_cross_object_matches

    M2 = len(features.names)
    if M2 % 2 or M2 < 4:
        raise ReconError("bad_layout", "The moving scenario needs the same two or more photos in before/ and after/.")
    M = M2 // 2
    scene_features, cross = split_cross_object_matches(features, labels)
    within = {(i, j): m for (i, j), m in scene_features.matches.items() if (i < M) == (j < M)}
    tracks = build_tracks(replace(scene_features, matches=within))
    found = correspondences_from_polygons(replace(scene_features, matches=within), tracks, labels, cross_matches=cross,
                                          tracked_only=False)
    obs2 = tracks.observations
    N = obs2.shape[1]
    is_before = np.isfinite(obs2[:M, :, 0]).any(axis=0)
    obs = np.where(is_before[None, :, None], obs2[:M], obs2[M:])
    # static after tracks: the same pixels as one before track in every camera seeing both
    into = np.arange(N)
    from scipy.spatial import cKDTree

    after_cols = np.flatnonzero(~is_before)
    candidate = -np.ones(N, int)
    for m in range(M):
        before_seen = np.flatnonzero(is_before & np.isfinite(obs[m, :, 0]))
        after_seen = after_cols[np.isfinite(obs[m, after_cols, 0])]
        if not len(before_seen) or not len(after_seen):
            continue
        d, k = cKDTree(obs[m, before_seen]).query(obs[m, after_seen], distance_upper_bound=static_px)
        hit = np.isfinite(d) & (candidate[after_seen] < 0)
        candidate[after_seen[hit]] = before_seen[k[hit]]
    merged = 0
    for n in after_cols[candidate[after_cols] >= 0]:
        k = candidate[n]
        both = np.isfinite(obs[:, n, 0]) & np.isfinite(obs[:, k, 0])
        if np.all(np.linalg.norm(obs[both, n] - obs[both, k], axis=1) < static_px):
            into[n] = k
            merged += 1
    static = np.zeros(N, bool)
    static[into[into != np.arange(N)]] = True
    for n in np.flatnonzero(into != np.arange(N)):  # fill the cameras only the after track saw
        k = into[n]
        fill = np.isfinite(obs[:, n, 0]) & ~np.isfinite(obs[:, k, 0])
        obs[fill, k] = obs[fill, n]
    found = drop_excluded(found, obs2, features.names, labels.excluded)
    pairs = into[found.pairs] if len(found.pairs) else found.pairs.reshape(0, 2)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]  # a static point paired with itself
    pairs = pairs[~static[pairs[:, 0]] & ~static[pairs[:, 1]]]
    keep = np.flatnonzero(into == np.arange(N))
    new = -np.ones(N, int)
    new[keep] = np.arange(len(keep))
    faces = [np.unique(new[into[f]]) for f in
             object_faces(obs2, features.names, labels) + list(found.faces)]
    faces = [f[f >= 0] for f in faces]
    log.info("moving: %d tracks, %d static merged, %d A/B pairs", N, merged, len(pairs))
    return MovingScene(obs[:, keep], new[pairs].reshape(-1, 2), static[keep], [f for f in faces if len(f) >= 6],
                       tracks.keypoint[:, keep])


def moved_planes(scene: MovingScene, names: list, *, threshold: float = 3.0, min_points: int = 8,
                 max_planes: int = 4) -> dict:
    """Which planes moved between a before photo and an after photo, by WH02's rank-4 family
    (:func:`recon.homography.find_moving_planes`): a check of the static/moved split that the
    pixel test of :func:`moving_scene` makes.

    Between the before photo of camera a and the after photo of camera b, the homographies of
    the planes that stayed put lie in one family H_∞ + e aᵀ, and a plane that moved leaves it.
    Planes are found by sequential MAGSAC (``threshold`` px, ``min_points``, up to
    ``max_planes`` of each kind) among the static points and among the A ↔ B pairs (A in photo
    a, B in photo b), for the first camera pair (a, b), a != b, with two planes of each kind.
    The static ones seed the family (the object's planes form a family of their own, of the
    rigid body's motion, so the test alone could not say which group is the background), and
    the check is that the test, at :data:`PROPOSAL_LEVEL`, flags exactly the object's planes.

    Returns
    -------
    {"photos": [before name, after name], "planes": [{"kind": "static" | "object", "points",
    "moved", "p_value" (None: a seed not tested)}], "static_flagged", "object_flagged", "object_planes", "split_matches": bool};
    {"error": ...} when no camera pair shows two planes of each kind.
    """
    from .. import homography as hg

    obs = scene.observations
    M = obs.shape[0]
    candidates = ((a, b, *_planes_between(scene, a, b, threshold, min_points, max_planes))
                  for a in range(M) for b in range(M) if a != b)
    found = next((c for c in candidates if c[3].count("static") >= 2 and c[3].count("object") >= 2), None)
    if found is None:
        return {"error": "no camera pair shows two static and two object planes "
                f"({min_points}+ points each): the split was not checked"}
    a, b, planes, kinds = found
    test = hg.find_moving_planes([hg.thin(p) for p in planes], level=PROPOSAL_LEVEL,
                                 static=[k == "static" for k in kinds])
    moved = set(test.moved)
    static_idx = {n for n, k in enumerate(kinds) if k == "static"}
    object_idx = set(range(len(kinds))) - static_idx
    return {
        "photos": [f"{BEFORE}/{names[a]}", f"{AFTER}/{names[b]}"],
        "planes": [{"kind": k, "points": int(len(p[0])), "moved": n in moved,
                    "p_value": None if np.isnan(test.p_value[n]) else float(f"{test.p_value[n]:.3g}")}
                   for n, (k, p) in enumerate(zip(kinds, planes))],
        "static_flagged": len(moved & static_idx),
        "object_flagged": len(moved & object_idx),
        "object_planes": len(object_idx),
        "split_matches": moved == object_idx,
    }


def _planes_between(scene: MovingScene, a: int, b: int, threshold: float, min_points: int, max_planes: int):
    obs = scene.observations
    cols = np.flatnonzero(scene.static & np.isfinite(obs[a, :, 0]) & np.isfinite(obs[b, :, 0]))
    sources = [("static", obs[a, cols], obs[b, cols])]
    if len(scene.pairs):
        i, j = scene.pairs.T
        ok = np.isfinite(obs[a, i, 0]) & np.isfinite(obs[b, j, 0])
        sources.append(("object", obs[a, i[ok]], obs[b, j[ok]]))
    planes, kinds = [], []
    for kind, x1, x2 in sources:
        for inl in sequential_planes(x1, x2, threshold=threshold, min_points=min_points, max_planes=max_planes):
            planes.append((x1[inl], x2[inl]))
            kinds.append(kind)
    return planes, kinds


def sequential_planes(x1: np.ndarray, x2: np.ndarray, *, threshold: float = 3.0, min_points: int = 8,
                      max_planes: int = 4) -> list[np.ndarray]:
    """Index arrays of up to ``max_planes`` planes among matches x1 ↔ x2 (N, 2) px: OpenCV's
    MAGSAC homography (``threshold`` px) on the matches left, its inliers one plane, while it
    keeps ``min_points``."""
    import cv2

    left = np.arange(len(x1))
    out = []
    for _ in range(max_planes):
        if len(left) < min_points:
            break
        H, mask = cv2.findHomography(x1[left], x2[left], cv2.USAC_MAGSAC, threshold, maxIters=5000, confidence=0.999)
        if H is None or mask.sum() < min_points:
            break
        inl = mask.ravel().astype(bool)
        out.append(left[inl])
        left = left[~inl]
    return out


@dataclass(frozen=True)
class OutlineProposal:
    """recon's outline of the moved object, for photos the user left without one.

    polygons {photo name: {"A" | "B": (V, 2) px}}: the convex hull of the features on planes
    that left the static family, A in before photos, B in after photos; features {photo name:
    (K, 2) px} those features; camera_pairs: per (before photo, after photo) of two different
    cameras, what the test found (JSON-ready)."""

    polygons: dict
    features: dict
    camera_pairs: list


def propose_outlines(features: Features, *, ratio: float = 0.8, threshold: float = 1.0, min_points: int = 12,
                     max_planes: int = 10, static_px: float = 1.5, level: float = PROPOSAL_LEVEL,
                     rng=0) -> OutlineProposal:
    """Outline the moved object in every photo of a before/after scene, from the features alone.

    The features that moved are the object's: a keypoint of a before photo whose match in the
    same camera's after photo lies within ``static_px`` is in place. Between the before photo
    of camera a and the after photo of camera b (a != b) the static scene's planes map by
    homographies of one family H_∞ + e aᵀ (WH02 Prop. 5) and the object's faces, which moved,
    by homographies outside it. For each such pair: descriptor matches (Lowe's ``ratio``),
    planes among them (:func:`sequential_planes`, ``threshold`` px), the family fitted on the
    planes whose matches are mostly in place and WH02's test of the others
    (:func:`recon.homography.find_moving_planes` at ``level``); a plane it flags whose matches
    are mostly not in place is a face of the object, and its features in the two photos are
    the object's. Each photo's outline is the convex hull of its object features over every
    pair it is in.

    ``features`` holds the 2M photos in :func:`photo_names` order (M >= 2 cameras).
    """
    import cv2

    M = len(features.names) // 2
    planes_of = dict(threshold=threshold, min_points=min_points, max_planes=max_planes)
    found = {name: [] for name in features.names}
    in_place = [_in_place(features, m, M + m, ratio, static_px) for m in range(M)]
    camera_pairs = [_faces_in_one_camera(features, m, M + m, in_place[m], found, planes_of) for m in range(M)]
    camera_pairs += [_faces_across_cameras(features, a, M + b, in_place[a][0], in_place[b][1], found, planes_of,
                                           ratio=ratio, level=level, rng=rng)
                     for a in range(M) for b in range(M) if a != b]
    feats = {n: np.vstack(f) for n, f in found.items() if f}
    polygons = {n: {BEFORE_GROUP if n.startswith(f"{BEFORE}/") else AFTER_GROUP:
                    cv2.convexHull(np.float32(f))[:, 0, :].astype(float)} for n, f in feats.items() if len(f) >= 3}
    return OutlineProposal(polygons, feats, camera_pairs)


def _faces_in_one_camera(features: Features, before: int, after: int, in_place, found: dict, planes_of: dict) -> dict:
    """One camera's two photos: its static family is the identity, and a face of the object is
    a plane among the matches that moved. Appends the faces' features to ``found`` {photo:
    list of (K, 2)}; returns the diagnostics entry."""
    qa, qb, placed = in_place[2]
    x1, x2 = features.keypoints[before][qa], features.keypoints[after][qb]
    moved = np.flatnonzero(~placed)
    faces = sequential_planes(x1[moved], x2[moved], **planes_of)
    for f in faces:
        found[features.names[before]].append(x1[moved[f]])
        found[features.names[after]].append(x2[moved[f]])
    return {"photos": [features.names[before], features.names[after]], "matches": int(len(qa)),
            "in_place": int(placed.sum()), "test": "identity", "face_points": [int(len(f)) for f in faces]}


def _faces_across_cameras(features: Features, before: int, after: int, placed_before, placed_after, found: dict,
                          planes_of: dict, *, ratio: float, level: float, rng) -> dict:
    """The before photo of one camera and the after photo of another: the planes whose matches
    are mostly in place (``placed_before`` (K_b,), ``placed_after`` (K_a,) bool per keypoint)
    seed the static family, and a plane mostly not in place that WH02's test flags is a face
    (with fewer than 4 planes or 2 in place, every plane mostly not in place is). Appends the
    faces' features to ``found``; returns the diagnostics entry."""
    from .. import homography as hg
    from .descriptors import ratio_matches

    qa, qb = ratio_matches(np.float32(features.descriptors[before]), np.float32(features.descriptors[after]), ratio)
    x1, x2 = features.keypoints[before][qa], features.keypoints[after][qb]
    planes = sequential_planes(x1, x2, **planes_of)
    placed = np.array([np.mean(placed_before[qa[p]] | placed_after[qb[p]]) for p in planes])
    entry = {"photos": [features.names[before], features.names[after]], "matches": int(len(qa)),
             "plane_points": [int(len(p)) for p in planes], "in_place": placed.round(2).tolist()}
    try:
        test = hg.find_moving_planes([hg.thin((x1[p], x2[p])) for p in planes], level=level, static=placed >= 0.5,
                                     rng=rng)
        faces = [q for q in test.moved if placed[q] < 0.5]
        entry.update(test="static family", p_values=[None if np.isnan(p) else float(f"{p:.3g}") for p in test.p_value])
    except ReconError as e:  # the pixels alone
        faces = [q for q in range(len(planes)) if placed[q] < 0.5]
        entry.update(test="in place", why=e.message)
    entry["faces"] = faces
    for q in faces:
        found[features.names[before]].append(x1[planes[q]])
        found[features.names[after]].append(x2[planes[q]])
    return entry


def _in_place(features: Features, before: int, after: int, ratio: float, static_px: float):
    """The two photos of one camera: (before keypoints (K_b,) bool, after keypoints (K_a,) bool)
    matched within ``static_px`` (the static scene's), and (qa, qb, placed) the matches and
    which of them are so."""
    from .descriptors import ratio_matches

    qa, qb = ratio_matches(np.float32(features.descriptors[before]), np.float32(features.descriptors[after]), ratio)
    placed = np.linalg.norm(features.keypoints[before][qa] - features.keypoints[after][qb], axis=1) <= static_px
    out_b = np.zeros(len(features.keypoints[before]), bool)
    out_a = np.zeros(len(features.keypoints[after]), bool)
    out_b[qa[placed]] = True
    out_a[qb[placed]] = True
    return out_b, out_a, (qa, qb, placed)


#: the label groups of the object in before and after photos
BEFORE_GROUP, AFTER_GROUP = "A", "B"


def missing_outlines(labels: Labels, photos: list[str]) -> list[str]:
    """The photos (names, :func:`photo_names` order) without their object's polygon: A in a
    before photo, B in an after photo."""
    return [n for n in photos
            if (BEFORE_GROUP if n.startswith(f"{BEFORE}/") else AFTER_GROUP) not in labels.polygons.get(n, {})]


def with_proposed_outlines(labels: Labels, features: Features) -> tuple[Labels, dict | None]:
    """``labels`` with recon's proposal (:func:`propose_outlines`) for every photo the user left
    without the object's polygon, and the report's diagnostics entry (None when none was
    missing). Raises ``no_moved_object`` when a photo still has no outline."""
    missing = missing_outlines(labels, features.names)
    if not missing:
        return labels, None
    proposal = propose_outlines(features)
    still = [n for n in missing if n not in proposal.polygons]
    if still:
        raise ReconError("no_moved_object", f"No outline of the moved object in {', '.join(still[:3])}, and no plane "
                         "there left the static scene's family: outline the object in recon label.")
    polygons = {n: dict(p) for n, p in labels.polygons.items()}
    for n in missing:
        polygons.setdefault(n, {}).update(proposal.polygons[n])
    diag = {"photos": missing, "polygons": {n: proposal.polygons[n] for n in missing},
            "camera_pairs": proposal.camera_pairs}
    return replace(labels, polygons=polygons), _json_ready(diag)


def _json_ready(x):
    if isinstance(x, dict):
        return {k: _json_ready(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_ready(v) for v in x]
    if isinstance(x, np.ndarray):
        return np.round(x, 1).tolist()
    return x
