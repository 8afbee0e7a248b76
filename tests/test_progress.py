"""Progress of every build phase on stderr, plain lines when stderr is not a terminal (issue 20, item 2)."""

from __future__ import annotations

import io
import os
import re
import subprocess
import sys
import time

import numpy as np

from aerorom_service.progress import Progress

from .conftest import RICCATI

#: a small riccati build with every kind of phase: full-order runs, f_c kriging fits, unsteady training runs,
#: their features and residual fits, the held-out check runs and their ROM runs
SMALL = ["sampling.n_lhs=10", "kriging.n_start=1", "unsteady.n_runs=4", "unsteady.n_steps=400",
         "unsteady.n_points=40", "unsteady.check_runs=2", "unsteady.n_start=1"]


def _build(tmp_path, *extra):
    env = {k: v for k, v in os.environ.items() if k != "AEROROM_PROGRESS"}  # auto: stderr is a pipe here
    sets = [a for s in [*SMALL, f"build.cache_dir='{tmp_path / 'cache'}'"] for a in ("--set", s)]
    return subprocess.run([sys.executable, "-m", "aerorom_service.cli", "build", str(RICCATI), "-o",
                           str(tmp_path / "r.arom"), *sets, *extra],
                          capture_output=True, text=True, env=env, timeout=600, stdin=subprocess.DEVNULL)


def test_build_without_a_terminal_prints_phase_lines_on_stderr_only(tmp_path):
    r = _build(tmp_path)
    assert r.returncode == 0, r.stderr
    err = r.stderr
    for phase in ("full-order runs", "kriging fits (f_c surfaces)", "unsteady training runs (fom)",
                  "unsteady training features (fom)", "unsteady kriging fits (residuals)", "unsteady check runs (fom)",
                  "unsteady check: ROM runs"):
        assert f"{phase}" in err, phase
    done = [ln for ln in err.splitlines() if " done in " in ln]
    assert any(re.match(r"full-order runs: (\d+)/\1 done in ", ln) for ln in done), err
    assert any(re.match(r"kriging fits \(f_c surfaces\): 1/1 done in ", ln) for ln in done), err
    assert "\r" not in err  # plain lines, no bar redraws
    # stdout holds the summary alone
    assert r.stdout.startswith("built riccati: ") and len(r.stdout.strip().splitlines()) == 1
    assert "runs" not in r.stdout and "fits" not in r.stdout

    q = _build(tmp_path, "-q")  # quiet: nothing at all (and the cache answers now)
    assert q.returncode == 0 and q.stderr == "" and q.stdout == ""


def test_plain_lines_are_periodic_and_name_the_phase():
    buf = io.StringIO()  # not a terminal
    with Progress(4, "kriging fits", enabled=True, stream=buf, interval=0.05) as bar:
        bar.advance()
        time.sleep(0.3)  # one slow item: the ticker still reports
        bar.advance(3)
    lines = buf.getvalue().splitlines()
    assert lines[-1].startswith("kriging fits: 4/4 done in")
    assert any(ln.startswith("kriging fits: 1/4 (25%)") and "eta" in ln for ln in lines[:-1]), lines


def test_label_is_never_cut_and_nothing_when_off_or_empty():
    label = "unsteady kriging fits (residuals)"  # longer than the old 24-character field
    buf = io.StringIO()
    with Progress(2, label, enabled=True, stream=buf) as bar:
        bar.advance(2)
    assert buf.getvalue().startswith(label + ": 2/2 done")
    for enabled, total in ((False, 3), (True, 0)):
        buf = io.StringIO()
        with Progress(total, label, enabled=enabled, stream=buf) as bar:
            bar.advance(total)
        assert buf.getvalue() == ""
    buf = io.StringIO()
    with Progress(5, "oracle runs", enabled=True, stream=buf) as bar:
        bar.advance(2)  # left early (converged, or an error)
    assert "oracle runs: ended at 2/5" in buf.getvalue()


def test_pool_fits_keep_job_order_and_bits():
    from aerorom_service.offline.builder import _fit_all

    rng = np.random.default_rng(3)
    jobs = []
    for k in range(3):
        x = rng.uniform(0.0, 1.0, (12, 2))
        jobs.append((("fom", k, 0), x, np.sin(3 * x[:, :1] + k).T.copy()))
    kw = dict(corr="squar_exp", poly="constant", n_start=1, nugget=1e-10, seed=1)
    one = _fit_all(jobs, kw, 1, progress=False)
    two = _fit_all(jobs, kw, 2, progress=False)
    assert list(one) == list(two) == [j[0] for j in jobs]
    probe = rng.uniform(0.0, 1.0, (5, 2))
    for key in one:
        assert np.array_equal(one[key].predict(probe), two[key].predict(probe))
