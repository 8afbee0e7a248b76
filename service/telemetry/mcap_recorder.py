"""The MCAP recorder: every session, step and event of a service instance in one replayable log.

:class:`McapRecorder` implements :class:`~aerorom_service.telemetry.interface.Recorder`.
The layout (topics, schemas, encodings) is in :mod:`.channels` and
``docs/telemetry.md``. Each file holds:

* a metadata record ``aerorom`` (format, service version, protocol version,
  encoding, instance, configuration as JSON, start time, file index) and one
  ``aerorom.rom`` per embedded ROM (id, name, content hash, attachment);
* each ROM served to a session, as an attachment ``roms/<hash>.arom`` (the
  ``.arom`` file's bytes), so the log alone is enough to replay and verify;
* per session: inputs, outputs, errors, corrections and events channels,
  by default in the named layout (``/rom/<rom>/s<k>/...``, values keyed by
  the ROM's names, JSON with a JSON Schema per channel: what Foxglove plots
  by name); ``layout="legacy"`` writes the format-1 layout
  (``/sessions/{sid}/...``, positional arrays, msgpack wire bytes verbatim).

**Off the step path.** ``step`` and the others put a tuple on a bounded
queue (:class:`~.worker.Backlog`, policy ``block``) and return; a writer
thread encodes, writes and flushes. When the queue is full the service's
step thread waits for room: the log never loses a step, and a disk slower
than the step rate slows the service to the disk's pace once ``queue_size``
steps are waiting (``stats()["blocked"]`` counts the waits, and each episode
is logged).

**Crash safety.** Chunks are small (``chunk_size``, default 64 KiB) and the
writer flushes to the operating system at least every ``flush_interval``
seconds (default 0.1 s) while there is something new, also under a
sustained load. A ``kill -9`` of the service therefore loses at most the
steps handed to ``step()`` in the last ``flush_interval + tick`` seconds
(0.12 s by default) before the kill, plus the writer's backlog, which it
keeps under about 256 steps (:meth:`~.worker.Backlog.yield_if_keeping_up`);
only a disk slower than the step rate lets the backlog grow, up to
``queue_size``, and the log says so. ``stats()["durable_steps"]`` is the
count already flushed. The file is then
truncated (no summary, no footer): ``aerorom recover`` rewrites it as a valid
MCAP file. ``fsync=True`` also survives power loss to the same bound, at the
cost of an ``fsync`` per flush.

**Write errors** (disk full, a file-size limit, the file or its folder
deleted: noticed at the next flush, as writes to a deleted file succeed
and go nowhere): the first ``OSError`` of the writer sets :attr:`McapRecorder.failure` (a message
naming the file and the error), abandons that file as it stands (truncated:
``aerorom recover`` salvages it) and counts in ``stats()["steps_lost"]``
the steps handed to the writer but not yet flushed, plus every step queued
while the failure lasts (their sessions' bookkeeping is kept). Every
``retry_interval`` seconds it tries to start the next file; once that works
``failure`` is None again and the new file re-announces the open sessions,
as after a rotation. The service reads ``failure`` to apply its
``--on-record-error`` policy (docs/reliability.md).

**Rotation.** With ``max_bytes`` or ``max_seconds`` the recorder finishes the
current file and starts the next one (``<stem>-001.mcap``, ...). Each file
is self-describing: it repeats the metadata, embeds the ROMs of the sessions
still open and repeats their ``open`` events (``continued: true``,
``next_seq``); replay joins a session's files when given all of them.
"""

from __future__ import annotations

import errno
import io
import json
import logging
import os
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any, Callable, Mapping

from . import channels as C
from .interface import plain_info
from .worker import Backlog

__all__ = ["McapRecorder", "DEFAULT_CHUNK_SIZE", "DEFAULT_FLUSH_INTERVAL", "DEFAULT_QUEUE_SIZE"]

log = logging.getLogger("aerorom.telemetry")

