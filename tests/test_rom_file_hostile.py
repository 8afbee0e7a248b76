"""ROM files are hostile input (issue 18, item 4): every number in range, every size checked before unpacking.

Bad files are made the way an attacker would make them: from a valid small
ROM, its manifest and arrays rewritten and every checksum and the content
hash made consistent again (``forge``), so only the loader's range and size
checks can refuse them; ZIP archives whose directory lies are written byte
by byte (``raw_zip``). Zip bombs are loaded in a child process under
``RLIMIT_AS`` (``AS_LIMIT``), so a regression fails the test instead of
eating the machine. Tests assert behaviour (refused, one line, the field or
entry named), never timings.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import re
import resource
import struct
import subprocess
import sys
import zipfile
import zlib

import numpy as np
import pytest

from aerorom_service.rom import file as romfile
from aerorom_service.rom.file import load_rom, rom_bytes, rom_from_bytes
from aerorom_service.rom.model import DT_MAX, DT_MIN, RomError

AS_LIMIT = 1 << 30  # address space of a child that loads a bomb
CHILD_TIMEOUT = 120


@pytest.fixture(scope="module")
def ric(riccati) -> bytes:
    """examples/riccati.toml's ROM (no conditions, 'augmented' residual surfaces) as file bytes."""
    return rom_bytes(riccati[0])


@pytest.fixture(scope="module")
def hyp(hypersonic_small) -> bytes:
    """The small hypersonic ROM (Mach, two step Machs, two correction sets) as file bytes."""
    return rom_bytes(hypersonic_small[0])


# -- forging ----------------------------------------------------------------------------------
def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array(a, order="C"), allow_pickle=False)
    return buf.getvalue()


def forge(data: bytes, arrays: dict | None = None, manifest=None, rehash: bool = True) -> bytes:
    """``data`` with ``arrays`` (name -> new array) replaced and ``manifest(m)`` applied, every checksum and the
    content hash recomputed: a file only the loader's semantic checks can refuse."""
    src = zipfile.ZipFile(io.BytesIO(data))
    m = json.loads(src.read("manifest.json"))
    entries = {i.filename: src.read(i.filename) for i in src.infolist() if i.filename != "manifest.json"}
    for name, a in (arrays or {}).items():
        a = np.asarray(a)
        entries[f"arrays/{name}.npy"] = _npy(a)
        m["arrays"][name] = {"dtype": a.dtype.str, "shape": list(a.shape),
                             "sha256": hashlib.sha256(np.array(a, order="C").tobytes()).hexdigest()}
    if manifest is not None:
        manifest(m)
    if rehash:
        core = {k: v for k, v in m.items() if k not in ("content_hash", "provenance")}
        m["content_hash"] = "sha256:" + hashlib.sha256(_canonical(core)).hexdigest()
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("manifest.json", json.dumps(m))
        for name, raw in entries.items():
            zf.writestr(name, raw)
    return out.getvalue()


def array(data: bytes, name: str) -> np.ndarray:
    return np.load(io.BytesIO(zipfile.ZipFile(io.BytesIO(data)).read(f"arrays/{name}.npy")), allow_pickle=False)


def with_value(data: bytes, name: str, value, index=0) -> bytes:
    a = np.array(array(data, name), copy=True)
    if a.ndim == 0:
        a = np.array(value, dtype=a.dtype)
    else:
        a.reshape(-1)[index] = value
    return forge(data, {name: a})


def refused(data: bytes, match: str, source: str = "bad.arom") -> str:
    with pytest.raises(RomError, match=match) as e:
        rom_from_bytes(data, source)
    msg = str(e.value)
    assert "\n" not in msg and "\r" not in msg and msg.startswith(source), msg
    return msg


# -- the forger itself: sane changes load, so the refusals below are the checks' doing ------------------
def test_valid_files_load_bit_identically(riccati, hypersonic_small, ric, hyp):
    for rom, data in ((riccati[0], ric), (hypersonic_small[0], hyp)):
        loaded = rom_from_bytes(data, "good.arom")
        assert loaded.content_hash == rom.content_hash
        assert rom_bytes(loaded) == data


