"""The aerorom wire protocol: key expressions, messages, error codes.

The single source of truth for the wire, imported by the service and the
clients alike (``docs/protocol.md`` explains it; ``schemas/`` holds one JSON
Schema per message). Every message is a msgpack map with a protocol version
``"v"``; floats travel as msgpack float64, so they round-trip bit for bit.

Key expressions, for a key ``prefix`` (default ``"aerorom"``), service
instance ``iid``, session ``sid`` and client ``cid``::

    {prefix}/i/{iid}/ctl/{op}          queryable: op = catalog | open | close | reset
    {prefix}/i/{iid}/s/{sid}/in        client publishes step requests
    {prefix}/i/{iid}/s/{sid}/out       service publishes step replies, errors, events
    {prefix}/i/{iid}/s/{sid}/step      queryable: the same step as query/reply
    {prefix}/i/{iid}/batch             queryable: one step of many sessions in one message
    {prefix}/alive/i/{iid}             liveliness token of a service instance
    {prefix}/alive/s/{iid}/{sid}       liveliness token of a session (declared by the service)
    {prefix}/alive/c/{cid}             liveliness token of a client (declared by the client)
"""

from __future__ import annotations

import math
import re
import threading
from enum import Enum
from typing import Any, Mapping, Sequence

import msgpack

from . import options as _O

__all__ = [
    "PROTOCOL_VERSION",
    "ENCODING",
    "DEFAULT_PREFIX",
    "DEFAULT_ENDPOINT",
    "MAX_MESSAGE_BYTES",
    "ErrorCode",
    "ERROR_CODES",
    "CLOSE_REASONS",
    "ProtocolError",
    "Keys",
    "encode",
    "decode",
    "check_prefix",
    "check_id",
    "check_identity",
    "session_owner",
    "step_request",
    "parse_step_request",
    "step_reply",
    "error_reply",
    "event_closed",
    "batch_request",
    "parse_batch_request",
    "batch_reply",
    "open_request",
    "parse_open_request",
    "parse_resume",
    "session_request",
    "parse_session_request",
    "catalog_request",
    "OPEN_OPTIONS",
    "MESSAGES",
]

#: bumped on any incompatible change of a message or key expression
PROTOCOL_VERSION = 1
#: the Zenoh encoding of every payload
ENCODING = "application/msgpack"
DEFAULT_PREFIX = "aerorom"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: the service's default limit on one incoming payload (``--max-message-bytes``)
MAX_MESSAGE_BYTES = 64 * 1024


class ErrorCode(str, Enum):
    """Every error the service answers with (``"error"`` field), and the client-side ones."""

    BAD_MESSAGE = "bad_message"
    UNSUPPORTED_VERSION = "unsupported_version"
    TOO_LARGE = "too_large"
    UNKNOWN_OP = "unknown_op"
    UNKNOWN_ROM = "unknown_rom"
    UNKNOWN_SESSION = "unknown_session"
    BAD_OPTION = "bad_option"
    TOO_MANY_SESSIONS = "too_many_sessions"
    SEQ_GAP = "seq_gap"
    STALE_SEQ = "stale_seq"
    SEQ_CONFLICT = "seq_conflict"
    BAD_INPUT = "bad_input"
    OUT_OF_BOX = "out_of_box"
    SHUTTING_DOWN = "shutting_down"
    NOT_RECORDING = "not_recording"
    INTERNAL = "internal"
    # client side only: never on the wire
    TIMEOUT = "timeout"
    NO_SERVICE = "no_service"
    SESSION_LOST = "session_lost"


