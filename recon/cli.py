"""Command line: ``recon <subcommand>``; a thin layer over library calls."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys

import numpy as np

from .errors import ReconError

log = logging.getLogger("recon")


def _floats(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of numbers") from None
    if not values or any(v < 0 for v in values):
        raise argparse.ArgumentTypeError(f"{text!r}: give one or more noise levels >= 0")
    return values


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: must be at least 1")
    return v


def _cmd_simulate(args) -> int:
    from . import simulate

    summary = simulate.run_simulation(
        args.noise, trials=args.trials, seed=args.seed, scenario=args.scenario,
        refine=not args.linear, workers=args.workers, progress=not args.quiet,
    )
    print(simulate.format_tables(summary))
    print(f"\n{len(args.noise) * args.trials} trials in {summary['seconds']:.1f} s")
    if args.json:
        _write_json_atomic(args.json, summary)
        print(f"JSON written to {args.json}")
    if args.plots:
        paths = simulate.write_plots(summary, args.plots)
        print("plots written to " + ", ".join(paths))
    return 0


def _scene_paths(args):
    if args.scene is None and (args.images is None or args.labels is None):
        raise ReconError("bad_arguments", "Give SCENE_DIR (holding images/ and labels.json), or --images and --labels.")
    images = args.images or os.path.join(args.scene, "images")
    labels = args.labels or os.path.join(args.scene, "labels.json")
    out = args.out or os.path.join(args.scene or os.path.dirname(os.path.abspath(labels)), "out")
    return images, labels, out


def _workspace(args):
    """The workspace of ``recon run`` and of each stage, from the scene options."""
    from .photos.workspace import Workspace

    images, labels, out = _scene_paths(args)
    return Workspace(image_dir=images, labels_path=labels, out=out, camera_model=args.camera_model,
                     intrinsics=args.intrinsics, verbose=args.verbose, matcher=args.matcher, overlap=args.overlap,
                     vocab_tree=args.vocab_tree, refine=not args.no_refine, principal_point=args.principal_point,
                     accept_implausible=args.accept_implausible)


def _cmd_stage(args) -> int:
    from .photos import pipeline

    ws = _workspace(args)
    path = getattr(pipeline, f"stage_{args.command}")(ws, args.force)
    print(f"{args.command}: {path}")
    return 0


def _dense_request(args):
    """The DenseRequest of the options of ``recon dense`` and ``recon run --dense``."""
    from .photos.dense import DenseOptions, DenseRequest

    return DenseRequest(options=DenseOptions(max_image_size=args.dense_size), mask=args.dense_mask, mesh=args.mesh)


def _cmd_dense(args) -> int:
    from .photos import pipeline

    ws = _workspace(args)
    path = pipeline.stage_dense(ws, args.force, _dense_request(args))
    pipeline.stage_export(ws)  # report.json and report.html show the dense cloud
    print(f"dense: {path}")
    return 0


def _cmd_run(args) -> int:
    from .photos.pipeline import run_workspace

    ws = _workspace(args)
    report = run_workspace(ws, colmap=not args.no_colmap, force=args.force,
                           dense=_dense_request(args) if args.dense else None)
    _print_summary(report, ws.out)
    return 0


def _print_summary(report: dict, out: str) -> None:
    """recon's K, its precision, COLMAP's and the ground truth's, as `recon run` ends."""
    K = np.array(report["K"])
    print(f"\nrecon: K = [[{K[0, 0]:.1f}, {K[0, 1]:.2f}, {K[0, 2]:.1f}], [0, {K[1, 1]:.1f}, {K[1, 2]:.1f}]]  "
          f"k1 = {report['distortion']['k1']:.4f}  rms = {report['reprojection_rms_px']:.3f} px  "
          f"({report['num_points']} points, {report['num_correspondences_used']} pairs used)")
    std = report.get("K_std")
    if std:
        factor = report.get("K_std_factor", 1.0)
        print(f"  1 σ (the adjustment's × {factor:g}, for errors the photos share): fu ± {std['fu']:.1f}, "
              f"fv ± {std['fv']:.1f}, u0 ± {std['u0']:.1f}, v0 ± {std['v0']:.1f}, skew ± {std['skew']:.2f}"
              + (f", k1 ± {std['k1']:.4f}" if "k1" in std else ""))
    if report.get("principal_point_fixed"):
        u, v = report["principal_point_fixed"]
        print(f"  principal point held at ({u:.1f}, {v:.1f}) (--principal-point), not estimated")
    hint = report.get("diagnostics", {}).get("intrinsics_hint")
    if hint:
        print(f"note: {hint}")
    for warning in report.get("warnings", []):
        print(f"WARNING: {warning}")
    if "error" in report.get("colmap", {}):
        print(f"COLMAP: its reference failed ({report['colmap']['error']}): no comparison")
    elif "colmap" in report:
        Kc = np.array(report["colmap"]["K"])
        print(f"COLMAP: K = [[{Kc[0, 0]:.1f}, 0, {Kc[0, 2]:.1f}], [0, {Kc[1, 1]:.1f}, {Kc[1, 2]:.1f}]]  "
              f"{report['colmap']['distortion']}  ({report['colmap']['num_images_registered']} images)")
        c = report.get("comparison", {})
        if "rotation_deg" in c:
            print(f"after alignment: rotation diff max {max(c['rotation_deg']):.3f} deg, centre diff max "
                  f"{100 * max(c['center_rel']):.2f} % of the scene, points {100 * c['point_rel_rmse']:.2f} % RMSE")
    if "colmap_pp_refined" in report:
        Kp = np.array(report["colmap_pp_refined"]["K"])
        c = report.get("comparison_pp_refined", {})
        rot = f", rotation diff from recon max {max(c['rotation_deg']):.3f} deg" if "rotation_deg" in c else ""
        print(f"COLMAP, principal point refined: K = [[{Kp[0, 0]:.1f}, 0, {Kp[0, 2]:.1f}], [0, {Kp[1, 1]:.1f}, "
              f"{Kp[1, 2]:.1f}]]{rot}")
    if "ground_truth" in report:
        g = report["ground_truth"]
        for who in ("recon", "colmap", "colmap_pp_refined"):
            if who in g:
                centre = g[who].get("camera_center_rel_error")
                extra = f", cameras {100 * max(centre):.2f} % of their spread" if centre else ""
                sigma = g[who].get("principal_point_error_sigma")
                pp_sigma = f" ({sigma:.1f} σ)" if sigma is not None else ""
                print(f"vs ground truth, {who}: focal {100 * g[who]['focal_rel_error']:.2f} %, principal point "
                      f"{g[who]['principal_point_error_px']:.1f} px{pp_sigma}{extra}")
    if "dense" in report:
        d = report["dense"]
        print(f"dense: {d['num_points']} points from {len(d['pairs'])} pairs in {d['seconds']:.1f} s "
              f"({', '.join(d['files'])})")
    with_colmap = "K" in report.get("colmap", {})
    print(f"results in {out}/ (points.ply, model/, model_text/, report.json, report.html" + (", colmap/)" if with_colmap else ")"))


