"""Hardware-in-the-loop stand-in: the simulator owns the true plants and the radio and drives a
running edge controller slot by slot.

Per slot t and plant: the access point reports G(t) with the packets of slot
t−1 that got through; the controller answers the assignment and commands; only
assigned devices transmit, success drawn from ε on the assigned channel;
actuators apply the commands that decoded. A reply that does not come (service
down, timeout, garbage) counts as a missed slot: nobody transmits and the
actuators apply nothing. Transports live in :mod:`sim.transports`.

What the service itself dropped (late, duplicate, malformed input; refused steps) is read
from its counters at the start and the end of the run (and before a restart), never
inferred from missed slots; where they cannot be read the report says why.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from wncs.matching import from_channels
from wncs.scenario import Scenario

from .env import EVAL, PlantRadio


class ReplyError(ValueError):
    """A reply that does not fit the plant (wrong slot, shapes, channels)."""


def reply_channels(reply: dict, slot: int, M: int, N: int, L: int):
    """Channel per device (−1 none, sensors first) and commands u from a step reply.

    Plain Python on the reply's lists (a reply is a few dozen numbers: numpy would
    cost more than it saves). Raises ReplyError.

    Returns
    -------
    chans : list (M+N) of int
    u : list (N) of float
        0.0 for an actuator without a command.
    j_est : float
        The reply's x̂ᵀQx̂ + Tr(QP) (nan where it does not say).
    """
    try:
        if reply["slot"] != slot:
            raise ReplyError(f"reply for slot {reply['slot']}, expected {slot}")
        ch = list(reply["sensor_channels"]) + list(reply["actuator_channels"])
        if len(ch) != M + N:
            raise ReplyError(f"{len(ch)} channel entries, expected M+N = {M + N}")
        chans = [-1 if c is None else int(c) for c in ch]
        if max(chans) >= L or min(chans) < -1:
            raise ReplyError("channel index out of range")
        used = [c for c in chans if c >= 0]
        if len(set(used)) != len(used):
            raise ReplyError("two devices on one channel")
        u = [0.0] * N
        for c in reply["commands"]:
            n = int(c["actuator"])
            if not 0 <= n < N or chans[M + n] < 0:
                raise ReplyError(f"command for actuator {n}, which has no channel")
            u[n] = float(c["u"])
        est = reply.get("estimate") or {}
        j_est = float(est.get("state_cost", np.nan)) + float(est.get("estimation_cost", np.nan))
        return chans, u, j_est
    except (KeyError, TypeError, ValueError) as e:
        if isinstance(e, ReplyError):
            raise
        raise ReplyError(f"malformed reply ({type(e).__name__}: {e})") from None


def parse_reply(reply: dict, slot: int, sc: Scenario):
    """Assignment D (M+N, L) and commands u (N,) from a step reply; raises ReplyError."""
    chans, u, j_est = reply_channels(reply, slot, sc.M, sc.N, sc.L)
    return from_channels(np.array(chans), sc.L), np.array(u), j_est


def play_slot(radio: PlantRadio, D, u):
    """The radio's side of one slot: who gets through under D (B, M+N, L), the inputs the
    actuators apply, and what each plant's devices report at the next slot.

    Returns
    -------
    u_rx : ndarray (B, N)
    measurements : list (B) of lists of {"sensor", "value"}
    acks : list (B) of lists of actuator indices
    """
    M = radio.sc.M
    delivered, _, y = radio.transmit(D)
    acked = delivered[:, M:]
    u_rx = np.where(acked, u, 0.0)
    meas = [[{"sensor": m, "value": yi[m]} for m in range(M) if row[m]]
            for row, yi in zip(delivered.tolist(), y.tolist(), strict=True)]
    acks = [[n for n, a in enumerate(row) if a] for row in acked.tolist()]
    return u_rx, meas, acks


@dataclass
class PlantRun:
    """Per-plant record of a run."""

    plant_id: str
    true_cost: list = field(default_factory=list)
    est_cost: list = field(default_factory=list)
    latency_ms: list = field(default_factory=list)
    missed: int = 0
    deadline_misses: int = 0
    errors: list = field(default_factory=list)
    fallbacks: int = 0
    state_norm: list = field(default_factory=list)


class Harness:
    """Drives ``n_plants`` plants through a transport, in lock-step or paced in real time."""

    def __init__(self, scenario: Scenario, transport, n_plants: int = 1, seed: int = 0,
                 slot_ms: float = 10.0, pacing: bool = True, faults=None):
        self.sc = scenario
        self.transport = transport
        self.n = n_plants
        self.seed = seed
        self.slot_ms = slot_ms
        self.pacing = pacing
        self.faults = faults
        self.radio = PlantRadio(scenario, n_plants)
        self.service = None  # a sim.service_proc.ServiceProcess, for restarts
        self.restart_at: int | None = None
        self.events: list[str] = []
        self.ids = [f"plant{i}" for i in range(n_plants)]
        self.dropped: dict[str, int] | None = None  # the service's drops in this run, by reason
        self.dropped_note: str | None = None  # why ``dropped`` is None

    def _drops_now(self) -> dict[str, int] | None:
        """The service's drop counters of this run's plants, or None (the reason noted)."""
        try:
            return self.transport.drops(self.ids)
        except Exception as e:  # the counters are a report: never a reason to fail the run
            self.dropped_note = (f"the service's counters could not be read "
                                 f"({type(e).__name__}: {e})")
            return None

    def _increase(self, counted: dict, base: dict) -> dict | None:
        """``counted`` plus the counters' increase since ``base``, or None (the reason noted)."""
        now = self._drops_now()
        if now is None:
            return None
        if any(now.get(k, 0) < n for k, n in base.items()):
            self.dropped_note = ("the service's counters went back during the run "
                                 "(the service restarted)")
            return None
        return _add_drops(counted, now, base)

    def run(self, slots: int, on_slot=None) -> list[PlantRun]:
        sc = self.sc
        self.radio.reset(self.seed, np.arange(self.n), EVAL)
        runs = [PlantRun(pid) for pid in self.ids]
        meas = [[] for _ in range(self.n)]
        acks = [[] for _ in range(self.n)]
        self.dropped, self.dropped_note = None, None
        # counters are per process and cumulative: count this run's increase only
        base = self._drops_now()
        counted = None if base is None else {}
        t_start = time.perf_counter()
        deadline_s = self.slot_ms / 1e3
        for s in range(slots):
            if self.restart_at is not None and s == self.restart_at and self.service:
                if counted is not None:
                    counted = self._increase(counted, base)
                self._restart(s)
                base = {}  # the new process counts from zero
            if self.pacing:
                wait = t_start + s * deadline_s - time.perf_counter()
                if wait > 0:
                    time.sleep(wait)
            csi = self.radio.csi
            D = np.zeros((self.n, sc.D, sc.L), dtype=bool)
            u = np.zeros((self.n, sc.N))
            j_est = np.full(self.n, np.nan)
            for i, pid in enumerate(self.ids):
                body = {"slot": s, "csi": csi[i].tolist(), "measurements": meas[i],
                        "acks": acks[i]}
                dup, late, delay = False, False, 0.0
                if self.faults is not None and self.faults.active:
                    body, dup, late, delay = self.faults.apply(body)
                t0 = time.perf_counter()
                try:
                    if delay:
                        time.sleep(delay)
                    reply = self.transport.step(pid, body, deadline_s, duplicate=dup,
                                                late=late)
                    dt = time.perf_counter() - t0
                    runs[i].latency_ms.append(dt * 1e3)
                    D[i], u[i], j_est[i] = parse_reply(reply, s, sc)
                    if reply.get("fallback"):
                        runs[i].fallbacks += 1
                    if dt > deadline_s or not reply.get("deadline_met", True):
                        runs[i].deadline_misses += 1
                except Exception as e:  # any failure of the far side is a missed slot
                    runs[i].missed += 1
                    runs[i].errors.append((s, f"{type(e).__name__}: {e}"))
                    D[i] = False
                    u[i] = 0.0
            u_rx, meas, acks = play_slot(self.radio, D, u)
            x = self.radio.x
            tc = np.einsum("bi,ij,bj->b", x, sc.Q, x) + np.einsum("bi,ij,bj->b", u_rx, sc.R, u_rx)
            ctrl = np.einsum("bi,ij,bj->b", u_rx, sc.R, u_rx)
            for i in range(self.n):
                runs[i].true_cost.append(float(tc[i]))
                runs[i].est_cost.append(float(j_est[i] + ctrl[i]))
                runs[i].state_norm.append(float(np.linalg.norm(x[i])))
            self.radio.advance(u_rx)
            if on_slot is not None:
                on_slot(s, runs)
        if counted is not None:
            self.dropped = self._increase(counted, base)
        return runs


    def _restart(self, s: int) -> None:
        """Kill the service (SIGKILL) before slot s and start it again from its state dir."""
        t0 = time.perf_counter()
        self.service.restart(kill=True)
        took = time.perf_counter() - t0
        restored = []
        for pid in self.ids:
            try:
                st = self.transport.state(pid)
                restored.append(f"{pid} at slot {st.get('slot')}")
            except Exception as e:  # the plant may be gone when nothing was persisted
                restored.append(f"{pid} not restored ({e})")
        self.events.append(f"slot {s}: service killed and restarted in {took:.1f} s; "
                           f"restored {', '.join(restored)}")


