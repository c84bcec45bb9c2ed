"""Labels of the rollout expert stored apart from a distillation run, their noise, and
fits of a warm start to them.

``python -m training.refit labels --model M --chunks FIRST:COUNT --out DIR``
    plays chunks of ``--chunk-size`` TRAIN-purpose episodes (ids from
    ``LABEL_EPISODE0``, chunk c the ids LABEL_EPISODE0 + c·size + 0 … size − 1, used by no
    other run) with the expert acting, its candidates around the warm start's own matching
    (``--anchor actor``, training.distil), and writes the labelled states of chunk c to
    DIR/chunkCCC.npz (atomically; a chunk already there is skipped, so a run resumes and
    two processes can share a directory over two chunk ranges).
``python -m training.refit noise --run DIR/state.pt`` (or ``--labels DIR``)
    how far the expert's estimated differences stand above their noise: the share of the
    candidates (candidate 0, the anchor, left out) whose mean cost difference is below
    −2 se, above +2 se and within ±1 se; the share of the slots whose best candidate is
    below −2 se and −3 se, against what as many independent candidates of no difference
    would give (1 − (1 − Φ(−k))^c for a slot of c candidates, averaged over the slots);
    the expert's decisions with a gain of at least 2, 3 and 4 se (se > 0), and its changes
    with a gain of 0 se (no spread over the futures), which ``--min-z`` clones whatever z.
    The candidates' figures need a distillation run's state (the chunks do not store the
    candidates).
``python -m training.refit judge --model M --run DIR/state.pt [--judge fresh,val]``
    judges a distillation run's actors, the last iteration's and the one it kept, paired
    with the warm start on each of the ``--judge`` episode sets (below).
``python -m training.refit fit --model M --run DIR/state.pt|--labels DIR --target T
--steps 150,400,1000 --out FILE.json``
    fits the warm start (with the ``follow`` control) to the labels and judges it after
    each of the ``--steps`` (one run of Adam, judged on the way), paired episode by episode
    with the warm start, on each of the ``--judge`` episode sets (seed 0): ``fresh``, 1,000
    held-out TRAIN episodes used by no training (ids from ``JUDGE_EPISODE0``); ``val``,
    the 100 validation episodes of training (ids from ``VAL_EPISODE0``), on which the warm
    start was kept as the best of its run, so that they favour it over any other actor.
    ``--target``:

    - ``pairs``: training.distil's ``pairs`` loss and its command term, the expert's
      decisions of at least ``--min-z`` se cloned, the anchor's elsewhere;
    - ``bce``: the same without the command term;
    - ``ctrl``: the same command term alone;
    - ``proximal``: binary cross-entropy of the scheduling logits against the warm
      start's own σ(logits), and the commands against the warm start's own, except on the
      slots whose expert gain is beyond ``--min-z`` se: there the ``pairs`` targets of the
      expert's matching, weighted ``--weight``, and sa_lqr over its actuators;
    - ``hinge``: a structured hinge on the matching's own weights w = κ ⊙ σ(logits): the
      max-weight matching of w plus a margin ``--margin`` on every pair outside the label,
      its weight minus the label's (the label: the expert's matching, or with ``--min-z``
      its decisions of at least that many se), plus the ``pairs`` command term;
    - ``mistakes``: binary cross-entropy of the logits on only the pairs where that
      loss-augmented matching and the label differ, plus the command term.

    ``--hold-out K`` fits only the first E − K episodes of the labelled data (slot i is
    episode i mod ``--episodes`` E) and reports, after each of the steps, the share of
    the fitted and of the held-out slots where the actor's device set (of its max-weight
    matching of κ ⊙ a_com), and where that whole matching, is the label's.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import sys
from pathlib import Path

import numpy as np
import onnx
import torch

from sim.calibrate import load_loss_rates
from sim.env import TRAIN
from sim.evaluate import _se, evaluate_policy
from sim.rollout import BASES, NEIGHBOURHOODS, RolloutPolicy
from wncs.mappings import knowledge, success_weights
from wncs.matching import assign_batch
from wncs.policies import Observation

from .algos import ActorPolicy, make_algorithm, obs_tensors
from .builder import base_gains
from .config import JUDGES, TrainConfig
from .distil import (
    ANCHORS,
    DISTIL_EPISODE0,
    KEYS,
    adam_steps,
    collect,
    com_logits,
    command_loss,
    confident_labels,
    fit,
    pair_targets,
    weighted_bce,
    with_control,
)
from .reexport import rebuild

LABEL_EPISODE0 = DISTIL_EPISODE0 + 100_000  # TRAIN-purpose ids of the stored labels
LABEL_KEYS = KEYS + ("expert", "base", "gain", "gain_se", "mask")
TARGETS = ("pairs", "bce", "ctrl", "proximal", "hinge", "mistakes")
SLICE = 4096  # slots per forward pass of the warm start over all the labels


# ---------------------------------------------------------------- shared pieces


def warm_start(model: str, control: str = "follow"):
    """(actor with the ``control`` output, scenario, algorithm, config) of an ONNX file."""
    actor, sc, meta, _ = rebuild(onnx.load(model), model)
    cfg = TrainConfig.from_dict(json.loads(meta["config"]))
    return with_control(actor, control), sc, make_algorithm(cfg), cfg


def judge(net, sc, algo, name: str, episodes: int | None = None) -> np.ndarray:
    """Per-episode J of ``net`` on the judge ``name``'s episodes (training.config.JUDGES; the
    first ``episodes`` of them if given), seed 0."""
    episode0, count = JUDGES[name]
    return np.asarray(evaluate_policy(sc, ActorPolicy(net, sc, algo), episodes or count, 0,
                                      purpose=TRAIN, episode0=episode0)["episode_J"])


def parse_chunks(spec: str) -> list[int]:
    """``FIRST:COUNT[,FIRST:COUNT…]`` → the chunk numbers, in that order."""
    out = []
    for part in spec.split(","):
        first, count = (int(v) for v in part.split(":"))
        out.extend(range(first, first + count))
    return out


def chunk_path(out: Path, c: int) -> Path:
    return out / f"chunk{c:03d}.npz"


def load_labels(labels: Path, chunks: list[int] | None) -> dict:
    """The stored chunks (``chunks``, default every one in the directory, in order)."""
    files = ([chunk_path(labels, c) for c in chunks] if chunks is not None
             else sorted(labels.glob("chunk[0-9][0-9][0-9].npz")))
    if not files:
        raise FileNotFoundError(f"no label chunks in {labels}")
    parts = [dict(np.load(f)) for f in files]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def load_run(state: Path) -> dict:
    """The labelled states of a distil run."""
    return torch.load(state, weights_only=False)["data"]


def beyond(data, z: float) -> np.ndarray:
    """(S,) the slots where the expert's estimated gain is positive and at least z se."""
    g, se = data["gain"], data["gain_se"]
    with np.errstate(invalid="ignore"):
        return (g > 0) & (se > 0) & (g >= z * se)


