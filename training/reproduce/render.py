"""The tables as Markdown: ``docs/results/table{2,3}.md`` from the stored entries."""

from __future__ import annotations

from sim.paper import SCALES, TABLE2, TABLE3

from . import plan
from .plan import REFERENCE, Row


def _num(v, se=None) -> str:
    if v is None:
        return "—"
    s = f"{v:.4g}" if abs(v) >= 1e4 else f"{v:.1f}"
    return s + (f" ± {se:.3g}" if se is not None and abs(v) < 1e6 else
                (f" ± {se:.2g}" if se is not None else ""))


def _cell(e: dict | None) -> str:
    if e is None:
        return "not run yet"
    st = e.get("status")
    if st == "not converged":
        return "not converged"
    if st == "diverged":
        return f"diverged (episode {e['episodes_trained']})"
    mark = " ‡" if e.get("episodes_trained") and e["J"] >= BLEW_UP else ""
    return _num(e["J"], e.get("J_se")) + mark


BLEW_UP = 1e6
"""A trained row at or above this J per slot is marked ‡ (blew up: not converged)."""
BLEW_UP_NOTE = ("‡ a trained row at or above 1e6 per slot: it did not converge — its training "
                "curve (docs/results/curves/) rises or oscillates by orders of magnitude, and "
                "no loss became non-finite, so the divergence guard did not stop it (the "
                "paper writes 'not converge' for such rows). Tried: the paper preset (its "
                "Table I hyperparameters; LayerNorm except in Table II's vanilla-TD3 rows) for "
                "the episodes shown; each "
                "row's command is in the table's JSON.")


def best_other(entries: dict, rows: list[Row]) -> tuple[str, dict] | None:
    cand = [(r.name, entries[r.name]) for r in rows
            if r.paper and r.name != "gca" and r.name in entries
            and entries[r.name].get("status") == "ok"]
    return min(cand, key=lambda x: x[1]["J"]) if cand else None


def goal_lines(scenario: str, entries: dict, rows: list[Row]) -> list[str]:
    g = entries.get("gca")
    if not g or g.get("status") != "ok":
        return [f"- {scenario}: GCA-DRL not trained yet."]
    out = []
    b = best_other(entries, rows)
    bound = 0.70 if scenario in ("L4-N5-M6", "L5-N5-M5") else 0.65
    if b:
        ratio = g["J"] / b[1]["J"]
        out.append(f"- {scenario}: GCA-DRL {_num(g['J'], g['J_se'])} = {ratio:.3f} × the best "
                   f"other paper row measured here (`{b[0]}`, {_num(b[1]['J'])}); goal ≤ {bound}: "
                   f"{'met' if ratio <= bound else 'missed'}.")
        of = entries.get("oracle")
        if of and of.get("J") is not None and b[1]["J"] > of["J"]:
            out.append(f"  Gap to the no-contention floor closed: "
                       f"{100 * (b[1]['J'] - g['J']) / (b[1]['J'] - of['J']):.1f} %.")
    p = g.get(f"paired_vs_{REFERENCE}")
    if p:
        out.append(f"  vs `{REFERENCE}` on the same episodes: {p['diff']:+.1f} ± "
                   f"{p['diff_se']:.1f} per slot (ratio {p['ratio']:.3f}; goal < 1: "
                   f"{'met' if p['diff'] < 0 else 'missed'}).")
    ours = [f"`{n}` {_num(entries[n]['J'], entries[n].get('J_se'))}"
            for n in ("voi+sa_lqr", "alt_aoi+sa_lqr")
            if entries.get(n) and entries[n].get("J") is not None]
    if ours:
        out.append("  Our other heuristics: " + ", ".join(ours) + ".")
    t, pt = g.get("teacher"), g.get("paired_vs_teacher")
    if t:
        out.append(f"  GCA-DRL was warm-started from `{t}+sa_lqr`"
                   + (f"; against it on the same episodes {pt['diff']:+.1f} ± "
                      f"{pt['diff_se']:.1f} per slot." if pt else "."))
    if g.get("selected_episode") is not None:
        out.append(f"  Exported actor: the one validated best at episode "
                   f"{g['selected_episode']} of {g['episodes_trained']} (validation J "
                   f"{g['selected_val_J']:.1f}, held-out TRAIN episodes).")
    return out


def _budget(e: dict | None) -> str:
    if not e or not e.get("episodes_trained"):
        return ""
    w = e.get("wall_s")
    return f"{e['episodes_trained']} ep" + (f", {w / 60:.1f} min" if w else "")


