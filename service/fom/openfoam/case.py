"""OpenFOAM case files for the 2-D half-diamond airfoil: mesh, dictionaries, transpiration boundary data.

Everything is nondimensional: chord 1, freestream speed of sound 1, ``p_inf = 1``,
``T_inf = 1``, ``rho_inf = gamma`` (the normalized gas of ``../shared/openfoam-notes.md``:
``molWeight 11640.3; Cp 2.5`` gives ``R = 1/gamma`` and ``gamma = 1.4``). The Euler
equations have no Reynolds number, so physical time and length scale out exactly:
``t* = t a_inf / c``, ``x* = x / c``.

Geometry in the x-y plane (x aft along the chord, y up), one cell in z (``empty``):
flat upper surface ``y = 0``; lower surface a wedge from the leading edge to
``-t`` at mid-chord and back to the trailing edge. Seven blocks: upstream,
upper, front and rear lower, downstream. Along the chord the cells are uniform,
so the airfoil faces sit at the panel midpoints ``x_i = (i + 1/2)/n``, the same
points the piston model integrates on.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["CaseGeometry", "write_case", "wall_velocity", "write_boundary_data", "GAMMA"]

GAMMA = 1.4
_HEADER = """FoamFile
{{
    version     2.0;
    format      ascii;
    class       {cls};
    location    "{loc}";
    object      {obj};
}}
"""


def _foam(cls: str, loc: str, obj: str, body: str) -> str:
    return _HEADER.format(cls=cls, loc=loc, obj=obj) + body


@dataclass(frozen=True)
class CaseGeometry:
    """The mesh: ``chord_cells`` along the chord, ``normal_cells`` above and below, graded to the wall."""

    thickness: float = 0.025
    chord_cells: int = 100
    normal_cells: int = 24
    wall_cell: float = 0.01  # first cell height at the wall, in chords
    height: float = 0.4  # domain half-height, chords
    upstream: float = 0.05  # domain start ahead of the leading edge, chords
    downstream: float = 0.15  # domain end behind the trailing edge, chords

    def __post_init__(self):
        if self.chord_cells < 4 or self.chord_cells % 2:
            raise ValueError(f"chord_cells must be an even integer >= 4, got {self.chord_cells}")
        if self.normal_cells < 4:
            raise ValueError(f"normal_cells must be >= 4, got {self.normal_cells}")
        if not 0 <= self.thickness < 0.2:
            raise ValueError(f"thickness must be in [0, 0.2), got {self.thickness}")
        if not 0 < self.wall_cell < self.height / self.normal_cells:
            raise ValueError(
                f"wall_cell must be in (0, height/normal_cells = {self.height / self.normal_cells:g}), "
                f"got {self.wall_cell}"
            )

    @property
    def dx(self) -> float:
        return 1.0 / self.chord_cells

    @property
    def x(self) -> np.ndarray:
        """Chordwise face midpoints ``(n,)`` of the airfoil panels."""
        return (np.arange(self.chord_cells) + 0.5) * self.dx

    @property
    def y_lower(self) -> np.ndarray:
        x, t = self.x, self.thickness
        return np.where(x <= 0.5, -2.0 * t * x, -2.0 * t * (1.0 - x))

    @property
    def dy_lower(self) -> np.ndarray:
        return np.where(self.x <= 0.5, -2.0 * self.thickness, 2.0 * self.thickness)

    def grading(self) -> float:
        """Expansion ratio (last/first cell) of ``normal_cells`` cells over ``height`` starting at ``wall_cell``."""
        n, H, d = self.normal_cells, self.height, self.wall_cell
        lo, hi = 1.0, 1e3  # common ratio r: d (r^n - 1)/(r - 1) = H
        for _ in range(200):
            r = 0.5 * (lo + hi)
            total = d * n if r == 1.0 else d * (r**n - 1.0) / (r - 1.0)
            lo, hi = (r, hi) if total < H else (lo, r)
        return float(r ** (n - 1))

    def n_cells(self) -> int:
        nu, nd = self._stream_cells()
        return (nu + self.chord_cells + nd) * 2 * self.normal_cells

    def _stream_cells(self) -> tuple[int, int]:
        return max(2, round(self.upstream / self.dx)), max(2, round(self.downstream / (2 * self.dx)))

    def min_cell(self) -> float:
        return min(self.dx, self.wall_cell)

    def block_mesh_dict(self) -> str:
        t, H, xu, xd = self.thickness, self.height, -self.upstream, 1.0 + self.downstream
        pts2 = [(xu, -H), (0, -H), (0.5, -H), (1, -H), (xd, -H),
                (xu, 0), (0, 0), (0.5, -t), (1, 0), (xd, 0),
                (xu, H), (0, H), (0.5, H), (1, H), (xd, H),
                (0.5, 0)]
        z = 0.1
        verts = [(x, y, 0.0) for x, y in pts2] + [(x, y, z) for x, y in pts2]
        o = len(pts2)
        nu, nd = self._stream_cells()
        nc2, ny = self.chord_cells // 2, self.normal_cells
        g = self.grading()
        blocks = [  # (a b c d) counter-clockwise from +z, nx, grading towards the wall in y
            ((0, 1, 6, 5), nu, 1.0 / g), ((5, 6, 11, 10), nu, g),
            ((1, 2, 7, 6), nc2, 1.0 / g), ((2, 3, 8, 7), nc2, 1.0 / g),
            ((6, 15, 12, 11), nc2, g), ((15, 8, 13, 12), nc2, g),
            ((3, 4, 9, 8), nd, 1.0 / g), ((8, 9, 14, 13), nd, g),
        ]

        def face(a, b):
            return f"({a} {b} {b + o} {a + o})"

        patches = {
            "inlet": ("patch", [(0, 5), (5, 10)]),
            "outlet": ("patch", [(4, 9), (9, 14)]),
            "bottom": ("patch", [(0, 1), (1, 2), (2, 3), (3, 4)]),
            "top": ("patch", [(10, 11), (11, 12), (12, 13), (13, 14)]),
            "airfoil": ("wall", [(6, 15), (15, 8), (6, 7), (7, 8)]),
        }
        lines = ["convertToMeters 1;", "", "vertices", "("]
        lines += [f"    ({x:.17g} {y:.17g} {zz:.17g})" for x, y, zz in verts]
        lines += [");", "", "blocks", "("]
        for (a, b, c, d), nx, gy in blocks:
            lines.append(f"    hex ({a} {b} {c} {d} {a + o} {b + o} {c + o} {d + o}) ({nx} {ny} 1) "
                         f"simpleGrading (1 {gy:.17g} 1)")
        lines += [");", "", "edges ();", "", "boundary", "("]
        for name, (kind, segs) in patches.items():
            lines += [f"    {name}", "    {", f"        type {kind};", "        faces", "        ("]
            lines += [f"            {face(a, b)}" for a, b in segs]
            lines += ["        );", "    }"]
        lines += ["    frontAndBack", "    {", "        type empty;", "        faces", "        ("]
        for (a, b, c, d), _, _ in blocks:
            lines += [f"            ({a} {d} {c} {b})", f"            ({a + o} {b + o} {c + o} {d + o})"]
        lines += ["        );", "    }", ");", "", "mergePatchPairs ();", ""]
        return _foam("dictionary", "system", "blockMeshDict", "\n".join(lines))

    def wall_points(self) -> np.ndarray:
        """Airfoil face centres ``(2n, 3)``: the upper faces, then the lower ones, both from the leading edge."""
        x = self.x
        up = np.column_stack([x, np.zeros_like(x), np.full_like(x, 0.05)])
        lo = np.column_stack([x, self.y_lower, np.full_like(x, 0.05)])
        return np.vstack([up, lo])


def wall_velocity(geom: CaseGeometry, mach: float, w: np.ndarray, w_x: np.ndarray, w_t: np.ndarray) -> np.ndarray:
    """Transpiration wall velocity ``(N, 2n, 3)`` for surface displacements ``w`` (same on both surfaces).

    The freestream's part tangential to the *deformed* surface plus the wall's
    normal velocity (openfoam-notes): with slope ``s``, ``U_w = M (1, s)/(1 + s^2)
    + w_t (-s, 1)/(1 + s^2)``, so that on the undeformed face the normal flux is
    ``M w_x + w_t`` to first order, the linearized transpiration condition.
    ``w``, ``w_x``, ``w_t`` are ``(N, n)`` (per chordwise panel, nondimensional).
    """
    s = np.concatenate([w_x, geom.dy_lower[None, :] + w_x], axis=1)
    wt = np.concatenate([w_t, w_t], axis=1)
    inv = 1.0 / (1.0 + s * s)
    out = np.zeros(s.shape + (3,))
    out[..., 0] = (mach - wt * s) * inv
    out[..., 1] = (mach * s + wt) * inv
    return out


def _vector_list(v: np.ndarray) -> str:
    rows = "\n".join(f"({a:.12g} {b:.12g} {c:.12g})" for a, b, c in v)
    return f"{len(v)}\n(\n{rows}\n)\n"


def write_boundary_data(case: Path, geom: CaseGeometry, times: np.ndarray, velocity: np.ndarray) -> None:
    """``constant/boundaryData/airfoil``: the face-centre points and one folder of ``U`` per sample time."""
    root = case / "constant" / "boundaryData" / "airfoil"
    root.mkdir(parents=True, exist_ok=True)
    (root / "points").write_text(_vector_list(geom.wall_points()))
    for t, v in zip(times, velocity):
        d = root / _time_name(t)
        d.mkdir(exist_ok=True)
        (d / "U").write_text(_vector_list(v))


def _time_name(t: float) -> str:
    return f"{t:.12g}"


def _field(cls: str, name: str, dims: str, internal: str, boundary: dict[str, str]) -> str:
    body = [f"dimensions {dims};", f"internalField {internal};", "boundaryField", "{"]
    for patch, spec in boundary.items():
        body += [f"    {patch}", "    {", *("        " + line for line in spec.strip().splitlines()), "    }"]
    body += ["    frontAndBack", "    {", "        type empty;", "    }", "}", ""]
    return _foam(cls, "0", name, "\n".join(body))


def write_case(case: Path, geom: CaseGeometry, mach: float, *, end_time: float, delta_t: float,
               adjustable: bool, max_co: float, write_every: int, probe_every: int,
               initial: Path | None = None) -> None:
    """Every dictionary of a run at Mach ``mach``; ``initial`` is a folder of fields to start from.

    The airfoil patch takes ``U`` from ``constant/boundaryData`` (transpiration);
    wall pressures are sampled at the face centres every ``probe_every`` steps
    (``patchProbes``), fields written every ``write_every`` steps (0: at the end only).
    """
    (case / "system").mkdir(parents=True, exist_ok=True)
    (case / "constant").mkdir(exist_ok=True)
    (case / "0").mkdir(exist_ok=True)
    (case / "system" / "blockMeshDict").write_text(geom.block_mesh_dict())
    probes = "\n".join(f"            ({x:.17g} {y:.17g} {z:.17g})" for x, y, z in geom.wall_points())
    write_control = (f"writeControl timeStep;\nwriteInterval {write_every};" if write_every else
                     f"writeControl {'adjustableRunTime' if adjustable else 'runTime'};\nwriteInterval {end_time:.17g};")
    control = f"""application rhoCentralFoam;
