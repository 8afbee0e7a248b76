"""Fuzz a running service over Zenoh with malformed and hostile messages (docs/reliability.md).

``python -m tools.fuzz --messages 100000`` starts an
``aerorom serve`` child process on a free loopback port (scouting off), opens
a *fuzz* session and a *reference* session, and then, from one thread, sends
hostile messages (truncated, wrong types, wrong lengths, NaN/Inf, huge
arrays, oversized payloads, unknown sessions, replayed and skipped ``seq``,
bad control and batch queries, random bytes) while another thread steps the
reference session through ``aerorom_client`` with ordinary inputs.

Every message must be answered, and answered with what the protocol says:
each generator names the error codes it allows (or a step reply); anything
else is a *mismatch*. At the end the service process must still be alive,
its log must hold no traceback, and the reference session's outputs must
equal an in-process :class:`Simulation` of the same inputs bit for bit.

A share of the messages (``--hostile-fraction``) are *hostile peer* cases
(docs/reliability.md, "Hostile peers"), sent from a second, attacker's Zenoh
session: puts and queries on keys with a wildcard (``*``, ``**``) or a ``$*``
chunk in every key position, or naming an unknown session (a put must go
unanswered and apply nothing: the next ordinary step on the fuzz session must
be answered first and exactly; a query must get no reply at all); floods of
``ctl/op$*`` queries (none answered, and a catalog query right after them is);
puts larger than Zenoh's receive limit (unanswered; the session goes on); and
session floods by one client id, with and without a liveliness token (exactly
``--max-sessions-per-client`` opened, the rest ``too_many_sessions``, all of
them closed again).

No pickle, nothing leaves 127.0.0.1; the run is bounded by ``--messages``.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import os
import random
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh

from aerorom_client import protocol as P
from aerorom_client.config import zenoh_config

from aerorom_service.serve.config import zenoh_rx_limit

__all__ = ["Fuzzer", "FuzzReport", "run", "main"]

SERVICE_CODES = frozenset(c for c, (where, _) in P.ERROR_CODES.items() if where == "service")
OK = "ok"  # a step reply
#: the fuzzed instance's --max-sessions-per-client (the session floods open one more than this, and two)
FLOOD_QUOTA = 6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FuzzReport:
    def __init__(self) -> None:
        self.messages = 0
        self.by_kind: collections.Counter = collections.Counter()
        self.by_answer: collections.Counter = collections.Counter()
        self.mismatches: list[str] = []
        self.unanswered = 0
        self.reference_steps = 0
        self.reference_equal = None
        self.service_alive = None
        self.tracebacks = 0
        self.elapsed = 0.0

    @property
    def ok(self) -> bool:
        return (not self.mismatches and self.unanswered == 0 and self.reference_equal is True
                and self.service_alive is True and self.tracebacks == 0 and self.by_answer.get("internal", 0) == 0)

    def as_dict(self) -> dict:
        return {
            "messages": self.messages, "elapsed_s": round(self.elapsed, 1),
            "answers": dict(sorted(self.by_answer.items())), "kinds": dict(sorted(self.by_kind.items())),
            "mismatches": len(self.mismatches), "first_mismatches": self.mismatches[:10],
            "unanswered": self.unanswered, "reference_steps": self.reference_steps,
            "reference_bit_equal": self.reference_equal, "service_alive": self.service_alive,
            "tracebacks_in_service_log": self.tracebacks, "ok": self.ok,
        }


class Fuzzer:
    """Hostile messages for one fuzz session; each ``(kind, transport, key/payload, allowed answers)``."""

    def __init__(self, rng: random.Random, session: dict, catalog_rom: dict, iid: str, keys: P.Keys,
                 max_bytes: int):
        self.rng = rng
        self.session = session
        self.rom = catalog_rom
        self.iid = iid
        self.keys = keys
        self.max_bytes = max_bytes
        self.nc = len(catalog_rom["conditions"])
        self.nm = len(catalog_rom["modes"])
        self.box = catalog_rom["box"]
        self.next_seq = 1
        self.applied: dict[int, bytes] = {}  # seq -> request bytes (the last reply_cache are cached)
        self.cache = 64

    # -- building blocks --------------------------------------------------------------
    def inside(self) -> tuple[list, list]:
        r = self.rng
        names_c, names_m = self.rom["conditions"], self.rom["modes"]
        c = [r.uniform(*self.box[n]) for n in names_c]
        q = [r.uniform(*self.box[n]) for n in names_m]
        return c, q

    def valid(self, seq: int | None = None) -> bytes:
        c, q = self.inside()
        return P.encode(P.step_request(self.next_seq if seq is None else seq, self.rng.random(), c, q))

    def junk_value(self, depth: int = 0):
        r = self.rng
        choice = r.randrange(12 if depth < 2 else 9)
        makers = [lambda: None, lambda: True, lambda: False, lambda: r.randrange(-2**63, 2**63),
                  lambda: r.random() * 1e300, lambda: float("nan"), lambda: "x" * r.randrange(20),
                  lambda: b"\x00" * r.randrange(20), lambda: msgpack.ExtType(r.randrange(128), b"ab"),
                  lambda: [self.junk_value(depth + 1) for _ in range(r.randrange(4))],
                  lambda: {str(r.randrange(9)): self.junk_value(depth + 1) for _ in range(r.randrange(3))},
                  lambda: {"v": 1, "seq": self.junk_value(depth + 1)}]
        return makers[choice]()

    # -- the hostile step requests: (kind, bytes, allowed answers) --------------------------
    def step_message(self) -> tuple[str, bytes, frozenset]:
        r, nxt = self.rng, self.next_seq
        k = r.randrange(22)
        c, q = self.inside()
        bad = frozenset(("bad_message",))
        if k == 0:
            return "random_bytes", bytes(r.randrange(256) for _ in range(r.randrange(64))), \
                frozenset(("bad_message", "unsupported_version"))
        if k == 1:
            full = self.valid()
            cut = r.randrange(len(full))
            return "truncated", full[:cut], frozenset(("bad_message", "unsupported_version"))
        if k == 2:
            return "not_a_map", msgpack.packb(r.choice([[1, 2], 7, "step", None, 1.5, b"\x01"]), use_bin_type=True), bad
        if k == 3:
            v = r.choice([0, 2, -1, 2**40, "1", 1.0, True, None, [1]])
            msg = {**P.step_request(nxt, 0.0, c, q), "v": v}
            return "wrong_version", msgpack.packb(msg, use_bin_type=True), frozenset(("unsupported_version",))
        if k == 4:
            msg = P.step_request(nxt, 0.0, c, q)
            del msg["v"]
            return "no_version", P.encode(msg), frozenset(("unsupported_version",))
        if k == 5:
            msg = {**P.step_request(nxt, 0.0, c, q), r.choice(["Q", "extra", "seqs", ""]): 1}
            return "unknown_field", P.encode(msg), bad
        if k == 6:
            seq = r.choice([0, -1, -2**63, "1", 1.0, float(nxt), True, None, [nxt], 2**64 - 1])
            return "bad_seq_type", msgpack.packb({**P.step_request(1, 0.0, c, q), "seq": seq}, use_bin_type=True), \
                frozenset(("bad_message", "seq_gap"))  # 2**64-1 is a (huge) integer: a gap
        if k == 7:
            field = r.choice(["conditions", "q"])
            val = r.choice([None, "abc", {"a": 1}, 1.0, [None], [[1.0]], [True], ["1"], [b"x"],
                            [msgpack.ExtType(1, b"")]])
            msg = {**P.step_request(nxt, 0.0, c, q), field: val}
            return "bad_array_type", msgpack.packb(msg, use_bin_type=True), bad
        if k == 8:
            msg = {**P.step_request(nxt, 0.0, c, q), "t": r.choice(["0", None, [0.0], True])}
            return "bad_t", msgpack.packb(msg, use_bin_type=True), bad
        if k == 9:
            which = r.choice(["conditions", "q"])
            n = r.choice([0, 1, self.nm - 1, self.nm + 1, self.nc + 1, 1000])
            msg = {**P.step_request(nxt, 0.0, c, q), which: [r.uniform(-1, 1) for _ in range(n)]}
            expected = frozenset(("bad_input",)) if len(msg["conditions"]) != self.nc or len(msg["q"]) != self.nm \
                else frozenset((OK,))
            return "wrong_length", P.encode(msg), expected
        if k == 10:
            bad_x = r.choice([math.nan, math.inf, -math.inf])
            c2, q2 = list(c), list(q)
            tgt = c2 if (r.random() < 0.5 and c2) else q2
            tgt[r.randrange(len(tgt))] = bad_x
            return "non_finite", P.encode(P.step_request(nxt, 0.0, c2, q2)), frozenset(("bad_input",))
        if k == 11:
            n = self.max_bytes // 9 + r.randrange(1, 2000)
            msg = P.step_request(nxt, 0.0, c, [0.5] * n)
            return "huge_array", P.encode(msg), frozenset(("too_large",))
        if k == 12:
            return "oversized_bytes", os.urandom(self.max_bytes + r.randrange(1, 4096)), frozenset(("too_large",))
        if k == 13:
            return "skipped_seq", self.valid(nxt + r.randrange(1, 1000)), frozenset(("seq_gap",))
        if k == 14 and self.applied:
            seq = r.choice(list(self.applied))
            cached = seq > nxt - 1 - self.cache
            return "replayed_same", self.applied[seq], frozenset((OK,) if cached else ("stale_seq",))
        if k == 15 and self.applied:
            seq = r.choice(list(self.applied))
            cached = seq > nxt - 1 - self.cache
            payload = self.valid(seq)
            return "replayed_different", payload, frozenset(("seq_conflict",) if cached else ("stale_seq",))
        if k == 16:
            # msgpack bombs: deep nesting, huge declared lengths with no data, junk values in fields
            bomb = r.choice([b"\x91" * r.randrange(100, 5000) + b"\x01", b"\xdd\xff\xff\xff\xff",
                             b"\xdf\xff\xff\xff\xff", b"\xdb\xff\xff\xff\xff", b"\xc6\xff\xff\xff\xff",
                             b"\x81\x01\x02", b"\xc1", b"\x80\x80"])
            return "msgpack_bomb", bomb, frozenset(("bad_message", "unsupported_version"))
        if k == 17:
            msg = {"v": 1, "seq": self.junk_value(), "t": self.junk_value(), "q": self.junk_value()}
            return "junk_fields", msgpack.packb(msg, use_bin_type=True), frozenset(("bad_message", "seq_gap", "bad_input",
                                                                                   "stale_seq", "seq_conflict", OK))
        if k == 18:
            out_c = [self.box[n][1] * 10 + 1 for n in self.rom["conditions"]]
            return "out_of_box", P.encode(P.step_request(nxt, 0.0, out_c, q)), frozenset((OK,))  # clamp policy
        if k == 19:
            huge = r.choice([1e308, -1e308, 5e-324, 0.0, -0.0])
            return "extreme_finite", P.encode(P.step_request(nxt, 0.0, c, [huge] * self.nm)), frozenset((OK,))
        # k >= 20 (or an empty history): an ordinary step, so seq moves on
        return "valid", self.valid(), frozenset((OK,))

    def note_reply(self, kind: str, payload: bytes, reply: dict) -> None:
        """Track the session's next seq from what the service answered."""
        if "error" not in reply and reply.get("seq") == self.next_seq:
            self.applied[self.next_seq] = payload
            self.next_seq += 1
        elif "expected_seq" in reply and type(reply["expected_seq"]) is int:
            self.next_seq = reply["expected_seq"]

    # -- control and batch queries and unknown sessions ----------------------------------
    def other_message(self) -> tuple[str, str, bytes | None, frozenset]:
        r, keys, iid = self.rng, self.keys, self.iid
        k = r.randrange(8)
        if k == 0:
            op = r.choice(["open", "close", "reset", "catalog"])
            payload = r.choice([b"", b"\xc1", os.urandom(r.randrange(40)),
                                msgpack.packb({"v": 1, **{str(r.randrange(5)): self.junk_value()}}, use_bin_type=True),
                                msgpack.packb({"v": 2}, use_bin_type=True)])
            allowed = {"bad_message", "unsupported_version", "bad_option"}
            if op == "catalog":
                allowed.add(OK)
            return f"ctl_{op}_junk", keys.ctl(iid, op), payload, frozenset(allowed)
        if k == 1:
            msg = P.open_request(r.choice([self.rom["id"], "no-such-rom", "x" * 300]), "fuzz",
                                 {r.choice(["variant", "blend", "out_of_box", "bogus"]): r.choice(["Z", 3, None, True])})
            return "ctl_open_bad_options", keys.ctl(iid, "open"), msgpack.packb(msg, use_bin_type=True), \
                frozenset(("bad_option", "unknown_rom"))
        if k == 2:
            sid = r.choice(["nope", "0" * 12, "../..", "x" * 200, ""])
            op = r.choice(["close", "reset"])
            return f"ctl_{op}_unknown_session", keys.ctl(iid, op), P.encode(P.session_request(sid)), \
                frozenset(("unknown_session", "bad_message"))
        if k == 3:
            return "ctl_unknown_op", keys.ctl(iid, r.choice(["delete", "exec", "shutdown", "x"])), P.encode({"v": 1}), \
                frozenset(("unknown_op",))
        if k == 4:
            payload = r.choice([os.urandom(r.randrange(50)), P.encode({"v": 1, "steps": "x"}),
                                P.encode({"v": 1, "steps": [[1, b""]]}), P.encode({"v": 1, "steps": [["a"]]}),
                                P.encode({"v": 1, "steps": [["s", b"x"]] * 1000})])
            return "batch_junk", keys.batch(iid), payload, frozenset(("bad_message", "unsupported_version", "too_large"))
        if k == 5:
            # a batch of unknown sessions and junk entries: a reply per entry, never another session's step
            n = r.randrange(1, 6)
            entries = [[r.choice(["nope", "ffffffffffff"]), os.urandom(r.randrange(30))] for _ in range(n)]
            return "batch_unknown_sessions", keys.batch(iid), P.encode({"v": 1, "steps": entries}), frozenset(("batch",))
        if k == 6:
            sid = r.choice(["nope", "ffffffffffff", "a-b_c"])
            return "step_unknown_session", keys.session_step(iid, sid), self.valid(), frozenset(("unknown_session",))
        return "step_query_no_payload", self.session["keys"]["step"], None, frozenset(("bad_message", "unsupported_version"))


