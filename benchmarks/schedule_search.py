"""The schedule search behind ``alt_aoi`` (docs/training.md, docs/model.md), reproducible.

    python benchmarks/schedule_search.py [--scenarios L20-N20-M20 L15-N15-M15 L10-N10-M10]
        [--episodes 100] [--first 3000000] [--seed 0] [--out docs/results/schedule-search.md]

On held-out TRAIN-purpose episodes (ids ``first`` … ``first + episodes − 1``, seed 0:
the ids ``training.train`` uses for teacher choice and model selection, never the
EVAL seeds), per scenario:

- J per slot ± se over episodes (SPEC §2), its parts and the paired difference
  against ``sa_aoi+sa_lqr`` of: ``sa_aoi+sa_lqr``, ``voi+sa_lqr``, ``alt_aoi+sa_lqr``
  and ``sa_aoi warm start`` — sa_aoi's matching with the fixed loss-aware LQR gain
  −F x̂ (F of ``modified_lqr`` for sa_aoi's loss rates, for every actuator the
  matching picks), which is ``training.train.warm_start("sa_aoi", …)``: what the
  actor's ``gain`` control output starts from, blind to the matching;
- alternation under sa_aoi: the share of plant-slots t ≥ 1 in which every device's
  scheduled state (assigned a channel or not) differs from slot t − 1, and the
  share of device-slots in which it does;
- the in-graph prediction: the share of plant-slots (all T slots) in which the set
  ``AoI_n > 0 and max_l κ_nl > 0.5`` — ``training.policies.Actor.turn_mask``, with
  κ = 1 − ε from ``wncs.mappings.success_weights`` (the float64 form of the actor's
  κ̂) — equals the set of actuators the matching assigned a channel, under sa_aoi
  and under alt_aoi; under sa_aoi also for "not assigned a channel in slot t − 1"
  (slot 0: every actuator) as the predicted set.

All from the repository's own policies and environment (``wncs.policies``,
``sim.env.run_policy``); one batched environment of all episodes per policy.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

from sim.env import TRAIN, BatchedEnv, run_policy
from sim.evaluate import loss_rates_for, paired_ratio, summarise
from sim.paths import ROOT, scenario_path
from wncs.lqr import modified_lqr
from wncs.mappings import success_weights
from wncs.policies import LinearController, Policy, SuccessAwareAoI, make_policy
from wncs.scenario import load

SCENARIOS = ("L20-N20-M20", "L15-N15-M15", "L10-N10-M10")
ROWS = ("sa_aoi+sa_lqr", "voi+sa_lqr", "alt_aoi+sa_lqr", "sa_aoi warm start")
BASE = "sa_aoi+sa_lqr"


class Recorder:
    """Passes a policy through and keeps, per slot, the predicted and the matched actuators."""

    def __init__(self, policy):
        self.policy = policy
        self.sc = policy.sc
        self.no_contention = policy.no_contention
        self.randomised = policy.randomised
        self.predicted, self.matched = [], []

    def reset(self, rngs):
        self.predicted, self.matched = [], []
        self.policy.reset(rngs)

    def act(self, obs):
        M = self.sc.M
        kappa = success_weights(self.sc, obs.csi)
        # Actor.turn_mask: owed a command and a channel with κ̂ > 0.5
        self.predicted.append((obs.aoi[:, M:] > 0) & (kappa[:, M:].max(axis=2) > 0.5))
        D, u = self.policy.act(obs)
        self.matched.append(D[:, M:].any(axis=2))
        return D, u

    def observe(self, D, delivered):
        self.policy.observe(D, delivered)


def build(row, sc, loss_rates):
    if row == "sa_aoi warm start":
        sol = modified_lqr(sc.A, sc.B, sc.Q, sc.R, sc.beta, loss_rates["sa_aoi"])
        if not sol.converged:
            raise RuntimeError(f"{sc.name}: modified LQR for sa_aoi's loss rates not converged")
        return Policy(row, sc, SuccessAwareAoI(sc), LinearController(sol.F))
    return make_policy(row, sc, loss_rates)


def share(a) -> float:
    return float(np.mean(a))


def run_scenario(name, episodes, first, seed):
    sc = load(scenario_path(name))
    loss_rates, stored = loss_rates_for(sc)
    idx = first + np.arange(episodes)
    rows, stats = {}, {}
    for row in ROWS:
        rec = Recorder(build(row, sc, loss_rates))
        t0 = time.perf_counter()
        out = run_policy(BatchedEnv(sc, episodes), rec, seed, idx, TRAIN)
        wall = time.perf_counter() - t0
        s = summarise(out)
        rows[row] = {k: s[k] for k in ("J", "J_se", "J_true", "parts")}
        rows[row]["episode_J"] = s["episode_J"]
        rows[row]["wall_s"] = wall
        pred, match = np.stack(rec.predicted), np.stack(rec.matched)  # (T, B, N)
        hit = (pred == match).all(axis=2)
        stats[row] = {"prediction_turn_mask": share(hit)}
        if row == BASE:
            assigned = out["assigned"]  # (T, B, M+N)
            flip = assigned[1:] != assigned[:-1]
            prev = np.concatenate([np.ones_like(match[:1]), ~match[:-1]])
            stats[row].update({
                "alternation_plant_slots": share(flip.all(axis=2)),
                "alternation_device_slots": share(flip),
                "prediction_not_assigned_last_slot": share((prev == match).all(axis=2)),
            })
        print(f"{name} {row}: J {s['J']:.1f} ± {s['J_se']:.1f}, turn-mask prediction "
              f"{100 * share(hit):.1f} % ({wall:.1f} s)", flush=True)
    for row in ROWS:
        if row != BASE:
            rows[row]["vs_" + BASE] = paired_ratio(rows[row], rows[BASE])
    for row in ROWS:
        del rows[row]["episode_J"]
    return {"rows": rows, "stats": stats, "loss_rates_stored": stored}


def pct(x) -> str:
    return f"{100 * x:.1f} %"


def markdown(results, meta) -> str:
    lines = [
        "# Schedule search on held-out TRAIN episodes (alt_aoi)",
        "",
        f"Command: `{meta['command']}`",
        "",
        f"Run {meta['date']} on {meta['machine']}. Episodes: TRAIN purpose, seed {meta['seed']}, "
        f"ids {meta['first']}–{meta['first'] + meta['episodes'] - 1} ({meta['episodes']} episodes "
        "× 100 slots; the held-out ids of `training.train`, never the EVAL seeds). "
        "J per slot ± standard error over episodes; paired differences on the same episodes.",
        "",
        "`sa_aoi warm start`: sa_aoi's matching with the fixed loss-aware LQR gain "
        "(modified_lqr for sa_aoi's loss rates), blind to the matching — "
        "`training.train.warm_start('sa_aoi', …)`, the start of the actor's `gain` control "
        "output.",
        "",
    ]
    for name, res in results.items():
        rows, st = res["rows"], res["stats"]
        lines += [f"## {name}", "",
                  "| policy | J ± se | state / est. / control | paired vs sa_aoi+sa_lqr | "
                  "turn-mask prediction | wall s |",
                  "|---|---:|---|---:|---:|---:|"]
        for row, r in rows.items():
            p = r["parts"]
            d = r.get("vs_" + BASE)
            dtxt = "—" if d is None else f"{d['diff']:+.1f} ± {d['diff_se']:.1f}"
            lines.append(
                f"| {row} | {r['J']:.1f} ± {r['J_se']:.1f} | {p['state']:.1f} / "
                f"{p['estimation']:.1f} / {p['control']:.1f} | {dtxt} | "
                f"{pct(st[row]['prediction_turn_mask'])} | {r['wall_s']:.1f} |")
        b = st[BASE]
        lines += [
            "",
            f"Under sa_aoi: every device's scheduled state flips from the slot before in "
            f"{pct(b['alternation_plant_slots'])} of plant-slots t ≥ 1 "
            f"({pct(b['alternation_device_slots'])} of device-slots); the actuators not assigned "
            f"a channel in the slot before are the matched set in "
            f"{pct(b['prediction_not_assigned_last_slot'])} of plant-slots.",
            "",
        ]
    lines += [
        "Turn-mask prediction: share of plant-slots (all 100 slots of every episode) in which "
        "the actuators with AoI > 0 and a channel with κ > 0.5 (`Actor.turn_mask`, κ = "
        "`wncs.mappings.success_weights`) are exactly the actuators the matching assigned a "
        "channel. Raw numbers: `schedule-search.json`.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    p.add_argument("--scenarios", nargs="+", default=list(SCENARIOS))
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--first", type=int, default=3_000_000)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "schedule-search.md")
    a = p.parse_args(argv)
    cmd = ["python benchmarks/schedule_search.py", "--scenarios", *a.scenarios,
           "--episodes", str(a.episodes), "--first", str(a.first)]
    if a.seed != 0:
        cmd += ["--seed", str(a.seed)]
    meta = {
        "command": " ".join(cmd),
        "date": datetime.now(UTC).strftime("%Y-%m-%d"),
        "machine": f"{platform.machine()}, {os.cpu_count()} cores, Python "
                   f"{platform.python_version()}",
        "episodes": a.episodes, "first": a.first, "seed": a.seed, "purpose": "TRAIN",
    }
    results = {name: run_scenario(name, a.episodes, a.first, a.seed) for name in a.scenarios}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(markdown(results, meta))
    a.out.with_suffix(".json").write_text(
        json.dumps({"meta": meta, **results}, indent=1) + "\n")
    print(f"wrote {a.out} and {a.out.with_suffix('.json').name}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
