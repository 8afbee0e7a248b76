"""The seed's own results, reproduced on our reference models (method.md sec. 7)."""

from __future__ import annotations

import numpy as np
import pytest

from aerorom_service.fom import create_model
from aerorom_service.fom.riccati import t95_steps
from aerorom_service.assess.metrics import l1_error
from aerorom_service.online.evaluator import Simulation
from aerorom_service.assess.validation import compare, sinusoid_cases


@pytest.fixture(scope="module")
def chapter3(hypersonic, run_cache):
    """24 Latin-hypercube sinusoidal cases over table 3.3, 2500 steps each (the seed ran 45)."""
    rom, campaign = hypersonic
    cases = sinusoid_cases(rom, 24, omega=(100.0, 1000.0), n_steps=2500, seed=7)
    return rom, compare(rom, campaign.provenance["fom"]["settings"], cases, variants=("corrected", "linear"),
                        cache_dir=run_cache)


def mean_l1(cmp, variant, rom, output):
    return float(np.mean(cmp.l1[variant][:, rom.outputs.index(output)]))


def test_chapter3_uses_table_3_3_ranges(chapter3):
    rom, cmp = chapter3
    c = np.array([[*k.conditions, *k.amplitudes, *k.omegas] for k in cmp.cases])
    assert c[:, 0].min() >= 5 and c[:, 0].max() <= 9
    assert np.abs(c[:, 1]).max() <= 60 and np.abs(c[:, 2]).max() <= 30 and np.abs(c[:, 3]).max() <= 25
    assert c[:, 4:].min() >= 100 and c[:, 4:].max() <= 1000
    assert len(cmp.cases) >= 20


def test_chapter3_corrected_rom_drag_under_3_percent(chapter3):
    rom, cmp = chapter3
    assert mean_l1(cmp, "corrected", rom, "cd") <= 3.0


def test_chapter3_corrected_rom_lift_under_2_percent(chapter3):
    rom, cmp = chapter3
    assert mean_l1(cmp, "corrected", rom, "cl") <= 2.0


def test_chapter3_linear_rom_clearly_worse_on_drag(chapter3):
    """Fig. 3.14: superposition cannot give the drag; the correction factor can."""
    rom, cmp = chapter3
    assert mean_l1(cmp, "linear", rom, "cd") > 3 * mean_l1(cmp, "corrected", rom, "cd")
    assert mean_l1(cmp, "linear", rom, "cd") > 5.0


def test_chapter3_correction_helps_every_output(chapter3):
    rom, cmp = chapter3
    for out in rom.outputs:
        assert mean_l1(cmp, "corrected", rom, out) < mean_l1(cmp, "linear", rom, out), out


def test_appendix_d_error_grows_with_memory_length(run_cache):
    """App. D: y' + alpha y + eps y^2 = 25 (1 - cos 2 pi 0.1 t); L1 grows with T95, past 80% for the longest."""
    from tests.conftest import RICCATI, build

    alphas = [4.0, 1.0, 0.5, 0.2]
    t95, errors = [], []
    n = 3000
    t = (np.arange(n) + 1) * 0.01
    x = (25 * (1 - np.cos(2 * np.pi * 0.1 * t)))[:, None]
    for alpha in alphas:
        rom, campaign = build(RICCATI, [f"fom.alpha={alpha}", "unsteady.scheme='lagged'"], run_cache)
        truth = create_model(campaign.provenance["fom"]["settings"]).simulate({}, x)
        # the seed's steady f_c (our ROMs default to the lag-consistent one: tests/test_unsteady_correction.py)
        errors.append(float(l1_error(Simulation(rom, fc_scheme="steady").run(None, x).outputs, truth)[0]))
        t95.append(t95_steps(alpha, 0.01, 0.01))
    assert t95 == sorted(t95)
    assert errors == sorted(errors), errors
    assert errors[0] < 1.0 and errors[-1] > 80.0