def hostile_keys(prefix: str, iid: str, sid: str, leaf: str) -> list[str]:
    """``{prefix}/i/{iid}/s/{sid}/{leaf}`` with a wildcard or ``$*`` chunk in each key position, and unknown ids."""
    chunks = [prefix, "i", iid, "s", sid, leaf]
    out = []
    for k, c in enumerate(chunks):
        for w in ("*", f"{c[:1]}$*", "**"):
            out.append("/".join([*chunks[:k], w, *chunks[k + 1:]]))
    out += [f"{prefix}/**", "**", f"{prefix}/i/{iid}/s/{sid}$*/{leaf}", f"{prefix}/i/{iid}/s/{sid}/{leaf}$*",
            f"{prefix}/i/{iid}/s/{sid}/{leaf}/**"]
    return out


def _answer(reply: dict) -> str:
    if "error" in reply:
        return str(reply["error"])
    if "replies" in reply:
        return "batch"
    if "seq" in reply and "outputs" in reply:
        return OK
    if "roms" in reply:
        return OK
    return "other"


def _reference_thread(endpoint: str, rom_id: str, rom, stop: threading.Event, out: dict) -> None:
    """Step a reference session with ordinary inputs until ``stop``; then compare to the in-process Simulation."""
    from aerorom_client import connect

    from aerorom_service.online.evaluator import Simulation, SimulationOptions

    rng = np.random.default_rng(7)
    box = rom.box()
    lo = np.array([box[n][0] for n in (*rom.conditions, *rom.modes)])
    hi = np.array([box[n][1] for n in (*rom.conditions, *rom.modes)])
    nc = len(rom.conditions)
    rows, replies = [], []
    try:
        with connect(endpoint, timeout=20.0) as service, service.open(rom_id) as session:
            while not stop.is_set() and len(rows) < 200_000:
                x = rng.uniform(lo, hi)
                r = session.step(t=len(rows) * rom.dt, q=x[nc:], conditions=x[:nc])
                rows.append(x)
                replies.append([r.outputs[o] for o in rom.outputs])
        X = np.array(rows)
        ref = Simulation(rom, SimulationOptions()).run(X[:, :nc], X[:, nc:])
        got = np.array(replies, dtype=np.float64)
        out["steps"] = len(rows)
        out["equal"] = bool(got.shape == ref.outputs.shape
                            and np.array_equal(got.view(np.uint64), np.asarray(ref.outputs, np.float64).view(np.uint64)))
    except Exception as e:  # reported, not raised: the report says the reference failed
        out["steps"] = len(rows)
        out["equal"] = False
        out["error"] = f"{type(e).__name__}: {e}"