def test_a_forged_file_with_sane_numbers_loads(ric):
    delta = array(ric, "delta") * 2.0
    rom = rom_from_bytes(forge(ric, {"delta": delta}, lambda m: m.update(dt=0.02)), "sane.arom")
    assert rom.dt == 0.02 and rom.delta.tolist() == delta.tolist()


# -- numbers ----------------------------------------------------------------------------------
@pytest.mark.parametrize("edges", [[5.0, np.nan], [np.nan, 9.0], [5.0, np.inf], [-np.inf, 9.0], [9.0, 5.0],
                                   [5.0, 5.0], [5.0, 7.0, 6.0, 9.0], [5.0, 1e200]])
def test_mach_region_edges_must_be_finite_and_strictly_increasing(hyp, edges):
    refused(forge(hyp, {"corrections/fom/region_edges": np.array(edges)}), "region edges|regions")


def test_a_rom_without_conditions_keeps_its_one_unbounded_region(ric):
    assert array(ric, "corrections/fom/region_edges").tolist() == [-np.inf, np.inf]
    refused(forge(ric, {"corrections/fom/region_edges": np.array([np.nan, np.inf])}), "region edges")


@pytest.mark.parametrize("dt", [1e308, 5e-324, 0.0, -0.01, DT_MAX * 1.01, DT_MIN / 2, 10 ** 50, True])
def test_dt_must_lie_in_the_sane_range(ric, dt):
    refused(forge(ric, manifest=lambda m: m.update(dt=dt)), "'dt'|dt must")


def test_dt_at_the_ends_of_the_range_is_accepted(ric):
    for dt in (DT_MIN, DT_MAX):
        assert rom_from_bytes(forge(ric, manifest=lambda m: m.update(dt=dt)), "dt.arom").dt == dt


NON_FINITE_RICCATI = {  # array -> what the message names
    "box_lo": "box_lo", "box_hi": "box_hi", "step_plus": "step_plus", "step_minus": "step_minus",
    "q0_machs": "q0_machs", "q0_values": "q0_values", "delta": "delta",
    **{f"corrections/fom/s0/r0/{f}": f"'fom'.*'{f}'" for f in
       ("x_train", "y_train", "x_offset", "x_scale", "y_mean", "y_std", "theta", "beta", "gamma", "sigma2",
        "nugget", "power")},
    "unsteady/lag_plus": "lag_plus", "unsteady/lag_minus": "lag_minus",
    "unsteady/residual/fom/z_lo": "residual box|z_lo", "unsteady/residual/fom/z_hi": "residual box|z_hi",
    **{f"unsteady/residual/fom/s0/r0/{f}": f"unsteady.*'{f}'" for f in ("x_train", "theta", "gamma", "y_std")},
}


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf], ids=["nan", "inf", "-inf"])
@pytest.mark.parametrize("name", sorted(NON_FINITE_RICCATI))
def test_non_finite_arrays_are_refused_naming_the_field(ric, name, bad):
    refused(with_value(ric, name, bad), NON_FINITE_RICCATI[name])


@pytest.mark.parametrize("name", ["step_machs", "q0_machs", "corrections/simplified/region_edges",
                                  "corrections/fom/s1/r0/theta"])
def test_non_finite_arrays_of_a_mach_rom_are_refused(hyp, name):
    refused(with_value(hyp, name, np.nan), name.rsplit("/", 1)[-1].replace("_", ".") + "|region edges")


@pytest.mark.parametrize("name,value,match", [
    ("delta", 0.0, "delta must be > 0"),
    ("delta", -1.0, "delta must be > 0"),
    ("step_plus", 1e200, "step_plus holds values beyond"),
    ("q0_values", -1e101, "q0_values holds values beyond"),
    ("box_lo", 1e3, "box_hi is below box_lo"),
    ("corrections/fom/s0/r0/theta", 0.0, "'theta' must be > 0"),
    ("corrections/fom/s0/r0/theta", -1.0, "'theta' must be > 0"),
    ("corrections/fom/s0/r0/x_scale", 5e-324, "'x_scale' must be"),
    ("corrections/fom/s0/r0/y_std", 1e-200, "'y_std' must be"),
    ("corrections/fom/s0/r0/sigma2", -1.0, "'sigma2' must be >= 0"),
    ("corrections/fom/s0/r0/nugget", -1.0, "'nugget' must be >= 0"),
    ("corrections/fom/s0/r0/power", 3.0, "power"),
    ("corrections/fom/s0/r0/gamma", 1e150, "'gamma' holds values beyond"),
    ("unsteady/residual/fom/s0/r0/x_scale", 1e-300, "'x_scale' must be"),
    ("unsteady/lag_plus", 2.0, "lag_plus must lie in"),
])
def test_out_of_range_numbers_are_refused(ric, name, value, match):
    refused(with_value(ric, name, value), match)


