"""Unsteady-aware correction factors: ``f_c`` that knows the run's memory (beyond the seed, its sec. 6.5).

The seed looks the correction factor up at the instantaneous inputs,
``f_c(c, q[n])`` (eqs. 2.10, 2.13), and applies it to a convolution output
that lags them (eq. C.4). The schemes here change only where, and with what,
``f_c`` is looked up; ``y_corr = f_c (y_conv + delta) - delta`` stays.

``"steady"`` (the seed)
    ``f_c[s] = K_s(c, q[n])``.

``"lagged"`` (lag-consistent effective amplitudes)
    ``f_c[s] = K_s(c, q_eff[s])`` with, per mode ``i`` and sign part
    ``u = u+ - u-`` (as the convolution splits it),

        q_eff,i[n] = q_i[n] - r_i[n],   r_i[n] = sum_{j=0}^{L-2} (1 - h_i[j]) (du_i[n-j])

    ``du[k] = u[k] - u[k-1]``: ``q_eff`` is the Duhamel sum of the input with
    the mode's own *lag function* ``h_i`` (:func:`lag_functions`): its step
    responses normalised by their settled values (one least-squares shape
    over the outputs), with the grid-velocity impulse removed (lower monotone
    envelope, clipped to [0, 1]). ``q_eff`` is the amplitude the linear ROM's
    lagging part has reached; its impulse coefficients are >= 0 and sum to 1,
    so it is a weighted mean of past inputs and never leaves their range.

``"augmented"`` (unsteady coordinates as extra kriging dimensions)
    ``f_c[s] = K_s(c, q_eff[s]) + E_s(z) - E_s(z0)``, ``z = (c, q_eff[s],
    extra...)`` with the per-mode ``extra_inputs`` of the ROM among ``r[s]``
    (``"lag"``), ``v_i = (q_i[n] - q_i[n-1]) / dt`` (``"rate"``, the modal
    velocity) and ``(q_eff[n] - q_eff[n-1]) / dt`` (``"lagrate"``); ``z0`` the
    same point with the extra inputs 0; ``E_s`` is a kriging surface of
    ``(y_fom - Q0 + delta) / (y_conv[s] + delta) - K_s(c, q_eff[s])`` sampled
    along full-order sinusoidal runs (``service/offline/unsteady.py``).

Steady limit: a held input makes every ``du`` in the last ``L - 1`` steps
exactly zero, so ``r``, ``v`` and the rate of ``q_eff`` are ``0.0``, ``q_eff = q`` and
``z = z0`` bit for bit: both schemes return the seed's ``f_c`` with the
same bits. Equations, reasoning and measurements:
``docs/studies/unsteady-correction.md``.

What a ROM stores of a scheme (``UnsteadyCorrection``, ``ResidualSet``, the
manifest entry and arrays) is ROM data, in ``service/rom/unsteady.py``; this
module is the numerics that run it (and derive lag functions at build time).
"""

from __future__ import annotations

from typing import Mapping

import numpy as np

from ..rom.surfaces import KrigingSurfaces
from ..rom.unsteady import SCHEMES
from .kriging import ThreadWorkspaces

__all__ = ["lag_functions", "UnsteadyState", "resolve_scheme"]

