"""Where the OpenFOAM ROM's error comes from (issue 19): linear part, correction factor, unsteady residual.

On the stored validation runs of ``examples/campaigns/openfoam_halfdiamond/`` the error of ROM C
(``y = Q0 + f_c (y_conv + delta) - delta``) is split into

(a) the **linear part**: the ROM's and the CFD's responses to the same input history scaled down to
    ``+-eps`` of it, combined as ``(y(+eps u) - y(-eps u)) / (2 eps)``. The odd combination removes
    the even (quadratic) terms and the base flow's residual drift (both runs start from the same base
    flow), leaving the linear response up to ``O(eps^2)``. For the ROM it is ``y_conv`` plus the
    linear (Mach-slope) part of ``f_c``; ``y_conv`` alone is reported beside it;
(b) the **correction factor**: ``f_c`` at the sampling points (``samples_fom.csv``) against the
    leave-one-out prediction of its kriging surface (hyperparameters of the full fit, the closed form
    of Dubrule 1983: ``e_i = [R^-1 (y - mu)]_i / [R^-1]_ii`` on the generalized-least-squares mean),
    expressed in output units ``(f_c,loo - f_c) (y_lin + delta)`` and relative to the validation runs'
    output ranges;
(c) the **nonlinear remainder**: total error minus (a), which holds the kriging error along the
    trajectory and the unsteady nonlinear part the steady ``f_c`` cannot represent.

And the step responses' signal-to-noise per mode and output: the settled response to a unit step
against the control run's drift (the undeformed run from the same base flow, which the model
subtracts) and against the high-frequency noise left in the stored response.

Then (issue 19, item 3) ROMs rebuilt from the stored campaign with other step responses (+-10-unit steps,
a second step Mach) on the 20 stored validation runs and on new held-out runs.

    python -m aerorom_service.assess.error_split --run-cfd               # small-amplitude runs, control run
    python -m aerorom_service.assess.error_split --run-steps 10          # +-10-unit steps at Mach 8
    python -m aerorom_service.assess.error_split --run-steps 1 --step-mach 6
    python -m aerorom_service.assess.error_split --run-heldout 3         # new sinusoidal validation runs
    python -m aerorom_service.assess.error_split --run-near-zero 6       # steady CFD near zero amplitude
    python -m aerorom_service.assess.error_split                         # the split: tables, figure
    python -m aerorom_service.assess.error_split --doc                   # its section of docs/studies/openfoam.md

Every OpenFOAM run goes through the cached runner, one at a time, and stops before ``STOP_UTC``; the runs
are stored in ``examples/campaigns/openfoam_halfdiamond_v2/`` (README.md there), so everything but the
``--run-*`` steps needs no OpenFOAM.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
CAMPAIGN = ROOT / "examples" / "campaigns" / "openfoam_halfdiamond"
V2 = ROOT / "examples" / "campaigns" / "openfoam_halfdiamond_v2"
CONFIG = ROOT / "examples" / "openfoam_halfdiamond.toml"
FIGURE = ROOT / "docs" / "figures" / "openfoam_error_split.png"
SMALL_CASES = (6, 16)  # a low-Mach case with large C errors, and one at the step-response Mach
EPS = 0.1
SMALL_STEPS = 400
STOP_UTC = "20:05"


def _fom_settings() -> dict:
    from ..offline.config import load_config

    return dict(load_config(CONFIG).fom)


def _before_stop(stop: str = STOP_UTC) -> bool:
    now = time.gmtime()
    h, m = (int(x) for x in stop.split(":"))
    return now.tm_hour * 60 + now.tm_min < h * 60 + m - 3  # a run takes ~1-3 minutes


def run_small_amplitude(cases_idx=SMALL_CASES, eps: float = EPS, n_steps: int = SMALL_STEPS,
                        out: Path = V2 / "small_amplitude.npz") -> dict:
    """OpenFOAM at ``+-eps`` times stored validation cases (one run at a time, cached); stored in ``out``."""
    from ..assess.validation import read_validation_runs
    from ..campaign.runner import RunSpec, default_cache_dir, run_all

    cases, _ = read_validation_runs(CAMPAIGN / "validation.npz")
    fom = _fom_settings()
    done = dict(np.load(out)) if out.exists() else {}
    for k in ("eps", "n_steps"):
        done.pop(k, None)
    for i in cases_idx:
        c = cases[i]
        for s, tag in ((eps, "plus"), (-eps, "minus")):
            key = f"case{i}_{tag}"
            if key in done:
                continue
            if not _before_stop():
                print(f"stopping before {STOP_UTC} UTC: {key} not run", flush=True)
                return done
            spec = RunSpec("sinusoid", (("mach", c.conditions[0]),), amplitudes=tuple(s * a for a in c.amplitudes),
                           omegas=c.omegas, n_steps=n_steps)
            t0 = time.perf_counter()
            done[key] = run_all(fom, [spec], workers=1, cache_dir=default_cache_dir(), label=key)[0]
            done[f"{key}_seconds"] = np.array(time.perf_counter() - t0)
            print(f"{key}: {done[f'{key}_seconds']:.0f} s", flush=True)
            out.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(out, eps=np.array(eps), n_steps=np.array(n_steps), **done)
    return done


def run_control(mach: float = 8.0, n_steps: int = 200, out: Path = V2 / "control.npz") -> np.ndarray:
    """The undeformed control run the step responses subtract (base flow at ``mach`` continued), and ``Q0``."""
    from ..fom import create_model

    if out.exists():
        return np.load(out)["control"]
    model = create_model(_fom_settings())
    t0 = time.perf_counter()
    y = model._control(mach, n_steps)  # cached beside the base flow; the very run step_response subtracts
    q0 = np.load(model._base_flow(mach) / "q0.npy")
    np.savez_compressed(out, control=y, q0=q0, mach=np.array(mach), seconds=np.array(time.perf_counter() - t0))
    return y


def run_step_amplitude(amplitude: float = 10.0, mach: float = 8.0, n_steps: int = 200,
                       out: Path = V2 / "steps_amplitude.npz") -> dict:
    """Step responses to steps of ``+-amplitude`` units at ``mach`` (control-run subtracted, as the campaign's)."""
    from ..campaign.runner import RunSpec, default_cache_dir, run_all

    fom = _fom_settings()
    done = dict(np.load(out)) if out.exists() else {}
    for k in ("amplitude", "mach"):
        done.pop(k, None)
    for i in range(3):
        for s, tag in ((amplitude, "plus"), (-amplitude, "minus")):
            key = f"mode{i}_{tag}"
            if key in done:
                continue
            if not _before_stop():
                print(f"stopping before {STOP_UTC} UTC: {key} not run", flush=True)
                return done
            t0 = time.perf_counter()
            done[key] = run_all(fom, [RunSpec("step", (("mach", mach),), mode=i, sign=s, n_steps=n_steps)],
                                workers=1, cache_dir=default_cache_dir(), label=key)[0]
            done[f"{key}_seconds"] = np.array(time.perf_counter() - t0)
            print(f"{key}: {done[f'{key}_seconds']:.0f} s", flush=True)
            out.parent.mkdir(parents=True, exist_ok=True)
            np.savez_compressed(out, amplitude=np.array(amplitude), mach=np.array(mach), **done)
    return done


def run_heldout(n_cases: int = 3, seed: int = 23, n_steps: int = 800, out: Path = V2 / "heldout.npz") -> None:
    """New sinusoidal OpenFOAM runs (a Latin hypercube of its own seed, as the stored 20 but not used to choose
    anything), one at a time, stored as ``validation.npz`` is (``assess.validation.read_validation_runs``)."""
    from ..assess.validation import sinusoid_cases, truth_runs
    from ..campaign.runner import default_cache_dir

    cases = sinusoid_cases(_rom(), n_cases, omega=(320.0, 1000.0), n_steps=n_steps, seed=seed)
    truth, done = [], []
    for c in cases:
        if not _before_stop():
            print(f"stopping before {STOP_UTC} UTC: {len(done)} of {len(cases)} held-out runs", flush=True)
            break
        t0 = time.perf_counter()
        truth.append(truth_runs(_fom_settings(), ("mach",), [c], workers=1, cache_dir=default_cache_dir(),
                                label="held-out run")[0])
        done.append(c)
        print(f"held-out M {c.conditions[0]:.2f}: {time.perf_counter() - t0:.0f} s", flush=True)
        np.savez_compressed(out, truth=np.stack(truth), conditions=np.array([c.conditions for c in done]),
                            amplitudes=np.array([c.amplitudes for c in done]),
                            omegas=np.array([c.omegas for c in done]), offsets=np.zeros((len(done), 3)),
                            phases=np.zeros((len(done), 3)), seed=np.array(seed))


def run_near_zero(n: int = 6, fraction: float = 0.15, out: Path = V2 / "samples_near_zero.npz") -> None:
    """Steady CFD at ``n`` points near zero amplitude (``[sampling] n_near_zero``, ``near_zero``; the builder's
    own specs, so the cache is shared with a build that sets them), one at a time."""
    from ..campaign.campaign import read_campaign
    from ..campaign.runner import RunSpec, default_cache_dir, run_all
    from ..offline.sampling import near_zero_points

    camp = read_campaign(CAMPAIGN)
    x = near_zero_points(camp.box_lo, camp.box_hi, n_conditions=1, n=n, fraction=fraction, seed=1)
    xs, ys = [], []
    for row in x:
        if not _before_stop():
            print(f"stopping before {STOP_UTC} UTC: {len(xs)} of {n} near-zero points", flush=True)
            break
        t0 = time.perf_counter()
        spec = RunSpec("steady", conditions=(("mach", float(row[0])),), q=tuple(map(float, row[1:])),
                       method="steady", ramp_steps=200)
        ys.append(run_all(_fom_settings(), [spec], workers=1, cache_dir=default_cache_dir(), label="near zero")[0])
        xs.append(row)
        print(f"near-zero point {row.round(3).tolist()}: {time.perf_counter() - t0:.0f} s", flush=True)
        np.savez_compressed(out, x=np.array(xs), y=np.array(ys), fraction=np.array(fraction))


# -- the split ------------------------------------------------------------------------------------------


def _rom():
    sys.path.insert(0, str(ROOT / "examples"))
    from openfoam_study import rom_from_stored_campaign

    return rom_from_stored_campaign(CAMPAIGN)


def _l1(err: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Mean |err| over the run relative to the truth's range, % (eq. 2.19)."""
    return 100.0 * np.abs(err).mean(0) / (truth.max(0) - truth.min(0))


def linear_split(rom, small: dict, cases_idx=SMALL_CASES) -> dict:
    """Parts (a) and (c) on the cases that have small-amplitude runs."""
    from dataclasses import replace

    from ..assess.validation import read_validation_runs, simulate_cases

    cases, truth = read_validation_runs(CAMPAIGN / "validation.npz")
    eps, n = float(small["eps"]), int(small["n_steps"])
    out = {}
    for i in cases_idx:
        if f"case{i}_minus" not in small:
            continue
        c = replace(cases[i], n_steps=n)
        scaled = [replace(c, amplitudes=tuple(s * a for a in c.amplitudes)) for s in (eps, -eps)]
        T = truth[i, :n]
        rC = simulate_cases(rom, [c], variant="C")[0]
        rD = simulate_cases(rom, [c], variant="D")[0]
        pC, mC = simulate_cases(rom, scaled, variant="C")
        pD, mD = simulate_cases(rom, scaled, variant="D")
        plus, minus = small[f"case{i}_plus"], small[f"case{i}_minus"]
        lin_cfd = (plus - minus) / (2 * eps)  # odd part: drift and even terms cancel
        lin_romC, lin_conv = (pC - mC) / (2 * eps), (pD - mD) / (2 * eps)
        e_total, e_lin, e_conv = rC - T, lin_romC - lin_cfd, lin_conv - lin_cfd
        out[i] = {"mach": c.conditions[0], "amplitudes": c.amplitudes, "omegas": c.omegas, "n_steps": n,
                  "l1_total": _l1(e_total, T), "l1_linear": _l1(e_lin, T), "l1_conv": _l1(e_conv, T),
                  "l1_rest": _l1(e_total - e_lin, T), "l1_D": _l1(rD - T, T),
                  "t": (np.arange(n) + 1) * rom.dt, "truth": T, "romC": rC, "e_total": e_total, "e_lin": e_lin,
                  "e_conv": e_conv, "e_rest": e_total - e_lin, "lin_cfd": lin_cfd, "lin_romC": lin_romC,
                  "lin_conv": lin_conv}
    return out


def sample_factors(rom, campaign) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``x`` (n, 1+m), ``f_c`` (n, p) and ``y_lin + delta`` (n, p) at the CFD sampling points, as the builder forms them."""
    from ..rom.formulas import correction_factor

    x, y = campaign.samples["fom"]
    q = x[:, 1:]
    sp, sm = rom.step_plus[0, :, -1], rom.step_minus[0, :, -1]  # (m, p) settled offsets at Ms
    y_lin = np.maximum(q, 0.0) @ sp + np.maximum(-q, 0.0) @ sm
    y_nl = y - rom.q0_at(x[:, 0])
    return x, correction_factor(y_nl, y_lin, rom.delta), y_lin + rom.delta


def correction_split(rom, campaign, ranges: np.ndarray) -> dict:
    """Part (b): ``f_c`` at each sampling point against the leave-one-out prediction of its surface.

    The hyperparameters are the full fit's (``refit_with_theta`` on the other points), so this is the
    error of the interpolation alone, the usual leave-one-out estimate of a kriging surface.
    """
    from ..fit.kriging import refit_with_theta

    surf = rom.corrections["fom"].surfaces[0][0]
    x, fc, scale = sample_factors(rom, campaign)
    loo = np.empty_like(fc)
    for k in range(len(x)):
        keep = np.arange(len(x)) != k
        s = refit_with_theta(surf, x[keep], np.ascontiguousarray(fc[keep].T))
        loo[k] = s.predict(x[k : k + 1])[0]
    dy = (loo - fc) * scale  # in output units (y_corr = f_c (y_conv + delta) - delta)
    zero = np.all(x[:, 1:] == 0.0, axis=1)
    corr = (fc - 1.0) * scale  # the correction itself: y_nonlin - y_lin
    return {"x": x, "fc": fc, "loo": loo, "dy": dy, "zero": zero, "correction": corr,
            "rms_pct": 100 * np.sqrt((dy[~zero] ** 2).mean(0)) / ranges,
            "max_pct": 100 * np.abs(dy[~zero]).max(0) / ranges,
            "mean_abs_pct": 100 * np.abs(dy[~zero]).mean(0) / ranges,
            "correction_rms_pct": 100 * np.sqrt((corr[~zero] ** 2).mean(0)) / ranges}


def signal_to_noise(campaign, control: dict | None) -> dict:
    """Per mode, sign and output: the settled unit-step response against the control run's drift
    (``max |control - Q0|`` over the same 200 steps, what the model subtracts) and against the
    step-to-step noise left in the stored response's settled half."""
    from ..rom.model import q0_at

    q0 = q0_at(campaign.q0_machs, campaign.q0_values, float(campaign.step_machs[0]))
    out = {}
    for sign, H in (("+", campaign.step_plus[0]), ("-", campaign.step_minus[0])):
        d = H - q0
        L = d.shape[1]
        settled = np.abs(d[:, L // 2:].mean(1))  # (m, p)
        noise = np.diff(d[:, L // 2:], axis=1).std(1) / np.sqrt(2)
        out[sign] = {"settled": settled, "noise": noise, "snr_noise": settled / noise}
    if control is not None:
        drift = np.abs(control["control"] - control["q0"]).max(0)
        out["drift"] = drift
        for sign in ("+", "-"):
            out[sign]["snr_drift"] = out[sign]["settled"] / drift
    return out


def figure(lin: dict, corr: dict, snr: dict, outputs, path: Path = FIGURE) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    show = ("cl", "cd", "cm")
    ks = [list(outputs).index(y) for y in show]
    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    ax = axes[0, 0]
    parts = [("l1_total", "total (ROM C vs CFD)", "k"), ("l1_linear", "(a) linear part: ROM C at +-eps", "tab:blue"),
             ("l1_conv", "(a') y_conv at +-eps", "tab:cyan"), ("l1_rest", "(c) nonlinear remainder", "tab:red"),
             ("l1_D", "linear ROM D, full amplitude", "0.7")]
    width = 0.8 / len(parts)
    groups = [(i, y) for i in lin for y in show]
    for j, (key, lab, col) in enumerate(parts):
        vals = [lin[i][key][list(outputs).index(y)] for i, y in groups]
        ax.bar(np.arange(len(groups)) + (j - len(parts) / 2 + 0.5) * width, vals, width, color=col, label=lab)
    ax.set_xticks(np.arange(len(groups)))
    ax.set_xticklabels([f"{y}\ncase {i}\nM {lin[i]['mach']:.2f}" for i, y in groups], fontsize=8)
    if lin:
        ax.set_ylabel(f"L1 % of the CFD range (first {next(iter(lin.values()))['n_steps']} steps)")
    ax.set_title("error split on the runs with small-amplitude CFD (a, c)")
    ax.legend(fontsize=7)
    ax = axes[0, 1]
    if lin:
        i = max(lin, key=lambda k: lin[k]["l1_total"][0])
        r, t = lin[i], lin[i]["t"] * 1e3
        k = list(outputs).index("cl")
        ax.plot(t, r["e_total"][:, k], "k-", label="total error, ROM C - CFD")
        ax.plot(t, r["e_lin"][:, k], "tab:blue", label="(a) linear part: ROM C - CFD at +-eps")
        ax.plot(t, r["e_rest"][:, k], "tab:red", lw=0.8, label="(c) remainder")
        ax.set_title(f"c_l error history, case {i} (M {r['mach']:.2f})")
        ax.set_xlabel("t, ms")
        ax.legend(fontsize=7)
    ax = axes[1, 0]
    xs = np.arange(len(show))
    ax.bar(xs - 0.3, [corr["correction_rms_pct"][k] for k in ks], 0.3, color="0.7", label="the correction itself (rms)")
    ax.bar(xs, [corr["rms_pct"][k] for k in ks], 0.3, color="tab:green", label="(b) leave-one-out error (rms)")
    ax.bar(xs + 0.3, [corr["max_pct"][k] for k in ks], 0.3, color="tab:olive", label="(b) leave-one-out error (max)")
    ax.set_xticks(xs)
    ax.set_xticklabels(show)
    ax.set_ylabel("% of the mean validation range")
    ax.set_title(f"(b) f_c surface at its {int((~corr['zero']).sum())} non-zero sampling points, in output units")
    ax.legend(fontsize=7)
    ax = axes[1, 1]
    m = snr["+"]["settled"].shape[0]
    lab = [f"q{i + 1}{s}" for i in range(m) for s in "+-"]
    xs = np.arange(len(lab))
    for j, (k, y) in enumerate(zip(ks, show)):
        noise = [snr[s]["snr_noise"][i, k] for i in range(m) for s in "+-"]
        ax.semilogy(xs + 0.08 * j, noise, "o", color=f"C{j}", label=f"{y}: settled / step noise")
        if "drift" in snr:
            dr = [snr[s]["snr_drift"][i, k] for i in range(m) for s in "+-"]
            ax.semilogy(xs + 0.08 * j, dr, "x", color=f"C{j}", ms=9, label=f"{y}: settled / control drift")
    ax.axhline(1.0, color="k", lw=0.5)
    ax.set_xticks(xs)
    ax.set_xticklabels(lab)
    ax.set_title("unit-step responses at Mach 8: signal to noise")
    ax.legend(fontsize=6, ncol=2)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def split(write_figure: bool = True) -> dict:
    """Everything of the split from stored files (no OpenFOAM)."""
    from ..assess.validation import read_validation_runs
    from ..campaign.campaign import read_campaign

    rom = _rom()
    campaign = read_campaign(CAMPAIGN)
    _, truth = read_validation_runs(CAMPAIGN / "validation.npz")
    ranges = (truth.max(1) - truth.min(1)).mean(0)
    small = dict(np.load(V2 / "small_amplitude.npz")) if (V2 / "small_amplitude.npz").exists() else None
    control = dict(np.load(V2 / "control.npz")) if (V2 / "control.npz").exists() else None
    lin = linear_split(rom, small) if small is not None else {}
    corr = correction_split(rom, campaign, ranges)
    snr = signal_to_noise(campaign, control)
    res = {"outputs": rom.outputs, "linear": lin, "correction": corr, "snr": snr, "ranges": ranges}
    if write_figure:
        res["figure"] = figure(lin, corr, snr, rom.outputs)
    return res


def markdown(res: dict) -> str:
    outs = res["outputs"]
    show = [outs.index(y) for y in ("cl", "cd", "cm")]
    rows = ["| case | Mach | output | total L1 (ROM C) | (a) linear part, ROM C | (a') y_conv | (c) remainder | ROM D |",
            "|---|---|---|---|---|---|---|---|"]
    for i, r in res["linear"].items():
        for k in show:
            rows.append(f"| {i} | {r['mach']:.2f} | {outs[k]} | {r['l1_total'][k]:.2f} | {r['l1_linear'][k]:.2f} | "
                        f"{r['l1_conv'][k]:.2f} | {r['l1_rest'][k]:.2f} | {r['l1_D'][k]:.2f} |")
    c = res["correction"]
    rows += ["", "| output | correction itself, rms | LOO error rms | LOO mean abs | LOO max |", "|---|---|---|---|---|"]
    for k in show:
        rows.append(f"| {outs[k]} | {c['correction_rms_pct'][k]:.2f} | {c['rms_pct'][k]:.2f} | "
                    f"{c['mean_abs_pct'][k]:.2f} | {c['max_pct'][k]:.2f} |")
    s = res["snr"]
    rows += ["", "| mode, sign | " + " | ".join(f"{outs[k]} settled / noise" for k in show)
             + (" | " + " | ".join(f"{outs[k]} settled / drift" for k in show) if "drift" in s else "") + " |",
             "|---" * (1 + len(show) * (2 if "drift" in s else 1)) + "|"]
    m = s["+"]["settled"].shape[0]
    for i in range(m):
        for sg in "+-":
            cells = [f"{s[sg]['snr_noise'][i, k]:.0f}" for k in show]
            if "drift" in s:
                cells += [f"{s[sg]['snr_drift'][i, k]:.1f}" for k in show]
            rows.append(f"| q{i + 1}{sg} | " + " | ".join(cells) + " |")
    return "\n".join(rows)


# -- item 3: better CFD step responses, measured on the stored validation runs ------------------------------


def _steps_file(mach: float, amplitude: float) -> Path:
    return V2 / ("steps_amplitude.npz" if (mach, amplitude) == (8.0, 10.0) else
                 f"steps_mach{mach:g}_amplitude{amplitude:g}.npz")


def _have_steps(mach: float, amplitude: float) -> bool:
    f = _steps_file(mach, amplitude)
    return f.exists() and all(f"mode{i}_{t}" in np.load(f) for i in range(3) for t in ("plus", "minus"))


def _unit_responses(campaign, mach: float, amplitude: float, odd_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Offsets ``(m, N, p)`` per unit of the ``+-amplitude`` steps at ``mach`` (stored campaign: amplitude 1 at 8)."""
    from ..rom.model import q0_at

    q0 = q0_at(campaign.q0_machs, campaign.q0_values, mach)
    if (mach, amplitude) == (8.0, 1.0):
        return campaign.step_plus[0] - q0, campaign.step_minus[0] - q0
    d = np.load(_steps_file(mach, amplitude))
    assert float(d["amplitude"]) == amplitude and float(d["mach"]) == mach
    hp = np.stack([(d[f"mode{i}_plus"] - q0) / amplitude for i in range(3)])
    hm = np.stack([(d[f"mode{i}_minus"] - q0) / amplitude for i in range(3)])
    if odd_only:  # the linear (odd) part from these steps, the even part from the unit steps
        up, um = _unit_responses(campaign, mach, 1.0)
        odd, even = (hp - hm) / 2, (up + um) / 2
        hp, hm = even + odd, even - odd
    return hp, hm


def v2_campaign(campaign, *, amplitude: float | dict = 1.0, extra_machs: tuple[float, ...] = (),
                odd_only: bool = False, near_zero: bool = False):
    """The stored campaign with its Mach-8 step responses taken per unit from ``+-amplitude`` steps (a number,
    or ``{output: amplitude}``, default 1: the stored unit steps) and unit-step responses at ``extra_machs``
    added. Without the simplified samples (ROM B needs its own model's unit responses at every step Mach)."""
    from dataclasses import replace

    from ..rom.model import q0_at

    amps = amplitude if isinstance(amplitude, dict) else {y: amplitude for y in campaign.outputs}
    machs = sorted({8.0, *extra_machs})
    plus, minus = [], []
    for ms in machs:
        q0 = q0_at(campaign.q0_machs, campaign.q0_values, ms)
        hp, hm = _unit_responses(campaign, ms, 1.0)
        hp, hm = hp.copy(), hm.copy()
        if ms == 8.0:
            for a in sorted(set(amps.values())):
                cols = [k for k, y in enumerate(campaign.outputs) if amps[y] == a]
                ap_, am_ = _unit_responses(campaign, ms, a, odd_only=odd_only)
                hp[..., cols], hm[..., cols] = ap_[..., cols], am_[..., cols]
        plus.append(q0 + hp)
        minus.append(q0 + hm)
    prov = {**campaign.provenance, "v2": {"mach8_step_amplitude": amps, "odd_only": odd_only, "step_machs": machs}}
    x, y = campaign.samples["fom"]
    if near_zero:  # the steady CFD points near zero amplitude (run_near_zero)
        nz = np.load(V2 / "samples_near_zero.npz")
        x, y = np.concatenate([x, nz["x"]]), np.concatenate([y, nz["y"]])
        prov["v2"]["near_zero_points"] = int(len(nz["x"]))
    return replace(campaign, step_machs=np.array(machs), step_plus=np.stack(plus), step_minus=np.stack(minus),
                   samples={"fom": (x, y)}, baselines={}, provenance=prov).validate()


def step_noise(campaign, amplitude: float, mach: float = 8.0) -> dict:
    """Settled response per unit and its step-to-step noise per unit, ``(m, p)`` per sign, from ``+-amplitude`` steps."""
    hp, hm = _unit_responses(campaign, mach, amplitude)
    out = {}
    for sign, d in (("+", hp), ("-", hm)):
        L = d.shape[1]
        out[sign] = {"settled": np.abs(d[:, L // 2:].mean(1)),
                     "noise": np.diff(d[:, L // 2:], axis=1).std(1) / np.sqrt(2)}
    return out


def v2_figure(campaign, res: dict, path: Path = ROOT / "docs" / "figures" / "openfoam_step_amplitude.png") -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    amps = [a for a in (1.0, 10.0, 30.0) if a == 1.0 or _have_steps(8.0, a)]
    fig, axes = plt.subplots(1, 3, figsize=(16, 5.8), gridspec_kw={"width_ratios": [1, 1, 1.6]})
    t = np.arange(campaign.step_plus.shape[2])
    for ax, y in zip(axes[:2], ("cl", "cd")):
        k = campaign.outputs.index(y)
        for j, a in enumerate(amps):
            hp, hm = _unit_responses(campaign, 8.0, a)
            ax.plot(t, hp[0, :, k], color=f"C{j}", label=f"+{a:g} step / {a:g}")
            ax.plot(t, hm[0, :, k], "--", color=f"C{j}", label=f"-{a:g} step / {a:g}")
        ax.set_title(f"{y} response per unit, mode 1, Mach 8")
        ax.set_xlabel("ROM step")
        ax.legend(fontsize=7)
    ax = axes[2]
    names = list(res)
    xs = np.arange(len(names))
    for j, y in enumerate(("cl", "cd", "cm")):
        k = campaign.outputs.index(y)
        ax.bar(xs + (j - 1) * 0.27, [res[n]["C"]["l1"].mean(0)[k] for n in names], 0.27, label=f"{y}, ROM C")
    ax.axhline(1.5, color="C0", lw=0.8, ls=":")
    ax.axhline(2.0, color="k", lw=0.8, ls=":")
    ax.set_xticks(xs)
    ax.set_xticklabels(names, fontsize=7, rotation=30, ha="right")
    ax.set_ylabel("mean L1 %, 20 stored validation runs")
    ax.set_title("ROM C from other step responses (targets dotted)")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def v2_errors(variants: dict) -> dict:
    """Mean L1 (%) of ROMs C and D of each campaign in ``variants`` on the 20 stored validation runs."""
    from ..assess.validation import errors, read_validation_runs, simulate_cases
    from ..offline.builder import build_from_campaign
    from ..offline.config import load_config

    cases, truth = read_validation_runs(CAMPAIGN / "validation.npz")
    cfg = load_config(CONFIG)
    out = {}
    for name, camp in variants.items():
        rom = build_from_campaign(cfg, camp, f"error_split:{name}")
        out[name] = {}
        for v in ("C", "D"):
            l1, linf = errors(simulate_cases(rom, cases, variant=v), list(truth))
            out[name][v] = {"l1": l1, "linf": linf}
    return out


DOC = ROOT / "docs" / "studies" / "openfoam.md"
BEGIN, END = "<!-- error-split: python -m aerorom_service.assess.error_split --doc -->", "<!-- /error-split -->"


def v2_variants(base) -> dict:
    """The campaigns compared in docs/studies/openfoam.md, those whose runs exist."""
    per_output = {y: (1.0 if y == "cd" else 10.0) for y in base.outputs}
    out = {"stored (unit steps at Ms 8)": v2_campaign(base)}
    for a in (10.0, 30.0):
        if _have_steps(8.0, a):
            out[f"Ms 8 from +-{a:g} steps"] = v2_campaign(base, amplitude=a)
            out[f"Ms 8: odd part of +-{a:g}, even of +-1"] = v2_campaign(base, amplitude=a, odd_only=True)
    if _have_steps(8.0, 10.0):
        out["Ms 8 from +-10, cd from +-1"] = v2_campaign(base, amplitude=per_output)
    if _have_steps(6.0, 1.0):
        out["Ms {6, 8}"] = v2_campaign(base, extra_machs=(6.0,))
        if _have_steps(8.0, 10.0):
            out["Ms {6, 8}, Ms 8 from +-10, cd from +-1"] = v2_campaign(base, amplitude=per_output, extra_machs=(6.0,))
    if (V2 / "samples_near_zero.npz").exists():
        out["stored + near-zero points"] = v2_campaign(base, near_zero=True)
        if "Ms {6, 8}, Ms 8 from +-10, cd from +-1" in out:
            out["Ms {6, 8}, Ms 8 from +-10, cd from +-1, + near-zero points"] = v2_campaign(
                base, amplitude=per_output, extra_machs=(6.0,), near_zero=True)
    return out


def heldout_errors(variants: dict) -> dict:
    """Mean L1 of ROM C of each campaign on the held-out runs (``run_heldout``), when they exist."""
    from ..assess.validation import errors, read_validation_runs, simulate_cases
    from ..offline.builder import build_from_campaign
    from ..offline.config import load_config

    if not (V2 / "heldout.npz").exists():
        return {}
    cases, truth = read_validation_runs(V2 / "heldout.npz")
    cfg = load_config(CONFIG)
    out = {}
    for name, camp in variants.items():
        rom = build_from_campaign(cfg, camp, f"error_split:{name}")
        out[name] = {v: errors(simulate_cases(rom, cases, variant=v), list(truth))[0] for v in ("C", "D")}
    out["_cases"] = cases
    return out


def _row(vals, k=(0, 1, 2), sep: str = " / ") -> str:
    return sep.join(f"{vals[i]:.2f}" for i in k)


def doc_section() -> str:
    from ..campaign.campaign import read_campaign

    res = split()
    base = read_campaign(CAMPAIGN)
    outs = list(base.outputs)
    variants = v2_variants(base)
    v2 = v2_errors(variants)
    held = heldout_errors(variants)
    v2_figure(base, v2)
    ctl = np.load(V2 / "control.npz") if (V2 / "control.npz").exists() else None
    small = np.load(V2 / "small_amplitude.npz")
    L = ["## Where the error comes from, and better step responses (issue 19)", "",
         "Reproduce: `python -m aerorom_service.assess.error_split --doc` (no OpenFOAM: the runs below are stored in "
         "`examples/campaigns/openfoam_halfdiamond_v2/`; `--run-cfd`, `--run-steps A --step-mach M`, "
         "`--run-heldout N`, `--run-near-zero N` made them, one OpenFOAM run at a time). The stored campaign "
         "`examples/campaigns/openfoam_halfdiamond/` is unchanged.", "",
         "### Error split", "",
         f"(a) **Linear part**: two validation cases rerun with OpenFOAM at +-{float(small['eps']):g} of their "
         f"amplitudes ({int(small['n_steps'])} steps each); `(y(+eps u) - y(-eps u)) / (2 eps)` of the CFD against "
         "the same combination of ROM C (y_conv plus the linear, Mach-slope part of f_c) and of y_conv alone. The "
         "odd combination cancels the even (quadratic) terms and the base flow's drift (both runs start from the "
         "same base flow). (c) **Nonlinear remainder**: the total error minus (a), the kriging error along the "
         "trajectory plus what a steady f_c cannot do. L1 over the first "
         f"{int(small['n_steps'])} steps, % of the full-amplitude CFD range:", "",
         markdown(res).split("\n\n")[0], "",
         "(b) **Correction factor**: f_c at the "
         f"{int((~res['correction']['zero']).sum())} non-zero CFD sampling points against its surface's "
         "leave-one-out prediction (hyperparameters of the full fit), in output units `(f_c,loo - f_c)(y_lin + "
         "delta)`, % of the mean validation-run range; beside it the size of the correction `y_nonlin - y_lin` "
         "itself:", "", markdown(res).split("\n\n")[1], "",
         "**Step responses' signal to noise** at Mach 8: the settled unit-step response against the step-to-step "
         "noise of its settled half (the campaign's stored responses, after the model's control-run subtraction)"
         + (" and against the drift of the undeformed control run the model subtracts (largest |control - Q0| "
            "over 200 steps: " + ", ".join(f"{y} {v:.1e}" for y, v in zip(outs, np.abs(ctl['control'] - ctl['q0']).max(0)))
            + f"; the control run took {float(ctl['seconds']):.0f} s with its base flow)" if ctl is not None else "")
         + ":", "", markdown(res).split("\n\n")[2], "",
         "![error split](../figures/openfoam_error_split.png)", ""]
    lin, c = res["linear"], res["correction"]
    if 6 in lin and 16 in lin:
        a6, a16 = lin[6], lin[16]
        L += ["What this says:", "",
              f"- Away from the step-response Mach the error is **linear**: at Mach {a6['mach']:.2f} the small-"
              f"amplitude (linear) part alone gives cl {a6['l1_linear'][0]:.2f}% of ROM C's {a6['l1_total'][0]:.2f}% "
              f"(cm {a6['l1_linear'][2]:.2f} of {a6['l1_total'][2]:.2f}%); y_conv alone is off by "
              f"{a6['l1_conv'][0]:.2f}%, so the steady f_c removes only half of it. The linear response's "
              "dynamics change with Mach (transit time, phase), which a steady factor cannot represent: the "
              "Mach-8 step responses are the wrong kernel at Mach 5.8, and the fix is a second step Mach "
              "(below), not a better f_c.",
              f"- At the step-response Mach ({a16['mach']:.2f}) the linear part is small (cl {a16['l1_linear'][0]:.2f}, "
              f"cm {a16['l1_linear'][2]:.2f}%) and the **nonlinear remainder** dominates (cl {a16['l1_rest'][0]:.2f}, "
              f"cm {a16['l1_rest'][2]:.2f}%).",
              f"- **Drag** is different: near the step Mach (case 16) ROM C's small-amplitude part is worse than "
              f"y_conv alone ({a16['l1_linear'][1]:.2f} against {a16['l1_conv'][1]:.2f}%), and so it is at Mach 5.81 "
              "too once a second step Mach has taken the Mach slope out (the best campaign's split below): the cd "
              "surface is wrong near zero amplitude, where it only has the zero-amplitude points (f_c = 1) and the "
              "Latin-hypercube points far away. Its leave-one-out error is "
              f"{100 * c['rms_pct'][1] / c['correction_rms_pct'][1]:.0f}% of the correction itself (cl "
              f"{100 * c['rms_pct'][0] / c['correction_rms_pct'][0]:.0f}%, cm "
              f"{100 * c['rms_pct'][2] / c['correction_rms_pct'][2]:.0f}%), and the unit steps' cd responses of "
              "modes 1 and 3 are barely above their own noise (signal to noise 2-4 for q1+-, q3-); mode 1's settled cd "
              "response is a tenth of the control run's drift, so it rests entirely on the control-run subtraction.", ""]
    L += ["### Better step responses, measured on the 20 stored validation runs", "",
          "Each row rebuilds ROM C and D from the stored campaign with other step responses (same 37 CFD "
          "sampling points, same settings; the simplified samples left out) and runs them on the 20 stored "
          "OpenFOAM validation runs. Steps of +-A units are run as the campaign's unit steps are (a direct step, "
          "the undeformed control run subtracted) and divided by A; 'odd part of +-A, even of +-1' takes "
          "`(H+ - H-)/2` from the +-A steps and `(H+ + H-)/2` from the unit steps. 'Ms {6, 8}' adds unit-step "
          "responses at Mach 6 (the ROM blends the two step Machs linearly, method 1 of sec. 5.4, with f_c "
          "surfaces per step Mach from the same samples).", "",
          "| step responses | ROM | " + " | ".join(f"{y} mean L1 %" for y in outs) + " |",
          "|---|---|" + "---|" * len(outs)]
    for name, r in v2.items():
        for v in ("C", "D"):
            L.append(f"| {name} | {v} | " + " | ".join(f"{x:.2f}" for x in r[v]["l1"].mean(0)) + " |")
    L += ["", "Signal to noise of the Mach-8 step responses per unit (settled / step-to-step noise; modes q1 q2 q3):",
          "", "| steps | sign | cl | cd | cm |", "|---|---|---|---|---|"]
    for a in (1.0, 10.0, 30.0):
        if a != 1.0 and not _have_steps(8.0, a):
            continue
        sn = step_noise(base, a)
        for sg in "+-":
            r = sn[sg]["settled"] / sn[sg]["noise"]
            L.append(f"| +-{a:g} | {sg} | " + " | ".join(" ".join(f"{v:.0f}" for v in r[:, outs.index(y)])
                                                     for y in ("cl", "cd", "cm")) + " |")
    secs = []
    for a, m in ((10.0, 8.0), (30.0, 8.0), (1.0, 6.0)):
        if _have_steps(m, a):
            d = np.load(_steps_file(m, a))
            secs.append(f"+-{a:g} at Mach {m:g}: " + ", ".join(f"{float(d[k]):.0f}" for k in sorted(d.files)
                                                              if k.endswith("_seconds")) + " s")
    L += ["", "Cost of the new step runs (wall, one OpenFOAM run at a time, 2 cores shared with other work; the "
          "first run at a new Mach includes its base flow and control run): " + "; ".join(secs) + ".", ""]
    if held:
        cases = held.pop("_cases")
        L += [f"**Held out**: {len(cases)} new sinusoidal OpenFOAM runs (Latin hypercube of seed 23, 800 steps: "
              + "; ".join(f"M {c.conditions[0]:.2f}" for c in cases)
              + "), chosen before and not used to choose anything above. Mean L1 %:", "",
              "| step responses | ROM | cl | cd | cm |", "|---|---|---|---|---|"]
        for name, r in held.items():
            for v in ("C", "D"):
                L.append(f"| {name} | {v} | {_row(r[v].mean(0), sep=' | ')} |")
        L.append("")
        best_h = "Ms {6, 8}, Ms 8 from +-10, cd from +-1"
        if best_h in held:
            st_h, b_h = held["stored (unit steps at Ms 8)"]["C"], held[best_h]["C"]
            L += [f"On the held-out runs the best campaign's ROM C goes from {_row(st_h.mean(0))}% to "
                  f"**{_row(b_h.mean(0))}%**: lift and moment hold up, drag does not improve much and is dominated "
                  f"by one case (per case cd: " + ", ".join(f"{x:.2f}" for x in b_h[:, 1]) + "%). Three runs are "
                  "too few for a standard deviation; the linear ROM D of that campaign is as good as C on lift "
                  f"and moment there ({_row(held[best_h]['D'].mean(0))}%).", ""]
    best = "Ms {6, 8}, Ms 8 from +-10, cd from +-1"
    if best in variants:
        from ..offline.builder import build_from_campaign
        from ..offline.config import load_config

        rom = build_from_campaign(load_config(CONFIG), variants[best], f"error_split:{best}")
        lin = linear_split(rom, dict(small))
        L += [f"The error split of the '{best}' ROM on the same two cases (L1 %, first {int(small['n_steps'])} steps):",
              "", "| case | Mach | output | total L1 (ROM C) | (a) linear part, ROM C | (a') y_conv | (c) remainder |",
              "|---|---|---|---|---|---|---|"]
        for i, r in lin.items():
            for k in (0, 1, 2):
                L.append(f"| {i} | {r['mach']:.2f} | {outs[k]} | {r['l1_total'][k]:.2f} | {r['l1_linear'][k]:.2f} | "
                         f"{r['l1_conv'][k]:.2f} | {r['l1_rest'][k]:.2f} |")
        L.append("")
    st = v2["stored (unit steps at Ms 8)"]["C"]["l1"].mean(0)
    if best in v2 and "Ms {6, 8}" in v2 and "Ms 8 from +-10 steps" in v2:
        b, m6, a10 = (v2[k]["C"]["l1"].mean(0) for k in (best, "Ms {6, 8}", "Ms 8 from +-10 steps"))
        odd = v2["Ms 8: odd part of +-10, even of +-1"]["C"]["l1"].mean(0)
        L += ["What this says:", "",
              f"- A second step Mach is the largest single gain: Ms {{6, 8}} takes ROM C from cl/cd/cm "
              f"{_row(st)}% to {_row(m6)}%, and the linear ROM D from {_row(v2['stored (unit steps at Ms 8)']['D']['l1'].mean(0))} "
              f"to {_row(v2['Ms {6, 8}']['D']['l1'].mean(0))}%: the error split's linear part, removed where it came from.",
              f"- Steps of +-10 units at Mach 8 help lift and moment ({_row(st)} -> {_row(a10)}%) but double "
              f"the drag error: their even part per unit is about ten times the unit step's (quadratic), so more of "
              "the nonlinear response goes through the convolution with its dynamics and less through the "
              "instantaneous f_c, which suits cl and cm and not cd, whose response is mostly quadratic. Taking only "
              f"their odd (linear) part changes little ({_row(odd)}%): the unit steps' linear part was not "
              "noise-limited; the gain is the even part. Per output (cd from the unit steps, the other outputs "
              "from +-10) keeps both gains.",
              f"- Both together: **{_row(b)}%** (cl, cd, cm; targets 1.5 / 2 / 2): lift and moment meet the target "
              "on these runs, drag does not. These variants were compared on the same 20 runs, so the best of "
              "them is chosen on its test set; the held-out runs above are the check.", ""]
    nz = "stored + near-zero points"
    if nz in v2:
        n_nz = int(len(np.load(V2 / "samples_near_zero.npz")["x"]))
        both = v2.get("Ms {6, 8}, Ms 8 from +-10, cd from +-1, + near-zero points")
        L += [f"- {n_nz} steady CFD points near zero amplitude (`[sampling] n_near_zero = {n_nz}`, `near_zero = "
              f"{float(np.load(V2 / 'samples_near_zero.npz')['fraction']):g}`; the builder's own sample runs) make ROM C "
              f"**worse** on the stored runs: {_row(st)} -> {_row(v2[nz]['C']['l1'].mean(0))}%"
              + (f", and {_row(v2[best]['C']['l1'].mean(0))} -> {_row(both['C']['l1'].mean(0))}% on the best "
                 "campaign" if both is not None else "")
              + ". Why was not measured: the near-zero corrections themselves are Mach-slope effects, up to the "
              "size of y_lin away from Mach 8 (not noise), and one theta per output and input is refitted for the "
              "whole box, so points in one corner move the surface everywhere. The campaign written to "
              "examples/campaigns/openfoam_halfdiamond_v2/ does not use them, and the cd surface near zero stays "
              "open.", ""]
    if (V2 / "steps_mach8_amplitude30.npz").exists() and not _have_steps(8.0, 30.0):
        L += ["Steps of +-30 units were tried too: the direct +30 step of mode 2 diverged (rhoCentralFoam stopped "
              "on a floating-point exception in a square root, 9.6 mm of deflection in one ROM step), so the "
              "+-30 row is missing; a ramped step (`step_ramp`) would be needed there.", ""]
    L += ["![step amplitude](../figures/openfoam_step_amplitude.png)", ""]
    L += ["### The seed's practices still missing (issue 19, item 4)", "",
          "Build options, all off by default (docs/configuration.md; tests/test_seed_practices.py, piston theory "
          "only):", "",
          "- `[sampling] n_near_zero`, `near_zero`: extra points near zero amplitude (seed sec. 3.2, fig. 3.4), "
          "spread along Mach, alternately on the positive and negative side, each mode at `near_zero/5` to "
          "`near_zero` of its box end. They go through the existing surfaces: no evaluator change.",
          "- `[sampling] split_sign`: separate positive/negative f_c surfaces for a single-mode ROM (fig. 3.4). "
          "**Not servable without a kernel change, so a build with it is refused** (before any run) with what "
          "is missing: the compiled kernel picks a surface by step Mach and Mach region only (index "
          "`s * R + region`, the region from the step's Mach); a sign split needs a second key, the sign of the "
          "single mode's input at the step, in the packed ROM, the ROM file and the kernel's region choice. "
          "`offline.builder.sign_split_surfaces` / `predict_sign_split` fit and evaluate the two halves for "
          "study. On piston theory (mode 1 alone, Mach 7.5-8.5 about Ms = 8, 60 held-out points) the halves "
          "beat one surface on cd (0.07% against 0.17% of |f_c - 1| rms) only with the near-zero points; "
          "without them the halves are far worse, and over Mach 5-9, where the Mach slope dominates f_c, one "
          "surface is better on every output. Not worth the kernel change for this airfoil on this evidence.",
          "- `[step_response] symmetry = 'mirror'`, `mirror_even = ['cd']` (seed sec. 4.2): only '+' steps are "
          "run and H- is the mirror of H+ (outputs not in mirror_even change sign), and every sampling point d "
          "is also used at -d with mirrored outputs, without a run. Tested: on the flat plate (thickness 0) the "
          "'-' step is the mirror of the '+' step to 1e-9 and the mirrored build equals the full one with half "
          "the step runs; on the half-diamond (flat upper surface) it is not, so this campaign cannot use it.", ""]
    return "\n".join(L)


V2_README = """# OpenFOAM half-diamond campaign, v2 (issue 19)

The stored campaign `../openfoam_halfdiamond/` (unchanged) with better step responses: unit steps at
Mach 6 added (step Machs 6 and 8) and, at Mach 8, every output but cd taken per unit from +-10-unit steps
(cd from the unit steps); the same 37 CFD correction-factor samples; no simplified-model samples (ROM B).
Written by `python -m aerorom_service.assess.error_split --doc`; docs/studies/openfoam.md has the numbers.

    aerorom build examples/openfoam_halfdiamond.toml --campaign-in examples/campaigns/openfoam_halfdiamond_v2 -o v2.arom

The raw OpenFOAM runs beside it (numpy .npz, no pickle):
- `small_amplitude.npz`: validation cases 6 and 16 at +-0.1 of their amplitudes, 400 steps (the error split);
- `control.npz`: the undeformed control run at Mach 8 (200 steps) and Q0 there;
- `steps_amplitude.npz`: +-10-unit steps at Mach 8 (control subtracted; full values = Q0 + 10 H);
- `steps_mach6_amplitude1.npz`: unit steps at Mach 6; `steps_mach8_amplitude30.npz`: +-30 at Mach 8 (mode 1
  only: the +30 step of mode 2 diverged);
- `heldout.npz`: new sinusoidal validation runs (seed 23, 800 steps), in validation.npz's layout;
- `samples_near_zero.npz`: steady CFD at points near zero amplitude (`[sampling] n_near_zero`).
"""


def write_v2_campaign(folder: Path = V2) -> None:
    """The best campaign of the study (``v2_variants``' '..., Ms 8 from +-10, cd from +-1') in the campaign format."""
    from ..campaign.campaign import read_campaign, write_campaign

    camp = v2_variants(read_campaign(CAMPAIGN))["Ms {6, 8}, Ms 8 from +-10, cd from +-1"]
    write_campaign(camp, folder)
    (folder / "README.md").write_text(V2_README)


def write_doc(text: str, path: Path = DOC) -> None:
    old = path.read_text()
    block = f"{BEGIN}\n{text}\n{END}"
    if BEGIN in old and END in old:
        new = old[: old.index(BEGIN)] + block + old[old.index(END) + len(END):]
    else:
        new = old.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(new)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run-cfd", action="store_true", help="the small-amplitude and control OpenFOAM runs")
    ap.add_argument("--run-steps", type=float, default=0.0, help="step responses to steps of +-this many units")
    ap.add_argument("--step-mach", type=float, default=8.0, help="the Mach of --run-steps")
    ap.add_argument("--run-near-zero", type=int, default=0, help="this many steady CFD points near zero")
    ap.add_argument("--run-heldout", type=int, default=0, help="this many new held-out sinusoidal runs")
    ap.add_argument("--v2", action="store_true", help="the ROMs from the new step responses on the stored runs")
    ap.add_argument("--doc", action="store_true", help="write the section of docs/studies/openfoam.md")
    a = ap.parse_args(argv)
    if a.run_cfd:
        run_small_amplitude(cases_idx=SMALL_CASES[:1])
        if _before_stop():
            run_control()
        run_small_amplitude()
    if a.run_steps:
        name = ("steps_amplitude.npz" if a.step_mach == 8.0 and a.run_steps == 10.0
                else f"steps_mach{a.step_mach:g}_amplitude{a.run_steps:g}.npz")
        run_step_amplitude(a.run_steps, mach=a.step_mach, out=V2 / name)
    if a.run_heldout:
        run_heldout(a.run_heldout)
    if a.run_near_zero:
        run_near_zero(a.run_near_zero)
    if a.run_cfd or a.run_steps or a.run_heldout or a.run_near_zero:
        return 0
    if a.v2 or a.doc:
        text = doc_section()
        if a.doc:
            write_doc(text)
            write_v2_campaign()
        print(text)
        return 0
    res = split()
    print(markdown(res))
    print(f"wrote {res['figure']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
