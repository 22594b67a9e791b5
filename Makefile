# recon: `make demo` (set-up, then the main job on the sample data), `make test` (set-up, then the tests).
VENV ?= .venv
PY := $(VENV)/bin/python
OUT ?= out

.PHONY: setup demo test test-slow bench clean

setup: $(VENV)/.installed

$(VENV)/.installed: pyproject.toml scripts/install_system_deps.sh
	bash scripts/install_system_deps.sh
	test -x $(PY) || python3 -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -e ".[test]"
	touch $@

demo: setup
	$(VENV)/bin/recon simulate --json $(OUT)/demo/simulation.json --plots $(OUT)/demo
	@echo "Results: $(OUT)/demo/simulation.json and the plots in $(OUT)/demo/"

test: setup
	$(PY) -m pytest -q

test-slow: setup
	$(PY) -m pytest -q -m slow

bench: setup
	$(PY) scripts/bench_simulation.py
	$(PY) scripts/bench_speed.py
	$(PY) scripts/bench_homography.py

clean:
	rm -rf $(OUT) .pytest_cache
