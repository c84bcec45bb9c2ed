"""Per-plant controller state: the mKF, the policy, AoI and the slot bookkeeping of SPEC §5.

A request for slot s carries what happened in slot s−1. The controller holds the
prior x̂(s−1), P(s−1) and the decision of slot s−1; a step for slot s

1. checks the request against the plant (shapes, ranges, duplicates, devices
   scheduled in s−1) before touching any state, so a 422 leaves it unchanged;
2. closes slot s−1: mKF update on the sensor rows that arrived, u_rx(s−1) from
   the ACKs, scheduler memory and AoI; a gap (s > last + 1) counts the missing
   slots as lost (no packets, no ACKs, u_rx = 0) and propagates the estimator;
3. decides slot s from s(s) = {x̂(s), P(s), u_rx(s−1), G(s)} and keeps the reply,
   so the same slot with the same body replays it byte for byte.

No I/O here except through the callbacks the caller passes.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from wncs import estimator
from wncs.cost import aoi_next
from wncs.mappings import knowledge
from wncs.matching import from_channels
from wncs.policies import Observation, PolicyError
from wncs.scenario import Scenario, ScenarioError, from_dict, load

from .errors import BadInputError, PlantNotFoundError, SlotConflictError
from .metrics import Metrics
from .runtime import (
    FALLBACK_POLICY,
    GCAPolicy,
    ModelStatus,
    ModelStore,
    build_policy,
    fallback_policy,
    read_loss_rates,
)
from .schemas import PlantConfig, StepRequest

log = logging.getLogger("service.controller")

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")
SNAPSHOT_VERSION = 1


def _num(x: float) -> str:
    # repr reads back exactly (what json.dumps writes); non-finite as json.dumps does
    return float.__repr__(x) if math.isfinite(x) else json.dumps(x)


def _split(D, M: int):
    """wncs.matching.split with fewer numpy round trips (it is on the slot path)."""
    chans = [c if h else None
             for c, h in zip(D.argmax(axis=1).tolist(), D.any(axis=1).tolist(), strict=True)]
    return chans[:M], chans[M:]


@functools.lru_cache(maxsize=64)
def _quoted(name: str) -> str:
    return json.dumps(name)


def _chans(ch) -> str:
    return ",".join("null" if c is None else str(c) for c in ch)


def _reply_json(slot, sensor_ch, actuator_ch, u, policy, fallback, state_cost, est_cost,
                timing, met, missed) -> bytes:
    """The reply of SPEC §5 as compact JSON, written by hand: json.dumps costs more
    than the estimator here. Equal to ``json.dumps(reply, separators=(",", ":"))``."""
    ul = u.tolist()
    cmds = ",".join(f'{{"actuator":{n},"u":{_num(ul[n])}}}'
                    for n, c in enumerate(actuator_ch) if c is not None)
    return (
        f'{{"slot":{slot},"sensor_channels":[{_chans(sensor_ch)}],'
        f'"actuator_channels":[{_chans(actuator_ch)}],"commands":[{cmds}],'
        f'"policy":{_quoted(policy)},"fallback":{"true" if fallback else "false"},'
        f'"estimate":{{"state_cost":{_num(state_cost)},"estimation_cost":{_num(est_cost)}}},'
        f'"timing_us":{{"estimator":{timing[0]},"policy":{timing[1]},"matching":{timing[2]},'
        f'"total":{timing[3]}}},"deadline_met":{"true" if met else "false"},'
        f'"missed_slots":{missed}}}'
    ).encode()


@dataclass
class Decision:
    D: np.ndarray  # (M+N, L) bool
    u: np.ndarray  # (N,) commands, zero for unscheduled actuators
    policy_ns: int
    matching_ns: int
    by_fallback: bool


@dataclass
class Opened:
    """A step between :meth:`PlantController.begin` and its decision: slot s−1 closed on
    copies, the observation of slot s built, nothing of the plant changed yet."""

    slot: int
    raw: bytes | None
    req: StepRequest
    t_recv: int
    est_ns: int
    missed: int
    t_new: int
    saved: tuple | None  # scheduler memory and policy stream before begin, when randomised
    obs: Observation


class PlantController:
    """One plant: its scenario, policy, estimator state and slot bookkeeping."""

    def __init__(
        self,
        plant_id: str,
        config: PlantConfig,
        scenario: Scenario,
        *,
        policy,
        model: ModelStatus | None,
        slot_ms: float,
        metrics: Metrics,
    ):
        self.id = plant_id
        self.config = config
        self.sc = scenario
        self.policy = policy  # None: gca without a usable model
        self.model = model
        self.fallback = fallback_policy(scenario) if config.policy == "gca" else None
        self.slot_ms = slot_ms
        self.metrics = metrics
        self._m = metrics.plant(plant_id)
        self._x0, self._P0 = self._prior(config)
        self.filter = estimator.LoopFilter(scenario.A, scenario.B, scenario.C, scenario.V,
                                           scenario.W)
        self._fail_logged = 0
        self.reset()
        metrics.fallback_active.labels(plant_id).set(1.0 if self.policy is None else 0.0)

    # ------------------------------------------------------------------ set-up
    def _prior(self, config: PlantConfig):
        sc = self.sc
        x0 = np.zeros(sc.K)
        P0 = np.zeros((sc.K, sc.K))
        if config.x0 is not None:
            if len(config.x0) != sc.K:
                raise BadInputError("x0", f"x0 has {len(config.x0)} entries, expected K = {sc.K}")
            x0 = np.asarray(config.x0, dtype=np.float64)
        if config.P0 is not None:
            if len(config.P0) != sc.K or any(len(r) != sc.K for r in config.P0):
                raise BadInputError("P0", f"P0 must be K×K = {sc.K}×{sc.K}")
            P0 = np.asarray(config.P0, dtype=np.float64)
            if not np.allclose(P0, P0.T, atol=1e-9):
                raise BadInputError("P0", "P0 must be symmetric")
            if np.linalg.eigvalsh(P0).min() < -1e-9:
                raise BadInputError("P0", "P0 must be positive semi-definite")
        return x0, P0

    def reset(self):
        """Back to the prior of create: slot unknown, t = 0, x̂ = x0, P = P0."""
        sc = self.sc
        self.slot: int | None = None
        self.t = 0
        self.x_hat = self._x0[None].copy()
        self.P = self._P0[None].copy()
        self.u_prev = np.zeros((1, sc.N))
        self.aoi = np.zeros((1, sc.D), dtype=np.int64)
        self.D_prev: np.ndarray | None = None
        self.u_prev_tx = np.zeros(sc.N)
        self.by_fallback = False
        self.last_body: bytes | None = None
        self.last_request: StepRequest | None = None
        self.last_reply: bytes | None = None
        self.rng = np.random.default_rng(self.config.seed)
        for p in (self.policy, self.fallback):
            if p is not None:
                p.reset([self.rng])

    @property
    def policy_name(self) -> str:
        return self.config.policy

    @property
    def answering(self) -> str:
        """The policy that answers now (the fallback when gca has no model)."""
        return FALLBACK_POLICY if self.policy is None else self.config.policy

    # ------------------------------------------------------------------ checks
    def _check(self, req: StepRequest):
        """Shapes, ranges, duplicates and scheduled devices; returns the parsed arrays."""
        sc = self.sc
        csi = req.csi
        if len(csi) != sc.D:
            raise BadInputError("csi", f"csi has {len(csi)} rows, expected M+N = {sc.D} "
                           f"(sensors first, then actuators)")
        for d, row in enumerate(csi):
            if len(row) != sc.L:
                raise BadInputError(("csi", d), f"csi row {d} has {len(row)} gains, expected "
                               f"L = {sc.L} (one per channel)")
        G = np.array(csi, dtype=np.float64)
        if not (G > 0).all():
            d, l = (int(i) for i in np.argwhere(~(G > 0))[0])
            raise BadInputError(("csi", d, l), f"gain {G[d, l]!r} must be > 0 (linear power gain)")
        first = self.slot is None
        gap = not first and req.slot != self.slot + 1
        if first or gap:
            why = ("the first step after create/reset carries none (nothing was scheduled)"
                   if first else f"slot {req.slot - 1} was lost: nothing was scheduled in it")
            if req.measurements:
                raise BadInputError(("measurements", 0, "sensor"), f"unexpected measurement: {why}")
            if req.acks:
                raise BadInputError(("acks", 0), f"unexpected ACK: {why}")
            return G, None, None, None
        sent = self.D_prev.any(axis=1)
        y = np.zeros(sc.M)
        received = np.zeros(sc.M, dtype=bool)
        for i, meas in enumerate(req.measurements):
            m = meas.sensor
            if not 0 <= m < sc.M:
                raise BadInputError(("measurements", i, "sensor"),
                               f"sensor {m} out of range 0..{sc.M - 1}")
            if received[m]:
                raise BadInputError(("measurements", i, "sensor"), f"duplicate sensor {m}")
            if not sent[m]:
                raise BadInputError(("measurements", i, "sensor"),
                               f"sensor {m} was not scheduled in slot {self.slot}")
            received[m] = True
            y[m] = meas.value
        acked = np.zeros(sc.N, dtype=bool)
        for i, n in enumerate(req.acks):
            if not 0 <= n < sc.N:
                raise BadInputError(("acks", i), f"actuator {n} out of range 0..{sc.N - 1}")
            if acked[n]:
                raise BadInputError(("acks", i), f"duplicate actuator {n}")
            if not sent[sc.M + n]:
                raise BadInputError(("acks", i),
                               f"actuator {n} was not scheduled in slot {self.slot}")
            acked[n] = True
        return G, y, received, acked

    # ------------------------------------------------------------------ the step
    def step(self, req: StepRequest, raw: bytes | None = None, t_recv: int | None = None):
        """Answer slot ``req.slot``; returns (reply bytes, stepped: bool).

        Raises
        ------
        SlotConflictError
            The slot was answered with another body, or is older than the last.
        BadInputError
            The request does not fit the plant; no state was changed.
        """
        op = self.begin(req, raw, t_recv)
        if isinstance(op, bytes):
            return op, False
        try:
            dec = self._decide(op.obs)
        except Exception:
            self.abandon(op)
            raise
        return self.finish(op, dec), True

    def begin(self, req: StepRequest, raw: bytes | None = None,
              t_recv: int | None = None) -> bytes | Opened:
        """Checks and the close of slot s−1, nothing committed: the replayed reply
        (bytes) or the :class:`Opened` step to decide and :meth:`finish` (or
        :meth:`abandon`). Raises as :meth:`step`."""
        t_recv = time.perf_counter_ns() if t_recv is None else t_recv
        s = req.slot
        if self.slot is not None:
            if s == self.slot:
                if (raw is not None and raw == self.last_body) or req == self.last_request:
                    self.metrics.replays.labels(self.id).inc()
                    return self.last_reply
                self.metrics.conflicts.labels(self.id).inc()
                raise SlotConflictError(f"slot {s} was already answered with another body")
            if s < self.slot:
                self.metrics.conflicts.labels(self.id).inc()
                raise SlotConflictError(
                    f"slot {s} is older than the last answered slot {self.slot}")
        try:
            G, y, received, acked = self._check(req)
        except BadInputError:
            self.metrics.rejected.labels(self.id).inc()
            raise
        sc = self.sc

        # ---- close slot s−1 (and the lost slots of a gap)
        t0 = time.perf_counter_ns()
        missed = 0
        # nothing is committed until the decision exists: an unexpected error (→ 500)
        # leaves the plant as it was, scheduler memory and policy stream included
        x_hat, P, u_rx, aoi, t_new = self.x_hat, self.P, self.u_prev, self.aoi, self.t
        saved = None
        if self.slot is not None:
            lost = s - self.slot  # ≥ 1 slots from the last decision to this one
            if received is None:  # a gap: the outcome of slot `self.slot` never came
                received = np.zeros(sc.M, dtype=bool)
                acked = np.zeros(sc.N, dtype=bool)
                y = np.zeros(sc.M)
            u1 = np.where(acked, self.u_prev_tx, 0.0)
            xe, Pe = self.filter.step(self.x_hat[0], self.P[0], y, received, u1)
            x_hat, P, u_rx = xe[None], Pe[None], u1[None]
            delivered = np.concatenate([received, acked])[None]
            decider = self.fallback if self.by_fallback else self.policy
            if decider.scheduler.randomised:
                saved = (decider, decider.scheduler.memory(0), self.rng.bit_generator.state)
            decider.observe(self.D_prev[None], delivered)
            aoi = aoi_next(self.aoi, delivered)
            if lost > 1:
                missed = lost - 1
                zero = np.zeros(sc.N)
                xe, Pe = x_hat[0], P[0]
                for _ in range(missed):
                    xe, Pe = self.filter.predict(xe, Pe, zero)
                x_hat, P = xe[None], Pe[None]
                aoi = aoi + missed
                u_rx = zero[None]
            t_new = self.t + lost
        t1 = time.perf_counter_ns()
        obs = Observation(t=np.array([t_new]), x_hat=x_hat, P=P, u_prev=u_rx, csi=G[None],
                          aoi=aoi)
        return Opened(s, raw, req, t_recv, t1 - t0, missed, t_new, saved, obs)

    def abandon(self, op: Opened) -> None:
        """Undo what :meth:`begin` did to the scheduler memory and the policy stream."""
        if op.saved is not None:
            op.saved[0].scheduler.restore(0, op.saved[1])
            self.rng.bit_generator.state = op.saved[2]

    def finish(self, op: Opened, dec: Decision) -> bytes:
        """Commit slot ``op.slot`` with its decision; returns the reply."""
        sc = self.sc
        times, m_dead, m_fb, m_missed = self._m
        obs = op.obs
        self.x_hat, self.P, self.u_prev, self.aoi, self.t = (
            obs.x_hat, obs.P, obs.u_prev, obs.aoi, op.t_new)
        # x̂ᵀQx̂ and Tr(QP) of the slot's prior (wncs.cost.cost_parts, unbatched)
        x0 = self.x_hat[0]
        state_cost = float(x0 @ sc.Q @ x0)
        est_cost = float(np.einsum("ij,ji->", sc.Q, self.P[0]))
        sensor_ch, actuator_ch = _split(dec.D, sc.M)
        self.D_prev, self.u_prev_tx, self.by_fallback = dec.D, dec.u, dec.by_fallback
        self.slot = s = op.slot
        est_ns, missed = op.est_ns, op.missed
        total_ns = time.perf_counter_ns() - op.t_recv
        met = total_ns <= self.slot_ms * 1e6
        body = _reply_json(
            s, sensor_ch, actuator_ch, dec.u,
            FALLBACK_POLICY if dec.by_fallback else self.config.policy, dec.by_fallback,
            state_cost, est_cost,
            (est_ns // 1000, dec.policy_ns // 1000, dec.matching_ns // 1000, total_ns // 1000),
            met, missed,
        )
        self.last_body, self.last_request, self.last_reply = op.raw, op.req, body
        times.record(est_ns, dec.policy_ns, dec.matching_ns, total_ns)
        if not met:
            m_dead.inc()
        if dec.by_fallback:
            m_fb.inc()
        if missed:
            m_missed.inc(missed)
        return body

    def _decide(self, obs: Observation) -> Decision:
        if isinstance(self.policy, GCAPolicy):
            try:
                D, u, p_ns, m_ns = self.policy.decide(obs)
                return Decision(D, u, p_ns, m_ns, False)
            except Exception as e:  # a failing graph must not stop the plant
                self.metrics.fallback_events.labels("failing").inc()
                if self._fail_logged % 1000 == 0:
                    log.warning("plant %s: model failed at slot t=%d (%s); answering with %s",
                                self.id, self.t, str(e).splitlines()[0][:200], FALLBACK_POLICY)
                self._fail_logged += 1
                return self._baseline(self.fallback, obs, True)
        if self.policy is None:
            return self._baseline(self.fallback, obs, True)
        return self._baseline(self.policy, obs, False)

    @staticmethod
    def _baseline(policy, obs, by_fallback) -> Decision:
        # Policy.act, split so that the scheduler (the matching) is timed apart
        t0 = time.perf_counter_ns()
        D = policy.scheduler.schedule(obs)
        t1 = time.perf_counter_ns()
        scheduled = D[:, policy.sc.M :].any(axis=2)
        u = np.where(scheduled, policy.controller.control(obs, scheduled), 0.0)
        t2 = time.perf_counter_ns()
        return Decision(D[0], u[0], t2 - t1, t1 - t0, by_fallback)

    # ------------------------------------------------------------------ inspection
    def state(self) -> dict:
        sched = {"aoi": self.aoi[0].tolist()}
        fallback = self.policy is None or self.by_fallback
        active = self.fallback if fallback else self.policy
        if active is not None:
            sched.update(active.scheduler.memory(0))
        return {
            "plant": self.id,
            "slot": self.slot,
            "t": self.t,
            "x_hat": self.x_hat[0].tolist(),
            "P": self.P[0].tolist(),
            "u_prev": self.u_prev[0].tolist(),
            "policy": FALLBACK_POLICY if fallback else self.config.policy,
            "fallback": fallback,
            "last_reply": None if self.last_reply is None else json.loads(self.last_reply),
            "scheduler": sched,
        }

    def summary(self) -> dict:
        sc = self.sc
        return {
            "plant": self.id, "scenario": sc.name, "scenario_hash": sc.content_hash(),
            "policy": self.config.policy, "fallback": self.policy is None,
            "fallback_reason": None if self.model is None else self.model.reason,
            "slot_ms": self.slot_ms, "K": sc.K, "M": sc.M, "N": sc.N, "L": sc.L,
        }

    # ------------------------------------------------------------------ persistence
    def snapshot(self) -> dict:
        """Everything needed to continue after a restart (JSON-able)."""
        return {
            "version": SNAPSHOT_VERSION,
            "plant": self.id,
            "config": self.config.model_dump(),
            "scenario_hash": self.sc.content_hash(),
            "state": {
                "slot": self.slot,
                "t": self.t,
                "x_hat": self.x_hat[0].tolist(),
                "P": self.P[0].tolist(),
                "u_prev": self.u_prev[0].tolist(),
                "aoi": self.aoi[0].tolist(),
                "channels": None if self.D_prev is None
                else np.where(self.D_prev.any(axis=1), self.D_prev.argmax(axis=1), -1).tolist(),
                "u_tx": self.u_prev_tx.tolist(),
                "by_fallback": self.by_fallback,
                "last_request": None if self.last_request is None
                else self.last_request.model_dump(),
                "last_reply": None if self.last_reply is None else self.last_reply.decode(),
                "rng": self.rng.bit_generator.state,
                "scheduler": {
                    "policy": None if self.policy is None else self.policy.scheduler.memory(0),
                    "fallback": None if self.fallback is None
                    else self.fallback.scheduler.memory(0),
                },
            },
        }

    def restore(self, snap: dict) -> None:
        """Continue from :meth:`snapshot` (same config and scenario)."""
        st = snap["state"]
        sc = self.sc
        self.slot = st["slot"]
        self.t = int(st["t"])
        self.x_hat = np.asarray(st["x_hat"], dtype=np.float64).reshape(1, sc.K)
        self.P = np.asarray(st["P"], dtype=np.float64).reshape(1, sc.K, sc.K)
        self.u_prev = np.asarray(st["u_prev"], dtype=np.float64).reshape(1, sc.N)
        self.aoi = np.asarray(st["aoi"], dtype=np.int64).reshape(1, sc.D)
        ch = st["channels"]
        self.D_prev = None if ch is None else from_channels(np.asarray(ch), sc.L)
        self.u_prev_tx = np.asarray(st["u_tx"], dtype=np.float64).reshape(sc.N)
        self.by_fallback = bool(st["by_fallback"])
        lr = st["last_request"]
        self.last_request = None if lr is None else StepRequest.model_validate(lr)
        self.last_reply = None if st["last_reply"] is None else st["last_reply"].encode()
        self.last_body = None
        self.rng.bit_generator.state = st["rng"]
        mem = st["scheduler"]
        if self.policy is not None and mem.get("policy"):
            self.policy.scheduler.restore(0, mem["policy"])
        if self.fallback is not None and mem.get("fallback"):
            self.fallback.scheduler.restore(0, mem["fallback"])


def step_batch(items) -> list:
    """Step several plants at once: one actor run for all the plants that share a model.

    ``items`` are ``(controller, request, raw body, t_recv)``; the result of each, in
    order, is ``(reply bytes, stepped)`` or the exception :meth:`PlantController.step`
    would have raised. Each plant's step is the one :meth:`PlantController.step` takes
    (the actor's rows do not depend on each other); a plant named twice is stepped
    again after the others, in order. Plants whose batched run fails decide one by
    one, where the usual fallback applies.
    """
    results: list = [None] * len(items)
    seen: set[int] = set()
    again: list[int] = []
    by_actor: dict[int, list] = {}
    alone: list = []
    for i, (ctl, req, raw, t_recv) in enumerate(items):
        if id(ctl) in seen:
            again.append(i)
            continue
        seen.add(id(ctl))
        try:
            op = ctl.begin(req, raw, t_recv)
        except Exception as e:
            results[i] = e
            continue
        if isinstance(op, bytes):
            results[i] = (op, False)
        elif isinstance(ctl.policy, GCAPolicy):
            by_actor.setdefault(id(ctl.policy.actor), []).append((i, ctl, op))
        else:
            alone.append((i, ctl, op))
    decided: list = []
    for members in by_actor.values():
        if len(members) == 1:
            alone.extend(members)
            continue
        actor = members[0][1].policy.actor
        obs = Observation(
            t=np.concatenate([op.obs.t for _, _, op in members]),
            x_hat=np.concatenate([op.obs.x_hat for _, _, op in members]),
            P=np.concatenate([op.obs.P for _, _, op in members]),
            u_prev=np.concatenate([op.obs.u_prev for _, _, op in members]),
            csi=np.concatenate([op.obs.csi for _, _, op in members]),
            aoi=np.concatenate([op.obs.aoi for _, _, op in members]),
        )
        t0 = time.perf_counter_ns()
        try:
            a_com, a_ctrl = actor.run(obs)
        except Exception:  # decide one by one: a failing plant falls back, the rest go on
            alone.extend(members)
            continue
        t1 = time.perf_counter_ns()
        kappa = knowledge(actor.knowledge, actor.sc, obs.csi)  # κ(G) of all at once
        # each plant's matching time carries its share of the batch's κ(G)
        p_ns, k_ns = t1 - t0, (time.perf_counter_ns() - t1) // len(members)
        for k, (i, ctl, op) in enumerate(members):
            try:
                D, u, m_ns = ctl.policy.match(a_com[k], a_ctrl[k], op.obs.csi[0], kappa[k])
                decided.append((i, ctl, op, Decision(D, u, p_ns, m_ns + k_ns, False)))
            except Exception as e:
                ctl.abandon(op)
                results[i] = e
    for i, ctl, op in alone:
        try:
            decided.append((i, ctl, op, ctl._decide(op.obs)))
        except Exception as e:
            ctl.abandon(op)
            results[i] = e
    for i, ctl, op, dec in decided:
        try:
            results[i] = (ctl.finish(op, dec), True)
        except Exception as e:
            results[i] = e
    for i in again:
        ctl, req, raw, t_recv = items[i]
        try:
            results[i] = ctl.step(req, raw, t_recv)
        except Exception as e:
            results[i] = e
    return results


class Plants:
    """The plants of one process, by id; builds controllers from a :class:`PlantConfig`."""

    def __init__(self, *, scenarios_dir: Path, models_dir: Path, model_default: str,
                 loss_rates_file: str, models: ModelStore, metrics: Metrics,
                 slot_ms: float | None = None):
        self.scenarios_dir = Path(scenarios_dir)
        self.models_dir = Path(models_dir)
        self.model_default = model_default
        self.loss_rates_path = self.models_dir / loss_rates_file
        self.models = models
        self.metrics = metrics
        self.slot_ms = slot_ms
        self._scenarios: dict[str, Scenario] = {}
        self.plants: dict[str, PlantController] = {}
        self.on_step = None  # callback(controller) after each stepped slot

    def __contains__(self, plant_id: str) -> bool:
        return plant_id in self.plants

    def get(self, plant_id: str) -> PlantController:
        try:
            return self.plants[plant_id]
        except KeyError:
            raise PlantNotFoundError(plant_id) from None

    def scenario(self, ref) -> Scenario:
        if isinstance(ref, dict):
            try:
                return from_dict(ref)
            except ScenarioError as e:
                raise BadInputError(("scenario", e.field), str(e)) from None
        if ref.endswith(".json"):
            # a client's path to a shipped file ("scenarios/L5-N5-M5.json"): only its
            # name is used, never the path
            ref = ref.replace("\\", "/").rsplit("/", 1)[-1][: -len(".json")]
        if not _NAME.match(ref):
            raise BadInputError("scenario",
                                f"'{ref}' is not a scenario name (letters, digits, -_.)")
        sc = self._scenarios.get(ref)
        if sc is None:
            path = self.scenarios_dir / f"{ref}.json"
            if not path.is_file():
                known = sorted(p.stem for p in self.scenarios_dir.glob("*.json"))
                raise BadInputError("scenario", f"no shipped scenario '{ref}' (known: "
                               f"{', '.join(known)}); or pass the scenario object inline")
            try:
                sc = load(path)
            except ScenarioError as e:
                raise BadInputError(("scenario", e.field), str(e)) from None
            self._scenarios[ref] = sc
        return sc

    def build(self, plant_id: str, config: PlantConfig, model_path: Path | None = None):
        sc = self.scenario(config.scenario)
        model = None
        policy = None
        if config.policy == "oracle":
            raise BadInputError("policy", "'oracle' is the no-contention floor, not a deployable "
                           "policy")
        if config.policy == "gca":
            if config.model is not None:
                if not _NAME.match(config.model):
                    raise BadInputError("model", "model must be a file name in the service's model "
                                   "directory (no path)")
                model_path = self.models_dir / config.model
            elif model_path is None:
                model_path = self.models_dir / self.model_default.format(scenario=sc.name)
            model = self.models.get(model_path, sc)
            if model.actor is not None:
                policy = GCAPolicy(model.actor)
        else:
            if config.model is not None:
                raise BadInputError("model", f"policy '{config.policy}' takes no model")
            try:
                policy = build_policy(config.policy, sc, read_loss_rates(self.loss_rates_path,
                                                                          sc))
            except PolicyError as e:
                raise BadInputError("policy", str(e)) from None
        slot_ms = config.slot_ms or self.slot_ms or sc.slot_ms
        return PlantController(plant_id, config, sc, policy=policy, model=model,
                               slot_ms=slot_ms, metrics=self.metrics)

    def put(self, plant_id: str, config: PlantConfig, model_path: Path | None = None):
        ctl = self.build(plant_id, config, model_path)
        self.plants[plant_id] = ctl
        return ctl

    def delete(self, plant_id: str) -> PlantController:
        """Remove a plant (its metrics go with it); returns the removed controller."""
        try:
            ctl = self.plants.pop(plant_id)
        except KeyError:
            raise PlantNotFoundError(plant_id) from None
        self.metrics.forget(plant_id)
        return ctl
