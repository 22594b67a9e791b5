"""recon.photos.parallel: threads that do not change results.

The per-view and per-pair work of the photo pipeline runs on threads; what it returns must be
what one thread returns, in the same order, whatever the number of threads."""

import dataclasses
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
