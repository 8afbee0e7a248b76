"""Seed chapter 3 on Euler CFD: mesh check, the OpenFOAM campaign, ROMs B/C/D against OpenFOAM runs.

    make openfoam                                   # Debian's openfoam, once
    python examples/openfoam_study.py               # docs/studies/openfoam.md, figures, stored campaign
    python examples/openfoam_study.py --quick       # a small end-to-end run (coarse mesh, few steps)

Steps: (1) mesh check: unit-step responses at Mach 8 on a coarse and a finer
mesh, and a direct step against a ramped one recovered by deconvolution;
(2) the campaign of ``examples/openfoam_halfdiamond.toml`` (step responses,
Q0(M), correction-factor points chosen by adaptive sampling on third-order
piston theory, then solved with CFD), stored in ``examples/campaigns/``;
(3) sinusoidal validation runs with OpenFOAM, and the L1/Linf errors of ROMs
C (CFD f_c), B (piston f_c at the same points) and D (linear), next to the
seed's tables 3.5-3.6; (4) the ROM/CFD cost ratio, whole run against whole run.
Every CFD run is cached (``$AEROROM_CACHE``), so a rerun only redoes what changed.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CONFIG = ROOT / "examples" / "openfoam_halfdiamond.toml"
CAMPAIGN = ROOT / "examples" / "campaigns" / "openfoam_halfdiamond"
OUTPUTS = ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")
#: seed tables 3.5 (CFD-sampled ROM, "C") and 3.6 (piston-sampled ROM, "B"), mean L1 % of cl, cd, cm
SEED_L1 = {"C": {"cl": None, "cd": None, "cm": None}, "B": {"cl": None, "cd": None, "cm": None}}


def mesh_check(meshes: dict[str, dict], mach: float, n_steps: int, tol: float, workers: int) -> dict:
    from aerorom_service.campaign.runner import RunSpec, default_cache_dir, run_all
    from aerorom_service.fom import create_model

    base = {"model": "openfoam-halfdiamond"}
    out: dict = {"mach": mach, "n_steps": n_steps, "tol": tol, "meshes": {}}
    H = {}
    for name, settings in meshes.items():
        cfg = {**base, **settings}
        model = create_model(cfg)
        specs = [RunSpec("step", (("mach", mach),), mode=k, sign=s, n_steps=n_steps) for k in range(3)
                 for s in (1.0, -1.0)]
        t0 = time.perf_counter()
        out["meshes"][name] = {**settings, "cells": model.geometry.n_cells(), "substeps": model.substeps(mach)}
        try:
            runs = run_all(cfg, specs + [RunSpec("steady", (("mach", mach),), q=(0.0, 0.0, 0.0))],
                           workers=workers, cache_dir=default_cache_dir(), label=f"mesh '{name}' step runs")
        except Exception as exc:  # a mesh whose solution diverges or never settles fails the check; say so
            out["meshes"][name]["failed"] = str(exc).splitlines()[0][:300]
            continue
        q0 = runs[-1]
        H[name] = np.stack(runs[:-1]) - q0
        out["meshes"][name]["seconds"] = time.perf_counter() - t0
    names = list(H)
    settled = slice(n_steps // 2, None)
    out["pairs"] = []
    for a, b in zip(names[:-1], names[1:]):  # each mesh against the next finer one
        coarse, fine = H[a], H[b]
        scale = np.abs(fine).max(axis=(0, 1))
        ref = np.abs(fine[:, settled].mean(1)).max(0)
        pair = {"coarse": a, "fine": b,
                "difference": dict(zip(OUTPUTS, (np.abs(coarse - fine).max(axis=(0, 1)) / scale).tolist())),
                "settled_difference": dict(zip(OUTPUTS, (np.abs(coarse[:, settled].mean(1) - fine[:, settled].mean(1))
                                                         .max(0) / ref).tolist()))}
        pair["passes"] = bool(max(pair["settled_difference"][y] for y in ("cl", "cd", "cm")) <= tol)
        out["pairs"].append(pair)
    passing = [p["coarse"] for p in out["pairs"] if p["passes"]]
    out["chosen"] = passing[0] if passing else names[-1]
    out["H"] = {k: v.tolist() for k, v in H.items()}
    return out


def ramp_check(settings: dict, mach: float, n_steps: int, ramp: int, workers: int) -> dict:
    from aerorom_service.campaign.runner import RunSpec, default_cache_dir, run_all

    direct = {"model": "openfoam-halfdiamond", **settings}
    ramped = {**direct, "step_ramp": ramp}
    spec = [RunSpec("step", (("mach", mach),), mode=0, sign=1.0, n_steps=n_steps),
            RunSpec("steady", (("mach", mach),), q=(0.0, 0.0, 0.0))]
    a = run_all(direct, spec, workers=workers, cache_dir=default_cache_dir(), label="direct step")
    b = run_all(ramped, spec, workers=workers, cache_dir=default_cache_dir(), label=f"step ramped over {ramp}")
    Ha, Hb = a[0] - a[1], b[0] - b[1]
    scale = np.abs(Ha).max(axis=0)
    return {"ramp": ramp, "max_difference": dict(zip(OUTPUTS, (np.abs(Ha - Hb).max(0) / scale).tolist())),
            "H_direct": Ha.tolist(), "H_ramped": Hb.tolist()}


def deformation_check(settings: dict, mach: float, n_steps: int) -> dict:
    """Transpiration against mesh motion (rhoCentralDyMFoam) on one sinusoidal case, the study mesh."""
    from aerorom_service.campaign.runner import RunSpec, default_cache_dir, run_all

    amps, omegas = (40.0, 15.0, 10.0), (600.0, 350.0, 800.0)
    out: dict = {"mach": mach, "n_steps": n_steps, "amplitudes": list(amps), "omegas": list(omegas)}
    spec = RunSpec("sinusoid", (("mach", mach),), amplitudes=amps, omegas=omegas, n_steps=n_steps)
    hist = {}
    for kind in ("openfoam-halfdiamond", "openfoam-halfdiamond-moving-mesh"):
        model = {"model": kind, **settings}
        run_all(model, [RunSpec("steady", (("mach", mach),), q=(0.0, 0.0, 0.0))], cache_dir=default_cache_dir())
        t0 = time.perf_counter()  # the base flow is shared and built first: not counted
        hist[kind] = run_all(model, [spec], cache_dir=default_cache_dir(), label=kind)[0]
        out[f"{kind}_seconds"] = time.perf_counter() - t0  # (0 when cached: then the first run's figure stands)
    a, b = hist["openfoam-halfdiamond"], hist["openfoam-halfdiamond-moving-mesh"]
    out["rms_difference"] = dict(zip(OUTPUTS, (np.sqrt(((a - b) ** 2).mean(0)) / (b.max(0) - b.min(0))).tolist()))
    out["transpiration"], out["moving_mesh"] = a.tolist(), b.tolist()
    return out


def campaign_and_rom(config: Path, overrides: list[str], campaign_dir: Path | None):
    from aerorom_service.offline.builder import build_from_config
    from aerorom_service.offline.config import load_config
    from aerorom_service.campaign.campaign import write_campaign

    cfg = load_config(config, overrides)
    t0 = time.perf_counter()
    rom, campaign = build_from_config(cfg)
    seconds = time.perf_counter() - t0
    if campaign_dir is not None:
        write_campaign(campaign, campaign_dir)
    return cfg, rom, campaign, seconds


def validate(rom, cfg, n_cases: int, n_steps: int, omega: tuple[float, float], workers: int, seed: int) -> dict:
    from aerorom_service.campaign.runner import default_cache_dir
    from aerorom_service.assess.validation import compare, sinusoid_cases, truth_runs

    cases = sinusoid_cases(rom, n_cases, omega=omega, n_steps=n_steps, seed=seed)
    t0 = time.perf_counter()
    truth = truth_runs(cfg.fom, rom.conditions, cases, workers=workers, cache_dir=default_cache_dir(), label="OpenFOAM validation runs")
    cfd_seconds = time.perf_counter() - t0
    cmp = compare(rom, cfg.fom, cases, variants=("C", "B", "D"), workers=workers, cache_dir=default_cache_dir(),
                  simplified=cfg.simplified)
    scheme = rom.unsteady.scheme if getattr(rom, "unsteady", None) is not None else "steady"
    if scheme != "steady":  # the seed's own steady f_c on the same surfaces, for the comparison with its tables
        from aerorom_service.online.evaluator import Simulation, SimulationOptions
        from aerorom_service.assess.validation import errors

        hist = [Simulation(rom, SimulationOptions(variant="C", fc_scheme="steady")).run(
            np.tile(np.array(c.conditions), (c.n_steps, 1)), c.inputs(rom.dt)).outputs for c in cases]
        cmp.rom["C-steady"] = hist
        cmp.l1["C-steady"], cmp.linf["C-steady"] = errors(hist, truth)
    return {"cases": cases, "truth": truth, "cmp": cmp, "cfd_seconds_wall": cfd_seconds, "scheme": scheme,
            "workers": workers}


def cold_costs(folder: Path | None, measured: dict[str, float]) -> dict[str, float]:
    """Wall times of the cold (uncached) runs: a rerun from the cache measures ~0, so the largest seen is kept.

    Stored beside the campaign in ``cost.json``.
    """
    if folder is None:
        return measured
    path = folder / "cost.json"
    old = json.loads(path.read_text()) if path.exists() else {}
    merged = {k: max(float(measured.get(k, 0.0)), float(old.get(k, 0.0))) for k in {*measured, *old}}
    folder.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(merged, indent=1, sort_keys=True) + "\n")
    return merged


def store_validation(folder: Path, rom, val: dict) -> None:
    """The OpenFOAM validation runs and the ROM's reference outputs beside the campaign, so tests need no OpenFOAM."""
    cases, cmp = val["cases"], val["cmp"]
    m = len(rom.modes)
    np.savez_compressed(
        folder / "validation.npz", truth=np.stack(val["truth"]),
        conditions=np.array([c.conditions for c in cases]), amplitudes=np.array([c.amplitudes for c in cases]),
        omegas=np.array([c.omegas for c in cases]),
        offsets=np.array([c.offsets or (0.0,) * m for c in cases]),
        phases=np.array([c.phases or (0.0,) * m for c in cases]))
    write_stored_reference(folder, rom.outputs, cases, cmp.l1, cmp.linf)


