"""Discounted LQR, the corrected modified LQR of SPEC §3, and the schedule-aware gain."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from conftest import random_spd
from scipy.linalg import solve_discrete_are

from wncs import scenario as scn
from wncs.lqr import SubsetGain, dlqr, modified_lqr, modified_lqr_residual

BETA = 0.99


@pytest.fixture(scope="module")
def sc():
    return scn.generate(4, 3, 3, 3, seed=21)


def weighted(sc, seed=0):
    """The scenario's A, B with random non-identity SPD Q and R."""
    rng = np.random.default_rng(seed)
    return sc.A, sc.B, random_spd(rng, sc.K), random_spd(rng, sc.N)


def riccati_iteration(A, B, Q, R, beta, iters=20000):
    S = Q.copy()
    for _ in range(iters):
        G = R + beta * B.T @ S @ B
        S_new = Q + beta * A.T @ S @ A - beta**2 * A.T @ S @ B @ np.linalg.inv(G) @ B.T @ S @ A
        if np.linalg.norm(S_new - S) <= 1e-14 * np.linalg.norm(S_new):
            return S_new
        S = S_new
    return S


def spec_modified_recursion(A, B, Q, R, beta, E, tol=1e-12, iters=200000):
    """SPEC §3 in plain loop form: Γ = β Λ̄ Mb Λ̄ + β Λ̄ E diag(Mb) + Λ̄ R."""
    lam = np.diag(1.0 - E)
    Em = np.diag(E)
    S = Q.copy()
    for _ in range(iters):
        Mb = B.T @ S @ B
        G = beta * lam @ Mb @ lam + beta * lam @ Em @ np.diag(np.diag(Mb)) + lam @ R
        S_new = Q + beta * A.T @ S @ A - beta**2 * A.T @ S @ B @ lam @ np.linalg.inv(G) \
            @ lam @ B.T @ S @ A
        if np.linalg.norm(S_new - S) < tol * np.linalg.norm(S_new):
            S = S_new
            break
        S = S_new
    Mb = B.T @ S @ B
    G = beta * lam @ Mb @ lam + beta * lam @ Em @ np.diag(np.diag(Mb)) + lam @ R
    F = beta * np.linalg.inv(G) @ lam @ B.T @ S @ A
    return S, F


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_dlqr_against_scipy_dare(sc, seed):
    A, B, Q, R = weighted(sc, seed)
    F, S = dlqr(A, B, Q, R, BETA)
    S_ref = solve_discrete_are(np.sqrt(BETA) * A, np.sqrt(BETA) * B, Q, R)
    np.testing.assert_allclose(S, S_ref, rtol=1e-10, atol=1e-10)
    # SPEC §3: F = β (R + β BᵀSB)⁻¹ BᵀSA (β inside the inverse)
    F_ref = BETA * np.linalg.inv(R + BETA * B.T @ S_ref @ B) @ B.T @ S_ref @ A
    np.testing.assert_allclose(F, F_ref, rtol=1e-9, atol=1e-10)
    # the paper's formula without β in the inverse is a different gain
    F_paper = BETA * np.linalg.inv(R + B.T @ S_ref @ B) @ B.T @ S_ref @ A
    assert not np.allclose(F, F_paper, rtol=1e-6)


def test_dlqr_against_value_iteration_and_bellman(sc):
    A, B, Q, R = weighted(sc, 3)
    F, S = dlqr(A, B, Q, R, BETA)
    np.testing.assert_allclose(S, riccati_iteration(A, B, Q, R, BETA), rtol=1e-8)
    # Bellman equation of the discounted cost under u = −F x
    Acl = A - B @ F
    rhs = Q + F.T @ R @ F + BETA * Acl.T @ S @ Acl
    np.testing.assert_allclose(rhs, S, rtol=1e-9, atol=1e-9)
    # stabilises the discounted system
    assert max(abs(np.linalg.eigvals(np.sqrt(BETA) * Acl))) < 1
    assert np.array_equal(S, S.T)
    assert np.linalg.eigvalsh(S).min() > 0


