"""The Riccati circuit of seed appendix D, ``y' + alpha y + eps y^2 = x(t)``
(eq. D.1): a one-state nonlinear reference model with a tunable memory length,
integrated with fixed-step RK4 under a zero-order hold on the input.

Discrete convention: the input sample ``x[n]`` is held over ``(t_{n-1}, t_n]``,
``y[n] = y(t_n)``, and the run starts at rest, ``y(t_{-1}) = 0``. With
``eps = 0`` the scheme is exactly a discrete LTI system, so the step-response
convolution of method.md sec. 1 reproduces :meth:`RiccatiCircuit.simulate` to
rounding. Physics and limits: ``docs/models.md``.
"""

from __future__ import annotations

import math
from typing import Any, Mapping

import numpy as np

from ..options import Options
from .interface import FullOrderModel, ModelInfo

__all__ = ["RiccatiCircuit", "NoSteadyState", "riccati_exact", "t95_steps", "MAX_SETTLE_STEPS"]

#: cap on :meth:`RiccatiCircuit.settle_steps` (slow or unstable circuits)
MAX_SETTLE_STEPS = 200_000


class NoSteadyState(ValueError):
    """A held input for which the circuit, started from rest, never settles (the solution runs away)."""


def _steady_root(alpha: float, eps: float, x: float) -> float:
    """The settled ``y`` reached from rest under constant ``x``, or raise :class:`NoSteadyState`.

    The equilibria solve ``eps y^2 + alpha y - x = 0``; with ``D = sqrt(alpha^2 + 4 eps x)``
    the one reached from ``y = 0`` is ``(-alpha + D) / (2 eps) = 2 x / (alpha + D)``
    (the second form has no cancellation and gives ``x / alpha`` at ``eps = 0``). It is
    stable (linearised rate ``-D``) and is reached from rest iff ``D`` is real and
    ``alpha + D > 0``.
    """
    if x == 0.0:
        return 0.0  # at rest under zero input the circuit stays at rest
    disc = alpha * alpha + 4.0 * eps * x
    if disc < 0.0:
        raise NoSteadyState(
            f"riccati: no steady state for x = {x!r}: alpha^2 + 4 eps x = {disc:.6g} < 0, "
            "the solution runs away in finite time"
        )
    D = math.sqrt(disc)
    if alpha + D <= 0.0:
        raise NoSteadyState(
            f"riccati: no steady state reachable from rest for x = {x!r} (alpha = {alpha!r}, eps = {eps!r}): "
            "y = 0 lies outside the basin of the stable root, the solution runs away"
        )
    return 2.0 * x / (alpha + D)


def riccati_exact(y0: float, x: float, alpha: float, eps: float, t: float) -> float:
    """Closed-form ``y(t)`` of ``y' = x - alpha y - eps y^2`` from ``y(0) = y0`` with ``x`` constant.

    With ``u = y + alpha / (2 eps)`` the equation is ``u' = D^2 / (4 eps) - eps u^2``,
    ``D^2 = alpha^2 + 4 eps x``:

    * ``D^2 > 0``: roots ``y1, y2 = (-alpha +- D) / (2 eps)`` and
      ``(y - y1) / (y - y2) = K exp(-D t)``, ``K = (y0 - y1) / (y0 - y2)``;
    * ``D^2 = 0``: ``u = u0 / (1 + eps u0 t)``;
    * ``D^2 < 0``: ``u = -(w / eps) tan(w t - atan(eps u0 / w))``, ``w = sqrt(-D^2) / 2``;
    * ``eps = 0``: ``y = x / alpha + (y0 - x / alpha) exp(-alpha t)`` (``y0 + x t`` if ``alpha = 0``).
    """
    if eps == 0.0:
        if alpha == 0.0:
            return y0 + x * t
        return x / alpha + (y0 - x / alpha) * math.exp(-alpha * t)
    disc = alpha * alpha + 4.0 * eps * x
    c = alpha / (2.0 * eps)
    u0 = y0 + c
    if disc > 0.0:
        D = math.sqrt(disc)
        y1 = 2.0 * x / (alpha + D) if alpha + D != 0.0 else (-alpha + D) / (2.0 * eps)
        y2 = -alpha / eps - y1  # the roots sum to -alpha / eps
        if y0 == y1:
            return y1
        K = (y0 - y1) / (y0 - y2)
        E = K * math.exp(-D * t)
        return (y1 - y2 * E) / (1.0 - E)
    if disc == 0.0:
        return u0 / (1.0 + eps * u0 * t) - c
    w = 0.5 * math.sqrt(-disc)
    return -(w / eps) * math.tan(w * t - math.atan(eps * u0 / w)) - c