REFERENCE_CASES, REFERENCE_STEPS = (0, 1), 400  # the fixed runs whose ROM outputs every machine must reproduce


def write_stored_reference(folder: Path, outputs, cases, l1: dict, linf: dict) -> None:
    """validation.json (the errors of each variant) and the reference outputs of the ROM the stored campaign builds.

    The reference runs are what tests on any machine compare their own build against, within the
    cross-machine tolerance of docs/rom-file.md; the hash beside them holds on the machine that wrote them only.
    """
    import tempfile
    from dataclasses import replace

    from aerorom_service.offline.builder import machine_provenance
    from aerorom_service.rom.file import save_rom
    from aerorom_service.assess.validation import simulate_cases

    rom = rom_from_stored_campaign(folder)
    ref_cases = [replace(cases[i], n_steps=REFERENCE_STEPS) for i in REFERENCE_CASES]
    ref = np.stack(simulate_cases(rom, ref_cases, variant="C"))
    np.savez_compressed(folder / "reference_outputs.npz", outputs=ref, cases=np.array(REFERENCE_CASES))
    with tempfile.TemporaryDirectory() as tmp:  # the ROM as `aerorom build CONFIG --campaign-in` makes it
        rom_hash = save_rom(rom, Path(tmp) / "rom.arom")
    (folder / "validation.json").write_text(json.dumps({
        "outputs": list(outputs), "n_cases": len(cases), "n_steps": cases[0].n_steps,
        "mean_l1": {v: l1[v].mean(0).tolist() for v in l1},
        "mean_linf": {v: linf[v].mean(0).tolist() for v in linf},
        "reference": {"variant": "C", "cases": list(REFERENCE_CASES), "n_steps": REFERENCE_STEPS,
                      "rom_hash_on_writer": rom_hash, "writer": machine_provenance()}}, indent=1) + "\n")


