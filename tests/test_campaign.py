"""Bring your own CFD: campaign files round-trip to the same ROM; bad files name row and column."""

from __future__ import annotations

import numpy as np
import pytest

from aerorom_service.offline.builder import build_rom
from aerorom_service.campaign.campaign import CampaignError, read_campaign, write_campaign


def rebuild(campaign, rom):
    from dataclasses import replace

    from aerorom_service.rom.file import content_hash

    prov = rom.provenance
    out = build_rom(campaign, delta=rom.delta.tolist()[0] if np.all(rom.delta == rom.delta[0]) else dict(zip(rom.outputs, rom.delta)),
                    kriging=prov["kriging"], seed=prov["seed"], name=rom.name)
    if rom.unsteady is None:
        return out
    out = replace(out, unsteady=rom.unsteady)  # build_from_config attaches the [unsteady] scheme after build_rom
    return replace(out, content_hash=content_hash(out))


@pytest.mark.parametrize("which", ["hypersonic_small", "riccati"])
def test_export_import_gives_the_same_rom(which, request, tmp_path):
    rom, campaign = request.getfixturevalue(which)
    folder = write_campaign(campaign, tmp_path / "campaign")
    again = read_campaign(folder)
    for name in ("step_plus", "q0_machs", "q0_values", "box_lo", "box_hi", "step_machs"):
        assert getattr(again, name).tobytes() == getattr(campaign, name).tobytes(), name
    assert (again.step_minus is None) == (campaign.step_minus is None)
    for src, (x, y) in campaign.samples.items():
        assert again.samples[src][0].tobytes() == x.tobytes() and again.samples[src][1].tobytes() == y.tobytes()
    assert sorted(again.baselines) == sorted(campaign.baselines)
    for src, b in campaign.baselines.items():
        for name in ("q0_machs", "q0_values", "unit_plus", "unit_minus"):
            ours, theirs = getattr(b, name), getattr(again.baselines[src], name)
            assert (ours is None and theirs is None) or ours.tobytes() == theirs.tobytes(), (src, name)
    assert rebuild(again, rom).content_hash == rebuild(campaign, rom).content_hash == rom.content_hash


def test_campaign_folders_without_baselines_load_and_build_as_before(hypersonic_small, tmp_path):
    """A folder written before issue 5 (no 'baselines'): B from the campaign's full-order Q0 and step responses."""
    import json
    from dataclasses import replace

    from aerorom_service.offline.builder import q0_at

    rom, campaign = hypersonic_small
    assert "simplified" in campaign.baselines
    old = replace(campaign, baselines={})
    folder = write_campaign(old, tmp_path / "old")
    assert "baselines" not in json.loads((folder / "campaign.json").read_text())
    assert sorted(p.name for p in folder.iterdir()) == ["campaign.json", "q0.csv", "samples_fom.csv",
                                                         "samples_simplified.csv", "step_responses.csv"]
    again = read_campaign(folder)
    assert again.baselines == {}
    rom_old = rebuild(again, rom)
    assert rom_old.content_hash == rebuild(old, rom).content_hash != rebuild(campaign, rom).content_hash
    assert "sample_baselines" not in rom_old.provenance
    x, y = again.samples["simplified"]
    s, n = 1, 6
    qp, qm = np.maximum(x[:n, 1:], 0), np.maximum(-x[:n, 1:], 0)
    y_lin = qp @ rom_old.step_plus[s, :, -1] + qm @ rom_old.step_minus[s, :, -1]
    fc = (y[:n] - q0_at(again.q0_machs, again.q0_values, x[:n, 0]) + rom_old.delta) / (y_lin + rom_old.delta)
    got = rom_old.corrections["simplified"].surfaces[s][0].predict(x[:n])
    np.testing.assert_allclose(got, fc, rtol=1e-6)


def test_build_is_deterministic(hypersonic_small):
    rom, campaign = hypersonic_small
    assert rebuild(campaign, rom).content_hash == rom.content_hash


