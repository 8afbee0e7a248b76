"""The Python slave of an aerorom FMU: each ``doStep`` is one or more served steps.

``aerorom fmu build`` ships this file in the FMU as ``resources/aerorom_fmu.py``
(pythonfmu loads it into the host's Python interpreter), beside
``resources/aerorom_fmu.json`` (the ROM's names, ``dt`` and the parameter
defaults, written at build time) and a copy of the client library as
``resources/aerorom_fmu_client/``. Nothing here is unpickled: the
description is JSON and every value travels as msgpack through the client.

Life cycle (FMI 2.0 co-simulation):

* parameters (``endpoint``, ``prefix``, ``rom_id``, ``variant``, ``blend``,
  ``out_of_box``, ``timeout``) may be set until ``fmi2ExitInitializationMode``;
* ``fmi2ExitInitializationMode`` connects to the service and opens the
  session (a service that does not answer within ``timeout`` is an error);
* ``fmi2DoStep(t, h)``: ``h`` must be a whole multiple ``k >= 1`` of the
  ROM's ``dt``; the FMU applies ``k`` served steps with the inputs set
  before the call held (the FMU cannot interpolate inputs), at times
  ``t, t + dt, ...``; the outputs are those of the last step;
* ``fmi2Terminate`` (or freeing the instance) closes the session.

Every failure raises :class:`FmuError` after logging ``[code] message``
through the FMI logger; pythonfmu turns a Python exception into the status
``fmi2Fatal`` (docs/fmi.md, "Errors"). The session is closed first, so a
failed FMU leaves nothing open on the service.
"""

from __future__ import annotations

import ctypes
import json
import math
import os
import sys
from pathlib import Path

from pythonfmu import Fmi2Causality, Fmi2Slave, Fmi2Variability, Integer, Real, String
from pythonfmu.default_experiment import DefaultExperiment
from pythonfmu.enums import Fmi2Initial, Fmi2Status

try:  # the copy shipped in the FMU: the client the FMU was built with
    import aerorom_fmu_client as _client
except ImportError:  # running from the source tree (tests of this module)
    import aerorom_client as _client

SPEC_FILE = "aerorom_fmu.json"
SPEC_FORMAT = "aerorom-fmu"
SPEC_VERSION = 1
_OPTIONS = _client.options
#: the session options the FMU has a parameter for (declared in aerorom_client.options: ``fmu_parameter``)
OPTION_PARAMETERS = tuple(o.name for o in _OPTIONS.SESSION_OPTIONS if o.fmu_parameter)
#: the FMI type of a session option's parameter where it is not the option's (blend: the method's number)
_FMI_KIND = {"blend": int}
#: the FMU's parameters and their FMI types, in the order they are declared
PARAMETERS = {
    "endpoint": str, "prefix": str, "rom_id": str,
    **{n: _FMI_KIND.get(n, _OPTIONS.OPTIONS[n].type) for n in OPTION_PARAMETERS},
    "timeout": float,
}
OUT_OF_BOX = _OPTIONS.OPTIONS["out_of_box"].choices
#: units the FMU can define in SI base units (FMI 2.0 BaseUnit exponents and factor); any other is defined by name
SI_UNITS = {
    "1": {}, "s": {"s": 1}, "ms": {"s": 1, "factor": 1e-3}, "m": {"m": 1}, "mm": {"m": 1, "factor": 1e-3},
    "rad": {"rad": 1}, "deg": {"rad": 1, "factor": math.pi / 180.0}, "kg": {"kg": 1},
    "N": {"kg": 1, "m": 1, "s": -2}, "Pa": {"kg": 1, "m": -1, "s": -2}, "N.m": {"kg": 1, "m": 2, "s": -2},
    "m/s": {"m": 1, "s": -1}, "rad/s": {"rad": 1, "s": -1}, "K": {"K": 1},
}
#: a step size h is accepted when |h - k dt| <= STEP_TOLERANCE * dt for a whole k >= 1
STEP_TOLERANCE = 1e-6


