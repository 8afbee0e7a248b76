"""Input and output time-history CSV files of ``aerorom simulate`` and ``aerorom truth``.

Input: a header row, then one row per time step: ``t`` (seconds, uniform at
the ROM's ``dt``), one column per condition (``mach``), one per mode (``q1``,
``q2``, ...; ``x`` for the circuit). Column order is free; extra columns are
refused so a typo does not go unnoticed. Row 1 of the data is the first step
after rest (the state before it is undeformed). The file is UTF-8 (a leading
byte-order mark is allowed); blank rows are skipped.

Output: ``t``, then one column per output holding the full value
``Q0 + y``, then diagnostics (``fc_<out>``, ``yconv_<out>``, ``out_of_box``).
Every number is written as Python's ``repr`` (the shortest text that reads
back to the same bits).

Reading takes a C parser on a well-formed file (pyarrow's multithreaded CSV
reader from 8 MiB on, numpy's ``np.loadtxt`` below); a file they refuse, or one with a non-finite value, is read again row by row by the
``csv`` module, which gives the same values and names the row and column of
the first bad field (``python -m aerorom_service.timeseries --bench N`` times
both readers).
"""

from __future__ import annotations

import csv
import io
import warnings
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
    text = _read_text(path)
    expected = ["t", *conditions, *modes]
    data = _parse_fast(path, text, expected)
    if data is None:
        data = _parse_rows(path, text, expected)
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


def _read_text(path: Path) -> str:
    """The file as text: UTF-8 (with or without a byte-order mark), else an error naming the line."""
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise TimeSeriesError(f"{path}: file does not exist") from None
    except OSError as e:
        raise TimeSeriesError(f"{path}: cannot read it ({e.strerror or e})") from None
    try:
        return raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        line = raw.count(b"\n", 0, e.start) + 1
        raise TimeSeriesError(f"{path}, line {line}: not UTF-8 text (byte 0x{raw[e.start]:02x} at offset {e.start}); "
                              "save the file as UTF-8 CSV") from None


def _columns(path: Path, header: list[str], expected: list[str]) -> list[int]:
    """Index in the file of each expected column, or an error naming what is missing, unknown or repeated."""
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
    return [header.index(name) for name in expected]


def _parse_fast(path: Path, text: str, expected: list[str]) -> np.ndarray | None:
    """The data ``(N, len(expected))`` by ``np.loadtxt``, or ``None`` when the file needs the row-by-row reader.

    Only a plain file takes this path (first line a header without quotes, every data field a finite number
    numpy's parser reads, which the row-by-row reader reads to the same value); anything else, including every
    bad file, returns ``None`` so errors come from one place.
    """
    nl = text.find("\n")
    cr = text.find("\r", 0, nl if nl >= 0 else len(text))
    if cr >= 0:  # \r\n or a lone \r ends the header
        end, body = cr, cr + (2 if text.startswith("\n", cr + 1) else 1)
    elif nl >= 0:
        end, body = nl, nl + 1
    else:
        return None
    first = text[:end]
    if '"' in first or not first.replace(",", "").strip():
        return None
    cols = _columns(path, [h.strip() for h in first.split(",")], expected)
    if len(text) >= _ARROW_MIN_CHARS:
        data = _parse_arrow(text, len(expected))
        if data is not None:
            return data if cols == list(range(len(expected))) else data[:, cols]
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "input contained no data": the row reader says it better
            lines = text[body:]
            # a lone \r ends a row for csv too; without one, no newline translation (it would copy the text)
            data = np.loadtxt(io.StringIO(lines, newline=None if "\r" in lines else "\n"), delimiter=",",
                              comments=None, dtype=np.float64, ndmin=2)
    except ValueError:
        return None
    if data.shape[0] == 0 or data.shape[1] != len(expected) or not np.isfinite(data).all():
        return None
    return data if cols == list(range(len(expected))) else data[:, cols]


#: files from this size on are parsed by pyarrow's multithreaded CSV reader (below it, its import costs more than
#: ``np.loadtxt`` needs for the whole file)
_ARROW_MIN_CHARS = 8 << 20


def _parse_arrow(text: str, k: int) -> np.ndarray | None:
    """``(N, k)`` float64 by pyarrow's CSV reader (correctly rounded, like ``float``), or ``None`` when it refuses.

    pyarrow comes with rerun-sdk; only a plain file reaches here and anything it does not read as exactly ``k``
    finite float64 columns goes back to ``np.loadtxt`` and the row reader.
    """
    try:
        import pyarrow as pa
        from pyarrow import csv as pacsv
    except ImportError:
        return None
    names = [f"c{i}" for i in range(k)]
    try:
        table = pacsv.read_csv(
            pa.py_buffer(text.encode("utf-8")),
            read_options=pacsv.ReadOptions(skip_rows=1, column_names=names),
            parse_options=pacsv.ParseOptions(delimiter=",", quote_char=False, newlines_in_values=False),
            convert_options=pacsv.ConvertOptions(column_types={n: pa.float64() for n in names},
                                                 strings_can_be_null=False, null_values=[]),
        )
    except (pa.ArrowInvalid, pa.ArrowTypeError, ValueError):
        return None
    if table.num_columns != k or table.num_rows == 0 or any(c.null_count for c in table.columns):
        return None
    data = np.column_stack([c.to_numpy() for c in table.columns])
    return data if np.isfinite(data).all() else None


