"""Offline side of the unsteady-aware correction factors (``service/online/unsteady_correction.py``).

``attach_unsteady(rom, cfg)`` gives a built ROM its ``[unsteady]`` scheme:

* ``"steady"``: nothing (the seed's form; the ROM file has no scheme entry);
* ``"lagged"``: the lag functions of the step responses (no extra runs);
* ``"augmented"``: also residual kriging surfaces ``E_s(z)``, ``z = (c, q_eff,
  r, v)``, fitted to ``(y_fom - Q0 + delta) / (y_conv[s] + delta) - K_s(c,
  q_eff[s])`` along ``n_runs`` full-order sinusoidal runs (a Latin hypercube
  over the box, the amplitudes and ``omega``; one-sided modes get ``d (1 -
  cos wt) / 2``, a smooth ramp up and down). Every time step of every run is a
  candidate; ``n_points`` of them are chosen by farthest-point sampling in
  standardised ``z`` per step Mach and Mach region. The features are computed
  with the online classes themselves, so training sees what a run sees.

Steady samples carry no information here: at ``r = v = 0`` the online form
``E(z) - E(z0)`` is zero by construction, so the steady behaviour is the
seed's surface ``K_s`` whatever ``E`` is.
"""

from __future__ import annotations

import time
from dataclasses import replace
from typing import Any

import numpy as np

from ..online.kernel import run_features as kernel_features
from ..online.unsteady_correction import lag_functions
from ..rom.unsteady import EXTRA_INPUTS, SCHEMES, ResidualSet, UnsteadyCorrection
from ..options import Options
from ..progress import Progress
from ..rom.formulas import correction_factor
from ..rom.model import ReducedOrderModel
from ..fit.kriging import ROBUST_HYPER_OPT

__all__ = ["declare_options", "attach_unsteady", "run_features", "farthest_points", "anchored_regions"]


def declare_options(opts: Options) -> None:
    """The ``[unsteady]`` section of the build configuration."""
    opts.declare("scheme", "lagged", values=SCHEMES,
                 desc="Correction-factor scheme stored in the ROM: 'steady' (the seed: f_c at the instantaneous q), "
                 "'lagged' (f_c at lag-consistent effective amplitudes q_eff from each mode's own step response; no "
                 "extra runs) or 'augmented' (lagged plus a residual kriged over q_eff, the lag q - q_eff and the "
                 "modal velocity, sampled along full-order sinusoidal runs). docs/studies/unsteady-correction.md.")
    opts.declare("extra_inputs", ["lag", "rate"], types=list,
                 check=lambda v: len(v) > 0 and len(set(v)) == len(v) and set(v) <= set(EXTRA_INPUTS),
                 check_desc=f"must be distinct names from {list(EXTRA_INPUTS)}",
                 desc="'augmented': per-mode unsteady kriging dimensions among 'lag' (q - q_eff), 'rate' (dq/dt) and "
                 "'lagrate' (dq_eff/dt).")
    opts.declare("omega", [], types=list,
                 check=lambda v: v == [] or (len(v) == 2 and all(isinstance(t, (int, float)) for t in v)
                                             and 0 < v[0] < v[1]),
                 check_desc="must be [] or [lo, hi] with 0 < lo < hi",
                 desc="'augmented': modal frequency range [lo, hi] of the training runs, rad/s (required).")
    opts.declare("n_runs", 48, types=int, check=lambda v: v >= 2, check_desc="must be >= 2",
                 desc="'augmented': full-order sinusoidal training runs (Latin hypercube over box, amplitudes, omega).")
    opts.declare("anchor_runs", 8, types=int, check=lambda v: v >= 0, check_desc="must be >= 0",
                 desc="'augmented': further training runs at each step-response Mach (where the ROM's linear part is "
                 "exact and the residual should vanish), Latin hypercube over amplitudes and omega.")
    opts.declare("anchor_taper", 0.25, types=float, check=lambda v: 0.0 <= v <= 1.0,
                 check_desc="must be in [0, 1]",
                 desc="'augmented': anchored residuals. Where a Mach region has a step Mach as an edge, its residual "
                 "is A + psi B: A fitted on the anchor runs at that Mach only (where the linear part is exact), B on "
                 "what the region's other runs leave, psi rising smoothly from 0 at the step Mach to 1 at this "
                 "fraction of the region's width. 0: one surface over the whole region.")
    opts.declare("n_steps", 500, types=int, check=lambda v: v >= 2, check_desc="must be >= 2",
                 desc="'augmented': steps per training run.")
    opts.declare("n_points", 400, types=int, check=lambda v: v >= 2, check_desc="must be >= 2",
                 desc="'augmented': kriging points per residual surface (farthest-point sampling of the run steps).")
    opts.declare("nugget", 1e-4, types=float, check=lambda v: v > 0, check_desc="must be > 0",
                 desc="'augmented': kriging nugget of the residual surfaces (regularises: the residual is not an "
                 "exact function of z).")
    opts.declare("n_start", 2, types=int, check=lambda v: v > 0, check_desc="must be > 0",
                 desc="'augmented': hyperparameter optimizer starts of the residual fits.")
    opts.declare("poly", "constant", values=("constant", "linear"), desc="'augmented': kriging regression model.")
    opts.declare("seed", 101, types=int, desc="'augmented': seed of the training-run Latin hypercube and fits "
                 "(keep it apart from assessment cases).")
    opts.declare("select", True, types=bool,
                 desc="'augmented': choose per output, on held-out full-order runs (check_runs, check_anchor_runs), "
                 "the scheme with the lowest mean L1 among 'steady', 'lagged' and 'augmented' (ties: the simpler), "
                 "and store it as the ROM's default (a run or session may still ask for any scheme).")
    opts.declare("check_runs", 12, types=int, check=lambda v: v >= 1, check_desc="must be >= 1",
                 desc="'augmented' with select: held-out sinusoidal runs (Latin hypercube, own seed) judging the "
                 "schemes.")
    opts.declare("check_anchor_runs", 3, types=int, check=lambda v: v >= 0, check_desc="must be >= 0",
                 desc="'augmented' with select: further held-out runs at each step-response Mach.")
    opts.declare("sources", ["fom"], types=list, check=lambda v: len(v) > 0 and set(v) <= {"fom", "simplified"},
                 check_desc="must list 'fom' and/or 'simplified'",
                 desc="'augmented': correction sets that get residual surfaces, each from its own model's runs.")