def _cmd_label(args) -> int:
    from .labeltool.server import open_scene, serve

    scene = open_scene(args.scene, args.images, args.labels, args.out)
    serve(scene, port=args.port, open_browser=not args.no_browser)
    return 0


def _write_json_atomic(path: str, data: dict) -> None:
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    tmp = path + ".tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=2)
    os.replace(tmp, path)


#: the stages, each a subcommand of its own: what it makes
STAGE_HELP = {
    "photos": "the photos checked and written upright into OUT/.work/photos/ (EXIF orientation applied, HEIC "
              "converted, the same file once, subfolders left out), where every later stage reads them",
    "features": "COLMAP SIFT features into OUT/.work/database.db",
    "match": "verified matching in the workspace database (--matcher exhaustive|sequential|vocab_tree)",
    "reconstruct": "tracks, A/B pairs and the stratified reconstruction (OUT/.work/reconstruction.npz)",
    "colmap": "COLMAP's own default pipeline into OUT/colmap/ (the reference), and again with the "
              "principal point refined into OUT/colmap/pp_refined/",
    "compare": "recon against COLMAP (OUT/.work/comparison.json)",
    "export": "OUT/points.ply, OUT/model/, OUT/model_text/, OUT/report.json",
}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="recon",
        description="Calibrated camera and metric 3-D points from uncalibrated photographs of two "
        "objects related by a 3-D affine map (stratified reconstruction, Zhang, Wu & Hu 2005).",
    )
    _verbose_argument(p, default=False)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    _add_simulate(sub)
    _add_run(sub)
    _add_label(sub)
    for name, text in STAGE_HELP.items():
        _add_stage(sub, name, text)
    _add_dense(sub)
    return p


def _verbose_argument(parser, default=argparse.SUPPRESS) -> None:
    """-v/--verbose, on the top-level parser and on every subcommand (before or after it: the
    subcommand's copy leaves the top-level value alone unless given)."""
    parser.add_argument("--verbose", "-v", action="store_true", default=default,
                        help="log what each stage does, and print the traceback of an internal error")


