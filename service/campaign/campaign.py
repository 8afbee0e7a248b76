"""A full-order campaign: every full-order result a ROM is built from.

Three kinds of result (seed app. A, steps 3-5):

* step responses: the time history of every output after a +1 (and, for an
  asymmetric body, a -1) unit step of each mode, at each step-response Mach;
* ``Q0``: steady values of the undeformed body on a Mach grid;
* correction-factor samples: settled outputs with all modal amplitudes held
  at once, at points ``(conditions, modes)`` of the sampled box; one set per
  source (``"fom"``; ``"simplified"`` for ROM variant B);
* optionally, per non-full-order source, that source's own baseline
  (:class:`SourceBaseline`: its ``Q0`` and its settled outputs at unit modal
  amplitude at each step-response Mach), so B's ``f_c`` is formed from the
  simplified model's own deviation (docs/decisions.md, "Variant B's baseline").

All values are full values (``Q``, not ``Q - Q0``). A campaign is what a
full-order model produces through :mod:`.runner`, and also what a user with
their own CFD results writes by hand: ``write_campaign``/``read_campaign``
use a folder of CSV files with a JSON manifest (``docs/campaign-format.md``,
``schemas/campaign.schema.json``). Floats are written with 17 significant
digits, so a written and re-read campaign is bit-identical.
"""

from __future__ import annotations

import csv
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, NamedTuple

import numpy as np

__all__ = ["Campaign", "CampaignError", "SourceBaseline", "write_campaign", "read_campaign", "CAMPAIGN_FORMAT",
           "CAMPAIGN_VERSION"]

CAMPAIGN_FORMAT = "aerorom-campaign"
CAMPAIGN_VERSION = 1


class CampaignError(ValueError):
    """A campaign that is inconsistent, or campaign files that cannot be read; the message names file, row and column."""


@dataclass(eq=False)
class SourceBaseline:
    """A sample source's own reference values, full values like the rest of a campaign.

    ``q0_values`` is the source model's undeformed steady output on its
    ``q0_machs`` grid (which must hold every step-response Mach);
    ``unit_plus``/``unit_minus`` are its settled outputs with ``q = +e_i`` /
    ``-e_i`` (one unit of mode ``i``, all others 0) held at each step-response
    Mach, ``unit_minus`` None exactly when the campaign has no ``-`` steps.
    The builder then forms that source's ``f_c`` from ``y_nonlin = y - Q0_src``
    and ``y_lin = sum_i (d_i+ (unit+_i - Q0_src) + d_i- (unit-_i - Q0_src))``.
    """

    q0_machs: np.ndarray  # (G,)
    q0_values: np.ndarray  # (G, p)
    unit_plus: np.ndarray  # (S, m, p)
    unit_minus: np.ndarray | None  # (S, m, p) or None

    def settled(self, step_machs: np.ndarray, has_mach: bool) -> tuple[np.ndarray, np.ndarray]:
        """The source's own settled unit responses ``(unit - Q0_src(Ms))``, plus and minus, each (S, m, p)."""
        if has_mach:
            q0_ms = np.stack([self.q0_values[int(np.flatnonzero(self.q0_machs == ms)[0])] for ms in step_machs])
        else:
            q0_ms = self.q0_values[[0] * step_machs.size]
        plus = self.unit_plus - q0_ms[:, None, :]
        minus = self.unit_minus - q0_ms[:, None, :] if self.unit_minus is not None else -plus
        return plus, minus


