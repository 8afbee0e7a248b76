"""Adaptive sampling by maximum kriging MSE (seed sec. 2.6.1, eqs. 2.21-2.22)."""

from __future__ import annotations

import numpy as np
import pytest

from aerorom_service.offline.adaptive import MSEField, adaptive_sample, max_mse_search
from aerorom_service.offline.builder import run_campaign
from aerorom_service.offline.config import ConfigError, load_config
from aerorom_service.fit.kriging import fit_surfaces
from aerorom_service.offline.sampling import latin_hypercube
from tests.conftest import RICCATI


def cubic(x):
    return (x[:, 0] - 2.0) * (x[:, 0] - 4.0) * (x[:, 0] - 9.0)


def rough_fit(poly="constant"):
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 1.0, (12, 2))
    y = np.vstack([np.sin(9 * x[:, 0]) + np.cos(7 * x[:, 1]), np.cos(11 * x[:, 1]) * x[:, 0]])
    return fit_surfaces(x, y, n_start=4, hyper_opt="Cobyla", nugget=1e-10, seed=1, poly=poly)


@pytest.mark.parametrize("poly", ["constant", "linear"])
def test_mse_field_is_eq_2_21_and_its_gradient_is_exact(poly):
    s = rough_fit(poly)
    xq = np.random.default_rng(1).uniform(0.0, 1.0, (40, 2))
    v = s.variance(xq)
    for j in range(2):
        f = MSEField.from_surfaces(s, j)
        np.testing.assert_allclose(f.ratio(xq) * s.sigma2[j], v[:, j], rtol=1e-9, atol=1e-12 * s.sigma2[j])
        for x1 in xq[:5]:
            val, g = f.ratio_and_grad(x1)
            eps = 1e-6
            num = [(f.ratio((x1 + eps * e)[None])[0] - f.ratio((x1 - eps * e)[None])[0]) / (2 * eps) for e in np.eye(2)]
            assert val == pytest.approx(f.ratio(x1[None])[0], rel=1e-12)
            np.testing.assert_allclose(g, num, rtol=1e-5, atol=1e-8)


def test_max_mse_search_finds_the_true_maximum():
    """A 256-point cloud plus SLSQP reaches the maximum of a 501 x 501 brute-force grid (or beyond)."""
    s = rough_fit()
    fields = [MSEField.from_surfaces(s, j) for j in range(2)]
    g = np.linspace(0.0, 1.0, 501)
    grid = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    brute = max(f.ratio(grid).max() for f in fields)
    found = max_mse_search(fields, np.zeros(2), np.ones(2), candidates=256, local_starts=4, seed=3)
    assert found.ratio >= brute * (1 - 1e-9)
    assert np.all(found.x >= 0) and np.all(found.x <= 1)
    assert fields[found.field].ratio(found.x[None])[0] == pytest.approx(found.ratio)


def test_max_mse_search_holds_degenerate_dimensions():
    s = rough_fit()
    fields = [MSEField(np.column_stack([s.x_train, np.zeros(12)]), [*s.x_offset, 0.0], [*s.x_scale, 1.0],
                       [*s.theta[0], 1.0])]
    found = max_mse_search(fields, np.zeros(3), np.array([1.0, 1.0, 0.0]), candidates=128)
    assert found.x[2] == 0.0


def test_seed_figs_2_10_2_11_cubic_needs_about_three_points():
    """y = (x-2)(x-4)(x-9) on [0, 10], five LHS points: the seed added three to meet max s^2 < 0.01 sigma^2."""
    x0 = latin_hypercube(np.array([0.0]), np.array([10.0]), 5, seed=1)
    res = adaptive_sample(lambda x: cubic(x)[:, None], [0.0], [10.0], x0, tol=0.01, budget=30,
                          kriging=dict(n_start=5), seed=1)
    assert res.converged and res.ratio < 0.01
    assert 1 <= res.n_added <= 4
    xs = np.linspace(0.0, 10.0, 401)[:, None]
    err = np.abs(res.surfaces[(0, 0)].predict(xs)[:, 0] - cubic(xs))
    assert err.max() < 0.005 * np.ptp(cubic(xs))  # "the function and kriging fit are indistinguishable"
    # the stopping rule, checked independently on a dense grid of the final surface
    s = res.surfaces[(0, 0)]
    assert (s.variance(xs)[:, 0] / s.sigma2[0]).max() < 0.01