def restore_stored(folder: Path = CAMPAIGN) -> dict:
    """Recompute validation.json and the reference outputs from the stored campaign and runs (no OpenFOAM)."""
    from aerorom_service.assess.validation import errors, read_validation_runs, simulate_cases

    rom = rom_from_stored_campaign(folder)
    cases, truth = read_validation_runs(folder / "validation.npz")
    l1, linf = {}, {}
    for v in ("C", "B", "D"):
        l1[v], linf[v] = errors(simulate_cases(rom, cases, variant=v), list(truth))
    write_stored_reference(folder, rom.outputs, cases, l1, linf)
    return {v: l1[v].mean(0) for v in l1}


def rom_from_stored_campaign(folder: Path = CAMPAIGN):
    """``aerorom build examples/openfoam_halfdiamond.toml --campaign-in examples/campaigns/openfoam_halfdiamond``."""
    from aerorom_service.offline.builder import build_from_campaign
    from aerorom_service.offline.config import load_config
    from aerorom_service.campaign.campaign import read_campaign

    return build_from_campaign(load_config(CONFIG), read_campaign(folder), "examples/campaigns/openfoam_halfdiamond")


def _table(l1: np.ndarray, linf: np.ndarray, outputs) -> list[str]:
    rows = ["| output | mean L1 % | std L1 % | mean Linf % | std Linf % |", "|---|---|---|---|---|"]
    for k, y in enumerate(outputs):
        rows.append(f"| {y} | {l1[:, k].mean():.2f} | {l1[:, k].std():.2f} | {linf[:, k].mean():.2f} | "
                    f"{linf[:, k].std():.2f} |")
    return rows


