"""The online evaluator: one run of a ROM, one time step at a time (seed app. A, "ROM Simulation").

Per step ``n``, with flight conditions ``c`` (Mach) and modal inputs ``q``:

1. ``y_conv[s]``: sign-aware convolution of the modal step responses for every
   step-response Mach ``s`` (eq. 2.6; all kept alive so Mach may change);
2. ``f_c[s]``: the correction factor off the kriging surfaces at ``(c, q)``
   (eqs. 2.10, 2.13), for the Machs the blend uses;
3. ``y_corr[s] = f_c[s] (y_conv[s] + delta) - delta`` (eq. C.4);
4. ``Q = Q0(M) + sum_s w_s y_corr[s]`` with Method 1 or 2 weights (sec. 5.4).

No I/O. ``step``, ``run`` and ``step_many`` are one compiled kernel
(``online/kernel.py``), so streamed, batched, served and replayed runs give
identical bits.
"""

from __future__ import annotations

import os
import threading
import weakref
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from aerorom_client.options import OPTIONS as _SESSION_OPTIONS
from aerorom_client.options import SessionOptions

from ..rom.model import ReducedOrderModel
from .blend import BLEND_METHODS
from .kernel import IS_N, KernelState, Packed, advance, advance_run, begin, box_mask, finish, pack
from .statespace import rom_realization
from .unsteady_correction import resolve_scheme

__all__ = [
    "SimulationOptions",
    "Simulation",
    "StepResult",
    "RunResult",
    "InputError",
    "OutOfBoxError",
    "VARIANTS",
    "BatchResult",
    "FIELDS",
    "step_many",
    "OUT_OF_BOX_POLICIES",
    "CONVOLUTIONS",
    "compile_kernel",
]

#: variant name -> correction set key (``None``: linear ROM, ``f_c = 1``); seed tables 3.4, 4.5
VARIANTS = {"corrected": "fom", "C": "fom", "B": "simplified", "linear": None, "D": None, "A": "direct"}
OUT_OF_BOX_POLICIES = _SESSION_OPTIONS["out_of_box"].choices
CONVOLUTIONS = _SESSION_OPTIONS["convolution"].choices
#: the per-output fields of a step, in the row order of ``BatchResult.rows``
FIELDS = ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0")


class InputError(ValueError):
    """A step's inputs are unusable (wrong shape, NaN/Inf); the run's state is unchanged."""


class OutOfBoxError(InputError):
    """An input left the ROM's sampled box under the ``error`` policy; the run's state is unchanged."""

    def __init__(self, message: str, inputs: Sequence[str]):
        super().__init__(message)
        self.inputs = tuple(inputs)


@dataclass(frozen=True)
class SimulationOptions(SessionOptions):
    """How a run evaluates its ROM: every session option, as declared once in
    :data:`aerorom_client.options.SESSION_OPTIONS` (name, choices, default, range, doc), checked on creation.

    * ``variant``: ``"corrected"`` (alias ``"C"``: ``f_c`` from full-order samples),
      ``"B"`` (``f_c`` from simplified-model samples, when the ROM has them),
      ``"linear"`` (alias ``"D"``: ``y_conv`` alone) or ``"A"`` (``f_c`` computed
      at every step by an ``fc_source``, e.g. a simplified model; offline only);
    * ``blend``: Method ``"1"``/``"linear"`` or ``"2"``/``"nearest"`` (sec. 5.4);
    * ``out_of_box``: what to do when ``(c, q)`` leaves the sampled box.
      ``"clamp"`` looks ``f_c`` and ``Q0`` up at the nearest point of the box
      (the convolution always uses the true inputs); ``"extrapolate"`` evaluates
      the surfaces and the ``Q0`` table outside it; ``"error"`` refuses the step.
      Every policy flags the step.
    * ``fc_variance``: also report the kriging variance ``s^2`` of ``f_c`` (eq. 2.21).
    * ``convolution``: ``"exact"`` (the FIR sum, O(L) per step) or ``"state-space"``
      (an ERA realization of the step responses, O(order) per step, within
      ``realization_tol`` relative step-response error, at most
      ``realization_max_order`` states per mode and sign; service/online/statespace.py).
    * ``fc_scheme``: where ``f_c`` is looked up: ``None`` (the ROM's own scheme; ROM files
      without one: ``"steady"``), ``"steady"`` (the seed: at the instantaneous ``q``),
      ``"lagged"`` (at lag-consistent effective amplitudes) or ``"augmented"`` (lagged plus
      a residual kriged over the unsteady state); service/online/unsteady_correction.py.
    """


