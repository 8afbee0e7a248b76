"""The FMI 2.0 co-simulation FMU (``aerorom fmu build``), simulated with FMPy against a service on loopback.

FMPy loads the FMU into this process (pythonfmu runs the slave in this
interpreter); every FMI double reaches the client as the same Python float
and every reply float comes back unchanged, so the FMU's outputs must be the
client's bit for bit. Each FMU run is bounded: a run that hangs fails.
"""

from __future__ import annotations

import json
import re
import subprocess
import threading
import zipfile

import numpy as np
import pytest

pytest.importorskip("pythonfmu")
fmpy = pytest.importorskip("fmpy")

from fmpy.fmi1 import FMICallException  # noqa: E402
from fmpy.model_description import read_model_description  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from aerorom_client import connect  # noqa: E402
from aerorom_service.fmi import FmuBuildError, build_fmu, make_spec, spec_from_catalog, spec_from_rom_file  # noqa: E402

from .helpers import fmu_cli, same_bits  # noqa: E402
from .service_helpers import PY, ROOT, ServiceProcess, free_port, wait_until  # noqa: E402

pytestmark = pytest.mark.slow
FMI2_FATAL = 4
RUN_BOUND = 120.0  # seconds: far beyond any run here; only a hang reaches it


def bounded(fn, *args, **kwargs):
    """``fn(*args, **kwargs)`` in a thread; its result, or its exception re-raised; fails if it outlives RUN_BOUND."""
    out: dict = {}

    def target():
        try:
            out["value"] = fn(*args, **kwargs)
        except BaseException as e:  # noqa: BLE001 - handed back to the test
            out["error"] = e

    th = threading.Thread(target=target, daemon=True)
    th.start()
    th.join(RUN_BOUND)
    assert not th.is_alive(), f"the FMU run did not return within {RUN_BOUND} s (a hang)"
    if "error" in out:
        raise out["error"]
    return out["value"]


class Log:
    """An FMPy logger callback that keeps (status, message) of every FMI log call."""

    def __init__(self):
        self.records: list[tuple[int, str]] = []

    def __call__(self, env, instance, status, category, message):
        self.records.append((int(status), message.decode(errors="replace")))

    def errors(self) -> list[str]:
        return [m for s, m in self.records if s >= 3]


@pytest.fixture(scope="module")
def fmu(served, tmp_path_factory):
    """The FMU of the served ROM, with f_c outputs, built from the service's catalog: (path, spec)."""
    with connect(served.endpoint) as service:
        rom_id = service.catalog()[0]["id"]
    spec = spec_from_catalog(rom_id, endpoint=served.endpoint, with_fc=True)
    path = build_fmu(spec, tmp_path_factory.mktemp("fmu") / "AeroRom.fmu")
    return path, spec


def signal(spec: dict, t: np.ndarray, seed: int = 0) -> np.ndarray:
    """FMPy input signal: Mach ramps past the box's upper edge (clamped), modes random in their box."""
    rom = spec["rom"]
    rng = np.random.default_rng(seed)
    names = rom["conditions"] + rom["modes"]
    sig = np.zeros(t.size, dtype=[("time", np.float64)] + [(n, np.float64) for n in names])
    sig["time"] = t
    for n in rom["conditions"]:
        lo, hi = rom["box"][n]
        sig[n] = np.linspace(lo + 0.25 * (hi - lo), hi + 0.1 * (hi - lo), t.size)
    for n in rom["modes"]:
        lo, hi = rom["box"][n]
        sig[n] = rng.uniform(0.5 * lo, 0.5 * hi, t.size)
    return sig


def client_steps(endpoint: str, spec: dict, rows) -> list:
    """The client's replies to the same steps: ``rows`` of (t, conditions, q)."""
    p = spec["parameters"]
    with connect(endpoint) as service, service.open(p["rom_id"], variant=p["variant"], blend=str(p["blend"]),
                                                   out_of_box=p["out_of_box"]) as s:
        return [s.step(t=t, q=q, conditions=c) for t, c, q in rows]


def instance_sessions(endpoint: str) -> int:
    with connect(endpoint) as service:
        return sum(cat["sessions"] for cat in service.instances().values())


