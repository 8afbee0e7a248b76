"""The default MCAP recording is one Foxglove (and PlotJuggler) plots by name: json with a JSON Schema per channel,
values keyed by the ROM's names, topics that stay the same across recordings, a layout shipped and generated.

Every log here is recorded in-process (``synthetic.drive`` calls the recorder exactly as the service does) and read
back with the ``mcap`` library and ``json``, as a viewer would. Nothing asserts a timing.
"""

from __future__ import annotations

import json
import math

import pytest

from aerorom_service.telemetry import channels as C
from aerorom_service.telemetry.mcap_recorder import McapRecorder
from aerorom_service.telemetry.reader import read_log
from aerorom_service.telemetry.replay import foxglove_layout, verify
from tools.synthetic import drive

from .conftest import ROOT
from .test_log_hostile import rewrite
from .test_replay import run_cli

SESSIONS = (
    {"sid": "a-corrected", "options": {"variant": "corrected", "blend": "1"}, "n": 90, "reset_at": 50},
    {"sid": "a-variance", "options": {"variant": "corrected", "blend": "2", "fc_variance": True}, "n": 60},
    {"sid": "a-linear", "options": {"variant": "linear", "out_of_box": "error"}, "n": 70, "bad_at": 10},
)
LAYOUT = ROOT / "examples" / "foxglove" / "aerorom-layout.json"


def _sessions(prefix: str):
    return [{**s, "sid": prefix + s["sid"][1:]} for s in SESSIONS]


def messages(path):
    """``(schema, channel, message, decoded json)`` of every message, read with the mcap library."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [(s, ch, m, json.loads(m.data)) for s, ch, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.fixture(scope="module")
def named_recordings(hypersonic_small, tmp_path_factory):
    """Two recordings of the same run (different session ids) with the recorder's defaults, and a msgpack one."""
    rom = hypersonic_small[0]
    d = tmp_path_factory.mktemp("foxglove")
    out = {}
    for name, prefix, kw in (("a", "a", {}), ("b", "b", {}), ("msgpack", "m", {"encoding": "msgpack"})):
        rec = McapRecorder(path=d / f"{name}.mcap", **kw)
        runs = drive(rec, rom, _sessions(prefix))
        rec.close()
        out[name] = (rec, runs)
    return out


def test_the_default_recording_is_json_in_the_named_layout(named_recordings):
    rec, _ = named_recordings["a"]
    assert (rec.encoding, rec.layout) == ("json", "named")
    lg = read_log(rec.path)
    assert lg.info["layout"] == "named" and lg.info["format_version"] == "2" and lg.encodings == {"json"}
    for schema, ch, _, _ in messages(rec.path):
        assert schema.encoding == "jsonschema" and ch.message_encoding == "json"


def test_every_message_validates_against_the_schema_embedded_in_its_channel(named_recordings):
    jsonschema = pytest.importorskip("jsonschema")
    for name in ("a", "b"):
        validators, n = {}, 0
        for schema, ch, _, value in messages(named_recordings[name][0].path):
            v = validators.get(schema.id) or validators.setdefault(
                schema.id, jsonschema.Draft202012Validator(json.loads(schema.data)))
            v.validate(value)
            n += 1
        assert n > 500 and len(validators) >= 5


def _foxglove_readable(schema: dict, where: str = "") -> None:
    """The JSON Schema subset Foxglove turns into message fields (its parseJsonSchema throws on anything else):
    objects with ``properties``, one type per property among boolean/string/number/integer/object/array, array
    items of one such type; no nullable or typeless properties."""
    assert schema.get("type") == "object" and isinstance(schema.get("properties"), dict), where
    for name, p in schema["properties"].items():
        t = p.get("type")
        assert t in ("boolean", "string", "number", "integer", "object", "array"), f"{where}.{name}: {t!r}"
        if t == "object":
            _foxglove_readable(p, f"{where}.{name}")
        elif t == "array":
            it = p.get("items", {})
            assert it.get("type") in ("boolean", "string", "number", "integer", "object"), f"{where}.{name}[]"
            if it["type"] == "object":
                _foxglove_readable(it, f"{where}.{name}[]")


def test_the_schemas_name_every_value_and_stay_in_what_foxglove_reads(named_recordings, hypersonic_small):
    rom = hypersonic_small[0]
    seen = {}
    for schema, ch, _, _ in messages(named_recordings["a"][0].path):
        seen[C.parse_topic(ch.topic)[1]] = json.loads(schema.data)
    for kind, s in seen.items():
        _foxglove_readable(s, kind)
    for name in C.NAMED_SCHEMA_FILES.values():  # the generic files in schemas/ too (the one source)
        _foxglove_readable(json.loads((ROOT / "schemas" / name).read_text()), name)
    assert list(seen["inputs"]["properties"]["inputs"]["properties"]) == list(rom.conditions) + list(rom.modes)
    for kind, fields in (("outputs", ("outputs", "fc", "y_conv", "fc_variance")),
                         ("corrections", ("fc", "y_conv", "y_lin", "y_corr", "q0"))):
        for f in fields:
            assert list(seen[kind]["properties"][f]["properties"]) == list(rom.outputs), (kind, f)


