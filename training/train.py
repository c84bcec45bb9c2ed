"""Train GCA-DRL or a DRL baseline on the batched environment; evaluate; export ONNX.

``python -m training.train --scenario F --algo gca|td3_ctrl|td3_prio|single_td3
--episodes 3000 --seed 0 --out DIR [--preset paper|improved] [--resume] ...``

The loop, in the textbook order: act (actor + exploration noise → embedding →
matching → masked commands), step the B plants, store, and after a warm-up do
``updates_per_step`` TD3 updates per batched step. The improved preset first
plays ``bc_episodes`` episodes with sa_aoi+sa_lqr, clones it (actor), pretrains
the critics on its data, and then fine-tunes with TD3 plus a behaviour-cloning
term; held-out validation episodes pick the exported actor. Writes into DIR:
``config.json``, ``curve.csv``, ``curve.png``, ``checkpoint.pt`` (every
``checkpoint_every`` episodes; ``--resume`` continues from it), ``actor.onnx``
and ``eval.json`` (SPEC §2: 100 episodes, seed 0, EVAL purpose, deterministic,
with the paired difference to sa_aoi+sa_lqr on the same seeds).
"""

from __future__ import annotations

import argparse
import copy
import csv
import fcntl
import json
import math
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sim.calibrate import load_loss_rates
from sim.env import EVAL, TRAIN, BatchedEnv, run_policy
from sim.paths import scenario_path
from wncs.lqr import SubsetGain, dlqr, modified_lqr
from wncs.policies import LinearController, Policy, make_policy, make_scheduler
from wncs.scenario import load

from . import embedding
from .algorithm import TD3, DivergedError
from .buffers import ReplayBuffer
from .config import CONTROL_OUTPUTS, TEACHERS, TrainConfig, improved, paper_faithful
from .export import export_actor
from .policies import Actor, TwinCritic, com_shape

VAL_EPISODE0 = 1_000_000  # validation episode ids (TRAIN purpose), disjoint from training ids
STATS_EPISODE0 = 2_000_000  # normalisation statistics episodes
SELECTION_EPISODE0 = 3_000_000  # teacher choice and model selection between runs
F32_CLAMP = 1e15


class ConfigMismatchError(ValueError):
    """A checkpoint that belongs to another scenario or model shape."""


class RunInUseError(ValueError):
    """Another process is training into the same run directory."""


def _f32(a):
    return np.clip(np.nan_to_num(np.asarray(a, dtype=np.float64), nan=0.0), -F32_CLAMP,
                   F32_CLAMP).astype(np.float32)


def obs_tensors(obs, use_aoi: bool) -> dict:
    s = {"x_hat": torch.from_numpy(_f32(obs.x_hat)), "P": torch.from_numpy(_f32(obs.P)),
         "u_prev": torch.from_numpy(_f32(obs.u_prev)), "csi": torch.from_numpy(_f32(obs.csi))}
    if use_aoi:
        s["aoi"] = torch.from_numpy(_f32(obs.aoi))
    return s


def mapping_of(cfg: TrainConfig) -> str:
    if cfg.algo == "gca":
        return "gca"
    if cfg.algo == "td3_ctrl":
        return "fixed"
    if cfg.algo == "td3_prio":
        return "prio"
    return cfg.mapping


class ActorPolicy:
    """A torch actor as a deterministic wncs-style policy (validation, final evaluation)."""

    no_contention = False

    def __init__(self, actor, sc, cfg: TrainConfig, scheduler=None):
        self.actor, self.sc, self.cfg = actor, sc, cfg
        self.mapping = mapping_of(cfg)
        self.scheduler = scheduler
        self.name = cfg.algo
        self.randomised = bool(scheduler is not None and scheduler.randomised)

    def reset(self, rngs):
        if self.scheduler is not None:
            self.scheduler.reset(rngs)

    def act(self, obs):
        with torch.no_grad():
            a_com, a_ctrl = self.actor(**obs_tensors(obs, self.actor.use_aoi))
        if self.scheduler is not None:
            D = self.scheduler.schedule(obs)
        else:
            D = embedding.assign(self.sc, self.mapping, a_com.double().numpy(), obs.csi,
                                 self.cfg.knowledge)
        sched = D[:, self.sc.M:].any(axis=2)
        return D, np.where(sched, a_ctrl.double().numpy(), 0.0)

    def observe(self, D, delivered):
        if self.scheduler is not None:
            self.scheduler.observe(D, delivered)


