"""US Standard Atmosphere 1976, 0-86 km: temperature, pressure, density and
speed of sound from altitude (the freestream of the reference models).

The standard is defined on geopotential altitude ``H``; tables are usually
indexed by geometric altitude ``z``, related by ``H = r0 z / (r0 + z)`` with
``r0 = 6 356 766 m``. :func:`standard_atmosphere` takes geometric altitude by
default (``geopotential=True`` for ``H``). Inside each layer the temperature is
linear in ``H``; pressure follows the hydrostatic equation:

    T = Tb + L (H - Hb)
    p = pb (T / Tb)^(-g0 / (R L))          (L != 0)
    p = pb exp(-g0 (H - Hb) / (R Tb))      (L == 0)
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["standard_atmosphere", "GAMMA", "R_AIR", "G0", "R_EARTH"]

GAMMA = 1.4  #: ratio of specific heats of air
R_AIR = 287.05287  #: specific gas constant of air [J/(kg K)] (US76: R*/M0)
G0 = 9.80665  #: standard gravity [m/s^2]
R_EARTH = 6_356_766.0  #: Earth radius used for geopotential altitude [m]

#: layer bases: geopotential altitude [m], lapse rate [K/m]
_LAYERS = (
    (0.0, -0.0065),
    (11_000.0, 0.0),
    (20_000.0, 0.0010),
    (32_000.0, 0.0028),
    (47_000.0, 0.0),
    (51_000.0, -0.0028),
    (71_000.0, -0.0020),
)
_H_TOP = 84_852.0  # geopotential top of the 1976 lower atmosphere (86 km geometric)
_H_BOTTOM = R_EARTH * -5_000.0 / (R_EARTH - 5_000.0)  # the tables' lower limit, -5 km geometric


def _layer_bases():
    """Base temperature and pressure of each layer, integrated from sea level."""
    bases = []
    T, p = 288.15, 101_325.0
    for i, (Hb, L) in enumerate(_LAYERS):
        bases.append((Hb, L, T, p))
        if i + 1 < len(_LAYERS):
            dH = _LAYERS[i + 1][0] - Hb
            T_next = T + L * dH
            p = p * (T_next / T) ** (-G0 / (R_AIR * L)) if L != 0.0 else p * math.exp(-G0 * dH / (R_AIR * T))
            T = T_next
    return tuple(bases)


_BASES = _layer_bases()


def standard_atmosphere(altitude_m, *, geopotential: bool = False, gamma: float = GAMMA):
    """``(T [K], p [Pa], rho [kg/m^3], a [m/s])`` at ``altitude_m`` (US Standard Atmosphere 1976).

    ``altitude_m`` is geometric altitude (a float or an array), or geopotential
    altitude with ``geopotential=True``. Valid from -5 km to 86 km geometric
    (-5.004 to 84.852 km geopotential); outside that range a ``ValueError`` is raised.
    Scalars in give floats out; arrays give arrays of the same shape.
    Above 80 km the temperature returned is the molecular-scale temperature
    of the standard (the kinetic one is lower by at most 0.04%).
    """
    z = np.asarray(altitude_m, dtype=float)
    if not np.all(np.isfinite(z)):
        raise ValueError(f"standard_atmosphere: altitude must be finite, got {altitude_m!r}")
    H = z if geopotential else R_EARTH * z / (R_EARTH + z)
    if np.any(H < _H_BOTTOM - 0.1) or np.any(H > _H_TOP + 0.1):
        kind = "geopotential" if geopotential else "geometric"
        lo = _H_BOTTOM if geopotential else -5_000.0
        hi = _H_TOP if geopotential else 86_000.0
        raise ValueError(
            f"standard_atmosphere: {kind} altitude must be within [{lo:.0f}, {hi:.0f}] m "
            f"(US76 lower atmosphere), got {altitude_m!r}"
        )
    T = np.empty_like(H)
    p = np.empty_like(H)
    # the layer index of each altitude (the sea-level layer also covers -5..0 km)
    idx = np.clip(np.searchsorted([b[0] for b in _BASES], H, side="right") - 1, 0, len(_BASES) - 1)
    for i, (Hb, L, Tb, pb) in enumerate(_BASES):
        m = idx == i
        if not np.any(m):
            continue
        dH = H[m] - Hb
        Ti = Tb + L * dH
        T[m] = Ti
        p[m] = pb * (Ti / Tb) ** (-G0 / (R_AIR * L)) if L != 0.0 else pb * np.exp(-G0 * dH / (R_AIR * Tb))
    rho = p / (R_AIR * T)
    a = np.sqrt(gamma * R_AIR * T)
    if z.ndim == 0:
        return float(T), float(p), float(rho), float(a)
    return T, p, rho, a
