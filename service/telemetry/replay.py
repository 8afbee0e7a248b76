"""Replay an aerorom MCAP log: verify it offline, export CSV, show it in Rerun, re-drive a service over Zenoh.

* :func:`verify`: re-run every session's recorded inputs through the ROM
  embedded in the log (``Simulation`` with the recorded options, resets
  where the log has them) and compare every recorded number bit for bit:
  the reply's ``outputs``, ``fc``, ``y_conv``, ``weights``, ``out_of_box``,
  ``n`` (and ``fc_variance``), the corrections' ``y_lin``, ``y_corr``,
  ``q0``. A request the service refused for its inputs (``bad_input``,
  ``out_of_box``) must be refused offline too; refusals of the protocol
  (``seq_gap``, ...) changed nothing and are skipped. What the reader could
  not read or decode is listed and the rest verified (an exchange as far as
  it can be; after a step that cannot be re-run, a session until its next
  reset); a truncated log lists what it is missing and fails unless
  ``allow_truncated``.
* :func:`write_csv`: one CSV per session in the column layout of
  ``aerorom simulate`` (``t``, outputs, ``fc_*``, ``yconv_*``, ``out_of_box``).
* :func:`replay_rerun`: the log through :class:`~.rerun_stream.RerunStreamer`
  as if live, at the recorded pace, scaled (``speed``) or as fast as
  possible (``speed=None``), never skipping.
* :func:`foxglove_layout`: a Foxglove layout (JSON) for a log: per session
  (the first 8), Plot panels of its inputs, correction factors and outputs
  by name.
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
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from aerorom_client.options import DEFAULTS

from .reader import Exchange, Log, LogError, LoggedSession, read_log

__all__ = ["verify", "VerifyReport", "SessionReport", "Mismatch", "write_csv", "replay_rerun", "replay_zenoh",
           "REPLY_FIELDS", "CORRECTION_FIELDS", "foxglove_layout", "layout_for", "write_foxglove_layout"]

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
    unverified: int = 0  # exchanges that could not be checked (unreadable messages, after a gap)
    notes: list[str] = field(default_factory=list)  # why (the first few)

    @property
    def ok(self) -> bool:
        return not self.problem and self.n_mismatches == 0 and self.identical == self.steps and not self.unverified

    def add(self, m: Mismatch) -> None:
        self.n_mismatches += 1
        if len(self.mismatches) < _KEEP:
            self.mismatches.append(m)

    def cannot(self, note: str | None) -> None:
        """One exchange not verified (``note`` says why; None: for the reason already given)."""
        self.unverified += 1
        if note and len(self.notes) < _KEEP:
            self.notes.append(note)


_LIST = 50  # unreadable parts listed in the summary (all are counted)


@dataclass
class VerifyReport:
    sessions: list[SessionReport]
    truncated: str = ""
    bad: list = field(default_factory=list)  # reader.BadRecord: what could not be read or decoded
    missing: list[str] = field(default_factory=list)  # what a truncated log lacks
    notes: list[str] = field(default_factory=list)  # what a recovered log lost, sessions left open, ...
    allow_truncated: bool = False

    @property
    def verified(self) -> bool:
        """Every session present re-ran bit for bit."""
        return bool(self.sessions) and all(s.ok for s in self.sessions)

    @property
    def ok(self) -> bool:
        """Verified, nothing unreadable, and nothing missing (unless ``allow_truncated``)."""
        return self.verified and not self.bad and (not self.missing or self.allow_truncated)

    @property
    def steps(self) -> int:
        return sum(s.steps for s in self.sessions)

    def summary(self) -> str:
        lines = []
        for s in self.sessions:
            state = "bit-identical" if s.ok else ("NOT VERIFIED" if s.problem or (s.unverified and not s.n_mismatches)
                                                  else "DIFFERS")
            line = f"session {s.sid} ({s.rom_id}): {s.identical}/{s.steps} step(s) bit-identical"
            if s.refused:
                line += f", {s.refused} refusal(s) reproduced"
            if s.skipped:
                line += f", {s.skipped} protocol refusal(s) skipped"
            if s.unverified:
                line += f", {s.unverified} exchange(s) not verifiable"
            lines.append(f"{line}: {state}")
            if s.problem:
                lines.append(f"  {s.problem}")
            for n in s.notes:
                lines.append(f"  {n}")
            if s.unverified and len(s.notes) >= _KEEP:
                lines.append("  ... (more not listed)")
            for m in s.mismatches:
                lines.append(f"  {m}")
            if s.n_mismatches > len(s.mismatches):
                lines.append(f"  ... {s.n_mismatches - len(s.mismatches)} more difference(s)")
        if not self.sessions:
            lines.append("no sessions in the log")
        if self.bad:
            lines.append(f"UNREADABLE: {len(self.bad)} part(s) of the log could not be read or decoded "
                         "(skipped; the rest was verified):")
            lines.extend(f"  {b}" for b in self.bad[:_LIST])
            if len(self.bad) > _LIST:
                lines.append(f"  ... {len(self.bad) - _LIST} more")
        if self.missing:
            head = "TRUNCATED" if not self.allow_truncated else "truncated (accepted: --allow-truncated)"
            lines.append(f"{head}: the log is cut short; verified what it holds; missing:")
            lines.extend(f"  {m}" for m in self.missing)
        for n in self.notes:
            lines.append(f"note: {n}")
        tail = f"{sum(s.identical for s in self.sessions)}/{self.steps} step(s) in {len(self.sessions)} session(s) " \
               "bit-identical"
        if self.bad:
            n_msg = sum(b.count for b in self.bad if b.kind == "message")
            n_other = sum(1 for b in self.bad if b.kind != "message")
            tail += f"; {n_msg} unreadable message(s), {n_other} unreadable record(s)/chunk(s)"
        if self.missing:
            tail += ("; truncated, accepted" if self.allow_truncated
                     else "; the log is truncated (--allow-truncated accepts that)")
        lines.append(f"{'OK' if self.ok else 'FAILED'}: {tail}")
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
    try:
        opts = SimulationOptions(**{**DEFAULTS, **recorded_options(s.info)})
    except ValueError as e:
        raise LogError(f"the log's options of this session cannot be re-run: {e}") from None
    return Simulation(roms[h], opts)


def recorded_options(info: Mapping[str, Any]) -> dict:
    """The session options an ``open`` event recorded (missing ones: their defaults, as the service ran them);
    :class:`LogError` if the log is malformed or records an option this version does not know (it would re-run
    another session)."""
    o = info.get("options", {})
    if not isinstance(o, Mapping):
        raise LogError(f"the log's session options are not a map: {type(o).__name__}")
    unknown = sorted(str(k) for k in o if k not in DEFAULTS)
    if unknown:
        raise LogError(f"the log records session option(s) {unknown} this version does not know; known: "
                       f"{sorted(DEFAULTS)}")
    return {k: o[k] for k in DEFAULTS if k in o}


def _compare(rep: SessionReport, x: Exchange, r, *, reply: bool = True, corrections: bool = True) -> bool:
    """Compare a re-run step with the recorded reply and corrections (each unless False); True: same bits."""
    same = True
    recorded = x.reply or {}
    for f in REPLY_FIELDS if reply else ():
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
    if not corrections:
        return same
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
    return same


def _when(x: Exchange) -> str:
    from .reader import format_log_time

    return f"exchange {x.k} at log time {format_log_time(x.log_time)}"


def _missing(lg: Log) -> list[str]:
    """What the log says of itself it lacks: files cut short, sessions left open (their last known step)."""
    out = []
    for fs in lg.files:
        if fs.truncated:
            out.append(f"{fs.path.name}: {fs.reason}; it has no summary or footer; {fs.size - fs.end} of its "
                       f"{fs.size} bytes (from byte {fs.end}) are not a complete record")
    for sid, s in lg.sessions.items():
        if s.closed:
            continue
        steps = s.steps
        seqs = [x.seq for k, x in s.records if k == "exchange" and x.request]
        text = (f"session {sid}: not closed (no close event); its last recorded step is "
                + (f"seq {steps[-1].seq} at log time {_fmt(steps[-1].log_time)}" if steps else "none"))
        if seqs and max(seqs) > (steps[-1].seq if steps else 0):
            text += f", its last request seen seq {max(seqs)}"
        if s.cut:
            text += f"; {s.cut} exchange(s) cut between their messages are left out"
        out.append(text + "; whatever came after that is not in the log")
    return out


def _fmt(ns) -> str:
    from .reader import format_log_time

    return format_log_time(ns)


def _run_step(rep: SessionReport, sim, x: Exchange):
    """``sim.step`` of the recorded inputs; None when refused offline (counted as a mismatch)."""
    from ..online.evaluator import InputError

    try:
        return sim.step(x.conditions, x.q)
    except InputError as e:
        rep.steps += 1
        rep.add(Mismatch(x.seq, "refusal", None, "applied", f"refused offline: {e}"))
    except Exception as e:  # inputs of the wrong shape or type in a damaged log
        rep.steps += 1
        rep.add(Mismatch(x.seq, "request", None, "applied", f"cannot be re-run ({type(e).__name__}: {e})"))
    return None


def verify(log_or_paths, *, allow_truncated: bool = False) -> VerifyReport:
    """Re-run every session of the log offline and compare (see the module docstring).

    Unreadable messages and chunks are listed (``VerifyReport.bad``) and the rest is
    verified: an exchange with an unreadable message is checked as far as it can
    be, and after an applied step that cannot be re-run (its request unreadable,
    or steps missing) the session's steps are not verifiable until its next reset.
    A truncated log lists what is missing (``missing``) and is not ``ok`` unless
    ``allow_truncated``; a log written by ``recover`` notes what it lost (``notes``).
    """
    lg = _as_log(log_or_paths)
    roms: dict = {}
    reports = []
    damaged = bool(lg.bad) or lg.truncated or lg.recovered or bool(lg.recovery)
    for sid, s in lg.sessions.items():
        rep = SessionReport(sid, rom_id=str(s.info.get("rom_id", "")))
        reports.append(rep)
        if s.continued:
            rep.problem = ("the log begins in the middle of this session (a rotated log?): "
                           "give its earlier file(s) too, in order")
            continue
        try:
            sim = _simulation(lg, s, roms)
        except Exception as e:  # LogError, ValueError, a damaged ROM attachment
            first = s.records[0][1] if s.records and s.records[0][0] == "event" else None
            if not s.info and first is not None and first.get("kind") == "unreadable":
                rep.problem = (f"cannot re-run: its first event (its open, with the ROM and options) is "
                               f"unreadable: {first['detail']['reason']}")
            else:
                rep.problem = f"cannot re-run: {e}"
            continue
        _verify_session(rep, s, sim, damaged)
    missing = _missing(lg) if lg.truncated else []
    notes = []
    if lg.recovery:
        r = lg.recovery
        lost = []
        if r.get("truncated") == "true":
            lost.append(f"the log it came from was truncated ({r.get('reason', '')})")
        if r.get("dropped", "0") not in ("", "0"):
            lost.append(f"{r['dropped']} unreadable part(s) were dropped: {r.get('dropped_detail', '')}")
        notes.append(f"written by aerorom recover from {r.get('source', '?')}"
                     + (": " + "; ".join(lost) if lost else "") + "; what the recovery lost is not verified")
        if r.get("truncated") == "true":
            notes.extend(m for m in _missing(lg) if m.startswith("session "))
    elif not lg.truncated:
        open_ = [sid for sid, s in lg.sessions.items() if not s.closed]
        if open_:
            notes.append(f"session(s) {', '.join(open_)} not closed in this log (a rotated log continues in its "
                         "next file)")
    return VerifyReport(reports, truncated=lg.truncation if lg.truncated else "", bad=list(lg.bad),
                        missing=missing, notes=notes, allow_truncated=allow_truncated)


def _verify_session(rep: SessionReport, s: LoggedSession, sim, damaged: bool) -> None:
    from ..online.evaluator import InputError, OutOfBoxError

    blind = ""  # why the run's state is unknown from here on (until a reset)
    for kind, x in s.records:
        if kind == "event":
            k = x.get("kind")
            if k == "reset":
                sim.reset()
                blind = ""
            elif k == "unreadable":
                rep.notes.append(f"an event message at log time {_fmt(x['detail'].get('log_time'))} is unreadable "
                                 "(a reset there would be inferred from the next step's seq)")
            continue
        if x.unreadable:
            blind = _verify_unreadable(rep, sim, x, blind, damaged)
            continue
        if x.applied:
            if x.seq != sim.n + 1:  # the service applies seq n+1 only; the recorder logs each application once
                if damaged and x.seq == 1 and sim.n > 0:
                    sim.reset()  # its reset event was in a damaged part of the log
                    blind = ""
                    rep.notes.append(f"seq 1 after step {sim.n}: a reset whose event is unreadable, inferred")
                elif blind:
                    rep.cannot(None)
                    continue
                elif damaged and x.seq > sim.n + 1:
                    blind = f"steps seq {sim.n + 1}..{x.seq - 1} are missing"
                    rep.cannot(f"{_when(x)}: steps seq {sim.n + 1}..{x.seq - 1} are missing (in an unreadable "
                               "part of the log): the session's steps from seq "
                               f"{x.seq} on cannot be re-run until its next reset")
                    continue
                else:
                    rep.steps += 1
                    rep.add(Mismatch(x.seq, "seq", None, x.seq, f"the run is at step {sim.n}, so seq {sim.n + 1}"))
                    blind = "a step out of sequence"
                    continue
            if blind:
                rep.cannot(None)
                continue
            r = _run_step(rep, sim, x)
            if r is None:
                continue
            if x.corrections is None and damaged:  # its corrections were in an unreadable part of the log
                try:
                    _compare(rep, x, r, corrections=False)
                except Exception as e:
                    rep.add(Mismatch(x.seq, "reply", None, "(unusable)", f"{type(e).__name__}: {e}"))
                rep.cannot(f"{_when(x)} (seq {x.seq}): its corrections are not in the log (in an unreadable part?); "
                           "re-run, its reply compared")
                continue
            try:
                same = _compare(rep, x, r)
            except Exception as e:  # recorded values of the wrong shape or type
                rep.add(Mismatch(x.seq, "reply", None, "(unusable)", f"{type(e).__name__}: {e}"))
                same = False
            rep.steps += 1
            rep.identical += same
        elif x.error is not None:
            code = x.error.get("error")
            if code not in _INPUT_REFUSALS:
                rep.skipped += 1
                continue
            if blind:
                rep.cannot(None)
                continue
            try:
                sim.step(x.conditions, x.q)
            except OutOfBoxError:
                ok = code == "out_of_box"
            except InputError:
                ok = code == "bad_input"
            except Exception:
                ok = False
            else:
                ok = False
            if ok:
                rep.refused += 1
            else:
                rep.add(Mismatch(x.seq, "refusal", None, code, "not refused the same way offline"))
        elif damaged:  # neither reply nor error: they were in an unreadable part of the log
            rep.cannot(f"{_when(x)} (seq {x.seq}): its reply is not in the log (in an unreadable part?); "
                       "whether it was applied shows in the next step's seq")
        # else: its reply is in a file not given; left alone


def _verify_unreadable(rep: SessionReport, sim, x: Exchange, blind: str, damaged: bool) -> str:
    """An exchange with an undecodable message: checked as far as it can be; the new ``blind``."""
    what = ", ".join(f"{k} ({b.reason})" for k, b in sorted(x.unreadable.items()))
    head = f"{_when(x)}: unreadable {what}"
    if "inputs" in x.unreadable:
        if x.error is not None or "errors" in x.unreadable:
            rep.cannot(f"{head}; it was refused, which changed nothing")
            return blind
        rep.cannot(f"{head}; it was applied, so the session's steps after it cannot be re-run until its next reset")
        return blind or f"the request of exchange {x.k} is unreadable"
    if "errors" in x.unreadable:
        rep.cannot(f"{head}; a refusal changes nothing; not checked")
        return blind
    # its reply or corrections are unreadable: it was applied; re-run it to keep the state, compare the rest
    if blind or x.seq != sim.n + 1:
        rep.cannot(f"{head}; cannot be re-run here")
        return blind or f"exchange {x.k} cannot be re-run"
    r = _run_step(rep, sim, x)
    if r is None:
        return blind
    try:
        _compare(rep, x, r, reply="outputs" not in x.unreadable and x.reply is not None,
                 corrections="corrections" not in x.unreadable and x.corrections is not None)
    except Exception as e:
        rep.add(Mismatch(x.seq, "reply", None, "(unusable)", f"{type(e).__name__}: {e}"))
    rep.cannot(f"{head}; re-run (the rest of its record compared)")
    return blind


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
                    try:
                        live[sid] = service.open(info.get("content_hash") or info.get("rom_id"),
                                                 **recorded_options(info))
                    except LogError as e:
                        rep.problem = str(e)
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
                if "inputs" in x.unreadable:  # nothing to re-send: its request is in an unreadable part of the log
                    rep.cannot(f"{_when(x)}: its request is unreadable ({x.unreadable['inputs'].reason}); not re-sent")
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


# -- Foxglove layout ---------------------------------------------------------------------------------
#: sessions a generated layout shows at most (one column of three Plot panels each)
LAYOUT_SESSIONS = 8


def _plot(title: str, paths: list[tuple[str, str]]) -> dict:
    return {
        "title": title,
        "paths": [{"value": v, "enabled": True, "timestampMethod": "receiveTime", "label": label} for v, label in paths],
        "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
        "showPlotValuesInLegend": False, "isSynced": True, "xAxisVal": "timestamp", "sidebarDimension": 240,
    }


def _mosaic(items: list, direction: str):
    """Foxglove's panel tree: nested two-way splits, each item an equal share."""
    if len(items) == 1:
        return items[0]
    return {"first": items[0], "second": _mosaic(items[1:], direction), "direction": direction,
            "splitPercentage": round(100 / len(items), 4)}


