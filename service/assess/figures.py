"""Figures of an assessment, in the seed's manner (matplotlib, Agg backend, PNG).

* ``error_bars``: mean and standard deviation of L1 and Linf per variant, one
  panel per output (figs. 3.14, 3.16, 4.22);
* ``histories``: ROM variants against the truth for the worst and a median
  case of one output (figs. 3.15, 3.17);
* ``surfaces``: the kriging ``f_c`` surfaces over (Mach, modal amplitude),
  the other modes at zero, with the sampling points (fig. 3.4);
* ``convergence``: mean L1 against the number of sampling points (fig. 5.4);
* ``sweep``: errors against the swept amplitude or frequency (figs. 3.5, 3.8).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Sequence

import numpy as np

if TYPE_CHECKING:
    from .core import Assessment

__all__ = ["error_bars", "histories", "surfaces", "convergence", "sweep"]

COLORS = {"A": "tab:green", "B": "tab:orange", "C": "tab:red", "D": "tab:blue"}
STYLES = {"A": "-.", "B": "--", "C": "--", "D": ":"}


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    _plt().close(fig)
    return path


def _time_axis(n: int, dt: float) -> tuple[np.ndarray, str]:
    t = (np.arange(n) + 1) * dt
    return (t * 1e3, "t [ms]") if t[-1] < 1.0 else (t, "t [s]")


def error_bars(a: "Assessment", path: Path, outputs: Sequence[str] | None = None) -> Path:
    plt = _plt()
    outputs = list(outputs or a.rom.outputs)
    stats = a.stats()
    ncol = min(3, len(outputs))
    nrow = int(np.ceil(len(outputs) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(4.2 * ncol, 3.3 * nrow), squeeze=False)
    width = 0.8 / max(len(a.variants), 1)
    for ax, o in zip(axes.flat, outputs):
        for j, v in enumerate(a.variants):
            s = stats[v][o]
            pos = np.array([0.0, 1.0]) + (j - (len(a.variants) - 1) / 2) * width
            ax.bar(pos, [s["l1_mean"], s["linf_mean"]], width, yerr=[s["l1_std"], s["linf_std"]], capsize=3,
                   color=COLORS.get(v, "gray"), label=f"ROM {v}")
        ax.set_xticks([0, 1], ["$L_1$", r"$L_\infty$"])
        ax.set_ylabel("error [%]")
        ax.set_title(f"{o}: mean and std over {len(a.cases)} cases", fontsize=9)
        ax.grid(axis="y", alpha=0.3)
    for ax in list(axes.flat)[len(outputs):]:
        ax.set_visible(False)
    axes.flat[0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def pick_cases(a: "Assessment", output: str) -> tuple[int, int]:
    """(worst, median) case indices by the reference variant's L1 on ``output``."""
    l1 = a.comparison.l1[a.reference_variant()][:, a.rom.outputs.index(output)]
    order = np.argsort(np.nan_to_num(l1, nan=-1.0), kind="stable")
    return int(order[-1]), int(order[len(order) // 2])


def _case_title(a: "Assessment", i: int) -> str:
    c = a.cases[i]
    parts = []
    if a.rom.conditions:
        parts.append(f"M {c.conditions[0]:.2f}")
    parts.append("d (" + ", ".join(f"{v:.3g}" for v in c.peaks) + ")")
    parts.append("w (" + ", ".join(f"{w:.0f}" for w in c.omegas) + ")")
    return ", ".join(parts)


def histories(a: "Assessment", output: str, path: Path) -> Path:
    plt = _plt()
    k = a.rom.outputs.index(output)
    worst, median = pick_cases(a, output)
    ref = a.reference_variant()
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8), squeeze=False)
    for ax, (label, i) in zip(axes[0], (("worst", worst), ("median", median))):
        t, tl = _time_axis(a.cases[i].n_steps, a.rom.dt)
        ax.plot(t, a.comparison.truth[i][:, k], "k-", lw=2.2, label=f"truth ({a.against})")
        for v in a.variants:
            ax.plot(t, a.comparison.rom[v][i][:, k], STYLES.get(v, "--"), color=COLORS.get(v), lw=1.3,
                    label=f"ROM {v}")
        l1 = a.comparison.l1[ref][i, k]
        ax.set_title(f"{label} {output} case (ROM {ref} L1 {l1:.2f}%): {_case_title(a, i)}", fontsize=8)
        ax.set_xlabel(tl)
        ax.set_ylabel(output)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def surfaces(rom, path: Path, *, key: str = "fom", outputs: Sequence[str] | None = None, s: int = 0,
             samples: np.ndarray | None = None, n_grid: int = 61) -> Path | None:
    """f_c of correction set ``key``, step Mach index ``s``, over (Mach, q_i) per live mode and output."""
    if key not in rom.corrections:
        return None
    plt = _plt()
    cs = rom.corrections[key]
    outputs = list(outputs or rom.outputs[:3])
    nc = len(rom.conditions)
    live = [i for i in range(len(rom.modes)) if rom.box_hi[nc + i] > rom.box_lo[nc + i]]
    if not live:
        return None
    fig, axes = plt.subplots(len(outputs), len(live), figsize=(4.3 * len(live), 3.4 * len(outputs)), squeeze=False)
    for col, i in enumerate(live):
        qv = np.linspace(rom.box_lo[nc + i], rom.box_hi[nc + i], n_grid)
        if nc:
            mv = np.linspace(rom.box_lo[0], rom.box_hi[0], n_grid)
            M, Q = np.meshgrid(mv, qv, indexing="ij")
            x = np.zeros((M.size, nc + len(rom.modes)))
            x[:, :nc] = rom.box_lo[:nc]
            x[:, 0] = M.ravel()
            x[:, nc + i] = Q.ravel()
            fc = np.empty((M.size, len(rom.outputs)))
            regions = np.array([cs.region_of(m) for m in x[:, 0]])
            for r in np.unique(regions):
                sel = regions == r
                fc[sel] = cs.surfaces[s][r].predict(x[sel])
        else:
            x = np.zeros((qv.size, len(rom.modes)))
            x[:, i] = qv
            fc = cs.surfaces[s][0].predict(x)
        for row, o in enumerate(outputs):
            ax = axes[row, col]
            k = rom.outputs.index(o)
            if nc:
                cf = ax.contourf(M, Q, fc[:, k].reshape(M.shape) - 1.0, levels=20, cmap="viridis")
                cb = fig.colorbar(cf, ax=ax, shrink=0.85)
                cb.formatter.set_powerlimits((-2, 2))
                cb.ax.yaxis.set_offset_position("left")
                cb.set_label("f_c - 1", fontsize=8)
                if samples is not None:
                    others = [j for j in range(len(rom.modes)) if j != i]
                    near = np.all(np.abs(samples[:, [nc + j for j in others]]) < 1e-12, axis=1) if others else \
                        np.ones(len(samples), dtype=bool)
                    ax.plot(samples[~near, 0], samples[~near, nc + i], ".", color="w", ms=2.5, alpha=0.6)
                    ax.plot(samples[near, 0], samples[near, nc + i], "o", mfc="none", mec="r", ms=4)
                ax.set_xlabel(rom.conditions[0])
                ax.set_ylabel(rom.modes[i])
            else:
                ax.plot(qv, fc[:, k] - 1.0, "k-")
                if samples is not None:
                    xs = np.zeros((len(samples), len(rom.modes)))
                    xs[:, i] = samples[:, i]
                    ax.plot(samples[:, i], cs.surfaces[s][0].predict(xs)[:, k] - 1.0, "ro", ms=4, mfc="none")
                ax.set_xlabel(rom.modes[i])
                ax.set_ylabel("f_c - 1")
            ms = f", Ms {rom.step_machs[s]:g}" if nc else ""
            ax.set_title(f"f_c {o} ({key} samples{ms})", fontsize=9, pad=12)
    fig.tight_layout()
    return _save(fig, path)


