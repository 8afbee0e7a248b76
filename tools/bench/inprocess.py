"""In-process benchmarks: the evaluator's cost per step against the sizes of a ROM and
the length of a run, our kriging predictor against smt's, and ROM against
full-order model, whole run against whole run.

Scaling runs use synthetic ROMs (random settled step responses, kriging
surfaces refitted with frozen hyperparameters) so every size can be built in
well under a second; the cost of a step does not depend on the numbers.
"""

from __future__ import annotations

import time
from dataclasses import replace

import numpy as np

from aerorom_service.fit.kriging import refit_with_theta
from aerorom_service.offline.sampling import latin_hypercube
from aerorom_service.rom.file import content_hash
from aerorom_service.rom.model import CorrectionSet, ReducedOrderModel
from aerorom_service.online.evaluator import Simulation, SimulationOptions

__all__ = ["synthetic_rom", "step_costs", "percentiles", "scaling_study", "flatness_study", "predictor_study",
           "rom_vs_fom_study", "realization_study", "target_case", "target_pair", "paired_step_costs",
           "unsettled_realization"]


def synthetic_rom(*, m: int = 3, p: int = 3, L: int = 2500, n_points: int = 100, S: int = 1, seed: int = 0,
                  response: str = "first-order") -> ReducedOrderModel:
    """A random ROM of the given sizes.

    ``response="first-order"``: every step response is ``1 - exp(-t / tau)``,
    ``tau = L / 6``, cut at ``L`` (not settled: it jumps by 0.25% there, which
    no low-order realization can follow). ``"settled"``: per mode and output a
    random mix of a first-order lag (``tau = L / 25``) and a damped oscillation
    (``tau = L / 40``, four periods over ``L``), settled to ~1e-11 at ``L``.
    """
    rng = np.random.default_rng(seed)
    d = 1 + m
    lo = np.array([5.0] + [-50.0] * m)
    hi = np.array([9.0] + [50.0] * m)
    j = np.arange(L)
    amp = rng.normal(size=(S, m, 1, p)) * 1e-3
    if response == "settled":
        t = (j + 1.0)[None, None, :, None]
        mix = rng.uniform(0.2, 0.8, size=(S, m, 1, p))
        plus = amp * (mix * (1.0 - np.exp(-t / max(L / 25.0, 0.5)))
                      + (1.0 - mix) * (1.0 - np.exp(-t / max(L / 40.0, 0.5)) * np.cos(8.0 * np.pi * t / L)))
    elif response == "first-order":
        tau = max(L / 6.0, 1.0)
        shape = 1.0 - np.exp(-(j + 1) / tau)
        shape[-1] = 1.0 - np.exp(-L / tau)
        plus = amp * shape[None, None, :, None]
    else:
        raise ValueError(f"response must be 'first-order' or 'settled', got {response!r}")
    minus = -1.3 * plus
    x = latin_hypercube(lo, hi, n_points, criterion="center", seed=seed)
    y = 1.0 + 0.01 * np.sin(x @ rng.normal(size=(d, p)) * 0.05).T
    surf = refit_with_theta(np.full((p, d), 0.5), x, y)
    machs = np.linspace(6.0, 8.0, S) if S > 1 else np.array([8.0])
    rom = ReducedOrderModel(
        name=f"synthetic-m{m}-p{p}-L{L}-n{n_points}-S{S}",
        conditions=("mach",), modes=tuple(f"q{i + 1}" for i in range(m)), outputs=tuple(f"y{k}" for k in range(p)),
        dt=1e-3, box_lo=lo, box_hi=hi, step_machs=machs,
        step_plus=np.ascontiguousarray(plus), step_minus=np.ascontiguousarray(minus),
        q0_machs=np.linspace(5.0, 9.0, 9), q0_values=rng.normal(size=(9, p)) * 1e-3, delta=np.full(p, 100.0),
        corrections={"fom": CorrectionSet(region_edges=np.array([5.0, 9.0]), surfaces=tuple((surf,) for _ in range(S)))},
        provenance={"synthetic": True},
    ).validate()
    return replace(rom, content_hash=content_hash(rom))


