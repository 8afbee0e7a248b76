"""Preflight (issue 15, item 7): a build the machine cannot take is refused before any full-order run."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from aerorom_service.offline.config import load_config
from aerorom_service.offline.preflight import (PreflightError, available_memory, check, estimate, format_size,
                                             kriging_bytes, parse_size)
from aerorom_service.cli import main
from tests.conftest import EXAMPLES, RICCATI, ROOT

HUGE = [
    ("step_response.n_steps=1000000000", "step_response.n_steps"),
    ("unsteady.n_steps=1000000000", "unsteady.n_steps"),
    ("unsteady.n_runs=10000000", "unsteady.n_runs"),
    ("sampling.n_lhs=1000000000", "sampling.n_lhs"),
]
#: address-space cap of the refused builds' processes: a regression fails there instead of filling the machine
AS_LIMIT = 3 * 2**30


def _limit_memory():
    import resource

    resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))


@pytest.mark.parametrize("config", sorted(EXAMPLES.glob("*.toml")), ids=lambda p: p.name)
def test_shipped_configs_pass(config):
    est = estimate(load_config(config))
    check(est)  # the machine's own limit
    assert 0 < est.memory < 2 * 2**30 and 0 < est.runs < 5000
    assert {n for p in est.parts for n, _ in p.options} >= {"step_response.n_steps", "sampling.n_lhs"}


@pytest.mark.parametrize("override,option", HUGE)
def test_estimate_names_the_option(override, option):
    est = estimate(load_config(RICCATI, [override]))
    top = est.largest()
    assert option in [n for n, _ in top.options]
    with pytest.raises(PreflightError, match=rf"this build needs about .* of memory, more than .*{option}="):
        check(est)
    with pytest.raises(PreflightError, match=rf"more than --max-memory 64 GiB; the largest part comes from .*{option}="):
        check(est, max_memory=2**36)  # more than this machine has, still too little


@pytest.mark.parametrize("override,option", HUGE)
def test_refused_builds_stop_before_running(override, option, tmp_path):
    """``aerorom build`` in a process whose address space is capped: exit 2, one line naming the option, no ROM."""
    out_file = tmp_path / "r.arom"
    env = {**os.environ, "AEROROM_CACHE": str(tmp_path / "cache"), "AEROROM_PROGRESS": "0",
           "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
    out = subprocess.run([sys.executable, "-m", "aerorom_service.cli", "build", str(RICCATI), "-o", str(out_file),
                          "--set", override], capture_output=True, text=True, env=env, cwd=ROOT, timeout=120,
                         preexec_fn=_limit_memory)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert lines[0].startswith("aerorom build: error: preflight: ") and f"{option}=" in lines[0], lines[0]
    assert "--no-preflight" in lines[0] and "--max-memory" in lines[0]
    assert not out_file.exists() and not (tmp_path / "cache").exists()  # no full-order run was made


def test_bounds_and_override(tmp_path, capsys, monkeypatch):
    """--max-memory / --max-runs refuse a normal config; --no-preflight skips the check (the build starts)."""
    out = tmp_path / "r.arom"
    assert main(["build", str(RICCATI), "-o", str(out), "--max-memory", "1M"]) == 2
    err = capsys.readouterr().err
    assert "more than --max-memory 1 MiB" in err and len(err.strip().splitlines()) == 1
    assert main(["build", str(RICCATI), "-o", str(out), "--max-runs", "10"]) == 2
    assert "more than --max-runs 10" in capsys.readouterr().err

    started = []

    class Started(Exception):
        pass

    def fake_build(cfg, progress=None):
        started.append(cfg)
        raise Started

    import aerorom_service.offline.builder as builder

    monkeypatch.setattr(builder, "build_from_config", fake_build)
    for flags in (["--max-memory", "1M", "--no-preflight"], ["--max-runs", "10", "--no-preflight"],
                  ["--set", "unsteady.n_runs=10000000", "--no-preflight"], ["--max-memory", "64G"]):
        with pytest.raises(Started):
            main(["build", str(RICCATI), "-o", str(out), "-q", *flags])
    assert len(started) == 4 and started[2]["unsteady"]["n_runs"] == 10_000_000


def test_override_builds_a_moderate_config(tmp_path, run_cache, capsys):
    """A real (small) build with a bound it exceeds, run anyway by --no-preflight."""
    out = tmp_path / "r.arom"
    small = ["--set", "sampling.n_lhs=4", "--set", "unsteady.scheme='lagged'", "--set", "kriging.n_start=1"]
    assert main(["build", str(RICCATI), "-o", str(out), "-q", "--max-memory", "1K", *small]) == 2
    assert "preflight" in capsys.readouterr().err and not out.exists()
    assert main(["build", str(RICCATI), "-o", str(out), "-q", "--max-memory", "1K", "--no-preflight", *small]) == 0
    assert out.exists()


def test_estimate_flag_prints_the_parts(tmp_path, capsys):
    out = tmp_path / "r.arom"
    assert main(["build", str(RICCATI), "-o", str(out), "--estimate", "--set", "unsteady.n_runs=10000000"]) == 0
    text = capsys.readouterr().out
    assert "unsteady.n_runs=10000000" in text and "step_response.n_steps=0 (the model's" in text
    assert "total:" in text and not out.exists()


def test_campaign_in_counts_no_model_runs():
    cfg = load_config(RICCATI)
    full, files = estimate(cfg), estimate(cfg, campaign_in=True)
    assert files.runs < full.runs
    assert all(n.startswith("unsteady.") for p in files.parts for n, _ in p.options)


def test_helpers():
    assert parse_size("8G") == 8 * 2**30 and parse_size("512MiB") == 512 * 2**20 and parse_size("1000") == 1000
    assert parse_size("1.5k") == 1536
    for bad in ("", "x", "-1G", "0", "8Q"):
        with pytest.raises(ValueError):
            parse_size(bad)
    assert format_size(3 * 2**30) == "3 GiB" and format_size(10) == "10 B"
    limit, where = available_memory()
    assert limit > 0 and where
    assert kriging_bytes(800, 6, "Cobyla") == pytest.approx(800**2 * 112)  # measured: ~110 n^2 bytes for d = 6
    assert kriging_bytes(400, 6, "L-BFGS-B") == pytest.approx(400**2 * 320)  # measured: ~315 n^2 bytes
