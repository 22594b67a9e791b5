"""`recon run` and its stages: photos and labels → metric point cloud, K, COLMAP comparison, exports.

Every stage reads and writes one workspace (the output folder; intermediate artefacts under
``OUT/.work/``, :mod:`recon.photos.workspace`), holding it against other runs, writes its
artefact atomically (a temporary file or folder moved into place with its stamp), and is
skipped while its stamp holds the digests of what it is made from (contents, not times, and
the settings that change its result), so stages can be re-run one at a time:

========== ============================================ =================================
stage      makes                                        from
========== ============================================ =================================
photos     .work/photos/ (upright, each file once),     images/
           .work/photos.json
features   .work/database.db                            photos
match      .work/matched (verified matches in the db)   features
reconstruct .work/reconstruction.npz                    match, labels.json
colmap     colmap/ (COLMAP's own default pipeline;      features
           colmap/pp_refined/: principal point refined)
compare    .work/comparison.json                        reconstruct, colmap
dense      dense.ply (mesh.ply), .work/dense.json       reconstruct, photos (only when asked)
export     points.ply, model/, model_text/,             reconstruct (and compare, dense)
           report.html, report.json
========== ============================================ =================================

This module holds the stages and :func:`run`, which chains them; the work of each is in the
modules they call: :mod:`~recon.photos.inputs` (the check before any work),
:mod:`~recon.photos.photos_stage` and :mod:`~recon.photos.photoset` (photos), :mod:`~recon.photos.colmap_db`,
:mod:`~recon.photos.scenarios` and :mod:`~recon.photos.solve` (reconstruct),
:mod:`~recon.photos.reference` (colmap), :mod:`~recon.photos.compare`,
:mod:`~recon.photos.export`, :mod:`~recon.photos.report` and :mod:`~recon.photos.report_html`;
the dense stage is :mod:`~recon.photos.dense_stage`'s.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time

import numpy as np

from ..errors import ReconError
from .dense_stage import dense_preview, dense_summary, stage_dense  # noqa: F401  (a stage of this module's)
from .photos_stage import stage_photos
from .images import LazyImages, is_before_after
from .inputs import check_inputs, checked_labels
from .interrupts import start_child_server
from .labels import read_labels_document, restricted
from .photoset import left_out_warnings, read_manifest
from .scenarios import (LOOSE_PAIR_SCENARIOS, check_scenario, compared_inputs, refined_inputs, scenario_inputs,
                        verified_pairs, widened_inputs)
from .solve import save_solution, solve_scene
from .workspace import (Workspace, commit, counter, digest, drop_stamp, file_digest, is_current, locked,
                        principal_point_pixels, read_stamp, record_time, replace_atomic, say, stage, stamp_key,
                        timings)

log = logging.getLogger(__name__)

STAGES = ("photos", "features", "match", "reconstruct", "colmap", "compare", "export")
#: K comes from the vanishing points there, and on the rendered buildings refining the tracks
#: moved focal, principal point and k1 by 1-3 σ either way: their observations are not refined
UNREFINED_SCENARIOS = ("vanishing",)
#: scenes whose pairs are searched again with affine-invariant features when the plain search's
#: are refused for one of ``WIDEN_REASONS`` (objects turned far from each other)
WIDENED_SCENARIOS = ("similar", "affine", "mirror")
WIDEN_REASONS = ("pairs_not_verified", "coplanar_group", "too_few_correspondences", "no_acceptable_model",
                 "no_features_in_polygon")
#: SIFT features per photo (COLMAP's extraction)
MAX_FEATURES = 8192

__all__ = ["STAGES", "check_inputs", "run", "run_workspace", "stage_colmap", "stage_compare", "stage_dense",
           "stage_export", "stage_features", "stage_match", "stage_photos", "stage_reconstruct"]


def _photos(ws: Workspace) -> dict:
    """The photos stage's manifest (names, size, digests, what was left out)."""
    return read_manifest(ws.work_path("photos.json"))


def _needs(ws: Workspace, before: str, maker: str | None = None) -> str:
    """The stamp of stage ``before``, which this one is made from; refuses when it never ran."""
    key = stamp_key(ws, before)
    if key is None:
        raise ReconError("missing_stage", f"The {before} stage has not run in {ws.out}; run `recon {maker or before}` "
                                          "first (or `recon run`).")
    return key


