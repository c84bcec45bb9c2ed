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
import sys
import time
from pathlib import Path

from sim.paper import SCALES
from sim.paths import ROOT

from . import plan as planning
from . import render, runner, store
from .plan import FIGURE4, TRAIN_ORDER
from .plots import figure4


def _markdown(table: int, results: dict) -> str:
    return render.render_table2(results) if table == 2 else render.render_table3(results)


def reproduce(table: int, scales, jobs: int, train: bool, only: set | None, runs: Path,
              force: bool, threads: int) -> int:
    results = store.load_table(table)
    other = store.load_table(5 - table) if table in (2, 3) else {}
    todo = [(s, r) for s, r in planning.plan(table, scales) if not only or r.name in only]
    evs: dict[str, runner.Evaluator] = {}

    def ev(s):
        if s not in evs:
            evs[s] = runner.Evaluator(s)
        return evs[s]

    def put(s, r, e):
        nonlocal results
        path = store.table_path(table)
        with store.locked(path):  # another reproduction may write the same table
            results = store.load_table(table)
            results.setdefault(s, {})[r.name] = {"label": r.label, **e}
            store.save_json(path, results)
        store.table_path(table, ".md").write_text(_markdown(table, results))
        print(f"[row] {s} {r.name}: {render._cell(results[s][r.name])}", flush=True)

    queue: list[runner.Job] = []
    for s, r in todo:
        cmd = " ".join(r.command(s)) if r.trained else None
        hit = None if force else store.cached([results, other], s, r, cmd)
        if hit is not None:
            if results.get(s, {}).get(r.name) is not hit:
                put(s, r, {k: v for k, v in hit.items() if k != "label"})
            continue
        if not r.trained:
            put(s, r, ev(s).by_name(r.name))
            continue
        out = runner.run_dir(runs, s, r)
        state = runner.run_state(out, r, s)
        if state == "foreign":
            print(f"[skip] {out} holds a run of another configuration; move it away",
                  file=sys.stderr)
            continue
        if state == "running":
            print(f"[skip] {s} {r.name}: another process is training {out}", flush=True)
            continue
        if state in ("done", "diverged"):
            put(s, r, runner.collect(ev(s), s, r, out, ship=True))
            continue
        if r.name == "gca" and state == "new":
            e = runner.shipped_gca(ev(s), s, r)
            if e is not None:
                put(s, r, e)
                continue
        queue.append(runner.Job(s, r, out))
    # the Markdown follows the stored results even when every row was kept (it also shows
    # files beside the table JSON: the rollout reference rows)
    store.table_path(table, ".md").write_text(_markdown(table, store.load_table(table)))
    order = list(scales) if table == 3 else list(SCALES)
    queue.sort(key=lambda j: (j.row.name not in TRAIN_ORDER, order.index(j.scenario)))
    if queue and not train:
        print(f"{len(queue)} rows need training (--no-train): "
              + ", ".join(f"{j.scenario}/{j.row.name}" for j in queue))
        return 0
    running: list[runner.Job] = []
    failed = 0
    while queue or running:
        while queue and len(running) < jobs:
            job = queue.pop(0)
            runner.start(job, threads)
            running.append(job)
        time.sleep(5)
        for job in [j for j in running if j.proc.poll() is not None]:
            running.remove(job)
            rc = job.proc.returncode
            state = runner.run_state(job.out, job.row, job.scenario)
            if state in ("done", "diverged"):
                put(job.scenario, job.row, runner.collect(ev(job.scenario), job.scenario,
                                                          job.row, job.out, ship=True))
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
        rows = planning.table2_rows() if a.table == 2 else planning.table3_rows()
        known = {r.name for r in rows}
        if a.rows and not set(a.rows) <= known:
            p.error(f"unknown rows {sorted(set(a.rows) - known)}; rows: {', '.join(sorted(known))}")
        rc = reproduce(a.table, a.scales, a.jobs, not a.no_train, set(a.rows or ()), a.runs,
                       a.force, a.threads)
    if a.figure:
        if not a.no_train and a.table is None:
            rc |= reproduce(2, ["L5-N5-M5"], a.jobs, True, set(FIGURE4), a.runs, a.force,
                            a.threads)
        path = figure4(store.RESULTS / "figure4.png")
        print(f"wrote {path.relative_to(ROOT)}" if path else
              "no learning curves yet: train the Figure 4 rows first")
    return rc
