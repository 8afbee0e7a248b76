"""The numpy form of the online evaluator, as it was before the compiled kernel (aerorom commit f81f782).

Kept for tests only, as an oracle: the kernel (service/online/kernel.py) must agree with it within
``ORACLE_TOLERANCE`` (exp and the summation of constant kriging inputs differ in the last bits; Q0 now uses
numpy.interp's arithmetic). Not used by the product.
"""

from __future__ import annotations

import bisect
import threading
from typing import Iterable

import numpy as np

from aerorom_service.online.blend import MachBlend
from aerorom_service.online.convolution import SignedConvolution
from aerorom_service.online.evaluator import (FIELDS, InputError, RunResult, Simulation, SimulationOptions,
                                              correction_set)
from aerorom_service.online.statespace import rom_realization
from aerorom_service.online.unsteady_correction import resolve_scheme
from aerorom_service.rom.model import ReducedOrderModel
from aerorom_service.rom.surfaces import KrigingSurfaces, KrigingWorkspace

#: kernel vs this oracle, per field over a run: |a - b| <= ORACLE_TOLERANCE * (max |b| + max |delta| + 1)
ORACLE_TOLERANCE = 1e-10


class NumpySimulation:
    """The numpy evaluator the compiled kernel replaced (aerorom f81f782), kept as the tests' oracle."""

    def __init__(self, rom: ReducedOrderModel, options: SimulationOptions | None = None, *, fc_source=None, **kwargs):
        """``fc_source(s, x, out)``, for variant A, writes ``f_c`` (p,) for step Mach ``s`` at inputs ``x``."""
        if options is None:
            options = SimulationOptions(**kwargs)
        elif kwargs:
            raise TypeError("pass either options or keyword options, not both")
        self.rom = rom
        self.options = options
        self._fc_source = fc_source
        key, self._corr = correction_set(rom, options, fc_source)
        self._nc = len(rom.conditions)
        self._m = len(rom.modes)
        self._p = len(rom.outputs)
        self._mach_idx = rom.conditions.index(rom.blend_condition) if rom.blend_condition else None
        S = rom.step_machs.size
        if options.convolution == "state-space":  # channels (S, p), as below; computed once per ROM and tolerance
            self._conv = rom_realization(rom, options.realization_tol, options.realization_max_order).convolution()
        else:
            # (m, L, S, p): one contiguous block per mode, so each step is m axpy's
            self._conv = SignedConvolution(
                np.ascontiguousarray(rom.step_plus.transpose(1, 2, 0, 3)),
                np.ascontiguousarray(rom.step_minus.transpose(1, 2, 0, 3)),
            )
        self._blend = MachBlend(rom.step_machs, options.blend) if self._mach_idx is not None else None
        self._one_weight = np.ones(1)
        self._lo, self._hi = rom.box_lo, rom.box_hi
        self._delta = rom.delta
        self._x_eval = np.zeros(self._nc + self._m)
        self._x_row = np.zeros(self._nc + self._m)  # step()'s input row: scratch, nothing keeps it
        self._fc_s = np.zeros(self._p)
        self._work = ThreadWorkspaces(() if self._corr is None else
                                      (surf for per_region in self._corr.surfaces for surf in per_region))
        self._ylin_s = np.zeros((S, self._p))
        self._tmp = np.zeros(self._p)
        self._var_s = np.zeros(self._p)
        self._ylin_acc = np.zeros(self._p)
        self._extrapolate = options.out_of_box == "extrapolate"
        self._bits = (1 << np.arange(self._nc + self._m, dtype=np.int64))
        self._lo_list, self._hi_list = rom.box_lo.tolist(), rom.box_hi.tolist()
        self._q0_grid = rom.q0_machs.tolist()
        self._q0_slopes = np.diff(rom.q0_values, axis=0) if rom.q0_machs.size > 1 else None
        self._edges = self._corr.region_edges.tolist() if self._corr is not None else [-np.inf, np.inf]
        resolved = resolve_scheme(rom, options.fc_scheme, key, fc_source is not None)
        self._uc = None if resolved is None else UnsteadyState(
            resolved, n_conditions=self._nc, dt=rom.dt, lo=rom.box_lo, hi=rom.box_hi, extrapolate=self._extrapolate)
        self.n = 0

    # -- stepping -----------------------------------------------------------
    def run(self, conditions, q) -> RunResult:
        """Advance ``N`` steps: ``conditions`` ``(N, n_conditions)`` or a mapping of ``(N,)`` arrays, ``q`` ``(N, m)``.

        All rows are checked before the state moves, so a bad row leaves the run untouched.
        """
        try:
            qa = np.asarray(q, dtype=np.float64)
        except (TypeError, ValueError):
            raise InputError(f"q must be numbers of shape (N, {self._m})") from None
        if qa.ndim == 1 and self._m == 1:
            qa = qa[:, None]
        if qa.ndim != 2 or qa.shape[1] != self._m:
            raise InputError(f"q must have shape (N, {self._m}) for modes {list(self.rom.modes)}, got {qa.shape}")
        N = qa.shape[0]
        X = np.empty((N, self._nc + self._m))
        X[:, : self._nc] = self._conditions_table(conditions, N)
        X[:, self._nc :] = qa
        masks = self._check(X, where="row {i}: ")
        S, p = self._conv.channels
        rows = np.empty((N, len(FIELDS), p))
        weights = np.empty((N, S))
        var = np.empty((N, p)) if self.options.fc_variance else None
        for i in range(N):
            self._advance(X[i], rows[i], weights[i], None if var is None else var[i], int(masks[i]))
        names = {"outputs": self.rom.outputs, "modes": self.rom.modes, "conditions": self.rom.conditions}
        fields = {f: np.ascontiguousarray(rows[:, k]) for k, f in enumerate(FIELDS)}
        return RunResult(weights=weights, out_of_box=masks, fc_variance=var, names=names, **fields)

    # -- internals ----------------------------------------------------------
    def _advance(self, x: np.ndarray, rows: np.ndarray, weights: np.ndarray, var, mask: int) -> None:
        """One step from the checked input row ``x`` (conditions, modes; out-of-box ``mask``) into ``rows``."""
        if mask == 0 or self._extrapolate:
            xe = x  # inside the box, clamping changes nothing
        else:
            xe = np.clip(x, self._lo, self._hi, out=self._x_eval)
        q = x[self._nc :]
        y_conv_s = self._conv.push(q)  # (S, p)
        self.n = self._conv.n
        if self._uc is not None:
            self._uc.push(q)
        if self._mach_idx is None:
            mach = None
            w = self._one_weight
        else:
            mach = float(xe[self._mach_idx])
            w = self._blend.weights(mach)
        weights[:] = w
        outputs, y_conv, y_lin, fc, y_corr, q0 = rows[0], rows[1], rows[2], rows[3], rows[4], rows[5]
        self._q0(mach, q0)
        ylin_s = self._conv.settled(q, out=self._ylin_s)
        region = self._region(mach)
        if w.size == 1 or w[0] == 1.0 or w[-1] == 1.0:
            # one step-response Mach carries the whole weight: evaluate straight into the rows
            s = 0 if w.size == 1 or w[0] == 1.0 else w.size - 1
            np.copyto(y_conv, y_conv_s[s])
            np.copyto(y_lin, ylin_s[s])
            self._correct(s, region, xe, y_conv, fc, y_corr, var)
        else:
            self._ylin_acc.fill(0.0)
            for buf in (y_corr, fc, y_conv, y_lin):
                buf.fill(0.0)
            fc_s, tmp = self._fc_s, self._tmp
            for s in np.flatnonzero(w):
                ws = float(w[s])
                vs = self._var_s if var is not None else None
                self._correct(s, region, xe, y_conv_s[s], fc_s, tmp, vs)
                y_corr += ws * tmp
                fc += ws * fc_s
                y_conv += ws * y_conv_s[s]
                y_lin += ws * ylin_s[s]
                if var is not None:
                    self._ylin_acc += ws * vs
            if var is not None:
                np.copyto(var, self._ylin_acc)
        np.add(q0, y_corr, out=outputs)

    def _correct(self, s: int, region: int, xe: np.ndarray, ycs: np.ndarray, fc: np.ndarray, y_corr: np.ndarray,
                 var) -> None:
        """``f_c`` off the surface of step Mach ``s`` and ``y_corr = f_c (y_conv + delta) - delta`` (eq. C.4)."""
        if self._corr is None:
            if self._fc_source is None:
                fc.fill(1.0)
                np.copyto(y_corr, ycs)
            else:
                self._fc_source(s, xe if self._uc is None else self._uc.point(s, xe), fc)
                np.add(ycs, self._delta, out=y_corr)
                np.multiply(y_corr, fc, out=y_corr)
                np.subtract(y_corr, self._delta, out=y_corr)
            if var is not None:
                var.fill(0.0)
            return
        surf = self._corr.surfaces[s][region]
        if self._uc is None:
            surf.predict_into(xe, fc, self._work[id(surf)])
        else:
            self._uc.fc_into(s, region, surf, self._work[id(surf)], xe, fc)
        np.add(ycs, self._delta, out=y_corr)
        np.multiply(y_corr, fc, out=y_corr)
        np.subtract(y_corr, self._delta, out=y_corr)
        if var is not None:
            if self._uc is None:
                np.copyto(var, surf.variance(xe[None, :])[0])
            else:  # at the point each output's scheme looks f_c up (the seed surface's variance, eq. 2.21)
                np.copyto(var, surf.variance(self._uc.point(s, xe)[None, :])[0])
                if self._uc._steady_mask is not None:
                    np.copyto(var, surf.variance(xe[None, :])[0], where=self._uc._steady_mask)

    def _region(self, mach: float | None) -> int:
        edges = self._edges
        if mach is None or len(edges) <= 2:
            return 0
        r = bisect.bisect_right(edges, mach) - 1
        return min(max(r, 0), len(edges) - 2)

    def _q0(self, mach: float | None, out: np.ndarray) -> None:
        grid, vals = self._q0_grid, self.rom.q0_values
        if mach is None or len(grid) == 1:
            np.copyto(out, vals[0])
            return
        j = min(max(bisect.bisect_right(grid, mach) - 1, 0), len(grid) - 2)
        t = (mach - grid[j]) / (grid[j + 1] - grid[j])
        if not self._extrapolate:
            t = min(max(t, 0.0), 1.0)
        np.multiply(self._q0_slopes[j], t, out=out)
        out += vals[j]

    # input parsing and checks: the evaluator's own (they are not the arithmetic under test)
    _check = Simulation._check
    _conditions_table = Simulation._conditions_table


