"""The Rerun stream: one subtree per session, the recorded values, surfaces, a blueprint; loopback only; counted skips.

Every wait is bounded; nothing asserts a timing. The rerun CLI runs with its
analytics disabled.
"""

from __future__ import annotations

import logging
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import warnings
from pathlib import Path

import msgpack
import numpy as np
import pytest

from aerorom_service.online.evaluator import Simulation, SimulationOptions
from aerorom_service.telemetry.rerun_stream import (PALETTE, RerunStreamer, entity, fc_surfaces, labelled_range,
                                                    output_groups, output_scales, parse_target, series_colors)
from tools.synthetic import drive

os.environ["RERUN_ANALYTICS"] = "0"

SESSIONS = (
    {"sid": "one", "options": {"variant": "corrected", "blend": "1"}, "n": 90, "reset_at": 60},
    {"sid": "two", "options": {"variant": "corrected", "blend": "2", "out_of_box": "error"}, "n": 70},
)


def read_rrd(path) -> dict[str, list]:
    """entity path -> list of (step or None, value(s)) of every row of every chunk."""
    from rerun.chunk import RrdReader

    rows: dict[str, list] = {}
    reader = RrdReader(path)
    chunks = [ch for store in reader.recordings() for ch in reader.stream(store=store)]
    for ch in chunks:
        rb = ch.to_record_batch()
        names = rb.schema.names
        step = rb.column("step").to_pylist() if "step" in names else [None] * rb.num_rows
        for col in ("Scalars:scalars", "TextLog:text", "Tensor:data"):
            if col in names:
                vals = rb.column(col).to_pylist()
                rows.setdefault(ch.entity_path, []).extend(zip(step, vals))
    return rows


def series(rows, path) -> tuple[list, list]:
    """``(steps, values)`` of an entity's rows in step order; a value is the row's list of scalars."""
    pts = sorted(rows.get("/" + path, []), key=lambda sv: sv[0])
    return [s for s, _ in pts], [v for _, v in pts]


def test_targets_are_files_or_loopback_grpc_only():
    assert parse_target("out/live.rrd").kind == "file"
    t = parse_target("serve")
    assert (t.kind, t.url) == ("serve", "rerun+http://127.0.0.1:9876/proxy")
    assert parse_target("serve:9900").value == "9900"
    assert parse_target("connect:9877").value == "rerun+http://127.0.0.1:9877/proxy"
    assert parse_target("rerun+http://localhost:9876/proxy").kind == "connect"
    for bad in ("rerun+http://10.0.0.2:9876/proxy", "rerun+http://0.0.0.0:9876/proxy", "rerun://example.com:1/proxy",
                "serve:notaport", "connect:70000", "out.txt", "rerun+http://127.0.0.1:9876/"):
        with pytest.raises(ValueError):
            parse_target(bad)


@pytest.fixture(scope="module")
def streamed(hypersonic_small, tmp_path_factory):
    rom = hypersonic_small[0]
    path = tmp_path_factory.mktemp("rerun") / "live.rrd"
    rs = RerunStreamer([str(path)], recording_id="test-live", grid=9)
    runs = drive(rs, rom, SESSIONS)
    rs.close()
    return path, runs, rs.stats()


