"""ROM files from strangers: crafted files that pass the integrity checks, bombs, oversized entries, extra entries.

tests/test_rom_file.py covers the plain corruptions (empty, not a ZIP,
truncated, no manifest, other format or version, missing fields, bad hash,
flipped bytes, pickled arrays); tests/test_fuzz.py mangles files at random.
Here: files an attacker would craft on purpose, with consistent checksums
and content hash, so only the semantic checks can refuse them.
"""

from __future__ import annotations

import dataclasses
import io
import json
import os
import struct
import zipfile

import numpy as np
import pytest

from aerorom_service.rom.file import rom_bytes, rom_from_bytes
from aerorom_service.rom.model import RomError


@pytest.fixture(scope="module")
def good(riccati):
    return riccati[0]


def forged(rom, **arrays) -> bytes:
    """A file with consistent checksums and content hash, from a doctored ROM the normal writer would refuse.

    The writer validates too, so it is switched off while writing: exactly what
    a stranger's own writer would do. The loader must still refuse the file.
    """
    from aerorom_service.rom.model import ReducedOrderModel

    saved = ReducedOrderModel.validate
    ReducedOrderModel.validate = lambda self: None
    try:
        return rom_bytes(dataclasses.replace(rom, **arrays))
    finally:
        ReducedOrderModel.validate = saved


def rezip(data: bytes, edit=None, extra: dict | None = None) -> bytes:
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            raw = src.read(info.filename)
            if edit is not None:
                raw = edit(info.filename, raw)
            dst.writestr(info.filename, raw)
        for name, raw in (extra or {}).items():
            dst.writestr(name, raw)
    return out.getvalue()


@pytest.mark.parametrize("field", ["q0_values", "step_plus", "delta"])
def test_a_consistent_file_with_nan_arrays_is_refused(good, field):
    a = np.array(getattr(good, field), dtype=np.float64, copy=True)
    a.reshape(-1)[0] = np.nan
    with pytest.raises(RomError):
        rom_from_bytes(forged(good, **{field: a}), "nan.arom")


def test_a_consistent_file_with_mismatched_shapes_is_refused(good):
    with pytest.raises(RomError):
        rom_from_bytes(forged(good, step_plus=np.asarray(good.step_plus)[..., :-1]), "shapes.arom")


def test_a_consistent_file_with_an_inverted_box_is_refused(good):
    with pytest.raises(RomError):
        rom_from_bytes(forged(good, box_lo=np.asarray(good.box_hi) + 1.0), "box.arom")


def test_an_npy_header_declaring_a_huge_shape_is_a_rom_error(good):
    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f8", "fortran_order": False, "shape": (2 ** 40,)})
    data = rezip(rom_bytes(good), lambda n, r: hdr.getvalue() + b"\x00" * 64 if n == "arrays/delta.npy" else r)
    with pytest.raises(RomError, match="header declares"):
        rom_from_bytes(data, "npy-bomb.arom")


def test_the_service_refuses_an_npy_bomb_with_a_rom_error(good, tmp_path):
    from aerorom_service.serve.registry import Registry

    hdr = io.BytesIO()
    np.lib.format.write_array_header_1_0(hdr, {"descr": "<f8", "fortran_order": False, "shape": (2 ** 40,)})
    path = tmp_path / "bomb.arom"
    path.write_bytes(rezip(rom_bytes(good), lambda n, r: hdr.getvalue() + b"\x00" * 64 if n == "arrays/delta.npy" else r))
    with pytest.raises(RomError, match="bomb.arom"):
        Registry.load([str(path)])


def _patch_central_sizes(data: bytes, size: int) -> bytes:
    """Set every central-directory entry's uncompressed size to ``size`` (a ZIP bomb's declaration)."""
    raw = bytearray(data)
    at = raw.find(b"PK\x01\x02")
    while at != -1:
        struct.pack_into("<I", raw, at + 24, size)
        at = raw.find(b"PK\x01\x02", at + 4)
    return bytes(raw)


def test_a_zip_bomb_declaring_more_than_the_limit_is_refused_before_unpacking(good):
    data = _patch_central_sizes(rom_bytes(good), 0xFFFFFFFF)
    with pytest.raises(RomError, match="unpacks to more than"):
        rom_from_bytes(data, "bomb.arom")


def test_an_oversized_manifest_is_refused(good):
    big = b"{" + b" " * (64 << 20) + b"}"
    data = rezip(rom_bytes(good), lambda n, r: big if n == "manifest.json" else r)
    with pytest.raises(RomError, match="larger than"):
        rom_from_bytes(data, "big-manifest.arom")


def test_too_many_entries_are_refused():
    from aerorom_service.rom.file import MAX_ENTRIES

    out = io.BytesIO()
    with zipfile.ZipFile(out, "w", zipfile.ZIP_STORED) as zf:
        zf.writestr("manifest.json", "{}")
        for k in range(MAX_ENTRIES):
            zf.writestr(f"e{k}", b"")
    with pytest.raises(RomError, match="too many entries"):
        rom_from_bytes(out.getvalue(), "many.arom")


def test_extra_entries_with_code_or_path_tricks_are_never_run_or_written(good, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    payload = b"import os; open('PWNED', 'w').write('x')\n"
    extra = {"../../PWNED.py": payload, "/tmp/aerorom-PWNED.py": payload, "__init__.py": payload,
             "arrays/evil.npy": b"\x93NUMPY\x01\x00v\x00{'descr': '|O', 'fortran_order': False, 'shape': (1,), }" + b" " * 50}
    data = rezip(rom_bytes(good), extra=extra)
    try:
        rom = rom_from_bytes(data, "extra.arom")  # extra entries are not in the manifest: ignored, never opened
        assert rom.content_hash == good.content_hash
    except RomError:
        pass  # refusing them is fine too
    assert sorted(os.listdir(tmp_path)) == []
    assert not os.path.exists("/tmp/aerorom-PWNED.py")


def test_a_manifest_listing_an_object_dtype_is_refused(good):
    def edit(name, raw):
        if name == "manifest.json":
            m = json.loads(raw)
            m["arrays"]["delta"]["dtype"] = "|O"
            return json.dumps(m).encode()
        return raw

    with pytest.raises(RomError):
        rom_from_bytes(rezip(rom_bytes(good), edit), "object.arom")


def test_a_manifest_with_hostile_names_is_refused_or_loads_them_as_plain_strings(good):
    def edit(name, raw):
        if name == "manifest.json":
            m = json.loads(raw)
            m["name"] = "__import__('os').system('touch PWNED')"
            return json.dumps(m).encode()
        return raw

    with pytest.raises(RomError, match="content hash mismatch"):  # the name is part of the content hash
        rom_from_bytes(rezip(rom_bytes(good), edit), "names.arom")
