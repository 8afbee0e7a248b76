"""Seed chapters 4-5 on the AGARD 445.6-like wing reference model (Mach 0.3-3.0), every study:
regenerates ``docs/studies/chapter4.md``, ``docs/studies/chapter5.md`` and
``docs/studies/figures/ch4_*.png``, ``ch5_*.png``.

    python examples/chapter45_studies.py [--quick] [--work build/chapter45] [--docs docs/studies]
                                         [--studies ch4,setA,setB,range,climb] [--compose-only]

Studies (seed section, our scaled counts in ``Plan``):

* ``ch4``: the transonic multi-mode comparison of ROMs A-D (sec. 4.3.2, table 4.6, figs. 4.22-4.26),
  one ROM per side of Mach 1 (0.9-1 with Ms 0.9, 1-1.1 with Ms 1.05), the mixed-flow subset
  (table 4.8), the Method of Segments against the full model (table 4.4);
* ``setA``: 50 + 50 Latin-hypercube cases in Mach 0.3-0.9 and 1.1-3.0 (table 5.1), ROMs at each
  step Mach alone; errors against Mach, against step Mach and against the number of sampling
  points (figs. 5.1-5.15);
* ``setB``: 25 modal cases at each Mach of 0.3-0.9 and 1.1-3.0 (figs. 5.16-5.23);
* ``range``: sec. 5.4's example over the whole range, Methods 1 and 2, the table 5.2 step Machs
  and with 1.7 added (figs. 5.27-5.29), on one ROM whose surfaces are split at 0.9, 1 and 1.1;
* ``climb``: a climb from Mach 0.3 to 3.0 in one run, served by ``aerorom serve`` on
  127.0.0.1, Methods 1 and 2, the blend weights moving; against the full model and bit for bit
  against the in-process evaluator.

Full-order runs are cached by the campaign runner; campaigns (with their adaptive sampling
points) and ROMs are cached in ``--work``, so a second run only redoes the ROM runs.
``--quick`` is a smoke run with a handful of cases (numbers not for the docs).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

if __name__ == "__main__":  # before numpy: threaded BLAS only contends on a shared 2-core machine (3x the CPU here)
    for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(_v, "1")

import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "examples" / "agard_wing.toml"
OUTPUTS = ("cl", "cd", "cm")
TABLE52_MS = (0.3, 0.9, 1.05, 1.1, 3.0)
TABLE52_MSIM = (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9, 1.0, 1.1, 1.7, 2.0, 2.5, 3.0)
SETB_MSIM = {"sub": (0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9), "super": (1.1, 1.7, 2.0, 2.5, 3.0)}
OMEGA_CH4 = (60.3, 350.0)  # table 4.6
OMEGA_CH5 = (63.0, 350.0)  # table 5.1
STUDIES = ("ch4", "setA", "setB", "range", "climb")
COUNTS = {"full_model_runs": 0, "mos_runs": 0, "rom_runs": 0, "rom_steps": 0, "campaigns_built": 0,
          "campaigns_cached": 0, "roms_built": 0, "roms_cached": 0}  # cases asked of each (cached or not)


@dataclass(frozen=True)
class RomSpec:
    mach: tuple[float, float]
    machs: tuple[float, ...]
    n_zero: int
    adds: int  # points added by the adaptive loop (Method of Segments oracle); 0: Latin hypercube only


#: our ROMs: the seed's ch. 4 pair (sec. 4.3.2) and its ch. 5 sub/supersonic ROMs (sec. 5.2); the supersonic
#: step Machs are our reading of figs. 5.2-5.3 (the text names 1.1, 1.7 and 2.5; table 5.2 has 3.0)
ROMS = {
    "ch4_sub": RomSpec((0.9, 1.0), (0.9,), 11, 100),
    "ch4_super": RomSpec((1.0, 1.1), (1.05,), 11, 100),
    "a_sub": RomSpec((0.3, 0.9), (0.3, 0.5, 0.7, 0.9), 15, 200),
    "a_super": RomSpec((1.1, 3.0), (1.1, 1.7, 2.0, 2.5, 3.0), 41, 200),
}


@dataclass(frozen=True)
class Plan:
    quick: bool = False
    n_steps: int = 1000  # 1 s at dt = 1e-3 s: 9.6 cycles of the slowest test frequency
    ch4_cases: int = 50  # per side of Mach 1 (seed: 50 + 50)
    mos_cases: int = 40  # per side (seed table 4.4: 40 + 40)
    a_cases: int = 50  # per Mach range (seed: 50 + 50)
    b_sets: int = 25  # modal parameter sets (seed: 25)
    n_lhs: int = 100  # initial Latin-hypercube points of every ROM (seed: 100)
    step: int = 100  # sampling-point levels every this many added points (seed: every 100)
    add_scale: float = 1.0  # fraction of RomSpec.adds actually added
    n_start: int = 2  # kriging optimizer starts
    climb_steps: int = 3000  # 3 s from Mach 0.3 to 3.0
    workers: int = 2


QUICK = Plan(quick=True, n_steps=300, ch4_cases=3, mos_cases=2, a_cases=3, b_sets=2, n_lhs=10, step=5,
             add_scale=0.0, n_start=1, climb_steps=300)


# -- small helpers -------------------------------------------------------------------------------
def _hash(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _rel(p: Path) -> str:
    try:
        return str(Path(p).resolve().relative_to(ROOT))
    except ValueError:
        return str(p)


def f2(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.2f}"


def f1(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.1f}"


def ms_key(v: float) -> str:
    return f"{v:g}"


class Log:
    def __init__(self):
        self.t0 = time.perf_counter()
        self.stages: dict[str, float] = {}

    def __call__(self, msg: str) -> None:
        print(f"[{time.perf_counter() - self.t0:6.0f} s] {msg}", flush=True)

    def stage(self, name: str, t0: float) -> None:
        self.stages[name] = self.stages.get(name, 0.0) + time.perf_counter() - t0


# -- configs, campaigns and ROMs (cached) ----------------------------------------------------------
def config_overrides(spec: RomSpec, plan: Plan) -> list[str]:
    adds = int(round(spec.adds * plan.add_scale))
    n0 = plan.n_lhs + spec.n_zero
    o = [f"box.mach=[{spec.mach[0]}, {spec.mach[1]}]", f"step_response.machs={list(spec.machs)}",
         "kriging.region_edges=[]", f"kriging.n_start={plan.n_start}", f"sampling.n_lhs={plan.n_lhs}",
         f"sampling.n_zero={spec.n_zero}", f"build.workers={plan.workers}"]
    if adds > 0:
        o += ["sampling.adaptive=true", f"sampling.budget={n0 + adds}", "sampling.tol=1e-9",
              "sampling.candidates=2048", 'sampling.adaptive_outputs=["cd"]']
    return o


def restrict_outputs(c):
    """The campaign with only ``OUTPUTS`` (cl, cd, cm): the seed's coefficients, half the kriging fits."""
    k = [c.outputs.index(o) for o in OUTPUTS]
    base = {s: replace(b, q0_values=b.q0_values[:, k], unit_plus=b.unit_plus[..., k],
                       unit_minus=None if b.unit_minus is None else b.unit_minus[..., k]) for s, b in c.baselines.items()}
    return replace(c, outputs=OUTPUTS, step_plus=c.step_plus[..., k],
                   step_minus=None if c.step_minus is None else c.step_minus[..., k],
                   q0_values=c.q0_values[:, k], samples={s: (x, y[:, k]) for s, (x, y) in c.samples.items()},
                   baselines=base)


def campaign_for(name: str, plan: Plan, work: Path, log: Log):
    """(config, campaign restricted to OUTPUTS), the campaign cached in ``work/campaigns``."""
    from aerorom_service.offline.builder import run_campaign
    from aerorom_service.offline.config import load_config
    from aerorom_service.campaign.campaign import read_campaign, write_campaign

    cfg = load_config(CONFIG, config_overrides(ROMS[name], plan))
    key = _hash({"cfg": cfg.as_dict(), "outputs": OUTPUTS})
    folder = work / "campaigns" / f"{name}-{key}"
    if (folder / "campaign.json").exists():
        COUNTS["campaigns_cached"] += 1
        return cfg, read_campaign(folder)
    COUNTS["campaigns_built"] += 1
    t0 = time.perf_counter()
    c = restrict_outputs(run_campaign(cfg, progress=False, sources=("fom", "simplified")))
    write_campaign(c, folder)
    log(f"campaign {name}: {len(c.samples['fom'][0])} points ({time.perf_counter() - t0:.0f} s)")
    return cfg, read_campaign(folder)  # what a cached run reads: the same bits


