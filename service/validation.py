"""ROM against its full-order model on sinusoidal test cases (seed sec. 2.4, 2.6.2, 3.2.2).

Test cases are a Latin hypercube over the flight condition, the modal
amplitudes and the modal frequencies (table 3.3); each case drives every mode
with ``q_i = d_i sin(omega_i t)`` at constant Mach. For each case and variant
the L1 and Linf errors (eqs. 2.19-2.20) are computed per output.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .build.sampling import latin_hypercube
from .campaign.runner import RunSpec, run_all, sinusoid_inputs
from .metrics import l1_error, linf_error
from .online.evaluator import Simulation, SimulationOptions
from .rom.model import ReducedOrderModel

__all__ = ["SinusoidCase", "sinusoid_cases", "Comparison", "compare"]


@dataclass(frozen=True)
class SinusoidCase:
    conditions: tuple[float, ...]
    amplitudes: tuple[float, ...]
    omegas: tuple[float, ...]
    n_steps: int


def sinusoid_cases(
    rom: ReducedOrderModel,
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
        SinusoidCase(tuple(map(float, r[:nc])), tuple(map(float, r[nc : nc + m])), tuple(map(float, r[nc + m :])), n_steps)
        for r in x
    ]


@dataclass
class Comparison:
    cases: list[SinusoidCase]
    outputs: tuple[str, ...]
    truth: list[np.ndarray]
    rom: dict[str, list[np.ndarray]]  # variant -> histories
    l1: dict[str, np.ndarray] = field(default_factory=dict)  # variant -> (n_cases, p)
    linf: dict[str, np.ndarray] = field(default_factory=dict)
    rom_seconds: dict[str, float] = field(default_factory=dict)


def compare(
    rom: ReducedOrderModel,
    fom_settings: dict,
    cases: Sequence[SinusoidCase],
    *,
    variants: Sequence[str] = ("corrected", "linear"),
    blend: str = "1",
    workers: int = 1,
    cache_dir=None,
    progress: bool | None = None,
) -> Comparison:
    """Run every case through the full-order model (cached) and through each ROM variant."""
    import time

    specs = [
        RunSpec("sinusoid", conditions=tuple(zip(rom.conditions, c.conditions)), amplitudes=c.amplitudes,
                omegas=c.omegas, n_steps=c.n_steps)
        for c in cases
    ]
    truth = run_all(fom_settings, specs, workers=workers, cache_dir=cache_dir, label="truth runs", progress=progress)
    out = Comparison(cases=list(cases), outputs=rom.outputs, truth=truth, rom={})
    for v in variants:
        hist = []
        t0 = time.perf_counter()
        for c in cases:
            q = sinusoid_inputs(c.amplitudes, c.omegas, c.n_steps, rom.dt)
            cond = np.tile(np.array(c.conditions), (c.n_steps, 1))
            hist.append(Simulation(rom, SimulationOptions(variant=v, blend=blend)).run(cond, q).outputs)
        out.rom_seconds[v] = time.perf_counter() - t0
        out.rom[v] = hist
        out.l1[v] = np.array([l1_error(h, t) for h, t in zip(hist, truth)])
        out.linf[v] = np.array([linf_error(h, t) for h, t in zip(hist, truth)])
    return out
