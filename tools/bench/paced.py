"""The hardware-in-the-loop frame of ``make bench``: sessions paced at 1 kHz, next to a bare Zenoh ping-pong.

A paced client sends a request at the start of each frame of ``period``
and waits for the reply; the reply's deadline is the frame's end, and a
reply later than that is a **miss** (the next request then goes at the next
frame boundary after the reply, as a real-time loop would). The round trip is timed from the
send to the reply. The bare floor is the same loop against a Zenoh pong
process that answers every ping with reply-sized bytes, in the same run.

* one session at 1 kHz for ``steps`` frames against ``aerorom serve --record
  TMP --rerun TMP/x.rrd``, the bare ping-pong interleaved in blocks (so the
  machine's noise falls on both alike);
* ten sessions at 1 kHz at once, each in its own client process (as ten
  simulators would be), next to ten bare ping-pongs paced the same way;
* cold and warm start times of ``aerorom simulate`` (a 2,500-step run) and
  of ``aerorom serve`` (until it prints ``ready``).

    python -m tools.bench.paced [--quick] [--steps N] [--rom FILE.arom]

Every process listens and connects on tcp/127.0.0.1 only (scouting off);
every loop is bounded in count and in time.
"""

from __future__ import annotations

import ctypes
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..service_process import free_port
from .served import PREFIX, START_TIMEOUT, Proc, _env, start_service

PERIOD = 1e-3


def _tight_timers() -> None:
    """Ask Linux for 1 ns timer slack (default 50 us), so a frame's sleep ends on time; best effort."""
    try:
        ctypes.CDLL(None, use_errno=True).prctl(29, 1, 0, 0, 0)  # PR_SET_TIMERSLACK
    except (OSError, AttributeError):
        pass


def paced(call, n: int, period: float = PERIOD, t0: float | None = None) -> dict:
    """``n`` frames of ``period`` s: ``call()`` at each frame's start; round trips (us) and deadline misses.

    A reply later than the frame's end (its deadline) is a miss; as in a real-time loop, the next request then
    goes at the next frame boundary after the late reply (the overrun frames are skipped, not caught up)."""
    pc, sleep = time.perf_counter, time.sleep
    lat = np.empty(n)
    late = np.zeros(n, dtype=bool)
    due = pc() + period if t0 is None else t0
    for k in range(n):
        left = due - pc()
        if left > 0:
            sleep(left)
        ts = pc()
        call()
        te = pc()
        lat[k] = te - ts
        late[k] = te > due + period
        due += period
        if te > due:  # overrun: the next frame that has not started yet
            due += period * (1 + int((te - due) / period))
    return {"lat_us": lat * 1e6, "late": late}


def summary(lat_us, late) -> dict:
    lat_us = np.asarray(lat_us, dtype=float)
    late = np.asarray(late, dtype=bool)
    n = int(lat_us.size)
    return {"n": n, "misses": int(late.sum()), "misses_per_10k": float(late.sum()) * 1e4 / max(n, 1),
            "median": float(np.median(lat_us)), "p99": float(np.percentile(lat_us, 99)),
            "p999": float(np.percentile(lat_us, 99.9)), "max": float(lat_us.max())}


# -- the bare floor: one pong process for any number of pingers (bench/pace/ping/K -> bench/pace/pong/K) ----

def pong(endpoint: str, size: int) -> None:
    import zenoh

    from aerorom_client.config import zenoh_config

    with zenoh.open(zenoh_config(None, listen=endpoint, mode="peer")) as z:
        sub = z.declare_subscriber("bench/pace/ping/*", zenoh.handlers.FifoChannel(4096))
        pubs: dict = {}
        answer = bytes(size)
        print("pong ready", flush=True)
        while True:
            s = sub.recv()
            k = str(s.key_expr).rsplit("/", 1)[-1]
            pub = pubs.get(k)
            if pub is None:
                pub = pubs[k] = z.declare_publisher(f"bench/pace/pong/{k}",
                                                    congestion_control=zenoh.CongestionControl.BLOCK, express=False)
            pub.put(answer)


