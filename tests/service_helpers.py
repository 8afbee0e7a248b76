"""Helpers for the service/client tests: free loopback ports, service and router processes, raw Zenoh.

Every process here listens and connects on tcp/127.0.0.1 only, with
multicast and gossip scouting off; every wait is bounded.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import zenoh

from aerorom_client import protocol as P
from aerorom_client.config import zenoh_config
from tools.service_process import START_TIMEOUT, ServiceProcess, endpoint, free_port  # noqa: F401 (shared helpers)
from tools.service_process import LineReader as _Reader

ROOT = Path(__file__).resolve().parents[1]
PY = sys.executable

ROUTER_CODE = """
import json, sys, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"router"')
c.insert_json5("scouting/multicast/enabled", "false")
c.insert_json5("scouting/gossip/enabled", "false")
c.insert_json5("listen/endpoints", json.dumps([sys.argv[1]]))
with zenoh.open(c) as z:
    print("router ready", flush=True)
    sys.stdin.read()
"""


class RouterProcess:
    """A bare Zenoh router on loopback; ends when its stdin closes."""

    def __init__(self, port: int | None = None):
        self.port = port or free_port()
        self.endpoint = endpoint(self.port)
        self.proc = subprocess.Popen([PY, "-c", ROUTER_CODE, self.endpoint], stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        self.out = _Reader(self.proc.stdout)
        self.out.wait_for("router ready", START_TIMEOUT)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)

    def __enter__(self) -> "RouterProcess":
        return self

    def __exit__(self, *exc) -> None:
        self.stop()


class RawClient:
    """A bare Zenoh session that speaks the protocol by hand (for malformed and out-of-order messages)."""

    def __init__(self, ep: str, prefix: str = "aerorom"):
        self.z = zenoh.open(zenoh_config(ep, mode="client"))
        self.keys = P.Keys(prefix)
        self._wait_instance()

    def _wait_instance(self, timeout: float = 10.0) -> None:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if any(r.ok is not None for r in self.z.liveliness().get(self.keys.alive_instances(), timeout=1.0)):
                return
            time.sleep(0.05)
        raise TimeoutError("no instance visible")

    def query(self, key: str, payload: bytes | None, timeout: float = 10.0) -> list[dict]:
        out = []
        kw = {"timeout": timeout, "target": zenoh.QueryTarget.ALL, "consolidation": zenoh.ConsolidationMode.NONE}
        if payload is not None:
            kw["payload"] = payload
        for r in self.z.get(key, **kw):
            if r.ok is not None:
                out.append(P.decode(r.ok.payload.to_bytes(), 64 << 20))
        return out

    def catalogs(self) -> dict[str, dict]:
        return {m["instance"]: m for m in self.query(self.keys.catalog_all(), P.encode(P.catalog_request()))}

    def ctl(self, iid: str, op: str, msg: dict | bytes) -> dict:
        payload = msg if isinstance(msg, bytes) else P.encode(msg)
        replies = self.query(self.keys.ctl(iid, op), payload)
        assert len(replies) == 1, replies
        return replies[0]

    def open(self, iid: str, rom: str, client: str = "raw-client", **options) -> dict:
        return self.ctl(iid, "open", P.open_request(rom, client, options))

    def step_bytes(self, session: dict, payload: bytes) -> bytes:
        replies = list(self.z.get(session["keys"]["step"], payload=payload, timeout=10.0))
        oks = [r.ok.payload.to_bytes() for r in replies if r.ok is not None]
        assert len(oks) == 1, replies
        return oks[0]

    def step(self, session: dict, payload: bytes | dict) -> dict:
        if isinstance(payload, dict):
            payload = P.encode(payload)
        return P.decode(self.step_bytes(session, payload), 64 << 20)

    def close(self) -> None:
        self.z.close()

    def __enter__(self) -> "RawClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def wait_until(predicate, timeout: float = 10.0, interval: float = 0.05, what: str = "condition"):
    """Poll ``predicate`` until it returns a truthy value (returned) or ``timeout`` passes (AssertionError)."""
    deadline = time.monotonic() + timeout
    while True:
        value = predicate()
        if value:
            return value
        if time.monotonic() >= deadline:
            raise AssertionError(f"{what} not reached within {timeout} s")
        time.sleep(interval)


def dumps(obj) -> str:
    return json.dumps(obj)