def _parse_rows(path: Path, text: str, expected: list[str]) -> np.ndarray:
    """The data row by row (``csv`` module): the reference semantics, and the error of the first bad field."""
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        rows = list(reader)
    except csv.Error as e:
        limit = csv.field_size_limit()
        why = f"a field is longer than {limit} characters" if "field larger" in str(e) else f"not readable CSV ({e})"
        raise TimeSeriesError(f"{path}, line {reader.line_num}: {why}") from None
    rows = [r for r in rows if r and any(c.strip() for c in r)]
    if not rows:
        raise TimeSeriesError(f"{path}: empty file; expected a header row: {','.join(expected)}")
    header = [h.strip() for h in rows[0]]
    cols = _columns(path, header, expected)
    data = np.empty((len(rows) - 1, len(expected)))
    for i, r in enumerate(rows[1:]):
        if len(r) != len(header):
            raise TimeSeriesError(f"{path}, row {i + 2}: {len(r)} fields, the header has {len(header)}")
        for j, name in enumerate(expected):
            text = r[cols[j]].strip()
            try:
                v = float(text)
            except ValueError:
                raise TimeSeriesError(f"{path}, row {i + 2}, column '{name}': {text!r} is not a number") from None
            if not np.isfinite(v):
                raise TimeSeriesError(f"{path}, row {i + 2}, column '{name}': {text!r} is not finite")
            data[i, j] = v
    if data.shape[0] == 0:
        raise TimeSeriesError(f"{path}: no data rows after the header")
    return data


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
    table = np.concatenate(blocks, axis=1).astype(np.float64, copy=False)
    with open(path, "w", newline="") as f:
        csv.writer(f).writerow(cols)
        for k in range(0, table.shape[0], _WRITE_CHUNK):
            f.write(_rows_text(table[k : k + _WRITE_CHUNK]))


_WRITE_CHUNK = 8192


def _rows_text(block: np.ndarray) -> str:
    """``block``'s rows as CSV lines, each number its ``repr`` (what ``csv.writer`` wrote row by row, ``\\r\\n``
    line ends included), from one ``repr`` of the nested list: floats never contain ``[``, ``]`` or ``", "``."""
    if block.shape[0] == 0:
        return ""
    if block.shape[1] == 0:
        return '""\r\n' * block.shape[0]
    s = repr(block.tolist())
    return s[2:-2].replace("], [", "\r\n").replace(", ", ",") + "\r\n"


def _bench(n: int) -> None:
    """Rows per second of both input readers and of the writer on an ``n``-row file of the half-diamond layout."""
    import tempfile
    import time

    dt = 2e-5
    rng = np.random.default_rng(0)
    data = np.column_stack([(np.arange(n) + 1) * dt, np.full(n, 8.0), rng.standard_normal((n, 3)) * 10])
    names = ["t", "mach", "q1", "q2", "q3"]

    def best(f, k):
        times = []
        for _ in range(k):
            t0 = time.perf_counter()
            f()
            times.append(time.perf_counter() - t0)
        return min(times)

    with tempfile.TemporaryDirectory() as d:
        p = Path(d) / "in.csv"
        p.write_text(",".join(names) + "\n" + _rows_text(data).replace("\r\n", "\n"))
        text = p.read_text()
        k = 3 if n <= 200_000 else 1
        slow = best(lambda: _parse_rows(p, text, names), k)
        fast = best(lambda: read_inputs(p, ["mach"], ["q1", "q2", "q3"], dt), k)
        assert _parse_fast(p, text, names) is not None
        out = np.column_stack([data[:, :1], rng.standard_normal((n, 18)), np.zeros(n)])  # t, 6 outputs, fc, yconv, oob
        w = best(lambda: write_outputs(Path(d) / "out.csv", out[:, 0], [f"y{i}" for i in range(18)], out[:, 1:19],
                                       {"out_of_box": out[:, 19]}), k)
        print(f"{n} rows x {len(names)} columns, best of {k}: row-by-row reader {n / slow:,.0f} rows/s "
              f"({slow:.3f} s), read_inputs {n / fast:,.0f} rows/s ({fast:.3f} s): {slow / fast:.1f}x")
        print(f"write_outputs {n} rows x 20 columns: {n / w:,.0f} rows/s ({w:.3f} s)")


if __name__ == "__main__":
    import argparse

    ap = argparse.ArgumentParser(description="time the CSV readers and writer")
    ap.add_argument("--bench", type=int, default=100_000, metavar="N", help="rows")
    _bench(ap.parse_args().bench)
