"""Variant B's (and A's) f_c is the simplified model's own deviation (docs/decisions.md, "Variant B's baseline").

A simplified model that differs from the full-order one only by a constant
offset in Q0, or only by a scale of its linear part, has the same nonlinear
deviation; B built from it must then behave as C (and A as the full-order
model's own f_c). The form before issue 5 (the full-order Q0 and step
responses as the simplified model's baseline) fails exactly these cases.
"""

from __future__ import annotations

import tomllib
from dataclasses import replace

import numpy as np
import pytest

from aerorom_service.offline.builder import build_from_config, build_rom
from aerorom_service.offline.config import load_config
from aerorom_service.offline.direct import DirectCorrection
from aerorom_service.fom import register_model
from aerorom_service.fom.riccati import RiccatiCircuit
from aerorom_service.assess.metrics import l1_error
from aerorom_service.online.evaluator import Simulation
from tests.conftest import RICCATI

EPS = 0.002  # a nearly linear circuit: f_c - 1 is small, so what B gets wrong about the baseline dominates


class DistortedRiccati(RiccatiCircuit):
    """The Riccati circuit through a simplified model's typical errors: ``y_s = offset + y + (lin_scale - 1) k x``,
    ``k`` the circuit's settled response to a unit step (its linear part as the ROM sees it)."""

    kind = "riccati-distorted-test"

    def _declare_options(self, options) -> None:
        super()._declare_options(options)
        options.declare("offset", 0.0, types=float, desc="Constant added to the output.")
        options.declare("lin_scale", 1.0, types=float, desc="Factor on the linear part k x.")

    def _distort(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        o = self.options
        k = RiccatiCircuit.steady(self, None, np.array([1.0]))[0]
        return y + o["offset"] + (o["lin_scale"] - 1.0) * k * x

    def simulate(self, conditions, q):
        return self._distort(np.asarray(q, dtype=float), super().simulate(conditions, q))

    def steady(self, conditions, q):
        return self._distort(np.asarray(q, dtype=float).reshape(-1), super().steady(conditions, q))


@pytest.fixture(autouse=True, scope="module")
def _distorted_model_registered():
    """Registered for this module's tests only: the registry is global (docs/configuration.md lists it)."""
    from aerorom_service.fom import MODELS

    register_model(DistortedRiccati)
    yield
    MODELS.pop(DistortedRiccati.kind, None)


def build(run_cache, **distortion):
    raw = tomllib.loads(RICCATI.read_text())
    raw["fom"]["eps"] = EPS
    raw["simplified"] = dict(raw["fom"], model=DistortedRiccati.kind, **distortion)
    raw["sampling"].update(n_lhs=10, n_zero=1)
    raw["kriging"].update(n_start=1)
    raw["rom"]["delta"] = 100.0
    raw["build"]["cache_dir"] = str(run_cache)
    cfg = load_config(raw)
    rom, campaign = build_from_config(cfg, progress=False)
    return rom, campaign, cfg


def run(rom, variant: str, fc_source=None):
    t = (np.arange(1500) + 1) * 0.01
    x = (25 * (1 - np.cos(2 * np.pi * 0.1 * t)))[:, None]  # app. D input, 0..50
    return x, Simulation(rom, variant=variant, fc_scheme="steady", fc_source=fc_source).run(None, x).outputs


# offset: the same f_c to rounding; linear scale 1.2: what is left is eq. 2.10's finite-delta cross term,
# (y_nl - y_lin) (1 - (y_lin + delta) / (1.2 y_lin + delta)), 0.6% of the range here (the old form: 22%)
@pytest.mark.parametrize("distortion,tol", [({"offset": 8.0}, 1e-7), ({"lin_scale": 1.2}, 1e-2)])
def test_b_behaves_as_c_when_the_simplified_model_differs_only_in_its_baseline(run_cache, distortion, tol):
    rom, campaign, cfg = build(run_cache, **distortion)
    assert rom.provenance["sample_baselines"] == {"fom": "campaign", "simplified": "own"}
    x, c = run(rom, "C")
    _, b = run(rom, "B")
    truth = RiccatiCircuit(dict(cfg.fom)).simulate(None, x)
    gap = np.max(np.abs(b - c)) / np.ptp(truth)
    assert gap < tol, gap
    assert abs(l1_error(b, truth)[0] - l1_error(c, truth)[0]) < 100 * tol  # B matches the FOM as well as C does
    # the form before issue 5 (the campaign's full-order Q0 and H[inf] for the simplified samples) fails it
    old = build_rom(replace(campaign, baselines={}), delta=100.0, kriging={"n_start": 1}, seed=1)
    _, b_old = run(old, "B")
    assert np.max(np.abs(b_old - c)) / np.ptp(truth) > 0.1


@pytest.mark.parametrize("distortion,tol", [({"offset": 8.0}, 1e-4), ({"lin_scale": 1.2}, 1e-2)])
def test_a_takes_the_simplified_models_own_deviation_by_default(run_cache, distortion, tol):
    rom, _, cfg = build(run_cache, **distortion)
    simp = dict(cfg.simplified)
    own, fom_own = DirectCorrection(rom, simp), DirectCorrection(rom, dict(cfg.fom))
    assert own.baseline == "model"
    out_s, out_f, out_old = (np.empty(1) for _ in range(3))
    old = DirectCorrection(rom, simp, baseline="rom")
    worst_old = 0.0
    for v in np.linspace(0.0, 50.0, 11):
        xr = np.array([v])
        own(0, xr, out_s)
        fom_own(0, xr, out_f)
        old(0, xr, out_old)
        # offset: the same f_c to rounding; linear scale: f_c differs only in the finite-delta cross term
        np.testing.assert_allclose(out_s, out_f, rtol=0, atol=1e-12 if "offset" in distortion else 2e-3)
        worst_old = max(worst_old, float(np.max(np.abs(out_old - out_f))))
    assert worst_old > 0.05
    # and A's outputs follow: within C's kriging error (offset) or the cross term (linear scale)
    x, c = run(rom, "C")
    _, a = run(rom, "A", fc_source=own)
    _, a_old = run(rom, "A", fc_source=old)
    truth = RiccatiCircuit(dict(cfg.fom)).simulate(None, x)
    assert np.max(np.abs(a - c)) / np.ptp(truth) < tol
    assert np.max(np.abs(a_old - c)) / np.ptp(truth) > 0.1


def test_own_baseline_runs_are_steady_solves_of_the_simplified_model(run_cache):
    """Q0 on the grid and at every sample's Mach-free point; one unit per mode and step sign (+ only here)."""
    _, campaign, cfg = build(run_cache, offset=8.0)
    b = campaign.baselines["simplified"]
    model = DistortedRiccati(dict(cfg.simplified))
    assert b.q0_values.tolist() == [model.steady(None, np.zeros(1)).tolist()]
    assert b.unit_minus is None and campaign.step_minus is None
    np.testing.assert_array_equal(b.unit_plus[0, 0], model.steady(None, np.ones(1)))
    plus, minus = b.settled(campaign.step_machs, False)
    np.testing.assert_array_equal(minus, -plus)
