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

from .formulas import interp_rows, region_index
from .surfaces import KrigingSurfaces
from .unsteady import UnsteadyCorrection

__all__ = ["ReducedOrderModel", "CorrectionSet", "RomError", "q0_at", "DT_MIN", "DT_MAX", "MAX_MAGNITUDE", "MIN_SCALE",
           "MAX_NAME_LENGTH"]

#: the time step a ROM may have, in seconds (both ends included)
DT_MIN, DT_MAX = 1e-9, 10.0
#: every stored number, in absolute value, is at most this (products of two stay far from overflow)
MAX_MAGNITUDE = 1e100
#: the kriging standardisation scales (``x_scale``, ``y_std``, divisors) are at least this
MIN_SCALE = 1e-100
#: names (ROM, conditions, modes, outputs, correction sets): 1 to this many printable characters
MAX_NAME_LENGTH = 256
_MAX_MESSAGE = 600


def _one_line(msg: str) -> str:
    """``msg`` on one line (control characters escaped) and of bounded length: it goes to logs and stderr."""
    out = "".join(c if c.isprintable() else repr(c)[1:-1] for c in msg)
    return out if len(out) <= _MAX_MESSAGE else out[: _MAX_MESSAGE - 3] + "..."


class RomError(ValueError):
    """A ROM that is inconsistent, or a ROM file that cannot be loaded. The message is always one line."""

    def __init__(self, *args: object) -> None:
        if len(args) == 1 and isinstance(args[0], str):
            args = (_one_line(args[0]),)
        super().__init__(*args)


def _show(a: np.ndarray, n: int = 6) -> str:
    """A short rendering of an array for an error message."""
    v = np.asarray(a).ravel()
    body = ", ".join(repr(float(x)) for x in v[:n])
    return f"[{body}{', ...' if v.size > n else ''}] ({v.size} values)" if v.size > n else f"[{body}]"


def _check_name(name: object, what: str) -> None:
    if not isinstance(name, str) or not 0 < len(name) <= MAX_NAME_LENGTH or not name.isprintable():
        shown = repr(name)[:40] if isinstance(name, str) else type(name).__name__
        raise RomError(f"{what} must be 1 to {MAX_NAME_LENGTH} printable characters, got {shown}")


def _check_bounded(a: np.ndarray, what: str) -> None:
    """Finite values, at most MAX_MAGNITUDE in absolute value."""
    if a.size and not np.all(np.isfinite(a)):
        raise RomError(f"{what} holds NaN or infinite values")
    if a.size and float(np.max(np.abs(a))) > MAX_MAGNITUDE:
        raise RomError(f"{what} holds values beyond +-{MAX_MAGNITUDE:g}")


def _check_surface(surf: KrigingSurfaces, what: str) -> None:
    """The numbers of a kriging surface beyond what KrigingSurfaces itself checks (finite, shapes, > 0)."""
    for name in ("x_train", "y_train", "x_offset", "x_scale", "y_mean", "y_std", "theta", "beta", "gamma", "sigma2"):
        _check_bounded(np.asarray(getattr(surf, name)), f"{what}: kriging '{name}'")
    for name in ("x_scale", "y_std"):
        if not np.all(np.asarray(getattr(surf, name)) >= MIN_SCALE):
            raise RomError(f"{what}: kriging '{name}' must be >= {MIN_SCALE:g}")
    if not np.all(np.asarray(surf.theta) > 0.0):
        raise RomError(f"{what}: kriging 'theta' must be > 0")
    if not np.all(np.asarray(surf.sigma2) >= 0.0):
        raise RomError(f"{what}: kriging 'sigma2' must be >= 0")
    nugget, power = float(surf.nugget), float(surf.power)
    if not (np.isfinite(nugget) and 0.0 <= nugget <= MAX_MAGNITUDE):
        raise RomError(f"{what}: kriging 'nugget' must be finite and >= 0, got {nugget!r}")
    if not (np.isfinite(power) and 0.0 < power <= 2.0):
        raise RomError(f"{what}: kriging 'power' must be in (0, 2], got {power!r}")


