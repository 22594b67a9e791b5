"""Affine point correspondences from the labelled polygons: descriptor matches between A and B."""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

import cv2
import numpy as np

from ..errors import ReconError
from .colmap_db import Features
from .descriptors import ratio_matches
from .labels import Labels
from .parallel import Ahead, thread_map
from .symmetry import symmetry_votes
from .tracks import Tracks

log = logging.getLogger(__name__)


def inside(polygon: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N,) bool: which points (N, 2) px lie inside the polygon (V, 2) px: the polygon is filled
    into a mask over its bounding box (OpenCV, 1/16 px vertices) and each point looks up its
    nearest pixel, so a point within a pixel of the outline may fall either way (the user's
    outline is no more precise). NaN points are outside. One mask per polygon, so the tens of
    thousands of keypoints of a photo are looked up at once, not tested one by one."""
    poly = np.asarray(polygon, float).reshape(-1, 2)
    pts = np.asarray(points, float).reshape(-1, 2)
    lo = np.floor(poly.min(axis=0)) - 1
    w, h = (np.ceil(poly.max(axis=0)) + 2 - lo).astype(int)
    mask = np.zeros((h, w), np.uint8)
    cv2.fillPoly(mask, [np.round((poly - lo) * 16).astype(np.int32).reshape(-1, 1, 2)], 1, cv2.LINE_8, shift=4)
    with np.errstate(invalid="ignore"):
        q = np.round(pts - lo)
        ok = np.isfinite(q).all(axis=1) & (q >= 0).all(axis=1) & (q[:, 0] < w) & (q[:, 1] < h)
    out = np.zeros(len(pts), bool)
    qi = q[ok].astype(int)
    out[ok] = mask[qi[:, 1], qi[:, 0]] > 0
    return out


def split_cross_object_matches(features: Features, labels: Labels) -> tuple[Features, list]:
    """Separate verified matches that join object A in one image to object B in another.

    Two affinely related objects look alike, and their matches across images pass two-view
    verification as if a second camera saw them; they are not scene correspondences. They are
    removed from the matches tracks are built from, and returned as candidate A ↔ B matches.

    Returns
    -------
    Features without those matches; list of (view of A, keypoints (L,), view of B, keypoints (L,)).
    """
    flags = []
    for m, name in enumerate(features.names):
        polys = labels.polygons.get(name, {})
        f = {}
        for g in ("A", "B"):
            f[g] = inside(polys[g], features.keypoints[m]) if g in polys else np.zeros(len(features.keypoints[m]), bool)
        flags.append(f)
    kept, cross = {}, []
    for (i, j), mt in features.matches.items():
        ab = flags[i]["A"][mt[:, 0]] & flags[j]["B"][mt[:, 1]]
        ba = flags[i]["B"][mt[:, 0]] & flags[j]["A"][mt[:, 1]]
        if ab.any():
            cross.append((i, mt[ab, 0], j, mt[ab, 1]))
        if ba.any():
            cross.append((j, mt[ba, 1], i, mt[ba, 0]))
        kept[(i, j)] = mt[~(ab | ba)]
    return replace(features, matches=kept), cross


@dataclass(frozen=True)
class AffinePairs:
    """pairs (P, 2) track indices (i in A, j in B); faces: track index arrays that lie on one
    plane each (the inliers of one face homography, on either object), largest first."""

    pairs: np.ndarray
    faces: list


def correspondences_from_polygons(
    features: Features, tracks: Tracks, labels: Labels, *, cross_matches=(), ratio: float = 0.9,
    face_threshold: float = 4.0, min_face_matches: int = 8, max_faces: int = 4, tracked_only: bool = True,
) -> AffinePairs:
    """Track pairs (P, 2) (i in A, j in B) whose features look alike, from every labelled image.

    A track belongs to A (B) when it falls inside A's (B's) polygon in some labelled image; a
    track in both is dropped. For every view i of A and view j of B, SIFT descriptors inside
    the polygons are matched (ratio test ``ratio``) and kept when they fit one of up to
    ``max_faces`` homographies (MAGSAC, ``face_threshold`` px, at least ``min_face_matches``
    each): a face of one object and the same face of the other. ``cross_matches`` (from
    :func:`split_cross_object_matches`) add COLMAP's own verified A ↔ B matches. Each match
    between two tracked keypoints votes for its pair of tracks; pairs are kept one-to-one, most
    votes first. The tracks of each face homography's inliers form the planar ``faces``.
    With ``tracked_only`` only keypoints on tracks are matched (only they can make a pair);
    that is a fraction of the polygons' keypoints, and the matching is that much faster. Wrong pairs are left for the engine's
    RANSAC over the 3-D homography.
    """
    in_a, in_b, track_of, region = _object_regions(features, tracks, labels, tracked_only)
    if not in_a.any() or not in_b.any():
        group = "A" if not in_a.any() else "B"
        raise ReconError(
            "no_features_in_polygon",
            f"No tracked feature lies inside polygon {group} in any image: outline the object more "
            "generously or photograph it with more texture.",
        )
    usable = ~(in_a & in_b)  # a track inside both polygons pairs nothing
    votes: dict[tuple[int, int], int] = {}
    groups: list[np.ndarray] = []
    # A in view i against B in view j, for every labelled pair of views (the objects may look
    # most alike from different viewpoints). Matches are kept when they fit one of a few
    # homographies: a face of A and the same face of B are planes related by a homography in
    # any two images, which lets a loose ratio test keep recall without losing precision.
    side = {key: (features.keypoints[key[0]][k], features.descriptors[key[0]][k].astype(np.float32),
                  track_of[key[0]][k]) for key, k in region.items() if len(k) >= min_face_matches}
    _vote_face_matches(_a_against_b(side), votes, groups, ratio=ratio, threshold=face_threshold,
                       min_matches=min_face_matches, max_faces=max_faces, usable=usable)
    for i, ka, j, kb in cross_matches:
        _add_votes(track_of[i][ka], track_of[j][kb], votes, usable)
    return AffinePairs(_one_to_one(votes), distinct_groups(groups))


def _object_regions(features: Features, tracks: Tracks, labels: Labels, tracked_only: bool):
    """Where the objects are, per view, in keypoints and in tracks.

    Returns
    -------
    in_a, in_b : (N,) bool, tracks inside A's (B's) polygon in some labelled view
    track_of : per view, keypoint index -> track id (-1 untracked)
    region : {(view, "A"|"B"): keypoint indices inside the polygon (tracked ones only with
        ``tracked_only``)}
    """
    N = tracks.keypoint.shape[1]
    in_a = np.zeros(N, bool)
    in_b = np.zeros(N, bool)
    track_of = []
    region = {}
    for m, name in enumerate(features.names):
        t_of = -np.ones(len(features.keypoints[m]), int)
        tracked = np.flatnonzero(tracks.keypoint[m] >= 0)
        t_of[tracks.keypoint[m, tracked]] = tracked
        track_of.append(t_of)
        for g, flags in (("A", in_a), ("B", in_b)):
            poly = labels.polygons.get(name, {}).get(g)
            if poly is not None:
                kp = np.flatnonzero(inside(poly, features.keypoints[m]))
                region[(m, g)] = kp[t_of[kp] >= 0] if tracked_only else kp
                flags[t_of[kp][t_of[kp] >= 0]] = True
    return in_a, in_b, track_of, region


def _one_to_one(votes: dict) -> np.ndarray:
    """Track pairs (P, 2) from {(i, j): votes}: most votes first, each track used once."""
    used_a, used_b, out = set(), set(), []
    for (i, j), _ in sorted(votes.items(), key=lambda kv: -kv[1]):
        if i in used_a or j in used_b:
            continue
        used_a.add(i)
        used_b.add(j)
        out.append((i, j))
    log.info("%d candidate pairs from %d votes", len(out), sum(votes.values()))
    return np.array(out, int).reshape(-1, 2)


def distinct_groups(groups: list[np.ndarray], max_groups: int = 12) -> list[np.ndarray]:
    """The largest groups, dropping any that shares half its tracks with a larger one kept."""
    kept: list[np.ndarray] = []
    for g in sorted(groups, key=len, reverse=True):
        if all(len(np.intersect1d(g, k)) < 0.5 * len(g) for k in kept):
            kept.append(g)
        if len(kept) == max_groups:
            break
    return kept


def _face_matches(xa: np.ndarray, xb: np.ndarray, threshold: float, min_matches: int, max_faces: int):
    """Index arrays of matches (xa[k] ↔ xb[k], (K, 2) each) that fit one homography each."""
    left = np.arange(len(xa))
    for _ in range(max_faces):
        if len(left) < min_matches:
            return
        H, mask = cv2.findHomography(xa[left], xb[left], cv2.USAC_MAGSAC, threshold, maxIters=5000, confidence=0.999)
        if H is None:
            return
        inl = mask.ravel().astype(bool)
        if inl.sum() < min_matches:
            return
        yield left[inl]
        left = left[~inl]


def _a_against_b(regions: dict) -> list:
    """Jobs of :func:`_vote_face_matches`: A of every view against B of every view, (xa, da, ta,
    xb, db, tb) from ``regions`` {(view, "A"|"B"): (xy, descriptors, tracks)}, in its order."""
    a_sides = [r for (_, g), r in regions.items() if g == "A"]
    b_sides = [r for (_, g), r in regions.items() if g == "B"]
    return [(*ra, *rb) for ra in a_sides for rb in b_sides]


def _add_votes(ta: np.ndarray, tb: np.ndarray, votes: dict, usable: np.ndarray | None = None) -> None:
    """One vote in ``votes`` {(i, j): count} per match between tracks ta[k] and tb[k] (-1: none),
    two different tracks both ``usable`` (N,) bool (default all)."""
    for u, v in zip(ta, tb, strict=True):
        if u >= 0 and v >= 0 and u != v and (usable is None or (usable[u] and usable[v])):
            votes[(int(u), int(v))] = votes.get((int(u), int(v)), 0) + 1


def _vote_face_matches(jobs: list, votes: dict, groups: list, *, ratio: float, threshold: float, min_matches: int,
                       max_faces: int, usable: np.ndarray | None = None, mirrored: bool = False,
                       workers: int | None = None) -> None:
    """Each job (xa, da, ta, xb, db, tb): descriptors da (K, D) at pixels xa (K, 2) of tracks ta
    (K,) matched against B's (ratio test ``ratio``); the matches on one of up to ``max_faces``
    homographies (``threshold`` px, ``min_matches`` each) vote for their pairs of tracks
    (:func:`_add_votes`), and each face's tracks on either side join ``groups``. The jobs are
    matched and fitted on ``workers`` threads (:func:`~recon.photos.parallel.thread_map`) and
    vote in their order, so the votes and their ties (:func:`_one_to_one`) are those of one
    thread.

    ``mirrored``: B is a mirror image of A, so a face's homography from A's pixels to B's
    reverses orientation. OpenCV's USAC rejects every minimal sample whose orientation flips
    (its homography degeneracy test), so it would find no face at all: the homography is fitted
    to B's pixels reflected (x -> -x), which is a homography that keeps orientation and has the
    same transfer errors (a reflection is an isometry)."""
    def faces(job) -> list:
        xa, da, _, xb, db, _ = job
        qa, qb = ratio_matches(da, db, ratio)
        if len(qa) < min_matches:
            return []
        yb = xb[qb] * np.array([-1.0, 1.0]) if mirrored else xb[qb]
        return [(qa[f], qb[f]) for f in _face_matches(xa[qa], yb, threshold, min_matches, max_faces)]

    for job, found in zip(jobs, thread_map(faces, jobs, workers), strict=True):
        ta, tb = job[2], job[5]
        for ka, kb in found:
            ua, ub = ta[ka], tb[kb]
            for side in (ua, ub):
                t = np.unique(side[side >= 0])
                if len(t) >= min_matches:
                    groups.append(t)
            _add_votes(ua, ub, votes, usable)


def drop_excluded(found: AffinePairs, observations: np.ndarray, names: list, excluded: list,
                  tol: float = 2.0) -> AffinePairs:
    """``found`` without the automatic pairs the user removed.

    ``excluded`` is a list of ({image: (2,)}, {image: (2,)}): where A's point and B's point of a
    removed pair were seen. A pair (i, j) of tracks is dropped when, in some image named by an
    exclusion, track i passes within ``tol`` px of its A point and track j within ``tol`` px of
    its B point. ``observations`` (M, N, 2) with NaN where unseen.
    """
    if not excluded or not len(found.pairs):
        return found
    view = {n: m for m, n in enumerate(names)}
    keep = np.ones(len(found.pairs), bool)
    ia, ib = found.pairs[:, 0], found.pairs[:, 1]
    for a_seen, b_seen in excluded:
        hit_a = np.zeros(len(keep), bool)
        hit_b = np.zeros(len(keep), bool)
        for seen, tracks_, hit in ((a_seen, ia, hit_a), (b_seen, ib, hit_b)):
            for name, xy in seen.items():
                m = view.get(name)
                if m is None:
                    continue
                d = np.linalg.norm(observations[m, tracks_] - np.asarray(xy, float), axis=1)
                hit |= np.nan_to_num(d, nan=np.inf) <= tol
        keep &= ~(hit_a & hit_b)
    log.info("%d automatic pairs removed by the user's exclusions", int((~keep).sum()))
    return replace(found, pairs=found.pairs[keep])


def tracks_in_polygon(observations: np.ndarray, names: list, labels: Labels, group: str) -> np.ndarray:
    """(N,) bool: tracks seen inside ``group``'s polygon ("A" or "B") in some labelled image.
    ``observations`` (M, N, 2) pixels, NaN where unseen; ``names`` (M,) image names."""
    out = np.zeros(observations.shape[1], bool)
    for m, name in enumerate(names):
        poly = labels.polygons.get(name, {}).get(group)
        if poly is None:
            continue
        seen = np.flatnonzero(np.isfinite(observations[m, :, 0]))
        out[seen[inside(poly, observations[m, seen])]] = True
    return out


def object_faces(observations: np.ndarray, names: list, labels: Labels, *, threshold: float = 2.0,
                 min_points: int = 12, max_faces: int = 4) -> list[np.ndarray]:
    """Planar faces of objects A and B: groups of tracks that one homography maps between views.

    For each view pair (:func:`_face_view_pairs`), faces are found one after the other by MAGSAC among each
    object's tracks (``threshold`` px, at least ``min_points`` tracks, up to ``max_faces`` per
    object). All faces are planes of one static scene, so their homographies between the two
    views are then estimated jointly in the rank-4 family H_p = H_∞ + e a_pᵀ (WH02 Proposition 5,
    :func:`recon.homography.refine_two_view_homographies`), and every track of each object is
    reassigned to its object's face whose joint homography transfers it within ``threshold``:
    that adds tracks the sequential search missed and drops ones it took by chance.

    Parameters
    ----------
    observations : (M, N, 2) pixels, NaN where unseen.

    Returns
    -------
    list of (n_p,) int track index arrays, largest first, none sharing half its tracks with a
    larger one.
    """
    seen = np.isfinite(observations[..., 0])
    a = tracks_in_polygon(observations, names, labels, "A")
    b = tracks_in_polygon(observations, names, labels, "B")
    objects = {"A": a & ~b, "B": b & ~a}
    groups = []
    for i, j in _face_view_pairs(seen & (a | b)[None]):
        groups += _faces_of_pair(observations, seen, objects, i, j, threshold, min_points, max_faces)
    return distinct_groups(groups, max_groups=4 * max_faces)


def _face_view_pairs(seen: np.ndarray) -> list[tuple[int, int]]:
    """The view pairs the faces are searched in, from where the objects' tracks are seen (M, N)
    bool: (0, i) for every view i, and each view with the view sharing most of its tracks. A
    face that view 0 does not show is found in the views that do (a box's right face seen from
    the third and fourth views only), at no more than two searches a view."""
    M = len(seen)
    shared = seen.astype(float) @ seen.T.astype(float)
    np.fill_diagonal(shared, -1.0)
    pairs = {(0, i) for i in range(1, M)}
    for i in range(1, M):
        j = int(np.argmax(shared[i]))
        pairs.add((min(i, j), max(i, j)))
    return sorted(pairs)


#: the share of the sequential search's face tracks the joint homographies must keep to replace
#: them (:func:`_faces_of_pair`): they add tracks and drop a few taken by chance; where they keep
#: fewer, the fit failed (a rendered scene's views 3 and 4: 66 of 1390 tracks kept, the box's
#: right face, 212 tracks, lost)
JOINT_FACES_MIN_SHARE = 0.8


def _faces_of_pair(observations, seen, objects, i, j, threshold, min_points, max_faces) -> list[np.ndarray]:
    from .. import homography as hg

    faces, owner = [], []
    for g, member in objects.items():
        left = np.flatnonzero(member & seen[i] & seen[j])
        for _ in range(max_faces):
            if len(left) < min_points:
                break
            H, mask = cv2.findHomography(observations[i, left], observations[j, left], cv2.USAC_MAGSAC,
                                         threshold, maxIters=5000, confidence=0.999)
            if H is None or mask.sum() < min_points:
                break
            inl = mask.ravel().astype(bool)
            faces.append(left[inl])
            owner.append(g)
            left = left[~inl]
    if len(faces) < 2:
        return faces
    try:
        Hs = hg.refine_two_view_homographies([hg.thin((observations[i, f], observations[j, f])) for f in faces])
    except ReconError as e:  # the joint model cannot be fitted: keep the sequential faces
        log.info("joint face homographies of views %d, %d not fitted (%s)", i, j, e.message)
        return faces
    out = []
    for g, member in objects.items():
        cand = np.flatnonzero(member & seen[i] & seen[j])
        mine = [k for k, o in enumerate(owner) if o == g]
        if not mine or not len(cand):
            continue
        err = np.stack([hg.transfer_errors(Hs[k], observations[i, cand], observations[j, cand]) for k in mine])
        best = err.argmin(axis=0)
        ok = err[best, np.arange(len(cand))] < threshold
        out += [cand[ok & (best == n)] for n in range(len(mine)) if (ok & (best == n)).sum() >= min_points // 2]
    if sum(map(len, out)) < JOINT_FACES_MIN_SHARE * sum(map(len, faces)):
        # the joint model fits worse than the faces one at a time (a group of the sequential
        # search that is no plane of the scene pulls it off): keep those
        log.info("joint face homographies of views %d, %d keep %d of %d tracks; the sequential faces are kept",
                 i, j, sum(map(len, out)), sum(map(len, faces)))
        return faces
    return out


def mirrored_regions(images: list, names: list, observations: np.ndarray, labels: Labels, *,
                     min_keypoints: int = 8, track_px: float = 2.0, nfeatures: int = 3000,
                     margin: int = 48, workers: int | None = None) -> dict:
    """OpenCV SIFT inside A's polygon of each image and inside B's polygon of the image flipped
    left to right, so that B's descriptors describe its un-mirrored texture.

    Each polygon is searched on its bounding box widened by ``margin`` px (the image's border
    beyond it: descriptor windows that reach past the outline see the photo, not a padding),
    and its ``nfeatures`` strongest keypoints (SIFT's response) are kept: what a polygon holds
    does not depend on the rest of the photo. The views are searched on ``workers`` threads
    (default one per core; OpenCV releases the GIL), a view's two polygons by one, each result
    independent of the others.

    Returns {(view, "A"|"B"): (xy (K, 2) original pixels, descriptors (K, 128) float32,
    track (K,) int: the track passing within ``track_px`` of the keypoint in that view, -1 none)}.
    ``images`` BGR (H, W, 3) in ``names`` order, a sequence indexed once per view that has a
    polygon (:class:`~recon.photos.images.LazyImages` then holds one photo per thread, not all of
    them); ``observations`` (M, N, 2) the tracks.
    """
    if len(images) != len(names):
        raise ReconError("bad_argument", f"{len(images)} images for {len(names)} names.")

    def search(m: int) -> list:
        polys = {g: P for g, P in labels.polygons.get(names[m], {}).items() if g in ("A", "B")}
        if not polys:
            return []
        img = images[m]  # decoded here: one photo per thread at a time
        return [(g, *_polygon_sift(img, np.asarray(P, float), flip=g == "B", nfeatures=nfeatures, margin=margin))
                for g, P in sorted(polys.items())]

    regions = {}
    for m, found in enumerate(thread_map(search, range(len(names)), workers)):
        for g, xy, desc in found:
            if len(xy) >= min_keypoints:
                regions[(m, g)] = (xy, desc, _track_of(observations[m], xy, track_px))
    return regions


def _polygon_sift(img: np.ndarray, polygon: np.ndarray, *, flip: bool, nfeatures: int,
                  margin: int) -> tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints inside ``polygon`` (V, 2) px of the BGR image ``img`` (H, W, 3), searched
    on its bounding box widened by ``margin`` px, the ``nfeatures`` of the largest response
    (ties: the first found), in the order SIFT found them; with ``flip``, searched in the box
    flipped left to right (the keypoints mapped back). -> (xy (K, 2) original pixels,
    descriptors (K, 128) float32)."""
    H, W = img.shape[:2]
    lo = np.clip(np.floor(polygon.min(axis=0)).astype(int) - margin, 0, None)
    hi = np.minimum(np.ceil(polygon.max(axis=0)).astype(int) + margin + 1, (W, H))
    crop = cv2.cvtColor(img[lo[1]:hi[1], lo[0]:hi[0]], cv2.COLOR_BGR2GRAY)
    Q = polygon - lo
    if flip:
        crop = crop[:, ::-1].copy()
        Q = np.c_[crop.shape[1] - 1 - Q[:, 0], Q[:, 1]]
    mask = np.zeros_like(crop)
    cv2.fillPoly(mask, [np.round(Q).astype(np.int32)], 255)
    kps, desc = cv2.SIFT_create().detectAndCompute(crop, mask)
    if desc is None or not len(kps):
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    keep = np.sort(np.argsort(-np.array([k.response for k in kps]), kind="stable")[:nfeatures])
    xy = np.array([kps[k].pt for k in keep], float)
    if flip:
        xy[:, 0] = crop.shape[1] - 1 - xy[:, 0]
    return xy + lo, desc[keep].astype(np.float32)


def _track_of(observations: np.ndarray, xy: np.ndarray, track_px: float) -> np.ndarray:
    """(K,) int: the track observed within ``track_px`` of each pixel xy (K, 2) in one view
    (``observations`` (N, 2), NaN unseen); -1 where none."""
    from scipy.spatial import cKDTree

    seen = np.flatnonzero(np.isfinite(observations[:, 0]))
    t_of = -np.ones(len(xy), int)
    if len(seen) and len(xy):
        dist, k = cKDTree(observations[seen]).query(xy, distance_upper_bound=track_px)
        ok = np.isfinite(dist)
        t_of[ok] = seen[k[ok]]
    return t_of


def affine_invariant_regions(images: list, names: list, observations: np.ndarray, labels: Labels, *,
                             max_tilt: int = 3, min_keypoints: int = 8, track_px: float = 2.0,
                             mirrored: bool = False) -> dict:
    """SIFT under simulated changes of viewpoint (OpenCV's ``AffineFeature``: ASIFT, Morel & Yu
    2009) inside each polygon, on the polygon's bounding box only (the simulated views warp
    what they are given). A face of B turned 45-90° from A's is foreshortened beyond what
    SIFT's descriptors survive; among the simulated tilts (up to ``max_tilt``: 2√2, a face seen
    at 70° from its normal) one sees it as A's is seen.

    Returns {(view, "A"|"B"): (xy (K, 2) pixels, descriptors (K, 128) float32, track (K,) int:
    the track within ``track_px`` of the keypoint, -1 none)}, only keypoints on tracks (only
    they can pair tracks). ``images`` BGR in ``names`` order; ``observations`` (M, N, 2).
    ``mirrored``: B's crop is flipped left to right before the search (its keypoints mapped
    back), so that B's descriptors describe its un-mirrored texture (as
    :func:`mirrored_regions`)."""
    detector = cv2.AffineFeature.create(cv2.SIFT_create(), maxTilt=max_tilt)
    regions = {}
    for m, (img, name) in enumerate(zip(images, names, strict=True)):
        gray = None
        for g, poly in labels.polygons.get(name, {}).items():
            gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) if gray is None else gray
            P = np.asarray(poly, float)
            lo = np.clip(np.floor(P.min(axis=0)).astype(int) - 8, 0, None)
            hi = np.minimum(np.ceil(P.max(axis=0)).astype(int) + 9, gray.shape[::-1])
            crop = gray[lo[1]:hi[1], lo[0]:hi[0]]
            mask = np.zeros_like(crop)
            cv2.fillPoly(mask, [np.round(P - lo).astype(np.int32)], 255)
            flip = mirrored and g == "B"
            if flip:
                crop, mask = crop[:, ::-1], mask[:, ::-1]
            kps, desc = detector.detectAndCompute(np.ascontiguousarray(crop), np.ascontiguousarray(mask))
            if desc is None or len(kps) < min_keypoints:
                continue
            xy = np.array([k.pt for k in kps], float)
            if flip:
                xy[:, 0] = crop.shape[1] - 1 - xy[:, 0]
            xy += lo
            t_of = _track_of(observations[m], xy, track_px)
            on = t_of >= 0
            if on.sum() >= min_keypoints:
                regions[(m, g)] = (xy[on], desc[on].astype(np.float32), t_of[on])
    return regions


