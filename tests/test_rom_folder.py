"""ROM folders are not all-or-nothing (issue 18, item 5): serve every valid ROM, list the refused ones and why.

``Registry.load`` refuses a bad file (logged, and in ``Registry.refused``:
path and reason) and serves the others; it raises ``RomError`` (one line:
``aerorom serve`` exits 2) only when no file is valid.
"""

from __future__ import annotations

import json
import logging
import os
import subprocess
import sys

import numpy as np
import pytest

from aerorom_service.rom.file import rom_bytes, save_rom
from aerorom_service.rom.model import RomError
from aerorom_service.serve.registry import RefusedRom, Registry


def nan_edges(data: bytes) -> bytes:
    """A consistent file (checksums, content hash) whose Mach-region edges hold a NaN."""
    from tests.test_rom_file_hostile import forge

    return forge(data, {"corrections/fom/region_edges": np.array([5.0, np.nan])})


@pytest.fixture(scope="module")
def folder(hypersonic_small, tmp_path_factory):
    """good.arom (the small hypersonic ROM), bad.arom (NaN region edges), cut.arom (truncated), notes.txt."""
    d = tmp_path_factory.mktemp("roms")
    save_rom(hypersonic_small[0], d / "good.arom")
    data = rom_bytes(hypersonic_small[0])
    (d / "bad.arom").write_bytes(nan_edges(data))
    (d / "cut.arom").write_bytes(data[: len(data) // 2])
    (d / "notes.txt").write_text("not a ROM, not looked at")
    return d


@pytest.fixture(scope="module")
def bad_folder(hypersonic_small, tmp_path_factory):
    d = tmp_path_factory.mktemp("bad-roms")
    data = rom_bytes(hypersonic_small[0])
    (d / "bad.arom").write_bytes(nan_edges(data))
    (d / "empty.arom").write_bytes(b"")
    return d


def test_a_folder_with_good_and_bad_roms_serves_the_good_and_reports_the_bad(folder, hypersonic_small, caplog):
    with caplog.at_level(logging.WARNING, logger="aerorom.serve"):
        reg = Registry.load([folder])
    assert [e.rom.content_hash for e in reg.entries()] == [hypersonic_small[0].content_hash]
    assert [os.path.basename(r.path) for r in reg.refused] == ["bad.arom", "cut.arom"]
    assert all(isinstance(r, RefusedRom) and "\n" not in r.reason for r in reg.refused)
    assert "region edges" in reg.refused[0].reason and "bad.arom" in reg.refused[0].reason
    assert "not a ZIP" in reg.refused[1].reason or "truncated" in reg.refused[1].reason
    cat = reg.refused_catalog()
    assert cat == [{"path": r.path, "reason": r.reason} for r in reg.refused]
    json.dumps(cat)  # JSON/msgpack-friendly
    logged = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(logged) == 2 and "bad.arom" in logged[0] and "cut.arom" in logged[1]


def test_a_missing_path_next_to_a_good_one_is_refused_not_fatal(folder, tmp_path):
    reg = Registry.load([folder / "good.arom", tmp_path / "nope.arom"])
    assert len(reg) == 1 and [r.path for r in reg.refused] == [str(tmp_path / "nope.arom")]
    assert "neither a file nor a folder" in reg.refused[0].reason


def test_a_registry_of_good_roms_refuses_nothing(folder):
    reg = Registry.load([folder / "good.arom"])
    assert reg.refused == () and reg.refused_catalog() == []
    assert Registry([(reg.entries()[0].rom, "test")]).refused == ()


def test_a_folder_of_only_bad_roms_is_one_error_naming_each(bad_folder, caplog):
    with caplog.at_level(logging.WARNING, logger="aerorom.serve"), pytest.raises(RomError) as e:
        Registry.load([bad_folder])
    msg = str(e.value)
    assert "\n" not in msg and "no valid ROM" in msg and "bad.arom" in msg and "empty.arom" in msg
    assert not [r for r in caplog.records if r.levelno >= logging.WARNING]  # the error says it all, once


def test_one_bad_file_alone_is_its_own_error(bad_folder):
    with pytest.raises(RomError, match=r"bad\.arom: .*region edges"):
        Registry.load([bad_folder / "bad.arom"])


def test_an_empty_folder_is_an_error(tmp_path):
    with pytest.raises(RomError, match="no .arom files in folder"):
        Registry.load([tmp_path])


def _serve(args: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess:
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.run([sys.executable, "-m", "aerorom_service.serve", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_serve_with_a_folder_of_only_bad_roms_exits_2_with_one_line(bad_folder):
    from tools.service_process import free_port

    r = _serve(["--listen", f"tcp/127.0.0.1:{free_port()}", "--roms", str(bad_folder), "--log-level", "info"])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, r.stderr[-2000:]
    assert len(lines) == 1 and lines[0].startswith("aerorom serve: error:") and "no valid ROM" in lines[0], lines
    assert r.stdout == ""


def test_serve_with_a_good_and_a_bad_rom_serves_the_good_one(folder, hypersonic_small):
    from tests.service_helpers import ServiceProcess

    with ServiceProcess([folder]) as proc:
        ready = [ln for ln in proc.out.lines if "ready" in ln][0]
        assert hypersonic_small[0].name in ready
        proc.err.wait_for("cut.arom", 30)  # logged before the ready line; the reader thread may lag
        log = proc.log()
        assert "refused ROM" in log and "bad.arom" in log and "cut.arom" in log
        from aerorom_client import connect

        with connect(proc.endpoint) as service:
            (reply,) = service.instances().values()
        assert [r["file"] for r in reply["refused"]] == ["bad.arom", "cut.arom"]  # names, not server paths
        assert all(str(folder) not in r["reason"] and r["reason"] for r in reply["refused"])
        assert proc.stop() == 0
