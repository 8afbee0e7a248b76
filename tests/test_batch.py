"""Many runs stepped together give each run the bits it gets stepped alone."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerorom_service.online.evaluator import InputError, Simulation, step_many


def inputs(rng, n, lo_mach=5.0, hi_mach=9.0):
    X = np.empty((n, 4))
    X[:, 0] = rng.uniform(lo_mach, hi_mach, n)
    X[:, 1:] = rng.uniform([-70, -35, -30], [70, 35, 30], (n, 3))  # some rows leave the box
    return X


@settings(max_examples=12, deadline=None)
@given(B=st.integers(1, 9), steps=st.integers(1, 6), seed=st.integers(0, 10_000),
       variant=st.sampled_from(["corrected", "linear", "B"]), blend=st.sampled_from(["1", "2"]),
       policy=st.sampled_from(["clamp", "extrapolate"]))
def test_batched_steps_equal_single_steps_bit_for_bit(hypersonic_small, B, steps, seed, variant, blend, policy):
    rom, _ = hypersonic_small
    rng = np.random.default_rng(seed)
    kw = dict(variant=variant, blend=blend, out_of_box=policy)
    alone = [Simulation(rom, **kw) for _ in range(B)]
    together = [Simulation(rom, **kw) for _ in range(B)]
    for _ in range(steps):
        X = inputs(rng, B)
        X[rng.random(B) < 0.3, 0] = 6.0  # exactly on a step Mach: the single-weight path
        res = step_many(together, X)
        for b in range(B):
            r = alone[b].step(X[b, :1], X[b, 1:])
            got = res.result(b, together[b].n)
            for f in ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0", "weights"):
                assert getattr(got, f).tobytes() == getattr(r, f).tobytes(), (f, b)
            assert got.out_of_box == r.out_of_box and together[b].n == alone[b].n


def test_a_bad_row_is_refused_alone(hypersonic_small):
    rom, _ = hypersonic_small
    sims = [Simulation(rom, out_of_box="error") for _ in range(3)]
    X = np.array([[7.0, 1, 2, 3], [7.0, np.nan, 0, 0], [7.0, 99.0, 0, 0]])
    res = step_many(sims, X)
    assert res.errors[0] is None and isinstance(res.errors[1], InputError) and isinstance(res.errors[2], InputError)
    assert [s.n for s in sims] == [1, 0, 0]
    ref = Simulation(rom, out_of_box="error").step({"mach": 7.0}, [1, 2, 3])
    assert res.rows[0, 0].tobytes() == ref.outputs.tobytes()


def test_runs_must_share_rom_and_options(hypersonic_small, riccati):
    rom, _ = hypersonic_small
    a, b = Simulation(rom), Simulation(rom, blend="2")
    with pytest.raises(ValueError, match="share"):
        step_many([a, b], np.zeros((2, 4)))
    with pytest.raises(ValueError, match="share"):
        step_many([a, a], np.zeros((2, 4)))


@pytest.mark.parametrize("which", ["hypersonic_small", "riccati"])
def test_long_batched_runs_with_zero_and_signed_modes_equal_single_steps(which, request):
    """Many steps (past every fold of the lag buffer), modes at exactly zero, both signs; short memory
    (the batched push) and long memory (the per-run push) alike."""
    rom, _ = request.getfixturevalue(which)
    rng = np.random.default_rng(7)
    B = 5
    alone = [Simulation(rom) for _ in range(B)]
    together = [Simulation(rom) for _ in range(B)]
    nc, m = alone[0]._nc, alone[0]._m
    lo, hi = alone[0]._lo, alone[0]._hi
    for _ in range(3 * min(rom.memory_length, 40) + 5):
        X = rng.uniform(lo, hi, (B, nc + m))
        X[:, nc:][rng.random((B, m)) < 0.3] = 0.0
        res = step_many(together, X)
        for b in range(B):
            r = alone[b].step(X[b, :nc], X[b, nc:])
            got = res.result(b, together[b].n)
            for f in ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0", "weights"):
                assert getattr(got, f).tobytes() == getattr(r, f).tobytes(), (f, b)
    for a, t in zip(alone, together):
        assert all(np.array_equal(x, y) for x, y in zip(a.state().values(), t.state().values()))