startFrom startTime;
startTime 0;
stopAt endTime;
endTime {end_time:.17g};
deltaT {delta_t:.17g};
{write_control}
purgeWrite 1;
writeFormat binary;
writePrecision 17;
writeCompression off;
timeFormat general;
timePrecision 12;
runTimeModifiable false;
adjustTimeStep {"yes" if adjustable else "no"};
maxCo {max_co:.17g};
maxDeltaT 1;

functions
{{
    wallPressure
    {{
        type patchProbes;
        libs (sampling);
        patches (airfoil);
        writeControl timeStep;
        writeInterval {probe_every};
        fields (p);
        probeLocations
        (
{probes}
        );
    }}
}}
"""
    (case / "system" / "controlDict").write_text(_foam("dictionary", "system", "controlDict", control))
    (case / "system" / "fvSchemes").write_text(_foam("dictionary", "system", "fvSchemes", """fluxScheme Kurganov;
ddtSchemes { default Euler; }
gradSchemes { default Gauss linear; }
divSchemes { default none; div(tauMC) Gauss linear; }
laplacianSchemes { default Gauss linear corrected; }
interpolationSchemes
{
    default linear;
    reconstruct(rho) vanLeer;
    reconstruct(U) vanLeerV;
    reconstruct(T) vanLeer;
}
snGradSchemes { default corrected; }
"""))
    (case / "system" / "fvSolution").write_text(_foam("dictionary", "system", "fvSolution", """solvers
{
    "(rho|rhoU|rhoE)" { solver diagonal; }
    "(U|e)" { solver smoothSolver; smoother GaussSeidel; nSweeps 2; tolerance 1e-09; relTol 0.01; }
}
"""))
    (case / "constant" / "thermophysicalProperties").write_text(_foam(
        "dictionary", "constant", "thermophysicalProperties", """thermoType
{
    type hePsiThermo;
    mixture pureMixture;
    transport const;
    thermo hConst;
    equationOfState perfectGas;
    specie specie;
    energy sensibleInternalEnergy;
}
mixture
{
    specie { molWeight 11640.3; }
    thermodynamics { Cp 2.5; Hf 0; }
    transport { mu 0; Pr 1; }
}
"""))
    (case / "constant" / "turbulenceProperties").write_text(_foam(
        "dictionary", "constant", "turbulenceProperties", "simulationType laminar;\n"))
    u_inf = f"uniform ({mach:.17g} 0 0)"
    free = "type zeroGradient;"
    wall_u = """type timeVaryingMappedFixedValue;
mapMethod nearest;
offset (0 0 0);
setAverage off;
""" + f"value {u_inf};"
    if initial is not None:
        for name in ("U", "p", "T"):  # the airfoil U there is mapped too: it reads this run's boundaryData
            (case / "0" / name).write_bytes((initial / name).read_bytes())
        return
    (case / "0" / "U").write_text(_field("volVectorField", "U", "[0 1 -1 0 0 0 0]", u_inf, {
        "inlet": f"type fixedValue;\nvalue {u_inf};", "outlet": free, "top": free, "bottom": free,
        "airfoil": wall_u}))
    (case / "0" / "p").write_text(_field("volScalarField", "p", "[1 -1 -2 0 0 0 0]", "uniform 1", {
        "inlet": "type fixedValue;\nvalue uniform 1;", "outlet": free, "top": free, "bottom": free,
        "airfoil": free}))
    (case / "0" / "T").write_text(_field("volScalarField", "T", "[0 0 0 1 0 0 0]", "uniform 1", {
        "inlet": "type fixedValue;\nvalue uniform 1;", "outlet": free, "top": free, "bottom": free,
        "airfoil": free}))
