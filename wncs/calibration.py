"""Actuator loss rates of a scheduler, from the radio alone (pure numpy).

E_n = 1 − (fraction of slots in which actuator n was scheduled and its command
decoded), the input of the loss-aware controllers (``modified_lqr``, ``sa_lqr``,
SPEC §3). None of the schedulers that have loss rates looks at the estimate
(x̂, P): they see the slot index, the AoI and the CSI, and the randomised ones
their policy stream. The deliveries therefore depend only on the channel chains,
the packet draws and the policy stream, and the plant, its noise and the
controller need not be simulated.

The streams are laid out as the simulator lays out an episode's streams
(SPEC §2, common random numbers): ``SeedSequence([seed, purpose, episode])``
spawns channel, process, measurement, packet and policy streams in that order;
the channel stream first draws G(0) from the stationary laws, then one uniform
per chain and slot, the packet stream one uniform per device and slot. With the
same (seed, purpose, episodes) the rates equal the simulator's to the last bit.

No I/O here; the service runs :func:`loss_rates` in the background for a scenario
without stored rates, ``python -m sim loss-rates`` offline for the stored file.
"""

from __future__ import annotations

import numpy as np

from .channel import sample_states
from .cost import aoi_next
from .policies import LOSS_AWARE_SCHEDULERS, Observation, PolicyError, make_scheduler
from .scenario import Scenario

CALIBRATION = 2
"""Stream purpose of calibration runs, disjoint from evaluation (0) and training (1)."""
FALLBACKS = ("sa_aoi+sa_lqr", "voi+sa_lqr", "alt_aoi+sa_lqr")
"""The schedule-aware heuristics (SPEC §3, ours) among which a scenario's fallback is
chosen: the best of them that needs no trained model."""
DEFAULT_FALLBACK = "sa_aoi+sa_lqr"
"""The fallback of a scenario whose candidates nobody has evaluated."""
SEED = 7
"""Calibration seed of the stored loss rates (``models/loss_rates.json``)."""
EPISODES = 50
SLOTS = 100


def streams(seed: int, episode: int, purpose: int = CALIBRATION):
    """(channel, packet, policy) generators of one episode, in the simulator's layout."""
    ss = np.random.SeedSequence([int(seed), int(purpose), int(episode)])
    channel, _process, _measurement, packet, policy = (
        np.random.default_rng(s) for s in ss.spawn(5))
    return channel, packet, policy


def deliveries(scenario: Scenario, scheduler: str, seed: int = SEED, episodes: int = EPISODES,
               slots: int = SLOTS, purpose: int = CALIBRATION, group: int | None = None,
               between=None):
    """Which scheduled devices got through, slot by slot, over episodes 0..episodes−1.

    Parameters
    ----------
    scheduler : str
        One of :data:`wncs.policies.LOSS_AWARE_SCHEDULERS`.
    group : int, optional
        Episodes run side by side (default: all). The episodes are independent, so the
        result does not depend on it; smaller groups make shorter steps.
    between : callable, optional
        Called with no argument after each slot of each group (e.g. to let other
        threads run).

    Returns
    -------
    delivered : ndarray (slots, episodes, M+N) of bool
    """
    if scheduler not in LOSS_AWARE_SCHEDULERS:
        raise PolicyError(f"scheduler '{scheduler}' has no loss rates (known: "
                          f"{', '.join(LOSS_AWARE_SCHEDULERS)})")
    episodes = int(episodes)
    group = episodes if group is None else max(1, int(group))
    out = np.empty((slots, episodes, scenario.D), dtype=bool)
    for start in range(0, episodes, group):
        idx = range(start, min(episodes, start + group))
        out[:, idx.start:idx.stop] = _deliveries(scenario, scheduler, seed, idx, slots,
                                                 purpose, between)
    return out


def _deliveries(sc: Scenario, scheduler: str, seed: int, episodes, slots: int, purpose: int,
                between):
    B, Dn, L = len(episodes), sc.D, sc.L
    rngs = [streams(seed, e, purpose) for e in episodes]
    # G(0) from each chain's stationary law, then one uniform per chain and slot; the
    # simulator draws the same numbers in chunks of slots, in the same order
    u0 = np.stack([ch.random((Dn, L)) for ch, _, _ in rngs])
    u_ch = np.stack([ch.random((slots, Dn, L)) for ch, _, _ in rngs], axis=1)
    u_pk = np.stack([pk.random((slots, Dn)) for _, pk, _ in rngs], axis=1)
    sched = make_scheduler(scheduler, sc)
    sched.reset([pol for _, _, pol in rngs])
    succ, gains, cum = sc.success, sc.gains, sc.cum_transitions
    d_idx, l_idx = np.arange(Dn)[:, None], np.arange(L)[None, :]
    h = sample_states(sc.cum_stationary[None], u0)  # (B, M+N, L)
    aoi = np.zeros((B, Dn), dtype=np.int64)
    x_hat, P, u_prev = np.zeros((B, sc.K)), np.zeros((B, sc.K, sc.K)), np.zeros((B, sc.N))
    t_all = np.arange(slots, dtype=np.int64)
    out = np.empty((slots, B, Dn), dtype=bool)
    for t in range(slots):
        obs = Observation(t=np.full(B, t_all[t]), x_hat=x_hat, P=P, u_prev=u_prev,
                          csi=gains[h], aoi=aoi)
        D = sched.schedule(obs)
        has = D.any(axis=2)
        h_assigned = np.take_along_axis(h, D.argmax(axis=2)[:, :, None], axis=2)[:, :, 0]
        # a packet gets through when it was scheduled and its uniform is below 1 − ε(γ)
        delivered = u_pk[t] < np.where(has, succ[h_assigned], 0.0)
        sched.observe(D, delivered)
        aoi = aoi_next(aoi, delivered)
        h = sample_states(cum[d_idx, l_idx, h], u_ch[t])
        out[t] = delivered
        if between is not None:
            between()
    return out


def loss_rates(scenario: Scenario, scheduler: str, seed: int = SEED, episodes: int = EPISODES,
               slots: int = SLOTS, purpose: int = CALIBRATION, group: int | None = None,
               between=None):
    """E (N,): the share of slots in which each actuator's command did not get through.

    Same parameters as :func:`deliveries`.
    """
    delivered = deliveries(scenario, scheduler, seed, episodes, slots, purpose, group, between)
    return 1.0 - delivered[:, :, scenario.M :].mean(axis=(0, 1))
