"""The layout of an aerorom MCAP log: topics, schemas, message encodings, metadata and attachment names.

One definition shared by the recorder (writing), replay and recover (reading);
``docs/telemetry.md`` describes the same layout for people.

Two layouts (the ``layout`` entry of the ``aerorom`` metadata record):

**named** (the default since format version 2), per session, with ``<rom>``
the ROM's name (letters, digits, ``_`` and ``-`` kept, anything else ``_``)
and ``<k>`` the session's ordinal among the sessions of that ROM in the
recording (1, 2, ... in the order they opened; kept across rotated files):

=================================  ==========================================  =====================================
topic                              schema (``schemas/``)                        what
=================================  ==========================================  =====================================
``/rom/<rom>/s<k>/inputs``         ``telemetry-named-inputs.schema.json``       every recorded step request
``/rom/<rom>/s<k>/outputs``        ``telemetry-named-outputs.schema.json``      the reply of an applied step
``/rom/<rom>/s<k>/errors``         ``telemetry-named-errors.schema.json``       the reply that refused a request
``/rom/<rom>/s<k>/corrections``    ``telemetry-named-corrections.schema.json``  f_c, y_conv, y_lin, y_corr, Q0, weights
``/rom/<rom>/s<k>/events``         ``telemetry-named-events.schema.json``       open, close, reset, error, out_of_box
=================================  ==========================================  =====================================

Every per-output, per-input value is under its name (``inputs.mach``,
``inputs.q1``, ``outputs.cl``, ``fc.cd``: objects keyed by the ROM's
condition, mode and output names); every message carries its ``session``
id. The schema written into the log for a channel is the generic file with
the session's names filled in as properties (:func:`channel_schema`). A
request that does not fit the names (a refused one: wrong counts, NaN) is
recorded as it came under ``raw``.

**legacy** (format version 1, still written with ``layout="legacy"`` and
read): ``/sessions/{sid}/{kind}`` topics, positional arrays, the wire
messages' own schemas (``step_request``, ``step_reply``, ``error_reply``,
``telemetry-corrections``, ``telemetry-event``).

Both have ``/service/events`` (recorder start, stop, rotation). Both
encodings, ``json`` (the default; Python's shortest round-trip float repr,
so float64 values survive exactly; Foxglove reads it with the JSON Schema)
and ``msgpack`` (legacy layout: the wire bytes verbatim), go with either
layout.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
from importlib import resources
from typing import Any, Callable, Mapping

import msgpack

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RECORD_VERSION",
    "ENCODINGS",
    "DEFAULT_ENCODING",
    "LAYOUTS",
    "DEFAULT_LAYOUT",
    "NAMED_SCHEMA_FILES",
    "rom_slug",
    "named_topic",
    "topic_layout",
    "channel_schema",
    "to_named",
    "from_named",
    "strip_none",
    "quote_field",
    "KINDS",
    "SCHEMA_FILES",
    "SCHEMA_NAMES",
    "ROM_MEDIA_TYPE",
    "METADATA_LOG",
    "METADATA_ROM",
    "SERVICE_TOPIC",
    "session_topic",
    "parse_topic",
    "attachment_name",
    "load_schema",
    "encoder",
    "decoder",
    "wire_to_json",
]

#: the ``format`` entry of the log's ``aerorom`` metadata record
FORMAT = "aerorom-telemetry"
#: 2: the named layout (1: legacy, which the recorder still writes when asked and every reader reads)
FORMAT_VERSION = 2
LEGACY_FORMAT_VERSION = 1
#: the ``"v"`` of the recorder's own records (corrections, events)
RECORD_VERSION = 1
ENCODINGS = ("json", "msgpack")
#: Foxglove and PlotJuggler decode json (with its JSON Schema), not msgpack
DEFAULT_ENCODING = "json"
LAYOUTS = ("named", "legacy")
DEFAULT_LAYOUT = "named"
#: named layout: channel kind -> generic schema file in ``schemas/`` (the session's names are filled in per log)
NAMED_SCHEMA_FILES = {kind: f"telemetry-named-{kind}.schema.json"
                      for kind in ("inputs", "outputs", "errors", "corrections", "events")}
NAMED_SCHEMA_NAMES = {
    "inputs": "aerorom.StepInputs",
    "outputs": "aerorom.StepOutputs",
    "errors": "aerorom.StepError",
    "corrections": "aerorom.StepCorrections",
    "events": "aerorom.Event",
}
#: named layout: the per-output fields of a step reply and of a corrections record (objects keyed by output name)
NAMED_OUTPUT_FIELDS = {
    "outputs": ("outputs", "fc", "y_conv", "fc_variance"),
    "corrections": ("fc", "y_conv", "y_lin", "y_corr", "q0", "fc_variance"),
}
_REQUEST_KEYS = frozenset(("v", "seq", "t", "conditions", "q"))
#: per-session channel kind -> schema file in ``schemas/``
SCHEMA_FILES = {
    "inputs": "step_request.schema.json",
    "outputs": "step_reply.schema.json",
    "errors": "error_reply.schema.json",
    "corrections": "telemetry-corrections.schema.json",
    "events": "telemetry-event.schema.json",
}
KINDS = tuple(SCHEMA_FILES)
#: MCAP schema record names
SCHEMA_NAMES = {
    "inputs": "aerorom.StepRequest",
    "outputs": "aerorom.StepReply",
    "errors": "aerorom.ErrorReply",
    "corrections": "aerorom.StepCorrections",
    "events": "aerorom.Event",
}
SERVICE_TOPIC = "/service/events"
ROM_MEDIA_TYPE = "application/vnd.aerorom.rom+zip"
#: metadata record names: one ``aerorom`` per file, one ``aerorom.rom`` per embedded ROM
METADATA_LOG = "aerorom"
METADATA_ROM = "aerorom.rom"

#: the package's ``schemas`` folder: in the checkout a symlink to the repository's ``schemas/`` (the one source),
#: in a wheel a copy made by the build (package data)
_SCHEMAS_PACKAGE = "aerorom_service"
_schema_cache: dict[str, bytes] = {}


def session_topic(sid: str, kind: str) -> str:
    """Legacy layout: the topic of a session's channel."""
    return f"/sessions/{sid}/{kind}"


