"""Adaptive correction-factor sampling (seed sec. 2.6.1, fig. 2.9, eqs. 2.21-2.22).

Start from a Latin hypercube (plus zero-amplitude points), evaluate a cheap
*oracle* there (the config's simplified model; third-order piston theory for
the hypersonic airfoil), fit kriging surfaces of ``f_c``, add the point of
largest kriging mean squared error ``s^2`` and repeat until

    max_x s^2(x) < tol * sigma^2                                   (eq. 2.22)

or the budget of points is spent. The full-order model is then run at the
chosen points by the builder (through the cached, parallel runner).

Which surfaces drive the rule: every (step-response Mach, Mach region,
output) surface of ``f_c`` that the ROM will have (``[sampling]
adaptive_outputs`` narrows the outputs). The rule uses the largest ratio
``s_j^2(x) / sigma_j^2`` over all of them, so every surface meets eq. 2.22
when the loop stops. The seed's eq. 3.4 prints ``s^2 / sigma < 0.01``; we read
it as eq. 2.22 (``sigma^2`` is what smt and MATLAB call the process variance).

The maximum search (``max_mse_search``): the ratio on a scrambled Sobol cloud
of ``candidates`` points plus the box corners, then SLSQP with the analytic
gradient of eq. 2.21 from the ``local_starts`` best, mutually distant cloud
points; the best local optimum is the new point. ``tests/test_adaptive.py``
checks it against a brute-force grid.

Hyperparameters: ``s^2 / sigma^2`` depends only on theta and the point
locations, not on the sampled values, so between re-optimizations the loop
keeps theta frozen and only refactors ``R`` (what
:func:`..fit.kriging.refit_with_theta` does, without the mean). Theta is
re-optimized by maximum likelihood (:func:`mle_theta`: smt's reduced
likelihood, maximized with SLSQP and its analytic gradient; 10-100x faster
than smt's own optimizers at these sizes) from the current theta plus one
random start, once the points have grown by 10% or by ``refit_every``,
whichever comes first (so after every point while there are at most 10:
with a handful of points the likelihood often puts theta at its upper bound,
a surface with no correlation), and always before the loop accepts
convergence, so the stopping rule holds for fitted, not stale, theta. The
count can therefore overshoot the every-point count by up to one interval.
(SLSQP rather than L-BFGS-B: scipy 1.17's L-BFGS-B took ~2 ms per iteration
here, more than the likelihood itself.) The ROM's own surfaces are fitted
afterwards by the builder, with smt and the config's ``[kriging]`` options.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Sequence

import numpy as np
from scipy import linalg, optimize
from scipy.stats import qmc
from threadpoolctl import threadpool_limits

from ..rom.surfaces import KrigingSurfaces
from ..progress import Progress
from ..fit.kriging import SMT_THETA_BOUNDS, ReducedLikelihood, optimal_log10_theta, refit_with_theta

__all__ = ["MSEField", "mle_theta", "max_mse_search", "adaptive_sample", "AdaptiveSampler", "AdaptiveResult",
           "SearchResult", "fc_targets"]

_BLOCK = 512


class MSEField:
    """``s^2(x) / sigma^2`` of one kriging surface (eq. 2.21) and its gradient, in plain numpy.

    ``s^2 / sigma^2 = 1 - r^T R^-1 r + u^T (F^T R^-1 F)^-1 u``, ``u = F^T R^-1 r - f``,
    with smt's input standardisation, kernel ``exp(-sum theta_k |dx_k|^power)``
    and ``nugget`` on the diagonal of ``R``: the same quantity as
    ``KrigingSurfaces.variance(x)[:, j] / sigma2[j]``.

    Why a second evaluation of eq. 2.21 next to the ROM's one predictor and
    variance (:class:`KrigingSurfaces`), kept on purpose:

    * other bits: this one forms ``R^-1`` and ``(F^T R^-1 F)^-1`` once and
      multiplies; ``KrigingSurfaces.variance`` solves with the Cholesky factor
      of ``R`` and the QR of ``C^-1 F``. The two agree to ~1e-14 but not bit
      for bit (381 of 400 points differ on tests/test_adaptive.py's rough
      fit), and the loop's argmax and SLSQP steps follow those bits: using
      ``variance`` would move the chosen points and so change every adaptive
      campaign and ROM hash;
    * the gradient: the maximum search needs ``d(s^2/sigma^2)/dx``
      (:meth:`ratio_and_grad`), which ``KrigingSurfaces`` does not give;
    * no fit: between re-optimizations the loop has theta and the points,
      not a fitted surface (no mean, no ``sigma2``, no smt model), which a
      ``KrigingSurfaces`` needs.

    The fitter is already the one fitter: :func:`mle_theta` maximizes
    :class:`..fit.kriging.ReducedLikelihood` with :func:`..fit.kriging.optimal_log10_theta`,
    as :func:`..fit.kriging.fit_surfaces` does.
    """

    def __init__(self, x_train, x_offset, x_scale, theta, *, nugget: float = 1e-10, poly: str = "constant",
                 power: float = 2.0):
        self.x_offset = np.asarray(x_offset, dtype=np.float64)
        self.x_scale = np.asarray(x_scale, dtype=np.float64)
        self.xn = (np.asarray(x_train, dtype=np.float64) - self.x_offset) / self.x_scale  # (n, d)
        self.theta = np.asarray(theta, dtype=np.float64).reshape(-1)
        self.power = float(power)
        self.poly = poly
        n, d = self.xn.shape
        if self.theta.shape != (d,):
            raise ValueError(f"theta must have shape ({d},), got {self.theta.shape}")
        self._lin = np.flatnonzero(np.ptp(self.xn, axis=0) > 0) if n > 1 else np.arange(d)  # trend columns
        dx = self.xn[:, None, :] - self.xn[None, :, :]
        R = np.exp(-np.sum(self.theta * np.abs(dx) ** self.power, axis=-1))
        np.fill_diagonal(R, 1.0 + nugget)
        cho = linalg.cho_factor(R, lower=True)
        self.Rinv = linalg.cho_solve(cho, np.eye(n))
        F = self._f(self.xn)
        self.M = F.T @ self.Rinv  # (k, n) = F^T R^-1
        self.A = np.linalg.inv(self.M @ F)  # (F^T R^-1 F)^-1

    @classmethod
    def from_surfaces(cls, surf: KrigingSurfaces, j: int) -> "MSEField":
        return cls(surf.x_train, surf.x_offset, surf.x_scale, surf.theta[j], nugget=surf.nugget, poly=surf.poly,
                   power=surf.power)

    def _f(self, xn: np.ndarray) -> np.ndarray:
        """Regression terms: 1, and for ``poly="linear"`` the inputs that vary over the training points."""
        one = np.ones((xn.shape[0], 1))
        return one if self.poly == "constant" else np.hstack([one, xn[:, self._lin]])

    def ratio(self, x: np.ndarray) -> np.ndarray:
        """``s^2 / sigma^2`` at ``x`` (B, d) -> (B,), clipped at 0 like smt."""
        x = np.atleast_2d(np.asarray(x, dtype=np.float64))
        out = np.empty(x.shape[0])
        for b0 in range(0, x.shape[0], _BLOCK):
            xs = (x[b0 : b0 + _BLOCK] - self.x_offset) / self.x_scale
            r = np.exp(-np.einsum("bnd,d->bn", np.abs(xs[:, None, :] - self.xn[None]) ** self.power, self.theta))
            a = r @ self.Rinv
            u = r @ self.M.T - self._f(xs)
            out[b0 : b0 + _BLOCK] = 1.0 - np.sum(r * a, axis=1) + np.einsum("bk,kl,bl->b", u, self.A, u)
        return np.maximum(out, 0.0)

    def ratio_and_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        """``s^2 / sigma^2`` at one point ``x`` (d,) and its gradient with respect to ``x`` (raw units)."""
        xs = (np.asarray(x, dtype=np.float64) - self.x_offset) / self.x_scale
        dx = xs[None, :] - self.xn  # (n, d)
        r = np.exp(-(np.abs(dx) ** self.power) @ self.theta)
        if self.power == 2.0:
            dkern = 2.0 * dx
        else:
            dkern = self.power * np.abs(dx) ** (self.power - 1.0) * np.sign(dx)
        J = -(r[:, None] * dkern * self.theta)  # dr/dxs (n, d)
        a = self.Rinv @ r
        f = self._f(xs[None, :])[0]
        u = self.M @ r - f
        Au = self.A @ u
        value = 1.0 - r @ a + u @ Au
        Jf = np.zeros((f.size, xs.size))
        if self.poly != "constant":
            Jf[1 + np.arange(self._lin.size), self._lin] = 1.0
        grad = -2.0 * (a @ J) + 2.0 * Au @ (self.M @ J - Jf)
        return float(value), grad / self.x_scale


def standardise(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """smt's input standardisation: offset = mean, scale = std (ddof 1), 1 where a column is constant."""
    off = x.mean(axis=0)
    sc = x.std(axis=0, ddof=1) if x.shape[0] > 1 else np.ones(x.shape[1])
    sc = np.where(sc > 0.0, sc, 1.0)
    return off, sc