def subset(x: np.ndarray, y: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """The first ``n`` points, the zero-amplitude ones always kept (the adaptive order: LHS, zeros, added)."""
    zero = np.all(x[:, 1:] == 0.0, axis=1)
    zeros, others = np.flatnonzero(zero), np.flatnonzero(~zero)
    idx = np.sort(np.concatenate([zeros, others[: max(n - zeros.size, 0)]]))
    return x[idx], y[idx]


def rom_for(label: str, campaign, cfg, work: Path, log: Log, *, n_points: int | None = None,
            sources=("fom", "simplified"), region_edges=None):
    """The ROM of ``campaign`` from its first ``n_points`` samples of ``sources``; cached in ``work/roms``."""
    from aerorom_service.offline.builder import build_rom
    from aerorom_service.rom.file import load_rom, save_rom

    samples = {s: subset(*campaign.samples[s], n_points or len(campaign.samples[s][0])) for s in sources}
    kr = cfg["kriging"].as_dict()
    if region_edges is not None:
        kr["region_edges"] = list(region_edges)
    key = _hash({"samples": {s: [_hash(x.tolist()), _hash(y.tolist())] for s, (x, y) in samples.items()},
                 "steps": _hash(campaign.step_plus.tolist()), "machs": campaign.step_machs.tolist(),
                 "q0": _hash(campaign.q0_values.tolist()), "kriging": kr, "delta": cfg["rom"]["delta"],
                 **({"baselines": {s: [_hash(b.q0_values.tolist()), _hash(b.unit_plus.tolist())]
                                   for s, b in sorted(campaign.baselines.items()) if s in samples}}
                    if any(s in samples for s in campaign.baselines) else {})})
    path = work / "roms" / f"{label}-{key}.arom"
    if path.exists():
        COUNTS["roms_cached"] += 1
        return load_rom(path)
    COUNTS["roms_built"] += 1
    t0 = time.perf_counter()
    rom = build_rom(replace(campaign, samples=samples), delta=cfg["rom"]["delta"], kriging=kr,
                    settle_tol=cfg["step_response"]["settle_tol"], seed=cfg["sampling"]["seed"],
                    workers=cfg["build"]["workers"], name=f"agard-{label}")
    path.parent.mkdir(parents=True, exist_ok=True)
    save_rom(rom, path)
    log(f"ROM {label}: {len(next(iter(samples.values()))[0])} points, Ms {rom.step_machs.tolist()} "
        f"({time.perf_counter() - t0:.0f} s)")
    return load_rom(path)


def at_step_machs(rom, machs):
    """The ROM with only the step-response Machs ``machs`` (slices; the surfaces of each Ms are its own)."""
    from aerorom_service.rom.file import content_hash

    idx = [int(np.flatnonzero(np.isclose(rom.step_machs, m))[0]) for m in machs]
    corr = {k: replace(cs, surfaces=tuple(cs.surfaces[i] for i in idx)) for k, cs in rom.corrections.items()}
    extra = {}
    u = getattr(rom, "unsteady", None)  # a non-seed correction scheme's per-Ms arrays (none in this study's ROMs)
    if u is not None:
        extra["unsteady"] = u.at_step_machs(idx)
    sub = replace(rom, step_machs=rom.step_machs[idx].copy(), step_plus=np.ascontiguousarray(rom.step_plus[idx]),
                  step_minus=np.ascontiguousarray(rom.step_minus[idx]), corrections=corr,
                  name=f"{rom.name}-ms{'-'.join(ms_key(m) for m in machs)}", **extra).validate()
    return replace(sub, content_hash=content_hash(sub))


def merged_samples(campaigns, source: str = "fom"):
    """The union of the campaigns' samples of ``source``, duplicate points (shared zero points) once."""
    x = np.concatenate([c.samples[source][0] for c in campaigns])
    y = np.concatenate([c.samples[source][1] for c in campaigns])
    _, first = np.unique(x, axis=0, return_index=True)
    keep = np.sort(first)
    return x[keep], y[keep]


# -- truth and ROM runs ------------------------------------------------------------------------------
class SegmentsCorrection:
    """Variant A's ``fc_source``: f_c (eq. 2.10) from the Method of Segments' steady loads at every step.

    The same numbers as ``build.direct.DirectCorrection`` (its default: the MoS's own deviation,
    y_nonlin = MoS(M, q) - MoS(M, 0), y_lin from the MoS's own unit responses at each Ms), for a ROM with
    fewer outputs than the model, and with each case's steady loads computed for all its rows at once
    (``prepare``; the MoS is quasi-steady, so its ``simulate`` is its steady sum at every row).
    """

    def __init__(self, rom, mos):
        self.rom, self.mos = rom, mos
        self.cols = [mos.info.outputs.index(o) for o in rom.outputs]
        m = len(rom.modes)
        mirrored = np.array_equal(rom.step_minus, -rom.step_plus)
        self.sp = np.empty((rom.step_machs.size, m, len(rom.outputs)))
        self.sm = np.empty_like(self.sp)
        for s, ms in enumerate(rom.step_machs):
            q0 = mos.steady({"mach": float(ms)}, np.zeros(m))[self.cols]
            for i, e in enumerate(np.eye(m)):
                self.sp[s, i] = mos.steady({"mach": float(ms)}, e)[self.cols] - q0
                self.sm[s, i] = -self.sp[s, i] if mirrored else mos.steady({"mach": float(ms)}, -e)[self.cols] - q0
        self.delta = rom.delta
        self.table: dict[bytes, np.ndarray] = {}

    def y_nonlin_rows(self, mach: np.ndarray, q: np.ndarray) -> np.ndarray:
        y = self.mos.simulate({"mach": mach}, q)[:, self.cols]
        return y - self.mos.simulate({"mach": mach}, np.zeros_like(q))[:, self.cols]

    def prepare(self, mach: np.ndarray, q: np.ndarray) -> None:
        y = self.y_nonlin_rows(mach, q)
        x = np.column_stack([mach, q])
        self.table = {r.tobytes(): v for r, v in zip(x, y)}

    def __call__(self, s: int, x: np.ndarray, out: np.ndarray) -> None:
        y_nl = self.table.get(x.tobytes())
        if y_nl is None:
            y_nl = self.y_nonlin_rows(x[:1].copy(), x[None, 1:])[0]
        q = x[1:]
        y_lin = np.maximum(q, 0.0) @ self.sp[s] + np.maximum(-q, 0.0) @ self.sm[s]
        np.divide(y_nl + self.delta, y_lin + self.delta, out=out)


def truth(settings, cases, workers: int) -> list[np.ndarray]:
    """The model's histories of ``OUTPUTS`` for every case (cached, parallel runner)."""
    from aerorom_service.campaign.runner import default_cache_dir
    from aerorom_service.fom import create_model
    from aerorom_service.assess.validation import truth_runs

    model = create_model(dict(settings))
    cols = [model.info.outputs.index(o) for o in OUTPUTS]
    COUNTS["mos_runs" if model.kind == "agard-wing-segments" else "full_model_runs"] += len(cases)
    runs = truth_runs(settings, ("mach",), cases, workers=workers, cache_dir=default_cache_dir(), progress=False)
    return [np.ascontiguousarray(h[:, cols]) for h in runs]


def rom_runs(rom, cases, variant: str, *, blend: str = "1", mos=None) -> list[np.ndarray]:
    from aerorom_service.online.evaluator import Simulation, SimulationOptions

    src = SegmentsCorrection(rom, mos) if variant == "A" else None
    COUNTS["rom_runs"] += len(cases)
    COUNTS["rom_steps"] += sum(c.n_steps for c in cases)
    out = []
    for c in cases:
        q = c.inputs(rom.dt)
        mach = np.full(c.n_steps, c.conditions[0])
        if src is not None:
            src.prepare(mach, q)
        sim = Simulation(rom, SimulationOptions(variant=variant, blend=blend), fc_source=src)
        out.append(sim.run(mach[:, None], q).outputs)
    return out


def l1_linf(hist, tr) -> tuple[np.ndarray, np.ndarray]:
    from aerorom_service.assess.validation import errors

    return errors(hist, tr)


def case_info(c) -> dict:
    return {"mach": c.conditions[0], "d": list(c.amplitudes), "omega": list(c.omegas)}


def reduced_frequency(mach: float, omega: float, a_inf: float, b: float) -> float:
    """k = b omega / U with b the root semi-chord (what reproduces the seed's k ranges of tables 4.6, 5.1)."""
    return b * omega / (mach * a_inf)


# -- the studies ------------------------------------------------------------------------------------
def study_ch4(plan: Plan, work: Path, log: Log, figs: Path) -> dict:
    from aerorom_service.fom import create_model
    from aerorom_service.assess.validation import sinusoid_cases

    out: dict = {"sides": {}}
    examples = {}
    for side, name, seed in (("sub", "ch4_sub", 7), ("super", "ch4_super", 8)):
        t0 = time.perf_counter()
        cfg, camp = campaign_for(name, plan, work, log)
        mos = create_model(cfg.simplified)
        n_all = len(camp.samples["fom"][0])
        rom = rom_for(name, camp, cfg, work, log)
        cases = sinusoid_cases(rom, plan.ch4_cases, omega=OMEGA_CH4, n_steps=plan.n_steps, seed=seed)
        tr = truth(cfg.fom, cases, plan.workers)
        res = {"n_points": n_all, "ms": rom.step_machs.tolist(), "cases": [case_info(c) for c in cases],
               "l1": {}, "linf": {}, "adaptive": ROMS[name].adds * plan.add_scale > 0}
        hist = {}
        for v in "ABCD":
            hist[v] = rom_runs(rom, cases, v, mos=mos)
            l1, linf = l1_linf(hist[v], tr)
            res["l1"][v], res["linf"][v] = l1.tolist(), linf.tolist()
        examples[side] = (cases, tr, hist)
        # sampling points (C and B from the first n points, as fig. 5.4 does for chapter 5)
        n0 = plan.n_lhs + ROMS[name].n_zero
        levels = sorted({*range(n0, n_all, plan.step), n_all})
        pts = {"n": [], "C": [], "B": []}
        for n in levels:
            r = rom if n == n_all else rom_for(f"{name}-n{n}", camp, cfg, work, log, n_points=n)
            pts["n"].append(n)
            for v in ("C", "B"):
                l1 = np.array(res["l1"][v]) if n == n_all else l1_linf(rom_runs(r, cases, v), tr)[0]
                pts[v].append(np.nanmean(l1, axis=0).tolist())
        res["points"] = pts
        # the Method of Segments against the full model (table 4.3 ranges, sinusoidal cases)
        wide = {"q1": (-60.0, 60.0), "q2": (-40.0, 40.0), "q3": (-40.0, 40.0)}
        mcases = sinusoid_cases(rom, plan.mos_cases, omega=OMEGA_CH4, n_steps=plan.n_steps, seed=seed + 10,
                                amplitude_box=wide)
        l1, linf = l1_linf(truth(cfg.simplified, mcases, plan.workers), truth(cfg.fom, mcases, plan.workers))
        res["mos"] = {"l1": l1.tolist(), "linf": linf.tolist()}
        out["sides"][side] = res
        log.stage("ch4", t0)
        log(f"ch4 {side}: done")
    wing = create_model(cfg.fom)
    out["a_inf"], out["b"] = float(wing.a_inf), float(wing.options["root_chord"] / 2)
    ch4_figures(out, examples, figs)
    return out


def study_setA(plan: Plan, work: Path, log: Log, cache: dict) -> dict:
    from aerorom_service.fom import create_model
    from aerorom_service.assess.validation import sinusoid_cases

    out = {}
    for side, name, seed in (("sub", "a_sub", 21), ("super", "a_super", 22)):
        t0 = time.perf_counter()
        cfg, camp = campaign_for(name, plan, work, log)
        mos = create_model(cfg.simplified)
        rom = rom_for(name, camp, cfg, work, log)
        n_all = len(camp.samples["fom"][0])
        n0 = plan.n_lhs + ROMS[name].n_zero
        levels = sorted({*range(n0, n_all, plan.step), n_all})
        level_roms = {n: (rom if n == n_all else rom_for(f"{name}-n{n}", camp, cfg, work, log, n_points=n))
                      for n in levels}
        cache[name] = (cfg, camp, rom, level_roms)
        cases = sinusoid_cases(rom, plan.a_cases, omega=OMEGA_CH5, n_steps=plan.n_steps, seed=seed)
        tr = truth(cfg.fom, cases, plan.workers)
        res = {"n_points": n_all, "levels": levels, "ms": rom.step_machs.tolist(),
               "cases": [case_info(c) for c in cases], "l1": {}, "linf": {}, "points": {}}
        for ms in rom.step_machs:
            key = ms_key(ms)
            res["l1"][key], res["linf"][key], res["points"][key] = {}, {}, {"C": [], "B": []}
            for n in levels:
                r = at_step_machs(level_roms[n], [ms])
                for v in ("C", "B", "A", "D") if n == n_all else ("C", "B"):
                    l1, linf = l1_linf(rom_runs(r, cases, v, mos=mos), tr)
                    if n == n_all:
                        res["l1"][key][v], res["linf"][key][v] = l1.tolist(), linf.tolist()
                    if v in ("C", "B"):
                        res["points"][key][v].append(np.nanmean(l1, axis=0).tolist())
        out[side] = res
        log.stage("setA", t0)
        log(f"setA {side}: done")
    out["freq"] = frequency_tests(plan, cache)
    return out


def frequency_tests(plan: Plan, cache: dict) -> dict:
    """Sec. 4.2.2 / table 4.2: mode 1 alone, d1 = 20, omega = 60.3 .. 5 x 60.3 rad/s, at Mach 0.9 and 1.1 with
    Ms = Msim (the chapter 5 ROMs' step responses at 0.9 and 1.1)."""
    from aerorom_service.fom import create_model
    from aerorom_service.assess.validation import make_case

    out = {}
    for side, name, M in (("sub", "a_sub", 0.9), ("super", "a_super", 1.1)):
        cfg, camp, rom, _ = cache[name]
        r = at_step_machs(rom, [M])
        wing = create_model(cfg.fom)
        omegas = [60.3 * j for j in range(1, 6)]
        cases = [make_case(r, (M,), (20.0, 0.0, 0.0), (w, w, w), plan.n_steps) for w in omegas]
        tr = truth(cfg.fom, cases, plan.workers)
        qs = [np.array([wing.steady({"mach": M}, row) for row in c.inputs(r.dt)])[:, [wing.info.outputs.index(o) for o in OUTPUTS]]
              for c in cases]
        res = {"mach": M, "omega": omegas, "k": [reduced_frequency(M, w, wing.a_inf, wing.options["root_chord"] / 2)
                                                 for w in omegas], "l1": {}}
        for v in ("C", "B", "A", "D"):
            res["l1"][v] = l1_linf(rom_runs(r, cases, v, mos=create_model(cfg.simplified)), tr)[0].tolist()
        res["l1"]["quasi-steady"] = l1_linf(qs, tr)[0].tolist()
        res["cd_swing"] = [float(np.ptp(t[:, 1])) for t in tr]
        res["cd_swing_ratio"] = [float(np.ptp(t[:, 1]) / np.ptp(x[:, 1])) for t, x in zip(tr, qs)]
        out[side] = res
    return out


def study_setB(plan: Plan, work: Path, log: Log, cache: dict) -> dict:
    from aerorom_service.offline.sampling import latin_hypercube
    from aerorom_service.assess.validation import make_case

    t0 = time.perf_counter()
    lo = np.array([-50.0, -35.0, -30.0, *[OMEGA_CH5[0]] * 3])
    hi = np.array([50.0, 35.0, 30.0, *[OMEGA_CH5[1]] * 3])
    sets = latin_hypercube(lo, hi, plan.b_sets, criterion="maximin", seed=31)
    out = {"sets": sets.tolist()}
    for side, name in (("sub", "a_sub"), ("super", "a_super")):
        cfg, camp, rom, level_roms = cache[name]
        res = {"msim": list(SETB_MSIM[side]), "ms": rom.step_machs.tolist(), "levels": sorted(level_roms),
               "l1": {}, "points": {}}
        for msim in SETB_MSIM[side]:
            cases = [make_case(rom, (msim,), s[:3], s[3:], plan.n_steps) for s in sets]
            tr = truth(cfg.fom, cases, plan.workers)
            res["l1"][ms_key(msim)], res["points"][ms_key(msim)] = {}, {}
            for ms in rom.step_machs:
                pts = []
                for n, lr in sorted(level_roms.items()):
                    l1 = l1_linf(rom_runs(at_step_machs(lr, [ms]), cases, "C"), tr)[0]
                    pts.append(np.nanmean(l1, axis=0).tolist())
                    if lr is rom:
                        res["l1"][ms_key(msim)][ms_key(ms)] = l1.tolist()
                res["points"][ms_key(msim)][ms_key(ms)] = pts
        out[side] = res
        log(f"setB {side}: done")
    log.stage("setB", t0)
    return out


def full_range_rom(plan: Plan, work: Path, log: Log):
    """Sec. 5.4's ROM over Mach 0.3-3.0: step responses at table 5.2's Machs plus 1.7, surfaces split at
    0.9, 1 and 1.1, each region kriged from the samples of the ROM that covers it (the chapter 5
    sub/supersonic ROMs and the chapter 4 transonic pair, ROM C)."""
    from aerorom_service.offline.builder import run_campaign
    from aerorom_service.offline.config import load_config
    from aerorom_service.campaign.campaign import read_campaign, write_campaign

    parts = [campaign_for(n, plan, work, log) for n in ("a_sub", "ch4_sub", "ch4_super", "a_super")]
    machs = sorted({*TABLE52_MS, 1.7})
    over = [f"step_response.machs={machs}", "sampling.n_lhs=0", "sampling.n_zero=2", f"kriging.n_start={plan.n_start}",
            f"build.workers={plan.workers}"]
    cfg = load_config(CONFIG, over)
    folder = work / "campaigns" / f"full-{_hash({'cfg': cfg.as_dict(), 'outputs': OUTPUTS})}"
    if not (folder / "campaign.json").exists():
        write_campaign(restrict_outputs(run_campaign(cfg, progress=False, sources=("fom",))), folder)
    base = read_campaign(folder)
    camp = replace(base, samples={"fom": merged_samples([c for _, c in parts])})
    return cfg, camp, rom_for("full", camp, cfg, work, log, sources=("fom",), region_edges=[0.9, 1.0, 1.1])


def study_range(plan: Plan, work: Path, log: Log, cache: dict) -> dict:
    from aerorom_service.offline.sampling import latin_hypercube
    from aerorom_service.assess.validation import make_case

    t0 = time.perf_counter()
    cfg, camp, rom = full_range_rom(plan, work, log)
    cache["full"] = rom
    lo = np.array([-50.0, -35.0, -30.0, *[OMEGA_CH5[0]] * 3])
    hi = np.array([50.0, 35.0, 30.0, *[OMEGA_CH5[1]] * 3])
    sets = latin_hypercube(lo, hi, plan.b_sets, criterion="maximin", seed=31)  # Set B's cases
    roms = {"table52": at_step_machs(rom, TABLE52_MS), "plus17": rom}
    out = {"msim": list(TABLE52_MSIM), "n_points": int(len(camp.samples["fom"][0])),
           "regions": rom.corrections["fom"].region_edges.tolist(), "l1": {}, "linf": {}}
    for key, r in roms.items():
        out["l1"][key], out["linf"][key] = {"1": {}, "2": {}}, {"1": {}, "2": {}}
        out.setdefault("ms", {})[key] = r.step_machs.tolist()
    for msim in TABLE52_MSIM:
        cases = [make_case(rom, (msim,), s[:3], s[3:], plan.n_steps) for s in sets]
        tr = truth(cfg.fom, cases, plan.workers)
        for key, r in roms.items():
            for method in ("1", "2"):
                l1, linf = l1_linf(rom_runs(r, cases, "C", blend=method), tr)
                out["l1"][key][method][ms_key(msim)] = l1.tolist()
                out["linf"][key][method][ms_key(msim)] = linf.tolist()
    log.stage("range", t0)
    log("range: done")
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def climb_inputs(plan: Plan, dt: float):
    """Mach 0.3 -> 3.0 linearly over the run; all three modes at half the table 5.1 amplitudes."""
    N = plan.climb_steps
    t = (np.arange(N) + 1.0) * dt
    mach = np.linspace(0.3, 3.0, N)
    d = np.array([25.0, 17.5, 15.0])
    w = np.array([70.0, 180.0, 310.0])
    return t, mach, d * np.sin(np.outer(t, w)), d, w


def study_climb(plan: Plan, work: Path, log: Log, cache: dict, figs: Path) -> dict:
    """Served: ``aerorom serve`` on 127.0.0.1 (free port), one session per method, the run pipelined."""
    from aerorom_client import connect

    from aerorom_service.fom import create_model
    from aerorom_service.online.evaluator import Simulation, SimulationOptions
    from aerorom_service.rom.file import save_rom

    t0 = time.perf_counter()
    rom = cache.get("full") or full_range_rom(plan, work, log)[2]
    path = work / "serve" / "agard-full.arom"
    path.parent.mkdir(parents=True, exist_ok=True)
    save_rom(rom, path)
    t, mach, q, d, w = climb_inputs(plan, rom.dt)
    from aerorom_service.offline.config import load_config

    fom = create_model(load_config(CONFIG).fom)
    cols = [fom.info.outputs.index(o) for o in OUTPUTS]
    tr = fom.simulate({"mach": mach}, q)[:, cols]
    endpoint = f"tcp/127.0.0.1:{_free_port()}"
    cmd = [sys.executable, "-m", "aerorom_service.serve", "--listen", endpoint, "--roms", str(path),
           "--log-level", "warning"]
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    service = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    served: dict[str, dict] = {}
    try:
        line = service.stdout.readline()
        if "ready" not in line:
            raise SystemExit(f"aerorom serve did not start (exit code {service.wait(timeout=60)})")
        with connect(endpoint) as svc:
            entry = next(e for e in svc.catalog() if e["content_hash"] == rom.content_hash)
            for method in ("1", "2"):
                ts = time.perf_counter()
                with svc.open(entry["id"], blend=method) as session:
                    rr = session.run({"q": q, "mach": mach, "t": t})
                served[method] = {"outputs": rr.outputs, "weights": rr.weights, "oob": int(np.count_nonzero(rr.out_of_box)),
                                  "seconds": time.perf_counter() - ts, "compute_us": float(np.median(rr.compute_us))}
    finally:
        if service.poll() is None:
            service.send_signal(signal.SIGTERM)
        try:
            code = service.wait(timeout=60)
        except subprocess.TimeoutExpired:
            service.kill()
            code = service.wait(timeout=10)
    out = {"endpoint": endpoint, "exit_code": code, "steps": int(len(t)), "d": d.tolist(), "omega": w.tolist(),
           "ms": rom.step_machs.tolist(), "methods": {}}
    from aerorom_service.offline.builder import q0_at
    from aerorom_service.assess.metrics import l1_error, linf_error

    q0 = q0_at(rom.q0_machs, rom.q0_values, mach)
    for method, s in served.items():
        local = Simulation(rom, SimulationOptions(variant="C", blend=method)).run(mach[:, None], q)
        lin = Simulation(rom, SimulationOptions(variant="D", blend=method)).run(mach[:, None], q)
        y = s["outputs"]
        out["methods"][method] = {
            "bit_identical": bool(np.array_equal(y, local.outputs) and np.array_equal(s["weights"], local.weights)),
            "l1": l1_error(y, tr).tolist(), "linf": linf_error(y, tr).tolist(),
            "l1_increment": l1_error(y - q0, tr - q0).tolist(),
            "l1_linear": l1_error(lin.outputs, tr).tolist(),
            "out_of_box_steps": s["oob"], "seconds": s["seconds"], "compute_us_median": s["compute_us"],
            "weights_max_moves": int(np.count_nonzero(np.any(np.diff(s["weights"], axis=0) != 0, axis=1))),
        }
    climb_figure(t, mach, tr, served, rom, figs / "ch5_climb.png")
    log.stage("climb", t0)
    log(f"climb: served on {endpoint}, exit code {code}")
    return out


# -- figures ----------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def ch4_figures(res: dict, examples: dict, figs: Path) -> None:
    plt = _plt()
    figs.mkdir(parents=True, exist_ok=True)
    # fig. 4.22 / 4.25: mean and std of L1 and Linf over all cases, per ROM
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.4))
    for ax, o in zip(axes, OUTPUTS):
        k = OUTPUTS.index(o)
        for j, (metric, off) in enumerate((("l1", -0.18), ("linf", 0.18))):
            vals = {v: np.concatenate([np.array(res["sides"][s][metric][v])[:, k] for s in ("sub", "super")])
                    for v in "ABCD"}
            ax.bar(np.arange(4) + off, [np.nanmean(vals[v]) for v in "ABCD"], 0.36,
                   yerr=[np.nanstd(vals[v]) for v in "ABCD"], capsize=3, label=["$L_1$", "$L_\\infty$"][j])
        ax.set_xticks(range(4), ["A", "B", "C", "D"])
        ax.set_title(f"{o}: all {2 * len(res['sides']['sub']['cases'])} cases, Mach 0.9-1.1", fontsize=9)
        ax.set_ylabel("error [%]")
        ax.grid(alpha=0.3, axis="y")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(figs / "ch4_errors.png", dpi=110)
    plt.close(fig)
    # figs. 4.23-4.24: the largest and the median ROM C drag case, each side
    fig, axes = plt.subplots(2, 2, figsize=(12, 6.2))
    for row, side in enumerate(("sub", "super")):
        cases, tr, hist = examples[side]
        l1c = np.array(res["sides"][side]["l1"]["C"])[:, 1]
        picks = (("largest", int(np.nanargmax(l1c))), ("median", int(np.nanargmin(np.abs(l1c - np.nanmedian(l1c))))))
        for col, (label, i) in enumerate(picks):
            ax = axes[row, col]
            n = min(cases[i].n_steps, 300)  # the first 0.3 s: the cycles stay readable
            tt = np.arange(n) * 1e-3
            ax.plot(tt, tr[i][:n, 1], "k", lw=2, label="full model")
            for v, st in zip("ABCD", ("-", "--", "-", ":")):
                ax.plot(tt, hist[v][i][:n, 1], st, lw=1,
                        label=f"{v} ({f1(res['sides'][side]['l1'][v][i][1])}%)")
            c = cases[i]
            ax.set_title(f"{side}, {label} C error: M {c.conditions[0]:.3f}, d {np.round(c.amplitudes, 1).tolist()}, "
                         f"w {np.round(c.omegas).astype(int).tolist()}", fontsize=8)
            ax.set_ylabel("cd")
            ax.legend(fontsize=7, ncol=3)
            ax.grid(alpha=0.3)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(figs / "ch4_histories_cd.png", dpi=110)
    plt.close(fig)


