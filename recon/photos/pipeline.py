"""`recon run` and its stages: photos and labels → metric point cloud, K, COLMAP comparison, exports.

Every stage reads and writes one workspace (the output folder; intermediate artefacts under
``OUT/.work/``), writes its artefact atomically (a temporary file or folder moved into place), and
is skipped when its artefact is newer than everything it was made from, so stages can be re-run
one at a time:

========== ============================================ =================================
stage      makes                                        from
========== ============================================ =================================
features   .work/database.db, .work/features.done       images/
match      .work/matched (verified matches in the db)   features
reconstruct .work/reconstruction.npz                    match, labels.json
colmap     colmap/ (COLMAP's own default pipeline;      images/
           colmap/pp_refined/: principal point refined)
compare    .work/comparison.json                        reconstruct, colmap
export     points.ply, model/, model_text/,             reconstruct (and compare)
           report.html, report.json
========== ============================================ =================================
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import sys
import time
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ReconError
from ..stratify import stratified_reconstruction
from .labels import load_labels

log = logging.getLogger(__name__)

IMAGE_EXTENSIONS = (".jpg", ".jpeg", ".png", ".tif", ".tiff", ".bmp")
SUPPORTED_SCENARIOS = ("similar", "affine", "mirror", "moving", "vanishing")
STAGES = ("features", "match", "reconstruct", "colmap", "compare", "export")


def list_images(image_dir: str, *, read: bool = True):
    """Sorted image names, the images (BGR, or None when ``read`` is False) and their common size.

    A folder with ``before/`` and ``after/`` (the ``moving`` scenario) gives
    ``before/NAME`` for every camera, then ``after/NAME`` (the same names in both). The photos
    are decoded once while their files are unchanged (the stages of one run share them), so
    the arrays are read-only.
    """
    import cv2

    from .moving import AFTER, BEFORE, photo_names

    if not os.path.isdir(image_dir):
        raise ReconError("missing_images", f"{image_dir} is not a folder of photos.")

    def photos(d):
        return sorted(n for n in os.listdir(d) if n.lower().endswith(IMAGE_EXTENSIONS))

    names = photos(image_dir)
    b, a = os.path.join(image_dir, BEFORE), os.path.join(image_dir, AFTER)
    if not names and os.path.isdir(b) and os.path.isdir(a):
        cams, after = photos(b), photos(a)
        if cams != after:
            raise ReconError(
                "bad_layout",
                f"{b} and {a} must hold the same file names, one per fixed camera; they differ in "
                f"{sorted(set(cams) ^ set(after))[:5]}.",
            )
        if len(cams) < 2:
            raise ReconError("too_few_images", f"{b} holds {len(cams)} photo(s); the moving scenario needs 2 cameras or more.")
        names = photo_names(cams)
    if len(names) < 2:
        raise ReconError("too_few_images", f"{image_dir} holds {len(names)} image(s); recon needs at least 2.")
    paths = [os.path.join(image_dir, n) for n in names]
    stamp = [(p, st.st_mtime_ns, st.st_size) for p, st in ((p, os.stat(p)) for p in paths)]
    cached = _DECODED.get(os.path.abspath(image_dir))
    if cached is None or cached[0] != stamp:
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor() as pool:  # OpenCV decodes without the GIL
            decoded = list(pool.map(lambda p: cv2.imread(p, cv2.IMREAD_COLOR), paths))
        size = None
        for n, path, img in zip(names, paths, decoded, strict=True):
            if img is None:
                raise ReconError("bad_image", f"{n} cannot be read as an image (corrupt or not an image file).")
            if _truncated_jpeg(path):  # OpenCV decodes what there is and fills the rest with grey
                raise ReconError("bad_image", f"{n} is a truncated JPEG (no end-of-image marker): copy it again "
                                              "from the camera.")
            s = (img.shape[1], img.shape[0])
            if size is not None and s != size:
                raise ReconError(
                    "mixed_image_sizes",
                    f"{n} is {s[0]}×{s[1]} but {names[0]} is {size[0]}×{size[1]}: one fixed-zoom camera, one size.",
                )
            size = s
            img.setflags(write=False)  # shared by the stages of this process
        _DECODED.clear()  # one scene's photos at a time
        _DECODED[os.path.abspath(image_dir)] = (stamp, decoded, size)
    _, decoded, size = _DECODED[os.path.abspath(image_dir)]
    return names, (list(decoded) if read else [None] * len(names)), size


#: the photos last decoded, {folder: (their (path, mtime, size) stamp, BGR images, size)}: the
#: stages of one run read them once
_DECODED: dict = {}


def _truncated_jpeg(path: str, tail: int = 4096) -> bool:
    """True for a JPEG file whose last ``tail`` bytes hold no end-of-image marker (FF D9)."""
    if not path.lower().endswith((".jpg", ".jpeg")):
        return False
    with open(path, "rb") as f:
        f.seek(0, os.SEEK_END)
        f.seek(max(0, f.tell() - tail))
        return b"\xff\xd9" not in f.read()


def is_before_after(names: list[str]) -> bool:
    """True for the photos of a before/after scene (:func:`list_images`)."""
    from .moving import BEFORE

    return bool(names) and names[0].startswith(BEFORE + "/")


@dataclass(frozen=True)
class Workspace:
    """Where a scene's stages read and write. ``out`` is the output folder."""

    image_dir: str
    labels_path: str
    out: str
    camera_model: str = "SIMPLE_RADIAL"
    intrinsics: str | None = None
    verbose: bool = False
    matcher: str = "exhaustive"
    overlap: int = 10
    vocab_tree: str | None = None
    refine: bool = True  # sub-pixel refinement of the observations (recon.photos.refine)
    principal_point: str | None = None  # known principal point: "centre" or "U,V" (pixels); None estimates it

    def reconstruction_settings(self) -> str:
        """What, besides its inputs, makes a reconstruction: one changed redoes the stage."""
        return f"refine={self.refine} intrinsics={self.intrinsics} principal_point={self.principal_point}"

    def matching(self) -> str:
        """The matching settings, as the ``matched`` stamp records them."""
        extra = {"sequential": f" overlap={self.overlap}", "vocab_tree": f" tree={self.vocab_tree}"}.get(self.matcher, "")
        return f"{self.matcher}{extra}\n"

    def path(self, *parts: str) -> str:
        return os.path.join(self.out, *parts)

    @property
    def work(self) -> str:
        return self.path(".work")

    def work_path(self, name: str) -> str:
        return os.path.join(self.work, name)

    def image_files(self) -> list[str]:
        names, _, _ = list_images(self.image_dir, read=False)
        return [os.path.join(self.image_dir, n) for n in names]


