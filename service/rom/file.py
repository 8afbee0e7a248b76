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
import math
import os
import re
import stat
import struct
import zipfile
import zlib
from pathlib import Path
from typing import Any

import numpy as np

from .surfaces import KrigingSurfaces
from .unsteady import MANIFEST_KEY as UNSTEADY_KEY, UnsteadyCorrection
from .model import DT_MAX, DT_MIN, CorrectionSet, ReducedOrderModel, RomError

__all__ = ["save_rom", "load_rom", "rom_bytes", "rom_from_bytes", "FORMAT", "FORMAT_VERSION", "content_hash",
           "MAX_FILE_BYTES", "MAX_TOTAL_BYTES", "MAX_MANIFEST_BYTES", "MAX_ENTRIES", "MAX_RATIO"]

FORMAT = "aerorom-rom"
FORMAT_VERSION = 1
MANIFEST = "manifest.json"
# Caps on what a ROM file may hold (docs/rom-file.md, "Limits"); module constants, so a deployment can change them.
MAX_FILE_BYTES = 256 << 20  # the file itself
MAX_TOTAL_BYTES = 512 << 20  # everything it unpacks to (its ZIP directory's sizes, and its manifest's arrays)
MAX_MANIFEST_BYTES = 16 << 20  # manifest.json unpacked
MAX_ENTRIES = 20_000  # a large ROM has a few thousand
MAX_RATIO = 200  # unpacked / compressed size of an entry larger than RATIO_FREE_BYTES
RATIO_FREE_BYTES = 1 << 20
MAX_NPY_HEADER = 4096  # an array entry is its data and a header of at most this many bytes
MAX_NDIM = 8
_MAX_DIRECTORY_ENTRY = 256  # bytes of ZIP directory per entry at most (46 and the name; aerorom's names are short)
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
    total = 0
    with zipfile.ZipFile(buf, "w") as zf:
        def put(name: str, data: bytes) -> None:
            nonlocal total
            total += len(data)
            info = zipfile.ZipInfo(name, date_time=_ZIP_DATE)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            if len(data) > RATIO_FREE_BYTES:  # an entry the loader would take for a bomb is stored instead
                c = zlib.compressobj(6, zlib.DEFLATED, -15)
                if len(data) > MAX_RATIO * (len(c.compress(data)) + len(c.flush())):
                    info.compress_type = zipfile.ZIP_STORED
            zf.writestr(info, data, compresslevel=6)

        put(MANIFEST, json.dumps(manifest, indent=1, sort_keys=True, allow_nan=False).encode())
        for name in sorted(arrays):
            put(f"arrays/{name}.npy", _npy_bytes(arrays[name]))
    out = buf.getvalue()
    if total > MAX_TOTAL_BYTES or len(out) > MAX_FILE_BYTES:
        raise RomError(f"ROM '{rom.name}' would be a {len(out)}-byte file unpacking to {total} bytes, more than the "
                       f"loader takes (MAX_FILE_BYTES {MAX_FILE_BYTES}, MAX_TOTAL_BYTES {MAX_TOTAL_BYTES})")
    return out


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
    """Read and validate a ``.arom`` file; :class:`RomError` says what is wrong with a bad one.

    The file is refused before it is read when it is not a regular file or is
    larger than ``MAX_FILE_BYTES``.
    """
    path = Path(path)
    try:
        st = os.stat(path)
        if not stat.S_ISREG(st.st_mode):
            raise RomError(f"{path}: not a regular file; not an aerorom ROM")
        if st.st_size > MAX_FILE_BYTES:
            raise RomError(f"{path}: the file is {st.st_size} bytes, more than the cap of {MAX_FILE_BYTES} "
                           "(MAX_FILE_BYTES); refused")
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise RomError(f"cannot read ROM file {path}: {e.strerror or e}") from None
    return rom_from_bytes(data, source=str(path))


_DTYPE = re.compile(r"[<>|=][fiub][1248]|[<>|=]U[0-9]{1,3}")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_NPY_MAGIC = b"\x93NUMPY"


def _json_float(s: str) -> float:
    v = float(s)
    if not math.isfinite(v):
        raise ValueError(f"the number {s[:24]} is out of range")
    return v


def _json_int(s: str) -> int:
    if len(s) > 100:
        raise ValueError("an integer has more than 100 digits")
    return int(s)


def _json_constant(s: str) -> Any:
    raise ValueError(f"{s} is not a JSON number")


