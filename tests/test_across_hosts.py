"""The deployment of docs/deployment.md across hosts: network namespaces, a real bridge, TLS + mTLS + ACL.

Five "hosts", each a network namespace made here (addresses from 198.18.0.0/24, RFC 2544's
benchmarking range, only inside these namespaces; all deleted at the end, whatever happens):

* ``router``: a bridge ``br0`` at 198.18.0.1 and the Zenoh router
  (``python -m aerorom_service.serve.security router``) on ``tls/198.18.0.1:7447``, mTLS and the
  ACL that ``... security config`` generates;
* ``east``, ``west``: one ``aerorom serve`` instance each (instance ids ``east``/``west``), client
  mode, ``listen = []``, ``session_ids = "owner"``, their own certificate;
* ``alice``, ``bob``: one ``aerorom_client`` driver each (``python -m tests.netns client``).

Every host has one veth on the router's bridge. Scouting is off everywhere (the router config,
the service and ``aerorom_client`` force multicast and gossip off). Then: both clients step a
session on both instances (bit-identical to an in-process ``Simulation``); the router is killed
(SIGKILL) and restarted: a step sent while it is down times out (nothing applied); ``east`` (the
default ``--client-grace`` of 1 s) has freed its sessions by the time the clients relink, and their
next step gets ``unknown_session`` (then ``reopen()``), while ``west`` (``client_grace = 60``) keeps
them and they step on with the same bits (docs/deployment.md, "Across hosts"); then alice's link
gets 2 ms of delay on its egress (``tc ... netem delay 2ms``, or, on a kernel without ``sch_netem``
like this one, the equivalent delay line of tests/netns.py) and every step still gives the same
bits. The round trips with and without the delay are printed (``-s``).
"""

from __future__ import annotations

import shutil
import signal
import statistics
import subprocess
import time

import numpy as np
import pytest

from aerorom_service.online.evaluator import Simulation, SimulationOptions
from aerorom_service.serve.security import make_test_pki

from .netns import ROUTER_ADDR, Client, Topology, namespaces_unavailable, netem_delay
from .helpers import same_bits
from .service_helpers import PY, ROOT

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI for test certificates"),
              pytest.mark.skipif(shutil.which("ip") is None or shutil.which("tc") is None,
                                 reason="needs iproute2 (ip, tc)")]

START = 60.0
PORT = 7447
ENDPOINT = f"tls/{ROUTER_ADDR}:{PORT}"
INSTANCES = ("east", "west")
GRACE = {"east": None, "west": 60.0}  # --client-grace: east the default (1 s), west longer than a router restart
CLIENTS = ("alice", "bob")
N_STEPS = 30  # per session and phase


def _router_certificate(pki: dict, folder, name: str = "aerorom-router") -> tuple:
    """``name``'s certificate again, from the same test CA, naming the router's address (SAN IP:198.18.0.1).

    ``make_test_pki`` writes SAN 127.0.0.1/localhost only; a client checks the router's name."""
    ca_crt, ca_key = pki["ca"]
    crt, key = pki[name]
    csr, ext = folder / f"{name}.csr", folder / f"{name}.ext"
    ext.write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                   f"extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:{ROUTER_ADDR},IP:127.0.0.1\n")
    for args in (["req", "-new", "-key", str(key), "-out", str(csr), "-subj", f"/CN={name}"],
                 ["x509", "-req", "-in", str(csr), "-CA", str(ca_crt), "-CAkey", str(ca_key), "-CAcreateserial",
                  "-out", str(crt), "-days", "2", "-extfile", str(ext)]):
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)
    return crt, key


@pytest.fixture
def hosts():
    why = namespaces_unavailable()
    if why:
        pytest.skip(f"no network namespaces here: {why}")
    topo = Topology(["east", "west", *CLIENTS])
    names = topo.names()
    try:
        yield topo
    finally:
        topo.close()
        left = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True, timeout=30).stdout
        assert not [n for n in names if n in left.split()], f"namespaces left behind: {left}"


