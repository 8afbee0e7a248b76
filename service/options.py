"""Declared options: one line gives the default, the type, the allowed values
and the description, so validation and documentation come from the same place
(the habit of smt's ``OptionsDictionary``)."""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any, Callable, Iterable, Iterator

__all__ = ["Option", "Options", "OptionError"]

_MISSING = object()


class OptionError(ValueError):
    """A setting that is unknown, of the wrong type, or outside its allowed values."""


@dataclass
class Option:
    name: str
    default: Any
    types: tuple[type, ...] | None
    values: tuple[Any, ...] | None
    desc: str
    check: Callable[[Any], bool] | None = None
    check_desc: str = ""

    def validate(self, where: str, value: Any) -> Any:
        if self.types is not None and value is not None:
            types = self.types
            # TOML integers are fine where floats are asked for
            if float in types and isinstance(value, int) and not isinstance(value, bool):
                value = float(value)
            if isinstance(value, bool) and bool not in types:
                raise OptionError(f"{where}: option '{self.name}' must be {self._type_names()}, got a boolean")
            if not isinstance(value, types):
                raise OptionError(
                    f"{where}: option '{self.name}' must be {self._type_names()}, got {type(value).__name__} {value!r}"
                )
        if self.values is not None and value not in self.values:
            raise OptionError(
                f"{where}: option '{self.name}' must be one of {list(self.values)}, got {value!r}"
            )
        if self.check is not None and value is not None and not self.check(value):
            raise OptionError(f"{where}: option '{self.name}' {self.check_desc}, got {value!r}")
        return value

    def _type_names(self) -> str:
        return " or ".join(t.__name__ for t in self.types or ())


class Options:
    """An ordered set of declared options and their current values."""

    def __init__(self, where: str = "options"):
        self.where = where
        self._decl: dict[str, Option] = {}
        self._values: dict[str, Any] = {}

    def declare(
        self,
        name: str,
        default: Any = None,
        *,
        types: type | tuple[type, ...] | None = None,
        values: Iterable[Any] | None = None,
        desc: str = "",
        check: Callable[[Any], bool] | None = None,
        check_desc: str = "",
    ) -> None:
        if isinstance(types, type):
            types = (types,)
        opt = Option(name, default, types, tuple(values) if values is not None else None, desc, check, check_desc)
        if default is not None:
            opt.validate(self.where + " (default)", copy.deepcopy(default))
        self._decl[name] = opt
        self._values[name] = copy.deepcopy(default)

    # mapping-like access -----------------------------------------------------
    def __getitem__(self, name: str) -> Any:
        if name not in self._decl:
            raise OptionError(f"{self.where}: unknown option '{name}'")
        return self._values[name]

    def __setitem__(self, name: str, value: Any) -> None:
        if name not in self._decl:
            known = ", ".join(self._decl)
            raise OptionError(f"{self.where}: unknown option '{name}' (known: {known})")
        self._values[name] = self._decl[name].validate(self.where, value)

    def __contains__(self, name: str) -> bool:
        return name in self._decl

    def __iter__(self) -> Iterator[str]:
        return iter(self._decl)

    def update(self, values: dict[str, Any]) -> None:
        for k, v in values.items():
            self[k] = v

    def as_dict(self) -> dict[str, Any]:
        return copy.deepcopy(self._values)

    def declarations(self) -> list[Option]:
        return list(self._decl.values())

    def describe(self) -> str:
        """A Markdown table of the declared options (for docs and ``--help``)."""
        rows = ["| option | default | allowed | description |", "|---|---|---|---|"]
        for o in self._decl.values():
            allowed = ", ".join(map(repr, o.values)) if o.values else (o._type_names() if o.types else "any")
            desc = o.desc.replace("|", "\\|")
            rows.append(f"| `{o.name}` | `{o.default!r}` | {allowed} | {desc} |")
        return "\n".join(rows)
