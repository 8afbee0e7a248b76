"""Offline kriging fits: train one smt ``KRG`` per output and extract its state as arrays.

The result is an ``aerorom_service.rom.surfaces.KrigingSurfaces``, which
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
from threadpoolctl import threadpool_limits

from ..rom.surfaces import CORRS, POLYS, KrigingSurfaces

__all__ = [
    "fit_surfaces",
    "refit_with_theta",
    "surfaces_from_smt",
    "KrigingFitError",
    "KrigingFitWarning",
    "SMT_THETA_BOUNDS",
    "ROBUST_HYPER_OPT",
    "CROSS_MACHINE_OUTPUT_TOLERANCE",
    "ReducedLikelihood",
    "optimal_log10_theta",
    "multistart_points",
]

SMT_THETA_BOUNDS = (1e-6, 2e1)
ROBUST_HYPER_OPT = "L-BFGS-B"
# What a ROM built from the same campaign and config may differ by on another CPU (another BLAS
# kernel, another rounding): each output by this fraction of its range over a run. The optimum
# itself agrees to ~1e-8 in log10 theta; what is left is the final double-precision solve of
# ill-conditioned surfaces (docs/decisions.md, "Hyperparameter optimizer"). On one machine: the same bits.
CROSS_MACHINE_OUTPUT_TOLERANCE = 1e-7
HYPER_OPTS = (ROBUST_HYPER_OPT, "TNC", "Cobyla", "NoOp")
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
    if hyper_opt == ROBUST_HYPER_OPT:
        thetas = _robust_thetas(x, y, thetas, base, power=1.0 if corr == "abs_exp" else 2.0 if corr == "squar_exp"
                                else float(power))
        base.update(hyper_opt="NoOp", n_start=1)
    models = []
    for j in range(p):
        options = dict(base)
        if thetas is not None:
            options["theta0"] = thetas[j].copy()
        models.append(_train_one(x, y[j], j, options))
    return surfaces_from_smt(models, x=x, y=y)


def _robust_thetas(x: np.ndarray, y: np.ndarray, theta0: np.ndarray | None, base: dict, *, power: float) -> np.ndarray:
    """theta (p, d) maximising each output's reduced likelihood (:func:`optimal_log10_theta`), smt's standardisation."""
    from smt.utils.misc import standardization

    bounds = (float(base["theta_bounds"][0]), float(base["theta_bounds"][1]))
    nugget = float(base.get("nugget", 100.0 * np.finfo(np.float64).eps))
    p, d = y.shape[0], x.shape[1]
    out = np.empty((p, d))
    with threadpool_limits(1, "blas"):  # small factorizations: threads only contend
        for j in range(p):
            x_norm, y_norm, *_ = standardization(x.copy(), y[j].reshape(-1, 1).copy())
            lik = ReducedLikelihood(x_norm, y_norm, power=power, nugget=nugget, poly=base["poly"])
            starts = multistart_points(d, int(base["n_start"]), None if theta0 is None else theta0[j], bounds,
                                       int(base["seed"]) + j)
            out[j] = 10.0 ** optimal_log10_theta(lik, starts, bounds)
    return out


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
    hyper_opt: str = ROBUST_HYPER_OPT,
    nugget: float | None = None,
    seed: int = 0,
    power: float | None = None,
) -> KrigingSurfaces:
    """Fit kriging surfaces (eq. 2.13) to ``y`` (p, n) over ``x`` (n, d), one smt ``KRG`` per output row.

    Hyperparameters maximise smt's reduced likelihood (the MLE of sec. 2.3)
    from ``n_start`` seeded Latin-hypercube starts plus ``theta0`` (smt's
    default 0.01 per input), within ``theta_bounds`` (smt's default
    ``(1e-6, 20)``, for inputs standardised to unit variance). The default
    ``hyper_opt="L-BFGS-B"`` (:func:`optimal_log10_theta`) polishes every start
    to the likelihood's rounding floor and picks the optimum so that the
    last-bit differences of another CPU's BLAS cannot move it; ``"Cobyla"``
    and ``"TNC"`` are smt's own searches (and smt's extra random start).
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


# --- hyperparameters: deterministic multistart on smt's reduced likelihood ---------------------------------------

_LOG10 = float(np.log(10.0))
_DISTINCT_LOG10_THETA = 1e-3  # polished optima closer than this (max |log10 theta| difference) are one optimum
_TIE_RELATIVE = 1e-9  # optima whose likelihoods differ by less (relative) are ties: the smoothest wins