def test_step_machs_and_the_q0_grid_must_increase(hyp):
    refused(forge(hyp, {"step_machs": array(hyp, "step_machs")[::-1].copy()}), "strictly increasing")
    q = array(hyp, "q0_machs").copy()
    q[3] = q[2]
    refused(forge(hyp, {"q0_machs": q}), "q0_machs")


@pytest.mark.parametrize("name,shape_of", [
    ("step_plus", lambda a: a[:, :, :-1]),
    ("step_minus", lambda a: np.concatenate([a, a])),
    ("q0_values", lambda a: np.vstack([a, a[-1:]])),
    ("delta", lambda a: np.concatenate([a, a])),
    ("box_hi", lambda a: a[:, None]),
    ("corrections/fom/s0/r0/theta", lambda a: np.hstack([a, a])),
    ("corrections/fom/s0/r0/gamma", lambda a: a[:, :-1]),
    ("unsteady/lag_plus", lambda a: a[..., :-1]),
])
def test_mismatched_shapes_are_refused(ric, name, shape_of):
    refused(forge(ric, {name: np.ascontiguousarray(shape_of(array(ric, name)))}), "shape|must be")


def test_an_array_whose_manifest_shape_differs_from_its_data_is_refused(ric):
    def change(m):
        m["arrays"]["delta"]["shape"] = [2]

    refused(forge(ric, manifest=change), "manifest says")


def test_integer_or_string_arrays_where_floats_belong_are_refused(ric):
    refused(forge(ric, {"delta": np.array([1000], dtype=np.int64)}), "delta must be a float64")
    refused(forge(ric, {"box_lo": np.array(["0"])}), "box_lo must be a float64")


# -- the manifest -----------------------------------------------------------------------------
def _manifest_text(data: bytes, edit) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as zf:
        for i in src.infolist():
            raw = src.read(i.filename)
            zf.writestr(i.filename, edit(raw.decode()).encode() if i.filename == "manifest.json" else raw)
    return out.getvalue()


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e999"])
def test_non_finite_numbers_in_the_manifest_are_refused(ric, literal):
    refused(_manifest_text(ric, lambda t: t.replace('"dt": 0.01', f'"dt": {literal}')), "manifest.json is unreadable")


def test_a_deeply_nested_manifest_is_refused(ric):
    deep = "[" * 200_000 + "]" * 200_000
    refused(_manifest_text(ric, lambda t: t.replace('"provenance": {', f'"deep": {deep}, "provenance": {{', 1)),
            "manifest.json is unreadable")


@pytest.mark.parametrize("field,value,match", [
    ("name", "two\nlines", "ROM name"),
    ("name", "", "ROM name"),
    ("name", "x" * 1000, "ROM name"),
    ("outputs", ["y\x1b[2J"], "name in outputs"),
    ("provenance", [1, 2], "provenance"),
    ("format_version", "1", "format version"),
])
def test_hostile_names_and_fields_are_refused_on_one_line(ric, field, value, match):
    msg = refused(forge(ric, manifest=lambda m: m.update({field: value})), match)
    assert "\x1b" not in msg and len(msg) < 1000


def test_a_correction_set_with_a_hostile_name_is_refused_on_one_line(ric):
    def change(m):
        m["corrections"]["a\nb"] = m["corrections"]["fom"]

    msg = refused(forge(ric, manifest=change), "a\\\\nb")
    assert "\n" not in msg


def test_a_surface_listed_twice_is_refused(ric):
    def change(m):
        m["unsteady_correction"]["residuals"]["fom"]["surfaces"] = [["corrections/fom/s0/r0"]]

    refused(forge(ric, manifest=change), "twice")


