"""``python -m aerorom_service.assess ...``: the same as ``aerorom assess ...``."""

import argparse
import sys

from .cli import add_assess_parser


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m aerorom_service.assess")
    sub = parser.add_subparsers(dest="command", required=True)
    add_assess_parser(sub)
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(["assess", *argv])
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
