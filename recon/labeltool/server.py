"""`recon label`: a local web page to outline objects A and B, click manual pairs and save labels.json.

The server is a Flask application bound to 127.0.0.1. It serves the page's own assets (in
``recon/labeltool/static/``), the scene's images (only the names found in ``images/``) and a
small JSON API:

=========================== ===========================================================
GET  /api/scene             images (name, size, url), the current labels, the scenarios
POST /api/labels            validate a labels document and write labels.json atomically
POST /api/pairs             start the automatic A/B pair search on a labels document
GET  /api/pairs/<job>       the search's state, message and pairs found
POST /api/outlines          moving: start recon's proposal of the moved object's outline
GET  /api/outlines/<job>    its state, message and outlines {photo: {"A" | "B": polygon}}
=========================== ===========================================================

Every error is JSON ``{"error": message}``: 400 for a body that is not JSON or not a valid
labels document, 404 for anything outside the page and the scene's images, 413 for a body over
``max_body`` bytes, 403 for a Host other than 127.0.0.1/localhost (DNS rebinding).
"""

from __future__ import annotations

import json
import os
import sys
import threading
import uuid
from dataclasses import dataclass

from ..errors import ReconError

STATIC = os.path.join(os.path.dirname(__file__), "static")
#: request bodies larger than this (bytes) are refused with 413; a labels document is a few kB
MAX_BODY = 2 * 1024 * 1024
LOCAL_HOSTS = ("127.0.0.1", "localhost")


@dataclass(frozen=True)
class Scene:
    """What the tool labels: images (names sorted, common size), the labels file, the workspace
    the automatic search uses (the same as ``recon run``'s, so its features are reused)."""

    image_dir: str
    labels_path: str
    out: str
    names: tuple
    size: tuple


def open_scene(scene_dir: str | None, images: str | None = None, labels: str | None = None,
               out: str | None = None) -> Scene:
    """Check the scene's images and say where its labels go; raises ReconError on bad input."""
    from ..photos.photoset import list_images

    if scene_dir is None and images is None:
        raise ReconError("missing_images", "Give a scene folder (holding images/) or --images DIR.")
    image_dir = images or os.path.join(scene_dir, "images")
    labels_path = labels or os.path.join(scene_dir or os.path.dirname(os.path.abspath(image_dir)), "labels.json")
    names, _, size = list_images(image_dir, read=False)
    out = out or os.path.join(scene_dir or os.path.dirname(os.path.abspath(image_dir)), "out")
    return Scene(os.path.abspath(image_dir), os.path.abspath(labels_path), os.path.abspath(out), tuple(names), size)


def _scenarios() -> list[str]:
    from ..photos.labels import schema

    return list(schema()["properties"]["scenario"]["enum"])


def _write_atomic(path: str, data: dict) -> None:
    tmp = f"{path}.{uuid.uuid4().hex}.tmp"
    with open(tmp, "w") as f:
        json.dump(data, f, indent=1)
        f.write("\n")
    os.replace(tmp, path)


class _Jobs:
    """The automatic pair searches: one at a time, in a background thread."""

    def __init__(self):
        self.lock = threading.Lock()
        self.jobs: dict[str, dict] = {}
        self.running: str | None = None

    def start(self, scene: Scene, labels, work=None) -> str:
        """Start ``work(scene, labels, progress) -> dict`` of results (default: the pair search)."""
        with self.lock:
            if self.running is not None:
                return self.running
            job = uuid.uuid4().hex[:12]
            self.jobs[job] = {"state": "running", "message": "starting"}
            self.running = job
        threading.Thread(target=self._run, args=(job, scene, labels, work or _search_work), daemon=True).start()
        return job

    def _set(self, job: str, **kw) -> None:
        with self.lock:
            self.jobs[job].update(kw)

    def _run(self, job: str, scene: Scene, labels, work) -> None:
        try:
            self._set(job, **work(scene, labels, lambda m: self._set(job, message=m)))
            self._set(job, state="done", message="done")
        except ReconError as e:
            self._set(job, state="error", message=e.message)
        except Exception as e:  # noqa: BLE001 - reported to the page, which cannot see the log
            self._set(job, state="error", message=f"{type(e).__name__}: {e}")
        finally:
            with self.lock:
                self.running = None

    def get(self, job: str) -> dict | None:
        with self.lock:
            j = self.jobs.get(job)
            return dict(j) if j is not None else None


def _search_work(scene: Scene, labels, progress) -> dict:
    if labels.scenario == "vanishing":
        return {"pairs": [], "lines": find_lines(scene, labels, progress=progress)}
    return {"pairs": find_pairs(scene, labels, progress=progress)}


def _outline_work(scene: Scene, labels, progress) -> dict:
    return {"outlines": find_outlines(scene, labels, progress=progress)}


