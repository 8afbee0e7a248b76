"""Build an FMI 2.0 co-simulation FMU (pythonfmu) that drives one served ROM.

:func:`spec_from_catalog` (a running service) or :func:`spec_from_rom_file`
(a ``.arom`` file, offline) describe the FMU: the ROM's names, ``dt`` and
box, and the defaults of the FMU's parameters; :func:`build_fmu` writes the
``.fmu``. The FMU holds, under ``resources/``:

* ``aerorom_fmu.py``: the slave (``service/fmi/slave.py``);
* ``aerorom_fmu.json``: the description (JSON; nothing is pickled);
* ``aerorom_fmu_client/``: a copy of ``aerorom_client``, so the FMU speaks
  the protocol it was built for and needs only zenoh, msgpack and numpy
  from the host's Python (``requirements.txt`` names them, for
  ``pythonfmu deploy``);
* ``pythonfmu/``: pythonfmu's own Python files, and its binary under
  ``binaries/`` (linux64, win64).
"""

from __future__ import annotations

import importlib.util
import json
import math
import re
import shutil
import sys
import tempfile
import uuid
from pathlib import Path
from typing import Any, Mapping

from aerorom_client.options import OPTIONS as _OPTIONS
from aerorom_client.options import SESSION_OPTIONS as _SESSION_OPTIONS

__all__ = [
    "FmuBuildError",
    "spec_from_catalog",
    "spec_from_rom_file",
    "make_spec",
    "build_fmu",
    "fmu_variables",
    "default_units",
    "MODEL_NAME",
    "RESERVED",
]

MODEL_NAME = "AeroRom"
SLAVE_MODULE = "aerorom_fmu"
CLIENT_COPY = "aerorom_fmu_client"
SPEC_FILE = "aerorom_fmu.json"
#: client modules the FMU does not need (the asyncio API)
CLIENT_SKIP = ("aio.py",)
VARIANTS = _OPTIONS["variant"].served_choices
OUT_OF_BOX = _OPTIONS["out_of_box"].choices
#: the blend parameter's values: the methods' numbers
BLENDS = tuple(int(c) for c in _OPTIONS["blend"].choices if c.isdigit())
#: the session options the FMU has a parameter for (the slave's OPTION_PARAMETERS)
OPTION_PARAMETERS = tuple(o.name for o in _SESSION_OPTIONS if o.fmu_parameter)
#: FMU variable names besides the ROM's own (parameters and diagnostics)
RESERVED = ("endpoint", "prefix", "rom_id", *OPTION_PARAMETERS, "timeout", "seq", "out_of_box_mask", "time")
#: what the slave and the client copy import from the host's Python
REQUIREMENTS = ("eclipse-zenoh>=1.10,<2", "msgpack>=1.0", "numpy>=2.0")
#: what the importing machine needs, said in the FMU's description (modelDescription.xml)
HOST_NEEDS = ("Needs on the importing machine: a Python 3.10+ that the host loads, with eclipse-zenoh, msgpack and "
              "numpy (the light client distribution aerorom-client brings exactly these: pip install ./client "
              "from the aerorom repository; or pythonfmu deploy -f on this FMU), and a running 'aerorom serve' "
              "that serves this ROM, reachable at the 'endpoint' parameter (default {endpoint}, prefix {prefix}).")
#: what happens to an input outside the ROM's sampled box (inputs' min/max), per out_of_box policy
OUT_OF_BOX_POLICY = {
    "clamp": "f_c and Q0 are looked up at the nearest point of the box, the convolution uses the true input",
    "extrapolate": "the f_c surfaces and the Q0 table are evaluated outside the box",
    "error": "the step is refused: fmi2DoStep fails with [out_of_box] (fmi2Fatal)",
}
#: the units the FMU knows without being told: the ROM files carry none, so they come from the names
#: (Mach numbers and aerodynamic coefficients cl, cd, cm, ..., gaf1, ... are dimensionless; f_c is a ratio)
DIMENSIONLESS_CONDITIONS = re.compile(r"^mach$", re.I)
DIMENSIONLESS_OUTPUTS = re.compile(r"^(c[a-z]{1,3}|gaf\d+)$")
_UNIT = re.compile(r"^[A-Za-z0-9_.*/^()+-]{1,40}$")