#: code -> (where it comes from, what it means); docs/protocol.md carries the same table
ERROR_CODES: dict[str, tuple[str, str]] = {
    "bad_message": ("service", "not msgpack, not a map, a field missing, unknown or of the wrong type"),
    "unsupported_version": ("service", "the message's \"v\" is not the protocol version this service speaks"),
    "too_large": ("service", "the payload is larger than the service's max_message_bytes"),
    "unknown_op": ("service", "a control query on an operation that does not exist"),
    "unknown_rom": ("service", "no ROM with that id, name or content hash on this instance"),
    "unknown_session": ("service", "no open session with that id on this instance (closed, freed or never opened)"),
    "bad_option": ("service", "a session option is unknown, of a bad value or not available for this ROM (e.g. variant B "
                              "without simplified samples, a state-space convolution that cannot meet realization_tol)"),
    "too_many_sessions": ("service", "the instance already holds max_sessions sessions"),
    "seq_gap": ("service", "seq is ahead of the next expected one; expected_seq names it; nothing was applied"),
    "stale_seq": ("service", "seq is older than the cached replies; expected_seq names the next one"),
    "seq_conflict": ("service", "a repeated seq whose message differs from the one applied under that seq"),
    "bad_input": ("service", "conditions or q are NaN/Inf or of the wrong count; the state is unchanged"),
    "out_of_box": ("service", "an input left the sampled box under out_of_box=error; inputs names them; the state is unchanged"),
    "shutting_down": ("service", "the instance is shutting down and opens no new session"),
    "not_recording": ("service", "the instance cannot write its log (--record: disk full, folder gone) and, by its "
                                 "--on-record-error refuse policy, opens no session and applies no step until it can"),
    "internal": ("service", "an unexpected failure in the service (a bug); the message says what"),
    "timeout": ("client", "no reply within the timeout, after the configured retries of the same seq"),
    "no_service": ("client", "no service instance answered (wrong endpoint or prefix, or none running)"),
    "session_lost": ("client", "the session's liveliness token vanished or the service announced its close"),
}

#: why the service closed a session (the ``closed`` event)
CLOSE_REASONS = ("closed", "shutdown", "client_gone", "idle")

#: correction-factor schemes a session can ask for (``fc_scheme``; ``None``: the ROM's own, see the catalog)
FC_SCHEMES = _O.OPTIONS["fc_scheme"].choices

#: session options accepted by ``open`` and their defaults, from their one declaration
#: (:data:`aerorom_client.options.SESSION_OPTIONS`: types, choices, ranges, docs)
OPEN_OPTIONS = dict(_O.DEFAULTS)

#: message name -> schema file in ``schemas/`` (``tests/test_protocol.py`` checks both ways)
MESSAGES = (
    "catalog_request",
    "catalog_reply",
    "open_request",
    "open_reply",
    "session_request",
    "close_reply",
    "reset_reply",
    "step_request",
    "step_reply",
    "batch_request",
    "batch_reply",
    "error_reply",
    "event",
)


class ProtocolError(ValueError):
    """A message that breaks the protocol; ``code`` is one of :data:`ERROR_CODES`."""

    def __init__(self, code: str, message: str, **details: Any):
        super().__init__(message)
        self.code = code
        self.message = message
        self.details = details

    def reply(self, **extra: Any) -> dict:
        return error_reply(self.code, self.message, **{**self.details, **extra})


# -- key expressions ------------------------------------------------------------
_CHUNK = r"[A-Za-z0-9_.\-]+"
_PREFIX_RE = re.compile(rf"^{_CHUNK}(/{_CHUNK})*$")
_ID_RE = re.compile(r"^[A-Za-z0-9_\-]{1,64}$")


def check_prefix(prefix: str) -> str:
    """A key prefix: one or more chunks of ``[A-Za-z0-9_.-]``, no wildcards, no leading/trailing ``/``."""
    if not isinstance(prefix, str) or not _PREFIX_RE.fullmatch(prefix):
        raise ValueError(f"key prefix must be chunks of letters, digits, '_', '.', '-' joined by '/', got {prefix!r}")
    return prefix


def check_id(kind: str, value: str) -> str:
    """An instance, session or client id: 1-64 of ``[A-Za-z0-9_-]``."""
    if not isinstance(value, str) or not _ID_RE.fullmatch(value):
        raise ValueError(f"{kind} id must be 1-64 letters, digits, '_' or '-', got {value!r}")
    return value


