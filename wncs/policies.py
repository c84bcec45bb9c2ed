"""Codesign policies: a scheduler that assigns channels and a controller that computes u.

Every policy has one interface, batched over B plants:

- ``reset(rngs)`` with one ``numpy.random.Generator`` per plant (the plant's
  policy stream);
- ``act(obs) -> (D, u)``: the assignment D (B, M+N, L) bool and the commands
  u (B, N), zero for actuators that are not scheduled;
- ``observe(D, delivered)`` after the slot: which scheduled devices got through
  (sensor packet arrived, actuator command acknowledged), for scheduler memory.

``Observation`` carries the controller's state s(t) = {x̂(t), P(t), u_rx(t−1),
G(t)} and the per-device AoI. Names follow SPEC §3.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .lqr import SubsetGain, dlqr, modified_lqr
from .mappings import priority_allocation, success_weights
from .matching import DROP_BELOW, assign_batch, from_channels
from .scenario import Scenario

SCHEDULERS = ("round_robin", "persistent", "aoi_greedy", "csi_greedy", "random")
CONTROLLERS = ("lqr", "modified_lqr")
BENCHMARKS = tuple(f"{s}+{c}" for c in CONTROLLERS for s in SCHEDULERS)
REFERENCE = ("sa_aoi+sa_lqr", "voi+sa_lqr", "alt_aoi+sa_lqr", "oracle")
# Schedulers whose loss rates a loss-aware controller needs.
LOSS_AWARE_SCHEDULERS = SCHEDULERS + ("sa_aoi",)
# voi+sa_lqr and alt_aoi+sa_lqr are designed with sa_aoi's loss rates (their own depend on
# the controller).
_LOSS_RATES_OF = {"voi": "sa_aoi", "alt_aoi": "sa_aoi"}
TURN_PRIORITY = 1e3
"""alt_aoi: the weight an actuator that is owed a command adds to its AoI; it puts the
actuator before every sensor whatever the sensors' AoI (AoI < 10³ in any episode)."""


class PolicyError(ValueError):
    """An unknown policy name or a policy that cannot be built for this scenario."""


@dataclass
class Observation:
    """Controller state of B plants at the start of a slot.

    Attributes
    ----------
    t : ndarray (B,) of int
        Slots since the episode start (since create/reset in the service).
    x_hat : ndarray (B, K)
    P : ndarray (B, K, K)
    u_prev : ndarray (B, N)
        u_rx(t−1).
    csi : ndarray (B, M+N, L)
        Linear channel gains G(t), rows = devices (sensors first).
    aoi : ndarray (B, M+N) of int
    """

    t: np.ndarray
    x_hat: np.ndarray
    P: np.ndarray
    u_prev: np.ndarray
    csi: np.ndarray
    aoi: np.ndarray


# --------------------------------------------------------------------------- schedulers


class Scheduler:
    """Base scheduler: stateless unless a subclass keeps memory."""

    name = "scheduler"
    randomised = False

    def __init__(self, scenario: Scenario):
        self.sc = scenario
        self.rngs: list[np.random.Generator] = []

    def reset(self, rngs):
        self.rngs = list(rngs)

    def schedule(self, obs: Observation):
        raise NotImplementedError

    def observe(self, D, delivered):
        pass

    def memory(self, b: int) -> dict:
        """JSON-able scheduler memory of plant b (for state inspection and persistence)."""
        return {}

    def restore(self, b: int, memory: dict) -> None:
        pass


class RoundRobin(Scheduler):
    """Device (t + l) mod (M+N) gets channel l."""

    name = "round_robin"

    def schedule(self, obs):
        Dn, L = self.sc.D, self.sc.L
        dev = (obs.t[:, None] + np.arange(L)[None]) % Dn  # (B, L)
        D = np.zeros((len(obs.t), Dn, L), dtype=bool)
        b = np.arange(len(obs.t))[:, None]
        D[b, dev, np.arange(L)[None]] = True
        return D