class BarePinger:
    def __init__(self, endpoint: str, request: bytes, key: str = "0"):
        import zenoh

        from aerorom_client.config import zenoh_config

        self.z = zenoh.open(zenoh_config(endpoint, mode="client"))
        self.sub = self.z.declare_subscriber(f"bench/pace/pong/{key}", zenoh.handlers.FifoChannel(1024))
        self.pub = self.z.declare_publisher(f"bench/pace/ping/{key}", congestion_control=zenoh.CongestionControl.BLOCK,
                                            express=False)
        self.request = request
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # until the pong answers
            self.pub.put(request)
            time.sleep(0.05)
            if self.sub.try_recv() is not None:
                break
        time.sleep(0.05)
        while self.sub.try_recv() is not None:
            pass
        put, recv, req = self.pub.put, self.sub.recv, request

        def ping() -> None:
            put(req)
            recv()

        self.ping = ping

    def close(self) -> None:
        self.z.close()


def _step_call(session, start: int = 0):
    q = [1.0] + [0.0] * (len(session.modes) - 1)
    cond = [8.0 if n == "mach" else 0.0 for n in session.conditions]
    dt, step = session.dt, session.step
    k = [start]

    def call() -> None:
        step(t=k[0] * dt, q=q, conditions=cond)
        k[0] += 1

    return call


# -- a paced client process (--client): one session or one bare pinger ------------------------------

def client(kind: str, endpoint: str, key: str, n: int, request_hex: str, start_at: float) -> None:
    """Prints ``ready``, then runs ``n`` paced frames from wall time ``start_at`` and prints the result as JSON."""
    _tight_timers()
    if kind == "bare":
        b = BarePinger(endpoint, bytes.fromhex(request_hex), key)
        call, closer = b.ping, b.close
    else:
        from aerorom_client import connect

        c = connect(endpoint, prefix=PREFIX, timeout=30.0)
        s = c.open(key, timeout=30.0)
        call = _step_call(s)
        paced(call, 200)  # warm-up (untimed)

        def closer() -> None:
            s.close()
            c.close()
    print("ready", flush=True)
    wait = start_at - time.time()
    if wait > 0:
        time.sleep(wait)
    r = paced(call, n)
    closer()
    print(json.dumps({"lat_us": r["lat_us"].round(1).tolist(), "late": r["late"].astype(int).tolist()}), flush=True)


def concurrent(endpoints: dict, keys: dict, n: int, request: bytes, sessions: int = 10) -> dict:
    """``sessions`` paced client processes at once against the service, then as many bare pingers."""
    out = {}
    for kind in ("bare", "served"):
        start_at = time.time() + 8.0  # every client starts its frames at the same wall time
        ks = [str(i) for i in range(sessions)] if kind == "bare" else [keys["served"]] * sessions
        procs = [Proc([sys.executable, "-m", "tools.bench.paced", "--client", kind, endpoints[kind], k, str(n),
                       request.hex(), repr(start_at)], env=_env()) for k in ks]
        try:
            for p in procs:
                p.wait_for("ready", 120.0)
            results = [json.loads(p.wait_for('"lat_us"', n * PERIOD * 5 + 120.0)) for p in procs]
        finally:
            for p in procs:
                p.stop()
        out[kind] = summary(np.concatenate([r["lat_us"] for r in results]),
                            np.concatenate([r["late"] for r in results]))
        out[kind]["sessions"] = sessions
    return out


# -- start times ---------------------------------------------------------------------------------------------

def _timed(cmd: list[str], env: dict, until: str | None = None, timeout: float = 180.0) -> float:
    t0 = time.perf_counter()
    if until is None:
        subprocess.run(cmd, env=env, check=True, capture_output=True, timeout=timeout)
        return time.perf_counter() - t0
    p = Proc(cmd, env=env)
    try:
        p.wait_for(until, timeout)
        return time.perf_counter() - t0
    finally:
        p.stop()


