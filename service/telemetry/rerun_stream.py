"""Live view in the Rerun viewer: :class:`RerunStreamer` implements the telemetry ``Recorder``.

Targets (``--rerun``, one or several; see :func:`parse_target`):

* ``FILE.rrd``: write a Rerun recording file;
* ``connect[:PORT]`` or ``rerun+http://127.0.0.1:PORT/proxy``: connect to a
  viewer (or ``rerun --serve-grpc``) listening on 127.0.0.1 (default 9876);
* ``serve[:PORT]``: host a gRPC server bound to 127.0.0.1 (default 9876) that
  viewers connect to (``rerun --connect rerun+http://127.0.0.1:PORT/proxy``).
  It keeps up to ``server_memory_limit`` for viewers that connect late.

Only loopback addresses are accepted: nothing leaves the machine.

What the viewer shows, per session ``sid`` (one entity subtree
``/sessions/{sid}``), on a ``step`` (sequence: the request's ``seq``) and a
``sim_time`` (duration: the request's ``t``) timeline:

* ``inputs``: conditions and modal inputs, one series each (named after
  them), in the ROM's order (conditions, then modes);
* ``fc``: the blended correction factor ``f_c``, one series per output;
* ``outputs``: the outputs ``Q``, one series per output;
* ``events``: open, close, reset, refused requests, out-of-box changes and
  skipped steps, as a text log;
* ``surfaces/{output}``: once per session, the ROM's correction-factor
  surfaces as a tensor ``(mode, amplitude, mach)``: ``f_c`` on a grid over
  the blend condition and each mode's amplitude across the sampled box, the
  other modes at 0, blended over step-response Machs as the session's
  options blend them (:func:`fc_surfaces`);

and a blueprint with one tab per session (the 16 most recently opened): a
panel each for inputs, correction factors and outputs, the event log and
the surfaces.

**Off the step path; may thin out.** ``step`` puts a tuple on a bounded
queue (policy ``skip``) and returns; a thread sends the queued steps in
columns (``send_columns``, one call per series group per batch). When the viewer
or the machine cannot keep up and the queue is full, steps are skipped for
the live view only, and counted: ``stats()["skipped"]``, a
``/sessions/{sid}/skipped`` series, a line in the session's event log and a
warning in the service log. Opens, closes and other events are never
skipped. Replay uses ``policy="block"`` and shows every step.
"""

from __future__ import annotations

import logging
import math
import os
import uuid
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .interface import plain_info
from .worker import Backlog

__all__ = ["RerunStreamer", "RerunTarget", "parse_target", "fc_surfaces", "DEFAULT_PORT", "entity"]

log = logging.getLogger("aerorom.telemetry")

DEFAULT_PORT = 9876
#: tabs in the blueprint: the most recently opened sessions
MAX_TABS = 16
_LOOPBACK = ("127.0.0.1", "localhost", "[::1]", "::1")


@dataclass(frozen=True)
class RerunTarget:
    kind: str  # "file" | "connect" | "serve"
    value: str  # path, URL or port

    def sink(self, rr, server_memory_limit: str):
        if self.kind == "file":
            return rr.FileSink(self.value)
        if self.kind == "connect":
            return rr.GrpcSink(self.value)
        return rr.GrpcServerSink(bind_ip="127.0.0.1", port=int(self.value), server_memory_limit=server_memory_limit)

    @property
    def url(self) -> str:
        """What a viewer connects to (serve) or what is connected to (connect)."""
        if self.kind == "serve":
            return f"rerun+http://127.0.0.1:{self.value}/proxy"
        return self.value

    def __str__(self) -> str:
        return {"file": f"file {self.value}", "connect": f"viewer at {self.value}",
                "serve": f"gRPC server {self.url}"}[self.kind]


