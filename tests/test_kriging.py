"""Kriging surfaces: the numpy predictor against smt KRG, batch/single bit identity, storage, fitting."""

from __future__ import annotations

import contextlib
import io

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy import linalg

from aerorom_service.fit.kriging import (
    KrigingFitError,
    KrigingFitWarning,
    fit_surfaces,
    refit_with_theta,
    surfaces_from_smt,
)
from aerorom_service.rom.surfaces import KrigingSurfaces

smt_krg = pytest.importorskip("smt.surrogate_models").KRG

CASES = [
    (n, d, corr, poly)
    for n, d in [(20, 1), (80, 2), (150, 3), (300, 4)]
    for corr in ("squar_exp", "abs_exp")
    for poly in ("constant", "linear")
] + [(80, 2, "pow_exp", "constant")]


def _inputs(rng, n, d):
    """Mach in [0.6, 0.9], modal amplitudes in [-0.05, 0.05]: unscaled, as the ROM samples them."""
    x = np.empty((n, d))
    x[:, 0] = rng.uniform(0.6, 0.9, n)
    x[:, 1:] = rng.uniform(-0.05, 0.05, (n, d - 1))
    return x


def _response(x):
    m, q = x[:, 0], x[:, 1:] / 0.05
    return 1.0 + 0.3 * np.sin(4.0 * m) * np.cos(q.sum(axis=1)) + 0.1 * (q**2).sum(axis=1) * m


def _train_smt(x, y, corr, poly):
    sm = smt_krg(corr=corr, poly=poly, hyper_opt="Cobyla", n_start=1, seed=0, print_global=False)
    sm.set_training_values(x, y)
    with contextlib.redirect_stdout(io.StringIO()):
        sm.train()
    return sm


@pytest.fixture(scope="module")
def fitted():
    cache = {}

    def get(case):
        if case not in cache:
            n, d, corr, poly = case
            rng = np.random.default_rng(n * 10 + d)
            x = _inputs(rng, n, d)
            sm = _train_smt(x, _response(x), corr, poly)
            cache[case] = (sm, surfaces_from_smt([sm]), _inputs(rng, 64, d))
        return cache[case]

    return get


def _random_surfaces(rng, n, d, p, poly, corr, power=None, gamma_scale=1.0):
    x = rng.uniform(-1.0, 3.0, (n, d))
    k = 1 if poly == "constant" else d + 1
    return KrigingSurfaces(
        x_train=x,
        y_train=rng.standard_normal((p, n)),
        x_offset=x.mean(axis=0),
        x_scale=rng.uniform(0.5, 2.0, d),
        y_mean=rng.standard_normal(p),
        y_std=rng.uniform(0.1, 3.0, p),
        theta=10.0 ** rng.uniform(-3.0, 1.0, (p, d)),
        beta=rng.standard_normal((p, k)),
        gamma=gamma_scale * rng.standard_normal((p, n)),
        sigma2=rng.uniform(0.1, 2.0, p),
        nugget=1e-10,
        poly=poly,
        corr=corr,
        power=power,
    )


def _singles(s, x):
    work, out = s.workspace(), np.empty(s.n_outputs)
    rows = []
    for xi in x:
        s.predict_into(np.ascontiguousarray(xi), out, work)
        rows.append(out.copy())
    return np.array(rows)


# -- agreement with smt --------------------------------------------------------------


@pytest.mark.parametrize("case", CASES, ids=lambda c: "-".join(map(str, c)))
def test_predict_matches_smt(fitted, case):
    sm, s, xq = fitted(case)
    y_smt = sm.predict_values(np.vstack([xq, sm.X_train]))[:, 0]
    y = s.predict(np.vstack([xq, sm.X_train]))[:, 0]
    noise = s.rounding_scale(np.vstack([xq, sm.X_train]))[:, 0]
    # smt sums r^T gamma with BLAS, we pairwise; both are off the exact sum by O(noise)
    assert np.all(np.abs(y - y_smt) <= 1e-9 * (1.0 + np.abs(y_smt)) + 4.0 * noise)
    if case[2] != "squar_exp":
        assert np.all(np.abs(y - y_smt) <= 1e-9 * (1.0 + np.abs(y_smt)))


