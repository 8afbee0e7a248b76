"""Hostile peers on the same Zenoh network (issue 18): raw zenoh-python sessions attack one service process.

Each test failed before the fix it names (docs/reliability.md, "Hostile peers"):

* a put on a wildcard or ``$*`` ``in`` key made the service publish an error
  on the *wildcard* ``out`` key, which every session's subscriber received;
* a query on ``ctl/op$*`` raised in the control thread, which logged a
  traceback and slept 0.1 s, so a flood of them stalled ``open``;
* oversized puts were copied into Python before being refused, and every
  open session held its own kriging workspaces;
* one client id could take every session, and a client without a liveliness
  token kept its sessions for the 600 s idle timeout.

Loopback only, scouting off, every wait bounded; timings are printed (and
bounded only as a generous safety net), never asserted otherwise.
"""

from __future__ import annotations

import threading
import time

import msgpack
import numpy as np
import pytest
import zenoh

from aerorom_client import connect
from aerorom_client import protocol as P
from aerorom_client.config import zenoh_config
from aerorom_service.online.evaluator import Simulation, SimulationOptions

from .helpers import same_bits
from .service_helpers import RawClient, ServiceProcess, wait_until

pytestmark = pytest.mark.slow

ROM = "hypersonic-halfdiamond"
MiB = 1 << 20


def rss_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS")


def drain(sub, seconds: float) -> list:
    """Every sample ``sub`` receives within ``seconds``."""
    out, deadline = [], time.monotonic() + seconds
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is None:
            time.sleep(0.005)
        else:
            out.append(s)
    return out


def attacker(ep: str) -> zenoh.Session:
    """A bare Zenoh session of the attacker (client mode, scouting off)."""
    return zenoh.open(zenoh_config(ep, mode="client"))


def step_request(seq: int, mach: float = 8.0) -> bytes:
    return P.encode(P.step_request(seq, 0.0, [mach], [1.0, 0.0, 0.0]))


# -- 1. cross-session injection --------------------------------------------------------------
def test_puts_on_wildcard_dollar_star_and_unknown_in_keys_are_dropped_and_no_session_hears_an_answer(
        served_rom_file, hypersonic_small):
    rom = hypersonic_small[0]
    with ServiceProcess([served_rom_file]) as svc, RawClient(svc.endpoint) as victim:
        iid = svc.instance
        s = victim.open(iid, ROM, client="victim")
        sid = s["session"]
        out = victim.z.declare_subscriber(s["keys"]["out"], zenoh.handlers.FifoChannel(1024))
        spy = victim.z.declare_subscriber("aerorom/**", zenoh.handlers.FifoChannel(4096))
        evil = attacker(svc.endpoint)
        try:
            time.sleep(0.3)  # the subscribers' declarations reach the service and the attacker
            keys = ["aerorom/i/*/s/*/in", "aerorom/**", f"aerorom/i/{iid}/s/*/in", f"aerorom/i/{iid}/s/{sid[:3]}$*/in",
                    f"aerorom/i/*/s/{sid}/*", "aerorom/i/*/s/**",
                    f"aerorom/i/{iid}/s/deadbeef0000/in", f"aerorom/i/{iid}/s/{sid}$*/in"]
            payloads = [b"\x80", b"\xc1", step_request(1)]
            for key in keys:
                for payload in payloads:
                    evil.put(key, payload)
            evil.delete(s["keys"]["in"])  # a delete is no step request either
            seen = drain(out, 1.5) + drain(spy, 0.2)
            # whatever the attacker's own puts deliver (Zenoh routes them to every intersecting subscriber),
            # nothing the service published: no error map, no reply, on any key
            sent = set(payloads) | {b""}
            from_service = [(str(x.key_expr), x.payload.to_bytes()[:80]) for x in seen
                            if x.payload.to_bytes() not in sent]
            assert from_service == [], from_service
            # the victim's session is untouched: seq 1 is still next, and its steps are exact
            mach = np.linspace(6.0, 8.0, 10)
            q = np.column_stack([np.linspace(0, 30, 10), np.zeros(10), np.zeros(10)])
            ref = Simulation(rom, SimulationOptions()).run(mach[:, None], q)
            for i in range(10):
                r = victim.step(s, P.step_request(i + 1, 0.0, [mach[i]], q[i].tolist()))
                assert r["seq"] == i + 1, r
                assert same_bits(r["outputs"], ref.outputs[i])
            # a closed session of this instance still gets unknown_session, on its own concrete out key only
            victim.ctl(iid, "close", P.session_request(sid))
            drain(out, 0.2)
            evil.put(s["keys"]["in"], step_request(11))
            late = [P.decode(x.payload.to_bytes(), 1 << 20) for x in drain(out, 1.0)
                    if x.payload.to_bytes() != step_request(11)]
            assert [m["error"] for m in late] == ["unknown_session"] and late[0]["session"] == sid
        finally:
            evil.close()
    log = svc.log()
    assert "dropped" in log and "'in' key naming no session" in log
    assert "Traceback" not in log


