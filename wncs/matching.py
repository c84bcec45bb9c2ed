"""Max-weight bipartite matching of devices to channels (MBGM).

Weights are (M+N)×L, rows = devices (sensors first). Each device gets at most
one channel and each channel at most one device.
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import linear_sum_assignment

DROP_BELOW = 1e-6


def assign(weights, drop_below: float = DROP_BELOW):
    """Maximum-weight matching; matched pairs with weight ≤ ``drop_below`` are dropped.

    Parameters
    ----------
    weights : ndarray (M+N, L)

    Returns
    -------
    D : ndarray (M+N, L) of bool
        The assignment matrix.
    """
    w = np.asarray(weights, dtype=np.float64)
    rows, cols = linear_sum_assignment(w, maximize=True)
    keep = w[rows, cols] > drop_below
    D = np.zeros(w.shape, dtype=bool)
    D[rows[keep], cols[keep]] = True
    return D


def assign_batch(weights, drop_below: float = DROP_BELOW):
    """:func:`assign` over a leading batch axis: (B, M+N, L) → (B, M+N, L) bool."""
    w = np.asarray(weights, dtype=np.float64)
    D = np.zeros(w.shape, dtype=bool)
    for b in range(w.shape[0]):
        rows, cols = linear_sum_assignment(w[b], maximize=True)
        keep = w[b, rows, cols] > drop_below
        D[b, rows[keep], cols[keep]] = True
    return D


def channel_of(D):
    """Channel of each device, −1 when it has none.

    Parameters
    ----------
    D : ndarray (..., M+N, L) of bool

    Returns
    -------
    ch : ndarray (..., M+N) of int
    """
    D = np.asarray(D, dtype=bool)
    return np.where(D.any(axis=-1), D.argmax(axis=-1), -1)


def from_channels(ch, L: int):
    """Inverse of :func:`channel_of`: (..., M+N) channel indices (−1 none) → D."""
    ch = np.asarray(ch)
    D = np.zeros(ch.shape + (L,), dtype=bool)
    idx = np.nonzero(ch >= 0)
    D[idx + (ch[idx],)] = True
    return D


def split(D, M: int):
    """Per-sensor and per-actuator channel lists, ``None`` for no channel.

    Parameters
    ----------
    D : ndarray (M+N, L) of bool

    Returns
    -------
    sensor_channels : list of int | None, length M
    actuator_channels : list of int | None, length N
    """
    ch = channel_of(D)
    out = [int(c) if c >= 0 else None for c in ch]
    return out[:M], out[M:]


def is_valid(D) -> bool:
    """True when no device holds two channels and no channel serves two devices."""
    D = np.asarray(D, dtype=bool)
    return bool((D.sum(axis=-1) <= 1).all() and (D.sum(axis=-2) <= 1).all())
