"""The wire protocol: exact float round trips, schemas for every message, documented error codes."""

from __future__ import annotations

import json
import math
import struct
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerorom_client import errors
from aerorom_client import protocol as P

ROOT = Path(__file__).resolve().parents[1]
SCHEMAS = ROOT / "schemas"
jsonschema = pytest.importorskip("jsonschema")


def bits(x: float) -> int:
    return struct.unpack("<Q", struct.pack("<d", x))[0]


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True), min_size=1, max_size=8),
       st.floats(allow_nan=False), st.integers(min_value=1, max_value=2**62))
def test_floats_round_trip_bit_for_bit_as_float64(q, t, seq):
    msg = P.decode(P.encode(P.step_request(seq, t, [8.0], q)))
    assert [bits(x) for x in msg["q"]] == [bits(x) for x in q]
    assert bits(msg["t"]) == bits(t) and msg["seq"] == seq


def test_floats_are_packed_as_float64_never_float32():
    data = P.encode({"v": 1, "x": 0.1})
    assert b"\xcb" + struct.pack(">d", 0.1) in data  # msgpack float 64 marker, then the IEEE bytes
    assert b"\xca" not in data


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=300))
def test_arbitrary_bytes_decode_or_raise_only_protocol_errors(data):
    try:
        msg = P.decode(data)
    except P.ProtocolError as e:
        assert e.code in ("bad_message", "unsupported_version", "too_large")
        return
    try:
        P.parse_step_request(msg)
    except P.ProtocolError as e:
        assert e.code == "bad_message"


def test_decode_refuses_oversized_non_map_and_other_versions():
    with pytest.raises(P.ProtocolError) as e:
        P.decode(b"\x80" * 100, max_bytes=10)
    assert e.value.code == "too_large" and "10 bytes" in e.value.message
    with pytest.raises(P.ProtocolError) as e:
        P.decode(msgpack.packb([1, 2]))
    assert e.value.code == "bad_message" and "map" in e.value.message
    for v in (None, 2, "1", 1.0, True):
        payload = msgpack.packb({"v": v} if v is not None else {"seq": 1})
        with pytest.raises(P.ProtocolError) as e:
            P.decode(payload)
        assert e.value.code == "unsupported_version" and e.value.details["supported"] == 1


@pytest.mark.parametrize("msg, word", [
    ({"v": 1, "seq": 0, "q": [0.0]}, "seq"),
    ({"v": 1, "seq": True, "q": [0.0]}, "seq"),
    ({"v": 1, "seq": 1.0, "q": [0.0]}, "seq"),
    ({"v": 1, "seq": 1, "q": "0"}, "q"),
    ({"v": 1, "seq": 1, "q": [0.0, None]}, "q"),
    ({"v": 1, "seq": 1, "q": [0.0, False]}, "q"),
    ({"v": 1, "seq": 1, "t": "now", "q": [0.0]}, "t"),
    ({"v": 1, "seq": 1, "q": [0.0], "conditions": {"mach": 8}}, "conditions"),
    ({"v": 1, "seq": 1, "q": [0.0], "mach": 8.0}, "mach"),
])
def test_step_request_fields_are_checked_and_named(msg, word):
    with pytest.raises(P.ProtocolError) as e:
        P.parse_step_request(msg)
    assert e.value.code == "bad_message" and word in e.value.message


def test_batch_requests_are_checked():
    entries = [("s1", b"\x80"), ("s2", b"\x81")]
    assert P.parse_batch_request(P.decode(P.encode(P.batch_request(entries)))) == entries
    for steps in ("x", [["s1"]], [["s1", "not bytes"]], [[1, b"x"]]):
        with pytest.raises(P.ProtocolError) as e:
            P.parse_batch_request({"v": 1, "steps": steps})
        assert e.value.code == "bad_message"


def test_open_request_options_are_checked():
    rom, client, opts = P.parse_open_request(P.open_request("r", "c1", {"blend": "2"}))
    assert (rom, client) == ("r", "c1") and opts == {**P.OPEN_OPTIONS, "blend": "2"}
    for options, code in (({"speed": 1}, "bad_option"), ({"variant": 3}, "bad_option"),
                          ({"fc_variance": "yes"}, "bad_option")):
        with pytest.raises(P.ProtocolError) as e:
            P.parse_open_request(P.open_request("r", "c1", options))
        assert e.value.code == code
    with pytest.raises(P.ProtocolError):
        P.parse_open_request(P.open_request("r", "bad/id"))


def test_key_layout_and_id_checks():
    k = P.Keys("plant/a")
    assert k.session_in("i1", "s1") == "plant/a/i/i1/s/s1/in"
    assert k.session_of(k.session_in("i1", "s1")) == "s1" and k.session_of(k.session_step("i1", "s2")) == "s2"
    assert k.session_of("plant/a/i/i1/ctl/open") is None
    assert k.catalog_all() == "plant/a/i/*/ctl/catalog"
    for bad in ("", "a/*", "a/**", "/a", "a/", "a b", "a$b"):
        with pytest.raises(ValueError):
            P.Keys(bad)
    with pytest.raises(ValueError):
        P.check_id("session", "a/b")


# -- schemas ------------------------------------------------------------------------
def schema(name: str) -> dict:
    return json.loads((SCHEMAS / f"{name}.schema.json").read_text())


