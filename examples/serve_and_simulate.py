"""Start ``aerorom serve`` on loopback, run the coupled simulator against it, stop the service cleanly.

The whole demo in one command (what ``make demo`` runs):

    python examples/serve_and_simulate.py --steps 5000 --plot coupled.png

With no ``--rom`` the service serves its embedded default ROM (built on
first use into ``.cache/roms/``, which takes a while once).
"""

from __future__ import annotations

import argparse
import signal
import socket
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import coupled_simulator  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main(rom: str | None, steps: int, plot: str | None, port: int | None = None, startup_timeout: float = 900.0) -> dict:
    endpoint = f"tcp/127.0.0.1:{port or free_port()}"
    cmd = [sys.executable, "-m", "aerorom_service.serve", "--listen", endpoint, "--log-level", "warning"]
    if rom:
        cmd += ["--roms", rom]
    print(f"starting: {' '.join(cmd[1:])}", flush=True)
    service = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    try:
        line = service.stdout.readline()  # the ready line (after the default ROM is built, the first time)
        if "ready" not in line:
            raise SystemExit(f"the service did not start (exit code {service.wait(timeout=startup_timeout)})")
        print(line.strip(), flush=True)
        summary = coupled_simulator.main(endpoint, steps, plot=plot)
    finally:
        service.send_signal(signal.SIGTERM)
        code = service.wait(timeout=30)
        print(f"service stopped (exit code {code})")
    return summary


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="serve_and_simulate", description=__doc__.split("\n")[0])
    parser.add_argument("--rom", help="ROM file or folder to serve (default: the embedded default ROM)")
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--plot", metavar="PNG", default=None)
    parser.add_argument("--port", type=int, help="listen port on 127.0.0.1 (default: a free one)")
    args = parser.parse_args()
    main(args.rom, args.steps, args.plot, args.port)
