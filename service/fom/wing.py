"""A 3-D wing REFERENCE model (not CFD) for seed chapters 4-5: an AGARD
445.6-like planform, three analytic elastic modes, strip theory with
compressible indicial aerodynamics (memory whose length depends on Mach) and
nonlinear steady section loads (lift saturation, drag rise near Mach 1).

Pipeline per time step ``n`` (every strip at once, ``j = 1..J``):

1. modal state -> quasi-steady incidence of each strip from the chordwise
   slopes and surface velocities, thin-airfoil weighted (the 3/4-chord rule
   for a rigid chord): ``alpha_raw = alpha0 + q S + (q_dot R) / U``;
2. spanwise coupling of the circulatory part, ``alpha_c = G alpha_raw``;
3. indicial lag (exact exponential recursion): two circulatory lag states
   give the effective incidence ``alpha_e = alpha_c - x1 - x2``; one
   impulsive (piston) state ``x3`` gives the noncirculatory load;
4. nonlinear steady section curves at ``alpha_e`` plus the impulsive lift,
   summed over strips into ``cl, cd, cm`` and generalized forces.

Held inputs settle on exactly the steady section curves (:meth:`AgardWing.steady`).
The equations, constants and limits are written out in ``docs/models.md``
(section "3-D wing reference model").
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..options import Options
from .atmosphere import standard_atmosphere
from .interface import FullOrderModel, ModelInfo

__all__ = [
    "AgardWing",
    "MODE_FREQUENCIES_HZ",
    "beta2_regularized",
    "sweep_compressibility",
    "lift_slope",
    "saturation_angle",
    "zero_lift_drag",
    "lift_drag_factor",
    "ac_fraction",
    "impulsive_slope",
]

_MODES = ("q1", "q2", "q3")
_OUTPUTS = ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")

#: natural frequencies of the AGARD 445.6 modes the shapes stand for (seed fig. 4.2); informational only:
#: the aerodynamics is driven by prescribed modal motion, so they enter no equation of the model
MODE_FREQUENCIES_HZ = (9.6, 38.2, 48.2)

# -- indicial constants (Leishman 1988, compressible; docs/models.md) ------------------------------
A1, A2 = 0.3, 0.7  # circulatory lag weights (A1 + A2 = 1: the circulation starts from zero)
B1, B2 = 0.14, 0.53  # lag rates per semi-chord travelled, scaled by beta_m^2 (AgardWing.time_constants)
KAPPA_I = 1.5  # impulsive decay: tau_I = KAPPA_I c / (a (1 + M)), acoustic waves leaving the chord

# -- steady section-curve constants ---------------------------------------------------------------
CD_FRICTION = 0.005  # skin-friction drag (a constant; the model has no boundary layer)
OSWALD_E = 0.9  # span efficiency of the subsonic induced drag
WAVE_C = 4.0  # wave-drag coefficient: cd_w -> WAVE_C t^2 / beta far from Mach 1
WAVE_MDD, WAVE_WIDTH, WAVE_EPS = 0.95, 0.03, 0.2  # drag-divergence Mach, rise width, regularization
SEP_DX = 0.15  # aft shift (chords) of the lift lost to saturation: the nose-down stall moment


def _sigmoid(z: Any) -> Any:
    """Logistic ``1 / (1 + exp(-z))`` without overflow."""
    return 0.5 * (1.0 + np.tanh(0.5 * np.asarray(z, dtype=float)))


def beta2_regularized(mach: Any, eps: float) -> Any:
    """``sqrt((1 - M^2)^2 + eps^2)``: ``|1 - M^2|`` away from Mach 1, never below ``eps``."""
    m2 = np.asarray(mach, dtype=float) ** 2
    return np.sqrt((1.0 - m2) ** 2 + eps * eps)


def sweep_compressibility(mach: Any, tan_half_chord_sweep: float, eps: float) -> Any:
    """``B^2 = k(M) beta~^2 + tan^2 L_c/2``: the compressibility bracket of the DATCOM lift slope.

    ``k`` rises smoothly from 1 (subsonic) to ``pi^2 / 4`` (supersonic) through Mach 1. Subsonic,
    ``cos^2 L B^2 = 1 - M^2 cos^2 L`` is the ``beta^2`` of the Mach number normal to the sweep
    (simple sweep theory); with the regularized ``beta~^2`` it stays positive at and beyond Mach 1.
    """
    m = np.asarray(mach, dtype=float)
    k = 1.0 + (math.pi**2 / 4.0 - 1.0) * _sigmoid((m - 1.0) / 0.05)
    return k * beta2_regularized(m, eps) + tan_half_chord_sweep**2


def lift_slope(mach: Any, aspect_ratio: float, tan_half_chord_sweep: float, eps: float) -> Any:
    """Wing lift-curve slope [1/rad], every regime (DATCOM form, regularized; docs/models.md).

    ``a = 2 pi A / (2 + sqrt(4 + A^2 B^2))`` with ``B^2`` from :func:`sweep_compressibility`:
    subsonic the DATCOM/Helmbold formula, whose large-``A`` limit is simple sweep theory
    ``2 pi cos L / sqrt(1 - M^2 cos^2 L)``; supersonic the factor ``pi^2 / 4`` turns the
    large-``A`` limit into Ackeret's ``4 / sqrt(M^2 - 1)``.
    """
    A = aspect_ratio
    return 2.0 * math.pi * A / (2.0 + np.sqrt(4.0 + A * A * sweep_compressibility(mach, tan_half_chord_sweep, eps)))


def saturation_angle(mach: Any) -> Any:
    """Lift saturation angle ``alpha_s(M)`` [rad] of ``cl = a alpha_s tanh(alpha / alpha_s)``.

    0.20 rad subsonic, a transonic dip to about 0.13 near Mach 1 (shock-induced separation),
    0.35 rad supersonic (attached supersonic flow stays linear longer).
    """
    m = np.asarray(mach, dtype=float)
    return 0.20 + 0.15 * _sigmoid((m - 1.15) / 0.08) - 0.08 * np.exp(-(((m - 1.0) / 0.08) ** 2))


def zero_lift_drag(mach: Any, thickness: float) -> Any:
    """``cd0(M) = cd_f + WAVE_C t^2 sigmoid((M - M_dd)/w) / ((1 - M^2)^2 + eps_w^2)^(1/4)``.

    Friction plus a regularized wave drag: negligible below 0.85, divergence at about
    0.92-0.95, a finite peak near Mach 1.03, then the linear-theory ``t^2 / beta`` decay.
    """
    m = np.asarray(mach, dtype=float)
    rise = _sigmoid((m - WAVE_MDD) / WAVE_WIDTH)
    return CD_FRICTION + WAVE_C * thickness**2 * rise / ((1.0 - m * m) ** 2 + WAVE_EPS**2) ** 0.25


def lift_drag_factor(mach: Any, slope: Any, aspect_ratio: float) -> Any:
    """``k(M)`` of the lift-dependent drag ``k cl^2``: induced ``1/(pi A e)`` subsonic, ``1/a`` (no leading-edge
    suction, the supersonic wave drag due to lift) above Mach 1, blended smoothly through Mach 1."""
    s = _sigmoid((np.asarray(mach, dtype=float) - 1.0) / 0.05)
    return (1.0 - s) / (math.pi * aspect_ratio * OSWALD_E) + s / slope


def ac_fraction(mach: Any) -> Any:
    """Chordwise aerodynamic centre, fraction of chord: 1/4 subsonic, moving smoothly to 1/2 supersonic."""
    return 0.25 + 0.25 * _sigmoid((np.asarray(mach, dtype=float) - 1.02) / 0.06)


def impulsive_slope(mach: Any) -> Any:
    """Piston-theory impulsive lift per radian at the step instant, ``4 / M``."""
    return 4.0 / np.asarray(mach, dtype=float)


#: clamped-free beam eigenvalues beta_k L and ratios sigma_k, modes 1 and 2
_BEAM = ((1.8751040687, 0.7340955137), (4.6940911330, 1.0184673164))


def _beam(k: int, xi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Cantilever bending mode ``k`` (0 or 1) and its ``xi``-derivative, clamped at ``xi = 0``, free at 1.

    Zero for ``xi < 0`` (C1: the mode and its slope vanish at the clamp); continued linearly past
    the free end (zero moment and shear there, so the continuation is C3).
    """
    bl, sg = _BEAM[k]

    def f(z):
        return np.cosh(bl * z) - np.cos(bl * z) - sg * (np.sinh(bl * z) - np.sin(bl * z))

    def df(z):
        return bl * (np.sinh(bl * z) + np.sin(bl * z) - sg * (np.cosh(bl * z) - np.cos(bl * z)))

    z = np.clip(xi, 0.0, 1.0)
    val, der = f(z), df(z)
    past = xi > 1.0
    val = np.where(past, f(1.0) + df(1.0) * (xi - 1.0), val)
    der = np.where(past, df(1.0), der)
    inside = xi >= 0.0
    return np.where(inside, val, 0.0), np.where(inside, der, 0.0)


