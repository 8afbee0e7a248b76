"""The synchronous client: ``connect()`` -> :class:`Service` -> :class:`Session` -> ``step`` / ``run``.

Per step the session publishes the request on its ``in`` key and blocks in
``recv()`` on a ring-channel subscriber of its ``out`` key (the fastest
receive path in zenoh-python). Zenoh's ``recv()`` has no timeout, so a
watchdog thread, one per :class:`Service`, wakes a waiting session with a
session-local marker when its deadline passes; the session then resends
the same bytes (same ``seq``: the service answers from its reply cache and
does not advance) until the step's ``timeout`` is spent.

A message on a session's subscriber is taken only if it came on exactly the
session's ``out`` key, decodes, names this session (errors, events) or is a
well-formed step reply, and carries a ``seq`` the session waits for; anything
else is counted in ``Session.stats`` and dropped, never raised. An error
without ``seq`` that names the session (``not_recording``, ``unknown_session``,
``bad_message``) is confirmed by sending the same request to the session's
``step`` queryable, whose answer is taken instead.

No thread of the client keeps a process alive: the watchdog is a daemon, the
liveliness of each session is read from a channel by the watchdog (no Zenoh
callback thread), and at interpreter exit an ``atexit`` hook closes what is
left open (the sessions on the service, within ``_EXIT_TIMEOUT``, then the
Zenoh session), so a script that never calls ``close()`` exits at once.
"""

from __future__ import annotations

import atexit
import random
import secrets
import threading
import time
import uuid
import weakref
from typing import Any, Iterable, Mapping, Sequence

import msgpack
import numpy as np
import zenoh

from . import options as _O
from . import protocol as P
from .config import zenoh_config
from .errors import AeroromError, NoServiceError, SessionLost, StepTimeout, error_from_reply

__all__ = ["connect", "Service", "Session", "StepReply", "RunReply"]

_ENCODING = zenoh.Encoding(P.ENCODING)
_BLOCK = zenoh.CongestionControl.BLOCK
_LOCAL = zenoh.Locality.SESSION_LOCAL
_MAX_REPLY_BYTES = 64 << 20
#: first byte of a watchdog marker: 0xc1 is never used by msgpack, so no reply starts with it; each
#: Service adds 8 random bytes (``Service._wake``), so no other Zenoh session can forge a marker
_WAKE = b"\xc1"
_WAKE_LEN = 9
_mono = time.monotonic
#: seconds the close requests sent at interpreter exit may take, all sessions together (sent in parallel)
_EXIT_TIMEOUT = 0.5
#: why a message on a session's subscriber was dropped (``Session.stats``; ``"dropped"`` is their sum): not
#: exactly the session's out key; not one protocol map; an error or event of another session; a malformed
#: reply; a seq not waited for (a retry's duplicate too); an error without seq that the service, asked again
#: with the same request on the session's step queryable, did not confirm
DROP_REASONS = ("wrong_key", "undecodable", "wrong_session", "malformed", "unexpected_seq", "no_seq_error")
_REPLY_FIELDS = frozenset(("v", "seq", "t", "n", "outputs", "fc", "y_conv", "weights", "out_of_box", "compute_us"))
_REPLY_ALLOWED = _REPLY_FIELDS | {"fc_variance"}
_NUM = frozenset((float, int))


def _numbers(v, n: int) -> bool:
    """``v`` is a list of ``n`` numbers (any length for ``n < 0``)."""
    if type(v) is not list or (n >= 0 and len(v) != n):
        return False
    for x in v:
        if type(x) not in _NUM:
            return False
    return True


#: every Service not yet closed (weakly: the hook never keeps one alive)
_live_services: "weakref.WeakSet[Service]" = weakref.WeakSet()


def _close_all_at_exit() -> None:
    """atexit: close, best-effort and bounded, whatever the program left open (see the module docstring).

    Runs after the interpreter has joined the program's non-daemon threads,
    so a thread still stepping a session has finished by then.
    """
    for service in list(_live_services):
        try:
            service._close_at_exit()
        except BaseException:  # noqa: BLE001 - never in the way of the exit
            pass


atexit.register(_close_all_at_exit)


class StepReply:
    """One step's reply: dicts by output name, plus the step's bookkeeping.

    ``outputs``, ``fc``, ``y_conv`` (and ``fc_variance`` when asked for) map
    output names to floats, bit-identical to the in-process evaluator;
    ``weights`` are the blend weights over the step-response Machs;
    ``out_of_box`` the bitmask over inputs (conditions, then modes) and
    ``out_of_box_inputs`` their names; ``compute_us`` the service's evaluation time.
    """

    __slots__ = ("message", "_names", "_inputs", "_outputs", "_fc", "_y_conv", "_fc_variance")

    def __init__(self, msg: dict, outputs: Sequence[str], inputs: Sequence[str]):
        self.message = msg
        self._names = outputs
        self._inputs = inputs
        self._outputs = self._fc = self._y_conv = self._fc_variance = None

    # the dicts are built on first use, off the step's critical path
    @property
    def outputs(self) -> dict[str, float]:
        if self._outputs is None:
            self._outputs = dict(zip(self._names, self.message["outputs"]))
        return self._outputs

    @property
    def fc(self) -> dict[str, float]:
        if self._fc is None:
            self._fc = dict(zip(self._names, self.message["fc"]))
        return self._fc

    @property
    def y_conv(self) -> dict[str, float]:
        if self._y_conv is None:
            self._y_conv = dict(zip(self._names, self.message["y_conv"]))
        return self._y_conv

    @property
    def fc_variance(self) -> dict[str, float] | None:
        fv = self.message.get("fc_variance")
        if fv is not None and self._fc_variance is None:
            self._fc_variance = dict(zip(self._names, fv))
        return self._fc_variance

    @property
    def seq(self) -> int:
        return self.message["seq"]

    @property
    def t(self) -> float:
        return self.message["t"]

    @property
    def n(self) -> int:
        return self.message["n"]

    @property
    def weights(self) -> list[float]:
        return self.message["weights"]

    @property
    def out_of_box(self) -> int:
        return self.message["out_of_box"]

    @property
    def out_of_box_inputs(self) -> tuple[str, ...]:
        mask = self.message["out_of_box"]
        return tuple(n for k, n in enumerate(self._inputs) if mask >> k & 1) if mask else ()

    @property
    def compute_us(self) -> float:
        return self.message["compute_us"]

    def __repr__(self) -> str:
        outs = ", ".join(f"{k}={v:.6g}" for k, v in self.outputs.items())
        return f"StepReply(seq={self.seq}, t={self.t!r}, {outs})"


