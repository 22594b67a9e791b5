"""`recon label` in a real headless browser: the fixtures and the gestures the page tests share
(imported by tests/test_label*.py)."""

import os
import shutil
import threading

import numpy as np
import pytest

from recon.labeltool.server import serve

#: a click lands within one screen pixel of the requested image pixel: at the fitted zoom of an
#: 800×600 image in the test's viewport that is under 1 image pixel
CLICK_TOL_PX = 1.0
CHROMIUM = os.environ.get("RECON_CHROMIUM", "/usr/bin/chromium")
#: how long a test waits for a pair search or a run (COLMAP on a machine others share): a guard
#: against a hang, not a bound on their speed
JOB_TIMEOUT_MS = 600_000
VIEWPORT = {"width": 1400, "height": 900}
NAMES = [f"view0{k}.jpg" for k in range(1, 6)]
SIZES = {n: (800, 600) for n in NAMES}


@pytest.fixture
def fresh_scene(scene, tmp_path):
    """The rendered scene's images without labels.json."""
    d = tmp_path / "fresh"
    shutil.copytree(scene / "images", d / "images")
    return d


@pytest.fixture
def ran_scene(report, scene, tmp_path):
    """A copy of the rendered scene after `recon run` (images/, labels.json, out/ with every
    stage current: freshness is by content, and the workspace names no absolute path)."""
    d = tmp_path / "ran"
    shutil.copytree(scene, d)
    return d


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    if not os.path.exists(CHROMIUM):
        pytest.fail(f"{CHROMIUM} is missing: `make test` installs Debian's chromium (scripts/install_system_deps.sh --browser)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        yield b
        b.close()


@pytest.fixture
def served():
    """Start `recon label` on a free port for a scene; yields a function (scene, create_app's
    options) -> URL."""
    servers = []

    def start(scene_obj, **options):
        ready = threading.Event()
        box = {}

        def on_ready(url, server):
            box.update(url=url, server=server)
            ready.set()

        threading.Thread(target=serve, args=(scene_obj,), kwargs={"open_browser": False, "ready": on_ready, **options},
                         daemon=True).start()
        assert ready.wait(10)
        servers.append(box["server"])
        return box["url"]

    yield start
    for s in servers:
        s.shutdown()


def open_page(browser, url, viewport=None):
    """The page loaded and checked once; returns (page, the page errors seen)."""
    page = browser.new_page(viewport=viewport or VIEWPORT)
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url)
    page.wait_for_selector("body[data-ready='1']")
    settled(page)
    return page, errors


def resized(page):
    """Wait until the view has followed the canvas's new size (the page's resize observer)."""
    page.wait_for_function("""() => { const c = document.getElementById('canvas'), r = c.getBoundingClientRect();
        return c.dataset.size === `${Math.round(r.width)}x${Math.round(r.height)}`; }""")


def settled(page):
    """Wait until the server's answer on the document as it is now is shown (Run, tooltips)."""
    page.wait_for_function("!document.body.dataset.checking")


def click_image(page, x, y, shift=False, **kw):
    """A click on image pixel (x, y) of the image shown (with Shift held)."""
    cx, cy = page.evaluate(f"recon.imageToClient({x}, {y})")
    if shift:
        page.keyboard.down("Shift")
    page.mouse.click(cx, cy, **kw)
    if shift:
        page.keyboard.up("Shift")


def outline(page, group, vertices):
    """Polygon ``group`` drawn by clicking its vertices in its mode."""
    page.click(f"#mode-{group}")
    for x, y in vertices:
        click_image(page, x, y)


def status(page) -> tuple[str, str]:
    """The status line: (text, kind: '', ok, warn or error)."""
    return page.inner_text("#status"), page.get_attribute("#status", "class") or ""


def canvas_rgb(page, x, y) -> np.ndarray:
    """The colour (3,) the canvas shows at image pixel (x, y) of the image shown."""
    return np.array(page.evaluate("""([x, y]) => {
        const c = document.getElementById('canvas'), r = c.getBoundingClientRect(), d = window.devicePixelRatio || 1;
        const [cx, cy] = recon.imageToClient(x, y);
        return [...c.getContext('2d').getImageData(Math.floor((cx - r.left) * d), Math.floor((cy - r.top) * d), 1, 1).data].slice(0, 3);
    }""", [x, y]))


def hex_rgb(color: str) -> np.ndarray:
    return np.array([int(color[i:i + 2], 16) for i in (1, 3, 5)])
