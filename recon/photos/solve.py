"""The reconstruct stage's solve: the scene's inputs through the engine, and what is saved.

:func:`solve_scene` appends the manual pairs, runs :func:`recon.stratified_reconstruction` with
RANSAC restarts (:func:`solve_with_restarts`) and, where the pairs come from descriptors, a
second round with the pairs the first solution predicts (:func:`guided_round`);
:func:`save_solution` writes ``.work/reconstruction.npz``, which the compare and export stages
read.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from ..errors import ReconError
from ..stratify import stratified_reconstruction
from .parallel import Ahead
from .scenarios import RIGID_SCENARIOS, SIMILARITY_SCENARIOS, ScenarioInputs
from .workspace import say

ATTEMPTS = 3  # random streams tried when the engine refuses for a reason a RANSAC draw can cause
RETRY_REASONS = ("metric_upgrade_failed", "planar_motion", "plane_at_infinity_ambiguous",
                 "plane_at_infinity_undetermined", "conic_not_positive_definite", "no_acceptable_model",
                 "coplanar_group", "too_few_correspondences", "implausible_calibration")
GUIDED_SCENARIOS = ("similar", "affine", "mirror")  # pairs from descriptors; a second round can add more
#: the square-pixel solve replaces a general K unlike a camera's when it reprojects within this
#: factor and slack of the general one's RMS (one parameter less changes an RMS by noise alone)
SQUARE_FIT_FACTOR, SQUARE_FIT_SLACK_PX = 1.25, 0.05
GUIDED_BELOW = 300  # inlier pairs of the first round under which the second round runs
#: fewest A/B pairs the engine is given (its 3-D homography needs five)
MIN_PAIRS = 5


@dataclass(frozen=True)
class EngineInputs:
    """A scene's :class:`ScenarioInputs` as the engine takes them, with the manual pairs: each
    manual pair's two points are two new columns at the end. ``observations`` (M, N, 2) pixels
    (NaN unseen); ``pairs`` (P, 2) columns (i on A, j on B), the last ``num_manual`` the manual
    ones; ``covariance`` (M, N, 2, 2) or None; ``at_infinity`` (N,) bool; ``undistorted`` (N,)
    bool or None."""

    observations: np.ndarray
    pairs: np.ndarray
    num_manual: int
    covariance: np.ndarray | None
    at_infinity: np.ndarray
    undistorted: np.ndarray | None


@dataclass(frozen=True)
class Solution:
    """What the reconstruct stage saves: the engine's ``result`` (a
    :class:`recon.StratifiedReconstruction`) for views ``names`` (M,) of ``size`` (width,
    height); the ``observations`` (M, N, 2) and ``correspondences`` (P, 2) it was solved from;
    ``keypoint`` (M, N0) keypoint of each scene column (-1 none); ``used`` (M, N) bool the
    observations the result explains; ``diagnostics`` for report.json."""

    result: object
    names: list
    size: tuple
    scenario: str
    intrinsics_model: str
    observations: np.ndarray
    correspondences: np.ndarray
    keypoint: np.ndarray
    used: np.ndarray
    diagnostics: dict


def solve_scene(sc: ScenarioInputs, labels, size: tuple, *, intrinsics: str | None = None,
                principal_point: tuple[float, float] | None = None, accept_implausible: bool = False) -> Solution:
    """The stratified reconstruction of a scene's inputs ``sc`` (views of ``size`` (width,
    height)), with the manual pairs of ``labels``; ``intrinsics`` the model (default general
    from 3 views, square_pixels from 2), ``principal_point`` (u, v) px held fixed, or None.

    Every result is held against :func:`recon.selfcheck.self_check` before it is kept: one that
    fails it counts as a refusal (``implausible_calibration``, another random stream is tried),
    unless ``accept_implausible``, which keeps the last such result when no stream gives a
    plausible one. ``diagnostics["self_check"]`` holds the kept result's checks.

    When the user gave no model and the default general K looks unlike a camera's
    (:func:`intrinsics_hint`: the views do not fix its aspect and skew, as with rotations about
    one axis), the scene is solved again with square pixels, the model of digital cameras, and
    that result is kept if it is not refused and reprojects as well
    (:func:`with_square_pixels_fallback`, ``diagnostics["intrinsics_fallback"]``): the
    general K's free aspect and skew also move its focal length (a benchmark scene: 1.5 % off,
    11 of its own σ)."""
    inp = engine_inputs(sc, labels)
    say(f"reconstruct: {sc.observations.shape[1]} tracks, {len(inp.pairs)} A/B pairs, stratified ...")
    model = intrinsics or ("general" if len(sc.names) >= 3 else "square_pixels")
    strata = {}  # each random stream's strata, solved once for both models
    ahead = {}  # the square-pixel first round, run ahead on the other core

    def solve_model(m):
        def after_first(first: FirstRound):
            # the fallback's question, asked early: a general first round unlike a camera is
            # most often still so after its guided round, when the square solve is needed
            if intrinsics is None and intrinsics_hint(first.result.K, m):
                ahead["square_pixels"] = Ahead(lambda: _first_round(
                    inp, sc, labels, size, "square_pixels", principal_point, accept_implausible, strata))

        pending = ahead.pop(m, None)
        return _solve_model(inp, sc, labels, size, m, principal_point, accept_implausible, strata,
                            first=pending.result if pending is not None else None, after_first=after_first)

    # BLAS on one thread: the solves are small products that two threads do no faster, and the
    # result is then the same on any machine, whether the square round ran ahead or not
    try:
        with threadpool_limits(1, user_api="blas"):
            res, corr, extra, model, hint = with_square_pixels_fallback(solve_model, model,
                                                                        chosen=intrinsics is not None)
    except ReconError as e:
        if not e.views:
            raise
        raise _with_view_names(e, sc.names) from None
    finally:
        for pending in ahead.values():
            pending.close()
    check = _self_check(res, inp.observations, size, labels.scenario)
    extra["self_check"] = check.as_json()
    if not check.ok:  # kept only with accept_implausible: say so loudly
        extra["warnings"] = [f"the result fails the self-check: {check.summary()}; written because of "
                             "--accept-implausible"]
        say(f"reconstruct: WARNING: {extra['warnings'][0]}")
    extra["manual_pairs"] = manual_pair_residuals(res, inp.observations, corr, inp.num_manual, sc.names)
    for m in extra["manual_pairs"]:
        if not m["inlier"]:
            worst = max(m["errors_px"], key=m["errors_px"].get) if m["errors_px"] else None
            where = f": its B point in {worst} is {m['errors_px'][worst]:.1f} px from where A maps it" if worst else ""
            say(f"reconstruct: manual pair {m['pair']} is an outlier of the final model{where}; check its clicks")
    if hint:
        say(f"reconstruct: {hint}")
        extra["intrinsics_hint"] = hint
    diagnostics = dict(res.diagnostics, faces={  # the planar faces the span check used
        "num_faces": len(sc.faces), "face_sizes": [int(len(f)) for f in sc.faces]},
        pure_translation=pure_translation(res, inp.observations, sc.faces, sc.names), **extra)
    return Solution(res, sc.names, size, labels.scenario, model, inp.observations, corr, sc.keypoint,
                    observations_used(res, inp.observations), diagnostics)


def with_square_pixels_fallback(solve_model, model: str, *, chosen: bool):
    """``solve_model(model)`` -> (result, correspondences, diagnostics); then, unless ``chosen``
    (the user gave the model), once more with square pixels when the general K looks unlike a camera's
    (:func:`intrinsics_hint`), keeping that second result unless it is refused or reprojects
    worse (:data:`SQUARE_FIT_FACTOR`). Returns (result,
    correspondences, diagnostics with ``intrinsics_fallback`` when tried, the model kept, the
    hint to show or None)."""
    res, corr, extra = solve_model(model)
    hint = intrinsics_hint(res.K, model)
    if not hint or chosen:
        return res, corr, extra, model, hint
    say(f"reconstruct: {hint.split(': these views')[0]}: solving again with square pixels "
        "(pass --intrinsics general to keep the general K) ...")
    rms = float(res.diagnostics["metric"]["rms_px"])
    fallback = {"from": model, "general_K": res.K.tolist(), "general_rms_px": rms, "hint": hint}
    try:
        square = solve_model("square_pixels")
    except ReconError as e:
        extra["intrinsics_fallback"] = {**fallback, "used": False, "refused": e.reason}
        return res, corr, extra, model, hint
    # pixels that are not square (an anamorphic lens, a video mode) reproject worse with square
    # ones: keep the general K then (the two fits differ by noise alone when they are square)
    square_rms = float(square[0].diagnostics["metric"]["rms_px"])
    fits = square_rms <= SQUARE_FIT_FACTOR * rms + SQUARE_FIT_SLACK_PX
    if not fits:
        extra["intrinsics_fallback"] = {**fallback, "used": False, "square_rms_px": square_rms}
        return res, corr, extra, model, hint
    res, corr, extra = square
    extra["intrinsics_fallback"] = {**fallback, "used": True, "square_rms_px": square_rms}
    return res, corr, extra, "square_pixels", None


def _with_view_names(error: ReconError, names: list) -> ReconError:
    """``error`` (a refusal naming its ``views`` by index) with the image each is appended to its
    message: "view k" means nothing to a user who gave a folder of photos."""
    named = "; ".join(f"view {k} is {names[k]}" for k in error.views if 0 <= k < len(names))
    message = f"{error.message} ({named[0].upper()}{named[1:]}.)" if named else error.message
    return ReconError(error.reason, message, views=error.views)


@dataclass(frozen=True)
class FirstRound:
    """One intrinsics model's first round: the ``result`` of its random streams (or the rescue
    through predicted pairs), ``attempts`` (the reason each stream was refused, then how it
    ended), and the rescue's correspondences (P, 2) and diagnostics, None when not rescued."""

    result: object
    attempts: list
    rescued_corr: np.ndarray | None = None
    rescued_diag: dict | None = None


