"""State-space (ERA) realization of the step responses (service/online/statespace.py)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tools.bench.inprocess import synthetic_rom
from aerorom_service.online.convolution import SignedConvolution
from aerorom_service.online.evaluator import Simulation, SimulationOptions, step_many
from aerorom_service.online.statespace import RealizationError, realize, realize_transient, rom_realization

SS = dict(convolution="state-space")


def stepped_errors(real, step_plus, step_minus) -> list[float]:
    """Max relative step-response error of each mode and sign, measured here by pushing unit steps."""
    m, L = step_plus.shape[:2]
    N = 2 * L + 8
    errs = []
    for i in range(m):
        for sign, H in ((1.0, step_plus[i]), (-1.0, step_minus[i])):
            H = H.reshape(L, -1)
            conv = real.convolution()
            u = np.zeros(m)
            u[i] = sign
            y = np.array([conv.push(u).reshape(-1).copy() for _ in range(N)])
            want = np.concatenate([H, np.repeat(H[-1:], N - L, axis=0)])
            peak = np.abs(H).max(axis=0)
            scale = np.maximum(peak, 1e-8 * peak.max())
            errs.append(float((np.abs(y - want) / scale).max()))
    return errs


def channels(rom):
    return rom.step_plus.transpose(1, 2, 0, 3), rom.step_minus.transpose(1, 2, 0, 3)


@pytest.fixture(scope="module")
def settled_rom():
    """Three modes, three outputs, two step Machs, 60-step memory, responses with a lag and a damped oscillation."""
    return synthetic_rom(m=3, p=3, L=60, n_points=12, S=2, response="settled")


@pytest.mark.parametrize("which", ["riccati", "hypersonic"])
@pytest.mark.parametrize("tol", [1e-4, 1e-6, 1e-8])
def test_realization_reproduces_the_step_responses_within_the_bound(which, tol, request):
    rom, _ = request.getfixturevalue(which)
    real = rom_realization(rom, tol)
    assert real.met and real.error <= tol
    assert all(r.spectral_radius < 1.0 for r in real.reports)
    sp, sm = channels(rom)
    assert max(stepped_errors(real, sp, sm)) <= tol


def test_a_held_input_settles_on_the_exact_final_value(riccati):
    """Driven by input increments, the realization's final value is H[L-1] exactly: no drift on long runs."""
    rom, _ = riccati
    sp, sm = channels(rom)
    for u in (3.7, -2.1):
        conv = rom_realization(rom, 1e-4).convolution()
        for _ in range(20 * rom.memory_length):
            y = conv.push(np.array([u])).copy()
        settled = conv.settled(np.array([u]))
        assert np.abs(y - settled).max() <= 1e-13 * np.abs(settled).max()


def test_any_input_stays_within_error_times_peak_times_total_variation(riccati):
    rom, _ = riccati
    sp, sm = channels(rom)
    real = rom_realization(rom, 1e-6)
    exact, ss = SignedConvolution(sp, sm), real.convolution()
    u = 20 * np.sin(np.linspace(0, 40, 3000))[:, None] + np.random.default_rng(0).normal(size=(3000, 1))
    d = np.array([exact.push(r).copy() - ss.push(r) for r in u])
    tv = np.abs(np.diff(np.concatenate([[[0.0]], u]), axis=0)).sum()
    assert np.abs(d).max() <= real.error * np.abs(sp).max() * tv
    assert np.abs(d).max() > 0  # it is an approximation, and this test can see it


def test_tighter_tolerance_never_gives_a_larger_error(riccati, settled_rom):
    for rom in (riccati[0], settled_rom):
        sp, sm = channels(rom)
        errors, orders = [], []
        for tol in (1e-2, 1e-4, 1e-6, 1e-8):
            real = realize(sp, sm, tol)
            errors.append(real.error)
            orders.append(real.order)
        assert errors == sorted(errors, reverse=True) and orders == sorted(orders)
        assert errors[-1] < errors[0] or orders[-1] == orders[0]


def test_streaming_equals_batch_bit_for_bit_in_state_space_mode(settled_rom):
    rom = settled_rom
    rng = np.random.default_rng(3)
    n = 200
    cond = np.linspace(5.5, 8.5, n)[:, None]  # across both step Machs: blended weights
    q = rng.uniform(-40, 40, (n, 3))
    q[rng.random((n, 3)) < 0.2] = 0.0
    batch = Simulation(rom, **SS).run(cond, q)
    sim = Simulation(rom, **SS)
    steps = [sim.step({"mach": c[0]}, qq) for c, qq in zip(cond, q)]
    for field in ("outputs", "fc", "y_conv", "y_corr", "y_lin", "q0"):
        assert np.array([getattr(s, field) for s in steps]).tobytes() == getattr(batch, field).tobytes(), field
    exact = Simulation(rom).run(cond, q)
    assert np.abs(batch.y_conv - exact.y_conv).max() <= 1e-6 * np.abs(exact.y_conv).max()
    assert not np.array_equal(batch.y_conv, exact.y_conv)


