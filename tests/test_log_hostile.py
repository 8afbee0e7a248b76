"""Hostile and damaged MCAP logs: an undecodable message, chunk bombs, a damaged chunk, lost framing, a cut.

``replay --verify`` and ``recover`` name every bad part (channel, log time, a
reason that is never empty), go on with the rest, and exit non-zero when
anything was bad or is missing. The chunk bombs run the CLI in a subprocess
under RLIMIT_AS (1 GiB) and a timeout, so a regression cannot eat the machine.
Every wait is bounded; nothing asserts a timing.
"""

from __future__ import annotations

import os
import random
import resource
import struct
import subprocess
import sys

import pytest
from aerorom_service.telemetry.mcap_recorder import McapRecorder
from aerorom_service.telemetry.reader import LogError, iter_records, read_log
from aerorom_service.telemetry.recover import recover
from aerorom_service.telemetry.replay import verify
from tools.synthetic import drive

from .conftest import ROOT

SESSIONS = (
    {"sid": "a", "options": {"variant": "corrected", "blend": "1"}, "n": 120, "reset_at": 60},
    {"sid": "b", "options": {"variant": "corrected", "blend": "2"}, "n": 80},
)
STEPS = 120 + 80
GiB = 1 << 30
OP_CHUNK, OP_FOOTER = 0x06, 0x02


def aerorom(*args, timeout: float = 120) -> subprocess.CompletedProcess:
    """The CLI in a subprocess with at most 1 GiB of address space."""

    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (GiB, GiB))

    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "RERUN_ANALYTICS": "0"}
    return subprocess.run([sys.executable, "-m", "aerorom_service.cli", *map(str, args)], check=False,
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT, preexec_fn=limit, env=env)


@pytest.fixture(scope="module")
def legacy_logs(hypersonic_small, tmp_path_factory):
    """One small two-session log per encoding, recorded in-process as the service does.

    In the legacy layout (``/sessions/{sid}/...`` topics, which these tests corrupt by name); the named
    layout's damaged messages: tests/test_telemetry_foxglove.py."""
    d = tmp_path_factory.mktemp("hostile")
    out = {}
    for enc in ("msgpack", "json"):
        rec = McapRecorder(path=d / f"run-{enc}.mcap", encoding=enc, layout="legacy")
        drive(rec, hypersonic_small[0], SESSIONS)
        rec.close()
        assert verify(rec.path).ok
        out[enc] = rec.path
    return out


def top_records(data: bytes) -> list[tuple[int, int, int]]:
    """``(offset, opcode, length)`` of the top-level records of an intact MCAP file."""
    out, o = [], 8
    while o + 9 <= len(data):
        op, ln = struct.unpack_from("<BQ", data, o)
        out.append((o, op, ln))
        o += 9 + ln
        if op == OP_FOOTER:
            break
    return out


def chunks(data: bytes) -> list[tuple[int, int]]:
    return [(o, ln) for o, op, ln in top_records(data) if op == OP_CHUNK]


def messages(path) -> list[tuple[str, int, int, bytes]]:
    """``(topic, sequence, log_time, data)`` of every message, read with the mcap library."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(ch.topic, m.sequence, m.log_time, m.data) for _, ch, m in make_reader(f).iter_messages()]


def rewrite(src, dst, change) -> None:
    """Copy an intact log record by record (mcap library), ``change(topic, message) -> new data or None``."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.stream_reader import StreamReader
    from mcap.writer import Writer

    with open(src, "rb") as f, open(dst, "wb") as g:
        w = Writer(g, chunk_size=64 << 10)
        schemas, chans, topics = {}, {}, {}
        for r in StreamReader(f).records:
            if isinstance(r, Header):
                w.start(profile=r.profile, library=r.library)
            elif isinstance(r, Schema):
                schemas[r.id] = w.register_schema(r.name, r.encoding, r.data)
            elif isinstance(r, Channel):
                chans[r.id] = w.register_channel(r.topic, r.message_encoding, schemas.get(r.schema_id, 0),
                                                 dict(r.metadata))
                topics[r.id] = r.topic
            elif isinstance(r, Message):
                data = change(topics[r.channel_id], r)
                w.add_message(chans[r.channel_id], log_time=r.log_time, data=r.data if data is None else data,
                              publish_time=r.publish_time, sequence=r.sequence)
            elif isinstance(r, Attachment):
                w.add_attachment(create_time=r.create_time, log_time=r.log_time, name=r.name,
                                 media_type=r.media_type, data=r.data)
            elif isinstance(r, Metadata):
                w.add_metadata(r.name, dict(r.metadata))
        w.finish()


