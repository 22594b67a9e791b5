"""Mirror pairs on a bilaterally symmetric object, guided by its symmetry in each image.

A facade symmetric about a vertical plane repeats its windows: a descriptor of one window
matches every window of the row, and Lowe's ratio test throws most true mirror matches away.
The symmetry itself tells which window is the mirror of which. In one image, the mirror pairs
x ↔ x' of points on a plane perpendicular to the symmetry plane are related by a **harmonic
homology** (an involution, H² ≃ I)

    H = I − 2 v lᵀ / (vᵀ l),

with centre v the vanishing point of the plane's normal direction (the lines x x' meet there)
and axis l the image of the plane's line of symmetry. Two pairs fix it (v from the two lines,
one axis point per pair as the harmonic conjugate of v with respect to x and x'). RANSAC over
seed matches finds it; every tracked keypoint of A is then paired with the B keypoint near its
predicted mirror H x that looks most alike (a ratio test among those nearby only). Points off
that plane (a pavilion, the roof) are missed here; :func:`recon.photos.pairs.guided_pairs`
finds them from the first reconstruction.
"""

from __future__ import annotations

import logging

import cv2
import numpy as np

from ..errors import ReconError
from ..linalg import ransac_iterations
from .descriptors import ratio_matches

log = logging.getLogger(__name__)

MAX_DESCRIPTOR_DISTANCE = 0.6  # of the descriptor's norm: SIFT vectors this far apart are not alike


def harmonic_homologies(x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The harmonic homologies H (B, 3, 3) with H x_bk ≃ y_bk for B two-pair samples x (B, 2, 2)
    ↔ y (B, 2, 2) pixels, and ok (B,) bool: False where the two lines x_k y_k coincide or the
    pairs do not determine an axis (H is then NaN).

    The centre v is where the lines x_k y_k meet; on each line v = a x_k + b y_k
    (homogeneous), and a x_k − b y_k, its harmonic conjugate, is a point of the axis."""
    h = np.concatenate([np.asarray(x, float), np.ones(np.shape(x)[:-1] + (1,))], axis=-1)  # (B, 2, 3)
    g = np.concatenate([np.asarray(y, float), np.ones(np.shape(y)[:-1] + (1,))], axis=-1)
    lines = np.cross(h, g)  # (B, 2, 3)
    v = np.cross(lines[:, 0], lines[:, 1])  # (B, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        # v × g = a (h × g) and v × h = b (g × h): a and b without a least-squares solve
        a = np.einsum("bki,bki->bk", np.cross(v[:, None], g), lines) / np.einsum("bki,bki->bk", lines, lines)
        b = -np.einsum("bki,bki->bk", np.cross(v[:, None], h), lines) / np.einsum("bki,bki->bk", lines, lines)
        axis_points = a[..., None] * h - b[..., None] * g
        axis = np.cross(axis_points[:, 0], axis_points[:, 1])  # (B, 3)
        den = np.einsum("bi,bi->b", v, axis)
        scale = np.linalg.norm(v, axis=1) * np.linalg.norm(axis, axis=1)
        ok = np.isfinite(den) & np.isfinite(scale) & (scale > 0) & (np.abs(den) >= 1e-12 * scale)
        H = np.eye(3) - 2.0 * v[:, :, None] * axis[:, None, :] / den[:, None, None]
    H[~ok] = np.nan
    return H, ok


def harmonic_homology(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """The harmonic homology H (3, 3) with H x_k ≃ y_k for two pairs x (2, 2) ↔ y (2, 2) pixels
    (:func:`harmonic_homologies` of one sample).

    Raises ReconError (``degenerate_homology``) when the two lines x_k y_k coincide or the pairs
    do not determine an axis.
    """
    H, ok = harmonic_homologies(np.asarray(x, float)[None], np.asarray(y, float)[None])
    if not ok[0]:
        raise ReconError("degenerate_homology", "The two pairs do not determine a harmonic homology.")
    return H[0]


def transfer(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Pixels (K, 2) of H (3, 3) applied to pixels ``points`` (K, 2); NaN on the line sent to infinity."""
    p = np.c_[points, np.ones(len(points))] @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        return p[:, :2] / p[:, 2:]


def _polygon_area(P: np.ndarray) -> np.ndarray:
    """Areas (...) of polygons P (..., V, 2) (the shoelace formula)."""
    x, y = P[..., 0], P[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, axis=-1) - y * np.roll(x, -1, axis=-1), axis=-1))


def _plausible(H: np.ndarray, poly_a: np.ndarray, poly_b: np.ndarray) -> np.ndarray:
    """(B,) bool for homographies H (B, 3, 3): each keeps A's polygon finite, of comparable area
    to B's, centred inside B's."""
    p = np.einsum("pj,bij->bpi", np.c_[poly_a, np.ones(len(poly_a))], H)  # (B, P, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok = np.all(p[:, :, 2] * p[:, :1, 2] > 0, axis=1)
        T = p[..., :2] / p[..., 2:]
        ratio = _polygon_area(T) / max(float(_polygon_area(poly_b)), 1e-9)
    ok &= (1 / 3 < ratio) & (ratio < 3)
    c = T.mean(axis=1)
    poly = poly_b.astype(np.float32)
    for k in np.flatnonzero(ok):
        ok[k] = cv2.pointPolygonTest(poly, (float(c[k, 0]), float(c[k, 1])), False) >= 0
    return ok