def run(rom_path: str | Path, messages: int, seed: int = 0, pubsub_fraction: float = 0.25,
        max_message_bytes: int = P.MAX_MESSAGE_BYTES, log_path: str | Path | None = None,
        progress: bool = False, hostile_fraction: float = 0.02, hostile_out_keys: bool = False) -> FuzzReport:
    """Start a service on loopback, fuzz it with ``messages`` messages, return the report (the service is stopped)."""
    from aerorom_service.rom.file import load_rom

    rom = load_rom(rom_path)
    port = _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    log_path = Path(log_path) if log_path else Path(os.devnull)
    errf = open(log_path, "w") if log_path != Path(os.devnull) else None
    cmd = [sys.executable, "-m", "aerorom_service.serve", "--listen", ep, "--roms", str(rom_path),
           "--log-level", "warning", "--max-message-bytes", str(max_message_bytes), "--instance-id", "fuzz",
           "--max-sessions-per-client", str(FLOOD_QUOTA)]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=errf or subprocess.DEVNULL, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    report = FuzzReport()
    stop = threading.Event()
    ref_out: dict = {}
    z = evil = None
    try:
        deadline = time.monotonic() + 120
        while True:  # the ready line
            line = proc.stdout.readline()
            if "ready" in line:
                break
            if not line or time.monotonic() > deadline:
                raise RuntimeError(f"the service did not start: {line!r}")
        z = zenoh.open(zenoh_config(ep, mode="client"))
        evil = zenoh.open(zenoh_config(ep, mode="client"))  # the attacker's own session, for the hostile cases
        keys = P.Keys()
        token = z.liveliness().declare_token(keys.alive_client("fuzz"))  # noqa: F841 (held for the run)

        def query(key: str, payload: bytes | None) -> list[dict]:
            kw = {"timeout": 10.0}
            if payload is not None:
                kw["payload"] = payload
            return [P.decode(r.ok.payload.to_bytes(), 1 << 30) for r in z.get(key, **kw) if r.ok is not None]

        cat = query(keys.ctl("fuzz", "catalog"), P.encode(P.catalog_request()))[0]
        rom_desc = cat["roms"][0]
        session = query(keys.ctl("fuzz", "open"), P.encode(P.open_request(rom_desc["id"], "fuzz")))[0]
        assert "error" not in session, session
        inbox = z.declare_subscriber(session["keys"]["out"], zenoh.handlers.FifoChannel(1024))
        pub = z.declare_publisher(session["keys"]["in"], congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.2)  # the subscriber reaches the service before the first put (matching is asynchronous)
        ref = threading.Thread(target=_reference_thread, args=(ep, rom_desc["id"], rom, stop, ref_out), daemon=True)
        ref.start()
        fz = Fuzzer(random.Random(seed), session, rom_desc, "fuzz", keys, max_message_bytes)
        hostile = _Hostile(fz, z, evil, pub, inbox, session, keys, zenoh_rx_limit(max_message_bytes),
                           out_keys=hostile_out_keys)
        t0 = time.monotonic()
        for i in range(messages):
            if fz.rng.random() < hostile_fraction:
                kind, problems = hostile.one()
                report.messages += 1
                report.by_kind[kind] += 1
                report.by_answer["dropped" if not problems else "mismatch"] += 1
                report.mismatches.extend(f"#{i} {kind}: {p}" for p in problems)
                continue
            rr = fz.rng.random()
            if rr < 0.15:
                kind, key, payload, allowed = fz.other_message()
                got = query(key, payload)
                step_kind = False
            else:
                kind, payload, allowed = fz.step_message()
                step_kind = True
                if rr < 0.15 + pubsub_fraction:  # published on in, read back on out
                    pub.put(payload)
                    sample = _recv(inbox, 10.0)
                    got = [] if sample is None else [P.decode(sample, 1 << 30)]
                else:  # a query on the step key
                    got = query(session["keys"]["step"], payload)
            report.messages += 1
            report.by_kind[kind] += 1
            if len(got) != 1:
                report.unanswered += 1
                report.mismatches.append(f"#{i} {kind}: {len(got)} replies")
                continue
            reply = got[0]
            answer = _answer(reply)
            report.by_answer[answer] += 1
            if answer == "batch":
                answers = {_answer(P.decode(b, 1 << 30)) for b in reply["replies"]}
                if not answers <= {"unknown_session", "bad_message"}:
                    report.mismatches.append(f"#{i} {kind}: batch entries answered {answers}")
            if answer not in allowed:
                report.mismatches.append(f"#{i} {kind}: answered {answer!r} ({reply.get('message', '')!s:.120}),"
                                         f" allowed {sorted(allowed)}")
            if answer not in SERVICE_CODES and answer not in (OK, "batch"):
                report.mismatches.append(f"#{i} {kind}: undocumented answer {reply!r:.200}")
            if step_kind and kind != "replayed_same":  # a cached reply does not move the session
                fz.note_reply(kind, payload, reply)
            if progress and (i + 1) % 10000 == 0:
                print(f"{i + 1} messages, {time.monotonic() - t0:.0f} s, {len(report.mismatches)} mismatches",
                      file=sys.stderr, flush=True)
        report.elapsed = time.monotonic() - t0
        stop.set()
        ref.join(timeout=60)
        report.reference_steps = ref_out.get("steps", 0)
        report.reference_equal = ref_out.get("equal")
        if "error" in ref_out:
            report.mismatches.append(f"reference session: {ref_out['error']}")
        report.service_alive = proc.poll() is None
    finally:
        stop.set()
        for session_ in (evil, z):
            if session_ is not None:
                session_.close()
        if proc.poll() is None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
        if errf is not None:
            errf.close()
            report.tracebacks = log_path.read_text().count("Traceback")
    return report