def _directory_size(data: bytes) -> int:
    """The size of the ZIP central directory its end records declare (the largest any of them says), or 0.

    Read before ``zipfile`` parses the directory, which makes an object per
    entry: a directory of millions of tiny entries is refused unparsed.
    """
    size = 0
    for at in {len(data) - 22, data.rfind(b"PK\x05\x06", max(0, len(data) - (1 << 16) - 22))}:
        if at < 0 or data[at : at + 4] != b"PK\x05\x06" or at + 22 > len(data):
            continue
        size = max(size, struct.unpack_from("<L", data, at + 12)[0])
        loc = at - 20  # the Zip64 end-record locator, if any
        if loc >= 0 and data[loc : loc + 4] == b"PK\x06\x07":
            rec = struct.unpack_from("<Q", data, loc + 8)[0]
            if rec + 56 <= len(data) and data[rec : rec + 4] == b"PK\x06\x06":
                size = max(size, struct.unpack_from("<Q", data, rec + 40)[0])
    return size


def _check_archive(infos: list[zipfile.ZipInfo], size: int, fail) -> dict[str, zipfile.ZipInfo]:
    """Every check of the ZIP directory that can be made before anything is decompressed."""
    if len(infos) > MAX_ENTRIES:
        raise fail(f"too many entries ({len(infos)}, at most {MAX_ENTRIES})")
    total = sum(i.file_size for i in infos)
    if total > MAX_TOTAL_BYTES:
        big = max(infos, key=lambda i: i.file_size)
        raise fail(f"unpacks to more than {MAX_TOTAL_BYTES} bytes (MAX_TOTAL_BYTES; it declares {total}, "
                   f"entry {big.filename!r} alone {big.file_size}); refused")
    by_name: dict[str, zipfile.ZipInfo] = {}
    packed = 0
    for i in infos:
        if i.filename in by_name:
            raise fail(f"entry {i.filename!r} appears twice; refused")
        by_name[i.filename] = i
        if i.flag_bits & 0x1:
            raise fail(f"entry {i.filename!r} is encrypted; refused")
        if i.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
            raise fail(f"entry {i.filename!r} uses compression method {i.compress_type} (aerorom writes stored or "
                       "deflated entries only); refused")
        if i.compress_type == zipfile.ZIP_STORED and i.file_size != i.compress_size:
            raise fail(f"entry {i.filename!r} is stored but declares {i.file_size} bytes in {i.compress_size}; refused")
        if i.filename == MANIFEST and i.file_size > MAX_MANIFEST_BYTES:
            raise fail(f"entry manifest.json is larger than {MAX_MANIFEST_BYTES} bytes (MAX_MANIFEST_BYTES); refused")
        if i.file_size > RATIO_FREE_BYTES and i.file_size > MAX_RATIO * max(i.compress_size, 1):
            raise fail(f"entry {i.filename!r} declares {i.file_size} bytes from {i.compress_size} compressed, "
                       f"a ratio above {MAX_RATIO} (MAX_RATIO); refused")
        if i.header_offset + i.compress_size > size:
            raise fail(f"entry {i.filename!r} extends past the end of the file (truncated or corrupt)")
        packed += i.compress_size
    if packed > size:
        raise fail("entries overlap (their compressed sizes add up to more than the file); refused")
    return by_name


def _read_member(data: bytes, info: zipfile.ZipInfo, size: int) -> bytearray:
    """Exactly ``size`` bytes of entry ``info`` (its declared size), unpacked with a bounded reader.

    The entry's stream is read from ``data`` here, not through ``zipfile``: at
    most ``size + 1`` bytes are ever unpacked, so a header that lies about the
    size cannot make this unpack more, and an entry that holds more or less
    than it declares, or fails its CRC, is refused.
    """
    name = info.filename
    at = info.header_offset
    head = data[at : at + 30]
    if len(head) < 30 or head[:4] != b"PK\x03\x04":
        raise RomError(f"entry {name!r} has no local header (corrupt)")
    n_name, n_extra = struct.unpack("<HH", head[26:30])
    try:
        want = info.orig_filename.encode("utf-8" if info.flag_bits & 0x800 else "cp437")
    except UnicodeEncodeError:
        want = None
    if data[at + 30 : at + 30 + n_name] != want:
        raise RomError(f"entry {name!r}: its local header names another entry (corrupt)")
    start = at + 30 + n_name + n_extra
    packed = memoryview(data)[start : start + info.compress_size]
    if len(packed) < info.compress_size:
        raise RomError(f"entry {name!r} is cut short (truncated file)")
    if info.compress_type == zipfile.ZIP_STORED:
        out = bytearray(packed[: size + 1])
    else:
        d = zlib.decompressobj(-15)
        try:
            out = bytearray(d.decompress(packed, size + 1))
        except zlib.error as e:
            raise RomError(f"entry {name!r} is corrupt ({e})") from None
        if len(out) <= size and not d.eof:
            raise RomError(f"entry {name!r}: its compressed stream is cut short (corrupt)")
        if d.eof and d.unused_data:
            raise RomError(f"entry {name!r} has data after its end (corrupt)")
    if len(out) > size:
        raise RomError(f"entry {name!r} holds more than its declared {size} bytes; refused")
    if len(out) < size:
        raise RomError(f"entry {name!r} ends after {len(out)} of its declared {size} bytes (corrupt)")
    if zlib.crc32(out) != info.CRC:
        raise RomError(f"entry {name!r} fails its CRC (corrupt)")
    return out


