"""``aerorom fmu build``: an FMI 2.0 co-simulation FMU of a served ROM (docs/fmi.md)."""

from __future__ import annotations

import argparse
import sys

__all__ = ["add_fmu_parser", "cmd_fmu"]


def add_fmu_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``fmu`` subcommand (``fmu build``) to an ``argparse`` subparsers object."""
    from aerorom_client.protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX

    from .build import BLENDS, OUT_OF_BOX, VARIANTS

    f = subparsers.add_parser(
        "fmu", help="FMI 2.0 co-simulation FMUs that drive the service (Simulink, OpenModelica, FMPy)",
        description="FMI 2.0 co-simulation FMUs that wrap the aerorom client (docs/fmi.md).",
    )
    fsub = f.add_subparsers(dest="fmu_command", required=True, metavar="FMU_COMMAND", help="build: make an FMU")
    b = fsub.add_parser(
        "build", help="build an FMU for one served ROM",
        description="Build an FMI 2.0 co-simulation FMU (pythonfmu) whose inputs are the ROM's conditions and "
                    "modes and whose outputs are its outputs. The ROM's names and dt come from the running "
                    "service's catalog, or from --rom-file offline. Each doStep of k*dt is k served steps.",
    )
    b.add_argument("--rom", metavar="ID", help="ROM id, name or content hash (default with --rom-file: its name)")
    b.add_argument("--rom-file", metavar="FILE.arom", help="read the ROM's names and dt from this file, not the service")
    b.add_argument("--endpoint", default=DEFAULT_ENDPOINT,
                   help=f"service's Zenoh endpoint, asked at build time and the FMU's default (default: {DEFAULT_ENDPOINT})")
    b.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key-expression prefix (default: {DEFAULT_PREFIX})")
    b.add_argument("--variant", default="corrected", choices=list(VARIANTS),
                   help="default of the FMU's 'variant' parameter (default: corrected)")
    b.add_argument("--blend", default="1", choices=[str(b) for b in BLENDS], help="default of 'blend': 1 linear, 2 nearest (default: 1)")
    b.add_argument("--out-of-box", default="clamp", choices=list(OUT_OF_BOX),
                   help="default of 'out_of_box' (default: clamp)")
    b.add_argument("--timeout", type=float, default=10.0,
                   help="seconds to wait for the service, at build time and the FMU's default (default: 10)")
    b.add_argument("--with-fc", action="store_true", help="also output the correction factor f_c of every output")
    b.add_argument("--unit", action="append", default=[], metavar="NAME=UNIT",
                   help="declare (or with NAME= remove) the unit of a Real variable, e.g. q1=m; repeatable. "
                        "Unasked the FMU declares s for time and timeout, 1 for Mach, the coefficients and fc.*")
    b.add_argument("-o", "--output", required=True, metavar="FILE.fmu", help="FMU to write")
    b.add_argument("-q", "--quiet", action="store_true", help="no summary")
    b.set_defaults(func=cmd_fmu)
    return f


def cmd_fmu(args: argparse.Namespace) -> int:
    """Run ``aerorom fmu build``; 0 on success, 2 (with a message on stderr) on any error."""
    from aerorom_client import AeroromError

    from .build import FmuBuildError, build_fmu, fmu_variables, spec_from_catalog, spec_from_rom_file

    options = {"variant": args.variant, "blend": int(args.blend), "out_of_box": args.out_of_box,
               "with_fc": args.with_fc, "timeout": args.timeout}
    try:
        units = {}
        for item in args.unit:
            name, eq, unit = item.partition("=")
            if not eq or not name:
                raise FmuBuildError(f"--unit {item!r}: give NAME=UNIT (e.g. q1=m), or NAME= to declare none")
            units[name] = unit
        options["units"] = units
        if args.rom_file:
            spec = spec_from_rom_file(args.rom_file, rom=args.rom, endpoint=args.endpoint, prefix=args.prefix,
                                      **options)
        elif args.rom:
            spec = spec_from_catalog(args.rom, endpoint=args.endpoint, prefix=args.prefix, **options)
        else:
            raise FmuBuildError("give --rom ID (asked from the running service) or --rom-file FILE.arom")
        path = build_fmu(spec, args.output)
    except (FmuBuildError, AeroromError, ValueError, OSError) as e:  # RomError is a ValueError
        print(f"aerorom fmu build: error: {e}", file=sys.stderr)
        return 2
    if not args.quiet:
        rom, v = spec["rom"], fmu_variables(spec)
        print(f"built {path}: FMI 2.0 co-simulation, ROM {spec['parameters']['rom_id']} ({rom['content_hash']}), "
              f"step dt = {rom['dt']:g} s (or a whole multiple)")
        box, units = rom["box"], spec["units"]
        print("  inputs      " + ", ".join(v["inputs"]))
        for n in v["inputs"]:
            lo, hi = box.get(n, (None, None))
            print(f"    {n:<10} min {lo!r}, max {hi!r}" + (f" [{units[n]}]" if n in units else ""))
        print(f"  outside the box: out_of_box = {spec['parameters']['out_of_box']!r}: "
              f"{spec['out_of_box_policy'][spec['parameters']['out_of_box']]}")
        print(f"  outputs     {', '.join(v['outputs'])}")
        print("  parameters  " + ", ".join(f"{k}={val!r}" for k, val in spec["parameters"].items()))
    return 0
