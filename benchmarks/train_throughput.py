"""Training throughput: environment slots/s (actor + noise + matching + env + replay add) and
gradient updates/s (one TD3 critic step, an actor step every second one, with its matchings).

    .venv/bin/python benchmarks/train_throughput.py [--scenarios L5-N5-M5 L20-N20-M20]
        [--n-envs 32] [--batch-size 256] [--repeats 5] [--threads 1]

Prints the medians over ``repeats`` and the implied wall time of a 3,000-episode run.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time

import torch

from training.config import improved
from training.train import Trainer


def measure(scenario: str, n_envs: int, batch: int, repeats: int, threads: int,
            ups: float) -> dict:
    cfg = improved(scenario=scenario, episodes=n_envs, n_envs=n_envs, bc_episodes=0,
                   batch_size=batch, learning_starts=10**9, threads=threads, horizon=20)
    with tempfile.TemporaryDirectory() as out:
        tr = Trainer(cfg, out, progress=False)
        tr.play_round()  # fills the buffer, warms up
        env_rates = []
        for _ in range(repeats):
            t = time.perf_counter()
            tr.play_round()
            env_rates.append(n_envs * cfg.horizon / (time.perf_counter() - t))
        upd_rates = []
        for _ in range(repeats):
            t = time.perf_counter()
            for _ in range(20):
                tr.td3.update(tr.buffer.sample(batch), bc_weight=cfg.bc_weight)
            upd_rates.append(20 / (time.perf_counter() - t))
    slots_s, upd_s = statistics.median(env_rates), statistics.median(upd_rates)
    slots = 3000 * 100
    updates = slots / n_envs * ups
    return {"scenario": scenario, "slots_per_s": slots_s, "updates_per_s": upd_s,
            "est_3000_ep_s": slots / slots_s + updates / upd_s, "updates_3000": updates}


def main():
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--scenarios", nargs="+", default=["L5-N5-M5", "L20-N20-M20"])
    p.add_argument("--n-envs", type=int, default=32)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--updates-per-step", type=float, default=2.0)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    print(f"n_envs {a.n_envs}, batch {a.batch_size}, {a.updates_per_step} updates per "
          f"batched step, {a.threads} thread(s); medians of {a.repeats}")
    for sc in a.scenarios:
        r = measure(sc, a.n_envs, a.batch_size, a.repeats, a.threads, a.updates_per_step)
        print(f"{r['scenario']:>12}: {r['slots_per_s']:8.0f} env slots/s  "
              f"{r['updates_per_s']:6.1f} updates/s  -> 3000 episodes "
              f"({r['updates_3000']:.0f} updates) ≈ {r['est_3000_ep_s'] / 60:.1f} min")


if __name__ == "__main__":
    main()
