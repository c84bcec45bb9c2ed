"""Replay buffer on preallocated torch tensors: batched add and sample, no per-sample Python."""

from __future__ import annotations

import numpy as np
import torch


class ReplayBuffer:
    """Ring buffer of transitions, each field a float32 tensor (capacity, *shape).

    Parameters
    ----------
    fields : dict name -> shape
        e.g. ``{"x_hat": (K,), "P": (K, K), ..., "cost": ()}``.
    """

    def __init__(self, capacity: int, fields: dict, seed: int = 0):
        self.capacity = int(capacity)
        self.data = {k: torch.zeros((self.capacity,) + tuple(s)) for k, s in fields.items()}
        self.pos = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return self.size

    def add(self, **batch):
        """Add n transitions: every field an array (n, *shape); all fields must be given."""
        n = len(next(iter(batch.values())))
        idx = (self.pos + np.arange(n)) % self.capacity
        it = torch.as_tensor(idx)
        for k, t in self.data.items():
            v = np.asarray(batch[k], dtype=np.float32)
            t[it] = torch.from_numpy(v).reshape((n,) + t.shape[1:])
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))

    def sample(self, n: int) -> dict:
        idx = torch.as_tensor(self.rng.integers(0, self.size, size=n))
        return {k: t[idx] for k, t in self.data.items()}

    def state_dict(self) -> dict:
        return {"data": {k: t[: self.size].clone() for k, t in self.data.items()},
                "pos": self.pos, "size": self.size, "rng": self.rng.bit_generator.state}

    def load_state_dict(self, d: dict) -> None:
        for k, t in self.data.items():
            t[: d["size"]] = d["data"][k]
        self.pos, self.size = int(d["pos"]), int(d["size"])
        self.rng.bit_generator.state = d["rng"]
