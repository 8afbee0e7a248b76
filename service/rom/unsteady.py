"""What a ROM stores of its unsteady-aware correction-factor scheme (``service/online/unsteady_correction.py`` runs it).

``UnsteadyCorrection``: the scheme, the lag functions, the per-output choice
and the "augmented" scheme's residual surfaces (``ResidualSet``), with their
checks against a ROM and their ROM-file form (manifest key
``unsteady_correction``, arrays ``unsteady/...``; docs/rom-file.md).
Equations: ``docs/studies/unsteady-correction.md``.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Mapping, Sequence

import numpy as np
from aerorom_client.options import OPTIONS as _SESSION_OPTIONS

from .surfaces import KrigingSurfaces

__all__ = ["SCHEMES", "EXTRA_INPUTS", "MANIFEST_KEY", "ResidualSet", "UnsteadyCorrection"]

#: correction-factor schemes, seed form first
SCHEMES = _SESSION_OPTIONS["fc_scheme"].choices  # declared once, with the session option
#: per-mode unsteady coordinates the "augmented" scheme can krige over
EXTRA_INPUTS = ("lag", "rate", "lagrate")
MANIFEST_KEY = "unsteady_correction"
_PREFIX = "unsteady"



@dataclass(frozen=True, eq=False)
class ResidualSet:
    """The "augmented" scheme's surfaces ``E[s][r]`` for one correction set, and the box ``z`` is clipped to.

    Anchored form (``anchors[s][r]`` not ``None``; region ``r`` has the step
    Mach ``M_s`` as an edge): ``E = A(z') + psi(phi) B(z)``, where ``A`` was
    fitted on runs *at* ``M_s`` only (``z'`` is ``z`` without the Mach column),
    where the ROM's linear part is exact, and ``B`` on the rest of what the runs
    in the region leave, ``phi = |M - M_s| / anchor_width`` and ``psi`` the
    smoothstep of ``phi / anchor_taper`` (0 at ``M_s``, 1 from
    ``anchor_taper``). At the step Mach the residual is what runs there
    showed, not an interpolation through the blend error of the neighbours.
    """

    surfaces: tuple[tuple[KrigingSurfaces, ...], ...]
    z_lo: np.ndarray  # (d_z,): conditions, q_eff, then the extra inputs per mode
    z_hi: np.ndarray
    anchors: tuple[tuple[KrigingSurfaces | None, ...], ...] | None = None
    anchor_mach: np.ndarray | None = None  # (S, R) M_s where anchored, NaN elsewhere
    anchor_width: np.ndarray | None = None  # (S, R) region width where anchored
    anchor_taper: float = 0.25
    mach_index: int = -1  # column of the blend condition in z (-1: none)
    #: (S, R, p) bool, per anchored (s, r) the outputs whose default keeps the seed's ``K(q)`` at the step Mach,
    #: ``f_c = K(q) + psi (f_c' - K(q))`` (held-out runs there showed it better); ``None``: none
    anchor_keep_seed: np.ndarray | None = None

    def anchor(self, s: int, r: int) -> KrigingSurfaces | None:
        return None if self.anchors is None else self.anchors[s][r]

    def keep_seed(self, s: int, r: int) -> np.ndarray | None:
        """The ``anchor_keep_seed`` mask of ``(s, r)`` (p,), or ``None`` where no output keeps the seed's form."""
        if self.anchor_keep_seed is None or self.anchor(s, r) is None or not self.anchor_keep_seed[s, r].any():
            return None
        return self.anchor_keep_seed[s, r]

    def at_step_machs(self, idx: Sequence[int]) -> "ResidualSet":
        """The surfaces (and anchored form) of the step Machs ``idx`` only, in that order."""
        kw: dict[str, Any] = {"surfaces": tuple(self.surfaces[i] for i in idx)}
        if self.anchors is not None:
            kw.update(anchors=tuple(self.anchors[i] for i in idx), anchor_mach=self.anchor_mach[list(idx)].copy(),
                      anchor_width=self.anchor_width[list(idx)].copy())
            if self.anchor_keep_seed is not None:
                kw["anchor_keep_seed"] = self.anchor_keep_seed[list(idx)].copy()
        return replace(self, **kw)

    def taper(self, s: int, r: int, mach: np.ndarray | float):
        """``psi(phi)`` of the anchored form of ``(s, r)`` at ``mach``: an array for an array, else a float.

        The float path does the same IEEE operations in the same order, so per-step and batched runs agree bitwise.
        """
        ms, span = float(self.anchor_mach[s, r]), float(self.anchor_width[s, r]) * self.anchor_taper
        if isinstance(mach, np.ndarray):
            t = np.minimum(np.abs(mach - ms) / span, 1.0)
            return t * t * (3.0 - 2.0 * t)
        t = min(abs(float(mach) - ms) / span, 1.0)
        return t * t * (3.0 - 2.0 * t)


@dataclass(frozen=True, eq=False)
class UnsteadyCorrection:
    """A ROM's correction-factor scheme and what it needs (stored in the ROM file, manifest key ``unsteady_correction``)."""

    scheme: str
    lag_plus: np.ndarray  # (S, m, L) lag functions, lag_functions()
    lag_minus: np.ndarray
    extra_inputs: tuple[str, ...] = ()
    residuals: Mapping[str, ResidualSet] = field(default_factory=dict)  # correction-set key -> surfaces
    #: per output, the scheme the ROM runs by default (chosen at build time on held-out full-order runs);
    #: ``None``: ``scheme`` for every output
    output_schemes: tuple[str, ...] | None = None

    def at_step_machs(self, idx: Sequence[int]) -> "UnsteadyCorrection":
        """The scheme of a ROM cut to the step Machs ``idx`` (lag functions, residual surfaces, anchored form)."""
        return replace(self, lag_plus=np.ascontiguousarray(self.lag_plus[list(idx)]),
                       lag_minus=np.ascontiguousarray(self.lag_minus[list(idx)]),
                       residuals={k: rs.at_step_machs(idx) for k, rs in self.residuals.items()})

    def validate(self, rom) -> None:
        """Raise ``ValueError`` unless this fits ``rom`` (shapes, names, finiteness, surface dimensions)."""
        if self.scheme not in SCHEMES:
            raise ValueError(f"unsteady correction scheme {self.scheme!r} is not one of {list(SCHEMES)}")
        S, m, L, p = rom.step_plus.shape
        for name in ("lag_plus", "lag_minus"):
            a = getattr(self, name)
            if not isinstance(a, np.ndarray) or a.dtype != np.float64 or a.shape != (S, m, L):
                raise ValueError(f"unsteady {name} must be float64 of shape {(S, m, L)}")
            if not np.all(np.isfinite(a)) or np.any(a < 0.0) or np.any(a > 1.0) or np.any(a[..., -1] != 1.0):
                raise ValueError(f"unsteady {name} must lie in [0, 1] and end at exactly 1")
        bad = [e for e in self.extra_inputs if e not in EXTRA_INPUTS]
        if bad or len(set(self.extra_inputs)) != len(self.extra_inputs):
            raise ValueError(f"unsteady extra inputs {list(self.extra_inputs)} must be distinct names from {list(EXTRA_INPUTS)}")
        if self.scheme == "augmented" and not self.residuals:
            raise ValueError("unsteady scheme 'augmented' needs residual surfaces for at least one correction set")
        if self.output_schemes is not None:
            rank = SCHEMES.index(self.scheme)
            if len(self.output_schemes) != p or any(o not in SCHEMES[: rank + 1] for o in self.output_schemes):
                raise ValueError(f"unsteady output schemes {list(self.output_schemes)} must name one of "
                                 f"{list(SCHEMES[: rank + 1])} for each of the {p} outputs")
        d_z = len(rom.conditions) + m * (1 + len(self.extra_inputs))
        for key, rs in self.residuals.items():
            if key not in rom.corrections:
                raise ValueError(f"unsteady residual surfaces for correction set {key!r}, which the ROM lacks")
            R = rom.corrections[key].region_edges.size - 1
            if len(rs.surfaces) != S or any(len(row) != R for row in rs.surfaces):
                raise ValueError(f"unsteady residual surfaces of {key!r} must be {S} step Machs x {R} regions")
            for row in rs.surfaces:
                for surf in row:
                    if surf.theta.shape != (p, d_z):
                        raise ValueError(f"unsteady residual surface of {key!r} is over {surf.theta.shape[1]} inputs "
                                         f"for {surf.theta.shape[0]} outputs, expected {d_z} and {p}")
            if rs.anchors is not None:
                if rs.mach_index < 0 or rs.mach_index >= len(rom.conditions) or rs.anchor_mach is None \
                        or rs.anchor_width is None or not rs.anchor_taper > 0.0:
                    raise ValueError(f"unsteady anchored residuals of {key!r} need a Mach column, the step Machs, "
                                     "region widths and a taper > 0")
                if len(rs.anchors) != S or any(len(row) != R for row in rs.anchors) \
                        or rs.anchor_mach.shape != (S, R) or rs.anchor_width.shape != (S, R):
                    raise ValueError(f"unsteady anchor surfaces of {key!r} must be {S} step Machs x {R} regions")
                for s_, row in enumerate(rs.anchors):
                    for r_, surf in enumerate(row):
                        if surf is None:
                            continue
                        if surf.theta.shape != (p, d_z - 1):
                            raise ValueError(f"unsteady anchor surface of {key!r} must be over {d_z - 1} inputs "
                                             f"for {p} outputs")
                        if not (np.isfinite(rs.anchor_mach[s_, r_]) and rs.anchor_width[s_, r_] > 0.0):
                            raise ValueError(f"unsteady anchor surface of {key!r} at ({s_}, {r_}) has no step Mach "
                                             "or width")
            if rs.anchor_keep_seed is not None and (rs.anchors is None or rs.anchor_keep_seed.dtype != bool
                                                    or rs.anchor_keep_seed.shape != (S, R, p)):
                raise ValueError(f"unsteady anchor_keep_seed of {key!r} must be boolean of shape {(S, R, p)} "
                                 "on an anchored residual set")
            for a in (rs.z_lo, rs.z_hi):
                if not isinstance(a, np.ndarray) or a.shape != (d_z,) or not np.all(np.isfinite(a)):
                    raise ValueError(f"unsteady residual box of {key!r} must be finite of shape ({d_z},)")
            if np.any(rs.z_hi < rs.z_lo):
                raise ValueError(f"unsteady residual box of {key!r} has hi below lo")

    # -- ROM file -------------------------------------------------------------------
    def manifest(self) -> dict[str, Any]:
        """The manifest entry (array names are derived from it)."""
        res = {}
        for key in sorted(self.residuals):
            rs = self.residuals[key]
            res[key] = {"surfaces": [[f"{_PREFIX}/residual/{key}/s{s}/r{r}" for r in range(len(row))]
                                     for s, row in enumerate(rs.surfaces)]}
            if rs.anchors is not None:
                res[key].update(
                    anchors=[[None if a is None else f"{_PREFIX}/residual/{key}/s{s}/a{r}" for r, a in enumerate(row)]
                             for s, row in enumerate(rs.anchors)],
                    anchor_mach=[[None if not np.isfinite(v) else float(v) for v in row] for row in rs.anchor_mach],
                    anchor_width=[[None if not np.isfinite(v) else float(v) for v in row] for row in rs.anchor_width],
                    anchor_taper=float(rs.anchor_taper), mach_index=int(rs.mach_index))
                if rs.anchor_keep_seed is not None:
                    res[key]["anchor_keep_seed"] = rs.anchor_keep_seed.tolist()
        out = {"scheme": self.scheme, "extra_inputs": list(self.extra_inputs), "residuals": res}
        if self.output_schemes is not None:
            out["output_schemes"] = list(self.output_schemes)
        return out

    def to_arrays(self) -> dict[str, np.ndarray]:
        arrays = {f"{_PREFIX}/lag_plus": self.lag_plus, f"{_PREFIX}/lag_minus": self.lag_minus}
        for key, entry in self.manifest()["residuals"].items():
            rs = self.residuals[key]
            arrays[f"{_PREFIX}/residual/{key}/z_lo"] = rs.z_lo
            arrays[f"{_PREFIX}/residual/{key}/z_hi"] = rs.z_hi
            for grid, surfs in ((entry["surfaces"], rs.surfaces), (entry.get("anchors"), rs.anchors)):
                for s, row in enumerate(grid or ()):
                    for r, sp in enumerate(row):
                        if sp is not None:
                            for name, a in surfs[s][r].to_arrays().items():
                                arrays[f"{sp}/{name}"] = np.asarray(a)
        return arrays

    @classmethod
    def from_manifest(cls, entry: Any, arrays: Mapping[str, np.ndarray]) -> "UnsteadyCorrection":
        """Rebuild from the manifest entry and the file's arrays; ``ValueError``/``KeyError`` on a malformed one."""
        if not isinstance(entry, dict) or not isinstance(entry.get("scheme"), str):
            raise ValueError("manifest field 'unsteady_correction' must be an object with a 'scheme'")
        extra = entry.get("extra_inputs", [])
        res_spec = entry.get("residuals", {})
        if not isinstance(extra, list) or not all(isinstance(e, str) for e in extra) or not isinstance(res_spec, dict):
            raise ValueError("manifest field 'unsteady_correction' has malformed 'extra_inputs' or 'residuals'")
        residuals = {}
        def surface(sp):
            if sp is None:
                return None
            if not isinstance(sp, str):
                raise ValueError("manifest field 'unsteady_correction' names a surface with a non-string")
            return KrigingSurfaces.from_arrays({n[len(sp) + 1 :]: a for n, a in arrays.items() if n.startswith(sp + "/")})

        def grid_of(v):
            if v is None:
                return np.full((0, 0), np.nan)
            return np.array([[np.nan if x is None else float(x) for x in row] for row in v], dtype=np.float64)

        for key, spec in res_spec.items():
            surfaces = tuple(tuple(surface(sp) for sp in row) for row in spec["surfaces"])
            if any(a is None for row in surfaces for a in row):
                raise ValueError("manifest field 'unsteady_correction' lacks a residual surface")
            extra_kw = {}
            if spec.get("anchors") is not None:
                extra_kw = dict(anchors=tuple(tuple(surface(sp) for sp in row) for row in spec["anchors"]),
                                anchor_mach=grid_of(spec.get("anchor_mach")),
                                anchor_width=grid_of(spec.get("anchor_width")),
                                anchor_taper=float(spec.get("anchor_taper", 0.0)),
                                mach_index=int(spec.get("mach_index", -1)))
                keep = spec.get("anchor_keep_seed")
                if keep is not None:
                    arr = np.array(keep)
                    if arr.dtype != bool:
                        raise ValueError("manifest field 'unsteady_correction' has a non-boolean 'anchor_keep_seed'")
                    extra_kw["anchor_keep_seed"] = arr
            residuals[key] = ResidualSet(surfaces=surfaces,
                                         z_lo=np.asarray(arrays[f"{_PREFIX}/residual/{key}/z_lo"], dtype=np.float64),
                                         z_hi=np.asarray(arrays[f"{_PREFIX}/residual/{key}/z_hi"], dtype=np.float64),
                                         **extra_kw)
        per_output = entry.get("output_schemes")
        if per_output is not None and (not isinstance(per_output, list)
                                       or not all(isinstance(o, str) for o in per_output)):
            raise ValueError("manifest field 'unsteady_correction' has malformed 'output_schemes'")
        return cls(scheme=entry["scheme"], lag_plus=np.asarray(arrays[f"{_PREFIX}/lag_plus"]),
                   lag_minus=np.asarray(arrays[f"{_PREFIX}/lag_minus"]), extra_inputs=tuple(extra),
                   residuals=residuals, output_schemes=None if per_output is None else tuple(per_output))