def parse_target(text: str) -> RerunTarget:
    """``FILE.rrd``, ``connect[:PORT]``, ``rerun+http://127.0.0.1:PORT/proxy`` or ``serve[:PORT]``."""
    s = str(text).strip()

    def port_of(p: str, what: str) -> int:
        try:
            n = int(p)
        except ValueError:
            raise ValueError(f"rerun target {text!r}: {what} port must be a number, got {p!r}") from None
        if not 0 < n < 65536:
            raise ValueError(f"rerun target {text!r}: port {n} is out of range")
        return n

    if s.startswith(("rerun://", "rerun+http://", "rerun+https://")):
        rest = s.split("://", 1)[1]
        hostport, _, path = rest.partition("/")
        host, _, port = hostport.rpartition(":")
        if host not in _LOOPBACK:
            raise ValueError(f"rerun target {text!r}: only a viewer on this machine (127.0.0.1) is allowed, "
                             f"not {host or hostport!r}")
        port_of(port, "viewer")
        if path != "proxy":
            raise ValueError(f"rerun target {text!r}: the URL's path must be /proxy")
        return RerunTarget("connect", s)
    head, _, port = s.partition(":")
    if head == "connect":
        p = port_of(port, "viewer") if port else DEFAULT_PORT
        return RerunTarget("connect", f"rerun+http://127.0.0.1:{p}/proxy")
    if head == "serve":
        p = port_of(port, "server") if port else DEFAULT_PORT
        return RerunTarget("serve", str(p))
    if s.endswith(".rrd"):
        return RerunTarget("file", s)
    raise ValueError(f"rerun target {text!r}: expected FILE.rrd, connect[:PORT], serve[:PORT] or "
                     "rerun+http://127.0.0.1:PORT/proxy")


def entity(sid: str, *parts: str) -> str:
    """The entity path of a session's part, e.g. ``entity(sid, "outputs")``."""
    return "/".join(("sessions", sid, *parts))


def fc_surfaces(rom, options: Mapping[str, Any], n: int = 33) -> dict[str, Any] | None:
    """The session's ``f_c`` over (blend condition, each mode's amplitude), other modes at 0.

    Returns ``{"fc": (p, m, n, n_mach), "machs": (n_mach,), "amplitudes": (m, n)}``,
    or None for a linear session (``f_c = 1``). Per grid point the step-response
    Machs are blended with the session's blend weights and the Mach region's
    surfaces, as the evaluator does; inputs outside the box do not occur.
    """
    from ..online.blend import MachBlend
    from ..online.evaluator import VARIANTS

    key = VARIANTS.get(str(options.get("variant", "corrected")))
    if key is None or key == "direct" or key not in rom.corrections:
        return None
    cs = rom.corrections[key]
    nc, m = len(rom.conditions), len(rom.modes)
    lo, hi = rom.box_lo, rom.box_hi
    base = np.clip(np.zeros(nc + m), lo, hi)
    base[:nc] = (lo[:nc] + hi[:nc]) / 2
    bc = rom.conditions.index(rom.blend_condition) if rom.blend_condition else None
    machs = np.linspace(lo[bc], hi[bc], n) if bc is not None else np.array([np.nan])
    blend = MachBlend(rom.step_machs, str(options.get("blend", "1"))) if bc is not None else None
    amps = np.stack([np.linspace(lo[nc + i], hi[nc + i], n) for i in range(m)])
    p = len(rom.outputs)
    out = np.zeros((p, m, n, machs.size))
    for j, mach in enumerate(machs):
        X = np.repeat(base[None, :], m * n, axis=0)
        if bc is not None:
            X[:, bc] = mach
        for i in range(m):
            X[i * n:(i + 1) * n, nc + i] = amps[i]
        w = blend.weights(float(mach)).copy() if blend is not None else np.ones(1)
        region = cs.region_of(float(mach)) if bc is not None else 0
        acc = np.zeros((m * n, p))
        for s in np.flatnonzero(w):
            acc += w[s] * cs.surfaces[s][region].predict(X)
        out[:, :, :, j] = acc.T.reshape(p, m, n)
    return {"fc": out, "machs": machs, "amplitudes": amps}