def _mtime(path: str) -> float:
    if os.path.isdir(path):
        times = [os.path.getmtime(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs]
        return max(times + [os.path.getmtime(path)])
    return os.path.getmtime(path)


def _current(outputs: list[str], inputs: list[str]) -> bool:
    """True when every output exists and is at least as new as every input."""
    if not all(os.path.exists(p) for p in outputs):
        return False
    return min(_mtime(p) for p in outputs) >= max(_mtime(p) for p in inputs)


def _made_with(reconstruction: str) -> str | None:
    """The :meth:`Workspace.reconstruction_settings` the reconstruction in ``reconstruction``
    (.npz) was made with; None for one that does not say."""
    with np.load(reconstruction) as z:
        return str(z["settings"]) if "settings" in z.files else None


def principal_point_pixels(spec: str | None, size: tuple[int, int]) -> tuple[float, float] | None:
    """A known principal point from ``--principal-point``: "centre" (COLMAP's default
    assumption, ((width - 1) / 2, (height - 1) / 2) in recon's pixel convention) or "U,V"
    in pixels inside the image of ``size`` (width, height); None for None."""
    if spec is None:
        return None
    w, h = size
    if str(spec).strip().lower() in ("centre", "center"):
        return (w - 1) / 2.0, (h - 1) / 2.0
    try:
        u, v = (float(x) for x in str(spec).split(","))
    except ValueError:
        u = v = float("nan")
    if not (0 <= u <= w - 1 and 0 <= v <= h - 1):
        raise ReconError("bad_argument", f"--principal-point {spec!r} is neither 'centre' nor 'U,V' pixels inside "
                                         f"the {w}x{h} images (for example 'centre' or '{w // 2},{h // 2}').")
    return u, v


def _replace(tmp: str, final: str) -> None:
    """Move a finished file or folder into place, replacing an older one."""
    if os.path.isdir(final) and not os.path.islink(final):
        old = final + ".old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


def _fresh_database_tmp(db: str) -> str:
    """``db``.tmp with nothing left of an earlier attempt: a stage killed while writing it (Ctrl-C
    in recon label) leaves its SQLite ``-wal`` and ``-shm`` beside it, and SQLite would replay that
    stale log into the next file of the same name."""
    tmp = db + ".tmp"
    for path in (tmp, tmp + "-wal", tmp + "-shm", tmp + "-journal"):
        if os.path.exists(path):
            os.remove(path)
    return tmp


def _timed(ws: Workspace, stage: str, seconds: float) -> None:
    path = ws.work_path("timings.json")
    t = json.load(open(path)) if os.path.exists(path) else {}
    t[stage] = seconds
    with open(path + ".tmp", "w") as f:
        json.dump(t, f)
    os.replace(path + ".tmp", path)


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def stage_features(ws: Workspace, force: bool = False) -> str:
    """SIFT features into ``.work/database.db``; returns its path."""
    from .colmap_db import extract, extraction_threads

    db = ws.work_path("database.db")
    done = ws.work_path("features.done")  # reading a COLMAP database touches it: stamps decide
    if not force and os.path.exists(db) and _current([done], ws.image_files()):
        _say("features: current, skipped")
        return db
    _say("features: COLMAP SIFT ...")
    os.makedirs(ws.work, exist_ok=True)
    import pycolmap  # noqa: F401  loaded before the clock starts, as it is for COLMAP's own stage
    t = time.perf_counter()
    tmp = _fresh_database_tmp(db)
    names, _, size = list_images(ws.image_dir, read=False)
    extract(ws.image_dir, tmp, camera_model=ws.camera_model, verbose=ws.verbose,
            num_threads=extraction_threads(len(names), size))
    _replace(tmp, db)
    with open(done, "w") as f:
        f.write("ok\n")
    _timed(ws, "features", time.perf_counter() - t)
    return db


def stage_match(ws: Workspace, force: bool = False) -> str:
    """Exhaustive verified matching in the database (several models per pair)."""
    from .colmap_db import match

    db = ws.work_path("database.db")
    stamp = ws.work_path("matched")
    if not os.path.exists(db):
        raise ReconError("missing_stage", f"{db} does not exist; run `recon features` first.")
    same = os.path.exists(stamp) and open(stamp).read() == ws.matching()
    if not force and same and _current([stamp], [ws.work_path("features.done")]):
        _say("match: current, skipped")
        return db
    _say(f"match: {ws.matcher}, verified ...")
    t = time.perf_counter()
    tmp = _fresh_database_tmp(db)
    shutil.copyfile(db, tmp)
    if not same and os.path.exists(stamp):  # other settings: start from the features alone
        _clear_matches(tmp)
    match(tmp, verbose=ws.verbose, matcher=ws.matcher, overlap=ws.overlap, vocab_tree=ws.vocab_tree)
    _replace(tmp, db)
    with open(stamp, "w") as f:
        f.write(ws.matching())
    _timed(ws, "match", time.perf_counter() - t)
    return db


def _clear_matches(database: str) -> None:
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        db.clear_matches()
        db.clear_two_view_geometries()
    finally:
        db.close()


def stage_reconstruct(ws: Workspace, force: bool = False) -> str:
    """Tracks, A/B pairs and the stratified reconstruction into ``.work/reconstruction.npz``."""
    out = ws.work_path("reconstruction.npz")
    stamp = ws.work_path("matched")
    if not os.path.exists(stamp):
        raise ReconError("missing_stage", "No verified matches yet; run `recon match` first.")
    if not force and _current([out], [stamp, ws.labels_path]) and _made_with(out) == ws.reconstruction_settings():
        _say("reconstruct: current, skipped")
        return out
    photos, _, size = list_images(ws.image_dir, read=False)
    principal_point = principal_point_pixels(ws.principal_point, size)
    labels = load_labels(ws.labels_path, {n: size for n in photos})
    _check_scenario(labels, photos)
    t = time.perf_counter()
    sc = scenario_inputs(ws, labels, photos)
    # vanishing: K comes from the vanishing points, and on the rendered buildings refining the
    # tracks moved focal, principal point and k1 by 1-3 σ either way; not done there
    if ws.refine and labels.scenario != "vanishing":
        sc = refined_inputs(ws, sc, photos)
    names, view_of = sc.names, sc.view_of
    track_obs, found_pairs, faces, keypoint = sc.observations, sc.pairs, sc.faces, sc.keypoint
    extra_diagnostics = dict(sc.diagnostics)
    obs, manual = _manual_pairs(labels, view_of, track_obs)
    corr = np.vstack([found_pairs, manual]).astype(int)
    cov = None
    if sc.covariance is not None:  # the manual pairs' columns are clicks: as precise as keypoints
        cov = np.full(obs.shape[:2] + (2, 2), np.nan)
        cov[:, : sc.covariance.shape[1]] = sc.covariance
    inf = np.zeros(obs.shape[1], bool)
    inf[: len(sc.at_infinity)] = sc.at_infinity
    undistorted = None
    if sc.undistorted is not None:
        undistorted = np.zeros(obs.shape[1], bool)
        undistorted[: len(sc.undistorted)] = sc.undistorted
    if len(corr) < 5:
        raise ReconError(
            "too_few_correspondences",
            f"Only {len(corr)} point pairs were found between objects A and B; outline both objects in "
            "more images, photograph them with more texture, or click manual pairs.",
        )
    _say(f"reconstruct: {track_obs.shape[1]} tracks, {len(corr)} A/B pairs, stratified ...")
    model = ws.intrinsics or ("general" if len(names) >= 3 else "square_pixels")
    vanishing = labels.scenario == "vanishing"

    def solve(pairs, seed=0, reuse=None):
        return stratified_reconstruction(
            obs, pairs, intrinsics=model, rng=seed, huber=2.0, refine_radial=True, distortion=True,
            undistorted=undistorted,  # vanishing points of undistorted lines: no lens model on them
            image_size=size, max_outlier_fraction=0.05, reject_outliers=True, at_infinity=inf if vanishing else None,
            planes=faces if len(faces) >= 4 else None,  # WH02 check on H_inf (Prop. 5)
            similarity=labels.scenario in SIMILARITY_SCENARIOS, rigid=labels.scenario in RIGID_SCENARIOS,
            reuse=reuse, observation_covariance=cov, principal_point=principal_point,
        )

    res, extra_diagnostics["attempts"] = _solve_with_restarts(solve, corr)
    if labels.scenario in GUIDED_SCENARIOS:
        res, corr, extra_diagnostics["guided_pairs"] = _guided_round(res, solve, obs, corr, len(manual), names,
                                                                     labels)
    hint = intrinsics_hint(res.K, model)
    if hint:
        _say(f"reconstruct: {hint}")
        extra_diagnostics["intrinsics_hint"] = hint
    diagnostics = dict(res.diagnostics, faces={  # the planar faces the span check used
        "num_faces": len(faces), "face_sizes": [int(len(f)) for f in faces]},
        pure_translation=_pure_translation(res, obs, faces, names), **extra_diagnostics)
    used = _observations_used(res, obs)
    tmp = out + ".tmp.npz"
    np.savez(
        tmp, names=np.array(names), size=np.array(size), K=res.K, points=res.points, used=used,
        rotations=res.metric.rotations, translations=res.metric.translations,
        observations=obs, correspondences=corr, inliers=res.affine.inliers,
        keypoint=keypoint, intrinsics_model=np.array(model), scenario=np.array(labels.scenario),
        refined=np.array(bool(ws.refine)), settings=np.array(ws.reconstruction_settings()),
        diagnostics=np.array(json.dumps(diagnostics)),
    )
    _replace(tmp, out)
    _timed(ws, "reconstruct", time.perf_counter() - t)
    return out


@dataclass(frozen=True)
class ScenarioInputs:
    """What the engine gets from a scene, whatever the scenario: view ``names`` (M,) and
    ``view_of`` {photo name: view index}; ``observations`` (M, N, 2) pixels (NaN unseen);
    ``pairs`` (P, 2) columns (i on A, j on B); ``faces`` column index arrays on one plane each;
    ``keypoint`` (M, N) keypoint of each column (-1 none); ``at_infinity`` (N,) bool;
    ``diagnostics`` extra entries for report.json; ``covariance`` (M, N, 2, 2) pixels² of the
    observations less certain than a keypoint (NaN for keypoints), or None; ``undistorted``
    (N,) bool columns observed free of lens distortion (vanishing points), or None."""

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


def _affine_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """similar / affine: the tracks and the automatic A/B pairs."""
    tracks, found = scene_pairs(ws, labels, photos)
    return ScenarioInputs(photos, {n: m for m, n in enumerate(photos)}, tracks.observations, found.pairs,
                          list(found.faces), tracks.keypoint, np.zeros(tracks.observations.shape[1], bool), {})


def _mirror_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """mirror: the tracks and A/B pairs from mirrored descriptors only. Ordinary A/B matches are
    not mirror correspondences: on a symmetric facade they join each window to its translate
    and outvote the mirrored ones."""
    from .pairs import drop_excluded, mirror_pairs

    tracks, found = scene_pairs(ws, labels, photos, search=False)
    _, images, _ = list_images(ws.image_dir)
    mirrored, diag = mirror_pairs(images, photos, tracks, labels)
    mirrored = drop_excluded(mirrored, tracks.observations, photos, labels.excluded)
    return ScenarioInputs(photos, {n: m for m, n in enumerate(photos)}, tracks.observations, mirrored.pairs,
                          list(found.faces) + list(mirrored.faces), tracks.keypoint,
                          np.zeros(tracks.observations.shape[1], bool), {"mirror_pairs": diag})


def _moving_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """moving: one view per camera (named by its before photo), static points merged, the pairs
    from before to after, and WH02's check of the static/moved split."""
    from .colmap_db import read_features
    from .moving import moved_planes, moving_scene

    ms = moving_scene(read_features(ws.work_path("database.db"), photos), labels)
    names = photos[: len(photos) // 2]
    return ScenarioInputs(
        names, {n: m % len(names) for m, n in enumerate(photos)}, ms.observations, ms.pairs, ms.faces,
        ms.keypoint[: len(names)], np.zeros(ms.observations.shape[1], bool),
        {"moved_planes": moved_planes(ms, [n.split("/", 1)[1] for n in names])}, photo_keypoint=ms.keypoint,
    )


def _vanishing_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """vanishing: the tracks plus three vanishing points (points at infinity) from the drawn
    lines; X = {V1, V2, V3, p4, p5}, Y = {V1, V2, V3, p6, p7} with four well-spread tracks."""
    from .colmap_db import read_features
    from .tracks import build_tracks
    from .vanishing import ordinary_tracks, vanishing_observations

    tracks = build_tracks(read_features(ws.work_path("database.db"), photos))
    M, N = tracks.observations.shape[:2]
    size = list_images(ws.image_dir, read=False)[2]
    undistort, diagnostics, proj = _lens_of_tracks(tracks.observations, size)
    if not labels.lines:
        labels, diagnostics["detected_lines"] = detect_lines(ws, labels, photos, tracks.observations, undistort,
                                                             proj)
    points, cov = vanishing_observations(labels, photos, undistort)
    observations = np.concatenate([tracks.observations, points], axis=1)
    covariance = np.concatenate([np.full((M, N, 2, 2), np.nan), cov], axis=1)
    p4, p5, p6, p7 = ordinary_tracks(tracks.observations, image_size=size)
    v = N + np.arange(3)
    pairs = np.array([[v[0], v[0]], [v[1], v[1]], [v[2], v[2]], [p4, p6], [p5, p7]])
    at_infinity = np.zeros(N + 3, bool)
    at_infinity[v] = True
    keypoint = np.concatenate([tracks.keypoint, -np.ones((len(photos), 3), int)], axis=1)
    return ScenarioInputs(photos, {n: m for m, n in enumerate(photos)}, observations, pairs, [], keypoint,
                          at_infinity, diagnostics, covariance, undistorted=at_infinity)


def refined_inputs(ws: Workspace, sc: ScenarioInputs, photos: list) -> ScenarioInputs:
    """The scenario's inputs with the keypoint observations refined by patch alignment
    (:mod:`recon.photos.refine`; its counts in ``diagnostics["refinement"]``), and without the
    columns left in fewer than two views. Photo p is a photo of view ``sc.view_of[photos[p]]``;
    an observation's photo is the first of its view holding its column's keypoint."""
    import cv2

    from .colmap_db import read_keypoint_frames
    from .refine import refine_observations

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
    _, images, _ = list_images(ws.image_dir)
    grey = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float32) for im in images]
    _say(f"reconstruct: refining {int((photo >= 0).sum())} observations by patch alignment ...")
    ref = refine_observations(grey, photo, sc.observations, frames, sc.pairs)
    observations = ref.observations
    keep = np.isfinite(observations[..., 0]).sum(axis=0) >= 2
    keep |= np.asarray(sc.at_infinity, bool)  # (seen in one view, they are still directions)
    new = np.cumsum(keep) - 1
    new[~keep] = -1
    pairs = new[np.asarray(sc.pairs, int).reshape(-1, 2)]
    diagnostics = dict(sc.diagnostics, refinement=dict(ref.diagnostics(), num_tracks_dropped=int((~keep).sum())))
    d = diagnostics["refinement"]
    _say(f"reconstruct: {d['num_refined']} observations aligned (median move {d['median_shift_px']:.2f} px), "
         f"{d['num_rejected']} dropped as not matching their track, {d['num_pairs_refined']} of {d['num_pairs']} "
         f"pairs aligned, in {d['seconds']:.1f} s")

    def cols(a):
        return None if a is None else a[:, keep]

    return replace(
        sc, observations=observations[:, keep], pairs=pairs[np.all(pairs >= 0, axis=1)],
        faces=[f for f in (new[f][new[f] >= 0] for f in sc.faces) if len(f) >= 4], keypoint=cols(sc.keypoint),
        at_infinity=np.asarray(sc.at_infinity)[keep], diagnostics=diagnostics, covariance=cols(sc.covariance),
        undistorted=None if sc.undistorted is None else np.asarray(sc.undistorted)[keep],
        photo_keypoint=cols(sc.photo_keypoint),
    )


