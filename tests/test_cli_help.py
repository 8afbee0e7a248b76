"""One help style for every ``aerorom`` subcommand (issue 20, item 3).

Every subcommand (found by walking the parser, nested ones such as ``fmu build`` included) prints its
``--help`` with exit 0, without reStructuredText markup or Python reprs, and shows each flag's default
once, as a plain value; ``aerorom simulate`` has a flag for every session option a CSV run can use.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io

import pytest

from aerorom_service.cli import HelpFormatter, build_parser


def _commands(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _commands(sub, (*path, name))


COMMANDS = [path for path, _ in _commands(build_parser())]


def _help(path: tuple[str, ...]) -> str:
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
        build_parser().parse_args([*path, "--help"])
    assert exc.value.code == 0, path
    return out.getvalue()


def _shows_default(action: argparse.Action) -> bool:
    """Options whose default the help must show (a value, not a switch, not 'unset')."""
    d = action.default
    return bool(action.option_strings) and action.nargs != 0 and d is not None and d is not argparse.SUPPRESS \
        and not isinstance(d, bool) and isinstance(d, (str, int, float, list, tuple)) \
        and not (isinstance(d, (str, list, tuple)) and not d)


def test_every_subcommand_is_found():
    assert {"build", "info", "simulate", "truth", "serve", "assess", "replay", "recover"} <= {p[0] for p in COMMANDS if p}
    assert any(len(p) == 2 for p in COMMANDS)  # nested ones too (fmu build)


@pytest.mark.parametrize("path", COMMANDS, ids=lambda p: " ".join(p) or "aerorom")
def test_help_is_plain(path):
    text = _help(path)
    assert "``" not in text
    assert ":func:" not in text and ":class:" not in text
    assert "(default: None)" not in text
    assert "['" not in text and "('" not in text  # no list or tuple reprs
    parser = dict(_commands(build_parser()))[path]
    assert parser.formatter_class is HelpFormatter
    fmt = HelpFormatter(prog="x")
    for action in parser._actions:
        shown = fmt._get_help_string(action)
        n = shown.count("(default")
        if _shows_default(action):
            assert n == 1, (path, action.option_strings, shown)
        else:
            assert n <= 1, (path, action.option_strings, shown)
        assert "(default: None)" not in shown and "[]" not in shown


def test_serve_defaults_are_plain_values():
    text = " ".join(_help(("serve",)).split())
    assert "(default: tcp/127.0.0.1:7447)" in text
    assert text.count("(default: random)") >= 1 and "random) (default" not in text


#: SimulationOptions fields a CSV run cannot use, and why (none today: fc_variance adds fcvar_* columns)
SIMULATE_EXCLUDED: dict[str, str] = {}


def test_simulate_has_every_session_option():
    from aerorom_service.online.evaluator import SimulationOptions

    parser = dict(_commands(build_parser()))[("simulate",)]
    flags = {s for a in parser._actions for s in a.option_strings}
    for f in dataclasses.fields(SimulationOptions):
        if f.name in SIMULATE_EXCLUDED:
            continue
        flag = "--" + f.name.replace("_", "-")
        assert flag in flags, flag
        action = next(a for a in parser._actions if flag in a.option_strings)
        assert action.default == f.default
    fc = next(a for a in parser._actions if "--fc-scheme" in a.option_strings)
    from aerorom_client.protocol import FC_SCHEMES

    assert list(fc.choices) == list(FC_SCHEMES)
    args = parser.parse_args(["r.arom", "--inputs", "i.csv", "-o", "o.csv", "--fc-scheme", "steady",
                              "--convolution", "state-space", "--realization-max-order", "8", "--fc-variance"])
    opts = SimulationOptions(**{f.name: getattr(args, f.name) for f in dataclasses.fields(SimulationOptions)})
    assert (opts.fc_scheme, opts.convolution, opts.realization_max_order, opts.fc_variance) == \
        ("steady", "state-space", 8, True)