def _fresh_database_tmp(db: str) -> str:
    """``db``.tmp with nothing left of an earlier attempt: a stage killed while writing it (Ctrl-C
    in recon label) leaves its SQLite ``-wal`` and ``-shm`` beside it, and SQLite would replay that
    stale log into the next file of the same name."""
    tmp = db + ".tmp"
    for path in (tmp, tmp + "-wal", tmp + "-shm", tmp + "-journal"):
        if os.path.exists(path):
            os.remove(path)
    return tmp


@stage("features")
def stage_features(ws: Workspace, force: bool = False) -> str:
    """SIFT features into ``.work/database.db``; returns its path."""
    from .colmap_db import extract, extraction_threads

    stage_photos(ws, quiet=True)
    db = ws.work_path("database.db")
    inputs = {"photos": _needs(ws, "photos"), "camera_model": ws.camera_model, "max_features": MAX_FEATURES}
    if not force and is_current(ws, "features", inputs, [db]):
        say("features: current, skipped")
        return db
    say("features: COLMAP SIFT ...")
    photos = _photos(ws)
    t = time.perf_counter()
    tmp = _fresh_database_tmp(db)
    size = tuple(photos["size"])
    with counter("features", len(photos["names"]), "photo") as progress:
        extract(ws.photo_dir, tmp, camera_model=ws.camera_model, verbose=ws.verbose, max_features=MAX_FEATURES,
                num_threads=extraction_threads(len(photos["names"]), size), image_size=size, progress=progress)
    commit(ws, "features", inputs, [(tmp, db)])
    record_time(ws, "features", time.perf_counter() - t)
    return db


