"""Prometheus metrics of one service process (its own registry, so apps do not collide)."""

from __future__ import annotations

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, disable_created_metrics

_US = (25e-6, 50e-6, 100e-6, 200e-6, 400e-6, 800e-6, 1.6e-3, 3.2e-3, 6.4e-3, 12.8e-3, 0.05)


class Metrics:
    def __init__(self):
        disable_created_metrics()
        self.registry = r = CollectorRegistry()
        self.steps = Counter("wncs_steps_total", "Slots stepped", ["plant"], registry=r)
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
        self.stage = Histogram(
            "wncs_stage_seconds", "Time per step stage", ["plant", "stage"], buckets=_US,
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
        self.zenoh_dropped = Counter(
            "wncs_zenoh_dropped_total", "zenoh messages dropped", ["plant", "reason"],
            registry=r,
        )
        self.state_writes = Counter(
            "wncs_state_writes_total", "State files written", ["result"], registry=r
        )
        self.batch_size = Histogram(
            "wncs_step_batch_size", "Step requests stepped together (one actor run a model)",
            buckets=(1, 2, 4, 8, 16, 32, 64), registry=r,
        )
        self._per_plant: dict[str, tuple] = {}

    def plant(self, plant_id: str):
        """Bound children of one plant (labels resolved once, not per step)."""
        c = self._per_plant.get(plant_id)
        if c is None:
            c = (
                self.steps.labels(plant_id),
                self.stage.labels(plant_id, "estimator"),
                self.stage.labels(plant_id, "policy"),
                self.stage.labels(plant_id, "matching"),
                self.stage.labels(plant_id, "total"),
                self.deadline_misses.labels(plant_id),
                self.fallback_steps.labels(plant_id),
                self.missed.labels(plant_id),
            )
            self._per_plant[plant_id] = c
        return c
