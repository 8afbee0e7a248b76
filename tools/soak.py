"""Soak: many sessions for many steps against one recording service; RSS slope, log rotation, every step answered.

    python -m tools.soak --sessions 100 --steps 100000 --json soak.json --figure soak.png

One ``aerorom serve`` child process on a free ``tcp/127.0.0.1`` port (prefix
``soak``, the given or default ROM) records to a temporary folder with
``--record-max-bytes`` (rotation). ``--workers`` client processes open their
share of the sessions and step them all once per time step with
``Service.step_many`` (one batch query per time step and worker), with inputs
that differ per session and step. Each worker checks every reply: its
``seq`` is the one sent (nothing skipped, nothing doubled), and the outputs
of its first session equal, bit for bit, an in-process ``Simulation`` of the
same inputs. The parent samples the service's VmRSS every second.

At the end: the service is stopped with SIGTERM (it must exit 0 and finish
its MCAP files); every file must open with the indexed reader (a finished
file: summary and footer), and the ``outputs`` message counts of the files'
summaries, per session, must equal the steps the workers had answered. The
service's log must hold no traceback. The report: steps, steps/s, RSS at the
start and the end, least-squares slope (KiB/min) over the whole run and over
its second half, files and bytes written. Exit code 1 if any check fails.
Every process listens and connects on 127.0.0.1 only (scouting off).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from .service_process import LineReader, free_port

__all__ = ["run", "main"]

PREFIX = "soak"


def _rss_kib(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise RuntimeError(f"no VmRSS for pid {pid}")


def _inputs(rom, k0: int, k1: int, n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Conditions ``(k1-k0, n, nc)`` and modal inputs ``(k1-k0, n, m)`` of steps ``k0..k1-1`` for ``n`` sessions."""
    nc, m = len(rom.conditions), len(rom.modes)
    lo, hi = np.asarray(rom.box_lo, dtype=float), np.asarray(rom.box_hi, dtype=float)
    rng = np.random.default_rng(seed)
    phase = rng.uniform(0, 2 * np.pi, (n, max(1, nc + m)))
    period = rng.uniform(50, 5000, (n, max(1, nc + m)))
    k = np.arange(k0, k1, dtype=float)[:, None, None]
    mid, half = (lo + hi) / 2, 0.45 * (hi - lo)
    x = mid + half * np.sin(2 * np.pi * k / period[None] + phase[None])[..., : nc + m]
    return x[..., :nc], x[..., nc:]


def worker(endpoint: str, rom_path: str, n: int, steps: int, seed: int) -> int:
    """Open ``n`` sessions, step them ``steps`` times with ``step_many``, check every reply; print a JSON line."""
    from aerorom_client import connect

    from aerorom_service.online.evaluator import Simulation, SimulationOptions
    from aerorom_service.rom.file import load_rom

    rom = load_rom(rom_path)
    names = list(rom.conditions)
    with connect(endpoint, prefix=PREFIX, timeout=60.0) as service:
        sessions = [service.open(rom.name, timeout=60.0) for _ in range(n)]
        print("opened", flush=True)
        sys.stdin.readline()
        block = 1000
        ref_out = np.empty((steps, len(rom.outputs)))
        got0 = np.empty_like(ref_out)
        sim = Simulation(rom, SimulationOptions())
        answered = bad_seq = 0
        t0 = time.perf_counter()
        lat = []
        for b0 in range(0, steps, block):
            b1 = min(steps, b0 + block)
            C, Q = _inputs(rom, b0, b1, n, seed)
            ref_out[b0:b1] = sim.run(C[:, 0, :], Q[:, 0, :]).outputs
            for i in range(b1 - b0):
                rows = [{"q": Q[i, j].tolist(), "conditions": dict(zip(names, C[i, j].tolist()))} for j in range(n)]
                ts = time.perf_counter()
                replies = service.step_many(sessions, rows, timeout=120.0, retry_interval=60.0)
                lat.append(time.perf_counter() - ts)
                want = b0 + i + 1
                bad_seq += sum(r.seq != want for r in replies)
                answered += len(replies)
                got0[b0 + i] = replies[0].message["outputs"]
            print(f"progress {b1}", flush=True)
        elapsed = time.perf_counter() - t0
        same = bool(np.array_equal(got0.view(np.uint64), ref_out.view(np.uint64)))
        ids = [s.id for s in sessions]
        for s in sessions:
            s.close()
    lat_us = np.asarray(lat) * 1e6
    print(json.dumps({"sessions": ids, "steps": steps, "answered": answered, "bad_seq": bad_seq,
                      "first_session_bit_identical": same, "elapsed": elapsed,
                      "batch_us": {"median": float(np.median(lat_us)), "p99": float(np.percentile(lat_us, 99)),
                                   "max": float(lat_us.max())}}), flush=True)
    return 0


