"""The FMU tells its ranges: inputs' min/max are the ROM's sampled box, units where the FMU knows them,
and descriptions that say the out-of-box policy and what the importing machine needs (issue 20, item 4).

Every check reads modelDescription.xml from the built FMU's zip (ElementTree) and again through FMPy, an
independent importer; every FMU validates with FMPy's ``validate_fmu`` (the FMI 2.0 XML schema and its rules).
"""

from __future__ import annotations

import zipfile
from xml.etree import ElementTree

import pytest

pytest.importorskip("pythonfmu")
pytest.importorskip("fmpy")

from fmpy.model_description import read_model_description  # noqa: E402
from fmpy.validation import validate_fmu  # noqa: E402

from aerorom_service.fmi import FmuBuildError, build_fmu, spec_from_rom_file  # noqa: E402
from .helpers import fmu_cli  # noqa: E402

pytestmark = pytest.mark.slow
ENDPOINT = "tcp/127.0.0.1:7447"  # only the FMU's default: nothing is contacted here


def model_description(path) -> ElementTree.Element:
    with zipfile.ZipFile(path) as z:
        return ElementTree.fromstring(z.read("modelDescription.xml"))


def variables(root) -> dict[str, ElementTree.Element]:
    return {sv.get("name"): sv for sv in root.find("ModelVariables")}


@pytest.fixture(scope="module")
def built(served_rom_file, tmp_path_factory):
    """An FMU of the small hypersonic ROM with f_c outputs and a unit given for q1, built offline: (path, spec)."""
    spec = spec_from_rom_file(served_rom_file, endpoint=ENDPOINT, with_fc=True, units={"q1": "m"})
    return build_fmu(spec, tmp_path_factory.mktemp("fmu-ranges") / "AeroRom.fmu"), spec


def test_the_fmu_validates_with_fmpy(built):
    path, _ = built
    assert validate_fmu(str(path)) == []
    read_model_description(str(path), validate=True, validate_variable_names=True, validate_model_structure=True)


def test_every_input_declares_the_sampled_box_as_min_and_max_bit_for_bit(built, hypersonic_small):
    path, _ = built
    rom = hypersonic_small[0]
    sv = variables(model_description(path))
    for name, (lo, hi) in rom.box().items():
        real = sv[name].find("Real")
        assert sv[name].get("causality") == "input"
        assert float(real.get("min")) == lo and float(real.get("max")) == hi, name  # repr: the doubles themselves
        assert lo <= float(real.get("start")) <= hi, name
    md = read_model_description(str(path))  # FMPy reads the same
    by = {v.name: v for v in md.modelVariables}
    for name, (lo, hi) in rom.box().items():
        assert float(by[name].min) == lo and float(by[name].max) == hi, name
    # outputs and parameters get no box: the ROM bounds its inputs, not what it answers
    assert all(sv[n].find("Real").get("min") is None for n in rom.outputs)


def test_units_where_the_fmu_knows_them_and_their_definitions(built, hypersonic_small):
    path, _ = built
    rom = hypersonic_small[0]
    root = model_description(path)
    sv = variables(root)

    def unit(name):
        return sv[name][0].get("unit")

    assert sv["time"].get("causality") == "independent" and unit("time") == "s"
    assert unit("timeout") == "s"
    assert unit("mach") == "1"  # the Mach number
    for n in rom.outputs:  # cl, cd, cm, gaf1-3: aerodynamic coefficients
        assert unit(n) == "1" and unit(f"fc.{n}") == "1", n
    assert unit("q1") == "m"  # given at build time
    assert unit("q2") is None and unit("q3") is None  # a modal amplitude's scale is its mode shape's: unknown
    defs = root.find("UnitDefinitions")
    assert [c.tag for c in root][:3] == ["CoSimulation", "UnitDefinitions", "LogCategories"]  # the schema's order
    units = {u.get("name"): u for u in defs}
    assert set(units) == {"1", "s", "m"}
    assert units["s"].find("BaseUnit").attrib == {"s": "1"}
    assert units["m"].find("BaseUnit").attrib == {"m": "1"}
    assert units["1"].find("BaseUnit").attrib == {}  # dimensionless: every exponent 0
    md = read_model_description(str(path))
    assert {u.name for u in md.unitDefinitions} == {"1", "s", "m"}
    assert {v.name: v.unit for v in md.modelVariables}["cl"] == "1"


def test_integer_ranges(built):
    path, _ = built
    sv = variables(model_description(path))
    assert sv["blend"].find("Integer").attrib["min"] == "1" and sv["blend"].find("Integer").attrib["max"] == "2"
    assert sv["seq"].find("Integer").attrib["min"] == "0"
    mask = sv["out_of_box_mask"].find("Integer").attrib
    assert mask["min"] == "0" and mask["max"] == str(2 ** 4 - 1)  # mach, q1, q2, q3


def test_the_descriptions_say_the_out_of_box_policy_and_what_the_host_needs(built):
    path, spec = built
    root = model_description(path)
    text = root.get("description")
    for needed in ("eclipse-zenoh", "msgpack", "numpy", "aerorom-client", "pip install ./client",
                   "running 'aerorom serve'", ENDPOINT, "min/max", "out_of_box_mask"):
        assert needed in text, needed
    for policy in ("clamp: ", "extrapolate: ", "error: "):
        assert policy in text, policy
    assert "(default 'clamp')" in text
    sv = variables(root)
    for k, name in enumerate(spec["rom"]["conditions"] + spec["rom"]["modes"]):
        d = sv[name].get("description")
        lo, hi = spec["rom"]["box"][name]
        assert f"[{lo!r}, {hi!r}]" in d and "default 'clamp'" in d and "nearest point of the box" in d, d
        assert f"bit {k} of out_of_box_mask" in d, d
    d = sv["out_of_box"].get("description")
    assert all(p in d for p in ("clamp: ", "extrapolate: ", "error: "))


def test_the_cli_takes_units_and_says_the_ranges_and_the_policy(served_rom_file, tmp_path, capsys):
    out = tmp_path / "Err.fmu"
    assert fmu_cli(["fmu", "build", "--rom-file", str(served_rom_file), "--out-of-box", "error",
                    "--unit", "q2=deg", "--unit", "mach=", "-o", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "mach       min 5.0, max 9.0" in printed and "outside the box: out_of_box = 'error'" in printed
    assert validate_fmu(str(out)) == []
    root = model_description(out)
    sv = variables(root)
    assert sv["q2"][0].get("unit") == "deg" and sv["mach"][0].get("unit") is None  # given; removed
    deg = {u.get("name"): u for u in root.find("UnitDefinitions")}["deg"].find("BaseUnit")
    assert deg.get("rad") == "1" and abs(float(deg.get("factor")) - 0.017453292519943295) < 1e-18
    assert "(default 'error')" in root.get("description")
    assert "default 'error': the step is refused" in sv["q1"].get("description")
    for bad in (["--unit", "nope=m"], ["--unit", "q1"], ["--unit", "q1=a b"]):
        assert fmu_cli(["fmu", "build", "--rom-file", str(served_rom_file), *bad, "-o", str(tmp_path / "x.fmu")]) == 2
        assert "--unit" in capsys.readouterr().err


def test_a_bad_unit_or_box_is_refused_in_make_spec(served_rom_file):
    with pytest.raises(FmuBuildError, match="not a Real variable"):
        spec_from_rom_file(served_rom_file, endpoint=ENDPOINT, units={"fc.cl": "1"})  # no fc outputs without --with-fc
