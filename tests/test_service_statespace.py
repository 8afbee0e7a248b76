"""The state-space convolution over the wire: open options, exact served bits, refusals at open, resume, replay.

A service process serves the riccati ROM (appendix D); a session opened with
``convolution="state-space"`` gets the bits of an in-process ``Simulation``
with the same options, a default session still gets the exact convolution's,
and bad values or a tolerance no realization meets are ``bad_option`` at open.
Every wait is bounded; no test asserts a timing.
"""

from __future__ import annotations

import json
import subprocess

import numpy as np
import pytest

from aerorom_client import connect
from aerorom_client import protocol as P
from aerorom_client.client import _open_options
from aerorom_client.errors import OptionRejected
from aerorom_service.online.evaluator import Simulation, SimulationOptions

from .helpers import array_bytes
from .service_helpers import PY, ROOT, RawClient, ServiceProcess, free_port, wait_until

pytestmark = pytest.mark.slow

SS = {"convolution": "state-space"}
IMPOSSIBLE_TOL = 1e-13  # riccati's best realization (order 5) is ~1e-10 from the exact step response


def inputs(n: int, seed: int = 0) -> np.ndarray:
    """Appendix D's 25 (1 - cos 2 pi 0.1 t) at dt 0.01 s, plus noise, inside the box [0, 50]: (n, 1)."""
    t = np.arange(n) * 0.01
    x = 25 * (1 - np.cos(2 * np.pi * 0.1 * t)) + np.random.default_rng(seed).uniform(0, 8, n)
    return np.clip(x, 0.0, 50.0)[:, None]


def reference(rom, q, **options):
    return Simulation(rom, SimulationOptions(**options)).run(np.zeros((len(q), 0)), q)


@pytest.fixture(scope="module")
def served_riccati(riccati_rom_file):
    with ServiceProcess([riccati_rom_file]) as proc:
        yield proc


# -- the wire ---------------------------------------------------------------------------------
def test_open_options_default_to_exact_and_are_type_checked():
    _, _, opts = P.parse_open_request(P.open_request("r", "c1"))
    assert (opts["convolution"], opts["realization_tol"], opts["realization_max_order"]) == ("exact", 1e-6, 64)
    _, _, opts = P.parse_open_request(P.open_request("r", "c1", {**SS, "realization_tol": 1}))
    assert opts["convolution"] == "state-space" and type(opts["realization_tol"]) is float
    for bad in ({"convolution": 1}, {"realization_tol": "1e-6"}, {"realization_tol": True},
                {"realization_max_order": 8.0}, {"realization_max_order": False}, {"realization": 1e-6}):
        with pytest.raises(P.ProtocolError) as e:
            P.parse_open_request(P.open_request("r", "c1", bad))
        assert e.value.code == "bad_option" and next(iter(bad)) in e.value.message


def test_a_default_open_sends_the_same_options_as_before_the_convolution_options():
    assert _open_options("corrected", "1", "clamp", False, "exact", None, None) == {
        "variant": "corrected", "blend": "1", "out_of_box": "clamp", "fc_variance": False}
    assert _open_options("corrected", 1, "clamp", False, "state-space", 1e-4, 8) == {
        "variant": "corrected", "blend": "1", "out_of_box": "clamp", "fc_variance": False,
        "convolution": "state-space", "realization_tol": 1e-4, "realization_max_order": 8}


def test_state_space_open_messages_validate_against_their_schemas(served_riccati):
    jsonschema = pytest.importorskip("jsonschema")
    schema = {n: json.loads((ROOT / "schemas" / f"{n}.schema.json").read_text()) for n in ("open_request", "open_reply")}
    msg = P.open_request("riccati", "raw-client", {**SS, "realization_tol": 1e-4, "realization_max_order": 8})
    jsonschema.validate(P.decode(P.encode(msg)), schema["open_request"])
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate(P.open_request("riccati", "c", {"convolution": "fir"}), schema["open_request"])
    with RawClient(served_riccati.endpoint) as raw:
        for opts in ({}, {**SS, "realization_tol": 1e-4, "realization_max_order": 8}):
            opened = raw.ctl(served_riccati.instance, "open", P.open_request("riccati", "raw-client", opts))
            jsonschema.validate(opened, schema["open_reply"])
            assert opened["options"] == {**P.OPEN_OPTIONS, **opts}
            raw.ctl(served_riccati.instance, "close", P.session_request(opened["session"]))


# -- served bits ------------------------------------------------------------------------------
@pytest.mark.parametrize("options", [SS, {**SS, "realization_tol": 1e-4, "realization_max_order": 8}])
def test_a_state_space_session_gives_the_bits_of_the_in_process_simulation(served_riccati, riccati, options):
    rom = riccati[0]
    q = inputs(300, seed=1)
    ref = reference(rom, q, **options)
    exact = reference(rom, q)
    with connect(served_riccati.endpoint) as service, service.open("riccati", **options) as session:
        assert session.options["convolution"] == "state-space"
        assert session.options["realization_tol"] == options.get("realization_tol", 1e-6)
        first = [session.step(t=i * rom.dt, q=q[i]) for i in range(20)]  # pub/sub, one by one
        run = session.run({"q": q[20:], "t": np.arange(20, len(q)) * rom.dt})  # pipelined
    outputs = np.vstack([[[r.outputs[o] for o in rom.outputs] for r in first], run.outputs])
    y_conv = np.vstack([[[r.y_conv[o] for o in rom.outputs] for r in first], run.y_conv])
    assert array_bytes(outputs) == array_bytes(ref.outputs) and array_bytes(y_conv) == array_bytes(ref.y_conv)
    assert array_bytes(ref.y_conv) != array_bytes(exact.y_conv)  # the option reached the evaluator: not the exact bits
    tol = options.get("realization_tol", 1e-6)
    assert np.abs(ref.y_conv - exact.y_conv).max() <= 1e3 * tol * np.abs(exact.y_conv).max()