def figures(mesh: dict | None, ramp: dict | None, val: dict, rom, out: Path, deform: dict | None = None) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    made = []
    if mesh is not None:
        fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        for k, ax in enumerate(axes):
            for name, H in mesh["H"].items():
                H = np.asarray(H)
                ax.plot(H[2 * k, :, 0], label=f"{name}, +1 step")
                ax.plot(H[2 * k + 1, :, 0], "--", label=f"{name}, -1 step")
            ax.set_title(f"c_l step response, mode {k + 1}, Mach {mesh['mach']:g}")
            ax.set_xlabel("ROM step (dt = 2e-5 s)")
        axes[0].legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(out / "openfoam_mesh_check.png", dpi=110)
        plt.close(fig)
        made.append("openfoam_mesh_check.png")
    if ramp is not None:
        fig, ax = plt.subplots(figsize=(7, 3.8))
        a, b = np.asarray(ramp["H_direct"]), np.asarray(ramp["H_ramped"])
        ax.plot(a[:, 0], "k-", label="direct step (one-step ramp)")
        ax.plot(b[:, 0], "r--", label=f"ramp over {ramp['ramp']} steps, deconvolved")
        ax.set_xlabel("ROM step")
        ax.set_title("c_l unit-step response of mode 1")
        ax.legend()
        fig.tight_layout()
        fig.savefig(out / "openfoam_step_deconvolution.png", dpi=110)
        plt.close(fig)
        made.append("openfoam_step_deconvolution.png")
    if deform is not None:
        fig, axes = plt.subplots(1, 3, figsize=(14, 3.8))
        a, b = np.asarray(deform["transpiration"]), np.asarray(deform["moving_mesh"])
        t = (np.arange(len(a)) + 1) * rom.dt * 1e3
        for ax, y in zip(axes, ("cl", "cd", "cm")):
            k = OUTPUTS.index(y)
            ax.plot(t, b[:, k], "k-", lw=2, label="moving mesh")
            ax.plot(t, a[:, k], "r--", label="transpiration")
            ax.set_title(y)
            ax.set_xlabel("t, ms")
        axes[0].legend()
        fig.tight_layout()
        fig.savefig(out / "openfoam_transpiration_vs_moving.png", dpi=110)
        plt.close(fig)
        made.append("openfoam_transpiration_vs_moving.png")
    cmp = val["cmp"]
    fig, axes = plt.subplots(1, 2, figsize=(12, 4))
    for ax, metric, name in ((axes[0], cmp.l1, "L1"), (axes[1], cmp.linf, "Linf")):
        width = 0.25
        idx = np.arange(3)
        for j, v in enumerate(("C", "B", "D")):
            e = metric[v][:, :3]
            ax.bar(idx + (j - 1) * width, e.mean(0), width, yerr=e.std(0), capsize=3,
                   label={"C": "C: CFD f_c", "B": "B: piston f_c", "D": "D: linear"}[v])
        ax.set_xticks(idx, ["cl", "cd", "cm"])
        ax.set_ylabel(f"{name} error, %")
        ax.set_title(f"{name}, {len(cmp.cases)} OpenFOAM sinusoidal runs (cf. seed figs. 3.14, 3.16)")
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "openfoam_errors.png", dpi=110)
    plt.close(fig)
    made.append("openfoam_errors.png")
    k_cd = rom.outputs.index("cd")
    worst = int(np.argmax(cmp.l1["C"][:, k_cd]))
    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    t = (np.arange(cmp.cases[worst].n_steps) + 1) * rom.dt * 1e3
    for ax, y in zip(axes, ("cd", "cl")):
        k = rom.outputs.index(y)
        ax.plot(t, cmp.truth[worst][:, k], "k-", lw=2, label="OpenFOAM")
        for v, style in (("C", "r--"), ("B", "b:"), ("D", "g-.")):
            ax.plot(t, cmp.rom[v][worst][:, k], style, label=f"ROM {v}")
        ax.set_ylabel(y)
    axes[0].legend(fontsize=8)
    axes[0].set_title(f"the case of largest c_d L1 error for ROM C (cf. seed fig. 3.15): "
                      f"{_case_text(cmp.cases[worst])}")
    axes[1].set_xlabel("t, ms")
    fig.tight_layout()
    fig.savefig(out / "openfoam_worst_case.png", dpi=110)
    plt.close(fig)
    made.append("openfoam_worst_case.png")
    return made