def _lens_of_tracks(observations: np.ndarray, size: tuple):
    """λ about the image centre from the tracks (M, N, 2) alone in images of ``size`` (width,
    height) (the projective bundle adjustment the engine runs), and a function undistorting pixels (..., 2) with it: the
    vanishing points are then intersections of undistorted lines, and the engine leaves them
    undistorted. Returns (function, {"lines_undistorted_with": {...}}, the projective
    reconstruction, whose cameras hold the views' epipolar geometry)."""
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


#: the random stream of line detection's RANSAC (the result is reproducible)
LINE_DETECTION_SEED = 0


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
    (:mod:`recon.photos.lines`); ``projective``, the tracks' projective reconstruction, gives
    the epipolar geometry that joins the directions across the images. Returns the labels with
    the lines and their estimated end-point noise, and the diagnostics entry: the segments per
    direction per image, the noise and the vanishing points (px)."""
    import dataclasses

    import cv2

    from .lines import detect_vanishing_lines

    _check_detection_regions(labels, photos)
    _say("vanishing: no lines in labels.json, finding them with OpenCV's line segment detector inside polygon A ...")
    grays = [cv2.imread(os.path.join(ws.image_dir, n), cv2.IMREAD_GRAYSCALE) for n in photos]
    found = detect_vanishing_lines(grays, [labels.polygons[n]["A"] for n in photos], observations,
                                   np.random.default_rng(LINE_DETECTION_SEED), undistort=undistort,
                                   cameras=None if projective is None else projective.cameras,
                                   normalized_from_pixel=None if projective is None else projective.normalized_from_pixel)
    lines = {photos[m]: segs for m, segs in found.lines.items()}
    diag = {
        "sigma_px": found.sigma_px,
        "sigma_scatter_px": found.sigma_scatter_px,
        "covariance_scale": found.covariance_scale,
        "segments": {n: [len(s) for s in lines[n]] for n in photos},
        "vanishing_points_px": {n: found.points[m].tolist() for m, n in enumerate(photos)},
        "lines": {n: [np.round(s, 2).tolist() for s in lines[n]] for n in photos},
    }
    _say("vanishing: " + ", ".join(f"{n}: {'/'.join(str(c) for c in diag['segments'][n])}" for n in photos)
         + f" segments per direction; end-point noise {found.sigma_px:.2f} px")
    return dataclasses.replace(labels, lines=lines, line_sigma_px=found.sigma_px), diag


#: COLMAP's second reference, the principal point refined too: OUT/colmap/<this>/
PP_REFINED = "pp_refined"

#: scenario -> how its photos and labels become the engine's inputs (similar/affine: the default)
SCENARIO_INPUTS = {"mirror": _mirror_inputs, "moving": _moving_inputs, "vanishing": _vanishing_inputs}


def scenario_inputs(ws: Workspace, labels, photos: list) -> ScenarioInputs:
    """The engine's inputs for the labels' scenario, from the workspace's verified matches."""
    return SCENARIO_INPUTS.get(labels.scenario, _affine_inputs)(ws, labels, photos)


