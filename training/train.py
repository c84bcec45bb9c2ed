"""Train GCA-DRL or a DRL baseline on the batched environment; evaluate; export ONNX.

``python -m training.train --scenario F --out DIR [--preset shipped|improved|paper]
[--algo gca|td3_ctrl|td3_prio|single_td3] [--episodes E] [--seed S] [--resume] ...``

With no other option this trains the shipped actors' recipe (``--preset shipped``, the
defaults of ``TrainConfig``); every field of ``TrainConfig`` is an option, its
docstring the help. The loop, in the textbook order: act (actor + exploration noise →
embedding → matching → masked commands), step the B plants, store, and after a warm-up
do ``updates_per_step`` TD3 updates per batched step. GCA-DRL first plays
``bc_episodes`` episodes with its teacher, clones it (actor), pretrains the critics on
its data, and then fine-tunes with TD3 plus a behaviour-cloning term; held-out
validation episodes pick the exported actor. Writes into DIR: ``config.json``,
``curve.csv``, ``curve.png``, ``train.log``, ``checkpoint.pt`` (every
``checkpoint_every`` episodes; ``--resume`` continues from it), ``actor.onnx`` and
``eval.json`` (SPEC §2: 100 episodes, seed 0, EVAL purpose, deterministic, with the
paired difference to sa_aoi+sa_lqr and to the teacher on the same seeds).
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
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from sim.calibrate import load_loss_rates
from sim.env import TRAIN, BatchedEnv
from sim.evaluate import evaluate_policy, paired
from sim.paths import scenario_path
from wncs.policies import make_policy
from wncs.scenario import load

from .algorithm import TD3, DivergedError
from .algos import F32_CLAMP, ActorPolicy, make_algorithm, obs_tensors
from .algos import f32 as _f32
from .buffers import ReplayBuffer
from .builder import (
    base_gains,
    build_actor,
    build_critic,
    input_scales,
    reward_multiplier,
)
from .config import (
    PRESETS,
    TEACHERS,
    VAL_EPISODE0,
    TrainConfig,
    add_arguments,
    from_arguments,
)
from .export import export_actor
from .teachers import choose_teacher, cloning_target, warm_start

__all__ = ["Trainer", "ConfigMismatchError", "RunInUseError", "build_parser", "parse_args",
           "config_from_args", "main", "obs_tensors", "choose_teacher", "warm_start",
           "TEACHERS"]


class ConfigMismatchError(ValueError):
    """A checkpoint that belongs to another scenario or model shape."""


class RunInUseError(ValueError):
    """Another process is training into the same run directory."""


def transition_fields(sc, com) -> dict:
    """Replay fields and their shapes: state, next state (``n_``), action, reward, the
    actuator masks of both slots and the teacher's a_com target ``bc_com``."""
    Dn, K, N, L = sc.D, sc.K, sc.N, sc.L
    state = {"x_hat": (K,), "P": (K, K), "u_prev": (N,), "csi": (Dn, L), "aoi": (Dn,),
             "kap": (Dn, L)}
    return {**state, **{"n_" + k: v for k, v in state.items()},
            "a_com": com or (1,), "a_ctrl": (N,), "mask": (N,), "n_mask": (N,),
            "reward": (), "done": (), "cost": (), "bc_com": (Dn,)}