class RandomScheduler(Scheduler):
    """A random permutation picks L devices; the l-th gets channel l."""

    name = "random"
    randomised = True

    def schedule(self, obs):
        Dn, L = self.sc.D, self.sc.L
        ch = np.full((len(obs.t), Dn), -1)
        for b, rng in enumerate(self.rngs):
            ch[b, rng.permutation(Dn)[:L]] = np.arange(L)
        return from_channels(ch, L)


class Persistent(Scheduler):
    """A holder keeps its channel until its packet gets through, then hands it on.

    At t = 0 a random permutation picks L holders. After each slot, in ascending
    l, a holder whose packet decoded releases channel l to a device drawn
    uniformly among those holding none and not released this slot (if none,
    among all holding none); a holder whose packet failed keeps it.
    """

    name = "persistent"
    randomised = True

    def reset(self, rngs):
        super().reset(rngs)
        self.holders = None  # (B, L) device index

    def schedule(self, obs):
        if self.holders is None:
            Dn, L = self.sc.D, self.sc.L
            self.holders = np.stack([rng.permutation(Dn)[:L] for rng in self.rngs])
        B, L = self.holders.shape
        D = np.zeros((B, self.sc.D, L), dtype=bool)
        D[np.arange(B)[:, None], self.holders, np.arange(L)[None]] = True
        return D

    def observe(self, D, delivered):
        Dn = self.sc.D
        for b, rng in enumerate(self.rngs):
            holding = np.zeros(Dn, dtype=bool)
            holding[self.holders[b]] = True
            released = np.zeros(Dn, dtype=bool)
            for l in range(self.holders.shape[1]):
                h = self.holders[b, l]
                if not delivered[b, h]:
                    continue
                holding[h] = False
                released[h] = True
                pool = np.flatnonzero(~holding & ~released)
                if pool.size == 0:
                    pool = np.flatnonzero(~holding)
                nxt = int(pool[rng.integers(pool.size)])
                self.holders[b, l] = nxt
                holding[nxt] = True

    def memory(self, b):
        return {"holders": None if self.holders is None else self.holders[b].tolist()}

    def restore(self, b, memory):
        h = memory.get("holders")
        if h is None:
            return
        if self.holders is None:
            self.holders = np.zeros((len(self.rngs), self.sc.L), dtype=int)
        self.holders[b] = np.asarray(h, dtype=int)


class AoIGreedy(Scheduler):
    """Devices in descending AoI (ties: lower index) each take the best remaining channel."""

    name = "aoi_greedy"

    def schedule(self, obs):
        return priority_allocation(obs.aoi, obs.csi)


class CSIGreedy(Scheduler):
    """Max-gain assignment: ``linear_sum_assignment(G, maximize=True)``, all L pairs kept."""

    name = "csi_greedy"

    def schedule(self, obs):
        B, Dn, L = obs.csi.shape
        D = np.zeros((B, Dn, L), dtype=bool)
        for b in range(B):
            r, c = linear_sum_assignment(obs.csi[b], maximize=True)
            D[b, r, c] = True
        return D


class SuccessAwareAoI(Scheduler):
    """MBGM on (AoI_d + 1)·(1 − ε(γ_dl)), pairs with weight ≤ 1e-6 dropped."""

    name = "sa_aoi"

    def schedule(self, obs):
        w = (obs.aoi[:, :, None] + 1.0) * success_weights(self.sc, obs.csi)
        return assign_batch(w, DROP_BELOW)