def test_queries_on_wildcard_and_dollar_star_keys_get_no_reply_and_concrete_ones_still_do(served_rom_file):
    with ServiceProcess([served_rom_file]) as svc, RawClient(svc.endpoint) as raw:
        iid = svc.instance
        s = raw.open(iid, ROM)
        sid = s["session"]
        evil = attacker(svc.endpoint)
        try:
            def replies(key, payload=b"\x80"):
                return [r for r in evil.get(key, payload=payload, timeout=3.0, target=zenoh.QueryTarget.ALL,
                                            consolidation=zenoh.ConsolidationMode.NONE)]

            for key in ("aerorom/**", "**", f"aerorom/i/{iid}/**", f"aerorom/i/{iid}/ctl/op$*",
                        f"aerorom/i/{iid}/ctl/*", f"aerorom/i/{iid}/ctl/o$*", f"aerorom/i/*/ctl/cat$*",
                        f"aerorom/i/{iid}/s/*/step", f"aerorom/i/{iid}/s/{sid[:4]}$*/step", f"aerorom/i/{iid}/s/**",
                        "aerorom/i/*/batch", f"aerorom/i/{iid}/bat$*"):
                got = replies(key, step_request(1))
                assert got == [], (key, [r.ok.payload.to_bytes()[:80] if r.ok else r.err for r in got])
            # concrete keys, and the documented discovery wildcard, are answered as before
            cat = [P.decode(r.ok.payload.to_bytes(), 1 << 20) for r in replies("aerorom/i/*/ctl/catalog", b"")]
            assert [c["instance"] for c in cat] == [iid]
            assert raw.ctl(iid, "launch", P.catalog_request())["error"] == "unknown_op"
            fake = {"keys": {"step": P.Keys().session_step(iid, "deadbeef0000")}}
            assert raw.step(fake, P.step_request(1, 0.0, [8.0], [0.0, 0.0, 0.0]))["error"] == "unknown_session"
            assert raw.step(s, P.step_request(1, 0.0, [8.0], [0.0, 0.0, 0.0]))["seq"] == 1  # nothing applied before
        finally:
            evil.close()
    log = svc.log()
    assert "Traceback" not in log
    assert "control query(ies) on a key naming no operation" in log


