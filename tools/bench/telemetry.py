"""What the recorders cost the step path: ``python -m tools.bench.telemetry [ROM.arom]``.

A producer thread is woken once per period by another process writing its
send time to a pipe (as Zenoh's ``recv()`` wakes the service's step thread),
decodes a step request, applies it with ``Simulation.step``, encodes the
reply and calls the recorder, as ``ServedSession.handle_step`` would. For
each recorder configuration (none, MCAP, Rerun to an .rrd file, both) it
prints, in microseconds:

* ``call``: the recorder's ``step`` call on the step thread (median, p99);
* ``step``: from the waker's send time to the end of the step (median, p99,
  max): what a client would see added to its round trip, GIL waits caused by
  the writer threads included.

Without a ROM argument the default ROM (``aerorom serve``'s) is used.
"""

from __future__ import annotations

import argparse
import os
import struct
import subprocess
import sys
import tempfile
import time

import numpy as np

__all__ = ["main", "measure"]

_WAKER = r"""
import os, sys, time, struct
fd, n, period = int(sys.argv[1]), int(sys.argv[2]), float(sys.argv[3]) * 1e-6
t = time.monotonic()
for _ in range(n):
    t += period
    d = t - time.monotonic()
    if d > 0:
        time.sleep(d)
    os.write(fd, struct.pack("<q", time.monotonic_ns()))
"""


def measure(rom, kind: str, n: int, period_us: float, tmp: str) -> dict[str, float]:
    """One configuration: ``kind`` in none, mcap, rerun, both."""
    from aerorom_client import protocol as P

    from aerorom_service.online.evaluator import Simulation
    from aerorom_service.telemetry.interface import Recorders, session_info
    from aerorom_service.telemetry.mcap_recorder import McapRecorder
    from aerorom_service.telemetry.rerun_stream import RerunStreamer

    recs = []
    if kind in ("mcap", "both"):
        recs.append(McapRecorder(path=f"{tmp}/bench-{kind}.mcap", service={"instance": "bench"}))
    if kind in ("rerun", "both"):
        recs.append(RerunStreamer([f"{tmp}/bench-{kind}.rrd"]))
    rec = Recorders(recs) if recs else None
    sim = Simulation(rom)
    if rec:
        rec.session_opened("bench", session_info(rom, rom.name, {}))
    time.sleep(0.3)  # let the writers settle (surfaces, attachments)
    r_fd, w_fd = os.pipe()
    waker = subprocess.Popen([sys.executable, "-c", _WAKER, str(w_fd), str(n), str(period_us)], pass_fds=(w_fd,))
    os.close(w_fd)
    call, lat = np.empty(n), np.empty(n)
    nc = len(rom.conditions)
    lo, hi = rom.box_lo, rom.box_hi
    try:
        for i in range(n):
            sent = struct.unpack("<q", os.read(r_fd, 8))[0]
            seq = i + 1
            c = list((lo[:nc] + hi[:nc]) / 2)
            q = list(np.clip(np.sin(i / 20.0 + np.arange(len(rom.modes))), lo[nc:], hi[nc:]))
            payload = P.encode(P.step_request(seq, seq * rom.dt, c, q))
            _, t, cc, qq = P.parse_step_request(P.decode(payload))
            r = sim.step(cc, qq)
            reply = P.encode(P.step_reply(seq, t, r.n, r.outputs.tolist(), r.fc.tolist(), r.y_conv.tolist(),
                                          r.weights.tolist(), int(r.out_of_box), 1.0))
            t0 = time.perf_counter_ns()
            if rec:
                rec.step("bench", payload, reply, t, seq, r)
            call[i] = (time.perf_counter_ns() - t0) / 1e3
            lat[i] = (time.monotonic_ns() - sent) / 1e3
    finally:
        waker.wait(30)
        os.close(r_fd)
        if rec:
            rec.close()
    w = slice(n // 10, None)  # without the warm-up
    return {"call_median": float(np.median(call[w])), "call_p99": float(np.percentile(call[w], 99)),
            "step_median": float(np.median(lat[w])), "step_p99": float(np.percentile(lat[w], 99)),
            "step_max": float(np.max(lat[w]))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.telemetry", description=__doc__.split("\n\n")[0])
    p.add_argument("rom", nargs="?", help="ROM file (.arom); default: the service's default ROM")
    p.add_argument("-n", "--steps", type=int, default=4000, help="steps per configuration (default 4000)")
    p.add_argument("--period-us", type=float, default=1000.0, help="one step every this many microseconds")
    p.add_argument("--kinds", default="none,mcap,rerun,both", help="configurations, comma-separated")
    args = p.parse_args(argv)
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    from aerorom_service.rom.file import load_rom

    if args.rom:
        rom = load_rom(args.rom)
    else:
        from aerorom_service.defaults import ensure_default_rom

        rom = load_rom(ensure_default_rom())
    print(f"{args.steps} steps, one every {args.period_us:g} us; microseconds")
    print(f"{'recorder':8s} {'call med':>9s} {'call p99':>9s} {'step med':>9s} {'step p99':>9s} {'step max':>9s}")
    with tempfile.TemporaryDirectory() as tmp:
        for kind in args.kinds.split(","):
            m = measure(rom, kind.strip(), args.steps, args.period_us, tmp)
            print(f"{kind:8s} " + " ".join(f"{m[k]:9.1f}" for k in ("call_median", "call_p99", "step_median",
                                                                   "step_p99", "step_max")), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