class Sess:
    """A client's session on one instance, and every input it has been stepped with since it was opened."""

    def __init__(self, client: Client, key: str, instance: str, seed: int):
        self.client, self.key, self.instance = client, key, instance
        self.rng = np.random.default_rng(seed)
        self.x: list[np.ndarray] = []
        self.served: list[list[float]] = []
        self.id = None

    def inputs(self, n: int) -> np.ndarray:
        return np.column_stack([self.rng.uniform(6.0, 8.0, n), self.rng.uniform(-5, 5, (n, 3))])

    def opened(self, ans: dict, instance: str | None = None) -> None:
        assert ans["ok"], ans
        assert instance in (None, ans["instance"]) and ans["session"].startswith(self.client.identity + "-"), ans
        self.id, self.instance, self.x, self.served = ans["session"], ans["instance"], [], []

    def send(self, n: int, timeout: float = 10.0):
        """Send ``n`` steps (fresh inputs) to the client driver; :meth:`collect` takes the answer."""
        x = self.inputs(n)
        return x, timeout, self.client.send(op="step", key=self.key, x=x.tolist(), timeout=timeout)

    def collect(self, sent) -> dict:
        x, timeout, n = sent
        ans = self.client.answer(n, wait=timeout * len(x) + 30)
        k = len(ans.get("outputs", []))  # the steps applied: their inputs join the session's history
        self.x += list(x[:k])
        self.served += [[float.fromhex(v) for v in row] for row in ans.get("outputs", [])]
        return ans

    def step(self, n: int, timeout: float = 10.0) -> dict:
        return self.collect(self.send(n, timeout))

    def identical(self, rom) -> bool:
        X = np.array(self.x)
        ref = Simulation(rom, SimulationOptions()).run(X[:, :1], X[:, 1:]).outputs
        return same_bits(self.served, ref)


def _rtt(answers: list[dict]) -> dict:
    r = [v for a in answers for v in a["rtt_us"][3:]]  # the first steps of a call warm up
    r.sort()
    return {"n": len(r), "median_us": statistics.median(r), "p90_us": r[int(0.9 * (len(r) - 1))]}


def _listening(topo: Topology, ns: str) -> list[str]:
    out = topo.exec(ns, "ss", "-Hltnu").stdout.split("\n")
    return sorted(line.split()[4] for line in out if line.strip())


