"""State-space realization of the modal step responses: O(order) per step instead of O(L).

For one mode and one sign (``+`` or ``-``, or one system when ``H- = -H+``)
the sampled step response ``H[n]`` (all channels, settled at ``L-1``) is split
into its settled value and a transient ``e[n] = H[n] - H[L-1]`` that is zero
from ``L-1`` on. The convolution (eq. 2.6) is then exactly

    y[n] = H[L-1] v[n] + sum_k e[k] dv[n-k],      dv[n] = v[n] - v[n-1],

with ``v`` the mode's input (``u+``, ``u-`` or ``u``). Only the transient is
realized: ``e[0]`` is a feedthrough ``D`` and ``e[k] = C A^(k-1) B`` for
``k >= 1`` is identified by Ho-Kalman / ERA from the Hankel matrix of
``e[1], e[2], ...`` (block rows and columns at offsets ``0..L/2``; past 150
of them, a dense head and a geometric tail). Because the realization is driven by ``dv``, a held input reproduces
``H[L-1]`` exactly whatever the fit: long runs do not drift.

Order: the Hankel singular values bound the candidates (``sigma_k > 1e-12
sigma_1``, at most ``max_order``); orders ``0, 1, 2, ...`` are tried in turn,
each one's ERA poles kept if ``|lambda| < 1`` (unstable or marginal poles are
dropped, never clipped) and its output coefficients refitted by least squares
over ``2L`` samples, the settled half included (so the fit must decay there);
the first order whose error meets ``tol`` is kept, so a tighter ``tol`` never
gives a larger error. None meeting it raises :class:`RealizationError`.

Error (``RealizationReport.error``): for every channel,
``max_n |H_hat[n] - H[n]| / peak``, ``H`` held at ``H[L-1]`` past the memory,
``peak = max_n |H[n]|`` of that channel (floored at 1e-8 of the mode's largest
peak); measured over ``2L + 8`` samples by stepping the realization itself,
plus a bound on every later sample. For any input the output error of a mode
is at most that error times ``peak`` times the total variation of ``v``.

Online form: each real pole is one state, each complex pair ``a +- ib`` a
2x2 rotation block; one step is two elementwise products and two sums over
the states, and one row-wise sum per channel (no BLAS, so a run alone and a
run inside ``push_many`` get the same bits).
"""

from __future__ import annotations

import threading
import weakref
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from .convolution import SignedConvolution

__all__ = [
    "RealizationError",
    "RealizationReport",
    "SystemFit",
    "Realization",
    "StateSpaceConvolution",
    "realize",
    "realize_transient",
    "rom_realization",
]

_HANKEL_SIZE = 150  # Hankel block rows and columns at most (dense first half, geometric after)
_SV_FLOOR = 1e-12  # candidate orders: Hankel singular values above this fraction of the largest
_PEAK_FLOOR = 1e-8  # channel peaks below this fraction of the mode's largest count as this


class RealizationError(ValueError):
    """No realization up to the maximum order meets the requested error bound."""


@dataclass(frozen=True)
class RealizationReport:
    """How one mode's response (``sign`` ``"+"``, ``"-"`` or ``"+-"`` for ``H- = -H+``) was realized."""

    mode: int
    sign: str
    order: int  # states (a complex pair counts two)
    error: float  # max relative step-response error (module docstring)
    tol: float
    spectral_radius: float  # largest |pole| kept (0 for order 0)
    dropped_unstable: int  # ERA poles with |lambda| >= 1 left out
    hankel_sv: np.ndarray  # leading Hankel singular values (scaled data)

    @property
    def met(self) -> bool:
        return self.error <= self.tol


@dataclass(frozen=True)
class SystemFit:
    """A realized transient: poles, output coefficients (channels x states), feedthrough, settled value."""

    poles: np.ndarray  # complex (q,): real poles, and one of each conjugate pair (Im > 0)
    coef: np.ndarray  # (C, order): coefficients on the real states, in the order of ``poles``
    feedthrough: np.ndarray  # (C,) e[0]
    settled: np.ndarray  # (C,) H[L-1]
    error: float
    spectral_radius: float
    dropped_unstable: int
    hankel_sv: np.ndarray

    @property
    def order(self) -> int:
        return int(self.coef.shape[1])


