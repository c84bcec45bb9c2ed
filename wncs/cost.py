"""One-step cost c(t) = x̂ᵀQx̂ + Tr(QP) + u_rxᵀRu_rx (paper eq. 13) and its three parts."""

from __future__ import annotations

import numpy as np


def cost_parts(x_hat, P, u_rx, Q, R):
    """The state, estimation and control parts of the one-step cost.

    Parameters
    ----------
    x_hat : ndarray (B, K)
        Prior estimate of the slot, x̂(t).
    P : ndarray (B, K, K)
        Prior covariance of the slot, P(t).
    u_rx : ndarray (B, N)
        Input applied in the slot, u_rx(t).

    Returns
    -------
    state, estimation, control : ndarray (B,)
    """
    state = np.einsum("bi,ij,bj->b", x_hat, Q, x_hat)
    estimation = np.einsum("ij,bji->b", Q, P)
    control = np.einsum("bi,ij,bj->b", u_rx, R, u_rx)
    return state, estimation, control


def true_cost(x, u_rx, Q, R):
    """x(t)ᵀQx(t) + u_rx(t)ᵀRu_rx(t) on the (clipped) true state, shape (B,)."""
    return np.einsum("bi,ij,bj->b", x, Q, x) + np.einsum("bi,ij,bj->b", u_rx, R, u_rx)


def aoi_next(aoi, delivered):
    """Age of information after a slot: 0 on success, +1 otherwise.

    Sensors age by the slots since their last packet arrived, actuators by the
    slots since their last command was acknowledged.

    Parameters
    ----------
    aoi : ndarray (B, M+N) of int
    delivered : ndarray (B, M+N) of bool
    """
    return np.where(delivered, 0, aoi + 1)
