"""The client takes only its own session's replies to the seqs it waits for (issue 18 item 1, client side).

Another Zenoh session on the same network (here a raw zenoh-python peer on
the service's loopback endpoint, scouting off) puts garbage on the victim's
out key and on wildcard out keys, replies of other sessions, replays and
forgeries of old or unknown seqs, errors without seq, and the one put of
``b"\\x80"`` on ``aerorom/i/*/s/*/in`` that issue 18 found (the service then
answered on the wildcard out key, and the client raised). The victim keeps
stepping with no error, its outputs bit-identical to the in-process
``Simulation``, and every kind of foreign message is counted in
``session.stats``. Every wait is bounded; no test asserts a timing.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading

import msgpack
import numpy as np
import pytest
import zenoh

from aerorom_client import aio, connect
from aerorom_client import protocol as P
from aerorom_client.client import DROP_REASONS
from aerorom_client.config import zenoh_config
from aerorom_client.errors import OutOfBoxRejected, ProtocolViolation
from aerorom_service.online.evaluator import Simulation, SimulationOptions

from .helpers import hypersonic_schedule, same_bits

pytestmark = pytest.mark.slow


class Hostile:
    """A raw Zenoh peer on the service's endpoint that sends what no service would."""

    def __init__(self, endpoint: str):
        self.z = zenoh.open(zenoh_config(endpoint, mode="peer"))  # multicast and gossip scouting off, loopback
        self.spy = None
        self.captured: list[bytes] = []
        self.rng = np.random.default_rng(7)

    def watch(self, out_key: str) -> None:
        """Listen to the victim's replies, to replay them later (old seqs, exact copies): only what the service
        published on the victim's key (never this session's own forgeries, some of which name the victim's
        session and pending seq and must never reach its exact key)."""
        self.out_key = out_key
        self.spy = self.z.declare_subscriber(out_key, zenoh.handlers.RingChannel(4096),
                                             allowed_origin=zenoh.Locality.REMOTE)

    def _drain_spy(self) -> None:
        while self.spy is not None:
            s = self.spy.try_recv()
            if s is None:
                return
            if str(s.key_expr) == self.out_key:
                self.captured.append(s.payload.to_bytes())

    def messages(self, sid: str, iid: str, out_key: str, pending: int, n_out: int, max_seq: int) -> list[tuple[str, bytes]]:
        """(key, payload) pairs: each one something the victim must drop (``pending`` is the seq it waits for
        next; no forged step reply names a seq in 1..max_seq, so none could pass for a real one)."""
        enc = P.encode
        wild = ["aerorom/**", "aerorom/i/*/s/*/out", f"aerorom/i/{iid}/s/*/out", f"aerorom/i/{iid}/s/{sid[:4]}$*/out",
                f"aerorom/i/$*{iid[-2:]}/s/{sid}/out", "aerorom/i/*/s/**", "**"]
        reply = {"v": 1, "seq": pending, "t": 0.0, "n": pending, "outputs": [1e9] * n_out, "fc": [1.0] * n_out,
                 "y_conv": [0.0] * n_out, "weights": [1.0, 0.0], "out_of_box": 0, "compute_us": 1.0}
        garbage = [b"\x80", b"", b"\xc1", b"\xc1L", b"\xc1" + os.urandom(8) + b"L", b"\xc1" + os.urandom(16),
                   self.rng.bytes(40), enc([1, 2, 3]), enc({"v": 2, "seq": pending}), enc(reply)[:-3],
                   msgpack.packb({"v": 1, 3: "int key"}), b"\x91" * 5000 + b"\x01"]
        forged_replies = [  # shaped like replies, for a seq nobody waits for, or malformed
            {**reply, "seq": max_seq + 1000}, {**reply, "seq": 0}, {**reply, "seq": -5}, {**reply, "seq": str(pending)},
            {**reply, "outputs": [1.0]}, {**reply, "fc": ["x"] * n_out}, {**reply, "session": "deadbeef0000"},
            {k: v for k, v in reply.items() if k != "y_conv"}, {**reply, "weights": None}, {**reply, "t": "now"},
            {**reply, "seq": True}, {"v": 1, "seq": pending},
        ]
        forged_errors = [
            {"v": 1, "error": "seq_gap", "message": "forged", "seq": pending, "expected_seq": 1, "session": "deadbeef0000"},
            {"v": 1, "error": "internal", "message": "forged, no session, no seq"},
            {"v": 1, "error": "internal", "message": "forged", "seq": pending},  # no session
            {"v": 1, "error": "unknown_session", "message": "forged", "session": "*"},
            {"v": 1, "error": "seq_conflict", "message": "forged", "seq": max_seq + 7, "session": sid},  # not awaited
            {"v": 1, "error": "internal", "message": "forged", "seq": "1", "session": sid},
            {"v": 1, "error": "internal", "message": "forged", "seq": pending, "session": sid, "code": "x"},
            {"v": 1, "event": "closed", "session": "deadbeef0000", "reason": "idle", "message": "forged"},
            {"v": 1, "event": "opened", "session": sid, "message": "forged"},
        ]
        # an error naming the victim's session without seq: the client asks the service, which answers the step
        unconfirmed = [{"v": 1, "error": "unknown_session", "message": "forged, no seq", "session": sid},
                       {"v": 1, "error": "not_recording", "message": "forged, no seq", "session": sid}]
        out: list[tuple[str, bytes]] = []
        for data in garbage + [enc(m) for m in forged_replies + forged_errors + unconfirmed]:
            out.append((out_key, data))
        # whatever names the session, the real event included, counts for nothing on another key
        named = [enc({"v": 1, "event": "closed", "session": sid, "reason": "idle", "message": "forged"}),
                 enc({"v": 1, "error": "seq_gap", "message": "forged", "seq": pending, "session": sid}),
                 enc(reply), b"\x80"]
        for k, key in enumerate(wild):
            out += [(key, d) for d in named] + [(key, garbage[k % len(garbage)])]
        # issue 18's trigger, and malformed requests on the victim's own in key (the service answers those on
        # the victim's out key with a bad_message naming the session, without seq)
        out += [("aerorom/i/*/s/*/in", b"\x80"), (f"aerorom/i/{iid}/s/*/in", b"\x80"),
                (out_key[: -len("out")] + "in", b"\x80"), (out_key[: -len("out")] + "in", enc({"v": 1}))]
        # replays of the victim's real replies: exact copies of seqs it has had
        self._drain_spy()
        for data in self.captured[-5:]:
            out += [(out_key, data), ("aerorom/**", data)]
        return out

    def barrage(self, session, pending: int, max_seq: int) -> None:
        for key, data in self.messages(session.id, session.instance, session.keys["out"], pending,
                                       len(session.outputs), max_seq):
            self.z.put(key, data)

    @contextlib.contextmanager
    def flooding(self, session, max_seq: int):
        """Barrages from a thread, as fast as they go, while the block runs."""
        stop = threading.Event()
        rounds = [0]

        def loop():
            while not stop.is_set():
                self.barrage(session, session.next_seq, max_seq)
                rounds[0] += 1
                stop.wait(0.002)

        th = threading.Thread(target=loop, daemon=True)
        th.start()
        try:
            yield rounds
        finally:
            stop.set()
            th.join(timeout=10)

    def close(self) -> None:
        self.z.close()

    def __enter__(self) -> "Hostile":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def _check_stats(stats: dict, reasons=DROP_REASONS) -> None:
    assert stats["dropped"] == sum(stats[r] for r in DROP_REASONS)
    for r in reasons:
        assert stats[r] > 0, (r, stats)  # the hostile messages did reach the victim's subscriber, and were dropped


