"""The Zenoh plumbing of one service instance: queryables, subscribers, publishers, liveliness.

Threads, each blocked in ``recv()`` on a FIFO channel (never a callback on
Zenoh's own threads, never a dropped message):

* ``steps``: the wildcard subscriber on ``{prefix}/i/{iid}/s/*/in``; the step
  requests queued up meanwhile are taken together (``step_batch``: sessions
  of one ROM and options evaluated by ``step_many``, the same bits as one by
  one), and each reply published on the session's pre-declared ``out``
  publisher (congestion control BLOCK; express off, so Zenoh may pack
  several replies into one write);
* ``step-queries``: the queryable ``{prefix}/i/{iid}/s/*/step`` (the same
  step as query/reply);
* ``batches``: the queryable ``{prefix}/i/{iid}/batch``: one step of many
  sessions in one message (a simulator driving many sessions at once);
* ``control``: the queryable ``{prefix}/i/{iid}/ctl/*`` (catalog, open, close, reset);
* ``clients``: liveliness of ``{prefix}/alive/c/*``; a client whose token is
  gone for ``client_grace`` seconds has its sessions freed;
* the caller's thread (``serve_forever``) waits for SIGINT/SIGTERM and frees
  idle sessions.

Hostile peers (docs/reliability.md, "Hostile peers"): the instance acts only
on the concrete keys it declared. A put on an ``in`` key, or a query on a
``step``/``batch``/``ctl`` key, whose key names no session (or operation) of
this instance, a wildcard (``*``, ``**``) or a ``$*`` chunk, is counted in
:attr:`Service.dropped` and dropped, with at most one log line per kind every
``PeerLog.INTERVAL`` seconds, never a traceback and never a sleep; a reply is
only ever sent on a concrete key. The one pub/sub answer to a session it does
not hold, ``unknown_session``, goes on the concrete ``out`` key of a session
this instance closed recently (it declared that key). Sessions per client id
are capped (``max_sessions_per_client``); a session whose client shows no
liveliness token is freed after ``tokenless_grace`` seconds without a request.

Shutdown, in this order: stop opening sessions; tell every session
(``closed`` event, reason ``shutdown``) and undeclare its publisher and
token; undeclare the instance token; close the Zenoh session (which ends
every ``recv()``); join the threads; close the recorders (the MCAP log gets
its summary and footer).

Telemetry (``--record DIR``, ``--rerun TARGET``; docs/telemetry.md): the
recorders made by :func:`~aerorom_service.telemetry.interface.make_recorders`
are handed to every session, which calls them under its lock; they queue and
return, and their own threads write. A folder or ``.rrd`` file that cannot
be written is a :class:`RecordingError` at ``start()``, before any step is
served. Once serving, while the MCAP recorder cannot write (its
``failure``: disk full, ...) and ``--on-record-error refuse``, ``open`` and
every step get ``not_recording`` (docs/reliability.md).
"""

from __future__ import annotations

import collections
import ctypes
import ctypes.util
import logging
import os
import re
import secrets
import signal
import threading
import time
from pathlib import Path

import zenoh

from aerorom_client import protocol as P

from .. import __version__
from ..options import OptionError
from .config import ServeConfig
from .registry import Registry
from ..telemetry.interface import session_info
from .session import ServedSession, step_batch

__all__ = ["Service", "RecordingError", "SnapshotError"]

log = logging.getLogger("aerorom.serve")

_ENCODING = zenoh.Encoding(P.ENCODING)


#: what each kind of dropped peer message is, for the log line
_DROPPED = {
    "in_key": "put(s) on an 'in' key naming no session of this instance (wildcard, '$*' or unknown id)",
    "in_delete": "delete(s) on an 'in' key (only puts are step requests)",
    "step_key": "step query(ies) on a key naming no session (wildcard or '$*')",
    "batch_key": "batch query(ies) on another key than this instance's batch key (wildcard or '$*')",
    "ctl_key": "control query(ies) on a key naming no operation of this instance (wildcard or '$*')",
    "reply_refused": "reply(ies) Zenoh refused (the query's key does not take it)",
    "client_token": "client liveliness token(s) whose key holds no client id",
}
#: closed sessions whose concrete 'in' key still gets an ``unknown_session`` answer (their 'out' key was ours)
_RECENTLY_CLOSED = 4096


