"""The ROM's correction-factor kriging surfaces (Skujins 2013, sec. 2.3): their data, checks and storage.

``KrigingSurfaces`` holds the fitted state of ``p`` smt ``KRG`` models that share
one set of training inputs, as plain arrays (the ROM file's ``to_arrays`` /
``from_arrays``), and evaluates the kriging predictor (eq. 2.13) and its mean
squared error (eq. 2.21) without smt, in numpy: the build (fits, training
features, variances) and the tests' oracle use these; a served step evaluates
the same formula in the compiled kernel (``online/kernel.py``).

Determinism: a query point gets the same bits whether it is evaluated alone
(``predict_into``) or as any row of any batch (``predict``). Every step is an
elementwise ufunc or a sum (``np.add.reduce``, pairwise) over a C-contiguous
last axis, done in the same order on both paths; nothing goes through BLAS.

Agreement with smt: the correlation vector ``r(x)`` is bit-identical to smt's
(for d < 8, where numpy's sum over smt's length-d axis is sequential); the
final reduction ``r(x)^T gamma`` is a pairwise sum where smt calls BLAS.
For ill-conditioned fits (squared-exponential kernels on smooth data, where
``sum |r_i gamma_i|`` reaches 1e9) no two summation orders agree beyond
``~eps * y_std * sum |r_i gamma_i|``; smt's own predictions of a point alone
and inside a batch differ by that much too. ``rounding_scale`` returns it.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from scipy import linalg

__all__ = ["KrigingSurfaces", "KrigingWorkspace", "POLYS", "CORRS", "FORMAT_VERSION"]

POLYS = ("constant", "linear")
CORRS = ("squar_exp", "abs_exp", "pow_exp")
FORMAT_VERSION = 1

_FLOAT_FIELDS = (
    "x_train",
    "y_train",
    "x_offset",
    "x_scale",
    "y_mean",
    "y_std",
    "theta",
    "beta",
    "gamma",
    "sigma2",
)
_ARRAY_KEYS = _FLOAT_FIELDS + ("nugget", "power", "poly", "corr", "format_version")
_BLOCK_ELEMENTS = 1 << 18


class KrigingWorkspace:
    """Preallocated buffers (and views of them) for ``KrigingSurfaces.predict_into``."""

    __slots__ = ("xs", "xs_col", "f", "f_tail", "dx", "dx3", "terms", "term_rows", "arg", "ftmp", "acc")

    def __init__(self, n: int, d: int, p: int, k: int):
        self.xs = np.zeros(d)
        self.xs_col = self.xs.reshape(d, 1)
        self.f = np.ones(k)
        self.f_tail = self.f[1:]
        self.dx = np.zeros((d, n))
        self.dx3 = self.dx.reshape(d, 1, n)
        self.terms = np.zeros((d, p, n))
        self.term_rows = tuple(self.terms[i] for i in range(d))
        self.arg = np.zeros((p, n))
        self.ftmp = np.zeros((p, k))
        self.acc = np.zeros(p)


def _as_float_array(name: str, value: Any, ndim: int) -> np.ndarray:
    a = np.asarray(value)
    if a.dtype != np.float64:
        raise ValueError(f"kriging '{name}' must be float64, got dtype {a.dtype}")
    if a.ndim != ndim:
        raise ValueError(f"kriging '{name}' must be {ndim}-D, got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"kriging '{name}' has non-finite values (NaN or Inf)")
    out = np.array(a, dtype=np.float64, order="C", copy=True)
    out.flags.writeable = False
    return out


def _as_str(name: str, value: Any) -> str:
    if isinstance(value, str):
        return value
    a = np.asarray(value)
    if a.dtype.kind != "U" or a.ndim != 0:
        raise ValueError(f"kriging '{name}' must be a str or a 0-d unicode array, got {a.dtype} of shape {a.shape}")
    return str(a[()])


def _as_scalar(name: str, value: Any) -> float:
    a = np.asarray(value)
    if a.ndim != 0 or a.dtype.kind not in "fiu":
        raise ValueError(f"kriging '{name}' must be a real scalar, got {a.dtype} of shape {a.shape}")
    v = float(a)
    if not np.isfinite(v):
        raise ValueError(f"kriging '{name}' must be finite, got {v}")
    return v


@dataclass(frozen=True, eq=False)
class KrigingSurfaces:
    """p kriging surfaces sharing one set of n training points in d dimensions.

    The state is smt ``KRG``'s after training, one model per output: inputs are
    standardised as ``(x - x_offset) / x_scale``, outputs as
    ``(y - y_mean) / y_std``; ``beta``, ``gamma`` and ``theta`` are in those
    standardised units, ``sigma2`` already in output units (smt scales it by
    ``y_std**2`` when it fits, not when it predicts). ``nugget`` is added to the
    diagonal of R only (smt's ``nugget`` option); ``power`` is the kernel
    exponent (2 for ``squar_exp``, 1 for ``abs_exp``, required for ``pow_exp``).
    """

    x_train: np.ndarray  # (n, d) raw training inputs
    y_train: np.ndarray  # (p, n) training values
    x_offset: np.ndarray  # (d,)
    x_scale: np.ndarray  # (d,)
    y_mean: np.ndarray  # (p,)
    y_std: np.ndarray  # (p,)
    theta: np.ndarray  # (p, d)
    beta: np.ndarray  # (p, k): k = 1 constant, d + 1 linear
    gamma: np.ndarray  # (p, n)
    sigma2: np.ndarray  # (p,)
    nugget: float
    poly: str
    corr: str
    power: float | None = None

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        ndims = dict(x_train=2, y_train=2, x_offset=1, x_scale=1, y_mean=1, y_std=1, theta=2, beta=2, gamma=2, sigma2=1)
        for name in _FLOAT_FIELDS:
            set_(self, name, _as_float_array(name, getattr(self, name), ndims[name]))
        poly, corr = _as_str("poly", self.poly), _as_str("corr", self.corr)
        if poly not in POLYS:
            raise ValueError(f"kriging 'poly' must be one of {POLYS}, got {poly!r}")
        if corr not in CORRS:
            raise ValueError(f"kriging 'corr' must be one of {CORRS}, got {corr!r}")
        implied = {"squar_exp": 2.0, "abs_exp": 1.0}.get(corr)
        power = implied if self.power is None else _as_scalar("power", self.power)
        if power is None:
            raise ValueError("kriging 'power' is required for corr 'pow_exp'")
        if implied is not None and power != implied:
            raise ValueError(f"kriging corr {corr!r} has power {implied}, got {power}")
        if not 0.0 < power <= 2.0:
            raise ValueError(f"kriging 'power' must be in (0, 2], got {power}")
        nugget = _as_scalar("nugget", self.nugget)
        if nugget < 0.0:
            raise ValueError(f"kriging 'nugget' must be >= 0, got {nugget}")
        set_(self, "poly", poly)
        set_(self, "corr", corr)
        set_(self, "power", power)
        set_(self, "nugget", nugget)

        n, d = self.x_train.shape
        p = self.y_train.shape[0]
        k = 1 if poly == "constant" else d + 1
        if n < 1 or d < 1 or p < 1:
            raise ValueError(
                f"kriging needs n, d, p >= 1, got x_train {self.x_train.shape}, y_train {self.y_train.shape}"
            )
        expected = dict(
            y_train=(p, n), x_offset=(d,), x_scale=(d,), y_mean=(p,), y_std=(p,),
            theta=(p, d), beta=(p, k), gamma=(p, n), sigma2=(p,),
        )  # fmt: skip
        for name, shape in expected.items():
            got = getattr(self, name).shape
            if got != shape:
                raise ValueError(
                    f"kriging '{name}' has shape {got}, expected {shape} "
                    f"(n={n} points, d={d} inputs, p={p} outputs, poly {poly!r})"
                )
        for name in ("x_scale", "y_std", "theta"):
            if not np.all(getattr(self, name) > 0.0):
                raise ValueError(f"kriging '{name}' must be > 0")
        if not np.all(self.sigma2 >= 0.0):
            raise ValueError("kriging 'sigma2' must be >= 0")

        x_norm = (self.x_train - self.x_offset) / self.x_scale
        xn_t = np.ascontiguousarray(x_norm.T)
        weights = np.ascontiguousarray(np.broadcast_to((-self.theta).T[:, :, None], (d, p, n)))
        for a in (x_norm, xn_t, weights):
            a.flags.writeable = False
        set_(self, "_x_norm", x_norm)
        set_(self, "_xn_t", xn_t)
        set_(self, "_weights", weights)
        set_(self, "_gamma3", self.gamma.reshape(1, p, n))
        set_(self, "_beta0", np.ascontiguousarray(self.beta[:, 0]))
        set_(self, "_shape", (n, d, p, k))
        set_(self, "_square", power == 2.0)
        set_(self, "_factors", None)

    def __repr__(self) -> str:
        n, d, p, _ = self._shape
        return f"KrigingSurfaces(n={n}, d={d}, p={p}, corr={self.corr!r}, power={self.power}, poly={self.poly!r})"

    # -- sizes -----------------------------------------------------------------
    @property
    def n_points(self) -> int:
        return self._shape[0]

    @property
    def n_inputs(self) -> int:
        return self._shape[1]

    @property
    def n_outputs(self) -> int:
        return self._shape[2]

    # -- predictor (eq. 2.13) ----------------------------------------------------
    def workspace(self) -> KrigingWorkspace:
        """Buffers for ``predict_into``; one per caller thread."""
        n, d, p, k = self._shape
        return KrigingWorkspace(n, d, p, k)

    def _distance_power(self, dx: np.ndarray) -> None:
        if self.power == 2.0:
            np.multiply(dx, dx, out=dx)
        else:
            np.abs(dx, out=dx)
            if self.power != 1.0:
                np.power(dx, self.power, out=dx)

    def predict_into(self, x_row: np.ndarray, out: np.ndarray, work: KrigingWorkspace) -> None:
        """Kriging predictor (eq. 2.13) at one point ``x_row`` (d,) into ``out`` (p,).

        ``y = y_mean + y_std * (f(x)^T beta + r(x)^T gamma)`` in smt's scaling,
        ``r_i(x) = exp(-sum_k theta_k |x_k - x_ik|^power)`` on standardised inputs.
        No checks and no array allocations: ``x_row`` must be float64 (d,),
        ``out`` float64 (p,), ``work`` from ``self.workspace()``.
        """
        np.subtract(x_row, self.x_offset, work.xs)
        np.divide(work.xs, self.x_scale, work.xs)
        dx = work.dx
        np.subtract(work.xs_col, self._xn_t, dx)
        if self._square:
            np.multiply(dx, dx, dx)
        else:
            self._distance_power(dx)
        np.multiply(self._weights, work.dx3, work.terms)
        rows, arg = work.term_rows, work.arg
        if len(rows) == 1:
            np.copyto(arg, rows[0])
        else:
            np.add(rows[0], rows[1], arg)
            for i in range(2, len(rows)):
                np.add(arg, rows[i], arg)
        np.exp(arg, arg)
        np.multiply(arg, self.gamma, arg)
        np.add.reduce(arg, -1, None, work.acc)
        if self._shape[3] == 1:
            np.add(self._beta0, work.acc, out)
        else:
            np.copyto(work.f_tail, work.xs)
            np.multiply(self.beta, work.f, work.ftmp)
            np.add.reduce(work.ftmp, -1, None, out)
            np.add(out, work.acc, out)
        np.multiply(self.y_std, out, out)
        np.add(self.y_mean, out, out)

    def _check_x(self, x: Any) -> np.ndarray:
        x = np.ascontiguousarray(x, dtype=np.float64)
        d = self._shape[1]
        if x.ndim != 2 or x.shape[1] != d:
            raise ValueError(f"kriging query points must have shape (B, {d}), got {x.shape}")
        return x

    def _block_rows(self) -> int:
        n, d, p, _ = self._shape
        return max(1, _BLOCK_ELEMENTS // (d * p * n))

    def _correlations(self, xs: np.ndarray) -> np.ndarray:
        """r (b, p, n) at standardised points ``xs`` (b, d), with the operations of ``predict_into``."""
        n, d, p, _ = self._shape
        dx = np.subtract(xs[:, :, None, None], self._xn_t[None, :, None, :])
        self._distance_power(dx)
        terms = np.multiply(self._weights, dx)
        arg = np.empty((xs.shape[0], p, n))
        if d == 1:
            np.copyto(arg, terms[:, 0])
        else:
            np.add(terms[:, 0], terms[:, 1], arg)
            for i in range(2, d):
                np.add(arg, terms[:, i], arg)
        np.exp(arg, arg)
        return arg

    def predict(self, x: Any) -> np.ndarray:
        """Kriging predictor (eq. 2.13) at ``x`` (B, d) -> (B, p); row i has the bits of ``predict_into(x[i])``."""
        x = self._check_x(x)
        p, k = self._shape[2:]
        B = x.shape[0]
        out = np.empty((B, p))
        step = self._block_rows()
        for b0 in range(0, B, step):
            xb = x[b0 : b0 + step]
            b = xb.shape[0]
            xs = np.subtract(xb, self.x_offset)
            np.divide(xs, self.x_scale, xs)
            r = self._correlations(xs)
            np.multiply(r, self._gamma3, r)
            acc = np.add.reduce(r, -1)
            ob = out[b0 : b0 + b]
            if k == 1:
                np.add(self._beta0, acc, ob)
            else:
                f = np.ones((b, 1, k))
                f[:, 0, 1:] = xs
                np.add.reduce(np.multiply(self.beta, f), -1, None, ob)
                np.add(ob, acc, ob)
            np.multiply(self.y_std, ob, ob)
            np.add(self.y_mean, ob, ob)
        return out

    def rounding_scale(self, x: Any) -> np.ndarray:
        """``eps * y_std * sum_i |r_i(x) gamma_i|`` (B, p): the size of rounding noise in ``predict``.

        Any two summation orders of ``r^T gamma`` (smt's BLAS, this pairwise sum)
        may differ by a small multiple of this; a large value flags an
        ill-conditioned correlation matrix.
        """
        x = self._check_x(x)
        r = self._correlations((x - self.x_offset) / self.x_scale)
        return np.finfo(np.float64).eps * self.y_std * np.sum(np.abs(r * self._gamma3), axis=-1)

    # -- mean squared error (eq. 2.21) -----------------------------------------
    def _regression(self, x_norm: np.ndarray) -> np.ndarray:
        if self.poly == "constant":
            return np.ones((x_norm.shape[0], 1))
        return np.hstack([np.ones((x_norm.shape[0], 1)), x_norm])

    def _get_factors(self) -> tuple:
        factors = self._factors
        if factors is None:
            n, d, p, _ = self._shape
            xn = self._x_norm
            F = self._regression(xn)
            dx = np.empty((n, n))
            factors = []
            for j in range(p):
                arg = np.zeros((n, n))
                for i in range(d):
                    np.subtract(xn[:, i : i + 1], xn[:, i], out=dx)
                    self._distance_power(dx)
                    dx *= -self.theta[j, i]
                    arg += dx
                R = np.exp(arg)
                np.fill_diagonal(R, 1.0 + self.nugget)
                C = linalg.cholesky(R, lower=True)
                Ft = linalg.solve_triangular(C, F, lower=True)
                G = linalg.qr(Ft, mode="economic")[1]
                factors.append((C, Ft, G))
            factors = tuple(factors)
            object.__setattr__(self, "_factors", factors)
        return factors

    def variance(self, x: Any) -> np.ndarray:
        """Kriging mean squared error (eq. 2.21) at ``x`` (B, d) -> (B, p).

        ``s^2 = sigma2 (1 - r^T R^-1 r + u^T (F^T R^-1 F)^-1 u)``, ``u = F^T R^-1 r - f``,
        clipped at 0 as smt does. The Cholesky factor of R and the QR of
        ``C^-1 F`` are rebuilt from ``x_train``, ``theta`` and ``nugget`` on the
        first call and cached. smt 2.15's ``predict_variances`` solves with the
        upper triangle of ``G^T`` (i.e. only ``diag(G)``); this uses the lower
        triangle, so both agree for ``poly="constant"`` and this one is eq. 2.21
        for ``poly="linear"``.
        """
        x = self._check_x(x)
        xs = (x - self.x_offset) / self.x_scale
        f = self._regression(xs)
        r = self._correlations(xs)
        s2 = np.empty((x.shape[0], self._shape[2]))
        for j, (C, Ft, G) in enumerate(self._get_factors()):
            rt = linalg.solve_triangular(C, r[:, j, :].T, lower=True, check_finite=False)
            u = linalg.solve_triangular(G.T, Ft.T @ rt - f.T, lower=True, check_finite=False)
            s2[:, j] = self.sigma2[j] * (1.0 - (rt**2.0).sum(axis=0) + (u**2.0).sum(axis=0))
        s2[s2 < 0.0] = 0.0
        return s2

    # -- storage -----------------------------------------------------------------
    def to_arrays(self) -> dict[str, np.ndarray]:
        """All state as numpy arrays (no pickle needed: ``np.savez(..., allow_pickle=False)`` works).

        Float fields keep their shapes; ``nugget`` and ``power`` are 0-d float64,
        ``poly`` and ``corr`` 0-d unicode arrays, ``format_version`` 0-d int64.
        ``from_arrays(s.to_arrays())`` reproduces ``s`` bit for bit. No n x n
        matrix is stored.
        """
        arrays = {name: getattr(self, name).copy() for name in _FLOAT_FIELDS}
        arrays["nugget"] = np.array(self.nugget, dtype=np.float64)
        arrays["power"] = np.array(self.power, dtype=np.float64)
        arrays["poly"] = np.array(self.poly, dtype=np.str_)
        arrays["corr"] = np.array(self.corr, dtype=np.str_)
        arrays["format_version"] = np.array(FORMAT_VERSION, dtype=np.int64)
        return arrays

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, Any]) -> "KrigingSurfaces":
        """Rebuild from ``to_arrays`` output (a dict or an ``np.load``-ed npz); raises ValueError on bad input."""
        keys = set(arrays.keys())
        missing = [k for k in _ARRAY_KEYS if k not in keys]
        if missing:
            raise ValueError(f"kriging arrays are missing {', '.join(missing)}")
        extra = sorted(keys - set(_ARRAY_KEYS))
        if extra:
            raise ValueError(f"kriging arrays have unknown entries {', '.join(extra)}")
        version = np.asarray(arrays["format_version"])
        if version.ndim != 0 or version.dtype.kind not in "iu" or int(version) != FORMAT_VERSION:
            raise ValueError(f"kriging arrays have format_version {version!r}, this code reads {FORMAT_VERSION}")
        return cls(
            **{name: arrays[name] for name in _FLOAT_FIELDS},
            nugget=_as_scalar("nugget", arrays["nugget"]),
            poly=_as_str("poly", arrays["poly"]),
            corr=_as_str("corr", arrays["corr"]),
            power=_as_scalar("power", arrays["power"]),
        )