@dataclass
class StepResult:
    """One step's outputs and diagnostics, per output unless stated (blended over step Machs)."""

    n: int  # 1-based index of this step in the run
    outputs: np.ndarray  # Q = Q0 + y_corr
    y_conv: np.ndarray
    y_lin: np.ndarray
    fc: np.ndarray
    y_corr: np.ndarray
    q0: np.ndarray
    weights: np.ndarray  # (S,) blend weights over the step-response Machs
    out_of_box: int  # bit k set: input k (conditions then modes) was outside the sampled box
    fc_variance: np.ndarray | None = None


@dataclass
class RunResult:
    """A whole run: the fields of :class:`StepResult` stacked over ``N`` steps."""

    outputs: np.ndarray  # (N, p)
    y_conv: np.ndarray
    y_lin: np.ndarray
    fc: np.ndarray
    y_corr: np.ndarray
    q0: np.ndarray
    weights: np.ndarray  # (N, S)
    out_of_box: np.ndarray  # (N,) int64 masks
    fc_variance: np.ndarray | None = None
    names: Mapping[str, tuple[str, ...]] = field(default_factory=dict)


def correction_set(rom: ReducedOrderModel, options: SimulationOptions, fc_source=None):
    """``(key, CorrectionSet or None)`` the run's variant takes ``f_c`` from (``None``: linear, or variant A's
    ``fc_source``); ``ValueError`` when the variant and ``fc_source`` do not fit or the ROM lacks the set."""
    key = VARIANTS[options.variant]
    if key == "direct":
        if fc_source is None:
            raise ValueError("variant 'A' computes f_c at every step: pass fc_source=...")
        return None, None
    if fc_source is not None:
        raise ValueError(f"fc_source is only used by variant 'A', not {options.variant!r}")
    if key is not None and key not in rom.corrections:
        have = sorted(rom.corrections) or ["none"]
        raise ValueError(
            f"variant {options.variant!r} needs the ROM's '{key}' correction set; this ROM has: {', '.join(have)}"
        )
    return key, (rom.corrections[key] if key is not None else None)


