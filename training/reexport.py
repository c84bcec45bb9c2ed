"""Re-export a shipped actor with the current graph code, without retraining.

``python -m training.reexport MODEL.onnx --out NEW.onnx [--episodes 16] [--rtol 1e-4]
[--kappa erf|table] [--solver inverse|newton_schulz] [--measure [--measure-episodes 100]]``

A shipped model's run directory and checkpoint may be gone; its ONNX file still holds
the training config (metadata ``config``) and the trained parameters (initializers
``actor.…``). The actor is rebuilt by :func:`training.builder.build_actor`, as training
builds it — buffers (F, Gs, H, the VoI matrices, g_scale) from the scenario and its
stored loss rates, the input scales and the teacher from the model — the parameters are loaded,
and it is exported with :func:`training.export.export_actor`, every metadata key kept
and ``reexported_from_sha256``, ``reexport_git_commit`` and ``solver`` added.
Nothing is written unless the rebuilt actor, and then the new file, reproduce the old
graph on states of the old model's own rollouts, on random states and on edge cases
(tiny, zero and huge gains, P = 0): a_com and a_ctrl within ``rtol`` and, for the
``turns`` output, the same actuator mask. ``--measure`` then prints node counts, the
SPEC §2 J of both with the paired difference, and how many schedules agree
(latency: ``benchmarks/actor_cost.py``). It must not change a trained parameter; a
file written by :mod:`training.export` holds them verbatim and can be re-exported in
turn.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import sys
import tempfile
from pathlib import Path

import numpy as np
import onnx
import torch
from onnx import numpy_helper
from torch import nn

from sim.calibrate import load_loss_rates
from sim.env import EVAL, BatchedEnv, run_policy
from sim.evaluate import evaluate_policy, paired
from sim.onnx_policy import INPUTS, OnnxPolicy
from sim.paths import scenario_path
from wncs.mappings import assign
from wncs.modelmeta import check_model_metadata
from wncs.policies import Observation
from wncs.scenario import load

from .algos import make_algorithm
from .builder import base_gains, build_actor
from .config import TrainConfig
from .export import (
    DEAD_KEY,
    KAPPA_FORMS,
    MASK,
    SCALES_KEY,
    SOLVERS,
    export_actor,
    git_commit,
    with_outputs,
)
from .policies import BINARY_MASKS, Actor


class ReexportError(ValueError):
    """The model cannot be rebuilt faithfully; nothing was written."""


def sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def named_arrays(model: onnx.ModelProto) -> dict:
    """Initializers by name, with the names the exporter aliased by Identity nodes
    (parameters of equal value share one initializer)."""
    arrays = {i.name: numpy_helper.to_array(i) for i in model.graph.initializer}
    for node in model.graph.node:
        if node.op_type == "Identity" and node.input[0] in arrays:
            arrays[node.output[0]] = arrays[node.input[0]]
    return arrays


def model_teacher(cfg: TrainConfig, sc, meta: dict) -> str:
    """The teacher the actor was built for: the model's metadata (``auto`` chose it on
    episodes that are not rerun here), else the config's; sa_aoi for ``auto`` without one."""
    teacher = meta.get("teacher") or ("sa_aoi" if cfg.teacher == "auto" else cfg.teacher)
    loss_rates = load_loss_rates(sc)
    if loss_rates and "sa_aoi" in loss_rates and cfg.teacher != "auto" and \
            teacher != cfg.teacher:
        raise ReexportError(f"metadata teacher '{teacher}' is not the config's "
                            f"'{cfg.teacher}'")
    return teacher


def stored_scales(arrays: dict, meta: dict | None = None) -> dict:
    """The input scales of the in-graph normalisation, from the model's initializers (they
    come from a heuristic run that is not rerun here), or its metadata ``input_scales``
    where no live branch of the graph reads them."""
    if meta and SCALES_KEY in meta:
        return {k: float(v) for k, v in json.loads(meta[SCALES_KEY]).items()}
    try:
        return {k: float(arrays[f"actor.features.{k}"]) for k in ("x_scale", "p_scale",
                                                                   "u_scale")}
    except KeyError as e:
        raise ReexportError(f"the model has no initializer {e}; it is not a training "
                            f"export") from None


