"""Error metrics of a ROM against its truth model (seed sec. 2.5)."""

from __future__ import annotations

import numpy as np

__all__ = ["l1_error", "linf_error", "error_table"]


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


def error_table(l1: np.ndarray, linf: np.ndarray, outputs, label: str = "") -> str:
    """Mean and standard deviation over cases (rows) of L1 and Linf per output, as Markdown."""
    l1, linf = np.atleast_2d(l1), np.atleast_2d(linf)
    lines = [f"| {label or 'output'} | mean L1 % | std L1 % | mean Linf % | std Linf % |", "|---|---:|---:|---:|---:|"]
    for k, name in enumerate(outputs):
        lines.append(
            f"| {name} | {np.nanmean(l1[:, k]):.2f} | {np.nanstd(l1[:, k]):.2f} | "
            f"{np.nanmean(linf[:, k]):.2f} | {np.nanstd(linf[:, k]):.2f} |"
        )
    return "\n".join(lines)
