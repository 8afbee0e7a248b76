"""The default ROM: the seed's chapter-3 hypersonic half-diamond, built on first use.

Its configuration ships inside the package (``hypersonic_halfdiamond.toml``;
``examples/hypersonic_halfdiamond.toml`` links to it). The built file is kept
in ``$AEROROM_HOME/roms`` (default ``~/.cache/aerorom/roms``; ``$AEROROM_DEFAULT_ROM``
overrides the path) under a name
that carries the configuration's hash, so a changed configuration or a new
aerorom version never serves a stale ROM.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

__all__ = ["DEFAULT_CONFIG", "aerorom_home", "default_rom_path", "ensure_default_rom"]

DEFAULT_CONFIG = Path(__file__).with_name("hypersonic_halfdiamond.toml")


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


def ensure_default_rom(progress: bool | None = None, quiet: bool = False) -> Path:
    """The default ROM's path, building it first if it is absent (about 15-30 s on two cores)."""
    path = default_rom_path()
    if path.exists():
        return path
    from ..offline.builder import build_from_config
    from ..offline.config import load_config
    from ..rom.file import save_rom

    if not quiet:
        print(f"building the default ROM (seed chapter 3) -> {path}", flush=True)
    rom, _ = build_from_config(load_config(DEFAULT_CONFIG), progress=progress)
    path.parent.mkdir(parents=True, exist_ok=True)
    save_rom(rom, path)
    return path