def _first_round(inp: EngineInputs, sc: ScenarioInputs, labels, size: tuple, model: str, principal_point,
                 accept_implausible: bool, strata: dict) -> FirstRound:
    """The random streams of one intrinsics model and the rescue of a result short only of
    agreeing pairs (:func:`solve_with_restarts`); ``strata`` as in :func:`_solver`."""
    solve = _solver(inp, sc.faces, labels.scenario, size, model, principal_point, strata)
    rescued = {}

    def rescue(first):
        """The result the pairs that ``first`` predicts give, when it passes the self-check."""
        second, corr, diag = guided_round(first, solve, inp.observations, inp.pairs, inp.num_manual, sc.names,
                                          labels, force=True)
        if not diag["used"]:
            raise ReconError("implausible_calibration", "the predicted pairs gave no plausible result")
        rescued.update(corr=corr, diag={**diag, "rescued_implausible": True})
        return second

    res, attempts = solve_with_restarts(solve, inp.pairs, accept_implausible=accept_implausible,
                                        rescue=rescue if labels.scenario in GUIDED_SCENARIOS else None)
    return FirstRound(res, attempts, rescued.get("corr"), rescued.get("diag"))


def _solve_model(inp: EngineInputs, sc: ScenarioInputs, labels, size: tuple, model: str, principal_point,
                 accept_implausible: bool, strata: dict, *, first=None, after_first=None):
    """One intrinsics model's solve of :func:`solve_scene`: its first round
    (:func:`_first_round`, or ``first()`` when given: the same computed elsewhere), then
    ``after_first(that FirstRound)``, then the guided second round; ``strata`` as in
    :func:`_solver`. Returns (result, its correspondences (P, 2), diagnostics to add)."""
    got = first() if first is not None else _first_round(inp, sc, labels, size, model, principal_point,
                                                         accept_implausible, strata)
    if after_first is not None:
        after_first(got)
    extra = dict(sc.diagnostics)
    extra["attempts"] = got.attempts
    if got.rescued_corr is not None:
        extra["guided_pairs"] = got.rescued_diag
        return got.result, got.rescued_corr, extra
    if labels.scenario not in GUIDED_SCENARIOS:
        return got.result, inp.pairs, extra
    solve = _solver(inp, sc.faces, labels.scenario, size, model, principal_point, strata)
    res, corr, extra["guided_pairs"] = guided_round(got.result, solve, inp.observations, inp.pairs, inp.num_manual,
                                                    sc.names, labels)
    return res, corr, extra


