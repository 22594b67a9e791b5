"""`recon label` as a first-time user walks through it (issue 21): saves that say why `recon run`
will refuse, Delete on the visible selection and undo, shortcuts wherever the focus is, status
messages of the last action, a view that follows the window, the help, excluded pairs, the Run
button in `recon run`'s workspace, and a clean stop."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import urllib.request

import numpy as np
import pytest

from recon import ReconError
from recon.cli import _scene_paths, build_parser
from recon.labeltool.server import open_scene
from recon.photos.labels import load_labels

from .labelpage import (CLICK_TOL_PX, JOB_TIMEOUT_MS, NAMES, SIZES, browser, canvas_rgb, click_image,  # noqa: F401
                        fresh_scene, hex_rgb, open_page, outline, ran_scene, resized, served, settled, status)

A = [(150, 200), (350, 190), (360, 420), (160, 450)]
B = [(450, 200), (650, 190), (660, 420), (460, 450)]
#: the page's colours (view.js COLOR): a selected vertex is filled with it, an excluded pair drawn in it, a
#: proposed outline of B dashed in it
SELECTED, EXCLUDED, PROPOSED_B = "#ffd400", "#b4b4b4", "#2a6ee0"
#: screen pixels between the canvas and the photo warped by the page's view: measured 0.03 when
#: smoothed, 0.3 zoomed past 2x (nearest-neighbour pixels); a view off by 1 px measures 0.9-1.1
ALIGNED_PX = 0.5


def document(page) -> dict:
    return page.evaluate("recon.labelsDocument()")


def polygons(page, image="view01.jpg") -> dict:
    return next((e.get("polygons", {}) for e in document(page)["images"] if e["name"] == image), {})


# ---- 1. honest saves ------------------------------------------------------------------------

def test_saving_labels_recon_run_refuses_says_why(browser, served, fresh_scene):
    """Only A outlined: Save writes the file, the status says in one sentence that and why
    `recon run` will refuse it, and Run is disabled with that sentence as its tooltip. With B
    outlined too, Run is enabled."""
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    outline(page, "A", A)
    page.click("#save")
    page.wait_for_function("document.getElementById('status').className === 'warn'")
    text, _ = status(page)
    assert load_labels(str(fresh_scene / "labels.json"), SIZES).polygons["view01.jpg"].keys() == {"A"}  # written
    tooltip = page.get_attribute("#run", "title")
    assert tooltip.startswith("recon run will refuse these labels: object B is outlined in no image")
    assert text == f"Saved {fresh_scene / 'labels.json'}, but {tooltip}"
    assert text.count(". ") == 0 and text.endswith(".")  # one sentence
    assert page.is_disabled("#run")
    outline(page, "B", B)
    settled(page)
    assert not page.is_disabled("#run") and "refuse" not in page.get_attribute("#run", "title")
    assert errors == []


def test_vanishing_refusal_is_recon_runs_own(browser, served, fresh_scene, tmp_path):
    """vanishing with lines along one direction only: the page's sentence is the one `recon run`
    refuses the saved file with, before it writes anything."""
    from recon.photos.pipeline import run

    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    page.select_option("#scenario", "vanishing")
    page.click("#mode-line0")
    for image in (0, 1):
        page.click(f"nav#images button[data-index='{image}']")
        for x1, y1, x2, y2 in ((100, 100, 300, 120), (100, 300, 300, 330)):
            click_image(page, x1, y1)
            click_image(page, x2, y2)
    page.keyboard.press("Control+s")
    page.wait_for_function("document.getElementById('status').className === 'warn'")
    with pytest.raises(ReconError) as e:
        run(str(fresh_scene / "images"), str(fresh_scene / "labels.json"), str(tmp_path / "out"))
    assert not (tmp_path / "out").exists()
    reason = e.value.message[0].lower() + e.value.message[1:]
    assert page.get_attribute("#run", "title") == f"recon run will refuse these labels: {reason}"
    assert status(page)[0].endswith(reason) and page.is_disabled("#run")
    assert errors == []


def test_objects_missing_is_what_the_pair_search_refuses(report, scene):
    """The rule the page adds to recon run's up-front check: without polygon B in any image the
    pair search of the reconstruct stage refuses (here on the workspace recon run made)."""
    import dataclasses

    from recon.labeltool.checks import objects_missing
    from recon.photos.scenarios import scene_pairs
    from recon.photos.workspace import Workspace

    labels = load_labels(str(scene / "labels.json"))
    assert objects_missing(labels, NAMES) is None
    no_b = dataclasses.replace(labels, polygons={n: {"A": p["A"]} for n, p in labels.polygons.items()})
    assert objects_missing(no_b, NAMES).startswith("object B is outlined in no image")
    with pytest.raises(ReconError) as e:
        scene_pairs(Workspace(image_dir=str(scene / "images"), labels_path=str(scene / "labels.json"),
                              out=str(scene / "out")), no_b, NAMES)
    assert e.value.reason == "no_features_in_polygon" and "polygon B" in e.value.message


# ---- 2. Delete on the visible selection; undo and redo ----------------------------------------

def test_delete_acts_on_the_visible_selection_and_every_edit_undoes(browser, served, fresh_scene):
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    outline(page, "A", A)
    outline(page, "B", B)
    # the last vertex added is the selection, drawn highlighted; on another image it is not
    # visible, so it is no longer selected and Delete deletes nothing
    assert page.inner_text("#selection") == "selected: vertex 4 of polygon B in view01.jpg"
    assert np.abs(canvas_rgb(page, *B[3]) - hex_rgb(SELECTED)).max() <= 2
    page.click("nav#images button[data-index='1']")
    page.click("#mode-pairA")
    page.keyboard.press("Delete")
    assert "Nothing is selected" in status(page)[0] and page.is_disabled("#delete")
    page.click("nav#images button[data-index='0']")
    assert len(polygons(page)["A"]) == 4 and len(polygons(page)["B"]) == 4
    # a vertex of A clicked: it alone is deleted
    page.click("#mode-A")
    click_image(page, *A[1])
    assert page.inner_text("#selection") == "selected: vertex 2 of polygon A in view01.jpg"
    page.keyboard.press("Delete")
    assert np.abs(np.array(polygons(page)["A"]) - np.array([A[0], A[2], A[3]])).max() < CLICK_TOL_PX
    assert len(polygons(page)["B"]) == 4
    # polygon B selected by a shift-click inside it, deleted with the button
    page.click("#mode-B")
    click_image(page, 550, 300, shift=True)
    assert page.inner_text("#selection") == "selected: polygon B in view01.jpg"
    page.click("#delete")
    assert "B" not in polygons(page) and len(polygons(page)["A"]) == 3
    # a manual pair: selected in the list, deleted by the key
    page.click("#new-pair")
    click_image(page, 250, 300)
    page.click("#pairs li button:text('select')")
    assert page.inner_text("#selection") == "selected: manual pair 1"
    page.keyboard.press("Backspace")
    assert "pairs" not in document(page)
    # undo: the pair, then polygon B, then A's vertex come back; redo deletes the vertex again
    page.keyboard.press("Control+z")
    assert len(document(page)["pairs"]) == 1
    page.keyboard.press("Control+z")  # the pair's A point
    page.keyboard.press("Control+z")  # the new pair
    page.click("#undo")  # polygon B
    assert len(polygons(page)["B"]) == 4
    page.keyboard.press("Control+z")
    assert len(polygons(page)["A"]) == 4
    page.keyboard.press("Control+Shift+z")
    assert len(polygons(page)["A"]) == 3
    page.click("#redo")
    assert "B" not in polygons(page)
    assert errors == []


def test_drags_undo_in_one_step(browser, served, fresh_scene):
    """A dragged vertex and a shift-dragged polygon come back where they were with one undo each."""
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    outline(page, "A", A)
    before = polygons(page)["A"]
    page.mouse.move(*page.evaluate(f"recon.imageToClient({A[2][0]}, {A[2][1]})"))
    page.mouse.down()
    page.mouse.move(*page.evaluate("recon.imageToClient(400, 480)"), steps=6)
    page.mouse.up()
    page.mouse.move(*page.evaluate("recon.imageToClient(250, 300)"))
    page.keyboard.down("Shift")
    page.mouse.down()
    page.mouse.move(*page.evaluate("recon.imageToClient(300, 330)"), steps=6)
    page.mouse.up()
    page.keyboard.up("Shift")
    moved = np.array(polygons(page)["A"])
    assert np.abs(moved[2] - np.add([400, 480], [50, 30])).max() < 2 * CLICK_TOL_PX
    page.keyboard.press("Control+z")
    assert np.abs(np.array(polygons(page)["A"])[2] - [400, 480]).max() < 2 * CLICK_TOL_PX
    page.keyboard.press("Control+z")
    assert polygons(page)["A"] == before
    assert errors == []


# ---- 3. shortcuts whatever has focus, except text fields --------------------------------------

def test_shortcuts_work_whatever_has_focus(browser, served, fresh_scene):
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    outline(page, "A", A)
    outline(page, "B", B)
    page.select_option("#scenario", "similar")
    page.focus("#scenario")  # the menu keeps the focus, as after choosing with the keyboard
    assert page.evaluate("document.activeElement.id") == "scenario"
    page.keyboard.press("Control+s")
    page.wait_for_function("document.getElementById('status').className === 'ok'")
    assert load_labels(str(fresh_scene / "labels.json")).scenario == "similar"
    page.focus("#scenario")
    page.keyboard.press("b")  # the page's Polygon B, not the menu's jump to an option
    assert page.get_attribute("#mode-B", "class") == "active"
    page.keyboard.press("a")  # not the menu's jump to "affine"
    assert page.input_value("#scenario") == "similar" and page.get_attribute("#mode-A", "class") == "active"
    page.keyboard.press("2")
    assert page.get_attribute("#mode-pairB", "class") == "active"
    page.click("#mode-A")  # focus on a button
    page.keyboard.press("b")
    assert page.get_attribute("#mode-B", "class") == "active"
    # in a text field the keys are text
    page.evaluate("document.body.append(Object.assign(document.createElement('input'), {id: 'note'}))")
    page.click("#note")
    page.keyboard.type("a1")
    assert page.input_value("#note") == "a1" and page.get_attribute("#mode-B", "class") == "active"
    assert errors == []


# ---- 4. status messages of the last action ---------------------------------------------------

def test_status_belongs_to_the_last_action(browser, served, fresh_scene):
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    page.click("#mode-A")
    click_image(page, 100, -20)  # in the canvas, above the image
    assert status(page) == ("That click is outside the image.", "error")
    click_image(page, *A[0])  # the next action: the message goes
    assert status(page) == ("", "")
    click_image(page, *A[1])
    page.click("#save")
    page.wait_for_function("document.getElementById('status').className === 'error'")
    assert status(page)[0] == "Not saved: Polygon A in view01.jpg has 2 vertices; give it three or more, or delete it."
    page.click("#undo")
    assert status(page) == ("Undone: add a vertex to polygon A.", "")
    page.click("#mode-B")
    assert status(page) == ("", "")
    assert errors == []


def test_messages_are_proofread():
    """Words the page once got wrong do not come back."""
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "recon" / "labeltool"
    text = "".join(p.read_text() for p in root.rglob("*") if p.suffix in (".js", ".html", ".py"))
    for wrong in ("vertexes", "vertice ", " a image", "recieve", "seperat"):
        assert wrong not in text


# ---- 5. the view follows the window ----------------------------------------------------------

def _settled_canvas(page, tries: int = 30):
    """A screenshot of the canvas (H, W, 3) BGR and the view it shows, once two screenshots in a
    row are the same with the same view: under load the page can still be drawing a zoom's last
    frame (the photo before its polygons) when the test looks."""
    import cv2

    last = None
    for _ in range(tries):
        v = page.evaluate("recon.state.view")
        png = page.locator("#canvas").screenshot()
        if last is not None and last == (png, v):
            break
        last = (png, v)
        page.wait_for_timeout(100)
    return cv2.imdecode(np.frombuffer(last[0], np.uint8), cv2.IMREAD_COLOR), last[1]


def _view_shows_image(page, image_path, vertices):
    """The canvas shows image pixel p at recon.imageToClient(p): the screenshot of the canvas is
    the photo warped by the page's view, shifted by under ALIGNED_PX (phase correlation), and
    the vertex squares are drawn centred on their pixels. ``vertices`` {(x, y): fill colour}."""
    import cv2

    box = page.locator("#canvas").bounding_box()
    shot, v = _settled_canvas(page)
    # pixel centres to pixel centres: image pixel i covers canvas o + i s .. o + (i + 1) s
    M = np.array([[v["scale"], 0, v["ox"] + 0.5 * v["scale"] - 0.5], [0, v["scale"], v["oy"] + 0.5 * v["scale"] - 0.5]])
    warped = cv2.warpAffine(cv2.imread(str(image_path)), M, (shot.shape[1], shot.shape[0]), flags=cv2.INTER_AREA,
                            borderValue=(68, 68, 68))  # the stage's background
    grey = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY).astype(np.float64) for im in (warped, shot)]
    (dx, dy), _ = cv2.phaseCorrelate(*grey)
    assert np.hypot(dx, dy) < ALIGNED_PX, (dx, dy)
    for (x, y), color in vertices.items():
        cx, cy = page.evaluate(f"recon.imageToClient({x}, {y})")
        row, col = int(cy - box["y"]), int(cx - box["x"])
        assert 0 <= row < shot.shape[0] and 0 <= col < shot.shape[1], ((x, y), "outside the canvas")
        px = shot[row, col][::-1]  # BGR -> RGB
        assert np.abs(px.astype(int) - hex_rgb(color)).max() <= 2, ((x, y), px)


def test_view_follows_the_window_and_keeps_polygons_on_their_pixels(browser, served, fresh_scene):
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    outline(page, "A", A)
    image = fresh_scene / "images" / "view01.jpg"
    squares = {**{v: "#ffffff" for v in A[:3]}, A[3]: SELECTED}  # the last vertex added is selected
    _view_shows_image(page, image, squares)

    def fitted():
        box = page.locator("#canvas").bounding_box()
        x0, y0 = page.evaluate("recon.imageToClient(-0.5, -0.5)")  # the image's corners (pixel centres at integers)
        x1, y1 = page.evaluate("recon.imageToClient(799.5, 599.5)")
        inside = (box["x"] - 0.5 <= x0 and x1 <= box["x"] + box["width"] + 0.5
                  and box["y"] - 0.5 <= y0 and y1 <= box["y"] + box["height"] + 0.5)
        # fitted: the image touches two opposite sides of the canvas
        touches = abs(x1 - x0 - box["width"]) < 1 or abs(y1 - y0 - box["height"]) < 1
        return inside and touches

    assert fitted()
    for size in ({"width": 900, "height": 640}, {"width": 1600, "height": 1000}):
        page.set_viewport_size(size)
        page.wait_for_function(f"document.getElementById('canvas').getBoundingClientRect().right <= {size['width']}")
        resized(page)
        assert fitted(), size
        _view_shows_image(page, image, squares)
    # zoomed about a point and panned: the polygon stays on its pixels, and a resize keeps the zoom
    cx, cy = page.evaluate("recon.imageToClient(255, 320)")  # the polygon's middle
    page.mouse.move(cx, cy)
    page.mouse.wheel(0, -400)
    page.wait_for_function("recon.state.view.fitted === false")
    page.mouse.move(cx + 10, cy + 10)  # off the vertices: a drag here pans
    page.mouse.down()
    page.mouse.move(cx - 30, cy - 20, steps=4)
    page.mouse.up()
    scale = page.evaluate("recon.state.view.scale")
    _view_shows_image(page, image, squares)
    centre = page.evaluate("""() => { const r = document.getElementById('canvas').getBoundingClientRect();
        const v = recon.state.view; return [(r.width / 2 - v.ox) / v.scale, (r.height / 2 - v.oy) / v.scale]; }""")
    page.set_viewport_size({"width": 1200, "height": 800})
    resized(page)
    assert page.evaluate("recon.state.view.scale") == scale and not fitted()
    after = page.evaluate("""() => { const r = document.getElementById('canvas').getBoundingClientRect();
        const v = recon.state.view; return [(r.width / 2 - v.ox) / v.scale, (r.height / 2 - v.oy) / v.scale]; }""")
    assert np.abs(np.subtract(after, centre)).max() < 1.0 / scale  # under a screen pixel
    page.keyboard.press("f")
    assert fitted()
    assert errors == []


def test_previews_until_zoomed_in_then_the_photo(browser, served, fresh_scene):
    """Down-scaled copies: 256 px thumbnails in the list; the canvas draws a preview (here 400 px)
    while it has the pixels the zoom needs, then the photo, each on the same image pixels."""
    page, errors = open_page(browser, served(open_scene(str(fresh_scene)), preview_side=400),
                             viewport={"width": 700, "height": 500})
    thumbs = page.evaluate("[...document.querySelectorAll('nav img')].map((i) => [i.naturalWidth, i.naturalHeight])")
    assert thumbs == [[256, 192]] * 5
    outline(page, "A", A)
    squares = {**{v: "#ffffff" for v in A[:3]}, A[3]: SELECTED}
    page.wait_for_function("document.getElementById('canvas').dataset.drawn === 'preview'")
    _view_shows_image(page, fresh_scene / "images" / "view01.jpg", squares)
    page.mouse.move(*page.evaluate("recon.imageToClient(255, 320)"))
    page.mouse.wheel(0, -500)
    page.wait_for_function("document.getElementById('canvas').dataset.drawn === 'photo'")
    _view_shows_image(page, fresh_scene / "images" / "view01.jpg", {v: "#ffffff" for v in A[:3]})
    assert errors == []


# ---- 6. the help -----------------------------------------------------------------------------

def test_help_lists_every_mouse_action_key_and_scenario(browser, served, fresh_scene):
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    assert page.is_hidden("#help")
    page.keyboard.press("?")
    assert page.is_visible("#help")
    text = page.inner_text("#help")
    for gesture in ("click", "drag a vertex", "right-click a vertex", "shift-click inside a polygon",
                    "shift-drag inside a polygon", "right-click a line", "wheel", "drag (elsewhere)", "click a thumbnail"):
        assert gesture in text
    # every key the page handles (its one table) is listed, and a few do what the help says
    shortcuts = page.evaluate("recon.shortcuts.map((s) => [s.label, s.what])")
    rows = page.evaluate("[...document.querySelectorAll('#help tr')]"
                         ".map((r) => [r.cells[0].innerText, r.cells[1].innerText])")
    assert all(list(s) in [list(r) for r in rows] for s in shortcuts)
    assert {"Ctrl-Z", "Ctrl-Shift-Z / Ctrl-Y", "Ctrl-S", "Delete / Backspace", "Escape", "?"} <= {s[0] for s in shortcuts}
    page.keyboard.press("r")
    assert page.get_attribute("#mode-prune", "class") == "active"
    page.keyboard.press("l")
    page.keyboard.press("l")
    assert page.get_attribute("#mode-line1", "class") == "active"
    scenarios = page.evaluate("[...document.getElementById('scenario').options].map((o) => o.value)")
    for s in scenarios:  # two lines each on what to label
        lines = page.evaluate(f"document.querySelector('#help dd[data-scenario={s}]').innerText.split('\\n')")
        assert len(lines) == 2 and all(len(line) > 20 for line in lines), (s, lines)
    page.keyboard.press("Escape")
    assert page.is_hidden("#help")
    assert errors == []


# ---- 7. excluded pairs shown and restored ----------------------------------------------------

def test_excluded_pairs_are_grey_counted_and_restorable(browser, served, fresh_scene):
    doc = {"version": 1, "scenario": "affine",
           "images": [{"name": "view01.jpg", "polygons": {"A": [list(v) for v in A], "B": [list(v) for v in B]}}],
           "excluded_pairs": [{"A": {"view01.jpg": [200, 500]}, "B": {"view01.jpg": [560, 520]}},
                              {"A": {"view02.jpg": [210, 310]}, "B": {"view02.jpg": [530, 270]}}]}
    (fresh_scene / "labels.json").write_text(json.dumps(doc))
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    assert "2 pairs excluded (grey)" in page.inner_text("#auto-summary")
    mid = (380, 510)  # on the first one's line, in view01, outside the polygons
    assert np.abs(canvas_rgb(page, *mid) - hex_rgb(EXCLUDED)).max() <= 2
    page.click("#mode-prune")
    click_image(page, *mid)  # a click on a grey pair restores it
    assert "1 pair excluded (grey)" in page.inner_text("#auto-summary")
    assert np.abs(canvas_rgb(page, *mid) - hex_rgb(EXCLUDED)).max() > 30
    page.keyboard.press("Control+z")
    assert "2 pairs excluded" in page.inner_text("#auto-summary")
    page.click("#excluded li:nth-child(2) button")  # the list's restore button
    page.keyboard.press("Control+s")
    page.wait_for_function("document.getElementById('status').className === 'ok'")
    saved = json.loads((fresh_scene / "labels.json").read_text())
    assert saved["excluded_pairs"] == doc["excluded_pairs"][:1]
    page.click("#restore-all")
    assert "none excluded now" in page.inner_text("#auto-summary")
    assert errors == []


# ---- 8. one workspace for recon label and recon run --------------------------------------------

@pytest.mark.parametrize("argv", [
    ["SCENE"], ["SCENE", "--out", "OUT"], ["--images", "SCENE/images", "--labels", "ELSE/labels.json"],
    ["--images", "SCENE/images", "--labels", "ELSE/labels.json", "--out", "OUT"],
    ["SCENE", "--labels", "ELSE/labels.json"],
])
def test_label_and_run_agree_on_the_workspace(fresh_scene, tmp_path, argv):
    where = {"SCENE": fresh_scene, "ELSE": tmp_path / "else", "OUT": tmp_path / "o"}
    for key, path in where.items():
        argv = [a.replace(key, str(path)) for a in argv]
    run_args = build_parser().parse_args(["run", *argv])
    label_args = build_parser().parse_args(["label", *argv])
    images, labels, out = _scene_paths(run_args)
    sc = open_scene(label_args.scene, label_args.images, label_args.labels, label_args.out)
    assert (sc.image_dir, sc.labels_path, sc.out) == tuple(os.path.abspath(p) for p in (images, labels, out))


def test_run_button_uses_recon_runs_workspace_and_progress(browser, served, ran_scene):
    """On a scene `recon run` has done, Run shows the same stage lines `recon run` prints
    there (every stage current: the same workspace), and links the report."""
    page, errors = open_page(browser, served(open_scene(str(ran_scene))))
    assert page.inner_text("#out-path") == str(ran_scene / "out")
    page.click("#run")
    page.wait_for_function("document.getElementById('progress').className !== ''", timeout=JOB_TIMEOUT_MS)
    assert status(page)[1] != "error" and page.get_attribute("#progress", "class") == "ok", page.inner_text("#progress")
    shown = page.inner_text("#log").splitlines()
    cli = subprocess.run([sys.executable, "-m", "recon.cli", "run", str(ran_scene)], capture_output=True, text=True,
                         env={**os.environ, "PYTHONUNBUFFERED": "1"}, check=True)
    printed = [line.rstrip() for line in cli.stderr.splitlines() + cli.stdout.splitlines() if line.strip()]
    skipped = [line for line in printed if line.endswith(": current, skipped")]
    assert [line for line in shown if line.endswith(": current, skipped")] == skipped
    assert [line.split(":")[0] for line in skipped] == ["photos", "features", "match", "reconstruct", "colmap",
                                                         "compare", "export"]  # every stage
    assert sorted(shown) == sorted(printed)
    assert page.is_visible("#report")
    report = page.context.request.get(page.url + "results/report.html")
    assert report.ok and b"recon" in report.body()
    assert errors == []


# ---- 9. a clean stop ------------------------------------------------------------------------

def _start_label(scene, out):
    proc = subprocess.Popen([sys.executable, "-m", "recon.cli", "label", str(scene), "--no-browser", "--out", str(out)],
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    first = proc.stderr.readline()
    url = first.split()[2]
    assert url.startswith("http://127.0.0.1:"), first
    return proc, url


def _retouch(path):
    """The photo at ``path`` with other content (one pixel brighter, saved again): freshness is
    by content, so the stages made from it are no longer current."""
    import cv2

    img = cv2.imread(str(path))
    img[0, 0] = np.minimum(img[0, 0].astype(int) + 40, 255)
    cv2.imwrite(str(path), img, [cv2.IMWRITE_JPEG_QUALITY, 95])


def _post(url, body):
    req = urllib.request.Request(url, data=json.dumps(body).encode(), headers={"Content-Type": "application/json"})
    return json.load(urllib.request.urlopen(req))


@pytest.mark.parametrize("signum, job", [(signal.SIGINT, "run"), (signal.SIGTERM, "pairs")],
                         ids=["ctrl-c-run", "sigterm-pairs"])
def test_stopping_while_colmap_runs_is_one_line(ran_scene, signum, job):
    """Ctrl-C (SIGINT to the terminal's process group) or SIGTERM while COLMAP extracts features
    for the Run button or the pair search: one line, no traceback, the child gone, and the
    previous complete results byte for byte as they were."""
    out = ran_scene / "out"
    kept = {p: p.read_bytes() for p in [out / "report.json", out / "points.ply", *sorted((out / "model").iterdir())]}
    _retouch(ran_scene / "images" / "view03.jpg")  # a photo changed: the features are redone
    proc, url = _start_label(ran_scene, out)
    try:
        if job == "run":
            j = _post(url + "api/run", {})["job"]
        else:
            j = _post(url + "api/pairs", json.loads((ran_scene / "labels.json").read_text()))["job"]
        t = time.monotonic()
        while True:  # until COLMAP extracts features (and has not finished)
            state = json.load(urllib.request.urlopen(url + f"api/jobs/{j}"))
            if state["log"] and state["log"][-1].startswith("features: COLMAP SIFT"):
                break
            assert state["state"] == "running" and time.monotonic() - t < JOB_TIMEOUT_MS / 1000, state
            time.sleep(0.05)
        if signum == signal.SIGINT:
            os.killpg(proc.pid, signum)  # what the terminal does on Ctrl-C
        else:
            proc.send_signal(signum)
        rest = proc.stderr.read()
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    name = {"run": "the run", "pairs": "the pair search"}[job]
    assert rest.splitlines() == [f"recon label: stopped; {name} in progress was cancelled, {out} keeps its last "
                                 "complete results."]
    with pytest.raises(ProcessLookupError):
        os.kill(state["pid"], 0)
    assert all(p.read_bytes() == b for p, b in kept.items())


def test_a_killed_stage_leaves_nothing_the_next_one_reads(ran_scene):
    """A job killed while COLMAP writes database.db.tmp leaves SQLite's -wal beside it; the next
    match stage starts from a clean copy (SQLite would replay the killed job's log into it: here
    one that deleted the keypoints)."""
    from recon.photos.colmap_db import read_features
    from recon.photos.pipeline import stage_match
    from recon.photos.workspace import Workspace

    work = ran_scene / "out" / ".work"
    shutil.copyfile(work / "database.db", work / "database.db.tmp")
    subprocess.run([sys.executable, "-c", "import os, sqlite3; c = sqlite3.connect(os.sys.argv[1]); "
                    "c.execute('pragma journal_mode=wal'); c.execute('delete from keypoints'); c.commit(); os._exit(0)",
                    str(work / "database.db.tmp")], check=True)  # killed after a commit: the log stays
    assert (work / "database.db.tmp-wal").exists()
    stage_match(Workspace(image_dir=str(ran_scene / "images"), labels_path=str(ran_scene / "labels.json"),
                          out=str(ran_scene / "out")), force=True)
    features = read_features(str(work / "database.db"), NAMES)
    assert all(len(k) > 100 for k in features.keypoints)
    assert not [p.name for p in work.iterdir() if p.name.startswith("database.db.tmp")]


def test_stopping_when_idle_is_one_line(fresh_scene):
    proc, _ = _start_label(fresh_scene, fresh_scene / "out")
    proc.send_signal(signal.SIGINT)
    assert proc.stderr.read().splitlines() == ["recon label: stopped."] and proc.wait(30) == 0


# ---- a hook for proposed outlines --------------------------------------------------------------

def test_a_proposed_outline_is_dashed_until_accepted(browser, served, fresh_scene):
    """recon.propose(image, group, polygon) shows an outline the user accepts (one undo step)."""
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    assert page.is_hidden("#accept")
    page.evaluate(f"recon.propose('view01.jpg', 'B', {json.dumps([list(v) for v in B])})")
    assert page.is_visible("#accept") and "B" not in polygons(page)
    page.click("#accept")
    assert np.allclose(polygons(page)["B"], B) and page.is_hidden("#accept")
    page.keyboard.press("Control+z")
    assert "B" not in polygons(page) and page.is_visible("#accept")
    assert errors == []


def test_propose_outlines_draws_recons_dashed_until_accepted(browser, served, tmp_path):
    """moving, only the before photos outlined: Propose outlines draws recon's outline of the
    moved object dashed in each after photo (the server's proposal, on the object: its centroid
    inside the rendered outline), one undo step; Accept makes it polygon B, which Save writes."""
    from recon.photos.pairs import inside
    from recon.photos.render import make_moving

    make_moving(str(tmp_path / "mv"), (640, 480), 2, 0)
    doc = json.loads((tmp_path / "mv" / "labels.json").read_text())
    truth = {e["name"]: np.array(e["polygons"]["B"]) for e in doc["images"] if "B" in e["polygons"]}
    doc["images"] = [e for e in doc["images"] if e["name"].startswith("before/")]
    (tmp_path / "mv" / "labels.json").write_text(json.dumps(doc))
    page, errors = open_page(browser, served(open_scene(str(tmp_path / "mv"))))
    assert page.is_visible("#propose") and page.is_hidden("#accept")
    page.click("#propose")
    page.wait_for_function("document.getElementById('progress').className !== ''", timeout=JOB_TIMEOUT_MS)
    assert page.get_attribute("#progress", "class") == "ok", page.inner_text("#progress")
    proposed = page.evaluate("recon.state.proposed")
    assert sorted(proposed) == sorted(truth) and all(list(o) == ["B"] for o in proposed.values())
    for name, o in proposed.items():
        assert inside(truth[name], np.array(o["B"]).mean(axis=0, keepdims=True))[0], name
    # shown on the first photo with a proposal, dashed: along its first edge the outline's colour
    # covers the dashes (8 of every 13 screen px), not the gaps; solid would be ~100 %
    assert page.evaluate("recon.state.images[recon.state.current].name") == sorted(truth)[0] == "after/cam1.jpg"
    P = np.array(proposed["after/cam1.jpg"]["B"])
    along = [P[0] + t * (P[1] - P[0]) for t in np.linspace(0.1, 0.9, 80)]
    on = np.mean([np.abs(canvas_rgb(page, *p) - hex_rgb(PROPOSED_B)).max() < 40 for p in along])
    assert 0.3 < on < 0.85, on
    page.keyboard.press("Control+z")  # the proposal was one step
    assert page.evaluate("recon.state.proposed") == {}
    page.keyboard.press("Control+Shift+z")
    page.click("#accept")
    assert np.abs(np.array(polygons(page, "after/cam1.jpg")["B"]) - P).max() < 0.01  # the document rounds to 0.01 px
    page.keyboard.press("Control+s")
    page.wait_for_function("['ok', 'warn'].includes(document.getElementById('status').className)")
    saved = load_labels(str(tmp_path / "mv" / "labels.json"))
    assert np.abs(saved.polygons["after/cam1.jpg"]["B"] - P).max() < 0.01 and "after/cam2.jpg" not in saved.polygons
    assert errors == []
