"""Peak memory of recon on a folder of large photos: are they decoded when needed, not all kept?

Makes ``--photos`` (50) synthetic photos of ``--size`` (6000×4000, 24 MP; JPEG of a smooth
random texture, every tenth one stored sideways with EXIF orientation 6, as phones store a
portrait photo) under ``--work`` (/tmp/recon-bench-memory), then measures the peak memory of
each part of ``recon run`` that holds photos, in a process of its own, as the sum of the
proportional set sizes (PSS: shared pages counted once) of the process and its children,
sampled every 0.1 s:

- ``recon photos``: every photo listed, hashed and decoded (the check before any work), the
  sideways ones written upright into the workspace;
- ``recon features``: COLMAP's SIFT on every photo (its threads chosen by recon, each within
  memory; a photo over 3200 px without the upsampled first octave);
- the reconstruct stage's photo work, on every photo: the 8-bit grey images the patch
  alignment holds (``refined_inputs``), then the colours of 200 000 points read one photo at a
  time (the export's ``point_colors`` and the page's images through ``LazyImages``).

Prints a Markdown table (phase, peak MB, seconds) and keeps it in ``--out``/memory.md. Photos
this large do not make a scene recon can solve (the texture has no objects A and B), so the
stages are measured one by one: a run holds one stage's memory at a time.

    python scripts/bench_memory.py [--photos 50] [--size 6000x4000] [--out out/bench] [--skip-features]
"""

import argparse
import json
import os
import subprocess
import sys
import threading
import time

import numpy as np

from benchlib import emit_table

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def make_photos(folder: str, count: int, size: tuple[int, int], seed: int = 0) -> None:
    """``count`` JPEGs of ``size`` (width, height): a smooth random texture, every tenth stored
    turned a quarter with EXIF orientation 6; and a labels.json outlining two regions."""
    import cv2
    from PIL import Image

    rng = np.random.default_rng(seed)
    w, h = size
    images = os.path.join(folder, "images")
    os.makedirs(images, exist_ok=True)
    entries = []
    for k in range(count):
        name = f"photo{k:03d}.jpg"
        path = os.path.join(images, name)
        entries.append({"name": name, "polygons": {"A": [[100, 100], [w // 2 - 100, 100], [w // 2 - 100, h - 100]],
                                                   "B": [[w // 2 + 100, 100], [w - 100, 100], [w - 100, h - 100]]}})
        if os.path.exists(path):
            continue
        small = rng.integers(0, 256, (h // 16, w // 16, 3), dtype=np.uint8)
        img = cv2.GaussianBlur(cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC), (0, 0), 2.0)
        if k % 10 == 9:  # stored sideways: the upright photo is w×h
            exif = Image.Exif()
            exif[0x0112] = 6
            Image.fromarray(img[:, :, ::-1]).transpose(Image.Transpose.ROTATE_90).save(path, quality=90,
                                                                                        exif=exif.tobytes())
        else:
            cv2.imwrite(path, img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    with open(os.path.join(folder, "labels.json"), "w") as f:
        json.dump({"version": 1, "scenario": "affine", "images": entries}, f)


def peak_memory(argv: list[str]) -> tuple[float, float, int]:
    """Run ``argv``; (peak PSS of it and its children in bytes, seconds, exit code)."""
    import psutil

    t = time.perf_counter()
    proc = subprocess.Popen(argv, env=dict(os.environ, PYTHONPATH=ROOT), stdout=subprocess.DEVNULL)
    peak = [0.0]
    done = threading.Event()

    def sample():
        root = psutil.Process(proc.pid)
        while not done.is_set():
            total = 0.0
            try:
                for p in [root, *root.children(recursive=True)]:
                    try:
                        total += p.memory_full_info().pss
                    except (psutil.NoSuchProcess, psutil.AccessDenied):
                        pass
            except psutil.NoSuchProcess:
                break
            peak[0] = max(peak[0], total)
            done.wait(0.1)

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    code = proc.wait()
    done.set()
    sampler.join()
    return peak[0], time.perf_counter() - t, code


#: the reconstruct stage's and the export's photo work, on every photo of the workspace
PHOTO_WORK = """
import sys, cv2, numpy as np
from recon.photos.export import point_colors
from recon.photos.images import LazyImages
from recon.photos.photoset import read_manifest
out = sys.argv[1]
photos = read_manifest(out + "/.work/photos.json")
names, (w, h) = photos["names"], photos["size"]
grey = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY) for im in LazyImages(out + "/.work/photos", names)]
rng = np.random.default_rng(0)
obs = np.stack([rng.uniform([0, 0], [w - 1, h - 1], (200_000, 2)) for _ in names])
del grey
colors = point_colors(LazyImages(out + "/.work/photos", names), obs)
print(colors.shape)
"""


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--photos", type=int, default=50)
    p.add_argument("--size", default="6000x4000", help="WIDTHxHEIGHT of the photos (default 6000x4000)")
    p.add_argument("--work", default="/tmp/recon-bench-memory", help="where the photos and the workspace go")
    p.add_argument("--out", default="out/bench", help="where memory.md goes")
    p.add_argument("--skip-features", action="store_true", help="leave COLMAP's extraction out (minutes of SIFT)")
    args = p.parse_args()
    w, h = (int(v) for v in args.size.lower().split("x"))
    scene = os.path.join(args.work, f"{args.photos}x{w}x{h}")
    make_photos(scene, args.photos, (w, h))
    out = os.path.join(scene, "out")
    recon = [sys.executable, "-m", "recon.cli"]
    phases = [("`recon photos`: list, hash, decode (check), write upright", recon + ["photos", scene, "--force"])]
    if not args.skip_features:
        phases.append(("`recon features`: COLMAP SIFT", recon + ["features", scene, "--force"]))
    phases.append(("reconstruct/export photo work: 8-bit greys of all, colours one at a time",
                   [sys.executable, "-c", PHOTO_WORK, out]))
    rows = [f"| {args.photos} photos of {w}×{h} ({w * h / 1e6:.0f} MP) | peak memory (PSS, MB) | seconds |",
            "|---|---|---|"]
    for label, argv in phases:
        peak, seconds, code = peak_memory(argv)
        if code:
            raise SystemExit(f"{label} failed (exit code {code})")
        rows.append(f"| {label} | {peak / 1e6:.0f} | {seconds:.0f} |")
    emit_table(rows, args.out, "memory.md")


if __name__ == "__main__":
    main()
