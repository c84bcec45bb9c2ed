"""Offline calibration: actuator loss rates for loss-aware controllers, each scenario's
fallback, and the shipped scenarios.

Loss rates E_n = 1 − (fraction of slots in which actuator n was scheduled and
decoded) under a scheduler, estimated on the CALIBRATION stream purpose (never
the evaluation or training seeds) by :func:`wncs.calibration.loss_rates`, stored
in ``models/loss_rates.json`` and never updated online. Beside them, the
scenario's ``fallback``: the candidate of :data:`wncs.calibration.FALLBACKS` with
the lowest J under the SPEC §2 evaluation (the tables' protocol: 100 EVAL
episodes of seed 0), which the service answers with when a plant's policy cannot.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from wncs import calibration
from wncs.policies import LOSS_AWARE_SCHEDULERS
from wncs.scenario import Scenario, generate, save

from .env import CALIBRATION
from .paths import LOSS_RATES, SCENARIOS

CALIBRATION_SEED = calibration.SEED
CALIBRATION_EPISODES = calibration.EPISODES
FALLBACK_EPISODES, FALLBACK_SEED = 100, 0  # the SPEC §2 evaluation of the tables

# SPEC §2 calibration, chosen once for all scales (docs/results/calibration.md).
BAD_BIAS = 1.5
STAY_LO, STAY_HI = 0.5, 0.9
SCALES = [(4, 5, 6), (5, 5, 5), (8, 10, 12), (10, 10, 10), (12, 15, 18), (15, 15, 15),
          (20, 20, 20)]  # (L, N, M), K = N
SCENARIO_SEED = 2026


def estimate_loss_rates(scenario: Scenario, scheduler: str, seed: int = CALIBRATION_SEED,
                        episodes: int = CALIBRATION_EPISODES) -> np.ndarray:
    """E (N,) of a scheduler on the calibration streams (:func:`wncs.calibration.loss_rates`:
    none of the schedulers looks at the state, so the radio alone decides the deliveries)."""
    return calibration.loss_rates(scenario, scheduler, seed, episodes, purpose=CALIBRATION)


def choose_fallback(scenario: Scenario, rates: dict, episodes: int = FALLBACK_EPISODES,
                    seed: int = FALLBACK_SEED) -> dict:
    """The candidate fallback with the lowest J (SPEC §2 evaluation), with every
    candidate's J and standard error; a candidate whose design does not converge
    is left out."""
    from .evaluate import evaluate

    J, J_se = {}, {}
    for name in calibration.FALLBACKS:
        row = evaluate(scenario, name, episodes, seed, rates)
        if row.get("J") is not None:
            J[name], J_se[name] = row["J"], row["J_se"]
    best = min(J, key=J.get) if J else calibration.DEFAULT_FALLBACK
    return {"policy": best, "J": J, "J_se": J_se, "episodes": episodes, "seed": seed}


def loss_rates_entry(scenario: Scenario) -> dict:
    rates = {s: estimate_loss_rates(scenario, s).tolist() for s in LOSS_AWARE_SCHEDULERS}
    return {
        "scenario_hash": scenario.content_hash(),
        "seed": CALIBRATION_SEED,
        "episodes": CALIBRATION_EPISODES,
        "rates": rates,
        "fallback": choose_fallback(scenario, rates),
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
