"""One construction of the networks from a config and a scenario.

``training.train`` builds a new run's actor and critics with it, ``training.reexport``
rebuilds a shipped actor with it (the input scales and the teacher then come from the
model), so the two cannot drift apart. What is built here: the base gains (the loss-aware
LQR gain F, its Riccati solution S, the schedule-aware subset gain and the bound of the
gain correction), the resolved control output, the actor, the twin critics, and the
scales of the in-graph normalisation and of the reward.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.env import TRAIN, BatchedEnv, run_policy
from wncs.lqr import SubsetGain, dlqr, modified_lqr
from wncs.policies import make_policy

from .algos import Algorithm
from .config import STATS_EPISODE0, TrainConfig
from .policies import Actor, TwinCritic

U_MAX = 20.0
"""u_max of the ``tanh`` control output, in units of the input scale u_scale."""
SUBSET_G_SCALE = 0.25
"""The ``subset`` output's gain residual is bounded by a quarter of the ``gain`` one's."""


@dataclass(frozen=True)
class BaseGains:
    """What the control outputs start from.

    Attributes
    ----------
    F : ndarray (N, K)
        Base gain of the ``residual``, ``gain`` and ``fixed`` outputs: the loss-aware LQR
        gain for the algorithm's scheduler (the plain LQR gain when its recursion does not
        converge or no loss rates are stored), or td3_prio's fixed controller.
    S : ndarray (K, K)
        The Riccati solution of that loss-aware LQR (VoI feature, critic baseline).
    subset_gain : SubsetGain
        sa_lqr's schedule-aware gain over S: the cloning target and the ``subset`` and
        ``turns`` outputs' solve.
    g_scale : ndarray (N, K)
        Per-entry bound of the gain correction (:func:`gain_bound`).
    """

    F: np.ndarray
    S: np.ndarray
    subset_gain: SubsetGain
    g_scale: np.ndarray


def stored_rates(loss_rates, scheduler: str, sc):
    if not loss_rates or scheduler not in loss_rates:
        raise ValueError(f"no stored loss rates for '{scheduler}' on '{sc.name}' "
                         f"(python -m sim loss-rates)")
    return loss_rates[scheduler]


def base_gains(sc, algo: Algorithm, loss_rates) -> BaseGains:
    A, B, Q, R, beta = sc.A, sc.B, sc.Q, sc.R, sc.beta
    F_lqr, S_lqr = dlqr(A, B, Q, R, beta)
    F, S = F_lqr, S_lqr
    if loss_rates and algo.rates_of in loss_rates:
        sol = modified_lqr(A, B, Q, R, beta, loss_rates[algo.rates_of])
        if sol.converged:
            F, S = sol.F, sol.S
    subset_gain = SubsetGain(A, B, R, S, beta)
    if algo.fixed_controller == "lqr":
        F = F_lqr
    elif algo.fixed_controller == "modified_lqr":
        F = modified_lqr(A, B, Q, R, beta, stored_rates(loss_rates, "aoi_greedy", sc)).F
    return BaseGains(F, S, subset_gain, gain_bound(subset_gain, F))


def gain_bound(subset_gain: SubsetGain, F) -> np.ndarray:
    """Per-entry bound of the gain correction: 1.5 × the largest |F_S − F| over actuator
    subsets S (all of them up to N = 10, else 2,000 drawn with seed 0), plus 5 % of max |F|."""
    G, H = subset_gain.G, subset_gain.H
    N = G.shape[0]
    rng = np.random.default_rng(0)
    masks = ([np.array([(i >> n) & 1 for n in range(N)], bool) for i in range(1, 2**N)]
             if N <= 10 else [rng.random(N) < 0.5 for _ in range(2000)])
    diff = np.zeros_like(F)
    for m in masks:
        if not m.any():
            continue
        Fm = np.linalg.solve(G[np.ix_(m, m)], H[m])
        diff[m] = np.maximum(diff[m], np.abs(Fm - F[m]))
    return 1.5 * diff + 0.05 * np.abs(F).max()


def radio_constants(sc) -> tuple[float, float, float]:
    """(P_max/σ² linear, rate b/l, blocklength l): what κ̂ = 1 − ε(γ) needs in the graph."""
    return (10.0 ** ((sc.p_max_dbm - sc.noise_dbm) / 10.0), sc.rate, sc.blocklength)


def voi_matrices(sc, S) -> dict:
    return {"C": sc.C, "S": S, "V": sc.V, "B": sc.B, "A": sc.A, "R": sc.R}


def input_scales(sc, policy, seed: int) -> dict:
    """Input and reward scales from 32 TRAIN-purpose episodes (ids from STATS_EPISODE0) of
    ``policy`` (the teacher, else aoi_greedy+lqr): 75 % quantiles of |x̂|, |P| and the
    nonzero |u|, and the median episode's per-slot cost ``c_ref``."""
    pol = policy or make_policy("aoi_greedy+lqr", sc)
    env = BatchedEnv(sc, 32)
    xs, ps, us, cs = [], [], [], []

    def on_slot(t, D, u, info):
        xs.append(np.abs(env.x_hat).ravel())
        ps.append(np.abs(env.P).ravel())
        us.append(np.abs(u[u != 0]))
        cs.append(info["cost"])  # (32,) per slot

    run_policy(env, pol, seed, STATS_EPISODE0 + np.arange(32), TRAIN, on_slot=on_slot)
    q = lambda v: float(np.quantile(np.concatenate(v), 0.75)) if np.concatenate(v).size \
        else 1.0  # noqa: E731
    u_scale = max(q(us), 1e-3)
    return {"x_scale": max(q(xs), 1e-3), "p_scale": max(q(ps), 1e-3), "u_scale": u_scale,
            "u_max": U_MAX * u_scale,
            # median episode cost: the mean is dominated by a few blow-up episodes
            "c_ref": float(np.median(np.stack(cs).mean(axis=0)))}


