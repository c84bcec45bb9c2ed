"""The SPEC §2 evaluation: J and its parts over fixed seeds, with standard errors.

J = (1 / (T·E)) Σ_e Σ_t c(t) over E episodes of T slots, deterministic policies,
evaluation streams (purpose EVAL) disjoint from training and calibration. The one
evaluation of the project: ``python -m sim evaluate``, the training's validation and
final evaluation, the reproduction of the tables and the re-export check all call
:func:`evaluate_policy` (or :func:`evaluate`, by name) and :func:`paired`. No torch.
"""

from __future__ import annotations

import numpy as np

from wncs.policies import NotConvergedError, make_policy, policy_names
from wncs.scenario import Scenario

from .calibrate import estimate_loss_rates, load_loss_rates
from .env import EVAL, BatchedEnv, run_policy
from .paths import MODELS

MAX_BATCH = 100  # episodes run side by side in one batched environment
HORIZON = 100  # slots per evaluation episode (SPEC §2)


def _se(v: np.ndarray) -> float:
    """Standard error of the mean; undefined (nan) for fewer than two values, where the
    sample standard deviation is: one episode says nothing about the spread."""
    return float(v.std(ddof=1) / np.sqrt(v.size)) if v.size > 1 else float("nan")


def summarise(per_slot: dict) -> dict:
    """Per-slot arrays (E, T) → J, its standard error over episodes, J_true, parts, and the
    per-episode J (``episode_J``, for :func:`paired`)."""
    ep = per_slot["cost"].mean(axis=1)
    return {
        "J": float(ep.mean()),
        "J_se": _se(ep),
        "J_true": float(per_slot["true_cost"].mean()),
        "parts": {k: float(per_slot[k].mean()) for k in ("estimation", "control", "state")},
        "episode_J": ep.tolist(),
    }


def rollout(scenario: Scenario, policy, episodes: int = 100, seed: int = 0,
            horizon: int = HORIZON, purpose: int = EVAL, episode0: int = 0,
            batch: int = MAX_BATCH) -> dict:
    """Per-slot cost arrays (E, T) of a policy over episodes episode0 … episode0 + E − 1 of
    ``seed`` and ``purpose``, ``batch`` of them side by side."""
    chunks = []
    for start in range(0, episodes, batch):
        idx = episode0 + np.arange(start, min(episodes, start + batch))
        env = BatchedEnv(scenario, len(idx), horizon)
        chunks.append(run_policy(env, policy, seed, idx, purpose))
    keys = ("cost", "state", "estimation", "control", "true_cost")
    return {k: np.concatenate([c[k] for c in chunks]) for k in keys}


def evaluate_policy(scenario: Scenario, policy, episodes: int = 100, seed: int = 0, *,
                    purpose: int = EVAL, episode0: int = 0, batch: int = MAX_BATCH) -> dict:
    """:func:`summarise` of a built policy's :func:`rollout`, with ``episodes`` and ``seed``.

    With the defaults this is the SPEC §2 evaluation; training validates on TRAIN-purpose
    episodes from an ``episode0`` of its own (never the EVAL seeds).
    """
    out = summarise(rollout(scenario, policy, episodes, seed, HORIZON, purpose, episode0,
                            batch))
    return {**out, "episodes": episodes, "seed": seed}


def loss_rates_for(scenario: Scenario) -> tuple[dict, bool]:
    """Stored loss rates, or freshly estimated ones (second item False) when none match."""
    stored = load_loss_rates(scenario)
    if stored is not None:
        return stored, True
    from wncs.policies import LOSS_AWARE_SCHEDULERS

    return {s: estimate_loss_rates(scenario, s).tolist() for s in LOSS_AWARE_SCHEDULERS}, False


def evaluate(scenario: Scenario, policy_name: str, episodes: int = 100, seed: int = 0,
             loss_rates: dict | None = None, policy=None) -> dict:
    """Evaluate one policy by name (or a prebuilt ``policy``); a loss-aware controller whose
    recursion does not converge gives ``{"converged": False}`` and no J."""
    row = {"policy": policy_name, "scenario": scenario.name, "episodes": episodes, "seed": seed}
    if policy is None:
        if loss_rates is None:
            loss_rates, _ = loss_rates_for(scenario)
        try:
            policy = make_policy(policy_name, scenario, loss_rates)
        except NotConvergedError as e:
            row.update({"converged": False, "info": e.info, "J": None})
            return row
    row.update(summarise(rollout(scenario, policy, episodes, seed)))
    if getattr(policy, "info", None):
        row["info"] = policy.info
    return row


def evaluate_all(scenario: Scenario, episodes: int = 100, seed: int = 0, names=None,
                 with_model: bool = True):
    """Every policy that needs no training, then ``gca`` when its model is shipped
    (``models/gca-<scenario>.onnx``)."""
    loss_rates, _ = loss_rates_for(scenario)
    rows = [evaluate(scenario, n, episodes, seed, loss_rates) for n in (names or policy_names())]
    model = MODELS / f"gca-{scenario.name}.onnx"
    if with_model and model.exists():
        from .onnx_policy import OnnxPolicy

        pol = OnnxPolicy(model, scenario)
        row = evaluate(scenario, "gca", episodes, seed, policy=pol)
        row["episodes_trained"] = int(pol.meta.get("episodes", 0))
        rows.append(row)
    return rows


def paired(a, b) -> dict:
    """J_a / J_b and the paired per-episode difference a − b with its standard error.

    ``a`` and ``b`` are evaluation results (their ``episode_J``) or per-episode J arrays of
    the same episodes (same seeds, purpose and ids); the pairing removes the episodes'
    common variance.
    """
    da = np.asarray(a["episode_J"] if isinstance(a, dict) else a, dtype=np.float64)
    db = np.asarray(b["episode_J"] if isinstance(b, dict) else b, dtype=np.float64)
    if da.shape != db.shape:
        raise ValueError(f"paired needs the same episodes: {da.size} against {db.size}")
    diff = da - db
    return {"ratio": float(da.mean() / db.mean()), "diff": float(diff.mean()),
            "diff_se": _se(diff)}


paired_ratio = paired  # the name sim.report and the benchmarks call it by
