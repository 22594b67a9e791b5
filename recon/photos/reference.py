"""COLMAP's own self-calibrated reconstruction of the same photos, as the reference."""

from __future__ import annotations

import logging
import os

from ..errors import ReconError

log = logging.getLogger(__name__)

#: COLMAP's second reference, the principal point refined too: OUT/colmap/<this>/
PP_REFINED = "pp_refined"


def colmap_reconstruction(
    database: str, image_dir: str, out_dir: str, *, refine_principal_point: bool = False,
    num_threads: int = 2, verbose: bool = False,
):
    """Incremental mapping with COLMAP's default self-calibration; the largest model.

    Focal length and distortion are refined; the principal point stays at the image centre
    unless ``refine_principal_point`` (COLMAP's FAQ: ill-posed with few views). The mapping
    runs in a child process (:func:`~recon.photos.interrupts.in_child`, so that Ctrl-C reaches
    it), which writes the largest model to ``out_dir/best``.

    Returns
    -------
    pycolmap.Reconstruction
    """
    import pycolmap

    from .interrupts import in_child

    best = in_child(_map, database, image_dir, out_dir, refine_principal_point=refine_principal_point,
                    num_threads=num_threads, verbose=verbose)
    return pycolmap.Reconstruction(best)


def _map(database: str, image_dir: str, out_dir: str, *, refine_principal_point: bool, num_threads: int,
         verbose: bool) -> str:
    """:func:`colmap_reconstruction`'s work: the largest model written to ``out_dir/best``."""
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose else 2
    opts = pycolmap.IncrementalPipelineOptions(num_threads=num_threads)
    opts.ba_refine_focal_length = True
    opts.ba_refine_extra_params = True
    opts.ba_refine_principal_point = refine_principal_point
    opts.triangulation.ignore_two_view_tracks = False
    os.makedirs(out_dir, exist_ok=True)
    models = pycolmap.incremental_mapping(database, image_dir, out_dir, options=opts)
    if not models:
        raise ReconError("colmap_failed", "COLMAP registered no images; the photos overlap too little.")
    best = max(models.values(), key=lambda r: r.num_reg_images())
    if best.num_reg_images() < 2:
        raise ReconError("colmap_failed", "COLMAP registered fewer than two images.")
    path = os.path.join(out_dir, "best")
    os.makedirs(path, exist_ok=True)
    best.write(path)
    return path