def mle_theta(
    x: np.ndarray,
    y: np.ndarray,
    *,
    starts: np.ndarray,
    poly: str = "constant",
    power: float = 2.0,
    nugget: float = 1e-10,
    bounds: tuple[float, float] = SMT_THETA_BOUNDS,
) -> tuple[np.ndarray, float]:
    """Maximum-likelihood theta (d,) of one surface over ``x`` (n, d), ``y`` (n,), in smt's standardised units.

    smt ``KRG``'s reduced likelihood maximised as ``fit_surfaces`` does
    (:func:`..fit.kriging.optimal_log10_theta`) from each row of ``starts`` (k, d),
    within ``bounds``. Returns theta and the likelihood there.
    """
    off, sc = standardise(x)
    xn = (x - off) / sc
    ys = (y - y.mean()) / (y.std(ddof=1) if y.size > 1 and y.std() > 0 else 1.0)
    lik = ReducedLikelihood(xn, ys, power=power, nugget=nugget, poly=poly)
    with threadpool_limits(1, "blas"):
        u = optimal_log10_theta(lik, np.log10(np.clip(np.atleast_2d(starts), *bounds)), bounds)
        value = -lik(u)[0]
    return 10.0**u, value


@dataclass
class SearchResult:
    x: np.ndarray  # (d,) location of the largest ratio found
    ratio: float  # max over fields of s^2 / sigma^2 there
    field: int  # index of the field that attains it
    cloud_best: float  # the best ratio on the candidate cloud alone


