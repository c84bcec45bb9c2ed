"""Knowledge-assisted embedding and the action mappings of the DRL baselines (SPEC §3).

Turns an actor's scheduling output into a channel assignment D (B, M+N, L).
Pure numpy + wncs, no torch: :mod:`training.onnx_policy` (and a service) reuse it.

- gca: weights a_com ⊙ κ(G) in float64, then max-weight matching (MBGM), matched
  pairs with weight ≤ 1e-6 dropped; κ = success probability 1 − ε(γ) (default),
  ``gain`` (raw CSI, the paper), ``log-gain`` (log10 g + 11 > 0) or ``none``.
- prio: p ∈ [0,1]^{M+N} in place of AoI in the aoi_greedy allocation.
- thresh: keep w_dl > 0.5, assign greedily by descending w, one-to-one.
- round: c ∈ [0,1]^L, channel l → device ⌊c_l (M+N+1)⌋ − 1 (−1 idle), conflicts to the lower l.
"""

from __future__ import annotations

import numpy as np

from wncs.matching import DROP_BELOW, assign_batch
from wncs.policies import success_weights

KNOWLEDGE = ("success", "gain", "log-gain", "none")


def kappa(scenario, csi, knowledge: str = "success"):
    """κ(G) (B, M+N, L) float64 from raw linear gains csi (B, M+N, L)."""
    g = np.asarray(csi, dtype=np.float64)
    if knowledge == "success":
        return success_weights(scenario, g)
    if knowledge == "gain":
        return g
    if knowledge == "log-gain":
        return np.log10(np.maximum(g, 1e-300)) + 11.0
    if knowledge == "none":
        return np.ones_like(g)
    raise ValueError(f"knowledge '{knowledge}' unknown (choose from {', '.join(KNOWLEDGE)})")


def gca_assign(a_com, kap):
    """MBGM on a_com ⊙ κ in float64: (B, M+N, L), (B, M+N, L) → D (B, M+N, L) bool."""
    return assign_batch(np.asarray(a_com, dtype=np.float64) * kap, DROP_BELOW)


def prio_assign(p, csi):
    """aoi_greedy allocation with priorities p (B, M+N) in place of AoI (ties: lower index)."""
    p = np.asarray(p, dtype=np.float64)
    csi = np.asarray(csi, dtype=np.float64)
    B, Dn, L = csi.shape
    order = np.argsort(-p, axis=1, kind="stable")[:, :L]
    free = np.ones((B, L), dtype=bool)
    D = np.zeros((B, Dn, L), dtype=bool)
    rows = np.arange(B)
    for i in range(L):
        dev = order[:, i]
        g = np.where(free, csi[rows, dev], -np.inf)
        ch = g.argmax(axis=1)
        D[rows, dev, ch] = True
        free[rows, ch] = False
    return D


def thresh_assign(w):
    """Pairs with w > 0.5, greedily by descending w, each device and channel once."""
    w = np.asarray(w, dtype=np.float64)
    B, Dn, L = w.shape
    D = np.zeros(w.shape, dtype=bool)
    flat = np.where(w > 0.5, w, -np.inf).reshape(B, -1)
    order = np.argsort(-flat, axis=1, kind="stable")
    dev_free = np.ones((B, Dn), dtype=bool)
    ch_free = np.ones((B, L), dtype=bool)
    rows = np.arange(B)
    for i in range(min(Dn * L, Dn * L)):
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


def round_assign(c, n_devices: int):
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


def assign(scenario, mapping: str, a_com, csi, knowledge: str = "success", kap=None):
    """Assignment D from the scheduling output of any algorithm.

    mapping : ``gca`` (a_com (B, M+N, L)), ``prio`` (B, M+N), ``thresh`` (B, M+N, L),
    ``round`` (B, L).
    """
    if mapping == "gca":
        return gca_assign(a_com, kappa(scenario, csi, knowledge) if kap is None else kap)
    if mapping == "prio":
        return prio_assign(a_com, csi)
    if mapping == "thresh":
        return thresh_assign(a_com)
    if mapping == "round":
        return round_assign(a_com, scenario.D)
    raise ValueError(f"mapping '{mapping}' unknown (gca, prio, thresh, round)")


def sa_aoi_target(aoi):
    """a_com that makes the gca embedding with κ = success reproduce sa_aoi's matching:
    (AoI_d + 1) normalised by its per-plant maximum, broadcast over channels. aoi (B, M+N)."""
    a = np.asarray(aoi, dtype=np.float64) + 1.0
    return a / a.max(axis=1, keepdims=True)
