"""Typed hyperparameters of a training run (CleanRL style: one dataclass, a docstring per field).

The defaults are the best known recipe: the one the shipped GCA actors were trained with
(``models/gca-*.onnx``, metadata ``config``; docs/training.md). The presets name the
recipes: :func:`shipped` (the defaults), :func:`improved` (the same stabilisation with the
earlier warm start: teacher sa_aoi, cloned scheduler, 8,000 cloning steps) and
:func:`paper_faithful` (the paper's Table I, state and direct control output). The
command line of ``python -m training.train`` is generated from the fields (:func:`add_arguments`),
each field's docstring its help. Nothing here imports torch.
"""

from __future__ import annotations

import argparse
import ast
import inspect
import typing
from dataclasses import MISSING, asdict, dataclass, fields

ALGOS = ("gca", "td3_ctrl", "td3_prio", "single_td3")
KNOWLEDGE = ("success", "gain", "log-gain", "none")
CONTROL_OUTPUTS = ("linear", "tanh", "residual", "gain", "subset", "fixed", "turns", "follow")
MAPPINGS = ("round", "thresh", "prio")
CONTROLLERS = ("td3", "lqr", "modified_lqr")
TEACHERS = ("sa_aoi", "voi", "alt_aoi")  # each + sa_lqr; --teacher may also be auto

# Episode ids of the TRAIN-purpose streams: training episodes count from 0, the held-out
# ones from here (never the EVAL seeds).
VAL_EPISODE0 = 1_000_000  # validation
STATS_EPISODE0 = 2_000_000  # normalisation statistics
SELECTION_EPISODE0 = 3_000_000  # teacher choice and model selection between runs
# Judging a refit against its warm start (training.distil, training.refit): the warm start
# was kept as the best of its training run on the validation episodes, so on those it is
# ahead of any other actor by its selection alone.
JUDGE_EPISODE0 = 7_000_000
JUDGES = {"fresh": (JUDGE_EPISODE0, 1000),  # (first episode id, episodes)
          "val": (VAL_EPISODE0, 100)}  # the validation episodes the warm start was kept on