def test_a_healthy_session_steps_through_hostile_replies_bit_for_bit(own_service, hypersonic_small):
    rom = hypersonic_small[0]
    n, n_run = 40, 160
    mach, q = hypersonic_schedule(n + n_run, seed=3)
    ref = Simulation(rom).run(mach[:, None], q)
    max_seq = n + n_run
    with connect(own_service.endpoint, timeout=10) as service, Hostile(own_service.endpoint) as h:
        s = service.open(rom.name)
        h.watch(s.keys["out"])
        steps = []
        for i in range(n):
            h.barrage(s, i + 1, max_seq)
            steps.append(s.step(t=i * rom.dt, q=q[i], mach=mach[i]))
        with h.flooding(s, max_seq) as rounds:
            run = s.run({"q": q[n:], "mach": mach[n:], "t": np.arange(n, n + n_run) * rom.dt})
        assert rounds[0] > 0
        h.barrage(s, n + n_run + 1, max_seq)
        last = s.step(t=0.0, q=[0.0, 0.0, 0.0], mach=8.0)  # takes in what the last barrage left
        stats = dict(s.stats)
        s.close()
    for i, r in enumerate(steps):
        assert r.seq == i + 1 and r.n == i + 1
        assert same_bits([r.outputs[o] for o in rom.outputs], ref.outputs[i])
        assert same_bits([r.fc[o] for o in rom.outputs], ref.fc[i])
        assert same_bits([r.y_conv[o] for o in rom.outputs], ref.y_conv[i])
        assert same_bits(r.weights, ref.weights[i]) and r.out_of_box == ref.out_of_box[i]
    assert run.seq.tolist() == list(range(n + 1, n + n_run + 1))
    assert same_bits(run.outputs, ref.outputs[n:]) and same_bits(run.fc, ref.fc[n:])
    assert same_bits(run.y_conv, ref.y_conv[n:]) and same_bits(run.weights, ref.weights[n:])
    assert last.seq == n + n_run + 1
    _check_stats(stats)


