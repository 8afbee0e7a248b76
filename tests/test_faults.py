"""Fault injection: the service killed with kill -9, a client killed or hung (SIGSTOP), a service restart.

Every wait is bounded; no test asserts a timing (the bounds are generous
multiples of the configured timeouts, only so that a hang fails instead of
blocking the suite). Loopback only, scouting off (tests/service_helpers.py).
"""

from __future__ import annotations

import signal
import subprocess
import textwrap
import threading

import numpy as np
import pytest

from aerorom_client import connect
from aerorom_client import errors
from aerorom_client import protocol as P

from .service_helpers import PY, ROOT, RawClient, ServiceProcess, free_port, wait_until

pytestmark = pytest.mark.slow

CLIENT_TIMEOUT = 3.0


def _stepper(endpoint: str, rom: str, pipelined: bool, started: threading.Event, out: dict) -> None:
    """Step until something is raised; record what."""
    try:
        with connect(endpoint, timeout=10.0) as service:
            s = service.open(rom)
            s.timeout = CLIENT_TIMEOUT  # per-step deadline of this client
            k = 0
            while True:
                if pipelined:
                    rows = [{"t": 0.0, "q": [1.0, 0.0, 0.0], "mach": 7.0}] * 16
                    s.run(rows, timeout=CLIENT_TIMEOUT)
                else:
                    s.step(q=[1.0, 0.0, 0.0], mach=7.0, timeout=CLIENT_TIMEOUT)
                k += 1
                if k == 5:
                    started.set()
    except BaseException as e:  # what the caller asserts on
        out["error"] = e
        started.set()


def test_kill_9_of_the_service_mid_run_is_a_typed_error_for_every_client(served_rom_file):
    svc = ServiceProcess([served_rom_file])
    try:
        threads, outs = [], []
        for k in range(3):
            started, out = threading.Event(), {}
            th = threading.Thread(target=_stepper, args=(svc.endpoint, "hypersonic-halfdiamond", k == 2, started, out),
                                  daemon=True)
            th.start()
            assert started.wait(60), "a client did not start stepping"
            threads.append(th)
            outs.append(out)
        assert all("error" not in o for o in outs), outs
        svc.proc.send_signal(signal.SIGKILL)
        svc.proc.wait(timeout=10)
        for th in threads:
            th.join(timeout=CLIENT_TIMEOUT * 4 + 10)  # a bound, so a hang fails; not a timing assertion
            assert not th.is_alive(), "a client still waits after its timeout"
        for o in outs:
            e = o["error"]
            assert isinstance(e, errors.AeroromError), repr(e)
            assert isinstance(e, (errors.SessionLost, errors.StepTimeout)), repr(e)
            assert e.code in ("session_lost", "timeout")
    finally:
        svc.stop()


HUNG_CLIENT = textwrap.dedent("""
    import sys, time
    from aerorom_client import connect
    service = connect(sys.argv[1])
    s = service.open("hypersonic-halfdiamond")
    s.step(q=[1.0, 0.0, 0.0], mach=8.0)
    print("opened", s.id, flush=True)
    time.sleep(120)
""")


