"""Ctrl-C and SIGTERM: how a signal reaches the work, and where it must wait.

The command line turns SIGINT into :class:`KeyboardInterrupt` (Python's own) and SIGTERM into
:class:`Terminated` (:func:`install_handlers`); both leave the stages like any exception, so
each stage's temporary files are removed on the way out (:func:`recon.photos.workspace.locked`)
and ``recon`` exits 130 or 143 with one line.

Two places need more than that:

- **Moving finished artefacts into place** (a folder replaced in two renames, the artefact
  and then its freshness stamp) must not stop half-way: :func:`uninterrupted` holds a signal
  until the block ends, and raises it then.
- **COLMAP's work** (pycolmap's extraction, matching, mapping) runs in C++ in the calling
  thread, and Python runs a signal handler only between bytecodes: Ctrl-C during an extraction
  took effect when the extraction ended (77 s later in one measurement). :func:`in_child`
  runs such a call in a child process and waits in a way a signal interrupts; the child is
  then killed (its C++ work cannot be asked to stop) and the exception goes on up.
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import threading

from ..errors import ReconError

log = logging.getLogger(__name__)


class Terminated(BaseException):
    """SIGTERM arrived: raised in the main thread as :class:`KeyboardInterrupt` is for SIGINT
    (a BaseException, so ``except Exception`` does not swallow it)."""


#: open :func:`uninterrupted` blocks in the main thread, and the signal held by them
_held = {"depth": 0, "signal": None}


def _raise_for(signum: int) -> None:
    if signum == signal.SIGTERM:
        raise Terminated()
    raise KeyboardInterrupt()


def _handler(signum, frame) -> None:
    if _held["depth"]:
        _held["signal"] = signum
        return
    _raise_for(signum)


def install_handlers(*, after_pycolmap: bool = True) -> None:
    """SIGINT -> KeyboardInterrupt and SIGTERM -> :class:`Terminated`, both held inside
    :func:`uninterrupted`. Only the main thread can install handlers; elsewhere a no-op.

    ``after_pycolmap`` imports pycolmap first: importing it installs glog's failure handler for
    SIGTERM, which prints a stack trace and kills the process by the signal, so the stages
    could not clean up; installed after it, recon's handler is the one that runs."""
    if threading.current_thread() is not threading.main_thread():
        return
    if after_pycolmap:
        try:
            import pycolmap  # noqa: F401
        except ImportError:  # the photo pipeline will say so where it needs it
            pass
    signal.signal(signal.SIGINT, _handler)
    signal.signal(signal.SIGTERM, _handler)


@contextlib.contextmanager
def uninterrupted():
    """Hold SIGINT and SIGTERM (with :func:`install_handlers`' handlers) until the block ends,
    then raise the one that came. In other threads, which signals do not reach, a no-op."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    _held["depth"] += 1
    try:
        yield
    finally:
        _held["depth"] -= 1
        if not _held["depth"] and _held["signal"] is not None:
            signum, _held["signal"] = _held["signal"], None
            _raise_for(signum)


#: the modules every child loads once, in the server its children are forked from
_PRELOAD = ["pycolmap", "recon.photos.colmap_db", "recon.photos.reference"]
_context = {}


def _forkserver():
    """multiprocessing's forkserver context: a clean process started once, pycolmap loaded,
    that forks each child (forking this process, with its threads, would not be safe)."""
    if "ctx" not in _context:
        import multiprocessing

        ctx = multiprocessing.get_context("forkserver")
        ctx.set_forkserver_preload(_PRELOAD)
        _context["ctx"] = ctx
    return _context["ctx"]


def start_child_server() -> None:
    """Start the fork server now (it loads pycolmap, a second or more), so that it is ready when
    the first COLMAP call comes and a signal meets a child that can be killed."""
    _forkserver()
    from multiprocessing import forkserver

    forkserver.ensure_running()


#: seconds between two calls of :func:`in_child`'s ``poll`` while the child works
POLL_EVERY_S = 1.0


def in_child(fn, /, *args, poll=None, **kwargs):
    """``fn(*args, **kwargs)`` in a child process; its result (picklable) is returned, and a
    :class:`ReconError` it raises is raised here. Any other exception there becomes a
    RuntimeError naming it (the child's traceback is logged at INFO).

    A signal while the child works (Ctrl-C, SIGTERM) raises here at once: the child is killed
    and waited for, so its temporary files can be removed, then the exception goes on. ``fn``
    must be a module-level function (the child imports it by name). ``poll()``, when given, is
    called in this process every :data:`POLL_EVERY_S` seconds while the child works (a
    progress display reading what the child has written so far).
    """
    from multiprocessing.connection import wait

    ctx = _forkserver()
    receive, send = ctx.Pipe(duplex=False)
    child = ctx.Process(target=_child, args=(send, fn, args, kwargs), daemon=True, name=f"recon {fn.__name__}")
    try:
        with uninterrupted():  # until the child exists (the server may still be loading pycolmap) and can be killed
            child.start()
        send.close()
        while not wait([receive, child.sentinel], timeout=None if poll is None else POLL_EVERY_S):
            poll()
        try:
            message = receive.recv() if receive.poll() else None
        except EOFError:  # it ended without sending: it died, or never reached fn
            message = None
    except BaseException:  # a signal, or this process failing: the child's work has no one to go to
        if child.pid is not None:
            child.kill()
            child.join()
        raise
    finally:
        receive.close()
    child.join()
    if message is None:
        code = child.exitcode
        why = ("it was killed (out of memory?)" if code is not None and code < 0 else
               "a script that calls recon must run its own code under `if __name__ == \"__main__\":`, since "
               "each child process imports the script first (multiprocessing's forkserver)")
        raise RuntimeError(f"{fn.__name__} ended its process without a result (exit code {code}): {why}")
    status, value, trace = message
    if status == "ok":
        return value
    if trace:
        log.info("%s failed in its child process:\n%s", fn.__name__, trace)
    raise value


def _child(conn, fn, args, kwargs) -> None:
    """The child's side of :func:`in_child`: run ``fn``, send ("ok", result, None) or ("error",
    exception, traceback text)."""
    import traceback

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides, and kills this process
    signal.signal(signal.SIGTERM, signal.SIG_DFL)  # not glog's stack trace: the process group's SIGTERM ends it
    _die_with_parent()
    try:
        message = ("ok", fn(*args, **kwargs), None)
    except ReconError as e:
        message = ("error", e, None)
    except BaseException as e:  # noqa: BLE001  whatever it is, the parent reports it
        message = ("error", RuntimeError(f"{type(e).__name__}: {e}"), traceback.format_exc())
    conn.send(message)
    conn.close()


def _die_with_parent() -> None:
    """Linux: SIGKILL this process when the fork server that forked it ends, and let the fork
    server end with recon's process: it waits for every holder of its "alive" pipe, and each
    child inherits one (multiprocessing's private ``_forkserver_alive_fd``), so a recon killed
    outright (SIGKILL) would leave its COLMAP child working to the end."""
    try:
        from multiprocessing import forkserver

        server = getattr(forkserver, "_forkserver", None)
        fd = getattr(server, "_forkserver_alive_fd", None)
        if isinstance(fd, int):
            os.close(fd)
            server._forkserver_alive_fd = None
    except OSError:
        pass
    try:
        import ctypes

        PR_SET_PDEATHSIG = 1
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGKILL)
    except (OSError, AttributeError):  # not Linux: the child ends with its work
        pass
