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
from typing import Any, Callable, Iterable, Mapping

import numpy as np

__all__ = ["Backlog", "BacklogStats", "POLICIES", "yield_gil", "RecorderProcess"]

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


# == Recording in a child process ===========================================================================
#
# ``RecorderProcess`` is a Recorder whose recorders (MCAP, Rerun) run in a child process of their own, fed through
# a ring of raw records in shared memory (an mmap of a file in /dev/shm). The step thread only copies bytes and
# numbers into the ring (no encoding, no Python object handed over); the child has its own interpreter and GIL, so
# its encoding, compression and writing can never hold the step thread's GIL. See docs/telemetry.md.

import json as _json
import mmap as _mmap
import pickle as _pickle
import struct as _struct
import subprocess as _subprocess
import sys as _sys
import tempfile as _tempfile
from pathlib import Path as _Path

#: ring header: head (bytes written, producer), tail (bytes taken, consumer), flushed token, status version, status length
_HDR = _struct.Struct("<QQQQQ")
_STATUS_AT = 64
_STATUS_SIZE = 64 * 1024
DEFAULT_RING_BYTES = 32 * 1024 * 1024
#: record: total length (8-aligned, 0: skip to the ring's start), op
_REC = _struct.Struct("<II")
_OP_STEP, _OP_PICKLE = 1, 2
#: step record: sid, request, reply lengths, has result, array count, t, seq, mono_ns, n, out_of_box
_STEP = _struct.Struct("<HIIBBdqqqq")
_ARR = _struct.Struct("<cBI")  # dtype char, ndim, item count; then ndim u32 dims, then the data (8-aligned)
_mono_ns = time.monotonic_ns  # CLOCK_MONOTONIC: the same clock in the service and the child
_RESULT_FIELDS = ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0", "weights", "fc_variance")


def _align8(n: int) -> int:
    return (n + 7) & ~7


class _Result:
    """A step result rebuilt in the child from the ring (the fields recorders read, same values and dtypes)."""

    __slots__ = ("n", "out_of_box") + _RESULT_FIELDS


class _Proxy:
    """What the service and ``aerorom serve`` read of one recorder living in the child: its ``stats()``."""

    kind = ""

    def __init__(self, owner: "RecorderProcess"):
        self._owner = owner

    def stats(self) -> dict:
        return dict(self._owner._status().get(self.kind, {}).get("stats", {}))

    def flush(self, timeout: float = 30.0) -> bool:
        return self._owner.flush(timeout)


class _McapProxy(_Proxy):
    """The MCAP recorder in the child: ``stats()``, ``files``, ``path``, ``failure``, ``durable_steps``."""

    kind = "mcap"

    @property
    def files(self) -> list:
        return [_Path(p) for p in self._owner._status().get("mcap", {}).get("files", [])]

    @property
    def path(self):
        f = self.files
        return f[-1] if f else None

    @property
    def durable_steps(self) -> int:
        return int(self.stats().get("durable_steps", 0))

    @property
    def failure(self) -> str | None:
        return self._owner.failure


class _RerunProxy(_Proxy):
    """The Rerun stream in the child: ``stats()``, ``targets``."""

    kind = "rerun"

    @property
    def targets(self) -> list:
        from .rerun_stream import parse_target

        return [parse_target(t) for t in self._owner._targets]


