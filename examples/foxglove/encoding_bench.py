"""Size on disk and recording cost per step of the MCAP log's encodings (docs/decisions.md, "Recording encoding").

    python examples/foxglove/encoding_bench.py [ROM.arom] [--steps 10000]

Precomputes ``--steps`` steps of one session of the ROM (default: the
service's default ROM) with the evaluator, exactly as the service would
reply, then records them:

* with :class:`McapRecorder` in-process (its writer thread, the real code):
  named/json (the default), named/msgpack, legacy/msgpack (format 1, wire
  bytes verbatim), legacy/json; the cost is the process CPU time from the
  first ``step()`` call to the end of ``close()`` divided by the steps
  (the producer's calls, the writer's encoding, zstd, writes);
* with a minimal loop of the same work for the named layout encoded as
  protobuf (per-session message types built at run time from the ROM's
  names, as a protobuf recorder would, the descriptor set as the MCAP
  schema), beside the same loop for json and msgpack, so the three
  encodings compare on equal terms. Needs the ``protobuf`` package (not a
  dependency of aerorom; the protobuf rows are skipped without it).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[2]))  # tools/ (development tools) from the checkout


def steps_of(rom, n: int):
    from aerorom_client import protocol as P
    from tools.synthetic import _apply, schedule

    from aerorom_service.online.evaluator import Simulation, SimulationOptions

    sim = Simulation(rom, SimulationOptions())
    c, q = schedule(rom, n, 0)
    out = []
    seq = 1
    for i in range(n):
        payload = P.encode(P.step_request(seq, seq * rom.dt, c[i].tolist(), q[i].tolist()))
        reply, r, s, t = _apply(sim, "bench", payload, seq)
        if r is None:
            continue
        out.append((payload, reply, t, s, r))
        seq += 1
    return out


def bench_recorder(rom, steps, encoding: str, layout: str, d: Path) -> tuple[int, float]:
    from aerorom_service.telemetry.interface import session_info
    from aerorom_service.telemetry.mcap_recorder import McapRecorder

    path = d / f"rec-{layout}-{encoding}.mcap"
    rec = McapRecorder(path=path, encoding=encoding, layout=layout, queue_size=len(steps) + 16)
    rec.session_opened("bench", session_info(rom, rom.name, {}))
    t0 = time.process_time()
    for payload, reply, t, seq, r in steps:
        rec.step("bench", payload, reply, t, seq, r)
    rec.event("bench", "close", {"reason": "closed", "message": "", "steps": len(steps)})
    rec.close()
    return path.stat().st_size, (time.process_time() - t0) / len(steps) * 1e6


def _proto_types(rom):
    """Per-ROM protobuf messages (inputs, outputs, corrections) with a double field per name."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(name="aerorom_bench.proto", package="aerorom", syntax="proto3")

    def msg(name, fields):
        m = fdp.message_type.add(name=name)
        for k, (fname, ftype, label, tname) in enumerate(fields, 1):
            f = m.field.add(name=fname, number=k, type=ftype, label=label)
            if tname:
                f.type_name = tname

    opt, rep = F.LABEL_OPTIONAL, F.LABEL_REPEATED
    msg("Inputs", [(n, F.TYPE_DOUBLE, opt, None) for n in list(rom.conditions) + list(rom.modes)])
    msg("PerOutput", [(n, F.TYPE_DOUBLE, opt, None) for n in rom.outputs])
    head = [("session", F.TYPE_STRING, opt, None), ("v", F.TYPE_INT64, opt, None), ("seq", F.TYPE_INT64, opt, None),
            ("t", F.TYPE_DOUBLE, opt, None)]
    msg("StepInputs", head + [("inputs", F.TYPE_MESSAGE, opt, ".aerorom.Inputs")])
    per = lambda names: [(n, F.TYPE_MESSAGE, opt, ".aerorom.PerOutput") for n in names]  # noqa: E731
    msg("StepOutputs", head + [("n", F.TYPE_INT64, opt, None)] + per(["outputs", "fc", "y_conv"])
        + [("weights", F.TYPE_DOUBLE, rep, None), ("out_of_box", F.TYPE_INT64, opt, None),
           ("compute_us", F.TYPE_DOUBLE, opt, None)])
    msg("StepCorrections", head + [("n", F.TYPE_INT64, opt, None)] + per(["fc", "y_conv", "y_lin", "y_corr", "q0"])
        + [("weights", F.TYPE_DOUBLE, rep, None), ("out_of_box", F.TYPE_INT64, opt, None)])
    pool = descriptor_pool.DescriptorPool()
    fd = pool.Add(fdp)
    fds = descriptor_pb2.FileDescriptorSet(file=[fdp]).SerializeToString()
    cls = {k: message_factory.GetMessageClass(fd.message_types_by_name[k])
           for k in ("StepInputs", "StepOutputs", "StepCorrections")}
    return cls, fds


