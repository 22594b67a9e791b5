"""Which views to match densely: stereo pairs chosen from the metric cameras.

A pair is worth matching when its baseline, seen from the scene, gives a useful triangulation
angle (too small: depth is noise; too large: the two images of a surface differ too much for a
block matcher) and its optical axes do not diverge too far (the views share little). Each view
takes part in at most a few pairs (a cap per view), so that the work grows with the number of
views, not with its square.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ReconError


@dataclass(frozen=True)
class PairSelection:
    """``pairs`` (P, 2) view indices (a < b), best first; ``triangulation_deg`` (P,) the angle
    the baseline subtends at the scene; ``axis_deg`` (P,) the angle between the optical axes;
    ``depths`` (M,) the scene depth used per view (units of the cameras)."""

    pairs: np.ndarray
    triangulation_deg: np.ndarray
    axis_deg: np.ndarray
    depths: np.ndarray


#: what a pair's triangulation angle (degrees) may be, and the one preferred
MIN_TRIANGULATION_DEG = 4.0
MAX_TRIANGULATION_DEG = 30.0
BEST_TRIANGULATION_DEG = 15.0
#: optical axes further apart than this (degrees) see too different images for block matching
MAX_AXIS_DEG = 30.0
#: the baseline must make at least this angle (degrees) with each view's optical axis: a camera
#: stepping towards the scene has its epipole in the photo, and rectification would turn it
#: to look sideways, stretching the photo without bound
MIN_BASELINE_AXIS_DEG = 50.0


def camera_centers_from_poses(rotations: np.ndarray, translations: np.ndarray) -> np.ndarray:
    """World positions (M, 3) of cameras with cam_from_world rotations (M, 3, 3) and
    translations (M, 3)."""
    return -np.einsum("mji,mj->mi", rotations, translations)


def scene_depths(rotations: np.ndarray, translations: np.ndarray, points: np.ndarray | None = None) -> np.ndarray:
    """A typical depth (M,) of the scene in each view: the median depth of ``points`` (N, 3) in
    front of it when given, else the median over the other views of where the two optical axes
    pass closest (cameras that look at one scene converge on it). Raises ``ReconError`` when
    neither says anything (parallel axes and no points)."""
    M = len(rotations)
    if points is not None and len(points):
        z = np.einsum("mj,nj->mn", rotations[:, 2], points) + translations[:, 2:3]
        depths = np.array([np.median(zm[zm > 0]) if (zm > 0).any() else np.nan for zm in z])
    else:
        C = camera_centers_from_poses(rotations, translations)
        axes = rotations[:, 2]
        depths = np.full(M, np.nan)
        for m in range(M):
            along = []
            for k in range(M):
                if k == m:
                    continue
                # closest approach of C_m + s a_m and C_k + u a_k: the 2x2 normal equations
                a, b, w = axes[m], axes[k], C[m] - C[k]
                c = a @ b
                if 1 - c * c < 1e-6:  # parallel axes meet nowhere
                    continue
                s = (c * (b @ w) - (a @ w)) / (1 - c * c)
                if s > 0:
                    along.append(s)
            if along:
                depths[m] = np.median(along)
    if not np.isfinite(depths).any():
        raise ReconError("dense_no_pairs", "The cameras' optical axes are parallel and no scene points were given: "
                                           "dense matching cannot tell how far the scene is.")
    return np.where(np.isfinite(depths), depths, np.nanmedian(depths))


def select_pairs(rotations: np.ndarray, translations: np.ndarray, *, max_per_view: int = 2,
                 points: np.ndarray | None = None) -> PairSelection:
    """Stereo pairs among M views (cam_from_world rotations (M, 3, 3), translations (M, 3)).

    A pair qualifies when its triangulation angle (baseline over the views' mean scene depth,
    :func:`scene_depths` with the optional sparse ``points`` (N, 3)) is within
    [``MIN_TRIANGULATION_DEG``, ``MAX_TRIANGULATION_DEG``], its optical axes within
    ``MAX_AXIS_DEG`` and its baseline at ``MIN_BASELINE_AXIS_DEG`` or more from both axes. Pairs are taken best first (triangulation angle nearest
    ``BEST_TRIANGULATION_DEG`` on a log scale) while both views have fewer than ``max_per_view``;
    a view left without any pair then gets its best qualifying one. Raises ``ReconError`` when
    no pair qualifies.
    """
    M = len(rotations)
    depths = scene_depths(rotations, translations, points)
    C = camera_centers_from_poses(rotations, translations)
    axes = rotations[:, 2]
    cand = []
    for a in range(M):
        for b in range(a + 1, M):
            base = float(np.linalg.norm(C[a] - C[b]))
            tri = float(np.degrees(2 * np.arctan2(base / 2, 0.5 * (depths[a] + depths[b]))))
            axis = float(np.degrees(np.arccos(np.clip(axes[a] @ axes[b], -1, 1))))
            along = np.abs(axes[[a, b]] @ (C[b] - C[a])) / max(base, 1e-300)  # cos(baseline, axis)
            sideways = float(np.degrees(np.arccos(np.clip(along.max(), -1, 1)))) >= MIN_BASELINE_AXIS_DEG
            if MIN_TRIANGULATION_DEG <= tri <= MAX_TRIANGULATION_DEG and axis <= MAX_AXIS_DEG and sideways:
                cand.append((abs(np.log(tri / BEST_TRIANGULATION_DEG)), a, b, tri, axis))
    if not cand:
        raise ReconError(
            "dense_no_pairs",
            f"No two of the {M} views make a stereo pair: dense matching needs views whose baseline subtends "
            f"{MIN_TRIANGULATION_DEG:g}-{MAX_TRIANGULATION_DEG:g}° at the scene and whose directions differ by at "
            f"most {MAX_AXIS_DEG:g}°, with a baseline across the views (not towards the scene). Take photos a step "
            "or two apart around the scene.")
    cand.sort()
    count = np.zeros(M, int)
    chosen = []
    for c in cand:
        if count[c[1]] < max_per_view and count[c[2]] < max_per_view:
            chosen.append(c)
            count[[c[1], c[2]]] += 1
    for m in np.flatnonzero(count == 0):
        best = next((c for c in cand if m in (c[1], c[2])), None)
        if best is not None:
            chosen.append(best)
            count[[best[1], best[2]]] += 1
    chosen.sort()
    return PairSelection(np.array([[c[1], c[2]] for c in chosen], int), np.array([c[3] for c in chosen]),
                         np.array([c[4] for c in chosen]), depths)
