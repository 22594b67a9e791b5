"""Features and verified matches with pycolmap, read back into numpy."""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import sqlite3
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..errors import ReconError

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Features:
    """Keypoints and matches of a set of images, in OpenCV pixel convention.

    names (M,) image file names in view order; keypoints list of (K_m, 2) float; descriptors
    list of (K_m, 128) uint8; matches dict {(i, j): (L, 2) int keypoint indices} of verified
    inlier matches with i < j; image_size (width, height).
    """

    names: list[str]
    keypoints: list[np.ndarray]
    descriptors: list[np.ndarray]
    matches: dict
    image_size: tuple[int, int]


#: peak memory of one SIFT extraction thread per megapixel of the image it works on, with COLMAP's
#: upsampled first octave: a 1600×1200 photo peaks at about 550 MB, a 6000×4000 one (worked on
#: at 3200×2133) at 2.06 GB; without that octave at a quarter of it (0.65 GB, the same photo)
SIFT_BYTES_PER_MEGAPIXEL = 290e6
#: the longest side COLMAP's SIFT works on (pycolmap.FeatureExtractionOptions().eff_max_image_size())
SIFT_MAX_IMAGE_SIZE = 3200


def sift_first_octave(image_size: tuple[int, int]) -> int:
    """COLMAP's first SIFT octave for photos of ``image_size`` (width, height): -1 (its default:
    the image upsampled twice, for small keypoints) unless the photo is larger than the
    :data:`SIFT_MAX_IMAGE_SIZE` COLMAP shrinks it to; then 0. Upsampling a photo COLMAP has just
    shrunk recovers little of the detail the shrinking dropped and costs four times the
    memory: 2.06 GB instead of 0.65 GB per thread for a 24 MP photo, over the 2 GB a run may
    take. Photos up to 3200 px (the samples, Sceaux's 2832×2128) keep COLMAP's default."""
    return 0 if max(image_size) > SIFT_MAX_IMAGE_SIZE else -1


def sift_bytes_per_thread(image_size: tuple[int, int]) -> float:
    """Peak memory of one extraction thread on a photo of ``image_size`` (width, height)."""
    w, h = image_size
    shrink = min(1.0, SIFT_MAX_IMAGE_SIZE / max(w, h))
    per_mp = SIFT_BYTES_PER_MEGAPIXEL / (4.0 if sift_first_octave(image_size) == 0 else 1.0)
    return per_mp * (w * shrink) * (h * shrink) / 1e6


