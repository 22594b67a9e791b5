"""Per scenario, the engine's inputs from a scene: observations, A/B pairs, planar faces.

Each scenario turns the workspace's verified matches and the labels into one
:class:`ScenarioInputs`; a new scenario is a function here, an entry in
:data:`SCENARIO_INPUTS` and in :data:`SUPPORTED_SCENARIOS` (and, if A is a similarity or a
rigid motion, in :data:`SIMILARITY_SCENARIOS` / :data:`RIGID_SCENARIOS`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ReconError
from .images import LazyImages, is_before_after
from .workspace import Workspace, say

SUPPORTED_SCENARIOS = ("similar", "affine", "mirror", "moving", "vanishing")
SIMILARITY_SCENARIOS = ("similar", "mirror", "moving")  # A is a similarity, reflection or rigid motion
RIGID_SCENARIOS = ("mirror", "moving")  # and of scale 1: a mirror image, the object after it moved

#: the random stream of line detection's RANSAC (the result is reproducible)
LINE_DETECTION_SEED = 0


@dataclass(frozen=True)
class ScenarioInputs:
    """What the engine gets from a scene, whatever the scenario: view ``names`` (M,) and
    ``view_of`` {photo name: view index}; ``observations`` (M, N, 2) pixels (NaN unseen);
    ``pairs`` (P, 2) columns (i on A, j on B); ``faces`` column index arrays on one plane each;
    ``keypoint`` (M, N) keypoint of each column (-1 none); ``at_infinity`` (N,) bool;
    ``diagnostics`` extra entries for report.json; ``covariance`` (M, N, 2, 2) pixels² of the
    observations less certain than a keypoint (NaN for keypoints), or None; ``undistorted``
    (N,) bool columns observed free of lens distortion (vanishing points), or None;
    ``appearance`` (P,) int8 the pairs' appearance test (:func:`recon.photos.refine.verify_pairs`:
    1 alike, 2 loosely alike, 0 not alike, -1 not compared), None before it ran."""

    names: list
    view_of: dict
    observations: np.ndarray
    pairs: np.ndarray
    faces: list
    keypoint: np.ndarray
    at_infinity: np.ndarray
    diagnostics: dict
    covariance: np.ndarray | None = None
    undistorted: np.ndarray | None = None
    photo_keypoint: np.ndarray | None = None  # (P, N) per photo when photos are not views (moving)
    appearance: np.ndarray | None = None


def check_scenario(labels, photos: list[str] | None = None) -> None:
    """Refuse labels whose scenario the photos' layout (``photos`` (P,) names) or lines do not
    fit, or that ``recon run`` does not handle."""
    if photos is not None and (labels.scenario == "moving") != is_before_after(photos):
        raise ReconError(
            "bad_layout",
            "The moving scenario takes images/before/ and images/after/ (the same file names, one "
            "per fixed camera); other scenarios take the photos directly in images/."
            if labels.scenario == "moving" else
            f"images/ holds before/ and after/ (the moving scenario) but labels.json says {labels.scenario!r}.",
        )
    if photos is not None and labels.scenario == "vanishing":
        from .vanishing import vanishing_observations

        if labels.lines:
            vanishing_observations(labels, photos)  # refuses missing or parallel lines up front
        else:
            _check_detection_regions(labels, photos)
    if labels.scenario not in SUPPORTED_SCENARIOS:
        raise ReconError(
            "unsupported_scenario",
            f"recon run handles the scenarios {SUPPORTED_SCENARIOS} so far; {labels.scenario!r} works "
            "through the library (recon.stratified_reconstruction) with your own correspondences.",
        )


def scenario_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """The engine's inputs for the labels' scenario, from the workspace's verified matches."""
    return SCENARIO_INPUTS.get(labels.scenario, _affine_inputs)(ws, labels, photos)


