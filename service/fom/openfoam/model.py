"""The half-diamond airfoil of seed ch. 3 solved with OpenFOAM's ``rhoCentralFoam`` (Euler), as a full-order model.

Same geometry, modes, flight condition and outputs as :class:`~aerorom_service.fom.halfdiamond.HalfDiamondPiston`;
the pressures come from a time-accurate inviscid finite-volume solution instead of piston theory.

* The deformation enters by **transpiration** (``../shared/openfoam-notes.md``): the mesh
  stays undeformed and the airfoil's wall velocity is the freestream's part
  tangential to the deformed surface plus the wall's normal velocity
  (:func:`~.case.wall_velocity`), mapped from ``constant/boundaryData`` at every
  ROM time step and interpolated linearly between them. The loads are then
  integrated on the deformed surfaces exactly as the piston model does
  (:func:`~aerorom_service.fom.halfdiamond.section_loads`).
* Every run starts from the converged undeformed flow at its Mach number (the
  *base flow*, computed once per Mach and kept; it is also ``Q0(M)``).
* A time-accurate run advances ``k`` solver steps per ROM step ``dt`` (``k``
  from the Courant limit) and samples the wall pressure at the face centres
  every ROM step.
* Step responses may be run as a ramp over ``step_ramp`` ROM steps and the
  discrete unit-step response recovered by deconvolution (:meth:`step_response`).
"""

from __future__ import annotations

import fcntl
import hashlib
import json
import math
import os
import shutil
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator, Mapping

import numpy as np

from ...options import Options
from ..atmosphere import standard_atmosphere
from ..halfdiamond import mode_shapes, section_loads
from ..interface import FullOrderModel, ModelInfo
from .case import GAMMA, CaseGeometry, wall_velocity, write_boundary_data, write_case
from .solver import OpenFoamRunError, openfoam_version, read_probes, run_program

__all__ = ["OpenFoamHalfDiamond", "deconvolve_ramp"]

_MODES = ("q1", "q2", "q3")
_OUTPUTS = ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")
_RUN_VERSION = 2
#: settings that change where and how runs are kept, never their results
_NOT_PROVENANCE = ("work_dir", "keep_runs")
#: the settings a base flow (the undeformed steady solution at one Mach) depends on
_BASE_FLOW_SETTINGS = ("thickness", "chord_cells", "normal_cells", "wall_cell", "height", "max_co", "flux_scheme",
                       "base_transits", "steady_tol")


def deconvolve_ramp(y: np.ndarray, ramp: int) -> np.ndarray:
    """The unit-step response ``H`` from the response ``y`` (offsets, ``(N, ...)``) to ``u[n] = min((n+1)/s, 1)``.

    ``y[n] = (1/s) sum_{k<s} H[n-k]`` (the discrete Duhamel sum, eq. 2.6, with
    ``du = 1/s`` for ``s`` steps), inverted exactly: ``H[n] = H[n-s] + s (y[n] - y[n-1])``.
    """
    s = int(ramp)
    if s < 1:
        raise ValueError(f"ramp must be >= 1, got {ramp}")
    y = np.asarray(y, dtype=np.float64)
    dy = np.diff(y, axis=0, prepend=np.zeros((1,) + y.shape[1:])) * s
    H = np.empty_like(y)
    for start in range(min(s, len(y))):  # each residue class mod s is a running sum
        H[start::s] = np.cumsum(dy[start::s], axis=0)
    return H


def _positive(v: Any) -> bool:
    return v > 0


