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

from dataclasses import dataclass, field
from typing import Mapping, Sequence

import numpy as np

from ..rom.model import ReducedOrderModel
from .blend import BLEND_METHODS, MachBlend
from .convolution import SignedConvolution

__all__ = [
    "SimulationOptions",
    "Simulation",
    "StepResult",
    "RunResult",
    "InputError",
    "OutOfBoxError",
    "VARIANTS",
    "OUT_OF_BOX_POLICIES",
]

#: variant name -> correction set key (``None``: linear ROM, ``f_c = 1``); seed tables 3.4, 4.5
VARIANTS = {"corrected": "fom", "C": "fom", "B": "simplified", "linear": None, "D": None}
OUT_OF_BOX_POLICIES = ("clamp", "extrapolate", "error")


class InputError(ValueError):
    """A step's inputs are unusable (wrong shape, NaN/Inf); the run's state is unchanged."""


class OutOfBoxError(InputError):
    """An input left the ROM's sampled box under the ``error`` policy; the run's state is unchanged."""

    def __init__(self, message: str, inputs: Sequence[str]):
        super().__init__(message)
        self.inputs = tuple(inputs)


@dataclass(frozen=True)
class SimulationOptions:
    """How a run evaluates its ROM.

    * ``variant``: ``"corrected"`` (alias ``"C"``: ``f_c`` from full-order samples),
      ``"B"`` (``f_c`` from simplified-model samples, when the ROM has them) or
      ``"linear"`` (alias ``"D"``: ``y_conv`` alone);
    * ``blend``: Method ``"1"``/``"linear"`` or ``"2"``/``"nearest"`` (sec. 5.4);
    * ``out_of_box``: what to do when ``(c, q)`` leaves the sampled box.
      ``"clamp"`` looks ``f_c`` and ``Q0`` up at the nearest point of the box
      (the convolution always uses the true inputs); ``"extrapolate"`` evaluates
      the surfaces and the ``Q0`` table outside it; ``"error"`` refuses the step.
      Every policy flags the step.
    * ``fc_variance``: also report the kriging variance ``s^2`` of ``f_c`` (eq. 2.21).
    """

    variant: str = "corrected"
    blend: str = "linear"
    out_of_box: str = "clamp"
    fc_variance: bool = False

    def __post_init__(self):
        if self.variant not in VARIANTS:
            raise ValueError(f"variant must be one of {list(VARIANTS)}, got {self.variant!r}")
        if str(self.blend) not in BLEND_METHODS:
            raise ValueError(f"blend must be one of {list(BLEND_METHODS)}, got {self.blend!r}")
        if self.out_of_box not in OUT_OF_BOX_POLICIES:
            raise ValueError(f"out_of_box must be one of {list(OUT_OF_BOX_POLICIES)}, got {self.out_of_box!r}")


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

    def __init__(self, rom: ReducedOrderModel, options: SimulationOptions | None = None, **kwargs):
        if options is None:
            options = SimulationOptions(**kwargs)
        elif kwargs:
            raise TypeError("pass either options or keyword options, not both")
        self.rom = rom
        self.options = options
        key = VARIANTS[options.variant]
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
        # (m, L, S, p): one contiguous block per mode, so each step is m axpy's
        self._conv = SignedConvolution(
            np.ascontiguousarray(rom.step_plus.transpose(1, 2, 0, 3)),
            np.ascontiguousarray(rom.step_minus.transpose(1, 2, 0, 3)),
        )
        self._blend = MachBlend(rom.step_machs, options.blend) if self._mach_idx is not None else None
        self._one_weight = np.ones(1)
        self._lo, self._hi = rom.box_lo, rom.box_hi
        self._delta = rom.delta
        self._x = np.zeros(self._nc + self._m)
        self._x_eval = np.zeros(self._nc + self._m)
        self._fc_s = np.zeros(self._p)
        self._work = {}
        if self._corr is not None:
            for per_region in self._corr.surfaces:
                for surf in per_region:
                    self._work[id(surf)] = surf.workspace()
        self._ylin_s = np.zeros((S, self._p))
        self.n = 0

    # -- state --------------------------------------------------------------
    def reset(self) -> None:
        """Back to rest: undeformed, no history."""
        self._conv.reset()
        self.n = 0

    def state(self) -> dict[str, np.ndarray]:
        """A snapshot of the run's state; ``load_state`` resumes it bit for bit."""
        return self._conv.state()

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        self._conv.load_state(dict(state))
        self.n = self._conv.n

    # -- stepping -----------------------------------------------------------
    def step(self, conditions: Mapping[str, float] | Sequence[float] | np.ndarray | None, q) -> StepResult:
        """Advance one time step with flight ``conditions`` and modal inputs ``q``."""
        c = self._conditions_row(conditions)
        qv = self._modes_row(q)
        mask = self._check(c, qv, where="")
        out = {k: np.empty(self._p) for k in ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0")}
        weights = np.empty(self._conv.channels[0])
        var = np.empty(self._p) if self.options.fc_variance else None
        self._advance(c, qv, out, weights, var)
        return StepResult(n=self.n, weights=weights, out_of_box=mask, fc_variance=var, **out)

    def run(self, conditions, q) -> RunResult:
        """Advance ``N`` steps: ``conditions`` ``(N, n_conditions)`` or a mapping of ``(N,)`` arrays, ``q`` ``(N, m)``.

        All rows are checked before the state moves, so a bad row leaves the run untouched.
        """
        qa = np.asarray(q, dtype=np.float64)
        if qa.ndim == 1 and self._m == 1:
            qa = qa[:, None]
        if qa.ndim != 2 or qa.shape[1] != self._m:
            raise InputError(f"q must have shape (N, {self._m}) for modes {list(self.rom.modes)}, got {qa.shape}")
        N = qa.shape[0]
        ca = self._conditions_table(conditions, N)
        masks = np.zeros(N, dtype=np.int64)
        for i in range(N):
            masks[i] = self._check(ca[i], qa[i], where=f"row {i}: ")
        S, p = self._conv.channels
        res = {k: np.empty((N, p)) for k in ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0")}
        weights = np.empty((N, S))
        var = np.empty((N, p)) if self.options.fc_variance else None
        for i in range(N):
            self._advance(
                ca[i], qa[i], {k: v[i] for k, v in res.items()}, weights[i], None if var is None else var[i]
            )
        names = {"outputs": self.rom.outputs, "modes": self.rom.modes, "conditions": self.rom.conditions}
        return RunResult(weights=weights, out_of_box=masks, fc_variance=var, names=names, **res)

    # -- internals ----------------------------------------------------------
    def _advance(self, c: np.ndarray, q: np.ndarray, out: Mapping[str, np.ndarray], weights: np.ndarray, var) -> None:
        x, xe = self._x, self._x_eval
        x[: self._nc] = c
        x[self._nc :] = q
        if self.options.out_of_box == "extrapolate":
            xe[:] = x
        else:
            np.clip(x, self._lo, self._hi, out=xe)
        y_conv_s = self._conv.push(q)  # (S, p)
        self.n = self._conv.n
        if self._mach_idx is None:
            mach = None
            w = self._one_weight
        else:
            mach = float(xe[self._mach_idx])
            w = self._blend.weights(mach)
        weights[:] = w
        self._q0(mach, out["q0"])
        ylin_s = self._conv.settled(q, out=self._ylin_s)
        y_corr, fc, y_conv, y_lin = out["y_corr"], out["fc"], out["y_conv"], out["y_lin"]
        y_corr.fill(0.0)
        fc.fill(0.0)
        y_conv.fill(0.0)
        y_lin.fill(0.0)
        if var is not None:
            var.fill(0.0)
        delta, fc_s = self._delta, self._fc_s
        for s in range(w.size):
            ws = w[s]
            if ws == 0.0:
                continue
            ycs = y_conv_s[s]
            if self._corr is None:
                fc_s.fill(1.0)
                y_corr += ws * ycs
            else:
                surf = self._corr.surfaces[s][self._corr.region_of(mach) if mach is not None else 0]
                surf.predict_into(xe, fc_s, self._work[id(surf)])
                y_corr += ws * (fc_s * (ycs + delta) - delta)
                if var is not None:
                    var += ws * surf.variance(xe[None, :])[0]
            fc += ws * fc_s
            y_conv += ws * ycs
            y_lin += ws * ylin_s[s]
        np.add(out["q0"], y_corr, out=out["outputs"])

    def _q0(self, mach: float | None, out: np.ndarray) -> None:
        grid, vals = self.rom.q0_machs, self.rom.q0_values
        if mach is None or grid.size == 1:
            out[:] = vals[0]
            return
        j = int(np.searchsorted(grid, mach, side="right")) - 1
        j = min(max(j, 0), grid.size - 2)
        t = (mach - grid[j]) / (grid[j + 1] - grid[j])
        if self.options.out_of_box != "extrapolate":
            t = min(max(t, 0.0), 1.0)
        np.subtract(vals[j + 1], vals[j], out=out)
        out *= t
        out += vals[j]

    def _check(self, c: np.ndarray, q: np.ndarray, where: str) -> int:
        if not np.all(np.isfinite(c)):
            bad = [n for n, v in zip(self.rom.conditions, c) if not np.isfinite(v)]
            raise InputError(f"{where}condition(s) {', '.join(bad)} must be finite numbers")
        if not np.all(np.isfinite(q)):
            bad = [n for n, v in zip(self.rom.modes, q) if not np.isfinite(v)]
            raise InputError(f"{where}mode input(s) {', '.join(bad)} must be finite numbers")
        nc = self._nc
        mask = 0
        for k in range(nc + self._m):
            v = c[k] if k < nc else q[k - nc]
            if v < self._lo[k] or v > self._hi[k]:
                mask |= 1 << k
        if mask and self.options.out_of_box == "error":
            names = [self.rom.inputs[k] for k in range(nc + self._m) if mask >> k & 1]
            detail = ", ".join(
                f"{n}={(c[k] if k < nc else q[k - nc]):g} not in [{self._lo[k]:g}, {self._hi[k]:g}]"
                for k, n in ((self.rom.inputs.index(n), n) for n in names)
            )
            raise OutOfBoxError(f"{where}input outside the ROM's sampled box: {detail}", names)
        return mask

    def _conditions_row(self, conditions) -> np.ndarray:
        names = self.rom.conditions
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
