"""A bounded queue with one consumer thread: how the recorders stay off the service's step path.

Producers (the service's threads) ``put`` items: an append to a deque, no
lock and no wake-up on the fast path. The consumer thread wakes every
``tick`` seconds, or as soon as the queue is a quarter full, and hands
everything queued to ``handle`` in batches; between wake-ups it calls
``idle`` (the MCAP recorder flushes there).

When the queue holds ``maxsize`` items the policy decides:

* ``"block"``: the producer waits for room (counted in ``stats.blocked``):
  nothing is ever lost, and a sink slower than the step rate slows the
  service down to its pace once the queue is full;
* ``"skip"``: the item is dropped and counted (``stats.skipped``), unless
  it is put with ``essential=True``: such items (session opens, closes,
  resets: rare) are queued beyond ``maxsize``, up to twice it; only past
  that (a stuck consumer and a flood of them) does their producer wait.

Consumers call :meth:`Backlog.yield_if_keeping_up` between items, so a
producer that needs the GIL gets it within one item's work, not one
batch's, as long as the consumer keeps up (backlog under ``yield_below``,
256 items); further behind, the consumer holds on to the GIL to catch up.

A ``handle`` that raises loses its batch: counted in ``stats.lost`` and
logged (the first failure with its traceback), never silently.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable

__all__ = ["Backlog", "BacklogStats", "POLICIES", "yield_gil"]

log = logging.getLogger("aerorom.telemetry")

POLICIES = ("block", "skip")


def _yield_gil() -> None:
    time.sleep(0)


#: Let a thread waiting for the GIL run now: ``os.sched_yield`` releases the GIL
#: around the system call (~1 us; ``time.sleep(0)`` also does, but sleeps ~50 us).
#: Consumers call it between items: without it a producer thread that wakes
#: from Zenoh's ``recv()`` while the consumer is busy waits for the GIL until
#: the consumer's batch is done or the switch interval (5 ms) forces a
#: hand-over, which is what would show in the step path's p99 (measured with
#: 60-item batches of 30 us: p99 1.7 ms without, 85 us with).
yield_gil = getattr(os, "sched_yield", _yield_gil)


@dataclass
class BacklogStats:
    queued: int = 0  # items accepted by put
    handled: int = 0  # items given to handle() without an error
    skipped: int = 0  # items dropped by the "skip" policy
    blocked: int = 0  # put() calls that had to wait for room
    lost: int = 0  # items of batches whose handle() raised, or left over at a timed-out close
    max_depth: int = 0  # the deepest the queue was when the consumer looked

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Backlog:
    """A bounded FIFO from any number of producer threads to one consumer thread (see the module docstring)."""

    def __init__(self, name: str, handle: Callable[[list], None], *, maxsize: int = 16384, policy: str = "block",
                 tick: float = 0.02, idle: Callable[[], None] | None = None, batch: int = 256):
        if policy not in POLICIES:
            raise ValueError(f"queue policy must be one of {list(POLICIES)}, got {policy!r}")
        if maxsize < 1:
            raise ValueError(f"queue size must be >= 1, got {maxsize}")
        self.name = name
        self.maxsize = int(maxsize)
        self.policy = policy
        self.tick = float(tick)
        self.batch = int(batch)
        self.yield_below = max(1, min(256, self.maxsize // 4))
        self.stats = BacklogStats()
        self._handle = handle
        self._idle = idle
        self._dq: deque = deque()
        self._kick_at = max(1, self.maxsize // 4)
        self._wake = threading.Event()
        self._room = threading.Condition(threading.Lock())
        self._waiting = 0
        self._busy = False
        self._stopping = False
        self._failed_once = False
        self._thread = threading.Thread(target=self._run, name=f"aerorom-{name}", daemon=True)
        self._thread.start()

    # -- producer side ---------------------------------------------------------------
    def put(self, item: Any, *, essential: bool = False) -> bool:
        """Queue ``item``; False when the ``skip`` policy dropped it (the queue was full)."""
        dq = self._dq
        n = len(dq)
        if n < self.maxsize:
            dq.append(item)
            self.stats.queued += 1
            if n + 1 == self._kick_at:
                self._wake.set()
            return True
        if self.policy == "skip":
            if not essential:
                self.stats.skipped += 1
                return False
            if n < 2 * self.maxsize:  # an essential item may overflow the queue by up to maxsize
                dq.append(item)
                self.stats.queued += 1
                return True
        return self._put_blocking(item)

    def _put_blocking(self, item: Any) -> bool:
        dq = self._dq
        with self._room:
            self.stats.blocked += 1
            self._waiting += 1
            try:
                limit = self.maxsize if self.policy == "block" else 2 * self.maxsize
                while len(dq) >= limit and self._thread.is_alive():
                    self._wake.set()
                    self._room.wait(0.05)
                dq.append(item)
                self.stats.queued += 1
            finally:
                self._waiting -= 1
        return True

    def __len__(self) -> int:
        return len(self._dq)

    def yield_if_keeping_up(self) -> None:
        """Consumers call this between items: :func:`yield_gil` while the backlog is short.

        Yielding after every item keeps the step path's latency low (the
        step thread gets the GIL back at once), but a producer that never
        releases the GIL would then starve the consumer. So once the backlog
        reaches ``yield_below`` items the consumer stops yielding and catches
        up, holding the GIL for up to the interpreter's switch interval at a
        time: the backlog stays near ``yield_below`` (what a kill -9 may lose
        beyond the last flush) instead of growing to ``maxsize``.
        """
        if len(self._dq) < self.yield_below:
            yield_gil()

    # -- consumer side ---------------------------------------------------------------
    def _run(self) -> None:
        dq, wake, stats = self._dq, self._wake, self.stats
        while True:
            wake.wait(self.tick)
            wake.clear()
            stats.max_depth = max(stats.max_depth, len(dq))
            while dq:
                self._busy = True
                items = []
                pop = dq.popleft
                try:
                    for _ in range(self.batch):
                        items.append(pop())
                except IndexError:
                    pass
                if self._waiting:
                    with self._room:
                        self._room.notify_all()
                try:
                    self._handle(items)
                    stats.handled += len(items)
                except Exception:
                    stats.lost += len(items)
                    if not self._failed_once:
                        self._failed_once = True
                        log.exception("%s: writing %d item(s) failed; they are lost (counted in stats.lost)",
                                      self.name, len(items))
                    else:
                        log.error("%s: writing %d more item(s) failed (%d lost so far)", self.name, len(items), stats.lost)
                self._busy = False
            if self._idle is not None:
                try:
                    self._idle()
                except Exception:
                    log.exception("%s: periodic work failed", self.name)
            if self._stopping and not dq:
                return

    # -- lifecycle -------------------------------------------------------------------
    def close(self, timeout: float = 30.0) -> bool:
        """Handle everything queued, then stop the thread; False (and the rest counted lost) on timeout."""
        self._stopping = True
        self._wake.set()
        self._thread.join(timeout)
        if self._thread.is_alive():
            left = len(self._dq)
            self.stats.lost += left
            log.error("%s: the writer did not finish within %g s; %d queued item(s) not written", self.name, timeout, left)
            return False
        return True

    def wait_empty(self, timeout: float = 30.0) -> bool:
        """Wait until the consumer has taken everything queued so far (bounded by ``timeout``)."""
        deadline = time.monotonic() + timeout
        while self._dq or self._busy:
            if time.monotonic() >= deadline or not self._thread.is_alive():
                return False
            self._wake.set()
            time.sleep(0.002)
        return True