def intrinsics_hint(K: np.ndarray, model: str, *, aspect_tol: float = 5e-3, skew_tol: float = 2e-3) -> str | None:
    """A sentence for the user when a general K (3, 3) looks unconstrained: digital cameras have
    square pixels and no skew, so fv/fu off 1 by more than ``aspect_tol`` or |s|/fu above
    ``skew_tol`` says the views do not pin those parameters down (e.g. rotations about one axis
    only: photos taken walking along a facade). None when K looks like a camera's."""
    if model != "general":
        return None
    aspect, skew = K[1, 1] / K[0, 0], K[0, 1] / K[0, 0]
    if abs(aspect - 1) <= aspect_tol and abs(skew) <= skew_tol:
        return None
    return (f"the general K has fv/fu = {aspect:.4f} and skew/fu = {skew:.2g}, where a camera has 1 and 0: "
            "these views probably do not fix the aspect ratio (rotations about one axis only). Run again with "
            "--intrinsics square_pixels (or zero_skew) unless the pixels are known not to be square.")


ATTEMPTS = 3  # random streams tried when the engine refuses for a reason a RANSAC draw can cause
RETRY_REASONS = ("metric_upgrade_failed", "planar_motion", "plane_at_infinity_ambiguous",
                 "plane_at_infinity_undetermined", "conic_not_positive_definite", "no_acceptable_model",
                 "coplanar_group", "too_few_correspondences")