def scale_free(diff, se):
    """(z = diff / se (S, C), valid (S, C)) of the non-anchor candidates (column 0 left out):
    valid where the difference is finite and its se above 0."""
    diff, se = diff[:, 1:], se[:, 1:]
    ok = np.isfinite(diff) & (se > 0)
    return np.where(ok, diff / np.where(ok, se, 1.0), np.inf), ok


# ---------------------------------------------------------------- labels


def write_chunk(path: Path, data: dict) -> None:
    """DIR/chunkCCC.npz with the stored keys, written under another name and then moved."""
    tmp = path.with_suffix(".tmp.npz")
    np.savez(tmp, **{k: data[k] for k in LABEL_KEYS})
    tmp.replace(path)


def run_labels(a) -> int:
    actor, sc, algo, _ = warm_start(a.model, a.control)
    loss_rates = load_loss_rates(sc)
    a.out.mkdir(parents=True, exist_ok=True)
    for c in parse_chunks(a.chunks):
        path = chunk_path(a.out, c)
        if path.exists():
            continue
        expert = RolloutPolicy(sc, loss_rates, base=a.base, horizon=a.horizon,
                               futures=a.futures, neighbourhood=a.neighbourhood, k_se=a.k_se)
        eps = LABEL_EPISODE0 + c * a.chunk_size + np.arange(a.chunk_size)
        write_chunk(path, collect(actor, algo, expert, sc, a.seed, eps, expert_acts=True,
                                  anchor=a.anchor))
        print(f"chunk {c}: {len(eps)} episodes written to {path}", flush=True)
    return 0


