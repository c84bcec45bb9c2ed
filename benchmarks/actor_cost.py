"""Cost of one actor call: each shipped graph against the graph it was re-exported from.

For every ``models/gca-*.onnx`` (or ``--models``), in one process: the median and p99 of
one onnxruntime run (B = 1, one intra-op thread, ORT_SEQUENTIAL, the default graph
optimisation) of the old graph, the new graph and the unit — a fixed 95→300→200→100→55
MLP (Gemm, Relu; random weights, seed 0) — warm (blocks of calls of one session, the
sessions in turn) and cold (call by call in turn, ``--touch-mb`` of memory rewritten
before each call, as a service's slot does between two actor calls). Beside them, from
the same run: the new graph and the unit through IOBinding (preallocated buffers), the
actor's MLPs alone and a graph with only its inputs and outputs (where a call goes),
onnxruntime's profiler by node group, and the new graph under other session options.
Node counts: in the file, and run per call (after onnxruntime's graph optimisation).
The old graph is the file named by the new one's ``reexported_from_sha256``, found in
the repository's history (or ``--old DIR``).

With ``--reexport`` the JSON reports of ``python -m training.reexport OLD --out NEW
--measure`` (J of old, new and the float64 actor, paired, and the schedules) join the
result, and ``--md`` renders the page docs/results/actor-reexport.md.

    python benchmarks/actor_cost.py [--models M.onnx ...] [--old DIR] [--runs 3000]
        [--cold-runs 1000] [--touch-mb 4] [--profile-runs 1000] [--options-runs 1000]
        [--reexport REPORT.json ...] [--json out.json] [--md out.md]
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


def session(model, **options) -> ort.InferenceSession:
    """One intra-op and one inter-op thread, ORT_SEQUENTIAL, as the service loads a model;
    ``options``: SessionOptions attributes (a level by name), ``config`` entries."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    for k, v in options.items():
        if k == "config":
            for ck, cv in v.items():
                opts.add_session_config_entry(ck, cv)
        elif k == "graph_optimization_level":
            opts.graph_optimization_level = getattr(ort.GraphOptimizationLevel, v)
        else:
            setattr(opts, k, v)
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


class Caller:
    """One way of calling a session at B = 1 on a list of feeds: ``session.run`` with a
    feed dict (``bound=False``, as sim and the batch path do), or one IOBinding to
    preallocated float32 buffers that each call copies the state into (``bound=True``)."""

    def __init__(self, sess: ort.InferenceSession, feeds: list, bound: bool = False):
        self.sess, self.feeds, self.bound = sess, feeds, bound
        if bound:
            self.bufs = {k: np.zeros_like(v) for k, v in feeds[0].items()}
            self.io = sess.io_binding()
            for k, b in self.bufs.items():
                self.io.bind_cpu_input(k, b)
            self.outs = []
            for o in sess.get_outputs():
                b = np.zeros([1, *o.shape[1:]], np.float32)
                self.io.bind_output(o.name, "cpu", 0, np.float32, list(b.shape), b.ctypes.data)
                self.outs.append(b)

    def __call__(self, i: int):
        f = self.feeds[i % len(self.feeds)]
        if not self.bound:
            return self.sess.run(None, f)
        for k, b in self.bufs.items():
            b[...] = f[k]
        self.sess.run_with_iobinding(self.io)
        return self.outs


def _stats(t) -> dict:
    t = np.asarray(t)
    return {"median_us": float(np.median(t)), "p99_us": float(np.quantile(t, 0.99))}


def timed(callers: dict, runs: int, block: int = 100, warm_blocks: int = 2) -> dict:
    """Per-call times (µs) of each caller, warm: blocks of ``block`` calls of one caller,
    the callers in turn block by block until each made ``runs`` timed calls (the first
    ``warm_blocks`` rounds and the first tenth of every block untimed), so that each sees
    its own weights in cache and all of them the same machine."""
    times = {k: [] for k in callers}
    r = 0
    while min(len(t) for t in times.values()) < runs:
        for k, c in callers.items():
            for i in range(block):
                t0 = time.perf_counter()
                c(i)
                dt = time.perf_counter() - t0
                if r >= warm_blocks and i >= block // 10:
                    times[k].append(dt * 1e6)
        r += 1
    return {k: _stats(t[:runs]) for k, t in times.items()}


