"""Turning a row into a table entry: train it (a subprocess per run), evaluate it (SPEC §2,
paired with sa_aoi+sa_lqr and the teacher), and ship a scale's GCA actor when it is at
least as good as the shipped one on held-out episodes.
"""

from __future__ import annotations

import csv
import fcntl
import json
import shlex
import shutil
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

from sim.env import TRAIN
from sim.evaluate import evaluate, evaluate_policy, loss_rates_for, paired
from sim.onnx_policy import OnnxPolicy
from sim.paths import MODELS, ROOT, scenario_path
from wncs.scenario import load

from ..export import git_commit
from . import store
from .plan import EPISODES, REFERENCE, SEED, Row
from .store import same_config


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


@dataclass
class Job:
    scenario: str
    row: Row
    out: Path
    proc: subprocess.Popen | None = None


def run_dir(root: Path, scenario: str, row: Row) -> Path:
    return root / scenario / f"{row.name}-{row.key(scenario)}"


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
        dst = store.curve_path(scenario, row.name)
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
        tr = store.RESULTS / f"training-{scenario}.json"
        wall = json.loads(tr.read_text()).get(scenario, {}).get("gca", {}).get("wall_s") \
            if tr.exists() else None
    e = {"command": " ".join(row.command(scenario)), "commit": pol.meta.get("git_commit"),
         **ev.model(row.name, path), "episodes_trained": int(pol.meta.get("episodes", 0)),
         "wall_s": None if wall is None else float(wall), "shipped": True}
    if pol.meta.get("teacher") or cfg.get("teacher") in ("sa_aoi", "voi"):
        e["teacher"] = pol.meta.get("teacher") or cfg["teacher"]
    return e