def _array_plan(manifest: dict, by_name: dict[str, zipfile.ZipInfo], fail) -> dict[str, tuple]:
    """name -> (entry info, dtype, shape, count) for every array of the manifest, checked against the directory
    and the caps before any array is unpacked."""
    plan: dict[str, tuple] = {}
    total = 0
    for name, meta in manifest["arrays"].items():
        if not isinstance(meta, dict) or not {"dtype", "shape", "sha256"} <= set(meta):
            raise fail(f"manifest entry of array '{name}' is malformed")
        dt, shape, sha = meta["dtype"], meta["shape"], meta["sha256"]
        if not isinstance(dt, str) or not _DTYPE.fullmatch(dt):
            raise fail(f"array '{name}' has unsupported dtype {str(dt)[:20]!r} in the manifest")
        if not isinstance(shape, list) or len(shape) > MAX_NDIM \
                or not all(type(n) is int and 0 <= n <= MAX_TOTAL_BYTES for n in shape):
            raise fail(f"manifest entry of array '{name}' has a malformed shape")
        if not isinstance(sha, str) or not _SHA256.fullmatch(sha):
            raise fail(f"manifest entry of array '{name}' has a malformed sha256")
        try:
            dtype = np.dtype(dt)
        except TypeError:
            raise fail(f"array '{name}' has unsupported dtype {dt!r} in the manifest") from None
        count = math.prod(shape)
        nbytes = count * dtype.itemsize
        total += nbytes
        if total > MAX_TOTAL_BYTES:
            raise fail(f"the manifest declares arrays of more than {MAX_TOTAL_BYTES} bytes (MAX_TOTAL_BYTES); refused")
        entry = f"arrays/{name}.npy"
        info = by_name.get(entry)
        if info is None:
            raise fail(f"array '{name}' is listed in the manifest but missing (truncated or corrupt file)")
        if info.file_size > nbytes + MAX_NPY_HEADER:
            raise fail(f"entry {entry!r} declares {info.file_size} bytes, larger than its manifest entry {dt}{shape} "
                       f"needs ({nbytes} and a header of at most {MAX_NPY_HEADER}); refused")
        if info.file_size < nbytes:
            raise fail(f"entry {entry!r} declares {info.file_size} bytes, less than its manifest entry {dt}{shape} "
                       f"needs ({nbytes}; truncated or corrupt)")
        plan[name] = (info, dtype, tuple(shape), count)
    # the kriging predictor keeps (d, p, n) weights per surface, and a run a workspace as large
    work = 0
    for name, (_, _, shape, _) in plan.items():
        if name.endswith("/x_train") and len(shape) == 2:
            theta = plan.get(name[: -len("x_train")] + "theta")
            if theta is not None and len(theta[2]) == 2:
                work += shape[0] * theta[2][0] * theta[2][1] * 8
    if work > MAX_TOTAL_BYTES:
        raise fail(f"the kriging surfaces would need {work} bytes of working arrays, more than {MAX_TOTAL_BYTES} "
                   "(MAX_TOTAL_BYTES); refused")
    return plan


