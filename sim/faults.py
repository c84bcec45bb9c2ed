"""Fault injection between the simulated devices and the controller.

Each fault has its own probability per message (or per step request) and its
own random stream seeded from the run's seed, so a faulty run is reproducible.
- drop: a sensor packet or an ACK that got through the radio is lost on the way.
- duplicate: the step request (HTTP, inproc) or a device message (zenoh) is sent twice.
- reorder: the messages of a slot are shuffled (zenoh: they arrive after the CSI, late).
- delay: the request is held back ``delay_ms`` before it is sent.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Faults:
    drop: float = 0.0
    duplicate: float = 0.0
    reorder: float = 0.0
    delay: float = 0.0
    delay_ms: float = 20.0
    seed: int = 0

    def __post_init__(self):
        for name in ("drop", "duplicate", "reorder", "delay"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"fault '{name}' must be a probability in [0, 1], got {v}")
        self.rng = np.random.default_rng(np.random.SeedSequence([self.seed, 99]))
        self.counts = {"dropped": 0, "duplicated": 0, "reordered": 0, "delayed": 0}

    @property
    def active(self) -> bool:
        return any((self.drop, self.duplicate, self.reorder, self.delay))

    def apply(self, body: dict) -> tuple[dict, bool, bool, float]:
        """The body as it reaches the controller, whether to send it twice, whether the
        slot's messages come out of order (zenoh: after the CSI, hence late), the delay in s."""
        meas, acks = list(body["measurements"]), list(body["acks"])
        if self.drop:
            keep_m = self.rng.random(len(meas)) >= self.drop
            keep_a = self.rng.random(len(acks)) >= self.drop
            self.counts["dropped"] += int((~keep_m).sum() + (~keep_a).sum())
            meas = [m for m, k in zip(meas, keep_m, strict=True) if k]
            acks = [a for a, k in zip(acks, keep_a, strict=True) if k]
        late = False
        if self.reorder and self.rng.random() < self.reorder and len(meas) > 1:
            meas = [meas[i] for i in self.rng.permutation(len(meas))]
            self.counts["reordered"] += 1
            late = True
        dup = bool(self.duplicate and self.rng.random() < self.duplicate)
        self.counts["duplicated"] += dup
        delay = 0.0
        if self.delay and self.rng.random() < self.delay:
            delay = self.delay_ms / 1e3
            self.counts["delayed"] += 1
        return {**body, "measurements": meas, "acks": acks}, dup, late, delay
