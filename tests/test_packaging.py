"""Installability: the two wheels build offline and work installed, away from the checkout.

Both distributions (``aerorom-client`` from ``client/``, ``aerorom`` from the
root) are built from a copy of the checkout with ``pip wheel --no-deps
--no-build-isolation --no-index`` (the venv's setuptools, nothing fetched).
Then:

* a fresh venv holds both wheels (``--no-deps``); its third-party packages
  come from this venv's site-packages through a ``.pth`` line, which does not
  run this venv's editable finders, so ``aerorom_service`` and
  ``aerorom_client`` resolve inside the new venv (asserted). From there, with
  ``cwd`` a temporary folder, ``aerorom serve --record`` serves a ROM, the
  installed client drives it, SIGTERM stops it and ``aerorom replay --verify``
  checks the log: the schemas and defaults come from the wheel;
* a client-only venv holds the client wheel and sees only zenoh, msgpack and
  numpy (symlinks to just those packages): it drives the shared service and
  gets the same bits as the checkout's client.

Every Zenoh link is on 127.0.0.1 with scouting off (the client's and the
service's own configurations); every subprocess is bounded by a timeout.
"""

from __future__ import annotations

import ast
import email
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from importlib import metadata
from pathlib import Path

import pytest


from tools.service_process import COLD_START_TIMEOUT

from .service_helpers import ROOT, ServiceProcess

pytestmark = pytest.mark.slow

VERSION = "0.1.0"
CLIENT_DEPS = {"eclipse-zenoh", "msgpack", "numpy"}
#: import names of the client's third-party dependencies (CLIENT_DEPS)
CLIENT_IMPORTS = {"zenoh", "msgpack", "numpy"}
MAIN_SITE = Path(sysconfig.get_paths()["purelib"])


def run(cmd: list, timeout: float = 120, **kw) -> subprocess.CompletedProcess:
    """``cmd`` to completion (bounded); AssertionError with its output unless it exits 0."""
    p = subprocess.run([str(c) for c in cmd], capture_output=True, text=True, timeout=timeout, **kw)
    assert p.returncode == 0, f"{cmd} exited {p.returncode}\n{p.stdout}\n{p.stderr}"
    return p


