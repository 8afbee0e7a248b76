"""Every session option is declared once (``aerorom_client.options.SESSION_OPTIONS``) and every surface has it.

The meta-tests walk each place that names the options (the evaluator's ``SimulationOptions``, the wire's checks
and defaults, the open request's JSON Schema, ``Service.open`` and ``AsyncService.open``, the recorded session
info, replay's rebuilt session and re-driven open, ``aerorom simulate``'s flags, the FMU's parameters, the
service's own choice tuples) and fail when one lacks an option or disagrees with the declaration. The round trip
records one session per option value that changes bits on one shared service process and checks that
``aerorom replay --verify`` re-runs each bit for bit (an option not recorded would re-run another session).
No test asserts a timing; every wait is bounded.
"""

from __future__ import annotations

import dataclasses
import inspect
import json
from pathlib import Path

import numpy as np
import pytest

from aerorom_client import options as O
from aerorom_client import protocol as P

ROOT = Path(__file__).resolve().parents[1]
NAMES = [o.name for o in O.SESSION_OPTIONS]


def _values(o: O.SessionOption) -> list:
    """A value of each kind an option takes besides its default."""
    if o.choices:
        return [c for c in o.choices if c != o.default]
    if o.type is bool:
        return [not o.default]
    return [o.default * 2 if o.type is int else o.default * 10]


# -- the declaration ------------------------------------------------------------------------------------
def test_the_declaration_is_well_formed_and_its_defaults_pass_its_checks():
    assert len(set(NAMES)) == len(NAMES)
    for o in O.SESSION_OPTIONS:
        assert o.doc and "\n" not in o.doc, o.name
        assert o.type in (str, bool, int, float), o.name
        assert o.check(o.default) == o.default, o.name
        assert set(o.offline_only) <= set(o.choices), o.name
        if o.applies_when is not None:
            assert o.applies_when[0] in O.OPTIONS and o.applies_when[1] in O.OPTIONS[o.applies_when[0]].choices
        for v in _values(o):
            assert o.check(v) == v, (o.name, v)
    assert O.DEFAULTS == {o.name: o.default for o in O.SESSION_OPTIONS}


def test_the_client_distribution_imports_nothing_of_the_service():
    for f in (ROOT / "client").glob("*.py"):
        assert "aerorom_service" not in f.read_text(), f.name


# -- every surface ------------------------------------------------------------------------------------
def test_simulation_options_are_the_declared_fields_with_their_defaults_and_checks():
    from aerorom_service.online.evaluator import SimulationOptions

    fields = dataclasses.fields(SimulationOptions)
    assert [f.name for f in fields] == NAMES
    assert {f.name: f.default for f in fields} == O.DEFAULTS
    assert issubclass(SimulationOptions, O.SessionOptions)
    for o in O.SESSION_OPTIONS:
        for v in _values(o):
            assert getattr(SimulationOptions(**{o.name: v}), o.name) == v
        with pytest.raises(ValueError, match=o.name):
            SimulationOptions(**{o.name: object()})


def test_the_service_s_choice_tables_are_the_declared_choices():
    from aerorom_service.online.blend import BLEND_METHODS
    from aerorom_service.online.evaluator import CONVOLUTIONS, OUT_OF_BOX_POLICIES, VARIANTS
    from aerorom_service.online.unsteady_correction import SCHEMES

    assert tuple(VARIANTS) == O.OPTIONS["variant"].choices
    assert tuple(BLEND_METHODS) == O.OPTIONS["blend"].choices
    assert OUT_OF_BOX_POLICIES == O.OPTIONS["out_of_box"].choices
    assert CONVOLUTIONS == O.OPTIONS["convolution"].choices
    assert tuple(SCHEMES) == O.OPTIONS["fc_scheme"].choices == P.FC_SCHEMES


