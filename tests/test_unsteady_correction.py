"""Unsteady-aware correction factors (service/online/unsteady_correction.py): steady limit, causality, batch."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from aerorom_service.offline.config import ConfigError, load_config
from aerorom_service.fit.kriging import refit_with_theta
from aerorom_service.fom import create_model
from aerorom_service.assess.metrics import l1_error
from aerorom_service.online.evaluator import Simulation, SimulationOptions, step_many
from aerorom_service.online.unsteady_correction import lag_functions, resolve_scheme
from aerorom_service.rom.unsteady import ResidualSet, UnsteadyCorrection
from aerorom_service.rom.file import content_hash, rom_bytes, rom_from_bytes
from tests.conftest import RICCATI, build

SMALL_AUGMENTED = ["unsteady.scheme='augmented'", "unsteady.omega=[0.2, 3.0]", "unsteady.n_runs=6",
                   "unsteady.n_steps=400", "unsteady.n_points=60", "sampling.n_lhs=10", "kriging.n_start=1",
                   "unsteady.n_start=1", "unsteady.select=false"]


def appendix_d_input(n: int, amplitude: float = 25.0) -> np.ndarray:
    t = (np.arange(n) + 1) * 0.01
    return (amplitude * (1 - np.cos(2 * np.pi * 0.1 * t)))[:, None]


@pytest.fixture(scope="module")
def riccati_augmented(run_cache):
    """alpha = 2 (memory L ~ 1000 steps), 'augmented' from six short training runs."""
    rom, _ = build(RICCATI, ["fom.alpha=2.0", *SMALL_AUGMENTED], run_cache)
    return rom


@pytest.fixture(scope="module")
def riccati_linear_augmented(run_cache):
    rom, campaign = build(RICCATI, ["fom.eps=0.0", "rom.delta=100.0", *SMALL_AUGMENTED], run_cache)
    return rom, campaign


@pytest.fixture(scope="module")
def lagging_multi_mach(hypersonic_small):
    """hypersonic_small (two step Machs, blending) with first-order-lag step responses and residual surfaces
    on made-up data: not physical, but every code path of both schemes (live lags, blend, both signs)."""
    rom, _ = hypersonic_small
    S, m, _, p = rom.step_plus.shape
    L = 24
    rise = 1.0 - np.exp(-np.arange(1, L + 1) / (3.0 + np.arange(m)[:, None]))  # (m, L), slower per mode
    rise[:, -1] = 1.0
    plus = np.ascontiguousarray(rom.step_plus[:, :, -1:, :] * rise[None, :, :, None])
    minus = np.ascontiguousarray(rom.step_minus[:, :, -1:, :] * rise[None, :, :, None])
    base = replace(rom, step_plus=plus, step_minus=minus, unsteady=None)
    hp, hm = lag_functions(plus, minus)
    rng = np.random.default_rng(3)
    d_z = 1 + 3 * m
    lo = np.r_[rom.box_lo, -5.0 * np.ones(m), -1e5 * np.ones(m)]
    hi = np.r_[rom.box_hi, 5.0 * np.ones(m), 1e5 * np.ones(m)]
    residuals = {}
    for key, cs in rom.corrections.items():
        R = cs.region_edges.size - 1
        z = rng.uniform(lo, hi, (30, d_z))
        surf = refit_with_theta(np.full(d_z, 0.5), z, 1e-3 * rng.standard_normal((p, 30)))
        residuals[key] = ResidualSet(surfaces=tuple(tuple(surf for _ in range(R)) for _ in range(S)), z_lo=lo, z_hi=hi)
    lagged = replace(base, unsteady=UnsteadyCorrection("lagged", hp, hm))
    augmented = replace(base, unsteady=UnsteadyCorrection("augmented", hp, hm, ("lag", "rate"), residuals))
    anchored = replace(base, unsteady=UnsteadyCorrection("augmented", hp, hm, ("lag", "rate"),
                                                         anchored_residuals(residuals, rom, rng, p)))
    per_output = replace(anchored, unsteady=replace(anchored.unsteady, output_schemes=PER_OUTPUT[:p]))
    keep = np.zeros((S, len(rom.corrections["fom"].surfaces[0]), p), dtype=bool)
    keep[0, :, ::2] = True  # at step Mach 6 the even outputs keep the seed's K(q)
    keep_seed = replace(per_output, unsteady=replace(per_output.unsteady, residuals={
        k: replace(v, anchor_keep_seed=keep) for k, v in per_output.unsteady.residuals.items()}))
    out = {}
    for name, r in (("steady", base), ("lagged", lagged), ("augmented", augmented), ("anchored", anchored),
                    ("per_output", per_output), ("keep_seed", keep_seed)):
        r = r.validate()
        out[name] = replace(r, content_hash=content_hash(r))
    return out


PER_OUTPUT = ("augmented", "steady", "lagged", "augmented", "lagged", "steady")


def anchored_residuals(residuals, rom, rng, p, B=None):
    """``residuals`` in the anchored form: A surfaces (over z without Mach) at step Mach 6 for s = 0, so Mach 6
    sees A only and Mach >= 7 (taper 0.25 of width 4) A + B; ``B`` replaces the B surfaces if given."""
    out = {}
    S = rom.step_machs.size
    for key, rs in residuals.items():
        R = len(rs.surfaces[0])
        d_a = rs.z_lo.size - 1
        za = rng.uniform(np.delete(rs.z_lo, 0), np.delete(rs.z_hi, 0), (30, d_a))
        surf_a = refit_with_theta(np.full(d_a, 0.5), za, 1e-3 * rng.standard_normal((p, 30)))
        am, aw = np.full((S, R), np.nan), np.full((S, R), np.nan)
        am[0, :], aw[0, :] = 6.0, 4.0
        out[key] = replace(rs, anchors=tuple(tuple(surf_a if s == 0 else None for _ in range(R)) for s in range(S)),
                           anchor_mach=am, anchor_width=aw, anchor_taper=0.25, mach_index=0,
                           **({} if B is None else {"surfaces": B}))
    return out


def hypersonic_rows(rng, n):
    X = np.empty((n, 4))
    X[:, 0] = rng.uniform(5.0, 9.0, n)
    X[:, 1:] = rng.uniform([-70, -35, -30], [70, 35, 30], (n, 3))
    return X


# -- the lag functions -------------------------------------------------------------------------
@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 10_000), L=st.integers(1, 30), p=st.integers(1, 4))
def test_lag_functions_are_nondecreasing_in_the_unit_interval_and_end_at_one(seed, L, p):
    rng = np.random.default_rng(seed)
    plus = rng.standard_normal((2, 3, L, p)) * rng.uniform(0.1, 10.0, p)
    minus = rng.standard_normal((2, 3, L, p))
    for h in lag_functions(plus, minus):
        assert h.shape == (2, 3, L)
        assert np.all((h >= 0.0) & (h <= 1.0)) and np.all(h[..., -1] == 1.0)
        assert np.all(np.diff(h[..., 1:], axis=-1) >= 0.0) and np.all(h[..., 0] <= h[..., min(1, L - 1)])


def test_a_first_order_rise_is_its_own_lag_and_an_impulse_is_dropped():
    j = np.arange(1, 41)
    rise = 1.0 - np.exp(-j / 6.0)
    rise[-1] = 1.0
    step = np.stack([rise * 2.0, rise * -0.5], axis=-1)[None, None]  # two outputs, one shape
    h, _ = lag_functions(step, -step)
    np.testing.assert_allclose(h[0, 0], rise, rtol=1e-14)
    for first in (17.0, -19.0):  # piston theory: the grid-velocity impulse, then settled
        imp = np.array([first, 1.0])[None, None, :, None]
        h, _ = lag_functions(imp, -imp)
        assert h.tolist() == [[[1.0, 1.0]]]


def test_a_rom_without_lag_runs_the_seed_form_exactly(hypersonic_small):
    """Piston theory has no memory past the impulse: 'lagged' is the seed's form, bit for bit."""
    rom, _ = hypersonic_small
    assert resolve_scheme(rom, "lagged", "fom", False) is None
    X = hypersonic_rows(np.random.default_rng(1), 50)
    a = Simulation(rom, fc_scheme="steady").run(X[:, :1], X[:, 1:])
    b = Simulation(rom, fc_scheme="lagged").run(X[:, :1], X[:, 1:])
    assert a.outputs.tobytes() == b.outputs.tobytes()


