"""From an actor's scheduling output to a channel assignment (SPEC §3), pure numpy.

- ``gca``: the knowledge-assisted embedding, MBGM on a_com ⊙ κ(G) in float64,
  matched pairs with weight ≤ 1e-6 dropped; κ = success probability 1 − ε(γ)
  (default), ``gain`` (the raw CSI of the paper), ``log-gain`` (log10 g + 11 > 0)
  or ``none``.
- ``prio``: priorities p ∈ [0,1]^{M+N} in place of AoI in the aoi_greedy allocation.
- ``thresh``: pairs with w > 0.5, greedily by descending w, one-to-one.
- ``round``: c ∈ [0,1]^L, channel l → device ⌊c_l (M+N+1)⌋ − 1 (−1 idle),
  a device taken twice keeps the lower l.

Every function is batched: a leading axis B of plants.
"""

from __future__ import annotations

import numpy as np

from .channel import snr, success_probability
from .matching import DROP_BELOW, assign_batch
from .scenario import Scenario

KNOWLEDGE = ("success", "gain", "log-gain", "none")
MAPPINGS = ("gca", "prio", "thresh", "round")


class MappingError(ValueError):
    """An unknown knowledge or mapping name."""


def success_weights(scenario: Scenario, csi):
    """κ(G) = 1 − ε(γ), the packet success probability of every (device, channel) pair."""
    return success_probability(
        snr(csi, scenario.p_max_dbm, scenario.noise_dbm), scenario.rate, scenario.blocklength
    )


def knowledge(kind: str, scenario: Scenario, csi):
    """κ(G) of the knowledge-assisted embedding, float64 (B, M+N, L)."""
    csi = np.asarray(csi, dtype=np.float64)
    if kind == "success":
        return success_weights(scenario, csi)
    if kind == "gain":
        return csi
    if kind == "log-gain":
        return np.log10(np.maximum(csi, 1e-300)) + 11.0
    if kind == "none":
        return np.ones_like(csi)
    raise MappingError(f"unknown knowledge '{kind}' (known: {', '.join(KNOWLEDGE)})")


def priority_allocation(p, csi):
    """Devices in descending p (ties: lower index) each take the remaining channel with the
    highest gain (ties: lower l) until all L channels are taken: aoi_greedy with p for AoI.

    p (B, M+N), csi (B, M+N, L) → D (B, M+N, L) bool.
    """
    csi = np.asarray(csi, dtype=np.float64)
    B, Dn, L = csi.shape
    order = np.argsort(-np.asarray(p, dtype=np.float64), axis=1, kind="stable")[:, :L]
    free = np.ones((B, L), dtype=bool)
    D = np.zeros((B, Dn, L), dtype=bool)
    rows = np.arange(B)
    for i in range(L):
        dev = order[:, i]
        g = np.where(free, csi[rows, dev], -np.inf)
        ch = g.argmax(axis=1)  # first maximum: ties go to the lower l
        D[rows, dev, ch] = True
        free[rows, ch] = False
    return D


def threshold_mapping(w):
    """Pairs with w > 0.5, greedily by descending w, each device and channel once.

    w (B, M+N, L) → D (B, M+N, L) bool.
    """
    w = np.asarray(w, dtype=np.float64)
    B, Dn, L = w.shape
    D = np.zeros(w.shape, dtype=bool)
    flat = np.where(w > 0.5, w, -np.inf).reshape(B, -1)
    order = np.argsort(-flat, axis=1, kind="stable")
    dev_free = np.ones((B, Dn), dtype=bool)
    ch_free = np.ones((B, L), dtype=bool)
    rows = np.arange(B)
    for i in range(Dn * L):
        idx = order[:, i]
        ok = np.isfinite(flat[rows, idx])
        if not ok.any():
            break
        d, l = idx // L, idx % L
        take = ok & dev_free[rows, d] & ch_free[rows, l]
        D[rows[take], d[take], l[take]] = True
        dev_free[rows[take], d[take]] = False
        ch_free[rows[take], l[take]] = False
    return D


def rounded_mapping(c, n_devices: int):
    """Rounded-off mapping: c (B, L) → D (B, M+N, L); a device taken twice keeps the lower l."""
    c = np.asarray(c, dtype=np.float64)
    B, L = c.shape
    dev = np.floor(np.clip(c, 0.0, 1.0) * (n_devices + 1)).astype(int) - 1
    dev = np.minimum(dev, n_devices - 1)
    D = np.zeros((B, n_devices, L), dtype=bool)
    taken = np.zeros((B, n_devices), dtype=bool)
    rows = np.arange(B)
    for l in range(L):
        d = dev[:, l]
        ok = d >= 0
        ok[ok] &= ~taken[rows[ok], d[ok]]
        D[rows[ok], d[ok], l] = True
        taken[rows[ok], d[ok]] = True
    return D


def gca_assign(a_com, kap):
    """MBGM on a_com ⊙ κ in float64: (B, M+N, L), (B, M+N, L) → D (B, M+N, L) bool."""
    return assign_batch(np.asarray(a_com, dtype=np.float64) * kap, DROP_BELOW)


def assign(scenario: Scenario, mapping: str, a_com, csi, kind: str = "success", kap=None):
    """Assignment D (B, M+N, L) from the scheduling output of any algorithm.

    mapping : ``gca`` (a_com (B, M+N, L)), ``prio`` (B, M+N), ``thresh`` (B, M+N, L),
    ``round`` (B, L). ``kap`` reuses a κ(G) already computed (gca only).
    """
    if mapping == "gca":
        return gca_assign(a_com, knowledge(kind, scenario, csi) if kap is None else kap)
    if mapping == "prio":
        return priority_allocation(a_com, csi)
    if mapping == "thresh":
        return threshold_mapping(a_com)
    if mapping == "round":
        return rounded_mapping(a_com, scenario.D)
    raise MappingError(f"unknown mapping '{mapping}' (known: {', '.join(MAPPINGS)})")