def farthest_points(z: np.ndarray, n: int) -> np.ndarray:
    """Indices of ``n`` rows of ``z`` ``(N, d)`` chosen greedily, each farthest from those chosen (standardised)."""
    N = z.shape[0]
    if n >= N:
        return np.arange(N)
    sd = z.std(axis=0)
    zn = (z - z.mean(axis=0)) / np.where(sd > 0, sd, 1.0)
    first = int(np.argmax(np.einsum("nd,nd->n", zn, zn)))
    idx = [first]
    dmin = np.einsum("nd,nd->n", zn - zn[first], zn - zn[first])
    for _ in range(n - 1):
        j = int(np.argmax(dmin))
        idx.append(j)
        d = zn - zn[j]
        np.minimum(dmin, np.einsum("nd,nd->n", d, d), out=dmin)
    return np.array(idx)


def run_features(rom: ReducedOrderModel, resolved, conditions: np.ndarray, q: np.ndarray):
    """Online features along one run: ``y_conv`` ``(N, S, p)``, ``q_eff``, ``r``, the rate of ``q_eff`` ``(N, S, m)``
    and ``v`` ``(N, m)``, computed by the served step kernel itself (clamp policy).
    """
    X = np.concatenate([np.broadcast_to(np.asarray(conditions, dtype=np.float64).reshape(q.shape[0], -1),
                                        (q.shape[0], len(rom.conditions))), q], axis=1)
    return kernel_features(rom, (resolved[0], resolved[1], resolved[2]), X)


