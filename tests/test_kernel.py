"""The compiled step kernel: its numerics against numpy and libm, the old numpy evaluator as an oracle, its batches."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from aerorom_service.online.evaluator import PARALLEL_BATCH, Simulation, step_many
from aerorom_service.online.kernel import _pairwise, exp_into

from .numpy_oracle import ORACLE_TOLERANCE, NumpySimulation
from .test_unsteady_correction import hypersonic_rows, lagging_multi_mach, riccati_augmented  # noqa: F401


def kernel_exp(x: np.ndarray) -> np.ndarray:
    a = np.array(x, dtype=np.float64)
    exp_into(a, a.size, np.empty(2 * a.size, dtype=np.int64))
    return a


# -- numerics -----------------------------------------------------------------------------------
@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 300), elements=st.floats(-760.0, 709.0)))
def test_exp_is_within_one_ulp_of_the_c_library(x):
    got = kernel_exp(x)
    ref = np.array([math.exp(v) for v in x])
    ulps = np.abs(got - ref) / np.spacing(np.maximum(ref, np.finfo(np.float64).smallest_subnormal))
    assert np.all(ulps <= 1.0), (x[np.argmax(ulps)], ulps.max())


def test_exp_ends_underflow_and_exact_points():
    x = np.array([0.0, -0.0, -746.0, -800.0, -1e300, -745.0, 1.0, -1e-300])
    got = kernel_exp(x)
    assert got[0] == 1.0 and got[1] == 1.0 and got[2] == 0.0 and got[3] == 0.0 and got[4] == 0.0
    assert got[5] == math.exp(-745.0) and got[7] == 1.0  # the smallest subnormal, 1
    assert abs(got[6] - math.e) <= np.spacing(math.e)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, st.integers(1, 3000), elements=st.floats(-1e12, 1e12)))
def test_pairwise_sum_is_numpys_bit_for_bit(a):
    stack, vals = np.zeros(3 * 64, dtype=np.int64), np.zeros(64)
    assert _pairwise(a, 0, a.size, stack, vals) == np.add.reduce(a)


# -- the numpy evaluator as oracle ----------------------------------------------------------------
def close_to_oracle(rom, kernel, oracle) -> None:
    scale = float(np.abs(rom.delta).max()) + 1.0
    for f in ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0", "weights"):
        a, b = getattr(kernel, f), getattr(oracle, f)
        tol = ORACLE_TOLERANCE * (float(np.abs(b).max()) + scale)
        assert np.abs(a - b).max() <= tol, (f, float(np.abs(a - b).max()), tol)
    assert np.array_equal(kernel.out_of_box, oracle.out_of_box)


@pytest.mark.parametrize("name", ["steady", "lagged", "augmented", "anchored", "per_output", "keep_seed"])
@pytest.mark.parametrize("opts", [{}, {"blend": "2"}, {"out_of_box": "extrapolate"}, {"variant": "B"},
                                  {"variant": "linear"}, {"fc_variance": True}])
def test_kernel_agrees_with_the_numpy_evaluator_on_every_scheme(lagging_multi_mach, name, opts):  # noqa: F811
    rom = lagging_multi_mach[name]
    X = hypersonic_rows(np.random.default_rng(5), 120)
    X[::7, 0] = 6.0  # on a step Mach: the single-weight path and the anchored surfaces alone
    got = Simulation(rom, **opts).run(X[:, :1], X[:, 1:])
    want = NumpySimulation(rom, **opts).run(X[:, :1], X[:, 1:])
    close_to_oracle(rom, got, want)
    if opts.get("fc_variance"):
        np.testing.assert_allclose(got.fc_variance, want.fc_variance, rtol=1e-9, atol=1e-300)


def test_kernel_agrees_with_the_numpy_evaluator_on_a_trained_augmented_rom_and_state_space(riccati_augmented):  # noqa: F811
    rom = riccati_augmented
    lo, hi = rom.box()["x"]
    t = np.arange(600) * rom.dt
    x = (0.5 * (lo + hi) + 0.45 * (hi - lo) * np.sin(2 * np.pi * 0.05 * t / rom.dt / 100))[:, None]
    for opts in ({}, {"fc_scheme": "lagged"}, {"fc_scheme": "steady"}, {"convolution": "state-space"}):
        close_to_oracle(rom, Simulation(rom, **opts).run(None, x), NumpySimulation(rom, **opts).run(None, x))


def test_the_convolution_has_the_numpy_bits_exactly():
    """No exp in y_conv and y_lin: the kernel's fused passes over the modes round as the numpy passes do."""
    from tools.bench.inprocess import synthetic_rom

    rom = synthetic_rom(m=3, p=3, L=300, n_points=50, S=1)
    rng = np.random.default_rng(0)
    q = rng.uniform(-40, 40, (800, 3))
    q[rng.random((800, 3)) < 0.3] = 0.0  # zero modes: skipped, as numpy skips them
    c = np.full((800, 1), 7.3)
    a = Simulation(rom, variant="linear").run(c, q)
    b = NumpySimulation(rom, variant="linear").run(c, q)
    assert a.y_conv.tobytes() == b.y_conv.tobytes() and a.y_lin.tobytes() == b.y_lin.tobytes()


# -- batches --------------------------------------------------------------------------------------
def test_a_batch_shared_among_cores_gives_every_run_its_own_bits(lagging_multi_mach):  # noqa: F811
    rom = lagging_multi_mach["keep_seed"]
    B = 2 * PARALLEL_BATCH + 3
    alone = [Simulation(rom) for _ in range(B)]
    together = [Simulation(rom) for _ in range(B)]
    rng = np.random.default_rng(11)
    for _ in range(30):
        X = hypersonic_rows(rng, B)
        res = step_many(together, X)
        for b in range(B):
            r = alone[b].step(X[b, :1], X[b, 1:])
            got = res.result(b, together[b].n)
            for f in ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0", "weights"):
                assert getattr(got, f).tobytes() == getattr(r, f).tobytes(), (f, b)
    for a, t in zip(alone, together):
        assert all(np.array_equal(x, y) for x, y in zip(a.state().values(), t.state().values()))


def test_a_whole_run_is_one_call_with_the_bits_of_its_steps_and_snapshots_resume_it(lagging_multi_mach):  # noqa: F811
    rom = lagging_multi_mach["per_output"]
    X = hypersonic_rows(np.random.default_rng(2), 90)
    whole = Simulation(rom).run(X[:, :1], X[:, 1:])
    sim = Simulation(rom)
    first = sim.run(X[:40, :1], X[:40, 1:])
    snap = sim.state()
    resumed = Simulation(rom)
    resumed.load_state(snap)
    rest = resumed.run(X[40:, :1], X[40:, 1:])
    assert np.concatenate([first.outputs, rest.outputs]).tobytes() == whole.outputs.tobytes()
    assert resumed.n == 90
