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
import math as _math
import mmap as _mmap
import struct as _struct
import subprocess as _subprocess
import sys as _sys
import tempfile as _tempfile
from pathlib import Path as _Path
from pathlib import PurePath as _PurePath

import msgpack as _msgpack

#: ring header: head (bytes written, producer), tail (bytes taken, consumer), flushed token, status version, status length
_HDR_WORDS = 5


def _header_words(mm) -> memoryview:
    """The ring header as native u64 words over the shared map: ``words[k] = v`` is one 8-byte store and
    ``words[k]`` one 8-byte load. Not ``struct.pack_into``: it zero-fills its target before writing, so the
    other process could read a head of 0 (seen in make bench: "the ring's head 0 is not within ...")."""
    return memoryview(mm)[: 8 * _HDR_WORDS].cast("Q")
_STATUS_AT = 64
_STATUS_SIZE = 64 * 1024
DEFAULT_RING_BYTES = 32 * 1024 * 1024
#: record: total length (8-aligned, 0: skip to the ring's start), op
_REC = _struct.Struct("<II")
#: a step (raw bytes and numbers), or a message (open, event, flush, stop: a u32 length, then msgpack; never pickle)
_OP_STEP, _OP_MSG = 1, 2
_MSG_LEN = _struct.Struct("<I")
#: step record: sid, request, reply lengths, has result, array count, t, seq, mono_ns, n, out_of_box
_STEP = _struct.Struct("<HIIBBdqqqq")
_ARR = _struct.Struct("<cBI")  # dtype char, ndim, item count; then ndim u32 dims, then the data (8-aligned)
_mono_ns = time.monotonic_ns  # CLOCK_MONOTONIC: the same clock in the service and the child
_RESULT_FIELDS = ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0", "weights", "fc_variance")


def _align8(n: int) -> int:
    return (n + 7) & ~7


# -- what crosses the process boundary: plain data only ---------------------------------------------------------
#
# Nothing the child reads from the ring or its stdin can run code: messages are msgpack (maps, lists, strings,
# numbers, bytes) plus numpy arrays of a few plain dtypes (an ext type holding bytes, dtype and shape), ROMs go as
# ``.arom`` files (read by the ROM loader, hostile input expected). The child decodes defensively: every length is
# checked against its record, only known record kinds and dtypes are taken; a malformed record is counted and
# skipped (``status["ring"]["malformed"]``), a ring whose framing is broken makes the child stop (fail closed).

#: dtypes of the arrays that cross the boundary (the step record's dtype chars, and the messages' dtype strings)
_DTYPES = {np.dtype(t).str: np.dtype(t) for t in (np.float64, np.float32, np.int64, np.int32, np.int16, np.int8,
                                                  np.uint64, np.uint32, np.uint16, np.uint8, np.bool_)}
_DTYPE_CHARS = {t.char.encode(): t for t in _DTYPES.values()}
_DTYPE_CHARS.update({np.dtype(np.longlong).char.encode(): np.dtype(np.longlong),
                     np.dtype(np.ulonglong).char.encode(): np.dtype(np.ulonglong)})
_DTYPE_CHARS = {c: t for c, t in _DTYPE_CHARS.items() if t.str in _DTYPES}
_EXT_NDARRAY = 1
_MAX_NDIM = 32
#: the largest message (open, event) and the largest spec on the child's stdin
_MAX_MSG_BYTES = 16 * 1024 * 1024
_MSG_KINDS = {"open": 4, "event": 5, "flush": 2, "stop": 1}  # kind -> number of items


class _Malformed(ValueError):
    """A record the child refuses (counted and skipped)."""


def _plain_array(a: np.ndarray):
    """An array as msgpack: an ext type (bytes, dtype, shape) for the plain dtypes, else a (nested) list."""
    if a.dtype.kind in "biuf" and a.dtype.newbyteorder("<").str in _DTYPES:
        a = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        return _msgpack.ExtType(_EXT_NDARRAY, _msgpack.packb([a.tobytes(), a.dtype.str, list(a.shape)],
                                                            use_bin_type=True))
    return a.tolist()


