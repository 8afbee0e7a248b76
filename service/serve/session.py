"""One client session: a :class:`Simulation`, its sequence bookkeeping and its cached replies.

Exactly-once, in-order steps (docs/protocol.md, "Sequence numbers"):

* ``seq == next_seq``: the step is applied, its reply cached, ``next_seq`` advances;
* ``seq < next_seq`` and cached with the same request bytes: the cached reply
  again, bit for bit, and nothing is applied (a client retry);
  with different bytes: ``seq_conflict``; no longer cached: ``stale_seq``;
* ``seq > next_seq``: ``seq_gap`` naming ``expected_seq``; nothing applied;
* inputs the evaluator refuses (NaN/Inf, wrong counts, out of box under
  ``error``): ``bad_input`` / ``out_of_box``; the state is unchanged (the
  evaluator checks before it moves) and the same ``seq`` may be sent again.

Error replies are not cached. Transport-free: the service hands payload
bytes in and publishes the bytes that come out.

Telemetry (docs/telemetry.md): with a ``recorder`` set, every request the
session answers by applying it (with the ``StepResult``) or by refusing it
(``result=None``: bad input, out of box, gap, stale or conflicting seq) goes
to ``recorder.step`` with the request and reply bytes verbatim; a reply
re-sent from the cache is not recorded (it changes nothing), and a request
that cannot be decoded is an ``error`` event. The calls only queue (the
recorders have their own threads) and are made under the session's lock, so
a session's records stay in order.
"""

from __future__ import annotations

import threading
import time
from typing import Sequence

import numpy as np

from aerorom_client import protocol as P

from ..online.evaluator import FIELDS, InputError, OutOfBoxError, Simulation, SimulationOptions, step_many
from ..online.statespace import RealizationError
from .registry import RomEntry

__all__ = ["ServedSession", "make_simulation", "step_batch", "SNAPSHOT_KIND"]

#: the ``kind`` of a session snapshot file (``--snapshot-dir``)
SNAPSHOT_KIND = "aerorom-session-snapshot"

_perf = time.perf_counter
#: row index of each field in ``BatchResult.rows`` (the evaluator's field order)
_ROW = {f: k for k, f in enumerate(FIELDS)}


def make_simulation(entry: RomEntry, options: dict) -> Simulation:
    """The session's :class:`Simulation`; :class:`aerorom_client.protocol.ProtocolError` ``bad_option`` if refused
    (a bad option, a variant this ROM lacks, or a state-space realization that cannot meet ``realization_tol``)."""
    try:
        opts = SimulationOptions(**{name: options.get(name, default) for name, default in P.OPEN_OPTIONS.items()})
        return Simulation(entry.rom, opts)
    except RealizationError as e:
        raise P.ProtocolError(
            P.ErrorCode.BAD_OPTION.value,
            f"convolution 'state-space' refused for ROM {entry.id!r} (realization_tol={opts.realization_tol:g}, "
            f"realization_max_order={opts.realization_max_order}): {e}",
        ) from None
    except ValueError as e:
        raise P.ProtocolError(P.ErrorCode.BAD_OPTION.value, f"{e}; this ROM's variants: {entry.describe()['variants']}") from None


