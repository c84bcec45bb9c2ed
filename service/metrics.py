"""Prometheus metrics of one service process (its own registry, so apps do not collide)."""

from __future__ import annotations

from bisect import bisect_left

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics
from prometheus_client.core import CounterMetricFamily, HistogramMetricFamily

_US = (25e-6, 50e-6, 100e-6, 200e-6, 400e-6, 800e-6, 1.6e-3, 3.2e-3, 6.4e-3, 12.8e-3, 0.05)
_NS = tuple(round(b * 1e9) for b in _US)  # the same bounds in integer nanoseconds
STAGES = ("estimator", "policy", "matching", "total")


class PlantTimes:
    """One plant's step count and stage-time histograms, kept as plain integers.

    ``record`` is on the slot path: four bucket searches and additions, where four
    ``Histogram.observe`` calls (a lock and a search each) cost several times more.
    """

    __slots__ = ("steps", "buckets", "sums")

    def __init__(self):
        self.steps = 0
        # per stage: counts of values ≤ each bound of _NS (not cumulative), then of > all
        self.buckets = [[0] * (len(_NS) + 1) for _ in STAGES]
        self.sums = [0] * len(STAGES)  # ns

    def record(self, est_ns: int, pol_ns: int, match_ns: int, total_ns: int) -> None:
        self.steps += 1
        b, s = self.buckets, self.sums
        b[0][bisect_left(_NS, est_ns)] += 1
        s[0] += est_ns
        b[1][bisect_left(_NS, pol_ns)] += 1
        s[1] += pol_ns
        b[2][bisect_left(_NS, match_ns)] += 1
        s[2] += match_ns
        b[3][bisect_left(_NS, total_ns)] += 1
        s[3] += total_ns


class StageTimes:
    """Collector of ``wncs_steps_total`` and ``wncs_stage_seconds`` from every plant's
    :class:`PlantTimes`. It reads while the event loop writes: each histogram's count is
    the sum of its buckets as copied, so it stays consistent; its sum may be one step
    behind or ahead."""

    def __init__(self):
        self.plants: dict[str, PlantTimes] = {}

    def plant(self, plant_id: str) -> PlantTimes:
        t = self.plants.get(plant_id)
        if t is None:
            t = self.plants[plant_id] = PlantTimes()
        return t

    def collect(self):
        steps = CounterMetricFamily("wncs_steps", "Slots stepped", labels=["plant"])
        hist = HistogramMetricFamily("wncs_stage_seconds", "Time per step stage",
                                     labels=["plant", "stage"])
        bounds = [repr(b) for b in _US] + ["+Inf"]
        for plant_id, t in list(self.plants.items()):
            steps.add_metric([plant_id], t.steps)
            for k, stage in enumerate(STAGES):
                counts = list(t.buckets[k])
                cum, acc = [], 0
                for bound, c in zip(bounds, counts, strict=True):
                    acc += c
                    cum.append((bound, acc))
                hist.add_metric([plant_id, stage], cum, t.sums[k] * 1e-9)
        yield steps
        yield hist


class Metrics:
    def __init__(self):
        disable_created_metrics()
        self.registry = r = CollectorRegistry()
        self.times = StageTimes()  # wncs_steps_total and wncs_stage_seconds
        r.register(self.times)
        self.replays = Counter(
            "wncs_replays_total", "Same slot, same body: replayed replies", ["plant"], registry=r
        )
        self.conflicts = Counter(
            "wncs_conflicts_total", "Steps refused with 409", ["plant"], registry=r
        )
        self.rejected = Counter(
            "wncs_rejected_total", "Steps refused with 422", ["plant"], registry=r
        )
        self.missed = Counter(
            "wncs_missed_slots_total", "Slots lost in gaps", ["plant"], registry=r
        )
        self.deadline_misses = Counter(
            "wncs_deadline_misses_total", "Replies later than the slot budget", ["plant"],
            registry=r,
        )
        self.fallback_steps = Counter(
            "wncs_fallback_steps_total", "Slots answered by the fallback policy", ["plant"],
            registry=r,
        )
        self.fallback_events = Counter(
            "wncs_fallbacks_total", "Times a model could not serve (load or run)", ["reason"],
            registry=r,
        )
        self.fallback_active = Gauge(
            "wncs_fallback_active", "1 while the plant answers with the fallback", ["plant"],
            registry=r,
        )
        self.diverged = Gauge(
            "wncs_plant_diverged", "1 while the plant's estimator is held at its bound "
            "(uncertainty past what float64 carries; see docs/model.md)", ["plant"],
            registry=r,
        )
        self.step_errors = Counter(
            "wncs_step_errors_total", "Step stages that raised; the slot was answered by the "
            "fallback (stage: estimator, observe, policy, matching, reply, fallback)",
            ["plant", "stage"], registry=r,
        )
        self.loss_rate_estimates = Counter(
            "wncs_loss_rate_estimates_total", "Background loss-rate estimations finished",
            ["result"], registry=r,
        )
        self.zenoh_dropped = Counter(
            "wncs_zenoh_dropped_total", "zenoh messages dropped", ["plant", "reason"],
            registry=r,
        )
        self.zenoh_sessions = Counter(
            "wncs_zenoh_sessions_total", "zenoh sessions of remote nodes opened and closed "
            "(only those that passed authentication)", ["event"], registry=r,
        )
        self.state_writes = Counter(
            "wncs_state_writes_total", "State files written", ["result"], registry=r
        )
        self.batch_size = Histogram(
            "wncs_step_batch_size", "Step requests stepped together (one actor run a model)",
            buckets=(1, 2, 4, 8, 16, 32, 64), registry=r,
        )
        # scale-out failover (sharded only; docs/service.md, Scale-out): kept when the plant
        # goes from this instance, which a step-down is
        self.takeovers = Counter(
            "wncs_plant_takeovers_total", "Plants this instance took over from an owner that went "
            "(standby)", ["plant"], registry=r,
        )
        self.stepdowns = Counter(
            "wncs_plant_stepdowns_total", "Plants this instance stopped serving because another "
            "serves them at a higher epoch", ["plant"], registry=r,
        )
        self.epoch = Gauge(
            "wncs_plant_epoch", "The epoch at which this instance serves the plant",
            ["plant"], registry=r,
        )
        self._per_plant: dict[str, tuple] = {}

    def forget(self, plant_id: str) -> None:
        """Drop every series of a deleted plant."""
        self._per_plant.pop(plant_id, None)
        self.times.plants.pop(plant_id, None)
        for m in (self.replays, self.conflicts, self.rejected, self.missed,
                  self.deadline_misses, self.fallback_steps, self.fallback_active,
                  self.diverged, self.step_errors, self.zenoh_dropped):
            m.remove_by_labels({"plant": plant_id})

    def plant(self, plant_id: str):
        """Bound children of one plant (labels resolved once, not per step)."""
        c = self._per_plant.get(plant_id)
        if c is None:
            c = (
                self.times.plant(plant_id),
                self.deadline_misses.labels(plant_id),
                self.fallback_steps.labels(plant_id),
                self.missed.labels(plant_id),
            )
            self._per_plant[plant_id] = c
        return c