def test_values_are_under_their_names_and_every_message_carries_its_session(named_recordings, hypersonic_small):
    rom = hypersonic_small[0]
    rec, runs = named_recordings["a"]
    by_sid = {r.sid: r for r in runs}
    first = {}
    for _, ch, m, value in messages(rec.path):
        kind = C.parse_topic(ch.topic)[1]
        if ch.topic == C.SERVICE_TOPIC:
            assert "session" not in value
            continue
        sid = ch.metadata["session"]
        assert value["session"] == sid and sid in by_sid and sid not in ch.topic
        first.setdefault((sid, kind), value)
    for sid, r in by_sid.items():
        out = first[(sid, "outputs")]
        res = r.applied[0]
        for j, name in enumerate(rom.outputs):  # outputs.cl, fc.cd, ...: the evaluator's floats, exactly
            assert out["outputs"][name] == res.outputs[j] and out["fc"][name] == res.fc[j]
            assert first[(sid, "corrections")]["y_lin"][name] == res.y_lin[j]
        assert set(first[(sid, "inputs")]["inputs"]) == {"mach", "q1", "q2", "q3"} == \
            set(rom.conditions) | set(rom.modes)
        assert first[(sid, "events")]["kind"] == "open"
    assert "fc_variance" in first[("a-variance", "outputs")]
    # the NaN request the linear session refused: kept as it came, under raw (JSON spells NaN "NaN")
    raws = [v for _, ch, _, v in messages(rec.path) if ch.topic.endswith("/inputs") and "raw" in v]
    assert len(raws) == 1 and raws[0]["raw"]["q"][0] == "NaN" and raws[0]["session"] == "a-linear"


def test_topics_are_the_same_across_recordings_of_the_same_rom(named_recordings):
    def topics(name):
        return sorted({ch.topic for _, ch, _ in _iter(named_recordings[name][0].path)})

    a, b = topics("a"), topics("b")
    assert a == b
    assert "/rom/hypersonic-halfdiamond/s1/outputs" in a and "/rom/hypersonic-halfdiamond/s3/errors" in a
    assert not any("a-" in t or "b-" in t for t in a)
    assert topics("msgpack") == a  # the encoding does not change the layout


def test_named_logs_verify_bit_for_bit_in_both_encodings(named_recordings, capsys):
    for name in ("a", "msgpack"):
        rec, runs = named_recordings[name]
        report = verify(rec.path)
        assert report.ok and report.steps == sum(len(r.applied) for r in runs), report.summary()
        assert run_cli("replay", rec.path, "--verify") == 0
        assert "OK:" in capsys.readouterr().out
        lg = read_log(rec.path)
        for r in runs:  # read back in the legacy shapes: the evaluator's floats, bit for bit
            steps = lg.sessions[r.sid].steps
            assert [x.reply["outputs"] for x in steps] == [res.outputs.tolist() for res in r.applied]
            assert [x.corrections["q0"] for x in steps] == [res.q0.tolist() for res in r.applied]


def _resolve(lg_messages, path: str):
    """A Foxglove message path ``/topic.field.sub`` (plain names only) against the log: the values found."""
    topic, _, fields = path.partition(".")
    found = []
    for _, ch, _, value in lg_messages:
        if ch.topic != topic:
            continue
        for f in fields.split("."):
            value = value.get(f) if isinstance(value, dict) else None
        if value is not None:
            found.append(value)
    return found


def test_the_shipped_layout_plots_inputs_fc_and_outputs_of_a_default_rom_recording(named_recordings):
    layout = json.loads(LAYOUT.read_text())
    msgs = messages(named_recordings["a"][0].path)
    plots = {pid: cfg for pid, cfg in layout["configById"].items() if pid.startswith("Plot!")}
    assert len(plots) == 3
    ids = set()

    def leaves(node):
        if isinstance(node, str):
            ids.add(node)
        else:
            assert node["direction"] in ("row", "column") and 0 < node["splitPercentage"] < 100
            leaves(node["first"])
            leaves(node["second"])

    leaves(layout["layout"])
    assert ids == set(plots)
    paths = [p["value"] for cfg in plots.values() for p in cfg["paths"]]
    for want in ("/rom/hypersonic-halfdiamond/s1/inputs.inputs.mach", "/rom/hypersonic-halfdiamond/s1/inputs.inputs.q1",
                 "/rom/hypersonic-halfdiamond/s1/outputs.fc.cd", "/rom/hypersonic-halfdiamond/s1/outputs.outputs.cl"):
        assert want in paths
    for p in paths:
        values = _resolve(msgs, p)
        assert len(values) > 50 and all(isinstance(v, float) and math.isfinite(v) for v in values), p


