"""A ROM's error against its truth model (seed sec. 2.5, eqs. 2.19-2.20), defined once.

Below the builder (which picks per-output correction schemes by it) and the
assessment (``assess/metrics.py`` adds the tables).
"""

from __future__ import annotations

import numpy as np

__all__ = ["l1_error", "linf_error"]


def _range(truth: np.ndarray) -> np.ndarray:
    r = np.max(truth, axis=0) - np.min(truth, axis=0)
    return np.where(r > 0, r, np.nan)


def l1_error(rom: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Eq. 2.19: mean |ROM - truth| over the run, over the range of truth, in percent (per column)."""
    rom, truth = np.asarray(rom, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if rom.shape != truth.shape:
        raise ValueError(f"ROM and truth histories differ in shape: {rom.shape} vs {truth.shape}")
    return np.mean(np.abs(rom - truth), axis=0) / _range(truth) * 100.0


def linf_error(rom: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """Eq. 2.20: max |ROM - truth| over the run, over the range of truth, in percent (per column)."""
    rom, truth = np.asarray(rom, dtype=np.float64), np.asarray(truth, dtype=np.float64)
    if rom.shape != truth.shape:
        raise ValueError(f"ROM and truth histories differ in shape: {rom.shape} vs {truth.shape}")
    return np.max(np.abs(rom - truth), axis=0) / _range(truth) * 100.0