# -- the model description ------------------------------------------------------------
def test_the_model_description_validates_and_names_the_rom(fmu, hypersonic_small):
    path, spec = fmu
    rom = hypersonic_small[0]
    assert validate_fmu(str(path)) == []
    md = read_model_description(str(path), validate=True, validate_variable_names=True, validate_model_structure=True)
    assert md.fmiVersion == "2.0" and md.coSimulation is not None and md.modelExchange is None
    cs = md.coSimulation
    assert cs.modelIdentifier == "AeroRom"
    assert cs.canHandleVariableCommunicationStepSize is False and cs.canInterpolateInputs is False
    assert float(md.defaultExperiment.stepSize) == rom.dt
    by = {c: [v.name for v in md.modelVariables if v.causality == c] for c in ("input", "output", "parameter")}
    assert by["input"] == list(rom.conditions) + list(rom.modes)
    assert by["output"] == list(rom.outputs) + [f"fc.{n}" for n in rom.outputs] + ["seq", "out_of_box_mask"]
    assert by["parameter"] == ["endpoint", "prefix", "rom_id", "variant", "blend", "out_of_box", "convolution",
                               "realization_tol", "realization_max_order", "fc_scheme", "timeout"]
    # time, declared (FMI 2.0 would imply it): in seconds; ranges and units: tests/test_fmu_ranges.py
    assert [(v.name, v.unit) for v in md.modelVariables if v.causality == "independent"] == [("time", "s")]
    assert all(v.min is not None and v.max is not None for v in md.modelVariables if v.causality == "input")
    start = {v.name: v.start for v in md.modelVariables}
    assert start["endpoint"] == spec["parameters"]["endpoint"] and start["rom_id"] == rom.name
    # no direct feedthrough: outputs change in doStep only, so a coupled loop through the FMU is not algebraic
    assert all(u.dependencies == [] for u in md.outputs)
    assert {u.variable.name for u in md.initialUnknowns} == set(by["output"])


def test_the_fmu_ships_json_and_python_but_nothing_that_unpickles(fmu):
    path, spec = fmu
    banned = re.compile(r"^\s*(import|from)\s+(pickle|cPickle|_pickle|dill|cloudpickle|marshal|shelve|joblib)\b", re.M)
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        assert json.loads(z.read("resources/aerorom_fmu.json")) == spec
        py = [n for n in names if n.endswith(".py")]
        assert "resources/aerorom_fmu.py" in py and "resources/aerorom_fmu_client/client.py" in py
        for n in py:
            assert not banned.search(z.read(n).decode()), n
        assert not [n for n in names if n.endswith((".pkl", ".pickle", ".pyc"))]


def test_offline_from_the_rom_file_gives_the_same_fmu_interface(fmu, served, served_rom_file):
    _, spec = fmu
    offline = spec_from_rom_file(served_rom_file, endpoint=served.endpoint, with_fc=True)
    for key in ("rom", "parameters", "inputs_start", "with_fc"):
        assert offline[key] == spec[key], key
    assert offline["source"].startswith("ROM file") and spec["source"].startswith("catalog of")


# -- simulation -------------------------------------------------------------------------
def test_fmpy_results_equal_the_clients_step_for_step(fmu, served):
    path, spec = fmu
    rom, dt, N = spec["rom"], spec["rom"]["dt"], 40
    t = np.arange(N + 1) * dt
    sig = signal(spec, t)
    res = bounded(fmpy.simulate_fmu, str(path), start_time=0.0, stop_time=N * dt, output_interval=dt, input=sig)
    assert len(res) == N + 1 and same_bits(res["time"], t)
    rows = [(t[k], [sig[n][k] for n in rom["conditions"]], [sig[n][k] for n in rom["modes"]]) for k in range(N)]
    ref = client_steps(served.endpoint, spec, rows)
    # before the first doStep the outputs are 0; at t[k+1] they answer the inputs set at t[k]
    assert all(res[n][0] == 0.0 for n in rom["outputs"]) and res["seq"][0] == 0
    for name in rom["outputs"]:
        assert same_bits(res[name][1:], [r.outputs[name] for r in ref]), name
        assert same_bits(res[f"fc.{name}"][1:], [r.fc[name] for r in ref]), name
    assert res["seq"][1:].tolist() == list(range(1, N + 1))
    assert res["out_of_box_mask"][1:].tolist() == [r.out_of_box for r in ref]
    assert any(r.out_of_box for r in ref) and not all(r.out_of_box for r in ref)  # the ramp left the box
    # past the inputs' declared max: clamped by the service (the default policy), flagged, not an FMI error
    hi = spec["rom"]["box"][rom["conditions"][0]][1]
    assert sig[rom["conditions"][0]].max() > hi