def engine_inputs(sc: ScenarioInputs, labels) -> EngineInputs:
    """``sc`` with the manual pairs of ``labels`` appended (their columns padded in the
    covariance, at_infinity and undistorted flags); refuses fewer than ``MIN_PAIRS`` pairs."""
    obs, manual = manual_pairs(labels, sc.view_of, sc.observations)
    corr = np.vstack([sc.pairs, manual]).astype(int)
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
    if len(corr) < MIN_PAIRS:
        raise ReconError(
            "too_few_correspondences",
            f"Only {len(corr)} point pairs were found between objects A and B; outline both objects in "
            "more images, photograph them with more texture, or click manual pairs.",
        )
    return EngineInputs(obs, corr, len(manual), cov, inf, undistorted)


def manual_pairs(labels, view: dict, observations: np.ndarray):
    """Append each manual pair's two points as new tracks; return observations (M, N + 2Q, 2)
    and their pairs (Q, 2). ``view`` {image name: view index}; ``observations`` (M, N, 2)."""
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


class Implausible(ReconError):
    """``implausible_calibration``: a result that fails the self-check, kept in ``result`` for
    a caller that accepts it anyway; ``failed`` the names of the checks it failed."""

    def __init__(self, message: str, result, failed: tuple = ()):
        super().__init__("implausible_calibration", message)
        self.result = result
        self.failed = tuple(failed)


