"""The engine needs numpy and scipy only: it imports and solves with the photo stack unavailable."""

import subprocess
import sys
import textwrap
from pathlib import Path

#: what only recon.photos, recon.labeltool, recon/report.py and recon/cli.py may use
PHOTO_STACK = ("cv2", "pycolmap", "open3d", "plotly", "flask")
#: the faces over the engine (recon/*.py apart from these is the engine, plus the simulation)
FACES = {"cli", "report"}

_SCRIPT = """
import importlib, pathlib, sys

BLOCKED = {blocked!r}


class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"{{name}} is blocked: the engine must not need it")
        return None


sys.meta_path.insert(0, Block())
import numpy as np

import recon

for f in sorted(pathlib.Path(recon.__file__).parent.glob("*.py")):
    if f.stem not in {faces!r} | {{"__init__"}}:
        importlib.import_module(f"recon.{{f.stem}}")
from recon.simulate import make_scene

scene = make_scene("affine", rng=5)
noise = np.random.default_rng(0).normal(0.0, 0.5, scene.observations.shape)
res = recon.stratified_reconstruction(scene.observations + noise, scene.correspondences, rng=0)
std = res.diagnostics["metric"]["intrinsics_std"]
z = max(abs(res.K[0, 0] - scene.K[0, 0]) / std["fu"], abs(res.K[1, 1] - scene.K[1, 1]) / std["fv"])
loaded = sorted({{m.split(".")[0] for m in sys.modules}} & BLOCKED)
print(z, loaded)
"""


def test_engine_imports_and_solves_without_the_photo_stack():
    script = textwrap.dedent(_SCRIPT.format(blocked=set(PHOTO_STACK), faces=FACES))
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, cwd=root,
                         env={"PYTHONPATH": str(root), "PATH": ""}, timeout=300)
    assert out.returncode == 0, out.stderr
    z, loaded = out.stdout.split(maxsplit=1)
    assert loaded.strip() == "[]"
    assert float(z) < 4.0  # the focal lengths within 4 of their reported σ: it really solved