def _hankel_indices(L: int, size: int = _HANKEL_SIZE) -> np.ndarray:
    """Hankel row/column offsets: all of ``0..ceil(L/2)`` or, past ``size``, a dense head and a geometric tail."""
    top = (L + 1) // 2
    if top + 1 <= size:
        return np.arange(top + 1)
    head = size // 2
    tail = np.round(np.geomspace(head, top, size - head)).astype(np.int64)
    return np.unique(np.concatenate([np.arange(head), tail]))


def _real_basis(poles: np.ndarray, N: int) -> np.ndarray:
    """Impulse responses of the real states, rows ``n = 1..N-1``: ``lambda^(n-1)``, or its ``Re``, ``Im`` for a pair."""
    k = np.arange(N - 1, dtype=np.float64)[:, None]
    cols = []
    for lam in poles:
        if lam.imag == 0.0:
            cols.append(np.power(lam.real, k))
        else:
            z = np.power(lam, k)
            cols += [z.real, z.imag]
    return np.hstack(cols) if cols else np.zeros((N - 1, 0))


def _tail_bound(poles: np.ndarray, coef: np.ndarray, N: int) -> float:
    """Upper bound of ``|e_hat[n]|`` for every ``n >= N`` (scaled; ``coef`` states x channels; the data are 0 there)."""
    if coef.shape[0] == 0:
        return 0.0
    bound = np.zeros(coef.shape[1])
    j = 0
    for lam in poles:
        r = abs(lam) ** (N - 1)
        if lam.imag == 0.0:
            bound += np.abs(coef[j]) * r
            j += 1
        else:
            bound += np.hypot(coef[j], coef[j + 1]) * r
            j += 2
    return float(bound.max())


def realize_transient(H: np.ndarray, tol: float, max_order: int = 64) -> SystemFit:
    """Realize one step response ``H`` ``(L, C)`` (settled at ``L-1``) to relative error ``tol`` (module docstring).

    Raises :class:`RealizationError` if no order up to ``max_order`` meets ``tol``
    (the message gives the best order and error found).
    """
    H = np.asarray(H, dtype=np.float64)
    if H.ndim != 2 or H.shape[0] < 1:
        raise ValueError(f"a step response must have shape (L, channels), got {H.shape}")
    if not (tol > 0.0):
        raise ValueError(f"the realization tolerance must be > 0, got {tol}")
    L, C = H.shape
    settled = H[-1].copy()
    e = H - settled
    peak = np.abs(H).max(axis=0)
    scale = np.maximum(peak, _PEAK_FLOOR * peak.max()) if peak.max() > 0 else np.ones(C)
    es = e / scale
    N = 2 * L + 8
    target = np.zeros((N - 1, C))  # scaled e[1..N-1]; zero from L-1 on
    target[: L - 1] = es[1:]
    empty = np.zeros(0, dtype=np.complex128)

    def finish(poles, coef_scaled, err, dropped, sv) -> SystemFit:
        rho = float(np.abs(poles).max()) if poles.size else 0.0
        return SystemFit(poles=poles, coef=np.ascontiguousarray((coef_scaled * scale[None, :]).T),
                         feedthrough=e[0].copy(), settled=settled, error=float(err), spectral_radius=rho,
                         dropped_unstable=int(dropped), hankel_sv=sv)

    err0 = float(np.abs(target).max()) if target.size else 0.0
    if err0 <= tol or L <= 2:
        # order 0: the transient is the feedthrough alone (exact when L <= 2)
        return finish(empty, np.zeros((0, C)), err0, 0, np.zeros(0))

    with threadpool_limits(limits=1, user_api="blas"):  # small factorizations: threads only contend
        return _era(es, target, tol, max_order, finish, err0, empty)


