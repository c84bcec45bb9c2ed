"""Packet error ε(γ) (SPEC §2, paper eq. 3) and the Markov channel chains."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from wncs.channel import (
    birth_death_matrix,
    cumulative,
    sample_states,
    snr,
    stationary,
    success_probability,
    success_table,
)

DEFAULTS = dict(p_max_dbm=23.0, noise_dbm=-60.0, rate=2.0, blocklength=200)
GAINS = [10.0**e for e in range(-10, 0)]


def success_at_gain(g):
    d = DEFAULTS
    return float(
        success_table(np.array([g]), d["p_max_dbm"], d["noise_dbm"], d["rate"], d["blocklength"])[0]
    )


def hand_success(gamma, rate=2.0, blocklength=200):
    """1 − ε(γ) with ε = Q((log2(1+γ) − b/l) / sqrt(V/l)), V = (1 − (1+γ)⁻²)(log2 e)²."""
    V = (1.0 - (1.0 + gamma) ** -2) * (1.0 / math.log(2.0)) ** 2
    z = (math.log2(1.0 + gamma) - rate) / math.sqrt(V / blocklength)
    eps = norm.sf(z)  # Q(z)
    return 1.0 - eps, z


def test_gain_1e7_succeeds_exactly():
    assert success_at_gain(1e-7) == 1.0


def test_gain_1e8_fails():
    p = success_at_gain(1e-8)
    assert 0.0 <= p < 1e-4


def test_all_default_gain_states():
    p = success_table(np.array(GAINS), **DEFAULTS)
    assert p.shape == (10,)
    assert np.all(p[3:] == 1.0)  # gains >= 1e-7
    assert np.all(p[:3] < 1e-4)  # gains <= 1e-8
    assert np.all(np.diff(p) >= 0)


def test_snr_from_dbm_by_hand():
    # P_max = 23 dBm = 10^2.3 mW, σ² = -60 dBm = 1e-6 mW
    p_mw = 10 ** (23 / 10)
    n_mw = 10 ** (-60 / 10)
    assert snr(1e-8, 23.0, -60.0) == pytest.approx(1e-8 * p_mw / n_mw, rel=1e-14)
    assert snr(1e-8, 23.0, -60.0) == pytest.approx(1.9952623149688795, rel=1e-12)


@pytest.mark.parametrize("gamma", [2.5, 3.0, 3.2, 4.0])
def test_intermediate_snr_against_hand_computation(gamma):
    expected, z = hand_success(gamma)
    got = float(success_probability(np.array([gamma]), 2.0, 200)[0])
    assert got == pytest.approx(expected, rel=1e-10, abs=1e-15)
    # a genuinely intermediate point for at least the middle of the range
    if gamma in (3.0, 3.2):
        assert 0.01 < got < 0.99
    # at γ = 3 the capacity equals the rate: z = 0, success 1/2
    if gamma == 3.0:
        assert abs(z) < 1e-12
        assert got == pytest.approx(0.5, abs=1e-12)


def test_intermediate_gain_through_snr():
    g = 1.6e-8  # γ ≈ 3.19
    gamma = g * 10 ** (23 / 10) / 10 ** (-60 / 10)
    expected, _ = hand_success(gamma)
    assert success_at_gain(g) == pytest.approx(expected, rel=1e-10)
    assert 0.5 < expected < 1.0


def test_unassigned_zero_snr_never_succeeds():
    out = success_probability(np.array([0.0, 0.0]), 2.0, 200)
    assert np.all(out == 0.0)


def test_success_monotone_in_snr():
    gamma = np.logspace(-3, 3, 400)
    p = success_probability(gamma, 2.0, 200)
    assert np.all(np.diff(p) >= 0)
    assert p[0] < 1e-12 and p[-1] == 1.0


def test_success_shape_preserved():
    g = np.full((2, 3, 4), 1e-7)
    assert success_table(g, **DEFAULTS).shape == (2, 3, 4)


@pytest.mark.parametrize("stay,r", [(0.5, 1.0), (0.7, 1.5), (0.9, 3.0), (0.6, 0.5)])
def test_birth_death_rule(stay, r):
    H = 10
    T = birth_death_matrix(stay, r, H)
    down = (1 - stay) * r / (1 + r)
    up = (1 - stay) / (1 + r)
    np.testing.assert_allclose(T.sum(axis=1), 1.0, atol=1e-15)
    assert np.all(T >= 0)
    for h in range(1, H - 1):
        assert T[h, h] == pytest.approx(stay)
        assert T[h, h - 1] == pytest.approx(down)
        assert T[h, h + 1] == pytest.approx(up)
        assert np.count_nonzero(T[h]) == 3
    # reflecting ends: the move out of range stays put
    assert T[0, 0] == pytest.approx(stay + down) and T[0, 1] == pytest.approx(up)
    assert T[-1, -1] == pytest.approx(stay + up) and T[-1, -2] == pytest.approx(down)
    # ergodic: some power strictly positive
    assert np.all(np.linalg.matrix_power(T, H) > 0)


@pytest.mark.parametrize("r", [1.0, 1.5, 0.7])
def test_stationary_law(r):
    T = birth_death_matrix(0.65, r, 10)
    pi = stationary(T)
    # independent: detailed balance of a birth-death chain gives π_h ∝ r^(−h)
    ref = r ** -np.arange(10.0)
    ref /= ref.sum()
    np.testing.assert_allclose(pi, ref, rtol=1e-9)
    np.testing.assert_allclose(pi @ T, pi, atol=1e-13)
    # and the left eigenvector for eigenvalue 1
    w, U = np.linalg.eig(T.T)
    v = np.real(U[:, np.argmin(abs(w - 1))])
    np.testing.assert_allclose(pi, v / v.sum(), rtol=1e-8)


def test_stationary_batched_shape():
    T = np.stack([birth_death_matrix(s, 1.5, 10) for s in (0.5, 0.7, 0.9)]).reshape(3, 1, 10, 10)
    assert stationary(T).shape == (3, 1, 10)


def test_sample_states_inverse_cdf():
    cum = cumulative(np.array([0.2, 0.3, 0.5]))
    u = np.array([0.0, 0.1999, 0.2, 0.4999, 0.5, 0.999999])
    np.testing.assert_array_equal(sample_states(np.broadcast_to(cum, (6, 3)), u),
                                  [0, 0, 1, 1, 2, 2])


def test_sample_states_never_picks_zero_probability_state():
    # zero-probability middle state: never chosen even at the boundary
    cum = cumulative(np.array([0.5, 0.0, 0.5]))
    u = np.linspace(0, 1, 1001, endpoint=False)
    h = sample_states(np.broadcast_to(cum, (u.size, 3)), u)
    assert not np.any(h == 1)


def test_sample_states_frequencies():
    rng = np.random.default_rng(0)
    p = np.array([0.1, 0.2, 0.3, 0.4])
    u = rng.random(200_000)
    h = sample_states(np.broadcast_to(cumulative(p), (u.size, 4)), u)
    np.testing.assert_allclose(np.bincount(h, minlength=4) / u.size, p, atol=0.005)
