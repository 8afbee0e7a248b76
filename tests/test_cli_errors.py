"""Bad inputs get one line on stderr naming the problem and exit code 2, never a traceback (issue 15, item 6)."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys

import pytest

from aerorom_service.cli import main
from tests.conftest import RICCATI, ROOT


@pytest.fixture
def good_inputs(tmp_path):
    path = tmp_path / "in.csv"
    path.write_text("t,x\n" + "".join(f"{(k + 1) * 0.01!r},1.0\n" for k in range(20)))
    return path


def one_error(capsys, argv, pattern):
    """``aerorom argv`` exits 2 with exactly one stderr line, ``aerorom CMD: error: ...`` matching ``pattern``."""
    code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"aerorom {argv[0]}: error: "), err
    assert re.search(pattern, lines[0]), lines[0]
    return lines[0]


def test_variant_b_without_a_simplified_set(riccati_rom_file, good_inputs, tmp_path, capsys):
    one_error(capsys, ["simulate", riccati_rom_file, "--inputs", good_inputs, "-o", tmp_path / "o.csv", "--variant", "B"],
              r"riccati\.arom: variant 'B' needs the ROM's 'simplified' correction set")
    assert not (tmp_path / "o.csv").exists()


def test_input_csv_not_utf8(riccati_rom_file, tmp_path, capsys):
    bad = tmp_path / "in.csv"
    bad.write_bytes(b"t,x\n0.01,1\n0.02,\xff\xfe\n")
    one_error(capsys, ["simulate", riccati_rom_file, "--inputs", bad, "-o", tmp_path / "o.csv"],
              r"in\.csv, line 3: not UTF-8 text \(byte 0xff at offset 16\)")


def test_input_csv_field_over_the_csv_limit(riccati_rom_file, tmp_path, capsys):
    bad = tmp_path / "in.csv"
    bad.write_text("t,x\n0.01," + "1" * (128 * 1024 + 10) + "\n")
    one_error(capsys, ["simulate", riccati_rom_file, "--inputs", bad, "-o", tmp_path / "o.csv"],
              r"in\.csv, line 2: a field is longer than 131072 characters")


def _config(tmp_path, text: str, extra: str = ""):
    path = tmp_path / "c.toml"
    path.write_text(RICCATI.read_text().replace('delta = "auto"', text) + extra)
    return path


@pytest.mark.parametrize("value", ["nan", "+inf", "-inf"])
def test_config_non_finite_numbers(tmp_path, capsys, value):
    cfg = _config(tmp_path, f"delta = {value}")
    one_error(capsys, ["build", cfg, "-o", tmp_path / "r.arom"], r"c\.toml: rom\.delta = -?(nan|inf) is not a finite number")
    one_error(capsys, ["build", RICCATI, "-o", tmp_path / "r.arom", "--set", f"rom.delta={value}"],
              r"--set rom\.delta: rom\.delta = -?(nan|inf) is not a finite number")
    one_error(capsys, ["build", RICCATI, "-o", tmp_path / "r.arom", "--set", f"fom.alpha={value}"],
              r"fom\.alpha = -?(nan|inf) is not a finite number")
    one_error(capsys, ["build", RICCATI, "-o", tmp_path / "r.arom", "--set", f"box.x=[0.0, {value}]"],
              r"box\.x\[1\] = -?(nan|inf) is not a finite number")
    one_error(capsys, ["build", RICCATI, "-o", tmp_path / "r.arom", "--set", f"rom.delta={{y = {value}}}"],
              r"rom\.delta\.y = -?(nan|inf) is not a finite number")


def test_config_nested_too_deeply(tmp_path, capsys):
    deep = "{a=" * 500 + "1" + "}" * 500
    cfg = _config(tmp_path, 'delta = "auto"', f"\n[extra]\nv = {deep}\n")
    one_error(capsys, ["build", cfg, "-o", tmp_path / "r.arom"], r"c\.toml: tables or arrays nested too deeply")
    one_error(capsys, ["build", RICCATI, "-o", tmp_path / "r.arom", "--set", f"fom.x={deep}"],
              r"--set fom\.x: the value is nested too deeply to parse")
    one_error(capsys, ["build", RICCATI, "-o", tmp_path / "r.arom", "--set", "fom.x=" + "[" * 500 + "]" * 500],
              r"--set fom\.x: the value is nested too deeply")
    parseable = "{a=" * 40 + "1" + "}" * 40  # within tomllib's reach, past the configuration's own bound
    one_error(capsys, ["build", RICCATI, "-o", tmp_path / "r.arom", "--set", f"fom.x={parseable}"],
              r"fom\.x(\.a)+ is nested more than 32 levels deep")
    from aerorom_service.offline.config import ConfigError, load_config

    raw = {"rom": {}}
    node = raw["rom"]
    for _ in range(5000):  # a mapping too deep for copy.deepcopy: refused before it is copied
        node["a"] = {}
        node = node["a"]
    with pytest.raises(ConfigError, match="nested more than 32 levels"):
        load_config(raw)


def test_assess_zero_cases(riccati_rom_file, tmp_path, capsys):
    one_error(capsys, ["assess", riccati_rom_file, "--out", tmp_path / "rep", "--cases", "0", "-q"],
              r"--cases must be at least 1")
    one_error(capsys, ["assess", RICCATI, "--out", tmp_path / "rep", "--cases", "-3", "-q"],  # before any build
              r"--cases must be at least 1")
    one_error(capsys, ["assess", riccati_rom_file, "--out", tmp_path / "rep", "--steps", "1", "-q"],
              r"--steps must be at least 2")
    one_error(capsys, ["assess", riccati_rom_file, "--out", tmp_path / "rep", "--sweep", "amplitude", "--values", "1,nan",
                       "--omega", "1", "-q"], r"--values must be finite numbers")
    assert not (tmp_path / "rep").exists()
    from aerorom_service.assess.core import AssessError, Target, assess

    with pytest.raises(AssessError, match="--cases must be at least 1"):  # the library refuses it too
        assess(Target(None, None, None, "x"), n_cases=0)


def _refuse(constant):
    raise ValueError(f"not strict JSON: {constant}")


def test_info_json_is_strict(riccati_rom_file, capsys):
    assert main(["info", str(riccati_rom_file), "--json"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out, parse_constant=_refuse)
    assert summary["corrections"]["fom"]["regions"] == ["-inf", "inf"]  # a ROM without conditions: one unbounded region
    assert [float(v) for v in summary["corrections"]["fom"]["regions"]] == [float("-inf"), float("inf")]
    assert summary["modes"] == ["x"] and summary["dt"] == 0.01


def test_errors_as_a_process_have_no_traceback(riccati_rom_file, good_inputs, tmp_path):
    """The same one-line errors from the installed command line (not only main())."""
    env = {**os.environ, "AEROROM_PROGRESS": "0"}
    cmd = [sys.executable, "-m", "aerorom_service.cli"]
    for args, pattern in [
        (["simulate", riccati_rom_file, "--inputs", good_inputs, "-o", tmp_path / "o.csv", "--variant", "B"], "variant 'B'"),
        (["build", RICCATI, "-o", tmp_path / "r.arom", "--set", "rom.delta=nan"], "not a finite number"),
    ]:
        out = subprocess.run(cmd + [str(a) for a in args], capture_output=True, text=True, env=env, cwd=ROOT,
                             timeout=120)
        assert out.returncode == 2, out.stderr
        assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert pattern in out.stderr
