"""Preflight: what a build configuration asks of the machine, estimated before any full-order run.

``estimate(cfg)`` turns the typed configuration into the memory the build
will hold at its peak and the number of full-order runs it makes, as a list
of :class:`Part` s, each naming the option(s) that drive it (``step_response.
n_steps``, ``unsteady.n_runs`` ...). ``check(est)`` refuses a build whose
memory exceeds what this process can get (``MemAvailable`` of
``/proc/meminfo``, a cgroup's ``memory.max``, ``RLIMIT_AS``/``RLIMIT_DATA``),
or a stated bound (``aerorom build --max-memory SIZE``, ``--max-runs N``), with
one line naming the largest part; ``aerorom build --no-preflight`` skips it,
``--estimate`` prints the table and stops.

The estimate counts what the builder keeps (every run's result, the stacked
and trimmed step responses, the unsteady training histories and their
features), the largest transient on top (one full-order run inside the model
per worker, the Latin-hypercube's pairwise distances, one kriging fit per
worker: about ``n^2 (12 d + 40)`` bytes with smt's Cobyla, ``n^2 (40 d + 80)``
with the default L-BFGS-B) and a fixed 150 MiB for the interpreter and libraries. The
model's own memory per time step is measured on a short probe run (a few
hundred steps, milliseconds) for the in-process models shipped here; other
plugins (OpenFOAM runs in its own processes) count their inputs and outputs
only. It is an estimate meant to catch the orders of magnitude, not bytes:
within a factor of about two of a build's peak.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field
from typing import Any

from .config import BuildConfig, ConfigError

__all__ = ["Part", "Estimate", "PreflightError", "estimate", "check", "available_memory", "parse_size", "format_size"]

#: interpreter, numpy, scipy, smt and the project itself
BASE_BYTES = 150 * 2**20
#: one sample run's specification, cache key and result row, per source
RUN_BYTES = 1024
#: model kinds whose memory per step is measured by a probe run (in-process and cheap)
PROBED_MODELS = frozenset({"riccati", "piston-halfdiamond", "agard-wing", "agard-wing-segments"})
#: copies of the step responses a build holds: the runs' results, their stack, build_rom's offsets and trimmed copy
STEP_COPIES = 4
_PROBE_STEPS = (25, 125)
_PROBE_SECONDS = 0.1  # a model slower than this on the short probe is left unmeasured


class PreflightError(ConfigError):
    """A build the machine (or a stated bound) cannot take; the message names the option and the estimate."""


@dataclass(frozen=True)
class Part:
    """One contribution to a build's cost."""

    options: tuple[tuple[str, Any], ...]  # (option, value) pairs that drive it
    what: str
    detail: str = ""
    bytes: float = 0.0
    runs: int = 0
    held: bool = True  # kept until the build ends; else transient (only the largest one counts)
    disk: float = 0.0  # run-cache bytes

    @property
    def names(self) -> str:
        return ", ".join(f"{k}={_fmt_value(v)}" for k, v in self.options)


@dataclass
class Estimate:
    parts: list[Part]
    source: str = "<config>"
    base: float = BASE_BYTES
    notes: list[str] = field(default_factory=list)

    @property
    def memory(self) -> float:
        held = sum(p.bytes for p in self.parts if p.held)
        transient = max((p.bytes for p in self.parts if not p.held), default=0.0)
        return self.base + held + transient

    @property
    def runs(self) -> int:
        return sum(p.runs for p in self.parts)

    @property
    def disk(self) -> float:
        return sum(p.disk for p in self.parts)

    def largest(self, key: str = "bytes") -> Part:
        return max(self.parts, key=lambda p: getattr(p, key))

    def table(self) -> str:
        rows = [f"preflight estimate of {self.source}:",
                f"  {'memory':>10}  {'runs':>9}  {'cache':>10}  part"]
        for p in self.parts:
            kind = "" if p.held else " (transient)"
            rows.append(f"  {format_size(p.bytes):>10}  {p.runs:>9,}  {format_size(p.disk):>10}  "
                        f"{p.what}{kind}: {p.names}" + (f"; {p.detail}" if p.detail else ""))
        rows.append(f"  total: {format_size(self.memory)} of memory at the peak (with {format_size(self.base)} for the "
                    f"interpreter), {self.runs:,} full-order runs, {format_size(self.disk)} of run cache at most")
        rows.extend(f"  note: {n}" for n in self.notes)
        return "\n".join(rows)


