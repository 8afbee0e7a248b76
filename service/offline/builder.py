"""From a build configuration to a campaign, and from a campaign to a ROM (seed app. A, "ROM Construction").

``run_campaign(cfg)`` plans and runs every full-order run the ROM needs
(steps 3 and 5: step responses, ``Q0`` grid, correction-factor samples) through
the cached, parallel runner. ``build_rom(campaign, ...)`` is pure arithmetic
plus kriging fits (step 6): step-response offsets ``H = Q - Q0(Ms)`` trimmed
to their settled length, ``f_c = (y_nonlin + delta) / (y_lin + delta)`` at
each sample (eq. 2.10) and one kriging surface per output, per step-response
Mach and per Mach region. The simplified model's samples (variant B) are
formed against its own ``Q0`` and its own settled unit responses (cheap steady
runs, :class:`..campaign.campaign.SourceBaseline`) when the campaign has them.
With ``[sampling] adaptive = true`` the sampling points come from
:mod:`.adaptive` (sec. 2.6.1): the step responses and ``Q0`` are run first,
the oracle model picks the points, then the full-order model runs there.
"""

from __future__ import annotations

import hashlib
import json
import math
import platform
from typing import Any, Mapping

import numpy as np

from .. import __version__
from ..campaign.campaign import Campaign, SourceBaseline
from ..campaign.runner import RunSpec, default_cache_dir, run_all
from ..fom import create_model
from ..progress import Progress
from ..rom.file import content_hash
from ..rom.formulas import correction_factor
from ..rom.model import CorrectionSet, ReducedOrderModel, q0_at
from .config import BuildConfig
from ..fit.kriging import ROBUST_HYPER_OPT, fit_surfaces
from .sampling import near_zero_points, sample_points

__all__ = ["run_campaign", "build_rom", "build_from_config", "build_from_campaign", "settled_length", "choose_delta", "q0_at"]