def clean_env() -> dict:
    """This process's environment without anything that would put other code on a child's sys.path."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME", "PYTHONSTARTUP")}
    env.update(PYTHONNOUSERSITE="1", PYTHONUNBUFFERED="1", PYTHONDONTWRITEBYTECODE="1")
    return env


# -- the wheels --------------------------------------------------------------------------------
def _copy_ignore(folder: str, names: list[str]) -> set[str]:
    skip = {n for n in names if n == "__pycache__" or n.endswith((".egg-info", ".pyc"))}
    if Path(folder).name == "client" and Path(folder).parent == ROOT:
        skip |= {"build", "dist"} & set(names)  # an in-tree build's leftovers would end up in the wheel
    return skip


@pytest.fixture(scope="module")
def wheels(tmp_path_factory) -> dict[str, Path]:
    """``{"service": wheel, "client": wheel}``, built from a copy of the checkout (symlinks kept as symlinks)."""
    have = metadata.version("setuptools")
    assert int(have.split(".")[0]) >= 77, f"setuptools {have} in this venv is older than 77 (run make env)"
    tmp = tmp_path_factory.mktemp("packaging")
    src, dist = tmp / "src", tmp / "dist"
    src.mkdir()
    for name in ("pyproject.toml", "README.md", "LICENSE"):
        shutil.copy2(ROOT / name, src / name)
    for name in ("schemas", "service", "client"):
        shutil.copytree(ROOT / name, src / name, symlinks=True, ignore=_copy_ignore)
    # the one source of the schemas and the license: links in the checkout, copies only in the wheels
    assert (src / "service" / "schemas").is_symlink() and (src / "client" / "LICENSE").is_symlink()
    run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--no-index", "-q",
         "-w", dist, "./client", "."], timeout=300, cwd=src, env=clean_env())
    found = {w.name.split("-")[0]: w for w in dist.glob("*.whl")}
    assert set(found) == {"aerorom", "aerorom_client"}, sorted(dist.iterdir())
    return {"service": found["aerorom"], "client": found["aerorom_client"]}


def wheel_metadata(whl: Path) -> tuple[list[str], email.message.Message, zipfile.ZipFile]:
    z = zipfile.ZipFile(whl)
    names = z.namelist()
    meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
    return names, email.message_from_bytes(z.read(meta)), z


def requirement_name(req: str) -> str:
    name = req.split(";")[0]
    for sep in "<>=!~[ (":
        name = name.split(sep)[0]
    return name.strip().lower()


def test_the_service_wheel_holds_its_data_and_depends_on_the_client(wheels):
    names, meta, z = wheel_metadata(wheels["service"])
    schemas = sorted(p.name for p in (ROOT / "schemas").glob("*.json"))
    assert schemas, "no schemas in the checkout"
    assert sorted(n.split("/")[-1] for n in names if n.startswith("aerorom_service/schemas/")) == schemas
    for name in schemas:  # copies of the one source, byte for byte
        assert z.read(f"aerorom_service/schemas/{name}") == (ROOT / "schemas" / name).read_bytes()
    assert "aerorom_service/defaults/hypersonic_halfdiamond.toml" in names
    assert "aerorom_service/py.typed" in names
    assert not [n for n in names if n.startswith("aerorom_client")]  # the client is its own distribution
    assert meta["Name"] == "aerorom" and meta["Version"] == VERSION
    assert meta["License-Expression"] == "Apache-2.0"
    assert f"aerorom-client=={VERSION}" in meta.get_all("Requires-Dist")
    lic = [n for n in names if n.endswith(".dist-info/licenses/LICENSE")]
    assert len(lic) == 1 and z.read(lic[0]) == (ROOT / "LICENSE").read_bytes()


def test_the_client_wheel_is_the_client_package_and_three_dependencies(wheels):
    names, meta, z = wheel_metadata(wheels["client"])
    assert {n.split("/")[0] for n in names} == {"aerorom_client", f"aerorom_client-{VERSION}.dist-info"}
    assert sorted(n for n in names if n.startswith("aerorom_client/")) == sorted(
        f"aerorom_client/{p.name}" for p in (ROOT / "client").glob("*.py"))
    assert meta["Name"] == "aerorom-client" and meta["Version"] == VERSION
    assert meta["License-Expression"] == "Apache-2.0"
    reqs = [r for r in meta.get_all("Requires-Dist") if "extra ==" not in r]
    assert {requirement_name(r) for r in reqs} == CLIENT_DEPS
    lic = [n for n in names if n.endswith(".dist-info/licenses/LICENSE")]
    assert len(lic) == 1 and z.read(lic[0]) == (ROOT / "LICENSE").read_bytes()


def test_the_license_is_apache_2():
    text = (ROOT / "LICENSE").read_text()
    assert text.lstrip().startswith("Apache License") and "Version 2.0, January 2004" in text
    assert "END OF TERMS AND CONDITIONS" in text
    assert (ROOT / "client" / "LICENSE").read_bytes() == (ROOT / "LICENSE").read_bytes()


def test_the_client_imports_only_zenoh_msgpack_numpy_and_the_standard_library():
    seen = set()
    for path in sorted((ROOT / "client").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if isinstance(node, ast.Import):
                seen |= {a.name.split(".")[0] for a in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                seen.add(node.module.split(".")[0])
    other = seen - set(sys.stdlib_module_names) - CLIENT_IMPORTS - {"aerorom_client"}
    assert not other, f"the client imports {sorted(other)}"


# -- venvs made of the wheels ------------------------------------------------------------------
def make_venv(path: Path, wheel_files: list[Path], visible: list[Path]) -> Path:
    """A venv at ``path`` with ``wheel_files`` installed (no dependencies) and ``visible`` folders on its
    sys.path (a ``.pth`` line each: a plain path entry, whose own .pth files are not run). Its python."""
    run([sys.executable, "-m", "venv", "--without-pip", path], timeout=120)
    py = path / "bin" / "python"
    run([sys.executable, "-m", "pip", "--python", py, "install", "--no-deps", "--no-index", "-q", *wheel_files],
        timeout=180, env=clean_env())
    site = Path(run([py, "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                    timeout=60, cwd=path, env=clean_env()).stdout.strip())
    (site / "_aerorom_test_deps.pth").write_text("".join(f"{p}\n" for p in visible))
    return py


WHERE = """
import importlib.util, json, sys
out = {"prefix": sys.prefix}
for name in sys.argv[1:]:
    spec = importlib.util.find_spec(name)
    out[name] = spec.origin if spec else None
print(json.dumps(out))
"""


def module_files(py: Path, cwd: Path, *names: str) -> dict:
    return json.loads(run([py, "-c", WHERE, *names], timeout=60, cwd=cwd, env=clean_env()).stdout)


DRIVE = """
import json, sys
import numpy as np
import aerorom_client
from aerorom_client import connect
from aerorom_client import aio  # noqa: F401  the asyncio client imports too
endpoint, prefix, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
out = {"client": aerorom_client.__file__, "steps": []}
with connect(endpoint, prefix=prefix, timeout=30) as service:
    roms = service.catalog()
    out["roms"] = [r["id"] for r in roms]
    with service.open(roms[0]["id"]) as session:
        for k in range(n):
            r = session.step(t=k * 1e-5, q=[10.0 * np.sin(k / 5.0), 2.0, -3.0], mach=7.0)
            out["steps"].append({"seq": r.seq, "outputs": {o: float(v) for o, v in r.outputs.items()}})
