"""A ROM of the wing reference model across Mach regimes (seed ch. 5): surfaces split at Mach 1, the
table 5.2 step Machs with 1.7 added, and Methods 1 and 2 (sec. 5.4) with Mach changing within one run."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerorom_service.fom import create_model
from aerorom_service.assess.metrics import l1_error
from aerorom_service.online.evaluator import Simulation, SimulationOptions
from tests.conftest import WING_STEP_MACHS as MS


def test_surfaces_are_split_at_mach_one(wing_rom):
    rom, campaign = wing_rom
    cs = rom.corrections["fom"]
    assert cs.region_edges.tolist() == [0.3, 1.0, 3.0]
    assert (cs.region_of(0.95), cs.region_of(1.0), cs.region_of(1.05)) == (0, 1, 1)
    x = campaign.samples["fom"][0]
    for per_region in cs.surfaces:  # each region is fitted to its own side of Mach 1 only
        sub, sup = per_region
        assert sub.x_train[:, 0].max() <= 1.0 < sup.x_train[:, 0].max()
        assert sup.x_train[:, 0].min() >= 1.0 > sub.x_train[:, 0].min()
        assert len(sub.x_train) + len(sup.x_train) >= len(x)


def test_step_machs_are_table_5_2_with_1_7_and_memory_shortens_with_mach(wing_rom):
    rom, _ = wing_rom
    assert rom.step_machs.tolist() == MS
    cl = rom.outputs.index("cl")
    t95 = []
    for s in range(len(MS)):
        h = rom.step_plus[s, 1, :, cl]  # torsion step: lift
        t95.append(int(np.flatnonzero(np.abs(h / h[-1] - 1.0) > 0.05)[-1]) + 2)
    assert t95[0] > 20 and t95[-1] <= 4 and t95[0] > t95[1] > t95[4]  # memory in the responses, longest subsonic


def climb(N: int = 900):
    t = (np.arange(N) + 1.0) * 1e-3
    mach = np.linspace(0.3, 3.0, N)
    q = np.array([4.0, 3.0, 2.0]) * np.sin(np.outer(t, [70.0, 180.0, 310.0]))  # small: near the linear regime
    return mach, q


def test_blend_moves_through_a_climb_method_1_linear_method_2_nearest(wing_rom):
    rom, _ = wing_rom
    mach, q = climb()
    r1 = Simulation(rom, SimulationOptions(blend="1")).run(mach[:, None], q)
    r2 = Simulation(rom, SimulationOptions(blend="2")).run(mach[:, None], q)
    ms = np.array(MS)
    for w1, w2, M in zip(r1.weights, r2.weights, mach):
        assert w1.sum() == pytest.approx(1.0) and w2.sum() == 1.0
        j = min(int(np.searchsorted(ms, M, side="right")), len(ms) - 1)
        lo, hi = ms[j - 1], ms[j]
        assert w1[j] == pytest.approx((M - lo) / (hi - lo)) and w1[j - 1] == pytest.approx((hi - M) / (hi - lo))
        assert np.count_nonzero(w2) == 1 and ms[np.argmax(w2)] == (lo if M - lo <= hi - M else hi)
    assert np.count_nonzero(np.any(np.diff(r2.weights, axis=0) != 0, axis=1)) == len(MS) - 1  # one switch per midpoint
    assert not np.any(r1.out_of_box)


def test_climb_follows_the_full_model_and_method_1_beats_method_2(wing_rom):
    rom, _ = wing_rom
    mach, q = climb()
    wing = create_model({"model": "agard-wing"})
    truth = wing.simulate({"mach": mach}, q)[:, [wing.info.outputs.index(o) for o in rom.outputs]]
    k = rom.outputs.index("cl")
    e = {(v, m): l1_error(Simulation(rom, SimulationOptions(variant=v, blend=m)).run(mach[:, None], q).outputs,
                          truth)[k]
         for v in ("C", "D") for m in ("1", "2")}  # measured: C 4.6 / 5.9, D 1.7 / 3.1
    assert e["D", "1"] < 2.5 and e["C", "1"] < 7.0  # small amplitudes: the linear ROM is as good or better (sec. 4.3.2)
    assert e["D", "1"] < e["D", "2"] and e["C", "1"] < e["C", "2"]  # interpolating the step responses helps


@settings(max_examples=12, deadline=None)
@given(st.sampled_from(MS), st.floats(-20.0, 20.0), st.floats(-15.0, 15.0))
def test_methods_are_identical_at_a_step_mach(wing_rom, ms, d1, d2):
    rom, _ = wing_rom
    N = 60
    q = np.column_stack([d1 * np.sin(np.arange(N) * 0.2), d2 * np.cos(np.arange(N) * 0.3), np.zeros(N)])
    cond = np.full((N, 1), ms)
    a = Simulation(rom, SimulationOptions(blend="1")).run(cond, q).outputs
    b = Simulation(rom, SimulationOptions(blend="2")).run(cond, q).outputs
    assert np.array_equal(a, b)
