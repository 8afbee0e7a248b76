"""The ROMs an instance serves: loaded from files and folders, described in its catalog.

A catalog entry carries what a simulator needs to drive a ROM without the
file: ``id`` (the ROM's name; ``name@hash12`` when two loaded ROMs share a
name), names of conditions/modes/outputs, ``dt``, the sampled box, the
step-response Machs, the content hash and the variants it supports.
A ROM is found by id, name (when unambiguous) or content hash.

Loading is per file: a bad file in a folder is refused (logged, and listed in
``Registry.refused`` with the reason) and the others are served; only when no
file is valid does loading fail.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable

from aerorom_client.protocol import finite_or_none

from ..rom.default import build_command, default_rom_path
from ..rom.file import load_rom
from ..rom.model import ReducedOrderModel, RomError

__all__ = ["RomEntry", "RefusedRom", "Registry", "ROM_SUFFIX"]

log = logging.getLogger("aerorom.serve")

ROM_SUFFIX = ".arom"


def variants_of(rom: ReducedOrderModel) -> list[str]:
    out = ["corrected"] if "fom" in rom.corrections else []
    if "simplified" in rom.corrections:
        out.append("B")
    out.append("linear")
    return out


def fc_schemes_of(rom: ReducedOrderModel) -> list[str]:
    """The correction-factor schemes a session of ``rom`` can ask for ('augmented' needs residual surfaces)."""
    out = ["steady", "lagged"]
    if rom.unsteady is not None and rom.unsteady.residuals:
        out.append("augmented")
    return out


def fc_output_schemes_of(rom: ReducedOrderModel) -> dict[str, str]:
    """Output -> the scheme a session runs it with unless its open asks for one (the ROM's own, per output)."""
    uc = rom.unsteady
    if uc is None:
        return {o: "steady" for o in rom.outputs}
    return dict(zip(rom.outputs, uc.output_schemes or (uc.scheme,) * len(rom.outputs)))


@dataclass(frozen=True)
class RefusedRom:
    """A ROM file the registry did not load: its path and why (one line)."""

    path: str
    reason: str


@dataclass(frozen=True)
class RomEntry:
    id: str
    rom: ReducedOrderModel
    source: str

    def describe(self) -> dict:
        """The catalog entry (msgpack/JSON-friendly)."""
        rom = self.rom
        return {
            "id": self.id,
            "name": rom.name,
            "content_hash": rom.content_hash,
            "conditions": list(rom.conditions),
            "modes": list(rom.modes),
            "outputs": list(rom.outputs),
            "dt": float(rom.dt),
            "box": {k: [float(lo), float(hi)] for k, (lo, hi) in rom.box().items()},
            "step_machs": [finite_or_none(float(m)) for m in rom.step_machs] if rom.conditions else [],
            "memory_length": int(rom.memory_length),
            "variants": variants_of(rom),
            "fc_scheme": rom.unsteady.scheme if rom.unsteady is not None else "steady",
            "fc_schemes": fc_schemes_of(rom),
            "fc_output_schemes": fc_output_schemes_of(rom),
        }


class Registry:
    """The loaded ROMs, by id; lookups by id, name or content hash."""

    def __init__(self, roms: Iterable[tuple[ReducedOrderModel, str]], refused: Iterable["RefusedRom"] = ()):
        roms = list(roms)
        #: the files that were not loaded, each with why (path, reason); :meth:`refused_catalog` for replies
        self.refused: tuple[RefusedRom, ...] = tuple(refused)
        names = [r.name for r, _ in roms]
        self._entries: dict[str, RomEntry] = {}
        seen_hashes: set[str] = set()
        for rom, source in roms:
            if rom.content_hash in seen_hashes:
                log.info("skipping %s: same content hash as a ROM already loaded (%s)", source, rom.content_hash)
                continue
            seen_hashes.add(rom.content_hash)
            rid = rom.name if names.count(rom.name) == 1 else f"{rom.name}@{rom.content_hash.split(':')[-1][:12]}"
            self._entries[rid] = RomEntry(rid, rom, source)
        self._descriptions = [e.describe() for e in self._entries.values()]

    @classmethod
    def load(cls, paths: Iterable[str | Path]) -> "Registry":
        """Every valid ``.arom`` in the given files and folders (sorted); the default ROM if none given.

        The default ROM is served if it is built (``rom/default.py`` says where); a
        server does not build it: without it, :class:`RomError` says in one line
        the ``aerorom build`` command that does (or call
        ``aerorom_service.defaults.ensure_default_rom()`` once).

        A file that cannot be loaded (or a path that is neither a file nor a
        folder, or a folder without ``.arom`` files) is refused: logged, and
        listed in :attr:`refused` with the reason; the others are served.
        :class:`RomError` (one line, nothing logged before it) only when nothing valid is left.
        """
        files: list[Path] = []
        refused: list[RefusedRom] = []

        def refuse(path: Path | str, reason: str) -> None:
            refused.append(RefusedRom(str(path), str(RomError(reason))))  # RomError makes the reason one line

        given = [Path(p) for p in paths]
        for p in given:
            if p.is_dir():
                found = sorted(q for q in p.iterdir() if q.suffix == ROM_SUFFIX and q.is_file())
                if not found:
                    refuse(p, f"no {ROM_SUFFIX} files in folder {p}")
                files.extend(found)
            elif p.is_file():
                files.append(p)
            else:
                refuse(p, f"ROM path {p} is neither a file nor a folder")
        if not files and not given:
            path = default_rom_path()
            if not path.is_file():
                raise RomError(f"no ROM given and the default ROM is not built yet: build it with `{build_command()}` "
                               "(about 30 s), or give ROM files or folders")
            files = [path]
        roms = []
        for f in files:
            try:
                rom = load_rom(f)
            except RomError as e:
                msg = str(e)
                refuse(f, msg if str(f) in msg else f"{f}: {msg}")
                continue
            except Exception as e:  # e.g. a bug on a strange file: still a refused file, said clearly
                refuse(f, f"{f}: not a readable aerorom ROM file ({type(e).__name__}: {e})")
                continue
            log.info("loaded ROM %s from %s (%s)", rom.name, f, rom.content_hash)
            roms.append((rom, str(f)))
        if not roms:  # one line says it all (no log lines before it)
            if len(refused) == 1:
                raise RomError(refused[0].reason)
            raise RomError(f"no valid ROM: {len(refused)} refused: " + "; ".join(r.reason for r in refused))
        for r in refused:
            log.warning("refused ROM %s: %s", r.path, r.reason)
        return cls(roms, refused=refused)

    def __len__(self) -> int:
        return len(self._entries)

    def entries(self) -> list[RomEntry]:
        return list(self._entries.values())

    def catalog(self) -> list[dict]:
        return [dict(d) for d in self._descriptions]

    def refused_catalog(self, *, for_peers: bool = False) -> list[dict]:
        """The refused files as ``[{"path": ..., "reason": ...}]`` (msgpack/JSON-friendly), in load order.

        ``for_peers``: what the catalog reply tells other machines, ``[{"file": name, "reason": ...}]`` with the
        file's name in place of its path (peers learn no server paths).
        """
        if not for_peers:
            return [{"path": r.path, "reason": r.reason} for r in self.refused]
        out = []
        for r in self.refused:
            name = os.path.basename(str(r.path)) or str(r.path)
            out.append({"file": name, "reason": str(r.reason).replace(str(r.path), name)[:600]})
        return out

    def find(self, key: str) -> RomEntry | None:
        """The entry whose id, content hash, or (unambiguous) name is ``key``."""
        e = self._entries.get(key)
        if e is not None:
            return e
        for e in self._entries.values():
            if e.rom.content_hash == key or e.rom.content_hash.split(":")[-1] == key:
                return e
        named = [e for e in self._entries.values() if e.rom.name == key]
        return named[0] if len(named) == 1 else None