# ---------------------------------------------------------------- noise


def chance_best_below(ok, k: float) -> float:
    """The share of slots whose best of its c valid candidates would be below −k se if they
    were independent standard normals: the mean over slots of 1 − (1 − Φ(−k))^c."""
    p = 0.5 * math.erfc(k / math.sqrt(2.0))
    return float(np.mean(1.0 - (1.0 - p) ** ok.sum(axis=1)))


def candidate_noise(diff, se) -> dict:
    z, ok = scale_free(diff, se)
    zs, best = z[ok], z.min(axis=1)
    return {"slots": len(diff), "candidates": int(ok.sum()),
            "per_slot": float(ok.sum() / len(diff)),
            "below_-2se": float((zs < -2).mean()), "above_2se": float((zs > 2).mean()),
            "within_1se": float((np.abs(zs) < 1).mean()),
            "median_abs_z": float(np.median(np.abs(zs))),
            "best_below_-2se": float((best < -2).mean()),
            "best_below_-2se_by_chance": chance_best_below(ok, 2.0),
            "best_below_-3se": float((best < -3).mean()),
            "best_below_-3se_by_chance": chance_best_below(ok, 3.0)}


def decision_noise(data) -> dict:
    g, se = data["gain"], data["gain_se"]
    out = {"slots": len(g), "changed": float((g > 0).mean()),
           "changed_0se": float(((g > 0) & (se == 0)).mean())}
    for z in (2, 3, 4):
        keep = beyond(data, z)
        out[f"beyond_{z}se"], out[f"beyond_{z}se_share"] = int(keep.sum()), float(keep.mean())
    return out


def run_noise(a) -> int:
    if a.run is not None:
        data = load_run(a.run)
    else:
        data = load_labels(a.labels, None if a.chunks is None else parse_chunks(a.chunks))
    if a.slots is not None:
        data = {k: v[:a.slots] for k, v in data.items()}
    report = {"decisions": decision_noise(data)}
    d = report["decisions"]
    print(f"{d['slots']} slots; the expert changes the anchor in {d['changed']:.1%} (with "
          f"a gain of 0 se, so at any --min-z, in {d['changed_0se']:.2%}); "
          + ", ".join(f"gain ≥ {z} se in {d[f'beyond_{z}se']} ({d[f'beyond_{z}se_share']:.1%})"
                      for z in (2, 3, 4)))
    if "cand_diff" in data:
        c = report["candidates"] = candidate_noise(data["cand_diff"], data["cand_se"])
        print(f"{c['candidates']} candidates besides the anchor ({c['per_slot']:.2f} a slot): "
              f"below −2 se {c['below_-2se']:.1%}, above +2 se {c['above_2se']:.1%}, "
              f"within ±1 se {c['within_1se']:.1%} (median |z| {c['median_abs_z']:.2f})")
        print(f"slots whose best candidate is below −2 se: {c['best_below_-2se']:.1%} "
              f"(by chance {c['best_below_-2se_by_chance']:.1%}), below −3 se: "
              f"{c['best_below_-3se']:.1%} (by chance {c['best_below_-3se_by_chance']:.1%})")
    if a.out is not None:
        a.out.write_text(json.dumps(report, indent=1) + "\n")
    return 0


# ---------------------------------------------------------------- fits