def test_a_surface_grid_of_the_wrong_size_is_refused_before_building(ric):
    def change(m):
        m["corrections"]["fom"]["surfaces"] = [["corrections/fom/s0/r0"]] * 1000

    refused(forge(ric, manifest=change), "must list 1 step Machs x 1 regions")


@pytest.mark.parametrize("meta", [{"dtype": "|O", "shape": [1], "sha256": "0" * 64},
                                  {"dtype": "<f1", "shape": [1], "sha256": "0" * 64},
                                  {"dtype": "<b8", "shape": [1], "sha256": "0" * 64},
                                  {"dtype": "<f8", "shape": [-1], "sha256": "0" * 64},
                                  {"dtype": "<f8", "shape": [True], "sha256": "0" * 64},
                                  {"dtype": "<f8", "shape": [1] * 20, "sha256": "0" * 64},
                                  {"dtype": "<f8", "shape": [1], "sha256": "not-hex"},
                                  {"dtype": "<f8", "shape": [2 ** 40], "sha256": "0" * 64}])
def test_malformed_array_entries_in_the_manifest_are_refused(ric, meta):
    refused(forge(ric, manifest=lambda m: m["arrays"].update(delta=meta)), "delta|more than")


def test_kriging_shapes_that_would_need_a_huge_workspace_are_refused_before_unpacking(ric):
    rng = np.random.default_rng(0)
    k = 600  # x_train (k, k) and theta (k, k): 3 MB each, but (d, p, n) weights of k**3 * 8 bytes = 1.7 GB
    data = forge(ric, {"corrections/fom/s0/r0/x_train": rng.random((k, k)),
                       "corrections/fom/s0/r0/theta": rng.random((k, k))})
    refused(data, "working arrays")


# -- sizes: caps, bombs, lying headers -------------------------------------------------------------------
def raw_zip(members: list[dict]) -> bytes:
    """A ZIP archive written byte by byte, so its directory can say anything. Each member: name, data (the
    stored or deflated stream), and optionally method (8), crc, size (what the directory declares), flags."""
    out = bytearray()
    central = bytearray()
    for m in members:
        name = m["name"].encode()
        method, flags = m.get("method", 8), m.get("flags", 0)
        crc, size, packed = m["crc"], m["size"], m["data"]
        offset = m.get("offset", len(out))
        out += struct.pack("<4s2B4HL2L2H", b"PK\x03\x04", 20, 0, flags, method, 0, 33, crc, len(packed), size,
                           len(name), 0) + name + packed
        central += struct.pack("<4s4B4HL2L5H2L", b"PK\x01\x02", 20, 3, 20, 0, flags, method, 0, 33, crc,
                               len(packed), size, len(name), 0, 0, 0, 0, 0o644 << 16, offset) + name
    start = len(out)
    out += central + struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, len(members), len(members), len(central), start, 0)
    return bytes(out)


def deflated(raw: bytes) -> bytes:
    c = zlib.compressobj(6, zlib.DEFLATED, -15)
    return c.compress(raw) + c.flush()


def members_of(data: bytes) -> list[dict]:
    zf = zipfile.ZipFile(io.BytesIO(data))
    return [{"name": i.filename, "data": deflated(zf.read(i.filename)), "crc": i.CRC, "size": i.file_size}
            for i in zf.infolist()]


_MIB_ZEROS = bytes(1 << 20)


def zero_stream(prefix: bytes, mib: int) -> tuple[bytes, int]:
    """A raw deflate stream of ``prefix`` then ``mib`` MiB of zeros (about 1 kB per MiB) and the CRC of all of it."""
    c = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = c.compress(prefix) + c.flush(zlib.Z_FULL_FLUSH)
    block = c.compress(_MIB_ZEROS) + c.flush(zlib.Z_FULL_FLUSH)  # self-contained after a full flush
    crc = zlib.crc32(prefix)
    for _ in range(mib):
        crc = zlib.crc32(_MIB_ZEROS, crc)
    return head + block * mib + c.flush(), crc


