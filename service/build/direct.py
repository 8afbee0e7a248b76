"""ROM variant A: the correction factor computed directly from a simplified model at every step (seed table 3.4).

``DirectCorrection(rom, model)`` is the ``fc_source`` of
``Simulation(rom, variant="A", fc_source=...)``: at the step's inputs
``x = (conditions..., modes...)`` and step-response Mach index ``s`` it writes

    f_c = (y_nonlin + delta) / (y_lin + delta)                     (eq. 2.10)

with ``y_nonlin = model.steady(M, q) - Q0(M)`` (the ROM's ``Q0`` table,
interpolated linearly as the builder does, ``builder.q0_at``; or, with
``baseline="model"``, the simplified model's own undeformed value
``model.steady(M, 0)``) and
``y_lin = sum_i (q_i+ H+_i[inf] + q_i- H-_i[inf])`` from the ROM's settled
step responses at ``Ms[s]`` (sign-aware, as the convolution). These are the
numbers the builder fits the kriging surfaces of variant B to, so A is B
without the kriging interpolation error (and without its speed).

Why ``baseline="model"`` exists: when the simplified model's ``Q0`` differs
from the full-order one (third- against full-order piston theory on the
wedge: a few percent of ``cl``), ``steady - Q0_fom`` carries that constant
difference into ``y_nonlin``, and at ``q = 0`` ``f_c != 1``; the ROM is then
offset by ``Q0_simplified - Q0_fom``, which dominates small-amplitude runs.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..fom import create_model
from ..fom.interface import FullOrderModel
from ..rom.model import ReducedOrderModel
from .builder import q0_at

__all__ = ["DirectCorrection"]


class DirectCorrection:
    """``fc_source(s, x, out)`` for variant A from ``model``'s steady solve (a model object or its settings)."""

    def __init__(self, rom: ReducedOrderModel, model: FullOrderModel | dict[str, Any], *, baseline: str = "rom"):
        if baseline not in ("rom", "model"):
            raise ValueError(f"baseline must be 'rom' (the ROM's Q0 table) or 'model' (the model's own), got {baseline!r}")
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
        self._settled_p = np.ascontiguousarray(rom.step_plus[:, :, -1, :])  # (S, m, p)
        self._settled_m = np.ascontiguousarray(rom.step_minus[:, :, -1, :])
        self._delta = rom.delta
        self._mach = rom.conditions.index(rom.blend_condition) if rom.blend_condition else None
        self._last_x: np.ndarray | None = None
        self._last_nl = np.zeros(len(rom.outputs))
        self.calls = 0  # steady solves done (one per distinct input row)

    def y_nonlin(self, x: np.ndarray) -> np.ndarray:
        """``steady(M, q) - Q0(M)`` (p,) at inputs ``x``; the last row is remembered (the blend asks once per Ms)."""
        if self._last_x is not None and np.array_equal(x, self._last_x):
            return self._last_nl
        cond = {n: float(x[k]) for k, n in enumerate(self.rom.conditions)}
        y = np.asarray(self.model.steady(cond, x[self._nc :]), dtype=np.float64)
        if self.baseline == "model":
            y0 = np.asarray(self.model.steady(cond, np.zeros(len(self.rom.modes))), dtype=np.float64)
        elif self._mach is None:
            y0 = self.rom.q0_values[0]
        else:
            y0 = q0_at(self.rom.q0_machs, self.rom.q0_values, float(x[self._mach]))
        self._last_nl = y - y0
        self._last_x = np.array(x, dtype=np.float64, copy=True)
        self.calls += 1
        return self._last_nl

    def y_lin(self, s: int, q: np.ndarray) -> np.ndarray:
        """Sign-aware superposition of the settled step responses at step Mach ``s`` (p,)."""
        return np.maximum(q, 0.0) @ self._settled_p[s] + np.maximum(-q, 0.0) @ self._settled_m[s]

    def __call__(self, s: int, x: np.ndarray, out: np.ndarray) -> None:
        y_nl = self.y_nonlin(x)
        y_lin = self.y_lin(s, x[self._nc :])
        np.divide(y_nl + self._delta, y_lin + self._delta, out=out)