class Simulation:
    """A run of ``rom``: its state, and ``step`` / ``run`` to advance it."""

    def __init__(self, rom: ReducedOrderModel, options: SimulationOptions | None = None, *, fc_source=None, **kwargs):
        """``fc_source(s, x, out)``, for variant A, writes ``f_c`` (p,) for step Mach ``s`` at inputs ``x``."""
        if options is None:
            options = SimulationOptions(**kwargs)
        elif kwargs:
            raise TypeError("pass either options or keyword options, not both")
        self.rom = rom
        self.options = options
        self._fc_source = fc_source
        key, self._corr = correction_set(rom, options, fc_source)
        self._nc = len(rom.conditions)
        self._m = len(rom.modes)
        self._p = len(rom.outputs)
        # the state-space convolution runs outside the kernel, which then reads its y_conv[s]
        self._ss = (rom_realization(rom, options.realization_tol, options.realization_max_order).convolution()
                    if options.convolution == "state-space" else None)
        self._lo, self._hi = rom.box_lo, rom.box_hi
        self._x_row = np.zeros(self._nc + self._m)  # step()'s input row: scratch, nothing keeps it
        self._bits = (1 << np.arange(self._nc + self._m, dtype=np.int64))
        self._resolved = resolve_scheme(rom, options.fc_scheme, key, fc_source is not None)
        self._packed = _packed(rom, options, key, self._corr, fc_source is not None, self._resolved)
        self._kernel = KernelState(self._packed)
        self.n = 0

    @property
    def fc_scheme(self) -> str | None:
        """The correction-factor scheme this run uses beyond the seed's form (``None``: the seed's ``f_c(c, q[n])``)."""
        return None if self._resolved is None else self._resolved[0]

    @property
    def output_schemes(self) -> tuple[str, ...] | None:
        """Per output, the scheme this run looks ``f_c`` up by, where the ROM chose per output (else ``None``)."""
        return None if self._resolved is None else self._resolved[5]

    @property
    def packed(self) -> Packed:
        """The kernel's constants of this ROM and options, shared by every run of them."""
        return self._packed

    @property
    def state_nbytes(self) -> int:
        """Bytes this run holds of its own (kernel state and scratch)."""
        return self._kernel.st.nbytes + self._kernel.ist.nbytes

    # -- state --------------------------------------------------------------
    def reset(self) -> None:
        """Back to rest: undeformed, no history."""
        self._kernel.reset()
        if self._ss is not None:
            self._ss.reset()
        self.n = 0

    def state(self) -> dict[str, np.ndarray]:
        """A snapshot of the run's state; ``load_state`` resumes it bit for bit."""
        st = self._ss.state() if self._ss is not None else self._kernel.conv_state()
        if self._resolved is not None:
            st.update(self._kernel.unsteady_state())  # keys unsteady_*
        return st

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        if self._resolved is not None:
            self._kernel.load_unsteady_state(state)
        if self._ss is not None:
            self._ss.load_state(dict(state))
            self._kernel.ist[IS_N] = self._ss.n
        else:
            self._kernel.load_conv_state(state)
        self.n = self._kernel.n

    # -- stepping -----------------------------------------------------------
    def step(self, conditions: Mapping[str, float] | Sequence[float] | np.ndarray | None, q) -> StepResult:
        """Advance one time step with flight ``conditions`` and modal inputs ``q``."""
        x = self._x_row
        x[: self._nc] = self._conditions_row(conditions)
        x[self._nc :] = self._modes_row(q)
        mask = self._check_one(x)
        rows = np.empty((len(FIELDS), self._p))
        weights = np.empty(self.rom.step_machs.size)
        var = np.empty(self._p) if self.options.fc_variance else None
        self._advance(x, rows, weights, var)
        return StepResult(n=self.n, outputs=rows[0], y_conv=rows[1], y_lin=rows[2], fc=rows[3], y_corr=rows[4],
                          q0=rows[5], weights=weights, out_of_box=mask, fc_variance=var)  # rows in FIELDS order

    def run(self, conditions, q) -> RunResult:
        """Advance ``N`` steps: ``conditions`` ``(N, n_conditions)`` or a mapping of ``(N,)`` arrays, ``q`` ``(N, m)``.

        All rows are checked before the state moves, so a bad row leaves the run untouched. The whole
        history is one compiled call where the kernel does everything (no state-space convolution,
        variant A or variances).
        """
        try:
            qa = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"q must be numbers of shape (N, {self._m})") from None
        if qa.ndim == 1 and self._m == 1:
            qa = qa[:, None]
        if qa.ndim != 2 or qa.shape[1] != self._m:
            raise InputError(f"q must have shape (N, {self._m}) for modes {list(self.rom.modes)}, got {qa.shape}")
        N = qa.shape[0]
        X = np.empty((N, self._nc + self._m))
        X[:, : self._nc] = self._conditions_table(conditions, N)
        X[:, self._nc :] = qa
        masks = self._check(X, where="row {i}: ")
        S, p = self.rom.step_machs.size, self._p
        rows = np.empty((N, len(FIELDS), p))
        weights = np.empty((N, S))
        var = np.empty((N, p)) if self.options.fc_variance else None
        if self._in_kernel_only():
            P, k = self._packed, self._kernel
            advance_run(P.F, P.I, k.st, k.ist, X, rows, weights)
            self.n = k.n
        else:
            for i in range(N):
                self._advance(X[i], rows[i], weights[i], None if var is None else var[i])
        names = {"outputs": self.rom.outputs, "modes": self.rom.modes, "conditions": self.rom.conditions}
        fields = {f: np.ascontiguousarray(rows[:, k]) for k, f in enumerate(FIELDS)}
        return RunResult(weights=weights, out_of_box=masks, fc_variance=var, names=names, **fields)

    # -- internals ----------------------------------------------------------
    def _in_kernel_only(self) -> bool:
        return self._ss is None and self._fc_source is None and not self.options.fc_variance

    def _advance(self, x: np.ndarray, rows: np.ndarray, weights: np.ndarray, var) -> None:
        """One step from the checked input row ``x`` (conditions, modes) into ``rows`` and ``weights``."""
        P, k = self._packed, self._kernel
        if self._ss is not None:
            np.copyto(k.y_conv_channels(), self._ss.push(x[self._nc :]))
        if self._fc_source is None:
            advance(P.F, P.I, k.st, k.ist, x, rows, weights)
        else:  # variant A: f_c of every weighted step Mach from the model, between the kernel's halves
            begin(P.F, P.I, k.st, k.ist, x)
            fc_ext, w = k.fc_external(), k.weights()
            for s in np.flatnonzero(w):
                self._fc_source(int(s), self._lookup_point(int(s)), fc_ext[s])
            finish(P.F, P.I, k.st, k.ist, rows, weights)
        self.n = k.n
        if var is not None:
            self._variance(weights, var)

    def _lookup_point(self, s: int) -> np.ndarray:
        """Where ``f_c`` of step Mach ``s`` is looked up this step: ``xe``, or ``(c, q_eff[s])`` for a scheme."""
        xe = self._kernel.x_eval().copy()
        if self._resolved is not None:
            xe[self._nc :] = self._kernel.q_eff()[s]
        return xe

    def _variance(self, weights: np.ndarray, var: np.ndarray) -> None:
        """Kriging variance ``s^2`` of ``f_c`` (eq. 2.21) at this step's lookup points, blended like ``f_c``."""
        var.fill(0.0)
        if self._corr is None:
            return
        region = self._kernel.region()
        xe = self._kernel.x_eval()
        per_output = self._resolved[5] if self._resolved is not None else None
        steady = None if per_output is None else (np.array(per_output) == "steady")
        single = weights.size == 1 or weights[0] == 1.0 or weights[-1] == 1.0
        for s in np.flatnonzero(weights):
            surf = self._corr.surfaces[s][region]
            vs = surf.variance(self._lookup_point(int(s))[None, :])[0]
            if steady is not None and steady.any():
                np.copyto(vs, surf.variance(xe[None, :])[0], where=steady)
            if single:
                np.copyto(var, vs)
                return
            var += float(weights[s]) * vs

    def _check_one(self, x: np.ndarray) -> int:
        """:meth:`_check` for one row, in compiled code (the common case of a served step)."""
        mask = box_mask(self._packed.F, self._packed.I, x)
        if mask < 0 or (mask and self.options.out_of_box == "error"):
            return int(self._check(x[None, :], where="")[0])  # raises, naming the input
        return int(mask)

    def _check(self, X: np.ndarray, where: str) -> np.ndarray:
        """Out-of-box masks ``(N,)`` of the input rows ``X``; raises :class:`InputError` on a bad row."""
        finite = np.isfinite(X)
        if not finite.all():
            i = int(np.flatnonzero(~finite.all(axis=1))[0])
            bad = [n for n, ok in zip(self.rom.inputs, finite[i]) if not ok]
            kind = "condition(s)" if all(n in self.rom.conditions for n in bad) else "input(s)"
            raise InputError(f"{where.format(i=i)}{kind} {', '.join(bad)} must be finite numbers")
        outside = (X < self._lo) | (X > self._hi)
        masks = outside @ self._bits if X.shape[1] else np.zeros(X.shape[0], dtype=np.int64)
        if self.options.out_of_box == "error" and masks.any():
            i = int(np.flatnonzero(masks)[0])
            names = [n for n, o in zip(self.rom.inputs, outside[i]) if o]
            detail = ", ".join(
                f"{n}={X[i, k]:g} not in [{self._lo[k]:g}, {self._hi[k]:g}]"
                for k, n in enumerate(self.rom.inputs) if outside[i, k]
            )
            raise OutOfBoxError(f"{where.format(i=i)}input outside the ROM's sampled box: {detail}", names)
        return masks

    def _conditions_row(self, conditions) -> np.ndarray:
        names = self.rom.conditions
        if type(conditions) is dict and len(conditions) == len(names):  # the common case, without the checks
            try:
                return [float(conditions[n]) for n in names]
            except (KeyError, TypeError, ValueError):
                pass  # the checks below name what is wrong
        if conditions is None:
            conditions = {}
        if isinstance(conditions, Mapping):
            unknown = set(conditions) - set(names)
            if unknown:
                raise InputError(f"unknown condition(s) {sorted(unknown)}; this ROM takes {list(names)}")
            missing = [n for n in names if n not in conditions]
            if missing:
                raise InputError(f"missing condition(s) {missing}; this ROM takes {list(names)}")
            try:
                return np.array([float(conditions[n]) for n in names])
            except (TypeError, ValueError):
                raise InputError(f"conditions must be numbers, got {dict(conditions)!r}") from None
        try:
            c = np.asarray(conditions, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"conditions must be numbers, got {conditions!r}") from None
        if c.size != len(names):
            raise InputError(f"expected {len(names)} condition(s) {list(names)}, got {c.size}")
        return c

    def _modes_row(self, q) -> np.ndarray:
        try:
            qv = np.asarray(q, dtype=np.float64).reshape(-1)
        except (TypeError, ValueError):
            raise InputError(f"q must be {self._m} numbers for modes {list(self.rom.modes)}, got {q!r}") from None
        if qv.size != self._m:
            raise InputError(f"q must have {self._m} values for modes {list(self.rom.modes)}, got {qv.size}")
        return qv

    def _conditions_table(self, conditions, N: int) -> np.ndarray:
        names = self.rom.conditions
        if conditions is None:
            conditions = {}
        if isinstance(conditions, Mapping):
            missing = [n for n in names if n not in conditions]
            unknown = set(conditions) - set(names)
            if missing or unknown:
                raise InputError(f"conditions must be exactly {list(names)}; got {sorted(conditions)}")
            cols = [np.broadcast_to(np.asarray(conditions[n], dtype=np.float64), (N,)) for n in names]
            return np.stack(cols, axis=1) if cols else np.zeros((N, 0))
        ca = np.asarray(conditions, dtype=np.float64)
        if ca.ndim == 1 and len(names) == 1:
            ca = ca[:, None]
        if ca.shape != (N, len(names)):
            raise InputError(f"conditions must have shape ({N}, {len(names)}) for {list(names)}, got {ca.shape}")
        return ca


