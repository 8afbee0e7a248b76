"""CSV time histories (issue 15, item 8): the C-parser fast path reads the values the row-by-row reader reads, every
bad file gets the row-by-row reader's message, and the writer writes what ``csv.writer`` with ``repr`` wrote."""

from __future__ import annotations

import csv
import io

import numpy as np
import pytest

from aerorom_service.timeseries import TimeSeriesError, _parse_fast, _parse_rows, read_inputs, write_outputs

NAMES = ["t", "mach", "q1", "q2"]
DT = 0.5


@pytest.fixture(autouse=True, params=["loadtxt", "arrow"])
def c_parser(request, monkeypatch):
    """Every test here runs with each C parser: ``np.loadtxt`` (small files) and pyarrow's (files from 8 MiB on)."""
    from aerorom_service import timeseries

    if request.param == "arrow":
        monkeypatch.setattr(timeseries, "_ARROW_MIN_CHARS", 0)
    return request.param


def rows_text(header, rows, end="\n"):
    return end.join([",".join(header), *(",".join(r) for r in rows)]) + end


def history(n=50, seed=0):
    rng = np.random.default_rng(seed)
    data = np.column_stack([(np.arange(n) + 1) * DT, np.full(n, 8.0), rng.standard_normal((n, 2)) * 10.0])
    data[::7, 2] *= 1e-300  # subnormal-range and long mantissas
    data[::5, 3] = np.round(data[::5, 3], 3)
    return data


def read(tmp_path, text: str | bytes, dt=DT):
    p = tmp_path / "in.csv"
    p.write_bytes(text if isinstance(text, bytes) else text.encode())
    return read_inputs(p, ["mach"], ["q1", "q2"], dt)


def both(tmp_path, text):
    """(fast-path result or None, row-by-row result) on ``text``."""
    p = tmp_path / "in.csv"
    return _parse_fast(p, text, NAMES), _parse_rows(p, text, NAMES)


@pytest.mark.parametrize("variant", ["plain", "crlf", "cr", "bom", "spaces", "reordered", "blank-lines", "quoted",
                                     "short-numbers", "exponents"])
def test_fast_path_reads_the_same_bits(tmp_path, variant):
    data = history()
    header = list(NAMES)
    cells = [[repr(v) for v in row] for row in data.tolist()]
    end, prefix = "\n", ""
    if variant == "crlf":
        end = "\r\n"
    elif variant == "cr":
        end = "\r"
    elif variant == "bom":
        prefix = "\ufeff"
    elif variant == "spaces":
        header = [f" {h}\t" for h in header]
        cells = [[f"  {c} " for c in r] for r in cells]
    elif variant == "reordered":
        order = [2, 0, 3, 1]
        header = [header[i] for i in order]
        cells = [[r[i] for i in order] for r in cells]
    elif variant == "quoted":
        cells = [[f'"{c}"' for c in r] for r in cells]
    elif variant == "short-numbers":
        cells = [[f"{v:.6g}" for v in row] for row in data.tolist()]
        data = np.array([[float(c) for c in r] for r in cells])
    elif variant == "exponents":
        cells = [[f"{v:+.10E}" for v in row] for row in data.tolist()]
        data = np.array([[float(c) for c in r] for r in cells])
    text = prefix + rows_text(header, cells, end)
    if variant == "blank-lines":
        text = text.replace("\n", "\n\n", 5) + "\n   \n,,,\n"
    h = read(tmp_path, text)
    got = np.column_stack([h.t, h.conditions, h.q])
    assert got.tobytes() == data.tobytes()
    fast, rows = both(tmp_path, text.lstrip("\ufeff"))
    assert rows.tobytes() == data.tobytes()
    if variant in ("plain", "crlf", "cr", "bom", "spaces", "reordered", "short-numbers", "exponents"):
        assert fast is not None and fast.tobytes() == data.tobytes()  # the C parser took these
    if variant in ("quoted", "blank-lines"):
        assert fast is None  # left to the row-by-row reader, which reads them as before


def test_fast_path_accepts_nothing_the_row_reader_refuses(tmp_path):
    """Every field numpy's parser takes, float() takes to the same value; odd ones fall back to the row reader."""
    fields = ["1.5", "+1.", ".5", "-0.0", "1e-320", "4.9e-324", "1.7976931348623157e308", "0.1000000000000000055511",
              "  7 ", "\t8\t", "1_0", "\u0661", "0x10", "1e", "nan", "inf", "-Infinity", "1e400", "", " ", "1 2",
              "1,5", "#1", "1.5\x00", "1.5\x0c"]
    for f in fields:
        text = rows_text(NAMES, [["0.5", "8", f, "1"]])
        fast = _parse_fast(tmp_path / "in.csv", text, NAMES)
        try:
            rows = _parse_rows(tmp_path / "in.csv", text, NAMES)
        except TimeSeriesError:
            rows = None
        if fast is not None:
            assert rows is not None and fast.tobytes() == rows.tobytes(), f


