"""aerorom replay / recover: verify, CSV in the simulate layout, Rerun as if live, re-driving a service; json = msgpack.

Every wait is bounded; nothing asserts a timing.
"""

from __future__ import annotations

import argparse
import csv
import os
import re

import msgpack
import pytest

from aerorom_service.telemetry import channels as C
from aerorom_service.telemetry.cli import add_recover_parser, add_replay_parser
from aerorom_service.telemetry.mcap_recorder import McapRecorder
from aerorom_service.telemetry.reader import read_log
from aerorom_service.telemetry.replay import _Pacer, replay_rerun, replay_zenoh, verify
from aerorom_service.telemetry.rerun_stream import entity
from tools.synthetic import drive

from .conftest import ROOT

os.environ["RERUN_ANALYTICS"] = "0"

SESSIONS = (
    {"sid": "plain", "options": {"variant": "corrected", "blend": "1"}, "n": 100},
    {"sid": "strict", "options": {"variant": "corrected", "blend": "2", "out_of_box": "error"}, "n": 60},
    {"sid": "linear", "options": {"variant": "linear"}, "n": 50, "reset_at": 20},
)


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="aerorom")
    sub = p.add_subparsers(dest="command", required=True)
    add_replay_parser(sub)
    add_recover_parser(sub)
    return p


def run_cli(*argv) -> int:
    args = parser().parse_args([str(a) for a in argv])
    return args.func(args)


@pytest.fixture(scope="module")
def logs(hypersonic_small, tmp_path_factory):
    rom = hypersonic_small[0]
    d = tmp_path_factory.mktemp("replay")
    out = {}
    for enc in C.ENCODINGS:
        rec = McapRecorder(path=d / f"run-{enc}.mcap", encoding=enc)
        runs = drive(rec, rom, SESSIONS)
        rec.close()
        out[enc] = (rec.path, runs)
    return out


def test_verify_exits_0_on_an_intact_log_1_on_a_changed_one_2_on_a_bad_file(logs, hypersonic_small, tmp_path, capsys):
    path, _ = logs["msgpack"]
    assert run_cli("replay", path, "--verify") == 0
    assert "OK:" in capsys.readouterr().out

    class Tamper:
        def __init__(self, inner):
            self.inner = inner

        def __getattr__(self, name):
            return getattr(self.inner, name)

        def step(self, sid, request, reply, t, seq, result):
            if result is not None and seq == 3:
                msg = msgpack.unpackb(reply)
                msg["fc"][0] += 1e-12
                reply = msgpack.packb(msg)
            self.inner.step(sid, request, reply, t, seq, result)

    rec = McapRecorder(path=tmp_path / "changed.mcap")
    drive(Tamper(rec), hypersonic_small[0], [{"sid": "x", "options": {}, "n": 10}])
    rec.close()
    assert run_cli("replay", rec.path, "--verify") == 1
    assert "seq 3: fc[0]" in capsys.readouterr().out
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file")
    assert run_cli("replay", junk, "--verify") == 2
    assert run_cli("replay", tmp_path / "missing.mcap") == 2


def test_replay_without_an_action_describes_the_log(logs, capsys):
    assert run_cli("replay", logs["json"][0]) == 0
    out = capsys.readouterr().out
    assert "session plain" in out and "session linear" in out and "1 reset(s)" in out and "encoding json" in out


def test_json_and_msgpack_logs_replay_the_same(logs):
    a, b = read_log(logs["msgpack"][0]), read_log(logs["json"][0])
    assert a.sessions.keys() == b.sessions.keys()
    for sid in a.sessions:
        xa = [x for k, x in a.sessions[sid].records if k == "exchange"]
        xb = [x for k, x in b.sessions[sid].records if k == "exchange"]
        assert len(xa) == len(xb)
        for p, q in zip(xa, xb):
            assert (p.request, p.reply, p.error, p.corrections) == (q.request, q.reply, q.error, q.corrections) \
                or _nan_equal(p.request, q.request)
    assert verify(a).ok and verify(b).ok


def _nan_equal(a, b) -> bool:
    return msgpack.packb(a) == msgpack.packb(b)