def label(data, min_z: float):
    """(matching (S, M+N, L), actuator set (S, N)) the decision is fitted to: the expert's,
    or with ``min_z`` > 0 its decisions of at least that many se (the anchor elsewhere)."""
    if min_z > 0:
        with np.errstate(invalid="ignore"):  # inf · 0: no gain reaches it
            return confident_labels(data, min_z)
    return data["expert"], data["expert"][:, -data["mask"].shape[1]:].any(axis=2)


def warm_outputs(net, data):
    """(σ(logits) (S, M+N, L), commands (S, N)) of ``net`` on every slot, float32."""
    n = len(data["x_hat"])
    p0 = np.empty(data["expert"].shape, dtype=np.float32)
    u0 = np.empty(data["mask"].shape, dtype=np.float32)
    with torch.no_grad():
        for s in range(0, n, SLICE):
            sl = slice(s, min(n, s + SLICE))
            obs = Observation(t=np.zeros(sl.stop - sl.start, dtype=np.int64),
                              **{k: data[k][sl] for k in KEYS})
            inp = obs_tensors(obs, net.use_aoi)
            p0[sl] = torch.sigmoid(com_logits(net, **inp)).numpy()
            u0[sl] = net(**inp)[1].numpy()
    return p0, u0


def proximal_loss(actor, data, ctx, a):
    """The batch loss of ``proximal`` (module docstring)."""
    keep = beyond(data, a.min_z)
    p0, u0 = warm_outputs(actor, data)
    tgt_e, w_e = pair_targets(data["expert"], success_weights(ctx.sc, data["csi"]))
    tgt = np.where(keep[:, None, None], tgt_e, p0).astype(np.float32)
    w = np.where(keep[:, None, None], a.weight * w_e, 1.0).astype(np.float32)
    del tgt_e, w_e
    mask = data["expert"][:, ctx.sc.M:].any(axis=2)
    u_t = np.where(keep[:, None], ctx.gains.subset_gain(data["x_hat"], mask), u0)
    u_t = u_t.astype(np.float32)
    m_all = np.where(keep[:, None], mask, True).astype(np.float32)
    print(f"the expert's label on {keep.mean():.4%} of the slots ({keep.sum()})", flush=True)

    def batch_loss(idx, inputs, a_com, a_ctrl):
        bce = weighted_bce(com_logits(actor, **inputs), torch.from_numpy(tgt[idx]),
                           torch.from_numpy(w[idx]))
        return bce + command_loss(a_ctrl, torch.from_numpy(u_t[idx]),
                                  torch.from_numpy(m_all[idx]))

    return batch_loss


def hinge_loss(actor, data, ctx, a):
    """The batch loss of ``hinge`` or ``mistakes`` (module docstring)."""
    D_t, mask = label(data, a.min_z)
    u_t_all = ctx.gains.subset_gain(data["x_hat"], mask)

    def batch_loss(idx, inputs, a_com, a_ctrl):
        logits = com_logits(actor, **inputs)
        w = torch.as_tensor(ctx.kap[idx], dtype=torch.float32) * torch.sigmoid(logits)
        t = torch.as_tensor(D_t[idx])
        aug = w + a.margin * (~t).float()
        with torch.no_grad():
            Dh = torch.as_tensor(assign_batch(aug.double().numpy()))
        if a.target == "mistakes":
            up, down = (t & ~Dh).float(), (Dh & ~t).float()
            sp = torch.nn.functional.softplus
            l = (up * sp(-logits) + down * sp(logits)).sum((1, 2))
        else:
            l = (aug * Dh.float()).sum((1, 2)) - (w * t.float()).sum((1, 2))
        m = torch.from_numpy(mask[idx].astype(np.float32))
        same = (actor.follow_mask(a_com, inputs["csi"]) == m).all(dim=1)
        u_t = torch.from_numpy(u_t_all[idx].astype(np.float32))
        return l.clamp(min=0).mean() + command_loss(a_ctrl, u_t, m * same[:, None].float())

    return batch_loss