def corrupt(src, dst, targets: dict[tuple[str, int], bytes]) -> dict[tuple[str, int], int]:
    """``rewrite`` with the messages ``(topic, sequence)`` replaced; returns their log times."""
    times = {}

    def change(topic, m):
        key = (topic, m.sequence)
        if key in targets:
            times[key] = m.log_time
            return targets[key]
        return None

    rewrite(src, dst, change)
    assert times.keys() == targets.keys()
    return times


# -- an undecodable message ----------------------------------------------------------------------
@pytest.mark.parametrize("enc, garbage", [("msgpack", b"\xc1"), ("json", b"{not json")])
def test_an_undecodable_message_is_named_and_everything_else_verifies(legacy_logs, tmp_path, enc, garbage):
    bad = tmp_path / f"bad-{enc}.mcap"
    # msgpack 0xc1 is the byte whose error (FormatError) has an empty message: the reason must not be
    times = corrupt(legacy_logs[enc], bad, {("/sessions/b/outputs", 10): garbage})
    t = times[("/sessions/b/outputs", 10)]

    p = aerorom("replay", bad, "--verify")
    assert p.returncode == 1, p.stdout + p.stderr
    out = p.stdout
    line = next(x for x in out.splitlines() if "/sessions/b/outputs" in x and "byte(s)" in x)
    assert str(t) in line and "sequence 10" in line and "cannot be decoded" in line
    assert "()" not in line and "Error: " in line  # a real reason, never empty
    assert next(x for x in out.splitlines() if x.startswith("session a (")).endswith(": bit-identical")
    assert "1 unreadable message(s)" in out.splitlines()[-1] and out.splitlines()[-1].startswith("FAILED")

    report = verify(bad)
    assert not report.ok and len(report.bad) == 1 and report.bad[0].topic == "/sessions/b/outputs"
    a, b = (next(s for s in report.sessions if s.sid == sid) for sid in "ab")
    assert a.ok and a.identical == 120  # the other session: every step
    # the damaged exchange is re-run (its corrections compared), so every later step still verifies
    assert b.unverified == 1 and b.n_mismatches == 0 and b.identical == b.steps == 79

    fixed = tmp_path / f"fixed-{enc}.mcap"
    rep = recover(bad, fixed)
    assert [x.topic for x in rep.undecodable] == ["/sessions/b/outputs"] and "log time" in rep.summary()
    assert len(messages(fixed)) == len(messages(bad))  # kept verbatim: the evidence stays
    assert aerorom("replay", fixed, "--verify").returncode == 1


def test_an_unreadable_request_leaves_its_session_unverifiable_only_until_the_next_reset(legacy_logs, tmp_path):
    bad = tmp_path / "bad-request.mcap"
    corrupt(legacy_logs["msgpack"], bad, {("/sessions/a/inputs", 20): b"\x92\x01"})  # msgpack cut short
    report = verify(bad)
    assert not report.ok and "incomplete input" in str(report.bad[0])
    a = next(s for s in report.sessions if s.sid == "a")
    # seq 1..19 verify; seq 20 cannot be re-run and 21..60 not after it; after the reset at 60 all verify
    assert a.identical == 19 + 60 and a.unverified == 41 and a.n_mismatches == 0
    assert next(s for s in report.sessions if s.sid == "b").ok


def test_an_unreadable_open_event_is_named_and_its_session_reported_not_verifiable(legacy_logs, tmp_path):
    bad = tmp_path / "bad-event.mcap"
    corrupt(legacy_logs["msgpack"], bad, {("/sessions/b/events", 0): b"\xff\xff"})  # b's open and close events
    report = verify(bad)
    assert not report.ok and report.bad and all(x.topic == "/sessions/b/events" and x.reason for x in report.bad)
    a, b = (next(s for s in report.sessions if s.sid == sid) for sid in "ab")
    assert a.ok and "its first event (its open, with the ROM and options) is unreadable" in b.problem


