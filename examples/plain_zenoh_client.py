"""A client of the aerorom service in plain Zenoh and msgpack, no aerorom code: docs/protocol.md, step by step.

    python examples/plain_zenoh_client.py tcp/127.0.0.1:7447 --steps 5 [--rom ID] [--prefix aerorom]

Zenoh peer mode, connected to the endpoint given, listening on loopback only, multicast and gossip scouting off.
Replies carry outputs as positional arrays: their names are the ROM's "outputs" (catalog or open reply), in order.
Floats are printed with repr, which round-trips: the printed numbers are the wire's doubles.
"""
import argparse, json, math, time, uuid

import msgpack
import zenoh

cli = argparse.ArgumentParser(description=__doc__.splitlines()[0])
cli.add_argument("endpoint"), cli.add_argument("--prefix", default="aerorom"), cli.add_argument("--rom")
cli.add_argument("--steps", type=int, default=5)
args = cli.parse_args()
conf = zenoh.Config()
for key, value in {"mode": "peer", "connect/endpoints": [args.endpoint], "listen/endpoints": ["tcp/127.0.0.1:0"],
                   "scouting/multicast/enabled": False, "scouting/gossip/enabled": False}.items():
    conf.insert_json5(key, json.dumps(value))


def ask(z, key, msg, within=10.0):
    """Query `key` with one msgpack map until a reply comes; a retry sends the same bytes (a step: same seq)."""
    payload, deadline = msgpack.packb({"v": 1, **msg}), time.monotonic() + within
    while time.monotonic() < deadline:
        for reply in z.get(key, payload=payload, encoding="application/msgpack", timeout=1.0,
                           target=zenoh.QueryTarget.ALL, consolidation=zenoh.ConsolidationMode.NONE):
            if reply.ok is not None:
                answer = msgpack.unpackb(reply.ok.payload.to_bytes())
                if "error" in answer:  # errors are ordinary replies: {"v", "error", "message", ...}
                    raise SystemExit(f"{key}: [{answer['error']}] {answer['message']}")
                return answer
        time.sleep(0.1)  # nobody answered yet (the link is still coming up)
    raise SystemExit(f"no reply on {key} within {within} s")


with zenoh.open(conf) as z:
    cid = uuid.uuid4().hex[:16]
    token = z.liveliness().declare_token(f"{args.prefix}/alive/c/{cid}")  # gone: the service frees our sessions
    cat = ask(z, f"{args.prefix}/i/*/ctl/catalog", {})  # an instance's catalog: {"instance", "roms": [...], ...}
    rom = next(r for r in cat["roms"] if args.rom in (None, r["id"], r["name"]))
    iid, inputs = cat["instance"], rom["conditions"] + rom["modes"]
    s = ask(z, f"{args.prefix}/i/{iid}/ctl/open", {"rom": rom["id"], "client": cid, "options": {}})
    names = s["rom"]["outputs"]  # THE lookup: reply["outputs"][k] is output names[k]
    print(f"session {s['session']} on {rom['id']} at instance {iid}: inputs {inputs}, outputs {names}")
    box = rom["box"]
    for n in range(args.steps):  # seq 1, 2, ... : each step applied once, in order
        c = [0.5 * (box[k][0] + box[k][1]) for k in rom["conditions"]]  # conditions: the middle of the box
        q = [0.5 * box[k][1] * math.sin(0.3 * (n + 1) * (j + 1)) for j, k in enumerate(rom["modes"])]
        r = ask(z, s["keys"]["step"], {"seq": n + 1, "t": n * rom["dt"], "conditions": c, "q": q})
        print(f"step {r['seq']} t={r['t']!r} in " + " ".join(f"{k}={v!r}" for k, v in zip(inputs, c + q)))
        print(f"step {r['seq']} out " + " ".join(f"{k}={v!r}" for k, v in zip(names, r["outputs"]))
              + f" out_of_box={r['out_of_box']}")
    closed = ask(z, f"{args.prefix}/i/{iid}/ctl/close", {"session": s["session"]})
    print(f"closed session {closed['session']} after {closed['steps']} steps")
    token.undeclare()