def render_table2(store: dict) -> str:
    sc = "L5-N5-M5"
    entries = store.get(sc, {})
    rows = plan.table2_rows()
    lines = ["# Table II at L5-N5-M5: ours beside the paper's", "",
             "Command: `python -m training.reproduce --table 2`. SPEC §2 metric: J per slot over "
             "100 EVAL episodes × 100 slots (seed 0), ± the standard error over episodes; "
             f"'vs sa_aoi' is the paired difference to `{REFERENCE}` on the same episodes. The "
             "paper's values come from its own (uncalibrated) scenario: compare orders, not "
             "magnitudes. Budgets: episodes trained and wall time on this machine (2 cores, "
             "one thread per run).", "",
             "| row | paper J | ours J | est. / control / state | vs sa_aoi | training |",
             "|---|---:|---:|---|---:|---|"]
    for r in rows:
        e = entries.get(r.name)
        paper = TABLE2.get(r.name, "—") if r.paper else "—"
        if paper is None:
            paper = "not converge"
        elif isinstance(paper, tuple):
            paper = _num(paper[3])
        parts = ""
        if e and e.get("status") == "ok":
            pp = e["parts"]
            parts = f"{_num(pp['estimation'])} / {_num(pp['control'])} / {_num(pp['state'])}"
        p = (e or {}).get(f"paired_vs_{REFERENCE}")
        vs = f"{p['diff']:+.1f} ± {p['diff_se']:.1f}" if p and abs(p["diff"]) < 1e6 else \
            (f"{p['diff']:+.3g}" if p else "")
        lines.append(f"| `{r.name}` {r.label} | {paper} | {_cell(e)} | {parts} | {vs} | "
                     f"{_budget(e)} |")
    lines += ["", BLEW_UP_NOTE, "", "## Goals", "", *goal_lines(sc, entries, rows), ""]
    lines += _diverged_notes({sc: entries}, rows)
    return "\n".join(lines) + "\n"


def render_table3(store: dict) -> str:
    rows = plan.table3_rows()
    head = "| row | " + " | ".join(SCALES) + " |"
    lines = ["# Table III: J per slot at the seven scales, ours (paper)", "",
             "Command: `python -m training.reproduce --table 3`. SPEC §2 metric (100 EVAL "
             "episodes, seed 0), ± standard error; the paper's value in parentheses. Every DRL "
             "row of this table uses LayerNorm, as in the paper.", "", head,
             "|---|" + "---:|" * len(SCALES)]
    for r in rows:
        cells = []
        for i, s in enumerate(SCALES):
            c = _cell(store.get(s, {}).get(r.name))
            if r.name in TABLE3:
                c += f" ({_num(TABLE3[r.name][i])})"
            cells.append(c)
        lines.append(f"| `{r.name}` | " + " | ".join(cells) + " |")
    lines += ["", BLEW_UP_NOTE, "", "Training budgets (episodes, wall time):", "",
              "| row | " + " | ".join(SCALES) + " |", "|---|" + "---|" * len(SCALES)]
    for r in rows:
        if r.trained:
            lines.append(f"| `{r.name}` | " + " | ".join(
                _budget(store.get(s, {}).get(r.name)) or "—" for s in SCALES) + " |")
    lines += ["", "## Goals", ""]
    for s in SCALES:
        lines += goal_lines(s, store.get(s, {}), rows)
    lines += ["", *_diverged_notes(store, rows), *rollout_lines()]
    return "\n".join(lines) + "\n"


def rollout_lines(results=None) -> list[str]:
    """The reference rows of the rollout expert (``docs/results/rollout-<scale>.json``, made
    by ``python -m sim.rollout``): an offline policy, not a controller."""
    import json

    from sim.paths import RESULTS

    found = []
    for s in SCALES:
        path = (results or RESULTS) / f"rollout-{s}.json"
        if path.exists():
            found.append((s, json.loads(path.read_text())))
    if not found:
        return []
    out = ["## Reference: policy improvement by rollout (offline, not a controller)", "",
           "Rollout over the base heuristic with the scenario's true channel chains "
           "(`sim/rollout.py`, docs/training.md): it does not fit in a slot and a deployed "
           "controller does not know the chains, so it is no row of the paper's table. J per "
           "slot on the EVAL episodes 0 … E − 1, seed 0, paired with its base on the same "
           "episodes; decision time is CPU time of one thread per plant-slot.", "",
           "| scale | base | E | base J | rollout J | paired (rollout − base) | ratio | "
           "decision | command |", "|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for s, r in found:
        p = r["paired"]
        out.append(f"| {s} | `{r['config']['base']}` | {r['episodes']} | "
                   f"{_num(r['base']['J'], r['base']['J_se'])} | "
                   f"{_num(r['rollout']['J'], r['rollout']['J_se'])} | {p['diff']:+.2f} ± "
                   f"{p['diff_se']:.2f} | {p['ratio']:.3f} | {r['decision_ms']:.0f} ms | "
                   f"`{r['command']}` |")
    return out + [""]


def _diverged_notes(store: dict, rows: list[Row]) -> list[str]:
    out = []
    for s, entries in store.items():
        for r in rows:
            e = entries.get(r.name)
            if e and e.get("status") == "diverged":
                out.append(f"- {s} `{r.name}` diverged (the divergence guard stopped it at "
                           f"episode {e['episodes_trained']}, running J "
                           f"{e['last_running_J']:.3g}); tried: `{e['command']}`.")
    return (["## Rows that did not converge", "", *out, ""]) if out else []