def _training(rom, key, cases, histories, hp, hm, extra, anchor_of, bar=None):
    """Candidate coordinates, residual targets and anchor flags per (step Mach, region).

    ``anchor_of[j]`` is the step Mach index case ``j`` was run at as an anchor
    (or ``None``); an anchor case contributes to every region that has its step
    Mach as an edge, each with that region's seed surface.
    """
    nc = len(rom.conditions)
    cs = rom.corrections[key]
    S = rom.step_machs.size
    R = cs.region_edges.size - 1
    Z = {(s, r): [] for s in range(S) for r in range(R)}
    T = {(s, r): [] for s in range(S) for r in range(R)}
    A = {(s, r): [] for s in range(S) for r in range(R)}
    has_mach = rom.blend_condition is not None
    mi = rom.conditions.index(rom.blend_condition) if has_mach else None
    for j, (case, y) in enumerate(zip(cases, histories)):
        q = case.inputs(rom.dt)
        N = q.shape[0]
        cond = np.tile(np.asarray(case.conditions, dtype=np.float64), (N, 1))
        cond = np.clip(cond, rom.box_lo[:nc], rom.box_hi[:nc])
        yc, qe, lag, lag_rate, v = run_features(rom, ("lagged", hp, hm), cond, q)
        if has_mach:
            mach = cond[:, mi]
            q0 = rom.q0_at(mach)
            regions = {int(cs.region_of(float(mach[0])))}
            if anchor_of[j] is not None:
                regions |= set(anchored_regions(cs.region_edges, float(rom.step_machs[anchor_of[j]])))
        else:
            q0 = np.broadcast_to(rom.q0_values[0], y.shape)
            regions = {0}
        for s in range(S):
            pts = np.concatenate([cond, qe[:, s]], axis=1)
            cols = [pts] + [{"lag": lag[:, s], "rate": v, "lagrate": lag_rate[:, s]}[e] for e in extra]
            z = np.concatenate(cols, axis=1)
            for region in sorted(regions):
                base = cs.surfaces[s][region].predict(pts)
                Z[(s, region)].append(z)
                T[(s, region)].append(correction_factor(y - q0, yc[:, s], rom.delta) - base)
                A[(s, region)].append(np.full(N, anchor_of[j] == s))
        if bar is not None:
            bar.advance()
    return Z, T, A


def anchored_regions(edges: np.ndarray, mach: float) -> list[int]:
    """Regions with ``mach`` as one of their (finite) edges."""
    return [r for r in range(edges.size - 1) if mach in (float(edges[r]), float(edges[r + 1]))
            and np.isfinite(edges[r]) and np.isfinite(edges[r + 1])]


def training_cases(rom: ReducedOrderModel, n_runs: int, anchor_runs: int, omega: tuple[float, float], n_steps: int,
                   seed: int):
    """``n_runs`` Latin-hypercube sinusoid cases over the box and ``omega``, then ``anchor_runs`` at each step Mach
    in the box; and, per case, the index of the step Mach it anchors (``None`` for the others)."""
    from .sampling import sinusoid_cases

    cases = sinusoid_cases(rom, n_runs, omega=omega, n_steps=n_steps, seed=seed)
    anchor_of: list[int | None] = [None] * len(cases)
    if rom.blend_condition is not None and anchor_runs > 0:
        lo, hi = rom.box()[rom.blend_condition]
        for s, ms in enumerate(rom.step_machs):
            if not lo <= ms <= hi:
                continue
            more = sinusoid_cases(rom, anchor_runs, omega=omega, n_steps=n_steps,
                                  amplitude_box={rom.blend_condition: (float(ms), float(ms))}, seed=seed + 1 + s)
            cases += more
            anchor_of += [s] * len(more)
    return cases, anchor_of


def _runs(cfg, settings, rom, cases, progress, label):
    """Full-order histories of ``cases`` through the cached runner (and the build's executor)."""
    from ..campaign.runner import RunSpec, default_cache_dir, run_all

    b = cfg["build"]
    cache = (b["cache_dir"] or default_cache_dir()) if b["cache"] else None
    specs = [RunSpec("sinusoid", conditions=tuple(zip(rom.conditions, c.conditions)), amplitudes=c.amplitudes,
                     omegas=c.omegas, offsets=c.offsets, phases=c.phases, n_steps=c.n_steps) for c in cases]
    executor = b.as_dict().get("executor", "")
    return run_all(settings, specs, workers=b["workers"], cache_dir=cache, progress=progress, label=label,
                   **({"executor": executor} if executor else {}))


