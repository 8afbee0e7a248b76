"""The stored OpenFOAM campaign (examples/campaigns/openfoam_halfdiamond) rebuilds the CFD ROM without OpenFOAM."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
CAMPAIGN = ROOT / "examples" / "campaigns" / "openfoam_halfdiamond"
CONFIG = ROOT / "examples" / "openfoam_halfdiamond.toml"

pytestmark = pytest.mark.skipif(not (CAMPAIGN / "campaign.json").exists(), reason="no stored campaign")


@pytest.fixture(scope="module")
def cfd_rom():
    from aerorom_service.offline.builder import build_from_campaign
    from aerorom_service.offline.config import load_config
    from aerorom_service.campaign.campaign import read_campaign

    cfg = load_config(CONFIG)
    campaign = read_campaign(CAMPAIGN)

    def build():  # what `aerorom build CONFIG --campaign-in examples/campaigns/openfoam_halfdiamond` makes
        return build_from_campaign(cfg, campaign, "examples/campaigns/openfoam_halfdiamond")

    return build, campaign


def test_the_campaign_records_its_provenance(cfd_rom):
    _, campaign = cfd_rom
    prov = json.loads((CAMPAIGN / "campaign.json").read_text())["provenance"]
    text = json.dumps(prov)
    assert "openfoam-halfdiamond" in text and "rhoCentralFoam" in text and "chord_cells" in text
    assert campaign.samples["fom"][0].shape[0] >= 20


def test_the_stored_campaign_rebuilds_the_same_rom_bit_for_bit_on_one_machine(cfd_rom, tmp_path):
    from aerorom_service.rom.file import save_rom

    build, _ = cfd_rom
    a, b = save_rom(build(), tmp_path / "a.arom"), save_rom(build(), tmp_path / "b.arom")
    assert (tmp_path / "a.arom").read_bytes() == (tmp_path / "b.arom").read_bytes()
    assert a == b


def test_the_rom_reproduces_the_stored_reference_outputs_within_the_cross_machine_tolerance(cfd_rom):
    """The stored outputs were written on another machine: the same ROM within the stated tolerance, not its hash."""
    from dataclasses import replace

    from aerorom_service.fit.kriging import CROSS_MACHINE_OUTPUT_TOLERANCE
    from aerorom_service.assess.validation import simulate_cases

    build, _ = cfd_rom
    ref = np.load(CAMPAIGN / "reference_outputs.npz", allow_pickle=False)
    cases = _validation_cases()
    mine = np.stack(simulate_cases(build(), [replace(cases[i], n_steps=ref["outputs"].shape[1])
                                             for i in ref["cases"].tolist()], variant="C"))
    span = np.ptp(ref["outputs"], axis=(0, 1))
    assert np.all(np.abs(mine - ref["outputs"]) <= CROSS_MACHINE_OUTPUT_TOLERANCE * span)


def _validation_cases():
    from aerorom_service.assess.validation import read_validation_runs

    return read_validation_runs(CAMPAIGN / "validation.npz")[0]


def test_the_cfd_rom_matches_the_stored_openfoam_validation_runs(cfd_rom):
    """ROM C against the stored OpenFOAM sinusoidal runs: the errors the study reports, recomputed.

    The L1 errors (a few % of range) move by at most the cross-machine output tolerance, so 1e-5 relative
    holds on any machine.
    """
    from aerorom_service.assess.validation import errors, simulate_cases

    build, _ = cfd_rom
    rom = build()
    truth = np.load(CAMPAIGN / "validation.npz", allow_pickle=False)["truth"]
    cases = _validation_cases()
    l1_c, _ = errors(simulate_cases(rom, cases, variant="C"), list(truth))
    l1_d, _ = errors(simulate_cases(rom, cases, variant="D"), list(truth))
    k_cd = rom.outputs.index("cd")
    stored = json.loads((CAMPAIGN / "validation.json").read_text())
    np.testing.assert_allclose(l1_c.mean(0), stored["mean_l1"]["C"], rtol=1e-5)
    assert l1_c[:, k_cd].mean() < 0.5 * l1_d[:, k_cd].mean()  # the correction matters for drag (seed fig. 3.14)
