"""Tracks from verified pairwise matches (union-find), as the engine's observation array."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .colmap_db import Features


@dataclass(frozen=True)
class Tracks:
    """observations (M, N, 2) pixels, NaN where not seen; keypoint (M, N) int index of the
    keypoint of track n in view m (-1 if none)."""

    observations: np.ndarray
    keypoint: np.ndarray

    def views_per_track(self) -> np.ndarray:
        return (self.keypoint >= 0).sum(axis=0)


def build_tracks(features: Features, min_views: int = 2) -> Tracks:
    """Union-find over verified matches; tracks with two keypoints in one image are dropped."""
    M = len(features.names)
    offsets = np.cumsum([0] + [len(k) for k in features.keypoints])
    parent = np.arange(offsets[-1])

    def find(x):
        root = x
        while parent[root] != root:
            root = parent[root]
        while parent[x] != root:
            parent[x], x = root, parent[x]
        return root

    for (i, j), m in features.matches.items():
        for a, b in zip(offsets[i] + m[:, 0], offsets[j] + m[:, 1], strict=True):
            ra, rb = find(a), find(b)
            if ra != rb:
                parent[max(ra, rb)] = min(ra, rb)
    roots = np.array([find(x) for x in range(offsets[-1])])
    view_of = np.repeat(np.arange(M), np.diff(offsets))
    local = np.arange(offsets[-1]) - offsets[view_of]
    uniq, track_of = np.unique(roots, return_inverse=True)
    counts = np.zeros((len(uniq), M), int)
    np.add.at(counts, (track_of, view_of), 1)
    good = (counts.max(axis=1) == 1) & ((counts > 0).sum(axis=1) >= min_views)
    new_id = -np.ones(len(uniq), int)
    new_id[good] = np.arange(good.sum())
    N = int(good.sum())
    keypoint = -np.ones((M, N), int)
    obs = np.full((M, N, 2), np.nan)
    t = new_id[track_of]
    sel = t >= 0
    keypoint[view_of[sel], t[sel]] = local[sel]
    for m in range(M):
        seen = keypoint[m] >= 0
        obs[m, seen] = features.keypoints[m][keypoint[m, seen]]
    return Tracks(obs, keypoint)