def test_the_wire_accepts_every_declared_value_and_refuses_the_rest():
    assert P.OPEN_OPTIONS == O.DEFAULTS
    _, _, merged = P.parse_open_request(P.open_request("r", "c1"))
    assert merged == O.DEFAULTS
    for o in O.SESSION_OPTIONS:
        for v in _values(o):
            if v in o.offline_only:
                with pytest.raises(P.ProtocolError) as e:
                    P.parse_open_request(P.open_request("r", "c1", {o.name: v}))
                assert e.value.code == "bad_option" and o.name in e.value.message
                continue
            _, _, merged = P.parse_open_request(P.decode(P.encode(P.open_request("r", "c1", {o.name: v}))))
            assert merged == {**O.DEFAULTS, o.name: v}
        for bad in ("no-such-value", [1], {"a": 1}) if o.type is not str else (3.5, [1], True):
            with pytest.raises(P.ProtocolError) as e:
                P.parse_open_request(P.open_request("r", "c1", {o.name: bad}))
            assert e.value.code == "bad_option" and o.name in e.value.message and "\n" not in e.value.message


def test_the_open_request_schema_is_the_declaration():
    schema = json.loads((ROOT / "schemas" / "open_request.schema.json").read_text())
    assert schema["properties"]["options"] == O.json_schema()
    reply = json.loads((ROOT / "schemas" / "open_reply.schema.json").read_text())["properties"]["options"]
    assert list(reply["properties"]) == NAMES and sorted(reply["required"]) == sorted(NAMES)
    for name, prop in O.json_schema()["properties"].items():
        got = {k: v for k, v in reply["properties"][name].items() if k != "description"}
        assert got == {k: v for k, v in prop.items() if k != "description"}, name


def test_the_open_request_schema_takes_every_served_value():
    jsonschema = pytest.importorskip("jsonschema")
    schema = json.loads((ROOT / "schemas" / "open_request.schema.json").read_text())
    for o in O.SESSION_OPTIONS:
        for v in [o.default, *_values(o)]:
            msg = P.open_request("r", "c1", {o.name: v})
            if v in o.offline_only:
                with pytest.raises(jsonschema.ValidationError):
                    jsonschema.validate(msg, schema)
            else:
                jsonschema.validate(msg, schema)


def test_both_open_methods_take_every_option_and_the_same_other_keywords():
    from aerorom_client import Service
    from aerorom_client.aio import AsyncService
    from aerorom_client.client import _open_options

    sync, aio = (inspect.signature(m.open).parameters for m in (Service, AsyncService))
    for params in (sync, aio):
        assert [n for n in params if n in O.OPTIONS] == NAMES
        assert {n: params[n].default for n in NAMES} == O.DEFAULTS
    others = lambda params: {n: p.default for n, p in params.items() if n not in O.OPTIONS}  # noqa: E731
    assert others(sync) == {**others(aio), "rpc": False}  # an asyncio session has no query (rpc) form
    # what is sent: every option given, none forgotten, a default open the message it always was
    assert _open_options() == {k: O.DEFAULTS[k] for k in NAMES if O.OPTIONS[k].always_sent}
    for o in O.SESSION_OPTIONS:
        for v in _values(o):
            sent = _open_options(**{o.name: v})
            if o.applies_when is None:
                assert sent[o.name] == v
            else:
                assert o.name not in sent  # no effect unless what it qualifies is on
                on = _open_options(**{o.applies_when[0]: o.applies_when[1], o.name: v})
                assert on[o.name] == v
    with pytest.raises(TypeError, match="speed"):
        _open_options(speed=1)


def test_the_recorded_session_info_and_replay_keep_every_option(hypersonic_small):
    from aerorom_service.online.evaluator import SimulationOptions
    from aerorom_service.telemetry.interface import session_info
    from aerorom_service.telemetry.reader import LogError
    from aerorom_service.telemetry.replay import recorded_options

    rom = hypersonic_small[0]
    assert session_info(rom, "r", O.DEFAULTS)["options"] == {k: O.DEFAULTS[k] for k in NAMES
                                                            if O.OPTIONS[k].always_sent}
    for o in O.SESSION_OPTIONS:
        for v in _values(o):
            opts = {**O.DEFAULTS, o.name: v}
            if o.applies_when is not None:
                opts[o.applies_when[0]] = o.applies_when[1]
            info = session_info(rom, "r", opts)
            assert info["options"][o.name] == v
            json.dumps(info["options"])  # plain data, as the log writes it
            rebuilt = SimulationOptions(**{**O.DEFAULTS, **recorded_options(info)})
            assert rebuilt == SimulationOptions(**opts)
    with pytest.raises(LogError, match="speed"):
        recorded_options({"options": {"variant": "corrected", "speed": 2}})