def layout_for(sessions: Sequence[dict]) -> dict:
    """A Foxglove layout for ``sessions``: dicts of ``prefix`` (the topics' common part), ``title``,
    ``conditions``, ``modes``, ``outputs`` and ``named`` (False: the legacy layout's positional arrays).

    Per session a column of three time-series Plot panels (inputs; correction
    factors ``fc``; outputs), sessions side by side; every series is a message
    path such as ``/rom/<rom>/s1/outputs.outputs.cl``.
    """
    from . import channels as C

    config: dict[str, dict] = {}
    columns = []
    for i, s in enumerate(sessions, 1):
        named = s.get("named", True)
        inputs = list(s.get("conditions", [])) + list(s.get("modes", []))
        outs = list(s.get("outputs", []))
        nc = len(s.get("conditions", []))
        if named:
            ins = [(f"{s['prefix']}/inputs.inputs.{C.quote_field(n)}", n) for n in inputs]
            key = lambda field, n, j: f"{s['prefix']}/outputs.{field}.{C.quote_field(n)}"  # noqa: E731
        else:
            ins = [(f"{s['prefix']}/inputs.conditions[{j}]" if j < nc else f"{s['prefix']}/inputs.q[{j - nc}]", n)
                   for j, n in enumerate(inputs)]
            key = lambda field, n, j: f"{s['prefix']}/outputs.{field}[{j}]"  # noqa: E731
        panels = []
        for kind, title, paths in (
                ("inputs", "inputs", ins),
                ("fc", "correction factors f_c", [(key("fc", n, j), n) for j, n in enumerate(outs)]),
                ("outputs", "outputs", [(key("outputs", n, j), n) for j, n in enumerate(outs)])):
            pid = f"Plot!{kind}{i}"
            config[pid] = _plot(f"{s.get('title', s['prefix'])}: {title}", paths)
            panels.append(pid)
        columns.append(_mosaic(panels, "column"))
    return {
        "configById": config,
        "globalVariables": {},
        "userNodes": {},
        "linkedGlobalVariables": [],
        "playbackConfig": {"speed": 1},
        "layout": _mosaic(columns, "row") if columns else None,
    }


