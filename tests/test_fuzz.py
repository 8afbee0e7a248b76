"""Fuzzing (short form, part of ``make test``): decoders, the session logic, the ROM loader, the service over Zenoh.

Property-based (hypothesis) with bounded example counts and no deadline
assertions; the Zenoh run is bounded by its message count. The long run is
``python -m tools.fuzz --messages 100000`` (docs/reliability.md).
"""

from __future__ import annotations

import io
import zipfile

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aerorom_client import protocol as P
from aerorom_client.errors import error_from_reply, AeroromError

SERVICE_CODES = {c for c, (where, _) in P.ERROR_CODES.items() if where == "service"}
FUZZ = settings(max_examples=400, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)

# any msgpack value (including ExtType and bins), nested a little
leaves = (st.none() | st.booleans() | st.integers(-2**63, 2**64 - 1) | st.floats(allow_nan=True, allow_infinity=True)
          | st.text(max_size=20) | st.binary(max_size=20)
          | st.builds(msgpack.ExtType, st.integers(0, 127), st.binary(max_size=8)))
values = st.recursive(leaves, lambda ch: st.lists(ch, max_size=5) | st.dictionaries(st.text(max_size=8), ch, max_size=5),
                      max_leaves=20)
FIELDS = ["v", "seq", "t", "conditions", "q", "rom", "client", "options", "session", "steps"]
maps = st.dictionaries(st.sampled_from(FIELDS) | st.text(max_size=6), values, max_size=7)
versioned = maps.map(lambda m: {**m, "v": 1})


def _pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def _refused_with_a_code(fn, *args):
    try:
        fn(*args)
    except P.ProtocolError as e:
        assert e.code in SERVICE_CODES, e.code
        assert isinstance(e.message, str) and e.message
        reply = e.reply()
        assert P.decode(P.encode(reply))["error"] == e.code  # the error reply itself is valid msgpack
        assert isinstance(error_from_reply(reply), AeroromError)


# -- decoders -----------------------------------------------------------------------------------
@FUZZ
@given(st.binary(max_size=300))
def test_decode_of_any_bytes_returns_a_map_or_a_documented_error(data):
    _refused_with_a_code(P.decode, data)


@FUZZ
@given(values | maps | versioned)
def test_decode_of_any_msgpack_value(obj):
    _refused_with_a_code(P.decode, _pack(obj))


@FUZZ
@given(versioned, st.sampled_from([P.parse_step_request, P.parse_open_request, P.parse_session_request,
                                    P.parse_batch_request]))
def test_every_parser_refuses_any_map_with_a_documented_code_or_parses_it(msg, parse):
    try:
        out = parse(msg)
    except P.ProtocolError as e:
        assert e.code in SERVICE_CODES
        return
    if parse is P.parse_step_request:  # what it accepted is well typed
        seq, t, c, q = out
        assert type(seq) is int and seq >= 1 and type(t) in (int, float)
        assert all(type(x) in (int, float) for x in [*c, *q])


@FUZZ
@given(st.integers(1, 2**40), st.floats(), st.lists(st.floats(), max_size=4), st.lists(st.floats(), max_size=8),
       st.data())
def test_a_truncated_or_bit_flipped_step_request_never_escapes_the_error_codes(seq, t, c, q, data):
    raw = P.encode(P.step_request(seq, t, c, q))
    cut = data.draw(st.integers(0, len(raw)))
    flip = data.draw(st.integers(0, len(raw) - 1))
    bad = bytearray(raw)
    bad[flip] ^= data.draw(st.integers(1, 255))
    for payload in (raw[:cut], bytes(bad)):
        try:
            P.parse_step_request(P.decode(payload))
        except P.ProtocolError as e:
            assert e.code in SERVICE_CODES


