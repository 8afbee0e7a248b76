"""The sign-aware convolution (seed sec. 2.2, method.md sec. 1)."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from aerorom_service.online.convolution import SignedConvolution

finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False)


def duhamel(u: np.ndarray, H: np.ndarray) -> np.ndarray:
    """The discrete Duhamel sum written out: y[n] = sum_k (u[k] - u[k-1]) H[n-k], H held past its end."""
    N, L = len(u), len(H)
    up = np.concatenate([[0.0], u])
    y = np.zeros(N)
    for n in range(1, N + 1):
        for k in range(1, n + 1):
            j = min(n - k, L - 1)
            y[n - 1] += (up[k] - up[k - 1]) * H[j]
    return y


def stream(conv: SignedConvolution, u: np.ndarray) -> np.ndarray:
    return np.array([conv.push(row).copy() for row in u])


@settings(max_examples=60, deadline=None)
@given(
    H=arrays(np.float64, st.integers(1, 12), elements=finite),
    u=arrays(np.float64, st.integers(1, 40), elements=finite),
)
def test_linear_superposition_equals_duhamel_sum(H, u):
    """With H- = -H+ the sign split is plain linear convolution (eq. 2.6)."""
    conv = SignedConvolution(H[None, :, None], -H[None, :, None])
    y = stream(conv, u[:, None])[:, 0]
    np.testing.assert_allclose(y, duhamel(u, H), rtol=1e-9, atol=1e-9 * (1 + np.abs(H).max() * np.abs(u).max()))


@settings(max_examples=40, deadline=None)
@given(
    Hp=arrays(np.float64, st.integers(1, 10), elements=finite),
    Hm=arrays(np.float64, st.integers(1, 10), elements=finite),
    a=st.floats(0.01, 60),
    n=st.integers(1, 30),
)
def test_exact_for_steps_of_either_sign(Hp, Hm, a, n):
    L = max(len(Hp), len(Hm))
    Hp = np.pad(Hp, (0, L - len(Hp)), mode="edge")
    Hm = np.pad(Hm, (0, L - len(Hm)), mode="edge")
    for sign, H in ((1.0, Hp), (-1.0, Hm)):
        conv = SignedConvolution(Hp[None, :, None], Hm[None, :, None])
        y = stream(conv, np.full((n, 1), sign * a))[:, 0]
        want = a * H[np.minimum(np.arange(n), L - 1)]
        np.testing.assert_allclose(y, want, rtol=1e-12, atol=1e-12 * a * (1 + np.abs(H).max()))


def test_sign_split_is_continuous_through_zero():
    Hp, Hm = np.array([2.0, 1.0, 0.5]), np.array([-1.0, -3.0, -0.2])
    conv = SignedConvolution(Hp[None, :, None], Hm[None, :, None])
    u = np.array([1e-9, -1e-9, 0.0, 1e-9])[:, None]
    y = stream(conv, u)
    assert np.all(np.abs(y) < 1e-8)


@settings(max_examples=30, deadline=None)
@given(
    u=arrays(np.float64, st.tuples(st.integers(1, 60), st.just(3)), elements=finite),
    L=st.integers(1, 9),
    seed=st.integers(0, 2**16),
)
def test_streaming_is_deterministic_and_modes_superpose(u, L, seed):
    rng = np.random.default_rng(seed)
    Hp = rng.normal(size=(3, L, 2, 4))
    Hm = rng.normal(size=(3, L, 2, 4))
    a = stream(SignedConvolution(Hp, Hm), u)
    b = stream(SignedConvolution(Hp, Hm), u)
    assert a.tobytes() == b.tobytes()
    parts = sum(
        stream(SignedConvolution(Hp[i : i + 1], Hm[i : i + 1]), u[:, i : i + 1]) for i in range(3)
    )
    np.testing.assert_allclose(a, parts, rtol=1e-12, atol=1e-10)


def test_cost_does_not_grow_with_run_length_and_tail_is_settled():
    """Past L steps the response is the settled value times the held input (a running sum)."""
    H = np.array([5.0, 3.0, 2.0])
    conv = SignedConvolution(H[None, :, None], -H[None, :, None])
    y = stream(conv, np.full((1000, 1), 2.0))
    assert y[0, 0] == 10.0 and y[1, 0] == 6.0
    assert np.all(y[2:, 0] == 4.0)
    assert conv._acc.shape[0] == 2 * len(H)  # the state is bounded by the memory length


def test_state_snapshot_resumes_bit_for_bit():
    rng = np.random.default_rng(3)
    Hp, Hm = rng.normal(size=(2, 7, 3)), rng.normal(size=(2, 7, 3))
    u = rng.normal(size=(50, 2)) * 10
    full = stream(SignedConvolution(Hp, Hm), u)
    first = SignedConvolution(Hp, Hm)
    stream(first, u[:23])
    second = SignedConvolution(Hp, Hm)
    second.load_state(first.state())
    rest = stream(second, u[23:])
    assert rest.tobytes() == full[23:].tobytes()


def test_settled_response_is_sign_aware():
    Hp = np.array([[1.0, 4.0]])[:, :, None]
    Hm = np.array([[-1.0, -2.0]])[:, :, None]
    conv = SignedConvolution(Hp, Hm)
    assert conv.settled(np.array([3.0]))[0] == 12.0
    assert conv.settled(np.array([-3.0]))[0] == -6.0  # 3 x the response to a -1 step