def settled_length(h: np.ndarray, tol: float) -> int:
    """Smallest ``L`` such that every sample from ``L-1`` on is within ``tol`` (relative) of the last one.

    ``h`` has shape ``(N, ...)``; the test runs over all trailing channels at once.
    """
    final = h[-1]
    scale = np.max(np.abs(h), axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    off = np.abs(h - final) > tol * scale
    off = off.reshape(h.shape[0], -1).any(axis=1)
    idx = np.flatnonzero(off)
    return int(min(h.shape[0], (idx[-1] + 2) if idx.size else 1))


def choose_delta(spec, outputs: tuple[str, ...], y_lin: np.ndarray, y_nonlin: np.ndarray) -> np.ndarray:
    """``delta`` per output: given, or 'auto' = 10x the largest |y_lin|, |y_nonlin| seen, to a power of ten (app. C)."""
    p = len(outputs)
    if isinstance(spec, (int, float)):
        return np.full(p, float(spec))
    if isinstance(spec, Mapping):
        missing = [o for o in outputs if o not in spec]
        if missing:
            raise ValueError(f"[rom] delta table lacks output(s) {missing}")
        return np.array([float(spec[o]) for o in outputs])
    if spec != "auto":
        raise ValueError(f"[rom] delta must be a number, a table or 'auto', got {spec!r}")
    big = np.max(np.abs(np.concatenate([y_lin.reshape(-1, p), y_nonlin.reshape(-1, p)])), axis=0, initial=0.0)
    return np.array([10.0 ** math.ceil(math.log10(10 * b)) if b > 0 else 1.0 for b in big])


def _campaign_specs(cfg: BuildConfig, info) -> dict[str, Any]:
    box = cfg.box
    inputs = info.conditions + info.modes
    has_mach = bool(info.conditions)
    machs = [float(v) for v in cfg["step_response"]["machs"]] if has_mach else [0.0]
    model = create_model(cfg.fom)
    n_steps = cfg["step_response"]["n_steps"]
    step_specs = []
    for ms in machs:
        cond = ((info.conditions[0], ms),) if has_mach else ()
        n = n_steps or model.settle_steps(dict(cond))
        for i in range(len(info.modes)):
            for sign in _run_signs(cfg):
                step_specs.append(RunSpec("step", conditions=cond, mode=i, sign=1.0 if sign == "+" else -1.0, n_steps=n))
    if has_mach:
        grid = cfg["q0"]["machs"]
        if grid:
            q0_machs = np.array(sorted({float(v) for v in grid}))
        else:
            lo, hi = box[info.conditions[0]]
            q0_machs = np.linspace(lo, hi, cfg["q0"]["num"])
        q0_machs = np.union1d(q0_machs, machs)  # Q0 exactly at every Ms
    else:
        q0_machs = np.array([0.0])
    zero = tuple(0.0 for _ in info.modes)
    method = cfg["sampling"]["method"]
    ramp = cfg["sampling"]["ramp_steps"]
    q0_specs = [
        RunSpec("steady", conditions=((info.conditions[0], float(M)),) if has_mach else (), q=zero, method=method, ramp_steps=ramp)
        for M in q0_machs
    ]
    lo = np.array([box[n][0] for n in inputs])
    hi = np.array([box[n][1] for n in inputs])
    x = sample_points(
        lo, hi, n_conditions=len(info.conditions), n_lhs=cfg["sampling"]["n_lhs"],
        n_zero=cfg["sampling"]["n_zero"], criterion=cfg["sampling"]["criterion"], seed=cfg["sampling"]["seed"],
    )
    if cfg["sampling"]["n_near_zero"]:  # seed sec. 3.2, fig. 3.4: more points where f_c turns at zero amplitude
        x = np.concatenate([x, near_zero_points(lo, hi, n_conditions=len(info.conditions),
                                                n=cfg["sampling"]["n_near_zero"], fraction=cfg["sampling"]["near_zero"],
                                                seed=cfg["sampling"]["seed"])])
    return {"machs": np.array(machs), "step": step_specs, "q0_machs": q0_machs, "q0": q0_specs, "x": x,
            "samples": _sample_specs(cfg, info, x), "lo": lo, "hi": hi}


def _run_signs(cfg: BuildConfig) -> list[str]:
    """The step signs that are run: all of ``signs``, or '+' alone when ``symmetry = 'mirror'`` gives H-."""
    signs = list(cfg["step_response"]["signs"])
    return ["+"] if cfg["step_response"]["symmetry"] == "mirror" and signs == ["+", "-"] else signs


def mirror_signs(outputs: tuple[str, ...], even: list[str]) -> np.ndarray:
    """``S`` of the mirror (seed sec. 4.2): +1 for the outputs in ``even`` (drag), -1 for the others."""
    unknown = [o for o in even if o not in outputs]
    if unknown:
        raise ValueError(f"[step_response] mirror_even names unknown output(s) {unknown}; outputs are {list(outputs)}")
    return np.array([1.0 if o in even else -1.0 for o in outputs])


def _with_mirrored_steps(cfg: BuildConfig, plan: dict[str, Any], steps: list[np.ndarray], q0: np.ndarray,
                         outputs: tuple[str, ...], has_mach: bool) -> list[np.ndarray]:
    """The step runs in the order of every (Ms, mode, sign): the '-' ones mirrored from '+' when symmetry is on,
    ``Q0(Ms) + S (Q+ - Q0(Ms))`` (the mirror of the offset, so a Q0 with round-off in its odd outputs stays)."""
    if _run_signs(cfg) == list(cfg["step_response"]["signs"]):
        return list(steps)
    S = mirror_signs(outputs, cfg["step_response"]["mirror_even"])
    q0_ms = q0_at(plan["q0_machs"], q0, plan["machs"]) if has_mach else q0[[0] * plan["machs"].size]
    m = len(steps) // plan["machs"].size
    out = []
    for k, h in enumerate(steps):
        base = q0_ms[k // m]
        out += [h, base + S * (h - base)]
    return out


def _mirrored_samples(cfg: BuildConfig, plan: dict[str, Any], x: np.ndarray, y: np.ndarray, q0: np.ndarray,
                      outputs: tuple[str, ...], nc: int) -> tuple[np.ndarray, np.ndarray]:
    """Every sampling point ``(M, d)`` also at ``(M, -d)``, outputs ``Q0(M) + S (Q(M, d) - Q0(M))`` (no run);
    zero-amplitude points are their own mirror and are not repeated."""
    if cfg["step_response"]["symmetry"] != "mirror":
        return x, y
    S = mirror_signs(outputs, cfg["step_response"]["mirror_even"])
    live = np.any(x[:, nc:] != 0.0, axis=1)
    xm = x[live].copy()
    xm[:, nc:] *= -1.0
    base = q0_at(plan["q0_machs"], q0, x[live, 0]) if nc else q0[[0] * int(live.sum())]
    return np.concatenate([x, xm]), np.concatenate([y, base + S * (y[live] - base)])


def _sample_specs(cfg: BuildConfig, info, x: np.ndarray) -> list[RunSpec]:
    """Steady (held-deformation) runs at the sampling points ``x`` (rows: conditions..., modes...)."""
    nc = len(info.conditions)
    method, ramp = cfg["sampling"]["method"], cfg["sampling"]["ramp_steps"]
    return [
        RunSpec("steady", conditions=tuple(zip(info.conditions, map(float, row[:nc]))), q=tuple(map(float, row[nc:])),
                method=method, ramp_steps=ramp)
        for row in x
    ]


def _baseline_specs(cfg: BuildConfig, info, plan: dict[str, Any]) -> tuple[np.ndarray, list[RunSpec], list[RunSpec]]:
    """A model's own baseline runs (:class:`..campaign.campaign.SourceBaseline`): ``Q0`` on the ``Q0`` grid plus
    every sampling point's Mach (so ``y_nonlin = y(M, d) - Q0(M)`` there is exact, not interpolated), and one unit
    of each mode (each step sign) held at each step-response Mach."""
    m = len(info.modes)
    method, ramp = cfg["sampling"]["method"], cfg["sampling"]["ramp_steps"]
    cond = (lambda M: ((info.conditions[0], float(M)),)) if info.conditions else (lambda M: ())
    machs = np.union1d(plan["q0_machs"], plan["x"][:, 0]) if info.conditions else plan["q0_machs"]
    q0 = [RunSpec("steady", conditions=cond(M), q=(0.0,) * m, method=method, ramp_steps=ramp) for M in machs]
    units = [
        RunSpec("steady", conditions=cond(ms), q=tuple((1.0 if sg == "+" else -1.0) if k == i else 0.0 for k in range(m)),
                method=method, ramp_steps=ramp)
        for ms in plan["machs"] for i in range(m) for sg in cfg["step_response"]["signs"]
    ]
    return machs, q0, units


def _own_baseline(cfg: BuildConfig, info, plan: dict[str, Any], machs: np.ndarray, q0: list[np.ndarray],
                  units: list[np.ndarray]) -> SourceBaseline:
    """The :class:`SourceBaseline` of a model from its runs of :func:`_baseline_specs`."""
    signs = cfg["step_response"]["signs"]
    u = np.array(units).reshape(plan["machs"].size, len(info.modes), len(signs), len(info.outputs))
    return SourceBaseline(q0_machs=np.asarray(machs, dtype=np.float64), q0_values=np.array(q0),
                          unit_plus=np.ascontiguousarray(u[:, :, 0]),
                          unit_minus=np.ascontiguousarray(u[:, :, 1]) if len(signs) > 1 else None)


def _adaptive_points(cfg: BuildConfig, info, plan: dict[str, Any], steps: list[np.ndarray], q0: np.ndarray,
                     kw: dict[str, Any]):
    """The adaptive sampling loop (sec. 2.6.1) on the oracle model, from the plan's initial points."""
    from .adaptive import adaptive_sample, fc_targets

    smp = cfg["sampling"]
    oracle_settings = cfg.simplified if smp["oracle"] == "simplified" else cfg.fom
    has_mach = bool(info.conditions)
    S, m = plan["machs"].size, len(info.modes)
    signs = cfg["step_response"]["signs"]
    steps = _with_mirrored_steps(cfg, plan, steps, q0, info.outputs, has_mach)
    final = np.array([h[-1] for h in steps]).reshape(S, m, len(signs), -1)
    q0_ms = q0_at(plan["q0_machs"], q0, plan["machs"]) if has_mach else q0[[0] * S]
    settled_p = final[:, :, 0] - q0_ms[:, None, :]
    settled_m = final[:, :, 1] - q0_ms[:, None, :] if len(signs) > 1 else -settled_p

    def oracle(x: np.ndarray) -> np.ndarray:
        return np.array(run_all(oracle_settings, _sample_specs(cfg, info, x), label="oracle runs",
                                **{**kw, "progress": False}))

    x0 = plan["x"]
    y0 = np.array(run_all(oracle_settings, plan["samples"], label="oracle runs (initial)", **kw))
    nc = len(info.conditions)
    y_nl = y0 - (q0_at(plan["q0_machs"], q0, x0[:, 0]) if has_mach else q0[[0] * len(x0)])
    qq = x0[:, nc:]
    y_lin = (np.einsum("ni,sip->snp", np.maximum(qq, 0.0), settled_p)
             + np.einsum("ni,sip->snp", np.maximum(-qq, 0.0), settled_m))
    delta = choose_delta(cfg["rom"]["delta"], info.outputs, y_lin, y_nl)
    names = list(smp["adaptive_outputs"]) or list(info.outputs)
    cols = [info.outputs.index(o) for o in names]
    targets = fc_targets(n_conditions=nc, q0_machs=plan["q0_machs"], q0_values=q0, settled_plus=settled_p,
                         settled_minus=settled_m, delta=delta, outputs=cols)
    edges = None
    if has_mach:
        lo_m, hi_m = plan["lo"][0], plan["hi"][0]
        inner = sorted(float(e) for e in cfg["kriging"]["region_edges"] if lo_m < float(e) < hi_m)
        edges = np.array([lo_m, *inner, hi_m])
    return adaptive_sample(
        oracle, plan["lo"], plan["hi"], x0, targets=targets, y0=y0, region_edges=edges, tol=smp["tol"],
        budget=smp["budget"], candidates=smp["candidates"], local_starts=smp["local_starts"],
        refit_every=smp["refit_every"], kriging=cfg["kriging"].as_dict(), seed=smp["seed"], names=names,
        keep_surfaces=False, progress=kw.get("progress"),
    )


def run_campaign(cfg: BuildConfig, *, progress: bool | None = None, sources: tuple[str, ...] = ("fom",)) -> Campaign:
    """Every full-order run the ROM needs, from the cache where present."""
    model = create_model(cfg.fom)
    info = model.info
    plan = _campaign_specs(cfg, info)
    b = cfg["build"]
    cache = None
    if b["cache"]:
        cache = b["cache_dir"] or default_cache_dir()
    kw = dict(workers=b["workers"], cache_dir=cache, progress=progress, executor=b["executor"])
    specs = plan["step"] + plan["q0"]
    adaptive = None
    if cfg["sampling"]["adaptive"]:
        # step responses and Q0 first: the oracle's f_c needs them (fig. 2.9); then the loop picks the points
        head = run_all(cfg.fom, specs, label="full-order runs (steps, Q0)", **kw)
        adaptive = _adaptive_points(
            cfg, info, plan, head[: len(plan["step"])], np.array(head[len(plan["step"]) :]), kw)
        plan["x"] = adaptive.x
        plan["samples"] = _sample_specs(cfg, info, adaptive.x)
    res = run_all(cfg.fom, specs + plan["samples"], label="full-order runs", **kw)
    q0 = np.array(res[len(plan["step"]) : len(specs)])
    steps = _with_mirrored_steps(cfg, plan, res[: len(plan["step"])], q0, info.outputs, bool(info.conditions))
    y_fom = np.array(res[len(specs) :])
    x_fom, y_fom = _mirrored_samples(cfg, plan, plan["x"], y_fom, q0, info.outputs, len(info.conditions))
    S, m, p = plan["machs"].size, len(info.modes), len(info.outputs)
    signs = cfg["step_response"]["signs"]
    N = max(h.shape[0] for h in steps)
    stacks = {sg: np.empty((S, m, N, p)) for sg in signs}
    k = 0
    for s in range(S):
        for i in range(m):
            for sg in signs:
                h = steps[k]
                stacks[sg][s, i, : h.shape[0]] = h
                stacks[sg][s, i, h.shape[0] :] = h[-1]
                k += 1
    samples = {"fom": (x_fom, y_fom)}
    baselines = {}
    if "simplified" in sources and cfg.simplified is not None:  # cached already when it was the oracle
        # B's f_c comes from the simplified model's own deviation: its samples plus its own Q0 and unit responses
        base_machs, base_q0, base_units = _baseline_specs(cfg, info, plan)
        n, G = len(plan["samples"]), len(base_q0)
        res_s = run_all(cfg.simplified, plan["samples"] + base_q0 + base_units, label="simplified-model runs", **kw)
        q0_s = np.array(res_s[n : n + G])  # the simplified model mirrors about its own Q0 (on its grid)
        samples["simplified"] = _mirrored_samples(cfg, {**plan, "q0_machs": base_machs}, plan["x"],
                                                  np.array(res_s[:n]), q0_s, info.outputs, len(info.conditions))
        baselines["simplified"] = _own_baseline(cfg, info, plan, base_machs, res_s[n : n + G], res_s[n + G :])
    return Campaign(
        name=cfg["rom"]["name"],
        conditions=info.conditions,
        modes=info.modes,
        outputs=info.outputs,
        dt=info.dt,
        box_lo=plan["lo"],
        box_hi=plan["hi"],
        step_machs=plan["machs"],
        step_plus=stacks["+"],
        step_minus=stacks.get("-"),
        q0_machs=plan["q0_machs"],
        q0_values=q0,
        samples=samples,
        baselines=baselines,
        provenance={"fom": model.provenance(), "fom_description": info.name,
                    "simplified": create_model(cfg.simplified).provenance() if cfg.simplified else None,
                    **({"adaptive": adaptive.summary()} if adaptive is not None else {}),
                    **({"symmetry": {"kind": "mirror", "mirror_even": list(cfg["step_response"]["mirror_even"]),
                                     "runs_saved": int(len(steps) - len(plan["step"]) + len(x_fom) - len(plan["x"]))}}
                       if cfg["step_response"]["symmetry"] == "mirror" else {})},
    ).validate()


def build_rom(
    campaign: Campaign,
    *,
    delta: Any = "auto",
    kriging: Mapping[str, Any] | None = None,
    settle_tol: float = 1e-10,
    seed: int = 1,
    workers: int = 1,
    name: str | None = None,
    provenance: Mapping[str, Any] | None = None,
    progress: bool | None = None,
) -> ReducedOrderModel:
    """The ROM of ``campaign``: trimmed step-response offsets, ``Q0`` table, ``delta`` and ``f_c`` surfaces."""
    campaign.validate()
    kr = dict(corr="squar_exp", poly="constant", n_start=5, hyper_opt=ROBUST_HYPER_OPT, nugget=1e-10, region_edges=[])
    kr.update(kriging or {})
    S, m = campaign.step_machs.size, len(campaign.modes)
    has_mach = bool(campaign.conditions)
    q0_ms = q0_at(campaign.q0_machs, campaign.q0_values, campaign.step_machs) if has_mach else campaign.q0_values[[0] * S]
    plus = campaign.step_plus - q0_ms[:, None, None, :]
    minus = (campaign.step_minus - q0_ms[:, None, None, :]) if campaign.step_minus is not None else -plus
    L = max(settled_length(np.moveaxis(plus, 2, 0), settle_tol), settled_length(np.moveaxis(minus, 2, 0), settle_tol))
    L = max(L, 1)
    plus = np.ascontiguousarray(plus[:, :, :L])
    minus = np.ascontiguousarray(minus[:, :, :L])

    nc = len(campaign.conditions)
    corrections: dict[str, CorrectionSet] = {}
    settled_p, settled_m = plus[:, :, -1], minus[:, :, -1]  # (S, m, p)
    fits = {}
    for source, (x, y) in sorted(campaign.samples.items()):
        q = x[:, nc:]
        # a source with its own baseline (B) gives its own deviation; else the campaign's (full-order) Q0 and H[inf]
        base = campaign.baselines.get(source)
        q0m, q0v = (campaign.q0_machs, campaign.q0_values) if base is None else (base.q0_machs, base.q0_values)
        sp, sm = (settled_p, settled_m) if base is None else base.settled(campaign.step_machs, has_mach)
        y0 = q0_at(q0m, q0v, x[:, 0]) if has_mach else q0v[[0] * len(x)]
        y_nonlin = y - y0  # (n, p)
        qp, qm = np.maximum(q, 0.0), np.maximum(-q, 0.0)
        y_lin = np.einsum("ni,sip->snp", qp, sp) + np.einsum("ni,sip->snp", qm, sm)  # (S, n, p)
        fits[source] = (x, y_nonlin, y_lin)
    all_lin = np.concatenate([f[2].reshape(-1, len(campaign.outputs)) for f in fits.values()]) if fits else np.zeros((0, len(campaign.outputs)))
    all_nl = np.concatenate([f[1] for f in fits.values()]) if fits else np.zeros((0, len(campaign.outputs)))
    delta_arr = choose_delta(delta, campaign.outputs, all_lin, all_nl)
    if has_mach:
        lo_m, hi_m = campaign.box_lo[0], campaign.box_hi[0]
        inner = sorted(float(e) for e in kr["region_edges"] if lo_m < float(e) < hi_m)
        edges = np.array([lo_m, *inner, hi_m]) if hi_m > lo_m else np.array([lo_m, lo_m + 1.0])
    else:
        edges = np.array([-np.inf, np.inf])
    jobs = []  # one kriging fit per (source, step Mach, region), independent and seeded
    for source, (x, y_nonlin, y_lin) in fits.items():
        for s in range(S):
            fc = correction_factor(y_nonlin, y_lin[s], delta_arr)  # (n, p), eq. 2.10
            for r in range(edges.size - 1):
                if has_mach and edges.size > 2:
                    sel = (x[:, 0] >= edges[r]) & (x[:, 0] <= edges[r + 1])
                else:
                    sel = np.ones(len(x), dtype=bool)
                if sel.sum() < 2:
                    raise ValueError(f"Mach region [{edges[r]}, {edges[r + 1]}] has {int(sel.sum())} samples; need at least 2")
                jobs.append(((source, s, r), x[sel], np.ascontiguousarray(fc[sel].T)))
    fit_kw = dict(corr=kr["corr"], poly=kr["poly"], n_start=kr["n_start"], hyper_opt=kr["hyper_opt"],
                  nugget=kr["nugget"], seed=seed)
    fitted = _fit_all(jobs, fit_kw, workers, progress=progress, label="kriging fits (f_c surfaces)")
    for source in fits:
        surfaces = tuple(
            tuple(fitted[(source, s, r)] for r in range(edges.size - 1)) for s in range(S)
        )
        corrections[source] = CorrectionSet(region_edges=edges.astype(np.float64), surfaces=surfaces, source=source)

    prov = {
        "aerorom_version": __version__,
        "python": platform.python_version(),
        "numpy": np.__version__,
        "machine": machine_provenance(),
        "campaign": campaign.provenance,
        "sample_counts": {k: int(len(v[0])) for k, v in campaign.samples.items()},
        **({"sample_baselines": {k: ("own" if k in campaign.baselines else "campaign") for k in campaign.samples}}
           if campaign.baselines else {}),
        "memory_length": int(L),
        "kriging": {k: v for k, v in kr.items()},
        "seed": seed,
    }
    prov.update(provenance or {})
    rom = ReducedOrderModel(
        name=name or campaign.name,
        conditions=campaign.conditions,
        modes=campaign.modes,
        outputs=campaign.outputs,
        dt=float(campaign.dt),
        box_lo=campaign.box_lo.astype(np.float64),
        box_hi=campaign.box_hi.astype(np.float64),
        step_machs=campaign.step_machs.astype(np.float64),
        step_plus=plus,
        step_minus=minus,
        q0_machs=campaign.q0_machs.astype(np.float64),
        q0_values=np.ascontiguousarray(campaign.q0_values, dtype=np.float64),
        delta=delta_arr.astype(np.float64),
        corrections=corrections,
        provenance=prov,
    ).validate()
    return _with_hash(rom)


SPLIT_SIGN_REFUSAL = (
    "[sampling] split_sign = true: separate positive/negative f_c surfaces (seed sec. 3.2, fig. 3.4) cannot be "
    "served yet. The compiled step kernel (online/kernel.py) picks a surface by step Mach and Mach region only "
    "(surface index s * R + region, the region from the step's Mach); a sign split needs a second lookup key, "
    "the sign of the single mode's input at the step (u[n] >= 0: the positive surface, else the negative one), "
    "in the packed ROM (a sign-region count and table beside the Mach regions), in the ROM file (the surfaces "
    "per step Mach, Mach region and sign) and in the kernel's region choice. offline.builder.sign_split_surfaces "
    "fits the two halves for study; set split_sign = false to build.")


def sign_split_surfaces(x: np.ndarray, fc: np.ndarray, *, nc: int, **fit_kw):
    """The two f_c surfaces of a single-mode ROM (seed sec. 3.2, fig. 3.4): one on the points with
    ``d >= 0``, one on ``d <= 0`` (the zero-amplitude points belong to both). ``x`` (n, nc + 1), ``fc`` (n, p).
    Returns ``(positive, negative)`` :class:`..rom.surfaces.KrigingSurfaces`."""
    x = np.asarray(x, dtype=np.float64)
    if x.shape[1] != nc + 1:
        raise ValueError(f"split_sign is for single-mode ROMs: the points have {x.shape[1] - nc} modes")
    d = x[:, nc]
    out = []
    for sel in (d >= 0.0, d <= 0.0):
        if sel.sum() < 2:
            raise ValueError(f"split_sign: {int(sel.sum())} sampling point(s) on one side of zero; need at least 2")
        out.append(fit_surfaces(x[sel], np.ascontiguousarray(np.asarray(fc)[sel].T), **fit_kw))
    return tuple(out)


def predict_sign_split(surfaces, x: np.ndarray, *, nc: int) -> np.ndarray:
    """``f_c`` (B, p) off :func:`sign_split_surfaces`: the positive surface where ``d >= 0``, else the negative."""
    x = np.asarray(x, dtype=np.float64)
    pos, neg = surfaces
    return np.where((x[:, nc] >= 0.0)[:, None], pos.predict(x), neg.predict(x))


def _refuse_split_sign(cfg: BuildConfig) -> None:
    if cfg["sampling"]["split_sign"]:
        from .config import ConfigError

        raise ConfigError(SPLIT_SIGN_REFUSAL)


def machine_provenance() -> dict[str, Any]:
    """What a build's last bits depend on: the CPU and the BLAS library and kernel it picked.

    Builds repeat bit for bit on one machine; across machines the kriging optimum is the same
    and outputs agree within rounding (docs/decisions.md, "Hyperparameter optimizer").
    """
    from threadpoolctl import threadpool_info

    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="ascii", errors="replace") as f:
            cpu = next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), "")
    except OSError:
        pass
    blas = sorted({f"{i.get('internal_api')} {i.get('version')} {i.get('architecture')}"
                   for i in threadpool_info() if i.get("user_api") == "blas"})
    return {"arch": platform.machine(), "cpu": cpu or platform.processor(), "blas": blas}