@pytest.mark.parametrize("case", [c for c in CASES if c[3] == "constant"], ids=lambda c: "-".join(map(str, c)))
def test_variance_matches_smt(fitted, case):
    sm, s, xq = fitted(case)
    v_smt = sm.predict_variances(xq)[:, 0]
    np.testing.assert_allclose(s.variance(xq)[:, 0], v_smt, rtol=1e-6, atol=1e-12 * s.sigma2[0])


@pytest.mark.parametrize("case", [c for c in CASES if c[3] == "linear"], ids=lambda c: "-".join(map(str, c)))
def test_variance_linear_is_eq_2_21(fitted, case):
    """Eq. 2.21 from smt's own factors; smt's predict_variances reads only diag(G) there."""
    sm, s, xq = fitted(case)
    par = sm.optimal_par
    xs = (xq - sm.X_offset) / sm.X_scale
    r = np.exp(-np.sum(sm.optimal_theta * np.abs(xs[:, None, :] - sm.X_norma[None]) ** sm._pow_exp_power, axis=-1))
    f = np.hstack([np.ones((len(xq), 1)), xs])
    rt = linalg.solve_triangular(par["C"], r.T, lower=True)
    w = par["Ft"].T @ rt - f.T
    expected = {}
    for lower in (True, False):
        u = linalg.solve_triangular(par["G"].T, w, lower=lower)
        expected[lower] = np.maximum(par["sigma2"][0] * (1.0 - (rt**2).sum(axis=0) + (u**2).sum(axis=0)), 0.0)
    np.testing.assert_allclose(s.variance(xq)[:, 0], expected[True], rtol=1e-6, atol=1e-12 * s.sigma2[0])
    v_smt = sm.predict_variances(xq)[:, 0]
    assert any(np.allclose(v_smt, e, rtol=1e-6, atol=1e-12 * s.sigma2[0]) for e in expected.values())


def test_variance_vanishes_at_training_points(fitted):
    sm, s, _ = fitted((80, 2, "abs_exp", "constant"))
    assert np.all(s.variance(s.x_train) <= 1e-8 * s.sigma2)


# -- batch / single bit identity -------------------------------------------------------


@pytest.mark.parametrize("case", [(300, 4, "squar_exp", "linear"), (150, 3, "abs_exp", "constant")], ids=str)
def test_fitted_batch_equals_single(fitted, case):
    _, s, xq = fitted(case)
    x = np.vstack([xq, xq[::-1] * 1.01])
    single = _singles(s, x)
    for B in (1, 2, 7, 100, len(x)):
        for start in range(0, len(x), B):
            assert np.array_equal(s.predict(x[start : start + B]), single[start : start + B])


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    n=st.integers(1, 400),
    d=st.integers(1, 9),
    p=st.integers(1, 4),
    poly=st.sampled_from(["constant", "linear"]),
    corr=st.sampled_from(["squar_exp", "abs_exp", "pow_exp"]),
    batch=st.integers(1, 260),
    seed=st.integers(0, 2**32 - 1),
)
def test_batch_rows_bit_identical_to_single(n, d, p, poly, corr, batch, seed):
    rng = np.random.default_rng(seed)
    power = 1.5 if corr == "pow_exp" else None
    s = _random_surfaces(rng, n, d, p, poly, corr, power=power, gamma_scale=10.0 ** rng.uniform(0, 9))
    x = rng.uniform(-1.5, 3.5, (batch, d))
    whole = s.predict(x)
    assert whole.shape == (batch, p)
    assert np.array_equal(whole, _singles(s, x))
    cut = int(rng.integers(0, batch))
    assert np.array_equal(s.predict(x[cut:]), whole[cut:])
    assert np.array_equal(s.predict(np.asfortranarray(x[:cut])), whole[:cut])


def test_block_boundaries_do_not_change_bits():
    rng = np.random.default_rng(5)
    s = _random_surfaces(rng, 1000, 4, 3, "linear", "squar_exp", gamma_scale=1e8)
    x = rng.uniform(-1.0, 3.0, (200, 4))
    assert s._block_rows() < 200
    assert np.array_equal(s.predict(x), _singles(s, x))


def test_long_rows_bit_identical():
    rng = np.random.default_rng(6)
    s = _random_surfaces(rng, 9000, 2, 2, "constant", "abs_exp", gamma_scale=1e6)
    x = rng.uniform(-1.0, 3.0, (5, 2))
    assert np.array_equal(s.predict(x), _singles(s, x))


