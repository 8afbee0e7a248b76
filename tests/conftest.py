"""Shared fixtures: small ROMs built once per test session, in a private cache."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples"
HYPERSONIC = EXAMPLES / "hypersonic_halfdiamond.toml"
RICCATI = EXAMPLES / "riccati.toml"

os.environ.setdefault("AEROROM_PROGRESS", "0")
os.environ.setdefault("RERUN_ANALYTICS", "0")


@pytest.fixture(scope="session", autouse=True)
def compiled_kernel():
    """The step kernel compiled (or loaded from numba's cache) once per test process, before any test starts a
    service: on a fresh clone the first services would otherwise each compile it while their start is timed."""
    from aerorom_service.online.evaluator import compile_kernel
    from tools.bench.inprocess import synthetic_rom

    compile_kernel(synthetic_rom(m=1, p=1, L=4, n_points=3, S=1))


@pytest.fixture(scope="session")
def run_cache(tmp_path_factory) -> Path:
    """A full-order run cache shared by the whole session (never the user's)."""
    path = tmp_path_factory.mktemp("run-cache")
    os.environ["AEROROM_CACHE"] = str(path)
    return path


def build(config: Path, overrides: list[str], cache: Path):
    from aerorom_service.offline.builder import build_from_config
    from aerorom_service.offline.config import load_config

    cfg = load_config(config, [*overrides, f"build.cache_dir='{cache}'"])
    return build_from_config(cfg, progress=False)


@pytest.fixture(scope="session")
def hypersonic(run_cache):
    """The seed chapter-3 ROM exactly as the example config builds it: (rom, campaign, config path)."""
    rom, campaign = build(HYPERSONIC, [], run_cache)
    return rom, campaign


@pytest.fixture(scope="session")
def hypersonic_small(run_cache):
    """A quick hypersonic ROM with two step-response Machs (for blending) and few samples."""
    rom, campaign = build(
        HYPERSONIC,
        ["sampling.n_lhs=24", "q0.num=9", "step_response.machs=[6.0, 8.0]", "build.workers=1", "kriging.n_start=1",
         "unsteady.scheme='lagged'"],  # piston theory has no lag: the seed's form, no training runs
        run_cache,
    )
    return rom, campaign


@pytest.fixture(scope="session")
def riccati(run_cache):
    """examples/riccati.toml as shipped (alpha 1, the 'augmented' scheme chosen per output): (rom, campaign)."""
    rom, campaign = build(RICCATI, [], run_cache)
    return rom, campaign


@pytest.fixture(scope="session")
def riccati_linear(run_cache):
    """eps = 0: a linear system, so the ROM is exact and f_c = 1."""
    rom, campaign = build(RICCATI, ["fom.eps=0.0", "rom.delta=100.0", "unsteady.scheme='lagged'"], run_cache)
    return rom, campaign


@pytest.fixture(scope="session")
def riccati_rom_file(riccati, tmp_path_factory) -> Path:
    """``riccati``'s ROM saved as a .arom file (no simplified set, no conditions: unbounded Mach region edges)."""
    from aerorom_service.rom.file import save_rom

    path = tmp_path_factory.mktemp("riccati-rom") / "riccati.arom"
    save_rom(riccati[0], path)
    return path


@pytest.fixture(scope="module")
def wing():
    """The AGARD 445.6 wing full-order model with its defaults (one per module)."""
    from aerorom_service.fom.wing import AgardWing

    return AgardWing()


WING_STEP_MACHS = [0.3, 0.9, 1.05, 1.1, 1.7, 3.0]  # seed table 5.2 plus 1.7 (fig. 5.27b)


@pytest.fixture(scope="session")
def wing_rom(run_cache):
    """A small ROM C of examples/agard_wing.toml over Mach 0.3-3 (split at 1), step Machs WING_STEP_MACHS;
    full-order samples only (no simplified model): (rom, campaign)."""
    from aerorom_service.offline.builder import build_from_config
    from aerorom_service.offline.config import load_config

    over = ["sampling.n_lhs=16", "sampling.n_zero=6", f"step_response.machs={WING_STEP_MACHS}", "kriging.n_start=1",
            "build.workers=1", f"build.cache_dir='{run_cache}'", "unsteady.scheme='lagged'"]  # no training runs here
    raw = load_config(EXAMPLES / "agard_wing.toml", over).as_dict()
    raw.pop("simplified")
    return build_from_config(load_config(raw), progress=False)


# ---- service & client (tests/test_service.py, test_client.py, test_examples.py) -------------
@pytest.fixture(scope="session")
def served_rom_file(hypersonic_small, tmp_path_factory) -> Path:
    """``hypersonic_small`` saved as a .arom file, alone in its folder, for service processes."""
    from aerorom_service.rom.file import save_rom

    path = tmp_path_factory.mktemp("served-roms") / "hypersonic_small.arom"
    save_rom(hypersonic_small[0], path)
    return path


@pytest.fixture(scope="session")
def served(served_rom_file):
    """One ``aerorom serve`` process shared by the tests that do not stop or overload it."""
    from .service_helpers import ServiceProcess

    with ServiceProcess([served_rom_file]) as proc:
        yield proc


@pytest.fixture(scope="module")
def own_service(served_rom_file):
    """A service process of the module's own, for tests whose traffic (hostile, or the examples') must not reach
    the shared ``served`` one."""
    from .service_helpers import ServiceProcess

    with ServiceProcess([served_rom_file]) as proc:
        yield proc
# ---- end service & client -----------------------------------------------------------------
