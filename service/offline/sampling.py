"""Sampling the box (seed sec. 2.3.2, 2.4, table 3.3).

Correction-factor sampling points: a Latin hypercube over the box, plus points
at zero modal amplitude spread along the conditions (where ``f_c = 1``
exactly, anchoring the surfaces). Sinusoidal test cases: a Latin hypercube over
the flight condition, the modal amplitudes and the modal frequencies, each
case driving every mode with ``q_i = d_i sin(omega_i t)`` at constant Mach (or
``d_i (1 - cos(omega_i t)) / 2`` on a one-sided box, app. D); the builder trains
and checks the unsteady correction on them, ``assess/validation.py`` compares
ROMs with their full-order models on them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Mapping, Sequence

import numpy as np

from ..campaign.runner import sinusoid_inputs

__all__ = ["sample_points", "near_zero_points", "latin_hypercube", "SinusoidCase", "sinusoid_cases", "make_case", "one_sided"]


def latin_hypercube(lo: np.ndarray, hi: np.ndarray, n: int, *, criterion: str = "maximin", seed: int = 1) -> np.ndarray:
    """``n`` Latin-hypercube points in the box ``[lo, hi]`` (smt ``LHS``); degenerate dimensions are held at ``lo``."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    x = np.repeat(lo[None, :], n, axis=0)
    live = hi > lo
    if n == 0 or not live.any():
        return x
    from smt.sampling_methods import LHS

    crit = {"correlation": "corr"}.get(criterion, criterion)
    sampler = LHS(xlimits=np.stack([lo[live], hi[live]], axis=1), criterion=crit, seed=seed)
    x[:, live] = sampler(n)
    return x


def sample_points(
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    n_conditions: int,
    n_lhs: int,
    n_zero: int,
    criterion: str = "maximin",
    seed: int = 1,
) -> np.ndarray:
    """Latin-hypercube points followed by ``n_zero`` zero-amplitude points; rows are (conditions..., modes...)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    x = latin_hypercube(lo, hi, n_lhs, criterion=criterion, seed=seed)
    if n_zero > 0:
        z = np.zeros((n_zero, lo.size))
        zero_q = np.clip(0.0, lo[n_conditions:], hi[n_conditions:])
        z[:, n_conditions:] = zero_q
        if n_conditions:
            z[:, :n_conditions] = latin_hypercube(lo[:n_conditions], hi[:n_conditions], n_zero, criterion="center", seed=seed)
            if n_zero > 1:
                z[:, 0] = np.linspace(lo[0], hi[0], n_zero)  # evenly along the blend condition
        x = np.concatenate([x, z])
    if n_conditions == 0 and n_zero > 0:
        x = np.unique(x, axis=0)  # without conditions every zero point is the same point
    return x


def near_zero_points(lo: np.ndarray, hi: np.ndarray, *, n_conditions: int, n: int, fraction: float = 0.05,
                     seed: int = 1) -> np.ndarray:
    """``n`` points near zero modal amplitude (seed sec. 3.2, fig. 3.4): conditions evenly along their range,
    every mode alternately on the positive (even rows) and negative (odd rows) side, at a magnitude between
    ``fraction / 5`` and ``fraction`` of that side's box end (a Latin hypercube). A mode whose box has no
    side of that sign stays at its nearest value to zero."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    x = np.zeros((n, lo.size))
    if n == 0:
        return x
    nc = n_conditions
    m = lo.size - nc
    if nc:
        x[:, 0] = np.linspace(lo[0], hi[0], n) if n > 1 else 0.5 * (lo[0] + hi[0])
        x[:, 1:nc] = 0.5 * (lo[1:nc] + hi[1:nc])
    t = latin_hypercube(np.full(m, fraction / 5), np.full(m, fraction), n, criterion="maximin", seed=seed)
    side = np.where(np.arange(n) % 2 == 0, 1.0, -1.0)[:, None]
    end = np.where(side > 0, np.maximum(hi[nc:], 0.0), np.minimum(lo[nc:], 0.0))  # (n, m)
    x[:, nc:] = np.clip(t * end, lo[nc:], hi[nc:])
    return x


