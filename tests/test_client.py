"""The client library against a service process: the issue's API, timeouts and retries, typed errors, asyncio, reconnection."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess

import numpy as np
import pytest

from aerorom_client import aio, connect, errors
from aerorom_client.config import zenoh_config
from aerorom_service.online.evaluator import Simulation, SimulationOptions

from .helpers import same_bits
from .service_helpers import PY, ROOT, ServiceProcess, free_port, wait_until

pytestmark = pytest.mark.slow


def inputs(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    return np.linspace(6.2, 8.4, n), rng.uniform(-1, 1, (n, 3)) * [40, 20, 15]


def test_the_issue_example_works_as_written(served, hypersonic_small):
    rom = hypersonic_small[0]
    ref = Simulation(rom).step({"mach": 8.0}, [1.0, 0.0, 0.0])
    with connect(served.endpoint) as service:
        roms = service.catalog()
        with service.open(roms[0]["id"]) as session:
            r = session.step(t=0.0, q=[1.0, 0.0, 0.0], mach=8.0)
            assert r.outputs["cd"] == ref.outputs[rom.outputs.index("cd")]
            assert r.fc["cd"] == ref.fc[rom.outputs.index("cd")]
            assert r.seq == 1 and session.next_seq == 2
            assert session.step(t=2e-5, q=np.array([1.0, 0.0, 0.0]), conditions={"mach": 8.0}).seq == 2
            assert session.step(t=4e-5, q=(1, 0, 0), conditions=[8]).seq == 3


def test_the_client_imports_only_zenoh_msgpack_numpy_and_the_stdlib():
    code = ("import sys, aerorom_client, aerorom_client.aio, aerorom_client.config; "
            "print(sorted({m.split('.')[0] for m in sys.modules}))")
    mods = json.loads(subprocess.run([PY, "-c", code], capture_output=True, text=True, timeout=60,
                                     cwd=ROOT).stdout.replace("'", '"'))
    for banned in ("aerorom_service", "smt", "scipy", "rerun", "sklearn", "mcap", "matplotlib"):
        assert banned not in mods


def test_zenoh_configs_of_the_client_never_scout_and_stay_on_loopback():
    for mode in ("client", "peer"):
        conf = zenoh_config("tcp/127.0.0.1:7447", mode=mode)
        assert conf.get_json("scouting/multicast/enabled") == "false"
        assert conf.get_json("scouting/gossip/enabled") == "false"
        listen = json.loads(conf.get_json("listen/endpoints"))
        assert listen == ([] if mode == "client" else ["tcp/127.0.0.1:0"])
        assert json.loads(conf.get_json("connect/endpoints")) == ["tcp/127.0.0.1:7447"]


def test_typed_errors_carry_the_service_code_and_leave_the_session_usable(served, hypersonic_small):
    rom = hypersonic_small[0]
    with connect(served.endpoint) as service:
        with pytest.raises(errors.UnknownRomError) as e:
            service.open("nope")
        assert e.value.code == "unknown_rom"
        with pytest.raises(errors.OptionRejected):
            service.open(rom.name, variant="Z")
        with service.open(rom.name, out_of_box="error") as s:
            with pytest.raises(errors.InputRejected) as e:
                s.step(q=[float("nan"), 0.0, 0.0], mach=8.0)
            assert e.value.code == "bad_input" and e.value.details["expected_seq"] == 1 and "q1" in e.value.message
            with pytest.raises(errors.OutOfBoxRejected) as e:
                s.step(q=[0.0, 0.0, 0.0], mach=9.9)
            assert e.value.inputs == ["mach"]
            assert s.next_seq == 1
            r = s.step(q=[1.0, 0.0, 0.0], mach=8.0)
            assert r.seq == 1 and r.outputs["cl"] == Simulation(rom).step([8.0], [1.0, 0.0, 0.0]).outputs[0]


def test_a_run_stops_at_a_refused_row_and_can_go_on_from_there(served, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = inputs(30, seed=1)
    ref = Simulation(rom).run(mach[:, None], q)
    bad = q.copy()
    bad[12, 1] = np.inf
    with connect(served.endpoint) as service, service.open(rom.name) as s:
        with pytest.raises(errors.InputRejected) as e:
            s.run({"q": bad, "mach": mach}, window=8)
        assert e.value.details["completed"] == 12 and s.next_seq == 13
        rest = s.run({"q": q[12:], "mach": mach[12:]})
        assert rest.seq[0] == 13
        head = s  # the first 12 replies were dropped with the error; compare the tail
    assert same_bits(rest.outputs, ref.outputs[12:])
    assert head.next_seq == 31


def test_a_timed_out_step_retries_the_same_seq_and_is_applied_once(served_rom_file, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = inputs(6, seed=2)
    ref = Simulation(rom).run(mach[:, None], q)
    with ServiceProcess([served_rom_file]) as svc, connect(svc.endpoint) as service:
        s = service.open(rom.name, retry_interval=0.2)
        assert same_bits(list(s.step(q=q[0], mach=mach[0]).outputs.values()), ref.outputs[0])
        svc.signal(signal.SIGSTOP)
        try:
            with pytest.raises(errors.StepTimeout) as e:
                s.step(t=1.0, q=q[1], mach=mach[1], timeout=0.8)
            assert e.value.code == "timeout" and s.next_seq == 2
        finally:
            svc.signal(signal.SIGCONT)
        r = s.step(t=1.0, q=q[1], mach=mach[1])  # the same seq 2: applied once, whichever copy came first
        assert r.seq == 2 and r.n == 2
        out = [r] + [s.step(q=q[i], mach=mach[i]) for i in range(2, 6)]
        assert same_bits([[x.outputs[o] for o in rom.outputs] for x in out], ref.outputs[1:])
        s.close()

        async def the_same_in_asyncio():
            a = await aio.AsyncService(service).open(rom.name, retry_interval=0.2)
            await a.step(q=q[0], mach=mach[0])
            svc.signal(signal.SIGSTOP)
            try:
                with pytest.raises(errors.StepTimeout):
                    await a.step(t=1.0, q=q[1], mach=mach[1], timeout=0.8)
            finally:
                svc.signal(signal.SIGCONT)
            r = await a.step(t=1.0, q=q[1], mach=mach[1])
            await a.close()
            return r

        r = asyncio.run(the_same_in_asyncio())
        assert r.seq == 2 and r.n == 2 and same_bits([r.outputs[o] for o in rom.outputs], ref.outputs[1])


def test_asyncio_sessions_give_the_same_bits_as_sync_ones(served, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = inputs(25, seed=3)
    ref = Simulation(rom, SimulationOptions(blend="2")).run(mach[:, None], q)

    async def main():
        async with await aio.connect(served.endpoint) as service:
            roms = await service.catalog()
            async with await service.open(roms[0]["id"], blend="2") as a, await service.open(roms[0]["id"], blend="2") as b:
                steps = [await a.step(t=i * rom.dt, q=q[i], mach=mach[i]) for i in range(10)]
                run = await b.run({"q": q, "mach": mach}, window=4)
                tail = await a.run({"q": q[10:], "mach": mach[10:]})
                with pytest.raises(errors.InputRejected):
                    await a.step(q=[np.nan, 0, 0], mach=7.0)
                return steps, run, tail

    steps, run, tail = asyncio.run(main())
    assert same_bits([[r.outputs[o] for o in rom.outputs] for r in steps], ref.outputs[:10])
    assert same_bits(run.outputs, ref.outputs) and same_bits(tail.outputs, ref.outputs[10:])


def test_no_service_is_a_typed_error_after_the_timeout():
    with pytest.raises(errors.NoServiceError) as e:
        connect(f"tcp/127.0.0.1:{free_port()}", timeout=1.0)
    assert e.value.code == "no_service"


def test_after_a_service_restart_the_client_reconnects_and_reopens(served_rom_file, hypersonic_small):
    rom = hypersonic_small[0]
    port = free_port()
    svc = ServiceProcess([served_rom_file], port=port)
    try:
        with connect(svc.endpoint) as service:
            s = service.open(rom.name)
            first = s.step(q=[2.0, 0.0, 0.0], mach=7.0)
            assert svc.stop() == 0
            with pytest.raises(errors.SessionLost):
                s.step(q=[2.0, 0.0, 0.0], mach=7.0, timeout=5.0)
            svc = ServiceProcess([served_rom_file], port=port)
            wait_until(lambda: service.instances(timeout=1.0), timeout=20, what="reconnected")
            s2 = s.reopen()
            assert s2.instance == svc.instance and s2.next_seq == 1
            again = s2.step(q=[2.0, 0.0, 0.0], mach=7.0)
            assert again.outputs == first.outputs
            s2.close()
    finally:
        svc.stop()


def test_step_many_steps_several_sessions_in_one_message_with_the_same_bits(served, hypersonic_small):
    rom = hypersonic_small[0]
    mach, q = inputs(12, seed=4)
    options = [{}, {"blend": "2"}, {"variant": "linear"}, {}]
    refs = [Simulation(rom, SimulationOptions(**o)).run(mach[:, None], q) for o in options]
    with connect(served.endpoint) as service:
        sessions = [service.open(rom.name, **o) for o in options]
        got = []
        for i in range(12):
            got.append(service.step_many(sessions, [{"t": i * rom.dt, "q": q[i], "mach": mach[i]}] * len(sessions)))
        for k, s in enumerate(sessions):
            assert s.next_seq == 13
            assert same_bits([[got[i][k].outputs[o] for o in rom.outputs] for i in range(12)], refs[k].outputs)
        with pytest.raises(errors.InputRejected) as e:
            service.step_many(sessions[:2], [{"q": [np.nan, 0, 0], "mach": 7.0}, {"q": q[0], "mach": mach[0]}])
        results = e.value.details["results"]
        assert isinstance(results[0], errors.InputRejected) and results[1].seq == 13
        assert sessions[0].next_seq == 13 and sessions[1].next_seq == 14
        with pytest.raises(ValueError):
            service.step_many([sessions[0], sessions[0]], [{"q": q[0], "mach": 7.0}] * 2)
        for s in sessions:
            s.close()
