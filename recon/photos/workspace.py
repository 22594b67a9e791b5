"""The workspace of a scene: where each stage reads and writes, when a stage is current, and who
may work in it.

- Every artefact is written to a temporary file or folder (a name holding ``.tmp``) and moved
  into place with its stamp (:func:`replace_atomic`, :func:`write_stamp`, under
  :func:`~recon.photos.interrupts.uninterrupted`), so a stage that fails or is interrupted
  leaves the previous complete artefact and no temporary (:func:`remove_temporaries`).
- A stage is current when its stamp (``.work/stamps/STAGE.json``) holds the digest of what it
  was made from: the contents of its input files (SHA-256, not their modification times: a
  photo replaced by an older file is a change) and every setting that changes its result, and
  the stamps of the stages before it (:func:`is_current`).
- One run at a time: :func:`locked` holds ``.work/lock``; a second run on the same output folder
  refuses (``workspace_busy``) instead of waiting, so that two runs never mix their artefacts
  and a script sees at once that it must wait or use another ``--out``.
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import json
import os
import re
import shutil
import sys
import threading
from dataclasses import dataclass

from ..errors import ReconError
from .interrupts import uninterrupted


@dataclass(frozen=True, kw_only=True)
class Workspace:
    """Where a scene's stages read and write, and the settings they run with. ``out`` is the
    output folder; intermediate artefacts go under ``out/.work/``."""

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
    #: write a result that fails the self-check (recon.selfcheck) instead of refusing it
    accept_implausible: bool = False

    def reconstruction_settings(self) -> str:
        """What, besides its inputs, makes a reconstruction: one changed redoes the stage."""
        return (f"refine={self.refine} intrinsics={self.intrinsics} principal_point={self.principal_point}"
                + (" accept_implausible=True" if self.accept_implausible else ""))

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

    @property
    def photo_dir(self) -> str:
        """The photos as every stage reads them (the ``photos`` stage: upright, one per view)."""
        return self.work_path("photos")


def file_digest(path: str) -> str:
    """SHA-256 of a file's bytes (hex)."""
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def digest(data) -> str:
    """SHA-256 (hex) of a JSON-able value, keys sorted: the same content, the same digest."""
    return hashlib.sha256(json.dumps(data, sort_keys=True, default=str).encode()).hexdigest()


def _stamp_path(ws: Workspace, stage: str) -> str:
    return ws.work_path(os.path.join("stamps", f"{stage}.json"))


def read_stamp(ws: Workspace, stage: str) -> dict | None:
    """``{"key": digest, "inputs": {...}}`` of the stage's last complete run, or None."""
    try:
        with open(_stamp_path(ws, stage)) as f:
            stamp = json.load(f)
    except (OSError, ValueError):
        return None
    return stamp if isinstance(stamp, dict) and "key" in stamp else None


def stamp_key(ws: Workspace, stage: str) -> str | None:
    """The digest the stage's artefacts were last made from (None: never made, or incomplete)."""
    stamp = read_stamp(ws, stage)
    return None if stamp is None else stamp["key"]


def is_current(ws: Workspace, stage: str, inputs: dict, outputs: list[str]) -> bool:
    """True when every output exists and the stage's stamp is of these ``inputs`` (digests of
    files and stamps of earlier stages, and the settings)."""
    return all(os.path.exists(p) for p in outputs) and stamp_key(ws, stage) == digest(inputs)


def write_stamp(ws: Workspace, stage: str, inputs: dict) -> None:
    """Record that the stage's artefacts, now in place, were made from ``inputs``."""
    path = _stamp_path(ws, stage)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump({"key": digest(inputs), "inputs": inputs}, f, indent=1, sort_keys=True, default=str)
    os.replace(path + ".tmp", path)


def drop_stamp(ws: Workspace, stage: str) -> None:
    """Forget the stage's stamp (its artefact is gone or no longer of its inputs)."""
    with contextlib.suppress(FileNotFoundError):
        os.remove(_stamp_path(ws, stage))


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


def replace_atomic(tmp: str, final: str) -> None:
    """Move a finished file or folder into place, replacing an older one. A folder takes two
    renames (the old one aside, the new one in); no signal lands between them."""
    with uninterrupted():
        if os.path.isdir(final) and not os.path.islink(final):
            old = final + ".old"
            shutil.rmtree(old, ignore_errors=True)
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)


def commit(ws: Workspace, stage_name: str, inputs: dict, moves: list) -> None:
    """Move each finished (temporary, final) of ``moves`` into place and stamp the stage with
    ``inputs``, all or nothing as far as a signal goes."""
    with uninterrupted():
        for tmp, final in moves:
            replace_atomic(tmp, final)
        write_stamp(ws, stage_name, inputs)