def load_parameters(actor: Actor, arrays: dict, rtol: float = 1e-5, dead=()) -> list[str]:
    """Load the ``actor.…`` initializers into ``actor``; returns the buffers kept as rebuilt.

    Every parameter must be in the model with its shape; every ``actor.…`` initializer
    must name a parameter or buffer; a buffer the model also holds must agree with the
    rebuilt one (it comes from the scenario) before the model's value is taken. A branch
    named in ``dead`` (metadata ``dead_branches``: its output layer is zero, so the file
    holds only that layer's bias) gets a zero output layer; its hidden layers, which then
    have no effect, keep the rebuilt values.
    """
    sd = actor.state_dict()
    found = {k[len("actor."):]: v for k, v in arrays.items() if k.startswith("actor.")}
    unknown = sorted(set(found) - set(sd))
    if unknown:
        raise ReexportError(f"the model has {len(unknown)} initializers the rebuilt actor "
                            f"lacks ({', '.join(unknown[:4])}); another architecture?")
    params = {n for n, _ in actor.named_parameters()}
    for branch in dead:
        seq = getattr(actor, branch, None)
        if seq is None:
            raise ReexportError(f"dead branch '{branch}' is not in the rebuilt actor")
        out = f"{branch}.{[i for i, m in enumerate(seq) if isinstance(m, nn.Linear)][-1]}"
        found[f"{out}.weight"] = np.zeros(tuple(sd[f"{out}.weight"].shape), np.float32)
        found.update({k: sd[k].numpy() for k in params
                      if k.startswith(branch + ".") and k not in found})
    missing = sorted(params - set(found))
    if missing:
        raise ReexportError(f"{len(missing)} parameters of the rebuilt actor are not in "
                            f"the model ({', '.join(missing[:4])})")
    new = dict(sd)
    for k, v in found.items():
        if tuple(v.shape) != tuple(sd[k].shape):
            raise ReexportError(f"actor.{k} has shape {tuple(v.shape)} in the model, "
                                f"{tuple(sd[k].shape)} in the rebuilt actor")
        t = torch.from_numpy(np.array(v, dtype=np.float32))
        if k not in params:
            ref = sd[k].double().numpy()
            err = np.abs(v - ref).max() / max(np.abs(ref).max(), 1e-30)
            if err > rtol:
                raise ReexportError(f"buffer actor.{k} of the model differs from the one "
                                    f"rebuilt from the scenario (relative {err:.2g}); the "
                                    f"scenario or its loss rates changed since training")
        new[k] = t
    actor.load_state_dict(new, strict=True)
    return sorted(set(sd) - set(found))


def with_mask_output(model: onnx.ModelProto) -> onnx.ModelProto:
    """A copy of a ``turns`` graph that also outputs its actuator mask (B, N).

    The mask is (AoI > 0.5) · (max κ̂ > 0.5): the tensor ``turn_mask`` of a graph written
    by :mod:`training.export`; in a traced graph of an earlier export,
    Mul(Cast(Greater), Cast(Greater)), the one Mul both of whose inputs are Casts of
    Greater nodes.
    """
    by_out = {o: n for n in model.graph.node for o in n.output}
    if MASK in by_out:
        return with_outputs(model, [MASK])

    def cast_of_greater(name):
        n = by_out.get(name)
        return n is not None and n.op_type == "Cast" and \
            getattr(by_out.get(n.input[0]), "op_type", "") == "Greater"

    hits = [n for n in model.graph.node if n.op_type == "Mul"
            and all(cast_of_greater(i) for i in n.input)]
    if len(hits) != 1:
        raise ReexportError(f"cannot find the turns mask in the graph ({len(hits)} "
                            f"candidates)")
    m = onnx.ModelProto()
    m.CopyFrom(model)
    m.graph.output.append(onnx.helper.make_tensor_value_info(hits[0].output[0],
                                                             onnx.TensorProto.FLOAT, None))
    return m


def _session(model_or_path, intra_threads: int = 1):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = intra_threads
    opts.inter_op_num_threads = 1
    opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
    src = model_or_path.SerializeToString() if isinstance(model_or_path, onnx.ModelProto) \
        else str(model_or_path)
    return ort.InferenceSession(src, opts, providers=["CPUExecutionProvider"])


class _Recorder:
    """Acts as the wrapped policy and keeps every observation it is shown."""

    def __init__(self, policy):
        self.policy, self.seen = policy, []
        self.no_contention = policy.no_contention

    def reset(self, rngs):
        self.policy.reset(rngs)

    def act(self, obs):
        self.seen.append(obs)
        return self.policy.act(obs)

    def observe(self, D, delivered):
        self.policy.observe(D, delivered)


