# Set-up and tests. `make test` makes .venv itself on a fresh clone.
PYTHON ?= python3
VENV := .venv
BIN := $(VENV)/bin

.PHONY: test venv lint sitl bench clean

$(BIN)/groundstation: pyproject.toml
	$(PYTHON) -m venv $(VENV)
	$(BIN)/pip install -q -e '.[dev]'
	@touch $@

venv: $(BIN)/groundstation

test: venv
	$(BIN)/ruff check .
	$(BIN)/python -m pytest -q tests

lint: venv
	$(BIN)/ruff check .

sitl: venv
	$(BIN)/groundstation --sitl

bench: venv
	$(BIN)/groundstation bench

clean:
	rm -rf $(VENV) runs