class ServedSession:
    """The service's side of one session (thread-safe: every operation holds ``lock``)."""

    def __init__(self, sid: str, client: str, entry: RomEntry, options: dict, cache_size: int = 64,
                 max_bytes: int = P.MAX_MESSAGE_BYTES):
        self.sid = sid
        self.client = client
        self.entry = entry
        self.options = dict(options)
        self.sim = make_simulation(entry, options)
        # sessions with equal keys can be stepped together by ``step_many`` (one ROM object, same options)
        self.batch_key = None if options["fc_variance"] else (id(entry.rom), self.sim.options)
        self.n_inputs = len(entry.rom.conditions) + len(entry.rom.modes)
        self.n_conditions = len(entry.rom.conditions)
        self.next_seq = 1
        self.cache_size = cache_size
        self.max_bytes = max_bytes
        self._cache: dict[int, tuple[bytes, bytes]] = {}
        self.lock = threading.Lock()
        self.closed = False
        self.last_active = time.monotonic()
        self.steps_applied = 0
        self.snapshot_at = 0  # steps_applied when the last snapshot was written
        # set by the service: the Zenoh publisher of the out key and the session's liveliness token
        self.publisher = None
        self.token = None
        # set by the service when it records (aerorom_service.telemetry.Recorder), else None
        self.recorder = None

    # -- steps ----------------------------------------------------------------
    def handle_step(self, payload: bytes) -> bytes:
        """The reply bytes for one step request's payload (call with ``lock`` held)."""
        todo = self.prepare(payload)
        if type(todo) is bytes:
            return todo
        seq, t, c, q = todo
        try:
            t0 = _perf()
            r = self.sim.step(c, q)
            us = (_perf() - t0) * 1e6
        except InputError as e:
            return self.refused(seq, e, payload, t)
        return self.commit(seq, t, payload, r, us)

    def prepare(self, payload: bytes):
        """Reply bytes now (bad message, retry, gap), or ``(seq, t, conditions, q)`` to evaluate."""
        self.last_active = time.monotonic()
        try:
            msg = P.decode(payload, self.max_bytes)
            seq, t, c, q = P.parse_step_request(msg)
        except P.ProtocolError as e:
            if self.recorder is not None:
                self.recorder.event(self.sid, "error", {"code": e.code, "message": e.message, "seq": None})
            return P.encode(e.reply(session=self.sid, expected_seq=self.next_seq))
        if seq != self.next_seq:
            reply, cached = self._not_next(seq, payload)
            if not cached and self.recorder is not None:
                self.recorder.step(self.sid, payload, reply, t, seq, None)
            return reply
        return seq, t, c, q

    def refused(self, seq: int, e: InputError, payload: bytes, t: float) -> bytes:
        """The error reply of a step the evaluator refused (its state did not move); recorded."""
        if isinstance(e, OutOfBoxError):
            reply = P.encode(P.error_reply(P.ErrorCode.OUT_OF_BOX.value, str(e), session=self.sid, seq=seq,
                                           expected_seq=self.next_seq, inputs=list(e.inputs)))
        else:
            reply = P.encode(P.error_reply(P.ErrorCode.BAD_INPUT.value, str(e), session=self.sid, seq=seq,
                                           expected_seq=self.next_seq))
        if self.recorder is not None:
            self.recorder.step(self.sid, payload, reply, t, seq, None)
        return reply

    def commit(self, seq: int, t: float, payload: bytes, r, us: float) -> bytes:
        """Encode, cache and record the reply of applied step ``seq`` (``r`` a StepResult); advance ``next_seq``."""
        reply = self.commit_lists(seq, t, payload, r.n, r.outputs.tolist(), r.fc.tolist(), r.y_conv.tolist(),
                                  r.weights.tolist(), int(r.out_of_box), us,
                                  None if r.fc_variance is None else r.fc_variance.tolist())
        if self.recorder is not None:
            self.recorder.step(self.sid, payload, reply, t, seq, r)
        return reply

    def commit_lists(self, seq: int, t: float, payload: bytes, n: int, outputs: list, fc: list, y_conv: list,
                     weights: list, mask: int, us: float, fc_variance: list | None = None) -> bytes:
        """Encode and cache the reply of applied step ``seq``; advance ``next_seq`` (the caller records it)."""
        reply = P.encode(P.step_reply(seq, t, n, outputs, fc, y_conv, weights, mask, us, fc_variance))
        cache = self._cache
        cache[seq] = (payload, reply)
        if len(cache) > self.cache_size:
            del cache[next(iter(cache))]
        self.next_seq = seq + 1
        self.steps_applied += 1
        return reply

    def _not_next(self, seq: int, payload: bytes) -> tuple[bytes, bool]:
        """``(reply, from_cache)`` for a seq that is not the next one: an error, or the cached reply of a retry."""
        nxt = self.next_seq
        if seq > nxt:
            return P.encode(P.error_reply(
                P.ErrorCode.SEQ_GAP.value, f"seq {seq} is ahead: the next step this session applies is seq {nxt}",
                session=self.sid, seq=seq, expected_seq=nxt)), False
        hit = self._cache.get(seq)
        if hit is None:
            oldest = next(iter(self._cache), nxt)
            return P.encode(P.error_reply(
                P.ErrorCode.STALE_SEQ.value,
                f"seq {seq} was applied but its reply is no longer cached (cached: {oldest}..{nxt - 1}); the next is seq {nxt}",
                session=self.sid, seq=seq, expected_seq=nxt)), False
        if hit[0] != payload:
            return P.encode(P.error_reply(
                P.ErrorCode.SEQ_CONFLICT.value,
                f"seq {seq} was already applied with a different message; a retry must resend the same bytes; the next is seq {nxt}",
                session=self.sid, seq=seq, expected_seq=nxt)), False
        return hit[1], True

    # -- control ----------------------------------------------------------------
    def reset(self) -> None:
        """Back to rest; the next seq is 1 again; cached replies dropped (call with ``lock`` held)."""
        self.sim.reset()
        self.next_seq = 1
        self._cache.clear()
        self.last_active = time.monotonic()

    # -- snapshots (docs/reliability.md, "Restart and resume") ---------------------------
    def snapshot(self) -> bytes:
        """The session's state as msgpack bytes (no pickle): ROM hash, options, next seq, state, reply cache."""
        st = self.sim.state()
        lags = np.ascontiguousarray(st["lags"], dtype="<f8")
        extra = {}  # further state arrays (e.g. the unsteady correction's lag filters), by name
        for k in sorted(set(st) - {"lags", "n"}):
            a = np.ascontiguousarray(st[k], dtype="<f8")
            extra[k] = [a.tobytes(), list(a.shape)]
        return P.encode({
            "v": P.PROTOCOL_VERSION, "kind": SNAPSHOT_KIND, "session": self.sid, "client": self.client,
            "rom_hash": self.entry.rom.content_hash, "rom_id": self.entry.id, "options": dict(self.options),
            "next_seq": self.next_seq, "steps_applied": self.steps_applied, "n": int(st["n"]),
            "lags": lags.tobytes(), "lags_shape": list(lags.shape), "extra": extra,
            "cache": [[k, a, b] for k, (a, b) in self._cache.items()],
        })

    def restore(self, snap: dict) -> None:
        """Load a decoded :meth:`snapshot` (checked: :class:`ValueError` if it does not fit this session)."""
        shape = snap.get("lags_shape")
        lags, n, nxt = snap.get("lags"), snap.get("n"), snap.get("next_seq")
        if (type(shape) is not list or not all(type(x) is int and x >= 0 for x in shape) or type(lags) is not bytes
                or type(n) is not int or n < 0 or type(nxt) is not int or nxt < 1):
            raise ValueError("snapshot fields of the wrong type")
        if int(np.prod(shape)) * 8 != len(lags):
            raise ValueError(f"snapshot state of {len(lags)} bytes does not match its shape {shape}")
        arr = np.frombuffer(lags, dtype="<f8").reshape(shape)
        state = {"lags": arr, "n": np.int64(n)}
        extra = snap.get("extra", {})
        if type(extra) is not dict:
            raise ValueError("snapshot extra state is malformed")
        for k, e in extra.items():
            if (type(k) is not str or type(e) is not list or len(e) != 2 or type(e[0]) is not bytes
                    or type(e[1]) is not list or not all(type(x) is int and x >= 0 for x in e[1])
                    or int(np.prod(e[1])) * 8 != len(e[0])):
                raise ValueError("snapshot extra state is malformed")
            state[k] = np.frombuffer(e[0], dtype="<f8").reshape(e[1])
        self.sim.load_state(state)  # checks the shapes against this ROM
        cache = {}
        for e in snap.get("cache", []):
            if (type(e) is not list or len(e) != 3 or type(e[0]) is not int or type(e[1]) is not bytes
                    or type(e[2]) is not bytes):
                raise ValueError("snapshot reply cache is malformed")
            cache[e[0]] = (e[1], e[2])
        self._cache = cache
        self.next_seq = nxt
        self.steps_applied = int(snap.get("steps_applied", 0)) if type(snap.get("steps_applied")) is int else 0
        self.snapshot_at = self.steps_applied

    def describe(self, iid: str, keys: P.Keys) -> dict:
        entry = self.entry.describe()
        return {
            "v": P.PROTOCOL_VERSION,
            "session": self.sid,
            "instance": iid,
            "rom": entry,
            "options": dict(self.options),
            "next_seq": self.next_seq,
            "keys": {
                "in": keys.session_in(iid, self.sid),
                "out": keys.session_out(iid, self.sid),
                "step": keys.session_step(iid, self.sid),
                "alive": keys.alive_session(iid, self.sid),
                "ctl": keys.ctl_all(iid),
            },
        }


