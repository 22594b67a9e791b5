"""Issue 18: photo folders as people have them, workspaces that are replaced, shared, interrupted,
and every input checked before any work. Each case ends accepted, or refused with exit code 2
and one line, with the workspace holding its previous complete result or nothing.

All on copies of the rendered 800×600 block + box (:func:`tests.conftest.scene`), without
COLMAP's reference."""

import filecmp
import json
import os
import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from PIL import Image

from recon.cli import main
from recon.photos.colmap_db import read_features
from recon.photos.photoset import served_image

#: the rendered 800×600 scene's focal length must come out within this of the truth (as in
#: test_photos: the sideways photos must not cost accuracy)
FOCAL_REL_TOL = 0.01
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NAMES = [f"view0{k}.jpg" for k in range(1, 6)]


def _copy_scene(scene, tmp_path, name="s"):
    d = tmp_path / name
    shutil.copytree(scene / "images", d / "images")
    for f in ("labels.json", "ground_truth.json"):
        shutil.copy(scene / f, d / f)
    return d


def _copy_run(report, tmp_path, name="s"):
    """The session scene with its finished workspace: every stage is current."""
    d = _copy_scene(report[1].parent, tmp_path, name)
    shutil.copytree(report[1], d / "out")
    return d


def _last_line(capsys, *, alone: bool = False) -> str:
    """stderr's last line, after checking it is the only line recon itself said (no traceback)
    and, ``alone``, the only line at all (a refusal before any stage ran)."""
    err = [line for line in capsys.readouterr().err.splitlines() if line.strip()]
    assert not any("Traceback" in line for line in err)
    assert [line for line in err if line.startswith("recon:")] == err[-1:]
    assert not alone or len(err) == 1, err
    return err[-1]


def _database_names(d) -> list:
    import pycolmap

    with pycolmap.Database.open(str(d / "out" / ".work" / "database.db")) as db:
        return sorted(im.name for im in db.read_all_images())


def _temporaries(out) -> list:
    found = []
    for folder in (out, out / ".work", out / ".work" / "stamps"):
        found += [n for n in os.listdir(folder) if ".tmp" in n or n.endswith(".old")] if folder.exists() else []
    return found


def _relabel(d, old: str, new: str) -> None:
    text = (d / "labels.json").read_text().replace(f'"{old}"', f'"{new}"')
    (d / "labels.json").write_text(text)


# ---------------------------------------------------------------- photos


def test_phone_photos_stored_sideways_are_seen_upright(scene, tmp_path, capsys):
    """Two photos stored turned with EXIF orientation 6 and 8 (a phone held upright): the
    labels, drawn on the upright picture, the features and the exports all see the upright
    pixels, and the result is as accurate as with the photos stored upright."""
    d = _copy_scene(scene, tmp_path)
    for name, tag, stored in (("view02.jpg", 6, Image.Transpose.ROTATE_90), ("view04.jpg", 8, Image.Transpose.ROTATE_270)):
        path = d / "images" / name
        exif = Image.Exif()
        exif[0x0112] = tag  # the viewer turns the stored picture back upright
        Image.open(path).transpose(stored).save(path, quality=95, exif=exif.tobytes())
        assert Image.open(path).size == (600, 800)
    assert main(["run", str(d), "--no-colmap"]) == 0
    rep = json.loads((d / "out" / "report.json").read_text())
    assert rep["num_images_used"] == 5
    assert rep["ground_truth"]["recon"]["focal_rel_error"] < FOCAL_REL_TOL
    for name in ("view02.jpg", "view04.jpg"):
        upright = cv2.imread(str(d / "out" / ".work" / "photos" / name))
        assert upright.shape == (600, 800, 3)  # what COLMAP, the refinement and the colours read
        shown = cv2.imdecode(np.frombuffer(served_image(str(d / "images"), name), np.uint8), cv2.IMREAD_COLOR)
        assert np.array_equal(shown, upright)  # recon label shows the same pixels
    assert read_features(str(d / "out" / ".work" / "database.db"), NAMES).image_size == (800, 600)


