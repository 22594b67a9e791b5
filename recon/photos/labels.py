"""labels.json: load, validate against the schema, and check against the images.

Every problem is found before the first is reported (:func:`labels_problems`): the schema's
errors naming their field, then points that are not numbers or lie outside their image, and
images the labels name that are not among the photos.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ..errors import ReconError

#: schema errors reported at most (the rest are counted)
MAX_SCHEMA_ERRORS = 8


@dataclass(frozen=True)
class Labels:
    """scenario; polygons {image name: {"A": (V, 2), "B": (V, 2)}}; pairs list of
    ({image: (2,)}, {image: (2,)}) manual A/B clicks; excluded the same for automatic pairs the
    user removed; lines {image: [segments (S_k, 4) per direction]} and line_sigma_px the
    precision of their end points (vanishing)."""

    scenario: str
    polygons: dict
    pairs: list = field(default_factory=list)
    excluded: list = field(default_factory=list)
    lines: dict = field(default_factory=dict)  # {image: [(S_k, 4) segments, k = 1..3]} (vanishing)
    line_sigma_px: float = 0.5


def schema() -> dict:
    """The JSON Schema of labels.json (``recon/photos/labels.schema.json``)."""
    return json.loads(resources.files(__package__).joinpath("labels.schema.json").read_text())


def parse_labels(data: dict, image_sizes: dict | None = None) -> Labels:
    """Validate a labels document and return :class:`Labels`.

    ``image_sizes`` {name: (width, height)}, when given, is used to check that every image
    named exists and every point lies inside its image. Raises the one problem, or one
    ``bad_labels`` ReconError listing them all.
    """
    problems = labels_problems(data, image_sizes)
    if len(problems) == 1:
        raise problems[0]
    if problems:
        raise ReconError("bad_labels", "labels.json has " + f"{len(problems)} problems: "
                         + "; ".join(f"({k}) {p.message.removeprefix('labels.json')}" for k, p in enumerate(problems, 1)))
    polygons, lines = {}, {}
    for entry in data["images"]:
        polys = {k: np.asarray(v, float) for k, v in entry.get("polygons", {}).items()}
        if polys:
            polygons[entry["name"]] = polys
        if "lines" in entry:
            lines[entry["name"]] = [np.asarray(d, float).reshape(-1, 4) for d in entry["lines"]]

    def clicks(key):
        return [({n: np.asarray(p, float) for n, p in pr["A"].items()},
                 {n: np.asarray(p, float) for n, p in pr["B"].items()}) for pr in data.get(key, [])]

    return Labels(data["scenario"], polygons, clicks("pairs"), clicks("excluded_pairs"), lines,
                  float(data.get("line_sigma_px", 0.5)))


def labels_problems(data, image_sizes: dict | None = None) -> list[ReconError]:
    """Every problem of a labels document (``bad_labels`` ReconErrors, each naming the field and
    saying what to fix); [] for a good one. ``image_sizes`` as for :func:`parse_labels`."""
    import jsonschema

    validator = jsonschema.Draft202012Validator(schema())
    errors = sorted(validator.iter_errors(data), key=lambda e: [str(p) for p in e.absolute_path])
    if errors:
        out = [ReconError("bad_labels", f"labels.json at {'/'.join(str(p) for p in e.absolute_path) or '(top level)'}: "
                                        f"{e.message}") for e in _deepest(errors)[:MAX_SCHEMA_ERRORS]]
        if len(errors) > MAX_SCHEMA_ERRORS:
            out.append(ReconError("bad_labels", f"labels.json: {len(errors) - MAX_SCHEMA_ERRORS} more schema errors."))
        return out
    out = []
    for k, entry in enumerate(data["images"]):
        out += _image_problems(k, entry, image_sizes)
    for key in ("pairs", "excluded_pairs"):
        for k, pair in enumerate(data.get(key, [])):
            for group in ("A", "B"):
                for name, xy in pair[group].items():
                    where = f"{key}/{k}/{group}/{name}"
                    out += _point_problems(where, f"the {group} click of {key} {k} in {name}", [xy], name, image_sizes)
    return out


def _deepest(errors: list) -> list:
    """Of each top-level failing item's errors, the most telling one (jsonschema's best match:
    an anyOf's failure says which branch came nearest)."""
    import jsonschema

    by_place: dict = {}
    for e in errors:
        by_place.setdefault(tuple(str(p) for p in e.absolute_path)[:3], []).append(e)
    return [jsonschema.exceptions.best_match(group) for group in by_place.values()]