def _cloud(lo: np.ndarray, hi: np.ndarray, n: int, seed: int) -> np.ndarray:
    """A scrambled Sobol cloud of ``n`` points in the live dimensions, plus every corner (up to 2^10)."""
    live = np.flatnonzero(hi > lo)
    x = np.repeat(lo[None, :], max(n, 1), axis=0)
    if live.size == 0:
        return x[:1]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # Sobol balance warning when n is not a power of two
        u = qmc.Sobol(d=live.size, scramble=True, seed=seed).random(max(n, 1))
    x[:, live] = lo[live] + u * (hi[live] - lo[live])
    if live.size <= 10:
        corners = np.repeat(lo[None, :], 2**live.size, axis=0)
        bits = (np.arange(2**live.size)[:, None] >> np.arange(live.size)) & 1
        corners[:, live] = np.where(bits == 1, hi[live], lo[live])
        x = np.vstack([x, corners])
    return x


def max_mse_search(
    fields: Sequence[MSEField],
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    candidates: int = 4096,
    local_starts: int = 4,
    seed: int = 1,
    cloud: np.ndarray | None = None,
) -> SearchResult:
    """The largest ``max_j s_j^2(x) / sigma_j^2`` over the box ``[lo, hi]`` (dimensions with lo == hi are held).

    A Sobol cloud of ``candidates`` points plus the corners (or ``cloud``),
    then bounded SLSQP with the analytic gradient from the
    ``local_starts`` best cloud points that are at least 0.1 apart (in units
    of the box side), each on the field that dominates at its start.
    """
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    if not fields:
        raise ValueError("max_mse_search needs at least one field")
    pts = _cloud(lo, hi, candidates, seed) if cloud is None else np.asarray(cloud, dtype=np.float64)
    vals = np.stack([f.ratio(pts) for f in fields])  # (F, B)
    best_field = np.argmax(vals, axis=0)
    combined = vals[best_field, np.arange(pts.shape[0])]
    order = np.argsort(-combined, kind="stable")
    live = np.flatnonzero(hi > lo)
    span = np.where(hi > lo, hi - lo, 1.0)
    starts: list[int] = []
    for i in order:
        if len(starts) >= local_starts:
            break
        if all(np.max(np.abs(pts[i] - pts[k]) / span) >= 0.1 for k in starts):
            starts.append(int(i))
    i0 = int(order[0])
    best = SearchResult(x=pts[i0].copy(), ratio=float(combined[i0]), field=int(best_field[i0]),
                        cloud_best=float(combined[i0]))
    if live.size == 0:
        return best
    bounds = list(zip(lo[live], hi[live]))
    for i in starts:
        fld = fields[int(best_field[i])]
        base = pts[i].copy()

        def neg(z, fld=fld, base=base):
            base[live] = z
            v, g = fld.ratio_and_grad(base)
            return -v, -g[live]

        res = optimize.minimize(neg, pts[i][live], jac=True, method="SLSQP", bounds=bounds,
                                options={"maxiter": 200, "ftol": 1e-14})
        x = pts[i].copy()
        x[live] = np.clip(res.x, lo[live], hi[live])
        per = np.array([f.ratio(x[None, :])[0] for f in fields])
        k = int(np.argmax(per))
        if per[k] > best.ratio:
            best = SearchResult(x=x, ratio=float(per[k]), field=k, cloud_best=best.cloud_best)
    return best


