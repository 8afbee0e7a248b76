"""The recorder process (telemetry.worker.RecorderProcess): the same log as the in-process recorder, every step in
order through a ring that wraps and fills up, and the log finished by the child when its parent is gone."""

from __future__ import annotations

import ast
import pickle  # only to craft what the child must refuse
import subprocess
import sys
import time
from pathlib import Path

import msgpack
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


# -- no pickle across the process boundary (project rule: a ROM file or a message never runs code) --------------
ROOT = Path(__file__).resolve().parents[1]
_CODE_RUNNING_MODULES = {"pickle", "cPickle", "_pickle", "cloudpickle", "dill", "marshal", "shelve", "joblib"}


def test_no_pickle_import_in_the_service_or_the_client():
    found = []
    for top in ("service", "client"):
        for path in sorted((ROOT / top).rglob("*.py")):
            text = path.read_text()
            if "allow_pickle=True" in text.replace(" ", ""):
                found.append(f"{path.relative_to(ROOT)}: allow_pickle=True")
            for node in ast.walk(ast.parse(text, str(path))):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                    names = [node.module]
                elif isinstance(node, ast.Call) and getattr(node.func, "attr", getattr(node.func, "id", "")) in (
                        "import_module", "__import__") and node.args and isinstance(node.args[0], ast.Constant):
                    names = [str(node.args[0].value)]
                found += [f"{path.relative_to(ROOT)}:{node.lineno}: {n}" for n in names
                          if n.split(".")[0] in _CODE_RUNNING_MODULES]
    assert not found, found


def _put_raw(rp, op, payload: bytes, size: int | None = None) -> None:
    """A record written into the ring as it is (what a process that could write the shared memory could do)."""
    from aerorom_service.telemetry.worker import _REC, _align8

    room = _align8(_REC.size + len(payload))
    with rp._lock:
        at = rp._reserve(room)
        _REC.pack_into(rp._mm, at, room if size is None else size, op)
        rp._mm[at + _REC.size:at + _REC.size + len(payload)] = payload
        rp._publish()


def _message(data: bytes) -> bytes:
    from aerorom_service.telemetry.worker import _MSG_LEN

    return _MSG_LEN.pack(len(data)) + data


class _Boom:
    """A pickle that would create a file when loaded."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def _wait_status(rp, what, timeout=10.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        rp._status_cache = (-1, {})
        st = rp._status()
        if what(st):
            return st
        time.sleep(0.02)
    raise AssertionError(f"status never got there: {rp._status()}")


def test_the_child_refuses_crafted_records_without_running_them_and_fails_closed_on_a_broken_ring(tmp_path):
    from aerorom_service.telemetry.worker import (
        _ARR,
        _OP_MSG,
        _OP_STEP,
        _STEP,
        _align8,
        _Malformed,
        _unpack,
    )

    marker = tmp_path / "ran"
    rp = RecorderProcess(None, [], ring_bytes=64 * 1024)
    try:
        ext = lambda code, body: msgpack.ExtType(code, msgpack.packb(body, use_bin_type=True))
        crafted = [
            _message(pickle.dumps(["event", "s", "close", {"x": _Boom(marker)}, 1])),  # a pickle: not msgpack
            _message(msgpack.packb(["event", "s", "close", {"a": ext(1, [b"\0" * 8, "|O", [1]])}, 1],
                                   use_bin_type=True)),  # an object array
            _message(msgpack.packb(["event", "s", "close", {"a": ext(1, [b"\0" * 7, "<f8", [1]])}, 1],
                                   use_bin_type=True)),  # bytes that are not the shape
            _message(msgpack.packb(["event", "s", "close", {"a": ext(9, [])}, 1], use_bin_type=True)),
            _message(msgpack.packb(["exec", "print('hi')"], use_bin_type=True)),  # an unknown kind
            _message(msgpack.packb(["open", "s", {"_rom_file": "../../../etc/passwd"}, 1], use_bin_type=True)),
            _message(msgpack.packb(["flush", "not a number"], use_bin_type=True)),
            b"\xff\xff\xff\x00" + b"\x90",  # a length beyond its record
        ]
        for payload in crafted:
            _put_raw(rp, _OP_MSG, payload)
        _put_raw(rp, 7, b"\0" * 16)  # an unknown record kind
        head = _STEP.pack(1, 0, 0, 1, 1, 0.0, 1, 0, 1, 0) + b"s"
        head += b"\0" * (_align8(8 + len(head)) - 8 - len(head))
        arr = _ARR.pack(b"O", 1, 1) + b"\1\0\0\0"
        step = head + arr + b"\0" * (_align8(len(arr)) - len(arr)) + b"\0" * 8  # an array of dtype object
        _put_raw(rp, _OP_STEP, step)
        _put_raw(rp, _OP_STEP, _STEP.pack(60000, 0, 0, 0, 0, 0.0, 1, 0, 0, 0))  # a session id beyond the record
        n_bad = len(crafted) + 3
        assert rp.flush(10)  # the child is alive and took everything after them
        st = _wait_status(rp, lambda s: s.get("ring", {}).get("malformed") == n_bad)
        assert st["ring"]["error"] is None and rp._proc.poll() is None and rp.failure is None
        assert not marker.exists()
        with pytest.raises(_Malformed):
            _unpack(msgpack.packb({"a": ext(1, [b"\0" * 8, "|O", [1]])}, use_bin_type=True))

        _put_raw(rp, _OP_MSG, _message(msgpack.packb(["flush", 99], use_bin_type=True)), size=13)  # broken framing
        assert rp._proc.wait(30) == 3  # fails closed
        st = _wait_status(rp, lambda s: s.get("ring", {}).get("error"))
        assert "corrupt" in rp.failure and _flushed_token(rp) < 99
    finally:
        rp.close()
    assert not marker.exists()


def _flushed_token(rp) -> int:
    return rp._words[2]


def test_the_child_refuses_a_start_message_that_is_not_plain_data(tmp_path):
    marker = tmp_path / "ran"
    p = subprocess.run([sys.executable, "-m", "aerorom_service.telemetry.worker", "--child"],
                       input=pickle.dumps({"ring": _Boom(marker)}), capture_output=True, timeout=120, cwd=ROOT,
                       check=False)
    assert p.returncode == 2 and not marker.exists()
    assert "refused its start message" in p.stderr.decode() and p.stderr.decode().count("\n") == 1


def _read_header_word(path: str, n: int, q) -> None:
    import mmap as _m

    from aerorom_service.telemetry.worker import _header_words

    with open(path, "r+b") as f:
        words = _header_words(_m.mmap(f.fileno(), 64))
        q.put(sum(1 for _ in range(n) if words[0] == 0))


def test_the_ring_header_is_never_read_half_written(tmp_path):
    """The head the child reads while the service writes it is never 0 (struct.pack_into zero-fills first: make
    bench saw "the ring's head 0 is not within ..." and the service refused steps)."""
    import mmap as _m
    import multiprocessing as mp

    from aerorom_service.telemetry.worker import _header_words

    path = tmp_path / "ring"
    path.write_bytes(bytes(64))
    with open(path, "r+b") as f:
        words = _header_words(_m.mmap(f.fileno(), 64))
        words[0] = 1
        q = mp.get_context("spawn").Queue()
        reader = mp.get_context("spawn").Process(target=_read_header_word, args=(str(path), 1_000_000, q))
        reader.start()
        k = 1
        while reader.is_alive():
            k += 1
            words[0] = k
        assert q.get(timeout=60) == 0 and k > 1