def test_an_open_request_with_resume_validates_against_its_schema_and_a_bad_id_is_refused():
    import json

    from tests.conftest import ROOT

    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((ROOT / "schemas" / "open_request.schema.json").read_text())
    msg = P.open_request("rom", "client-1", {}, resume="abc123")
    jsonschema.validate(P.decode(P.encode(msg)), schema)
    assert P.parse_resume(msg) == "abc123" and P.parse_resume(P.open_request("rom", "c")) is None
    for bad in ("../x", "", 7, "x" * 65):
        with pytest.raises(P.ProtocolError) as e:
            P.parse_resume({**msg, "resume": bad})
        assert e.value.code == "bad_message"


def test_msgpack_bombs_are_refused_without_allocating():
    for bomb in (b"\x91" * 60000 + b"\x01", b"\xdd\xff\xff\xff\xff", b"\xdf\xff\xff\xff\xff",
                 b"\xdb\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff", b"\xc1"):
        with pytest.raises(P.ProtocolError) as e:
            P.decode(bomb)
        assert e.value.code in ("bad_message", "unsupported_version")
    with pytest.raises(P.ProtocolError, match="larger than the limit") as e:
        P.decode(b"\x00" * (P.MAX_MESSAGE_BYTES + 1))
    assert e.value.code == "too_large"


# -- the session logic, in process ---------------------------------------------------------------
@pytest.fixture(scope="module")
def entry(hypersonic_small):
    from aerorom_service.serve.registry import RomEntry

    rom = hypersonic_small[0]
    return RomEntry(id=rom.name, rom=rom, source="<test>")


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(st.lists(st.binary(max_size=120) | versioned.map(_pack), min_size=1, max_size=20))
def test_a_session_answers_any_payload_and_a_twin_session_is_unchanged_bit_for_bit(entry, payloads):
    from aerorom_service.serve.session import ServedSession

    opts = dict(P.OPEN_OPTIONS)
    victim, twin, alone = (ServedSession(s, "c", entry, opts) for s in ("victim", "twin", "alone"))
    rom = entry.rom
    lo = [rom.box()[n][0] for n in rom.modes]
    good = [P.encode(P.step_request(k + 1, 0.0, [7.0], [x * (k + 1) / 10 for x in lo])) for k in range(3)]
    replies_twin, replies_alone = [], []
    for k, payload in enumerate(payloads):
        reply = P.decode(victim.handle_step(payload), 1 << 30)
        assert reply.get("error", "ok") in SERVICE_CODES | {"ok"}
        assert reply.get("error") != "internal"
        if k < len(good):
            replies_twin.append(twin.handle_step(good[k]))
    for g in good[: len(replies_twin)]:
        replies_alone.append(alone.handle_step(g))
    for a, b in zip(replies_twin, replies_alone):  # every field but the measured compute_us, bit for bit
        da, db = P.decode(a), P.decode(b)
        da.pop("compute_us", None), db.pop("compute_us", None)
        assert msgpack.packb(da) == msgpack.packb(db)


# -- the ROM-file loader ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def rom_file_bytes(riccati):
    from aerorom_service.rom.file import rom_bytes

    return rom_bytes(riccati[0])