def _matched_workspace(scene: Scene, progress):
    """The scene's workspace (``recon run``'s defaults) with its ``features`` and ``match``
    stages run or reused, saying so through ``progress``."""
    from ..photos.pipeline import stage_features, stage_match
    from ..photos.workspace import Workspace

    ws = Workspace(image_dir=scene.image_dir, labels_path=scene.labels_path, out=scene.out)
    progress("COLMAP SIFT features")
    stage_features(ws)
    progress("verified matching")
    stage_match(ws)
    return ws


def find_outlines(scene: Scene, labels, progress=lambda message: None) -> dict:
    """moving: recon's proposed outline of the moved object in each photo ``labels`` leave
    without one (:func:`recon.photos.moving.propose_outlines`, what ``recon run`` would use).

    Runs (or reuses) the ``features`` and ``match`` stages in the scene's workspace.

    Returns
    -------
    {photo: {"A" (before photos) | "B" (after photos): [[x, y], ...]}}; a photo where no plane
    left the static scene's family is missing.
    """
    from ..photos.colmap_db import read_features
    from ..photos.moving import missing_outlines, propose_outlines

    ws = _matched_workspace(scene, progress)
    progress("planes that left the static scene")
    photos = list(scene.names)
    proposal = propose_outlines(read_features(ws.work_path("database.db"), photos))
    return {n: {g: P.round(1).tolist() for g, P in proposal.polygons[n].items()}
            for n in missing_outlines(labels, photos) if n in proposal.polygons}


def find_lines(scene: Scene, labels, progress=lambda message: None) -> dict:
    """The lines ``recon reconstruct`` would find for the vanishing scenario (drawn lines
    ignored; polygon A in every image is the region), as the page draws them.

    Runs (or reuses) the ``features`` and ``match`` stages in the scene's workspace (the tracks
    give the epipolar geometry that joins one direction across the images).

    Returns
    -------
    {image: [[[x1, y1, x2, y2], ...] per direction, three directions]}
    """
    import dataclasses

    from ..photos.colmap_db import read_features
    from ..photos.scenarios import detect_lines
    from ..photos.tracks import build_tracks

    ws = _matched_workspace(scene, progress)
    progress("line segments and vanishing points")
    photos = list(scene.names)
    tracks = build_tracks(read_features(ws.work_path("database.db"), photos))
    _, found = detect_lines(ws, dataclasses.replace(labels, lines={}), photos, tracks.observations)
    return found["lines"]


def find_pairs(scene: Scene, labels, progress=lambda message: None) -> list[dict]:
    """The pipeline's automatic A/B pairs for ``labels``, as the page draws them.

    Runs (or reuses) the ``features`` and ``match`` stages in the scene's workspace, then the
    same search ``recon reconstruct`` does, with the user's exclusions applied.

    Returns
    -------
    list of {"tracks": [i, j], "A": {image: [x, y]}, "B": {image: [x, y]}}: where track i (on A)
    and track j (on B) are seen.
    """
    from ..photos.scenarios import scenario_inputs

    ws = _matched_workspace(scene, progress)
    progress("A/B pairs")
    if labels.scenario == "vanishing":
        return []  # no A/B pairs: vanishing points and four tracks (see find_lines)
    sc = scenario_inputs(ws, labels, list(scene.names))
    # the photo each view's A and B points are seen in (moving: before and after photos)
    photo = {"A": {m: n for n, m in reversed(list(sc.view_of.items()))}, "B": {m: n for n, m in sc.view_of.items()}}
    obs = sc.observations
    out = []
    for i, j in sc.pairs:
        seen = {}
        for g, t in (("A", i), ("B", j)):
            seen[g] = {photo[g][m]: [round(float(obs[m, t, 0]), 2), round(float(obs[m, t, 1]), 2)]
                       for m in range(obs.shape[0]) if obs[m, t, 0] == obs[m, t, 0]}
        out.append({"tracks": [int(i), int(j)], **seen})
    return out


def create_app(scene: Scene, *, max_body: int = MAX_BODY):
    """The Flask application of ``recon label`` for one scene."""
    from flask import Flask

    app = Flask(__name__, static_folder=None)
    app.config["MAX_CONTENT_LENGTH"] = max_body
    app.url_map.merge_slashes = False  # "//etc/passwd" is a 404, not a redirect
    app.json.sort_keys = False
    sizes = {n: scene.size for n in scene.names}
    _guard(app, max_body)
    _page_routes(app, scene, sizes)
    _api_routes(app, scene, sizes, max_body)
    return app


def _guard(app, max_body: int) -> None:
    """Errors as JSON, and only requests addressed to 127.0.0.1 or localhost (DNS rebinding)."""
    from flask import abort, jsonify, request
    from werkzeug.exceptions import HTTPException

    @app.errorhandler(HTTPException)
    def _error(e):
        messages = {413: f"request body over {max_body} bytes", 404: "not found: only the page and the scene's images are served"}
        return jsonify(error=messages.get(e.code, e.description)), e.code

    @app.before_request
    def _local_only():
        if request.host.rsplit(":", 1)[0].strip("[]") not in LOCAL_HOSTS:
            abort(403, "recon label answers only to 127.0.0.1 and localhost")