def timed_cold(callers: dict, runs: int, warmup: int, touch: np.ndarray) -> dict:
    """Per-call times (µs), each caller called in turn call by call, ``touch`` rewritten
    before every call (caches cold, as after a slot's other work)."""
    times = {k: [] for k in callers}
    for i in range(warmup + runs):
        for k, c in callers.items():
            touch += 1
            t0 = time.perf_counter()
            c(i)
            dt = time.perf_counter() - t0
            if i >= warmup:
                times[k].append(dt * 1e6)
    return {k: _stats(t) for k, t in times.items()}


# ---------------------------------------------------------------------- references
def io_graph(sess: ort.InferenceSession) -> onnx.ModelProto:
    """The actor's inputs and outputs and nothing between (a_com = csi, a_ctrl = u_prev):
    what one call costs the binding and the run's bookkeeping."""
    f = TensorProto.FLOAT

    def vi(arg):
        return helper.make_tensor_value_info(arg.name, f, ["B", *arg.shape[1:]])

    nodes = [helper.make_node("Identity", ["csi"], ["a_com"]),
             helper.make_node("Identity", ["u_prev"], ["a_ctrl"])]
    graph = helper.make_graph(nodes, "io", [vi(i) for i in sess.get_inputs()],
                              [vi(o) for o in sess.get_outputs()])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    return model