class FmuBuildError(ValueError):
    """The FMU cannot be built as asked (unknown ROM, name clash, missing pythonfmu, ...)."""


# -- the description ---------------------------------------------------------------
def make_spec(entry: Mapping[str, Any], *, rom_id: str, endpoint: str, prefix: str, variant: str = "corrected",
              blend: int | str = 1, out_of_box: str = "clamp", timeout: float = 10.0, with_fc: bool = False,
              units: Mapping[str, str] | None = None, source: str = "") -> dict:
    """The FMU description from a catalog entry (``id``, ``name``, ``content_hash``, names, ``dt``, ``box``).

    ``units`` (FMU variable name -> unit string, e.g. ``{"q1": "m"}``) adds to or overrides the units the
    FMU declares on its own (:func:`default_units`); ``""`` removes one.
    """
    from aerorom_client import protocol as P

    conditions, modes, outputs = (list(entry[k]) for k in ("conditions", "modes", "outputs"))
    dt = float(entry["dt"])
    if not (math.isfinite(dt) and dt > 0):
        raise FmuBuildError(f"ROM {rom_id!r} has dt = {dt!r}; an FMU needs a positive time step")
    blend = int(blend)
    if blend not in BLENDS:
        raise FmuBuildError(f"blend must be 1 (linear) or 2 (nearest), got {blend}")
    if variant not in VARIANTS:
        raise FmuBuildError(f"variant must be one of {list(VARIANTS)}, got {variant!r}")
    if out_of_box not in OUT_OF_BOX:
        raise FmuBuildError(f"out_of_box must be one of {list(OUT_OF_BOX)}, got {out_of_box!r}")
    if not (math.isfinite(timeout) and timeout > 0):
        raise FmuBuildError(f"timeout must be a positive number of seconds, got {timeout!r}")
    try:
        P.check_prefix(prefix)
    except ValueError as e:
        raise FmuBuildError(str(e)) from None
    names = conditions + modes + outputs + ([f"fc.{n}" for n in outputs] if with_fc else [])
    clash = sorted({n for n in names if names.count(n) > 1} | {n for n in names if n in RESERVED})
    if clash:
        raise FmuBuildError(f"ROM {rom_id!r}: FMU variable name(s) {clash} would be used twice "
                            f"(inputs, outputs, fc.<output> and the FMU's own {list(RESERVED)} share one namespace)")
    box = {k: [float(v[0]), float(v[1])] for k, v in dict(entry.get("box", {})).items()}
    for n, (lo, hi) in box.items():
        if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
            raise FmuBuildError(f"ROM {rom_id!r}: the box of {n!r} is [{lo!r}, {hi!r}]; an FMU needs lo <= hi, finite")
    unit_of = default_units(conditions, outputs, with_fc)
    for n, u in dict(units or {}).items():
        if n not in names and n not in ("timeout", "time"):
            raise FmuBuildError(f"--unit {n}={u}: {n!r} is not a Real variable of this FMU "
                                f"(inputs, outputs, fc.<output>, timeout, time)")
        if u == "":
            unit_of.pop(n, None)
        elif not _UNIT.match(str(u)):
            raise FmuBuildError(f"--unit {n}={u}: a unit is 1-40 characters of letters, digits and _.*/^()+-")
        else:
            unit_of[n] = str(u)
    start = {}
    for n in conditions:
        lo, hi = box.get(n, (0.0, 0.0))
        start[n] = 0.5 * (lo + hi)  # the middle of the sampled box
    for n in modes:
        lo, hi = box.get(n, (0.0, 0.0))
        start[n] = 0.0 if lo <= 0.0 <= hi else 0.5 * (lo + hi)  # at rest, when rest is in the box
    rom = {
        "id": str(entry.get("id", rom_id)),
        "name": str(entry.get("name", rom_id)),
        "content_hash": entry.get("content_hash"),
        "conditions": conditions,
        "modes": modes,
        "outputs": outputs,
        "dt": dt,
        "box": box,
        "variants": list(entry.get("variants", [])),
    }
    canonical = {"C": "corrected", "D": "linear"}.get(variant, variant)
    if rom["variants"] and canonical not in rom["variants"]:
        raise FmuBuildError(f"ROM {rom_id!r} offers variants {rom['variants']}, not {variant!r}")
    given = {"variant": variant, "blend": blend, "out_of_box": out_of_box}
    # every other option the FMU has a parameter for starts at its declared default ("" for "none": FMI strings)
    parameters = {"endpoint": str(endpoint), "prefix": prefix, "rom_id": rom_id,
                  **{n: given[n] if n in given else ("" if _OPTIONS[n].default is None else _OPTIONS[n].default)
                     for n in OPTION_PARAMETERS},
                  "timeout": float(timeout)}
    spec = {
        "format": "aerorom-fmu",
        "format_version": 1,
        "model_name": MODEL_NAME,
        "description": f"aerorom ROM '{rom_id}'" + (f" ({rom['content_hash']})" if rom["content_hash"] else "")
                       + f" served over Zenoh: each doStep of k*dt is k served steps, dt = {dt!r} s. "
                       + HOST_NEEDS.format(endpoint=endpoint, prefix=prefix)
                       + " Inputs (conditions, modes) declare the ROM's sampled box as min/max; outside it the "
                         f"'out_of_box' parameter (default '{out_of_box}') decides: "
                       + "; ".join(f"{k}: {v}" for k, v in OUT_OF_BOX_POLICY.items())
                       + ". Every policy flags the input in out_of_box_mask.",
        "version": _version(),
        "rom": rom,
        "with_fc": bool(with_fc),
        "parameters": parameters,
        "inputs_start": start,
        "units": dict(sorted(unit_of.items())),
        "out_of_box_policy": dict(OUT_OF_BOX_POLICY),
        "source": source,
        "built_with": {"aerorom": _version(), "pythonfmu": _pythonfmu_version(), "protocol": P.PROTOCOL_VERSION},
    }
    # the same description gives the same GUID (no clock, no MAC address)
    spec["guid"] = "{" + str(uuid.uuid5(uuid.NAMESPACE_URL, "aerorom-fmu:" + _canonical(spec))) + "}"
    return spec


