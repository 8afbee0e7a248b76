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

* ``inputs/{group}``: conditions (``inputs/conditions``) and modal inputs
  (``inputs/modes``), one series each, named after them; a kind whose
  members differ in scale (sampled box) by more than :data:`SCALE_RATIO`
  is split (``inputs/modes_2``, ...);
* ``fc``: the blended correction factor ``f_c``, one series per output, and
  ``fc_ppm``: the same as its deviation from 1 in parts per million (what
  the view plots: ``f_c`` is 1 to within ~1e-5);
* ``outputs``: the outputs ``Q``, one series per output, and
  ``outputs/{group}``: the same values grouped by scale for the view
  (:func:`output_groups`: by name family, ``gaf1..gaf3``, then by the
  magnitude the ROM's ``Q0`` and step responses give each output);
* ``events``: open, close, reset, refused requests, out-of-box changes and
  skipped steps, as a text log;
* ``surfaces/{output}``: once per session, the ROM's correction-factor
  surfaces as a tensor ``(mode, amplitude, mach)``: ``f_c`` on a grid over
  the blend condition and each mode's amplitude across the sampled box, the
  other modes at 0, blended over step-response Machs as the session's
  options blend them (:func:`fc_surfaces`);

and a blueprint with one tab per session (the 16 most recently opened),
titled by ROM, options and start time: a view each for the conditions, the
modes, ``f_c - 1`` in ppm and each output group (the whole run in view;
each series in the colour :func:`series_colors` gives its name, the same
in every session; no legends over the data: each title names its series;
a y range where the viewer's power-of-ten ticks would label "0" alone, see
:func:`view_y_ranges`), the event log, and one tensor view
per output's surface (a value range set; the amplitude ranges in the
dimension names).