def _self_check(res, observations: np.ndarray, size: tuple, scenario: str):
    """:func:`recon.selfcheck.self_check` of ``res`` as this scenario needs it: the vanishing
    scenario's five pairs are constructed, not matched, so all of them must agree."""
    from ..selfcheck import self_check

    return self_check(res, observations, size,
                      min_inliers=len(res.affine.inliers) if scenario == "vanishing" else None)


def _solver(inp: EngineInputs, faces: list, scenario: str, size: tuple, model: str, principal_point,
            strata: dict | None = None):
    """``solve(pairs, seed=0, reuse=None)``: the engine on ``inp``'s observations with the
    given pairs (P, 2), random stream and strata to reuse, as this scenario needs it; a result
    that fails the self-check raises :class:`Implausible`.

    ``strata`` {seed: the first result of that random stream}, filled here and shared by the
    solvers of one scene's intrinsics models: the projective and quasi-affine strata do not
    depend on the model, so a seed solved before continues from that result's strata and
    stream (:meth:`recon.types.StratifiedReconstruction.stream_after_projective`), which gives
    what solving it afresh would."""
    vanishing = scenario == "vanishing"
    strata = {} if strata is None else strata

    def solve(pairs, seed=0, reuse=None):
        res = _engine(pairs, seed, reuse)
        check = _self_check(res, inp.observations, size, scenario)
        if not check.ok:
            raise Implausible(
                f"The result fails the self-check ({check.summary()}): no real camera gives it, so the pairs "
                "or the plane at infinity are probably wrong. Check that A and B outline matching objects "
                "and that manual pairs join the same points, add views or pairs on more faces, or pass "
                "--accept-implausible to write it anyway (with the warnings in the report).", res,
                tuple(c.name for c in check.failed))
        return res

    def _engine(pairs, seed, reuse):
        rng, warm = seed, True
        if reuse is None and seed in strata:  # this stream's strata from the other model's solve
            reuse, warm = strata[seed], False
            rng = reuse.stream_after_projective()
        res = stratified_reconstruction(
            inp.observations, pairs, intrinsics=model, rng=rng, huber=2.0, refine_radial=True, distortion=True,
            undistorted=inp.undistorted,  # vanishing points of undistorted lines: no lens model on them
            image_size=size, max_outlier_fraction=0.05, reject_outliers=True,
            at_infinity=inp.at_infinity if vanishing else None,
            planes=faces if len(faces) >= 4 else None,  # WH02 check on H_inf (Prop. 5)
            similarity=scenario in SIMILARITY_SCENARIOS, rigid=scenario in RIGID_SCENARIOS,
            reuse=reuse, warm_start=warm, observation_covariance=inp.covariance, principal_point=principal_point,
            progress=_throttled_progress(),
        )
        if reuse is None:
            strata[seed] = res
        return res

    return solve