class RecorderProcess:
    """The MCAP recorder and the Rerun stream in a child process, fed through a shared-memory ring.

    ``mcap``: keyword arguments of :class:`~.mcap_recorder.McapRecorder` (``directory`` among them), or None;
    ``rerun``: Rerun targets (may be empty). Raises ``OSError`` or ``RuntimeError`` as the recorders would when
    the child cannot start them. ``.recorders`` holds one proxy per recorder (``stats()``, ``files``,
    ``failure`` for MCAP, ``targets`` for Rerun). Steps are never dropped here: when the ring is full the
    producer waits for room (``blocked``), as the MCAP recorder's queue did; the Rerun stream in the child
    keeps its own policy (skip, counted).

    If the service dies, the child notices (its parent is gone), takes everything already in the ring,
    closes the recorders (the MCAP file gets its summary and footer) and removes the ring.
    """

    def __init__(self, mcap: Mapping | None = None, rerun: Iterable[str] = (), *, ring_bytes: int = DEFAULT_RING_BYTES,
                 start_timeout: float = 120.0):
        self._targets = [str(t) for t in (rerun or ())]
        self._lock = threading.Lock()
        status_size, ring_bytes = _STATUS_SIZE, int(ring_bytes)
        try:  # a file-size limit (RLIMIT_FSIZE) applies to the ring's file too: keep under it
            import resource

            limit = resource.getrlimit(resource.RLIMIT_FSIZE)[0]
            if limit != resource.RLIM_INFINITY and _STATUS_AT + status_size + ring_bytes > limit:
                status_size = min(status_size, max(4096, limit // 8))
                ring_bytes = limit - _STATUS_AT - status_size
        except (ImportError, OSError, ValueError):
            pass
        self.ring_bytes = ring_bytes & ~7
        self._status_size = status_size
        self._ring_at = _STATUS_AT + status_size
        folder = _Path("/dev/shm") if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
        self._dir = _Path(_tempfile.mkdtemp(prefix="aerorom-rec-", dir=folder))
        self._file = self._dir / "ring"
        with open(self._file, "wb") as f:
            f.truncate(self._ring_at + self.ring_bytes)
        fd = os.open(self._file, os.O_RDWR)
        try:
            self._mm = _mmap.mmap(fd, self._ring_at + self.ring_bytes)
        finally:
            os.close(fd)
        self._head = 0
        self._flush_token = 0
        self._status_cache: tuple[int, dict] = (-1, {})
        self.blocked = 0
        self._closed = False
        self._roms_sent: set[str] = set()
        spec = {"ring": str(self._file), "dir": str(self._dir), "ring_bytes": self.ring_bytes, "status_size": status_size,
                "mcap": dict(mcap) if mcap is not None else None, "rerun": self._targets}
        env = dict(os.environ)
        env.setdefault("RERUN_ANALYTICS", "0")
        self._proc = _subprocess.Popen([_sys.executable, "-m", "aerorom_service.telemetry.worker", "--child"],
                                       stdin=_subprocess.PIPE, env=env, close_fds=True)
        self._proc.stdin.write(_pickle.dumps(spec))
        self._proc.stdin.close()
        deadline = time.monotonic() + start_timeout
        while True:
            st = self._status()
            if st.get("ready") or st.get("error"):
                break
            if self._proc.poll() is not None or time.monotonic() > deadline:
                self._cleanup()
                raise RuntimeError(f"the recorder process did not start (exit code {self._proc.poll()})")
            time.sleep(0.005)
        if st.get("error"):
            self._proc.wait(30)
            self._cleanup()
            e = st["error"]
            if e.get("type") == "OSError":
                raise OSError(e.get("errno") or 0, e.get("strerror") or e.get("message"), e.get("filename"))
            if e.get("type") == "ValueError":
                raise ValueError(e.get("message"))
            raise RuntimeError(e.get("message"))
        self.recorders = ([_McapProxy(self)] if mcap is not None else []) + \
            ([_RerunProxy(self)] if self._targets else [])

    def __len__(self) -> int:
        return len(self.recorders)

    # -- status (written by the child, seqlock) -------------------------------------------------------------
    def _status(self) -> dict:
        mm = self._mm
        for _ in range(100):
            _h, _t, _f, ver, n = _HDR.unpack_from(mm, 0)
            if ver == self._status_cache[0]:
                return self._status_cache[1]
            if ver & 1:
                time.sleep(0.0001)
                continue
            blob = bytes(mm[_STATUS_AT:_STATUS_AT + n])
            if _HDR.unpack_from(mm, 0)[3] == ver:
                st = _json.loads(blob) if n else {}
                self._status_cache = (ver, st)
                return st
        return self._status_cache[1]

    @property
    def failure(self) -> str | None:
        """Why the MCAP log is not being written (as :attr:`McapRecorder.failure`), None while it is."""
        return self._status().get("mcap", {}).get("failure")

    # -- producer side ----------------------------------------------------------------------------------------
    def _reserve(self, size: int) -> int:
        """Room for a record of ``size`` bytes (8-aligned); its offset in the map. Waits while the ring is full."""
        cap = self.ring_bytes
        if size > cap // 2:
            raise ValueError(f"a telemetry record of {size} bytes does not fit the ring of {cap}")
        head = self._head
        pos = head % cap
        skip = cap - pos if pos + size > cap else 0
        need = skip + size
        mm = self._mm
        tail = _struct.unpack_from("<Q", mm, 8)[0]
        if cap - (head - tail) < need:
            self.blocked += 1
            if self.blocked & (self.blocked - 1) == 0:
                log.warning("recorder process: behind (ring of %d bytes full); the step path waited %d time(s) so "
                            "that no step is lost", cap, self.blocked)
            while cap - (head - _struct.unpack_from("<Q", mm, 8)[0]) < need:
                if self._proc.poll() is not None:
                    raise RuntimeError(f"the recorder process ended (exit code {self._proc.returncode})")
                time.sleep(0.0005)
        if skip:
            _REC.pack_into(mm, self._ring_at + pos, 0, 0)
            head += skip
            pos = 0
        self._head = head + size
        return self._ring_at + pos

    def _publish(self) -> None:
        _struct.pack_into("<Q", self._mm, 0, self._head)

    def _put_pickled(self, obj) -> None:
        data = _pickle.dumps(obj, protocol=5)
        size = _align8(_REC.size + len(data))
        with self._lock:
            if self._closed:
                raise RuntimeError("the recorder process is closed")
            at = self._reserve(size)
            _REC.pack_into(self._mm, at, size, _OP_PICKLE)
            self._mm[at + _REC.size:at + _REC.size + len(data)] = data
            self._publish()

    def step(self, sid: str, request: bytes, reply: bytes, t: float, seq: int, result) -> None:
        sb = sid.encode()
        arrays = []
        if result is not None:
            for f in _RESULT_FIELDS:
                a = getattr(result, f, None)
                arrays.append(None if a is None else np.ascontiguousarray(a))
        size = _REC.size + _STEP.size + len(sb) + len(request) + len(reply)
        size = _align8(size)
        for a in arrays:
            size += _align8(_ARR.size + 4 * (a.ndim if a is not None else 0)) + (_align8(a.nbytes) if a is not None else 0)
        ts = _mono_ns()
        with self._lock:
            if self._closed:
                raise RuntimeError("the recorder process is closed")
            mm = self._mm
            at = self._reserve(size)
            _REC.pack_into(mm, at, size, _OP_STEP)
            p = at + _REC.size
            if result is None:
                _STEP.pack_into(mm, p, len(sb), len(request), len(reply), 0, 0, t, seq, ts, 0, 0)
            else:
                _STEP.pack_into(mm, p, len(sb), len(request), len(reply), 1, len(arrays), t, seq, ts,
                                int(result.n), int(result.out_of_box))
            p += _STEP.size
            for b in (sb, request, reply):
                mm[p:p + len(b)] = b
                p += len(b)
            p = at + _align8(p - at)
            for a in arrays:
                if a is None:
                    _ARR.pack_into(mm, p, b"-", 0, 0)
                    p += _align8(_ARR.size)
                    continue
                _ARR.pack_into(mm, p, a.dtype.char.encode(), a.ndim, a.size)
                _struct.pack_into(f"<{a.ndim}I", mm, p + _ARR.size, *a.shape)
                p += _align8(_ARR.size + 4 * a.ndim)
                mm[p:p + a.nbytes] = a.data.cast("B") if a.ndim else a.tobytes()
                p += _align8(a.nbytes)
            self._publish()

    def session_opened(self, sid: str, info: Mapping) -> None:
        info = dict(info)
        rom = info.pop("rom", None)
        h = str(info.get("content_hash") or "")
        if rom is not None:
            key = h or f"id{id(rom)}"
            path = self._dir / f"rom-{key}.pickle"
            if key not in self._roms_sent:  # once per ROM: the child loads it from this file
                tmp = path.with_suffix(".tmp")
                tmp.write_bytes(_pickle.dumps(rom, protocol=5))
                os.replace(tmp, path)
                self._roms_sent.add(key)
            info["_rom_file"] = str(path)
        self._put_pickled(("open", sid, info, _mono_ns()))

    def event(self, sid: str, kind: str, detail: Mapping) -> None:
        self._put_pickled(("event", sid, kind, dict(detail), _mono_ns()))

    def flush(self, timeout: float = 30.0) -> bool:
        """Everything handed over so far written by the recorders (their ``flush``); True when done in time."""
        self._flush_token += 1
        token = self._flush_token
        self._put_pickled(("flush", token))
        deadline = time.monotonic() + timeout
        while _HDR.unpack_from(self._mm, 0)[2] < token:
            if time.monotonic() > deadline or self._proc.poll() is not None:
                return False
            time.sleep(0.001)
        return True

    def close(self, timeout: float = 60.0) -> None:
        """Hand over a stop, wait for the child to close the recorders and exit. Idempotent."""
        if self._closed:
            return
        try:
            self._put_pickled(("stop",))
        except RuntimeError:
            pass
        self._closed = True
        try:
            self._proc.wait(timeout)
        except _subprocess.TimeoutExpired:
            log.error("recorder process: not done within %g s; it goes on in the background (pid %d)", timeout,
                      self._proc.pid)
            return
        self._status_cache = (-1, {})
        self._status()
        self._cleanup()

    def _cleanup(self) -> None:
        import shutil

        shutil.rmtree(self._dir, ignore_errors=True)


# -- the child ----------------------------------------------------------------------------------------------------

class _Child:
    def __init__(self, spec: dict):
        self.spec = spec
        self.status_size = spec["status_size"]
        self.ring_at = _STATUS_AT + self.status_size
        fd = os.open(spec["ring"], os.O_RDWR)
        try:
            self.mm = _mmap.mmap(fd, self.ring_at + spec["ring_bytes"])
        finally:
            os.close(fd)
        self.cap = spec["ring_bytes"]
        self.ver = 0
        self.mcap = self.rerun = None
        self.roms: dict[str, Any] = {}
        self.status: dict = {}

    def write_status(self) -> None:
        st = {"ready": True}
        if self.mcap is not None:
            s = self.mcap.stats()
            st["mcap"] = {"stats": s, "files": s["files"], "failure": self.mcap.failure}
        if self.rerun is not None:
            st["rerun"] = {"stats": self.rerun.stats()}
        self._write(st)

    def _write(self, st: dict) -> None:
        blob = _json.dumps(st, default=str).encode()
        if len(blob) > self.status_size and "rerun" in st:  # the per-session skip counts of many sessions
            st["rerun"]["stats"].pop("skipped_by_session", None)
            blob = _json.dumps(st, default=str).encode()
        if len(blob) > self.status_size:
            raise ValueError(f"the recorder status ({len(blob)} bytes) does not fit its {self.status_size}")
        mm = self.mm
        self.ver += 1  # odd: being written
        _struct.pack_into("<Q", mm, 24, self.ver)
        mm[_STATUS_AT:_STATUS_AT + len(blob)] = blob
        _struct.pack_into("<Q", mm, 32, len(blob))
        self.ver += 1
        _struct.pack_into("<Q", mm, 24, self.ver)

    def start(self) -> None:
        spec = self.spec
        try:
            if spec["mcap"] is not None:
                from .mcap_recorder import McapRecorder

                m = dict(spec["mcap"])
                self.mcap = McapRecorder(m.pop("directory", None), **m)
            if spec["rerun"]:
                from .rerun_stream import RerunStreamer

                self.rerun = RerunStreamer(spec["rerun"])
        except Exception as e:
            err = {"type": type(e).__name__ if isinstance(e, (OSError, ValueError)) else "RuntimeError",
                   "message": str(e)}
            if isinstance(e, OSError):
                err.update(type="OSError", errno=e.errno, strerror=e.strerror, filename=e.filename)
            self._write({"error": err})
            if self.mcap is not None:
                self.mcap.close()
            raise SystemExit(2)
        self.recs = [r for r in (self.mcap, self.rerun) if r is not None]
        self.write_status()

    def _rom(self, path: str):
        rom = self.roms.get(path)
        if rom is None:
            with open(path, "rb") as f:
                rom = self.roms[path] = _pickle.load(f)
        return rom

    @staticmethod
    def _guard(fn, *args) -> None:
        try:
            fn(*args)
        except Exception:
            log.exception("recorder process: %s failed", getattr(fn, "__qualname__", fn))

    def _each(self, name: str, *args) -> None:
        for r in self.recs:
            try:
                getattr(r, name)(*args)
            except Exception:
                log.exception("recorder %s: %s failed", type(r).__name__, name)

    def _step(self, at: int) -> None:
        mm = self.mm
        p = at + _REC.size
        nsid, nreq, nrep, has, narr, t, seq, ts, n, oob = _STEP.unpack_from(mm, p)
        p += _STEP.size
        sid = bytes(mm[p:p + nsid]).decode()
        p += nsid
        req = bytes(mm[p:p + nreq])
        p += nreq
        rep = bytes(mm[p:p + nrep])
        p += nrep
        p = at + _align8(p - at)
        result = None
        if has:
            result = _Result()
            result.n, result.out_of_box = n, oob
            for f in _RESULT_FIELDS[:narr]:
                ch, ndim, count = _ARR.unpack_from(mm, p)
                if ch == b"-":
                    setattr(result, f, None)
                    p += _align8(_ARR.size)
                    continue
                shape = _struct.unpack_from(f"<{ndim}I", mm, p + _ARR.size)
                p += _align8(_ARR.size + 4 * ndim)
                dt = np.dtype(ch.decode())
                nb = count * dt.itemsize
                setattr(result, f, np.frombuffer(bytes(mm[p:p + nb]), dtype=dt).reshape(shape))
                p += _align8(nb)
            for f in _RESULT_FIELDS[narr:]:
                setattr(result, f, None)
        if self.mcap is not None:  # the service's time stamp, not the child's: the log's times are the steps'
            self._guard(self.mcap._put, ("step", sid, req, rep, t, seq, result, ts))
        if self.rerun is not None:
            self._guard(self.rerun.step, sid, req, rep, t, seq, result)

    def _other(self, obj: tuple) -> bool:
        op = obj[0]
        if op == "open":
            _, sid, info, ts = obj
            path = info.pop("_rom_file", None)
            if path:
                info["rom"] = self._rom(path)
            if self.mcap is not None:
                self._guard(self.mcap._put, ("open", sid, dict(info), ts))
            if self.rerun is not None:
                self._guard(self.rerun.session_opened, sid, info)
        elif op == "event":
            _, sid, kind, detail, ts = obj
            if self.mcap is not None:
                self._guard(self.mcap._put, ("event", sid, kind, dict(detail), ts))
            if self.rerun is not None:
                self._guard(self.rerun.event, sid, kind, detail)
        elif op == "flush":
            self._each("flush")
            _struct.pack_into("<Q", self.mm, 16, obj[1])
        elif op == "stop":
            return True
        return False

    def run(self) -> None:
        """Take records until "stop", or until the parent is gone and the ring is empty; then close the recorders."""
        mm, cap = self.mm, self.cap
        parent = os.getppid()
        tail = 0
        last_status = time.monotonic()
        idle = 0
        stop = False
        while not stop:
            head = _struct.unpack_from("<Q", mm, 0)[0]
            if head == tail:
                now = time.monotonic()
                if now - last_status >= 0.05:
                    self.write_status()
                    last_status = now
                if os.getppid() != parent:  # the service is gone, and everything it handed over is taken
                    if _struct.unpack_from("<Q", mm, 0)[0] == tail:
                        log.warning("recorder process: the service is gone; closing the logs")
                        break
                    continue
                idle += 1
                time.sleep(0.001 if idle < 100 else 0.005)  # what waits here is not due: nobody waits for it
                continue
            idle = 0
            while tail < head:
                pos = tail % cap
                if cap - pos < _REC.size:
                    tail += cap - pos
                    continue
                size, op = _REC.unpack_from(mm, self.ring_at + pos)
                if size == 0:
                    tail += cap - pos
                    continue
                at = self.ring_at + pos
                try:
                    if op == _OP_STEP:
                        self._step(at)
                    else:
                        obj = _pickle.loads(bytes(mm[at + _REC.size:at + size]))
                        stop = self._other(obj)
                except Exception:
                    log.exception("recorder process: a record could not be handled")
                tail += size
                _struct.pack_into("<Q", mm, 8, tail)
                if stop:
                    break
            now = time.monotonic()
            if now - last_status >= 0.05:
                self.write_status()
                last_status = now
        for r in self.recs:
            try:
                r.close()
            except Exception:
                log.exception("recorder %s: close failed", type(r).__name__)
        self.write_status()
        if os.getppid() != parent:
            import shutil

            shutil.rmtree(self.spec["dir"], ignore_errors=True)


def _child_main() -> int:
    import signal

    # the service's signals are for the service: the child stops at its "stop" record or when the service is gone
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, signal.SIG_IGN)
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:  # throughput, not latency: on a busy machine the service's step thread gets the CPU first
        os.nice(10)
    except OSError:
        pass
    spec = _pickle.loads(_sys.stdin.buffer.read())
    c = _Child(spec)
    c.start()
    c.run()
    return 0


if __name__ == "__main__":
    if _sys.argv[1:2] == ["--child"]:
        _sys.exit(_child_main())