def test_budget_stops_a_rough_function():
    f = lambda x: np.sin(40 * x[:, :1])  # noqa: E731
    x0 = latin_hypercube(np.array([0.0]), np.array([1.0]), 4, seed=2)
    res = adaptive_sample(f, [0.0], [1.0], x0, tol=1e-4, budget=9, kriging=dict(n_start=2))
    assert res.x.shape == (9, 1) and not res.converged and res.ratio >= 1e-4
    assert np.array_equal(res.x[:4], x0) and np.allclose(res.y[:, 0], f(res.x)[:, 0])


def test_stopping_rule_covers_every_output_and_region():
    """Two outputs, two Mach regions: the loop stops only when every surface meets eq. 2.22."""
    def f(x):
        return np.column_stack([np.sin(3 * x[:, 0]) * x[:, 1], np.exp(-x[:, 1] ** 2) + x[:, 0]])

    x0 = latin_hypercube(np.array([0.0, -1.0]), np.array([2.0, 1.0]), 8, seed=4)
    res = adaptive_sample(f, [0.0, -1.0], [2.0, 1.0], x0, region_edges=[0.0, 1.0, 2.0], tol=0.02, budget=80,
                          kriging=dict(n_start=2), candidates=1024)
    assert res.converged
    g = np.linspace(0, 1, 61)
    for (grp, r), s in res.surfaces.items():
        grid = np.array(np.meshgrid(r + g, -1 + 2 * g)).reshape(2, -1).T
        assert (s.variance(grid) / s.sigma2).max() < 0.02, (grp, r)


def test_adaptive_build_runs_the_fom_at_the_chosen_points(run_cache):
    over = ["sampling.adaptive=true", "sampling.oracle='fom'", "sampling.n_lhs=2", "sampling.n_zero=1",
            "sampling.tol=1e-8", "sampling.budget=20", "kriging.n_start=1", f"build.cache_dir='{run_cache}'"]
    cfg = load_config(RICCATI, over)
    a, b = run_campaign(cfg, progress=False), run_campaign(cfg, progress=False)
    x, y = a.samples["fom"]
    info = a.provenance["adaptive"]
    assert info["n_points"] == len(x) > 3 and info["n_initial"] == 3
    assert np.array_equal(x, b.samples["fom"][0]) and np.array_equal(y, b.samples["fom"][1])  # deterministic
    assert np.all(x >= 0) and np.all(x <= 50)


def test_adaptive_with_a_missing_oracle_is_refused():
    with pytest.raises(ConfigError, match="simplified"):
        load_config(RICCATI, ["sampling.adaptive=true"])
    with pytest.raises(ConfigError, match="adaptive_outputs"):
        load_config(RICCATI, ["sampling.adaptive=true", "sampling.oracle='fom'", "sampling.adaptive_outputs=['cz']"])


def test_mle_theta_reaches_smt_s_likelihood_optimum():
    """Our SLSQP maximizes the same reduced likelihood smt does, at least as well."""
    from smt.surrogate_models import KRG

    from aerorom_service.offline.adaptive import mle_theta

    rng = np.random.default_rng(5)
    x = rng.uniform(0.0, 1.0, (25, 2))
    y = np.sin(5 * x[:, 0]) + x[:, 1] ** 2
    sm = KRG(print_global=False, nugget=1e-10, n_start=5, hyper_opt="Cobyla", seed=1)
    sm.set_training_values(x, y)
    sm.train()
    theta, _ = mle_theta(x, y, starts=np.array([[0.01, 0.01], [1.0, 1.0]]))
    ours = sm._reduced_likelihood_function(theta)[0]
    theirs = sm._reduced_likelihood_function(sm.optimal_theta)[0]
    assert ours >= theirs - 1e-6 * abs(theirs)
