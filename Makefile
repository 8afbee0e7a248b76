# aerorom: every target creates the environment it needs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export RERUN_ANALYTICS ?= 0

.PHONY: env demo test bench clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

env: $(STAMP)

demo: $(STAMP)
	$(BIN)/python examples/demo.py --out docs/figures

test: $(STAMP)
	$(BIN)/python -m pytest -q -x --durations=10

bench: $(STAMP)
	$(BIN)/python -m aerorom_service.bench --out docs/benchmarks.md

clean:
	rm -rf $(VENV) .cache .pytest_cache .hypothesis