def test_a_jpeg_with_a_video_after_its_end_marker_is_accepted(scene, tmp_path, capsys):
    """A Motion Photo (a phone's JPEG with a video appended) decodes completely: accepted, and
    the workspace holds the file itself."""
    d = _copy_scene(scene, tmp_path)
    path = d / "images" / "view03.jpg"
    rng = np.random.default_rng(0)
    path.write_bytes(path.read_bytes() + b"\x00\x00\x00\x18ftypmp42" + rng.bytes(64_000))
    assert main(["features", str(d)]) == 0
    assert filecmp.cmp(d / "out" / ".work" / "photos" / "view03.jpg", path, shallow=False)
    assert _database_names(d) == NAMES


def test_heic_png_and_tiff_photos_are_read(scene, tmp_path, capsys):
    """HEIC (pillow-heif), PNG and TIFF photos: read, and written for COLMAP as PNG where it
    cannot read them itself (HEIC, TIFF), under the names labels.json gives them."""
    pillow_heif = pytest.importorskip("pillow_heif")
    d = _copy_scene(scene, tmp_path)
    images = d / "images"
    for name, ext in (("view02.jpg", ".png"), ("view03.jpg", ".heic"), ("view04.jpg", ".tif")):
        new = name.replace(".jpg", ext)
        im = Image.open(images / name)
        if ext == ".heic":
            pillow_heif.from_pillow(im).save(str(images / new), quality=-1)  # lossless
        else:
            im.save(images / new)
        os.remove(images / name)
        _relabel(d, name, new)
    assert main(["features", str(d)]) == 0
    names = ["view01.jpg", "view02.png", "view03.heic", "view04.tif", "view05.jpg"]
    assert _database_names(d) == sorted(names)
    assert served_image(str(images), "view02.png") is None  # a PNG is used as it is
    for name in ("view03.heic", "view04.tif"):
        png = (d / "out" / ".work" / "photos" / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n"
        assert cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR).shape == (600, 800, 3)


def test_heic_without_pillow_heif_is_refused_saying_how_to_convert(scene, tmp_path, capsys, monkeypatch):
    import recon.photos.images as images
    import recon.photos.photoset as photoset

    d = _copy_scene(scene, tmp_path)
    shutil.copy(d / "images" / "view03.jpg", d / "images" / "view03.heic")  # the name decides here
    os.remove(d / "images" / "view03.jpg")
    _relabel(d, "view03.jpg", "view03.heic")
    monkeypatch.setattr(images, "_heif_support", lambda: False)
    monkeypatch.setattr(photoset, "_inspected", {})
    assert main(["run", str(d), "--no-colmap"]) == 2
    line = _last_line(capsys, alone=True)
    assert line.endswith("[unsupported_image]") and "view03.heic" in line and "heif-convert" in line
    assert not (d / "out").exists()


def test_subfolders_are_ignored_with_a_warning_and_colmap_does_not_read_them(scene, tmp_path, capsys):
    d = _copy_scene(scene, tmp_path)
    os.makedirs(d / "images" / "old")
    shutil.copy(d / "images" / "view01.jpg", d / "images" / "old" / "view01.jpg")
    shutil.copy(d / "images" / "view02.jpg", d / "images" / "old" / "spare.jpg")
    assert main(["features", str(d)]) == 0
    assert "photos: WARNING: images/old/ is ignored" in capsys.readouterr().err
    assert _database_names(d) == NAMES


def test_the_same_photo_twice_is_used_once_with_a_warning(scene, tmp_path, capsys):
    d = _copy_scene(scene, tmp_path)
    shutil.copy(d / "images" / "view02.jpg", d / "images" / "view02 (1).jpg")
    assert main(["features", str(d)]) == 0
    assert "view02 (1).jpg is the same file as view02.jpg: left out" in capsys.readouterr().err
    assert _database_names(d) == NAMES