def _era(es, target, tol, max_order, finish, err0, empty) -> SystemFit:
    """Orders 1, 2, ... of ERA on the scaled transient ``es`` until one meets ``tol`` (``realize_transient``)."""
    L, C = es.shape
    N = target.shape[0] + 1
    idx = _hankel_indices(L)
    M = np.zeros((2 * idx[-1] + 2, C))
    M[: L - 1] = es[1:]  # M[j] = e[j + 1]
    ij = idx[:, None] + idx[None, :]
    H0 = M[ij].transpose(0, 2, 1).reshape(idx.size * C, idx.size)
    H1 = M[ij + 1].transpose(0, 2, 1).reshape(idx.size * C, idx.size)
    U, s, Vt = np.linalg.svd(H0, full_matrices=False)
    n_max = int(min(max_order, np.count_nonzero(s > _SV_FLOOR * s[0]), idx.size - 1))
    P = U[:, :n_max].T @ H1 @ Vt[:n_max].T
    rs = 1.0 / np.sqrt(s[:n_max])
    sv = s[: min(s.size, 64)].copy()
    best = (err0, empty, np.zeros((0, C)), 0)
    for n in range(1, n_max + 1):
        A = P[:n, :n] * rs[:n, None] * rs[None, :n]
        lam = np.linalg.eigvals(A)
        stable = np.abs(lam) < 1.0
        dropped = int(np.count_nonzero(~stable))
        poles = lam[stable & (lam.imag >= 0.0)]
        poles = poles[np.lexsort((poles.imag, poles.real))]
        Phi = _real_basis(poles, N)
        if Phi.shape[1] == 0:
            continue
        coef = np.linalg.lstsq(Phi, target, rcond=None)[0]
        err = max(float(np.abs(Phi @ coef - target).max()), _tail_bound(poles, coef, N))
        if err < best[0]:
            best = (err, poles, coef, dropped)
        if err <= tol:
            return finish(poles, coef, err, dropped, sv)
    err, poles, coef, dropped = best
    fit = finish(poles, coef, err, dropped, sv)
    raise _NotMet(fit, n_max)


class _NotMet(RealizationError):
    def __init__(self, fit: SystemFit, n_max: int):
        super().__init__(f"the best, of orders 0..{n_max} (the Hankel singular values above {_SV_FLOOR:g} of the "
                         f"largest), has order {fit.order} and relative error {fit.error:.3g}")
        self.fit = fit


class Realization:
    """Realized step responses of ``m`` modes: the systems, their reports, and fresh streaming states."""

    def __init__(self, fits: list[tuple[int, int, SystemFit]], reports: list[RealizationReport],
                 step_plus: np.ndarray, step_minus: np.ndarray):
        self.fits = fits  # (mode, kind 0 = u, 1 = u+, 2 = u-, fit)
        self.reports = tuple(reports)
        self.n_modes, self.length = step_plus.shape[:2]
        self.channels = step_plus.shape[2:]
        self.step_plus, self.step_minus = step_plus, step_minus
        self.order = sum(f.order for _, _, f in fits)
        self._build()

    @property
    def error(self) -> float:
        """The largest relative step-response error over all modes and signs."""
        return max((r.error for r in self.reports), default=0.0)

    @property
    def met(self) -> bool:
        return all(r.met for r in self.reports)

    def _build(self) -> None:
        """The online arrays: every system gets ``P`` slots (a real pole or a conjugate pair each, zero-padded).

        ``F = [x1 (n_in, P) | x2 (n_in, P) | dv (n_in) | v (n_in)]``; slot ``(s, j)`` with pole ``a + ib``
        steps as ``x1' = a x1 - b x2 + dv_s``, ``x2' = a x2 + b x1`` (``b = 0`` and ``x2 = 0`` for a real pole).
        """
        C = int(np.prod(self.channels, dtype=np.int64))
        n_in = len(self.fits)
        P = max((f.poles.size for _, _, f in self.fits), default=0)
        S = n_in * P
        K = 2 * S + 2 * n_in
        full = np.zeros((C, K))
        alpha = np.zeros((2, n_in, P))
        beta = np.zeros((2, n_in, P))
        for s, (_, _, fit) in enumerate(self.fits):
            full[:, 2 * S + s] = fit.feedthrough.reshape(-1)
            full[:, 2 * S + n_in + s] = fit.settled.reshape(-1)
            coef = fit.coef.reshape(C, -1)
            j = 0
            for slot, lam in enumerate(fit.poles):
                col = s * P + slot
                alpha[:, s, slot] = lam.real
                if lam.imag == 0.0:
                    full[:, col] = coef[:, j]
                    j += 1
                else:
                    beta[:, s, slot] = (-lam.imag, lam.imag)
                    full[:, col], full[:, S + col] = coef[:, j], coef[:, j + 1]
                    j += 2
        self._full, self._alpha, self._beta = full, alpha, beta
        self._plan = [(i, k) for i, k, _ in self.fits]
        self._slots = (n_in, P)
        self._K = K

    def convolution(self) -> "StateSpaceConvolution":
        """A new streaming state at rest (shares this realization's arrays)."""
        return StateSpaceConvolution(self)


