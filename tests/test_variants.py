"""ROM variants A-D (method.md sec. 4, seed tables 3.4 and 4.5) are wired as the method says."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from aerorom_service.offline.builder import build_rom, q0_at
from aerorom_service.offline.direct import DirectCorrection
from aerorom_service.online.evaluator import Simulation
from aerorom_service.assess.validation import SinusoidCase, compare
from tests.conftest import RICCATI

FAST = {"n_start": 1, "hyper_opt": "Cobyla", "nugget": 1e-10}


def duhamel(u: np.ndarray, h: np.ndarray) -> np.ndarray:
    """sum_k (u[k] - u[k-1]) H[n-k] with H held at its last value (eq. 2.6), by np.convolve."""
    n = u.size
    hx = np.concatenate([h, np.full(max(n - h.size, 0), h[-1])])[:n]
    return np.convolve(np.diff(u, prepend=0.0), hx)[:n]


def test_variant_d_is_the_convolution_alone(hypersonic_small):
    rom, _ = hypersonic_small
    case = SinusoidCase((8.0,), (40.0, -20.0, 15.0), (400.0, 700.0, 250.0), 600)
    q = case.inputs(rom.dt)
    res = Simulation(rom, variant="D").run(np.full((q.shape[0], 1), 8.0), q)
    s = int(np.flatnonzero(rom.step_machs == 8.0)[0])
    y = np.zeros((q.shape[0], len(rom.outputs)))
    for i in range(q.shape[1]):
        up, um = np.maximum(q[:, i], 0.0), np.maximum(-q[:, i], 0.0)
        for k in range(len(rom.outputs)):
            y[:, k] += duhamel(up, rom.step_plus[s, i, :, k]) + duhamel(um, rom.step_minus[s, i, :, k])
    q0 = q0_at(rom.q0_machs, rom.q0_values, 8.0)
    np.testing.assert_allclose(res.outputs, q0 + y, rtol=1e-11, atol=1e-13)
    assert np.all(res.fc == 1.0)
    lin = Simulation(rom, variant="linear").run(np.full((q.shape[0], 1), 8.0), q)
    assert np.array_equal(lin.outputs, res.outputs)


def riccati_with_simplified(n_lhs: int, run_cache):
    """Riccati FOM eps = 0.01; 'simplified' model eps = 0.012: a smooth steady map y(x)."""
    import tomllib

    raw = tomllib.loads(RICCATI.read_text())
    raw["simplified"] = dict(raw["fom"], eps=0.012)
    raw["sampling"].update(n_lhs=n_lhs, n_zero=1)
    raw["kriging"].update(n_start=1)
    raw["rom"]["delta"] = 100.0
    raw["build"]["cache_dir"] = str(run_cache)
    from aerorom_service.offline.builder import build_from_config
    from aerorom_service.offline.config import load_config

    rom, campaign = build_from_config(load_config(raw), progress=False)
    return rom, campaign, raw["simplified"]


def test_variants_b_and_c_differ_only_through_their_samples(run_cache):
    """Same samples (and baseline) under both keys -> bit-identical B and C; with their own B and C differ."""
    rom, campaign, _ = riccati_with_simplified(8, run_cache)
    fom = campaign.samples["fom"]
    twin = build_rom(replace(campaign, samples={"fom": fom, "simplified": fom}, baselines={}), delta=100.0,
                     kriging={"n_start": 1}, seed=1)
    t = (np.arange(1500) + 1) * 0.01
    x = (25 * (1 - np.cos(2 * np.pi * 0.1 * t)))[:, None]
    b, c = (Simulation(twin, variant=v).run(None, x).outputs for v in ("B", "C"))
    assert np.array_equal(b, c)
    # build_rom (twin) stores no correction-factor scheme: compare rom under the same, the seed's steady form
    b0, c0 = (Simulation(rom, variant=v, fc_scheme="steady").run(None, x).outputs for v in ("B", "C"))
    assert not np.array_equal(b0, c0)
    assert np.array_equal(c0, c)  # C never looked at the simplified samples


def test_variant_a_is_the_limit_of_b_with_many_points(run_cache):
    n = 2000
    t = (np.arange(n) + 1) * 0.01
    x = (25 * (1 - np.cos(2 * np.pi * 0.1 * t)))[:, None]
    gaps, fc_gaps = [], []
    for n_lhs in (3, 8, 30):
        rom, _, simp = riccati_with_simplified(n_lhs, run_cache)
        a = Simulation(rom, variant="A", fc_source=DirectCorrection(rom, simp)).run(None, x)
        b = Simulation(rom, variant="B").run(None, x)
        gaps.append(float(np.max(np.abs(a.outputs - b.outputs)) / np.ptp(a.outputs)))
        fc_gaps.append(float(np.max(np.abs(a.fc - b.fc))))
    assert gaps[0] > gaps[1] > gaps[2] and gaps[2] < 1e-4, gaps
    assert fc_gaps[2] < 1e-5, fc_gaps


def test_direct_correction_is_eq_2_10_with_the_builders_numbers(hypersonic_small):
    """At a sampling point, A's f_c is exactly what the builder fitted B's surface to: the simplified model's
    own deviation (its Q0 and unit responses, ``campaign.baselines``)."""
    rom, campaign = hypersonic_small
    simp = campaign.provenance["simplified"]["settings"]
    src, old = DirectCorrection(rom, simp), DirectCorrection(rom, simp, baseline="rom")
    base = campaign.baselines["simplified"]
    own_p, own_m = base.settled(campaign.step_machs, True)
    xs, ys = campaign.samples["simplified"]
    out, out_old = np.empty(len(rom.outputs)), np.empty(len(rom.outputs))
    for row, y in zip(xs[:5], ys[:5]):
        src(1, row, out)
        q = row[1:]
        y_nl = y - q0_at(base.q0_machs, base.q0_values, row[0])
        y_lin = np.maximum(q, 0) @ own_p[1] + np.maximum(-q, 0) @ own_m[1]
        np.testing.assert_allclose(out, (y_nl + rom.delta) / (y_lin + rom.delta), rtol=1e-14)
        # and the B surface, which interpolates these samples, agrees there
        fc_b = rom.corrections["simplified"].surfaces[1][0].predict(row[None])[0]
        np.testing.assert_allclose(fc_b, out, rtol=1e-6)
        # baseline="rom": the form before issue 5, the ROM's Q0 table and settled step responses
        old(1, row, out_old)
        y_nl = y - q0_at(rom.q0_machs, rom.q0_values, row[0])
        y_lin = np.maximum(q, 0) @ rom.step_plus[1, :, -1] + np.maximum(-q, 0) @ rom.step_minus[1, :, -1]
        np.testing.assert_allclose(out_old, (y_nl + rom.delta) / (y_lin + rom.delta), rtol=1e-14)


def test_direct_correction_refuses_a_mismatched_model(hypersonic_small):
    rom, _ = hypersonic_small
    with pytest.raises(ValueError, match="outputs|modes|conditions"):
        DirectCorrection(rom, {"model": "riccati"})


def test_compare_runs_all_four_variants(hypersonic_small, run_cache):
    rom, campaign = hypersonic_small
    cases = [SinusoidCase((8.0,), (30.0, 10.0, 5.0), (300.0, 500.0, 700.0), 200)]
    cmp = compare(rom, campaign.provenance["fom"]["settings"], cases, variants=("A", "B", "C", "D"),
                  simplified=campaign.provenance["simplified"]["settings"], cache_dir=run_cache)
    assert set(cmp.l1) == {"A", "B", "C", "D"}
    assert all(np.all(np.isfinite(v)) for v in cmp.l1.values())
    assert not np.array_equal(cmp.rom["A"][0], cmp.rom["B"][0])
    with pytest.raises(ValueError, match="simplified"):
        compare(rom, campaign.provenance["fom"]["settings"], cases, variants=("A",), cache_dir=run_cache)
