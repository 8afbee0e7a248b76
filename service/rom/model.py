"""The reduced-order model: everything the online evaluator needs, nothing of how it was built.

A ROM holds, per step-response Mach ``Ms`` (seed sec. 2.2, 5.4):

* the response offsets (``Q - Q0(Ms)``) to a +1 and a -1 unit step of each mode,
  ``step_plus`` / ``step_minus`` of shape ``(S, m, L, p)``, settled at index ``L-1``;
* correction-factor kriging surfaces (sec. 2.3), per named correction set
  (``"fom"``: sampled from the full-order model), per ``Ms`` and per Mach
  region, each over the inputs ``(conditions..., modes...)``;

and, shared: the steady undeformed values ``Q0`` on a Mach grid, the offset
``delta`` per output (eq. 2.10, app. C), the sampled box, names and ``dt``, and
provenance. Instances are immutable; ``content_hash`` identifies the numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..online.kriging import KrigingSurfaces
from ..online.unsteady_correction import UnsteadyCorrection

__all__ = ["ReducedOrderModel", "CorrectionSet", "RomError"]


class RomError(ValueError):
    """A ROM that is inconsistent, or a ROM file that cannot be loaded."""


@dataclass(frozen=True, eq=False)
class CorrectionSet:
    """Correction-factor surfaces ``f_c`` (eq. 2.10) for every ``Ms`` and Mach region.

    ``region_edges`` (``R+1``, increasing) split the blend condition into
    regions; ``surfaces[s][r]`` covers region ``r`` for step-response Mach ``s``,
    one surface per output. With no blend condition there is one region and
    ``region_edges`` is ``[-inf, inf]``.
    """

    region_edges: np.ndarray
    surfaces: tuple[tuple[KrigingSurfaces, ...], ...]
    source: str = "fom"  # what the samples came from: "fom" (ROM C) or "simplified" (ROM B)

    def region_of(self, mach: float) -> int:
        edges = self.region_edges
        r = int(np.searchsorted(edges, mach, side="right")) - 1
        return min(max(r, 0), edges.size - 2)


@dataclass(frozen=True, eq=False)
class ReducedOrderModel:
    name: str
    conditions: tuple[str, ...]
    modes: tuple[str, ...]
    outputs: tuple[str, ...]
    dt: float
    box_lo: np.ndarray  # (n_conditions + m,) lower corner of the sampled box
    box_hi: np.ndarray  # (n_conditions + m,)
    step_machs: np.ndarray  # (S,) blend-condition values of the step responses (NaN placeholder when none)
    step_plus: np.ndarray  # (S, m, L, p)
    step_minus: np.ndarray  # (S, m, L, p)
    q0_machs: np.ndarray  # (G,) increasing
    q0_values: np.ndarray  # (G, p)
    delta: np.ndarray  # (p,)
    corrections: Mapping[str, CorrectionSet] = field(default_factory=dict)
    provenance: Mapping[str, Any] = field(default_factory=dict)
    content_hash: str = ""
    unsteady: UnsteadyCorrection | None = None  # correction-factor scheme; None: the seed's steady form

    @property
    def blend_condition(self) -> str | None:
        """The condition blended over and tabulated for ``Q0`` (``"mach"``), if any."""
        if "mach" in self.conditions:
            return "mach"
        return self.conditions[0] if self.conditions else None

    @property
    def inputs(self) -> tuple[str, ...]:
        """Names of the kriging dimensions, in order: conditions, then modes."""
        return self.conditions + self.modes

    @property
    def memory_length(self) -> int:
        return int(self.step_plus.shape[2])

    def box(self) -> dict[str, tuple[float, float]]:
        return {n: (float(lo), float(hi)) for n, lo, hi in zip(self.inputs, self.box_lo, self.box_hi)}

    def validate(self) -> "ReducedOrderModel":
        """Check shapes, names and finiteness; raise :class:`RomError` naming what is wrong."""
        m, p, nc = len(self.modes), len(self.outputs), len(self.conditions)
        d = nc + m
        if m == 0 or p == 0:
            raise RomError("a ROM needs at least one mode and one output")
        for names, what in ((self.conditions, "conditions"), (self.modes, "modes"), (self.outputs, "outputs")):
            if len(set(names)) != len(names):
                raise RomError(f"duplicate names in {what}: {list(names)}")
        if len(set(self.inputs)) != d:
            raise RomError("a condition and a mode share a name")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise RomError(f"dt must be a positive number, got {self.dt}")

        def arr(name: str, shape: tuple[int | None, ...], finite: bool = True) -> np.ndarray:
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != np.float64:
                raise RomError(f"{name} must be a float64 array")
            if a.ndim != len(shape) or any(s is not None and s != t for s, t in zip(shape, a.shape)):
                want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
                raise RomError(f"{name} has shape {a.shape}, expected {want}")
            if finite and not np.all(np.isfinite(a)):
                raise RomError(f"{name} holds NaN or infinite values")
            return a

        arr("box_lo", (d,))
        arr("box_hi", (d,))
        if np.any(self.box_hi < self.box_lo):
            raise RomError("box_hi is below box_lo")
        machs = arr("step_machs", (None,), finite=self.blend_condition is not None)
        S = machs.size
        if S == 0:
            raise RomError("a ROM needs step responses at one step-response Mach at least")
        if S > 1 and np.any(np.diff(machs) <= 0):
            raise RomError(f"step-response Machs must be strictly increasing, got {machs.tolist()}")
        sp = arr("step_plus", (S, m, None, p))
        arr("step_minus", sp.shape)
        if sp.shape[2] < 1:
            raise RomError("step responses are empty")
        g = arr("q0_machs", (None,))
        arr("q0_values", (g.size, p))
        if g.size == 0 or (g.size > 1 and np.any(np.diff(g) <= 0)):
            raise RomError("q0_machs must be a non-empty, strictly increasing grid")
        dl = arr("delta", (p,))
        if np.any(dl < 0):
            raise RomError("delta must be non-negative")
        for key, cs in self.corrections.items():
            if len(cs.surfaces) != S:
                raise RomError(f"correction set '{key}' has surfaces for {len(cs.surfaces)} step Machs, expected {S}")
            R = cs.region_edges.size - 1
            if R < 1 or np.any(np.diff(cs.region_edges) <= 0):
                raise RomError(f"correction set '{key}' has bad region edges {cs.region_edges.tolist()}")
            for s, per_region in enumerate(cs.surfaces):
                if len(per_region) != R:
                    raise RomError(f"correction set '{key}', step Mach {s}: {len(per_region)} regions, expected {R}")
                for r, surf in enumerate(per_region):
                    n_out, n_dim = surf.theta.shape
                    if n_out != p or n_dim != d:
                        raise RomError(
                            f"correction set '{key}' surface ({s},{r}) is over {n_dim} inputs for {n_out} outputs, "
                            f"expected {d} inputs ({', '.join(self.inputs)}) and {p} outputs"
                        )
        if self.unsteady is not None:
            try:
                self.unsteady.validate(self)
            except ValueError as e:
                raise RomError(str(e)) from None
        return self
