"""Descriptor matching shared by the A/B pair searches (:mod:`recon.photos.pairs`,
:mod:`recon.photos.symmetry`)."""

from __future__ import annotations

import cv2
import numpy as np


def ratio_matches(da: np.ndarray, db: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours of descriptors da (K, D) among db (L, D) that pass Lowe's ratio test
    (exact: OpenCV's brute-force L2 matcher, deterministic where FLANN is not).

    Returns
    -------
    (qa, qb) int arrays (P,): da[qa[k]] matches db[qb[k]].
    """
    if len(db) < 2 or not len(da):
        return np.zeros(0, int), np.zeros(0, int)
    good = [m[0] for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
            if len(m) == 2 and m[0].distance <= ratio * m[1].distance]
    return np.array([g.queryIdx for g in good], int), np.array([g.trainIdx for g in good], int)
