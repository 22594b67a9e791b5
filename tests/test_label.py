"""`recon label`: the server's contract and refusals, and the page driven in a real headless browser."""

import json
import os
import shutil

import numpy as np
import pytest

from recon import ReconError
from recon.labeltool.server import create_app, open_scene
from recon.photos.labels import load_labels

from .labelpage import (CLICK_TOL_PX, JOB_TIMEOUT_MS, SIZES, browser, click_image, fresh_scene,  # noqa: F401
                        open_page, served)

#: mean difference (grey levels) between a served thumbnail or preview and the upright photo
#: scaled: the JPEG re-encodings of the rendered textures measure 5-6.5, the picture turned
#: upside down 39-42
UPRIGHT_DIFF = 12


@pytest.fixture
def client(fresh_scene):
    app = create_app(open_scene(str(fresh_scene)), max_body=64 * 1024)
    return app.test_client(), fresh_scene


def _doc(polygons=None, **extra):
    polygons = polygons or {"A": [[10, 10], [200, 10], [200, 200]], "B": [[400, 10], [600, 10], [600, 200]]}
    return {"version": 1, "scenario": "affine", "images": [{"name": "view01.jpg", "polygons": polygons}], **extra}


class TestServer:
    def test_scene_lists_images_and_scenarios(self, client):
        c, _ = client
        r = c.get("/api/scene")
        assert r.status_code == 200
        data = r.get_json()
        assert [i["name"] for i in data["images"]] == [f"view0{k}.jpg" for k in range(1, 6)]
        assert data["images"][0]["width"] == 800 and data["labels"] is None
        assert "mirror" in data["scenarios"]
        assert c.get("/images/view01.jpg").data[:2] == b"\xff\xd8"  # a JPEG
        assert b"recon label" in c.get("/").data and c.get("/assets/label.js").status_code == 200

    @pytest.mark.parametrize("path", [
        "/images/../labels.json", "/images/..%2flabels.json", "/images/%2e%2e%2f%2e%2e%2fetc%2fpasswd",
        "/images/missing.jpg", "/assets/../server.py", "/assets/%2e%2e/server.py", "/assets/..%2f__init__.py",
        "/etc/passwd", "/images//etc/passwd",
    ])
    def test_nothing_outside_the_scene_is_served(self, client, path):
        c, d = client
        (d / "labels.json").write_text("{}")  # something that exists beside images/
        r = c.get(path)
        assert r.status_code == 404
        assert "error" in r.get_json()

    def test_oversized_body_is_refused(self, client):
        c, d = client
        big = _doc(pad=["x" * 1000] * 100)  # about 100 kB, over the 64 kB limit
        r = c.post("/api/labels", json=big)
        assert r.status_code == 413 and "bytes" in r.get_json()["error"]
        assert not (d / "labels.json").exists()

    @pytest.mark.parametrize("body, content_type, words", [
        (b"{not json", "application/json", "not valid JSON"),
        (b"", "application/json", "not valid JSON"),
        (b"[1, 2]", "application/json", "JSON object"),
        (b'{"version": 1}', "text/plain", "Content-Type"),
    ])
    def test_bad_json_is_400_with_a_message(self, client, body, content_type, words):
        c, d = client
        for url in ("/api/labels", "/api/pairs"):
            r = c.post(url, data=body, content_type=content_type)
            assert r.status_code == 400
            assert words in r.get_json()["error"]
        assert not (d / "labels.json").exists()

    @pytest.mark.parametrize("doc, words", [
        (_doc(scenario="teleport"), "scenario"),
        (_doc({"A": [[1, 1], [5, 5]]}), "Polygon A in view01.jpg has 2 vertices; give it three or more"),
        (_doc({"A": [[1, 1], [5000, 5], [9, 90]]}), "outside"),
        (_doc(pairs=[{"A": {"view01.jpg": [1, 2]}, "B": {"view01.jpg": [3, 4], "view02.jpg": [5, 6]}}]),
         "Pair 1 has its A point in 1 image and its B point in 2 images"),
        (_doc(pairs=[{"A": {"view01.jpg": [1, 2], "nope.jpg": [1, 1]}, "B": {"view01.jpg": [3, 4], "view02.jpg": [5, 6]}}]), "nope.jpg"),
    ])
    def test_invalid_labels_are_400_and_not_written(self, client, doc, words):
        c, d = client
        r = c.post("/api/labels", json=doc)
        assert r.status_code == 400 and words in r.get_json()["error"]
        assert not (d / "labels.json").exists()

    def test_save_writes_valid_labels(self, client):
        c, d = client
        doc = _doc(pairs=[{"A": {"view01.jpg": [50, 60], "view02.jpg": [55, 66]},
                           "B": {"view01.jpg": [450, 60], "view03.jpg": [460, 70]}}])
        r = c.post("/api/labels", json=doc)
        assert r.status_code == 200, r.get_json()
        labels = load_labels(str(d / "labels.json"), SIZES)
        assert labels.scenario == "affine" and np.allclose(labels.polygons["view01.jpg"]["B"][2], [600, 200])
        assert np.allclose(labels.pairs[0][1]["view03.jpg"], [460, 70])
        assert [n for n in os.listdir(d) if n.endswith(".tmp")] == []

    def test_thumbnails_and_previews_are_scaled_copies(self, client):
        import cv2

        c, _ = client
        for url, size in (("/thumbs/view02.jpg", (256, 192)), ("/previews/view02.jpg", (800, 600))):
            img = cv2.imdecode(np.frombuffer(c.get(url).data, np.uint8), cv2.IMREAD_COLOR)
            assert (img.shape[1], img.shape[0]) == size
        info = c.get("/api/scene").get_json()["images"][1]
        assert info["thumb"] == "/thumbs/view02.jpg" and info["preview"] == "/images/view02.jpg"  # not enlarged
        for path in ("/thumbs/missing.jpg", "/previews/../labels.json", "/thumbs/%2e%2e/labels.json"):
            assert c.get(path).status_code == 404

    def test_thumbnails_show_the_upright_pixels_of_heic_and_turned_photos(self, scene, tmp_path):
        """A HEIC photo (which OpenCV cannot read) and one stored turned (EXIF orientation 6):
        their thumbnails and previews are the upright photo scaled, as /images/ shows it."""
        import cv2
        from PIL import Image

        pillow_heif = pytest.importorskip("pillow_heif")
        d = tmp_path / "s"
        shutil.copytree(scene / "images", d / "images")
        upright = {n: cv2.imread(str(d / "images" / n)) for n in ("view02.jpg", "view04.jpg")}
        pillow_heif.from_pillow(Image.open(d / "images" / "view02.jpg")).save(str(d / "images" / "view02.heic"),
                                                                              quality=-1)  # lossless
        os.remove(d / "images" / "view02.jpg")
        exif = Image.Exif()
        exif[0x0112] = 6  # the viewer turns the stored picture back upright
        Image.open(d / "images" / "view04.jpg").transpose(Image.Transpose.ROTATE_90).save(
            d / "images" / "view04.jpg", quality=95, exif=exif.tobytes())
        c = create_app(open_scene(str(d)), preview_side=400).test_client()
        for name, truth in (("view02.heic", upright["view02.jpg"]), ("view04.jpg", upright["view04.jpg"])):
            for kind, size in (("thumbs", (256, 192)), ("previews", (400, 300))):
                r = c.get(f"/{kind}/{name}")
                assert r.status_code == 200, (kind, name, r.get_json())
                shown = cv2.imdecode(np.frombuffer(r.data, np.uint8), cv2.IMREAD_COLOR).astype(float)
                scaled = cv2.resize(truth, size, interpolation=cv2.INTER_AREA).astype(float)
                assert np.abs(shown - scaled).mean() < UPRIGHT_DIFF, (kind, name, np.abs(shown - scaled).mean())

    def test_other_hosts_are_refused(self, client):
        c, _ = client
        r = c.get("/api/scene", headers={"Host": "attacker.example:80"})
        assert r.status_code == 403

    def test_before_after_photos_are_served_by_name(self, tmp_path):
        from recon.photos.render import make_moving

        make_moving(str(tmp_path / "mv"), (320, 240), 2, 0)
        c = create_app(open_scene(str(tmp_path / "mv"))).test_client()
        names = [i["name"] for i in c.get("/api/scene").get_json()["images"]]
        assert names == ["before/cam1.jpg", "before/cam2.jpg", "after/cam1.jpg", "after/cam2.jpg"]
        assert c.get("/images/after/cam2.jpg").status_code == 200
        assert c.get("/images/after/../labels.json").status_code == 404
        assert c.get("/images/before").status_code == 404

    def test_bad_scene_is_a_recon_error(self, tmp_path):
        with pytest.raises(ReconError) as e:
            open_scene(str(tmp_path))
        assert e.value.reason == "missing_images"