def test_the_rrd_holds_every_sessions_inputs_fc_and_outputs_on_step_and_sim_time(streamed, hypersonic_small):
    from rerun.chunk import RrdReader

    rom = hypersonic_small[0]
    path, runs, stats = streamed
    assert stats["skipped"] == 0 and stats["lost"] == 0
    rows = read_rrd(path)
    for r in runs:
        applied = [(s, res, req) for s, res, req in zip(r.seqs, r.results, r.requests) if res is not None]
        # a reset restarts seq: compare as multisets of (step, values)
        for group in ("outputs", "fc"):
            steps, vals = series(rows, entity(r.sid, group))
            assert sorted(zip(steps, vals)) == sorted((s, getattr(res, group).tolist()) for s, res, _ in applied)
        for group, field in (("conditions", "conditions"), ("modes", "q")):
            steps, vals = series(rows, entity(r.sid, "inputs", group))
            want = [(s, list(msgpack.unpackb(req)[field])) for s, _, req in applied]
            assert sorted(zip(steps, vals)) == sorted(want)
        # f_c as ppm from 1, and the outputs again in their view groups
        steps, vals = series(rows, entity(r.sid, "fc_ppm"))
        want = sorted((s, ((res.fc - 1.0) * 1e6).tolist()) for s, res, _ in applied)
        assert sorted(zip(steps, vals)) == want
        for key, names in output_groups(rom.outputs, output_scales(rom)):
            idx = [rom.outputs.index(n) for n in names]
            steps, vals = series(rows, entity(r.sid, "outputs", key))
            assert sorted(zip(steps, vals)) == sorted((s, res.outputs[idx].tolist()) for s, res, _ in applied)
    for ch in RrdReader(path).stream():
        if ch.entity_path.startswith("/sessions/") and ch.entity_path.endswith("/outputs") and ch.num_rows > 1:
            assert {"step", "sim_time"} <= set(ch.timeline_names)
            sim_time = ch.to_record_batch().column("sim_time").to_pylist()
            assert all(t.total_seconds() > 0 for t in sim_time)
    assert RrdReader(path).blueprints(), "no blueprint sent"


def test_events_are_a_text_log_per_session(streamed):
    path, runs, _ = streamed
    rows = read_rrd(path)
    one = " | ".join(v[0] for _, v in rows["/" + entity("one", "events")])
    assert "open: corrected, blend=1" in one and "reset" in one and "close" in one and "out_of_box" in one
    two = " | ".join(v[0] for _, v in rows["/" + entity("two", "events")])
    assert "refused seq" in two and "out_of_box" in two


def test_surfaces_are_shown_once_per_session_and_are_the_evaluators_fc(streamed, hypersonic_small):
    rom = hypersonic_small[0]
    path, _, _ = streamed
    rows = read_rrd(path)
    for sid, opts in (("one", SESSIONS[0]["options"]), ("two", SESSIONS[1]["options"])):
        surf = fc_surfaces(rom, opts, 9)
        for k, out in enumerate(rom.outputs):
            (row,) = rows["/" + entity(sid, "surfaces", out)]  # static: logged once
            tensor = row[1][0]
            assert tensor["shape"] == [len(rom.modes), 9, 9] and tensor["names"][0].startswith("mode")
            lo, hi = rom.box_lo[len(rom.conditions):], rom.box_hi[len(rom.conditions):]
            assert all(f"{q} {a:g}..{b:g}" in tensor["names"][1] for q, a, b in zip(rom.modes, lo, hi))
            assert np.array(tensor["buffer"]).tobytes() == surf["fc"][k].tobytes()
    # the surface values are the evaluator's f_c at those inputs, bit for bit (f_c has no memory)
    opts = SESSIONS[0]["options"]
    surf = fc_surfaces(rom, opts, 9)
    nc = len(rom.conditions)
    for i in range(len(rom.modes)):
        for a in (0, 4, 8):
            for j in (0, 3, 8):
                q = np.clip(np.zeros(len(rom.modes)), rom.box_lo[nc:], rom.box_hi[nc:])
                q[i] = surf["amplitudes"][i, a]
                r = Simulation(rom, SimulationOptions(**opts)).step([surf["machs"][j]], q)
                np.testing.assert_array_equal(surf["fc"][:, i, a, j], r.fc)


def test_a_linear_session_has_no_surfaces(hypersonic_small):
    assert fc_surfaces(hypersonic_small[0], {"variant": "linear"}) is None