def realize(step_plus: np.ndarray, step_minus: np.ndarray, tol: float = 1e-6, *, max_order: int = 64,
            strict: bool = True) -> Realization:
    """Realize each mode's ``+`` and ``-`` step responses ``(m, L, *channels)`` (a single system where ``H- = -H+``).

    With ``strict`` a mode that no order up to ``max_order`` realizes within
    ``tol`` raises :class:`RealizationError` naming it; otherwise its best fit is
    kept and its report says ``met = False``.
    """
    sp = np.ascontiguousarray(step_plus, dtype=np.float64)
    sm = np.ascontiguousarray(step_minus, dtype=np.float64)
    if sp.shape != sm.shape or sp.ndim < 2:
        raise ValueError(f"step responses must share a shape (m, L, ...); got {sp.shape} and {sm.shape}")
    fits, reports = [], []
    _realize_modes(sp, sm, tol, max_order, strict, fits, reports)
    real = Realization(fits, reports, sp, sm)
    _measure(real, reports)
    for r in real.reports:
        if strict and not r.met:  # the fit met tol, stepping it (rounding) did not
            raise RealizationError(f"mode {r.mode} ({r.sign} step): the realization of order {r.order} steps to "
                                   f"relative error {r.error:.3g}, above {r.tol:g}")
    return real


def _realize_modes(sp, sm, tol, max_order, strict, fits, reports) -> None:
    m, L = sp.shape[:2]
    for i in range(m):
        Hp, Hm = sp[i].reshape(L, -1), sm[i].reshape(L, -1)
        parts = [(0, "+-", Hp)] if np.array_equal(Hm, -Hp) else [(1, "+", Hp), (2, "-", Hm)]
        for kind, sign, H in parts:
            try:
                fit = realize_transient(H, tol, max_order)
            except _NotMet as e:
                if strict:
                    raise RealizationError(
                        f"mode {i} ({sign} step): no realization up to order {max_order} reproduces the step response "
                        f"within {tol:g} (relative); {e}. Loosen the tolerance, raise the maximum order, or use the "
                        "exact convolution") from None
                fit = e.fit
            fits.append((i, kind, fit))
            reports.append(RealizationReport(i, sign, fit.order, fit.error, tol, fit.spectral_radius,
                                             fit.dropped_unstable, fit.hankel_sv))