def default_units(conditions, outputs, with_fc: bool = False) -> dict[str, str]:
    """The units an FMU declares unasked: ``s`` for time and ``timeout``, ``1`` (dimensionless) for Mach,
    the aerodynamic coefficients (``cl``, ``cd``, ``cm``, ..., ``gaf1``, ...) and every ``fc.<output>``.
    Modal amplitudes have none: their scale is the mode shape's, which the ROM does not record."""
    units = {"time": "s", "timeout": "s"}
    units.update({n: "1" for n in conditions if DIMENSIONLESS_CONDITIONS.match(n)})
    units.update({n: "1" for n in outputs if DIMENSIONLESS_OUTPUTS.match(n)})
    if with_fc:
        units.update({f"fc.{n}": "1" for n in outputs})
    return units


def spec_from_catalog(rom: str, *, endpoint: str, prefix: str = "aerorom", timeout: float = 10.0,
                      **options) -> dict:
    """Ask the running service for ROM ``rom`` (id, name or content hash) and describe its FMU."""
    from aerorom_client import connect

    with connect(endpoint, prefix=prefix, timeout=timeout) as service:
        entries = service.catalog()
    exact = [e for e in entries if e["id"] == rom]
    found = exact or [e for e in entries if rom in (e["name"], e["content_hash"], e["content_hash"].split(":")[-1])]
    if not found:
        served = ", ".join(sorted(e["id"] for e in entries)) or "(none)"
        raise FmuBuildError(f"no ROM {rom!r} on the service at {endpoint} (prefix {prefix!r}); it serves: {served}")
    if len(found) > 1:
        raise FmuBuildError(f"ROM {rom!r} is ambiguous on {endpoint}: {sorted(e['id'] for e in found)}; give an id")
    entry = found[0]
    where = ", ".join(entry.get("instances", []))
    return make_spec(entry, rom_id=entry["id"] if not exact else rom, endpoint=endpoint, prefix=prefix,
                     timeout=timeout, source=f"catalog of {endpoint} (instance {where})", **options)


