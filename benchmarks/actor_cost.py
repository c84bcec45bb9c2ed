"""Cost of one actor call: each shipped graph against the graph it was re-exported from.

For every ``models/gca-*.onnx`` (or ``--models``), in one process: the median and p99 of
one onnxruntime run (B = 1, one intra-op thread, ORT_SEQUENTIAL, the default graph
optimisation, ``session.run`` on preallocated float32 feeds) of the old graph, the new
graph and the unit — a fixed 95→300→200→100→55 MLP (Gemm, Relu; random weights, seed 0)
— called in turn on the same states, so that all three see the same machine; then the
same inside a loop that touches ``--touch-mb`` of memory between calls, as a service's
slot does between two actor calls. Node counts: in the file, and run per call (after
onnxruntime's graph optimisation). The old graph is the file named by the new one's
``reexported_from_sha256``, found in the repository's history (or ``--old DIR``).

With ``--reexport`` the JSON reports of ``python -m training.reexport OLD --out NEW
--measure [--measure-episodes E]`` (J of old, new and the float64 actor, paired, and the
schedules) join the result, and ``--md`` renders the page docs/results/actor-reexport.md.

    python benchmarks/actor_cost.py [--models M.onnx ...] [--old DIR] [--runs 3000]
        [--touch-mb 4] [--reexport REPORT.json ...] [--json out.json] [--md out.md]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import onnx
import onnxruntime as ort
from onnx import TensorProto, helper, numpy_helper

ROOT = Path(__file__).resolve().parents[1]
UNIT = (95, 300, 200, 100, 55)


def session(model) -> ort.InferenceSession:
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    src = model.SerializeToString() if isinstance(model, onnx.ModelProto) else str(model)
    return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])


def unit_mlp(seed: int = 0) -> onnx.ModelProto:
    """The unit of the step-latency goals: a 95→300→200→100→55 Gemm/Relu MLP."""
    rng = np.random.default_rng(seed)
    nodes, inits, x = [], [], "x"
    for i, (n_in, n_out) in enumerate(zip(UNIT[:-1], UNIT[1:], strict=True)):
        inits += [numpy_helper.from_array(
            rng.normal(0, n_in ** -0.5, (n_out, n_in)).astype(np.float32), f"W{i}"),
            numpy_helper.from_array(np.zeros(n_out, np.float32), f"b{i}")]
        nodes.append(helper.make_node("Gemm", [x, f"W{i}", f"b{i}"], [f"h{i}"], transB=1))
        x = f"h{i}"
        if i < len(UNIT) - 2:
            nodes.append(helper.make_node("Relu", [x], [f"r{i}"]))
            x = f"r{i}"
    nodes[-1].output[0] = "y"
    f = TensorProto.FLOAT
    graph = helper.make_graph(nodes, "unit", [helper.make_tensor_value_info("x", f, ["B", 95])],
                              [helper.make_tensor_value_info("y", f, ["B", 55])], inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    return model


def node_counts(model) -> dict:
    """Nodes in the file and nodes onnxruntime runs after its graph optimisation."""
    m = model if isinstance(model, onnx.ModelProto) else onnx.load(str(model))
    with tempfile.TemporaryDirectory() as tmp:
        opts = ort.SessionOptions()
        opts.optimized_model_filepath = str(Path(tmp) / "run.onnx")
        opts.log_severity_level = 3
        ort.InferenceSession(m.SerializeToString(), opts, providers=["CPUExecutionProvider"])
        run = len(onnx.load(opts.optimized_model_filepath).graph.node)
    return {"file": len(m.graph.node), "run": run}


def old_graph(path: Path, old_dir: Path | None, tmp: Path) -> Path | None:
    """The file ``path`` was re-exported from (by its sha256), from ``old_dir`` or git."""
    meta = {p.key: p.value for p in onnx.load(str(path), load_external_data=False)
            .metadata_props}
    want = meta.get("reexported_from_sha256")
    if want is None:
        return None
    if old_dir is not None:
        for p in sorted(old_dir.glob("*.onnx")):
            if hashlib.sha256(p.read_bytes()).hexdigest() == want:
                return p
        return None
    rel = path.resolve().relative_to(ROOT)
    try:
        revs = subprocess.run(["git", "log", "--format=%H", "--", str(rel)], cwd=ROOT,
                              capture_output=True, text=True, check=True).stdout.split()
        for rev in revs:
            blob = subprocess.run(["git", "show", f"{rev}:{rel}"], cwd=ROOT,
                                  capture_output=True, check=True).stdout
            if hashlib.sha256(blob).hexdigest() == want:
                out = tmp / f"{path.stem}-old.onnx"
                out.write_bytes(blob)
                return out
    except (OSError, subprocess.CalledProcessError):
        return None
    return None


def states(sess: ort.InferenceSession, n: int = 64, seed: int = 0) -> list[dict]:
    """B = 1 feeds: x̂ ~ N(0, 1), P = R Rᵀ / K, u ~ N(0, 1), CSI at the ten gain decades,
    AoI 0–8 (float32)."""
    rng = np.random.default_rng(seed)
    shapes = {i.name: [d for d in i.shape[1:]] for i in sess.get_inputs()}
    out = []
    for _ in range(n):
        f = {}
        for name, shp in shapes.items():
            if name == "P":
                R = rng.standard_normal(shp)
                f[name] = (R @ R.T / shp[0])[None]
            elif name == "csi":
                f[name] = (10.0 ** rng.integers(-10, 0, shp))[None]
            elif name == "aoi":
                f[name] = rng.integers(0, 9, shp)[None]
            else:
                f[name] = rng.standard_normal(shp)[None]
        out.append({k: v.astype(np.float32) for k, v in f.items()})
    return out


def timed(sessions: dict, feeds: dict, runs: int, warmup: int, touch: np.ndarray | None):
    """Per-call times (µs) of each session, called in turn; ``touch`` is rewritten before
    every call (cold caches)."""
    times = {k: np.empty(runs) for k in sessions}
    for i in range(warmup + runs):
        for k, s in sessions.items():
            f = feeds[k][i % len(feeds[k])]
            if touch is not None:
                touch += 1
            t0 = time.perf_counter()
            s.run(None, f)
            dt = time.perf_counter() - t0
            if i >= warmup:
                times[k][i - warmup] = dt * 1e6
    return {k: {"median_us": float(np.median(t)), "p99_us": float(np.quantile(t, 0.99))}
            for k, t in times.items()}


def machine() -> str:
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in
                   Path("/proc/cpuinfo").read_text().splitlines() if line.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or platform.machine()
    return f"{cpu}, {os.cpu_count()} cores, {platform.system()}"


def scale(name: str) -> tuple:
    """gca-L10-N10-M10.onnx → (10, 10, 10): the scales in Table III's order."""
    return tuple(int(p[1:]) for p in Path(name).stem.split("-")[1:4])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, nargs="*",
                   default=sorted((ROOT / "models").glob("gca-*.onnx"), key=scale))
    p.add_argument("--old", type=Path, default=None,
                   help="a directory holding the old graphs (default: the git history)")
    p.add_argument("--runs", type=int, default=3000)
    p.add_argument("--cold-runs", type=int, default=1000)
    p.add_argument("--touch-mb", type=float, default=4.0)
    p.add_argument("--reexport", type=Path, nargs="*", default=[],
                   help="reports of python -m training.reexport ... --measure")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--md", type=Path, default=None)
    a = p.parse_args(argv)
    unit = session(unit_mlp())
    unit_feeds = [{"x": np.random.default_rng(i).standard_normal((1, 95)).astype(np.float32)}
                  for i in range(64)]
    touch = np.zeros(int(a.touch_mb * 2 ** 20), np.uint8)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for path in a.models:
            old = old_graph(path, a.old, Path(tmp))
            sess = {"unit": unit, "new": session(path)}
            if old is not None:
                sess["old"] = session(old)
            feeds = {"unit": unit_feeds, "new": states(sess["new"])}
            if old is not None:
                feeds["old"] = feeds["new"]
            row = {"model": path.name, "nodes": {"new": node_counts(path)},
                   "warm": timed(sess, feeds, a.runs, 200, None),
                   "cold": timed(sess, feeds, a.cold_runs, 50, touch)}
            if old is not None:
                row["nodes"]["old"] = node_counts(old)
            rows.append(row)
            print(_line(row), flush=True)
    res = {"machine": machine(),
           "onnxruntime": ort.__version__, "runs": a.runs, "cold_runs": a.cold_runs,
           "touch_mb": a.touch_mb, "unit": "95→300→200→100→55 Gemm/Relu MLP", "rows": rows}
    res["reexport"] = []
    for r in a.reexport:  # file names only: the reports name where they were run
        rep = json.loads(r.read_text())
        rep["model"], rep["out"] = Path(rep["model"]).name, Path(rep["out"]).name
        res["reexport"].append(rep)
    print(table(res))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    if a.md:
        a.md.write_text(page(res))
    return 0