def test_two_services_two_clients_across_hosts_through_a_tls_router_restart_and_a_slow_link(
        hosts, served_rom_file, hypersonic_small, tmp_path):
    topo, rom = hosts, hypersonic_small[0]
    pki = make_test_pki(tmp_path / "pki", ["aerorom-router", "aerorom-service", *CLIENTS])
    router_crt, router_key = _router_certificate(pki, tmp_path / "pki")
    ca = str(pki["ca"][0])
    cfg = subprocess.run(
        [PY, "-m", "aerorom_service.serve.security", "config", "--listen", ENDPOINT, "--root-ca", ca,
         "--certificate", str(router_crt), "--private-key", str(router_key),
         "--service", "aerorom-service", *[a for c in CLIENTS for a in ("--client", c)]],
        capture_output=True, text=True, timeout=60, cwd=ROOT, check=True).stdout
    router_json = tmp_path / "router.json5"
    router_json.write_text(cfg)

    def start_router():
        r = topo.start(topo.router, [PY, "-m", "aerorom_service.serve.security", "router", str(router_json)])
        r.wait_for("ready", START)
        return r

    router = start_router()
    services = {}
    for iid in INSTANCES:
        toml = tmp_path / f"serve-{iid}.toml"
        toml.write_text('mode = "client"\nlisten = []\n'
                        f'connect = ["{ENDPOINT}"]\n'
                        f'tls_root_ca = "{ca}"\ntls_certificate = "{pki["aerorom-service"][0]}"\n'
                        f'tls_private_key = "{pki["aerorom-service"][1]}"\n'
                        f'session_ids = "owner"\ninstance_id = "{iid}"\nprefix = "aerorom"\n'
                        + (f"client_grace = {GRACE[iid]}\n" if GRACE[iid] is not None else ""))
        services[iid] = topo.start(topo.ns[iid], [PY, "-m", "aerorom_service.serve", "--config", str(toml),
                                                  "--roms", str(served_rom_file)])
    for iid, s in services.items():
        s.wait_for("ready", START)
    clients = {c: Client(topo, topo.ns[c], ENDPOINT, {"root_ca": ca, "certificate": pki[c][0],
                                                      "private_key": pki[c][1]}, c) for c in CLIENTS}

    # only the router listens, on its bridge address; services and clients listen nowhere
    assert _listening(topo, topo.router) == [f"{ROUTER_ADDR}:{PORT}"]
    for h in (*INSTANCES, *CLIENTS):
        assert _listening(topo, topo.ns[h]) == [], h

    # -- 1. both clients, both instances, across the bridge ------------------------------------
    for c in clients.values():
        assert sorted(c.call(op="instances", timeout=5.0)["instances"]) == sorted(INSTANCES)
    sessions = [Sess(clients[c], f"{c}@{i}", i, seed=10 * k + j)
                for k, c in enumerate(CLIENTS) for j, i in enumerate(INSTANCES)]
    for s in sessions:
        s.opened(s.client.call(op="open", key=s.key, rom=rom.name, instance=s.instance), s.instance)
    plain = {s.key: s.step(N_STEPS) for s in sessions}
    for s in sessions:
        assert plain[s.key]["ok"], plain[s.key]
        assert s.identical(rom), s.key

    # -- 2. the router is killed (SIGKILL) and restarted ----------------------------------------------
    by = {s.key: s for s in sessions}
    old = {s.key: s.id for s in sessions}
    t_kill = time.monotonic()
    router.kill(signal.SIGKILL)
    router.p.wait(timeout=10)
    # with the router down: one step each, on the instance that keeps (alice) and the one that frees (bob)
    pending = {k: by[k].send(1, timeout=3.0) for k in ("alice@west", "bob@east")}
    during = {k: by[k].collect(v) for k, v in pending.items()}
    router = start_router()
    t_up = time.monotonic() - t_kill
    relinked = {}
    for name, c in clients.items():  # Zenoh relinks by itself: until both instances answer again
        deadline = time.monotonic() + 30
        while sorted(c.call(op="instances", timeout=1.0)["instances"]) != sorted(INSTANCES):
            assert time.monotonic() < deadline, f"{name} never saw both instances again"
        relinked[name] = time.monotonic() - t_kill
    after = {s.key: s.step(1, timeout=5.0) for s in sessions}
    print(f"\nrouter SIGKILLed and restarted: ready again {t_up:.2f} s after the kill; both instances visible "
          "again after " + ", ".join(f"{k} {v:.2f} s" for k, v in relinked.items()))
    for when, answers in (("router down", during), ("router back", after)):
        for k, a in answers.items():
            print(f"  {k}, a step with the {when}: {a.get('error') or 'ok'} after {a['elapsed_s'] * 1e3:.0f} ms")
    # docs/deployment.md, "Across hosts": steps time out while the router is down (nothing applied); the instance
    # frees the sessions once the client's token has been gone for --client-grace (east: 1 s), and the client
    # learns it at its next step (unknown_session); an instance with a longer grace (west) keeps them, same bits
    for k, a in during.items():
        assert not a["ok"] and a["error"] == "StepTimeout" and a["completed"] == 0, a
    for k, a in after.items():
        if by[k].instance == "west":
            assert a["ok"], a
        else:
            assert not a["ok"] and a["error"] == "UnknownSessionError" and a["completed"] == 0, a
            assert f"closed session {old[k]} (client_gone)" in services["east"].log()
            by[k].opened(by[k].client.call(op="reopen", key=k))  # a fresh session from rest, on any instance
    recovered = {s.key: s.step(N_STEPS) for s in sessions}
    for s in sessions:
        assert recovered[s.key]["ok"], recovered[s.key]
        assert s.identical(rom), s.key  # the kept sessions: their whole history across the restart
    assert {k: by[k].id == old[k] for k in old} == {s.key: s.key.endswith("@west") for s in sessions}
    for iid, svc in services.items():
        assert svc.alive(), f"{iid}: {svc.log()[-2000:]}"

    # -- 3. 2 ms more on alice's link --------------------------------------------------------------
    before = {c: _rtt([a for k, a in recovered.items() if k.startswith(c + "@")]) for c in CLIENTS}
    how, _line = netem_delay(topo, topo.ns["alice"], "eth0", 2.0)
    slow = {}
    for s in sessions:
        slow[s.key] = s.step(N_STEPS)
        assert slow[s.key]["ok"], slow[s.key]
        assert s.identical(rom), s.key
    delayed = {c: _rtt([a for k, a in slow.items() if k.startswith(c + "@")]) for c in CLIENTS}
    print(f"delay on alice's eth0: {how}")
    for c in CLIENTS:
        print(f"  {c}: step round trip median {before[c]['median_us']:.0f} us, p90 {before[c]['p90_us']:.0f} us; "
              f"with 2 ms on alice's link: median {delayed[c]['median_us']:.0f} us, p90 {delayed[c]['p90_us']:.0f} us "
              f"({delayed[c]['n']} steps each)")
    for iid, svc in services.items():
        assert svc.alive(), f"{iid}: {svc.log()[-2000:]}"
