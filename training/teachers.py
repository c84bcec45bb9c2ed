"""The warm start's teachers: which heuristic to clone, and what cloning it means.

A teacher is one of the heuristics ``sa_aoi``, ``voi``, ``alt_aoi`` (each + sa_lqr).
``teacher = auto`` picks the one with the lowest J on held-out TRAIN-purpose episodes;
the actor's a_com target is the teacher's matching weight over its per-plant maximum,
which the κ = success embedding maps to the teacher's matching. No torch.
"""

from __future__ import annotations

import numpy as np

from sim.env import TRAIN
from sim.evaluate import evaluate_policy
from wncs.policies import LinearController, Policy, make_policy

from . import embedding
from .config import SELECTION_EPISODE0


def warm_start(teacher: str, sc, loss_rates: dict, F_blind):
    """What the prior-started actor does before any training, as a numpy policy: the
    teacher's matching with the matching-blind gain −F x̂ of the ``gain`` output (sa_aoi,
    voi), or alt_aoi+sa_lqr, which the ``turns`` output reproduces (it knows the set)."""
    h = make_policy(f"{teacher}+sa_lqr", sc, loss_rates)
    if teacher == "alt_aoi":
        return h
    return Policy(f"{teacher} warm start", sc, h.scheduler, LinearController(F_blind))


def choose_teacher(sc, loss_rates: dict, seed: int, episodes: int = 100,
                   teachers=("sa_aoi", "voi"), F_blind=None) -> tuple[str, dict]:
    """The teacher (sa_aoi, voi or alt_aoi) with the lowest J on held-out TRAIN-purpose
    episodes (ids from SELECTION_EPISODE0) — never the EVAL seeds. Judged by the
    heuristic itself (``<teacher>+sa_lqr``), or, given ``F_blind`` (the actor's base gain),
    by its warm start (:func:`warm_start`): the control branch cannot see the matching,
    which costs the sa_aoi and voi starts 5–15 % and the alt_aoi start nothing."""
    def pol(t):
        return (make_policy(f"{t}+sa_lqr", sc, loss_rates) if F_blind is None
                else warm_start(t, sc, loss_rates, F_blind))

    J = {t: evaluate_policy(sc, pol(t), episodes, seed, purpose=TRAIN,
                            episode0=SELECTION_EPISODE0)["J"] for t in teachers}
    return min(J, key=J.get), J


def cloning_target(teacher: str, heuristic, obs, com_prior: bool) -> np.ndarray:
    """The teacher's matching weight per device over its per-plant maximum (B, M+N)."""
    if teacher == "voi" and heuristic is not None:
        v = heuristic.scheduler.values(obs)
        if com_prior:  # the teacher's own weight, as the prior computes it
            v = v + 1e-3
        return v / np.maximum(v.max(axis=1, keepdims=True), 1e-300)
    if teacher == "alt_aoi" and heuristic is not None:
        w = heuristic.scheduler.device_weights(obs.aoi)
        return w / w.max(axis=1, keepdims=True)
    return embedding.sa_aoi_target(obs.aoi)
