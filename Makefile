# Set-up and tests. `make test` makes .venv itself on a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin
# The stamp of the test install (the dev and hardware extras). It is not $(BIN)/groundstation:
# README's dry-run command makes .venv with the core alone, and `make test` must still install
# the extras after it. Redone whenever pyproject.toml or setup.py (the extras) change.
STAMP := $(VENV)/.installed-dev-hardware

.PHONY: test venv lint sitl bench clean

# A venv from before the opencv-python stand-in (drivers/_packaging/opencv_python_shim, see
# setup.py) may hold the real opencv-python over opencv-python-headless in one cv2/ folder;
# replacing it would delete files headless needs, so both go first and headless comes afresh.
$(STAMP): pyproject.toml setup.py
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	@$(BIN)/python -c "import importlib.metadata as m; \
		v = {(d.metadata['Name'] or '').lower(): d.version for d in m.distributions()}.get('opencv-python', 'shim'); \
		raise SystemExit('shim' not in v)" \
		|| $(BIN)/pip uninstall -q -y opencv-python opencv-python-headless
	$(BIN)/pip install -q -e '.[dev,hardware]'
	@touch $@

venv: $(STAMP)

# Two workers (pytest-xdist): most tests wait on real time, so two at once nearly halve the wall time on two
# cores. Tests that must not overlap (the real PX4's instances) share an xdist_group and run on one worker.
test: venv
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q -n 2 --dist loadgroup tests

lint: venv
	$(BIN)/ruff check .

sitl: venv
	$(BIN)/groundstation --sitl

bench: venv
	$(BIN)/groundstation bench

clean:
	rm -rf $(VENV) runs