# -- steady limit ---------------------------------------------------------------------------------
@settings(max_examples=8, deadline=None)
@given(hold=st.floats(0.0, 50.0), ramp=st.integers(1, 300))
def test_a_held_input_after_settling_gives_the_seed_fc_bit_for_bit(riccati_augmented, hold, ramp):
    rom = riccati_augmented
    L = rom.memory_length
    x = np.r_[np.linspace(0.0, hold, ramp + 1)[1:], np.full(L + 3, hold)][:, None]
    seed = Simulation(rom, fc_scheme="steady").run(None, x)
    for scheme in ("lagged", "augmented"):
        res = Simulation(rom, fc_scheme=scheme).run(None, x)
        assert res.fc[-3:].tobytes() == seed.fc[-3:].tobytes(), scheme
        assert res.outputs[-3:].tobytes() == seed.outputs[-3:].tobytes(), scheme
        if ramp > 1 and hold > 1.0:
            assert not np.array_equal(res.fc[:ramp], seed.fc[:ramp]), scheme  # it does differ while moving


def test_held_inputs_on_a_multi_mach_rom_give_the_seed_fc(lagging_multi_mach):
    rng = np.random.default_rng(4)
    row = hypersonic_rows(rng, 1)
    X = np.repeat(row, 60, axis=0)
    X[:20, 1:] *= np.linspace(0.0, 1.0, 20)[:, None]
    seed = Simulation(lagging_multi_mach["steady"]).run(X[:, :1], X[:, 1:])
    for scheme in ("lagged", "augmented", "anchored", "per_output", "keep_seed"):
        res = Simulation(lagging_multi_mach[scheme]).run(X[:, :1], X[:, 1:])
        assert res.fc[-5:].tobytes() == seed.fc[-5:].tobytes(), scheme
        assert not np.array_equal(res.fc[:20], seed.fc[:20]), scheme