@dataclass
class AdaptiveResult:
    x: np.ndarray  # (n, d) every point, the initial ones first, then in the order added
    y: np.ndarray  # (n, q) oracle values
    n_initial: int
    converged: bool  # max s^2 / sigma^2 < tol at the end (with freshly optimized theta)
    ratio: float  # the final max s^2 / sigma^2
    tol: float
    history: list[dict[str, Any]] = field(default_factory=list)  # per search: points, ratio, surface, theta_reoptimized
    surfaces: dict[tuple[int, int], KrigingSurfaces] = field(default_factory=dict)  # (group, region) -> fit

    @property
    def n_added(self) -> int:
        return int(self.x.shape[0] - self.n_initial)

    def summary(self) -> dict[str, Any]:
        """JSON-friendly record for provenance."""
        return {
            "n_initial": int(self.n_initial), "n_added": self.n_added, "n_points": int(self.x.shape[0]),
            "converged": bool(self.converged), "final_ratio": float(self.ratio), "tol": float(self.tol),
            "ratio_history": [float(h["ratio"]) for h in self.history],
            "output_history": [str(h["output"]) for h in self.history],
            "reoptimized_at": [int(h["points"]) for h in self.history if h["theta_reoptimized"]],
        }


def _region_masks(x: np.ndarray, edges: np.ndarray | None) -> list[np.ndarray]:
    if edges is None or edges.size <= 2:
        return [np.ones(x.shape[0], dtype=bool)]
    return [(x[:, 0] >= edges[r]) & (x[:, 0] <= edges[r + 1]) for r in range(edges.size - 1)]