def test_a_hung_client_sigstop_has_its_session_freed_after_the_idle_timeout(served_rom_file):
    # a long client grace: only the idle timeout can free the session of a client that still holds its token
    extra = ["--idle-timeout", "1.0", "--client-grace", "300"]
    with ServiceProcess([served_rom_file], extra=extra) as svc, RawClient(svc.endpoint) as raw:
        client = subprocess.Popen([PY, "-c", HUNG_CLIENT, svc.endpoint], stdout=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            line = client.stdout.readline()
            assert line.startswith("opened"), line
            sid = line.split()[1]
            client.send_signal(signal.SIGSTOP)
            wait_until(lambda: raw.catalogs()[svc.instance]["sessions"] == 0, timeout=30, what="hung client's session freed")
            assert f"closed session {sid} (idle)" in svc.log()
            assert raw.ctl(svc.instance, "close", P.session_request(sid))["error"] == "unknown_session"
        finally:
            client.send_signal(signal.SIGCONT)
            client.kill()
            client.wait(timeout=10)


def test_a_client_killed_with_kill_9_has_its_session_freed_within_the_grace(served_rom_file):
    with ServiceProcess([served_rom_file], extra=["--client-grace", "0.5", "--idle-timeout", "0"]) as svc, \
            RawClient(svc.endpoint) as raw:
        clients = [subprocess.Popen([PY, "-c", HUNG_CLIENT, svc.endpoint], stdout=subprocess.PIPE, text=True, cwd=ROOT)
                   for _ in range(2)]
        try:
            sids = [c.stdout.readline().split()[1] for c in clients]
            survivor = raw.open(svc.instance, "hypersonic-halfdiamond", client="survivor")
            assert raw.catalogs()[svc.instance]["sessions"] == 3
            for c in clients:
                c.send_signal(signal.SIGKILL)
                c.wait(timeout=10)
            wait_until(lambda: raw.catalogs()[svc.instance]["sessions"] == 1, timeout=30, what="killed clients freed")
            for sid in sids:
                assert f"closed session {sid} (client_gone)" in svc.log()
            # the raw client's session (no token of its own, idle expiry off) is untouched and steps on
            r = raw.step(survivor, P.step_request(1, 0.0, [7.0], [1.0, 0.0, 0.0]))
            assert r["seq"] == 1 and "error" not in r
        finally:
            for c in clients:
                if c.poll() is None:
                    c.kill()


def test_after_kill_9_and_a_restart_a_client_reopens_and_replays_to_the_same_bits(served_rom_file, hypersonic_small):
    """No resume from a snapshot (docs/reliability.md says why): the client replays its inputs on a new session.

    Replaying the inputs since rest from seq 1 gives the same bits as the lost
    session, because a session is a pure function of its inputs since rest.
    """
    rom = hypersonic_small[0]
    rng = np.random.default_rng(5)
    X = np.column_stack([rng.uniform(6.0, 8.0, 40), rng.uniform(-5, 5, (40, 3))])
    port = free_port()
    svc = ServiceProcess([served_rom_file], port=port)
    try:
        with connect(svc.endpoint) as service:
            s = service.open(rom.name)
            before = [s.step(q=x[1:], mach=x[0]).outputs for x in X[:25]]
            svc.proc.send_signal(signal.SIGKILL)
            svc.proc.wait(timeout=10)
            with pytest.raises((errors.SessionLost, errors.StepTimeout)):
                s.step(q=X[25, 1:], mach=X[25, 0], timeout=CLIENT_TIMEOUT)
            svc = ServiceProcess([served_rom_file], port=port)
            wait_until(lambda: service.instances(timeout=1.0), timeout=30, what="reconnected")
            s2 = s.reopen()
            assert s2.next_seq == 1
            replay = [s2.step(q=x[1:], mach=x[0]).outputs for x in X[:25]]
            assert replay == before  # bit for bit (floats compare equal exactly, msgpack float64)
            rest = [s2.step(q=x[1:], mach=x[0]).outputs for x in X[25:]]
            assert len(rest) == 15 and s2.next_seq == 41
            s2.close()
    finally:
        svc.stop()


# -- restart and resume from a snapshot (--snapshot-dir) -----------------------------------------
def _reference(rom, X):
    from aerorom_service.online.evaluator import Simulation, SimulationOptions

    ref = Simulation(rom, SimulationOptions()).run(X[:, :1], X[:, 1:])
    return [dict(zip(rom.outputs, row)) for row in ref.outputs.tolist()]


@pytest.mark.parametrize("how,every", [("kill9", 1), ("sigterm", 1), ("kill9", 10)])
def test_a_restarted_service_resumes_a_session_from_its_snapshot_with_no_step_twice_or_skipped(
        served_rom_file, hypersonic_small, tmp_path, how, every):
    rom = hypersonic_small[0]
    rng = np.random.default_rng(11)
    X = np.column_stack([rng.uniform(6.0, 8.0, 40), rng.uniform(-5, 5, (40, 3))])
    ref = _reference(rom, X)
    snaps = tmp_path / "snapshots"
    extra = ["--snapshot-dir", str(snaps), "--snapshot-every", str(every)]
    port = free_port()
    svc = ServiceProcess([served_rom_file], port=port, extra=extra)
    try:
        with connect(svc.endpoint) as service:
            s = service.open(rom.name)
            got = [s.step(q=x[1:], mach=x[0]).outputs for x in X[:25]]
            assert got == ref[:25]
            if how == "kill9":
                svc.proc.send_signal(signal.SIGKILL)
                svc.proc.wait(timeout=10)
            else:
                assert svc.stop() == 0
            with pytest.raises((errors.SessionLost, errors.StepTimeout)):
                s.step(q=X[25, 1:], mach=X[25, 0], timeout=CLIENT_TIMEOUT)
            assert (snaps / f"{s.id}.snap").exists()
            svc = ServiceProcess([served_rom_file], port=port, extra=extra)
            wait_until(lambda: service.instances(timeout=1.0), timeout=30, what="reconnected")
            s2 = s.resume()
            assert s2.id == s.id
            # every 1: exactly after the last acknowledged step; every 10: the last multiple of 10 (or at shutdown)
            expected = 26 if (every == 1 or how == "sigterm") else 21
            assert s2.next_seq == expected
            # the client resends from next_seq with the same inputs: each step applied once, the same bits
            rest = [s2.step(q=x[1:], mach=x[0]).outputs for x in X[s2.next_seq - 1:]]
            assert rest == ref[expected - 1:]
            assert s2.next_seq == 41
            s2.close()
        assert not (snaps / f"{s.id}.snap").exists()  # a client's close drops the snapshot
    finally:
        svc.stop()


def test_resume_of_an_unknown_session_or_without_snapshots_is_a_typed_error(served, served_rom_file, tmp_path):
    with connect(served.endpoint) as service:
        with pytest.raises(errors.UnknownSessionError, match="no --snapshot-dir"):
            service.open("hypersonic-halfdiamond", resume="abcdef123456")
    with ServiceProcess([served_rom_file], extra=["--snapshot-dir", str(tmp_path / "s")]) as svc, \
            RawClient(svc.endpoint) as raw:
        e = raw.ctl(svc.instance, "open", P.open_request("hypersonic-halfdiamond", "c", resume="nope"))
        assert e["error"] == "unknown_session" and "no snapshot" in e["message"]
        e = raw.ctl(svc.instance, "open", P.open_request("hypersonic-halfdiamond", "c", resume="../../etc/passwd"))
        assert e["error"] == "bad_message"
        (tmp_path / "s" / "forged.snap").write_bytes(P.encode({"v": 1, "kind": "aerorom-session-snapshot",
                                                               "session": "forged", "lags": b"\x00" * 7}))
        e = raw.ctl(svc.instance, "open", P.open_request("hypersonic-halfdiamond", "c", resume="forged"))
        assert e["error"] == "unknown_session" and "snapshot" in e["message"]
        assert raw.catalogs()[svc.instance]["sessions"] == 0


def test_an_unwritable_snapshot_folder_is_refused_at_start(served_rom_file, tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("not a folder")
    proc = subprocess.run([PY, "-m", "aerorom_service.serve", "--listen", f"tcp/127.0.0.1:{free_port()}",
                           "--roms", str(served_rom_file), "--snapshot-dir", str(blocker / "snaps")],
                          capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert proc.returncode == 2
    assert "cannot write session snapshots to folder" in proc.stderr