@stage("match")
def stage_match(ws: Workspace, force: bool = False) -> str:
    """Verified matching in the database (several models per pair)."""
    from .colmap_db import clear_matches, match

    db = ws.work_path("database.db")
    stamp = ws.work_path("matched")
    if not os.path.exists(db):
        raise ReconError("missing_stage", f"{db} does not exist; run `recon features` first.")
    inputs = {"features": _needs(ws, "features"), "matching": ws.matching()}
    if not force and is_current(ws, "match", inputs, [db, stamp]):
        say("match: current, skipped")
        return db
    say(f"match: {ws.matcher}, verified ...")
    t = time.perf_counter()
    tmp = _fresh_database_tmp(db)
    shutil.copyfile(db, tmp)
    clear_matches(tmp)  # the matches of these features with these settings, nothing left of others
    n = len(_photos(ws)["names"])
    with counter("match", n * (n - 1) // 2 if ws.matcher == "exhaustive" else None, "pair") as progress:
        match(tmp, verbose=ws.verbose, matcher=ws.matcher, overlap=ws.overlap, vocab_tree=ws.vocab_tree,
              progress=progress)
    with open(stamp + ".tmp", "w") as f:
        f.write(ws.matching())
    commit(ws, "match", inputs, [(tmp, db), (stamp + ".tmp", stamp)])
    record_time(ws, "match", time.perf_counter() - t)
    return db


@stage("reconstruct")
def stage_reconstruct(ws: Workspace, force: bool = False) -> str:
    """Tracks, A/B pairs and the stratified reconstruction into ``.work/reconstruction.npz``."""
    out = ws.work_path("reconstruction.npz")
    if not os.path.exists(ws.work_path("matched")):
        raise ReconError("missing_stage", "No verified matches yet; run `recon match` first.")
    inputs = {"match": _needs(ws, "match"), "labels": digest(read_labels_document(ws.labels_path)),
              "settings": ws.reconstruction_settings()}
    if not force and is_current(ws, "reconstruct", inputs, [out]):
        say("reconstruct: current, skipped")
        return out
    photos = _photos(ws)
    size = tuple(photos["size"])
    principal_point = principal_point_pixels(ws.principal_point, size)
    labels = checked_labels(ws, photos["names"], size, photos.get("duplicates", {}))
    names, left_out = _distinct_views(ws, photos["names"])
    labels = restricted(labels, names)
    check_scenario(labels, names)
    t = time.perf_counter()
    unplaced = {}  # photos the projective registration could not place, left out: why
    while True:
        sc = scenario_inputs(ws, labels, names)
        if labels.scenario not in UNREFINED_SCENARIOS:  # (whose pairs are constructed, not matched)
            sc = refined_inputs(ws, sc, names) if ws.refine else compared_inputs(ws, sc, names)
        try:
            solution = _solve(ws, sc, labels, names, size, principal_point)
            break
        except ReconError as e:
            name = _unplaced_photo(e, labels, sc.names, ws.intrinsics)
            if name is None and unplaced:  # the photo left out is the first reason: say both
                first, why = next(iter(unplaced.items()))
                raise ReconError("too_few_points", f"{why} Without {first} the other {len(names)} photos were "
                                 f"refused too ({e.reason}): {e.message}") from None
            if name is None:
                raise
            unplaced[name] = e.message
            names = [n for n in names if n != name]
            labels = restricted(labels, names)
            say(f"reconstruct: WARNING: {name} cannot be placed among the other photos ({e.message}); solving "
                f"again without it ({len(names)} photos) ...")
    if left_out:
        solution.diagnostics["near_duplicates"] = left_out
    if unplaced:
        solution.diagnostics["unplaced_photos"] = unplaced
        solution.diagnostics.setdefault("warnings", []).extend(
            f"{n} was left out: it could not be placed among the other photos ({why})" for n, why in unplaced.items())
    tmp = out + ".tmp.npz"
    save_solution(tmp, solution, refined=ws.refine, settings=ws.reconstruction_settings())
    commit(ws, "reconstruct", inputs, [(tmp, out)])
    record_time(ws, "reconstruct", time.perf_counter() - t)
    return out


def _solve(ws: Workspace, sc, labels, photos: list, size: tuple, principal_point):
    """The verified pairs of ``sc`` (:func:`~recon.photos.scenarios.verified_pairs`) solved
    (:func:`~recon.photos.solve.solve_scene`). A similar or affine scene refused for its pairs
    is tried once more with the pairs of an affine-invariant search added: the second refusal,
    if any, is the one raised."""
    def attempt(inputs):
        if labels.scenario not in UNREFINED_SCENARIOS:
            inputs = verified_pairs(inputs, len(labels.pairs), keep_loose=labels.scenario in LOOSE_PAIR_SCENARIOS)
        return solve_scene(inputs, labels, size, intrinsics=ws.intrinsics, principal_point=principal_point,
                           accept_implausible=ws.accept_implausible)

    try:
        return attempt(sc)
    except ReconError as e:
        if labels.scenario not in WIDENED_SCENARIOS or e.reason not in WIDEN_REASONS:
            raise
        say(f"reconstruct: refused ({e.reason}); matching A and B again with affine-invariant features ...")
        wide = widened_inputs(ws, sc, labels, photos)
        if wide is None:
            raise
    return attempt(wide)


def _unplaced_photo(error: ReconError, labels, names: list, intrinsics: str | None) -> str | None:
    """The photo of ``names`` (the views the refused solve had) that the projective registration
    could not place (``too_few_points`` naming one view), when leaving it out keeps enough photos
    to solve; else None. Not in the moving scenario, whose views are fixed cameras."""
    if error.reason != "too_few_points" or len(error.views) != 1 or labels.scenario == "moving":
        return None
    need = 3 if intrinsics == "general" else 2  # the views a general K needs; any other model 2
    m = error.views[0]
    return names[m] if 0 <= m < len(names) and len(names) - 1 >= need else None


def _distinct_views(ws: Workspace, photos: list) -> tuple[list, dict]:
    """The photos without near-identical shots (:func:`~recon.photos.photoset.near_duplicates`
    on the verified matches), and {left out: the photo it repeats}. A moving scene compares its
    cameras' before photos and drops a camera's before and after photos together."""
    from .colmap_db import read_features
    from .photoset import near_duplicates

    features = read_features(ws.work_path("database.db"), photos)
    moving = is_before_after(photos)
    groups = [n.split("/", 1)[0] for n in photos] if moving else None
    dropped = {photos[j]: photos[i] for j, i in near_duplicates(features, groups).items()}
    if moving:  # the cameras of the before photos, both of their photos
        cams = {n.split("/", 1)[1]: k.split("/", 1)[1] for n, k in dropped.items() if n.startswith("before/")}
        dropped = {f"{phase}/{c}": f"{phase}/{k}" for c, k in cams.items() for phase in ("before", "after")}
    for warning in left_out_warnings([], {}, dropped):
        say(f"reconstruct: WARNING: {warning}")
    return [n for n in photos if n not in dropped], dropped


@stage("colmap")
def stage_colmap(ws: Workspace, force: bool = False) -> str:
    """COLMAP's own default pipeline into ``colmap/``: the reference. Its extraction is the
    features stage's (COLMAP's defaults, :func:`~recon.photos.colmap_db.default_matches`), run
    first when it has not; its matching and mapping are its own, in a database of its own."""
    from .colmap_db import default_matches
    from .reference import PP_REFINED, colmap_reconstruction

    if read_stamp(ws, "features") is None:
        stage_features(ws)
    final = ws.path("colmap")
    features_db = ws.work_path("database.db")
    inputs = {"features": _needs(ws, "features"), "camera_model": ws.camera_model}
    if not force and is_current(ws, "colmap", inputs, [os.path.join(final, "images.bin")]):
        say("colmap: current, skipped")
        return final
    if os.path.exists(ws.work_path(COLMAP_ERROR)):
        os.remove(ws.work_path(COLMAP_ERROR))
    say("colmap: COLMAP's own pipeline (reference) ...")
    t = time.perf_counter()
    tmp = ws.work_path("colmap.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    db = os.path.join(tmp, "database.db")
    default_matches(features_db, db, verbose=ws.verbose)
    ref = colmap_reconstruction(db, ws.photo_dir, os.path.join(tmp, "sparse"), verbose=ws.verbose)
    ref.write(tmp)
    ref.write_text(tmp)  # beside the binary files: cameras.txt, images.txt, points3D.txt ...
    shutil.rmtree(os.path.join(tmp, "sparse"), ignore_errors=True)
    # COLMAP's own pipeline on these photos: the shared extraction's seconds and its own
    seconds = timings(ws).get("features", 0.0) + time.perf_counter() - t
    # The second reference: the same database mapped again with the principal point refined too.
    t = time.perf_counter()
    pp_dir = os.path.join(tmp, PP_REFINED)
    try:
        ref_pp = colmap_reconstruction(db, ws.photo_dir, os.path.join(tmp, "sparse_pp"), verbose=ws.verbose,
                                       refine_principal_point=True)
        os.makedirs(pp_dir)
        ref_pp.write(pp_dir)
        ref_pp.write_text(pp_dir)
    except ReconError as e:
        log.warning("COLMAP with the principal point refined failed (%s); only the default reference is kept", e)
    shutil.rmtree(os.path.join(tmp, "sparse_pp"), ignore_errors=True)
    commit(ws, "colmap", inputs, [(tmp, final)])
    record_time(ws, "colmap", seconds)  # the default pipeline: what recon's speed is measured against
    record_time(ws, "colmap_pp_refined", time.perf_counter() - t)
    return final


@stage("compare")
def stage_compare(ws: Workspace, force: bool = False) -> str:
    """recon against COLMAP into ``.work/comparison.json``."""
    import pycolmap

    from .colmap_db import read_features
    from .compare import against_colmap, track_of_keypoints
    from .reference import PP_REFINED

    out = ws.work_path("comparison.json")
    rec_path, ref_path = ws.work_path("reconstruction.npz"), ws.path("colmap")
    for p, maker in ((rec_path, "reconstruct"), (ref_path, "colmap")):
        if not os.path.exists(p):
            raise ReconError("missing_stage", f"{p} does not exist; run `recon {maker}` first.")
    inputs = {"reconstruct": _needs(ws, "reconstruct"), "colmap": _needs(ws, "colmap")}
    if not force and is_current(ws, "compare", inputs, [out]):
        say("compare: current, skipped")
        return out
    say("compare: recon against COLMAP ...")
    t = time.perf_counter()
    rec = np.load(rec_path)
    ref_db = os.path.join(ref_path, "database.db")
    track_of = None
    if os.path.exists(ref_db):  # COLMAP's keypoints -> recon's tracks: the common points
        track_of = track_of_keypoints(read_features(ref_db, [str(n) for n in rec["names"]]), rec["observations"])
    data = dict(zip(("colmap", "comparison"), against_colmap(pycolmap.Reconstruction(ref_path), rec, track_of),
                    strict=True))
    pp_path = os.path.join(ref_path, PP_REFINED)
    if os.path.exists(os.path.join(pp_path, "images.bin")):
        data["colmap_pp_refined"], data["comparison_pp_refined"] = against_colmap(
            pycolmap.Reconstruction(pp_path), rec, track_of)
    with open(out + ".tmp", "w") as f:
        json.dump(data, f)
    commit(ws, "compare", inputs, [(out + ".tmp", out)])
    record_time(ws, "compare", time.perf_counter() - t)
    return out


#: why COLMAP's reference (or the comparison with it) failed in the last run, for the report
COLMAP_ERROR = "colmap_error.json"

#: what the export stage writes into OUT/, report.json last: its presence says the export is done
EXPORTED = ("points.ply", "model", "model_text", "report.html", "report.json")


def _comparison_of_this_result(ws: Workspace, cmp_path: str) -> bool:
    """True when ``.work/comparison.json`` compares the current reconstruction (not an earlier one:
    ``recon run --no-colmap`` after a run with COLMAP)."""
    stamp = read_stamp(ws, "compare")
    return (os.path.exists(cmp_path) and stamp is not None
            and stamp["inputs"].get("reconstruct") == stamp_key(ws, "reconstruct"))


@stage("export")
def stage_export(ws: Workspace, force: bool = False, ground_truth: str | None = None) -> str:
    """points.ply, model/ and model_text/ (COLMAP), report.html and report.json."""
    from .export import exported_model, write_exports
    from .report import against_ground_truth, report_json

    rec_path = ws.work_path("reconstruction.npz")
    if not os.path.exists(rec_path):
        raise ReconError("missing_stage", f"{rec_path} does not exist; run `recon reconstruct` first.")
    cmp_path = ws.work_path("comparison.json")
    report_path = ws.path("report.json")
    if os.path.exists(cmp_path) and not _comparison_of_this_result(ws, cmp_path):
        say("export: the comparison with COLMAP is older than the reconstruction; left out (run `recon compare`)")
        os.remove(cmp_path)
        drop_stamp(ws, "compare")
    gt_path = ground_truth or os.path.join(os.path.dirname(os.path.abspath(ws.labels_path)), "ground_truth.json")
    error_path = ws.work_path(COLMAP_ERROR)
    dense = dense_summary(ws)  # of this reconstruction, or None
    inputs = {"reconstruct": _needs(ws, "reconstruct"), "photos": _needs(ws, "photos"),
              "dense": stamp_key(ws, "dense") if dense else None,
              "compare": stamp_key(ws, "compare") if os.path.exists(cmp_path) else None,
              "colmap_error": file_digest(error_path) if os.path.exists(error_path) else None,
              "ground_truth": file_digest(gt_path) if os.path.exists(gt_path) else None}
    if not force and is_current(ws, "export", inputs, [ws.path(n) for n in EXPORTED]):
        say("export: current, skipped")
        return report_path
    say("export: PLY, COLMAP model, report ...")
    t = time.perf_counter()
    rec = np.load(rec_path)
    images = LazyImages(ws.photo_dir, [str(n) for n in rec["names"]])  # one per view, decoded when used
    model = exported_model(rec, images)
    if not model.keep.any():
        raise ReconError(
            "no_points",
            "The reconstruction has no point that two of its observations explain, so there is nothing to "
            "export: the result does not fit the images. Check the labels and pairs, or add views.",
        )
    tmp = ws.work_path("export.tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    os.makedirs(tmp)
    write_exports(tmp, model)
    comparison = json.load(open(cmp_path)) if os.path.exists(cmp_path) else None
    if comparison is None and os.path.exists(error_path):
        comparison = {"colmap": json.load(open(error_path))}
    report = report_json(rec, model, comparison)
    report["warnings"] = report.get("warnings", []) + _photo_warnings(ws, rec)
    report["timings"] = _timings_with_export(ws, time.perf_counter() - t)
    if os.path.exists(gt_path):
        report["ground_truth"] = against_ground_truth(gt_path, report, model.names, model.rotations,
                                                      model.translations)
    if dense:
        report["dense"] = dense
    with open(os.path.join(tmp, "report.json"), "w") as f:
        json.dump(report, f, indent=2)
    photos = _photos(ws)  # every photo: a moving scene's labels name its after/ photos, not views
    labels = checked_labels(ws, photos["names"], model.size, photos.get("duplicates", {}))
    _write_page(os.path.join(tmp, "report.html"), report, labels, rec, model, images,
                dense_preview(ws) if dense else None)
    commit(ws, "export", inputs, [(os.path.join(tmp, name), ws.path(name)) for name in EXPORTED])
    shutil.rmtree(tmp, ignore_errors=True)
    record_time(ws, "export", report["timings"]["export"])
    return report_path


def _photo_warnings(ws: Workspace, rec) -> list[str]:
    """The photos the result leaves out, and why (report.json ``warnings``)."""
    photos = _photos(ws)
    return left_out_warnings(photos.get("ignored", []), photos.get("duplicates", {}),
                             json.loads(str(rec["diagnostics"])).get("near_duplicates", {}))


def _timings_with_export(ws: Workspace, seconds: float) -> dict:
    """The stages' timings with the export's ``seconds`` and recon's total (its own stages,
    without COLMAP's reference)."""
    t = timings(ws)
    t["export"] = seconds
    t["recon_total"] = sum(t.get(k, 0.0) for k in ("features", "match", "reconstruct", "export"))
    return t


def _write_page(path: str, report: dict, labels, rec, model, images, dense: tuple | None = None) -> None:
    """report.html of ``report``: the views' ``images`` with the pairs ``rec`` kept, the
    exported ``model`` and a down-sampling of the ``dense`` cloud (points, colours), if any."""
    from .report_html import PageScene, write_report_html

    corr = rec["correspondences"]
    pairs_used = corr[rec["inliers"]] if len(corr) else corr
    write_report_html(path, report, labels, PageScene(
        images, model.names, rec["observations"], pairs_used, model.points, model.colors, model.rotations,
        model.translations, dense))


def run(
    image_dir: str, labels_path: str, out: str, *, colmap: bool = True,
    camera_model: str = "SIMPLE_RADIAL", intrinsics: str | None = None, verbose: bool = False,
    ground_truth: str | None = None, force: bool = False, matcher: str = "exhaustive",
    overlap: int = 10, vocab_tree: str | None = None, refine: bool = True, principal_point: str | None = None,
    dense=None,
) -> dict:
    """All stages, skipping the current ones; returns the report (also OUT/report.json).

    The images and labels are checked before anything is written: on bad input OUT is not
    created. A stage that fails leaves the earlier stages' complete artefacts and nothing of
    its own. The settings are those of :class:`~recon.photos.workspace.Workspace`; ``dense``, a
    :class:`~recon.photos.dense.DenseRequest`, adds the dense stage.
    """
    ws = Workspace(image_dir=image_dir, labels_path=labels_path, out=out, camera_model=camera_model,
                   intrinsics=intrinsics, verbose=verbose, matcher=matcher, overlap=overlap, vocab_tree=vocab_tree,
                   refine=refine, principal_point=principal_point)
    return run_workspace(ws, colmap=colmap, ground_truth=ground_truth, force=force, dense=dense)


def run_workspace(ws: Workspace, *, colmap: bool = True, ground_truth: str | None = None,
                  force: bool = False, dense=None) -> dict:
    """:func:`run` on a workspace: its inputs checked (:func:`check_inputs`, nothing written on
    a refusal), then every stage (the dense one when ``dense`` asks for it, before the export
    so that the report shows it), holding the workspace throughout; returns the report."""
    start_child_server()  # loads pycolmap for COLMAP's children while the inputs are checked
    check_inputs(ws)
    with locked(ws):
        stage_photos(ws, force)
        stage_features(ws, force)
        stage_match(ws, force)
        stage_reconstruct(ws, force)
        if colmap:
            _reference(ws, force)
        if dense is not None:
            stage_dense(ws, force, dense, ground_truth)
        path = stage_export(ws, force, ground_truth)
    with open(path) as f:
        return json.load(f)


def _reference(ws: Workspace, force: bool) -> None:
    """COLMAP's reference and the comparison with it. Their failure (too few images registered,
    or an error inside COLMAP) does not cost the user recon's result: the reason is kept in
    ``.work/colmap_error.json`` and the report says the comparison is missing and why."""
    try:
        stage_colmap(ws, force)
        stage_compare(ws, force)
    except Exception as e:  # noqa: BLE001  whatever COLMAP raises, recon's own result stands
        reason = e.message if isinstance(e, ReconError) else f"{type(e).__name__}: {e}"
        say(f"colmap: the reference failed ({reason}); recon's result is written without the comparison")
        log.info("COLMAP's reference failed", exc_info=True)
        if os.path.exists(ws.work_path("comparison.json")):
            os.remove(ws.work_path("comparison.json"))
            drop_stamp(ws, "compare")
        with open(ws.work_path(COLMAP_ERROR) + ".tmp", "w") as f:
            json.dump({"error": reason}, f)
        replace_atomic(ws.work_path(COLMAP_ERROR) + ".tmp", ws.work_path(COLMAP_ERROR))

