# Each target bootstraps .venv/ on first use; the stamp file reinstalls when pyproject changes.
PYTHON ?= $(shell command -v python3.11 || command -v python3)
VENV := .venv
BIN := $(VENV)/bin
STAMP := $(VENV)/.installed

.PHONY: demo test lint docs bench clean

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

demo: $(STAMP)
	mkdir -p out
	$(BIN)/loadlift sitl --record out/demo.rrd

lint: $(STAMP)
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .
	$(BIN)/mypy

# The documentation site (docs/, mkdocs.yml) into site/; strict: a broken link fails.
docs: $(STAMP)
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict

# Bytecode for every process the tests start: where PYTHONDONTWRITEBYTECODE is set, each
# would compile the packages from source again (about 0.3 s of CPU per process start).
test: lint
	NO_MKDOCS_2_WARNING=1 $(BIN)/mkdocs build --strict --quiet
	$(BIN)/python -m compileall -q sim_link vehicle groundstation
	$(BIN)/pytest

bench: $(STAMP)
	$(BIN)/loadlift bench plant --json

clean:
	rm -rf $(VENV) .mypy_cache .ruff_cache .pytest_cache site
