"""Unsteady-aware correction factors against the seed's steady form (issue 10): regenerates
``docs/studies/unsteady-correction.md`` and ``docs/studies/figures/uc_*.png``.

    nice -n 10 python examples/unsteady_correction_study.py [--quick] [--work build/unsteady_correction]
                                                           [--compose-only]

Every ROM is built once with ``[unsteady] scheme = "augmented"`` (which also
stores the lag functions) and run three times on the same cases with
``fc_scheme = "steady"`` (the seed), ``"lagged"`` and ``"augmented"``, so the
three differ in nothing but the scheme. Case families: the appendix D circuit
over alpha 4 .. 0.1, the hypersonic half-diamond (mode-1 and mode-3 frequency
sweeps to k = 0.7, the table 3.3 multi-mode cases and a high-frequency
multi-mode set), and the subsonic wing (frequency sweeps at Mach 0.3, 0.6, 0.9
and Latin-hypercube cases). Full-order runs are cached (``$AEROROM_CACHE``).
``--quick`` is a smoke run (few cases, short runs; numbers not for the docs).
"""

from __future__ import annotations

import argparse
import json
import os
import shlex
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "studies" / "unsteady-correction.md"
FIG = ROOT / "docs" / "studies" / "figures"
SCHEMES = ("steady", "lagged", "augmented", "default")  # "default": the ROM's own (per output, as built)
LABEL = {"steady": "seed (steady)", "lagged": "lagged", "augmented": "augmented", "default": "default (per output)"}
COLOR = {"steady": "tab:red", "lagged": "tab:blue", "augmented": "tab:green", "default": "k"}
STYLE = {"steady": "-", "lagged": "-", "augmented": "-", "default": ":"}

RICCATI = "examples/riccati.toml"
RICCATI_ALPHAS = (4.0, 2.0, 1.0, 0.5, 0.2, 0.1)
RICCATI_AUG: list[str] = []  # examples/riccati.toml and the hypersonic configs carry their [unsteady] section
HYP_AUG: list[str] = []
OPENFOAM = "examples/openfoam_halfdiamond.toml"
K_VALUES = (0.035, 0.07, 0.14, 0.21, 0.35, 0.5, 0.7)
WING = "examples/agard_wing_subsonic.toml"
WING_MACHS = (0.3, 0.6, 0.9)
WING_OMEGAS = (50.0, 100.0, 200.0, 300.0, 400.0)
WING_PEAKS = (25.0, 17.5, 15.0)  # half the table 5.1 box
WING_FULL = "examples/agard_wing.toml"  # Mach 0.3-3, step Machs of table 5.2, surfaces split at Mach 1
WING_FULL_MACHS = (0.6, 0.95, 1.2, 2.0)
WING_FULL_OMEGAS = (100.0, 250.0, 400.0)


# -- running ---------------------------------------------------------------------------------------
def build(config: str, overrides: list[str]):
    from aerorom_service.offline.builder import build_from_config
    from aerorom_service.offline.config import load_config

    t0 = time.perf_counter()
    rom, campaign = build_from_config(load_config(ROOT / config, overrides), progress=False)
    return rom, campaign, time.perf_counter() - t0


def evaluate(rom, settings, cases, keep=(), truth=None):
    """L1/Linf ``(n_cases, p)`` per scheme, and the histories of the cases in ``keep``."""
    from aerorom_service.assess.metrics import l1_error, linf_error
    from aerorom_service.online.evaluator import Simulation
    from aerorom_service.assess.validation import truth_runs

    truth = truth_runs(settings, rom.conditions, cases, progress=False) if truth is None else truth
    out = {"l1": {s: [] for s in SCHEMES}, "linf": {s: [] for s in SCHEMES}}
    hist = {}
    for i, (c, tr) in enumerate(zip(cases, truth)):
        q = c.inputs(rom.dt)
        cond = np.tile(np.asarray(c.conditions, dtype=np.float64), (len(q), 1)) if rom.conditions else None
        if i in keep:
            hist[i] = {"truth": tr}
        for s in SCHEMES:
            try:
                y = Simulation(rom, fc_scheme=None if s == "default" else s).run(cond, q).outputs
            except ValueError:  # 'augmented' on a ROM without residual surfaces
                y = np.full_like(tr, np.nan)
            out["l1"][s].append(l1_error(y, tr).tolist())
            out["linf"][s].append(linf_error(y, tr).tolist())
            if i in keep:
                hist[i][s] = y
    return out, hist


def per_step_us(rom, case, repeats: int = 3) -> dict[str, float]:
    """Wall time per step of ``Simulation.run`` on ``case`` (best of ``repeats``), microseconds."""
    from aerorom_service.online.evaluator import Simulation

    q = case.inputs(rom.dt)
    cond = np.tile(np.asarray(case.conditions, dtype=np.float64), (len(q), 1)) if rom.conditions else None
    res = {}
    for s in SCHEMES:
        best = np.inf
        for _ in range(repeats):
            sim = Simulation(rom, fc_scheme=None if s == "default" else s)
            t0 = time.perf_counter()
            sim.run(cond, q)
            best = min(best, time.perf_counter() - t0)
        res[s] = 1e6 * best / len(q)
    return res


def save_hist(work: Path, name: str, hist: dict) -> None:
    for i, h in hist.items():
        np.savez(work / f"{name}_case{i}.npz", **h)  # plain float arrays: no pickle


def family(name, config, overrides, rom, campaign, seconds, cases, ks, work, keep=(), timing_case=None, truth=None):
    ev, hist = evaluate(rom, None if campaign is None else campaign.provenance["fom"]["settings"], cases, keep, truth)
    save_hist(work, name, hist)
    rec = {"name": name, "config": config, "overrides": overrides, "outputs": list(rom.outputs),
           "cases": [{"conditions": list(c.conditions), "peaks": list(c.peaks), "omegas": list(c.omegas),
                      "n_steps": c.n_steps, "k": k} for c, k in zip(cases, ks)],
           "build_seconds": seconds, "unsteady": rom.provenance.get("unsteady", {}),
           "memory_length": rom.memory_length, "keep": list(keep), **ev}
    if timing_case is not None:
        rec["us_per_step"] = per_step_us(rom, cases[timing_case])
    print(f"  {name}: {len(cases)} cases", flush=True)
    return rec