_OWNER_RE = re.compile(r"[A-Za-z0-9_]{1,32}")


def check_identity(identity: str) -> str:
    """A client identity (the common name of its certificate under mTLS): 1-32 of ``[A-Za-z0-9_]``, no ``-``."""
    if not isinstance(identity, str) or not _OWNER_RE.fullmatch(identity):
        raise ValueError(f"identity must be 1-32 letters, digits or '_' (no '-'), got {identity!r}")
    return identity


def session_owner(client_or_session_id: str) -> str | None:
    """``OWNER`` of an id ``OWNER-REST`` (a client id of ``connect(identity=OWNER)``, or a session id an
    instance with ``--session-ids owner`` gave it), else None. Router ACLs grant ``.../s/OWNER-$*/...``."""
    head, sep, rest = client_or_session_id.partition("-")
    return head if sep and rest and _OWNER_RE.fullmatch(head) else None


class Keys:
    """The key expressions under one prefix (see the module docstring)."""

    def __init__(self, prefix: str = DEFAULT_PREFIX):
        self.prefix = check_prefix(prefix)

    def ctl(self, iid: str, op: str) -> str:
        return f"{self.prefix}/i/{iid}/ctl/{op}"

    def ctl_all(self, iid: str) -> str:
        return f"{self.prefix}/i/{iid}/ctl/*"

    def catalog_all(self) -> str:
        """The selector that reaches the catalog of every instance."""
        return f"{self.prefix}/i/*/ctl/catalog"

    def session(self, iid: str, sid: str) -> str:
        return f"{self.prefix}/i/{iid}/s/{sid}"

    def session_in(self, iid: str, sid: str) -> str:
        return f"{self.prefix}/i/{iid}/s/{sid}/in"

    def session_out(self, iid: str, sid: str) -> str:
        return f"{self.prefix}/i/{iid}/s/{sid}/out"

    def session_step(self, iid: str, sid: str) -> str:
        return f"{self.prefix}/i/{iid}/s/{sid}/step"

    def all_in(self, iid: str) -> str:
        return f"{self.prefix}/i/{iid}/s/*/in"

    def all_step(self, iid: str) -> str:
        return f"{self.prefix}/i/{iid}/s/*/step"

    def batch(self, iid: str) -> str:
        return f"{self.prefix}/i/{iid}/batch"

    def alive_instance(self, iid: str) -> str:
        return f"{self.prefix}/alive/i/{iid}"

    def alive_instances(self) -> str:
        return f"{self.prefix}/alive/i/*"

    def alive_session(self, iid: str, sid: str) -> str:
        return f"{self.prefix}/alive/s/{iid}/{sid}"

    def alive_client(self, cid: str) -> str:
        return f"{self.prefix}/alive/c/{cid}"

    def alive_clients(self) -> str:
        return f"{self.prefix}/alive/c/*"

    def session_of(self, key: str) -> str | None:
        """The session id in a ``.../s/{sid}/in`` or ``.../s/{sid}/step`` key, else None."""
        parts = key.rsplit("/", 3)
        if len(parts) == 4 and parts[1] == "s":
            return parts[2]
        return None


# -- encoding -------------------------------------------------------------------
_local = threading.local()  # a msgpack Packer is not thread-safe: one per thread


def encode(msg: Mapping[str, Any]) -> bytes:
    """msgpack bytes of ``msg`` (floats as float64, strings as str, bytes as bin)."""
    try:
        packer = _local.packer
    except AttributeError:
        packer = _local.packer = msgpack.Packer(use_bin_type=True, use_single_float=False, autoreset=True)
    return packer.pack(msg)


