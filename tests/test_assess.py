"""``aerorom assess``: the report folder of a small case (seed sec. 2.6.2, ch. 3)."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest

from aerorom_service.assess.cli import add_assess_parser
from aerorom_service.assess.core import AssessError, Sweep, Target, assess, default_omega
from aerorom_service.assess.report import write_report
from aerorom_service.rom.file import save_rom
from tests.conftest import HYPERSONIC, RICCATI

PNG = b"\x89PNG\r\n\x1a\n"


def run_cli(argv: list[str]) -> int:
    """``aerorom ARGV`` (the subcommand as wired into the main CLI)."""
    from aerorom_service.cli import main

    return main(argv)


def test_assess_parser_stands_alone():
    parser = argparse.ArgumentParser(prog="aerorom")
    add_assess_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["assess", "x.toml", "--out", "d", "--variants", "A,C", "--omega", "100,900"])
    assert args.variants == ["A", "C"] and args.omega == [100.0, 900.0] and args.func.__name__ == "cmd_assess"


def test_report_of_a_config_from_the_command_line(tmp_path, run_cache):
    out = tmp_path / "report"
    rc = run_cli(["assess", str(RICCATI), "--out", str(out), "--cases", "4", "--steps", "400", "--convergence", "2",
                  "--set", f"build.cache_dir='{run_cache}'", "-q"])
    assert rc == 0
    md = (out / "report.md").read_text()
    for name in ("errors.png", "history_y.png", "surfaces.png", "convergence.png"):
        assert (out / name).read_bytes()[:8] == PNG, name
        assert f"]({name})" in md
    assert "| y | C |" in md and "| y | D |" in md
    assert "not run: the config has no [simplified] model" in md
    res = json.loads((out / "results.json").read_text())
    assert res["n_cases"] == 4 and set(res["stats"]) == {"C", "D"}
    assert res["command"].startswith("aerorom assess") and "--cases 4" in res["command"]
    # the one-sided Riccati box gets appendix D's d (1 - cos wt) / 2 inputs: inside [0, 50]
    assert all(0.0 <= c["peaks"][0] <= 50.0 for c in res["cases"])


def test_report_of_a_rom_file_has_every_output_and_variant(tmp_path, hypersonic_small, run_cache):
    rom, campaign = hypersonic_small
    path = tmp_path / "small.arom"
    save_rom(rom, path)
    out = tmp_path / "r"
    rc = run_cli(["assess", str(path), "--out", str(out), "--cases", "3", "--steps", "200", "--convergence", "0",
                  "-q"])
    assert rc == 0
    md = (out / "report.md").read_text()
    for o in rom.outputs:
        for v in "ABCD":
            assert f"| {o} | {v} |" in md, (o, v)
    assert not (out / "convergence.png").exists()
    for name in ("errors.png", "history_cl.png", "history_cd.png", "history_cm.png", "surfaces.png"):
        assert (out / name).read_bytes()[:8] == PNG


def test_amplitude_sweep_and_its_figure(tmp_path, hypersonic_small, run_cache):
    rom, campaign = hypersonic_small
    a = assess(Target(rom, None, campaign, "small"), sweep=Sweep("amplitude", [1.0, 20.0, 60.0], omega=600.0, mach=8.0),
               n_steps=700, variants=["C", "D"], cache_dir=run_cache, progress=False)
    assert [c.peaks[0] for c in a.cases] == [1.0, 20.0, 60.0] and all(c.peaks[1:] == (0.0, 0.0) for c in a.cases)
    k = a.sweep["k"]
    assert k[0] == pytest.approx(0.8 * 600.0 / (8.0 * 301.8), rel=0.01)  # eq. 3.1, b = c/2, U = M a_inf at 27 km
    files = write_report(a, tmp_path / "s")
    assert files["sweep"].read_bytes()[:8] == PNG
    md = files["report"].read_text()
    assert "| 60 |" in md and "amplitude sweep of mode q1 at Mach 8" in md
    # drag is where the correction pays (table 3.1, fig. 3.5)
    kd = rom.outputs.index("cd")
    assert a.comparison.l1["C"][2, kd] < a.comparison.l1["D"][2, kd]


def test_bad_requests_are_refused(hypersonic_small, run_cache):
    rom, campaign = hypersonic_small
    t = Target(rom, None, campaign, "small")
    with pytest.raises(AssessError, match="variant"):
        assess(t, variants=["E"], cache_dir=run_cache)
    with pytest.raises(AssessError, match="--omega"):
        assess(t, sweep=Sweep("amplitude", [1.0]), cache_dir=run_cache)
    with pytest.raises(AssessError, match="--mode"):
        assess(t, sweep=Sweep("frequency", [100.0], amplitude=1.0, mode="q9"), cache_dir=run_cache)
    assert run_cli(["assess", str(HYPERSONIC), "--out", "x", "--omega", "5,1"]) == 2


def test_default_frequencies_match_table_3_3():
    lo, hi = default_omega(2500, 2e-5)
    assert lo == pytest.approx(100.5, abs=0.1) and hi == pytest.approx(1005.3, abs=0.1)
    assert np.isfinite(lo)


def test_chapter3_study_script_compiles():
    from tests.conftest import EXAMPLES

    path = EXAMPLES / "chapter3_studies.py"
    compile(path.read_text(), str(path), "exec")
    for name in ("hypersonic_mode1.toml", "hypersonic_mode3.toml"):
        from aerorom_service.offline.config import load_config

        cfg = load_config(EXAMPLES / name)
        assert cfg["sampling"]["adaptive"] and cfg.simplified is not None