def _load_array(data: bytes, name: str, plan: tuple, sha: str, fail) -> np.ndarray:
    info, dtype, shape, count = plan
    try:
        buf = _read_member(data, info, info.file_size)
    except RomError as e:
        raise fail(str(e)) from None
    try:
        offset, hshape, hdtype = _npy_header(buf)
    except ValueError as e:
        raise fail(f"array '{name}' cannot be read ({e})") from None
    if hdtype.str != dtype.str or hshape != shape:
        raise fail(f"array '{name}' is {hdtype.str}{list(hshape)}, the manifest says {dtype.str}{list(shape)}")
    if hashlib.sha256(memoryview(buf)[offset:]).hexdigest() != sha:
        raise fail(f"array '{name}' does not match its checksum (corrupt file)")
    a = np.frombuffer(buf, dtype=dtype, count=count, offset=offset).reshape(shape)
    return a if a.flags.aligned else a.copy()


def _npy_header(buf: bytearray) -> tuple[int, tuple[int, ...], np.dtype]:
    """(data offset, shape, dtype) of an ``.npy`` entry: C order, no pickles, and exactly the data its header declares."""
    if not bytes(buf[:6]) == _NPY_MAGIC:
        raise ValueError("not a .npy entry")
    f = io.BytesIO(bytes(buf[: MAX_NPY_HEADER]))
    version = np.lib.format.read_magic(f)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(f)
    elif version in ((2, 0), (3, 0)):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(f)
    else:
        raise ValueError(f"unsupported .npy version {version}")
    if dtype.hasobject:
        raise ValueError("object arrays are not allowed (they would need pickle)")
    offset = f.tell()
    need = math.prod(shape) * dtype.itemsize
    if need != len(buf) - offset:
        raise ValueError(f"its header declares {shape} of {dtype} ({need} bytes), the entry holds {len(buf) - offset}")
    if fortran and len(shape) > 1:
        raise ValueError("Fortran-order arrays are not allowed (aerorom writes C order)")
    return offset, tuple(shape), dtype


def rom_from_bytes(data: bytes, source: str = "<bytes>") -> ReducedOrderModel:
    """A ROM from the content of a ``.arom`` file; :class:`RomError`, one line naming the problem, for a bad one.

    Hostile input is expected: every size is checked against the ZIP
    directory, the manifest and the caps (``MAX_FILE_BYTES``,
    ``MAX_TOTAL_BYTES``, ``MAX_MANIFEST_BYTES``, ``MAX_RATIO``) before
    anything is unpacked, entries are read with a bounded reader, and every
    number is checked (``ReducedOrderModel.validate``).

    The steps, each its own function: the archive (:func:`_open_archive`),
    the manifest (:func:`_read_manifest`), the arrays (:func:`_read_arrays`),
    the correction sets (:func:`_read_corrections`) and the unsteady
    correction (:func:`_read_unsteady`), then the ROM itself
    (:func:`_assemble`: validated, and its content hash checked).
    """

    def fail(msg: str) -> RomError:
        return RomError(f"{source}: {msg}")

    by_name = _open_archive(data, fail)
    manifest = _read_manifest(data, by_name, fail)
    arrays = _read_arrays(data, manifest, by_name, fail)
    surfaces = _SurfaceIndex(arrays, fail)
    corrections = _read_corrections(manifest, surfaces, fail)
    unsteady = _read_unsteady(manifest, arrays, corrections, surfaces, fail)
    return _assemble(manifest, surfaces, corrections, unsteady, fail)


def _open_archive(data: bytes, fail) -> dict[str, zipfile.ZipInfo]:
    """The ZIP directory of ``data``, name -> entry, after every check that needs nothing unpacked.

    The file's size and its directory's declared size are checked before
    ``zipfile`` parses the directory; then :func:`_check_archive`; the
    manifest entry must be there.
    """
    if not data:
        raise fail("empty file; not an aerorom ROM")
    if len(data) > MAX_FILE_BYTES:
        raise fail(f"the file is {len(data)} bytes, more than the cap of {MAX_FILE_BYTES} (MAX_FILE_BYTES); refused")
    cd_size = _directory_size(data)
    if cd_size > MAX_ENTRIES * _MAX_DIRECTORY_ENTRY:
        raise fail(f"its ZIP directory is {cd_size} bytes, more than {MAX_ENTRIES} entries need; refused")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = zf.infolist()
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, OverflowError):
        raise fail("not an aerorom ROM file (not a ZIP archive, or truncated)") from None
    by_name = _check_archive(infos, len(data), fail)
    if MANIFEST not in by_name:
        raise fail("no manifest.json; not an aerorom ROM file")
    return by_name


