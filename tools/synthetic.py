"""A synthetic multi-session run that calls a recorder exactly as the service does (tests, demo, benchmarks).

:func:`drive` steps several sessions of one ROM round-robin, as concurrent
simulators would: each request is encoded with ``aerorom_client.protocol``,
decoded and applied like the service's ``ServedSession.handle_step`` does
(the same Simulation call, the same reply encoding, the same refusals), and
the recorder gets ``session_opened``, ``step`` (wire bytes verbatim and the
``StepResult``), ``reset`` and ``close`` events.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any, Mapping, Sequence

import numpy as np

from aerorom_service.telemetry import channels as C
from aerorom_service.telemetry.interface import Recorder, session_info

__all__ = ["drive", "DrivenSession", "schedule"]


def schedule(rom, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(conditions (n, nc), q (n, m))``: the blend condition swept across the box, modes as sinusoids.

    Step ``n // 3`` has the blend condition and step ``n // 2`` the first mode
    outside the sampled box (flagged; refused under ``out_of_box="error"``).
    """
    rng = np.random.default_rng(seed)
    nc, m = len(rom.conditions), len(rom.modes)
    lo, hi = rom.box_lo, rom.box_hi
    c = np.zeros((n, nc))
    for j in range(nc):
        c[:, j] = np.linspace(lo[j] + 0.05 * (hi[j] - lo[j]), hi[j] - 0.05 * (hi[j] - lo[j]), n)
    k = np.arange(n)
    q = np.zeros((n, m))
    for i in range(m):
        amp = 0.6 * (hi[nc + i] - lo[nc + i]) / 2
        q[:, i] = (lo[nc + i] + hi[nc + i]) / 2 + amp * np.sin(2 * np.pi * k / rng.uniform(20, 60) + rng.uniform(0, 6))
    if n >= 3 and nc:
        c[n // 3, 0] = hi[0] + 0.1 * (hi[0] - lo[0])
    if n >= 2:
        q[n // 2, 0] = hi[nc] + 0.2 * (hi[nc] - lo[nc])
    return c, q


@dataclass
class DrivenSession:
    sid: str
    options: dict
    requests: list[bytes] = field(default_factory=list)
    replies: list[bytes] = field(default_factory=list)
    results: list[Any] = field(default_factory=list)  # StepResult, or None for a refused request
    seqs: list[int] = field(default_factory=list)
    resets: list[int] = field(default_factory=list)  # indices of requests sent right after a reset

    @property
    def applied(self) -> list:
        return [r for r in self.results if r is not None]


def _apply(sim, sid: str, payload: bytes, expected: int):
    """The service's handle_step, minus the reply cache: ``(reply bytes, StepResult or None, seq, t)``."""
    from aerorom_client import protocol as P

    from aerorom_service.online.evaluator import InputError, OutOfBoxError

    msg = P.decode(payload)
    seq, t, c, q = P.parse_step_request(msg)
    try:
        t0 = time.perf_counter()
        r = sim.step(c, q)
        us = (time.perf_counter() - t0) * 1e6
    except OutOfBoxError as e:
        return P.encode(P.error_reply(P.ErrorCode.OUT_OF_BOX.value, str(e), session=sid, seq=seq,
                                      expected_seq=expected, inputs=list(e.inputs))), None, seq, t
    except InputError as e:
        return P.encode(P.error_reply(P.ErrorCode.BAD_INPUT.value, str(e), session=sid, seq=seq,
                                      expected_seq=expected)), None, seq, t
    reply = P.encode(P.step_reply(seq, t, r.n, r.outputs.tolist(), r.fc.tolist(), r.y_conv.tolist(),
                                  r.weights.tolist(), int(r.out_of_box), us,
                                  None if r.fc_variance is None else r.fc_variance.tolist()))
    return reply, r, seq, t


def drive(recorder: Recorder, rom, sessions: Sequence[Mapping[str, Any]], *, n: int = 200, seed: int = 0,
          rom_id: str | None = None, close: bool = True) -> list[DrivenSession]:
    """Run ``sessions`` (dicts: ``sid``, ``options``, optional ``n``, ``reset_at``, ``bad_at``) round-robin.

    ``reset_at``: reset the session before this step index; ``bad_at``: send a
    NaN modal input at this index (refused with ``bad_input``).
    """
    from aerorom_client import protocol as P

    from aerorom_service.online.evaluator import Simulation, SimulationOptions

    runs = []
    for k, spec in enumerate(sessions):
        opts = {**P.OPEN_OPTIONS, **dict(spec.get("options", {}))}
        sim = Simulation(rom, SimulationOptions(**opts))  # every option it records (it once dropped all but four)
        steps = int(spec.get("n", n))
        c, q = schedule(rom, steps, seed + k)
        d = DrivenSession(str(spec["sid"]), opts)
        recorder.session_opened(d.sid, session_info(rom, rom_id or rom.name, opts, client="synthetic",
                                                    instance="synthetic"))
        runs.append((spec, sim, c, q, d, {"i": 0, "next": 1}))
    live = list(runs)
    while live:
        for run in list(live):
            spec, sim, c, q, d, st = run
            i = st["i"]
            if i >= len(q):
                live.remove(run)
                if close:
                    recorder.event(d.sid, "close", {"reason": "closed", "message": "closed by the client",
                                                    "steps": len(d.applied)})
                continue
            if spec.get("reset_at") == i:
                sim.reset()
                st["next"] = 1
                d.resets.append(len(d.requests))
                recorder.event(d.sid, "reset", {"next_seq": 1})
            qi = q[i].tolist()
            if spec.get("bad_at") == i:
                qi[0] = math.nan
            seq = st["next"]
            payload = P.encode(P.step_request(seq, seq * rom.dt, c[i].tolist(), qi))
            reply, r, seq, t = _apply(sim, d.sid, payload, seq)
            recorder.step(d.sid, payload, reply, t, seq, r)
            d.requests.append(payload)
            d.replies.append(reply)
            d.results.append(r)
            d.seqs.append(seq)
            if r is not None:
                st["next"] = seq + 1
            st["i"] = i + 1
    return [run[4] for run in runs]


DEMO_SESSIONS = (
    {"sid": "demo-corrected", "options": {"variant": "corrected", "blend": "1"}},
    {"sid": "demo-nearest", "options": {"variant": "corrected", "blend": "2"}, "reset_at": 250},
    {"sid": "demo-linear", "options": {"variant": "linear", "out_of_box": "error"}},
)


def record_demo(rom, out_dir, *, n: int = 400, encoding: str = C.DEFAULT_ENCODING) -> tuple:
    """An MCAP log and a Rerun ``.rrd`` of a three-session synthetic run, in ``out_dir``; returns their paths."""
    from pathlib import Path

    from aerorom_service.telemetry.interface import Recorders
    from aerorom_service.telemetry.mcap_recorder import McapRecorder
    from aerorom_service.telemetry.rerun_stream import RerunStreamer

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    mcap_path, rrd_path = out / "demo.mcap", out / "demo.rrd"
    mcap = McapRecorder(path=mcap_path, encoding=encoding, service={"instance": "demo"})
    rerun = RerunStreamer([str(rrd_path)], policy="block", recording_id="aerorom-demo")
    drive(Recorders([mcap, rerun]), rom, DEMO_SESSIONS, n=n)
    mcap.close()
    rerun.close()
    return mcap_path, rrd_path


def main(argv=None) -> int:
    """``python -m tools.synthetic [ROM] --out DIR``: record the demo run and say how to open it."""
    import argparse
    import os

    p = argparse.ArgumentParser(prog="python -m tools.synthetic", description=record_demo.__doc__)
    p.add_argument("rom", nargs="?", help="ROM file (.arom); default: the service's default ROM")
    p.add_argument("--out", default="recordings", help="folder to write demo.mcap and demo.rrd to (default recordings)")
    p.add_argument("-n", "--steps", type=int, default=400, help="steps per session (default 400)")
    p.add_argument("--encoding", default=C.DEFAULT_ENCODING, choices=C.ENCODINGS, help="MCAP message encoding")
    args = p.parse_args(argv)
    os.environ.setdefault("RERUN_ANALYTICS", "0")
    from aerorom_service.rom.file import load_rom

    if args.rom:
        rom = load_rom(args.rom)
    else:
        from aerorom_service.defaults import ensure_default_rom

        rom = load_rom(ensure_default_rom())
    mcap_path, rrd_path = record_demo(rom, args.out, n=args.steps, encoding=args.encoding)
    print(f"recorded {len(DEMO_SESSIONS)} sessions of {args.steps} steps of {rom.name}:")
    print(f"  MCAP log  {mcap_path}   check it: aerorom replay {mcap_path} --verify")
    print(f"  Rerun     {rrd_path}   open it:  rerun {rrd_path}   (run `rerun analytics disable` once first)")
    print("  Foxglove: record with --encoding json, then open the .mcap file (docs/telemetry.md)")
    return 0


if __name__ == "__main__":
    import sys

    sys.exit(main())
