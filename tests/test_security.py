"""TLS, mTLS and the router ACL of docs/deployment.md, on tls/127.0.0.1 with certificates made here.

One deployment per module: a Zenoh router (``python -m aerorom_service.serve.security router``)
listening on ``tls/127.0.0.1:PORT`` with mTLS and the ACL that ``... security config`` generates;
one ``aerorom serve`` instance in client mode behind it (``--config serve.toml``: no listener,
``session_ids = "owner"``, its own certificate); clients ``alice`` and ``bob`` in the ACL, ``carol``
with a certificate of the same CA but not in the ACL, and an ``alice`` certificate from another CA.
Scouting is off everywhere; nothing listens off loopback.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time

import numpy as np
import pytest
import zenoh

from aerorom_client import connect
from aerorom_client import protocol as P
from aerorom_client.config import zenoh_config
from aerorom_client.errors import NoServiceError, ProtocolViolation, SessionLost, StepTimeout, UnknownSessionError
from aerorom_service.online.evaluator import Simulation, SimulationOptions
from tools.service_process import LineReader, free_port
from aerorom_service.serve.security import make_test_pki, router_acl, router_config

from .helpers import same_bits
from .service_helpers import PY, ROOT

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl CLI for test certificates")

START = 60.0


class _Proc:
    def __init__(self, cmd: list[str], ready: str):
        self.p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                  env={**os.environ, "PYTHONUNBUFFERED": "1"})
        self.out, self.err = LineReader(self.p.stdout), LineReader(self.p.stderr)
        self.ready = self.out.wait_for(ready, START)

    def log(self) -> str:
        return "".join(self.err.lines)

    def stop(self) -> None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=10)


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    d = tmp_path_factory.mktemp("pki")
    good = make_test_pki(d / "good", ["aerorom-router", "aerorom-service", "alice", "bob", "carol"])
    rogue = make_test_pki(d / "rogue", ["alice"], ca_name="rogue-ca")
    return {"good": good, "rogue": rogue}


def tls_of(pki, name: str, which: str = "good", ca: str | None = None) -> dict:
    crt, key = pki[which][name]
    return {"root_ca": str(pki[ca or "good"]["ca"][0]), "certificate": str(crt), "private_key": str(key)}


@pytest.fixture(scope="module")
def deployment(pki, served_rom_file, tmp_path_factory):
    d = tmp_path_factory.mktemp("deploy")
    port = free_port()
    ep = f"tls/127.0.0.1:{port}"
    g = pki["good"]
    cfg = subprocess.run(
        [PY, "-m", "aerorom_service.serve.security", "config", "--listen", ep, "--root-ca", str(g["ca"][0]),
         "--certificate", str(g["aerorom-router"][0]), "--private-key", str(g["aerorom-router"][1]),
         "--service", "aerorom-service", "--client", "alice", "--client", "bob"],
        capture_output=True, text=True, timeout=60, cwd=ROOT, check=True).stdout
    (d / "router.json5").write_text(cfg)
    (d / "serve.toml").write_text(
        'mode = "client"\nlisten = []\n'
        f'connect = ["{ep}"]\n'
        f'tls_root_ca = "{g["ca"][0]}"\ntls_certificate = "{g["aerorom-service"][0]}"\n'
        f'tls_private_key = "{g["aerorom-service"][1]}"\n'
        'session_ids = "owner"\ninstance_id = "sec"\nprefix = "aerorom"\n')
    router = _Proc([PY, "-m", "aerorom_service.serve.security", "router", str(d / "router.json5")], "ready")
    service = None
    try:
        service = _Proc([PY, "-m", "aerorom_service.serve", "--config", str(d / "serve.toml"),
                         "--roms", str(served_rom_file)], "ready")
        yield {"endpoint": ep, "port": port, "router": router, "service": service, "dir": d}
    finally:
        if service is not None:
            service.stop()
        router.stop()


def _inputs(n: int, seed: int):
    rng = np.random.default_rng(seed)
    return np.column_stack([np.linspace(6.0, 8.0, n), rng.uniform(-5, 5, (n, 3))])


def _reference(rom, X) -> np.ndarray:
    return Simulation(rom, SimulationOptions()).run(X[:, :1], X[:, 1:]).outputs


def _raw(ep: str, tls: dict) -> zenoh.Session:
    return zenoh.open(zenoh_config(ep, mode="client", tls=tls))


# -- configuration -----------------------------------------------------------------------------
def test_the_router_config_is_tls_with_mtls_and_its_acl_denies_by_default():
    acl = router_acl(["aerorom-service"], ["alice", "bob"])
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    for rule in acl["rules"]:
        assert rule["permission"] == "allow"
        assert all(k.startswith("aerorom/") for k in rule["key_exprs"])
        if rule["id"].startswith("alice/"):  # alice's rules never name bob's keys, nor any session but hers
            assert not any("bob" in k for k in rule["key_exprs"])
            for k in rule["key_exprs"]:
                chunks = k.split("/")
                if "s" in chunks[1:] and rule["id"] not in ("alice/see-service", "alice/see-queryables"):
                    assert chunks[-2 if chunks[1] == "i" else -1] == "alice-$*", (rule, k)
    conf = router_config(["tls/127.0.0.1:7447"], "ca.crt", "r.crt", "r.key", acl)
    assert conf["transport"]["link"]["tls"]["enable_mtls"] is True
    assert conf["scouting"] == {"multicast": {"enabled": False}, "gossip": {"enabled": False}}
    with pytest.raises(ValueError, match="tls/"):
        router_config(["tcp/127.0.0.1:7447"], "ca.crt", "r.crt", "r.key", acl)
    with pytest.raises(ValueError, match="identity"):
        router_acl(["aerorom-service"], ["mallory-x"])  # '-' would let mallory-x's rules cover mallory's sessions


def test_serve_and_client_tls_options_set_zenohs_tls_section(pki, tmp_path):
    from aerorom_service.serve.config import ConfigFileError, ServeConfig

    t = tls_of(pki, "alice")
    conf = ServeConfig(mode="client", listen=[], connect=["tls/127.0.0.1:7447"], tls_root_ca=t["root_ca"],
                       tls_certificate=t["certificate"], tls_private_key=t["private_key"]).zenoh()
    assert json.loads(conf.get_json("transport/link/tls/enable_mtls")) is True
    assert json.loads(conf.get_json("transport/link/tls/connect_certificate")) == t["certificate"]
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == t["root_ca"]
    with pytest.raises(ConfigFileError, match="both a certificate and its private key"):
        ServeConfig(tls_certificate=t["certificate"]).zenoh()
    with pytest.raises(ConfigFileError, match="no-such.crt"):
        ServeConfig(tls_root_ca=str(tmp_path / "no-such.crt")).zenoh()
    toml = tmp_path / "s.toml"  # relative to the file's folder, like the other paths
    shutil.copy(t["root_ca"], tmp_path / "ca.crt")
    toml.write_text('tls_root_ca = "ca.crt"\n')
    assert ServeConfig.from_file(toml).tls_root_ca == str(tmp_path / "ca.crt")
    cconf = zenoh_config("tls/127.0.0.1:7447", tls={"root_ca": t["root_ca"]})
    assert json.loads(cconf.get_json("transport/link/tls/root_ca_certificate")) == t["root_ca"]
    assert json.loads(cconf.get_json("transport/link/tls/enable_mtls")) in (None, False)  # no certificate: no mTLS
    with pytest.raises(ValueError, match="tls takes"):
        zenoh_config("tls/127.0.0.1:7447", tls={"ca": t["root_ca"]})


# -- who may connect ------------------------------------------------------------------------------
def test_an_allowed_identity_opens_and_steps_sessions_bit_identical_over_mtls(deployment, pki, hypersonic_small):
    rom = hypersonic_small[0]
    X = _inputs(60, 1)
    ref = _reference(rom, X)
    with connect(deployment["endpoint"], tls=tls_of(pki, "alice"), identity="alice", timeout=10) as svc:
        assert svc.client_id.startswith("alice-")
        assert list(svc.instances()) == ["sec"]
        s = svc.open(rom.name)
        assert s.id.startswith("alice-")
        one = [s.step(q=x[1:], mach=x[0]).message["outputs"] for x in X[:20]]  # pub/sub
        run = s.run({"q": X[20:40, 1:], "mach": X[20:40, 0]})  # pipelined
        r = svc.open(rom.name, rpc=True)  # query/reply on the session's step key
        rpc = [r.step(q=x[1:], mach=x[0]).message["outputs"] for x in X[:20]]
        many = svc.step_many([s, r], [{"q": X[40, 1:], "mach": X[40, 0]}, {"q": X[20, 1:], "mach": X[20, 0]}])
    assert same_bits(one, ref[:20]) and same_bits(run.outputs, ref[20:40]) and same_bits(rpc, ref[:20])
    assert same_bits(many[0].message["outputs"], ref[40]) and same_bits(many[1].message["outputs"], ref[20])


@pytest.mark.parametrize("who", ["no certificate", "certificate of another CA", "router not trusted", "plain tcp"])
def test_a_client_without_an_allowed_certificate_cannot_connect(deployment, pki, who):
    ep = deployment["endpoint"]
    tls = {"no certificate": {"root_ca": tls_of(pki, "alice")["root_ca"]},
           "certificate of another CA": tls_of(pki, "alice", which="rogue"),
           "router not trusted": tls_of(pki, "alice", ca="rogue"),
           "plain tcp": None}[who]
    if who == "plain tcp":
        ep = f"tcp/127.0.0.1:{deployment['port']}"
    with pytest.raises(NoServiceError):
        connect(ep, tls=tls, identity="alice", timeout=2.0)
    with pytest.raises(zenoh.ZError):  # the TLS handshake itself fails: no Zenoh session at all
        zenoh.open(zenoh_config(ep, mode="client", tls=tls))


def test_a_certificate_the_acl_does_not_name_cannot_open_a_session(deployment, pki, hypersonic_small):
    carol = tls_of(pki, "carol")
    with pytest.raises(NoServiceError):  # TLS is fine, but the ACL hides every instance from carol
        connect(deployment["endpoint"], tls=carol, identity="carol", timeout=2.0)
    with connect(deployment["endpoint"], tls=carol, identity="carol", timeout=2.0, wait=False) as svc:
        with pytest.raises(NoServiceError):
            svc.open(hypersonic_small[0].name, instance="sec", timeout=2.0)
    z = _raw(deployment["endpoint"], carol)
    try:
        req = P.encode(P.open_request(hypersonic_small[0].name, "carol-1234", {}))
        assert list(z.get("aerorom/i/sec/ctl/open", payload=req, timeout=1.5)) == []
    finally:
        z.close()
    assert "carol" not in deployment["service"].log()  # the service never saw her requests


def test_session_ids_owner_refuses_a_client_id_without_an_identity(deployment, pki, hypersonic_small):
    with connect(deployment["endpoint"], tls=tls_of(pki, "alice"), timeout=10) as svc:  # no identity=
        with pytest.raises(ProtocolViolation, match="identity"):
            svc.open(hypersonic_small[0].name)


# -- no client reads or steers another's session ---------------------------------------------------
def test_no_client_can_subscribe_to_or_publish_into_another_clients_session(deployment, pki, hypersonic_small):
    rom = hypersonic_small[0]
    ep = deployment["endpoint"]
    X = _inputs(30, 2)
    ref = _reference(rom, X)
    seen: list[str] = []
    listen = _raw(ep, tls_of(pki, "bob"))  # bob listens here and writes from another session:
    write = _raw(ep, tls_of(pki, "bob"))   # his own puts would reach his own wildcard subscribers
    try:
        with connect(ep, tls=tls_of(pki, "alice"), identity="alice", timeout=10) as svc:
            s = svc.open(rom.name)
            keys = s.keys
            subs = [listen.declare_subscriber(k, lambda smp: seen.append(str(smp.key_expr)))
                    for k in (keys["out"], keys["in"], "aerorom/**", "aerorom/i/*/s/*/out", "**")]
            subs.append(listen.liveliness().declare_subscriber(
                "aerorom/alive/**", lambda smp: seen.append("token " + str(smp.key_expr)), history=True))
            time.sleep(0.5)
            got = [s.step(q=x[1:], mach=x[0]).message["outputs"] for x in X[:10]]
            # bob injects alice's next step (other inputs), as a put and as a query, and forges a reply
            evil = P.encode(P.step_request(s.next_seq, 0.0, [7.5], [50.0, -50.0, 50.0]))
            write.put(keys["in"], evil)
            write.put(keys["out"], P.encode({"v": 1, "seq": s.next_seq, "forged": True}))
            assert list(write.get(keys["step"], payload=evil, timeout=1.0)) == []
            assert list(write.get("aerorom/i/*/s/*/step", payload=evil, timeout=1.0)) == []
            assert [r for r in write.liveliness().get("aerorom/alive/**", timeout=1.0) if r.ok] == []
            got += [s.step(q=x[1:], mach=x[0]).message["outputs"] for x in X[10:]]
            time.sleep(0.5)
    finally:
        listen.close()
        write.close()
    assert seen == []  # bob saw no request, reply or token of alice's
    assert same_bits(got, ref)  # and none of his messages reached her session: seq and state untouched


def test_a_claimed_identity_without_its_certificate_gets_nothing(deployment, pki, hypersonic_small):
    rom = hypersonic_small[0]
    # bob's certificate, alice's name: the service opens an "alice-..." session for him, but the ACL
    # keys on the certificate, so he can neither step it nor read it
    with connect(deployment["endpoint"], tls=tls_of(pki, "bob"), identity="alice", timeout=10) as svc:
        s = svc.open(rom.name)
        assert s.id.startswith("alice-")
        with pytest.raises(StepTimeout):
            s.step(q=[1.0, 0.0, 0.0], mach=7.0, timeout=1.5)
        r = svc.open(rom.name, rpc=True)
        with pytest.raises(StepTimeout):
            r.step(q=[1.0, 0.0, 0.0], mach=7.0, timeout=1.5)


def test_a_client_cannot_pose_as_a_service_instance(deployment, pki):
    bob = _raw(deployment["endpoint"], tls_of(pki, "bob"))
    try:
        _q = bob.declare_queryable("aerorom/i/fake/ctl/*", lambda q: q.reply(q.key_expr, P.encode(
            {"v": 1, "instance": "fake", "sessions": 0, "max_sessions": 1, "roms": []})))
        _t = bob.liveliness().declare_token("aerorom/alive/i/fake")
        time.sleep(0.5)
        with connect(deployment["endpoint"], tls=tls_of(pki, "alice"), identity="alice", timeout=10) as svc:
            assert list(svc.instances()) == ["sec"]
            alive = [str(r.ok.key_expr) for r in svc.zenoh.liveliness().get("aerorom/alive/i/*", timeout=1.0) if r.ok]
            assert alive == ["aerorom/alive/i/sec"]
    finally:
        bob.close()


def test_a_session_freed_by_the_service_is_seen_as_lost_through_the_acl(deployment, pki, hypersonic_small):
    rom = hypersonic_small[0]
    with connect(deployment["endpoint"], tls=tls_of(pki, "alice"), identity="alice", timeout=10) as a1, \
            connect(deployment["endpoint"], tls=tls_of(pki, "alice"), identity="alice", timeout=10) as a2:
        s = a1.open(rom.name)
        s.step(q=[1.0, 0.0, 0.0], mach=7.0)

        def tokens():
            return [r for r in a1.zenoh.liveliness().get(s.keys["alive"], timeout=1.0) if r.ok]

        assert len(tokens()) == 1  # alice sees her session's token ...
        a2._ctl("sec", "close", P.session_request(s.id))  # (the same identity may close it: it knows the id)
        deadline = time.monotonic() + 10
        while tokens() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert tokens() == []  # ... and its going, through the ACL
        lost = None
        while lost is None and time.monotonic() < deadline + 10:
            try:  # until the token's deletion reaches her liveliness subscriber, the service answers unknown_session
                s.step(q=[1.0, 0.0, 0.0], mach=7.0, timeout=2.0)
            except UnknownSessionError:
                time.sleep(0.05)
            except SessionLost as e:
                lost = e
        assert lost is not None and lost.reason == "gone"