def solve_with_restarts(solve, corr: np.ndarray, *, accept_implausible: bool = False, rescue=None):
    """``solve(corr, seed)`` for seeds 0, 1, ... until one is not refused for one of
    ``RETRY_REASONS`` (RANSAC restarts: on a thin scene one random stream in three can settle on
    a wrong 3-D homography that the engine's checks then refuse). Raises the first refusal when
    every attempt is refused, except that
    - with ``rescue``, a result refused as implausible for too few agreeing pairs alone (the
      check ``pair_inliers``) is handed to ``rescue(result)``, which returns a result that
      passes the whole self-check or raises a ReconError (see :func:`predicted_pairs_rescue`);
    - with ``accept_implausible`` the last result refused as implausible
      (:class:`Implausible`) is returned then.
    Returns (result, [reason refused or "solved" per attempt])."""
    tried, first, implausible, few_pairs = [], None, None, None
    for seed in range(ATTEMPTS):
        try:
            res = solve(corr, seed)
        except ReconError as e:
            if e.reason not in RETRY_REASONS:
                raise
            first = first or e
            tried.append(e.reason)
            if isinstance(e, Implausible):
                implausible = e.result
                if e.failed == ("pair_inliers",) and few_pairs is None:
                    few_pairs = e.result
            if seed + 1 < ATTEMPTS:
                say(f"reconstruct: refused ({e.reason}) with random stream {seed}, trying another ...")
            continue
        return res, [*tried, "solved"]
    if rescue is not None and few_pairs is not None:
        try:
            return rescue(few_pairs), [*tried, "solved_from_predicted_pairs"]
        except ReconError as e:
            tried.append(f"rescue: {e.reason}")
    if accept_implausible and implausible is not None:
        return implausible, [*tried, "accepted_implausible"]
    raise first


def guided_round(res, solve, obs: np.ndarray, corr: np.ndarray, num_manual: int, names: list, labels, *,
                 force: bool = False):
    """A second solve with the pairs the first one predicts (:func:`recon.photos.pairs.guided_pairs`).

    Runs when the first round kept fewer than ``GUIDED_BELOW`` pairs (or ``force``); the second
    result is kept when it succeeds (``solve`` self-checks it) and keeps more pairs. Manual pairs
    (the last ``num_manual`` rows of ``corr`` (P, 2)) stay in. Returns (result, its
    correspondences (P', 2), diagnostics).

    With ``force`` it also rescues a first result refused only for too few agreeing pairs (under
    30 % of them: :mod:`recon.selfcheck`), as a repeated print gives: pairs that look alike join
    a face of A to each face of B that carries its print, and one 3-D map can agree with only
    one of those. The first result is then kept only through the second, which must predict
    more pairs than the first had agreeing (each within 3 px of its prediction in two views or
    more, one-to-one) and pass the whole self-check on them: a coincidental 3-D map predicts
    few.
    """
    first = int(res.affine.inliers.sum())
    diag = {"first_round_pairs": int(len(corr)), "first_round_inliers": first, "used": False}
    if first >= GUIDED_BELOW and not force:
        return res, corr, diag
    guided = _predicted_pairs(res, obs, names, labels)
    diag["pairs"] = int(len(guided))
    if len(guided) <= first:
        return res, corr, diag
    say(f"reconstruct: {len(guided)} pairs predicted by the first solution ({first} kept), solving again ...")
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


def _predicted_pairs(res, obs: np.ndarray, names: list, labels) -> np.ndarray:
    """(P, 2) pairs of tracks only in A and only in B that ``res``'s affine map joins, less the
    user's exclusions."""
    from .pairs import AffinePairs, drop_excluded, guided_pairs, tracks_in_polygon

    in_a = tracks_in_polygon(obs, names, labels, "A")
    in_b = tracks_in_polygon(obs, names, labels, "B")
    guided = guided_pairs(res, obs, in_a & ~in_b, in_b & ~in_a)
    return drop_excluded(AffinePairs(guided, []), obs, names, labels.excluded).pairs