def _case_text(c) -> str:
    return (f"M {c.conditions[0]:.2f}, d = ({', '.join(f'{a:.1f}' for a in c.amplitudes)}), "
            f"omega = ({', '.join(f'{w:.0f}' for w in c.omegas)}) rad/s")


def report(path: Path, *, mesh, ramp, deform, cfg, rom, campaign, build_seconds, val, rom_per_run, made, command) -> None:
    from aerorom_service.fom import create_model
    from aerorom_service.fom.openfoam import openfoam_version

    cmp = val["cmp"]
    model = create_model(cfg.fom)
    n = len(cmp.cases)
    samples = campaign.samples["fom"][0].shape[0]
    lines = [
        "# Seed chapter 3 on Euler CFD: OpenFOAM as the full-order model",
        "",
        f"Reproduce: `{command}` (needs `make openfoam`; every CFD run is cached, a rerun redoes only what changed).",
        "",
        f"Full-order model: `openfoam-halfdiamond` (service/fom/openfoam/), Debian OpenFOAM {openfoam_version()}, "
        f"rhoCentralFoam ({cfg.fom['flux_scheme'] if 'flux_scheme' in cfg.fom else 'Kurganov'}), "
        f"inviscid, {model.geometry.n_cells()} cells ({model.geometry.chord_cells} along the chord), "
        "transpiration boundary condition, loads integrated on the deformed surfaces. "
        "Same airfoil, modes and flight condition as the piston model of chapter 3 "
        "(docs/studies/chapter3.md): 2.5% half-diamond, chord 1.6 m, 27 km, dt 2e-5 s, modes in units of h = 3.2e-4 m.",
        "",
    ]
    if mesh is not None:
        lines += ["## Mesh check (seed sec. 3.2.1)", "",
                  f"Unit-step responses of every mode and sign at Mach {mesh['mach']:g}, {mesh['n_steps']} ROM steps:",
                  "", "| mesh | chord cells | normal cells | wall cell | cells | solver steps per ROM step | wall time s |",
                  "|---|---|---|---|---|---|---|"]
        for name, m in mesh["meshes"].items():
            took = (f"failed: {m['failed']}" if "seconds" not in m else
                    f"{m['seconds']:.0f}" if m["seconds"] >= 1 else "(the campaign's own step runs, cached)")
            lines.append(f"| {name} | {m['chord_cells']} | {m['normal_cells']} | {m['wall_cell']} | {m['cells']} | "
                         f"{m['substeps']} (max_co {m.get('max_co', 0.3)}) | {took} |")
        lines += ["", "Each mesh against the next finer one, relative to the finer mesh's largest response (whole "
                  "history) and to its largest settled value (settled: mean of the second half), every mode and sign:",
                  "", "| meshes | | " + " | ".join(OUTPUTS) + " | passes |", "|---" * (len(OUTPUTS) + 3) + "|"]
        for p in mesh["pairs"]:
            lines.append(f"| {p['coarse']} vs {p['fine']} | whole history | "
                         + " | ".join(f"{100 * p['difference'][y]:.1f}%" for y in OUTPUTS) + " | |")
            lines.append(f"| | settled | " + " | ".join(f"{100 * p['settled_difference'][y]:.1f}%" for y in OUTPUTS)
                         + f" | {'yes' if p['passes'] else 'no'} |")
        passing = [p["coarse"] for p in mesh["pairs"] if p["passes"]]
        verdict = (f"the cheapest mesh that passes is **{passing[0]}**" if passing else
                   "**no pair passes**: the settled responses to a unit step (a 2e-4-chord deflection, so pressure "
                   "changes of a fraction of a percent) still move by several percent from the medium to the fine "
                   "mesh. The campaign uses the medium mesh as the compromise (the fine one costs four times as much "
                   "a ROM step); the ROM-against-CFD errors below compare a ROM with the CFD model it was built "
                   "from and do not depend on this, but the CFD's own discretization uncertainty on the small "
                   "increments is of that order")
        lines += ["", f"Criterion: settled cl, cd, cm within {100 * mesh['tol']:.0f}% of the next finer mesh: "
                  f"{verdict}. The campaign below uses {cfg.fom['chord_cells']} chord cells.",
                  "A 60 x 16 mesh was tried first and rejected: its undeformed flow never settles (a limit cycle of "
                  "about 5e-5 in cl, 2% of the value), so its base flow fails the steady check.", "",
                  "![mesh check](figures/openfoam_mesh_check.png)", ""]
    if ramp is not None:
        lines += ["## Direct step against a ramped step, deconvolved", "",
                  f"A step ramped over {ramp['ramp']} ROM steps, and the unit-step response recovered by exact "
                  "deconvolution (`deconvolve_ramp`: H[n] = H[n-s] + s (y[n] - y[n-1])), against the direct step "
                  "(with transpiration a one-step ramp runs, so both exist). Largest difference relative to the "
                  "largest response: " + ", ".join(f"{y} {100 * v:.1f}%" for y, v in ramp["max_difference"].items())
                  + ".", "", "![deconvolution](figures/openfoam_step_deconvolution.png)", ""]
    if deform is not None:
        lines += ["## Transpiration against mesh motion", "",
                  f"One sinusoidal run at Mach {deform['mach']:g} on the study mesh, {deform['n_steps']} steps, "
                  f"d = {deform['amplitudes']}, omega = {deform['omegas']} rad/s, solved both ways "
                  "(`openfoam-halfdiamond` and `openfoam-halfdiamond-moving-mesh`, rhoCentralDyMFoam with a "
                  "displacementLaplacian mesh motion). RMS difference relative to the moving-mesh range: "
                  + ", ".join(f"{y} {100 * v:.1f}%" for y, v in deform["rms_difference"].items())
                  + f". Cost: transpiration {deform['openfoam-halfdiamond_seconds']:.0f} s, moving mesh "
                  f"{deform['openfoam-halfdiamond-moving-mesh_seconds']:.0f} s.", "",
                  "![transpiration vs mesh motion](figures/openfoam_transpiration_vs_moving.png)", ""]
    cfd_per_run = val["cfd_seconds_wall"] * val["workers"] / n if val["cfd_seconds_wall"] > 0 else float("nan")
    lines += [
        "## The campaign", "",
        f"`{CONFIG.relative_to(ROOT)}`: step responses at Mach 8 (3 modes x 2 signs, "
        f"{campaign.step_plus.shape[2]} steps), Q0 at {campaign.q0_machs.size} Mach numbers, "
        f"{samples} correction-factor points chosen by adaptive sampling (sec. 2.6.1, tol 0.01) on third-order "
        "piston theory and then solved with OpenFOAM (steady transpiration solves from freestream). "
        f"Build wall time with its CFD runs: {build_seconds:.0f} s on 2 cores shared with other work (the runs "
        "an interrupted first attempt had finished came from the cache, so the full campaign costs somewhat more).",
        f"Stored in `examples/campaigns/openfoam_halfdiamond/` (the campaign format of docs/campaign-format.md, "
        "provenance included): `aerorom build examples/openfoam_halfdiamond.toml --campaign-in "
        "examples/campaigns/openfoam_halfdiamond -o cfd.arom` rebuilds the ROM without OpenFOAM (tested bit for bit).",
        "",
        f"## ROMs against OpenFOAM: {n} sinusoidal runs", "",
        f"Latin hypercube over table 3.3 (Mach 5-9, d1 +-60, d2 +-30, d3 +-25) with omega in "
        f"[{min(min(c.omegas) for c in cmp.cases):.0f}, {max(max(c.omegas) for c in cmp.cases):.0f}] rad/s, "
        f"{cmp.cases[0].n_steps} steps ({cmp.cases[0].n_steps * rom.dt * 1e3:.0f} ms) each. Our C is the seed's "
        "ROM A (CFD f_c), our B its ROM B (piston f_c at the same points), our D its ROM C (linear).", ""]
    labels = [("C", f"ROM C: f_c kriged from CFD (f_c scheme '{val['scheme']}', as examples/openfoam_halfdiamond.toml sets it; docs/studies/unsteady-correction.md sec. 3.4)")]
    if "C-steady" in cmp.l1:
        labels.append(("C-steady", "ROM C with the seed's steady f_c lookup (same surfaces)"))
    labels += [("B", "ROM B: f_c kriged from third-order piston theory"), ("D", "ROM D: linear, y_conv")]
    for v, label in labels:
        lines += [f"**{label}**", ""] + _table(cmp.l1[v], cmp.linf[v], rom.outputs) + [""]
    lines += ["Seed (45 runs, CFL3D): c_d mean L1 under 3% for its ROMs A and B, the linear ROM far larger "
              "(its table 3.5 cases: 24.5% and 18.6% L1); c_l mean L1 under 2% for A and B (table 3.6 cases: "
              "A 3.57/1.83%, B 3.44/1.26%, linear 5.72/4.41%).", "",
              "![errors](figures/openfoam_errors.png)", "", "![worst case](figures/openfoam_worst_case.png)", "",
              "## Cost: ROM against CFD, whole run against whole run", "",
              f"OpenFOAM: {val['cfd_seconds_wall']:.0f} s wall for the {n} validation runs, {val['workers']} one-core "
              f"runs at a time: {cfd_per_run:.0f} s a run on one core. ROM C in-process on one core: "
              f"{1e3 * rom_per_run:.1f} ms a run -> ratio {cfd_per_run / rom_per_run:,.0f}x "
              "(the seed reports about three orders of magnitude against CFL3D).", "",
              "## Not done here", "",
              "- steady solves on a pre-deformed mesh for the moving-mesh model (it ramps and holds instead);",
              "- the campaign ran on the local process pool; the Dask executor (`--executor`) is tested on a "
              "loopback cluster with the piston model only.",
              ""]
    path.write_text("\n".join(lines) + _kept_section(path))