def _select_per_output(rom, uc, cfg, opts, progress):
    """Per output, the scheme with the lowest mean L1 (eq. 2.19) on held-out full-order runs; ties: the simpler."""
    from ..rom.metrics import l1_error
    from ..online.evaluator import Simulation

    omega = tuple(map(float, opts["omega"]))
    cases, anchor_of = training_cases(rom, opts["check_runs"], opts["check_anchor_runs"], omega, opts["n_steps"],
                                      opts["seed"] + 7919)  # apart from the training runs' seeds
    truth = _runs(cfg, cfg.fom, rom, cases, progress, "unsteady check runs (fom)")
    cand = replace(rom, unsteady=uc).validate()

    def errors_of(model, scheme, bar):
        out = []
        for c, y in zip(cases, truth):
            q = c.inputs(rom.dt)
            cond = np.tile(np.asarray(c.conditions, dtype=np.float64), (len(q), 1)) if rom.conditions else None
            out.append(l1_error(Simulation(model, fc_scheme=scheme).run(cond, q).outputs, y))
            bar.advance()
        return np.array(out)  # (n_cases, p)

    with Progress(len(cases) * len(SCHEMES), f"unsteady check: ROM runs of {'/'.join(SCHEMES)}",
                  enabled=progress) as bar:
        l1 = {sch: errors_of(cand, sch, bar) for sch in SCHEMES}
    mean = np.array([l1[sch].mean(axis=0) for sch in SCHEMES])  # (3, p)
    choice = tuple(SCHEMES[int(np.argmin(mean[:, k]))] for k in range(mean.shape[1]))  # first minimum: simpler
    record = {"check_runs": len(cases), "output_schemes": list(choice),
              "mean_l1": {sch: [round(float(v), 6) for v in mean[i]] for i, sch in enumerate(SCHEMES)}}
    uc = replace(uc, output_schemes=choice)
    rs = uc.residuals["fom"]
    if rs.anchors is not None:
        # at a step Mach the linear part is exact and the seed's form may already be the best there: per output,
        # keep it at the step Mach (tapered into the region) where its own check runs say so
        with Progress(len(cases), "unsteady check: ROM runs per output", enabled=progress) as bar:
            default = errors_of(replace(rom, unsteady=uc).validate(), None, bar)
        S, R = rs.anchor_mach.shape
        keep = np.zeros((S, R, len(rom.outputs)), dtype=bool)
        at = np.array([-1 if a is None else a for a in anchor_of])
        record["anchor_check"] = {}
        for s_ in range(S):
            rows = at == s_
            if not rows.any() or all(rs.anchors[s_][r] is None for r in range(R)):
                continue
            seed_l1, own_l1 = l1["steady"][rows].mean(axis=0), default[rows].mean(axis=0)
            for r in range(R):
                if rs.anchors[s_][r] is not None:
                    keep[s_, r] = seed_l1 < own_l1
            record["anchor_check"][f"{float(rom.step_machs[s_]):g}"] = {
                "runs": int(rows.sum()), "steady": [round(float(v), 6) for v in seed_l1],
                "default": [round(float(v), 6) for v in own_l1],
                "keep_seed": [o for o, k in zip(rom.outputs, seed_l1 < own_l1) if k]}
        if keep.any():
            uc = replace(uc, residuals={**uc.residuals, "fom": replace(rs, anchor_keep_seed=keep)})
    return uc, record


