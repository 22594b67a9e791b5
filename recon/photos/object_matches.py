"""Matches inside each labelled object between views, where a copy of the object hides them.

Two copies of one product carry the same print. COLMAP matches each feature of A in one photo
against all features of the other photo, and A's copy on B is as close a match as A itself:
Lowe's ratio test then rejects both (the nearest and the second nearest are the same print), or
keeps the one on B, which :func:`recon.photos.pairs.split_cross_object_matches` later removes as
no scene correspondence. Either way A's own tracks are lost, most of all when B is a near copy
(a small turn, any scale: SIFT is scale invariant). On a randomised similar scene (B 1.46 times
A, turned 15°) 415 of A's 495 tracks joined A to B, and after the split A kept 116 tracks on
too few faces to pair.

Matching A's features against A's alone (and B's against B's) between two views removes the
copy from the ratio test. The matches are then kept only on the epipolar geometry of the view
pair, fitted to the scene's own verified matches, so that a print repeated on two faces of one
object cannot join them.
"""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np

from ..projective import sampson_distance
from .colmap_db import Features
from .descriptors import mutual_ratio_matches
from .labels import Labels
from .pairs import inside
from .parallel import thread_map

__all__ = ["with_object_matches"]

#: Lowe's ratio inside one object's polygon (COLMAP's default over the whole image is 0.8)
RATIO = 0.8
#: epipolar inlier distance (px), COLMAP's two-view verification's max_error
EPIPOLAR_PX = 4.0
#: verified matches of a view pair needed to fit its epipolar geometry
MIN_SCENE_MATCHES = 30


def with_object_matches(features: Features, labels: Labels, *, ratio: float = RATIO,
                        epipolar_px: float = EPIPOLAR_PX, min_scene_matches: int = MIN_SCENE_MATCHES,
                        workers: int | None = None) -> Features:
    """``features`` with matches added inside each object's polygon, view pair by view pair.

    For every view pair (i, j) with ``min_scene_matches`` verified matches (those of the scene:
    run :func:`~recon.photos.pairs.split_cross_object_matches` first), its fundamental matrix is
    fitted to them (MAGSAC); the keypoints inside A's polygon in i are matched against those
    inside A's polygon in j (ratio test ``ratio``, both ways), likewise for B, and a match is
    kept when it lies within ``epipolar_px`` of the epipolar geometry and neither keypoint has a
    verified match in that pair already. An A keypoint is never matched to a B keypoint.

    Returns
    -------
    Features with ``matches`` {(i, j): (L', 2)}, L' ≥ L, the added matches after the verified ones.
    The view pairs are matched on ``workers`` threads (default one per core), each independent
    of the others.
    """
    def pair(item):
        (i, j), mt = item
        if len(mt) < min_scene_matches:
            return mt
        xi, xj = features.keypoints[i], features.keypoints[j]
        F, _ = cv2.findFundamentalMat(xi[mt[:, 0]].astype(np.float64), xj[mt[:, 1]].astype(np.float64),
                                      cv2.USAC_MAGSAC, 1.0, 0.9999, 10000)
        if F is None or F.shape != (3, 3):
            return mt
        added = [_object_matches(features, labels, i, j, g, ratio) for g in ("A", "B")]
        new = np.vstack(added)
        new = new[sampson_distance(F, xi[new[:, 0]], xj[new[:, 1]]) < epipolar_px]
        new = new[~np.isin(new[:, 0], mt[:, 0]) & ~np.isin(new[:, 1], mt[:, 1])]
        return np.vstack([mt, new]).astype(mt.dtype)

    items = list(features.matches.items())
    return replace(features, matches={key: mt for (key, _), mt in zip(items, thread_map(pair, items, workers))})


def _object_matches(features: Features, labels: Labels, i: int, j: int, group: str, ratio: float) -> np.ndarray:
    """(L, 2) keypoint indices (in view i, in view j) inside ``group``'s polygon in both views
    that are each other's ratio-test match (both ways)."""
    pi = labels.polygons.get(features.names[i], {}).get(group)
    pj = labels.polygons.get(features.names[j], {}).get(group)
    if pi is None or pj is None:
        return np.zeros((0, 2), int)
    ki = np.flatnonzero(inside(pi, features.keypoints[i]))
    kj = np.flatnonzero(inside(pj, features.keypoints[j]))
    di = features.descriptors[i][ki].astype(np.float32)
    dj = features.descriptors[j][kj].astype(np.float32)
    qa, qb = mutual_ratio_matches(di, dj, ratio)
    return np.c_[ki[qa], kj[qb]].astype(int).reshape(-1, 2)
