"""Build the FMU of a served ROM and simulate it with FMPy: a Mach ramp and modal oscillations.

Start a service first (``aerorom serve``), then:

    python examples/fmu_simulate.py --endpoint tcp/127.0.0.1:7447 --steps 50

The FMU (FMI 2.0 co-simulation, docs/fmi.md) is what Simulink, OpenModelica
or Dymola would load; FMPy stands in for them here. Each communication step
is ``--multiple`` ROM time steps (the FMU's step size must be a whole
multiple of the ROM's dt). Needs the ``fmi`` extra: pip install 'aerorom[fmi]'.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import numpy as np


def schedule(inputs: list[str], conditions: list[str], box: dict, t: np.ndarray) -> np.ndarray:
    """FMPy's input signal: conditions ramp across the sampled box, modes oscillate at a fifth of their range."""
    sig = np.zeros(t.size, dtype=[("time", np.float64)] + [(n, np.float64) for n in inputs])
    sig["time"] = t
    s = np.linspace(0.0, 1.0, t.size)
    for k, n in enumerate(inputs):
        lo, hi = box[n]
        if n in conditions:
            sig[n] = lo + (0.25 + 0.5 * s) * (hi - lo)  # from a quarter to three quarters of the box
        else:
            sig[n] = 0.2 * max(abs(lo), abs(hi)) * np.sin(2 * np.pi * (k + 1) * s)
    return sig


def main(endpoint: str, rom: str | None, steps: int, multiple: int, fmu: str | None, with_fc: bool,
         rows: int = 8) -> dict:
    import fmpy
    from fmpy.model_description import read_model_description

    from aerorom_client import connect
    from aerorom_service.fmi import build_fmu, spec_from_catalog

    if rom is None:  # the first ROM the service serves
        with connect(endpoint) as service:
            rom = service.catalog()[0]["id"]
    spec = spec_from_catalog(rom, endpoint=endpoint, with_fc=with_fc)
    with tempfile.TemporaryDirectory(prefix="aerorom-fmu-example-") as tmp:
        path = build_fmu(spec, Path(fmu) if fmu else Path(tmp) / "AeroRom.fmu")
        md = read_model_description(str(path))
        dt = float(md.defaultExperiment.stepSize)
        inputs = [v.name for v in md.modelVariables if v.causality == "input"]
        outputs = [v.name for v in md.modelVariables if v.causality == "output"]
        print(f"FMU {path.name}: FMI {md.fmiVersion} co-simulation of ROM {rom}, dt = {dt:g} s, "
              f"inputs {', '.join(inputs)}; {len(outputs)} outputs")
        h = multiple * dt
        t = np.arange(steps + 1) * h
        sig = schedule(inputs, spec["rom"]["conditions"], spec["rom"]["box"], t)
        t0 = time.perf_counter()
        res = fmpy.simulate_fmu(str(path), start_time=0.0, stop_time=steps * h, output_interval=h, input=sig)
        elapsed = time.perf_counter() - t0
    shown = [n for n in outputs if not n.startswith("fc.")][:3] + [n for n in outputs if n.startswith("fc.")][:1]
    print(f"simulated {len(res) - 1} communication steps of {multiple} x dt with FMPy {fmpy.__version__} "
          f"in {elapsed:.2f} s (with connecting and opening the session); served steps: {res['seq'][-1]}")
    print("  outputs at t answer the inputs set at t - h (one served step per dt, inputs held over the step)")
    header = f"  {'t [s]':>10} " + " ".join(f"{n:>8}" for n in inputs) + " " + " ".join(f"{n:>12}" for n in shown)
    print(header)
    picks = np.unique(np.linspace(1, len(res) - 1, min(rows, len(res) - 1)).round().astype(int))
    for i in picks:
        u = sig[i - 1]  # the inputs of the step answered at t[i]
        print(f"  {res['time'][i]:10.3e} " + " ".join(f"{u[n]:8.3f}" for n in inputs) + " "
              + " ".join(f"{res[n][i]:12.5e}" for n in shown))
    n_oob = int(np.count_nonzero(res["out_of_box_mask"])) if "out_of_box_mask" in res.dtype.names else 0
    print(f"  communication steps with an input outside the sampled box: {n_oob}")
    return {"steps": len(res) - 1, "served": int(res["seq"][-1]), "outputs": outputs}


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="fmu_simulate", description=__doc__.split("\n")[0])
    p.add_argument("--endpoint", default="tcp/127.0.0.1:7447", help="the running service's Zenoh endpoint")
    p.add_argument("--rom", help="ROM id (default: the first the service serves)")
    p.add_argument("--steps", type=int, default=50, help="communication steps")
    p.add_argument("--multiple", type=int, default=1, help="ROM time steps per communication step (k in h = k dt)")
    p.add_argument("--fmu", metavar="FILE.fmu", help="keep the FMU here (default: a temporary file)")
    p.add_argument("--with-fc", action="store_true", help="also output f_c per output")
    a = p.parse_args()
    main(a.endpoint, a.rom, a.steps, a.multiple, a.fmu, a.with_fc)