print(json.dumps(out))
"""
STEPS = 25


def drive(py: Path, cwd: Path, ep: str, prefix: str = "aerorom") -> dict:
    """The client of ``py`` steps the first ROM of the service at ``ep`` STEPS times; what it got."""
    return json.loads(run([py, "-c", DRIVE, ep, prefix, STEPS], timeout=120, cwd=cwd, env=clean_env()).stdout)


def inside(path: str | None, venv: Path) -> bool:
    return path is not None and Path(path).resolve().is_relative_to(venv.resolve())


def test_installed_wheels_serve_record_and_replay_away_from_the_checkout(wheels, served_rom_file, tmp_path):
    venv = tmp_path / "venv"
    py = make_venv(venv, [wheels["service"], wheels["client"]], [MAIN_SITE])
    work = tmp_path / "work"
    work.mkdir()
    where = module_files(py, work, "aerorom_service", "aerorom_client", "aerorom_service.telemetry.channels")
    assert Path(where["prefix"]).resolve() == venv.resolve()
    for name in ("aerorom_service", "aerorom_client", "aerorom_service.telemetry.channels"):
        assert inside(where[name], venv), (name, where[name])  # not the checkout's (editable) copy
    # the schemas and the default config are files of the install, read through the package
    check = ("from importlib import resources; from aerorom_service.telemetry import channels as C; "
             "from aerorom_service.defaults import DEFAULT_CONFIG; d = resources.files('aerorom_service') / 'schemas'; "
             "print(d, d.is_dir() and not __import__('pathlib').Path(str(d)).is_symlink(), DEFAULT_CONFIG.is_file(), "
             "all(C.load_schema(k) for k in C.KINDS))")
    out = run([py, "-c", check], timeout=60, cwd=work, env=clean_env()).stdout.split()
    assert inside(out[0], venv) and out[1:] == ["True", "True", "True"], out

    aerorom = venv / "bin" / "aerorom"
    rom = work / "hypersonic_small.arom"
    shutil.copyfile(served_rom_file, rom)
    proc = ServiceProcess([rom], extra=["--record", str(work / "logs")], command=[str(aerorom), "serve"], cwd=work,
                          start_timeout=COLD_START_TIMEOUT,  # a fresh install compiles the step kernel first
                          env=clean_env())  # the installed entry point, away from the checkout
    try:
        got = drive(py, work, proc.endpoint)
    finally:
        code = proc.stop()  # SIGTERM
    assert code == 0, proc.log()
    assert inside(got["client"], venv)
    assert [s["seq"] for s in got["steps"]] == list(range(1, STEPS + 1))
    assert f"recorded {STEPS} step(s)" in "".join(proc.out.lines), proc.out.lines
    logs = sorted((work / "logs").glob("*.mcap"))
    assert len(logs) == 1, logs
    from mcap.reader import make_reader

    with open(logs[0], "rb") as f:  # the README's plain --record: json in the named layout, what Foxglove reads
        channels = make_reader(f).get_summary().channels.values()
    session_channels = [c for c in channels if c.topic.startswith("/rom/")]
    assert session_channels and all(c.message_encoding == "json" for c in channels)
    assert any(c.topic.endswith("/s1/outputs") for c in session_channels)
    p = run([aerorom, "replay", logs[0], "--verify"], timeout=120, cwd=work, env=clean_env())
    assert p.returncode == 0


def client_only_site(tmp_path: Path) -> Path:
    """A folder of symlinks to just zenoh, msgpack and numpy (packages, their dist-info, numpy's libraries)."""
    site = tmp_path / "client-deps"
    site.mkdir()
    for entry in MAIN_SITE.iterdir():
        name = entry.name
        if name in ("zenoh", "msgpack", "numpy", "numpy.libs") or (
                name.endswith(".dist-info") and name.startswith(("eclipse_zenoh-", "msgpack-", "numpy-"))):
            (site / name).symlink_to(entry)
    assert {p.name for p in site.iterdir()} >= {"zenoh", "msgpack", "numpy"}
    return site


def test_the_client_wheel_alone_drives_a_service(wheels, served, tmp_path):
    venv = tmp_path / "client-venv"
    py = make_venv(venv, [wheels["client"]], [client_only_site(tmp_path)])
    work = tmp_path / "work"
    work.mkdir()
    where = module_files(py, work, "aerorom_client", "aerorom_service", "scipy", "jsonschema", "smt", "mcap",
                         "rerun", "zenoh", "msgpack", "numpy")
    assert inside(where["aerorom_client"], venv), where
    assert all(where[n] is None for n in ("aerorom_service", "scipy", "jsonschema", "smt", "mcap", "rerun")), where
    assert all(where[n] is not None for n in CLIENT_IMPORTS), where
    got = drive(py, work, served.endpoint, served.prefix)
    assert inside(got["client"], venv)
    assert [s["seq"] for s in got["steps"]] == list(range(1, STEPS + 1))
    # the checkout's client, driving the same service the same way, gets the same bits
    ref = json.loads(run([sys.executable, "-c", DRIVE, served.endpoint, served.prefix, STEPS], timeout=120,
                         cwd=work, env=clean_env()).stdout)
    assert got["roms"] == ref["roms"] and got["steps"] == ref["steps"]