def decode(data: bytes, max_bytes: int = MAX_MESSAGE_BYTES) -> dict:
    """The map in ``data``; :class:`ProtocolError` when it is too large, not msgpack, or of another version."""
    if len(data) > max_bytes:
        raise ProtocolError(ErrorCode.TOO_LARGE.value, f"message of {len(data)} bytes is larger than the limit of {max_bytes} bytes")
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as e:  # msgpack raises several types (ExtraData, FormatError, StackError, ValueError, ...)
        raise ProtocolError(ErrorCode.BAD_MESSAGE.value, f"payload is not one msgpack value ({type(e).__name__}: {e})") from None
    if type(msg) is not dict:
        raise ProtocolError(ErrorCode.BAD_MESSAGE.value, f"a message must be a msgpack map, got {type(msg).__name__}")
    v = msg.get("v")
    if v != PROTOCOL_VERSION or type(v) is not int:
        raise ProtocolError(
            ErrorCode.UNSUPPORTED_VERSION.value,
            f"protocol version {v!r} is not supported; this side speaks \"v\": {PROTOCOL_VERSION}",
            supported=PROTOCOL_VERSION,
        )
    return msg


# -- field checks ---------------------------------------------------------------
def _bad(message: str) -> ProtocolError:
    return ProtocolError(ErrorCode.BAD_MESSAGE.value, message)


def _number_list(msg: dict, name: str) -> list:
    value = msg.get(name)
    if type(value) is not list:
        raise _bad(f"field '{name}' must be an array of numbers, got {type(value).__name__}")
    for x in value:
        tx = type(x)
        if tx is not float and tx is not int:
            raise _bad(f"field '{name}' must hold only numbers, got {tx.__name__} {x!r}")
    return value


def _only(msg: dict, allowed: frozenset, what: str) -> None:
    if not msg.keys() <= allowed:
        unknown = sorted(str(k) for k in msg.keys() - allowed)
        raise _bad(f"unknown field(s) {unknown} in {what}; allowed: {sorted(allowed)}")


# -- step -----------------------------------------------------------------------
_STEP_FIELDS = frozenset(("v", "seq", "t", "conditions", "q"))


def step_request(seq: int, t: float, conditions: Sequence[float], q: Sequence[float]) -> dict:
    """Client -> service: apply step ``seq`` (1, 2, ...) at time ``t`` (seconds, echoed back)."""
    return {"v": PROTOCOL_VERSION, "seq": seq, "t": t, "conditions": conditions, "q": q}


def parse_step_request(msg: dict) -> tuple[int, float, list, list]:
    """``(seq, t, conditions, q)`` of a decoded step request, or :class:`ProtocolError`."""
    _only(msg, _STEP_FIELDS, "a step request")
    seq = msg.get("seq")
    if type(seq) is not int or seq < 1:
        raise _bad(f"field 'seq' must be an integer >= 1, got {seq!r}")
    t = msg.get("t", 0.0)
    if type(t) is not float and type(t) is not int:
        raise _bad(f"field 't' must be a number, got {t!r}")
    c = _number_list(msg, "conditions") if "conditions" in msg else []
    q = _number_list(msg, "q")
    return seq, t, c, q


def step_reply(seq: int, t: float, n: int, outputs, fc, y_conv, weights, out_of_box: int, compute_us: float,
               fc_variance=None) -> dict:
    """Service -> client: the step's outputs, per output in the ROM's output order."""
    msg = {
        "v": PROTOCOL_VERSION, "seq": seq, "t": t, "n": n,
        "outputs": outputs, "fc": fc, "y_conv": y_conv, "weights": weights,
        "out_of_box": out_of_box, "compute_us": compute_us,
    }
    if fc_variance is not None:
        msg["fc_variance"] = fc_variance
    return msg


def error_reply(code: str, message: str, **details: Any) -> dict:
    """Any side -> the other: ``code`` from :data:`ERROR_CODES`; details such as ``seq``, ``expected_seq``."""
    msg = {"v": PROTOCOL_VERSION, "error": str(code), "message": str(message)}
    for k, v in details.items():
        if v is not None:
            msg[k] = v
    return msg


def event_closed(session: str, reason: str, message: str = "") -> dict:
    """Service -> client on the session's out key: the service closed the session."""
    return {"v": PROTOCOL_VERSION, "event": "closed", "session": session, "reason": reason, "message": message}


