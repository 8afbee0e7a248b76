"""ROM variant A: the correction factor computed directly from a simplified model at every step (seed table 3.4).

``DirectCorrection(rom, model)`` is the ``fc_source`` of
``Simulation(rom, variant="A", fc_source=...)``: at the step's inputs
``x = (conditions..., modes...)`` and step-response Mach index ``s`` it writes

    f_c = (y_nonlin + delta) / (y_lin + delta)                     (eq. 2.10)

with, by default (``baseline="model"``), the simplified model's own deviation:

    y_nonlin = model.steady(M, q) - model.steady(M, 0)
    y_lin    = sum_i (q_i+ U+_i + q_i- U-_i),   U+-_i = model.steady(Ms[s], +-e_i) - model.steady(Ms[s], 0)

(``U-`` = ``-U+`` when the ROM's ``H-`` is ``-H+``, i.e. it had + steps
only). These are the numbers the builder fits variant B's kriging surfaces to
from a campaign with the simplified model's baseline
(:class:`..campaign.campaign.SourceBaseline`), so A is B without the kriging
interpolation error (and without its speed).

``baseline="rom"`` is the form before issue 5 (and of B from campaigns
without a baseline): ``y_nonlin = model.steady(M, q) - Q0_rom(M)`` (the ROM's
``Q0`` table, ``builder.q0_at``) and ``y_lin`` from the ROM's settled step
responses ``H+-_i[inf]`` at ``Ms[s]``. Whatever the simplified model gets
wrong about ``Q0`` or about the linear slope then enters ``f_c`` as if it were
nonlinearity (``f_c != 1`` at ``q = 0``), which dominates small-amplitude runs
(docs/decisions.md, "Variant B's baseline").
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..fom import create_model
from ..fom.interface import FullOrderModel
from ..rom.formulas import correction_factor
from ..rom.model import ReducedOrderModel

__all__ = ["DirectCorrection"]


class DirectCorrection:
    """``fc_source(s, x, out)`` for variant A from ``model``'s steady solve (a model object or its settings)."""

    def __init__(self, rom: ReducedOrderModel, model: FullOrderModel | dict[str, Any], *, baseline: str = "model"):
        if baseline not in ("rom", "model"):
            raise ValueError(f"baseline must be 'model' (the model's own Q0 and unit responses) or 'rom' (the ROM's "
                             f"Q0 table and step responses), got {baseline!r}")
        self.baseline = baseline
        if not isinstance(model, FullOrderModel):
            model = create_model(model)
        info = model.info
        for what, ours, theirs in (("conditions", rom.conditions, info.conditions), ("modes", rom.modes, info.modes),
                                   ("outputs", rom.outputs, info.outputs)):
            if tuple(ours) != tuple(theirs):
                raise ValueError(f"variant A: the simplified model's {what} {list(theirs)} differ from the ROM's "
                                 f"{list(ours)}")
        if model.steady(dict(zip(rom.conditions, rom.box_lo[: len(rom.conditions)])),
                        np.zeros(len(rom.modes))) is None:
            raise ValueError(f"variant A needs a model with a steady solve; {info.name!r} has none")
        self.rom = rom
        self.model = model
        self._nc = len(rom.conditions)
        self._delta = rom.delta
        self._mach = rom.conditions.index(rom.blend_condition) if rom.blend_condition else None
        self._last_x: np.ndarray | None = None
        self._last_nl = np.zeros(len(rom.outputs))
        self._q0_cond: np.ndarray | None = None  # conditions of the remembered own Q0
        self._q0 = np.zeros(len(rom.outputs))
        self.calls = 0  # steady solves at the step's inputs (one per distinct input row)
        if baseline == "rom":
            self._settled_p = np.ascontiguousarray(rom.step_plus[:, :, -1, :])  # (S, m, p)
            self._settled_m = np.ascontiguousarray(rom.step_minus[:, :, -1, :])
        else:
            self._settled_p, self._settled_m = self._own_unit_responses()

    def _own_unit_responses(self) -> tuple[np.ndarray, np.ndarray]:
        """``U+-`` (S, m, p): the model's settled outputs at ``+-e_i`` minus its own ``Q0``, at each ``Ms``."""
        rom, m = self.rom, len(self.rom.modes)
        mirrored = np.array_equal(rom.step_minus, -rom.step_plus)  # the ROM had + steps only: H- = -H+
        plus = np.empty((rom.step_machs.size, m, len(rom.outputs)))
        minus = np.empty_like(plus)
        for s, ms in enumerate(rom.step_machs):
            cond = {n: float(v) for n, v in zip(rom.conditions, [ms, *rom.box_lo[1 : self._nc]])}
            q0 = np.asarray(self.model.steady(cond, np.zeros(m)), dtype=np.float64)
            for i, e in enumerate(np.eye(m)):
                plus[s, i] = np.asarray(self.model.steady(cond, e), dtype=np.float64) - q0
                minus[s, i] = -plus[s, i] if mirrored else np.asarray(self.model.steady(cond, -e), dtype=np.float64) - q0
        return plus, minus

    def y_nonlin(self, x: np.ndarray) -> np.ndarray:
        """``steady(M, q) - Q0(M)`` (p,) at inputs ``x``; the last row is remembered (the blend asks once per Ms)."""
        if self._last_x is not None and np.array_equal(x, self._last_x):
            return self._last_nl
        cond = {n: float(x[k]) for k, n in enumerate(self.rom.conditions)}
        y = np.asarray(self.model.steady(cond, x[self._nc :]), dtype=np.float64)
        if self.baseline == "model":
            if self._q0_cond is None or not np.array_equal(x[: self._nc], self._q0_cond):  # Mach held: solve once
                self._q0 = np.asarray(self.model.steady(cond, np.zeros(len(self.rom.modes))), dtype=np.float64)
                self._q0_cond = np.array(x[: self._nc], dtype=np.float64, copy=True)
            y0 = self._q0
        elif self._mach is None:
            y0 = self.rom.q0_values[0]
        else:
            y0 = self.rom.q0_at(float(x[self._mach]))
        self._last_nl = y - y0
        self._last_x = np.array(x, dtype=np.float64, copy=True)
        self.calls += 1
        return self._last_nl

    def y_lin(self, s: int, q: np.ndarray) -> np.ndarray:
        """Sign-aware superposition of the settled unit responses (own or the ROM's) at step Mach ``s`` (p,)."""
        return np.maximum(q, 0.0) @ self._settled_p[s] + np.maximum(-q, 0.0) @ self._settled_m[s]

    def __call__(self, s: int, x: np.ndarray, out: np.ndarray) -> None:
        y_nl = self.y_nonlin(x)
        y_lin = self.y_lin(s, x[self._nc :])
        correction_factor(y_nl, y_lin, self._delta, out=out)  # eq. 2.10