def lag_functions(step_plus: np.ndarray, step_minus: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Lag functions ``h+``, ``h-`` ``(S, m, L)`` of the step responses ``(S, m, L, p)`` (+1 and -1 steps).

    Per step Mach ``s``, mode ``i`` and sign: outputs are scaled by their
    largest settled magnitude over every mode and sign, then
    ``h[j] = sum_k H_k[j] H_k[inf] / sum_k H_k[inf]^2`` (the least-squares common
    shape of ``H_k[j] ~ h[j] H_k[inf]``); ``h[L-1] = 1``. The lag is the lower
    monotone envelope ``min_{j' >= j} h[j']`` clipped to [0, 1]; the first
    sample, where a step puts its grid-velocity impulse (eq. 2.18), is kept
    only if it lies on that rise. A mode with no settled response has
    ``h = 1`` (no lag: the seed's lookup).
    """
    sp = np.asarray(step_plus, dtype=np.float64)
    sm = np.asarray(step_minus, dtype=np.float64)
    if sp.shape != sm.shape or sp.ndim != 4:
        raise ValueError(f"step responses must share a shape (S, m, L, p); got {sp.shape} and {sm.shape}")
    scale = np.maximum(np.abs(sp[:, :, -1]).max(axis=(0, 1)), np.abs(sm[:, :, -1]).max(axis=(0, 1)))
    keep = scale > 0.0
    return _lag_one(sp, scale, keep), _lag_one(sm, scale, keep)


def _lag_one(step: np.ndarray, scale: np.ndarray, keep: np.ndarray) -> np.ndarray:
    S, m, L, _ = step.shape
    Hn = step[..., keep] / scale[keep]
    Hinf = Hn[:, :, -1]
    den = np.einsum("smk,smk->sm", Hinf, Hinf)
    num = np.einsum("smjk,smk->smj", Hn, Hinf)
    with np.errstate(invalid="ignore", divide="ignore"):
        h = np.where(den[..., None] > 0.0, num / np.where(den > 0.0, den, 1.0)[..., None], 1.0)
    h[..., -1] = 1.0
    env = np.clip(np.minimum.accumulate(h[..., ::-1], axis=-1)[..., ::-1], 0.0, 1.0)
    if L > 1:
        first = h[..., 0]
        env[..., 0] = np.where((first >= 0.0) & (first <= env[..., 1]), first, env[..., 1])
    env[..., -1] = 1.0
    return np.ascontiguousarray(env)


def resolve_scheme(rom, requested: str | None, corr_key: str | None, direct: bool):
    """``(scheme, lag_plus, lag_minus, residual_set, extra_inputs, output_schemes)`` a run uses, or ``None`` for
    the seed's form.

    ``requested`` ``None`` takes the ROM's own scheme (``"steady"`` for ROM files
    without one), per output where the ROM chose per output (``output_schemes``;
    ``None`` in the result: one scheme for all); an ``"augmented"`` ROM run on a
    correction set without residual surfaces (variant B without them, variant
    A) falls back to ``"lagged"``. Asked for explicitly, a scheme holds for every
    output and ``"augmented"`` needs the surfaces. ``"lagged"`` works on any ROM
    (lag functions are derived from the step responses when the file has none).
    The linear variant has no ``f_c``.
    """
    uc = getattr(rom, "unsteady", None)
    if requested is not None and requested not in SCHEMES:
        raise ValueError(f"fc_scheme must be one of {list(SCHEMES)} (or None: the ROM's own), got {requested!r}")
    scheme = requested if requested is not None else (uc.scheme if uc is not None else "steady")
    per_output = uc.output_schemes if (requested is None and uc is not None and not direct) else None
    if per_output is not None:
        per_output = tuple(per_output)
        if "augmented" in per_output and (corr_key is None or corr_key not in uc.residuals):
            per_output = tuple("lagged" if o == "augmented" else o for o in per_output)
        scheme = max(per_output, key=SCHEMES.index)
        if len(set(per_output)) == 1:
            per_output = None
    if scheme == "steady" or (corr_key is None and not direct):
        return None
    residual = None
    if scheme == "augmented":
        residual = uc.residuals.get(corr_key) if (uc is not None and corr_key is not None) else None
        if residual is None:
            if requested == "augmented":
                have = sorted(uc.residuals) if uc is not None else []
                raise ValueError(
                    f"fc_scheme 'augmented' needs residual surfaces for correction set "
                    f"'{corr_key if corr_key is not None else 'direct (variant A)'}'; this ROM has them for: "
                    f"{', '.join(have) or 'none'} (build with [unsteady] scheme = 'augmented')")
            scheme = "lagged"
    if uc is not None:
        hp, hm = uc.lag_plus, uc.lag_minus
    else:
        hp, hm = lag_functions(rom.step_plus, rom.step_minus)
    if scheme == "lagged" and np.all(hp == 1.0) and np.all(hm == 1.0):
        return None  # no lag anywhere (e.g. piston theory): q_eff = q, the seed's form exactly
    return (scheme, hp, hm, residual, (tuple(uc.extra_inputs) if residual is not None else ()), per_output,
            requested is None)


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

    def reset(self) -> None:
        self._acc.fill(0.0)
        self._prev.fill(0.0)
        self.r.fill(0.0)
        self.rate.fill(0.0)
        self.q_eff.fill(0.0)
        self.lag_rate.fill(0.0)
        self._w = 0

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

    def state(self) -> dict[str, np.ndarray]:
        L = self._L
        return {"unsteady_lags": np.ascontiguousarray(self._acc[:, self._w : self._w + L]),
                "unsteady_prev": self._prev.copy(), "unsteady_qeff": self.q_eff.copy()}

    def load_state(self, state: Mapping[str, np.ndarray]) -> None:
        if not {"unsteady_lags", "unsteady_prev", "unsteady_qeff"} <= set(state):
            raise ValueError("the state lacks the unsteady correction's arrays (unsteady_lags, _prev, _qeff): "
                             "it was saved from a run with another correction-factor scheme")
        lags = np.asarray(state["unsteady_lags"], dtype=np.float64)
        prev = np.asarray(state["unsteady_prev"], dtype=np.float64)
        qeff = np.asarray(state["unsteady_qeff"], dtype=np.float64)
        if lags.shape != (self._m, self._L, self._S) or prev.shape != (self._m,) or qeff.shape != (self._S, self._m):
            raise ValueError(f"unsteady state has shapes {lags.shape}, {prev.shape}, {qeff.shape}; expected "
                             f"{(self._m, self._L, self._S)}, {(self._m,)}, {(self._S, self._m)}")
        self._acc.fill(0.0)
        self._acc[:, : self._L] = lags
        self._w = 0
        np.copyto(self._prev, prev)  # r, the rates and q_eff are recomputed by the next push, before any lookup
        np.copyto(self.q_eff, qeff)