ENTRY = {"id": "r", "name": "r", "content_hash": "sha256:" + "0" * 64, "conditions": ["mach"], "modes": ["q1"],
         "outputs": ["cl"], "dt": 2e-5, "box": {"mach": [5.0, 9.0], "q1": [-1.0, 1.0]}, "step_machs": [8.0],
         "memory_length": 10, "variants": ["corrected", "linear"],
         "fc_scheme": "lagged", "fc_schemes": ["steady", "lagged"], "fc_output_schemes": {"cl": "lagged"}}
KEYS = P.Keys()
EXAMPLES = {
    "catalog_request": P.catalog_request(),
    "catalog_reply": {"v": 1, "instance": "abc", "sessions": 0, "max_sessions": 10, "roms": [ENTRY]},
    "open_request": P.open_request("r", "c1", {"variant": "B"}),
    "open_reply": {"v": 1, "session": "s1", "instance": "abc", "rom": ENTRY, "options": dict(P.OPEN_OPTIONS),
                   "next_seq": 1, "keys": {"in": KEYS.session_in("abc", "s1"), "out": KEYS.session_out("abc", "s1"),
                                           "step": KEYS.session_step("abc", "s1"), "alive": KEYS.alive_session("abc", "s1"),
                                           "ctl": KEYS.ctl_all("abc")}},
    "session_request": P.session_request("s1"),
    "close_reply": {"v": 1, "session": "s1", "closed": True, "steps": 3},
    "reset_reply": {"v": 1, "session": "s1", "next_seq": 1},
    "step_request": P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0]),
    "step_reply": P.step_reply(1, 0.0, 1, [0.1], [1.0], [0.0], [1.0], 0, 12.5, [1e-9]),
    "batch_request": P.batch_request([("s1", P.encode(P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0])))]),
    "batch_reply": P.batch_reply([P.encode(P.error_reply("seq_gap", "m", expected_seq=2))]),
    "error_reply": P.error_reply("seq_gap", "seq 5 is ahead", seq=5, expected_seq=2, session="s1"),
    "event": P.event_closed("s1", "shutdown", "bye"),
}


def test_every_message_has_a_schema_and_every_schema_a_message():
    wire = {p.name.removesuffix(".schema.json") for p in SCHEMAS.glob("*.schema.json")
            if json.loads(p.read_text()).get("title", "").startswith("aerorom wire message")}
    assert wire == set(P.MESSAGES) == set(EXAMPLES)


@pytest.mark.parametrize("name", P.MESSAGES)
def test_messages_built_by_the_code_validate_against_their_schema(name):
    s = schema(name)
    jsonschema.Draft202012Validator.check_schema(s)
    assert "v" in s["required"] and s["properties"]["v"] == {"const": P.PROTOCOL_VERSION, **{
        k: v for k, v in s["properties"]["v"].items() if k != "const"}}
    jsonschema.validate(P.decode(P.encode(EXAMPLES[name])), s)


def test_served_messages_validate_against_their_schemas(served):
    from .service_helpers import RawClient

    with RawClient(served.endpoint) as raw:
        (cat,) = raw.catalogs().values()
        jsonschema.validate(cat, schema("catalog_reply"))
        opened = raw.open(served.instance, "hypersonic-halfdiamond", fc_variance=True)
        jsonschema.validate(opened, schema("open_reply"))
        jsonschema.validate(raw.step(opened, P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0])), schema("step_reply"))
        jsonschema.validate(raw.step(opened, P.step_request(9, 0.0, [8.0], [1.0, 0.0, 0.0])), schema("error_reply"))
        jsonschema.validate(raw.ctl(served.instance, "reset", P.session_request(opened["session"])), schema("reset_reply"))
        jsonschema.validate(raw.ctl(served.instance, "close", P.session_request(opened["session"])), schema("close_reply"))


def test_error_code_enum_of_the_schema_is_the_service_side_codes():
    service_codes = {c for c, (where, _) in P.ERROR_CODES.items() if where == "service"}
    assert set(schema("error_reply")["properties"]["error"]["enum"]) == service_codes
    assert set(schema("event")["properties"]["reason"]["enum"]) == set(P.CLOSE_REASONS)


def test_every_error_code_is_documented_and_has_a_typed_exception():
    doc = (ROOT / "docs" / "protocol.md").read_text()
    assert {c.value for c in P.ErrorCode} == set(P.ERROR_CODES)
    for code in P.ERROR_CODES:
        assert f"| `{code}` |" in doc, code
        exc = errors.error_from_reply(P.error_reply(code, "m", expected_seq=3))
        assert isinstance(exc, errors.AeroromError) and exc.code == code and exc.details["expected_seq"] == 3
        assert code in str(exc)
    assert isinstance(errors.error_from_reply(P.error_reply("out_of_box", "m", inputs=["mach"])), ValueError)


def test_no_nan_sneaks_into_a_catalog_entry():
    assert P.finite_or_none(float("nan")) is None and P.finite_or_none(2.0) == 2.0 and not math.isnan(P.finite_or_none(0.0))


@pytest.mark.parametrize("value", ["abc\n", "abc\r\n", "a" * 65, "", "a*", "a$*"])
def test_ids_and_prefixes_with_a_trailing_newline_or_wildcards_are_refused(value):
    """``$`` in a regex also matches before a final newline: a peer's id "abc\\n" must not pass as "abc"."""
    with pytest.raises(ValueError):
        P.check_id("client", value)
    if value.strip("\r\n") != value or "*" in value:
        with pytest.raises(ValueError):
            P.check_prefix(value)