_SLUG = re.compile(r"[^A-Za-z0-9_-]")
_FIELD = re.compile(r"^[A-Za-z0-9_-]+$")


def rom_slug(name: Any) -> str:
    """A ROM name as one topic level: letters, digits, ``_`` and ``-`` kept, anything else ``_`` ("unknown" if empty)."""
    slug = _SLUG.sub("_", str(name or ""))[:64]
    return slug or "unknown"


def named_topic(slug: str, ordinal: int, kind: str) -> str:
    """Named layout: ``/rom/<rom>/s<ordinal>/<kind>``."""
    return f"/rom/{slug}/s{int(ordinal)}/{kind}"


def parse_topic(topic: str) -> tuple[str | None, str] | None:
    """``(key, kind)`` of a session topic, ``(None, "events")`` for the service topic, else None.

    ``key`` is the session id in the legacy layout, ``rom/<rom>/s<k>`` in the
    named one (where the session id is in the channel's metadata and in
    every message).
    """
    if topic == SERVICE_TOPIC:
        return None, "events"
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "" and parts[1] == "sessions" and parts[3] in SCHEMA_FILES:
        return parts[2], parts[3]
    if len(parts) == 5 and parts[0] == "" and parts[1] == "rom" and parts[4] in NAMED_SCHEMA_FILES \
            and re.fullmatch(r"s[0-9]+", parts[3]) and parts[2]:
        return f"rom/{parts[2]}/{parts[3]}", parts[4]
    return None


def topic_layout(topic: str) -> str | None:
    """``"named"``, ``"legacy"`` or (the service topic, shared by both, or a foreign one) None."""
    parsed = parse_topic(topic)
    if parsed is None or parsed[0] is None:
        return None
    return "named" if topic.startswith("/rom/") else "legacy"


def quote_field(name: str) -> str:
    """A field name as a Foxglove message path element: bare when ``[A-Za-z0-9_-]+``, else double-quoted."""
    name = str(name)
    if _FIELD.match(name):
        return name
    return '"' + name.replace("\\", "\\\\").replace('"', '\\"') + '"'


def attachment_name(content_hash: str) -> str:
    """The attachment that holds the ROM file with this content hash."""
    return f"roms/{content_hash.split(':')[-1]}.arom"


def load_schema(kind: str, layout: str = "legacy") -> bytes:
    """The JSON Schema (bytes) of a channel kind: the package's ``schemas`` (the repository's ``schemas/``)."""
    name = (NAMED_SCHEMA_FILES if layout == "named" else SCHEMA_FILES)[kind]
    data = _schema_cache.get(name)
    if data is None:
        path = resources.files(_SCHEMAS_PACKAGE).joinpath("schemas").joinpath(name)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as e:
            raise FileNotFoundError(f"telemetry schema {path} is missing ({e.strerror or e}); the recorder needs "
                                    f"the {_SCHEMAS_PACKAGE} package's schemas/ data (a broken install?)") from None
        data = _schema_cache[name] = json.dumps(json.loads(text), separators=(",", ":")).encode()
    return data