class RunReply:
    """A pipelined run's replies stacked: arrays ``(N, p)`` in the ROM's output order."""

    def __init__(self, msgs: list[dict], outputs: Sequence[str]):
        self.names = tuple(outputs)
        self.seq = np.array([m["seq"] for m in msgs], dtype=np.int64)
        self.t = np.array([m["t"] for m in msgs], dtype=np.float64)
        self.outputs = np.array([m["outputs"] for m in msgs], dtype=np.float64).reshape(len(msgs), -1)
        self.fc = np.array([m["fc"] for m in msgs], dtype=np.float64).reshape(len(msgs), -1)
        self.y_conv = np.array([m["y_conv"] for m in msgs], dtype=np.float64).reshape(len(msgs), -1)
        self.weights = np.array([m["weights"] for m in msgs], dtype=np.float64).reshape(len(msgs), -1)
        self.out_of_box = np.array([m["out_of_box"] for m in msgs], dtype=np.int64)
        self.compute_us = np.array([m["compute_us"] for m in msgs], dtype=np.float64)

    def __len__(self) -> int:
        return self.seq.size

    def output(self, name: str) -> np.ndarray:
        return self.outputs[:, self.names.index(name)]


class _Inbox:
    """What the watchdog needs to wake a session blocked in ``recv()`` and to see its liveliness token go."""

    __slots__ = ("key", "wake", "alive", "alarm", "fired", "arm_id", "lost", "lost_sent")

    def __init__(self, key: str, wake: bytes, alive=None):
        self.key = key
        self.wake = wake  # the Service's marker prefix
        self.alive = alive  # the liveliness subscriber (a ring channel) of the session's token, polled by the watchdog
        self.alarm: tuple[float, int] | None = None  # (deadline, arm id): one attribute, so set atomically
        self.fired = 0
        self.arm_id = 0
        self.lost: str | None = None
        self.lost_sent = False

    def arm(self, deadline: float) -> int:
        self.arm_id += 1
        self.alarm = (deadline, self.arm_id)
        return self.arm_id


_GONE = "the session's liveliness token vanished (instance stopped or session freed)"


class _Watchdog:
    """One daemon thread per client: puts a session-local marker on an inbox's key when its alarm is due or its
    session's liveliness token is gone (read from the inbox's channel every other tick: no Zenoh callback thread)."""

    def __init__(self, z: zenoh.Session, tick: float = 0.005):
        self._z = z
        self._tick = tick
        self._boxes: set[_Inbox] = set()
        self.lock = threading.Lock()  # held while the thread reads the boxes' liveliness channels
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="aerorom-client-watchdog", daemon=True)
        self._thread.start()

    def add(self, box: _Inbox) -> None:
        self._boxes.add(box)

    def discard(self, box: _Inbox) -> None:
        """Forget ``box``; once this returns the thread no longer touches its liveliness subscriber."""
        with self.lock:
            self._boxes.discard(box)
            box.alive = None

    def _poll(self, boxes) -> None:
        delete = zenoh.SampleKind.DELETE
        with self.lock:
            for box in boxes:
                sub = box.alive
                if sub is None or box.lost is not None:
                    continue
                try:
                    while True:
                        sample = sub.try_recv()
                        if sample is None:
                            break
                        if sample.kind == delete:
                            box.lost = _GONE
                            break
                except Exception:  # noqa: BLE001 - the subscriber or the Zenoh session was closed
                    box.alive = None

    def _loop(self) -> None:
        n = 0
        while not self._stop.wait(self._tick):
            now = _mono()
            boxes = list(self._boxes)
            n += 1
            if n & 1:
                self._poll(boxes)
            for box in boxes:
                try:
                    if box.lost is not None and not box.lost_sent:
                        box.lost_sent = True
                        self._z.put(box.key, box.wake + b"L", allowed_destination=_LOCAL)
                    a = box.alarm
                    if a is not None and now >= a[0] and box.fired != a[1]:
                        box.fired = a[1]
                        self._z.put(box.key, box.wake + a[1].to_bytes(8, "little"), allowed_destination=_LOCAL)
                except zenoh.ZError:
                    return

    def stop(self, timeout: float = 1.0) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(timeout=timeout)


def _floats(x, what: str) -> list:
    if type(x) is list:
        try:
            return [float(v) for v in x]
        except (TypeError, ValueError):
            raise TypeError(f"{what} must be a sequence of numbers, got {x!r}") from None
    if isinstance(x, np.ndarray):
        return x.astype(np.float64, copy=False).reshape(-1).tolist()
    try:
        return [float(v) for v in x]
    except (TypeError, ValueError):
        raise TypeError(f"{what} must be a sequence of numbers, got {x!r}") from None


def _open_options(*args, **named) -> dict:
    """The ``options`` of an open request, from session options given in :data:`~aerorom_client.options.SESSION_OPTIONS`
    order or by name (a ``None`` is not given: the service's default; an unknown name is a :class:`TypeError`).
    The values are the service's to check (a bad one is ``bad_option``). Sent: the ``always_sent`` options and the
    others given that take effect (:func:`~aerorom_client.options.significant`), so a default open is the same
    message as before the later options existed."""
    given = {k: v for k, v in _O.bind(args, named).items() if v is not None}
    for k, v in given.items():
        if _O.OPTIONS[k].type is str and type(v) is int:
            given[k] = str(v)  # blend=1 travels as "1"
    sent = _O.significant(given, coerce=False)
    return {k: v for k, v in sent.items() if k in given or _O.OPTIONS[k].always_sent}