def test_a_linear_system_has_fc_one_under_every_scheme(riccati_linear, riccati_linear_augmented):
    x = np.r_[appendix_d_input(700), np.zeros((50, 1)), np.linspace(0, 50, 200)[:, None]]
    for rom, scheme in ((riccati_linear[0], "lagged"), (riccati_linear_augmented[0], "augmented")):
        res = Simulation(rom, fc_scheme=scheme).run(None, x)
        np.testing.assert_allclose(res.fc, 1.0, rtol=0, atol=1e-8)
        truth = create_model(riccati_linear[1].provenance["fom"]["settings"]).simulate({}, x)
        np.testing.assert_allclose(res.outputs, truth, rtol=0, atol=1e-7 * np.abs(truth).max())


# -- causality, streaming, batch, state -----------------------------------------------------------------
@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 80),
       scheme=st.sampled_from(["lagged", "augmented", "anchored", "per_output", "keep_seed"]))
def test_a_step_does_not_depend_on_later_inputs(lagging_multi_mach, seed, k, scheme):
    rng = np.random.default_rng(seed)
    X = hypersonic_rows(rng, 90)
    Y = X.copy()
    Y[k:] = hypersonic_rows(rng, 90 - k)
    rom = lagging_multi_mach[scheme]
    a = Simulation(rom).run(X[:, :1], X[:, 1:])
    b = Simulation(rom).run(Y[:, :1], Y[:, 1:])
    assert a.outputs[:k].tobytes() == b.outputs[:k].tobytes()
    assert a.fc[:k].tobytes() == b.fc[:k].tobytes()


