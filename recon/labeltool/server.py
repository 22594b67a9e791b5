"""`recon label`: a local web page to outline objects A and B, click manual pairs, save
labels.json and run ``recon run`` on it.

The server is a Flask application bound to 127.0.0.1. It serves the page's own assets (in
``recon/labeltool/static/``), the scene's images (only the names found in ``images/``), the
report of the last run and a small JSON API:

=========================== ===========================================================
GET  /api/scene             images (name, size, url), the current labels, the scenarios,
                            the labels file and the workspace (``out``)
POST /api/check             a labels document: why it cannot be saved (``problem``) and
                            why ``recon run`` would refuse it (``refusal``), or nulls
POST /api/labels            validate a labels document and write labels.json atomically;
                            ``refusal`` as for /api/check
POST /api/pairs             start the automatic A/B pair search (the vanishing scenario:
                            the line search) on a labels document
POST /api/run               start ``recon run`` on the saved labels, in the workspace
GET  /api/jobs/<job>        a job's state, its progress lines (``log``), its result
GET  /api/pairs/<job>       the same (the search's ``pairs`` / ``lines`` at the top level)
POST /api/outlines          moving: start recon's proposal of the moved object's outline
GET  /api/outlines/<job>    its state, message and outlines {photo: {"A" | "B": polygon}}
GET  /results/report.html   the workspace's report.html
GET  /thumbs/<image>        the image scaled to fit ``thumb_side`` pixels (the list)
GET  /previews/<image>      the image scaled to fit ``preview_side`` pixels: what the page
                            draws until it is zoomed in past it (then /images/<image>)
=========================== ===========================================================

Every error is JSON ``{"error": message}``: 400 for a body that is not JSON or not a valid
labels document, 404 for anything outside the page, the scene's images and the report, 409
while another job runs (or for a run ``recon run`` would refuse), 413 for a body over
``max_body`` bytes, 403 for a Host other than 127.0.0.1/localhost (DNS rebinding).

The workspace is ``recon run``'s for the same arguments (``SCENE_DIR/out`` unless ``--out``),
so the page's searches, its Run button and ``recon run`` in a terminal reuse each other's
stages.
"""

from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import threading
import uuid
from dataclasses import dataclass

from ..errors import ReconError
from .jobs import Busy, Jobs, python_command

STATIC = os.path.join(os.path.dirname(__file__), "static")
#: request bodies larger than this (bytes) are refused with 413; a labels document is a few kB
MAX_BODY = 2 * 1024 * 1024
LOCAL_HOSTS = ("127.0.0.1", "localhost")
JOB_NAMES = {"run": "the run", "pairs": "the pair search", "lines": "the line search",
             "outlines": "the outline proposal"}
#: pixels of the longer side of the list's thumbnails and of the previews the page draws first:
#: a 3072×2048 JPEG takes a few hundred ms to fetch and decode, its 1600 px preview a tenth of that
THUMB_SIDE, PREVIEW_SIDE = 256, 1600


@dataclass(frozen=True)
class Scene:
    """What the tool labels: images (names sorted, common size), the labels file, and the
    workspace and output folder (``recon run``'s for the same arguments)."""

    image_dir: str
    labels_path: str
    out: str
    names: tuple
    size: tuple


def open_scene(scene_dir: str | None, images: str | None = None, labels: str | None = None,
               out: str | None = None) -> Scene:
    """Check the scene's images and say where its labels and results go, as ``recon run``
    does for the same arguments; raises ReconError on bad input."""
    from ..photos.photoset import list_images

    if scene_dir is None and images is None:
        raise ReconError("missing_images", "Give a scene folder (holding images/) or --images DIR.")
    image_dir = images or os.path.join(scene_dir, "images")
    labels_path = labels or os.path.join(scene_dir or os.path.dirname(os.path.abspath(image_dir)), "labels.json")
    names, _, size = list_images(image_dir, read=False)
    # recon run's rule (cli._scene_paths): SCENE_DIR/out, else beside the labels file
    out = out or os.path.join(scene_dir or os.path.dirname(os.path.abspath(labels_path)), "out")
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


