"""``aerorom serve``: its flags are generated from the declared :class:`ServeConfig` options, one each.

``--config FILE``: a ``.toml`` file holds serve options (top-level keys named
as the options, e.g. ``listen = ["tcp/127.0.0.1:7447"]``); a ``.json5`` or
``.json`` file is a Zenoh configuration (same as ``--zenoh-config``).
Flags given on the command line win over the file.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
from pathlib import Path

from ..options import Options
from .config import ServeConfig, declare_serve_options

__all__ = ["add_serve_parser", "cmd_serve", "config_from_args", "flag_of"]


#: the folder of ``--record`` given without one
DEFAULT_RECORD_DIR = "recordings"
_LIST_METAVARS = {"roms": "PATH", "rerun": "TARGET"}


def flag_of(name: str) -> str:
    return "--" + name.replace("_", "-")


def _help_of(o) -> str:
    """A declared option's help with its declared default shown plainly (the parser's own default is None)."""
    from ..helpformat import plain_default

    if "(default" in o.desc or o.default is None or o.default == "" or o.default == []:
        return o.desc
    return f"{o.desc} (default: {plain_default(o.default)})"


def add_serve_parser(subparsers) -> argparse.ArgumentParser:
    """Add the ``serve`` subcommand to an ``argparse`` subparsers object."""
    from ..helpformat import HelpFormatter

    s = subparsers.add_parser(
        "serve", help="serve ROMs over Zenoh until SIGINT/SIGTERM", formatter_class=HelpFormatter,
        description="Serve ROMs one time step at a time over Zenoh (docs/protocol.md). "
                    "Defaults: peer mode, listen tcp/127.0.0.1:7447, no scouting, prefix 'aerorom'.",
    )
    s.add_argument("--config", metavar="FILE",
                   help="serve options (.toml, keys named as the options) or a Zenoh configuration (.json5/.json)")
    for o in declare_serve_options(Options("serve")).declarations():
        kw: dict = {"dest": o.name, "default": None, "help": _help_of(o)}  # None: not given (the file may set it)
        if o.types == (list,):  # one or more values; the flag may also be repeated
            kw.update(nargs="+", action="extend", metavar=_LIST_METAVARS.get(o.name, "ENDPOINT"))
        elif o.types is not None:
            kw["type"] = o.types[0]
        if o.name == "record":  # `--record` alone: the conventional folder
            kw.update(nargs="?", const=DEFAULT_RECORD_DIR, metavar="DIR")
            kw["help"] = f"{o.desc} (default: off)"
        if o.values is not None:
            kw["choices"] = list(o.values)
        s.add_argument(flag_of(o.name), **kw)
    s.set_defaults(func=cmd_serve)
    return s


def config_from_args(args: argparse.Namespace) -> ServeConfig:
    names = [o.name for o in declare_serve_options(Options("serve")).declarations()]
    given = {n: getattr(args, n) for n in names if getattr(args, n, None) is not None}
    path = getattr(args, "config", None)
    if path is None:
        return ServeConfig(**given)
    if Path(path).suffix.lower() in (".json5", ".json"):
        given.setdefault("zenoh_config", path)
        return ServeConfig(**given)
    return ServeConfig.from_file(path, **given)


def cmd_serve(args: argparse.Namespace) -> int:
    """Load the ROMs, serve until SIGINT/SIGTERM, shut down cleanly."""
    from .service import Service

    cfg = config_from_args(args)
    logging.basicConfig(level=getattr(logging, cfg.log_level.upper()), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    service = Service(cfg)
    from ..online.evaluator import compile_kernel

    for entry in service.registry.entries()[:1]:  # the kernel's code fits every ROM: compile it before "ready"
        compile_kernel(entry.rom)
    # handlers first: a signal arriving right after the ready line must still shut down cleanly
    old = {sig: signal.signal(sig, service.request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            service.start()
        except Exception as e:  # zenoh.ZError: an endpoint in use or unreachable, a bad Zenoh config
            if type(e).__name__ != "ZError":
                raise
            print(f"aerorom serve: error: Zenoh refused to start ({e}); check --listen/--connect/--zenoh-config",
                  file=sys.stderr)
            return 2
        ids = ", ".join(e.id for e in service.registry.entries())
        where = " ".join(cfg.listen) or "(no listener)"
        if cfg.connect:
            where += " connected to " + " ".join(cfg.connect)
        print(f"aerorom serve: ready: instance {service.iid}, prefix {cfg.prefix}, {cfg.mode} on {where}, ROMs: {ids}",
              flush=True)
        for line in _recording_lines(service):
            print(f"aerorom serve: {line}", flush=True)
        service.serve_forever(install_signals=False)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)
    print(f"aerorom serve: instance {service.iid} stopped", flush=True)
    for r in getattr(service.recorder, "recorders", None) or ():
        if hasattr(r, "files"):
            st = r.stats()
            lost = f", {st['lost']} lost" if st["lost"] else ""
            if st.get("steps_lost"):
                lost += f" ({st['steps_lost']} step(s) not logged: write errors)"
            print(f"aerorom serve: recorded {st['steps_written']} step(s){lost} to {', '.join(st['files'])}", flush=True)
        elif hasattr(r, "targets"):
            st = r.stats()
            print(f"aerorom serve: streamed to Rerun {', '.join(map(str, r.targets))} "
                  f"({st['skipped']} step(s) skipped by the live view)", flush=True)
    return 0


def _recording_lines(service) -> list[str]:
    """What the instance records to, for its stdout (the log files' names are known only once started)."""
    out = []
    for r in getattr(service.recorder, "recorders", None) or ():
        files = getattr(r, "files", None)
        if files:
            out.append(f"recording to {files[-1]}")
        for t in getattr(r, "targets", None) or ():
            out.append(f"streaming to Rerun {t}")
    return out


def main(argv: list[str] | None = None) -> int:
    """``python -m aerorom_service.serve``: the same as ``aerorom serve``."""
    p = argparse.ArgumentParser(prog="aerorom")
    sub = p.add_subparsers(dest="command", required=True)
    add_serve_parser(sub)
    args = p.parse_args(["serve", *(sys.argv[1:] if argv is None else argv)])
    from ..options import OptionError
    from ..rom.model import RomError

    try:
        return cmd_serve(args)
    except (OptionError, RomError) as e:
        print(f"aerorom serve: error: {e}", file=sys.stderr)
        return 2
