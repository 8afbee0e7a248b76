"""The served benchmarks of ``make bench``: every figure next to its baseline, in one run.

* the floor: a bare Zenoh pub/sub ping-pong and a bare query/reply ping-pong of
  the same payloads as a served step (request bytes out, reply-sized bytes back);
* the served step round trip against three service processes started side by
  side: recording off, MCAP on (``--record TMP``), MCAP + Rerun on
  (``--record TMP --rerun TMP/x.rrd``); the four pub/sub measurements are
  interleaved in rounds so that the machine's noise falls on all of them alike;
* throughput at 1, 10, 100 and 1000 concurrent sessions with the clients in
  other processes (each client process drives its share of the sessions with
  ``Service.step_many``, one batch query per time step);
* memory per session (service VmRSS before/after opening N sessions) and the
  service's VmRSS sampled every second during a soak.

    python -m tools.bench --only served [--quick]

Every process listens and connects on tcp/127.0.0.1 only (scouting off); every
loop is bounded in count and in time.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from ..service_process import LineReader, free_port

PREFIX = "benchsrv"
START_TIMEOUT = 60.0


# -- helpers -----------------------------------------------------------------


def stats(us) -> dict:
    us = np.asarray(us, dtype=float)
    return {"n": int(us.size), "median": float(np.median(us)), "p90": float(np.percentile(us, 90)),
            "p99": float(np.percentile(us, 99)), "max": float(us.max())}


def rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


class Proc:
    """A child process whose stdout lines are read in a thread, so every wait is bounded."""

    def __init__(self, cmd: list[str], env: dict | None = None, stdin: bool = False):
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                  text=True, env=env)
        self.out = LineReader(self.p.stdout)
        self.lines = self.out.lines
        self.wait_for = self.out.wait_for

    def send(self, text: str) -> None:
        self.p.stdin.write(text + "\n")
        self.p.stdin.flush()

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=5)


def _env() -> dict:
    env = dict(os.environ)
    env["RERUN_ANALYTICS"] = "0"
    return env


def start_service(extra: list[str], rom: str | None = None) -> tuple[Proc, str]:
    ep = f"tcp/127.0.0.1:{free_port()}"
    cmd = [sys.executable, "-m", "aerorom_service.serve", "--listen", ep, "--prefix", PREFIX, "--mode", "peer",
           "--log-level", "warning", "--max-sessions", "1200", *extra]
    if rom:
        cmd += ["--roms", rom]
    proc = Proc(cmd, env=_env())
    proc.wait_for("ready", START_TIMEOUT)
    return proc, ep


# -- the bare floor (also run as a child process: --pong) ----------------------

def pong(endpoint: str, size: int) -> None:
    """Answers every ping on ``bench/ping`` with ``size`` bytes on ``bench/pong``, and every query on ``bench/query``."""
    import zenoh

    from aerorom_client.config import zenoh_config

    with zenoh.open(zenoh_config(None, listen=endpoint, mode="peer")) as z:
        sub = z.declare_subscriber("bench/ping", zenoh.handlers.FifoChannel(1024))
        pub = z.declare_publisher("bench/pong", congestion_control=zenoh.CongestionControl.BLOCK, express=False)
        answer = bytes(size)

        def on_query(q) -> None:
            q.reply("bench/query", answer)

        _qable = z.declare_queryable("bench/query", on_query)
        print("pong ready", flush=True)
        while True:
            sub.recv()
            pub.put(answer)


class BarePing:
    def __init__(self, endpoint: str, request: bytes):
        import zenoh

        from aerorom_client.config import zenoh_config

        self.z = zenoh.open(zenoh_config(endpoint, mode="client"))
        self.sub = self.z.declare_subscriber("bench/pong", zenoh.handlers.FifoChannel(1024))
        self.pub = self.z.declare_publisher("bench/ping", congestion_control=zenoh.CongestionControl.BLOCK,
                                            express=False)
        self.request = request
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:  # until the pong answers
            self.pub.put(request)
            time.sleep(0.05)
            if self.sub.try_recv() is not None:
                break

    def pubsub(self, samples: int) -> np.ndarray:
        out = np.empty(samples)
        put, recv, req, pc = self.pub.put, self.sub.recv, self.request, time.perf_counter
        while self.sub.try_recv() is not None:  # drain the answers of the start-up pings
            pass
        for i in range(samples):
            t0 = pc()
            put(req)
            recv()
            out[i] = pc() - t0
        return out * 1e6

    def query(self, samples: int) -> np.ndarray:
        out = np.empty(samples)
        get, req, pc = self.z.get, self.request, time.perf_counter
        for i in range(samples):
            t0 = pc()
            for r in get("bench/query", payload=req, timeout=2.0):
                r.ok  # noqa: B018 - the reply, consumed
            out[i] = pc() - t0
        return out * 1e6

    def close(self) -> None:
        self.z.close()


def served_steps(session, samples: int, start: int = 0) -> np.ndarray:
    q = [1.0] + [0.0] * (len(session.modes) - 1)
    cond = [8.0 if n == "mach" else 0.0 for n in session.conditions]
    dt, step, pc = session.dt, session.step, time.perf_counter
    out = np.empty(samples)
    for i in range(samples):
        t0 = pc()
        step(t=(start + i) * dt, q=q, conditions=cond)
        out[i] = pc() - t0
    return out * 1e6


# -- throughput clients (run as child processes: --worker) ---------------------

def worker(endpoint: str, rom_id: str, n: int, steps: int, seconds: float) -> None:
    """Opens ``n`` sessions, says ``opened``, waits for ``go`` on stdin, steps them with step_many, prints JSON."""
    from aerorom_client import connect

    with connect(endpoint, prefix=PREFIX, timeout=30.0) as service:
        sessions = [service.open(rom_id, timeout=30.0) for _ in range(n)]
        m = len(sessions[0].modes)
        row = {"q": [1.0] + [0.0] * (m - 1), **{c: (8.0 if c == "mach" else 0.0) for c in sessions[0].conditions}}
        chunks = [sessions[i:i + 256] for i in range(0, n, 256)]  # the service's max_batch
        rows = [[row] * len(c) for c in chunks]
        print("opened", flush=True)
        sys.stdin.readline()
        for _ in range(2):  # untimed: the first steps touch each session's convolution buffers
            for c, r in zip(chunks, rows):
                service.step_many(c, r, timeout=60.0, retry_interval=30.0)
        print("warmed", flush=True)
        sys.stdin.readline()
        lat = []
        pc = time.perf_counter
        wall0, t0 = time.time(), pc()
        k = 0
        while k < steps and pc() - t0 < seconds:
            for c, r in zip(chunks, rows):
                ts = pc()
                service.step_many(c, r, timeout=60.0, retry_interval=30.0)
                lat.append((pc() - ts) * 1e6)
            k += 1
        elapsed = pc() - t0
        print(json.dumps({"n": n, "steps": k, "elapsed": elapsed, "wall0": wall0, "wall1": wall0 + elapsed,
                          "lat_us": lat}), flush=True)
        sys.stdin.readline()  # the parent reads RSS with the sessions still open, then says close
        for s in sessions:
            s.close()
    print("closed", flush=True)


def throughput(service_proc: Proc, endpoint: str, rom_id: str, n: int, steps: int, seconds: float) -> dict:
    k = 1 if n == 1 else (2 if n <= 100 else 4)
    shares = [n // k + (1 if i < n % k else 0) for i in range(k)]
    pid = service_proc.p.pid
    rss0 = rss_kib(pid)
    workers = [Proc([sys.executable, "-m", "tools.bench.served", "--worker", endpoint, rom_id, str(s),
                     str(steps), str(seconds)], env=_env(), stdin=True) for s in shares]
    try:
        for w in workers:
            w.wait_for("opened", 120.0)
        time.sleep(0.5)
        rss1 = rss_kib(pid)
        for w in workers:
            w.send("warm")
        for w in workers:
            w.wait_for("warmed", 120.0)
        time.sleep(0.3)
        rss1w = rss_kib(pid)
        for w in workers:
            w.send("go")
        results = [json.loads(w.wait_for('"lat_us"', seconds + 120.0)) for w in workers]
        rss2 = rss_kib(pid)
        for w in workers:
            w.send("close")
        for w in workers:
            w.wait_for("closed", 120.0)
        time.sleep(0.3)
        rss3 = rss_kib(pid)
    finally:
        for w in workers:
            w.stop()
    total = sum(r["n"] * r["steps"] for r in results)
    span = max(r["wall1"] for r in results) - min(r["wall0"] for r in results)
    lat = np.concatenate([np.asarray(r["lat_us"]) for r in results])
    return {"sessions": n, "processes": k, "batch_sizes": sorted({min(256, s) for s in shares}),
            "session_steps": total, "span_s": span, "per_s": total / span, "latency": stats(lat),
            "rss_before_kib": rss0, "rss_opened_kib": rss1, "rss_warmed_kib": rss1w, "rss_after_run_kib": rss2, "rss_closed_kib": rss3,
            "kib_per_session": (rss1 - rss0) / n,
            "kib_per_session_stepped": (rss1w - rss0) / n}


def soak(service_proc: Proc, endpoint: str, rom_id: str, n: int, seconds: float) -> dict:
    """``n`` sessions stepped for ``seconds`` by one client process; the service's VmRSS sampled every second."""
    pid = service_proc.p.pid
    w = Proc([sys.executable, "-m", "tools.bench.served", "--worker", endpoint, rom_id, str(n),
              str(10 ** 9), str(seconds)], env=_env(), stdin=True)
    try:
        w.wait_for("opened", 120.0)
        w.send("warm")
        w.wait_for("warmed", 120.0)
        w.send("go")
        t0 = time.monotonic()
        samples = []
        while time.monotonic() - t0 < seconds + 0.5 and len(samples) < 10_000:
            samples.append((time.monotonic() - t0, rss_kib(pid)))
            time.sleep(1.0)
        r = json.loads(w.wait_for('"lat_us"', 120.0))
        w.send("close")
        w.wait_for("closed", 60.0)
    finally:
        w.stop()
    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples], dtype=float)
    half = len(t) // 2
    slope = float(np.polyfit(t, m, 1)[0]) * 60 if len(t) > 2 else 0.0
    slope2 = float(np.polyfit(t[half:], m[half:], 1)[0]) * 60 if len(t) - half > 2 else slope
    return {"sessions": n, "seconds": seconds, "session_steps": r["n"] * r["steps"], "samples": samples,
            "rss_start_kib": int(m[0]), "rss_end_kib": int(m[-1]), "slope_kib_per_min": slope,
            "slope_second_half_kib_per_min": slope2, "latency": stats(r["lat_us"])}