def manual_pair_residuals(res, obs: np.ndarray, corr: np.ndarray, num_manual: int, names: list) -> list[dict]:
    """How well the final model explains each manual pair (the last ``num_manual`` rows of
    ``corr`` (P, 2), columns of ``obs`` (M, N, 2)): [{"pair": k, "inlier": bool, "errors_px":
    {view name: px}}], the errors being those of the B clicks against where the model maps the
    A point (Y = A X, projected with recon's K and k1)."""
    from ..bundle import distorted_projection

    if num_manual == 0:
        return []
    m = res.metric
    rows = np.arange(len(corr) - num_manual, len(corr))
    i, j = corr[rows, 0], corr[rows, 1]
    Y = m.points[i] @ m.affine.T if m.affine is not None else np.full((len(i), 4), np.nan)
    predicted = distorted_projection(m.K, m.radial, m.rotations, m.translations, Y)  # (M, Q, 2)
    clicked = obs[:, j] if m.raw_pixels else res.projective.undistort(obs)[:, j]
    err = np.linalg.norm(predicted - clicked, axis=-1)  # (M, Q)
    inlier = res.affine.inliers[rows] if len(res.affine.inliers) == len(corr) else np.zeros(num_manual, bool)
    return [{"pair": int(k), "inlier": bool(inlier[k]),
             "errors_px": {names[v]: float(err[v, k]) for v in range(len(names)) if np.isfinite(err[v, k])}}
            for k in range(num_manual)]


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


def pure_translation(res, obs: np.ndarray, faces: list, names: list, max_rotation_deg: float = 0.5,
                     min_points: int = 8) -> list[dict]:
    """WH02 standard homographies (σ) of the faces between view 0 and every view that differs
    from it by a pure translation (rotation under ``max_rotation_deg``); empty when none does.
    ``obs`` (M, N, 2) pixels; ``faces`` column index arrays."""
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
        except ReconError as e:
            planes = [{"error": e.message}]
        out.append({"views": [names[0], names[i]], "rotation_deg": angle, "planes": planes})
    return out


def observations_used(res, obs: np.ndarray, max_px: float = 4.0) -> np.ndarray:
    """(M, N) bool: observations the result explains: not rejected as outliers by the engine,
    in front of the camera, and reprojected within ``max_px`` (or 4 RMS) by recon's final model.
    ``obs`` (M, N, 2) pixels."""
    from ..bundle import distorted_projection

    m = res.metric
    u = res.metric_observations(obs)
    X = m.points
    depth = np.einsum("mij,nj->mni", m.rotations, X[:, :3])[..., 2] + m.translations[:, None, 2] * X[None, :, 3]
    with np.errstate(invalid="ignore"):
        err = np.linalg.norm(distorted_projection(m.K, m.radial, m.rotations, m.translations, X,
                                                  res.projective.undistorted if m.raw_pixels else None) - u, axis=-1)
        return np.isfinite(err) & (err < max(max_px, 4.0 * m.rms)) & (depth > 0)


def save_solution(path: str, sol: Solution, *, refined: bool, settings: str) -> None:
    """Write ``sol`` to ``path`` (.npz; the caller moves it into place): the keys the compare
    and export stages read, ``refined`` and the workspace ``settings`` it was made with."""
    res = sol.result
    np.savez(
        path, names=np.array(sol.names), size=np.array(sol.size), K=res.K, points=res.points, used=sol.used,
        rotations=res.metric.rotations, translations=res.metric.translations,
        observations=sol.observations, correspondences=sol.correspondences, inliers=res.affine.inliers,
        keypoint=sol.keypoint, intrinsics_model=np.array(sol.intrinsics_model), scenario=np.array(sol.scenario),
        refined=np.array(bool(refined)), settings=np.array(settings),
        diagnostics=np.array(json.dumps(sol.diagnostics)),
    )


#: seconds between two progress lines of one solve
PROGRESS_EVERY_S = 2.0


def _throttled_progress():
    """The engine's ``progress(message)`` for the command line: a line on stderr at most every
    PROGRESS_EVERY_S seconds, so that a long solve is never silent and a short one adds none."""
    last = time.monotonic()

    def tell(message: str) -> None:
        nonlocal last
        if time.monotonic() - last >= PROGRESS_EVERY_S:
            say(f"reconstruct: {message}")
            last = time.monotonic()

    return tell
