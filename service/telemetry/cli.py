"""``aerorom replay`` and ``aerorom recover``: their parsers and commands, for ``service/cli.py`` to add.

    aerorom replay LOG.mcap [LOG ...]                      # what the log holds
    aerorom replay LOG.mcap --verify [--allow-truncated]   # exit 0 only if every output is bit-identical
    aerorom replay LOG.mcap --csv DIR                      # one CSV per session (the simulate layout)
    aerorom replay LOG.mcap --rerun out.rrd|connect[:PORT]|serve[:PORT] [--speed X|max]
    aerorom replay LOG.mcap --zenoh [ENDPOINT] [--speed X|max]
    aerorom replay LOG.mcap --foxglove-layout LAYOUT.json  # a Foxglove layout for this log's ROMs and sessions
    aerorom recover LOG.mcap -o OUT.mcap

Exit codes: 0 success, 1 a difference found (``--verify``, ``--zenoh``), or
(``--verify``) an unreadable message or chunk, or a truncated log without
``--allow-truncated``; 2 an unusable log or argument (one line on stderr).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

__all__ = ["add_replay_parser", "add_recover_parser", "cmd_replay", "cmd_recover", "parse_speed"]

_UNSET = object()  # --speed not given: each action's own default


def parse_speed(text: str) -> float | None:
    """``max`` -> None (as fast as possible), else a factor > 0 on the recorded pace."""
    if str(text).lower() == "max":
        return None
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"speed must be a number > 0 or 'max', got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"speed must be > 0 or 'max', got {text!r}")
    return v


def add_replay_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "replay", help="verify, export, show in Rerun or re-drive a service from an MCAP log",
        description="Replay an aerorom MCAP log (docs/telemetry.md). Several actions may be combined; "
                    "with none, print what the log holds.")
    p.add_argument("logs", nargs="+", metavar="LOG", help="MCAP log(s): one file, the files of a rotated log in "
                                                         "order, or a folder of them")
    p.add_argument("--verify", action="store_true",
                   help="re-run every session through the ROM embedded in the log; exit 0 only when every recorded "
                        "output is bit-identical, nothing in the log is unreadable and nothing is missing")
    p.add_argument("--allow-truncated", action="store_true",
                   help="with --verify: a log cut short (a crash) verifies if what it holds does "
                        "(what is missing is still listed)")
    p.add_argument("--csv", metavar="DIR", help="write one CSV per session (t, outputs, fc_*, yconv_*, out_of_box)")
    p.add_argument("--rerun", action="append", metavar="TARGET",
                   help="show the log in Rerun as if live: FILE.rrd, connect[:PORT] (a viewer on 127.0.0.1), "
                        "serve[:PORT] (a gRPC server on 127.0.0.1 for viewers); may be repeated")
    p.add_argument("--zenoh", nargs="?", const="tcp/127.0.0.1:7447", metavar="ENDPOINT",
                   help="re-publish the recorded inputs against a running service (default tcp/127.0.0.1:7447) "
                        "and compare its replies with the recorded ones")
    p.add_argument("--prefix", default="aerorom", help="key prefix of the service for --zenoh (default: aerorom)")
    p.add_argument("--speed", type=parse_speed, default=_UNSET, metavar="X|max",
                   help="pace of --rerun and --zenoh: X times the recorded pace, or max "
                        "(default: recorded pace for --rerun, max for --zenoh)")
    p.add_argument("--linger", type=float, default=None, metavar="SECONDS",
                   help="with a serve target, keep the gRPC server up this long after the replay "
                        "(default: until Ctrl-C)")
    p.add_argument("--recording-id", help="Rerun recording id (default: random)")
    p.add_argument("--foxglove-layout", metavar="FILE",
                   help="write a Foxglove layout (JSON; import it in Foxglove's Layouts menu) with Plot panels of the "
                        "inputs, correction factors and outputs of the log's sessions (the first 8), by name")
    p.set_defaults(func=cmd_replay)
    return p


def add_recover_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "recover", help="rewrite a truncated MCAP log (a crash, kill -9) as a valid one",
        description="Read LOG sequentially, every readable record up to where it ends, and write those records "
                    "to OUT with fresh indexes, summary and footer; say what was dropped and why.")
    p.add_argument("log", metavar="LOG", help="the truncated (or complete) MCAP log")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="the valid MCAP file to write")
    p.epilog = ("Damaged parts (a chunk that fails its CRC or decompression, or declares more than 64 MiB "
                "uncompressed) are skipped and listed; every readable record after them is kept.")
    p.set_defaults(func=cmd_recover)
    return p


def _describe(lg) -> str:
    from . import channels as C

    info = lg.info
    lines = [f"{', '.join(map(str, lg.paths))}: aerorom log v{info.get('format_version', '?')} "
             f"({info.get('layout', 'legacy')} layout), "
             f"service {info.get('service_version', '?')}, instance {info.get('instance') or '-'}, "
             f"encoding {'/'.join(sorted(lg.encodings)) or '-'}, started {info.get('started', '?')}"]
    for h in sorted(lg.roms):
        lines.append(f"  ROM {h} ({len(lg.roms[h]) / 1024:.1f} KiB attached)")
    for sid, s in lg.sessions.items():
        n = len(s.steps)
        refused = sum(1 for k, x in s.records if k == "exchange" and x.error is not None)
        resets = sum(1 for k, x in s.records if k == "event" and x.get("kind") == "reset")
        o = s.info.get("options", {})
        lines.append(f"  session {sid}: ROM {s.info.get('rom_id', '?')}, "
                     + ", ".join(f"{k}={v}" for k, v in o.items())
                     + f"; {n} step(s), {refused} refused, {resets} reset(s)"
                     + ("" if s.closed else ", not closed") + (", continued from an earlier file" if s.continued else "")
                     + (f"; topics /rom/{C.rom_slug(s.info.get('rom_name'))}/s{s.info['ordinal']}/*"
                        if isinstance(s.info.get("ordinal"), int) else ""))
    if lg.truncated:
        lines.append(f"  truncated: {lg.truncation} (aerorom recover writes a valid copy)")
    if lg.bad:
        lines.append(f"  unreadable: {len(lg.bad)} part(s) skipped (aerorom replay --verify lists them)")
    return "\n".join(lines)


def _error(e: BaseException) -> str:
    """An error as one line: an OSError as 'FILE: what', anything else as its message."""
    if isinstance(e, OSError) and e.strerror:
        return f"{e.filename}: {e.strerror}" if e.filename else e.strerror
    return " ".join(str(e).split()) or type(e).__name__


def cmd_replay(args: argparse.Namespace) -> int:
    from .reader import LogError, read_log

    os.environ.setdefault("RERUN_ANALYTICS", "0")
    if args.allow_truncated and not args.verify:
        print("aerorom replay: error: --allow-truncated applies to --verify only", file=sys.stderr)
        return 2
    try:
        lg = read_log(args.logs)
    except (LogError, OSError, MemoryError) as e:
        print(f"aerorom replay: error: {_error(e)}", file=sys.stderr)
        return 2
    rc = 0
    acted = False
    if args.verify:
        from .replay import verify

        acted = True
        report = verify(lg, allow_truncated=args.allow_truncated)
        print(report.summary())
        rc = max(rc, 0 if report.ok else 1)
    if args.csv:
        from .replay import write_csv

        acted = True
        try:
            paths = write_csv(lg, args.csv)
        except OSError as e:
            print(f"aerorom replay: error: {_error(e)}", file=sys.stderr)
            return 2
        except (KeyError, TypeError, ValueError) as e:  # a recorded reply without its fields (a damaged log)
            print(f"aerorom replay: error: cannot write CSV from this log: a recorded reply lacks or garbles a "
                  f"field ({type(e).__name__}: {_error(e)})", file=sys.stderr)
            return 2
        print(f"wrote {len(paths)} CSV file(s) to {args.csv}")
    if args.rerun:
        from .replay import replay_rerun
        from .rerun_stream import parse_target

        acted = True
        try:
            targets = [parse_target(t) for t in args.rerun]
        except ValueError as e:
            print(f"aerorom replay: error: {e}", file=sys.stderr)
            return 2
        speed = 1.0 if args.speed is _UNSET else args.speed
        if any(t.kind == "serve" for t in targets):
            stats = _replay_serving(lg, targets, speed, args)
        else:
            stats = replay_rerun(lg, targets, speed=speed, recording_id=args.recording_id)
        print(f"sent {stats['handled']} record(s) to " + ", ".join(map(str, targets)))
        for t in targets:
            if t.kind == "file":
                print(f"open it with: rerun {t.value}   (run `rerun analytics disable` once first)")
    if args.foxglove_layout:
        from .replay import write_foxglove_layout

        acted = True
        try:
            out = write_foxglove_layout(lg, args.foxglove_layout)
        except (LogError, OSError) as e:
            print(f"aerorom replay: error: {_error(e)}", file=sys.stderr)
            return 2
        print(f"wrote the Foxglove layout {out} (Foxglove: Layouts > Import from file; then open the log)")
    if args.zenoh:
        from .replay import replay_zenoh

        acted = True
        speed = None if args.speed is _UNSET else args.speed
        report = replay_zenoh(lg, args.zenoh, speed=speed, prefix=args.prefix)
        print(report.summary())
        rc = max(rc, 0 if report.ok else 1)
    if not acted:
        print(_describe(lg))
    return rc


def _replay_serving(lg, targets, speed, args) -> dict:
    """Replay with a serve target, then keep the server up for viewers (``--linger``, default until Ctrl-C)."""
    from .replay import replay_rerun
    from .rerun_stream import RerunStreamer

    rs = RerunStreamer(targets, policy="block", recording_id=args.recording_id)
    urls = [t.url for t in targets if t.kind == "serve"]
    print("viewers connect with: " + "; ".join(f"rerun --connect {u}" for u in urls), flush=True)
    try:
        replay_rerun(lg, targets, speed=speed, streamer=rs)
        rs.flush()
        if args.linger is None:
            print("replay done; serving until Ctrl-C", flush=True)
            while True:
                time.sleep(3600)
        elif args.linger > 0:
            time.sleep(args.linger)
    except KeyboardInterrupt:
        pass
    finally:
        rs.close()
    return rs.stats()


def cmd_recover(args: argparse.Namespace) -> int:
    from .reader import LogError
    from .recover import recover

    try:
        report = recover(args.log, args.output)
    except (LogError, OSError, MemoryError) as e:
        print(f"aerorom recover: error: {_error(e)}", file=sys.stderr)
        return 2
    print(report.summary())
    return 0
