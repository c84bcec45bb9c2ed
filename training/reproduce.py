"""Reproduce the paper's Tables II and III and its Figure 4.

``python -m training.reproduce --table 2 | --table 3 | --figure 4 [--jobs 2] [--no-train]``

Every row of a table is a *plan entry*: a policy that needs no training (evaluated
by name), or a ``python -m training.train`` command with its episode budget. The
command is the row's identity: a row whose result in ``docs/results/table{2,3}.json``
was made by the same command is kept; otherwise its run directory
(``runs/reproduce/<scenario>/<row>-<hash of the command>``) is trained, resumed from its
checkpoint, or — when it already holds the exported actor — only evaluated. Every row
is evaluated with the SPEC §2 metric (100 EVAL episodes, seed 0, deterministic) from
its exported ONNX file, with the paired difference to ``sa_aoi+sa_lqr`` on the same
episodes. A run that stops on the divergence guard is a row "diverged at episode E".
Results are written after every row, so an interrupted reproduction loses no finished
row; the next call trains only what is missing. The GCA actor of a scale is shipped as
``models/gca-<scenario>.onnx`` when no model is shipped there yet.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import fcntl
import hashlib
import json
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from sim.env import TRAIN
from sim.evaluate import evaluate, evaluate_policy, loss_rates_for, paired
from sim.onnx_policy import OnnxPolicy
from sim.paper import SCALES, TABLE2, TABLE3
from sim.paths import MODELS, RESULTS, ROOT, scenario_path
from wncs.scenario import load

from .config import TrainConfig
from .export import git_commit
from .train import config_from_args, parse_args

EPISODES, SEED = 100, 0  # SPEC §2 evaluation
REFERENCE = "sa_aoi+sa_lqr"

GCA_V1 = ("--algo", "gca", "--preset", "improved", "--teacher", "auto", "--com-prior",
          "--voi-feature", "--bc-log", "--bc-pretrain-steps", "12000", "--bc-early-stop", "2000")
"""The earlier GCA command (teachers sa_aoi and voi); the Table II ablations change it."""
GCA = (*GCA_V1, "--teachers", "sa_aoi", "voi", "alt_aoi")
"""GCA-DRL as this project trains it (docs/training.md): warm start from the best of three
heuristics on held-out TRAIN episodes, the scheduling branch a correction of its matching
weights; with the alt_aoi teacher the control branch commands for the actuator set the
prior schedules, which the graph computes."""
GCA_EPISODES = 2000
GCA_EPISODES_LARGE = 1200
"""Warm-started runs flatten early: at L10-N10-M10 the validation J of the prior-started
run moved by 1 % between episodes 1,120 and 3,000 (docs/training.md); scales with more
than 25 devices cost 2–4× as much per episode and train 1,200."""
BASELINE_EPISODES = 1500
"""DRL baselines train half the paper's 3,000 episodes (paper preset); their curves show
where they stand (docs/results/figure4.png)."""
BASELINE_EPISODES_SCALES = 400
"""Table III's DRL baselines at the scales other than L5-N5-M5: at L5-N5-M5 every one of
them had settled by episode 300 of 1,500 (vanilla-TD3 control diverged before episode 150,
single TD3 flat from episode 270, TD3 priority rising or oscillating from the start; the
curves in docs/results/curves/), and a scale costs up to 4× as much per episode."""


@dataclass(frozen=True)
class Row:
    """One row of a table: ``name`` (SPEC §3 policy or ablation name), ``label`` (the
    paper's wording), ``args`` (training.train arguments; empty: evaluated by name),
    ``episodes`` (training budget) and whether the paper has this row."""

    name: str
    label: str
    args: tuple = ()
    episodes: int = 0
    paper: bool = True

    @property
    def trained(self) -> bool:
        return bool(self.args)

    def command(self, scenario: str) -> list[str]:
        return ["python", "-m", "training.train", "--scenario", f"scenarios/{scenario}.json",
                *self.args, "--episodes", str(self.episodes), "--seed", "0"]

    def config(self, scenario: str, out: str = "x"):
        """The TrainConfig its command makes (the row's identity, field by field)."""
        return config_from_args(parse_args(self.command(scenario)[3:] + ["--out", str(out)]))

    def key(self, scenario: str) -> str:
        return hashlib.sha256(" ".join(self.command(scenario)).encode()).hexdigest()[:8]


SCHED_LABEL = {"random": "Random", "round_robin": "Round-robin", "persistent": "Persistent",
               "csi_greedy": "CSI-based greedy", "aoi_greedy": "AoI-based greedy"}


def _baseline(name: str, label: str, *args: str, episodes: int = BASELINE_EPISODES) -> Row:
    return Row(name, label, ("--preset", "paper", *args), episodes)


def _td3_prio(controller: str, label: str, episodes: int = BASELINE_EPISODES) -> Row:
    return _baseline(f"td3_prio+{controller.replace('td3', 'td3_ctrl')}", label,
                     "--algo", "td3_prio", "--controller", controller, episodes=episodes)


def _single(mapping: str, label: str, episodes: int = BASELINE_EPISODES) -> Row:
    return _baseline(f"single_td3_{mapping}", label, "--algo", "single_td3", "--mapping", mapping,
                     episodes=episodes)


def _gca(name: str = "gca", label: str = "GCA-DRL", *extra: str, paper: bool = True,
         episodes: int = GCA_EPISODES, base: tuple = GCA) -> Row:
    return Row(name, label, (*base, *extra), episodes, paper)


def _ablation(name: str, label: str, *extra: str) -> Row:
    """GCA_V1 plus one change: at L5-N5-M5 both GCA commands pick the voi teacher."""
    return _gca(name, label, *extra, paper=False, base=GCA_V1)


def devices(scenario: str) -> int:
    _, n, m = (int(p[1:]) for p in scenario.split("-"))
    return n + m


def _td3_ctrl(scheduler: str, layernorm: bool = False, episodes: int = BASELINE_EPISODES) -> Row:
    args = ["--algo", "td3_ctrl", "--scheduler", scheduler]
    if layernorm:
        args.append("--layernorm")
    return _baseline(f"{scheduler}+td3_ctrl",
                     f"{SCHED_LABEL[scheduler]} + Vanilla TD3{' (LayerNorm)' if layernorm else ''}",
                     *args, episodes=episodes)


def references() -> list[Row]:
    return [Row(REFERENCE, "Success-aware AoI + schedule-aware LQR (ours)", paper=False),
            Row("voi+sa_lqr", "Value of information + schedule-aware LQR (ours)", paper=False),
            Row("alt_aoi+sa_lqr", "Success-aware AoI, actuators taking turns + schedule-aware "
                "LQR (ours)", paper=False),
            Row("oracle", "No contention + LQR (floor)", paper=False)]


def table2_rows() -> list[Row]:
    rows = []
    for s in ("random", "round_robin", "persistent", "csi_greedy", "aoi_greedy"):
        rows += [Row(f"{s}+modified_lqr", f"{SCHED_LABEL[s]} + Modified LQR"),
                 Row(f"{s}+lqr", f"{SCHED_LABEL[s]} + Standard LQR"), _td3_ctrl(s)]
    rows += [_td3_prio("lqr", "TD3 (priority) + Standard LQR"),
             _td3_prio("modified_lqr", "TD3 (priority) + Modified LQR"),
             _td3_prio("td3", "TD3 (priority) + Vanilla TD3"),
             _single("round", "Single TD3 (rounded-off mapping)"),
             _single("thresh", "Single TD3 (threshold mapping)"),
             _single("prio", "Single TD3 (priority mapping)"),
             _gca()]
    rows += [_ablation("gca_v1", "GCA-DRL, teachers sa_aoi and voi (the ablations' base)"),
             _ablation("gca_no_layernorm", "GCA-DRL without LayerNorm", "--no-layernorm"),
             _ablation("gca_no_partial_gradient", "GCA-DRL without partial policy gradient",
                       "--no-partial-gradient"),
             _ablation("gca_kappa_gain", "GCA-DRL, κ = raw gain", "--knowledge", "gain"),
             _ablation("gca_kappa_log_gain", "GCA-DRL, κ = log-gain", "--knowledge", "log-gain"),
             _ablation("gca_kappa_none", "GCA-DRL, κ = none", "--knowledge", "none"),
             _ablation("gca_no_cascade", "GCA-DRL without cascade", "--no-cascade"),
             _ablation("gca_imitation_only", "GCA-DRL with the Q term off (imitation only)",
                       "--q-weight", "0")]
    return rows + references()


def table3_rows(scenario: str = "L5-N5-M5") -> list[Row]:
    """Table III's rows at one scale; the paper trains every DRL row with LayerNorm here."""
    ep = GCA_EPISODES if devices(scenario) <= 25 else GCA_EPISODES_LARGE
    bl = BASELINE_EPISODES if scenario == "L5-N5-M5" else BASELINE_EPISODES_SCALES
    return [Row("aoi_greedy+lqr", "AoI-based greedy + Standard LQR"),
            _td3_ctrl("aoi_greedy", layernorm=True, episodes=bl),
            _td3_prio("lqr", "TD3 (priority) + Standard LQR", episodes=bl),
            _td3_prio("td3", "TD3 (priority) + Vanilla TD3", episodes=bl),
            _single("prio", "Single TD3 (priority mapping)", episodes=bl),
            _gca(episodes=ep), *references()]


FIGURE4 = ("gca", "td3_prio+td3_ctrl", "single_td3_round", "single_td3_thresh", "single_td3_prio")
"""The paper's five codesign methods of Figure 4 (dual TD3 = TD3 priority + vanilla TD3)."""

TRAIN_ORDER = ("gca",)  # trained first: the rows the goals are about


def plan(table: int, scales) -> list[tuple[str, Row]]:
    if table == 2:
        return [("L5-N5-M5", r) for r in table2_rows()]
    return [(s, r) for s in scales for r in table3_rows(s)]


# ---------------------------------------------------------------- result store
def table_path(table: int, suffix: str = ".json") -> Path:
    return RESULTS / f"table{table}{suffix}"


def load_table(table: int) -> dict:
    p = table_path(table)
    return json.loads(p.read_text()) if p.exists() else {}


def save_json(path: Path, data: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=1) + "\n")
    tmp.replace(path)


@contextlib.contextmanager
def locked(path: Path):
    """An exclusive advisory lock beside ``path`` (reload, change one row, write)."""
    with open(path.with_suffix(".lock"), "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def cached(stores: list[dict], scenario: str, row: Row, command: str | None) -> dict | None:
    """A finished result of this row made by the same command, from any table."""
    for store in stores:
        e = store.get(scenario, {}).get(row.name)
        if e and e.get("status") in ("ok", "diverged", "not converged") and \
                e.get("command") == command:
            return e
    return None


# ---------------------------------------------------------------- evaluation
class Evaluator:
    """SPEC §2 evaluation of rows of one scenario, paired with sa_aoi+sa_lqr."""

    def __init__(self, scenario: str):
        self.sc = load(scenario_path(scenario))
        self.loss_rates, _ = loss_rates_for(self.sc)
        self._named: dict[str, dict] = {}

    def named(self, name: str) -> dict:
        """The raw evaluation of a policy by name (per-episode costs kept for pairing)."""
        if name not in self._named:
            self._named[name] = evaluate(self.sc, name, EPISODES, SEED, self.loss_rates)
        return self._named[name]

    def reference(self) -> dict:
        return self.named(REFERENCE)

    def entry(self, r: dict) -> dict:
        if r.get("J") is None:
            return {"J": None, "status": "not converged", "info": r.get("info")}
        e = {"J": r["J"], "J_se": r["J_se"], "J_true": r["J_true"], "parts": r["parts"],
             "status": "ok"}
        e[f"paired_vs_{REFERENCE}"] = paired(r, self.reference())
        return e

    def by_name(self, name: str) -> dict:
        r = self.reference() if name == REFERENCE else \
            evaluate(self.sc, name, EPISODES, SEED, self.loss_rates)
        e = self.entry(r)
        e.update({"episodes_trained": 0, "wall_s": 0.0})
        return e

    def model(self, name: str, path: Path, teacher: str | None = None) -> dict:
        """A trained row; with ``teacher`` also paired with ``<teacher>+sa_lqr``."""
        r = evaluate(self.sc, name, EPISODES, SEED, policy=OnnxPolicy(path, self.sc))
        e = self.entry(r)
        if teacher and r.get("J") is not None:
            e["paired_vs_teacher"] = paired(r, self.named(f"{teacher}+sa_lqr"))
        return e


# ---------------------------------------------------------------- training runs
@dataclass
class Job:
    scenario: str
    row: Row
    out: Path
    proc: subprocess.Popen | None = None


def run_dir(root: Path, scenario: str, row: Row) -> Path:
    return root / scenario / f"{row.name}-{row.key(scenario)}"


def same_config(have: dict, want: dict, skip=("threads",)) -> bool:
    """Equal configurations; a field the stored one predates counts at its default."""
    default = TrainConfig().to_dict()
    return all(have.get(k, default.get(k)) == v for k, v in want.items() if k not in skip)


def in_use(out: Path) -> bool:
    """A training process holds the run directory's lock."""
    p = out / "run.lock"
    if not p.exists():
        return False
    with open(p) as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(f, fcntl.LOCK_UN)
    return False


def run_state(out: Path, row: Row, scenario: str) -> str:
    """new | running (another process trains it) | partial | done | diverged | foreign
    (a directory made by another configuration)."""
    if not out.exists():
        return "new"
    if in_use(out):
        return "running"
    if (out / "config.json").exists():
        want = row.config(scenario, out)
        have = json.loads((out / "config.json").read_text())
        if not same_config(have, want.to_dict()):
            return "foreign"
    if (out / "eval.json").exists() and (out / "actor.onnx").exists():
        return "done"
    log = out / "train.log"
    if log.exists() and "training diverged" in log.read_text():
        return "diverged"
    return "partial" if (out / "checkpoint.pt").exists() else "new"


def start(job: Job, threads: int) -> None:
    job.out.mkdir(parents=True, exist_ok=True)
    argv = [sys.executable, *job.row.command(job.scenario)[1:], "--out", str(job.out),
            "--no-progress", "--threads", str(threads)]
    if (job.out / "checkpoint.pt").exists():
        argv.append("--resume")
    stdout = open(job.out / "stdout.log", "a")
    job.proc = subprocess.Popen(argv, stdout=stdout, stderr=subprocess.STDOUT, cwd=ROOT)
    print(f"[train] {job.scenario} {job.row.name}: {shlex.join(argv[1:])}", flush=True)


def curve_rows(out: Path) -> list[dict]:
    p = out / "curve.csv"
    if not p.exists():
        return []
    with open(p) as f:
        return list(csv.DictReader(f))


def keep_curve(scenario: str, row: Row, out: Path) -> None:
    """Copy the learning curve into docs/results/curves/ (Figure 4 reads it from there)."""
    src = out / "curve.csv"
    if src.exists():
        dst = RESULTS / "curves" / f"{scenario}-{row.name}.csv"
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(src, dst)


def collect(ev: Evaluator, scenario: str, row: Row, out: Path, ship: bool) -> dict:
    """The table entry of a finished (or diverged) run directory."""
    state = run_state(out, row, scenario)
    keep_curve(scenario, row, out)
    base = {"command": " ".join(row.command(scenario)), "commit": git_commit(ROOT)}
    if state == "diverged":
        rows = curve_rows(out)
        last = rows[-1] if rows else {}
        return {**base, "J": None, "status": "diverged",
                "episodes_trained": int(last.get("episode", 0)),
                "wall_s": float(last.get("wall_s", 0.0)),
                "last_running_J": float(last.get("running_J", "nan"))}
    report = json.loads((out / "eval.json").read_text())
    made_by = OnnxPolicy(out / "actor.onnx", ev.sc).meta.get("git_commit")
    if made_by:  # the commit the actor was trained and exported at
        base["commit"] = made_by
    e = {**base, **ev.model(row.name, out / "actor.onnx", report.get("teacher")),
         "episodes_trained": report["episodes_trained"], "wall_s": report["wall_s"],
         "updates": report.get("updates")}
    if report.get("teacher"):
        e["teacher"] = report["teacher"]
    if report.get("best_val"):
        e["selected_episode"] = report["best_val"]["episode"]
        e["selected_val_J"] = report["best_val"]["J"]
    if row.name == "gca" and ship:
        e.update(ship_actor(ev.sc, out / "actor.onnx", MODELS / f"gca-{scenario}.onnx"))
    return e


def ship_actor(sc, new: Path, dst: Path) -> dict:
    """Copy ``new`` to ``dst`` when nothing is shipped there, or when it is at least as good
    as the shipped actor on the held-out TRAIN episodes of :func:`ship_check` (paired mean
    ≤ 0: a tie — the same decisions, other metadata — ships the table's own run)."""
    e = {}
    if dst.exists() and dst.read_bytes() != new.read_bytes():
        e["ship_check"] = ship_check(sc, dst, new)
        if e["ship_check"]["diff"] <= 0:
            dst.unlink()
    if not dst.exists():
        shutil.copyfile(new, dst)
        print(f"[ship] {dst.name}", flush=True)
    e["shipped"] = dst.read_bytes() == new.read_bytes()
    return e


SHIP_EPISODE0, SHIP_EPISODES = 3_001_000, 500
"""Held-out TRAIN-purpose episodes that decide whether a new actor replaces the shipped one
(no training run, teacher choice or validation uses them; never the EVAL seeds)."""


def ship_check(sc, shipped: Path, new: Path) -> dict:
    """The new actor's J minus the shipped one's on the same held-out TRAIN episodes."""
    a, b = (evaluate_policy(sc, OnnxPolicy(p, sc), SHIP_EPISODES, SEED, purpose=TRAIN,
                            episode0=SHIP_EPISODE0) for p in (shipped, new))
    d = paired(b, a)
    return {"episodes": SHIP_EPISODES, "episode0": SHIP_EPISODE0, "shipped_J": a["J"],
            "new_J": b["J"], "diff": d["diff"], "diff_se": d["diff_se"]}


def shipped_gca(ev: Evaluator, scenario: str, row: Row) -> dict | None:
    """The shipped actor as the gca row when it was made by this row's command."""
    path = MODELS / f"gca-{scenario}.onnx"
    if not path.exists():
        return None
    pol = OnnxPolicy(path, ev.sc)
    cfg = json.loads(pol.meta.get("config", "{}"))
    want = row.config(scenario).to_dict()
    if not same_config(cfg, want, skip=("threads", "episodes")):
        return None
    wall = pol.meta.get("wall_s")
    if wall is None:  # models exported before wall_s was in the metadata
        tr = RESULTS / f"training-{scenario}.json"
        wall = json.loads(tr.read_text()).get(scenario, {}).get("gca", {}).get("wall_s") \
            if tr.exists() else None
    e = {"command": " ".join(row.command(scenario)), "commit": pol.meta.get("git_commit"),
         **ev.model(row.name, path), "episodes_trained": int(pol.meta.get("episodes", 0)),
         "wall_s": None if wall is None else float(wall), "shipped": True}
    if pol.meta.get("teacher") or cfg.get("teacher") in ("sa_aoi", "voi"):
        e["teacher"] = pol.meta.get("teacher") or cfg["teacher"]
    return e


# ---------------------------------------------------------------- rendering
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
    rows = table2_rows()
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
    rows = table3_rows()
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
    lines += ["", *_diverged_notes(store, rows)]
    return "\n".join(lines) + "\n"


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


def figure4(path: Path) -> Path | None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    n = 0
    for name in FIGURE4:
        p = RESULTS / "curves" / f"L5-N5-M5-{name}.csv"
        label = name
        if not p.exists() and name == "gca" and (RESULTS / "gca-L5-N5-M5-curve.csv").exists():
            p, label = RESULTS / "gca-L5-N5-M5-curve.csv", "gca (shipped actor's run)"
        if not p.exists():
            continue
        with open(p) as f:
            rows = list(csv.DictReader(f))
        ep = [int(r["episode"]) for r in rows]
        J = [float(r["running_J"]) for r in rows]
        ax.semilogy(ep, J, label=label)
        n += 1
    if not n:
        plt.close(fig)
        return None
    ax.set_xlabel("training episode")
    ax.set_ylabel("J per slot (running mean of training episodes)")
    ax.set_title("Figure 4: codesign methods during training, L5-N5-M5")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ---------------------------------------------------------------- the driver
def reproduce(table: int, scales, jobs: int, train: bool, only: set | None, runs: Path,
              force: bool, threads: int) -> int:
    store = load_table(table)
    other = load_table(5 - table) if table in (2, 3) else {}
    todo = [(s, r) for s, r in plan(table, scales) if not only or r.name in only]
    evs: dict[str, Evaluator] = {}

    def ev(s):
        if s not in evs:
            evs[s] = Evaluator(s)
        return evs[s]

    def put(s, r, e):
        nonlocal store
        with locked(table_path(table)):  # another reproduction may write the same table
            store = load_table(table)
            store.setdefault(s, {})[r.name] = {"label": r.label, **e}
            save_json(table_path(table), store)
        table_path(table, ".md").write_text(render_table2(store) if table == 2
                                            else render_table3(store))
        print(f"[row] {s} {r.name}: {_cell(store[s][r.name])}", flush=True)

    queue: list[Job] = []
    for s, r in todo:
        cmd = " ".join(r.command(s)) if r.trained else None
        hit = None if force else cached([store, other], s, r, cmd)
        if hit is not None:
            if store.get(s, {}).get(r.name) is not hit:
                put(s, r, {k: v for k, v in hit.items() if k != "label"})
            continue
        if not r.trained:
            put(s, r, ev(s).by_name(r.name))
            continue
        out = run_dir(runs, s, r)
        state = run_state(out, r, s)
        if state == "foreign":
            print(f"[skip] {out} holds a run of another configuration; move it away",
                  file=sys.stderr)
            continue
        if state == "running":
            print(f"[skip] {s} {r.name}: another process is training {out}", flush=True)
            continue
        if state in ("done", "diverged"):
            put(s, r, collect(ev(s), s, r, out, ship=True))
            continue
        if r.name == "gca" and state == "new":
            e = shipped_gca(ev(s), s, r)
            if e is not None:
                put(s, r, e)
                continue
        queue.append(Job(s, r, out))
    order = list(scales) if table == 3 else list(SCALES)
    queue.sort(key=lambda j: (j.row.name not in TRAIN_ORDER, order.index(j.scenario)))
    if queue and not train:
        print(f"{len(queue)} rows need training (--no-train): "
              + ", ".join(f"{j.scenario}/{j.row.name}" for j in queue))
        return 0
    running: list[Job] = []
    failed = 0
    while queue or running:
        while queue and len(running) < jobs:
            job = queue.pop(0)
            start(job, threads)
            running.append(job)
        time.sleep(5)
        for job in [j for j in running if j.proc.poll() is not None]:
            running.remove(job)
            rc = job.proc.returncode
            state = run_state(job.out, job.row, job.scenario)
            if state in ("done", "diverged"):
                put(job.scenario, job.row, collect(ev(job.scenario), job.scenario, job.row,
                                                   job.out, ship=True))
            else:
                failed += 1
                print(f"[fail] {job.scenario} {job.row.name}: exit status {rc}; see "
                      f"{job.out / 'stdout.log'}", file=sys.stderr)
    return 1 if failed else 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.reproduce", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--table", type=int, choices=[2, 3])
    p.add_argument("--figure", type=int, choices=[4])
    p.add_argument("--scales", nargs="+", choices=SCALES, default=list(SCALES),
                   help="Table III scales, trained in this order (default: all seven)")
    p.add_argument("--rows", nargs="+", help="only these rows (names as in the table)")
    p.add_argument("--jobs", type=int, default=1, help="training runs side by side")
    p.add_argument("--threads", type=int, default=1, help="torch threads per training run")
    p.add_argument("--no-train", action="store_true",
                   help="evaluate and write what exists; list the rows that need training")
    p.add_argument("--force", action="store_true",
                   help="re-evaluate rows whose stored result was made by the same command")
    p.add_argument("--runs", type=Path, default=ROOT / "runs" / "reproduce")
    a = p.parse_args(argv)
    if a.table is None and a.figure is None:
        p.error("give --table 2, --table 3 or --figure 4")
    rc = 0
    if a.table:
        known = {r.name for r in (table2_rows() if a.table == 2 else table3_rows())}
        if a.rows and not set(a.rows) <= known:
            p.error(f"unknown rows {sorted(set(a.rows) - known)}; rows: {', '.join(sorted(known))}")
        rc = reproduce(a.table, a.scales, a.jobs, not a.no_train, set(a.rows or ()), a.runs,
                       a.force, a.threads)
    if a.figure:
        if not a.no_train and a.table is None:
            rc |= reproduce(2, ["L5-N5-M5"], a.jobs, True, set(FIGURE4), a.runs, a.force,
                            a.threads)
        path = figure4(RESULTS / "figure4.png")
        print(f"wrote {path.relative_to(ROOT)}" if path else
              "no learning curves yet: train the Figure 4 rows first")
    return rc


if __name__ == "__main__":
    sys.exit(main())