def _default(obj):
    """msgpack's hook for what it does not pack itself: numpy values, paths, sets, mappings; else ``str``."""
    if isinstance(obj, np.ndarray):
        return _plain_array(obj)
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, _PurePath):
        return str(obj)
    if isinstance(obj, (set, frozenset)):
        return list(obj)
    if isinstance(obj, Mapping):
        return dict(obj)
    return str(obj)


def _pack(obj) -> bytes:
    return _msgpack.packb(obj, use_bin_type=True, default=_default)


def _ext_hook(code: int, data: bytes):
    if code != _EXT_NDARRAY:
        raise _Malformed(f"unknown msgpack ext type {code}")
    try:
        raw, dt, shape = _msgpack.unpackb(data, raw=False, use_list=True)
    except (ValueError, TypeError, _msgpack.UnpackException) as e:
        raise _Malformed(f"bad array ({type(e).__name__})") from None
    t = _DTYPES.get(dt) if type(dt) is str else None
    if t is None or type(raw) is not bytes or type(shape) is not list or len(shape) > _MAX_NDIM or \
            not all(type(d) is int and 0 <= d < 2 ** 32 for d in shape):
        raise _Malformed("bad array (dtype, data or shape)")
    if _math.prod(shape) * t.itemsize != len(raw):
        raise _Malformed(f"bad array: {len(raw)} bytes for shape {shape} of {dt}")
    return np.frombuffer(raw, dtype=t).reshape(shape).copy()


def _unpack(data: bytes):
    """The value in ``data`` (plain data and arrays only); :class:`_Malformed` for anything else."""
    if len(data) > _MAX_MSG_BYTES:
        raise _Malformed(f"a message of {len(data)} bytes (limit {_MAX_MSG_BYTES})")
    try:
        return _msgpack.unpackb(data, raw=False, strict_map_key=False, use_list=True, ext_hook=_ext_hook)
    except _Malformed:
        raise
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, StackError, ValueError, ...)
        raise _Malformed(f"not one msgpack value ({type(e).__name__})") from None


