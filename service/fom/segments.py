"""The Method of Segments (seed sec. 4.3.1): a simplified model of the AGARD
wing reference model built from steady rigid-wing runs only.

1. the semi-span is cut into ``n_segments`` (11) chordwise-rigid segments of equal width;
2. the wing model (:class:`~.wing.AgardWing`, same settings) is "run" steady and rigid over a
   lattice of (Mach, angle of attack): every strip at the same incidence, no deformation;
3. each segment's lift, drag and pitching moment (about its own mid-span quarter chord) are
   summed from the strips it covers; the alpha = 0 runs are splined along Mach and the
   secant slopes over alpha kriged, one smt ``KRG`` per segment and quantity, split into
   sub- and supersonic surfaces at ``region_edge``;
4. at a modal state each segment takes one angle of attack from the deformation at its
   mid-span (``segment_angle``: the thin-airfoil mean slope of the deformed chord, or the
   leading-to-trailing-edge chord line of the seed), plunge neglected;
5. its loads come off its surfaces at (Mach, alpha_s) and are summed with the segment areas
   and moment arms into ``cl, cd, cm`` and the generalized forces.

What it leaves out of the full model: memory and surface velocities (``simulate`` is
quasi-steady), the spanwise variation of incidence inside a segment, the spanwise coupling
of the circulation (and with ``segment_angle = "chord-line"`` the chordwise camber of the
modes). The kriging fits are done once per process and settings, on first use (1-4 s).
Agreement with the full model: ``docs/models.md``, section 5.
"""

from __future__ import annotations

import functools
import json
import math
import threading
from dataclasses import dataclass
from typing import Any, Mapping

import numpy as np
from threadpoolctl import threadpool_limits

from ..options import Options
from .interface import FullOrderModel, ModelInfo
from .wing import AgardWing

__all__ = ["MethodOfSegments", "DEFAULT_TABLE_MACHS", "DEFAULT_TABLE_ALPHAS"]

#: Mach lattice of the rigid runs: denser through the transonic region
DEFAULT_TABLE_MACHS = [0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.85, 0.875, 0.9, 0.915, 0.93, 0.945, 0.96, 0.98, 1.0,
                       1.02, 1.05, 1.075, 1.1, 1.15, 1.2, 1.3, 1.4, 1.5, 1.7, 2.0, 2.4, 2.7, 3.0]
#: angles of attack of the rigid runs [deg], mirrored to negative angles
DEFAULT_TABLE_ALPHAS = [0.0, 1.5, 3.0, 4.5, 6.0, 8.0, 10.0, 12.5, 15.0]

_FIT_MEMO: dict[str, "_Surfaces"] = {}
_FIT_LOCK = threading.Lock()
_POWERS = np.array([1.0, 2.0, 1.0])  # cl, cm odd in alpha; cd even