def test_dlqr_gain_minimises_one_step_bellman(sc):
    """Perturbing F increases the discounted cost-to-go xᵀS_F x of the closed loop."""
    from scipy.linalg import solve_discrete_lyapunov

    A, B, Q, R = weighted(sc, 4)
    F, S = dlqr(A, B, Q, R, BETA)
    rng = np.random.default_rng(0)
    for _ in range(5):
        Fp = F + 1e-2 * rng.standard_normal(F.shape)
        Acl = np.sqrt(BETA) * (A - B @ Fp)
        Sp = solve_discrete_lyapunov(Acl.T, Q + Fp.T @ R @ Fp)
        assert np.linalg.eigvalsh(Sp - S).min() > -1e-8


@pytest.mark.parametrize("seed", [0, 1])
def test_modified_lqr_zero_loss_equals_dare(sc, seed):
    A, B, Q, R = weighted(sc, seed)
    sol = modified_lqr(A, B, Q, R, BETA, np.zeros(sc.N))
    assert sol.converged
    F, S = dlqr(A, B, Q, R, BETA)
    np.testing.assert_allclose(sol.S, S, rtol=1e-8, atol=1e-8)
    np.testing.assert_allclose(sol.F, F, rtol=1e-7, atol=1e-8)


@pytest.mark.parametrize("E", [[0.1, 0.3, 0.05], [0.5, 0.0, 0.4], [0.2, 0.2, 0.2]])
def test_modified_lqr_fixed_point_and_reference(sc, E):
    E = np.array(E)
    A, B, Q, R = sc.A, sc.B, sc.Q, sc.R
    sol = modified_lqr(A, B, Q, R, BETA, E)
    assert sol.converged and sol.iterations > 1
    S = sol.S
    assert np.array_equal(S, S.T)
    assert np.linalg.eigvalsh(S).min() > 0
    res = modified_lqr_residual(S, A, B, Q, R, BETA, E)
    assert np.linalg.norm(res) <= 1e-8 * np.linalg.norm(S)
    S_ref, F_ref = spec_modified_recursion(A, B, Q, R, BETA, E)
    np.testing.assert_allclose(S, S_ref, rtol=1e-7)
    np.testing.assert_allclose(sol.F, F_ref, rtol=1e-6, atol=1e-8)
    # losses cost: S with losses dominates the loss-free S
    _, S0 = dlqr(A, B, Q, R, BETA)
    assert np.linalg.eigvalsh(S - S0).min() > -1e-8


def test_modified_lqr_weighted_fixed_point(sc):
    # SPEC §3's Γ carries Λ̄ R, which is E_Λ[Λ R Λ] only for a diagonal R (the
    # shipped R = I); Q is a general SPD matrix here, R a non-identity diagonal.
    A, B, Q, _ = weighted(sc, 5)
    R = np.diag([0.5, 2.0, 1.3])
    E = np.array([0.3, 0.1, 0.25])
    sol = modified_lqr(A, B, Q, R, BETA, E)
    assert sol.converged
    res = modified_lqr_residual(sol.S, A, B, Q, R, BETA, E)
    assert np.linalg.norm(res) <= 1e-8 * np.linalg.norm(sol.S)
    S_ref, _ = spec_modified_recursion(A, B, Q, R, BETA, E)
    np.testing.assert_allclose(sol.S, S_ref, rtol=1e-7)