# -- chunk bombs ------------------------------------------------------------------------------------
def _zeros_zstd(n: int) -> bytes:
    import io

    import zstandard

    buf = io.BytesIO()
    w = zstandard.ZstdCompressor(level=3).stream_writer(buf, closefd=False)
    block = bytes(1 << 20)
    for _ in range(n >> 20):
        w.write(block)
    w.flush(zstandard.FLUSH_FRAME)
    return buf.getvalue()


def _zeros_lz4(n: int) -> bytes:
    import lz4.frame

    c = lz4.frame.LZ4FrameCompressor()
    parts = [c.begin()]
    block = bytes(1 << 20)
    parts += [c.compress(block) for _ in range(n >> 20)]
    parts.append(c.flush())
    return b"".join(parts)


def chunk_record(compression: str, data: bytes, declared: int, crc: int = 0) -> bytes:
    comp = compression.encode()
    body = struct.pack("<QQQI", 0, 0, declared, crc) + struct.pack("<I", len(comp)) + comp \
        + struct.pack("<Q", len(data)) + data
    return struct.pack("<BQ", OP_CHUNK, len(body)) + body


@pytest.mark.parametrize("kind", ["declares-1GiB", "declares-64KiB-zstd", "declares-64KiB-lz4"])
def test_a_chunk_bomb_is_refused_with_a_reason_and_recover_keeps_every_message_after_it(legacy_logs, tmp_path, kind):
    src = legacy_logs["msgpack"]
    data = src.read_bytes()
    at = chunks(data)[2][0]  # before the third chunk: session records on both sides
    if kind == "declares-1GiB":
        bomb = chunk_record("zstd", _zeros_zstd(GiB), GiB)
        why = "over the 64.0 MiB a chunk may have"
    elif kind == "declares-64KiB-zstd":
        bomb = chunk_record("zstd", _zeros_zstd(GiB), 64 << 10)
        why = "decompresses to more than the 65536 bytes it declares"
    else:
        bomb = chunk_record("lz4", _zeros_lz4(GiB), 64 << 10)
        why = "decompresses to more than the 65536 bytes it declares"
    path = tmp_path / f"bomb-{kind}.mcap"
    path.write_bytes(data[:at] + bomb + data[at:])

    p = aerorom("replay", path, "--verify", timeout=120)
    assert p.returncode == 1, p.stdout + p.stderr
    assert f"byte {at}: chunk of {len(bomb)} bytes" in p.stdout and why in p.stdout
    assert f"{STEPS}/{STEPS} step(s) in 2 session(s) bit-identical" in p.stdout  # nothing else lost

    fixed = tmp_path / f"fixed-{kind}.mcap"
    p = aerorom("recover", path, "-o", fixed, timeout=120)
    assert p.returncode == 0, p.stdout + p.stderr
    assert "1 unreadable part(s) dropped" in p.stdout and why in p.stdout
    assert messages(fixed) == messages(src)  # every valid message, before and after the bomb
    p = aerorom("replay", fixed, "--verify", timeout=120)
    assert p.returncode == 0 and "written by aerorom recover" in p.stdout, p.stdout + p.stderr


