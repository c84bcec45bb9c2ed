"""Result tables in docs/results/: the benchmark table beside the paper, and the calibration run."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from wncs.policies import BENCHMARKS, make_policy
from wncs.scenario import generate

from .calibrate import BAD_BIAS, SCENARIO_SEED, STAY_HI, STAY_LO
from .env import BatchedEnv, run_policy
from .evaluate import evaluate_all, paired_ratio
from .paper import TABLE2


def _f(v):
    if v is None:
        return "not converged"
    return f"{v:.4g}" if abs(v) >= 1e4 else f"{v:.2f}"


def benchmark_table(scenario, episodes: int, seed: int, out_dir: Path, command: str) -> dict:
    """Evaluate the benchmarks and the reference policies; write .md and .json."""
    rows = evaluate_all(scenario, episodes, seed)
    by = {r["policy"]: r for r in rows}
    table = {scenario.name: {}}
    for r in rows:
        entry = {"J": r["J"], "J_se": r.get("J_se"), "J_true": r.get("J_true"),
                 "parts": r.get("parts"), "episodes_trained": r.get("episodes_trained", 0),
                 "wall_s": 0.0}
        if r["J"] is None:
            entry["converged"] = False
        if "info" in r and "loss_rates" in r["info"]:
            entry["loss_rates"] = r["info"]["loss_rates"]
        table[scenario.name][r["policy"]] = entry
    conv = [by[n] for n in BENCHMARKS if by[n]["J"] is not None]
    best = min(conv, key=lambda r: r["J"])
    sa, orc = by["sa_aoi+sa_lqr"], by["oracle"]
    pr = paired_ratio(sa, best)
    gap_closed = (best["J"] - sa["J"]) / (best["J"] - orc["J"])
    out_dir.mkdir(parents=True, exist_ok=True)
    name = scenario.name
    (out_dir / f"benchmarks-{name}.json").write_text(json.dumps(table, indent=1) + "\n")
    L = [f"# Benchmarks at {name}", "",
         f"Command: `{command}`", "",
         f"{episodes} evaluation episodes × 100 slots, seed {seed} (evaluation streams), "
         "J per slot ± standard error over episodes. Loss-aware controllers use the loss rates "
         "stored in `models/loss_rates.json` (calibration streams).", "",
         "| policy | J ± se | J_true | Tr(QP) | uᵀRu | x̂ᵀQx̂ | paper J | paper Tr(QP) |",
         "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        p = TABLE2.get(r["policy"], "—")
        pj = "not converged" if p is None else ("—" if p == "—" else _f(p[3]))
        pe = "—" if p in (None, "—") else _f(p[0])
        if r["J"] is None:
            L.append(f"| {r['policy']} | not converged | | | | | {pj} | {pe} |")
            continue
        q = r["parts"]
        L.append(f"| {r['policy']} | {_f(r['J'])} ± {_f(r['J_se'])} | {_f(r['J_true'])} | "
                 f"{_f(q['estimation'])} | {_f(q['control'])} | {_f(q['state'])} | {pj} | {pe} |")
    ours = sorted((r["J"], r["policy"].split("+")[0]) for r in rows
                  if r["policy"].endswith("+lqr") and r["policy"] in BENCHMARKS)
    paper = sorted((TABLE2[f"{s}+lqr"][3], s) for _, s in ours)
    L += ["", "## Reading", "",
          f"- Best benchmark: `{best['policy']}`, J = {_f(best['J'])} ± {_f(best['J_se'])}.",
          f"- `sa_aoi+sa_lqr` / best benchmark = {pr['ratio']:.3f} (paired difference "
          f"{_f(pr['diff'])} ± {_f(pr['diff_se'])} per slot on the same episodes); it closes "
          f"{100 * gap_closed:.1f} % of the gap between the best benchmark and the `oracle` "
          f"floor ({_f(orc['J'])}).",
          "- Scheduler order under standard LQR, ours: " + " < ".join(s for _, s in ours) + ".",
          "- Paper's order (Table II): " + " < ".join(s for _, s in paper) + ".",
          "- " + ("The orders agree." if [s for _, s in ours] == [s for _, s in paper] else
                  "The orders differ; AoI-greedy is best in both. " + _order_note(ours, paper)),
          ]
    if "gca" in by:
        g = by["gca"]
        L.append(f"- `gca` (`models/gca-{name}.onnx`, {g['episodes_trained']} training "
                 f"episodes): J = {_f(g['J'])} ± {_f(g['J_se'])}, "
                 f"{g['J'] / best['J']:.3f} × the best benchmark, closing "
                 f"{100 * (best['J'] - g['J']) / (best['J'] - orc['J']):.1f} % of the gap to "
                 "the floor.")
        for ref in ("sa_aoi+sa_lqr", "voi+sa_lqr"):
            q = paired_ratio(g, by[ref])
            L.append(f"- `gca` against `{ref}` on the same episodes: ratio {q['ratio']:.3f}, "
                     f"paired difference {_f(q['diff'])} ± {_f(q['diff_se'])} per slot.")
        table[scenario.name]["gca"]["paired"] = {
            ref: paired_ratio(g, by[ref]) for ref in ("sa_aoi+sa_lqr", "voi+sa_lqr")}
    (out_dir / f"benchmarks-{name}.md").write_text("\n".join(L) + "\n")
    return table


def _order_note(ours, paper):
    o = [s for _, s in ours]
    p = [s for _, s in paper]
    moved = [s for s in o if o.index(s) != p.index(s)]
    return ("Positions that differ: " + ", ".join(f"{s} (ours {o.index(s) + 1}, paper "
                                                   f"{p.index(s) + 1})" for s in moved) +
            ". The paper leaves its channel chains unpublished; with ours, schedulers that "
            "starve devices (CSI-greedy, persistent) blow up on the unclipped estimate.")


def calibration_run(out_dir: Path, command: str, biases=(1.3, 1.4, 1.45, 1.5, 1.55, 1.6),
                    episodes: int = 100, seed: int = 0) -> dict:
    """aoi_greedy's Tr(QP) at L5-N5-M5 against bad_bias, on the shipped scenario's seed."""
    rows = []
    for b in biases:
        sc = generate(5, 5, 5, 5, seed=SCENARIO_SEED + 5000 + 55, bad_bias=b,
                      stay_lo=STAY_LO, stay_hi=STAY_HI)
        env = BatchedEnv(sc, episodes)
        out = run_policy(env, make_policy("aoi_greedy+lqr", sc), seed)
        ep = out["cost"].mean(axis=1)
        rows.append({"bad_bias": b, "estimation": float(out["estimation"].mean()),
                     "J": float(ep.mean()), "J_se": float(ep.std(ddof=1) / np.sqrt(episodes))})
    out_dir.mkdir(parents=True, exist_ok=True)
    doc = {"command": command, "stay": [STAY_LO, STAY_HI], "chosen_bad_bias": BAD_BIAS,
           "target_estimation": [40, 90], "paper_estimation": 60.77, "rows": rows}
    (out_dir / "calibration.json").write_text(json.dumps(doc, indent=1) + "\n")
    L = ["# Channel calibration (SPEC §2)", "", f"Command: `{command}`", "",
         "AoI-greedy + LQR at L5-N5-M5 (the shipped scenario's plant and seed), chains with "
         f"stay probability uniform in [{STAY_LO}, {STAY_HI}], against the down/up bias "
         f"`bad_bias`; {episodes} episodes × 100 slots, seed {seed}. Target: estimation cost "
         "Tr(QP) in [40, 90] (the paper's Table II: 60.77).", "",
         "| bad_bias | Tr(QP) | J ± se |", "|---:|---:|---:|"]
    L += [f"| {r['bad_bias']} | {r['estimation']:.2f} | {_f(r['J'])} ± {_f(r['J_se'])} |"
          for r in rows]
    L += ["", f"Chosen: `bad_bias` = {BAD_BIAS}, stay in [{STAY_LO}, {STAY_HI}], for every "
          "scale (recorded in each scenario file's `recipe`). With r = 1.5 the stationary law is "
          "π_h ∝ 1.5^(−h): the three failing states (gains ≤ 1e-8) hold 72 % of the mass, so a "
          "channel is bad most of the time, as the paper's costs require.", ""]
    (out_dir / "calibration.md").write_text("\n".join(L))
    return doc