def adaptive_sample(
    oracle: Callable[[np.ndarray], np.ndarray],
    lo: Sequence[float],
    hi: Sequence[float],
    x0: np.ndarray,
    *,
    targets: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    y0: np.ndarray | None = None,
    region_edges: Sequence[float] | None = None,
    tol: float = 0.01,
    budget: int = 300,
    candidates: int = 4096,
    local_starts: int = 4,
    refit_every: int = 10,
    kriging: Mapping[str, Any] | None = None,
    seed: int = 1,
    names: Sequence[str] | None = None,
    keep_surfaces: bool = True,
    progress: bool | None = None,
) -> AdaptiveResult:
    """Add points of largest kriging MSE to ``x0`` until eq. 2.22 holds on every surface or ``budget`` points.

    ``oracle(x)`` (b, d) -> (b, q) evaluates the cheap model; ``targets(x, y)``
    -> (G, p, n) turns all oracle values so far into the kriged quantities
    (default: ``y`` itself, one group), fitted separately per group and per
    Mach region (``region_edges`` on input 0, inclusive as in the builder).
    ``budget`` counts every point, the initial ones included. ``kriging``
    may set ``corr``, ``poly``, ``nugget`` (as in :func:`..fit.kriging.fit_surfaces`)
    and ``n_start`` (Latin-hypercube starts of the first likelihood
    maximization; re-optimizations start from the current theta plus one
    random start); other keys are ignored. Deterministic for a given ``seed``.
    ``keep_surfaces`` refits the final surfaces with smt at the final theta
    (:func:`..fit.kriging.refit_with_theta`) into ``result.surfaces``.
    The loop itself is :class:`AdaptiveSampler`.
    """
    sampler = AdaptiveSampler(oracle, lo, hi, x0, targets=targets, y0=y0, region_edges=region_edges, tol=tol,
                              budget=budget, candidates=candidates, local_starts=local_starts,
                              refit_every=refit_every, kriging=kriging, seed=seed, names=names)
    return sampler.run(keep_surfaces=keep_surfaces, progress=progress)


