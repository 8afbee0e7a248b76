"""Offline kriging fits: train one smt ``KRG`` per output and extract its state as arrays.

The result is an ``aerorom_service.online.kriging.KrigingSurfaces``, which
predicts without smt and is stored without pickle. ``refit_with_theta`` keeps
known hyperparameters (smt ``hyper_opt="NoOp"``) for fast refits when points
are added.
"""

from __future__ import annotations

import contextlib
import io
import warnings
from typing import Any, Sequence

import numpy as np

from ..online.kriging import CORRS, POLYS, KrigingSurfaces

__all__ = [
    "fit_surfaces",
    "refit_with_theta",
    "surfaces_from_smt",
    "KrigingFitError",
    "KrigingFitWarning",
    "SMT_THETA_BOUNDS",
]

SMT_THETA_BOUNDS = (1e-6, 2e1)
HYPER_OPTS = ("TNC", "Cobyla", "NoOp")
_CHOLESKY_FAILURE = "exception : "


class KrigingFitError(RuntimeError):
    """smt could not train a surface."""


class KrigingFitWarning(UserWarning):
    """smt trained a surface but reported trouble on the way (e.g. R not positive definite at some theta)."""


def _check_xy(x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
    x = np.array(x, dtype=np.float64, order="C", copy=True)
    y = np.array(y, dtype=np.float64, order="C", copy=True)
    if x.ndim != 2:
        raise ValueError(f"x must have shape (n, d), got {x.shape}")
    if y.ndim == 1:
        y = y[None, :]
    if y.ndim != 2 or y.shape[1] != x.shape[0]:
        raise ValueError(f"y must have shape (p, n) with n = {x.shape[0]}, got {y.shape}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y))):
        raise ValueError("x and y must be finite")
    return x, y


def _theta_rows(theta: Any, p: int, d: int, name: str) -> np.ndarray:
    t = np.asarray(theta, dtype=np.float64)
    if t.ndim == 0:
        t = np.full((p, d), float(t))
    elif t.ndim == 1 and t.shape == (d,):
        t = np.broadcast_to(t, (p, d))
    elif t.shape != (p, d):
        raise ValueError(f"{name} must be a scalar, shape ({d},) or ({p}, {d}), got {t.shape}")
    if not (np.all(np.isfinite(t)) and np.all(t > 0.0)):
        raise ValueError(f"{name} must be finite and > 0")
    return np.array(t, order="C")


def _train_one(x: np.ndarray, y: np.ndarray, j: int, options: dict) -> Any:
    from smt.surrogate_models import KRG

    from threadpoolctl import threadpool_limits

    sm = KRG(print_global=False, **options)
    sm.set_training_values(x, y)
    log, err = io.StringIO(), io.StringIO()
    try:
        # small factorizations: BLAS threads only contend (with each other and the process pool)
        with contextlib.redirect_stdout(log), contextlib.redirect_stderr(err), threadpool_limits(1, "blas"):
            sm.train()
    except Exception as exc:
        failures = log.getvalue().count(_CHOLESKY_FAILURE)
        hint = ""
        if failures:
            hint = f"; R was not positive definite in {failures} likelihood evaluations, try a larger nugget"
        raise KrigingFitError(f"smt KRG failed to train output {j}: {exc}{hint}") from exc
    failures = log.getvalue().count(_CHOLESKY_FAILURE)
    if failures:
        warnings.warn(
            f"kriging output {j}: R was not positive definite in {failures} likelihood evaluations "
            "(smt's eigenvalue printout suppressed); the optimum was found elsewhere, but a larger nugget may help",
            KrigingFitWarning,
            stacklevel=3,
        )
    par = getattr(sm, "optimal_par", None)
    if not isinstance(par, dict) or "gamma" not in par or par.get("sigma2") is None:
        raise KrigingFitError(f"smt KRG returned no fitted state for output {j}")
    return sm


def _fit(x, y, *, corr, poly, theta0, theta_bounds, n_start, hyper_opt, nugget, seed, power) -> KrigingSurfaces:
    if corr not in CORRS:
        raise ValueError(f"corr must be one of {CORRS}, got {corr!r}")
    if poly not in POLYS:
        raise ValueError(f"poly must be one of {POLYS}, got {poly!r}")
    if hyper_opt not in HYPER_OPTS:
        raise ValueError(f"hyper_opt must be one of {HYPER_OPTS}, got {hyper_opt!r}")
    d, p = x.shape[1], y.shape[0]
    base: dict[str, Any] = dict(
        corr=corr, poly=poly, theta_bounds=[float(theta_bounds[0]), float(theta_bounds[1])],
        n_start=int(n_start), hyper_opt=hyper_opt, seed=int(seed),
    )  # fmt: skip
    if nugget is not None:
        base["nugget"] = float(nugget)
    if corr == "pow_exp":
        if power is None:
            raise ValueError("corr 'pow_exp' needs power")
        base["pow_exp_power"] = float(power)
    thetas = None if theta0 is None else _theta_rows(theta0, p, d, "theta0")
    models = []
    for j in range(p):
        options = dict(base)
        if thetas is not None:
            options["theta0"] = thetas[j].copy()
        models.append(_train_one(x, y[j], j, options))
    return surfaces_from_smt(models, x=x, y=y)


def surfaces_from_smt(models: Sequence[Any], *, x: Any = None, y: Any = None) -> KrigingSurfaces:
    """Extract trained smt ``KRG`` models (one per output, same training inputs) into ``KrigingSurfaces``.

    ``x`` (n, d) and ``y`` (p, n) default to the models' own training values.
    """
    if not models:
        raise ValueError("no models to extract")
    first = models[0]
    if x is None:
        x = first.training_points[None][0][0]
    if y is None:
        y = np.stack([np.ravel(sm.training_points[None][0][1]) for sm in models])
    x, y = _check_xy(x, y)
    for j, sm in enumerate(models):
        if not np.array_equal(np.asarray(sm.training_points[None][0][0]), x):
            raise KrigingFitError(f"smt model {j} was trained on other inputs than model 0")
        if not (np.array_equal(sm.X_offset, first.X_offset) and np.array_equal(sm.X_scale, first.X_scale)):
            raise KrigingFitError(f"smt standardised the inputs of model {j} differently from model 0")
        for name in ("corr", "poly", "nugget"):
            if sm.options[name] != first.options[name]:
                raise KrigingFitError(f"smt model {j} has {name} {sm.options[name]!r}, model 0 {first.options[name]!r}")
    return KrigingSurfaces(
        x_train=x,
        y_train=y,
        x_offset=np.asarray(first.X_offset, dtype=np.float64),
        x_scale=np.asarray(first.X_scale, dtype=np.float64),
        y_mean=np.array([float(np.ravel(sm.y_mean)[0]) for sm in models]),
        y_std=np.array([float(np.ravel(sm.y_std)[0]) for sm in models]),
        theta=np.array([np.ravel(sm.optimal_theta) for sm in models], dtype=np.float64),
        beta=np.array([np.ravel(sm.optimal_par["beta"]) for sm in models], dtype=np.float64),
        gamma=np.array([np.ravel(sm.optimal_par["gamma"]) for sm in models], dtype=np.float64),
        sigma2=np.array([float(np.ravel(sm.optimal_par["sigma2"])[0]) for sm in models]),
        nugget=float(first.options["nugget"]),
        poly=str(first.options["poly"]),
        corr=str(first.options["corr"]),
        power=float(first._pow_exp_power),
    )


def fit_surfaces(
    x: Any,
    y: Any,
    *,
    corr: str = "squar_exp",
    poly: str = "constant",
    theta0: Any = None,
    theta_bounds: Sequence[float] = SMT_THETA_BOUNDS,
    n_start: int = 10,
    hyper_opt: str = "TNC",
    nugget: float | None = None,
    seed: int = 0,
    power: float | None = None,
) -> KrigingSurfaces:
    """Fit kriging surfaces (eq. 2.13) to ``y`` (p, n) over ``x`` (n, d), one smt ``KRG`` per output row.

    Hyperparameters maximise smt's reduced likelihood (the MLE of sec. 2.3)
    with ``hyper_opt`` from ``n_start`` LHS starts plus ``theta0`` (smt default
    0.01 per input) and one random start, within ``theta_bounds`` (smt's
    default ``(1e-6, 20)``, for inputs standardised to unit variance).
    ``nugget=None`` keeps smt's ``100 * eps``. ``power`` is the exponent for
    ``corr="pow_exp"``. Every output uses ``seed``: equal inputs give equal bits.
    smt's stdout (eigenvalue dumps when R is not positive definite) is
    swallowed; a ``KrigingFitWarning`` says when that happened and a
    ``KrigingFitError`` when training failed.
    """
    x, y = _check_xy(x, y)
    return _fit(
        x, y, corr=corr, poly=poly, theta0=theta0, theta_bounds=theta_bounds,
        n_start=n_start, hyper_opt=hyper_opt, nugget=nugget, seed=seed, power=power,
    )  # fmt: skip


def refit_with_theta(
    surfaces_or_theta: KrigingSurfaces | Any,
    x: Any,
    y: Any,
    *,
    corr: str | None = None,
    poly: str | None = None,
    power: float | None = None,
    nugget: float = 1e-10,
    seed: int = 0,
) -> KrigingSurfaces:
    """Refit on new data ``x`` (n, d), ``y`` (p, n) with the hyperparameters frozen (smt ``hyper_opt="NoOp"``).

    ``surfaces_or_theta`` is a fitted ``KrigingSurfaces`` (its theta, corr, poly
    and power are reused unless given) or theta itself ((p, d), (d,) or
    scalar; corr and poly then default to ``squar_exp`` / ``constant``). Only
    beta, gamma and sigma2 are recomputed (one Cholesky per output). The
    default ``nugget=1e-10`` keeps R factorable when new points crowd old ones;
    smt's default ``100 * eps`` often is not. smt passes theta through
    ``10**log10(theta)``, so the stored theta may differ from the given one in
    the last bit.
    """
    x, y = _check_xy(x, y)
    p, d = y.shape[0], x.shape[1]
    if isinstance(surfaces_or_theta, KrigingSurfaces):
        s = surfaces_or_theta
        if s.n_inputs != d:
            raise ValueError(f"surfaces are over {s.n_inputs} inputs, x has {d}")
        theta = s.theta
        corr = s.corr if corr is None else corr
        poly = s.poly if poly is None else poly
        power = s.power if power is None and corr == "pow_exp" else power
    else:
        theta = surfaces_or_theta
        corr = "squar_exp" if corr is None else corr
        poly = "constant" if poly is None else poly
    theta = _theta_rows(theta, p, d, "theta")
    bounds = (min(SMT_THETA_BOUNDS[0], float(theta.min())), max(SMT_THETA_BOUNDS[1], float(theta.max())))
    return _fit(
        x, y, corr=corr, poly=poly, theta0=theta, theta_bounds=bounds,
        n_start=1, hyper_opt="NoOp", nugget=nugget, seed=seed, power=power,
    )  # fmt: skip