def ch5_figures(A: dict | None, B: dict | None, R: dict | None, figs: Path) -> None:
    plt = _plt()
    figs.mkdir(parents=True, exist_ok=True)
    sides = ("sub", "super")
    if A:
        # figs. 5.1-5.2, 5.8-5.9: ROM C error of every case against its Mach, one colour per Ms
        fig, axes = plt.subplots(3, 2, figsize=(12, 9))
        for col, side in enumerate(sides):
            a = A[side]
            mach = np.array([c["mach"] for c in a["cases"]])
            for ms in a["ms"]:
                l1 = np.array(a["l1"][ms_key(ms)]["C"])
                for row in range(3):
                    axes[row, col].plot(mach, l1[:, row], "o", ms=3, label=f"Ms {ms:g}")
            for row, o in enumerate(OUTPUTS):
                ax = axes[row, col]
                for ms in a["ms"]:
                    ax.axvline(ms, color="k", lw=0.5)
                ax.set_ylabel(f"{o} $L_1$ [%] (ROM C)")
                ax.grid(alpha=0.3)
            axes[0, col].set_title(f"Set A, {side}sonic: error against Mach", fontsize=9)
            axes[-1, col].set_xlabel("Mach")
            axes[0, col].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(figs / "ch5_setA_mach.png", dpi=110)
        plt.close(fig)
        # figs. 5.3, 5.10, 5.11: mean and std against Ms (C; A, B, D for reference)
        fig, axes = plt.subplots(3, 2, figsize=(12, 9))
        for col, side in enumerate(sides):
            a = A[side]
            ms = np.array(a["ms"])
            for v, mk in zip("CBAD", "os^x"):
                for row in range(3):
                    vals = [np.array(a["l1"][ms_key(m)][v])[:, row] for m in ms]
                    axes[row, col].errorbar(ms + 0.004 * "CBAD".index(v), [np.nanmean(x) for x in vals],
                                            yerr=[np.nanstd(x) for x in vals], fmt=mk + "-", capsize=3, label=v)
            for row, o in enumerate(OUTPUTS):
                axes[row, col].set_ylabel(f"{o} mean $L_1$ [%]")
                axes[row, col].grid(alpha=0.3)
                axes[row, col].set_yscale("log")
            axes[0, col].set_title(f"Set A, {side}sonic: against step Mach", fontsize=9)
            axes[-1, col].set_xlabel("step-response Mach Ms")
            axes[0, col].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(figs / "ch5_setA_stepmach.png", dpi=110)
        plt.close(fig)
        # figs. 5.4, 5.6-5.7, 5.12-5.15: mean error against the number of sampling points
        fig, axes = plt.subplots(3, 2, figsize=(12, 9))
        for col, side in enumerate(sides):
            a = A[side]
            for j, ms in enumerate(a["ms"]):
                p = a["points"][ms_key(ms)]
                for row in range(3):
                    line, = axes[row, col].plot(a["levels"], np.array(p["C"])[:, row], "o-", label=f"C, Ms {ms:g}")
                    axes[row, col].plot(a["levels"], np.array(p["B"])[:, row], "s--", color=line.get_color(),
                                        label=f"B, Ms {ms:g}")
                    axes[row, col].axhline(np.nanmean(np.array(a["l1"][ms_key(ms)]["A"])[:, row]), color=line.get_color(),
                                           lw=0.8, ls=":")
            for row, o in enumerate(OUTPUTS):
                axes[row, col].set_ylabel(f"{o} mean $L_1$ [%]")
                axes[row, col].grid(alpha=0.3)
            axes[0, col].set_title(f"Set A, {side}sonic: C (solid), B (dashed), A (dotted)", fontsize=9)
            axes[-1, col].set_xlabel("sampling points")
            axes[0, col].legend(fontsize=6, ncol=2)
        fig.tight_layout()
        fig.savefig(figs / "ch5_setA_points.png", dpi=110)
        plt.close(fig)
    if B:
        # figs. 5.16-5.17, 5.19-5.20: Msim = Ms, and every Ms of the range, against Msim
        fig, axes = plt.subplots(2, 2, figsize=(12, 6.4))
        for col, side in enumerate(sides):
            b = B[side]
            for row, o in ((0, "cd"), (1, "cl")):
                k = OUTPUTS.index(o)
                ax = axes[row, col]
                same = [m for m in b["msim"] if ms_key(m) in {ms_key(x) for x in b["ms"]}]
                vals = [np.array(b["l1"][ms_key(m)][ms_key(m)])[:, k] for m in same]
                ax.errorbar(same, [np.nanmean(x) for x in vals], yerr=[np.nanstd(x) for x in vals], fmt="o-",
                            capsize=3, label="Msim = Ms")
                allv = [np.concatenate([np.array(b["l1"][ms_key(m)][ms_key(s)])[:, k] for s in b["ms"]]) for m in b["msim"]]
                ax.errorbar(np.array(b["msim"]) + 0.01, [np.nanmean(x) for x in allv], yerr=[np.nanstd(x) for x in allv],
                            fmt="s--", capsize=3, label="every Ms of the range")
                ax.set_ylabel(f"{o} mean $L_1$ [%] (ROM C)")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7)
            axes[0, col].set_title(f"Set B, {side}sonic", fontsize=9)
            axes[-1, col].set_xlabel("Msim")
        fig.tight_layout()
        fig.savefig(figs / "ch5_setB_mach.png", dpi=110)
        plt.close(fig)
        # figs. 5.18, 5.21-5.23: against Ms per Msim; and against sampling points (all Ms pooled)
        fig, axes = plt.subplots(2, 4, figsize=(16, 6.4))
        for col, side in enumerate(sides):
            b = B[side]
            for row, o in ((0, "cd"), (1, "cl")):
                k = OUTPUTS.index(o)
                ax = axes[row, col]
                for m in b["msim"]:
                    ax.plot(b["ms"], [np.nanmean(np.array(b["l1"][ms_key(m)][ms_key(s)])[:, k]) for s in b["ms"]], "o-",
                            label=f"Msim {m:g}")
                ax.set_ylabel(f"{o} mean $L_1$ [%]")
                ax.set_xlabel("Ms")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=6)
                ax = axes[row, col + 2]
                for m in b["msim"]:
                    pts = np.mean([np.array(b["points"][ms_key(m)][ms_key(s)])[:, k] for s in b["ms"]], axis=0)
                    ax.plot(b["levels"], pts, "o-", label=f"Msim {m:g}")
                ax.set_xlabel("sampling points")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=6)
            axes[0, col].set_title(f"Set B {side}: against Ms", fontsize=9)
            axes[0, col + 2].set_title(f"Set B {side}: against sampling points (mean over Ms)", fontsize=9)
        fig.tight_layout()
        fig.savefig(figs / "ch5_setB_stepmach_points.png", dpi=110)
        plt.close(fig)
    if R:
        # figs. 5.27-5.29
        fig, axes = plt.subplots(3, 2, figsize=(12, 9), sharey="row")
        for col, key in enumerate(("table52", "plus17")):
            for row, o in enumerate(OUTPUTS):
                ax = axes[row, col]
                for method, mk in (("1", "o-"), ("2", "s--")):
                    ax.plot(R["msim"], [np.nanmean(np.array(R["l1"][key][method][ms_key(m)])[:, row]) for m in R["msim"]],
                            mk, label=f"Method {method}")
                for ms in R["ms"][key]:
                    ax.axvline(ms, color="k", lw=0.5)
                ax.set_ylabel(f"{o} mean $L_1$ [%]")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7)
            axes[0, col].set_title("Ms " + ", ".join(f"{m:g}" for m in R["ms"][key]), fontsize=9)
            axes[-1, col].set_xlabel("Msim")
        fig.tight_layout()
        fig.savefig(figs / "ch5_range.png", dpi=110)
        plt.close(fig)