def start_times(rom: str, tmp: Path, warm_runs: int = 3) -> dict:
    """Cold: a fresh interpreter with an empty bytecode cache (PYTHONPYCACHEPREFIX in a new folder: every module
    compiled again; the OS page cache is not dropped, that would need root and slow everyone); warm: the same
    command again with that cache filled, median of ``warm_runs``."""
    from aerorom_service.rom.file import load_rom

    rom_obj = load_rom(rom)
    n = 2500
    t = np.arange(n) * rom_obj.dt
    cols = ["t", *rom_obj.conditions, *rom_obj.modes]
    data = np.zeros((n, len(cols)))
    data[:, 0] = t
    for j, c in enumerate(rom_obj.conditions):
        data[:, 1 + j] = 8.0 if c == "mach" else 0.0
    data[:, 1 + len(rom_obj.conditions)] = 0.01 * np.sin(2 * np.pi * 5 * t)
    inputs = tmp / "inputs.csv"
    np.savetxt(inputs, data, delimiter=",", header=",".join(cols), comments="")
    sim = [sys.executable, "-m", "aerorom_service.cli", "simulate", rom, "--inputs", str(inputs), "-o",
           str(tmp / "out.csv"), "-q"]
    out = {"simulate_steps": n}
    for name, mk in (("simulate", lambda: (sim, None)),
                     ("serve", lambda: ([sys.executable, "-m", "aerorom_service.serve", "--listen",
                                         f"tcp/127.0.0.1:{free_port()}", "--prefix", PREFIX, "--mode", "peer",
                                         "--log-level", "warning", "--roms", rom], "ready"))):
        cache = tmp / f"pycache-{name}"
        shutil.rmtree(cache, ignore_errors=True)
        # cold: no bytecode and no compiled kernel (numba's cache too); warm: both from the cold run
        env = {**_env(), "PYTHONPYCACHEPREFIX": str(cache), "NUMBA_CACHE_DIR": str(cache / "numba")}
        cmd, until = mk()
        cold = _timed(cmd, env, until)
        warm = [_timed(mk()[0], env, until) for _ in range(warm_runs)]
        out[name] = {"cold_s": cold, "warm_s": float(np.median(warm)), "warm_runs": warm}
    return out


# -- the whole section -------------------------------------------------------------------------------------

