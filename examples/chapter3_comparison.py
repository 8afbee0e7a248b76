"""Seed chapter 3, multi-mode: the ROM against its full-order model on
Latin-hypercube sinusoidal cases over table 3.3 (Mach 5-9, d1 +-60, d2 +-30,
d3 +-25, omega 100-1000 rad/s), corrected ROM and linear ROM side by side.

    python examples/chapter3_comparison.py --rom ROM.arom --config examples/hypersonic_halfdiamond.toml
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np


def main(rom_path: str, config: str, n_cases: int = 24, n_steps: int = 2500, plot: str | None = None,
         workers: int = 2, seed: int = 7) -> dict:
    from aerorom_service.offline.config import load_config
    from aerorom_service.assess.metrics import error_table
    from aerorom_service.rom.file import load_rom
    from aerorom_service.assess.validation import compare, errors, simulate_cases, sinusoid_cases
    from aerorom_service.campaign.runner import default_cache_dir

    rom = load_rom(rom_path)
    cfg = load_config(config)
    cases = sinusoid_cases(rom, n_cases, omega=(100.0, 1000.0), n_steps=n_steps, seed=seed)
    t0 = time.perf_counter()
    cmp = compare(rom, cfg.fom, cases, variants=("corrected", "linear"), workers=workers,
                  cache_dir=default_cache_dir())
    own = fc_scheme_summary(rom)
    if own != "steady":  # the seed's form beside the ROM's own scheme (docs/studies/unsteady-correction.md)
        cmp.rom["seed"] = simulate_cases(rom, cases, variant="corrected", fc_scheme="steady")
        cmp.l1["seed"], cmp.linf["seed"] = errors(cmp.rom["seed"], cmp.truth)
    elapsed = time.perf_counter() - t0
    print(f"\nROM '{rom.name}' against its full-order model: {n_cases} sinusoidal cases, {n_steps} steps each "
          f"(table 3.3 ranges)\n")
    rows = [("corrected", f"corrected ROM (f_c from FOM samples; scheme {own})"),
            ("seed", "corrected ROM with the seed's steady f_c"), ("linear", "linear ROM (y_conv)")]
    for v, label in [r for r in rows if r[0] in cmp.l1]:
        print(f"{label}:")
        print(error_table(cmp.l1[v], cmp.linf[v], rom.outputs, label="output"))
        print()
    per_step = cmp.rom_seconds["corrected"] / (n_cases * n_steps) * 1e6
    print(f"corrected ROM: {per_step:.1f} us per step in-process; whole comparison {elapsed:.1f} s")
    if plot:
        _plot(cmp, rom, plot)
        print(f"plot: {plot}")
    return {"l1": cmp.l1, "linf": cmp.linf, "outputs": rom.outputs}


def fc_scheme_summary(rom) -> str:
    """The ROM's own correction-factor scheme, per output where it differs between outputs."""
    uc = rom.unsteady
    if uc is None:
        return "steady"
    per = uc.output_schemes or (uc.scheme,) * len(rom.outputs)
    if len(set(per)) == 1:
        return per[0]
    return ", ".join(f"{o} {s}" for o, s in zip(rom.outputs, per))


def _plot(cmp, rom, path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    k_cd, k_cl = rom.outputs.index("cd"), rom.outputs.index("cl")
    fig, axes = plt.subplots(2, 2, figsize=(12, 7))
    for row, k in enumerate((k_cd, k_cl)):
        l1 = cmp.l1["corrected"][:, k]  # fig. 3.15 / 3.17: the worst case and one near the median
        for col, case in enumerate((int(np.argmax(l1)), int(np.argsort(l1)[len(l1) // 2]))):
            t = (np.arange(cmp.cases[case].n_steps) + 1) * rom.dt * 1e3
            ax = axes[row, col]
            ax.plot(t, cmp.truth[case][:, k], "k-", lw=2, label="full-order model")
            ax.plot(t, cmp.rom["corrected"][case][:, k], "r--", lw=1.5, label="corrected ROM")
            if "seed" in cmp.rom:
                ax.plot(t, cmp.rom["seed"][case][:, k], "-", color="tab:orange", lw=1.0,
                        label="corrected ROM, seed's steady f_c")
            ax.plot(t, cmp.rom["linear"][case][:, k], "b:", lw=1.5, label="linear ROM")
            c = cmp.cases[case]
            ax.set_title(
                f"{'worst' if col == 0 else 'median'} {rom.outputs[k]} case: M {c.conditions[0]:.2f}, "
                f"d ({', '.join(f'{a:.0f}' for a in c.amplitudes)}), L1 {l1[case]:.2f}%",
                fontsize=9,
            )
            ax.set_xlabel("t [ms]")
            ax.set_ylabel(rom.outputs[k])
            ax.grid(alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rom", required=True)
    ap.add_argument("--config", default="examples/hypersonic_halfdiamond.toml")
    ap.add_argument("--cases", type=int, default=24)
    ap.add_argument("--steps", type=int, default=2500)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--plot", default=None)
    a = ap.parse_args()
    main(a.rom, a.config, a.cases, a.steps, a.plot, a.workers)
    sys.exit(0)