def _mcap_counts(files: list[Path]) -> tuple[dict[str, int], list[str]]:
    """Steps (``outputs`` messages) per session over finished MCAP files, from their summaries; problems."""
    from mcap.reader import make_reader

    from aerorom_service.telemetry import channels as C

    counts: dict[str, int] = {}
    problems = []
    for p in files:
        try:
            with open(p, "rb") as f:
                summary = make_reader(f).get_summary()
        except Exception as e:  # noqa: BLE001 - a file that is not finished
            problems.append(f"{p.name}: not a finished MCAP file ({type(e).__name__}: {e})")
            continue
        if summary is None or summary.statistics is None:
            problems.append(f"{p.name}: no summary statistics")
            continue
        for cid, cnt in summary.statistics.channel_message_counts.items():
            ch = summary.channels[cid]
            key, kind = C.parse_topic(ch.topic) or (None, "")
            sid = ch.metadata.get("session", key)  # the named layout keeps the session id in the channel metadata
            if kind == "outputs" and sid is not None:
                counts[sid] = counts.get(sid, 0) + cnt
    return counts, problems


def _slope(t: np.ndarray, m: np.ndarray) -> float:
    return float(np.polyfit(t, m, 1)[0]) * 60 if len(t) > 2 else 0.0


#: seconds of the run left out of the "after warm-up" figures: the sessions' buffers, reply caches and the
#: recorder's queue fill up in the first seconds of stepping
WARMUP_S = 60.0


def rss_figures(samples) -> dict:
    """RSS figures of ``samples`` ``(t s, VmRSS KiB, step)``: least-squares slopes (KiB/min), range after warm-up."""
    s = np.asarray(samples, dtype=float).reshape(-1, 3)
    t, m = s[:, 0], s[:, 1]
    half, warm = t >= t[-1] / 2 if t.size else t, t >= WARMUP_S
    out = {"rss_slope_kib_per_min": _slope(t, m), "rss_slope_second_half_kib_per_min": _slope(t[half], m[half]),
           "rss_slope_after_warmup_kib_per_min": _slope(t[warm], m[warm])}
    if warm.any():
        out.update(rss_after_warmup_min_kib=int(m[warm].min()), rss_after_warmup_max_kib=int(m[warm].max()))
    return out