def _open_signature(method, options_after: str = "rom"):
    """``method``'s signature with every session option as a keyword (for help() and IDEs that read it)."""
    import inspect

    sig = inspect.signature(method)
    params = [p for p in sig.parameters.values() if p.kind is not inspect.Parameter.VAR_KEYWORD]
    at = [p.name for p in params].index(options_after) + 1
    opts = [inspect.Parameter(o.name, inspect.Parameter.KEYWORD_ONLY, default=o.default, annotation=o.annotation)
            for o in _O.SESSION_OPTIONS]
    method.__signature__ = sig.replace(parameters=params[:at] + opts + params[at:])
    return method


class _SessionBase:
    """What the sync and asyncio sessions share: names, request building, reply checks."""

    def __init__(self, service: "Service", reply: dict, options: dict, timeout: float, retry_interval: float):
        self.service = service
        self.id: str = reply["session"]
        self.instance: str = reply["instance"]
        self.rom: dict = reply["rom"]
        self.rom_id: str = self.rom["id"]
        self.options: dict = dict(reply.get("options", options))
        self._open_options = dict(options)
        self.conditions: tuple[str, ...] = tuple(self.rom["conditions"])
        self.modes: tuple[str, ...] = tuple(self.rom["modes"])
        self.outputs: tuple[str, ...] = tuple(self.rom["outputs"])
        self.inputs = self.conditions + self.modes
        self.dt: float = self.rom["dt"]
        self.keys: dict = reply["keys"]
        self.next_seq: int = reply.get("next_seq", 1)
        self.timeout = timeout
        self.retry_interval = retry_interval
        self.closed = False
        self._dropped: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self._out_key: str = self.keys["out"]
        self._step_key: str = self.keys["step"]
        self._p = len(self.outputs)
        self._retry_at = 0.0
        # (seq, n): a step refused at ``seq`` still has ``n`` answers to come on the subscriber (refusals of copies
        # sent before the client raised: retries, or the copy a confirmation overtook); errors are not cached,
        # so a retry of that seq with corrected inputs must not take one of them for its own answer
        self._leftover: tuple[int, int] | None = None
        # one packer per session: a session is stepped from one thread at a time
        self._pack = msgpack.Packer(use_bin_type=True, use_single_float=False, autoreset=True).pack

    def _conditions(self, conditions, named: Mapping[str, Any]) -> list:
        if conditions is None:
            if len(named) == len(self.conditions):
                try:  # the common case: every condition as a keyword (mach=8.0)
                    return [float(named[n]) for n in self.conditions]
                except (KeyError, TypeError, ValueError):
                    pass
            conditions = named
        elif named:
            raise TypeError("give conditions either as conditions=... or as keywords, not both")
        if isinstance(conditions, Mapping):
            unknown = set(conditions) - set(self.conditions)
            if unknown:
                raise TypeError(f"unknown condition(s) {sorted(unknown)}; this ROM takes {list(self.conditions)}")
            missing = [n for n in self.conditions if n not in conditions]
            if missing:
                raise TypeError(f"missing condition(s) {missing}; this ROM takes {list(self.conditions)}")
            return [float(conditions[n]) for n in self.conditions]
        return _floats(conditions, "conditions")

    def _request(self, seq: int, t: float, q, conditions, named) -> bytes:
        return self._pack({"v": P.PROTOCOL_VERSION, "seq": seq, "t": float(t),
                           "conditions": self._conditions(conditions, named), "q": _floats(q, "q")})

    def _table(self, inputs) -> list[bytes]:
        """Encoded requests for ``run``: a mapping of columns or an iterable of per-step mappings."""
        seq0 = self.next_seq
        if isinstance(inputs, Mapping):
            q = np.asarray(inputs["q"], dtype=np.float64)
            if q.ndim == 1:
                q = q[:, None]
            N = q.shape[0]
            t = np.broadcast_to(np.asarray(inputs.get("t", (np.arange(N) + seq0 - 1) * self.dt), dtype=np.float64), (N,))
            if "conditions" in inputs:
                c = np.asarray(inputs["conditions"], dtype=np.float64).reshape(N, -1)
            else:
                missing = [n for n in self.conditions if n not in inputs]
                if missing:
                    raise TypeError(f"run inputs lack condition(s) {missing}")
                cols = [np.broadcast_to(np.asarray(inputs[n], dtype=np.float64), (N,)) for n in self.conditions]
                c = np.stack(cols, axis=1) if cols else np.zeros((N, 0))
            ql, cl, tl = q.tolist(), c.tolist(), t.tolist()
            enc, mk = P.encode, P.step_request
            return [enc(mk(seq0 + i, tl[i], cl[i], ql[i])) for i in range(N)]
        out = []
        for i, row in enumerate(inputs):
            row = dict(row)
            q = row.pop("q")
            t = row.pop("t", (seq0 + i - 1) * self.dt)
            conditions = row.pop("conditions", None)
            out.append(self._request(seq0 + i, t, q, conditions, row))
        return out

    def _lost(self, reason: str, message: str) -> SessionLost:
        self.closed = True
        return SessionLost(f"session {self.id} on instance {self.instance} is gone: {message}", reason=reason,
                           session=self.id)

    # -- what a reply must be to be taken -----------------------------------------
    @property
    def stats(self) -> dict[str, int]:
        """Messages dropped on this session's subscriber (never raised, never taken as an answer), by reason
        (``DROP_REASONS``: other keys, e.g. wildcard puts; undecodable payloads; other sessions' errors and
        events; malformed replies; seqs not waited for, retries' duplicates too; errors without seq the
        service did not confirm) and in all (``"dropped"``)."""
        counts = dict(self._dropped)
        return {"dropped": sum(counts.values()), **counts}

    def _drop(self, reason: str) -> None:
        self._dropped[reason] += 1
        return None

    def _accept(self, key: str, data: bytes, expect: str) -> dict | None:
        """The message ``data`` that came on ``key`` if it may be this session's (``expect``: its out or step
        key), else None (counted in ``stats``): exactly that key, one protocol map, an error or event naming this
        session, or a well-formed step reply. Whether its ``seq`` is awaited is the caller's to judge."""
        if key != expect:
            return self._drop("wrong_key")
        try:
            msg = P.decode(data, _MAX_REPLY_BYTES)
        except P.ProtocolError:
            return self._drop("undecodable")
        if "error" in msg or "event" in msg:
            if msg.get("session") != self.id:
                return self._drop("wrong_session")
            seq = msg.get("seq")
            if ("event" in msg and msg["event"] != "closed" or seq is not None and type(seq) is not int
                    or "code" in msg or not all(type(k) is str for k in msg)):  # (what error_from_reply takes)
                return self._drop("malformed")
            return msg
        if not (_REPLY_FIELDS <= msg.keys() <= _REPLY_ALLOWED):
            return self._drop("malformed")
        p = self._p
        if (type(msg["seq"]) is not int or type(msg["n"]) is not int or type(msg["out_of_box"]) is not int
                or type(msg["t"]) not in _NUM or type(msg["compute_us"]) not in _NUM
                or not (_numbers(msg["outputs"], p) and _numbers(msg["fc"], p) and _numbers(msg["y_conv"], p)
                        and _numbers(msg["weights"], -1))
                or "fc_variance" in msg and not _numbers(msg["fc_variance"], p)):
            return self._drop("malformed")
        return msg

    def _confirm(self, seq: int, payload: bytes, deadline: float) -> dict | None:
        """The service's own answer to step ``seq`` after an error without seq naming this session came on the
        subscriber: the same request bytes sent to the session's ``step`` queryable (a retry: applied at most
        once, a cached reply if it was). Returns that answer (a step reply for ``seq``, or an error of this
        session for ``seq`` or without seq), or None when the service does not give one in time."""
        wait = max(0.05, min(self.retry_interval, deadline - _mono()))
        try:
            replies = self.service.zenoh.get(self._step_key, payload=payload, encoding=_ENCODING, timeout=wait)
            for reply in replies:
                ok = reply.ok
                if ok is None:
                    continue
                msg = self._accept(str(ok.key_expr), ok.payload.to_bytes(), self._step_key)
                if msg is None or "event" in msg:
                    continue
                rseq = msg.get("seq")
                if rseq == seq or rseq is None and "error" in msg:
                    return msg
                self._drop("unexpected_seq")
        except zenoh.ZError:
            pass
        return None

    def _is_leftover(self, msg: dict) -> bool:
        """``msg`` is a refusal of copies of a step already refused (see ``_leftover``): counted and dropped."""
        lo = self._leftover
        if lo is not None and "error" in msg and msg.get("seq") == lo[0]:
            self._leftover = (lo[0], lo[1] - 1) if lo[1] > 1 else None
            self._drop("unexpected_seq")
            return True
        return False

    def _refused(self, seq: int, in_flight: int) -> None:
        """Step ``seq`` is raised as refused with ``in_flight`` copies' answers still to come on the subscriber."""
        self._leftover = (seq, in_flight) if in_flight > 0 else None

    def _settled(self, seq: int) -> None:
        """Step ``seq`` was applied: no refusal of it can come any more."""
        if self._leftover is not None and self._leftover[0] == seq:
            self._leftover = None

    def _release_local(self, wait: float = 1.0) -> None:
        """Undeclare this session's Zenoh entities (no message to the service); ``wait``: for a reader thread."""
        raise NotImplementedError

    def _interrupt(self) -> None:
        """Wake a thread blocked on this session's subscriber (it raises SessionLost, or an aio reader stops)."""
        box = getattr(self, "_box", None)
        if box is not None:
            try:
                self.service.zenoh.put(self._out_key, box.wake + b"X", allowed_destination=_LOCAL)
            except zenoh.ZError:
                pass