def _start_search(jobs: Jobs, scene: Scene, kind: str, document: dict) -> str:
    """Start the pair (line, outline) search of :mod:`.worker` on ``document``; returns the job id."""
    tmp = tempfile.mkdtemp(prefix="recon-label-")
    doc, result = os.path.join(tmp, "labels.json"), os.path.join(tmp, "result.json")
    with open(doc, "w") as f:
        json.dump(document, f)
    argv = python_command("recon.labeltool.worker", kind, "--images", scene.image_dir, "--labels", scene.labels_path,
                          "--out", scene.out, "--document", doc, "--result", result)
    try:
        return jobs.start(kind, argv, result, cleanup=lambda: shutil.rmtree(tmp, ignore_errors=True))
    except Busy:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


class _Scaled:
    """Down-scaled JPEG copies of the scene's photos (the list's thumbnails, the canvas's
    previews), each made once per server; a photo no larger than a side is its own copy.

    :meth:`close` waits for the copies being made: the process must not end while a thread is
    inside OpenCV (the C++ runtime then aborts with "terminate called without an active
    exception")."""

    def __init__(self, scene: Scene, thumb_side: int, preview_side: int):
        self.scene, self.sides = scene, {"thumbs": thumb_side, "previews": preview_side}
        self.made: dict[tuple[str, int], bytes] = {}
        self.state = threading.Condition()
        self.making = 0  # copies being made now
        self.closed = False

    def urls(self, name: str) -> dict:
        small = {kind: f"/{kind}/{name}" if max(self.scene.size) > side else f"/images/{name}"
                 for kind, side in self.sides.items()}
        return {"url": f"/images/{name}", "thumb": small["thumbs"], "preview": small["previews"]}

    def jpeg(self, name: str, kind: str) -> bytes:
        from ..photos.preview import jpeg_preview

        key = (name, self.sides[kind])
        with self.state:
            if key in self.made:
                return self.made[key]
            if self.closed:
                raise ReconError("stopping", "recon label is stopping.")
            self.making += 1
        try:  # two requests at once make it twice: harmless
            data = jpeg_preview(os.path.join(self.scene.image_dir, name), self.scene.size, key[1])
        finally:
            with self.state:
                self.making -= 1
                self.state.notify_all()
        with self.state:
            self.made[key] = data
        return data

    def warm(self) -> None:
        """Every thumbnail, then every preview, before the page asks (serve() starts it)."""
        for kind, side in self.sides.items():
            if max(self.scene.size) > side:
                for n in self.scene.names:
                    try:
                        self.jpeg(n, kind)
                    except ReconError:  # unreadable (the request for it will say so), or stopping
                        if self.closed:
                            return

    def close(self) -> None:
        """Make no more copies, and wait for those being made."""
        with self.state:
            self.closed = True
            self.state.wait_for(lambda: self.making == 0)


def create_app(scene: Scene, *, max_body: int = MAX_BODY, thumb_side: int = THUMB_SIDE,
               preview_side: int = PREVIEW_SIDE):
    """The Flask application of ``recon label`` for one scene (its jobs in
    ``app.extensions["recon_jobs"]``, its scaled photos in ``["recon_scaled"]``)."""
    from flask import Flask

    app = Flask(__name__, static_folder=None)
    app.config["MAX_CONTENT_LENGTH"] = max_body
    app.url_map.merge_slashes = False  # "//etc/passwd" is a 404, not a redirect
    app.json.sort_keys = False
    sizes = {n: scene.size for n in scene.names}
    scaled = app.extensions["recon_scaled"] = _Scaled(scene, thumb_side, preview_side)
    jobs = app.extensions["recon_jobs"] = Jobs()
    _guard(app, max_body)
    _page_routes(app, scene, sizes, scaled)
    _label_routes(app, scene, sizes, scaled, max_body)
    _job_routes(app, scene, sizes, jobs, max_body)
    return app


def _guard(app, max_body: int) -> None:
    """Errors as JSON, and only requests addressed to 127.0.0.1 or localhost (DNS rebinding)."""
    from flask import abort, jsonify, request
    from werkzeug.exceptions import HTTPException

    @app.errorhandler(HTTPException)
    def _error(e):
        messages = {413: f"request body over {max_body} bytes",
                    404: "not found: only the page, the scene's images and the report are served"}
        return jsonify(error=messages.get(e.code, e.description)), e.code

    @app.before_request
    def _local_only():
        if request.host.rsplit(":", 1)[0].strip("[]") not in LOCAL_HOSTS:
            abort(403, "recon label answers only to 127.0.0.1 and localhost")


