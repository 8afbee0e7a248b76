"""How every ``aerorom`` command's help reads: plain defaults shown once, no reStructuredText markup.

A leaf module (standard library only), so that every subcommand's parser can use it without
importing the top-level CLI.
"""

from __future__ import annotations

import argparse
import re

__all__ = ["HelpFormatter", "plain_default", "strip_markup"]


_ROLE = re.compile(r":[a-z]+:`~?([^`]*)`")
_TICKS = re.compile(r"`([^`\n]+)`")


def strip_markup(text: str) -> str:
    """``text`` without reStructuredText markup (double backquotes, ``:func:`x``` roles)."""
    return _TICKS.sub(r"\1", _ROLE.sub(r"\1", text).replace("``", ""))


def plain_default(value) -> str:
    """A flag's default as help shows it: plain values, lists joined by spaces (never a Python repr)."""
    if isinstance(value, (list, tuple)):
        return " ".join(plain_default(v) for v in value)
    if isinstance(value, bool):
        return "on" if value else "off"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value)


class HelpFormatter(argparse.HelpFormatter):
    """The help of every ``aerorom`` parser: each flag's default shown once, plainly; no markup.

    A help text that already says ``(default...`` keeps its own wording; a default of ``None``,
    ``""``, ``[]`` or ``False`` (a switch) is not shown. Descriptions are wrapped paragraph by
    paragraph; a paragraph with indented lines (a usage block) is kept as written.
    """

    def _fill_text(self, text, width, indent):
        out = []
        for para in re.split(r"\n\s*\n", strip_markup(text).strip("\n")):
            lines = para.splitlines()
            if any(ln.startswith((" ", "\t")) for ln in lines):
                out.append("\n".join(indent + ln for ln in lines))
            else:
                out.append(super()._fill_text(" ".join(ln.strip() for ln in lines), width, indent))
        return "\n\n".join(out)

    def _get_help_string(self, action):
        text = strip_markup(action.help or "")
        d = action.default
        if ("(default" in text or not action.option_strings or action.nargs == 0 or d is None
                or d is argparse.SUPPRESS or isinstance(d, bool) or (isinstance(d, (str, list, tuple)) and not d)
                or not isinstance(d, (str, int, float, list, tuple))):
            return text
        return f"{text} (default: {plain_default(d).replace('%', '%%')})"
