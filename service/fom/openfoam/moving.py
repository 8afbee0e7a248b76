"""The same airfoil with the mesh moved instead of transpiration: ``rhoCentralDyMFoam``, for cross-checks.

The airfoil patch's points follow the modal displacement (``pointDisplacement``
mapped from ``constant/boundaryData``, the interior by a uniform-diffusivity
Laplacian), the wall velocity is the same re-projected condition as the
transpiration model's (the flux relative to the moving face is then the wall's
own normal motion), and the loads are integrated the same way. About five times
the cost of transpiration; no steady solve of its own (``steady`` returns
``None`` for a deformed state, so builders fall back to ramp-and-hold, seed fig. 2.8).
"""

from __future__ import annotations

from pathlib import Path
from typing import Mapping

import numpy as np

from ..halfdiamond import mode_shapes
from .case import _foam, _time_name, _vector_list, wall_velocity
from .model import OpenFoamHalfDiamond
from .solver import run_program

__all__ = ["OpenFoamHalfDiamondMovingMesh"]

_DYNAMIC_MESH = """dynamicFvMesh dynamicMotionSolverFvMesh;
motionSolverLibs (fvMotionSolvers);
motionSolver displacementLaplacian;
displacementLaplacianCoeffs { diffusivity uniform; }
"""


class OpenFoamHalfDiamondMovingMesh(OpenFoamHalfDiamond):
    """:class:`OpenFoamHalfDiamond` with mesh motion (``rhoCentralDyMFoam``) in place of transpiration."""

    kind = "openfoam-halfdiamond-moving-mesh"

    def steady(self, conditions: Mapping[str, float], q: np.ndarray):
        q = self._check_q(q, ndim=1)
        if not np.any(q):
            return super().steady(conditions, q)  # the undeformed base flow is the same
        return None

    def _vertex_x(self) -> np.ndarray:
        return np.arange(self.geometry.chord_cells + 1) / self.geometry.chord_cells

    def _transient(self, mach: float, q: np.ndarray) -> np.ndarray:
        g = self.geometry
        base = self._base_flow(mach)
        N, k = len(q), self.substeps(mach)
        with self._run_folder() as case:
            self._prepare(case, mach, base, end_time=N * self.dt_nd, delta_t=self.dt_nd / k, adjustable=False,
                          probe_every=k)
            (case / "constant" / "dynamicMeshDict").write_text(
                _foam("dictionary", "constant", "dynamicMeshDict", _DYNAMIC_MESH))
            sol = case / "system" / "fvSolution"
            sol.write_text(sol.read_text().replace(
                '"(U|e)"', 'cellDisplacement { solver PCG; preconditioner DIC; tolerance 1e-10; relTol 0; }\n    "(U|e)"'))
            fixed = "type fixedValue;\nvalue uniform (0 0 0);"
            body = ["dimensions [0 1 0 0 0 0 0];", "internalField uniform (0 0 0);", "boundaryField", "{"]
            for patch, spec in {"inlet": fixed, "outlet": fixed, "top": fixed, "bottom": fixed,
                                "airfoil": "type timeVaryingMappedFixedValue;\nmapMethod nearest;\noffset (0 0 0);\n"
                                           "setAverage off;\nvalue uniform (0 0 0);",
                                "frontAndBack": "type empty;"}.items():
                body += [f"    {patch}", "    {", *("        " + s for s in spec.splitlines()), "    }"]
            body += ["}", ""]
            (case / "0" / "pointDisplacement").write_text(_foam("pointVectorField", "0", "pointDisplacement",
                                                                "\n".join(body)))
            Q = np.vstack([np.zeros((1, q.shape[1])), q])
            w, w_x = self._displacement(Q)
            w_t = np.diff(w, axis=0, prepend=w[:1]) / self.dt_nd
            U = wall_velocity(g, mach, w, w_x, w_t)  # (N+1, 2n, 3) at the face centres
            xv = self._vertex_x()
            phi_v, _ = mode_shapes(self.options["mode_shapes"], xv, 1.0)
            w_v = self.h_nd * (Q @ phi_v)  # (N+1, n+1) at the vertices
            y_lo = np.where(xv <= 0.5, -2.0 * g.thickness * xv, -2.0 * g.thickness * (1.0 - xv))
            verts = np.vstack([np.column_stack([xv, np.zeros_like(xv), np.full_like(xv, z)]) for z in (0.0, 0.1)]
                              + [np.column_stack([xv, y_lo, np.full_like(xv, z)]) for z in (0.0, 0.1)])
            points = np.vstack([g.wall_points(), verts])  # one list: face centres for U, vertices for the motion
            root = case / "constant" / "boundaryData" / "airfoil"
            root.mkdir(parents=True, exist_ok=True)
            (root / "points").write_text(_vector_list(points))
            n_faces, n_verts = len(g.wall_points()), len(verts)
            w_faces = np.concatenate([w, w], axis=1)
            for j, t in enumerate(np.arange(N + 1) * self.dt_nd):
                d = root / _time_name(t)
                d.mkdir()
                u = np.zeros((n_faces + n_verts, 3))
                u[:n_faces] = U[j]
                disp = np.zeros((n_faces + n_verts, 3))
                disp[:n_faces, 1] = w_faces[j]
                disp[n_faces:, 1] = np.tile(w_v[j], 4)
                (d / "U").write_text(_vector_list(u))
                (d / "pointDisplacement").write_text(_vector_list(disp))
            run_program(case, "rhoCentralDyMFoam")
            return self._sampled_loads(case, mach, q)