def _page_routes(app, scene: Scene, sizes: dict, scaled: _Scaled) -> None:
    """The page, its assets, the scene's photos (only the names list_images found, by exact
    name; before/NAME for moving; a turned, HEIC or TIFF photo as the PNG of its upright pixels
    that the pipeline's features see) and their scaled copies, and the workspace's report.html."""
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
        if name not in sizes:
            abort(404)
        upright = served_image(scene.image_dir, name)
        if upright is None:  # an upright JPEG or PNG: the file itself
            return send_from_directory(scene.image_dir, name)
        return Response(upright, mimetype="image/png")

    @app.get("/<any(thumbs, previews):kind>/<path:name>")
    def scaled_image(kind, name):
        if name not in sizes:
            abort(404)
        try:
            data = scaled.jpeg(name, kind)
        except ReconError as e:
            abort(404, e.message)
        return Response(data, mimetype="image/jpeg", headers={"Cache-Control": "max-age=3600"})

    @app.get("/results/report.html")
    def report():
        if not os.path.exists(os.path.join(scene.out, "report.html")):
            abort(404)
        return send_from_directory(scene.out, "report.html")


def _body_document(max_body: int) -> dict:
    """The request's JSON object, or an HTTP error saying what is wrong with it."""
    from flask import abort, request

    if request.content_length is not None and request.content_length > max_body:
        abort(413)
    if not request.is_json:
        abort(400, "send the labels as JSON (Content-Type: application/json)")
    data = request.get_json(silent=True)
    if data is None:
        abort(400, "the request body is not valid JSON")
    if not isinstance(data, dict):
        abort(400, "a labels document is a JSON object")
    return data


def _body_labels(max_body: int, sizes: dict):
    """The request's labels document and its :class:`~recon.photos.labels.Labels`, or a 400."""
    from flask import abort

    from .checks import parse_document

    data = _body_document(max_body)
    try:
        return data, parse_document(data, sizes)
    except ReconError as e:
        abort(400, e.message)


def _label_routes(app, scene: Scene, sizes: dict, scaled: _Scaled, max_body: int) -> None:
    """The scene and its labels: what the page loads, checks and saves."""
    from flask import jsonify

    from .checks import parse_document, run_refusal

    @app.get("/api/scene")
    def scene_info():
        labels, problem, refusal = None, None, None
        if os.path.exists(scene.labels_path):
            try:
                with open(scene.labels_path) as f:
                    labels = json.load(f)
                refusal = run_refusal(parse_document(labels, sizes), scene.names)
            except (json.JSONDecodeError, ReconError) as e:
                problem = getattr(e, "message", str(e))
                labels = None
        return jsonify(
            labels_path=scene.labels_path, out=scene.out,
            images=[{"name": n, "width": scene.size[0], "height": scene.size[1], **scaled.urls(n)} for n in scene.names],
            labels=labels, labels_problem=problem, refusal=refusal, scenarios=_scenarios(),
            report="/results/report.html" if os.path.exists(os.path.join(scene.out, "report.html")) else None,
        )

    @app.post("/api/check")
    def check():
        data = _body_document(max_body)
        try:
            return jsonify(problem=None, refusal=run_refusal(parse_document(data, sizes), scene.names))
        except ReconError as e:
            return jsonify(problem=e.message, refusal=None)

    @app.post("/api/labels")
    def save():
        data, labels = _body_labels(max_body, sizes)
        data = {"$schema": "https://recon.invalid/labels.schema.json",
                **{k: v for k, v in data.items() if k != "$schema"}}
        _write_atomic(scene.labels_path, data)
        return jsonify(saved=scene.labels_path, refusal=run_refusal(labels, scene.names))