class ReducedLikelihood:
    """smt's reduced likelihood of one output (sec. 2.3) and its gradient, in u = log10(theta).

    ``L(u) = -n log10(sigma2) - log10 det R`` with ``R_ij = exp(-sum_k theta_k |x_ik - x_jk|^power)
    + nugget delta_ij`` over standardised inputs and ``sigma2 = |y - F beta|^2_{R^-1} / n`` the
    generalised-least-squares residual variance: what smt ``KRG`` maximises (its ``p = q = 0``), written here with its
    analytic gradient ``dL/du_k = theta_k (sum (R^-1 o M_k) - alpha^T M_k alpha / sigma2)``,
    ``M_k = |dx_k|^power o R``, ``alpha = R^-1 (y - F beta)``.
    """

    def __init__(self, x_norm: np.ndarray, y_norm: np.ndarray, *, power: float, nugget: float, poly: str):
        n, d = x_norm.shape
        diff = x_norm[:, None, :] - x_norm[None, :, :]
        self.dist = np.ascontiguousarray(np.moveaxis(np.abs(diff) ** power, 2, 0))  # (d, n, n)
        self.y = np.asarray(y_norm, dtype=np.float64).reshape(n)
        live = np.ptp(x_norm, axis=0) > 0.0 if n else np.zeros(d, dtype=bool)
        self.F = np.ones((n, 1)) if poly == "constant" else np.hstack([np.ones((n, 1)), x_norm[:, live]])
        self.nugget = float(nugget)
        self.n, self.d = n, d
        self._dist_extended = None  # self.dist as longdouble, made on the first gradient_extended
        self._eye = np.eye(n)

    def __call__(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        """``(-L(u), -dL/du)``: what a minimiser takes; ``(inf, 0)`` where R cannot be factored."""
        from scipy import linalg

        theta = 10.0 ** np.asarray(u, dtype=np.float64)
        R = np.exp(-np.tensordot(theta, self.dist, axes=1))
        R[np.diag_indices(self.n)] = 1.0 + self.nugget
        try:
            C = linalg.cholesky(R, lower=True, check_finite=False)
        except linalg.LinAlgError:
            return np.inf, np.zeros(self.d)
        Ft = linalg.solve_triangular(C, self.F, lower=True, check_finite=False)
        Q, G = linalg.qr(Ft, mode="economic", check_finite=False)
        Yt = linalg.solve_triangular(C, self.y, lower=True, check_finite=False)
        beta = linalg.solve_triangular(G, Q.T @ Yt, check_finite=False)
        rho = Yt - Ft @ beta
        sigma2 = float(rho @ rho) / self.n
        if not (sigma2 > 0.0 and np.isfinite(sigma2)):
            return np.inf, np.zeros(self.d)
        L = -self.n * np.log10(sigma2) - 2.0 * float(np.sum(np.log10(np.diag(C))))
        alpha = linalg.solve_triangular(C.T, rho, lower=False, check_finite=False)
        Rinv = linalg.cho_solve((C, True), self._eye, check_finite=False)
        M = self.dist * R  # (d, n, n), zero on the diagonal
        dL = theta * (np.einsum("kij,ij->k", M, Rinv) - np.einsum("i,kij,j->k", alpha, M, alpha) / sigma2)
        return -float(L), -dL


    def gradient_extended(self, u: np.ndarray) -> np.ndarray:
        """``-dL/du`` as ``__call__`` gives it, in extended precision (``np.longdouble``) and without BLAS.

        Near the optimum the double-precision gradient is rounding noise of size ``~eps cond(R)``,
        which another CPU's BLAS draws differently; x86-64's 80-bit arithmetic is 2048 times finer
        and the same on every such CPU, so the polished optimum no longer depends on the machine.
        Returns NaN where R cannot be factored.
        """
        ld = np.longdouble
        n = self.n
        theta = ld(10.0) ** np.asarray(u, dtype=ld)
        if self._dist_extended is None:
            self._dist_extended = self.dist.astype(ld)
        dist = self._dist_extended
        R = np.exp(-np.einsum("k,kij->ij", theta, dist))
        R[np.diag_indices(n)] = ld(1.0) + ld(self.nugget)
        L = np.zeros_like(R)
        for j in range(n):  # Cholesky, column by column
            dj = R[j, j] - np.dot(L[j, :j], L[j, :j])
            if not dj > 0:
                return np.full(self.d, np.nan)
            L[j, j] = np.sqrt(dj)
            L[j + 1:, j] = (R[j + 1:, j] - L[j + 1:, :j] @ L[j, :j]) / L[j, j]
        Linv = np.zeros_like(R)
        for i in range(n):  # L^-1 by forward substitution
            row = -(L[i, :i] @ Linv[:i, :])
            row[i] += ld(1.0)
            Linv[i, :] = row / L[i, i]
        Rinv = Linv.T @ Linv
        F, y = self.F.astype(ld), self.y.astype(ld)
        RiF = Rinv @ F
        beta = _solve_spd_extended(F.T @ RiF, RiF.T @ y)
        resid = y - F @ beta
        alpha = Rinv @ resid
        sigma2 = (resid @ alpha) / ld(self.n)
        if not sigma2 > 0:
            return np.full(self.d, np.nan)
        M = dist * R
        dL = theta * (np.einsum("kij,ij->k", M, Rinv) - np.einsum("i,kij,j->k", alpha, M, alpha) / sigma2)
        return -np.asarray(dL, dtype=np.float64)


def _solve_spd_extended(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``A^-1 b`` for a small symmetric positive definite ``A`` by Gaussian elimination, in ``A``'s dtype."""
    A, b = A.copy(), b.copy()
    m = b.size
    for k in range(m):
        f = A[k + 1:, k] / A[k, k]
        A[k + 1:, k:] -= np.outer(f, A[k, k:])
        b[k + 1:] -= f * b[k]
    x = np.zeros_like(b)
    for k in range(m - 1, -1, -1):
        x[k] = (b[k] - A[k, k + 1:] @ x[k + 1:]) / A[k, k]
    return x


def _polish(lik: ReducedLikelihood, u: np.ndarray, lo: float, hi: float, iterations: int = 8) -> np.ndarray:
    """Newton steps on the coordinates off the bounds, to where the extended-precision gradient vanishes.

    The Hessian comes from central differences of the double-precision gradient (it only sets the
    step); a step is kept while it shrinks the extended-precision gradient.
    """
    u = np.clip(u, lo, hi)
    g = lik.gradient_extended(u)
    for _ in range(iterations):
        if not np.all(np.isfinite(g)):
            break
        free = ~(((u <= lo) & (g > 0)) | ((u >= hi) & (g < 0)))
        idx = np.flatnonzero(free)
        if idx.size == 0:
            break
        gnorm = float(np.max(np.abs(g[idx])))
        h = 1e-5
        H = np.empty((idx.size, idx.size))
        for a, k in enumerate(idx):
            up, um = u.copy(), u.copy()
            up[k] += h
            um[k] -= h
            H[:, a] = (lik(up)[1][idx] - lik(um)[1][idx]) / (2 * h)
        H = 0.5 * (H + H.T)
        trial = u.copy()
        try:
            if not np.all(np.isfinite(H)) or np.linalg.eigvalsh(H).min() <= 0.0:
                break  # no strict local minimum along the free coordinates: keep the point
            trial[idx] = np.clip(u[idx] - np.linalg.solve(H, g[idx]), lo, hi)
        except np.linalg.LinAlgError:
            break
        g_trial = lik.gradient_extended(trial)
        if not float(np.max(np.abs(g_trial[idx]))) < gnorm:  # NaN (R not factorable there) stops too
            break
        moved = float(np.max(np.abs(trial - u)))
        u, g = trial, g_trial
        if moved < 1e-14:
            break
    return u


def optimal_log10_theta(lik: ReducedLikelihood, starts: np.ndarray, bounds: tuple[float, float]) -> np.ndarray:
    """The maximum of ``lik`` over the given starts (rows of log10 theta), robust to last-bit rounding.

    Each start runs L-BFGS-B with the analytic gradient to machine precision; ends closer than
    ``_DISTINCT_LOG10_THETA`` are one basin, whose best end is polished by Newton steps (so a
    basin ends on the same point, up to rounding, whichever start reached it best). Among
    distinct optima whose likelihoods tie within ``_TIE_RELATIVE`` (which a machine's rounding
    could order either way) the smoothest (smallest sum of log10 theta) is taken.
    """
    from scipy.optimize import minimize

    lo, hi = float(np.log10(bounds[0])), float(np.log10(bounds[1]))
    ends: list[tuple[float, np.ndarray]] = []
    for u0 in starts:
        res = minimize(lik, np.clip(u0, lo, hi), jac=True, method="L-BFGS-B", bounds=[(lo, hi)] * lik.d,
                       options={"maxiter": 400, "ftol": 1e-13, "gtol": 1e-8, "maxls": 40})
        u = np.clip(np.asarray(res.x, dtype=np.float64), lo, hi)
        f = lik(u)[0]
        if np.isfinite(f):
            ends.append((float(f), u))
    if not ends:
        raise KrigingFitError("the correlation matrix could not be factored at any start; try a larger nugget")
    ends.sort(key=lambda fu: fu[0])
    basins: list[np.ndarray] = []  # the best end of each basin that may still be the best after polishing
    near = 1e-6 * max(1.0, abs(ends[0][0]))  # polishing moves the likelihood by far less
    for f, u in ends:
        if f <= ends[0][0] + near and all(np.max(np.abs(u - v)) > _DISTINCT_LOG10_THETA for v in basins):
            basins.append(u)
    optima = []
    for u in basins:
        u = _polish(lik, u, lo, hi)
        f = lik(u)[0]
        if np.isfinite(f):
            optima.append((float(f), u))
    f_best = min(f for f, _ in optima)
    tol = _TIE_RELATIVE * max(1.0, abs(f_best))
    ties = [u for f, u in optima if f <= f_best + tol]
    return min(ties, key=lambda u: (float(np.sum(u)), tuple(u)))


def multistart_points(d: int, n_start: int, theta0: np.ndarray | None, bounds: tuple[float, float], seed: int) -> np.ndarray:
    """Starts in log10 theta: ``theta0`` (smt's default 0.01) and ``n_start`` Latin-hypercube points, seeded."""
    from scipy.stats import qmc

    lo, hi = np.log10(bounds[0]), np.log10(bounds[1])
    first = np.log10(np.full(d, 0.01) if theta0 is None else np.asarray(theta0, dtype=np.float64))
    lhs = qmc.LatinHypercube(d=d, seed=np.random.default_rng(seed)).random(n_start)
    return np.vstack([np.clip(first, lo, hi), lo + (hi - lo) * lhs])
