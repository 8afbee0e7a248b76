"""`make demo`: the default ROM checked against its full-order model, then served to a coupled simulator.

1. builds the seed chapter-3 ROM on first use (``aerorom_service.defaults``);
2. prints the chapter-3 style comparison of the corrected ROM (its own
   correction-factor scheme), the same ROM with the seed's steady one and the
   linear ROM against the full-order model on Latin-hypercube sinusoidal cases, and
   writes a plot of the worst and a median case;
3. starts ``aerorom serve`` (the embedded default ROM) on a free loopback
   port with ``--record recordings --rerun recordings/demo.rrd``, runs the
   external modal simulator (``examples/coupled_simulator.py``) against it
   through a Mach schedule, paced at 1 kHz as a hardware-in-the-loop rig
   would (its deadline misses and round-trip p50/p99/p99.9 printed), stops the service cleanly, verifies the MCAP
   log bit for bit and prints how to open the log and the ``.rrd``
   (``examples/serve_and_simulate.py``).

    python examples/demo.py [--cases 24] [--out docs/figures] [--steps 4000] [--recordings recordings]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))


def comparison(cases: int, out: str, workers: int) -> None:
    from aerorom_service.defaults import DEFAULT_CONFIG, ensure_default_rom

    import chapter3_comparison

    rom_path = ensure_default_rom()
    print(f"default ROM: {rom_path}")
    os.makedirs(out, exist_ok=True)
    chapter3_comparison.main(str(rom_path), str(DEFAULT_CONFIG), n_cases=cases, n_steps=2500,
                             plot=str(Path(out) / "chapter3_cases.png"), workers=workers)


def serve(steps: int, recordings: str) -> dict:
    import serve_and_simulate

    print(f"\n== the default ROM served over Zenoh to an external simulator ({steps} coupled steps) ==", flush=True)
    rec = Path(recordings)
    summary = serve_and_simulate.main(None, steps, plot=str(rec / "demo-coupled.png"), record=str(rec),
                                      rerun=str(rec / "demo.rrd"), encoding="json")
    print(f"\nsummary: {summary['steps']} steps ({summary['simulated_s'] * 1e3:.0f} ms simulated, "
          f"Mach {summary['mach'][0]:g} -> {summary['mach'][1]:g}) of ROM {summary['rom']} "
          f"({summary['content_hash'][:19]}...) served by instance {summary['instance']}; "
          f"round trip median {summary['round_trip_us_median']:.0f} us, p99 {summary['round_trip_us_p99']:.0f} us; "
          f"log {'bit-identical offline' if summary.get('verified') else 'NOT verified'}", flush=True)
    if summary.get("pace_hz"):
        n = summary["steps"]
        print(f"paced at {summary['pace_hz']:g} Hz (MCAP + Rerun on): {summary['deadline_misses']} of {n} replies "
              f"missed their deadline ({summary['deadline_misses'] * 1e4 / n:.1f} per 10,000); round trip "
              f"p50 {summary['round_trip_us_median']:.0f} us, p99 {summary['round_trip_us_p99']:.0f} us, "
              f"p99.9 {summary['round_trip_us_p999']:.0f} us", flush=True)
    return summary


def disable_rerun_analytics() -> None:
    """``rerun analytics disable``: the viewer the demo points to keeps Rerun's usage analytics off."""
    import subprocess

    cli = Path(sys.executable).with_name("rerun")
    if not cli.exists():
        return
    try:
        subprocess.run([str(cli), "analytics", "disable"], capture_output=True, timeout=30,
                       env={**os.environ, "RERUN_ANALYTICS": "0"})
    except (OSError, subprocess.SubprocessError):
        print("note: `rerun analytics disable` did not run; run it once before opening the .rrd")


def main(cases: int = 24, out: str = "docs/figures", workers: int = 2, steps: int = 4000,
         recordings: str = "recordings", compare: bool = True) -> int:
    os.environ.setdefault("RERUN_ANALYTICS", "0")  # nothing leaves the machine
    if compare:
        comparison(cases, out, workers)
    if steps > 0:
        disable_rerun_analytics()
        summary = serve(steps, recordings)
        if not summary.get("verified"):
            return 1
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", type=int, default=24, help="sinusoidal test cases (the seed ran 45)")
    ap.add_argument("--out", default="docs/figures", help="folder for the comparison's plot")
    ap.add_argument("--workers", type=int, default=2, help="parallel full-order runs")
    ap.add_argument("--steps", type=int, default=4000, help="coupled steps against the service (0: no service part)")
    ap.add_argument("--recordings", default="recordings", help="folder of the MCAP log, the .rrd and the coupled plot")
    ap.add_argument("--no-comparison", action="store_true", help="only the service part")
    a = ap.parse_args()
    sys.exit(main(a.cases, a.out, a.workers, a.steps, a.recordings, compare=not a.no_comparison))