def _fit_one(job: tuple) -> tuple:
    key, x, y, kw = job
    return key, fit_surfaces(x, y, **kw)


def _fit_all(jobs: list, kw: dict, workers: int, *, progress: bool | None = None, label: str = "kriging fits") -> dict:
    """Kriging fits of every job, in a process pool when ``workers > 1`` (each fit is seeded: same bits).

    The progress bar advances as each fit completes; the result keeps the jobs' order whatever the
    order of completion.
    """
    args = [(key, x, y, kw) for key, x, y in jobs]
    with Progress(len(args), label, enabled=progress) as bar:
        if workers <= 1 or len(args) <= 1:
            out = {}
            for a in args:
                key, value = _fit_one(a)
                out[key] = value
                bar.advance()
            return out
        from concurrent.futures import ProcessPoolExecutor, as_completed

        done: dict = {}
        with ProcessPoolExecutor(max_workers=min(workers, len(args))) as pool:
            futures = [pool.submit(_fit_one, a) for a in args]
            for fut in as_completed(futures):
                key, value = fut.result()
                done[key] = value
                bar.advance()
        return {a[0]: done[a[0]] for a in args}


def _with_hash(rom: ReducedOrderModel) -> ReducedOrderModel:
    from dataclasses import replace

    return replace(rom, content_hash=content_hash(rom))