def test_automatic_pairs_and_exclusions(report, scene, tmp_path):
    """The page's pair search is the pipeline's; a pair the user excludes is gone from the next search."""
    app = create_app(open_scene(str(scene), labels=str(tmp_path / "labels.json")))
    c = app.test_client()
    doc = json.loads((scene / "labels.json").read_text())
    pairs = _search(c, doc)
    assert len(pairs) >= 20
    # the scene has no manual pairs: the same pairs recon run started from (before the refinement
    # of the observations dropped the tracks whose patches do not match)
    n_found = report[0]["diagnostics"]["refinement"]["num_pairs"]
    assert len(pairs) == n_found
    assert report[0]["diagnostics"]["guided_pairs"]["first_round_pairs"] <= n_found
    p = pairs[0]
    assert len(p["A"]) >= 2 and len(p["B"]) >= 2
    again = _search(c, {**doc, "excluded_pairs": [{"A": p["A"], "B": p["B"]}]})
    kept = [q["tracks"] for q in again]
    removed = [q for q in pairs if q["tracks"] not in kept]
    assert p in removed and len(again) == len(pairs) - len(removed)

    def near(q, g):  # within 2 px of the excluded pair's point in an image both were seen in
        return any(np.linalg.norm(np.subtract(q[g][n], p[g][n])) <= 2.0 for n in set(q[g]) & set(p[g]))

    assert all(near(q, "A") and near(q, "B") for q in removed)  # only that pair (or its duplicate tracks)


