"""The ROM file: versioned, checksummed, deterministic, code-free; clear errors on bad files."""

from __future__ import annotations

import io
import json
import zipfile

import numpy as np
import pytest

from aerorom_service.rom.file import FORMAT_VERSION, load_rom, rom_bytes, rom_from_bytes, save_rom
from aerorom_service.rom.model import RomError


def rewrite(data: bytes, edit) -> bytes:
    """Re-zip ``data`` after ``edit(name, bytes) -> bytes | None`` (None drops the entry)."""
    src = zipfile.ZipFile(io.BytesIO(data))
    out = io.BytesIO()
    with zipfile.ZipFile(out, "w") as dst:
        for info in src.infolist():
            new = edit(info.filename, src.read(info.filename))
            if new is not None:
                dst.writestr(info.filename, new)
    return out.getvalue()


def edit_manifest(data: bytes, change) -> bytes:
    def edit(name, raw):
        if name == "manifest.json":
            m = json.loads(raw)
            change(m)
            return json.dumps(m).encode()
        return raw

    return rewrite(data, edit)


def test_save_load_round_trip_and_deterministic_bytes(riccati, tmp_path):
    rom, _ = riccati
    path = tmp_path / "r.arom"
    h = save_rom(rom, path)
    assert h == rom.content_hash and h.startswith("sha256:")
    assert path.read_bytes() == rom_bytes(rom)
    loaded = load_rom(path)
    assert loaded.content_hash == rom.content_hash
    for name in ("step_plus", "step_minus", "q0_values", "delta", "box_lo"):
        assert getattr(loaded, name).tobytes() == getattr(rom, name).tobytes()
    assert loaded.provenance["fom"] if "fom" in loaded.provenance else loaded.provenance["campaign"]["fom"]


def test_manifest_is_json_and_names_the_format(riccati):
    rom, _ = riccati
    m = json.loads(zipfile.ZipFile(io.BytesIO(rom_bytes(rom))).read("manifest.json"))
    assert m["format"] == "aerorom-rom" and m["format_version"] == FORMAT_VERSION
    assert m["modes"] == ["x"] and m["outputs"] == ["y"] and m["dt"] == 0.01
    assert all(set(e) == {"dtype", "shape", "sha256"} for e in m["arrays"].values())


def test_manifest_validates_against_its_schema(hypersonic_small):
    jsonschema = pytest.importorskip("jsonschema")
    from tests.conftest import ROOT

    schema = json.loads((ROOT / "schemas" / "rom-manifest.schema.json").read_text())
    rom, _ = hypersonic_small
    m = json.loads(zipfile.ZipFile(io.BytesIO(rom_bytes(rom))).read("manifest.json"))
    jsonschema.validate(m, schema)


@pytest.mark.parametrize(
    "mangle,match",
    [
        (lambda d: b"", "empty file"),
        (lambda d: b"PK\x03\x04 not really", "not a ZIP"),
        (lambda d: d[: len(d) // 2], "truncated|not a ZIP|corrupt|missing"),
        (lambda d: rewrite(d, lambda n, r: None if n == "manifest.json" else r), "no manifest"),
        (lambda d: edit_manifest(d, lambda m: m.update(format="something-else")), "not an aerorom ROM"),
        (lambda d: edit_manifest(d, lambda m: m.update(format_version=99)), "version 99 is not supported"),
        (lambda d: edit_manifest(d, lambda m: m.pop("modes")), "'modes' is missing"),
        (lambda d: edit_manifest(d, lambda m: m.update(content_hash="sha256:00")), "content hash mismatch"),
        (lambda d: edit_manifest(d, lambda m: m.update(outputs=["y", "z"])), "shape|expected"),
        (lambda d: rewrite(d, lambda n, r: None if n == "arrays/delta.npy" else r), "missing"),
    ],
)
def test_bad_files_are_refused_with_a_clear_message(riccati, mangle, match):
    rom, _ = riccati
    with pytest.raises(RomError, match=match):
        rom_from_bytes(mangle(rom_bytes(rom)), source="bad.arom")


def test_flipped_array_byte_fails_its_checksum(riccati):
    rom, _ = riccati

    def flip(name, raw):
        if name == "arrays/step_plus.npy":
            raw = bytearray(raw)
            raw[-3] ^= 0x40
            return bytes(raw)
        return raw

    with pytest.raises(RomError, match="checksum"):
        rom_from_bytes(rewrite(rom_bytes(rom), flip))


def test_nan_filled_and_pickled_arrays_are_refused(riccati):
    rom, _ = riccati

    def nan(name, raw):
        if name == "arrays/q0_values.npy":
            buf = io.BytesIO()
            np.save(buf, np.full((1, 1), np.nan))
            return buf.getvalue()
        return raw

    def objects(name, raw):
        if name == "arrays/delta.npy":
            buf = io.BytesIO()
            np.save(buf, np.array([{"x": 1}], dtype=object), allow_pickle=True)
            return buf.getvalue()
        return raw

    with pytest.raises(RomError):
        rom_from_bytes(rewrite(rom_bytes(rom), nan))
    with pytest.raises(RomError, match="cannot be read|pickle|Object arrays"):
        rom_from_bytes(rewrite(rom_bytes(rom), objects))


def test_missing_file_gives_a_clear_error(tmp_path):
    with pytest.raises(RomError, match="cannot read ROM file"):
        load_rom(tmp_path / "nope.arom")