def evaluate(policy, sc, episodes: int, seed: int, purpose: int = EVAL, episode0: int = 0,
             batch: int = 100) -> dict:
    """J (per slot), its standard error over episodes, J_true, parts; per-episode costs."""
    per_ep, parts, tc = [], {"state": [], "estimation": [], "control": []}, []
    for start in range(0, episodes, batch):
        n = min(batch, episodes - start)
        env = BatchedEnv(sc, n)
        out = run_policy(env, policy, seed, episode0 + start + np.arange(n), purpose)
        per_ep.append(out["cost"].mean(axis=1))
        tc.append(out["true_cost"].mean(axis=1))
        for k in parts:
            parts[k].append(out[k].mean(axis=1))
    c = np.concatenate(per_ep)
    return {"J": float(c.mean()), "J_se": float(c.std(ddof=1) / math.sqrt(len(c))) if len(c) > 1
            else 0.0, "J_true": float(np.concatenate(tc).mean()),
            "parts": {k: float(np.concatenate(v).mean()) for k, v in parts.items()},
            "episodes": episodes, "seed": seed, "per_episode": c}


def warm_start(teacher: str, sc, loss_rates: dict, F_blind):
    """What the prior-started actor does before any training, as a numpy policy: the
    teacher's matching with the matching-blind gain −F x̂ of the ``gain`` output (sa_aoi,
    voi), or alt_aoi+sa_lqr, which the ``turns`` output reproduces (it knows the set)."""
    h = make_policy(f"{teacher}+sa_lqr", sc, loss_rates)
    if teacher == "alt_aoi":
        return h
    return Policy(f"{teacher} warm start", sc, h.scheduler, LinearController(F_blind))


def choose_teacher(sc, loss_rates: dict, seed: int, episodes: int = 100,
                   teachers=TrainConfig.teachers, F_blind=None) -> tuple[str, dict]:
    """The teacher (sa_aoi, voi or alt_aoi) with the lowest J on held-out TRAIN-purpose
    episodes (ids from SELECTION_EPISODE0) — never the EVAL seeds. Judged by the
    heuristic itself (``<teacher>+sa_lqr``), or, given ``F_blind`` (the actor's base gain),
    by its warm start (:func:`warm_start`): the control branch cannot see the matching,
    which costs the sa_aoi and voi starts 5–15 % and the alt_aoi start nothing."""
    def pol(t):
        return (make_policy(f"{t}+sa_lqr", sc, loss_rates) if F_blind is None
                else warm_start(t, sc, loss_rates, F_blind))

    J = {t: evaluate(pol(t), sc, episodes, seed, TRAIN, SELECTION_EPISODE0)["J"]
         for t in teachers}
    return min(J, key=J.get), J


def paired(a: np.ndarray, b: np.ndarray) -> dict:
    d = a - b
    return {"mean": float(d.mean()), "se": float(d.std(ddof=1) / math.sqrt(len(d))),
            "ratio": float(a.mean() / b.mean())}