def test_an_asyncio_session_steps_through_hostile_replies_bit_for_bit(own_service, hypersonic_small):
    rom = hypersonic_small[0]
    n, n_run = 20, 60
    mach, q = hypersonic_schedule(n + n_run, seed=4)
    ref = Simulation(rom, SimulationOptions(blend="2")).run(mach[:, None], q)
    max_seq = n + n_run

    async def main(h: Hostile):
        async with await aio.connect(own_service.endpoint, timeout=10) as service:
            s = await service.open(rom.name, blend="2")
            h.watch(s.keys["out"])
            steps = []
            for i in range(n):
                h.barrage(s, i + 1, max_seq)
                steps.append(await s.step(t=i * rom.dt, q=q[i], mach=mach[i]))
            with h.flooding(s, max_seq):
                run = await s.run({"q": q[n:], "mach": mach[n:]})
            h.barrage(s, n + n_run + 1, max_seq)
            await s.step(q=[0.0, 0.0, 0.0], mach=8.0)
            stats = dict(s.stats)
            await s.close()
            return steps, run, stats

    with Hostile(own_service.endpoint) as h:
        steps, run, stats = asyncio.run(asyncio.wait_for(main(h), 300))
    assert [r.seq for r in steps] == list(range(1, n + 1))
    assert same_bits([[r.outputs[o] for o in rom.outputs] for r in steps], ref.outputs[:n])
    assert same_bits(run.outputs, ref.outputs[n:]) and same_bits(run.fc, ref.fc[n:])
    _check_stats(stats)


def test_rpc_and_batched_steps_are_not_disturbed_by_hostile_traffic(own_service, hypersonic_small):
    rom = hypersonic_small[0]
    n = 30
    mach, q = hypersonic_schedule(n, seed=5)
    ref = Simulation(rom).run(mach[:, None], q)
    with connect(own_service.endpoint, timeout=10) as service, Hostile(own_service.endpoint) as h:
        a = service.open(rom.name, rpc=True)
        b = service.open(rom.name)
        with h.flooding(a, n), h.flooding(b, n):
            got_a, got_b = [], []
            for i in range(n):
                got_a.append(a.step(q=q[i], mach=mach[i]))
                got_b.append(service.step_many([b], [{"q": q[i], "mach": mach[i]}])[0])
        a.close()
        b.close()
    for got in (got_a, got_b):
        assert [r.seq for r in got] == list(range(1, n + 1))
        assert same_bits([[r.outputs[o] for o in rom.outputs] for r in got], ref.outputs)