#: RANSAC hypotheses evaluated together (the samples and the result do not depend on it)
BATCH = 128


def fit_symmetry_homology(xa: np.ndarray, xb: np.ndarray, poly_a: np.ndarray, poly_b: np.ndarray, *,
                          threshold: float, rng: np.random.Generator, iterations: int = 2000,
                          confidence: float = 0.999,
                          candidates: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                          ) -> tuple[np.ndarray, int]:
    """RANSAC over seed matches xa (K, 2) ↔ xb (K, 2) for the harmonic homology of one image.

    A hypothesis from two seeds is scored by the number of distinct A keypoints with a
    candidate match it transfers within ``threshold`` px: ``candidates`` = (A keypoint ids (L,),
    their pixels (L, 2), the candidate B pixels (L, 2)), e.g. each A keypoint's few nearest B
    descriptors (on a repeated window the true mirror is often not the nearest); default the
    seeds. Hypotheses that do not map A's polygon ``poly_a`` (P, 2) onto B's ``poly_b`` (Q, 2)
    are skipped. Sampling stops once a 2-seed sample of agreeing seeds has been drawn with
    ``confidence`` (at most ``iterations`` samples).

    Returns
    -------
    (H (3, 3), score). Raises ReconError (``no_symmetry``) when no plausible hypothesis exists.
    """
    K = len(xa)
    if K < 2:
        raise ReconError("no_symmetry", "Fewer than two seed matches between A and the mirrored B.")
    ids, ca, cb = candidates if candidates is not None else (np.arange(K), xa, xb)
    _, key = np.unique(ids, return_inverse=True)
    ca_h = np.c_[ca, np.ones(len(ca))]
    best, best_H, needed, it = 0, None, iterations, 0
    while it < min(needed, iterations):
        # a batch of the next samples; where the search stops inside it, the stream is set back
        # and advanced by the samples used only, so the result is that of one sample at a time
        state = rng.bit_generator.state
        count = min(BATCH, min(needed, iterations) - it)
        s = np.array([rng.choice(K, 2, replace=False) for _ in range(count)])
        H, ok = harmonic_homologies(xa[s], xb[s])
        ok[ok] = _plausible(H[ok], poly_a, poly_b)
        score = np.zeros(count, int)
        if ok.any():
            score[ok] = _scores(H[ok], ca_h, cb, key, threshold)
        used = 0
        for k in range(count):  # best and adaptive stop sample by sample: a stop can fall inside a batch
            if it >= min(needed, iterations):
                break
            it += 1
            used += 1
            if ok[k] and score[k] > best:
                best, best_H = int(score[k]), H[k]
                # adaptive stop: the share of seeds that agree, as an inlier ratio of 2-seed samples
                agree = np.mean(np.linalg.norm(transfer(best_H, xa) - xb, axis=1) < threshold)
                needed = ransac_iterations(max(agree, 1.0 / K), 2, confidence)
        if used < count:
            rng.bit_generator.state = state
            for _ in range(used):
                rng.choice(K, 2, replace=False)
    if best_H is None:
        raise ReconError("no_symmetry", "No mirror symmetry maps polygon A onto polygon B in this image.")
    return best_H, best


def _scores(H: np.ndarray, ca_h: np.ndarray, cb: np.ndarray, key: np.ndarray, threshold: float) -> np.ndarray:
    """(B,) int: for each homology H (B, 3, 3), the distinct A keypoints (``key`` (L,) their
    index among them) with a candidate whose A pixel ``ca_h`` (L, 3) homogeneous it transfers
    within ``threshold`` px of the candidate's B pixel ``cb`` (L, 2)."""
    p = np.matmul(ca_h, np.swapaxes(H, 1, 2))  # (B, L, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        w = 1.0 / p[..., 2]
        near = (p[..., 0] * w - cb[:, 0]) ** 2 + (p[..., 1] * w - cb[:, 1]) ** 2 < threshold**2  # (B, L)
    hit = np.zeros((len(near), key.max() + 1 if len(key) else 0), bool)
    rows, cols = np.nonzero(near)
    hit[rows, key[cols]] = True
    return hit.sum(axis=1)


