"""The service as a separate process on loopback: exact results, sequence semantics, errors, lifecycle.

Every test bounds its waits; none asserts a timing.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import textwrap

import numpy as np
import pytest

from aerorom_client import connect
from aerorom_client import protocol as P
from aerorom_client.errors import SessionLost
from aerorom_service.online.evaluator import Simulation, SimulationOptions

from .helpers import hypersonic_schedule, same_bits
from .service_helpers import PY, ROOT, RawClient, RouterProcess, ServiceProcess, free_port, wait_until

pytestmark = pytest.mark.slow


def reference(rom, mach, q, **options):
    return Simulation(rom, SimulationOptions(**options)).run(mach[:, None], q)


# -- catalog ------------------------------------------------------------------------
def test_catalog_describes_the_rom_names_box_machs_hash_and_variants(served, hypersonic_small):
    rom = hypersonic_small[0]
    with connect(served.endpoint) as service:
        roms = service.catalog()
    assert len(roms) == 1
    e = roms[0]
    assert e["id"] == rom.name and e["name"] == rom.name
    assert e["content_hash"] == rom.content_hash
    assert (e["conditions"], e["modes"], e["outputs"]) == (list(rom.conditions), list(rom.modes), list(rom.outputs))
    assert e["dt"] == rom.dt
    assert e["box"] == {k: [lo, hi] for k, (lo, hi) in rom.box().items()}
    assert e["step_machs"] == rom.step_machs.tolist()
    assert set(e["variants"]) == {"corrected", "B", "linear"}
    assert e["instances"] == [served.instance]


# -- exact results ------------------------------------------------------------------------
@pytest.mark.parametrize("options", [
    {},
    {"variant": "linear"},
    {"variant": "B", "blend": "2"},
    {"out_of_box": "extrapolate", "fc_variance": True},
])
def test_served_steps_equal_the_in_process_simulation_bit_for_bit(served, hypersonic_small, options):
    rom = hypersonic_small[0]
    mach, q = hypersonic_schedule(60, seed=1, q1_out_of_box=True)
    ref = reference(rom, mach, q, **options)
    with connect(served.endpoint) as service, service.open(rom.name, **options) as session:
        replies = [session.step(t=i * rom.dt, q=q[i], mach=mach[i]) for i in range(len(mach))]
    for i, r in enumerate(replies):
        assert r.seq == i + 1 and r.n == i + 1
        assert same_bits([r.outputs[o] for o in rom.outputs], ref.outputs[i])
        assert same_bits([r.fc[o] for o in rom.outputs], ref.fc[i])
        assert same_bits([r.y_conv[o] for o in rom.outputs], ref.y_conv[i])
        assert same_bits(r.weights, ref.weights[i])
        assert r.out_of_box == ref.out_of_box[i]
        if options.get("fc_variance"):
            assert same_bits([r.fc_variance[o] for o in rom.outputs], ref.fc_variance[i])
    assert {"mach"} <= set(replies[len(mach) // 3].out_of_box_inputs)
    assert "q1" in replies[len(mach) // 2].out_of_box_inputs


def test_query_reply_steps_and_pipelined_run_equal_pub_sub_steps(served, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = hypersonic_schedule(80, seed=2, q1_out_of_box=True)
    ref = reference(rom, mach, q)
    with connect(served.endpoint) as service:
        with service.open(rom.name, rpc=True) as s:
            replies = [s.step(q=q[i], mach=mach[i]) for i in range(40)]
            rpc = np.array([[r.outputs[o] for o in rom.outputs] for r in replies])
        with service.open(rom.name) as s:
            run = s.run({"q": q, "mach": mach}, window=16)
            assert s.next_seq == len(mach) + 1
    assert same_bits(rpc, ref.outputs[:40])
    assert same_bits(run.outputs, ref.outputs) and same_bits(run.fc, ref.fc) and same_bits(run.y_conv, ref.y_conv)
    assert run.seq.tolist() == list(range(1, len(mach) + 1))


CLIENT_SCRIPT = textwrap.dedent("""
    import sys, numpy as np
    from aerorom_client import connect
    ep, seed, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    rng = np.random.default_rng(seed)
    n = 150
    mach = rng.uniform(5.2, 8.8, n)
    q = rng.uniform(-1, 1, (n, 3)) * [50, 25, 20]
    with connect(ep) as service, service.open("hypersonic-halfdiamond", blend=str(1 + seed % 2)) as s:
        replies = [s.step(q=q[i], mach=mach[i]) for i in range(n)]
        y = np.array([[r.outputs[o] for o in s.outputs] for r in replies])
    np.save(out, np.concatenate([mach[:, None], q, y], axis=1), allow_pickle=False)