# -- batch ------------------------------------------------------------------------
_BATCH_FIELDS = frozenset(("v", "steps"))


def batch_request(steps: Sequence[tuple[str, bytes]]) -> dict:
    """Client -> instance: ``[session id, step request bytes]`` per session, at most one per session.

    Each entry's bytes are exactly what the session's ``in`` key would carry,
    so a retry of the batch is a retry of each step (same bytes, same seq).
    """
    return {"v": PROTOCOL_VERSION, "steps": [[sid, bytes(b)] for sid, b in steps]}


def parse_batch_request(msg: dict) -> list[tuple[str, bytes]]:
    _only(msg, _BATCH_FIELDS, "a batch request")
    steps = msg.get("steps")
    if type(steps) is not list:
        raise _bad(f"field 'steps' must be an array of [session, step bytes], got {type(steps).__name__}")
    out = []
    for k, e in enumerate(steps):
        if type(e) is not list or len(e) != 2 or type(e[0]) is not str or type(e[1]) is not bytes:
            raise _bad(f"steps[{k}] must be [session id string, step request as msgpack bin], got {e!r:.80}")
        out.append((e[0], e[1]))
    return out


def batch_reply(replies: Sequence[bytes]) -> dict:
    """Instance -> client: each entry's reply bytes (a step reply or an error reply), in request order."""
    return {"v": PROTOCOL_VERSION, "replies": list(replies)}


# -- control --------------------------------------------------------------------
def catalog_request() -> dict:
    return {"v": PROTOCOL_VERSION}


_OPEN_FIELDS = frozenset(("v", "rom", "client", "options", "resume"))


def open_request(rom: str, client: str, options: Mapping[str, Any] | None = None, resume: str | None = None) -> dict:
    """Client -> instance: open a session on ROM ``rom`` (its id, name or content hash).

    With ``resume``, the instance reopens session ``resume`` from its snapshot
    (``--snapshot-dir``) instead of starting from rest; ``next_seq`` of the
    reply says where it stands.
    """
    msg = {"v": PROTOCOL_VERSION, "rom": rom, "client": client, "options": dict(options or {})}
    if resume is not None:
        msg["resume"] = resume
    return msg


def parse_resume(msg: dict) -> str | None:
    """The session id an open request asks to resume, or None; :class:`ProtocolError` if it is not an id."""
    sid = msg.get("resume")
    if sid is None:
        return None
    try:
        return check_id("session", sid)
    except ValueError as e:
        raise _bad(f"field 'resume': {e}") from None


def parse_open_request(msg: dict) -> tuple[str, str, dict]:
    """``(rom, client, options with defaults filled in)``, or :class:`ProtocolError`."""
    _only(msg, _OPEN_FIELDS, "an open request")
    rom = msg.get("rom")
    if type(rom) is not str or not rom:
        raise _bad(f"field 'rom' must be a non-empty string (a ROM id, name or content hash), got {rom!r}")
    client = msg.get("client")
    try:
        check_id("client", client)
    except ValueError as e:
        raise _bad(f"field 'client': {e}") from None
    options = msg.get("options", {})
    if type(options) is not dict:
        raise _bad(f"field 'options' must be a map, got {type(options).__name__}")
    try:
        merged = _O.check_wire_options(options)
    except ValueError as e:
        raise ProtocolError(ErrorCode.BAD_OPTION.value, str(e)) from None
    return rom, client, merged


_SESSION_FIELDS = frozenset(("v", "session"))


def session_request(session: str) -> dict:
    """Client -> instance: close or reset ``session``."""
    return {"v": PROTOCOL_VERSION, "session": session}


def parse_session_request(msg: dict) -> str:
    _only(msg, _SESSION_FIELDS, "a close/reset request")
    sid = msg.get("session")
    if type(sid) is not str or not sid:
        raise _bad(f"field 'session' must be a session id string, got {sid!r}")
    return sid


def finite_or_none(x: float) -> float | None:
    """JSON-friendly float for catalogs (NaN placeholders become None)."""
    return float(x) if math.isfinite(x) else None
