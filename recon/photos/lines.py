"""Vanishing points of one image's segments, and the same direction found in several images.

1. **Candidates per image** (:func:`vanishing_candidates`): sequential RANSAC on pairs of
   segments (drawn with probability ∝ length), a hypothesis scored by the total length of the
   segments whose line passes through it (end points within a tolerance: for a segment of
   length ℓ that is an angle of about 2 tol / ℓ, tighter for long, well-measured segments);
   the best supported hypotheses are refitted (weighted least squares,
   :func:`recon.photos.vanishing.direction_of_segments`), the best after refitting is kept,
   fitted again without what is 3 robust σ off, and its segments leave the search. Points are
   homogeneous throughout: parallel segments give a candidate at infinity, not a division by
   zero. Candidates within half a degree of a stronger one (as rays of a nominal camera) are
   merged into it (:func:`merge_duplicates`).
2. **One direction across images** (:func:`associate`): a vanishing point is the image of a
   point at infinity, so the candidates of one direction in two images satisfy their epipolar
   constraint ṽ_jᵀ F_ij ṽ_i = 0 (:func:`fundamental_matrices`: every pair's F from the tracks'
   projective reconstruction, whose cameras agree with one another; without one, each pair's
   own from OpenCV's USAC/MAGSAC). Round by round, the chain of at most one candidate per image
   whose pairs all satisfy it (chi² with the rays' covariances, and an angle test, which still
   means something for a point almost at infinity) with the most segment length is found by a
   beam search over the images, and its candidates leave the search.

:mod:`recon.photos.directions` takes the chains on: with the projective cameras it makes each
a point at infinity seen by every view, and picks three.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from .segments import lengths
from .vanishing import direction_covariance, direction_of_segments, segment_frame

#: RANSAC hypotheses (the best supported) refitted before one is kept: the first alone can be
#: pulled off by one long stray segment that its refit then keeps
LOCAL_OPTIMIZATIONS = 8
#: candidates kept per image
CANDIDATES = 8
#: partial chains kept by the beam search that joins one direction across the images
BEAM = 64
#: candidates of one image closer than this (degrees, nominal camera) are one direction
DUPLICATE_DEG = 0.5
#: chi-square (1 dof) under which two images' candidates satisfy their epipolar constraint
EPIPOLAR_CHI2 = 16.0
#: isotropic slack (degrees, nominal camera) on a candidate's ray in the epipolar test, for
#: what its covariance leaves out: F's own error and the bias of detected segments
SLACK_DEG = 0.5
#: the most (degrees) a candidate's ray may be off the other's epipolar plane in the nominal
#: camera: the test that still means something for a point almost at infinity, whose
#: position (and so chi²) says little
EPIPOLAR_ANGLE_DEG = 5.0


@dataclass(frozen=True)
class Candidate:
    """A vanishing point of one image: ``ray`` (3,) unit, in the nominal camera of
    :func:`recon.photos.vanishing.nominal_frame` (sign arbitrary); its ``covariance`` (3, 3)
    (rank 2, radians²) at the end-point noise the candidates were made with; the segments
    ``members`` (I,) (indices) whose lines pass through it; ``score`` their total length (px)."""

    ray: np.ndarray
    covariance: np.ndarray
    members: np.ndarray
    score: float


@dataclass(frozen=True)
class Association:
    """Chains [{image index: candidate index}], strongest first, and ``scored``: how many partial
    chains the beam search scored (its work: at most rounds × images × beam × candidates, where
    trying every chain would be (candidates + 1) ** images)."""

    chains: list
    scored: int


def residuals(segments: np.ndarray, v: np.ndarray) -> np.ndarray:
    """(H, S) largest distance (px) of each segment's end points (S, 4) from the line through
    its midpoint and each vanishing point v (H, 3), homogeneous pixels (at infinity too)."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    mid = np.c_[0.5 * (seg[:, :2] + seg[:, 2:]), np.ones(len(seg))]
    lines = np.cross(mid[None], np.asarray(v, float).reshape(-1, 3)[:, None])  # (H, S, 3)
    norm = np.maximum(np.linalg.norm(lines[..., :2], axis=-1), 1e-12)
    a = np.abs(np.einsum("hsk,sk->hs", lines, np.c_[seg[:, :2], np.ones(len(seg))]))
    return a / norm