def bomb(data: bytes, mib: int, *, honest: bool = True, entry: str = "arrays/delta.npy") -> bytes:
    """``data`` with ``entry`` replaced by its own bytes then ``mib`` MiB of zeros, deflated; its directory says the
    true size (``honest``) or the size and CRC of the original entry only (a lying header)."""
    members = members_of(data)
    for m in members:
        if m["name"] == entry:
            orig = zipfile.ZipFile(io.BytesIO(data)).read(entry)
            m["data"], crc = zero_stream(orig, mib)
            m["crc"], m["size"] = (crc, len(orig) + (mib << 20)) if honest else (zlib.crc32(orig), len(orig))
    return raw_zip(members)


def run_child(args: list[str]) -> subprocess.CompletedProcess:
    """``aerorom <args>`` in a child process with at most AS_LIMIT bytes of address space."""
    def limit():
        resource.setrlimit(resource.RLIMIT_AS, (AS_LIMIT, AS_LIMIT))

    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-m", "aerorom_service.cli", *args], capture_output=True, text=True,
                          timeout=CHILD_TIMEOUT, preexec_fn=limit, env=env)


def assert_refused_by_cli(path, match: str) -> str:
    r = run_child(["info", str(path)])
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    assert len(lines) == 1 and r.stdout == "", r.stderr[-2000:]
    assert str(path) in lines[0] and re.search(match, lines[0]), lines[0]
    assert "MemoryError" not in r.stderr
    return lines[0]


def test_raw_zip_writes_loadable_files(ric):
    assert rom_from_bytes(raw_zip(members_of(ric)), "raw.arom").content_hash == rom_from_bytes(ric).content_hash


@pytest.mark.parametrize("mib", [1024, 512])
def test_a_zip_bomb_honestly_declaring_its_size_is_refused_before_unpacking(ric, tmp_path, mib):
    path = tmp_path / f"bomb{mib}.arom"
    path.write_bytes(bomb(ric, mib))
    assert path.stat().st_size < 2 << 20  # about 1 kB per MiB
    assert_refused_by_cli(path, "unpacks to more than")
    refused(path.read_bytes(), "unpacks to more than")


def test_a_bomb_entry_under_the_total_cap_is_refused_by_its_ratio(ric, tmp_path):
    path = tmp_path / "ratio.arom"
    path.write_bytes(bomb(ric, 300))
    assert_refused_by_cli(path, "ratio above")


def bomb_small(data: bytes) -> bytes:
    """delta.npy followed by 512 kB of zeros: under the ratio's threshold, but far more than '<f8[1]' needs."""
    members = members_of(data)
    for m in members:
        if m["name"] == "arrays/delta.npy":
            raw = zipfile.ZipFile(io.BytesIO(data)).read(m["name"]) + bytes(512 << 10)
            m.update(data=deflated(raw), crc=zlib.crc32(raw), size=len(raw))
    return raw_zip(members)


def test_an_entry_larger_than_its_manifest_entry_is_refused_before_unpacking(ric):
    refused(bomb_small(ric), "larger than its manifest entry")


def test_an_entry_whose_header_lies_about_its_size_is_refused_reading_one_byte_more(ric, tmp_path):
    path = tmp_path / "liar.arom"
    path.write_bytes(bomb(ric, 1024, honest=False))  # declares delta's 136 bytes and CRC; holds 1 GiB more
    assert_refused_by_cli(path, "holds more than its declared")
    refused(path.read_bytes(), "holds more than its declared")


def test_the_manifest_with_a_lying_header_is_refused(ric):
    refused(bomb(ric, 64, honest=False, entry="manifest.json"), "holds more than its declared")


def test_an_entry_declaring_more_than_it_holds_is_refused(ric):
    members = members_of(ric)
    for m in members:
        if m["name"] == "arrays/delta.npy":
            m["size"] += 8
    refused(raw_zip(members), "compressed stream is cut short|ends after")


def test_a_file_above_the_size_cap_is_refused_before_reading(tmp_path):
    path = tmp_path / "huge.arom"
    with open(path, "wb") as f:
        f.truncate(romfile.MAX_FILE_BYTES + 1)  # sparse: no disk, no memory
    with pytest.raises(RomError, match="more than the cap") as e:
        load_rom(path)
    assert "\n" not in str(e.value)
    assert_refused_by_cli(path, "more than the cap")