class _Session:
    __slots__ = ("sid", "inputs", "outputs", "last_seq", "last_t", "last_mask", "skipped_shown", "surfaces", "info")

    def __init__(self, sid: str, info: dict):
        self.sid = sid
        self.info = info
        self.inputs = list(info.get("conditions", [])) + list(info.get("modes", []))
        self.outputs = list(info.get("outputs", []))
        self.last_seq = 0
        self.last_t = 0.0
        self.last_mask = 0
        self.skipped_shown = 0
        self.surfaces = False


class RerunStreamer:
    """Stream sessions to Rerun targets (see the module docstring); ``policy="block"`` never skips."""

    def __init__(self, targets: str | Sequence[str], *, app_id: str = "aerorom", recording_id: str | None = None,
                 queue_size: int = 4096, policy: str = "skip", surfaces: bool = True, grid: int = 33,
                 server_memory_limit: str = "256MiB", tick: float = 0.05, flush_timeout: float = 3.0):
        os.environ.setdefault("RERUN_ANALYTICS", "0")  # nothing leaves the machine
        import rerun as rr
        import rerun.blueprint as rrb

        self._rr, self._rrb = rr, rrb
        if isinstance(targets, str):
            targets = [targets]
        self.targets = [t if isinstance(t, RerunTarget) else parse_target(t) for t in targets]
        if not self.targets:
            raise ValueError("give at least one rerun target")
        self.rec = rr.RecordingStream(app_id, recording_id=recording_id or uuid.uuid4().hex)
        self.rec.set_sinks(*[t.sink(rr, server_memory_limit) for t in self.targets])
        self.recording_id = self.rec.get_recording_id()
        self.surfaces = surfaces
        self.grid = int(grid)
        self.flush_timeout = float(flush_timeout)
        self._sessions: dict[str, _Session] = {}
        self._views: dict[str, Any] = {}
        self._skipped: dict[str, int] = {}
        self._closed = False
        self._q = Backlog("rerun-stream", self._handle, maxsize=queue_size, policy=policy, tick=tick, batch=2048)
        for t in self.targets:
            log.info("rerun: streaming to %s", t)

    # -- the Recorder interface ----------------------------------------------------------------
    def session_opened(self, sid: str, info: Mapping[str, Any]) -> None:
        self._q.put(("open", sid, dict(info)), essential=True)

    def step(self, sid: str, request: bytes, reply: bytes, t: float, seq: int, result) -> None:
        if not self._q.put(("step", sid, request, reply, t, seq, result)):
            self._skipped[sid] = self._skipped.get(sid, 0) + 1

    def event(self, sid: str, kind: str, detail: Mapping[str, Any]) -> None:
        self._q.put(("event", sid, kind, dict(detail)), essential=True)

    def close(self, timeout: float = 30.0) -> None:
        if self._closed:
            return
        self._closed = True
        self._q.close(timeout)
        self._report_skips(final=True)
        try:
            self.rec.flush(timeout_sec=self.flush_timeout)
        except Exception as e:  # a viewer that went away
            log.warning("rerun: flushing to the viewer failed (%s)", e)
        self.rec.disconnect()

    def flush(self, timeout: float = 30.0) -> bool:
        """Send everything queued so far to the sinks (bounded wait)."""
        ok = self._q.wait_empty(timeout)
        self.rec.flush(timeout_sec=min(timeout, self.flush_timeout))
        return ok

    def stats(self) -> dict[str, Any]:
        q = self._q.stats
        return {"queued": q.queued, "handled": q.handled, "skipped": q.skipped, "lost": q.lost,
                "skipped_by_session": dict(self._skipped), "queue_depth": len(self._q), "max_depth": q.max_depth}

    def __enter__(self) -> "RerunStreamer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- the sender thread ------------------------------------------------------------------------
    def _handle(self, items: list) -> None:
        pending: dict[str, list] = {}
        for item in items:
            if item[0] == "step":
                pending.setdefault(item[1], []).append(item)
                continue
            self._send_steps(pending)
            pending = {}
            if item[0] == "open":
                self._open(item[1], item[2])
            else:
                self._event(item[1], item[2], item[3])
        self._send_steps(pending)
        self._report_skips()

    def _session(self, sid: str) -> _Session:
        s = self._sessions.get(sid)
        if s is None:
            s = self._sessions[sid] = _Session(sid, {})
        return s

    def _open(self, sid: str, info: dict) -> None:
        rr = self._rr
        rom = info.get("rom")
        plain = plain_info(info)
        s = self._sessions[sid] = _Session(sid, plain)
        opts = plain.get("options", {})
        for group, names in (("inputs", s.inputs), ("fc", [f"f_c {o}" for o in s.outputs]), ("outputs", s.outputs)):
            if names:
                self.rec.log(entity(sid, group), rr.SeriesLines(names=names), static=True)
        self.rec.set_time("step", sequence=0)
        self.rec.set_time("sim_time", duration=0.0)
        self.rec.log(entity(sid, "events"), rr.TextLog(
            f"open: ROM {plain.get('rom_id')} ({plain.get('content_hash')}), "
            + ", ".join(f"{k}={v}" for k, v in opts.items()), level=rr.TextLogLevel.INFO))
        if self.surfaces and rom is not None:
            try:
                surf = fc_surfaces(rom, opts, self.grid)
            except Exception as e:
                log.warning("rerun: f_c surfaces of session %s not shown (%s)", sid, e)
                surf = None
            if surf is not None:
                s.surfaces = True
                machs = surf["machs"]
                mach_name = rom.blend_condition or "-"
                rng = f"{mach_name} {machs[0]:g}..{machs[-1]:g}" if np.isfinite(machs[0]) else "-"
                dims = [f"mode ({', '.join(rom.modes)})", f"amplitude (each mode across its box, {self.grid} points)",
                        rng]
                for k, out in enumerate(s.outputs):
                    self.rec.log(entity(sid, "surfaces", out), rr.Tensor(surf["fc"][k], dim_names=dims), static=True)
        self._views[sid] = self._session_view(s)
        while len(self._views) > MAX_TABS:  # the most recent sessions; older ones stay in the entity tree
            del self._views[next(iter(self._views))]
        self.rec.send_blueprint(self._blueprint(), make_active=True, make_default=True)

    def _session_view(self, s: _Session):
        rrb = self._rrb
        sid = s.sid
        bottom = [rrb.TextLogView(origin="/" + entity(sid, "events"), name="events")]
        if s.surfaces and s.outputs:
            bottom.append(rrb.TensorView(origin="/" + entity(sid, "surfaces", s.outputs[0]),
                                         name=f"f_c surface ({s.outputs[0]})"))
        return rrb.Vertical(
            rrb.TimeSeriesView(origin="/" + entity(sid, "inputs"), name="inputs"),
            rrb.TimeSeriesView(origin="/" + entity(sid, "fc"), name="correction factors f_c"),
            rrb.TimeSeriesView(origin="/" + entity(sid, "outputs"), name="outputs"),
            rrb.Horizontal(*bottom),
            name=f"session {sid}",
        )

    def _blueprint(self):
        rrb = self._rrb
        return rrb.Blueprint(rrb.Tabs(*self._views.values()), rrb.TimePanel(timeline="step"), collapse_panels=False)

    def _event(self, sid: str, kind: str, detail: dict) -> None:
        rr = self._rr
        s = self._session(sid)
        self.rec.set_time("step", sequence=s.last_seq)
        self.rec.set_time("sim_time", duration=s.last_t)
        level = rr.TextLogLevel.WARN if kind in ("error", "out_of_box") else rr.TextLogLevel.INFO
        text = kind + (": " + ", ".join(f"{k}={v}" for k, v in detail.items()) if detail else "")
        self.rec.log(entity(sid, "events"), rr.TextLog(text, level=level))
        if kind == "reset":
            s.last_mask = 0
        elif kind == "close":
            self._report_skips()
            self._sessions.pop(sid, None)  # its tab and data stay; the stream keeps no state of it

    def _send_steps(self, pending: dict[str, list]) -> None:
        rr = self._rr
        from msgpack import unpackb

        for sid, items in pending.items():
            s = self._session(sid)
            ok = [it for it in items if it[6] is not None]
            for it in items:
                if it[6] is None:  # a refused request
                    try:
                        err = unpackb(it[3], raw=False)
                    except Exception:
                        err = {}
                    self.rec.set_time("step", sequence=int(it[5]))
                    self.rec.set_time("sim_time", duration=float(it[4]))
                    self.rec.log(entity(sid, "events"), rr.TextLog(
                        f"refused seq {it[5]}: {err.get('error')}: {err.get('message')}", level=rr.TextLogLevel.WARN))
            if not ok:
                continue
            seqs = np.array([it[5] for it in ok], dtype=np.int64)
            ts = np.array([it[4] for it in ok], dtype=np.float64)
            if s.inputs:
                rows = []
                for it in ok:
                    try:
                        req = unpackb(it[2], raw=False)
                        rows.append(list(req.get("conditions", [])) + list(req.get("q", [])))
                    except Exception:
                        rows.append([math.nan] * len(s.inputs))
                X = _matrix(rows, len(s.inputs))
            fc = np.array([it[6].fc for it in ok], dtype=np.float64)
            Q = np.array([it[6].outputs for it in ok], dtype=np.float64)
            index = [rr.TimeColumn("step", sequence=seqs), rr.TimeColumn("sim_time", duration=ts)]
            send_columns = self.rec.send_columns

            def send(path: str, values: np.ndarray) -> None:
                # one call per series group and batch: each call costs ~0.2 ms, rows are (B, k)
                send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))
                self._q.yield_if_keeping_up()

            if s.inputs:
                send(entity(sid, "inputs"), X)
            send(entity(sid, "fc"), fc)
            send(entity(sid, "outputs"), Q)
            s.last_seq, s.last_t = int(seqs[-1]), float(ts[-1])
            names_in = s.inputs
            for it in ok:
                mask = int(it[6].out_of_box)
                if mask != s.last_mask:
                    self.rec.set_time("step", sequence=int(it[5]))
                    self.rec.set_time("sim_time", duration=float(it[4]))
                    inside = [n for b, n in enumerate(names_in) if mask >> b & 1]
                    self.rec.log(entity(sid, "events"), rr.TextLog(
                        f"out_of_box: seq {it[5]}: " + (", ".join(inside) + " outside the sampled box" if mask
                                                         else "back inside the sampled box"),
                        level=rr.TextLogLevel.WARN if mask else rr.TextLogLevel.INFO))
                    s.last_mask = mask

    def _report_skips(self, final: bool = False) -> None:
        rr = self._rr
        for sid, n in list(self._skipped.items()):
            s = self._sessions.get(sid)
            if s is None:  # closed: its skips were reported at the close
                continue
            if n == s.skipped_shown:
                continue
            new = n - s.skipped_shown
            first = s.skipped_shown == 0
            s.skipped_shown = n
            try:
                self.rec.set_time("step", sequence=s.last_seq)
                self.rec.set_time("sim_time", duration=s.last_t)
                self.rec.log(entity(sid, "skipped"), rr.Scalars(float(n)))
                self.rec.log(entity(sid, "events"), rr.TextLog(
                    f"skipped: the live view fell behind and skipped {new} step(s) ({n} in all); the MCAP log has them",
                    level=rr.TextLogLevel.WARN))
            except Exception as e:
                log.warning("rerun: could not report skipped steps (%s)", e)
            if first or final or (n & (n - 1)) == 0:
                log.warning("rerun: live view of session %s skipped %d step(s) so far (queue of %d full)",
                            sid, n, self._q.maxsize)
        if final and self._q.stats.skipped:
            log.warning("rerun: the live view skipped %d step(s) in all: %s", self._q.stats.skipped,
                        ", ".join(f"{k}: {v}" for k, v in self._skipped.items()))


def _matrix(rows: Iterable[list], width: int) -> np.ndarray:
    out = np.full((len(rows), width), np.nan)  # type: ignore[arg-type]
    for i, r in enumerate(rows):
        k = min(width, len(r))
        out[i, :k] = r[:k]
    return out
