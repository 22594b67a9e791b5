"""The page's background work: the pair or line search and ``recon run``, one at a time, each a
child process whose output lines are the job's progress.

A job is a command line (``python -m recon.cli run ...``, or :mod:`.worker`), started in a
session of its own: Ctrl-C in the terminal reaches ``recon label`` only, which then kills the
child (:meth:`Jobs.stop`). The stages write their artefacts atomically, so a killed job leaves
the workspace's earlier complete results as they were.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import uuid

#: lines of a job's output kept for the page (a run prints a few dozen)
MAX_LOG_LINES = 400


class Busy(Exception):
    """Another job is running (the workspace serves one at a time)."""


def _environment() -> dict:
    """The child's environment: this recon importable first, output unbuffered (line by line)."""
    import recon

    root = os.path.dirname(os.path.dirname(os.path.abspath(recon.__file__)))
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": root + (os.pathsep + path if path else ""), "PYTHONUNBUFFERED": "1"}


def _error_line(log: list[str]) -> str:
    """What failed, from a job's output: the CLI's ``recon: error:`` line, else the last line."""
    for line in reversed(log):
        if line.startswith("recon: error: "):
            return line[len("recon: error: "):]
    return log[-1] if log else "the job stopped without a message"


class Jobs:
    """Jobs by id: {"kind", "state" (running, done, error, cancelled), "message" (the last
    line), "log" (the lines so far), "result" (a search's JSON), "pid"}."""

    def __init__(self):
        self.lock = threading.Lock()
        self.jobs: dict[str, dict] = {}
        self.running: str | None = None
        self.process: subprocess.Popen | None = None

    def start(self, kind: str, argv: list[str], result: str | None = None, cleanup=None) -> str:
        """Start ``argv`` as job ``kind``; ``result``, a JSON file it writes, becomes the job's
        result; ``cleanup()`` runs when it has ended. Raises :class:`Busy`."""
        with self.lock:
            if self.running is not None:
                raise Busy(self.jobs[self.running]["kind"])
            job = uuid.uuid4().hex[:12]
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                    text=True, bufsize=1, env=_environment(), start_new_session=True)
            self.jobs[job] = {"kind": kind, "state": "running", "message": "starting ...", "log": [], "pid": proc.pid}
            self.running, self.process = job, proc
        threading.Thread(target=self._follow, args=(job, proc, result, cleanup), daemon=True,
                         name=f"recon label {kind}").start()
        return job

    def _follow(self, job: str, proc: subprocess.Popen, result: str | None, cleanup) -> None:
        try:
            for line in proc.stdout:
                line = line.rstrip()
                if line:
                    with self.lock:
                        j = self.jobs[job]
                        j["log"] = (j["log"] + [line])[-MAX_LOG_LINES:]
                        j["message"] = line
            code, found, missing = proc.wait(), None, None
            if code == 0 and result is not None:
                try:
                    with open(result) as f:
                        found = json.load(f)
                except (OSError, ValueError) as e:
                    missing = f"recon: error: the job ended without its result ({e})"
            with self.lock:
                j = self.jobs[job]
                if missing:
                    j["log"].append(missing)
                if j["state"] == "cancelled":
                    pass
                elif code == 0 and not missing:
                    if found is not None:
                        j["result"] = found
                    j["state"] = "done"
                else:
                    j["state"], j["message"] = "error", _error_line(j["log"])
        finally:
            if cleanup is not None:
                cleanup()
            with self.lock:
                if self.running == job:
                    self.running, self.process = None, None

    def get(self, job: str) -> dict | None:
        with self.lock:
            j = self.jobs.get(job)
            return None if j is None else {**j, "log": list(j["log"])}

    def stop(self) -> str | None:
        """Kill the running job's process (SIGKILL: COLMAP's signal handler would print a stack
        trace for SIGTERM) and wait for it; returns its kind, or None when none was running."""
        with self.lock:
            job, proc = self.running, self.process
            if job is None:
                return None
            self.jobs[job]["state"] = "cancelled"
            self.jobs[job]["message"] = "cancelled"
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:  # it had just ended
            pass
        proc.wait()
        return self.jobs[job]["kind"]


def python_command(*args: str) -> list[str]:
    """``python -m ...`` with this interpreter."""
    return [sys.executable, "-m", *args]
