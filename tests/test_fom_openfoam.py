"""The OpenFOAM full-order model: case generation, transpiration, deconvolution, and a small case end to end."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerorom_service.fom import create_model
from aerorom_service.fom.openfoam import OpenFoamMissing, deconvolve_ramp, openfoam_available
from aerorom_service.fom.openfoam.case import CaseGeometry, wall_velocity

needs_openfoam = pytest.mark.skipif(not openfoam_available(), reason="OpenFOAM not installed (make openfoam)")

#: a coarse, quickly settling case: for the plumbing, not for accuracy
SMALL = {"model": "openfoam-halfdiamond", "chord_cells": 60, "normal_cells": 12, "wall_cell": 0.02,
         "steady_tol": 1e-3, "base_transits": 4.0, "settle": 20}


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 6), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_deconvolving_a_ramped_step_recovers_the_unit_step_response(ramp, n, seed):
    H = np.random.default_rng(seed).normal(size=(n, 2))
    u = np.minimum((np.arange(n) + 1.0) / ramp, 1.0)
    du = np.diff(u, prepend=0.0)
    y = np.array([sum(du[k] * H[j - k] for k in range(j + 1)) for j in range(n)])  # eq. 2.6
    np.testing.assert_allclose(deconvolve_ramp(y, ramp), H, rtol=1e-9, atol=1e-9 * ramp * n)


def test_a_one_step_ramp_is_the_identity():
    y = np.arange(12.0).reshape(6, 2)
    np.testing.assert_array_equal(deconvolve_ramp(y, 1), y)
    with pytest.raises(ValueError, match="ramp"):
        deconvolve_ramp(y, 0)


def test_the_mesh_puts_airfoil_faces_at_the_piston_models_panel_midpoints():
    g = CaseGeometry(chord_cells=10, normal_cells=6, wall_cell=0.02)
    pts = g.wall_points()
    assert pts.shape == (20, 3)
    np.testing.assert_allclose(pts[:10, 0], (np.arange(10) + 0.5) / 10)
    np.testing.assert_allclose(pts[10:, 1], np.where(pts[10:, 0] <= 0.5, -0.05 * pts[10:, 0], -0.05 * (1 - pts[10:, 0])))
    text = g.block_mesh_dict()
    assert text.count("hex (") == 8 and "airfoil" in text and "type wall" in text
    r = g.grading()  # first cell wall_cell, cells summing to the height
    ratio = r ** (1 / 5)
    assert abs(0.02 * (ratio**6 - 1) / (ratio - 1) - g.height) < 1e-9


@pytest.mark.parametrize("bad", [{"chord_cells": 7}, {"normal_cells": 2}, {"thickness": 0.5},
                                 {"wall_cell": 1.0}])
def test_bad_mesh_settings_are_refused(bad):
    with pytest.raises(ValueError):
        CaseGeometry(**bad)


def test_transpiration_makes_the_undeformed_wall_impermeable_and_linearizes_to_M_wx_plus_wt():
    g = CaseGeometry(chord_cells=20)
    n = g.chord_cells
    z = np.zeros((1, n))
    U = wall_velocity(g, 8.0, z, z, z)[0]
    normals = np.vstack([np.tile([0.0, 1.0], (n, 1)),
                         np.column_stack([g.dy_lower, -np.ones(n)]) / np.hypot(g.dy_lower, 1)[:, None]])
    np.testing.assert_allclose((U[:, :2] * normals).sum(1), 0.0, atol=1e-14)
    eps = 1e-6
    w_x, w_t = eps * np.linspace(-1, 1, n)[None, :], eps * np.linspace(2, 3, n)[None, :]
    U = wall_velocity(g, 8.0, z, w_x, w_t)[0]
    flux_upper = U[:n, 1]  # normal (0, 1) of the flat upper surface
    np.testing.assert_allclose(flux_upper, 8.0 * w_x[0] + w_t[0], rtol=1e-5)


def test_a_missing_openfoam_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))
    model = create_model({**SMALL, "work_dir": str(tmp_path)})
    with pytest.raises(OpenFoamMissing, match="make openfoam"):
        model.steady({"mach": 8.0}, np.zeros(3))


def test_varying_mach_within_a_run_is_refused(tmp_path):
    model = create_model({**SMALL, "work_dir": str(tmp_path)})
    with pytest.raises(ValueError, match="constant"):
        model.simulate({"mach": np.array([6.0, 7.0])}, np.zeros((2, 3)))


def test_provenance_ignores_where_runs_are_kept(tmp_path):
    a = create_model({**SMALL, "work_dir": str(tmp_path / "a")}).provenance()
    b = create_model({**SMALL, "work_dir": str(tmp_path / "b"), "keep_runs": True}).provenance()
    assert a == b and a["cells"] == CaseGeometry(chord_cells=60, normal_cells=12, wall_cell=0.02).n_cells()


@needs_openfoam
def test_a_small_case_end_to_end(tmp_path):
    """Base flow, a step response, a deformed steady state: physically sensible and consistent with each other."""
    from aerorom_service.fom.halfdiamond import HalfDiamondPiston

    model = create_model({**SMALL, "work_dir": str(tmp_path)})
    q0 = model.steady({"mach": 8.0}, np.zeros(3))
    piston = HalfDiamondPiston({"n_panels": 60}).steady({"mach": 8.0}, np.zeros(3))
    # cl, cd of Euler vs piston theory at Mach 8 (0.5% apart on the study mesh; this one is coarse)
    np.testing.assert_allclose(q0[:2], piston[:2], rtol=0.2)
    H = model.step_response({"mach": 8.0}, 0, 1.0, 20)
    assert H.shape == (20, 6) and np.all(np.isfinite(H))
    dy = model.steady({"mach": 8.0}, np.array([20.0, 0.0, 0.0])) - q0
    # mode 1 bends the trailing edge down->up: its lift offset has the sign of the settled step response
    assert np.sign(dy[0]) == np.sign(H[-1, 0] - q0[0]) != 0
    assert list((tmp_path / "runs").iterdir()) == []  # successful runs leave no folders behind
    with pytest.raises(ValueError, match="Mach"):
        model.steady({"mach": 0.8}, np.zeros(3))


def test_a_limit_cycle_around_a_stationary_mean_is_settled_and_a_drift_is_not(tmp_path):
    from aerorom_service.fom.openfoam import OpenFoamRunError

    model = create_model({**SMALL, "work_dir": str(tmp_path), "steady_tol": 1e-5})
    t = np.arange(1000.0)
    cycle = 3e-3 + 5e-5 * np.sin(2 * np.pi * t / 50.0)  # whole periods in each half of the last fifth
    y = np.tile(cycle[:, None], (1, 6))
    np.testing.assert_allclose(model._settled(tmp_path, y, "cycle"), 3e-3, atol=1e-9)
    with pytest.raises(OpenFoamRunError, match="did not settle"):
        model._settled(tmp_path, y + 1e-6 * t[:, None], "drift")


@needs_openfoam
def test_mesh_motion_and_transpiration_agree_on_a_small_deformation(tmp_path):
    from aerorom_service.campaign.runner import sinusoid_inputs

    settings = {**SMALL, "work_dir": str(tmp_path)}
    q = sinusoid_inputs([10.0, 0.0, 0.0], [600.0, 1.0, 1.0], 12, 2e-5)
    a = create_model({**settings, "model": "openfoam-halfdiamond"}).simulate({"mach": np.full(12, 8.0)}, q)
    moving = create_model({**settings, "model": "openfoam-halfdiamond-moving-mesh"})
    b = moving.simulate({"mach": np.full(12, 8.0)}, q)
    change = np.abs(b[-1, 0] - b[0, 0])
    assert change > 0 and np.abs(a[:, 0] - b[:, 0]).max() < 0.2 * change  # cl: same response, to first order
    assert moving.steady({"mach": 8.0}, np.array([1.0, 0.0, 0.0])) is None  # ramp-and-hold instead