def measure(quick: bool, rom: str | None = None, steps: int | None = None, concurrent_steps: int | None = None,
            extra: list[str] | None = None, sessions: int = 10) -> dict:
    from aerorom_client import connect, protocol

    steps = steps or (2000 if quick else 60_000)
    concurrent_steps = concurrent_steps or (500 if quick else 10_000)
    block = min(steps, 10_000 if not quick else 1000)
    data: dict = {"steps": steps, "block": block, "concurrent_steps": concurrent_steps, "period_us": PERIOD * 1e6}
    procs: list[Proc] = []
    _tight_timers()
    with tempfile.TemporaryDirectory(prefix="aerorom-paced-") as tmp:
        try:
            args = ["--record", str(Path(tmp) / "mcap"), "--rerun", str(Path(tmp) / "x.rrd"), *(extra or [])]
            svc, ep = start_service(args, rom)
            procs.append(svc)
            data["service_args"] = ["--record", "TMP", "--rerun", "TMP/x.rrd", *(extra or [])]
            with connect(ep, prefix=PREFIX, timeout=30.0) as c:
                cat = c.catalog()[0]
                rom_id = cat["id"]
                data["rom"] = cat.get("name", rom_id)
                s = c.open(rom_id)
                q = [1.0] + [0.0] * (len(s.modes) - 1)
                cond = [8.0 if n == "mach" else 0.0 for n in s.conditions]
                request = protocol.encode(protocol.step_request(1, 0.0, cond, q))
                reply_size = len(protocol.encode(s.step(t=0.0, q=q, conditions=cond).message))
                data["payload"] = {"request_bytes": len(request), "reply_bytes": reply_size}
                pong_ep = f"tcp/127.0.0.1:{free_port()}"
                pp = Proc([sys.executable, "-m", "tools.bench.paced", "--pong", pong_ep, "--size", str(reply_size)],
                          env=_env())
                procs.append(pp)
                pp.wait_for("pong ready", START_TIMEOUT)
                bare = BarePinger(pong_ep, request)
                served_call = _step_call(s, 1)
                try:
                    paced(bare.ping, 500)
                    paced(served_call, 500)
                    raw = {"bare": [], "served": []}
                    done = 0
                    while done < steps:  # interleaved blocks: the machine's noise falls on both alike
                        k = min(block, steps - done)
                        raw["bare"].append(paced(bare.ping, k))
                        raw["served"].append(paced(served_call, k))
                        done += k
                finally:
                    bare.close()
                data["single"] = {name: summary(np.concatenate([r["lat_us"] for r in rs]),
                                                np.concatenate([r["late"] for r in rs])) for name, rs in raw.items()}
                data["_raw"] = {name: np.concatenate([r["lat_us"] for r in rs]) for name, rs in raw.items()}
                s.close()
            if sessions > 1:
                data["concurrent"] = concurrent({"bare": pong_ep, "served": ep}, {"served": rom_id},
                                                concurrent_steps, request, sessions)
            svc.stop()
            procs.remove(svc)
            st = svc.lines
            data["service_lines"] = [ln.strip() for ln in st if "recorded" in ln or "Rerun" in ln]
        finally:
            for p in reversed(procs):
                p.stop()
    return data


def report(data: dict) -> list[str]:
    one, ten = data["single"], data.get("concurrent")

    def row(label, v):
        return (f"| {label} | {v['n']:,} | {v['misses']} | {v['misses_per_10k']:.1f} | {v['median']:.0f} | "
                f"{v['p99']:.0f} | {v['p999']:.0f} | {v['max']:.0f} |")

    lines = ["## Paced at 1 kHz: the hardware-in-the-loop frame", "",
             "`python -m tools.bench.paced` (part of `make bench`). A client sends a step at the start of each 1 ms "
             "frame and waits for the reply; a reply later than the frame's end is a **miss** (the next request "
             "then waits for the next frame boundary, as in a real-time loop). The "
             f"service: `aerorom serve {' '.join(data['service_args'])}` (MCAP and Rerun on), ROM "
             f"`{data.get('rom')}`; the bare floor: a Zenoh pong process answering {data['payload']['reply_bytes']} B "
             f"to each {data['payload']['request_bytes']} B ping, paced the same way in the same run, in "
             f"interleaved blocks of {data['block']:,} frames. Ten sessions: ten client processes, one session "
             "each, all paced from the same start time; then ten bare pingers the same way.", "",
             "| paced 1 kHz | frames | misses | per 10,000 | p50 us | p99 | p99.9 | max |",
             "|---|---:|---:|---:|---:|---:|---:|---:|",
             row("bare Zenoh ping-pong, 1 session", one["bare"]),
             row("served, MCAP + Rerun on, 1 session", one["served"])]
    if ten:
        lines += [row(f"bare Zenoh ping-pong, {ten['bare']['sessions']} at once", ten["bare"]),
                  row(f"served, MCAP + Rerun on, {ten['served']['sessions']} sessions", ten["served"])]
    lines.append("")
    extra = one["served"]["misses_per_10k"] - one["bare"]["misses_per_10k"]
    targets = [
        ("paced 1 kHz, MCAP + Rerun: at most 1 miss per 10,000 more than bare (issue 17)",
         f"{extra:+.1f} per 10,000", extra <= 1.0),
        ("paced 1 kHz, MCAP + Rerun: p99 <= 800 us (issue 17)", f"{one['served']['p99']:.0f} us",
         one["served"]["p99"] <= 800),
        ("paced 1 kHz, MCAP + Rerun: median <= 2.0x bare median (issue 17)",
         f"{one['served']['median'] / one['bare']['median']:.2f}x", one["served"]["median"] <= 2.0 * one["bare"]["median"]),
    ]
    data["targets"] = [{"target": t, "measured": m, "met": bool(ok)} for t, m, ok in targets]
    lines += ["| target | measured | |", "|---|---:|---|"]
    lines += [f"| {t} | {m} | {'**met**' if ok else '**not met**'} |" for t, m, ok in targets]
    lines.append("")
    if data.get("service_lines"):
        lines += ["The service at its stop: " + "; ".join(f"`{x}`" for x in data["service_lines"]), ""]
    if "start" in data:
        st = data["start"]
        lines += ["### Start times", "",
                  "Cold: a fresh interpreter with an empty bytecode cache and an empty numba cache "
                  "(`PYTHONPYCACHEPREFIX`, `NUMBA_CACHE_DIR` in a new folder: every module and the step kernel are "
                  "compiled again, as on a first run after installing; the OS page cache is not dropped); warm: the "
                  f"same command again, median of {len(st['simulate']['warm_runs'])}. Target (issue 17): "
                  "`aerorom simulate` of 2,500 steps <= 2 s warm.", "",
                  "| command | cold s | warm s |", "|---|---:|---:|",
                  f"| `aerorom simulate` ({st['simulate_steps']:,} steps, to a CSV) | {st['simulate']['cold_s']:.2f} | "
                  f"{st['simulate']['warm_s']:.2f} |",
                  f"| `aerorom serve` (until `ready`) | {st['serve']['cold_s']:.2f} | {st['serve']['warm_s']:.2f} |", ""]
    return lines