def test_simulate_has_a_flag_per_option_with_its_default_and_choices():
    from aerorom_service.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if hasattr(a, "choices") and isinstance(a.choices, dict))
    simulate = sub.choices["simulate"]
    by_dest = {a.dest: a for a in simulate._actions}
    for o in O.SESSION_OPTIONS:
        a = by_dest[o.name]
        assert a.option_strings == ["--" + o.name.replace("_", "-")]
        assert a.default == o.default and a.help == o.doc
        if o.choices:
            assert tuple(a.choices) == o.choices
        elif o.type is not bool:
            assert a.type is o.type


def test_the_fmu_parameters_are_the_options_it_declares():
    pytest.importorskip("pythonfmu")
    from aerorom_service.fmi import build, slave

    marked = tuple(o.name for o in O.SESSION_OPTIONS if o.fmu_parameter)
    assert slave.OPTION_PARAMETERS == build.OPTION_PARAMETERS == marked
    assert [n for n in slave.PARAMETERS if n in O.OPTIONS] == list(marked)
    assert set(slave.PARAMETERS) <= set(build.RESERVED)
    assert build.VARIANTS == O.OPTIONS["variant"].served_choices
    assert slave.OUT_OF_BOX == build.OUT_OF_BOX == O.OPTIONS["out_of_box"].choices


def test_the_catalog_lists_only_declared_choices(hypersonic_small):
    from aerorom_service.serve.registry import RomEntry

    for rom in (hypersonic_small[0],):
        entry = RomEntry(rom.name, rom, "").describe()
        assert set(entry["variants"]) <= set(O.OPTIONS["variant"].served_choices)
        assert set(entry["fc_schemes"]) <= set(O.OPTIONS["fc_scheme"].choices)
        assert entry["fc_scheme"] in O.OPTIONS["fc_scheme"].choices


# -- record -> replay --verify, per option value ---------------------------------------------------------
N_STEPS = 12
#: values that are another name of the default (the same bits; recorded and replayed all the same)
ALIASES = {"variant=C", "blend=linear"}
#: values whose bits on this ROM happen to be the defaults' (piston theory's step responses are realized exactly,
#: and it has no lag, so every fc_scheme is the seed's; tests/test_service_fc_scheme.py round-trips the schemes on
#: the riccati ROM, where they differ): their recorded options are still checked, what a dropped option breaks
SAME_BITS_HERE = {"convolution=state-space", "realization_tol=0.0001", "realization_max_order=4",
                  "fc_scheme=steady", "fc_scheme=lagged"}


def _cases(rom) -> dict[str, dict]:
    """Case id -> open options: one value of each option that changes the served bits on ``rom``."""
    from aerorom_service.serve.registry import fc_schemes_of, variants_of

    ss = {"convolution": "state-space", "realization_tol": 1e-3}
    cases: dict[str, dict] = {"defaults": {}}
    for v in variants_of(rom) + ["C", "D"]:
        if v != O.DEFAULTS["variant"]:
            cases[f"variant={v}"] = {"variant": v}
    for o in O.SESSION_OPTIONS:
        if o.name == "variant":
            continue
        for v in _values(o):
            if o.name == "fc_scheme" and v not in fc_schemes_of(rom):
                continue
            opts = {**(ss if o.applies_when else {}), o.name: v}
            if o.name == "realization_tol":
                opts[o.name] = 1e-4
            if o.name == "realization_max_order":
                opts[o.name] = 4
            cases[f"{o.name}={opts[o.name]}"] = opts
    return cases