def robust_core(segments: np.ndarray, members: np.ndarray, v: np.ndarray, tol_px: float) -> np.ndarray:
    """The members (indices into segments (S, 4)) whose lines pass within 3 robust σ of the
    point v (3,) homogeneous pixels (σ from their median residual; never under a quarter of
    ``tol_px``)."""
    r = residuals(segments[members], v[None])[0]
    return members[r < max(3.0 * 1.4826 * np.median(r), 0.25 * tol_px)]


def point_of(segments: np.ndarray) -> np.ndarray:
    """The weighted least-squares point (3,) homogeneous pixels, unit, of segments (S, 4)."""
    v = direction_of_segments(segments)
    x = np.linalg.solve(segment_frame(segments), v)
    return x / np.linalg.norm(x)


def _best_hypothesis(seg: np.ndarray, idx: np.ndarray, length: np.ndarray, lines: np.ndarray, tol_px: float,
                     rng: np.random.Generator, samples: int) -> np.ndarray:
    """One round of RANSAC over the free segments ``idx``: the members (indices) of the best
    supported of the ``LOCAL_OPTIMIZATIONS`` best hypotheses after each is refitted."""
    p = length[idx] / length[idx].sum()
    pairs = rng.choice(idx, (samples, 2), p=p)
    pairs = pairs[pairs[:, 0] != pairs[:, 1]]
    v = np.cross(lines[pairs[:, 0]], lines[pairs[:, 1]])
    v /= np.maximum(np.linalg.norm(v, axis=1, keepdims=True), 1e-300)
    inl = residuals(seg[idx], v) < tol_px
    support = inl @ length[idx]
    members, best_support = np.zeros(0, int), -1.0
    for h in np.argsort(-support)[:LOCAL_OPTIMIZATIONS]:  # each refitted, the best support kept
        m = idx[inl[h]]
        for _ in range(3):  # refit by least squares and take the inliers again
            if len(m) < 2:
                break
            m = idx[residuals(seg[idx], point_of(seg[m])[None])[0] < tol_px]
        if length[m].sum() > best_support:
            members, best_support = m, float(length[m].sum())
    return members


def vanishing_candidates(segments: np.ndarray, tol_px: float, rng: np.random.Generator,
                         count: int = CANDIDATES, samples: int = 600) -> list:
    """Up to ``count`` vanishing points of segments (S, 4) px, strongest first, by sequential
    RANSAC (pairs drawn with probability ∝ length). Returns [(v (3,) homogeneous pixels, unit;
    inlier indices (I,); score = their total length)]; a candidate has three or more segments
    and may be at infinity. The segments within ``tol_px`` of a candidate are taken out of the
    search; its point is fitted to those within 3 robust σ of it."""
    seg = np.asarray(segments, float).reshape(-1, 4)
    length = lengths(seg)
    lines = np.cross(np.c_[seg[:, :2], np.ones(len(seg))], np.c_[seg[:, 2:], np.ones(len(seg))])
    free = np.ones(len(seg), bool)
    out = []
    while len(out) < count and free.sum() >= 3:
        members = _best_hypothesis(seg, np.flatnonzero(free), length, lines, tol_px, rng, samples)
        if len(members) < 3:
            break
        free[members] = False  # all of them: none starts another candidate
        core, w = members, point_of(seg[members])
        for _ in range(2):  # the final fit without what is off by more than 3 robust σ
            keep = robust_core(seg, members, w, tol_px)
            if len(keep) < 3:
                break
            core, w = keep, point_of(seg[keep])
        out.append((w, core, float(length[core].sum())))
    return out


def candidate(segments: np.ndarray, members: np.ndarray, frame: np.ndarray, sigma_px: float) -> Candidate:
    """The :class:`Candidate` of ``members`` (indices into segments (S, 4) px): their weighted
    point as a ray of ``frame`` (3, 3) (:func:`recon.photos.vanishing.nominal_frame`) with its
    covariance at end-point noise ``sigma_px``."""
    seg = segments[members]
    r = direction_of_segments(seg, frame)
    return Candidate(r, direction_covariance(seg, r, frame, sigma_px), np.asarray(members), float(lengths(seg).sum()))


