"""Child processes on loopback, for everything in the checkout that starts a service (tests, benchmarks,
fuzzing, soak): a free port on 127.0.0.1, a stdout reader whose waits are bounded, and ``ServiceProcess``,
``aerorom serve`` started, waited for and stopped one way. (The examples start theirs with plain
``subprocess`` on purpose: users copy them out of the checkout.)"""

from __future__ import annotations

import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

__all__ = ["free_port", "endpoint", "LineReader", "ServiceProcess", "START_TIMEOUT", "COLD_START_TIMEOUT"]

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable
START_TIMEOUT = 60.0
#: a service whose step kernel is not in numba's cache yet compiles it before it says ready (~15 s, more when loaded)
COLD_START_TIMEOUT = 300.0


def endpoint(port: int) -> str:
    return f"tcp/127.0.0.1:{port}"


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class LineReader:
    """Collects a stream's lines in a thread, so waits for a line can be bounded."""

    def __init__(self, stream):
        self.lines: list[str] = []
        self._q: queue.Queue = queue.Queue()
        self._t = threading.Thread(target=self._run, args=(stream,), daemon=True)
        self._t.start()

    def _run(self, stream) -> None:
        for line in stream:
            self.lines.append(line)
            self._q.put(line)
        self._q.put(None)

    def join(self, timeout: float) -> None:
        """Wait (at most ``timeout`` s) until the stream has ended and every line is in ``lines``."""
        self._t.join(timeout=timeout)

    def wait_for(self, text: str, timeout: float) -> str:
        """The first line containing ``text``; ``TimeoutError`` after ``timeout`` s, ``RuntimeError`` if the stream ends."""
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError(f"no line containing {text!r} within {timeout} s; got {self.lines!r}")
            try:
                line = self._q.get(timeout=left)
            except queue.Empty:
                continue
            if line is None:
                raise RuntimeError(f"process ended before printing {text!r}; output: {''.join(self.lines)}")
            if text in line:
                return line


class ServiceProcess:
    """``python -m aerorom_service.serve`` as a child process, ready when it prints its ready line."""

    def __init__(self, roms, port: int | None = None, *, extra: list[str] | None = None, prefix: str = "aerorom",
                 connect: list[str] | None = None, mode: str = "peer", instance_id: str | None = None,
                 command: list[str] | None = None, cwd: Path = ROOT, env: dict | None = None,
                 start_timeout: float = START_TIMEOUT):
        """``command``: what runs ``aerorom serve`` (default: this interpreter's module, from the checkout)."""
        self.port = port or free_port()
        self.endpoint = endpoint(self.port)
        self.prefix = prefix
        cmd = [*(command or [PY, "-m", "aerorom_service.serve"]), "--listen", self.endpoint, "--prefix", prefix,
               "--mode", mode, "--log-level", "info"]
        if roms:
            cmd += ["--roms", *map(str, roms)]
        if connect:
            cmd += ["--connect", *connect]
        if instance_id:
            cmd += ["--instance-id", instance_id]
        cmd += extra or []
        self.cmd = cmd
        self.stderr_path = None
        self.proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=cwd,
                                     env={**(os.environ if env is None else env), "PYTHONUNBUFFERED": "1"})
        self.out = LineReader(self.proc.stdout)
        self.err = LineReader(self.proc.stderr)
        try:
            line = self.out.wait_for("ready", start_timeout)
        except BaseException:  # never leave a service (and its recorder process) behind a failed start
            self.proc.kill()
            self.proc.wait(timeout=10)
            raise
        self.instance = line.split("instance ", 1)[1].split(",", 1)[0]

    def signal(self, sig) -> None:
        self.proc.send_signal(sig)

    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM, then wait; SIGKILL if it does not stop in time. Returns the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode

    def log(self) -> str:
        return "".join(self.err.lines)

    def __enter__(self) -> "ServiceProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