@dataclass
class TrainConfig:
    scenario: str = "scenarios/L5-N5-M5.json"
    """Scenario file or shipped scenario name."""
    algo: str = "gca"
    """gca | td3_ctrl | td3_prio | single_td3 (SPEC §3)."""
    seed: int = 0
    """Seeds torch, exploration noise and the TRAIN-purpose environment streams."""
    episodes: int = 2000
    """Training episodes of ``horizon`` slots, rounded up to whole rounds of ``n_envs``
    (paper: 3000; the shipped actors: 2000 up to 25 devices, 1200 above)."""
    horizon: int = 100
    """Slots per episode; the last slot is a truncation (bootstrapped), not a terminal."""
    beta: float = 0.99
    """Discount factor β."""
    actor_lr: float = 3e-5
    """Adam learning rate of the actor (paper: 1e-3)."""
    critic_lr: float = 5e-4
    """Adam learning rate of the twin critics (paper: 1e-3)."""
    grad_clip: float = 1.0
    """Global gradient-norm clip for actor and critics."""
    buffer_size: int = 100_000
    """Replay capacity in transitions."""
    batch_size: int = 256
    """Minibatch size of one gradient update (paper: 64)."""
    tau: float = 0.005
    """Polyak factor of the target networks: θ' ← τ θ + (1 − τ) θ'."""
    policy_delay: int = 2
    """Actor and target updates every ``policy_delay`` critic updates."""
    exploration_noise: float = 0.05
    """Std of the Gaussian exploration noise on the normalised action (a_com, a_ctrl/u_scale)
    (paper: √0.1)."""
    target_policy_noise: float = 0.05
    """Std of the target-policy smoothing noise, normalised action units (paper: 0.2)."""
    target_noise_clip: float = 0.1
    """Clip of the target-policy smoothing noise (paper: 0.5)."""
    learning_starts: int = 2000
    """Transitions in the buffer before the first gradient update (paper: 1000)."""
    hidden: tuple[int, ...] = (300, 200, 100)
    """Hidden widths of each actor branch and each critic."""
    layernorm: bool = True
    """LayerNorm after every hidden layer (actor and critics)."""
    cascade: bool = True
    """Control branch sees the state concatenated with a_com (else the state alone)."""
    partial_gradient: bool = True
    """Mask a_ctrl by the actuators the noise-free matching schedules in the actor update."""
    knowledge: str = "success"
    """κ(G) of the embedding: success (1 − ε) | gain | log-gain (log10 g + 11) | none."""
    scheduler: str = "aoi_greedy"
    """Fixed scheduler of td3_ctrl (a wncs scheduler name)."""
    controller: str = "td3"
    """Controller of td3_prio: td3 | lqr | modified_lqr."""
    mapping: str = "prio"
    """Action mapping of single_td3: round | thresh | prio."""
    # ------------------------------------------------------------ beyond the paper
    aoi: bool = True
    """Add the per-device AoI to the actor and critic inputs (ONNX input ``aoi``; paper: off)."""
    control_output: str = "gain"
    """a_ctrl = u_scale·h (linear, the paper) | u_max·tanh(h) | −F x̂ + u_scale·tanh(h)
    (residual) | −(F + g_scale·tanh(H)) x̂ (gain: a state-dependent gain around the
    loss-aware LQR) | subset: soft schedule-aware LQR over the actuators the branch predicts
    will be scheduled (trained to predict the matching) plus a gain residual; fixed: −F x̂,
    no control branch (only the scheduling is learned); turns: schedule-aware LQR over the
    actuators the alt_aoi prior schedules (computed in the graph) plus a gain residual;
    follow: the same over the actuators the scheduling branch marks (a_com > ½ on a usable
    channel), the set its own matching schedules (gca; training.distil).
    ``gain`` with ``com_prior`` and the alt_aoi teacher becomes ``turns``."""
    kappa_feature: bool = True
    """Add κ̂ = 1 − ε(γ) of every pair (computed in the graph from the CSI) to the actor's
    features, and a_com ⊙ κ̂ to the cascade input (paper: off)."""
    n_envs: int = 32
    """Plants stepped in lock-step by the batched environment (paper: 1)."""
    updates_per_step: float = 2.0
    """Gradient updates per batched environment step (paper: one per slot, n_envs = 1)."""
    reward_scale: float = 1.0
    """Critic reward r = −c · reward_scale / c_ref, c_ref the heuristic's per-slot cost
    (1 − β) normalisation included; 1.0 keeps Q near −1 for the heuristic."""
    scale_reward: bool = True
    """Use the normalised reward above (paper: off, r = −c)."""
    huber: bool = True
    """Huber (smooth L1) critic loss instead of MSE: heavy-tailed costs cannot blow up the
    step (paper: MSE)."""
    critic_baseline: bool = True
    """Critic = −[c(s, u) + β x̂'ᵀ S x̂'] · scale + NN residual, x̂' = A x̂ + B u, S the
    loss-aware LQR Riccati solution: an analytic action-gradient for the control part
    (paper: an MLP)."""
    bc_episodes: int = 320
    """gca: episodes played by the teacher at the start (counted in ``episodes``; paper: 0)."""
    teacher: str = "auto"
    """Heuristic the actor is cloned from: sa_aoi (+sa_lqr), voi (+sa_lqr, value of
    information), alt_aoi (+sa_lqr, actuators taking turns) or auto (the one among
    ``teachers`` with the lower J on held-out TRAIN-purpose episodes).
    The a_com target is the teacher's matching weight normalised by its per-plant maximum,
    so that the embedding reproduces the teacher's matching."""
    teachers: tuple[str, ...] = ("sa_aoi", "voi", "alt_aoi")
    """The heuristics ``teacher = auto`` chooses from."""
    voi_feature: bool = True
    """Add log value-of-information of every device (from x̂, P, in the graph) to the
    features."""
    com_prior: bool = True
    """gca: a_com = σ(logit(teacher weight) + scheduling branch), the branch starting at
    zero — the actor starts at the teacher's matching and learns a correction of it."""
    bc_log: bool = True
    """Behaviour-cloning loss of a_com on log values (for teachers whose weights span
    decades)."""
    bc_pretrain_steps: int = 12000
    """Behaviour-cloning gradient steps of the actor after the teacher's episodes."""
    bc_early_stop: int = 2000
    """Validate every so many cloning steps, and before the first; the actor with the lowest
    validation J is kept, and cloning stops after two validations without improvement (it
    can overfit the teacher's episodes at large scales). 0: off."""
    bc_weight: float = 1.0
    """Weight of the behaviour-cloning term in the TD3 actor loss (TD3+BC); 0 = none."""
    q_weight: float = 0.05
    """Weight of −Q in the actor loss; with bc_weight > 0 it is divided by mean |Q| (TD3+BC;
    paper: 1)."""
    critic_pretrain_steps: int = 3000
    """Critic-only updates after behaviour cloning, before the actor is released."""
    eval_every: int = 160
    """Validation (deterministic, TRAIN-purpose held-out episodes) every so many episodes;
    the best validated actor is exported. 0: export the last actor."""
    val_episodes: int = 100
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
        """A stored config; a field it predates takes the value runs had before the field
        existed (:data:`PREDATED`), not today's default."""
        names = {f.name for f in fields(cls)}
        d = {**PREDATED, **{k: v for k, v in d.items() if k in names}}
        for k in ("hidden", "teachers"):
            d[k] = tuple(d[k])
        return cls(**d)

    def validate(self) -> None:
        for name, allowed in CHOICES.items():
            values = getattr(self, name)
            for v in values if isinstance(values, tuple) else (values,):
                if v not in allowed:
                    raise ValueError(f"{name} '{v}' unknown (choose from {', '.join(allowed)})")
        if self.episodes < 1 or self.n_envs < 1:
            raise ValueError("episodes and n_envs must be >= 1")