class _Hostile:
    """The hostile-peer cases: ``one()`` runs a random one and returns ``(kind, problems)`` (empty: as documented)."""

    def __init__(self, fz: Fuzzer, z, evil, pub, inbox, session: dict, keys: P.Keys, rx_limit: int,
                 out_keys: bool = False):
        self.fz, self.z, self.evil, self.pub, self.inbox = fz, z, evil, pub, inbox
        self.session, self.keys, self.rx_limit = session, keys, rx_limit
        p, iid, sid = keys.prefix, fz.iid, session["session"]
        every_out = zenoh.KeyExpr(f"{p}/i/*/s/*/out")
        # puts: unless out_keys, not those that also reach the sessions' out keys (the reference client's too): what a
        # client does with an attacker's bytes on its out key is the client's business (tests/test_hostile_peers.py)
        self.in_keys = [k for k in hostile_keys(p, iid, sid, "in") + [f"{p}/i/{iid}/s/ffffffffffff/in"]
                        if out_keys or not zenoh.KeyExpr(k).intersects(every_out)]
        self.query_keys = hostile_keys(p, iid, sid, "step")
        self.query_keys += [k.replace("/s/X/batch", "/batch") for k in hostile_keys(p, iid, "X", "batch")
                            if "/s/X/batch" in k]
        self.query_keys += [f"{p}/i/{iid}/ctl/op$*", f"{p}/i/{iid}/ctl/*", f"{p}/i/{iid}/ctl/**", f"{p}/i/*/ctl/*",
                            f"{p}/i/*/batch", f"{p}/i/{iid}/bat$*", f"{p}/i/{iid}/ctl/cat$*", f"{p}/i/{iid}/*",
                            f"{p}/i/{iid}/ctl/open$*", f"{p}/i/*/ctl/open", f"{p}/i/{iid[:1]}$*/ctl/close"]
        self.floods = 0
        self.sent: collections.deque = collections.deque(maxlen=4096)  # the attacker's payloads, latest last

    def one(self) -> tuple[str, list[str]]:
        r = self.fz.rng.random()
        if r < 0.4:
            return self.wild_put()
        if r < 0.7:
            return self.wild_query()
        if r < 0.8:
            return self.ctl_flood()
        if r < 0.9:
            return self.oversized_put()
        return self.session_flood(with_token=self.fz.rng.random() < 0.5)

    def _payload(self) -> bytes:
        fz = self.fz
        payload = fz.rng.choice([fz.valid(), b"\x80", b"\xc1", os.urandom(fz.rng.randrange(1, 40))])
        self.sent.append(payload)
        return payload

    def probe(self) -> list[str]:
        """An ordinary step on the fuzz session: its reply must be the first thing the service publishes on out."""
        fz = self.fz
        payload = fz.valid()
        self.pub.put(payload)
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            data = _recv(self.inbox, max(0.0, deadline - time.monotonic()))
            if data is None:
                break
            if data in self.sent:  # an attacker's put (with --hostile-out-keys), delivered by Zenoh to our subscriber
                continue
            try:
                reply = P.decode(data, 1 << 30)
            except P.ProtocolError as e:  # the service publishes only protocol messages
                return [f"undecodable bytes on the fuzz session's out key: {e.message}"]
            if "error" in reply or reply.get("seq") != fz.next_seq:
                return [f"the service published {reply!r:.160} before the next step's reply"]
            fz.note_reply("valid", payload, reply)
            return []
        return ["the next ordinary step was not answered"]

    def wild_put(self) -> tuple[str, list[str]]:
        key = self.fz.rng.choice(self.in_keys)
        payload = self._payload()
        self.evil.put(key, payload)
        return "hostile_put_key", self.probe()

    def wild_query(self) -> tuple[str, list[str]]:
        key = self.fz.rng.choice(self.query_keys)
        got = list(self.evil.get(key, payload=self._payload(), timeout=10.0, target=zenoh.QueryTarget.ALL,
                                 consolidation=zenoh.ConsolidationMode.NONE))
        return "hostile_query_key", [f"{key}: {len(got)} replies, none expected"] if got else []

    def ctl_flood(self) -> tuple[str, list[str]]:
        key = f"{self.keys.prefix}/i/{self.fz.iid}/ctl/op$*"
        handles = [self.evil.get(key, payload=b"\x80", timeout=20.0) for _ in range(200)]
        problems = []
        cat = [r for r in self.z.get(self.keys.ctl(self.fz.iid, "catalog"), timeout=10.0) if r.ok is not None]
        if len(cat) != 1:
            problems.append(f"the catalog query right after the flood got {len(cat)} replies")
        replies = sum(1 for h in handles for _ in h)  # a timeout is an error reply too
        if replies:
            problems.append(f"{replies} of 200 flood queries got a reply (or timed out)")
        return "hostile_ctl_flood", problems

    def oversized_put(self) -> tuple[str, list[str]]:
        payload = os.urandom(self.rx_limit + self.fz.rng.randrange(1, 65536))
        self.pub.put(payload)  # on the fuzz session's own concrete key: Zenoh drops it before the service sees it
        return "hostile_oversized_put", self.probe()

    def session_flood(self, with_token: bool) -> tuple[str, list[str]]:
        self.floods += 1
        cid = f"flood-{self.floods}"
        token = self.evil.liveliness().declare_token(self.keys.alive_client(cid)) if with_token else None
        problems, opened, codes = [], [], []
        try:
            for _ in range(FLOOD_QUOTA + 2):
                got = [P.decode(r.ok.payload.to_bytes(), 1 << 30) for r in
                       self.evil.get(self.keys.ctl(self.fz.iid, "open"), timeout=10.0,
                                     payload=P.encode(P.open_request(self.fz.rom["id"], cid))) if r.ok is not None]
                if len(got) != 1:
                    problems.append(f"open: {len(got)} replies")
                    continue
                if "session" in got[0]:
                    opened.append(got[0]["session"])
                else:
                    codes.append(got[0].get("error"))
            if len(opened) != FLOOD_QUOTA or codes != ["too_many_sessions"] * 2:
                problems.append(f"opened {len(opened)} of {FLOOD_QUOTA + 2} (quota {FLOOD_QUOTA}), refused with {codes}")
            for sid in opened:
                got = [P.decode(r.ok.payload.to_bytes(), 1 << 30) for r in
                       self.evil.get(self.keys.ctl(self.fz.iid, "close"), timeout=10.0,
                                     payload=P.encode(P.session_request(sid))) if r.ok is not None]
                if len(got) != 1 or got[0].get("closed") is not True:
                    problems.append(f"close {sid}: {got!r:.120}")
        finally:
            if token is not None:
                token.undeclare()
        return "hostile_session_flood_" + ("token" if with_token else "tokenless"), problems