def scene_pairs(ws: Workspace, labels, names: list, *, search: bool = True):
    """Tracks of the scene and the automatic A/B pairs, after the user's exclusions.

    Reads the verified matches of the workspace database (``recon match``). Matches joining A in
    one image to B in another are not scene matches: they leave the tracks and vote for pairs.
    With ``search=False`` (mirror: ordinary descriptors give no mirror pairs) only the tracks
    and the objects' faces are made.

    Returns
    -------
    (Tracks, AffinePairs)
    """
    from .colmap_db import read_features
    from .pairs import (AffinePairs, correspondences_from_polygons, distinct_groups, drop_excluded,
                        object_faces, split_cross_object_matches)
    from .object_matches import with_object_matches
    from .tracks import build_tracks

    features = read_features(ws.work_path("database.db"), names)
    scene_features, cross = split_cross_object_matches(features, labels)
    scene_features = with_object_matches(scene_features, labels)  # what A's copy hid from COLMAP's ratio test
    tracks = build_tracks(scene_features)
    found = (correspondences_from_polygons(scene_features, tracks, labels, cross_matches=cross) if search
             else AffinePairs(np.zeros((0, 2), int), []))
    # faces of each object between views (joint rank-4 homographies) and of the A/B search
    faces = distinct_groups(object_faces(tracks.observations, names, labels) + list(found.faces), 16)
    found = replace(found, faces=faces)
    return tracks, drop_excluded(found, tracks.observations, names, labels.excluded)


def _photos_size(ws: Workspace) -> tuple:
    """(width, height) of the workspace's photos (the photos stage's manifest)."""
    from .photoset import read_manifest

    return tuple(read_manifest(ws.work_path("photos.json"))["size"])


def _views_are_photos(photos: list) -> dict:
    return {n: m for m, n in enumerate(photos)}


def _affine_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """similar / affine: the tracks and the automatic A/B pairs."""
    tracks, found = scene_pairs(ws, labels, photos)
    return ScenarioInputs(photos, _views_are_photos(photos), tracks.observations, found.pairs,
                          list(found.faces), tracks.keypoint, np.zeros(tracks.observations.shape[1], bool), {})


def _mirror_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """mirror: the tracks and A/B pairs from mirrored descriptors only. Ordinary A/B matches are
    not mirror correspondences: on a symmetric facade they join each window to its translate
    and outvote the mirrored ones."""
    from .pairs import drop_excluded, mirror_pairs

    tracks, found = scene_pairs(ws, labels, photos, search=False)
    mirrored, diag = mirror_pairs(LazyImages(ws.photo_dir, photos), photos, tracks, labels)
    mirrored = drop_excluded(mirrored, tracks.observations, photos, labels.excluded)
    return ScenarioInputs(photos, _views_are_photos(photos), tracks.observations, mirrored.pairs,
                          list(found.faces) + list(mirrored.faces), tracks.keypoint,
                          np.zeros(tracks.observations.shape[1], bool), {"mirror_pairs": diag})