def test_csv_is_what_aerorom_simulate_writes_for_the_same_inputs(logs, hypersonic_small, tmp_path):
    from aerorom_service.cli import main as aerorom
    from aerorom_service.rom.file import save_rom

    rom = hypersonic_small[0]
    outs = {}
    for enc, (path, _) in logs.items():
        assert run_cli("replay", path, "--csv", tmp_path / enc) == 0
        outs[enc] = sorted((tmp_path / enc).glob("*.csv"))
        assert [p.name for p in outs[enc]] == ["linear.csv", "plain.csv", "strict.csv"]
    for p, q in zip(outs["msgpack"], outs["json"]):
        assert p.read_bytes() == q.read_bytes()
    # the 'plain' session through `aerorom simulate`: the same file, byte for byte
    lg = read_log(logs["msgpack"][0])
    steps = lg.sessions["plain"].steps
    inputs = tmp_path / "in.csv"
    with open(inputs, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["t", *rom.conditions, *rom.modes])
        for x in steps:
            w.writerow([repr(v) for v in (x.t, *x.conditions, *x.q)])
    rom_path = tmp_path / "rom.arom"
    save_rom(rom, rom_path)
    ref = tmp_path / "simulate.csv"
    assert aerorom(["simulate", str(rom_path), "--inputs", str(inputs), "-o", str(ref), "--blend", "1", "-q"]) == 0
    assert (tmp_path / "msgpack" / "plain.csv").read_bytes() == ref.read_bytes()
    header = ref.read_text().splitlines()[0].split(",")
    assert header == ["t", *rom.outputs, *[f"fc_{o}" for o in rom.outputs], *[f"yconv_{o}" for o in rom.outputs],
                      "out_of_box"]


def test_rerun_replay_of_either_encoding_holds_the_logged_values(logs, hypersonic_small, tmp_path):
    from .test_telemetry_rerun import read_rrd, series

    rom = hypersonic_small[0]
    shown = {}
    for enc, (path, runs) in logs.items():
        rrd = tmp_path / f"{enc}.rrd"
        stats = replay_rerun(path, str(rrd), speed=None, recording_id=f"replay-{enc}")
        assert stats["skipped"] == 0
        rows = read_rrd(rrd)
        lg = read_log(path)
        for sid, s in lg.sessions.items():
            for group in ("outputs", "fc"):
                got = sorted(zip(*series(rows, entity(sid, group))))
                want = sorted((x.seq, x.reply[group]) for x in s.steps)
                assert got == want, (enc, sid, group)
            assert rows["/" + entity(sid, "events")]
        assert rows["/" + entity("plain", "surfaces", rom.outputs[0])]
        shown[enc] = {p: sorted(v, key=repr) for p, v in rows.items() if "/events" not in p}
    assert shown["json"] == shown["msgpack"]


def test_the_pacer_replays_at_the_recorded_pace_scaled():
    now = [100.0]
    slept = []

    def sleep(s):
        slept.append(s)
        now[0] += s

    pacer = _Pacer(2.0, sleep=sleep, clock=lambda: now[0])
    for t_ns in (0, 1_000_000_000, 3_000_000_000, 3_000_000_000):
        pacer.wait(t_ns)
    assert slept == [0.5, 1.0]  # 1 s and 2 s of the recording at twice the pace; no wait for the same time
    _Pacer(None, sleep=sleep).wait(10**12)
    assert len(slept) == 2
    with pytest.raises(ValueError):
        _Pacer(0.0)


@pytest.mark.slow
def test_zenoh_replay_re_drives_a_running_service_and_gets_the_recorded_replies(logs, served, capsys):
    path, runs = logs["msgpack"]
    report = replay_zenoh(path, served.endpoint, speed=None)
    assert report.ok, report.summary()
    by = {s.sid: s for s in report.sessions}
    for r in runs:
        assert by[r.sid].identical == len(r.applied)
    assert run_cli("replay", logs["json"][0], "--zenoh", served.endpoint) == 0
    assert "identical to the recording" in capsys.readouterr().out


def test_recover_cli_writes_a_valid_log(logs, tmp_path, capsys):
    path, _ = logs["msgpack"]
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "fixed.mcap"
    assert run_cli("recover", cut, "-o", out) == 0
    assert "truncated" in capsys.readouterr().out
    assert run_cli("replay", out, "--verify") == 0
    assert run_cli("recover", cut, "-o", cut) == 2


def test_every_replay_and_recover_option_is_documented():
    doc = (ROOT / "docs" / "telemetry.md").read_text()
    p = parser()
    for action in p._subparsers._group_actions:
        for name, sub in action.choices.items():
            assert f"aerorom {name}" in doc
            for a in sub._actions:
                for opt in a.option_strings:
                    if opt not in ("-h", "--help"):
                        assert re.search(re.escape(opt) + r"\b", doc), f"aerorom {name} {opt} is not in docs/telemetry.md"
