"""Descriptor matching shared by the A/B pair searches (:mod:`recon.photos.pairs`,
:mod:`recon.photos.symmetry`)."""

from __future__ import annotations

import cv2
import numpy as np

#: query rows whose distances are held at once: a block of (rows, L) float32, 2.5 MB at L = 5000,
#: stays in the cache for the reductions that follow its product (2048 rows, 40 MB, read each pass
#: from memory: 1.6-1.9x the time on real SIFT)
BLOCK_ROWS = 128
#: largest entry of an integer descriptor for which float32 holds every squared distance exactly
#: (2 D · 255² < 2²⁴ at D = 128: COLMAP's uint8 SIFT)
_EXACT_MAX = 255


def ratio_matches(da: np.ndarray, db: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest neighbours of descriptors da (K, D) among db (L, D) that pass Lowe's ratio test
    (exact and deterministic, as OpenCV's brute-force L2 matcher, where FLANN is not).

    Integer-valued descriptors (COLMAP's uint8 SIFT, D <= 128) are matched by
    :func:`_integer_ratio_matches`, the same matches as OpenCV's matcher from one matrix product
    per block of rows; any others by OpenCV's ``BFMatcher.knnMatch``.

    Returns
    -------
    (qa, qb) int arrays (P,): da[qa[k]] matches db[qb[k]].
    """
    if len(db) < 2 or not len(da):
        return np.zeros(0, int), np.zeros(0, int)
    if _exact_in_float32(da) and _exact_in_float32(db):
        return _integer_ratio_matches(np.float32(da), np.float32(db), ratio)
    good = [m[0] for m in cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=2)
            if len(m) == 2 and m[0].distance <= ratio * m[1].distance]
    return np.array([g.queryIdx for g in good], int), np.array([g.trainIdx for g in good], int)


def _exact_in_float32(d: np.ndarray) -> bool:
    """Whether descriptors d (K, D) are integers in [0, 255] with D <= 128: every squared
    distance, dot product and sum of them is then an integer below 2²⁴, exact in float32."""
    return d.shape[1] <= 128 and bool(np.all((d >= 0) & (d <= _EXACT_MAX) & (d == np.round(d))))


def mutual_ratio_matches(da: np.ndarray, db: np.ndarray, ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """The matches of :func:`ratio_matches` both ways that agree: da[qa[k]]'s ratio-test match
    is db[qb[k]] and db[qb[k]]'s is da[qa[k]] -> (qa, qb) int arrays (P,), in qa's order.

    Integer-valued descriptors take both directions from one set of distances."""
    if len(db) < 2 or len(da) < 2:
        return np.zeros(0, int), np.zeros(0, int)
    if not (_exact_in_float32(da) and _exact_in_float32(db)):
        qa, qb = ratio_matches(da, db, ratio)
        ra, rb = ratio_matches(db, da, ratio)
        back = dict(zip(ra.tolist(), rb.tolist()))
        mutual = np.array([back.get(b) == a for a, b in zip(qa.tolist(), qb.tolist())], bool)
        return qa[mutual], qb[mutual]
    (qa, qb), (ra, rb) = _integer_ratio_matches(np.float32(da), np.float32(db), ratio, both=True)
    back = np.full(len(db), -1)
    back[ra] = rb
    mutual = back[qb] == qa
    return qa[mutual], qb[mutual]


def _integer_ratio_matches(da: np.ndarray, db: np.ndarray, ratio: float, *, both: bool = False):
    """:func:`ratio_matches` of integer-valued float32 descriptors da (K, D), db (L, D), L >= 2
    -> (qa, qb); with ``both`` (K >= 2 too) also db's matches among da, ((qa, qb), (rb, ra)).

    The squared distances |a|² + |b|² - 2 a·b are one matrix product (BLAS) per block of
    ``BLOCK_ROWS`` rows, of [-2a, |a|², 1] and [b, 1, |b|²]: every partial sum of it is an
    integer below 2²⁴ (see :func:`_exact_in_float32`), so they are exact, the ones OpenCV's
    matcher sums (it measures each pair in a loop of its own, several times slower). As it
    does, the nearest is the first of equal distances, the second nearest the smallest of the
    others, distances are float32 square roots, and a match is kept when the nearest is within
    ``ratio`` (a double) of the second. Distances are ranked squared when none can reach 2²²
    (the float32 root then maps no two of them to one value: SIFT's descriptors, scaled to a
    norm of 512, stay far below), and by their roots otherwise, as OpenCV ranks them.
    """
    na_all = np.einsum("kd,kd->k", da, da)
    nb = np.einsum("ld,ld->l", db, db)
    rooted = (np.sqrt(na_all.max()) + np.sqrt(nb.max())) ** 2 >= 2.0**22
    B = np.hstack([db, np.ones((len(db), 1), np.float32), nb[:, None]])
    rows_q, rows_t = [], []
    col = None  # db's running (nearest row, its distance, the second distance) over the blocks
    for start in range(0, len(da), BLOCK_ROWS):
        a = da[start:start + BLOCK_ROWS]
        na = na_all[start:start + BLOCK_ROWS, None]
        d = np.hstack([-2.0 * a, na, np.ones_like(na)]) @ B.T
        if rooted:
            np.sqrt(d, out=d)
        first, nearest, second = _two_nearest(d)
        keep = _passes(nearest, second, ratio, rooted)
        rows_q.append(start + np.flatnonzero(keep))
        rows_t.append(first[keep])
        if both:
            d[np.arange(len(a)), first] = nearest  # _two_nearest left inf there
            col = _merged(col, start, *_two_nearest_columns(d))
    out = (np.concatenate(rows_q).astype(int), np.concatenate(rows_t).astype(int))
    if not both:
        return out
    first, nearest, second = col
    keep = _passes(nearest, second, ratio, rooted)
    return out, (np.flatnonzero(keep), first[keep].astype(int))


def _two_nearest(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per row of d (R, C), C >= 2: the first column of the least entry, that entry, and the
    least of the others; d's entries at those first columns are left inf."""
    rows = np.arange(len(d))
    first = np.argmin(d, axis=1)
    nearest = d[rows, first]
    d[rows, first] = np.inf
    return first, nearest, d.min(axis=1)


def _two_nearest_columns(d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`_two_nearest` of the columns of d (R, C), R < 2²⁴: by reductions down the columns
    (an argmin down them walks the memory across, several times slower); the first row of the
    least entry is the least row index where the entry equals it (exact in float32)."""
    nearest = d.min(axis=0)
    index = np.arange(len(d), dtype=np.float32)[:, None]
    first = np.where(d == nearest, index, np.float32(np.inf)).min(axis=0).astype(int)
    d[first, np.arange(d.shape[1])] = np.inf
    return first, nearest, d.min(axis=0)


def _merged(col, start: int, first, nearest, second):
    """The running (first, nearest, second) of each column over earlier blocks of rows, ``col``
    (None before the first), with those of the block starting at row ``start``: the earlier
    rows win ties, as the first of equal distances does."""
    if col is None:
        return start + first, nearest, second
    f0, n0, s0 = col
    old = n0 <= nearest
    return (np.where(old, f0, start + first), np.where(old, n0, nearest),
            np.where(old, np.minimum(s0, nearest), np.minimum(n0, second)))


def _passes(nearest: np.ndarray, second: np.ndarray, ratio: float, rooted: bool) -> np.ndarray:
    """Lowe's test on the float32 distances (the roots of ``nearest`` and ``second`` unless
    ``rooted`` already), compared in double as OpenCV's DMatch distances are."""
    near, sec = (np.float32(v) if rooted else np.sqrt(np.float32(v)) for v in (nearest, second))
    return near.astype(np.float64) <= ratio * sec.astype(np.float64)
