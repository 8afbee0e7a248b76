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

__all__ = ["zenoh_config", "MODES"]

MODES = ("client", "peer", "router")


def _endpoints(value: str | Iterable[str] | None) -> list[str]:
    if value is None:
        return []
    if isinstance(value, str):
        return [value]
    out = [str(v) for v in value]
    return out


def zenoh_config(
    connect: str | Iterable[str] | None = DEFAULT_ENDPOINT,
    *,
    listen: str | Iterable[str] | None = None,
    mode: str = "client",
    file: str | Path | None = None,
) -> zenoh.Config:
    """A ``zenoh.Config``: ``mode``, ``connect``/``listen`` endpoints, scouting off.

    ``file`` (JSON5) supplies any other setting; mode, endpoints and scouting
    given here are applied on top of it. Peers and routers with no ``listen``
    listen on ``tcp/127.0.0.1:0`` (an ephemeral loopback port), never on
    zenoh's default of every interface.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {list(MODES)}, got {mode!r}")
    conf = zenoh.Config.from_file(str(file)) if file is not None else zenoh.Config()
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