def extraction_threads(num_images: int, image_size: tuple[int, int], cores: int | None = None,
                       available_bytes: float | None = None) -> int:
    """Threads for :func:`extract` on ``num_images`` photos of ``image_size`` (width, height).

    COLMAP extracts one photo per thread, so with as many threads as cores the last round runs
    part-empty: 3 photos on 2 cores take two photos' time. Up to two threads per core share the
    cores instead (3 photos on 2 cores: 1.5 photos' time). Among ``cores`` .. 2 ``cores``
    threads (no more than the photos, nor than ``available_bytes`` of memory hold at
    :func:`sift_bytes_per_thread` each) the count with the least modelled time is taken (full
    rounds of n photos at max(n, cores) / cores each, then the rest likewise); ties go to fewer
    threads. ``cores`` and ``available_bytes`` default to this machine's."""
    if cores is None:
        from .parallel import cores as this_machines_cores

        cores = this_machines_cores()
    if available_bytes is None:
        available_bytes = _available_memory()
    per_thread = sift_bytes_per_thread(image_size)
    top = max(1, min(2 * cores, num_images, int(available_bytes // per_thread)))
    if top <= cores:
        return top

    def rounds(n):
        rest = num_images % n
        return (num_images // n) * max(n, cores) / cores + (max(rest, cores) / cores if rest else 0.0)

    cost = {n: rounds(n) for n in range(cores, top + 1)}
    return min(cost, key=lambda n: (cost[n], n))


def _available_memory() -> float:
    """Bytes of memory available (Linux /proc/meminfo; elsewhere taken as plenty)."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return float(line.split()[1]) * 1024
    except OSError:
        pass
    return float("inf")


def extract(
    image_dir: str, database: str, *, camera_model: str = "SIMPLE_RADIAL", max_features: int = 8192,
    num_threads: int = -1, verbose: bool = False, image_size: tuple[int, int] | None = None,
    progress: Callable[[int], None] | None = None,
) -> None:
    """SIFT features of every image into a COLMAP database, one camera shared by all images.
    ``num_threads``: COLMAP's extraction threads (-1, its default: one per core; recon passes
    :func:`extraction_threads`); ``image_size`` (width, height), when given, chooses
    :func:`sift_first_octave`. Runs in a child process (:func:`~recon.photos.interrupts.in_child`)
    so that Ctrl-C reaches it; ``progress(images done)`` is called about every second while it
    works (:func:`rows_written`: COLMAP writes the images' features a few at a time)."""
    from .interrupts import in_child

    first_octave = -1 if image_size is None else sift_first_octave(image_size)
    poll = _polled(progress, database, "keypoints")
    in_child(_extract, image_dir, database, camera_model=camera_model, max_features=max_features,
             num_threads=num_threads, verbose=verbose, first_octave=first_octave, poll=poll)
    ids_in_name_order(database)


#: the tables :func:`rows_written` counts: an image's features, a pair's verified geometry
_PROGRESS_TABLES = frozenset({"keypoints", "two_view_geometries"})


def _polled(progress: Callable[[int], None] | None, database: str, table: str):
    """:func:`~recon.photos.interrupts.in_child`'s ``poll``: ``progress`` told the rows of
    ``table`` written so far, or None without ``progress``."""
    return None if progress is None else lambda: progress(rows_written(database, table))


def rows_written(database: str, table: str) -> int:
    """How many rows of ``table`` (a name of COLMAP's schema) ``database`` holds, read without
    taking a lock (SQLite's ``immutable``), so that COLMAP writing it meanwhile is never kept
    waiting: 0 when the file or the table is not there yet, or while a write leaves it
    unreadable. A progress display's count, not data to rely on."""
    if table not in _PROGRESS_TABLES:
        raise ReconError("bad_argument", f"rows_written counts one of {sorted(_PROGRESS_TABLES)}, not {table!r}.")
    try:
        with contextlib.closing(sqlite3.connect(f"file:{database}?mode=ro&immutable=1", uri=True)) as con:
            return int(con.execute(f"SELECT COUNT(*) FROM {table}").fetchone()[0])
    except sqlite3.Error:
        return 0


#: COLMAP's sensor type of a camera (frames' data and pose priors name images by it)
_CAMERA_SENSOR = 0


def ids_in_name_order(database: str) -> None:
    """Number the images of a freshly extracted ``database`` 1..n in the order of their names.

    COLMAP's extraction threads hand images to the database writer as they finish, so the ids
    change from run to run, and with them which image of each pair the two-view verification
    takes first (its RANSAC, seeded, then draws other samples): recon's K on the bundled sample
    moved by 0.006 % between two runs. Matching a database is deterministic, so with the ids
    fixed a run's result is too. Keypoints, descriptors, frames and pose priors follow their
    image (:func:`renumber_images`). Refuses a database that already holds matches."""
    with contextlib.closing(sqlite3.connect(database)) as con:
        rows = con.execute("SELECT image_id, name FROM images").fetchall()
    order = sorted(rows, key=lambda r: r[1])
    new = {old: k + 1 for k, (old, _) in enumerate(order)}
    if any(old != k for old, k in new.items()):
        renumber_images(database, new)


def renumber_images(database: str, new_id: dict) -> None:
    """Give each image of ``database`` the id ``new_id[old id]`` (a permutation of the ids), in
    the images, keypoints and descriptors, the frames that hold one image each, and the pose
    priors; one transaction. Matches are keyed by pairs of ids: a database with any is refused."""
    with contextlib.closing(sqlite3.connect(database)) as con, con:
        ids = sorted(i for (i,) in con.execute("SELECT image_id FROM images"))
        if sorted(new_id) != ids or sorted(new_id.values()) != ids:
            raise ReconError("bad_argument", f"new_id must map the image ids {ids} of {database} onto themselves.")
        if any(con.execute(f"SELECT COUNT(*) FROM {t}").fetchone()[0] for t in ("matches", "two_view_geometries")):
            raise ReconError("bad_database", f"{database} holds matches already: its images cannot be renumbered.")
        frame_of = dict(con.execute("SELECT data_id, frame_id FROM frame_data WHERE sensor_type = ?",
                                    (_CAMERA_SENSOR,)).fetchall())
        sizes = dict(con.execute("SELECT frame_id, COUNT(*) FROM frame_data GROUP BY frame_id").fetchall())
        one_each = len(frame_of) == len(sizes) == len(new_id) and all(sizes[f] == 1 for f in frame_of.values())
        shift = 1 + max([*new_id, *new_id.values(), *frame_of.values()], default=0)
        moves = [("images", "image_id", ""), ("keypoints", "image_id", ""), ("descriptors", "image_id", ""),
                 ("frame_data", "data_id", f" AND sensor_type = {_CAMERA_SENSOR}"),
                 ("pose_priors", "corr_data_id", f" AND corr_sensor_type = {_CAMERA_SENSOR}")]
        frame_moves = {frame_of[old]: new for old, new in new_id.items()} if one_each else {}
        if one_each:
            moves += [("frames", "frame_id", ""), ("frame_data", "frame_id", "")]
        for table, column, where in moves:  # out of the way first, so no two rows share an id
            keys = frame_moves if column == "frame_id" else new_id
            con.executemany(f"UPDATE {table} SET {column} = ? WHERE {column} = ?{where}",
                            [(old + shift, old) for old in keys])
            con.executemany(f"UPDATE {table} SET {column} = ? WHERE {column} = ?{where}",
                            [(new, old + shift) for old, new in keys.items()])
        for table, column in (("images", "image_id"), ("frames", "frame_id")):
            con.execute(f"UPDATE sqlite_sequence SET seq = (SELECT MAX({column}) FROM {table}) WHERE name = ?",
                        (table,))


def _extract(image_dir: str, database: str, *, camera_model: str, max_features: int, num_threads: int,
             verbose: bool, first_octave: int) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose else 2
    reader = pycolmap.ImageReaderOptions(camera_model=camera_model)
    extraction = pycolmap.FeatureExtractionOptions(num_threads=num_threads)
    extraction.sift.max_num_features = max_features
    extraction.sift.first_octave = first_octave
    pycolmap.extract_features(
        database, image_dir, camera_mode=pycolmap.CameraMode.SINGLE, reader_options=reader,
        extraction_options=extraction, device=pycolmap.Device.cpu,
    )


MATCHERS = ("exhaustive", "sequential", "vocab_tree")


def check_matcher(matcher: str, vocab_tree: str | None = None) -> None:
    """Refuse an unknown matcher, or vocabulary-tree matching without a tree file."""
    if matcher not in MATCHERS:
        raise ReconError("bad_argument", f"matcher={matcher!r} is not one of {MATCHERS}.")
    if matcher == "vocab_tree" and (vocab_tree is None or not os.path.exists(vocab_tree)):
        raise ReconError(
            "missing_vocab_tree",
            f"Vocabulary-tree matching needs a COLMAP vocabulary tree file (--vocab-tree PATH); "
            f"{vocab_tree!r} does not exist, and recon does not download one.",
        )


def match(database: str, *, num_threads: int = 2, verbose: bool = False, seed: int = 0,
          multiple_models: bool = True, matcher: str = "exhaustive", overlap: int = 10,
          vocab_tree: str | None = None, progress: Callable[[int], None] | None = None) -> None:
    """Matching with verified two-view geometry in a COLMAP database.

    ``matcher``: ``exhaustive`` (every pair; small sets), ``sequential`` (each image with the
    next ``overlap`` in name order; videos and walks) or ``vocab_tree`` (the most similar images
    by a vocabulary tree, ``vocab_tree`` a COLMAP tree file; large unordered sets).
    ``multiple_models`` (recon's default) lets a pair keep several verified geometries;
    ``False`` is COLMAP's own default, used for the reference reconstruction.
    ``progress(pairs done)`` is called about every second while it works (:func:`rows_written`).
    """
    from .interrupts import in_child

    check_matcher(matcher, vocab_tree)
    poll = _polled(progress, database, "two_view_geometries")
    in_child(_match, database, num_threads=num_threads, verbose=verbose, seed=seed, multiple_models=multiple_models,
             matcher=matcher, overlap=overlap, vocab_tree=vocab_tree, poll=poll)


def _match(database: str, *, num_threads: int, verbose: bool, seed: int, multiple_models: bool, matcher: str,
           overlap: int, vocab_tree: str | None) -> None:
    import pycolmap

    pycolmap.logging.minloglevel = 0 if verbose else 2
    verification = pycolmap.TwoViewGeometryOptions()
    # Two affinely related objects look like a second camera: let a pair keep several
    # geometries, so the static scene's survives next to the object-to-object one.
    verification.multiple_models = multiple_models
    if multiple_models:
        # after the models a pair holds, what is left is mostly outliers and RANSAC would run to
        # COLMAP's 10000-trial cap for every pair looking for one more: 2000 bounds that search
        verification.ransac.max_num_trials = 2000
    verification.ransac.random_seed = seed  # reproducible verification
    options = dict(matching_options=pycolmap.FeatureMatchingOptions(num_threads=num_threads),
                   verification_options=verification, device=pycolmap.Device.cpu)
    if matcher == "exhaustive":
        pycolmap.match_exhaustive(database, **options)
    elif matcher == "sequential":
        pycolmap.match_sequential(database, pairing_options=pycolmap.SequentialPairingOptions(overlap=overlap), **options)
    else:
        pycolmap.match_vocabtree(database, pairing_options=pycolmap.VocabTreePairingOptions(vocab_tree_path=vocab_tree),
                                 **options)


def default_matches(features_db: str, database: str, *, verbose: bool = False) -> None:
    """``database``: the images, cameras and features of ``features_db`` with COLMAP's default
    verified matching (one geometry per pair), what COLMAP's own pipeline makes of the same
    photos. ``features_db`` holds recon's extraction, which is COLMAP's default extraction (one
    camera, SIFT at its default feature count and octave), so the reference shares it instead
    of extracting every photo a second time; the extraction's thread count does not change its
    features."""
    shutil.copyfile(features_db, database)
    clear_matches(database)
    match(database, verbose=verbose, multiple_models=False)


def clear_matches(database: str) -> None:
    """Remove every match and two-view geometry from ``database``, keeping its features."""
    import pycolmap

    db = pycolmap.Database.open(database)
    try:
        db.clear_matches()
        db.clear_two_view_geometries()
    finally:
        db.close()


def _images(db, database: str, names: list[str]) -> list:
    """COLMAP's images (pycolmap.Image) of ``names`` in the open database ``db`` (at path
    ``database``)."""
    images = {im.name: im for im in db.read_all_images()}
    missing = [n for n in names if n not in images]
    if missing:
        raise ReconError("missing_image", f"{missing[0]} has no features in {database}.")
    return [images[n] for n in names]


def read_features(database: str, names: list[str]) -> Features:
    """Keypoints (shifted by -0.5 to OpenCV's convention), descriptors and verified matches."""
    import pycolmap

    if not os.path.exists(database):
        raise ReconError("missing_database", f"{database} does not exist; run `recon features` first.")
    with pycolmap.Database.open(database) as db:
        images = _images(db, database, names)
        ids = [im.image_id for im in images]
        view = {image_id: v for v, image_id in enumerate(ids)}
        kps = [np.asarray(db.read_keypoints(i))[:, :2].astype(float) - 0.5 for i in ids]
        desc = [np.asarray(db.read_descriptors(i).data) for i in ids]
        cam = db.read_camera(images[0].camera_id)
        size = (int(cam.width), int(cam.height))
        pair_ids, tvgs = db.read_two_view_geometries()
        matches = {}
        for pid, tvg in zip(pair_ids, tvgs, strict=True):
            a, b = pycolmap.pair_id_to_image_pair(pid)
            if a not in view or b not in view:
                continue
            m = np.asarray(tvg.inlier_matches, int).reshape(-1, 2)
            if len(m) == 0:
                continue
            i, j = view[a], view[b]
            matches[(i, j) if i < j else (j, i)] = m if i < j else m[:, ::-1]
    return Features(list(names), kps, desc, matches, size)


def read_keypoint_frames(database: str, names: list[str]) -> list[np.ndarray]:
    """Each photo's keypoint frames (K_m, 2, 2): COLMAP's affine shape (a11, a12; a21, a22), the
    map from a unit patch to pixels (the keypoint's scale and orientation), in the order of
    :func:`read_features`' keypoints."""
    import pycolmap

    with pycolmap.Database.open(database) as db:
        frames = []
        for im in _images(db, database, names):
            kp = np.asarray(db.read_keypoints(im.image_id), float)
            if kp.shape[1] == 6:
                frames.append(kp[:, 2:6].reshape(-1, 2, 2))
            else:  # (x, y, scale, orientation)
                s, o = kp[:, 2], kp[:, 3]
                frames.append(np.stack([s * np.cos(o), -s * np.sin(o), s * np.sin(o), s * np.cos(o)], 1).reshape(-1, 2, 2))
    return frames