def test_hand_written_campaign(tmp_path):
    """A user's own results: two modes, + steps only, no Mach (a minimal table set)."""
    f = tmp_path / "mine"
    f.mkdir()
    (f / "campaign.json").write_text(
        '{"format": "aerorom-campaign", "format_version": 1, "name": "mine", "conditions": [], '
        '"modes": ["a", "b"], "outputs": ["lift"], "dt": 0.1, "box": {"a": [0, 2], "b": [0, 2]}, '
        '"signs": ["+"], "samples": {"fom": "samples_fom.csv"}}'
    )
    rows = ["mode,sign,step,lift"] + [f"a,+,{n},{1.0 + 2.0 * (1 - 0.5 ** (n + 1))}" for n in range(6)]
    rows += [f"b,+,{n},{1.0 + 1.0}" for n in range(3)]
    (f / "step_responses.csv").write_text("\n".join(rows) + "\n")
    (f / "q0.csv").write_text("lift\n1.0\n")
    pts = [(a, b) for a in (0.0, 1.0, 2.0) for b in (0.0, 1.0, 2.0)]
    (f / "samples_fom.csv").write_text(
        "a,b,lift\n" + "\n".join(f"{a},{b},{1.0 + 2 * a + b + 0.1 * a * b}" for a, b in pts) + "\n"
    )
    c = read_campaign(f)
    assert c.step_plus.shape == (1, 2, 6, 1) and c.step_minus is None
    assert c.step_plus[0, 1, -1, 0] == 2.0  # the shorter history is held at its last (settled) value
    rom = build_rom(c, delta=100.0, kriging={"n_start": 1})
    assert rom.memory_length == 6 and np.array_equal(rom.step_minus, -rom.step_plus)


@pytest.mark.parametrize(
    "file,text,match",
    [
        ("q0.csv", "mach,cl,cd,cm,gaf1,gaf2,gaf3\n5.0,abc,0,0,0,0,0\n", r"q0.csv, row 2, column 'cl': 'abc' is not a number"),
        ("q0.csv", "mach,cl\n5.0,1\n", r"header lacks column\(s\) \['cd'"),
        ("step_responses.csv", "mach,mode,sign,step,cl,cd,cm,gaf1,gaf2,gaf3\n8.0,q9,+,0,0,0,0,0,0,0\n", r"row 2, column 'mode': 'q9'"),
        ("step_responses.csv", "mach,mode,sign,step,cl,cd,cm,gaf1,gaf2,gaf3\n8.0,q1,*,0,0,0,0,0,0,0\n", r"column 'sign'"),
        ("campaign.json", "{not json", "not valid JSON"),
        ("unit_simplified.csv", "mach,mode,sign,cl,cd,cm,gaf1,gaf2,gaf3\n6.0,q1,+,x,0,0,0,0,0\n",
         r"unit_simplified.csv, row 2, column 'cl': 'x' is not a number"),
        ("unit_simplified.csv", "mach,mode,sign,cl,cd,cm,gaf1,gaf2,gaf3\n6.0,q1,+,0,0,0,0,0,0\n",
         r"unit_simplified.csv: no '\+' unit response of mode q2 at mach 6.0"),
        ("q0_simplified.csv", "mach,cl,cd,cm,gaf1,gaf2,gaf3\n5.0,0,0,0,0,0,0\n",
         r"baseline 'simplified': q0 table lacks the step-response Mach\(s\) \[6.0, 8.0\]"),
    ],
)
def test_bad_campaign_files_name_file_row_and_column(hypersonic_small, tmp_path, file, text, match):
    _, campaign = hypersonic_small
    folder = write_campaign(campaign, tmp_path / "c")
    (folder / file).write_text(text)
    with pytest.raises(CampaignError, match=match):
        read_campaign(folder)


def test_missing_campaign_file(tmp_path):
    with pytest.raises(CampaignError, match="campaign.json"):
        read_campaign(tmp_path)


@pytest.mark.parametrize("which", ["riccati", "hypersonic_small"])  # without and with a simplified baseline
def test_written_manifest_validates_against_the_schema(which, request, tmp_path):
    import json

    import jsonschema

    from tests.conftest import ROOT

    _, campaign = request.getfixturevalue(which)
    folder = write_campaign(campaign, tmp_path / "c")
    schema = json.loads((ROOT / "schemas" / "campaign.schema.json").read_text())
    jsonschema.validate(json.loads((folder / "campaign.json").read_text()), schema)