def _json_default(obj: Any) -> Any:
    if isinstance(obj, bytes):
        return obj.hex()
    raise TypeError(f"cannot write {type(obj).__name__} as JSON")


def _finite(obj: Any) -> Any:
    """NaN and infinities as the strings ``"NaN"``, ``"Infinity"``, ``"-Infinity"`` (JSON has no such numbers)."""
    if isinstance(obj, float):
        if math.isfinite(obj):
            return obj
        return "NaN" if obj != obj else ("Infinity" if obj > 0 else "-Infinity")
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


_JSON = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_json_default)
_JSON_NAN = json.JSONEncoder(separators=(",", ":"), default=_json_default)


def _json_bytes(obj: Any) -> bytes:
    try:
        return _JSON.encode(obj).encode()
    except ValueError:  # a non-finite float somewhere
        return _JSON_NAN.encode(_finite(obj)).encode()


_packer_opts = dict(use_bin_type=True, use_single_float=False)


def encoder(encoding: str) -> Callable[[Any], bytes]:
    """``obj -> bytes`` for the recorder's own records in ``encoding``."""
    if encoding == "msgpack":
        packer = msgpack.Packer(autoreset=True, **_packer_opts)
        return packer.pack
    if encoding == "json":
        return _json_bytes
    raise ValueError(f"encoding must be one of {list(ENCODINGS)}, got {encoding!r}")


def wire_to_json(data: bytes) -> bytes:
    """A wire message (msgpack bytes) as JSON bytes."""
    return _json_bytes(msgpack.unpackb(data, raw=False, strict_map_key=False))