def spec_from_rom_file(path: str | Path, *, rom: str | None = None, endpoint: str, prefix: str = "aerorom",
                       **options) -> dict:
    """Describe the FMU of the ROM in ``path`` (offline); ``rom`` is the id to open (default: the ROM's name)."""
    from aerorom_service.rom.file import load_rom
    from aerorom_service.serve.registry import variants_of

    r = load_rom(path)
    entry = {"id": rom or r.name, "name": r.name, "content_hash": r.content_hash, "conditions": list(r.conditions),
             "modes": list(r.modes), "outputs": list(r.outputs), "dt": float(r.dt),
             "box": {k: list(v) for k, v in r.box().items()}, "variants": variants_of(r)}
    return make_spec(entry, rom_id=rom or r.name, endpoint=endpoint, prefix=prefix,
                     source=f"ROM file {Path(path).name}", **options)


def fmu_variables(spec: Mapping[str, Any]) -> dict[str, list[str]]:
    """The FMU's variable names by role, as the slave declares them."""
    rom = spec["rom"]
    outputs = list(rom["outputs"]) + ([f"fc.{n}" for n in rom["outputs"]] if spec.get("with_fc") else [])
    outputs.append("seq")
    if len(rom["conditions"]) + len(rom["modes"]) <= 31:
        outputs.append("out_of_box_mask")
    return {"inputs": list(rom["conditions"]) + list(rom["modes"]), "outputs": outputs,
            "parameters": list(spec["parameters"]), "independent": ["time"]}


# -- the FMU ----------------------------------------------------------------------------
def build_fmu(spec: Mapping[str, Any], output: str | Path) -> Path:
    """Write the FMU described by ``spec`` to ``output`` (``.fmu``); returns its path."""
    try:
        from pythonfmu import FmuBuilder
    except ImportError:
        raise FmuBuildError("building an FMU needs pythonfmu: pip install 'aerorom[fmi]'") from None
    if not FmuBuilder.has_binary():
        raise FmuBuildError("pythonfmu ships no FMU binary for this platform (it has linux64 and win64)")
    output = Path(output)
    if output.suffix != ".fmu":
        raise FmuBuildError(f"the FMU file must end in .fmu, got {output}")
    output.parent.mkdir(parents=True, exist_ok=True)
    here = Path(__file__).resolve().parent
    client_dir = Path(importlib.util.find_spec("aerorom_client").origin).parent
    saved_path, saved_modules = list(sys.path), set(sys.modules)
    with tempfile.TemporaryDirectory(prefix="aerorom-fmu-") as tmp:
        stage = Path(tmp)
        script = stage / f"{SLAVE_MODULE}.py"
        shutil.copyfile(here / "slave.py", script)
        (stage / SPEC_FILE).write_text(json.dumps(spec, indent=1, sort_keys=True) + "\n", encoding="utf-8")
        (stage / "requirements.txt").write_text("\n".join(REQUIREMENTS) + "\n", encoding="utf-8")
        copy = stage / CLIENT_COPY
        copy.mkdir()
        for f in sorted(client_dir.glob("*.py")):
            if f.name not in CLIENT_SKIP:
                shutil.copyfile(f, copy / f.name)
        try:
            built = FmuBuilder.build_FMU(
                script, dest=output, project_files=[stage / SPEC_FILE, stage / "requirements.txt", copy],
                needsExecutionTool="true", canHandleVariableCommunicationStepSize="false",
                canInterpolateInputs="false", canBeInstantiatedOnlyOncePerProcess="false",
                canGetAndSetFMUstate="false", canSerializeFMUstate="false",
            )
        finally:
            # pythonfmu imports the slave from the staging folder and leaves it on sys.path
            sys.path[:] = saved_path
            for name in set(sys.modules) - saved_modules:
                if name == SLAVE_MODULE or name == CLIENT_COPY or name.startswith(CLIENT_COPY + "."):
                    del sys.modules[name]
    return Path(built)


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _version() -> str:
    from aerorom_service import __version__

    return __version__


def _pythonfmu_version() -> str | None:
    try:
        from pythonfmu import __version__
    except ImportError:
        return None
    return __version__
