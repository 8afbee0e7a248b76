# aerorom: every target creates the environment it needs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export RERUN_ANALYTICS ?= 0

.PHONY: env demo test bench fuzz clean

$(STAMP): pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip
	$(BIN)/pip install -q -e '.[test]'
	touch $(STAMP)

env: $(STAMP)

# the chapter-3 comparison, then the default ROM served (free port on 127.0.0.1, --record recordings
# --rerun recordings/demo.rrd) to examples/coupled_simulator.py; prints how to open the log and the .rrd
demo: $(STAMP)
	$(BIN)/python examples/demo.py --out docs/figures --steps 4000 --recordings recordings

test: $(STAMP)
	$(BIN)/python -m pytest -q -x --durations=10

bench: $(STAMP)
	$(BIN)/python -m aerorom_service.bench --out docs/benchmarks.md

fuzz: $(STAMP)
	$(BIN)/python -m aerorom_service.serve.fuzz --messages 100000 --seed 1

clean:
	rm -rf $(VENV) .cache .pytest_cache .hypothesis
