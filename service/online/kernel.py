"""The compiled step kernel: the one evaluation path of every run (step, run, step_many; served, offline, replay).

A ROM with its run options is *packed* once (:class:`Packed`): every constant
the step reads (impulse coefficients, settled responses, box, blend, Q0
table, region edges, ``delta``, each kriging surface's standardised training
inputs, ``-theta``, ``gamma``, ``beta``, scalings, the unsteady scheme's lag
coefficients, residual boxes and masks) goes into one float64 and one int64
array, with offsets in the int array. A run's state and scratch are two more
arrays (:class:`KernelState`). A step is then one call of a numba function
with six arguments; no allocation and no interpreted code per step, and the
GIL released inside.

Per step (seed app. A, "ROM Simulation"): sign-aware convolution of the step
responses (eq. 2.6), the lag deficits of the unsteady scheme, blend weights
(sec. 5.4), ``Q0(M)``, the Mach region, ``f_c`` off the kriging surfaces
(eq. 2.13; ``"lagged"`` / ``"augmented"`` lookups of
``online/unsteady_correction.py``), ``y_corr = f_c (y_conv + delta) - delta``
(eq. C.4) and ``Q = Q0 + sum_s w_s y_corr[s]``.

Bits: the operations and their order are those of the numpy evaluator this
replaced (elementwise IEEE arithmetic, numpy's pairwise sums, no fused
multiply-add), except ``exp``, which is the C library's here and numpy's own
SIMD routine there (they differ in the last bit for ~5% of arguments), and
the kriging inputs that are constant for a ROM (lag coordinates of modes
without lag, the zero extra inputs of ``z0``), whose terms are summed once at
packing. The kernel is the reference: streamed, batched, served and replayed
runs share it and agree bit for bit on one machine; ``tests/test_kernel.py``
holds the numpy form as an oracle within a stated tolerance.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
import numpy as np
from numba import njit

from ..rom.formulas import blend_weights_into, corrected_into, interp_row, region_index

__all__ = ["IS_N", "Packed", "KernelState", "pack", "advance", "advance_run", "box_mask", "begin", "finish", "exp_into", "run_features", "N_FIELDS"]

N_FIELDS = 6  # rows: outputs, y_conv, y_lin, fc, y_corr, q0

# -- int header: indices into I ------------------------------------------------------------------------------
(NC, NM, NP, NS, NL, NR, EXTRAP, MACH, NEAREST, HAS_CORR, EXT_FC, EXACT_CONV, SCHEME, N_EXTRA, LIVE_ANY,
 HAS_STEADY_MASK, HAS_AUG_MASK, KEEP_SEED, ANCHORED, RES_MACH, G_Q0,
 O_LO, O_HI, O_MACHS, O_Q0X, O_Q0F, O_EDGES, O_DELTA, O_GP, O_GM, O_HP, O_HM,
 O_CP, O_CM, O_LIVE, O_DT, O_EXTRA, O_STEADY_MASK, O_AUG_MASK, O_KEEP, O_ZLO, O_ZHI, O_AMACH, O_AWIDTH, O_ATAPER,
 O_KEEP_ROW, O_VK, O_VE, O_VE0, O_VA, O_VA0, O_ZKEEP,
 # state offsets (float state st / int state ist)
 T_ACC, T_UACC, T_PREV, T_R, T_RATE, T_QEFF, T_QOLD, T_LRATE,
 T_XE, T_YCS, T_YLS, T_W, T_PT, T_Z, T_Z0, T_ZA, T_ZA0, T_FCS, T_TMP, T_A, T_B, T_SEED, T_TMP2, T_ARG, T_XS,
 T_FCEXT, T_FK, T_BITS, T_STACK, T_DIST, T_SIZE,
 HEADER) = range(84)
# int state
IS_W, IS_N, IS_UW, IS_REGION, IS_SIZE = range(5)
# view table: per view VIEW_FIELDS ints
(V_N, V_D, V_K, V_SQUARE, V_POWER, V_XOFF, V_XSCALE, V_XNT, V_NTH, V_GAMMA, V_BETA, V_YMEAN, V_YSTD, V_ARG0,
 V_NLIVE, V_LIVE, VIEW_FIELDS) = range(17)

EXTRA_CODES = {"lag": 0, "rate": 1, "lagrate": 2}
SCHEME_CODES = {None: 0, "lagged": 1, "augmented": 2}


def _drop_stale_cache() -> None:
    """numba's disk cache checks each function's own file only: drop this module's entries when a file whose
    compiled functions it calls (rom/formulas.py) is newer, so an edit there cannot leave stale machine code."""
    from ..rom import formulas

    here = Path(__file__).resolve()
    cache = here.parent / "__pycache__"
    try:
        newest = max(Path(formulas.__file__).stat().st_mtime, here.stat().st_mtime)
        for f in cache.glob(f"{here.stem}.*.nb[ic]"):
            if f.stat().st_mtime < newest:
                f.unlink(missing_ok=True)
    except OSError:
        pass  # a read-only install: its sources do not change


_drop_stale_cache()


class _Pool:
    """Append-only float64 / int64 pools; ``add`` returns the offset of what it appended."""

    def __init__(self, dtype):
        self.parts, self.size, self.dtype = [], 0, dtype

    def add(self, a) -> int:
        a = np.ascontiguousarray(np.asarray(a, dtype=self.dtype).reshape(-1))
        off = self.size
        self.parts.append(a)
        self.size += a.size
        return off

    def array(self) -> np.ndarray:
        out = np.concatenate(self.parts) if self.parts else np.zeros(0, self.dtype)
        out.flags.writeable = False
        return out


@dataclass(frozen=True, eq=False)
class Packed:
    """One ROM with one set of run options, packed for the kernel (shared by every run of them)."""

    F: np.ndarray  # float64 constants
    I: np.ndarray  # int64 header, offsets and tables
    state_size: int
    max_n: int


def _view(F: _Pool, tab: list, surf, z_const: dict[int, float] | None = None) -> int:
    """Append a view of ``surf`` to ``tab``: its constant input columns ``{col: value}`` folded into ``arg0``."""
    n, d = surf.x_train.shape
    p = surf.y_train.shape[0]
    k = 1 if surf.poly == "constant" else d + 1
    xn = (surf.x_train - surf.x_offset) / surf.x_scale  # (n, d), as KrigingSurfaces standardises
    xnt = np.ascontiguousarray(xn.T)
    nth = np.ascontiguousarray(-surf.theta)  # (p, d)
    const = dict(z_const or {})
    live = [c for c in range(d) if c not in const]
    arg0_off = -1
    if const:
        arg0 = np.zeros((p, n))
        for c in sorted(const):
            xs = (const[c] - surf.x_offset[c]) / surf.x_scale[c]
            dx = xs - xnt[c]
            t = dx * dx if surf.power == 2.0 else np.abs(dx) ** surf.power
            arg0 += nth[:, c : c + 1] * t[None, :]
        arg0_off = F.add(arg0)
    row = [0] * VIEW_FIELDS
    row[V_N], row[V_D], row[V_K] = n, d, k
    row[V_SQUARE] = 1 if surf.power == 2.0 else 0
    row[V_POWER] = F.add([surf.power])
    row[V_XOFF], row[V_XSCALE] = F.add(surf.x_offset), F.add(surf.x_scale)
    row[V_XNT], row[V_NTH], row[V_GAMMA] = F.add(xnt), F.add(nth), F.add(surf.gamma)
    row[V_BETA], row[V_YMEAN], row[V_YSTD] = F.add(surf.beta), F.add(surf.y_mean), F.add(surf.y_std)
    row[V_ARG0] = arg0_off
    row[V_NLIVE] = len(live)
    row[V_LIVE] = -1  # filled by pack (int pool)
    tab.append((row, live))
    return len(tab) - 1


def pack(rom, *, conv_plus: np.ndarray | None, conv_minus: np.ndarray | None, corr, external_fc: bool,
         resolved, extrapolate: bool, nearest: bool) -> Packed:
    """Pack ``rom`` for the kernel.

    ``conv_plus``/``conv_minus``: the step responses ``(m, L, S, p)`` of the exact
    convolution (``None``: the convolution is computed outside, e.g. state-space);
    ``corr``: the correction set (``None``: linear, or ``external_fc``: ``f_c`` given per
    step, variant A); ``resolved``: :func:`~.unsteady_correction.resolve_scheme`'s result.
    """
    from .convolution import impulse_coefficients

    nc, m, p = len(rom.conditions), len(rom.modes), len(rom.outputs)
    S = rom.step_machs.size
    F, Ip = _Pool(np.float64), _Pool(np.int64)
    H = np.zeros(HEADER, dtype=np.int64)
    H[NC], H[NM], H[NP], H[NS] = nc, m, p, S
    H[EXTRAP], H[NEAREST] = int(extrapolate), int(nearest)
    H[MACH] = rom.conditions.index(rom.blend_condition) if rom.blend_condition else -1
    H[O_LO], H[O_HI] = F.add(rom.box_lo), F.add(rom.box_hi)
    H[O_MACHS] = F.add(rom.step_machs)
    H[G_Q0] = rom.q0_machs.size
    H[O_Q0X], H[O_Q0F] = F.add(rom.q0_machs), F.add(rom.q0_values)
    edges = corr.region_edges if corr is not None else np.array([-np.inf, np.inf])
    H[NR] = edges.size - 1
    H[O_EDGES] = F.add(edges)
    H[O_DELTA] = F.add(rom.delta)
    L = rom.step_plus.shape[2]
    H[NL] = L
    H[EXACT_CONV] = int(conv_plus is not None)
    if conv_plus is not None:
        H[O_GP] = F.add(impulse_coefficients(np.asarray(conv_plus, dtype=np.float64)))
        H[O_GM] = F.add(impulse_coefficients(np.asarray(conv_minus, dtype=np.float64)))
    H[O_HP] = F.add(rom.step_plus[:, :, -1].transpose(1, 0, 2))  # (m, S, p) settled responses
    H[O_HM] = F.add(rom.step_minus[:, :, -1].transpose(1, 0, 2))
    H[HAS_CORR] = int(corr is not None)
    H[EXT_FC] = int(external_fc)

    views: list = []
    R = int(H[NR])
    vk = np.full(S * R, -1, dtype=np.int64)
    if corr is not None:
        for s in range(S):
            for r in range(R):
                vk[s * R + r] = _view(F, views, corr.surfaces[s][r])
    scheme = None if resolved is None else resolved[0]
    H[SCHEME] = SCHEME_CODES[scheme if scheme != "steady" else None]
    ve = np.full(S * R, -1, dtype=np.int64)
    ve0, va, va0 = ve.copy(), ve.copy(), ve.copy()
    d_z = nc + m
    if resolved is not None:
        scheme, hp, hm, residual, extra, per_output, own = (*resolved, None, False)[:7]
        cp = np.ascontiguousarray((1.0 - hp).transpose(1, 2, 0))  # (m, L, S)
        cm = np.ascontiguousarray((1.0 - hm).transpose(1, 2, 0))
        live = np.array([bool(np.any(cp[i] != 0.0) or np.any(cm[i] != 0.0)) for i in range(m)])
        H[O_CP], H[O_CM] = F.add(cp), F.add(cm)
        H[O_LIVE] = Ip.add(live.astype(np.int64))
        H[LIVE_ANY] = int(live.any())
        H[O_DT] = F.add([float(rom.dt)])
        H[N_EXTRA] = len(extra)
        H[O_EXTRA] = Ip.add([EXTRA_CODES[e] for e in extra] or [0])
        keep_seed = bool(own) and residual is not None and residual.anchor_keep_seed is not None
        H[KEEP_SEED] = int(keep_seed)
        if per_output is not None:
            po = np.array(per_output)
            if np.any(po == "steady"):
                H[HAS_STEADY_MASK] = 1
                H[O_STEADY_MASK] = Ip.add((po == "steady").astype(np.int64))
            if residual is not None:
                H[HAS_AUG_MASK] = 1
                H[O_AUG_MASK] = F.add((po == "augmented").astype(np.float64))
        if residual is not None:
            d_z = nc + m * (1 + len(extra))
            H[O_ZLO], H[O_ZHI] = F.add(residual.z_lo), F.add(residual.z_hi)
            zlo, zhi = residual.z_lo, residual.z_hi

            def clip0(c):
                return float(min(max(0.0, zlo[c]), zhi[c]))

            # constant columns: the box pins them, or (z) lag coordinates of modes without lag, (z0) every extra input
            pinned = {c: float(zlo[c]) for c in range(d_z) if zlo[c] == zhi[c]}
            const_z = dict(pinned)
            for e_k, e in enumerate(extra):
                if e == "lag":
                    for i in range(m):
                        if not live[i]:
                            const_z.setdefault(nc + m * (1 + e_k) + i, clip0(nc + m * (1 + e_k) + i))
            const_z0 = dict(pinned)
            for c in range(nc + m, d_z):
                const_z0.setdefault(c, clip0(c))
            anchored = residual.anchors is not None
            H[ANCHORED] = int(anchored)
            if anchored:
                keep_cols = np.delete(np.arange(d_z), residual.mach_index)
                H[O_ZKEEP] = Ip.add(keep_cols)
                H[RES_MACH] = residual.mach_index
                H[O_AMACH] = F.add(np.nan_to_num(residual.anchor_mach, nan=0.0))
                H[O_AWIDTH] = F.add(np.nan_to_num(residual.anchor_width, nan=1.0))
                H[O_ATAPER] = F.add([residual.anchor_taper])
                ks = residual.anchor_keep_seed
                keep_rows = np.zeros((S, R, p), dtype=np.int64)
                has_keep = np.zeros(S * R, dtype=np.int64)
                if ks is not None:
                    for s in range(S):
                        for r in range(R):
                            if residual.anchor(s, r) is not None and ks[s, r].any():
                                keep_rows[s, r] = ks[s, r]
                                has_keep[s * R + r] = 1
                H[O_KEEP] = Ip.add(keep_rows)
                H[O_KEEP_ROW] = Ip.add(has_keep)
                new_col = {int(c): k for k, c in enumerate(keep_cols)}
            for s in range(S):
                for r in range(R):
                    surf = residual.surfaces[s][r]
                    ve[s * R + r] = _view(F, views, surf, const_z)
                    ve0[s * R + r] = _view(F, views, surf, const_z0)
                    anc = residual.anchor(s, r) if anchored else None
                    if anc is not None:
                        va[s * R + r] = _view(F, views, anc, {new_col[c]: v for c, v in const_z.items() if c in new_col})
                        va0[s * R + r] = _view(F, views, anc, {new_col[c]: v for c, v in const_z0.items() if c in new_col})
    H[O_VK], H[O_VE], H[O_VE0], H[O_VA], H[O_VA0] = (Ip.add(a) for a in (vk, ve, ve0, va, va0))
    # view table after the header's pool entries: live-column lists first
    rows = []
    for row, live_cols in views:
        row[V_LIVE] = Ip.add(np.asarray(live_cols, dtype=np.int64)) if live_cols else Ip.add([0])
        rows.append(row)
    view_base = Ip.add(np.asarray(rows, dtype=np.int64).reshape(-1)) if rows else Ip.add([0])
    max_n = max([row[V_N] for row in rows], default=1)
    max_d = max([row[V_D] for row in rows] + [d_z, nc + m], default=1)

    # state layout
    C = S * p
    sizes = [
        (T_ACC, 2 * L * C if conv_plus is not None else 0), (T_UACC, m * 2 * L * S if resolved is not None else 0),
        (T_PREV, m), (T_R, S * m), (T_RATE, m), (T_QEFF, S * m), (T_QOLD, S * m), (T_LRATE, S * m),
        (T_XE, nc + m), (T_YCS, C), (T_YLS, C), (T_W, S), (T_PT, nc + m), (T_Z, d_z), (T_Z0, d_z),
        (T_ZA, d_z), (T_ZA0, d_z), (T_FCS, p), (T_TMP, p), (T_A, p), (T_B, p), (T_SEED, p), (T_TMP2, p),
        (T_ARG, max_n), (T_XS, max_d), (T_FCEXT, C), (T_FK, max_d + 1), (T_BITS, 2 * max_n), (T_STACK, 4 * 64), (T_DIST, max_d * max_n),
    ]
    off = 0
    for key, size in sizes:
        H[key] = off
        off += size
    H[T_SIZE] = off
    I = np.concatenate([H, Ip.array() + 0]) if Ip.size else H.copy()
    # pool offsets are relative to the pool: shift the ones stored in H and the view table by HEADER
    shift = [O_LIVE, O_EXTRA, O_STEADY_MASK, O_ZKEEP, O_KEEP, O_KEEP_ROW, O_VK, O_VE, O_VE0, O_VA, O_VA0]
    for key in shift:
        I[key] += HEADER
    I = np.concatenate([I, [view_base + HEADER]])  # last entry: the view table
    for v in range(len(rows)):
        I[HEADER + view_base + v * VIEW_FIELDS + V_LIVE] += HEADER
    I.flags.writeable = False
    return Packed(F=F.array(), I=I, state_size=off, max_n=max_n)


class KernelState:
    """One run's state and scratch for a :class:`Packed` ROM (float and int arrays), with snapshot I/O."""

    __slots__ = ("packed", "st", "ist")

    def __init__(self, packed: Packed):
        self.packed = packed
        self.st = np.zeros(packed.state_size)
        self.ist = np.zeros(IS_SIZE, dtype=np.int64)

    @property
    def n(self) -> int:
        return int(self.ist[IS_N])

    def reset(self) -> None:
        self.st.fill(0.0)
        self.ist.fill(0)

    def _part(self, key: int, shape) -> np.ndarray:
        o = int(self.packed.I[key])
        return self.st[o : o + int(np.prod(shape))].reshape(shape)

    def dims(self):
        I = self.packed.I
        return int(I[NC]), int(I[NM]), int(I[NP]), int(I[NS]), int(I[NL])

    def y_conv_channels(self) -> np.ndarray:
        """``y_conv[s]`` buffer ``(S, p)`` the kernel reads when the convolution is computed outside it."""
        nc, m, p, S, L = self.dims()
        return self._part(T_YCS, (S, p))

    def fc_external(self) -> np.ndarray:
        """``f_c[s]`` buffer ``(S, p)`` the kernel reads for variant A."""
        nc, m, p, S, L = self.dims()
        return self._part(T_FCEXT, (S, p))

    def x_eval(self) -> np.ndarray:
        """This step's inputs as the surfaces see them (clamped to the box unless extrapolating)."""
        nc, m, p, S, L = self.dims()
        return self._part(T_XE, (nc + m,))

    def weights(self) -> np.ndarray:
        """This step's blend weights ``(S,)``."""
        return self._part(T_W, (int(self.packed.I[NS]),))

    def region(self) -> int:
        return int(self.ist[IS_REGION])

    def q_eff(self) -> np.ndarray:
        nc, m, p, S, L = self.dims()
        return self._part(T_QEFF, (S, m))

    def conv_state(self) -> dict[str, np.ndarray]:
        nc, m, p, S, L = self.dims()
        acc = self._part(T_ACC, (2 * L, S, p))
        w = int(self.ist[IS_W])
        return {"lags": np.ascontiguousarray(acc[w : w + L]), "n": np.array(self.n, dtype=np.int64)}

    def load_conv_state(self, state) -> None:
        nc, m, p, S, L = self.dims()
        lags = np.asarray(state["lags"], dtype=np.float64)
        if lags.shape != (L, S, p):
            raise ValueError(f"convolution state has shape {lags.shape}, expected {(L, S, p)}")
        acc = self._part(T_ACC, (2 * L, S, p))
        acc.fill(0.0)
        acc[:L] = lags
        self.ist[IS_W] = 0
        self.ist[IS_N] = int(state["n"])

    def unsteady_state(self) -> dict[str, np.ndarray]:
        nc, m, p, S, L = self.dims()
        acc = self._part(T_UACC, (m, 2 * L, S))
        w = int(self.ist[IS_UW])
        return {"unsteady_lags": np.ascontiguousarray(acc[:, w : w + L]),
                "unsteady_prev": self._part(T_PREV, (m,)).copy(), "unsteady_qeff": self._part(T_QEFF, (S, m)).copy()}

    def load_unsteady_state(self, state) -> None:
        nc, m, p, S, L = self.dims()
        if not {"unsteady_lags", "unsteady_prev", "unsteady_qeff"} <= set(state):
            raise ValueError("the state lacks the unsteady correction's arrays (unsteady_lags, _prev, _qeff): "
                             "it was saved from a run with another correction-factor scheme")
        lags = np.asarray(state["unsteady_lags"], dtype=np.float64)
        prev = np.asarray(state["unsteady_prev"], dtype=np.float64)
        qeff = np.asarray(state["unsteady_qeff"], dtype=np.float64)
        if lags.shape != (m, L, S) or prev.shape != (m,) or qeff.shape != (S, m):
            raise ValueError(f"unsteady state has shapes {lags.shape}, {prev.shape}, {qeff.shape}; expected "
                             f"{(m, L, S)}, {(m,)}, {(S, m)}")
        acc = self._part(T_UACC, (m, 2 * L, S))
        acc.fill(0.0)
        acc[:, :L] = lags
        self.ist[IS_UW] = 0
        self._part(T_PREV, (m,))[:] = prev
        self._part(T_QEFF, (S, m))[:] = qeff


