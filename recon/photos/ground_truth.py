"""Ground truth of public benchmark photo sets in recon's ``ground_truth.json`` layout.

``recon run`` compares its result with a ``ground_truth.json`` beside labels.json:
``{"K": (3, 3), "distortion": {"k1": ...}, "cameras": [{"name", "cam_from_world_R" (3, 3),
"cam_from_world_t" (3,)}]}``. Strecha et al.'s data sets (CVPR 2008; Herz-Jesu-P8 and the
others) give each photo a ``cameras/NAME.camera`` file instead: K (3 lines), the radial
distortion (1 line), R (3 lines, world from camera: its columns are the camera's axes in the
world), the camera centre C (1 line) and the image size; the camera is K [Rᵀ | -Rᵀ C].
"""

from __future__ import annotations

import os

import numpy as np

from ..errors import ReconError


def strecha_ground_truth(data_dir: str, names: list[str]) -> dict:
    """``ground_truth.json`` (a dict) of the photos ``names`` (M,) from ``data_dir``/cameras/.
    Their distortion is given as k1 = 0: the benchmark's photos are undistorted (line 4 of every
    file is "0 0 0")."""
    cams, K = [], None
    for name in names:
        path = os.path.join(data_dir, "cameras", name + ".camera")
        try:
            v = np.array(open(path).read().split()[:24], float)
        except (OSError, ValueError) as e:
            raise ReconError("bad_ground_truth", f"{path} cannot be read as a Strecha camera file ({e}).") from None
        K, R, C = v[:9].reshape(3, 3), v[12:21].reshape(3, 3), v[21:24]
        cams.append({"name": name, "cam_from_world_R": R.T.tolist(), "cam_from_world_t": (-R.T @ C).tolist()})
    return {"K": K.tolist(), "distortion": {"k1": 0.0}, "cameras": cams}