def affine_invariant_pairs(images: list, names: list, observations: np.ndarray, labels: Labels, *,
                           ratio: float = 0.85, face_threshold: float = 4.0, min_face_matches: int = 8,
                           max_faces: int = 4, mirrored: bool = False) -> AffinePairs:
    """A ↔ B track pairs from affine-invariant descriptors (:func:`affine_invariant_regions`),
    matched for every view of A against every view of B and kept on face homographies as
    :func:`correspondences_from_polygons` keeps its matches. For objects turned far from each
    other, where the plain search finds pairs on one face or none; it costs about ten SIFT
    extractions per polygon, so the pipeline runs it only when the plain pairs are refused.
    ``mirrored``: B is a mirror image of A (B's texture is searched flipped, and the face
    homographies reverse orientation, as in :func:`mirror_pairs`)."""
    regions = affine_invariant_regions(images, names, observations, labels, min_keypoints=min_face_matches,
                                       mirrored=mirrored)
    votes: dict[tuple[int, int], int] = {}
    groups: list[np.ndarray] = []
    _vote_face_matches(_a_against_b(regions), votes, groups, ratio=ratio, threshold=face_threshold,
                       min_matches=min_face_matches, max_faces=max_faces, mirrored=mirrored)
    return AffinePairs(_one_to_one(votes), distinct_groups(groups))