def test_page_finds_the_vanishing_lines(tmp_path):
    """For the vanishing scenario the page's search returns the lines recon finds, per image and
    direction; put into labels.json they are drawn lines that validate and are enough to run."""
    from pathlib import Path

    from recon.photos.labels import parse_labels
    from recon.photos.vanishing import vanishing_observations

    src = Path(__file__).resolve().parents[1] / "sample_data" / "facade"
    shutil.copytree(src / "images", tmp_path / "facade" / "images")
    app = create_app(open_scene(str(tmp_path / "facade"), labels=str(tmp_path / "labels.json")))
    doc = json.loads((src / "labels.json").read_text())
    lines = _search(c := app.test_client(), doc, key="lines")
    assert sorted(lines) == sorted(e["name"] for e in doc["images"])
    for e in doc["images"]:
        assert len(lines[e["name"]]) == 3
        e["lines"] = lines[e["name"]]
    labels = parse_labels(doc)
    points, _ = vanishing_observations(labels, sorted(lines))  # refuses a direction seen in under two images
    assert np.isfinite(points[..., 0]).sum() >= 7
    assert c.get("/api/scene").status_code == 200


def _search(c, doc, timeout=JOB_TIMEOUT_MS / 1000, key="pairs", url="/api/pairs"):
    import time

    r = c.post(url, json=doc)
    assert r.status_code == 202
    job = r.get_json()["job"]
    t = time.monotonic()
    while time.monotonic() - t < timeout:
        j = c.get(f"{url}/{job}").get_json()
        if j["state"] != "running":
            if key is None:
                return j
            assert j["state"] == "done", j["message"]
            return j[key]
        time.sleep(0.2)
    raise AssertionError(f"the job of {url} did not finish")


# ---- in a real browser ------------------------------------------------------------------------

def test_label_in_browser(browser, served, fresh_scene, tmp_path):
    """Draw both polygons, add one manual pair over two images, choose the scenario, save."""
    page, errors = open_page(browser, served(open_scene(str(fresh_scene))))
    a = [(150, 200), (350, 190), (360, 420), (160, 450)]
    b = [(450, 200), (650, 190), (660, 420), (460, 450)]
    page.click("#mode-A")
    for x, y in a:
        click_image(page, x, y)
    page.click("#mode-B")
    for x, y in b:
        click_image(page, x, y)
    # a vertex dragged: the last vertex of B moves to (470, 440)
    v = page.evaluate("recon.imageToClient(460, 450)")
    w = page.evaluate("recon.imageToClient(470, 440)")
    page.mouse.move(*v)
    page.mouse.down()
    page.mouse.move(*w, steps=5)
    page.mouse.up()
    b[-1] = (470, 440)
    page.click("#new-pair")
    click_image(page, 250, 300)
    page.click("#mode-pairB")
    click_image(page, 550, 300)
    page.click("#save")  # refused on the page: the pair is in one image only
    page.wait_for_function("document.getElementById('status').className === 'error'")
    assert "two or more" in page.inner_text("#status")
    assert not (fresh_scene / "labels.json").exists()
    page.click("nav#images button[data-index='1']")
    page.click("#mode-pairA")
    click_image(page, 260, 310)
    page.click("#mode-pairB")
    click_image(page, 560, 310)
    page.select_option("#scenario", "similar")
    page.screenshot(path=str(tmp_path / "label.png"))
    page.click("#save")
    page.wait_for_function("document.getElementById('status').className === 'ok'")
    assert errors == []

    labels = load_labels(str(fresh_scene / "labels.json"), SIZES)
    assert labels.scenario == "similar"
    assert list(labels.polygons) == ["view01.jpg"]
    assert np.abs(labels.polygons["view01.jpg"]["A"] - np.array(a)).max() < CLICK_TOL_PX
    assert np.abs(labels.polygons["view01.jpg"]["B"] - np.array(b)).max() < CLICK_TOL_PX
    (pa, pb), = labels.pairs
    assert sorted(pa) == sorted(pb) == ["view01.jpg", "view02.jpg"]
    assert np.abs(pa["view01.jpg"] - [250, 300]).max() < CLICK_TOL_PX
    assert np.abs(pb["view02.jpg"] - [560, 310]).max() < CLICK_TOL_PX
    assert (tmp_path / "label.png").stat().st_size > 10_000