def mlp_floor(path) -> onnx.ModelProto | None:
    """The actor's trained layers alone (initializers ``actor.<branch>.<i>.weight``: Linear
    → Gemm, LayerNorm, a Relu after each hidden layer; one input per branch at its trained
    width), no features, cascade, prior or solver: what its MLPs cost. None when every
    branch is a constant (only output biases stored)."""
    m = onnx.load(str(path))
    arrays = {i.name: i for i in m.graph.initializer if i.name.startswith("actor.")}
    layers: dict = {}
    for name, t in arrays.items():
        parts = name.split(".")
        if len(parts) == 4 and parts[3] == "weight" and parts[2].isdigit():
            layers.setdefault(parts[1], {})[int(parts[2])] = tuple(t.dims)
    nodes, inits, inputs, outputs = [], [], [], []
    f = TensorProto.FLOAT
    for branch, mods in sorted(layers.items()):
        idx = sorted(mods)
        if len(mods[idx[0]]) != 2 or sum(len(d) == 2 for d in mods.values()) < 2:
            continue  # a constant branch: only its output layer
        x = f"{branch}_in"
        inputs.append(helper.make_tensor_value_info(x, f, ["B", mods[idx[0]][1]]))
        lin = [i for i in idx if len(mods[i]) == 2]
        for i in idx:
            key = f"actor.{branch}.{i}"
            w, b = arrays[f"{key}.weight"], arrays.get(f"{key}.bias")
            inits += [w] + ([b] if b is not None else [])
            y = f"{branch}_{i}"
            if len(mods[i]) == 2:
                nodes.append(helper.make_node("Gemm", [x, w.name, b.name], [y], transB=1))
                x = y
                if i != lin[-1] and (i + 1) not in mods:  # no LayerNorm after it
                    nodes.append(helper.make_node("Relu", [x], [y + "r"]))
                    x = y + "r"
            else:
                nodes.append(helper.make_node("LayerNormalization", [x, w.name, b.name], [y],
                                              axis=-1, epsilon=1e-5))
                nodes.append(helper.make_node("Relu", [y], [y + "r"]))
                x = y + "r"
        outputs.append(helper.make_tensor_value_info(x, f, ["B", mods[lin[-1]][0]]))
    if not nodes:
        return None
    graph = helper.make_graph(nodes, "mlp", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    return model


def kappa_table_graph(path) -> onnx.ModelProto | None:
    """The same actor written with κ̂ gathered from its table (training.export,
    ``kappa="table"``), None when no live branch reads κ̂."""
    from training.export import actor_graph
    from training.reexport import rebuild

    actor = rebuild(onnx.load(str(path)), Path(path).name)[0]
    model = actor_graph(actor, kappa="table")[0]
    return model if any(n.op_type == "Gather" for n in model.graph.node) else None


def int8_floor(floor: onnx.ModelProto, feeds: list, tmp: Path):
    """The MLPs with int8 weights (onnxruntime.quantization.quantize_dynamic, activations
    quantised per call) and the largest difference of its outputs from the float32 MLPs',
    relative to each output's largest magnitude, over ``feeds``."""
    from onnxruntime.quantization import QuantType, quantize_dynamic

    src, dst = tmp / "mlp.onnx", tmp / "mlp-int8.onnx"
    onnx.save(floor, str(src))
    quantize_dynamic(str(src), str(dst), weight_type=QuantType.QInt8)
    f32, q = session(floor), session(dst)
    diff = 0.0
    for f in feeds:
        for a, b in zip(f32.run(None, f), q.run(None, f), strict=True):
            diff = max(diff, float(np.abs(a - b).max() / max(np.abs(a).max(), 1e-30)))
    return q, diff


def random_feeds(sess: ort.InferenceSession, n: int = 64) -> list[dict]:
    rng = np.random.default_rng(1)
    return [{i.name: rng.standard_normal((1, *i.shape[1:])).astype(np.float32)
             for i in sess.get_inputs()} for _ in range(n)]


# ---------------------------------------------------------------------- the profile
GROUPS = {"Gemm": "MLP Gemm", "FusedGemm": "MLP Gemm", "LayerNormalization": "LayerNorm, Relu",
          "Relu": "LayerNorm, Relu", "MatMul": "MatMul (VoI, solve, output)",
          "Reshape": "shape (Reshape, Concat, Slice, Unsqueeze, Tile, Cast)",
          "Concat": "shape (Reshape, Concat, Slice, Unsqueeze, Tile, Cast)",
          "Slice": "shape (Reshape, Concat, Slice, Unsqueeze, Tile, Cast)",
          "Unsqueeze": "shape (Reshape, Concat, Slice, Unsqueeze, Tile, Cast)",
          "Tile": "shape (Reshape, Concat, Slice, Unsqueeze, Tile, Cast)",
          "Cast": "shape (Reshape, Concat, Slice, Unsqueeze, Tile, Cast)",
          "Erf": "κ̂ (Erf, Pow, Sqrt; Gather)", "Pow": "κ̂ (Erf, Pow, Sqrt; Gather)",
          "Sqrt": "κ̂ (Erf, Pow, Sqrt; Gather)", "Gather": "κ̂ (Erf, Pow, Sqrt; Gather)"}
OTHER = "element-wise (Add, Mul, Sub, Div, Log, Clip, Max, …)"


def profile(path, runs: int, tmp: Path) -> dict:
    """onnxruntime's profiler (``SessionOptions.enable_profiling``) over ``runs`` calls: the
    median kernel time of every node summed by group, and the median run. The profiler
    adds its own cost to every node; the shares, not the sums, are what it shows."""
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    opts.log_severity_level = 3
    opts.enable_profiling = True
    opts.profile_file_prefix = str(tmp / "profile")
    sess = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    feeds = states(sess)
    for i in range(runs):
        sess.run(None, feeds[i % len(feeds)])
    out = Path(sess.end_profiling())
    events = json.loads(out.read_text())
    out.unlink()
    per_node, runs_us = {}, []
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            per_node.setdefault((e["args"]["op_name"], e["name"]), []).append(e["dur"])
        elif e.get("cat") == "Session" and e["name"] == "model_run":
            runs_us.append(e["dur"])
    skip = runs // 10
    groups: dict = {}
    for (op, _), d in per_node.items():
        g = groups.setdefault(GROUPS.get(op, OTHER), {"us": 0.0, "nodes": 0})
        g["us"] += float(np.median(d[skip:]))
        g["nodes"] += 1
    total = sum(g["us"] for g in groups.values())
    for g in groups.values():
        g["share"] = g["us"] / total
    return {"nodes": len(per_node), "node_sum_us": total,
            "run_median_us": float(np.median(runs_us[skip:])), "groups": groups}


# ---------------------------------------------------------------------- session options
OPTIONS = {
    "default (ORT_ENABLE_ALL)": {},
    "ORT_ENABLE_EXTENDED": {"graph_optimization_level": "ORT_ENABLE_EXTENDED"},
    "ORT_ENABLE_BASIC": {"graph_optimization_level": "ORT_ENABLE_BASIC"},
    "no memory pattern": {"enable_mem_pattern": False},
    "no CPU arena": {"enable_cpu_mem_arena": False},
    "intra-op spinning off": {"config": {"session.intra_op.allow_spinning": "0"}},
    "denormals as zero": {"config": {"session.set_denormal_as_zero": "1"}},
}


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
    p.add_argument("--profile-runs", type=int, default=1000,
                   help="calls under onnxruntime's profiler per graph (0: none)")
    p.add_argument("--options-runs", type=int, default=1000,
                   help="calls of the new graph under each session option set (0: none)")
    p.add_argument("--kappa-table", action="store_true",
                   help="also time each actor written with κ̂ from its table (training."
                        "export kappa='table'; needs torch)")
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
            new = session(path)
            feeds = states(new)
            io = session(io_graph(new))
            warm = {"unit": Caller(unit, unit_feeds), "unit bound": Caller(unit, unit_feeds, True)}
            if old is not None:
                warm["old"] = Caller(session(old), feeds)
            warm["new"] = Caller(new, feeds)
            warm["new bound"] = Caller(new, feeds, True)
            table_graph = kappa_table_graph(path) if a.kappa_table else None
            if table_graph is not None:
                warm["table"] = Caller(session(table_graph), feeds)
            warm["io"] = Caller(io, feeds)
            warm["io bound"] = Caller(io, feeds, True)
            floor = mlp_floor(path)
            if floor is not None:
                fs = session(floor)
                warm["mlp"] = Caller(fs, random_feeds(fs))
                q, q_diff = int8_floor(floor, warm["mlp"].feeds, Path(tmp))
                warm["mlp int8"] = Caller(q, warm["mlp"].feeds)
            cold = {k: warm[k] for k in ("unit", "old", "new", "new bound") if k in warm}
            row = {"model": path.name, "nodes": {"new": node_counts(path)},
                   "warm": timed(warm, a.runs),
                   "cold": timed_cold(cold, a.cold_runs, 50, touch)}
            if old is not None:
                row["nodes"]["old"] = node_counts(old)
            if floor is not None:
                row["nodes"]["mlp"] = node_counts(floor)
                row["mlp_int8_max_rel_diff"] = q_diff
            if table_graph is not None:
                row["nodes"]["table"] = node_counts(table_graph)
            if a.options_runs:
                opt = {"unit": Caller(unit, unit_feeds)}
                opt.update({k: Caller(session(path, **v), feeds) for k, v in OPTIONS.items()})
                row["options"] = timed(opt, a.options_runs)
            if a.profile_runs:
                row["profile"] = {k: profile(g, a.profile_runs, Path(tmp))
                                  for k, g in (("old", old), ("new", path)) if g is not None}
            rows.append(row)
            print(_line(row), flush=True)
    res = {"machine": machine(),
           "onnxruntime": ort.__version__, "runs": a.runs, "cold_runs": a.cold_runs,
           "touch_mb": a.touch_mb, "profile_runs": a.profile_runs,
           "options_runs": a.options_runs,
           "unit": "95→300→200→100→55 Gemm/Relu MLP", "rows": rows}
    res["reexport"] = []
    for r in a.reexport:  # file names only: the reports name where they were run
        rep = json.loads(r.read_text())
        rep["model"], rep["out"] = Path(rep["model"]).name, Path(rep["out"]).name
        res["reexport"].append(rep)
    print(table(res))
    print(split_table(res))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1) + "\n")
    if a.md:
        a.md.write_text(page(res))
    return 0