def test_causal_on_the_circuit(riccati_augmented):
    x = appendix_d_input(1500)
    y = x.copy()
    y[700:] = 50.0 - y[700:]
    for scheme in ("lagged", "augmented"):
        a = Simulation(riccati_augmented, fc_scheme=scheme).run(None, x).outputs
        b = Simulation(riccati_augmented, fc_scheme=scheme).run(None, y).outputs
        assert a[:700].tobytes() == b[:700].tobytes() and not np.array_equal(a[700:], b[700:])


@settings(max_examples=15, deadline=None)
@given(B=st.integers(1, 6), seed=st.integers(0, 10_000), scheme=st.sampled_from(["lagged", "augmented", "anchored", "per_output", "keep_seed"]),
       blend=st.sampled_from(["1", "2"]), policy=st.sampled_from(["clamp", "extrapolate"]))
def test_streaming_equals_run_equals_batch_bit_for_bit(lagging_multi_mach, B, seed, scheme, blend, policy):
    rom = lagging_multi_mach[scheme]
    rng = np.random.default_rng(seed)
    kw = dict(blend=blend, out_of_box=policy)
    n = 40  # past the lag buffer's fold (L = 24)
    Xs = [hypersonic_rows(rng, n) for _ in range(B)]
    for X in Xs:
        X[rng.random(n) < 0.3, 0] = 6.0  # exactly on a step Mach: the single-weight path
        X[:, 1:][rng.random((n, 3)) < 0.2] = 0.0
    batch = [Simulation(rom, **kw).run(X[:, :1], X[:, 1:]) for X in Xs]
    alone = [Simulation(rom, **kw) for _ in range(B)]
    together = [Simulation(rom, **kw) for _ in range(B)]
    for i in range(n):
        res = step_many(together, np.stack([X[i] for X in Xs]))
        for b in range(B):
            r = alone[b].step(Xs[b][i, :1], Xs[b][i, 1:])
            got = res.result(b, together[b].n)
            for f in ("outputs", "fc", "y_corr"):
                assert getattr(got, f).tobytes() == getattr(r, f).tobytes(), (f, b, i)
                assert getattr(r, f).tobytes() == getattr(batch[b], f)[i].tobytes(), (f, b, i)


def test_batch_equals_streaming_on_a_long_memory(riccati_augmented):
    x = appendix_d_input(1200)
    for scheme in ("lagged", "augmented"):
        ref = [Simulation(riccati_augmented, fc_scheme=scheme).run(None, x * a).outputs for a in (1.0, 0.5, 0.2)]
        sims = [Simulation(riccati_augmented, fc_scheme=scheme) for _ in range(3)]
        got = np.array([step_many(sims, np.array([[v], [0.5 * v], [0.2 * v]])).rows[:, 0, 0] for v in x[:, 0]])
        for j in range(3):
            assert got[:, j].tobytes() == ref[j][:, 0].tobytes(), (scheme, j)


def test_a_snapshot_resumes_bit_for_bit(riccati_augmented):
    x = appendix_d_input(1600)
    for scheme in ("lagged", "augmented"):
        whole = Simulation(riccati_augmented, fc_scheme=scheme).run(None, x).outputs
        first = Simulation(riccati_augmented, fc_scheme=scheme)
        first.run(None, x[:900])
        st = first.state()
        assert {"unsteady_lags", "unsteady_prev"} <= set(st)
        second = Simulation(riccati_augmented, fc_scheme=scheme)
        second.load_state(st)
        assert second.run(None, x[900:]).outputs.tobytes() == whole[900:].tobytes()
        with pytest.raises(ValueError, match="unsteady"):
            Simulation(riccati_augmented, fc_scheme=scheme).load_state({k: st[k] for k in ("lags", "n")})