class RiccatiCircuit(FullOrderModel):
    """Nonlinear circuit ``y' + alpha y + eps y^2 = x(t)`` (seed eq. D.1): voltage in, current out.

    Conditions ``()``, mode ``("x",)`` (the input voltage), output ``("y",)``.
    """

    kind = "riccati"

    def _declare_options(self, options: Options) -> None:
        options.declare("alpha", 1.0, types=float, desc="Linear resistance parameter alpha [1/s] (sets the memory length).")
        options.declare("eps", 0.01, types=float, desc="Quadratic (nonlinear) resistance parameter eps.")
        options.declare(
            "dt", 0.01, types=float, desc="Time step [s]; the input is held over each step (zero-order hold).",
            check=lambda v: v > 0, check_desc="must be > 0",
        )
        options.declare(
            "substeps", 8, types=int, desc="Fixed RK4 substeps per time step (no adaptivity).",
            check=lambda v: v >= 1, check_desc="must be an integer >= 1",
        )
        options.declare(
            "settle_tol", 1e-9, types=float,
            desc="Relative distance to the settled value at which a step response counts as settled.",
            check=lambda v: 0 < v < 1, check_desc="must be in (0, 1)",
        )

    def _setup(self) -> None:
        o = self.options
        self._info = ModelInfo(
            name="Riccati nonlinear circuit (seed appendix D)",
            conditions=(),
            modes=("x",),
            outputs=("y",),
            dt=o["dt"],
            description=(
                f"y' + {o['alpha']:g} y + {o['eps']:g} y^2 = x(t), zero-order hold, "
                f"RK4 with {o['substeps']} substeps per dt = {o['dt']:g} s"
            ),
            units={"x": "V (input voltage)", "y": "A (current)"},
        )

    @property
    def info(self) -> ModelInfo:
        return self._info

    # -- the FOM interface -------------------------------------------------------
    def simulate(self, conditions: Mapping[str, np.ndarray] | None, q: np.ndarray) -> np.ndarray:
        """``(N, 1)`` output history for the input history ``q`` of shape ``(N, 1)``, from rest."""
        self._check_conditions(conditions)
        x = np.asarray(q, dtype=float)
        if x.ndim != 2 or x.shape[1] != 1:
            raise ValueError(f"riccati: the input must have shape (N, 1) for the single mode 'x', got shape {x.shape}")
        return self.integrate(x[:, 0])[:, None]

    def steady(self, conditions: Mapping[str, float] | None, q: np.ndarray) -> np.ndarray:
        """Settled ``y`` ``(1,)`` under the held input ``q = (x,)``; raises :class:`NoSteadyState` if it runs away."""
        self._check_conditions(conditions)
        x = np.asarray(q, dtype=float).reshape(-1)
        if x.shape != (1,) or not np.isfinite(x[0]):
            raise ValueError(f"riccati: steady() needs one finite input value (shape (1,)), got {np.asarray(q)!r}")
        o = self.options
        return np.array([_steady_root(o["alpha"], o["eps"], float(x[0]))])

    def settle_steps(self, conditions: Mapping[str, float] | None = None) -> int:
        """Steps until ``exp(-D t) < settle_tol`` for both unit steps ``x = +-1``, capped at ``MAX_SETTLE_STEPS``.

        ``D = sqrt(alpha^2 +- 4 eps)`` is the linearised decay rate at the settled state;
        a unit step with no steady state gives the cap.
        """
        o = self.options
        alpha, eps = o["alpha"], o["eps"]
        rates = []
        for x in (1.0, -1.0):
            disc = alpha * alpha + 4.0 * eps * x
            if disc > 0.0 and alpha + math.sqrt(disc) > 0.0:
                rates.append(math.sqrt(disc))
        if len(rates) < 2:
            return MAX_SETTLE_STEPS
        steps = math.log(1.0 / o["settle_tol"]) / (min(rates) * o["dt"])
        return int(min(MAX_SETTLE_STEPS, math.ceil(steps) + 1))

    # -- integration -------------------------------------------------------------
    def integrate(self, x: np.ndarray, y0: float | np.ndarray = 0.0) -> np.ndarray:
        """RK4 under zero-order hold: ``x`` ``(N,)`` for one run or ``(N, B)`` for ``B`` runs at once.

        Returns ``y`` of the same shape, ``y[n] = y(t_n)`` after holding ``x[n]`` over
        ``(t_{n-1}, t_n]``, starting from ``y(t_{-1}) = y0``.
        """
        xs = np.asarray(x, dtype=float)
        if xs.ndim not in (1, 2):
            raise ValueError(f"riccati: integrate() takes inputs of shape (N,) or (N, B), got shape {xs.shape}")
        if not np.all(np.isfinite(xs)):
            raise ValueError("riccati: the input must be finite (found NaN or inf)")
        o = self.options
        a, e, m = o["alpha"], o["eps"], o["substeps"]
        h = o["dt"] / m
        hh, h6 = 0.5 * h, h / 6.0
        if xs.ndim == 1:
            rows: Any = xs.tolist()  # scalar floats: far faster than numpy per step
            y: Any = float(y0)
        else:
            rows = xs
            y = np.broadcast_to(np.asarray(y0, dtype=float), xs.shape[1:]).copy()
        out = []
        append = out.append
        with np.errstate(over="ignore", invalid="ignore"):
            for xn in rows:
                for _ in range(m):
                    k1 = xn - y * (a + e * y)
                    y1 = y + hh * k1
                    k2 = xn - y1 * (a + e * y1)
                    y2 = y + hh * k2
                    k3 = xn - y2 * (a + e * y2)
                    y3 = y + h * k3
                    k4 = xn - y3 * (a + e * y3)
                    y = y + h6 * (k1 + 2.0 * (k2 + k3) + k4)
                append(y)
        result = np.array(out, dtype=float).reshape(xs.shape)
        if not np.all(np.isfinite(result)):
            n = int(np.argmax(~np.isfinite(result.reshape(len(result), -1)).any(axis=1)))
            raise NoSteadyState(
                f"riccati: the solution ran away (overflowed) at step {n}; with eps = {e!r} inputs below "
                f"-alpha^2 / (4 eps) = {(-a * a / (4 * e)) if e else float('-inf'):.6g} (or alpha <= 0) blow up"
            )
        return result

    def t95_steps(self, amplitude: float = 1.0) -> int:
        """Memory length ``T95`` (seed app. D, fig. D.1): time steps from the step until the simulated
        step response of ``amplitude`` first reaches 95% of its settled value.

        Counted so that ``T95 * dt`` is the time after the step: row ``n`` is ``n + 1`` steps in.
        """
        y_inf = self.steady(None, [amplitude])[0]
        if y_inf == 0.0:
            raise ValueError("riccati: T95 needs a nonzero step amplitude")
        n = self.settle_steps()
        y = self.integrate(np.full(n, float(amplitude)))
        reached = np.flatnonzero(y / y_inf >= 0.95)
        if reached.size == 0:
            raise ValueError(f"riccati: the step response did not reach 95% of its settled value in {n} steps")
        return int(reached[0]) + 1

    def _check_conditions(self, conditions: Mapping[str, Any] | None) -> None:
        if conditions is not None and (not isinstance(conditions, Mapping) or len(conditions) != 0):
            got = sorted(conditions) if isinstance(conditions, Mapping) else type(conditions).__name__
            raise ValueError(f"riccati: the circuit takes no conditions (an empty mapping), got {got}")


def t95_steps(alpha: float, eps: float, dt: float, substeps: int = 8) -> int:
    """``T95`` in time steps of the unit step response of the circuit with these parameters."""
    return RiccatiCircuit({"alpha": float(alpha), "eps": float(eps), "dt": float(dt), "substeps": int(substeps)}).t95_steps()