# -- compiled code --------------------------------------------------------------------------------------------

# exp: fdlibm's e_exp.c (< 1 ulp) in basic IEEE operations only, so the loop vectorises (libm's scalar exp
# cost 5 ns a call, most of a step) and gives the same bits on every x86-64 machine and C library
_P1, _P2, _P3 = 1.66666666666666019037e-01, -2.77777777770155933842e-03, 6.61375632143793436117e-05
_P4, _P5 = -1.65339022054652515390e-06, 4.13813679705723846039e-08
_LN2_HI, _LN2_LO, _INV_LN2 = 6.93147180369123816490e-01, 1.90821492927058770002e-10, 1.44269504088896338700e+00
_ROUND = 6755399441055744.0  # 1.5 * 2**52: (v + _ROUND) - _ROUND rounds v to an integer


@njit(cache=True, nogil=True, error_model="numpy")
def exp_into(a, n, bits):  # pragma: no cover - compiled
    """``a[:n] = exp(a[:n])`` in place; ``bits`` int64 scratch ``(2 n,)``. Within 1 ulp of the C library's exp."""
    scale = bits.view(np.float64)
    k_lo, k_hi = bits[:n], bits[n : 2 * n]
    for i in range(n):
        x = a[i]
        x = x if x > -746.0 else -746.0  # exp underflows to 0 below, overflows above
        x = x if x < 709.7 else 709.7
        kf = (_INV_LN2 * x + _ROUND) - _ROUND
        hi = x - kf * _LN2_HI
        lo = kf * _LN2_LO
        r = hi - lo
        t = r * r
        c = r - t * (_P1 + t * (_P2 + t * (_P3 + t * (_P4 + t * _P5))))
        a[i] = 1.0 - ((lo - (r * c) / (2.0 - c)) - hi)
        k = np.int64(kf)
        k1 = k >> 1  # 2**k as two normal factors, so results down to the subnormals round once
        k_lo[i] = (k1 + 1023) << 52
        k_hi[i] = (k - k1 + 1023) << 52
    s_lo, s_hi = scale[:n], scale[n : 2 * n]
    for i in range(n):
        a[i] = a[i] * s_lo[i] * s_hi[i]