def _positive(v: Any) -> bool:
    return v > 0


class AgardWing(FullOrderModel):
    """AGARD 445.6-like wing, three modes, strip theory with Mach-dependent indicial memory (reference model).

    Conditions ``("mach",)`` (may vary per step), modes ``("q1", "q2", "q3")`` = first bending,
    first torsion, second bending in multiples of ``mode_amplitude``; outputs
    ``("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")`` on the semi-span area ``S`` and the mean
    aerodynamic chord, moments about the MAC quarter chord.
    """

    kind = "agard-wing"
    mach_range = (0.1, 5.0)
    mach_range_reason = "within (0.1, 5] (the model is calibrated for 0.3-3)"

    # -- setup ------------------------------------------------------------------
    def _declare_options(self, options: Options) -> None:
        pos = dict(check=_positive, check_desc="must be > 0")
        options.declare("root_chord", 0.559, types=float, desc="Root chord c_r [m] (AGARD 445.6: 1.833 ft).", **pos)
        options.declare("semi_span", 0.762, types=float, desc="Semi-span b [m] (AGARD 445.6: 2.5 ft).", **pos)
        options.declare(
            "taper", 0.66, types=float, desc="Taper ratio c_tip / c_root.",
            check=lambda v: 0 < v <= 1, check_desc="must be in (0, 1]",
        )
        options.declare(
            "sweep", 45.0, types=float, desc="Quarter-chord sweep [deg].",
            check=lambda v: 0 <= v < 70, check_desc="must be in [0, 70) deg",
        )
        options.declare(
            "thickness", 0.04, types=float, desc="Section thickness ratio t/c (symmetric section; sets the wave drag).",
            check=lambda v: 0 <= v < 0.2, check_desc="must be in [0, 0.2)",
        )
        options.declare(
            "elastic_axis", 0.4, types=float,
            desc="Elastic axis, fraction of local chord: the torsion axis and the swept bending-beam axis.",
            check=lambda v: 0 < v < 1, check_desc="must be in (0, 1)",
        )
        options.declare(
            "altitude", 5000.0, types=float,
            desc="Geometric altitude [m] (US Standard Atmosphere 1976 speed of sound; the seed ran at ~5 km).",
            check=lambda v: -5000.0 <= v <= 86000.0, check_desc="must be within [-5000, 86000] m (US76)",
        )
        options.declare(
            "dt", 1e-3, types=float,
            desc="Time step [s]: ~21 steps per period of the 48 Hz mode; circulatory time constants 0.05-22 ms.", **pos,
        )
        options.declare(
            "n_strips", 44, types=int, desc="Spanwise strips of equal width (44 = 4 per Method-of-Segments segment).",
            check=lambda v: v >= 2, check_desc="must be an integer >= 2",
        )
        options.declare(
            "n_chord", 16, types=int,
            desc="Chordwise quadrature points (midpoints in the Glauert angle) of the thin-airfoil incidence.",
            check=lambda v: v >= 2, check_desc="must be an integer >= 2",
        )
        options.declare(
            "mode_amplitude", [7.62e-4, 7.62e-4, 7.62e-4], types=list,
            desc="Unit step amplitude h_k [m] per mode: max |w| over the planform for q_k = 1 "
            "(default 0.1% of the semi-span, the seed's unit step).",
            check=lambda v: len(v) == 3 and all(isinstance(x, (int, float)) and x > 0 for x in v),
            check_desc="must be a list of three numbers > 0",
        )
        options.declare(
            "span_coupling", 0.25, types=float,
            desc="Spanwise smoothing length of the circulatory incidence, in mean aerodynamic chords "
            "(a crude 3-D induced-flow coupling; 0 = pure strip theory).",
            check=lambda v: v >= 0, check_desc="must be >= 0",
        )
        options.declare(
            "transonic_eps", 0.1, types=float,
            desc="Regularization of beta^2 = |1 - M^2| near Mach 1: beta~^2 = sqrt((1 - M^2)^2 + eps^2).", **pos,
        )
        options.declare(
            "memory_scale", 1.0, types=float, desc="Factor on every indicial time constant (1 = the model's physics).",
            **pos,
        )
        options.declare("alpha0", 0.0, types=float, desc="Rigid wing incidence [deg] of the undeformed wing.")
        options.declare(
            "settle_tol", 1e-10, types=float,
            desc="Relative size of the slowest exponential at which settle_steps() counts a step response settled.",
            check=lambda v: 0 < v < 1, check_desc="must be in (0, 1)",
        )

    def _setup(self) -> None:
        o = self.options
        cr, b, lam = o["root_chord"], o["semi_span"], o["taper"]
        J, nc = o["n_strips"], o["n_chord"]
        self.T_inf, self.p_inf, self.rho_inf, self.a_inf = standard_atmosphere(o["altitude"])
        # planform (x aft from the root leading edge, y outboard)
        self.area = 0.5 * b * cr * (1.0 + lam)  # semi-span area S
        self.aspect_ratio = 2.0 * b * b / self.area  # full-span aspect ratio (2 b)^2 / (2 S)
        self.c_ref = (2.0 / 3.0) * cr * (1.0 + lam + lam * lam) / (1.0 + lam)  # mean aerodynamic chord
        self.y_mac = (b / 3.0) * (1.0 + 2.0 * lam) / (1.0 + lam)
        tan_qc = math.tan(math.radians(o["sweep"]))
        self.tan_half_chord = tan_qc - (cr * (1.0 - lam) / b) * (0.5 - 0.25)  # sweep of the half-chord line
        self.x_ref = self._x_le(self.y_mac) + 0.25 * self.c_ref  # moment reference: MAC quarter chord
        self.dy = np.full(J, b / J)
        self.y = (np.arange(J) + 0.5) * (b / J)
        self.eta = self.y / b
        self.chord = self._chord(self.y)
        self.x_le = self._x_le(self.y)
        self.x_qc = self.x_le + 0.25 * self.chord
        # Schrenk lift distribution: c cl_a proportional to the mean of the chord and the elliptic chord
        ell = (4.0 * self.area / (math.pi * b)) * np.sqrt(1.0 - self.eta**2)
        self.schrenk = 0.5 * (self.chord + ell) / self.chord
        self.weight = self.chord * self.dy / self.area  # strip area / S
        # chordwise thin-airfoil weights: (1/pi) int f (1 - cos th) dth, midpoint rule in th
        th = (np.arange(nc) + 0.5) * math.pi / nc
        self._xc = self.x_le[:, None] + 0.5 * self.chord[:, None] * (1.0 - np.cos(th))[None, :]  # (J, nc)
        self._wc = (1.0 - np.cos(th)) / nc
        self._setup_modes()
        # incidence per unit q_k (nose-up) and per unit q_dot_k / U, (3, J)
        h = np.asarray(o["mode_amplitude"], dtype=float)
        phi, dphi = self.mode_shapes(self._xc, np.broadcast_to(self.y[:, None], self._xc.shape))
        self.S = -h[:, None] * (dphi @ self._wc)
        self.R = -h[:, None] * (phi @ self._wc)
        # modal heave and pitch at each strip's quarter chord (dimensionless shapes) for the generalized forces
        phi_q, dphi_q = self.mode_shapes(self.x_qc, self.y)
        self.phi_qc, self.theta_qc = phi_q, -dphi_q  # (3, J)
        self.G = self._coupling_matrix(o["span_coupling"] * self.c_ref)
        self._alpha0 = math.radians(o["alpha0"])
        self._info = ModelInfo(
            name="AGARD 445.6-like wing, strip-theory indicial reference model (not CFD)",
            conditions=("mach",),
            modes=_MODES,
            outputs=_OUTPUTS,
            dt=o["dt"],
            description=(
                f"semi-span {b:g} m, root chord {cr:g} m, taper {lam:g}, {o['sweep']:g} deg quarter-chord sweep, "
                f"{100 * o['thickness']:g}% thick, semi-span aspect ratio {b * b / self.area:.3f}; modes first bending, "
                f"first torsion, second bending (~{MODE_FREQUENCIES_HZ[0]}, {MODE_FREQUENCIES_HZ[1]}, "
                f"{MODE_FREQUENCIES_HZ[2]} Hz); {J} strips; {o['altitude']:g} m altitude (a_inf {self.a_inf:.2f} m/s)"
            ),
            units={
                "mach": "1",
                **{m: f"multiples of h = {hk:g} m" for m, hk in zip(_MODES, h)},
                **{y: "1" for y in _OUTPUTS},
            },
        )

    def _chord(self, y: Any) -> Any:
        o = self.options
        return o["root_chord"] * (1.0 - (1.0 - o["taper"]) * np.asarray(y, dtype=float) / o["semi_span"])

    def _x_le(self, y: Any) -> Any:
        o = self.options
        y = np.asarray(y, dtype=float)
        return 0.25 * o["root_chord"] + y * math.tan(math.radians(o["sweep"])) - 0.25 * self._chord(y)

    def _setup_modes(self) -> None:
        """Elastic-axis geometry and the normalization of the three mode shapes (max |phi_k| = 1 on the planform)."""
        o = self.options
        b, e = o["semi_span"], o["elastic_axis"]
        self._x_ea0 = float(self._x_le(0.0) + e * self._chord(0.0))
        x_ea_tip = float(self._x_le(b) + e * self._chord(b))
        self.sweep_ea = math.atan2(x_ea_tip - self._x_ea0, b)  # sweep of the (straight) elastic axis
        self._beam_length = b / math.cos(self.sweep_ea)
        self._norm = np.ones(3)
        self._sign = np.ones(3)
        eta = np.linspace(0.0, 1.0, 241)
        frac = np.linspace(0.0, 1.0, 121)
        yy = np.repeat(eta * b, frac.size)
        xx = (self._x_le(eta * b)[:, None] + self._chord(eta * b)[:, None] * frac[None, :]).ravel()
        phi, _ = self.mode_shapes(xx, yy)
        self._norm = np.max(np.abs(phi), axis=1)
        tip, _ = self.mode_shapes(np.array([x_ea_tip]), np.array([b]))
        self._sign = np.where(tip[:, 0] < 0, -1.0, 1.0)  # bending modes: the tip elastic axis moves up
        self._sign[1] = 1.0  # torsion: positive q2 twists nose-up (set by its formula)

    def mode_shapes(self, x: Any, y: Any) -> tuple[np.ndarray, np.ndarray]:
        """Dimensionless mode shapes ``phi_k(x, y)`` and streamwise slopes ``d phi_k / dx``, shape ``(3, *x.shape)``.

        Bending (k = 1, 3): cantilever beam modes 1 and 2 along the swept elastic axis,
        ``phi = B(xi)``, ``xi = ((x - x_ea(0)) sin L_ea + y cos L_ea) / (b / cos L_ea)`` (lines of equal
        deflection are normal to the axis, so bending of the swept wing also twists its streamwise
        sections nose-down, the classic wash-out). Torsion (k = 2): ``phi = -sin(pi y / 2b) (x - x_ea(y))``,
        a streamwise twist about the elastic axis, nose-up for ``q2 > 0``.
        """
        x = np.asarray(x, dtype=float)
        y = np.asarray(y, dtype=float)
        o = self.options
        s, c = math.sin(self.sweep_ea), math.cos(self.sweep_ea)
        L = self._beam_length
        xi = ((x - self._x_ea0) * s + y * c) / L
        b1, db1 = _beam(0, xi)
        b2, db2 = _beam(1, xi)
        x_ea = self._x_le(y) + o["elastic_axis"] * self._chord(y)
        tw = np.sin(0.5 * math.pi * y / o["semi_span"])
        phi = np.stack([b1, -tw * (x - x_ea), b2])
        dphi = np.stack([db1 * (s / L), -tw, db2 * (s / L)])
        scale = (self._sign / self._norm).reshape((3,) + (1,) * x.ndim)
        return phi * scale, dphi * scale

    def _coupling_matrix(self, length: float) -> np.ndarray:
        """Row-normalized Gaussian spanwise smoothing, mirrored at the root (the other semi-span), open at the tip."""
        J = self.y.size
        if length <= 0.0:
            return np.eye(J)
        d1 = (self.y[:, None] - self.y[None, :]) / length
        d2 = (self.y[:, None] + self.y[None, :]) / length
        k = (np.exp(-d1 * d1) + np.exp(-d2 * d2)) * self.dy[None, :]
        return k / k.sum(axis=1, keepdims=True)

    @property
    def info(self) -> ModelInfo:
        return self._info

    # -- Mach-dependent constants ---------------------------------------------------
    def lift_slope(self, mach: Any) -> Any:
        """Wing lift-curve slope ``a(M)`` [1/rad] (the rigid wing's ``dCL/dalpha``)."""
        return lift_slope(mach, self.aspect_ratio, self.tan_half_chord, self.options["transonic_eps"])

    def time_constants(self, mach: Any) -> np.ndarray:
        """Indicial time constants [s] ``(tau_1, tau_2, tau_I)`` per strip: shape ``(..., 3, J)``.

        ``tau_i = c / (2 U b_i beta_m^2)``: Leishman's compressible scaling with the sweep-effective
        ``beta_m^2 = cos^2 L_c/2 B^2`` (:func:`sweep_compressibility`; the normal-Mach ``beta^2``
        subsonic, regularized through Mach 1, growing supersonic), and ``tau_I = KAPPA_I c / (a (1 + M))``
        (the impulsive piston load decays as acoustic waves leave the chord); all times ``memory_scale``.
        """
        m = np.asarray(mach, dtype=float)[..., None]
        U = m * self.a_inf
        bm = self.beta_m2(m)
        c = self.chord
        k = self.options["memory_scale"]
        t1 = c / (2.0 * U * B1 * bm)
        t2 = c / (2.0 * U * B2 * bm)
        tI = KAPPA_I * c / (self.a_inf * (1.0 + m))
        return k * np.stack(np.broadcast_arrays(t1, t2, tI), axis=-2)

    def beta_m2(self, mach: Any) -> Any:
        """Sweep-effective compressibility ``beta_m^2 = cos^2 L_c/2 B^2`` of the memory (>= ~sin^2 L_c/2)."""
        cos2 = 1.0 / (1.0 + self.tan_half_chord**2)
        return cos2 * sweep_compressibility(mach, self.tan_half_chord, self.options["transonic_eps"])

    # -- the FOM interface -------------------------------------------------------
    def simulate(self, conditions: Mapping[str, np.ndarray], q: np.ndarray) -> np.ndarray:
        """Time history ``(N, 6)`` from rest; vectorized over strips, one loop over time steps.

        Modal velocity by backward difference from rest, ``q_dot[n] = (q[n] - q[n-1]) / dt``,
        ``q[-1] = 0`` (a step carries the grid-velocity impulse of seed eq. 2.18 at ``n = 0``).
        Lag states: ``x_i[n] = exp(-dt / tau_i[n]) x_i[n-1] + A_i (alpha_c[n] - alpha_c[n-1])``,
        exact for a sampled indicial response; Mach may change from one step to the next.
        """
        q = self._check_q(q, ndim=2)
        mach = self._check_mach(conditions, len(q))
        o = self.options
        dt = o["dt"]
        qdot = np.diff(q, axis=0, prepend=np.zeros((1, q.shape[1]))) / dt
        U = mach * self.a_inf
        a_raw = self._alpha0 + q @ self.S + (qdot @ self.R) / U[:, None]  # (N, J)
        a_c = a_raw @ self.G.T
        rest = np.full(self.y.size, self._alpha0)
        d_c = np.diff(a_c, axis=0, prepend=rest[None, :])
        d_raw = np.diff(a_raw, axis=0, prepend=rest[None, :])
        decay = np.exp(-dt / self.time_constants(mach))  # (N, 3, J)
        drive = np.stack([A1 * d_c, A2 * d_c, d_raw], axis=1)  # (N, 3, J)
        states = np.empty_like(drive)
        x = np.zeros(drive.shape[1:])
        for n in range(len(q)):
            x *= decay[n]
            x += drive[n]
            states[n] = x
        alpha_e = a_c - states[:, 0] - states[:, 1]
        return self._loads(mach, alpha_e, states[:, 2])

    def steady(self, conditions: Mapping[str, float], q: np.ndarray) -> np.ndarray:
        """Settled outputs ``(6,)`` with ``q`` held (``q_dot = 0``, every lag state decayed): the quasi-steady limit."""
        q = self._check_q(q, ndim=1)
        mach = self._check_mach(conditions, None)
        alpha_e = ((self._alpha0 + q @ self.S) @ self.G.T)[None, :]
        return self._loads(mach, alpha_e, np.zeros_like(alpha_e))[0]

    def settle_steps(self, conditions: Mapping[str, float] | None = None) -> int:
        """Steps until the slowest exponential of a step response is below ``settle_tol``: ``ceil(tau_max ln(1/tol) / dt) + 2``.

        Without conditions, the longest memory over Mach 0.3-3 (the regularized transonic maximum).
        """
        if conditions:
            mach = self._check_mach(conditions, None)
        else:
            mach = np.linspace(0.3, 3.0, 271)
        tau = float(np.max(self.time_constants(mach)))
        steps = tau * math.log(1.0 / self.options["settle_tol"]) / self.options["dt"]
        return int(min(200_000, math.ceil(steps) + 2))

    # -- sections ------------------------------------------------------------------
    def section_coefficients(self, mach: np.ndarray, alpha_e: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Steady nonlinear section curves at effective incidence ``alpha_e`` (N, J) [rad], Mach ``(N,)``.

        Returns ``(cl, cd, cm_qc)`` per strip, ``cm_qc`` about the strip's own quarter chord (nose-up):

            cl = a(M) lam_j alpha_s tanh(alpha_e / alpha_s)
            cd = cd0(M) + k(M) cl^2 + a lam_j (alpha_e - alpha_s tanh(alpha_e / alpha_s)) alpha_e
            cm_qc = -(x_ac(M) - 1/4) cl - SEP_DX (a lam_j alpha_e - cl)
        """
        m = np.asarray(mach, dtype=float)[:, None]
        a_wing = self.lift_slope(m)
        a = a_wing * self.schrenk[None, :]
        s = saturation_angle(m)
        th = s * np.tanh(alpha_e / s)
        cl = a * th
        lost = a * (alpha_e - th)  # lift lost to saturation (>= 0 for alpha_e > 0, odd)
        k = lift_drag_factor(m, a_wing, self.aspect_ratio)
        cd = zero_lift_drag(m, self.options["thickness"]) + k * cl * cl + lost * alpha_e
        cm = -(ac_fraction(m) - 0.25) * cl - SEP_DX * lost
        return cl, cd, cm

    def _loads(self, mach: np.ndarray, alpha_e: np.ndarray, x_imp: np.ndarray) -> np.ndarray:
        cl_c, cd, cm_c = self.section_coefficients(mach, alpha_e)
        cl_i = impulsive_slope(mach)[:, None] * x_imp  # piston impulse, uniform along the chord: acts at mid-chord
        cl_s = cl_c + cl_i
        cm_s = cm_c - 0.25 * cl_i  # about the strip quarter chord
        w = self.weight
        out = np.empty((len(mach), len(_OUTPUTS)))
        out[:, 0] = cl_s @ w
        out[:, 1] = cd @ w
        out[:, 2] = (-(cl_s * (self.x_qc - self.x_ref)) + cm_s * self.chord) @ w / self.c_ref
        # generalized forces: heave and pitch of each mode at the strip quarter chord
        out[:, 3:] = (cl_s * w) @ self.phi_qc.T + (cm_s * (self.chord * w)) @ self.theta_qc.T
        if not np.all(np.isfinite(out)):
            raise ValueError(
                "agard-wing: the loads are not finite; the modal inputs or Mach numbers are far outside any physical "
                f"range (max |alpha_e| {np.max(np.abs(alpha_e)):.3g} rad)"
            )
        return out

    def rigid_strip_coefficients(self, mach: float, alpha: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The rigid wing at incidence ``alpha`` [rad] (every strip at ``alpha``, no deformation), steady: ``(cl, cd, cm_qc)`` per strip.

        The "steady rigid run" the Method of Segments tabulates (seed sec. 4.3.1, step 2).
        """
        m = np.array([float(mach)])
        self._check_mach({"mach": m[0]}, None)
        cl, cd, cm = self.section_coefficients(m, np.full((1, self.y.size), float(alpha)))
        return cl[0], cd[0], cm[0]