def _check_message(obj) -> list:
    """``obj`` if it is a known message with items of the right types, else :class:`_Malformed`."""
    if type(obj) is not list or not obj or type(obj[0]) is not str or _MSG_KINDS.get(obj[0]) != len(obj):
        raise _Malformed("not a known message (open, event, flush, stop)")
    op = obj[0]
    if op == "open":
        ok = type(obj[1]) is str and type(obj[2]) is dict and type(obj[3]) is int
    elif op == "event":
        ok = type(obj[1]) is str and type(obj[2]) is str and type(obj[3]) is dict and type(obj[4]) is int
    elif op == "flush":
        ok = type(obj[1]) is int and 0 <= obj[1] < 2 ** 64
    else:
        ok = True
    if not ok:
        raise _Malformed(f"a malformed {op!r} message")
    return obj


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
            self._words = _header_words(self._mm)
        finally:
            os.close(fd)
        self._head = 0
        self._flush_token = 0
        self._status_cache: tuple[int, dict] = (-1, {})
        self.blocked = 0
        self._closed = False
        self._roms_sent: dict[str, int] = {}  # ROM key -> the number of its file (rom-<k>.arom)
        spec = {"ring": str(self._file), "dir": str(self._dir), "ring_bytes": self.ring_bytes, "status_size": status_size,
                "mcap": dict(mcap) if mcap is not None else None, "rerun": self._targets}
        env = dict(os.environ)
        env.setdefault("RERUN_ANALYTICS", "0")
        self._proc = _subprocess.Popen([_sys.executable, "-m", "aerorom_service.telemetry.worker", "--child"],
                                       stdin=_subprocess.PIPE, env=env, close_fds=True)
        self._proc.stdin.write(_pack(spec))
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
            words = self._words
            ver, n = words[3], words[4]
            if ver == self._status_cache[0]:
                return self._status_cache[1]
            if ver & 1:
                time.sleep(0.0001)
                continue
            blob = bytes(mm[_STATUS_AT:_STATUS_AT + n])
            if words[3] == ver:
                st = _json.loads(blob) if n else {}
                self._status_cache = (ver, st)
                return st
        return self._status_cache[1]

    @property
    def failure(self) -> str | None:
        """Why the MCAP log is not being written (as :attr:`McapRecorder.failure`), None while it is."""
        st = self._status()
        return st.get("mcap", {}).get("failure") or st.get("ring", {}).get("error")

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
        words = self._words
        tail = words[1]
        if cap - (head - tail) < need:
            self.blocked += 1
            if self.blocked & (self.blocked - 1) == 0:
                log.warning("recorder process: behind (ring of %d bytes full); the step path waited %d time(s) so "
                            "that no step is lost", cap, self.blocked)
            while cap - (head - words[1]) < need:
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
        self._words[0] = self._head

    def _put_message(self, obj: list) -> None:
        data = _pack(obj)
        if len(data) > _MAX_MSG_BYTES:
            raise ValueError(f"a telemetry {obj[0]!r} message of {len(data)} bytes (limit {_MAX_MSG_BYTES})")
        size = _align8(_REC.size + _MSG_LEN.size + len(data))
        with self._lock:
            if self._closed:
                raise RuntimeError("the recorder process is closed")
            at = self._reserve(size)
            _REC.pack_into(self._mm, at, size, _OP_MSG)
            p = at + _REC.size
            _MSG_LEN.pack_into(self._mm, p, len(data))
            p += _MSG_LEN.size
            self._mm[p:p + len(data)] = data
            self._publish()

    def step(self, sid: str, request: bytes, reply: bytes, t: float, seq: int, result) -> None:
        sb = sid.encode()
        arrays = []
        if result is not None:
            for f in _RESULT_FIELDS:
                a = getattr(result, f, None)
                if a is not None:
                    a = np.ascontiguousarray(a)
                    if not a.dtype.isnative:
                        a = a.astype(a.dtype.newbyteorder("="))
                    if a.dtype.char.encode() not in _DTYPE_CHARS:
                        raise ValueError(f"step result {f}: dtype {a.dtype} does not cross to the recorder process")
                arrays.append(a)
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
            k = self._roms_sent.get(key)
            if k is None:  # once per ROM: the child loads its .arom file (with the ROM loader's checks)
                from ..rom.file import rom_bytes

                k = len(self._roms_sent)
                path = self._dir / f"rom-{k}.arom"
                tmp = path.with_suffix(".tmp")
                tmp.write_bytes(rom_bytes(rom))
                os.replace(tmp, path)
                self._roms_sent[key] = k
            info["_rom_file"] = f"rom-{k}.arom"  # a name in the ring's folder, nothing else
        self._put_message(["open", str(sid), info, _mono_ns()])

    def event(self, sid: str, kind: str, detail: Mapping) -> None:
        self._put_message(["event", str(sid), str(kind), dict(detail), _mono_ns()])

    def flush(self, timeout: float = 30.0) -> bool:
        """Everything handed over so far written by the recorders (their ``flush``); True when done in time."""
        self._flush_token += 1
        token = self._flush_token
        self._put_message(["flush", token])
        deadline = time.monotonic() + timeout
        while self._words[2] < token:
            if time.monotonic() > deadline or self._proc.poll() is not None:
                return False
            time.sleep(0.001)
        return True

    def close(self, timeout: float = 60.0) -> None:
        """Hand over a stop, wait for the child to close the recorders and exit. Idempotent."""
        if self._closed:
            return
        try:
            self._put_message(["stop"])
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
            self.words = _header_words(self.mm)
        finally:
            os.close(fd)
        self.cap = spec["ring_bytes"]
        self.ver = 0
        self.mcap = self.rerun = None
        self.roms: dict[str, Any] = {}
        self.status: dict = {}
        self.malformed = 0
        self.ring_error: str | None = None

    def write_status(self) -> None:
        st = {"ready": True}
        if self.malformed or self.ring_error:
            st["ring"] = {"malformed": self.malformed, "error": self.ring_error}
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
        self.words[3] = self.ver
        mm[_STATUS_AT:_STATUS_AT + len(blob)] = blob
        self.words[4] = len(blob)
        self.ver += 1
        self.words[3] = self.ver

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

    def _rom(self, name) -> tuple:
        """The ROM of the file ``name`` (``rom-<k>.arom`` in the ring's folder) and its bytes, loaded once."""
        got = self.roms.get(name)
        if got is None:
            import re

            from ..rom.file import MAX_FILE_BYTES, rom_from_bytes

            if type(name) is not str or not re.fullmatch(r"rom-[0-9]{1,9}\.arom", name):
                raise _Malformed(f"an open names the ROM file {str(name)[:80]!r}")
            path = os.path.join(self.spec["dir"], name)
            with open(path, "rb") as f:
                data = f.read(MAX_FILE_BYTES + 1)
            got = self.roms[name] = (rom_from_bytes(data, source=name), data)  # RomError: refused, not run
        return got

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

    def _step(self, at: int, size: int | None = None) -> None:
        """Hand the step record at ``at`` to the recorders; :class:`_Malformed` (nothing handed) for a bad one."""
        mm = self.mm
        if size is None:
            size = _REC.unpack_from(mm, at)[0]
        end = at + size
        p = at + _REC.size
        if p + _STEP.size > end:
            raise _Malformed("a step record shorter than its header")
        nsid, nreq, nrep, has, narr, t, seq, ts, n, oob = _STEP.unpack_from(mm, p)
        p += _STEP.size
        if p + nsid + nreq + nrep > end or narr > len(_RESULT_FIELDS) or has > 1:
            raise _Malformed("a step record whose lengths exceed it")
        try:
            sid = bytes(mm[p:p + nsid]).decode()
        except UnicodeDecodeError:
            raise _Malformed("a step record whose session id is not UTF-8") from None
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
                if p + _ARR.size > end:
                    raise _Malformed("a step record whose arrays exceed it")
                ch, ndim, count = _ARR.unpack_from(mm, p)
                if ch == b"-":
                    setattr(result, f, None)
                    p += _align8(_ARR.size)
                    continue
                dt = _DTYPE_CHARS.get(ch)
                if dt is None or ndim > _MAX_NDIM or p + _ARR.size + 4 * ndim > end:
                    raise _Malformed(f"a step record with an array of dtype {ch!r}, {ndim} dimensions")
                shape = _struct.unpack_from(f"<{ndim}I", mm, p + _ARR.size)
                p += _align8(_ARR.size + 4 * ndim)
                nb = count * dt.itemsize
                if _math.prod(shape) != count or p + nb > end:
                    raise _Malformed(f"a step record with an array of shape {shape} and {count} items")
                setattr(result, f, np.frombuffer(bytes(mm[p:p + nb]), dtype=dt).reshape(shape))
                p += _align8(nb)
            for f in _RESULT_FIELDS[narr:]:
                setattr(result, f, None)
        if self.mcap is not None:  # the service's time stamp, not the child's: the log's times are the steps'
            self._guard(self.mcap._put, ("step", sid, req, rep, t, seq, result, ts))
        if self.rerun is not None:
            self._guard(self.rerun.step, sid, req, rep, t, seq, result)

    def _message(self, at: int, size: int) -> list:
        """The message record at ``at``, decoded (plain data only) and checked; :class:`_Malformed` else."""
        p = at + _REC.size
        if p + _MSG_LEN.size > at + size:
            raise _Malformed("a message record shorter than its header")
        (n,) = _MSG_LEN.unpack_from(self.mm, p)
        p += _MSG_LEN.size
        if p + n > at + size:
            raise _Malformed(f"a message of {n} bytes in a record of {size}")
        return _check_message(_unpack(bytes(self.mm[p:p + n])))

    def _other(self, obj: list) -> bool:
        op = obj[0]
        if op == "open":
            _, sid, info, ts = obj
            name = info.pop("_rom_file", None)
            if name is not None:
                rom, data = self._rom(name)
                info["rom"] = rom
                h = str(info.get("content_hash") or "")
                if self.mcap is not None and h and h == rom.content_hash:  # the log embeds the service's bytes
                    self.mcap._rom_bytes.setdefault(h, data)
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
            self.words[2] = obj[1]
        elif op == "stop":
            return True
        return False

    def _refused(self, why: str) -> None:
        self.malformed += 1
        if self.malformed & (self.malformed - 1) == 0:
            log.error("recorder process: record refused and skipped (%d so far): %s", self.malformed,
                      why.splitlines()[0] if why else "?")

    def _fail_closed(self, why: str) -> None:
        self.ring_error = f"the recorder process stopped: its ring is corrupt ({why})"
        log.error("recorder process: %s", self.ring_error)

    def run(self) -> None:
        """Take records until "stop", or until the parent is gone and the ring is empty; then close the recorders."""
        mm, cap, words = self.mm, self.cap, self.words
        parent = os.getppid()
        tail = 0
        last_status = time.monotonic()
        idle = 0
        stop = False
        while not stop:
            head = words[0]
            if head == tail:
                now = time.monotonic()
                if now - last_status >= 0.05:
                    self.write_status()
                    last_status = now
                if os.getppid() != parent:  # the service is gone, and everything it handed over is taken
                    if words[0] == tail:
                        log.warning("recorder process: the service is gone; closing the logs")
                        break
                    continue
                idle += 1
                time.sleep(0.001 if idle < 100 else 0.005)  # what waits here is not due: nobody waits for it
                continue
            idle = 0
            if head < tail or head - tail > cap:
                self._fail_closed(f"the ring's head {head} is not within {cap} bytes after its tail {tail}")
                break
            while tail < head:
                pos = tail % cap
                if cap - pos < _REC.size:
                    tail += cap - pos
                    continue
                size, op = _REC.unpack_from(mm, self.ring_at + pos)
                if size == 0:
                    tail += cap - pos
                    continue
                if size < _REC.size or size & 7 or size > cap // 2 or pos + size > cap or tail + size > head:
                    # where the next record starts is not known: nothing after this can be trusted
                    self._fail_closed(f"a record of {size} bytes at {pos} (ring of {cap}, {head - tail} to take)")
                    stop = True
                    break
                at = self.ring_at + pos
                try:
                    if op == _OP_STEP:
                        self._step(at, size)
                    elif op == _OP_MSG:
                        stop = self._other(self._message(at, size))
                    else:
                        raise _Malformed(f"a record of unknown kind {op}")
                except _Malformed as e:
                    self._refused(str(e))
                except Exception as e:  # e.g. a ROM file the loader refuses (RomError): the record is skipped
                    self._refused(f"{type(e).__name__}: {e}")
                tail += size
                words[1] = tail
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
        if self.ring_error:
            raise SystemExit(3)