class Session(_SessionBase):
    """A session on one ROM: ``step`` (pub/sub or, with ``rpc=True``, query/reply), ``run``, ``reset``, ``close``."""

    def __init__(self, service: "Service", reply: dict, options: dict, timeout: float, retry_interval: float,
                 rpc: bool = False, window: int = 32):
        super().__init__(service, reply, options, timeout, retry_interval)
        z = service.zenoh
        self.rpc = rpc
        self.window = window
        # a ring (oldest dropped when full), never a FIFO: a flood of foreign messages on the out key while the
        # session is not reading (between steps, or rpc=True) must not back-pressure this client's Zenoh link;
        # its own replies (at most `window` in flight) never fill it
        self._sub = z.declare_subscriber(self._out_key, zenoh.handlers.RingChannel(max(1024, 4 * window)))
        self._pub = z.declare_publisher(self.keys["in"], encoding=_ENCODING, congestion_control=_BLOCK, express=False)
        self._querier = z.declare_querier(self._step_key, timeout=retry_interval,
                                          congestion_control=_BLOCK) if rpc else None
        # a ring channel, read by the watchdog: no Zenoh callback thread (one would keep the process alive)
        self._alive = z.liveliness().declare_subscriber(self.keys["alive"], zenoh.handlers.RingChannel(8))
        self._box = _Inbox(self._out_key, service._wake, self._alive)
        service._watchdog.add(self._box)

    # -- steps ----------------------------------------------------------------
    def step(self, t: float = 0.0, q=None, conditions=None, *, timeout: float | None = None, **named) -> StepReply:
        """Apply the next step: modal inputs ``q`` and conditions (``mach=8.0`` or ``conditions=...``) at ``t``.

        Retries the same ``seq`` every ``retry_interval`` until ``timeout``;
        raises :class:`~aerorom_client.errors.StepTimeout` then, or the typed
        error of the service's reply. The session advances only on success.
        """
        if q is None:
            raise TypeError("step() needs q, the modal inputs")
        seq = self.next_seq
        payload = self._request(seq, t, q, conditions, named)
        msg = self._exchange_rpc(seq, payload, timeout) if self.rpc else self._exchange(seq, payload, timeout)
        self.next_seq = seq + 1
        return StepReply(msg, self.outputs, self.inputs)

    def _check_open(self) -> None:
        if self.closed:
            raise SessionLost(f"session {self.id} is closed", reason="closed", session=self.id)

    def _recv(self, resend, deadline: float) -> dict:
        """The next message for this session on the out key (see :meth:`_accept`; an event raises SessionLost);
        ``resend()`` at ``self._retry_at`` and every retry interval after it; StepTimeout at ``deadline``."""
        box, recv, key, accept = self._box, self._sub.recv, self._out_key, self._accept
        wake = box.wake
        while True:
            arm = box.arm(min(deadline, self._retry_at))
            sample = recv()
            data = sample.payload.to_bytes()
            if data[:_WAKE_LEN] == wake:
                tail = data[_WAKE_LEN:]
                if tail == b"L":
                    box.alarm = None
                    raise self._lost("gone", box.lost or "lost")
                if tail == b"X":
                    box.alarm = None
                    raise self._lost("closed", "the client is closing (interpreter exit)")
                if int.from_bytes(tail, "little") != arm:
                    continue  # a stale alarm
                now = _mono()
                if now >= deadline:
                    box.alarm = None
                    raise StepTimeout(f"session {self.id}: no reply within the timeout (seq {self.next_seq})",
                                      session=self.id, seq=self.next_seq)
                resend()
                self._retry_at = now + self.retry_interval
                continue
            msg = accept(str(sample.key_expr), data, key)
            if msg is None:
                continue
            box.alarm = None
            if "event" in msg:
                raise self._lost(msg.get("reason", "closed"), msg.get("message", "closed by the service"))
            return msg

    def _exchange(self, seq: int, payload: bytes, timeout: float | None) -> dict:
        self._check_open()
        put = self._pub.put
        put(payload)
        now = _mono()
        deadline = now + (self.timeout if timeout is None else timeout)
        self._retry_at = now + self.retry_interval
        copies = [1]

        def resend() -> None:
            put(payload)
            copies[0] += 1

        while True:
            msg = self._recv(resend, deadline)
            if self._leftover is not None and self._is_leftover(msg):
                continue
            rseq = msg.get("seq")
            if "error" in msg:
                if rseq == seq:
                    self._refused(seq, copies[0] - 1)
                    raise error_from_reply(msg)
                if rseq is None:  # for this session but for no step: the service's word on this very step decides
                    answer = self._confirm(seq, payload, deadline)
                    if answer is not None and "error" in answer:
                        self._refused(seq, copies[0])
                        raise error_from_reply(answer)
                    self._drop("no_seq_error")
                    if answer is None:
                        continue
                    self._settled(seq)
                    return answer
                self._drop("unexpected_seq")
                continue
            if rseq == seq:
                self._settled(seq)
                return msg
            self._drop("unexpected_seq")  # a duplicate reply to an earlier retry, or not ours

    def _exchange_rpc(self, seq: int, payload: bytes, timeout: float | None) -> dict:
        self._check_open()
        deadline = _mono() + (self.timeout if timeout is None else timeout)
        key = self._step_key
        while True:
            for reply in self._querier.get(payload=payload, encoding=_ENCODING):
                ok = reply.ok
                if ok is None:
                    continue  # Zenoh's timeout error reply: retry below
                msg = self._accept(str(ok.key_expr), ok.payload.to_bytes(), key)
                if msg is None or "event" in msg:
                    continue
                rseq = msg.get("seq")
                if "error" in msg:
                    if rseq is None or rseq == seq:  # a query's reply is the service's answer to it
                        raise error_from_reply(msg)
                elif rseq == seq:
                    return msg
                self._drop("unexpected_seq")
            if self._box.lost is not None:
                raise self._lost("gone", self._box.lost)
            if _mono() >= deadline:
                raise StepTimeout(f"session {self.id}: no reply within the timeout (seq {seq})", session=self.id, seq=seq)

    def run(self, inputs, *, window: int | None = None, timeout: float | None = None) -> RunReply:
        """Apply many steps, pipelined: up to ``window`` requests in flight (<= the service's reply cache).

        ``inputs``: a mapping of columns (``q`` (N, m), ``t`` (N,), each condition
        by name (N,) or scalar, or ``conditions`` (N, nc)), or an iterable of
        per-step mappings like ``step``'s keywords. Results are the same bits
        as ``step`` would give one at a time. On an error reply the run stops
        at that step (``details["completed"]`` steps applied) and raises it.
        """
        self._check_open()
        payloads = self._table(inputs)
        N = len(payloads)
        if N == 0:
            return RunReply([], self.outputs)
        W = max(1, window or self.window)
        per_step = self.timeout if timeout is None else timeout
        base, put = self.next_seq, self._pub.put
        results: list[dict | None] = [None] * N
        sent = done = 0
        first_error: dict | None = None
        deadline = _mono() + per_step
        self._retry_at = _mono() + self.retry_interval
        rounds = [0]  # resend rounds so far; sent_in[i]: the round request i was first sent in
        sent_in = [0] * N
        answered = 0  # answers of the first refused request's copies taken off the subscriber (see _leftover)

        def resend() -> None:
            rounds[0] += 1
            for i in range(done, sent):
                if results[i] is None:
                    put(payloads[i])

        while done < N:
            if first_error is None:
                while sent < N and sent - done < W:
                    put(payloads[sent])
                    sent_in[sent] = rounds[0]
                    sent += 1
            try:
                msg = self._recv(resend, deadline)
            except StepTimeout:
                if first_error is not None:
                    break
                self.next_seq = base + done
                raise StepTimeout(f"session {self.id}: no reply for seq {base + done} within the timeout",
                                  session=self.id, seq=base + done, completed=done) from None
            if self._leftover is not None and self._is_leftover(msg):
                continue
            rseq = msg.get("seq")
            if rseq is None and "error" in msg:  # for this session but for no step: ask about the first one pending
                answer = None if first_error is not None else self._confirm(base + done, payloads[done], deadline)
                if answer is None or "error" not in answer:
                    self._drop("no_seq_error")
                if answer is None:
                    continue
                msg, rseq = answer, answer.get("seq")
                if "error" in msg:
                    answered -= 1  # the confirmation's refusal came by query: no copy's answer used up
            i = -1 if rseq is None else rseq - base
            if "error" in msg:
                if first_error is None and (rseq is None or i == done):
                    first_error = msg
                    answered += 1
                    deadline = _mono() + min(per_step, 1.0)  # drain the replies still in flight
                elif first_error is not None and done < i < sent and results[i] is None:
                    results[i] = msg  # a follow-on seq_gap: counted, then dropped below
                else:
                    if first_error is not None and i == done:
                        answered += 1  # a retry's refusal: one less to come
                    self._drop("unexpected_seq")
                if first_error is not None and all(r is not None for r in results[done + 1:sent]):
                    break
                continue
            if 0 <= i < sent and results[i] is None:
                results[i] = msg
                while done < N and results[done] is not None and "error" not in results[done]:
                    done += 1
                now = _mono()
                deadline = now + per_step
                self._retry_at = now + self.retry_interval
            else:
                self._drop("unexpected_seq")  # a retry's duplicate, or not a seq in flight
            if first_error is not None and all(r is not None for r in results[done + 1:sent]):
                break
        self.next_seq = base + done
        if done:
            self._settled(base + done - 1)
        if first_error is not None:
            self._refused(base + done, 1 + rounds[0] - sent_in[done] - answered)
            err = error_from_reply(first_error)
            err.details["completed"] = done
            raise err
        return RunReply(results, self.outputs)  # type: ignore[arg-type]

    # -- control --------------------------------------------------------------
    def reset(self) -> None:
        """Back to rest (no history); the next seq is 1 again."""
        self._check_open()
        self.service._ctl(self.instance, "reset", P.session_request(self.id))
        self.next_seq = 1

    def reopen(self) -> "Session":
        """A new session on the same ROM and options (any instance), from rest; this one is left closed."""
        self.close()
        return self.service.open(self.rom_id, timeout=self.timeout, retry_interval=self.retry_interval,
                                 rpc=self.rpc, window=self.window, **self._open_options)

    def resume(self) -> "Session":
        """This session back from the snapshot of a restarted instance (``--snapshot-dir``); this object is left closed.

        The new session's ``next_seq`` is the first step the snapshot has not
        applied. With ``--snapshot-every 1`` (the default) it is one past the
        last reply the service published, or further if the service died after
        writing a snapshot but before publishing its reply: retry that step
        (same inputs) and the restored reply cache answers it bit for bit.
        With a larger ``--snapshot-every``, resend the steps from ``next_seq``
        on with the same inputs: they give the same bits again. Raises
        :class:`~aerorom_client.errors.UnknownSessionError` if no instance has
        its snapshot (then ``reopen`` from rest).
        """
        self.closed = True  # never ask the new instance to close the session we want back
        self.close()
        return self.service.open(self.rom_id, timeout=self.timeout, retry_interval=self.retry_interval,
                                 rpc=self.rpc, window=self.window, resume=self.id, **self._open_options)

    def close(self) -> None:
        """Close the session on the service (if it is still there) and free the local declarations."""
        if getattr(self, "_released", False):
            return
        self._released = True
        was_closed, self.closed = self.closed, True
        self.service._watchdog.discard(self._box)
        if not was_closed:
            try:
                self.service._ctl(self.instance, "close", P.session_request(self.id), timeout=min(self.timeout, 5.0))
            except AeroromError:
                pass  # already gone on the service side
        self._release_local()

    _close_blocking = close

    def _release_local(self, wait: float = 1.0) -> None:
        self._released = True
        self.service._watchdog.discard(self._box)
        for h in (self._alive, self._querier, self._pub, self._sub):
            if h is not None:
                try:
                    h.undeclare()
                except Exception:  # noqa: BLE001 - ZError; RuntimeError if another thread is in recv()
                    pass
        self.service._sessions.discard(self)

    def __enter__(self) -> "Session":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Session({self.id!r} on {self.rom_id!r} at instance {self.instance!r}, next seq {self.next_seq})"