def test_replay_writes_a_layout_for_the_logs_sessions(named_recordings, tmp_path, capsys):
    path = named_recordings["b"][0].path
    out = tmp_path / "layout.json"
    assert run_cli("replay", path, "--foxglove-layout", out) == 0
    assert "Foxglove layout" in capsys.readouterr().out
    layout = json.loads(out.read_text())
    assert layout == foxglove_layout(path)
    msgs = messages(path)
    paths = [p["value"] for cfg in layout["configById"].values() for p in cfg["paths"]]
    assert len(layout["configById"]) == 9 and len(paths) == 3 * (4 + 6 + 6)
    assert all(_resolve(msgs, p) for p in paths)
    # the shipped layout is this generator's output for the first session of a default-ROM recording
    assert foxglove_layout(path, max_sessions=1) == json.loads(LAYOUT.read_text())


@pytest.mark.parametrize("enc", ["msgpack", "json"])
def test_legacy_layout_logs_still_read_and_verify_the_same(named_recordings, hypersonic_small, tmp_path, enc):
    rec = McapRecorder(path=tmp_path / f"old-{enc}.mcap", encoding=enc, layout="legacy")
    runs = drive(rec, hypersonic_small[0], _sessions("a"))
    rec.close()
    topics = {ch.topic for _, ch, _ in _iter(rec.path)}
    assert "/sessions/a-corrected/outputs" in topics and read_log(rec.path).info["format_version"] == "1"
    assert verify(rec.path).ok
    old, new = read_log(rec.path), read_log(named_recordings["a"][0].path)
    for r in runs:
        xo = [x for k, x in old.sessions[r.sid].records if k == "exchange"]
        xn = [x for k, x in new.sessions[r.sid].records if k == "exchange"]
        assert len(xo) == len(xn)
        for a, b in zip(xo, xn):
            assert a.request["q"] == b.request["q"] or (math.isnan(a.request["q"][0]) and math.isnan(b.request["q"][0]))
            assert a.request["conditions"] == b.request["conditions"]
            if a.reply is not None:
                assert {k: v for k, v in a.reply.items() if k != "compute_us"} == \
                    {k: v for k, v in b.reply.items() if k != "compute_us"}
                assert a.corrections == b.corrections
            else:
                assert a.error["error"] == b.error["error"]
    assert foxglove_layout(rec.path)["configById"]["Plot!outputs1"]["paths"][0]["value"] == \
        "/sessions/a-corrected/outputs.outputs[0]"


def _iter(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return list(make_reader(f).iter_messages())


def test_a_named_message_that_does_not_fit_is_named_and_the_rest_verifies(named_recordings, tmp_path):
    src = named_recordings["a"][0].path
    bad = tmp_path / "bad.mcap"
    target = ("/rom/hypersonic-halfdiamond/s2/outputs", 7)

    def change(topic, m):
        if (topic, m.sequence) == target:
            value = json.loads(m.data)
            value["outputs"] = {"lift": 1.0}  # keys that are not the session's output names
            return json.dumps(value).encode()
        return None

    rewrite(src, bad, change)
    report = verify(bad)
    assert not report.ok and len(report.bad) == 1
    b = report.bad[0]
    assert b.topic == target[0] and b.sequence == 7 and "named layout" in b.reason
    assert "not the session's names" in b.reason
    s = next(s for s in report.sessions if s.sid == "a-variance")
    assert not s.mismatches  # its step re-ran, the readable corrections compared equal
    assert sum(len(s.mismatches) for s in report.sessions) == 0


def test_rotated_named_files_keep_each_sessions_topics_and_verify_together(hypersonic_small, tmp_path):
    from aerorom_service.rom.file import rom_bytes

    rom = hypersonic_small[0]
    rec = McapRecorder(path=tmp_path / "rot.mcap", max_bytes=len(rom_bytes(rom)) + 48 * 1024, chunk_size=4096,
                       flush_interval=0.01)
    drive(rec, rom, [{"sid": "one", "options": {}, "n": 300}, {"sid": "two", "options": {}, "n": 300}])
    rec.close()
    assert len(rec.files) >= 2
    for p in rec.files:
        topics = {ch.topic for _, ch, _ in _iter(p)}
        assert "/rom/hypersonic-halfdiamond/s1/events" in topics and "/rom/hypersonic-halfdiamond/s2/events" in topics
    assert verify(rec.files).ok