def _solve_with_restarts(solve, corr: np.ndarray):
    """``solve(corr, seed)`` for seeds 0, 1, ... until one is not refused for one of
    ``RETRY_REASONS`` (RANSAC restarts: on a thin scene one random stream in three can settle on
    a wrong 3-D homography that the engine's checks then refuse). Raises the first refusal when
    every attempt is refused. Returns (result, [reason refused or "solved" per attempt])."""
    tried, first = [], None
    for seed in range(ATTEMPTS):
        try:
            res = solve(corr, seed)
        except ReconError as e:
            if e.reason not in RETRY_REASONS:
                raise
            first = first or e
            tried.append(e.reason)
            if seed + 1 < ATTEMPTS:
                _say(f"reconstruct: refused ({e.reason}) with random stream {seed}, trying another ...")
            continue
        return res, [*tried, "solved"]
    raise first


SIMILARITY_SCENARIOS = ("similar", "mirror", "moving")  # A is a similarity, reflection or rigid motion
RIGID_SCENARIOS = ("mirror", "moving")  # and of scale 1: a mirror image, the object after it moved
GUIDED_SCENARIOS = ("similar", "affine", "mirror")  # pairs from descriptors; a second round can add more
GUIDED_BELOW = 300  # inlier pairs of the first round under which the second round runs


def _guided_round(res, solve, obs: np.ndarray, corr: np.ndarray, num_manual: int, names: list, labels):
    """A second solve with the pairs the first one predicts (:func:`recon.photos.pairs.guided_pairs`).

    Runs when the first round kept fewer than ``GUIDED_BELOW`` pairs; the second result is kept
    when it succeeds and keeps more pairs. Manual pairs (the last ``num_manual`` rows of ``corr``
    (P, 2)) stay in. Returns (result, its correspondences (P', 2), diagnostics).
    """
    from .pairs import AffinePairs, drop_excluded, guided_pairs, tracks_in_polygon

    first = int(res.affine.inliers.sum())
    diag = {"first_round_pairs": int(len(corr)), "first_round_inliers": first, "used": False}
    if first >= GUIDED_BELOW:
        return res, corr, diag
    in_a = tracks_in_polygon(obs, names, labels, "A")
    in_b = tracks_in_polygon(obs, names, labels, "B")
    guided = guided_pairs(res, obs, in_a & ~in_b, in_b & ~in_a)
    guided = drop_excluded(AffinePairs(guided, []), obs, names, labels.excluded).pairs
    diag["pairs"] = int(len(guided))
    if len(guided) <= first:
        return res, corr, diag
    _say(f"reconstruct: {len(guided)} pairs predicted by the first solution ({first} kept), solving again ...")
    pairs = np.vstack([guided, corr[len(corr) - num_manual:]]).astype(int)
    try:
        second = solve(pairs, reuse=res)  # the same projective and quasi-affine strata
    except ReconError as e:
        diag["refused"] = e.reason
        return res, corr, diag
    diag["inliers"] = int(second.affine.inliers.sum())
    if diag["inliers"] <= first:
        return res, corr, diag
    diag["used"] = True
    return second, pairs, diag


def _pure_translation(res, obs: np.ndarray, faces: list, names: list, max_rotation_deg: float = 0.5,
                      min_points: int = 8) -> list[dict]:
    """WH02 standard homographies (σ) of the faces between view 0 and every view that differs
    from it by a pure translation (rotation under ``max_rotation_deg``); empty when none does."""
    from ..errors import ReconError as _E
    from ..homography import pure_translation_homographies

    u = res.projective.undistort(obs)
    out = []
    for i in range(1, len(names)):
        R = res.metric.rotations[i] @ res.metric.rotations[0].T
        angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
        if angle >= max_rotation_deg:
            continue
        pairs = []
        for f in faces:
            seen = f[np.isfinite(u[0, f, 0]) & np.isfinite(u[i, f, 0])]
            if len(seen) >= min_points:
                pairs.append((u[0, seen], u[i, seen]))
        try:
            planes = pure_translation_homographies(pairs)
        except _E as e:
            planes = [{"error": e.message}]
        out.append({"views": [names[0], names[i]], "rotation_deg": angle, "planes": planes})
    return out


