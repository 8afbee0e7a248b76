"""The Riccati circuit FOM of seed appendix D (eq. D.1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerorom_service.fom import create_model
from aerorom_service.fom.riccati import (
    MAX_SETTLE_STEPS,
    NoSteadyState,
    RiccatiCircuit,
    riccati_exact,
    t95_steps,
)
from aerorom_service.options import OptionError

inputs = st.lists(st.floats(-20.0, 20.0), min_size=1, max_size=60).map(np.array)


@pytest.fixture(scope="module")
def circuit():
    return RiccatiCircuit()


@pytest.fixture(scope="module")
def linear():
    return RiccatiCircuit({"eps": 0.0, "alpha": 0.7})


def run(model, x):
    return model.simulate({}, np.asarray(x, dtype=float)[:, None])[:, 0]


def test_info(circuit):
    info = circuit.info
    assert (info.conditions, info.modes, info.outputs, info.dt) == ((), ("x",), ("y",), 0.01)
    assert isinstance(create_model({"model": "riccati", "alpha": 2.0}), RiccatiCircuit)


# -- linear case: exactly a discrete LTI system ----------------------------------------
@settings(max_examples=40, deadline=None)
@given(data=st.data())
def test_linear_case_superposes(linear, data):
    x1 = data.draw(inputs)
    x2 = data.draw(st.lists(st.floats(-20.0, 20.0), min_size=len(x1), max_size=len(x1)).map(np.array))
    a, b = data.draw(st.floats(-3, 3)), data.draw(st.floats(-3, 3))
    y = run(linear, a * x1 + b * x2)
    expected = a * run(linear, x1) + b * run(linear, x2)
    scale = max(np.max(np.abs(expected)), 1e-300)
    assert np.max(np.abs(y - expected)) <= 1e-12 * scale + 1e-300


@settings(max_examples=20, deadline=None)
@given(x=inputs, delay=st.integers(1, 30), eps=st.sampled_from([0.0, 0.01]))
def test_time_invariant(x, delay, eps):
    # from rest, a zero input keeps the circuit at rest, so a delayed input gives the delayed output
    model = RiccatiCircuit({"eps": eps})
    y = run(model, x)
    y_late = run(model, np.concatenate([np.zeros(delay), x]))
    np.testing.assert_array_equal(y_late[:delay], 0.0)
    np.testing.assert_allclose(y_late[delay:], y, rtol=1e-13, atol=1e-300)


@settings(max_examples=20, deadline=None)
@given(x=inputs)
def test_linear_case_equals_step_response_convolution(linear, x):
    """method.md sec. 1: y[n] = sum_k (x[k] - x[k-1]) H[n-k], x[-1] = 0, to rounding."""
    H = run(linear, np.ones(len(x)))
    dx = np.diff(x, prepend=0.0)
    y_conv = np.array([np.dot(dx[: n + 1], H[n::-1]) for n in range(len(x))])
    y = run(linear, x)
    assert np.max(np.abs(y - y_conv)) <= 1e-12 * max(np.max(np.abs(x)) / 0.7, 1e-300)


# -- steady state -----------------------------------------------------------------------
@pytest.mark.parametrize("amp", [1.0, -1.0, 25.0, -20.0])
def test_settled_step_response_equals_steady(circuit, amp):
    # settle_steps() covers the unit steps; a bigger step settles at its own rate D = sqrt(1 + 0.04 amp)
    n = max(circuit.settle_steps(), math.ceil(math.log(1e10) / (math.sqrt(1.0 + 0.04 * amp) * 0.01)))
    y = run(circuit, np.full(n, amp))
    y_inf = circuit.steady({}, np.array([amp]))[0]
    assert y_inf == pytest.approx((-1.0 + math.sqrt(1.0 + 0.04 * amp)) / 0.02, rel=1e-12)
    assert y[-1] == pytest.approx(y_inf, rel=10 * circuit.options["settle_tol"])


def test_steady_linear_and_negative_eps():
    assert RiccatiCircuit({"eps": 0.0, "alpha": 0.5}).steady(None, [2.0])[0] == pytest.approx(4.0, rel=1e-15)
    # eps < 0: the root reached from rest is the smaller one, still stable
    neg = RiccatiCircuit({"eps": -0.01})
    y_inf = neg.steady({}, [1.0])[0]
    assert y_inf == pytest.approx((1 - math.sqrt(0.96)) / 0.02, rel=1e-12)
    assert run(neg, np.ones(neg.settle_steps()))[-1] == pytest.approx(y_inf, rel=1e-8)


def test_no_steady_state_raises(circuit):
    # eps y^2 + alpha y - x = 0 has no real root for x < -alpha^2 / (4 eps) = -25
    with pytest.raises(NoSteadyState, match="runs away"):
        circuit.steady({}, [-30.0])
    with pytest.raises(NoSteadyState, match="ran away"):
        run(circuit, np.full(5000, -30.0))
    with pytest.raises(NoSteadyState, match="basin"):
        RiccatiCircuit({"alpha": -1.0, "eps": 0.0}).steady({}, [1.0])
    assert circuit.steady({}, [0.0])[0] == 0.0


def test_settle_steps(circuit):
    rate = math.sqrt(1.0 - 4 * 0.01)  # the slower of the two unit steps, x = -1
    assert circuit.settle_steps() == math.ceil(math.log(1e9) / (rate * 0.01)) + 1
    assert RiccatiCircuit({"alpha": 1e-4, "eps": 0.0}).settle_steps() == MAX_SETTLE_STEPS
    assert RiccatiCircuit({"alpha": 0.1, "eps": 0.01}).settle_steps() == MAX_SETTLE_STEPS  # x = -1 runs away


# -- accuracy of the RK4 substeps ---------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(y0=st.floats(-5.0, 5.0), x=st.floats(-20.0, 30.0), alpha=st.floats(0.1, 3.0))
def test_rk4_interval_matches_closed_form(y0, x, alpha):
    eps, dt = 0.01, 0.01
    model = RiccatiCircuit({"alpha": alpha, "eps": eps, "dt": dt})
    y = model.integrate(np.full(50, x), y0=y0)
    for n in (0, 9, 49):
        assert y[n] == pytest.approx(riccati_exact(y0, x, alpha, eps, (n + 1) * dt), abs=1e-8, rel=1e-8)


def test_closed_form_branches():
    # each branch solves the ODE: check y' + alpha y + eps y^2 = x by central differences
    for alpha, eps, x in [(1.0, 0.01, 1.0), (1.0, 0.01, -25.0), (1.0, 0.01, -40.0), (0.5, 0.0, 2.0), (0.0, 0.0, 1.0)]:
        t, h = 0.3, 1e-5
        dy = (riccati_exact(0.2, x, alpha, eps, t + h) - riccati_exact(0.2, x, alpha, eps, t - h)) / (2 * h)
        y = riccati_exact(0.2, x, alpha, eps, t)
        assert dy + alpha * y + eps * y * y == pytest.approx(x, abs=1e-6)
        assert riccati_exact(0.2, x, alpha, eps, 0.0) == pytest.approx(0.2, abs=1e-12)
    # runaway under the tan branch is integrated accurately while it lasts
    model = RiccatiCircuit()
    y = model.integrate(np.full(20, -40.0))
    assert y[-1] == pytest.approx(riccati_exact(0.0, -40.0, 1.0, 0.01, 0.2), rel=1e-9)


def test_batch_integration_equals_single_runs(circuit):
    rng = np.random.default_rng(0)
    x = rng.uniform(-10, 25, size=(80, 4))
    yb = circuit.integrate(x)
    for b in range(4):
        np.testing.assert_allclose(yb[:, b], circuit.integrate(x[:, b]), rtol=1e-14, atol=1e-300)


def test_seed_appendix_d_input_runs(circuit):
    t = np.arange(1, 2001) * circuit.options["dt"]
    y = run(circuit, 25.0 * (1.0 - np.cos(2 * np.pi * 0.1 * t)))
    assert np.all(np.isfinite(y)) and 0.0 <= y.min() and y.max() < 50.0


# -- memory length ------------------------------------------------------------------------
def test_t95_grows_as_alpha_decreases():
    t95 = [t95_steps(alpha, 0.01, 0.01) for alpha in (2.0, 1.0, 0.5, 0.25)]
    assert all(a < b for a, b in zip(t95, t95[1:]))


@pytest.mark.parametrize("alpha", [2.0, 1.0, 0.5])
def test_t95_linear_case_is_ln20_over_alpha(alpha):
    # y = (x/alpha)(1 - exp(-alpha t)) reaches 95% at t = ln 20 / alpha
    assert t95_steps(alpha, 0.0, 0.01) == math.ceil(math.log(20.0) / (alpha * 0.01))
    model = RiccatiCircuit({"alpha": alpha, "eps": 0.0})
    assert model.t95_steps(-3.0) == model.t95_steps()


# -- bad inputs -----------------------------------------------------------------------
@pytest.mark.parametrize(
    "settings_, match",
    [({"dt": 0.0}, "> 0"), ({"substeps": 0}, ">= 1"), ({"settle_tol": 2.0}, r"\(0, 1\)"), ({"beta": 1.0}, "unknown")],
)
def test_bad_options(settings_, match):
    with pytest.raises(OptionError, match=match):
        RiccatiCircuit(settings_)


def test_bad_inputs(circuit):
    with pytest.raises(ValueError, match=r"shape \(N, 1\)"):
        circuit.simulate({}, np.zeros((5, 2)))
    with pytest.raises(ValueError, match=r"shape \(N, 1\)"):
        circuit.simulate({}, np.zeros(5))
    with pytest.raises(ValueError, match="no conditions"):
        circuit.simulate({"mach": np.ones(5)}, np.zeros((5, 1)))
    with pytest.raises(ValueError, match="finite"):
        circuit.simulate({}, np.full((5, 1), np.nan))
    with pytest.raises(ValueError, match=r"shape \(1,\)"):
        circuit.steady({}, [1.0, 2.0])