def test_modified_lqr_expected_cost_identity(sc):
    """With R diagonal, S is the expected discounted cost-to-go under independent
    Bernoulli(1 − E) actuator deliveries: S = Q + E_Λ[Fᵀ Λ R Λ F + β (A − BΛF)ᵀ S (A − BΛF)]."""
    A, B, Q, _ = weighted(sc, 6)
    R = np.diag([1.5, 0.7, 1.0])
    E = np.array([0.3, 0.1, 0.2])
    sol = modified_lqr(A, B, Q, R, BETA, E)
    assert sol.converged
    F, S = sol.F, sol.S
    lam = 1.0 - E
    acc = np.zeros_like(S)
    for bits in itertools.product([0, 1], repeat=sc.N):
        b = np.array(bits, dtype=float)
        p = np.prod(np.where(b == 1, lam, 1 - lam))
        Lm = np.diag(b)
        Acl = A - B @ Lm @ F
        acc += p * (F.T @ Lm @ R @ Lm @ F + BETA * Acl.T @ S @ Acl)
    np.testing.assert_allclose(Q + acc, S, rtol=1e-8, atol=1e-8)


def test_modified_lqr_never_delivering_actuator_gets_zero_command(sc):
    E = np.array([0.2, 1.0, 0.1])
    sol = modified_lqr(sc.A, sc.B, sc.Q, sc.R, BETA, E)
    assert sol.converged
    np.testing.assert_array_equal(sol.F[1], 0.0)
    assert np.abs(sol.F[[0, 2]]).max() > 0
    # equals the design without that actuator at all
    keep = [0, 2]
    ref = modified_lqr(sc.A, sc.B[:, keep], sc.Q, sc.R[np.ix_(keep, keep)], BETA, E[keep])
    np.testing.assert_allclose(sol.S, ref.S, rtol=1e-10)
    np.testing.assert_allclose(sol.F[keep], ref.F, rtol=1e-10)


def test_modified_lqr_reports_not_converged():
    sc = scn.generate(3, 2, 2, 2, seed=1)
    assert not modified_lqr(sc.A, sc.B, sc.Q, sc.R, BETA, np.ones(2)).converged
    # losses so heavy that the discounted plant cannot be held: the recursion diverges
    sol = modified_lqr(sc.A, sc.B, sc.Q, sc.R, BETA, np.full(2, 0.999))
    assert not sol.converged


# --------------------------------------------------------------------------- subset gain


def direct_subset_u(A, B, R, S, beta, x, subset):
    u = np.zeros(B.shape[1])
    idx = list(subset)
    if not idx:
        return u
    Bs = B[:, idx]
    Gs = R[np.ix_(idx, idx)] + beta * Bs.T @ S @ Bs
    u[idx] = -beta * np.linalg.inv(Gs) @ Bs.T @ S @ A @ x
    return u


def test_subset_gain_equals_direct_solve_every_subset():
    sc = scn.generate(4, 3, 4, 3, seed=2)
    rng = np.random.default_rng(1)
    R = random_spd(rng, sc.N)  # non-diagonal: R_SS is a real sub-block
    _, S = dlqr(sc.A, sc.B, sc.Q, R, BETA)
    gain = SubsetGain(sc.A, sc.B, R, S, BETA)
    subsets = [s for k in range(sc.N + 1) for s in itertools.combinations(range(sc.N), k)]
    masks = np.zeros((len(subsets), sc.N), dtype=bool)
    for i, s in enumerate(subsets):
        masks[i, list(s)] = True
    x = rng.standard_normal((len(subsets), sc.K))
    u = gain(x, masks)
    assert u.shape == (len(subsets), sc.N)
    for i, s in enumerate(subsets):
        ref = direct_subset_u(sc.A, sc.B, R, S, BETA, x[i], s)
        np.testing.assert_allclose(u[i], ref, rtol=1e-10, atol=1e-12, err_msg=str(s))
        assert np.all(u[i][~masks[i]] == 0.0)


def test_subset_gain_full_set_is_lqr():
    sc = scn.generate(4, 3, 3, 3, seed=3)
    F, S = dlqr(sc.A, sc.B, sc.Q, sc.R, BETA)
    gain = SubsetGain(sc.A, sc.B, sc.R, S, BETA)
    x = np.random.default_rng(0).standard_normal((5, sc.K))
    np.testing.assert_allclose(gain(x, np.ones((5, sc.N), bool)), -x @ F.T, rtol=1e-10)