DEFAULT_CHUNK_SIZE = 64 * 1024
DEFAULT_FLUSH_INTERVAL = 0.1
DEFAULT_QUEUE_SIZE = 8192
_TICK = 0.02
_mono_ns = time.monotonic_ns


def _version() -> str:
    from .. import __version__

    return __version__


@dataclass
class _Session:
    info: dict
    slug: str = "unknown"  # named layout: the ROM's topic level and the session's ordinal among its sessions
    ordinal: int = 0
    names: Any = None  # named layout: channels.session_names(info)
    exchanges: int = 0  # MCAP sequence of the session's request/reply pairs
    next_seq: int = 1
    steps: int = 0
    last_mask: int = 0
    extra: dict = field(default_factory=dict)


class McapRecorder:
    """Record sessions to MCAP files under ``directory`` (or at ``path``); see the module docstring.

    ``service``: what the ``aerorom`` metadata record says of the service
    (``version``, ``instance``, ``config`` (a mapping), anything else as
    strings). ``encoding``: ``"json"`` (the default: Foxglove and PlotJuggler
    read it) or ``"msgpack"``. ``layout``: ``"named"`` (the default) or
    ``"legacy"`` (format 1; with msgpack, the wire bytes verbatim); see
    :mod:`.channels`.
    ``opener(path) -> binary file`` is how files are opened (tests pass a
    slow one).
    """

    def __init__(self, directory: str | Path | None = None, *, path: str | Path | None = None,
                 service: Mapping[str, Any] | None = None, encoding: str = C.DEFAULT_ENCODING,
                 layout: str = C.DEFAULT_LAYOUT,
                 chunk_size: int = DEFAULT_CHUNK_SIZE, compression: str = "zstd",
                 flush_interval: float = DEFAULT_FLUSH_INTERVAL, max_bytes: int = 0, max_seconds: float = 0.0,
                 queue_size: int = DEFAULT_QUEUE_SIZE, fsync: bool = False,
                 opener: Callable[[Path], IO[bytes]] | None = None, retry_interval: float = 2.0):
        from mcap.writer import CompressionType

        if encoding not in C.ENCODINGS:
            raise ValueError(f"encoding must be one of {list(C.ENCODINGS)}, got {encoding!r}")
        if layout not in C.LAYOUTS:
            raise ValueError(f"layout must be one of {list(C.LAYOUTS)}, got {layout!r}")
        comp = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}
        if compression not in comp:
            raise ValueError(f"compression must be one of {list(comp)}, got {compression!r}")
        if (directory is None) == (path is None):
            raise ValueError("give either directory= (files named by time and instance) or path=")
        if flush_interval <= 0:
            raise ValueError(f"flush_interval must be > 0 seconds, got {flush_interval}")
        for kind in C.KINDS:
            C.load_schema(kind, layout)  # fail now, not on the writer thread
        self.service = dict(service or {})
        self.service.setdefault("version", _version())
        self.encoding = encoding
        self.layout = layout
        self._named = layout == "named"
        self._ordinals: dict[str, int] = {}  # named layout: ROM topic level -> sessions opened so far
        self.chunk_size = int(chunk_size)
        self.compression = comp[compression]
        self.flush_interval = float(flush_interval)
        self.max_bytes = int(max_bytes)
        self.max_seconds = float(max_seconds)
        self.fsync = bool(fsync)
        self._opener = opener or (lambda p: open(p, "wb"))
        self._t0_wall = time.time_ns()
        self._t0_mono = _mono_ns()
        if path is not None:
            self._first = Path(path)
        else:
            stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime(self._t0_wall / 1e9))
            who = str(self.service.get("instance") or os.getpid())
            self._first = Path(directory) / f"aerorom-{stamp}-{who}.mcap"
        self._first.parent.mkdir(parents=True, exist_ok=True)
        self.files: list[Path] = []
        self._encode = C.encoder(encoding)
        self._sessions: dict[str, _Session] = {}
        self._rom_bytes: dict[str, bytes] = {}
        self._steps_written = 0
        self._steps_durable = 0
        self._events_written = 0
        self._failed = 0
        self._closed = False
        self._writer = None
        #: why the log is not being written (a write error), None while it is; see the module docstring
        self.failure: str | None = None
        self.retry_interval = float(retry_interval)
        self._retry_at = 0
        self._steps_lost = 0
        self._open_file()
        self._q = Backlog("mcap-recorder", self._handle, maxsize=queue_size, policy="block", tick=_TICK,
                          idle=self._idle)

    # -- the Recorder interface (producer side: queue and return) ----------------------------------
    def session_opened(self, sid: str, info: Mapping[str, Any]) -> None:
        self._put(("open", sid, dict(info), _mono_ns()))

    def step(self, sid: str, request: bytes, reply: bytes, t: float, seq: int, result) -> None:
        self._put(("step", sid, request, reply, t, seq, result, _mono_ns()))

    def event(self, sid: str, kind: str, detail: Mapping[str, Any]) -> None:
        self._put(("event", sid, kind, dict(detail), _mono_ns()))

    def _put(self, item: tuple) -> None:
        if self._closed:
            raise RuntimeError(f"the MCAP recorder of {self._first} is closed")
        blocked = self._q.stats.blocked
        self._q.put(item)
        if self._q.stats.blocked != blocked and self._q.stats.blocked & (self._q.stats.blocked - 1) == 0:
            # 1st, 2nd, 4th, 8th, ... wait: say so without flooding the log
            log.warning("MCAP recorder: the writer is behind (queue of %d full); the step path waited %d time(s) "
                        "so that no step is lost", self._q.maxsize, self._q.stats.blocked)

    def flush(self, timeout: float = 30.0) -> bool:
        """Write and flush everything queued so far (bounded wait); True when done."""
        done = threading.Event()
        self._put(("flush", done))
        return done.wait(timeout)

    def close(self, timeout: float = 60.0) -> None:
        """Write everything queued, finish the file (summary, footer), stop the writer thread. Idempotent."""
        if self._closed:
            return
        self._q.put(("stop", _mono_ns()), essential=True)
        self._closed = True
        if not self._q.close(timeout):
            log.error("MCAP recorder: %s left unfinished (run `aerorom recover` on it)", self.path)

    def __enter__(self) -> "McapRecorder":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def path(self) -> Path:
        """The file being written (the last one once closed)."""
        return self.files[-1]

    def stats(self) -> dict[str, Any]:
        q = self._q.stats
        return {
            "steps_written": self._steps_written,
            "durable_steps": self._steps_durable,
            "events_written": self._events_written,
            "queued": q.queued,
            "queue_depth": len(self._q),
            "max_depth": q.max_depth,
            "blocked": q.blocked,
            "lost": q.lost + self._failed,
            "steps_lost": self._steps_lost,
            "failure": self.failure,
            "files": [str(p) for p in self.files],
        }

    @property
    def durable_steps(self) -> int:
        """Steps flushed to the operating system so far (what a kill -9 from now on cannot take)."""
        return self._steps_durable

    # -- writer thread ----------------------------------------------------------------------------
    def _wall_ns(self, mono_ns: int) -> int:
        return self._t0_wall + (mono_ns - self._t0_mono)

    def _open_file(self) -> None:
        from mcap.writer import Writer

        k = len(self.files)
        path = self._first if k == 0 else self._first.with_name(f"{self._first.stem}-{k:03d}{self._first.suffix}")
        self._stream = self._opener(path)
        self._writer = w = Writer(self._stream, chunk_size=self.chunk_size, compression=self.compression)
        w.start(profile="", library=f"aerorom {self.service['version']}")
        self.files.append(path)
        self._schema_ids: dict[Any, int] = {}
        self._channel_ids: dict[tuple[str | None, str], int] = {}
        self._attached: set[str] = set()
        self._file_t0 = _mono_ns()
        self._file_first_step = self._steps_written
        self._pending = 0
        self._last_flush = _mono_ns()
        svc = self.service
        meta = {
            "format": C.FORMAT,
            "format_version": str(C.FORMAT_VERSION if self._named else C.LEGACY_FORMAT_VERSION),
            "layout": self.layout,
            "service_version": str(svc.get("version", "")),
            "protocol_version": str(_protocol_version()),
            "encoding": self.encoding,
            "instance": str(svc.get("instance") or ""),
            "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(self._t0_wall / 1e9)),
            "file_index": str(k),
            "previous_file": self.files[-2].name if k else "",
            "config": json.dumps(svc.get("config") or {}, sort_keys=True, default=str),
        }
        for key, value in svc.items():
            if key not in ("version", "instance", "config"):
                meta[str(key)] = value if isinstance(value, str) else json.dumps(value, default=str)
        w.add_metadata(C.METADATA_LOG, meta)
        self._write_event(None, "start" if k == 0 else "rotate", {"file_index": k}, _mono_ns())
        for sid, s in self._sessions.items():  # a rotated file picks up the open sessions
            self._attach(s.info, None)
            self._write_event(sid, "open", {**s.info, "continued": True, "next_seq": s.next_seq}, _mono_ns())
        w.flush()

    def _channel(self, sid: str | None, kind: str) -> int:
        key = (sid, kind)
        cid = self._channel_ids.get(key)
        if cid is None:
            s = self._sessions.get(sid) if sid is not None else None
            if self._named:
                name, data = C.channel_schema(kind, s.info if s is not None else None)
            else:
                name, data = C.SCHEMA_NAMES[kind], C.load_schema(kind)
            sch = self._schema_ids.get(name)
            if sch is None:
                sch = self._schema_ids[name] = self._writer.register_schema(name, "jsonschema", data)
            if sid is None:
                topic = C.SERVICE_TOPIC
            elif self._named:
                if s is None:  # cannot happen: every session has its _Session before its first message
                    s = self._sessions[sid] = self._new_session(sid, {"rom_id": "", "content_hash": "", "unknown": True})
                topic = C.named_topic(s.slug, s.ordinal, kind)
            else:
                topic = C.session_topic(sid, kind)
            meta = {"kind": kind}
            if sid is not None:
                meta["session"] = sid
                if s is not None:
                    meta.update(rom_id=str(s.info.get("rom_id", "")), content_hash=str(s.info.get("content_hash", "")))
                    if self._named:
                        meta.update(rom_name=str(s.info.get("rom_name", "")), ordinal=str(s.ordinal))
            cid = self._channel_ids[key] = self._writer.register_channel(topic, self.encoding, sch, meta)
        return cid

    def _new_session(self, sid: str, plain: dict) -> _Session:
        """A session's bookkeeping; in the named layout its ROM's topic level and its ordinal (also in its info)."""
        s = _Session(plain)
        if self._named:
            s.slug = C.rom_slug(plain.get("rom_name"))
            s.ordinal = self._ordinals[s.slug] = self._ordinals.get(s.slug, 0) + 1
            plain["ordinal"] = s.ordinal
            s.names = C.session_names(plain)
        return s

    def _named_msg(self, sid: str, kind: str, msg: Any) -> bytes:
        s = self._sessions.get(sid)
        if s is None:
            return self._encode(C.to_named(kind, msg, sid, None))
        return self._encode(C.to_named(kind, msg, sid, s.info, s.names))

    def _add(self, sid: str | None, kind: str, data: bytes, mono_ns: int, sequence: int = 0) -> None:
        t = self._wall_ns(mono_ns)
        self._writer.add_message(self._channel(sid, kind), log_time=t, data=data, publish_time=t,
                                 sequence=sequence & 0xFFFFFFFF)
        self._pending += 1

    def _wire(self, data: bytes, sid: str | None = None, kind: str = "") -> bytes:
        if self._named:
            try:
                msg = _unpack(data)
            except Exception:  # not msgpack (cannot happen: the service decoded it); keep the bytes
                msg = {"undecodable": data.hex()}
            return self._named_msg(sid, kind, msg)
        return data if self.encoding == "msgpack" else C.wire_to_json(data)

    def _write_event(self, sid: str | None, kind: str, detail: Mapping[str, Any], mono_ns: int,
                     sequence: int = 0) -> None:
        msg = {"v": C.RECORD_VERSION, "kind": kind, "session": sid, "wall_time": self._wall_ns(mono_ns) / 1e9,
               "detail": _plain(detail)}
        if self._named:
            msg = C.to_named("events", msg, sid, None)
        self._add(sid, "events", self._encode(msg), mono_ns, sequence)
        self._events_written += 1

    def _attach(self, info: dict, rom) -> None:
        """Embed the session's ROM file (once per file) and describe it in an ``aerorom.rom`` metadata record."""
        h = str(info.get("content_hash") or "")
        if not h or h in self._attached:
            return
        data = self._rom_bytes.get(h)
        if data is None:
            if rom is not None:
                from ..rom.file import rom_bytes

                data = rom_bytes(rom)
            elif info.get("source"):
                data = Path(info["source"]).read_bytes()
            else:
                log.error("MCAP recorder: no ROM object or file for %s (%s); the log cannot be verified offline",
                          info.get("rom_id"), h)
                return
            self._rom_bytes[h] = data
        name = C.attachment_name(h)
        now = self._wall_ns(_mono_ns())
        self._writer.add_attachment(create_time=now, log_time=now, name=name, media_type=C.ROM_MEDIA_TYPE, data=data)
        self._writer.add_metadata(C.METADATA_ROM, {
            "rom_id": str(info.get("rom_id", "")), "name": str(info.get("rom_name", "")), "content_hash": h,
            "attachment": name, "source": str(info.get("source") or ""), "bytes": str(len(data)),
        })
        self._attached.add(h)

    def _handle(self, items: list) -> None:
        for item in items:
            self._q.yield_if_keeping_up()
            try:
                if self.failure is not None:
                    if self._skip_one(item):
                        return
                elif self._handle_one(item):
                    return
            except OSError as e:  # disk full, folder gone, file-size limit: the file is broken from here
                self._fail(e)
                if self._skip_one(item):  # the item that failed is not in the file either
                    return
            except Exception:
                self._failed += 1
                if self._failed == 1:
                    log.exception("MCAP recorder: writing a %r record to %s failed; it is lost (counted in "
                                  "stats()['lost'])", item[0], self.path)
                elif self._failed & (self._failed - 1) == 0:
                    log.error("MCAP recorder: %d record(s) lost to write errors so far", self._failed)
        self._idle()  # also under a sustained load, when the queue never runs empty

    def _handle_one(self, item: tuple) -> bool:
        """Write one queued item; True after the final "stop"."""
        op = item[0]
        if op == "step":
            self._write_step(*item[1:])
        elif op == "event":
            _, sid, kind, detail, ts = item
            s = self._sessions.get(sid)
            if kind == "reset" and s is not None:
                s.next_seq = 1
                s.last_mask = 0
                detail.setdefault("next_seq", 1)
            self._write_event(sid, kind, detail, ts)
            if kind == "close":
                self._sessions.pop(sid, None)
        elif op == "open":
            _, sid, info, ts = item
            rom = info.get("rom")
            plain = plain_info(info)
            plain["attachment"] = C.attachment_name(str(plain.get("content_hash") or ""))
            self._sessions[sid] = self._new_session(sid, plain)
            self._attach(plain, rom)
            self._write_event(sid, "open", plain, ts)
        elif op == "flush":
            try:
                self._flush()
            finally:
                item[1].set()
        elif op == "stop":
            self._finish(item[1])
            return True
        return False

    # -- write errors (module docstring) ------------------------------------------------------------
    def _fail(self, e: OSError) -> None:
        """The file cannot be written: abandon it, count what it will not hold, retry in a new file later."""
        unflushed = self._steps_written - self._steps_durable
        self._steps_lost += unflushed
        self._steps_written = self._steps_durable
        self.failure = f"cannot write the MCAP log {self.path}: {e.strerror or e}"
        self._retry_at = _mono_ns() + int(self.retry_interval * 1e9)
        self._abandon()
        log.error("MCAP recorder: %s; the file stops after step %d (`aerorom recover` makes it readable), %d "
                  "unflushed step(s) lost; trying a new file every %g s", self.failure, self._steps_durable,
                  unflushed, self.retry_interval)

    def _abandon(self) -> None:
        self._writer = None
        try:
            self._stream.close()
        except OSError:
            pass

    def _skip_one(self, item: tuple) -> bool:
        """While failed: write nothing, keep the sessions' bookkeeping for the next file; True after "stop"."""
        op = item[0]
        if op == "step":
            _, sid, _req, _rep, _t, seq, result, _ts = item
            s = self._sessions.get(sid)
            if result is not None:
                self._steps_lost += 1
                if s is not None:
                    s.next_seq, s.last_mask = seq + 1, int(result.out_of_box)
        elif op == "open":
            _, sid, info, _ts = item
            plain = plain_info(info)
            plain["attachment"] = C.attachment_name(str(plain.get("content_hash") or ""))
            self._sessions[sid] = self._new_session(sid, plain)
            h, rom = str(plain.get("content_hash") or ""), info.get("rom")
            if h and rom is not None and h not in self._rom_bytes:
                from ..rom.file import rom_bytes

                self._rom_bytes[h] = rom_bytes(rom)
        elif op == "event":
            _, sid, kind, _detail, _ts = item
            s = self._sessions.get(sid)
            if kind == "reset" and s is not None:
                s.next_seq, s.last_mask = 1, 0
            elif kind == "close":
                self._sessions.pop(sid, None)
        elif op == "flush":
            item[1].set()
            return False
        elif op == "stop":
            log.error("MCAP recorder: stopped while failing (%s); %s is truncated: run `aerorom recover` on it",
                      self.failure, self.path)
            return True
        self._failed += 1
        return False

    def _retry(self) -> None:
        """Try to start the next file; a failed attempt's file is removed so the next one reuses its name."""
        self._retry_at = _mono_ns() + int(self.retry_interval * 1e9)
        n = len(self.files)
        try:
            self._first.parent.mkdir(parents=True, exist_ok=True)  # the folder may have been removed
            self._open_file()
        except OSError as e:
            self._abandon()
            if len(self.files) > n:
                bad = self.files.pop()
                try:
                    bad.unlink()
                except OSError:
                    pass
            log.debug("MCAP recorder: still cannot write (%s)", e.strerror or e)
            return
        log.warning("MCAP recorder: writing again, to %s, after %s (%d step(s) not logged in all)",
                    self.path, self.failure, self._steps_lost)
        self.failure = None

    def _write_step(self, sid: str, request: bytes, reply: bytes, t: float, seq: int, result, ts: int) -> None:
        s = self._sessions.get(sid)
        if s is None:  # a step of a session opened before the recorder started
            s = self._sessions[sid] = self._new_session(sid, {"rom_id": "", "content_hash": "", "unknown": True})
            log.warning("MCAP recorder: step of session %s, whose opening was not recorded", sid)
        s.exchanges += 1
        k = s.exchanges
        self._add(sid, "inputs", self._wire(request, sid, "inputs"), ts, k)
        if result is None:
            self._add(sid, "errors", self._wire(reply, sid, "errors"), ts, k)
            err = _unpack(reply)
            if isinstance(err, dict):
                self._write_event(sid, "error", {"code": err.get("error"), "message": err.get("message"),
                                                 "seq": err.get("seq", seq)}, ts, k)
            return
        self._add(sid, "outputs", self._wire(reply, sid, "outputs"), ts, k)
        mask = int(result.out_of_box)
        rec = {
            "v": C.RECORD_VERSION, "seq": seq, "t": t, "n": int(result.n),
            "fc": result.fc.tolist(), "y_conv": result.y_conv.tolist(), "y_lin": result.y_lin.tolist(),
            "y_corr": result.y_corr.tolist(), "q0": result.q0.tolist(), "weights": result.weights.tolist(),
            "out_of_box": mask,
        }
        if result.fc_variance is not None:
            rec["fc_variance"] = result.fc_variance.tolist()
        self._add(sid, "corrections", self._named_msg(sid, "corrections", rec) if self._named else self._encode(rec),
                  ts, k)
        if mask != s.last_mask:
            names = list(s.info.get("conditions", [])) + list(s.info.get("modes", []))
            self._write_event(sid, "out_of_box", {
                "seq": seq, "mask": mask, "inputs": [n for b, n in enumerate(names) if mask >> b & 1]}, ts, k)
            s.last_mask = mask
        s.next_seq = seq + 1
        s.steps += 1
        self._steps_written += 1

    def _flush(self) -> None:
        self._writer.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        if self._unlinked():  # writes to a deleted file succeed, and go nowhere
            raise OSError(errno.ENOENT, "the file was deleted while being written")
        self._pending = 0
        self._last_flush = _mono_ns()
        self._steps_durable = self._steps_written

    def _unlinked(self) -> bool:
        try:
            return os.fstat(self._stream.fileno()).st_nlink == 0
        except (AttributeError, OSError, ValueError, io.UnsupportedOperation):  # not a real file (tests' openers)
            return False

    def _idle(self) -> None:
        if self.failure is not None:
            if not self._closed and _mono_ns() >= self._retry_at:
                self._retry()
            return
        if self._writer is None:
            return
        now = _mono_ns()
        try:
            if self._pending and now - self._last_flush >= self.flush_interval * 1e9:
                self._flush()
            if (self.max_bytes or self.max_seconds) and self._steps_written > self._file_first_step:
                size = self._stream.tell()
                if (self.max_bytes and size >= self.max_bytes) or \
                        (self.max_seconds and now - self._file_t0 >= self.max_seconds * 1e9):
                    self._rotate()
        except OSError as e:
            self._fail(e)

    def _close_file(self, kind: str, ts: int) -> None:
        self._write_event(None, kind, {"stats": {k: v for k, v in self.stats().items() if k != "files"}}, ts)
        self._writer.finish()
        self._stream.flush()
        if self.fsync:
            os.fsync(self._stream.fileno())
        self._stream.close()
        self._steps_durable = self._steps_written

    def _rotate(self) -> None:
        self._close_file("stop", _mono_ns())
        log.info("MCAP recorder: %s reached its limit; continuing in the next file", self.files[-1])
        self._open_file()

    def _finish(self, ts: int) -> None:
        if self._writer is None:
            return
        try:
            self._close_file("stop", ts)
        except OSError as e:
            self._fail(e)
            return
        self._writer = None
        log.info("MCAP recorder: %d step(s) in %s", self._steps_written, ", ".join(str(p) for p in self.files))


_unpack = C.decoder("msgpack")


def _protocol_version() -> int:
    from aerorom_client.protocol import PROTOCOL_VERSION

    return PROTOCOL_VERSION


def _plain(obj: Any) -> Any:
    """JSON/msgpack-friendly copy (numpy scalars and arrays as Python numbers and lists)."""
    if isinstance(obj, Mapping):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if hasattr(obj, "tolist"):
        return obj.tolist()
    if isinstance(obj, Path):
        return str(obj)
    return obj
