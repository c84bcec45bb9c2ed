"""The four learners of SPEC §3 as objects: what each one decides, and nothing else.

GCA-DRL and the paper's three DRL baselines share the networks (:mod:`training.policies`),
the TD3 update (:mod:`training.algorithm`) and the loop (:mod:`training.train`). They
differ in their actor's scheduling head and trunk, in the mapping that turns a_com into
an assignment, in the parts that are fixed rather than learned (td3_ctrl's scheduler,
td3_prio's LQR controllers), in whether they start from a teacher, and in their names.
Each is a class here, chosen from ``TrainConfig.algo`` once (:func:`make_algorithm`), as
Stable-Baselines3 has one class per algorithm over shared machinery. No string branch on
the algorithm's name is needed anywhere else.
"""

from __future__ import annotations

import numpy as np
import torch

from wncs.mappings import assign
from wncs.policies import make_scheduler

from . import embedding
from .config import TrainConfig

F32_CLAMP = 1e15  # the float32 inputs of the actor are clipped here (x̂ and P can blow up)


def f32(a):
    """float32 copy with NaN → 0 and ±∞ clipped to ±F32_CLAMP."""
    return np.clip(np.nan_to_num(np.asarray(a, dtype=np.float64), nan=0.0), -F32_CLAMP,
                   F32_CLAMP).astype(np.float32)


def obs_tensors(obs, use_aoi: bool) -> dict:
    """The actor's float32 inputs from an observation (the SPEC §3 ONNX interface)."""
    s = {"x_hat": torch.from_numpy(f32(obs.x_hat)), "P": torch.from_numpy(f32(obs.P)),
         "u_prev": torch.from_numpy(f32(obs.u_prev)), "csi": torch.from_numpy(f32(obs.csi))}
    if use_aoi:
        s["aoi"] = torch.from_numpy(f32(obs.aoi))
    return s


class Algorithm:
    """One learner's decisions (subclasses override them).

    Attributes
    ----------
    mapping : str
        How a_com becomes the assignment D: a :func:`wncs.mappings.assign` mapping, or
        ``fixed`` (a scheduler that is not learned; the learner stores its masks).
    shared_trunk : bool
        One trunk with both heads (single TD3) instead of two branches.
    clones_teacher : bool
        Plays the teacher, clones it and fine-tunes with TD3+BC (the warm start).
    fixed_controller : str or None
        ``lqr`` or ``modified_lqr`` when the control is an LQR gain and not learned.
    """

    name = ""
    mapping = ""
    shared_trunk = False
    clones_teacher = False
    fixed_controller: str | None = None

    def __init__(self, cfg: TrainConfig):
        self.cfg = cfg

    # ------------------------------------------------------------ the actor
    def com_shape(self, sc) -> tuple | None:
        """Shape of a_com per plant; None when there is no scheduling head."""
        raise NotImplementedError

    def control_output(self, teacher: str) -> str:
        """The actor's control output (``TrainConfig.control_output``, resolved)."""
        return "fixed" if self.fixed_controller else self.cfg.control_output

    def com_prior(self, teacher: str) -> str | None:
        """The teacher whose matching weights the scheduling branch corrects, if any."""
        return None

    @property
    def rates_of(self) -> str:
        """The scheduler whose actuator loss rates the loss-aware base gain assumes."""
        return "sa_aoi"

    def judges_by_warm_start(self) -> bool:
        """``teacher = auto`` judges the candidates by the actor's untrained start rather
        than by the heuristics themselves."""
        return False

    # ------------------------------------------------------------ acting
    def kappa(self, sc, csi):
        """κ(G) (B, M+N, L) the mapping uses, stored with each transition; zeros when the
        mapping uses none."""
        return np.zeros(csi.shape)

    def scheduler(self, sc):
        """A fresh fixed scheduler (stateful: one per rollout), or None."""
        return None

    def assign(self, sc, a_com, csi, kap=None):
        """Assignment D (B, M+N, L) of a_com; ``kap`` is κ(G) when already computed."""
        return assign(sc, self.mapping, a_com, csi, self.cfg.knowledge, kap=kap)

    # ------------------------------------------------------------ names
    def policy_name(self) -> str:
        """The SPEC §3 policy name the tables use."""
        return self.name

    def mapping_meta(self) -> str:
        """The ``mapping`` metadata of the export (read by ``sim.onnx_policy``)."""
        return self.mapping