# -- selection, files, configuration ----------------------------------------------------------------
def test_scheme_selection_and_its_errors(riccati_linear, riccati_augmented):
    rom, _ = riccati_linear
    with pytest.raises(ValueError, match="fc_scheme"):
        SimulationOptions(fc_scheme="unsteady")
    with pytest.raises(ValueError, match="residual surfaces for correction set 'fom'"):
        Simulation(rom, fc_scheme="augmented")
    assert Simulation(riccati_augmented).fc_scheme == "augmented"  # the ROM's own scheme by default
    assert Simulation(riccati_augmented, fc_scheme="steady").fc_scheme is None
    assert Simulation(riccati_augmented, variant="linear").fc_scheme is None
    no_scheme = replace(rom, unsteady=None)
    assert Simulation(no_scheme).fc_scheme is None  # a ROM file without a scheme: the seed's form
    assert Simulation(no_scheme, fc_scheme="lagged").fc_scheme == "lagged"  # derived from its step responses


def test_rom_files_keep_the_scheme_and_old_files_load_as_the_seed_form(riccati_augmented, riccati):
    loaded = rom_from_bytes(rom_bytes(riccati_augmented))
    assert loaded.unsteady.scheme == "augmented" and loaded.content_hash == riccati_augmented.content_hash
    x = appendix_d_input(600)
    assert Simulation(loaded).run(None, x).outputs.tobytes() == Simulation(riccati_augmented).run(None, x).outputs.tobytes()
    old = replace(riccati[0], unsteady=None, provenance={})
    old = replace(old, content_hash=content_hash(old))
    import io
    import json
    import zipfile

    manifest = json.loads(zipfile.ZipFile(io.BytesIO(rom_bytes(old))).read("manifest.json"))
    assert "unsteady_correction" not in manifest and not any(k.startswith("unsteady/") for k in manifest["arrays"])
    back = rom_from_bytes(rom_bytes(old))
    assert back.unsteady is None and back.content_hash == old.content_hash
    assert Simulation(back).run(None, x).outputs.tobytes() == Simulation(old, fc_scheme="steady").run(None, x).outputs.tobytes()


def test_a_manifest_scheme_that_does_not_fit_is_refused(riccati_augmented):
    bad = replace(riccati_augmented, unsteady=replace(riccati_augmented.unsteady,
                                                      lag_plus=riccati_augmented.unsteady.lag_plus[..., :-1]))
    with pytest.raises(ValueError, match="lag_plus"):
        bad.validate()


def test_augmented_needs_its_training_frequencies():
    with pytest.raises(ConfigError, match="omega"):
        load_config(RICCATI, ["unsteady.scheme='augmented'", "unsteady.omega=[]"])
    with pytest.raises(ConfigError, match="omega"):
        load_config(RICCATI, ["unsteady.omega=[3.0, 1.0]"])
    assert load_config(RICCATI)["unsteady"]["scheme"] == "augmented"  # the shipped config
    raw = load_config(RICCATI).as_dict()
    raw.pop("unsteady")
    assert load_config(raw)["unsteady"]["scheme"] == "lagged"  # the default of a config without the section


# -- what it is for ---------------------------------------------------------------------------------
def test_lagged_more_than_halves_the_appendix_d_error_at_alpha_half(run_cache):
    """App. D: alpha = 0.5, the seed's form is past 30% L1; the lag-consistent lookup cuts it by more than half."""
    rom, campaign = build(RICCATI, ["fom.alpha=0.5", "unsteady.scheme='lagged'"], run_cache)
    x = appendix_d_input(3000)
    truth = create_model(campaign.provenance["fom"]["settings"]).simulate({}, x)
    seed = float(l1_error(Simulation(rom, fc_scheme="steady").run(None, x).outputs, truth)[0])
    lagged = float(l1_error(Simulation(rom).run(None, x).outputs, truth)[0])
    assert seed > 25.0 and lagged < 0.5 * seed, (seed, lagged)