def angle_deg(r: np.ndarray, s: np.ndarray) -> float:
    """Angle (degrees, 0-90) between the lines of rays r and s (3,)."""
    c = abs(r @ s) / (np.linalg.norm(r) * np.linalg.norm(s))
    return float(np.degrees(np.arccos(min(c, 1.0))))


def merge_duplicates(cands: list, segments: np.ndarray, tol_px: float, frame: np.ndarray, sigma_px: float) -> list:
    """Candidates [Candidate] of one image with those within ``DUPLICATE_DEG`` of a stronger one
    merged into it: the union of their segments refitted. A group of parallel edges that
    sequential RANSAC split (a lens, a stepped facade) is one direction."""
    out = []
    for c in sorted(cands, key=lambda c: -c.score):
        for k, w in enumerate(out):
            if angle_deg(c.ray, w.ray) < DUPLICATE_DEG:
                union = np.union1d(w.members, c.members)
                core = robust_core(segments, union, point_of(segments[union]), tol_px)
                if len(core) >= 3:
                    out[k] = candidate(segments, core, frame, sigma_px)
                break
        else:
            out.append(c)
    return sorted(out, key=lambda c: -c.score)


def fundamental_matrices(observations: np.ndarray, cameras: np.ndarray | None = None,
                         normalized_from_pixel: np.ndarray | None = None) -> dict:
    """{(i, j): F (3, 3) with x_jᵀ F x_i = 0}, pixels.

    With ``cameras`` (M, 3, 4), a projective reconstruction of the tracks mapping to the frame
    ``normalized_from_pixel`` (3, 3) takes pixels to: F of every pair from them. They come from a
    bundle adjustment over all views, so they agree with one another; a pair's own F can be
    far off where the two views share few tracks, or tracks near one plane (a wall and the
    ground, seen from far apart). Otherwise from the observations (M, N, 2) px (NaN where
    unseen), for the pairs sharing 16 tracks or more, by OpenCV's USAC/MAGSAC."""
    M = observations.shape[0]
    F = {}
    if cameras is not None:
        from ..projective import fundamental_from_cameras

        T = np.eye(3) if normalized_from_pixel is None else np.asarray(normalized_from_pixel, float)
        for i in range(M):
            for j in range(i + 1, M):
                Fij = T.T @ fundamental_from_cameras(cameras[i], cameras[j]) @ T
                Fij /= np.linalg.norm(Fij)
                F[(i, j)], F[(j, i)] = Fij, Fij.T
        return F
    seen = np.isfinite(observations[..., 0])
    for i in range(M):
        for j in range(i + 1, M):
            both = seen[i] & seen[j]
            if both.sum() < 16:
                continue
            Fij, mask = cv2.findFundamentalMat(observations[i, both], observations[j, both], cv2.USAC_MAGSAC,
                                               1.0, 0.9999, 10000)
            if Fij is None or Fij.shape != (3, 3):
                continue
            F[(i, j)] = Fij
            F[(j, i)] = Fij.T
    return F


def epipolar_chi2(F_rays: np.ndarray, a: Candidate, b: Candidate, slack_rad: float) -> float:
    """chi² of r_bᵀ F r_a = 0 for the rays of candidates a and b, F_rays (3, 3) their epipolar
    geometry between the nominal cameras' rays, each ray's covariance widened by an isotropic
    ``slack_rad`` (radians) in its tangent plane."""
    ga, gb = F_rays.T @ b.ray, F_rays @ a.ray
    e = float(b.ray @ F_rays @ a.ray)
    Pa, Pb = np.eye(3) - np.outer(a.ray, a.ray), np.eye(3) - np.outer(b.ray, b.ray)
    var = ga @ (a.covariance + slack_rad**2 * Pa) @ ga + gb @ (b.covariance + slack_rad**2 * Pb) @ gb
    return e * e / max(var, 1e-300)