def _moving_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """moving: one view per camera (named by its before photo), static points merged, the pairs
    from before to after, and WH02's check of the static/moved split."""
    from .colmap_db import read_features
    from .moving import moved_planes, moving_scene, with_proposed_outlines

    features = read_features(ws.work_path("database.db"), photos)
    labels, proposed = with_proposed_outlines(labels, features)
    if proposed is not None:
        say(f"moving: no outline of the moved object in {', '.join(proposed['photos'])}: using recon's proposal "
            "(the convex hull of the features on planes that left the static scene's family)")
    ms = moving_scene(features, labels)
    names = photos[: len(photos) // 2]
    diagnostics = {"moved_planes": moved_planes(ms, [n.split("/", 1)[1] for n in names])}
    if proposed is not None:
        diagnostics["proposed_outlines"] = proposed
    return ScenarioInputs(
        names, {n: m % len(names) for m, n in enumerate(photos)}, ms.observations, ms.pairs, ms.faces,
        ms.keypoint[: len(names)], np.zeros(ms.observations.shape[1], bool), diagnostics, photo_keypoint=ms.keypoint,
    )


def _vanishing_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """vanishing: the tracks plus three vanishing points (points at infinity) from the drawn
    lines; X = {V1, V2, V3, p4, p5}, Y = {V1, V2, V3, p6, p7} with four well-spread tracks."""
    from .colmap_db import read_features
    from .tracks import build_tracks
    from .vanishing import observations_from_lines, ordinary_tracks

    tracks = build_tracks(read_features(ws.work_path("database.db"), photos))
    M, N = tracks.observations.shape[:2]
    size = tuple(_photos_size(ws))
    undistort, diagnostics, proj = _lens_of_tracks(tracks.observations, size)
    if not labels.lines:
        labels, diagnostics["detected_lines"] = detect_lines(ws, labels, photos, tracks.observations, undistort,
                                                             proj)
    vp = observations_from_lines(labels, photos, undistort)
    diagnostics["vanishing_points"] = {  # what the engine was given, per image and direction (px, undistorted)
        n: [p.tolist() if np.isfinite(p[0]) else None for p in vp.points[m]] for m, n in enumerate(photos)}
    diagnostics["vanishing_at_infinity"] = {n: vp.at_infinity[m].tolist() for m, n in enumerate(photos)}
    observations = np.concatenate([tracks.observations, vp.points], axis=1)
    covariance = np.concatenate([np.full((M, N, 2, 2), np.nan), vp.covariance], axis=1)
    # from the observations the projective adjustment kept: an outlier track loses its views there
    p4, p5, p6, p7 = ordinary_tracks(proj.without_outliers(tracks.observations), image_size=size)
    v = N + np.arange(3)
    pairs = np.array([[v[0], v[0]], [v[1], v[1]], [v[2], v[2]], [p4, p6], [p5, p7]])
    at_infinity = np.zeros(N + 3, bool)
    at_infinity[v] = True
    keypoint = np.concatenate([tracks.keypoint, -np.ones((len(photos), 3), int)], axis=1)
    return ScenarioInputs(photos, _views_are_photos(photos), observations, pairs, [], keypoint,
                          at_infinity, diagnostics, covariance, undistorted=at_infinity)


#: scenario -> how its photos and labels become the engine's inputs (similar/affine: the default)
SCENARIO_INPUTS = {"mirror": _mirror_inputs, "moving": _moving_inputs, "vanishing": _vanishing_inputs}


def _lens_of_tracks(observations: np.ndarray, size: tuple):
    """λ about the image centre from the tracks (M, N, 2) alone in images of ``size`` (width,
    height) (the projective bundle adjustment the engine runs), and a function undistorting
    pixels (..., 2) with it: the vanishing points are then intersections of undistorted lines,
    and the engine leaves them undistorted. Returns (function, {"lines_undistorted_with":
    {...}}, the projective reconstruction, whose cameras hold the views' epipolar geometry)."""
    from ..linalg import undistort_radial
    from ..projective import projective_reconstruction
    w, h = size
    center, scale = np.array([(w - 1) / 2.0, (h - 1) / 2.0]), 0.5 * float(np.hypot(w, h))
    proj = projective_reconstruction(observations, rng=np.random.default_rng(0), huber=2.0, radial_center=center,
                                     radial_scale=scale, reject_outliers=True)
    lam = float(proj.radial)

    def undistort(x: np.ndarray) -> np.ndarray:
        return undistort_radial(np.asarray(x, float), lam, center, scale)

    return undistort, {"lines_undistorted_with": {"lambda": lam, "center_px": center.tolist(),
                                                  "radius_scale_px": scale}}, proj


def _check_detection_regions(labels, photos: list) -> None:
    """Without drawn lines every image needs polygon A, the region to find them in."""
    missing = [n for n in photos if "A" not in labels.polygons.get(n, {})]
    if missing:
        raise ReconError(
            "too_few_lines",
            f"labels.json has no lines and no polygon A in {', '.join(missing[:3])}: draw the lines (two or more "
            "segments per direction), or outline the building (A) in every image so that recon can find them.",
        )


def detect_lines(ws: Workspace, labels, photos: list, observations: np.ndarray, undistort=None, projective=None):
    """labels.json gives no lines: find them inside each image's polygon A
    (:mod:`recon.photos.directions`); ``projective``, the tracks' projective reconstruction
    (made here with ``undistort`` when not given), joins the directions across the images and
    decides which three can be the plane at infinity. Returns the labels with the lines and
    their estimated end-point noise, and the diagnostics entry: the segments per direction per
    image, the noise and the vanishing points (px)."""
    import cv2

    from .directions import detect_vanishing_lines

    _check_detection_regions(labels, photos)
    if projective is None:
        undistort, _, projective = _lens_of_tracks(observations, _photos_size(ws))
    say("vanishing: no lines in labels.json, finding them with OpenCV's line segment detector inside polygon A ...")
    grays = [cv2.imread(os.path.join(ws.photo_dir, n), cv2.IMREAD_GRAYSCALE) for n in photos]
    seen = np.isfinite(projective.without_outliers(observations)[..., 0])
    found = detect_vanishing_lines(grays, [labels.polygons[n]["A"] for n in photos], observations,
                                   np.random.default_rng(LINE_DETECTION_SEED), undistort=undistort,
                                   cameras=projective.cameras, normalized_from_pixel=projective.normalized_from_pixel,
                                   points=projective.points, seen=seen, names=photos)
    del grays
    lines = {photos[m]: segs for m, segs in found.lines.items()}
    diag = {
        "sigma_px": found.sigma_px,
        "sigma_scatter_px": found.sigma_scatter_px,
        "covariance_scale": found.covariance_scale,
        "segments": {n: [len(s) for s in lines[n]] for n in photos},
        "support": {n: found.support[m].tolist() for m, n in enumerate(photos)},
        "directions": found.directions,
        "vanishing_points_px": {n: found.points[m].tolist() for m, n in enumerate(photos)},
        "lines": {n: [np.round(s, 2).tolist() for s in lines[n]] for n in photos},
    }
    say("vanishing: " + ", ".join(f"{n}: {'/'.join(str(c) for c in diag['segments'][n])}" for n in photos)
        + f" segments per direction; end-point noise {found.sigma_px:.2f} px")
    return replace(labels, lines=lines, line_sigma_px=found.sigma_px), diag


def refined_inputs(ws: Workspace, sc: ScenarioInputs, photos: list) -> ScenarioInputs:
    """The scenario's inputs with the keypoint observations refined by patch alignment
    (:mod:`recon.photos.refine`; its counts in ``diagnostics["refinement"]``), and without the
    columns left in fewer than two views. Photo p is a photo of view ``sc.view_of[photos[p]]``;
    an observation's photo is the first of its view holding its column's keypoint."""
    from .refine import refine_observations

    photo, frames = _keypoint_frames(ws, sc, photos)
    grey = _greys(ws, photos)
    say(f"reconstruct: refining {int((photo >= 0).sum())} observations by patch alignment ...")
    ref = refine_observations(grey, photo, sc.observations, frames, sc.pairs, faces=sc.faces)
    sc = replace(sc, appearance=_appearance(ref.pairs_tried, ref.pairs_alike, ref.pairs_loose),
                 covariance=_with_uncertain(sc.covariance, ref.uncertain))
    keep = np.isfinite(ref.observations[..., 0]).sum(axis=0) >= 2
    keep |= np.asarray(sc.at_infinity, bool)  # (seen in one view, they are still directions)
    diagnostics = dict(sc.diagnostics, refinement=dict(ref.diagnostics(), num_tracks_dropped=int((~keep).sum())))
    d = diagnostics["refinement"]
    say(f"reconstruct: {d['num_refined']} observations aligned (median move {d['median_shift_px']:.2f} px), "
        f"{d['num_rejected']} dropped as not matching their track ({d['num_uncertain']} kept as less certain), "
        f"{d['num_pairs_refined']} of {d['num_pairs']} pairs aligned, in {d['seconds']:.1f} s")
    return _keep_columns(replace(sc, observations=ref.observations, diagnostics=diagnostics), keep)


#: the covariance (pixels², per coordinate) of an observation whose patch matched its track's only
#: loosely (:func:`recon.photos.refine.refine_observations`), kept where its keypoint is: on two
#: benchmark scenes such observations lie 0.45 and 0.23 px from their point (median; 2.1 and
#: 3.3 px at the 90th percentile), aligned ones 0.22 and 0.30 px (1.0 and 1.3 px); σ = 0.7 px,
#: against a keypoint's 0.2-0.3 px (the projective RMS the metric adjustment weighs it by)
UNCERTAIN_VARIANCE = 0.5


def _with_uncertain(covariance: np.ndarray | None, uncertain: np.ndarray | None) -> np.ndarray | None:
    """``covariance`` (M, N, 2, 2) or None, with :data:`UNCERTAIN_VARIANCE` times the identity
    where ``uncertain`` (M, N) bool and none was given."""
    if uncertain is None or not uncertain.any():
        return covariance
    out = np.full(uncertain.shape + (2, 2), np.nan) if covariance is None else np.array(covariance, float)
    fill = uncertain & ~np.isfinite(out[..., 0, 0])
    out[fill] = UNCERTAIN_VARIANCE * np.eye(2)
    return out


def compared_inputs(ws: Workspace, sc: ScenarioInputs, photos: list) -> ScenarioInputs:
    """``sc`` with the pairs' appearance test (:func:`recon.photos.refine.verify_pairs`) and
    nothing moved: what ``--no-refine`` runs instead of :func:`refined_inputs`."""
    from .refine import verify_pairs

    photo, frames = _keypoint_frames(ws, sc, photos)
    first = verify_pairs(_greys(ws, photos), photo, sc.observations, frames, sc.pairs, faces=sc.faces)
    return replace(sc, appearance=_appearance(first.tried, first.alike, first.loose))


def _greys(ws: Workspace, photos: list) -> list:
    """The workspace's ``photos`` as 8-bit grey (H, W) images, decoded one at a time: ECC takes
    8-bit images as they are (it works in float inside, the same alignments), and 50 photos of
    24 MP are then 1.2 GB, not 8 GB of colour and float copies."""
    import cv2

    return [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in LazyImages(ws.photo_dir, photos)]


def widened_inputs(ws: Workspace, sc: ScenarioInputs, labels, photos: list) -> ScenarioInputs | None:
    """``sc`` (similar / affine / mirror, views = photos) with the pairs of an affine-invariant
    search added (:func:`recon.photos.pairs.affine_invariant_pairs`, B's texture flipped in a
    mirror scene; the user's exclusions applied, each track in one pair at most, the pairs
    ``sc`` had first) and the appearance test run on them all; None when the search adds no
    pair."""
    from .pairs import AffinePairs, affine_invariant_pairs, drop_excluded

    found = affine_invariant_pairs(LazyImages(ws.photo_dir, photos), sc.names, sc.observations, labels,
                                   mirrored=labels.scenario == "mirror")
    found = drop_excluded(found, sc.observations, sc.names, labels.excluded)
    taken_a, taken_b = set(sc.pairs[:, 0].tolist()), set(sc.pairs[:, 1].tolist())
    new = np.array([(i, j) for i, j in found.pairs if i not in taken_a and j not in taken_b], int).reshape(-1, 2)
    say(f"reconstruct: {len(new)} more pairs from affine-invariant matching ({len(found.pairs)} found)")
    if not len(new):
        return None
    wide = replace(sc, pairs=np.vstack([sc.pairs, new]), faces=list(sc.faces) + list(found.faces),
                   diagnostics=dict(sc.diagnostics, affine_invariant_pairs=int(len(new))))
    return compared_inputs(ws, wide, photos)


def _appearance(tried: np.ndarray, alike: np.ndarray, loose: np.ndarray | None = None) -> np.ndarray:
    """(P,) int8: 1 alike, 2 compared and alike only loosely, 0 compared and not alike, -1 not
    compared."""
    out = np.where(tried, 0, -1).astype(np.int8)
    if loose is not None:
        out[loose] = 2  # compared (a correlation was measured) and under the alike bound
    out[alike] = 1
    return out


#: the appearance test of the automatic pairs (recon.photos.refine): the patches of a correct
#: pair agree to a correlation of 0.9 after the local affine map; on the bundled rendered scenes
#: 84-97 % of the pairs compared do, and 0 % where every pair joined a face to a different
#: face. Under this share of alike pairs the automatic pairs are not trusted at all.
MIN_ALIKE_SHARE = 0.25
#: and fewer alike pairs than this is no evidence either way (the 3-D homography needs five)
MIN_ALIKE = 5


#: the scenarios whose loosely alike pairs count as not compared (kept when the pairs are
#: trusted); elsewhere they count as not alike. A mirror scene's pairs are proposed by its
#: symmetry homologies and by reflected descriptors, and there the loose ones were wrong: the
#: bundled mirror sample's 3-D map was then no reflection, and benchmark seed 28 was refused
#: (metric_upgrade_failed), both solved with them counted unlike.
LOOSE_PAIR_SCENARIOS = ("similar", "affine", "moving")


def verified_pairs(sc: ScenarioInputs, num_manual: int, *, keep_loose: bool = True) -> ScenarioInputs:
    """``sc`` with only the automatic pairs whose patches agree (and those that could not be
    compared, when most of those compared agree). When too few agree (under
    ``MIN_ALIKE_SHARE`` of those compared, or fewer than ``MIN_ALIKE``), every automatic pair
    is dropped, and with fewer than five ``num_manual`` pairs left the scene is refused
    (``pairs_not_verified``). Counts in ``diagnostics["pair_appearance"]``.

    The share is a test of the labels (do A and B outline copies of one object?), and the pairs
    of the first matching answer it: the affine-invariant search that widens them
    (``diagnostics["affine_invariant_pairs"]``, the last pairs) draws many candidates that do
    not look alike, and should not make the first matching's pairs untrusted (an affine
    benchmark scene: 12 of 15 alike, then 12 of 49 with the widening's). So the share is also
    taken over the first pairs alone, and either passing is enough.

    A pair alike only loosely (``appearance`` 2: a right pair of a face foreshortened far more in
    B than in A correlates so) counts as not compared with ``keep_loose``, else as not alike."""
    if sc.appearance is None or not len(sc.pairs):
        return sc
    a = np.where(sc.appearance == 2, -1 if keep_loose else 0, sc.appearance).astype(np.int8)
    compared, alike = int((a >= 0).sum()), int((a == 1).sum())
    share = alike / compared if compared else 0.0
    first = a[:len(a) - int(sc.diagnostics.get("affine_invariant_pairs", 0))]
    first_share = float((first == 1).sum() / max(int((first >= 0).sum()), 1))
    trusted = alike >= MIN_ALIKE and max(share, first_share) >= MIN_ALIKE_SHARE
    keep = (a == 1) | ((a == -1) & trusted) if trusted else np.zeros(len(a), bool)
    diag = {"num_pairs": int(len(a)), "num_compared": compared, "num_alike": alike, "alike_share": round(share, 4),
            "first_matching_alike_share": round(first_share, 4), "min_alike_share": MIN_ALIKE_SHARE,
            "trusted": bool(trusted), "num_kept": int(keep.sum()),
            "num_loose": int((sc.appearance == 2).sum()), "loose_kept": bool(keep_loose)}
    say(f"reconstruct: {alike} of {compared} automatic pairs look alike after alignment"
        + ("" if trusted else ": not trusted, all automatic pairs dropped"))
    if not trusted and num_manual < 5:
        raise ReconError(
            "pairs_not_verified",
            f"The features inside A and B do not look alike after alignment ({alike} of {compared} automatic "
            "pairs agree): label matching faces (A and B must outline copies of the same object, or of its "
            "mirror image), or add manual pairs in recon label.",
        )
    return replace(sc, pairs=sc.pairs[keep], appearance=a[keep], diagnostics=dict(sc.diagnostics, pair_appearance=diag))


def _keypoint_frames(ws: Workspace, sc: ScenarioInputs, photos: list):
    """The photo each observation is refined in ((M, N) int, -1 none: the first photo of its
    view holding its column's keypoint) and that keypoint's affine frame ((M, N, 2, 2), NaN
    none)."""
    from .colmap_db import read_keypoint_frames

    kp = sc.keypoint if sc.photo_keypoint is None else sc.photo_keypoint  # (P, N)
    M, N = sc.observations.shape[:2]
    photo = -np.ones((M, N), int)
    for p in reversed(range(len(photos))):  # the first photo of a view wins
        m = sc.view_of[photos[p]]
        photo[m, kp[p] >= 0] = p
    frames_of = read_keypoint_frames(ws.work_path("database.db"), photos)
    frames = np.full((M, N, 2, 2), np.nan)
    for p, of_photo in enumerate(frames_of):
        m, n = np.nonzero(photo == p)
        frames[m, n] = of_photo[kp[p, n]]
    return photo, frames


def _keep_columns(sc: ScenarioInputs, keep: np.ndarray) -> ScenarioInputs:
    """``sc`` with only the columns ``keep`` (N,) bool: the pairs and faces renumbered, those
    that lose a column (faces: fall under four) dropped."""
    new = np.cumsum(keep) - 1
    new[~keep] = -1
    pairs = new[np.asarray(sc.pairs, int).reshape(-1, 2)]
    kept = np.all(pairs >= 0, axis=1)

    def cols(a):
        return None if a is None else a[:, keep]

    return replace(
        sc, observations=sc.observations[:, keep], pairs=pairs[kept],
        appearance=None if sc.appearance is None else sc.appearance[kept],
        faces=[f for f in (new[f][new[f] >= 0] for f in sc.faces) if len(f) >= 4], keypoint=cols(sc.keypoint),
        at_infinity=np.asarray(sc.at_infinity)[keep], covariance=cols(sc.covariance),
        undistorted=None if sc.undistorted is None else np.asarray(sc.undistorted)[keep],
        photo_keypoint=cols(sc.photo_keypoint),
    )
