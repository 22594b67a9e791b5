"""Threads for the photo pipeline's per-view and per-pair work.

OpenCV (SIFT, USAC, ECC) and NumPy's matrix products and loops on large arrays release the GIL,
so threads share the cores without copying images or descriptors into other processes. Every
task is independent of the others and the results come back in the order of the inputs, so a
result does not depend on the number of threads.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable

import numpy as np

__all__ = ["thread_map", "chunked_thread_map"]


def cores() -> int:
    """The cores this process may run on."""
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def thread_map(task: Callable, items: Iterable, workers: int | None = None) -> list:
    """[task(x) for x in items] on ``workers`` threads (default one per core), in order; one
    thread runs them in this one.

    With several threads, BLAS runs one thread of its own in each meanwhile (threadpoolctl):
    the threads already share the cores, and OpenBLAS's own threads on top of them would
    contend for them (matching 55 Sceaux view pairs' descriptors took 10.1 s on 2 threads
    with BLAS's 2 each, 6.7 s with 1 each, 8.3 s on one thread)."""
    from threadpoolctl import threadpool_limits

    items = list(items)
    workers = min(workers or cores(), max(len(items), 1))
    if workers == 1:
        return [task(x) for x in items]
    with threadpool_limits(1, user_api="blas"), ThreadPoolExecutor(workers) as pool:
        return list(pool.map(task, items))


def chunked_thread_map(task: Callable[[int], object], count: int, workers: int | None = None) -> list:
    """[task(0), ..., task(count - 1)] by :func:`thread_map` in 4 chunks a thread: for tasks so
    short that one future each would cost more than the task."""
    workers = workers or cores()
    chunks = np.array_split(np.arange(count), 4 * workers) if count else []
    parts = thread_map(lambda ks: [task(int(k)) for k in ks], chunks, workers)
    return [out for part in parts for out in part]