# -- 2. control-plane stall ------------------------------------------------------------------
def test_a_flood_of_1000_dollar_star_control_queries_does_not_stall_a_healthy_open(served_rom_file, hypersonic_small):
    rom = hypersonic_small[0]
    with ServiceProcess([served_rom_file]) as svc:
        evil = attacker(svc.endpoint)
        key = f"aerorom/i/{svc.instance}/ctl/op$*"
        started, stop = threading.Event(), threading.Event()
        handles: list = []

        def flood():  # at least 1000 queries, and on until the healthy client is done: it opens mid-flood
            while (len(handles) < 1000 or not stop.is_set()) and len(handles) < 20000:
                handles.append(evil.get(key, payload=b"\x80", timeout=20.0))
                if len(handles) == 200:
                    started.set()
                if len(handles) % 50 == 0:
                    time.sleep(0.001)

        th = threading.Thread(target=flood, daemon=True)
        try:
            th.start()
            assert started.wait(30)
            t0 = time.monotonic()
            with connect(svc.endpoint, timeout=30.0) as service:
                t_connect = time.monotonic() - t0
                t1 = time.monotonic()
                with service.open(ROM) as session:
                    t_open = time.monotonic() - t1
                    mach = np.linspace(6.0, 8.5, 20)
                    q = np.column_stack([np.linspace(-20, 20, 20), np.zeros(20), np.full(20, 5.0)])
                    got = [session.step(q=q[i], mach=mach[i]).outputs for i in range(20)]
            during = len(handles)
            stop.set()
            th.join(timeout=120)
            assert not th.is_alive()
            ref = Simulation(rom, SimulationOptions()).run(mach[:, None], q)
            assert same_bits([[g[o] for o in rom.outputs] for g in got], ref.outputs)
            replies = [r for h in handles for r in h]  # a query still queued at its timeout gets an error reply
            answered, timed_out = sum(r.ok is not None for r in replies), sum(r.ok is None for r in replies)
            assert len(handles) >= 1000 and (answered, timed_out) == (0, 0)  # every flood query dropped at once
            print(f"\nunder a flood of {len(handles)} ctl/op$* queries ({during} sent by the end of the healthy "
                  f"client's 20 steps): connect {t_connect:.3f} s, open {t_open:.3f} s")
            assert t_open < 30.0  # a safety bound only; before the fix 100 such queries delayed it by 10 s
        finally:
            stop.set()
            evil.close()
    log = svc.log()
    assert "Traceback" not in log
    assert log.count("control query(ies) on a key naming no operation") <= 3  # rate-limited, not 1000 lines


# -- 3. memory ---------------------------------------------------------------------------------
def big_puts(svc, raw: RawClient, session: dict, out, n: int, size: int = 16 * MiB) -> tuple[float, float, float, list]:
    """``n`` puts of ``size`` bytes on ``session``'s in key: (RSS before, peak, after in MiB, what came back on out)."""
    pid = svc.proc.pid
    pub = raw.z.declare_publisher(session["keys"]["in"], congestion_control=zenoh.CongestionControl.BLOCK)
    base = peak = rss_mib(pid)
    big = b"\x01" * size
    for i in range(n):
        pub.put(big)
        if i % 10 == 9:
            peak = max(peak, rss_mib(pid))
    replies = drain(out, 2.0)
    after = rss_mib(pid)
    pub.undeclare()
    return base, max(peak, after), after, replies


def churn(svc, n: int, rounds: int, client: str = "raw", step: int = 20) -> tuple[list, list]:
    """``rounds`` of ``n`` opens (the first ``step`` sessions stepped once) and closes, by one raw client id or one
    ``aerorom_client`` connection: the service's RSS (MiB) with the sessions open and 1.6 s after closing them."""
    pid, opened, after = svc.proc.pid, [], []
    with RawClient(svc.endpoint) as raw:
        service = connect(svc.endpoint, timeout=30.0) if client == "aerorom" else None
        try:
            for _ in range(rounds):
                if service is not None:
                    sessions = [service.open(ROM, timeout=30.0) for _ in range(n)]
                    for s in sessions[:step]:
                        assert s.step(q=[1.0, 0.0, 0.0], mach=8.0).seq == 1
                else:
                    sessions = [raw.open(svc.instance, ROM, client="churn") for _ in range(n)]
                    assert all("session" in s for s in sessions), sessions[-1]
                    for s in sessions[:step]:
                        assert raw.step(s, P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0]))["seq"] == 1
                opened.append(rss_mib(pid))
                for s in sessions:
                    if service is not None:
                        s.close()
                    else:
                        assert raw.ctl(svc.instance, "close", P.session_request(s["session"]))["closed"] is True
                time.sleep(1.6)  # the instance gives freed memory back once closes have settled (1 s)
                after.append(rss_mib(pid))
        finally:
            if service is not None:
                service.close()
    return opened, after


