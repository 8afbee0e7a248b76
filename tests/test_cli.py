"""The ``aerorom`` command line: build, info, simulate, truth; errors name what is wrong."""

from __future__ import annotations

import csv
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from aerorom_service.cli import build_parser, main
from aerorom_service.online.evaluator import Simulation
from aerorom_service.rom.file import save_rom
from tests.conftest import RICCATI, ROOT


def write_inputs(path, header, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows(rows)


def read_csv(path):
    with open(path) as f:
        rows = list(csv.reader(f))
    return rows[0], np.array(rows[1:], dtype=float)


@pytest.fixture
def riccati_and_file(riccati, tmp_path):
    rom, _ = riccati
    path = tmp_path / "riccati.arom"
    save_rom(rom, path)
    return rom, path


def test_build_info_simulate_truth_end_to_end(tmp_path, run_cache):
    env = {**os.environ, "AEROROM_CACHE": str(run_cache)}
    rom_path = tmp_path / "r.arom"
    cmd = [sys.executable, "-m", "aerorom_service.cli"]
    out = subprocess.run(cmd + ["build", str(RICCATI), "-o", str(rom_path), "--set", "fom.alpha=2.0"],
                         capture_output=True, text=True, env=env, cwd=ROOT, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "built riccati" in out.stdout
    info = subprocess.run(cmd + ["info", str(rom_path), "--json"], capture_output=True, text=True, env=env, timeout=60)
    summary = json.loads(info.stdout)
    assert summary["modes"] == ["x"] and summary["outputs"] == ["y"] and summary["dt"] == 0.01
    n = 300
    t = (np.arange(n) + 1) * 0.01
    x = 25 * (1 - np.cos(2 * np.pi * 0.1 * t))
    write_inputs(tmp_path / "in.csv", ["t", "x"], [[repr(float(a)), repr(float(b))] for a, b in zip(t, x)])
    sim = subprocess.run(cmd + ["simulate", str(rom_path), "--inputs", str(tmp_path / "in.csv"), "-o", str(tmp_path / "rom.csv")],
                         capture_output=True, text=True, env=env, timeout=60)
    assert sim.returncode == 0, sim.stderr
    tru = subprocess.run(cmd + ["truth", str(RICCATI), "--set", "fom.alpha=2.0", "--inputs", str(tmp_path / "in.csv"),
                                "-o", str(tmp_path / "fom.csv")], capture_output=True, text=True, env=env, timeout=60)
    assert tru.returncode == 0, tru.stderr
    h_rom, rom_out = read_csv(tmp_path / "rom.csv")
    h_fom, fom_out = read_csv(tmp_path / "fom.csv")
    assert h_rom[:2] == ["t", "y"] and "fc_y" in h_rom and "out_of_box" in h_rom and h_fom == ["t", "y"]
    err = np.abs(rom_out[:, 1] - fom_out[:, 1]).mean() / np.ptp(fom_out[:, 1])
    assert err < 0.03  # alpha = 2: short memory, the corrected ROM is good (app. D)


def test_simulate_matches_the_library_bit_for_bit(riccati_and_file, tmp_path):
    rom, path = riccati_and_file
    x = np.linspace(0, 40, 50)
    t = (np.arange(50) + 1) * rom.dt
    write_inputs(tmp_path / "in.csv", ["x", "t"], [[repr(float(b)), repr(float(a))] for a, b in zip(t, x)])  # column order is free
    assert main(["simulate", str(path), "--inputs", str(tmp_path / "in.csv"), "-o", str(tmp_path / "o.csv"), "-q"]) == 0
    _, out = read_csv(tmp_path / "o.csv")
    want = Simulation(rom).run(None, x[:, None]).outputs[:, 0]
    assert out[:, 1].tobytes() == want.tobytes()
    assert main(["simulate", str(path), "--inputs", str(tmp_path / "in.csv"), "-o", str(tmp_path / "l.csv"),
                 "--variant", "linear", "-q"]) == 0
    header, lin = read_csv(tmp_path / "l.csv")
    assert np.all(lin[:, header.index("fc_y")] == 1.0)  # the linear ROM applies no correction


@pytest.mark.parametrize(
    "header,rows,match",
    [
        (["t", "x"], [["0.01", "1"], ["0.02", "oops"]], r"row 3, column 'x': 'oops' is not a number"),
        (["t", "q1"], [["0.01", "1"]], r"missing column\(s\) \['x'\]; unknown column\(s\) \['q1'\]"),
        (["t", "x"], [["0.01", "1"], ["0.05", "1"]], r"row 3, column 't': time step"),
        (["t", "x"], [["0.01", "nan"]], r"row 2, column 'x': 'nan' is not finite"),
        (["t", "x"], [["0.01"]], r"row 2: 1 fields"),
        (["t", "x"], [], "no data rows"),
    ],
)
def test_bad_input_files_name_row_and_column(riccati_and_file, tmp_path, capsys, header, rows, match):
    _, path = riccati_and_file
    write_inputs(tmp_path / "in.csv", header, rows)
    code = main(["simulate", str(path), "--inputs", str(tmp_path / "in.csv"), "-o", str(tmp_path / "o.csv")])
    assert code == 2
    import re

    assert re.search(match, capsys.readouterr().err)


def test_bad_config_and_override_errors(tmp_path, capsys):
    assert main(["build", str(RICCATI), "-o", str(tmp_path / "x.arom"), "--set", "fom.nonsense=1"]) == 2
    assert "unknown option 'nonsense'" in capsys.readouterr().err
    assert main(["build", str(RICCATI), "-o", str(tmp_path / "x.arom"), "--set", "sampling.criterion='best'"]) == 2
    assert "criterion" in capsys.readouterr().err
    assert main(["build", str(tmp_path / "missing.toml"), "-o", str(tmp_path / "x.arom")]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "missing.arom")]) == 2


def test_every_cli_option_is_documented():
    """Meta-test: every option of every subcommand has help text."""
    parser = build_parser()
    sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
    for name, p in sub.choices.items():
        for action in p._actions:
            if action.dest in ("help",):
                continue
            assert action.help, f"aerorom {name}: option {action.option_strings or action.dest} has no help"
