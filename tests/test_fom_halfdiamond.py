"""The half-diamond piston-theory FOM (seed ch. 3), the standard atmosphere,
and the FOM registry."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import aerorom_service.fom as fom
from aerorom_service.fom import FullOrderModel, ModelInfo, create_model, register_model
from aerorom_service.fom.atmosphere import standard_atmosphere
from aerorom_service.fom.halfdiamond import HalfDiamondPiston, piston_gauge_pressure
from aerorom_service.options import OptionError

M8 = {"mach": 8.0}
SINE = {"mode_shapes": "sine"}


@pytest.fixture(scope="module")
def full():
    return HalfDiamondPiston()


@pytest.fixture(scope="module")
def third():
    return HalfDiamondPiston({"theory": "third-order"})


def step(n, mode=0, amp=1.0, m=3):
    q = np.zeros((n, m))
    q[:, mode] = amp
    return q


def exact_q0(model: HalfDiamondPiston, mach: float) -> np.ndarray:
    """cl, cd, cm of the undeformed half-diamond, exact for piecewise-constant pressures.

    Lower surface: slope -2t (front, pressure p_f at v/a = +2tM) and +2t (rear, p_r at -2tM).
    """
    o = model.options
    t, xr, g = o["thickness"], o["x_ref"], o["gamma"]
    p_f, p_r = piston_gauge_pressure(np.array([2 * t * mach, -2 * t * mach]), model.p_inf, g, o["theory"])
    q_inf = 0.5 * g * model.p_inf * mach**2
    cl = 0.5 * (p_f + p_r) / q_inf
    cd = t * (p_f - p_r) / q_inf
    cm = (-p_f * (1 / 8 - xr / 2) - p_r * (3 / 8 - xr / 2) + 0.5 * t**2 * (p_r - p_f)) / q_inf
    return np.array([cl, cd, cm])


# -- standard atmosphere ------------------------------------------------------------
def test_atmosphere_sea_level_and_layer_bases():
    T, p, rho, a = standard_atmosphere(0.0)
    assert (T, p) == pytest.approx((288.15, 101325.0))
    assert rho == pytest.approx(1.225, rel=1e-5)
    assert a == pytest.approx(340.294, rel=1e-5)
    # US76 table, geopotential layer bases
    for H, T_ref, p_ref in [(11000, 216.65, 22632.06), (20000, 216.65, 5474.889), (32000, 228.65, 868.0187),
                            (47000, 270.65, 110.9063)]:
        T, p, _, _ = standard_atmosphere(H, geopotential=True)
        assert T == pytest.approx(T_ref, abs=1e-9)
        assert p == pytest.approx(p_ref, rel=2e-5)


def test_atmosphere_at_27km():
    # geopotential 27 km: the brief's check values
    T, p, _, _ = standard_atmosphere(27000.0, geopotential=True)
    assert T == pytest.approx(223.65, abs=1e-9) and p == pytest.approx(1847.45, rel=1e-4)
    # geometric 27 km (the default, and the model's 'altitude'): US76 table 223.544 K, 1880.0 Pa
    T, p, rho, a = standard_atmosphere(27000.0)
    assert T == pytest.approx(223.544, abs=0.01) and p == pytest.approx(1880.0, rel=1e-3)
    assert rho == pytest.approx(p / (287.05287 * T)) and a == pytest.approx(math.sqrt(1.4 * 287.05287 * T))


def test_atmosphere_vectorized_and_range_checked():
    T, p, _, _ = standard_atmosphere(np.array([0.0, 27000.0, 60000.0]))
    assert T.shape == (3,) and np.all(np.diff(p) < 0)
    with pytest.raises(ValueError, match="within"):
        standard_atmosphere(90000.0)
    with pytest.raises(ValueError, match="finite"):
        standard_atmosphere(float("nan"))


# -- info and options ---------------------------------------------------------------
def test_info_and_freestream(full):
    info = full.info
    assert isinstance(info, ModelInfo)
    assert info.name == "hypersonic half-diamond airfoil, piston theory"
    assert info.conditions == ("mach",)
    assert info.modes == ("q1", "q2", "q3")
    assert info.outputs == ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")
    assert info.dt == 2e-5
    assert full.settle_steps(M8) == 50
    assert full.p_inf == pytest.approx(1880.0, rel=1e-3)
    assert full.provenance()["settings"]["theory"] == "full"


@pytest.mark.parametrize(
    "settings_, match",
    [
        ({"n_panels": 201}, "even"),
        ({"n_panels": 0}, "even"),
        ({"theory": "second-order"}, "one of"),
        ({"chord": -1.0}, "> 0"),
        ({"gamma": 1.0}, "> 1"),
        ({"altitude": 1e6}, "86000"),
        ({"wingspan": 3.0}, "unknown option 'wingspan'"),
        ({"n_panels": 200.0}, "must be int"),
    ],
)
def test_bad_options_are_rejected(settings_, match):
    with pytest.raises(OptionError, match=match):
        HalfDiamondPiston(settings_)


@pytest.mark.parametrize(
    "conditions, q, match",
    [
        (M8, np.zeros((5, 2)), r"shape \(N, 3\)"),
        (M8, np.zeros(3), r"shape \(N, 3\)"),
        ({"mach": np.full(4, 8.0)}, np.zeros((5, 3)), r"shape \(5,\)"),
        ({}, np.zeros((5, 3)), "exactly the key 'mach'"),
        ({"mach": 8.0, "alpha": 0.0}, np.zeros((5, 3)), "exactly the key 'mach'"),
        ({"mach": 0.8}, np.zeros((5, 3)), "> 1"),
        ({"mach": float("nan")}, np.zeros((5, 3)), "finite"),
        (M8, np.full((5, 3), np.nan), "finite"),
    ],
)
def test_bad_inputs_give_clear_errors(full, conditions, q, match):
    with pytest.raises(ValueError, match=match):
        full.simulate(conditions, q)


def test_bad_steady_inputs(full):
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        full.steady(M8, np.zeros((1, 3)))
    with pytest.raises(ValueError, match="one Mach number"):
        full.steady({"mach": [8.0, 7.0]}, np.zeros(3))


# -- physics ------------------------------------------------------------------------
@pytest.mark.parametrize("theory", ["full", "third-order"])
def test_flat_plate_undeformed_has_no_loads(theory):
    plate = HalfDiamondPiston({"thickness": 0.0, "theory": theory})
    np.testing.assert_array_equal(plate.steady(M8, np.zeros(3)), np.zeros(6))
    np.testing.assert_array_equal(plate.simulate({"mach": np.linspace(2, 9, 7)}, np.zeros((7, 3))), 0.0)


@pytest.mark.parametrize("theory", ["full", "third-order"])
@pytest.mark.parametrize("mach", [3.0, 8.0])
def test_undeformed_half_diamond_matches_closed_form(theory, mach):
    model = HalfDiamondPiston({"theory": theory})
    np.testing.assert_allclose(model.steady({"mach": mach}, np.zeros(3))[:3], exact_q0(model, mach), rtol=1e-10)


def test_third_order_undeformed_drag_and_lift_in_closed_form(third):
    # eq. 3.3 at v/a = +-2tM: the quadratic term cancels in cd, linear and cubic cancel in cl
    t, g, M = 0.025, 1.4, 8.0
    cl, cd, _ = third.steady(M8, np.zeros(3))[:3]
    assert cd == pytest.approx(8 * t**2 / M * (1 + (g + 1) * t**2 * M**2 / 3), rel=1e-12)
    assert cl == pytest.approx(2 * (g + 1) * t**2, rel=1e-12)


def test_undeformed_loads_tend_to_first_order_piston_theory():
    """First order (dp = gamma p_inf v/a): cd = (2/M) * chord-mean of the squared lower-surface
    slope = 8 t^2 / M, cm = t / M; lift first appears at second order, cl = 2 (gamma+1) t^2, which
    also shifts cm by -2 (gamma+1) t^2 (1/2 - x_ref)."""
    g, M, xr = 1.4, 8.0, 0.25
    for t, tol in [(0.025, 0.05), (0.001, 2e-3)]:
        cl, cd, cm = HalfDiamondPiston({"thickness": t}).steady(M8, np.zeros(3))[:3]
        assert cd == pytest.approx(8 * t**2 / M, rel=tol)
        assert cl == pytest.approx(2 * (g + 1) * t**2, rel=tol)
        assert cm == pytest.approx(t / M - 2 * (g + 1) * t**2 * (0.5 - xr), rel=tol)
    cm_thin = HalfDiamondPiston({"thickness": 1e-5}).steady(M8, np.zeros(3))[2]
    assert cm_thin == pytest.approx(1e-5 / M, rel=1e-4)


def test_first_order_modal_loads_on_a_flat_plate():
    """Small amplitude, no thickness: dp = gamma p_inf v/a on each surface (first-order piston theory)."""
    h, M, c, dt = 1e-7, 8.0, 1.6, 2e-5
    plate = HalfDiamondPiston({"thickness": 0.0, "mode_amplitude": h, "mode_shapes": "sine"})
    q0 = plate.a_inf * M  # U
    for k in (1, 2, 3):
        odd = (1 - (-1) ** k) / (k * math.pi)  # int phi_k dx / c
        cl, cd, cm, *gaf = plate.steady(M8, np.eye(3)[k - 1])
        assert abs(cl) < 1e-9  # int phi_k' dx = 0: the sine modes carry no mean incidence
        assert cm == pytest.approx(-4 * h * odd / (M * c), rel=1e-4)
        assert cd == pytest.approx(2 * h**2 * (k * math.pi / c) ** 2 / M, rel=1e-4)  # 2/M * 2 * mean(w'^2)
        for j in (1, 2, 3):
            # -(4 h / (M c)) int phi_k' phi_j dx / c with int cos(k pi x/c) sin(j pi x/c) = c (1 - (-1)^(j+k)) j / (pi (j^2 - k^2))
            integral = 0.0 if j == k else (1 - (-1) ** (j + k)) * j / (math.pi * (j * j - k * k))
            expected = -4 * h * (k * math.pi / c) * integral / M
            assert gaf[j - 1] == pytest.approx(expected, rel=1e-3, abs=1e-12)
        # the step instant adds the grid-velocity impulse (eq. 2.18): dcl = -4 h/(dt a M^2) int phi_k dx / c
        H = plate.simulate(M8, step(3, k - 1))
        assert H[0, 0] - H[1, 0] == pytest.approx(-4 * h * odd / (dt * plate.a_inf * M**2), rel=1e-4, abs=1e-12)
        assert q0 > 0


@settings(max_examples=25, deadline=None)
@given(
    q=st.lists(st.floats(-80, 80), min_size=3, max_size=3),
    mach=st.floats(1.5, 12.0),
    theory=st.sampled_from(["full", "third-order"]),
)
def test_flat_plate_is_mirror_symmetric(q, mach, theory):
    """Up-down mirror (q -> -q on a flat plate): cl, cm, gaf change sign, cd does not."""
    plate = HalfDiamondPiston({"thickness": 0.0, "theory": theory, "n_panels": 40})
    qs = np.array([np.zeros(3), q, np.array(q) / 2])
    y_pos = plate.simulate({"mach": mach}, qs)
    y_neg = plate.simulate({"mach": mach}, -qs)
    sign = np.array([-1, 1, -1, -1, -1, -1])
    np.testing.assert_allclose(y_neg, sign * y_pos, rtol=1e-12, atol=1e-15)


@settings(max_examples=25, deadline=None)
@given(q=st.lists(st.floats(-60, 60), min_size=3, max_size=3), mach=st.floats(4.0, 10.0))
def test_steady_equals_settled_rows_of_a_held_step(full, q, mach):
    n = full.settle_steps({"mach": mach})
    y = full.simulate({"mach": mach}, np.tile(q, (n, 1)))
    np.testing.assert_allclose(y[1:], np.tile(full.steady({"mach": mach}, np.array(q)), (n - 1, 1)), rtol=1e-12, atol=1e-15)


def test_step_response_has_the_velocity_impulse_at_the_step(full):
    for mode in range(3):
        H = full.simulate(M8, step(10, mode))
        assert np.all(H[0] != H[1])  # every output feels the impulse
        assert abs(H[0, 0] - H[1, 0]) > 1e-4
        np.testing.assert_allclose(H[1:], np.tile(H[1], (9, 1)), rtol=1e-13)  # then piston theory has no memory


def test_mach_may_vary_per_step(full):
    mach = np.linspace(5.0, 9.0, 6)
    q = np.tile([3.0, -2.0, 1.0], (6, 1))
    y = full.simulate({"mach": mach}, q)
    for n in range(1, 6):
        np.testing.assert_allclose(y[n], full.steady({"mach": mach[n]}, q[n]), rtol=1e-12)


def test_third_order_and_full_theory_agree_small_and_differ_large():
    thin = dict(thickness=0.002)
    thin = {**thin, **SINE}
    f, t = HalfDiamondPiston(thin), HalfDiamondPiston({**thin, "theory": "third-order"})
    q = np.array([1.0, 0.5, -0.3])
    np.testing.assert_allclose(t.steady(M8, q), f.steady(M8, q), rtol=2e-4)
    np.testing.assert_allclose(t.simulate(M8, np.tile(q, (3, 1))), f.simulate(M8, np.tile(q, (3, 1))), rtol=2e-4)
    f, t = HalfDiamondPiston(SINE), HalfDiamondPiston({**SINE, "theory": "third-order"})
    big = np.array([-200.0, 0.0, 0.0])
    cl_f, cl_t = f.steady(M8, big)[0], t.steady(M8, big)[0]
    assert abs(cl_f - cl_t) > 0.05 * abs(cl_f)


def test_gauge_pressure_series_agree_to_third_order():
    s = np.array([-1e-3, 1e-3, 0.02])
    full = piston_gauge_pressure(s, 1.0, 1.4, "full")
    third = piston_gauge_pressure(s, 1.0, 1.4, "third-order")
    assert np.all(np.abs(third - full) <= 0.1 * s**4)  # the 4th-order remainder is 0.07 s^4
    with pytest.raises(ValueError, match="'full' or 'third-order'"):
        piston_gauge_pressure(s, 1.0, 1.4, "newtonian")


@pytest.mark.parametrize("theory", ["full", "third-order"])
def test_drag_is_clearly_nonlinear_in_q1(theory):
    model = HalfDiamondPiston({"theory": theory})
    cd = {a: model.steady(M8, np.array([a, 0.0, 0.0]))[1] for a in (0.0, 1.0, 60.0)}
    big, linear = cd[60.0] - cd[0.0], 60 * (cd[1.0] - cd[0.0])
    assert abs(big - linear) > 0.3 * abs(linear)


@settings(max_examples=30, deadline=None)
@given(
    q=st.lists(st.floats(-1e4, 1e4), min_size=3, max_size=3),
    qdot_scale=st.floats(0.0, 1.0),
    mach=st.floats(1.01, 50.0),
    theory=st.sampled_from(["full", "third-order"]),
)
def test_absurd_inputs_never_give_nan(q, qdot_scale, mach, theory):
    model = HalfDiamondPiston({"theory": theory, "n_panels": 20})
    qs = np.array([np.array(q) * qdot_scale, q, q])
    assert np.all(np.isfinite(model.simulate({"mach": mach}, qs)))
    assert np.all(np.isfinite(model.steady({"mach": mach}, np.array(q))))


def test_vacuum_floor_of_full_theory():
    full = HalfDiamondPiston(SINE)
    # a strong upward q1 bends the rear upper surface away from the flow: vacuum there
    x, p_u, p_l = full.steady_pressures(8.0, np.array([2000.0, 0.0, 0.0]))
    assert x.shape == p_u.shape == p_l.shape == (200,)
    assert np.all(p_u >= 0.0) and np.all(p_l >= 0.0) and np.any(p_u == 0.0)
    # overflow of absurd inputs is reported, not returned as inf/NaN
    with pytest.raises(ValueError, match="overflowed"):
        full.steady(M8, np.array([1e300, 0.0, 0.0]))


def test_create_model_by_name():
    model = create_model({"model": "piston-halfdiamond", "theory": "third-order"})
    assert isinstance(model, HalfDiamondPiston) and model.options["theory"] == "third-order"
    assert type(create_model({"model": "riccati"})).kind == "riccati"
    assert set(fom.MODELS) >= {"piston-halfdiamond", "riccati"}


def test_create_model_unknown_name_lists_known_models():
    with pytest.raises(ValueError, match=r"unknown full-order model 'cfd3d'.*'piston-halfdiamond'.*'riccati'"):
        create_model({"model": "cfd3d"})
    with pytest.raises(ValueError, match="'model' key"):
        create_model({"chord": 1.0})


def test_register_model_adds_plugins(monkeypatch):
    monkeypatch.setattr(fom, "MODELS", dict(fom.MODELS))

    @register_model
    class Constant(FullOrderModel):
        kind = "constant"

        @property
        def info(self):
            return ModelInfo("constant", (), ("u",), ("y",), 1.0)

        def simulate(self, conditions, q):
            return np.zeros((len(q), 1))

    assert isinstance(create_model({"model": "constant"}), Constant)
    register_model(Constant)  # the same class again is fine

    class Other(Constant):
        kind = "constant"

    with pytest.raises(ValueError, match="already registered"):
        register_model(Other)
    assert register_model(Other, replace=True) is Other
    with pytest.raises(TypeError, match="subclass of FullOrderModel"):
        register_model(dict)

    class NoKind(Constant):
        kind = ""

    with pytest.raises(ValueError, match="non-empty"):
        register_model(NoKind)


def test_cantilever_modes_are_clamped_at_the_leading_edge_with_unit_tip():
    from aerorom_service.fom.halfdiamond import mode_shapes

    x = np.linspace(0.0, 1.6, 4001)
    phi, dphi = mode_shapes("cantilever", x, 1.6)
    np.testing.assert_allclose(phi[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(dphi[:, 0], 0.0, atol=1e-12)
    np.testing.assert_allclose(phi[:, -1], 1.0, rtol=1e-12)
    np.testing.assert_allclose(np.abs(phi).max(axis=1), 1.0, rtol=1e-9)
    for k in range(3):
        np.testing.assert_allclose(np.gradient(phi[k], x), dphi[k], atol=2e-3 * np.abs(dphi[k]).max())


def test_every_cantilever_mode_carries_steady_lift(full):
    base = full.steady(M8, np.zeros(3))[0]
    for k in range(3):
        assert abs(full.steady(M8, np.eye(3)[k])[0] - base) > 3e-5  # first order: 4 h phi(c) / (M c) = 1e-4