#: pythonfmu binaries already guarded against its exit-time use-after-free (see _guard_exit)
_GUARDED: dict[str, ctypes.CDLL] = {}


def _guard_exit(resources: str, model_identifier: str) -> None:
    """Work around pythonfmu 0.7's exit-time heap corruption (Linux; any host).

    pythonfmu's binary keeps a static ``std::shared_ptr<PyState>``. At process
    exit the C++ static destructors (run by ``exit()``) free it, and then the
    library's ``__attribute__((destructor))`` (run later, by the dynamic
    loader) assigns ``nullptr`` to the destroyed pointer, writing into freed
    memory; glibc then aborts ("corrupted double-linked list") after the
    simulation has finished. The library exports the function that empties
    the pointer, ``finalizePythonInterpreter()``; registered here with
    ``__cxa_atexit`` once the library is loaded, it runs before the static
    destructor (exit handlers run last registered, first), and both later
    steps become no-ops. In a Python host (FMPy) it only ends pythonfmu's idle
    worker thread; in a C host (OpenModelica, Simulink) it is pythonfmu's own
    shutdown path: the worker finalizes the interpreter it started.
    """
    if not sys.platform.startswith("linux"):
        return  # on Windows pythonfmu shuts down from DllMain, in order
    lib = Path(resources).parent / "binaries" / "linux64" / f"{model_identifier}.so"
    key = str(lib)
    if key in _GUARDED or not lib.is_file():
        return  # already guarded, or not inside an extracted FMU (at build time)
    try:
        # already loaded by the host: the same library, pinned so that it can never be unloaded before exit
        handle = ctypes.CDLL(key, mode=os.RTLD_NOW | os.RTLD_NODELETE)
        finalize = ctypes.cast(handle.finalizePythonInterpreter, ctypes.c_void_p)
        cxa_atexit = ctypes.CDLL(None).__cxa_atexit
    except (OSError, AttributeError):
        return
    cxa_atexit.argtypes = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p]
    cxa_atexit.restype = ctypes.c_int
    if cxa_atexit(finalize, None, None) == 0:
        _GUARDED[key] = handle


class FmuError(RuntimeError):
    """A failure of the FMU; ``code`` is an aerorom error code or one of the FMU's own."""

    def __init__(self, code: str, message: str):
        super().__init__(f"[{code}] {message}")
        self.code = code


def load_spec(path: Path) -> dict:
    """The FMU's description (JSON), checked for the fields the slave uses."""
    spec = json.loads(Path(path).read_text(encoding="utf-8"))
    if not isinstance(spec, dict) or spec.get("format") != SPEC_FORMAT or spec.get("format_version") != SPEC_VERSION:
        raise FmuError("bad_fmu", f"{path} is not an {SPEC_FORMAT} description of version {SPEC_VERSION}")
    rom = spec["rom"]
    for key in ("conditions", "modes", "outputs"):
        if not all(isinstance(n, str) for n in rom[key]):
            raise FmuError("bad_fmu", f"{path}: rom.{key} must be a list of names")
    if not (isinstance(rom["dt"], float) and math.isfinite(rom["dt"]) and rom["dt"] > 0):
        raise FmuError("bad_fmu", f"{path}: rom.dt must be a positive number, got {rom['dt']!r}")
    for name, kind in PARAMETERS.items():
        if type(spec["parameters"].get(name)) is not kind:
            raise FmuError("bad_fmu", f"{path}: parameter {name!r} must be a {kind.__name__}")
    return spec


