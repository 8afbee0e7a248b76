"""``aerorom assess``: the report of a ROM's errors against its truth model (seed sec. 2.6.2, ch. 3).

    aerorom assess CONFIG.toml|ROM.arom --out DIR [--cases 45] [--against fom|simplified]
                   [--variants A,B,C,D] [--steps 2500] [--seed 7] [--omega LO,HI]
    aerorom assess CONFIG.toml --out DIR --sweep amplitude --values 1,10,40,100 --omega 125.7 [--mode q1] [--mach 8]
    aerorom assess CONFIG.toml --out DIR --sweep frequency --values 200,600,2100 --amplitude 40

A config is built first (full-order runs cached, like ``aerorom build``).
"""

from __future__ import annotations

import argparse
import shlex
import sys

__all__ = ["add_assess_parser", "cmd_assess"]


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers, got {text!r}") from None


def add_assess_parser(subparsers) -> argparse.ArgumentParser:
    a = subparsers.add_parser(
        "assess", help="error report of a ROM against its full-order (or simplified) model",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    a.add_argument("target", help="build config (.toml; built first, cached) or ROM file (.arom)")
    a.add_argument("--out", required=True, metavar="DIR", help="report folder (report.md, results.json, PNG figures)")
    a.add_argument("--cases", type=int, default=45, help="Latin-hypercube test cases (seed ch. 3: 45)")
    a.add_argument("--against", default="fom", choices=["fom", "simplified"], help="truth model")
    a.add_argument("--variants", type=lambda s: [v.strip() for v in s.split(",") if v.strip()], default=None,
                   help="comma-separated ROM variants A,B,C,D (default: every one the ROM and config allow)")
    a.add_argument("--steps", type=int, default=2500, help="time steps per case (seed ch. 3: 2500)")
    a.add_argument("--seed", type=int, default=7, help="seed of the Latin hypercube of cases")
    a.add_argument("--omega", type=_floats, default=None, metavar="LO,HI|W",
                   help="frequency range in rad/s (default: 0.8 to 8 cycles per run); one value W for an amplitude sweep")
    a.add_argument("--convergence", type=int, default=4, metavar="K",
                   help="sample-count levels of the error-vs-points study (fig. 5.4); 0 skips it")
    a.add_argument("--sweep", choices=["amplitude", "frequency"], default=None,
                   help="single-mode sweep (tables 3.1-3.2) instead of Latin-hypercube cases")
    a.add_argument("--values", type=_floats, default=None, metavar="V1,V2,...",
                   help="swept amplitudes, or frequencies in rad/s")
    a.add_argument("--mode", default=None, help="mode driven in a sweep (default: the first with a non-empty box)")
    a.add_argument("--mach", type=float, default=None, help="Mach of a sweep (default: the last step-response Mach)")
    a.add_argument("--amplitude", type=float, default=None, help="modal amplitude of a frequency sweep")
    a.add_argument("--a-baseline", default="model", choices=["model", "rom"],
                   help="variant A's baseline: the simplified model's own Q0 and unit responses (as B's samples), "
                   "or the ROM's Q0 and step responses (the form before issue 5)")
    a.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. sampling.n_lhs=40")
    a.add_argument("--workers", type=int, default=0, help="parallel full-order runs (default: the config's build.workers)")
    a.add_argument("-q", "--quiet", action="store_true", help="no progress bars or summary")
    a.set_defaults(func=cmd_assess)
    return a


def _command(args) -> str:
    """The ``aerorom assess`` command line that reproduces ``args`` (defaults left out)."""
    parts = ["aerorom", "assess", args.target, "--out", args.out]
    defaults = {"cases": 45, "against": "fom", "steps": 2500, "seed": 7, "convergence": 4, "a_baseline": "model"}
    if args.sweep:
        defaults["cases"] = args.cases  # unused by sweeps
    for key, default in defaults.items():
        if getattr(args, key) != default:
            parts += [f"--{key.replace('_', '-')}", str(getattr(args, key))]
    for key in ("variants", "omega", "values"):
        v = getattr(args, key)
        if v:
            parts += [f"--{key}", ",".join(f"{x:g}" if isinstance(x, float) else str(x) for x in v)]
    for key in ("sweep", "mode", "mach", "amplitude"):
        v = getattr(args, key)
        if v is not None:
            parts += [f"--{key}", f"{v:g}" if isinstance(v, float) else str(v)]
    for kv in args.set or []:
        parts += ["--set", kv]
    return " ".join(shlex.quote(p) for p in parts)


def cmd_assess(args) -> int:
    from .core import AssessError, Sweep, assess, check_arguments, load_target
    from .report import write_report

    progress = False if args.quiet else None
    try:  # before a config is built
        check_arguments(n_cases=args.cases, n_steps=args.steps, convergence=args.convergence, omega=args.omega,
                        sweep=args.sweep, values=args.values, mach=args.mach, amplitude=args.amplitude)
    except AssessError as e:
        print(f"aerorom assess: error: {e}", file=sys.stderr)
        return 2
    omega = sweep_omega = None
    if args.omega is not None:
        if args.sweep == "amplitude":
            if len(args.omega) != 1:
                print("aerorom assess: error: an amplitude sweep takes one --omega value", file=sys.stderr)
                return 2
            sweep_omega = args.omega[0]
        elif len(args.omega) != 2 or not 0 < args.omega[0] <= args.omega[1]:
            print("aerorom assess: error: --omega must be LO,HI with 0 < LO <= HI", file=sys.stderr)
            return 2
        else:
            omega = tuple(args.omega)
    try:
        target = load_target(args.target, args.set or [], progress=progress)
        sweep = None if args.sweep is None else Sweep(args.sweep, args.values, mode=args.mode, mach=args.mach,
                                                      omega=sweep_omega, amplitude=args.amplitude)
        a = assess(target, n_cases=args.cases, against=args.against, variants=args.variants, n_steps=args.steps,
                   seed=args.seed, omega=omega, workers=args.workers or None, convergence=args.convergence,
                   sweep=sweep, a_baseline=args.a_baseline, progress=progress)
    except AssessError as e:
        print(f"aerorom assess: error: {e}", file=sys.stderr)
        return 2
    files = write_report(a, args.out, command=_command(args))
    if not args.quiet:
        from .report import stats_table

        print(stats_table(a))
        print(f"report: {files['report']} ({len([f for f in files if f not in ('report', 'results')])} figures)")
    return 0
