"""The full-order model (FOM) plugin interface.

A full-order model is whatever the ROM is built from and judged against: CFD,
an analytic reference model, or a file of results. The builder only ever asks
it two things (seed sec. 2.2, 2.3.3):

* ``simulate``: a time-accurate run on modal input histories, one row per time
  step, with the flight conditions (Mach) allowed to vary per step;
* ``steady``: the settled response on a held deformed state, where the model
  can give it directly (a steady solve). Models that cannot return ``None`` and
  the builder falls back to ramp-and-hold through ``simulate`` (fig. 2.8).

Time convention (method.md sec. 1): row ``n = 0`` of an input history is the
first time step *after* the run starts from rest, undeformed; the state before
it is ``q = 0``. A unit step is therefore ``q[n] = 1`` for every row, and the
first output row is the response at the step instant, ``H[0]``.

Modal inputs are in multiples of the model's unit step amplitude.
Outputs are full values (``Q0 + y``), never offsets.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Any, Mapping

import numpy as np

from ..options import Options

__all__ = ["FullOrderModel", "ModelInfo"]


@dataclass(frozen=True)
class ModelInfo:
    """What a full-order model declares about itself."""

    name: str
    conditions: tuple[str, ...]  # e.g. ("mach",); may be empty (the Riccati circuit)
    modes: tuple[str, ...]  # e.g. ("q1", "q2", "q3")
    outputs: tuple[str, ...]  # e.g. ("cl", "cd", "cm", "gaf1", "gaf2", "gaf3")
    dt: float  # time step in seconds
    description: str = ""
    units: Mapping[str, str] = field(default_factory=dict)


class FullOrderModel(ABC):
    """Base class of every full-order model plugin.

    Subclasses declare their settings in ``_declare_options`` (smt style) and
    are constructed from a mapping of those settings, validated.
    """

    #: registry key used in configs (``fom.model = "..."``)
    kind: str = ""

    def __init__(self, settings: Mapping[str, Any] | None = None):
        self.options = Options(f"fom ({self.kind})")
        self.options.declare("model", self.kind, types=str, desc="Full-order model plugin name.")
        self._declare_options(self.options)
        self.options.update(dict(settings or {}))
        self._setup()

    # -- to implement -------------------------------------------------------
    def _declare_options(self, options: Options) -> None:
        """Declare the model's settings on ``options``."""

    def _setup(self) -> None:
        """Precompute from ``self.options`` (called once, after validation)."""

    @property
    @abstractmethod
    def info(self) -> ModelInfo:
        """Names of conditions, modes and outputs, and the time step."""

    @abstractmethod
    def simulate(self, conditions: Mapping[str, np.ndarray], q: np.ndarray) -> np.ndarray:
        """Time-accurate run.

        ``conditions[name]`` is an array of shape ``(N,)`` per declared
        condition; ``q`` has shape ``(N, n_modes)``. Returns ``(N, n_outputs)``
        full output values, row ``n`` being the response at time step ``n``
        (see the module docstring for the time convention).
        """

    def steady(self, conditions: Mapping[str, float], q: np.ndarray) -> np.ndarray | None:
        """Settled outputs ``(n_outputs,)`` with the modal state ``q`` held; ``None`` if unsupported."""
        return None

    def step_response(self, conditions: Mapping[str, float], mode: int, sign: float, n_steps: int) -> np.ndarray:
        """The response ``(n_steps, n_outputs)`` to ``q[:, mode] = sign`` from rest (full values, eq. 2.5).

        The default runs the step through :meth:`simulate`; a model whose solver
        cannot take a sharp step (CFD) may ramp it and deconvolve instead.
        """
        q = np.zeros((n_steps, len(self.info.modes)))
        q[:, mode] = sign
        return self.simulate({k: np.full(n_steps, v) for k, v in conditions.items()}, q)

    def settle_steps(self, conditions: Mapping[str, float]) -> int:
        """A number of steps after which a step response has settled (hint for the builder)."""
        return 2000

    # -- input checks shared by the plugins ----------------------------------
    #: the Mach range ``lo < M <= hi`` a model accepts, and why (for the error message)
    mach_range: tuple[float, float] = (0.0, float("inf"))
    mach_range_reason: str = ""

    def _check_q(self, q: Any, ndim: int) -> np.ndarray:
        """Modal inputs as a float array of shape ``(N, m)`` (``ndim=2``) or ``(m,)``, finite."""
        m = len(self.info.modes)
        arr = np.asarray(q, dtype=float)
        expected = f"(N, {m})" if ndim == 2 else f"({m},)"
        if arr.ndim != ndim or arr.shape[-1] != m:
            raise ValueError(
                f"{self.kind}: modal inputs must have shape {expected} for modes {self.info.modes}, got shape {arr.shape}"
            )
        if not np.all(np.isfinite(arr)):
            raise ValueError(f"{self.kind}: modal inputs must be finite (found NaN or inf)")
        return arr

    def _check_mach(self, conditions: Mapping[str, Any], n: int | None) -> np.ndarray:
        """Mach as an ``(N,)`` array (a scalar is broadcast); ``n=None`` for a single state; within ``mach_range``."""
        if not isinstance(conditions, Mapping) or set(conditions) != {"mach"}:
            got = sorted(conditions) if isinstance(conditions, Mapping) else type(conditions).__name__
            raise ValueError(f"{self.kind}: conditions must be a mapping with exactly the key 'mach', got {got}")
        mach = np.asarray(conditions["mach"], dtype=float)
        if n is None:
            if mach.size != 1:
                raise ValueError(f"{self.kind}: steady() needs one Mach number, got shape {mach.shape}")
            mach = mach.reshape(1)
        elif mach.ndim == 0:
            mach = np.full(n, float(mach))
        elif mach.shape != (n,):
            raise ValueError(
                f"{self.kind}: conditions['mach'] must be a scalar or have shape ({n},) like the modal inputs, "
                f"got shape {mach.shape}"
            )
        lo, hi = self.mach_range
        ok = np.isfinite(mach) & (mach > lo) & (mach <= hi)
        if not np.all(ok):
            raise ValueError(f"{self.kind}: Mach must be {self.mach_range_reason}, got {mach[~ok][0]!r}")
        return mach

    # -- provenance ---------------------------------------------------------
    def provenance(self) -> dict[str, Any]:
        """Everything that determines this model's results (goes in ROM files and cache keys)."""
        return {"model": self.kind, "settings": self.options.as_dict()}