def _read_manifest(data: bytes, by_name: dict[str, zipfile.ZipInfo], fail) -> dict[str, Any]:
    """``manifest.json``, strictly parsed (finite numbers, bounded integers and depth), its format, version and
    top-level fields checked."""
    minfo = by_name[MANIFEST]
    try:
        raw = _read_member(data, minfo, minfo.file_size)
        manifest = json.loads(bytes(raw), parse_float=_json_float, parse_int=_json_int, parse_constant=_json_constant)
    except RomError as e:
        raise fail(str(e)) from None
    except RecursionError:
        raise fail("manifest.json is unreadable (nested too deeply)") from None
    except (ValueError, zipfile.BadZipFile, OSError, EOFError, zlib.error) as e:
        raise fail(f"manifest.json is unreadable ({e})") from None
    if not isinstance(manifest, dict) or manifest.get("format") != FORMAT:
        got = manifest.get("format") if isinstance(manifest, dict) else None
        raise fail(f"not an aerorom ROM file (format is {str(got)[:40]!r}, expected {FORMAT!r})")
    version = manifest.get("format_version")
    if type(version) is not int or version != FORMAT_VERSION:
        raise fail(f"ROM file format version {version if type(version) is int else repr(version)[:20]} is not supported by this aerorom "
                   f"(reads version {FORMAT_VERSION})")
    for key, typ in (("name", str), ("conditions", list), ("modes", list), ("outputs", list), ("dt", (int, float)),
                     ("corrections", dict), ("arrays", dict), ("content_hash", str)):
        if not isinstance(manifest.get(key), typ) or isinstance(manifest.get(key), bool):
            raise fail(f"manifest field '{key}' is missing or of the wrong type")
    for key in ("conditions", "modes", "outputs"):
        if not all(isinstance(n, str) for n in manifest[key]):
            raise fail(f"manifest field '{key}' must be a list of names")
    if not DT_MIN <= manifest["dt"] <= DT_MAX:
        raise fail(f"manifest field 'dt' is {manifest['dt']!r} s, outside [{DT_MIN:g}, {DT_MAX:g}]")
    if "provenance" in manifest and not isinstance(manifest["provenance"], dict):
        raise fail("manifest field 'provenance' must be an object")
    return manifest


def _read_arrays(data: bytes, manifest: dict[str, Any], by_name: dict[str, zipfile.ZipInfo], fail) -> dict[str, np.ndarray]:
    """Every array the manifest lists: planned against the directory and the caps (:func:`_array_plan`) before any
    is unpacked, then each read, checked against its header and checksum (:func:`_load_array`)."""
    plan = _array_plan(manifest, by_name, fail)
    return {name: _load_array(data, name, p, manifest["arrays"][name]["sha256"], fail) for name, p in plan.items()}


class _SurfaceIndex:
    """The arrays grouped by surface path (``corrections/<key>/s<i>/r<j>`` -> its arrays), and the step Mach x
    region grids of surface paths the manifest lists, each path listed once over the whole ROM."""

    def __init__(self, arrays: dict[str, np.ndarray], fail):
        self.arrays, self.fail = arrays, fail
        self.by_prefix: dict[str, dict[str, np.ndarray]] = {}
        for name, a in arrays.items():
            head, _, tail = name.rpartition("/")
            self.by_prefix.setdefault(head, {})[tail] = a
        if self.need("step_machs").ndim != 1:
            raise fail("step_machs must be a 1-D array")
        self.n_step_machs = self.need("step_machs").shape[0]
        self.listed: set[str] = set()

    def need(self, name: str) -> np.ndarray:
        """A required array, or the error that names it."""
        if name not in self.arrays:
            raise self.fail(f"required array '{name}' is missing")
        return self.arrays[name]

    def paths(self, grid: Any, what: str, n_regions: int, optional: bool = False) -> list[list[Any]]:
        """A step Mach x region grid of surface paths, checked before any surface is built."""
        S, fail = self.n_step_machs, self.fail
        if not isinstance(grid, list) or len(grid) != S or not all(isinstance(row, list) and len(row) == n_regions
                                                                    for row in grid):
            raise fail(f"{what} must list {S} step Machs x {n_regions} regions of surfaces")
        for row in grid:
            for sp in row:
                if sp is None and optional:
                    continue
                if not isinstance(sp, str):
                    raise fail(f"{what} names a surface with a non-string")
                if sp in self.listed:
                    raise fail(f"{what} lists surface {sp[:80]!r} twice")
                if sp not in self.by_prefix:
                    raise fail(f"{what} names surface {sp[:80]!r}, which has no arrays")
                self.listed.add(sp)
        return grid