def test_a_slow_viewer_thins_the_live_view_counts_every_skip_and_never_stalls_the_step_path(
        hypersonic_small, tmp_path, caplog):
    rom = hypersonic_small[0]
    gate = threading.Event()

    class SlowViewer(RerunStreamer):
        def _send_steps(self, pending):
            if pending:
                assert gate.wait(30), "test gate never opened"
            super()._send_steps(pending)

    path = tmp_path / "slow.rrd"
    rs = SlowViewer([str(path)], queue_size=8, surfaces=False)
    done = threading.Event()
    runs = []
    caplog.set_level(logging.WARNING, logger="aerorom.telemetry")
    producer = threading.Thread(target=lambda: (runs.extend(drive(rs, rom, [{"sid": "s", "options": {}, "n": 300}])),
                                                done.set()))
    producer.start()
    assert done.wait(30), "the step path stalled behind a slow viewer"
    skipped = rs.stats()["skipped"]
    assert skipped > 0 and rs.stats()["skipped_by_session"] == {"s": skipped}
    gate.set()
    rs.close()
    producer.join(10)
    rows = read_rrd(path)
    steps, _ = series(rows, entity("s", "outputs"))
    assert len(steps) == 300 - skipped  # every step not counted as skipped was shown
    _, counter = series(rows, entity("s", "skipped"))
    assert counter[-1] == [skipped]
    assert any("skipped" in v[0] for _, v in rows["/" + entity("s", "events")])
    assert any(f"skipped {skipped} step(s)" in r.getMessage() or "skipped" in r.getMessage() for r in caplog.records)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _listening(port: int) -> set[str]:
    """The local addresses listening on ``port`` (hex, from /proc/net/tcp and tcp6)."""
    found = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            addr, p = f[1].rsplit(":", 1)
            if int(p, 16) == port and f[3] == "0A":
                found.add(addr)
    return found


