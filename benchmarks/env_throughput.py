"""Plant-slots per second: one environment vs the batched one, measured in the same run.

    python benchmarks/env_throughput.py [--batch 256] [--slots 400] [--out docs/results]

Rows per scenario: the Gymnasium ``CodesignEnv`` (one plant, action = matching
weights), ``BatchedEnv`` with B = 1, and ``BatchedEnv`` with B plants. The
environment is driven with round-robin assignments and LQR commands computed
outside the timed region. Per-step wall times give the median and p99; the
throughput is B / median step time. Ratios are against the B = 1 row of the
same run.
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path

import numpy as np

from sim.env import BatchedEnv, CodesignEnv
from sim.paths import RESULTS, SCENARIOS
from wncs.scenario import load


def _round_robin(sc, B, t):
    D = np.zeros((B, sc.D, sc.L), dtype=bool)
    dev = (t + np.arange(sc.L)) % sc.D
    D[:, dev, np.arange(sc.L)] = True
    return D


def time_batched(sc, B, slots):
    env = BatchedEnv(sc, B, horizon=slots)
    env.reset(seed=0)
    u = np.zeros((B, sc.N))
    Ds = [_round_robin(sc, B, t) for t in range(slots)]
    dt = np.empty(slots)
    for t in range(slots):
        t0 = time.perf_counter()
        env.step(Ds[t], u)
        dt[t] = time.perf_counter() - t0
    return dt


def time_gym(sc, slots):
    env = CodesignEnv(sc, horizon=slots)
    env.reset(seed=0)
    acts = [{"weights": _round_robin(sc, 1, t)[0].astype(np.float32),
             "u": np.zeros(sc.N, np.float32)} for t in range(slots)]
    dt = np.empty(slots)
    for t in range(slots):
        t0 = time.perf_counter()
        env.step(acts[t])
        dt[t] = time.perf_counter() - t0
    return dt


def row(name, B, dt):
    med = float(np.median(dt))
    return {"env": name, "B": B, "step_median_us": med * 1e6,
            "step_p99_us": float(np.percentile(dt, 99)) * 1e6,
            "plant_slots_per_s": B / med}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--slots", type=int, default=400)
    ap.add_argument("--scenarios", nargs="+", default=["L5-N5-M5", "L20-N20-M20"])
    ap.add_argument("--out", default=str(RESULTS))
    args = ap.parse_args()
    results = {}
    for name in args.scenarios:
        sc = load(SCENARIOS / f"{name}.json")
        slots_big = max(50, args.slots // 4)
        rows = [
            row("CodesignEnv (gymnasium)", 1, time_gym(sc, args.slots)),
            row("BatchedEnv", 1, time_batched(sc, 1, args.slots)),
            row("BatchedEnv", args.batch, time_batched(sc, args.batch, slots_big)),
        ]
        base = rows[1]["plant_slots_per_s"]
        for r in rows:
            r["ratio_vs_B1"] = r["plant_slots_per_s"] / base
        results[name] = rows
        print(f"\n{name}")
        print(f"{'env':<26}{'B':>5}{'median µs':>12}{'p99 µs':>12}{'slots/s':>12}{'× B=1':>8}")
        for r in rows:
            print(f"{r['env']:<26}{r['B']:>5}{r['step_median_us']:>12.0f}{r['step_p99_us']:>12.0f}"
                  f"{r['plant_slots_per_s']:>12.0f}{r['ratio_vs_B1']:>8.1f}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    cmd = "python benchmarks/env_throughput.py " + " ".join(
        f"--{k} {v}" for k, v in (("batch", args.batch), ("slots", args.slots)))
    meta = {"command": cmd, "machine": f"{platform.machine()}, {platform.python_version()}"}
    (out / "env-throughput.json").write_text(json.dumps({"meta": meta, **results}, indent=1) + "\n")
    lines = ["# Environment throughput", "", f"Command: `{cmd}`", "",
             "Per-step wall time on this 2-core machine (noisy); throughput = B / median.", ""]
    for name, rows in results.items():
        lines += [f"## {name}", "", "| env | B | median µs | p99 µs | plant-slots/s | × B=1 |",
                  "|---|---:|---:|---:|---:|---:|"]
        lines += [f"| {r['env']} | {r['B']} | {r['step_median_us']:.0f} | {r['step_p99_us']:.0f} "
                  f"| {r['plant_slots_per_s']:.0f} | {r['ratio_vs_B1']:.1f} |" for r in rows]
        lines.append("")
    (out / "env-throughput.md").write_text("\n".join(lines))


if __name__ == "__main__":
    main()
