"""The ROM's own formulas, declared once and compiled: every caller (builder, sampling, evaluator kernel) uses these.

Each is plain IEEE arithmetic in a fixed order (numba, no fast-math, so no
fused multiply-add), callable from Python on arrays and from compiled code on
scalars, with the same bits either way.
"""

from __future__ import annotations

import numpy as np
from numba import njit, vectorize

__all__ = ["correction_factor", "corrected", "corrected_into", "interval", "interp_row", "interp_rows", "region_index",
           "blend_weights_into"]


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


@njit(cache=True, nogil=True)
def corrected_into(fc, y_conv, delta, out):  # pragma: no cover - compiled
    """:func:`corrected` (eq. C.4) elementwise over ``(p,)`` arrays into ``out``, for compiled callers."""
    for j in range(out.size):
        out[j] = fc[j] * (y_conv[j] + delta[j]) - delta[j]


@njit(cache=True, nogil=True)
def blend_weights_into(machs, mach, nearest, out):  # pragma: no cover - compiled
    """Blend weights over the step-response Machs ``machs`` (sorted, ``(S,)``) at ``mach`` into ``out`` (sec. 5.4).

    Method 1 (``nearest`` false): ``(L2/L, L1/L)`` on the two neighbours, ``L1 = M - Ms1``,
    ``L2 = Ms2 - M``; Method 2: 1 on the nearest (ties to the lower). Outside the range: the nearest end.
    """
    S = machs.size
    for s in range(S):
        out[s] = 0.0
    if S == 1 or mach <= machs[0]:
        out[0] = 1.0
        return
    if mach >= machs[S - 1]:
        out[S - 1] = 1.0
        return
    j = 0  # machs[j-1] <= mach < machs[j]
    while machs[j] <= mach:
        j += 1
    lo, hi = machs[j - 1], machs[j]
    if nearest:
        if (mach - lo) <= (hi - mach):
            out[j - 1] = 1.0
        else:
            out[j] = 1.0
        return
    span = hi - lo
    out[j - 1] = (hi - mach) / span
    out[j] = (mach - lo) / span
