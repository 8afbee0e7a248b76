"""The ``aerorom`` command line: build, inspect, simulate and compare ROMs."""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from aerorom_client.options import SESSION_OPTIONS as _SESSION_OPTIONS

from .helpformat import HelpFormatter, plain_default

__all__ = ["main", "build_parser", "HelpFormatter", "plain_default", "SIMULATE_OPTION_HELP"]


def _walk_parsers(parser: argparse.ArgumentParser):
    """``parser`` and every subcommand parser below it."""
    yield parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in dict.fromkeys(action.choices.values()):
                yield from _walk_parsers(sub)


#: help of each session option as an ``aerorom simulate`` flag: its declared doc (aerorom_client.options)
SIMULATE_OPTION_HELP = {o.name: o.doc for o in _SESSION_OPTIONS}


def _add_simulation_options(s: argparse.ArgumentParser) -> None:
    """One flag per session option (aerorom_client.options.SESSION_OPTIONS, the fields of SimulationOptions):
    its default, choices or type and help the declared ones."""
    g = s.add_argument_group("session options (SimulationOptions; the same as a served session's open options)")
    for o in _SESSION_OPTIONS:
        flag = "--" + o.name.replace("_", "-")
        kw: dict = {"dest": o.name, "default": o.default, "help": o.doc}
        if o.type is bool:
            kw["action"] = "store_true"
        elif o.choices:
            kw["choices"] = list(o.choices)
        else:
            kw["type"] = o.type
            kw["metavar"] = {int: "N", float: "X"}.get(o.type, "VALUE")
        g.add_argument(flag, **kw)


def _cmd_build(args) -> int:
    from .offline.builder import build_from_config
    from .offline.config import load_config
    from .campaign.campaign import write_campaign
    from .rom.file import save_rom

    cfg = load_config(args.config, args.set or [])
    if args.workers:
        cfg["build"]["workers"] = args.workers
    if args.executor:
        cfg["build"]["executor"] = args.executor
    if args.estimate or not args.no_preflight:
        # before any full-order run: refuse what the machine (or --max-memory / --max-runs) cannot take
        from .offline.preflight import check, estimate

        est = estimate(cfg, campaign_in=bool(args.campaign_in))
        if args.estimate:
            print(est.table())
            return 0
        check(est, max_memory=args.max_memory, max_runs=args.max_runs)
    t0 = time.perf_counter()
    if args.campaign_in:
        from .offline.builder import build_from_campaign
        from .campaign.campaign import read_campaign

        campaign = read_campaign(args.campaign_in)
        rom = build_from_campaign(cfg, campaign, args.campaign_in)
    else:
        rom, campaign = build_from_config(cfg, progress=None if not args.quiet else False)
    if args.campaign_out:
        write_campaign(campaign, args.campaign_out)
    h = save_rom(rom, args.output)
    size = Path(args.output).stat().st_size
    if not args.quiet:
        print(f"built {rom.name}: {args.output} ({size / 1024:.1f} KiB, {h}) in {time.perf_counter() - t0:.1f} s")
    return 0


def _rom_summary(rom) -> dict:
    from .serve.registry import RomEntry, variants_of

    entry = RomEntry(rom.name, rom, "").describe()  # the catalog's own fields, as a served ROM lists them
    return {
        "name": rom.name,
        "content_hash": rom.content_hash,
        "dt": rom.dt,
        "conditions": list(rom.conditions),
        "modes": list(rom.modes),
        "outputs": list(rom.outputs),
        "box": {k: list(v) for k, v in rom.box().items()},
        "step_machs": rom.step_machs.tolist() if rom.conditions else [],
        "memory_length": rom.memory_length,
        "q0_machs": [float(rom.q0_machs[0]), float(rom.q0_machs[-1]), int(rom.q0_machs.size)],
        "delta": dict(zip(rom.outputs, rom.delta.tolist())),
        "corrections": {
            k: {"source": c.source, "regions": c.region_edges.tolist(),
                "points": [[int(s.x_train.shape[0]) for s in row] for row in c.surfaces]}
            for k, c in rom.corrections.items()
        },
        "variants": variants_of(rom) + (["A"] if _simplified_settings(rom) else []),  # A: offline only
        "fc_scheme": entry["fc_scheme"],
        "fc_schemes": entry["fc_schemes"],
        "fc_output_schemes": entry["fc_output_schemes"],
    }


