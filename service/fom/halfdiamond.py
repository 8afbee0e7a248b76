"""The hypersonic half-diamond airfoil under piston theory (seed ch. 3): an
analytic full-order model of the seed's first test case, with three chordwise
modes, full (eq. 3.2) or third-order (eq. 3.3) piston theory, and the
grid-velocity impulse of a step (eq. 2.18).

Geometry (x aft along the chord, z up): flat upper surface ``z_u = 0``; lower
surface a wedge down to ``-t c`` at mid-chord and back up to the trailing edge.
Modes ``phi_k(x)`` (clamped-free beam modes by default, see :func:`mode_shapes`) move both surfaces by ``h q_k phi_k``.
The physics, formulas and limits are written out in ``docs/models.md``.
"""

from __future__ import annotations

from typing import Any, Mapping

import numpy as np

from ..options import Options
from .atmosphere import standard_atmosphere
from .interface import FullOrderModel, ModelInfo

__all__ = ["HalfDiamondPiston", "piston_gauge_pressure", "section_loads", "mode_shapes"]

_MODES = ("q1", "q2", "q3")
_OUTPUTS = ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")


def piston_gauge_pressure(v_over_a: np.ndarray, p_inf: float, gamma: float, theory: str) -> np.ndarray:
    """Piston-theory gauge pressure ``p - p_inf`` for normal-velocity ratios ``v_n / a_inf``.

    ``"full"``: eq. 3.2, ``p = p_inf (1 + (gamma-1)/2 v/a)^(2 gamma/(gamma-1))``
    with the base floored at 0 (vacuum, ``p = 0``) for strong expansions.
    ``"third-order"``: eq. 3.3, ``p - p_inf = gamma p_inf [s + (gamma+1)/4 s^2 + (gamma+1)/12 s^3]``,
    ``s = v/a``; a plain polynomial, not floored (it passes below vacuum for ``s < -1.7``
    at gamma = 1.4).
    """
    s = np.asarray(v_over_a, dtype=float)
    if theory == "full":
        base = np.maximum(1.0 + 0.5 * (gamma - 1.0) * s, 0.0)
        return p_inf * (_power(base, 2.0 * gamma / (gamma - 1.0)) - 1.0)
    if theory == "third-order":
        g1 = gamma + 1.0
        return gamma * p_inf * s * (1.0 + s * (g1 / 4.0 + s * (g1 / 12.0)))
    raise ValueError(f"piston theory must be 'full' or 'third-order', got {theory!r}")


def _power(base: np.ndarray, exponent: float) -> np.ndarray:
    """``base ** exponent``, by repeated squaring when the exponent is a small integer (7 for air)."""
    n = round(exponent)
    if abs(exponent - n) > 1e-12 or not 1 <= n <= 64:
        return base**exponent
    result, square = None, base
    while n:
        if n & 1:
            result = square if result is None else result * square
        n >>= 1
        if n:
            square = square * square
    return result


def section_loads(x: np.ndarray, dx: float, z_u: np.ndarray, dz_u: np.ndarray, z_l: np.ndarray, dz_l: np.ndarray,
                  p_u: np.ndarray, p_l: np.ndarray, q_inf_c: np.ndarray, chord: float, x_ref: float,
                  phi: np.ndarray) -> np.ndarray:
    """``(cl, cd, cm, gaf_1..k)`` per row from gauge surface pressures ``(N, P)`` at panel midpoints ``x``.

    Forces per unit span from the x-projected normals of the deformed surfaces (docs/models.md):
    upper ``dF = (p z_u', -p) dx`` at ``(x, z_u)``, lower ``dF = (-p z_l', p) dx`` at ``(x, z_l)``;
    ``cm`` nose-up about ``x_ref`` (fraction of chord); ``gaf_k = int (p_l - p_u) phi_k dx / (q c)``.
    ``q_inf_c`` is ``q_inf * chord`` per row.
    """
    fx_u, fx_l = p_u * dz_u, -p_l * dz_l
    dp = p_l - p_u
    Fx = (fx_u + fx_l).sum(axis=1) * dx
    Fz = dp.sum(axis=1) * dx
    arm = x - x_ref * chord
    My = (-(dp @ arm) + (z_u * fx_u + z_l * fx_l).sum(axis=1)) * dx  # nose-up positive
    out = np.empty((dp.shape[0], 3 + len(phi)))
    out[:, 0] = Fz / q_inf_c
    out[:, 1] = Fx / q_inf_c
    out[:, 2] = My / (q_inf_c * chord)
    q_inf_c = np.asarray(q_inf_c, dtype=np.float64)
    out[:, 3:] = (dp @ phi.T) * (dx / q_inf_c.reshape(-1, 1))
    return out


#: clamped-free beam eigenvalues beta_k c and the ratios sigma_k of the mode formula
_CANTILEVER = ((1.8751040687, 0.7340955137), (4.6940911330, 1.0184673164), (7.8547574382, 0.9992244967))


