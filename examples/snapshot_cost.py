"""Cost of --snapshot-every 1: mean sequential step round trip without and with snapshots (docs/reliability.md).

Loopback only (tests/service_helpers.py: tcp/127.0.0.1, scouting off); the default ROM.
Run: .venv/bin/python examples/snapshot_cost.py
"""
import sys, time, tempfile
from pathlib import Path
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.service_helpers import ServiceProcess
from aerorom_client import connect
from aerorom_service.defaults import ensure_default_rom
rom = ensure_default_rom()
for extra in ([], ["--snapshot-dir", tempfile.mkdtemp(), "--snapshot-every", "1"]):
    with ServiceProcess([rom], extra=extra) as svc, connect(svc.endpoint) as s, s.open("hypersonic-halfdiamond") as ss:
        for _ in range(200): ss.step(q=[1.0, 0.0, 0.0], mach=7.0)
        t0 = time.perf_counter(); N = 3000
        for _ in range(N): ss.step(q=[1.0, 0.0, 0.0], mach=7.0)
        print(extra[:1] or ["no snapshots"], f"{(time.perf_counter() - t0) / N * 1e6:.0f} us per step round trip (mean of {N} steps)")