def build_from_config(cfg: BuildConfig, *, progress: bool | None = None) -> tuple[ReducedOrderModel, Campaign]:
    """Run (or fetch from the cache) the campaign of ``cfg`` and build its ROM."""
    _refuse_split_sign(cfg)  # before any full-order run
    campaign = run_campaign(cfg, progress=progress, sources=("fom", "simplified"))
    cfg_hash = hashlib.sha256(json.dumps(cfg.as_dict(), sort_keys=True, default=str).encode()).hexdigest()
    rom = build_rom(
        campaign,
        delta=cfg["rom"]["delta"],
        kriging=cfg["kriging"].as_dict(),
        settle_tol=cfg["step_response"]["settle_tol"],
        seed=cfg["sampling"]["seed"],
        workers=cfg["build"]["workers"],
        name=cfg["rom"]["name"],
        provenance={"config": cfg.as_dict(), "config_sha256": cfg_hash, "config_source": cfg.source},
        progress=progress,
    )
    from .unsteady import attach_unsteady

    return attach_unsteady(rom, cfg, progress=progress), campaign


def build_from_campaign(cfg: BuildConfig, campaign: Campaign, source: str, *,
                        progress: bool | None = None) -> ReducedOrderModel:
    """The ROM of ``cfg`` from a campaign read from files (``aerorom build --campaign-in``), ``source`` its folder.

    The same ``[rom]``, ``[kriging]`` and ``[unsteady]`` settings as :func:`build_from_config`;
    the config's ``[fom]`` is recorded as provenance only.
    """
    _refuse_split_sign(cfg)
    rom = build_rom(
        campaign, delta=cfg["rom"]["delta"], kriging=cfg["kriging"].as_dict(),
        settle_tol=cfg["step_response"]["settle_tol"], seed=cfg["sampling"]["seed"], name=cfg["rom"]["name"],
        workers=cfg["build"]["workers"], provenance={"config": cfg.as_dict(), "campaign_source": str(source)},
        progress=progress,
    )
    from .unsteady import attach_unsteady

    return attach_unsteady(rom, cfg, progress=progress)
