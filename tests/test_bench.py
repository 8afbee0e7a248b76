"""The served benchmark runs in its quick mode and reports every row and target (behaviour, not timings)."""

from __future__ import annotations

import pytest

from tools.bench import served

pytestmark = pytest.mark.slow
PNG = b"\x89PNG\r\n\x1a\n"


def test_served_bench_quick_reports_every_row_and_target(served_rom_file, tmp_path):
    lines, data = served.run(quick=True, fig_dir=tmp_path, sessions=[1, 2], rom=str(served_rom_file))
    text = "\n".join(lines)
    for row in ("| bare pub/sub |", "| served, recording off |", "| served, MCAP on |", "| served, MCAP + Rerun on |",
                "| bare query/reply |", "| served query/reply, recording off |"):
        assert row in text
    for name in ("bare pub/sub", "served, recording off", "served, MCAP on", "served, MCAP + Rerun on"):
        v = data["latency"][name]
        assert v["n"] > 0 and 0 < v["median"] <= v["p90"] <= v["p99"] <= v["max"]
    targets = [t["target"] for t in data["targets"]]
    assert any("MCAP adds at most 15%" in t for t in targets) and any("p99 < 1 ms" in t for t in targets)
    assert all(("**met**" in line or "**not met**" in line) for line in lines if line.startswith("| served median"))
    assert [r["sessions"] for r in data["throughput"]] == [1, 2]
    assert [r["processes"] for r in data["throughput"]] == [1, 2]
    for r in data["throughput"]:
        assert r["session_steps"] > 0 and r["per_s"] > 0 and r["rss_opened_kib"] > 0
        assert f"| {r['sessions']} | {r['processes']} |" in text
    assert len(data["soak"]["samples"]) >= 2 and "slope" in text
    for png in ("served_latency.png", "served_throughput.png", "served_rss.png"):
        assert (tmp_path / png).read_bytes()[:8] == PNG


def test_paced_bench_quick_reports_misses_and_percentiles_next_to_bare(served_rom_file):
    from tools.bench import paced

    data = paced.measure(quick=True, rom=str(served_rom_file), steps=300, concurrent_steps=100, sessions=2)
    lines = paced.report(data)
    text = "\n".join(lines)
    for row in ("| bare Zenoh ping-pong, 1 session |", "| served, MCAP + Rerun on, 1 session |",
                "| bare Zenoh ping-pong, 2 at once |", "| served, MCAP + Rerun on, 2 sessions |"):
        assert row in text
    for v in (*data["single"].values(), *(data["concurrent"][k] for k in ("bare", "served"))):
        assert v["n"] > 0 and 0 <= v["misses"] <= v["n"] and 0 < v["median"] <= v["p99"] <= v["p999"] <= v["max"]
    assert data["single"]["served"]["n"] == 300 and data["concurrent"]["served"]["n"] == 200
    assert any("recorded" in x for x in data["service_lines"])  # the service recorded the paced steps
    assert all(("**met**" in ln or "**not met**" in ln) for ln in lines if ln.startswith("| paced 1 kHz, MCAP"))