def test_a_step_of_k_dt_is_k_served_steps_with_the_inputs_held(fmu, served):
    path, spec = fmu
    rom, dt, k, N = spec["rom"], spec["rom"]["dt"], 3, 12
    h = k * dt
    t = np.arange(N + 1) * h
    sig = signal(spec, t, seed=1)
    res = bounded(fmpy.simulate_fmu, str(path), start_time=0.0, stop_time=N * h, output_interval=h, input=sig)
    assert len(res) == N + 1
    rows = [(t[i] + j * dt, [sig[n][i] for n in rom["conditions"]], [sig[n][i] for n in rom["modes"]])
            for i in range(N) for j in range(k)]
    ref = client_steps(served.endpoint, spec, rows)
    last = ref[k - 1::k]
    for name in rom["outputs"]:
        assert same_bits(res[name][1:], [r.outputs[name] for r in last]), name
        assert same_bits(res[f"fc.{name}"][1:], [r.fc[name] for r in last]), name
    assert res["seq"][1:].tolist() == [k * (i + 1) for i in range(N)]
    masks = [int(np.bitwise_or.reduce([r.out_of_box for r in ref[k * i:k * (i + 1)]])) for i in range(N)]
    assert res["out_of_box_mask"][1:].tolist() == masks


def test_a_rom_without_conditions_built_offline_runs_the_same(riccati, tmp_path):
    from aerorom_service.rom.file import save_rom

    rom = riccati[0]
    assert rom.conditions == ()
    save_rom(rom, tmp_path / "riccati.arom")
    with ServiceProcess([tmp_path / "riccati.arom"]) as proc:
        spec = spec_from_rom_file(tmp_path / "riccati.arom", endpoint=proc.endpoint)
        path = build_fmu(spec, tmp_path / "Riccati.fmu")
        assert validate_fmu(str(path)) == []
        k, N, dt = 2, 15, rom.dt
        t = np.arange(N + 1) * k * dt
        sig = signal(spec, t, seed=2)
        res = bounded(fmpy.simulate_fmu, str(path), start_time=0.0, stop_time=N * k * dt, output_interval=k * dt,
                      input=sig)
        rows = [(t[i] + j * dt, [], [sig[n][i] for n in rom.modes]) for i in range(N) for j in range(k)]
        ref = client_steps(proc.endpoint, spec, rows)
    for name in rom.outputs:
        assert same_bits(res[name][1:], [r.outputs[name] for r in ref[k - 1::k]]), name


# -- errors -----------------------------------------------------------------------------------
def test_a_step_size_that_is_not_a_whole_multiple_of_dt_is_an_fmi_error(fmu, served):
    path, spec = fmu
    dt = spec["rom"]["dt"]
    before = instance_sessions(served.endpoint)
    log = Log()
    with pytest.raises(FMICallException) as e:
        bounded(fmpy.simulate_fmu, str(path), start_time=0.0, stop_time=10 * dt, output_interval=1.5 * dt,
                debug_logging=True, logger=log)
    assert e.value.function == "fmi2DoStep" and e.value.status == FMI2_FATAL
    assert any("[bad_step_size]" in m and "whole multiple" in m for m in log.errors()), log.records
    wait_until(lambda: instance_sessions(served.endpoint) == before, what="the FMU's session closed")


def test_a_service_that_is_down_is_an_fmi_error_within_the_timeout_not_a_hang(fmu, capsys):
    path, _ = fmu
    nobody = f"tcp/127.0.0.1:{free_port()}"  # nothing listens there
    log = Log()
    with pytest.raises(FMICallException) as e:
        bounded(fmpy.simulate_fmu, str(path), start_time=0.0, stop_time=1e-3,
                start_values={"endpoint": nobody, "timeout": 1.0}, debug_logging=True, logger=log)
    assert e.value.function == "fmi2ExitInitializationMode" and e.value.status == FMI2_FATAL
    assert any("[no_service]" in m and nobody in m for m in log.errors()), log.records
    assert "[no_service]" in capsys.readouterr().err  # said on stderr too, for hosts that log nothing


