"""Served step round trip next to a bare Zenoh pub/sub ping-pong of the same payloads, in one run.

Starts, as separate processes on loopback: a bare pong (subscribes, answers
with a payload the size of a served step reply) and an ``aerorom serve``
instance; then measures from this process, in the manner of zenoh-python's
``z_ping.py`` (warm-up, CongestionControl.BLOCK, blocking ``recv()``):

* bare ping-pong: publish the step request's bytes, wait for the pong
  (the same QoS as the served steps: BLOCK, express off);
* served: ``session.step(...)`` (pub/sub) and, with ``--rpc``, the query/reply form;
* ``--sessions N``: N sessions stepping concurrently (one thread each,
  pipelined ``run``): total session-steps per second; and the same N
  sessions stepped together by ``Service.step_many`` (one message per step).

    python examples/bench_roundtrip.py --rom ROM.arom --samples 5000
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from aerorom_client import connect, protocol
from aerorom_client.config import zenoh_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def pong(endpoint: str, size: int) -> None:
    """The bare pong: answers every ping on ``bench/ping`` with ``size`` bytes on ``bench/pong``."""
    conf = zenoh_config(None, listen=endpoint, mode="peer")
    with zenoh.open(conf) as z:
        sub = z.declare_subscriber("bench/ping", zenoh.handlers.FifoChannel(1024))
        pub = z.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK, express=False)
        answer = bytes(size)
        print("pong ready", flush=True)
        while True:
            sub.recv()
            pub.put(answer)


def stats(us: np.ndarray) -> dict:
    return {"median": float(np.median(us)), "p90": float(np.percentile(us, 90)), "p99": float(np.percentile(us, 99)),
            "max": float(us.max())}


def ping(endpoint: str, request: bytes, samples: int, warmup: int) -> np.ndarray:
    conf = zenoh_config(endpoint, mode="client")
    with zenoh.open(conf) as z:
        sub = z.declare_subscriber("bench/pong", zenoh.handlers.FifoChannel(1024))
        pub = z.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK, express=False)
        time.sleep(0.5)
        for _ in range(warmup):
            pub.put(request)
            sub.recv()
        out = np.empty(samples)
        for i in range(samples):
            t0 = time.perf_counter()
            pub.put(request)
            sub.recv()
            out[i] = time.perf_counter() - t0
    return out * 1e6


def served(session, samples: int, warmup: int) -> np.ndarray:
    q = [1.0, 0.0, 0.0][: len(session.modes)] + [0.0] * max(0, len(session.modes) - 3)
    cond = {n: 8.0 if n == "mach" else 0.0 for n in session.conditions}
    dt = session.dt
    for i in range(warmup):
        session.step(t=i * dt, q=q, conditions=cond)
    out = np.empty(samples)
    for i in range(samples):
        t0 = time.perf_counter()
        session.step(t=(warmup + i) * dt, q=q, conditions=cond)
        out[i] = time.perf_counter() - t0
    return out * 1e6


def throughput(service, rom_id: str, n_sessions: int, steps: int) -> float:
    sessions = [service.open(rom_id) for _ in range(n_sessions)]
    m = len(sessions[0].modes)
    inputs = {"q": np.tile([1.0] + [0.0] * (m - 1), (steps, 1))}
    for n in sessions[0].conditions:
        inputs[n] = 8.0
    barrier = threading.Barrier(n_sessions + 1)

    def work(s):
        barrier.wait()
        s.run(inputs, window=16)

    threads = [threading.Thread(target=work, args=(s,)) for s in sessions]
    for th in threads:
        th.start()
    barrier.wait()
    t0 = time.perf_counter()
    for th in threads:
        th.join()
    elapsed = time.perf_counter() - t0
    for s in sessions:
        s.close()
    return n_sessions * steps / elapsed


def throughput_batched(service, rom_id: str, n_sessions: int, steps: int) -> float:
    """The same sessions stepped together: one ``step_many`` message per time step."""
    sessions = [service.open(rom_id) for _ in range(n_sessions)]
    m = len(sessions[0].modes)
    row = {"q": [1.0] + [0.0] * (m - 1), **{n: 8.0 for n in sessions[0].conditions}}
    rows = [row] * n_sessions
    t0 = time.perf_counter()
    for _ in range(steps):
        service.step_many(sessions, rows)
    elapsed = time.perf_counter() - t0
    for s in sessions:
        s.close()
    return n_sessions * steps / elapsed


def main(rom: str | None, samples: int, warmup: int, rpc: bool, sessions: list[int], steps: int) -> dict:
    env = dict(os.environ)
    serve_port, pong_port = free_port(), free_port()
    serve_ep, pong_ep = f"tcp/127.0.0.1:{serve_port}", f"tcp/127.0.0.1:{pong_port}"
    cmd = [sys.executable, "-m", "aerorom_service.serve", "--listen", serve_ep, "--log-level", "warning",
           "--prefix", "bench"]
    if rom:
        cmd += ["--roms", rom]
    server = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True, env=env)
    pong_proc = None
    try:
        line = server.stdout.readline()
        if "ready" not in line:
            raise SystemExit(f"the service did not start: {line!r}")
        results: dict = {}
        with connect(serve_ep, prefix="bench", timeout=10.0) as service:
            rom_id = service.catalog()[0]["id"]
            with service.open(rom_id) as session:
                q = [1.0] + [0.0] * (len(session.modes) - 1)
                cond = [8.0 if n == "mach" else 0.0 for n in session.conditions]
                request = protocol.encode(protocol.step_request(1, 0.0, cond, q))
                r = session.step(t=0.0, q=q, conditions=cond)
                reply_size = len(protocol.encode(r.message))
                pong_proc = subprocess.Popen([sys.executable, __file__, "--pong", pong_ep, "--size", str(reply_size)],
                                             stdout=subprocess.PIPE, text=True)
                pong_proc.stdout.readline()
                bare = ping(pong_ep, request, samples, warmup)
                results["payload"] = {"request_bytes": len(request), "reply_bytes": reply_size}
                results["bare ping-pong"] = stats(bare)
                s = served(session, samples, warmup)
                results["served step (pub/sub)"] = stats(s)
                results["served compute_us (service side)"] = stats(np.array([session.step(t=0.0, q=q, conditions=cond).compute_us for _ in range(200)]))
            if rpc:
                with service.open(rom_id, rpc=True) as session:
                    results["served step (query/reply)"] = stats(served(session, samples, warmup))
            for n in sessions:
                results[f"throughput, {n} session(s), session-steps/s"] = throughput(service, rom_id, n, steps)
            for n in sessions:
                if n > 1:
                    results[f"throughput, {n} sessions via step_many, session-steps/s"] = throughput_batched(
                        service, rom_id, n, steps)
        return results
    finally:
        for p in (pong_proc, server):
            if p is not None:
                p.terminate()
                try:
                    p.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    p.kill()


def report(results: dict) -> str:
    lines = []
    bare = results.get("bare ping-pong", {}).get("median")
    for k, v in results.items():
        if isinstance(v, dict) and "median" in v:
            ratio = f"  ({v['median'] / bare:.2f}x bare)" if bare and k.startswith("served step") else ""
            lines.append(f"{k:40s} median {v['median']:8.1f} us  p90 {v['p90']:8.1f}  p99 {v['p99']:8.1f}  max {v['max']:9.1f}{ratio}")
        elif isinstance(v, dict):
            lines.append(f"{k:40s} " + ", ".join(f"{a} {b}" for a, b in v.items()))
        else:
            lines.append(f"{k:40s} {v:,.0f}")
    return "\n".join(lines)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="bench_roundtrip", description=__doc__.split("\n")[0])
    parser.add_argument("--rom", help="ROM file to serve (default: the embedded default ROM)")
    parser.add_argument("--samples", type=int, default=5000, help="timed round trips per measurement")
    parser.add_argument("--warmup", type=int, default=500, help="untimed round trips first")
    parser.add_argument("--rpc", action="store_true", help="also measure the query/reply step")
    parser.add_argument("--sessions", type=int, nargs="*", default=[], help="also measure throughput at these session counts")
    parser.add_argument("--steps", type=int, default=500, help="steps per session in the throughput runs")
    parser.add_argument("--pong", metavar="ENDPOINT", help=argparse.SUPPRESS)
    parser.add_argument("--size", type=int, default=200, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.pong:
        pong(args.pong, args.size)
    else:
        print(report(main(args.rom, args.samples, args.warmup, args.rpc, args.sessions, args.steps)))
