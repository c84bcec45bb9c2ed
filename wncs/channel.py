"""Radio model: finite-state Markov block fading and finite-blocklength packet error.

Pure functions over numpy arrays. Device order everywhere: the M sensors first,
then the N actuators; CSI and transition arrays have one row per device.
"""

from __future__ import annotations

import numpy as np
from scipy.special import ndtr

LOG2E = float(np.log2(np.e))


def snr(gain, p_max_dbm: float, noise_dbm: float):
    """Received SNR γ = g · P_max / σ² (linear).

    Parameters
    ----------
    gain : ndarray (...)
        Linear channel power gains.
    p_max_dbm, noise_dbm : float
        Transmit power and background noise power in dBm.
    """
    return np.asarray(gain, dtype=np.float64) * 10.0 ** ((p_max_dbm - noise_dbm) / 10.0)


def success_probability(gamma, rate: float, blocklength: int):
    """Packet success probability 1 − ε(γ) under finite blocklength (paper eq. 3).

    ε(γ) = Q((log2(1+γ) − b/l) / sqrt(V(γ)/l)),  V(γ) = (1 − (1+γ)⁻²)(log2 e)²,
    so 1 − ε = Φ(z) with z the Q argument, computed in float64 as ``ndtr(z)``.
    γ = 0 (unassigned) gives success 0.

    Parameters
    ----------
    gamma : ndarray (...)
        Linear SNR, ≥ 0.
    rate : float
        Coding rate b/l in bits per symbol.
    blocklength : int
        Blocklength l in symbols.
    """
    gamma = np.asarray(gamma, dtype=np.float64)
    if gamma.size and gamma.min() > 0:  # every pair has a gain (the service's CSI): no mask
        return _success(gamma, rate, blocklength)
    out = np.zeros_like(gamma)
    pos = gamma > 0
    out[pos] = _success(gamma[pos], rate, blocklength)
    return out


def _success(g, rate: float, blocklength: int):
    """Φ(z) of :func:`success_probability` for γ > 0."""
    # V(γ) = (1 − (1+γ)⁻²)(log2 e)²
    dispersion = (1.0 - (1.0 + g) ** -2) * LOG2E**2
    z = (np.log2(1.0 + g) - rate) / np.sqrt(dispersion / blocklength)
    return ndtr(z)


def success_table(gains, p_max_dbm: float, noise_dbm: float, rate: float, blocklength: int):
    """Success probability of each of the H gain states, shape (H,)."""
    return success_probability(snr(gains, p_max_dbm, noise_dbm), rate, blocklength)


def birth_death_matrix(stay: float, bad_bias: float, H: int):
    """Transition matrix (H, H) of one birth–death chain over ascending gain states.

    With probability ``stay`` the state is kept; otherwise it moves down with
    probability r/(1+r) and up with 1/(1+r), r = ``bad_bias``. A move that would
    leave the range at either end is reflected into staying put, which keeps the
    chain reversible: its stationary law is π_h ∝ r^(−h).
    """
    T = np.zeros((H, H))
    down = (1.0 - stay) * bad_bias / (1.0 + bad_bias)
    up = (1.0 - stay) / (1.0 + bad_bias)
    for h in range(H):
        T[h, h] = stay
        if h > 0:
            T[h, h - 1] += down
        else:
            T[h, h] += down
        if h < H - 1:
            T[h, h + 1] += up
        else:
            T[h, h] += up
    return T


def stationary(T):
    """Stationary distribution of each chain.

    Parameters
    ----------
    T : ndarray (..., H, H)
        Row-stochastic transition matrices.

    Returns
    -------
    pi : ndarray (..., H)
    """
    T = np.asarray(T, dtype=np.float64)
    H = T.shape[-1]
    flat = T.reshape(-1, H, H)
    out = np.empty((flat.shape[0], H))
    ones = np.ones((1, H))
    for i, Ti in enumerate(flat):
        # Solve πᵀ(T − I) = 0 with Σπ = 1 in the least-squares sense.
        lhs = np.vstack([(Ti - np.eye(H)).T, ones])
        rhs = np.zeros(H + 1)
        rhs[-1] = 1.0
        pi = np.linalg.lstsq(lhs, rhs, rcond=None)[0]
        pi = np.clip(pi, 0.0, None)
        out[i] = pi / pi.sum()
    return out.reshape(T.shape[:-1])


def cumulative(T):
    """Cumulative rows of transition matrices, last column forced to 1."""
    cum = np.cumsum(np.asarray(T, dtype=np.float64), axis=-1)
    cum[..., -1] = 1.0
    return cum


def sample_states(cum, u):
    """Inverse-CDF draw of one state per chain.

    Parameters
    ----------
    cum : ndarray (..., H)
        Cumulative distributions (last entry 1).
    u : ndarray (...)
        Uniforms in [0, 1).

    Returns
    -------
    h : ndarray (...) of int
        The first index whose cumulative probability exceeds u.
    """
    return np.minimum((u[..., None] >= cum).sum(axis=-1), cum.shape[-1] - 1)
