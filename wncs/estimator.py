"""Modified Kalman filter at the controller (paper eqs. 4–6, one-slot delay).

Plain functions over numpy arrays with an optional leading batch axis B. At the
start of slot t the controller holds the prior x̂(t), P(t); at the end of slot t
it updates on the sensor rows that arrived and predicts to t+1.
"""

from __future__ import annotations

import numpy as np


def update(x_hat, P, y, received, C, V):
    """Measurement update on the received rows only (Joseph form).

    Rows that did not arrive are decoupled exactly: their rows of C are zeroed
    and their block of S replaced by the identity, so the gain has zero columns
    for them and the result equals the textbook update on the received rows
    (S = C_r P C_rᵀ + V_rr). No row received leaves (x̂, P) unchanged.

    Parameters
    ----------
    x_hat : ndarray (B, K)
    P : ndarray (B, K, K)
    y : ndarray (B, M)
        Measurements; entries of rows not received are ignored.
    received : ndarray (B, M) of bool
    C : ndarray (M, K)
    V : ndarray (M, M)

    Returns
    -------
    x_est : ndarray (B, K)
    P_est : ndarray (B, K, K)
    """
    mask = received.astype(np.float64)
    Cm = mask[:, :, None] * C[None]  # C_r, zero rows elsewhere
    PCt = P @ np.swapaxes(Cm, 1, 2)  # P C_rᵀ, (B, K, M)
    # S = C_r P C_rᵀ + V_rr, identity on the rows not received
    S = Cm @ PCt + mask[:, :, None] * V[None] * mask[:, None, :]
    S = S + np.eye(C.shape[0])[None] * (1.0 - mask)[:, None, :]
    # K = (solve(S, C_r P))ᵀ
    Kg = np.swapaxes(np.linalg.solve(S, np.swapaxes(PCt, 1, 2)), 1, 2)
    # rows not received may hold anything (even NaN): they never enter the update
    innov = np.where(received, y - np.einsum("mk,bk->bm", C, x_hat), 0.0)
    x_est = x_hat + np.einsum("bkm,bm->bk", Kg, innov)
    # P_est = (I − K C_r) P (I − K C_r)ᵀ + K V_rr Kᵀ
    I_KC = np.eye(P.shape[-1])[None] - Kg @ Cm
    Vr = mask[:, :, None] * V[None] * mask[:, None, :]
    P_est = I_KC @ P @ np.swapaxes(I_KC, 1, 2) + Kg @ Vr @ np.swapaxes(Kg, 1, 2)
    P_est = 0.5 * (P_est + np.swapaxes(P_est, 1, 2))
    none = ~received.any(axis=1)
    if none.any():
        x_est[none] = x_hat[none]
        P_est[none] = P[none]
    return x_est, P_est


def predict(x_est, P_est, A, B, u_rx, W):
    """Prior of the next slot: x̂(t+1) = A x̂_est + B u_rx(t), P(t+1) = A P_est Aᵀ + W.

    Parameters
    ----------
    x_est : ndarray (B, K)
    P_est : ndarray (B, K, K)
    A : ndarray (K, K)
    B : ndarray (K, N)
    u_rx : ndarray (B, N)
    W : ndarray (K, K)
    """
    x_next = x_est @ A.T + u_rx @ B.T
    P_next = A[None] @ P_est @ A.T[None] + W[None]
    return x_next, 0.5 * (P_next + np.swapaxes(P_next, 1, 2))


def step(x_hat, P, y, received, u_rx, A, B, C, V, W):
    """Update on slot t's received rows, then predict to slot t+1."""
    x_est, P_est = update(x_hat, P, y, received, C, V)
    return predict(x_est, P_est, A, B, u_rx, W)
