"""Serving ROMs over Zenoh: configuration, ROM registry, sessions, the service and ``aerorom serve``."""

from .cli import add_serve_parser, cmd_serve
from .config import ServeConfig

__all__ = ["ServeConfig", "add_serve_parser", "cmd_serve"]
