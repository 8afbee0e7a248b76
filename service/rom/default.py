"""Where the default ROM's file lives (the seed's chapter-3 hypersonic half-diamond), and how to build it.

Its configuration ships inside the package (``defaults/hypersonic_halfdiamond.toml``,
package data; ``examples/hypersonic_halfdiamond.toml`` links to it). The built
file is kept in ``$AEROROM_HOME/roms`` (default ``~/.cache/aerorom/roms``;
``$AEROROM_DEFAULT_ROM`` overrides the path) under a name that carries the
configuration's hash, so a changed configuration or a new aerorom version never
serves a stale ROM. Nothing here builds: a server only finds the file (or says
in one line how to build it, :func:`build_command`); the build is one explicit
call, ``aerorom_service.defaults.ensure_default_rom``.
"""

from __future__ import annotations

import hashlib
import os
import shlex
from pathlib import Path

__all__ = ["DEFAULT_CONFIG", "aerorom_home", "default_rom_path", "build_command"]

DEFAULT_CONFIG = Path(__file__).parent.parent / "defaults" / "hypersonic_halfdiamond.toml"


def aerorom_home() -> Path:
    env = os.environ.get("AEROROM_HOME")
    if env:
        return Path(env)
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "aerorom"


def default_rom_path() -> Path:
    """``$AEROROM_DEFAULT_ROM`` if set, else a file in ``$AEROROM_HOME/roms`` named after the config's hash."""
    env = os.environ.get("AEROROM_DEFAULT_ROM")
    if env:
        return Path(env)
    from .. import __version__

    digest = hashlib.sha256(DEFAULT_CONFIG.read_bytes() + __version__.encode()).hexdigest()[:12]
    return aerorom_home() / "roms" / f"hypersonic-halfdiamond-{digest}.arom"


def build_command() -> str:
    """The command line that builds the default ROM where a server looks for it."""
    return f"aerorom build {shlex.quote(str(DEFAULT_CONFIG))} -o {shlex.quote(str(default_rom_path()))}"