class ValueOfInformation(Scheduler):
    """MBGM on the one-slot value of each delivery times its success probability (ours).

    A sensor is worth the drop in Tr(Θ P) if its packet alone arrives,
    v_m = c_m P Θ P c_mᵀ / (c_m P c_mᵀ + V_mm); an actuator is worth the drop in
    the cost-to-go x'ᵀ S x' from applying its best single command,
    v_n = (b_nᵀ S A x̂)² / (R_nn + b_nᵀ S b_n). Both are costs, so they compare;
    P grows while a sensor is not heard, which gives fairness without an AoI
    term. Θ = S = the loss-aware Riccati solution of the paired controller.
    Pairs of weight ≤ 1e-6 are dropped.
    """

    name = "voi"

    def __init__(self, scenario: Scenario, S=None):
        super().__init__(scenario)
        sc = scenario
        self.S = S if S is not None else dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)[1]
        self.SA = self.S @ sc.A
        self.bSb = np.einsum("kn,kj,jn->n", sc.B, self.S, sc.B)

    def values(self, obs):
        """Per-device value (B, M+N): sensors first, then actuators."""
        sc = self.sc
        PC = obs.P @ sc.C.T  # (B, K, M)
        den = np.einsum("mk,bkm->bm", sc.C, PC) + np.diag(sc.V)[None]
        v_s = np.einsum("bkm,kj,bjm->bm", PC, self.S, PC) / den
        bSAx = obs.x_hat @ (sc.B.T @ self.SA).T  # (B, N)
        v_a = bSAx**2 / (np.diag(sc.R) + self.bSb)
        return np.concatenate([v_s, v_a], axis=1)

    def schedule(self, obs):
        w = (self.values(obs)[:, :, None] + 1e-3) * success_weights(self.sc, obs.csi)
        return assign_batch(w, DROP_BELOW)


class AlternatingAoI(Scheduler):
    """Success-aware AoI with the actuators taking turns (ours).

    MBGM on w_d·(1 − ε(γ_dl)), pairs of weight ≤ 1e-6 dropped, with
    w_m = AoI_m + 1 for a sensor; for an actuator w_n = 10³ + AoI_n when its last
    command was not acknowledged (AoI_n > 0) — it goes before every sensor — and
    w_n = 0 when it was (AoI_n = 0): it waits one slot. Actuators therefore alternate,
    and the set this slot schedules is, unless usable channels run out, exactly
    :meth:`predicted_actuators` — a function of the AoI and the CSI alone. A controller
    that cannot see the matching (the actor's control branch) can compute it and
    command as the schedule-aware LQR does (docs/model.md).
    """

    name = "alt_aoi"

    def device_weights(self, aoi):
        """w (B, M+N): sensors AoI + 1; actuators 10³ + AoI when owed a command, else 0."""
        a = np.asarray(aoi, dtype=np.float64)
        M = self.sc.M
        w = a + 1.0
        w[:, M:] = np.where(a[:, M:] > 0, TURN_PRIORITY + a[:, M:], 0.0)
        return w

    def predicted_actuators(self, aoi, kappa):
        """Actuators owed a command with a usable channel (κ > 0.5): (B, N) bool."""
        M = self.sc.M
        return (np.asarray(aoi)[:, M:] > 0) & (np.asarray(kappa)[:, M:].max(axis=2) > 0.5)

    def schedule(self, obs):
        w = self.device_weights(obs.aoi)[:, :, None] * success_weights(self.sc, obs.csi)
        return assign_batch(w, DROP_BELOW)


_SCHEDULERS = {
    cls.name: cls
    for cls in (RoundRobin, Persistent, AoIGreedy, CSIGreedy, RandomScheduler, SuccessAwareAoI,
                ValueOfInformation, AlternatingAoI)
}


def make_scheduler(name: str, scenario: Scenario) -> Scheduler:
    try:
        return _SCHEDULERS[name](scenario)
    except KeyError:
        raise PolicyError(f"unknown scheduler '{name}' (known: {', '.join(_SCHEDULERS)})") from None


# --------------------------------------------------------------------------- controllers


class LinearController:
    """u_tx = −F x̂ for all N actuators."""

    def __init__(self, F):
        self.F = np.asarray(F)

    def control(self, obs, actuator_mask):
        return -obs.x_hat @ self.F.T


class SubsetController:
    """Schedule-aware LQR: the optimal gain over the actuators scheduled this slot."""

    def __init__(self, gain: SubsetGain):
        self.gain = gain

    def control(self, obs, actuator_mask):
        return self.gain(obs.x_hat, actuator_mask)


# --------------------------------------------------------------------------- policies