def test_the_caps_are_module_constants_a_deployment_can_change(ric, monkeypatch):
    monkeypatch.setattr(romfile, "MAX_FILE_BYTES", len(ric) - 1)
    refused(ric, "more than the cap")
    monkeypatch.setattr(romfile, "MAX_FILE_BYTES", 256 << 20)
    monkeypatch.setattr(romfile, "MAX_TOTAL_BYTES", 10_000)
    refused(ric, "unpacks to more than")


def test_a_not_regular_file_is_refused(tmp_path):
    with pytest.raises(RomError, match="not a regular file"):
        load_rom(tmp_path)


@pytest.mark.parametrize("change,match", [
    (lambda ms: ms.append(dict(ms[-1])), "appears twice"),
    (lambda ms: ms[1].update(flags=1), "encrypted"),
    (lambda ms: ms[1].update(method=12), "compression method"),
    (lambda ms: ms[1].update(method=0, data=ms[1]["data"] + b"x"), "stored but declares"),
    (lambda ms: ms[1].update(crc=ms[1]["crc"] ^ 1), "CRC"),
    (lambda ms: ms[2].update(offset=0), "names another entry|overlap"),
])
def test_zip_directories_that_lie_are_refused(ric, change, match):
    members = members_of(ric)
    change(members)
    refused(raw_zip(members), match)


def test_the_writer_stores_what_the_loader_would_take_for_a_bomb(riccati, monkeypatch):
    """A legitimate, very compressible array larger than RATIO_FREE_BYTES is stored, so the file still loads."""
    import dataclasses

    rom = riccati[0]
    monkeypatch.setattr(romfile, "RATIO_FREE_BYTES", 1000)
    monkeypatch.setattr(romfile, "MAX_RATIO", 1.2)  # step_plus deflates 1.4:1
    data = rom_bytes(rom)
    stored = [i.filename for i in zipfile.ZipFile(io.BytesIO(data)).infolist() if i.compress_type == zipfile.ZIP_STORED]
    assert "arrays/step_plus.npy" in stored and "arrays/box_lo.npy" not in stored
    assert rom_from_bytes(data).content_hash == rom.content_hash
    assert dataclasses.replace(rom).content_hash == rom.content_hash


def test_a_zip_directory_of_millions_of_tiny_entries_is_refused_unparsed(tmp_path):
    """zipfile makes an object per directory entry: 400k entries would be ~200 MB before any check of ours."""
    n = 400_000
    names = [f"e{k}".encode() for k in range(n)]
    local = b"".join(struct.pack("<4s2B4HL2L2H", b"PK\x03\x04", 20, 0, 0, 0, 0, 33, 0, 0, 0, len(nm), 0) + nm
                     for nm in names)
    offsets, at = [], 0
    for nm in names:
        offsets.append(at)
        at += 30 + len(nm)
    central = b"".join(struct.pack("<4s4B4HL2L5H2L", b"PK\x01\x02", 20, 3, 20, 0, 0, 0, 0, 33, 0, 0, 0, len(nm),
                                   0, 0, 0, 0, 0, off) + nm for nm, off in zip(names, offsets))
    eocd = struct.pack("<4s4H2LH", b"PK\x05\x06", 0, 0, 0xFFFF, 0xFFFF, len(central), len(local), 0)
    path = tmp_path / "directory-bomb.arom"
    path.write_bytes(local + central + eocd)
    refused(path.read_bytes(), "ZIP directory is")
    assert_refused_by_cli(path, "ZIP directory is")


@pytest.mark.parametrize("how", ["nan-edges", "dt"])
def test_aerorom_info_on_a_bad_rom_exits_2_with_one_line(hyp, tmp_path, how):
    data = (forge(hyp, {"corrections/fom/region_edges": np.array([5.0, np.nan])}) if how == "nan-edges"
            else forge(hyp, manifest=lambda m: m.update(dt=1e308)))
    path = tmp_path / f"{how}.arom"
    path.write_bytes(data)
    assert_refused_by_cli(path, "region edges" if how == "nan-edges" else "'dt'")
