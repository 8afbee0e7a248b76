"""The ROM's own formulas, declared once and compiled: every caller (builder, sampling, evaluator kernel) uses these.

Each is plain IEEE arithmetic in a fixed order (numba, no fast-math, so no
fused multiply-add), callable from Python on arrays and from compiled code on
scalars, with the same bits either way.
"""

from __future__ import annotations

import numpy as np
from numba import njit, vectorize

__all__ = ["correction_factor", "corrected", "interval", "interp_row", "interp_rows", "region_index"]


@vectorize(["float64(float64, float64, float64)"], cache=True)
def correction_factor(y_offset, y_lin, delta):  # pragma: no cover - compiled
    """``f_c = (y_nonlin + delta) / (y_lin + delta)`` (eq. 2.10, shifted by ``delta`` as in app. C)."""
    return (y_offset + delta) / (y_lin + delta)


@vectorize(["float64(float64, float64, float64)"], cache=True)
def corrected(fc, y_conv, delta):  # pragma: no cover - compiled
    """``y_corr = f_c (y_conv + delta) - delta`` (eq. C.4)."""
    return fc * (y_conv + delta) - delta


@njit(cache=True, nogil=True)
def interval(grid, x):  # pragma: no cover - compiled
    """``j`` with ``grid[j] <= x < grid[j + 1]``, clipped to ``[0, len(grid) - 2]`` (``len(grid) >= 2``)."""
    lo, hi = 0, grid.size  # bisect_right
    while lo < hi:
        mid = (lo + hi) // 2
        if x < grid[mid]:
            hi = mid
        else:
            lo = mid + 1
    j = lo - 1
    if j < 0:
        j = 0
    if j > grid.size - 2:
        j = grid.size - 2
    return j


@njit(cache=True, nogil=True)
def region_index(edges, x):  # pragma: no cover - compiled
    """The Mach region of ``x`` between ``edges`` ``(R + 1,)``; outside them the nearest end region."""
    if edges.size <= 2:
        return 0
    return interval(edges, x)


@njit(cache=True, nogil=True)
def interp_row(xp, fp, x, extrapolate, out):  # pragma: no cover - compiled
    """``Q0(x)`` piecewise linear over the table ``xp`` ``(G,)``, ``fp`` ``(G, p)`` into ``out`` ``(p,)``.

    numpy's ``interp`` arithmetic, ``fp[j] + slope (x - xp[j])`` with
    ``slope = (fp[j+1] - fp[j]) / (xp[j+1] - xp[j])``, its branches (``x`` on a
    node gives the node's value; a NaN from infinite values is retried from the
    other end), and its ends: outside the table the end values, or with
    ``extrapolate`` the end segments continued.
    """
    G = xp.size
    if G == 1:
        out[:] = fp[0]
        return
    if x != x:  # numpy: a NaN query gives NaN (with two or more nodes)
        out[:] = x
        return
    if not extrapolate:
        if x < xp[0]:
            out[:] = fp[0]
            return
        if x >= xp[G - 1]:
            out[:] = fp[G - 1]
            return
    j = interval(xp, x)
    if x == xp[j]:  # numpy's exact-node branch: keeps the node's value (a -0.0, an inf) as it is
        for k in range(out.size):
            out[k] = fp[j, k]
        return
    for k in range(out.size):
        slope = (fp[j + 1, k] - fp[j, k]) / (xp[j + 1] - xp[j])
        v = slope * (x - xp[j]) + fp[j, k]
        if v != v:  # numpy's fallbacks when a value is infinite: from the other end, then the common value
            v = slope * (x - xp[j + 1]) + fp[j + 1, k]
            if v != v and fp[j, k] == fp[j + 1, k]:
                v = fp[j, k]
        out[k] = v


@njit(cache=True, nogil=True)
def interp_rows(xp, fp, x, extrapolate):  # pragma: no cover - compiled
    """:func:`interp_row` at every ``x`` ``(N,)``: ``(N, p)``."""
    out = np.empty((x.size, fp.shape[1]))
    for i in range(x.size):
        interp_row(xp, fp, x[i], extrapolate, out[i])
    return out
