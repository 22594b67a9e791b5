"""Sub-pixel refinement of the observations by patch alignment, before the engine sees them.

SIFT puts the keypoints of one surface point in different photos a few tenths of a pixel
apart, and the keypoints of a point of A and of its partner on B (a stretched or mirrored copy)
up to a few pixels apart: the difference of Gaussians is not affine covariant. On the rendered
scenes those errors, not the geometry, bound the principal point. Aligning image patches
(OpenCV's ECC with an affine warp, :func:`cv2.findTransformECC`) measures the same offsets to a
few hundredths of a pixel:

1. **Tracks.** Each track's observation of the finest keypoint scale is its reference; every
   other observation is moved to where its patch matches the reference's, the warp started
   from the two keypoints' frames (scale and orientation). An observation whose patch matches
   only loosely (correlation between ``keep_correlation`` and ``min_correlation``, within
   ``max_shift_px``) stays at its keypoint and is marked uncertain (the caller gives it a
   larger covariance); one whose patch does not match (a lower correlation, or a move over
   ``max_shift_px``) is not of the same point, and is dropped; one whose patch leaves the image
   is kept as it is.
2. **Pairs.** For a pair (i on A, j on B), B's observation in one view is moved to where its
   patch matches A's (in the same view when one sees both, else in the two views most pairs
   share), the warp started from the local affine map between the neighbouring pairs (it holds
   the stretch, the reflection of a mirror, the face's slant, the change of view); then B's
   other observations are aligned to that one. A pair that does not align is left as it was.
   Where the planar faces of the objects are known, the neighbours are the pairs whose two
   points lie on the faces of this pair's two points: near a shared edge, or where a print
   repeated on another face pairs that face wrongly, the nearest pairs in the image can be of
   another face, and their map is not this pair's.

The first alignment of a pair is also the test of its appearance (:func:`verify_pairs` runs it
alone, for ``--no-refine``): the patches of two matching points of A and B agree after the
local affine map between the objects, those of a face of A wrongly paired with another face of
B (another print) do not.

Observations that are not keypoints (vanishing points, clicked pairs) are left as they are.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from .parallel import chunked_thread_map

#: ECC's stopping rule: 50 iterations or a warp update under 1e-4
_CRITERIA = (3, 50, 1e-4)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS


@dataclass(frozen=True)
class Refinement:
    """observations (M, N, 2) refined pixels (NaN where dropped or unseen); refined (M, N) bool
    observations moved by an alignment; rejected (M, N) bool observations dropped (their patch
    did not match their track's reference); uncertain (M, N) bool observations kept at their
    keypoint whose patch matched the reference's only loosely; pairs_refined (P,) bool pairs
    whose B track was aligned to A; shift_px (M, N) how far each refined observation moved
    (pixels); seconds; pairs_tried (P,) bool pairs whose patches could be compared,
    pairs_alike (P,) bool those whose patches agreed and pairs_loose (P,) bool those that
    agreed only loosely (:func:`verify_pairs`)."""

    observations: np.ndarray
    refined: np.ndarray
    rejected: np.ndarray
    pairs_refined: np.ndarray
    shift_px: np.ndarray
    seconds: float
    pairs_tried: np.ndarray | None = None
    pairs_alike: np.ndarray | None = None
    uncertain: np.ndarray | None = None
    pairs_loose: np.ndarray | None = None

    def diagnostics(self) -> dict:
        """The counts for report.json."""
        moved = self.shift_px[self.refined]
        return {
            "num_refined": int(self.refined.sum()), "num_rejected": int(self.rejected.sum()),
            "num_uncertain": 0 if self.uncertain is None else int(self.uncertain.sum()),
            "num_pairs": int(len(self.pairs_refined)), "num_pairs_refined": int(self.pairs_refined.sum()),
            "median_shift_px": float(np.median(moved)) if len(moved) else 0.0, "seconds": round(self.seconds, 2),
        }


def align_patches(references: list, x_reference: np.ndarray, targets: list, x_target: np.ndarray,
                  target_from_reference: np.ndarray, half_size: np.ndarray, workers: int | None = None,
                  smoothing: int = 1):
    """Where in its target image each patch of a reference image is (ECC, affine warp).

    Parameters
    ----------
    references, targets : list of K (H, W) uint8 or float32
        Grey images (the same array may appear many times, and as both).
    x_reference, x_target : (K, 2)
        Pixels (OpenCV convention); ``x_target`` is the starting guess.
    target_from_reference : (K, 2, 2)
        The local linear map from reference pixels to target pixels to start from.
    half_size : (K,) int
        Each patch is (2 half_size + 1)² reference pixels.
    workers : int, optional
        Threads (default: one per core).
    smoothing : int
        ECC's Gaussian pre-filter (its ``gaussFiltSize``, odd pixels; 1: none), the same on both
        patches.

    Returns
    -------
    (K, 2) the aligned target pixels and (K,) the patches' correlation coefficients; NaN and
    NaN where a patch leaves its image (nothing to compare), NaN and 0 where ECC does not
    converge.
    """
    import cv2

    xr, xt = np.asarray(x_reference, float).reshape(-1, 2), np.asarray(x_target, float).reshape(-1, 2)
    L = np.asarray(target_from_reference, float).reshape(-1, 2, 2)
    h = np.asarray(half_size, int).reshape(-1)
    K = len(xr)
    out, rho = np.full((K, 2), np.nan), np.full(K, np.nan)
    if not K:
        return out, rho
    finite = np.all(np.isfinite(L), axis=(1, 2)) & np.all(np.isfinite(xr), axis=1) & np.all(np.isfinite(xt), axis=1)
    L = np.where(finite[:, None, None], L, 0.0)
    corner = np.round(np.nan_to_num(xr)).astype(int) - h[:, None]  # the template's top-left pixel
    ext = np.ceil(np.abs(L).sum(axis=2).max(axis=1) * h).astype(int) + 6  # the warped patch plus room to move
    origin = np.round(np.nan_to_num(xt)).astype(int) - ext[:, None]  # the window's top-left pixel
    ref_size = np.array([im.shape[::-1] for im in references])
    tgt_size = np.array([im.shape[::-1] for im in targets])
    inside = finite & np.all(corner >= 0, axis=1) & np.all(corner + 2 * h[:, None] + 1 <= ref_size, axis=1)
    inside &= np.all(origin >= 0, axis=1) & np.all(origin + 2 * ext[:, None] + 1 <= tgt_size, axis=1)
    # warp: template pixel u -> window pixel L (u + corner - x_ref) + x_target - origin
    warps = np.concatenate([L, (L @ (corner - xr)[..., None])[..., 0:1] + (xt - origin)[..., None]], axis=2)
    warps = warps.astype(np.float32)

    def one(k: int):
        (x0, y0), (tx0, ty0), a, e = corner[k], origin[k], h[k], ext[k]
        template = references[k][y0:y0 + 2 * a + 1, x0:x0 + 2 * a + 1]
        window = targets[k][ty0:ty0 + 2 * e + 1, tx0:tx0 + 2 * e + 1]
        try:
            return cv2.findTransformECC(template, window, warps[k].copy(), cv2.MOTION_AFFINE, _CRITERIA, None,
                                        smoothing)
        except cv2.error:  # not converged, or a flat patch
            return 0.0, None

    todo = np.flatnonzero(inside)
    for k, (r, w) in zip(todo, chunked_thread_map(lambda i: one(todo[i]), len(todo), workers), strict=True):
        rho[k] = r
        if w is not None:
            out[k] = w[:, :2] @ (xr[k] - corner[k]) + w[:, 2] + origin[k]
    return out, rho


def _half_size(scale):
    """Patch half-sizes (pixels, int, like ``scale``) for keypoints of ``scale`` (σ of their
    Gaussian, pixels)."""
    return np.clip(np.round(3.0 * np.asarray(scale, float)), 7, 20).astype(int)


def refine_observations(
    images: list, photo: np.ndarray, observations: np.ndarray, frames: np.ndarray, pairs: np.ndarray | None = None,
    *, faces: list | None = None, min_correlation: float = 0.9, keep_correlation: float = 0.7,
    max_shift_px: float = 3.0, pair_min_correlation: float = 0.9, pair_max_shift_px: float = 4.0,
    min_neighbours: int = 6, neighbours: int = 12, workers: int | None = None,
) -> Refinement:
    """Refine keypoint observations by patch alignment (see the module's text).

    Parameters
    ----------
    images : list of (H, W) uint8 or float32
        Grey photos.
    photo : (M, N) int
        The photo (index into ``images``) of each observation; -1 for observations that are not
        keypoints (left as they are).
    observations : (M, N, 2)
        Pixels, NaN unseen.
    frames : (M, N, 2, 2)
        Each keypoint's frame (its scale and orientation: the map from a unit patch to pixels,
        COLMAP's a11..a22), NaN where ``photo`` is -1.
    pairs : (P, 2) int, optional
        Columns (i on A, j on B).
    faces : list of int arrays, optional
        Columns on one plane each (either object's); the pairs' neighbours are taken on their
        faces where enough are (see the module's text).
    min_correlation, keep_correlation : float
        A track's observation is moved when its patch correlates with the reference's to
        ``min_correlation``, kept at its keypoint as uncertain down to ``keep_correlation``, and
        dropped below (or when it would move over ``max_shift_px``).
    workers : int, optional
        Threads (default: one per core); the result does not depend on it.

    Returns
    -------
    Refinement
    """
    t0 = time.perf_counter()
    obs = np.array(observations, float)
    M, N = obs.shape[:2]
    photo = np.asarray(photo, int)
    is_kp = (photo >= 0) & np.isfinite(obs[..., 0])
    scale = np.full((M, N), np.inf)
    scale[is_kp] = np.sqrt(np.abs(np.linalg.det(frames[is_kp])))
    refined = np.zeros((M, N), bool)
    shift = np.zeros((M, N))
    rejected, uncertain = _align_tracks(images, photo, obs, frames, scale, is_kp, refined, shift, min_correlation,
                                        keep_correlation, max_shift_px, workers)
    is_kp &= ~rejected
    pairs = np.zeros((0, 2), int) if pairs is None else np.asarray(pairs, int).reshape(-1, 2)
    first = _first_pair_alignment(images, photo, obs, scale, is_kp, pairs, pair_min_correlation, pair_max_shift_px,
                                  min_neighbours, neighbours, workers, faces)
    pairs_refined = _align_pairs(images, photo, obs, frames, scale, is_kp, refined, shift, pairs, first,
                                 np.asarray(observations, float), min_correlation, max_shift_px, pair_max_shift_px,
                                 workers)
    return Refinement(obs, refined, rejected, pairs_refined, shift, time.perf_counter() - t0,
                      pairs_tried=first.tried, pairs_alike=first.alike, uncertain=uncertain & ~refined,
                      pairs_loose=first.loose)


@dataclass(frozen=True)
class PairAlignment:
    """The first alignment of each pair (P of them): ``tried`` (P,) bool its patches could be
    compared (enough neighbouring pairs for the starting warp, both patches inside their
    images); ``alike`` (P,) bool they agreed (correlation and move within the bounds); for the
    K alike pairs, ``index`` (K,) which, ``view`` (K,) the view of B's aligned point and ``xb``
    (K, 2) where it is; ``loose`` (P,) bool the pairs compared and not alike whose correlation
    reached :data:`PAIR_INCONCLUSIVE_CORRELATION` where their map puts them."""

    tried: np.ndarray
    alike: np.ndarray
    index: np.ndarray
    view: np.ndarray
    xb: np.ndarray
    loose: np.ndarray | None = None


def verify_pairs(images: list, photo: np.ndarray, observations: np.ndarray, frames: np.ndarray,
                 pairs: np.ndarray, *, faces: list | None = None, min_correlation: float = 0.9,
                 max_shift_px: float = 4.0, min_neighbours: int = 6, neighbours: int = 12,
                 workers: int | None = None) -> PairAlignment:
    """The appearance test of the pairs (P, 2) alone, moving nothing: for each, A's patch against
    B's through the local affine map of the neighbouring pairs (see the module's text).
    Arguments as :func:`refine_observations`'s."""
    obs = np.asarray(observations, float)
    photo = np.asarray(photo, int)
    is_kp = (photo >= 0) & np.isfinite(obs[..., 0])
    scale = np.full(obs.shape[:2], np.inf)
    scale[is_kp] = np.sqrt(np.abs(np.linalg.det(frames[is_kp])))
    return _first_pair_alignment(images, photo, obs, scale, is_kp, np.asarray(pairs, int).reshape(-1, 2),
                                 min_correlation, max_shift_px, min_neighbours, neighbours, workers, faces)


def _align_tracks(images, photo, obs, frames, scale, is_kp, refined, shift, min_correlation, keep_correlation,
                  max_shift_px, workers) -> tuple[np.ndarray, np.ndarray]:
    """Step 1: every track's observations onto its reference (the finest keypoint scale), as one
    list of alignments (column n, reference view r, view v). Updates ``obs`` (M, N, 2) (NaN
    where rejected), ``refined`` and ``shift`` (M, N) in place; returns the rejected and the
    uncertain (M, N) bool.

    A loose match (correlation in [``keep_correlation``, ``min_correlation``)) is the same point
    seen through noise, blur or a foreshortening the keypoints' frames do not start from, not
    another point: on a randomised benchmark scene (a small box turned far from the first) 1 015
    of the 1 045 observations the 0.9 test dropped were of their track's point by the ground
    truth (median correlation 0.85), and with them 94 of the 112 tracks of the second box's top
    face, the face its pairs needed; below 0.7, 15 of 30 wrong ones are still dropped. Their
    aligned place is no better than the keypoint (median errors 0.37 and 0.82 px against 0.45 and
    0.23 px on two scenes), so they stay at their keypoint, marked uncertain.

    Not retried smoothed as the pairs are: the observations that only a smoothed alignment
    keeps are the less precise ones, and on the rendered moving sample keeping them (moved or
    not) cost more than they brought (principal point 1.3 px without them, 1.8 and 2.5 px
    with)."""
    ref_view = np.argmin(scale, axis=0)  # scale is inf where not a keypoint
    v, n = np.nonzero(is_kp & (is_kp.sum(axis=0) >= 2)[None, :])
    v, n = v[v != ref_view[n]], n[v != ref_view[n]]
    r = ref_view[n]
    x, rho = align_patches([images[k] for k in photo[r, n]], obs[r, n], [images[k] for k in photo[v, n]], obs[v, n],
                           frames[v, n] @ np.linalg.inv(frames[r, n]), _half_size(scale[r, n]), workers)
    moved = np.linalg.norm(x - obs[v, n], axis=1)
    tried = ~np.isnan(rho)  # a patch off the image: kept as it is
    ok = tried & (rho >= min_correlation) & (moved <= max_shift_px)
    loose = tried & ~ok & (rho >= keep_correlation) & (moved <= max_shift_px)
    obs[v[ok], n[ok]], refined[v[ok], n[ok]], shift[v[ok], n[ok]] = x[ok], True, moved[ok]
    dropped = tried & ~ok & ~loose
    rejected, uncertain = np.zeros(obs.shape[:2], bool), np.zeros(obs.shape[:2], bool)
    rejected[v[dropped], n[dropped]] = True
    uncertain[v[loose], n[loose]] = True
    obs[rejected] = np.nan
    return rejected, uncertain


def _face_mates(pairs: np.ndarray, faces: list | None, N: int):
    """``mates(p) -> (P,) bool``: pair q's A point shares a face with pair p's A point, and its
    B point one with p's B point (faces: column arrays of N columns on one plane each). One row
    at a time: the (P, P) table of thousands of pairs would cost more memory than the scene."""
    member = np.zeros((N, len(faces or ())), bool)
    for f, cols in enumerate(faces or ()):
        member[np.asarray(cols, int), f] = True
    ma, mb = member[pairs[:, 0]], member[pairs[:, 1]]  # (P, F)

    def mates(p: int) -> np.ndarray:
        return (ma & ma[p]).any(axis=1) & (mb & mb[p]).any(axis=1)

    return mates


#: pairs on the same two faces (:func:`_face_mates`) that give a pair its starting warp instead of
#: the nearest pairs of any face: three fix an affine map, and the nearest pairs of a face at
#: another slant give a warp ECC does not recover from (tests/test_refine.py: 4 pairs on a part
#: turned 60°, none alike from their 12 nearest pairs, all alike from their 3 mates)
MIN_FACE_MATES = 3


def _pair_starts(obs, scale, is_kp, pairs, min_neighbours, neighbours, faces=None):
    """For each pair (i, j) that can be aligned: the view of its A point, the view of its B point
    and the starting warp (2, 2) from A's patch to B's, the local affine map of the neighbouring
    pairs seen in those two views (OpenCV, least median of squares): of the pairs on i's and
    j's faces (:func:`_face_mates`) when :data:`MIN_FACE_MATES` of them are seen there, else of all
    pairs. A and B in one view: the one where B's keypoint is finest; else the two views that
    see the most pairs. Returns (pair indices (K,), A views (K,), B views (K,), warps (K, 2, 2))."""
    import cv2

    N = obs.shape[1]
    mates = _face_mates(pairs, faces, N)
    uses = np.bincount(pairs[:, 1], minlength=N) if len(pairs) else np.zeros(N, int)
    seen_a, seen_b = is_kp[:, pairs[:, 0]], is_kp[:, pairs[:, 1]]  # (M, P): where each pair's A, B are seen
    count = seen_a.astype(float) @ seen_b.T.astype(float)  # (M, M): pairs with A in view a and B in view b
    todo, view_a, view, start = [], [], [], []
    for p, (i, j) in enumerate(pairs):
        if i == j or uses[j] != 1:
            continue  # a point paired with itself, or a B track shared by two pairs
        va, vb = np.flatnonzero(is_kp[:, i]), np.flatnonzero(is_kp[:, j])
        if not len(va) or not len(vb):
            continue
        both = np.intersect1d(va, vb)
        if len(both):
            a = b = both[np.argmin(scale[both, j])]
        else:
            a, b = np.unravel_index(np.argmax(count[np.ix_(va, vb)]), (len(va), len(vb)))
            a, b = va[a], vb[b]
        seen = seen_a[a] & seen_b[b]
        own = seen & mates(p)
        need = min_neighbours
        if own.sum() > MIN_FACE_MATES:  # (p is its own mate)
            seen, need = own, MIN_FACE_MATES
        xa, xb = obs[a, pairs[seen, 0]], obs[b, pairs[seen, 1]]
        near = np.argsort(np.linalg.norm(xa - obs[a, i], axis=1))[1:neighbours + 1]  # [0] is the pair
        if len(near) < need:
            continue
        affine, _ = cv2.estimateAffine2D(xa[near].astype(np.float32), xb[near].astype(np.float32), method=cv2.LMEDS)
        if affine is not None:
            todo.append(p), view_a.append(a), view.append(b), start.append(affine[:, :2])
    return np.array(todo, int), np.array(view_a, int), np.array(view, int), np.array(start).reshape(-1, 2, 2)


#: ECC's pre-filter on a pair's two patches when they do not agree unsmoothed
#: (:func:`align_patches`, :func:`_align_or_smoothed`): B is a copy of A stretched, shrunk or
#: slanted, so one of the two patches resolves finer detail than the other shows, and that
#: detail alone keeps correct pairs under the correlation bound (a benchmark affine scene: 9 of
#: 23 correct pairs at 0.9 unsmoothed, 19 with a 3-pixel filter, and 0 of 4 wrong ones either
#: way). Smoothed, the alignment is less precise (0.20 px against 0.15 on a test's stretched
#: copy), so what agrees unsmoothed keeps that alignment.
RETRY_SMOOTHING = 3


def _align_or_smoothed(refs: list, x_ref: np.ndarray, targets: list, x_target: np.ndarray, start: np.ndarray,
                       half: np.ndarray, workers, min_correlation: float, max_shift_px: float):
    """:func:`align_patches`, then again with both patches smoothed (``RETRY_SMOOTHING``) for the
    alignments that did not agree (correlation under ``min_correlation`` or a move from
    ``x_target`` (K, 2) over ``max_shift_px``); the same returns."""
    x, rho = align_patches(refs, x_ref, targets, x_target, start, half, workers)

    def agree(x, r):
        return (r >= min_correlation) & (np.linalg.norm(x - x_target, axis=1) <= max_shift_px)

    again = np.flatnonzero(~agree(x, rho) & ~np.isnan(rho))
    if len(again):
        xs, rs = align_patches([refs[k] for k in again], x_ref[again], [targets[k] for k in again], x_target[again],
                               start[again], half[again], workers, smoothing=RETRY_SMOOTHING)
        x[again], rho[again] = xs, rs
    return x, rho


#: a pair whose patches correlate from this up to the alike bound, where its map puts it, is
#: neither alike nor unlike: flagged ``loose`` (:func:`_first_pair_alignment`), for the caller to
#: count as not compared (:func:`recon.photos.scenarios.verified_pairs`). A right pair on a face
#: seen far more obliquely in B than in A correlates so (on an affine benchmark scene, 7 of 19
#: right pairs of the second face; 2 reached 0.9), as do look-alike wrong pairs (30 of 144); the
#: different prints of a wrong face pairing correlate less.
PAIR_INCONCLUSIVE_CORRELATION = 0.7


def _first_pair_alignment(images, photo, obs, scale, is_kp, pairs, min_correlation, max_shift_px, min_neighbours,
                          neighbours, workers, faces=None) -> PairAlignment:
    """Each pair's B point onto its A point in one view pair, through the local affine map of
    the neighbouring pairs (:func:`_pair_starts`); those that do not agree are tried again with
    both patches smoothed (``RETRY_SMOOTHING``). A pair that then correlates only loosely
    (:data:`PAIR_INCONCLUSIVE_CORRELATION`) is flagged ``loose``."""
    todo, view_a, view, start = _pair_starts(obs, scale, is_kp, pairs, min_neighbours, neighbours, faces)
    i, j = pairs[todo, 0], pairs[todo, 1]
    xb, rho = _align_or_smoothed([images[k] for k in photo[view_a, i]], obs[view_a, i],
                                 [images[k] for k in photo[view, j]], obs[view, j], start,
                                 _half_size(scale[view_a, i]), workers, min_correlation, max_shift_px)
    near = np.linalg.norm(xb - obs[view, j], axis=1) <= max_shift_px
    good = (rho >= min_correlation) & near
    loose = (rho >= PAIR_INCONCLUSIVE_CORRELATION) & (rho < min_correlation) & near
    tried, alike, flagged = (np.zeros(len(pairs), bool) for _ in range(3))
    tried[todo[~np.isnan(rho)]] = True  # NaN: a patch off its image, nothing compared
    alike[todo[good]] = True
    flagged[todo[loose]] = True
    return PairAlignment(tried, alike, todo[good], view[good], xb[good], flagged)


def _align_pairs(images, photo, obs, frames, scale, is_kp, refined, shift, pairs, first: PairAlignment, original,
                 min_correlation, max_shift_px, pair_max_shift_px, workers) -> np.ndarray:
    """Step 2: each pair's B track onto its A point (``first``, :func:`_first_pair_alignment`);
    then B's other observations onto that one, all or none. Updates ``obs``, ``refined`` and
    ``shift`` (against ``original``, the observations before step 1) in place; returns the
    pairs (P,) aligned."""
    M = obs.shape[0]
    pairs_refined = np.zeros(len(pairs), bool)
    todo, view, xb = first.index, first.view, first.xb
    i, j = pairs[todo, 0], pairs[todo, 1]
    # B's other observations onto its new one: (pair k, view w) alignments
    k, w = np.nonzero(is_kp[:, j].T & (np.arange(M)[None, :] != view[:, None]))
    jk, vk = j[k], view[k]
    L = frames[w, jk] @ np.linalg.inv(frames[vk, jk])
    guess = obs[w, jk] + (L @ (xb[k] - obs[vk, jk])[..., None])[..., 0]
    xw, rho = align_patches([images[q] for q in photo[vk, jk]], xb[k], [images[q] for q in photo[w, jk]], guess, L,
                            _half_size(scale[vk, jk]), workers)
    fine = (rho >= min_correlation) & (np.linalg.norm(xw - obs[w, jk], axis=1) <= max_shift_px + pair_max_shift_px)
    whole = np.bincount(k, weights=(~fine).astype(float), minlength=len(todo)) == 0  # B stays one point
    mv, mj = np.r_[view[whole], w[whole[k]]], np.r_[j[whole], jk[whole[k]]]
    new = np.concatenate([xb[whole], xw[whole[k]]]).reshape(-1, 2)
    shift[mv, mj] = np.linalg.norm(new - original[mv, mj], axis=1)
    obs[mv, mj], refined[mv, mj] = new, True
    pairs_refined[todo[whole]] = True
    return pairs_refined