def _listening_of(pid: int) -> set[str]:
    """``addr:port`` (hex) of every listening TCP socket the process ``pid`` holds."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(name).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:
                found.add(f[1])
    return found


@pytest.fixture(scope="module")
def rerun_cli():
    """The rerun binary itself (not the ``rerun`` Python wrapper, so signals and pids are its own)."""
    try:
        import rerun_cli as pkg
    except ImportError:
        pytest.skip("the rerun CLI is not installed")
    exe = os.path.join(os.path.dirname(pkg.__file__), "rerun")
    if not os.access(exe, os.X_OK):
        pytest.skip("the rerun CLI binary is missing")
    env = {**os.environ, "RERUN_ANALYTICS": "0"}
    subprocess.run([exe, "analytics", "disable"], env=env, capture_output=True, timeout=60, check=True)
    return exe, env


def test_grpc_targets_serve_and_connect_on_loopback_only(hypersonic_small, tmp_path, rerun_cli):
    """Our server (serve:PORT) is bound to 127.0.0.1; a headless rerun CLI pulls from it and, as a viewer
    listening on 127.0.0.1, takes a second stream (connect:PORT); its saved .rrd holds both."""
    exe, env = rerun_cli
    rom = hypersonic_small[0]
    serve_port, viewer_port = _free_port(), _free_port()
    server = RerunStreamer([f"serve:{serve_port}"], recording_id="served", surfaces=False)
    assert _listening(serve_port) == {"0100007F"}  # 127.0.0.1, nothing else
    out = tmp_path / "viewer.rrd"
    viewer = subprocess.Popen([exe, "--bind", "127.0.0.1", "--port", str(viewer_port), "--connect",
                               server.targets[0].url, "--save", str(out)], env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 30
        while not _listening(viewer_port):
            assert viewer.poll() is None and time.monotonic() < deadline, "the rerun CLI did not start"
            time.sleep(0.05)
        assert _listening(viewer_port) == {"0100007F"}
        addrs = _listening_of(viewer.pid)
        assert addrs and all(a.startswith("0100007F:") for a in addrs), addrs  # the viewer listens on loopback only
        drive(server, rom, [{"sid": "via-server", "options": {}, "n": 40}])
        client = RerunStreamer([f"connect:{viewer_port}"], recording_id="connected", surfaces=False)
        drive(client, rom, [{"sid": "via-connect", "options": {}, "n": 30}])
        client.close()
        server.flush()

        def arrived() -> bool:
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # the CLI's .rrd has no footer until it stops
                    rows = read_rrd(out)
            except Exception:
                return False
            a = series(rows, entity("via-server", "outputs"))[0]
            b = series(rows, entity("via-connect", "outputs"))[0]
            return len(a) == 40 and len(b) == 30

        deadline = time.monotonic() + 30
        while not arrived():
            assert time.monotonic() < deadline, "the streams did not reach the viewer"
            time.sleep(0.2)
    finally:
        os.killpg(viewer.pid, signal.SIGINT)  # its own process group: only what this test started
        try:
            viewer.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(viewer.pid, signal.SIGKILL)
            viewer.wait(10)
        server.close()


# -- what the viewer shows ----------------------------------------------------------------------------
def _blueprint_of(path) -> dict[str, dict]:
    """The last blueprint in the .rrd: blueprint entity (``/view/ID``, ``/view/ID/PlotLegend``,
    ``/container/ID``, ...) -> {column: its last value}."""
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    best: dict[str, dict] = {}
    for store in reader.blueprints():  # one per send_blueprint; the last sent holds every tab
        props = _blueprint_props(reader, store)
        if len(props) > len(best):
            best = props
    return best


def _blueprint_props(reader, store) -> dict[str, dict]:
    props: dict[str, dict] = {}
    for ch in reader.stream(store=store):
        rb = ch.to_record_batch()
        for col in rb.schema.names:
            if ":" not in col:  # a time or row-id column
                continue
            vals = [v for v in rb.column(col).to_pylist() if v is not None]
            if vals:
                props.setdefault(ch.entity_path, {})[col.split(":", 1)[1]] = vals[-1]
    return props


def _one(v):
    return v[0] if isinstance(v, list) and len(v) == 1 else v


def test_the_blueprint_is_read_at_a_glance(streamed, hypersonic_small):
    """Tabs titled by ROM and options; conditions apart from modes; outputs grouped by scale; f_c in ppm;
    no legends over the data (the titles name the series); the whole run in view; a surface view per output."""
    rom = hypersonic_small[0]
    path, _, _ = streamed
    props = _blueprint_of(path)
    views = {k: v for k, v in props.items() if k.startswith("/view/") and k.count("/") == 2}
    origins = {_one(v["space_origin"]): (k, _one(v.get("display_name")), _one(v["class_identifier"]))
               for k, v in views.items()}
    groups = output_groups(rom.outputs, output_scales(rom))
    assert len(groups) >= 2 and not any({"cl", "gaf1"} <= set(g) for _, g in groups)
    for sid in ("one", "two"):
        want = [entity(sid, "inputs", "conditions"), entity(sid, "inputs", "modes"), entity(sid, "fc_ppm"),
                *[entity(sid, "outputs", key) for key, _ in groups],
                *[entity(sid, "surfaces", o) for o in rom.outputs], entity(sid, "events")]
        missing = [w for w in want if "/" + w not in origins]
        assert not missing, (missing, sorted(origins))
        assert "/" + entity(sid, "inputs") not in origins and "/" + entity(sid, "outputs") not in origins
        assert origins["/" + entity(sid, "inputs", "conditions")][1] == "conditions: mach"
        assert origins["/" + entity(sid, "inputs", "modes")][1] == "modes: q1, q2, q3"
        assert origins["/" + entity(sid, "fc_ppm")][1] == "f_c - 1 (ppm): " + ", ".join(rom.outputs)
        # the modes view's y range covers the sampled box, with at least 3 labelled (power-of-ten) ticks
        view = origins["/" + entity(sid, "inputs", "modes")][0]
        lo, hi = _one(props[view + "/ScalarAxis"]["range"])
        nc = len(rom.conditions)
        assert lo <= float(np.min(rom.box_lo[nc:])) and hi >= float(np.max(rom.box_hi[nc:])), (lo, hi)
        assert _labelled_ticks(lo, hi) >= 3, (lo, hi)
        # an output view with an explicit range (the gaf family of this ROM) gets labelled ticks too
        ranged = [key for key, _ in groups if "/" + entity(sid, "outputs", key) in origins
                  and origins["/" + entity(sid, "outputs", key)][0] + "/ScalarAxis" in props]
        assert ranged == [key for key, _ in groups if key.startswith("gaf")], ranged
        for key in ranged:
            lo, hi = _one(props[origins["/" + entity(sid, "outputs", key)][0] + "/ScalarAxis"]["range"])
            assert _labelled_ticks(lo, hi) >= 3, (key, lo, hi)
    # tab titles: the ROM's name and the options, not bare session ids
    titles = [str(_one(v.get("display_name"))) for k, v in props.items() if k.startswith("/container/")]
    tabs = [t for t in titles if rom.name in t]
    assert any("corrected blend 1" in t for t in tabs) and any("corrected blend 2" in t for t in tabs), titles
    assert not any(t.startswith("session ") for t in titles)
    # every time series view: the whole run on both timelines, its legend in the top-right corner
    series_views = [k for k, (_, _, cls) in ((k, origins[_one(v["space_origin"])]) for k, v in views.items())
                    if cls == "TimeSeries"]
    assert len(series_views) == 2 * (3 + len(groups))
    for k in series_views:
        assert _one(props[k + "/PlotLegend"]["visible"]) is False  # the titles name the series: no legend over data
        ranges = props[k + "/VisibleTimeRanges"]["ranges"]
        assert sorted(r["timeline"] for r in ranges) == ["sim_time", "step"]
        assert all(r["range"]["start"] is None and r["range"]["end"] is None for r in ranges)  # infinite: all of it


def _labelled_ticks(lo: float, hi: float) -> int:
    """Multiples of the largest power of ten below the span inside ``[lo, hi]``: the viewer's labelled ticks."""
    import math

    g = 10.0 ** math.floor(math.log10(hi - lo))
    return math.floor(hi / g) - math.ceil(lo / g) + 1