class GCA(Algorithm):
    """GCA-DRL: (M+N, L) matching weights → κ(G) ⊙ a_com → max-weight matching; warm-started
    from a teacher, whose matching the scheduling branch may correct (``com_prior``)."""

    name = mapping = "gca"
    clones_teacher = True

    def com_shape(self, sc):
        return (sc.D, sc.L)

    def control_output(self, teacher):
        co = self.cfg.control_output
        if self.cfg.com_prior and teacher == "alt_aoi" and co == "gain":
            return "turns"  # the prior's actuator set is known in the graph: command for it
        return co

    def com_prior(self, teacher):
        if not self.cfg.com_prior:
            return None
        return {"voi": "voi", "sa_aoi": "aoi", "alt_aoi": "alt"}[teacher]

    def judges_by_warm_start(self):
        # the prior's matching with the base gain, which alt_aoi's ``turns`` start beats
        cfg = self.cfg
        return cfg.com_prior and cfg.control_output == "gain" and "alt_aoi" in cfg.teachers

    def kappa(self, sc, csi):
        return embedding.kappa(sc, csi, self.cfg.knowledge)


class TD3Ctrl(Algorithm):
    """A fixed scheduler (``TrainConfig.scheduler``) and learned control: no scheduling
    head; the base gain is loss-aware for that scheduler."""

    name = "td3_ctrl"
    mapping = "fixed"

    def com_shape(self, sc):
        return None

    @property
    def rates_of(self):
        return self.cfg.scheduler

    def scheduler(self, sc):
        return make_scheduler(self.cfg.scheduler, sc)

    def assign(self, sc, a_com, csi, kap=None):
        raise TypeError("td3_ctrl's assignment is its fixed scheduler's (Algorithm.scheduler)")

    def policy_name(self):
        return f"{self.cfg.scheduler}+td3_ctrl"

    def mapping_meta(self):
        return "fixed:" + self.cfg.scheduler


class TD3Prio(Algorithm):
    """TD3 priorities (M+N,) in place of AoI in the aoi_greedy allocation; the control is
    learned (``controller = td3``) or an LQR gain (``lqr``, ``modified_lqr``)."""

    name = "td3_prio"
    mapping = "prio"

    @property
    def fixed_controller(self):
        return None if self.cfg.controller == "td3" else self.cfg.controller

    def com_shape(self, sc):
        return (sc.D,)

    def policy_name(self):
        return f"td3_prio+{self.cfg.controller.replace('td3', 'td3_ctrl')}"


class SingleTD3(Algorithm):
    """One trunk with both heads; the scheduling head's output is mapped by ``round`` (L,),
    ``thresh`` (M+N, L) or ``prio`` (M+N,)."""

    name = "single_td3"
    shared_trunk = True

    @property
    def mapping(self):
        return self.cfg.mapping

    def com_shape(self, sc):
        return {"round": (sc.L,), "thresh": (sc.D, sc.L), "prio": (sc.D,)}[self.cfg.mapping]

    def policy_name(self):
        return f"single_td3_{self.cfg.mapping}"


ALGORITHMS = {c.name: c for c in (GCA, TD3Ctrl, TD3Prio, SingleTD3)}


def make_algorithm(cfg: TrainConfig) -> Algorithm:
    try:
        return ALGORITHMS[cfg.algo](cfg)
    except KeyError:
        raise ValueError(f"algo '{cfg.algo}' unknown (choose from "
                         f"{', '.join(ALGORITHMS)})") from None


class ActorPolicy:
    """A torch actor as a deterministic wncs-style policy (validation, final evaluation)."""

    no_contention = False

    def __init__(self, actor, sc, algo: Algorithm):
        self.actor, self.sc, self.algo = actor, sc, algo
        self.scheduler = algo.scheduler(sc)
        self.name = algo.name
        self.randomised = bool(self.scheduler is not None and self.scheduler.randomised)

    def reset(self, rngs):
        if self.scheduler is not None:
            self.scheduler.reset(rngs)

    def act(self, obs):
        with torch.no_grad():
            a_com, a_ctrl = self.actor(**obs_tensors(obs, self.actor.use_aoi))
        if self.scheduler is not None:
            D = self.scheduler.schedule(obs)
        else:
            D = self.algo.assign(self.sc, a_com.double().numpy(), obs.csi)
        sched = D[:, self.sc.M:].any(axis=2)
        return D, np.where(sched, a_ctrl.double().numpy(), 0.0)

    def observe(self, D, delivered):
        if self.scheduler is not None:
            self.scheduler.observe(D, delivered)