CHOICES = {"algo": ALGOS, "knowledge": KNOWLEDGE, "control_output": CONTROL_OUTPUTS,
           "mapping": MAPPINGS, "controller": CONTROLLERS, "teacher": (*TEACHERS, "auto"),
           "teachers": TEACHERS}
"""The allowed values of the fields that name a choice (checked by ``validate``, offered
by the command line)."""

PAPER = dict(
    episodes=3000, actor_lr=1e-3, critic_lr=1e-3, batch_size=64, exploration_noise=0.1**0.5,
    target_policy_noise=0.2, target_noise_clip=0.5, learning_starts=1000,
    aoi=False, control_output="linear", kappa_feature=False, n_envs=1, updates_per_step=1.0,
    scale_reward=False, huber=False, critic_baseline=False, bc_episodes=0, teacher="sa_aoi",
    teachers=("sa_aoi", "voi"), voi_feature=False, com_prior=False, bc_log=False,
    bc_pretrain_steps=0, bc_early_stop=0, bc_weight=0.0, q_weight=1.0,
    critic_pretrain_steps=0, eval_every=0, val_episodes=50)
"""The paper's values (Table I) of every field whose default is this project's, and the
project's additions off."""

PREDATED = {**asdict(TrainConfig()), **PAPER}
"""What a stored config that predates a field ran with: the paper's value, or the addition
off (each field was added neutral)."""

IMPROVED = dict(
    aoi=True, control_output="gain", kappa_feature=True,
    n_envs=32, updates_per_step=2.0, batch_size=256,
    scale_reward=True, huber=True, critic_baseline=True, exploration_noise=0.05,
    target_policy_noise=0.05, target_noise_clip=0.1,
    bc_episodes=320, bc_pretrain_steps=8000, bc_weight=1.0, q_weight=0.05,
    critic_pretrain_steps=3000, actor_lr=3e-5, critic_lr=5e-4, eval_every=160,
    learning_starts=2000, val_episodes=100)
"""The ``improved`` preset's changes to the paper's values."""

