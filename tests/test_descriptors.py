"""Descriptor matching (recon.photos.descriptors): the matrix-product matcher of integer
descriptors gives OpenCV's brute-force matches exactly, ties and several blocks included."""

import cv2
import numpy as np
import pytest

from recon.photos import descriptors
from recon.photos.descriptors import mutual_ratio_matches, ratio_matches


def _opencv(da, db, ratio):
    """The reference: OpenCV's BFMatcher (L2) with Lowe's test, as ratio_matches was written."""
    good = [m[0] for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
            if len(m) == 2 and m[0].distance <= ratio * m[1].distance]
    return np.array([g.queryIdx for g in good], int), np.array([g.trainIdx for g in good], int)


def _opencv_mutual(da, db, ratio):
    qa, qb = _opencv(da, db, ratio)
    ra, rb = _opencv(db, da, ratio)
    back = dict(zip(ra.tolist(), rb.tolist()))
    keep = np.array([back.get(b) == a for a, b in zip(qa.tolist(), qb.tolist())], bool)
    return qa[keep], qb[keep]


def _sift_like(rng, n, near=None):
    """n uint8 descriptors of norm about 512 (COLMAP's SIFT), or noisy copies of ``near``'s
    rows (matches to be found), as float32."""
    if near is None:
        d = rng.gamma(0.6, 1.0, (n, 128))
        d = d / np.linalg.norm(d, axis=1, keepdims=True) * 512
    else:
        d = near[rng.integers(0, len(near), n)] + rng.normal(0, 8, (n, 128))
    return np.float32(np.clip(np.round(d), 0, 255))


def _cases():
    rng = np.random.default_rng(3)
    a = _sift_like(rng, 700)
    b = np.vstack([_sift_like(rng, 400, near=a), _sift_like(rng, 300)])
    dup = np.vstack([a[:50], a[:50], b[:200]])  # equal distances: the first of them is the nearest
    wide = np.float32(rng.integers(0, 256, (300, 128)))  # squared distances past 2²²: ranked by roots
    return [(a, b), (b, a), (dup, a), (a, dup), (wide, np.vstack([wide[:100], wide[::-1]])), (a[:1], b[:2])]


@pytest.mark.parametrize("block", [2048, 64])  # one block, and many merged column by column
@pytest.mark.parametrize("case", range(6))
def test_integer_descriptors_match_as_opencv(case, block, monkeypatch):
    monkeypatch.setattr(descriptors, "BLOCK_ROWS", block)
    da, db = _cases()[case]
    for ratio in (0.6, 0.8, 0.95):
        for ours, reference in ((ratio_matches(da, db, ratio), _opencv(da, db, ratio)),
                                (mutual_ratio_matches(da, db, ratio), _opencv_mutual(da, db, ratio))):
            assert np.array_equal(ours[0], reference[0]) and np.array_equal(ours[1], reference[1])


def test_the_cases_exercise_ties_and_real_matches():
    """The cases above are not vacuous: matches are found, and the duplicated rows tie."""
    a, b = _cases()[0]
    assert len(ratio_matches(a, b, 0.8)[0]) > 200  # most of the 400 noisy copies
    dup, _ = _cases()[2]
    near = np.float32(np.clip(a[:50] + 1, 0, 255))  # as near to both copies of its row in dup
    assert len(ratio_matches(near, dup, 0.8)[0]) == 0  # a tie fails Lowe's test
    assert len(ratio_matches(near, dup[50:], 0.8)[0]) == 50  # one copy: every one matches


def test_other_descriptors_go_to_opencv():
    rng = np.random.default_rng(4)
    da, db = np.float32(rng.normal(size=(80, 64))), np.float32(rng.normal(size=(90, 64)))
    got, want = ratio_matches(da, db, 0.9), _opencv(da, db, 0.9)
    assert np.array_equal(got[0], want[0]) and np.array_equal(got[1], want[1])
