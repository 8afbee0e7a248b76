"""A Zenoh router with TLS, mTLS and an access-control list for aerorom (docs/deployment.md).

Identities are the common names (CN) of the certificates under mTLS. The
router's ACL (``default_permission: deny``) grants:

* every **service** identity everything under ``{prefix}/**`` (the service
  is trusted; it runs in client mode behind the router, listening nowhere);
* every **client** identity ``O`` only what ``aerorom_client`` needs, with
  its own sessions named ``O-<12 hex>`` by an instance with
  ``--session-ids owner`` (``connect(identity=O)`` makes the client id
  ``O-<hex>``): queries on ``{prefix}/i/*/ctl/*`` and ``{prefix}/i/*/batch``;
  put, query and subscribe on ``{prefix}/i/*/s/O-$*/{in,step,out}`` only; its
  own liveliness token ``{prefix}/alive/c/O-$*``; the instances' tokens and
  its own sessions' tokens. No rule names another identity's keys, and Zenoh
  grants a message only when an allow rule's key expression *includes* its
  key, so a wildcard subscription like ``{prefix}/**`` is refused too.

Everything else (other CNs, other keys, Zenoh's admin space) is denied.

    python -m aerorom_service.serve.security config --listen tls/127.0.0.1:7447 \\
        --root-ca ca.crt --certificate router.crt --private-key router.key \\
        --service aerorom-service --client alice --client bob > router.json5
    python -m aerorom_service.serve.security router router.json5
    python -m aerorom_service.serve.security test-pki DIR aerorom-router aerorom-service alice bob

``test-pki`` makes a throw-away CA and certificates with the ``openssl`` CLI
(for tests and trials; a deployment uses its own CA).
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
from pathlib import Path
from typing import Iterable

from aerorom_client.protocol import DEFAULT_PREFIX, MAX_MESSAGE_BYTES, check_identity, check_prefix

from .config import zenoh_rx_limit

__all__ = ["router_acl", "router_config", "run_router", "make_test_pki", "ALL_MESSAGES"]

#: every message kind Zenoh's ACL filters (zenoh 1.x)
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


def _rule(rid: str, flow: str, messages: Iterable[str], keys: Iterable[str]) -> dict:
    return {"id": rid, "permission": "allow", "flows": [flow], "messages": list(messages), "key_exprs": list(keys)}


def client_rules(identity: str, prefix: str = DEFAULT_PREFIX) -> list[dict]:
    """The allow rules of one client identity: its own sessions' keys, the shared control queries, nothing else."""
    o, p = check_identity(identity), check_prefix(prefix)
    own = f"{p}/i/*/s/{o}-$*"
    shared_queries = [f"{p}/i/*/ctl/*", f"{p}/i/*/batch"]
    return [
        _rule(f"{o}/put-in", "ingress", ["put"], [f"{own}/in"]),
        _rule(f"{o}/query", "ingress", ["query"], [*shared_queries, f"{own}/step"]),
        _rule(f"{o}/sub-out", "ingress", ["declare_subscriber"], [f"{own}/out"]),
        _rule(f"{o}/token", "ingress", ["liveliness_token"], [f"{p}/alive/c/{o}-$*"]),
        _rule(f"{o}/watch-sessions", "ingress", ["declare_liveliness_subscriber"], [f"{p}/alive/s/*/{o}-$*"]),
        _rule(f"{o}/query-tokens", "ingress", ["liveliness_query"], [f"{p}/alive/i/*", f"{p}/alive/s/*/{o}-$*"]),
        _rule(f"{o}/get-out", "egress", ["put"], [f"{own}/out"]),
        _rule(f"{o}/get-replies", "egress", ["reply"], [*shared_queries, f"{own}/step"]),
        _rule(f"{o}/see-tokens", "egress", ["liveliness_token"], [f"{p}/alive/i/*", f"{p}/alive/s/*/{o}-$*"]),
        # the instances' wildcard subscriber and queryables: a client's publishers and queriers send only once
        # they know of a match (Zenoh's write-side filtering); they name no session
        _rule(f"{o}/see-service", "egress", ["declare_subscriber"], [f"{p}/i/*/s/*/in"]),
        _rule(f"{o}/see-queryables", "egress", ["declare_queryable"],
              [f"{p}/i/*/s/*/step", f"{p}/i/*/ctl/*", f"{p}/i/*/batch"]),
    ]