@pytest.mark.parametrize(
    "text,message",
    [
        ("t,mach,q1,q2\n0.5,8,1,oops\n", r"in\.csv, row 2, column 'q2': 'oops' is not a number"),
        ("t,mach,q1,q2\n0.5,8,1,2\n1.0,8,nan,2\n", r"row 3, column 'q1': 'nan' is not finite"),
        ("t,mach,q1,q2\n0.5,8,1e400,2\n", r"row 2, column 'q1': '1e400' is not finite"),
        ("t,mach,q1,q2\n0.5,8,1\n", r"row 2: 3 fields, the header has 4"),
        ("t,mach,q1,q2\n0.5,8,1,2,3\n", r"row 2: 5 fields, the header has 4"),
        ("t,mach,q1,q2\n\n,,,\n0.5,8,1,x\n", r"row 2, column 'q2': 'x' is not a number"),  # blank rows not counted
        ("t,mach,q1,q3\n0.5,8,1,2\n", r"row 1 \(header\): missing column\(s\) \['q2'\]; unknown column\(s\) \['q3'\]"),
        ("t,mach,q1,q2,q2\n0.5,8,1,2,2\n", r"duplicate columns"),
        ("t,mach,q1,q2\n", r"no data rows after the header"),
        ("", r"empty file; expected a header row: t,mach,q1,q2"),
        ("\n \n", r"empty file"),
        ("t,mach,q1,q2\n0.5,8,1,2\n1.5,8,1,2\n", r"row 3, column 't': time step 1 s, the ROM's dt is 0.5 s"),
        ('t,mach,q1,q2\n0.5,8,"1\n2",2\n', r"row 2, column 'q1': '1\\n2' is not a number"),
        (b"t,mach,q1,q2\n0.5,8,1,2\n\xe9,8,1,2\n", r"in\.csv, line 3: not UTF-8 text \(byte 0xe9 at offset 23\)"),
        ("t,mach,q1,q2\n0.5,8,1," + "2" * 131073 + "\n", r"line 2: a field is longer than 131072 characters"),
    ],
)
def test_bad_files_name_row_and_column(tmp_path, text, message):
    with pytest.raises(TimeSeriesError, match=message):
        read(tmp_path, text)


def test_missing_file(tmp_path):
    with pytest.raises(TimeSeriesError, match="file does not exist"):
        read_inputs(tmp_path / "nope.csv", [], ["x"], None)
    with pytest.raises(TimeSeriesError, match="cannot read it"):
        read_inputs(tmp_path, [], ["x"], None)  # a folder


def _old_writer(path, table, cols):
    """What write_outputs wrote before it formatted blocks: csv.writer, one repr(float) per cell."""
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for row in table:
            w.writerow([repr(float(v)) for v in row])


def test_writer_bytes_unchanged_and_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    n = 20_000  # more than one block
    t = (np.arange(n) + 1) * 1e-5
    y = rng.standard_normal((n, 2)) * np.array([1e-300, 1e300])
    y[:5, 0] = [np.nan, np.inf, -np.inf, -0.0, 5e-324]
    fc = rng.standard_normal((n, 2))
    oob = rng.random(n) < 0.1
    write_outputs(tmp_path / "new.csv", t, ["a", "b"], y, {"fc": fc, "out_of_box": oob})
    table = np.column_stack([t, y, fc, oob.astype(float)])
    _old_writer(tmp_path / "old.csv", table, ["t", "a", "b", "fc_a", "fc_b", "out_of_box"])
    assert (tmp_path / "new.csv").read_bytes() == (tmp_path / "old.csv").read_bytes()
    back = np.array(list(csv.reader(io.StringIO((tmp_path / "new.csv").read_text())))[1:], dtype=float)
    assert back.tobytes() == table.tobytes()
    write_outputs(tmp_path / "empty.csv", t[:0], ["a"], np.zeros((0, 1)))
    assert (tmp_path / "empty.csv").read_bytes() == b"t,a\r\n"


def test_the_arrow_parser_reads_plain_files_to_the_same_bits_and_refuses_the_rest(tmp_path):
    from aerorom_service.timeseries import _parse_arrow

    data = history(400, seed=3)
    text = rows_text(NAMES, [[repr(v) for v in row] for row in data.tolist()])
    got = _parse_arrow(text, len(NAMES))
    assert got is not None and got.tobytes() == data.tobytes()  # correctly rounded, like float()
    for bad in ("nan", "inf", "", "1e", "0x10", '"1"'):
        assert _parse_arrow(rows_text(NAMES, [["0.5", "8", bad, "1"]]), len(NAMES)) is None, bad
    assert _parse_arrow(rows_text(NAMES, [["0.5", "8", "1"]]), len(NAMES)) is None  # a short row
