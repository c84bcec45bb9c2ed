"""Typed hyperparameters of a training run (CleanRL style: one dataclass, a docstring per field).

Defaults are the paper's Table I where it has a value; the fields past the
"beyond the paper" line are this project's additions, off or neutral in the
paper-faithful preset (:func:`paper_faithful`) and on in the improved one
(:func:`improved`). Nothing here imports torch.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

ALGOS = ("gca", "td3_ctrl", "td3_prio", "single_td3")
KNOWLEDGE = ("success", "gain", "log-gain", "none")
CONTROL_OUTPUTS = ("linear", "tanh", "residual", "gain", "subset", "fixed", "turns")
MAPPINGS = ("round", "thresh", "prio")
TEACHERS = ("sa_aoi", "voi", "alt_aoi")  # each + sa_lqr; --teacher may also be auto

# Episode ids of the TRAIN-purpose streams: training episodes count from 0, the held-out
# ones from here (never the EVAL seeds).
VAL_EPISODE0 = 1_000_000  # validation
STATS_EPISODE0 = 2_000_000  # normalisation statistics
SELECTION_EPISODE0 = 3_000_000  # teacher choice and model selection between runs


@dataclass
class TrainConfig:
    scenario: str = "scenarios/L5-N5-M5.json"
    """Scenario file or shipped scenario name."""
    algo: str = "gca"
    """gca | td3_ctrl | td3_prio | single_td3 (SPEC §3)."""
    seed: int = 0
    """Seeds torch, exploration noise and the TRAIN-purpose environment streams."""
    episodes: int = 3000
    """Training episodes of ``horizon`` slots (paper: 3000 × 100)."""
    horizon: int = 100
    """Slots per episode; the last slot is a truncation (bootstrapped), not a terminal."""
    beta: float = 0.99
    """Discount factor β."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the twin critics."""
    grad_clip: float = 1.0
    """Global gradient-norm clip for actor and critics."""
    buffer_size: int = 100_000
    """Replay capacity in transitions."""
    batch_size: int = 64
    """Minibatch size of one gradient update."""
    tau: float = 0.005
    """Polyak factor of the target networks: θ' ← τ θ + (1 − τ) θ'."""
    policy_delay: int = 2
    """Actor and target updates every ``policy_delay`` critic updates."""
    exploration_noise: float = 0.1**0.5
    """Std of the Gaussian exploration noise on the normalised action (a_com, a_ctrl/u_scale)."""
    target_policy_noise: float = 0.2
    """Std of the target-policy smoothing noise (normalised action units)."""
    target_noise_clip: float = 0.5
    """Clip of the target-policy smoothing noise."""
    learning_starts: int = 1000
    """Transitions in the buffer before the first gradient update."""
    hidden: tuple[int, ...] = (300, 200, 100)
    """Hidden widths of each actor branch and each critic."""
    layernorm: bool = True
    """LayerNorm after every hidden layer (actor and critics); --no-layernorm turns it off."""
    cascade: bool = True
    """Control branch sees the state concatenated with a_com; --no-cascade feeds it the state."""
    partial_gradient: bool = True
    """Mask a_ctrl by the actuators the noise-free matching schedules in the actor update."""
    knowledge: str = "success"
    """κ(G) of the embedding: success (1 − ε) | gain | log-gain (log10 g + 11) | none."""
    scheduler: str = "aoi_greedy"
    """Fixed scheduler of td3_ctrl."""
    controller: str = "td3"
    """Controller of td3_prio: td3 | lqr | modified_lqr."""
    mapping: str = "prio"
    """Action mapping of single_td3: round | thresh | prio."""
    # ------------------------------------------------------------ beyond the paper
    aoi: bool = False
    """Add the per-device AoI to the actor and critic inputs (ONNX input ``aoi``)."""
    control_output: str = "linear"
    """a_ctrl = u_scale·h (linear) | u_max·tanh(h) | −F x̂ + u_scale·tanh(h) (residual) |
    −(F + g_scale·tanh(H)) x̂ (gain: a state-dependent gain around the loss-aware LQR) |
    subset: soft schedule-aware LQR over the actuators the branch predicts will be
    scheduled (trained to predict the matching) plus a gain residual; fixed: −F x̂, no
    control branch (only the scheduling is learned); turns: schedule-aware LQR over the
    actuators the alt_aoi prior schedules (computed in the graph) plus a gain residual.
    ``gain`` with ``com_prior`` and the alt_aoi teacher becomes ``turns``."""
    kappa_feature: bool = False
    """Add κ̂ = 1 − ε(γ) of every pair (computed in the graph from the CSI) to the actor's
    features, and a_com ⊙ κ̂ to the cascade input."""
    n_envs: int = 1
    """Plants stepped in lock-step by the batched environment."""
    updates_per_step: float = 1.0
    """Gradient updates per batched environment step (paper: one per slot, n_envs = 1)."""
    reward_scale: float = 1.0
    """Critic reward r = −c · reward_scale / c_ref, c_ref the heuristic's per-slot cost
    (1 − β) normalisation included; 1.0 keeps Q near −1 for the heuristic."""
    scale_reward: bool = False
    """Use the normalised reward above; False uses r = −c (paper)."""
    huber: bool = False
    """Huber (smooth L1) critic loss instead of MSE: heavy-tailed costs cannot blow up the step."""
    critic_baseline: bool = False
    """Critic = −[c(s, u) + β x̂'ᵀ S x̂'] · scale + NN residual, x̂' = A x̂ + B u, S the
    loss-aware LQR Riccati solution: an analytic action-gradient for the control part."""
    bc_episodes: int = 0
    """Episodes played by the heuristic sa_aoi+sa_lqr at the start (counted in ``episodes``)."""
    teacher: str = "sa_aoi"
    """Heuristic the actor is cloned from: sa_aoi (+sa_lqr), voi (+sa_lqr, value of
    information), alt_aoi (+sa_lqr, actuators taking turns) or auto (the one with the
    lower J on held-out TRAIN-purpose episodes).
    The a_com target is the teacher's matching weight normalised by its per-plant maximum,
    so that the embedding reproduces the teacher's matching."""
    teachers: tuple[str, ...] = ("sa_aoi", "voi")
    """The heuristics ``teacher = auto`` chooses from."""
    voi_feature: bool = False
    """Add log value-of-information of every device (from x̂, P, in the graph) to the features."""
    com_prior: bool = False
    """gca: a_com = σ(logit(teacher weight) + scheduling branch), the branch starting at
    zero — the actor starts at the teacher's matching and learns a correction of it."""
    bc_log: bool = False
    """Behaviour-cloning loss of a_com on log values (for teachers whose weights span decades)."""
    bc_pretrain_steps: int = 0
    """Behaviour-cloning gradient steps of the actor after the heuristic episodes."""
    bc_early_stop: int = 0
    """Validate every so many cloning steps, and before the first; the actor with the lowest
    validation J is kept, and cloning stops after two validations without improvement (it
    can overfit the heuristic episodes at large scales). 0: off."""
    bc_weight: float = 0.0
    """Weight of the behaviour-cloning term in the TD3 actor loss (TD3+BC); 0 = none."""
    q_weight: float = 1.0
    """Weight of −Q in the actor loss; with bc_weight > 0 it is divided by mean |Q| (TD3+BC)."""
    critic_pretrain_steps: int = 0
    """Critic-only updates after behaviour cloning, before the actor is released."""
    eval_every: int = 0
    """Validation (deterministic, TRAIN-purpose held-out episodes) every so many episodes;
    the best validated actor is exported. 0: export the last actor."""
    val_episodes: int = 50
    """Held-out validation episodes (purpose TRAIN, episode ids from 1e6)."""
    checkpoint_every: int = 300
    """Checkpoint every so many episodes."""
    threads: int = 1
    """torch intra-op threads."""
    eval_episodes: int = 100
    """Final SPEC §2 evaluation: episodes (EVAL purpose, seed 0, deterministic)."""
    eval_seed: int = 0
    """Seed of the final evaluation."""

    def to_dict(self) -> dict:
        d = asdict(self)
        d["hidden"] = list(self.hidden)
        d["teachers"] = list(self.teachers)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> TrainConfig:
        names = {f.name for f in fields(cls)}
        d = {k: v for k, v in d.items() if k in names}
        for k in ("hidden", "teachers"):
            if k in d:
                d[k] = tuple(d[k])
        return cls(**d)

    def validate(self) -> None:
        for name, value, allowed in (("algo", self.algo, ALGOS),
                                     ("knowledge", self.knowledge, KNOWLEDGE),
                                     ("control_output", self.control_output, CONTROL_OUTPUTS),
                                     ("mapping", self.mapping, MAPPINGS)):
            if value not in allowed:
                raise ValueError(f"{name} '{value}' unknown (choose from {', '.join(allowed)})")
        for t in ((self.teacher,) if self.teacher != "auto" else ()) + tuple(self.teachers):
            if t not in TEACHERS:
                raise ValueError(f"teacher '{t}' unknown ({', '.join(TEACHERS)}; or auto)")
        if self.controller not in ("td3", "lqr", "modified_lqr"):
            raise ValueError(f"controller '{self.controller}' unknown (td3, lqr, modified_lqr)")
        if self.episodes < 1 or self.n_envs < 1:
            raise ValueError("episodes and n_envs must be >= 1")


def paper_faithful(**kw) -> TrainConfig:
    """The paper's GCA-DRL (Table I, paper state, direct control output), vectorised over 16
    plants with one update per slot so that it fits the time budget."""
    base = dict(n_envs=16, updates_per_step=4.0, batch_size=64)
    base.update(kw)
    return TrainConfig(**base)


def improved(**kw) -> TrainConfig:
    """This project's configuration for the calibrated regime (docs: SPEC §7's lessons)."""
    base = dict(
        aoi=True, control_output="gain", kappa_feature=True,
        n_envs=32, updates_per_step=2.0, batch_size=256,
        scale_reward=True, huber=True, critic_baseline=True, exploration_noise=0.05,
        target_policy_noise=0.05, target_noise_clip=0.1,
        bc_episodes=320, bc_pretrain_steps=8000, bc_weight=1.0, q_weight=0.05,
        critic_pretrain_steps=3000, actor_lr=3e-5, critic_lr=5e-4, eval_every=160,
        learning_starts=2000, val_episodes=100,
    )
    base.update(kw)
    return TrainConfig(**base)
