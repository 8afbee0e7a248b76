"""examples/plain_zenoh_client.py: the protocol spoken with zenoh and msgpack alone (issue 20, item 6).

The example runs as a child process against a served ROM on loopback; every output it prints by name
must equal, bit for bit, an in-process ``Simulation`` of the ROM file fed the inputs it printed (floats are
printed with ``repr``, which round-trips). Its source imports nothing but the standard library, zenoh and
msgpack, and stays under 60 lines.
"""

from __future__ import annotations

import ast
import subprocess
import sys

import pytest

from aerorom_service.online.evaluator import Simulation
from aerorom_service.rom.file import load_rom

from .helpers import float_bits
from .service_helpers import PY, ROOT

pytestmark = pytest.mark.slow
EXAMPLE = ROOT / "examples" / "plain_zenoh_client.py"
RUN_BOUND = 90.0  # seconds: far beyond a run; only a hang reaches it


def pairs(fields: list[str]) -> dict[str, str]:
    return dict(f.split("=", 1) for f in fields)


def run_example(*argv: str) -> subprocess.CompletedProcess:
    return subprocess.run([PY, str(EXAMPLE), *argv], capture_output=True, text=True, timeout=RUN_BOUND, cwd=ROOT)


def test_the_example_prints_outputs_by_name_equal_to_the_simulation_bit_for_bit(own_service, served_rom_file):
    rom = load_rom(served_rom_file)
    n_steps = 12
    p = run_example(own_service.endpoint, "--steps", str(n_steps), "--prefix", own_service.prefix)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].startswith("session ") and f"at instance {own_service.instance}" in lines[0]
    assert lines[-1].endswith(f"after {n_steps} steps")
    ins = [ln.split() for ln in lines if " in " in ln and ln.startswith("step ")]
    outs = [ln.split() for ln in lines if " out " in ln and ln.startswith("step ")]
    assert len(ins) == len(outs) == n_steps
    sim = Simulation(rom)  # the service's defaults: corrected, blend 1, clamp
    for k, (i, o) in enumerate(zip(ins, outs)):
        assert i[1] == o[1] == str(k + 1)  # seq 1, 2, ... echoed
        assert float(i[2].split("=", 1)[1]) == k * rom.dt  # t echoed
        given = {n: float(v) for n, v in pairs(i[4:]).items()}
        assert list(given) == list(rom.conditions + rom.modes)
        ref = sim.step([given[n] for n in rom.conditions], [given[n] for n in rom.modes])
        got = pairs(o[3:])
        assert int(got.pop("out_of_box")) == ref.out_of_box
        assert list(got) == list(rom.outputs)  # every output, by its name
        for name, value in zip(rom.outputs, ref.outputs.tolist()):
            assert float_bits(float(got[name])) == float_bits(value), (k + 1, name, got[name], value)


def test_the_example_picks_a_rom_by_name_and_closes_its_session(own_service, served_rom_file):
    rom = load_rom(served_rom_file)
    p = run_example(own_service.endpoint, "--steps", "2", "--rom", rom.name)
    assert p.returncode == 0, p.stderr
    assert f"on {rom.name} " in p.stdout and "after 2 steps" in p.stdout


def test_the_example_imports_only_the_standard_library_zenoh_and_msgpack():
    source = EXAMPLE.read_text(encoding="utf-8")
    assert len(source.splitlines()) < 60
    tree = ast.parse(source)
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0, "no relative imports"
            imported.add(node.module.split(".")[0])
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
            assert node.func.id not in ("__import__", "exec", "eval"), "no hidden imports"
    assert {"zenoh", "msgpack"} <= imported
    others = imported - {"zenoh", "msgpack"}
    assert others <= set(sys.stdlib_module_names), others - set(sys.stdlib_module_names)
    assert not any(m.startswith("aerorom") or m in ("numpy", "pickle") for m in imported)
    # peer mode, no scouting: it reaches only the endpoint it is given
    assert '"mode": "peer"' in source and '"scouting/multicast/enabled": False' in source