def step_costs(rom: ReducedOrderModel, n_steps: int, *, mach: float = 7.3, seed: int = 1, warmup: int = 50,
               options: SimulationOptions | None = None) -> np.ndarray:
    """Wall time of each ``Simulation.step`` (seconds), after ``warmup`` steps."""
    rng = np.random.default_rng(seed)
    m = len(rom.modes)
    q = rng.uniform(-40, 40, size=(n_steps + warmup, m))
    sim = Simulation(rom, options)
    cond = {"mach": mach}
    out = np.empty(n_steps)
    clock = time.perf_counter
    for i in range(warmup):
        sim.step(cond, q[i])
    for i in range(n_steps):
        t0 = clock()
        sim.step(cond, q[warmup + i])
        out[i] = clock() - t0
    return out


def percentiles(samples_s: np.ndarray) -> dict[str, float]:
    us = np.asarray(samples_s) * 1e6
    return {"median": float(np.median(us)), "p90": float(np.percentile(us, 90)),
            "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def scaling_study(n_steps: int = 1500) -> dict[str, list[tuple[int, dict]]]:
    """Median step cost against each size, the others at m=3, p=3, L=500, n=100, S=1."""
    base = dict(m=3, p=3, L=500, n_points=100, S=1)
    sweeps = {
        "memory length L": ("L", [2, 100, 500, 2500, 10000]),
        "modes m": ("m", [1, 3, 6, 10]),
        "outputs p": ("p", [1, 3, 6, 12]),
        "kriging points n": ("n_points", [10, 100, 300, 1000]),
        "step-response Machs S": ("S", [1, 2, 5]),
    }
    res: dict[str, list[tuple[int, dict]]] = {}
    for label, (key, values) in sweeps.items():
        rows = []
        for v in values:
            rom = synthetic_rom(**{**base, key: v})
            rows.append((v, percentiles(step_costs(rom, n_steps))))
        res[label] = rows
    return res


def target_case(n_steps: int = 5000, options: SimulationOptions | None = None, response: str = "first-order") -> dict:
    """Issue 7's target: three modes, three outputs, 1,000 kriging points, 2,500-step memory, one step Mach."""
    rom = synthetic_rom(m=3, p=3, L=2500, n_points=1000, S=1, response=response)
    return percentiles(step_costs(rom, n_steps, options=options))


def target_pair(n_steps: int = 5000, tol: float = 1e-6) -> dict:
    """The target case with settled responses, exact and state-space convolution taking turns: percentiles of each."""
    rom = synthetic_rom(m=3, p=3, L=2500, n_points=1000, S=1, response="settled")
    ss = SimulationOptions(convolution="state-space", realization_tol=tol)
    exact, state_space = paired_step_costs(rom, [None, ss], n_steps)
    return {"exact": percentiles(exact), "state_space": percentiles(state_space)}


def paired_step_costs(rom: ReducedOrderModel, options: list, n_steps: int, *, block: int = 100, mach: float = 7.3,
                      seed: int = 1, warmup: int = 50) -> list[np.ndarray]:
    """``step_costs`` of one run per entry of ``options`` on the same inputs, taking turns every ``block`` steps.

    Taking turns puts the runs side by side in time, so a change of load on a
    shared machine hits them alike.
    """
    rng = np.random.default_rng(seed)
    q = rng.uniform(-40, 40, size=(n_steps + warmup, len(rom.modes)))
    sims = [Simulation(rom, o) for o in options]
    cond = {"mach": mach}
    out = [np.empty(n_steps) for _ in sims]
    clock = time.perf_counter
    for sim in sims:
        for i in range(warmup):
            sim.step(cond, q[i])
    for b0 in range(0, n_steps, block):
        for sim, o in zip(sims, out):
            for i in range(b0, min(b0 + block, n_steps)):
                t0 = clock()
                sim.step(cond, q[warmup + i])
                o[i] = clock() - t0
    return out


def _push_costs(conv, q: np.ndarray) -> np.ndarray:
    clock = time.perf_counter
    out = np.empty(len(q))
    for i in range(min(50, len(q))):
        conv.push(q[i])
    conv.reset()
    for i, row in enumerate(q):
        t0 = clock()
        conv.push(row)
        out[i] = clock() - t0
    return out


def realization_study(lengths=(50, 200, 500, 1000, 2500, 5000), tol: float = 1e-6, n_steps: int = 1500) -> list[dict]:
    """Exact against state-space convolution, per memory length ``L`` (m = 3, p = 3, S = 1, n = 100, settled responses).

    Per ``L``: median cost of the convolution push alone and of a whole
    ``Simulation.step``, both ways, measured alternately on the same inputs;
    the realization's order, its reported step-response error and the time
    it took; and the largest output difference of the two on a random run,
    relative to the largest output offset ``|y_conv|``.
    """
    from aerorom_service.online.convolution import SignedConvolution
    from aerorom_service.online.statespace import rom_realization

    rows = []
    ss = SimulationOptions(convolution="state-space", realization_tol=tol)
    for L in lengths:
        rom = synthetic_rom(m=3, p=3, L=L, n_points=100, S=1, response="settled")
        t0 = time.perf_counter()
        real = rom_realization(rom, tol)
        t_real = time.perf_counter() - t0
        rng = np.random.default_rng(2)
        q = rng.uniform(-40, 40, size=(n_steps, 3))
        exact = SignedConvolution(np.ascontiguousarray(rom.step_plus.transpose(1, 2, 0, 3)),
                                  np.ascontiguousarray(rom.step_minus.transpose(1, 2, 0, 3)))
        push_e, push_s = [], []
        for part in np.array_split(q, 10):  # taking turns, so load changes hit both alike
            push_e.append(_push_costs(exact, part))
            push_s.append(_push_costs(real.convolution(), part))
        step_e, step_s = ([c] for c in paired_step_costs(rom, [None, ss], n_steps))
        cond = np.full((n_steps, 1), 7.3)
        ye = Simulation(rom).run(cond, q).y_conv
        ys = Simulation(rom, ss).run(cond, q).y_conv
        med = lambda parts: float(np.median(np.concatenate(parts)) * 1e6)  # noqa: E731
        rows.append({"L": L, "push_exact_us": med(push_e), "push_ss_us": med(push_s),
                     "step_exact_us": med(step_e), "step_ss_us": med(step_s),
                     "order": real.order, "orders": [r.order for r in real.reports], "error": real.error,
                     "spectral_radius": max(r.spectral_radius for r in real.reports),
                     "run_rel_diff": float(np.abs(ys - ye).max() / np.abs(ye).max()), "realize_s": t_real})
    return rows


def unsettled_realization(L: int = 2500, tol: float = 1e-6) -> dict:
    """The best realization of the cut-off ``"first-order"`` responses: what ERA can do with data that never settled."""
    from aerorom_service.online.statespace import realize

    rom = synthetic_rom(m=3, p=3, L=L, n_points=10, S=1)
    real = realize(rom.step_plus.transpose(1, 2, 0, 3), rom.step_minus.transpose(1, 2, 0, 3), tol, strict=False)
    return {"L": L, "tol": tol, "order": real.order, "error": real.error, "met": real.met}


def flatness_study(total: int = 60_000, block: int = 2000) -> list[tuple[int, float]]:
    """Median step cost per block of ``block`` steps along one long run (it must stay flat)."""
    rom = synthetic_rom(m=3, p=3, L=2500, n_points=100, S=1)
    costs = step_costs(rom, total, warmup=10)
    return [(int((k + 1) * block), float(np.median(costs[k * block : (k + 1) * block]) * 1e6)) for k in range(total // block)]


def predictor_study(n_points=(100, 300, 1000), batch: int = 200) -> list[dict]:
    """Our numpy predictor against smt's ``predict_values`` on the same fitted surfaces and points."""
    from smt.surrogate_models import KRG

    out = []
    rng = np.random.default_rng(3)
    for n in n_points:
        x = rng.uniform(-1, 1, size=(n, 4))
        y = 1 + 0.01 * np.sin(3 * x @ rng.normal(size=4))
        sm = KRG(print_global=False, theta0=[0.5] * 4, hyper_opt="NoOp", nugget=1e-10)
        sm.set_training_values(x, y)
        sm.train()
        surf = refit_with_theta(np.full((1, 4), 0.5), x, y[None, :])
        xq = rng.uniform(-1, 1, size=(batch, 4))
        t0 = time.perf_counter()
        ys = sm.predict_values(xq)
        t_smt_batch = (time.perf_counter() - t0) / batch
        t0 = time.perf_counter()
        yo = surf.predict(xq)
        t_ours_batch = (time.perf_counter() - t0) / batch
        one = np.empty(1)
        work = surf.workspace()
        t0 = time.perf_counter()
        for row in xq:
            surf.predict_into(row, one, work)
        t_ours_one = (time.perf_counter() - t0) / batch
        t0 = time.perf_counter()
        for row in xq[:50]:
            sm.predict_values(row[None, :])
        t_smt_one = (time.perf_counter() - t0) / 50
        out.append({"n": n, "smt_one_us": t_smt_one * 1e6, "ours_one_us": t_ours_one * 1e6,
                    "smt_batch_us": t_smt_batch * 1e6, "ours_batch_us": t_ours_batch * 1e6,
                    "max_abs_diff": float(np.abs(ys[:, 0] - yo[:, 0]).max())})
    return out


def rom_vs_fom_study(cfd: bool = True) -> list[dict]:
    """Whole run against whole run for every full-order model we have (OpenFOAM too when ``cfd`` and installed)."""
    from aerorom_service.offline.builder import build_from_config
    from aerorom_service.offline.config import load_config
    from aerorom_service.campaign.runner import sinusoid_inputs
    from aerorom_service.defaults import DEFAULT_CONFIG, ensure_default_rom
    from aerorom_service.fom import create_model
    from aerorom_service.rom.file import load_rom

    rows = []
    rom = load_rom(ensure_default_rom(quiet=True))
    cfg = load_config(DEFAULT_CONFIG)
    fom = create_model(cfg.fom)
    q = sinusoid_inputs([40.0, -20.0, 15.0], [600.0, 350.0, 800.0], 2500, rom.dt)
    cond = np.full((2500, 1), 7.0)
    rows.append(_time_pair("hypersonic half-diamond, full piston theory", 2500,
                           lambda: fom.simulate({"mach": cond[:, 0]}, q), lambda: Simulation(rom).run(cond, q)))
    from pathlib import Path

    ric_cfg = load_config(Path(__file__).resolve().parents[2] / "examples" / "riccati.toml")
    ric_rom, _ = build_from_config(ric_cfg, progress=False)
    ric = create_model(ric_cfg.fom)
    n = 3000
    x = (25 * (1 - np.cos(2 * np.pi * 0.1 * (np.arange(n) + 1) * 0.01)))[:, None]
    rows.append(_time_pair(f"Riccati circuit (alpha 1, memory {ric_rom.memory_length} steps)", n,
                           lambda: ric.simulate({}, x), lambda: Simulation(ric_rom).run(None, x)))
    row = _openfoam_pair() if cfd else None
    if row is not None:
        rows.append(row)
    return rows


def _openfoam_pair(n: int = 200, mach: float = 7.0) -> dict | None:
    """OpenFOAM (chapter 3 case, study mesh) against the CFD ROM of the stored campaign, one sinusoidal run.

    ``None`` without OpenFOAM or without the stored campaign. The solver's base
    flow at ``mach`` (a one-time cost per Mach, cached) is built first and
    reported apart; the timed run is the time-accurate run alone.
    """
    from pathlib import Path

    from aerorom_service.offline.builder import build_from_campaign
    from aerorom_service.offline.config import load_config
    from aerorom_service.campaign.campaign import read_campaign
    from aerorom_service.campaign.runner import sinusoid_inputs
    from aerorom_service.fom import create_model
    from aerorom_service.fom.openfoam import openfoam_available

    root = Path(__file__).resolve().parents[2]
    folder = root / "examples" / "campaigns" / "openfoam_halfdiamond"
    if not openfoam_available() or not (folder / "campaign.json").exists():
        return None
    cfg = load_config(root / "examples" / "openfoam_halfdiamond.toml")
    rom = build_from_campaign(cfg, read_campaign(folder), folder)
    fom = create_model(cfg.fom)
    t0 = time.perf_counter()
    fom.steady({"mach": mach}, np.zeros(3))  # the base flow
    base_s = time.perf_counter() - t0
    q = sinusoid_inputs([40.0, -20.0, 15.0], [600.0, 350.0, 800.0], n, rom.dt)
    cond = np.full((n, 1), mach)
    row = _time_pair(f"hypersonic half-diamond, OpenFOAM Euler ({fom.geometry.n_cells()} cells, 1 core)", n,
                     lambda: fom.simulate({"mach": cond[:, 0]}, q), lambda: Simulation(rom).run(cond, q), repeats=1,
                     rom_repeats=5)
    row["base_flow_s"] = base_s
    return row


def _time_pair(label: str, n: int, fom_run, rom_run, repeats: int = 5, rom_repeats: int | None = None) -> dict:
    def best(fn, repeats=repeats):
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        return min(ts)

    t_fom, t_rom = best(fom_run), best(rom_run, rom_repeats or repeats)
    return {"model": label, "steps": n, "fom_s": t_fom, "rom_s": t_rom, "ratio": t_fom / t_rom}


def default_rom_study(n_steps: int = 5000, sessions: int = 100, batch_steps: int = 200) -> dict:
    """The default ROM in process: per-step cost of each fc_scheme (``Simulation.step``, dict conditions, a
    fresh result), a whole run in one call (``Simulation.run``) and ``step_many`` over ``sessions`` runs."""
    from aerorom_service.defaults import ensure_default_rom
    from aerorom_service.online.evaluator import step_many
    from aerorom_service.rom.file import load_rom

    rom = load_rom(ensure_default_rom(quiet=True))
    mid = 0.5 * (rom.box_lo[0] + rom.box_hi[0])
    out: dict = {"rom": rom.name, "schemes": {}}
    for label, opts in (("augmented (default)", SimulationOptions()), ("lagged", SimulationOptions(fc_scheme="lagged")),
                        ("steady", SimulationOptions(fc_scheme="steady")), ("linear", SimulationOptions(variant="linear"))):
        out["schemes"][label] = percentiles(step_costs(rom, n_steps, mach=mid, options=opts))
    rng = np.random.default_rng(3)
    m = len(rom.modes)
    q = rng.uniform(0.8 * rom.box_lo[1:], 0.8 * rom.box_hi[1:], size=(n_steps, m))
    sim = Simulation(rom)
    sim.run(np.full((10, 1), mid), q[:10])
    sim.reset()
    t0 = time.perf_counter()
    sim.run(np.full((n_steps, 1), mid), q)
    out["run_us_per_step"] = (time.perf_counter() - t0) / n_steps * 1e6
    sims = [Simulation(rom) for _ in range(sessions)]
    X = np.empty((sessions, 1 + m))
    X[:, 0] = mid
    step_many(sims, np.column_stack([np.full(sessions, mid), q[:sessions]]))  # warm the pool
    t0 = time.perf_counter()
    for k in range(batch_steps):
        X[:, 1:] = q[(np.arange(sessions) + k) % n_steps]
        step_many(sims, X)
    out["step_many_steps_per_s"] = sessions * batch_steps / (time.perf_counter() - t0)
    out["sessions"] = sessions
    return out