def test_a_service_that_dies_mid_run_is_an_fmi_error_at_the_next_step(fmu, served_rom_file, tmp_path, capsys):
    from fmpy.fmi2 import FMU2Slave

    path, spec = fmu
    dt = spec["rom"]["dt"]
    md = read_model_description(str(path))
    vr = {v.name: v.valueReference for v in md.modelVariables}
    unzipped = fmpy.extract(str(path), unzipdir=tmp_path / "unzipped")
    slave = FMU2Slave(guid=md.guid, unzipDirectory=unzipped, modelIdentifier="AeroRom", instanceName="dies")
    with ServiceProcess([served_rom_file]) as proc:
        slave.instantiate()
        slave.setString([vr["endpoint"]], [proc.endpoint])
        slave.setReal([vr["timeout"]], [3.0])
        slave.setupExperiment(startTime=0.0)
        slave.enterInitializationMode()
        slave.exitInitializationMode()
        slave.setReal([vr["mach"], vr["q1"]], [7.0, 1.0])
        for k in range(5):
            slave.doStep(k * dt, dt)
        assert slave.getInteger([vr["seq"]]) == [5]
        proc.proc.kill()  # no shutdown message, no closed event: the process is gone
        proc.proc.wait(timeout=30)
        with pytest.raises(FMICallException) as e:
            bounded(slave.doStep, 5 * dt, dt)
    assert e.value.function == "fmi2DoStep" and e.value.status == FMI2_FATAL
    err = capsys.readouterr().err
    assert "[session_lost]" in err or "[timeout]" in err, err


def test_a_rom_with_other_names_than_the_fmus_is_refused_at_initialization(served, tmp_path):
    with connect(served.endpoint) as service:
        entry = dict(service.catalog()[0])
    entry["outputs"] = [*entry["outputs"][:-1], "not_an_output"]
    spec = make_spec(entry, rom_id=entry["id"], endpoint=served.endpoint, prefix=served.prefix)
    path = build_fmu(spec, tmp_path / "Other.fmu")
    log = Log()
    with pytest.raises(FMICallException) as e:
        bounded(fmpy.simulate_fmu, str(path), start_time=0.0, stop_time=1e-3, debug_logging=True, logger=log)
    assert e.value.function == "fmi2ExitInitializationMode"
    assert any("[rom_mismatch]" in m and "not_an_output" in m for m in log.errors()), log.records


def test_an_unknown_rom_or_a_name_clash_is_refused_at_build_time(served, tmp_path):
    with pytest.raises(FmuBuildError, match="no ROM 'nope'.*it serves: "):
        spec_from_catalog("nope", endpoint=served.endpoint, timeout=5.0)
    with connect(served.endpoint) as service:
        entry = dict(service.catalog()[0])
    entry["outputs"] = [*entry["outputs"], "timeout"]
    with pytest.raises(FmuBuildError, match="timeout"):
        make_spec(entry, rom_id=entry["id"], endpoint=served.endpoint, prefix="aerorom")


# -- command line and example -------------------------------------------------------------------
def test_the_cli_builds_from_the_catalog_and_offline(served, served_rom_file, tmp_path, capsys):
    online, offline = tmp_path / "online.fmu", tmp_path / "offline.fmu"
    assert fmu_cli(["fmu", "build", "--rom", "hypersonic-halfdiamond", "--endpoint", served.endpoint,
                    "--blend", "2", "--out-of-box", "error", "-o", str(online)]) == 0
    out = capsys.readouterr().out
    assert f"built {online}" in out and "inputs      mach, q1, q2, q3" in out and "blend=2" in out
    assert fmu_cli(["fmu", "build", "--rom-file", str(served_rom_file), "-q", "-o", str(offline)]) == 0
    for path in (online, offline):
        assert validate_fmu(str(path)) == []
    start = {v.name: v.start for v in read_model_description(str(online)).modelVariables}
    assert start["blend"] == "2" and start["out_of_box"] == "error" and start["endpoint"] == served.endpoint
    assert fmu_cli(["fmu", "build", "--rom", "nope", "--endpoint", served.endpoint, "--timeout", "5",
                    "-o", str(tmp_path / "x.fmu")]) == 2
    assert "no ROM 'nope'" in capsys.readouterr().err


def test_the_example_builds_and_simulates_the_fmu_in_a_fresh_process(served):
    p = subprocess.run([PY, str(ROOT / "examples" / "fmu_simulate.py"), "--endpoint", served.endpoint,
                        "--steps", "20", "--multiple", "2", "--with-fc"],
                       capture_output=True, text=True, timeout=RUN_BOUND, cwd=ROOT)
    assert p.returncode == 0, p.stderr  # also: the process exits cleanly after loading the FMU
    assert "FMI 2.0 co-simulation of ROM hypersonic-halfdiamond" in p.stdout
    assert "simulated 20 communication steps of 2 x dt with FMPy" in p.stdout and "served steps: 40" in p.stdout
