"""recon: calibrated cameras and metric point clouds from uncalibrated photographs.

The engine (``recon.stratified_reconstruction``) implements Zhang, Wu & Hu's stratified
reconstruction from affine point correspondences: projective → quasi-affine → affine →
metric, on plain numpy arrays.
"""

from .errors import ReconError
from .stratify import stratified_reconstruction
from .types import (
    AffineReconstruction,
    MetricReconstruction,
    ProjectiveReconstruction,
    QuasiAffineReconstruction,
    StratifiedReconstruction,
)

__version__ = "0.1.0"

__all__ = [
    "ReconError",
    "stratified_reconstruction",
    "ProjectiveReconstruction",
    "QuasiAffineReconstruction",
    "AffineReconstruction",
    "MetricReconstruction",
    "StratifiedReconstruction",
]