def q0_at(q0_machs: np.ndarray, q0_values: np.ndarray, mach: np.ndarray | float) -> np.ndarray:
    """``Q0`` interpolated linearly on the grid (held constant past its ends), shape ``(..., p)``.

    ``rom.formulas.interp_rows``: numpy ``interp``'s arithmetic, so the same bits as ``np.interp`` per column.
    """
    mach = np.asarray(mach, dtype=np.float64)
    xp = np.ascontiguousarray(q0_machs, dtype=np.float64)
    fp = np.ascontiguousarray(q0_values, dtype=np.float64)
    return interp_rows(xp, fp, np.ascontiguousarray(mach.reshape(-1)), False).reshape(mach.shape + fp.shape[1:])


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
        """The region of ``mach`` (outside the edges, the nearest end region): ``rom.formulas.region_index``."""
        return int(region_index(np.ascontiguousarray(self.region_edges, dtype=np.float64), float(mach)))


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

    def q0_at(self, mach: np.ndarray | float) -> np.ndarray:
        """``Q0(mach)`` off the ROM's table, shape ``(..., p)`` (:func:`q0_at`)."""
        return q0_at(self.q0_machs, self.q0_values, mach)

    def box(self) -> dict[str, tuple[float, float]]:
        return {n: (float(lo), float(hi)) for n, lo, hi in zip(self.inputs, self.box_lo, self.box_hi)}

    def validate(self) -> "ReducedOrderModel":
        """Check names, shapes, finiteness and ranges; raise :class:`RomError` naming what is wrong.

        Every number the evaluator uses is finite and at most ``MAX_MAGNITUDE``
        in absolute value; ``dt`` lies in ``[DT_MIN, DT_MAX]`` s; the box is
        ordered; the step-response Machs, the ``Q0`` grid and the Mach-region
        edges strictly increase (edges finite when the ROM has a blend
        condition); ``delta`` is > 0; kriging scales are >= ``MIN_SCALE`` and
        hyperparameters > 0 (``theta``), >= 0 (``sigma2``, ``nugget``), in (0, 2]
        (``power``); lag functions lie in [0, 1].
        """
        _check_name(self.name, "the ROM name")
        m, p, nc = len(self.modes), len(self.outputs), len(self.conditions)
        d = nc + m
        if m == 0 or p == 0:
            raise RomError("a ROM needs at least one mode and one output")
        for names, what in ((self.conditions, "conditions"), (self.modes, "modes"), (self.outputs, "outputs")):
            for n in names:
                _check_name(n, f"a name in {what}")
            if len(set(names)) != len(names):
                raise RomError(f"duplicate names in {what}: {list(names)[:20]}")
        if len(set(self.inputs)) != d:
            raise RomError("a condition and a mode share a name")
        dt = self.dt
        if isinstance(dt, bool) or not isinstance(dt, (int, float, np.floating)) \
                or not (np.isfinite(dt) and DT_MIN <= dt <= DT_MAX):
            raise RomError(f"dt must be a number of seconds in [{DT_MIN:g}, {DT_MAX:g}], got {dt!r}")
        if not isinstance(self.provenance, Mapping):
            raise RomError(f"provenance must be a mapping, got {type(self.provenance).__name__}")
        camp = self.provenance.get("campaign")
        if camp is not None and not isinstance(camp, Mapping):
            raise RomError(f"provenance 'campaign' must be a mapping, got {type(camp).__name__}")

        def arr(name: str, shape: tuple[int | None, ...], finite: bool = True) -> np.ndarray:
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != np.float64:
                raise RomError(f"{name} must be a float64 array")
            if a.ndim != len(shape) or any(s is not None and s != t for s, t in zip(shape, a.shape)):
                want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
                raise RomError(f"{name} has shape {a.shape}, expected {want}")
            if finite:
                _check_bounded(a, name)
            return a

        lo, hi = arr("box_lo", (d,)), arr("box_hi", (d,))
        if np.any(hi < lo):
            k = int(np.flatnonzero(hi < lo)[0])
            raise RomError(f"box_hi is below box_lo for '{self.inputs[k]}' ({hi[k]!r} < {lo[k]!r})")
        machs = arr("step_machs", (None,), finite=self.blend_condition is not None)
        S = machs.size
        if S == 0:
            raise RomError("a ROM needs step responses at one step-response Mach at least")
        if self.blend_condition is None:
            _check_bounded(machs[np.isfinite(machs)], "step_machs")  # a NaN placeholder is allowed
        if S > 1 and not np.all(np.diff(machs) > 0):
            raise RomError(f"step-response Machs must be strictly increasing, got {_show(machs)}")
        sp = arr("step_plus", (S, m, None, p))
        arr("step_minus", sp.shape)
        if sp.shape[2] < 1:
            raise RomError("step responses are empty")
        g = arr("q0_machs", (None,))
        arr("q0_values", (g.size, p))
        if g.size == 0 or (g.size > 1 and not np.all(np.diff(g) > 0)):
            raise RomError(f"q0_machs must be a non-empty, strictly increasing grid, got {_show(g)}")
        dl = arr("delta", (p,))
        if not np.all(dl > 0):
            raise RomError(f"delta must be > 0, got {_show(dl)}")
        if not isinstance(self.corrections, Mapping):
            raise RomError("corrections must be a mapping of correction sets")
        for key, cs in self.corrections.items():
            _check_name(key, "a correction-set name")
            where = f"correction set '{key}'"
            if not isinstance(cs.source, str) or len(cs.source) > MAX_NAME_LENGTH:
                raise RomError(f"{where} has a bad source")
            if len(cs.surfaces) != S:
                raise RomError(f"{where} has surfaces for {len(cs.surfaces)} step Machs, expected {S}")
            edges = cs.region_edges
            if not isinstance(edges, np.ndarray) or edges.dtype != np.float64 or edges.ndim != 1:
                raise RomError(f"{where}: region_edges must be a 1-D float64 array")
            R = edges.size - 1
            bad = R < 1 or np.any(np.isnan(edges)) or not np.all(np.diff(edges) > 0)
            if self.blend_condition is not None:
                bad = bad or not np.all(np.isfinite(edges)) or float(np.max(np.abs(edges))) > MAX_MAGNITUDE
            elif R != 1:  # without a blend condition there is one region (the edges are [-inf, inf])
                bad = True
            if bad:
                raise RomError(f"{where} has bad region edges {_show(edges)} (they must be finite and strictly "
                               "increasing" + ("" if self.blend_condition is not None else ", one region") + ")")
            for s, per_region in enumerate(cs.surfaces):
                if len(per_region) != R:
                    raise RomError(f"{where}, step Mach {s}: {len(per_region)} regions, expected {R}")
                for r, surf in enumerate(per_region):
                    if not isinstance(surf, KrigingSurfaces):
                        raise RomError(f"{where} surface ({s},{r}) is not a kriging surface")
                    n_out, n_dim = surf.theta.shape
                    if n_out != p or n_dim != d:
                        raise RomError(
                            f"{where} surface ({s},{r}) is over {n_dim} inputs for {n_out} outputs, "
                            f"expected {d} inputs ({', '.join(self.inputs)}) and {p} outputs"
                        )
                    _check_surface(surf, f"{where} surface ({s},{r})")
        if self.unsteady is not None:
            try:
                self.unsteady.validate(self)
            except ValueError as e:
                raise RomError(str(e)) from None
            self._validate_unsteady_ranges()
        return self

    def _validate_unsteady_ranges(self) -> None:
        """What ``UnsteadyCorrection.validate`` leaves: magnitudes, the anchored form's numbers, the surfaces' ranges."""
        uc = self.unsteady
        for key, rs in uc.residuals.items():
            where = f"unsteady residuals of '{key}'"
            _check_bounded(rs.z_lo, f"{where}: z_lo")
            _check_bounded(rs.z_hi, f"{where}: z_hi")
            for s, row in enumerate(rs.surfaces):
                for r, surf in enumerate(row):
                    _check_surface(surf, f"{where} surface ({s},{r})")
            if rs.anchors is None:
                continue
            taper = rs.anchor_taper
            if isinstance(taper, bool) or not isinstance(taper, (int, float, np.floating)) \
                    or not (np.isfinite(taper) and 0.0 < taper <= 1.0):
                raise RomError(f"{where}: anchor_taper must be in (0, 1], got {taper!r}")
            for s, row in enumerate(rs.anchors):
                for r, surf in enumerate(row):
                    if surf is None:
                        continue
                    _check_surface(surf, f"{where} anchor ({s},{r})")
                    ms, w = float(rs.anchor_mach[s, r]), float(rs.anchor_width[s, r])
                    if not (np.isfinite(ms) and abs(ms) <= MAX_MAGNITUDE):
                        raise RomError(f"{where}: anchor_mach ({s},{r}) must be finite, got {ms!r}")
                    if not (np.isfinite(w) and MIN_SCALE <= w <= MAX_MAGNITUDE):
                        raise RomError(f"{where}: anchor_width ({s},{r}) must be finite and > 0, got {w!r}")
                    if not w * float(taper) >= MIN_SCALE:  # the taper divides by their product
                        raise RomError(f"{where}: anchor_width x anchor_taper ({s},{r}) is below {MIN_SCALE:g}")
