"""The report folder of an assessment: ``report.md`` (Markdown), ``results.json`` and PNG figures."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from . import figures
from .core import SEED_CH3_NAME, VARIANT_TEXT, Assessment

__all__ = ["write_report", "results_dict", "stats_table"]


def _f(v: float) -> str:
    return "n/a" if v is None or not np.isfinite(v) else f"{v:.2f}"


def stats_table(a: Assessment) -> str:
    """Mean and std of L1 and Linf per output and variant, as a Markdown table."""
    st = a.stats()
    lines = ["| output | ROM | mean L1 % | std L1 % | mean Linf % | std Linf % |", "|---|---|---:|---:|---:|---:|"]
    for o in a.rom.outputs:
        for v in a.variants:
            s = st[v][o]
            lines.append(f"| {o} | {v} | {_f(s['l1_mean'])} | {_f(s['l1_std'])} | {_f(s['linf_mean'])} | "
                         f"{_f(s['linf_std'])} |")
    return "\n".join(lines)


def _sweep_table(a: Assessment) -> str:
    sw = a.sweep
    head = "amplitude" if sw["parameter"] == "amplitude" else "omega rad/s"
    ks = sw.get("k")
    cols = [f"{o} L1 % ({v})" for o in a.rom.outputs[:3] for v in a.variants]
    lines = [f"| {head} |" + (" k |" if ks else "") + " " + " | ".join(cols) + " |",
             "|---:|" + ("---:|" if ks else "") + "---:|" * len(cols)]
    for i, val in enumerate(sw["values"]):
        row = [f"{val:g}"] + ([f"{ks[i]:.3f}"] if ks else [])
        row += [_f(a.comparison.l1[v][i, a.rom.outputs.index(o)]) for o in a.rom.outputs[:3] for v in a.variants]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def _case_table(a: Assessment, output: str) -> str:
    worst, median = figures.pick_cases(a, output)
    k = a.rom.outputs.index(output)
    rom = a.rom
    head = (["case"] + ([rom.conditions[0]] if rom.conditions else []) + [f"d {m}" for m in rom.modes]
            + [f"w {m}" for m in rom.modes] + [f"ROM {v} L1/Linf %" for v in a.variants])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for label, i in (("worst", worst), ("median", median)):
        c = a.cases[i]
        row = [label] + ([f"{c.conditions[0]:.2f}"] if rom.conditions else [])
        row += [f"{d:.3g}" for d in c.peaks] + [f"{w:.1f}" for w in c.omegas]
        row += [f"{_f(a.comparison.l1[v][i, k])}/{_f(a.comparison.linf[v][i, k])}" for v in a.variants]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def results_dict(a: Assessment, command: str | None = None) -> dict[str, Any]:
    """Everything measured, JSON-friendly."""
    rom = a.rom
    prov = rom.provenance
    return {
        "rom": {"name": rom.name, "content_hash": rom.content_hash, "source": a.target.source,
                "outputs": list(rom.outputs), "modes": list(rom.modes), "conditions": list(rom.conditions),
                "box": {k: list(v) for k, v in rom.box().items()}, "step_machs": rom.step_machs.tolist(),
                "sample_counts": prov.get("sample_counts"),
                "adaptive": (prov.get("campaign") or {}).get("adaptive")},
        "kind": a.kind, "against": a.against, "a_baseline": a.a_baseline, "truth": a.truth_settings, "variants": a.variants,
        "skipped": a.skipped, "n_cases": len(a.cases), "n_steps": a.n_steps, "seed": a.seed,
        "omega": list(a.omega) if a.omega else None, "sweep": a.sweep,
        "stats": a.stats(),
        "cases": [{"conditions": list(c.conditions), "peaks": list(c.peaks), "omegas": list(c.omegas),
                   "l1": {v: a.comparison.l1[v][i].tolist() for v in a.variants},
                   "linf": {v: a.comparison.linf[v][i].tolist() for v in a.variants}}
                  for i, c in enumerate(a.cases)],
        "convergence": a.convergence,
        "us_per_step": {v: a.comparison.rom_seconds[v] / max(sum(c.n_steps for c in a.cases), 1) * 1e6
                        for v in a.variants},
        "seconds": a.seconds,
        "command": command,
    }


def write_report(a: Assessment, out: str | Path, *, command: str | None = None) -> dict[str, Path]:
    """Write ``report.md``, ``results.json`` and the figures into ``out``; returns name -> path."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    rom = a.rom
    files: dict[str, Path] = {}
    files["errors"] = figures.error_bars(a, out / "errors.png")
    main_outputs = [o for o in ("cl", "cd", "cm") if o in rom.outputs] or list(rom.outputs[:3])
    for o in main_outputs:
        files[f"history_{o}"] = figures.histories(a, o, out / f"history_{o}.png")
    samples = None
    if a.target.campaign is not None and "fom" in a.target.campaign.samples:
        samples = a.target.campaign.samples["fom"][0]
    p = figures.surfaces(rom, out / "surfaces.png", outputs=main_outputs, samples=samples)
    if p:
        files["surfaces"] = p
    p = figures.convergence(a, out / "convergence.png", outputs=main_outputs)
    if p:
        files["convergence"] = p
    p = figures.sweep(a, out / "sweep.png", outputs=main_outputs)
    if p:
        files["sweep"] = p

    truth = a.truth_settings
    lines = [f"# ROM assessment: {rom.name}", ""]
    lines += [
        f"- ROM: `{a.target.source}` ({rom.content_hash or 'unsaved'}), inputs {', '.join(rom.inputs)}, "
        f"outputs {', '.join(rom.outputs)}"
        + (f", step-response Machs {', '.join(f'{m:g}' for m in rom.step_machs)}" if rom.conditions else ""),
        f"- truth: the {'full-order' if a.against == 'fom' else 'simplified'} model "
        f"(`{truth.get('model')}`" + (f", theory {truth['theory']}" if "theory" in truth else "") + ")",
    ]
    counts = rom.provenance.get("sample_counts")
    if counts:
        lines.append("- correction-factor samples: " + ", ".join(f"{k} {v}" for k, v in counts.items()))
    ad = (rom.provenance.get("campaign") or {}).get("adaptive")
    if ad:
        lines.append(f"- adaptive sampling (sec. 2.6.1): {ad['n_initial']} initial + {ad['n_added']} added = "
                     f"{ad['n_points']} points, max s^2/sigma^2 {ad['final_ratio']:.2g} "
                     f"({'met' if ad['converged'] else 'NOT met'}: tol {ad['tol']:g})")
    if a.kind == "lhs":
        box = rom.box()
        lines.append(f"- {len(a.cases)} Latin-hypercube sinusoidal cases (seed {a.seed}), {a.n_steps} steps of "
                     f"{rom.dt:g} s each; ranges (table 3.3):")
        lines += ["", "| parameter | min | max |", "|---|---:|---:|"]
        lines += [f"| {n} | {lo:g} | {hi:g} |" for n, (lo, hi) in box.items()]
        lines += [f"| omega (rad/s) | {a.omega[0]:.1f} | {a.omega[1]:.1f} |", ""]
    else:
        sw = a.sweep
        fixed = (f"omega {sw['omega']:g} rad/s" if sw["parameter"] == "amplitude" else f"amplitude {sw['amplitude']:g}")
        lines.append(f"- {sw['parameter']} sweep of mode {sw['mode']}" + (f" at Mach {sw['mach']:g}" if sw["mach"] else "")
                     + f", {fixed}, {a.n_steps} steps of {rom.dt:g} s (tables 3.1-3.2)")
        lines.append("")
    lines += ["## Variants", "", "| ROM | f_c | seed ch. 3 name |", "|---|---|---|"]
    base = {"rom": "y_nonlin = steady - the ROM's Q0, y_lin from the ROM's step responses",
            "model": "the model's own deviation: its Q0 and unit responses"}
    lines += [f"| {v} | {VARIANT_TEXT[v]}" + (f" ({base[a.a_baseline]})" if v == "A" else "") + f" | {SEED_CH3_NAME[v]} |"
              for v in a.variants]
    for v, why in a.skipped.items():
        lines.append(f"| {v} | not run: {why} | {SEED_CH3_NAME[v]} |")
    lines.append("")
    if a.kind == "lhs":
        lines += [f"## Errors over {len(a.cases)} cases (eqs. 2.19-2.20)", "", stats_table(a), "",
                  "![errors per variant](errors.png)", ""]
    else:
        lines += ["## Errors along the sweep (eq. 2.19)", "", _sweep_table(a), "", "![sweep](sweep.png)", "",
                  "## Mean over the sweep", "", stats_table(a), ""]
    lines += ["## Worst and median cases (figs. 3.15, 3.17; tables 3.5-3.6)", ""]
    for o in main_outputs:
        lines += [f"### {o}", "", _case_table(a, o), "", f"![{o} histories](history_{o}.png)", ""]
    if "surfaces" in files:
        lines += ["## Correction-factor surfaces (fig. 3.4)", "",
                  "f_c of the full-order samples over (Mach, amplitude of one mode), the other modes at zero; "
                  "dots: sampling points (red rings: those with the other modes at zero).", "",
                  "![f_c surfaces](surfaces.png)", ""]
    if a.convergence:
        lines += ["## Error against the number of sampling points (fig. 5.4)", "",
                  "ROMs built from the first n sampling points of the campaign (zero-amplitude points always kept; "
                  "for an adaptive campaign, the order in which the points were chosen), same test cases.", ""]
        outs = main_outputs
        lines += ["| ROM | points | " + " | ".join(f"mean L1 {o} %" for o in outs) + " |",
                  "|---|---:|" + "---:|" * len(outs)]
        for v, rec in a.convergence.items():
            for n, l1 in zip(rec["n_points"], rec["l1_mean"]):
                lines.append(f"| {v} | {n} | " + " | ".join(_f(l1[rom.outputs.index(o)]) for o in outs) + " |")
        lines += ["", "![convergence](convergence.png)", ""]
    total_steps = sum(c.n_steps for c in a.cases)
    lines += ["## Cost", "", "| ROM | us per step (in-process, Python) |", "|---|---:|"]
    lines += [f"| {v} | {a.comparison.rom_seconds[v] / total_steps * 1e6:.1f} |" for v in a.variants]
    lines += ["", f"Whole assessment: {a.seconds.get('total', 0.0):.1f} s.", ""]
    if command:
        lines += ["## Reproduce", "", "```", command, "```", ""]
    md = out / "report.md"
    md.write_text("\n".join(lines))
    files["report"] = md
    js = out / "results.json"
    js.write_text(json.dumps(results_dict(a, command), indent=1, default=float))
    files["results"] = js
    return files
