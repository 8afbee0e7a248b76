"""The MCAP recorder: a complete, schema-described, self-contained log that never loses a step and survives kill -9.

Every wait is bounded; nothing asserts a timing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import msgpack
import numpy as np
import pytest

from aerorom_service.telemetry import channels as C
from aerorom_service.telemetry.mcap_recorder import McapRecorder
from aerorom_service.telemetry.reader import read_log
from aerorom_service.telemetry.recover import recover
from aerorom_service.telemetry.replay import verify
from tools.synthetic import drive

from .conftest import ROOT

SESSIONS = (
    {"sid": "s-corrected", "options": {"variant": "corrected", "blend": "1"}, "n": 120, "reset_at": 70},
    {"sid": "s-nearest", "options": {"variant": "corrected", "blend": "2", "fc_variance": True}, "n": 80},
    {"sid": "s-error", "options": {"variant": "linear", "out_of_box": "error"}, "n": 90, "bad_at": 10},
)


def record(path, rom, encoding="msgpack", sessions=SESSIONS, layout="legacy", **kw):
    """These tests hold the legacy layout (format 1, still written on request and read); the named layout
    (the default) has the same checks in tests/test_telemetry_foxglove.py."""
    rec = McapRecorder(path=path, encoding=encoding, layout=layout,
                       service={"instance": "test", "config": {"listen": ["x"]}}, **kw)
    runs = drive(rec, rom, sessions)
    rec.close()
    return rec, runs


@pytest.fixture(scope="module")
def logs(hypersonic_small, tmp_path_factory):
    """The same multi-session run recorded with both encodings."""
    rom = hypersonic_small[0]
    d = tmp_path_factory.mktemp("mcap")
    out = {}
    for enc in C.ENCODINGS:
        rec, runs = record(d / f"run-{enc}.mcap", rom, enc)
        out[enc] = (rec.path, runs)
    return out


def test_log_is_an_indexed_mcap_with_schemas_metadata_and_the_rom_attached(logs, hypersonic_small):
    from mcap.reader import make_reader

    from aerorom_service.rom.file import rom_from_bytes

    rom = hypersonic_small[0]
    path, runs = logs["msgpack"]
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {ch.topic for ch in summary.channels.values()}
        for r in runs:
            for kind in ("inputs", "outputs", "corrections", "events"):
                assert C.session_topic(r.sid, kind) in topics
        assert C.session_topic("s-error", "errors") in topics and C.SERVICE_TOPIC in topics
        for ch in summary.channels.values():
            schema = summary.schemas[ch.schema_id]
            assert schema.encoding == "jsonschema" and ch.message_encoding == "msgpack"
            kind = C.parse_topic(ch.topic)[1]
            assert json.loads(schema.data) == json.loads((ROOT / "schemas" / C.SCHEMA_FILES[kind]).read_text())
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["aerorom"]["format"] == "aerorom-telemetry"
        assert meta["aerorom"]["service_version"] and json.loads(meta["aerorom"]["config"]) == {"listen": ["x"]}
        assert meta["aerorom.rom"]["content_hash"] == rom.content_hash
        atts = list(reader.iter_attachments())
    assert [a.name for a in atts] == [C.attachment_name(rom.content_hash)]
    assert rom_from_bytes(atts[0].data).content_hash == rom.content_hash


def test_every_message_validates_against_its_channel_schema_in_both_encodings(logs):
    jsonschema = pytest.importorskip("jsonschema")
    from mcap.reader import make_reader

    for enc, (path, _) in logs.items():
        decode = C.decoder(enc)
        with open(path, "rb") as f:
            reader = make_reader(f)
            schemas = {}
            n = 0
            for schema, channel, message in reader.iter_messages(log_time_order=False):
                v = schemas.get(schema.id) or schemas.setdefault(
                    schema.id, jsonschema.Draft202012Validator(json.loads(schema.data)))
                value = decode(message.data)
                if enc == "json" and channel.topic.endswith("/inputs") and isinstance(value["q"][0], float) \
                        and value["q"][0] != value["q"][0]:
                    continue  # the NaN a client sent: JSON spells it "NaN" (docs/telemetry.md)
                v.validate(value)
                n += 1
        assert n > 500


def test_wire_bytes_are_recorded_verbatim(logs):
    path, runs = logs["msgpack"]
    lg = read_log(path)
    for r in runs:
        xs = [x for kind, x in lg.sessions[r.sid].records if kind == "exchange"]
        assert [x.request_bytes for x in xs] == r.requests
        assert [x.reply_bytes for x in xs] == r.replies


def test_the_recorded_values_are_the_evaluators_and_verify_passes_in_both_encodings(logs):
    for enc, (path, runs) in logs.items():
        lg = read_log(path)
        for r in runs:
            steps = lg.sessions[r.sid].steps
            assert len(steps) == len(r.applied)
            for x, res in zip(steps, r.applied):
                got = x.step_result()
                for f in ("outputs", "fc", "y_conv", "y_lin", "y_corr", "q0", "weights"):
                    assert getattr(got, f).tobytes() == getattr(res, f).tobytes(), (enc, r.sid, f)
        report = verify(lg)
        assert report.ok, report.summary()
        assert report.steps == sum(len(r.applied) for r in runs)
        by = {s.sid: s for s in report.sessions}
        refused = [run for run in runs if run.sid == "s-error"][0].results.count(None)
        assert refused == 3 and by["s-error"].refused == refused  # Mach and q1 out of the box, a NaN: refused offline too


def test_events_record_open_reset_close_and_out_of_box_changes(logs):
    lg = read_log(logs["msgpack"][0])
    s = lg.sessions["s-corrected"]
    kinds = [x["kind"] for k, x in s.records if k == "event"]
    assert kinds.count("reset") == 1 and kinds[-1] == "close"
    assert "out_of_box" in kinds
    assert s.info["options"] == {"variant": "corrected", "blend": "1", "out_of_box": "clamp", "fc_variance": False}
    assert s.info["content_hash"] in lg.roms
    errors = [x for k, x in lg.sessions["s-error"].records if k == "event" and x["kind"] == "error"]
    assert {e["detail"]["code"] for e in errors} == {"out_of_box", "bad_input"}


def test_a_changed_output_is_reported_with_its_seq_and_field(hypersonic_small, tmp_path):
    """A recorder whose replies were tampered with: verify names the step and the field."""
    rom = hypersonic_small[0]

    class Tamper:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def step(self, sid, request, reply, t, seq, result):
            if result is not None and seq == 5:
                msg = msgpack.unpackb(reply)
                msg["outputs"][1] = np.nextafter(msg["outputs"][1], np.inf)
                reply = msgpack.packb(msg)
            self.inner.step(sid, request, reply, t, seq, result)

    rec = McapRecorder(path=tmp_path / "tampered.mcap")
    drive(Tamper(rec), rom, [{"sid": "s", "options": {}, "n": 20}])
    rec.close()
    report = verify(rec.path)
    assert not report.ok
    (m,) = report.sessions[0].mismatches
    assert (m.seq, m.field, m.index) == (5, "outputs", 1)
    assert "seq 5: outputs[1]" in report.summary()


class GatedFile:
    """A file whose writes wait while ``gate`` is clear: a disk that has stopped."""

    def __init__(self, path, gate: threading.Event):
        self._f = open(path, "wb")
        self.gate = gate
        self.writes = 0

    def write(self, data):
        assert self.gate.wait(30), "test gate never opened"
        self.writes += 1
        return self._f.write(data)

    def __getattr__(self, name):
        return getattr(self._f, name)


def _wait(predicate, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout} s")
        time.sleep(0.005)


def test_a_stuck_disk_blocks_the_step_path_once_the_queue_is_full_and_loses_no_step(hypersonic_small, tmp_path):
    rom = hypersonic_small[0]
    gate = threading.Event()
    gate.set()
    files = []

    def opener(p):
        files.append(GatedFile(p, gate))
        return files[-1]

    # tiny chunks: the writer writes (and so gets stuck) at once, whatever the machine's speed
    rec = McapRecorder(path=tmp_path / "slow.mcap", opener=opener, queue_size=8, flush_interval=0.01, chunk_size=256)
    gate.clear()  # the disk stops
    runs = []
    producer = threading.Thread(target=lambda: runs.extend(drive(rec, rom, [{"sid": "s", "options": {}, "n": 150}])))
    producer.start()
    _wait(lambda: rec.stats()["blocked"] >= 1, what="the producer waiting for room")
    assert producer.is_alive()  # the step path waits: it does not drop
    assert rec.stats()["steps_written"] < 150
    gate.set()  # the disk comes back
    producer.join(30)
    assert not producer.is_alive()
    rec.close()
    st = rec.stats()
    assert st["lost"] == 0 and st["steps_written"] == 150
    assert len(read_log(rec.path).sessions["s"].steps) == 150
    assert verify(rec.path).ok


def test_a_stuck_disk_does_not_stall_the_step_path_while_the_queue_has_room(hypersonic_small, tmp_path):
    rom = hypersonic_small[0]
    gate = threading.Event()
    gate.set()
    rec = McapRecorder(path=tmp_path / "slow.mcap", opener=lambda p: GatedFile(p, gate), queue_size=1000,
                       flush_interval=0.01, chunk_size=256)
    gate.clear()
    done = threading.Event()
    producer = threading.Thread(target=lambda: (drive(rec, rom, [{"sid": "s", "options": {}, "n": 150}]), done.set()))
    producer.start()
    assert done.wait(30), "the step path stalled although the queue had room"
    assert rec.stats()["blocked"] == 0
    gate.set()
    producer.join(10)
    rec.close()
    assert rec.stats()["steps_written"] == 150 and verify(rec.path).ok


def test_rotation_by_size_makes_self_describing_files_that_verify_together(hypersonic_small, tmp_path):
    from aerorom_service.rom.file import rom_bytes

    rom = hypersonic_small[0]
    limit = len(rom_bytes(rom)) + 48 * 1024  # each file embeds the ROM, then about 48 KiB of steps
    rec, runs = record(tmp_path / "rot.mcap", rom, max_bytes=limit, chunk_size=4096, flush_interval=0.01,
                       sessions=[{"sid": "long", "options": {}, "n": 400}])
    assert len(rec.files) >= 2
    for p in rec.files:  # each file on its own: metadata, the ROM, the session's open event
        lg = read_log(p)
        assert lg.info["format"] == "aerorom-telemetry" and rom.content_hash in lg.roms
        assert "long" in lg.sessions
    assert verify(rec.files).ok
    later = verify(rec.files[1])
    assert not later.ok and "give its earlier file(s) too" in later.summary()
    assert sum(len(read_log(p).sessions["long"].steps) for p in rec.files) == 400


def test_recover_turns_truncated_copies_into_valid_logs_that_verify(logs, tmp_path):
    from mcap.reader import make_reader

    path, _ = logs["msgpack"]
    data = path.read_bytes()
    full = read_log(path)
    total = sum(len(s.steps) for s in full.sessions.values())
    previous = -1
    for frac in (0.35, 0.6, 0.9):
        cut = tmp_path / f"cut-{frac}.mcap"
        cut.write_bytes(data[: int(len(data) * frac)])
        with pytest.raises(Exception):
            with open(cut, "rb") as f:
                make_reader(f).get_summary()  # the indexed reader needs the footer
        out = tmp_path / f"fixed-{frac}.mcap"
        report = recover(cut, out)
        assert report.truncated
        with open(out, "rb") as f:
            assert make_reader(f).get_summary().statistics.message_count == report.messages + 0
        lg = read_log(out)
        n = sum(len(s.steps) for s in lg.sessions.values())
        assert previous <= n <= total
        previous = n
        if lg.sessions:  # an early cut may end before the first session's records (the ROM attachment is large)
            assert verify(lg).ok
    assert not recover(path, tmp_path / "whole.mcap").truncated
    assert sum(len(s.steps) for s in read_log(tmp_path / "whole.mcap").sessions.values()) == total


CHILD = r"""
import sys
from aerorom_service.rom.file import load_rom
from aerorom_service.telemetry.mcap_recorder import McapRecorder
from tools.synthetic import drive

