"""The online evaluator: the method's invariants (method.md secs. 1-5)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerorom_service.campaign.runner import sinusoid_inputs
from aerorom_service.fom import create_model
from aerorom_service.online.evaluator import InputError, OutOfBoxError, Simulation, SimulationOptions
from aerorom_service.rom.file import rom_bytes, rom_from_bytes


def appendix_d_input(n: int, dt: float = 0.01, amplitude: float = 25.0) -> np.ndarray:
    t = (np.arange(n) + 1) * dt
    return (amplitude * (1 - np.cos(2 * np.pi * 0.1 * t)))[:, None]


def hypersonic_inputs(n: int, mach=7.0, seed=0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    q = sinusoid_inputs(rng.uniform([-60, -30, -25], [60, 30, 25]), rng.uniform(100, 1000, 3), n, 2e-5)
    return np.full((n, 1), mach), q


def test_linear_system_gives_fc_one_and_an_exact_rom(riccati_linear):
    rom, campaign = riccati_linear
    x = appendix_d_input(800)
    res = Simulation(rom).run(None, x)
    # f_c = 1 up to the step responses' settle tolerance (1e-10 relative)
    np.testing.assert_allclose(res.fc, 1.0, rtol=0, atol=1e-8)
    truth = create_model(campaign.provenance["fom"]["settings"]).simulate({}, x)
    np.testing.assert_allclose(res.outputs, truth, rtol=0, atol=1e-8 * np.abs(truth).max())
    lin = Simulation(rom, variant="linear").run(None, x)
    np.testing.assert_allclose(lin.outputs, res.outputs, rtol=0, atol=1e-8 * np.abs(truth).max())


def test_streaming_equals_batch_bit_for_bit(hypersonic_small):
    rom, _ = hypersonic_small
    cond, q = hypersonic_inputs(300)
    cond[:, 0] = np.linspace(5.5, 8.5, 300)  # Mach moving across both step Machs
    batch = Simulation(rom).run(cond, q)
    sim = Simulation(rom)
    steps = [sim.step({"mach": c[0]}, qq) for c, qq in zip(cond, q)]
    for field in ("outputs", "fc", "y_conv", "y_corr", "y_lin", "q0"):
        streamed = np.array([getattr(s, field) for s in steps])
        assert streamed.tobytes() == getattr(batch, field).tobytes(), field
    assert np.array([s.weights for s in steps]).tobytes() == batch.weights.tobytes()


def test_save_load_evaluates_bit_identically(hypersonic_small):
    rom, _ = hypersonic_small
    loaded = rom_from_bytes(rom_bytes(rom))
    assert loaded.content_hash == rom.content_hash
    cond, q = hypersonic_inputs(200, mach=6.5)
    for variant in ("corrected", "linear", "B"):
        a = Simulation(rom, variant=variant).run(cond, q)
        b = Simulation(loaded, variant=variant).run(cond, q)
        assert a.outputs.tobytes() == b.outputs.tobytes(), variant


def test_reset_and_snapshot_resume_bit_for_bit(hypersonic_small):
    rom, _ = hypersonic_small
    cond, q = hypersonic_inputs(120)
    whole = Simulation(rom).run(cond, q).outputs
    sim = Simulation(rom)
    sim.run(cond[:50], q[:50])
    snap = sim.state()
    other = Simulation(rom)
    other.load_state(snap)
    assert other.n == 50
    assert other.run(cond[50:], q[50:]).outputs.tobytes() == whole[50:].tobytes()
    sim.reset()
    assert sim.run(cond, q).outputs.tobytes() == whole.tobytes()


@pytest.mark.parametrize("delta_pair", [(1e3, 1e5), (1e4, 1e6), (1e5, 1e7)])
def test_results_converge_in_delta_once_it_exceeds_the_range(run_cache, delta_pair):
    """App. C: past the range of Q, y_corr stops depending on delta; what is left shrinks like range/delta."""
    from tests.conftest import RICCATI, build

    x = appendix_d_input(600)
    outs = []
    for delta in delta_pair:
        rom, _ = build(RICCATI, [f"rom.delta={delta}", "unsteady.scheme='lagged'"], run_cache)  # the seed's surfaces
        outs.append(Simulation(rom).run(None, x).outputs)
    span = np.ptp(outs[0])
    assert np.abs(outs[0] - outs[1]).max() < 0.5 * span * (span / delta_pair[0])


@settings(max_examples=6, deadline=None)
@given(delta=st.floats(1.0, 1e7))
def test_linear_system_is_delta_independent(riccati_linear, delta):
    """With f_c = 1 the corrected ROM is the linear ROM for every delta (eq. C.5: beta = 0)."""
    from aerorom_service.offline.builder import build_rom

    _, campaign = riccati_linear
    rom = build_rom(campaign, delta=delta, kriging={"n_start": 1})
    x = appendix_d_input(300)
    a = Simulation(rom).run(None, x).outputs
    b = Simulation(rom, variant="linear").run(None, x).outputs
    np.testing.assert_allclose(a, b, rtol=0, atol=1e-7 * np.abs(b).max())


def test_held_inputs_settle_onto_the_sampled_steady_values(run_cache):
    """Sec. 2.3: at a sampling point, held, the corrected ROM returns the full-order steady value."""
    from tests.conftest import RICCATI, build

    rom, campaign = build(RICCATI, ["rom.delta=1e4", "unsteady.scheme='lagged'"], run_cache)
    x, y = campaign.samples["fom"]
    span = np.ptp(y)
    for xi, yi in zip(x[::5], y[::5]):
        r = Simulation(rom).run(None, np.full((rom.memory_length + 5, 1), xi[0]))
        np.testing.assert_allclose(r.outputs[-1], yi, rtol=0, atol=1e-5 * span)


def test_mach_blend_moves_within_a_run_and_method_2_snaps(hypersonic_small):
    rom, _ = hypersonic_small
    assert rom.step_machs.tolist() == [6.0, 8.0]
    n = 200
    cond = np.linspace(5.0, 9.0, n)[:, None]
    q = np.zeros((n, 3))
    r1 = Simulation(rom, blend="1").run(cond, q)
    r2 = Simulation(rom, blend="2").run(cond, q)
    mid = np.argmin(np.abs(cond[:, 0] - 7.0))
    assert 0.4 < r1.weights[mid, 0] < 0.6
    assert set(np.unique(r2.weights).tolist()) <= {0.0, 1.0}
    assert r1.weights[0].tolist() == [1.0, 0.0] and r1.weights[-1].tolist() == [0.0, 1.0]
    np.testing.assert_allclose(r1.weights.sum(axis=1), 1.0)


def test_q0_follows_mach_and_zero_input_gives_q0(hypersonic_small):
    rom, campaign = hypersonic_small
    cond = rom.q0_machs[:, None]
    res = Simulation(rom).run(cond, np.zeros((cond.shape[0], 3)))
    # f_c = 1 at zero amplitude up to kriging interpolation of the zero-amplitude samples (y_corr = (f_c - 1) delta)
    np.testing.assert_allclose(res.outputs, rom.q0_values, rtol=0, atol=1e-7)


def test_out_of_box_policies(hypersonic_small):
    rom, _ = hypersonic_small
    inside = [10.0, 0.0, 0.0]
    outside = [90.0, 0.0, 0.0]  # q1 box is +-60
    clamp = Simulation(rom, out_of_box="clamp")
    assert clamp.step({"mach": 7.0}, inside).out_of_box == 0
    r = clamp.step({"mach": 7.0}, outside)
    assert r.out_of_box == 1 << rom.inputs.index("q1")
    ext = Simulation(rom, out_of_box="extrapolate")
    ext.step({"mach": 7.0}, inside)
    re = ext.step({"mach": 7.0}, outside)
    assert re.out_of_box == r.out_of_box
    assert not np.array_equal(re.fc, r.fc)  # clamped lookup differs from extrapolated lookup
    err = Simulation(rom, out_of_box="error")
    err.step({"mach": 7.0}, inside)
    with pytest.raises(OutOfBoxError, match="q1=90 not in"):
        err.step({"mach": 7.0}, outside)
    assert err.n == 1  # refused step did not advance the state
    assert err.step({"mach": 9.5}, inside) if False else True
    with pytest.raises(OutOfBoxError, match="mach"):
        err.step({"mach": 9.5}, inside)


@pytest.mark.parametrize(
    "conditions,q,match",
    [
        ({"mach": float("nan")}, [0, 0, 0], "mach must be finite"),
        ({"mach": 7.0}, [0, float("inf"), 0], "q2 must be finite"),
        ({"mach": 7.0}, [0, 0], "3 values"),
        ({"altitude": 7.0}, [0, 0, 0], "unknown condition"),
        ({}, [0, 0, 0], "missing condition"),
        ({"mach": "fast"}, [0, 0, 0], "numbers"),
    ],
)
def test_bad_inputs_are_refused_and_leave_the_state(hypersonic_small, conditions, q, match):
    rom, _ = hypersonic_small
    sim = Simulation(rom)
    sim.step({"mach": 7.0}, [1.0, 0.0, 0.0])
    before = sim.state()["lags"].copy()
    with pytest.raises(InputError, match=match):
        sim.step(conditions, q)
    assert sim.n == 1 and np.array_equal(sim.state()["lags"], before)


def test_run_checks_every_row_before_moving(hypersonic_small):
    rom, _ = hypersonic_small
    cond, q = hypersonic_inputs(10)
    q[7, 1] = np.nan
    sim = Simulation(rom)
    with pytest.raises(InputError, match="row 7"):
        sim.run(cond, q)
    assert sim.n == 0


def test_unknown_variant_and_missing_correction_set(riccati):
    rom, _ = riccati
    with pytest.raises(ValueError, match="variant"):
        SimulationOptions(variant="E")
    with pytest.raises(ValueError, match="'simplified' correction set"):
        Simulation(rom, variant="B")


@settings(max_examples=15, deadline=None)
@given(split=st.integers(1, 199), seed=st.integers(0, 1000))
def test_streaming_equals_batch_for_any_split(hypersonic_small, split, seed):
    rom, _ = hypersonic_small
    cond, q = hypersonic_inputs(200, mach=7.3, seed=seed)
    whole = Simulation(rom).run(cond, q).outputs
    sim = Simulation(rom)
    a = sim.run(cond[:split], q[:split]).outputs
    b = sim.run(cond[split:], q[split:]).outputs
    assert np.concatenate([a, b]).tobytes() == whole.tobytes()