def test_oversized_puts_are_dropped_by_zenoh_before_python_holds_them_and_rss_stays_bounded(served_rom_file):
    with ServiceProcess([served_rom_file]) as svc, RawClient(svc.endpoint) as raw:
        token = raw.z.liveliness().declare_token(P.Keys().alive_client("victim"))  # noqa: F841 (however long it takes)
        s = raw.open(svc.instance, ROM, client="victim")
        out = raw.z.declare_subscriber(s["keys"]["out"], zenoh.handlers.FifoChannel(1024))
        time.sleep(0.3)
        # above --max-message-bytes but below Zenoh's receive limit (4 x): answered too_large, as documented
        raw.z.put(s["keys"]["in"], b"\x00" * (100 * 1024))
        first = drain(out, 1.5)
        assert [P.decode(x.payload.to_bytes(), 1 << 20)["error"] for x in first] == ["too_large"]
        # ~1 GB: before the fix, RSS rose by about as much and stayed
        base, peak, _, replies = big_puts(svc, raw, s, out, 60)
        assert replies == []  # dropped by Zenoh: never reached the service, so never answered
        r = raw.step(s, P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0]))
        assert r["seq"] == 1, r
        print(f"\n60 puts of 16 MiB: service RSS {base:.1f} MiB before, peak {peak:.1f} MiB")
        assert peak - base < 64, (base, peak)
    assert "Traceback" not in svc.log()


def test_opening_and_closing_sessions_in_rounds_does_not_grow_the_services_rss(served_rom_file):
    n, rounds = 300, 5
    with ServiceProcess([served_rom_file], extra=["--max-sessions-per-client", str(n)]) as svc:
        opened, after = churn(svc, n, rounds)
        print(f"\n{rounds} rounds of {n} opens and closes: RSS with the sessions open {[round(x, 1) for x in opened]}"
              f" MiB, after closing {[round(x, 1) for x in after]} MiB")
        # a leak of whole sessions (~30 kB each on this ROM) would add ~9 MiB a round: 36 MiB over rounds 2-5
        assert after[-1] - after[0] < 16, after
        assert opened[-1] - opened[0] < 16, opened
        with RawClient(svc.endpoint) as raw:
            assert raw.catalogs()[svc.instance]["sessions"] == 0
    assert "Traceback" not in svc.log()


def test_sessions_share_their_packed_rom_and_keep_only_a_small_state_each_with_the_same_bits(riccati):
    from aerorom_service.serve.registry import RomEntry
    from aerorom_service.serve.session import ServedSession

    rom = riccati[0]
    entry = RomEntry(id=rom.name, rom=rom, source="<test>")
    a, b = (ServedSession(x, "c", entry, dict(P.OPEN_OPTIONS)) for x in ("a", "b"))
    assert a.sim.packed is b.sim.packed  # the ROM's constants (surfaces, responses) once, not per session
    assert a.sim.state_nbytes < a.sim.packed.F.nbytes  # each session: its own state and scratch only
    lo, hi = rom.box()["x"]
    x = np.linspace(lo, hi, 50)
    ref = Simulation(rom, SimulationOptions()).run(np.zeros((50, 0)), x[:, None])
    for i in range(50):  # interleaved: each session's scratch is overwritten by the other between its steps
        ra = P.decode(a.handle_step(P.encode(P.step_request(i + 1, 0.0, [], [float(x[i])]))))
        rb = P.decode(b.handle_step(P.encode(P.step_request(i + 1, 0.0, [], [float(x[-1 - i])]))))
        assert same_bits(ra["outputs"], ref.outputs[i]) and rb["seq"] == i + 1


# -- 4. quotas and lock-out ----------------------------------------------------------------------
def test_one_client_id_cannot_take_more_than_its_quota_and_others_still_open(served_rom_file):
    extra = ["--max-sessions", "20", "--max-sessions-per-client", "4"]
    with ServiceProcess([served_rom_file], extra=extra) as svc, RawClient(svc.endpoint) as raw:
        iid = svc.instance
        mine = [raw.open(iid, ROM, client="greedy") for _ in range(4)]
        assert all("session" in s for s in mine)
        e = raw.open(iid, ROM, client="greedy")
        assert e["error"] == "too_many_sessions" and "greedy" in e["message"] and "4" in e["message"]
        other = raw.open(iid, ROM, client="modest")
        assert "session" in other
        raw.ctl(iid, "close", P.session_request(mine[0]["session"]))
        assert "session" in raw.open(iid, ROM, client="greedy")  # a closed one frees its place
        assert raw.catalogs()[iid]["sessions"] == 5
    assert "Traceback" not in svc.log()