class AdaptiveSampler:
    """The state of one adaptive sampling loop (:func:`adaptive_sample`), one method per phase.

    State: the points ``x`` and oracle values ``y`` so far, ``theta`` per
    (group, region) surface set, the random generator of the likelihood
    starts, and the re-optimization bookkeeping (``since``: points added
    since theta was last re-optimized, ``n_at_fit``: the count then,
    ``fresh``: theta fits the current points). Phases: :meth:`fit_theta`
    (maximum likelihood), :meth:`search` (the point of largest ratio),
    :meth:`add_point` (the oracle there), :meth:`run` (the loop and its
    stopping rule) and :meth:`final_surfaces`.
    """

    def __init__(self, oracle: Callable[[np.ndarray], np.ndarray], lo: Sequence[float], hi: Sequence[float],
                 x0: np.ndarray, *, targets: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
                 y0: np.ndarray | None = None, region_edges: Sequence[float] | None = None, tol: float = 0.01,
                 budget: int = 300, candidates: int = 4096, local_starts: int = 4, refit_every: int = 10,
                 kriging: Mapping[str, Any] | None = None, seed: int = 1, names: Sequence[str] | None = None):
        lo_a, hi_a = np.asarray(lo, dtype=np.float64), np.asarray(hi, dtype=np.float64)
        x = np.array(x0, dtype=np.float64, ndmin=2)
        if x.shape[1] != lo_a.size:
            raise ValueError(f"x0 has {x.shape[1]} columns, the box {lo_a.size}")
        if not 0 < tol < 1:
            raise ValueError(f"tol must be in (0, 1), got {tol}")
        y = np.asarray(oracle(x) if y0 is None else y0, dtype=np.float64)
        self.oracle = oracle
        self.x = x
        self.y = y[:, None] if y.ndim == 1 else y
        self.targets = targets or (lambda xx, yy: yy.T[None])
        kr = dict(corr="squar_exp", poly="constant", n_start=5, nugget=1e-10)
        kr.update({k: v for k, v in (kriging or {}).items() if k in kr})
        self.kriging = kr
        self.power = 2.0 if kr["corr"] == "squar_exp" else 1.0
        self.tol, self.budget, self.refit_every = tol, budget, refit_every
        self.local_starts, self.seed, self.names = local_starts, seed, names
        self.edges = None if region_edges is None else np.asarray(region_edges, dtype=np.float64)
        self.n_regions = 1 if self.edges is None or self.edges.size <= 2 else self.edges.size - 1
        self.boxes = []
        for r in range(self.n_regions):
            blo, bhi = lo_a.copy(), hi_a.copy()
            if self.n_regions > 1:
                blo[0], bhi[0] = self.edges[r], self.edges[r + 1]
            self.boxes.append((blo, bhi))
        self.clouds = [_cloud(b[0], b[1], candidates, seed + 7919 * r) for r, b in enumerate(self.boxes)]
        self.theta: dict[tuple[int, int], np.ndarray] = {}
        self.rng = np.random.default_rng(seed)
        self.n_initial = x.shape[0]
        self.history: list[dict[str, Any]] = []
        self.since, self.n_at_fit, self.fresh = 0, x.shape[0], True

    def fit_theta(self, warm: bool, bar: Progress | None = None) -> None:
        """Theta of every surface by maximum likelihood (:func:`mle_theta`) on the current points.

        ``warm``: from the current theta and one random start; else from
        smt's default 0.01 and ``n_start`` Latin-hypercube starts.
        """
        x, kr, lb = self.x, self.kriging, np.log10(SMT_THETA_BOUNDS)
        t = self.targets(x, self.y)
        for r, sel in enumerate(_region_masks(x, self.edges)):
            if sel.sum() < 2:
                raise ValueError(f"adaptive sampling: Mach region {r} has {int(sel.sum())} points; need at least 2")
            d = x.shape[1]
            for g in range(t.shape[0]):
                rows = []
                for j in range(t.shape[1]):
                    if warm:  # the current theta and one random start
                        starts = np.vstack([self.theta[(g, r)][j], 10.0 ** self.rng.uniform(*lb, size=(1, d))])
                    else:  # smt's default 0.01 and n_start Latin-hypercube starts in log10 theta
                        lhs = qmc.LatinHypercube(d=d, seed=self.rng).random(kr["n_start"])
                        starts = np.vstack([np.full(d, 0.01), 10.0 ** (lb[0] + lhs * (lb[1] - lb[0]))])
                    rows.append(mle_theta(x[sel], t[g][j, sel], starts=starts, poly=kr["poly"], power=self.power,
                                          nugget=kr["nugget"])[0])
                self.theta[(g, r)] = np.array(rows)
                if bar is not None:
                    bar.advance()

    def refit(self) -> None:
        """Re-optimize theta (warm) and restart the count of points since."""
        self.fit_theta(warm=True)
        self.since, self.fresh, self.n_at_fit = 0, True, self.x.shape[0]

    def search(self) -> tuple[SearchResult, tuple[int, int, int]]:
        """The largest ratio over every region's surfaces, and its (group, region, output)."""
        best, where = None, None
        kr = self.kriging
        for r, sel in enumerate(_region_masks(self.x, self.edges)):
            xr = self.x[sel]
            x_off, x_sc = standardise(xr)
            keys = sorted(k for k in self.theta if k[1] == r)
            fields, labels = [], []
            for key in keys:
                for j, th in enumerate(self.theta[key]):
                    fields.append(MSEField(xr, x_off, x_sc, th, nugget=kr["nugget"], poly=kr["poly"],
                                           power=self.power))
                    labels.append((key[0], r, j))
            res = max_mse_search(fields, *self.boxes[r], local_starts=self.local_starts, seed=self.seed,
                                 cloud=self.clouds[r])
            if best is None or res.ratio > best.ratio:
                best, where = res, labels[res.field]
        return best, where

    def add_point(self, x_new: np.ndarray, bar: Progress | None = None) -> None:
        """Run the oracle at ``x_new`` (d,) and append the point; re-optimize theta when the interval is spent."""
        y_new = np.asarray(self.oracle(x_new[None, :]), dtype=np.float64).reshape(1, -1)
        self.x = np.vstack([self.x, x_new[None, :]])
        self.y = np.vstack([self.y, y_new])
        if bar is not None:
            bar.advance()
        self.since += 1
        self.fresh = False
        if self.since >= min(self.refit_every, max(1, int(np.ceil(0.1 * self.n_at_fit)))):
            self.refit()

    def run(self, *, keep_surfaces: bool = True, progress: bool | None = None) -> AdaptiveResult:
        """The loop of fig. 2.9: search, stop (eq. 2.22 with fresh theta) or add, until converged or the budget."""
        n_groups = self.targets(self.x, self.y).shape[0]
        with Progress(self.n_regions * n_groups, "adaptive sampling: initial kriging fits", enabled=progress) as bar:
            self.fit_theta(warm=False, bar=bar)
        converged = False
        with Progress(max(self.budget - self.n_initial, 0), "adaptive sampling: points added (up to the budget)",
                      enabled=progress) as bar:
            while True:
                res, (g, r, j) = self.search()
                self.history.append({"points": int(self.x.shape[0]), "ratio": res.ratio, "group": g, "region": r,
                                     "output": self.names[j] if self.names else j,
                                     "theta_reoptimized": self.fresh})
                if res.ratio < self.tol:
                    if self.fresh:
                        converged = True
                        break
                    self.refit()
                    continue
                if self.x.shape[0] >= self.budget:
                    break
                self.add_point(res.x, bar)
        return AdaptiveResult(x=self.x, y=self.y, n_initial=self.n_initial, converged=converged,
                              ratio=float(self.history[-1]["ratio"]), tol=float(self.tol), history=self.history,
                              surfaces=self.final_surfaces() if keep_surfaces else {})

    def final_surfaces(self) -> dict[tuple[int, int], KrigingSurfaces]:
        """smt surfaces at the final theta (:func:`..fit.kriging.refit_with_theta`), per (group, region)."""
        kr, x = self.kriging, self.x
        t = self.targets(x, self.y)
        surfaces = {}
        for r, sel in enumerate(_region_masks(x, self.edges)):
            for g in range(t.shape[0]):
                surfaces[(g, r)] = refit_with_theta(self.theta[(g, r)], x[sel], t[g][:, sel], corr=kr["corr"],
                                                    poly=kr["poly"], nugget=kr["nugget"], seed=self.seed)
        return surfaces