def mode_shapes(kind: str, x: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """Mode shapes ``phi_k(x)`` (max ``|phi_k| = 1``) and their slopes ``dphi_k/dx`` at ``x``, ``k = 1..3``.

    ``"cantilever"``: ``phi = cosh(bx) - cos(bx) - s (sinh(bx) - sin(bx))`` with the
    clamped-free eigenvalues ``b c``, clamped at the leading edge, scaled so the
    trailing-edge deflection is +1. ``"sine"``: ``sin(k pi x / c)``.
    """
    if kind == "sine":
        k = np.arange(1, 4)[:, None]
        return np.sin(k * np.pi * x / c), (k * np.pi / c) * np.cos(k * np.pi * x / c)
    if kind != "cantilever":
        raise ValueError(f"mode_shapes must be 'cantilever' or 'sine', got {kind!r}")
    phi, dphi = [], []
    for bc, sig in _CANTILEVER:
        b = bc / c
        bx = b * x
        f = np.cosh(bx) - np.cos(bx) - sig * (np.sinh(bx) - np.sin(bx))
        df = b * (np.sinh(bx) + np.sin(bx) - sig * (np.cosh(bx) - np.cos(bx)))
        tip = np.cosh(bc) - np.cos(bc) - sig * (np.sinh(bc) - np.sin(bc))
        phi.append(f / tip)
        dphi.append(df / tip)
    return np.array(phi), np.array(dphi)


def _positive(v: Any) -> bool:
    return v > 0


class HalfDiamondPiston(FullOrderModel):
    """2-D half-diamond airfoil, three chordwise modes, piston theory (seed ch. 3).

    Conditions ``("mach",)`` (freestream along +x, zero incidence, may vary per
    step); modes ``("q1", "q2", "q3")`` in multiples of ``mode_amplitude``;
    outputs ``("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")``.
    """

    kind = "piston-halfdiamond"
    mach_range = (1.0, float("inf"))
    mach_range_reason = "finite and > 1 (piston theory is supersonic)"

    # -- setup ------------------------------------------------------------------
    def _declare_options(self, options: Options) -> None:
        pos = dict(check=_positive, check_desc="must be > 0")
        options.declare("chord", 1.6, types=float, desc="Chord c [m].", **pos)
        options.declare(
            "thickness", 0.025, types=float,
            desc="Maximum thickness of the lower half-diamond, at mid-chord, as a fraction of chord (0 = flat plate).",
            check=lambda v: 0.0 <= v < 1.0, check_desc="must be in [0, 1)",
        )
        options.declare(
            "altitude", 27000.0, types=float,
            desc="Geometric altitude [m]; the US Standard Atmosphere 1976 gives p_inf and a_inf.",
            check=lambda v: -5000.0 <= v <= 86000.0, check_desc="must be within [-5000, 86000] m (US76)",
        )
        options.declare(
            "gamma", 1.4, types=float, desc="Ratio of specific heats.",
            check=lambda v: v > 1.0, check_desc="must be > 1",
        )
        options.declare("dt", 2e-5, types=float, desc="Time step [s].", **pos)
        options.declare(
            "n_panels", 200, types=int,
            desc="Chordwise panels per surface (midpoint rule); even, so a panel edge lies on the mid-chord kink.",
            check=lambda v: v >= 2 and v % 2 == 0, check_desc="must be an even integer >= 2",
        )
        options.declare(
            "theory", "full", types=str, values=("full", "third-order"),
            desc="Piston theory: 'full' (eq. 3.2, vacuum-floored) or 'third-order' (eq. 3.3).",
        )
        options.declare(
            "mode_amplitude", 3.2e-4, types=float,
            desc="Unit step amplitude h [m]: mode k displaces the surfaces by h q_k phi_k(x) (max |phi_k| = 1).", **pos,
        )
        options.declare(
            "mode_shapes", "cantilever", types=str, values=("cantilever", "sine"),
            desc="Chordwise mode shapes: 'cantilever' (clamped-free beam modes, clamped at the leading edge; "
            "every mode tilts the chord, so each carries steady lift) or 'sine' (sin(k pi x/c), pinned at both ends).",
        )
        options.declare("x_ref", 0.25, types=float, desc="Moment reference point, fraction of chord (cm nose-up positive).")
        options.declare(
            "settle", 50, types=int, desc="Steps after which a step response counts as settled.",
            check=lambda v: v >= 1, check_desc="must be an integer >= 1",
        )

    def _setup(self) -> None:
        o = self.options
        c, t, n = o["chord"], o["thickness"], o["n_panels"]
        self.gamma = o["gamma"]
        self.T_inf, self.p_inf, self.rho_inf, self.a_inf = standard_atmosphere(o["altitude"], gamma=self.gamma)
        self.dx = c / n
        self.x = (np.arange(n) + 0.5) * self.dx  # panel midpoints
        front = self.x <= 0.5 * c
        self.z_lower0 = np.where(front, -t * c * (self.x / (0.5 * c)), -t * c * (2.0 - self.x / (0.5 * c)))
        self.dz_lower0 = np.where(front, -2.0 * t, 2.0 * t)
        self.phi, self.dphi = mode_shapes(o["mode_shapes"], self.x, c)  # (3, P), slopes analytic at midpoints
        self._info = ModelInfo(
            name="hypersonic half-diamond airfoil, piston theory",
            conditions=("mach",),
            modes=_MODES,
            outputs=_OUTPUTS,
            dt=o["dt"],
            description=(
                f"{100 * t:g}% thick half-diamond, chord {c:g} m, {o['altitude']:g} m altitude "
                f"(p_inf {self.p_inf:.1f} Pa, a_inf {self.a_inf:.2f} m/s), {o['theory']} piston theory, "
                f"{n} panels per surface"
            ),
            units={
                "mach": "1",
                **{m: f"multiples of h = {o['mode_amplitude']:g} m" for m in _MODES},
                **{y: "1" for y in _OUTPUTS},
            },
        )

    @property
    def info(self) -> ModelInfo:
        return self._info

    # -- the FOM interface -------------------------------------------------------
    def simulate(self, conditions: Mapping[str, np.ndarray], q: np.ndarray) -> np.ndarray:
        """Time history ``(N, 6)``; vectorized over steps and panels.

        Modal velocity by backward difference from rest, ``q_dot[n] = (q[n] - q[n-1]) / dt``
        with ``q[-1] = 0``: a step gives the grid-velocity impulse of eq. 2.18 at ``n = 0``.
        """
        q = self._check_q(q, ndim=2)
        mach = self._check_mach(conditions, len(q))
        qdot = np.diff(q, axis=0, prepend=np.zeros((1, q.shape[1]))) / self.options["dt"]
        return self._loads(mach, q, qdot)

    def steady(self, conditions: Mapping[str, float], q: np.ndarray) -> np.ndarray:
        """Outputs ``(6,)`` on the held deformed state ``q`` (``q_dot = 0``)."""
        q = self._check_q(q, ndim=1)[None, :]
        mach = self._check_mach(conditions, None)
        return self._loads(mach, q, np.zeros_like(q))[0]

    def settle_steps(self, conditions: Mapping[str, float] | None = None) -> int:
        """Piston theory has no memory beyond the one-step velocity impulse: option ``settle``."""
        return int(self.options["settle"])

    def steady_pressures(self, mach: float, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(x, p_upper, p_lower)``: panel midpoints [m] and absolute surface pressures [Pa] on a held state."""
        q = self._check_q(q, ndim=1)[None, :]
        m = self._check_mach({"mach": mach}, None)
        with np.errstate(over="ignore", invalid="ignore"):
            _, _, _, _, p_u, p_l = self._surface(m, q, np.zeros_like(q))
        return self.x.copy(), p_u[0] + self.p_inf, p_l[0] + self.p_inf

    # -- physics ---------------------------------------------------------------
    def _surface(self, mach: np.ndarray, q: np.ndarray, qdot: np.ndarray):
        """Deformed surfaces, slopes and gauge pressures, each ``(N, P)``."""
        h = self.options["mode_amplitude"]
        w = h * (q @ self.phi)
        w_x = h * (q @ self.dphi)
        w_t = h * (qdot @ self.phi)
        U = (mach * self.a_inf)[:, None]
        z_u, dz_u = w, w_x
        z_l, dz_l = self.z_lower0 + w, self.dz_lower0 + w_x
        v_u = w_t + U * dz_u  # > 0: the upper surface moves into the fluid above
        v_l = -(w_t + U * dz_l)  # > 0: the lower surface moves into the fluid below
        theory, a = self.options["theory"], self.a_inf
        p_u = piston_gauge_pressure(v_u / a, self.p_inf, self.gamma, theory)
        p_l = piston_gauge_pressure(v_l / a, self.p_inf, self.gamma, theory)
        return z_u, dz_u, z_l, dz_l, p_u, p_l

    def _loads(self, mach: np.ndarray, q: np.ndarray, qdot: np.ndarray) -> np.ndarray:
        o = self.options
        c = o["chord"]
        with np.errstate(over="ignore", invalid="ignore"):
            z_u, dz_u, z_l, dz_l, p_u, p_l = self._surface(mach, q, qdot)
            q_inf_c = 0.5 * self.gamma * self.p_inf * mach**2 * c
            out = section_loads(self.x, self.dx, z_u, dz_u, z_l, dz_l, p_u, p_l, q_inf_c, c, o["x_ref"], self.phi)
        if not np.all(np.isfinite(out)):
            raise ValueError(
                "piston-halfdiamond: the loads overflowed (non-finite); the modal inputs or Mach numbers are far "
                f"beyond any physical range (max |q| {np.max(np.abs(q)):.3g}, max Mach {np.max(mach):.3g})"
            )
        return out

