"""The correction-factor scheme over the wire: the catalog names a ROM's own and what it can run, an open may ask for
another (``fc_scheme``) and then gets the in-process bits of that scheme, bad ones are ``bad_option`` at open.

A service process serves the riccati ROM of examples/riccati.toml (appendix D; its own scheme 'augmented', chosen per
output at build time) and a linear circuit ROM with the 'lagged' scheme only (no residual surfaces).
Every wait is bounded; no test asserts a timing.
"""

from __future__ import annotations

import numpy as np
import pytest

from aerorom_client import connect
from aerorom_client import protocol as P
from aerorom_client.client import _open_options
from aerorom_client.errors import OptionRejected
from aerorom_service.online.evaluator import Simulation

from .service_helpers import ServiceProcess

pytestmark = pytest.mark.slow


def inputs(n: int) -> np.ndarray:
    t = np.arange(n) * 0.01
    return (25 * (1 - np.cos(2 * np.pi * 0.5 * t)))[:, None]  # a fast appendix D input: lag matters


def bits(a) -> bytes:
    return np.ascontiguousarray(a, dtype=np.float64).tobytes()


@pytest.fixture(scope="module")
def served_riccati(riccati, riccati_linear, tmp_path_factory):
    from dataclasses import replace

    from aerorom_service.rom.file import content_hash, save_rom

    folder = tmp_path_factory.mktemp("riccati-rom-fc")
    save_rom(riccati[0], folder / "riccati.arom")
    lin = replace(riccati_linear[0], name="riccati-linear")
    save_rom(replace(lin, content_hash=content_hash(lin)), folder / "riccati-linear.arom")
    with ServiceProcess([folder / "riccati.arom", folder / "riccati-linear.arom"]) as proc:
        yield proc


def test_fc_scheme_is_nil_by_default_and_checked_by_the_protocol():
    _, _, opts = P.parse_open_request(P.open_request("r", "c1"))
    assert opts["fc_scheme"] is None
    assert "fc_scheme" not in _open_options("corrected", "1", "clamp", False, "exact", None, None)
    assert _open_options("corrected", "1", "clamp", False, "exact", None, None, "steady")["fc_scheme"] == "steady"
    for bad in ("seed", 1, True, ""):
        with pytest.raises(P.ProtocolError) as e:
            P.parse_open_request(P.open_request("r", "c1", {"fc_scheme": bad}))
        assert e.value.code == "bad_option" and "fc_scheme" in e.value.message


def test_the_catalog_names_the_rom_s_own_scheme_and_those_it_can_run(served_riccati, riccati):
    assert riccati[0].unsteady.scheme == "augmented"
    with connect(served_riccati.endpoint) as service:
        entries = {e["id"]: e for e in service.catalog()}
    assert entries["riccati"]["fc_scheme"] == "augmented"
    assert entries["riccati"]["fc_schemes"] == ["steady", "lagged", "augmented"]
    assert entries["riccati"]["fc_output_schemes"] == {"y": riccati[0].unsteady.output_schemes[0]}
    assert entries["riccati-linear"]["fc_scheme"] == "lagged"
    assert entries["riccati-linear"]["fc_schemes"] == ["steady", "lagged"]
    assert entries["riccati-linear"]["fc_output_schemes"] == {"y": "lagged"}


@pytest.mark.parametrize("scheme", [None, "steady", "lagged", "augmented"])
def test_a_session_runs_the_scheme_it_asked_for_with_the_in_process_bits(served_riccati, riccati, scheme):
    rom = riccati[0]
    q = inputs(400)
    cond = np.zeros((len(q), 0))
    ref = Simulation(rom, fc_scheme=scheme).run(cond, q)
    other = Simulation(rom, fc_scheme="lagged" if scheme in ("steady", "augmented") else "steady").run(cond, q)
    assert bits(ref.outputs) != bits(other.outputs)  # the schemes differ on this input, so the test can fail
    with connect(served_riccati.endpoint) as service, service.open("riccati", fc_scheme=scheme) as session:
        assert session.options.get("fc_scheme") == scheme
        first = [session.step(t=i * rom.dt, q=q[i]) for i in range(10)]
        run = session.run({"q": q[10:], "t": np.arange(10, len(q)) * rom.dt})
    outputs = np.vstack([[[r.outputs[o] for o in rom.outputs] for r in first], run.outputs])
    assert bits(outputs) == bits(ref.outputs)


@pytest.mark.parametrize("rom, scheme, word", [("riccati-linear", "augmented", "residual surfaces"),
                                                ("riccati", "seed", "fc_scheme")])
def test_a_scheme_the_rom_cannot_run_is_bad_option_at_open(served_riccati, rom, scheme, word):
    with connect(served_riccati.endpoint) as service:
        with pytest.raises(OptionRejected) as e:
            service.open(rom, fc_scheme=scheme)
    assert e.value.code == "bad_option" and word in str(e.value)


def test_every_scheme_a_session_asked_for_is_recorded_and_replays_bit_for_bit(riccati, tmp_path):
    """The log keeps ``fc_scheme``: replay --verify re-runs each session with the scheme it ran (it once used the
    ROM's own for all of them, and every step of a 'steady' or 'lagged' session failed)."""
    import json

    from aerorom_service.rom.file import save_rom
    from aerorom_service.telemetry.reader import read_log
    from aerorom_service.telemetry.replay import verify

    save_rom(riccati[0], tmp_path / "riccati.arom")
    q = inputs(150)
    schemes = [None, "steady", "lagged", "augmented"]
    with ServiceProcess([tmp_path / "riccati.arom"], extra=["--record", str(tmp_path / "rec")]) as proc:
        with connect(proc.endpoint) as service:
            for scheme in schemes:
                with service.open("riccati", fc_scheme=scheme) as session:
                    session.run({"q": q, "t": np.arange(len(q)) * riccati[0].dt})
    (log,) = sorted((tmp_path / "rec").glob("*.mcap"))
    lg = read_log(log)
    recorded = [s.info["options"].get("fc_scheme") for s in lg.sessions.values()]
    assert sorted(map(str, recorded)) == sorted(map(str, schemes)), json.dumps(recorded)
    rep = verify(log)
    assert rep.ok and rep.steps == len(schemes) * len(q), rep.summary()
