"""Replay an aerorom MCAP log: verify it offline, export CSV, show it in Rerun, re-drive a service over Zenoh.

* :func:`verify`: re-run every session's recorded inputs through the ROM
  embedded in the log (``Simulation`` with the recorded options, resets
  where the log has them) and compare every recorded number bit for bit:
  the reply's ``outputs``, ``fc``, ``y_conv``, ``weights``, ``out_of_box``,
  ``n`` (and ``fc_variance``), the corrections' ``y_lin``, ``y_corr``,
  ``q0``. A request the service refused for its inputs (``bad_input``,
  ``out_of_box``) must be refused offline too; refusals of the protocol
  (``seq_gap``, ...) changed nothing and are skipped.
* :func:`write_csv`: one CSV per session in the column layout of
  ``aerorom simulate`` (``t``, outputs, ``fc_*``, ``yconv_*``, ``out_of_box``).
* :func:`replay_rerun`: the log through :class:`~.rerun_stream.RerunStreamer`
  as if live, at the recorded pace, scaled (``speed``) or as fast as
  possible (``speed=None``), never skipping.
* :func:`replay_zenoh`: the recorded inputs re-published against a running
  service with the client library (``aerorom_client``), session by session
  as recorded (opens by content hash, so the same numbers), comparing every
  reply with the recorded one.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from .reader import Exchange, Log, LogError, LoggedSession, read_log

__all__ = ["verify", "VerifyReport", "SessionReport", "Mismatch", "write_csv", "replay_rerun", "replay_zenoh",
           "REPLY_FIELDS", "CORRECTION_FIELDS"]

log = logging.getLogger("aerorom.telemetry")

#: compared with the recorded step reply (wire)
REPLY_FIELDS = ("outputs", "fc", "y_conv", "weights", "out_of_box", "n", "fc_variance")
#: compared with the recorded corrections record
CORRECTION_FIELDS = ("y_lin", "y_corr", "q0")
_INPUT_REFUSALS = ("bad_input", "out_of_box")
_KEEP = 20  # mismatches kept per session (all are counted)


@dataclass
class Mismatch:
    seq: int
    field: str
    index: int | None  # output index (None: the whole field, e.g. a refusal)
    recorded: Any
    replayed: Any

    def __str__(self) -> str:
        where = f"{self.field}[{self.index}]" if self.index is not None else self.field
        return f"seq {self.seq}: {where}: recorded {self.recorded!r}, replayed {self.replayed!r}"


@dataclass
class SessionReport:
    sid: str
    rom_id: str = ""
    steps: int = 0  # applied steps compared
    identical: int = 0  # of which every field had the same bits
    refused: int = 0  # refusals reproduced offline
    skipped: int = 0  # protocol refusals (nothing applied) and cache re-sends
    mismatches: list[Mismatch] = field(default_factory=list)
    n_mismatches: int = 0
    problem: str = ""  # why the session could not be (fully) verified

    @property
    def ok(self) -> bool:
        return not self.problem and self.n_mismatches == 0 and self.identical == self.steps

    def add(self, m: Mismatch) -> None:
        self.n_mismatches += 1
        if len(self.mismatches) < _KEEP:
            self.mismatches.append(m)


@dataclass
class VerifyReport:
    sessions: list[SessionReport]
    truncated: str = ""

    @property
    def ok(self) -> bool:
        return bool(self.sessions) and all(s.ok for s in self.sessions)

    @property
    def steps(self) -> int:
        return sum(s.steps for s in self.sessions)

    def summary(self) -> str:
        lines = []
        for s in self.sessions:
            state = "bit-identical" if s.ok else ("NOT VERIFIED" if s.problem else "DIFFERS")
            line = f"session {s.sid} ({s.rom_id}): {s.identical}/{s.steps} step(s) bit-identical"
            if s.refused:
                line += f", {s.refused} refusal(s) reproduced"
            if s.skipped:
                line += f", {s.skipped} protocol refusal(s) skipped"
            lines.append(f"{line}: {state}")
            if s.problem:
                lines.append(f"  {s.problem}")
            for m in s.mismatches:
                lines.append(f"  {m}")
            if s.n_mismatches > len(s.mismatches):
                lines.append(f"  ... {s.n_mismatches - len(s.mismatches)} more difference(s)")
        if self.truncated:
            lines.append(f"note: the log is truncated ({self.truncated}); verified what it holds")
        if not self.sessions:
            lines.append("no sessions in the log")
        lines.append(f"{'OK' if self.ok else 'FAILED'}: {sum(s.identical for s in self.sessions)}/{self.steps} "
                     f"step(s) in {len(self.sessions)} session(s) bit-identical")
        return "\n".join(lines)


def _as_log(log_or_paths) -> Log:
    return log_or_paths if isinstance(log_or_paths, Log) else read_log(log_or_paths)


def _bits_equal(recorded, replayed) -> tuple[bool, int | None]:
    """Same float64 bits? (and the first differing index)."""
    a = np.asarray(recorded, dtype=np.float64).reshape(-1)
    b = np.asarray(replayed, dtype=np.float64).reshape(-1)
    if a.shape != b.shape:
        return False, None
    diff = a.view(np.uint64) != b.view(np.uint64)
    if not diff.any():
        return True, None
    return False, int(np.flatnonzero(diff)[0])


def _simulation(log: Log, s: LoggedSession, roms: dict):
    from ..online.evaluator import Simulation, SimulationOptions

    h = s.info.get("content_hash")
    if not h:
        raise LogError("the log has no 'open' event for this session (its ROM and options are unknown)")
    if h not in roms:
        roms[h] = log.rom(h)
    o = s.info.get("options", {})
    opts = SimulationOptions(variant=o.get("variant", "corrected"), blend=str(o.get("blend", "1")),
                             out_of_box=o.get("out_of_box", "clamp"), fc_variance=bool(o.get("fc_variance", False)),
                             convolution=o.get("convolution", "exact"), realization_tol=o.get("realization_tol", 1e-6),
                             realization_max_order=o.get("realization_max_order", 64))
    return Simulation(roms[h], opts)


def _compare(rep: SessionReport, x: Exchange, r) -> None:
    same = True
    recorded = x.reply
    for f in REPLY_FIELDS:
        mine = getattr(r, f)
        theirs = recorded.get(f)
        if f == "fc_variance" and mine is None and theirs is None:
            continue
        if f in ("out_of_box", "n"):
            if int(mine) != theirs:
                rep.add(Mismatch(x.seq, f, None, theirs, int(mine)))
                same = False
            continue
        if theirs is None or mine is None:
            rep.add(Mismatch(x.seq, f, None, theirs, None if mine is None else mine.tolist()))
            same = False
            continue
        eq, i = _bits_equal(theirs, mine)
        if not eq:
            a = np.asarray(theirs, dtype=np.float64).reshape(-1)
            rep.add(Mismatch(x.seq, f, i, None if i is None else float(a[i]),
                             None if i is None else float(np.asarray(mine).reshape(-1)[i])))
            same = False
    c = x.corrections
    if c is None:
        rep.add(Mismatch(x.seq, "corrections", None, None, "(not recorded)"))
        same = False
    else:
        for f in CORRECTION_FIELDS:
            eq, i = _bits_equal(c.get(f, []), getattr(r, f))
            if not eq:
                rep.add(Mismatch(x.seq, f, i, None if i is None else float(np.asarray(c[f])[i]),
                                 None if i is None else float(getattr(r, f)[i])))
                same = False
    rep.steps += 1
    rep.identical += same


def verify(log_or_paths) -> VerifyReport:
    """Re-run every session of the log offline and compare (see the module docstring)."""
    from ..online.evaluator import InputError, OutOfBoxError

    lg = _as_log(log_or_paths)
    roms: dict = {}
    reports = []
    for sid, s in lg.sessions.items():
        rep = SessionReport(sid, rom_id=str(s.info.get("rom_id", "")))
        reports.append(rep)
        if s.continued:
            rep.problem = ("the log begins in the middle of this session (a rotated log?): "
                           "give its earlier file(s) too, in order")
            continue
        try:
            sim = _simulation(lg, s, roms)
        except (LogError, ValueError) as e:
            rep.problem = f"cannot re-run: {e}"
            continue
        for kind, x in s.records:
            if kind == "event":
                if x.get("kind") == "reset":
                    sim.reset()
                continue
            if x.applied:
                if x.seq != sim.n + 1:  # the service applies seq n+1 only; the recorder logs each application once
                    rep.steps += 1
                    rep.add(Mismatch(x.seq, "seq", None, x.seq, f"the run is at step {sim.n}, so seq {sim.n + 1}"))
                    continue
                try:
                    r = sim.step(x.conditions, x.q)
                except InputError as e:
                    rep.steps += 1
                    rep.add(Mismatch(x.seq, "refusal", None, "applied", f"refused offline: {e}"))
                    continue
                _compare(rep, x, r)
            elif x.error is not None:
                code = x.error.get("error")
                if code not in _INPUT_REFUSALS:
                    rep.skipped += 1
                    continue
                try:
                    sim.step(x.conditions, x.q)
                except OutOfBoxError:
                    ok = code == "out_of_box"
                except InputError:
                    ok = code == "bad_input"
                else:
                    ok = False
                if ok:
                    rep.refused += 1
                else:
                    rep.add(Mismatch(x.seq, "refusal", None, code, "not refused the same way offline"))
    return VerifyReport(reports, truncated=lg.truncation if lg.truncated else "")


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def write_csv(log_or_paths, directory: str | Path) -> list[Path]:
    """One CSV per session, ``{sid}.csv``, from the recorded replies (the ``aerorom simulate`` layout)."""
    from ..timeseries import write_outputs

    lg = _as_log(log_or_paths)
    out_dir = Path(directory)
    written = []
    for sid, s in lg.sessions.items():
        steps = s.steps
        outputs = s.outputs or [f"out{j}" for j in range(len(steps[0].reply["outputs"]) if steps else 0)]
        p = len(outputs)
        t = np.array([x.t for x in steps], dtype=np.float64)
        Q = np.array([x.reply["outputs"] for x in steps], dtype=np.float64).reshape(len(steps), p)
        fc = np.array([x.reply["fc"] for x in steps], dtype=np.float64).reshape(len(steps), p)
        yc = np.array([x.reply["y_conv"] for x in steps], dtype=np.float64).reshape(len(steps), p)
        oob = np.array([x.reply["out_of_box"] for x in steps], dtype=np.int64)
        path = out_dir / f"{_safe(sid)}.csv"
        write_outputs(path, t, outputs, Q, {"fc": fc, "yconv": yc, "out_of_box": oob})
        written.append(path)
    return written


class _Pacer:
    """Sleeps so that recorded times ``log_time`` (ns) are replayed ``speed`` times as fast (None: no waiting)."""

    def __init__(self, speed: float | None, sleep: Callable[[float], None] = time.sleep,
                 clock: Callable[[], float] = time.monotonic):
        if speed is not None and not speed > 0:
            raise ValueError(f"speed must be > 0 (or max), got {speed}")
        self.speed = speed
        self._sleep = sleep
        self._clock = clock
        self._t0_log: int | None = None
        self._t0 = 0.0

    def wait(self, log_time: int | None) -> None:
        if self.speed is None or log_time is None:
            return
        if self._t0_log is None:
            self._t0_log, self._t0 = log_time, self._clock()
            return
        due = self._t0 + (log_time - self._t0_log) / 1e9 / self.speed
        left = due - self._clock()
        if left > 0:
            self._sleep(left)


def _time_of(kind: str, payload) -> int | None:
    if kind == "exchange":
        return payload.log_time
    if kind == "event" and isinstance(payload.get("wall_time"), (int, float)):
        return int(payload["wall_time"] * 1e9)
    return None


def replay_rerun(log_or_paths, targets: str | Sequence[str], *, speed: float | None = 1.0,
                 recording_id: str | None = None, streamer=None) -> dict[str, Any]:
    """Show the log in Rerun as if live (``speed`` x recorded pace; None: as fast as possible). Returns stats."""
    from .rerun_stream import RerunStreamer

    lg = _as_log(log_or_paths)
    rs = streamer or RerunStreamer(targets, policy="block", recording_id=recording_id)
    pacer = _Pacer(speed)
    roms: dict = {}
    try:
        for kind, sid, payload in lg.timeline:
            pacer.wait(_time_of(kind, payload))
            if kind == "open":
                info = dict(payload)
                h = info.get("content_hash")
                if h and h in lg.roms:
                    if h not in roms:
                        roms[h] = lg.rom(h)
                    info["rom"] = roms[h]
                rs.session_opened(sid, info)
            elif kind == "exchange":
                x = payload
                # msgpack again whatever the log's encoding: the streamer reads wire messages
                if x.applied:
                    rs.step(sid, _pack(x.request), _pack(x.reply), x.t, x.seq, x.step_result())
                elif x.error is not None:
                    rs.step(sid, _pack(x.request), _pack(x.error), x.t, x.seq, None)
            else:
                ev = payload
                if ev.get("kind") in ("out_of_box", "error"):
                    continue  # the streamer derives these from the steps themselves
                rs.event(sid, ev.get("kind", "event"), ev.get("detail", {}))
    finally:
        if streamer is None:
            rs.close()
    return rs.stats()


def _pack(msg: dict) -> bytes:
    import msgpack

    return msgpack.packb(msg, use_bin_type=True, use_single_float=False)


@dataclass
class ZenohReport:
    sessions: list[SessionReport]

    @property
    def ok(self) -> bool:
        return bool(self.sessions) and all(s.ok for s in self.sessions)

    def summary(self) -> str:
        return VerifyReport(self.sessions).summary().replace("bit-identical", "identical to the recording")


def replay_zenoh(log_or_paths, endpoint: str | Sequence[str], *, speed: float | None = None, prefix: str = "aerorom",
                 timeout: float = 10.0, connect=None) -> ZenohReport:
    """Re-publish the recorded inputs against the service at ``endpoint`` and compare the replies.

    Sessions are opened by the recorded ROM's content hash with the recorded
    options, stepped with the recorded ``t``, conditions and ``q`` (only
    the steps that were applied), reset and closed where the log says so.
    ``speed``: None as fast as the service answers, else ``speed`` x the
    recorded pace.
    """
    if connect is None:
        from aerorom_client import connect
    from aerorom_client.errors import AeroromError

    lg = _as_log(log_or_paths)
    pacer = _Pacer(speed)
    reports: dict[str, SessionReport] = {}
    live: dict[str, Any] = {}
    with connect(endpoint, prefix=prefix, timeout=timeout) as service:
        try:
            for kind, sid, payload in lg.timeline:
                rep = reports.get(sid)
                if kind == "open":
                    info = payload
                    rep = reports[sid] = SessionReport(sid, rom_id=str(info.get("rom_id", "")))
                    if info.get("continued"):
                        rep.problem = "the log begins in the middle of this session; give its earlier file(s) too"
                        continue
                    o = info.get("options", {})
                    try:
                        live[sid] = service.open(info.get("content_hash") or info.get("rom_id"),
                                                 variant=o.get("variant", "corrected"), blend=str(o.get("blend", "1")),
                                                 out_of_box=o.get("out_of_box", "clamp"),
                                                 fc_variance=bool(o.get("fc_variance", False)),
                                                 convolution=o.get("convolution", "exact"),
                                                 realization_tol=o.get("realization_tol"),
                                                 realization_max_order=o.get("realization_max_order"))
                    except AeroromError as e:
                        rep.problem = f"the service refused to open it: {e}"
                    continue
                if rep is None:
                    rep = reports[sid] = SessionReport(sid, problem="the log has no 'open' event for this session")
                sess = live.get(sid)
                if sess is None:
                    continue
                if kind == "event":
                    k = payload.get("kind")
                    if k == "reset":
                        sess.reset()
                    elif k == "close":
                        sess.close()
                        live.pop(sid, None)
                    continue
                x: Exchange = payload
                if not x.applied:
                    rep.skipped += 1
                    continue
                if x.seq != sess.next_seq:
                    rep.steps += 1
                    rep.add(Mismatch(x.seq, "seq", None, x.seq, f"the replayed session is at seq {sess.next_seq}"))
                    continue
                pacer.wait(x.log_time)
                try:
                    reply = sess.step(t=x.t, q=x.q, conditions=x.conditions)
                except AeroromError as e:
                    rep.steps += 1
                    rep.add(Mismatch(x.seq, "reply", None, "applied", f"{e.code}: {e}"))
                    continue
                _compare_reply(rep, x, reply.message)
        finally:
            for sess in live.values():
                try:
                    sess.close()
                except AeroromError:
                    pass
    return ZenohReport(list(reports.values()))


def _compare_reply(rep: SessionReport, x: Exchange, msg: dict) -> None:
    same = True
    for f in REPLY_FIELDS:
        a, b = x.reply.get(f), msg.get(f)
        if a is None and b is None:
            continue
        if f in ("out_of_box", "n"):
            eq, i = a == b, None
        elif a is None or b is None:
            eq, i = False, None
        else:
            eq, i = _bits_equal(a, b)
        if not eq:
            rep.add(Mismatch(x.seq, f, i, a if i is None else a[i], b if i is None else b[i]))
            same = False
    rep.steps += 1
    rep.identical += same