def bench_loop(rom, steps, encoding: str, d: Path) -> tuple[int, float]:
    """The recorder's writer work, inline: decode the wire messages, name the values, encode, write (zstd)."""
    import msgpack
    from mcap.writer import CompressionType, Writer

    from aerorom_service.telemetry import channels as C

    info = {"conditions": list(rom.conditions), "modes": list(rom.modes), "outputs": list(rom.outputs),
            "rom_name": rom.name}
    path = d / f"loop-{encoding}.mcap"
    f = open(path, "wb")
    w = Writer(f, chunk_size=64 * 1024, compression=CompressionType.ZSTD)
    w.start()
    kinds = ("inputs", "outputs", "corrections")
    if encoding == "protobuf":
        cls, fds = _proto_types(rom)
        names = {"inputs": "aerorom.StepInputs", "outputs": "aerorom.StepOutputs",
                 "corrections": "aerorom.StepCorrections"}
        sch = {k: w.register_schema(names[k], "protobuf", fds) for k in kinds}
    else:
        sch = {}
        for k in kinds:
            name, data = C.channel_schema(k, info)
            sch[k] = w.register_schema(name, "jsonschema", data)
    ch = {k: w.register_channel(f"/rom/x/s1/{k}", encoding, sch[k]) for k in kinds}
    enc = C.encoder(encoding) if encoding != "protobuf" else None
    t0 = time.process_time()
    for i, (payload, reply, t, seq, r) in enumerate(steps):
        req = msgpack.unpackb(payload)
        rep = msgpack.unpackb(reply)
        rec = {"v": 1, "seq": seq, "t": t, "n": int(r.n), "fc": r.fc.tolist(), "y_conv": r.y_conv.tolist(),
               "y_lin": r.y_lin.tolist(), "y_corr": r.y_corr.tolist(), "q0": r.q0.tolist(),
               "weights": r.weights.tolist(), "out_of_box": int(r.out_of_box)}
        msgs = {k: C.to_named(k, m, "bench", info) for k, m in (("inputs", req), ("outputs", rep), ("corrections", rec))}
        if encoding == "protobuf":
            data = {}
            for k, m in msgs.items():
                p = cls[{"inputs": "StepInputs", "outputs": "StepOutputs", "corrections": "StepCorrections"}[k]]()
                for key, v in m.items():
                    if isinstance(v, dict):
                        sub = getattr(p, key)
                        for n, x in v.items():
                            setattr(sub, n, x)
                    elif isinstance(v, list):
                        getattr(p, key).extend(v)
                    else:
                        setattr(p, key, v)
                data[k] = p.SerializeToString()
        else:
            data = {k: enc(m) for k, m in msgs.items()}
        now = time.time_ns()
        for k in kinds:
            w.add_message(ch[k], log_time=now, publish_time=now, data=data[k], sequence=i)
    w.finish()
    f.close()
    return path.stat().st_size, (time.process_time() - t0) / len(steps) * 1e6


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("rom", nargs="?")
    p.add_argument("--steps", type=int, default=10000)
    a = p.parse_args(argv)
    from aerorom_service.rom.file import load_rom

    if a.rom is None:
        from aerorom_service.defaults import ensure_default_rom

        a.rom = ensure_default_rom()
    rom = load_rom(a.rom)
    t = time.perf_counter()
    steps = steps_of(rom, a.steps)
    print(f"{rom.name}: {len(steps)} steps precomputed in {time.perf_counter() - t:.1f} s "
          f"({len(rom.conditions) + len(rom.modes)} inputs, {len(rom.outputs)} outputs)", flush=True)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        for layout, enc in (("named", "json"), ("named", "msgpack"), ("legacy", "msgpack"), ("legacy", "json")):
            size, us = bench_recorder(rom, steps, enc, layout, d)
            rows.append((f"McapRecorder {layout}/{enc}", size, us))
            print(f"{rows[-1][0]:32s} {size / 1e6:7.2f} MB  {size / len(steps):6.0f} B/step  {us:6.1f} us/step",
                  flush=True)
        for enc in ("json", "msgpack", "protobuf"):
            if enc == "protobuf":
                try:
                    import google.protobuf  # noqa: F401
                except ImportError:
                    print("protobuf: not installed, skipped")
                    continue
            size, us = bench_loop(rom, steps, enc, d)
            rows.append((f"loop named/{enc}", size, us))
            print(f"{rows[-1][0]:32s} {size / 1e6:7.2f} MB  {size / len(steps):6.0f} B/step  {us:6.1f} us/step",
                  flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
