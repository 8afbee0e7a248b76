"""The ROM file (``.arom``): one versioned, self-describing, code-free file.

Layout (documented in ``docs/rom-file.md``, manifest schema in
``schemas/rom-manifest.schema.json``): a ZIP archive whose first entry is
``manifest.json`` (format name and version, names, ``dt``, correction-set
layout, provenance, and for every array its dtype, shape and SHA-256), then
one ``arrays/<name>.npy`` entry per array in NumPy's ``.npy`` format, read
with ``allow_pickle=False``. Nothing in a ROM file can run code.

Writing is deterministic (fixed entry order and timestamps), so the same ROM
gives the same bytes. ``content_hash`` is the SHA-256 of the canonical
manifest without provenance: it identifies the numbers, not how or when they
were made.
"""

from __future__ import annotations

import hashlib
import io
import json
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from ..online.kriging import KrigingSurfaces
from ..online.unsteady_correction import MANIFEST_KEY as UNSTEADY_KEY, UnsteadyCorrection
from .model import CorrectionSet, ReducedOrderModel, RomError

__all__ = ["save_rom", "load_rom", "rom_bytes", "rom_from_bytes", "FORMAT", "FORMAT_VERSION", "content_hash"]

FORMAT = "aerorom-rom"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
MAX_TOTAL_BYTES = 4 << 30  # refuse files that would unpack to more than this
MAX_ENTRIES = 100_000
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)
_TOP_ARRAYS = ("box_lo", "box_hi", "step_machs", "step_plus", "step_minus", "q0_machs", "q0_values", "delta")


def _npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(a, order="C", copy=True), allow_pickle=False)
    return buf.getvalue()


def _collect_arrays(rom: ReducedOrderModel) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    arrays = {k: getattr(rom, k) for k in _TOP_ARRAYS}
    layout: dict[str, Any] = {}
    for key in sorted(rom.corrections):
        cs = rom.corrections[key]
        prefix = f"corrections/{key}"
        arrays[f"{prefix}/region_edges"] = cs.region_edges
        grid = []
        for s, per_region in enumerate(cs.surfaces):
            row = []
            for r, surf in enumerate(per_region):
                sp = f"{prefix}/s{s}/r{r}"
                for name, a in surf.to_arrays().items():
                    arrays[f"{sp}/{name}"] = np.asarray(a)
                row.append(sp)
            grid.append(row)
        layout[key] = {"source": cs.source, "surfaces": grid}
    if rom.unsteady is not None:
        arrays.update(rom.unsteady.to_arrays())
    return arrays, layout


def _manifest_core(rom: ReducedOrderModel, arrays: dict[str, np.ndarray], layout: dict[str, Any]) -> dict[str, Any]:
    entries = {}
    for name, a in arrays.items():
        entries[name] = {
            "dtype": a.dtype.str,
            "shape": list(a.shape),
            "sha256": hashlib.sha256(np.array(a, order="C").tobytes()).hexdigest(),
        }
    core = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "name": rom.name,
        "conditions": list(rom.conditions),
        "modes": list(rom.modes),
        "outputs": list(rom.outputs),
        "dt": float(rom.dt),
        "corrections": layout,
        "arrays": entries,
    }
    if rom.unsteady is not None:  # absent for the seed's steady form: older files keep their content hash
        core[UNSTEADY_KEY] = rom.unsteady.manifest()
    return core


def _canonical(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def content_hash(rom: ReducedOrderModel) -> str:
    """SHA-256 of the ROM's numbers and names (provenance excluded)."""
    arrays, layout = _collect_arrays(rom)
    return "sha256:" + hashlib.sha256(_canonical(_manifest_core(rom, arrays, layout))).hexdigest()


def rom_bytes(rom: ReducedOrderModel) -> bytes:
    """The ``.arom`` file content for ``rom``."""
    rom.validate()
    arrays, layout = _collect_arrays(rom)
    core = _manifest_core(rom, arrays, layout)
    manifest = dict(core)
    manifest["content_hash"] = "sha256:" + hashlib.sha256(_canonical(core)).hexdigest()
    manifest["provenance"] = _jsonable(dict(rom.provenance))
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w") as zf:
        def put(name: str, data: bytes) -> None:
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, data, compresslevel=6)

        put(MANIFEST, json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False).encode())
        for name in sorted(arrays):
            put(f"arrays/{name}.npy", _npy_bytes(arrays[name]))
    return buf.getvalue()


def save_rom(rom: ReducedOrderModel, path: str | Path) -> str:
    """Write ``rom`` to ``path`` atomically; return its content hash."""
    path = Path(path)
    data = rom_bytes(rom)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_bytes(data)
    tmp.replace(path)
    return json.loads(zipfile.ZipFile(io.BytesIO(data)).read(MANIFEST))["content_hash"]