def _line(row) -> str:
    w, c = row["warm"], row["cold"]
    old = w.get("old", {}).get("median_us", float("nan"))
    return (f"{row['model']}: old {old:.1f} µs, new {w['new']['median_us']:.1f} µs, "
            f"unit {w['unit']['median_us']:.1f} µs; cold new {c['new']['median_us']:.1f} µs")


def table(res) -> str:
    """Markdown: per model, nodes run, warm and cold median / p99 (µs), and × the unit."""
    head = ("| model | nodes run old → new | warm old | warm new | new / old | unit | "
            "new / unit | cold old | cold new | cold unit |\n|---|---|---:|---:|---:|---:|"
            "---:|---:|---:|---:|")
    lines = [head]
    for r in res["rows"]:
        w, c, n = r["warm"], r["cold"], r["nodes"]

        def mp(d, k):
            return f"{d[k]['median_us']:.0f} / {d[k]['p99_us']:.0f}" if k in d else "—"

        ratio = (f"{w['new']['median_us'] / w['old']['median_us']:.2f}" if "old" in w
                 else "—")
        lines.append(
            f"| {r['model']} | {n.get('old', {}).get('run', '—')} → {n['new']['run']} | "
            f"{mp(w, 'old')} | {mp(w, 'new')} | {ratio} | {mp(w, 'unit')} | "
            f"{w['new']['median_us'] / w['unit']['median_us']:.1f} | {mp(c, 'old')} | "
            f"{mp(c, 'new')} | {mp(c, 'unit')} |")
    return "\n".join(lines)