#: the names of temporaries: ``X.tmp``, ``X.tmp.npz``, ``X.tmp/`` while written (and SQLite's
#: ``X.tmp-wal``, ``X.tmp-shm`` beside a database), ``X.old`` while replaced
_TEMPORARY = re.compile(r"\.tmp([.-][A-Za-z0-9]+)?$|\.old$")


def remove_temporaries(ws: Workspace) -> list[str]:
    """Remove what an interrupted or failed stage left in ``OUT/`` and ``OUT/.work/`` (and the
    stamps folder); a folder set aside by :func:`replace_atomic` whose replacement never came is
    moved back. Returns the names removed."""
    removed = []
    for folder in (ws.out, ws.work, ws.work_path("stamps")):
        if not os.path.isdir(folder):
            continue
        for name in os.listdir(folder):
            if not _TEMPORARY.search(name):
                continue
            path = os.path.join(folder, name)
            if name.endswith(".old") and not os.path.exists(path[: -len(".old")]):
                os.replace(path, path[: -len(".old")])  # the previous complete artefact, back in place
                continue
            if os.path.isdir(path) and not os.path.islink(path):
                shutil.rmtree(path, ignore_errors=True)
            else:
                with contextlib.suppress(FileNotFoundError):
                    os.remove(path)
            removed.append(name)
    return removed


#: the workspaces this process holds: {lock path: [file descriptor, depth]}
_held: dict = {}
_held_guard = threading.Lock()


@contextlib.contextmanager
def locked(ws: Workspace):
    """Hold the workspace for the block: ``.work/lock`` locked (``flock``, released by the
    system however the process ends), temporaries of an earlier run removed on the way in,
    this block's on the way out, whatever ends it. Re-entrant within a process.

    A second process refuses at once with ``workspace_busy``, naming the holder's process."""
    import fcntl

    path = os.path.abspath(ws.work_path("lock"))
    with _held_guard:
        if path in _held:
            _held[path][1] += 1
            fd = None
        else:
            os.makedirs(os.path.dirname(path), exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "another process"
                os.close(fd)
                raise ReconError(
                    "workspace_busy",
                    f"Another recon ({holder}) is working in {ws.out}; wait for it to finish, or give another --out.",
                ) from None
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"process {os.getpid()}\n".encode(), 0)
            _held[path] = [fd, 1]
    try:
        if fd is not None:
            remove_temporaries(ws)  # what a run killed outright (SIGKILL, power) left
        yield
    finally:
        with _held_guard:
            _held[path][1] -= 1
            if _held[path][1] == 0:
                remove_temporaries(ws)
                fd = _held.pop(path)[0]
                os.ftruncate(fd, 0)
                os.close(fd)  # releases the flock; the file stays (removing it would race a newcomer)


def timings(ws: Workspace) -> dict:
    """{stage: seconds} of the stages run so far in ``ws`` (``.work/timings.json``)."""
    path = ws.work_path("timings.json")
    return json.load(open(path)) if os.path.exists(path) else {}


def record_time(ws: Workspace, stage: str, seconds: float) -> None:
    """Add ``stage``'s seconds to ``.work/timings.json``."""
    path = ws.work_path("timings.json")
    t = timings(ws)
    t[stage] = seconds
    with open(path + ".tmp", "w") as f:
        json.dump(t, f)
    os.replace(path + ".tmp", path)


def say(msg: str) -> None:
    """A progress line on stderr (the stages' own voice, with or without --verbose)."""
    print(msg, file=sys.stderr, flush=True)


@contextlib.contextmanager
def counter(desc: str, total: int | None, unit: str):
    """A progress bar on stderr (tqdm, drawn on a terminal only) for a long COLMAP call, as
    ``update(done)`` with the count so far (it may repeat or stall; it never goes back);
    removed when the block ends, where the stage's own line follows."""
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit=unit, disable=None, leave=False, file=sys.stderr)

    def update(done: int) -> None:
        if done > bar.n:
            bar.update(done - bar.n)
        else:  # the elapsed time moves on: a sign of life while COLMAP writes nothing
            bar.refresh()

    try:
        yield update
    finally:
        bar.close()


def stage(name: str):
    """Decorate a stage function ``fn(ws, ...)``: it runs holding the workspace
    (:func:`locked`), and an unexpected exception leaving it carries the stage's ``name``
    (``exc.recon_stage``), so the command line can say where it happened. A
    :class:`ReconError` passes as it is: it already says what to do."""

    def wrap(fn):
        @functools.wraps(fn)
        def run(ws, *args, **kwargs):
            try:
                with locked(ws):
                    return fn(ws, *args, **kwargs)
            except ReconError:
                raise
            except Exception as e:
                if not hasattr(e, "recon_stage"):
                    e.recon_stage = name
                raise

        return run

    return wrap
