"""Zenoh configurations for clients: loopback defaults, no scouting.

Every configuration built here switches multicast and gossip scouting off,
so a client reaches only the endpoints it is given (``tcp/127.0.0.1:7447``
unless told otherwise) and sends nothing to any other address.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Iterable

import zenoh

from .protocol import DEFAULT_ENDPOINT

__all__ = ["zenoh_config", "tls_settings", "MODES"]

MODES = ("client", "peer", "router")


def _endpoints(value: str | Iterable[str] | None) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    out = [str(v) for v in value]
    return out


def tls_settings(root_ca: str | Path | None = None, certificate: str | Path | None = None,
                 private_key: str | Path | None = None) -> dict:
    """Zenoh's ``transport/link/tls`` settings for TLS (``root_ca``) and mTLS (plus ``certificate`` + ``private_key``).

    ``root_ca``: PEM of the CA that signs the other side's certificate.
    ``certificate``/``private_key`` (PEM, both or neither): this side's
    identity, sent when connecting and when listening on ``tls/``; with them
    ``enable_mtls`` is on, so a listener also demands a certificate of every
    peer. Every file must be readable (``ValueError`` otherwise). Empty
    (nothing to set) when all three are None.
    """
    if (certificate is None) != (private_key is None):
        raise ValueError("TLS: give both a certificate and its private key, or neither")
    out: dict = {}
    for name, path in (("root CA", root_ca), ("certificate", certificate), ("private key", private_key)):
        if path is not None:
            try:
                with open(path, "rb") as f:
                    f.read(1)
            except OSError as e:
                raise ValueError(f"TLS {name} {path}: {e.strerror or e}") from None
    if root_ca is not None:
        out["root_ca_certificate"] = str(root_ca)
    if certificate is not None:
        out.update(enable_mtls=True, connect_certificate=str(certificate), connect_private_key=str(private_key),
                   listen_certificate=str(certificate), listen_private_key=str(private_key))
    return out


def zenoh_config(
    connect: str | Iterable[str] | None = DEFAULT_ENDPOINT,
    *,
    listen: str | Iterable[str] | None = None,
    mode: str = "client",
    file: str | Path | None = None,
    tls: dict | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config``: ``mode``, ``connect``/``listen`` endpoints, scouting off.

    ``file`` (JSON5) supplies any other setting; mode, endpoints and scouting
    given here are applied on top of it. Peers and routers with no ``listen``
    listen on ``tcp/127.0.0.1:0`` (an ephemeral loopback port), never on
    zenoh's default of every interface. ``tls``: ``{"root_ca", "certificate",
    "private_key"}`` file paths for ``tls/`` endpoints (:func:`tls_settings`).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
    unknown = set(tls or {}) - {"root_ca", "certificate", "private_key"}
    if unknown:
        raise ValueError(f"tls takes root_ca, certificate, private_key; got {sorted(unknown)}")
    tls_conf = tls_settings(**(tls or {}))
    conf = zenoh.Config.from_file(str(file)) if file is not None else zenoh.Config()
    for key, value in tls_conf.items():
        conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    eps = _endpoints(connect)
    if eps:
        conf.insert_json5("connect/endpoints", json.dumps(eps))
    lis = _endpoints(listen)
    if not lis and mode != "client":
        lis = ["tcp/127.0.0.1:0"]  # zenoh's own default for peers and routers binds every interface
    conf.insert_json5("listen/endpoints", json.dumps(lis))
    return conf