@njit(cache=True, nogil=True, error_model="numpy")
def _block_sum(a, lo, n):  # pragma: no cover - compiled
    """numpy's pairwise-sum leaf (``n <= 128``): 8 accumulators, or in order below 8."""
    if n < 8:
        res = 0.0
        for i in range(n):
            res += a[lo + i]
        return res
    r0, r1, r2, r3 = a[lo], a[lo + 1], a[lo + 2], a[lo + 3]
    r4, r5, r6, r7 = a[lo + 4], a[lo + 5], a[lo + 6], a[lo + 7]
    i = 8
    end = n - n % 8
    while i < end:
        r0 += a[lo + i]
        r1 += a[lo + i + 1]
        r2 += a[lo + i + 2]
        r3 += a[lo + i + 3]
        r4 += a[lo + i + 4]
        r5 += a[lo + i + 5]
        r6 += a[lo + i + 6]
        r7 += a[lo + i + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += a[lo + i]
        i += 1
    return res


@njit(cache=True, nogil=True, error_model="numpy")
def _pairwise(a, lo, n, stack, vals):  # pragma: no cover - compiled
    """numpy's pairwise summation of ``a[lo:lo+n]`` (blocks of 128 halved at multiples of 8): the same bits.

    The halving tree is walked with an explicit stack (``stack`` int64 (3 * 64,), ``vals`` (64,)): numba
    cannot cache recursive functions reliably.
    """
    if n <= 128:
        return _block_sum(a, lo, n)
    top = 1
    stack[0], stack[1], stack[2] = lo, n, 0
    nv = 0
    while top > 0:
        b = 3 * (top - 1)
        slo, sn, state = stack[b], stack[b + 1], stack[b + 2]
        if sn <= 128:
            vals[nv] = _block_sum(a, slo, sn)
            nv += 1
            top -= 1
            continue
        h = sn // 2
        h -= h % 8
        if state == 0:
            stack[b + 2] = 1
            stack[b + 3], stack[b + 4], stack[b + 5] = slo, h, 0
            top += 1
        elif state == 1:
            stack[b + 2] = 2
            stack[b + 3], stack[b + 4], stack[b + 5] = slo + h, sn - h, 0
            top += 1
        else:
            vals[nv - 2] = vals[nv - 2] + vals[nv - 1]
            nv -= 1
            top -= 1
    return vals[0]


@njit(cache=True, nogil=True, error_model="numpy")
def _krig(F, I, view, x, out, st):  # pragma: no cover - compiled
    """Kriging predictor (eq. 2.13) of view ``view`` at ``x`` (its full d inputs) into ``out`` (p,)."""
    vb = I[I.size - 1] + view * VIEW_FIELDS
    n, d, k = I[vb + V_N], I[vb + V_D], I[vb + V_K]
    square = I[vb + V_SQUARE] == 1
    power = F[I[vb + V_POWER]]
    xoff, xsc, xnt, nth = I[vb + V_XOFF], I[vb + V_XSCALE], I[vb + V_XNT], I[vb + V_NTH]
    gam, beta, ymean, ystd = I[vb + V_GAMMA], I[vb + V_BETA], I[vb + V_YMEAN], I[vb + V_YSTD]
    arg0, nlive, livep = I[vb + V_ARG0], I[vb + V_NLIVE], I[vb + V_LIVE]
    p = out.size
    arg = st[I[T_ARG] : I[T_ARG] + n]
    xs = st[I[T_XS] : I[T_XS] + d]
    bits = st[I[T_BITS] : I[T_BITS] + 2 * n].view(np.int64)
    stack = st[I[T_STACK] : I[T_STACK] + 3 * 64].view(np.int64)
    vals = st[I[T_STACK] + 3 * 64 : I[T_STACK] + 4 * 64]
    for c in range(d):
        xs[c] = (x[c] - F[xoff + c]) / F[xsc + c]
    dist = st[I[T_DIST] : I[T_DIST] + nlive * n]  # |x_c - x_ic|^power per live column, shared by the outputs
    for li in range(nlive):
        c = I[livep + li]
        xc = xs[c]
        row = F[xnt + c * n : xnt + (c + 1) * n]  # views, not offsets: the loops vectorise
        dc = dist[li * n : (li + 1) * n]
        if square:
            for i in range(n):
                dx = xc - row[i]
                dc[i] = dx * dx
        else:
            for i in range(n):
                dx = abs(xc - row[i])
                if power != 1.0:
                    dx = dx ** power
                dc[i] = dx
    for j in range(p):
        if arg0 >= 0:
            a0 = F[arg0 + j * n : arg0 + (j + 1) * n]
            for i in range(n):
                arg[i] = a0[i]
        else:
            for i in range(n):
                arg[i] = 0.0
        for li in range(nlive):
            wt = F[nth + j * d + I[livep + li]]
            dc = dist[li * n : (li + 1) * n]
            for i in range(n):
                arg[i] += wt * dc[i]
        exp_into(arg, n, bits)
        g = F[gam + j * n : gam + (j + 1) * n]
        for i in range(n):
            arg[i] = arg[i] * g[i]
        acc = _pairwise(arg, 0, n, stack, vals)
        if k == 1:
            v = F[beta + j] + acc
        else:  # f(x)^T beta, f = (1, xs): numpy's pairwise sum of the k products
            fk = st[I[T_FK] : I[T_FK] + k]
            fk[0] = F[beta + j * k] * 1.0
            for kk in range(1, k):
                fk[kk] = F[beta + j * k + kk] * xs[kk - 1]
            v = _pairwise(fk, 0, k, stack, vals) + acc
        v = F[ystd + j] * v
        out[j] = F[ymean + j] + v


@njit(cache=True, nogil=True, error_model="numpy")
def box_mask(F, I, x):  # pragma: no cover - compiled
    """Out-of-box bit mask of the input row ``x`` (bit k: input k outside), or -1 if an input is not finite."""
    d = I[NC] + I[NM]
    lo, hi = I[O_LO], I[O_HI]
    mask = 0
    for k in range(d):
        v = x[k]
        if not np.isfinite(v):
            return -1
        if not (F[lo + k] <= v <= F[hi + k]):
            mask |= 1 << k
    return mask


@njit(cache=True, nogil=True, error_model="numpy")
def _fold(buf, n):  # pragma: no cover - compiled
    """A lag window's buffer ``(2 n,)`` slid by its length: the second half to the front, zeros behind it."""
    front, back = buf[:n], buf[n : 2 * n]
    for j in range(n):
        front[j] = back[j]
        back[j] = 0.0


@njit(cache=True, nogil=True, error_model="numpy")
def _next_active(F, I, x, nc, m, LC, i):  # pragma: no cover - compiled
    """From mode ``i`` on, the next mode with a nonzero input: its impulse coefficients for that input's sign,
    ``|u|`` and the mode after it; ``|u| = 0.0`` when none is left."""
    while i < m:
        ui = x[nc + i]
        if ui > 0.0:
            return F[I[O_GP] + i * LC : I[O_GP] + (i + 1) * LC], ui, i + 1
        if ui < 0.0:
            return F[I[O_GM] + i * LC : I[O_GM] + (i + 1) * LC], -ui, i + 1
        i += 1
    return F[0:0], 0.0, m


@njit(cache=True, nogil=True, error_model="numpy")
def begin(F, I, st, ist, x):  # pragma: no cover - compiled
    """First half of a step from the checked row ``x``: states pushed, ``xe``, ``y_conv[s]``, ``y_lin[s]``, weights, region."""
    nc, m, p, S, L = I[NC], I[NM], I[NP], I[NS], I[NL]
    C = S * p
    d = nc + m
    xe = st[I[T_XE] : I[T_XE] + d]
    lo, hi = I[O_LO], I[O_HI]
    extrap = I[EXTRAP] == 1
    for k in range(d):
        v = x[k]
        if not extrap:
            if v < F[lo + k]:
                v = F[lo + k]
            if v > F[hi + k]:
                v = F[hi + k]
        xe[k] = v
    ycs = st[I[T_YCS] : I[T_YCS] + C]
    if I[EXACT_CONV] == 1:  # eq. 2.6 in scatter form (online/convolution.py)
        acc = st[I[T_ACC] : I[T_ACC] + 2 * L * C]
        w = ist[IS_W]
        LC = L * C
        win = acc[w * C : w * C + LC]  # views, not offsets: the loops vectorise
        # the active modes in order, added in passes of up to three: ((win + g0 u0) + g1 u1) + g2 u2 per element,
        # the rounding sequence of one pass per mode, with a third of the memory traffic
        i = 0
        while i < m:
            ga, ua, i = _next_active(F, I, x, nc, m, LC, i)
            if ua == 0.0:
                break
            gb, ub, i = _next_active(F, I, x, nc, m, LC, i)
            if ub == 0.0:
                for j in range(LC):
                    win[j] = win[j] + ga[j] * ua
                break
            gc, uc, i = _next_active(F, I, x, nc, m, LC, i)
            if uc == 0.0:
                for j in range(LC):
                    win[j] = (win[j] + ga[j] * ua) + gb[j] * ub
                break
            for j in range(LC):
                win[j] = ((win[j] + ga[j] * ua) + gb[j] * ub) + gc[j] * uc
        for j in range(C):
            ycs[j] = win[j]
        if w + 1 == L:
            _fold(acc, LC)
            ist[IS_W] = 0
        else:
            ist[IS_W] = w + 1
    ist[IS_N] += 1
    if I[SCHEME] != 0:
        _push_unsteady(F, I, st, ist, x)
    # settled linear response, products then sums in mode order
    yls = st[I[T_YLS] : I[T_YLS] + C]
    for j in range(C):
        yls[j] = 0.0
    for i in range(m):
        ui = x[nc + i]
        if ui > 0.0:
            h = I[O_HP] + i * C
        elif ui < 0.0:
            ui = -ui
            h = I[O_HM] + i * C
        else:
            continue
        for j in range(C):
            yls[j] = yls[j] + ui * F[h + j]
    # blend weights (sec. 5.4)
    wts = st[I[T_W] : I[T_W] + S]
    for s in range(S):
        wts[s] = 0.0
    mi = I[MACH]
    if mi < 0:
        wts[0] = 1.0
    else:
        mach = xe[mi]
        blend_weights_into(F[I[O_MACHS] : I[O_MACHS] + S], mach, I[NEAREST] == 1, wts)
        ist[IS_REGION] = region_index(F[I[O_EDGES] : I[O_EDGES] + I[NR] + 1], mach)
    if mi < 0:
        ist[IS_REGION] = 0


@njit(cache=True, nogil=True, error_model="numpy")
def _push_unsteady(F, I, st, ist, x):  # pragma: no cover - compiled
    """The lag deficits ``r``, rates and ``q_eff`` of this step (online/unsteady_correction.py, "lagged")."""
    nc, m, S, L = I[NC], I[NM], I[NS], I[NL]
    acc = st[I[T_UACC] : I[T_UACC] + m * 2 * L * S]
    prev = st[I[T_PREV] : I[T_PREV] + m]
    r = st[I[T_R] : I[T_R] + S * m]
    rate = st[I[T_RATE] : I[T_RATE] + m]
    qeff = st[I[T_QEFF] : I[T_QEFF] + S * m]
    qold = st[I[T_QOLD] : I[T_QOLD] + S * m]
    lrate = st[I[T_LRATE] : I[T_LRATE] + S * m]
    dt = F[I[O_DT]]
    w = ist[IS_UW]
    LS = L * S
    for i in range(m):
        qi, qp = x[nc + i], prev[i]
        rate[i] = (qi - qp) / dt
        if I[I[O_LIVE] + i] == 0:
            continue
        dp = (qi if qi > 0.0 else 0.0) - (qp if qp > 0.0 else 0.0)
        dm = (-qi if qi < 0.0 else 0.0) - (-qp if qp < 0.0 else 0.0)
        win = acc[i * 2 * LS + w * S : i * 2 * LS + w * S + LS]
        if dp != 0.0:
            c = F[I[O_CP] + i * LS : I[O_CP] + (i + 1) * LS]
            for j in range(LS):
                win[j] = win[j] + c[j] * dp
        if dm != 0.0:
            c = F[I[O_CM] + i * LS : I[O_CM] + (i + 1) * LS]
            for j in range(LS):
                win[j] = win[j] - c[j] * dm
    for i in range(m):
        for s in range(S):
            r[s * m + i] = acc[i * 2 * LS + w * S + s]
        prev[i] = x[nc + i]
    if w + 1 == L:
        for i in range(m):
            _fold(acc[i * 2 * LS : (i + 1) * 2 * LS], LS)
        ist[IS_UW] = 0
    else:
        ist[IS_UW] = w + 1
    clip = I[EXTRAP] == 0
    lo, hi = I[O_LO] + nc, I[O_HI] + nc
    for s in range(S):
        for i in range(m):
            k = s * m + i
            qold[k] = qeff[k]
            v = prev[i] - r[k]
            if clip:
                if v < F[lo + i]:
                    v = F[lo + i]
                if v > F[hi + i]:
                    v = F[hi + i]
            qeff[k] = v
            lrate[k] = (v - qold[k]) / dt


@njit(cache=True, nogil=True, error_model="numpy")
def _fc_scheme(F, I, st, s, region, xe, fc):  # pragma: no cover - compiled
    """``f_c`` of step Mach ``s`` in ``region`` by the run's scheme (steady / lagged / augmented) into ``fc``."""
    nc, m, p, S, R = I[NC], I[NM], I[NP], I[NS], I[NR]
    sr = s * R + region
    vk = I[I[O_VK] + sr]
    if I[SCHEME] == 0:
        _krig(F, I, vk, xe, fc, st)
        return
    pt = st[I[T_PT] : I[T_PT] + nc + m]
    qeff = st[I[T_QEFF] : I[T_QEFF] + S * m]
    for k in range(nc):
        pt[k] = xe[k]
    for i in range(m):
        pt[nc + i] = qeff[s * m + i]
    _krig(F, I, vk, pt, fc, st)
    seed = st[I[T_SEED] : I[T_SEED] + p]
    seed_done = I[HAS_STEADY_MASK] == 1
    if seed_done:
        _krig(F, I, vk, xe, seed, st)
        sm = I[O_STEADY_MASK]
        for j in range(p):
            if I[sm + j] == 1:
                fc[j] = seed[j]
    if I[SCHEME] != 2:
        return
    d0 = nc + m
    ne = I[N_EXTRA]
    dz = d0 + m * ne
    z = st[I[T_Z] : I[T_Z] + dz]
    z0 = st[I[T_Z0] : I[T_Z0] + dz]
    for k in range(d0):
        z[k] = pt[k]
        z0[k] = pt[k]
    r = st[I[T_R] : I[T_R] + S * m]
    rate = st[I[T_RATE] : I[T_RATE] + m]
    lrate = st[I[T_LRATE] : I[T_LRATE] + S * m]
    for e in range(ne):
        code = I[I[O_EXTRA] + e]
        for i in range(m):
            k = d0 + e * m + i
            if code == 0:
                z[k] = r[s * m + i]
            elif code == 1:
                z[k] = rate[i]
            else:
                z[k] = lrate[s * m + i]
            z0[k] = 0.0
    zlo, zhi = I[O_ZLO], I[O_ZHI]
    for k in range(dz):
        a_, b_ = F[zlo + k], F[zhi + k]
        v = z[k]
        z[k] = b_ if (v if v > a_ else a_) > b_ else (v if v > a_ else a_)
        v = z0[k]
        z0[k] = b_ if (v if v > a_ else a_) > b_ else (v if v > a_ else a_)
    a = st[I[T_A] : I[T_A] + p]
    b = st[I[T_B] : I[T_B] + p]
    _krig(F, I, I[I[O_VE] + sr], z, a, st)
    _krig(F, I, I[I[O_VE0] + sr], z0, b, st)
    for j in range(p):
        a[j] = a[j] - b[j]
    has_aug = I[HAS_AUG_MASK] == 1
    am = I[O_AUG_MASK]
    psi = 1.0
    va = I[I[O_VA] + sr] if I[ANCHORED] == 1 else -1
    if va >= 0:
        mach = pt[I[RES_MACH]]
        ms = F[I[O_AMACH] + sr]
        span = F[I[O_AWIDTH] + sr] * F[I[O_ATAPER]]
        t = abs(mach - ms) / span
        if t > 1.0:
            t = 1.0
        psi = t * t * (3.0 - 2.0 * t)
        for j in range(p):
            v = a[j] * psi
            if has_aug:
                v = v * F[am + j]
            fc[j] = fc[j] + v
        za = st[I[T_ZA] : I[T_ZA] + dz - 1]
        za0 = st[I[T_ZA0] : I[T_ZA0] + dz - 1]
        kc = I[O_ZKEEP]
        for k in range(dz - 1):
            za[k] = z[I[kc + k]]
            za0[k] = z0[I[kc + k]]
        _krig(F, I, va, za, a, st)
        _krig(F, I, I[I[O_VA0] + sr], za0, b, st)
        for j in range(p):
            a[j] = a[j] - b[j]
    for j in range(p):
        v = a[j]
        if has_aug:
            v = v * F[am + j]
        fc[j] = fc[j] + v
    if I[KEEP_SEED] == 1 and va >= 0 and I[I[O_KEEP_ROW] + sr] == 1 and psi < 1.0:
        if not seed_done:
            _krig(F, I, vk, xe, seed, st)
        kr = I[O_KEEP] + sr * p
        for j in range(p):
            if I[kr + j] == 1:
                fc[j] = seed[j] + (fc[j] - seed[j]) * psi


@njit(cache=True, nogil=True, error_model="numpy")
def _correct(F, I, st, s, region, xe, ycs, fc, ycorr):  # pragma: no cover - compiled
    """``f_c`` of step Mach ``s`` and ``y_corr = f_c (y_conv + delta) - delta`` (eq. C.4)."""
    p = I[NP]
    dl = I[O_DELTA]
    if I[EXT_FC] == 1:
        fe = I[T_FCEXT] + s * p
        for j in range(p):
            fc[j] = st[fe + j]
    elif I[HAS_CORR] == 0:
        for j in range(p):
            fc[j] = 1.0
            ycorr[j] = ycs[j]
        return
    else:
        _fc_scheme(F, I, st, s, region, xe, fc)
    corrected_into(fc, ycs, F[dl : dl + p], ycorr)


@njit(cache=True, nogil=True, error_model="numpy")
def finish(F, I, st, ist, rows, weights):  # pragma: no cover - compiled
    """Second half of a step: ``f_c``, eq. C.4, the blend and ``Q = Q0 + y_corr`` into ``rows`` (6, p), ``weights`` (S,)."""
    nc, m, p, S = I[NC], I[NM], I[NP], I[NS]
    d = nc + m
    xe = st[I[T_XE] : I[T_XE] + d]
    wts = st[I[T_W] : I[T_W] + S]
    ycs_all = I[T_YCS]
    yls_all = I[T_YLS]
    region = ist[IS_REGION]
    out, yconv, ylin, fc, ycorr, q0 = rows[0], rows[1], rows[2], rows[3], rows[4], rows[5]
    for s in range(S):
        weights[s] = wts[s]
    mi = I[MACH]
    q0x = F[I[O_Q0X] : I[O_Q0X] + I[G_Q0]]
    q0f = F[I[O_Q0F] : I[O_Q0F] + I[G_Q0] * p].reshape((I[G_Q0], p))
    if mi < 0:
        for j in range(p):
            q0[j] = q0f[0, j]
    else:
        interp_row(q0x, q0f, xe[mi], I[EXTRAP] == 1, q0)
    if S == 1 or wts[0] == 1.0 or wts[S - 1] == 1.0:
        s = 0 if (S == 1 or wts[0] == 1.0) else S - 1
        for j in range(p):
            yconv[j] = st[ycs_all + s * p + j]
            ylin[j] = st[yls_all + s * p + j]
        _correct(F, I, st, s, region, xe, yconv, fc, ycorr)
    else:
        fcs = st[I[T_FCS] : I[T_FCS] + p]
        tmp = st[I[T_TMP] : I[T_TMP] + p]
        for j in range(p):
            ycorr[j] = 0.0
            fc[j] = 0.0
            yconv[j] = 0.0
            ylin[j] = 0.0
        for s in range(S):
            ws = wts[s]
            if ws == 0.0:
                continue
            ycs = st[ycs_all + s * p : ycs_all + s * p + p]
            _correct(F, I, st, s, region, xe, ycs, fcs, tmp)
            for j in range(p):
                ycorr[j] = ycorr[j] + ws * tmp[j]
                fc[j] = fc[j] + ws * fcs[j]
                yconv[j] = yconv[j] + ws * ycs[j]
                ylin[j] = ylin[j] + ws * st[yls_all + s * p + j]
    for j in range(p):
        out[j] = q0[j] + ycorr[j]


@njit(cache=True, nogil=True, error_model="numpy")
def advance(F, I, st, ist, x, rows, weights):  # pragma: no cover - compiled
    """One step of a run from the checked input row ``x`` into ``rows`` (6, p) and ``weights`` (S,)."""
    begin(F, I, st, ist, x)
    finish(F, I, st, ist, rows, weights)


@njit(cache=True, nogil=True, error_model="numpy")
def advance_run(F, I, st, ist, X, rows, weights):  # pragma: no cover - compiled
    """``advance`` over the checked rows of ``X`` (N, d): ``rows`` (N, 6, p), ``weights`` (N, S)."""
    for i in range(X.shape[0]):
        begin(F, I, st, ist, X[i])
        finish(F, I, st, ist, rows[i], weights[i])


@njit(cache=True, nogil=True, error_model="numpy")
def _features_run(F, I, st, ist, X, yc, qe, r, qr, v):  # pragma: no cover - compiled
    m, p, S = I[NM], I[NP], I[NS]
    for n in range(X.shape[0]):
        begin(F, I, st, ist, X[n])
        yc[n, :] = st[I[T_YCS] : I[T_YCS] + S * p]
        qe[n, :] = st[I[T_QEFF] : I[T_QEFF] + S * m]
        r[n, :] = st[I[T_R] : I[T_R] + S * m]
        qr[n, :] = st[I[T_LRATE] : I[T_LRATE] + S * m]
        v[n, :] = st[I[T_RATE] : I[T_RATE] + m]


def run_features(rom, scheme_lags, X: np.ndarray):
    """The kernel's online features along one run of checked rows ``X`` (N, d), clamp policy: ``y_conv``
    ``(N, S, p)``, ``q_eff``, ``r``, the rate of ``q_eff`` ``(N, S, m)`` and ``v`` ``(N, m)``.

    ``scheme_lags``: ``(scheme, lag_plus, lag_minus)``. The build trains the unsteady-aware correction on
    exactly what a served run computes.
    """
    scheme, hp, hm = scheme_lags
    packed = pack(rom, conv_plus=rom.step_plus.transpose(1, 2, 0, 3), conv_minus=rom.step_minus.transpose(1, 2, 0, 3),
                  corr=None, external_fc=False, resolved=("lagged", hp, hm, None, ()), extrapolate=False,
                  nearest=False)
    state = KernelState(packed)
    S, m, _, p = rom.step_plus.shape
    N = X.shape[0]
    yc, qe, r, qr, v = (np.empty((N, S * p)), np.empty((N, S * m)), np.empty((N, S * m)), np.empty((N, S * m)),
                        np.empty((N, m)))
    _features_run(packed.F, packed.I, state.st, state.ist, np.ascontiguousarray(X, dtype=np.float64), yc, qe, r, qr, v)
    return (yc.reshape(N, S, p), qe.reshape(N, S, m), r.reshape(N, S, m), qr.reshape(N, S, m), v)
