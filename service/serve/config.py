"""The service's configuration: every setting declared once, mirrored 1:1 by ``aerorom serve`` flags.

Precedence: declared default < ``--config FILE.toml`` < command-line flag.
``zenoh_config`` names a JSON5 Zenoh configuration supplying every other
Zenoh setting (timeouts, TLS, ...); ``mode``, ``listen``, ``connect`` and
scouting (always off) are applied on top of it.
"""

from __future__ import annotations

import json
import secrets
import tomllib
from pathlib import Path
from typing import Any

from aerorom_client.protocol import DEFAULT_ENDPOINT, DEFAULT_PREFIX, MAX_MESSAGE_BYTES, check_id, check_prefix

from ..options import OptionError, Options
from ..telemetry import channels as C

__all__ = ["ServeConfig", "declare_serve_options", "ConfigFileError", "zenoh_rx_limit", "RX_LIMIT_FACTOR"]

#: Zenoh's ``transport/link/rx/max_message_size`` of an instance is this many times ``max_message_bytes``:
#: a message up to it is received and answered ``too_large``; a larger one is dropped by Zenoh, unanswered,
#: before Python sees (or copies) it (docs/reliability.md, "Hostile peers")
RX_LIMIT_FACTOR = 4


def zenoh_rx_limit(max_message_bytes: int) -> int:
    """The largest Zenoh message an instance receives (bytes, Zenoh headers included): ``RX_LIMIT_FACTOR`` times
    ``max_message_bytes``, at least 64 KiB (one Zenoh batch)."""
    return max(RX_LIMIT_FACTOR * max_message_bytes, 65536)


class ConfigFileError(OptionError):
    """A serve configuration file that cannot be read."""


def _positive(x) -> bool:
    return x > 0


def _non_negative(x) -> bool:
    return x >= 0


def _prefix_ok(x) -> bool:
    try:
        check_prefix(x)
        return True
    except ValueError:
        return False


def _id_ok(x) -> bool:
    try:
        check_id("instance", x)
        return True
    except ValueError:
        return False


def _endpoints_ok(x) -> bool:
    return all(isinstance(e, str) and "/" in e for e in x)


def _rerun_targets_ok(x) -> bool:
    from ..telemetry.rerun_stream import parse_target

    try:
        for t in x:
            parse_target(t)
        return True
    except (ValueError, TypeError):
        return False