class OpenFoamHalfDiamond(FullOrderModel):
    """2-D half-diamond airfoil, three chordwise modes, Euler CFD with OpenFOAM (seed ch. 3).

    Conditions ``("mach",)`` (constant within a run); modes ``("q1", "q2", "q3")``
    in multiples of ``mode_amplitude``; outputs ``("cl", "cd", "cm", "gaf1",
    "gaf2", "gaf3")``, defined as in the piston model.
    """

    kind = "openfoam-halfdiamond"
    mach_range = (1.5, 30.0)
    mach_range_reason = "finite and in (1.5, 30] (supersonic inflow/outflow boundaries)"

    def _declare_options(self, options: Options) -> None:
        pos = dict(check=_positive, check_desc="must be > 0")
        options.declare("chord", 1.6, types=float, desc="Chord c [m].", **pos)
        options.declare("thickness", 0.025, types=float, desc="Maximum thickness of the lower half-diamond / chord.",
                        check=lambda v: 0.0 <= v < 0.2, check_desc="must be in [0, 0.2)")
        options.declare("altitude", 27000.0, types=float, desc="Geometric altitude [m] (US76 gives a_inf).",
                        check=lambda v: -5000.0 <= v <= 86000.0, check_desc="must be within [-5000, 86000] m (US76)")
        options.declare("dt", 2e-5, types=float, desc="ROM time step [s].", **pos)
        options.declare("mode_amplitude", 3.2e-4, types=float, desc="Unit step amplitude h [m].", **pos)
        options.declare("mode_shapes", "cantilever", types=str, values=("cantilever", "sine"),
                        desc="Chordwise mode shapes (as the piston model).")
        options.declare("x_ref", 0.25, types=float, desc="Moment reference point, fraction of chord.")
        options.declare("chord_cells", 140, types=int, desc="Cells along the chord (also the load panels); even.",
                        check=lambda v: v >= 4 and v % 2 == 0, check_desc="must be an even integer >= 4")
        options.declare("normal_cells", 32, types=int, desc="Cells from the airfoil to the far boundary, each side.",
                        check=lambda v: v >= 4, check_desc="must be >= 4")
        options.declare("wall_cell", 0.007, types=float, desc="First cell height at the wall, in chords.", **pos)
        options.declare("height", 0.4, types=float, desc="Domain half-height, in chords.", **pos)
        options.declare("max_co", 0.3, types=float, desc="Courant number limit of the solver's steps.",
                        check=lambda v: 0 < v <= 1, check_desc="must be in (0, 1]")
        options.declare("flux_scheme", "Kurganov", types=str, values=("Kurganov", "Tadmor"),
                        desc="rhoCentralFoam's central flux scheme.")
        options.declare("base_transits", 8.0, types=float,
                        desc="Chord transit times a steady solve (undeformed or deformed) runs from freestream.", **pos)
        options.declare("steady_tol", 8e-5, types=float,
                        desc="Settled when the means of the two halves of a steady solve's last fifth agree to this, "
                        "for every output; the steady value is that fifth's mean.", **pos)
        options.declare("settle", 200, types=int, desc="ROM steps after which a step response counts as settled.",
                        check=lambda v: v >= 1, check_desc="must be >= 1")
        options.declare("step_ramp", 1, types=int,
                        desc="Step responses: ROM steps the step is ramped over (1: direct step; >1: ramp, then "
                        "the unit-step response by deconvolution).",
                        check=lambda v: v >= 1, check_desc="must be >= 1")
        options.declare("work_dir", "", types=str,
                        desc="Folder of base flows and run folders; empty: $AEROROM_OPENFOAM_DIR or "
                        "~/.cache/aerorom/openfoam.")
        options.declare("keep_runs", False, types=bool, desc="Keep every run's case folder (failed runs are always kept).")

    def _setup(self) -> None:
        o = self.options
        self.geometry = CaseGeometry(thickness=o["thickness"], chord_cells=o["chord_cells"],
                                     normal_cells=o["normal_cells"], wall_cell=o["wall_cell"], height=o["height"])
        _, self.p_inf, _, self.a_inf = standard_atmosphere(o["altitude"], gamma=GAMMA)
        self.dt_nd = o["dt"] * self.a_inf / o["chord"]
        self.h_nd = o["mode_amplitude"] / o["chord"]
        self.phi, self.dphi = mode_shapes(o["mode_shapes"], self.geometry.x, 1.0)
        self._info = ModelInfo(
            name="hypersonic half-diamond airfoil, OpenFOAM Euler",
            conditions=("mach",), modes=_MODES, outputs=_OUTPUTS, dt=o["dt"],
            description=(f"{100 * o['thickness']:g}% half-diamond, chord {o['chord']:g} m, {o['altitude']:g} m, "
                         f"rhoCentralFoam ({o['flux_scheme']}), {self.geometry.n_cells()} cells, "
                         f"{o['chord_cells']} chordwise, transpiration"),
            units={"mach": "1", **{m: f"multiples of h = {o['mode_amplitude']:g} m" for m in _MODES},
                   **{y: "1" for y in _OUTPUTS}},
        )

    @property
    def info(self) -> ModelInfo:
        return self._info

    def provenance(self) -> dict[str, Any]:
        settings = {k: v for k, v in self.options.as_dict().items() if k not in _NOT_PROVENANCE}
        return {"model": self.kind, "settings": settings, "solver": f"OpenFOAM rhoCentralFoam {openfoam_version()}",
                "run_version": _RUN_VERSION, "cells": self.geometry.n_cells()}

    def settle_steps(self, conditions: Mapping[str, float] | None = None) -> int:
        return int(self.options["settle"])

    def substeps(self, mach: float) -> int:
        """Solver steps per ROM step at Mach ``mach`` (Courant limit ``max_co`` on the smallest cell)."""
        limit = self.options["max_co"] * self.geometry.min_cell() / (mach + 1.0)
        return max(1, math.ceil(self.dt_nd / limit - 1e-9))

    # -- the FOM interface ---------------------------------------------------------
    def simulate(self, conditions: Mapping[str, np.ndarray], q: np.ndarray) -> np.ndarray:
        q = self._check_q(q, ndim=2)
        mach = self._check_mach(conditions, len(q))
        if np.any(mach != mach[0]):
            raise ValueError(f"{self.kind}: Mach must be constant within a run (got {mach.min():g} to {mach.max():g})")
        return self._transient(float(mach[0]), q)

    def steady(self, conditions: Mapping[str, float], q: np.ndarray) -> np.ndarray:
        """The settled outputs on the held state ``q``: mean of the last fifth of a solve from freestream.

        Always the same procedure (``base_transits`` chord transits from uniform
        freestream with the deformed wall), so a value never depends on which
        runs happen to be cached; ``q = 0`` is the base flow itself.
        """
        q = self._check_q(q, ndim=1)
        mach = float(self._check_mach(conditions, None)[0])
        if not np.any(q):
            return np.load(self._base_flow(mach) / "q0.npy")
        end = self.options["base_transits"] / mach
        with self._run_folder() as case:
            write_case(case, self.geometry, mach, end_time=end, delta_t=self.dt_nd / self.substeps(mach),
                       adjustable=True, max_co=self.options["max_co"], write_every=0, probe_every=1)
            self._write_schemes(case)
            w, w_x = self._displacement(q[None, :])
            U = wall_velocity(self.geometry, mach, np.repeat(w, 2, 0), np.repeat(w_x, 2, 0), np.zeros((2, w.shape[1])))
            write_boundary_data(case, self.geometry, np.array([0.0, 2.0 * end]), U)
            run_program(case, "blockMesh")
            _run_impulsive(case)
            _, p = read_probes(case)
            y = self._loads(mach, np.repeat(q[None, :], len(p), 0), p)
            return self._settled(case, y, f"steady solve at Mach {mach:g}, q = {q.tolist()}")

    def step_response(self, conditions: Mapping[str, float], mode: int, sign: float, n_steps: int) -> np.ndarray:
        """The response ``(n_steps, p)`` to a unit step of ``mode`` (direct, or ramped and deconvolved).

        ``Q0`` plus the step run minus the undeformed control run of the same length (:meth:`_control`).
        """
        s = int(self.options["step_ramp"])
        q = np.zeros((n_steps, len(_MODES)))
        q[:, mode] = sign * np.minimum((np.arange(n_steps) + 1.0) / s, 1.0)
        mach = float(self._check_mach(conditions, None)[0])
        offset = self.simulate({"mach": np.full(n_steps, mach)}, q) - self._control(mach, n_steps)
        q0 = np.load(self._base_flow(mach) / "q0.npy")
        return q0 + (offset if s == 1 else deconvolve_ramp(offset, s))

    def _control(self, mach: float, n_steps: int) -> np.ndarray:
        """The undeformed run ``(n_steps, p)`` continued from the base flow: what is left of its start-up drift.

        Subtracted from a step run (same start, same solver, same steps), it leaves
        the response to the step alone, well below the base flow's residual drift.
        """
        base = self._base_flow(mach)
        path = base / f"control-{n_steps}.npy"
        if not path.exists():
            with _locked(base.parent / f"{base.name}.control.lock"):
                if not path.exists():
                    y = self._transient(mach, np.zeros((n_steps, len(_MODES))))
                    tmp = base / f".control-{n_steps}-{os.getpid()}.npy"
                    np.save(tmp, y, allow_pickle=False)
                    os.replace(tmp, path)
        return np.load(path, allow_pickle=False)

    # -- runs ------------------------------------------------------------------------
    def _transient(self, mach: float, q: np.ndarray) -> np.ndarray:
        base = self._base_flow(mach)
        N, k = len(q), self.substeps(mach)
        with self._run_folder() as case:
            self._prepare(case, mach, base, end_time=N * self.dt_nd, delta_t=self.dt_nd / k, adjustable=False,
                          probe_every=k)
            Q = np.vstack([np.zeros((1, q.shape[1])), q])  # sample j at t = j dt; Q[0] = 0 is rest
            w, w_x = self._displacement(Q)
            w_t = np.diff(w, axis=0, prepend=w[:1]) / self.dt_nd  # backward difference, zero at rest
            write_boundary_data(case, self.geometry, np.arange(N + 1) * self.dt_nd, wall_velocity(
                self.geometry, mach, w, w_x, w_t))
            run_program(case, "rhoCentralFoam")
            return self._sampled_loads(case, mach, q)

    def _sampled_loads(self, case: Path, mach: float, q: np.ndarray) -> np.ndarray:
        """Outputs ``(N, p)`` of a time-accurate run: the wall pressures sampled at every ROM step ``t = (n+1) dt``."""
        N = len(q)
        t, p = read_probes(case)
        rows = np.rint(t / self.dt_nd).astype(np.int64) - 1
        keep = (rows >= 0) & (rows < N) & (np.abs(t / self.dt_nd - np.rint(t / self.dt_nd)) < 1e-6)
        y = np.full((N, len(_OUTPUTS)), np.nan)
        y[rows[keep]] = self._loads(mach, q[rows[keep]], p[keep])
        if np.isnan(y).any():
            raise OpenFoamRunError(f"{case}: the wall pressure was not sampled at every ROM step "
                                   f"({int(np.isnan(y[:, 0]).sum())} of {N} missing)", case)
        return y

    def _base_flow(self, mach: float) -> Path:
        """The converged undeformed flow at ``mach`` (a folder with the fields and ``q0.npy``), computed once."""
        o = self.options
        what = {k: o[k] for k in _BASE_FLOW_SETTINGS}
        key = hashlib.sha256(json.dumps({"base": what, "solver": openfoam_version(), "v": _RUN_VERSION, "mach": mach},
                                        sort_keys=True, default=str).encode()).hexdigest()[:24]
        root = self._work_dir() / "base" / key
        if (root / "q0.npy").exists():
            return root
        root.parent.mkdir(parents=True, exist_ok=True)
        with _locked(root.parent / f"{key}.lock"):
            if (root / "q0.npy").exists():
                return root
            case = Path(tempfile.mkdtemp(prefix=f"base-{key}-", dir=root.parent))
            end = self.options["base_transits"] / mach
            write_case(case, self.geometry, mach, end_time=end, delta_t=self.dt_nd / self.substeps(mach),
                       adjustable=True, max_co=self.options["max_co"], write_every=0, probe_every=1)
            self._write_schemes(case)
            z = np.zeros((2, self.geometry.chord_cells))
            write_boundary_data(case, self.geometry, np.array([0.0, 2.0 * end]), wall_velocity(
                self.geometry, mach, z, z, z))
            run_program(case, "blockMesh")
            _run_impulsive(case)
            _, p = read_probes(case)
            y = self._loads(mach, np.zeros((len(p), len(_MODES))), p)
            q0 = self._settled(case, y, f"undeformed steady solve at Mach {mach:g}")
            last = max((d for d in case.iterdir() if _is_time(d.name) and float(d.name) > 0), key=lambda d: float(d.name))
            fields = case / "fields"
            fields.mkdir()
            for name in ("U", "p", "T"):
                shutil.copy2(last / name, fields / name)
            shutil.rmtree(last)
            np.save(case / "q0.npy", q0, allow_pickle=False)
            (case / "provenance.json").write_text(json.dumps({**self.provenance(), "mach": mach}, indent=1, default=str))
            os.replace(case, root)
        return root

    def _prepare(self, case: Path, mach: float, base: Path, **kw) -> None:
        write_case(case, self.geometry, mach, max_co=self.options["max_co"], write_every=0, initial=base / "fields",
                   **kw)
        self._write_schemes(case)
        shutil.copytree(base / "constant" / "polyMesh", case / "constant" / "polyMesh")

    def _write_schemes(self, case: Path) -> None:
        path = case / "system" / "fvSchemes"
        path.write_text(path.read_text().replace("fluxScheme Kurganov;", f"fluxScheme {self.options['flux_scheme']};"))

    @contextmanager
    def _run_folder(self) -> Iterator[Path]:
        root = self._work_dir() / "runs"
        root.mkdir(parents=True, exist_ok=True)
        case = Path(tempfile.mkdtemp(prefix="run-", dir=root))
        yield case  # a failed run raises here and keeps its folder for inspection (its path is in the error)
        if not self.options["keep_runs"]:
            shutil.rmtree(case, ignore_errors=True)

    def _work_dir(self) -> Path:
        if self.options["work_dir"]:
            return Path(self.options["work_dir"])
        env = os.environ.get("AEROROM_OPENFOAM_DIR")
        if env:
            return Path(env)
        return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "aerorom" / "openfoam"

    # -- loads -----------------------------------------------------------------------
    def _displacement(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Surface displacement and slope ``(N, n)`` (nondimensional) of modal states ``(N, 3)``."""
        return self.h_nd * (q @ self.phi), self.h_nd * (q @ self.dphi)

    def _loads(self, mach: float, q: np.ndarray, p: np.ndarray) -> np.ndarray:
        """Outputs ``(N, 6)`` from wall pressures ``(N, 2n)`` (upper then lower faces) on the states ``q``."""
        g, n = self.geometry, self.geometry.chord_cells
        w, w_x = self._displacement(q)
        gauge = p - 1.0  # nondimensional p_inf = 1
        q_inf_c = np.full(len(p), 0.5 * GAMMA * mach * mach)
        return section_loads(g.x, g.dx, w, w_x, g.y_lower[None, :] + w, g.dy_lower[None, :] + w_x,
                             gauge[:, :n], gauge[:, n:], q_inf_c, 1.0, self.options["x_ref"], self.phi)

    def _settled(self, case: Path, y: np.ndarray, what: str) -> np.ndarray:
        """The mean of the last fifth of a steady solve's history, refused if that mean still drifts.

        The mean, not the last sample: on some meshes and Mach numbers the
        inviscid solution keeps a small limit cycle (up to ~1e-4 peak to peak in
        ``cl`` on deformed states at Mach 5-7) around a stationary mean. Settled
        means: the two halves of the last fifth have means within ``steady_tol``.
        """
        tail = y[-max(len(y) // 5, 4):]
        half = len(tail) // 2
        drift = np.abs(tail[:half].mean(axis=0) - tail[half:].mean(axis=0))
        tol = self.options["steady_tol"]
        if np.any(drift > tol):
            worst = int(np.argmax(drift / tol))
            spread = float(tail[:, worst].max() - tail[:, worst].min())
            raise OpenFoamRunError(
                f"{what} did not settle: the mean of '{_OUTPUTS[worst]}' moved by {drift[worst]:.3g} between the "
                f"halves of the last fifth (steady_tol {tol:g}; peak to peak {spread:.3g}); run longer "
                f"(base_transits) or refine; folder {case} kept", case)
        return tail.mean(axis=0)


def _run_impulsive(case: Path) -> None:
    """``rhoCentralFoam`` on a start from uniform freestream; on divergence, once more at half the Courant number.

    The impulsive start is the fragile moment (the start-up waves off a deformed
    wall); the retry is a fixed rule, so a result still depends only on its inputs.
    """
    try:
        run_program(case, "rhoCentralFoam")
    except OpenFoamRunError as first:
        control = case / "system" / "controlDict"
        text = control.read_text()
        start = text.index("maxCo ") + len("maxCo ")
        co = float(text[start:text.index(";", start)])
        control.write_text(text[:start] + f"{0.5 * co:.17g}" + text[text.index(";", start):])
        for d in case.iterdir():
            if _is_time(d.name) and float(d.name) > 0:
                shutil.rmtree(d)
        shutil.rmtree(case / "postProcessing", ignore_errors=True)
        try:
            run_program(case, "rhoCentralFoam")
        except OpenFoamRunError as second:
            raise OpenFoamRunError(f"{second} (also at max_co {0.5 * co:g}, after: {str(first).splitlines()[0]})",
                                   case, second.log) from None


def _is_time(name: str) -> bool:
    try:
        float(name)
    except ValueError:
        return False
    return True


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    with open(path, "a") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)