# -- what the numpy evaluator needed: per-thread predictor workspaces and the schemes' state ----------
_THREAD = threading.local()


class ThreadWorkspaces:
    """``{id(surface): KrigingWorkspace}`` for ``surfaces``, each the calling thread's own.

    A workspace is scratch (``predict_into`` writes every buffer it reads; ``f[0]``
    stays 1), so one per surface and thread serves every evaluator of that thread
    with the same bits: sessions of one ROM then share them instead of holding
    ~300 kB each on the default ROM (docs/reliability.md, "Hostile peers"). Keyed by
    the surface's shape too, since an id may later belong to another surface.
    """

    __slots__ = ("_shapes",)

    def __init__(self, surfaces: Iterable["KrigingSurfaces"]):
        self._shapes = {id(s): s._shape for s in surfaces}

    def __getitem__(self, key: int) -> KrigingWorkspace:
        shape = self._shapes[key]
        pool = _THREAD.__dict__.setdefault("workspaces", {})
        w = pool.get((key, shape))
        if w is None:
            w = pool[(key, shape)] = KrigingWorkspace(*shape)
        return w


class UnsteadyState:
    """One run's state for a scheme: the lag deficits ``r[s, i]`` (FIR in scatter form), last inputs, velocities.

    ``push(q)`` advances one step; then ``point(s, xe)`` is the ``f_c`` lookup
    row at step Mach ``s`` and ``fc_into`` evaluates the scheme there. The
    arithmetic per row is elementwise and fixed, so streamed, batch
    and served runs get identical bits (the served path is the compiled kernel, online/kernel.py, with the same
    arithmetic; this class computes the build's training features and is the tests' oracle).
    """

    def __init__(self, resolved, *, n_conditions: int, dt: float, lo: np.ndarray, hi: np.ndarray, extrapolate: bool):
        """``resolved`` from :func:`resolve_scheme`; ``lo``, ``hi`` the ROM's box; ``extrapolate``: no clipping of ``q_eff``."""
        self.scheme, hp, hm, self.residual, extra, per_output, own = (*resolved, None, False)[:7]
        # the ROM's own choice near its step Machs (ResidualSet.anchor_keep_seed); an explicit scheme runs pure
        self._keep_seed = own and self.residual is not None and self.residual.anchor_keep_seed is not None
        self.output_schemes = per_output
        # per-output schemes: outputs looked up at the instantaneous q (steady) / given no residual (not augmented)
        self._steady_mask = self._aug_mask = None
        if per_output is not None:
            po = np.array(per_output)
            self._steady_mask = (po == "steady") if np.any(po == "steady") else None
            if self.residual is not None:
                self._aug_mask = (po == "augmented").astype(np.float64)
        if per_output is not None or self._keep_seed:
            p_out = len(per_output) if per_output is not None else self.residual.anchor_keep_seed.shape[-1]
            self._fc_seed, self._fc_tmp = np.zeros(p_out), np.zeros(p_out)  # K(q), once per lookup
        S, m, L = hp.shape
        self._S, self._m, self._L, self._nc = S, m, L, n_conditions
        self._cp = np.ascontiguousarray((1.0 - hp).transpose(1, 2, 0))  # (m, L, S)
        self._cm = np.ascontiguousarray((1.0 - hm).transpose(1, 2, 0))
        self._live = [bool(np.any(self._cp[i] != 0.0) or np.any(self._cm[i] != 0.0)) for i in range(m)]
        self._dt = float(dt)
        self._lo, self._hi = lo[n_conditions:], hi[n_conditions:]
        self._clip = not extrapolate
        self._extra = tuple(extra)
        self._acc = np.zeros((m, 2 * L, S))
        self._tmp = np.empty((L, S))
        self.r = np.zeros((S, m))
        self.rate = np.zeros(m)
        self.q_eff = np.zeros((S, m))
        self.lag_rate = np.zeros((S, m))  # (q_eff[n] - q_eff[n-1]) / dt
        self._qe_old = np.zeros((S, m))
        self._prev = np.zeros(m)  # q[n-1]
        self._w = 0
        self._pt = np.zeros(n_conditions + m)
        if self.residual is not None:
            d_z = n_conditions + m * (1 + len(self._extra))
            self._z = np.zeros(d_z)
            self._z0 = np.zeros(d_z)
            p = self.residual.surfaces[0][0].n_outputs
            self._res_a, self._res_b = np.zeros(p), np.zeros(p)
            self._work = ThreadWorkspaces(surf for grid in (self.residual.surfaces, self.residual.anchors or ())
                                          for row in grid for surf in row if surf is not None)
            if self.residual.anchors is not None:
                self._keep = np.delete(np.arange(d_z), self.residual.mach_index)
                self._za, self._za0 = np.zeros(d_z - 1), np.zeros(d_z - 1)

    def push(self, q: np.ndarray) -> None:
        """Advance one step with modal inputs ``q`` (m,): ``r``, ``rate`` and ``q_eff`` of this step."""
        L, w, acc, tmp = self._L, self._w, self._acc, self._tmp
        prev = self._prev
        for i in range(self._m):
            qi, qp = float(q[i]), float(prev[i])
            self.rate[i] = (qi - qp) / self._dt
            if not self._live[i]:
                continue
            dp = (qi if qi > 0.0 else 0.0) - (qp if qp > 0.0 else 0.0)
            dm = (-qi if qi < 0.0 else 0.0) - (-qp if qp < 0.0 else 0.0)
            win = acc[i, w : w + L]
            if dp != 0.0:
                np.multiply(self._cp[i], dp, out=tmp)
                np.add(win, tmp, out=win)
            if dm != 0.0:
                np.multiply(self._cm[i], dm, out=tmp)
                np.subtract(win, tmp, out=win)
        np.copyto(self.r, acc[:, w, :].T)
        np.copyto(prev, q)
        if w + 1 == L:
            acc[:, :L] = acc[:, L:]
            acc[:, L:] = 0.0
            self._w = 0
        else:
            self._w = w + 1
        np.copyto(self._qe_old, self.q_eff)
        np.subtract(prev[None, :], self.r, out=self.q_eff)
        if self._clip:
            np.clip(self.q_eff, self._lo, self._hi, out=self.q_eff)
        np.subtract(self.q_eff, self._qe_old, out=self.lag_rate)
        np.divide(self.lag_rate, self._dt, out=self.lag_rate)

    def point(self, s: int, xe: np.ndarray) -> np.ndarray:
        """The lookup row ``(c, q_eff[s])`` (a buffer, valid until the next call)."""
        pt = self._pt
        pt[: self._nc] = xe[: self._nc]
        pt[self._nc :] = self.q_eff[s]
        return pt

    def _coords(self, s: int, pt: np.ndarray, z: np.ndarray, z0: np.ndarray) -> None:
        d0 = pt.size
        z[:d0] = pt
        z0[:d0] = pt
        z0[d0:] = 0.0
        k = d0
        m = self._m
        for e in self._extra:
            z[k : k + m] = self.r[s] if e == "lag" else (self.rate if e == "rate" else self.lag_rate[s])
            k += m
        np.clip(z, self.residual.z_lo, self.residual.z_hi, out=z)
        np.clip(z0, self.residual.z_lo, self.residual.z_hi, out=z0)

    def fc_into(self, s: int, region: int, surf: KrigingSurfaces, work, xe: np.ndarray, fc: np.ndarray) -> None:
        """``f_c`` of step Mach ``s``, region ``region`` (p,) into ``fc``, from the seed surface ``surf``."""
        pt = self.point(s, xe)
        surf.predict_into(pt, fc, work)
        seed_done = self._steady_mask is not None
        if seed_done:
            surf.predict_into(xe, self._fc_seed, work)
            np.copyto(fc, self._fc_seed, where=self._steady_mask)
        if self.residual is None:
            return
        res = self.residual.surfaces[s][region]
        wk = self._work[id(res)]
        self._coords(s, pt, self._z, self._z0)
        a, b = self._res_a, self._res_b
        res.predict_into(self._z, a, wk)
        res.predict_into(self._z0, b, wk)
        np.subtract(a, b, out=a)
        anc = self.residual.anchor(s, region)
        if anc is not None:
            psi = self.residual.taper(s, region, float(pt[self.residual.mach_index]))
            np.multiply(a, psi, out=a)
            if self._aug_mask is not None:
                np.multiply(a, self._aug_mask, out=a)
            np.add(fc, a, out=fc)
            wk = self._work[id(anc)]
            np.take(self._z, self._keep, out=self._za)
            np.take(self._z0, self._keep, out=self._za0)
            anc.predict_into(self._za, a, wk)
            anc.predict_into(self._za0, b, wk)
            np.subtract(a, b, out=a)
        if self._aug_mask is not None:
            np.multiply(a, self._aug_mask, out=a)  # 0.0 for the outputs that run 'lagged' or 'steady'
        np.add(fc, a, out=fc)
        keep = self.residual.keep_seed(s, region) if self._keep_seed else None  # only where anchored: psi is set
        if keep is not None and psi < 1.0:  # K(q) + psi (f_c - K(q)): the seed's value at the step Mach
            if not seed_done:
                surf.predict_into(xe, self._fc_seed, work)
            tmp = self._fc_tmp
            np.subtract(fc, self._fc_seed, out=tmp)
            np.multiply(tmp, psi, out=tmp)
            np.add(self._fc_seed, tmp, out=tmp)
            np.copyto(fc, tmp, where=keep)
