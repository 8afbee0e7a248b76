"""Causal, sign-aware discrete convolution of modal step responses (seed sec. 2.2).

The discrete Duhamel sum (the intended form of eq. 2.6)

    y_i[n] = sum_{k=1..n} (u_i[k] - u_i[k-1]) H_i[n-k],      u_i[0] = 0

with a response that has settled after ``L`` samples (``H[j] = H[L-1]`` for
``j >= L``) is the finite impulse response

    y_i[n] = sum_{j=0..L-1} g_i[j] u_i[n-j],   g[0] = H[0],  g[j] = H[j] - H[j-1],

so a step costs O(L) whatever the run length. Asymmetry (eqs. 2.7-2.8) is
handled causally: each mode's input is split into ``u = u+ - u-`` with
``u+ = max(u, 0)`` and ``u- = max(-u, 0)``; ``u+`` is convolved with the
response to a +1 step and ``u-`` with the response to a -1 step. This is exact
for steps of either sign, continuous in ``u``, and reduces to plain linear
superposition when ``H- = -H+``.

The sum is evaluated in *scatter* form: when ``u[n]`` arrives, ``u[n] g[j]`` is
added to the accumulator of output ``n + j``. Every operation is elementwise,
so the bits of ``y[n]`` depend only on the inputs, never on batch shapes or
memory alignment: a streamed run, a batch run and a served run agree exactly.
"""

from __future__ import annotations

import numpy as np

__all__ = ["impulse_coefficients", "SignedConvolution"]


def impulse_coefficients(step: np.ndarray) -> np.ndarray:
    """``g[j] = H[j] - H[j-1]`` (``H[-1] = 0``) along axis 1 of ``step`` ``(m, L, ...)``."""
    g = np.empty_like(step)
    g[:, 0] = step[:, 0]
    np.subtract(step[:, 1:], step[:, :-1], out=g[:, 1:])
    return g


class SignedConvolution:
    """Streaming state of the sign-aware convolution for ``m`` modes.

    ``step_plus`` and ``step_minus`` have shape ``(m, L, *channels)``: the
    response offsets (``Q - Q0``) to a +1 and to a -1 step of each mode, for
    every channel (e.g. every step-response Mach and output). ``push(u)``
    consumes one time step of modal inputs ``(m,)`` and returns a read-only
    view of ``y[n]`` with shape ``channels``, valid until the next call.
    """

    def __init__(self, step_plus: np.ndarray, step_minus: np.ndarray):
        if step_plus.shape != step_minus.shape or step_plus.ndim < 2:
            raise ValueError(
                f"step responses must share a shape (m, L, ...); got {step_plus.shape} and {step_minus.shape}"
            )
        self.n_modes, self.length = step_plus.shape[:2]
        self.channels = step_plus.shape[2:]
        self._g_plus = np.ascontiguousarray(impulse_coefficients(np.asarray(step_plus, dtype=np.float64)))
        self._g_minus = np.ascontiguousarray(impulse_coefficients(np.asarray(step_minus, dtype=np.float64)))
        self._n_channels = int(np.prod(self.channels, dtype=np.int64))
        self._settled_plus_list = [row.reshape(-1).tolist() for row in np.asarray(step_plus, dtype=np.float64)[:, -1]]
        self._settled_minus_list = [row.reshape(-1).tolist() for row in np.asarray(step_minus, dtype=np.float64)[:, -1]]
        L = self.length
        # lag-indexed window acc[w : w + L] inside a buffer twice as long;
        # slid by one each step and folded back every L steps (amortized O(1))
        self._acc = np.zeros((2 * L, *self.channels))
        self._tmp = np.empty((L, *self.channels))
        self._y = np.zeros(self.channels)
        self._w = 0
        self.n = 0

    def reset(self) -> None:
        self._acc.fill(0.0)
        self._w = 0
        self.n = 0

    def push(self, u: np.ndarray) -> np.ndarray:
        """Advance one step with modal inputs ``u`` (shape ``(m,)``); return ``y[n]``."""
        L, w = self.length, self._w
        window = self._acc[w : w + L]
        tmp = self._tmp
        for i in range(self.n_modes):
            ui = float(u[i])
            if ui > 0.0:
                np.multiply(self._g_plus[i], ui, out=tmp)
                np.add(window, tmp, out=window)
            elif ui < 0.0:
                np.multiply(self._g_minus[i], -ui, out=tmp)
                np.add(window, tmp, out=window)
        np.copyto(self._y, self._acc[w])
        self.n += 1
        if w + 1 == L:
            # the next window [L, 2L) moves to the front; slots past it stay zero
            self._acc[:L] = self._acc[L:]
            self._acc[L:] = 0.0
            self._w = 0
        else:
            self._w = w + 1
        return self._y

    def settled(self, u: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """``y_lin = sum_i (u+_i H+_i[inf] + u-_i H-_i[inf])``: the settled linear response to a held ``u``.

        Plain float arithmetic over the (few) channels: for small arrays it is
        several times cheaper than numpy calls, and it is the same IEEE
        arithmetic (products, then sums in mode order).
        """
        acc = [0.0] * self._n_channels
        for i in range(self.n_modes):
            ui = float(u[i])
            if ui > 0.0:
                h = self._settled_plus_list[i]
            elif ui < 0.0:
                ui = -ui
                h = self._settled_minus_list[i]
            else:
                continue
            acc = [a + ui * hk for a, hk in zip(acc, h)]
        if out is None:
            out = np.empty(self.channels)
        out.reshape(-1)[:] = acc
        return out

    def state(self) -> dict[str, np.ndarray]:
        """The streaming state as arrays (for snapshots); ``load_state`` restores it exactly."""
        L = self.length
        lags = np.ascontiguousarray(self._acc[self._w : self._w + L])
        return {"lags": lags, "n": np.array(self.n, dtype=np.int64)}

    def load_state(self, state: dict[str, np.ndarray]) -> None:
        lags = np.asarray(state["lags"], dtype=np.float64)
        if lags.shape != (self.length, *self.channels):
            raise ValueError(f"convolution state has shape {lags.shape}, expected {(self.length, *self.channels)}")
        self._acc.fill(0.0)
        self._acc[: self.length] = lags
        self._w = 0
        self.n = int(state["n"])
