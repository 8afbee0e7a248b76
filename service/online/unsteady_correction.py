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
module derives lag functions and resolves which scheme a run uses; the compiled kernel
(``online/kernel.py``) runs it, per step, for serving and for the build's training features alike.
"""

from __future__ import annotations

import numpy as np

from ..rom.unsteady import SCHEMES

__all__ = ["lag_functions", "resolve_scheme"]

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