@dataclass(eq=False)
class Campaign:
    name: str
    conditions: tuple[str, ...]
    modes: tuple[str, ...]
    outputs: tuple[str, ...]
    dt: float
    box_lo: np.ndarray  # (d,) over conditions then modes
    box_hi: np.ndarray
    step_machs: np.ndarray  # (S,); [0.0] when there is no condition
    step_plus: np.ndarray  # (S, m, N, p) full values after a +1 step
    step_minus: np.ndarray | None  # (S, m, N, p) after a -1 step, or None (then H- = -H+)
    q0_machs: np.ndarray  # (G,)
    q0_values: np.ndarray  # (G, p)
    samples: dict[str, tuple[np.ndarray, np.ndarray]] = field(default_factory=dict)  # source -> (x (n, d), y (n, p))
    provenance: dict[str, Any] = field(default_factory=dict)
    baselines: dict[str, SourceBaseline] = field(default_factory=dict)  # source -> its own Q0 and unit responses

    @property
    def inputs(self) -> tuple[str, ...]:
        return self.conditions + self.modes

    def validate(self) -> "Campaign":
        m, p, d = len(self.modes), len(self.outputs), len(self.inputs)
        S = self.step_machs.size
        if self.step_plus.ndim != 4 or self.step_plus.shape[:2] != (S, m) or self.step_plus.shape[3] != p:
            raise CampaignError(f"step_plus has shape {self.step_plus.shape}, expected ({S}, {m}, N, {p})")
        if self.step_minus is not None and self.step_minus.shape != self.step_plus.shape:
            raise CampaignError(f"step_minus has shape {self.step_minus.shape}, expected {self.step_plus.shape}")
        if self.q0_values.shape != (self.q0_machs.size, p):
            raise CampaignError(f"q0 table has shape {self.q0_values.shape}, expected ({self.q0_machs.size}, {p})")
        if self.box_lo.shape != (d,) or self.box_hi.shape != (d,):
            raise CampaignError(f"box must have {d} entries ({', '.join(self.inputs)})")
        for src, (x, y) in self.samples.items():
            if x.ndim != 2 or x.shape[1] != d or y.shape != (x.shape[0], p):
                raise CampaignError(f"samples '{src}': x {x.shape}, y {y.shape}; expected (n, {d}) and (n, {p})")
        arrays = [self.step_plus, self.q0_machs, self.q0_values, self.box_lo, self.box_hi]
        if self.step_minus is not None:
            arrays.append(self.step_minus)
        for src, b in self.baselines.items():
            if src == "fom":
                raise CampaignError("baseline 'fom': the full-order baseline is the campaign's own q0 and step responses")
            if b.q0_machs.ndim != 1 or b.q0_values.shape != (b.q0_machs.size, p) or b.q0_machs.size < 1:
                raise CampaignError(f"baseline '{src}': q0 table has shape {b.q0_values.shape}, expected (G, {p})")
            if self.conditions:
                missing = [float(ms) for ms in self.step_machs if not np.any(b.q0_machs == ms)]
                if missing:
                    raise CampaignError(f"baseline '{src}': q0 table lacks the step-response Mach(s) {missing}")
            elif b.q0_machs.size != 1:
                raise CampaignError(f"baseline '{src}': without a condition the q0 table has exactly one row")
            if b.unit_plus.shape != (S, m, p):
                raise CampaignError(f"baseline '{src}': unit responses have shape {b.unit_plus.shape}, expected ({S}, {m}, {p})")
            if (b.unit_minus is None) != (self.step_minus is None) or (
                    b.unit_minus is not None and b.unit_minus.shape != b.unit_plus.shape):
                raise CampaignError(f"baseline '{src}': '-' unit responses must be given exactly when '-' steps are")
            arrays += [b.q0_machs, b.q0_values, b.unit_plus] + ([b.unit_minus] if b.unit_minus is not None else [])
        for a in arrays + [a for xy in self.samples.values() for a in xy]:
            if not np.all(np.isfinite(a)):
                raise CampaignError("campaign holds NaN or infinite values (a diverged or failed full-order run?)")
        return self


# -- files ------------------------------------------------------------------

def _fmt(v: float) -> str:
    return repr(float(v))