def _add_simulate(sub) -> None:
    from .simulate import NOISE_LEVELS, SCENARIOS

    s = sub.add_parser(
        "simulate",
        help="reproduce the paper's simulation (DESIGN.md §6)",
        description="Reproduce the paper's simulated experiment: three views of a cube's faces and "
        "an affinely related copy, Gaussian image noise, many trials per noise level. Prints the "
        "parallel-line angles of the affine reconstruction, the right angles of the metric one and "
        "the intrinsics (mean ± std).",
    )
    s.add_argument("--noise", type=_floats, default=list(NOISE_LEVELS),
                   help="comma-separated noise levels in pixels (default: %(default)s)")
    s.add_argument("--trials", type=_positive_int, default=100, help="trials per level (default: 100)")
    s.add_argument("--seed", type=int, default=0, help="seed of every random choice (default: 0)")
    s.add_argument("--scenario", choices=SCENARIOS, default="affine",
                   help="how the two objects are related (default: affine)")
    s.add_argument("--linear", action="store_true",
                   help="the paper's linear chain only: no final metric bundle adjustment")
    s.add_argument("--workers", type=_positive_int, default=None, help="processes (default: all cores)")
    s.add_argument("--json", metavar="PATH", help="write the summary as JSON")
    s.add_argument("--plots", metavar="DIR", help="write PNG plots of std against noise")
    s.add_argument("--quiet", "-q", action="store_true", help="no progress bar")
    _verbose_argument(s)
    s.set_defaults(func=_cmd_simulate)


def _add_run(sub) -> None:
    r = sub.add_parser(
        "run",
        help="photos + labels -> calibrated camera and metric point cloud (all stages)",
        description="Reconstruct a scene folder holding images/ (one fixed-zoom camera) and labels.json "
        "(the two objects' outlines): COLMAP SIFT features and matches, automatic A/B point pairs (for "
        "the vanishing scenario: the drawn lines, or lines found inside polygon A when none are drawn), the "
        "stratified reconstruction, COLMAP's own reconstruction for comparison, and exports "
        "(OUT/points.ply, OUT/model/, OUT/model_text/, OUT/colmap/, OUT/report.json). Every input is checked "
        "first, and all problems are reported at once. Stages whose output was made from the same inputs "
        "(by content) and settings are skipped. One run at a time per OUT: a second one refuses.",
    )
    _scene_arguments(r)
    r.add_argument("--no-colmap", action="store_true", help="skip COLMAP's reference reconstruction")
    r.add_argument("--dense", action="store_true", help="run the dense stage too (see `recon dense`)")
    _dense_arguments(r)
    _verbose_argument(r)
    r.set_defaults(func=_cmd_run)


def _add_dense(sub) -> None:
    d = sub.add_parser(
        "dense",
        help="stage: dense metric point cloud OUT/dense.ply from recon's cameras (after `recon run`)",
        description="Dense point cloud from recon's calibrated cameras: stereo pairs chosen by baseline and "
        "viewing angle, undistorted and rectified with recon's K and k1, matched by OpenCV's semi-global block "
        "matcher with a left-right check, the depth maps fused with Open3D (points two depth maps agree on, "
        "voxel down-sampling, outlier removal, normals) into OUT/dense.ply; with --mesh a Poisson mesh "
        "OUT/mesh.ply. report.json and report.html are refreshed to show it. Skipped when its output is newer "
        "than its inputs (unless --force).",
    )
    _scene_arguments(d)
    _dense_arguments(d)
    _verbose_argument(d)
    d.set_defaults(func=_cmd_dense)


def _dense_arguments(r) -> None:
    """The options of the dense stage (``recon dense`` and ``recon run --dense``)."""
    from .photos.dense import MASKS, DenseOptions

    r.add_argument("--dense-mask", choices=MASKS, default="none",
                   help="dense matching everywhere (none, the default) or only inside the labelled polygons (objects)")
    r.add_argument("--mesh", action="store_true", help="dense: a Poisson mesh too (OUT/mesh.ply)")
    r.add_argument("--dense-size", type=_positive_int, default=DenseOptions().max_image_size, metavar="PX",
                   help="dense: photos are reduced to this longer side before matching (default %(default)s; larger "
                   "is denser and slower)")


def _add_label(sub) -> None:
    lb = sub.add_parser(
        "label",
        help="outline objects A and B in the browser and save labels.json",
        description="Start a local web page (127.0.0.1 only) showing the scene's images: draw, move and "
        "delete the polygons of objects A and B, choose the scenario, click manual point pairs (with "
        "zoom), run the automatic pair search and remove wrong pairs, save labels.json (validated, "
        "written atomically) and run `recon run` on it. The search and the run use the same workspace "
        "as `recon run` with the same arguments (SCENE_DIR/out unless --out), so each reuses the "
        "other's stages.",
    )
    lb.add_argument("scene", nargs="?", metavar="SCENE_DIR", help="folder with images/ (labels.json is written there)")
    lb.add_argument("--images", metavar="DIR", help="image folder, instead of SCENE_DIR/images")
    lb.add_argument("--labels", metavar="FILE", help="labels file to read and write, instead of SCENE_DIR/labels.json")
    lb.add_argument("--out", help="output folder and workspace, as for `recon run` (default: SCENE_DIR/out): the "
                    "pair search and the Run button use it")
    lb.add_argument("--port", type=int, default=0, help="port on 127.0.0.1 (default: a free one)")
    lb.add_argument("--no-browser", action="store_true", help="print the address only; do not open a browser")
    _verbose_argument(lb)
    lb.set_defaults(func=_cmd_label)