def substeps(step_size: float, dt: float) -> int:
    """``k`` when ``step_size`` is ``k * dt`` (k >= 1, within ``STEP_TOLERANCE * dt``), else :class:`FmuError`."""
    k = round(step_size / dt) if math.isfinite(step_size) and step_size > 0 else 0
    if k < 1 or abs(step_size - k * dt) > STEP_TOLERANCE * dt:
        raise FmuError(
            "bad_step_size",
            f"communication step size {step_size!r} s is not a whole multiple of the ROM's time step dt = {dt!r} s; "
            f"use dt or k*dt (k = 1, 2, ...)",
        )
    return k


class AeroRom(Fmi2Slave):
    author = "aerorom"

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        spec = load_spec(Path(self.resources) / SPEC_FILE)
        rom = spec["rom"]
        self.spec = spec
        self.modelName = spec.get("model_name", "AeroRom")
        self.description = spec.get("description")
        self.version = spec.get("version")
        self.guid = spec["guid"]
        self.dt: float = rom["dt"]
        self.conditions: tuple[str, ...] = tuple(rom["conditions"])
        self.modes: tuple[str, ...] = tuple(rom["modes"])
        self.outputs: tuple[str, ...] = tuple(rom["outputs"])
        self.with_fc: bool = bool(spec.get("with_fc", False))
        self.default_experiment = DefaultExperiment(start_time=0.0, step_size=self.dt)
        _guard_exit(self.resources, self.modelName)

        self.par = dict(spec["parameters"])
        self.u = {n: float(spec["inputs_start"][n]) for n in self.conditions + self.modes}
        self.y = {n: 0.0 for n in self.outputs}
        self.fc = {n: 0.0 for n in self.outputs}
        self.seq = 0
        self.out_of_box_mask = 0
        self._service = None
        self._session = None
        self._t_next: float | None = None
        self._failed: str | None = None

        inp, out, par = Fmi2Causality.input, Fmi2Causality.output, Fmi2Causality.parameter
        cont, fixed, disc = Fmi2Variability.continuous, Fmi2Variability.fixed, Fmi2Variability.discrete
        rid = spec["rom"]["id"]
        self.box = {n: (float(lo), float(hi)) for n, (lo, hi) in spec["rom"].get("box", {}).items()}
        self.units = {n: str(u) for n, u in spec.get("units", {}).items()}
        policy = spec.get("out_of_box_policy", {})
        default = self.par["out_of_box"]
        for k, n in enumerate(self.conditions + self.modes):
            what = f"condition '{n}'" if k < len(self.conditions) else f"modal input '{n}'"
            text = f"{what} of ROM {rid}"
            if n in self.box:
                lo, hi = self.box[n]
                text += (f"; min/max = the sampled box [{lo!r}, {hi!r}]; outside it the out_of_box parameter "
                         f"applies (default '{default}': {policy.get(default, default)}) and bit {k} of "
                         f"out_of_box_mask is set")
            self.register_variable(Real(n, causality=inp, variability=cont, description=text,
                                        getter=self._getter(self.u, n), setter=self._input_setter(n)), nested=False)
        for n in self.outputs:
            self.register_variable(Real(n, causality=out, variability=cont,
                                        description=f"output '{n}' (Q) after the last served step",
                                        getter=self._getter(self.y, n)), nested=False)
        if self.with_fc:
            for n in self.outputs:
                self.register_variable(Real(f"fc.{n}", causality=out, variability=cont,
                                            description=f"blended correction factor f_c of '{n}' after the last served step",
                                            getter=self._getter(self.fc, n)), nested=False)
        self.register_variable(Integer("seq", causality=out, variability=disc,
                                       description="sequence number of the last served step (0 before the first)",
                                       getter=lambda: self.seq), nested=False)
        if len(self.conditions) + len(self.modes) <= 31:
            self.register_variable(Integer(
                "out_of_box_mask", causality=out, variability=disc,
                description="inputs outside the sampled box during the last doStep: bit k = input k (conditions, then modes)",
                getter=lambda: self.out_of_box_mask), nested=False)
        descriptions = {
            "endpoint": "Zenoh endpoint of the aerorom service (e.g. tcp/127.0.0.1:7447)",
            "prefix": "key-expression prefix of the service",
            "rom_id": "ROM to open (id, name or content hash); its names and dt must be the ones this FMU was built for",
            "variant": "ROM variant: corrected, B or linear (aliases C, D)",
            "blend": "Mach blending: 1 linear, 2 nearest",
            "out_of_box": "policy for inputs outside the sampled box (their min/max): "
                          + ("; ".join(f"{k}: {v}" for k, v in policy.items()) or "clamp, extrapolate or error"),
            "timeout": "seconds to wait for the service (connect, open, each step) before an FMI error",
        }
        descriptions = {**{n: _OPTIONS.OPTIONS[n].doc for n in OPTION_PARAMETERS}, **descriptions}
        for name, kind in PARAMETERS.items():
            cls = {str: String, int: Integer, float: Real}[kind]
            self.register_variable(cls(name, causality=par, variability=fixed, initial=Fmi2Initial.exact,
                                       description=descriptions[name], getter=self._getter(self.par, name),
                                       setter=self._param_setter(name, kind)), nested=False)
        # FMI 2.0 would imply it (name "time", unit "s"); declared, it carries its unit and description
        # (pythonfmu 0.7 has no "independent" causality: declared local, made independent in to_xml)
        self.register_variable(Real("time", causality=Fmi2Causality.local, variability=cont,
                                    description="simulation time: the communication point after the last doStep",
                                    getter=self._time), nested=False)

    # -- variables ------------------------------------------------------------
    def _time(self) -> float:
        return self._t_next if self._t_next is not None else 0.0

    @staticmethod
    def _getter(values: dict, name: str):
        return lambda: values[name]

    def _input_setter(self, name: str):
        def set_input(value):
            self.u[name] = float(value)
        return set_input

    def _param_setter(self, name: str, kind: type):
        def set_param(value):
            if self._session is not None:
                self._fail("fixed_parameter", f"parameter {name!r} is fixed: set it before fmi2ExitInitializationMode")
            self.par[name] = kind(value)
        return set_param

    # -- model description ----------------------------------------------------
    def to_xml(self, model_options=None):
        """pythonfmu's description, plus what FMI 2.0 asks for that it leaves out.

        * ``ModelStructure/InitialUnknowns`` lists every output (all are
          ``initial="calculated"``);
        * ``dependencies=""`` on every output: outputs change only in
          ``doStep``, never on ``fmi2SetReal``, so there is no direct
          feedthrough and a master can close a loop (structure <-> loads)
          through this FMU without an algebraic loop;
        * the naming convention is ``structured`` when every name is a plain
          identifier (``fc.cl`` included), ``flat`` otherwise;
        * ranges and units (:meth:`_ranges_and_units`).
        """
        from xml.etree.ElementTree import SubElement

        root = super().to_xml(model_options or {})
        names = [v.name for v in self.vars.values()]
        root.set("variableNamingConvention", "structured" if all(_structured(n) for n in names) else "flat")
        self._ranges_and_units(root)
        structure = root.find("ModelStructure")
        outputs = structure.find("Outputs")
        if outputs is not None:
            for unknown in outputs.findall("Unknown"):
                unknown.set("dependencies", "")
            initial = SubElement(structure, "InitialUnknowns")
            for unknown in outputs.findall("Unknown"):
                SubElement(initial, "Unknown", {"index": unknown.get("index"), "dependencies": ""})
        return root

    def _ranges_and_units(self, root) -> None:
        """``min``/``max`` and ``unit`` attributes, and the ``UnitDefinitions`` they use (pythonfmu 0.7 has none).

        * every input's ``min``/``max`` is the ROM's sampled box (what happens outside it: the
          ``out_of_box`` parameter, said in each input's description and the model's);
        * ``unit`` where the FMU knows it (``spec["units"]``: ``s`` for time and ``timeout``,
          ``1`` for Mach and the coefficients, others given at build time with ``--unit``); each unit
          used is defined once, in SI base units when it is one of :data:`SI_UNITS`, else by name only;
        * Real ``start`` values written with ``repr`` (17 significant digits: the double itself; pythonfmu
          writes 16);
        * Integer ranges: ``blend`` 1-2, ``seq`` >= 0, ``out_of_box_mask`` 0 to 2^n - 1.
        """
        from xml.etree.ElementTree import Element, SubElement

        used = []
        n_inputs = len(self.conditions) + len(self.modes)
        integer_range = {"blend": (1, 2), "seq": (0, None), "out_of_box_mask": (0, (1 << n_inputs) - 1)}
        for sv, v in zip(root.find("ModelVariables"), self.vars.values()):
            if v.name == "time":
                sv.set("causality", "independent")
            real = sv.find("Real")
            if real is not None:
                if real.get("start") is not None:
                    real.set("start", repr(float(v.getter())))
                unit = self.units.get(v.name)
                if unit:
                    real.set("unit", unit)
                    if unit not in used:
                        used.append(unit)
                if v.causality == Fmi2Causality.input and v.name in self.box:
                    lo, hi = self.box[v.name]
                    real.set("min", repr(lo))
                    real.set("max", repr(hi))
            integer = sv.find("Integer")
            if integer is not None and v.name in integer_range:
                lo, hi = integer_range[v.name]
                integer.set("min", str(lo))
                if hi is not None:
                    integer.set("max", str(hi))
        if not used:
            return
        defs = Element("UnitDefinitions")
        for unit in sorted(used):
            u = SubElement(defs, "Unit", {"name": unit})
            if unit in SI_UNITS:
                SubElement(u, "BaseUnit", {k: repr(x) if isinstance(x, float) else str(x)
                                           for k, x in SI_UNITS[unit].items()})
        # FMI 2.0 schema order: ModelExchange?, CoSimulation?, UnitDefinitions?, TypeDefinitions?, ...
        after = max(i for i, child in enumerate(root) if child.tag in ("ModelExchange", "CoSimulation"))
        root.insert(after + 1, defs)

    # -- FMI life cycle -------------------------------------------------------
    def setup_experiment(self, start_time, stop_time=None, tolerance=None):
        self._t_next = float(start_time)

    def exit_initialization_mode(self):
        if self._session is not None:
            return
        p = self.par
        if p["blend"] not in (1, 2):
            self._fail("bad_option", f"parameter blend must be 1 (linear) or 2 (nearest), got {p['blend']}")
        if p["out_of_box"] not in OUT_OF_BOX:
            self._fail("bad_option", f"parameter out_of_box must be one of {list(OUT_OF_BOX)}, got {p['out_of_box']!r}")
        if not (math.isfinite(p["timeout"]) and p["timeout"] > 0):
            self._fail("bad_option", f"parameter timeout must be a positive number of seconds, got {p['timeout']!r}")
        try:
            self._service = _client.connect(p["endpoint"], prefix=p["prefix"], timeout=p["timeout"])
            options = {n: None if (_OPTIONS.OPTIONS[n].nullable and p[n] == "") else p[n] for n in OPTION_PARAMETERS}
            session = self._service.open(p["rom_id"], **options, timeout=p["timeout"],
                                         retry_interval=min(1.0, p["timeout"]))
        except (_client.AeroromError, ValueError, TypeError) as e:
            self._fail(getattr(e, "code", "bad_option"), f"cannot open ROM {p['rom_id']!r} at {p['endpoint']} "
                                                         f"(prefix {p['prefix']!r}): {getattr(e, 'message', e)}")
        self._session = session
        served = (session.conditions, session.modes, session.outputs, session.dt)
        built = (self.conditions, self.modes, self.outputs, self.dt)
        if served != built:
            self._fail("rom_mismatch",
                       f"the service's ROM {p['rom_id']!r} has conditions {list(served[0])}, modes {list(served[1])}, "
                       f"outputs {list(served[2])}, dt {served[3]!r}; this FMU was built for {list(built[0])}, "
                       f"{list(built[1])}, {list(built[2])}, dt {built[3]!r}: rebuild it (aerorom fmu build)")
        hash_built = self.spec["rom"].get("content_hash")
        if hash_built and session.rom.get("content_hash") != hash_built:
            self.log(f"ROM {p['rom_id']!r} on the service has content hash {session.rom.get('content_hash')}, "
                     f"this FMU was built against {hash_built}: same names and dt, other numbers",
                     Fmi2Status.warning)
        self.log(f"session {session.id} on instance {session.instance}: ROM {session.rom_id} "
                 f"({session.rom.get('content_hash')}), options {session.options}", Fmi2Status.ok)

    def do_step(self, current_time, step_size):
        if self._failed is not None:
            raise FmuError("failed", f"this instance failed earlier ({self._failed}); reset or free it")
        if self._session is None:
            self._fail("not_initialized", "doStep before fmi2ExitInitializationMode")
        k = self._checked_substeps(step_size)
        if self._t_next is not None and abs(current_time - self._t_next) > STEP_TOLERANCE * self.dt:
            self._fail("bad_time", f"doStep at t = {current_time!r} s, but the last step ended at {self._t_next!r} s: "
                                   f"this FMU steps forward only, one communication step after the other")
        cond = [self.u[n] for n in self.conditions]
        q = [self.u[n] for n in self.modes]
        timeout = self.par["timeout"]
        try:
            if k == 1:
                r = self._session.step(t=current_time, q=q, conditions=cond, timeout=timeout)
                msg = r.message
                self.out_of_box_mask = msg["out_of_box"]
            else:
                run = self._session.run({"q": [q] * k, "conditions": [cond] * k,
                                         "t": [current_time + j * self.dt for j in range(k)]}, timeout=timeout)
                msg = {"seq": int(run.seq[-1]), "outputs": run.outputs[-1].tolist(), "fc": run.fc[-1].tolist()}
                mask = 0
                for m in run.out_of_box.tolist():
                    mask |= m
                self.out_of_box_mask = mask
        except _client.AeroromError as e:
            self._fail(e.code, f"served step at t = {current_time!r} s failed: {e.message}")
        self.seq = msg["seq"]
        for name, value in zip(self.outputs, msg["outputs"]):
            self.y[name] = value
        if self.with_fc:
            for name, value in zip(self.outputs, msg["fc"]):
                self.fc[name] = value
        self._t_next = current_time + step_size
        return True

    def terminate(self):
        self._close()

    def __del__(self):
        try:
            self._close()
        except Exception:
            pass

    # -- helpers ----------------------------------------------------------------
    def _checked_substeps(self, step_size: float) -> int:
        try:
            return substeps(step_size, self.dt)
        except FmuError as e:
            self._fail(e.code, str(e).split("] ", 1)[1])

    def _fail(self, code: str, message: str):
        """Log ``[code] message`` at fmi2Error, close the session, raise :class:`FmuError`."""
        self._failed = code
        self.log(f"[{code}] {message}", Fmi2Status.error)
        # pythonfmu passes log messages on only with debug logging on: say it on stderr too
        print(f"aerorom FMU {self.instance_name}: [{code}] {message}", file=sys.stderr, flush=True)
        self._close()
        raise FmuError(code, message)

    def _close(self):
        session, service = self._session, self._service
        self._session = self._service = None
        if session is not None:
            try:
                session.close()
            except Exception:
                pass
        if service is not None:
            service.close()


def _structured(name: str) -> bool:
    parts = name.split(".")
    return all(p and (p[0].isalpha() or p[0] == "_") and p.isascii() and p.replace("_", "a").isalnum() for p in parts)
