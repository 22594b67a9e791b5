"""The engine needs numpy and scipy only: it imports and solves with the photo stack unavailable."""

import subprocess
import sys
import textwrap
from pathlib import Path

#: what only recon/photos/, recon/labeltool/ and recon/cli.py may use
PHOTO_STACK = ("cv2", "pycolmap", "open3d", "plotly", "flask")
#: the face over the engine among recon/*.py (the rest is the engine, and the simulation)
FACES = {"cli"}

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


def _recon_imports() -> dict[str, set[str]]:
    """Module -> the recon modules it imports, at the top or inside a function, from the source."""
    import ast

    root = Path(__file__).resolve().parents[1] / "recon"
    graph = {}
    for path in root.rglob("*.py"):
        parts = path.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        package = name if parts[-1] == "__init__" else name.rsplit(".", 1)[0]
        out = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                    base = ".".join(anchor + ([base] if base else []))
                targets = [base] + [f"{base}.{a.name}" for a in node.names]
            elif isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            else:
                continue
            out |= {t for t in targets if t.startswith("recon") and (root.parent / Path(*t.split("."))).with_suffix(".py").exists()}
        graph[name] = out - {name}
    return graph


def test_imports_run_downhill_without_a_circle():
    graph = _recon_imports()
    assert "recon.lm" in graph and "recon.photos.pipeline" in graph  # the walk found the package
    faces = ("recon.photos", "recon.labeltool", "recon.cli")
    engine = [m for m in graph if not m.startswith(faces)]
    uphill = {m: sorted(t for t in graph[m] if t.startswith(faces)) for m in engine}
    assert not {m: t for m, t in uphill.items() if t}, "the engine imports the pipeline"
    done, path = set(), []

    def visit(m):  # depth-first; a module met again on the current path closes a circle
        assert m not in path, f"import circle: {' -> '.join(path[path.index(m):] + [m])}"
        if m in done:
            return
        path.append(m)
        for t in sorted(graph[m]):
            visit(t)
        path.pop()
        done.add(m)

    for m in sorted(graph):
        visit(m)
