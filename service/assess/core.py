"""Running an assessment: a ROM, its truth model, test cases, and the errors of each variant (seed sec. 2.6.2).

Two kinds of run:

* ``lhs`` (the seed's a-priori estimate, sec. 2.6.2, table 3.3): a Latin
  hypercube of sinusoidal cases over the conditions, the modal amplitudes (the
  ROM's box) and the frequencies; mean and standard deviation of L1 and Linf
  (eqs. 2.19-2.20) per output and variant, plus, optionally, the error of ROMs
  built from fewer of the campaign's sampling points (fig. 5.4);
* ``amplitude`` / ``frequency`` sweeps (the single-mode tests of tables
  3.1-3.2): one mode driven at one Mach, one parameter varied.

The truth is the full-order model (``against="fom"``) or the simplified model
(``"simplified"``, sec. 2.6.2 when the full-order model is too dear). Truth
runs go through the cached, parallel runner.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from ..offline.config import BuildConfig, load_config
from ..campaign.campaign import Campaign
from ..campaign.runner import default_cache_dir
from ..fom import create_model
from ..progress import Progress
from ..rom.model import ReducedOrderModel
from .validation import Comparison, SinusoidCase, compare, errors, make_case, simulate_cases, sinusoid_cases

__all__ = ["Target", "Sweep", "Assessment", "AssessError", "load_target", "assess", "check_arguments", "VARIANT_TEXT",
           "SEED_CH3_NAME", "reduced_frequency", "default_omega"]

VARIANT_TEXT = {
    "A": "f_c from the simplified model at every step (no kriging)",
    "B": "f_c from kriging of simplified-model samples",
    "C": "f_c from kriging of full-order samples",
    "D": "linear: y_conv alone, no correction",
}
#: our names (method.md, seed table 4.5) against the seed's chapter-3 names (table 3.4)
SEED_CH3_NAME = {"A": "-", "B": "ROM B (piston/kriging)", "C": "ROM A (CFD/kriging)", "D": "ROM C (linear)"}


class AssessError(ValueError):
    """An assessment that cannot be run as asked; the message says what is missing."""


@dataclass
class Target:
    """What is assessed: the ROM, and where known its build config and campaign."""

    rom: ReducedOrderModel
    cfg: BuildConfig | None
    campaign: Campaign | None
    source: str

    @property
    def fom_settings(self) -> dict[str, Any]:
        if self.cfg is not None:
            return dict(self.cfg.fom)
        prov = (self.rom.provenance.get("campaign") or {}).get("fom") or {}
        if "settings" not in prov:
            raise AssessError(f"{self.source}: the ROM records no full-order model settings; assess its config instead")
        return dict(prov["settings"])

    @property
    def simplified_settings(self) -> dict[str, Any] | None:
        if self.cfg is not None:
            return dict(self.cfg.simplified) if self.cfg.simplified is not None else None
        prov = (self.rom.provenance.get("campaign") or {}).get("simplified")
        return dict(prov["settings"]) if prov else None

    def ensure_campaign(self, progress: bool | None = None) -> Campaign | None:
        """The campaign (re-run from the cache through the build config when the target was a ROM file)."""
        if self.campaign is None and self.cfg is not None:
            from ..offline.builder import run_campaign

            self.campaign = run_campaign(self.cfg, progress=progress, sources=("fom", "simplified"))
        return self.campaign


def load_target(path: str | Path, overrides: Sequence[str] = (), *, progress: bool | None = None) -> Target:
    """A build config (``.toml``: the ROM is built, its full-order runs cached) or a ROM file (``.arom``)."""
    p = Path(path)
    if p.suffix == ".toml":
        from ..offline.builder import build_from_config

        cfg = load_config(p, overrides)
        rom, campaign = build_from_config(cfg, progress=progress)
        return Target(rom, cfg, campaign, str(p))
    if overrides:
        raise AssessError("--set applies to a build config; pass the .toml instead of the ROM file")
    from ..rom.file import load_rom

    rom = load_rom(p)
    raw = rom.provenance.get("config")
    cfg = None
    if isinstance(raw, Mapping):
        try:
            cfg = load_config(raw)
        except ValueError:
            cfg = None
    return Target(rom, cfg, None, str(p))


def default_omega(n_steps: int, dt: float) -> tuple[float, float]:
    """0.8 to 8 cycles per run: for 2500 steps of 2e-5 s, 100-1005 rad/s (table 3.3's 100-1000)."""
    T = n_steps * dt
    return (2 * np.pi * 0.8 / T, 2 * np.pi * 8.0 / T)


def reduced_frequency(settings: Mapping[str, Any], mach: float, omega: float) -> float | None:
    """``k = b omega / U`` (eq. 3.1, ``b`` the half-chord) for models with a chord and a freestream; else None."""
    model = create_model(dict(settings))
    chord = model.options["chord"] if "chord" in model.options else None
    a_inf = getattr(model, "a_inf", None)
    if chord is None or a_inf is None:
        return None
    return float(0.5 * chord * omega / (mach * a_inf))


@dataclass
class Sweep:
    """A single-mode sweep (the tests of tables 3.1-3.2): one mode driven at one Mach, one parameter varied.

    ``kind`` ``"amplitude"`` varies the modal amplitude over ``values`` at
    the frequency ``omega`` (rad/s); ``"frequency"`` varies the frequency over
    ``values`` at ``amplitude``. ``mode`` defaults to the first mode with a
    non-empty box, ``mach`` to the ROM's last step-response Mach. The
    ``aerorom assess`` flags: ``--sweep``, ``--values``, ``--mode``,
    ``--mach``, ``--omega W``, ``--amplitude``.
    """

    kind: str
    values: Sequence[float]
    mode: str | None = None
    mach: float | None = None
    omega: float | None = None
    amplitude: float | None = None


@dataclass
class Assessment:
    target: Target
    kind: str  # "lhs", "amplitude" or "frequency"
    against: str  # "fom" or "simplified"
    truth_settings: dict[str, Any]
    variants: list[str]
    skipped: dict[str, str]
    comparison: Comparison
    n_steps: int
    seed: int
    omega: tuple[float, float] | None = None  # lhs frequency range
    a_baseline: str = "model"
    sweep: dict[str, Any] | None = None  # parameter, values, mode, mach, omega / amplitude, k
    convergence: dict[str, Any] | None = None  # variant -> {"n_points": [...], "l1_mean": [[p]...], ...}
    seconds: dict[str, float] = field(default_factory=dict)

    @property
    def rom(self) -> ReducedOrderModel:
        return self.target.rom

    @property
    def cases(self) -> list[SinusoidCase]:
        return self.comparison.cases

    def stats(self) -> dict[str, dict[str, dict[str, float]]]:
        """variant -> output -> mean and std of L1 and Linf over the cases, in percent."""
        out = {}
        for v in self.variants:
            l1, linf = self.comparison.l1[v], self.comparison.linf[v]
            out[v] = {
                o: {"l1_mean": float(np.nanmean(l1[:, k])), "l1_std": float(np.nanstd(l1[:, k])),
                    "linf_mean": float(np.nanmean(linf[:, k])), "linf_std": float(np.nanstd(linf[:, k]))}
                for k, o in enumerate(self.rom.outputs)
            }
        return out

    def reference_variant(self) -> str:
        """The variant worst and median cases are picked by: C, else the first corrected one."""
        for v in ("C", "B", "A"):
            if v in self.variants:
                return v
        return self.variants[0]


def available_variants(rom: ReducedOrderModel, simplified: Mapping[str, Any] | None) -> dict[str, str | None]:
    """variant -> None if it can run, else why not."""
    return {
        "A": None if simplified is not None else "the config has no [simplified] model",
        "B": None if "simplified" in rom.corrections else "the ROM has no simplified-model correction set",
        "C": None if "fom" in rom.corrections else "the ROM has no full-order correction set",
        "D": None,
    }


def _choose_variants(avail: Mapping[str, str | None], variants: Sequence[str] | None) -> tuple[list[str], dict[str, str]]:
    """The variants to run and, when none were named, those left out and why (see :func:`assess`)."""
    if variants is None:
        return [v for v in "ABCD" if avail[v] is None], {v: why for v, why in avail.items() if why is not None}
    chosen: list[str] = []
    for v in variants:
        v = {"corrected": "C", "linear": "D"}.get(v, v)
        if v not in avail:
            raise AssessError(f"unknown variant {v!r}; variants are A, B, C, D")
        if avail[v] is not None:
            raise AssessError(f"variant {v} cannot run: {avail[v]}")
        if v not in chosen:
            chosen.append(v)
    return chosen, {}


def _default_cache_dir(target: Target) -> str | None:
    """The truth runs' cache: the config's (None when it turns the cache off), else the default one."""
    if target.cfg is not None and not target.cfg["build"]["cache"]:
        return None
    return (target.cfg["build"]["cache_dir"] if target.cfg is not None else "") or default_cache_dir()


def _sweep_cases(rom: ReducedOrderModel, sweep: Sweep, n_steps: int):
    """The sinusoid cases of ``sweep`` and the record of it (``Assessment.sweep``, without ``k``)."""
    kind, values, mode, mach = sweep.kind, sweep.values, sweep.mode, sweep.mach
    omega, amplitude = sweep.omega, sweep.amplitude
    live = [n for n, (lo, hi) in zip(rom.modes, zip(rom.box_lo[len(rom.conditions):], rom.box_hi[len(rom.conditions):]))
            if hi > lo]
    mode = mode or (live[0] if live else rom.modes[0])
    if mode not in rom.modes:
        raise AssessError(f"--mode {mode!r} is not a mode of the ROM ({', '.join(rom.modes)})")
    i = rom.modes.index(mode)
    cond: tuple[float, ...] = ()
    if rom.conditions:
        if mach is None:
            mach = float(rom.step_machs[-1])
        cond = (float(mach),) + tuple(float(v) for v in rom.box_lo[1 : len(rom.conditions)])
    if kind == "amplitude":
        if omega is None:
            raise AssessError("an amplitude sweep needs the frequency: --omega W (rad/s)")
        pairs = [(float(a), float(omega)) for a in values]
    elif kind == "frequency":
        if amplitude is None:
            raise AssessError("a frequency sweep needs the amplitude: --amplitude D")
        pairs = [(float(amplitude), float(w)) for w in values]
    else:
        raise AssessError(f"--sweep must be 'amplitude' or 'frequency', got {kind!r}")
    m = len(rom.modes)
    cases = []
    for a, w in pairs:
        peaks, omegas = [0.0] * m, [w] * m
        peaks[i] = a
        cases.append(make_case(rom, cond, peaks, omegas, n_steps))
    return cases, {"parameter": kind, "values": [float(v) for v in values], "mode": mode,
                   "mach": None if mach is None else float(mach), "omega": omega, "amplitude": amplitude}


def check_arguments(*, n_cases: int = 45, n_steps: int = 2500, convergence: int = 4,
                    omega: Sequence[float] | None = None, sweep: str | None = None,
                    values: Sequence[float] | None = None, mach: float | None = None,
                    sweep_omega: float | None = None, amplitude: float | None = None) -> None:
    """Refuse (:class:`AssessError`) counts and numbers no assessment can use, before anything is built or run.

    The keywords are ``aerorom assess``'s flags as given (``sweep`` the
    ``--sweep`` kind, ``sweep_omega`` a sweep's ``--omega W``), so the command
    line checks them before it knows whether they make a :class:`Sweep`.
    """
    if sweep is None and n_cases < 1:
        raise AssessError(f"--cases must be at least 1 (the Latin-hypercube test cases), got {n_cases}")
    if n_steps < 2:
        raise AssessError(f"--steps must be at least 2 (time steps per case), got {n_steps}")
    if convergence < 0:
        raise AssessError(f"--convergence must be >= 0 (0 skips the sample-count study), got {convergence}")
    for flag, v in (("--mach", mach), ("--omega", sweep_omega), ("--amplitude", amplitude)):
        if v is not None and not np.isfinite(v):
            raise AssessError(f"{flag} must be a finite number, got {v!r}")
    for flag, vs in (("--omega", omega), ("--values", values)):
        if vs is not None and not all(np.isfinite(v) for v in vs):
            raise AssessError(f"{flag} must be finite numbers, got {','.join(f'{v:g}' for v in vs)}")


def assess(
    target: Target,
    *,
    n_cases: int = 45,
    against: str = "fom",
    variants: Sequence[str] | None = None,
    n_steps: int = 2500,
    seed: int = 7,
    omega: tuple[float, float] | None = None,
    workers: int | None = None,
    cache_dir: str | Path | None = None,
    convergence: int = 4,
    sweep: Sweep | None = None,
    a_baseline: str = "model",
    progress: bool | None = None,
) -> Assessment:
    """Run the test cases through the truth model and every variant; see the module docstring.

    ``variants=None`` takes every variant the ROM and config allow (A needs a
    [simplified] model, B the ROM's simplified-model correction set) and
    records why the others were left out; naming a variant that cannot run is
    an error. ``sweep`` runs a single-mode sweep (:class:`Sweep`) instead of
    ``n_cases`` Latin-hypercube cases over ``omega``. ``convergence`` (lhs
    runs only) is the number of sample-count levels of the fig. 5.4 study, 0
    to skip it. ``a_baseline`` is variant A's baseline
    (:class:`..offline.direct.DirectCorrection`): ``"model"`` (the
    simplified model's own ``Q0`` and unit responses, what B's samples use) or
    ``"rom"`` (the ROM's ``Q0`` and step responses, the form before issue 5).
    """
    rom = target.rom
    t_start = time.perf_counter()
    if sweep is None:
        check_arguments(n_cases=n_cases, n_steps=n_steps, convergence=convergence, omega=omega)
    else:
        check_arguments(n_cases=n_cases, n_steps=n_steps, convergence=convergence, omega=omega, sweep=sweep.kind,
                        values=sweep.values, mach=sweep.mach, sweep_omega=sweep.omega, amplitude=sweep.amplitude)
    if against not in ("fom", "simplified"):
        raise AssessError(f"--against must be 'fom' or 'simplified', got {against!r}")
    simplified = target.simplified_settings
    truth_settings = target.fom_settings if against == "fom" else simplified
    if truth_settings is None:
        raise AssessError("--against simplified needs a [simplified] model in the config")
    chosen, skipped = _choose_variants(available_variants(rom, simplified), variants)
    if workers is None:
        workers = target.cfg["build"]["workers"] if target.cfg is not None else 1
    if cache_dir is None:
        cache_dir = _default_cache_dir(target)
    sweep_info = None
    if sweep is None:
        omega = tuple(omega) if omega is not None else default_omega(n_steps, rom.dt)
        cases = sinusoid_cases(rom, n_cases, omega=omega, n_steps=n_steps, seed=seed)
    else:
        if not sweep.values:
            raise AssessError("a sweep needs --values v1,v2,...")
        cases, sweep_info = _sweep_cases(rom, sweep, n_steps)
        if rom.conditions:
            ks = [reduced_frequency(target.fom_settings, c.conditions[0], c.omegas[rom.modes.index(sweep_info["mode"])])
                  for c in cases]
            sweep_info["k"] = None if any(k is None for k in ks) else ks
        omega = None
    fc_source = None
    if "A" in chosen:
        from ..offline.direct import DirectCorrection

        fc_source = DirectCorrection(rom, simplified, baseline=a_baseline)
    cmp = compare(rom, truth_settings, cases, variants=chosen, workers=workers, cache_dir=cache_dir,
                  progress=progress, fc_source=fc_source)
    result = Assessment(target=target, kind=sweep.kind if sweep is not None else "lhs", against=against,
                        truth_settings=dict(truth_settings), variants=chosen, skipped=skipped, comparison=cmp, n_steps=n_steps, seed=seed,
                        omega=omega, sweep=sweep_info, a_baseline=a_baseline)
    if sweep is None and convergence > 0:
        result.convergence = _convergence(result, convergence, progress)
    result.seconds = {"total": time.perf_counter() - t_start, **{f"rom_{v}": s for v, s in cmp.rom_seconds.items()}}
    return result


def _convergence(a: Assessment, levels: int, progress: bool | None) -> dict[str, Any] | None:
    """Errors of ROMs built from the first n sampling points (fig. 5.4); zero-amplitude points always kept."""
    target = a.target
    if target.cfg is None:
        return None
    from ..offline.builder import build_rom

    campaign = target.ensure_campaign(progress)
    rom, cfg = a.rom, target.cfg
    nc = len(rom.conditions)
    out: dict[str, Any] = {}
    jobs = [(v, src) for v, src in (("C", "fom"), ("B", "simplified")) if v in a.variants and src in campaign.samples]
    plans = []
    for v, src in jobs:
        x, y = campaign.samples[src]
        zero = np.all(x[:, nc:] == 0.0, axis=1)
        zeros, others = np.flatnonzero(zero), np.flatnonzero(~zero)
        N = len(x)
        n_min = min(N, max(8, zeros.size + x.shape[1] + 2))
        sizes = sorted({int(round(s)) for s in np.geomspace(n_min, N, max(levels, 1))} | {N})
        plans.append((v, src, x, y, zeros, others, sizes))
    total = sum(len(p[-1]) - 1 for p in plans)
    with Progress(total, "sample-count study", enabled=progress) as bar:
        for v, src, x, y, zeros, others, sizes in plans:
            rec = {"n_points": [], "l1_mean": [], "l1_std": [], "linf_mean": [], "source": src}
            for n in sizes:
                if n == len(x):
                    l1, linf = a.comparison.l1[v], a.comparison.linf[v]
                else:
                    idx = np.sort(np.concatenate([zeros, others[: max(n - zeros.size, 0)]]))
                    sub = replace(campaign, samples={src: (x[idx], y[idx])})
                    try:
                        rom_n = build_rom(sub, delta=dict(zip(rom.outputs, rom.delta.tolist())),
                                          kriging=cfg["kriging"].as_dict(),
                                          settle_tol=cfg["step_response"]["settle_tol"], seed=cfg["sampling"]["seed"],
                                          progress=False)  # the study's own bar counts these builds
                    except ValueError:  # e.g. a Mach region left with fewer than two points
                        bar.advance()
                        continue
                    hist = simulate_cases(rom_n, a.cases, variant=v)
                    l1, linf = errors(hist, a.comparison.truth)
                    bar.advance()
                rec["n_points"].append(int(n))
                rec["l1_mean"].append(np.nanmean(l1, axis=0).tolist())
                rec["l1_std"].append(np.nanstd(l1, axis=0).tolist())
                rec["linf_mean"].append(np.nanmean(linf, axis=0).tolist())
            out[v] = rec
    return out or None