def mirror_pairs(images: list, names: list, tracks: Tracks, labels: Labels, *, ratio: float = 0.85,
                 face_threshold: float = 4.0, min_face_matches: int = 8, max_faces: int = 4,
                 track_px: float = 2.0, symmetric: bool = True, rng: int = 0) -> tuple[AffinePairs, dict]:
    """A ↔ B track pairs for the ``mirror`` scenario, from mirrored descriptors.

    A mirror image is not matched by ordinary descriptors: its texture is reversed. OpenCV SIFT
    is computed inside A's polygon on each image and inside B's polygon on the image flipped left
    to right (so B's descriptors are those of its un-mirrored texture), the keypoints mapped back
    to the original pixels. A in image i is matched against B in image j for every pair (ratio
    test ``ratio``), kept when they fit one of up to ``max_faces`` face homographies (MAGSAC), and
    each match joins the tracks that pass within ``track_px`` of its two keypoints. With
    ``symmetric`` each image where both objects are seen also votes through its symmetry
    homology (:func:`recon.photos.symmetry.symmetry_votes`, seeded by ``rng``): that is what
    pairs the repeated windows of a symmetric facade. Pairs are one-to-one, most votes first.
    ``images`` BGR (H, W, 3), in ``names`` order.

    Returns
    -------
    (AffinePairs, diagnostics {"symmetry": per-image counts, "cross_image_votes", "symmetry_votes"})
    """
    regions = mirrored_regions(images, names, tracks.observations, labels, min_keypoints=min_face_matches,
                               track_px=track_px)
    votes: dict[tuple[int, int], int] = {}
    groups = []
    # the symmetry search is Python that holds the GIL: it runs in a child process while the
    # face matches run on this one's threads (the same votes as one after the other)
    with Ahead(lambda: symmetry_votes(regions, labels, names, rng=rng), fork=None if symmetric else False) as sym:
        _vote_face_matches(_a_against_b(regions), votes, groups, ratio=ratio, threshold=face_threshold,
                           min_matches=min_face_matches, max_faces=max_faces, mirrored=True)
        diag = {"cross_image_votes": int(sum(votes.values())), "symmetry_votes": 0, "symmetry": {}}
        if symmetric:
            found, diag["symmetry"] = sym.result()
            diag["symmetry_votes"] = int(sum(found.values()))
            for key, n in found.items():
                votes[key] = votes.get(key, 0) + n
    return AffinePairs(_one_to_one(votes), distinct_groups(groups)), diag


