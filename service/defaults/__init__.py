"""The default ROM: the seed's chapter-3 hypersonic half-diamond, built by one explicit call.

Its configuration ships inside this package (``hypersonic_halfdiamond.toml``;
``examples/hypersonic_halfdiamond.toml`` links to it); where the built file
lives is ``rom/default.py`` (a server finds it there without importing the
builder). :func:`ensure_default_rom` builds it if it is absent; it sits on top
of the builder, and nothing in the service calls it.
"""

from __future__ import annotations

from pathlib import Path

from ..rom.default import DEFAULT_CONFIG, aerorom_home, build_command, default_rom_path

__all__ = ["DEFAULT_CONFIG", "aerorom_home", "default_rom_path", "build_command", "ensure_default_rom"]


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