def _line(row) -> str:
    w = row["warm"]
    old = w.get("old", {}).get("median_us", float("nan"))
    return (f"{row['model']}: old {old:.1f} µs, new {w['new']['median_us']:.1f} µs, "
            f"bound {w['new bound']['median_us']:.1f} µs, unit {w['unit']['median_us']:.1f} "
            f"µs")


def _mp(d, k) -> str:
    return f"{d[k]['median_us']:.0f} / {d[k]['p99_us']:.0f}" if k in d else "—"


def _x(d, a, b) -> str:
    return f"{d[a]['median_us'] / d[b]['median_us']:.2f}" if a in d and b in d else "—"


def table(res) -> str:
    """Markdown: per model, nodes run, warm median / p99 (µs) of old and new, × the unit,
    and the same called in turn with cold caches."""
    lines = ["| model | nodes run old → new | warm old | warm new | new / old | unit | "
             "old × unit | new × unit | cold old | cold new | cold unit | cold new × unit |",
             "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        w, c, n = r["warm"], r["cold"], r["nodes"]
        lines.append(
            f"| {r['model']} | {n.get('old', {}).get('run', '—')} → {n['new']['run']} | "
            f"{_mp(w, 'old')} | {_mp(w, 'new')} | {_x(w, 'new', 'old')} | {_mp(w, 'unit')} | "
            f"{_x(w, 'old', 'unit')} | {_x(w, 'new', 'unit')} | {_mp(c, 'old')} | "
            f"{_mp(c, 'new')} | {_mp(c, 'unit')} | {_x(c, 'new', 'unit')} |")
    return "\n".join(lines)


def split_table(res) -> str:
    """Markdown: where a warm call of the new graph goes — its MLPs alone, the binding with
    nothing computed, the rest — and the same calls through IOBinding."""
    lines = ["| model | new | its MLPs alone | nodes | io only | rest | new, IOBinding | "
             "io only, IOBinding | unit, IOBinding | new × unit, both IOBinding | "
             "MLPs × unit | MLPs, int8 weights | its outputs' max rel diff |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in res["rows"]:
        w = r["warm"]
        med = {k: v["median_us"] for k, v in w.items()}
        rest = med["new"] - med.get("mlp", 0.0) - med["io"]
        lines.append(
            f"| {r['model']} | {med['new']:.0f} | "
            f"{med['mlp']:.0f} | {r['nodes']['mlp']['run']} | " if "mlp" in med else
            f"| {r['model']} | {med['new']:.0f} | — (constant branches) | — | ")
        lines[-1] += (f"{med['io']:.0f} | {rest:.0f} | {med['new bound']:.0f} | "
                      f"{med['io bound']:.0f} | {med['unit bound']:.0f} | "
                      f"{_x(w, 'new bound', 'unit bound')} | {_x(w, 'mlp', 'unit')} | "
                      + (f"{med['mlp int8']:.0f} | {r['mlp_int8_max_rel_diff']:.1g} |"
                         if "mlp int8" in med else "— | — |"))
    return "\n".join(lines)


def profile_table(res) -> str:
    groups = ["MLP Gemm", "LayerNorm, Relu", "MatMul (VoI, solve, output)",
              "κ̂ (Erf, Pow, Sqrt; Gather)", OTHER,
              "shape (Reshape, Concat, Slice, Unsqueeze, Tile, Cast)"]
    lines = ["| model | graph | nodes | " + " | ".join(groups) + " |",
             "|---|---|---:|" + "---:|" * len(groups)]
    for r in res["rows"]:
        for k, pr in r.get("profile", {}).items():
            cells = []
            for gname in groups:
                g = pr["groups"].get(gname)
                cells.append(f"{100 * g['share']:.0f} % ({g['nodes']})" if g else "—")
            lines.append(f"| {r['model']} | {k} | {pr['nodes']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def kappa_table_table(res) -> str:
    lines = ["| model | nodes run erf → table | erf (new) | table | table / erf |",
             "|---|---|---:|---:|---:|"]
    for r in res["rows"]:
        w, n = r["warm"], r["nodes"]
        if "table" in w:
            lines.append(f"| {r['model']} | {n['new']['run']} → {n['table']['run']} | "
                         f"{_mp(w, 'new')} | {_mp(w, 'table')} | {_x(w, 'table', 'new')} |")
    return "\n".join(lines)


def options_table(res) -> str:
    names = list(OPTIONS)
    lines = ["| model | unit | " + " | ".join(names) + " |",
             "|---|---:|" + "---:|" * len(names)]
    for r in res["rows"]:
        o = r.get("options")
        if not o:
            continue
        base = o[names[0]]["median_us"]
        cells = [f"{o[names[0]]['median_us']:.0f}"] + [
            f"{o[k]['median_us'] / base:.2f}" for k in names[1:]]
        lines.append(f"| {r['model']} | {o['unit']['median_us']:.0f} | " + " | ".join(cells)
                     + " |")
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
        "# The shipped actors: their graphs and the cost of one call",
        "",
        f"Generated by `benchmarks/actor_cost.py` (commands below) on {res['machine']},",
        f"onnxruntime {res['onnxruntime']}, from the reports of",
        "`python -m training.reexport OLD --out NEW --measure`. Same parameters, no",
        "retraining; OLD is the file each model was re-exported from (metadata",
        "`reexported_from_sha256`). OLD solved the `turns` system by the actor's unrolled",
        "Newton–Schulz steps and took the `turns` mask from κ̂; NEW solves it with",
        "onnxruntime's batched Inverse (one node, operator domain com.microsoft, metadata",
        "`solver` inverse:jacobi) and takes the mask from the largest gain against the",
        "torch actor's κ̂ = ½ threshold. The actors without `turns` are written to the same",
        "graph as before.",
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
        "matching that float32 rounding of a_com decides; the last two columns give, on the",
        "same states (the old model's rollouts), how often the two graphs choose the same",
        "matching and how often the old graph chooses the float64 actor's.",
        "",
        "## Cost of one call (B = 1)",
        "",
        "onnxruntime, one intra-op and one inter-op thread, ORT_SEQUENTIAL, the default graph",
        f"optimisation. Warm: {res['runs']} timed calls of each, in blocks of 100 calls of one",
        "session, the sessions in turn block by block (each sees its own weights in cache,",
        "all see the same machine). Cold: "
        f"{res['cold_runs']} calls of each in turn call by call with {res['touch_mb']:g} MB",
        "rewritten before each call, as a slot's other work does. `session.run` with a feed",
        "dict unless IOBinding is named. µs, median / p99. The unit: " + res["unit"] + ".",
        "Other work shared the machine while this ran: compare the columns of one row, not",
        "figures across rows or runs.",
        "",
        table(res),
        "",
        "### Where a warm call goes",
        "",
        "*its MLPs alone*: the actor's trained Gemm / LayerNorm / Relu layers at their trained",
        "widths, fed one random vector per branch (no features, cascade, prior or solver);",
        "*io only*: a graph with the actor's inputs and outputs and two Identity nodes, what",
        "the binding and the run's bookkeeping cost; *rest* = new − MLPs − io only: the",
        "features, the cascade, the prior, the solver and the output algebra. IOBinding: the",
        "inputs bound once to preallocated float32 buffers that each call copies the state",
        "into (included in the time), the outputs bound to preallocated buffers. *MLPs, int8",
        "weights*: the same MLPs through onnxruntime's dynamic quantisation (int8 weights,",
        "activations quantised per call), with the largest difference of their outputs from",
        "the float32 MLPs' relative to each output's largest value; no shipped file uses it.",
        "",
        split_table(res),
        "",
        "### onnxruntime's profiler",
        "",
        f"`SessionOptions.enable_profiling`, {res['profile_runs']} calls: the median kernel",
        "time of every node, summed by group, as a share of their sum (nodes in brackets).",
        "The profiler adds a cost of its own to every node, so small nodes weigh more here",
        "than in the timings above.",
        "",
        profile_table(res),
        "",
        "### κ̂ from a table",
        "",
        "The same actors written with `kappa=\"table\"` (training.export: κ̂ gathered from",
        "2^16 cells of ln g, within 5.7e-05 of 1 − ε(γ); the erf chain is within 1e-06),",
        "timed in the same warm blocks. No file ships it.",
        "",
        kappa_table_table(res),
        "",
        "### Session options",
        "",
        f"The new graph under each option set, {res['options_runs']} warm calls each in",
        "blocks, with the unit beside: the default's median µs, the others as a ratio to it.",
        "",
        options_table(res),
        "",
        "## Commands",
        "",
        "```",
        "d=$(mktemp -d)",
        "for m in L4-N5-M6 L5-N5-M5 L8-N10-M12 L10-N10-M10 L12-N15-M18 L15-N15-M15 "
        "L20-N20-M20; do",
        "  git show 6712e7a:models/gca-$m.onnx > $d/gca-$m.onnx",
        "  nice -n 19 .venv/bin/python -m training.reexport $d/gca-$m.onnx "
        "--out models/gca-$m.onnx --measure > $d/$m.json",
        "done",
        "nice -n 19 .venv/bin/python benchmarks/actor_cost.py --old $d --kappa-table "
        "--reexport $d/*.json --json docs/results/actor-reexport.json "
        "--md docs/results/actor-reexport.md",
        "```",
        "",
    ]
    return "\n".join(out)


if __name__ == "__main__":
    sys.exit(main())