def wing_full_families(work: Path, quick: bool) -> dict:
    """The shipped Mach 0.3-3 wing ROM (examples/agard_wing.toml): sweeps between and beyond its step Machs, LHS."""
    from aerorom_service.assess.validation import make_case, sinusoid_cases

    over = ["unsteady.n_runs=12", "unsteady.n_points=150"] if quick else []
    rom, camp, sec = build(WING_FULL, over)
    n_w = 400 if quick else 1000
    out = {}
    for mach in WING_FULL_MACHS[::2] if quick else WING_FULL_MACHS:
        cases = [make_case(rom, (mach,), WING_PEAKS, (w, w, w), n_w) for w in WING_FULL_OMEGAS]
        name = f"wingfull_sweep_M{mach}"
        out[name] = family(name, WING_FULL, over, rom, camp, sec, cases, [wing_k(mach, w) for w in WING_FULL_OMEGAS],
                           work)
    cases = sinusoid_cases(rom, 6 if quick else 24, omega=(150.0, 400.0), n_steps=n_w, seed=7)
    out["wingfull_lhs"] = family("wingfull_lhs", WING_FULL, over, rom, camp, sec, cases,
                                 [wing_k(c.conditions[0], max(c.omegas)) for c in cases], work)
    return out


def openfoam_family(work: Path) -> dict:
    """The OpenFOAM ROM of the stored campaign on its 20 stored OpenFOAM validation runs (no CFD run here)."""
    sys.path.insert(0, str(ROOT / "examples"))
    from openfoam_study import CAMPAIGN, rom_from_stored_campaign

    from aerorom_service.assess.validation import SinusoidCase

    t0 = time.perf_counter()
    rom = rom_from_stored_campaign()
    sec = time.perf_counter() - t0
    data = np.load(CAMPAIGN / "validation.npz", allow_pickle=False)
    truth = list(data["truth"])
    n = data["truth"].shape[1]
    cases = [SinusoidCase(tuple(c), tuple(a), tuple(w), n, tuple(o) if any(o) else (), tuple(p) if any(p) else ())
             for c, a, w, o, p in zip(*(data[k].tolist() for k in ("conditions", "amplitudes", "omegas", "offsets",
                                                                   "phases")))]
    return family("openfoam", OPENFOAM, [], rom, None, sec, cases, [None] * len(cases), work, truth=truth)


def hyp_k(mach: float, omega: float) -> float:
    from aerorom_service.fom.atmosphere import standard_atmosphere

    return 0.8 * omega / (mach * standard_atmosphere(27000.0)[3])  # eq. 3.1, b = c/2 = 0.8 m


def wing_k(mach: float, omega: float) -> float:
    from aerorom_service.fom.wing import AgardWing

    w = AgardWing({"altitude": 5000.0})
    return 0.5 * w.c_ref * omega / (mach * w.a_inf)  # b = MAC / 2


def run_all(work: Path, quick: bool) -> dict:
    from aerorom_service.assess.validation import make_case, sinusoid_cases

    res: dict = {"quick": quick, "families": {}}
    fam = res["families"]
    t_all = time.perf_counter()
    n_ric = 1000 if quick else 3000
    alphas = (4.0, 0.5, 0.1) if quick else RICCATI_ALPHAS
    for alpha in alphas:
        over = [f"fom.alpha={alpha}", *RICCATI_AUG]
        rom, camp, sec = build(RICCATI, over)
        app_d = [make_case(rom, (), (50.0,), (2 * np.pi * 0.1,), n_ric)]  # x = 25 (1 - cos 2 pi 0.1 t), eq. D.2
        fam[f"riccati_appd_{alpha}"] = family(f"riccati_appd_{alpha}", RICCATI, over, rom, camp, sec, app_d, [None],
                                              work, keep=(0,), timing_case=0)
        lhs = sinusoid_cases(rom, 3 if quick else 8, omega=(0.15, 1.9), n_steps=n_ric, seed=7)
        fam[f"riccati_lhs_{alpha}"] = family(f"riccati_lhs_{alpha}", RICCATI, over, rom, camp, sec, lhs,
                                             [None] * len(lhs), work)
    n_h = 800 if quick else 2500
    for mode, cfg, amp in ((0, "examples/hypersonic_mode1.toml", 40.0), (2, "examples/hypersonic_mode3.toml", 10.0)):
        rom, camp, sec = build(cfg, HYP_AUG)
        ks = K_VALUES[::3] if quick else K_VALUES
        cases = []
        for k in ks:
            peaks = [0.0, 0.0, 0.0]
            peaks[mode] = amp
            w = k / hyp_k(8.0, 1.0)
            cases.append(make_case(rom, (8.0,), peaks, [w] * 3, n_h))
        name = f"hyp_mode{mode + 1}_frequency"
        fam[name] = family(name, cfg, HYP_AUG, rom, camp, sec, cases, list(ks), work, keep=(len(cases) - 1,))
    rom, camp, sec = build("examples/hypersonic_halfdiamond.toml", HYP_AUG)
    for name, omega, n in (("hyp_multimode", (100.0, 1000.0), 8 if quick else 45),
                           ("hyp_multimode_high", (1000.0, 2100.0), 4 if quick else 16)):
        cases = sinusoid_cases(rom, n, omega=omega, n_steps=n_h, seed=7)
        ks = [hyp_k(c.conditions[0], max(c.omegas)) for c in cases]
        fam[name] = family(name, "examples/hypersonic_halfdiamond.toml", HYP_AUG, rom, camp, sec, cases, ks, work,
                           timing_case=0 if name == "hyp_multimode" else None)
    over = ["unsteady.n_runs=12", "unsteady.n_points=150"] if quick else []
    rom, camp, sec = build(WING, over)
    n_w = 400 if quick else 1000
    omegas = WING_OMEGAS[::2] if quick else WING_OMEGAS
    for mach in WING_MACHS:
        cases = [make_case(rom, (mach,), WING_PEAKS, (w, w, w), n_w) for w in omegas]
        name = f"wing_sweep_M{mach}"
        fam[name] = family(name, WING, over, rom, camp, sec, cases, [wing_k(mach, w) for w in omegas], work,
                           keep=(len(cases) - 1,), timing_case=len(cases) - 1 if mach == 0.3 else None)
    cases = sinusoid_cases(rom, 6 if quick else 24, omega=(150.0, 400.0), n_steps=n_w, seed=7)
    fam["wing_lhs"] = family("wing_lhs", WING, over, rom, camp, sec, cases,
                             [wing_k(c.conditions[0], max(c.omegas)) for c in cases], work)
    fam.update(wing_full_families(work, quick))
    fam["openfoam"] = openfoam_family(work)
    # sensitivity of 'augmented' on the wing: one residual surface per region (no anchored form), without the
    # anchor runs at the step Machs, with the rate of q_eff
    res["sensitivity"] = {}
    for tag, extra in (("one surface per region (`unsteady.anchor_taper=0`)", ["unsteady.anchor_taper=0.0"]),
                       ("no anchor runs (`unsteady.anchor_runs=0`)", ["unsteady.anchor_runs=0"]),
                       ("extra_inputs lag, rate, lagrate (`unsteady.extra_inputs=['lag', 'rate', 'lagrate']`)",
                        ["unsteady.extra_inputs=['lag', 'rate', 'lagrate']"])):
        rom, camp, sec = build(WING, [*over, *extra])
        sens = {}
        for mach in (0.3,):
            cs = [make_case(rom, (mach,), WING_PEAKS, (w, w, w), n_w) for w in omegas]
            sens[f"wing_sweep_M{mach}"] = family(f"sens_{len(res['sensitivity'])}_M{mach}", WING, [*over, *extra], rom,
                                                 camp, sec, cs, [wing_k(mach, w) for w in omegas], work)
        sens["wing_lhs"] = family(f"sens_{len(res['sensitivity'])}_lhs", WING, [*over, *extra], rom, camp, sec,
                                  cases, [wing_k(c.conditions[0], max(c.omegas)) for c in cases], work)
        res["sensitivity"][tag] = {"overrides": extra, "families": sens}
    res["seconds"] = time.perf_counter() - t_all
    (work / "results.json").write_text(json.dumps(res, indent=1))
    return res