def _page_routes(app, scene: Scene, sizes: dict) -> None:
    """The page, its assets and the scene's photos (only the names list_images found; a turned,
    HEIC or TIFF photo as the PNG of its upright pixels that the pipeline's features see)."""
    from flask import Response, abort, send_from_directory

    from ..photos.photoset import served_image

    @app.get("/")
    def index():
        return send_from_directory(STATIC, "index.html")

    @app.get("/assets/<path:name>")
    def assets(name):
        return send_from_directory(STATIC, name)  # safe_join: no path outside STATIC

    @app.get("/images/<path:name>")
    def image(name):
        if name not in sizes:  # only the photos list_images found (before/NAME for moving), by exact name
            abort(404)
        upright = served_image(scene.image_dir, name)
        if upright is None:  # an upright JPEG or PNG: the file itself
            return send_from_directory(scene.image_dir, name)
        return Response(upright, mimetype="image/png")


def _api_routes(app, scene: Scene, sizes: dict, max_body: int) -> None:
    """The JSON API of the module docstring."""
    from flask import abort, jsonify, request

    from ..photos.labels import parse_labels

    jobs = _Jobs()

    def body_labels():
        if request.content_length is not None and request.content_length > max_body:
            abort(413)
        if not request.is_json:
            abort(400, "send the labels as JSON (Content-Type: application/json)")
        data = request.get_json(silent=True)
        if data is None:
            abort(400, "the request body is not valid JSON")
        if not isinstance(data, dict):
            abort(400, "a labels document is a JSON object")
        try:
            return data, parse_labels(data, sizes)
        except ReconError as e:
            abort(400, e.message)

    @app.get("/api/scene")
    def scene_info():
        labels, problem = _saved_labels(scene, sizes)
        return jsonify(
            labels_path=scene.labels_path,
            images=[{"name": n, "width": scene.size[0], "height": scene.size[1], "url": f"/images/{n}"}
                    for n in scene.names],
            labels=labels, labels_problem=problem, scenarios=_scenarios(),
        )

    @app.post("/api/labels")
    def save():
        data, _ = body_labels()
        data = {"$schema": "https://recon.invalid/labels.schema.json", **{k: v for k, v in data.items() if k != "$schema"}}
        _write_atomic(scene.labels_path, data)
        return jsonify(saved=scene.labels_path)

    @app.post("/api/pairs")
    def pairs_start():
        _, labels = body_labels()
        return jsonify(job=jobs.start(scene, labels)), 202

    @app.get("/api/pairs/<job>")
    @app.get("/api/outlines/<job>")
    def pairs_state(job):
        j = jobs.get(job)
        if j is None:
            abort(404)
        return jsonify(j)

    @app.post("/api/outlines")
    def outlines_start():
        _, labels = body_labels()
        if labels.scenario != "moving":
            abort(400, f"outline proposals are for the moving scenario, not {labels.scenario!r}")
        return jsonify(job=jobs.start(scene, labels, _outline_work)), 202

    return app


def _saved_labels(scene: Scene, sizes: dict) -> tuple[dict | None, str | None]:
    """The scene's labels.json as a document, and why it cannot be used (None, the problem)
    when it is not valid JSON or not valid labels; (None, None) when there is none yet."""
    from ..photos.labels import parse_labels

    if not os.path.exists(scene.labels_path):
        return None, None
    try:
        with open(scene.labels_path) as f:
            labels = json.load(f)
        parse_labels(labels, sizes)
        return labels, None
    except (json.JSONDecodeError, ReconError) as e:
        return None, getattr(e, "message", str(e))


def serve(scene: Scene, port: int = 0, open_browser: bool = True, ready=None) -> None:
    """Serve the tool on 127.0.0.1:``port`` (0: a free port) until interrupted.

    ``ready``, when given, is called with the server's URL once it listens (tests use it).
    """
    import logging
    import webbrowser

    from werkzeug.serving import make_server

    if not logging.getLogger().isEnabledFor(logging.INFO):  # request lines only with --verbose
        logging.getLogger("werkzeug").setLevel(logging.WARNING)

    try:
        server = make_server("127.0.0.1", port, create_app(scene), threaded=True)
    except OSError as e:
        raise ReconError("port_in_use", f"Cannot listen on 127.0.0.1:{port} ({e.strerror}); choose another --port.") from None
    url = f"http://127.0.0.1:{server.server_port}/"
    print(f"recon label: {url}  (labels go to {scene.labels_path}; Ctrl-C stops)", file=sys.stderr, flush=True)
    if open_browser:
        threading.Timer(0.3, webbrowser.open, args=(url,)).start()
    if ready is not None:
        ready(url, server)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
