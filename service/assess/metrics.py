"""Error metrics of a ROM against its truth model (seed sec. 2.5)."""

from __future__ import annotations

import numpy as np

from ..rom.metrics import l1_error, linf_error  # eqs. 2.19-2.20, defined in rom/ (the builder uses them too)

__all__ = ["l1_error", "linf_error", "error_table"]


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
