"""The seed's practices of issue 19, item 4: points near zero amplitude and sign-split f_c surfaces (sec. 3.2,
fig. 3.4), and symmetry halving the full-order runs (sec. 4.2). Analytic models only (piston theory)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from aerorom_service.fom import create_model
from aerorom_service.offline import builder
from aerorom_service.offline.config import ConfigError, load_config, reference_markdown
from aerorom_service.offline.sampling import near_zero_points
from aerorom_service.rom.formulas import correction_factor

ROOT = Path(__file__).resolve().parents[1]
MODE1 = ROOT / "examples" / "hypersonic_mode1.toml"
SMALL = ["sampling.adaptive=false", "sampling.n_lhs=8", "sampling.n_zero=2", "q0.num=3", "kriging.n_start=1",
         "unsteady.scheme='steady'", "build.workers=1", "fom.n_panels=40", "simplified.n_panels=40",
         "fom.settle=40", "simplified.settle=40"]


def _cfg(tmp_path, *more, config=MODE1):
    return load_config(config, [*SMALL, *more, f"build.cache_dir='{tmp_path}'"])


def test_new_options_default_off_and_documented():
    cfg = load_config(MODE1)
    assert cfg["sampling"]["split_sign"] is False
    assert cfg["sampling"]["n_near_zero"] == 0
    assert cfg["step_response"]["symmetry"] == "none"
    assert cfg["step_response"]["mirror_even"] == ["cd"]
    doc = reference_markdown()
    for key in ("split_sign", "n_near_zero", "near_zero", "symmetry", "mirror_even"):
        assert key in doc
    assert (ROOT / "docs" / "configuration.md").read_text() == doc


def test_near_zero_points_alternate_sides_within_the_fraction():
    lo, hi = np.array([5.0, -60.0, -30.0, 0.0]), np.array([9.0, 60.0, 30.0, 25.0])
    x = near_zero_points(lo, hi, n_conditions=1, n=6, fraction=0.05, seed=3)
    assert x.shape == (6, 4)
    np.testing.assert_allclose(x[:, 0], np.linspace(5.0, 9.0, 6))
    assert np.all(x[0::2, 1] > 0) and np.all(x[1::2, 1] < 0)
    assert np.all(np.abs(x[:, 1]) <= 0.05 * 60 + 1e-12) and np.all(np.abs(x[:, 1]) >= 0.01 * 60 - 1e-12)
    assert np.all(x[1::2, 3] == 0.0)  # a one-sided mode has no negative side: it stays at zero there
    assert near_zero_points(lo, hi, n_conditions=1, n=0).shape == (0, 4)


def test_builder_adds_the_near_zero_points(tmp_path):
    cfg = _cfg(tmp_path, "sampling.n_near_zero=4", "sampling.near_zero=0.02")
    plan = builder._campaign_specs(cfg, create_model(cfg.fom).info)
    assert len(plan["x"]) == 8 + 2 + 4
    tail = plan["x"][-4:, 1]
    assert np.all(np.abs(tail) <= 2.0 + 1e-12) and np.all(tail[0::2] > 0) and np.all(tail[1::2] < 0)
    assert len(plan["samples"]) == len(plan["x"])
    assert len(builder._campaign_specs(_cfg(tmp_path), create_model(cfg.fom).info)["x"]) == 10


def test_split_sign_build_is_refused_before_any_run(tmp_path):
    cfg = _cfg(tmp_path, "sampling.split_sign=true")
    with pytest.raises(ConfigError, match="kernel"):
        builder.build_from_config(cfg)
    assert not any(tmp_path.iterdir())  # refused before the first full-order run


def _fc_single_mode(mach: np.ndarray, d: np.ndarray, delta: float = 100.0):
    """f_c of the piston half-diamond, mode 1 alone, Ms = 8 (H[inf] = the steady unit responses)."""
    model = create_model({"model": "piston-halfdiamond", "theory": "full", "n_panels": 40})
    q = lambda v: np.array([v, 0.0, 0.0])  # noqa: E731
    up, um = (model.steady({"mach": 8.0}, q(s)) - model.steady({"mach": 8.0}, q(0.0)) for s in (1.0, -1.0))
    y_nl = np.array([model.steady({"mach": M}, q(v)) - model.steady({"mach": M}, q(0.0)) for M, v in zip(mach, d)])
    y_lin = np.maximum(d, 0)[:, None] * up + np.maximum(-d, 0)[:, None] * um
    return correction_factor(y_nl, y_lin, np.full(y_nl.shape[1], delta))


def _split_errors(near_zero: bool, machs=(7.5, 8.5)):
    """RMS f_c error (relative to the largest |f_c - 1|) at 60 held-out points, one surface and the two halves."""
    rng = np.random.default_rng(5)
    m0, m1 = machs
    Mt = np.concatenate([rng.uniform(m0, m1, 16), np.linspace(m0, m1, 4)] + ([np.linspace(m0, m1, 4)] if near_zero else []))
    dt = np.concatenate([rng.uniform(-100, 100, 16), np.zeros(4)] + ([np.array([4.0, -4.0, 4.0, -4.0])] if near_zero else []))
    x = np.stack([Mt, dt], 1)
    fc = _fc_single_mode(Mt, dt)
    xv = np.stack([rng.uniform(m0, m1, 60), rng.uniform(-100, 100, 60)], 1)
    truth = _fc_single_mode(xv[:, 0], xv[:, 1])
    kw = dict(n_start=2, seed=1, nugget=1e-10)
    one = builder.fit_surfaces(x, np.ascontiguousarray(fc.T), **kw).predict(xv)
    halves = builder.sign_split_surfaces(x, fc, nc=1, **kw)
    two = builder.predict_sign_split(halves, xv, nc=1)
    # each half interpolates its own side's points; the zero points belong to both
    for surf, side in zip(halves, (x[:, 1] >= 0, x[:, 1] <= 0)):
        np.testing.assert_allclose(surf.predict(x[side]), fc[side], rtol=0, atol=1e-9)
    scale = np.abs(truth - 1).max(0)
    return (np.sqrt(((one - truth) ** 2).mean(0)) / scale, np.sqrt(((two - truth) ** 2).mean(0)) / scale)


def test_sign_split_surfaces_need_the_near_zero_points():
    """Seed fig. 3.4 on the piston half-diamond, mode 1 alone, Mach 7.5-8.5 about Ms = 8 (measured: docs/studies/
    openfoam.md, 'The seed's practices'): f_c's drag turns at d = 0 (H+ is not -H-); two halves with the zero and
    near-zero points follow it better than one surface (cd 0.07% against 0.17% of |f_c - 1|); without the
    near-zero points the halves are far worse (their ends at zero are extrapolated)."""
    one, two = _split_errors(near_zero=True)
    assert two[1] < 0.6 * one[1], (one, two)
    _, two_bare = _split_errors(near_zero=False)
    assert np.all(two_bare > two), (two_bare, two)
    with pytest.raises(ValueError, match="single-mode"):
        builder.sign_split_surfaces(np.zeros((4, 3)), np.ones((4, 1)), nc=1)
    pos, neg = object(), object()
    with pytest.raises(AttributeError):  # predict_sign_split asks each half for its prediction
        builder.predict_sign_split((pos, neg), np.zeros((1, 2)), nc=1)


def test_flat_plate_is_its_own_mirror_and_the_half_diamond_is_not():
    """The condition of symmetry = 'mirror' on the analytic model: -step is the mirror of +step (cl, cm, gafs
    change sign, cd stays) for the flat plate (thickness 0), and not for the half-diamond."""
    S = builder.mirror_signs(("cl", "cd", "cm", "gaf1", "gaf2", "gaf3"), ["cd"])
    for thickness, mirrored in ((0.0, True), (0.025, False)):
        model = create_model({"model": "piston-halfdiamond", "thickness": thickness, "n_panels": 40, "settle": 20})
        q0 = model.steady({"mach": 7.0}, np.zeros(3))
        for mode in range(3):
            hp = model.step_response({"mach": 7.0}, mode, 1.0, 20) - q0
            hm = model.step_response({"mach": 7.0}, mode, -1.0, 20) - q0
            gap = np.abs(hm - S * hp).max() / np.abs(hp).max()
            assert (gap < 1e-9) == mirrored, (thickness, mode, gap)


def test_symmetry_halves_the_runs_and_builds_the_same_rom_on_a_flat_plate(tmp_path):
    common = ("fom.thickness=0.0", "simplified.thickness=0.0", "box.q1=[-60.0, 60.0]", "box.q2=[-30.0, 30.0]",
              "box.q3=[-25.0, 25.0]", "sampling.n_zero=1")
    full = _cfg(tmp_path / "a", *common)
    half = _cfg(tmp_path / "b", *common, "step_response.symmetry='mirror'")
    info = create_model(full.fom).info
    p_full, p_half = builder._campaign_specs(full, info), builder._campaign_specs(half, info)
    assert len(p_half["step"]) * 2 == len(p_full["step"]) and all(s.sign == 1.0 for s in p_half["step"])
    rom_f, camp_f = builder.build_from_config(full, progress=False)
    rom_h, camp_h = builder.build_from_config(half, progress=False)
    np.testing.assert_allclose(rom_h.step_minus, rom_f.step_minus, rtol=0, atol=1e-12 * np.abs(rom_f.step_minus).max())
    xh, yh = camp_h.samples["fom"]
    xf, yf = camp_f.samples["fom"]
    n_live = int(np.any(xf[:, 1:] != 0, axis=1).sum())
    assert len(xh) == len(xf) + n_live  # every non-zero point also at -d, without a run
    np.testing.assert_array_equal(xh[: len(xf)], xf)
    model = create_model(half.fom)
    mirrored = xh[len(xf):]
    exact = np.array([model.steady({"mach": r[0]}, r[1:]) for r in mirrored])
    np.testing.assert_allclose(yh[len(xf):], exact, rtol=0, atol=1e-12 * np.abs(exact).max())
    assert camp_h.provenance["symmetry"]["runs_saved"] == len(p_half["step"]) + n_live


def test_mirror_even_must_name_outputs():
    with pytest.raises(ValueError, match="mirror_even"):
        builder.mirror_signs(("cl", "cd"), ["drag"])


def test_v2_campaign_beats_the_stored_one_on_the_stored_validation_runs():
    """Issue 19 item 3 (docs/studies/openfoam.md): the campaign with unit steps at Mach 6 added and +-10-unit steps
    at Mach 8 (cd from the unit steps) rebuilds without OpenFOAM, and its ROM C beats the stored campaign's on the
    20 stored OpenFOAM runs (measured 0.95 / 2.58 / 0.88% against 2.60 / 2.84 / 2.41% mean L1 in cl / cd / cm)."""
    from aerorom_service.assess.validation import errors, read_validation_runs, simulate_cases
    from aerorom_service.campaign.campaign import read_campaign
    from aerorom_service.offline.builder import build_from_campaign

    v2 = ROOT / "examples" / "campaigns" / "openfoam_halfdiamond_v2"
    cfg = load_config(ROOT / "examples" / "openfoam_halfdiamond.toml", ["build.workers=1"])
    rom = build_from_campaign(cfg, read_campaign(v2), str(v2), progress=False)
    assert rom.step_machs.tolist() == [6.0, 8.0]
    cases, truth = read_validation_runs(ROOT / "examples" / "campaigns" / "openfoam_halfdiamond" / "validation.npz")
    l1 = errors(simulate_cases(rom, cases, variant="C"), list(truth))[0].mean(0)
    assert l1[0] < 1.5 and l1[2] < 2.0 and l1[1] < 2.84, l1
