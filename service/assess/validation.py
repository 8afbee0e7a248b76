"""ROM against its full-order model on sinusoidal test cases (seed sec. 2.4, 2.6.2, 3.2.2).

Test cases are a Latin hypercube over the flight condition, the modal
amplitudes and the modal frequencies (table 3.3); each case drives every mode
with ``q_i = d_i sin(omega_i t)`` at constant Mach. A mode whose box is
one-sided (``[0, hi]``, e.g. the Riccati circuit's input, whose negative
half has no steady state) is driven ``q_i = d_i (1 - cos(omega_i t)) / 2`` as
in appendix D, so it stays inside its box. For each case and variant the L1
and Linf errors (eqs. 2.19-2.20) are computed per output.

Variants (method.md sec. 4): ``"A"`` (f_c from the simplified model at every
step, :class:`..build.direct.DirectCorrection`), ``"B"`` (kriging of
simplified-model samples), ``"C"``/``"corrected"`` (kriging of full-order
samples), ``"D"``/``"linear"`` (``y_conv`` alone).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from ..offline.sampling import SinusoidCase, make_case, one_sided, sinusoid_cases  # the cases: offline/sampling.py
from ..campaign.runner import RunSpec, run_all
from .metrics import l1_error, linf_error
from ..online.evaluator import Simulation, SimulationOptions
from ..progress import Progress
from ..rom.model import ReducedOrderModel

__all__ = ["SinusoidCase", "sinusoid_cases", "make_case", "one_sided", "Comparison", "compare", "truth_runs",
           "simulate_cases", "errors"]


def truth_runs(
    settings: Mapping[str, Any],
    conditions: Sequence[str],
    cases: Sequence[SinusoidCase],
    *,
    workers: int = 1,
    cache_dir: str | Path | None = None,
    label: str = "truth runs",
    progress: bool | None = None,
) -> list[np.ndarray]:
    """The model's histories for every case, through the cached, parallel runner."""
    specs = [RunSpec("sinusoid", conditions=tuple(zip(conditions, c.conditions)), amplitudes=c.amplitudes,
                     omegas=c.omegas, offsets=c.offsets, phases=c.phases, n_steps=c.n_steps) for c in cases]
    return run_all(settings, specs, workers=workers, cache_dir=cache_dir, label=label, progress=progress)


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
    simplified: Mapping[str, Any] | None = None,
    fc_source: Callable[[int, np.ndarray, np.ndarray], None] | None = None,
) -> Comparison:
    """Run every case through the truth model ``fom_settings`` (cached) and through each ROM variant.

    Variant ``"A"`` takes ``fc_source`` or, by default, a
    :class:`..build.direct.DirectCorrection` of the ``simplified`` model settings.
    """
    truth = truth_runs(fom_settings, rom.conditions, cases, workers=workers, cache_dir=cache_dir, progress=progress)
    if "A" in variants and fc_source is None:
        if simplified is None:
            raise ValueError("variant 'A' needs the simplified model: pass simplified=settings or fc_source=...")
        from ..offline.direct import DirectCorrection

        fc_source = DirectCorrection(rom, dict(simplified))
    out = Comparison(cases=list(cases), outputs=rom.outputs, truth=truth, rom={})
    with Progress(len(cases) * len(variants), "ROM runs", enabled=progress) as bar:
        for v in variants:
            t0 = time.perf_counter()
            hist = simulate_cases(rom, cases, variant=v, blend=blend, fc_source=fc_source if v == "A" else None,
                                  bar=bar)
            out.rom_seconds[v] = time.perf_counter() - t0
            out.rom[v] = hist
            out.l1[v], out.linf[v] = errors(hist, truth)
    return out


def simulate_cases(rom: ReducedOrderModel, cases: Sequence[SinusoidCase], *, variant: str, blend: str = "1",
                   fc_source=None, bar: Progress | None = None, fc_scheme: str | None = None) -> list[np.ndarray]:
    """Output histories of ``rom``'s ``variant`` for every case, each from rest (``fc_scheme``: None, the ROM's own)."""
    hist = []
    opts = SimulationOptions(variant=variant, blend=blend, fc_scheme=fc_scheme)
    for c in cases:
        q = c.inputs(rom.dt)
        cond = np.tile(np.array(c.conditions), (c.n_steps, 1))
        hist.append(Simulation(rom, opts, fc_source=fc_source).run(cond, q).outputs)
        if bar is not None:
            bar.advance()
    return hist


def errors(hist: Sequence[np.ndarray], truth: Sequence[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """L1 and Linf (eqs. 2.19-2.20) of each history against its truth: two ``(n_cases, p)`` arrays."""
    return (np.array([l1_error(h, t) for h, t in zip(hist, truth)]),
            np.array([linf_error(h, t) for h, t in zip(hist, truth)]))


def read_validation_runs(path: str | Path) -> tuple[list[SinusoidCase], np.ndarray]:
    """Sinusoidal cases and their truth ``(n_cases, n_steps, p)`` from a stored ``validation.npz`` (no pickle)."""
    data = np.load(path, allow_pickle=False)
    truth = data["truth"]
    n = truth.shape[1]
    cases = [SinusoidCase(tuple(c), tuple(a), tuple(w), n, tuple(o) if any(o) else (), tuple(p) if any(p) else ())
             for c, a, w, o, p in zip(*(data[k].tolist() for k in ("conditions", "amplitudes", "omegas", "offsets",
                                                                   "phases")))]
    return cases, truth