def run(quick: bool, rom: str | None = None, steps: int | None = None, starts: bool = True):
    t0 = time.perf_counter()
    data = measure(quick, rom, steps)
    data.pop("_raw", None)
    if starts:
        from aerorom_service.defaults import ensure_default_rom

        with tempfile.TemporaryDirectory(prefix="aerorom-start-") as tmp:
            data["start"] = start_times(rom or str(ensure_default_rom()), Path(tmp), warm_runs=1 if quick else 3)
    lines = report(data)
    lines += [f"(paced section: {time.perf_counter() - t0:.0f} s)", ""]
    return lines, data


if __name__ == "__main__":
    if sys.argv[1:2] == ["--pong"]:
        pong(sys.argv[2], int(sys.argv[sys.argv.index("--size") + 1]))
    elif sys.argv[1:2] == ["--client"]:
        kind, ep, key, n, req, start_at = sys.argv[2:8]
        client(kind, ep, key, int(n), req, float(start_at))
    else:
        import argparse

        ap = argparse.ArgumentParser(prog="python -m tools.bench.paced", description=__doc__)
        ap.add_argument("--quick", action="store_true")
        ap.add_argument("--steps", type=int, default=None)
        ap.add_argument("--rom", default=None)
        ap.add_argument("--no-start-times", action="store_true")
        ap.add_argument("--json", default=None, help="also write the figures as JSON here")
        ap.add_argument("--extra", default="", help="extra serve options, space-separated")
        ap.add_argument("--sessions", type=int, default=10, help="concurrent paced sessions (1: that part skipped)")
        a = ap.parse_args()
        t0 = time.perf_counter()
        data = measure(a.quick, a.rom, a.steps, extra=a.extra.split() or None, sessions=a.sessions)
        data.pop("_raw", None)
        print("\n".join(report(data)))
        if a.json:
            Path(a.json).write_text(json.dumps(data, indent=1, default=str))
        print(f"({time.perf_counter() - t0:.0f} s)")