# -- storage -----------------------------------------------------------------------------


def _assert_same_bits(a, b):
    assert a.keys() == b.keys()
    for key in a:
        assert a[key].dtype == b[key].dtype and a[key].shape == b[key].shape, key
        assert a[key].tobytes() == b[key].tobytes(), key


@pytest.mark.parametrize("corr,power", [("squar_exp", None), ("abs_exp", None), ("pow_exp", 1.7)])
def test_round_trip_bit_exact(tmp_path, corr, power):
    rng = np.random.default_rng(11)
    s = _random_surfaces(rng, 37, 3, 2, "linear", corr, power=power)
    arrays = s.to_arrays()
    assert all(isinstance(v, np.ndarray) and v.dtype != object for v in arrays.values())
    back = KrigingSurfaces.from_arrays(arrays)
    _assert_same_bits(arrays, back.to_arrays())
    np.savez(tmp_path / "k.npz", **arrays)
    with np.load(tmp_path / "k.npz", allow_pickle=False) as z:
        loaded = KrigingSurfaces.from_arrays(z)
    _assert_same_bits(arrays, loaded.to_arrays())
    x = rng.uniform(-1.0, 3.0, (9, 3))
    assert np.array_equal(loaded.predict(x), s.predict(x))
    assert np.array_equal(loaded.variance(x), s.variance(x))


def test_to_arrays_is_a_copy():
    s = _random_surfaces(np.random.default_rng(2), 10, 2, 1, "constant", "squar_exp")
    arrays = s.to_arrays()
    arrays["gamma"][:] = 0.0
    assert np.any(s.gamma != 0.0)
    with pytest.raises(ValueError):
        s.gamma[0, 0] = 1.0


def _bad(arrays, **changes):
    out = dict(arrays)
    for key, value in changes.items():
        if value is None:
            del out[key]
        else:
            out[key] = value
    return out


@pytest.mark.parametrize(
    "change,message",
    [
        (dict(gamma=lambda a: a["gamma"][:, :-1]), r"'gamma' has shape \(2, 36\), expected \(2, 37\)"),
        (dict(beta=lambda a: a["beta"][:, :1]), r"'beta' has shape \(2, 1\), expected \(2, 4\)"),
        (dict(theta=lambda a: a["theta"].ravel()), r"'theta' must be 2-D"),
        (dict(x_offset=lambda a: a["x_offset"][:2]), r"'x_offset' has shape"),
        (dict(theta=lambda a: np.where(np.eye(2, 3, dtype=bool), np.nan, a["theta"])), r"'theta' has non-finite"),
        (dict(gamma=lambda a: np.full_like(a["gamma"], np.inf)), r"'gamma' has non-finite"),
        (dict(sigma2=lambda a: a["sigma2"].astype(np.float32)), r"'sigma2' must be float64"),
        (dict(theta=lambda a: -a["theta"]), r"'theta' must be > 0"),
        (dict(nugget=lambda a: np.array(np.nan)), r"'nugget' must be finite"),
        (dict(nugget=lambda a: np.array(-1.0)), r"'nugget' must be >= 0"),
        (dict(poly=lambda a: np.array("cubic")), r"'poly' must be one of"),
        (dict(corr=lambda a: np.array(3.0)), r"'corr' must be a str"),
        (dict(power=lambda a: np.array(1.0)), r"corr 'squar_exp' has power 2.0"),
        (dict(format_version=lambda a: np.array(2)), r"format_version"),
        (dict(gamma=None), r"missing gamma"),
        (dict(extra=lambda a: np.zeros(1)), r"unknown entries extra"),
    ],
    ids=lambda v: v if isinstance(v, str) else None,
)
def test_from_arrays_rejects(change, message):
    arrays = _random_surfaces(np.random.default_rng(3), 37, 3, 2, "linear", "squar_exp").to_arrays()
    bad = _bad(arrays, **{k: (None if f is None else f(arrays)) for k, f in change.items()})
    with pytest.raises(ValueError, match=message):
        KrigingSurfaces.from_arrays(bad)


def test_predict_rejects_wrong_shape():
    s = _random_surfaces(np.random.default_rng(4), 10, 2, 1, "constant", "squar_exp")
    with pytest.raises(ValueError, match=r"shape \(B, 2\)"):
        s.predict(np.zeros(2))
    with pytest.raises(ValueError, match=r"shape \(B, 2\)"):
        s.variance(np.zeros((3, 3)))


