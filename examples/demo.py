"""`make demo`: the default ROM (built if absent), checked against its full-order model.

1. builds the seed chapter-3 ROM on first use (``aerorom_service.defaults``);
2. prints the chapter-3 style comparison of the corrected and linear ROMs
   against the full-order model on Latin-hypercube sinusoidal cases, and
   writes a plot of the worst and a median case.

    python examples/demo.py [--cases 24] [--out docs/figures]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def main(cases: int = 24, out: str = "docs/figures", workers: int = 2) -> int:
    from aerorom_service.defaults import DEFAULT_CONFIG, ensure_default_rom

    import chapter3_comparison

    rom_path = ensure_default_rom()
    print(f"default ROM: {rom_path}")
    os.makedirs(out, exist_ok=True)
    chapter3_comparison.main(str(rom_path), str(DEFAULT_CONFIG), n_cases=cases, n_steps=2500,
                             plot=str(Path(out) / "chapter3_cases.png"), workers=workers)
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=24, help="sinusoidal test cases (the seed ran 45)")
    ap.add_argument("--out", default="docs/figures", help="folder for the plot")
    ap.add_argument("--workers", type=int, default=2, help="parallel full-order runs")
    a = ap.parse_args()
    sys.exit(main(a.cases, a.out, a.workers))
