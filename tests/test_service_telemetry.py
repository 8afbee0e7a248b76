"""The service and its recorders joined: ``aerorom serve --record DIR --rerun FILE.rrd``.

A service process records two client sessions; after SIGTERM its MCAP log
verifies offline bit for bit, exports CSVs equal to what the clients got,
and its ``.rrd`` holds the sessions' values. A service killed with SIGKILL
leaves a log that ``aerorom recover`` makes valid and that then verifies.
Transport-free tests pin down which requests a session hands its recorder.
Every wait is bounded; no test asserts a timing.
"""

from __future__ import annotations

import csv
import os
import signal
import subprocess
import threading
from pathlib import Path

import msgpack
import numpy as np
import pytest

from aerorom_client import connect
from aerorom_client import protocol as P
from aerorom_client.errors import AeroromError

from .service_helpers import PY, ROOT, ServiceProcess, free_port, wait_until

pytestmark = pytest.mark.slow


def aerorom(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([PY, "-m", "aerorom_service.cli", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=ROOT)


def inputs(n: int, seed: int) -> dict:
    """A Mach schedule across both step-response Machs and modal inputs inside the box."""
    rng = np.random.default_rng(seed)
    return {"mach": np.linspace(5.6, 8.4, n),
            "q": np.column_stack([30 * np.sin(np.arange(n) / 9.0), rng.uniform(-15, 15, n), rng.uniform(-20, 20, n)])}


def replies_of(run) -> list[dict]:
    return [{"t": float(run.t[i]), "outputs": run.outputs[i].tolist(), "fc": run.fc[i].tolist(),
             "y_conv": run.y_conv[i].tolist(), "out_of_box": int(run.out_of_box[i])} for i in range(len(run))]


def read_rrd(path) -> dict[str, list]:
    """entity path -> [(step, scalars)] of every scalar row of every chunk."""
    from rerun.chunk import RrdReader

    rows: dict[str, list] = {}
    reader = RrdReader(path)
    for store in reader.recordings():
        for ch in reader.stream(store=store):
            rb = ch.to_record_batch()
            if "Scalars:scalars" in rb.schema.names and "step" in rb.schema.names:
                rows.setdefault(ch.entity_path, []).extend(
                    zip(rb.column("step").to_pylist(), rb.column("Scalars:scalars").to_pylist()))
    return rows


# -- a recorded run, stopped cleanly ----------------------------------------------------------
@pytest.fixture(scope="module")
def recorded(served_rom_file, tmp_path_factory):
    """Two sessions stepped concurrently (so the service batches them), one with a refusal and a reset."""
    tmp = tmp_path_factory.mktemp("recorded")
    rrd = tmp / "live.rrd"
    proc = ServiceProcess([served_rom_file], extra=["--record", str(tmp / "logs"), "--rerun", str(rrd)])
    client_out: dict[str, list[dict]] = {}
    try:
        assert "recording to" in proc.out.wait_for("recording to", 30)
        with connect(proc.endpoint, timeout=20) as service:
            rom = service.catalog()[0]["id"]
            a, b = service.open(rom), service.open(rom)
            runs: dict[str, object] = {}

            def drive(session, seed):
                runs[session.id] = session.run(inputs(400, seed))

            threads = [threading.Thread(target=drive, args=(s, k)) for k, s in enumerate((a, b))]
            for th in threads:
                th.start()
            for th in threads:
                th.join(timeout=120)
            assert not any(th.is_alive() for th in threads)
            client_out[a.id] = replies_of(runs[a.id])
            client_out[b.id] = replies_of(runs[b.id])
            with pytest.raises(AeroromError) as refused:  # NaN: refused, recorded, the session goes on
                b.step(t=1.0, q=[float("nan"), 0.0, 0.0], mach=7.0)
            assert refused.value.code == "bad_input"
            b.reset()
            client_out[b.id] += replies_of(b.run(inputs(60, 9)))
            a.close()
            b.close()
        sids = (a.id, b.id)
    finally:
        code = proc.stop()  # SIGTERM
    proc.out.join(timeout=10)  # the last lines of its stdout (what it recorded)
    assert code == 0, proc.log()
    logs = sorted((tmp / "logs").glob("*.mcap"))
    assert len(logs) == 1, logs
    return {"log": logs[0], "rrd": rrd, "sids": sids, "client": client_out, "tmp": tmp,
            "stdout": "".join(proc.out.lines)}


def test_a_cleanly_stopped_services_log_verifies_bit_for_bit(recorded):
    p = aerorom("replay", str(recorded["log"]), "--verify")
    assert p.returncode == 0, p.stdout + p.stderr
    assert "OK: 860/860 step(s) in 2 session(s) bit-identical" in p.stdout, p.stdout
    assert "recorded 860 step(s) to" in recorded["stdout"]  # what the service says when it stops


def test_the_log_holds_both_sessions_their_refusal_reset_and_close(recorded):
    from aerorom_service.telemetry.reader import read_log

    lg = read_log([recorded["log"]])
    assert not lg.truncated
    a, b = recorded["sids"]
    assert set(lg.sessions) == {a, b}
    assert len(lg.sessions[a].steps) == 400 and len(lg.sessions[b].steps) == 460
    kinds_b = [x.get("kind") for k, x in lg.sessions[b].records if k == "event"]
    assert "reset" in kinds_b and kinds_b[-1] == "close"
    refused = [x for k, x in lg.sessions[b].records if k == "exchange" and not x.applied]
    assert len(refused) == 1 and refused[0].error["error"] == "bad_input"
    assert all(s.closed for s in lg.sessions.values())
    info = lg.sessions[a].info
    assert info["rom_id"] and info["options"]["variant"] == "corrected" and info["client"]


def test_csv_export_equals_what_the_clients_got(recorded, tmp_path):
    p = aerorom("replay", str(recorded["log"]), "--csv", str(tmp_path))
    assert p.returncode == 0, p.stderr
    files = sorted(tmp_path.glob("*.csv"))
    assert len(files) == 2
    for sid in recorded["sids"]:
        with open(tmp_path / f"{sid}.csv", newline="") as f:
            rows = list(csv.reader(f))
        header, body = rows[0], [[float(v) for v in r] for r in rows[1:]]
        got = recorded["client"][sid]
        assert len(body) == len(got)
        outs = [h for h in header[1:] if not h.startswith(("fc_", "yconv_")) and h != "out_of_box"]
        p_ = len(outs)
        for row, r in zip(body, got):  # repr-exact floats: compare bits
            assert row[0] == r["t"]
            assert row[1:1 + p_] == r["outputs"]
            assert row[1 + p_:1 + 2 * p_] == r["fc"]
            assert row[1 + 2 * p_:1 + 3 * p_] == r["y_conv"]
            assert int(row[-1]) == r["out_of_box"]


def test_the_rrd_holds_each_sessions_outputs_and_fc(recorded):
    rows = read_rrd(recorded["rrd"])
    for sid in recorded["sids"]:
        got = recorded["client"][sid]
        # a reset restarts seq: compare (step, values) as multisets
        want_steps = []
        seq = 0
        for k, r in enumerate(got):
            seq = 1 if (k == 400 and sid == recorded["sids"][1]) else seq + 1
            want_steps.append(seq)
        for group, field in (("outputs", "outputs"), ("fc", "fc")):
            have = sorted(rows.get(f"/sessions/{sid}/{group}", []))
            want = sorted(zip(want_steps, (r[field] for r in got)))
            assert have == want, (sid, group, len(have), len(want))


def test_recorded_by_the_service_replays_to_rerun_too(recorded, tmp_path):
    out = tmp_path / "replayed.rrd"
    p = aerorom("replay", str(recorded["log"]), "--rerun", str(out), "--speed", "max")
    assert p.returncode == 0, p.stderr
    a = recorded["sids"][0]
    have = sorted(read_rrd(out)[f"/sessions/{a}/outputs"])
    assert have == sorted(zip(range(1, 401), (r["outputs"] for r in recorded["client"][a])))


# -- a crash -------------------------------------------------------------------------------------
def _recorder_children(pid: int) -> list[int]:
    import psutil

    return [c.pid for c in psutil.Process(pid).children() if "telemetry.worker" in " ".join(c.cmdline())]


@pytest.mark.parametrize("kill", ["service, thread writer", "service and recorder process", "service"])
def test_a_killed_service_leaves_a_log_that_recovers_and_verifies(served_rom_file, tmp_path, kill):
    """kill -9 of the service: with the thread writer, or with its recorder process killed too, the log is
    truncated and ``aerorom recover`` makes it whole; with the recorder process alive, that process takes
    what the service handed over and finishes the log itself: every step the client was answered is in it."""
    from aerorom_service.telemetry.reader import read_log

    logs = tmp_path / "logs"
    writer = "thread" if "thread" in kill else "process"
    proc = ServiceProcess([served_rom_file], extra=["--record", str(logs), "--record-encoding", "json",
                                                    "--record-writer", writer])
    got: list[dict] = []
    stop = threading.Event()

    def drive():
        try:
            with connect(proc.endpoint, timeout=3) as service:
                with service.open(service.catalog()[0]["id"]) as s:
                    k = 0
                    while not stop.is_set() and k < 200:  # bounded: at most 200 x 100 steps
                        got.extend(replies_of(s.run(inputs(100, k))))
                        k += 1
        except AeroromError:  # the service is gone
            pass

    th = threading.Thread(target=drive, daemon=True)
    children = []
    try:
        th.start()
        path = wait_until(lambda: next(iter(sorted(logs.glob("*.mcap"))), None), 30, what="a log file")

        def durable_steps():
            try:
                lg = read_log([path])
            except Exception:
                return 0
            return sum(len(s.steps) for s in lg.sessions.values())

        seen = wait_until(lambda: (n := durable_steps()) >= 300 and n, 60, what="300 steps in the log")
        children = _recorder_children(proc.proc.pid)
        assert len(children) == (writer == "process")
        if kill == "service and recorder process":
            os.kill(children[0], signal.SIGKILL)
        proc.signal(signal.SIGKILL)
        assert proc.proc.wait(timeout=20) == -signal.SIGKILL
        answered = len(got)  # replies the client had when the service died
    finally:
        stop.set()
        proc.stop()
        th.join(timeout=30)
    assert not th.is_alive()

    if kill == "service":  # the recorder process finishes the log on its own
        import psutil

        for pid in children:
            try:
                psutil.Process(pid).wait(timeout=60)
            except psutil.NoSuchProcess:
                pass
        lg = read_log([path])
        assert not lg.truncated
        p = aerorom("replay", str(path), "--verify")
        assert p.returncode == 0 and "bit-identical" in p.stdout, p.stdout + p.stderr
        (sess,) = lg.sessions.values()
        steps = sess.steps
        assert len(steps) >= max(seen, answered)  # nothing the client was answered is lost
        assert [x.seq for x in steps] == list(range(1, len(steps) + 1))
        for x in steps[: len(got)]:
            r = got[x.seq - 1]
            assert (x.t, x.reply["outputs"], x.reply["fc"]) == (r["t"], r["outputs"], r["fc"])
        return

    cut = read_log([path])
    assert cut.truncated  # no summary, no footer
    out = tmp_path / "recovered.mcap"
    p = aerorom("recover", str(path), "-o", str(out))
    assert p.returncode == 0 and "truncated" in p.stdout, p.stdout + p.stderr
    p = aerorom("replay", str(out), "--verify")
    assert p.returncode == 0 and "bit-identical" in p.stdout, p.stdout + p.stderr

    lg = read_log([out])
    assert not lg.truncated
    (sess,) = lg.sessions.values()
    steps = sess.steps
    assert len(steps) >= seen  # what was in the file before the kill survives it
    assert [x.seq for x in steps] == list(range(1, len(steps) + 1))  # in order, none missing
    for x in steps[: len(got)]:  # and they are what the client was sent
        r = got[x.seq - 1]
        assert (x.t, x.reply["outputs"], x.reply["fc"]) == (r["t"], r["outputs"], r["fc"])


# -- disk problems at start --------------------------------------------------------------------
@pytest.mark.parametrize("flag", ["--record", "--rerun"])
def test_an_unwritable_recording_target_is_a_clear_error_at_start(served_rom_file, tmp_path, flag):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    target = blocker / "logs" if flag == "--record" else blocker / "live.rrd"
    p = subprocess.run([PY, "-m", "aerorom_service.serve", "--listen", f"tcp/127.0.0.1:{free_port()}",
                        "--roms", str(served_rom_file), flag, str(target)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2, p.stdout + p.stderr
    assert "ready" not in p.stdout
    assert "aerorom serve: error: cannot" in p.stderr and str(target) in p.stderr


def test_a_non_loopback_rerun_target_is_refused():
    from aerorom_service.options import OptionError
    from aerorom_service.serve.config import ServeConfig

    with pytest.raises(OptionError, match="127.0.0.1 only"):
        ServeConfig(rerun=["rerun+http://10.0.0.1:9876/proxy"])
    assert ServeConfig(rerun=["serve:9999", "x.rrd"]).rerun == ["serve:9999", "x.rrd"]


# -- what a session hands its recorder (transport-free) ----------------------------------------
class ListRecorder:
    def __init__(self):
        self.calls: list[tuple] = []

    def session_opened(self, sid, info):
        self.calls.append(("open", sid, info))

    def step(self, sid, request, reply, t, seq, result):
        self.calls.append(("step", sid, request, reply, t, seq, result))

    def event(self, sid, kind, detail):
        self.calls.append(("event", sid, kind, dict(detail)))

    def close(self):
        self.calls.append(("close",))


def test_sessions_record_applied_and_refused_steps_but_not_cache_hits(hypersonic_small):
    from aerorom_service.online.evaluator import Simulation, SimulationOptions
    from aerorom_service.serve.registry import Registry
    from aerorom_service.serve.session import ServedSession, step_batch

    rom = hypersonic_small[0]
    entry = Registry([(rom, "test")]).entries()[0]
    rec = ListRecorder()
    s1, s2 = (ServedSession(f"s{k}", "c", entry, dict(P.OPEN_OPTIONS)) for k in (1, 2))
    s1.recorder = s2.recorder = rec
    ref = Simulation(rom, SimulationOptions(**P.OPEN_OPTIONS))
    req = [P.encode(P.step_request(k + 1, k * rom.dt, [7.0], [float(k), 1.0, -1.0])) for k in range(3)]

    s1.handle_step(req[0])  # applied alone
    step_batch([(s1, req[1]), (s2, req[0])])  # applied together (step_many)
    s1.handle_step(req[1])  # a retry: the cached reply, not recorded
    s1.handle_step(P.encode(P.step_request(9, 0.0, [7.0], [0.0, 0.0, 0.0])))  # a gap: recorded, refused
    s1.handle_step(P.encode(P.step_request(3, 0.0, [7.0], [np.nan, 0.0, 0.0])))  # bad input: recorded, refused
    s1.handle_step(b"\xc1 not msgpack")  # undecodable: an error event

    steps = [c for c in rec.calls if c[0] == "step"]
    assert [(c[1], c[5], c[6] is not None) for c in steps] == [
        ("s1", 1, True), ("s1", 2, True), ("s2", 1, True), ("s1", 9, False), ("s1", 3, False)]
    for c in steps[:2]:  # the recorded results are the evaluator's, bit for bit
        r = ref.step({"mach": 7.0}, msgpack.unpackb(c[2])["q"])
        for f in ("outputs", "fc", "y_conv", "y_lin", "y_corr", "q0", "weights"):
            assert np.array_equal(getattr(c[6], f), getattr(r, f)), f
        assert msgpack.unpackb(c[3])["outputs"] == r.outputs.tolist()
    assert msgpack.unpackb(steps[3][3])["error"] == "seq_gap"
    assert msgpack.unpackb(steps[4][3])["error"] == "bad_input"
    (ev,) = [c for c in rec.calls if c[0] == "event"]
    assert ev[1:3] == ("s1", "error") and ev[3]["seq"] is None and ev[3]["code"]