class Trainer:
    """Everything of one run: scenario, networks, learner, buffer, environment, log."""

    def __init__(self, cfg: TrainConfig, out: Path, progress: bool = True):
        cfg.validate()
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(max(1, cfg.threads))
        sc = self.sc = load(scenario_path(cfg.scenario))
        self.mapping = mapping_of(cfg)
        self.loss_rates = load_loss_rates(sc)
        A, B, Q, R, beta = sc.A, sc.B, sc.Q, sc.R, sc.beta
        F_lqr, S_lqr = dlqr(A, B, Q, R, beta)
        self.heuristic = None
        sched_for_rates = cfg.scheduler if cfg.algo == "td3_ctrl" else "sa_aoi"
        F_base, S_base = F_lqr, S_lqr
        if self.loss_rates and sched_for_rates in self.loss_rates:
            sol = modified_lqr(A, B, Q, R, beta, self.loss_rates[sched_for_rates])
            if sol.converged:
                F_base, S_base = sol.F, sol.S
        self.teacher, self.teacher_choice = cfg.teacher, None
        if self.loss_rates and "sa_aoi" in self.loss_rates:
            if cfg.teacher == "auto":  # judged by the warm start when it is the prior's
                by_start = cfg.com_prior and cfg.control_output == "gain" \
                    and "alt_aoi" in cfg.teachers
                self.teacher_basis = " warm start" if by_start else "+sa_lqr"
                self.teacher, self.teacher_choice = choose_teacher(
                    sc, self.loss_rates, cfg.seed, teachers=cfg.teachers,
                    F_blind=F_base if by_start else None)
            self.heuristic = make_policy(f"{self.teacher}+sa_lqr", sc, self.loss_rates)
        elif cfg.teacher == "auto":
            self.teacher = "sa_aoi"
        self.subset_gain = SubsetGain(A, B, R, S_base, beta)
        if cfg.algo == "td3_prio" and cfg.controller != "td3":
            F_base = F_lqr
            if cfg.controller == "modified_lqr":
                sol = modified_lqr(A, B, Q, R, beta, self._rates("aoi_greedy"))
                F_base = sol.F
        self.F_base, self.S_base = F_base, S_base
        self.stats = self._statistics()
        st = self.stats
        com = com_shape(cfg.algo, cfg.mapping, sc.M, sc.N, sc.L)
        control = cfg.control_output
        if cfg.algo == "td3_prio" and cfg.controller != "td3":
            control = "fixed"
        if cfg.algo == "td3_ctrl":
            control = {"gain": "gain"}.get(control, control)
        if cfg.algo == "gca" and cfg.com_prior and self.teacher == "alt_aoi" and control == "gain":
            control = "turns"  # the prior's actuator set is known in the graph: command for it
        self.actor = Actor(sc.K, sc.M, sc.N, sc.L, com=com, control_output=control,
                           cascade=cfg.cascade, layernorm=cfg.layernorm, hidden=cfg.hidden,
                           use_aoi=cfg.aoi, shared=cfg.algo == "single_td3",
                           x_scale=st["x_scale"], p_scale=st["p_scale"], u_scale=st["u_scale"],
                           u_max=st["u_max"], F=F_base,
                           g_scale=self._g_scale(F_base) * (0.25 if control == "subset" else 1),
                           subset=(self.subset_gain.G, self.subset_gain.H),
                           radio=(10.0 ** ((sc.p_max_dbm - sc.noise_dbm) / 10.0), sc.rate,
                                  sc.blocklength) if cfg.kappa_feature else None,
                           voi={"C": sc.C, "S": S_base, "V": sc.V, "B": B, "A": A, "R": R}
                           if cfg.voi_feature else None,
                           com_prior={"voi": "voi", "sa_aoi": "aoi", "alt_aoi": "alt"}[self.teacher]
                           if cfg.com_prior and cfg.algo == "gca" else None)
        self.reward_mult = (cfg.reward_scale * (1 - beta) / st["c_ref"]) if cfg.scale_reward \
            else 1.0
        baseline = None
        if cfg.critic_baseline:
            baseline = {"A": A, "B": B, "Q": Q, "R": R, "S": S_base, "beta": beta,
                        "scale": self.reward_mult}
        self.n_com = self.actor.n_com
        self.critic = TwinCritic(sc.K, sc.M, sc.N, sc.L, n_com=self.n_com,
                                 layernorm=cfg.layernorm, hidden=cfg.hidden, use_aoi=cfg.aoi,
                                 x_scale=st["x_scale"], p_scale=st["p_scale"],
                                 u_scale=st["u_scale"], baseline=baseline)
        self.td3 = TD3(self.actor, self.critic, cfg, sc, mapping=self.mapping,
                       subset_gain=self.subset_gain if self.heuristic else None,
                       u_noise=st["u_scale"], x_scale=st["x_scale"], seed=cfg.seed)
        Dn, K, N, L = sc.D, sc.K, sc.N, sc.L
        s_fields = {"x_hat": (K,), "P": (K, K), "u_prev": (N,), "csi": (Dn, L), "aoi": (Dn,),
                    "kap": (Dn, L)}
        fields = dict(s_fields)
        fields.update({"n_" + k: v for k, v in s_fields.items()})
        fields.update({"a_com": com or (1,), "a_ctrl": (N,), "mask": (N,), "n_mask": (N,),
                       "reward": (), "done": (), "cost": (), "bc_com": (Dn,)})
        self.buffer = ReplayBuffer(cfg.buffer_size, fields, seed=cfg.seed)
        self.env = BatchedEnv(sc, cfg.n_envs, cfg.horizon)
        self.rng = np.random.default_rng([cfg.seed, 17])
        self.round = 0
        self.rows: list[dict] = []
        self.best = None  # (val J, actor state_dict, episode)
        self.bc_done = False
        self.update_credit = 0.0
        self.timing = {"env_s": 0.0, "update_s": 0.0, "slots": 0, "updates": 0}

    # ------------------------------------------------------------------ set-up
    def _rates(self, sched):
        if not self.loss_rates or sched not in self.loss_rates:
            raise ValueError(f"no stored loss rates for '{sched}' on '{self.sc.name}' "
                             f"(python -m sim loss-rates)")
        return self.loss_rates[sched]

    def _statistics(self) -> dict:
        """Input and reward scales from a short run of the heuristic (or aoi_greedy+lqr)."""
        sc = self.sc
        pol = self.heuristic or make_policy("aoi_greedy+lqr", sc)
        env = BatchedEnv(sc, 32)
        xs, ps, us, cs = [], [], [], []

        def on_slot(t, D, u, info):
            xs.append(np.abs(env.x_hat).ravel())
            ps.append(np.abs(env.P).ravel())
            us.append(np.abs(u[u != 0]))
            cs.append(info["cost"])  # (32,) per slot

        run_policy(env, pol, self.cfg.seed, STATS_EPISODE0 + np.arange(32), TRAIN,
                   on_slot=on_slot)
        q = lambda v: float(np.quantile(np.concatenate(v), 0.75)) if np.concatenate(v).size \
            else 1.0  # noqa: E731
        u_scale = max(q(us), 1e-3)
        return {"x_scale": max(q(xs), 1e-3), "p_scale": max(q(ps), 1e-3), "u_scale": u_scale,
                "u_max": 20.0 * u_scale,
                # median episode cost: the mean is dominated by a few blow-up episodes
                "c_ref": float(np.median(np.stack(cs).mean(axis=0)))}

    def _g_scale(self, F_base):
        """Per-entry bound of the gain correction: 1.5 × the largest |F_S − F| over subsets S."""
        N = self.sc.N
        G, H = self.subset_gain.G, self.subset_gain.H
        rng = np.random.default_rng(0)
        masks = ([np.array([(i >> n) & 1 for n in range(N)], bool) for i in range(1, 2**N)]
                 if N <= 10 else [rng.random(N) < 0.5 for _ in range(2000)])
        diff = np.zeros_like(F_base)
        for m in masks:
            if not m.any():
                continue
            Fm = np.linalg.solve(G[np.ix_(m, m)], H[m])
            diff[m] = np.maximum(diff[m], np.abs(Fm - F_base[m]))
        return 1.5 * diff + 0.05 * np.abs(F_base).max()

    # ------------------------------------------------------------------ acting
    def _kap(self, csi):
        return embedding.kappa(self.sc, csi, self.cfg.knowledge) if self.mapping == "gca" \
            else np.zeros(csi.shape)

    def _act_agent(self, obs, scheduler, noise: bool):
        sc, cfg = self.sc, self.cfg
        with torch.no_grad():
            a_com, a_ctrl = self.actor(**obs_tensors(obs, cfg.aoi))
        a_com, a_ctrl = a_com.double().numpy(), a_ctrl.double().numpy()
        if noise:
            sig = cfg.exploration_noise
            if self.n_com:
                a_com = np.clip(a_com + sig * self.rng.standard_normal(a_com.shape), 0.0, 1.0)
            a_ctrl = a_ctrl + sig * self.stats["u_scale"] * self.rng.standard_normal(a_ctrl.shape)
        if scheduler is not None:
            D = scheduler.schedule(obs)
        elif self.mapping == "gca":
            D = embedding.gca_assign(a_com, self._kap(obs.csi))
        else:
            D = embedding.assign(sc, self.mapping, a_com, obs.csi)
        if not self.n_com:
            a_com = np.zeros((len(a_ctrl), 1))
        return D, a_com, a_ctrl

    def _bc_com(self, obs):
        """The teacher's matching weight per device over its per-plant maximum (B, M+N)."""
        if self.teacher == "voi" and self.heuristic is not None:
            v = self.heuristic.scheduler.values(obs)
            if self.cfg.com_prior:  # the teacher's own weight, as the prior computes it
                v = v + 1e-3
            return v / np.maximum(v.max(axis=1, keepdims=True), 1e-300)
        if self.teacher == "alt_aoi" and self.heuristic is not None:
            w = self.heuristic.scheduler.device_weights(obs.aoi)
            return w / w.max(axis=1, keepdims=True)
        return embedding.sa_aoi_target(obs.aoi)

    def _act_heuristic(self, obs):
        sc = self.sc
        D, u = self.heuristic.act(obs)
        a_com = self._bc_com(obs)[:, :, None] * np.ones((1, 1, sc.L))
        return D, a_com, u

    # ------------------------------------------------------------------ one round
    def play_round(self):
        """B episodes in lock-step; returns the per-plant per-slot cost mean and its parts."""
        cfg, sc = self.cfg, self.sc
        B = cfg.n_envs
        episodes = self.round * B + np.arange(B)
        heuristic = self._heuristic_phase()
        obs = self.env.reset(cfg.seed, episodes, TRAIN)
        scheduler = make_scheduler(cfg.scheduler, sc) if cfg.algo == "td3_ctrl" else None
        if heuristic:
            self.heuristic.reset(self.env.policy_rngs())
        if scheduler is not None:
            scheduler.reset(self.env.policy_rngs())
        costs = np.zeros((B, cfg.horizon))
        parts = {"state": 0.0, "estimation": 0.0, "control": 0.0}
        pending = None  # td3_ctrl: the fixed scheduler's assignment of the next slot
        losses = []
        for t in range(cfg.horizon):
            t0 = time.perf_counter()
            if heuristic:
                D, a_com, a_ctrl = self._act_heuristic(obs)
            elif pending is not None:
                D = pending
                _, a_com, a_ctrl = self._act_agent_fixed(obs, D)
            else:
                D, a_com, a_ctrl = self._act_agent(obs, scheduler, noise=True)
            mask = D[:, sc.M:].any(axis=2)
            u = np.where(mask, a_ctrl, 0.0)
            kap = self._kap(obs.csi)
            s_obs = obs
            s = {"x_hat": obs.x_hat, "P": obs.P, "u_prev": obs.u_prev, "csi": obs.csi,
                 "aoi": obs.aoi, "kap": kap}
            obs2, info, _ = self.env.step(D, u)
            if not np.all(np.isfinite(info["cost"])):
                raise DivergedError(f"non-finite cost at episode {episodes[0]}, slot {t}")
            if heuristic:
                self.heuristic.observe(D, info["delivered"])
            n_mask = mask
            if scheduler is not None:
                scheduler.observe(D, info["delivered"])
                pending = scheduler.schedule(obs2)
                n_mask = pending[:, sc.M:].any(axis=2)
            c = info["cost"]
            costs[:, t] = c
            for k in parts:
                parts[k] += float(info[k].mean()) / cfg.horizon
            self.buffer.add(
                **s, **{"n_" + k: v for k, v in
                        {"x_hat": obs2.x_hat, "P": obs2.P, "u_prev": obs2.u_prev,
                         "csi": obs2.csi, "aoi": obs2.aoi, "kap": self._kap(obs2.csi)}.items()},
                a_com=a_com, a_ctrl=_f32(a_ctrl), mask=mask, n_mask=n_mask,
                reward=_f32(-np.minimum(c, F32_CLAMP) * self.reward_mult),
                done=np.zeros(B), cost=_f32(c), bc_com=self._bc_com(s_obs))
            obs = obs2
            t1 = time.perf_counter()
            self.timing["env_s"] += t1 - t0
            self.timing["slots"] += B
            if not heuristic and len(self.buffer) >= cfg.learning_starts:
                self.update_credit += cfg.updates_per_step
                while self.update_credit >= 1.0:
                    self.update_credit -= 1.0
                    losses.append(self.td3.update(self.buffer.sample(cfg.batch_size),
                                                  bc_weight=cfg.bc_weight))
                self.timing["update_s"] += time.perf_counter() - t1
        self.timing["updates"] = self.td3.n_updates
        return costs, parts, losses

    def _act_agent_fixed(self, obs, D):
        with torch.no_grad():
            _, a_ctrl = self.actor(**obs_tensors(obs, self.cfg.aoi))
        a_ctrl = a_ctrl.double().numpy()
        a_ctrl = a_ctrl + self.cfg.exploration_noise * self.stats["u_scale"] * \
            self.rng.standard_normal(a_ctrl.shape)
        return D, np.zeros((len(a_ctrl), 1)), a_ctrl

    def _heuristic_phase(self) -> bool:
        cfg = self.cfg
        return (self.heuristic is not None and cfg.algo == "gca"
                and self.round * cfg.n_envs < cfg.bc_episodes)

    def pretrain(self, log):
        """Behaviour cloning of the actor, then critic-only updates (after the heuristic phase)."""
        cfg = self.cfg
        t0 = time.perf_counter()
        every = cfg.bc_early_stop or cfg.bc_pretrain_steps
        best = None
        if cfg.bc_early_stop:  # the untrained actor (prior + base gain) is a candidate too
            best = (self.validate(), copy.deepcopy(self.actor.state_dict()), 0)
            log(f"behaviour cloning step 0: validation J {best[0]:.2f}")
        bl = []
        while len(bl) < cfg.bc_pretrain_steps:
            n = min(every, cfg.bc_pretrain_steps - len(bl))
            bl += [self.td3.bc_step(self.buffer.sample(cfg.batch_size)) for _ in range(n)]
            if cfg.bc_early_stop:
                J = self.validate()
                log(f"behaviour cloning step {len(bl)}: validation J {J:.2f}")
                if J < best[0]:
                    best = (J, copy.deepcopy(self.actor.state_dict()), len(bl))
                elif len(bl) - best[2] >= 2 * every:
                    break  # two validations without improvement: cloning overfits
        if best is not None:
            self.actor.load_state_dict(best[1])
            log(f"behaviour cloning keeps step {best[2]} (validation J {best[0]:.2f})")
        self.td3.sync_actor_target()
        cl = [self.td3.update(self.buffer.sample(cfg.batch_size), train_actor=False)
              for _ in range(cfg.critic_pretrain_steps)]
        msg = (f"pretraining: {len(bl)} BC steps (loss {np.mean(bl[-100:]) if bl else 0:.4g}), "
               f"{len(cl)} critic steps (loss "
               f"{np.mean([x['critic_loss'] for x in cl[-100:]]) if cl else 0:.4g}) "
               f"in {time.perf_counter() - t0:.0f} s")
        log(msg)
        self.bc_done = True

    def validate(self) -> float:
        cfg = self.cfg
        sched = make_scheduler(cfg.scheduler, self.sc) if cfg.algo == "td3_ctrl" else None
        r = evaluate(ActorPolicy(self.actor, self.sc, cfg, sched), self.sc, cfg.val_episodes,
                     cfg.seed, TRAIN, VAL_EPISODE0, batch=cfg.val_episodes)
        return r["J"]

    # ------------------------------------------------------------------ checkpoints
    def checkpoint(self):
        path = self.out / "checkpoint.pt"
        tmp = path.with_suffix(".tmp")
        torch.save({"config": self.cfg.to_dict(), "scenario_hash": self.sc.content_hash(),
                    "sizes": [self.sc.K, self.sc.M, self.sc.N, self.sc.L],
                    "round": self.round, "td3": self.td3.state_dict(),
                    "buffer": self.buffer.state_dict(), "rng": self.rng.bit_generator.state,
                    "torch_rng": torch.get_rng_state(), "rows": self.rows,
                    "best": self.best, "bc_done": self.bc_done,
                    "update_credit": self.update_credit, "timing": self.timing}, tmp)
        tmp.replace(path)

    def restore(self, path: Path):
        ck = torch.load(path, weights_only=False)
        sc = self.sc
        if ck["sizes"] != [sc.K, sc.M, sc.N, sc.L] or ck["scenario_hash"] != sc.content_hash():
            raise ConfigMismatchError(f"{path}: checkpoint is for another scenario or size "
                                 f"(K, M, N, L = {ck['sizes']}, this one "
                                 f"{[sc.K, sc.M, sc.N, sc.L]}); start a new --out")
        self.td3.load_state_dict(ck["td3"])
        self.buffer.load_state_dict(ck["buffer"])
        self.rng.bit_generator.state = ck["rng"]
        torch.set_rng_state(ck["torch_rng"])
        self.round, self.rows, self.best = ck["round"], ck["rows"], ck["best"]
        self.bc_done, self.update_credit = ck["bc_done"], ck["update_credit"]
        self.timing = ck["timing"]

    # ------------------------------------------------------------------ the run
    def run(self, resume: bool = False) -> dict:
        cfg, out = self.cfg, self.out
        out.mkdir(parents=True, exist_ok=True)
        self._lock = open(out / "run.lock", "w")  # held until the process ends
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunInUseError(f"{out} is in use by another training run; wait for it or "
                                f"choose another --out") from None
        (out / "config.json").write_text(json.dumps(cfg.to_dict(), indent=1) + "\n")
        logf = open(out / "train.log", "a")

        def log(msg):
            logf.write(msg + "\n")
            logf.flush()
            tqdm.write(msg) if self.progress else print(msg, flush=True)

        ck = out / "checkpoint.pt"
        if resume and ck.exists():
            self.restore(ck)
            log(f"resumed from {ck} at episode {self.round * cfg.n_envs}")
        rounds = math.ceil(cfg.episodes / cfg.n_envs)
        if self.teacher_choice:
            log(f"teacher {self.teacher} (held-out TRAIN episodes: " + ", ".join(
                f"{t}{self.teacher_basis} J {v:.2f}" for t, v in self.teacher_choice.items())
                + ")")
        log(f"stats {json.dumps({k: round(v, 4) for k, v in self.stats.items()})}; "
            f"reward multiplier {self.reward_mult:.3g}")
        bar = tqdm(total=rounds * cfg.n_envs, initial=self.round * cfg.n_envs, unit="ep",
                   disable=not self.progress, dynamic_ncols=True)
        t_start = time.perf_counter() - (self.rows[-1]["wall_s"] if self.rows else 0.0)
        ce = max(1, cfg.checkpoint_every // cfg.n_envs)
        ve = max(1, cfg.eval_every // cfg.n_envs) if cfg.eval_every else 0
        try:
            while self.round < rounds:
                if (not self._heuristic_phase() and not self.bc_done and cfg.bc_episodes
                        and self.heuristic is not None and cfg.algo == "gca"):
                    self.pretrain(log)
                    self._validate_and_keep(log)
                costs, parts, losses = self.play_round()
                self.round += 1
                ep = self.round * cfg.n_envs
                J = float(costs.mean())
                recent = [r["J"] for r in self.rows[-9:]] + [J]
                row = {"episode": ep, "J": J, "running_J": float(np.mean(recent)),
                       **{k: v for k, v in parts.items()},
                       "critic_loss": float(np.mean([x["critic_loss"] for x in losses]))
                       if losses else float("nan"),
                       "actor_loss": float(np.nanmean([x.get("actor_loss", np.nan)
                                                       for x in losses]))
                       if any("actor_loss" in x for x in losses) else float("nan"),
                       "updates": self.td3.n_updates, "val_J": float("nan"),
                       "wall_s": time.perf_counter() - t_start}
                self.rows.append(row)
                warm = self.bc_done or not cfg.bc_episodes or self.heuristic is None
                if ve and self.round % ve == 0 and not self._heuristic_phase() and warm:
                    row["val_J"] = self._validate_and_keep(log)
                bar.update(cfg.n_envs)
                bar.set_postfix(J=f"{row['running_J']:.1f}",
                                best_val=f"{self.best[0]:.1f}" if self.best else "-")
                if self.round % ce == 0 or self.round == rounds:
                    self.checkpoint()
                    self.write_curve()
        except DivergedError as e:
            bar.close()
            msg = (f"training diverged: {e}; stopped. Last good checkpoint: {ck} "
                   f"(episode {torch.load(ck, weights_only=False)['round'] * cfg.n_envs})"
                   if ck.exists() else f"training diverged: {e}; stopped (no checkpoint yet)")
            log(msg)
            print(msg, file=sys.stderr)
            self.write_curve()
            raise
        bar.close()
        self.write_curve()
        return self.finish(log, time.perf_counter() - t_start)

    def _validate_and_keep(self, log) -> float:
        J = self.validate()
        ep = self.round * self.cfg.n_envs
        if self.best is None or J < self.best[0]:
            self.best = (J, copy.deepcopy(self.actor.state_dict()), ep)
        log(f"episode {ep}: validation J {J:.2f} (best {self.best[0]:.2f} at {self.best[2]})")
        return J

    def write_curve(self):
        if not self.rows:
            return
        with open(self.out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(self.rows[0].keys()))
            w.writeheader()
            w.writerows(self.rows)
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        ep = [r["episode"] for r in self.rows]
        fig, ax = plt.subplots(1, 2, figsize=(10, 3.6))
        ax[0].semilogy(ep, [r["J"] for r in self.rows], ".", ms=2, alpha=0.4, label="round J")
        ax[0].semilogy(ep, [r["running_J"] for r in self.rows], label="running J")
        vj = [(r["episode"], r["val_J"]) for r in self.rows if np.isfinite(r["val_J"])]
        if vj:
            ax[0].semilogy(*zip(*vj, strict=True), "o-", label="validation J")
        ax[0].set_xlabel("episode")
        ax[0].set_ylabel("J per slot")
        ax[0].legend()
        ax[1].semilogy(ep, [r["critic_loss"] for r in self.rows])
        ax[1].set_xlabel("episode")
        ax[1].set_ylabel("critic loss")
        fig.suptitle(f"{self.cfg.algo} on {self.sc.name}")
        fig.tight_layout()
        fig.savefig(self.out / "curve.png", dpi=110)
        plt.close(fig)

    def finish(self, log, wall_s: float) -> dict:
        cfg, sc = self.cfg, self.sc
        if self.best is not None and cfg.eval_every:
            self.actor.load_state_dict(self.best[1])
            log(f"exporting the best validated actor (episode {self.best[2]}, "
                f"val J {self.best[0]:.2f})")
        sched = make_scheduler(cfg.scheduler, sc) if cfg.algo == "td3_ctrl" else None
        res = evaluate(ActorPolicy(self.actor, sc, cfg, sched), sc, cfg.eval_episodes,
                       cfg.eval_seed)
        meta = {"algo": cfg.algo, "policy": self.policy_name(), "mapping":
                ("fixed:" + cfg.scheduler) if self.mapping == "fixed" else self.mapping,
                "knowledge": cfg.knowledge, "seed": cfg.seed,
                "episodes": self.round * cfg.n_envs,
                "eval_J": f"{res['J']:.6g}", "eval_J_se": f"{res['J_se']:.4g}",
                "aoi": int(cfg.aoi), "control_output": self.actor.control_output,
                "wall_s": f"{wall_s:.1f}", "teacher": self.teacher if self.heuristic else "",
                "config": json.dumps(cfg.to_dict())}
        path = export_actor(self.actor, self.out / "actor.onnx", sc, meta)
        from sim.onnx_policy import OnnxPolicy

        onnx_res = evaluate(OnnxPolicy(path, sc), sc, cfg.eval_episodes, cfg.eval_seed)
        report = {"policy": self.policy_name(), "scenario": sc.name,
                  "episodes_trained": self.round * cfg.n_envs, "wall_s": wall_s,
                  **{k: v for k, v in res.items() if k != "per_episode"},
                  "onnx_J": onnx_res["J"], "onnx_J_se": onnx_res["J_se"],
                  "updates": self.td3.n_updates, "timing": self.timing,
                  "teacher": self.teacher if self.heuristic else None,
                  "teacher_choice": self.teacher_choice,
                  "best_val": None if self.best is None else
                  {"J": self.best[0], "episode": self.best[2]}}
        refs = {"sa_aoi+sa_lqr"} | ({f"{self.teacher}+sa_lqr"} if self.heuristic else set())
        for name in sorted(refs) if self.loss_rates else []:
            h = evaluate(make_policy(name, sc, self.loss_rates), sc, cfg.eval_episodes,
                         cfg.eval_seed)
            report[f"vs_{name}"] = {"J": h["J"], "J_se": h["J_se"],
                                    "paired_diff": paired(onnx_res["per_episode"],
                                                          h["per_episode"])}
        (self.out / "eval.json").write_text(json.dumps(report, indent=1) + "\n")
        log(f"evaluation ({cfg.eval_episodes} episodes, seed {cfg.eval_seed}): "
            f"J {res['J']:.2f} ± {res['J_se']:.2f} (onnx {onnx_res['J']:.2f}); parts "
            f"{json.dumps({k: round(v, 2) for k, v in res['parts'].items()})}")
        for key in [k for k in report if k.startswith("vs_")]:
            v = report[key]
            log(f"{key[3:]} J {v['J']:.2f} ± {v['J_se']:.2f}; paired difference "
                f"{v['paired_diff']['mean']:+.2f} ± {v['paired_diff']['se']:.2f}")
        return report

    def policy_name(self) -> str:
        cfg = self.cfg
        if cfg.algo == "gca":
            return "gca"
        if cfg.algo == "td3_ctrl":
            return f"{cfg.scheduler}+td3_ctrl"
        if cfg.algo == "td3_prio":
            return f"td3_prio+{cfg.controller.replace('td3', 'td3_ctrl')}"
        return f"single_td3_{cfg.mapping}"


def parse_args(argv=None):
    p = argparse.ArgumentParser(prog="python -m training.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", default="scenarios/L5-N5-M5.json")
    p.add_argument("--algo", default="gca", choices=["gca", "td3_ctrl", "td3_prio", "single_td3"])
    p.add_argument("--episodes", type=int, default=3000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True, type=Path)
    p.add_argument("--preset", choices=["paper", "improved"], default="improved",
                   help="paper: Table I, paper state, direct control; improved: this project's "
                        "(AoI state, gain residual, reward scaling, BC warm start)")
    p.add_argument("--resume", action="store_true")
    p.add_argument("--layernorm", action=argparse.BooleanOptionalAction, default=None,
                   help="LayerNorm after every hidden layer (default: on, off for the paper "
                        "preset's td3_ctrl)")
    p.add_argument("--no-partial-gradient", action="store_true")
    p.add_argument("--no-cascade", action="store_true")
    p.add_argument("--knowledge", choices=list(embedding.KNOWLEDGE))
    p.add_argument("--aoi", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--control-output", choices=list(CONTROL_OUTPUTS))
    p.add_argument("--scheduler", help="td3_ctrl's fixed scheduler")
    p.add_argument("--controller", choices=["td3", "lqr", "modified_lqr"])
    p.add_argument("--mapping", choices=["round", "thresh", "prio"])
    p.add_argument("--n-envs", type=int)
    p.add_argument("--updates-per-step", type=float)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--bc-episodes", type=int)
    p.add_argument("--bc-weight", type=float)
    p.add_argument("--teacher", choices=[*TEACHERS, "auto"],
                   help="heuristic to warm-start from; auto: the better one on held-out "
                        "TRAIN-purpose episodes")
    p.add_argument("--teachers", nargs="+", choices=list(TEACHERS),
                   help="the heuristics --teacher auto chooses from (default: sa_aoi voi)")
    p.add_argument("--bc-pretrain-steps", type=int)
    p.add_argument("--bc-early-stop", type=int,
                   help="validate every so many cloning steps (and before them); keep the best")
    p.add_argument("--voi-feature", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--bc-log", action=argparse.BooleanOptionalAction, default=None)
    p.add_argument("--com-prior", action=argparse.BooleanOptionalAction, default=None,
                   help="gca: the scheduling branch corrects the teacher's matching weights")
    p.add_argument("--actor-lr", type=float)
    p.add_argument("--q-weight", type=float)
    p.add_argument("--eval-every", type=int)
    p.add_argument("--checkpoint-every", type=int)
    p.add_argument("--learning-starts", type=int)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--no-progress", action="store_true")
    return p.parse_args(argv)


def config_from_args(a) -> TrainConfig:
    base = improved() if a.preset == "improved" else paper_faithful()
    if a.preset == "improved" and a.algo != "gca":
        base = replace(base, bc_episodes=0, bc_pretrain_steps=0, critic_pretrain_steps=0,
                       bc_weight=0.0)
    kw = {"scenario": a.scenario, "algo": a.algo, "episodes": a.episodes, "seed": a.seed,
          "threads": a.threads}
    if a.layernorm is not None:
        kw["layernorm"] = a.layernorm
    if a.no_partial_gradient:
        kw["partial_gradient"] = False
    if a.no_cascade:
        kw["cascade"] = False
    for name in ("knowledge", "aoi", "control_output", "scheduler", "controller", "mapping",
                 "n_envs", "updates_per_step", "batch_size", "bc_episodes", "bc_weight",
                 "teacher", "voi_feature", "bc_log", "com_prior", "actor_lr", "q_weight",
                 "bc_pretrain_steps", "bc_early_stop",
                 "eval_every", "checkpoint_every", "learning_starts"):
        v = getattr(a, name)
        if v is not None:
            kw[name] = v
    if a.teachers:
        kw["teachers"] = tuple(a.teachers)
    if a.algo == "td3_ctrl" and a.preset == "paper":
        kw.setdefault("layernorm", False)
        kw.setdefault("cascade", False)
    return replace(base, **kw)


def main(argv=None) -> int:
    a = parse_args(argv)
    cfg = config_from_args(a)
    try:
        trainer = Trainer(cfg, a.out, progress=not a.no_progress)
        report = trainer.run(resume=a.resume)
    except DivergedError:
        return 2
    except (ConfigMismatchError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    print(json.dumps({k: v for k, v in report.items() if k not in ("timing",)}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