# -- a damaged chunk, lost framing --------------------------------------------------------------------
def test_a_damaged_chunk_is_skipped_and_recover_keeps_every_message_after_it(legacy_logs, tmp_path):
    src = legacy_logs["msgpack"]
    data = bytearray(src.read_bytes())
    off, ln = chunks(bytes(data))[2]
    _, end_time = struct.unpack_from("<QQ", data, off + 9)
    data[off + 9 + ln // 2] ^= 0xFF  # inside its compressed records
    path = tmp_path / "damaged.mcap"
    path.write_bytes(bytes(data))

    report = verify(path)
    assert not report.ok and [(b.kind, b.offset) for b in report.bad] == [("chunk", off)]
    p = aerorom("replay", path, "--verify")
    assert p.returncode == 1 and f"byte {off}: chunk of {9 + ln} bytes" in p.stdout
    assert "cannot be re-run until its next reset" in p.stdout  # the steps the chunk held are a gap

    fixed = tmp_path / "fixed.mcap"
    rep = recover(path, fixed)
    assert [b.offset for b in rep.dropped] == [off] and rep.dropped[0].reason
    kept = set(messages(fixed))
    after = [m for m in messages(src) if m[2] > end_time]
    assert after and all(m in kept for m in after)  # every message after the damaged chunk


def test_lost_framing_resumes_at_the_next_readable_record(legacy_logs, tmp_path):
    src = legacy_logs["msgpack"]
    data = bytearray(src.read_bytes())
    off, _ = chunks(bytes(data))[2]
    data[off + 5] ^= 0x40  # the chunk's length: now far past the end of the file
    path = tmp_path / "framing.mcap"
    path.write_bytes(bytes(data))
    lg = read_log(path)
    assert not lg.truncated and [(b.kind, b.offset) for b in lg.bad] == [("bytes", off)]
    assert "reading resumed at the next readable record" in lg.bad[0].reason
    nxt = chunks(src.read_bytes())[3][0]
    assert f"byte {nxt}" in lg.bad[0].reason
    kept = set(messages(recover(path, tmp_path / "fixed.mcap").output))
    assert all(m in kept for m in messages(src) if m[2] >= struct.unpack_from("<Q", data, nxt + 9)[0])


# -- a cut ------------------------------------------------------------------------------------------
def test_a_log_cut_at_60_percent_fails_verify_naming_what_is_missing_unless_allowed(legacy_logs, tmp_path):
    data = legacy_logs["msgpack"].read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    p = aerorom("replay", cut, "--verify")
    assert p.returncode == 1, p.stdout + p.stderr
    out = p.stdout
    assert "TRUNCATED" in out and "no summary or footer" in out
    assert "session a: not closed" in out and "session b: not closed" in out and "its last recorded step is seq" in out
    assert f"of its {int(len(data) * 0.6)} bytes" in out
    assert "--allow-truncated" in out.splitlines()[-1]
    p = aerorom("replay", cut, "--verify", "--allow-truncated")
    assert p.returncode == 0 and p.stdout.splitlines()[-1].startswith("OK"), p.stdout + p.stderr
    assert "not closed" in p.stdout  # still said
    assert aerorom("replay", cut, "--allow-truncated").returncode == 2  # it qualifies --verify only


# -- unusable files: one line, exit 2 -------------------------------------------------------------------
def test_unusable_files_are_one_line_errors(legacy_logs, tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(os.urandom(4096))
    magic_junk = tmp_path / "magic.mcap"
    magic_junk.write_bytes(b"\x89MCAP0\r\n" + os.urandom(4096))
    dangling = tmp_path / "dangling.mcap"
    dangling.symlink_to(tmp_path / "nowhere.mcap")
    for f in (empty, junk, magic_junk, dangling):
        for args in (("replay", f, "--verify"), ("recover", f, "-o", tmp_path / "out.mcap")):
            p = aerorom(*args)
            assert p.returncode == 2, (args, p.stdout, p.stderr)
            assert len(p.stderr.strip().splitlines()) == 1 and "error: " in p.stderr and "Traceback" not in p.stderr
    blocked = tmp_path / "file"
    blocked.write_text("x")
    p = aerorom("recover", legacy_logs["msgpack"], "-o", blocked / "sub" / "out.mcap")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1, p.stderr


# -- random damage: never a crash ------------------------------------------------------------------------
def test_random_damage_is_read_or_refused_never_a_crash(legacy_logs, tmp_path):
    data = legacy_logs["json"].read_bytes()
    rng = random.Random(18)
    for i in range(40):
        b = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(8, len(b))] = rng.randrange(256)
        if i % 4 == 0:
            b = b[: rng.randrange(9, len(b))]
        path = tmp_path / f"fuzz-{i}.mcap"
        path.write_bytes(bytes(b))
        try:
            lg = read_log(path)
        except LogError as e:
            assert str(e)
            continue
        assert all(x.reason for x in lg.bad)
        report = verify(lg)
        assert report.summary()
        status: dict = {}
        list(iter_records(path, status))
        assert all(x.reason for x in status["bad"])