@pytest.mark.parametrize("which", ["settled", "riccati", "hypersonic_small"])
def test_step_many_and_snapshots_give_the_bits_of_stepping_alone(which, request, settled_rom):
    rom = settled_rom if which == "settled" else request.getfixturevalue(which)[0]
    rng = np.random.default_rng(11)
    B = 4
    alone = [Simulation(rom, **SS) for _ in range(B)]
    together = [Simulation(rom, **SS) for _ in range(B)]
    nc, m = alone[0]._nc, alone[0]._m
    lo, hi = alone[0]._lo, alone[0]._hi
    for k in range(40):
        X = rng.uniform(lo, hi, (B, nc + m))
        X[:, nc:][rng.random((B, m)) < 0.3] = 0.0
        res = step_many(together, X)
        for b in range(B):
            r = alone[b].step(X[b, :nc], X[b, nc:])
            got = res.result(b, together[b].n)
            for f in ("outputs", "y_conv", "y_lin", "fc", "y_corr", "q0", "weights"):
                assert getattr(got, f).tobytes() == getattr(r, f).tobytes(), (f, b)
        if k == 20:  # resume one run from a snapshot
            snap = together[0].state()
            together[0] = Simulation(rom, **SS)
            together[0].load_state(snap)
    with pytest.raises(ValueError, match="shape"):  # an exact-convolution state does not fit
        Simulation(rom, **SS).load_state(Simulation(rom).state())


def test_the_served_session_steps_and_batches_in_state_space_mode(settled_rom):
    from aerorom_client import protocol as P
    from aerorom_service.serve.registry import RomEntry
    from aerorom_service.serve.session import ServedSession, step_batch

    entry = RomEntry(id="settled", rom=settled_rom, source="<test>")
    opts = dict(P.OPEN_OPTIONS, convolution="state-space")
    sessions = [ServedSession(f"s{k}", "c", entry, opts) for k in range(3)]
    refs = [Simulation(settled_rom, **SS) for _ in range(3)]
    rng = np.random.default_rng(5)
    for i in range(10):
        items = []
        for s in sessions:
            q = rng.uniform(-40, 40, 3).tolist()
            items.append((s, P.encode(P.step_request(i + 1, float(i), [7.0], q)), q))
        replies = [P.decode(r) for r in step_batch([it[:2] for it in items])] if i % 2 else \
            [P.decode(s.handle_step(p)) for s, p, _ in items]
        for ref, (_, _, q), r in zip(refs, items, replies):
            want = ref.step([7.0], q)
            assert np.array(r["outputs"]).tobytes() == want.outputs.tobytes()
            assert np.array(r["y_conv"]).tobytes() == want.y_conv.tobytes()
    twin = ServedSession("twin", "c", entry, opts)
    twin.restore(P.decode(sessions[0].snapshot()))
    q = [1.0, -2.0, 3.0]
    a = P.decode(twin.handle_step(P.encode(P.step_request(11, 10.0, [7.0], q))))
    b = P.decode(sessions[0].handle_step(P.encode(P.step_request(11, 10.0, [7.0], q))))
    assert a["outputs"] == b["outputs"]


def random_lti_step_response(rng, n_real: int, n_pair: int, C: int, L: int) -> np.ndarray:
    """Step response (L, C) of a random stable system: n_real real poles, n_pair complex pairs, |lambda| <= 0.9."""
    k = np.arange(L - 1)[:, None]
    h = np.zeros((L, C))
    h[0] = rng.normal(size=C)
    for lam in rng.uniform(-0.9, 0.9, n_real):
        h[1:] += rng.normal(size=C) * lam**k
    for _ in range(n_pair):
        lam = rng.uniform(0.2, 0.9) * np.exp(1j * rng.uniform(0.05, np.pi - 0.05))
        h[1:] += 2 * np.real((rng.normal(size=C) + 1j * rng.normal(size=C)) * lam**k)
    return np.cumsum(h, axis=0)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), n_real=st.integers(0, 3), n_pair=st.integers(0, 2), C=st.integers(1, 3))
def test_era_recovers_a_random_stable_lti_system_to_rounding(seed, n_real, n_pair, C):
    rng = np.random.default_rng(seed)
    n_real = max(n_real, 1 - n_pair)
    H = random_lti_step_response(rng, n_real, n_pair, C, 260)  # settled to 0.9^260 ~ 1e-12
    fit = realize_transient(H, 1e-10)
    assert fit.error <= 1e-10 and fit.order <= n_real + 2 * n_pair and fit.spectral_radius < 1
    Hm = -0.5 * H  # a different "-" response: two systems for the mode
    real = realize(H[None], Hm[None], 1e-10)
    assert real.error <= 1e-10 and max(stepped_errors(real, H[None], Hm[None])) <= 1e-10


def test_a_bound_that_cannot_be_met_is_an_error_naming_the_mode():
    rom = synthetic_rom(m=2, p=2, L=200, n_points=10)  # responses cut off before they settle
    sp, sm = channels(rom)
    with pytest.raises(RealizationError, match=r"mode 0 \(\+ step\).*within 1e-06.*relative error"):
        realize(sp, sm, 1e-6)
    loose = realize(sp, sm, 1e-6, strict=False)
    assert not loose.met and loose.error > 1e-6 and all(not r.met for r in loose.reports)
    with pytest.raises(ValueError, match="mode 0"):
        Simulation(rom, convolution="state-space")


def test_options_are_checked():
    for bad in (dict(convolution="fir"), dict(realization_tol=0.0), dict(realization_tol=2.0),
                dict(realization_max_order=0)):
        with pytest.raises(ValueError):
            SimulationOptions(**bad)
    assert SimulationOptions().convolution == "exact"


def test_the_benchmark_compares_both_ways_and_reports_the_error():
    from tools.bench import inprocess

    rows = inprocess.realization_study(lengths=(30, 90), n_steps=40)
    assert [r["L"] for r in rows] == [30, 90]
    for r in rows:
        assert r["error"] <= 1e-6 and r["run_rel_diff"] <= 1e-6 and r["order"] > 0
        assert all(r[k] > 0 for k in ("push_exact_us", "push_ss_us", "step_exact_us", "step_ss_us"))
    cut = inprocess.unsettled_realization(L=120)
    assert not cut["met"] and cut["error"] > cut["tol"]