def test_labelled_range_widens_spans_that_would_read_0_alone():
    assert labelled_range(-60, 60) == pytest.approx((-108, 108))  # -66..66 would label "0" only
    assert labelled_range(-0.083, 0.064) == pytest.approx((-0.108, 0.108))
    assert labelled_range(5, 9) == pytest.approx((4.8, 9.2))  # 5, 6, 7, 8, 9 labelled: just padded
    assert labelled_range(5, 9, always=False) is None and labelled_range(-22, 20, always=False) is None
    for lo, hi in ((-60, 60), (-0.083, 0.064), (0, 1), (-3e-5, 7e-5), (250, 380), (-1, 1), (0.2, 0.3)):
        a, b = labelled_range(lo, hi)
        assert a < lo and b > hi and _labelled_ticks(a, b) >= 2, (lo, hi, a, b)


def test_output_groups_by_name_family_and_scale():
    outs = ["cl", "cd", "cm", "gaf1", "gaf2", "gaf3"]
    assert output_groups(outs) == [("cl_cd_cm", ["cl", "cd", "cm"]), ("gaf", ["gaf1", "gaf2", "gaf3"])]
    # a coefficient 40x smaller than the others gets its own axis
    got = output_groups(outs, [0.2, 0.005, 0.07, 0.09, 0.06, 0.06])
    assert got == [("cl_cm", ["cl", "cm"]), ("cd", ["cd"]), ("gaf", ["gaf1", "gaf2", "gaf3"])]
    assert output_groups(["y"]) == [("y", ["y"])]
    keys = [k for k, _ in output_groups(["a b", "a/b", "f_1", "f_2"], [1, 1e-3, 1, 1])]
    assert len(set(keys)) == len(keys) and all("/" not in k and " " not in k for k in keys)


def test_output_groups_of_the_test_rom_keep_each_view_within_the_scale_ratio(hypersonic_small):
    rom = hypersonic_small[0]
    scales = dict(zip(rom.outputs, output_scales(rom)))
    groups = output_groups(rom.outputs, scales)
    assert sorted(n for _, g in groups for n in g) == sorted(rom.outputs)
    assert any(g == ["gaf1", "gaf2", "gaf3"] for _, g in groups)
    assert not any(set(g) & {"cl", "cd", "cm"} and set(g) & {"gaf1", "gaf2", "gaf3"} for _, g in groups)
    for _, g in groups:
        assert max(scales[n] for n in g) / min(scales[n] for n in g) <= 10