class PeerLog:
    """Counts the messages the instance drops from peers; one log line per kind at most every ``INTERVAL`` s."""

    INTERVAL = 10.0

    def __init__(self, interval: float | None = None):
        self.interval = self.INTERVAL if interval is None else interval
        self.counts: collections.Counter = collections.Counter()
        self._since: collections.Counter = collections.Counter()
        self._last: dict[str, float] = {}
        self._lock = threading.Lock()

    def note(self, kind: str, detail: str) -> None:
        now = time.monotonic()
        with self._lock:
            self.counts[kind] += 1
            self._since[kind] += 1
            last = self._last.get(kind)
            if last is not None and now - last < self.interval:
                return
            self._last[kind] = now
            n, self._since[kind] = self._since[kind], 0
            total = self.counts[kind]
        log.warning("dropped %d %s (%d in all; at most one such line every %g s), e.g. %.160s",
                    n, _DROPPED.get(kind, kind), total, self.interval, detail)


_ID = re.compile(r"[A-Za-z0-9_-]{1,64}")  # an instance, session or client id (protocol.check_id)


def _is_id(x: str) -> bool:
    return _ID.fullmatch(x) is not None


def _concrete(key: str) -> bool:
    """A key with no wildcard: no ``*`` (nor ``**``) and no ``$*`` chunk."""
    return "*" not in key and "$" not in key