def test_review_automatic_pairs_in_browser(browser, served, report, scene, tmp_path):
    """Find pairs on the page, remove one by clicking its line, save: it is excluded."""
    shutil.copy(scene / "labels.json", tmp_path / "labels.json")
    page, errors = open_page(browser, served(open_scene(str(scene), labels=str(tmp_path / "labels.json"))))
    page.click("#find-pairs")
    page.wait_for_function("recon.state.auto.length > 0", timeout=JOB_TIMEOUT_MS)
    # the midpoint of the first pair's line in an image that shows both of its ends
    i, mid = page.evaluate("""() => {
        const S = recon.state;
        for (const [i, im] of S.images.entries()) for (const p of S.auto) {
            const a = p.A[im.name], b = p.B[im.name];
            if (a && b) return [i, [(a[0] + b[0]) / 2, (a[1] + b[1]) / 2]];
        }
    }""")
    page.click(f"nav#images button[data-index='{i}']")
    page.click("#mode-prune")
    click_image(page, *mid)
    assert page.evaluate("recon.state.excluded.length") == 1
    page.screenshot(path=str(tmp_path / "pairs.png"))
    page.click("#save")
    page.wait_for_function("document.getElementById('status').className === 'ok'")
    assert errors == []
    saved = json.loads((tmp_path / "labels.json").read_text())
    assert len(saved["excluded_pairs"]) == 1
    assert load_labels(str(tmp_path / "labels.json")).excluded


def test_report_html_in_browser(browser, report, tmp_path):
    """report.html opens offline with the K table and a 3-D view that plotly drew."""
    _, out = report
    page = browser.new_page(viewport={"width": 1300, "height": 1000})
    blocked = []
    page.route("http*://**", lambda route: (blocked.append(route.request.url), route.abort()))
    page.goto((out / "report.html").as_uri())
    page.wait_for_selector("#scene3d .main-svg", timeout=30_000)
    assert page.locator("#scene3d canvas").count() >= 1  # the WebGL scene plotly draws into
    assert blocked == []  # self-contained: nothing fetched from the network
    text = page.inner_text("body")
    K = json.loads((out / "report.json").read_text())["K"]
    assert f"{K[0][0]:.1f}" in text or f"{K[0][0]:.2f}" in text
    assert page.locator("table").count() >= 3
    page.screenshot(path=str(tmp_path / "report.png"), full_page=False)
    assert (tmp_path / "report.png").stat().st_size > 10_000


def test_draw_vanishing_lines_in_browser(browser, served, tmp_path):
    """Lines per direction are drawn with two clicks each, kept on load and saved as `lines`."""
    from recon.photos.render import make_vanishing

    d = tmp_path / "building"
    make_vanishing(str(d), (800, 600), 3, 0)
    kept = json.loads((d / "labels.json").read_text())
    page, errors = open_page(browser, served(open_scene(str(d))))
    assert page.evaluate("Object.keys(recon.state.lines).length") == 3  # loaded from labels.json
    page.click("#mode-line1")
    page.evaluate("recon.state.lines['view01.jpg'][1] = []")  # redraw direction 2 by hand
    segs = [(100, 500, 300, 450), (120, 550, 330, 520)]
    for x1, y1, x2, y2 in segs:
        click_image(page, x1, y1)
        click_image(page, x2, y2)
    page.screenshot(path=str(tmp_path / "lines.png"))
    page.click("#save")
    page.wait_for_function("document.getElementById('status').className === 'ok'")
    assert errors == []
    saved = json.loads((d / "labels.json").read_text())
    lines = saved["images"][0]["lines"]
    assert np.abs(np.array(lines[1]) - np.array(segs)).max() < CLICK_TOL_PX
    assert lines[0] == kept["images"][0]["lines"][0]  # the other directions untouched
    assert saved["images"][2]["lines"] == kept["images"][2]["lines"]
    assert load_labels(str(d / "labels.json")).lines["view01.jpg"][1].shape == (2, 4)


