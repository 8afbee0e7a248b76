"""Correction-factor sampling points (seed sec. 2.3.2): a Latin hypercube over the
box, plus points at zero modal amplitude spread along the conditions (where
``f_c = 1`` exactly, anchoring the surfaces)."""

from __future__ import annotations

import numpy as np

__all__ = ["sample_points", "latin_hypercube"]


def latin_hypercube(lo: np.ndarray, hi: np.ndarray, n: int, *, criterion: str = "maximin", seed: int = 1) -> np.ndarray:
    """``n`` Latin-hypercube points in the box ``[lo, hi]`` (smt ``LHS``); degenerate dimensions are held at ``lo``."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    x = np.repeat(lo[None, :], n, axis=0)
    live = hi > lo
    if n == 0 or not live.any():
        return x
    from smt.sampling_methods import LHS

    crit = {"correlation": "corr"}.get(criterion, criterion)
    sampler = LHS(xlimits=np.stack([lo[live], hi[live]], axis=1), criterion=crit, seed=seed)
    x[:, live] = sampler(n)
    return x


def sample_points(
    lo: np.ndarray,
    hi: np.ndarray,
    *,
    n_conditions: int,
    n_lhs: int,
    n_zero: int,
    criterion: str = "maximin",
    seed: int = 1,
) -> np.ndarray:
    """Latin-hypercube points followed by ``n_zero`` zero-amplitude points; rows are (conditions..., modes...)."""
    lo = np.asarray(lo, dtype=np.float64)
    hi = np.asarray(hi, dtype=np.float64)
    x = latin_hypercube(lo, hi, n_lhs, criterion=criterion, seed=seed)
    if n_zero > 0:
        z = np.zeros((n_zero, lo.size))
        zero_q = np.clip(0.0, lo[n_conditions:], hi[n_conditions:])
        z[:, n_conditions:] = zero_q
        if n_conditions:
            z[:, :n_conditions] = latin_hypercube(lo[:n_conditions], hi[:n_conditions], n_zero, criterion="center", seed=seed)
            if n_zero > 1:
                z[:, 0] = np.linspace(lo[0], hi[0], n_zero)  # evenly along the blend condition
        x = np.concatenate([x, z])
    if n_conditions == 0 and n_zero > 0:
        x = np.unique(x, axis=0)  # without conditions every zero point is the same point
    return x