class Service:
    """A connection to the aerorom service instances under one key prefix."""

    def __init__(self, z: zenoh.Session, prefix: str = P.DEFAULT_PREFIX, timeout: float = 10.0,
                 owns_session: bool = True, identity: str | None = None):
        self.zenoh = z
        self.prefix = prefix
        self.keys = P.Keys(prefix)
        self.timeout = timeout
        # with an identity (its certificate's common name), "IDENTITY-<hex>": docs/deployment.md, ACL
        self.client_id = uuid.uuid4().hex[:16] if identity is None else f"{P.check_identity(identity)}-{uuid.uuid4().hex[:16]}"
        self._owns = owns_session
        self._token = z.liveliness().declare_token(self.keys.alive_client(self.client_id))
        self._wake = _WAKE + secrets.token_bytes(_WAKE_LEN - 1)  # the watchdog's markers: unguessable elsewhere
        self._watchdog = _Watchdog(z)
        self._sessions: set = set()  # every session not closed, sync and asyncio ones alike
        self._instances: dict[str, dict] = {}
        self.closed = False
        _live_services.add(self)

    # -- discovery ------------------------------------------------------------
    def instances(self, timeout: float | None = None) -> dict[str, dict]:
        """Every instance that answers the catalog query: id -> its catalog reply."""
        t = self.timeout if timeout is None else timeout
        found: dict[str, dict] = {}
        replies = self.zenoh.get(self.keys.catalog_all(), payload=P.encode(P.catalog_request()), encoding=_ENCODING,
                                 target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE,
                                 timeout=t)
        for reply in replies:
            ok = reply.ok
            if ok is None:
                continue
            try:
                msg = P.decode(ok.payload.to_bytes(), _MAX_REPLY_BYTES)
            except P.ProtocolError:
                continue
            if "instance" in msg and "roms" in msg:
                found[msg["instance"]] = msg
        self._instances = found
        return found

    def wait(self, timeout: float | None = None) -> dict[str, dict]:
        """Wait until at least one instance is up (its liveliness token seen); :class:`NoServiceError` otherwise."""
        t = self.timeout if timeout is None else timeout
        deadline = _mono() + t
        while True:
            for reply in self.zenoh.liveliness().get(self.keys.alive_instances(), timeout=min(1.0, t)):
                if reply.ok is not None:
                    found = self.instances(timeout=max(0.5, min(t, deadline - _mono())))
                    if found:
                        return found
            if _mono() >= deadline:
                raise NoServiceError(f"no aerorom service instance under prefix {self.prefix!r} answered within {t:g} s")
            time.sleep(0.05)

    def catalog(self, timeout: float | None = None) -> list[dict]:
        """The ROMs served, merged over instances: catalog entries with an ``instances`` list."""
        found = self.instances(timeout)
        if not found:
            raise NoServiceError(f"no aerorom service instance under prefix {self.prefix!r} answered")
        merged: dict[tuple[str, str], dict] = {}
        for iid in sorted(found):
            for entry in found[iid]["roms"]:
                key = (entry["id"], entry["content_hash"])
                if key not in merged:
                    merged[key] = {**entry, "instances": []}
                merged[key]["instances"].append(iid)
        return list(merged.values())

    # -- sessions -------------------------------------------------------------
    def open(self, rom: str, *, instance: str | None = None, timeout: float | None = None, retry_interval: float = 1.0,
             rpc: bool = False, window: int = 32, resume: str | None = None, **options) -> Session:
        """Open a session on ROM ``rom`` (id, name or content hash) on the least-loaded instance serving it.

        ``options``: the session options, by name (:data:`aerorom_client.options.SESSION_OPTIONS`
        declares each: ``variant``, ``blend``, ``out_of_box``, ``fc_variance``, ``convolution``,
        ``realization_tol``, ``realization_max_order``, ``fc_scheme``); one not given, or given as
        ``None``, is the service's default (``protocol.OPEN_OPTIONS``). An unknown name is a
        :class:`TypeError`; a bad value is refused by the service (``OptionRejected``).
        ``convolution="state-space"`` evaluates the convolution by an ERA
        realization of the step responses within ``realization_tol`` relative
        step-response error, at most ``realization_max_order`` states per mode and
        sign (None: the service's defaults, ``protocol.OPEN_OPTIONS``); one it cannot
        realize is refused (``OptionRejected``, code ``bad_option``).
        ``fc_scheme``: the correction-factor scheme, one of ``protocol.FC_SCHEMES``
        (``"steady"`` is the seed's form); ``None`` runs the ROM's own (the catalog's
        ``fc_scheme``; its ``fc_schemes`` lists what the ROM can run).
        ``resume``: the id of a session lost with a restarted instance that keeps
        snapshots (``--snapshot-dir``); it comes back with its state and its
        ``next_seq`` (see :meth:`Session.resume`). The options are then the snapshot's.
        """
        options = _open_options(**options)
        t = self.timeout if timeout is None else timeout
        reply = self._open(rom, options, instance, t, resume)
        s = Session(self, reply, options, t, retry_interval, rpc=rpc, window=window)
        self._sessions.add(s)
        return s

    def step_many(self, sessions: Sequence["Session"], steps: Sequence[Mapping[str, Any]], *,
                  timeout: float | None = None, retry_interval: float = 1.0) -> list[StepReply]:
        """One step of each of ``sessions``, in one message per instance (the service batches them).

        ``steps[k]`` holds session ``k``'s step as ``step()``'s keywords
        (``q``, ``t``, conditions by name or ``conditions``). Each entry is the
        very request ``step()`` would send (same seq semantics, cached replies
        on a retry). Every session advances on its own success; if any entry
        was refused, the first error is raised after the others were applied,
        with ``details["results"]`` holding a StepReply or an exception per entry.
        """
        if len(sessions) != len(steps):
            raise ValueError(f"{len(sessions)} sessions but {len(steps)} steps")
        if len({id(x) for x in sessions}) != len(sessions):
            raise ValueError("step_many takes each session at most once")
        groups: dict[str, list[int]] = {}
        requests: list[bytes] = []
        for k, (sess, st) in enumerate(zip(sessions, steps)):
            sess._check_open()
            st = dict(st)
            q = st.pop("q")
            t = st.pop("t", 0.0)
            requests.append(sess._request(sess.next_seq, t, q, st.pop("conditions", None), st))
            groups.setdefault(sess.instance, []).append(k)
        pending = {iid: P.encode(P.batch_request([(sessions[k].id, requests[k]) for k in ks]))
                   for iid, ks in groups.items()}
        deadline = _mono() + (self.timeout if timeout is None else timeout)
        answers: list[dict | None] = [None] * len(sessions)
        while pending:
            wait = max(0.05, min(retry_interval, deadline - _mono()))
            handlers = {iid: self.zenoh.get(self.keys.batch(iid), payload=m, encoding=_ENCODING, timeout=wait)
                        for iid, m in pending.items()}  # all instances at once
            for iid, handler in handlers.items():
                for reply in handler:
                    ok = reply.ok
                    if ok is None or iid not in pending or str(ok.key_expr) != self.keys.batch(iid):
                        continue
                    try:
                        msg = P.decode(ok.payload.to_bytes(), _MAX_REPLY_BYTES)
                    except P.ProtocolError:
                        continue  # not the instance's answer
                    if "error" in msg:
                        raise error_from_reply(msg)
                    for k, data in zip(groups[iid], msg["replies"]):
                        answers[k] = P.decode(data, _MAX_REPLY_BYTES)
                    del pending[iid]
            if pending and _mono() >= deadline:
                raise StepTimeout(f"no batch reply from instance(s) {sorted(pending)} within the timeout")
        results: list = []
        first: AeroromError | None = None
        for sess, msg in zip(sessions, answers):
            if "error" in msg:
                err = error_from_reply(msg)
                results.append(err)
                first = first or err
            else:
                sess.next_seq = msg["seq"] + 1
                results.append(StepReply(msg, sess.outputs, sess.inputs))
        if first is not None:
            first.details["results"] = results
            raise first
        return results

    def _candidates(self, rom: str, instance: str | None, t: float) -> list[str]:
        found = self.instances(t) if instance is None or instance not in self._instances else self._instances
        if not found:
            raise NoServiceError(f"no aerorom service instance under prefix {self.prefix!r} answered")
        if instance is not None:
            return [instance]

        def serves(cat: dict) -> bool:
            return any(rom in (e["id"], e["name"], e["content_hash"], e["content_hash"].split(":")[-1])
                       for e in cat["roms"])

        ids = [iid for iid, cat in found.items() if serves(cat)] or list(found)
        random.shuffle(ids)  # ties go anywhere, so simultaneous opens spread
        return sorted(ids, key=lambda iid: found[iid]["sessions"] / max(1, found[iid]["max_sessions"]))

    def _open(self, rom: str, options: dict, instance: str | None, t: float, resume: str | None = None) -> dict:
        last: AeroromError | None = None
        retry = ("too_many_sessions", "shutting_down", "not_recording", "no_service") + (("unknown_session",) if resume else ())
        for iid in self._candidates(rom, instance, t):
            try:
                return self._ctl(iid, "open", P.open_request(rom, self.client_id, options, resume=resume), timeout=t)
            except AeroromError as e:
                if e.code not in retry:
                    raise
                last = e
        assert last is not None
        raise last

    def _ctl(self, iid: str, op: str, msg: dict, timeout: float | None = None) -> dict:
        t = self.timeout if timeout is None else timeout
        replies = self.zenoh.get(self.keys.ctl(iid, op), payload=P.encode(msg), encoding=_ENCODING, timeout=t)
        for reply in replies:
            ok = reply.ok
            if ok is None:
                continue
            answer = P.decode(ok.payload.to_bytes(), _MAX_REPLY_BYTES)
            if "error" in answer:
                raise error_from_reply(answer)
            return answer
        raise NoServiceError(f"instance {iid} did not answer '{op}' within {t:g} s", instance=iid)

    # -- lifecycle ------------------------------------------------------------
    def close(self) -> None:
        """Close every open session, undeclare the client token, close Zenoh (if this object opened it)."""
        if self.closed:
            return
        self.closed = True
        _live_services.discard(self)
        for s in list(self._sessions):
            s._close_blocking()
        self._watchdog.stop()
        try:
            self._token.undeclare()
        except zenoh.ZError:
            pass
        if self._owns:
            self.zenoh.close()

    def _close_at_exit(self) -> None:
        """``close()`` at interpreter exit, bounded: every open session's close request sent at once and waited
        for ``_EXIT_TIMEOUT`` at most in all (none to an instance already gone); Zenoh closed if this object
        opened it. A session the service does not hear about is freed by it anyway, when this client's
        liveliness token goes (``--client-grace``)."""
        if self.closed:
            return
        self.closed = True
        _live_services.discard(self)
        sessions = list(self._sessions)
        for s in sessions:
            s._interrupt()  # a thread still waiting on a session returns (an aio reader stops)
        pending = []
        for s in sessions:
            box = getattr(s, "_box", None)
            if not s.closed and (box is None or box.lost is None):
                try:
                    pending.append(self.zenoh.get(self.keys.ctl(s.instance, "close"), payload=P.encode(P.session_request(s.id)),
                                                  encoding=_ENCODING, timeout=_EXIT_TIMEOUT))
                except Exception:  # noqa: BLE001
                    pass
            s.closed = True
        for replies in pending:  # sent in parallel: together within _EXIT_TIMEOUT
            try:
                for _ in replies:
                    pass
            except Exception:  # noqa: BLE001
                pass
        self._watchdog.stop(timeout=0.2)
        for s in sessions:
            try:
                s._release_local(wait=0.1)
            except Exception:  # noqa: BLE001
                pass
        try:
            self._token.undeclare()
        except Exception:  # noqa: BLE001
            pass
        if self._owns:
            try:
                self.zenoh.close()  # also wakes, with a ZError, any thread still blocked on one of its channels
            except Exception:  # noqa: BLE001
                pass

    def __enter__(self) -> "Service":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


