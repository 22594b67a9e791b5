"""recon: calibrated cameras and metric point clouds from uncalibrated photographs.

The engine (``recon.stratified_reconstruction``) implements Zhang, Wu & Hu's stratified
reconstruction from affine point correspondences: projective → quasi-affine → affine →
metric, on plain numpy arrays.
"""

from .errors import ReconError
from .types import (
    AffineReconstruction,
    MetricReconstruction,
    ProjectiveReconstruction,
    QuasiAffineReconstruction,
    StratifiedReconstruction,
)

__version__ = "0.1.0"


def __getattr__(name: str):
    """``recon.stratified_reconstruction`` (and the engine modules) imported on first use
    (PEP 562): the engine pulls in scipy.optimize, 1.5-2 s of start-up that the photo
    pipeline's COLMAP children, ``recon --help`` and ``recon label`` do not need."""
    if name == "stratified_reconstruction":
        from .stratify import stratified_reconstruction

        return stratified_reconstruction
    raise AttributeError(f"module 'recon' has no attribute {name!r}")

__all__ = [
    "ReconError",
    "stratified_reconstruction",
    "ProjectiveReconstruction",
    "QuasiAffineReconstruction",
    "AffineReconstruction",
    "MetricReconstruction",
    "StratifiedReconstruction",
]