def load_rom(path: str | Path) -> ReducedOrderModel:
    """Read and validate a ``.arom`` file; :class:`RomError` says what is wrong with a bad one."""
    path = Path(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise RomError(f"cannot read ROM file {path}: {e.strerror or e}") from None
    return rom_from_bytes(data, source=str(path))


def rom_from_bytes(data: bytes, source: str = "<bytes>") -> ReducedOrderModel:
    def fail(msg: str) -> RomError:
        return RomError(f"{source}: {msg}")

    if not data:
        raise fail("empty file; not an aerorom ROM")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError):
        raise fail("not an aerorom ROM file (not a ZIP archive, or truncated)") from None
    if len(infos) > MAX_ENTRIES:
        raise fail(f"too many entries ({len(infos)})")
    if sum(i.file_size for i in infos) > MAX_TOTAL_BYTES:
        raise fail(f"unpacks to more than {MAX_TOTAL_BYTES} bytes; refused")
    names = {i.filename for i in infos}
    if MANIFEST not in names:
        raise fail("no manifest.json; not an aerorom ROM file")
    try:
        manifest = json.loads(_read(zf, MANIFEST, 64 << 20))
    except (ValueError, zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
        raise fail(f"manifest.json is unreadable ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        raise fail(f"not an aerorom ROM file (format is {manifest.get('format') if isinstance(manifest, dict) else None!r}, expected {FORMAT!r})")
    version = manifest.get("format_version")
    if version != FORMAT_VERSION:
        raise fail(f"ROM file format version {version!r} is not supported by this aerorom (reads version {FORMAT_VERSION})")
    for key, typ in (("name", str), ("conditions", list), ("modes", list), ("outputs", list), ("dt", (int, float)),
                     ("corrections", dict), ("arrays", dict), ("content_hash", str)):
        if not isinstance(manifest.get(key), typ):
            raise fail(f"manifest field '{key}' is missing or of the wrong type")
    for key in ("conditions", "modes", "outputs"):
        if not all(isinstance(n, str) for n in manifest[key]):
            raise fail(f"manifest field '{key}' must be a list of names")

    arrays: dict[str, np.ndarray] = {}
    for name, meta in manifest["arrays"].items():
        entry = f"arrays/{name}.npy"
        if entry not in names:
            raise fail(f"array '{name}' is listed in the manifest but missing (truncated or corrupt file)")
        if not isinstance(meta, dict) or not {"dtype", "shape", "sha256"} <= set(meta):
            raise fail(f"manifest entry of array '{name}' is malformed")
        try:
            raw = _read(zf, entry, MAX_TOTAL_BYTES)
            a = _read_npy(raw)
        except ValueError as e:
            raise fail(f"array '{name}' cannot be read ({e})") from None
        except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
            raise fail(f"array '{name}' is corrupt ({e})") from None
        if a.dtype.kind not in "fiub" and a.dtype.kind != "U":
            raise fail(f"array '{name}' has unsupported dtype {a.dtype}")
        if a.dtype.str != meta["dtype"] or list(a.shape) != list(meta["shape"]):
            raise fail(f"array '{name}' is {a.dtype.str}{list(a.shape)}, the manifest says {meta['dtype']}{meta['shape']}")
        if hashlib.sha256(np.array(a, order="C").tobytes()).hexdigest() != meta["sha256"]:
            raise fail(f"array '{name}' does not match its checksum (corrupt file)")
        arrays[name] = a

    def need(name: str) -> np.ndarray:
        if name not in arrays:
            raise fail(f"required array '{name}' is missing")
        return arrays[name]

    corrections = {}
    for key, spec in manifest["corrections"].items():
        try:
            grid = spec["surfaces"]
            edges = need(f"corrections/{key}/region_edges").astype(np.float64)
            surfaces = tuple(
                tuple(
                    KrigingSurfaces.from_arrays(
                        {n[len(sp) + 1 :]: a for n, a in arrays.items() if n.startswith(sp + "/")}
                    )
                    for sp in row
                )
                for row in grid
            )
        except RomError:
            raise
        except (KeyError, TypeError, ValueError) as e:
            raise fail(f"correction set '{key}' is malformed ({e})") from None
        corrections[key] = CorrectionSet(region_edges=edges, surfaces=surfaces, source=str(spec.get("source", key)))
    unsteady = None
    if UNSTEADY_KEY in manifest:
        try:
            unsteady = UnsteadyCorrection.from_manifest(manifest[UNSTEADY_KEY], arrays)
        except (KeyError, TypeError, ValueError) as e:
            raise fail(f"unsteady correction is malformed ({e})") from None

    rom = ReducedOrderModel(
        name=manifest["name"],
        conditions=tuple(manifest["conditions"]),
        modes=tuple(manifest["modes"]),
        outputs=tuple(manifest["outputs"]),
        dt=float(manifest["dt"]),
        **{k: need(k) for k in _TOP_ARRAYS},
        corrections=corrections,
        provenance=manifest.get("provenance") or {},
        content_hash=manifest["content_hash"],
        unsteady=unsteady,
    )
    try:
        rom.validate()
    except RomError as e:
        raise fail(str(e)) from None
    actual = content_hash(rom)
    if actual != manifest["content_hash"]:
        raise fail(f"content hash mismatch: the manifest says {manifest['content_hash']}, the contents give {actual}")
    return rom


def _read_npy(raw: bytes) -> np.ndarray:
    """An ``.npy`` entry, refusing pickles and headers that declare more data than the entry holds."""
    f = io.BytesIO(raw)
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version in ((2, 0), (3, 0)):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    if dtype.hasobject:
        raise ValueError("object arrays are not allowed (they would need pickle)")
    need = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize if shape else dtype.itemsize
    if need != len(raw) - f.tell():
        raise ValueError(f"its header declares {shape} of {dtype} ({need} bytes), the entry holds {len(raw) - f.tell()}")
    f.seek(0)
    return np.lib.format.read_array(f, allow_pickle=False)


def _read(zf: zipfile.ZipFile, name: str, limit: int) -> bytes:
    with zf.open(name) as f:
        data = f.read(limit + 1)
    if len(data) > limit:
        raise RomError(f"entry {name} is larger than {limit} bytes; refused")
    return data


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, float) and not np.isfinite(obj):
        return str(obj)
    return obj
