# recon: `make demo` (set-up, then the main job on the sample data), `make test` (set-up, then the tests).
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= out

.PHONY: setup browser demo demo-moving demo-building demo-facade demo-mirror demo-sceaux simulate test test-slow bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install_system_deps.sh
	bash scripts/install_system_deps.sh
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $@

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

clean:
	rm -rf $(OUT) .pytest_cache
