"""Disk full or unwritable recordings: the MCAP recorder says so and the service follows ``--on-record-error``.

Three ways to make writes fail, each named in its test: an injected file whose writes raise
``ENOSPC`` (in process), a file-size limit (``RLIMIT_FSIZE`` in the service's process: ``EFBIG``,
works for any user) and a real full disk (a small tmpfs; needs root and ``mount``, else skipped).
Every wait is bounded; nothing asserts a timing.
"""

from __future__ import annotations

import errno
import io
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from aerorom_client import connect
from aerorom_client.errors import NotRecordingError
from tools.service_process import LineReader, free_port
from aerorom_service.telemetry.mcap_recorder import McapRecorder
from aerorom_service.telemetry.reader import read_log
from aerorom_service.telemetry.recover import recover
from tools.synthetic import drive

from .service_helpers import PY, ROOT


def _wait(predicate, timeout=20.0, what="condition"):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"{what} not reached within {timeout} s")
        time.sleep(0.01)


def _logged(paths) -> list[tuple[str, int]]:
    """(session, seq) of every step in MCAP files, truncated (abandoned) ones included."""
    return [(sid, x.seq) for p in paths for sid, s in read_log(p).sessions.items() for x in s.steps]


def _check_accounting(paths, acknowledged: set, lost: int) -> None:
    """Every acknowledged step is in a file or counted lost; none is logged twice, none logged unacknowledged.

    ``lost`` bounds what is missing from above: a file cut by a write error may still hold some of the steps
    the recorder had not flushed (counted lost) when the error came.
    """
    logged = _logged(paths)
    assert len(logged) == len(set(logged))
    assert set(logged) <= acknowledged
    assert len(acknowledged - set(logged)) <= lost


class _Disk:
    full = False


class _FlakyFile(io.FileIO):
    """A file on a disk that fills up on demand: writes raise ENOSPC while ``disk.full``."""

    disk = _Disk

    def write(self, b):
        if self.disk.full:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        return super().write(b)


def test_a_write_error_stops_the_log_counts_what_it_lost_and_a_new_file_resumes(hypersonic_small, tmp_path):
    """Injected writer: every write raises ENOSPC while the 'disk' is full."""
    rom = hypersonic_small[0]
    _Disk.full = False
    rec = McapRecorder(path=tmp_path / "r.mcap", opener=lambda p: io.BufferedWriter(_FlakyFile(p, "wb")),
                       flush_interval=0.01, chunk_size=1024, retry_interval=0.05)
    try:
        a = drive(rec, rom, [{"sid": "before", "options": {}, "n": 100}])
        assert rec.flush() and rec.failure is None
        _Disk.full = True
        b = drive(rec, rom, [{"sid": "during", "options": {}, "n": 100}], close=False)
        _wait(lambda: rec.failure is not None, what="the recorder noticing the full disk")
        assert "No space left on device" in rec.failure and "r.mcap" in rec.failure
        time.sleep(0.2)  # several retries while still full: each fails, none leaves a file behind
        assert rec.failure is not None and len(rec.files) == 1
        _Disk.full = False
        _wait(lambda: rec.failure is None, what="a new file once there is room")
        c = drive(rec, rom, [{"sid": "after", "options": {}, "n": 50}])
        rec.event("during", "close", {"reason": "closed", "message": "m", "steps": 100})
    finally:
        rec.close()
    st = rec.stats()
    applied = sum(len(r.applied) for r in a + b + c)
    assert len(rec.files) == 2 and st["failure"] is None
    later = read_log(rec.files[1])  # a finished file; it re-announces the session still open
    assert len(later.sessions["after"].steps) == 50 and later.sessions["during"].continued
    acknowledged = {(r.sid, q) for r in a + b + c for q, res in zip(r.seqs, r.results) if res is not None}
    assert len(acknowledged) == applied
    # an injected error fails whole writes, so the count is exact here
    assert len(_logged(rec.files)) + st["steps_lost"] == applied
    _check_accounting(rec.files, acknowledged, st["steps_lost"])
    assert st["steps_lost"] >= 1
    recover(rec.files[0], tmp_path / "recovered.mcap")  # the abandoned file: truncated, salvageable
    assert read_log(tmp_path / "recovered.mcap").recovered