def _add_drops(total: dict, now: dict, base: dict) -> dict:
    """``total`` plus the increase from ``base`` to ``now``, reasons with none left out."""
    out = dict(total)
    for reason, n in now.items():
        out[reason] = out.get(reason, 0) + n - base.get(reason, 0)
    return {k: v for k, v in out.items() if v}


def summary(runs: list[PlantRun], slots: int, dropped: dict | None = None,
            dropped_note: str | None = None) -> dict:
    """The report of SPEC §6: J_true, J_est, latency percentiles, misses, drops.

    ``dropped`` is :attr:`Harness.dropped` (the service's drops by reason); None reports
    ``dropped: null`` with ``dropped_note`` saying why.
    """
    lat = np.concatenate([np.asarray(r.latency_ms) for r in runs]) if runs else np.array([])
    tc = np.array([np.mean(r.true_cost) for r in runs])
    ec = np.array([np.nanmean(r.est_cost) if np.isfinite(r.est_cost).any() else np.nan
                   for r in runs])

    def pct(q):
        return float(np.percentile(lat, q)) if lat.size else None

    return {
        "plants": len(runs), "slots": slots,
        "J_true": float(tc.mean()), "J_est": float(np.nanmean(ec)) if np.isfinite(ec).any()
        else None,
        "latency_ms": {"p50": pct(50), "p95": pct(95), "p99": pct(99),
                       "max": float(lat.max()) if lat.size else None},
        "deadline_misses": int(sum(r.deadline_misses for r in runs)),
        "missed_slots": int(sum(r.missed for r in runs)),
        "fallbacks": int(sum(r.fallbacks for r in runs)),
        "dropped": None if dropped is None else int(sum(dropped.values())),
        "dropped_by_reason": None if dropped is None else dict(sorted(dropped.items())),
        "dropped_note": None if dropped is not None else (
            dropped_note or "the service's counters were not read"),
        "errors": [f"{r.plant_id} slot {s}: {m}" for r in runs for s, m in r.errors[:5]],
    }
