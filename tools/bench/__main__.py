"""``make bench``: measure everything side by side in one run and write ``docs/benchmarks.md``.

    python -m tools.bench --out docs/benchmarks.md [--quick] [--only inprocess,served,paced]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

from . import inprocess


def machine_facts() -> dict:
    import numpy as np

    facts = {
        "python": platform.python_version(),
        "numpy": np.__version__,
        "cpus": os.cpu_count(),
        "platform": platform.platform(),
    }
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    facts["cpu"] = line.split(":", 1)[1].strip()
                    break
        facts["load_average_at_start"] = os.getloadavg()
    except OSError:
        pass
    return facts


def _plot_scaling(scaling: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(scaling), figsize=(4 * len(scaling), 3.2))
    for ax, (label, rows) in zip(axes, scaling.items()):
        xs = [r[0] for r in rows]
        ax.plot(xs, [r[1]["median"] for r in rows], "o-", label="median")
        ax.plot(xs, [r[1]["p99"] for r in rows], "s--", label="p99")
        ax.set_xlabel(label)
        ax.set_ylabel("us per step")
        if max(xs) / max(min(xs), 1) > 50:
            ax.set_xscale("log")
        ax.grid(alpha=0.3)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_flat(rows: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot([r[0] for r in rows], [r[1] for r in rows], "o-")
    ax.set_xlabel("step of the run")
    ax.set_ylabel("median us per step (block of 2000)")
    ax.set_ylim(0, max(r[1] for r in rows) * 1.3)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _plot_statespace(rows: list, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2))
    L = [r["L"] for r in rows]
    ax.plot(L, [r["push_exact_us"] for r in rows], "o-", label="exact, push")
    ax.plot(L, [r["push_ss_us"] for r in rows], "s-", label="state-space, push")
    ax.plot(L, [r["step_exact_us"] for r in rows], "o--", label="exact, whole step")
    ax.plot(L, [r["step_ss_us"] for r in rows], "s--", label="state-space, whole step")
    ax.set_xscale("log")
    ax.set_xlabel("memory length L (steps)")
    ax.set_ylabel("median us")
    ax.set_ylim(0, None)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _statespace_section(quick: bool, fig_dir: Path) -> tuple[list[str], dict]:
    """Exact against state-space convolution (service/online/statespace.py) against memory length, and the target."""
    tol = 1e-6
    rows = inprocess.realization_study(tol=tol, n_steps=600 if quick else 3000)
    _plot_statespace(rows, fig_dir / "evaluator_statespace.png")
    pair = inprocess.target_pair(n_steps=2000 if quick else 10000, tol=tol)
    exact_t, ss_t = pair["exact"], pair["state_space"]
    cut = inprocess.unsettled_realization(tol=tol)
    at = next((r for r in rows if r["L"] == 2500), rows[-1])
    lines = ["### Exact against state-space convolution", "",
             "`SimulationOptions(convolution=\"state-space\", realization_tol=1e-6)`: each mode's step responses "
             "realized by ERA (docs/method.md, \"State-space realization\"), O(order) per step instead of O(L). "
             "Synthetic ROMs as above (m = 3, p = 3, n = 100, S = 1) with *settled* responses (a lag and a damped "
             "oscillation per mode and output); exact and state-space measured alternately on the same inputs. "
             "*error*: the realization's reported max step-response error relative to each channel's peak; "
             "*run diff*: max |y_conv| difference over a random 3-mode run, relative to max |y_conv|.", "",
             "![exact against state-space](figures/evaluator_statespace.png)", "",
             "| memory L | states | error | exact push us | state-space push us | exact step us | state-space step us "
             "| run diff | realize s |", "|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['L']} | {r['order']} | {r['error']:.1e} | {r['push_exact_us']:.1f} | {r['push_ss_us']:.1f} | "
              f"{r['step_exact_us']:.1f} | {r['step_ss_us']:.1f} | {r['run_rel_diff']:.1e} | {r['realize_s']:.2f} |"
              for r in rows]
    met = ss_t["median"] <= 50.0
    lines += ["", f"Target case with settled responses (states {at['order']}, error {at['error']:.1e}), the two "
              f"taking turns every 100 steps: exact median {exact_t['median']:.1f} us (p90 {exact_t['p90']:.1f}), "
              f"state-space median {ss_t['median']:.1f} us (p90 {ss_t['p90']:.1f}, p99 {ss_t['p99']:.1f}; target at "
              f"most 50 us): **{'met' if met else 'not met'}** with state-space.", "",
              f"Responses cut off before they settle (the `first-order` synthetic ROM above, L = {cut['L']}) have "
              f"no good low-order realization: the best found has {cut['order']} states and error "
              f"{cut['error']:.1e}, so `realization_tol = {tol:g}` is refused with an error naming the mode.", ""]
    return lines, {"rows": rows, "target_exact": exact_t, "target_state_space": ss_t, "unsettled": cut, "tol": tol}


def run_inprocess(quick: bool, fig_dir: Path) -> tuple[list[str], dict]:
    lines, data = [], {}
    n = 400 if quick else 1500
    t0 = time.perf_counter()
    scaling = inprocess.scaling_study(n_steps=n)
    data["scaling"] = scaling
    _plot_scaling(scaling, fig_dir / "evaluator_scaling.png")
    lines += ["## In-process evaluator", "",
              "`python -m tools.bench --only inprocess`. Cost of one `Simulation.step` (dict conditions, "
              "list inputs, a fresh result object) on synthetic ROMs; each sweep varies one size, the others at "
              "m = 3 modes, p = 3 outputs, L = 500 memory, n = 100 kriging points, S = 1 step Mach.", "",
              "![evaluator scaling](figures/evaluator_scaling.png)", ""]
    for label, rows in scaling.items():
        lines += [f"| {label} | median us | p90 | p99 | max |", "|---:|---:|---:|---:|---:|"]
        lines += [f"| {v} | {r['median']:.1f} | {r['p90']:.1f} | {r['p99']:.1f} | {r['max']:.0f} |" for v, r in rows]
        lines.append("")
    dflt = inprocess.default_rom_study(n_steps=1000 if quick else 5000, batch_steps=40 if quick else 200)
    data["default_rom"] = dflt
    targets = {"augmented (default)": 40.0, "steady": 8.0}
    lines += [f"### The default ROM ({dflt['rom']}), one compiled kernel per step", "",
              "`Simulation.step` per correction-factor scheme (targets: augmented <= 40 us, steady <= 8 us):", "",
              "| scheme | median us | p90 | p99 | max | target |", "|---|---:|---:|---:|---:|---|"]
    for label, r in dflt["schemes"].items():
        tgt = targets.get(label)
        verdict = "" if tgt is None else (f"<= {tgt:g}: {'met' if r['median'] <= tgt else 'not met'}")
        lines.append(f"| {label} | {r['median']:.1f} | {r['p90']:.1f} | {r['p99']:.1f} | {r['max']:.0f} | {verdict} |")
    lines += ["", f"A whole run in one call (`Simulation.run`): {dflt['run_us_per_step']:.1f} us a step. "
              f"`step_many` over {dflt['sessions']} sessions (rows shared among the cores): "
              f"{dflt['step_many_steps_per_s']:,.0f} session-steps/s in process.", ""]
    target = inprocess.target_case(n_steps=1000 if quick else 5000)
    data["target"] = target
    met = target["median"] <= 15.0
    lines += ["### Target: 3 modes, 3 outputs, 1,000 kriging points, 2,500-step memory, one step Mach", "",
              f"median {target['median']:.1f} us, p90 {target['p90']:.1f}, p99 {target['p99']:.1f} "
              f"(target: at most 15 us median): **{'met' if met else 'not met'}**.", ""]
    s_lines, s_data = _statespace_section(quick, fig_dir)
    lines += s_lines
    data["statespace"] = s_data
    flat = inprocess.flatness_study(total=20_000 if quick else 60_000)
    data["flatness"] = flat
    _plot_flat(flat, fig_dir / "evaluator_flatness.png")
    first, last = flat[0][1], flat[-1][1]
    lines += ["### Cost against run length", "",
              f"One run of {flat[-1][0]} steps (L = 2500): median of the first block {first:.1f} us, of the last "
              f"{last:.1f} us (ratio {last / first:.2f}); the state is bounded by the memory length, so the cost "
              "does not grow with the run.", "", "![flat](figures/evaluator_flatness.png)", ""]
    pred = inprocess.predictor_study()
    data["predictor"] = pred
    lines += ["## Kriging predictor against smt `predict_values`", "",
              "Same fitted surface (d = 4, frozen theta), same query points.", "",
              "| points n | smt, one point (us) | ours, one point (us) | smt, batch of 200 (us/pt) | ours, batch (us/pt) | max abs diff |",
              "|---:|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['n']} | {r['smt_one_us']:.0f} | {r['ours_one_us']:.1f} | {r['smt_batch_us']:.1f} | "
              f"{r['ours_batch_us']:.1f} | {r['max_abs_diff']:.1e} |" for r in pred]
    lines.append("")
    fom = inprocess.rom_vs_fom_study(cfd=not quick)
    data["rom_vs_fom"] = fom
    lines += ["## ROM against its full-order model, whole run against whole run", "",
              "Best of 5 (OpenFOAM: one run; its base flow, a one-time cost per Mach, is built first and not "
              "counted). The analytic reference models are not CFD: the piston-theory airfoil has no memory and is "
              "vectorized over the whole run, so it is *faster* than a per-step ROM. The OpenFOAM row (when "
              "OpenFOAM is installed, `make openfoam`, and the stored campaign exists) is the comparison that "
              "matters: the same chapter 3 case, Mach 7, one sinusoidal run. Target: ROM at least 1e4 times faster "
              "than OpenFOAM.", "",
              "| model | steps | full-order s | ROM s | full-order / ROM |", "|---|---:|---:|---:|---:|"]
    lines += [f"| {r['model']} | {r['steps']} | {r['fom_s']:.3f} | {r['rom_s']:.3f} | {r['ratio']:.2f} |" for r in fom]
    cfd = [r for r in fom if "OpenFOAM" in r["model"]]
    if cfd:
        r = cfd[0]
        lines += ["", f"Target ROM >= 1e4 x faster than OpenFOAM: {'met' if r['ratio'] >= 1e4 else 'not met'} "
                  f"({r['ratio']:,.0f}x; " + (f"OpenFOAM's base flow at this Mach took {r['base_flow_s']:.0f} s more)."
                  if r["base_flow_s"] >= 1 else "OpenFOAM's base flow at this Mach was already cached).")]
    else:
        lines += ["", "Target ROM >= 1e4 x faster than OpenFOAM: not measured in this run (OpenFOAM or the stored "
                  "campaign missing)."]
    lines += ["", f"(in-process section: {time.perf_counter() - t0:.0f} s)", ""]
    return lines, data


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench", description=__doc__)
    ap.add_argument("--out", default="docs/benchmarks.md", help="Markdown report to write")
    ap.add_argument("--quick", action="store_true", help="fewer samples (a smoke run, not for the record)")
    ap.add_argument("--only", default="", help="comma-separated sections: inprocess, served, paced")
    a = ap.parse_args(argv)
    out = Path(a.out)
    fig_dir = out.parent / "figures"
    fig_dir.mkdir(parents=True, exist_ok=True)
    sections = set(filter(None, a.only.split(","))) or {"inprocess", "served", "paced"}
    t0 = time.perf_counter()
    facts = machine_facts()
    lines = ["# Benchmarks", "",
             f"Written by `make bench` (`python -m tools.bench --out {a.out}`). Every figure below was "
             "measured in the same run, next to its baseline; this machine is shared and noisy, so compare "
             "figures within one report, not across reports.", "",
             "Machine: " + ", ".join(f"{k} {v}" for k, v in facts.items()), ""]
    data: dict = {"machine": facts}
    if "served" in sections:
        try:
            from . import served
        except ImportError as e:  # the served benchmarks need the service
            lines += ["## Served", "", f"not run: {e}", ""]
        else:
            s_lines, s_data = served.run(quick=a.quick, fig_dir=fig_dir)
            lines += s_lines
            data["served"] = s_data
    if "paced" in sections:  # the hardware-in-the-loop frame: 1 kHz, MCAP + Rerun on (tools/bench/paced.py)
        try:
            from . import paced
        except ImportError as e:
            lines += ["## Paced at 1 kHz", "", f"not run: {e}", ""]
        else:
            p_lines, p_data = paced.run(quick=a.quick)
            lines += p_lines
            data["paced"] = p_data
    if "inprocess" in sections:
        i_lines, i_data = run_inprocess(a.quick, fig_dir)
        lines += i_lines
        data["inprocess"] = i_data
    lines += [f"Total benchmark time: {time.perf_counter() - t0:.0f} s.", ""]
    out.write_text("\n".join(lines))
    (out.with_suffix(".json")).write_text(json.dumps(data, indent=1, default=str))
    print(f"wrote {out} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
