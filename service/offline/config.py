"""The build configuration: one TOML file, every option declared once.

Sections: ``[rom]``, ``[fom]`` (the full-order model plugin and its own
settings), ``[simplified]`` (optional cheap model), ``[box]``,
``[step_response]``, ``[q0]``, ``[sampling]``, ``[kriging]``, ``[build]``.
``--set section.key=value`` overrides any value (the value is parsed as TOML,
falling back to a plain string). ``aerorom build --help-config`` prints every
option with its default and description.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..fom import create_model
from ..options import OptionError, Options
from .unsteady import declare_options as _declare_unsteady

__all__ = ["BuildConfig", "load_config", "parse_override", "ConfigError", "SECTIONS"]


class ConfigError(ValueError):
    """A build configuration that cannot be used; the message names the file and key."""


def _positive(v) -> bool:
    return v > 0


def _declare_sections() -> dict[str, Options]:
    rom = Options("[rom]")
    rom.declare("name", "rom", types=str, desc="ROM name (catalog id default).")
    rom.declare(
        "delta", "auto", types=(float, str, dict),
        desc="Correction-factor offset delta (eq. 2.10): a number, a table {output = number}, or 'auto' "
        "(10x the largest |y_lin|, |y_nonlin| of the samples, rounded up to a power of ten).",
    )

    step = Options("[step_response]")
    step.declare("machs", [], types=list, desc="Step-response Mach numbers Ms (empty for models without conditions).")
    step.declare("signs", ["+", "-"], types=list, desc="Step signs to run: ['+', '-'] or ['+'] (then H- = -H+).")
    step.declare("n_steps", 0, types=int, desc="Length of each step run; 0 asks the model how long it takes to settle.")
    step.declare("settle_tol", 1e-10, types=float, check=_positive, check_desc="must be > 0",
                 desc="Relative tolerance at which a step response counts as settled (sets the memory length L).")
    step.declare("symmetry", "none", values=("none", "mirror"),
                 desc="Symmetry to halve the full-order runs (seed sec. 4.2): 'mirror' for a body whose mirror image "
                 "in the chord line is itself at zero mean incidence (e.g. a symmetric airfoil or flat plate): only "
                 "'+' steps are run and H- is the mirror of H+, and every sampling point d is also used at -d "
                 "with mirrored outputs (no run). Outputs in mirror_even keep their value under the mirror, the "
                 "others change sign. Wrong for a body without that symmetry (e.g. the half-diamond's flat upper "
                 "surface): its '-' responses then are not the mirror of its '+' ones.")
    step.declare("mirror_even", ["cd"], types=list,
                 desc="With symmetry = 'mirror': outputs unchanged by the mirror (drag); every other output "
                 "(lift, moment, generalized forces of the mirrored modes) changes sign.")

    q0 = Options("[q0]")
    q0.declare("machs", [], types=list, desc="Mach grid of Q0(M); empty: 'num' points across the box.")
    q0.declare("num", 41, types=int, check=_positive, check_desc="must be > 0", desc="Grid points when 'machs' is empty.")

    sampling = Options("[sampling]")
    sampling.declare("n_lhs", 100, types=int, check=lambda v: v >= 0, check_desc="must be >= 0",
                     desc="Latin-hypercube correction-factor sampling points over the box (sec. 2.3.2).")
    sampling.declare("criterion", "maximin", values=("maximin", "correlation", "center", "centermaximin", "ese"),
                     desc="Latin-hypercube criterion (smt LHS).")
    sampling.declare("n_zero", 5, types=int, check=lambda v: v >= 0, check_desc="must be >= 0",
                     desc="Zero-amplitude points along the Mach range (f_c = 1 there).")
    sampling.declare("n_near_zero", 0, types=int, check=lambda v: v >= 0, check_desc="must be >= 0",
                     desc="Extra points near zero modal amplitude (seed sec. 3.2, fig. 3.4), spread along Mach, "
                     "alternately on the positive and negative side, every mode at a fraction near_zero (or less) "
                     "of its box.")
    sampling.declare("near_zero", 0.05, types=float, check=lambda v: 0 < v <= 0.5, check_desc="must be in (0, 0.5]",
                     desc="Largest modal amplitude of the near-zero points, as a fraction of each mode's box end.")
    sampling.declare("split_sign", False, types=bool,
                     desc="Separate f_c surfaces for positive and negative amplitude in a single-mode ROM (seed "
                     "sec. 3.2, fig. 3.4; the zero and near-zero points go to both). Not yet servable: the "
                     "evaluator looks surfaces up by step Mach and Mach region only, so a build with split_sign "
                     "= true is refused (offline.builder.sign_split_surfaces fits the two halves for study).")
    sampling.declare("seed", 1, types=int, desc="Random seed of the sampling (and kriging starts).")
    sampling.declare("method", "steady", values=("steady", "ramp"),
                     desc="y_nonlin from the model's steady solve, or by ramp-and-hold (fig. 2.8).")
    sampling.declare("ramp_steps", 200, types=int, check=_positive, check_desc="must be > 0",
                     desc="Ramp length for ramp-and-hold runs.")
    sampling.declare("adaptive", False, types=bool,
                     desc="Adaptive sampling (sec. 2.6.1): start from the n_lhs + n_zero points, add the point of "
                     "largest kriging MSE on the oracle's f_c until max s^2 < tol sigma^2 (eq. 2.22) on every "
                     "surface, then run the full-order model there (service/offline/adaptive.py).")
    sampling.declare("oracle", "simplified", values=("simplified", "fom"),
                     desc="Model the adaptive loop samples: the [simplified] model (the seed's choice) or the "
                     "full-order model itself (when it is cheap).")
    sampling.declare("tol", 0.01, types=float, check=lambda v: 0 < v < 1, check_desc="must be in (0, 1)",
                     desc="Adaptive stopping tolerance: max s^2 / sigma^2 over the box and every surface (eq. 2.22).")
    sampling.declare("budget", 300, types=int, check=_positive, check_desc="must be > 0",
                     desc="Adaptive sampling: most points in all (initial ones included).")
    sampling.declare("candidates", 4096, types=int, check=_positive, check_desc="must be > 0",
                     desc="Adaptive sampling: Sobol candidate points (plus the box corners) for the max-MSE search.")
    sampling.declare("local_starts", 4, types=int, check=lambda v: v >= 0, check_desc="must be >= 0",
                     desc="Adaptive sampling: L-BFGS-B refinements of s^2 from the best distinct candidates.")
    sampling.declare("refit_every", 10, types=int, check=_positive, check_desc="must be > 0",
                     desc="Adaptive sampling: re-optimize theta after this many added points at most (and after "
                     "10% growth); in between theta is frozen.")
    sampling.declare("adaptive_outputs", [], types=list,
                     desc="Outputs whose f_c surfaces drive the stopping rule; empty: every output.")

    kriging = Options("[kriging]")
    kriging.declare("corr", "squar_exp", values=("squar_exp", "abs_exp"), desc="Kriging correlation model.")
    kriging.declare("poly", "constant", values=("constant", "linear"), desc="Kriging regression model.")
    kriging.declare("n_start", 5, types=int, check=_positive, check_desc="must be > 0",
                    desc="Hyperparameter optimizer starts.")
    kriging.declare("hyper_opt", "L-BFGS-B", values=("L-BFGS-B", "Cobyla", "TNC"),
                    desc="Hyperparameter optimizer: 'L-BFGS-B' is aerorom's deterministic multistart with the "
                    "analytic likelihood gradient and a Newton polish (the same optimum on any CPU, within "
                    "rounding); 'Cobyla' and 'TNC' are smt's own (as in ROMs built before 0.2; their optimum "
                    "can move with the CPU's BLAS rounding).")
    kriging.declare("nugget", 1e-10, types=float, check=lambda v: v >= 0, check_desc="must be >= 0",
                    desc="Nugget added to the correlation matrix diagonal.")
    kriging.declare("region_edges", [], types=list,
                    desc="Interior Mach values that split the surfaces into regions (e.g. [1.0]: sub/supersonic).")

    build = Options("[build]")
    build.declare("workers", 1, types=int, check=_positive, check_desc="must be > 0",
                  desc="Parallel full-order runs (process pool).")
    build.declare("executor", "", types=str,
                  desc="Where full-order runs go: empty for a local process pool of 'workers'; a Dask scheduler "
                  "address (tcp://127.0.0.1:8786, needs the 'cluster' extra) to run them on that cluster.")
    build.declare("cache", True, types=bool, desc="Cache full-order runs on disk.")
    build.declare("cache_dir", "", types=str, desc="Cache folder; empty: $AEROROM_CACHE or ~/.cache/aerorom/runs.")
    unsteady = Options("[unsteady]")
    _declare_unsteady(unsteady)
    return {"rom": rom, "step_response": step, "q0": q0, "sampling": sampling, "kriging": kriging, "build": build,
            "unsteady": unsteady}


SECTIONS = tuple(_declare_sections()) + ("fom", "simplified", "box")


@dataclass
class BuildConfig:
    sections: dict[str, Options]
    fom: dict[str, Any]
    simplified: dict[str, Any] | None
    box: dict[str, tuple[float, float]]
    source: str = "<config>"
    raw: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, section: str) -> Options:
        return self.sections[section]

    def as_dict(self) -> dict[str, Any]:
        d = {k: v.as_dict() for k, v in self.sections.items()}
        d["fom"] = dict(self.fom)
        if self.simplified is not None:
            d["simplified"] = dict(self.simplified)
        d["box"] = {k: list(v) for k, v in self.box.items()}
        return d

    @staticmethod
    def describe() -> str:
        parts = []
        for name, opts in _declare_sections().items():
            parts.append(f"### [{name}]\n\n{opts.describe()}\n")
        parts.append("### [fom], [simplified]\n\n`model` names the plugin; the other keys are the plugin's own options.\n")
        parts.append("### [box]\n\nOne `name = [lo, hi]` per condition and mode: the sampled box.\n")
        return "\n".join(parts)


def parse_override(text: str) -> tuple[list[str], Any]:
    """``"a.b=value"`` -> (["a", "b"], parsed value)."""
    if "=" not in text:
        raise ConfigError(f"--set expects key=value, got {text!r}")
    key, value = text.split("=", 1)
    path = [k.strip() for k in key.strip().split(".") if k.strip()]
    if len(path) < 2:
        raise ConfigError(f"--set key must be section.option (e.g. fom.alpha), got {key!r}")
    try:
        parsed = tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
        parsed = value
    except RecursionError:
        raise ConfigError(f"--set {key.strip()}: the value is nested too deeply to parse "
                          f"(at most {MAX_DEPTH} levels)") from None
    _check_values(parsed, f"--set {key.strip()}", tuple(path))
    return path, parsed


#: deepest nesting of tables and arrays a configuration may have
MAX_DEPTH = 32


def _dotted(path: tuple) -> str:
    out = ""
    for k in path:
        out += f"[{k}]" if isinstance(k, int) else (f".{k}" if out else str(k))
    return out or "(top level)"


def _check_values(node: Any, where: str, prefix: tuple = ()) -> None:
    """Every number finite and no deeper than ``MAX_DEPTH`` levels, walked without recursion (a hostile file
    cannot exhaust the stack); the error names the key."""
    stack = [(prefix, node)]
    while stack:
        path, value = stack.pop()
        if len(path) > MAX_DEPTH:
            raise ConfigError(f"{where}: {_dotted(path[:MAX_DEPTH])} is nested more than {MAX_DEPTH} levels deep")
        if isinstance(value, Mapping):
            stack.extend((path + (str(k),), v) for k, v in reversed(list(value.items())))
        elif isinstance(value, (list, tuple)):
            stack.extend((path + (i,), v) for i, v in reversed(list(enumerate(value))))
        elif isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(f"{where}: {_dotted(path)} = {value!r} is not a finite number")


def load_config(source: str | Path | Mapping[str, Any], overrides: Sequence[str] = ()) -> BuildConfig:
    """Read, override and validate a build configuration."""
    if isinstance(source, Mapping):
        where = "<config>"
        _check_values(source, where)
        raw = copy.deepcopy(dict(source))
    else:
        where = str(source)
        try:
            raw = tomllib.loads(Path(source).read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ConfigError(f"config file {where} does not exist") from None
        except UnicodeDecodeError as e:
            raise ConfigError(f"{where}: not UTF-8 text (byte offset {e.start}); TOML files are UTF-8") from None
        except OSError as e:
            raise ConfigError(f"{where}: cannot read it ({e.strerror or e})") from None
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"{where}: not valid TOML ({e})") from None
        except RecursionError:
            raise ConfigError(f"{where}: tables or arrays nested too deeply to parse (a configuration has at most "
                              f"{MAX_DEPTH} levels)") from None
        _check_values(raw, where)
    for text in overrides:
        path, value = parse_override(text)
        node = raw
        for k in path[:-1]:
            node = node.setdefault(k, {})
            if not isinstance(node, dict):
                raise ConfigError(f"--set {text}: {'.'.join(path[:-1])} is not a table")
        node[path[-1]] = value
    unknown = set(raw) - set(SECTIONS)
    if unknown:
        raise ConfigError(f"{where}: unknown section(s) {sorted(unknown)}; known: {list(SECTIONS)}")
    sections = _declare_sections()
    try:
        for name, opts in sections.items():
            table = raw.get(name, {})
            if not isinstance(table, dict):
                raise ConfigError(f"{where}: [{name}] must be a table")
            opts.update(table)
    except OptionError as e:
        raise ConfigError(f"{where}: {e}") from None
    fom = raw.get("fom")
    if not isinstance(fom, dict) or "model" not in fom:
        raise ConfigError(f"{where}: [fom] with a 'model' key is required")
    simplified = raw.get("simplified")
    try:
        model = create_model(fom)
        if simplified is not None:
            create_model(simplified)
    except (OptionError, ValueError) as e:
        raise ConfigError(f"{where}: {e}") from None
    info = model.info
    box_raw = raw.get("box", {})
    inputs = info.conditions + info.modes
    unknown = set(box_raw) - set(inputs)
    if unknown:
        raise ConfigError(f"{where}: [box] names {sorted(unknown)} are not inputs of the model ({list(inputs)})")
    box = {}
    for n in inputs:
        if n not in box_raw:
            raise ConfigError(f"{where}: [box] needs '{n} = [lo, hi]' (model inputs: {list(inputs)})")
        v = box_raw[n]
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(t, (int, float)) for t in v) and v[0] <= v[1]):
            raise ConfigError(f"{where}: [box] {n} must be [lo, hi] with lo <= hi, got {v!r}")
        box[n] = (float(v[0]), float(v[1]))
    cfg = BuildConfig(sections=sections, fom=dict(fom), simplified=simplified, box=box, source=where, raw=raw)
    signs = cfg["step_response"]["signs"]
    if not signs or set(signs) - {"+", "-"} or "+" not in signs:
        raise ConfigError(f"{where}: [step_response] signs must be ['+'] or ['+', '-'], got {signs!r}")
    if info.conditions and not cfg["step_response"]["machs"]:
        raise ConfigError(f"{where}: [step_response] machs must list at least one step-response Mach")
    smp = cfg["sampling"]
    if smp["adaptive"]:
        if smp["oracle"] == "simplified" and simplified is None:
            raise ConfigError(f"{where}: [sampling] adaptive with oracle 'simplified' needs a [simplified] model "
                              "(or set sampling.oracle = 'fom')")
        bad = [o for o in smp["adaptive_outputs"] if o not in info.outputs]
        if bad:
            raise ConfigError(f"{where}: [sampling] adaptive_outputs {bad} are not outputs of the model "
                              f"({list(info.outputs)})")
        if smp["n_lhs"] + smp["n_zero"] < 2:
            raise ConfigError(f"{where}: [sampling] adaptive sampling needs n_lhs + n_zero >= 2 initial points")
    if cfg["unsteady"]["scheme"] == "augmented" and not cfg["unsteady"]["omega"]:
        raise ConfigError(f"{where}: [unsteady] scheme 'augmented' needs omega = [lo, hi] (rad/s) for its training runs")
    return cfg


_REFERENCE_HEADER = """# Build configuration