class Policy:
    """A scheduler and a controller; u is zeroed for actuators without a channel."""

    def __init__(self, name, scenario, scheduler, controller, *, no_contention=False, info=None):
        self.name = name
        self.sc = scenario
        self.scheduler = scheduler
        self.controller = controller
        # oracle: every device delivers every slot, whatever the assignment
        self.no_contention = no_contention
        self.info = info or {}

    @property
    def randomised(self) -> bool:
        return self.scheduler.randomised

    def reset(self, rngs):
        self.scheduler.reset(rngs)

    def act(self, obs: Observation):
        D = self.scheduler.schedule(obs)
        scheduled = D[:, self.sc.M :].any(axis=2)
        if self.no_contention:
            scheduled = np.ones_like(scheduled)
        u = self.controller.control(obs, scheduled)
        return D, np.where(scheduled, u, 0.0)

    def observe(self, D, delivered):
        self.scheduler.observe(D, delivered)


def policy_names() -> list[str]:
    """Every policy that needs no training."""
    return list(BENCHMARKS) + list(REFERENCE)


def make_policy(name: str, scenario: Scenario, loss_rates: dict | None = None) -> Policy:
    """Build a policy by its SPEC §3 name.

    Parameters
    ----------
    loss_rates : dict, optional
        ``{scheduler: [E_0, …, E_{N−1}]}``, the stored actuator loss rates a
        loss-aware controller (``modified_lqr``, ``sa_lqr``) is designed for.
    """
    sc = scenario
    if name == "oracle":
        F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
        return Policy(name, sc, RoundRobin(sc), LinearController(F), no_contention=True)
    if "+" not in name:
        raise PolicyError(
            f"unknown policy '{name}': expected <scheduler>+<controller>, 'sa_aoi+sa_lqr' or "
            f"'oracle' (schedulers: {', '.join(SCHEDULERS)}; controllers: {', '.join(CONTROLLERS)})"
        )
    sched_name, ctrl_name = name.split("+", 1)
    if name in REFERENCE:  # the schedule-aware references (oracle was handled above)
        pass
    elif sched_name not in SCHEDULERS or ctrl_name not in CONTROLLERS:
        if ctrl_name in ("td3_ctrl",) or sched_name.startswith("td3") or name == "gca":
            raise PolicyError(f"policy '{name}' is a trained actor: pass its .onnx file")
        raise PolicyError(
            f"unknown policy '{name}' (schedulers: {', '.join(SCHEDULERS)}; "
            f"controllers: {', '.join(CONTROLLERS)}; or sa_aoi+sa_lqr, oracle)"
        )
    if ctrl_name == "lqr":
        F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
        return Policy(name, sc, make_scheduler(sched_name, sc), LinearController(F))
    E = _loss_rates_for(_LOSS_RATES_OF.get(sched_name, sched_name), loss_rates, sc)
    sol = modified_lqr(sc.A, sc.B, sc.Q, sc.R, sc.beta, E)
    info = {"loss_rates": E.tolist(), "converged": sol.converged, "iterations": sol.iterations}
    if not sol.converged:
        raise NotConvergedError(name, info)
    if sched_name == "voi":
        scheduler = ValueOfInformation(sc, sol.S)
    else:
        scheduler = make_scheduler(sched_name, sc)
    if ctrl_name == "modified_lqr":
        return Policy(name, sc, scheduler, LinearController(sol.F), info=info)
    gain = SubsetGain(sc.A, sc.B, sc.R, sol.S, sc.beta)
    return Policy(name, sc, scheduler, SubsetController(gain), info=info)


class NotConvergedError(PolicyError):
    """A loss-aware controller whose design recursion did not converge."""

    def __init__(self, name, info):
        self.name = name
        self.info = info
        super().__init__(f"policy '{name}': modified LQR not converged for loss rates "
                         f"{np.round(info['loss_rates'], 4).tolist()}")


def _loss_rates_for(sched_name, loss_rates, sc):
    if not loss_rates or sched_name not in loss_rates:
        raise PolicyError(
            f"no stored actuator loss rates for scheduler '{sched_name}' on scenario "
            f"'{sc.name}': estimate them first (python -m sim loss-rates)"
        )
    E = np.asarray(loss_rates[sched_name], dtype=np.float64)
    if E.shape != (sc.N,) or np.any((E < 0) | (E > 1)):
        raise PolicyError(f"loss rates for '{sched_name}' must be N = {sc.N} numbers in [0, 1]")
    return E