def router_acl(services: Iterable[str], clients: Iterable[str], prefix: str = DEFAULT_PREFIX) -> dict:
    """Zenoh's ``access_control`` section: deny by default, services everything under ``prefix``, clients their own."""
    p = check_prefix(prefix)
    services, clients = list(services), list(clients)
    if not services:
        raise ValueError("name at least one service identity (the CN of a service instance's certificate)")
    if set(services) & set(clients):
        raise ValueError(f"an identity cannot be both a service and a client: {sorted(set(services) & set(clients))}")
    rules = [{"id": "service/all", "permission": "allow", "flows": ["ingress", "egress"],
              "messages": list(ALL_MESSAGES), "key_exprs": [f"{p}/**"]}]
    subjects = [{"id": "services", "cert_common_names": services}]
    policies = [{"id": "services", "rules": ["service/all"], "subjects": ["services"]}]
    for c in clients:
        rs = client_rules(c, p)
        rules += rs
        subjects.append({"id": f"client/{c}", "cert_common_names": [c]})
        policies.append({"id": f"client/{c}", "rules": [r["id"] for r in rs], "subjects": [f"client/{c}"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}


def router_config(listen: Iterable[str], root_ca: str, certificate: str, private_key: str,
                  acl: dict | None, max_message_size: int = zenoh_rx_limit(MAX_MESSAGE_BYTES)) -> dict:
    """A whole router configuration: router mode, scouting off, TLS with mTLS on, ``acl`` as ``access_control``.

    Like an instance (docs/reliability.md, "Hostile peers"), the router receives no Zenoh message larger than
    ``max_message_size`` (the instances' receive limit for the default ``--max-message-bytes``) and no
    shared-memory payloads, so a client's 16 MiB put is dropped at the router, not forwarded.
    """
    listen = list(listen)
    if not listen or not all(e.startswith(("tls/", "quic/")) for e in listen):
        raise ValueError(f"a secured router listens on tls/ (or quic/) endpoints only, got {listen}")
    conf = {
        "mode": "router",
        "listen": {"endpoints": listen},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
        "transport": {"link": {"tls": {
            "root_ca_certificate": str(root_ca), "listen_certificate": str(certificate),
            "listen_private_key": str(private_key), "enable_mtls": True,
        }, "rx": {"max_message_size": int(max_message_size)}}, "shared_memory": {"enabled": False}},
    }
    if acl is not None:
        conf["access_control"] = acl
    return conf


def run_router(config_path: str | Path, stop: threading.Event | None = None) -> None:
    """Run a Zenoh router from a JSON5 file (scouting forced off) until SIGINT/SIGTERM or ``stop``."""
    import zenoh

    conf = zenoh.Config.from_file(str(config_path))
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    stop = stop or threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    with zenoh.open(conf):
        listen = json.loads(conf.get_json("listen/endpoints"))
        acl = conf.get_json("access_control/enabled") == "true"
        print(f"aerorom router: ready on {' '.join(listen)} (access control {'on' if acl else 'OFF'})", flush=True)
        while not stop.wait(0.2):
            pass
    print("aerorom router: stopped", flush=True)


def make_test_pki(folder: str | Path, names: Iterable[str], *, ca_name: str = "aerorom-test-ca",
                  days: int = 2) -> dict[str, tuple[Path, Path]]:
    """A throw-away CA and one certificate per name (CN = name, SAN 127.0.0.1 and localhost), via ``openssl``.

    Returns ``{"ca": (crt, key), name: (crt, key), ...}``. EC P-256 keys,
    PKCS#8 PEM; the leaves may serve and connect (serverAuth, clientAuth).
    """
    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)

    def run(*args: str) -> None:
        p = subprocess.run(["openssl", *args], capture_output=True, text=True, timeout=60)
        if p.returncode != 0:
            raise RuntimeError(f"openssl {' '.join(args[:2])} failed: {p.stderr.strip()}")

    ec = ["-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes"]
    ca_crt, ca_key = d / f"{ca_name}.crt", d / f"{ca_name}.key"
    run("req", "-x509", *ec, "-keyout", str(ca_key), "-out", str(ca_crt), "-days", str(days),
        "-subj", f"/CN={ca_name}", "-addext", "basicConstraints=critical,CA:TRUE",
        "-addext", "keyUsage=critical,keyCertSign,cRLSign")
    out = {"ca": (ca_crt, ca_key)}
    for name in names:
        crt, key, csr, ext = (d / f"{name}{s}" for s in (".crt", ".key", ".csr", ".ext"))
        run("req", *ec, "-keyout", str(key), "-out", str(csr), "-subj", f"/CN={name}")
        ext.write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                       "extendedKeyUsage=serverAuth,clientAuth\nsubjectAltName=IP:127.0.0.1,DNS:localhost\n")
        run("x509", "-req", "-in", str(csr), "-CA", str(ca_crt), "-CAkey", str(ca_key), "-CAcreateserial",
            "-out", str(crt), "-days", str(days), "-extfile", str(ext))
        csr.unlink()
        ext.unlink()
        out[name] = (crt, key)
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m aerorom_service.serve.security", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)
    c = sub.add_parser("config", help="print a router configuration (JSON, valid JSON5) with TLS, mTLS and the ACL")
    c.add_argument("--listen", nargs="+", required=True, metavar="ENDPOINT", help="tls/HOST:PORT endpoints")
    c.add_argument("--root-ca", required=True)
    c.add_argument("--certificate", required=True)
    c.add_argument("--private-key", required=True)
    c.add_argument("--prefix", default=DEFAULT_PREFIX)
    c.add_argument("--service", action="append", default=[], metavar="CN", help="a service identity (repeat)")
    c.add_argument("--client", action="append", default=[], metavar="CN", help="a client identity (repeat)")
    r = sub.add_parser("router", help="run a Zenoh router from a JSON5 configuration until SIGINT/SIGTERM")
    r.add_argument("config")
    t = sub.add_parser("test-pki", help="make a throw-away CA and certificates with openssl (tests, trials)")
    t.add_argument("folder")
    t.add_argument("names", nargs="+")
    args = p.parse_args(argv)
    try:
        if args.command == "config":
            acl = router_acl(args.service, args.client, args.prefix)
            conf = router_config(args.listen, args.root_ca, args.certificate, args.private_key, acl)
            print(json.dumps(conf, indent=2))
        elif args.command == "router":
            run_router(args.config)
        else:
            for name, (crt, key) in make_test_pki(args.folder, args.names).items():
                print(f"{name}: {crt} {key}")
    except Exception as e:  # zenoh.ZError: a bad configuration, an endpoint in use, an unreadable certificate
        if not isinstance(e, (ValueError, RuntimeError, OSError)) and type(e).__name__ != "ZError":
            raise
        print(f"{p.prog}: error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