def _image_problems(k: int, entry: dict, image_sizes: dict | None) -> list[ReconError]:
    """The problems of ``images/k``: a name not among the photos, polygons without area, points
    that are not numbers or leave the image."""
    name = entry["name"]
    if image_sizes is not None and name not in image_sizes:
        return [ReconError("bad_labels", f"labels.json names image {name!r} (images/{k}), which is not in images/: "
                                         "rename the entry or add the photo.")]
    out = []
    for g, poly in entry.get("polygons", {}).items():
        bad = _point_problems(f"images/{k}/polygons/{g}", f"polygon {g} in {name}", poly, name, image_sizes)
        out += bad
        P = np.asarray(poly, float)
        if not bad and 0.5 * abs(np.dot(P[:, 0], np.roll(P[:, 1], 1)) - np.dot(P[:, 1], np.roll(P[:, 0], 1))) < 1.0:
            out.append(ReconError("bad_labels", f"labels.json: polygon {g} in {name} has no area (images/{k}/polygons/"
                                                f"{g}): draw it around the object."))
    for d, segments in enumerate(entry.get("lines", [])):
        points = [p for s in segments for p in (s[:2], s[2:])]
        out += _point_problems(f"images/{k}/lines/{d}", f"a line of direction {d + 1} in {name}", points, name,
                               image_sizes)
    return out


def _point_problems(where: str, what: str, points, name: str, image_sizes: dict | None) -> list[ReconError]:
    """A problem when a point of ``points`` ((V, 2) pixels) is not a number, or lies outside
    image ``name`` of ``image_sizes``; a click on an image not among the photos too."""
    xy = np.asarray(points, float).reshape(-1, 2)
    if not np.isfinite(xy).all():
        return [ReconError("bad_labels", f"labels.json: {what} has a coordinate that is not a number (NaN or infinite; "
                                         f"{where}): draw it again.")]
    if image_sizes is None:
        return []
    if name not in image_sizes:
        return [ReconError("bad_labels", f"labels.json: {what} is on image {name!r} ({where}), which is not in images/: "
                                         "click it on one of the photos.")]
    w, h = image_sizes[name]
    if (xy < 0).any() or (xy[:, 0] > w).any() or (xy[:, 1] > h).any():
        return [ReconError("bad_labels", f"labels.json: {what} has a point outside the {w}×{h} image ({where}): move "
                                         "it inside.")]
    return []


def read_labels_document(path: str):
    """The JSON document of the labels file at ``path``; refuses a missing file, a folder, a
    file that is not UTF-8 text or not JSON, each saying what to do."""
    if os.path.isdir(path):
        raise ReconError("bad_labels", f"{path} is a folder, not a labels file: give the labels.json inside it "
                                       "(--labels FOLDER/labels.json).")
    try:
        with open(path, "rb") as f:
            raw = f.read()
    except FileNotFoundError:
        raise ReconError("missing_labels", f"{path} does not exist; label the two objects first (recon label).") from None
    except OSError as e:
        raise ReconError("bad_labels", f"{path} cannot be read ({e.strerror}).") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise ReconError("bad_labels", f"{path} is not UTF-8 text (byte {e.start}): save it as UTF-8 (recon label "
                                       "writes it so).") from None
    try:
        return json.loads(text)
    except json.JSONDecodeError as e:
        raise ReconError("bad_labels", f"{path} is not valid JSON: {e}") from None


def load_labels(path: str, image_sizes: dict | None = None) -> Labels:
    """Read and validate ``labels.json``; errors name the file and the field."""
    return parse_labels(read_labels_document(path), image_sizes)


def restricted(labels: Labels, names) -> Labels:
    """``labels`` on the photos ``names`` only (the others left out as duplicates): their
    polygons and lines dropped, their clicks removed from each pair."""
    from dataclasses import replace

    keep = set(names)

    def clicks(pairs):
        return [({n: p for n, p in a.items() if n in keep}, {n: p for n, p in b.items() if n in keep}) for a, b in pairs]

    return replace(labels, polygons={n: p for n, p in labels.polygons.items() if n in keep},
                   lines={n: s for n, s in labels.lines.items() if n in keep},
                   pairs=clicks(labels.pairs), excluded=clicks(labels.excluded))