def guided_pairs(result, observations: np.ndarray, in_a: np.ndarray, in_b: np.ndarray, *, tol: float = 3.0,
                 min_views: int = 2) -> np.ndarray:
    """More A ↔ B pairs from a first solution: where each A point's image under the affine map lands.

    With the metric reconstruction and the map A of ``result`` (a
    :class:`recon.StratifiedReconstruction`), every point X of A (``in_a`` (N,) bool) predicts its
    partner A X; it is projected into each view and paired with the B track (``in_b`` (N,) bool)
    observed within ``tol`` px there, in the frame the reconstruction fits (distortion of the
    projective stage removed). A pair needs ``min_views`` views that agree; pairs are one-to-one,
    most views first. This finds the pairs descriptors cannot: on another depth of a facade, on
    a repeated window, or where one side is lit and the other is not.

    Returns
    -------
    (P, 2) int column pairs (i on A, j on B). Empty when ``result`` has no affine map.
    """
    from scipy.spatial import cKDTree

    from ..bundle import distorted_projection

    m = result.metric
    if m.affine is None:
        return np.zeros((0, 2), int)
    obs = result.metric_observations(observations)
    X = result.points
    ia = np.flatnonzero(in_a & np.all(np.isfinite(X), axis=1) & (np.abs(X[:, 3]) > 0))
    Y = X[ia] @ m.affine.T
    pixels = distorted_projection(m.K, m.radial, m.rotations, m.translations, Y)
    depth = np.einsum("mij,nj->mni", m.rotations, Y[:, :3])[..., 2] + m.translations[:, None, 2] * Y[None, :, 3]
    votes: dict[tuple[int, int], int] = {}
    for v in range(obs.shape[0]):
        seen = np.flatnonzero(in_b & np.isfinite(obs[v, :, 0]))
        ok = (depth[v] > 0) & np.all(np.isfinite(pixels[v]), axis=1)
        if not len(seen) or not ok.any():
            continue
        d, k = cKDTree(obs[v, seen]).query(pixels[v, ok], distance_upper_bound=tol)
        for a, b in zip(ia[ok][np.isfinite(d)], seen[k[np.isfinite(d)]], strict=True):
            if a != b:
                votes[(int(a), int(b))] = votes.get((int(a), int(b)), 0) + 1
    return _one_to_one({key: n for key, n in votes.items() if n >= min_views})