def _cmd_info(args) -> int:
    from .rom.file import load_rom

    rom = load_rom(args.rom)
    s = _rom_summary(rom)
    if args.json:
        print(json.dumps(_strict_json(s), indent=1, allow_nan=False))
        return 0
    print(f"{s['name']}  ({s['content_hash']})")
    print(f"  dt            {s['dt']:g} s, memory {s['memory_length']} steps")
    print(f"  conditions    {', '.join(s['conditions']) or '(none)'}")
    print(f"  modes         {', '.join(s['modes'])}")
    print(f"  outputs       {', '.join(s['outputs'])}")
    print("  box           " + ", ".join(f"{k} [{lo:g}, {hi:g}]" for k, (lo, hi) in s["box"].items()))
    if s["step_machs"]:
        print(f"  step Machs    {', '.join(f'{m:g}' for m in s['step_machs'])}")
    print("  delta         " + ", ".join(f"{k} {v:g}" for k, v in s["delta"].items()))
    for k, c in s["corrections"].items():
        print(f"  f_c set '{k}'  regions {c['regions']}, points per (Ms, region) {c['points']}")
    print(f"  variants      {', '.join(s['variants'])}")
    print(f"  f_c scheme    {s['fc_scheme']} (a session may ask for {', '.join(s['fc_schemes'])})")
    print("  per output    " + ", ".join(f"{o} {sch}" for o, sch in s["fc_output_schemes"].items()))
    return 0


