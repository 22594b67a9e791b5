"""What the page says about a labels document: why it cannot be saved, and why `recon run` would
refuse it.

Two questions, one source of truth each:

- *Can it be saved?* The schema (``recon/photos/labels.schema.json``) through
  :func:`recon.photos.labels.parse_labels`, as ``recon run`` reads the file. For the rules the
  page can break while the user is still drawing (a polygon of one or two vertices, a pair
  clicked in one image, nothing labelled) the schema's own error is put in the page's words.
- *Will ``recon run`` refuse it?* The pipeline's up-front check of the labels against the
  photos (:func:`recon.photos.scenarios.check_scenario`: layout, vanishing lines or regions,
  scenario), which ``recon run`` applies before anything is written (``check_inputs``), then
  :func:`objects_missing`: the polygons the pair search of the ``reconstruct`` stage cannot do
  without (it refuses with ``no_features_in_polygon`` or ``too_few_correspondences``, after
  COLMAP has run).
"""

from __future__ import annotations

from ..errors import ReconError

#: fewer pairs than this and the reconstruction refuses (``too_few_correspondences``)
MIN_PAIRS = 5


def _images(n: int) -> str:
    return "no image" if n == 0 else "1 image" if n == 1 else f"{n} images"


def _page_sentence(data: dict) -> str | None:
    """The first schema rule ``data`` breaks that the page's own editing can break, as a
    sentence naming what to do; None when the broken rule is another."""
    import jsonschema

    from ..photos.labels import schema

    errors = sorted(jsonschema.Draft202012Validator(schema()).iter_errors(data),
                    key=lambda e: [str(p) for p in e.absolute_path])
    for e in errors:
        path = list(e.absolute_path)
        if path == ["images"] and e.validator == "minItems":
            if data.get("scenario") == "vanishing":
                return ("Nothing is labelled yet: draw two or more edges per direction with Line 1, 2 and 3, or "
                        "outline the building as A in every image.")
            return "Nothing is labelled yet: outline object A and object B in the images that show them."
        if len(path) == 4 and path[0] == "images" and path[2] == "polygons" and e.validator == "minItems":
            n = len(e.instance)
            name = data["images"][path[1]].get("name", "?")
            return (f"Polygon {path[3]} in {name} has {n} {'vertex' if n == 1 else 'vertices'}; give it three or "
                    "more, or delete it.")
        if len(path) == 3 and path[0] == "pairs" and e.validator == "minProperties":
            pair = data["pairs"][path[1]]
            na, nb = len(pair.get("A", {})), len(pair.get("B", {}))
            return (f"Pair {path[1] + 1} has its A point in {_images(na)} and its B point in {_images(nb)}; "
                    "click each in two or more images, or delete the pair.")
    return None


def parse_document(data: dict, sizes: dict):
    """The :class:`recon.photos.labels.Labels` of a labels document from the page, checked as
    ``recon run`` reads labels.json against images of ``sizes`` {name: (width, height)}.
    Raises ReconError("bad_labels", sentence) when it cannot be saved."""
    from ..photos.labels import parse_labels

    try:
        return parse_labels(data, sizes)
    except ReconError as e:
        # a schema error (or several: parse_labels lists them all) is the page's to word
        sentence = _page_sentence(data) if e.message.startswith("labels.json") else None
        raise ReconError(e.reason, sentence or e.message) from None


def objects_missing(labels, names: list) -> str | None:
    """Why the pair search of ``recon run`` finds no A/B pairs whatever the photos show, or None.

    similar, affine, moving: the automatic pairs are matches between polygon A and polygon B
    (``correspondences_from_polygons`` refuses when either is drawn in no image, manual pairs
    or not). mirror: between the two polygons of one image, so without an image holding both
    only manual pairs remain, and fewer than :data:`MIN_PAIRS` are refused. vanishing: the
    pipeline's own check covers it. moving: ``recon run`` proposes the moved object's outline in
    every photo left without one (:func:`recon.photos.moving.with_proposed_outlines`), so only
    the photos can show whether it finds one.
    """
    if labels.scenario in ("vanishing", "moving"):
        return None
    seen = {g: [n for n in names if g in labels.polygons.get(n, {})] for g in ("A", "B")}
    if labels.scenario == "mirror":
        both = [n for n in seen["A"] if n in seen["B"]]
        if not both and len(labels.pairs) < MIN_PAIRS:
            n = len(labels.pairs)
            return (f"no image holds both polygon A and polygon B, and {n} manual pair{' is' if n == 1 else 's are'} "
                    f"too few; outline the object (A) and its mirror image (B) in the same image, or click "
                    f"{MIN_PAIRS} or more pairs.")
    for g in ("A", "B"):
        if not seen[g]:
            return (f"object {g} is outlined in no image; outline it in one or more images, as the pair search "
                    "pairs points of A with points of B.")
    return None


def run_refusal(labels, names: list) -> str | None:
    """The sentence saying that and why ``recon run`` will refuse ``labels`` (valid ones, from
    :func:`parse_document`) on the photos ``names``; None when nothing known stops it (the photos
    may still show too little)."""
    from ..photos.scenarios import check_scenario

    try:
        check_scenario(labels, list(names))
        reason = objects_missing(labels, names)
    except ReconError as e:
        reason = e.message
    if reason is None:
        return None
    if reason[:1].isupper() and reason[1:2].islower():  # "Direction 2 has ..." continues the sentence
        reason = reason[0].lower() + reason[1:]
    return f"recon run will refuse these labels: {reason}"
