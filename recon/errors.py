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
    """

    def __init__(self, reason: str, message: str):
        super().__init__(f"{message} [{reason}]")
        self.reason = reason
        self.message = message
