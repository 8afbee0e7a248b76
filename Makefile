# aerorom: every target creates the environment it needs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
DEFAULT_ROM := .cache/roms/hypersonic_halfdiamond.arom
export RERUN_ANALYTICS ?= 0

.PHONY: env demo test bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

env: $(STAMP)

$(DEFAULT_ROM): | $(STAMP)
	$(BIN)/aerorom build examples/hypersonic_halfdiamond.toml -o $(DEFAULT_ROM)

demo: $(STAMP) $(DEFAULT_ROM)
	$(BIN)/python examples/demo.py --rom $(DEFAULT_ROM) --out docs/figures

test: $(STAMP)
	$(BIN)/python -m pytest -q -x --durations=10

bench: $(STAMP)
	$(BIN)/python -m aerorom_service.bench --out docs/benchmarks.md

clean:
	rm -rf $(VENV) .cache .pytest_cache .hypothesis
