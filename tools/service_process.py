"""Child processes on loopback, for tools that start a service (benchmarks, fuzzing, tests, examples):
a free port on 127.0.0.1 and a stdout reader whose waits are bounded."""

from __future__ import annotations

import queue
import socket
import threading
import time

__all__ = ["free_port", "LineReader"]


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