rom = load_rom(sys.argv[1])
rec = McapRecorder(path=sys.argv[2], flush_interval=0.05)

class Report:
    last = -1
    def __getattr__(self, name):
        return getattr(rec, name)
    def step(self, *a):
        rec.step(*a)
        d = rec.durable_steps
        if d != Report.last:
            Report.last = d
            print("durable", d, flush=True)

drive(Report(), rom, [{"sid": "victim", "options": {}, "n": 10**7}])
"""


def test_a_recording_killed_with_kill_9_recovers_every_step_it_had_flushed(hypersonic_small, tmp_path):
    from aerorom_service.rom.file import save_rom

    rom_path = tmp_path / "rom.arom"
    save_rom(hypersonic_small[0], rom_path)
    log_path = tmp_path / "victim.mcap"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(rom_path), str(log_path)], stdout=subprocess.PIPE,
                            text=True, cwd=ROOT, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    durable = 0
    try:
        deadline = time.monotonic() + 60
        for line in proc.stdout:
            if line.startswith("durable"):
                durable = int(line.split()[1])
                if durable >= 400:
                    break
            assert time.monotonic() < deadline, "the child recorded too slowly"
    finally:
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    assert proc.returncode == -signal.SIGKILL and durable >= 400
    lg = read_log(log_path)
    assert lg.truncated  # no footer: killed mid-file
    out = tmp_path / "recovered.mcap"
    recover(log_path, out)
    steps = read_log(out).sessions["victim"].steps
    # the bound: every step the recorder had reported flushed before the kill is there, in order
    assert len(steps) >= durable
    assert [x.seq for x in steps] == list(range(1, len(steps) + 1))
    assert verify(out).ok