def _measure(real: Realization, reports: list[RealizationReport]) -> None:
    """Replace each report's error by the larger of the fit's and the one measured by stepping the realization.

    Every system's unit step (``+1``, or ``-1`` for a ``-`` system) is stepped
    at once through the online arithmetic (``_advance``, as ``push``) for ``2L + 8`` steps.
    """
    L, k = real.length, len(real.fits)
    N = 2 * L + 8
    C = int(np.prod(real.channels, dtype=np.int64))
    conv = real.convolution()
    S2, n_in = 2 * conv._S, conv._n_in
    U = np.zeros((k, real.n_modes))
    for r_i, (i, kind, _) in enumerate(real.fits):
        U[r_i, i] = -1.0 if kind == 2 else 1.0
    V = np.array([conv._inputs(u) for u in U]).reshape(k, n_in)
    F = np.zeros((k, real._K))
    F[:, S2 : S2 + n_in] = V
    F[:, S2 + n_in :] = V
    Y = np.empty((N, k, C))
    for n in range(N):
        _advance(conv, F, Y[n])
        if n == 0:
            F[:, S2 : S2 + n_in] = 0.0
    for r_i, (i, kind, fit) in enumerate(real.fits):
        H = (real.step_minus if kind == 2 else real.step_plus)[i].reshape(L, C)
        peak = np.abs(H).max(axis=0)
        scale = np.maximum(peak, _PEAK_FLOOR * peak.max()) if peak.max() > 0 else np.ones(C)
        want = np.concatenate([H, np.broadcast_to(H[-1], (N - L, C))])
        err = float((np.abs(Y[:, r_i] - want) / scale).max())
        tail = _tail_bound(fit.poles, (fit.coef / scale[:, None]).T, N)
        rep = reports[r_i]
        reports[r_i] = RealizationReport(rep.mode, rep.sign, rep.order, max(rep.error, err, tail), rep.tol,
                                         rep.spectral_radius, rep.dropped_unstable, rep.hankel_sv)
    real.reports = tuple(reports)


def _advance(c0: "StateSpaceConvolution", F: np.ndarray, y: np.ndarray) -> None:
    """One step of ``k`` runs whose ``F`` rows ``(k, K)`` hold their inputs: ``y`` ``(k, C)``, then the states in ``F``.

    The operations of ``StateSpaceConvolution.push`` on stacked rows, so each row gets the bits it gets alone.
    """
    S2 = 2 * c0._S
    np.add.reduce(np.multiply(c0._full, F[:, None, :]), -1, None, y)
    X = F[:, :S2].reshape(F.shape[0], *c0._X.shape)
    T = np.multiply(c0._alpha, X)
    T += np.multiply(c0._beta, X[:, ::-1])
    X[:] = T
    X[:, 0] += F[:, S2 : S2 + c0._n_in, None]