def test_a_served_session_snapshot_carries_the_scheme_state(riccati_augmented):
    """--snapshot-dir resume: the session snapshot (msgpack) restores the lag filters too, bit for bit."""
    from aerorom_client import protocol as P
    from aerorom_service.serve.registry import RomEntry
    from aerorom_service.serve.session import ServedSession

    entry = RomEntry("riccati", riccati_augmented, "<test>")
    opts = {"variant": "corrected", "blend": "1", "out_of_box": "clamp", "fc_variance": False}
    x = appendix_d_input(1300)
    a = ServedSession("s1", "c", entry, opts)
    ref = [a.sim.step(None, v).outputs.tobytes() for v in x]
    b = ServedSession("s2", "c", entry, opts)
    for v in x[:800]:
        b.sim.step(None, v)
    c = ServedSession("s2", "c", entry, opts)
    c.restore(P.decode(b.snapshot(), 1 << 30))
    assert [c.sim.step(None, v).outputs.tobytes() for v in x[800:]] == ref[800:]


def test_an_augmented_rom_runs_sets_without_residuals_lagged(lagging_multi_mach):
    rom = lagging_multi_mach["augmented"]
    only_fom = replace(rom, unsteady=replace(rom.unsteady, residuals={"fom": rom.unsteady.residuals["fom"]}))
    assert Simulation(only_fom).fc_scheme == "augmented"
    assert Simulation(only_fom, variant="B").fc_scheme == "lagged"
    with pytest.raises(ValueError, match="correction set 'simplified'"):
        Simulation(only_fom, variant="B", fc_scheme="augmented")


def test_anchored_residuals_see_only_the_anchor_surface_at_the_step_mach(lagging_multi_mach):
    """E = A + psi B: at the step Mach (psi = 0) the B surfaces do not matter; from the taper on they do, fully."""
    rom = lagging_multi_mach["anchored"]
    rng = np.random.default_rng(11)
    p = rom.step_plus.shape[-1]
    rs = rom.unsteady.residuals["fom"]
    d_z = rs.z_lo.size
    z = rng.uniform(rs.z_lo, rs.z_hi, (30, d_z))
    other_b = refit_with_theta(np.full(d_z, 0.5), z, 1e-2 * rng.standard_normal((p, 30)))
    grid = tuple(tuple(other_b for _ in row) for row in rs.surfaces)
    swapped = replace(rom, unsteady=replace(rom.unsteady, residuals={
        k: replace(v, surfaces=grid) for k, v in rom.unsteady.residuals.items()}))
    X = hypersonic_rows(rng, 80)
    for mach, same in ((6.0, True), (6.5, False), (7.0, False)):
        X[:, 0] = mach
        a = Simulation(rom, blend="2").run(X[:, :1], X[:, 1:]).fc
        b = Simulation(swapped, blend="2").run(X[:, :1], X[:, 1:]).fc
        assert np.array_equal(a, b) == same, mach  # on step Mach 6 only s = 0 is evaluated
    assert rs.taper(0, 0, 6.0) == 0.0 and rs.taper(0, 0, 7.0) == 1.0 and rs.taper(0, 0, 5.0) == 1.0
    assert 0.0 < rs.taper(0, 0, 6.5) < 1.0


def test_anchored_residuals_survive_the_rom_file_bit_for_bit(lagging_multi_mach):
    rom = lagging_multi_mach["anchored"]
    back = rom_from_bytes(rom_bytes(rom))
    assert back.content_hash == rom.content_hash and back.unsteady.residuals["fom"].anchors[1][0] is None
    X = hypersonic_rows(np.random.default_rng(5), 60)
    assert Simulation(back).run(X[:, :1], X[:, 1:]).outputs.tobytes() == \
        Simulation(rom).run(X[:, :1], X[:, 1:]).outputs.tobytes()