class Trainer:
    """Everything of one run: scenario, networks, learner, buffer, environment, log."""

    def __init__(self, cfg: TrainConfig, out: Path, progress: bool = True):
        cfg.validate()
        self.cfg, self.out, self.progress = cfg, Path(out), progress
        torch.manual_seed(cfg.seed)
        torch.set_num_threads(max(1, cfg.threads))
        sc = self.sc = load(scenario_path(cfg.scenario))
        self.algo = make_algorithm(cfg)
        self.loss_rates = load_loss_rates(sc)
        self.gains = base_gains(sc, self.algo, self.loss_rates)
        self._choose_teacher()
        self.stats = input_scales(sc, self.heuristic, cfg.seed)
        self.actor = build_actor(cfg, sc, self.algo, self.gains, self.teacher, self.stats)
        self.reward_mult = reward_multiplier(cfg, self.stats, sc.beta)
        self.critic = build_critic(cfg, sc, self.gains, self.stats, self.actor.n_com,
                                   self.reward_mult)
        self.td3 = TD3(self.actor, self.critic, cfg, sc, mapping=self.algo.mapping,
                       subset_gain=self.gains.subset_gain if self.heuristic else None,
                       u_noise=self.stats["u_scale"], x_scale=self.stats["x_scale"],
                       seed=cfg.seed)
        self.buffer = ReplayBuffer(cfg.buffer_size, transition_fields(sc, self.algo.com_shape(sc)),
                                   seed=cfg.seed)
        self.env = BatchedEnv(sc, cfg.n_envs, cfg.horizon)
        self.rng = np.random.default_rng([cfg.seed, 17])
        self.round = 0
        self.rows: list[dict] = []
        self.best = None  # (val J, actor state_dict, episode)
        self.bc_done = False
        self.update_credit = 0.0
        self.timing = {"env_s": 0.0, "update_s": 0.0, "slots": 0, "updates": 0}

    # ------------------------------------------------------------------ set-up
    def _choose_teacher(self) -> None:
        """The teacher (``auto`` chosen on held-out episodes) and its heuristic policy; no
        heuristic without the stored sa_aoi loss rates (sa_lqr needs them)."""
        cfg, sc, lr = self.cfg, self.sc, self.loss_rates
        self.teacher, self.teacher_choice, self.heuristic = cfg.teacher, None, None
        if not (lr and "sa_aoi" in lr):
            if cfg.teacher == "auto":
                self.teacher = "sa_aoi"
            return
        if cfg.teacher == "auto":
            by_start = self.algo.judges_by_warm_start()
            self.teacher_basis = " warm start" if by_start else "+sa_lqr"
            self.teacher, self.teacher_choice = choose_teacher(
                sc, lr, cfg.seed, teachers=cfg.teachers,
                F_blind=self.gains.F if by_start else None)
        self.heuristic = make_policy(f"{self.teacher}+sa_lqr", sc, lr)

    # ------------------------------------------------------------------ acting
    def _act(self, obs, kap, D_fixed):
        """The actor with exploration noise; D from the algorithm's mapping, or ``D_fixed``
        (td3_ctrl's scheduler). a_com is stored as (B, 1) zeros when there is no head."""
        cfg = self.cfg
        with torch.no_grad():
            a_com, a_ctrl = self.actor(**obs_tensors(obs, cfg.aoi))
        a_com, a_ctrl = a_com.double().numpy(), a_ctrl.double().numpy()
        sig = cfg.exploration_noise
        if self.actor.n_com:
            a_com = np.clip(a_com + sig * self.rng.standard_normal(a_com.shape), 0.0, 1.0)
        a_ctrl = a_ctrl + sig * self.stats["u_scale"] * self.rng.standard_normal(a_ctrl.shape)
        D = D_fixed if D_fixed is not None else self.algo.assign(self.sc, a_com, obs.csi, kap)
        if not self.actor.n_com:
            a_com = np.zeros((len(a_ctrl), 1))
        return D, a_com, a_ctrl

    def _bc_com(self, obs):
        return cloning_target(self.teacher, self.heuristic, obs, self.cfg.com_prior)

    def _act_teacher(self, obs):
        D, u = self.heuristic.act(obs)
        a_com = self._bc_com(obs)[:, :, None] * np.ones((1, 1, self.sc.L))
        return D, a_com, u

    # ------------------------------------------------------------------ one round
    def play_round(self):
        """B episodes in lock-step; returns the per-plant per-slot costs, the mean parts and
        the losses of the updates made on the way."""
        cfg, sc = self.cfg, self.sc
        B = cfg.n_envs
        teaching = self._heuristic_phase()
        obs = self.env.reset(cfg.seed, self.round * B + np.arange(B), TRAIN)
        if teaching:
            self.heuristic.reset(self.env.policy_rngs())
        scheduler = self.algo.scheduler(sc)
        pending = None  # td3_ctrl: the fixed scheduler's assignment of the coming slot
        if scheduler is not None:
            scheduler.reset(self.env.policy_rngs())
            pending = scheduler.schedule(obs)
        costs = np.zeros((B, cfg.horizon))
        parts = {"state": 0.0, "estimation": 0.0, "control": 0.0}
        losses = []
        kap = self.algo.kappa(sc, obs.csi)
        for t in range(cfg.horizon):
            t0 = time.perf_counter()
            D, a_com, a_ctrl = self._act_teacher(obs) if teaching else \
                self._act(obs, kap, pending)
            mask = D[:, sc.M:].any(axis=2)
            obs2, info, _ = self.env.step(D, np.where(mask, a_ctrl, 0.0))
            c = info["cost"]
            if not np.all(np.isfinite(c)):
                raise DivergedError(f"non-finite cost at episode {self.round * B}, slot {t}")
            if teaching:
                self.heuristic.observe(D, info["delivered"])
            n_mask = mask
            if scheduler is not None:
                scheduler.observe(D, info["delivered"])
                pending = scheduler.schedule(obs2)
                n_mask = pending[:, sc.M:].any(axis=2)
            costs[:, t] = c
            for k in parts:
                parts[k] += float(info[k].mean()) / cfg.horizon
            kap2 = self.algo.kappa(sc, obs2.csi)
            self.buffer.add(
                x_hat=obs.x_hat, P=obs.P, u_prev=obs.u_prev, csi=obs.csi, aoi=obs.aoi, kap=kap,
                n_x_hat=obs2.x_hat, n_P=obs2.P, n_u_prev=obs2.u_prev, n_csi=obs2.csi,
                n_aoi=obs2.aoi, n_kap=kap2, a_com=a_com, a_ctrl=_f32(a_ctrl), mask=mask,
                n_mask=n_mask, reward=_f32(-np.minimum(c, F32_CLAMP) * self.reward_mult),
                done=np.zeros(B), cost=_f32(c), bc_com=self._bc_com(obs))
            obs, kap = obs2, kap2
            t1 = time.perf_counter()
            self.timing["env_s"] += t1 - t0
            self.timing["slots"] += B
            if not teaching and len(self.buffer) >= cfg.learning_starts:
                self.update_credit += cfg.updates_per_step
                while self.update_credit >= 1.0:
                    self.update_credit -= 1.0
                    losses.append(self.td3.update(self.buffer.sample(cfg.batch_size),
                                                  bc_weight=cfg.bc_weight))
                self.timing["update_s"] += time.perf_counter() - t1
        self.timing["updates"] = self.td3.n_updates
        return costs, parts, losses

    def _warm_start_pending(self) -> bool:
        """The algorithm clones a teacher, there is one, and cloning has not happened."""
        return bool(self.algo.clones_teacher and self.heuristic is not None
                    and self.cfg.bc_episodes and not self.bc_done)

    def _heuristic_phase(self) -> bool:
        return self._warm_start_pending() and self.round * self.cfg.n_envs < self.cfg.bc_episodes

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
        log(f"pretraining: {len(bl)} BC steps (loss {np.mean(bl[-100:]) if bl else 0:.4g}), "
            f"{len(cl)} critic steps (loss "
            f"{np.mean([x['critic_loss'] for x in cl[-100:]]) if cl else 0:.4g}) "
            f"in {time.perf_counter() - t0:.0f} s")
        self.bc_done = True

    def policy(self) -> ActorPolicy:
        """The current actor as a deterministic policy (no exploration noise)."""
        return ActorPolicy(self.actor, self.sc, self.algo)

    def validate(self) -> float:
        """J on the held-out TRAIN-purpose validation episodes (ids from VAL_EPISODE0)."""
        cfg = self.cfg
        return evaluate_policy(self.sc, self.policy(), cfg.val_episodes, cfg.seed,
                               purpose=TRAIN, episode0=VAL_EPISODE0,
                               batch=cfg.val_episodes)["J"]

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
    def _open(self, resume: bool):
        """Lock the run directory, write config.json, resume; returns the log function."""
        out = self.out
        out.mkdir(parents=True, exist_ok=True)
        self._lock = open(out / "run.lock", "w")  # held until the process ends
        try:
            fcntl.flock(self._lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise RunInUseError(f"{out} is in use by another training run; wait for it or "
                                f"choose another --out") from None
        (out / "config.json").write_text(json.dumps(self.cfg.to_dict(), indent=1) + "\n")
        logf = open(out / "train.log", "a")

        def log(msg):
            logf.write(msg + "\n")
            logf.flush()
            tqdm.write(msg) if self.progress else print(msg, flush=True)

        ck = out / "checkpoint.pt"
        if resume and ck.exists():
            self.restore(ck)
            log(f"resumed from {ck} at episode {self.round * self.cfg.n_envs}")
        if self.teacher_choice:
            log(f"teacher {self.teacher} (held-out TRAIN episodes: " + ", ".join(
                f"{t}{self.teacher_basis} J {v:.2f}" for t, v in self.teacher_choice.items())
                + ")")
        log(f"stats {json.dumps({k: round(v, 4) for k, v in self.stats.items()})}; "
            f"reward multiplier {self.reward_mult:.3g}")
        return log

    def _record(self, costs, parts, losses, t_start) -> dict:
        """The curve's row of the round just played."""
        J = float(costs.mean())
        recent = [r["J"] for r in self.rows[-9:]] + [J]
        row = {"episode": self.round * self.cfg.n_envs, "J": J,
               "running_J": float(np.mean(recent)), **parts,
               "critic_loss": float(np.mean([x["critic_loss"] for x in losses]))
               if losses else float("nan"),
               "actor_loss": float(np.nanmean([x.get("actor_loss", np.nan) for x in losses]))
               if any("actor_loss" in x for x in losses) else float("nan"),
               "updates": self.td3.n_updates, "val_J": float("nan"),
               "wall_s": time.perf_counter() - t_start}
        self.rows.append(row)
        return row

    def run(self, resume: bool = False) -> dict:
        cfg = self.cfg
        log = self._open(resume)
        rounds = math.ceil(cfg.episodes / cfg.n_envs)
        bar = tqdm(total=rounds * cfg.n_envs, initial=self.round * cfg.n_envs, unit="ep",
                   disable=not self.progress, dynamic_ncols=True)
        t_start = time.perf_counter() - (self.rows[-1]["wall_s"] if self.rows else 0.0)
        ce = max(1, cfg.checkpoint_every // cfg.n_envs)
        ve = max(1, cfg.eval_every // cfg.n_envs) if cfg.eval_every else 0
        try:
            while self.round < rounds:
                if self._warm_start_pending() and not self._heuristic_phase():
                    self.pretrain(log)
                    self._validate_and_keep(log)
                costs, parts, losses = self.play_round()
                self.round += 1
                row = self._record(costs, parts, losses, t_start)
                if ve and self.round % ve == 0 and not self._warm_start_pending():
                    row["val_J"] = self._validate_and_keep(log)
                bar.update(cfg.n_envs)
                bar.set_postfix(J=f"{row['running_J']:.1f}",
                                best_val=f"{self.best[0]:.1f}" if self.best else "-")
                if self.round % ce == 0 or self.round == rounds:
                    self.checkpoint()
                    self.write_curve()
        except DivergedError as e:
            bar.close()
            self._diverged(e, log)
            raise
        bar.close()
        self.write_curve()
        return self.finish(log, time.perf_counter() - t_start)

    def _diverged(self, e: DivergedError, log) -> None:
        ck = self.out / "checkpoint.pt"
        msg = (f"training diverged: {e}; stopped. Last good checkpoint: {ck} "
               f"(episode {torch.load(ck, weights_only=False)['round'] * self.cfg.n_envs})"
               if ck.exists() else f"training diverged: {e}; stopped (no checkpoint yet)")
        log(msg)
        print(msg, file=sys.stderr)
        self.write_curve()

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
        """Export the best validated (or last) actor and evaluate it, torch and ONNX, with the
        paired differences to sa_aoi+sa_lqr and the teacher (SPEC §2)."""
        cfg, sc, algo = self.cfg, self.sc, self.algo
        if self.best is not None and cfg.eval_every:
            self.actor.load_state_dict(self.best[1])
            log(f"exporting the best validated actor (episode {self.best[2]}, "
                f"val J {self.best[0]:.2f})")
        res = evaluate_policy(sc, self.policy(), cfg.eval_episodes, cfg.eval_seed)
        teacher = self.teacher if self.heuristic else None
        meta = {"algo": cfg.algo, "policy": algo.policy_name(), "mapping": algo.mapping_meta(),
                "knowledge": cfg.knowledge, "seed": cfg.seed,
                "episodes": self.round * cfg.n_envs,
                "eval_J": f"{res['J']:.6g}", "eval_J_se": f"{res['J_se']:.4g}",
                "aoi": int(cfg.aoi), "control_output": self.actor.control_output,
                "wall_s": f"{wall_s:.1f}", "teacher": teacher or "",
                "config": json.dumps(cfg.to_dict())}
        path = export_actor(self.actor, self.out / "actor.onnx", sc, meta)
        from sim.onnx_policy import OnnxPolicy

        onnx_res = evaluate_policy(sc, OnnxPolicy(path, sc), cfg.eval_episodes, cfg.eval_seed)
        report = {"policy": algo.policy_name(), "scenario": sc.name,
                  "episodes_trained": self.round * cfg.n_envs, "wall_s": wall_s,
                  **{k: v for k, v in res.items() if k != "episode_J"},
                  "onnx_J": onnx_res["J"], "onnx_J_se": onnx_res["J_se"],
                  "updates": self.td3.n_updates, "timing": self.timing,
                  "teacher": teacher, "teacher_choice": self.teacher_choice,
                  "best_val": None if self.best is None else
                  {"J": self.best[0], "episode": self.best[2]}}
        refs = {"sa_aoi+sa_lqr"} | ({f"{teacher}+sa_lqr"} if teacher else set())
        for name in sorted(refs) if self.loss_rates else []:
            h = evaluate_policy(sc, make_policy(name, sc, self.loss_rates), cfg.eval_episodes,
                                cfg.eval_seed)
            report[f"vs_{name}"] = {"J": h["J"], "J_se": h["J_se"],
                                    "paired_diff": paired(onnx_res, h)}
        (self.out / "eval.json").write_text(json.dumps(report, indent=1) + "\n")
        log(f"evaluation ({cfg.eval_episodes} episodes, seed {cfg.eval_seed}): "
            f"J {res['J']:.2f} ± {res['J_se']:.2f} (onnx {onnx_res['J']:.2f}); parts "
            f"{json.dumps({k: round(v, 2) for k, v in res['parts'].items()})}")
        for key in [k for k in report if k.startswith("vs_")]:
            v = report[key]
            log(f"{key[3:]} J {v['J']:.2f} ± {v['J_se']:.2f}; paired difference "
                f"{v['paired_diff']['diff']:+.2f} ± {v['paired_diff']['diff_se']:.2f}")
        return report


# ---------------------------------------------------------------------- command line
def build_parser() -> argparse.ArgumentParser:
    """The command line: the run's own options, then one option per ``TrainConfig`` field."""
    p = argparse.ArgumentParser(prog="python -m training.train", description=__doc__,
                                usage="%(prog)s --out DIR [--preset P] [--resume] "
                                      "[--FIELD VALUE ...]",
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", required=True, type=Path, metavar="DIR",
                   help="the run directory")
    p.add_argument("--preset", choices=list(PRESETS), default="shipped",
                   help="the recipe the options below change: shipped (the shipped actors', "
                        "the defaults shown), improved (the same with the earlier warm "
                        "start: teacher sa_aoi, cloned scheduler, 8,000 cloning steps) or "
                        "paper (Table I, the paper's state and direct control output). The "
                        "DRL baselines (--algo other than gca) have no warm start under "
                        "shipped and improved")
    p.add_argument("--resume", action="store_true",
                   help="continue from DIR/checkpoint.pt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_arguments(p)
    return p


def parse_args(argv=None) -> argparse.Namespace:
    return build_parser().parse_args(argv)


def config_from_args(a: argparse.Namespace) -> TrainConfig:
    return from_arguments(a, a.preset)


def main(argv=None) -> int:
    a = parse_args(argv)
    try:
        cfg = config_from_args(a)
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