def test_a_deleted_recordings_folder_is_noticed_and_recreated(hypersonic_small, tmp_path):
    """Writes to a deleted file succeed and go nowhere: the recorder checks its file's link count at each flush."""
    rom = hypersonic_small[0]
    folder = tmp_path / "rec"
    rec = McapRecorder(folder, flush_interval=0.01, retry_interval=0.05)
    try:
        drive(rec, rom, [{"sid": "before", "options": {}, "n": 50}])
        assert rec.flush()
        shutil.rmtree(folder)
        b = drive(rec, rom, [{"sid": "during", "options": {}, "n": 50}], close=False)
        _wait(lambda: len(rec.files) == 2 and rec.failure is None, what="a new file in the recreated folder")
        rec.event("during", "close", {"reason": "closed", "message": "m", "steps": 50})
    finally:
        rec.close()
    later = read_log(rec.files[1])
    assert not rec.files[0].exists() and later.sessions["during"].continued
    # the steps since the deletion: in the new file, or counted lost (those flushed into the deleted file included)
    assert len(later.sessions["during"].steps) + rec.stats()["steps_lost"] == len(b[0].applied) == 50
    assert rec.stats()["steps_lost"] >= 1


# -- the service ------------------------------------------------------------------------------------
class _Service:
    """``aerorom serve --record DIR`` in a child process, optionally under a file-size limit."""

    def __init__(self, rom, record: Path, extra=(), fsize: int | None = None):
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        args = ["--listen", self.endpoint, "--roms", str(rom), "--record", str(record), "--log-level", "info",
                "--instance-id", "rec", *extra]
        if fsize is None:
            cmd = [PY, "-m", "aerorom_service.serve", *args]
        else:  # Python ignores SIGXFSZ, so a write past the limit fails with EFBIG instead of killing it
            code = ("import resource, runpy, sys; "
                    f"resource.setrlimit(resource.RLIMIT_FSIZE, ({fsize}, {fsize})); "
                    f"sys.argv = ['aerorom serve'] + {args!r}; "
                    "runpy.run_module('aerorom_service.serve', run_name='__main__')")
            cmd = [PY, "-c", code]
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.out, self.err = LineReader(self.p.stdout), LineReader(self.p.stderr)
        self.out.wait_for("ready", 60)

    def log(self) -> str:
        return "".join(self.err.lines)

    def stop(self) -> int:
        if self.p.poll() is None:
            self.p.send_signal(signal.SIGTERM)
            try:
                self.p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=10)
        self.out.join(10)
        self.err.join(10)
        return self.p.returncode

    def lost_steps(self) -> int:
        line = next(ln for ln in self.out.lines if "recorded" in ln)
        m = re.search(r"\((\d+) step\(s\) not logged", line)
        return int(m.group(1)) if m else 0


def _step(s, k):
    return s.step(q=[1.0, 0.0, 0.0], mach=7.0, t=k * s.dt, timeout=10.0)


def test_a_file_size_limit_makes_the_service_refuse_unlogged_steps_and_sessions(served_rom_file, tmp_path):
    """RLIMIT_FSIZE in the service's process: the MCAP file hits EFBIG; each new file hits it again."""
    record = tmp_path / "rec"
    svc = _Service(served_rom_file, record, fsize=160 * 1024)
    ok = refused = refused_open = after = 0
    try:
        with connect(svc.endpoint, timeout=10) as client:
            s = client.open("hypersonic-halfdiamond")
            sid = s.id
            deadline = time.monotonic() + 120
            while time.monotonic() < deadline and not (refused_open and after >= 50):
                try:
                    _step(s, ok)
                    ok += 1
                    after += refused > 0  # steps served again once the next file is written
                except NotRecordingError as e:
                    refused += 1
                    assert "File too large" in e.message and "applies no step" in e.message
                    try:
                        client.open("hypersonic-halfdiamond", instance="rec").close()
                    except NotRecordingError as e2:
                        refused_open += 1
                        assert "opens no session" in e2.message
                    time.sleep(0.05)
            s.close()
    finally:
        code = svc.stop()
    assert refused and refused_open and after >= 50, (ok, refused, refused_open, after, svc.log()[-3000:])
    assert code == 0
    log = svc.log()
    assert "File too large" in log and "refusing new sessions and steps" in log and "written again" in log
    files = sorted(record.glob("*.mcap"))
    assert len(files) >= 2, files
    _check_accounting(files, {(sid, k) for k in range(1, ok + 1)}, svc.lost_steps())