""")


def test_concurrent_client_processes_get_independent_exact_results(served, hypersonic_small, tmp_path):
    rom = hypersonic_small[0]
    procs = []
    for seed in range(4):
        out = tmp_path / f"client{seed}.npy"
        procs.append((seed, out, subprocess.Popen([PY, "-c", CLIENT_SCRIPT, served.endpoint, str(seed), str(out)], cwd=ROOT)))
    for _, _, p in procs:
        assert p.wait(timeout=90) == 0
    for seed, out, _ in procs:
        data = np.load(out, allow_pickle=False)
        mach, q, y = data[:, 0], data[:, 1:4], data[:, 4:]
        ref = reference(rom, mach, q, blend=str(1 + seed % 2))
        assert same_bits(y, ref.outputs)


# -- sequence semantics --------------------------------------------------------------------
@pytest.fixture
def raw(served):
    with RawClient(served.endpoint) as raw:
        yield raw


def _open(raw, served, **options):
    s = raw.open(served.instance, "hypersonic-halfdiamond", **options)
    assert "error" not in s, s
    return s


def test_a_repeated_seq_gets_the_cached_reply_and_does_not_advance(raw, served):
    s = _open(raw, served)
    first = P.encode(P.step_request(1, 0.0, [8.0], [10.0, 0.0, 0.0]))
    a = raw.step_bytes(s, first)
    b = raw.step_bytes(s, first)
    assert a == b and P.decode(a)["n"] == 1
    r2 = raw.step(s, P.step_request(2, 2e-5, [8.0], [10.0, 0.0, 0.0]))
    assert r2["seq"] == 2 and r2["n"] == 2


def test_a_gap_is_an_error_naming_the_expected_seq_and_applies_nothing(raw, served):
    s = _open(raw, served)
    raw.step(s, P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0]))
    e = raw.step(s, P.step_request(5, 0.0, [8.0], [1.0, 0.0, 0.0]))
    assert e["error"] == "seq_gap" and e["expected_seq"] == 2 and e["seq"] == 5
    assert "seq 2" in e["message"]
    assert raw.step(s, P.step_request(2, 0.0, [8.0], [1.0, 0.0, 0.0]))["n"] == 2


def test_a_retry_with_different_content_is_a_conflict_and_old_seqs_are_stale(served):
    with RawClient(served.endpoint) as raw:
        s = raw.open(served.instance, "hypersonic-halfdiamond")
        for k in range(1, 70):
            raw.step(s, P.step_request(k, 0.0, [8.0], [1.0, 0.0, 0.0]))
        e = raw.step(s, P.step_request(69, 0.0, [8.0], [2.0, 0.0, 0.0]))
        assert e["error"] == "seq_conflict" and e["expected_seq"] == 70
        e = raw.step(s, P.step_request(1, 0.0, [8.0], [1.0, 0.0, 0.0]))  # beyond the 64 cached replies
        assert e["error"] == "stale_seq" and e["expected_seq"] == 70


def test_pub_sub_retry_of_the_same_seq_is_answered_from_the_cache(served, hypersonic_small):
    rom = hypersonic_small[0]
    with connect(served.endpoint) as service, service.open(rom.name) as s:
        payload = s._request(1, 0.0, [3.0, 0.0, 0.0], None, {"mach": 8.0})
        s._pub.put(payload)
        s._pub.put(payload)  # as a client retry would
        replies = [P.decode(s._sub.recv().payload.to_bytes()) for _ in range(2)]
        assert replies[0] == replies[1] and replies[0]["n"] == 1
        s.next_seq = 2
        assert s.step(q=[3.0, 0.0, 0.0], mach=8.0).n == 2


# -- errors ------------------------------------------------------------------------
MALFORMED = [
    (b"\xc1\xc1not msgpack", "bad_message"),
    (P.encode([1, 2, 3]), "bad_message"),
    (P.encode({"v": 1, "seq": 1, "t": 0.0, "conditions": [8.0]}), "bad_message"),  # no q
    (P.encode({"v": 1, "seq": "1", "t": 0.0, "conditions": [8.0], "q": [0, 0, 0]}), "bad_message"),
    (P.encode({"v": 1, "seq": 1, "t": 0.0, "conditions": [8.0], "q": [0, "x", 0]}), "bad_message"),
    (P.encode({"v": 1, "seq": 1, "t": 0.0, "conditions": [8.0], "q": [0, 0, 0], "extra": 1}), "bad_message"),
    (P.encode({"v": 99, "seq": 1, "t": 0.0, "conditions": [8.0], "q": [0, 0, 0]}), "unsupported_version"),
    (P.encode({"seq": 1, "q": [0, 0, 0]}), "unsupported_version"),
    (P.encode({"v": 1, "seq": 1, "conditions": [8.0], "q": [0.0] * 20000}), "too_large"),
    (b"", "bad_message"),
    (P.encode(P.step_request(1, 0.0, [8.0], [float("nan"), 0.0, 0.0])), "bad_input"),
    (P.encode(P.step_request(1, 0.0, [float("inf")], [0.0, 0.0, 0.0])), "bad_input"),
    (P.encode(P.step_request(1, 0.0, [8.0], [0.0, 0.0])), "bad_input"),
    (P.encode(P.step_request(1, 0.0, [], [0.0, 0.0, 0.0])), "bad_input"),
]


def test_malformed_oversized_and_non_finite_steps_get_clear_errors_and_the_session_goes_on(raw, served, hypersonic_small):
    rom = hypersonic_small[0]
    s = _open(raw, served)
    for payload, code in MALFORMED:
        e = raw.step(s, payload)
        assert e.get("error") == code, (payload[:40], e)
        assert e["message"] and e.get("expected_seq", 1) == 1
    mach, q = hypersonic_schedule(5, seed=3, q1_out_of_box=True)
    ref = reference(rom, mach, q)
    for i in range(5):
        r = raw.step(s, P.step_request(i + 1, 0.0, [mach[i]], q[i].tolist()))
        assert same_bits(r["outputs"], ref.outputs[i])


def test_errors_in_one_session_leave_a_concurrent_session_exact(served, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = hypersonic_schedule(40, seed=4, q1_out_of_box=True)
    ref = reference(rom, mach, q)
    with RawClient(served.endpoint) as raw, connect(served.endpoint) as service, service.open(rom.name) as good:
        bad = _open(raw, served)
        out = []
        for i in range(40):
            raw.step(bad, MALFORMED[i % len(MALFORMED)][0])
            r = good.step(q=q[i], mach=mach[i])
            out.append([r.outputs[o] for o in rom.outputs])
    assert same_bits(out, ref.outputs)


def test_out_of_box_error_policy_names_the_inputs(raw, served):
    s = _open(raw, served, out_of_box="error")
    e = raw.step(s, P.step_request(1, 0.0, [9.5], [0.0, 40.0, 0.0]))
    assert e["error"] == "out_of_box" and e["inputs"] == ["mach", "q2"] and e["expected_seq"] == 1
    assert raw.step(s, P.step_request(1, 0.0, [8.0], [0.0, 10.0, 0.0]))["n"] == 1


def test_unknown_rom_session_op_and_bad_options_are_named(raw, served):
    e = raw.open(served.instance, "no-such-rom")
    assert e["error"] == "unknown_rom" and "hypersonic-halfdiamond" in e["message"]
    for opts, word in (({"variant": "Z"}, "variant"), ({"blend": "3"}, "blend"), ({"colour": "red"}, "colour")):
        e = raw.open(served.instance, "hypersonic-halfdiamond", **opts)
        assert e["error"] == "bad_option" and word in e["message"]
    e = raw.ctl(served.instance, "close", P.session_request("nope"))
    assert e["error"] == "unknown_session"
    e = raw.ctl(served.instance, "launch", P.catalog_request())
    assert e["error"] == "unknown_op"
    e = raw.ctl(served.instance, "open", b"\x00garbage")
    assert e["error"] == "bad_message"
    fake = {"keys": {"step": P.Keys().session_step(served.instance, "deadbeef")}}
    e = raw.step(fake, P.step_request(1, 0.0, [8.0], [0.0, 0.0, 0.0]))
    assert e["error"] == "unknown_session" and e["session"] == "deadbeef"


def test_open_by_content_hash_and_reset_restarts_from_rest(served, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = hypersonic_schedule(10, seed=5, q1_out_of_box=True)
    ref = reference(rom, mach, q)
    with connect(served.endpoint) as service, service.open(rom.content_hash) as s:
        first = [s.step(q=q[i], mach=mach[i]).outputs["cl"] for i in range(10)]
        s.reset()
        assert s.next_seq == 1
        again = [s.step(q=q[i], mach=mach[i]).outputs["cl"] for i in range(10)]
    assert same_bits(first, ref.outputs[:, 0]) and same_bits(again, first)


# -- lifecycle -----------------------------------------------------------------------------
KILLED_CLIENT = textwrap.dedent("""
    import sys, time
    from aerorom_client import connect
    service = connect(sys.argv[1])
    s = service.open("hypersonic-halfdiamond")
    s.step(q=[1.0, 0.0, 0.0], mach=8.0)
    print("opened", s.id, flush=True)
    time.sleep(120)