# -- figures ------------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _mean(rec, s, metric="l1"):
    return np.nanmean(np.asarray(rec[metric][s], dtype=float), axis=0)


def fig_riccati(res, path):
    plt = _plt()
    fams = res["families"]
    alphas = sorted({float(k.split("_")[-1]) for k in fams if k.startswith("riccati_appd_")}, reverse=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    for ax, kind, title in ((axes[0], "appd", "appendix D input, 25 (1 - cos 2 pi 0.1 t)"),
                            (axes[1], "lhs", "8 one-sided sinusoids, 0.02-0.3 Hz (mean)")):
        for s in SCHEMES:
            y = [_mean(fams[f"riccati_{kind}_{a}"], s)[0] for a in alphas]
            ax.plot(alphas, y, "o" + STYLE[s], color=COLOR[s], label=LABEL[s], mfc="none" if s == "default" else None)
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.invert_xaxis()
        ax.set_xlabel("alpha (memory grows to the right)")
        ax.set_ylabel("L1 error of y, %")
        ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3, which="both")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_history(work, name, res, outputs, path, title, dt, window=None):
    plt = _plt()
    rec = res["families"][name]
    i = rec["keep"][0]
    h = np.load(work / f"{name}_case{i}.npz", allow_pickle=False)
    fig, axes = plt.subplots(1, len(outputs), figsize=(5.2 * len(outputs), 3.4), squeeze=False)
    n = h["truth"].shape[0]
    sl = slice(*(window or (0, n)))
    t = (np.arange(n) + 1) * dt
    for ax, o in zip(axes[0], outputs):
        k = rec["outputs"].index(o)
        ax.plot(t[sl], h["truth"][sl, k], "k-", lw=2.2, label="full-order")
        for s in SCHEMES:
            ax.plot(t[sl], h[s][sl, k], STYLE[s], color=COLOR[s], lw=1.1, label=LABEL[s])
        ax.set_xlabel("t, s")
        ax.set_ylabel(o)
        ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig_sweeps(res, names, outputs, path, titles):
    plt = _plt()
    fams = res["families"]
    fig, axes = plt.subplots(len(names), len(outputs), figsize=(4.2 * len(outputs), 3.0 * len(names)), squeeze=False)
    for row, name in enumerate(names):
        rec = fams[name]
        k = [c["k"] for c in rec["cases"]]
        for col, o in enumerate(outputs):
            ax = axes[row][col]
            j = rec["outputs"].index(o)
            for s in SCHEMES:
                ax.plot(k, np.asarray(rec["l1"][s])[:, j], "o" + STYLE[s], color=COLOR[s], label=LABEL[s],
                        mfc="none" if s == "default" else None)
            ax.set_xlabel("reduced frequency k")
            ax.set_ylabel(f"L1 of {o}, %")
            ax.set_title(f"{titles[row]}: {o}", fontsize=9)
            ax.grid(alpha=0.3)
    axes[0][0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# -- the document ----------------------------------------------------------------------------------------
def f2(v) -> str:
    return "n/a" if v is None or not np.isfinite(v) else (f"{v:.3f}" if abs(v) < 0.1 else f"{v:.2f}")


def table(res, names, outputs, label="family") -> list[str]:
    fams = res["families"]
    head = f"| {label} | output | " + " | ".join(f"{LABEL[s]} L1 / Linf" for s in SCHEMES) + \
        " | lagged / seed | augmented / seed | default / seed |"
    L = [head, "|---|---|" + "---:|" * (len(SCHEMES) + 3)]
    for name in names:
        rec = fams[name]
        for o in outputs:
            j = rec["outputs"].index(o)
            l1 = {s: float(_mean(rec, s)[j]) for s in SCHEMES}
            li = {s: float(_mean(rec, s, "linf")[j]) for s in SCHEMES}
            cells = " | ".join(f"{f2(l1[s])} / {f2(li[s])}" for s in SCHEMES)
            ratio = " | ".join(f2(l1[s] / l1["steady"]) if l1["steady"] > 0 else "n/a"
                               for s in ("lagged", "augmented", "default"))
            L.append(f"| {_title(name)} | {o} | {cells} | {ratio} |")
    return L


def sweep_table(rec, outputs) -> list[str]:
    L = ["| k | " + " | ".join(f"{o} {s[:3]}" for o in outputs for s in SCHEMES) + " |",
         "|---:|" + "---:|" * (len(outputs) * len(SCHEMES))]
    for i, c in enumerate(rec["cases"]):
        cells = " | ".join(f2(rec["l1"][s][i][rec["outputs"].index(o)]) for o in outputs for s in SCHEMES)
        L.append(f"| {c['k']:.3f} | {cells} |")
    return L


def _title(name: str) -> str:
    t = {"hyp_mode1_frequency": "hypersonic mode 1, amplitude 40, Mach 8, k 0.035-0.7",
         "hyp_mode3_frequency": "hypersonic mode 3, amplitude 10, Mach 8, k 0.035-0.7",
         "hyp_multimode": "hypersonic multi-mode, table 3.3, 100-1000 rad/s",
         "hyp_multimode_high": "hypersonic multi-mode, 1000-2100 rad/s",
         "wing_lhs": "wing, Mach 0.3-0.9, 150-400 rad/s (LHS)",
         "openfoam": "OpenFOAM half-diamond, the 20 stored validation runs",
         "wingfull_lhs": "wing ROM Mach 0.3-3, 150-400 rad/s (LHS)"}
    if name in t:
        return t[name]
    if name.startswith("riccati_appd_"):
        return f"circuit alpha {name.split('_')[-1]}, appendix D input"
    if name.startswith("riccati_lhs_"):
        return f"circuit alpha {name.split('_')[-1]}, 8 sinusoids"
    if name.startswith("wing_sweep_M"):
        return f"wing sweep Mach {name[len('wing_sweep_M'):]}, 50-400 rad/s"
    if name.startswith("wingfull_sweep_M"):
        return f"wing ROM Mach 0.3-3, sweep Mach {name[len('wingfull_sweep_M'):]}, 100-400 rad/s"
    return name


def command(config, overrides) -> str:
    return " ".join(shlex.quote(a) for a in ["aerorom", "build", config, "-o", "rom.arom",
                                              *sum((["--set", o] for o in overrides), [])])


def target_check(res) -> list[str]:
    """The issue's target: halve the seed error where it is worst, no worse than +10% where it is good."""
    fams = res["families"]
    rows = []
    worst = [(n, "y") for n in fams if n.startswith("riccati_appd_") and float(n.split("_")[-1]) <= 0.5]
    worst += [(n, "y") for n in fams if n.startswith("riccati_lhs_") and float(n.split("_")[-1]) <= 0.5]
    for name in ("hyp_mode1_frequency", "hyp_mode3_frequency"):
        if name in fams:
            rec = fams[name]
            i = int(np.argmax([c["k"] for c in rec["cases"]]))
            for o in ("cl", "cd", "cm"):
                j = rec["outputs"].index(o)
                rows.append((f"{_title(name)}, at k = {rec['cases'][i]['k']:.2f}", o,
                             {s: rec["l1"][s][i][j] for s in SCHEMES}))
    for name, o in worst:
        rec = fams[name]
        rows.append((_title(name), o, {s: float(_mean(rec, s)[0]) for s in SCHEMES}))
    for name in [n for n in fams if n.startswith(("wing_", "wingfull_", "hyp_multimode")) or n == "openfoam"]:
        rec = fams[name]
        for o in ("cl", "cd", "cm"):
            j = rec["outputs"].index(o)
            rows.append((_title(name), o, {s: float(_mean(rec, s)[j]) for s in SCHEMES}))
    for name in [n for n in fams if n.startswith("riccati_") and float(n.split("_")[-1]) > 0.5]:
        rows.append((_title(name), "y", {s: float(_mean(fams[name], s)[0]) for s in SCHEMES}))
    L = ["| case family (mean L1 over its cases, or the one case) | output | seed L1 % | lagged | augmented | "
         "default | verdict (default) |", "|---|---|---:|---:|---:|---:|---|"]
    for title, o, v in rows:
        base, aug = v["steady"], v["default"]
        if aug == base:
            verdict = "same (the seed's form)"
        elif aug <= 0.5 * base:
            verdict = f"halved or better ({aug / base:.2f}x)"
        elif aug <= base:
            verdict = f"better, not halved ({aug / base:.2f}x)"
        elif aug <= 1.1 * base:
            verdict = f"within +10% ({aug / base:.2f}x)"
        else:
            verdict = f"**worse** ({aug / base:.2f}x)"
        L.append(f"| {title} | {o} | {f2(base)} | {f2(v['lagged'])} | {f2(v['augmented'])} | {f2(aug)} | {verdict} |")
    return L


def selection_table(res) -> list[str]:
    """Per ROM and output: the held-out check runs' mean L1 of each scheme and the scheme the build stored."""
    L = ["### 3.5 What each ROM chose per output", "",
         "With `[unsteady] select` (default) an 'augmented' build runs `check_runs` (12) held-out sinusoidal runs plus "
         "`check_anchor_runs` (3) at each step Mach, with their own seed, and stores per output the scheme of lowest "
         "mean L1 on them (ties: the simpler); that is the 'default' column above. Mean L1 % on the check runs:", "",
         "| ROM | output | steady | lagged | augmented | chosen |", "|---|---|---:|---:|---:|---|"]
    seen = set()
    for name, rec in res["families"].items():
        sel = rec.get("unsteady", {}).get("selection")
        key = (rec["config"], tuple(rec["overrides"]))
        if not sel or key in seen:
            continue
        seen.add(key)
        lab = rec["config"] + (" " + " ".join(o for o in rec["overrides"] if o.startswith("fom.")) if rec["overrides"] else "")
        for k, o in enumerate(rec["outputs"]):
            vals = " | ".join(f2(sel["mean_l1"][s][k]) for s in ("steady", "lagged", "augmented"))
            L.append(f"| {lab} | {o} | {vals} | {sel['output_schemes'][k]} |")
    L += ["", "At each step Mach of an anchored ROM the build also compares, on the check runs at that Mach only, the "
          "seed's form with the ROM's per-output default; an output whose seed form is better there keeps it at the "
          "step Mach (`f_c = K(q) + psi (f_c' - K(q))`, the same taper as the anchored residual). Mean L1 % at the step "
          "Machs (seed / default):", "", "| ROM | step Mach | runs | " + " | ".join(["cl", "cd", "cm"]) +
          " | keeps the seed's form |", "|---|---:|---:|---:|---:|---:|---|"]
    seen = set()
    for name, rec in res["families"].items():
        chk = rec.get("unsteady", {}).get("selection", {}).get("anchor_check")
        if not chk or rec["config"] in seen:
            continue
        seen.add(rec["config"])
        for ms, v in chk.items():
            cells = " | ".join(f"{f2(v['steady'][rec['outputs'].index(o)])} / {f2(v['default'][rec['outputs'].index(o)])}"
                               for o in ("cl", "cd", "cm"))
            L.append(f"| {rec['config']} | {ms} | {v['runs']} | {cells} | {', '.join(v['keep_seed']) or 'none'} |")
    return L + [""]


def compose(res, work) -> str:
    fams = res["families"]
    alphas = sorted({float(k.split("_")[-1]) for k in fams if k.startswith("riccati_appd_")}, reverse=True)
    ric_over = [f"fom.alpha=ALPHA", *RICCATI_AUG]
    L = ["# Beyond the seed: correction factors that know about unsteadiness", "",
         "Generated by `nice -n 10 python examples/unsteady_correction_study.py` (do not edit by hand; "
         f"{res['seconds'] / 60:.0f} min on this machine with the full-order runs cached"
         + ("; **quick smoke run, numbers not for use**" if res["quick"] else "") + ").", ""]
    L += INTRO.splitlines()
    L += ["", "## 3. Results", "",
          "Mean L1 / Linf (eqs. 2.19-2.20, percent of the truth's range) over each family's cases; every ROM was "
          "built once and run with the three schemes and with its own per-output choice ('default', sec. 3.5), so the "
          "columns differ in nothing but the scheme. The last three columns are the mean L1 of the scheme over the "
          "seed's (below 1: better).", "",
          "### 3.1 The appendix D circuit across memory lengths", "",
          "`y' + alpha y + 0.01 y^2 = x(t)`, dt 0.01 s, 3000 steps (30 s), the ROM of `examples/riccati.toml` "
          "(25 + 1 steady samples, box x in [0, 50]) for each alpha; 'augmented' trained on 24 runs of 3000 steps, "
          "one-sided sinusoids of 0.1-3 rad/s, 300 residual points, 12 check runs. Build: "
          f"`{command(RICCATI, ric_over)}`.", ""]
    L += table(res, [f"riccati_appd_{a}" for a in alphas] + [f"riccati_lhs_{a}" for a in alphas], ["y"])
    mem = ", ".join(f"{a:g}: {fams[f'riccati_appd_{a}']['memory_length']}" for a in alphas)
    L += ["", f"Memory length L (steps) per alpha: {mem}.", "",
          "![circuit](figures/uc_riccati_alpha.png)", "",
          "![circuit history](figures/uc_riccati_history.png)", ""]
    L += ["### 3.2 The hypersonic half-diamond airfoil", "",
          "Piston theory (the full-order model of `docs/studies/chapter3.md`), dt 2e-5 s, 2500 steps. Sweeps: the "
          "single-mode ROMs of `examples/hypersonic_mode1.toml` / `hypersonic_mode3.toml` at Mach 8 (tables 3.1-3.2); "
          "multi-mode: the 105-point ROM of `examples/hypersonic_halfdiamond.toml` on the 45 table-3.3 cases of "
          "chapter 3 (seed 7) and on 16 cases at 1000-2100 rad/s (k up to 1.1 at Mach 5). 'augmented': 48 runs of "
          "500 steps at 30-2400 rad/s plus 8 anchor runs at the step Mach 8, 400 residual points, 12 + 3 check runs "
          "(Mach 8 is inside the Mach region [5, 9], not an edge, so no anchored form); build with "
          f"`{command('examples/hypersonic_halfdiamond.toml', HYP_AUG)}` (likewise the mode configs).", ""]
    L += table(res, ["hyp_mode1_frequency", "hyp_mode3_frequency", "hyp_multimode", "hyp_multimode_high"],
               ["cl", "cd", "cm"])
    for name in ("hyp_mode1_frequency", "hyp_mode3_frequency"):
        L += ["", f"{_title(name)}, L1 % per k (steady / lagged / augmented / default):", ""]
        L += sweep_table(fams[name], ["cl", "cd", "cm"])
    L += ["", "![hypersonic sweeps](figures/uc_hypersonic_frequency.png)", "",
          "![hypersonic history](figures/uc_hypersonic_history.png)", ""]
    wing = fams["wing_lhs"]
    L += ["### 3.3 The wing, Mach 0.3-0.9, high reduced frequency", "",
          "The AGARD 445.6-like reference model (strip theory with Mach-dependent indicial memory, not CFD), dt 1e-3 s, "
          "1000 steps; ROM `examples/agard_wing_subsonic.toml`: step responses at Mach 0.3 and 0.9 (table 5.2's "
          "subsonic pair, Method 1 blend), 80 + 5 steady samples (fewer than `examples/agard_wing.toml`'s 100 + 11, "
          "to keep the build affordable), 'augmented' from 48 runs of 500 steps at 20-450 rad/s plus 8 anchor runs at each step Mach, "
          f"400 residual points per surface (anchored form at both step Machs), 12 + 2 x 3 check runs; memory length L = {wing['memory_length']} steps. Sweeps: amplitudes (25, 17.5, 15) "
          "(half the box), all three modes at one frequency; LHS: 24 cases over the box, 150-400 rad/s. "
          f"Build: `{command(WING, [])}` ({wing['build_seconds']:.0f} s here).", ""]
    L += table(res, [f"wing_sweep_M{m}" for m in WING_MACHS] + ["wing_lhs"], ["cl", "cd", "cm"])
    for m in WING_MACHS:
        L += ["", f"{_title(f'wing_sweep_M{m}')}, L1 % per k (steady / lagged / augmented / default):", ""]
        L += sweep_table(fams[f"wing_sweep_M{m}"], ["cl", "cd", "cm"])
    L += ["", "![wing sweeps](figures/uc_wing_frequency.png)", "", "![wing history](figures/uc_wing_history.png)", ""]
    full = [n for n in fams if n.startswith("wingfull_")]
    if full:
        rec = fams[full[-1]]
        L += ["### 3.3b The wing from Mach 0.3 to 3", "",
              "The shipped ROM of `examples/agard_wing.toml` (step Machs 0.3, 0.9, 1.05, 1.1, 3.0 of table 5.2, surfaces "
              "split at Mach 1, 100 + 11 steady samples; 'augmented' from 48 runs at 20-450 rad/s plus 8 anchor runs at "
              "each step Mach, anchored form at Mach 0.3 and 3.0, the region edges; 27 check runs) on sweeps "
              f"(amplitudes as in 3.3, {', '.join(f'{w:g}' for w in WING_FULL_OMEGAS)} rad/s) between and beyond its step "
              "Machs and on 24 LHS cases over the whole box, 150-400 rad/s. Build: "
              f"`{command(WING_FULL, [])}` ({rec['build_seconds']:.0f} s here).", ""]
        L += table(res, full, ["cl", "cd", "cm"])
        L.append("")
    if "openfoam" in fams:
        of = fams["openfoam"]
        L += ["### 3.4 The OpenFOAM half-diamond (CFD)", "",
              "The ROM `aerorom build examples/openfoam_halfdiamond.toml --campaign-in "
              "examples/campaigns/openfoam_halfdiamond` (rhoCentralFoam, `docs/studies/openfoam.md`) on the 20 stored "
              f"OpenFOAM validation runs ({of['cases'][0]['n_steps']} steps, 333-995 rad/s). No CFD training or check "
              "runs were made for 'augmented' (about 1 h of OpenFOAM per 20 runs here), so it is n/a and the build "
              "cannot choose per output. 'lagged' gains 2-4% on cl and gaf3 but loses 13% on cd and 20% on gaf2: this "
              "is the one family here where it is worse than the seed's form beyond noise, so the configuration sets "
              "`[unsteady] scheme = \"steady\"` (the 'default' column; chosen on these same runs, so that column is "
              "not an independent measurement).", ""]
        L += table(res, ["openfoam"], list(of["outputs"]))
        L.append("")
    L += selection_table(res)
    if res.get("sensitivity"):
        L += ["Sensitivity of 'augmented' on the wing (mean L1 %, same cases; 'steady' and 'lagged' do not depend on "
              "these options):", "", "| build | family | cl | cd | cm |", "|---|---|---:|---:|---:|"]
        rows = [("as above", {"wing_sweep_M0.3": fams["wing_sweep_M0.3"], "wing_lhs": fams["wing_lhs"]}, [])]
        rows += [(tag, v["families"], v["overrides"]) for tag, v in res["sensitivity"].items()]
        for tag, fs, ov in rows:
            for key, rec in fs.items():
                vals = " | ".join(f2(float(_mean(rec, "augmented")[rec["outputs"].index(o)])) for o in ("cl", "cd", "cm"))
                L.append(f"| {tag} | {_title(key)} | {vals} |")
        L.append("")
    L += ["## 4. Against the target", "",
          "The issue's target: at least halve the seed-form error where it is worst (the circuit at alpha <= 0.5, the "
          "highest reduced frequencies), and no worse than 10% relative where the seed form is already good.", ""]
    L += target_check(res)
    L += ["", "## 5. Cost per step", "",
          "Wall time of `Simulation.run` per step (best of 3, this machine, shared with other jobs: the numbers scatter "
          "by a factor of 2 between runs; compare within a row), microseconds:", "",
          "| ROM, case | memory L | " + " | ".join(LABEL[s] for s in SCHEMES) + " |",
          "|---|---:|" + "---:|" * len(SCHEMES)]
    for name, rec in fams.items():
        if "us_per_step" in rec:
            L.append(f"| {_title(name)} | {rec['memory_length']} | "
                     + " | ".join(f"{rec['us_per_step'][s]:.0f}" for s in SCHEMES) + " |")
    L += ["", "Build cost of 'augmented' (training runs, features, residual fits; the check runs of `select` come on "
          "top):", "",
          "| ROM | training runs x steps | check runs | residual points | feature s | fit s |",
          "|---|---:|---:|---:|---:|---:|"]
    seen = set()
    for name, rec in fams.items():
        u = rec.get("unsteady", {})
        key = (rec["config"], tuple(rec["overrides"]))
        if key in seen or u.get("scheme") != "augmented":
            continue
        seen.add(key)
        lab = rec["config"] + (" " + " ".join(o for o in rec["overrides"] if o.startswith("fom.")) if rec["overrides"] else "")
        n_check = u.get("selection", {}).get("check_runs", 0)
        L.append(f"| {lab} | {u['n_runs']} x {u['n_steps']} | {n_check} | {u['n_points']} | {u['feature_seconds']} | "
                 f"{u['fit_seconds']} |")
    L += CLOSING.splitlines()
    return "\n".join(L) + "\n"


INTRO = r"""
The seed's correction factor is steady: `f_c` is looked up at the instantaneous modal amplitudes and multiplies
a convolution output that lags them (eq. C.4), so its error grows with reduced frequency and with the memory of
the system (sec. 6.2: phase shift and peak over-prediction; appendix D: past 80% L1 for long memories). Its first
recommendation for future work (sec. 6.5) is an unsteady term in the correction factor. This study adds two, each
causal and O(memory) per step, each selectable per ROM, per output and per run, and measures them against the
seed's form on the seed's own test setups.

## 1. The schemes

Notation as in `docs/method.md`: modes `i`, step Machs `s`, sign parts `u = u+ - u-` of each input,
`du[k] = u[k] - u[k-1]`, memory length `L`, kriging surfaces `K_s(c, q)` of `f_c` (eq. 2.13), `delta` (eq. 2.10).
All schemes keep eq. C.4, `y_corr[s] = f_c[s] (y_conv[s] + delta) - delta`, and the Mach blend (sec. 5.4); they
differ only in `f_c[s]`.

**`steady` (the seed).** `f_c[s] = K_s(c, q[n])`.

**`lagged` (lag-consistent effective amplitudes).** `f_c[s] = K_s(c, q_eff[s])` with, per mode and sign part,

    q_eff,i[n] = q_i[n] - r_i[n],     r_i[n] = sum_{j=0}^{L-2} (1 - h_i[j]) du_i[n-j]

`h_i` is the mode's *lag function*, from the ROM's own step responses (`lag_functions`): the responses of every
output normalised by their settled values and fitted by one shape in least squares,
`h[j] = sum_k H_k[j] H_k[inf] / sum_k H_k[inf]^2` (outputs scaled by their largest settled magnitude), then its lower
monotone envelope `min_{j' >= j} h[j']` clipped to [0, 1]; the first sample, where a step puts its grid-velocity
impulse (eq. 2.18), is kept only if it lies on that rise. `q_eff` is the Duhamel sum of the input with `h_i`, i.e.
the amplitude the linear ROM's lagging part has reached, and the deficit form above is the same sum written so
that it is *exactly* zero once the input has been held for `L - 1` steps. Because `h` is non-decreasing in [0, 1]
and ends at 1, `q_eff` is a weighted mean of past inputs (weights `h[j] - h[j-1] >= 0` summing to 1): it never
leaves the range the input visited, so it never leaves the sampled box. Idea: `f_c` was sampled on settled states,
where the nonlinearity sees the same amplitude the linear part has reached; looking it up at the amplitude the
linear part *has reached now* keeps that pairing during motion. For a first-order lag (the appendix D circuit)
`K(q_eff)` applied to `y_conv = H[inf] q_eff` is a Wiener model, the linear dynamics followed by the steady
nonlinearity. Where the step responses have no lag past the impulse (piston theory: `H = [H0, H_inf, H_inf, ...]`),
`h = 1` and the scheme *is* the seed's form, bit for bit (`resolve_scheme` then drops it). No extra full-order runs.

**`augmented` (unsteady coordinates as extra kriging dimensions).**

    f_c[s] = K_s(c, q_eff[s]) + E_s(z) - E_s(z0),   z = (c, q_eff[s], r[s], v),   z0 = (c, q_eff[s], 0, 0)

with `r[s] = q - q_eff[s]` (the lag, per mode) and `v_i = (q_i[n] - q_i[n-1]) / dt` (the modal velocity, the
seed's own suggestion in sec. 6.5); `[unsteady] extra_inputs` chooses among these and the rate of `q_eff`
(`"lagrate"`), default `["lag", "rate"]`. `E_s` is one kriging surface per output, step Mach and Mach region of the
residual `(y_fom - Q0 + delta) / (y_conv[s] + delta) - K_s(c, q_eff[s])` along full-order sinusoidal runs: the
`f_c` that would have made the ROM exact at that step, minus what `lagged` gives. The questions this raises, and
the answers here:

* *Sampling.* Velocities cannot be held, so there are no steady samples of them: the samples are the time steps
  of `n_runs` full-order runs with `q_i = d_i sin(omega_i t)` (or `d_i (1 - cos omega_i t) / 2`, a smooth ramp up and
  down, on one-sided modes), a Latin hypercube over the box, the amplitudes and `omega` in `[unsteady] omega`
  (with its own seed, apart from any assessment case), plus `anchor_runs` (8) more at each step-response Mach,
  where the ROM's linear part is exact and the residual of a nearly linear output should vanish. Every step is a
  candidate; `n_points` per surface are taken by farthest-point sampling in standardised `z`. Features are
  computed with the online classes themselves.
* *Steady state.* At `r = v = 0` the term `E_s(z) - E_s(z0)` is zero by construction, whatever `E_s` learned, so
  the steady behaviour is the seed's surface `K_s` and the steady samples keep their meaning; `E_s` only has to
  learn the unsteady part, not re-learn the steady one.
* *Noise.* The residual is not an exact function of `z` (the truth's state is not the ROM's), so the fit uses a
  nugget (`[unsteady] nugget`, 1e-4 of the standardised variance) and `z` is clipped to the sampled box.
* *Cost.* `n_runs` extra full-order runs (the seed's CFD would pay for these; each gives `n_steps` samples) and
  one more kriging surface per step Mach and region. Online: two more kriging evaluations per step and step Mach.

* *The step Machs (anchored form).* Between two step Machs the residual also carries the blend error of the
  linear part, which is zero at a step Mach and grows away from it; one kriging surface over the whole region
  smears that error onto the step Machs, where the seed's form is often already exact to 0.03%. Where a Mach
  region has a step Mach `M_s` as an edge, the residual is therefore fitted in two parts,

      E_s(z) = A_s(z') + psi(phi) B_s(z),   phi = |M - M_s| / (region width),   psi = smoothstep(phi / anchor_taper)

  `A_s` over `z' = z` without Mach, fitted on the anchor runs at `M_s` only (where the linear part is exact), `B_s`
  on what `A_s` leaves in the region's other runs, `psi` rising from 0 at `M_s` to 1 at `anchor_taper` (0.25) of
  the region. At `M_s` the residual is what runs at `M_s` showed; `E(z) - E(z0)` is still zero at rest, term by
  term. Two more kriging evaluations per step Mach online.
* *Per output (`select`).* Which scheme wins depends on the output (lift is nearly linear; drag is not), so an
  'augmented' build also runs `check_runs` (12) held-out sinusoidal runs plus `check_anchor_runs` (3) at each step
  Mach, with their own seed, scores the three schemes on them (mean L1, eq. 2.19) and stores per output the one
  that scores lowest (ties: the simpler) as the ROM's default (manifest `output_schemes`). Online the outputs that
  chose 'steady' take the seed surface at `q`, those that chose 'lagged' drop the residual (a 0/1 mask: the same
  bits as a run of that scheme); a run or session that asks for a scheme (`fc_scheme`) gets it for every output.

**Steady limit, both schemes.** A held input makes every `du` of the last `L - 1` steps exactly `0.0`, so
`r = 0.0`, `v = 0.0`, `q_eff = q` and `z = z0` bit for bit; `f_c` is then the seed's value with the same bits
(`tests/test_unsteady_correction.py` checks it on a held input after any ramp, and `f_c = 1` for a linear
system under every scheme). Both are causal (step `n` uses inputs up to `n` only; tested by changing later
inputs), and a streamed run, a batch (`run`), a `step_many` batch and a served run give identical bits.

## 2. Where it lives

* Online: `service/online/unsteady_correction.py` (lag functions, per-run state, lookups); the evaluator calls it
  from `Simulation` and `step_many` (`SimulationOptions.fc_scheme`: `None` = the ROM's own scheme, or `"steady"`,
  `"lagged"`, `"augmented"`). Run snapshots (`Simulation.state`, served-session snapshots) carry its state.
* Offline: `service/offline/unsteady.py`, build section `[unsteady]` (`docs/configuration.md`). A build without
  training frequencies (`omega`) gets `"lagged"`: it costs no full-order run, and in the measurements below it is
  better than the seed's form or the same in most families (not everywhere: sec. 4). With `omega`,
  `scheme = "augmented"` adds the training and check runs and chooses per output. The shipped configurations use
  'augmented' where the measurements below show it winning: `examples/riccati.toml`, the chapter-3 default ROM
  (`examples/hypersonic_halfdiamond.toml`, served by `make demo`), `hypersonic_mode1/3.toml`,
  `agard_wing_subsonic.toml` and `agard_wing.toml` (Mach 0.3-3, sec. 3.3b); the OpenFOAM configuration (no CFD
  training runs; 'lagged' measured worse on its drag, sec. 3.4) keeps the seed's 'steady'. On ROMs whose step responses have no lag past the impulse (piston theory),
  `"lagged"` is the steady form and the builder stores no scheme at all, so such ROMs keep their content hash.
* Served: the catalog lists each ROM's `fc_scheme`, `fc_schemes` and `fc_output_schemes`; an open may ask for any
  of `fc_schemes` (`Service.open(..., fc_scheme="steady")`, `docs/protocol.md`).
* ROM file: manifest key `unsteady_correction` and arrays `unsteady/...` (`docs/rom-file.md`). Files without the
  key, i.e. every file written before, load and run as the seed's steady form, with their content hash unchanged.
"""

CLOSING = r"""

## 6. Reading the numbers

* **Memory (the circuit).** `lagged` alone removes most of the appendix D error: the seed's form multiplies a
  slow, lagging `y_conv` by an `f_c` taken at the current (already large) input, so at alpha 0.1 it over-predicts
  by more than the whole range of the truth; at `q_eff` the two are paired again. What is left is that the true
  circuit's time constant depends on its amplitude (`1 / sqrt(alpha^2 + 4 eps x)`: about 1 s at x = 25, but 4.5 s for
  the unit step the ROM was identified from at alpha 0.1), which no lookup of a steady surface can supply;
  `augmented` learns part of it from the training runs.
* **Velocity (the airfoil).** Piston theory has no memory past the one-step grid-velocity impulse, so `lagged` is
  the seed's form there (identical numbers). The seed's high-k drag error is the velocity entering the nonlinear
  pressure, `p(w_t + U w_x)`, which a steady `f_c(q)` cannot see; the modal velocity as a kriging dimension can.
* **The wing.** Drag is where the steady `f_c` fails: it goes as `alpha_e^2` of the lagged incidence, and at high k
  the lag shrinks the true drag oscillation to a small range (see the history figure) that the seed's form
  over-shoots by several times. `lagged` halves that error (the lagged amplitude is the right one for the
  circulatory part), `augmented` more; the rest is the modal-velocity part of `alpha_e` (`q_dot R / U`, large at
  low speed), which neither reproduces fully. The seed's lift and moment errors between the step Machs 0.3 and 0.9
  (Mach 0.6, the LHS cases) are mostly not `f_c` at all but the linear part: the blended step responses carry the
  wrong memory (the memory time depends on Mach), which `lagged` cannot change. The residual of `augmented` is
  fitted against the ROM's own `y_conv[s]`, so it corrects that too (Mach 0.6 lift 9.9 -> 4.0%, LHS 10.0 -> 2.1%).
  At Mach 0.3 and 0.9 themselves lift is nearly linear and the seed's form is already accurate to 0.03-0.08% L1.
  With one residual surface per Mach region (sensitivity table, `anchor_taper=0`) the blend error learned between
  the step Machs leaked onto them: 0.25% on lift and 0.69% on moment at Mach 0.3, 5-9x the seed. The anchored form
  (sec. 1) brings that to 0.041% and 0.067% (moment now better than the seed, lift 1.5x it: 0.014 percentage points)
  and costs a little between the step Machs (LHS lift 2.07% against 1.69% without anchor runs at all). Adding
  the rate of `q_eff` (`extra_inputs`) helps the LHS cases further (1.44 / 3.67 / 1.42) at no cost at Mach 0.3;
  measured on the same cases, so not made the default.
* **The wing from Mach 0.3 to 3 (sec. 3.3b).** Over the whole box the default cuts lift, drag and moment by 3-5x
  (LHS), lift by 2-15x at Mach 0.6, 1.2 and 2.0 (0.9x at 0.95, next to the step Mach 0.9). Not everywhere: the
  moment at Mach 1.2 (between the step Machs 1.1 and 3.0, the longest blend gap) is 2x worse than the seed's form,
  and drag stays large where the reference wing's drag lags most (68-69% at Mach 0.6 and 0.95). At the step Mach
  0.3 the check runs kept the seed's form for gaf2 (sec. 3.5): the one output of any ROM here where that mechanism
  triggered.
* **CFD (OpenFOAM).** The one measured family where `lagged` is worse than the seed beyond noise (cd +13%, gaf2
  +20%); its step responses settle within a few steps and the drag's lag differs from the lift's, so a shared lag
  shape mispairs drag. A per-output lag function was tried (`f_c` of each output looked up at that output's own
  effective amplitude) and was worse (cd 12.8% L1), so it is not offered. The configuration keeps the seed's form.
* **Per-output choice.** On every ROM built here the check runs chose 'augmented' for every output (sec. 3.5), so
  the 'default' column equals 'augmented' except where the Mach 0.3-3 wing keeps the seed's form for gaf2 at Mach
  0.3; the choice is what protects a ROM whose residual fit is poor for some output, which none of these was (the
  mechanism itself is tested bit for bit in `tests/test_unsteady_correction.py`). The wing's lift at Mach 0.3 shows why the check runs
  do not keep the seed there: over the whole amplitude box (the check runs) the seed's lift at Mach 0.3 errs by
  0.22% L1 and 'augmented' by 0.024%; only at the sweep's half-box amplitudes, where lift is nearly linear, is the
  seed's 0.027% the better one.
* **What the target check says.** Where the seed's form is worst (the circuit at alpha <= 0.5, the highest k on
  the airfoil, the wing's drag and its lift and moment between the step Machs) the default cuts the error by 2x to
  50x. Not met: the airfoil's mode-3 drag (0.68% L1, flat in k: not an unsteady error; 0.65% with `augmented`), the
  wing's lift at Mach 0.3 (0.027 -> 0.041% L1, the "no worse than +10%" rule; moment at 0.3 and everything at 0.9
  are better than the seed), the Mach 0.3-3 wing's moment at Mach 1.2 (3.05 -> 5.99%), the airfoil's mode-3 moment
  (+8%, within the rule), and the OpenFOAM ROM, where no scheme beats the seed's form on drag and that form stays
  its default.

## 7. Reproduce

    nice -n 10 python examples/unsteady_correction_study.py            # everything, into build/unsteady_correction
    nice -n 10 python examples/unsteady_correction_study.py --compose-only   # the document and figures again

Per ROM: `aerorom build CONFIG -o rom.arom [--set ...]` with the overrides quoted above, then runs with
`Simulation(rom, fc_scheme="steady" | "lagged" | "augmented")`, or `Simulation(rom)` for the ROM's own choice per
output (the 'default' column).
"""


def main(work: Path, quick: bool = False, compose_only: bool = False, only: str | None = None) -> None:
    os.chdir(ROOT)
    work = work.resolve()
    work.mkdir(parents=True, exist_ok=True)
    if only:  # one group again, merged into the stored results
        res = json.loads((work / "results.json").read_text())
        t0 = time.perf_counter()
        res["families"].update({"wing-full": wing_full_families, "openfoam": lambda w, q: {
            "openfoam": openfoam_family(w)}}[only](work, quick))
        res["seconds"] = res.get("seconds", 0.0) + time.perf_counter() - t0
        (work / "results.json").write_text(json.dumps(res, indent=1))
    else:
        res = json.loads((work / "results.json").read_text()) if compose_only else run_all(work, quick)
    FIG.mkdir(parents=True, exist_ok=True)
    fig_riccati(res, FIG / "uc_riccati_alpha.png")
    a_min = min(float(k.split("_")[-1]) for k in res["families"] if k.startswith("riccati_appd_"))
    fig_history(work, f"riccati_appd_{a_min}", res, ["y"], FIG / "uc_riccati_history.png",
                f"appendix D circuit, alpha {a_min}", 0.01)
    fig_sweeps(res, ["hyp_mode1_frequency", "hyp_mode3_frequency"], ["cl", "cd", "cm"],
               FIG / "uc_hypersonic_frequency.png", ["mode 1, amplitude 40", "mode 3, amplitude 10"])
    fig_history(work, "hyp_mode1_frequency", res, ["cl", "cd"], FIG / "uc_hypersonic_history.png",
                "hypersonic mode 1, amplitude 40, Mach 8, highest k (last 300 steps)", 2e-5, window=(-300, None))
    fig_sweeps(res, [f"wing_sweep_M{m}" for m in WING_MACHS], ["cl", "cd", "cm"], FIG / "uc_wing_frequency.png",
               [f"Mach {m}" for m in WING_MACHS])
    fig_history(work, "wing_sweep_M0.3", res, ["cl", "cd", "cm"], FIG / "uc_wing_history.png",
                "wing, Mach 0.3, 400 rad/s (last 200 steps)", 1e-3, window=(-200, None))
    DOC.parent.mkdir(parents=True, exist_ok=True)
    DOC.write_text(compose(res, work))
    print(f"wrote {DOC.relative_to(ROOT)}")


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--work", type=Path, default=ROOT / "build" / "unsteady_correction")
    ap.add_argument("--quick", action="store_true", help="smoke run: few cases, short runs")
    ap.add_argument("--compose-only", action="store_true", help="redo the document and figures from WORK/results.json")
    ap.add_argument("--only", choices=("wing-full", "openfoam"), default=None,
                    help="run one group again and merge it into WORK/results.json, then compose")
    a = ap.parse_args()
    main(a.work, quick=a.quick, compose_only=a.compose_only, only=a.only)
    sys.exit(0)
