"""Threads for the photo pipeline's per-view and per-pair work, and a process for work that
may be needed later.

OpenCV (SIFT, USAC, ECC) and NumPy's matrix products and loops on large arrays release the GIL,
so threads share the cores without copying images or descriptors into other processes. Every
task is independent of the others and the results come back in the order of the inputs, so a
result does not depend on the number of threads.

The engine's solves are Python holding the GIL: :class:`Ahead` runs one that may be needed
later in a forked process on the other core while this one goes on, and hands over its result
(or refusal, and the lines it printed) when asked; the same as computing it then.
"""

from __future__ import annotations

import io
import logging
import os
import sys
import traceback
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable

import numpy as np

from ..errors import ReconError

__all__ = ["thread_map", "chunked_thread_map", "Ahead"]

log = logging.getLogger(__name__)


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


class Ahead:
    """``task()``, started now in a forked child process when this machine has a second core,
    its result taken by :meth:`result`; computed there and then, in this process, otherwise
    (or with ``fork=False``).

    The child starts from a copy of this process's memory, so ``task`` reads what exists now
    (a closure is not pickled); what it returns, or the :class:`~recon.errors.ReconError` it
    raises, comes back pickled, with the lines it wrote to stderr (its log's too), which
    :meth:`result` writes when it hands them over: the log reads as if the task ran at that
    point. The task runs with BLAS on one thread wherever it runs, in the child or here, so
    that the two are the same computation. A child that fails otherwise (an exception that is
    no refusal, a crash, a result that does not pickle) is logged and the task computed here,
    so the result never depends on whether it ran ahead. Use as a context manager: leaving it
    stops a child whose result was not taken."""

    def __init__(self, task: Callable[[], object], *, fork: bool | None = None):
        self._task = task
        self._proc = self._conn = None
        if fork is None:  # fork is the start method that copies the memory; Linux has it safely
            fork = cores() >= 2 and sys.platform.startswith("linux")
        if fork:
            import multiprocessing

            ctx = multiprocessing.get_context("fork")
            self._conn, child_end = ctx.Pipe(duplex=False)
            self._proc = ctx.Process(target=_run_child, args=(task, child_end), daemon=True)
            try:
                self._proc.start()
            except OSError as e:  # no process to be had (memory, a limit): the task runs here
                log.warning("could not start a process for a task run ahead (%s); it runs in turn", e)
                self._conn.close()
                self._proc = self._conn = None
            child_end.close()
        self._forked = self._proc is not None

    @property
    def forked(self) -> bool:
        """Whether the task was started in a child process."""
        return self._forked

    def result(self):
        """The task's value (or its ReconError raised), from the child or computed here."""
        got = None
        if self._proc is not None:
            try:
                got = self._conn.recv()
            except (EOFError, OSError):
                got = None
            self.close()
        if got is None or got[0] == "failed":
            if got is not None:
                log.warning("the task run ahead failed in its process; computing it here:\n%s", got[1])
            from threadpoolctl import threadpool_limits

            with threadpool_limits(1, user_api="blas"):  # as in the child
                return self._task()
        kind, value, printed = got
        sys.stderr.write(printed)
        sys.stderr.flush()
        if kind == "refused":
            raise value
        return value

    def close(self) -> None:
        """Stop the child (if still running: killed, it holds nothing to clean up) and release
        it."""
        if self._proc is not None:
            if self._proc.is_alive():
                self._proc.kill()
            self._proc.join()
            self._conn.close()
            self._proc = None

    def __enter__(self) -> Ahead:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _run_child(task: Callable[[], object], conn) -> None:
    """:class:`Ahead`'s child: ``task()`` with stderr captured (the log's handlers on it too)
    and BLAS on one thread; sends ("value", result, printed), ("refused", error, printed) or
    ("failed", traceback)."""
    from threadpoolctl import threadpool_limits

    printed = io.StringIO()
    original, sys.stderr = sys.stderr, printed
    for handler in logging.getLogger().handlers:  # the log's lines on stderr are held with the rest
        if isinstance(handler, logging.StreamHandler) and handler.stream in (original, sys.__stderr__):
            handler.setStream(printed)
    try:
        try:
            with threadpool_limits(1, user_api="blas"):
                got = ("value", task(), printed.getvalue())
        except ReconError as e:
            got = ("refused", e, printed.getvalue())
        conn.send(got)
    except BaseException:  # anything else: the parent computes the task itself
        conn.send(("failed", traceback.format_exc()))
    finally:
        conn.close()
