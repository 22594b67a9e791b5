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
    The object's planes form a family of their own (a rigid body seen by camera a and by
    camera b moved with it), so the search returns the two rigid groups and cannot say which
    one is the background; the check is that its split is the pixel test's split. Planes are
    found by sequential MAGSAC (``threshold`` px, ``min_points``, up to ``max_planes`` of each
    kind) among the static points and among the A ↔ B pairs (A in photo a, B in photo b), for
    the first camera pair (a, b), a != b, with two planes of each kind.

    Returns
    -------
    {"photos": [before name, after name], "planes": [{"kind": "static" | "object", "points",
    "moved"}], "static_flagged", "object_flagged", "object_planes", "split_matches": bool};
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
    moved = set(hg.find_moving_planes(planes, threshold=threshold))
    static_idx = {n for n, k in enumerate(kinds) if k == "static"}
    object_idx = set(range(len(kinds))) - static_idx
    return {
        "photos": [f"{BEFORE}/{names[a]}", f"{AFTER}/{names[b]}"],
        "planes": [{"kind": k, "points": int(len(p[0])), "moved": n in moved}
                   for n, (k, p) in enumerate(zip(kinds, planes))],
        "static_flagged": len(moved & static_idx),
        "object_flagged": len(moved & object_idx),
        "object_planes": len(object_idx),
        "split_matches": moved in (static_idx, object_idx),
    }


def _planes_between(scene: MovingScene, a: int, b: int, threshold: float, min_points: int, max_planes: int):
    import cv2

    obs = scene.observations
    cols = np.flatnonzero(scene.static & np.isfinite(obs[a, :, 0]) & np.isfinite(obs[b, :, 0]))
    sources = [("static", obs[a, cols], obs[b, cols])]
    if len(scene.pairs):
        i, j = scene.pairs.T
        ok = np.isfinite(obs[a, i, 0]) & np.isfinite(obs[b, j, 0])
        sources.append(("object", obs[a, i[ok]], obs[b, j[ok]]))
    planes, kinds = [], []
    for kind, x1, x2 in sources:
        left = np.arange(len(x1))
        for _ in range(max_planes):
            if len(left) < min_points:
                break
            H, mask = cv2.findHomography(x1[left], x2[left], cv2.USAC_MAGSAC, threshold, maxIters=5000,
                                         confidence=0.999)
            if H is None or mask.sum() < min_points:
                break
            inl = mask.ravel().astype(bool)
            planes.append((x1[left[inl]], x2[left[inl]]))
            kinds.append(kind)
            left = left[~inl]
    return planes, kinds