def _unjson(obj: Any) -> Any:
    if isinstance(obj, str) and obj in ("NaN", "Infinity", "-Infinity"):
        return float(obj.replace("Infinity", "inf"))
    if isinstance(obj, dict):
        return {k: _unjson(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_unjson(v) for v in obj]
    return obj


def decoder(encoding: str) -> Callable[[bytes], Any]:
    """``bytes -> obj`` for a channel's message encoding (``msgpack`` or ``json``)."""
    if encoding == "msgpack":
        return lambda data: msgpack.unpackb(data, raw=False, strict_map_key=False)
    if encoding == "json":
        return lambda data: _unjson(json.loads(data))
    raise ValueError(f"no decoder for message encoding {encoding!r}; aerorom logs use {list(ENCODINGS)}")


# -- the named layout --------------------------------------------------------------------------------

def _usable(names: Any) -> list[str] | None:
    """A list of distinct non-empty strings, else None (such names cannot key an object)."""
    if not isinstance(names, (list, tuple)):
        return None
    out = list(names)
    if not all(isinstance(n, str) and n for n in out) or len(set(out)) != len(out):
        return None
    return out


def session_names(info: Mapping[str, Any] | None) -> tuple[list[str], list[str], list[str]] | None:
    """``(conditions, modes, outputs)`` of a session's ``open`` detail, None when they cannot name values."""
    if not isinstance(info, Mapping):
        return None
    conds, modes, outs = (_usable(info.get(k)) for k in ("conditions", "modes", "outputs"))
    if conds is None or modes is None or outs is None or len(set(conds + modes)) != len(conds) + len(modes):
        return None
    return conds, modes, outs


def strip_none(obj: Any) -> Any:
    """A copy without the entries whose value is None (a JSON Schema Foxglove reads has no nullable types)."""
    if isinstance(obj, Mapping):
        return {str(k): strip_none(v) for k, v in obj.items() if v is not None}
    if isinstance(obj, (list, tuple)):
        return [strip_none(v) for v in obj]
    return obj


def _number(x: Any) -> bool:
    return type(x) is int or (type(x) is float and math.isfinite(x))


def _keyed(values: Any, names: list[str], check: bool = True) -> dict | None:
    """``values`` keyed by ``names``; None when they do not fit (``check``: each one a finite number)."""
    if type(values) is not list and not isinstance(values, (list, tuple)) or len(values) != len(names):
        return None
    if check:
        for v in values:
            if not (type(v) is int or (type(v) is float and math.isfinite(v))):
                return None
    return dict(zip(names, values))


_UNSET = object()


def to_named(kind: str, msg: Any, sid: str | None, info: Mapping[str, Any] | None, names: Any = _UNSET) -> dict:
    """A wire message (request, reply, error) or a recorder record (corrections, event) in the named layout.

    What does not fit the session's names (a refused request with the wrong
    number of inputs or a NaN, a ROM whose names are not distinct) is kept as
    it came under ``raw``: the named layout loses nothing. ``names``: the
    session's :func:`session_names`, when the caller keeps them.
    """
    if kind == "events":
        out = strip_none(msg)
        if sid is None:
            out.pop("session", None)
        return out
    if names is _UNSET:
        names = session_names(info)
    base = {"session": sid}
    if not isinstance(msg, dict):
        return {**base, "raw": {"value": msg}}
    if kind == "errors":
        if msg.get("session") not in (None, sid):
            return {**base, "raw": strip_none(msg)}
        return {**strip_none(msg), "session": sid}
    if names is None:
        return {**base, "raw": msg}
    conds, modes, outs = names
    if kind == "inputs":
        if not set(msg) <= _REQUEST_KEYS or type(msg.get("seq")) is not int or \
                ("t" in msg and not _number(msg["t"])) or ("v" in msg and type(msg["v"]) is not int):
            return {**base, "raw": msg}
        c = _keyed(msg.get("conditions", []), conds)
        q = _keyed(msg.get("q"), modes)
        if c is None or q is None:
            return {**base, "raw": msg}
        out = {**base, **{k: msg[k] for k in ("v", "seq", "t") if k in msg}, "inputs": {**c, **q}}
        return out
    fields = NAMED_OUTPUT_FIELDS[kind]
    out = dict(base)
    for k, v in msg.items():
        if k in fields:  # the service's own float64s: counted, not checked one by one
            v = _keyed(v, outs, check=False)
            if v is None:
                return {**base, "raw": msg}
        out[k] = v
    return out


def _values(obj: Any, names: list[str] | None, what: str) -> list:
    if not isinstance(obj, dict):
        raise ValueError(f"{what} is a {type(obj).__name__}, not an object keyed by name")
    if names is None or list(obj) == names:
        return list(obj.values())
    if set(obj) == set(names):
        return [obj[n] for n in names]
    raise ValueError(f"{what} has the keys {list(obj)[:8]}, not the session's names {names[:8]}")


def from_named(kind: str, msg: dict, info: Mapping[str, Any] | None) -> dict:
    """A named-layout message back in the shape of the legacy layout (the wire message, the record).

    The values are the same Python floats (json and msgpack keep an object's
    order; the session's names order them in any case), so a log replays and
    verifies the same in both layouts. ValueError when it does not fit.
    """
    if "raw" in msg and kind != "events":
        raw = msg["raw"]
        if not isinstance(raw, dict):
            raise ValueError(f"its 'raw' entry is a {type(raw).__name__}, not a map")
        return raw
    if kind in ("events", "errors"):
        return msg
    names = session_names(info)
    if kind == "inputs":
        values = msg.get("inputs")
        if not isinstance(values, dict):
            raise ValueError("it has no 'inputs' object")
        nc = 0
        if names is not None:
            conds, modes, _ = names
            values = dict(zip(conds + modes, _values(values, conds + modes, "'inputs'")))
            nc = len(conds)
        vals = list(values.values())
        out = {k: msg[k] for k in ("v", "seq", "t") if k in msg}
        out["conditions"], out["q"] = vals[:nc], vals[nc:]
        return out
    outs = names[2] if names is not None else None
    fields = NAMED_OUTPUT_FIELDS[kind]
    out = {}
    for k, v in msg.items():
        if k == "session":
            continue
        out[k] = _values(v, outs, repr(k)) if k in fields else v
    return out


def _fill(node: Any, keys: Mapping[str, list[str]]) -> Any:
    if isinstance(node, dict):
        marker = node.get("x-aerorom-keys")
        if marker in keys:
            names = keys[marker]
            node = {**node, "properties": {n: {"type": "number"} for n in names}, "required": list(names),
                    "additionalProperties": False}
            return node
        return {k: _fill(v, keys) for k, v in node.items()}
    if isinstance(node, list):
        return [_fill(v, keys) for v in node]
    return node


def channel_schema(kind: str, info: Mapping[str, Any] | None) -> tuple[str, bytes]:
    """Named layout: ``(schema name, JSON Schema bytes)`` of a session's channel.

    The generic file (``schemas/telemetry-named-<kind>.schema.json``) with the
    session's names filled in wherever it marks an object ``x-aerorom-keys``
    (``inputs``: conditions then modes; ``outputs``: the outputs), so that a
    viewer completes ``inputs.mach`` or ``fc.cl``. Without usable names, the
    generic file as it is.
    """
    generic = load_schema(kind, "named")
    name = NAMED_SCHEMA_NAMES[kind]
    names = session_names(info)
    if kind in ("events", "errors") or names is None:
        return name, generic
    conds, modes, outs = names
    filled = _fill(json.loads(generic), {"inputs": conds + modes, "outputs": outs})
    data = json.dumps(filled, separators=(",", ":")).encode()
    slug = rom_slug(info.get("rom_name") if isinstance(info, Mapping) else None)
    return f"{name}.{slug}.{hashlib.sha256(data).hexdigest()[:8]}", data
