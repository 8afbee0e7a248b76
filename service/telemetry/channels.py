"""The layout of an aerorom MCAP log: topics, schemas, message encodings, metadata and attachment names.

One definition shared by the recorder (writing), replay and recover (reading);
``docs/telemetry.md`` describes the same layout for people.

Per session ``sid``, five channels (MCAP ``sequence`` = the session's exchange
counter ``k``, so a request and its reply or error share it):

=============================  ======================================  ====================================
topic                          schema (``schemas/``)                   what
=============================  ======================================  ====================================
``/sessions/{sid}/inputs``     ``step_request.schema.json``            every recorded step request (wire)
``/sessions/{sid}/outputs``    ``step_reply.schema.json``              the reply of an applied step (wire)
``/sessions/{sid}/errors``     ``error_reply.schema.json``             the reply that refused a request
``/sessions/{sid}/corrections``  ``telemetry-corrections.schema.json``   f_c, y_conv, y_lin, y_corr, Q0, weights
``/sessions/{sid}/events``     ``telemetry-event.schema.json``         open, close, reset, error, out_of_box
=============================  ======================================  ====================================

plus ``/service/events`` (recorder start, stop, rotation). With the
``msgpack`` encoding the wire channels hold the wire bytes verbatim; with
``json`` every channel holds JSON (Python's shortest round-trip float repr,
so float64 values survive exactly), for tools such as Foxglove that read
JSON with a JSON Schema but not msgpack.
"""

from __future__ import annotations

import json
import math
from importlib import resources
from typing import Any, Callable

import msgpack

__all__ = [
    "FORMAT",
    "FORMAT_VERSION",
    "RECORD_VERSION",
    "ENCODINGS",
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
FORMAT_VERSION = 1
#: the ``"v"`` of the recorder's own records (corrections, events)
RECORD_VERSION = 1
ENCODINGS = ("msgpack", "json")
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
    return f"/sessions/{sid}/{kind}"


def parse_topic(topic: str) -> tuple[str | None, str] | None:
    """``(sid, kind)`` of a session topic, ``(None, "events")`` for the service topic, else None."""
    if topic == SERVICE_TOPIC:
        return None, "events"
    parts = topic.split("/")
    if len(parts) == 4 and parts[0] == "" and parts[1] == "sessions" and parts[3] in SCHEMA_FILES:
        return parts[2], parts[3]
    return None


def attachment_name(content_hash: str) -> str:
    """The attachment that holds the ROM file with this content hash."""
    return f"roms/{content_hash.split(':')[-1]}.arom"


def load_schema(kind: str) -> bytes:
    """The JSON Schema (bytes) of a channel kind: the package's ``schemas`` (the repository's ``schemas/``)."""
    name = SCHEMA_FILES[kind]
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


def _json_bytes(obj: Any) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False, default=_json_default).encode()
    except ValueError:  # a non-finite float somewhere
        return json.dumps(_finite(obj), separators=(",", ":"), default=_json_default).encode()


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