def _add_stage(sub, name: str, text: str) -> None:
    st = sub.add_parser(name, help=f"stage: {text}", description=f"One stage of `recon run`: {text}. "
                        "Skipped when its output was made from the same inputs (by content) and settings (unless --force).")
    _scene_arguments(st)
    _verbose_argument(st)
    st.set_defaults(func=_cmd_stage)


def _scene_arguments(r) -> None:
    """The options of ``recon run`` and of every stage: the scene, the workspace's settings."""
    r.add_argument("scene", nargs="?", metavar="SCENE_DIR", help="folder with images/ and labels.json")
    r.add_argument("--out", help="output folder and workspace (default: SCENE_DIR/out)")
    r.add_argument("--images", metavar="DIR", help="image folder, instead of SCENE_DIR/images")
    r.add_argument("--labels", metavar="FILE", help="labels file, instead of SCENE_DIR/labels.json")
    r.add_argument("--camera-model", default="SIMPLE_RADIAL",
                   help="COLMAP camera model for feature extraction and the reference (default SIMPLE_RADIAL)")
    r.add_argument("--intrinsics", choices=("general", "zero_skew", "square_pixels"),
                   help="recon's intrinsics model (default: general from 3 views, square_pixels from 2; a "
                        "default general K unlike a camera's is solved again with square pixels)")
    r.add_argument("--principal-point", metavar="centre|U,V",
                   help="hold the principal point known instead of estimating it: 'centre' (the image centre, "
                   "what COLMAP's default self-calibration assumes) or pixels 'U,V' (default: estimated)")
    r.add_argument("--force", action="store_true", help="redo stages even when their output is current")
    r.add_argument("--matcher", choices=("exhaustive", "sequential", "vocab_tree"), default="exhaustive",
                   help="which image pairs COLMAP matches: every pair (default; small sets), each with the "
                   "next --overlap in name order (sequences), or the most similar by a vocabulary tree "
                   "(large sets; needs --vocab-tree)")
    r.add_argument("--overlap", type=_positive_int, default=10, help="sequential matching: neighbours per image (default 10)")
    r.add_argument("--vocab-tree", metavar="FILE", help="COLMAP vocabulary tree file for --matcher vocab_tree")
    r.add_argument("--no-refine", action="store_true",
                   help="use COLMAP's keypoints as they are: no sub-pixel alignment of the observations' "
                   "patches, and no dropping of those that do not match their track (a reconstruction "
                   "made the other way is redone; the vanishing scenario is never refined)")
    r.add_argument("--accept-implausible", action="store_true",
                   help="write a result that fails the self-check (a K no real camera has, too few agreeing "
                   "pairs, a metric model far worse than the projective one, ...) instead of refusing it; "
                   "report.json and report.html then carry the warnings")


#: the commands that run COLMAP in child processes (:func:`recon.photos.interrupts.in_child`)
COLMAP_COMMANDS = ("run", "features", "match", "colmap")


def main(argv: list[str] | None = None) -> int:
    """Run one command. Exit codes: 0 done, 2 refused (a :class:`ReconError`: bad input or
    degenerate geometry, with what to change), 1 an internal error (a bug: one line, the
    traceback with -v), 130 interrupted (Ctrl-C), 143 terminated (SIGTERM). Interrupted or
    terminated, a stage leaves no temporary file and the workspace keeps its last complete
    result."""
    from .photos.interrupts import Terminated, install_handlers

    parser = build_parser()
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(levelname)s %(name)s: %(message)s")
    install_handlers(after_pycolmap=args.command != "simulate")
    if args.command in COLMAP_COMMANDS:
        from .photos.interrupts import start_child_server

        start_child_server()  # loads pycolmap for COLMAP's children while this process imports the pipeline
    try:
        return args.func(args)
    except ReconError as e:
        print(f"recon: error: {e.message} [{e.reason}]", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("recon: interrupted (Ctrl-C); the output folder keeps its last complete result", file=sys.stderr)
        return 130
    except Terminated:
        print("recon: terminated (SIGTERM); the output folder keeps its last complete result", file=sys.stderr)
        return 143
    except Exception as e:  # noqa: BLE001  never a traceback for the user: one line, the rest with -v
        where = getattr(e, "recon_stage", args.command)
        print(f"recon: internal error in stage {where}: {type(e).__name__}: {e}; rerun with -v for the traceback",
              file=sys.stderr)
        if args.verbose:
            import traceback

            traceback.print_exc()
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