def test_series_colours_are_stable_and_distinct_within_a_view():
    names = ["mach", "q1", "q2", "q3", "cl", "cd", "cm", "gaf1", "gaf2", "gaf3"]
    a, b = series_colors(names), series_colors(list(reversed(names)))
    assert a == b  # the same in every session, whatever the order
    assert len(set(a.values())) == len(names) and set(a.values()) <= set(PALETTE)


def test_the_recorded_series_carry_their_colours_in_both_sessions(streamed, hypersonic_small):
    """The SeriesLines of each session name and colour every series alike; no two alike in one entity."""
    from rerun.chunk import RrdReader

    rom = hypersonic_small[0]
    path, _, _ = streamed
    colours: dict[str, dict] = {"one": {}, "two": {}}
    for ch in RrdReader(path).stream():
        rb = ch.to_record_batch()
        if "SeriesLines:colors" not in rb.schema.names or not ch.entity_path.startswith("/sessions/"):
            continue
        sid = ch.entity_path.split("/")[2]
        names = rb.column("SeriesLines:names").to_pylist()[-1]
        cols = rb.column("SeriesLines:colors").to_pylist()[-1]
        assert len(set(cols)) == len(cols), ch.entity_path  # distinct within a view
        for n, c in zip(names, cols):
            assert colours[sid].setdefault(n, c) == c
    assert colours["one"] and colours["one"] == colours["two"]
    assert set(rom.outputs) <= set(colours["one"]) and "mach" in colours["one"]


def test_surfaces_carry_a_value_range_centred_on_one(streamed, hypersonic_small):
    from rerun.chunk import RrdReader

    rom = hypersonic_small[0]
    path, _, _ = streamed
    seen = set()
    for ch in RrdReader(path).stream():
        if "/surfaces/" not in ch.entity_path:
            continue
        rb = ch.to_record_batch()
        col = next(c for c in rb.schema.names if "value_range" in c)
        lo, hi = rb.column(col).to_pylist()[-1][0] if isinstance(rb.column(col).to_pylist()[-1][0], list) \
            else rb.column(col).to_pylist()[-1]
        data = np.array(rb.column("Tensor:data").to_pylist()[-1][0]["buffer"])
        assert lo < 1 < hi and abs((1 - lo) - (hi - 1)) < 1e-12
        assert lo <= data.min() and data.max() <= hi and (data.min() - lo < 1e-12 or hi - data.max() < 1e-12)
        seen.add(ch.entity_path.rsplit("/", 1)[1])
    assert seen == set(rom.outputs)


def test_an_800_step_session_arrives_in_few_large_chunks(hypersonic_small, tmp_path):
    """Steps arriving at 100/s (the sender thread sees a few at a time) are sent in chunks of ~1 s or more:
    before this, 800 steps made 229-237 chunks per series; measured now: 9-10 (bound 40)."""
    from rerun.chunk import RrdReader

    rom = hypersonic_small[0]
    path = tmp_path / "paced.rrd"
    rs = RerunStreamer([str(path)], policy="block", surfaces=False)

    class Paced:
        def session_opened(self, *a):
            rs.session_opened(*a)

        def event(self, *a):
            rs.event(*a)

        def step(self, *a):
            rs.step(*a)
            time.sleep(0.01)

    drive(Paced(), rom, [{"sid": "paced", "options": {}, "n": 800}])
    rs.close()
    chunks: dict[str, int] = {}
    rows: dict[str, int] = {}
    for ch in RrdReader(path).stream():
        if ch.num_rows > 1 or "Scalars:scalars" in ch.to_record_batch().schema.names:
            chunks[ch.entity_path] = chunks.get(ch.entity_path, 0) + 1
            rows[ch.entity_path] = rows.get(ch.entity_path, 0) + ch.num_rows
    for group in ("outputs", "fc", "fc_ppm", "inputs/modes"):
        p = "/" + entity("paced", group)
        assert rows[p] == 800 and chunks[p] <= 40, (p, chunks[p])
