"""recon.photos.parallel: threads that do not change results.

The per-view and per-pair work of the photo pipeline runs on threads; what it returns must be
what one thread returns, in the same order, whatever the number of threads."""

import dataclasses
import sys
import threading
import time

import numpy as np
from threadpoolctl import threadpool_info

from recon.photos.object_matches import with_object_matches
from recon.photos.parallel import chunked_thread_map, thread_map

from .test_object_matches import _copies_scene


def _blas_threads():
    return [(i["internal_api"], i["num_threads"]) for i in threadpool_info() if i["user_api"] == "blas"]


def test_thread_map_keeps_the_order_uses_threads_and_restores_blas():
    """Tasks that finish in reverse order come back in the inputs' order; they ran on two
    threads at once (two tasks that each wait for the other to start); BLAS runs one thread
    inside and its setting is back afterwards."""
    before = _blas_threads()
    started = [threading.Event(), threading.Event()]
    inside = []

    def task(k):
        started[k].set()
        assert started[1 - k].wait(5.0), "the other task never ran beside this one"
        time.sleep(0.05 * (2 - k))  # the first finishes last
        inside.append(_blas_threads())
        return 10 * k

    assert thread_map(task, [0, 1], workers=2) == [0, 10]
    assert all(n == 1 for seen in inside for _, n in seen)
    assert _blas_threads() == before
    assert thread_map(lambda k: k * k, range(7), workers=1) == [k * k for k in range(7)]
    assert chunked_thread_map(lambda k: -k, 25, workers=2) == [-k for k in range(25)]
    assert thread_map(lambda k: k, [], workers=2) == []


def test_object_matches_do_not_depend_on_the_thread_count():
    """The same view pairs matched on one thread and on two give the same matches, pair by pair
    in the same order (the scene's pair and its reverse: two jobs)."""
    features, labels = _copies_scene(1)
    (key, tm), = features.matches.items()
    features = dataclasses.replace(features, matches={key: tm, key[::-1]: tm[:, ::-1].copy()})
    one = with_object_matches(features, labels, workers=1).matches
    two = with_object_matches(features, labels, workers=2).matches
    assert list(one) == list(two) == [key, key[::-1]]
    for k in one:
        assert len(one[k]) > len(features.matches[k])  # the objects' matches were added
        np.testing.assert_array_equal(one[k], two[k])


def _pid_and_blas(tag):
    import logging
    import os

    print(f"line from {tag}", file=sys.stderr)
    logging.getLogger("recon.test").warning("log from %s", tag)
    return os.getpid(), _blas_threads()


def test_ahead_runs_in_a_child_and_hands_over_its_value_its_refusal_and_its_lines(capsys):
    """A task run ahead runs in another process with BLAS on one thread; its value, and the line
    it printed, come when the result is taken; a refusal is raised with its reason and fields;
    without the fork the same task runs in this process when asked."""
    import os

    from recon.errors import ReconError
    from recon.photos.parallel import Ahead

    import logging

    handler = logging.StreamHandler(sys.stderr)  # as recon's command line logs (basicConfig)
    logging.getLogger().addHandler(handler)
    try:
        with Ahead(lambda: _pid_and_blas("child")) as ahead:
            assert ahead.forked
            time.sleep(0.2)
            assert "from child" not in capsys.readouterr().err  # held until the result is taken
            pid, blas = ahead.result()
    finally:
        logging.getLogger().removeHandler(handler)
    assert pid != os.getpid() and all(n == 1 for _, n in blas)
    assert capsys.readouterr().err == "line from child\nlog from child\n"

    def refuse():
        error = ReconError("metric_upgrade_failed", "no metric upgrade")
        error.result = np.arange(3)
        raise error

    with Ahead(refuse) as ahead:
        try:
            ahead.result()
        except ReconError as e:
            assert (e.reason, e.message) == ("metric_upgrade_failed", "no metric upgrade")
            np.testing.assert_array_equal(e.result, np.arange(3))
        else:
            raise AssertionError("the refusal was not raised")
    with Ahead(lambda: _pid_and_blas("here"), fork=False) as ahead:
        pid, blas = ahead.result()
        assert not ahead.forked and pid == os.getpid() and all(n == 1 for _, n in blas)