def epipolar_angle_deg(F_rays: np.ndarray, ra: np.ndarray, rb: np.ndarray) -> float:
    """The larger of the two angles (degrees) of ray ra (3,) from rb's epipolar plane and of rb
    from ra's, F_rays (3, 3) between the nominal cameras' rays."""
    ra, rb = ra / np.linalg.norm(ra), rb / np.linalg.norm(rb)
    la, lb = F_rays.T @ rb, F_rays @ ra  # epipolar planes' normals in image a and in image b
    s = max(abs(ra @ la) / max(np.linalg.norm(la), 1e-300), abs(rb @ lb) / max(np.linalg.norm(lb), 1e-300))
    return float(np.degrees(np.arcsin(min(s, 1.0))))


def rays_fundamental(F: dict, frame: np.ndarray) -> dict:
    """{(i, j): F (3, 3)} of pixels as the same epipolar geometry between rays of ``frame``."""
    Ninv = np.linalg.inv(frame)
    return {k: Ninv.T @ Fij @ Ninv for k, Fij in F.items()}


def _compatibility(candidates: list, F_rays: dict) -> dict:
    """{(i, j): (C_i, C_j) bool} for i < j: candidates a of image i and b of image j can be one
    direction (their epipolar constraint holds within their covariances and slack, chi², and
    within ``EPIPOLAR_ANGLE_DEG``); all True where a pair has no epipolar geometry."""
    M = len(candidates)
    slack = np.radians(SLACK_DEG)
    ok = {}
    for i in range(M):
        for j in range(i + 1, M):
            if (i, j) not in F_rays:
                ok[i, j] = np.ones((len(candidates[i]), len(candidates[j])), bool)
                continue
            Fij = F_rays[(i, j)]
            ok[i, j] = np.array([[epipolar_chi2(Fij, a, b, slack) < EPIPOLAR_CHI2
                                  and epipolar_angle_deg(Fij, a.ray, b.ray) < EPIPOLAR_ANGLE_DEG
                                  for b in candidates[j]] for a in candidates[i]],
                                bool).reshape(len(candidates[i]), len(candidates[j]))
    return ok


def associate(candidates: list, F_rays: dict, beam: int = BEAM, rounds: int = 3) -> Association:
    """Directions across images from per-image candidates [[Candidate, ...] per image] and the
    epipolar geometry ``F_rays`` {(i, j): F between rays} (:func:`rays_fundamental`). Up to
    ``rounds`` times: the chain of at most one candidate per image (two images or more) whose
    every pair is compatible (:func:`_compatibility`) and whose candidates have the most score,
    by a beam search over the images (the ``beam`` best partial chains kept); its candidates
    then leave the search. Stops early when no chain of two images is left."""
    M = len(candidates)
    ok = _compatibility(candidates, F_rays)
    used = [set() for _ in range(M)]
    chosen, scored = [], 0
    for _ in range(rounds):
        states = [(0.0, {})]
        for m in range(M):
            grown = list(states)
            for score, chain in states:
                for c in range(len(candidates[m])):
                    if c not in used[m] and all(ok[k, m][kc, c] for k, kc in chain.items()):
                        grown.append((score + candidates[m][c].score, {**chain, m: c}))
                        scored += 1
            grown.sort(key=lambda sc: (-sc[0], -len(sc[1])))
            states = [(0.0, {})] + [sc for sc in grown if sc[1]][: beam - 1]  # the empty chain stays
        best = next((c for _, c in states if len(c) >= 2), None)
        if best is None:
            break
        chosen.append(best)
        for m, c in best.items():
            used[m].add(c)
    return Association(chosen, scored)


def image_candidates(segments: np.ndarray, tol_px: float, rng: np.random.Generator, frame: np.ndarray,
                     sigma_px: float) -> list:
    """[Candidate] of one image's segments (S, 4) px (:func:`vanishing_candidates`, then
    :func:`merge_duplicates`), rays of ``frame``, covariances at end-point noise ``sigma_px``."""
    if len(segments) < 3:
        return []
    cands = [candidate(segments, m, frame, sigma_px) for _, m, _ in vanishing_candidates(segments, tol_px, rng)]
    return merge_duplicates(cands, segments, tol_px, frame, sigma_px)