def convergence(a: "Assessment", path: Path, outputs: Sequence[str] | None = None) -> Path | None:
    if not a.convergence:
        return None
    plt = _plt()
    outputs = list(outputs or a.rom.outputs[:3])
    fig, axes = plt.subplots(1, len(outputs), figsize=(4.2 * len(outputs), 3.3), squeeze=False)
    for ax, o in zip(axes[0], outputs):
        k = a.rom.outputs.index(o)
        for v, rec in a.convergence.items():
            n = np.array(rec["n_points"])
            m = np.array(rec["l1_mean"])[:, k]
            sd = np.array(rec["l1_std"])[:, k]
            ax.errorbar(n, m, yerr=sd, fmt="o" + STYLES.get(v, "-"), color=COLORS.get(v), capsize=3, label=f"ROM {v}")
        ax.set_xlabel("sampling points")
        ax.set_ylabel("mean $L_1$ [%]")
        ax.set_title(f"{o}: error against sampling points", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def sweep(a: "Assessment", path: Path, outputs: Sequence[str] | None = None) -> Path | None:
    if not a.sweep:
        return None
    plt = _plt()
    outputs = list(outputs or a.rom.outputs[:3])
    vals = np.array(a.sweep["values"])
    xl = "amplitude" if a.sweep["parameter"] == "amplitude" else "omega [rad/s]"
    if a.sweep["parameter"] == "frequency" and a.sweep.get("k"):
        vals, xl = np.array(a.sweep["k"]), "reduced frequency k"
    fig, axes = plt.subplots(1, len(outputs), figsize=(4.2 * len(outputs), 3.3), squeeze=False)
    for ax, o in zip(axes[0], outputs):
        k = a.rom.outputs.index(o)
        for v in a.variants:
            ax.plot(vals, a.comparison.l1[v][:, k], "o" + STYLES.get(v, "-"), color=COLORS.get(v), label=f"ROM {v}")
        ax.set_xlabel(xl)
        ax.set_ylabel("$L_1$ [%]")
        ax.set_title(f"{o}, mode {a.sweep['mode']}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)
