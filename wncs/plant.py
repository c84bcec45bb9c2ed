"""The true plant: x(t+1) = clip(A x(t) + B u_rx(t) + w(t), −x_max, x_max); y = C x + v."""

from __future__ import annotations

import numpy as np


def step(x, u_rx, w, A, B, x_max: float):
    """Advance the true state one slot with saturation.

    Parameters
    ----------
    x : ndarray (B, K)
    u_rx : ndarray (B, N)
        Inputs actually applied (zero where the command was lost).
    w : ndarray (B, K)
        Process noise of the slot.
    """
    return np.clip(x @ A.T + u_rx @ B.T + w, -x_max, x_max)


def measure(x, v, C):
    """Sensor outputs y(t) = C x(t) + v(t), shape (B, M)."""
    return x @ C.T + v
