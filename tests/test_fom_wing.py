"""The AGARD 445.6-like wing reference model (seed ch. 4-5): geometry and modes, the
quasi-steady and linear limits, memory that depends on Mach, regimes without a
singularity at Mach 1, nonlinear loads, and the plugin interface."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from aerorom_service.offline.builder import settled_length
from aerorom_service.campaign.runner import RunSpec, execute
from aerorom_service.fom import MODELS, create_model
from aerorom_service.fom.wing import AgardWing, zero_lift_drag
from aerorom_service.options import OptionError

BOX = np.array([50.0, 35.0, 30.0])  # seed tables 4.6 / 5.1 amplitude ranges


def step(n: int, mode: int, amp: float = 1.0) -> np.ndarray:
    q = np.zeros((n, 3))
    q[:, mode] = amp
    return q


def step_response(wing: AgardWing, mach: float, mode: int, amp: float = 1.0, n: int | None = None) -> np.ndarray:
    n = n or wing.settle_steps({"mach": mach})
    return wing.simulate({"mach": mach}, step(n, mode, amp)) - wing.steady({"mach": mach}, np.zeros(3))


# -- registry, geometry, modes -------------------------------------------------------
def test_registered_and_described(wing):
    assert MODELS["agard-wing"] is AgardWing
    model = create_model({"model": "agard-wing", "n_strips": 22})
    info = model.info
    assert info.conditions == ("mach",) and info.modes == ("q1", "q2", "q3")
    assert info.outputs == ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3") and info.dt == 1e-3
    assert "reference model" in info.name and "not CFD" in info.name


def test_agard_planform(wing):
    o = wing.options
    assert o["semi_span"] ** 2 / wing.area == pytest.approx(1.65, abs=0.01)  # AGARD 445.6 aspect ratio (semi-span)
    assert wing.area == pytest.approx(0.5 * 0.762 * 0.559 * 1.66)
    assert wing.c_ref == pytest.approx((2 / 3) * 0.559 * (1 + 0.66 + 0.66**2) / 1.66)
    # quarter-chord line swept 45 deg, leading edge ~46.7 deg
    qc = wing.x_qc
    assert math.degrees(math.atan((qc[-1] - qc[0]) / (wing.y[-1] - wing.y[0]))) == pytest.approx(45.0)
    le = math.degrees(math.atan((wing._x_le(0.762) - wing._x_le(0.0)) / 0.762))
    assert le == pytest.approx(46.7, abs=0.1)
    # Schrenk loading integrates to the planform: the rigid wing's CL is a(M) alpha
    assert float(wing.schrenk @ wing.weight) == pytest.approx(1.0, abs=1e-3)


def test_mode_shapes_normalized_and_signed(wing):
    b = wing.options["semi_span"]
    eta = np.linspace(0, 1, 101)
    frac = np.linspace(0, 1, 51)
    y = np.repeat(eta * b, frac.size)
    x = (wing._x_le(eta * b)[:, None] + wing._chord(eta * b)[:, None] * frac[None, :]).ravel()
    phi, _ = wing.mode_shapes(x, y)
    assert np.max(np.abs(phi), axis=1) == pytest.approx(np.ones(3), abs=2e-3)
    # bending clamped at the root ahead of the elastic axis; torsion zero on the elastic axis
    root_le, _ = wing.mode_shapes(np.array([0.0]), np.array([0.0]))
    assert root_le[[0, 2], 0] == pytest.approx([0.0, 0.0])
    ea = wing._x_le(wing.y) + wing.options["elastic_axis"] * wing.chord
    tors, _ = wing.mode_shapes(ea, wing.y)
    assert np.abs(tors[1]).max() < 1e-12
    # signs: q1 bends the tip up (a swept-back wing washes out: less lift), q2 twists nose-up
    tip, _ = wing.mode_shapes(np.array([wing._x_le(b) + 0.4 * wing._chord(b)]), np.array([b]))
    assert tip[0, 0] > 0 and tip[2, 0] > 0
    y0 = wing.steady({"mach": 0.7}, np.zeros(3))
    assert wing.steady({"mach": 0.7}, [1.0, 0, 0])[0] < y0[0] < wing.steady({"mach": 0.7}, [0, 1.0, 0])[0]
    # unit steps are small (~0.1% of the span); the table 5.1 box reaches about 10 degrees
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T * BOX
    alpha = np.degrees(np.abs((corners @ wing.S) @ wing.G.T)).max()
    assert 5.0 < alpha < 15.0


# -- quasi-steady limit ---------------------------------------------------------------
@pytest.mark.parametrize("mach", [0.3, 0.9, 1.0, 1.05, 1.7, 3.0])
def test_held_state_settles_on_steady_loads(wing, mach):
    d = np.array([50.0, -35.0, 30.0])  # large: the nonlinear curves, not their slopes
    n = wing.settle_steps({"mach": mach})
    y = wing.simulate({"mach": mach}, np.tile(d, (n, 1)))
    ys = wing.steady({"mach": mach}, d)
    assert np.abs(y[-1] - ys).max() <= 1e-9 * np.abs(ys).max()
    # ramp and hold (seed fig. 2.8) through the runner gives the same numbers
    ramp = execute(wing, RunSpec("steady", conditions=(("mach", mach),), q=tuple(d), method="ramp", ramp_steps=100))
    assert ramp == pytest.approx(ys, rel=1e-8, abs=1e-12)


def test_slow_inputs_follow_the_steady_curves(wing):
    """Inputs far slower than the memory: the run tracks the steady loads at the instantaneous state."""
    mach, N = 0.5, 8000
    t = (np.arange(N) + 1) * wing.options["dt"]
    q = BOX[None, :] * np.sin(2 * math.pi * 0.125 * t)[:, None] * np.array([1.0, -1.0, 1.0])
    y = wing.simulate({"mach": mach}, q)
    ys = np.array([wing.steady({"mach": mach}, row) for row in q[::50]])
    err = np.abs(y[::50] - ys).max(axis=0) / np.ptp(ys, axis=0)
    assert err[[0, 1, 2]].max() < 0.02  # phase lag ~ omega tau ~ 0.8 rad/s * 20 ms


# -- linear limit ---------------------------------------------------------------------
def test_tiny_amplitudes_are_the_convolution_of_step_responses(wing):
    """Small inputs: the model is LTI, so the discrete Duhamel sum of its own steps reproduces it (method.md sec. 1)."""
    mach, N, eps = 0.9, 400, 1e-4
    y0 = wing.steady({"mach": mach}, np.zeros(3))
    H = [(wing.simulate({"mach": mach}, step(N, i, eps)) - y0) / eps for i in range(3)]
    t = (np.arange(N) + 1) * wing.options["dt"]
    u = eps * np.column_stack([np.sin(60 * t), np.sin(240 * t + 1), np.sin(300 * t + 2)]) * BOX
    y = wing.simulate({"mach": mach}, u) - y0
    du = np.diff(u, axis=0, prepend=0.0)
    conv = sum(np.stack([np.convolve(du[:, i], H[i][:, k])[:N] for k in range(6)], axis=1) for i in range(3))
    lin = [0, 2, 3, 4, 5]  # cl, cm, gaf: linear to first order (cd is second order)
    assert np.abs(conv[:, lin] - y[:, lin]).max() <= 1e-6 * np.abs(y[:, lin]).max()


def test_linear_limit_gives_fc_one(wing):
    """y_nonlin equals the sign-aware y_lin of the settled unit steps to first order; f_c -> 1 linearly."""
    mach, delta = 1.05, 100.0
    y0 = wing.steady({"mach": mach}, np.zeros(3))
    plus = np.array([step_response(wing, mach, i, 1.0)[-1] for i in range(3)])
    minus = np.array([step_response(wing, mach, i, -1.0)[-1] for i in range(3)])
    dev = []
    for eps in (1e-2, 1e-3):
        d = eps * np.array([1.0, -0.7, 0.6])
        y_nl = wing.steady({"mach": mach}, d) - y0
        y_lin = np.maximum(d, 0) @ plus + np.maximum(-d, 0) @ minus
        lin = [0, 2, 3, 4, 5]
        assert np.abs(y_nl[lin] - y_lin[lin]).max() <= 1e-3 * np.abs(y_lin[lin]).max()
        fc = (y_nl + delta) / (y_lin + delta)  # eq. 2.10
        dev.append(np.abs(fc - 1.0))
    assert dev[1].max() < 1e-9
    assert np.all(dev[1] <= 0.2 * dev[0] + 1e-15)  # vanishes at least linearly with the amplitude


# -- memory ---------------------------------------------------------------------------
def test_memory_visible_and_longer_subsonic(wing):
    machs = [0.3, 0.5, 0.7, 0.9, 1.0, 1.1, 1.5, 2.0, 3.0]
    lengths, t95 = [], []
    for M in machs:
        H = step_response(wing, M, 1)  # torsion: lift and moment
        lengths.append(settled_length(H, 1e-10))
        r = np.abs(H[:, 0] / H[-1, 0] - 1.0)
        t95.append(int(np.flatnonzero(r > 0.05)[-1]) + 2)
        assert lengths[-1] <= wing.settle_steps({"mach": M})  # the hint is long enough
    assert lengths[0] > 300 and lengths[3] > 150 and lengths[-1] < 30
    assert all(a >= b for a, b in zip(lengths, lengths[1:]))  # memory shortens with Mach
    assert t95[0] > 20 and t95[3] > 10 and t95[-1] <= 4
    # the step instant carries the piston impulse of the grid velocity; the circulation builds up after it
    H = step_response(wing, 0.9, 1)
    assert abs(H[0, 0]) > abs(H[-1, 0]) and abs(H[10, 0] - H[-1, 0]) > 0.02 * abs(H[-1, 0])


def test_memory_scale_stretches_the_memory(wing):
    slow = AgardWing({"memory_scale": 2.0})
    assert slow.settle_steps({"mach": 0.9}) > 1.8 * wing.settle_steps({"mach": 0.9})
    assert slow.steady({"mach": 0.9}, BOX) == pytest.approx(wing.steady({"mach": 0.9}, BOX))


# -- Mach regimes ---------------------------------------------------------------------
def test_no_singularity_at_mach_one(wing):
    mach = np.round(np.linspace(0.3, 3.0, 2701), 6)
    assert 1.0 in mach
    a = wing.lift_slope(mach)
    assert np.all(np.isfinite(a)) and np.all(a > 1.0) and np.all(a < 4.0)
    assert 0.95 <= mach[np.argmax(a)] <= 1.05
    tau = wing.time_constants(mach)
    assert np.all(np.isfinite(tau)) and np.all(tau > 0)
    d = np.array([20.0, 15.0, -10.0])
    y = np.array([wing.steady({"mach": M}, d) for M in mach[::10]])
    assert np.all(np.isfinite(y))
    # smooth in Mach: second differences on a 0.01 grid stay small against the range
    assert (np.abs(np.diff(y, 2, axis=0)).max(axis=0) < 0.05 * np.ptp(y, axis=0)).all()
    run = wing.simulate({"mach": 1.0}, step(300, 1, 10.0))
    assert np.all(np.isfinite(run))


def test_drag_rise_and_regimes(wing):
    cd0 = zero_lift_drag(np.array([0.3, 0.8, 0.9, 1.0, 1.05, 3.0]), 0.04)
    assert cd0[0] == pytest.approx(0.005, abs=1e-6) and cd0[1] < 0.0052
    assert cd0[3] > 3 * cd0[1] and cd0[2] < cd0[3] < cd0[4] and cd0[5] < cd0[4]
    mach = np.linspace(0.8, 1.3, 501)
    assert 1.0 <= mach[np.argmax(zero_lift_drag(mach, 0.04))] <= 1.1
    # supersonic lift slope near linear theory, the aerodynamic centre moves aft through Mach 1
    assert float(wing.lift_slope(3.0)) == pytest.approx(4 / math.sqrt(8), rel=0.2)
    y0 = {M: wing.steady({"mach": M}, np.zeros(3)) for M in (0.5, 2.0)}
    dsub = wing.steady({"mach": 0.5}, [0, 5.0, 0]) - y0[0.5]
    dsup = wing.steady({"mach": 2.0}, [0, 5.0, 0]) - y0[2.0]
    assert dsup[2] / dsup[0] < dsub[2] / dsub[0]  # more nose-down moment per lift


def test_mach_changing_within_a_run(wing):
    N = 600
    t = (np.arange(N) + 1) * 1e-3
    q = BOX * np.sin(np.outer(t, [60.0, 240.0, 300.0])) * 0.5
    const = wing.simulate({"mach": 0.9}, q)
    assert wing.simulate({"mach": np.full(N, 0.9)}, q) == pytest.approx(const, rel=1e-12, abs=1e-15)
    climb = wing.simulate({"mach": np.linspace(0.3, 3.0, N)}, q)
    assert np.all(np.isfinite(climb))
    # undeformed: a Mach change alone moves no lift, moment or generalized force
    rest = wing.simulate({"mach": np.linspace(0.3, 3.0, N)}, np.zeros((N, 3)))
    assert np.abs(rest[:, [0, 2, 3, 4, 5]]).max() == 0.0
    assert rest[:, 1] == pytest.approx(zero_lift_drag(np.linspace(0.3, 3.0, N), 0.04))


# -- nonlinear loads ------------------------------------------------------------------
def test_lift_saturates_and_drag_grows_nonlinearly(wing):
    M = 0.9
    y0 = wing.steady({"mach": M}, np.zeros(3))
    one = wing.steady({"mach": M}, [0, 1.0, 0]) - y0
    big = wing.steady({"mach": M}, [0, 35.0, 0]) - y0
    assert 0.85 < big[0] / (35 * one[0]) < 0.97  # lift saturation
    assert big[1] > 25 * 35 * one[1]  # drag ~ cl^2 (+ stall drag): ~35x the linear superposition
    small = [wing.steady({"mach": M}, [0, a, 0])[1] - y0[1] for a in (1.0, 2.0)]
    assert small[1] / small[0] == pytest.approx(4.0, rel=0.01)
    # symmetric section: q -> -q flips lift, moment and forces, keeps drag
    d = np.array([30.0, -20.0, 15.0])
    p, m = wing.steady({"mach": M}, d), wing.steady({"mach": M}, -d)
    assert m[[0, 2, 3, 4, 5]] == pytest.approx(-p[[0, 2, 3, 4, 5]], rel=1e-12)
    assert m[1] == pytest.approx(p[1], rel=1e-12)


# -- interface ------------------------------------------------------------------------
def test_runner_step_and_cost(wing):
    h = execute(wing, RunSpec("step", conditions=(("mach", 0.9),), mode=2, sign=-1.0, n_steps=50))
    assert h.shape == (50, 6)
    q = np.random.default_rng(0).uniform(-1, 1, (2500, 3)) * BOX
    wing.simulate({"mach": 0.9}, q)
    t0 = time.perf_counter()
    wing.simulate({"mach": np.linspace(0.3, 3.0, 2500)}, q)
    assert time.perf_counter() - t0 < 1.0  # ~30 ms on an idle machine


def test_bad_inputs_are_refused(wing):
    with pytest.raises(ValueError, match="shape"):
        wing.simulate({"mach": 0.9}, np.zeros((5, 2)))
    with pytest.raises(ValueError, match="finite"):
        wing.steady({"mach": 0.9}, [np.nan, 0, 0])
    with pytest.raises(ValueError, match="Mach"):
        wing.steady({"mach": 0.05}, np.zeros(3))
    with pytest.raises(ValueError, match="'mach'"):
        wing.steady({"altitude": 1.0}, np.zeros(3))
    with pytest.raises(OptionError, match="mode_amplitude"):
        AgardWing({"mode_amplitude": [1e-3, 1e-3]})
    with pytest.raises(OptionError, match="unknown"):
        AgardWing({"strips": 10})
