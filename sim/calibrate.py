"""Offline calibration: actuator loss rates for loss-aware controllers, and the shipped scenarios.

Loss rates E_n = 1 − (fraction of slots in which actuator n was scheduled and
decoded) under a scheduler, estimated on the CALIBRATION stream purpose (never
the evaluation or training seeds), stored in ``models/loss_rates.json`` and
never updated online.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from wncs.lqr import dlqr
from wncs.policies import LOSS_AWARE_SCHEDULERS, LinearController, Policy, make_scheduler
from wncs.scenario import Scenario, generate, save

from .env import CALIBRATION, BatchedEnv, run_policy
from .paths import LOSS_RATES, SCENARIOS

CALIBRATION_SEED = 7
CALIBRATION_EPISODES = 50

# SPEC §2 calibration, chosen once for all scales (docs/results/calibration.md).
BAD_BIAS = 1.5
STAY_LO, STAY_HI = 0.5, 0.9
SCALES = [(4, 5, 6), (5, 5, 5), (8, 10, 12), (10, 10, 10), (12, 15, 18), (15, 15, 15),
          (20, 20, 20)]  # (L, N, M), K = N
SCENARIO_SEED = 2026


def estimate_loss_rates(scenario: Scenario, scheduler: str, seed: int = CALIBRATION_SEED,
                        episodes: int = CALIBRATION_EPISODES) -> np.ndarray:
    """E (N,) of a scheduler: none of the schedulers looks at the state, so the
    controller used while estimating (LQR) does not change the deliveries."""
    F, _ = dlqr(scenario.A, scenario.B, scenario.Q, scenario.R, scenario.beta)
    policy = Policy(scheduler, scenario, make_scheduler(scheduler, scenario), LinearController(F))
    env = BatchedEnv(scenario, episodes)
    out = run_policy(env, policy, seed, purpose=CALIBRATION)
    acked = out["delivered"][:, :, scenario.M :]  # (T, B, N)
    return 1.0 - acked.mean(axis=(0, 1))


def loss_rates_entry(scenario: Scenario) -> dict:
    return {
        "scenario_hash": scenario.content_hash(),
        "seed": CALIBRATION_SEED,
        "episodes": CALIBRATION_EPISODES,
        "rates": {s: estimate_loss_rates(scenario, s).tolist() for s in LOSS_AWARE_SCHEDULERS},
    }


def load_loss_rates(scenario: Scenario, path: Path = LOSS_RATES) -> dict | None:
    """The stored rates of this scenario, or None when absent or stale (hash differs)."""
    try:
        table = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError):
        return None
    entry = table.get(scenario.name)
    if not entry or entry.get("scenario_hash") != scenario.content_hash():
        return None
    return entry["rates"]


def write_loss_rates(scenarios, path: Path = LOSS_RATES) -> dict:
    path = Path(path)
    try:
        table = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        table = {}
    for sc in scenarios:
        table[sc.name] = loss_rates_entry(sc)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(table, indent=1, sort_keys=True) + "\n")
    return table


def make_scenarios(out_dir: Path = SCENARIOS, seed: int = SCENARIO_SEED) -> list[Scenario]:
    """Generate the seven shipped scenario files of SPEC §2 with the calibrated chains."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    made = []
    for L, N, M in SCALES:
        sc = generate(N, M, N, L, seed=seed + 1000 * L + 10 * N + M, bad_bias=BAD_BIAS,
                      stay_lo=STAY_LO, stay_hi=STAY_HI)
        save(sc, out_dir / f"{sc.name}.json")
        made.append(sc)
    return made