def verification_states(path, sc, episodes: int, seed: int = 0, n_random: int = 1024,
                        n_edge: int = 256) -> dict:
    """float32 feeds: the states of ``episodes`` EVAL-purpose rollouts of the old model,
    random ones (AoI 0–12, CSI from the scenario's gain levels, x̂ from the rollouts
    scaled by 10^U(−2, 2)), and edge cases the service accepts: rollout states with
    gains log-uniform in 10⁻¹⁴…10², some of them 0, 10⁻⁴⁰ (subnormal) or 10³⁰, P = 0
    and x̂ = 0 in part of them."""
    rec = _Recorder(OnnxPolicy(path, sc))
    run_policy(BatchedEnv(sc, episodes), rec, seed, np.arange(episodes), EVAL)
    cat = {k: np.concatenate([getattr(o, k) for o in rec.seen]) for k in (*INPUTS, "aoi")}
    rng = np.random.default_rng(seed)
    pick = rng.integers(0, len(cat["x_hat"]), n_random)
    rand = Observation(
        t=np.zeros(n_random, dtype=np.int64),
        x_hat=cat["x_hat"][pick] * 10.0 ** rng.uniform(-2, 2, (n_random, 1)),
        P=cat["P"][pick], u_prev=cat["u_prev"][pick],
        csi=np.asarray(sc.gains)[rng.integers(0, sc.H, size=(n_random, sc.D, sc.L))],
        aoi=rng.integers(0, 12, size=(n_random, sc.D)))
    pick = rng.integers(0, len(cat["x_hat"]), n_edge)
    edge = {k: cat[k][pick].astype(np.float64) for k in (*INPUTS, "aoi")}
    g = 10.0 ** rng.uniform(-14, 2, edge["csi"].shape)
    special = rng.choice([0.0, 1e-40, 1e30], size=g.shape)
    edge["csi"] = np.where(rng.random(g.shape) < 0.1, special, g)
    edge["P"][: n_edge // 4] = 0.0
    edge["x_hat"][: n_edge // 8] = 0.0
    return {k: np.concatenate([cat[k], getattr(rand, k), edge[k]]).astype(np.float32)
            for k in (*INPUTS, "aoi")}


def _run(sess, feeds, names):
    """Outputs by name; the mask is the session's third output, whatever its graph name."""
    use = {i.name for i in sess.get_inputs()}
    graph_names = [o.name for o in sess.get_outputs()][:len(names)]
    return dict(zip(names, sess.run(graph_names, {k: v for k, v in feeds.items() if k in use}),
                    strict=True))


def compare(ref: dict, got: dict, rtol: float, what: str) -> dict:
    """Max differences of ``got`` against ``ref``; :class:`ReexportError` past ``rtol``.

    a_com (in [0, 1]) by absolute difference, a_ctrl per state relative to that state's
    largest |a_ctrl| (floor 1e-6), the mask exactly."""
    d_com = float(np.abs(got["a_com"] - ref["a_com"]).max())
    scale = np.maximum(np.abs(ref["a_ctrl"]).max(axis=1, keepdims=True), 1e-6)
    d_ctrl = float((np.abs(got["a_ctrl"] - ref["a_ctrl"]) / scale).max())
    out = {"a_com_max_abs": d_com, "a_ctrl_max_rel": d_ctrl, "states": len(ref["a_com"])}
    if MASK in ref:
        out["mask_differs"] = int((got[MASK] != ref[MASK]).any(axis=1).sum())
        out["mask_on_fraction"] = float(ref[MASK].mean())
    bad = [f"a_com differs by {d_com:.3g}" if not d_com <= rtol else "",
           f"a_ctrl differs by {d_ctrl:.3g} relative" if not d_ctrl <= rtol else "",
           f"the turns mask differs in {out['mask_differs']} states"
           if out.get("mask_differs") else ""]
    bad = [b for b in bad if b]
    if bad:
        raise ReexportError(f"{what} does not reproduce the old model: {'; '.join(bad)} "
                            f"(rtol {rtol:g}); nothing written")
    return out


def rebuild(model: onnx.ModelProto, name: str = "model"):
    """(actor with the model's parameters, scenario, metadata, buffers kept as rebuilt)."""
    meta = {p.key: p.value for p in model.metadata_props}
    if "config" not in meta:
        raise ReexportError(f"{name} has no 'config' metadata; only training exports "
                            f"can be rebuilt")
    cfg = TrainConfig.from_dict(json.loads(meta["config"]))
    sc = load(scenario_path(cfg.scenario))
    check_model_metadata(meta, sc, name)
    arrays = named_arrays(model)
    algo = make_algorithm(cfg)
    teacher = model_teacher(cfg, sc, meta)
    control = algo.control_output(teacher)
    if control != meta.get("control_output", control):
        raise ReexportError(f"the config gives control output '{control}', the model says "
                            f"'{meta['control_output']}'")
    scales = stored_scales(arrays, meta)
    gains = base_gains(sc, algo, load_loss_rates(sc))
    actor = build_actor(cfg, sc, algo, gains, teacher, scales)
    dead = [b for b in meta.get(DEAD_KEY, "").split(",") if b]
    rebuilt = load_parameters(actor, arrays, dead=dead)
    return actor.eval(), sc, meta, rebuilt


def reexport(path, out, episodes: int = 16, rtol: float = 1e-4, kappa: str = "erf",
             solver: str = "inverse") -> dict:
    """Rebuild, verify, export (``kappa``, ``solver``: :func:`training.export.actor_graph`),
    verify again, then move into ``out``. Returns the checks."""
    path, out = Path(path), Path(out)
    model = onnx.load(str(path))
    actor, sc, meta, rebuilt = rebuild(model, path.name)
    turns = actor.control_output in BINARY_MASKS
    names = ["a_com", "a_ctrl"] + ([MASK] if turns else [])
    feeds = verification_states(path, sc, episodes)
    old = _run(_session(with_mask_output(model) if turns else model), feeds, names)
    with torch.no_grad():
        t = {k: torch.from_numpy(v) for k, v in feeds.items()}
        a_com, a_ctrl = actor(**{k: v for k, v in t.items() if k != "aoi" or actor.use_aoi})
        torch_out = {"a_com": a_com.numpy(), "a_ctrl": a_ctrl.numpy()}
        if turns:
            torch_out[MASK] = actor.control_mask(a_com, t["csi"], t.get("aoi")).numpy()
    checks = {"torch": compare(old, torch_out, rtol, "the rebuilt actor")}
    steps = f"newton_schulz:{actor.solve_iters}" if solver == "newton_schulz" else solver
    solved = {"subset": steps, "turns": f"{steps}:jacobi",
              "follow": f"{steps}:jacobi"}.get(actor.control_output, "none")
    extra = {"reexported_from_sha256": sha256(path), "reexport_git_commit": git_commit(),
             "solver": solved}
    tmp = out.with_name(out.name + ".part")
    try:
        export_actor(actor, tmp, sc, {**meta, **extra}, kappa=kappa, solver=solver)
        new_model = onnx.load(str(tmp))
        new = _run(_session(with_mask_output(new_model) if turns else new_model), feeds, names)
        checks["onnx"] = compare(old, new, rtol, "the new ONNX file")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
    return {"model": str(path), "out": str(out), "solver": solved,
            "buffers_rebuilt": rebuilt, "checks": checks}


# ---------------------------------------------------------------------- measurement
def node_counts(path) -> dict:
    """Nodes in the file, and nodes onnxruntime runs per call after its graph optimisation
    (the default level, the service's: constant subgraphs folded, Gemm and activation
    fused)."""
    import onnxruntime as ort

    nodes = onnx.load(str(path)).graph.node
    with tempfile.TemporaryDirectory() as tmp:
        opts = ort.SessionOptions()
        opts.optimized_model_filepath = str(Path(tmp) / "run.onnx")
        opts.log_severity_level = 3
        ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
        run = len(onnx.load(opts.optimized_model_filepath).graph.node)
    return {"file": len(nodes), "file_non_constant": sum(n.op_type != "Constant" for n in nodes),
            "run": run}


class _Schedules:
    """Acts as the wrapped policy and keeps every schedule D it decides."""

    def __init__(self, policy):
        self.policy, self.D = policy, []
        self.no_contention = policy.no_contention

    def reset(self, rngs):
        self.policy.reset(rngs)

    def act(self, obs):
        D, u = self.policy.act(obs)
        self.D.append(np.asarray(D, dtype=bool))
        return D, u

    def observe(self, D, delivered):
        self.policy.observe(D, delivered)


class Float64Policy:
    """The rebuilt torch actor in float64 on the graph's float32 inputs, with the mapping
    of :class:`sim.onnx_policy.OnnxPolicy`: what the graph computes without its float32
    rounding (the reference for how much of a schedule that rounding decides)."""

    no_contention = False

    def __init__(self, actor, sc):
        self.actor, self.sc = actor.double().eval(), sc

    def reset(self, rngs):
        pass

    def act(self, obs):
        feeds = {k: torch.from_numpy(np.asarray(getattr(obs, k), np.float32).astype(np.float64))
                 for k in (*INPUTS, *(("aoi",) if self.actor.use_aoi else ()))}
        with torch.no_grad():
            a_com, a_ctrl = self.actor(**feeds)
        D = assign(self.sc, "gca", a_com.numpy(), obs.csi, "success")
        scheduled = D[:, self.sc.M:].any(axis=2)
        return D, np.where(scheduled, a_ctrl.numpy(), 0.0)

    def observe(self, D, delivered):
        pass


def measure(old, new, episodes: int = 100, seed: int = 0, reference: bool = True) -> dict:
    """Node counts and the SPEC §2 J (EVAL, seed 0) of both, the paired difference new − old
    over the same episodes, and how many plant-slots and episodes had the same schedule
    (an episode whose schedules all agree has the same channel and noise draws).

    With ``reference`` the same for the rebuilt actor in float64 (:class:`Float64Policy`),
    against each file, and on the old model's own rollout states the share of states
    whose matching each graph and the float64 actor agree on."""
    meta = dict(_session(old).get_modelmeta().custom_metadata_map)
    sc = load(scenario_path(json.loads(meta["config"])["scenario"]))
    res = {"nodes": {"old": node_counts(old), "new": node_counts(new)}}
    policies = {"old": OnnxPolicy(old, sc), "new": OnnxPolicy(new, sc)}
    if reference:
        policies["float64"] = Float64Policy(rebuild(onnx.load(str(old)))[0], sc)
    ev, sched = {}, {}
    for k, pol in policies.items():
        rec = _Schedules(pol)
        ev[k] = evaluate_policy(sc, rec, episodes, seed)
        sched[k] = np.stack(rec.D, axis=1)  # (episodes, slots, M+N, L)
    res["J"] = {k: {"J": v["J"], "J_se": v["J_se"], "parts": v["parts"]}
                for k, v in ev.items()}
    res["J"]["episodes_identical"] = int(np.sum(np.asarray(ev["new"]["episode_J"])
                                                == np.asarray(ev["old"]["episode_J"])))
    res["schedules"] = {}
    for a, b in [("new", "old"), ("old", "float64"), ("new", "float64")][:3 if reference
                                                                         else 1]:
        same = (sched[a] == sched[b]).all(axis=(2, 3))
        res["J"][f"paired_{a}_minus_{b}"] = paired(ev[a], ev[b])
        res["schedules"][f"{a}_{b}"] = {
            "plant_slots": int(same.size), "plant_slots_same": int(same.sum()),
            "episodes_same": int(same.all(axis=1).sum()), "episodes": episodes}
    if reference:  # the same states for all three: the old model's rollouts
        feeds = verification_states(old, sc, 4, n_random=0, n_edge=0)
        obs = Observation(t=np.zeros(len(feeds["x_hat"]), np.int64),
                          **{k: feeds[k].astype(np.float64) for k in (*INPUTS, "aoi")})
        D = {k: pol.act(obs)[0] for k, pol in policies.items()}
        res["same_states"] = {"states": len(feeds["x_hat"]), **{
            f"{a}_{b}": float((D[a] == D[b]).all(axis=(1, 2)).mean())
            for a, b in (("new", "old"), ("old", "float64"), ("new", "float64"))}}
    return res


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m training.reexport", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("model", type=Path, help="the exported actor to rebuild")
    p.add_argument("--out", type=Path, required=True, help="where the new file goes")
    p.add_argument("--episodes", type=int, default=16,
                   help="EVAL-purpose rollouts of the old model whose states are compared")
    p.add_argument("--rtol", type=float, default=1e-4)
    p.add_argument("--kappa", choices=KAPPA_FORMS, default="erf",
                   help="κ̂ by its erf chain or gathered from a table (training.export)")
    p.add_argument("--solver", choices=SOLVERS, default="inverse",
                   help="the subset/turns solve: onnxruntime's Inverse or the actor's "
                        "Newton–Schulz steps")
    p.add_argument("--measure", action="store_true",
                   help="then print node counts, J of both (SPEC §2) and of the float64 "
                        "actor, and whether their schedules agree; latency: "
                        "benchmarks/actor_cost.py")
    p.add_argument("--measure-episodes", type=int, default=100,
                   help="EVAL episodes (seed 0, ids from 0) of --measure")
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    try:
        report = reexport(a.model, a.out, a.episodes, a.rtol, a.kappa, a.solver)
    except (ReexportError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    if a.measure:
        report["measure"] = measure(a.model, a.out, episodes=a.measure_episodes)
    print(json.dumps(report, indent=1, default=lambda v: None if isinstance(v, float)
                     and not math.isfinite(v) else str(v)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
