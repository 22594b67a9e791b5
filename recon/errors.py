"""The one error type of recon."""

from __future__ import annotations


class ReconError(ValueError):
    """Bad input or degenerate geometry, with a reason a user can act on.

    Attributes
    ----------
    reason : str
        A stable machine-readable code (``"planar_motion"``, ``"coplanar_group"``, ...);
        tests and tools match on it.
    message : str
        One or two sentences saying what went wrong and what to change.
    views : tuple of int
        The views (indices into the observations' first axis) the message names as "view k",
        for a caller that knows them by another name (the photo pipeline: image files).
    """

    def __init__(self, reason: str, message: str, *, views: tuple = ()):
        super().__init__(f"{message} [{reason}]")
        self.reason = reason
        self.message = message
        self.views = tuple(int(v) for v in views)

    def __reduce__(self):  # pickled by its fields (a child process's error is raised in recon's)
        return _restore, (type(self), self.reason, self.message, dict(self.__dict__))


def _restore(cls, reason: str, message: str, state: dict) -> ReconError:
    error = cls.__new__(cls)
    ReconError.__init__(error, reason, message)
    error.__dict__.update(state)
    return error