@settings(max_examples=150, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(st.data())
def test_a_mangled_rom_file_is_refused_with_a_rom_error_or_loads_identically(rom_file_bytes, data):
    from aerorom_service.rom.file import rom_from_bytes
    from aerorom_service.rom.model import RomError

    raw = bytearray(rom_file_bytes)
    how = data.draw(st.sampled_from(["flip", "cut", "splice", "zero"]))
    if how == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            raw[data.draw(st.integers(0, len(raw) - 1))] ^= data.draw(st.integers(1, 255))
    elif how == "cut":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif how == "splice":
        at = data.draw(st.integers(0, len(raw)))
        raw[at:at] = data.draw(st.binary(min_size=1, max_size=64))
    else:
        at = data.draw(st.integers(0, len(raw) - 1))
        n = data.draw(st.integers(1, 512))
        raw[at: at + n] = bytes(len(raw[at: at + n]))
    try:
        rom = rom_from_bytes(bytes(raw), "<fuzz>")
    except RomError as e:
        assert str(e)
        return
    from aerorom_service.rom.file import content_hash

    assert rom.content_hash == content_hash(rom)  # a file that loads is self-consistent


def test_a_corrupt_manifest_stream_is_a_rom_error(rom_file_bytes):
    from aerorom_service.rom.file import rom_from_bytes
    from aerorom_service.rom.model import RomError

    raw = bytearray(rom_file_bytes)
    raw[43] = 0  # inside manifest.json's deflate stream (the first entry, after its 43-byte local header+name)
    with pytest.raises(RomError):
        rom_from_bytes(bytes(raw), "<corrupt>")


def test_the_service_refuses_a_rom_file_with_a_corrupt_manifest_stream_with_a_rom_error(rom_file_bytes, tmp_path):
    from aerorom_service.rom.model import RomError
    from aerorom_service.serve.registry import Registry

    raw = bytearray(rom_file_bytes)
    raw[43] = 0
    path = tmp_path / "corrupt.arom"
    path.write_bytes(bytes(raw))
    with pytest.raises(RomError, match="corrupt.arom"):
        Registry.load([str(path)])


@pytest.mark.filterwarnings("ignore::UserWarning")  # zipfile: duplicate names are part of the point
@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
@given(st.dictionaries(st.text(max_size=12), values, max_size=8),
       st.lists(st.text(st.characters(blacklist_characters="\x00"), max_size=10), max_size=3))  # zipfile cannot write NUL names
def test_a_crafted_zip_with_any_manifest_is_refused_with_a_rom_error(manifest, names):
    import json

    from aerorom_service.rom.file import rom_from_bytes
    from aerorom_service.rom.model import RomError

    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        try:
            zf.writestr("manifest.json", json.dumps({"format": "aerorom-rom", **manifest}, default=repr))
        except (TypeError, ValueError):
            zf.writestr("manifest.json", "{}")
        for n in names:
            zf.writestr(n or "x", b"\x93NUMPY")
    with pytest.raises(RomError):
        rom_from_bytes(buf.getvalue(), "<crafted>")


# -- the service over Zenoh (a short run of the long fuzzer) --------------------------------------------
@pytest.mark.slow
def test_the_service_answers_3000_hostile_messages_with_documented_codes_and_the_reference_is_exact(
        served_rom_file, tmp_path):
    from tools.fuzz import run

    report = run(served_rom_file, 3000, seed=3, log_path=tmp_path / "service.log")
    d = report.as_dict()
    assert d["mismatches"] == 0, d["first_mismatches"]
    assert d["unanswered"] == 0
    assert d["service_alive"] and d["tracebacks_in_service_log"] == 0
    assert d["reference_steps"] > 0 and d["reference_bit_equal"] is True
    assert "internal" not in d["answers"]
    assert {"bad_message", "unsupported_version", "too_large", "seq_gap", "bad_input", "unknown_session",
            "unknown_op"} <= set(d["answers"])


@pytest.mark.slow
def test_the_service_drops_hostile_keys_floods_and_oversized_puts_and_stays_exact(served_rom_file, tmp_path):
    """Half the messages hostile-peer cases (issue 18): wildcard and ``$*`` keys in every key position, ctl
    floods, puts past Zenoh's receive limit, session floods with and without a liveliness token."""
    from tools.fuzz import run

    report = run(served_rom_file, 300, seed=5, hostile_fraction=0.5, log_path=tmp_path / "service.log")
    d = report.as_dict()
    assert d["mismatches"] == 0, d["first_mismatches"]
    assert d["unanswered"] == 0
    assert d["service_alive"] and d["tracebacks_in_service_log"] == 0
    assert d["reference_steps"] > 0 and d["reference_bit_equal"] is True
    assert {"hostile_put_key", "hostile_query_key", "hostile_ctl_flood", "hostile_oversized_put",
            "hostile_session_flood_token", "hostile_session_flood_tokenless"} <= set(d["kinds"])
    assert d["answers"]["dropped"] == sum(n for k, n in d["kinds"].items() if k.startswith("hostile_"))