""")


def test_a_killed_clients_session_is_freed_via_liveliness(served_rom_file):
    with ServiceProcess([served_rom_file], extra=["--client-grace", "0.2"]) as svc, RawClient(svc.endpoint) as raw:
        client = subprocess.Popen([PY, "-c", KILLED_CLIENT, svc.endpoint], stdout=subprocess.PIPE, text=True, cwd=ROOT)
        try:
            line = client.stdout.readline()
            assert line.startswith("opened"), line
            sid = line.split()[1]
            assert raw.catalogs()[svc.instance]["sessions"] == 1
            client.send_signal(signal.SIGKILL)
            client.wait(timeout=10)
        finally:
            if client.poll() is None:
                client.kill()
        wait_until(lambda: raw.catalogs()[svc.instance]["sessions"] == 0, timeout=15, what="session freed")
        assert f"closed session {sid} (client_gone)" in svc.log()
        e = raw.ctl(svc.instance, "close", P.session_request(sid))
        assert e["error"] == "unknown_session"


def test_idle_sessions_are_freed_and_the_instance_caps_sessions(served_rom_file):
    extra = ["--idle-timeout", "0.5", "--max-sessions", "2"]
    with ServiceProcess([served_rom_file], extra=extra) as svc, RawClient(svc.endpoint) as raw:
        a, b = (raw.open(svc.instance, "hypersonic-halfdiamond") for _ in range(2))
        assert "session" in a and "session" in b
        e = raw.open(svc.instance, "hypersonic-halfdiamond")
        assert e["error"] == "too_many_sessions"
        wait_until(lambda: raw.catalogs()[svc.instance]["sessions"] == 0, timeout=15, what="idle sessions freed")
        assert "(idle)" in svc.log()


def test_sigterm_tells_the_sessions_undeclares_tokens_and_exits_cleanly(served_rom_file):
    svc = ServiceProcess([served_rom_file])
    try:
        with connect(svc.endpoint) as service:
            s = service.open("hypersonic-halfdiamond")
            s.step(q=[1.0, 0.0, 0.0], mach=8.0)
            z, keys = service.zenoh, service.keys
            alive = lambda k: any(r.ok is not None for r in z.liveliness().get(k, timeout=2.0))  # noqa: E731
            assert alive(keys.alive_instance(svc.instance)) and alive(s.keys["alive"])
            svc.signal(signal.SIGTERM)
            assert svc.proc.wait(timeout=20) == 0
            with pytest.raises(SessionLost) as info:
                s.step(q=[1.0, 0.0, 0.0], mach=8.0, timeout=5.0)
            assert info.value.code == "session_lost"
            assert not alive(keys.alive_instance(svc.instance)) and not alive(s.keys["alive"])
        log = svc.log()
        assert "closed session" in log and "(shutdown)" in log and "stopped" in log
        assert log.index("(shutdown)") < log.index(f"instance {svc.instance} stopped")
    finally:
        svc.stop()


def test_two_instances_behind_a_router_share_the_sessions(served_rom_file, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = hypersonic_schedule(20, seed=6, q1_out_of_box=True)
    ref = reference(rom, mach, q)
    with RouterProcess() as router:
        up = [router.endpoint]
        with ServiceProcess([served_rom_file], connect=up, instance_id="alpha") as a, \
                ServiceProcess([served_rom_file], connect=up, instance_id="beta") as b:
            with connect(router.endpoint) as service:
                wait_until(lambda: len(service.instances()) == 2, timeout=15, what="both instances visible")
                (entry,) = service.catalog()
                assert sorted(entry["instances"]) == ["alpha", "beta"]
                sessions = []
                for _ in range(6):
                    sessions.append(service.open(rom.name))
                assert {s.instance for s in sessions} == {"alpha", "beta"}
                for s in sessions:
                    y = s.run({"q": q, "mach": mach})
                    assert same_bits(y.outputs, ref.outputs)
                    assert s.keys["in"].startswith(f"aerorom/i/{s.instance}/")
                    s.reset()
                together = [service.step_many(sessions, [{"q": q[i], "mach": mach[i]}] * len(sessions))
                            for i in range(len(mach))]  # one query per instance per step
                for k in range(len(sessions)):
                    assert same_bits([[together[i][k].outputs[o] for o in rom.outputs] for i in range(len(mach))],
                                     ref.outputs)
                for s in sessions:
                    s.close()
            assert "opened session" in a.log() and "opened session" in b.log()


def test_serve_options_from_a_toml_file_and_the_zenoh_json5_file(served_rom_file, tmp_path):
    port = free_port()
    (tmp_path / "zenoh.json5").write_text('{ transport: { link: { tx: { lease: 5000 } } } }')
    (tmp_path / "serve.toml").write_text(
        f'roms = ["{served_rom_file}"]\nlisten = ["tcp/127.0.0.1:{port}"]\nprefix = "plant/a"\n'
        f'zenoh_config = "zenoh.json5"\nmax_sessions = 3\n'
    )
    cmd = [PY, "-m", "aerorom_service.serve", "--config", str(tmp_path / "serve.toml"), "--instance-id", "fromfile"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT)
    try:
        line = proc.stdout.readline()
        assert "ready" in line and "prefix plant/a" in line and "fromfile" in line
        with connect(f"tcp/127.0.0.1:{port}", prefix="plant/a") as service:
            (cat,) = service.instances().values()
            assert cat["max_sessions"] == 3
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0


def test_bad_serve_settings_are_refused_with_a_clear_message(tmp_path):
    for args, word in ((["--prefix", "a/*"], "prefix"), (["--roms", str(tmp_path / "none.arom")], "neither"),
                       (["--max-sessions", "0"], "max_sessions")):
        p = subprocess.run([PY, "-m", "aerorom_service.serve", *args, "--listen", f"tcp/127.0.0.1:{free_port()}"],
                           capture_output=True, text=True, timeout=60, cwd=ROOT)
        assert p.returncode == 2 and word in p.stderr, (args, p.stderr)


def test_every_serve_option_has_a_flag_and_a_line_in_the_protocol_doc():
    from aerorom_service.options import Options
    from aerorom_service.serve.cli import flag_of
    from aerorom_service.serve.config import declare_serve_options

    help_text = subprocess.run([PY, "-m", "aerorom_service.serve", "--help"], capture_output=True, text=True,
                               timeout=60, cwd=ROOT).stdout
    doc = (ROOT / "docs" / "protocol.md").read_text()
    for o in declare_serve_options(Options("t")).declarations():
        assert flag_of(o.name) in help_text
        assert f"`{flag_of(o.name)}`" in doc, o.name


def test_service_zenoh_config_never_scouts_and_stays_on_loopback():
    from aerorom_service.serve.config import ServeConfig

    for mode in ("peer", "client", "router"):
        conf = ServeConfig(mode=mode, listen=[] if mode == "client" else ["tcp/127.0.0.1:7447"]).zenoh()
        assert conf.get_json("scouting/multicast/enabled") == "false"
        assert conf.get_json("scouting/gossip/enabled") == "false"
        assert all("127.0.0.1" in e for e in json.loads(conf.get_json("listen/endpoints")))


# -- batching (transport-free) ----------------------------------------------------------------
def test_batched_steps_across_sessions_equal_stepping_each_alone(hypersonic_small):
    """step_batch: rounds per session, groups per ROM+options, errors per row: the bits of sim.step."""
    from aerorom_service.serve.registry import Registry
    from aerorom_service.serve.session import ServedSession, step_batch

    rom = hypersonic_small[0]
    entry = Registry([(rom, "test")]).entries()[0]
    opts = [dict(P.OPEN_OPTIONS, **o) for o in ({}, {}, {}, {"blend": "2"}, {"blend": "2"}, {"fc_variance": True},
                                                {"variant": "linear"}, {})]
    sessions = [ServedSession(f"s{k}", "c", entry, o) for k, o in enumerate(opts)]
    refs = [Simulation(rom, SimulationOptions(**o)) for o in opts]
    mach, q = hypersonic_schedule(30, seed=7, q1_out_of_box=True)
    sent = [0] * len(sessions)
    rng = np.random.default_rng(0)
    for _ in range(12):
        items, expect = [], []
        for k, s in enumerate(sessions):
            for _ in range(int(rng.integers(0, 3))):  # up to two pipelined requests of one session in a batch
                i = sent[k]
                bad = rng.random() < 0.1
                qi = [np.nan, 0.0, 0.0] if bad else q[i % 30].tolist()
                items.append((s, P.encode(P.step_request(i + 1, float(i), [float(mach[i % 30])], qi))))
                expect.append((k, i, bad))
                if not bad:
                    sent[k] += 1
        replies = [P.decode(r) for r in step_batch(items)]
        for (k, i, bad), r in zip(expect, replies):
            if bad:
                assert r["error"] == "bad_input" and r["expected_seq"] == i + 1
                continue
            ref = refs[k].step([mach[i % 30]], q[i % 30])
            assert r["seq"] == i + 1 and r["n"] == ref.n
            assert same_bits(r["outputs"], ref.outputs) and same_bits(r["fc"], ref.fc)
            assert same_bits(r["y_conv"], ref.y_conv) and same_bits(r["weights"], ref.weights)
            assert r["out_of_box"] == ref.out_of_box
            if ref.fc_variance is not None:
                assert same_bits(r["fc_variance"], ref.fc_variance)
    # a retry and a gap inside a batch
    s = sessions[0]
    last = P.encode(P.step_request(sent[0], float(sent[0] - 1), [float(mach[(sent[0] - 1) % 30])],
                                   q[(sent[0] - 1) % 30].tolist()))
    gap = P.encode(P.step_request(sent[0] + 5, 0.0, [8.0], [0.0, 0.0, 0.0]))
    r_retry, r_gap = (P.decode(r) for r in step_batch([(s, last), (s, gap)]))
    assert "error" not in r_retry and r_retry["seq"] == sent[0]  # the cached reply
    assert r_gap["error"] == "seq_gap" and r_gap["expected_seq"] == sent[0] + 1


def test_with_no_roms_the_default_rom_is_served(served_rom_file):
    port = free_port()
    env = {**os.environ, "AEROROM_DEFAULT_ROM": str(served_rom_file)}
    proc = subprocess.Popen([PY, "-m", "aerorom_service.serve", "--listen", f"tcp/127.0.0.1:{port}"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT, env=env)
    try:
        assert "ROMs: hypersonic-halfdiamond" in proc.stdout.readline()
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0


def test_a_listen_endpoint_in_use_is_a_clear_error(served, served_rom_file):
    p = subprocess.run([PY, "-m", "aerorom_service.serve", "--listen", served.endpoint, "--roms", str(served_rom_file)],
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert p.returncode == 2 and "Zenoh refused to start" in p.stderr, p.stderr