# -- per-output schemes ---------------------------------------------------------------------------------
def test_each_output_gets_the_bits_of_its_own_scheme(lagging_multi_mach):
    rom = lagging_multi_mach["per_output"]
    chosen = rom.unsteady.output_schemes
    assert len(set(chosen)) == 3
    X = hypersonic_rows(np.random.default_rng(9), 70)
    got = Simulation(rom).run(X[:, :1], X[:, 1:])
    for k, sch in enumerate(chosen):
        ref = Simulation(rom, fc_scheme=sch).run(X[:, :1], X[:, 1:])
        assert got.outputs[:, k].tobytes() == ref.outputs[:, k].tobytes(), (k, sch)
        assert got.fc[:, k].tobytes() == ref.fc[:, k].tobytes(), (k, sch)
    assert rom_from_bytes(rom_bytes(rom)).unsteady.output_schemes == chosen
    var = Simulation(rom, fc_variance=True).run(X[:, :1], X[:, 1:]).fc_variance
    for k, sch in enumerate(chosen):  # the seed surface's variance where each output looks f_c up
        ref = Simulation(rom, fc_scheme=sch, fc_variance=True).run(X[:, :1], X[:, 1:]).fc_variance
        assert var[:, k].tobytes() == ref[:, k].tobytes(), (k, sch)
    # without residual surfaces for the set (variant B here), 'augmented' outputs run 'lagged'
    only_fom = replace(rom, unsteady=replace(rom.unsteady, residuals={"fom": rom.unsteady.residuals["fom"]}))
    assert Simulation(only_fom, variant="B").output_schemes == tuple(
        "lagged" if c == "augmented" else c for c in chosen)
    with pytest.raises(ValueError, match="output schemes"):
        replace(rom, unsteady=replace(rom.unsteady, output_schemes=("augmented",))).validate()


def test_the_build_chooses_per_output_on_held_out_runs(run_cache):
    over = [o for o in SMALL_AUGMENTED if not o.startswith("unsteady.select")] + ["fom.alpha=0.5",
                                                                                 "unsteady.check_runs=3"]
    rom, _ = build(RICCATI, over, run_cache)
    sel = rom.provenance["unsteady"]["selection"]
    mean = np.array([sel["mean_l1"][s] for s in ("steady", "lagged", "augmented")])
    assert sel["check_runs"] == 3 and mean.shape == (3, 1)
    best = ("steady", "lagged", "augmented")[int(np.argmin(mean[:, 0]))]
    assert sel["output_schemes"] == [best] and mean[0, 0] > min(mean[1, 0], mean[2, 0])  # memory: steady loses
    assert rom.unsteady.scheme == "augmented"
    x = appendix_d_input(800)
    assert Simulation(rom).run(None, x).outputs.tobytes() == Simulation(rom, fc_scheme=best).run(None, x).outputs.tobytes()


def test_augmented_results_converge_in_delta_like_the_seed_form(run_cache):
    """App. C for the residual surfaces: past the range of Q, what delta changes shrinks like range / delta."""
    x = appendix_d_input(600)
    outs = []
    for delta in (1e4, 1e6):
        rom, _ = build(RICCATI, ["fom.alpha=2.0", *SMALL_AUGMENTED, f"rom.delta={delta}"], run_cache)
        outs.append(Simulation(rom, fc_scheme="augmented").run(None, x).outputs)
    span = np.ptp(outs[0])
    assert 0.0 < np.abs(outs[0] - outs[1]).max() < 0.5 * span * (span / 1e4)