def declare_serve_options(opts: Options) -> Options:
    d = opts.declare
    d("roms", [], types=list, desc="ROM files (.arom) and/or folders of them; none: the embedded default ROM (built on first use)")
    d("listen", [DEFAULT_ENDPOINT], types=list, check=_endpoints_ok, check_desc="must be Zenoh endpoints like tcp/127.0.0.1:7447",
      desc="Zenoh endpoints to listen on")
    d("connect", [], types=list, check=_endpoints_ok, check_desc="must be Zenoh endpoints like tcp/127.0.0.1:7447",
      desc="Zenoh endpoints to connect to (a router, or other peers)")
    d("mode", "peer", types=str, values=("peer", "client", "router"), desc="Zenoh session mode of this instance")
    d("prefix", DEFAULT_PREFIX, types=str, check=_prefix_ok, check_desc="must be key chunks without wildcards",
      desc="key-expression prefix of every key (several services can share one Zenoh network)")
    d("instance_id", None, types=str, check=_id_ok, check_desc="must be 1-64 letters, digits, '_' or '-'",
      desc="this instance's id in keys (default: random)")
    d("max_sessions", 1000, types=int, check=_positive, check_desc="must be > 0", desc="sessions this instance holds at most")
    d("max_sessions_per_client", 256, types=int, check=_positive, check_desc="must be > 0",
      desc="sessions one client id (the open request's 'client') holds at most on this instance; more get "
           "too_many_sessions")
    d("idle_timeout", 600.0, types=float, check=_non_negative, check_desc="must be >= 0",
      desc="seconds without a step or control request before a session is freed (0: never)")
    d("client_grace", 1.0, types=float, check=_non_negative, check_desc="must be >= 0",
      desc="seconds a client's liveliness token may be gone before its sessions are freed")
    d("tokenless_grace", 10.0, types=float, check=_non_negative, check_desc="must be >= 0",
      desc="seconds without a request before a session is freed when its client shows no liveliness token "
           "(declared none, or it is gone); 0: only idle_timeout applies")
    d("max_message_bytes", MAX_MESSAGE_BYTES, types=int, check=_positive, check_desc="must be > 0",
      desc="largest payload accepted; larger ones get a too_large error (Zenoh itself drops messages larger "
           "than 4 times this before they reach Python)")
    d("reply_cache", 64, types=int, check=_positive, check_desc="must be > 0",
      desc="step replies kept per session for retries of the same seq (>= the clients' pipelining window)")
    d("queue_depth", 4096, types=int, check=_positive, check_desc="must be > 0",
      desc="incoming step messages buffered before Zenoh applies back-pressure (never dropped)")
    d("max_batch", 256, types=int, check=_positive, check_desc="must be > 0",
      desc="queued step requests evaluated together at most (sessions of one ROM and options; 1: no batching)")
    d("snapshot_dir", None, types=str,
      desc="folder of per-session snapshots (msgpack): written before each reply is published and at shutdown; "
           "a restarted instance with the same folder resumes a session on open(resume=SID)")
    d("snapshot_every", 1, types=int, check=_positive, check_desc="must be > 0",
      desc="write a session's snapshot every this many applied steps (1: every step, resume is exact)")
    d("record", None, types=str,
      desc="write an MCAP log of every session, step and event to this folder (docs/telemetry.md); "
           "off unless given (`--record` alone: recordings/)")
    d("record_encoding", C.DEFAULT_ENCODING, types=str, values=C.ENCODINGS,
      desc="encoding of the MCAP log: json (values under their names; Foxglove and PlotJuggler read it) or "
           "msgpack (smaller and cheaper to write; docs/decisions.md, \"Recording encoding\")")
    d("record_max_bytes", 0, types=int, check=_non_negative, check_desc="must be >= 0",
      desc="start the next MCAP file once one reaches this size in bytes (0: never)")
    d("record_max_seconds", 0.0, types=float, check=_non_negative, check_desc="must be >= 0",
      desc="start the next MCAP file once one spans this many seconds (0: never)")
    d("record_writer", "process", types=str, values=("process", "thread"),
      desc="where the MCAP log and the Rerun stream are encoded and written: process (a child process fed "
           "through a shared-memory ring: never holds the step thread's GIL; it finishes the log if the service "
           "dies) or thread (writer threads in the service's process); docs/telemetry.md")
    d("rerun", [], types=list, check=_rerun_targets_ok,
      check_desc="must be Rerun targets: FILE.rrd, connect[:PORT], serve[:PORT] or rerun+http://127.0.0.1:PORT/proxy "
                 "(127.0.0.1 only)",
      desc="stream every session live to Rerun: FILE.rrd, connect[:PORT] (a viewer on 127.0.0.1), "
           "serve[:PORT] (a gRPC server on 127.0.0.1 for viewers)")
    d("zenoh_config", None, types=str, desc="JSON5 Zenoh configuration file for all other Zenoh settings")
    d("tls_root_ca", None, types=str,
      desc="PEM file of the CA that signs the router's certificate (and the peers', under mTLS): for tls/ endpoints")
    d("tls_certificate", None, types=str,
      desc="PEM certificate of this instance (with tls_private_key): sent on tls/ links, mTLS on; its common name "
           "is the instance's subject in a router ACL (docs/deployment.md)")
    d("tls_private_key", None, types=str, desc="PEM private key of tls_certificate")
    d("session_ids", "random", types=str, values=("random", "owner"),
      desc="random: 12 hex digits; owner: OWNER-<12 hex> for a client id OWNER-... (connect(identity=OWNER)), "
           "so that a router ACL can give each identity its own session keys only (docs/deployment.md)")
    d("on_record_error", "refuse", types=str, values=("refuse", "continue"),
      desc="when the MCAP log cannot be written (disk full, folder gone): refuse (new sessions and further steps "
           "get not_recording until the log is written again) or continue (serve the steps unlogged, counted lost)")
    d("log_level", "info", types=str, values=("debug", "info", "warning", "error"), desc="log level (stderr)")
    return opts