def _observations_used(res, obs: np.ndarray, max_px: float = 4.0) -> np.ndarray:
    """(M, N) bool: observations the result explains: not rejected as outliers by the engine,
    in front of the camera, and reprojected within ``max_px`` (or 4 RMS) by recon's final model."""
    from ..bundle import distorted_projection

    m = res.metric
    u = res.metric_observations(obs)
    X = m.points
    depth = np.einsum("mij,nj->mni", m.rotations, X[:, :3])[..., 2] + m.translations[:, None, 2] * X[None, :, 3]
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(distorted_projection(m.K, m.radial, m.rotations, m.translations, X,
                                                  res.projective.undistorted if m.raw_pixels else None) - u, axis=-1)
        return np.isfinite(err) & (err < max(max_px, 4.0 * m.rms)) & (depth > 0)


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
    from dataclasses import replace

    from .colmap_db import read_features
    from .pairs import (AffinePairs, _distinct_groups, correspondences_from_polygons, drop_excluded,
                        object_faces, split_cross_object_matches)
    from .tracks import build_tracks

    features = read_features(ws.work_path("database.db"), names)
    scene_features, cross = split_cross_object_matches(features, labels)
    tracks = build_tracks(scene_features)
    found = (correspondences_from_polygons(scene_features, tracks, labels, cross_matches=cross) if search
             else AffinePairs(np.zeros((0, 2), int), []))
    # faces of each object between views (joint rank-4 homographies) and of the A/B search
    faces = _distinct_groups(object_faces(tracks.observations, names, labels) + list(found.faces), 16)
    found = replace(found, faces=faces)
    return tracks, drop_excluded(found, tracks.observations, names, labels.excluded)