@dataclass
class BatchResult:
    """One step of several runs: row ``b`` belongs to ``sims[b]`` (``rows[b]`` holds ``FIELDS`` x p)."""

    rows: np.ndarray  # (B, 6, p): outputs, y_conv, y_lin, fc, y_corr, q0
    weights: np.ndarray  # (B, S)
    out_of_box: np.ndarray  # (B,) int64 masks
    errors: list  # (B,) None, or the InputError that refused the row (that run did not move)

    def result(self, b: int, n: int) -> StepResult:
        return StepResult(n=n, weights=self.weights[b], out_of_box=int(self.out_of_box[b]),
                          **{f: self.rows[b, k] for k, f in enumerate(FIELDS)})


def step_many(sims: Sequence[Simulation], X: np.ndarray) -> BatchResult:
    """Advance several runs of one ROM (same options) by one step each: the kernel of :meth:`Simulation.step`.

    Row ``b`` of ``X`` (conditions, then modes) goes to ``sims[b]``; every run
    appears at most once. Each row gets exactly the bits it would get stepped
    alone; from ``PARALLEL_BATCH`` rows on, the rows are shared among the
    machine's cores (the kernel runs without the GIL). A row with bad inputs
    is refused (``errors[b]``) without affecting the others.
    """
    B = len(sims)
    if B == 0:
        raise ValueError("step_many needs at least one run")
    first = sims[0]
    rom, opts = first.rom, first.options
    if any(s.rom is not rom or (s.options is not opts and s.options != opts) for s in sims) \
            or len({id(s) for s in sims}) != B:
        raise ValueError("step_many: all runs must share one ROM object and options, each run at most once")
    S, p = rom.step_machs.size, first._p
    nc, m = first._nc, first._m
    X = np.ascontiguousarray(X, dtype=np.float64)
    if X.shape != (B, nc + m):
        raise InputError(f"step_many: inputs must have shape ({B}, {nc + m}), got {X.shape}")
    rows = np.zeros((B, len(FIELDS), p))
    weights = np.zeros((B, S))
    errors: list = [None] * B
    finite = np.isfinite(X).all(axis=1)
    outside = (X < first._lo) | (X > first._hi)
    masks = np.where(finite, outside @ first._bits, 0).astype(np.int64)
    bad = ~finite | ((masks != 0) & (opts.out_of_box == "error"))
    for b in np.flatnonzero(bad):
        try:
            first._check(X[b : b + 1], where="")
        except InputError as e:
            errors[b] = e
    ok = np.flatnonzero(~bad).tolist()
    if not first._in_kernel_only():  # per-step model calls, a state-space convolution or O(n^2) variances
        for b in ok:
            sims[b]._advance(X[b], rows[b], weights[b], np.empty(p) if opts.fc_variance else None)
        return BatchResult(rows, weights, masks, errors)
    packed = first._packed  # the same for every run: one ROM object and equal options share one packing
    if len(ok) >= PARALLEL_BATCH and _CORES > 1:
        chunks = [ok[i::_CORES] for i in range(_CORES)]
        list(_pool().map(lambda c: _advance_rows(packed, sims, c, X, rows, weights), chunks))
    else:
        _advance_rows(packed, sims, ok, X, rows, weights)
    return BatchResult(rows, weights, masks, errors)