def _strict_json(obj):
    """``obj`` with every non-finite float as the string ``"inf"``, ``"-inf"`` or ``"nan"`` (strict JSON has none;
    ``float()`` reads those strings back)."""
    if isinstance(obj, float) and not np.isfinite(obj):
        return "nan" if np.isnan(obj) else ("inf" if obj > 0 else "-inf")
    if isinstance(obj, dict):
        return {k: _strict_json(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_strict_json(v) for v in obj]
    return obj


def _simplified_settings(rom) -> dict | None:
    """The simplified model recorded in a ROM's provenance (for variant A), if any."""
    simplified = (rom.provenance.get("campaign") or {}).get("simplified")
    return simplified.get("settings") if isinstance(simplified, dict) else None


def _cmd_simulate(args) -> int:
    from .online.evaluator import Simulation, SimulationOptions
    from .rom.file import load_rom
    from .rom.model import RomError
    from .timeseries import read_inputs, write_outputs

    rom = load_rom(args.rom)
    import dataclasses

    opts = SimulationOptions(**{f.name: getattr(args, f.name) for f in dataclasses.fields(SimulationOptions)})
    fc_source = None
    if args.variant == "A":
        simplified = _simplified_settings(rom)
        if simplified is None:
            raise RomError(f"{args.rom}: variant A evaluates the simplified model at every step, "
                           "but this ROM records none (its config had no [simplified] section)")
        from .offline.direct import DirectCorrection

        fc_source = DirectCorrection(rom, simplified)
    try:
        sim = Simulation(rom, opts, fc_source=fc_source)
    except ValueError as e:  # a variant (or option) this ROM cannot run, e.g. B without a simplified set
        raise RomError(f"{args.rom}: {e}") from None
    hist = read_inputs(args.inputs, rom.conditions, rom.modes, rom.dt)
    t0 = time.perf_counter()
    res = sim.run(hist.conditions, hist.q)
    elapsed = time.perf_counter() - t0
    diagnostics = {"fc": res.fc, "yconv": res.y_conv, "out_of_box": res.out_of_box}
    if res.fc_variance is not None:
        diagnostics["fcvar"] = res.fc_variance
    write_outputs(args.output, hist.t, rom.outputs, res.outputs, diagnostics)
    n_oob = int(np.count_nonzero(res.out_of_box))
    if not args.quiet:
        msg = f"{len(hist.t)} steps in {elapsed * 1e3:.1f} ms ({elapsed / len(hist.t) * 1e6:.1f} us/step) -> {args.output}"
        if n_oob:
            msg += f"; {n_oob} step(s) outside the sampled box ({opts.out_of_box})"
        print(msg)
    return 0


def _cmd_truth(args) -> int:
    from .offline.config import load_config
    from .fom import create_model
    from .timeseries import read_inputs, write_outputs

    cfg = load_config(args.config, args.set or [])
    model = create_model(cfg.fom)
    info = model.info
    hist = read_inputs(args.inputs, info.conditions, info.modes, info.dt)
    t0 = time.perf_counter()
    y = model.simulate({n: hist.conditions[:, k] for k, n in enumerate(info.conditions)}, hist.q)
    elapsed = time.perf_counter() - t0
    write_outputs(args.output, hist.t, info.outputs, y)
    if not args.quiet:
        print(f"{len(hist.t)} steps of {info.name} in {elapsed:.3f} s -> {args.output}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aerorom", description=__doc__, formatter_class=HelpFormatter)
    p.add_argument("--version", action="version", version=f"aerorom {_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    b = sub.add_parser("build", help="build a ROM from a TOML config (runs the full-order model, cached)")
    b.add_argument("config", help="build configuration (TOML); see docs/configuration.md")
    b.add_argument("-o", "--output", required=True, help="ROM file to write (.arom)")
    b.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value, e.g. fom.alpha=0.5")
    b.add_argument("--workers", type=int, default=0,
                   help="parallel full-order runs and kriging fits (default: the config's build.workers)")
    b.add_argument("--executor", metavar="ADDRESS", default="",
                   help="run the full-order runs on the Dask cluster at ADDRESS (tcp://HOST:PORT) instead of a local "
                   "process pool (default: the config's build.executor)")
    b.add_argument("--campaign-out", metavar="DIR", help="also write the full-order campaign as CSV files")
    b.add_argument("--campaign-in", metavar="DIR", help="build from a campaign folder (your own CFD) instead of running the model")
    b.add_argument("--max-memory", type=_size, default=None, metavar="SIZE",
                   help="preflight bound on the build's estimated peak memory, e.g. 8G or 512M (default: what this "
                   "process can get: MemAvailable, the cgroup limit, RLIMIT_AS)")
    b.add_argument("--max-runs", type=_positive_int, default=None, metavar="N",
                   help="preflight bound on the number of full-order runs (default: none)")
    b.add_argument("--no-preflight", action="store_true",
                   help="skip the preflight estimate and build whatever the config asks (docs/configuration.md)")
    b.add_argument("--estimate", action="store_true",
                   help="print the preflight estimate (memory, runs and run cache per option) and exit without building")
    b.add_argument("-q", "--quiet", action="store_true",
                   help="no progress or summary (progress of each phase goes to stderr: a bar on a terminal, a line "
                   "every 5 s elsewhere; AEROROM_PROGRESS=0 turns it off)")
    b.set_defaults(func=_cmd_build)

    i = sub.add_parser("info", help="show a ROM's names, box, step Machs, dt")
    i.add_argument("rom", help="ROM file (.arom)")
    i.add_argument("--json", action="store_true",
                   help="machine-readable output, strict JSON (RFC 8259): non-finite numbers, such as the unbounded "
                   "Mach region edges of a ROM without conditions, are the strings \"inf\", \"-inf\" (\"nan\")")
    i.set_defaults(func=_cmd_info)

    s = sub.add_parser("simulate", help="run a ROM on an input CSV")
    s.add_argument("rom", help="ROM file (.arom)")
    s.add_argument("--inputs", required=True, help="input CSV: t, conditions, modes")
    s.add_argument("-o", "--output", required=True, help="output CSV: t, outputs, diagnostics")
    s.add_argument("-q", "--quiet", action="store_true", help="no summary line")
    _add_simulation_options(s)
    s.set_defaults(func=_cmd_simulate)

    t = sub.add_parser("truth", help="run the config's full-order model on an input CSV")
    t.add_argument("config", help="build configuration (TOML)")
    t.add_argument("--inputs", required=True, help="input CSV: t, conditions, modes")
    t.add_argument("-o", "--output", required=True, help="output CSV: t, outputs")
    t.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config value")
    t.add_argument("-q", "--quiet", action="store_true", help="no summary line")
    t.set_defaults(func=_cmd_truth)

    # subcommands whose code lives beside the service (telemetry) or the builder (assessment)
    from .assess.cli import add_assess_parser
    from .fmi.cli import add_fmu_parser
    from .serve import add_serve_parser
    from .telemetry.cli import add_recover_parser, add_replay_parser

    add_serve_parser(sub)
    add_fmu_parser(sub)
    add_replay_parser(sub)
    add_recover_parser(sub)
    add_assess_parser(sub)
    for q in _walk_parsers(p):  # one help style for every subcommand, wherever its parser is declared
        q.formatter_class = HelpFormatter
    return p


def _size(text: str) -> int:
    from .offline.preflight import parse_size

    try:
        return parse_size(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        v = 0
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return v


def _version() -> str:
    from . import __version__

    return __version__


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    from .offline.config import ConfigError
    from .campaign.campaign import CampaignError
    from .online.evaluator import InputError
    from .options import OptionError
    from .rom.model import RomError
    from .timeseries import TimeSeriesError

    try:
        return int(args.func(args) or 0)
    except (ConfigError, CampaignError, RomError, TimeSeriesError, InputError, OptionError) as e:
        print(f"aerorom {args.command}: error: {_one_line(e)}", file=sys.stderr)
        return 2
    except MemoryError as e:  # numpy's ArrayMemoryError included: an input larger than this machine
        print(f"aerorom {args.command}: error: out of memory ({_one_line(e) or 'no detail'}); "
              "for a build, see aerorom build --estimate", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"aerorom {args.command}: interrupted", file=sys.stderr)
        return 130


def _one_line(e: BaseException) -> str:
    """The message of ``e`` on one line (a message's own line breaks joined by spaces)."""
    return " ".join(line.strip() for line in str(e).splitlines() if line.strip())


if __name__ == "__main__":
    sys.exit(main())