def write_campaign(c: Campaign, folder: str | Path) -> Path:
    """Write ``c`` as ``campaign.json`` plus CSV tables in ``folder``."""
    c.validate()
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    has_mach = bool(c.conditions)
    manifest = {
        "format": CAMPAIGN_FORMAT,
        "format_version": CAMPAIGN_VERSION,
        "name": c.name,
        "conditions": list(c.conditions),
        "modes": list(c.modes),
        "outputs": list(c.outputs),
        "dt": c.dt,
        "box": {n: [float(lo), float(hi)] for n, lo, hi in zip(c.inputs, c.box_lo, c.box_hi)},
        "step_machs": [float(v) for v in c.step_machs] if has_mach else [],
        "signs": ["+", "-"] if c.step_minus is not None else ["+"],
        "samples": {src: f"samples_{src}.csv" for src in sorted(c.samples)},
        "provenance": c.provenance,
    }
    if c.baselines:  # absent from campaigns without them, so those are written exactly as before
        manifest["baselines"] = {src: {"q0": f"q0_{src}.csv", "unit": f"unit_{src}.csv"} for src in sorted(c.baselines)}
    (folder / "campaign.json").write_text(json.dumps(manifest, indent=1, sort_keys=True))
    blend = c.conditions[0] if has_mach else None
    with open(folder / "step_responses.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(([blend] if blend else []) + ["mode", "sign", "step", *c.outputs])
        for s, ms in enumerate(c.step_machs):
            for i, mode in enumerate(c.modes):
                for sign, arr in (("+", c.step_plus), ("-", c.step_minus)):
                    if arr is None:
                        continue
                    for n, row in enumerate(arr[s, i]):
                        w.writerow(([_fmt(ms)] if blend else []) + [mode, sign, n, *map(_fmt, row)])
    with open(folder / "q0.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(([blend] if blend else []) + list(c.outputs))
        for ms, row in zip(c.q0_machs, c.q0_values):
            w.writerow(([_fmt(ms)] if blend else []) + list(map(_fmt, row)))
    for src, (x, y) in sorted(c.samples.items()):
        with open(folder / f"samples_{src}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow([*c.inputs, *c.outputs])
            for xr, yr in zip(x, y):
                w.writerow([*map(_fmt, xr), *map(_fmt, yr)])
    for src, b in sorted(c.baselines.items()):
        with open(folder / f"q0_{src}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(([blend] if blend else []) + list(c.outputs))
            for ms, row in zip(b.q0_machs, b.q0_values):
                w.writerow(([_fmt(ms)] if blend else []) + list(map(_fmt, row)))
        with open(folder / f"unit_{src}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(([blend] if blend else []) + ["mode", "sign", *c.outputs])
            for s, ms in enumerate(c.step_machs):
                for i, mode in enumerate(c.modes):
                    for sign, arr in (("+", b.unit_plus), ("-", b.unit_minus)):
                        if arr is not None:
                            w.writerow(([_fmt(ms)] if blend else []) + [mode, sign, *map(_fmt, arr[s, i])])
    return folder


def _read_table(path: Path, required: list[str]) -> tuple[list[str], list[list[str]]]:
    if not path.exists():
        raise CampaignError(f"{path}: file is missing")
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise CampaignError(f"{path}: empty file (a header row is required)")
    header = [h.strip() for h in rows[0]]
    missing = [r for r in required if r not in header]
    if missing:
        raise CampaignError(f"{path}: header lacks column(s) {missing}; it has {header}")
    body = rows[1:]
    for k, r in enumerate(body):
        if len(r) != len(header):
            raise CampaignError(f"{path}, row {k + 2}: {len(r)} fields, the header has {len(header)}")
    return header, body


def _float(path: Path, row: int, col: str, text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise CampaignError(f"{path}, row {row}, column '{col}': {text!r} is not a number") from None
    if not np.isfinite(v):
        raise CampaignError(f"{path}, row {row}, column '{col}': {text!r} is not finite")
    return v


def read_campaign(folder: str | Path) -> Campaign:
    """Read a campaign folder written by :func:`write_campaign` or by hand (see ``docs/campaign-format.md``).

    One reader per file: :func:`_read_manifest` (``campaign.json``),
    :func:`_read_step_responses`, :func:`_read_q0` (``q0.csv``, and each
    baseline's ``q0_<source>.csv``), :func:`_read_samples` and
    :func:`_read_baseline`; the assembled campaign is then validated.
    """
    folder = Path(folder)
    mpath = folder / "campaign.json"
    manifest = _read_manifest(mpath)
    lay = _layout(manifest, mpath)
    step_machs, stacks = _read_step_responses(folder / "step_responses.csv", lay, manifest.get("step_machs"))
    qpath = folder / "q0.csv"
    q0_machs, q0_values = _read_q0(qpath, lay.blend, lay.outputs)
    if not lay.blend and q0_machs.size != 1:
        raise CampaignError(f"{qpath}: without a condition the table has exactly one row")
    samples = {src: _read_samples(folder / fname, lay.inputs, lay.outputs)
               for src, fname in (manifest.get("samples") or {}).items()}
    baselines = {}
    for src, files in (manifest.get("baselines") or {}).items():
        if not isinstance(files, Mapping) or not {"q0", "unit"} <= set(files):
            raise CampaignError(f"{mpath}: baselines['{src}'] must name its 'q0' and 'unit' files")
        baselines[src] = _read_baseline(folder, files, lay, step_machs)
    c = Campaign(
        name=str(manifest.get("name", folder.name)),
        conditions=lay.conditions,
        modes=lay.modes,
        outputs=lay.outputs,
        dt=lay.dt,
        box_lo=lay.box_lo,
        box_hi=lay.box_hi,
        step_machs=step_machs,
        step_plus=stacks["+"],
        step_minus=stacks.get("-"),
        q0_machs=q0_machs,
        q0_values=q0_values,
        samples=samples,
        provenance=dict(manifest.get("provenance") or {}),
        baselines=baselines,
    )
    return c.validate()


class _Layout(NamedTuple):
    """What ``campaign.json`` says the tables hold."""

    conditions: tuple[str, ...]
    modes: tuple[str, ...]
    outputs: tuple[str, ...]
    dt: float
    box_lo: np.ndarray
    box_hi: np.ndarray
    signs: list[str]

    @property
    def inputs(self) -> tuple[str, ...]:
        return self.conditions + self.modes

    @property
    def blend(self) -> str | None:
        """The blend condition's column name (Mach), or None without a condition."""
        return self.conditions[0] if self.conditions else None


def _read_manifest(mpath: Path) -> dict[str, Any]:
    """``campaign.json``, with its format name and version checked."""
    try:
        manifest = json.loads(mpath.read_text())
    except FileNotFoundError:
        raise CampaignError(f"{mpath}: file is missing; a campaign folder needs campaign.json") from None
    except ValueError as e:
        raise CampaignError(f"{mpath}: not valid JSON ({e})") from None
    if manifest.get("format") != CAMPAIGN_FORMAT:
        raise CampaignError(f"{mpath}: 'format' must be {CAMPAIGN_FORMAT!r}")
    if manifest.get("format_version") != CAMPAIGN_VERSION:
        raise CampaignError(f"{mpath}: format_version {manifest.get('format_version')!r} is not supported (expected {CAMPAIGN_VERSION})")
    return manifest


def _layout(manifest: Mapping[str, Any], mpath: Path) -> _Layout:
    """The names, ``dt``, box and signs of the manifest."""
    try:
        conditions = tuple(manifest["conditions"])
        modes = tuple(manifest["modes"])
        outputs = tuple(manifest["outputs"])
        dt = float(manifest["dt"])
        box = manifest["box"]
        inputs = conditions + modes
        box_lo = np.array([float(box[n][0]) for n in inputs])
        box_hi = np.array([float(box[n][1]) for n in inputs])
        signs = list(manifest.get("signs", ["+", "-"]))
    except (KeyError, TypeError, ValueError, IndexError) as e:
        raise CampaignError(f"{mpath}: missing or malformed field ({e!r}); see docs/campaign-format.md") from None
    if len(conditions) > 1:
        raise CampaignError(f"{mpath}: at most one condition (the blend condition, Mach) is supported, got {list(conditions)}")
    return _Layout(conditions, modes, outputs, dt, box_lo, box_hi, signs)


def _read_step_responses(spath: Path, lay: _Layout, manifest_machs: Any) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """``step_responses.csv``: the step-response Machs and, per sign, the (S, m, N, p) histories.

    Shorter histories have settled: their last value is held to the longest's length.
    """
    blend, modes, outputs = lay.blend, lay.modes, lay.outputs
    header, body = _read_table(spath, ([blend] if blend else []) + ["mode", "sign", "step", *outputs])
    col = {h: k for k, h in enumerate(header)}
    series: dict[tuple[float, str, str], dict[int, np.ndarray]] = {}
    for k, r in enumerate(body):
        row = k + 2
        ms = _float(spath, row, blend, r[col[blend]]) if blend else 0.0
        mode, sign = r[col["mode"]].strip(), r[col["sign"]].strip()
        if mode not in modes:
            raise CampaignError(f"{spath}, row {row}, column 'mode': {mode!r} is not one of {list(modes)}")
        if sign not in ("+", "-"):
            raise CampaignError(f"{spath}, row {row}, column 'sign': {sign!r} must be '+' or '-'")
        try:
            n = int(r[col["step"]])
        except ValueError:
            raise CampaignError(f"{spath}, row {row}, column 'step': {r[col['step']]!r} is not an integer") from None
        vals = np.array([_float(spath, row, o, r[col[o]]) for o in outputs])
        series.setdefault((ms, mode, sign), {})[n] = vals
    step_machs = np.array(sorted({key[0] for key in series})) if blend else np.array([0.0])
    if blend and manifest_machs and sorted(map(float, manifest_machs)) != step_machs.tolist():
        raise CampaignError(f"{spath}: step-response Machs {step_machs.tolist()} differ from campaign.json's {manifest_machs}")
    if not series:
        raise CampaignError(f"{spath}: no step responses")
    N = max(len(v) for v in series.values())
    stacks = {}
    for sign in ("+", "-"):
        if sign not in lay.signs:
            continue
        arr = np.empty((step_machs.size, len(modes), N, len(outputs)))
        for s, ms in enumerate(step_machs):
            for i, mode in enumerate(modes):
                hist = series.get((float(ms), mode, sign))
                if hist is None:
                    raise CampaignError(f"{spath}: no '{sign}' step response of mode {mode}" + (f" at {blend} {ms}" if blend else ""))
                if sorted(hist) != list(range(len(hist))):
                    raise CampaignError(f"{spath}: steps of mode {mode} '{sign}' must be 0..{len(hist) - 1} without gaps")
                h = np.array([hist[j] for j in range(len(hist))])
                arr[s, i, : len(h)] = h
                arr[s, i, len(h) :] = h[-1]  # shorter histories have settled: hold the last value
        stacks[sign] = arr
    return step_machs, stacks


def _read_q0(qpath: Path, blend: str | None, outputs: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """A ``Q0`` table (``q0.csv``, or a baseline's ``q0_<source>.csv``): its Machs, sorted and distinct, and values."""
    header, body = _read_table(qpath, ([blend] if blend else []) + list(outputs))
    col = {h: k for k, h in enumerate(header)}
    rows = []
    for k, r in enumerate(body):
        ms = _float(qpath, k + 2, blend, r[col[blend]]) if blend else 0.0
        rows.append((ms, [_float(qpath, k + 2, o, r[col[o]]) for o in outputs]))
    if not rows:
        raise CampaignError(f"{qpath}: no rows")
    rows.sort(key=lambda t: t[0])
    machs = np.array([t[0] for t in rows])
    if blend and np.any(np.diff(machs) <= 0):
        raise CampaignError(f"{qpath}: {blend} values must be distinct")
    return machs, np.array([t[1] for t in rows])


def _read_samples(path: Path, inputs: tuple[str, ...], outputs: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """One source's ``samples_<source>.csv``: points x (n, d) and settled outputs y (n, p)."""
    header, body = _read_table(path, [*inputs, *outputs])
    col = {h: k for k, h in enumerate(header)}
    x = np.array([[_float(path, k + 2, n, r[col[n]]) for n in inputs] for k, r in enumerate(body)]).reshape(-1, len(inputs))
    y = np.array([[_float(path, k + 2, o, r[col[o]]) for o in outputs] for k, r in enumerate(body)]).reshape(-1, len(outputs))
    return x, y


def _read_baseline(folder: Path, files: Mapping[str, Any], lay: _Layout, step_machs: np.ndarray) -> SourceBaseline:
    """A source's ``q0_<source>.csv`` (as ``q0.csv``) and ``unit_<source>.csv`` (one row per step Mach, mode, sign)."""
    blend, modes, outputs, signs = lay.blend, lay.modes, lay.outputs, lay.signs
    q0_machs, q0_values = _read_q0(folder / str(files["q0"]), blend, outputs)
    upath = folder / str(files["unit"])
    header, body = _read_table(upath, ([blend] if blend else []) + ["mode", "sign", *outputs])
    col = {h: k for k, h in enumerate(header)}
    got: dict[tuple[float, str, str], np.ndarray] = {}
    for k, r in enumerate(body):
        ms = _float(upath, k + 2, blend, r[col[blend]]) if blend else 0.0
        mode, sign = r[col["mode"]].strip(), r[col["sign"]].strip()
        if mode not in modes:
            raise CampaignError(f"{upath}, row {k + 2}, column 'mode': {mode!r} is not one of {list(modes)}")
        if sign not in signs:
            raise CampaignError(f"{upath}, row {k + 2}, column 'sign': {sign!r} must be one of {signs}")
        got[(ms, mode, sign)] = np.array([_float(upath, k + 2, o, r[col[o]]) for o in outputs])
    units = {}
    for sign in ("+", "-"):
        if sign not in signs:
            continue
        arr = np.empty((step_machs.size, len(modes), len(outputs)))
        for s, ms in enumerate(step_machs):
            for i, mode in enumerate(modes):
                v = got.get((float(ms), mode, sign))
                if v is None:
                    raise CampaignError(f"{upath}: no '{sign}' unit response of mode {mode}" + (f" at {blend} {ms}" if blend else ""))
                arr[s, i] = v
        units[sign] = arr
    return SourceBaseline(q0_machs=q0_machs, q0_values=q0_values, unit_plus=units["+"], unit_minus=units.get("-"))
