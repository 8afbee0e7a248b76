"""Every session option, declared once: name, type, choices, default, range and one line of doc.

The one source of the options a session runs with. Everything else is derived
from :data:`SESSION_OPTIONS`: the wire's ``open`` options and their checks
(``aerorom_client.protocol``: ``OPEN_OPTIONS``, ``parse_open_request``), the
open request's JSON Schema (``schemas/open_request.schema.json``, checked
against :func:`json_schema`), the keywords of ``Service.open`` and
``AsyncService.open``, the evaluator's ``SimulationOptions`` (a subclass of
:class:`SessionOptions`), what the service records of a session and replay
rebuilds from it (:func:`significant`), ``aerorom simulate``'s flags and the
FMU's parameters. ``tests/test_session_options.py`` walks every one of them.

Standard library only: the client distribution and the service import it alike.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal, Mapping, Optional

__all__ = [
    "SessionOption",
    "SESSION_OPTIONS",
    "OPTIONS",
    "DEFAULTS",
    "SessionOptions",
    "check_option",
    "check_wire_options",
    "significant",
    "json_schema",
    "bind",
]


@dataclass(frozen=True)
class SessionOption:
    """One session option."""

    name: str
    #: the type of its values: str, bool, int or float (``None`` too when ``nullable``)
    type: type
    default: Any
    #: one line: what it does
    doc: str
    #: the values it may take (empty: any value of ``type`` within the range)
    choices: tuple = ()
    #: ``None`` is a value (its meaning is in ``doc``)
    nullable: bool = False
    #: the range of a number: ``(low, high, exclusive)``, either end ``None`` for unbounded
    bounds: tuple | None = None
    #: in every open request and every recorded session, default or not (the options of protocol version 1's
    #: first release); the others only when they take effect (see :func:`significant`)
    always_sent: bool = False
    #: ``(option, value)``: this option takes effect only when that option has that value
    applies_when: tuple | None = None
    #: choices an open cannot ask for (in-process runs only)
    offline_only: tuple = ()
    #: the FMU (``aerorom fmu build``) has a parameter for it; the others run at their defaults there
    fmu_parameter: bool = False

    @property
    def served_choices(self) -> tuple:
        """The choices an open may ask for."""
        return tuple(c for c in self.choices if c not in self.offline_only)

    @property
    def annotation(self) -> Any:
        """The typing annotation of the option (``Literal`` of its choices, or its type; ``Optional`` if nullable)."""
        t = Literal[self.choices] if self.choices else self.type
        return Optional[t] if self.nullable else t

    def check(self, value: Any, *, wire: bool = False, bounds: bool = True) -> Any:
        """``value`` if it is one of this option's, else :class:`ValueError` (one line); numbers of a ``float``
        option come back as float. ``wire``: as decoded off the network (exact types; no offline-only choice);
        else also an int for a choice spelled as digits (``blend=1``) and any real number for a float.
        ``bounds``: also check the range."""
        name = self.name
        if value is None:
            if self.nullable:
                return None
            raise ValueError(f"option '{name}' must be {self._what()}, got None")
        if self.type is bool:
            if type(value) is not bool and (wire or not _is_np_bool(value)):
                raise ValueError(f"option '{name}' must be a boolean, got {value!r}")
            return bool(value)
        if self.type is str:
            if type(value) is not str:
                if wire or type(value) is not int or str(value) not in self.choices:
                    raise ValueError(f"option '{name}' must be {self._what()}, got {value!r}")
                return value  # blend=1: the method's number, as the evaluator's blend takes it
            if self.choices and value not in self.choices:
                raise ValueError(f"option '{name}' must be {self._what()}, got {value!r}")
            if wire and value in self.offline_only:
                raise ValueError(f"option '{name}' {value!r} runs in-process only (an open may ask for one of "
                                 f"{list(self.served_choices)}), got {value!r}")
            return value
        if isinstance(value, bool) or not _is_number(value, self.type, wire):
            raise ValueError(f"option '{name}' must be {self._what()}, got {value!r}")
        if self.type is float:
            value = float(value)
        if bounds and self.bounds is not None and not self._within(value):
            raise ValueError(f"option '{name}' must be {self._what()}, got {value!r}")
        return value

    def _within(self, x) -> bool:
        lo, hi, excl = self.bounds
        if isinstance(x, float) and not math.isfinite(x):
            return False
        if lo is not None and (x <= lo if excl else x < lo):
            return False
        return not (hi is not None and (x >= hi if excl else x > hi))

    def _what(self) -> str:
        if self.choices:
            what = f"one of {list(self.choices)}"
        else:
            what = {bool: "a boolean", int: "an integer", float: "a number", str: "a string"}[self.type]
            if self.bounds is not None:
                lo, hi, excl = self.bounds
                if lo is not None and hi is not None:
                    what += f" in {'(' if excl else '['}{lo:g}, {hi:g}{')' if excl else ']'}"
                elif lo is not None:
                    what += f" {'>' if excl else '>='} {lo:g}"
                else:
                    what += f" {'<' if excl else '<='} {hi:g}"
        return what + (" or None" if self.nullable else "")


def _is_np_bool(value) -> bool:
    return type(value).__name__ == "bool_" and type(value).__module__ == "numpy"


def _is_number(value, kind: type, wire: bool) -> bool:
    if wire:
        return type(value) is int or (kind is float and type(value) is float)
    import numbers

    return isinstance(value, numbers.Integral) or (kind is float and isinstance(value, numbers.Real))


_STATE_SPACE = ("convolution", "state-space")

#: every session option, in the order of ``SimulationOptions``' fields (and of ``_open_options``' positions)
SESSION_OPTIONS: tuple[SessionOption, ...] = (
    SessionOption(
        "variant", str, "corrected",
        "corrected = C (f_c from full-order samples), linear = D (y_conv only), B (simplified-model samples), "
        "A (the simplified model evaluated at every step: in-process only)",
        choices=("corrected", "C", "B", "linear", "D", "A"), offline_only=("A",), always_sent=True, fmu_parameter=True),
    SessionOption(
        "blend", str, "1", "Mach blending: 1 or linear, 2 or nearest (seed sec. 5.4)",
        choices=("1", "2", "linear", "nearest"), always_sent=True, fmu_parameter=True),
    SessionOption(
        "out_of_box", str, "clamp",
        "policy when an input leaves the sampled box: clamp (f_c and Q0 at the nearest point of the box), "
        "extrapolate, or error (the step is refused)",
        choices=("clamp", "extrapolate", "error"), always_sent=True, fmu_parameter=True),
    SessionOption(
        "fc_variance", bool, False, "also report the kriging variance of f_c per output (eq. 2.21)",
        always_sent=True),
    SessionOption(
        "convolution", str, "exact",
        "exact (the FIR sum of the step responses) or state-space (their ERA realization, O(order) per step)",
        choices=("exact", "state-space"), fmu_parameter=True),
    SessionOption(
        "realization_tol", float, 1e-6,
        "with convolution state-space: the largest relative step-response error of the realization; an open "
        "it cannot meet is refused (bad_option)",
        bounds=(0, 1, True), applies_when=_STATE_SPACE, fmu_parameter=True),
    SessionOption(
        "realization_max_order", int, 64,
        "with convolution state-space: at most this many states per mode and sign",
        bounds=(1, None, False), applies_when=_STATE_SPACE, fmu_parameter=True),
    SessionOption(
        "fc_scheme", str, None,
        "where f_c is looked up (docs/studies/unsteady-correction.md): steady (the seed's), lagged or augmented "
        "(only on ROMs that list it in the catalog's fc_schemes, else bad_option); None: the ROM's own (the "
        "catalog's fc_scheme)",
        choices=("steady", "lagged", "augmented"), nullable=True, fmu_parameter=True),
)

#: name -> option
OPTIONS: dict[str, SessionOption] = {o.name: o for o in SESSION_OPTIONS}
#: name -> default
DEFAULTS: dict[str, Any] = {o.name: o.default for o in SESSION_OPTIONS}


def check_option(name: str, value: Any, **kw) -> Any:
    """``OPTIONS[name].check(value, **kw)``; an unknown name is a :class:`ValueError` too."""
    opt = OPTIONS.get(name)
    if opt is None:
        raise ValueError(f"unknown session option {name!r}; known: {list(OPTIONS)}")
    return opt.check(value, **kw)


def check_wire_options(options: Mapping) -> dict:
    """Every option, the defaults filled in, of an open request's ``options`` map as decoded off the network.

    Names, types and choices are checked here (:class:`ValueError`, one line); the ranges where the session
    is built (``SimulationOptions``), so a number out of range is refused there.
    """
    unknown = sorted(str(k) for k in options if k not in OPTIONS)
    if unknown:
        raise ValueError(f"unknown option(s) {unknown}; known: {sorted(OPTIONS)}")
    merged = {**DEFAULTS, **options}
    return {o.name: o.check(merged[o.name], wire=True, bounds=False) for o in SESSION_OPTIONS}


def significant(options: Mapping, *, coerce: bool = True) -> dict:
    """The options that say how a session differs from the defaults, as sent in an open and recorded in a log.

    The ``always_sent`` options are always there; an option with ``applies_when`` exactly when it takes effect;
    any other when it is not its default. Missing options are their defaults. (What the first release of each
    option sent and logged, so logs and open requests of sessions that use none of the later options are the
    bytes they always were.) ``coerce``: each value converted to its option's type (checked values only).
    """
    full = {**DEFAULTS, **{k: v for k, v in options.items() if k in OPTIONS}}
    out = {}
    for o in SESSION_OPTIONS:
        v = full[o.name]
        if o.always_sent:
            keep = True
        elif o.applies_when is not None:
            keep = full[o.applies_when[0]] == o.applies_when[1]
        else:
            keep = v != o.default
        if keep:
            out[o.name] = o.type(v) if coerce and v is not None else v
    return out


def bind(args: tuple, named: Mapping, what: str = "open") -> dict:
    """The options given positionally (in :data:`SESSION_OPTIONS` order) and by name; :class:`TypeError` on an
    unknown name, too many positions or one given twice (as Python does for a call)."""
    if len(args) > len(SESSION_OPTIONS):
        raise TypeError(f"{what}() takes at most {len(SESSION_OPTIONS)} positional options, got {len(args)}")
    given = dict(zip(OPTIONS, args))
    for k, v in named.items():
        if k not in OPTIONS:
            raise TypeError(f"{what}() got an unexpected keyword argument {k!r}; session options: {list(OPTIONS)}")
        if k in given:
            raise TypeError(f"{what}() got multiple values for option {k!r}")
        given[k] = v
    return given


def json_schema() -> dict:
    """The JSON Schema of an open request's ``options`` map (``schemas/open_request.schema.json`` holds it)."""
    props = {}
    for o in SESSION_OPTIONS:
        p: dict = {}
        if o.choices:
            p["enum"] = ([None] if o.nullable else []) + list(o.served_choices)
        else:
            p["type"] = {bool: "boolean", int: "integer", float: "number", str: "string"}[o.type]
            if o.nullable:
                p["type"] = [p["type"], "null"]
        if o.bounds is not None:
            lo, hi, excl = o.bounds
            if lo is not None:
                p["exclusiveMinimum" if excl else "minimum"] = lo
            if hi is not None:
                p["exclusiveMaximum" if excl else "maximum"] = hi
        p["default"] = o.default
        p["description"] = o.doc
        props[o.name] = p
    return {"type": "object", "additionalProperties": False, "properties": props}


def _post_init(self) -> None:
    for o in SESSION_OPTIONS:
        try:
            o.check(getattr(self, o.name))
        except ValueError as e:  # the evaluator's one-line messages: "<name> must be ..., got ..."
            raise ValueError(str(e).replace(f"option '{o.name}'", o.name, 1)) from None


#: a frozen dataclass of every option (defaults, ``Literal`` types, the doc in each field's ``metadata``) that
#: checks its values (:class:`ValueError`, one line); the evaluator's ``SimulationOptions`` subclasses it
SessionOptions = dataclasses.make_dataclass(
    "SessionOptions",
    [(o.name, o.annotation, dataclasses.field(default=o.default, metadata={"doc": o.doc, "option": o}))
     for o in SESSION_OPTIONS],
    frozen=True,
    namespace={"__post_init__": _post_init,
               "__doc__": "Every session option (aerorom_client.options.SESSION_OPTIONS), checked.\n\n"
                          + "\n".join(f"* ``{o.name}`` (default {o.default!r}): {o.doc}" for o in SESSION_OPTIONS)},
)
SessionOptions.__module__ = __name__
