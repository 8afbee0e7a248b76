"""The runnable examples run: the coupled simulator, serve-and-simulate, the round-trip benchmark."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from .service_helpers import PY, ROOT

pytestmark = pytest.mark.slow
EXAMPLES = ROOT / "examples"
PNG = b"\x89PNG\r\n\x1a\n"


def run(args: list[str], timeout: float = 120) -> str:
    p = subprocess.run([PY, *args], capture_output=True, text=True, timeout=timeout, cwd=ROOT)
    assert p.returncode == 0, p.stderr
    return p.stdout


def test_modal_structure_settles_at_the_static_deflection_of_a_held_force():
    sys.path.insert(0, str(EXAMPLES))
    try:
        from coupled_simulator import ModalStructure
    finally:
        sys.path.remove(str(EXAMPLES))
    s = ModalStructure(dt=2e-5, damping=[0.2, 0.2, 0.2])
    force = np.array([1.0, -2.0, 0.5]) * 1e-4
    s.start(force)
    for _ in range(20000):
        q = s.advance(force)
    np.testing.assert_allclose(q, force / s.K, rtol=1e-6)


def test_coupled_simulator_runs_against_the_service_and_plots(served, tmp_path):
    png = tmp_path / "coupled.png"
    out = run([str(EXAMPLES / "coupled_simulator.py"), "--endpoint", served.endpoint, "--steps", "300",
               "--plot", str(png)])
    assert "coupled 300 steps" in out and f"instance {served.instance}" in out
    assert "mode 3: 300 Hz" in out and "steps outside the sampled box: 0" in out
    assert png.read_bytes()[:8] == PNG


def test_serve_and_simulate_starts_and_stops_its_own_service(served_rom_file, tmp_path):
    out = run([str(EXAMPLES / "serve_and_simulate.py"), "--rom", str(served_rom_file), "--steps", "100"])
    assert "aerorom serve: ready" in out and "coupled 100 steps" in out and "service stopped (exit code 0)" in out


def test_bench_roundtrip_reports_bare_and_served_numbers(served_rom_file):
    out = run([str(EXAMPLES / "bench_roundtrip.py"), "--rom", str(served_rom_file), "--samples", "40",
               "--warmup", "5", "--rpc", "--sessions", "2", "--steps", "30"], timeout=180)
    for line in ("bare ping-pong", "served step (pub/sub)", "served step (query/reply)", "throughput, 2 session(s)"):
        assert line in out


def test_demo_service_part_records_verifies_and_says_how_to_open(served_rom_file, tmp_path):
    """`make demo`'s second half, quickly: the embedded default ROM (here the test ROM) served, recorded, verified."""
    import os

    rec = tmp_path / "recordings"
    env = {**os.environ, "AEROROM_DEFAULT_ROM": str(served_rom_file), "RERUN_ANALYTICS": "0"}
    p = subprocess.run([PY, str(EXAMPLES / "demo.py"), "--no-comparison", "--steps", "150", "--recordings", str(rec)],
                       capture_output=True, text=True, timeout=180, cwd=ROOT, env=env)
    assert p.returncode == 0, p.stdout + p.stderr
    out = p.stdout
    assert "--listen tcp/127.0.0.1:" in out and "--record" in out and "--rerun" in out
    assert "coupled 150 steps" in out and "service stopped (exit code 0)" in out
    assert "recorded 150 step(s)" in out and "OK: 150/150 step(s) in 1 session(s) bit-identical" in out
    (log,) = rec.glob("*.mcap")
    assert f"aerorom replay {log} --verify" in out and f"rerun {rec / 'demo.rrd'}" in out
    assert "rerun analytics disable" in out and "Foxglove" in out
    assert (rec / "demo.rrd").stat().st_size > 0 and (rec / "demo-coupled.png").read_bytes()[:8] == PNG
    assert any("log bit-identical offline" in line for line in out.splitlines())
    assert "paced at 1000 Hz (MCAP + Rerun on)" in out and "per 10,000" in out