class StateSpaceConvolution:
    """Streaming state of a :class:`Realization`, with :class:`SignedConvolution`'s interface.

    ``push(u)`` consumes modal inputs ``(m,)`` and returns a read-only view of
    ``y[n]`` (shape ``channels``), valid until the next call; ``settled`` is
    the exact settled response (the same arithmetic as ``SignedConvolution``).
    """

    settled = SignedConvolution.settled

    def __init__(self, realization: Realization):
        r = realization
        self.realization = r
        self.n_modes, self.length, self.channels, self.order = r.n_modes, r.length, r.channels, r.order
        self._n_channels = int(np.prod(self.channels, dtype=np.int64))
        self._settled_plus_list = [row.reshape(-1).tolist() for row in r.step_plus[:, -1]]
        self._settled_minus_list = [row.reshape(-1).tolist() for row in r.step_minus[:, -1]]
        self._full, self._alpha, self._beta, self._plan = r._full, r._alpha, r._beta, r._plan
        self._modes_of, self._kinds = [i for i, _ in r._plan], [k for _, k in r._plan]
        n_in, P = r._slots
        self._n_in, self._S = n_in, n_in * P
        self._F = np.zeros(r._K)  # [x1 | x2 | dv | v]
        self._X = self._F[: 2 * self._S].reshape(2, n_in, P)
        self._X_swap = self._X[::-1]
        self._x1 = self._X[0]
        self._dv = self._F[2 * self._S : 2 * self._S + n_in].reshape(n_in, 1)
        self._v = [0.0] * n_in
        self._T = np.empty(r._full.shape)
        self._T1 = np.empty(self._X.shape)
        self._T2 = np.empty(self._X.shape)
        self._y = np.zeros(self._n_channels)
        self._y_view = self._y.reshape(self.channels)
        self.n = 0

    def reset(self) -> None:
        self._F.fill(0.0)
        self._v = [0.0] * self._n_in
        self.n = 0

    def _inputs(self, u) -> list[float]:
        """Each system's input: ``u``, ``u+ = max(u, 0)`` or ``u- = max(-u, 0)`` of its mode."""
        ul = u.tolist() if isinstance(u, np.ndarray) else [float(x) for x in u]
        return [(x if x > 0.0 else 0.0) if k == 1 else (-x if x < 0.0 else 0.0) if k == 2 else x
                for x, k in zip([ul[i] for i in self._modes_of], self._kinds)]

    def push(self, u: np.ndarray) -> np.ndarray:
        """Advance one step with modal inputs ``u`` (shape ``(m,)``); return ``y[n]``."""
        v = self._inputs(u)
        self._F[2 * self._S :] = [a - b for a, b in zip(v, self._v)] + v
        self._v = v
        # y[n] = C x[n] + D dv[n] + H_inf v[n]; then x[n+1] = alpha x + beta x_swapped + (dv, 0)
        np.multiply(self._full, self._F, out=self._T)
        np.add.reduce(self._T, -1, None, self._y)
        np.multiply(self._alpha, self._X, out=self._T1)
        np.multiply(self._beta, self._X_swap, out=self._T2)
        np.add(self._T1, self._T2, out=self._X)
        np.add(self._x1, self._dv, out=self._x1)
        self.n += 1
        return self._y_view

    @staticmethod
    def push_many(convs: list["StateSpaceConvolution"], Q: np.ndarray, y: np.ndarray) -> None:
        """``push`` of row ``j`` of ``Q`` ``(k, m)`` into ``convs[j]`` (one realization), all rows at once.

        The same elementwise operations as ``push`` on stacked states, so each
        row gets the bits it gets pushed alone; ``y`` ``(k, channels)`` flattened
        receives ``y[n]`` of each row.
        """
        c0 = convs[0]
        S2 = 2 * c0._S
        F = np.stack([c._F for c in convs])
        V = [c._inputs(q) for c, q in zip(convs, Q)]
        F[:, S2:] = [[a - b for a, b in zip(v, c._v)] + v for v, c in zip(V, convs)]
        _advance(c0, F, y)
        for j, c in enumerate(convs):
            c._F[:] = F[j]
            c._v = V[j]
            c.n += 1

    def state(self) -> dict[str, np.ndarray]:
        """``lags``: the states then the last inputs; ``load_state`` restores them exactly."""
        return {"lags": np.concatenate([self._F[: 2 * self._S], np.array(self._v)]),
                "n": np.array(self.n, dtype=np.int64)}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        lags = np.asarray(state["lags"], dtype=np.float64)
        want = (2 * self._S + self._n_in,)
        if lags.shape != want:
            raise ValueError(f"state-space convolution state has shape {lags.shape}, expected {want}")
        self._F.fill(0.0)
        self._F[: 2 * self._S] = lags[: 2 * self._S]
        self._v = lags[2 * self._S :].tolist()
        self.n = int(state["n"])


_CACHE: "weakref.WeakKeyDictionary" = weakref.WeakKeyDictionary()
_CACHE_LOCK = threading.Lock()


def rom_realization(rom, tol: float = 1e-6, max_order: int = 64) -> Realization:
    """The realization of ``rom``'s step responses (channels: step Mach x output), once per ROM object and setting."""
    key = (float(tol), int(max_order))
    with _CACHE_LOCK:
        per = _CACHE.setdefault(rom, {})
        real = per.get(key)
        if real is None:
            real = realize(rom.step_plus.transpose(1, 2, 0, 3), rom.step_minus.transpose(1, 2, 0, 3), tol,
                           max_order=max_order)
            per[key] = real
    return real
