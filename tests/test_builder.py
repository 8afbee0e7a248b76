"""The builder: config handling, cached and parallel full-order runs, sampling, regions."""

from __future__ import annotations

import numpy as np
import pytest

from aerorom_service.offline.builder import build_from_config, run_campaign, settled_length
from aerorom_service.offline.config import ConfigError, load_config
from aerorom_service.offline.sampling import sample_points
from aerorom_service.campaign import runner
from aerorom_service.online.evaluator import Simulation
from tests.conftest import HYPERSONIC, RICCATI

QUICK = ["sampling.n_lhs=12", "sampling.n_zero=3", "q0.num=5", "kriging.n_start=1", "unsteady.scheme='lagged'"]


def test_overrides_reach_every_section():
    cfg = load_config(HYPERSONIC, ["fom.theory='third-order'", "sampling.n_lhs=7", "box.q1=[-10.0, 10.0]",
                                   "step_response.machs=[6.0]", "rom.delta={cl=1.0, cd=2.0, cm=3.0}"])
    assert cfg.fom["theory"] == "third-order" and cfg["sampling"]["n_lhs"] == 7
    assert cfg.box["q1"] == (-10.0, 10.0) and cfg["step_response"]["machs"] == [6.0]
    assert cfg["rom"]["delta"] == {"cl": 1.0, "cd": 2.0, "cm": 3.0}


@pytest.mark.parametrize(
    "override,match",
    [
        ("nosection.x=1", "unknown section"),
        ("box.q9=[0.0, 1.0]", "not inputs of the model"),
        ("box.q1=[1.0, -1.0]", "lo <= hi"),
        ("step_response.signs=['-']", "signs"),
        ("sampling.n_lhs=-1", "must be >= 0"),
        ("fom.model='nope'", "nope"),
        ("fom.n_panels=7", "even"),
        ("kriging.corr='gauss'", "corr"),
        ("rom", "key=value"),
    ],
)
def test_bad_configs_are_refused_clearly(override, match):
    with pytest.raises(ConfigError, match=match):
        load_config(HYPERSONIC, [override])


def test_sampling_plan_covers_the_box_with_zero_amplitude_points():
    lo, hi = np.array([5.0, -60, -30, -25]), np.array([9.0, 60, 30, 25])
    x = sample_points(lo, hi, n_conditions=1, n_lhs=40, n_zero=5, seed=3)
    assert x.shape == (45, 4)
    assert np.all(x >= lo) and np.all(x <= hi)
    zero = x[40:]
    assert np.all(zero[:, 1:] == 0) and np.allclose(zero[:, 0], np.linspace(5, 9, 5))
    # a Latin hypercube: one point per stratum in every dimension
    for k in range(4):
        strata = np.floor((x[:40, k] - lo[k]) / (hi[k] - lo[k]) * 40).clip(0, 39)
        assert np.unique(strata).size == 40
    assert np.array_equal(x, sample_points(lo, hi, n_conditions=1, n_lhs=40, n_zero=5, seed=3))


def test_settled_length():
    h = np.array([5.0, 3.0, 2.5, 2.0, 2.0, 2.0])[:, None]
    assert settled_length(h, 1e-12) == 4
    assert settled_length(np.ones((7, 2)), 1e-12) == 1


def test_ramp_and_hold_matches_the_steady_solve(run_cache):
    """Sec. 2.3.3 / fig. 2.8: y_nonlin only needs the settled value, however it is reached."""
    a = run_campaign(load_config(HYPERSONIC, QUICK + [f"build.cache_dir='{run_cache}'"]))
    b = run_campaign(load_config(HYPERSONIC, QUICK + ["sampling.method='ramp'", "sampling.ramp_steps=50",
                                                      f"build.cache_dir='{run_cache}'"]))
    np.testing.assert_allclose(a.samples["fom"][1], b.samples["fom"][1], rtol=1e-9, atol=1e-12)


def test_runs_are_cached_and_parallel_runs_agree(tmp_path, monkeypatch):
    over = QUICK + [f"build.cache_dir='{tmp_path}'"]
    first = run_campaign(load_config(HYPERSONIC, over + ["build.workers=2"]))
    assert len(list(tmp_path.glob("*.npy"))) > 20

    def refuse(*a, **k):
        raise AssertionError("a cached run was run again")

    monkeypatch.setattr(runner, "execute", refuse)
    again = run_campaign(load_config(HYPERSONIC, over + ["build.workers=1"]))
    assert again.step_plus.tobytes() == first.step_plus.tobytes()
    assert again.samples["fom"][1].tobytes() == first.samples["fom"][1].tobytes()


def test_a_torn_cache_entry_is_run_again(tmp_path):
    over = QUICK + [f"build.cache_dir='{tmp_path}'"]
    first = run_campaign(load_config(RICCATI, over))
    victim = sorted(tmp_path.glob("*.npy"))[0]
    victim.write_bytes(victim.read_bytes()[:20])
    again = run_campaign(load_config(RICCATI, over))
    assert again.step_plus.tobytes() == first.step_plus.tobytes()


def test_mach_regions_give_separate_surfaces(run_cache):
    cfg = load_config(HYPERSONIC, QUICK + ["sampling.n_lhs=30", "kriging.region_edges=[7.0]",
                                           f"build.cache_dir='{run_cache}'"])
    rom, _ = build_from_config(cfg)
    cs = rom.corrections["fom"]
    assert cs.region_edges.tolist() == [5.0, 7.0, 9.0] and len(cs.surfaces[0]) == 2
    lo_pts = cs.surfaces[0][0].x_train[:, 0]
    hi_pts = cs.surfaces[0][1].x_train[:, 0]
    assert lo_pts.max() <= 7.0 and hi_pts.min() >= 7.0
    sim = Simulation(rom)
    for mach in (5.5, 8.5):
        assert np.all(np.isfinite(sim.step({"mach": mach}, [20.0, 0.0, 0.0]).outputs))


def test_progress_bar_writes_to_a_terminal_only_when_asked(capsys):
    from aerorom_service.progress import Progress

    with Progress(3, "runs", enabled=True) as bar:
        for _ in range(3):
            bar.advance()
    assert "3/3" in capsys.readouterr().err
    with Progress(3, "runs", enabled=False) as bar:
        bar.advance(3)
    assert capsys.readouterr().err == ""
