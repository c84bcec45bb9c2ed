"""Knowledge-assisted embedding for the training loop, and the sa_aoi cloning target.

Turns an actor's scheduling output into a channel assignment D (B, M+N, L); the
mappings themselves live in :mod:`wncs.mappings` (shared with the simulator and the
service, which also holds the DRL baselines' priority, threshold and rounded-off
mappings). No torch.

- gca: weights a_com ⊙ κ(G) in float64, then max-weight matching (MBGM), matched
  pairs with weight ≤ 1e-6 dropped; κ = success probability 1 − ε(γ) (default),
  ``gain`` (raw CSI, the paper), ``log-gain`` (log10 g + 11 > 0) or ``none``.
- prio: p ∈ [0,1]^{M+N} in place of AoI in the aoi_greedy allocation.
- thresh: keep w_dl > 0.5, assign greedily by descending w, one-to-one.
- round: c ∈ [0,1]^L, channel l → device ⌊c_l (M+N+1)⌋ − 1 (−1 idle), conflicts to the lower l.
"""

from __future__ import annotations

import numpy as np

from wncs.mappings import KNOWLEDGE, assign, gca_assign, knowledge

__all__ = ["KNOWLEDGE", "assign", "gca_assign", "kappa", "sa_aoi_target"]


def kappa(scenario, csi, kind: str = "success"):
    """κ(G) (B, M+N, L) float64 from raw linear gains: :func:`wncs.mappings.knowledge`."""
    return knowledge(kind, scenario, csi)


def sa_aoi_target(aoi):
    """a_com that makes the gca embedding with κ = success reproduce sa_aoi's matching:
    (AoI_d + 1) normalised by its per-plant maximum, broadcast over channels. aoi (B, M+N)."""
    a = np.asarray(aoi, dtype=np.float64) + 1.0
    return a / a.max(axis=1, keepdims=True)