# -- plots ---------------------------------------------------------------------

def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_latency(raw: dict, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(11, 3.6))
    hi = max(np.percentile(v, 99.5) for v in raw.values())
    for label, v in raw.items():
        v = np.sort(v)
        axes[0].hist(v[v <= hi], bins=80, histtype="step", label=label)
        axes[1].plot(v, np.arange(1, v.size + 1) / v.size, label=label)
    axes[0].set_xlabel("round trip (us)")
    axes[0].set_ylabel("count")
    axes[1].set_xscale("log")
    axes[1].set_xlabel("round trip (us)")
    axes[1].set_ylabel("CDF")
    axes[1].axvline(1000, color="k", lw=0.6, ls=":")
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_throughput(rows: list, path: Path) -> None:
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    n = [r["sessions"] for r in rows]
    axes[0].plot(n, [r["per_s"] for r in rows], "o-")
    axes[0].axhline(20_000, color="k", lw=0.6, ls=":", label="target at 100 sessions")
    axes[0].set_ylabel("session-steps / s")
    axes[0].legend(fontsize=7)
    for key, style in (("median", "o-"), ("p99", "s--")):
        axes[1].plot(n, [r["latency"][key] for r in rows], style, label=key)
    axes[1].set_ylabel("step_many round trip (us)")
    axes[1].set_yscale("log")
    axes[1].legend(fontsize=7)
    for ax in axes:
        ax.set_xscale("log")
        ax.set_xlabel("concurrent sessions")
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_soak(s: dict, path: Path) -> None:
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6, 3))
    ax.plot([x[0] for x in s["samples"]], [x[1] / 1024 for x in s["samples"]], ".-")
    ax.set_xlabel("s into the soak")
    ax.set_ylabel("service VmRSS (MiB)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


# -- the section ---------------------------------------------------------------

def _verdict(ok: bool) -> str:
    return "**met**" if ok else "**not met**"


def measure(quick: bool, sessions: list[int] | None = None, rom: str | None = None) -> dict:
    from aerorom_client import connect, protocol

    samples = 450 if quick else 6000
    rounds = 3 if quick else 6
    warmup = 50 if quick else 500
    sessions = sessions or ([1, 10] if quick else [1, 10, 100, 1000])
    tp_steps, tp_seconds = (50, 3.0) if quick else (2000, 8.0)
    soak_seconds = 3.0 if quick else 120.0
    data: dict = {"samples": samples, "rounds": rounds, "warmup": warmup}
    procs: list[Proc] = []
    with tempfile.TemporaryDirectory(prefix="aerorom-bench-") as tmp:
        try:
            off, ep_off = start_service([], rom)
            procs.append(off)
            mcap, ep_mcap = start_service(["--record", str(Path(tmp) / "mcap")], rom)
            procs.append(mcap)
            rr, ep_rr = start_service(["--record", str(Path(tmp) / "mcap_rr"), "--rerun", str(Path(tmp) / "x.rrd")], rom)
            procs.append(rr)
            clients = {name: connect(ep, prefix=PREFIX, timeout=30.0)
                       for name, ep in (("off", ep_off), ("mcap", ep_mcap), ("rerun", ep_rr))}
            try:
                rom_id = clients["off"].catalog()[0]["id"]
                data["rom"] = clients["off"].catalog()[0].get("name", rom_id)
                sess = {name: c.open(rom_id) for name, c in clients.items()}
                s0 = sess["off"]
                q = [1.0] + [0.0] * (len(s0.modes) - 1)
                cond = [8.0 if n == "mach" else 0.0 for n in s0.conditions]
                request = protocol.encode(protocol.step_request(1, 0.0, cond, q))
                reply_size = len(protocol.encode(s0.step(t=0.0, q=q, conditions=cond).message))
                data["payload"] = {"request_bytes": len(request), "reply_bytes": reply_size,
                                   "modes": len(s0.modes), "conditions": list(s0.conditions)}
                pong_ep = f"tcp/127.0.0.1:{free_port()}"
                pp = Proc([sys.executable, "-m", "tools.bench.served", "--pong", pong_ep,
                           "--size", str(reply_size)], env=_env())
                procs.append(pp)
                pp.wait_for("pong ready", START_TIMEOUT)
                bare = BarePing(pong_ep, request)
                try:
                    bare.pubsub(warmup)
                    bare.query(warmup // 2)
                    for s in sess.values():
                        served_steps(s, warmup, 1)
                    raw: dict = {k: [] for k in ("bare pub/sub", "served, recording off", "served, MCAP on",
                                                 "served, MCAP + Rerun on")}
                    per = samples // rounds
                    counters = {k: 1 + warmup for k in sess}
                    for _ in range(rounds):  # interleaved, so the noise falls on all alike
                        raw["bare pub/sub"].append(bare.pubsub(per))
                        for k, label in (("off", "served, recording off"), ("mcap", "served, MCAP on"),
                                         ("rerun", "served, MCAP + Rerun on")):
                            raw[label].append(served_steps(sess[k], per, counters[k]))
                            counters[k] += per
                    nq = samples // 2
                    raw["bare query/reply"] = [bare.query(nq)]
                    with clients["off"].open(rom_id, rpc=True) as srpc:
                        served_steps(srpc, warmup // 2)
                        raw["served query/reply, recording off"] = [served_steps(srpc, nq, warmup // 2)]
                    data["compute_us"] = stats([s0.step(t=0.0, q=q, conditions=cond).compute_us
                                                for _ in range(200)])
                finally:
                    bare.close()
                raw = {k: np.concatenate(v) for k, v in raw.items()}
                data["latency"] = {k: stats(v) for k, v in raw.items()}
                data["_raw"] = raw
                for s in sess.values():
                    s.close()
            finally:
                for c in clients.values():
                    c.close()
            data["throughput"] = [throughput(off, ep_off, rom_id, n, tp_steps, tp_seconds) for n in sessions]
            data["soak"] = soak(off, ep_off, rom_id, 10, soak_seconds)
        finally:
            for p in reversed(procs):
                p.stop()
    return data


def report(data: dict, fig_dir: Path | None) -> list[str]:
    L = data["latency"]
    bare, bq = L["bare pub/sub"]["median"], L["bare query/reply"]["median"]
    off, mc, rr = L["served, recording off"], L["served, MCAP on"], L["served, MCAP + Rerun on"]
    pay = data["payload"]
    lines = ["## Served step round trip, next to the bare Zenoh floor", "",
             "`python -m tools.bench --only served`. One run: a bare Zenoh pong process and three "
             "`aerorom serve` processes (recording off; `--record TMP`; `--record TMP --rerun TMP/x.rrd`), all on "
             f"tcp/127.0.0.1, serving the ROM `{data.get('rom')}` ({pay['modes']} modes). The client (this process, "
             "Zenoh client mode) sends the same request bytes to the bare pong "
             f"({pay['request_bytes']} B request, {pay['reply_bytes']} B reply) and as `session.step`. The four "
             f"pub/sub measurements are interleaved in {data['rounds']} rounds of "
             f"{data['samples'] // data['rounds']} ({data['samples']} round trips each, after "
             f"{data['warmup']} untimed); the query/reply pair has {data['samples'] // 2} each. Fewer samples "
             "than ideal for a p99 (the 20-minute budget on 2 shared cores); the max is one sample.", "",
             "| round trip | n | median us | p90 | p99 | max | median / bare median |",
             "|---|---:|---:|---:|---:|---:|---:|"]
    for k, v in L.items():
        base = bq if "query" in k else bare
        lines.append(f"| {k} | {v['n']} | {v['median']:.1f} | {v['p90']:.1f} | {v['p99']:.1f} | {v['max']:.0f} | "
                     f"{v['median'] / base:.2f}x |")
    c = data["compute_us"]
    lines += ["", f"Service-side compute per step (`compute_us` in the reply): median {c['median']:.1f} us, "
              f"p99 {c['p99']:.1f} us.", ""]
    if fig_dir is not None:
        lines += ["![latency](figures/served_latency.png)", ""]
    mcap_over = mc["median"] / off["median"] - 1
    rr_over = rr["median"] / off["median"] - 1
    targets = [
        ("served median (recording off) <= 2.5x bare pub/sub median (issues 3, 7)",
         f"{off['median']:.1f} us = {off['median'] / bare:.2f}x", off["median"] <= 2.5 * bare),
        ("served median (MCAP on) <= 2.5x bare pub/sub median (issue 7)",
         f"{mc['median']:.1f} us = {mc['median'] / bare:.2f}x", mc["median"] <= 2.5 * bare),
        ("served p99 < 1 ms with MCAP on (issues 3, 7)", f"{mc['p99']:.0f} us", mc["p99"] < 1000),
        ("MCAP adds at most 15% to the served median (issue 4)", f"{100 * mcap_over:+.1f}%", mcap_over <= 0.15),
        ("MCAP + Rerun add at most 25% to the served median (issue 4)", f"{100 * rr_over:+.1f}%", rr_over <= 0.25),
        ("p99 stays under 1 ms with MCAP + Rerun on (issue 4)", f"{rr['p99']:.0f} us", rr["p99"] < 1000),
    ]
    tp = {r["sessions"]: r for r in data["throughput"]}
    if 100 in tp:
        targets.append(("at least 20,000 session-steps/s with 100 sessions (issue 7)",
                        f"{tp[100]['per_s']:,.0f} /s", tp[100]["per_s"] >= 20_000))
    data["targets"] = [{"target": t, "measured": m, "met": bool(ok)} for t, m, ok in targets]
    lines += ["### Targets", "", "| target | measured | |", "|---|---:|---|"]
    lines += [f"| {t} | {m} | {_verdict(ok)} |" for t, m, ok in targets]
    lines += ["", "## Throughput against concurrent sessions", "",
              "Clients in other processes: 1 client process for 1 session, 2 for 10 and 100, 4 for 1000; each "
              "opens its share of the sessions on the recording-off service and steps them all once per time "
              "step with `Service.step_many` (one batch query per step and client, at most 256 sessions per "
              "batch, the service's `max_batch`). Latency is that of one `step_many` call (a whole batch), "
              "after two untimed warm-up steps (the first steps touch each session's convolution buffers); the "
              "client's retry interval is raised to 30 s so that a slow batch is not re-sent. "
              "Each run is bounded by a step count and by time. Memory per session: the service's VmRSS "
              "(/proc/PID/status) after the clients opened their sessions, minus before, over N; 'stepped': the same after the two warm-up steps (the buffers are "
              "allocated zeroed at open and become resident when first touched); RSS does not drop at close "
              "because the allocator keeps the freed memory.", "",
              "| sessions | client processes | session-steps | s | session-steps/s | batch median us | p90 | p99 "
              "| max | service RSS before MiB | opened | stepped twice | after run | closed | KiB per session opened | stepped |",
              "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in data["throughput"]:
        lt = r["latency"]
        lines.append(f"| {r['sessions']} | {r['processes']} | {r['session_steps']:,} | {r['span_s']:.1f} | "
                     f"{r['per_s']:,.0f} | {lt['median']:.0f} | {lt['p90']:.0f} | {lt['p99']:.0f} | {lt['max']:.0f} | "
                     f"{r['rss_before_kib'] / 1024:.1f} | {r['rss_opened_kib'] / 1024:.1f} | "
                     f"{r['rss_warmed_kib'] / 1024:.1f} | {r['rss_after_run_kib'] / 1024:.1f} | "
                     f"{r['rss_closed_kib'] / 1024:.1f} | {r['kib_per_session']:.1f} | "
                     f"{r['kib_per_session_stepped']:.1f} |")
    lines.append("")
    if fig_dir is not None:
        lines += ["![throughput](figures/served_throughput.png)", ""]
    s = data["soak"]
    lines += ["## Service RSS over a long run", "",
              f"{s['sessions']} sessions stepped by one client process with `step_many` for {s['seconds']:.0f} s "
              f"({s['session_steps']:,} session-steps, batch median {s['latency']['median']:.0f} us, p99 "
              f"{s['latency']['p99']:.0f} us) on the recording-off service; VmRSS sampled every second: "
              f"{s['rss_start_kib'] / 1024:.1f} MiB at the start, {s['rss_end_kib'] / 1024:.1f} MiB at the end; "
              f"least-squares slope {s['slope_kib_per_min']:+.1f} KiB/min over the whole soak, "
              f"{s['slope_second_half_kib_per_min']:+.1f} KiB/min over its second half.", ""]
    if fig_dir is not None:
        lines += ["![rss](figures/served_rss.png)", ""]
    return lines


def run(quick: bool, fig_dir: Path | None, sessions: list[int] | None = None, rom: str | None = None):
    """The served section: (markdown lines, data). ``fig_dir`` None: no plots."""
    t0 = time.perf_counter()
    data = measure(quick, sessions, rom)
    raw = data.pop("_raw")
    if fig_dir is not None:
        plot_latency(raw, fig_dir / "served_latency.png")
        plot_throughput(data["throughput"], fig_dir / "served_throughput.png")
        plot_soak(data["soak"], fig_dir / "served_rss.png")
    lines = report(data, fig_dir)
    lines += [f"(served section: {time.perf_counter() - t0:.0f} s)", ""]
    return lines, data


if __name__ == "__main__":
    if sys.argv[1:2] == ["--pong"]:
        pong(sys.argv[2], int(sys.argv[sys.argv.index("--size") + 1]))
    elif sys.argv[1:2] == ["--worker"]:
        ep, rom_id, n, steps, seconds = sys.argv[2:7]
        worker(ep, rom_id, int(n), int(steps), float(seconds))
    else:
        quick = "--quick" in sys.argv
        print("\n".join(run(quick, None)[0]))