def run(sessions: int = 100, steps: int = 100_000, workers: int = 2, rom: str | None = None,
        record_max_bytes: int = 64 << 20, record_dir: str | None = None, seed: int = 1,
        progress=print) -> dict:
    """Run the soak (see the module docstring); returns the report (``ok`` False if any check failed)."""
    from aerorom_service.defaults import ensure_default_rom

    rom_path = str(rom or ensure_default_rom())
    own_dir = record_dir is None
    rec = Path(record_dir or tempfile.mkdtemp(prefix="aerorom-soak-"))
    rec.mkdir(parents=True, exist_ok=True)
    ep = f"tcp/127.0.0.1:{free_port()}"
    log_path = rec / "service.log"
    cmd = [sys.executable, "-m", "aerorom_service.serve", "--listen", ep, "--prefix", PREFIX, "--mode", "peer",
           "--roms", rom_path, "--record", str(rec / "mcap"), "--record-max-bytes", str(record_max_bytes),
           "--max-sessions", str(max(1000, sessions)), "--log-level", "info", "--instance-id", "soak"]
    env = {**os.environ, "PYTHONUNBUFFERED": "1", "RERUN_ANALYTICS": "0"}
    with open(log_path, "w") as log_file:
        svc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=log_file, text=True, env=env)
    out = LineReader(svc.stdout)
    shares = [sessions // workers + (1 if i < sessions % workers else 0) for i in range(workers)]
    procs: list[subprocess.Popen] = []
    report: dict = {"command": " ".join(sys.argv), "sessions": sessions, "steps_per_session": steps,
                    "workers": workers, "rom": rom_path, "record_max_bytes": record_max_bytes}
    try:
        out.wait_for("ready", 120)
        pid = svc.pid
        readers = []
        for i, share in enumerate(shares):
            p = subprocess.Popen([sys.executable, "-m", "tools.soak", "--worker", ep, rom_path,
                                  str(share), str(steps), str(seed + i)], stdin=subprocess.PIPE,
                                 stdout=subprocess.PIPE, text=True, env=env)
            procs.append(p)
            readers.append(LineReader(p.stdout))
        for r in readers:
            r.wait_for("opened", 300)
        rss0 = _rss_kib(pid)
        for p in procs:
            p.stdin.write("go\n")
            p.stdin.flush()
        t0 = time.monotonic()
        samples: list[tuple[float, int, int]] = []
        next_report = t0
        while any(p.poll() is None for p in procs):
            done = sum(int(next((ln.split()[1] for ln in reversed(r.lines) if ln.startswith("progress")), 0))
                       for r in readers) // max(1, len(readers))
            samples.append((time.monotonic() - t0, _rss_kib(pid), done))
            if time.monotonic() >= next_report:
                progress(f"soak: {samples[-1][0]:.0f} s, step {done}/{steps}, service RSS {samples[-1][1] / 1024:.1f} MiB")
                next_report += 60
            time.sleep(1.0)
        wall = time.monotonic() - t0
        results = []
        for p, r in zip(procs, readers):
            r.join(30)
            line = next((ln for ln in reversed(r.lines) if ln.startswith("{")), None)
            results.append(json.loads(line) if line else {"error": f"worker exited {p.returncode}"})
        rss_end = _rss_kib(pid)
        svc.send_signal(signal.SIGTERM)
        code = svc.wait(timeout=300)
        out.join(30)
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        if svc.poll() is None:
            svc.kill()
            svc.wait(timeout=30)
    files = sorted((rec / "mcap").glob("*.mcap"))
    counts, problems = _mcap_counts(files)
    log_text = log_path.read_text()
    m = np.array([s[1] for s in samples], dtype=float)
    answered = sum(r.get("answered", 0) for r in results)
    expected = sessions * steps
    checks = {
        "every step answered": answered == expected,
        "every reply's seq as sent": all(r.get("bad_seq", 1) == 0 for r in results),
        "first session of each worker bit-identical to the in-process Simulation":
            all(r.get("first_session_bit_identical") is True for r in results),
        "service exited 0 on SIGTERM": code == 0,
        "every MCAP file finished (indexed reader opens it)": not problems,
        "log rotation: more than one file": len(files) > 1,
        "every answered step in the log, per session": all(
            counts.get(sid, 0) == steps for r in results for sid in r.get("sessions", [])) and len(counts) == sessions,
        "no traceback in the service's log": "Traceback" not in log_text,
    }
    report.update({
        "ok": all(checks.values()), "checks": checks, "problems": problems,
        "answered": answered, "expected": expected, "wall_s": wall, "steps_per_s": answered / wall if wall else 0.0,
        "rss_start_kib": rss0, "rss_end_kib": rss_end,
        "rss_min_kib": int(m.min()) if m.size else None, "rss_max_kib": int(m.max()) if m.size else None,
        **(rss_figures(samples) if samples else {}),
        "mcap_files": len(files), "mcap_bytes": sum(p.stat().st_size for p in files),
        "logged_steps": sum(counts.values()), "workers_report": results,
        "service_stdout": out.lines[-len(files) - 3:], "samples": samples,
    })
    if own_dir:
        shutil.rmtree(rec, ignore_errors=True)
    else:
        report["record_dir"] = str(rec)
    return report


def plot(report: dict, path: str | Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    s = np.array(report["samples"], dtype=float)
    fig, ax = plt.subplots(figsize=(8, 3.4))
    ax.plot(s[:, 0] / 60, s[:, 1] / 1024, lw=1)
    ax.set_xlabel("minutes")
    ax.set_ylabel("service VmRSS (MiB)")
    f = rss_figures(report["samples"])
    ax.axvline(WARMUP_S / 60, color="0.8", lw=0.8)
    ax.set_title(f"{report['sessions']} sessions x {report['steps_per_session']:,} steps, MCAP recording with rotation; "
                 f"slope after {WARMUP_S:.0f} s {f['rss_slope_after_warmup_kib_per_min']:+.0f} KiB/min", fontsize=9)
    ax2 = ax.twinx()
    ax2.plot(s[:, 0] / 60, s[:, 2], color="0.6", lw=0.8, ls="--")
    ax2.set_ylabel("time step reached", color="0.4")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--worker"]:
        ep, rom_path, n, steps, seed = argv[1:6]
        return worker(ep, rom_path, int(n), int(steps), int(seed))
    p = argparse.ArgumentParser(prog="python -m tools.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--sessions", type=int, default=100)
    p.add_argument("--steps", type=int, default=100_000, help="steps per session")
    p.add_argument("--workers", type=int, default=2, help="client processes")
    p.add_argument("--rom", help="ROM file (default: the default ROM)")
    p.add_argument("--record-max-bytes", type=int, default=64 << 20, help="MCAP rotation size")
    p.add_argument("--record-dir", help="keep the recordings and the service log here (default: a temporary folder)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--json", help="write the report here")
    p.add_argument("--figure", help="plot the service's RSS over time here (PNG)")
    a = p.parse_args(argv)
    rep = run(a.sessions, a.steps, a.workers, a.rom, a.record_max_bytes, a.record_dir, a.seed)
    if a.json:
        Path(a.json).write_text(json.dumps(rep, indent=1))
    if a.figure:
        plot(rep, a.figure)
    for name, ok in rep["checks"].items():
        print(f"{'ok  ' if ok else 'FAIL'} {name}")
    print(f"{rep['answered']:,} steps answered of {rep['expected']:,} in {rep['wall_s']:.0f} s "
          f"({rep['steps_per_s']:,.0f}/s); service RSS {rep['rss_start_kib'] / 1024:.1f} -> "
          f"{rep['rss_end_kib'] / 1024:.1f} MiB, slope {rep['rss_slope_kib_per_min']:+.1f} KiB/min, "
          f"after {WARMUP_S:.0f} s {rep.get('rss_slope_after_warmup_kib_per_min', 0.0):+.1f} "
          f"(second half {rep['rss_slope_second_half_kib_per_min']:+.1f}); {rep['mcap_files']} MCAP files, "
          f"{rep['mcap_bytes'] / 2**20:.0f} MiB, {rep['logged_steps']:,} steps logged")
    for pr in rep["problems"]:
        print("problem:", pr)
    return 0 if rep["ok"] else 1


if __name__ == "__main__":
    sys.exit(main())