def _job_routes(app, scene: Scene, sizes: dict, jobs: Jobs, max_body: int) -> None:
    """The pair (line) search and the run: started, and followed by the page."""
    from flask import abort, jsonify

    from .checks import run_refusal

    def busy(kind: str):
        return jsonify(error=f"{JOB_NAMES[kind].capitalize()} is still running; wait for it to finish."), 409

    def job_state(job: str) -> dict:
        j = jobs.get(job)
        if j is None:
            abort(404)
        return {**{k: v for k, v in j.items() if k != "result"}, **j.get("result", {})}

    @app.post("/api/pairs")
    def pairs_start():
        data, labels = _body_labels(max_body, sizes)
        kind = "lines" if labels.scenario == "vanishing" else "pairs"
        try:
            return jsonify(job=_start_search(jobs, scene, kind, data)), 202
        except Busy as e:
            return busy(str(e))

    @app.post("/api/run")
    def run_start():
        from ..photos.labels import load_labels

        try:
            refusal = run_refusal(load_labels(scene.labels_path, sizes), scene.names)
        except ReconError as e:
            refusal = f"recon run will refuse these labels: {e.message}"
        if refusal:
            return jsonify(error=refusal), 409
        argv = python_command("recon.cli", "run", "--images", scene.image_dir, "--labels", scene.labels_path,
                              "--out", scene.out)
        try:
            return jsonify(job=jobs.start("run", argv)), 202
        except Busy as e:
            return busy(str(e))

    @app.get("/api/jobs/<job>")
    def job(job):
        return jsonify(job_state(job))

    @app.get("/api/pairs/<job>")
    @app.get("/api/outlines/<job>")
    def search_state(job):
        return jsonify(job_state(job))

    @app.post("/api/outlines")
    def outlines_start():
        data, labels = _body_labels(max_body, sizes)
        if labels.scenario != "moving":
            abort(400, f"outline proposals are for the moving scenario, not {labels.scenario!r}")
        try:
            return jsonify(job=_start_search(jobs, scene, "outlines", data)), 202
        except Busy as e:
            return busy(str(e))


def serve(scene: Scene, port: int = 0, open_browser: bool = True, ready=None, **app_options) -> None:
    """Serve the tool on 127.0.0.1:``port`` (0: a free port) until interrupted (Ctrl-C, SIGTERM).

    Stopping kills a running job and prints one line; the workspace keeps its last complete
    results (every stage moves its artefacts into place only when complete). ``ready``, when
    given, is called with the server's URL and the server once it listens (tests use it);
    ``app_options`` go to :func:`create_app`.
    """
    import logging
    import signal
    import webbrowser

    from werkzeug.serving import make_server

    if not logging.getLogger().isEnabledFor(logging.INFO):  # request lines only with --verbose
        logging.getLogger("werkzeug").setLevel(logging.WARNING)

    app = create_app(scene, **app_options)
    try:
        server = make_server("127.0.0.1", port, app, threaded=True)
    except OSError as e:
        raise ReconError("port_in_use", f"Cannot listen on 127.0.0.1:{port} ({e.strerror}); choose another --port.") from None
    previous = {}
    if threading.current_thread() is threading.main_thread():  # before the address is out
        # the handler may not call shutdown() itself: it runs in this thread, inside serve_forever
        def stop(signum, frame):
            threading.Thread(target=server.shutdown, daemon=True).start()

        previous = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    url = f"http://127.0.0.1:{server.server_port}/"
    print(f"recon label: {url}  (labels: {scene.labels_path}; results and workspace: {scene.out}; Ctrl-C stops)",
          file=sys.stderr, flush=True)
    if open_browser:
        threading.Timer(0.3, webbrowser.open, args=(url,)).start()
    if ready is not None:
        ready(url, server)
    threading.Thread(target=app.extensions["recon_scaled"].warm, daemon=True, name="recon label previews").start()
    try:
        server.serve_forever()
    finally:
        cancelled = app.extensions["recon_jobs"].stop()
        app.extensions["recon_scaled"].close()
        server.server_close()
        for s, handler in previous.items():
            signal.signal(s, handler)
    if previous:  # stopped by a signal (a test's server.shutdown() says nothing)
        print("recon label: stopped" + (f"; {JOB_NAMES[cancelled]} in progress was cancelled, {scene.out} keeps "
                                        "its last complete results" if cancelled else "") + ".",
              file=sys.stderr, flush=True)
