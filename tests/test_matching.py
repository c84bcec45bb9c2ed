"""Max-weight bipartite matching (MBGM) against brute force, and the conversions."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from wncs.matching import (
    DROP_BELOW,
    assign,
    assign_batch,
    channel_of,
    from_channels,
    is_valid,
    split,
)


def all_matchings(D, L):
    """Every partial one-to-one map channel → device (or idle), as lists of (d, l)."""
    out = []

    def rec(l, used, pairs):
        if l == L:
            out.append(list(pairs))
            return
        rec(l + 1, used, pairs)  # channel l idle
        for d in range(D):
            if d not in used:
                rec(l + 1, used | {d}, pairs + [(d, l)])

    rec(0, frozenset(), [])
    return out


def brute_force_max(w):
    D, L = w.shape
    return max(sum(w[d, l] for d, l in m) for m in all_matchings(D, L))


def assert_one_to_one(Dm):
    assert Dm.dtype == bool
    assert np.all(Dm.sum(axis=-1) <= 1), "a device holds two channels"
    assert np.all(Dm.sum(axis=-2) <= 1), "a channel serves two devices"


# weights either exactly 0 (dropped) or clearly above the drop threshold
weight = st.one_of(st.just(0.0), st.floats(1e-3, 1.0))


@st.composite
def weight_matrices(draw, max_d=5, max_l=4):
    D = draw(st.integers(1, max_d))
    L = draw(st.integers(1, max_l))
    return draw(arrays(np.float64, (D, L), elements=weight))


@given(weight_matrices())
def test_assign_optimal_against_brute_force(w):
    Dm = assign(w)
    assert Dm.shape == w.shape
    assert_one_to_one(Dm)
    assert is_valid(Dm)
    got = w[Dm].sum()
    assert got == pytest.approx(brute_force_max(w), abs=1e-12)
    # every kept pair carries weight above the threshold
    assert np.all(w[Dm] > DROP_BELOW)


@given(weight_matrices(), st.integers(0, 10))
def test_assign_optimal_integer_weights_ties(w, k):
    # coarse integer weights make ties common; the optimum value must still be exact
    wi = np.round(w * k)
    Dm = assign(wi)
    assert_one_to_one(Dm)
    assert wi[Dm].sum() == brute_force_max(wi)
    assert np.all(wi[Dm] > DROP_BELOW)


@given(arrays(np.float64, (4, 3), elements=st.floats(0.0, 3e-6)))
def test_small_weights_dropped(w):
    """Matching first (on all weights), then pairs at or below 1e-6 dropped (SPEC §3)."""
    Dm = assign(w)
    assert_one_to_one(Dm)
    assert np.all(w[Dm] > DROP_BELOW)
    # at most L dropped pairs, each worth at most the threshold
    assert w[Dm].sum() >= brute_force_max(w) - w.shape[1] * DROP_BELOW - 1e-18


def test_drop_happens_after_matching():
    # the max-weight matching is the anti-diagonal (2.0e-6); both its pairs are then
    # dropped, although the diagonal pair 1.2e-6 alone would have survived
    w = np.array([[1.2e-6, 1.0e-6], [1.0e-6, 0.0]])
    assert not assign(w).any()


def test_drop_threshold_exact():
    w = np.array([[1e-6, 0.0], [0.0, 1.0000001e-6]])
    Dm = assign(w)
    assert not Dm[0, 0]  # weight == 1e-6 is dropped
    assert Dm[1, 1]  # just above is kept
    assert Dm.sum() == 1


def test_all_zero_weights_assign_nothing():
    assert not assign(np.zeros((5, 3))).any()


def test_greedy_is_not_optimal_here():
    w = np.array([[0.9, 0.8], [0.85, 0.1]])
    Dm = assign(w)
    np.testing.assert_array_equal(Dm, [[False, True], [True, False]])  # 1.65 beats 1.0


def test_rectangular_more_devices_than_channels():
    w = np.array([[0.1, 0.2], [0.9, 0.3], [0.5, 0.95], [0.4, 0.4]])
    Dm = assign(w)
    np.testing.assert_array_equal(channel_of(Dm), [-1, 0, 1, -1])


@given(st.integers(1, 6), st.integers(1, 4), st.integers(0, 2**31 - 1))
def test_assign_batch_equals_assign(Bt, L, seed):
    rng = np.random.default_rng(seed)
    D = L + int(rng.integers(0, 4))
    w = rng.random((Bt, D, L)) * (rng.random((Bt, D, L)) < 0.7)
    Db = assign_batch(w)
    for b in range(Bt):
        np.testing.assert_array_equal(Db[b], assign(w[b]))


def test_is_valid_detects_conflicts():
    ok = np.array([[1, 0], [0, 1], [0, 0]], bool)
    two_ch = np.array([[1, 1], [0, 0], [0, 0]], bool)
    two_dev = np.array([[1, 0], [1, 0], [0, 0]], bool)
    assert is_valid(ok) and not is_valid(two_ch) and not is_valid(two_dev)


@st.composite
def partial_assignments(draw):
    D = draw(st.integers(1, 8))
    L = draw(st.integers(1, D))
    perm = draw(st.permutations(range(D)))
    idle = draw(arrays(np.bool_, (L,)))
    ch = np.full(D, -1)
    for l in range(L):
        if not idle[l]:
            ch[perm[l]] = l
    return ch, L


@given(partial_assignments())
def test_channel_of_from_channels_round_trip(case):
    ch, L = case
    Dm = from_channels(ch, L)
    assert Dm.shape == (ch.size, L)
    assert_one_to_one(Dm)
    np.testing.assert_array_equal(channel_of(Dm), ch)
    np.testing.assert_array_equal(from_channels(channel_of(Dm), L), Dm)
    for d, c in enumerate(ch):
        assert Dm[d].sum() == (c >= 0)
        if c >= 0:
            assert Dm[d, c]


@given(partial_assignments(), st.data())
def test_split_round_trip(case, data):
    ch, L = case
    M = data.draw(st.integers(0, ch.size))
    Dm = from_channels(ch, L)
    sensors, actuators = split(Dm, M)
    assert len(sensors) == M and len(actuators) == ch.size - M
    joined = sensors + actuators
    for d, c in enumerate(ch):
        assert joined[d] == (None if c < 0 else int(c))
        assert joined[d] is None or type(joined[d]) is int
    back = np.array([-1 if c is None else c for c in joined], dtype=int)
    np.testing.assert_array_equal(from_channels(back, L), Dm)


def test_channel_of_batched():
    ch = np.array([[0, -1, 1], [-1, 1, 0]])
    Dm = from_channels(ch, 2)
    assert Dm.shape == (2, 3, 2)
    np.testing.assert_array_equal(channel_of(Dm), ch)
