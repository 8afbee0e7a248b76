"""The kriging hyperparameter optimum does not depend on the CPU: last-bit noise in the fit's inputs cannot move it.

Another CPU (or BLAS kernel) changes the last bits of every Cholesky factor along the
optimizer's path; these tests make that happen on purpose, by perturbing the training
inputs by a few ulps and reordering the training points, and ask for the same optimum and
the same predictions within the cross-machine tolerance.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from aerorom_service.fit.kriging import (
    CROSS_MACHINE_OUTPUT_TOLERANCE,
    ReducedLikelihood,
    fit_surfaces,
    multistart_points,
    optimal_log10_theta,
)

pytest.importorskip("smt.surrogate_models")


def _training_set(seed: int = 0, n: int = 45):
    """f_c-like data over (Mach, q1, q2): close to 1, smooth, one output nearly flat in q2 (a theta at its bound)."""
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(5.0, 9.0, n), rng.uniform(-60.0, 60.0, n), rng.uniform(-30.0, 30.0, n)])
    m, q1, q2 = (x[:, 0] - 7.0) / 2.0, x[:, 1] / 60.0, x[:, 2] / 30.0
    y = np.stack([1.0 + 0.08 * q1**2 * (1.0 + 0.3 * m) + 0.02 * np.sin(2.0 * q2) * q1,
                  1.0 + 0.01 * np.cos(1.5 * q1 + m)])
    return x, y


def _perturbed(x, y, rng):
    """The same data as another machine's rounding would hand it over: a few ulps off, in another order."""
    ulps = rng.integers(-4, 5, x.shape)
    xp = x + ulps * np.spacing(x)
    perm = rng.permutation(x.shape[0])
    return xp[perm], y[:, perm]


@pytest.fixture(scope="module")
def reference():  # the builder's nugget
    x, y = _training_set()
    return x, y, fit_surfaces(x, y, n_start=4, seed=5, nugget=1e-10)


def _queries(x, n=300, seed=9):
    rng = np.random.default_rng(seed)
    lo, hi = x.min(axis=0), x.max(axis=0)
    return lo + (hi - lo) * rng.random((n, x.shape[1]))


def test_the_analytic_gradient_is_the_likelihoods():
    x, y = _training_set(n=30)
    xn = (x - x.mean(0)) / x.std(0, ddof=1)
    yn = (y[0] - y[0].mean()) / y[0].std(ddof=1)
    for poly in ("constant", "linear"):
        lik = ReducedLikelihood(xn, yn, power=2.0, nugget=1e-10, poly=poly)
        for u in ([-1.0, -0.3, -2.0], [0.2, -1.5, -0.5]):
            u = np.array(u)
            f, g = lik(u)
            h = 1e-5
            numeric = np.array([(lik(u + h * e)[0] - lik(u - h * e)[0]) / (2 * h) for e in np.eye(3)])
            np.testing.assert_allclose(g, numeric, rtol=1e-4, atol=1e-5)
            np.testing.assert_allclose(lik.gradient_extended(u), g, rtol=1e-6, atol=1e-8)


def test_the_fit_repeats_bit_for_bit(reference):
    x, y, ref = reference
    again = fit_surfaces(x.copy(), y.copy(), n_start=4, seed=5, nugget=1e-10)
    for k, v in ref.to_arrays().items():
        w = again.to_arrays()[k]
        assert np.array_equal(np.asarray(v), np.asarray(w)), k


@settings(max_examples=4, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seed=st.integers(0, 2**31 - 1))
def test_ulp_noise_and_point_order_leave_the_optimum_and_the_outputs(reference, seed):
    x, y, ref = reference
    xp, yp = _perturbed(x, y, np.random.default_rng(seed))
    fit = fit_surfaces(xp, yp, n_start=4, seed=5, nugget=1e-10)
    np.testing.assert_allclose(np.log10(fit.theta), np.log10(ref.theta), rtol=0, atol=1e-6)
    xq = _queries(x)
    span = np.ptp(ref.y_train, axis=1)
    assert np.all(np.abs(fit.predict(xq) - ref.predict(xq)) <= CROSS_MACHINE_OUTPUT_TOLERANCE * span)


def test_the_same_noise_moves_smts_own_search(reference):
    """The perturbation is strong enough to matter: smt's Cobyla, fed the same noise, lands elsewhere."""
    x, y, _ = reference
    base = fit_surfaces(x, y, n_start=4, seed=5, nugget=1e-10, hyper_opt="Cobyla")
    xq = _queries(x)
    moved = 0.0
    for seed in range(3):
        xp, yp = _perturbed(x, y, np.random.default_rng(seed))
        other = fit_surfaces(xp, yp, n_start=4, seed=5, nugget=1e-10, hyper_opt="Cobyla")
        moved = max(moved, float(np.max(np.abs(other.predict(xq) - base.predict(xq)) / np.ptp(y, axis=1))))
    assert moved > CROSS_MACHINE_OUTPUT_TOLERANCE


class _DoubleWell:
    """A stand-in likelihood with two basins: minima 0 at ``a`` and ``lift`` at ``b``; ``noise`` on its value.

    ``wa (wb + lift) / (wa + wb)`` with ``wa, wb`` the squared distances to ``a`` and ``b``; the
    double-precision gradient carries rounding-like noise, the extended one does not.
    """

    d = 2

    def __init__(self, a, b, lift: float, noise: float, seed: int):
        self.a, self.b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        self.lift, self.noise = lift, noise
        self.rng = np.random.default_rng(seed)

    def _f(self, u):
        da, db = u - self.a, u - self.b
        wa, wb = float(da @ da), float(db @ db)
        return wa * (wb + self.lift) / (wa + wb + 1e-300)

    def gradient_extended(self, u):
        h = 1e-6
        return np.array([(self._f(u + h * e) - self._f(u - h * e)) / (2 * h) for e in np.eye(2)])

    def __call__(self, u):
        u = np.asarray(u, dtype=float)
        return (self._f(u) + self.noise * self.rng.standard_normal(),
                self.gradient_extended(u) * (1.0 + self.noise * self.rng.standard_normal(2)))


def test_a_tie_within_rounding_goes_to_the_smoother_optimum_whatever_the_noise():
    starts = np.array([[-2.2, -1.1], [-0.4, 0.6], [-1.9, -0.8], [-0.6, 0.4]])
    picks = {tuple(np.round(optimal_log10_theta(_DoubleWell([-0.5, 0.5], [-2.0, -1.0], 0.0, 1e-13, s), starts,
                                                (1e-6, 20.0)), 3))
             for s in range(4)}
    assert picks == {(-2.0, -1.0)}  # the minima tie: the smaller sum of log10 theta (smoother surface) wins


def test_a_real_difference_in_likelihood_wins_over_smoothness():
    starts = np.array([[-2.2, -1.1], [-0.4, 0.6]])
    well = _DoubleWell([-0.5, 0.5], [-2.0, -1.0], 1e-3, 0.0, 0)  # the smoother minimum is measurably worse
    np.testing.assert_allclose(optimal_log10_theta(well, starts, (1e-6, 20.0)), [-0.5, 0.5], atol=1e-4)


def test_the_starts_are_seeded_and_inside_the_bounds():
    a = multistart_points(3, 5, None, (1e-6, 20.0), 7)
    b = multistart_points(3, 5, None, (1e-6, 20.0), 7)
    assert np.array_equal(a, b) and a.shape == (6, 3)
    assert np.all(a >= -6.0) and np.all(a <= np.log10(20.0))
    np.testing.assert_array_equal(a[0], np.log10(0.01))