def test_errors_of_the_session_for_its_step_are_still_raised(own_service, hypersonic_small):
    """With seq (out_of_box under 'error'), and without seq once the service confirms it (too_large)."""
    rom = hypersonic_small[0]
    with connect(own_service.endpoint, timeout=10) as service, Hostile(own_service.endpoint) as h:
        s = service.open(rom.name, out_of_box="error")
        h.barrage(s, 1, 10)
        with pytest.raises(OutOfBoxRejected) as e:
            s.step(q=[1.0, 0.0, 0.0], mach=9.5)
        assert e.value.details["seq"] == 1 and e.value.details["session"] == s.id
        with pytest.raises(ProtocolViolation) as e:  # the service answers it on the out key without seq
            s.step(q=[0.0] * 20000, mach=8.0)
        assert e.value.code == "too_large" and e.value.details["session"] == s.id
        h.barrage(s, 1, 10)
        r = s.step(q=[1.0, 0.0, 0.0], mach=8.0)  # refused steps left the session where it was
        assert r.seq == 1 and same_bits(list(r.outputs.values()), Simulation(rom).step([8.0], [1.0, 0.0, 0.0]).outputs)
        s.close()


def test_a_refusal_confirmed_by_query_does_not_answer_the_corrected_retry(own_service, hypersonic_small):
    """An error without seq naming the session, then a refused step: the client asks the step queryable,
    raises the refusal, and the refusal of the copy it had published (errors are not cached) must not be
    taken for the answer to the corrected step under the same seq (sync step and run, asyncio step)."""
    rom = hypersonic_small[0]
    ref = Simulation(rom, SimulationOptions(out_of_box="error")).run(np.full((3, 1), 8.0), np.ones((3, 3)))

    def forge(service, s) -> None:  # from the victim's own Zenoh session: in its ring before the step is sent
        service.zenoh.put(s.keys["out"], P.encode({"v": 1, "error": "unknown_session", "message": "forged, no seq",
                                                   "session": s.id}))

    with connect(own_service.endpoint, timeout=10) as service:
        s = service.open(rom.name, out_of_box="error")
        forge(service, s)
        with pytest.raises(OutOfBoxRejected):
            s.step(q=[1.0, 1.0, 1.0], mach=9.5)
        r = s.step(q=[1.0, 1.0, 1.0], mach=8.0)
        assert r.seq == 1 and same_bits(list(r.outputs.values()), ref.outputs[0])
        forge(service, s)
        with pytest.raises(OutOfBoxRejected) as e:
            s.run({"q": np.ones((2, 3)), "mach": [9.5, 8.0]})
        assert e.value.details["completed"] == 0
        run = s.run({"q": np.ones((2, 3)), "mach": [8.0, 8.0]})
        assert run.seq.tolist() == [2, 3] and same_bits(run.outputs, ref.outputs[1:])
        assert s.stats["unexpected_seq"] >= 2  # the two refusals left over, dropped
        s.close()

    async def main():
        async with await aio.connect(own_service.endpoint, timeout=10) as service:
            s = await service.open(rom.name, out_of_box="error")
            forge(service.sync, s)
            with pytest.raises(OutOfBoxRejected):
                await s.step(q=[1.0, 1.0, 1.0], mach=9.5)
            r = await s.step(q=[1.0, 1.0, 1.0], mach=8.0)
            assert r.seq == 1 and same_bits(list(r.outputs.values()), ref.outputs[0])
            await s.close()

    asyncio.run(asyncio.wait_for(main(), 120))