def test_ahead_computes_the_task_here_when_the_child_fails_and_stops_an_unused_child():
    """A child that raises what is no refusal, or dies, leaves the task to this process (the same
    value); leaving the block stops a child whose result was never taken."""
    import os

    from recon.photos.parallel import Ahead

    here = os.getpid()

    def fails_away_from_home():
        if os.getpid() != here:
            raise RuntimeError("a bug in the child")
        return "computed here"

    def dies_away_from_home():
        if os.getpid() != here:
            os._exit(3)
        return "computed here"

    for task in (fails_away_from_home, dies_away_from_home):
        with Ahead(task) as ahead:
            assert ahead.forked and ahead.result() == "computed here"
    with Ahead(lambda: time.sleep(60)) as ahead:
        proc = ahead._proc
    assert not proc.is_alive()


def test_the_square_pixel_round_run_ahead_gives_the_result_of_running_it_in_turn(monkeypatch):
    """solve_scene with the square-pixel fallback (every general K taken for one unlike a
    camera's): its first round run ahead in a child gives the K and points of the two models
    solved one after the other, bit for bit, and the diagnostics of solve_scene without the
    fork."""
    import functools

    from threadpoolctl import threadpool_limits

    import recon.photos.solve as solve_module
    from recon.photos.parallel import Ahead
    from recon.photos.scenarios import ScenarioInputs
    from recon.simulate import random_scene

    scene = random_scene(300, 4, rng=5, scenario="affine", K=np.array([[1500.0, 0, 800], [0, 1500, 600], [0, 0, 1]]))
    obs = scene.observations + np.random.default_rng(6).normal(0.0, 0.5, scene.observations.shape)
    names = [f"{m}.jpg" for m in range(len(obs))]
    sc = ScenarioInputs(names, {n: m for m, n in enumerate(names)}, obs, scene.correspondences, [],
                        -np.ones(obs.shape[:2], int), scene.at_infinity, {})
    labels = type("Labels", (), {"scenario": "affine", "pairs": [], "polygons": {}, "excluded": []})()
    monkeypatch.setattr(solve_module, "intrinsics_hint",
                        lambda K, model: "the general K is unlike a camera's" if model == "general" else None)
    monkeypatch.setattr(solve_module, "_predicted_pairs", lambda *a: np.zeros((0, 2), int))
    with threadpool_limits(1, user_api="blas"):  # as solve_scene solves
        strata, inp = {}, solve_module.engine_inputs(sc, labels)
        for model in ("general", "square_pixels"):
            in_turn, _, _ = solve_module._solve_model(inp, sc, labels, (1600, 1200), model, None, False, strata)
    started = []

    def spied(fork):
        def make(task):
            started.append(Ahead(task, fork=fork))
            return started[-1]
        return make

    got = {}
    for fork in (True, False):
        monkeypatch.setattr(solve_module, "Ahead", spied(fork))
        got[fork] = solve_module.solve_scene(sc, labels, (1600, 1200))
    assert [a.forked for a in started] == [True, False]
    assert got[True].intrinsics_model == "square_pixels" and got[True].diagnostics["intrinsics_fallback"]["used"]
    np.testing.assert_array_equal(got[True].result.K, in_turn.K)
    np.testing.assert_array_equal(got[True].result.points, in_turn.points)
    strip = functools.partial(_without, keys=("timings", "seconds"))
    assert strip(got[True].diagnostics) == strip(got[False].diagnostics)


def _without(x, keys):
    """``x`` (nested dicts and lists) without the entries named ``keys``, arrays as lists."""
    if isinstance(x, dict):
        return {k: _without(v, keys) for k, v in x.items() if k not in keys}
    if isinstance(x, (list, tuple)):
        return [_without(v, keys) for v in x]
    return x.tolist() if isinstance(x, np.ndarray) else x


def test_ahead_runs_the_task_in_turn_when_no_process_can_be_started(monkeypatch):
    """A fork that fails (no memory for it, a process limit) leaves the task to this process."""
    import multiprocessing
    import os

    from recon.photos.parallel import Ahead

    def refuse(self):
        raise OSError(12, "Cannot allocate memory")

    monkeypatch.setattr(multiprocessing.get_context("fork").Process, "start", refuse)
    with Ahead(lambda: os.getpid(), fork=True) as ahead:
        assert not ahead.forked and ahead.result() == os.getpid()