def stage_colmap(ws: Workspace, force: bool = False) -> str:
    """COLMAP's own default pipeline (own database) into ``colmap/``: the reference."""
    from .colmap_db import extract_and_match
    from .reference import colmap_reconstruction

    final = ws.path("colmap")
    if not force and _current([os.path.join(final, "images.bin")], ws.image_files()):
        _say("colmap: current, skipped")
        return final
    _say("colmap: COLMAP's own pipeline (reference) ...")
    t = time.perf_counter()
    os.makedirs(ws.work, exist_ok=True)
    tmp = ws.work_path("colmap.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    db = os.path.join(tmp, "database.db")
    extract_and_match(ws.image_dir, db, camera_model=ws.camera_model, verbose=ws.verbose, multiple_models=False)
    ref = colmap_reconstruction(db, ws.image_dir, os.path.join(tmp, "sparse"), verbose=ws.verbose)
    ref.write(tmp)
    ref.write_text(tmp)  # beside the binary files: cameras.txt, images.txt, points3D.txt ...
    shutil.rmtree(os.path.join(tmp, "sparse"), ignore_errors=True)
    seconds = time.perf_counter() - t
    # The second reference: the same database mapped again with the principal point refined too.
    t = time.perf_counter()
    pp_dir = os.path.join(tmp, PP_REFINED)
    try:
        ref_pp = colmap_reconstruction(db, ws.image_dir, os.path.join(tmp, "sparse_pp"), verbose=ws.verbose,
                                       refine_principal_point=True)
        os.makedirs(pp_dir)
        ref_pp.write(pp_dir)
        ref_pp.write_text(pp_dir)
    except ReconError as e:
        log.warning("COLMAP with the principal point refined failed (%s); only the default reference is kept", e)
    shutil.rmtree(os.path.join(tmp, "sparse_pp"), ignore_errors=True)
    _replace(tmp, final)
    _timed(ws, "colmap", seconds)  # the default pipeline: what recon's speed is measured against
    _timed(ws, "colmap_pp_refined", time.perf_counter() - t)
    return final


def stage_compare(ws: Workspace, force: bool = False) -> str:
    """recon against COLMAP into ``.work/comparison.json``."""
    import pycolmap

    from .colmap_db import read_features
    from .compare import colmap_intrinsics, compare_with_colmap

    out = ws.work_path("comparison.json")
    rec_path, ref_path = ws.work_path("reconstruction.npz"), ws.path("colmap")
    for p, stage in ((rec_path, "reconstruct"), (ref_path, "colmap")):
        if not os.path.exists(p):
            raise ReconError("missing_stage", f"{p} does not exist; run `recon {stage}` first.")
    if not force and _current([out], [rec_path, os.path.join(ref_path, "images.bin")]):
        _say("compare: current, skipped")
        return out
    _say("compare: recon against COLMAP ...")
    t = time.perf_counter()
    r = np.load(rec_path)
    names = [str(n) for n in r["names"]]
    ref = pycolmap.Reconstruction(ref_path)
    ref_features = read_features(os.path.join(ref_path, "database.db"), names) if os.path.exists(
        os.path.join(ref_path, "database.db")) else None
    track_of = _track_of_keypoints(ref_features, r["observations"]) if ref_features is not None else None

    def against(model) -> tuple[dict, dict]:
        """COLMAP's model summarised, and recon compared with it."""
        model.update_point_3d_errors()
        Kc, dc = colmap_intrinsics(model.cameras[next(iter(model.cameras))])
        summary = {
            "K": Kc.tolist(), "distortion": dc, "num_images_registered": int(model.num_reg_images()),
            "num_points": int(model.num_points3D()),
            "reprojection_rms_px": float(model.compute_mean_reprojection_error()),
            "cameras": {im.name: np.asarray(im.cam_from_world().matrix()).tolist() for im in model.images.values()},
        }
        comparison = ({} if track_of is None else
                      compare_with_colmap(r["points"], r["rotations"], r["translations"], names, track_of, model))
        return summary, comparison

    data = dict(zip(("colmap", "comparison"), against(ref), strict=True))
    pp_path = os.path.join(ref_path, PP_REFINED)
    if os.path.exists(os.path.join(pp_path, "images.bin")):
        data["colmap_pp_refined"], data["comparison_pp_refined"] = against(pycolmap.Reconstruction(pp_path))
    with open(out + ".tmp", "w") as f:
        json.dump(data, f)
    _replace(out + ".tmp", out)
    _timed(ws, "compare", time.perf_counter() - t)
    return out


def stage_export(ws: Workspace, force: bool = False, ground_truth: str | None = None) -> str:
    """points.ply (Open3D), model/ and model_text/ (COLMAP), report.html and report.json."""
    from ..report import write_report_html
    from .export import opencv_distortion, point_colors, to_colmap_model, write_ply

    rec_path = ws.work_path("reconstruction.npz")
    if not os.path.exists(rec_path):
        raise ReconError("missing_stage", f"{rec_path} does not exist; run `recon reconstruct` first.")
    cmp_path = ws.work_path("comparison.json")
    report_path = ws.path("report.json")
    if os.path.exists(cmp_path) and not _current([cmp_path], [rec_path]):
        # a comparison of an earlier reconstruction (recon run --no-colmap after a run with
        # COLMAP): not this result's
        _say("export: the comparison with COLMAP is older than the reconstruction; left out (run `recon compare`)")
        os.remove(cmp_path)
    inputs = [rec_path] + ([cmp_path] if os.path.exists(cmp_path) else [])
    if not force and _current([report_path, ws.path("points.ply"), ws.path("model")], inputs):
        _say("export: current, skipped")
        return report_path
    _say("export: PLY, COLMAP model, report ...")
    t = time.perf_counter()
    r = np.load(rec_path)
    names = [str(n) for n in r["names"]]
    size = tuple(int(v) for v in r["size"])
    K, points, obs = r["K"], r["points"], r["observations"]
    diagnostics = json.loads(str(r["diagnostics"]))
    d = diagnostics["distortion"]
    if d.get("metric_on_raw_pixels"):  # recon's model is OpenCV's with k2 = 0
        k1, k2 = float(d["metric_k1"]), 0.0
    else:
        k1, k2 = opencv_distortion(K, size, d["projective_lambda"], d["center_px"], d["radius_scale_px"],
                                   d["metric_k1"])
    photos, all_images, _ = list_images(ws.image_dir)
    images = [all_images[photos.index(n)] for n in names]  # one per view
    # what the exports hold: the observations recon's result explains, and the finite points
    # seen by two or more of them
    used = r["used"] if "used" in r.files else np.isfinite(obs[..., 0])
    keep = (np.abs(points[:, 3]) > 1e-12) & (used.sum(axis=0) >= 2)
    obs_kept = np.where(used[..., None], obs, np.nan)[:, keep]
    points_kept = points[keep]
    colors = point_colors(images, obs_kept)
    tmp = ws.work_path("export.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    write_ply(os.path.join(tmp, "points.ply"), points_kept[:, :3] / points_kept[:, 3:], colors)
    rec = to_colmap_model(K, r["rotations"], r["translations"], points_kept, names, size, obs_kept, colors, (k1, k2))
    for sub, binary in (("model", True), ("model_text", False)):
        os.makedirs(os.path.join(tmp, sub))
        (rec.write if binary else rec.write_text)(os.path.join(tmp, sub))
    report = {
        "scenario": str(r["scenario"]),
        "intrinsics_model": str(r["intrinsics_model"]),
        "K": K.tolist(),
        "distortion": {"model": "OPENCV (k1, k2)" + ("" if d.get("metric_on_raw_pixels") else ", fitted to recon's model"),
                       "k1": k1, "k2": k2, **{k: v for k, v in d.items() if k != "model"}, "recon_model": d["model"]},
        "principal_point": K[:2, 2].tolist(),
        "principal_point_fixed": diagnostics["metric"].get("principal_point_fixed"),  # None: estimated
        "num_images_used": len(names),
        "num_points": int(keep.sum()),
        "num_points_reconstructed": int(points.shape[0]),
        "num_observations_used": int(used[:, keep].sum()),
        "num_correspondences": int(len(r["correspondences"])),
        "num_correspondences_used": int(r["inliers"].sum()),
        "scale_gauge": diagnostics["scale_gauge"],
        "reprojection_rms_px": diagnostics["metric"]["rms_px"],
        "diagnostics": diagnostics,
    }
    if "intrinsics_std" in diagnostics["metric"]:  # the precision the images allow (1 σ)
        report["K_std"] = diagnostics["metric"]["intrinsics_std"]
    if os.path.exists(cmp_path):
        report.update(json.load(open(cmp_path)))
    tpath = ws.work_path("timings.json")
    timings = json.load(open(tpath)) if os.path.exists(tpath) else {}
    timings["export"] = time.perf_counter() - t
    timings["recon_total"] = sum(timings.get(k, 0.0) for k in ("features", "match", "reconstruct", "export"))
    report["timings"] = timings
    gt_path = ground_truth or os.path.join(os.path.dirname(os.path.abspath(ws.labels_path)), "ground_truth.json")
    if os.path.exists(gt_path):
        report["ground_truth"] = _against_ground_truth(gt_path, report, names, r["rotations"], r["translations"])
    with open(os.path.join(tmp, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    labels = load_labels(ws.labels_path)
    write_report_html(
        os.path.join(tmp, "report.html"), report, images, names, labels, obs, r["correspondences"],
        r["inliers"], points_kept, colors, r["rotations"], r["translations"],
    )
    for name in ("points.ply", "model", "model_text", "report.html", "report.json"):  # report.json last: "done"
        _replace(os.path.join(tmp, name), ws.path(name))
    shutil.rmtree(tmp, ignore_errors=True)
    _timed(ws, "export", timings["export"])
    return report_path


def run(
    image_dir: str, labels_path: str, out: str, *, colmap: bool = True,
    camera_model: str = "SIMPLE_RADIAL", intrinsics: str | None = None, verbose: bool = False,
    ground_truth: str | None = None, force: bool = False, matcher: str = "exhaustive",
    overlap: int = 10, vocab_tree: str | None = None, refine: bool = True, principal_point: str | None = None,
) -> dict:
    """All stages, skipping the current ones; returns the report (also OUT/report.json).

    The images and labels are checked before anything is written: on bad input OUT is not
    created. A stage that fails leaves the earlier stages' complete artefacts and nothing of
    its own.
    """
    names, _, size = list_images(image_dir, read=False)
    labels = load_labels(labels_path, {n: size for n in names})
    _check_scenario(labels, names)
    from .colmap_db import check_matcher

    check_matcher(matcher, vocab_tree)  # before anything is written
    principal_point_pixels(principal_point, size)
    ws = Workspace(image_dir, labels_path, out, camera_model, intrinsics, verbose, matcher, overlap, vocab_tree, refine,
                   principal_point)
    loading = _import_in_background("open3d")  # 0.6 s of imports (its web visualiser), needed by export only
    try:
        stage_features(ws, force)
        stage_match(ws, force)
        stage_reconstruct(ws, force)
        if colmap:
            stage_colmap(ws, force)
            stage_compare(ws, force)
        path = stage_export(ws, force, ground_truth)
    finally:
        # the process must not end while open3d loads (every stage current, or one refusing):
        # the interpreter then aborts, or exits 1 after open3d's allocator report
        loading.join()
    with open(path) as f:
        return json.load(f)


def _import_in_background(module: str):
    """Start importing ``module`` in a daemon thread, so that a later ``import`` finds it loaded
    (or waits for the import lock) instead of paying for it then; returns the thread. A failure
    is left for the real import to report."""
    import importlib
    import threading

    def load():
        try:
            importlib.import_module(module)
        except Exception:  # reported by the import that needs it
            pass

    thread = threading.Thread(target=load, name=f"import {module}", daemon=True)
    thread.start()
    return thread


def _check_scenario(labels, photos: list[str] | None = None) -> None:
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


def _manual_pairs(labels, view, observations):
    """Append each manual pair's two points as new tracks; return observations and their pairs.
    ``view`` {image name: view index}."""
    cols, pairs = [], []
    M, N = observations.shape[:2]
    for a_clicks, b_clicks in labels.pairs:
        new = []
        for clicks in (a_clicks, b_clicks):
            col = np.full((M, 2), np.nan)
            for name, xy in clicks.items():
                if name not in view:
                    raise ReconError("bad_labels", f"labels.json: a manual pair names image {name!r}, not in images/.")
                col[view[name]] = xy
            new.append(N + len(cols))
            cols.append(col)
        pairs.append(new)
    if not cols:
        return observations, np.zeros((0, 2), int)
    return np.concatenate([observations, np.stack(cols, axis=1)], axis=1), np.array(pairs, int)


def _track_of_keypoints(features, observations: np.ndarray, tol: float = 0.5) -> list[np.ndarray]:
    """Per view, keypoint index of ``features`` -> recon track id observed within ``tol`` px (-1 none)."""
    from scipy.spatial import cKDTree

    out = []
    for m, kp in enumerate(features.keypoints):
        seen = np.flatnonzero(np.isfinite(observations[m, :, 0]))
        tof = -np.ones(len(kp), int)
        if len(seen) and len(kp):
            d, j = cKDTree(observations[m, seen]).query(kp, distance_upper_bound=tol)
            ok = np.isfinite(d)
            tof[ok] = seen[j[ok]]
        out.append(tof)
    return out


def _against_ground_truth(path: str, report: dict, names, rotations, translations) -> dict:
    """K, principal point and camera centres of recon (and COLMAP) against ground_truth.json.

    Camera centre errors are after a similarity alignment of the centres, over the RMS spread of
    the true centres.
    """
    from .compare import similarity_from_points

    with open(path) as f:
        gt = json.load(f)
    K = np.array(gt["K"])
    C_true = {c["name"]: -np.array(c["cam_from_world_R"]).T @ np.array(c["cam_from_world_t"]) for c in gt["cameras"]}
    out = {"K": gt["K"], "distortion": gt.get("distortion")}
    centres = {"recon": {n: -rotations[m].T @ translations[m] for m, n in enumerate(names)}}
    Ks = {"recon": np.array(report["K"])}
    for who in ("colmap", "colmap_pp_refined"):
        if who in report:
            Ks[who] = np.array(report[who]["K"])
            centres[who] = {}
            for name, P in report[who].get("cameras", {}).items():
                P = np.array(P)
                centres[who][name] = -P[:, :3].T @ P[:, 3]
    for who, Kx in Ks.items():
        entry = {
            "focal_rel_error": float(abs(0.5 * (Kx[0, 0] + Kx[1, 1]) / (0.5 * (K[0, 0] + K[1, 1])) - 1)),
            "principal_point_error_px": float(np.linalg.norm(Kx[:2, 2] - K[:2, 2])),
        }
        common = [n for n in names if n in centres[who] and n in C_true]
        if len(common) >= 3:
            A = np.array([centres[who][n] for n in common])
            B = np.array([C_true[n] for n in common])
            s, Q, q = similarity_from_points(A, B)
            spread = np.sqrt(np.mean(np.sum((B - B.mean(0)) ** 2, axis=1)))
            entry["camera_center_rel_error"] = (np.linalg.norm(s * A @ Q.T + q - B, axis=1) / spread).tolist()
        out[who] = entry
    std = report.get("K_std")
    if std and std["u0"] > 0 and std["v0"] > 0:  # the errors in units of recon's own 1 σ
        Kr = Ks["recon"]
        du, dv = (Kr[:2, 2] - K[:2, 2]) / np.array([std["u0"], std["v0"]])
        out["recon"]["principal_point_error_sigma"] = float(np.hypot(du, dv))
        f_std = 0.5 * (std["fu"] + std["fv"])  # exact for square pixels (one f); fu, fv correlate otherwise
        if f_std > 0:
            out["recon"]["focal_error_sigma"] = float(abs(0.5 * (Kr[0, 0] + Kr[1, 1] - K[0, 0] - K[1, 1])) / f_std)
    if gt.get("distortion") and "k1" in gt["distortion"]:
        k1_true = float(gt["distortion"]["k1"])
        out["recon"]["k1_abs_error"] = float(abs(report["distortion"]["k1"] - k1_true))
        if k1_true != 0.0:
            out["recon"]["k1_rel_error"] = float(abs(report["distortion"]["k1"] / k1_true - 1))
    return out