def agreement(net, data, kap, D_t, idx) -> tuple[float, float]:
    """The shares of the slots ``idx`` where ``net``'s device set, and its whole matching
    (the pairs), are the label's."""
    obs = Observation(t=np.zeros(len(idx), dtype=np.int64), **{k: data[k][idx] for k in KEYS})
    with torch.no_grad():
        a_com, _ = net(**obs_tensors(obs, net.use_aoi))
    D = assign_batch(a_com.double().numpy() * kap[idx])
    return (float((D.any(axis=2) == D_t[idx].any(axis=2)).all(axis=1).mean()),
            float((D == D_t[idx]).all(axis=(1, 2)).mean()))


class Context:
    """What every target needs: the scenario, the algorithm, the commands' gains, κ."""

    def __init__(self, sc, algo, cfg, data):
        self.sc, self.algo = sc, algo
        self.gains = base_gains(sc, algo, load_loss_rates(sc))
        self.kap = knowledge(cfg.knowledge, sc, data["csi"])


def train_rows(n: int, episodes: int, hold_out: int):
    """(fitted rows or None for all, held-out rows) of ``n`` slots of ``episodes`` episodes."""
    if hold_out <= 0:
        return None, np.arange(0)
    ep = np.arange(n) % episodes
    return np.flatnonzero(ep < episodes - hold_out), np.flatnonzero(ep >= episodes - hold_out)


def judges_of(spec: str) -> list[str]:
    judges = spec.split(",")
    if not judges or set(judges) - set(JUDGES):
        raise SystemExit(f"--judge: a comma-separated list of {', '.join(JUDGES)}, not "
                         f"{spec!r}")
    return judges


def paired_line(J, warm_J, name: str) -> tuple[dict, str]:
    """The figures of J (per episode) paired with the warm start's, and their line."""
    d = J - warm_J
    return ({f"{name}_J": float(J.mean()), f"{name}_paired": float(d.mean()),
             f"{name}_paired_se": _se(d)},
            f" {name} {J.mean():.2f} paired {d.mean():+.2f} ± {_se(d):.2f}")


class Judges:
    """The ``--judge`` episode sets and the warm start's per-episode J on each."""

    def __init__(self, a, warm, sc, algo):
        self.names, self.episodes = judges_of(a.judge), a.judge_episodes
        self.sc, self.algo = sc, algo
        self.warm_J = {j: judge(warm, sc, algo, j, self.episodes) for j in self.names}

    def warm_line(self) -> str:
        return "warm start J " + ", ".join(f"{self.warm_J[j].mean():.2f} ({j})"
                                           for j in self.names)

    def pair(self, net) -> tuple[dict, str]:
        """``net`` judged on each set, paired with the warm start: (figures, their line)."""
        row, msg = {}, ""
        for j in self.names:
            fig, line = paired_line(judge(net, self.sc, self.algo, j, self.episodes),
                                    self.warm_J[j], j)
            row.update(fig)
            msg += line
        return row, msg


def write_report(a, payload: dict) -> None:
    """``payload`` and the command that made it, as JSON to ``--out`` (if given)."""
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(json.dumps({"command": "python -m training.refit "
                                     + " ".join(a.argv), **payload}, indent=1) + "\n")


def run_judge(a) -> int:
    torch.set_num_threads(1)
    warm, sc, algo, _ = warm_start(a.model, a.control)
    st = torch.load(a.run, weights_only=False)
    judges = Judges(a, warm, sc, algo)
    print(judges.warm_line())
    rows = []
    for name, state in ((f"iteration {st['iteration']} (last)", st["actor"]),
                        (f"iteration {st['best'][2]} (kept)", st["best"][1])):
        net = copy.deepcopy(warm)
        net.load_state_dict(state)
        net.eval()
        fig, line = judges.pair(net)
        rows.append({"actor": name, **fig})
        print(name + ":" + line, flush=True)
    write_report(a, {"results": rows})
    return 0