def _recv(sub, timeout: float) -> bytes | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        s = sub.try_recv()
        if s is not None:
            return s.payload.to_bytes()
        time.sleep(0.0002)
    return None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.fuzz", description=__doc__.split("\n\n")[0])
    ap.add_argument("--messages", type=int, default=100_000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rom", default=None, help="ROM file (default: the embedded default ROM)")
    ap.add_argument("--log", default="fuzz-service.log", help="the service's stderr goes here")
    ap.add_argument("--json", default=None, help="write the report as JSON here too")
    ap.add_argument("--hostile-fraction", type=float, default=0.02,
                    help="share of hostile-peer cases (wildcard and $* keys, floods, oversized puts)")
    ap.add_argument("--hostile-out-keys", action="store_true",
                    help="hostile puts on keys that also reach the sessions' out keys (a test of the client too)")
    a = ap.parse_args(argv)
    if a.rom is None:
        from aerorom_service.defaults import ensure_default_rom

        a.rom = str(ensure_default_rom())
    report = run(a.rom, a.messages, seed=a.seed, log_path=a.log, progress=True, hostile_fraction=a.hostile_fraction,
                 hostile_out_keys=a.hostile_out_keys)
    d = report.as_dict()
    text = json.dumps(d, indent=2)
    print(text)
    if a.json:
        Path(a.json).write_text(text + "\n")
    return 0 if report.ok else 1


if __name__ == "__main__":
    sys.exit(main())