SPLIT_BEGIN, SPLIT_END = "<!-- error-split: python -m aerorom_service.assess.error_split --doc -->", "<!-- /error-split -->"


def _kept_section(path: Path) -> str:
    """The error-split section (written by ``aerorom_service.assess.error_split --doc``) kept across a rerun."""
    old = path.read_text() if path.exists() else ""
    if SPLIT_BEGIN not in old or SPLIT_END not in old:
        return ""
    return "\n" + old[old.index(SPLIT_BEGIN): old.index(SPLIT_END) + len(SPLIT_END)] + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="coarse mesh, short runs, few cases (a smoke run)")
    ap.add_argument("--cases", type=int, default=20)
    ap.add_argument("--steps", type=int, default=800)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--out", default=str(ROOT / "docs" / "studies"))
    ap.add_argument("--skip-mesh", action="store_true", help="skip the mesh and deconvolution checks")
    ap.add_argument("--campaign-out", default=None, help="where to store the campaign (default: examples/campaigns/"
                    "openfoam_halfdiamond, or none with --quick)")
    ap.add_argument("--restore", action="store_true", help="only recompute validation.json and the reference "
                    "outputs from the stored campaign and validation runs (after a builder change; no OpenFOAM)")
    a = ap.parse_args(argv)
    if a.restore:
        for v, l1 in restore_stored().items():
            print(f"ROM {v} mean L1 %: " + " ".join(f"{x:.3f}" for x in l1))
        return 0
    from aerorom_service.fom.openfoam import openfoam_available
    from aerorom_service.fom.openfoam.solver import INSTALL_HINT

    if not openfoam_available():
        print(f"OpenFOAM is not installed: {INSTALL_HINT}")
        return 2
    out = Path(a.out)
    overrides: list[str] = []
    meshes = {"coarse": {"chord_cells": 100, "normal_cells": 24, "wall_cell": 0.01},
              "medium": {"chord_cells": 140, "normal_cells": 32, "wall_cell": 0.007},
              "fine": {"chord_cells": 200, "normal_cells": 44, "wall_cell": 0.005, "max_co": 0.2}}
    n_mesh_steps = 200
    if a.quick:
        overrides = ["fom.chord_cells=40", "fom.normal_cells=8", "fom.wall_cell=0.03", "fom.settle=30",
                     "fom.steady_tol=1e-3", "fom.base_transits=4", "q0.num=3",
                     "sampling.adaptive=false", "sampling.n_lhs=4", "sampling.n_zero=1", "simplified.n_panels=40"]
        meshes = {"coarse": {"chord_cells": 40, "normal_cells": 8, "wall_cell": 0.03, "steady_tol": 1e-3,
                             "base_transits": 4},
                  "fine": {"chord_cells": 48, "normal_cells": 10, "wall_cell": 0.025, "steady_tol": 1e-3,
                           "base_transits": 4}}
        n_mesh_steps = 20
        a.cases, a.steps = min(a.cases, 2), min(a.steps, 40)
    campaign_dir = Path(a.campaign_out) if a.campaign_out else (None if a.quick else CAMPAIGN)
    cfg, rom, campaign, build_seconds = campaign_and_rom(CONFIG, overrides, campaign_dir)
    print(f"ROM built in {build_seconds:.0f} s: {campaign.samples['fom'][0].shape[0]} CFD correction-factor points",
          flush=True)
    val = validate(rom, cfg, a.cases, a.steps, (320.0, 1000.0), a.workers, a.seed)
    rom_per_run = val["cmp"].rom_seconds["C"] / len(val["cases"])
    for v in val["cmp"].l1:
        print(f"ROM {v}:\n" + "\n".join(_table(val["cmp"].l1[v], val["cmp"].linf[v], rom.outputs)), flush=True)
    deform = None
    if not a.skip_mesh:
        mesh_settings = {k: cfg.fom[k] for k in ("chord_cells", "normal_cells", "wall_cell")}
        deform = deformation_check(mesh_settings, 8.0, 20 if a.quick else 200)
        print("transpiration vs moving mesh, rms / range:", deform["rms_difference"], flush=True)
    mesh = ramp = None  # after the campaign: its runs are the ones that matter most
    if not a.skip_mesh:
        mesh = mesh_check(meshes, 8.0, n_mesh_steps, 0.05, a.workers)
        print("mesh check:", json.dumps({k: mesh[k] for k in ("meshes", "pairs", "chosen")}, indent=1), flush=True)
        ramp = ramp_check(next(iter(meshes.values())), 8.0, n_mesh_steps, 3, a.workers)
        print("ramp check:", ramp["max_difference"], flush=True)
    if a.quick:
        return 0
    made = figures(mesh, ramp, val, rom, out / "figures", deform)
    if campaign_dir is not None:
        store_validation(campaign_dir, rom, val)
    measured = {"build_seconds": build_seconds, "cfd_validation_seconds": val["cfd_seconds_wall"]}
    if mesh is not None:
        measured.update({f"mesh_{k}_seconds": m.get("seconds", 0.0) for k, m in mesh["meshes"].items()})
    if deform is not None:
        measured.update({f"{k}_seconds": deform[f"{k}_seconds"] for k in ("openfoam-halfdiamond",
                                                                            "openfoam-halfdiamond-moving-mesh")})
    costs = cold_costs(campaign_dir, measured)
    build_seconds, val["cfd_seconds_wall"] = costs["build_seconds"], costs["cfd_validation_seconds"]
    if mesh is not None:
        for k, m in mesh["meshes"].items():
            if "seconds" in m:
                m["seconds"] = costs.get(f"mesh_{k}_seconds", m["seconds"])
    if deform is not None:
        for k in ("openfoam-halfdiamond", "openfoam-halfdiamond-moving-mesh"):
            deform[f"{k}_seconds"] = costs[f"{k}_seconds"]
    cmd = "python examples/openfoam_study.py" + "".join(f" {x}" for x in (argv or []))
    report(out / "openfoam.md", mesh=mesh, ramp=ramp, deform=deform, cfg=cfg, rom=rom, campaign=campaign,
           build_seconds=build_seconds, val=val, rom_per_run=rom_per_run, made=made, command=cmd)
    print(f"wrote {out / 'openfoam.md'} and {', '.join(made)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