def _mount_tmpfs(where: Path, size: str) -> bool:
    if os.geteuid() != 0 or shutil.which("mount") is None:
        return False
    where.mkdir(parents=True, exist_ok=True)
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, timeout=30).returncode == 0


def _fill(where: Path) -> Path:
    filler = where / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while True:
                f.write(b"\0" * (1 << 16))
        except OSError as e:
            assert e.errno == errno.ENOSPC
    return filler


@pytest.mark.parametrize("policy", ["refuse", "continue"])
def test_a_full_disk_is_reported_and_the_policy_followed_until_space_is_freed(served_rom_file, tmp_path, policy):
    """A real full disk: a 4 MiB tmpfs, filled up while the service records to it."""
    disk = tmp_path / "disk"
    if not _mount_tmpfs(disk, "4m"):
        pytest.skip("cannot mount a tmpfs here (needs root): the file-size-limit test covers this path")
    svc = None
    try:
        svc = _Service(served_rom_file, disk / "rec", extra=["--on-record-error", policy])
        with connect(svc.endpoint, timeout=10) as client:
            s = client.open("hypersonic-halfdiamond")
            sid = s.id
            ok = 0
            for _ in range(20):
                _step(s, ok)
                ok += 1
            filler = _fill(disk)
            refused = 0
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and "No space left on device" not in svc.log():
                try:
                    _step(s, ok)
                    ok += 1
                except NotRecordingError:
                    refused += 1
                    break
                time.sleep(0.01)
            assert "No space left on device" in svc.log()
            if policy == "refuse":
                _wait(lambda: "refusing new sessions and steps" in svc.log(), what="the service saying it refuses")
                with pytest.raises(NotRecordingError, match="No space left on device"):
                    _step(s, ok)
                with pytest.raises(NotRecordingError, match="opens no session"):
                    client.open("hypersonic-halfdiamond", instance="rec")
                assert s.next_seq == ok + 1  # refused steps changed nothing
            else:
                _wait(lambda: "UNLOGGED" in svc.log(), what="the service saying it serves unlogged")
                for _ in range(30):  # served, unlogged
                    _step(s, ok)
                    ok += 1
                client.open("hypersonic-halfdiamond", instance="rec").close()
            filler.unlink()
            deadline = time.monotonic() + 60
            while True:  # the recorder retries every 2 s: once it writes again, the steps are served again
                try:
                    _step(s, ok)
                    ok += 1
                    if "written again" in svc.log():
                        break
                except NotRecordingError:
                    assert policy == "refuse"
                    time.sleep(0.1)
                assert time.monotonic() < deadline, svc.log()[-3000:]
            s2 = client.open("hypersonic-halfdiamond", instance="rec")
            sid2 = s2.id
            for k in range(10):
                _step(s2, k)
            s2.close()
            s.close()
        assert svc.stop() == 0
        files = sorted((disk / "rec").glob("*.mcap"))
        assert len(files) >= 2
        acknowledged = {(sid, k) for k in range(1, ok + 1)} | {(sid2, k) for k in range(1, 11)}
        if policy == "refuse":
            _check_accounting(files, acknowledged, svc.lost_steps())
        else:  # steps served unlogged: missing from the files, counted lost
            logged = _logged(files)
            assert len(logged) == len(set(logged)) and set(logged) <= acknowledged
            assert 30 <= len(acknowledged - set(logged)) <= svc.lost_steps()
    finally:
        if svc is not None:
            svc.stop()
        subprocess.run(["umount", "-l", str(disk)], capture_output=True, timeout=30)