def fc_targets(
    *,
    n_conditions: int,
    q0_machs: np.ndarray,
    q0_values: np.ndarray,
    settled_plus: np.ndarray,
    settled_minus: np.ndarray,
    delta: np.ndarray,
    outputs: Sequence[int] | None = None,
) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``targets(x, y) -> (S, p, n)``: ``f_c = (y_nonlin + delta) / (y_lin + delta)`` (eq. 2.10) per step Mach.

    As in the builder: ``y_nonlin = y - Q0(M)`` on the linear ``Q0`` table
    (``rom.model.q0_at``) and ``y_lin = sum_i (d_i+ H+_i + d_i- H-_i)[inf]``
    from the settled step responses ``settled_plus/minus`` (S, m, p).
    ``outputs`` picks the output columns that drive the stopping rule.
    """
    from ..rom.formulas import correction_factor
    from ..rom.model import q0_at

    cols = None if outputs is None else np.asarray(outputs, dtype=np.int64)

    def targets(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        if n_conditions:
            y0 = q0_at(q0_machs, q0_values, x[:, 0])
        else:
            y0 = np.broadcast_to(q0_values[0], y.shape)
        q = x[:, n_conditions:]
        qp, qm = np.maximum(q, 0.0), np.maximum(-q, 0.0)
        y_lin = np.einsum("ni,sip->snp", qp, settled_plus) + np.einsum("ni,sip->snp", qm, settled_minus)
        fc = correction_factor(y - y0, y_lin, delta)  # (S, n, p), eq. 2.10
        fc = np.swapaxes(fc, 1, 2)
        return fc if cols is None else fc[:, cols]

    return targets