def test_outputs_that_keep_the_seed_form_at_a_step_mach_get_its_bits_there_and_the_default_away(lagging_multi_mach):
    rom, ref = lagging_multi_mach["keep_seed"], lagging_multi_mach["per_output"]
    keep = rom.unsteady.residuals["fom"].anchor_keep_seed[0, 0]
    X = hypersonic_rows(np.random.default_rng(12), 60)
    for mach in (6.0, 6.5, 7.0, 8.0):
        X[:, 0] = mach
        got = Simulation(rom).run(X[:, :1], X[:, 1:]).fc
        own = Simulation(ref).run(X[:, :1], X[:, 1:]).fc
        seed = Simulation(rom, fc_scheme="steady").run(X[:, :1], X[:, 1:]).fc
        if mach == 6.0:  # psi = 0 on the step Mach: the seed's value, bit for bit
            assert got[:, keep].tobytes() == seed[:, keep].tobytes()
            assert got[:, ~keep].tobytes() == own[:, ~keep].tobytes()
        elif mach >= 7.0:  # past the taper, and at the other step Mach: the ROM's default unchanged
            assert got.tobytes() == own.tobytes(), mach
        else:
            assert not np.array_equal(got[:, keep], own[:, keep]) and not np.array_equal(got[:, keep], seed[:, keep])
    X[:, 0] = 6.0  # an explicit scheme runs pure
    assert Simulation(rom, fc_scheme="augmented").run(X[:, :1], X[:, 1:]).fc.tobytes() == \
        Simulation(ref, fc_scheme="augmented").run(X[:, :1], X[:, 1:]).fc.tobytes()
    assert rom_from_bytes(rom_bytes(rom)).unsteady.residuals["fom"].anchor_keep_seed.tolist() == \
        rom.unsteady.residuals["fom"].anchor_keep_seed.tolist()


@pytest.mark.parametrize("field, value", [
    ("anchor_mach", 5), ("anchor_mach", [["x"]]), ("anchors", [[{"a": 1}]]), ("anchors", 3),
    ("anchor_keep_seed", [[["yes"]]]), ("anchor_keep_seed", [[[True], [True, False]]]), ("mach_index", "a"),
    ("surfaces", [[None]]), ("anchor_taper", "wide")])
def test_malformed_anchored_manifest_entries_are_refused_as_the_loader_expects(lagging_multi_mach, field, value):
    """The ROM loader turns KeyError, TypeError and ValueError into a refused file (rom/file.py); nothing else
    may escape, and nothing loads."""
    uc = lagging_multi_mach["keep_seed"].unsteady
    entry, arrays = uc.manifest(), uc.to_arrays()
    entry["residuals"]["fom"][field] = value
    with pytest.raises((KeyError, TypeError, ValueError)):
        back = UnsteadyCorrection.from_manifest(entry, arrays)
        back.validate(lagging_multi_mach["keep_seed"])


def test_malformed_output_schemes_are_refused(lagging_multi_mach):
    uc = lagging_multi_mach["per_output"].unsteady
    for bad in ("augmented", [1, 2], ["bogus"] * len(uc.output_schemes)):
        entry = {**uc.manifest(), "output_schemes": bad}
        with pytest.raises((KeyError, TypeError, ValueError)):
            UnsteadyCorrection.from_manifest(entry, uc.to_arrays()).validate(lagging_multi_mach["per_output"])


def test_cutting_a_rom_to_one_step_mach_keeps_its_anchored_scheme_consistent(lagging_multi_mach):
    rom = lagging_multi_mach["keep_seed"]
    for idx in ([0], [1], [1, 0]):
        uc = rom.unsteady.at_step_machs(idx)
        rs = uc.residuals["fom"]
        assert len(rs.surfaces) == len(rs.anchors) == rs.anchor_mach.shape[0] == rs.anchor_keep_seed.shape[0] == len(idx)
        assert uc.lag_plus.shape[0] == len(idx)
        assert [a is None for a in rs.anchors[0]] == [a is None for a in rom.unsteady.residuals["fom"].anchors[idx[0]]]
