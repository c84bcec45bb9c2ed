"""Discounted LQR designs: standard (DARE), modified for independent actuator losses,
and the schedule-aware gain over a subset of actuators.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are


def dlqr(A, B, Q, R, beta: float):
    """Discounted LQR: S = DARE(√β A, √β B, Q, R), u = −F x̂.

    Returns
    -------
    F : ndarray (N, K)
        F = β (R + β BᵀSB)⁻¹ BᵀSA.
    S : ndarray (K, K)
    """
    sb = np.sqrt(beta)
    S = solve_discrete_are(sb * A, sb * B, Q, R)
    S = 0.5 * (S + S.T)
    F = beta * np.linalg.solve(R + beta * B.T @ S @ B, B.T @ S @ A)
    return F, S


@dataclass(frozen=True)
class ModifiedLQR:
    """Solution of the loss-aware recursion; ``converged`` False means S is unusable."""

    F: np.ndarray  # (N, K), u_tx = −F x̂ (zero rows for actuators that never deliver)
    S: np.ndarray  # (K, K)
    converged: bool
    iterations: int


def _gamma(S, B, R, beta, lam, E):
    Mb = B.T @ S @ B
    Lb = np.diag(lam)
    # Γ = β Λ̄ Mb Λ̄ + β Λ̄ E diag(Mb) + E[Λ R Λ], E[Λ R Λ] = Λ̄ R Λ̄ + Λ̄ E diag(R);
    # the last term is SPEC §3's Λ̄ R whenever R is diagonal, and stays symmetric otherwise.
    ER = Lb @ R @ Lb + Lb @ np.diag(E * np.diag(R))
    return beta * Lb @ Mb @ Lb + beta * Lb @ np.diag(E * np.diag(Mb)) + ER


def modified_lqr(A, B, Q, R, beta: float, E, tol: float = 1e-10, max_iter: int = 200_000):
    """Discounted LQR for independent actuator losses with rates E (SPEC §3).

    S ← Q + β AᵀSA − β² AᵀSB Λ̄ Γ⁻¹ Λ̄ BᵀSA from S = Q, until ‖ΔS‖/‖S‖ < tol.
    Actuators with Λ̄_n = 1 − E_n = 0 are left out of Γ and get u = 0.

    Parameters
    ----------
    E : ndarray (N,)
        Loss rate of each actuator, in [0, 1].
    """
    E = np.asarray(E, dtype=np.float64)
    lam = 1.0 - E
    act = lam > 0
    K = A.shape[0]
    F = np.zeros((B.shape[1], K))
    S = np.array(Q, dtype=np.float64)
    if not act.any():
        return ModifiedLQR(F, S, False, 0)
    Ba, Ra, lama, Ea = B[:, act], R[np.ix_(act, act)], lam[act], E[act]
    La = np.diag(lama)
    for it in range(1, max_iter + 1):
        G = _gamma(S, Ba, Ra, beta, lama, Ea)
        BSA = Ba.T @ S @ A
        S_new = Q + beta * A.T @ S @ A - beta**2 * BSA.T @ La @ np.linalg.solve(G, La @ BSA)
        S_new = 0.5 * (S_new + S_new.T)
        if not np.all(np.isfinite(S_new)) or np.linalg.norm(S_new) > 1e15:
            return ModifiedLQR(F, S_new, False, it)
        rel = np.linalg.norm(S_new - S) / max(np.linalg.norm(S_new), 1e-300)
        S = S_new
        if rel < tol:
            break
    else:
        return ModifiedLQR(F, S, False, max_iter)
    G = _gamma(S, Ba, Ra, beta, lama, Ea)
    F[act] = beta * np.linalg.solve(G, La @ Ba.T @ S @ A)
    return ModifiedLQR(F, S, True, it)


def modified_lqr_residual(S, A, B, Q, R, beta: float, E):
    """The recursion's right-hand side minus S (zero at a fixed point)."""
    E = np.asarray(E, dtype=np.float64)
    act = (1.0 - E) > 0
    Ba, Ra, lama, Ea = B[:, act], R[np.ix_(act, act)], (1.0 - E)[act], E[act]
    La = np.diag(lama)
    G = _gamma(S, Ba, Ra, beta, lama, Ea)
    BSA = Ba.T @ S @ A
    rhs = Q + beta * A.T @ S @ A - beta**2 * BSA.T @ La @ np.linalg.solve(G, La @ BSA)
    return rhs - S


class SubsetGain:
    """Schedule-aware LQR: u_S = −β (R_SS + β B_Sᵀ S B_S)⁻¹ B_Sᵀ S A x̂ over a subset S.

    Batched over plants with different subsets: the unscheduled rows of the
    N×N system are replaced by identity rows with zero right-hand side, which
    leaves exactly the subset's system and gives u = 0 elsewhere.
    """

    def __init__(self, A, B, R, S, beta: float):
        self.G = R + beta * B.T @ S @ B  # (N, N)
        self.H = beta * B.T @ S @ A  # (N, K)
        self.N = B.shape[1]

    def __call__(self, x_hat, mask):
        """x_hat (Bt, K), mask (Bt, N) bool → u (Bt, N)."""
        m = mask.astype(np.float64)
        G = m[:, :, None] * self.G[None] * m[:, None, :]
        G = G + np.eye(self.N)[None] * (1.0 - m)[:, None, :]
        rhs = m * (x_hat @ self.H.T)
        return -np.linalg.solve(G, rhs[..., None])[..., 0]
