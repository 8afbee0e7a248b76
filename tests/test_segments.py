"""The Method of Segments (seed sec. 4.3.1) on the wing reference model: its rigid-run
tables, its agreement with the full model at steady points, and its use as the
simplified model of a build (variants A and B)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from scipy.stats import qmc

from aerorom_service.offline.config import load_config
from aerorom_service.campaign.runner import RunSpec, run_all
from aerorom_service.fom import MODELS, create_model
from aerorom_service.fom.segments import DEFAULT_TABLE_MACHS, MethodOfSegments
from aerorom_service.fom.wing import AgardWing
from aerorom_service.options import OptionError
from tests.conftest import EXAMPLES

BOX = np.array([50.0, 35.0, 30.0])  # seed table 5.1
OUT = ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")

#: stated agreement with the full model over the table 5.1 box, |MoS - full| / range of the full model's
#: change from the undeformed wing, per output (measured: mean 0.1-1.4%, max 0.5-3.9%)
MEAN_TOL = {"cl": 0.005, "cd": 0.01, "cm": 0.02, "gaf1": 0.01, "gaf2": 0.01, "gaf3": 0.01}
MAX_TOL = {"cl": 0.02, "cd": 0.05, "cm": 0.06, "gaf1": 0.02, "gaf2": 0.04, "gaf3": 0.02}


@pytest.fixture(scope="module")
def mos():
    m = MethodOfSegments()
    m.surfaces()
    return m


def lhs(n: int, lo: float, hi: float, seed: int) -> np.ndarray:
    return qmc.scale(qmc.LatinHypercube(d=4, seed=seed).random(n), [lo, *(-BOX)], [hi, *BOX])


def agreement(model, wing, x):
    full = np.array([wing.steady({"mach": r[0]}, r[1:]) for r in x])
    y0 = np.array([wing.steady({"mach": r[0]}, np.zeros(3)) for r in x])
    ours = np.array([model.steady({"mach": r[0]}, r[1:]) for r in x])
    return np.abs(ours - full) / np.ptp(full - y0, axis=0)


def test_registered_with_the_wing_interface(mos, wing):
    assert MODELS["agard-wing-segments"] is MethodOfSegments
    info, winfo = mos.info, wing.info
    assert (info.conditions, info.modes, info.outputs, info.dt) == (winfo.conditions, winfo.modes, winfo.outputs, winfo.dt)
    assert "Method of Segments" in info.name
    assert mos.y.size == 11 and mos.area.sum() == pytest.approx(wing.area)
    assert mos.share.sum(axis=0) == pytest.approx(np.ones(wing.y.size))  # every strip in exactly one segment
    with pytest.raises(OptionError, match="segment_angle"):
        MethodOfSegments({"segment_angle": "mean"})


def test_construction_is_lazy_and_fast():
    t0 = time.perf_counter()
    m = create_model({"model": "agard-wing-segments", "kriging_theta": [2.5, 0.5]})  # settings not fitted yet
    assert time.perf_counter() - t0 < 1.0  # configs validate without fitting
    t0 = time.perf_counter()
    m.steady({"mach": 0.9}, BOX / 2)
    assert time.perf_counter() - t0 < 10.0  # the fits on first use (1-4 s)


def test_rigid_runs_are_the_wing_at_incidence(mos, wing):
    """The tables are steady rigid runs of the wing: the MoS of an undeformed wing at incidence equals the wing."""
    for alpha0 in (0.0, 4.5, -8.0):
        w = AgardWing({"alpha0": alpha0})
        m = MethodOfSegments({"alpha0": alpha0})
        m._surfaces = mos.surfaces()  # same table: alpha0 only shifts the segment angles
        for M in (0.3, 0.9, 1.0, 1.05, 2.0, 3.0):  # table Machs: the spline base is exact there
            assert M in DEFAULT_TABLE_MACHS
            full, ours = w.steady({"mach": M}, np.zeros(3)), m.steady({"mach": M}, np.zeros(3))
            assert ours[:3] == pytest.approx(full[:3], rel=1e-4, abs=1e-6)  # segment sums and arms: exact, up to the nugget
            # generalized forces weight each segment's load by the mode at its mid-span, not strip by strip:
            # within 1.5% of the largest one (gaf2 changes sign near Mach 1, as the aerodynamic centre
            # passes the elastic axis)
            assert np.abs(ours[3:] - full[3:]).max() <= 0.015 * np.abs(full[3:]).max()


def test_undeformed_wing_matches_between_table_points(mos, wing):
    machs = np.linspace(0.3, 3.0, 271)
    full = np.array([wing.steady({"mach": M}, np.zeros(3)) for M in machs])
    ours = mos.simulate({"mach": machs}, np.zeros((machs.size, 3)))
    assert np.abs(ours[:, [0, 2, 3, 4, 5]]).max() == 0.0  # symmetric section: no lift, moment or force
    assert np.abs(ours[:, 1] - full[:, 1]).max() < 1e-5  # drag counts: cd0(M) splined through the runs


@pytest.mark.parametrize("lo,hi,seed", [(0.3, 0.9, 2), (0.9, 1.1, 3), (1.1, 3.0, 4)])
def test_agrees_with_the_full_model_at_steady_points(mos, wing, lo, hi, seed):
    err = agreement(mos, wing, lhs(60, lo, hi, seed))
    for k, name in enumerate(OUT):
        assert err[:, k].mean() < MEAN_TOL[name], (name, err[:, k].mean())
        assert err[:, k].max() < MAX_TOL[name], (name, err[:, k].max())


def test_chord_line_angles_are_the_seeds_cruder_option(mos, wing):
    """The literal chordwise-rigid segment (leading- to trailing-edge chord line) ignores the camber of the
    swept-beam bending modes: a few times the error of the thin-airfoil angle."""
    x = lhs(60, 0.3, 3.0, 5)
    chord = MethodOfSegments({"segment_angle": "chord-line"})
    chord._surfaces = mos.surfaces()
    e_thin, e_chord = agreement(mos, wing, x).mean(axis=0), agreement(chord, wing, x).mean(axis=0)
    assert e_chord[0] > 3 * e_thin[0] and e_chord.max() < 0.05


def test_quasi_steady_simulate(mos):
    N = 40
    q = np.random.default_rng(1).uniform(-1, 1, (N, 3)) * BOX
    mach = np.linspace(0.3, 3.0, N)
    y = mos.simulate({"mach": mach}, q)
    one_by_one = np.array([mos.steady({"mach": M}, r) for M, r in zip(mach, q)])
    assert y == pytest.approx(one_by_one, rel=1e-10, abs=1e-14)  # batched kriging sums: rounding only
    assert mos.settle_steps({"mach": 0.9}) <= 2


def test_angles_beyond_the_table(mos):
    big = np.array([0.0, 200.0, 0.0])  # ~38 deg at the tip
    assert np.all(np.isfinite(mos.steady({"mach": 0.9}, big)))  # clamped
    strict = MethodOfSegments({"alpha_limit": "error"})
    strict._surfaces = mos.surfaces()
    with pytest.raises(ValueError, match="beyond the rigid-run table"):
        strict.steady({"mach": 0.9}, big)


def test_usable_as_the_simplified_model(tmp_path, mos):
    cfg = load_config(EXAMPLES / "agard_wing.toml", ["sampling.n_lhs=4", "sampling.n_zero=1"])
    assert cfg.fom["model"] == "agard-wing" and cfg.simplified["model"] == "agard-wing-segments"
    specs = [RunSpec("steady", conditions=(("mach", M),), q=(10.0, -5.0, 3.0)) for M in (0.6, 1.05)]
    got = run_all(cfg.simplified, specs, cache_dir=tmp_path, progress=False)
    again = run_all(cfg.simplified, specs, cache_dir=tmp_path, progress=False)  # from the cache
    for g, a, spec in zip(got, again, specs):
        assert g.shape == (6,) and np.array_equal(g, a)
        assert g == pytest.approx(mos.steady(dict(spec.conditions), np.array(spec.q)), rel=1e-12)
