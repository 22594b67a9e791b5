"""Render the bundled sample scenes (see recon.photos.render) into sample_data/.

block_box/ (``affine``: a block and a stretched box, --views photos) and moving_block/
(``moving``: two fixed cameras, the block before and after a rigid motion, in
images/before/ and images/after/) mirror_block/ (``mirror``: a block and its image in a plane mirror, five views) and building/ (``vanishing``: a box seen corner-on, its edges
drawn per direction, three views) and facade/ (``vanishing`` too, the box's walls with
windows, no lines drawn: recon finds them). Each gets images, labels.json (polygons as a user would
draw them) and ground_truth.json (K, distortion, poses, object corners, the map between them).

    python scripts/make_sample_data.py [--out sample_data] [--size 1600x1200] [--views 5]
"""

import argparse
import os

from recon.photos.render import make_block_box, make_mirror, make_moving, make_vanishing


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="sample_data")
    ap.add_argument("--size", default="1600x1200", help="WIDTHxHEIGHT (default 1600x1200)")
    ap.add_argument("--views", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--k1", type=float, default=-0.06, help="radial distortion (default -0.06)")
    a = ap.parse_args()
    W, H = (int(v) for v in a.size.lower().split("x"))
    out = os.path.join(a.out, "block_box")
    make_block_box(out, (W, H), a.views, a.seed, k1=a.k1)
    print(f"wrote {out}")
    out = os.path.join(a.out, "moving_block")
    make_moving(out, (W, H), 2, a.seed, k1=a.k1)
    print(f"wrote {out}")
    out = os.path.join(a.out, "mirror_block")
    make_mirror(out, (W, H), 5, a.seed, k1=a.k1)
    print(f"wrote {out}")
    out = os.path.join(a.out, "building")
    make_vanishing(out, (W, H), 3, a.seed, k1=a.k1)
    print(f"wrote {out}")
    out = os.path.join(a.out, "facade")
    make_vanishing(out, (W, H), 3, a.seed, facade=True, draw_lines=False, k1=a.k1)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