def run_fit(a) -> int:
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    steps = sorted({int(s) for s in a.steps.split(",")})
    actor, sc, algo, cfg = warm_start(a.model)
    judges_of(a.judge)  # refused before the labels are read
    if a.run is not None:
        data = load_run(a.run)
    else:
        data = load_labels(a.labels, None if a.chunks is None else parse_chunks(a.chunks))
    judges = Judges(a, actor, sc, algo)
    if a.slots is not None:
        data = {k: v[:a.slots] for k, v in data.items()}
    ctx = Context(sc, algo, cfg, data)
    rows, held = train_rows(len(data["x_hat"]), a.episodes, a.hold_out)
    D_t = label(data, a.min_z)[0]
    print(f"{len(data['x_hat'])} labelled slots, {judges.warm_line()}", flush=True)
    results = []

    def checkpoint(step, net, losses):
        if step in steps:
            net.eval()
            results.append(assess(net, step, losses))
            net.train()

    def assess(net, step, losses):
        fig, line = judges.pair(net)
        r = {"steps": step, "loss": float(np.mean(losses[-100:])) if losses else None, **fig}
        msg = f"steps {step}:{line}"
        if len(held):
            fitted = rows if rows is not None else np.arange(len(data["x_hat"]))
            for part, where in (("fitted", fitted), ("held_out", held)):
                r[f"agree_{part}"], r[f"agree_pairs_{part}"] = agreement(
                    net, data, ctx.kap, D_t, where)
            msg += (f"; device sets the label's in {r['agree_fitted']:.1%} of the fitted and "
                    f"{r['agree_held_out']:.1%} of the held-out slots (matchings "
                    f"{r['agree_pairs_fitted']:.1%}, {r['agree_pairs_held_out']:.1%})")
        print(msg, flush=True)
        return r

    fitting = copy.deepcopy(actor)
    checkpoint(0, fitting, [])
    if max(steps) == 0:
        pass  # the warm start itself
    elif a.target in ("pairs", "bce", "ctrl"):
        fit(fitting, data, ctx.gains.subset_gain, sc, max(steps), a.lr, a.batch, a.seed,
            "pairs", a.min_z, com_weight=float(a.target != "ctrl"),
            ctrl_weight=float(a.target != "bce"), rows=rows, on_step=checkpoint)
    else:
        make = proximal_loss if a.target == "proximal" else hinge_loss
        adam_steps(fitting, data, make(fitting, data, ctx, a), max(steps), a.lr, a.batch,
                   a.seed, rows, checkpoint)
    write_report(a, {"target": a.target,
                     "warm_J": {j: float(v.mean()) for j, v in judges.warm_J.items()},
                     "results": results})
    return 0


# ---------------------------------------------------------------- command line


def labelled_data_args(p, needs_model: bool) -> None:
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", type=Path, help="a distillation run's DIR/state.pt (its labels)")
    src.add_argument("--labels", type=Path, help="a directory of label chunks "
                     "(python -m training.refit labels)")
    p.add_argument("--chunks", help="with --labels: the chunks FIRST:COUNT[,FIRST:COUNT…] "
                   "(default every chunk in the directory)")
    p.add_argument("--slots", type=int, help="only the first SLOTS labelled slots")
    if needs_model:
        p.add_argument("--model", required=True, help="the warm start (a trained actor's "
                       "ONNX), the one the labels were made around")