def _pm(d) -> str:
    return f"{d['diff']:+.2g} ± {d['diff_se']:.2g}"


def _same(d) -> str:
    return (f"{100 * d['plant_slots_same'] / d['plant_slots']:.1f} % / "
            f"{d['episodes_same']}")


def j_table(reports: list, episodes: int) -> str:
    head = ("| model | J old ± se | J new | new − old (paired) | J float64 actor | "
            "old − float64 | same schedule new/old: plant-slots / episodes | "
            "old/float64 | same matching on the same states: new/old | old/float64 |\n"
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    lines = [head]
    for r in reports:
        m = r["measure"]
        J, sch, st = m["J"], m["schedules"], m["same_states"]
        if sch["new_old"]["episodes"] != episodes:
            continue
        lines.append(
            f"| {Path(r['out']).name} | {J['old']['J']:.3f} ± {J['old']['J_se']:.2f} | "
            f"{J['new']['J']:.3f} | {_pm(J['paired_new_minus_old'])} | "
            f"{J['float64']['J']:.3f} | {_pm(J['paired_old_minus_float64'])} | "
            f"{_same(sch['new_old'])} | {_same(sch['old_float64'])} | "
            f"{100 * st['new_old']:.1f} % | {100 * st['old_float64']:.1f} % |")
    return "\n".join(lines)


def check_table(reports: list) -> str:
    lines = ["| model | solver | nodes in the file old → new | nodes run old → new | "
             "a_com max abs diff | a_ctrl max rel diff | turns mask differs |",
             "|---|---|---:|---:|---:|---:|---:|"]
    seen = set()
    for r in reports:
        name = Path(r["out"]).name
        if name in seen:
            continue
        seen.add(name)
        n, c = r["measure"]["nodes"], r["checks"]["onnx"]
        mask = f"{c['mask_differs']} of {c['states']}" if "mask_differs" in c else "—"
        lines.append(f"| {name} | {r['solver']} | {n['old']['file']} → {n['new']['file']} | "
                     f"{n['old']['run']} → {n['new']['run']} | {c['a_com_max_abs']:.1e} | "
                     f"{c['a_ctrl_max_rel']:.1e} | {mask} |")
    return "\n".join(lines)


def page(res: dict) -> str:
    reports = sorted(res["reexport"], key=lambda r: scale(r["out"]))
    eps = sorted({r["measure"]["schedules"]["new_old"]["episodes"] for r in reports})
    out = [
        "# The shipped actors re-exported with the written graph",
        "",
        f"Generated by `benchmarks/actor_cost.py` (commands below) on {res['machine']},",
        f"onnxruntime {res['onnxruntime']}, from the reports of",
        "`python -m training.reexport OLD --out NEW --measure [--measure-episodes E]`.",
        "Same parameters, no retraining; OLD is the file each model was re-exported from",
        "(metadata `reexported_from_sha256`).",
        "",
        "## The re-export's checks and node counts",
        "",
        "States of 16 EVAL-purpose rollouts of the old model, 1,024 random ones and 256 edge",
        "cases (gains log-uniform in 1e-14…1e2, some 0, 1e-40 or 1e30; P = 0, x̂ = 0):",
        "the new file against the old one. Nodes run = after onnxruntime's graph",
        "optimisation at its default level, as the service loads the file.",
        "",
        check_table(reports),
        "",
    ]
    for e in eps:
        out += [f"## J, SPEC §2: {e} EVAL episodes, seed 0 (ids 0–{e - 1})", "",
                j_table(reports, e), ""]
    out += [
        "The float64 actor is the rebuilt torch actor run in float64 on the graphs' float32",
        "inputs, with the same κ, matching and masking: what either graph computes without",
        "float32 rounding. Where a schedule differs it is a near-tie of the max-weight",
        "matching that float32 rounding of a_com decides: the last two columns give, on the",
        "same states (the old model's rollouts), how often the two graphs choose the same",
        "matching and how often the old graph chooses the float64 actor's. Once a schedule",
        "differs the episode's packets and costs differ, so the paired differences there",
        "are those of two equally good tie-breaks, not zero.",
        "",
        "## Cost of one call (B = 1)",
        "",
        f"onnxruntime `session.run`, one intra-op thread, ORT_SEQUENTIAL; {res['runs']} calls",
        "of each after 200 warm-up calls (warm), then "
        f"{res['cold_runs']} calls with {res['touch_mb']:g} MB",
        "rewritten before each (cold); old, new and the unit called in turn on the same",
        "states. µs, median / p99. The unit: " + res["unit"] + ".",
        "Other work shared the machine while this ran: compare the columns of one row",
        "(the same calls, in turn), not figures across rows or runs.",
        "",
        table(res),
        "",
        "## Commands",
        "",
        "```",
        "d=$(mktemp -d)",
        "for m in L4-N5-M6 L5-N5-M5 L8-N10-M12 L10-N10-M10 L12-N15-M18 L15-N15-M15 "
        "L20-N20-M20; do",
        "  git show ad47712:models/gca-$m.onnx > $d/gca-$m.onnx",
        "  nice -n 15 .venv/bin/python -m training.reexport $d/gca-$m.onnx "
        "--out models/gca-$m.onnx --measure > $d/$m.json",
        "  nice -n 15 .venv/bin/python -m training.reexport $d/gca-$m.onnx "
        "--out models/gca-$m.onnx --measure --measure-episodes 500 > $d/$m-500.json",
        "done",
        "nice -n 5 .venv/bin/python benchmarks/actor_cost.py --old $d --reexport $d/*.json "
        "--json docs/results/actor-reexport.json --md docs/results/actor-reexport.md",
        "```",
        "",
    ]
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