`aerorom build CONFIG.toml -o ROM.arom [--set section.key=value ...]` reads one
TOML file. Every option is declared once in code (default, type, allowed
values, description: `service/offline/config.py`, and each full-order model's
own options in `service/fom/`); this page is generated from those
declarations (`python -m aerorom_service.offline.config`) and a test checks it
lists every option. `--set` takes any key, the value parsed as TOML
(`--set fom.alpha=0.5`, `--set "step_response.machs=[6.0, 8.0]"`,
`--set "rom.name='x'"`); unknown sections or keys are errors, and so are
non-finite numbers (`nan`, `inf`: the error names the key) and tables or
arrays nested more than 32 levels deep.

**Preflight.** Before any full-order run, `aerorom build` estimates from the
configuration the memory the build holds at its peak and the number of
full-order runs, part by part, each part naming the options that drive it
(`service/offline/preflight.py`): the step-response histories
(`step_response.n_steps` x Machs x modes x signs, and one run inside the
model per worker, the model's memory per step measured on a short probe run),
the correction-factor samples and their kriging fits (`sampling.n_lhs`, or
`sampling.budget` and `candidates` when adaptive; n^2 (12 d + 40) bytes per
fit with Cobyla, n^2 (40 d + 80) with L-BFGS-B), the Latin hypercube's
pairwise distances, and the `[unsteady]` training runs, features and fits
(`unsteady.n_runs` x `unsteady.n_steps`, `unsteady.n_points`). A build that needs more memory than this process can
get (`MemAvailable` in `/proc/meminfo`, a cgroup's `memory.max`, `RLIMIT_AS`),
more than `--max-memory SIZE` (`8G`, `512M`), or more runs than `--max-runs
N`, is refused at once (exit 2) with one line naming the largest part's
option and the estimate. `aerorom build CONFIG --estimate` prints every part
and exits; `--no-preflight` builds anyway. The estimate aims at the order of
magnitude (within about 2x of a build's peak), not the byte.

Examples: [`examples/hypersonic_halfdiamond.toml`](../examples/hypersonic_halfdiamond.toml)
(seed chapter 3), [`examples/riccati.toml`](../examples/riccati.toml) (appendix D).

"""


def reference_markdown() -> str:
    """``docs/configuration.md``: every build option and every model option, from their declarations."""
    from ..fom import MODELS

    parts = [_REFERENCE_HEADER, BuildConfig.describe()]
    for kind, cls in MODELS.items():
        parts.append(f'### [fom] model = "{kind}"\n\n{cls().options.describe()}\n')
    return "\n".join(parts)


if __name__ == "__main__":
    print(reference_markdown(), end="")
