"""labels.json: load, validate against the schema, and check against the images."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from importlib import resources

import numpy as np

from ..errors import ReconError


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
    named exists and every vertex lies inside its image.
    """
    import jsonschema

    validator = jsonschema.Draft202012Validator(schema())
    errors = sorted(validator.iter_errors(data), key=lambda e: list(e.path))
    if errors:
        e = jsonschema.exceptions.best_match(errors)
        where = "/".join(str(p) for p in e.absolute_path) or "(top level)"
        raise ReconError("bad_labels", f"labels.json at {where}: {e.message}")
    polygons, lines = {}, {}
    for entry in data["images"]:
        name = entry["name"]
        polys = {k: np.asarray(v, float) for k, v in entry.get("polygons", {}).items()}
        if "lines" in entry:
            lines[name] = [np.asarray(d, float).reshape(-1, 4) for d in entry["lines"]]
            if image_sizes is not None and name in image_sizes:
                w, h = image_sizes[name]
                for k, seg in enumerate(lines[name]):
                    xy = seg.reshape(-1, 2)
                    if (xy < 0).any() or (xy[:, 0] > w).any() or (xy[:, 1] > h).any():
                        raise ReconError("bad_labels", f"labels.json: a line of direction {k + 1} in {name} "
                                         f"leaves the {w}×{h} image.")
        if image_sizes is not None:
            if name not in image_sizes:
                raise ReconError("bad_labels", f"labels.json names image {name!r}, which is not in images/.")
            w, h = image_sizes[name]
            for k, P in polys.items():
                if (P < 0).any() or (P[:, 0] > w).any() or (P[:, 1] > h).any():
                    raise ReconError(
                        "bad_labels", f"labels.json: polygon {k} in {name} has a vertex outside the {w}×{h} image."
                    )
        for k, P in polys.items():
            area = 0.5 * abs(np.dot(P[:, 0], np.roll(P[:, 1], 1)) - np.dot(P[:, 1], np.roll(P[:, 0], 1)))
            if area < 1.0:
                raise ReconError("bad_labels", f"labels.json: polygon {k} in {name} has no area.")
        if polys:
            polygons[name] = polys
    def clicks(key):
        out = [({n: np.asarray(p, float) for n, p in pr["A"].items()},
                {n: np.asarray(p, float) for n, p in pr["B"].items()}) for pr in data.get(key, [])]
        if image_sizes is not None:
            for a, b in out:
                for name in (*a, *b):
                    if name not in image_sizes:
                        raise ReconError("bad_labels", f"labels.json: {key} names image {name!r}, which is not in images/.")
        return out

    return Labels(data["scenario"], polygons, clicks("pairs"), clicks("excluded_pairs"), lines,
                  float(data.get("line_sigma_px", 0.5)))


def load_labels(path: str, image_sizes: dict | None = None) -> Labels:
    """Read and validate ``labels.json``; errors name the file and the field."""
    try:
        with open(path) as f:
            data = json.load(f)
    except FileNotFoundError:
        raise ReconError("missing_labels", f"{path} does not exist; label the two objects first (recon label).") from None
    except json.JSONDecodeError as e:
        raise ReconError("bad_labels", f"{path} is not valid JSON: {e}") from None
    return parse_labels(data, image_sizes)