def foxglove_layout(log_or_paths, *, max_sessions: int = LAYOUT_SESSIONS) -> dict:
    """A Foxglove layout tailored to a log: its first ``max_sessions`` sessions, by their ROMs' names."""
    from . import channels as C

    lg = _as_log(log_or_paths)
    sessions = []
    for sid, s in lg.sessions.items():
        info = s.info
        names = C.session_names(info)
        if names is None:
            continue
        conds, modes, outs = names
        if "ordinal" in info:
            slug = C.rom_slug(info.get("rom_name"))
            prefix, named = f"/rom/{slug}/s{int(info['ordinal'])}", True
            title = f"{info.get('rom_name', slug)} s{int(info['ordinal'])}"
        else:
            prefix, named, title = f"/sessions/{sid}", False, f"session {sid}"
        sessions.append({"prefix": prefix, "title": title, "conditions": conds, "modes": modes, "outputs": outs,
                         "named": named})
        if len(sessions) >= max_sessions:
            break
    if not sessions:
        raise LogError("the log has no session whose open event names its inputs and outputs")
    return layout_for(sessions)


def write_foxglove_layout(log_or_paths, path: str | Path) -> Path:
    """Write :func:`foxglove_layout` of a log as JSON to ``path``."""
    import json

    out = Path(path)
    out.write_text(json.dumps(foxglove_layout(log_or_paths), indent=2) + "\n", encoding="utf-8")
    return out
