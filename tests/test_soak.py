"""The soak's short form: every step answered and logged, the log rotated, the files finished.

The long form (100 sessions x 100,000 steps, with its RSS slope) is ``make soak``; its figures are in
docs/reliability.md. Nothing here asserts a timing or a memory trend (a few seconds are all warm-up).
"""

from __future__ import annotations

from tools.soak import _mcap_counts, run


def test_a_short_soak_answers_every_step_rotates_its_log_and_logs_every_step(served_rom_file, tmp_path):
    rep = run(sessions=6, steps=400, workers=2, rom=str(served_rom_file), record_max_bytes=96 * 1024,
              record_dir=str(tmp_path), progress=lambda *_: None)
    assert rep["ok"], rep["checks"]
    assert rep["answered"] == rep["logged_steps"] == 6 * 400
    assert rep["mcap_files"] >= 2 and rep["samples"]
    counts, problems = _mcap_counts(sorted((tmp_path / "mcap").glob("*.mcap")))
    assert not problems and sorted(counts.values()) == [400] * 6


def test_the_soak_check_fails_when_a_step_is_missing_from_the_log(served_rom_file, tmp_path):
    run(sessions=2, steps=50, workers=1, rom=str(served_rom_file), record_dir=str(tmp_path),
        progress=lambda *_: None)
    files = sorted((tmp_path / "mcap").glob("*.mcap"))
    counts, problems = _mcap_counts(files)
    assert not problems and sorted(counts.values()) == [50, 50]
    data = files[0].read_bytes()
    files[0].write_bytes(data[: len(data) // 2])  # an unfinished file is reported, not counted silently
    counts, problems = _mcap_counts(files)
    assert problems and "not a finished MCAP file" in problems[0]