NO_WARM_START = dict(bc_episodes=0, bc_pretrain_steps=0, critic_pretrain_steps=0,
                     bc_weight=0.0)
"""The DRL baselines under the improved recipe: the warm start is GCA-DRL's."""


def paper_faithful(**kw) -> TrainConfig:
    """The paper's GCA-DRL (Table I, paper state, direct control output), vectorised over 16
    plants with one update per 4 slots so that it fits the time budget; td3_ctrl is the
    paper's vanilla TD3 (no LayerNorm, no cascade) unless told otherwise."""
    base = {**PAPER, "n_envs": 16, "updates_per_step": 4.0, "batch_size": 64}
    if kw.get("algo") == "td3_ctrl":
        base.update(layernorm=False, cascade=False)
    return TrainConfig(**{**base, **kw})


def improved(**kw) -> TrainConfig:
    """This project's stabilisation for the calibrated regime (docs/training.md) with the
    earlier warm start (teacher sa_aoi, scheduling branch cloned, 8,000 cloning steps);
    the DRL baselines without the warm start."""
    base = {**PAPER, **IMPROVED}
    if kw.get("algo", "gca") != "gca":
        base.update(NO_WARM_START)
    return TrainConfig(**{**base, **kw})


def shipped(**kw) -> TrainConfig:
    """The recipe of the shipped actors (the defaults): :func:`improved` with the teacher
    chosen among sa_aoi, voi and alt_aoi, the scheduling branch a correction of its
    matching (``com_prior``), the VoI feature, log-BC and 12,000 early-stopped cloning
    steps. The DRL baselines have no warm start: for them it is :func:`improved`."""
    if kw.get("algo", "gca") != "gca":
        return improved(**kw)
    return TrainConfig(**kw)


PRESETS = {"shipped": shipped, "improved": improved, "paper": paper_faithful}


# ---------------------------------------------------------------------- command line
def field_docs(cls=TrainConfig) -> dict[str, str]:
    """Each field's docstring (the string literal under it in the class body), one line."""
    tree = ast.parse(inspect.getsource(cls))
    body = tree.body[0].body
    docs = {}
    for node, nxt in zip(body, body[1:], strict=False):
        if isinstance(node, ast.AnnAssign) and isinstance(nxt, ast.Expr) and \
                isinstance(nxt.value, ast.Constant) and isinstance(nxt.value.value, str):
            docs[node.target.id] = " ".join(nxt.value.value.split())
    return docs


def add_arguments(parser: argparse.ArgumentParser, cls=TrainConfig) -> None:
    """One option per field, ``--field-name``, its docstring the help and the default
    (the shipped recipe's) shown; booleans also as ``--no-field-name``; tuples take
    several values. Every option defaults to None: a preset's value stands unless given."""
    docs, hints = field_docs(cls), typing.get_type_hints(cls)
    group = parser.add_argument_group("training configuration (TrainConfig)")
    for f in fields(cls):
        t = hints[f.name]
        default = f.default if f.default is not MISSING else None
        shown = " ".join(map(str, default)) if isinstance(default, tuple) else default
        kw = {"default": None, "help": f"{docs.get(f.name, '')} [default: {shown}]"
              .replace("%", "%%"), "dest": f.name}
        if t is bool:
            kw["action"] = argparse.BooleanOptionalAction
        elif typing.get_origin(t) is tuple:
            kw.update(nargs="+", type=typing.get_args(t)[0])
        else:
            kw["type"] = t
        if f.name in CHOICES:
            kw["choices"] = CHOICES[f.name]
        group.add_argument("--" + f.name.replace("_", "-"), **kw)


def from_arguments(args: argparse.Namespace, preset: str = "shipped",
                   cls=TrainConfig) -> TrainConfig:
    """The preset's config with every option given on the command line in its place."""
    given = {}
    for f in fields(cls):
        v = getattr(args, f.name, None)
        if v is not None:
            given[f.name] = tuple(v) if isinstance(v, list) else v
    cfg = PRESETS[preset](**given)
    cfg.validate()
    return cfg