# -- fitting -------------------------------------------------------------------------------


def test_fit_matches_smt_and_is_deterministic():
    rng = np.random.default_rng(7)
    x = _inputs(rng, 40, 2)
    y = np.stack([_response(x), np.cos(3.0 * x[:, 0]) + x[:, 1]])
    kw = dict(corr="squar_exp", poly="linear", hyper_opt="TNC", n_start=2, seed=3)
    a, b = fit_surfaces(x, y, **kw), fit_surfaces(x.copy(), y.copy(), **kw)
    _assert_same_bits(a.to_arrays(), b.to_arrays())
    assert a.theta.shape == (2, 2) and a.beta.shape == (2, 3)
    xq = _inputs(rng, 20, 2)
    for j in range(2):
        sm = smt_krg(corr="squar_exp", poly="linear", hyper_opt="TNC", n_start=2, seed=3, print_global=False)
        sm.set_training_values(x, y[j])
        sm.train()
        assert np.array_equal(sm.optimal_theta, a.theta[j])
        y_smt = sm.predict_values(xq)[:, 0]
        noise = a.rounding_scale(xq)[:, j]
        assert np.all(np.abs(a.predict(xq)[:, j] - y_smt) <= 1e-9 * (1 + np.abs(y_smt)) + 4 * noise)


def test_fit_is_quiet(capfd):
    rng = np.random.default_rng(8)
    x = _inputs(rng, 30, 2)
    fit_surfaces(x, _response(x), hyper_opt="Cobyla", n_start=1)
    captured = capfd.readouterr()
    assert captured.out == "" and captured.err == ""


@pytest.mark.filterwarnings("ignore:Warning. multiple x input features")
def test_fit_failure_is_an_error_not_a_printout(capfd):
    rng = np.random.default_rng(9)
    x = _inputs(rng, 12, 2)
    x = np.vstack([x, x[:3]])
    y = np.concatenate([_response(x[:12]), _response(x[:3]) + 0.5])
    with pytest.raises(KrigingFitError, match="not positive definite"):
        refit_with_theta(np.array([0.5, 0.5]), x, y, nugget=0.0)
    assert capfd.readouterr().out == ""


def test_fit_warns_when_smt_reports_cholesky_failures(monkeypatch, capfd):
    original = smt_krg.train

    def noisy_train(self):
        print("exception : ", "leading minor not positive definite")
        print(np.arange(50000.0))
        original(self)

    monkeypatch.setattr(smt_krg, "train", noisy_train)
    x = _inputs(np.random.default_rng(12), 20, 2)
    with pytest.warns(KrigingFitWarning, match="not positive definite in 1 likelihood"):
        fit_surfaces(x, _response(x), hyper_opt="Cobyla", n_start=1)
    assert capfd.readouterr().out == ""


def test_refit_keeps_theta_and_adds_points():
    rng = np.random.default_rng(10)
    x = _inputs(rng, 60, 3)
    y = np.stack([_response(x), _response(x) ** 2])
    s = fit_surfaces(x, y, hyper_opt="Cobyla", n_start=1)
    x2 = np.vstack([x, _inputs(rng, 40, 3)])
    y2 = np.stack([_response(x2), _response(x2) ** 2])
    r = refit_with_theta(s, x2, y2)
    np.testing.assert_allclose(r.theta, s.theta, rtol=4 * np.finfo(float).eps)
    assert (r.corr, r.poly, r.nugget, r.n_points) == (s.corr, s.poly, 1e-10, 100)
    np.testing.assert_allclose(r.predict(x2), y2.T, atol=1e-5)
    same = refit_with_theta(s.theta, x2, y2, corr=s.corr, poly=s.poly)
    _assert_same_bits(same.to_arrays(), r.to_arrays())


def test_fit_rejects_bad_input():
    x = np.zeros((5, 2))
    with pytest.raises(ValueError, match=r"y must have shape \(p, n\)"):
        fit_surfaces(x, np.zeros((2, 4)))
    with pytest.raises(ValueError, match="corr must be one of"):
        fit_surfaces(x, np.zeros(5), corr="matern52")
    with pytest.raises(ValueError, match="theta must be"):
        refit_with_theta(np.ones(3), x, np.zeros(5))
