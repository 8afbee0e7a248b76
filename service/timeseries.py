"""Input and output time-history CSV files of ``aerorom simulate`` and ``aerorom truth``.

Input: a header row, then one row per time step: ``t`` (seconds, uniform at
the ROM's ``dt``), one column per condition (``mach``), one per mode (``q1``,
``q2``, ...; ``x`` for the circuit). Column order is free; extra columns are
refused so a typo does not go unnoticed. Row 1 of the data is the first step
after rest (the state before it is undeformed).

Output: ``t``, then one column per output holding the full value
``Q0 + y``, then diagnostics (``fc_<out>``, ``yconv_<out>``, ``out_of_box``).
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

__all__ = ["InputHistory", "read_inputs", "write_outputs", "TimeSeriesError"]


class TimeSeriesError(ValueError):
    """A bad time-history file; the message names the file, row and column."""


@dataclass
class InputHistory:
    t: np.ndarray  # (N,)
    conditions: np.ndarray  # (N, n_conditions)
    q: np.ndarray  # (N, m)


def read_inputs(path: str | Path, conditions: Sequence[str], modes: Sequence[str], dt: float | None) -> InputHistory:
    path = Path(path)
    try:
        with open(path, newline="") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise TimeSeriesError(f"{path}: file does not exist") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise TimeSeriesError(f"{path}: empty file; expected a header row: t,{','.join([*conditions, *modes])}")
    header = [h.strip() for h in rows[0]]
    expected = ["t", *conditions, *modes]
    missing = [c for c in expected if c not in header]
    extra = [c for c in header if c not in expected]
    if missing or extra or len(set(header)) != len(header):
        parts = []
        if missing:
            parts.append(f"missing column(s) {missing}")
        if extra:
            parts.append(f"unknown column(s) {extra}")
        if len(set(header)) != len(header):
            parts.append("duplicate columns")
        raise TimeSeriesError(f"{path}, row 1 (header): {'; '.join(parts)}; expected exactly {expected}")
    col = {h: k for k, h in enumerate(header)}
    data = np.empty((len(rows) - 1, len(expected)))
    for i, r in enumerate(rows[1:]):
        if len(r) != len(header):
            raise TimeSeriesError(f"{path}, row {i + 2}: {len(r)} fields, the header has {len(header)}")
        for j, name in enumerate(expected):
            text = r[col[name]].strip()
            try:
                v = float(text)
            except ValueError:
                raise TimeSeriesError(f"{path}, row {i + 2}, column '{name}': {text!r} is not a number") from None
            if not np.isfinite(v):
                raise TimeSeriesError(f"{path}, row {i + 2}, column '{name}': {text!r} is not finite")
            data[i, j] = v
    if data.shape[0] == 0:
        raise TimeSeriesError(f"{path}: no data rows after the header")
    t = data[:, 0]
    if dt is not None and t.size > 1:
        steps = np.diff(t)
        bad = np.flatnonzero(np.abs(steps - dt) > 1e-6 * dt + 1e-9 * np.abs(t[1:]))
        if bad.size:
            i = int(bad[0])
            raise TimeSeriesError(
                f"{path}, row {i + 3}, column 't': time step {steps[i]:.9g} s, the ROM's dt is {dt:.9g} s "
                "(the rows must be uniform at dt)"
            )
    nc = len(conditions)
    return InputHistory(t=t, conditions=data[:, 1 : 1 + nc], q=data[:, 1 + nc :])


def write_outputs(path: str | Path, t: np.ndarray, outputs: Sequence[str], values: np.ndarray,
                  diagnostics: dict[str, np.ndarray] | None = None) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    cols = ["t", *outputs]
    blocks = [np.asarray(t)[:, None], np.asarray(values)]
    for name, arr in (diagnostics or {}).items():
        arr = np.asarray(arr)
        if arr.ndim == 1:
            cols.append(name)
            blocks.append(arr[:, None].astype(np.float64))
        else:
            cols.extend(f"{name}_{o}" for o in outputs)
            blocks.append(arr)
    table = np.concatenate(blocks, axis=1)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for row in table:
            w.writerow([repr(float(v)) for v in row])