class _RegionSlopes:
    """The segment surfaces of one Mach region, evaluated together.

    Each segment's ``KrigingSurfaces`` (3 outputs, fitted by smt ``KRG``, constant trend) is kept
    and its predictor ``y = y_mean + y_std (beta + r(x)^T gamma)``, ``r_i = exp(-sum_d theta_d
    (x_d - x_id)^2)`` on standardized inputs, is evaluated for all segments at once, each at its
    own angle of attack: the same formula as ``KrigingSurfaces.predict``, one numpy pass instead
    of one call per segment.
    """

    def __init__(self, surfaces: list[Any]):
        first = surfaces[0]
        for k in surfaces[1:]:
            if not (np.array_equal(k.x_train, first.x_train) and np.array_equal(k.x_offset, first.x_offset)
                    and np.array_equal(k.x_scale, first.x_scale)):
                raise ValueError("segment surfaces of one region must share their training inputs")
        if any(k.poly != "constant" or k.corr != "squar_exp" for k in surfaces):
            raise ValueError("segment surfaces must use a constant trend and squar_exp correlation")
        self.surfaces = surfaces
        self.offset, self.scale = first.x_offset, first.x_scale
        self.x_norm = (first.x_train - first.x_offset) / first.x_scale  # (n, 2)
        self.theta = np.stack([k.theta for k in surfaces])  # (n_seg, 3, 2)
        self.gamma = np.stack([k.gamma for k in surfaces])  # (n_seg, 3, n)
        self.beta = np.stack([k.beta[:, 0] for k in surfaces])  # (n_seg, 3)
        self.y_mean = np.stack([k.y_mean for k in surfaces])
        self.y_std = np.stack([k.y_std for k in surfaces])
        self.shared_theta = bool(np.all(self.theta == self.theta[0, 0]))

    def predict(self, zeta: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """``(N, n_seg, 3)`` at Mach coordinate ``zeta`` (N,) and segment angles ``alpha`` (N, n_seg)."""
        N, S = alpha.shape
        n = self.x_norm.shape[0]
        out = np.empty((N, S, 3))
        block = max(1, (1 << 20) // (S * n * (1 if self.shared_theta else 3)))
        for b0 in range(0, N, block):
            z = (zeta[b0 : b0 + block] - self.offset[0]) / self.scale[0]
            a = (alpha[b0 : b0 + block] - self.offset[1]) / self.scale[1]
            dz2 = (z[:, None] - self.x_norm[None, :, 0]) ** 2  # (b, n)
            da2 = (a[:, :, None] - self.x_norm[None, None, :, 1]) ** 2  # (b, S, n)
            if self.shared_theta:
                t = self.theta[0, 0]
                r = np.exp(-(t[0] * dz2[:, None, :] + t[1] * da2))  # (b, S, n)
                acc = np.einsum("bsn,sqn->bsq", r, self.gamma)
            else:
                r = np.exp(-(self.theta[None, :, :, 0, None] * dz2[:, None, None, :]
                             + self.theta[None, :, :, 1, None] * da2[:, :, None, :]))  # (b, S, 3, n)
                acc = np.einsum("bsqn,sqn->bsq", r, self.gamma)
            out[b0 : b0 + block] = self.y_mean + self.y_std * (self.beta + acc)
        return out


@functools.cache
def _wing_option_names() -> tuple[str, ...]:
    """The options this model shares with the wing it stands for."""
    opts = Options("wing")
    AgardWing._declare_options(AgardWing.__new__(AgardWing), opts)
    return tuple(opt.name for opt in opts.declarations())


@dataclass(frozen=True)
class _Surfaces:
    base: Any  # CubicSpline: Mach -> (n_seg, 3) segment coefficients at alpha = 0
    slopes: list  # [region] -> _RegionSlopes of (dcl/alpha, dcd/alpha^2, dcm/alpha) over (mach coordinate, alpha)


class MethodOfSegments(FullOrderModel):
    """Method of Segments on the AGARD wing reference model (seed sec. 4.3.1): steady, rigid-segment, kriged.

    Takes every :class:`AgardWing` option (the wing it stands for) plus its own; same
    conditions, modes and outputs as the wing, so it serves as a ``[simplified]`` model.
    """

    kind = "agard-wing-segments"

    def _declare_options(self, options: Options) -> None:
        AgardWing._declare_options(self, options)  # type: ignore[arg-type]  # the wing's options, same meaning
        options.declare(
            "n_segments", 11, types=int, desc="Chordwise-rigid spanwise segments of equal width (seed: 11).",
            check=lambda v: v >= 1, check_desc="must be an integer >= 1",
        )
        options.declare(
            "table_machs", list(DEFAULT_TABLE_MACHS), types=list,
            desc="Mach numbers of the steady rigid runs (sorted, within [0.1, 5]; include region_edge).",
            check=lambda v: len(v) >= 2 and all(isinstance(x, (int, float)) and 0.1 <= x <= 5 for x in v)
            and list(v) == sorted(set(v)),
            check_desc="must be a sorted list of at least two distinct Mach numbers within [0.1, 5]",
        )
        options.declare(
            "table_alphas", list(DEFAULT_TABLE_ALPHAS), types=list,
            desc="Angles of attack [deg] of the steady rigid runs, >= 0, starting at 0 (mirrored: the section is symmetric).",
            check=lambda v: len(v) >= 2 and v[0] == 0 and all(isinstance(x, (int, float)) for x in v)
            and list(v) == sorted(set(v)),
            check_desc="must be a sorted list of distinct angles starting at 0",
        )
        options.declare(
            "segment_angle", "thin-airfoil", types=str, values=("thin-airfoil", "chord-line"),
            desc="Segment angle of attack at mid-span: 'thin-airfoil' (the deformed chord's mean slope with the "
            "(1 - cos theta) weight, the angle of the flat plate with the same circulation) or 'chord-line' "
            "(leading to trailing edge, the literal chordwise-rigid segment).",
        )
        options.declare(
            "region_edge", 1.0, types=float,
            desc="Mach at which the segment surfaces split into sub- and supersonic regions (outside the table: one region).",
        )
        options.declare(
            "kriging_theta", [2.0, 0.5], types=list,
            desc="KRG squared-exponential hyperparameters (theta_Mach, theta_alpha) in smt's standardized inputs, "
            "held fixed (no optimizer run); the mean agreement with the wing model moves by about 0.1 percentage "
            "point with theta halved or doubled or at smt's likelihood optimum (kriging_optimize).",
            check=lambda v: len(v) == 2 and all(isinstance(x, (int, float)) and x > 0 for x in v),
            check_desc="must be a list of two numbers > 0",
        )
        options.declare(
            "kriging_optimize", False, types=bool,
            desc="Optimize theta by maximum likelihood (fit_surfaces) on the middle segment, per region and quantity, "
            "instead of kriging_theta (a few seconds more; slow on a busy machine).",
        )
        options.declare(
            "kriging_starts", 1, types=int, desc="Optimizer starts when kriging_optimize is true.",
            check=lambda v: v >= 1, check_desc="must be an integer >= 1",
        )
        options.declare(
            "alpha_limit", "clamp", types=str, values=("clamp", "error"),
            desc="Segment angles beyond the table: 'clamp' to the largest tabulated angle, or 'error'.",
        )

    def _setup(self) -> None:
        o = self.options
        self.wing = AgardWing({k: o[k] for k in _wing_option_names()})
        w = self.wing
        b, n = o["semi_span"], o["n_segments"]
        edges = np.linspace(0.0, b, n + 1)
        self.edges = edges
        self.y = 0.5 * (edges[:-1] + edges[1:])
        self.width = np.diff(edges)
        self.chord = w._chord(self.y)
        self.x_le = w._x_le(self.y)
        self.x_p = self.x_le + 0.25 * self.chord  # segment reference point: mid-span quarter chord
        self.area = self.chord * self.width  # exact: the chord is linear in y
        # share of each strip in each segment (overlap length / strip width)
        lo = w.y - 0.5 * w.dy
        hi = w.y + 0.5 * w.dy
        ov = np.clip(np.minimum(hi[None, :], edges[1:, None]) - np.maximum(lo[None, :], edges[:-1, None]), 0.0, None)
        self.share = ov / w.dy[None, :]  # (n_seg, J)
        # angle of attack per unit q_k at mid-span, and each mode's heave and pitch at x_p
        h = np.asarray(o["mode_amplitude"], dtype=float)
        if o["segment_angle"] == "chord-line":
            phi_le, _ = w.mode_shapes(self.x_le, self.y)
            phi_te, _ = w.mode_shapes(self.x_le + self.chord, self.y)
            self.alpha_per_q = -h[:, None] * (phi_te - phi_le) / self.chord  # (3, n_seg)
        else:  # thin-airfoil: the wing's own chordwise weighting, at the segment mid-span
            xc = self.x_le[:, None] + (w._xc - w.x_le[:, None])[:1] / w.chord[0] * self.chord[:, None]
            _, dphi = w.mode_shapes(xc, np.broadcast_to(self.y[:, None], xc.shape))
            self.alpha_per_q = -h[:, None] * (dphi @ w._wc)
        phi_p, dphi_p = w.mode_shapes(self.x_p, self.y)
        self.phi_p, self.theta_p = phi_p, -dphi_p
        self._alphas = np.radians(np.asarray(o["table_alphas"], dtype=float))
        self._machs = np.asarray(o["table_machs"], dtype=float)
        for M in (self._machs[0], self._machs[-1]):
            w._check_mach({"mach": float(M)}, None)
        e = o["region_edge"]
        self._split = bool(self._machs[0] < e < self._machs[-1])
        from scipy.interpolate import PchipInterpolator

        self._warp = PchipInterpolator(self._machs, np.arange(self._machs.size, dtype=float))
        self._surfaces: _Surfaces | None = None
        info = w.info
        self._info = ModelInfo(
            name="Method of Segments on the AGARD wing reference model (seed sec. 4.3.1)",
            conditions=info.conditions,
            modes=info.modes,
            outputs=info.outputs,
            dt=info.dt,
            description=(
                f"{n} chordwise-rigid segments, steady rigid runs of the wing model over {self._machs.size} Mach x "
                f"{2 * self._alphas.size - 1} angles, kriged per segment ({'sub/supersonic split at M = ' + format(e, 'g') if self._split else 'one region'}); "
                f"wing: {info.description}"
            ),
            units=dict(info.units),
        )

    @property
    def info(self) -> ModelInfo:
        return self._info

    # -- the rigid runs and their surfaces --------------------------------------------
    def rigid_table(self) -> tuple[np.ndarray, np.ndarray]:
        """The steady rigid runs: ``x`` (n, 2) = (Mach, alpha [rad]) over the lattice (negative angles mirrored)
        and ``y`` (n_seg, 3, n) = each segment's (cl, cd, cm about its mid-span quarter chord)."""
        w = self.wing
        alphas = np.concatenate([-self._alphas[:0:-1], self._alphas])
        xs, ys = [], []
        arm = w.x_qc[None, :] - self.x_p[:, None]  # (n_seg, J)
        wts = self.share * (w.chord * w.dy)[None, :] / self.area[:, None]
        for M in self._machs:
            cl, cd, cm = w.section_coefficients(np.full(alphas.size, M), np.repeat(alphas[:, None], w.y.size, axis=1))
            seg_cl = cl @ wts.T  # (n_alpha, n_seg)
            seg_cd = cd @ wts.T
            seg_cm = (cm * w.chord[None, :]) @ wts.T / self.chord[None, :] - np.einsum("aj,sj,sj->as", cl, arm, wts) / self.chord[None, :]
            xs.append(np.column_stack([np.full(alphas.size, M), alphas]))
            ys.append(np.stack([seg_cl, seg_cd, seg_cm], axis=0))  # (3, n_alpha, n_seg)
        x = np.concatenate(xs)
        y = np.concatenate(ys, axis=1).transpose(2, 0, 1)  # (n_seg, 3, n)
        return x, y

    def _memo_key(self) -> str:
        return json.dumps({k: v for k, v in self.options.as_dict().items() if k != "alpha_limit"}, sort_keys=True)

    def mach_coordinate(self, mach: Any) -> np.ndarray:
        """The Mach input of the surfaces: the table's own index coordinate (monotone cubic in Mach).

        The lattice is dense where the loads change fast (through Mach 1) and sparse where they
        change slowly; kriging over the lattice index instead of Mach makes one correlation length
        fit the whole range.
        """
        return self._warp(np.asarray(mach, dtype=float))

    def surfaces(self) -> "_Surfaces":
        """The fitted segment surfaces (on first use; shared by every instance with the same settings in a process)."""
        if self._surfaces is not None:
            return self._surfaces
        key = self._memo_key()
        with _FIT_LOCK:
            if key not in _FIT_MEMO:
                with threadpool_limits(limits=1, user_api="blas"):  # small factorizations: threads only contend
                    _FIT_MEMO[key] = self._fit()
            self._surfaces = _FIT_MEMO[key]
        return self._surfaces

    def _regions(self) -> list[np.ndarray]:
        """Table masks per Mach region (the edge Mach belongs to both)."""
        M = self._machs
        if not self._split:
            return [np.ones(M.size, dtype=bool)]
        e = self.options["region_edge"]
        return [M <= e, M >= e]

    def _fit(self) -> "_Surfaces":
        """Per segment: the alpha = 0 runs along Mach (monotone cubic) and kriged secant slopes over alpha.

        ``c_s(M, alpha) = c_s(M, 0) + alpha^p g_s(M, alpha)`` with ``p = 1`` for the odd ``cl, cm`` and
        ``p = 2`` for the even ``cd``: the surfaces are exact at ``alpha = 0`` (the undeformed wing's
        loads are the rigid runs themselves) and their relative error does not grow at small angles,
        where ``f_c`` is decided. ``g_s`` is one smt ``KRG`` per segment, quantity and Mach region over
        ``(mach_coordinate(M), alpha)``, fitted to the runs at ``alpha != 0`` with ``kriging_theta`` held
        fixed (or, with ``kriging_optimize``, smt's likelihood optimum on the middle segment, reused for
        the others).
        """
        import warnings

        from scipy.interpolate import CubicSpline

        from ..fit.kriging import KrigingFitWarning, fit_surfaces, refit_with_theta

        x, y = self.rigid_table()
        n_alpha = 2 * self._alphas.size - 1
        at_zero = x[:, 1] == 0.0
        base = y[:, :, at_zero]  # (n_seg, 3, n_mach)
        base_fn = CubicSpline(self._machs, base, axis=2)
        a = x[:, 1]
        safe = np.where(at_zero, 1.0, a)
        slope = (y - np.repeat(base, n_alpha, axis=2)) / (safe[None, None, :] ** _POWERS[None, :, None])
        xk = np.column_stack([self.mach_coordinate(x[:, 0]), a])
        o = self.options
        mid = o["n_segments"] // 2
        regions = []
        for mask in self._regions():
            rows = np.repeat(mask, n_alpha) & ~at_zero
            xr = xk[rows]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", KrigingFitWarning)
                if o["kriging_optimize"]:
                    theta = fit_surfaces(xr, slope[mid][:, rows], n_start=o["kriging_starts"],
                                         nugget=1e-8, seed=1).theta
                else:
                    theta = np.asarray(o["kriging_theta"], dtype=float)
                regions.append(_RegionSlopes([refit_with_theta(theta, xr, slope[s][:, rows], nugget=1e-8, seed=1)
                                              for s in range(o["n_segments"])]))
        return _Surfaces(base=base_fn, slopes=regions)

    # -- the FOM interface -------------------------------------------------------------
    def segment_alpha(self, q: np.ndarray) -> np.ndarray:
        """Chord-line angle of attack [rad] of each segment at mid-span, ``(N, n_seg)`` for ``q`` (N, 3)."""
        return math.radians(self.options["alpha0"]) + np.asarray(q, dtype=float) @ self.alpha_per_q

    def segment_coefficients(self, mach: np.ndarray, alpha: np.ndarray) -> np.ndarray:
        """Each segment's (cl, cd, cm) off its surfaces at Mach (N,) and its angle (N, n_seg): ``(N, n_seg, 3)``.

        Mach is held at the table's ends outside it; angles beyond the table follow ``alpha_limit``.
        """
        lim = self._alphas[-1]
        if self.options["alpha_limit"] == "error" and np.any(np.abs(alpha) > lim):
            raise ValueError(
                f"{self.kind}: a segment angle of attack {math.degrees(float(np.max(np.abs(alpha)))):.3g} deg is "
                f"beyond the rigid-run table (+-{math.degrees(lim):g} deg); widen table_alphas or set alpha_limit='clamp'"
            )
        alpha = np.clip(alpha, -lim, lim)
        mach = np.clip(np.asarray(mach, dtype=float), self._machs[0], self._machs[-1])
        surf = self.surfaces()
        out = np.moveaxis(surf.base(mach), -1, 0).copy()  # (N, n_seg, 3)
        zeta = self.mach_coordinate(mach)
        region = (mach > self.options["region_edge"]).astype(int) if self._split else np.zeros(mach.size, dtype=int)
        for r in np.unique(region):
            rows = np.flatnonzero(region == r)
            g = surf.slopes[r].predict(zeta[rows], alpha[rows])
            out[rows] += alpha[rows, :, None] ** _POWERS * g
        return out

    def _loads(self, mach: np.ndarray, q: np.ndarray) -> np.ndarray:
        c = self.segment_coefficients(mach, self.segment_alpha(q))
        cl, cd, cm = c[..., 0], c[..., 1], c[..., 2]
        w = self.wing
        wt = self.area / w.area  # segment area / S
        out = np.empty((len(mach), 6))
        out[:, 0] = cl @ wt
        out[:, 1] = cd @ wt
        out[:, 2] = (cm * self.chord - cl * (self.x_p - w.x_ref)) @ wt / w.c_ref
        out[:, 3:] = (cl * wt) @ self.phi_p.T + (cm * (self.chord * wt)) @ self.theta_p.T
        return out

    def steady(self, conditions: Mapping[str, float], q: np.ndarray) -> np.ndarray:
        """Summed segment loads ``(6,)`` at the held modal state ``q``."""
        q = self.wing._check_q(q, ndim=1)[None, :]
        mach = self.wing._check_mach(conditions, None)
        return self._loads(mach, q)[0]

    def simulate(self, conditions: Mapping[str, np.ndarray], q: np.ndarray) -> np.ndarray:
        """Quasi-steady history ``(N, 6)``: the steady segment loads at every row (no memory, no surface velocity)."""
        q = self.wing._check_q(q, ndim=2)
        mach = self.wing._check_mach(conditions, len(q))
        return self._loads(mach, q)

    def settle_steps(self, conditions: Mapping[str, float] | None = None) -> int:
        """Quasi-steady: settled at once."""
        return 2
