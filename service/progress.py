"""Progress of a build phase on stderr: a tqdm bar on a terminal, plain periodic lines elsewhere.

``Progress(total, label)`` is one phase ("kriging fits", "unsteady training runs (fom)", ...)
of ``total`` items; ``advance()`` after each. Where it goes (never stdout, which may carry
``--json`` or CSV):

* stderr is a terminal: a tqdm bar, ``label  42%|####      | 5/12 [00:03<00:04]`` (count, elapsed,
  ETA from the rate so far), redrawn at least once a second even while one item takes long;
* stderr is not a terminal (a log file, CI, a pipe): plain lines
  ``label: 5/12 (42%), 3.1 s elapsed, eta 4.3 s`` every ``interval`` seconds (5 s) and at each
  further tenth done, and a last line ``label: 12/12 done in 7.4 s``.

``enabled=False`` (``-q``) or ``$AEROROM_PROGRESS=0`` prints nothing; ``$AEROROM_PROGRESS=1``
forces the bar and ``lines`` the plain lines whatever stderr is; ``auto`` (the default)
picks by ``isatty()``. A phase with nothing to do prints nothing.
"""

from __future__ import annotations

import os
import sys
import threading
import time

__all__ = ["Progress", "progress_mode"]

#: seconds between two plain lines while a phase runs (and between bar redraws: 1 s)
INTERVAL = 5.0


def progress_mode(stream=None, enabled: bool | None = None) -> str:
    """``"bar"``, ``"lines"`` or ``"off"`` for ``stream`` (stderr), from ``enabled`` and ``$AEROROM_PROGRESS``."""
    if enabled is False:
        return "off"
    env = os.environ.get("AEROROM_PROGRESS", "auto").strip().lower()
    if env in ("0", "off", "no", "false"):
        return "off" if enabled is None else _tty_mode(stream)
    if env in ("1", "bar"):
        return "bar"
    if env == "lines":
        return "lines"
    return _tty_mode(stream)


def _tty_mode(stream) -> str:
    stream = stream or sys.stderr
    try:
        return "bar" if stream.isatty() else "lines"
    except (AttributeError, ValueError):
        return "lines"


def _seconds(s: float) -> str:
    if s < 60:
        return f"{s:.1f} s"
    m, s = divmod(int(round(s)), 60)
    return f"{m} min {s:02d} s" if m < 60 else f"{m // 60} h {m % 60:02d} min"


class Progress:
    """One phase of ``total`` items named ``label``; a context manager (see the module docstring)."""

    def __init__(self, total: int, label: str, enabled: bool | None = None, stream=None,
                 interval: float = INTERVAL):
        self.total = max(int(total), 0)
        self.label = label
        self.stream = stream or sys.stderr
        self.mode = progress_mode(self.stream, enabled) if self.total > 0 else "off"
        self.enabled = self.mode != "off"
        self.done = 0
        self.interval = float(interval)
        self._t0 = time.monotonic()
        self._last_line = self._t0
        self._decile = 0
        self._closed = False
        self._lock = threading.Lock()
        self._bar = None
        self._stop = threading.Event()
        self._ticker = None
        if self.mode == "bar":
            from tqdm import tqdm

            self._bar = tqdm(total=self.total, desc=self.label, file=self.stream, dynamic_ncols=True,
                             leave=True, mininterval=0.2, smoothing=0.1,
                             bar_format="{desc}  {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt} "
                                        "[{elapsed}<{remaining}]")
        if self.enabled:
            self._ticker = threading.Thread(target=self._tick, name=f"progress {label}", daemon=True)
            self._ticker.start()

    # -- what callers use
    def advance(self, k: int = 1) -> None:
        if k <= 0:
            return
        with self._lock:
            self.done = min(self.done + k, self.total) if self.total else self.done + k
            if not self.enabled or self._closed:
                return
            if self._bar is not None:
                self._bar.update(k)
                if self.done >= self.total:
                    self._finish()
                return
            now = time.monotonic()
            decile = int(10 * self.done / self.total)
            if self.done >= self.total:
                self._finish()
            elif decile > self._decile and now - self._last_line >= 1.0:
                self._decile = decile
                self._line(now)

    def close(self) -> None:
        with self._lock:
            if self.enabled and not self._closed:
                self._finish()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- internals
    def _finish(self) -> None:
        self._closed = True
        self._stop.set()
        if self._bar is not None:
            self._bar.close()
            return
        elapsed = time.monotonic() - self._t0
        if self.done >= self.total:
            self._write(f"{self.label}: {self.done}/{self.total} done in {_seconds(elapsed)}")
        else:
            self._write(f"{self.label}: ended at {self.done}/{self.total} after {_seconds(elapsed)}")

    def _line(self, now: float) -> None:
        self._last_line = now
        elapsed = now - self._t0
        text = f"{self.label}: {self.done}/{self.total} ({100 * self.done / self.total:.0f}%), {_seconds(elapsed)} elapsed"
        if 0 < self.done < self.total:
            text += f", eta {_seconds(elapsed / self.done * (self.total - self.done))}"
        self._write(text)

    def _write(self, text: str) -> None:
        try:
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):  # a closed or broken stderr never stops a build
            pass

    def _tick(self) -> None:
        step = 1.0 if self._bar is not None else self.interval
        while not self._stop.wait(step):
            with self._lock:
                if self._closed:
                    return
                if self._bar is not None:
                    self._bar.refresh()  # elapsed keeps moving while one item takes long
                elif time.monotonic() - self._last_line >= self.interval - 1e-3:
                    self._line(time.monotonic())