def at_least_one(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError(f"at least 1, not {n}")
    return n


def judge_args(p) -> None:
    p.add_argument("--judge", default="fresh",
                   help="comma-separated episode sets to judge on, each paired with the "
                        "warm start: fresh (1,000 held-out episodes used by no training) "
                        "and val (the 100 validation episodes the warm start was kept on, "
                        "which favour it)")
    p.add_argument("--judge-episodes", type=at_least_one,
                   help="judge on only the first this many episodes of each set")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m training.refit", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    lab = sub.add_parser("labels", help="play and label chunks of expert-played episodes")
    lab.add_argument("--model", required=True, help="the warm start (a trained actor's ONNX)")
    lab.add_argument("--base", default="alt_aoi+sa_lqr", choices=BASES,
                     help="the expert's base heuristic")
    lab.add_argument("--horizon", type=int, default=5, help="the expert's rollout horizon H")
    lab.add_argument("--futures", type=int, default=16, help="the expert's futures R")
    lab.add_argument("--neighbourhood", default="toggle", choices=NEIGHBOURHOODS,
                     help="the expert's candidates around the anchor")
    lab.add_argument("--k-se", type=float, default=1.0,
                     help="the expert keeps the anchor unless a candidate's mean + k se is "
                          "below 0")
    lab.add_argument("--anchor", default="actor", choices=ANCHORS,
                     help="the expert's candidates around the warm start's matching (actor) "
                          "or the base's")
    lab.add_argument("--control", default="follow", choices=("turns", "follow"),
                     help="the warm start's control output")
    lab.add_argument("--chunk-size", type=int, default=128, help="episodes per chunk")
    lab.add_argument("--chunks", required=True,
                     help="the chunks to write, FIRST:COUNT[,FIRST:COUNT…]")
    lab.add_argument("--seed", type=int, default=0, help="the episodes' seed")
    lab.add_argument("--out", required=True, type=Path, help="the chunks' directory")
    noi = sub.add_parser("noise", help="the labels' differences against their noise")
    labelled_data_args(noi, needs_model=False)
    noi.add_argument("--out", type=Path, help="also write the figures to this JSON file")
    jud = sub.add_parser("judge", help="judge a distillation run's actors")
    jud.add_argument("--model", required=True, help="the run's warm start (its --model)")
    jud.add_argument("--run", required=True, type=Path, help="the run's DIR/state.pt")
    jud.add_argument("--control", default="follow", choices=("turns", "follow"),
                     help="the run's control output (its --control: keep is turns)")
    judge_args(jud)
    jud.add_argument("--out", type=Path, help="write the judgements to this JSON file")
    f = sub.add_parser("fit", help="fit the warm start to stored labels, judging it")
    labelled_data_args(f, needs_model=True)
    f.add_argument("--target", required=True, choices=TARGETS,
                   help="what is fitted (module docstring)")
    f.add_argument("--min-z", type=float, default=0.0,
                   help="pairs, bce, ctrl, hinge, mistakes: the expert's decisions of at "
                        "least this many se are the label, the anchor's elsewhere (0: the "
                        "expert's everywhere); proximal: the slots given the expert's "
                        "label (inf: none)")
    f.add_argument("--weight", type=float, default=10.0,
                   help="proximal: the weight of the expert's pair targets")
    f.add_argument("--margin", type=float, default=0.05,
                   help="hinge, mistakes: the margin δ on every pair outside the label")
    f.add_argument("--steps", default="150,400,1000",
                   help="comma-separated Adam step counts to judge after (0: the warm "
                        "start itself)")
    f.add_argument("--lr", type=float, default=1e-4, help="Adam's learning rate")
    f.add_argument("--batch", type=int, default=256, help="slots per Adam step")
    f.add_argument("--seed", type=int, default=1, help="the batches' seed")
    f.add_argument("--episodes", type=int, default=32,
                   help="episodes of the labelled data: slot i is episode i mod this")
    f.add_argument("--hold-out", type=int, default=0,
                   help="fit only the first EPISODES - HOLD_OUT episodes and report the "
                        "device sets' agreement with the label on both parts")
    judge_args(f)
    f.add_argument("--out", type=Path, help="write the judgements to this JSON file")
    return ap


def main(argv=None) -> int:
    a = parser().parse_args(argv)
    a.argv = sys.argv[1:] if argv is None else list(argv)  # the command its reports record
    torch.set_num_threads(1)
    return {"labels": run_labels, "noise": run_noise, "judge": run_judge,
            "fit": run_fit}[a.command](a)


if __name__ == "__main__":
    raise SystemExit(main())
