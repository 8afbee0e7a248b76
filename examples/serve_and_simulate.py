"""Start ``aerorom serve`` on loopback, run the coupled simulator against it, stop the service cleanly.

The service part of ``make demo`` (``examples/demo.py`` calls :func:`main`):

    python examples/serve_and_simulate.py --steps 4000 --record recordings --rerun recordings/demo.rrd

The service listens on ``tcp/127.0.0.1`` on a free port (so it never
collides with a service already running), serves its embedded default ROM
unless ``--rom`` is given (built on first use, which takes a while once),
records every step to an MCAP log under ``--record`` and streams the
session to a Rerun ``.rrd`` file with ``--rerun``. Once the simulator is
done the service is stopped with SIGTERM (sessions told, logs closed); the
log is then checked offline, bit for bit, against the ROM embedded in it
(``aerorom replay LOG --verify``), and the script says how to open both
files.
"""

from __future__ import annotations

import argparse
import os
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import coupled_simulator  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _lines(stream, into: list[str]) -> None:
    for line in stream:
        into.append(line.rstrip("\n"))


def main(rom: str | None, steps: int, plot: str | None, port: int | None = None, startup_timeout: float = 900.0,
         record: str | None = None, rerun: str | None = None, encoding: str = "json",
         verify: bool = True) -> dict:
    """Serve, simulate, stop; returns the simulator's summary (plus ``log``, ``rrd`` and ``verified`` when recording)."""
    os.environ.setdefault("RERUN_ANALYTICS", "0")  # nothing leaves the machine
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    cmd = [sys.executable, "-m", "aerorom_service.serve", "--listen", endpoint, "--log-level", "warning"]
    if rom:
        cmd += ["--roms", rom]
    if record:
        cmd += ["--record", record, "--record-encoding", encoding]
    if rerun:
        cmd += ["--rerun", rerun]
    print(f"starting: {shlex.join(['python', *cmd[1:]])}", flush=True)
    service = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    said: list[str] = []
    reader = None
    code = None
    try:
        line = service.stdout.readline()  # the ready line (after the default ROM is built, the first time)
        if "ready" not in line:
            raise SystemExit(f"the service did not start (exit code {service.wait(timeout=startup_timeout)})")
        print(line.strip(), flush=True)
        for _ in range(bool(record) + bool(rerun)):  # "recording to FILE", "streaming to Rerun ..."
            line = service.stdout.readline().strip()
            said.append(line)
            print(line, flush=True)
        reader = threading.Thread(target=_lines, args=(service.stdout, said), daemon=True)
        reader.start()
        summary = coupled_simulator.main(endpoint, steps, plot=plot)
    finally:
        if service.poll() is None:
            service.send_signal(signal.SIGTERM)
        try:
            code = service.wait(timeout=60)
        except subprocess.TimeoutExpired:
            service.kill()
            code = service.wait(timeout=10)
        if reader is not None:
            reader.join(timeout=10)
        for s in said[bool(record) + bool(rerun):]:  # what the recorders wrote, as the service says it
            print(s, flush=True)
        print(f"service stopped (exit code {code})", flush=True)
    if code != 0:
        raise SystemExit(f"the service exited with code {code}")
    if record:
        logs = [s.split("recording to ", 1)[1].strip() for s in said if "recording to " in s]
        summary["log"] = logs[-1] if logs else None
        summary["rrd"] = rerun
        if verify and summary["log"]:
            summary["verified"] = _verify(summary["log"])
        _how_to_open(summary["log"], rerun, encoding)
    return summary


def _verify(log: str) -> bool:
    """``aerorom replay LOG --verify``, in this process: every recorded output re-computed from the embedded ROM."""
    from aerorom_service.telemetry.reader import read_log
    from aerorom_service.telemetry.replay import verify

    t0 = time.perf_counter()
    report = verify(read_log([log]))
    print(f"verified the log offline ({time.perf_counter() - t0:.1f} s): {report.summary().splitlines()[-1]}",
          flush=True)
    return report.ok


def _how_to_open(log: str | None, rrd: str | None, encoding: str) -> None:
    print("\nopen the recordings (from the repository root, after `. .venv/bin/activate`):")
    rows: list[tuple[str, str]] = []
    if log:
        print(f"  MCAP log {log}")
        if encoding == "json":
            print("    Foxglove: Open local file, pick the log (json encoding: every channel decodes with its schema)")
        else:
            print("    Foxglove: msgpack channels show as raw bytes there: record with the default json to plot them")
        rows = [(f"aerorom replay {log}", "sessions, steps, ROMs"),
                (f"aerorom replay {log} --verify", "exit 0 only when every output is bit-identical"),
                (f"aerorom replay {log} --csv out/", "one CSV per session"),
                (f"aerorom replay {log} --rerun replay.rrd --speed max", "in Rerun as if live (or --rerun serve)")]
        w = max(len(c) for c, _ in rows)
        for c, what in rows:
            print(f"    {c:<{w}}  # {what}")
    if rrd:
        print(f"  Rerun recording {rrd}")
        print("    rerun analytics disable   # once, before any use of the rerun CLI: nothing leaves the machine")
        print(f"    rerun {rrd}")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="serve_and_simulate", description=__doc__.split("\n")[0])
    parser.add_argument("--rom", help="ROM file or folder to serve (default: the embedded default ROM)")
    parser.add_argument("--steps", type=int, default=4000)
    parser.add_argument("--plot", metavar="PNG", default=None)
    parser.add_argument("--port", type=int, help="listen port on 127.0.0.1 (default: a free one)")
    parser.add_argument("--record", metavar="DIR", help="record the run to an MCAP log in DIR")
    parser.add_argument("--record-encoding", default="json", choices=["json", "msgpack"])
    parser.add_argument("--rerun", metavar="FILE.rrd", help="stream the run to a Rerun recording file")
    parser.add_argument("--no-verify", action="store_true", help="do not verify the log afterwards")
    args = parser.parse_args()
    out = main(args.rom, args.steps, args.plot, args.port, record=args.record, rerun=args.rerun,
               encoding=args.record_encoding, verify=not args.no_verify)
    sys.exit(0 if out.get("verified", True) else 1)
