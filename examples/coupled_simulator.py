"""An external simulator coupled to the aerorom service: the half-diamond's three modes on springs.

The structure lives here, in this process; only its aerodynamic loads come
from the service, one time step at a time.

Structural model, per unit span, one degree of freedom per chordwise mode
``phi_k`` (max |phi_k| = 1, the ROM's modes): the surface moves by
``w(x, t) = h sum_k q_k(t) phi_k(x)`` with ``h`` the ROM's mode amplitude
(3.2e-4 m for the half-diamond: ``q`` counts multiples of ``h``), and

    M_k (q_k'' + 2 zeta_k omega_k q_k' + omega_k^2 q_k) = F_k,
    M_k = m_k h^2,          F_k = q_inf c h gaf_k,

where ``m_k`` is the modal mass per unit span [kg/m], ``q_inf = gamma p_inf
M^2 / 2`` the dynamic pressure at the altitude of the ROM (US76: p_inf from
``--p-inf``), ``c`` the chord and ``gaf_k`` the service's generalized
aerodynamic force coefficient (``gaf_k = int (p_l - p_u) phi_k dx / (q_inf
c)``, so ``q_inf c h gaf_k`` is the work-conjugate force of ``q_k``).

Integration: Newmark average acceleration (unconditionally stable, no
numerical damping) with the ROM's ``dt``, staggered explicitly: step ``n``
sends ``q_n`` at Mach ``M(t_n)`` and gets ``gaf(t_n)``, which drives the
structure from ``n`` to ``n + 1``. The Mach number ramps linearly from
``--mach-start`` to ``--mach-end``.

Pacing (``--pace-hz``, default 1000): as a hardware-in-the-loop rig would,
step ``n`` is sent at ``t_start + n / pace_hz`` of wall time (at once after
an overrun), and a reply later than the next frame is a deadline **miss**;
the summary gives the misses and the round trip's p50, p99 and p99.9
(``--pace-hz 0``: as fast as the service answers).

    python examples/coupled_simulator.py --endpoint tcp/127.0.0.1:7447 --steps 5000 --plot out.png
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from aerorom_client import connect

#: modal masses per unit span [kg/m], frequencies [Hz], damping ratios: our choice for a thin steel panel
MASSES = np.array([15.0, 15.0, 15.0])
FREQUENCIES = np.array([60.0, 150.0, 300.0])
DAMPING = np.array([0.02, 0.02, 0.02])
GAMMA = 1.4
P_INF_27KM = 1847.5  # Pa, US Standard Atmosphere 1976 at 27 km (the half-diamond ROM's altitude)
CHORD = 1.6  # m
MODE_AMPLITUDE = 3.2e-4  # m: h, one unit of q


class ModalStructure:
    """Three uncoupled damped oscillators in ``q``, advanced by Newmark average acceleration."""

    def __init__(self, dt: float, masses=MASSES, frequencies=FREQUENCIES, damping=DAMPING, h=MODE_AMPLITUDE):
        self.dt = dt
        self.M = np.asarray(masses, dtype=float) * h * h
        w = 2.0 * np.pi * np.asarray(frequencies, dtype=float)
        self.C = 2.0 * np.asarray(damping, dtype=float) * w * self.M
        self.K = w * w * self.M
        self.q = np.zeros_like(self.M)
        self.v = np.zeros_like(self.M)
        self.a = np.zeros_like(self.M)
        self._keff = self.K + 2.0 * self.C / dt + 4.0 * self.M / dt**2

    def start(self, force: np.ndarray) -> None:
        self.a = (force - self.C * self.v - self.K * self.q) / self.M

    def advance(self, force: np.ndarray) -> np.ndarray:
        """q at the next step under ``force`` (held over the step, explicit staggering)."""
        dt, M, C = self.dt, self.M, self.C
        rhs = force + M * (4.0 * self.q / dt**2 + 4.0 * self.v / dt + self.a) + C * (2.0 * self.q / dt + self.v)
        q = rhs / self._keff
        v = 2.0 * (q - self.q) / dt - self.v
        a = 4.0 * (q - self.q) / dt**2 - 4.0 * self.v / dt - self.a
        self.q, self.v, self.a = q, v, a
        return q


def main(endpoint: str, steps: int, *, prefix: str = "aerorom", rom: str | None = None, mach_start: float = 6.0,
         mach_end: float = 8.0, p_inf: float = P_INF_27KM, chord: float = CHORD, h: float = MODE_AMPLITUDE,
         variant: str = "corrected", convolution: str = "exact", plot: str | None = None, quiet: bool = False,
         pace_hz: float = 1000.0) -> dict:
    with connect(endpoint, prefix=prefix) as service:
        catalog = service.catalog()
        entry = next((e for e in catalog if rom in (None, e["id"], e["name"])), None)
        if entry is None:
            raise SystemExit(f"no ROM {rom!r} served; the catalog has {[e['id'] for e in catalog]}")
        gafs = [o for o in entry["outputs"] if o.startswith("gaf")]
        if len(gafs) != len(entry["modes"]) or entry["conditions"] != ["mach"]:
            raise SystemExit(f"ROM {entry['id']} does not look like the half-diamond (modes {entry['modes']}, outputs {entry['outputs']})")
        dt = entry["dt"]
        structure = ModalStructure(dt, h=h)
        t = np.arange(steps) * dt
        mach = np.linspace(mach_start, mach_end, steps)
        q_hist = np.zeros((steps, len(gafs)))
        gaf_hist = np.zeros((steps, len(gafs)))
        cl_hist = np.zeros(steps)
        oob = 0
        rtt = np.zeros(steps)
        late = np.zeros(steps, dtype=bool)
        period = 1.0 / pace_hz if pace_hz > 0 else 0.0
        with service.open(entry["id"], variant=variant, convolution=convolution) as session:
            q = structure.q.copy()
            start = time.perf_counter() + 0.01
            for n in range(steps):
                if period:  # the frame's start: wait for it (a late frame starts at once)
                    due = start + n * period
                    left = due - time.perf_counter()
                    if left > 0:
                        time.sleep(left)
                t0 = time.perf_counter()
                r = session.step(t=t[n], q=q, mach=mach[n])
                t1 = time.perf_counter()
                rtt[n] = t1 - t0
                late[n] = bool(period) and t1 > due + period
                gaf = np.array([r.outputs[g] for g in gafs])
                q_inf = 0.5 * GAMMA * p_inf * mach[n] ** 2
                force = q_inf * chord * h * gaf
                q_hist[n], gaf_hist[n], cl_hist[n] = q, gaf, r.outputs.get("cl", np.nan)
                oob += bool(r.out_of_box)
                if n == 0:
                    structure.start(force)
                q = structure.advance(force)
            instance = session.instance
    summary = {
        "rom": entry["id"],
        "content_hash": entry["content_hash"],
        "instance": instance,
        "steps": steps,
        "simulated_s": steps * dt,
        "mach": [mach_start, mach_end],
        "max_abs_q": np.abs(q_hist).max(axis=0).tolist(),
        "final_q": q_hist[-1].tolist(),
        "final_gaf": gaf_hist[-1].tolist(),
        "out_of_box_steps": oob,
        "round_trip_us_median": float(np.median(rtt) * 1e6),
        "round_trip_us_p99": float(np.percentile(rtt, 99) * 1e6),
        "round_trip_us_p999": float(np.percentile(rtt, 99.9) * 1e6),
        "wall_s": float(rtt.sum()),
        "pace_hz": float(pace_hz),
        "deadline_misses": int(late.sum()),
    }
    if not quiet:
        print(f"coupled {steps} steps ({steps * dt * 1e3:.1f} ms simulated) of ROM {entry['id']} "
              f"on instance {instance}, Mach {mach_start:g} -> {mach_end:g}")
        for k, g in enumerate(gafs):
            print(f"  mode {k + 1}: {FREQUENCIES[k]:g} Hz, max |q| {summary['max_abs_q'][k]:.4g} h, "
                  f"final q {summary['final_q'][k]:+.4g} h, final {g} {summary['final_gaf'][k]:+.4g}")
        print(f"  steps outside the sampled box: {oob}")
        print(f"  service round trip: median {summary['round_trip_us_median']:.0f} us, "
              f"p99 {summary['round_trip_us_p99']:.0f} us, {summary['wall_s']:.2f} s in all")
        if period:
            print(f"  paced at {pace_hz:g} Hz: {summary['deadline_misses']} of {steps} replies missed their "
                  f"{period * 1e6:.0f} us deadline ({summary['deadline_misses'] * 1e4 / steps:.1f} per 10,000); "
                  f"round trip p50 {summary['round_trip_us_median']:.0f} us, p99 {summary['round_trip_us_p99']:.0f}"
                  f" us, p99.9 {summary['round_trip_us_p999']:.0f} us")
    if plot:
        write_plot(plot, t, mach, q_hist, gaf_hist, cl_hist, gafs)
        summary["plot"] = plot
        if not quiet:
            print(f"  plot: {plot}")
    return summary


def write_plot(path: str, t, mach, q, gaf, cl, gafs) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
    ms = t * 1e3
    for k in range(q.shape[1]):
        axes[0].plot(ms, q[:, k], label=f"q{k + 1} ({FREQUENCIES[k]:g} Hz)")
        axes[1].plot(ms, gaf[:, k], label=gafs[k])
    axes[0].set_ylabel("modal displacement [h]")
    axes[1].set_ylabel("generalized force coeff.")
    axes[2].plot(ms, cl, color="k", label="cl")
    axes[2].set_ylabel("cl")
    ax2 = axes[2].twinx()
    ax2.plot(ms, mach, color="tab:red", linestyle="--", label="Mach")
    ax2.set_ylabel("Mach", color="tab:red")
    axes[2].set_xlabel("t [ms]")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
    fig.suptitle("Half-diamond modes coupled to the aerorom service")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="coupled_simulator", description=__doc__.split("\n")[0])
    parser.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="the service's Zenoh endpoint")
    parser.add_argument("--prefix", default="aerorom", help="the service's key prefix")
    parser.add_argument("--rom", help="ROM id (default: the first one in the catalog)")
    parser.add_argument("--steps", type=int, default=5000, help="time steps (of the ROM's dt)")
    parser.add_argument("--mach-start", type=float, default=6.0)
    parser.add_argument("--mach-end", type=float, default=8.0)
    parser.add_argument("--variant", default="corrected", choices=["corrected", "B", "linear"])
    parser.add_argument("--convolution", default="exact", choices=["exact", "state-space"],
                        help="state-space: the service's ERA realization of the step responses (docs/protocol.md)")
    parser.add_argument("--plot", metavar="PNG", help="write a plot of the coupled response")
    parser.add_argument("--pace-hz", type=float, default=1000.0,
                        help="send step n at n / PACE_HZ s of wall time, count replies later than the next frame "
                             "(0: unpaced)")
    parser.add_argument("-q", "--quiet", action="store_true")
    a = parser.parse_args()
    main(a.endpoint, a.steps, prefix=a.prefix, rom=a.rom, mach_start=a.mach_start, mach_end=a.mach_end,
         variant=a.variant, convolution=a.convolution, plot=a.plot, quiet=a.quiet, pace_hz=a.pace_hz)
