"""The online evaluator: one run of a ROM, one time step at a time (seed app. A, "ROM Simulation").

Per step ``n``, with flight conditions ``c`` (Mach) and modal inputs ``q``:

1. ``y_conv[s]``: sign-aware convolution of the modal step responses for every
   step-response Mach ``s`` (eq. 2.6; all kept alive so Mach may change);
2. ``f_c[s]``: the correction factor off the kriging surfaces at ``(c, q)``
   (eqs. 2.10, 2.13), for the Machs the blend uses;
3. ``y_corr[s] = f_c[s] (y_conv[s] + delta) - delta`` (eq. C.4);
4. ``Q = Q0(M) + sum_s w_s y_corr[s]`` with Method 1 or 2 weights (sec. 5.4).

Pure numpy, no I/O. ``step`` and ``run`` share one code path, so a streamed
run and a batch run give identical bits.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np
from aerorom_client.options import OPTIONS as _SESSION_OPTIONS
from aerorom_client.options import SessionOptions

from ..rom.model import ReducedOrderModel
from .blend import BLEND_METHODS, MachBlend
from .convolution import SignedConvolution
from .kriging import ThreadWorkspaces
from .statespace import StateSpaceConvolution, rom_realization
from .unsteady_correction import SCHEMES, UnsteadyState, fc_many as _uc_fc_many, resolve_scheme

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
]

#: variant name -> correction set key (``None``: linear ROM, ``f_c = 1``); seed tables 3.4, 4.5
VARIANTS = {"corrected": "fom", "C": "fom", "B": "simplified", "linear": None, "D": None, "A": "direct"}
OUT_OF_BOX_POLICIES = _SESSION_OPTIONS["out_of_box"].choices
CONVOLUTIONS = _SESSION_OPTIONS["convolution"].choices
#: the per-output fields of a step, in the row order of ``BatchResult.rows``
FIELDS = ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0")
_ZERO_INDEX = np.zeros(1, dtype=np.int64)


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
        key = VARIANTS[options.variant]
        self._fc_source = fc_source
        if key == "direct":
            if fc_source is None:
                raise ValueError("variant 'A' computes f_c at every step: pass fc_source=...")
            key = None
        elif fc_source is not None:
            raise ValueError(f"fc_source is only used by variant 'A', not {options.variant!r}")
        if key is not None and key not in rom.corrections:
            have = sorted(rom.corrections) or ["none"]
            raise ValueError(
                f"variant {options.variant!r} needs the ROM's '{key}' correction set; this ROM has: {', '.join(have)}"
            )
        self._corr = rom.corrections[key] if key is not None else None
        self._nc = len(rom.conditions)
        self._m = len(rom.modes)
        self._p = len(rom.outputs)
        self._mach_idx = rom.conditions.index(rom.blend_condition) if rom.blend_condition else None
        S = rom.step_machs.size
        if options.convolution == "state-space":  # channels (S, p), as below; computed once per ROM and tolerance
            self._conv = rom_realization(rom, options.realization_tol, options.realization_max_order).convolution()
        else:
            # (m, L, S, p): one contiguous block per mode, so each step is m axpy's
            self._conv = SignedConvolution(
                np.ascontiguousarray(rom.step_plus.transpose(1, 2, 0, 3)),
                np.ascontiguousarray(rom.step_minus.transpose(1, 2, 0, 3)),
            )
        self._blend = MachBlend(rom.step_machs, options.blend) if self._mach_idx is not None else None
        self._one_weight = np.ones(1)
        self._lo, self._hi = rom.box_lo, rom.box_hi
        self._delta = rom.delta
        self._x_eval = np.zeros(self._nc + self._m)
        self._x_row = np.zeros(self._nc + self._m)  # step()'s input row: scratch, nothing keeps it
        self._fc_s = np.zeros(self._p)
        self._work = ThreadWorkspaces(() if self._corr is None else
                                      (surf for per_region in self._corr.surfaces for surf in per_region))
        self._ylin_s = np.zeros((S, self._p))
        self._tmp = np.zeros(self._p)
        self._var_s = np.zeros(self._p)
        self._ylin_acc = np.zeros(self._p)
        self._extrapolate = options.out_of_box == "extrapolate"
        self._bits = (1 << np.arange(self._nc + self._m, dtype=np.int64))
        self._lo_list, self._hi_list = rom.box_lo.tolist(), rom.box_hi.tolist()
        self._q0_grid = rom.q0_machs.tolist()
        self._q0_slopes = np.diff(rom.q0_values, axis=0) if rom.q0_machs.size > 1 else None
        self._edges = self._corr.region_edges.tolist() if self._corr is not None else [-np.inf, np.inf]
        resolved = resolve_scheme(rom, options.fc_scheme, key, fc_source is not None)
        self._uc = None if resolved is None else UnsteadyState(
            resolved, n_conditions=self._nc, dt=rom.dt, lo=rom.box_lo, hi=rom.box_hi, extrapolate=self._extrapolate)
        self.n = 0

    # -- state --------------------------------------------------------------
    def reset(self) -> None:
        """Back to rest: undeformed, no history."""
        self._conv.reset()
        if self._uc is not None:
            self._uc.reset()
        self.n = 0

    def state(self) -> dict[str, np.ndarray]:
        """A snapshot of the run's state; ``load_state`` resumes it bit for bit."""
        st = self._conv.state()
        if self._uc is not None:
            st.update(self._uc.state())  # keys unsteady_*
        return st

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        if self._uc is not None:
            self._uc.load_state(state)
        self._conv.load_state(dict(state))
        self.n = self._conv.n

    # -- stepping -----------------------------------------------------------
    def step(self, conditions: Mapping[str, float] | Sequence[float] | np.ndarray | None, q) -> StepResult:
        """Advance one time step with flight ``conditions`` and modal inputs ``q``."""
        x = self._x_row
        x[: self._nc] = self._conditions_row(conditions)
        x[self._nc :] = self._modes_row(q)
        mask = self._check_one(x)
        rows = np.empty((len(FIELDS), self._p))
        weights = np.empty(self._conv.channels[0])
        var = np.empty(self._p) if self.options.fc_variance else None
        self._advance(x, rows, weights, var, mask)
        return StepResult(n=self.n, outputs=rows[0], y_conv=rows[1], y_lin=rows[2], fc=rows[3], y_corr=rows[4],
                          q0=rows[5], weights=weights, out_of_box=mask, fc_variance=var)  # rows in FIELDS order

    def run(self, conditions, q) -> RunResult:
        """Advance ``N`` steps: ``conditions`` ``(N, n_conditions)`` or a mapping of ``(N,)`` arrays, ``q`` ``(N, m)``.

        All rows are checked before the state moves, so a bad row leaves the run untouched.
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
        S, p = self._conv.channels
        rows = np.empty((N, len(FIELDS), p))
        weights = np.empty((N, S))
        var = np.empty((N, p)) if self.options.fc_variance else None
        for i in range(N):
            self._advance(X[i], rows[i], weights[i], None if var is None else var[i], int(masks[i]))
        names = {"outputs": self.rom.outputs, "modes": self.rom.modes, "conditions": self.rom.conditions}
        fields = {f: np.ascontiguousarray(rows[:, k]) for k, f in enumerate(FIELDS)}
        return RunResult(weights=weights, out_of_box=masks, fc_variance=var, names=names, **fields)

    # -- internals ----------------------------------------------------------
    def _advance(self, x: np.ndarray, rows: np.ndarray, weights: np.ndarray, var, mask: int) -> None:
        """One step from the checked input row ``x`` (conditions, modes; out-of-box ``mask``) into ``rows``."""
        if mask == 0 or self._extrapolate:
            xe = x  # inside the box, clamping changes nothing
        else:
            xe = np.clip(x, self._lo, self._hi, out=self._x_eval)
        q = x[self._nc :]
        y_conv_s = self._conv.push(q)  # (S, p)
        self.n = self._conv.n
        if self._uc is not None:
            self._uc.push(q)
        if self._mach_idx is None:
            mach = None
            w = self._one_weight
        else:
            mach = float(xe[self._mach_idx])
            w = self._blend.weights(mach)
        weights[:] = w
        outputs, y_conv, y_lin, fc, y_corr, q0 = rows[0], rows[1], rows[2], rows[3], rows[4], rows[5]
        self._q0(mach, q0)
        ylin_s = self._conv.settled(q, out=self._ylin_s)
        region = self._region(mach)
        if w.size == 1 or w[0] == 1.0 or w[-1] == 1.0:
            # one step-response Mach carries the whole weight: evaluate straight into the rows
            s = 0 if w.size == 1 or w[0] == 1.0 else w.size - 1
            np.copyto(y_conv, y_conv_s[s])
            np.copyto(y_lin, ylin_s[s])
            self._correct(s, region, xe, y_conv, fc, y_corr, var)
        else:
            self._ylin_acc.fill(0.0)
            for buf in (y_corr, fc, y_conv, y_lin):
                buf.fill(0.0)
            fc_s, tmp = self._fc_s, self._tmp
            for s in np.flatnonzero(w):
                ws = float(w[s])
                vs = self._var_s if var is not None else None
                self._correct(s, region, xe, y_conv_s[s], fc_s, tmp, vs)
                y_corr += ws * tmp
                fc += ws * fc_s
                y_conv += ws * y_conv_s[s]
                y_lin += ws * ylin_s[s]
                if var is not None:
                    self._ylin_acc += ws * vs
            if var is not None:
                np.copyto(var, self._ylin_acc)
        np.add(q0, y_corr, out=outputs)

    def _correct(self, s: int, region: int, xe: np.ndarray, ycs: np.ndarray, fc: np.ndarray, y_corr: np.ndarray,
                 var) -> None:
        """``f_c`` off the surface of step Mach ``s`` and ``y_corr = f_c (y_conv + delta) - delta`` (eq. C.4)."""
        if self._corr is None:
            if self._fc_source is None:
                fc.fill(1.0)
                np.copyto(y_corr, ycs)
            else:
                self._fc_source(s, xe if self._uc is None else self._uc.point(s, xe), fc)
                np.add(ycs, self._delta, out=y_corr)
                np.multiply(y_corr, fc, out=y_corr)
                np.subtract(y_corr, self._delta, out=y_corr)
            if var is not None:
                var.fill(0.0)
            return
        surf = self._corr.surfaces[s][region]
        if self._uc is None:
            surf.predict_into(xe, fc, self._work[id(surf)])
        else:
            self._uc.fc_into(s, region, surf, self._work[id(surf)], xe, fc)
        np.add(ycs, self._delta, out=y_corr)
        np.multiply(y_corr, fc, out=y_corr)
        np.subtract(y_corr, self._delta, out=y_corr)
        if var is not None:
            if self._uc is None:
                np.copyto(var, surf.variance(xe[None, :])[0])
            else:  # at the point each output's scheme looks f_c up (the seed surface's variance, eq. 2.21)
                np.copyto(var, surf.variance(self._uc.point(s, xe)[None, :])[0])
                if self._uc._steady_mask is not None:
                    np.copyto(var, surf.variance(xe[None, :])[0], where=self._uc._steady_mask)

    def _region(self, mach: float | None) -> int:
        edges = self._edges
        if mach is None or len(edges) <= 2:
            return 0
        r = bisect.bisect_right(edges, mach) - 1
        return min(max(r, 0), len(edges) - 2)

    def _q0(self, mach: float | None, out: np.ndarray) -> None:
        grid, vals = self._q0_grid, self.rom.q0_values
        if mach is None or len(grid) == 1:
            np.copyto(out, vals[0])
            return
        j = min(max(bisect.bisect_right(grid, mach) - 1, 0), len(grid) - 2)
        t = (mach - grid[j]) / (grid[j + 1] - grid[j])
        if not self._extrapolate:
            t = min(max(t, 0.0), 1.0)
        np.multiply(self._q0_slopes[j], t, out=out)
        out += vals[j]

    def _check_one(self, x: np.ndarray) -> int:
        """:meth:`_check` for one row, in plain floats (the common case of a served step)."""
        mask = 0
        for k, (v, lo, hi) in enumerate(zip(x.tolist(), self._lo_list, self._hi_list)):
            if not (lo <= v <= hi):
                if not math.isfinite(v) or self.options.out_of_box == "error":
                    return int(self._check(x[None, :], where="")[0])  # raises, naming the input
                mask |= 1 << k
        return mask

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
    """Advance several runs of one ROM (same options) by one step each, evaluated together.

    Row ``b`` of ``X`` (conditions, then modes) goes to ``sims[b]``; every run
    appears at most once. The kriging surfaces are evaluated for all rows at
    once; every other operation is the elementwise arithmetic of
    :meth:`Simulation.step`, so each row gets exactly the bits it would get
    stepped alone. A row with bad inputs is refused (``errors[b]``) without
    affecting the others.
    """
    B = len(sims)
    if B == 0:
        raise ValueError("step_many needs at least one run")
    first = sims[0]
    rom, opts = first.rom, first.options
    if any(s.rom is not rom or (s.options is not opts and s.options != opts) for s in sims) \
            or len({id(s) for s in sims}) != B:
        raise ValueError("step_many: all runs must share one ROM object and options, each run at most once")
    S, p = first._conv.channels
    nc, m = first._nc, first._m
    X = np.ascontiguousarray(X, dtype=np.float64)
    if X.shape != (B, nc + m):
        raise InputError(f"step_many: inputs must have shape ({B}, {nc + m}), got {X.shape}")
    rows = np.zeros((B, len(FIELDS), p))
    weights = np.zeros((B, S))
    errors: list = [None] * B
    if first._fc_source is not None or opts.fc_variance:
        masks = np.zeros(B, dtype=np.int64)
        for b, sim in enumerate(sims):  # not batched: per-step model calls or O(n^2) variances
            try:
                masks[b] = int(sim._check(X[b : b + 1], where="")[0])
                sim._advance(X[b], rows[b], weights[b], None if not opts.fc_variance else np.empty(p), int(masks[b]))
            except InputError as e:
                errors[b] = e
        return BatchResult(rows, weights, masks, errors)

    finite = np.isfinite(X).all(axis=1)
    outside = (X < first._lo) | (X > first._hi)
    masks = np.where(finite, outside @ first._bits, 0).astype(np.int64)
    bad = ~finite | ((masks != 0) & (opts.out_of_box == "error"))
    for b in np.flatnonzero(bad):
        try:
            first._check(X[b : b + 1], where="")
        except InputError as e:
            errors[b] = e
    ok = np.flatnonzero(~bad)
    if ok.size == 0:
        return BatchResult(rows, weights, masks, errors)
    Xo = X[ok]
    xe = Xo.copy() if first._extrapolate else np.clip(Xo, first._lo, first._hi)
    k = ok.size
    y_conv_s = np.empty((k, S, p))
    Q = Xo[:, nc:]
    if isinstance(first._conv, StateSpaceConvolution):
        StateSpaceConvolution.push_many([sims[b]._conv for b in ok], Q, y_conv_s.reshape(k, -1))
        for b in ok:
            sims[b].n = sims[b]._conv.n
    elif first._conv.length <= _SHORT_MEMORY and k > 1:
        _push_many(first._conv, [sims[b] for b in ok], Q, y_conv_s.reshape(k, -1))
    else:
        for j, b in enumerate(ok):  # each run's own convolution state: O(L) per row
            conv = sims[b]._conv
            y_conv_s[j] = conv.push(Q[j])
            sims[b].n = conv.n
    ucs = None
    if first._uc is not None:
        ucs = [sims[b]._uc for b in ok]
        for j, uc in enumerate(ucs):
            uc.push(Q[j])
    ylin_s = _settled_many(first._conv, Q).reshape(k, S, p)
    W = np.empty((k, S))
    if first._mach_idx is None:
        mach = None
        W[:] = 1.0
    else:
        mach = xe[:, first._mach_idx]
        if S == 1:  # MachBlend.weights is [1.0] for a single step-response Mach
            W[:] = 1.0
        else:
            for j in range(k):
                W[j] = first._blend.weights(float(mach[j]))
    out = rows[ok]
    outputs, y_conv, y_lin, fc, y_corr, q0 = (out[:, f] for f in range(len(FIELDS)))
    _q0_many(first, mach, q0)
    region = _regions_many(first, mach, k)
    single = (W[:, 0] == 1.0) | (W[:, -1] == 1.0) if S > 1 else np.ones(k, dtype=bool)
    s_single = np.where(W[:, 0] == 1.0, 0, S - 1) if S > 1 else np.zeros(k, dtype=np.int64)
    idx = np.flatnonzero(single)
    for s in np.unique(s_single[idx]):
        for r in np.unique(region[idx]):
            sel = idx[(s_single[idx] == s) & (region[idx] == r)]
            if sel.size == 0:
                continue
            y_conv[sel] = y_conv_s[sel, s]
            y_lin[sel] = ylin_s[sel, s]
            fc[sel], y_corr[sel] = _correct_many(first, int(s), int(r), xe[sel], y_conv_s[sel, s],
                                                 None if ucs is None else [ucs[j] for j in sel])
    multi = np.flatnonzero(~single)
    for s in range(S):
        rows_s = multi[W[multi, s] != 0.0]
        for r in np.unique(region[rows_s]):
            sel = rows_s[region[rows_s] == r]
            ws = W[sel, s][:, None]
            f_s, tmp = _correct_many(first, s, int(r), xe[sel], y_conv_s[sel, s],
                                     None if ucs is None else [ucs[j] for j in sel])
            y_corr[sel] = y_corr[sel] + ws * tmp
            fc[sel] = fc[sel] + ws * f_s
            y_conv[sel] = y_conv[sel] + ws * y_conv_s[sel, s]
            y_lin[sel] = y_lin[sel] + ws * ylin_s[sel, s]
    np.add(q0, y_corr, out=outputs)
    rows[ok] = np.stack([outputs, y_conv, y_lin, fc, y_corr, q0], axis=1)
    weights[ok] = W
    return BatchResult(rows, weights, masks, errors)


_SHORT_MEMORY = 16  # memory lengths up to this: the convolution push is batched across runs


def _push_many(conv0, sims: Sequence[Simulation], Q: np.ndarray, y: np.ndarray) -> None:
    """``SignedConvolution.push`` of row ``j`` of ``Q`` into ``sims[j]``'s state, for all rows at once.

    For short memories a push is a few tiny numpy calls per mode, so its cost
    is call overhead: here the rows' lag windows are gathered into one
    ``(k, L, C)`` array, updated with the very operations of ``push`` (for each
    mode in turn, ``window + g * |u_i|`` with g+ for u > 0, g- for u < 0) and
    scattered back (same bits as pushing each alone). ``y`` ``(k, C)``
    receives ``y[n]`` of each row.
    """
    L, m = conv0.length, conv0.n_modes
    convs = [s._conv for s in sims]
    win = np.stack([c._acc[c._w : c._w + L] for c in convs]).reshape(len(convs), L, -1)
    gp = conv0._g_plus.reshape(m, L, -1)
    gm = conv0._g_minus.reshape(m, L, -1)
    for i in range(m):
        u = Q[:, i]
        pos = np.flatnonzero(u > 0.0)
        if pos.size:
            win[pos] += u[pos, None, None] * gp[i]
        neg = np.flatnonzero(u < 0.0)
        if neg.size:
            win[neg] += (-u[neg])[:, None, None] * gm[i]
    y[:] = win[:, 0]
    shape = (L, *conv0.channels)
    for j, (c, sim) in enumerate(zip(convs, sims)):
        w = c._w
        acc = c._acc
        acc[w : w + L] = win[j].reshape(shape)
        c.n += 1
        sim.n = c.n
        if w + 1 == L:
            acc[:L] = acc[L:]
            acc[L:] = 0.0
            c._w = 0
        else:
            c._w = w + 1


def _settled_many(conv, Q: np.ndarray) -> np.ndarray:
    """``SignedConvolution.settled`` for every row of ``Q`` ``(k, m)`` at once: ``(k, channels...)`` flattened.

    The same IEEE operations in the same order as the scalar form (for each
    mode in turn, ``acc + |u_i| * H_i[inf]`` with H+ for u > 0, H- for u < 0,
    nothing for u == 0), so each row gets the bits ``settled`` gives it alone.
    """
    H = getattr(conv, "_settled_arrays", None)
    if H is None:
        H = (np.array(conv._settled_plus_list, dtype=np.float64).reshape(conv.n_modes, -1),
             np.array(conv._settled_minus_list, dtype=np.float64).reshape(conv.n_modes, -1))
        conv._settled_arrays = H
    Hp, Hm = H
    acc = np.zeros((Q.shape[0], Hp.shape[1]))
    for i in range(conv.n_modes):
        u = Q[:, i]
        pos = np.flatnonzero(u > 0.0)
        if pos.size == Q.shape[0]:
            acc += u[:, None] * Hp[i]
        elif pos.size:
            acc[pos] += u[pos, None] * Hp[i]
        neg = np.flatnonzero(u < 0.0)
        if neg.size == Q.shape[0]:
            acc += (-u)[:, None] * Hm[i]
        elif neg.size:
            acc[neg] += (-u[neg])[:, None] * Hm[i]
    return acc


def _q0_many(sim: Simulation, mach, out: np.ndarray) -> None:
    grid, vals = sim.rom.q0_machs, sim.rom.q0_values
    if mach is None or grid.size == 1:
        out[:] = vals[0]
        return
    j = np.clip(np.searchsorted(grid, mach, side="right") - 1, 0, grid.size - 2)
    t = (mach - grid[j]) / (grid[j + 1] - grid[j])
    if not sim._extrapolate:
        t = np.minimum(np.maximum(t, 0.0), 1.0)
    out[:] = sim._q0_slopes[j] * t[:, None]
    out += vals[j]


def _regions_many(sim: Simulation, mach, k: int) -> np.ndarray:
    edges = sim._edges
    if mach is None or len(edges) <= 2:
        return np.zeros(k, dtype=np.int64)
    r = np.searchsorted(np.asarray(edges), mach, side="right") - 1
    return np.clip(r, 0, len(edges) - 2)


def _correct_many(sim: Simulation, s: int, r: int, xe: np.ndarray, ycs: np.ndarray, ucs=None):
    """``f_c`` and ``y_corr`` (eq. C.4) for rows ``xe`` on step Mach ``s``, region ``r`` (``ucs``: the rows' scheme states)."""
    if sim._corr is None:
        return np.ones_like(ycs), ycs.copy()
    surf = sim._corr.surfaces[s][r]
    fc = surf.predict(xe) if ucs is None else _uc_fc_many(ucs, s, r, surf, xe)
    y_corr = ycs + sim._delta
    y_corr *= fc
    y_corr -= sim._delta
    return fc, y_corr