def symmetry_votes(regions: dict, labels, names: list, *, rng: int | np.random.Generator = 0,
                   seed_ratio: float = 0.9, guide_ratio: float = 0.9, min_score: int = 20,
                   max_planes: int = 4, neighbours: int = 3) -> tuple[dict, dict]:
    """Votes {(track of A, track of B): count} from each image's symmetry homology.

    ``regions`` as from :func:`recon.photos.pairs.mirrored_regions`. In each image holding both
    polygons: seeds are mirrored-descriptor matches passing ``seed_ratio``; up to ``max_planes``
    homologies are found one after the other (planes perpendicular to the symmetry plane at
    different depths: a facade, the fronts of its pavilions, a roof), each kept when at least
    ``min_score`` A keypoints not yet explained have one of their ``neighbours`` nearest B
    descriptors within 0.3 % of the objects' diagonal of their mirror. For each,
    every tracked A keypoint votes for the tracked B keypoint within 1 % of the diagonal of its
    mirror that is nearest in descriptor space, if it passes ``guide_ratio`` against the others
    nearby.

    Returns
    -------
    (votes, diagnostics {image name: {"seeds", "agreeing": [per homology], "pairs"}})
    """
    rng = np.random.default_rng(rng)
    votes: dict[tuple[int, int], int] = {}
    diag = {}
    for m, name in enumerate(names):
        if (m, "A") not in regions or (m, "B") not in regions:
            continue
        polys = labels.polygons[name]
        diag[name] = _image_votes(regions[(m, "A")], regions[(m, "B")], np.asarray(polys["A"], float),
                                  np.asarray(polys["B"], float), votes, rng, name=name, seed_ratio=seed_ratio,
                                  guide_ratio=guide_ratio, min_score=min_score, max_planes=max_planes,
                                  neighbours=neighbours)
    return votes, diag


def _image_votes(region_a: tuple, region_b: tuple, pa: np.ndarray, pb: np.ndarray, votes: dict,
                 rng: np.random.Generator, *, name: str, seed_ratio: float, guide_ratio: float, min_score: int,
                 max_planes: int, neighbours: int) -> dict:
    """:func:`symmetry_votes` in one image: its homologies found one after the other, each one's
    votes added to ``votes``. ``region_a``, ``region_b`` as in
    :func:`recon.photos.pairs.mirrored_regions`; ``pa`` (P, 2), ``pb`` (Q, 2) the polygons.
    Returns the image's diagnostics {"seeds", "agreeing", "pairs"}."""
    from scipy.spatial import cKDTree

    (xa, da, ta), (xb, db, tb) = region_a, region_b
    diagonal = float(np.hypot(*(np.r_[pa, pb].max(0) - np.r_[pa, pb].min(0))))
    qa, qb = ratio_matches(da, db, seed_ratio)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(da, db, k=neighbours)
    ca = np.array([k.queryIdx for ks in knn for k in ks], int)
    cb = np.array([k.trainIdx for ks in knn for k in ks], int)
    entry = {"seeds": len(qa), "agreeing": [], "pairs": 0}
    trb = np.flatnonzero(tb >= 0)
    if len(qa) < min_score or not (ta >= 0).any() or not len(trb):
        return entry
    tree = cKDTree(xb[trb])
    left = np.arange(len(qa))
    rest = np.ones(len(ca), bool)
    threshold = 0.003 * diagonal
    for _ in range(max_planes):  # the facade, the pavilions' fronts, the roof: one homology each
        if len(left) < min_score:
            break
        try:
            H, score = fit_symmetry_homology(xa[qa[left]], xb[qb[left]], pa, pb, threshold=threshold, rng=rng,
                                             candidates=(ca[rest], xa[ca[rest]], xb[cb[rest]]))
        except ReconError as e:
            log.info("%s: %s", name, e.message)
            break
        if score < min_score:
            break
        entry["agreeing"].append(score)
        err = np.linalg.norm(transfer(H, xa[qa[left]]) - xb[qb[left]], axis=1)
        left = left[~(err < threshold)]
        rest &= ~(np.linalg.norm(transfer(H, xa[ca]) - xb[cb], axis=1) < threshold)
        entry["pairs"] += _guided_votes(H, region_a, region_b, (trb, tree), 0.01 * diagonal, guide_ratio, votes)
    return entry


def _guided_votes(H: np.ndarray, region_a: tuple, region_b: tuple, tracked_b: tuple, radius: float, ratio: float,
                  votes: dict) -> int:
    """Add to ``votes`` one vote for each tracked A keypoint's best-looking tracked B keypoint
    within ``radius`` px of its mirror H x; returns how many were added. ``region_a``,
    ``region_b`` as in :func:`recon.photos.pairs.mirrored_regions`; ``tracked_b`` = (indices of
    B's tracked keypoints, a cKDTree of their pixels)."""
    (xa, da, ta), (_, db, tb), (trb, tree) = region_a, region_b, tracked_b
    tra = np.flatnonzero(ta >= 0)
    found = 0
    for i, p in zip(tra, transfer(H, xa[tra]), strict=True):
        if not np.all(np.isfinite(p)):
            continue
        near = trb[tree.query_ball_point(p, radius)]
        if not len(near):
            continue
        d = np.linalg.norm(db[near] - da[i], axis=1)
        order = np.argsort(d)
        if d[order[0]] > MAX_DESCRIPTOR_DISTANCE * np.linalg.norm(da[i]):
            continue  # nothing nearby looks like it (a lone candidate passes any ratio test)
        if len(order) > 1 and d[order[0]] > ratio * d[order[1]]:
            continue
        key = (int(ta[i]), int(tb[near[order[0]]]))
        if key[0] != key[1]:
            votes[key] = votes.get(key, 0) + 1
            found += 1
    return found