def reward_multiplier(cfg: TrainConfig, scales: dict, beta: float) -> float:
    """r = −c · multiplier: (1 − β) · reward_scale / c_ref with ``scale_reward``, else 1."""
    return (cfg.reward_scale * (1 - beta) / scales["c_ref"]) if cfg.scale_reward else 1.0


def build_actor(cfg: TrainConfig, sc, algo: Algorithm, gains: BaseGains, teacher: str,
                scales: dict) -> Actor:
    """The untrained actor: ``scales`` holds x_scale, p_scale and u_scale (u_max is
    U_MAX · u_scale); ``teacher`` is the resolved one (not ``auto``)."""
    control = algo.control_output(teacher)
    return Actor(sc.K, sc.M, sc.N, sc.L, com=algo.com_shape(sc), control_output=control,
                 cascade=cfg.cascade, layernorm=cfg.layernorm, hidden=cfg.hidden,
                 use_aoi=cfg.aoi, shared=algo.shared_trunk,
                 x_scale=scales["x_scale"], p_scale=scales["p_scale"],
                 u_scale=scales["u_scale"], u_max=U_MAX * scales["u_scale"], F=gains.F,
                 g_scale=gains.g_scale * (SUBSET_G_SCALE if control == "subset" else 1),
                 subset=(gains.subset_gain.G, gains.subset_gain.H),
                 radio=radio_constants(sc) if cfg.kappa_feature else None,
                 voi=voi_matrices(sc, gains.S) if cfg.voi_feature else None,
                 com_prior=algo.com_prior(teacher))


def build_critic(cfg: TrainConfig, sc, gains: BaseGains, scales: dict, n_com: int,
                 reward_mult: float) -> TwinCritic:
    """The twin critics over the actor's a_com (``n_com`` values) and a_ctrl; with
    ``critic_baseline`` each starts at the analytic LQR value in the reward's units."""
    baseline = None
    if cfg.critic_baseline:
        baseline = {"A": sc.A, "B": sc.B, "Q": sc.Q, "R": sc.R, "S": gains.S, "beta": sc.beta,
                    "scale": reward_mult}
    return TwinCritic(sc.K, sc.M, sc.N, sc.L, n_com=n_com, layernorm=cfg.layernorm,
                      hidden=cfg.hidden, use_aoi=cfg.aoi, x_scale=scales["x_scale"],
                      p_scale=scales["p_scale"], u_scale=scales["u_scale"], baseline=baseline)