def _read_corrections(manifest: dict[str, Any], surfaces: _SurfaceIndex, fail) -> dict[str, CorrectionSet]:
    """The correction sets of the manifest's ``corrections``: region edges and one kriging surface set per step
    Mach and region."""
    corrections = {}
    for key, spec in manifest["corrections"].items():
        where = f"correction set '{key}'"
        if not isinstance(spec, dict) or not isinstance(spec.get("source", key), str):
            raise fail(f"{where} is malformed")
        try:
            edges = surfaces.need(f"corrections/{key}/region_edges")
            if edges.dtype != np.float64 or edges.ndim != 1 or edges.size < 2:
                raise fail(f"{where}: region_edges must be a float64 array of 2 edges or more")
            grid = surfaces.paths(spec.get("surfaces"), where, edges.size - 1)
            sets = tuple(tuple(KrigingSurfaces.from_arrays(surfaces.by_prefix[sp]) for sp in row) for row in grid)
        except RomError:
            raise
        except (KeyError, TypeError, ValueError, ArithmeticError) as e:
            raise fail(f"{where} is malformed ({e})") from None
        corrections[key] = CorrectionSet(region_edges=edges, surfaces=sets, source=spec.get("source", key))
    return corrections


def _read_unsteady(manifest: dict[str, Any], arrays: dict[str, np.ndarray], corrections: dict[str, CorrectionSet],
                   surfaces: _SurfaceIndex, fail) -> UnsteadyCorrection | None:
    """The unsteady correction, or None when the manifest has none: each residual set's grids checked against its
    correction set before :meth:`UnsteadyCorrection.from_manifest` builds it from the ``unsteady/`` arrays."""
    if UNSTEADY_KEY not in manifest:
        return None
    entry = manifest[UNSTEADY_KEY]
    where = "unsteady correction"
    res = entry.get("residuals", {}) if isinstance(entry, dict) else None
    if not isinstance(res, dict):
        raise fail(f"{where} is malformed (no residuals object)")
    for key, spec in res.items():
        if key not in corrections or not isinstance(spec, dict):
            raise fail(f"{where}: residuals of {str(key)[:40]!r} name no correction set of the ROM, or are malformed")
        R = corrections[key].region_edges.size - 1
        surfaces.paths(spec.get("surfaces"), f"{where} residuals of '{key}'", R)
        if spec.get("anchors") is not None:
            surfaces.paths(spec["anchors"], f"{where} anchors of '{key}'", R, optional=True)
        taper = spec.get("anchor_taper", 0.25)
        if isinstance(taper, bool) or not isinstance(taper, (int, float)):
            raise fail(f"{where}: anchor_taper of '{key}' must be a number")
        mi = spec.get("mach_index", -1)
        if type(mi) is not int:
            raise fail(f"{where}: mach_index of '{key}' must be an integer")
    try:
        own = {n: a for n, a in arrays.items() if n.startswith("unsteady/")}
        return UnsteadyCorrection.from_manifest(entry, own)
    except RomError:
        raise
    except (KeyError, TypeError, ValueError, ArithmeticError, IndexError) as e:
        raise fail(f"{where} is malformed ({e})") from None


def _assemble(manifest: dict[str, Any], surfaces: _SurfaceIndex, corrections: dict[str, CorrectionSet],
              unsteady: UnsteadyCorrection | None, fail) -> ReducedOrderModel:
    """The ROM of the manifest's names and the top-level arrays, validated, and its content hash checked against
    the manifest's."""
    try:
        rom = ReducedOrderModel(
            name=manifest["name"],
            conditions=tuple(manifest["conditions"]),
            modes=tuple(manifest["modes"]),
            outputs=tuple(manifest["outputs"]),
            dt=float(manifest["dt"]),
            **{k: surfaces.need(k) for k in _TOP_ARRAYS},
            corrections=corrections,
            provenance=manifest.get("provenance") or {},
            content_hash=manifest["content_hash"],
            unsteady=unsteady,
        )
        rom.validate()
    except RomError as e:
        raise fail(str(e)) from None
    actual = content_hash(rom)
    if actual != manifest["content_hash"]:
        raise fail(f"content hash mismatch: the manifest says {manifest['content_hash'][:80]}, the contents give {actual}")
    return rom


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