def freq_figure(freq: dict, path: Path) -> None:
    """Fig. 4.9-4.10: L1 against reduced frequency, mode 1, d1 = 20."""
    plt = _plt()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(2, 3, figsize=(13, 6.2))
    for row, side in enumerate(("sub", "super")):
        f = freq[side]
        for col, o in enumerate(OUTPUTS):
            ax = axes[row, col]
            for v, mk in (("C", "o-"), ("B", "s--"), ("A", "^-"), ("D", "x:"), ("quasi-steady", "k.-")):
                ax.plot(f["k"], np.array(f["l1"][v])[:, col], mk, label=v)
            ax.set_title(f"{o}, Mach {f['mach']:g} = Ms, mode 1, d1 = 20", fontsize=9)
            ax.set_xlabel("reduced frequency k")
            ax.set_ylabel("$L_1$ [%]")
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def climb_figure(t, mach, tr, served: dict, rom, path: Path) -> None:
    plt = _plt()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    for k, o in enumerate(OUTPUTS):
        ax = axes[k]
        ax.plot(mach, tr[:, k], "k", lw=1.6, label="full model")
        for method, st in (("1", "-"), ("2", "--")):
            ax.plot(mach, served[method]["outputs"][:, k], st, lw=0.9, label=f"ROM C, Method {method} (served)")
        ax.set_ylabel(o)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    ax = axes[3]
    for s, ms in enumerate(rom.step_machs):
        line, = ax.plot(mach, served["1"]["weights"][:, s], lw=1.2, label=f"Ms {ms:g}")
        ax.plot(mach, served["2"]["weights"][:, s], "--", lw=0.8, color=line.get_color())
    ax.set_ylabel("blend weight (solid: Method 1, dashed: 2)")
    ax.set_xlabel("Mach (climbing linearly over the run)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, ncol=6, loc="upper center")
    fig.suptitle(f"Climb from Mach 0.3 to 3.0 in one served run of {len(t)} steps ({len(t) * rom.dt:g} s)", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- the pages ---------------------------------------------------------------------------------------
def stat(l1_list, k: int) -> tuple[float, float]:
    a = np.array(l1_list, dtype=float)[:, k]
    return float(np.nanmean(a)), float(np.nanstd(a))


def ms(v) -> str:
    return f"{v[0]:.2f} +- {v[1]:.2f}"


def compose_ch4(r: dict, meta: dict, figdir: str, freq: dict | None = None) -> str:
    S = r["sides"]
    a_inf, b = r["a_inf"], r["b"]
    L = ["# Seed chapter 4, reproduced: the transonic AGARD 445.6-like wing", ""]
    L += [f"Generated by `{meta['command']}` (do not edit by hand; {meta['minutes']:.0f} min wall{meta['cpu_text']} for "
          "chapters 4 and 5 together on this 2-core machine shared with other jobs)." + (" **Quick smoke run: not the documented numbers.**"
                                                                  if meta["quick"] else ""), ""]
    L += ["The full-order model is the wing **reference model** (`agard-wing`, `docs/models.md` sec. 4: strip theory "
          "with compressible indicial memory and nonlinear section curves), not the seed's Euler CFD, and the "
          "simplified model is our Method of Segments on it (`agard-wing-segments`, sec. 5). Variant names follow "
          "the seed's table 4.5: **A** f_c from the Method of Segments at every step, **B** kriging of MoS "
          "samples, **C** kriging of full-model samples, **D** linear. Errors are L1 / Linf (eqs. 2.19-2.20) in "
          "percent of each case's output range; mean +- standard deviation over cases.", ""]
    n_sub, n_sup = S["sub"]["n_points"], S["super"]["n_points"]
    p = meta["plan"]
    L += ["## Setup (sec. 4.3.2, tables 4.5-4.6)", ""]
    L += ["| | seed | ours |", "|---|---|---|",
          "| ROMs | one per side of Mach 1, Ms 0.9 (0.9-1) and 1.05 (1-1.1) | the same |",
          f"| sampling points (M <= 1 / M >= 1) | B 1,011 / 1,011, C 990 / 992 (adaptive on MoS) | B = C = {n_sub} / {n_sup} "
          f"({p['n_lhs']} LHS + 11 zero-amplitude + "
          f"{n_sub - p['n_lhs'] - 11} adaptive points of largest kriging MSE of the MoS f_c of cd) |",
          f"| test cases | 50 + 50, sinusoids in all three modes | {len(S['sub']['cases'])} + {len(S['super']['cases'])} "
          "(Latin hypercube over Mach, d and omega) |",
          "| amplitudes d1 / d2 / d3 | +-50 / +-35 / +-30 | the same |",
          f"| frequencies | 60.3-350 rad/s, k 0.05-0.29 | 60.3-350 rad/s, k "
          f"{reduced_frequency(1.1, 60.3, a_inf, b):.2f}-{reduced_frequency(0.9, 350, a_inf, b):.2f} (root semi-chord) |",
          f"| run | CFD, Euler | {p['n_steps']} steps of 1 ms |", "| delta | 100 | 100 |", ""]
    L += ["## Multi-mode errors of ROMs A-D (figs. 4.22, 4.25)", "", f"![errors]({figdir}/ch4_errors.png)", ""]
    L += ["| output | metric | A | B | C | D | seed A | seed B | seed C | seed D |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    seed = {("cd", "l1"): ("9.8", "~11.5", "~7 ('just over 7%', sec. 4.4)", "~32"),
            ("cd", "linf"): ("just over 27", "~30", "best of the four", "~99"),
            ("cl", "l1"): ("-", "-", "< 6", "lowest (D best)"),
            ("cm", "l1"): ("-", "-", "-", "D a good predictor")}
    for o in OUTPUTS:
        k = OUTPUTS.index(o)
        for metric in ("l1", "linf"):
            vals = {v: np.concatenate([np.array(S[s][metric][v])[:, k] for s in ("sub", "super")]) for v in "ABCD"}
            sd = seed.get((o, metric), ("-",) * 4)
            L.append(f"| {o} | {'L1' if metric == 'l1' else 'Linf'} | "
                     + " | ".join(f"{np.nanmean(vals[v]):.2f} +- {np.nanstd(vals[v]):.2f}" for v in "ABCD")
                     + " | " + " | ".join(sd) + " |")
    L += ["", "By side of Mach 1 (mean L1):", "", "| side | output | A | B | C | D |", "|---|---|---:|---:|---:|---:|"]
    for side in ("sub", "super"):
        for o in OUTPUTS:
            k = OUTPUTS.index(o)
            L.append(f"| {side} | {o} | " + " | ".join(f2(stat(S[side]['l1'][v], k)[0]) for v in "ABCD") + " |")
    L += ["", "Largest and median ROM C drag cases each side (figs. 4.23-4.24):", "",
          f"![cd histories]({figdir}/ch4_histories_cd.png)", ""]
    # table 4.7 style
    L += ["Four cases in the manner of the seed's table 4.7 (cd L1/Linf):", "",
          "| side | pick | M | d1 | d2 | d3 | w1 | w2 | w3 | A | B | C | D |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---|---|---|---|"]
    for side in ("sub", "super"):
        l1c = np.array(S[side]["l1"]["C"])[:, 1]
        for pick, i in (("largest C", int(np.nanargmax(l1c))), ("median C", int(np.nanargmin(np.abs(l1c - np.nanmedian(l1c)))))):
            c = S[side]["cases"][i]
            L.append(f"| {side} | {pick} | {c['mach']:.3f} | " + " | ".join(f"{x:.1f}" for x in c["d"]) + " | "
                     + " | ".join(f"{x:.0f}" for x in c["omega"]) + " | "
                     + " | ".join(f"{f2(S[side]['l1'][v][i][1])}/{f2(S[side]['linf'][v][i][1])}" for v in "ABCD") + " |")
    L += ["", "Seed table 4.7 (cd L1/Linf, ROMs A/B/C): test 1 (M 0.98) 36.2/68.4, 12.7/30.3, 15.9/35.0; test 2 "
          "(M 0.91) 5.11/17.3, 6.26/22.9, 3.63/12.1; tests 3-4 3.8-12% L1.", ""]
    # mixed flow
    mixed = [(s, i) for s in ("sub", "super") for i, c in enumerate(S[s]["cases"]) if 0.98 <= c["mach"] <= 1.0]
    L += ["## Mixed-flow cases, Mach 0.98-1 (table 4.8)", ""]
    if mixed:
        L += [f"{len(mixed)} of our cases fall in Mach 0.98-1 (seed: 10 of 100). ROM C:", "",
              "| output | L1 | std | seed L1 | seed std |", "|---|---:|---:|---:|---:|"]
        seed48 = {"cl": ("4.86", "0.78"), "cd": ("9.78", "2.41"), "cm": ("5.73", "0.60")}
        for o in OUTPUTS:
            k = OUTPUTS.index(o)
            v = np.array([S[s]["l1"]["C"][i][k] for s, i in mixed])
            L.append(f"| {o} | {f2(np.nanmean(v))} | {f2(np.nanstd(v))} | {seed48[o][0]} | {seed48[o][1]} |")
    else:
        L.append("No case falls in Mach 0.98-1 in this run.")
    L.append("")
    # MoS
    L += ["## The Method of Segments against the full model (tables 4.3-4.4)", ""]
    L += [f"Sinusoidal cases over the table 4.3 ranges (d1 +-60, d2 +-40, d3 +-40; 60.3-350 rad/s), "
          f"{len(S['sub']['mos']['l1'])} per side; the MoS is quasi-steady (no memory), the full model is not:", "",
          "| output | ours sub (0.9-1) | ours super (1-1.1) | seed sub | seed super |", "|---|---:|---:|---:|---:|"]
    seed44 = {"cl": ("4.18/2.39", "4.23/3.27"), "cd": ("5.60/5.20", "5.90/5.81"), "cm": ("-", "-")}
    for o in OUTPUTS:
        k = OUTPUTS.index(o)
        L.append(f"| {o} | " + " | ".join(ms(stat(S[s]["mos"]["l1"], k)).replace(" +- ", "/") for s in ("sub", "super"))
                 + f" | {seed44[o][0]} | {seed44[o][1]} |")
    L += ["", "At steady points (no memory involved) the MoS agrees with the full model to 0.1-0.6% mean in cl and "
          "cd (`docs/models.md` sec. 5, `tests/test_segments.py`); what the table above measures is mostly the memory "
          "and surface-velocity terms the MoS leaves out.", ""]
    # points
    L += ["## Sampling points", "", "Mean L1 of ROMs C and B built from the first n points (the adaptive order):", "",
          "| side | n | C cl | C cd | C cm | B cl | B cd | B cm |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for side in ("sub", "super"):
        pt = S[side]["points"]
        for j, n in enumerate(pt["n"]):
            L.append(f"| {side} | {n} | " + " | ".join(f2(pt[v][j][k]) for v in ("C", "B") for k in range(3)) + " |")
    L.append("")
    if freq:
        L += ["## Frequency tests (sec. 4.2.2, table 4.2, figs. 4.9-4.10)", "",
              "Mode 1 alone, d1 = 20, omega = 60.3 to 301.5 rad/s, at Mach 0.9 and 1.1 with Ms = Msim (the chapter 5 "
              "ROMs' step responses at 0.9 and 1.1). 'quasi-steady' is the full model's own steady loads at the "
              "instantaneous deformation, `steady(M, q(t))`: the best any steady f_c can do for an output whose linear "
              "part is nil (cd at zero incidence, where y_corr = f_c (y_conv + delta) - delta reduces to y_nonlin).", "",
              f"![frequency tests]({figdir}/ch4_frequency.png)", "",
              "| Mach | k | " + " | ".join(f"{o} {v}" for o in OUTPUTS for v in ("C", "A", "D", "qs")) + " |",
              "|---:|---:|" + "---:|" * 12]
        for side in ("sub", "super"):
            f = freq[side]
            for j, k in enumerate(f["k"]):
                L.append(f"| {f['mach']:g} | {k:.3f} | " + " | ".join(
                    f2(f["l1"][v][j][c]) for c in range(3) for v in ("C", "A", "D", "quasi-steady")) + " |")
        f9 = freq["sub"]
        if "cd_swing" in f9:
            L += ["", f"At Mach 0.9, C and B stay far above A in drag. B differs from A only by kriging the same "
                  "MoS f_c, so the gap is kriging error: mode 1 alone at d1 = 20 moves cd by only "
                  f"{min(f9['cd_swing']):.1e}-{max(f9['cd_swing']):.1e}, L1 divides by that range, and Mach 0.9 is "
                  "the edge of the Set A box. The seed met the same effect of small ranges (table 4.7, test 1). "
                  "A, without kriging, follows the quasi-steady drag."]
        L += ["", "Seed (figs. 4.9-4.10, table 4.2: k 0.06-0.29 at Mach 0.9, 0.05-0.24 at 1.1): errors grow with "
              "frequency, drag the most, with a phase shift of the drag that grows with frequency (fig. 4.12); lift "
              "and moment stay small.", ""]
    L += closing_ch4(r, freq)
    L += ["## Reproduce", "", "```", f"{meta['command_full']}", "```", "",
          "Campaigns and ROMs are cached under the work folder; full-order runs in the runner's cache "
          "(`$AEROROM_CACHE`, default `~/.cache/aerorom/runs`).", ""]
    return "\n".join(L)


def closing_ch4(r: dict, freq: dict | None = None) -> list[str]:
    S = r["sides"]

    def m(v, o, metric="l1"):
        k = OUTPUTS.index(o)
        return float(np.nanmean(np.concatenate([np.array(S[s][metric][v])[:, k] for s in ("sub", "super")])))

    spread = max(abs(m(a, "cd") - m(b, "cd")) for a in "ABC" for b in "ABC")
    L = ["## Closing notes: chapter 4 against the seed", ""]
    L += [f"1. **Linear drag** (fig. 4.22): D {f2(m('D', 'cd'))}% mean L1, Linf {f2(m('D', 'cd', 'linf'))}% (seed about "
          "32% and 99%). The wing is symmetric, so its drag is even in the deformation and its settled step responses "
          "are all but zero: D's drag is Q0(M). Matches.",
          f"2. **Corrected drag** (fig. 4.22): C {f2(m('C', 'cd'))}%, A {f2(m('A', 'cd'))}%, B {f2(m('B', 'cd'))}% "
          "(seed: C just over 7%, A 9.8%, B about 11.5%). **Does not match**: here the corrected ROMs are no better "
          f"than the linear one. A, B and C lie within {f2(spread)} points of each other, so neither the kriging (the "
          "error does not move with the number of points, see the sampling-point table) nor the Method of Segments (0.5% at steady points) "
          "is the cause."]
    if freq:
        f = freq["sub"]
        qs, a = np.array(f["l1"]["quasi-steady"])[:, 1], np.array(f["l1"]["A"])[:, 1]
        L[-1] += (f" The frequency tests show what is: variant A equals the full model's quasi-steady drag "
                  f"`steady(M, q(t))` to {f2(float(np.max(np.abs(a - qs))))} points at every frequency. For delta "
                  "much larger than the loads, eq. C.4 gives y_corr = y_nonlin(M, q) + (y_conv - y_lin(q)) + "
                  "O(1/delta): the quasi-steady nonlinear response plus the linear part's unsteady deviation. The "
                  "drag's linear part is small (the drag is even in q), so the corrected drag is quasi-steady. The "
                  "reference model's drag follows the lagged (Wagner-type) incidence squared: at Mach 0.9 its swing "
                  f"is {f2(f['cd_swing_ratio'][0])} to {f2(f['cd_swing_ratio'][-1])} of the quasi-steady one for k "
                  f"{f['k'][0]:.2f} to {f['k'][-1]:.2f}, and it lags; the quasi-steady drag is early and too large: "
                  f"{f2(qs[0])}% error at k {f['k'][0]:.2f}, {f2(qs[-1])}% at {f['k'][-1]:.2f}. The seed's "
                  "Euler drag lagged much less (its ROM C error, about 7%, is all of its error). This is a "
                  "difference between our reference model and the seed's CFD, which the steady f_c cannot absorb; "
                  "an unsteady f_c (method.md sec. 8) is the remedy to measure next.")
    L += [f"3. **Lift** (fig. 4.25): C {f2(m('C', 'cl'))}%, D {f2(m('D', 'cl'))}% (seed: C under 6%, and the linear "
          "D the best, the correction adding a small approximation error). Matches, with smaller errors: the "
          "reference model's lift is nearly linear over the table 4.6 box.",
          f"4. **Moment**: C {f2(m('C', 'cm'))}%, D {f2(m('D', 'cm'))}% (seed: like the lift, D a good predictor). "
          "Matches.", ""]
    return L


def compose_ch5(A, B, R, C, meta: dict, figdir: str, ch4: dict | None = None) -> str:
    L = ["# Seed chapter 5, reproduced: one wing from Mach 0.3 to 3.0", ""]
    L += [f"Generated by `{meta['command']}` (do not edit by hand; {meta['minutes']:.0f} min wall{meta['cpu_text']} for "
          "chapters 4 and 5 together on this 2-core machine shared with other jobs)." + (" **Quick smoke run: not the documented numbers.**"
                                                                  if meta["quick"] else ""), ""]
    L += ["Full-order model: the wing reference model (`agard-wing`), not CFD; simplified model: the Method of "
          "Segments on it. ROM C (kriging of full-model samples) unless stated; A/B as in chapter 4. Errors are "
          "L1 (eq. 2.19) in percent, mean +- standard deviation over cases.", ""]
    p = meta["plan"]
    if A:
        L += ["## Set A (sec. 5.2, table 5.1)", ""]
        L += ["| | seed | ours |", "|---|---|---|",
              f"| cases | 50 sub (0.3-0.9) + 50 super (1.1-3.0), LHS | {len(A['sub']['cases'])} + {len(A['super']['cases'])}, LHS |",
              "| d1 / d2 / d3, omega | +-50 / +-35 / +-30, 63-350 rad/s | the same |",
              f"| step Machs | sub 0.3, 0.5, 0.7, 0.9; super 1.1, 1.7, 2.5, ... | sub {', '.join(f'{m:g}' for m in A['sub']['ms'])}; "
              f"super {', '.join(f'{m:g}' for m in A['super']['ms'])} |",
              f"| sampling points | 100 LHS + 15 / 41 zero + 400 adaptive (MoS), surfaces refit every 100 | "
              f"{p['n_lhs']} LHS + 15 / 41 zero + {A['sub']['n_points'] - p['n_lhs'] - 15} / "
              f"{A['super']['n_points'] - p['n_lhs'] - 41} adaptive (MoS f_c of cd), levels "
              f"{A['sub']['levels']} / {A['super']['levels']} |",
              f"| run | CFD | {p['n_steps']} steps of 1 ms |", ""]
        L += ["### Errors against Mach (figs. 5.1-5.2, 5.8-5.9)", "", f"![Set A against Mach]({figdir}/ch5_setA_mach.png)", ""]
        L += ["### Errors against step Mach (figs. 5.3, 5.10-5.11)", "", f"![Set A against Ms]({figdir}/ch5_setA_stepmach.png)", ""]
        L += ["| range | Ms | C cl | C cd | C cm | D cd | A cd | B cd |", "|---|---:|---|---|---|---|---|---|"]
        for side in ("sub", "super"):
            for m in A[side]["ms"]:
                e = A[side]["l1"][ms_key(m)]
                L.append(f"| {side} | {m:g} | " + " | ".join(ms(stat(e["C"], k)) for k in range(3)) + " | "
                         + " | ".join(ms(stat(e[v], 1)) for v in ("D", "A", "B")) + " |")
        L += ["", "Seed (fig. 5.3, ROM C drag): subsonic 'just over 10%' for every Ms; supersonic just under 10% at "
              "Ms 1.1, falling as Ms rises. Lift and moment (figs. 5.10-5.11): lowest at the middle Ms (0.5, 0.7) "
              "subsonic; supersonic a sharp drop from Ms 1.1 to 1.7, then flat; under 15% (sub) and 5% (super) for "
              "most cases. MoS ROMs (figs. 5.6-5.7): subsonic drag over 24%; supersonic A about 10%, B about 15% "
              "from 200+ points.", ""]
        L += ["### Errors against the number of sampling points (figs. 5.4-5.7, 5.12-5.15)", "",
              f"![Set A against points]({figdir}/ch5_setA_points.png)", ""]
        L += ["| range | Ms | n | C cl | C cd | C cm | B cl | B cd | B cm |", "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
        for side in ("sub", "super"):
            for m in A[side]["ms"]:
                pt = A[side]["points"][ms_key(m)]
                for j, n in enumerate(A[side]["levels"]):
                    L.append(f"| {side} | {m:g} | {n} | " + " | ".join(f2(pt[v][j][k]) for v in ("C", "B") for k in range(3)) + " |")
        L += ["", "Seed: subsonic drag falls by about 2 points from the fewest to the most points (range per Ms at most "
              "2.5 points), supersonic alternates (at most 4.5 points); lift and moment flat subsonic, about 2 points "
              "lower supersonic up to 300 points.", ""]
    if B:
        L += ["## Set B (sec. 5.3)", ""]
        L += [f"{len(B['sets'])} modal parameter sets (LHS over d and omega of table 5.1), each run at Mach "
              f"{', '.join(f'{m:g}' for m in B['sub']['msim'])} and {', '.join(f'{m:g}' for m in B['super']['msim'])}; "
              "ROM C at every step Mach of the range.", "", f"![Set B against Mach]({figdir}/ch5_setB_mach.png)", "",
              f"![Set B against Ms and points]({figdir}/ch5_setB_stepmach_points.png)", ""]
        L += ["| range | Msim | cd, Msim = Ms | cd, every Ms | cl, Msim = Ms | cl, every Ms | cm, every Ms |",
              "|---|---:|---|---|---|---|---|"]
        for side in ("sub", "super"):
            b = B[side]
            have = {ms_key(x) for x in b["ms"]}
            for m in b["msim"]:
                row = []
                for k, both in ((1, True), (1, False), (0, True), (0, False), (2, False)):
                    if both:
                        row.append(ms(stat(b["l1"][ms_key(m)][ms_key(m)], k)) if ms_key(m) in have else "-")
                    else:
                        allv = [x for s in b["ms"] for x in b["l1"][ms_key(m)][ms_key(s)]]
                        row.append(ms(stat(allv, k)))
                L.append(f"| {side} | {m:g} | " + " | ".join(row) + " |")
        L += ["", "Seed: drag with Msim = Ms from just over 16% at Mach 0.3 to just under 5% at 0.9, about 3% "
              "supersonic (fig. 5.16); with every Ms the same trends, supersonic means under 6% (fig. 5.17). Lift with Msim = Ms under 3% subsonic and "
              "1.5% supersonic (fig. 5.19), with every Ms up to about 7% and 3% (fig. 5.20), largest at the ends "
              "of each range.", ""]
    if R:
        L += ["## Sec. 5.4: one example over the whole range, Methods 1 and 2", ""]
        L += [f"One ROM over Mach 0.3-3.0 with surfaces split at {', '.join(f'{e:g}' for e in R['regions'][1:-1])} "
              f"({R['n_points']} full-model points: the union of the chapter 5 sub/supersonic and chapter 4 transonic "
              "samples), step responses at the table 5.2 Machs (left) and with 1.7 added (right); Set B's cases at "
              "each Msim of table 5.2.", "", f"![whole range]({figdir}/ch5_range.png)", ""]
        L += ["| Msim | " + " | ".join(f"{o} M{mth} {lab}" for o in OUTPUTS for lab, key in (("5.2", "table52"), ("+1.7", "plus17"))
                                        for mth in ("1", "2")) + " |",
              "|---:|" + "---:|" * 12]
        for m in R["msim"]:
            L.append(f"| {m:g} | " + " | ".join(f2(stat(R['l1'][key][mth][ms_key(m)], k)[0]) for k in range(3)
                                                for key in ("table52", "plus17") for mth in ("1", "2")) + " |")
        L += ["", "Seed (figs. 5.27-5.29): lift at Mach 0.6 Method 2 just above 8%, Method 1 just over 2% (moment 9% "
              "and 3%); a spike near Mach 1 of just over 5% (lift, moment); drag similar for both methods, about 5% "
              "supersonic, highest at Mach 0.3; adding Ms 1.7 greatly reduces the supersonic lift and moment errors.", ""]
    if C:
        L += ["## A climb from Mach 0.3 to 3.0 in one served run", ""]
        L += [f"The whole-range ROM (step Machs {', '.join(f'{m:g}' for m in C['ms'])}) served by `aerorom serve` on "
              f"`{C['endpoint']}` (loopback, no scouting); one session per method, {C['steps']} steps pipelined "
              f"(`Session.run`), Mach rising linearly from 0.3 to 3.0 while all three modes oscillate "
              f"(d {C['d']}, omega {C['omega']} rad/s); the full model runs the same Mach schedule (its indicial "
              "states age at the local Mach). Service exit code "
              f"{C['exit_code']}.", "", f"![climb]({figdir}/ch5_climb.png)", ""]
        L += ["| method | served = in-process bits | L1 cl | L1 cd | L1 cm | L1 of Q - Q0(M): cl / cd / cm | linear D L1 cl / cd / cm | steps the weights moved |",
              "|---|---|---:|---:|---:|---|---|---:|"]
        for mth, c in C["methods"].items():
            L.append(f"| {mth} | {c['bit_identical']} | " + " | ".join(f2(v) for v in c["l1"]) + " | "
                     + " / ".join(f2(v) for v in c["l1_increment"]) + " | " + " / ".join(f2(v) for v in c["l1_linear"])
                     + f" | {c['weights_max_moves']} |")
        L += ["", "L1 is over the climb's whole output range, which for cd is dominated by the drag rise of Q0(M); "
              "the second group takes the range of the deformation's part alone. The seed ran no climb (it "
              "proposes one, sec. 5.4: 'Mach may change during a run').", ""]
    L += counts_section(meta)
    L += closing_ch5(A, B, R, C, ch4)
    L += ["## Reproduce", "", "```", f"{meta['command_full']}", "```", ""]
    return "\n".join(L)


def counts_section(meta: dict) -> list[str]:
    """How much was run, against the seed's counts (the compute here is 2 shared cores, not a cluster)."""
    p, c = meta["plan"], meta.get("counts") or {}
    L = ["## Counts and cost", "",
         "| | seed | ours |", "|---|---|---|",
         f"| ch. 4 multi-mode cases | 100 | {2 * p['ch4_cases']} |",
         f"| ch. 4 MoS-vs-CFD cases (table 4.4) | 80 | {2 * p['mos_cases']} |",
         f"| Set A cases | 100 | {2 * p['a_cases']} |",
         f"| Set B modal sets x Machs | 25 x 12 | {p['b_sets']} x 12 |",
         f"| sec. 5.4 | 25 x 13 Machs x 2 methods | {p['b_sets']} x 13 x 2, for both step-Mach sets |",
         f"| sampling points per ROM (ch. 4 / Set A sub / super) | 1,011 / 515 / 541 | "
         f"{p['n_lhs'] + 11 + round(ROMS['ch4_sub'].adds * p['add_scale'])} / "
         f"{p['n_lhs'] + 15 + round(ROMS['a_sub'].adds * p['add_scale'])} / "
         f"{p['n_lhs'] + 41 + round(ROMS['a_super'].adds * p['add_scale'])} |",
         f"| time steps per case | CFD, unknown | {p['n_steps']} (dt 1 ms) |"]
    if c:
        L += [f"| full-model / MoS test runs asked (cached after the first time) | - | {c['full_model_runs']} / {c['mos_runs']} |",
              f"| campaigns built / from the cache; ROMs built / from the cache (this run) | - | "
              f"{c.get('campaigns_built', '?')} / {c.get('campaigns_cached', '?')}; {c.get('roms_built', '?')} / "
              f"{c.get('roms_cached', '?')} |",
              f"| ROM runs | - | {c['rom_runs']} ({c['rom_steps'] / 1e6:.1f} M steps) |"]
    st = meta.get("stages_s") or {}
    L += [f"| wall time | - | {meta['seconds'] / 60:.0f} min"
          + (f" ({meta['cpu_seconds'] / 60:.1f} CPU-min)" if meta.get("cpu_seconds") else "")
          + (" by study: " + ", ".join(f"{k} {v / 60:.1f}" for k, v in st.items()) if st else "") + " |", ""]
    return L


def closing_ch5(A, B, R, C, ch4=None) -> list[str]:
    L = ["## Closing notes: chapters 4-5 against the seed, regime by regime", ""]
    L += ["Mean L1 in percent, ROM C unless stated; the transonic rows are chapter 4's (`chapter4.md`).", ""]
    L += regime_table(ch4, A, B, R) + [""]
    notes = []
    if B:
        b = B["sub"]
        cd_same = {m: stat(b["l1"][ms_key(m)][ms_key(m)], 1)[0] for m in b["msim"] if ms_key(m) in {ms_key(x) for x in b["ms"]}}
        sup = B["super"]
        cd_sup = {m: stat(sup["l1"][ms_key(m)][ms_key(m)], 1)[0] for m in sup["msim"]}
        notes.append(
            f"**Drag, subsonic**: {f2(cd_same[min(cd_same)])}% at Mach {min(cd_same):g} falling to "
            f"{f2(cd_same[max(cd_same)])}% at {max(cd_same):g} (Set B, Msim = Ms; seed just over 16% to just under 5%). "
            "The trend matches, the level does not: as in chapter 4 the steady f_c makes the drag quasi-steady, "
            "and the reference model's drag lags (its memory is longest at low Mach, `docs/models.md` sec. 4), "
            "so the error floor is the quasi-steady one. The linear ROM is no worse here (Set A table).")
        notes.append(
            f"**Drag, supersonic**: {f2(cd_sup[1.1])}% at Mach 1.1 (memory still 7.5 ms at the root), "
            f"{f2(min(cd_sup.values()))}-{f2(max(v for k, v in cd_sup.items() if k > 1.1))}% from 1.7 to 3.0 "
            "(seed about 3%); the linear ROM is 26-27% (Set A), so there the correction works as in the seed. "
            "Above Mach 1.5 the reference model's memory is one to three steps and the quasi-steady drag is "
            "close to the truth.")
        cl_same = [stat(x["l1"][ms_key(m)][ms_key(m)], 0)[0] for x in (b, sup) for m in x["msim"]
                   if ms_key(m) in {ms_key(y) for y in x["ms"]}]
        notes.append(
            f"**Lift with Msim = Ms**: {f2(min(cl_same))}-{f2(max(cl_same))}% (seed under 3% subsonic, 1.5% "
            "supersonic). Better than the seed: the reference model's lift is nearly linear and the convolution "
            "carries its memory exactly at Ms.")
    if A:
        a = A["sub"]
        cl_ms = {m: stat(a["l1"][ms_key(m)]["C"], 0)[0] for m in a["ms"]}
        sup = A["super"]
        cl_sup = {m: stat(sup["l1"][ms_key(m)]["C"], 0)[0] for m in sup["ms"]}
        best = min(cl_ms, key=cl_ms.get)
        notes.append(
            "**Lift against step Mach** (Set A, figs. 5.10-5.11): subsonic lowest at Ms "
            f"{best:g} ({f2(cl_ms[best])}%), worst at Ms {max(cl_ms, key=cl_ms.get):g} ({f2(max(cl_ms.values()))}%); "
            f"supersonic {f2(cl_sup[1.1])}% at Ms 1.1 dropping to {f2(cl_sup[1.7])}% at 1.7, then "
            f"{f2(min(cl_sup.values()))}-{f2(max(v for k, v in cl_sup.items() if k > 1.1))}%. The seed's shape "
            "(middle Ms best subsonic; a sharp drop from 1.1 to 1.7, then flat), with a larger penalty for a far Ms "
            "subsonic: the reference model's memory halves between Mach 0.3 and 0.9 (tau_1 at the root 21.7 to "
            "11.5 ms), and f_c, being steady, cannot correct a step response from the wrong memory.")
        amp = max(max(abs(p[v][0][k] - p[v][-1][k]) for v in ("C", "B") for k in range(3))
                  for x in (a, sup) for p in x["points"].values())
        notes.append(
            f"**Sampling points** (figs. 5.4-5.7, 5.12-5.15): from {a['levels'][0]} / {sup['levels'][0]} to "
            f"{a['levels'][-1]} / {sup['levels'][-1]} points no mean error moves by more than {f2(amp)} points "
            "(seed: about 2 points subsonic, up to 4.5 supersonic). The reference model's f_c surfaces are smooth "
            "and the first 100 Latin-hypercube points already resolve them, which is why we stopped at 200 added "
            "points instead of the seed's 400.")
        mos_sub = np.mean([stat(a["l1"][ms_key(m)]["A"], 1)[0] for m in a["ms"]])
        mos_sup = np.mean([stat(sup["l1"][ms_key(m)]["A"], 1)[0] for m in sup["ms"]])
        notes.append(
            f"**Method of Segments ROMs** (figs. 5.6-5.7): A's drag {f2(mos_sub)}% subsonic (seed over 24%), "
            f"{f2(mos_sup)}% supersonic (seed about 10%; B about 15%). Close to the seed; B equals A within the "
            "kriging error, because our MoS is smooth and cheap enough to sample densely.")
    if R:
        rows = {m: (stat(R["l1"]["table52"]["1"][ms_key(m)], 0)[0], stat(R["l1"]["table52"]["2"][ms_key(m)], 0)[0])
                for m in R["msim"]}
        m2_better = [m for m, (e1, e2) in rows.items() if e2 < e1 - 0.05]
        sup = [m for m in R["msim"] if m > 1.1]
        before = max(rows[m][0] for m in sup)
        after = max(stat(R["l1"]["plus17"]["1"][ms_key(m)], 0)[0] for m in sup)
        notes.append(
            f"**Methods 1 and 2** (figs. 5.27-5.29): at Mach 0.6 the lift error is {f2(rows[0.6][0])}% with Method 1 "
            f"and {f2(rows[0.6][1])}% with Method 2 (seed just over 2% and just above 8%): the same ratio, at a "
            "higher level for the memory reason above. Method 2 is better at Mach "
            + (", ".join(f"{m:g}" for m in m2_better) if m2_better else "none")
            + ", where the nearer Ms alone beats a blend that gives weight to the far one (seed: Method 1 equal or "
            f"better in most cases). Adding Ms 1.7 cuts the largest supersonic Method 1 lift error from {f2(before)}% "
            f"to {f2(after)}% (seed: 'greatly reduces'). The drag does not depend on the method (seed: the same). "
            f"No lift spike at Mach 1 ({f2(rows[1.0][0])}% / {f2(rows[1.0][1])}%; seed just over 5%): three step "
            "Machs lie within 0.9-1.1 and the reference model's transonic region is regularized, without shocks.")
    if C:
        c1, c2 = C["methods"]["1"], C["methods"]["2"]
        notes.append(
            f"**The served climb** (no seed counterpart): Mach 0.3 to 3.0 in {C['steps']} steps, the served outputs "
            f"{'bit-identical' if c1['bit_identical'] and c2['bit_identical'] else 'NOT bit-identical'} to the "
            "in-process evaluator, the Method 1 "
            f"weights moving at {c1['weights_max_moves']} steps and Method 2 switching {c2['weights_max_moves']} "
            f"times; lift L1 {f2(c1['l1'][0])}% (Method 1) against {f2(c2['l1'][0])}% (Method 2).")
    L += [f"{i + 1}. {n}" for i, n in enumerate(notes)] + [""]
    L += ["**What remains open**: the corrected drag below Mach 1.5 is bounded by the quasi-steady drag of a "
          "reference model whose drag lags more than the seed's CFD did. Either an unsteady correction factor "
          "(method.md sec. 8) or a comparison against CFD drag (the OpenFOAM model of `docs/models.md` sec. 6, "
          "for the airfoil) would tell how much of the gap is the method's and how much the reference model's.", ""]
    return L


def regime_table(ch4, A, B, R) -> list[str]:
    """The closing table: our errors against the seed's, regime by regime (mean L1 %, ROM C unless stated)."""
    L = ["| regime | quantity | ours | seed |", "|---|---|---:|---|"]

    def same(b, m, k):
        return stat(b["l1"][ms_key(m)][ms_key(m)], k)[0]

    def rng(vals):
        return f"{f2(min(vals))}-{f2(max(vals))}"

    if B:
        b = B["sub"]
        L.append(f"| subsonic 0.3-0.9 | cd, Set B, Msim = Ms, Mach 0.3 / 0.9 | {f2(same(b, 0.3, 1))} / {f2(same(b, 0.9, 1))} "
                 "| just over 16 / just under 5 (fig. 5.16) |")
        allv = [stat([x for s_ in b["ms"] for x in b["l1"][ms_key(m)][ms_key(s_)]], 1)[0] for m in b["msim"]]
        L.append(f"| subsonic 0.3-0.9 | cd, Set B, every Ms of the range, Mach 0.3 / 0.9 | {f2(allv[0])} / {f2(allv[-1])} "
                 "| falling with Mach as in fig. 5.16 (fig. 5.17) |")
    if A:
        a = A["sub"]
        L.append(f"| subsonic 0.3-0.9 | cd, Set A, over Ms (C / linear D) | "
                 f"{rng([stat(a['l1'][ms_key(m)]['C'], 1)[0] for m in a['ms']])} / "
                 f"{rng([stat(a['l1'][ms_key(m)]['D'], 1)[0] for m in a['ms']])} | just over 10 for every Ms (fig. 5.3) |")
        L.append(f"| subsonic 0.3-0.9 | cd, Set A, MoS ROM A | {f2(np.mean([stat(a['l1'][ms_key(m)]['A'], 1)[0] for m in a['ms']]))} "
                 "| over 24 (fig. 5.6) |")
        L.append(f"| subsonic 0.3-0.9 | cl / cm, Set A, over Ms | {rng([stat(a['l1'][ms_key(m)]['C'], 0)[0] for m in a['ms']])} / "
                 f"{rng([stat(a['l1'][ms_key(m)]['C'], 2)[0] for m in a['ms']])} | under 15 for most cases, middle Ms best (figs. 5.8-5.11) |")
    if B:
        L.append(f"| subsonic 0.3-0.9 | cl, Set B, Msim = Ms, largest | "
                 f"{f2(max(same(B['sub'], m, 0) for m in B['sub']['ms']))} | under 3 (fig. 5.19) |")
    if R:
        L.append(f"| subsonic, Msim 0.6 | cl / cm, sec. 5.4, Method 1 vs 2 | "
                 f"{f2(stat(R['l1']['table52']['1']['0.6'], 0)[0])} vs {f2(stat(R['l1']['table52']['2']['0.6'], 0)[0])} / "
                 f"{f2(stat(R['l1']['table52']['1']['0.6'], 2)[0])} vs {f2(stat(R['l1']['table52']['2']['0.6'], 2)[0])} "
                 "| just over 2 vs just above 8 / about 3 vs 9 (figs. 5.27, 5.29) |")
    if ch4:
        S = ch4["sides"]

        def c4(v, k, key="l1"):
            return float(np.nanmean(np.concatenate([np.array(S[s_][key][v])[:, k] for s_ in ("sub", "super")])))

        L.append(f"| transonic 0.9-1.1 | cd, C / A / B / linear D | {f2(c4('C', 1))} / {f2(c4('A', 1))} / {f2(c4('B', 1))} / "
                 f"{f2(c4('D', 1))} | just over 7 / 9.8 / about 11.5 / about 32 (fig. 4.22) |")
        L.append(f"| transonic 0.9-1.1 | cd Linf, C / D | {f2(c4('C', 1, 'linf'))} / {f2(c4('D', 1, 'linf'))} | best / about 99 |")
        L.append(f"| transonic 0.9-1.1 | cl, C / D | {f2(c4('C', 0))} / {f2(c4('D', 0))} | under 6, D best (fig. 4.25) |")
        mixed = [(s_, i) for s_ in ("sub", "super") for i, c in enumerate(S[s_]["cases"]) if 0.98 <= c["mach"] <= 1.0]
        if mixed:
            L.append("| transonic 0.98-1 (mixed flow) | cl / cd / cm, C | "
                     + " / ".join(f2(np.nanmean([S[s_]["l1"]["C"][i][k] for s_, i in mixed])) for k in range(3))
                     + " | 4.86 / 9.78 / 5.73 (table 4.8) |")
        mos = [stat(S[s_]["mos"]["l1"], k)[0] for s_ in ("sub", "super") for k in (0, 1)]
        L.append(f"| transonic 0.9-1 / 1-1.1 | MoS against the full model, cl / cd | {f2(mos[0])} / {f2(mos[1])}, "
                 f"{f2(mos[2])} / {f2(mos[3])} | 4.18 / 5.60, 4.23 / 5.90 (table 4.4) |")
    if R:
        L.append(f"| transonic, Msim 1.0 | cl / cm, sec. 5.4, Method 1 | {f2(stat(R['l1']['table52']['1']['1'], 0)[0])} / "
                 f"{f2(stat(R['l1']['table52']['1']['1'], 2)[0])} | a spike, just over 5 (figs. 5.27, 5.29) |")
    if B:
        b = B["super"]
        L.append(f"| supersonic 1.1-3.0 | cd, Set B, Msim = Ms, Mach 1.1 / 1.7-3.0 | {f2(same(b, 1.1, 1))} / "
                 f"{rng([same(b, m, 1) for m in b['msim'] if m > 1.1])} | about 3 (fig. 5.16) |")
        allv = [stat([x for s_ in b["ms"] for x in b["l1"][ms_key(m)][ms_key(s_)]], 1)[0] for m in b["msim"]]
        L.append(f"| supersonic 1.1-3.0 | cd, Set B, every Ms of the range, over Msim | {rng(allv)} | under 6 (fig. 5.17) |")
        L.append(f"| supersonic 1.1-3.0 | cl, Set B, Msim = Ms, largest | {f2(max(same(b, m, 0) for m in b['msim']))} "
                 "| under 1.5 (fig. 5.19) |")
    if A:
        a = A["super"]
        L.append(f"| supersonic 1.1-3.0 | cd, Set A, over Ms (C / linear D) | "
                 f"{rng([stat(a['l1'][ms_key(m)]['C'], 1)[0] for m in a['ms']])} / "
                 f"{rng([stat(a['l1'][ms_key(m)]['D'], 1)[0] for m in a['ms']])} | just under 10 at Ms 1.1, falling (fig. 5.3) |")
        L.append(f"| supersonic 1.1-3.0 | cd, Set A, MoS ROM A / B | "
                 f"{f2(np.mean([stat(a['l1'][ms_key(m)]['A'], 1)[0] for m in a['ms']]))} / "
                 f"{f2(np.mean([stat(a['l1'][ms_key(m)]['B'], 1)[0] for m in a['ms']]))} | about 10 / about 15 (fig. 5.7) |")
        L.append(f"| supersonic 1.1-3.0 | cl, Set A, Ms 1.1 / 1.7-3.0 | {f2(stat(a['l1']['1.1']['C'], 0)[0])} / "
                 f"{rng([stat(a['l1'][ms_key(m)]['C'], 0)[0] for m in a['ms'] if m > 1.1])} | sharp drop from 1.1 to 1.7, "
                 "then flat; under 5 for most (figs. 5.8, 5.10) |")
    if R:
        sup = [m for m in R["msim"] if m > 1.1]
        L.append(f"| supersonic, Msim 1.7-3.0 | cd, sec. 5.4, Method 1 | "
                 f"{rng([stat(R['l1']['table52']['1'][ms_key(m)], 1)[0] for m in sup])} | about 5 (fig. 5.28) |")
        L.append(f"| supersonic, Msim 1.7-3.0 | cl, sec. 5.4, Method 1, without / with Ms 1.7, largest | "
                 f"{f2(max(stat(R['l1']['table52']['1'][ms_key(m)], 0)[0] for m in sup))} / "
                 f"{f2(max(stat(R['l1']['plus17']['1'][ms_key(m)], 0)[0] for m in sup))} | greatly reduced by 1.7 (fig. 5.27b) |")
    return L


# -- driver ------------------------------------------------------------------------------------------
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--work", default=str(ROOT / "build" / "chapter45"), help="folder for caches and results.json")
    ap.add_argument("--docs", default=str(ROOT / "docs" / "studies"), help="where chapter4.md, chapter5.md and figures/ go")
    ap.add_argument("--quick", action="store_true", help="smoke run: few cases, short runs, small ROMs")
    ap.add_argument("--studies", default=",".join(STUDIES), help=f"comma-separated subset of {','.join(STUDIES)}")
    ap.add_argument("--compose-only", action="store_true", help="rewrite the pages from WORK/results.json")
    a = ap.parse_args(argv)
    chosen = [s.strip() for s in a.studies.split(",") if s.strip()]
    bad = set(chosen) - set(STUDIES)
    if bad:
        ap.error(f"unknown studies {sorted(bad)}; choose from {','.join(STUDIES)}")
    if "setB" in chosen and "setA" not in chosen:
        chosen.insert(0, "setA")  # Set B uses Set A's ROMs
    work, docs = Path(a.work).resolve(), Path(a.docs).resolve()
    figs = docs / "figures"
    plan = QUICK if a.quick else Plan()
    work.mkdir(parents=True, exist_ok=True)
    results_path = work / ("results-quick.json" if a.quick else "results.json")
    log = Log()
    if a.compose_only:
        results = json.loads(results_path.read_text())
    else:
        results = json.loads(results_path.read_text()) if results_path.exists() else {}
        cache: dict = {}
        runners = {"ch4": lambda: study_ch4(plan, work, log, figs),
                   "setA": lambda: study_setA(plan, work, log, cache),
                   "setB": lambda: study_setB(plan, work, log, cache),
                   "range": lambda: study_range(plan, work, log, cache),
                   "climb": lambda: study_climb(plan, work, log, cache, figs)}
        for s in STUDIES:
            if s in chosen:
                log(f"study {s}")
                results[s] = runners[s]()
        import resource

        cpu = sum(getattr(resource.getrusage(w), f) for w in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
                  for f in ("ru_utime", "ru_stime"))
        results["meta"] = {"plan": asdict(plan), "quick": plan.quick, "stages_s": log.stages,
                           "seconds": time.perf_counter() - log.t0, "cpu_seconds": cpu, "studies": chosen,
                           "counts": dict(COUNTS)}
        results_path.write_text(json.dumps(results, indent=1))
    meta = dict(results["meta"])
    cmd = "python examples/chapter45_studies.py" + (" --quick" if plan.quick else "")
    cpu = meta.get("cpu_seconds")
    meta.update(command=cmd, minutes=meta["seconds"] / 60, command_full="nice -n 10 .venv/bin/" + cmd,
                cpu_text=f", {cpu / 60:.1f} CPU-min" if cpu else "")
    rel = "figures"
    ch5_figures(results.get("setA"), results.get("setB"), results.get("range"), figs)
    docs.mkdir(parents=True, exist_ok=True)
    if "ch4" in results:
        freq = (results.get("setA") or {}).get("freq")
        if freq:
            freq_figure(freq, figs / "ch4_frequency.png")
        (docs / "chapter4.md").write_text(compose_ch4(results["ch4"], meta, rel, freq))
    if any(k in results for k in ("setA", "setB", "range", "climb")):
        text = compose_ch5(results.get("setA"), results.get("setB"), results.get("range"), results.get("climb"), meta, rel,
                           results.get("ch4"))
        (docs / "chapter5.md").write_text(text)
    log(f"wrote {_rel(docs)}/chapter4.md, chapter5.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