def test_the_default_session_stays_exact(served_riccati, riccati):
    rom = riccati[0]
    q = inputs(200, seed=2)
    ref = reference(rom, q)
    assert ref.y_conv.tobytes() == reference(rom, q, convolution="exact").y_conv.tobytes()
    with connect(served_riccati.endpoint) as service, service.open("riccati") as session:
        assert session.options["convolution"] == "exact"
        run = session.run({"q": q})
    assert array_bytes(run.outputs) == array_bytes(ref.outputs) and array_bytes(run.y_conv) == array_bytes(ref.y_conv)


# -- refusals at open -------------------------------------------------------------------------
def test_bad_convolution_options_and_an_impossible_tolerance_are_bad_option_at_open(served_riccati):
    with connect(served_riccati.endpoint) as service:
        for kw, word in (({"convolution": "fir"}, "convolution"), ({**SS, "realization_tol": 0.0}, "realization_tol"),
                         ({**SS, "realization_tol": 2.0}, "realization_tol"),
                         ({**SS, "realization_max_order": 0}, "realization_max_order")):
            with pytest.raises(OptionRejected) as e:
                service.open("riccati", **kw)
            assert e.value.code == "bad_option" and word in str(e.value), kw
        with pytest.raises(OptionRejected) as e:
            service.open("riccati", realization_tol=IMPOSSIBLE_TOL, **SS)
        msg = str(e.value)
        assert e.value.code == "bad_option"
        assert "realization_tol=1e-13" in msg and "mode 0" in msg and "relative error" in msg, msg
        with pytest.raises(OptionRejected):  # a tolerance met only by more states than allowed
            service.open("riccati", realization_tol=1e-6, realization_max_order=1, **SS)
        with service.open("riccati", **SS) as session:  # the instance goes on serving
            assert session.step(q=[1.0]).n == 1
        assert service.instances()[served_riccati.instance]["sessions"] == 0
    with RawClient(served_riccati.endpoint) as raw:
        for opts in ({"convolution": ["state-space"]}, {"realization_tol": "tiny"}, {"realization_order": 3}):
            e = raw.open(served_riccati.instance, "riccati", **opts)
            assert e["error"] == "bad_option", e
    assert "Traceback" not in served_riccati.log() and "control open failed" not in served_riccati.log()


# -- restart, resume and replay ---------------------------------------------------------------
def test_a_state_space_session_resumes_after_a_restart_and_its_log_replays_bit_for_bit(riccati, riccati_rom_file,
                                                                                        tmp_path):
    """Snapshots keep the convolution options; an older snapshot without them resumes exact; the first
    instance's log (both sessions, 60 steps each) verifies bit for bit."""
    rom = riccati[0]
    q = inputs(120, seed=3)
    ref_ss, ref_exact = reference(rom, q, **SS), reference(rom, q)
    snaps, logs = tmp_path / "snaps", tmp_path / "logs"
    extra = ["--snapshot-dir", str(snaps)]
    port = free_port()
    svc = ServiceProcess([riccati_rom_file], port=port, extra=[*extra, "--record", str(logs)])
    try:
        with connect(svc.endpoint) as service:
            ss, ex = service.open("riccati", **SS), service.open("riccati")
            a = ss.run({"q": q[:60]})
            b = ex.run({"q": q[:60]})
            assert svc.stop() == 0  # SIGTERM: snapshots kept, log closed
            snap = P.decode((snaps / f"{ex.id}.snap").read_bytes(), 1 << 30)
            assert snap["options"]["convolution"] == "exact"
            for k in ("convolution", "realization_tol", "realization_max_order"):  # as written before they existed
                del snap["options"][k]
            (snaps / f"{ex.id}.snap").write_bytes(P.encode(snap))
            svc = ServiceProcess([riccati_rom_file], port=port, extra=extra)
            wait_until(lambda: service.instances(timeout=1.0), timeout=30, what="reconnected")
            ss2, ex2 = ss.resume(), ex.resume()
            assert (ss2.next_seq, ex2.next_seq) == (61, 61)
            assert ss2.options["convolution"] == "state-space" and ex2.options["convolution"] == "exact"
            a2, b2 = ss2.run({"q": q[60:]}), ex2.run({"q": q[60:]})
            ss2.close()
            ex2.close()
    finally:
        svc.stop()
    assert array_bytes(np.vstack([a.outputs, a2.outputs])) == array_bytes(ref_ss.outputs)
    assert array_bytes(np.vstack([b.outputs, b2.outputs])) == array_bytes(ref_exact.outputs)
    from aerorom_service.telemetry.reader import read_log

    (log,) = sorted(logs.glob("*.mcap"))
    opts = {sid: s.info["options"] for sid, s in read_log([log]).sessions.items()}
    assert opts[ss.id]["convolution"] == "state-space" and opts[ss.id]["realization_tol"] == 1e-6
    assert opts[ex.id] == {"variant": "corrected", "blend": "1", "out_of_box": "clamp", "fc_variance": False}
    p = subprocess.run([PY, "-m", "aerorom_service.cli", "replay", str(log), "--verify"], capture_output=True,
                       text=True, timeout=120, cwd=ROOT)
    assert p.returncode == 0 and "OK: 120/120 step(s) in 2 session(s) bit-identical" in p.stdout, p.stdout + p.stderr
