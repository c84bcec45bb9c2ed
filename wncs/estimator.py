"""Modified Kalman filter at the controller (paper eqs. 4–6, one-slot delay).

Plain functions over numpy arrays with an optional leading batch axis B. At the
start of slot t the controller holds the prior x̂(t), P(t); at the end of slot t
it updates on the sensor rows that arrived and predicts to t+1.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import lapack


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


# ---------------------------------------------------------------------------- one loop


class LoopFilter:
    """The mKF of one loop, for the service's one-plant-per-request slot path.

    Same result as :func:`step` with B = 1 (to rounding), at a fraction of its
    cost: the received rows are taken by index (the rows of C and the block of V
    of each received set are kept once made), ``np.dot`` on 2-D arrays and a
    Cholesky solve of S (SPD: V is). Holds the model only, no estimate.

    Parameters
    ----------
    A : ndarray (K, K)
    B : ndarray (K, N)
    C : ndarray (M, K)
    V : ndarray (M, M)
    W : ndarray (K, K)
    """

    def __init__(self, A, B, C, V, W):
        self.A, self.B, self.C, self.V, self.W = (
            np.ascontiguousarray(a, dtype=np.float64) for a in (A, B, C, V, W))
        self.At = np.ascontiguousarray(self.A.T)
        self._rows: dict[bytes, tuple] = {}

    def _received(self, received):
        key = np.packbits(received).tobytes()
        rows = self._rows.get(key)
        if rows is None:
            r = np.flatnonzero(received)
            Cr = np.ascontiguousarray(self.C[r])
            rows = (r, Cr, np.ascontiguousarray(Cr.T),
                    np.ascontiguousarray(self.V[np.ix_(r, r)]))
            self._rows[key] = rows
        return rows

    def update(self, x_hat, P, y, received):
        """Measurement update on the received rows (Joseph form).

        x_hat (K,), P (K, K), y (M,), received (M,) bool → x_est (K,), P_est (K, K).
        """
        if not received.any():
            return x_hat, P
        dot = np.dot
        r, Cr, Crt, Vr = self._received(received)
        PCt = dot(P, Crt)  # P C_rᵀ, (K, m)
        # S = C_r P C_rᵀ + V_rr
        S = dot(Cr, PCt) + Vr
        # K = P C_rᵀ S⁻¹: solve S Kᵀ = C_r P (S SPD, Cholesky)
        _, KgT, info = lapack.dposv(S, PCt.T)
        if info != 0:  # S not numerically positive definite: a general solve
            KgT = np.linalg.solve(S, PCt.T)
        Kg = KgT.T
        x_est = x_hat + dot(Kg, y[r] - dot(Cr, x_hat))
        # P_est = (I − K C_r) P (I − K C_r)ᵀ + K V_rr Kᵀ
        I_KC = -dot(Kg, Cr)
        I_KC.flat[:: I_KC.shape[0] + 1] += 1.0
        P_est = dot(dot(I_KC, P), I_KC.T) + dot(dot(Kg, Vr), KgT)
        return x_est, 0.5 * (P_est + P_est.T)

    def predict(self, x_est, P_est, u_rx):
        """x̂(t+1) = A x̂_est + B u_rx, P(t+1) = A P_est Aᵀ + W; x (K,), P (K, K), u (N,)."""
        dot = np.dot
        x_next = dot(self.A, x_est) + dot(self.B, u_rx)
        P_next = dot(dot(self.A, P_est), self.At) + self.W
        return x_next, 0.5 * (P_next + P_next.T)

    def step(self, x_hat, P, y, received, u_rx):
        """Update on slot t's received rows, then predict to slot t+1 (no batch axis)."""
        x_est, P_est = self.update(x_hat, P, y, received)
        return self.predict(x_est, P_est, u_rx)