@dataclass(frozen=True)
class SinusoidCase:
    """``q_i = offsets_i + amplitudes_i sin(omegas_i t + phases_i)``, ``t = (n + 1) dt``, at constant conditions.

    Empty ``offsets``/``phases`` mean zeros (the plain sinusoid of table 3.3).
    """

    conditions: tuple[float, ...]
    amplitudes: tuple[float, ...]
    omegas: tuple[float, ...]
    n_steps: int
    offsets: tuple[float, ...] = ()
    phases: tuple[float, ...] = ()

    @property
    def plain(self) -> bool:
        return not any(self.offsets) and not any(self.phases)

    @property
    def peaks(self) -> tuple[float, ...]:
        """The modal amplitude that characterises the case (``d_i``: the sine amplitude, or the one-sided peak)."""
        m = len(self.amplitudes)
        off, ph = self.offsets or (0.0,) * m, self.phases or (0.0,) * m
        return tuple(a + o if p else a for a, o, p in zip(self.amplitudes, off, ph))

    def inputs(self, dt: float) -> np.ndarray:
        """Modal inputs ``(n_steps, m)``, exactly the runner's ``sinusoid_inputs``."""
        return sinusoid_inputs(self.amplitudes, self.omegas, self.n_steps, dt, self.offsets, self.phases)


def one_sided(lo: float, hi: float) -> bool:
    """A box ``[lo, hi]`` that does not straddle zero (and is not the point 0)."""
    return (lo >= 0.0 or hi <= 0.0) and not lo == hi == 0.0


def sinusoid_cases(
    rom,
    n_cases: int,
    *,
    omega: tuple[float, float],
    n_steps: int,
    amplitude_box: dict[str, tuple[float, float]] | None = None,
    seed: int = 7,
    criterion: str = "maximin",
) -> list[SinusoidCase]:
    """``n_cases`` Latin-hypercube cases over conditions, amplitudes (default: the ROM's box) and frequencies."""
    box = dict(rom.box())
    if amplitude_box:
        box.update(amplitude_box)
    nc, m = len(rom.conditions), len(rom.modes)
    lo = np.array([box[n][0] for n in rom.inputs] + [omega[0]] * m)
    hi = np.array([box[n][1] for n in rom.inputs] + [omega[1]] * m)
    x = latin_hypercube(lo, hi, n_cases, criterion=criterion, seed=seed)
    return [
        make_case(rom, tuple(map(float, r[:nc])), tuple(map(float, r[nc : nc + m])), tuple(map(float, r[nc + m :])),
                  n_steps, box=box)
        for r in x
    ]


def make_case(
    rom,
    conditions: Sequence[float],
    peaks: Sequence[float],
    omegas: Sequence[float],
    n_steps: int,
    *,
    box: Mapping[str, tuple[float, float]] | None = None,
) -> SinusoidCase:
    """The case with modal amplitudes ``peaks``: ``d sin(omega t)``, or ``d (1 - cos(omega t)) / 2`` on
    modes whose box (default: the ROM's) is one-sided."""
    box = dict(rom.box()) if box is None else box
    sided = [one_sided(*box[n]) for n in rom.modes]
    case = SinusoidCase(tuple(map(float, conditions)), tuple(map(float, peaks)), tuple(map(float, omegas)), int(n_steps))
    if not any(sided):
        return case
    # d (1 - cos wt) / 2 = d/2 + d/2 sin(wt - pi/2): from rest to d and back (app. D)
    return SinusoidCase(
        case.conditions,
        tuple(float(v / 2 if sd else v) for v, sd in zip(case.amplitudes, sided)),
        case.omegas, case.n_steps,
        offsets=tuple(float(v / 2 if sd else 0.0) for v, sd in zip(case.amplitudes, sided)),
        phases=tuple(-np.pi / 2 if sd else 0.0 for sd in sided),
    )