def test_pair_search_follows_the_scenario(tmp_path):
    """moving: A in the before photos, B in the after ones; vanishing: lines, not pairs."""
    from recon.photos.render import make_moving, make_vanishing

    make_moving(str(tmp_path / "mv"), (640, 480), 2, 0)
    c = create_app(open_scene(str(tmp_path / "mv"))).test_client()
    pairs = _search(c, json.loads((tmp_path / "mv" / "labels.json").read_text()))
    assert pairs and all(all(n.startswith("before/") for n in p["A"]) for p in pairs)
    assert all(all(n.startswith("after/") for n in p["B"]) for p in pairs)
    # vanishing: the search looks for lines, not pairs; on a 320×240 box with a random print
    # (no edges along the directions but its own) it says it found too few and what to do
    make_vanishing(str(tmp_path / "b"), (320, 240), 2, 0)
    c = create_app(open_scene(str(tmp_path / "b"))).test_client()
    j = _search(c, json.loads((tmp_path / "b" / "labels.json").read_text()), key=None)
    assert j["state"] == "error" and "Draw the lines" in j["message"] and not j.get("pairs")


def test_outline_proposal_for_photos_without_one(tmp_path):
    """moving: the server proposes the moved object's outline for the after photos the labels
    leave without polygon B, inside the image and on the object (the proposal's centroid lies in
    the rendered outline); for another scenario the request is refused."""
    from recon.photos.pairs import inside
    from recon.photos.render import make_moving

    make_moving(str(tmp_path / "mv"), (640, 480), 2, 0)
    c = create_app(open_scene(str(tmp_path / "mv"))).test_client()
    doc = json.loads((tmp_path / "mv" / "labels.json").read_text())
    truth = {e["name"]: np.array(e["polygons"]["B"]) for e in doc["images"] if "B" in e["polygons"]}
    doc["images"] = [e for e in doc["images"] if e["name"].startswith("before/")]
    outlines = _search(c, doc, key="outlines", url="/api/outlines")
    assert sorted(outlines) == sorted(truth) and all(list(o) == ["B"] for o in outlines.values())
    for name, o in outlines.items():
        P = np.array(o["B"])
        assert np.all((P >= 0) & (P <= [640, 480])), name
        assert inside(truth[name], P.mean(axis=0, keepdims=True))[0], name
    r = c.post("/api/outlines", json={**doc, "scenario": "affine"})
    assert r.status_code == 400 and "moving" in r.get_json()["error"]


def test_page_find_lines_fills_the_three_directions(browser, served, tmp_path):
    """vanishing: the button reads Find lines; pressed, it fills Line 1/2/3 of every image with
    the lines recon finds (the facade sample, no lines drawn), which Save writes."""
    from pathlib import Path

    src = Path(__file__).resolve().parents[1] / "sample_data" / "facade"
    shutil.copytree(src / "images", tmp_path / "facade" / "images")
    shutil.copy(src / "labels.json", tmp_path / "facade" / "labels.json")
    page, errors = open_page(browser, served(open_scene(str(tmp_path / "facade"))))
    assert page.inner_text("#find-pairs") == "Find lines"
    page.click("#find-pairs")
    page.wait_for_function("document.getElementById('progress').className !== ''", timeout=JOB_TIMEOUT_MS)
    assert "Lines found" in page.inner_text("#progress")
    counts = page.evaluate("Object.values(recon.state.lines).map((l) => l.map((d) => d.length))")
    assert len(counts) == 3 and all(len(c) == 3 and sum(c) > 20 for c in counts)
    page.keyboard.press("Control+s")
    page.wait_for_function("document.getElementById('status').textContent.startsWith('Saved')")
    saved = load_labels(str(tmp_path / "facade" / "labels.json"))
    assert all(sum(len(d) for d in saved.lines[n]) > 20 for n in saved.lines) and len(saved.lines) == 3
    assert not errors