def _check_spec(spec) -> dict:
    """The child's start message (ring, folder, sizes, recorders' arguments) if its types are right."""
    if type(spec) is not dict:
        raise _Malformed("not a map")
    types = {"ring": (str,), "dir": (str,), "ring_bytes": (int,), "status_size": (int,), "mcap": (dict, type(None)),
             "rerun": (list,)}
    for k, ts in types.items():
        if type(spec.get(k)) not in ts:
            raise _Malformed(f"{k!r} is {type(spec.get(k)).__name__}")
    if not (0 < spec["ring_bytes"] < 2 ** 48 and 0 < spec["status_size"] < 2 ** 32) or spec["ring_bytes"] & 7:
        raise _Malformed("bad sizes")
    if not all(type(t) is str for t in spec["rerun"]) or \
            (spec["mcap"] is not None and not all(type(k) is str for k in spec["mcap"])):
        raise _Malformed("bad recorder arguments")
    return spec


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
    try:
        spec = _check_spec(_unpack(_sys.stdin.buffer.read(_MAX_MSG_BYTES + 1)))
    except _Malformed as e:
        print(f"aerorom recorder process: refused its start message: {e}", file=_sys.stderr)
        return 2
    c = _Child(spec)
    c.start()
    c.run()
    return 0


if __name__ == "__main__":
    if _sys.argv[1:2] == ["--child"]:
        _sys.exit(_child_main())
