# recon: `make demo` (set-up, then the main job on the sample data), `make test` (set-up, then the tests).
VENV ?= .venv
LATEST ?= .venv-latest
UV_VERSION := 0.13.15
LOCK_PYTHON := 3.11
PY := $(VENV)/bin/python
OUT ?= out

.PHONY: setup lock test-latest browser demo demo-moving demo-building demo-facade demo-mirror demo-sceaux simulate test test-slow bench clean

setup: $(VENV)/.installed

# The venv holds exactly requirements.lock (uv pip sync adds, upgrades and removes), then recon
# itself (editable, no dependencies of its own choosing). Redone only when the lock, pyproject.toml
# or the system packages' script changed.
$(VENV)/.installed: requirements.lock pyproject.toml scripts/install_system_deps.sh
	bash scripts/install_system_deps.sh
	test -x $(PY) || python3 -m venv $(VENV)
	test -x $(VENV)/bin/uv && $(VENV)/bin/uv --version | grep -q " $(UV_VERSION)" || $(PY) -m pip install -q uv==$(UV_VERSION)
	$(VENV)/bin/uv pip sync -q --python $(PY) requirements.lock
	$(VENV)/bin/uv pip install -q --python $(PY) --no-deps -e .
	touch $@

# requirements.lock: every direct and transitive dependency of recon and its tests at one exact
# version (with hashes), for CPython 3.11 on Linux x86_64 (this kind of machine: Debian 12), resolved by uv from pyproject.toml's ranges.
lock:
	test -x $(PY) || python3 -m venv $(VENV)
	test -x $(VENV)/bin/uv || $(PY) -m pip install -q uv==$(UV_VERSION)
	$(VENV)/bin/uv pip compile pyproject.toml --extra test --python-version $(LOCK_PYTHON) \
		--generate-hashes --upgrade -q -o requirements.lock
	@echo "requirements.lock written; commit it with pyproject.toml"

# The newest versions pyproject.toml allows, in a venv of their own, then the fast tests: how
# drift in numpy, scipy, OpenCV, pycolmap ... shows up before users meet it.
test-latest: browser
	bash scripts/install_system_deps.sh
	test -x $(LATEST)/bin/python || python3 -m venv $(LATEST)
	test -x $(LATEST)/bin/uv || $(LATEST)/bin/python -m pip install -q uv==$(UV_VERSION)
	$(LATEST)/bin/uv pip install -q --python $(LATEST)/bin/python --upgrade --resolution highest -e ".[test]"
	$(LATEST)/bin/uv pip freeze --python $(LATEST)/bin/python | grep -i -E "^(numpy|scipy|pycolmap|opencv|open3d|pytest)"
	$(LATEST)/bin/python -m pytest -q

demo: setup
	$(VENV)/bin/recon run sample_data/block_box --out $(OUT)/demo
	@echo "Results: $(OUT)/demo/ (points.ply, model/, model_text/, colmap/, report.json, report.html: open it in a browser)"

demo-moving: setup
	$(VENV)/bin/recon run sample_data/moving_block --out $(OUT)/demo-moving

demo-building: setup
	$(VENV)/bin/recon run sample_data/building --out $(OUT)/demo-building

demo-facade: setup
	$(VENV)/bin/recon run sample_data/facade --out $(OUT)/demo-facade

demo-mirror: setup
	$(VENV)/bin/recon run sample_data/mirror_block --out $(OUT)/demo-mirror

# the real Sceaux photos (not in the repo: $(REAL)/sceaux_castle) with the shipped labels
REAL ?= $(or $(RECON_REAL_DATA),../shared/data/real)
demo-sceaux: setup
	$(VENV)/bin/recon run --images $(REAL)/sceaux_castle/images --labels tests/data/sceaux_castle/labels.json \
		--intrinsics square_pixels --out $(OUT)/demo-sceaux

simulate: setup
	$(VENV)/bin/recon simulate --json $(OUT)/simulate/simulation.json --plots $(OUT)/simulate

# Debian's chromium for the browser tests of `recon label` and report.html
browser:
	bash scripts/install_system_deps.sh --browser

test: setup browser
	$(PY) -m pytest -q

test-slow: setup browser
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) scripts/bench_simulation.py
	$(PY) scripts/bench_speed.py
	$(PY) scripts/bench_homography.py
	$(PY) scripts/bench_photos.py
	$(PY) scripts/bench_real.py
	$(PY) scripts/bench_memory.py

clean:
	rm -rf $(OUT) .pytest_cache
