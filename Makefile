# aerorom: every target creates the environment it needs.
PY      ?= python3
VENV    := .venv
BIN     := $(VENV)/bin
STAMP   := $(VENV)/.installed
export RERUN_ANALYTICS ?= 0

.PHONY: env demo test bench fuzz soak openfoam openfoam-study clean

# two distributions, both editable: the light client (client/pyproject.toml) and the service, which depends on it;
# setuptools>=77 in the venv too: tests/test_packaging.py builds both wheels offline (--no-build-isolation)
$(STAMP): pyproject.toml client/pyproject.toml
	$(PY) -m venv $(VENV)
	$(BIN)/pip install -q --upgrade pip 'setuptools>=77'
	$(BIN)/pip install -q -e ./client -e '.[test]'
	touch $(STAMP)

env: $(STAMP)

# the chapter-3 comparison, then the default ROM served (free port on 127.0.0.1, --record recordings
# --rerun recordings/demo.rrd) to examples/coupled_simulator.py; prints how to open the log and the .rrd
demo: $(STAMP)
	$(BIN)/python examples/demo.py --out docs/figures --steps 4000 --recordings recordings

test: $(STAMP)
	$(BIN)/python -m pytest -q -x -n 2 --durations=10

bench: $(STAMP)
	$(BIN)/python -m tools.bench --out docs/benchmarks.md

fuzz: $(STAMP)
	$(BIN)/python -m tools.fuzz --messages 100000 --seed 1

# 100 sessions x 100,000 steps against one recording service (docs/reliability.md#soak); ~20-30 min on 2 cores
soak: $(STAMP)
	$(BIN)/python -m tools.soak --sessions 100 --steps 100000 --json recordings/soak.json --figure docs/figures/soak_rss.png

# Debian's OpenFOAM (only the CFD full-order model needs it; about 20 s, ~510 MB); a no-op when present
openfoam:
	@command -v rhoCentralFoam >/dev/null 2>&1 || { command -v apt-get >/dev/null 2>&1 && \
	  (DEBIAN_FRONTEND=noninteractive apt-get install -y -q openfoam >/dev/null || \
	   { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q openfoam >/dev/null; }) ; } || \
	  { echo "make openfoam: could not install Debian's openfoam package (apt-get missing or failed)"; exit 1; }
	@echo "OpenFOAM: $$(dpkg-query -W -f='$${Version}' openfoam 2>/dev/null)"

# seed chapter 3 on OpenFOAM: mesh check, campaign (stored in examples/campaigns), validation -> docs/studies/openfoam.md
openfoam-study: $(STAMP) openfoam
	$(BIN)/python examples/openfoam_study.py

clean:
	rm -rf $(VENV) .cache .pytest_cache .hypothesis