def _malloc_trim():
    """glibc's ``malloc_trim`` (give freed heap pages back to the system), or None where there is none."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        trim = libc.malloc_trim
    except (OSError, AttributeError):
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


class RecordingError(OptionError):
    """``--record`` / ``--rerun`` asked for a log that cannot be written (``aerorom serve`` exits with 2)."""


class SnapshotError(OptionError):
    """``--snapshot-dir`` names a folder that cannot be written (``aerorom serve`` exits with 2)."""


class Service:
    """One service instance; ``start()`` then ``serve_forever()`` or ``stop()``."""

    def __init__(self, config: ServeConfig | None = None, registry: Registry | None = None):
        self.config = config or ServeConfig()
        self.registry = registry if registry is not None else Registry.load(self.config.roms)
        self.iid = self.config.resolved_instance_id()
        self.keys = P.Keys(self.config.prefix)
        self._sessions: dict[str, ServedSession] = {}
        self._by_in: dict[str, ServedSession] = {}
        self._by_step: dict[str, ServedSession] = {}
        self._lock = threading.Lock()
        self._stopping = threading.Event()
        self._stop_requested = threading.Event()
        self._stopped = False
        self._client_gone: dict[str, float] = {}
        self._clients_alive: set[str] = set()  # client ids whose liveliness token is up
        self._per_client: collections.Counter = collections.Counter()  # client id -> sessions held
        self._closed_in: collections.OrderedDict[str, str] = collections.OrderedDict()  # in key -> sid, recent closes
        self.peers = PeerLog()
        self._trim = _malloc_trim()
        self._trim_due = False  # sessions were closed: give the freed memory back once closing settles
        self._last_close = 0.0
        self._threads: list[threading.Thread] = []
        self._z: zenoh.Session | None = None
        self.recorder = None  # telemetry.Recorders, when recording
        self._mcap = None  # the MCAP recorder, whose .failure drives --on-record-error
        self._refuse_unlogged = False
        self._failure_seen: str | None = None
        self._snap_dir: Path | None = None  # --snapshot-dir, checked writable at start()

    # -- lifecycle ----------------------------------------------------------------
    def start(self) -> "Service":
        cfg, keys, iid = self.config, self.keys, self.iid
        self._snap_dir = self._check_snapshot_dir()
        self._z = z = zenoh.open(cfg.zenoh())
        try:
            self.recorder = self._make_recorders()
        except BaseException:
            z.close()
            raise
        self._mcap = next((r for r in getattr(self.recorder, "recorders", ()) if hasattr(r, "failure")), None)
        self._refuse_unlogged = self._mcap is not None and cfg.on_record_error == "refuse"
        depth = cfg.queue_depth
        self._step_sub = z.declare_subscriber(keys.all_in(iid), zenoh.handlers.FifoChannel(depth))
        self._step_qable = z.declare_queryable(keys.all_step(iid), zenoh.handlers.FifoChannel(depth))
        self._ctl_qable = z.declare_queryable(keys.ctl_all(iid), zenoh.handlers.FifoChannel(256))
        self._batch_qable = z.declare_queryable(keys.batch(iid), zenoh.handlers.FifoChannel(256))
        self._clients_sub = z.liveliness().declare_subscriber(
            keys.alive_clients(), zenoh.handlers.FifoChannel(1024), history=True
        )
        for name, target in (("steps", self._step_loop), ("step-queries", self._step_query_loop),
                             ("batches", self._batch_loop),
                             ("control", self._ctl_loop), ("clients", self._clients_loop)):
            th = threading.Thread(target=self._guard, args=(name, target), name=f"aerorom-{name}", daemon=True)
            th.start()
            self._threads.append(th)
        self._token = z.liveliness().declare_token(keys.alive_instance(iid))
        log.info("instance %s up: prefix %r, %d ROM(s): %s", iid, cfg.prefix, len(self.registry),
                 ", ".join(e.id for e in self.registry.entries()))
        return self

    def _check_snapshot_dir(self) -> Path | None:
        if not self.config.snapshot_dir:
            return None
        folder = Path(self.config.snapshot_dir)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            probe = folder / f".probe-{self.iid}"
            probe.write_bytes(b"")
            probe.unlink()
        except OSError as e:
            raise SnapshotError(f"cannot write session snapshots to folder {folder}: {e.strerror or e}") from None
        return folder

    # -- snapshots (docs/reliability.md, "Restart and resume") --------------------------
    def _persist(self, sess: ServedSession, force: bool = False) -> None:
        """Write ``sess``'s snapshot if due (call with its lock held, before its reply is published)."""
        if self._snap_dir is None or sess.closed:
            return
        if sess.steps_applied == sess.snapshot_at and not force:
            return
        if not force and sess.steps_applied - sess.snapshot_at < self.config.snapshot_every:
            return
        path = self._snap_dir / f"{sess.sid}.snap"
        tmp = path.with_name(f".{sess.sid}.tmp")
        try:
            tmp.write_bytes(sess.snapshot())
            os.replace(tmp, path)  # atomic: a kill -9 leaves the previous snapshot or this one, never half
            sess.snapshot_at = sess.steps_applied
        except OSError as e:  # policy: keep serving; a resume then starts from the previous snapshot
            log.error("session %s: cannot write its snapshot %s: %s", sess.sid, path, e.strerror or e)

    def _drop_snapshot(self, sid: str) -> None:
        if self._snap_dir is not None:
            try:
                (self._snap_dir / f"{sid}.snap").unlink()
            except OSError:
                pass

    def _resume(self, sid: str, client: str) -> ServedSession:
        """A session rebuilt from its snapshot; ProtocolError when there is none or it does not fit."""
        if self._snap_dir is None:
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_SESSION.value,
                                  f"instance {self.iid} keeps no snapshots (no --snapshot-dir): cannot resume {sid!r}",
                                  session=sid)
        if sid in self._sessions:
            raise P.ProtocolError(P.ErrorCode.BAD_OPTION.value, f"session {sid!r} is already open on instance {self.iid}",
                                  session=sid)
        path = self._snap_dir / f"{sid}.snap"  # sid is checked: 1-64 of [A-Za-z0-9_-], no path tricks
        try:
            data = path.read_bytes()
        except OSError:
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_SESSION.value,
                                  f"no snapshot of session {sid!r} on instance {self.iid}", session=sid) from None
        try:
            snap = P.decode(data, 1 << 30)
            if snap.get("kind") != "aerorom-session-snapshot" or snap.get("session") != sid:
                raise ValueError("not a snapshot of this session")
            options = snap.get("options")
            if type(options) is not dict or not set(options) <= set(P.OPEN_OPTIONS):
                raise ValueError("snapshot options are malformed")
            options = {**P.OPEN_OPTIONS, **options}  # a snapshot from before an option existed: its default
            rom_hash = snap.get("rom_hash")
            entry = self.registry.find(rom_hash) if type(rom_hash) is str else None
            if entry is None or entry.rom.content_hash != rom_hash:
                raise P.ProtocolError(P.ErrorCode.UNKNOWN_ROM.value,
                                      f"session {sid!r} ran on ROM {rom_hash!r}, which instance {self.iid} does not serve",
                                      session=sid)
            sess = ServedSession(sid, client, entry, options, self.config.reply_cache, self.config.max_message_bytes)
            sess.restore(snap)
        except P.ProtocolError as e:
            if e.code == P.ErrorCode.UNKNOWN_ROM.value:
                raise
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_SESSION.value,
                                  f"the snapshot of session {sid!r} is unreadable ({e.message})", session=sid) from None
        except ValueError as e:
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_SESSION.value,
                                  f"the snapshot of session {sid!r} is unusable ({e})", session=sid) from None
        return sess

    def _make_recorders(self):
        """The recorders of ``--record`` and ``--rerun`` (None without either); RecordingError if they cannot write."""
        cfg = self.config
        if not cfg.record and not cfg.rerun:
            return None
        from ..telemetry.interface import make_recorders
        from ..telemetry.rerun_stream import parse_target

        if cfg.record:
            folder = Path(cfg.record)
            try:
                folder.mkdir(parents=True, exist_ok=True)
            except OSError as e:
                raise RecordingError(f"cannot record to folder {folder}: {e.strerror or e}") from None
            if not os.access(folder, os.W_OK | os.X_OK):
                raise RecordingError(f"cannot record to folder {folder}: it is not writable")
        for target in map(parse_target, cfg.rerun):
            if target.kind == "file":
                try:  # fail here, before an MCAP file is started, rather than in the Rerun SDK
                    Path(target.value).parent.mkdir(parents=True, exist_ok=True)
                    open(target.value, "ab").close()
                except OSError as e:
                    raise RecordingError(f"cannot write the Rerun recording {target.value}: {e.strerror or e}") from None
        meta = {"version": __version__, "instance": self.iid, "config": cfg.as_dict()}
        try:
            if getattr(cfg, "record_writer", "thread") == "process":  # docs/telemetry.md, "Off the step path"
                from ..telemetry.worker import RecorderProcess

                mcap = None
                if cfg.record:
                    mcap = {"directory": cfg.record, "service": meta, "encoding": cfg.record_encoding,
                            "max_bytes": cfg.record_max_bytes, "max_seconds": cfg.record_max_seconds}
                recorder = RecorderProcess(mcap, cfg.rerun)
            else:
                recorder = make_recorders(record=cfg.record, rerun=cfg.rerun, encoding=cfg.record_encoding,
                                          max_bytes=cfg.record_max_bytes, max_seconds=cfg.record_max_seconds,
                                          service=meta)
        except OSError as e:
            where = e.filename or cfg.record
            raise RecordingError(f"cannot record to folder {cfg.record} ({where}: {e.strerror or e})") from None
        except RuntimeError as e:  # the Rerun SDK: a file sink it cannot create
            raise RecordingError(f"cannot stream to Rerun target(s) {', '.join(cfg.rerun)}: {e}") from None
        for r in recorder.recorders:
            files = getattr(r, "files", None)
            if files:
                log.info("recording to %s (%s)", files[-1], cfg.record_encoding)
        return recorder

    def request_stop(self, *_args) -> None:
        """Ask ``serve_forever`` to shut down (safe from a signal handler)."""
        self._stop_requested.set()

    def serve_forever(self, install_signals: bool = True) -> None:
        """Serve until SIGINT/SIGTERM (or ``request_stop``), then shut down cleanly."""
        if install_signals:
            old = {s: signal.signal(s, self.request_stop) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            while not self._stop_requested.wait(0.1):
                self._sweep()
        finally:
            if install_signals:
                for s, h in old.items():
                    signal.signal(s, h)
            self.stop()

    def stop(self) -> None:
        """Tell every session, undeclare the tokens, close Zenoh, join the threads. Idempotent."""
        if self._stopped:
            return
        self._stopped = True
        self._stopping.set()
        with self._lock:
            sessions = list(self._sessions.values())
        log.info("instance %s shutting down: closing %d session(s)", self.iid, len(sessions))
        for s in sessions:  # a restarted instance with the same --snapshot-dir resumes them
            with s.lock:
                self._persist(s, force=True)
        for s in sessions:
            self._close(s, "shutdown", "the service instance is shutting down")
        try:
            self._token.undeclare()
        except Exception:  # already gone with a closing session
            pass
        self._z.close()
        for th in self._threads:
            th.join(timeout=5.0)
        if self.recorder is not None:  # sessions told first, then the logs closed
            self.recorder.close()
        if self.peers.counts:
            log.info("instance %s dropped from peers: %s", self.iid,
                     ", ".join(f"{k} {n}" for k, n in sorted(self.peers.counts.items())))
        log.info("instance %s stopped", self.iid)

    def __enter__(self) -> "Service":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- threads ----------------------------------------------------------------
    def _guard(self, name: str, loop) -> None:
        while not self._stopping.is_set():
            try:
                loop()
                return
            except zenoh.ZError:
                if self._stopping.is_set():
                    return
                log.exception("%s: Zenoh error; going on", name)
            except Exception:
                if self._stopping.is_set():
                    return
                log.exception("%s: unexpected error; going on", name)
            self._stopping.wait(0.1)  # never a hot loop of failures

    @property
    def dropped(self) -> dict[str, int]:
        """Messages dropped from peers so far, by kind (see ``_DROPPED``)."""
        return dict(self.peers.counts)

    def _in_session(self, sample) -> ServedSession | None:
        """The session a put on an ``in`` key is for; None (answered or dropped, and counted) if none of ours."""
        key = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            self.peers.note("in_delete", key)
            return None
        sess = self._by_in.get(key)  # the concrete keys of the open sessions: a wildcard is never one
        if sess is not None:
            return sess
        if key in self._closed_in:  # a session of ours, closed: answered on its concrete out key
            self._answer_unknown(key)
        else:
            self.peers.note("in_key", key)
        return None

    def _step_loop(self) -> None:
        """Apply step requests; whatever has queued up meanwhile is taken as one batch (step_many)."""
        recv, try_recv = self._step_sub.recv, self._step_sub.try_recv
        max_batch = self.config.max_batch
        while True:
            sample = recv()
            batch = [sample]
            while len(batch) < max_batch:
                more = try_recv()
                if more is None:
                    break
                batch.append(more)
            items = []
            for s in batch:
                sess = self._in_session(s)
                if sess is not None:
                    items.append((sess, s.payload.to_bytes()))
            if len(items) == 1:
                sess, data = items[0]
                with sess.lock:
                    if not sess.closed:
                        reply = self._not_recording(sess.sid) or sess.handle_step(data)
                        self._persist(sess)
                        sess.publisher.put(reply)
                        continue
                self._answer_unknown(self.keys.session_in(self.iid, sess.sid))
            elif items:
                self._run_batch(items, publish=True)

    def _run_batch(self, items: list, publish: bool) -> list:
        """``step_batch`` under every session's lock (taken in sid order, so threads never deadlock).

        With ``publish``, each reply goes out on its session's publisher (and a
        closed session's request is answered as unknown); returns the replies,
        ``None`` for requests of sessions closed meanwhile.
        """
        sessions = sorted({id(sess): sess for sess, _ in items}.values(), key=lambda x: x.sid)
        for sess in sessions:
            sess.lock.acquire()
        try:
            live = [k for k, (sess, _) in enumerate(items) if not sess.closed]
            out: list = [None] * len(items)
            refusal = self._not_recording(None)
            if refusal is not None:
                for k in live:
                    out[k] = self._not_recording(items[k][0].sid) or refusal
            else:
                for k, reply in zip(live, step_batch([items[k] for k in live])):
                    out[k] = reply
            for sess in sessions:
                self._persist(sess)
            if publish:
                for (sess, _), reply in zip(items, out):
                    if reply is None:
                        self._answer_unknown(self.keys.session_in(self.iid, sess.sid))
                    else:
                        sess.publisher.put(reply)
            return out
        finally:
            for sess in sessions:
                sess.lock.release()

    def _reply(self, query, key, payload: bytes) -> None:
        """``query.reply``; a reply Zenoh refuses is counted, never raised (the control plane never stalls)."""
        try:
            query.reply(key, payload, encoding=_ENCODING)
        except zenoh.ZError as e:
            self.peers.note("reply_refused", f"{query.key_expr}: {e}")

    def _batch_loop(self) -> None:
        """One step of many sessions per query: ``[session, step bytes]`` in, the replies' bytes out."""
        recv, reply_key = self._batch_qable.recv, self.keys.batch(self.iid)
        while True:
            query = recv()
            with query:
                if str(query.key_expr) != reply_key:
                    self.peers.note("batch_key", str(query.key_expr))
                    continue
                payload = query.payload
                data = payload.to_bytes() if payload is not None else b""
                try:
                    entries = P.parse_batch_request(P.decode(data, self.config.max_message_bytes))
                    if len(entries) > self.config.max_batch:
                        raise P.ProtocolError(P.ErrorCode.TOO_LARGE.value,
                                              f"batch of {len(entries)} steps; at most {self.config.max_batch}")
                except P.ProtocolError as e:
                    self._reply(query, reply_key, P.encode(e.reply()))
                    continue
                replies: list = [None] * len(entries)
                items, where = [], []
                for k, (sid, step) in enumerate(entries):
                    sess = self._sessions.get(sid)
                    if sess is not None:
                        items.append((sess, step))
                        where.append(k)
                for k, reply in zip(where, self._run_batch(items, publish=False) if items else []):
                    replies[k] = reply
                for k, (sid, _) in enumerate(entries):
                    if replies[k] is None:
                        replies[k] = self._unknown_session(self.keys.session_step(self.iid, sid))
                self._reply(query, reply_key, P.encode(P.batch_reply(replies)))

    def _answer_unknown(self, in_key: str) -> None:
        """The step of a session of ours that is closed: answered on the concrete out key next to its in key."""
        if not _concrete(in_key):  # never on a wildcard: every session's subscriber would get it
            self.peers.note("in_key", in_key)
            return
        try:
            self._z.put(in_key[: -len("in")] + "out", self._unknown_session(in_key), encoding=_ENCODING,
                        congestion_control=zenoh.CongestionControl.BLOCK)
        except zenoh.ZError:
            if not self._stopping.is_set():
                raise

    def _is_session_key(self, key: str, make) -> bool:
        """``key`` is ``make(iid, sid)`` for a well-formed session id (so concrete), open or not."""
        sid = self.keys.session_of(key)
        return sid is not None and _is_id(sid) and key == make(self.iid, sid)

    def _step_query_loop(self) -> None:
        recv, by_step = self._step_qable.recv, self._by_step
        while True:
            query = recv()
            with query:
                key = str(query.key_expr)
                sess = by_step.get(key)
                if sess is None and not self._is_session_key(key, self.keys.session_step):
                    self.peers.note("step_key", key)  # a wildcard or '$*': names no session
                    continue
                reply = None
                if sess is not None:
                    payload = query.payload
                    data = payload.to_bytes() if payload is not None else b""
                    with sess.lock:
                        if not sess.closed:
                            reply = self._not_recording(sess.sid) or sess.handle_step(data)
                            self._persist(sess)
                if reply is None:  # a concrete key of a session not (or no longer) open: only the querier hears
                    reply = self._unknown_session(key)
                self._reply(query, key, reply)

    def _not_recording(self, sid: str | None) -> bytes | None:
        """The ``not_recording`` reply while the MCAP log fails under ``--on-record-error refuse``, else None."""
        failure = self._mcap.failure if self._refuse_unlogged else None
        if failure is None:
            return None
        return P.encode(P.error_reply(
            P.ErrorCode.NOT_RECORDING.value,
            f"instance {self.iid} applies no step while it cannot log it: {failure} "
            f"(--on-record-error refuse); the session is unchanged", session=sid))

    def _unknown_session(self, key: str) -> bytes:
        sid = self.keys.session_of(key)
        return P.encode(P.error_reply(
            P.ErrorCode.UNKNOWN_SESSION.value,
            f"no open session {sid!r} on instance {self.iid} (closed, freed, or never opened); open a new one",
            session=sid))

    def _ctl_loop(self) -> None:
        """Control queries, each answered or dropped in microseconds: never a sleep, never a traceback for a peer's
        mistake. ``catalog`` answers any key that reaches it (``{prefix}/i/*/ctl/catalog`` is how clients discover
        instances), on this instance's concrete catalog key; every other operation only its concrete key;
        a concrete key of an unknown operation gets ``unknown_op``; anything else (``**``, ``op$*``) is dropped."""
        recv = self._ctl_qable.recv
        handlers = {"catalog": self._op_catalog, "open": self._op_open, "close": self._op_close, "reset": self._op_reset}
        while True:
            query = recv()
            with query:
                key = str(query.key_expr)
                op = key.rsplit("/", 1)[-1]
                reply_key = self.keys.ctl(self.iid, op)
                handler = handlers.get(op)
                if handler is None or (op != "catalog" and key != reply_key):
                    if handler is None and key == reply_key and _concrete(key):
                        reply = P.error_reply(P.ErrorCode.UNKNOWN_OP.value,
                                              f"no control operation {op!r}; known: {sorted(handlers)}")
                        self._reply(query, reply_key, P.encode(reply))
                    else:
                        self.peers.note("ctl_key", key)
                    continue
                payload = query.payload
                data = payload.to_bytes() if payload is not None else b""
                try:
                    if op == "catalog" and not data:
                        msg = {"v": P.PROTOCOL_VERSION}
                    else:
                        msg = P.decode(data, self.config.max_message_bytes)
                    reply = handler(msg)
                except P.ProtocolError as e:
                    reply = e.reply()
                except Exception as e:  # a bug: say so, keep serving
                    log.exception("control %s failed", op)
                    reply = P.error_reply(P.ErrorCode.INTERNAL.value, f"{op} failed: {type(e).__name__}: {e}")
                self._reply(query, reply_key, P.encode(reply))

    def _clients_loop(self) -> None:
        recv = self._clients_sub.recv
        while True:
            sample = recv()
            key = str(sample.key_expr)
            cid = key.rsplit("/", 1)[-1]
            if not _is_id(cid) or key != self.keys.alive_client(cid):
                self.peers.note("client_token", key)
                continue
            with self._lock:
                if sample.kind == zenoh.SampleKind.DELETE:
                    self._clients_alive.discard(cid)
                    self._client_gone[cid] = self._last_close = time.monotonic()
                    self._trim_due = True  # a gone client's link state in Zenoh is freed: give it back too
                else:
                    self._clients_alive.add(cid)
                    self._client_gone.pop(cid, None)

    def _sweep(self) -> None:
        """Free the sessions of clients gone longer than the grace, and idle sessions; say when the log fails."""
        if self._mcap is not None and self._mcap.failure != self._failure_seen:
            failure = self._failure_seen = self._mcap.failure
            if failure is None:
                log.warning("the MCAP log is written again (%s): serving again", self._mcap.path)
            elif self._refuse_unlogged:
                log.error("%s: refusing new sessions and steps (not_recording) until it can be written again "
                          "(--on-record-error refuse)", failure)
            else:
                log.error("%s: serving on, UNLOGGED (--on-record-error continue)", failure)
        now = time.monotonic()
        grace, idle, tokenless = self.config.client_grace, self.config.idle_timeout, self.config.tokenless_grace
        doomed: list[tuple[ServedSession, str, str]] = []
        with self._lock:
            gone = {c for c, t in self._client_gone.items() if now - t >= grace}
            for c in gone:
                del self._client_gone[c]
            alive = self._clients_alive
            for s in self._sessions.values():
                if s.client in gone:
                    doomed.append((s, "client_gone", f"client {s.client}'s liveliness token is gone"))
                elif idle > 0 and now - s.last_active > idle:
                    doomed.append((s, "idle", f"no request for {idle:g} s"))
                elif tokenless > 0 and s.client not in alive and now - s.last_active > tokenless:
                    doomed.append((s, "idle", f"no request for {tokenless:g} s from client {s.client}, which shows "
                                              f"no liveliness token (--tokenless-grace)"))
        for s, reason, message in doomed:
            self._close(s, reason, message)
        if self._trim_due and now - self._last_close >= 1.0:  # once a burst of closes has settled
            self._trim_due = False
            if self._trim is not None:
                self._trim(0)  # the closed sessions' memory back to the system (glibc keeps freed heap otherwise)

    # -- control operations --------------------------------------------------------
    def _op_catalog(self, msg: dict) -> dict:
        return {
            "v": P.PROTOCOL_VERSION,
            "instance": self.iid,
            "sessions": len(self._sessions),
            "max_sessions": self.config.max_sessions,
            "roms": self.registry.catalog(),
            **({"refused": self.registry.refused_catalog(for_peers=True)} if self.registry.refused else {}),
        }

    def _op_open(self, msg: dict) -> dict:
        rom_key, client, options = P.parse_open_request(msg)
        resume = P.parse_resume(msg)
        if self._stopping.is_set():
            raise P.ProtocolError(P.ErrorCode.SHUTTING_DOWN.value, f"instance {self.iid} is shutting down")
        failure = self._mcap.failure if self._refuse_unlogged else None
        if failure is not None:
            raise P.ProtocolError(P.ErrorCode.NOT_RECORDING.value,
                                  f"instance {self.iid} opens no session while it cannot log it: {failure} "
                                  f"(--on-record-error refuse)")
        entry = self.registry.find(rom_key)
        if entry is None:
            known = [e.id for e in self.registry.entries()]
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_ROM.value,
                                  f"no ROM {rom_key!r} on instance {self.iid}; it serves: {known}")
        if len(self._sessions) >= self.config.max_sessions:
            raise P.ProtocolError(P.ErrorCode.TOO_MANY_SESSIONS.value,
                                  f"instance {self.iid} holds its maximum of {self.config.max_sessions} sessions")
        quota = self.config.max_sessions_per_client
        if self._per_client[client] >= quota:
            raise P.ProtocolError(P.ErrorCode.TOO_MANY_SESSIONS.value,
                                  f"client {client!r} holds its maximum of {quota} sessions on instance {self.iid} "
                                  f"(--max-sessions-per-client)")
        owner = None
        if self.config.session_ids == "owner":  # docs/deployment.md: a router ACL per identity
            owner = P.session_owner(client)
            if owner is None:
                raise P.ProtocolError(P.ErrorCode.BAD_MESSAGE.value,
                                      f"instance {self.iid} names sessions by owner (--session-ids owner): the client "
                                      f"id must be IDENTITY-..., got {client!r} (connect with identity=)")
            if resume is not None and P.session_owner(resume) != owner:
                raise P.ProtocolError(P.ErrorCode.UNKNOWN_SESSION.value,
                                      f"no session {resume!r} of {owner!r} to resume on instance {self.iid}",
                                      session=resume)
        if resume is not None:
            sess = self._resume(resume, client)
            sid, entry, options = sess.sid, sess.entry, sess.options
            log.info("resuming session %s from its snapshot at next seq %d", sid, sess.next_seq)
        else:
            sid = secrets.token_hex(6) if owner is None else f"{owner}-{secrets.token_hex(6)}"
            sess = ServedSession(sid, client, entry, options, self.config.reply_cache, self.config.max_message_bytes)
        iid, keys = self.iid, self.keys
        sess.publisher = self._z.declare_publisher(
            keys.session_out(iid, sid), encoding=_ENCODING,
            congestion_control=zenoh.CongestionControl.BLOCK, express=False,
        )
        sess.token = self._z.liveliness().declare_token(keys.alive_session(iid, sid))
        if self.recorder is not None:  # opened in the log before any of its steps can arrive
            sess.recorder = self.recorder
            self.recorder.session_opened(sid, session_info(entry.rom, entry.id, options, client=client,
                                                           instance=iid, source=entry.source))
        with self._lock:
            self._sessions[sid] = sess
            self._by_in[keys.session_in(iid, sid)] = sess
            self._by_step[keys.session_step(iid, sid)] = sess
            self._per_client[client] += 1
            self._closed_in.pop(keys.session_in(iid, sid), None)
        log.info("opened session %s on %s for client %s (%s)", sid, entry.id, client,
                 ", ".join(f"{k}={v}" for k, v in options.items()))
        return sess.describe(iid, keys)

    def _find_session(self, msg: dict) -> ServedSession:
        sid = P.parse_session_request(msg)
        sess = self._sessions.get(sid)
        if sess is None:
            raise P.ProtocolError(P.ErrorCode.UNKNOWN_SESSION.value,
                                  f"no open session {sid!r} on instance {self.iid}", session=sid)
        return sess

    def _op_close(self, msg: dict) -> dict:
        sess = self._find_session(msg)
        self._close(sess, "closed", "closed by the client")
        return {"v": P.PROTOCOL_VERSION, "session": sess.sid, "closed": True, "steps": sess.steps_applied}

    def _op_reset(self, msg: dict) -> dict:
        sess = self._find_session(msg)
        with sess.lock:
            sess.reset()
            self._persist(sess, force=True)
            if sess.recorder is not None:
                sess.recorder.event(sess.sid, "reset", {"next_seq": 1})
        return {"v": P.PROTOCOL_VERSION, "session": sess.sid, "next_seq": sess.next_seq}

    def _close(self, sess: ServedSession, reason: str, message: str) -> None:
        iid, keys = self.iid, self.keys
        with self._lock:
            if self._sessions.pop(sess.sid, None) is None:
                return
            in_key = keys.session_in(iid, sess.sid)
            self._by_in.pop(in_key, None)
            self._by_step.pop(keys.session_step(iid, sess.sid), None)
            self._per_client[sess.client] -= 1
            if self._per_client[sess.client] <= 0:
                del self._per_client[sess.client]
            self._closed_in[in_key] = sess.sid
            while len(self._closed_in) > _RECENTLY_CLOSED:
                self._closed_in.popitem(last=False)
            self._last_close = time.monotonic()
            self._trim_due = True
        with sess.lock:
            sess.closed = True
            if sess.recorder is not None:
                sess.recorder.event(sess.sid, "close", {"reason": reason, "message": message,
                                                        "steps": sess.steps_applied})
            try:
                if reason != "closed":
                    sess.publisher.put(P.encode(P.event_closed(sess.sid, reason, message)))
                sess.publisher.undeclare()
                sess.token.undeclare()
            except zenoh.ZError:
                log.warning("session %s: Zenoh refused the undeclaration (closing?)", sess.sid)
        if reason != "shutdown":  # a shutdown keeps it, for a resume after the restart
            self._drop_snapshot(sess.sid)
        log.info("closed session %s (%s) after %d step(s)", sess.sid, reason, sess.steps_applied)