def test_a_near_identical_second_shot_is_left_out_with_a_warning(scene, tmp_path, capsys):
    """view02 again, a pixel to the side, a little brighter and saved again (a second shot from
    the same place): its matches with view02 move by about 1.4 px, and it is left out; the
    result is that of the five distinct views."""
    d = _copy_scene(scene, tmp_path)
    img = cv2.imread(str(d / "images" / "view02.jpg")).astype(np.float32)
    again = cv2.warpAffine(img, np.float32([[1, 0, 1], [0, 1, 1]]), (800, 600), borderMode=cv2.BORDER_REPLICATE)
    cv2.imwrite(str(d / "images" / "view02b.jpg"), np.clip(again * 1.04, 0, 255).astype(np.uint8),
                [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert main(["run", str(d), "--no-colmap"]) == 0
    rep = json.loads((d / "out" / "report.json").read_text())
    assert rep["num_images_used"] == 5
    assert "view02b.jpg is a near-identical shot of view02.jpg (their matches barely move): left out." in rep["warnings"]
    assert rep["diagnostics"]["near_duplicates"] == {"view02b.jpg": "view02.jpg"}
    assert rep["ground_truth"]["recon"]["focal_rel_error"] < FOCAL_REL_TOL


# ---------------------------------------------------------------- workspaces


def test_files_replaced_by_older_ones_and_changed_options_redo_what_depends_on_them(report, tmp_path, capsys):
    """Freshness is by content: labels or a photo replaced by a file with an older modification
    time redo the stages made from them; so does every option that changes a stage's result."""
    d = _copy_run(report, tmp_path)
    past = os.path.getmtime(d / "out" / ".work" / "reconstruction.npz") - 3600
    labels = json.loads((d / "labels.json").read_text())
    labels["images"][0]["polygons"]["A"][0][0] += 0.5  # a vertex moved half a pixel
    (d / "labels.json").write_text(json.dumps(labels))
    os.utime(d / "labels.json", (past, past))
    assert main(["run", str(d), "--no-colmap"]) == 0
    err = capsys.readouterr().err
    assert "features: current, skipped" in err and "match: current, skipped" in err
    assert "reconstruct: current" not in err and "export: current" not in err
    # a photo replaced by an older file (the same picture, saved again): from the photos on
    photo = d / "images" / "view03.jpg"
    cv2.imwrite(str(photo), cv2.imread(str(photo)), [cv2.IMWRITE_JPEG_QUALITY, 90])
    os.utime(photo, (past, past))
    assert main(["match", str(d)]) == 0  # its input, the features, did not change yet
    assert "match: current, skipped" in capsys.readouterr().err
    assert main(["features", str(d)]) == 0
    assert "features: COLMAP SIFT" in capsys.readouterr().err
    assert main(["features", str(d), "--camera-model", "SIMPLE_PINHOLE"]) == 0  # another camera model
    assert "features: COLMAP SIFT" in capsys.readouterr().err
    assert main(["match", str(d), "--camera-model", "SIMPLE_PINHOLE"]) == 0
    assert "match: exhaustive, verified" in capsys.readouterr().err
    for option in (["--camera-model", "SIMPLE_PINHOLE"], ["--camera-model", "SIMPLE_PINHOLE", "--accept-implausible"]):
        assert main(["reconstruct", str(d), *option]) == 0
        assert "reconstruct: current" not in capsys.readouterr().err
    assert main(["reconstruct", str(d), "--camera-model", "SIMPLE_PINHOLE", "--accept-implausible"]) == 0
    assert "reconstruct: current, skipped" in capsys.readouterr().err


def test_a_second_run_on_the_same_output_folder_refuses_while_the_first_works(report, tmp_path, capsys):
    d = _copy_run(report, tmp_path)
    before = (d / "out" / "report.json").read_bytes()
    holder = subprocess.Popen(
        [sys.executable, "-c", "import sys, time\nfrom recon.photos.workspace import Workspace, locked\n"
         "ws = Workspace(image_dir=sys.argv[1], labels_path=sys.argv[2], out=sys.argv[3])\n"
         "with locked(ws):\n    print('held', flush=True)\n    time.sleep(600)\n",
         str(d / "images"), str(d / "labels.json"), str(d / "out")],
        stdout=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=ROOT))
    try:
        assert holder.stdout.readline().strip() == "held"
        assert main(["run", str(d), "--no-colmap", "--force"]) == 2
        line = _last_line(capsys)
        assert line == (f"recon: error: Another recon (process {holder.pid}) is working in {d / 'out'}; wait for it "
                        "to finish, or give another --out. [workspace_busy]")
        assert (d / "out" / "report.json").read_bytes() == before
    finally:
        holder.kill()
        holder.wait()
    assert main(["run", str(d), "--no-colmap"]) == 0  # the lock dies with its holder


@pytest.mark.parametrize("signum, code, word", [(signal.SIGINT, 130, "interrupted (Ctrl-C)"),
                                                (signal.SIGTERM, 143, "terminated (SIGTERM)")])
def test_a_signal_while_colmap_works_stops_it_cleanly(report, tmp_path, signum, code, word):
    """Ctrl-C or SIGTERM while COLMAP extracts features (C++ in a child process): one line, exit
    130 / 143, COLMAP's process gone, no temporary file, the previous result intact."""
    psutil = pytest.importorskip("psutil")
    d = _copy_run(report, tmp_path)
    out = d / "out"
    kept = {p: p.read_bytes() for p in (out / "report.json", out / "points.ply", out / ".work" / "database.db")}
    run = subprocess.Popen([sys.executable, "-m", "recon.cli", "run", str(d), "--no-colmap", "--force"],
                           stderr=subprocess.PIPE, text=True, env=dict(os.environ, PYTHONPATH=ROOT))
    lines = []
    while not lines or "features: COLMAP SIFT" not in lines[-1]:
        lines.append(run.stderr.readline())
        assert lines[-1], f"the run ended before its features: {lines}"
    parent = psutil.Process(run.pid)
    colmap = []
    while not colmap:  # the fork server's child: COLMAP's extraction
        colmap = [c for c in parent.children(recursive=True) if c.ppid() != run.pid]
        time.sleep(0.05)
    run.send_signal(signum)
    assert run.wait(timeout=120) == code
    rest = [line for line in run.stderr.read().splitlines() if line.strip()]
    assert rest == [f"recon: {word}; the output folder keeps its last complete result"]
    _, alive = psutil.wait_procs(colmap, timeout=30)
    assert not alive
    assert not _temporaries(out)
    assert all(p.read_bytes() == b for p, b in kept.items())


def test_the_process_exits_with_the_code_it_chose(report, tmp_path):
    """A finished run and a refusal end with 0 and 2 in a process of their own, and Open3D is
    never imported: the PLY is written without it (its import thread could crash the exit)."""
    d = _copy_run(report, tmp_path)
    code = ("import sys\nfrom recon.cli import main\nrc = main(sys.argv[1:])\n"
            "print('open3d' in sys.modules)\nsys.exit(rc)\n")
    env = dict(os.environ, PYTHONPATH=ROOT)
    done = subprocess.run([sys.executable, "-c", code, "run", str(d), "--no-colmap"], capture_output=True, text=True,
                          env=env)
    assert done.returncode == 0 and done.stdout.splitlines()[-1] == "False"
    (d / "labels.json").write_text("{}")
    refused = subprocess.run([sys.executable, "-m", "recon.cli", "run", str(d), "--no-colmap"], capture_output=True,
                             text=True, env=env)
    assert refused.returncode == 2 and refused.stderr.strip().endswith("[bad_labels]")


def test_the_ply_opens_in_open3d(tmp_path):
    import open3d as o3d

    from recon.photos.export import write_ply

    rng = np.random.default_rng(0)
    points, colors = rng.normal(size=(50, 3)), rng.integers(0, 256, (50, 3)).astype(np.uint8)
    write_ply(str(tmp_path / "p.ply"), points, colors)
    pcd = o3d.io.read_point_cloud(str(tmp_path / "p.ply"))
    assert np.array_equal(np.asarray(pcd.points), points)  # doubles: exact
    assert np.array_equal(np.round(np.asarray(pcd.colors) * 255).astype(np.uint8), colors)


# ---------------------------------------------------------------- inputs checked up front


def _labels_edit(fn):
    def edit(d, tmp_path):
        labels = json.loads((d / "labels.json").read_text())
        fn(labels)
        (d / "labels.json").write_text(json.dumps(labels))
        return []

    return edit


def _write(name, data: bytes):
    def edit(d, tmp_path):
        (d / name).write_bytes(data)
        return []

    return edit


def _args(*args):
    def edit(d, tmp_path):
        return [a.format(tmp=tmp_path, d=d) for a in args]

    return edit


def _out_is_a_file(d, tmp_path):
    (tmp_path / "a_file").write_text("")
    return ["--out", str(tmp_path / "a_file")]


def _labels_folder(d, tmp_path):
    os.makedirs(tmp_path / "labels_folder")
    return ["--labels", str(tmp_path / "labels_folder")]


BAD_INPUTS = {
    "labels not UTF-8": (_write("labels.json", '{"version": 1, "scenario": "affine é"}'.encode("latin-1")),
                         "bad_labels", "is not UTF-8 text"),
    "labels a folder": (_labels_folder, "bad_labels", "is a folder, not a labels file"),
    "schema error": (_labels_edit(lambda L: L["images"][1].__setitem__("polygons", {"C": [[1, 1], [9, 1], [9, 9]]})),
                     "bad_labels", "labels.json at images/1/polygons"),
    "NaN vertex": (_labels_edit(lambda L: L["images"][0]["polygons"]["A"][1].__setitem__(0, float("nan"))),
                   "bad_labels", "polygon A in view01.jpg has a coordinate that is not a number"),
    "vertex outside": (_labels_edit(lambda L: L["images"][2]["polygons"]["B"][0].__setitem__(1, 900.0)),
                       "bad_labels", "polygon B in view03.jpg has a point outside the 800×600 image"),
    "click outside": (_labels_edit(lambda L: L.__setitem__("pairs", [{"A": {"view01.jpg": [5, 5], "view02.jpg": [5, 5]},
                                                                      "B": {"view01.jpg": [5, 5], "view02.jpg": [-3, 5]}}])),
                      "bad_labels", "the B click of pairs 0 in view02.jpg has a point outside"),
    "click on a missing image": (_labels_edit(lambda L: L.__setitem__(
        "pairs", [{"A": {"view01.jpg": [5, 5], "view09.jpg": [5, 5]}, "B": {"view01.jpg": [9, 9], "view02.jpg": [9, 9]}}])),
        "bad_labels", "is on image 'view09.jpg' (pairs/0/A/view09.jpg), which is not in images/"),
    "unknown camera model": (_args("--camera-model", "PINHOLE_DELUXE"), "bad_argument",
                             "--camera-model 'PINHOLE_DELUXE' is not a COLMAP camera model"),
    "out a file": (_out_is_a_file, "bad_output", "is a file; give a folder"),
    "out not writable": (_args("--out", "/sys/recon-out"), "bad_output", "cannot be written"),
    "image does not decode": (_write("images/view04.jpg", b"\xff\xd8\xff\xe0 not really"), "bad_image", "view04.jpg"),
}


@pytest.mark.parametrize("case", list(BAD_INPUTS))
def test_each_bad_input_is_refused_before_any_work(scene, tmp_path, capsys, case):
    edit, reason, words = BAD_INPUTS[case]
    d = _copy_scene(scene, tmp_path)
    extra = edit(d, tmp_path)
    assert main(["run", str(d), "--no-colmap", *extra]) == 2
    line = _last_line(capsys, alone=True)
    assert line.startswith("recon: error: ") and line.endswith(f"[{reason}]") and words in line, line
    assert not (d / "out").exists()


def test_all_problems_are_reported_at_once(scene, tmp_path, capsys):
    d = _copy_scene(scene, tmp_path)
    _write("images/view04.jpg", b"")(d, tmp_path)
    img = cv2.imread(str(d / "images" / "view05.jpg"))
    cv2.imwrite(str(d / "images" / "view05.jpg"), cv2.resize(img, (400, 300)))
    _labels_edit(lambda L: L["images"][0]["polygons"]["A"][1].__setitem__(0, float("nan")))(d, tmp_path)
    assert main(["run", str(d), "--no-colmap", "--camera-model", "NOPE", "--principal-point", "900,10"]) == 2
    line = _last_line(capsys, alone=True)
    assert line.startswith("recon: error: 5 problems, fix them all before running: (1) view04.jpg")
    for words in ("view04.jpg cannot be read as an image", "view05.jpg is 400×300", "polygon A in view01.jpg",
                  "--camera-model 'NOPE'", "--principal-point '900,10'"):
        assert words in line
    assert line.endswith("[bad_inputs]") and not (d / "out").exists()
