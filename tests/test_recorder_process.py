"""The recorder process (telemetry.worker.RecorderProcess): the same log as the in-process recorder, every step in
order through a ring that wraps and fills up, and the log finished by the child when its parent is gone."""

from __future__ import annotations

import numpy as np
import pytest

from aerorom_service.telemetry.mcap_recorder import McapRecorder
from aerorom_service.telemetry.reader import read_log
from aerorom_service.telemetry.replay import verify
from aerorom_service.telemetry.worker import RecorderProcess
from tools.synthetic import drive

SESSIONS = [{"sid": "a", "options": {}, "n": 400, "reset_at": 150, "bad_at": 30},
            {"sid": "b", "options": {"fc_variance": True}, "n": 300}]


def _messages(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(ch.topic, m.sequence, m.data) for _s, ch, m in make_reader(f).iter_messages(log_time_order=False)]


def test_a_small_ring_that_wraps_and_fills_loses_nothing_and_writes_the_same_messages(hypersonic_small, tmp_path):
    rom = hypersonic_small[0]
    # 48 KiB: a few hundred steps; the ring wraps many times and the producer has to wait for room
    rp = RecorderProcess({"path": str(tmp_path / "p.mcap"), "service": {"version": "t", "instance": "i"}},
                         ring_bytes=48 * 1024)
    try:
        drive(rp, rom, SESSIONS)
        assert rp.flush()
    finally:
        rp.close()
    (mcap,) = rp.recorders
    st = mcap.stats()
    assert st["steps_written"] == 400 + 300 - 1 and st["lost"] == 0 and st["steps_lost"] == 0  # one refused
    assert mcap.failure is None and [p.name for p in mcap.files] == ["p.mcap"]
    ref = McapRecorder(path=tmp_path / "t.mcap", service={"version": "t", "instance": "i"})
    drive(ref, rom, SESSIONS)
    ref.close()
    a, b = _messages(tmp_path / "p.mcap"), _messages(tmp_path / "t.mcap")
    assert [(t, s) for t, s, _ in a] == [(t, s) for t, s, _ in b]  # every message, in order
    # inputs and corrections are the same bytes (events carry wall times, replies the service's compute time)
    for kind in ("inputs", "corrections"):
        assert [d for t, _s, d in a if t.endswith(kind)] == [d for t, _s, d in b if t.endswith(kind)]
    lg = read_log([tmp_path / "p.mcap"])
    assert not lg.truncated
    for sid, n in (("a", 400), ("b", 300)):
        seqs = [x.seq for x in lg.sessions[sid].steps]
        assert len(seqs) == n - (sid == "a")
    assert verify(lg).ok


def test_results_go_through_the_ring_bit_for_bit(tmp_path):
    from aerorom_service.telemetry.worker import _Child, _Result  # noqa: F401 - the child's reading side

    rp = RecorderProcess(None, [], ring_bytes=64 * 1024)
    try:
        assert rp.recorders == []

        class R:
            n, out_of_box = 7, 5
            outputs = np.array([1.0, np.nextafter(1.0, 2.0), -0.0])
            y_conv = y_lin = fc = y_corr = q0 = np.arange(3.0) / 3.0
            weights = np.array([0.25, 0.75])
            fc_variance = None

        rp.step("s", b"req", b"reply", 0.5, 3, R())
        rp.step("s", b"req2", b"err", 0.6, 4, None)
        assert rp.flush()
        mm = rp._mm
        child = _Child.__new__(_Child)
        child.mm, child.cap, child.ring_at = mm, rp.ring_bytes, rp._ring_at
        got = []
        child.mcap, child.rerun = None, None
        child._guard = lambda fn, *a: got.append(a)
        child.rerun = type("X", (), {"step": lambda self, *a: got.append(a)})()
        child._step(rp._ring_at)
        (sid, req, rep, t, seq, res), = got
        assert (sid, req, rep, t, seq, res.n, res.out_of_box) == ("s", b"req", b"reply", 0.5, 3, 7, 5)
        assert res.outputs.tobytes() == R.outputs.tobytes() and res.weights.tolist() == [0.25, 0.75]
        assert res.fc_variance is None
    finally:
        rp.close()


def test_a_recorder_that_cannot_start_raises_in_the_service(tmp_path):
    (tmp_path / "f").write_text("")
    with pytest.raises(OSError):
        RecorderProcess({"directory": str(tmp_path / "f" / "sub")})
