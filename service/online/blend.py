"""Blending ROMs built on neighbouring step-response Mach numbers (seed sec. 5.4).

Method 1 (``"linear"``): for ``Ms1 <= M <= Ms2``,
``y = (L2/L) y_ROM(Ms1) + (L1/L) y_ROM(Ms2)`` with ``L1 = M - Ms1``,
``L2 = Ms2 - M``, ``L = L1 + L2``. Method 2 (``"nearest"``): the ROM of the
nearest step-response Mach (ties go to the lower one). Outside the range of
step-response Machs both use the nearest end.
"""

from __future__ import annotations

import numpy as np

from ..rom.formulas import blend_weights_into

__all__ = ["MachBlend", "BLEND_METHODS"]

BLEND_METHODS = {"1": "linear", "2": "nearest", "linear": "linear", "nearest": "nearest"}


class MachBlend:
    """Weights over the step-response Machs ``step_machs`` (sorted, shape ``(S,)``)."""

    def __init__(self, step_machs: np.ndarray, method: str = "linear"):
        machs = np.asarray(step_machs, dtype=np.float64)
        if machs.ndim != 1 or machs.size == 0:
            raise ValueError("step-response Machs must be a non-empty 1-D array")
        if np.any(np.diff(machs) <= 0):
            raise ValueError(f"step-response Machs must be strictly increasing, got {machs.tolist()}")
        try:
            self.method = BLEND_METHODS[str(method)]
        except KeyError:
            raise ValueError(f"blend method must be one of 1, 2, 'linear', 'nearest'; got {method!r}") from None
        self.machs = machs
        self._w = np.zeros(machs.size)

    def weights(self, mach: float) -> np.ndarray:
        """Blend weights ``(S,)`` (summing to one) at ``mach``; a view valid until the next call."""
        blend_weights_into(self.machs, float(mach), self.method == "nearest", self._w)
        return self._w