_open_signature(Service.open)


def connect(endpoint: str | Iterable[str] | None = P.DEFAULT_ENDPOINT, *, prefix: str = P.DEFAULT_PREFIX,
            mode: str = "client", config: zenoh.Config | str | None = None, timeout: float = 10.0,
            wait: bool = True, tls: dict | None = None, identity: str | None = None) -> Service:
    """Connect to the aerorom service reachable at ``endpoint`` (a Zenoh endpoint or several).

    ``mode`` is the Zenoh mode of this client (``client``: connect only;
    ``peer``: also listen on an ephemeral loopback port). ``config``: a
    ``zenoh.Config`` used as is, or a JSON5 file path for other Zenoh
    settings. With ``wait``, keeps trying to reach the endpoint and returns
    once an instance answers (or raises
    :class:`~aerorom_client.errors.NoServiceError` after ``timeout`` seconds).
    Zenoh reconnects the link by itself when the service's side comes back.
    ``tls``: ``{"root_ca", "certificate", "private_key"}`` PEM files for
    ``tls/`` endpoints (mTLS with a certificate). ``identity``: this client's
    name in its client id and, on an instance with ``--session-ids owner``,
    in its session ids; the common name of its certificate under a router
    ACL (docs/deployment.md).
    """
    if identity is not None:
        P.check_identity(identity)
    if isinstance(config, zenoh.Config):
        if tls:
            raise ValueError("tls= applies to a config built here, not to a zenoh.Config given as is")
        conf = config
    else:
        conf = zenoh_config(endpoint, mode=mode, file=config, tls=tls)
    deadline = _mono() + timeout
    while True:
        try:
            z = zenoh.open(conf)  # in client mode this fails at once when no endpoint answers
            break
        except zenoh.ZError as e:
            if not wait or _mono() >= deadline:
                raise NoServiceError(f"cannot reach {endpoint}: {e}", endpoint=str(endpoint)) from None
            time.sleep(0.1)
    service = Service(z, prefix=prefix, timeout=timeout, identity=identity)
    if wait:
        try:
            service.wait(timeout)
        except BaseException:
            service.close()
            raise
    return service
