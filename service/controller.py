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

A step never wedges the plant: a stage that raises (the estimator, the scheduler's
memory, the policy, the matching, the reply) is counted in
``wncs_step_errors_total{plant,stage}``, logged once per run of failing slots, and
the slot is answered by the fallback on the best estimate left (predict only when
the update fails, the last prior when that fails too), or, when the fallback
raises as well, by nothing scheduled and no commands. Only bad input (422) and
slot conflicts (409) are refused, with the state unchanged.

No I/O here except logging and through the callbacks the caller passes.
"""

from __future__ import annotations

import functools
import json
import logging
import math
import re
import time
from concurrent.futures import Future
from dataclasses import dataclass
from pathlib import Path

import numpy as np

import wncs.kernels
from wncs import estimator
from wncs.cost import aoi_next
from wncs.matching import from_channels
from wncs.policies import LOSS_AWARE_SCHEDULERS, Observation, PolicyError
from wncs.scenario import Scenario, ScenarioError, from_dict, load
from wncs.slot import OnePlant, kappa

from .errors import BadInputError, PlantNotFoundError, SlotConflictError
from .metrics import Metrics
from .runtime import (
    SAFE_POLICY,
    Calibrator,
    GCAPolicy,
    ModelStatus,
    ModelStore,
    PlantRows,
    build_policy,
    fallback_name,
    fallback_policy,
    interim_policy,
    rates_scheduler,
    read_calibration,
)
from .schemas import PlantConfig, StepRequest

log = logging.getLogger("service.controller")

_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$")
SHIPPED_LOSS_RATES = Path(__file__).resolve().parents[1] / "models" / "loss_rates.json"
SNAPSHOT_VERSION = 1
GAP_HELD = 50  # lost slots propagated after the estimator's bound took hold
GAP_MAX = 10_000  # lost slots of one gap propagated at most (a stable plant is stationary)
AOI_MAX = 2**62  # AoI stops counting here (int64)
BATCH_MAX_WAIT_NS = 5_000_000  # the longest a step waits for its batch (slot.batch_window)
RUN_ENDS_AFTER = 100  # slots without a stage failing that end its run of failures (logging)


def _num(x: float) -> str:
    # repr reads back exactly (what json.dumps writes); non-finite as json.dumps does
    return float.__repr__(x) if math.isfinite(x) else json.dumps(x)


def _split(D, M: int):
    """wncs.matching.split with fewer numpy round trips (it is on the slot path)."""
    chans = [c if h else None
             for c, h in zip(D.argmax(axis=1).tolist(), D.any(axis=1).tolist(), strict=True)]
    return chans[:M], chans[M:]


def _costs(x_hat, P, Q) -> tuple[float, float]:
    """x̂ᵀQx̂ and Tr(QP) (wncs.cost.cost_parts, unbatched)."""
    return float(x_hat @ Q @ x_hat), float(np.einsum("ij,ji->", Q, P))


@functools.lru_cache(maxsize=64)
def _quoted(name: str) -> str:
    return json.dumps(name)


def _chans(ch) -> str:
    return ",".join("null" if c is None else str(c) for c in ch)


def _reply_json(slot, sensor_ch, actuator_ch, u, policy, fallback, state_cost, est_cost,
                timing, met, missed, diverged=False) -> bytes:
    """The reply of SPEC §5 as compact JSON, written by hand: json.dumps costs more
    than the estimator here. Equal to ``json.dumps(reply, separators=(",", ":"))``."""
    ul = u.tolist()
    cmds = ",".join(f'{{"actuator":{n},"u":{_num(ul[n])}}}'
                    for n, c in enumerate(actuator_ch) if c is not None)
    return (
        f'{{"slot":{slot},"sensor_channels":[{_chans(sensor_ch)}],'
        f'"actuator_channels":[{_chans(actuator_ch)}],"commands":[{cmds}],'
        f'"policy":{_quoted(policy)},"fallback":{"true" if fallback else "false"},'
        f'"diverged":{"true" if diverged else "false"},'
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
    by: object | None  # the policy that decided; None: the last-resort decision
    name: str  # its name, as the reply says
    fallback: bool  # not the plant's own policy


@dataclass
class Opened:
    """A step between :meth:`PlantController.begin` and its decision: slot s−1 closed on
    copies, the state s(s) of slot s formed, nothing of the plant changed yet."""

    slot: int
    raw: bytes | None
    req: StepRequest
    t_recv: int
    est_ns: int
    missed: int
    t_new: int
    saved: tuple | None  # scheduler memory and policy stream before begin, when randomised
    x_hat: np.ndarray  # (K,) x̂(s)
    P: np.ndarray  # (K, K) P(s)
    R: np.ndarray  # (K, K) its factor, P = R Rᵀ
    u_rx: np.ndarray  # (N,) u_rx(s−1)
    aoi: np.ndarray  # (M+N,) int64
    G: np.ndarray  # (M+N, L) the CSI of slot s
    state_cost: float  # x̂ᵀQx̂ and Tr(QP) of the slot's prior
    est_cost: float
    errors: list | None = None  # the stages that raised in this step
    diverged: bool = False  # the estimator saturated in this step

    def observation(self) -> Observation:
        """s(s) as the batched policies take it (B = 1; views, no copies)."""
        return Observation(t=np.array([self.t_new]), x_hat=self.x_hat[None], P=self.P[None],
                           u_prev=self.u_rx[None], csi=self.G[None], aoi=self.aoi[None])


class PlantController:
    """One plant: its scenario, policy, estimator state and slot bookkeeping.

    Who answers a slot, in order: the plant's ``policy`` (``stand_in``, its design for
    no losses, while its loss rates are estimated); the ``fallback`` when that one is
    missing or raises, or when closing the last slot raised; the last-resort decision
    (nothing scheduled, no commands) when the fallback raises too. ``pending`` is the
    background job whose result, ``(policy, fallback, error)`` designed with the
    estimated loss rates, replaces the stand-ins after the slot in which it is done
    (a policy whose design failed leaves its stand-in, and ``error``, in place).
    """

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
        fallback=None,
        stand_in=None,
        pending: Future | None = None,
        loss_rates: str | None = None,
        kernels: wncs.kernels.Compiled | None = None,
    ):
        self.id = plant_id
        self.config = config
        self.sc = scenario
        self.policy = policy  # None: gca without a usable model, or stand_in answers
        self.model = model
        self.fallback = fallback if fallback is not None else fallback_policy(scenario)
        self.stand_in = stand_in
        self.pending = pending
        self.loss_rates = loss_rates  # stored | estimating | estimated | failed: … | None
        self.slot_ms = slot_ms
        self.metrics = metrics
        self._m = metrics.plant(plant_id)
        self._x0, self._P0 = self._prior(config)
        # the compiled slot kernels (Plants warmed them at start), else the numpy references
        self.kernels = kernels
        # the square-root mKF: the plant carries R (P = R Rᵀ), P is derived from it
        self.filter = estimator.LoopFilter(scenario.A, scenario.B, scenario.C, scenario.V,
                                           scenario.W, kernels=self.kernels)
        self._R0 = self.filter.factor(self._P0)
        self._Q = np.ascontiguousarray(scenario.Q, dtype=np.float64)
        self._one: dict[int, tuple] = {}  # id(policy) → (policy, its OnePlant)
        self._failing: dict[str, list] = {}  # stage → [failed slots, clean slots since]
        self._zero_u = np.zeros(scenario.N)
        self._safe_D = np.zeros((scenario.D, scenario.L), dtype=bool)
        self._stage = "policy"
        self.reset()
        self._set_active()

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
        self.x_hat = self._x0.copy()  # (K,) x̂(slot)
        self.R = self._R0.copy()  # (K, K) P = R Rᵀ
        self.P = self._P0.copy()  # (K, K) P(slot), as given (R Rᵀ may differ by rounding)
        self.costs = _costs(self.x_hat, self.P, self._Q)  # x̂ᵀQx̂, Tr(QP) of that prior
        self.diverged = False
        self.u_prev = np.zeros(sc.N)  # u_rx(slot − 1)
        self.aoi = np.zeros(sc.D, dtype=np.int64)
        self.D_prev: np.ndarray | None = None
        self._sent: list | None = None  # D_prev.any(axis=1) as bools, for the checks
        self.u_prev_tx = np.zeros(sc.N)
        self.by_fallback = False
        self.decider = None  # the policy that decided the last slot (its scheduler observes)
        self.last_policy: str | None = None
        self.last_body: bytes | None = None
        self.last_request: StepRequest | None = None
        self.last_reply: bytes | None = None
        self.rng = np.random.default_rng(self.config.seed)
        for p in (self.policy, self.stand_in, self.fallback):
            if p is not None:
                p.reset([self.rng])

    @property
    def policy_name(self) -> str:
        return self.config.policy

    @property
    def answering(self) -> str:
        """The policy that answers the next slot when nothing fails."""
        if self.policy is not None:
            return self.config.policy
        if self.stand_in is not None:
            return self.stand_in.name
        return self.fallback.name

    def _set_active(self) -> None:
        self.metrics.fallback_active.labels(self.id).set(0.0 if self.policy is not None
                                                         else 1.0)
        for p in (self.policy, self.stand_in, self.fallback):  # made now, not in a slot
            if p is not None and not isinstance(p, GCAPolicy):
                self.one_plant(p)

    # ------------------------------------------------------------------ failures
    def _failed(self, errors: list | None, stage: str, e: BaseException) -> list:
        """Count a stage that raised (once a slot); log the first slot of a run of them."""
        errors = [] if errors is None else errors
        if stage in errors:
            return errors
        errors.append(stage)
        self.metrics.step_errors.labels(self.id, stage).inc()
        if stage not in self._failing:
            self._failing[stage] = [0, 0]
            log.warning("plant %s: %s raised after slot t=%d (%s: %s); answered by %s, "
                        "not logged again until %d slots step without it", self.id, stage,
                        self.t, type(e).__name__,
                        str(e).splitlines()[0][:200] if str(e) else "",
                        self.fallback.name if stage != "fallback" else SAFE_POLICY,
                        RUN_ENDS_AFTER)
        return errors

    def _settle(self, errors: list | None) -> None:
        """After a committed slot: runs of failures that go on, and those that ended (a run
        ends after RUN_ENDS_AFTER slots without the stage failing, so that a stage that
        fails every few slots is one run, not a log line each time)."""
        errors = errors or ()
        for stage, run in list(self._failing.items()):
            if stage in errors:
                run[0] += 1
                run[1] = 0
                continue
            run[1] += 1
            if run[1] >= RUN_ENDS_AFTER:
                del self._failing[stage]
                log.warning("plant %s: %s has stepped %d slots without failing (t=%d); "
                            "it failed in %d slot(s) of the run", self.id, stage, run[1],
                            self.t, run[0])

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
        if not G.min() > 0:  # NaN fails too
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
        sent = self._sent  # the devices scheduled in slot s−1 (bools)
        M, N = sc.M, sc.N
        y = [0.0] * M
        received = [False] * M
        for i, meas in enumerate(req.measurements):
            m = meas.sensor
            if not 0 <= m < M:
                raise BadInputError(("measurements", i, "sensor"),
                               f"sensor {m} out of range 0..{M - 1}")
            if received[m]:
                raise BadInputError(("measurements", i, "sensor"), f"duplicate sensor {m}")
            if not sent[m]:
                raise BadInputError(("measurements", i, "sensor"),
                               f"sensor {m} was not scheduled in slot {self.slot}")
            received[m] = True
            y[m] = meas.value
        acked = [False] * N
        for i, n in enumerate(req.acks):
            if not 0 <= n < N:
                raise BadInputError(("acks", i), f"actuator {n} out of range 0..{N - 1}")
            if acked[n]:
                raise BadInputError(("acks", i), f"duplicate actuator {n}")
            if not sent[M + n]:
                raise BadInputError(("acks", i),
                               f"actuator {n} was not scheduled in slot {self.slot}")
            acked[n] = True
        y = np.array(y)
        received = np.array(received)
        acked = np.array(acked)
        return G, y, received, acked

    # ------------------------------------------------------------------ the step
    def step(self, req: StepRequest, raw: bytes | None = None, t_recv: int | None = None):
        """Answer slot ``req.slot``; returns (reply bytes, stepped: bool).

        Whatever raises inside the step (estimator, scheduler memory, policy, matching,
        reply) is answered by the fallback and counted; the plant is not left behind.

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
        return self.finish(op, self.decide(op)), True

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
        errors = None
        # nothing is committed until finish: a step that is not finished leaves the
        # plant as it was (abandon undoes the scheduler memory and policy stream)
        x_hat, P, R, u_rx, aoi, t_new = self.x_hat, self.P, self.R, self.u_prev, self.aoi, self.t
        diverged = self.diverged
        state_cost, est_cost = self.costs
        saved = None
        if self.slot is not None:
            lost = s - self.slot  # ≥ 1 slots from the last decision to this one
            if received is None:  # a gap: the outcome of slot `self.slot` never came
                received = np.zeros(sc.M, dtype=bool)
                acked = np.zeros(sc.N, dtype=bool)
                y = np.zeros(sc.M)
            u_rx = np.where(acked, self.u_prev_tx, 0.0)
            P = None  # formed below unless the slot's kernel formed it
            try:
                if lost == 1:  # the next slot's prior with its P and costs, in one call
                    x_hat, R, P, state_cost, est_cost, diverged = self.filter.step_prior(
                        self.x_hat, self.R, y, received, u_rx, self._Q)
                else:
                    x_hat, R, diverged = self.filter.step(self.x_hat, self.R, y, received,
                                                          u_rx)
            except Exception as e:  # the best estimate left: predict only, else the prior
                errors = self._failed(errors, "estimator", e)
                P = None
                try:
                    x_hat, R, diverged = self.filter.predict(self.x_hat, self.R, u_rx)
                except Exception:
                    x_hat, R = self.x_hat, self.R
            delivered = np.concatenate([received, acked])
            decider = self.decider
            if decider is not None:
                if decider.scheduler.randomised:
                    saved = (decider, decider.scheduler.memory(0), self.rng.bit_generator.state)
                try:
                    decider.observe(self.D_prev[None], delivered[None])
                except Exception as e:
                    errors = self._failed(errors, "observe", e)
            aoi = aoi_next(self.aoi, delivered)
            if lost > 1:
                missed = lost - 1
                zero = self._zero_u
                try:
                    held = 0
                    # a gap of 2⁶² slots must return: at most GAP_MAX lost slots are
                    # propagated, and none once the bound has held for GAP_HELD (a
                    # saturated estimate carries no information); the rest are counted
                    for _ in range(min(missed, GAP_MAX)):
                        x_hat, R, d = self.filter.predict(x_hat, R, zero)
                        diverged |= d
                        held = held + 1 if d else 0
                        if held >= GAP_HELD:
                            break
                except Exception as e:  # the last prior the loop reached
                    errors = self._failed(errors, "estimator", e)
                aoi = np.minimum(aoi + missed, AOI_MAX)
                u_rx = zero
            t_new = self.t + lost
            if P is None:
                try:
                    P, state_cost, est_cost = self.filter.prior(x_hat, R, self._Q)
                except Exception as e:
                    errors = self._failed(errors, "estimator", e)
                    state_cost = math.nan  # the last prior, below
        # x̂ᵀQx̂ and Tr(QP) of the slot's prior: finite exactly when every entry of x̂ and
        # P is (and the sums do not overflow)
        if not (math.isfinite(state_cost) and math.isfinite(est_cost)):
            errors = self._failed(errors, "estimator",
                                  FloatingPointError("estimate is not finite"))
            # the last prior (finite: it passed this check)
            x_hat, P, R, diverged = self.x_hat, self.P, self.R, self.diverged
            state_cost, est_cost = self.costs
        t1 = time.perf_counter_ns()
        return Opened(s, raw, req, t_recv, t1 - t0, missed, t_new, saved, x_hat, P, R, u_rx,
                      aoi, G, state_cost, est_cost, errors, diverged)

    def abandon(self, op: Opened) -> None:
        """Undo what :meth:`begin` did to the scheduler memory and the policy stream."""
        if op.saved is not None:
            op.saved[0].scheduler.restore(0, op.saved[1])
            self.rng.bit_generator.state = op.saved[2]

    def finish(self, op: Opened, dec: Decision) -> bytes:
        """Commit slot ``op.slot`` with its decision; returns the reply."""
        times, m_dead, m_fb, m_missed = self._m
        est_ns, missed = op.est_ns, op.missed
        total_ns = time.perf_counter_ns() - op.t_recv
        met = total_ns <= self.slot_ms * 1e6
        try:
            body = self._reply(op, dec, total_ns, met)
        except Exception as e:  # the fallback's decision, else the last resort
            op.errors = self._failed(op.errors, "reply", e)
            dec = self.fallback_decision(op) if dec.by is not self.fallback else self._safe()
            try:
                body = self._reply(op, dec, total_ns, met)
            except Exception as e2:
                op.errors = self._failed(op.errors, "fallback", e2)
                dec = self._safe()
                body = self._reply(op, dec, total_ns, met)
        self.x_hat, self.P, self.R, self.u_prev, self.aoi, self.t = (
            op.x_hat, op.P, op.R, op.u_rx, op.aoi, op.t_new)
        self.costs = (op.state_cost, op.est_cost)
        if op.diverged != self.diverged:
            self.diverged = op.diverged
            self.metrics.diverged.labels(self.id).set(1.0 if op.diverged else 0.0)
        self.D_prev, self.u_prev_tx, self.decider = dec.D, dec.u, dec.by
        self._sent = dec.D.any(axis=1).tolist()
        self.by_fallback, self.last_policy = dec.fallback, dec.name
        self.slot = op.slot
        self.last_body, self.last_request, self.last_reply = op.raw, op.req, body
        times.record(est_ns, dec.policy_ns, dec.matching_ns, total_ns)
        if not met:
            m_dead.inc()
        if dec.fallback:
            m_fb.inc()
        if missed:
            m_missed.inc(missed)
        if op.errors or self._failing:
            self._settle(op.errors)
        if self.pending is not None and self.pending.done():
            self._adopt()
        return body

    def wait_ready(self, timeout: float | None = None) -> bool:
        """Wait for the background loss rates (if any) and switch to what they design now;
        False when they are still not ready after ``timeout`` seconds."""
        if self.pending is None:
            return True
        try:
            self.pending.exception(timeout)
        except TimeoutError:
            return False
        self._adopt()
        return True

    def _reply(self, op: Opened, dec: Decision, total_ns: int, met: bool) -> bytes:
        sensor_ch, actuator_ch = _split(dec.D, self.sc.M)
        return _reply_json(
            op.slot, sensor_ch, actuator_ch, dec.u, dec.name, dec.fallback,
            op.state_cost, op.est_cost,
            (op.est_ns // 1000, dec.policy_ns // 1000, dec.matching_ns // 1000,
             total_ns // 1000),
            met, op.missed, op.diverged,
        )

    # ------------------------------------------------------------------ the decision
    def decide(self, op: Opened) -> Decision:
        """The decision of slot ``op.slot``; never raises (see the class docstring)."""
        first = self.policy if self.policy is not None else self.stand_in
        if first is not None and op.errors is None:
            try:
                return self._run(first, op)
            except Exception as e:  # a failing graph or policy must not stop the plant
                self._failing_policy(op, first, self._stage, e)
        return self.fallback_decision(op)

    def decide_actor(self, op: Opened, a_com, a_ctrl, policy_ns: int, kappa=None,
                     kappa_ns: int = 0) -> Decision:
        """The decision of slot ``op.slot`` from the actor's output for this plant, run
        elsewhere (several plants in one run: :func:`step_batch`): a_com (M+N, L),
        a_ctrl (N,), κ(G) when computed with the others'. Never raises: what fails is
        answered by the fallback, as in :meth:`decide`."""
        pol = self.policy
        stage = "matching"
        try:
            D, u, m_ns = pol.match(a_com, a_ctrl, op.G, kappa)
            if not math.isfinite(sum(u.tolist())):
                stage = "policy"
                raise FloatingPointError("gca: commands are not finite")
            return Decision(D, u, policy_ns, m_ns + kappa_ns, pol, pol.name, False)
        except Exception as e:
            self._failing_policy(op, pol, stage, e)
            return self.fallback_decision(op)

    def _failing_policy(self, op: Opened, policy, stage: str, e: BaseException) -> None:
        if policy is self.policy and isinstance(policy, GCAPolicy):
            self.metrics.fallback_events.labels("failing").inc()
        op.errors = self._failed(op.errors, stage, e)

    def fallback_decision(self, op: Opened) -> Decision:
        """The fallback's decision of slot ``op.slot``, else the last resort."""
        try:
            return self._run(self.fallback, op)
        except Exception as e:
            op.errors = self._failed(op.errors, "fallback", e)
            return self._safe()

    def _safe(self) -> Decision:
        """The last resort: nothing scheduled, no commands."""
        return Decision(self._safe_D, self._zero_u, 0, 0, None, SAFE_POLICY, True)

    def one_plant(self, policy) -> OnePlant:
        """The one-plant decider of ``policy`` (a scheduler and controller of wncs)."""
        entry = self._one.get(id(policy))
        if entry is None or entry[0] is not policy:
            entry = self._one[id(policy)] = (policy, OnePlant(policy, self.kernels))
        return entry[1]

    def _run(self, policy, op: Opened) -> Decision:
        """One policy's decision, with the stage that raised left in ``self._stage``."""
        fallback = policy is not self.policy
        if isinstance(policy, GCAPolicy):
            self._stage = "policy"
            actor = policy.actor
            t0 = time.perf_counter_ns()
            a_com, a_ctrl = actor.run(op.observation())
            t1 = time.perf_counter_ns()
            self._stage = "matching"
            # κ(G) here unless the policy's matching computes it in the same call
            kap = None if policy.fused else kappa(actor.knowledge, self.sc, op.G, self.kernels)
            t2 = time.perf_counter_ns()
            D, u, m_ns = policy.match(a_com[0], a_ctrl[0], op.G, kap)
            if not math.isfinite(sum(u.tolist())):  # the actor checks its outputs; so do we
                self._stage = "policy"
                raise FloatingPointError("gca: commands are not finite")
            return Decision(D, u, t1 - t0, m_ns + (t2 - t1), policy, policy.name, fallback)
        # Policy.act for one plant, split so that the scheduler (the matching) is timed apart
        one = self.one_plant(policy)
        self._stage = "matching"
        t0 = time.perf_counter_ns()
        D = one.schedule(op.t_new, op.x_hat, op.P, op.u_rx, op.G, op.aoi)
        t1 = time.perf_counter_ns()
        self._stage = "policy"
        u = one.control(op.x_hat, D)
        if not math.isfinite(sum(u.tolist())):
            raise FloatingPointError(f"{policy.name}: commands are not finite")
        t2 = time.perf_counter_ns()
        return Decision(D, u, t2 - t1, t1 - t0, policy, policy.name, fallback)

    def _adopt(self) -> None:
        """The loss rates are ready: the designed policy and fallback replace the stand-ins,
        with their scheduler memory."""
        fut, self.pending = self.pending, None
        try:
            policy, fallback, error = fut.result()
        except Exception as e:
            policy, fallback, error = None, None, e
        if error is not None:
            self.loss_rates = f"failed: {(str(error).splitlines() or [repr(error)])[0][:200]}"
            log.warning("plant %s: loss rates or design failed (%s); %s answers on", self.id,
                        self.loss_rates, self.answering if policy is None else policy.name)
        for new, old in ((policy, self.stand_in), (fallback, self.fallback)):
            if new is not None and old is not None:
                new.reset([self.rng])
                new.scheduler.restore(0, old.scheduler.memory(0))
        if policy is not None:
            if self.decider is self.stand_in:
                self.decider = policy
            self.policy, self.stand_in = policy, None
        if fallback is not None:
            if self.decider is self.fallback:
                self.decider = fallback
            self.fallback = fallback
        if error is None:
            self.loss_rates = "estimated"
            log.info("plant %s: loss rates ready; %s answers (fallback %s)", self.id,
                     self.answering, self.fallback.name)
        self._set_active()

    # ------------------------------------------------------------------ inspection
    def state(self) -> dict:
        sched = {"aoi": self.aoi.tolist()}
        if self.slot is None:
            active, name = self.policy or self.stand_in or self.fallback, self.answering
        else:
            active, name = self.decider, self.last_policy
        if active is not None:
            sched.update(active.scheduler.memory(0))
        return {
            "plant": self.id,
            "slot": self.slot,
            "t": self.t,
            "x_hat": self.x_hat.tolist(),
            "P": self.P.tolist(),
            "u_prev": self.u_prev.tolist(),
            "diverged": self.diverged,
            "policy": name,
            "fallback": name != self.config.policy,
            "last_reply": None if self.last_reply is None else json.loads(self.last_reply),
            "scheduler": sched,
        }

    def summary(self) -> dict:
        """The plant as configured, and who answers now (``answering``; ``fallback`` when
        that is not its own policy, ``fallback_reason`` why)."""
        sc = self.sc
        reason = None if self.model is None else self.model.reason
        if reason is None and self.policy is None:
            reason = "loss rates not ready"
        return {
            "plant": self.id, "scenario": sc.name, "scenario_hash": sc.content_hash(),
            "policy": self.config.policy, "fallback": self.policy is None,
            "fallback_reason": reason, "answering": self.answering,
            "fallback_policy": self.fallback.name, "loss_rates": self.loss_rates,
            "slot_ms": self.slot_ms, "K": sc.K, "M": sc.M, "N": sc.N, "L": sc.L,
        }

    # ------------------------------------------------------------------ persistence
    def snapshot(self) -> dict:
        """Everything needed to continue after a restart (JSON-able)."""
        own = self.policy or self.stand_in
        return {
            "version": SNAPSHOT_VERSION,
            "plant": self.id,
            "config": self.config.model_dump(),
            "scenario_hash": self.sc.content_hash(),
            "state": {
                "slot": self.slot,
                "t": self.t,
                "x_hat": self.x_hat.tolist(),
                "P": self.P.tolist(),
                "R": self.R.tolist(),
                "diverged": self.diverged,
                "u_prev": self.u_prev.tolist(),
                "aoi": self.aoi.tolist(),
                "channels": None if self.D_prev is None
                else np.where(self.D_prev.any(axis=1), self.D_prev.argmax(axis=1), -1).tolist(),
                "u_tx": self.u_prev_tx.tolist(),
                "by_fallback": self.by_fallback,
                "decider": "none" if self.decider is None else
                ("fallback" if self.decider is self.fallback else "policy"),
                "last_request": None if self.last_request is None
                else self.last_request.model_dump(),
                "last_reply": None if self.last_reply is None else self.last_reply.decode(),
                "rng": self.rng.bit_generator.state,
                "scheduler": {
                    "policy": None if own is None else own.scheduler.memory(0),
                    "fallback": self.fallback.scheduler.memory(0),
                },
            },
        }

    def restore(self, snap: dict) -> None:
        """Continue from :meth:`snapshot` (same config and scenario)."""
        st = snap["state"]
        sc = self.sc
        self.slot = st["slot"]
        self.t = int(st["t"])
        self.x_hat = np.asarray(st["x_hat"], dtype=np.float64).reshape(sc.K)
        self.P = np.asarray(st["P"], dtype=np.float64).reshape(sc.K, sc.K)
        self.costs = _costs(self.x_hat, self.P, self._Q)
        # the factor the filter carried; a file written before it was kept: from P
        R = st.get("R")
        self.R = (self.filter.factor(self.P) if R is None
                  else np.asarray(R, dtype=np.float64).reshape(sc.K, sc.K))
        self.diverged = bool(st.get("diverged", False))
        self.metrics.diverged.labels(self.id).set(1.0 if self.diverged else 0.0)
        self.u_prev = np.asarray(st["u_prev"], dtype=np.float64).reshape(sc.N)
        self.aoi = np.asarray(st["aoi"], dtype=np.int64).reshape(sc.D)
        ch = st["channels"]
        self.D_prev = None if ch is None else from_channels(np.asarray(ch), sc.L)
        self._sent = None if ch is None else self.D_prev.any(axis=1).tolist()
        self.u_prev_tx = np.asarray(st["u_tx"], dtype=np.float64).reshape(sc.N)
        self.by_fallback = bool(st["by_fallback"])
        lr = st["last_request"]
        self.last_request = None if lr is None else StepRequest.model_validate(lr)
        self.last_reply = None if st["last_reply"] is None else st["last_reply"].encode()
        self.last_body = None
        self.last_policy = (None if self.last_reply is None
                            else json.loads(self.last_reply).get("policy"))
        self.rng.bit_generator.state = st["rng"]
        own = self.policy or self.stand_in
        decider = st.get("decider", "fallback" if self.by_fallback else "policy")
        self.decider = None if self.slot is None or decider == "none" else (
            self.fallback if decider == "fallback" or own is None else own)
        mem = st["scheduler"]
        if own is not None and mem.get("policy"):
            own.scheduler.restore(0, mem["policy"])
        if mem.get("fallback"):
            self.fallback.scheduler.restore(0, mem["fallback"])


def step_batch(items) -> list:
    """Step several plants at once: one actor run for all the plants that share a model.

    ``items`` are ``(controller, request, raw body, t_recv)``; the result of each, in
    order, is ``(reply bytes, stepped)`` or the exception :meth:`PlantController.step`
    would have raised (a 409 or 422). Each plant's step is the one
    :meth:`PlantController.step` takes (the actor's rows do not depend on each other),
    failures included: a stage that raises is answered by that plant's fallback. A
    plant named twice is stepped again after the others, in order. Plants whose
    batched run fails decide one by one, where the usual fallback applies.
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
        elif isinstance(ctl.policy, GCAPolicy) and op.errors is None:
            by_actor.setdefault(id(ctl.policy.actor), []).append((i, ctl, op))
        else:
            alone.append((i, ctl, op))
    decided: list = []
    for members in by_actor.values():
        if len(members) == 1:
            alone.extend(members)
            continue
        ctl0 = members[0][1]
        actor = ctl0.policy.actor
        ops = [op for _, _, op in members]
        # each plant's row goes straight into the actor's bound buffers (no stacked copy)
        rows = PlantRows((op.x_hat, op.P, op.u_rx, op.G, op.aoi) for op in ops)
        t0 = time.perf_counter_ns()
        try:
            a_com, a_ctrl = actor.run(rows)
            t1 = time.perf_counter_ns()
            # κ(G) of each plant as one plant's step takes it (the same kernel); with
            # κ = success it is part of each plant's matching call
            kap = ([None] * len(ops) if ctl0.policy.fused else
                   [kappa(actor.knowledge, actor.sc, op.G, ctl0.kernels) for op in ops])
        except Exception:  # decide one by one: a failing plant falls back, the rest go on
            alone.extend(members)
            continue
        # each plant's matching time carries its share of the batch's κ(G)
        p_ns, k_ns = t1 - t0, (time.perf_counter_ns() - t1) // len(members)
        for k, (i, ctl, op) in enumerate(members):
            decided.append((i, ctl, op, ctl.decide_actor(op, a_com[k], a_ctrl[k], p_ns,
                                                         kap[k], k_ns)))
    for i, ctl, op in alone:
        decided.append((i, ctl, op, ctl.decide(op)))
    for i, ctl, op, dec in decided:
        try:
            results[i] = (ctl.finish(op, dec), True)
        except Exception as e:  # finish answers every stage's failure; this is a bug
            ctl.abandon(op)
            results[i] = e
    for i in again:
        ctl, req, raw, t_recv = items[i]
        try:
            results[i] = ctl.step(req, raw, t_recv)
        except Exception as e:
            results[i] = e
    return results


def _warm_request(ctl: PlantController, slot: int, reply: dict | None, rng):
    """A plausible step request of slot ``slot`` after ``reply`` (warm-up only)."""
    from .schemas import MeasurementBody, StepBody

    sc = ctl.sc
    csi = (10.0 ** rng.uniform(-9, -1, size=(sc.D, sc.L))).tolist()
    if reply is None:
        return StepBody(slot, csi)
    meas = [MeasurementBody(m, float(rng.standard_normal()))
            for m, c in enumerate(reply["sensor_channels"]) if c is not None]
    acks = [n for n, c in enumerate(reply["actuator_channels"]) if c is not None]
    return StepBody(slot, csi, meas[1:], acks[:-1])


def warm_kernels(mode: str = "numba", cache=None) -> dict:
    """Compile (or load from their cache) the slot kernels of :mod:`wncs.kernels`, once a
    process, before the first plant is built: nothing is compiled on a slot path.

    ``mode`` ``numpy`` (``Settings.kernels``, ``WNCS_KERNELS``) runs the numpy references
    instead; ``cache`` (``Settings.kernel_cache``, ``WNCS_KERNEL_CACHE``) names the cache
    directory (default :data:`wncs.kernels.DEFAULT_CACHE`, beside the package: the image
    fills it at build time). A cache that is missing, stale or read-only never fails the
    start: the kernels are compiled in memory. Returns :func:`wncs.kernels.status`."""
    first = not wncs.kernels.warmed()
    cache = str(cache) if cache else wncs.kernels.DEFAULT_CACHE
    t0 = time.perf_counter()
    wncs.kernels.warm(cache, enabled=mode != "numpy")
    st = wncs.kernels.status()
    if first:
        if st["kernels"] == "numba":
            log.info("slot kernels: numba, %s in %.1f s%s", "loaded from the cache"
                     if st["source"] == "cache" else "compiled", time.perf_counter() - t0,
                     f" ({st['reason']})" if st["reason"] else "")
        else:
            log.warning("slot kernels: the numpy references (%s)", st["reason"])
    return st


class Plants:
    """The plants of one process, by id; builds controllers from a :class:`PlantConfig`.

    Building it warms the slot kernels (:func:`warm_kernels`)."""

    def __init__(self, *, scenarios_dir: Path, models_dir: Path, model_default: str,
                 loss_rates_file: str, models: ModelStore, metrics: Metrics,
                 slot_ms: float | None = None, calibrator: Calibrator | None = None,
                 kernels: str = "numba", kernel_cache=None):
        warm_kernels(kernels, kernel_cache)
        self.kernels = wncs.kernels.compiled()  # None: the numpy references (and for a test)
        self.scenarios_dir = Path(scenarios_dir)
        self.models_dir = Path(models_dir)
        self.model_default = model_default
        self.loss_rates_path = self.models_dir / loss_rates_file
        # then the shipped file: its entries are the shipped scenarios' (matched by content
        # hash), wherever the operator's models live
        self.loss_rates_paths = list(dict.fromkeys([self.loss_rates_path, SHIPPED_LOSS_RATES]))
        self.models = models
        self.metrics = metrics
        self.slot_ms = slot_ms
        self.calibrator = calibrator or Calibrator(
            on_done=lambda result, _s: metrics.loss_rate_estimates.labels(result).inc())
        self._scenarios: dict[str, Scenario] = {}
        # fallbacks by (scenario hash, name, designed): their schedulers keep no memory and
        # draw nothing, so the plants of a scenario share one
        self._fallbacks: dict[tuple, object] = {}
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
        """A controller for ``config``; raises BadInputError (→ 422) for a config that
        cannot run. Loss rates that are neither stored nor estimated yet are estimated in
        the background; until then the stand-ins answer (:class:`PlantController`)."""
        sc = self.scenario(config.scenario)
        model = None
        policy = stand_in = None
        if config.policy == "oracle":
            raise BadInputError("policy", "'oracle' is the no-contention floor, not a deployable "
                           "policy")
        entry = next((e for e in map(functools.partial(read_calibration, scenario=sc),
                                     self.loss_rates_paths) if e is not None), None)
        stored = entry.get("rates") if entry is not None else None
        stored = stored if isinstance(stored, dict) else {}
        rates = {**self.calibrator.known(sc), **stored}
        need: set[str] = set()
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
                policy = GCAPolicy(model.actor, self.kernels)
        else:
            if config.model is not None:
                raise BadInputError("model", f"policy '{config.policy}' takes no model")
            own = rates_scheduler(config.policy)
            try:
                if own is None or own in rates or own not in LOSS_AWARE_SCHEDULERS:
                    policy = build_policy(config.policy, sc, rates)
                else:
                    stand_in = interim_policy(config.policy, sc)
                    need.add(own)
            except PolicyError as e:
                raise BadInputError("policy", str(e)) from None
        fb_name = fallback_name(entry)
        fb_rates = rates_scheduler(fb_name)
        fallback = self._fallback(sc, fb_name, rates, fb_rates in rates)
        if fb_rates not in rates:
            need.add(fb_rates)
        pending = None
        if need:
            pending = self.calibrator.submit(
                functools.partial(self._designed, sc, config.policy, stand_in is not None,
                                  fb_name, rates, sorted(need)), scenario=sc.content_hash())
            status = "estimating"
            if pending.done() and pending.exception() is not None:  # the queue is full
                status = f"failed: {pending.exception()}"
        elif stored and all(s in stored for s in (rates_scheduler(config.policy), fb_rates)
                            if s is not None):
            status = "stored"
        else:
            status = "estimated"
        slot_ms = config.slot_ms or self.slot_ms or sc.slot_ms
        return PlantController(plant_id, config, sc, policy=policy, model=model,
                               slot_ms=slot_ms, metrics=self.metrics, fallback=fallback,
                               stand_in=stand_in, pending=pending, loss_rates=status,
                               kernels=self.kernels)

    def _fallback(self, sc: Scenario, name: str, rates: dict, designed: bool):
        key = (sc.content_hash(), name, designed)
        fb = self._fallbacks.get(key)
        if fb is None:
            fb = self._fallbacks[key] = fallback_policy(sc, name, rates if designed else None)
        return fb

    def _designed(self, sc: Scenario, name: str, own: bool, fb_name: str, rates: dict,
                  need: list):
        """The background job of a plant: the missing loss rates, then its policy (when
        ``own``) and its fallback designed with them."""
        cal = self.calibrator
        rates = {**rates, **{s: cal.rates(sc, s) for s in need}}
        policy = fallback = error = None
        if own:
            try:
                policy = cal.design(name, sc, rates)
            except PolicyError as e:  # not converged: the stand-in answers on
                error = e
        try:
            fallback = cal.design(fb_name, sc, rates)
        except PolicyError as e:  # its E = 0 design answers on
            log.warning("fallback %s for scenario %s: %s", fb_name, sc.name, e)
        return policy, fallback, error

    WARM_ID = "__warm__"
    WARM_SLOTS = 16

    def warm_up(self, scenario: str, policy: str, model_path: Path | None = None) -> None:
        """Step throwaway plants of ``scenario`` with ``policy`` and with its fallback, one
        by one and two at a time (:func:`step_batch`), for :data:`WARM_SLOTS` slots, and
        forget them: what runs once per process on the slot path (the interpreter's
        specialisation of its code, the first calls of the kernels and of the actor's
        bindings) happens before the service says it is ready, not in a plant's first
        slot. Never raises (a warm-up that fails leaves the service as it was)."""
        ids = [f"{self.WARM_ID}{i}" for i in range(3)]
        try:
            cfg = PlantConfig(scenario=scenario, policy=policy, seed=0)
            ctls = [self.build(ids[0], cfg, model_path), self.build(ids[1], cfg, model_path)]
            if any(c.pending is not None for c in ctls):  # no loss rates: nothing to warm
                for c in ctls:
                    c.pending.cancel()
                return
            fb = ctls[0].fallback.name
            if fb != policy:
                third = self.build(ids[2], PlantConfig(scenario=scenario, policy=fb, seed=0))
                if third.pending is None:
                    ctls.append(third)
                else:
                    third.pending.cancel()
            rng = np.random.default_rng(0)
            last: list = [None] * len(ctls)
            for s in range(self.WARM_SLOTS):
                reqs = [_warm_request(c, s, last[i], rng) for i, c in enumerate(ctls)]
                if s % 2:
                    out = step_batch([(c, r, None, None) for c, r in zip(ctls, reqs, strict=True)])
                else:
                    out = [c.step(r) for c, r in zip(ctls, reqs, strict=True)]
                for i, res in enumerate(out):
                    if isinstance(res, Exception):
                        raise res
                    last[i] = json.loads(res[0])
        except Exception as e:  # noqa: BLE001  the plants answer as they would have
            log.warning("warm-up of %s with %s failed (%s: %s)", scenario, policy,
                        type(e).__name__, e)
        finally:
            for i in ids:
                self.metrics.forget(i)

    def put(self, plant_id: str, config: PlantConfig, model_path: Path | None = None):
        ctl = self.build(plant_id, config, model_path)
        old = self.plants.get(plant_id)
        if old is not None and old.pending is not None:
            old.pending.cancel()  # a replaced plant's estimation gives up its turn
        self.plants[plant_id] = ctl
        return ctl

    def delete(self, plant_id: str) -> PlantController:
        """Remove a plant (its metrics go with it); returns the removed controller."""
        try:
            ctl = self.plants.pop(plant_id)
        except KeyError:
            raise PlantNotFoundError(plant_id) from None
        if ctl.pending is not None:
            ctl.pending.cancel()  # its estimation gives up its turn
        self.metrics.forget(plant_id)
        return ctl
