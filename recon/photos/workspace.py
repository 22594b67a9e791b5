"""The workspace of a scene: where each stage reads and writes, and when a stage is current.

Every artefact is written to a temporary file or folder and moved into place
(:func:`replace_atomic`), so a stage that fails leaves nothing half-written; a stage is skipped
when its artefacts are newer than everything they were made from (:func:`current`).
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import functools
from dataclasses import dataclass

import numpy as np

from ..errors import ReconError
from .images import list_images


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

    def image_files(self) -> list[str]:
        names, _, _ = list_images(self.image_dir, read=False)
        return [os.path.join(self.image_dir, n) for n in names]


def _mtime(path: str) -> float:
    if os.path.isdir(path):
        times = [os.path.getmtime(os.path.join(r, f)) for r, _, fs in os.walk(path) for f in fs]
        return max(times + [os.path.getmtime(path)])
    return os.path.getmtime(path)


def current(outputs: list[str], inputs: list[str]) -> bool:
    """True when every output exists and is at least as new as every input."""
    if not all(os.path.exists(p) for p in outputs):
        return False
    return min(_mtime(p) for p in outputs) >= max(_mtime(p) for p in inputs)


def made_with(reconstruction: str) -> str | None:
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


def replace_atomic(tmp: str, final: str) -> None:
    """Move a finished file or folder into place, replacing an older one."""
    if os.path.isdir(final) and not os.path.islink(final):
        old = final + ".old"
        shutil.rmtree(old, ignore_errors=True)
        os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(tmp, final)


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


def stage(name: str):
    """Decorate a stage function: an unexpected exception leaving it carries the stage's
    ``name`` (``exc.recon_stage``), so the command line can say where it happened. A
    :class:`ReconError` passes as it is: it already says what to do."""

    def wrap(fn):
        @functools.wraps(fn)
        def run(*args, **kwargs):
            try:
                return fn(*args, **kwargs)
            except ReconError:
                raise
            except Exception as e:
                if not hasattr(e, "recon_stage"):
                    e.recon_stage = name
                raise

        return run

    return wrap