def test_a_client_without_a_liveliness_token_cannot_hold_idle_sessions_past_the_grace(served_rom_file):
    extra = ["--tokenless-grace", "1.0", "--idle-timeout", "600"]
    with ServiceProcess([served_rom_file], extra=extra) as svc, RawClient(svc.endpoint) as raw:
        iid = svc.instance
        keys = P.Keys()
        token = raw.z.liveliness().declare_token(keys.alive_client("holder"))
        try:
            time.sleep(0.3)
            gone = raw.open(iid, ROM, client="tokenless")
            kept = raw.open(iid, ROM, client="holder")
            out = raw.z.declare_subscriber(gone["keys"]["out"], zenoh.handlers.FifoChannel(16))
            with connect(svc.endpoint) as service, service.open(ROM) as session:
                wait_until(lambda: raw.catalogs()[iid]["sessions"] == 2, timeout=20, what="the tokenless session freed")
                events = [P.decode(x.payload.to_bytes(), 1 << 20) for x in drain(out, 0.5)]
                assert [(m["event"], m["reason"]) for m in events] == [("closed", "idle")]
                assert "no liveliness token" in events[0]["message"]
                time.sleep(1.5)  # past the grace again: the clients with tokens keep theirs, idle or not
                assert raw.catalogs()[iid]["sessions"] == 2
                assert session.step(q=[1.0, 0.0, 0.0], mach=8.0).seq == 1
                assert raw.step(kept, P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0]))["seq"] == 1
            # a tokenless client that keeps stepping keeps its session
            busy = raw.open(iid, ROM, client="busy")
            for k in range(1, 9):
                time.sleep(0.4)
                assert raw.step(busy, P.step_request(k, 0.0, [8.0], [1.0, 0.0, 0.0]))["seq"] == k
        finally:
            token.undeclare()
    log = svc.log()
    assert f"closed session {gone['session']} (idle)" in log
    assert "Traceback" not in log


def main(argv=None) -> int:
    """The memory figures of docs/reliability.md ("Hostile peers") at full size, on one fresh service process each."""
    import argparse

    ap = argparse.ArgumentParser(prog="python -m tests.test_hostile_peers", description=main.__doc__)
    ap.add_argument("--rom", default=None, help="ROM file (default: the default ROM)")
    ap.add_argument("--puts", type=int, default=1000, help="puts of 16 MiB on a session's in key (0: skip)")
    ap.add_argument("--sessions", type=int, default=999, help="sessions opened and closed per round")
    ap.add_argument("--rounds", type=int, default=10, help="rounds of opens and closes (0: skip)")
    ap.add_argument("--client", choices=("raw", "aerorom", "both"), default="both",
                    help="who opens: one raw client id, one aerorom_client connection, or each in turn")
    a = ap.parse_args(argv)
    if a.rom is None:
        from aerorom_service.defaults import ensure_default_rom

        a.rom = str(ensure_default_rom())
    quota = ["--max-sessions-per-client", str(max(1, a.sessions)), "--max-sessions", str(max(1000, a.sessions))]
    if a.puts:
        with ServiceProcess([a.rom], extra=quota) as svc, RawClient(svc.endpoint) as raw:
            token = raw.z.liveliness().declare_token(P.Keys().alive_client("victim"))  # noqa: F841 (for the run)
            s = raw.open(svc.instance, ROM, client="victim")
            out = raw.z.declare_subscriber(s["keys"]["out"], zenoh.handlers.FifoChannel(1024))
            time.sleep(0.3)
            t0 = time.monotonic()
            base, peak, after, replies = big_puts(svc, raw, s, out, a.puts)
            print(f"{a.puts} puts of 16 MiB in {time.monotonic() - t0:.1f} s: service RSS {base:.1f} MiB before, "
                  f"peak {peak:.1f}, after {after:.1f}; {len(replies)} answered", flush=True)
    for client in (("raw", "aerorom") if a.client == "both" else (a.client,)) if a.rounds else ():
        with ServiceProcess([a.rom], extra=quota) as svc:
            start = rss_mib(svc.proc.pid)
            t0 = time.monotonic()
            opened, after = churn(svc, a.sessions, a.rounds, client=client)
            print(f"{a.rounds} rounds of {a.sessions} opens and closes ({client} client, "
                  f"{time.monotonic() - t0:.0f} s): service RSS {start:.1f} MiB at the start; "
                  f"with the sessions open {' '.join(f'{x:.1f}' for x in opened)}; "
                  f"after closing {' '.join(f'{x:.1f}' for x in after)}; peak {max(opened + after):.1f}", flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
