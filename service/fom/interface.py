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

    def settle_steps(self, conditions: Mapping[str, float]) -> int:
        """A number of steps after which a step response has settled (hint for the builder)."""
        return 2000

    # -- provenance ---------------------------------------------------------
    def provenance(self) -> dict[str, Any]:
        """Everything that determines this model's results (goes in ROM files and cache keys)."""
        return {"model": self.kind, "settings": self.options.as_dict()}