class ServeConfig:
    """Typed, validated settings of one service instance (attributes named as the options)."""

    def __init__(self, **values: Any):
        self.options = declare_serve_options(Options("serve config"))
        self.options.update(values)

    @classmethod
    def from_file(cls, path: str | Path, **overrides: Any) -> "ServeConfig":
        """A TOML file whose top-level keys are option names, then ``overrides`` on top."""
        path = Path(path)
        try:
            data = tomllib.loads(path.read_text())
        except OSError as e:
            raise ConfigFileError(f"cannot read serve config {path}: {e.strerror or e}") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigFileError(f"serve config {path} is not valid TOML: {e}") from None
        base = path.parent
        for key in ("roms",):
            if key in data and isinstance(data[key], list):
                data[key] = [str((base / p) if not Path(p).is_absolute() else p) for p in data[key]]
        for key in ("zenoh_config", "record", "snapshot_dir", "tls_root_ca", "tls_certificate", "tls_private_key"):
            if isinstance(data.get(key), str) and not Path(data[key]).is_absolute():
                data[key] = str(base / data[key])
        if isinstance(data.get("rerun"), list):  # .rrd files relative to the file's folder too
            data["rerun"] = [str(base / t) if isinstance(t, str) and t.endswith(".rrd") and not Path(t).is_absolute()
                             else t for t in data["rerun"]]
        cfg = cls()
        cfg.options.where = f"serve config {path}"
        cfg.options.update(data)
        cfg.options.where = "serve config"
        cfg.options.update(overrides)
        return cfg

    def __getattr__(self, name: str) -> Any:
        if name == "options":
            raise AttributeError(name)
        try:
            return self.options[name]
        except OptionError:
            raise AttributeError(f"ServeConfig has no option {name!r}") from None

    def as_dict(self) -> dict[str, Any]:
        return self.options.as_dict()

    def resolved_instance_id(self) -> str:
        return self.instance_id or secrets.token_hex(6)

    def zenoh(self):
        """The ``zenoh.Config`` of this instance (scouting off, endpoints and TLS files as configured).

        Receive limits bound what a peer can make the instance hold (docs/reliability.md, "Hostile peers"):
        ``transport/link/rx/max_message_size`` is :func:`zenoh_rx_limit` (or the Zenoh file's, if smaller), so
        Zenoh drops a larger message before Python copies it; shared memory is off, since a shared-memory
        payload is mapped in whole, whatever its size, and would bypass that limit.
        """
        import zenoh

        from aerorom_client.config import tls_settings

        try:
            tls = tls_settings(self.tls_root_ca, self.tls_certificate, self.tls_private_key)
        except ValueError as e:
            raise ConfigFileError(f"serve config: {e}") from None
        if self.zenoh_config:
            try:
                conf = zenoh.Config.from_file(self.zenoh_config)
            except Exception as e:
                raise ConfigFileError(f"cannot use Zenoh config {self.zenoh_config}: {e}") from None
        else:
            conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(self.mode))
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "false")
        listen = list(self.listen)
        if not listen and self.mode != "client":
            listen = ["tcp/127.0.0.1:0"]
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        for key, value in tls.items():
            conf.insert_json5(f"transport/link/tls/{key}", json.dumps(value))
        limit = zenoh_rx_limit(self.max_message_bytes)
        try:
            given = int(json.loads(conf.get_json("transport/link/rx/max_message_size")))
        except (TypeError, ValueError):
            given = limit
        conf.insert_json5("transport/link/rx/max_message_size", str(min(limit, given)))
        conf.insert_json5("transport/shared_memory/enabled", "false")
        return conf