def _in_process(rom, opts: dict, c, q):
    """The outputs (or the refusal) of each step of an in-process run with ``opts``."""
    from aerorom_service.online.evaluator import InputError, Simulation, SimulationOptions

    sim = Simulation(rom, SimulationOptions(**{**O.DEFAULTS, **opts}))
    out = []
    for i in range(len(q)):
        try:
            r = sim.step(c[i], q[i])
        except InputError as e:
            out.append(type(e).__name__)
            continue
        var = r.fc_variance.tobytes() if r.fc_variance is not None else b""
        out.append(r.outputs.tobytes() + r.fc.tobytes() + r.weights.tobytes() + var + bytes([r.out_of_box & 255]))
    return out


@pytest.fixture(scope="module")
def recorded(hypersonic_small, tmp_path_factory):
    """One service process recording one session per case; the log, its verify report and case -> session id."""
    from aerorom_client import connect
    from aerorom_client.errors import AeroromError
    from aerorom_service.rom.file import save_rom
    from tools.synthetic import schedule

    from .service_helpers import ServiceProcess

    rom = hypersonic_small[0]
    tmp = tmp_path_factory.mktemp("session-options")
    save_rom(rom, tmp / "rom.arom")
    c, q = schedule(rom, N_STEPS, 3)  # sweeps the blend condition; one condition and one mode leave the box
    cases = _cases(rom)
    sids = {}
    with ServiceProcess([tmp / "rom.arom"], extra=["--record", str(tmp / "rec")]) as proc:
        with connect(proc.endpoint) as service:
            for case, opts in cases.items():
                with service.open(rom.name, **opts) as session:
                    sids[case] = session.id
                    for i in range(N_STEPS):
                        try:
                            session.step(t=i * rom.dt, q=q[i], conditions=c[i])
                        except AeroromError as e:  # out_of_box=error: refused, and replay must refuse it too
                            assert e.code == "out_of_box", e
    (log,) = sorted((tmp / "rec").glob("*.mcap"))
    from aerorom_service.cli import main
    from aerorom_service.telemetry.reader import read_log
    from aerorom_service.telemetry.replay import verify

    return {"rom": rom, "c": c, "q": q, "cases": cases, "sids": sids, "log": log, "read": read_log(log),
            "report": verify(log), "cli": main(["replay", str(log), "--verify"])}


def test_aerorom_replay_verify_accepts_the_log_of_every_option(recorded):
    assert recorded["cli"] == 0
    assert recorded["report"].ok, recorded["report"].summary()


def _case_ids():
    # the cases hypersonic_small offers (checked in the fixture: a case it lacks fails there, not silently here)
    ids = ["variant=linear", "variant=C", "variant=D"]
    for o in O.SESSION_OPTIONS:
        if o.name == "variant":
            continue
        for v in _values(o):
            if o.name == "realization_tol":
                v = 1e-4
            if o.name == "realization_max_order":
                v = 4
            ids.append(f"{o.name}={v}")
    return ids


@pytest.mark.parametrize("case", _case_ids())
def test_each_option_value_is_recorded_and_replays_bit_for_bit(recorded, case):
    cases = recorded["cases"]
    if case not in cases:
        pytest.skip(f"{case}: not offered by this ROM's catalog")
    opts = cases[case]
    rom, c, q = recorded["rom"], recorded["c"], recorded["q"]
    mine = _in_process(rom, opts, c, q)
    if case not in ALIASES | SAME_BITS_HERE:
        assert mine != _in_process(rom, {}, c, q), f"{case} gives the default bits: the case cannot fail"
    sid = recorded["sids"][case]
    info = recorded["read"].sessions[sid].info
    assert info["options"] == O.significant({**O.DEFAULTS, **opts})  # the log keeps it
    (rep,) = [r for r in recorded["report"].sessions if r.sid == sid]
    assert rep.ok and rep.steps + rep.refused >= N_STEPS - mine.count("OutOfBoxError"), rep


def test_docs_protocol_lists_every_option_with_its_default():
    text = (ROOT / "docs" / "protocol.md").read_text()
    for o in O.SESSION_OPTIONS:
        d = "nil" if o.default is None else str(o.default).lower() if isinstance(o.default, bool) else (
            f"{o.default:g}" if isinstance(o.default, float) else str(o.default))
        assert f"| `{o.name}` |" in text and f"| `{d}` | {o.doc.replace('|', '/')} |" in text, o.name
