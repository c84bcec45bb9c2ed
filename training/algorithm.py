"""TD3 with the GCA-DRL specifics (SPEC §3): the update, in the textbook order.

Critic: y = r + β min(Q1', Q2')(s', ã'), ã' the target actor's action with clipped
smoothing noise, its a_ctrl masked by the target's own matching; truncation at
the last slot bootstraps (``done`` is 0 for every stored transition of this
environment, kept for generality). Actor (every ``policy_delay`` critic steps):
partial policy gradient — the matching of the noise-free a_com(s) is recomputed
(numpy, outside the graph), its actuator mask is a constant, and Q1 sees
a_ctrl ⊙ mask, so unscheduled actuators get exactly no gradient. Optional
behaviour-cloning term towards sa_aoi+sa_lqr (TD3+BC normalisation of Q).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
import torch.nn.functional as nnf

from . import embedding

STATE_KEYS = ("x_hat", "P", "u_prev", "csi", "aoi")


def polyak_update(params, target_params, tau: float) -> None:
    """θ' ← τ θ + (1 − τ) θ' (in place)."""
    with torch.no_grad():
        for p, tp in zip(params, target_params, strict=True):
            tp.mul_(1.0 - tau).add_(p, alpha=tau)


class DivergedError(RuntimeError):
    """A loss or cost became non-finite."""


class TD3:
    """The learner: actor, twin critics, their targets and optimisers.

    Parameters
    ----------
    mapping : str
        ``gca`` | ``prio`` | ``thresh`` | ``round`` | ``fixed`` (td3_ctrl: stored masks).
    subset_gain : callable (x_hat (B, K), mask (B, N) bool) -> u (B, N), optional
        sa_lqr, the behaviour-cloning control target.
    u_noise : float
        Actuator units per normalised action unit (noise on a_ctrl is scaled by it).
    """

    def __init__(self, actor, critic, cfg, scenario, *, mapping: str, subset_gain=None,
                 u_noise: float = 1.0, x_scale: float = 1.0, seed: int = 0):
        self.actor, self.critic = actor, critic
        self.actor_target = copy.deepcopy(actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(critic).requires_grad_(False)
        self.actor_opt = torch.optim.Adam(actor.parameters(), lr=cfg.actor_lr)
        self.critic_opt = torch.optim.Adam(critic.parameters(), lr=cfg.critic_lr)
        self.cfg, self.sc = cfg, scenario
        self.mapping = mapping
        self.subset_gain = subset_gain
        self.u_noise = float(u_noise)
        self.x_scale = float(x_scale)
        self.M, self.N = scenario.M, scenario.N
        self.gen = torch.Generator().manual_seed(seed)
        self.n_updates = 0
        self.use_aoi = actor.use_aoi

    # ------------------------------------------------------------------ helpers
    def state(self, batch, prefix=""):
        s = {k: batch[prefix + k] for k in STATE_KEYS if prefix + k in batch}
        if not self.use_aoi:
            s.pop("aoi", None)
        return s

    def actuator_mask(self, a_com, batch, prefix=""):
        """Mask (B, N) float of the actuators the matching of a_com schedules (a constant)."""
        if self.mapping == "fixed":
            return batch[prefix + "mask"]
        a = a_com.detach().double().numpy()
        if self.mapping == "gca":
            D = embedding.gca_assign(a, batch[prefix + "kap"].double().numpy())
        else:
            D = embedding.assign(self.sc, self.mapping, a, batch[prefix + "csi"].double().numpy())
        return torch.from_numpy(D[:, self.M:].any(axis=2).astype(np.float32))

    def _noise(self, shape, std, clip):
        n = torch.randn(shape, generator=self.gen) * std
        return n.clamp(-clip, clip) if clip is not None else n

    def _ctrl_mask(self, mask):
        return mask if self.cfg.partial_gradient else torch.ones_like(mask)

    # ------------------------------------------------------------------ losses
    def bc_loss(self, batch, a_com, a_ctrl, mask):
        """Behaviour cloning towards sa_aoi+sa_lqr: a_com → (AoI+1)/max (on usable pairs),
        a_ctrl → schedule-aware LQR for the actuators this matching schedules."""
        loss = a_ctrl.new_zeros(())
        if self.actor.n_com and self.mapping in ("gca", "prio"):
            tgt = batch["bc_com"]  # the teacher's weight / its per-plant maximum (B, M+N)
            a = a_com
            if self.cfg.bc_log:
                a, tgt = torch.log(a_com + 1e-4), torch.log(tgt + 1e-4)
            if self.mapping == "gca":
                w = (batch["kap"] > 0.5).float() + 0.05
                tgt = tgt[:, :, None].expand_as(a_com)
                loss = loss + (w * (a - tgt) ** 2).sum() / w.sum()
            else:
                loss = loss + ((a - tgt) ** 2).mean()
        logits = getattr(self.actor, "sched_logits", None)
        if self.actor.control_output == "subset" and logits is not None:
            loss = loss + nnf.binary_cross_entropy_with_logits(logits, mask)
        if self.subset_gain is not None and self.actor.n_ctrl:
            x = batch["x_hat"]
            m = mask.numpy() > 0.5
            u_t = torch.from_numpy(self.subset_gain(x.double().numpy(), m).astype(np.float32))
            scale = self.u_noise * (1.0 + x.norm(dim=1, keepdim=True) / self.x_scale)
            err = mask * (a_ctrl - u_t) / scale
            loss = loss + (err**2).sum() / mask.sum().clamp(min=1.0)
        return loss

    def critic_loss(self, batch):
        cfg = self.cfg
        s, s2 = self.state(batch), self.state(batch, "n_")
        with torch.no_grad():
            a2_com, a2_ctrl = self.actor_target(**s2)
            if self.actor.n_com:
                a2_com = (a2_com + self._noise(a2_com.shape, cfg.target_policy_noise,
                                               cfg.target_noise_clip)).clamp(0.0, 1.0)
            a2_ctrl = a2_ctrl + self.u_noise * self._noise(
                a2_ctrl.shape, cfg.target_policy_noise, cfg.target_noise_clip)
            m2 = self._ctrl_mask(self.actuator_mask(a2_com, batch, "n_"))
            q1t, q2t = self.critic_target(s2, a2_com, a2_ctrl * m2)
            y = batch["reward"] + cfg.beta * (1.0 - batch["done"]) * torch.min(q1t, q2t)
        u = batch["a_ctrl"] * self._ctrl_mask(batch["mask"])
        q1, q2 = self.critic(s, batch["a_com"], u)
        lf = nnf.smooth_l1_loss if cfg.huber else nnf.mse_loss
        return lf(q1, y) + lf(q2, y), q1.detach()

    def actor_loss(self, batch, bc_weight: float):
        s = self.state(batch)
        a_com, a_ctrl = self.actor(**s)
        mask = self.actuator_mask(a_com, batch)
        q = self.critic(s, a_com, a_ctrl * self._ctrl_mask(mask))[0]
        cfg = self.cfg
        if bc_weight > 0:
            lam = cfg.q_weight / q.abs().mean().detach().clamp(min=1e-6)
            return -lam * q.mean() + bc_weight * self.bc_loss(batch, a_com, a_ctrl, mask)
        return -cfg.q_weight * q.mean()

    # ------------------------------------------------------------------ steps
    def _step(self, opt, loss, params, what):
        if not torch.isfinite(loss):
            raise DivergedError(f"non-finite {what} loss at update {self.n_updates}")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        opt.step()

    def update(self, batch, *, train_actor: bool = True, bc_weight: float = 0.0) -> dict:
        """One critic step; every ``policy_delay``-th also an actor step and the Polyak updates."""
        closs, q = self.critic_loss(batch)
        self._step(self.critic_opt, closs, self.critic.parameters(), "critic")
        self.n_updates += 1
        out = {"critic_loss": float(closs.detach()), "q": float(q.mean())}
        if self.n_updates % self.cfg.policy_delay == 0:
            if train_actor:
                aloss = self.actor_loss(batch, bc_weight)
                self._step(self.actor_opt, aloss, self.actor.parameters(), "actor")
                out["actor_loss"] = float(aloss.detach())
                polyak_update(self.actor.parameters(), self.actor_target.parameters(),
                              self.cfg.tau)
            polyak_update(self.critic.parameters(), self.critic_target.parameters(),
                          self.cfg.tau)
        return out

    def bc_step(self, batch) -> float:
        """One behaviour-cloning step of the actor alone (pretraining)."""
        s = self.state(batch)
        self.actor.detach_cascade = True
        try:
            a_com, a_ctrl = self.actor(**s)
        finally:
            self.actor.detach_cascade = False
        mask = self.actuator_mask(a_com, batch)
        loss = self.bc_loss(batch, a_com, a_ctrl, mask)
        self._step(self.actor_opt, loss, self.actor.parameters(), "behaviour-cloning")
        return float(loss.detach())

    def sync_actor_target(self) -> None:
        self.actor_target.load_state_dict(self.actor.state_dict())

    def state_dict(self) -> dict:
        return {"actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                "actor_target": self.actor_target.state_dict(),
                "critic_target": self.critic_target.state_dict(),
                "actor_opt": self.actor_opt.state_dict(),
                "critic_opt": self.critic_opt.state_dict(),
                "n_updates": self.n_updates, "gen": self.gen.get_state()}

    def load_state_dict(self, d: dict) -> None:
        for k in ("actor", "critic", "actor_target", "critic_target"):
            getattr(self, k).load_state_dict(d[k])
        self.actor_opt.load_state_dict(d["actor_opt"])
        self.critic_opt.load_state_dict(d["critic_opt"])
        self.n_updates = int(d["n_updates"])
        self.gen.set_state(d["gen"])