def step_batch(items: Sequence[tuple[ServedSession, bytes]]) -> list[bytes]:
    """Reply bytes for many step requests at once, in order (call with every session's ``lock`` held).

    Requests are taken in rounds: each round holds at most one request per
    session (a pipelining client may have several in the batch), and a
    session's later requests are judged after its earlier ones. Within a
    round, sessions of one ROM and the same options go to
    :func:`~aerorom_service.online.evaluator.step_many` together (the same
    bits as stepping each alone); ``compute_us`` is then the batch's time
    divided among its rows.
    """
    replies: list = [None] * len(items)
    pending = list(range(len(items)))
    while pending:
        seen: set[int] = set()
        this_round, later = [], []
        for i in pending:
            key = id(items[i][0])
            (later if key in seen else this_round).append(i)
            seen.add(key)
        groups: dict = {}
        for i in this_round:
            sess, payload = items[i]
            todo = sess.prepare(payload)
            if type(todo) is bytes:
                replies[i] = todo
                continue
            seq, t, c, q = todo
            if sess.batch_key is None or len(c) + len(q) != sess.n_inputs or len(c) != sess.n_conditions:
                replies[i] = sess.handle_step(payload)  # wrong counts get the evaluator's own message
                continue
            groups.setdefault(sess.batch_key, []).append((i, sess, seq, t, c, q))
        for group in groups.values():
            if len(group) == 1:
                i, sess, *_ = group[0]
                replies[i] = sess.handle_step(items[i][1])
                continue
            X = np.array([[*c, *q] for _, _, _, _, c, q in group], dtype=np.float64)
            t0 = _perf()
            res = step_many([g[1].sim for g in group], X)
            us = (_perf() - t0) * 1e6 / len(group)
            rows = res.rows  # (B, fields, p), fields in the order of BatchResult's docstring
            outputs, fc, y_conv = (rows[:, _ROW[f]].tolist() for f in ("outputs", "fc", "y_conv"))
            weights, masks = res.weights.tolist(), res.out_of_box.tolist()
            for b, (i, sess, seq, t, _, _) in enumerate(group):
                err = res.errors[b]
                payload = items[i][1]
                if err is not None:
                    replies[i] = sess.refused(seq, err, payload, t)
                else:
                    n = sess.sim.n
                    replies[i] = reply = sess.commit_lists(seq, t, payload, n, outputs[b], fc[b], y_conv[b],
                                                           weights[b], masks[b], us)
                    if sess.recorder is not None:
                        sess.recorder.step(sess.sid, payload, reply, t, seq, res.result(b, n))
        pending = later
    return replies