def compile_kernel(rom: ReducedOrderModel) -> None:
    """Compile the step kernel (or load it from numba's disk cache) by one step of a throwaway run of ``rom``.

    The kernel's machine code depends on argument types only, so one ROM compiles it for every ROM and
    option; ``aerorom serve`` calls this before it declares itself ready, so no first step waits for it.
    """
    variant = "corrected" if "fom" in rom.corrections else "linear"
    sim = Simulation(rom, SimulationOptions(variant=variant))
    mid = (rom.box_lo + rom.box_hi) / 2.0
    nc = len(rom.conditions)
    sim.step(mid[:nc], mid[nc:])
    sim.run(mid[None, :nc], mid[None, nc:])


#: batches from this many rows on are shared among the cores
PARALLEL_BATCH = 16
_CORES = max(1, min(4, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)))
_POOL: list = []


def _pool() -> ThreadPoolExecutor:
    if not _POOL:
        _POOL.append(ThreadPoolExecutor(max_workers=_CORES, thread_name_prefix="aerorom-kernel"))
    return _POOL[0]


def _advance_rows(packed, sims, idx, X, rows, weights) -> None:
    F, I = packed.F, packed.I
    for b in idx:
        k = sims[b]._kernel
        advance(F, I, k.st, k.ist, X[b], rows[b], weights[b])
        sims[b].n = k.n


_PACKED: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_PACKED_LOCK = threading.Lock()


def _packed(rom: ReducedOrderModel, options: SimulationOptions, key, corr, external_fc: bool, resolved) -> Packed:
    """The kernel's packing of ``rom`` for ``options``, made once and shared by every run of them."""
    cache_key = (options, external_fc)
    with _PACKED_LOCK:
        per_rom = _PACKED.setdefault(rom, {})
        got = per_rom.get(cache_key)
        if got is None:
            exact = options.convolution != "state-space"
            got = per_rom[cache_key] = pack(
                rom, conv_plus=rom.step_plus.transpose(1, 2, 0, 3) if exact else None,
                conv_minus=rom.step_minus.transpose(1, 2, 0, 3) if exact else None, corr=corr,
                external_fc=external_fc, resolved=resolved, extrapolate=options.out_of_box == "extrapolate",
                nearest=BLEND_METHODS[str(options.blend)] == "nearest")
        return got