**Few, large chunks.** Steps are buffered per session and sent as one
``send_columns`` call per entity when ``chunk_rows`` steps have gathered or
the oldest is ``chunk_secs`` old (default 1 s: the live view's latency), and
at a reset, a close and :meth:`RerunStreamer.flush`. (The SDK's micro-batcher,
``RERUN_FLUSH_*``, does not merge ``send_columns`` calls: each call is a
chunk.) 800 steps at 100 steps/s made 229-237 chunks per series before, 9-10
now.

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
import re
import threading
import time
import uuid
import zlib
from dataclasses import dataclass
from typing import Any, Iterable, Mapping, Sequence

import numpy as np

from .interface import plain_info
from .worker import Backlog

__all__ = ["RerunStreamer", "RerunTarget", "parse_target", "fc_surfaces", "DEFAULT_PORT", "entity", "output_groups",
           "series_colors", "output_scales", "PALETTE", "SCALE_RATIO", "labelled_range", "view_y_ranges"]

log = logging.getLogger("aerorom.telemetry")

DEFAULT_PORT = 9876
#: tabs in the blueprint: the most recently opened sessions
MAX_TABS = 16
_LOOPBACK = ("127.0.0.1", "localhost", "[::1]", "::1")
#: series in one view differ in scale by at most this factor (else the small ones read as flat lines)
SCALE_RATIO = 10.0
#: the fixed palette series colours are drawn from (mid luminance: readable on the light and the dark theme)
PALETTE = (
    (52, 152, 219), (230, 126, 34), (39, 174, 96), (231, 76, 60), (155, 89, 182), (23, 190, 207),
    (212, 172, 13), (233, 30, 99), (127, 140, 141), (141, 110, 99), (120, 144, 40), (52, 73, 210),
)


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


def series_colors(names: Sequence[str]) -> dict[str, tuple[int, int, int]]:
    """A colour per name from :data:`PALETTE`: keyed by the name (crc32), collisions moved to the next free one.

    The same names get the same colours in every session; names in one call
    get distinct colours while the palette lasts. Names are placed in sorted
    order, so the result does not depend on the order they are given in.
    """
    out: dict[str, tuple[int, int, int]] = {}
    used: set[int] = set()
    k = len(PALETTE)
    for name in sorted(set(names)):
        i = zlib.crc32(name.encode()) % k
        if len(used) < k:
            while i in used:
                i = (i + 1) % k
        used.add(i)
        out[name] = PALETTE[i]
    return out


def output_scales(rom) -> np.ndarray | None:
    """Per output, the magnitude the ROM gives it: ``max |Q0|`` plus each mode's peak unit-step response times
    the mode's largest amplitude in the box (a linear estimate of the output's range); None without a ROM."""
    if rom is None:
        return None
    try:
        nc = len(rom.conditions)
        amp = np.maximum(np.abs(rom.box_lo[nc:]), np.abs(rom.box_hi[nc:]))  # (m,)
        step = np.maximum(np.abs(rom.step_plus), np.abs(rom.step_minus)).max(axis=(0, 2))  # peak per (mode, output)
        return np.abs(rom.q0_values).max(axis=0) + (amp[:, None] * step).sum(axis=0)
    except Exception:
        return None


def labelled_range(lo: float, hi: float, *, always: bool = True) -> tuple[float, float] | None:
    """A y range over ``[lo, hi]`` on which the viewer labels at least 3 ticks, or None (``always=False``) when
    ``[lo, hi]`` padded by 5 % already gets them.

    The viewer (egui_plot) puts its grid and labels at multiples of powers of ten only, and labels a level
    only when its lines are at least ~20 px apart: a range of 1 to ~2.5 times a power of ten ``g`` (e.g.
    -66..66 with ``g`` = 100) holds one multiple of ``g`` (0) and its ``g/10`` lines are too dense to label,
    so the axis reads "0" alone. Such a range is widened outward to multiples of ``g`` (-60..60 to
    -100..100), plus 4 % so the end ticks are inside; others are the padded ``[lo, hi]``.
    """
    lo, hi = float(min(lo, hi)), float(max(lo, hi))
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return None
    span = hi - lo or max(abs(hi), 1e-12)
    a, b = lo - 0.05 * span, hi + 0.05 * span
    g = 10.0 ** math.floor(math.log10(b - a))
    if math.floor(b / g) - math.ceil(a / g) + 1 >= 3:
        return (a, b) if always else None
    a, b = math.floor(lo / g) * g, math.ceil(hi / g) * g
    pad = 0.04 * (b - a)
    return (a - pad, b + pad)


def view_y_ranges(rom, in_groups, out_groups) -> dict[tuple[str, str], tuple[float, float]]:
    """The explicit y ranges of the time-series views, ``{("inputs" | "outputs", key): (lo, hi)}``.

    Modes: the ROM's sampled box of the group's modes (:func:`labelled_range`): the view does not rescale
    as the run goes, and excursions outside the box show as such. Outputs: only where the magnitudes the ROM
    gives the group (``Q0`` plus the step responses at the box's amplitudes, :func:`output_scales`) would
    leave the axis with fewer than 3 labelled ticks; other views follow their data.
    """
    out: dict[tuple[str, str], tuple[float, float]] = {}
    if rom is None:
        return out
    try:
        lo, hi = np.asarray(rom.box_lo, float), np.asarray(rom.box_hi, float)
        nc = len(rom.conditions)
        for key, cols, _ in in_groups:
            if cols and min(cols) >= nc:  # a modes group
                r = labelled_range(float(lo[cols].min()), float(hi[cols].max()))
                if r is not None:
                    out[("inputs", key)] = r
        scales = output_scales(rom)
        if scales is not None:
            q0 = np.asarray(rom.q0_values, float)
            dev = scales - np.abs(q0).max(axis=0)
            pos = {n: i for i, n in enumerate(rom.outputs)}
            for key, names in out_groups:
                idx = [pos[n] for n in names if n in pos]
                if not idx:
                    continue
                r = labelled_range(float((q0[:, idx].min(axis=0) - dev[idx]).min()),
                                   float((q0[:, idx].max(axis=0) + dev[idx]).max()), always=False)
                if r is not None:
                    out[("outputs", key)] = r
    except Exception as e:
        log.warning("rerun: no explicit y ranges (%s)", e)
    return out


def _stem(name: str) -> str:
    return re.sub(r"[\W_]*\d+$", "", name)


def _by_scale(names: list[str], scales: Mapping[str, float] | None) -> list[list[str]]:
    """Split ``names`` (order kept within a part) where scales differ by more than :data:`SCALE_RATIO`."""
    if not scales or len(names) < 2:
        return [list(names)]
    order = sorted(names, key=lambda n: -abs(scales.get(n, 0.0)))
    parts: list[list[str]] = []
    top = None
    for n in order:
        v = abs(scales.get(n, 0.0)) or 1e-300
        if top is None or top / v > SCALE_RATIO:
            parts.append([])
            top = v
        parts[-1].append(n)
    return [[n for n in names if n in part] for part in parts]


def output_groups(names: Sequence[str], scales: Sequence[float] | Mapping[str, float] | None = None
                  ) -> list[tuple[str, list[str]]]:
    """``[(key, names)]``: outputs that share a view, for any ROM's names.

    First by name family: names that differ only in a trailing number
    (``gaf1, gaf2, gaf3``) form one family (key ``gaf``); the other names form
    one family together (aerodynamic coefficients ``cl, cd, cm``). Then each
    family is split where the outputs' scales (:func:`output_scales`) differ
    by more than :data:`SCALE_RATIO`, so no series is dwarfed in its view.
    Keys are unique and usable in entity paths.
    """
    names = list(names)
    if scales is not None and not isinstance(scales, Mapping):
        scales = dict(zip(names, (float(x) for x in scales)))
    stems: dict[str, list[str]] = {}
    for n in names:
        stems.setdefault(_stem(n) or n, []).append(n)
    families: list[tuple[str, list[str]]] = []
    rest: list[str] = []
    for stem, members in stems.items():
        if len(members) > 1 and any(m != stem for m in members):
            families.append((stem, members))
        else:
            rest.extend(members)
    if rest:
        families.insert(0, ("", [n for n in names if n in rest]))
    out: list[tuple[str, list[str]]] = []
    seen: set[str] = set()
    for stem, members in families:
        for part in _by_scale(members, scales):
            key = _key(stem if stem and len(part) > 1 else "_".join(part))
            base, i = key, 2
            while key in seen:
                key, i = f"{base}_{i}", i + 1
            seen.add(key)
            out.append((key, part))
    return out


def _key(text: str) -> str:
    k = re.sub(r"[^A-Za-z0-9_-]+", "_", text).strip("_")[:64]
    return k or "group"


def _input_groups(info: Mapping[str, Any], rom) -> list[tuple[str, list[int], list[str]]]:
    """``[(key, column indices into inputs, names)]``: conditions apart from modes, each split by box scale."""
    conds, modes = list(info.get("conditions", [])), list(info.get("modes", []))
    scales = None
    if rom is not None:
        try:
            lo, hi = np.asarray(rom.box_lo, float), np.asarray(rom.box_hi, float)
            scales = dict(zip(conds + modes, np.maximum(np.abs(lo), np.abs(hi)).tolist()))
        except Exception:
            scales = None
    out = []
    for kind, names, off in (("conditions", conds, 0), ("modes", modes, len(conds))):
        for i, part in enumerate(_by_scale(names, scales) if names else []):
            key = kind if i == 0 else f"{kind}_{i + 1}"
            out.append((key, [off + names.index(n) for n in part], part))
    return out


def _short_hash(h: Any) -> str:
    text = str(h or "")
    algo, _, digest = text.rpartition(":")
    return f"{algo + ':' if algo else ''}{digest[:12]}" if digest else "-"


class _Session:
    __slots__ = ("sid", "inputs", "outputs", "last_seq", "last_t", "last_mask", "skipped_shown", "surfaces", "info",
                 "in_groups", "out_groups", "colors", "title", "buf", "buf_rows", "buf_since", "y_ranges")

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
        self.in_groups: list = []
        self.out_groups: list = []
        self.colors: dict = {}
        self.y_ranges: dict = {}  # ("inputs" | "outputs", group key) -> (lo, hi) of the view's y axis
        self.title = f"session {sid}"
        self.buf: list = []  # (seqs, ts, X or None, fc, Q) per handled batch, not yet sent
        self.buf_rows = 0
        self.buf_since = 0.0


class RerunStreamer:
    """Stream sessions to Rerun targets (see the module docstring); ``policy="block"`` never skips."""

    def __init__(self, targets: str | Sequence[str], *, app_id: str = "aerorom", recording_id: str | None = None,
                 queue_size: int = 4096, policy: str = "skip", surfaces: bool = True, grid: int = 33,
                 server_memory_limit: str = "256MiB", tick: float = 0.05, flush_timeout: float = 3.0,
                 chunk_rows: int = 4096, chunk_secs: float = 1.0):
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
        self.chunk_rows = max(1, int(chunk_rows))
        self.chunk_secs = float(chunk_secs)
        self._send_lock = threading.Lock()  # the sender thread and flush()/close() both send buffered steps
        self._q = Backlog("rerun-stream", self._handle, maxsize=queue_size, policy=policy, tick=tick, batch=2048,
                          idle=self._send_due)
        for t in self.targets:
            log.info("rerun: streaming to %s", t)

    # -- the Recorder interface ----------------------------------------------------------------
    def session_opened(self, sid: str, info: Mapping[str, Any]) -> None:
        self._q.put(("open", sid, {**dict(info), "_opened_at": time.time()}), essential=True)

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
        self._send_buffered(everything=True)
        self._report_skips(final=True)
        try:
            self.rec.flush(timeout_sec=self.flush_timeout)
        except Exception as e:  # a viewer that went away
            log.warning("rerun: flushing to the viewer failed (%s)", e)
        self.rec.disconnect()

    def flush(self, timeout: float = 30.0) -> bool:
        """Send everything queued so far to the sinks (bounded wait)."""
        ok = self._q.wait_empty(timeout)
        self._send_buffered(everything=True)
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
        self._send_buffered()
        self._report_skips()

    def _session(self, sid: str) -> _Session:
        s = self._sessions.get(sid)
        if s is None:
            s = self._sessions[sid] = _Session(sid, {})
        return s

    def _open(self, sid: str, info: dict) -> None:
        rr = self._rr
        rom = info.get("rom")
        opened_at = info.pop("_opened_at", None)
        plain = plain_info(info)
        old = self._sessions.get(sid)
        if old is not None:
            self._send_session(old)
        s = self._sessions[sid] = _Session(sid, plain)
        opts = plain.get("options", {})
        scales = output_scales(rom)
        s.in_groups = _input_groups(plain, rom)
        s.out_groups = output_groups(s.outputs, scales)
        s.colors = series_colors(s.inputs + s.outputs)
        s.y_ranges = view_y_ranges(rom, s.in_groups, s.out_groups)
        when = time.strftime("%H:%M:%S", time.localtime(opened_at if opened_at is not None else time.time()))
        s.title = f"{plain.get('rom_name') or plain.get('rom_id') or 'ROM'} | {_options_text(opts, short=True)} | {when}"

        def lines(names, suffix=""):
            return rr.SeriesLines(names=[n + suffix for n in names], colors=[s.colors[n] for n in names])

        static = [(entity(sid, "fc"), lines(s.outputs, " f_c")), (entity(sid, "outputs"), lines(s.outputs)),
                  (entity(sid, "fc_ppm"), lines(s.outputs))]
        static += [(entity(sid, "inputs", key), lines(names)) for key, _, names in s.in_groups]
        static += [(entity(sid, "outputs", key), lines(names)) for key, names in s.out_groups]
        for path, arch in static:
            if s.outputs or "/inputs/" in path:
                self.rec.log(path, arch, static=True)
        self.rec.set_time("step", sequence=0)
        self.rec.set_time("sim_time", duration=0.0)
        self.rec.log(entity(sid, "events"), rr.TextLog(
            f"open: {_options_text(opts)}; ROM {plain.get('rom_id')} ({_short_hash(plain.get('content_hash'))})",
            level=rr.TextLogLevel.INFO))
        if self.surfaces and rom is not None:
            try:
                surf = fc_surfaces(rom, opts, self.grid)
            except Exception as e:
                log.warning("rerun: f_c surfaces of session %s not shown (%s)", sid, e)
                surf = None
            if surf is not None:
                s.surfaces = True
                machs, amps = surf["machs"], surf["amplitudes"]
                mach_name = rom.blend_condition or "-"
                rng = f"{mach_name} {machs[0]:g}..{machs[-1]:g}" if np.isfinite(machs[0]) else "-"
                dims = [f"mode {'/'.join(rom.modes)}",
                        "amplitude " + ", ".join(f"{q} {a[0]:g}..{a[-1]:g}" for q, a in zip(rom.modes, amps)), rng]
                for k, out in enumerate(s.outputs):
                    vals = surf["fc"][k]
                    dev = float(np.nanmax(np.abs(vals - 1.0))) if np.isfinite(vals).any() else 0.0
                    dev = dev if dev > 0 else 1e-9  # centred on 1: equal colours mean equal f_c in every surface
                    self.rec.log(entity(sid, "surfaces", out),
                                 rr.Tensor(vals, dim_names=dims, value_range=(1.0 - dev, 1.0 + dev)), static=True)
        self._views[sid] = self._session_view(s)
        while len(self._views) > MAX_TABS:  # the most recent sessions; older ones stay in the entity tree
            del self._views[next(iter(self._views))]
        self.rec.send_blueprint(self._blueprint(), make_active=True, make_default=True)

    def _session_view(self, s: _Session):
        rrb = self._rrb
        sid = s.sid
        whole_run = [rrb.VisibleTimeRange(tl, start=rrb.TimeRangeBoundary.infinite(), end=rrb.TimeRangeBoundary.infinite())
                     for tl in ("step", "sim_time")]

        # every title names its series (in the order the lines are coloured): no legend over the latest data
        legend = rrb.PlotLegend(corner=rrb.Corner2D.RightTop, visible=False)

        def plot(path: str, name: str, y_range=None):
            axis = rrb.ScalarAxis(range=y_range, zoom_lock=False) if y_range is not None else None
            return rrb.TimeSeriesView(origin="/" + path, name=name, plot_legend=legend, time_ranges=whole_run,
                                      axis_y=axis)

        inputs = [plot(entity(sid, "inputs", key), f"{key.replace('_', ' ')}: {', '.join(names)}",
                       s.y_ranges.get(("inputs", key)))
                  for key, _, names in s.in_groups]
        if s.outputs:
            inputs.append(plot(entity(sid, "fc_ppm"), "f_c - 1 (ppm): " + ", ".join(s.outputs)))
        outputs = [plot(entity(sid, "outputs", key), "outputs: " + ", ".join(names),
                        s.y_ranges.get(("outputs", key))) for key, names in s.out_groups]
        from rerun.blueprint.encodings import TextLogColumn

        columns = rrb.TextLogColumns(text_log_columns=[TextLogColumn("LogLevel"), TextLogColumn("Body"),
                                                       TextLogColumn("EntityPath", visible=False)])
        bottom = [rrb.TextLogView(origin="/" + entity(sid, "events"), name="events", columns=columns)]
        if s.surfaces and s.outputs:
            bottom.append(rrb.Tabs(*[rrb.TensorView(origin="/" + entity(sid, "surfaces", out), name=f"f_c surface {out}")
                                     for out in s.outputs], name="f_c surfaces"))
        cols = [rrb.Vertical(*part, name=what) for part, what in ((inputs, "inputs and f_c"), (outputs, "outputs"))
                if part]
        cols.append(rrb.Vertical(*bottom, row_shares=[1, 2][:len(bottom)], name="events and surfaces"))
        return rrb.Horizontal(*cols, column_shares=[3, 3, 2][-len(cols):], name=s.title)

    def _blueprint(self):
        rrb = self._rrb
        # the side panels collapsed: the plots get the room (the panels open with a click)
        return rrb.Blueprint(rrb.Tabs(*self._views.values()), rrb.BlueprintPanel(state="collapsed"),
                             rrb.SelectionPanel(state="collapsed"), rrb.TimePanel(timeline="step", state="collapsed"),
                             collapse_panels=False)

    def _event(self, sid: str, kind: str, detail: dict) -> None:
        rr = self._rr
        s = self._session(sid)
        self.rec.set_time("step", sequence=s.last_seq)
        self.rec.set_time("sim_time", duration=s.last_t)
        level = rr.TextLogLevel.WARN if kind in ("error", "out_of_box") else rr.TextLogLevel.INFO
        text = kind + (": " + ", ".join(f"{k}={v}" for k, v in detail.items()) if detail else "")
        self.rec.log(entity(sid, "events"), rr.TextLog(text, level=level))
        if kind in ("reset", "close"):
            self._send_session(s)  # a reset restarts seq: keep each chunk's steps sorted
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
            with self._send_lock:
                if not s.buf:
                    s.buf_since = time.monotonic()
                s.buf.append((seqs, ts, X if s.inputs else None, fc, Q))
                s.buf_rows += len(seqs)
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

    def _send_due(self) -> None:
        self._send_buffered()

    def _send_buffered(self, everything: bool = False) -> None:
        """Send the sessions' buffered steps that are due (``chunk_rows`` of them, or ``chunk_secs`` old)."""
        now = time.monotonic()
        for s in list(self._sessions.values()):
            if s.buf and (everything or s.buf_rows >= self.chunk_rows or now - s.buf_since >= self.chunk_secs):
                self._send_session(s)

    def _send_session(self, s: _Session) -> None:
        """One ``send_columns`` call per entity for all of the session's buffered steps (one chunk each)."""
        rr = self._rr
        with self._send_lock:
            buf, s.buf, s.buf_rows = s.buf, [], 0
            if not buf:
                return
            seqs = np.concatenate([b[0] for b in buf])
            ts = np.concatenate([b[1] for b in buf])
            fc = np.concatenate([b[3] for b in buf])
            Q = np.concatenate([b[4] for b in buf])
            X = np.concatenate([b[2] for b in buf]) if buf[0][2] is not None else None
            sid = s.sid
            index = [rr.TimeColumn("step", sequence=seqs), rr.TimeColumn("sim_time", duration=ts)]

            def send(path: str, values: np.ndarray) -> None:
                self.rec.send_columns(path, indexes=index, columns=rr.Scalars.columns(scalars=values))
                self._q.yield_if_keeping_up()

            if X is not None:
                for key, cols, _ in s.in_groups:
                    send(entity(sid, "inputs", key), X[:, cols])
            send(entity(sid, "fc"), fc)
            send(entity(sid, "outputs"), Q)
            if s.outputs:
                with np.errstate(invalid="ignore"):
                    send(entity(sid, "fc_ppm"), (fc - 1.0) * 1e6)
                pos = {n: i for i, n in enumerate(s.outputs)}
                for key, names in s.out_groups:
                    send(entity(sid, "outputs", key), Q[:, [pos[n] for n in names]])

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


def _options_text(opts: Mapping[str, Any], short: bool = False) -> str:
    """``corrected, blend=1, out_of_box=clamp, ...`` (the variant first); ``short``: the variant and blend only."""
    o = dict(opts)
    head = [str(o.pop("variant"))] if "variant" in o else []
    if short:
        return " ".join(head + ([f"blend {o['blend']}"] if "blend" in o else [])) or "-"
    return ", ".join(head + [f"{k}={v}" for k, v in o.items()]) or "-"


def _matrix(rows: Iterable[list], width: int) -> np.ndarray:
    out = np.full((len(rows), width), np.nan)  # type: ignore[arg-type]
    for i, r in enumerate(rows):
        k = min(width, len(r))
        out[i, :k] = r[:k]
    return out