# ---- sizes ---------------------------------------------------------------------------------------
_UNITS = {"": 1, "b": 1, "k": 2**10, "m": 2**20, "g": 2**30, "t": 2**40, "p": 2**50}


def parse_size(text: str) -> int:
    """``"8G"``, ``"512MiB"``, ``"1.5g"``, ``"1000000"`` -> bytes (binary multiples)."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][+-]?[0-9]+)?)\s*([kKmMgGtTpP]?)(?:i?[bB])?\s*", str(text))
    if not m:
        raise ValueError(f"expected a size such as 8G, 512M or 1000000 (bytes), got {text!r}")
    value = float(m.group(1)) * _UNITS[m.group(2).lower()]
    if not math.isfinite(value) or value <= 0:
        raise ValueError(f"a size must be a positive number, got {text!r}")
    return int(value)


def format_size(b: float) -> str:
    for unit, scale in (("EiB", 2**60), ("PiB", 2**50), ("TiB", 2**40), ("GiB", 2**30), ("MiB", 2**20), ("KiB", 2**10)):
        if b >= scale:
            v = b / scale
            return f"{v:.3g} {unit}" if v < 1e4 else f"{v:.2e} {unit}"
    return f"{b:.0f} B"


class _Text(str):
    """An option value shown as is (not quoted)."""


def _fmt_value(v: Any) -> str:
    if isinstance(v, _Text):
        return str(v)
    return repr(v) if isinstance(v, str) else str(v)


# ---- the machine ---------------------------------------------------------------------------------
def available_memory() -> tuple[float, str]:
    """Bytes this process can still allocate, and where the figure comes from (the smallest of the limits found)."""
    found: list[tuple[float, str]] = []
    meminfo = _read_kv("/proc/meminfo")
    if "MemAvailable" in meminfo:
        found.append((meminfo["MemAvailable"] * 1024.0, "MemAvailable in /proc/meminfo"))
    else:
        try:
            found.append((float(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")), "free physical pages"))
        except (ValueError, OSError, AttributeError):
            pass
    cg = _cgroup_headroom()
    if cg is not None:
        found.append((cg, "the cgroup's memory.max"))
    try:
        import resource

        status = _read_kv("/proc/self/status")
        for name, field_, used in (("RLIMIT_AS", "RLIMIT_AS", "VmSize"), ("RLIMIT_DATA", "RLIMIT_DATA", "VmData")):
            soft, _ = resource.getrlimit(getattr(resource, field_))
            if soft != resource.RLIM_INFINITY:
                found.append((max(float(soft) - status.get(used, 0) * 1024.0, 0.0), f"{name} ({format_size(soft)})"))
    except (ImportError, OSError, ValueError):
        pass
    if not found:
        return math.inf, "no limit found"
    return min(found)


def _read_kv(path: str) -> dict[str, int]:
    out: dict[str, int] = {}
    try:
        with open(path, encoding="ascii", errors="replace") as f:
            for line in f:
                key, _, rest = line.partition(":")
                parts = rest.split()
                if parts and parts[0].isdigit():
                    out[key.strip()] = int(parts[0])
    except OSError:
        pass
    return out


def _cgroup_headroom() -> float | None:
    try:
        with open("/proc/self/cgroup", encoding="ascii", errors="replace") as f:
            rel = next((ln.strip().split(":", 2)[2] for ln in f if ln.startswith("0::")), None)
        if rel is None:
            return None
        base = os.path.join("/sys/fs/cgroup", rel.lstrip("/"))
        with open(os.path.join(base, "memory.max")) as f:
            limit = f.read().strip()
        if limit == "max":
            return None
        with open(os.path.join(base, "memory.current")) as f:
            current = int(f.read().strip())
        return max(float(limit) - current, 0.0)
    except (OSError, ValueError, IndexError):
        return None


# ---- kriging and sampling costs --------------------------------------------------------------------
#: peak bytes of one kriging fit per n^2, as (a, b) in a d + b, measured with tracemalloc on n = 200-800 points
KRIGING_PER_N2 = {"Cobyla": (12, 40), "TNC": (25, 40), "L-BFGS-B": (40, 80)}


def kriging_bytes(n: float, d: int, hyper_opt: str) -> float:
    """Peak memory of one kriging fit on ``n`` points in ``d`` dimensions (pairwise distances, R, its factor and,
    for the gradient optimizers, the likelihood gradient's per-dimension matrices); unknown optimizers count as
    the dearest."""
    a, b = KRIGING_PER_N2.get(hyper_opt, max(KRIGING_PER_N2.values()))
    return float(n) * float(n) * (a * d + b)


def lhs_bytes(n: float, d: int, criterion: str) -> float:
    """smt's LHS: pairwise distances of the ``n`` points for the distance criteria, else the points themselves."""
    if criterion in ("maximin", "centermaximin", "ese"):
        return 8.0 * n * (n - 1) / 2 * 2 + 8.0 * n * d * 4
    return 8.0 * n * d * 4


def probe_bytes_per_step(model, conditions: dict[str, float]) -> float | None:
    """The model's memory per time step of a run, from two short step runs under ``tracemalloc``; None if unknown."""
    import time
    import tracemalloc

    if model.kind not in PROBED_MODELS or tracemalloc.is_tracing():
        return None
    peaks = []
    try:
        model.step_response(conditions, 0, 1.0, 2)  # first-call setup (imports, caches) outside the measurement
        for n in _PROBE_STEPS:
            t0 = time.perf_counter()
            tracemalloc.start()
            try:
                model.step_response(conditions, 0, 1.0, n)
                peaks.append(tracemalloc.get_traced_memory()[1])
            finally:
                tracemalloc.stop()
            if time.perf_counter() - t0 > _PROBE_SECONDS:
                return None
    except Exception:  # noqa: BLE001 - a bad setting the build itself will report; the estimate falls back
        return None
    return max((peaks[1] - peaks[0]) / (_PROBE_STEPS[1] - _PROBE_STEPS[0]), 0.0)


# ---- the estimate ------------------------------------------------------------------------------------
def estimate(cfg: BuildConfig, *, campaign_in: bool = False, probe: bool = True) -> Estimate:
    """Memory and full-order runs of building ``cfg`` (``campaign_in``: the campaign comes from files)."""
    from ..fom import create_model

    model = create_model(cfg.fom)
    info = model.info
    nc, m, p = len(info.conditions), len(info.modes), len(info.outputs)
    sr, smp, kr, b, un = cfg["step_response"], cfg["sampling"], cfg["kriging"], cfg["build"], cfg["unsteady"]
    machs = [float(v) for v in sr["machs"]] if nc else [0.0]
    S = len(machs)
    signs = len(sr["signs"])
    workers = max(int(b["workers"]), 1)
    remote = bool(b["executor"])
    conds = [((info.conditions[0], ms),) if nc else () for ms in machs]
    io_step = 8.0 * (m + p + nc) * 3  # inputs, outputs and conditions of a run, with a copy each
    est = Estimate(parts=[], source=cfg.source)
    per_step = probe_bytes_per_step(model, dict(conds[0])) if probe else None
    if per_step is None:
        est.notes.append(f"model '{model.kind}': memory per step not measured; counting its inputs and outputs only")
        per_step = io_step
    else:
        per_step = max(per_step, io_step)

    def model_run(n_steps: float, runs: int, options, what: str) -> None:
        """The transient memory of running ``runs`` runs of ``n_steps`` steps, ``workers`` at a time, here."""
        if remote or runs == 0:
            return
        est.parts.append(Part(options, what, f"{min(workers, runs)} at a time x {n_steps:,.0f} steps x "
                              f"{format_size(per_step)}/step", per_step * n_steps * min(workers, runs), held=False))

    hyper = str(kr["hyper_opt"])
    sources = 2 if cfg.simplified is not None else 1
    if not campaign_in:
        # step responses
        n_of = [int(sr["n_steps"]) or int(model.settle_steps(dict(c))) for c in conds]
        n_max = max(n_of)
        runs = S * m * signs
        steps_total = sum(n_of) * m * signs
        opt = (("step_response.n_steps", sr["n_steps"] if sr["n_steps"] else _Text(f"0 (the model's {n_max:,})")),)
        est.parts.append(Part(opt, "step-response histories",
                              f"{runs} runs ({S} Mach x {m} modes x {signs} signs) x {n_max:,} steps x {p} outputs, "
                              f"{STEP_COPIES} copies", 8.0 * p * STEP_COPIES * S * m * signs * n_max, runs,
                              disk=8.0 * p * steps_total))
        model_run(n_max, runs, opt, "a step-response run inside the model")
        # Q0 grid
        if nc:
            grid = {float(v) for v in cfg["q0"]["machs"]} or set(range(int(cfg["q0"]["num"])))
            n_q0 = len(grid) + S
            q0_opt = (("q0.machs", len(cfg["q0"]["machs"])),) if cfg["q0"]["machs"] else (("q0.num", cfg["q0"]["num"]),)
        else:
            n_q0, q0_opt = 1, (("q0.num", 1),)
        ramp = smp["method"] == "ramp"
        n_hold = int(smp["ramp_steps"]) + max(int(model.settle_steps(dict(conds[0]))), 10)
        # correction-factor samples
        d = nc + m
        if smp["adaptive"]:
            n = int(smp["budget"])
            s_opt: tuple[tuple[str, Any], ...] = (("sampling.budget", smp["budget"]),)
            cand = int(smp["candidates"]) + 2 ** min(d, 20)
            est.parts.append(Part((("sampling.candidates", smp["candidates"]), ("sampling.budget", smp["budget"])),
                                  "adaptive sampling's variance search",
                                  f"{cand:,} candidates x {n:,} points", 8.0 * cand * n * (d + 3), held=False))
            oracle_runs = n if smp["oracle"] == "simplified" else 0
        else:
            n = int(smp["n_lhs"]) + (int(smp["n_zero"]) if nc else min(int(smp["n_zero"]), 1))
            s_opt = (("sampling.n_lhs", smp["n_lhs"]),)
            oracle_runs = 0
        n_base = (n_q0 + n + S * m * signs) if cfg.simplified is not None else 0
        sample_runs = n_q0 + n * sources + n_base + oracle_runs
        est.parts.append(Part(s_opt + q0_opt, "correction-factor sample and Q0 runs",
                              f"{n:,} points x {sources} model(s), Q0 grid {n_q0}", RUN_BYTES * sample_runs,
                              sample_runs, disk=(8.0 * p + 128) * sample_runs))
        if ramp:
            model_run(n_hold, sample_runs, (("sampling.ramp_steps", smp["ramp_steps"]),), "a ramp-and-hold run")
        n_lhs = int(smp["n_lhs"])
        if n_lhs > 0:
            est.parts.append(Part((("sampling.n_lhs", smp["n_lhs"]), ("sampling.criterion", smp["criterion"])),
                                  "Latin-hypercube design", f"{n_lhs:,} points in {d} dimensions",
                                  lhs_bytes(n_lhs, d, smp["criterion"]), held=False))
        # kriging surfaces: one fit per source, step Mach and Mach region, `workers` at a time
        n_r = n * _largest_region_share(cfg, info)
        jobs = sources * S * _regions(cfg, info)
        est.parts.append(Part(s_opt + (("kriging.hyper_opt", hyper),), "correction-factor kriging fits",
                              f"{min(workers, jobs)} at a time of {jobs}, up to {n_r:,.0f} points in {d} dimensions",
                              kriging_bytes(n_r, d, hyper) * min(workers, jobs), held=False))
    if un["scheme"] == "augmented":
        _unsteady_parts(est, cfg, info, S, workers, model_run)
    return est


def _regions(cfg: BuildConfig, info) -> int:
    if not info.conditions:
        return 1
    lo, hi = cfg.box[info.conditions[0]]
    return 1 + sum(1 for e in cfg["kriging"]["region_edges"] if lo < float(e) < hi)


def _largest_region_share(cfg: BuildConfig, info) -> float:
    """The largest fraction of the sampling points one Mach region gets (points spread evenly over Mach)."""
    if not info.conditions:
        return 1.0
    lo, hi = cfg.box[info.conditions[0]]
    if not hi > lo:
        return 1.0
    edges = [lo, *sorted(float(e) for e in cfg["kriging"]["region_edges"] if lo < float(e) < hi), hi]
    return min(1.0, max(b - a for a, b in zip(edges, edges[1:])) / (hi - lo) * 1.2)  # 20% margin


def _unsteady_parts(est: Estimate, cfg: BuildConfig, info, S: int, workers: int, model_run) -> None:
    un = cfg["unsteady"]
    nc, m, p = len(info.conditions), len(info.modes), len(info.outputs)
    s_in = 0
    if nc:
        lo, hi = cfg.box[info.conditions[0]]
        s_in = sum(1 for ms in cfg["step_response"]["machs"] if lo <= float(ms) <= hi)
    cases = int(un["n_runs"]) + int(un["anchor_runs"]) * s_in
    checks = (int(un["check_runs"]) + int(un["check_anchor_runs"]) * s_in) if un["select"] else 0
    srcs = sum(1 for s in un["sources"] if s == "fom" or (s == "simplified" and cfg.simplified is not None))
    N = int(un["n_steps"])
    runs = cases * srcs + checks
    opts = (("unsteady.n_runs", un["n_runs"]), ("unsteady.n_steps", un["n_steps"]))
    if s_in and un["anchor_runs"]:
        opts += (("unsteady.anchor_runs", un["anchor_runs"]),)
    est.parts.append(Part(opts, "unsteady training and check histories",
                          f"{runs:,} runs x {N:,} steps x {p} outputs", 8.0 * p * N * runs, runs,
                          disk=8.0 * p * N * runs))
    d_z = nc + m + len(un["extra_inputs"]) * m
    # per source: every step of every case, for each step Mach (anchor cases in up to two regions)
    rows = cases * N * S * (1.0 + (int(un["anchor_runs"]) * s_in / max(cases, 1)))
    est.parts.append(Part(opts, "unsteady training features", f"{rows:,.0f} rows x ({d_z} inputs + {p} targets)",
                          8.0 * rows * (d_z + p + 1) * srcs))
    est.parts.append(Part(opts, "one residual surface's candidates (standardised copy, distances)",
                          f"{cases * N:,} rows x {d_z} inputs", 8.0 * cases * N * (3 * d_z + p + 2), held=False))
    model_run(N, runs, opts[1:2], "a training run inside the model")
    pts = int(un["n_points"])
    jobs = srcs * S * 2
    est.parts.append(Part((("unsteady.n_points", un["n_points"]),), "residual kriging fits",
                          f"{min(workers, jobs)} at a time, {pts:,} points in {d_z} dimensions",
                          kriging_bytes(pts, d_z, "L-BFGS-B") * min(workers, jobs), held=False))


# ---- the check ---------------------------------------------------------------------------------------
def check(est: Estimate, *, max_memory: float | None = None, max_runs: int | None = None) -> None:
    """Refuse (:class:`PreflightError`, one line) a build over ``max_memory`` (default: what this process can
    get) or over ``max_runs`` full-order runs (default: no bound)."""
    if max_memory is None:
        limit, where = available_memory()
        bound = f"the {format_size(limit)} available ({where})"
    else:
        limit, bound = float(max_memory), f"--max-memory {format_size(max_memory)}"
    need = est.memory
    if need > limit:
        top = est.largest("bytes")
        if top.bytes < est.base:
            why = f"most of it is the {format_size(est.base)} the interpreter and its libraries take;"
        else:
            why = (f"the largest part comes from {top.names}: {top.what}, {format_size(top.bytes)} ({top.detail}); "
                   "lower it, or")
        raise PreflightError(
            f"preflight: this build needs about {format_size(need)} of memory, more than {bound}; {why} pass "
            "--max-memory SIZE or --no-preflight to build anyway (aerorom build --estimate shows every part)"
        )
    if max_runs is not None and est.runs > max_runs:
        top = est.largest("runs")
        raise PreflightError(
            f"preflight: this build makes about {est.runs:,} full-order runs, more than --max-runs {max_runs:,}; "
            f"the most come from {top.names}: {top.what}, {top.runs:,} runs; lower it, or raise --max-runs "
            "(or pass --no-preflight)"
        )