def attach_unsteady(rom: ReducedOrderModel, cfg, *, progress: bool | None = None) -> ReducedOrderModel:
    """``rom`` with the ``[unsteady]`` scheme of ``cfg`` (training runs through the cached runner for 'augmented')."""
    opts = cfg["unsteady"]
    scheme = opts["scheme"]
    if scheme == "steady":
        return rom
    hp, hm = lag_functions(rom.step_plus, rom.step_minus)
    if scheme == "lagged" and np.all(hp == 1.0) and np.all(hm == 1.0):
        return rom  # no lag past the impulse (e.g. piston theory): 'lagged' is the steady form; the file says so
    residuals: dict[str, ResidualSet] = {}
    prov: dict[str, Any] = {"scheme": scheme}
    extra = tuple(opts["extra_inputs"]) if scheme == "augmented" else ()
    if scheme == "augmented":
        from .builder import _fit_all

        if not opts["omega"]:
            raise ValueError("[unsteady] scheme 'augmented' needs omega = [lo, hi] (rad/s) for its training runs")
        omega = tuple(map(float, opts["omega"]))
        cases, anchor_of = training_cases(rom, opts["n_runs"], opts["anchor_runs"], omega, opts["n_steps"],
                                          opts["seed"])
        taper = float(opts["anchor_taper"])
        mi = rom.conditions.index(rom.blend_condition) if rom.blend_condition is not None else -1
        t0 = time.perf_counter()
        jobs, boxes, anchor_jobs, pending = [], {}, [], {}
        for key in opts["sources"]:
            settings = cfg.fom if key == "fom" else cfg.simplified
            if key not in rom.corrections or settings is None:
                continue
            hist = _runs(cfg, settings, rom, cases, progress, f"unsteady training runs ({key})")
            with Progress(len(cases), f"unsteady training features ({key})", enabled=progress) as bar:
                Z, T, A = _training(rom, key, cases, hist, hp, hm, extra, anchor_of, bar)
            edges = rom.corrections[key].region_edges
            for sr in Z:
                if not Z[sr]:
                    raise ValueError(f"[unsteady] no training run falls in Mach region {sr[1]}; raise n_runs")
                z, t, is_anchor = np.concatenate(Z[sr]), np.concatenate(T[sr]), np.concatenate(A[sr])
                anchored = taper > 0.0 and is_anchor.any() and (~is_anchor).any() \
                    and sr[1] in anchored_regions(edges, float(rom.step_machs[sr[0]]))
                if anchored:
                    za, ta = z[is_anchor], t[is_anchor]
                    ia = farthest_points(np.delete(za, mi, axis=1), opts["n_points"])
                    anchor_jobs.append(((key, *sr), np.delete(za, mi, axis=1)[ia], np.ascontiguousarray(ta[ia].T)))
                    z, t = z[~is_anchor], t[~is_anchor]
                    ib = farthest_points(z, opts["n_points"])
                    pending[(key, *sr)] = (z[ib], t[ib], mi)
                    zs = [za[ia], z[ib]]
                else:
                    idx = farthest_points(z, opts["n_points"])
                    jobs.append(((key, *sr), z[idx], np.ascontiguousarray(t[idx].T)))
                    zs = [z[idx]]
                zc = np.concatenate(zs)
                lo, hi = zc.min(axis=0), zc.max(axis=0)
                d0 = len(rom.conditions) + len(rom.modes)
                lo[d0:], hi[d0:] = np.minimum(lo[d0:], 0.0), np.maximum(hi[d0:], 0.0)
                old = boxes.get(key)
                boxes[key] = (lo, hi) if old is None else (np.minimum(old[0], lo), np.maximum(old[1], hi))
        features_s = time.perf_counter() - t0
        fit_kw = dict(corr="squar_exp", poly=opts["poly"], n_start=opts["n_start"], hyper_opt=ROBUST_HYPER_OPT,
                      nugget=opts["nugget"], seed=opts["seed"])
        t1 = time.perf_counter()
        workers = cfg["build"]["workers"]
        anchors_fit = _fit_all(anchor_jobs, fit_kw, workers, progress=progress,
                               label="unsteady kriging fits (anchors)") if anchor_jobs else {}
        for k, (zb, tb, col) in pending.items():
            # B learns what the anchor surface A (fitted at the step Mach) leaves, in the region's other runs;
            # z is clipped to the box as online
            zc = np.clip(zb, boxes[k[0]][0], boxes[k[0]][1])
            tb = tb - anchors_fit[k].predict(np.delete(zc, col, axis=1))
            jobs.append((k, zb, np.ascontiguousarray(tb.T)))
        fitted = _fit_all(jobs, fit_kw, workers, progress=progress, label="unsteady kriging fits (residuals)")
        S = rom.step_machs.size
        for key in boxes:
            edges = rom.corrections[key].region_edges
            R = edges.size - 1
            kw: dict[str, Any] = {}
            if any((key, s, r) in anchors_fit for s in range(S) for r in range(R)):
                am = np.full((S, R), np.nan)
                aw = np.full((S, R), np.nan)
                for s in range(S):
                    for r in range(R):
                        if (key, s, r) in anchors_fit:
                            am[s, r] = float(rom.step_machs[s])
                            aw[s, r] = float(edges[r + 1] - edges[r])
                kw = dict(anchors=tuple(tuple(anchors_fit.get((key, s, r)) for r in range(R)) for s in range(S)),
                          anchor_mach=am, anchor_width=aw, anchor_taper=taper, mach_index=mi)
            residuals[key] = ResidualSet(
                surfaces=tuple(tuple(fitted[(key, s, r)] for r in range(R)) for s in range(S)),
                z_lo=boxes[key][0].astype(np.float64), z_hi=boxes[key][1].astype(np.float64), **kw)
        if not residuals:
            raise ValueError("[unsteady] scheme 'augmented': none of the sources "
                             f"{opts['sources']} has a correction set and a model to run")
        prov.update(extra_inputs=list(extra), n_runs=len(cases), n_steps=opts["n_steps"],
                    omega=list(opts["omega"]), n_points=opts["n_points"], nugget=opts["nugget"], seed=opts["seed"],
                    anchor_taper=taper,
                    sources=sorted(residuals), feature_seconds=round(features_s, 2),
                    fit_seconds=round(time.perf_counter() - t1, 2))
    uc = UnsteadyCorrection(scheme=scheme, lag_plus=hp, lag_minus=hm, extra_inputs=extra, residuals=residuals)
    if scheme == "augmented" and opts["select"] and "fom" in residuals and cfg.fom is not None:
        uc, prov["selection"] = _select_per_output(rom, uc, cfg, opts, progress)
    from ..rom.file import content_hash

    out = replace(rom, unsteady=uc, provenance={**dict(rom.provenance), "unsteady": prov}).validate()
    return replace(out, content_hash=content_hash(out))
