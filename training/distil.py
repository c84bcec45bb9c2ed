"""Distil the rollout expert (sim.rollout) into a GCA actor by DAgger.

``python -m training.distil --model models/gca-L5-N5-M5.onnx --out DIR [--iterations 3]``

The warm start is a trained actor, rebuilt from its ONNX file (training.reexport). Each
iteration plays ``--episodes`` TRAIN-purpose episodes (ids from ``DISTIL_EPISODE0``, used by
no other run), with the expert acting in the first iteration and the actor afterwards, and
labels every visited state with the expert's matching there. The actor is then fitted to
the aggregated labels (``--loss``):

- ``push``: a_com to the actor's own a_com at labelling time, pushed up tenfold (at most
  1) on the channels of a device the expert schedules and the actor does not, and down
  tenfold on those of a device the actor schedules and the expert does not; log-MSE on
  the usable pairs (κ > ½);
- ``pairs``: binary cross-entropy of the scheduling logits (the prior's included) against
  the expert's matching per device: 1 on the usable pairs of a device it schedules, 0 on
  the pairs of one it leaves out, so a device the expert schedules out of its turn is
  pushed all the way past the matching's threshold rather than tenfold;
- ``cost``: cross-entropy between a distribution over the slot's candidate matchings (the
  base's and its neighbourhood, sim.rollout) and the actor's: the target is the softmin of
  the expert's estimated cost differences to the base, at a temperature ``--tau`` times
  the slot's median standard error of those differences, so a candidate k se better than
  another gets e^{k/τ} times its weight and candidates within the noise share it; the
  actor's score of a candidate is the sum of its scheduling logits on the candidate's
  (device, channel) pairs, the log-likelihood of that pair set under independent
  Bernoulli pairs (up to a constant common to the candidates);
- a_ctrl: sa_lqr over the expert's actuator set, on those actuators (with ``pairs`` and
  ``cost`` only in the states where the actor's own actuator mask is that set).

``--anchor actor`` builds the expert's candidates around the current actor's own matching in
every visited state (its max-weight matching of κ ⊙ a_com, with toggles of that weight
matrix; sim.rollout ``act(obs, anchor=…)``) instead of the base's, in every iteration (the
expert-played first one included), so the ranked set holds what the actor does; the
cost differences, gains and the ``base`` fallback of ``--min-z`` are then against the
actor's matching.

``--control follow`` gives the actor the ``follow`` control output (training.policies):
the commands are sa_lqr over the actuators its scheduling branch marks instead of the
warm start's (``turns``: alt_aoi's turns), so a matching that departs from the turns is
commanded for. After every iteration the actor is judged on ``--judge`` episodes, paired
episode by episode with the warm start: ``fresh`` (default), 1,000 held-out TRAIN episodes
used by no training (ids from ``JUDGE_EPISODE0``); ``val``, the 100 validation episodes of
training (ids from ``VAL_EPISODE0``), on which the warm start was kept as the best of its
run and so is ahead of any other actor by that selection alone. The iteration with the
lowest mean paired difference (the warm start's is 0) is exported and evaluated on the
SPEC §2 EVAL episodes, paired with the expert's base and the warm start. Writes
DIR/actor.onnx, DIR/distil.json and DIR/distil.log; DIR/state.pt after each iteration
(``--resume`` continues from it, on the same ``--judge``).
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
import onnx
import torch

from sim.calibrate import load_loss_rates
from sim.env import TRAIN, BatchedEnv
from sim.evaluate import _se, evaluate_policy, paired
from sim.onnx_policy import OnnxPolicy
from sim.rollout import BASES, NEIGHBOURHOODS, RolloutPolicy
from wncs.mappings import knowledge, success_weights
from wncs.policies import Observation, make_policy

from .algos import ActorPolicy, make_algorithm, obs_tensors
from .builder import base_gains
from .config import JUDGES, TrainConfig
from .export import export_actor
from .policies import BINARY_MASKS
from .reexport import rebuild

DISTIL_EPISODE0 = 4_000_000  # TRAIN-purpose episode ids of the distillation's own data
PUSH = 10.0  # the factor a device's a_com is pushed by where the expert disagrees
KEYS = ("x_hat", "P", "u_prev", "csi", "aoi")
LOSSES = ("push", "pairs", "cost")
ANCHORS = ("base", "actor")


def candidate_width(neighbourhood: str, D: int) -> int:
    """The most candidates of one slot (sim.rollout's neighbourhoods): the stored width."""
    return {"base": 1, "toggle": 1 + D, "pairs": 1 + D + D * (D - 1) // 2}[neighbourhood]


def pad_candidates(last_candidates, width: int):
    """(channel vectors (B, C, M+N) int16, -1 also as padding; mean cost difference to the
    base (B, C), +inf on the padding; its standard error (B, C)) of a slot's candidates."""
    B, D = len(last_candidates), last_candidates[0][0].shape[1]
    ch = np.full((B, width, D), -1, dtype=np.int16)
    diff = np.full((B, width), np.inf)
    se = np.zeros((B, width))
    for b, (c, m, s) in enumerate(last_candidates):
        n = len(c)
        ch[b, :n], diff[b, :n], se[b, :n] = c, m, s
    return ch, diff, se


def cost_targets(diff, se, tau: float) -> tuple[np.ndarray, np.ndarray]:
    """(target (S, C), slot weight (S,)) of the ``cost`` loss: per slot the softmin of the
    candidates' mean cost differences at temperature τ·s, s the median standard error of
    the non-base candidates' differences (robust to one candidate whose loop runs away);
    the padding (diff = +inf) gets 0. Weight 1 on the slots with at least two candidates
    and s > 0, else 0 (nothing to rank)."""
    if not tau > 0:
        raise ValueError(f"tau must be above 0 (the softmin's temperature), not {tau}")
    valid = np.isfinite(diff)
    n = valid.sum(axis=1)
    other = valid.copy()
    other[:, 0] = False
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN: a slot of one candidate
        s = np.nan_to_num(np.nanmedian(np.where(other, se, np.nan), axis=1), nan=0.0)
    ok = (n > 1) & (s > 0)
    z = np.where(valid, -np.where(valid, diff, 0.0) / (tau * np.where(ok, s, 1.0))[:, None],
                 -np.inf)
    z = z - z.max(axis=1, keepdims=True)
    q = np.exp(z)
    q /= q.sum(axis=1, keepdims=True)
    return q, ok.astype(np.float64)


def candidate_scores(logits, cand):
    """The actor's score (S, C) of each candidate: the sum of its scheduling logits (S, M+N,
    L) on the candidate's (device, channel) pairs (cand (S, C, M+N), -1: not scheduled)."""
    c = torch.as_tensor(np.asarray(cand, dtype=np.int64))
    on = (c >= 0).to(logits.dtype)
    lg = logits[:, None].expand(-1, c.shape[1], -1, -1)
    picked = lg.gather(3, c.clamp(min=0)[..., None]).squeeze(-1)  # (S, C, M+N)
    return (picked * on).sum(dim=2)


def cost_loss(logits, cand, q, w, valid):
    """Σ_slots w · CE(q, softmax(scores over the slot's candidates)) / Σ w, the softmax
    over the ``valid`` (S, C) candidates (the padding left out)."""
    q, w = torch.as_tensor(q, dtype=logits.dtype), torch.as_tensor(w, dtype=logits.dtype)
    sc = candidate_scores(logits, cand)
    pad = ~torch.as_tensor(np.asarray(valid, dtype=bool))
    sc = sc.masked_fill(pad, -torch.inf)
    logp = torch.log_softmax(sc, dim=1).masked_fill(pad, 0.0)
    return -(w * (q * logp).sum(dim=1)).sum() / w.sum().clamp(min=1.0)


def expert_targets(a_com, D_s, D_e, M: int) -> tuple[np.ndarray, np.ndarray]:
    """(a_com target (B, M+N, L), the expert's actuator set (B, N) bool): the actor's own
    a_com where the expert's matching agrees with the actor's on a device, ``PUSH`` times
    it (at most 1) on the channels of a device the expert schedules and the actor does
    not, 1/``PUSH`` times it on those of a device the actor schedules and the expert does
    not."""
    s_e, s_s = D_e.any(axis=2), D_s.any(axis=2)
    tgt = np.where((s_e & ~s_s)[:, :, None], np.minimum(PUSH * a_com, 1.0),
                   np.where((s_s & ~s_e)[:, :, None], a_com / PUSH, a_com))
    return tgt, D_e[:, M:].any(axis=2)


def pair_targets(D_e, kap) -> tuple[np.ndarray, np.ndarray]:
    """(target (B, M+N, L), weight (B, M+N, L)) of the ``pairs`` loss: 1 on the usable
    pairs (κ > ½) of a device the expert schedules, 0 on every pair of a device it does not
    schedule; weight 1 there, 0 on the unusable pairs of a scheduled device (the matching
    does not use them)."""
    usable = kap > 0.5
    sched = D_e.any(axis=2, keepdims=True)
    tgt = (sched & usable).astype(np.float64)
    w = np.where(sched, usable, True).astype(np.float64)
    return tgt, w


def com_logits(actor, x_hat, P, u_prev, csi, aoi=None):
    """The actor's scheduling logits (B, M+N, L), the prior's included: a_com = σ(logits)."""
    logits = actor.com_branch(actor.features(x_hat, P, u_prev, csi, aoi))
    if actor.com_prior:
        logits = logits + actor.prior_logits(x_hat, P, aoi)
    return logits.reshape((-1,) + actor.com)


def collect(actor, algo, expert, sc, seed: int, episodes, expert_acts: bool,
            anchor: str = "base") -> dict:
    """Play the episodes (expert or actor acting) and label every state with the expert;
    ``anchor`` ``actor``: the expert's candidates around the actor's own matching (``base``
    then records that matching, the one the expert's gains are measured against)."""
    if anchor not in ANCHORS:
        raise ValueError(f"anchor must be one of {ANCHORS}, not {anchor!r}")
    env = BatchedEnv(sc, len(episodes), 100)
    obs = env.reset(seed, episodes, TRAIN)
    student = ActorPolicy(actor, sc, algo)
    student.reset(env.policy_rngs())
    expert.reset(env.policy_rngs())
    data = {k: [] for k in KEYS + ("target", "mask", "expert", "base", "gain", "gain_se",
                                   "cand", "cand_diff", "cand_se")}
    width = candidate_width(expert.neighbourhood, sc.D)
    for _ in range(env.horizon):
        D_s, u_s = student.act(obs)
        with torch.no_grad():
            a_com = actor(**obs_tensors(obs, actor.use_aoi))[0].double().numpy()
        if anchor == "actor":
            kap = knowledge(algo.cfg.knowledge, sc, obs.csi)
            D_e, u_e = expert.act(obs, anchor=D_s, anchor_weights=a_com * kap)
        else:
            D_e, u_e = expert.act(obs)
        q, m = expert_targets(a_com, D_s, D_e, sc.M)
        for k in KEYS:
            data[k].append(np.array(getattr(obs, k)))
        data["target"].append(q)
        data["mask"].append(m)
        data["expert"].append(np.asarray(D_e, dtype=bool))
        data["base"].append(np.asarray(expert.last_anchor, dtype=bool))
        data["gain"].append(expert.last_gain.copy())
        data["gain_se"].append(expert.last_gain_se.copy())
        for k, v in zip(("cand", "cand_diff", "cand_se"),
                        pad_candidates(expert.last_candidates, width), strict=True):
            data[k].append(v)
        D, u = (D_e, u_e) if expert_acts else (D_s, u_s)
        obs, info, _ = env.step(D, u)
        expert.observe(D, info["delivered"])
    return {k: np.concatenate(v) for k, v in data.items()}


def confident_labels(data, min_z: float) -> tuple[np.ndarray, np.ndarray]:
    """(matching (S, M+N, L), actuator set (S, N)) to clone: the expert's where its
    estimated gain over the base is at least ``min_z`` standard errors, else the base's."""
    keep = data["gain"] >= min_z * data["gain_se"]
    D = np.where(keep[:, None, None], data["expert"], data["base"])
    return D, D[:, -data["mask"].shape[1]:].any(axis=2)


def weighted_bce(logits, tgt, w):
    """Σ w · BCE(logits, tgt) / Σ w over a batch's (device, channel) pairs."""
    bce = torch.nn.functional.binary_cross_entropy_with_logits(logits, tgt, reduction="none")
    return (w * bce).sum() / w.sum()


def command_loss(a_ctrl, u_t, m):
    """The commands' squared error to ``u_t`` (B, N), relative to 1 + ‖u_t‖, on the
    actuators of the mask ``m`` (B, N), averaged over those."""
    scale = 1.0 + u_t.norm(dim=1, keepdim=True)
    return ((m * (a_ctrl - u_t) / scale) ** 2).sum() / m.sum().clamp(min=1.0)


def adam_steps(actor, data, batch_loss, steps: int, lr: float, batch: int, seed: int,
               rows=None, on_step=None) -> list[float]:
    """``steps`` Adam steps (gradient norm clipped at 1) on ``batch_loss(idx, inputs,
    a_com, a_ctrl)`` over batches of ``batch`` slots drawn with replacement from ``rows``
    (default: all of ``data``) by a generator of ``seed``; ``on_step(step, actor, losses)``
    after each step, with the losses so far. The losses of the steps."""
    gen = np.random.default_rng(seed)
    opt = torch.optim.Adam(actor.parameters(), lr=lr)
    n = len(data["x_hat"]) if rows is None else len(rows)
    losses = []
    actor.train()
    for step in range(1, steps + 1):
        idx = gen.integers(n, size=min(batch, n))
        if rows is not None:
            idx = rows[idx]
        obs = Observation(t=np.zeros(len(idx), dtype=np.int64),
                          **{k: data[k][idx] for k in KEYS})
        inputs = obs_tensors(obs, actor.use_aoi)
        a_com, a_ctrl = actor(**inputs)
        loss = batch_loss(idx, inputs, a_com, a_ctrl)
        opt.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(actor.parameters(), 1.0)
        opt.step()
        losses.append(float(loss.detach()))
        if on_step is not None:
            on_step(step, actor, losses)
    actor.eval()
    return losses


def fit(actor, data, subset_gain, sc, steps: int, lr: float, batch: int, seed: int,
        loss_kind: str = "push", min_z: float = 0.0, tau: float = 1.0, *,
        com_weight: float = 1.0, ctrl_weight: float = 1.0, rows=None,
        on_step=None) -> float:
    """Adam on the cloning loss (``push``, ``pairs`` or ``cost``, module docstring) over
    the aggregated labels (``pairs``: the expert's decisions of at least ``min_z`` standard
    errors of gain, :func:`confident_labels`; ``cost``: the softmin target of temperature
    ``tau``, :func:`cost_targets`), its a_com and command terms weighted ``com_weight`` and
    ``ctrl_weight``, the batches drawn from ``rows`` (:func:`adam_steps`); the last 100
    steps' mean loss."""
    if loss_kind == "pairs" and min_z > 0:
        D_all, mask_all = confident_labels(data, min_z)
        data = {**data, "expert": D_all, "mask": mask_all}
    u_t_all = subset_gain(data["x_hat"], data["mask"])
    kap_all = success_weights(sc, data["csi"])
    if loss_kind == "cost":
        q_all, w_all = cost_targets(data["cand_diff"], data["cand_se"], tau)
        valid_all = np.isfinite(data["cand_diff"])

    def batch_loss(idx, inputs, a_com, a_ctrl):
        m = torch.from_numpy(data["mask"][idx].astype(np.float32))
        if loss_kind in ("pairs", "cost"):
            if loss_kind == "pairs":
                tgt, w = (torch.from_numpy(v.astype(np.float32))
                          for v in pair_targets(data["expert"][idx], kap_all[idx]))
                loss = weighted_bce(com_logits(actor, **inputs), tgt, w)
            else:
                loss = cost_loss(com_logits(actor, **inputs), data["cand"][idx],
                                 q_all[idx], w_all[idx], valid_all[idx])
            if actor.control_output == "follow":  # the commands only where they will apply
                same = (actor.follow_mask(a_com, inputs["csi"]) == m).all(dim=1)
                m = m * same[:, None].float()
        else:
            w = torch.from_numpy((kap_all[idx] > 0.5).astype(np.float32)) + 0.05
            tgt = torch.from_numpy(np.log(data["target"][idx] + 1e-4).astype(np.float32))
            loss = (w * (torch.log(a_com + 1e-4) - tgt) ** 2).sum() / w.sum()
        u_t = torch.from_numpy(u_t_all[idx].astype(np.float32))
        return com_weight * loss + ctrl_weight * command_loss(a_ctrl, u_t, m)

    losses = adam_steps(actor, data, batch_loss, steps, lr, batch, seed, rows, on_step)
    return float(np.mean(losses[-100:]))


def with_control(actor, control: str):
    """A copy of ``actor`` with another binary-mask control output (``turns`` ↔ ``follow``):
    the same parameters and the same solve, over another actuator set."""
    if actor.control_output not in BINARY_MASKS or control not in BINARY_MASKS:
        raise ValueError(f"cannot switch control output '{actor.control_output}' to "
                         f"'{control}' (only {' and '.join(BINARY_MASKS)})")
    new = copy.deepcopy(actor)
    new.control_output = control
    return new


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.distil", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", required=True, help="the warm start (a trained actor's ONNX)")
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--base", default="voi+sa_lqr", choices=BASES)
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--episodes", type=int, default=32, help="episodes per iteration")
    ap.add_argument("--steps", type=int, default=1500, help="Adam steps per iteration")
    ap.add_argument("--lr", type=float, default=1e-4)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--horizon", type=int, default=10)
    ap.add_argument("--futures", type=int, default=32)
    ap.add_argument("--neighbourhood", default="toggle", choices=NEIGHBOURHOODS)
    ap.add_argument("--k-se", type=float, default=1.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--eval-episodes", type=int, default=100)
    ap.add_argument("--loss", default="pairs", choices=LOSSES,
                    help="the a_com cloning loss (module docstring)")
    ap.add_argument("--tau", type=float, default=1.0,
                    help="cost: the softmin temperature, in units of each slot's median "
                         "standard error of the candidates' cost differences")
    ap.add_argument("--min-z", type=float, default=0.0,
                    help="pairs: clone the expert only where its estimated gain is at least "
                         "this many standard errors, the base elsewhere")
    ap.add_argument("--control", default="keep", choices=("keep", "follow"),
                    help="keep the warm start's control output, or command the actuators "
                         "the scheduling branch marks (follow)")
    ap.add_argument("--anchor", default="base", choices=ANCHORS,
                    help="build the expert's candidates around the base's matching or the "
                         "current actor's own (module docstring)")
    ap.add_argument("--judge", default="fresh", choices=tuple(JUDGES),
                    help="the episodes an iteration is judged on against the warm start: "
                         "fresh (1,000 used by no training) or val (the 100 validation "
                         "episodes the warm start was kept on, which favour it)")
    ap.add_argument("--resume", action="store_true")
    a = ap.parse_args(argv)
    if not a.tau > 0:
        ap.error(f"--tau must be above 0 (the softmin's temperature), not {a.tau}")
    torch.set_num_threads(1)
    torch.manual_seed(a.seed)
    out = a.out
    out.mkdir(parents=True, exist_ok=True)
    logf = open(out / "distil.log", "a")

    def log(msg):
        logf.write(msg + "\n")
        logf.flush()
        print(msg, flush=True)

    actor, sc, meta, _ = rebuild(onnx.load(a.model), a.model)
    cfg = TrainConfig.from_dict(json.loads(meta["config"]))
    algo = make_algorithm(cfg)
    warm = copy.deepcopy(actor)
    if a.control == "follow":
        actor = with_control(actor, "follow")
        cfg.control_output = "follow"
        meta = {**meta, "config": json.dumps(cfg.to_dict()), "control_output": "follow"}
    lr_ = load_loss_rates(sc)
    gains = base_gains(sc, algo, lr_)
    expert = RolloutPolicy(sc, lr_, base=a.base, horizon=a.horizon, futures=a.futures,
                           neighbourhood=a.neighbourhood, k_se=a.k_se)

    judge0, judged = JUDGES[a.judge]

    def validate(net):
        return evaluate_policy(sc, ActorPolicy(net, sc, algo), judged, a.seed, purpose=TRAIN,
                               episode0=judge0)["episode_J"]

    def score(ep_J):  # (J, paired difference to the warm start, its se)
        d = np.asarray(ep_J) - warm_J
        return float(np.mean(ep_J)), float(d.mean()), _se(d)

    state_path = out / "state.pt"
    if a.resume and state_path.exists():
        st = torch.load(state_path, weights_only=False)
        if st.get("judge", "val") != a.judge:
            ap.error(f"{state_path} was judged on the {st.get('judge', 'val')} episodes, "
                     f"not {a.judge}: resume it with --judge {st.get('judge', 'val')}")
        actor.load_state_dict(st["actor"])
        warm_J = st["warm_J"]
        data, history, best, it0 = st["data"], st["history"], st["best"], st["iteration"]
        log(f"resumed after iteration {it0}")
    else:
        warm_J = validate(warm)
        J0 = float(np.mean(warm_J))
        data, history, best, it0 = None, [{"iteration": 0, "val_J": J0, "val_diff": 0.0}], (
            0.0, copy.deepcopy(actor.state_dict()), 0), 0
        log(f"warm start {a.model}: J {J0:.2f} on the {a.judge} episodes")
        if a.control == "follow":
            J, d, se = score(validate(actor))
            history[0]["val_J_follow"], history[0]["val_diff_follow"] = J, d
            log(f"warm start with the follow control: J {J:.2f}, paired "
                f"{d:+.2f} ± {se:.2f}")
    for it in range(it0 + 1, a.iterations + 1):
        t0 = time.perf_counter()
        eps = DISTIL_EPISODE0 + (it - 1) * a.episodes + np.arange(a.episodes)
        new = collect(actor, algo, expert, sc, a.seed, eps, expert_acts=(it == 1),
                      anchor=a.anchor)
        data = new if data is None else {k: np.concatenate([data[k], new[k]]) for k in data}
        t1 = time.perf_counter()
        loss = fit(actor, data, gains.subset_gain, sc, a.steps, a.lr, a.batch, a.seed + it,
                   a.loss, a.min_z, a.tau)
        J, d, se = score(validate(actor))
        if d < best[0]:
            best = (d, copy.deepcopy(actor.state_dict()), it)
        history.append({"iteration": it, "val_J": J, "val_diff": d, "val_diff_se": se,
                        "loss": loss, "states": len(data["target"]),
                        "label_s": t1 - t0, "fit_s": time.perf_counter() - t1,
                        "expert_changed_share": expert.stats["changed"]
                        / max(expert.stats["plant_slots"], 1)})
        log(f"iteration {it}: {len(data['target'])} labelled states, loss {loss:.4g}, "
            f"{a.judge} J {J:.2f}, paired with the warm start {d:+.2f} ± {se:.2f} "
            f"(best {best[0]:+.2f} at {best[2]}); labels "
            f"{t1 - t0:.0f} s, fit {time.perf_counter() - t1:.0f} s")
        torch.save({"actor": actor.state_dict(), "data": data, "history": history,
                    "best": best, "iteration": it, "warm_J": warm_J, "judge": a.judge},
                   state_path.with_suffix(".tmp"))
        state_path.with_suffix(".tmp").replace(state_path)
    actor.load_state_dict(best[1])
    m = {k: v for k, v in meta.items() if k not in ("reexported_from_sha256",
                                                     "reexport_git_commit", "solver")}
    m.update({"distilled_from": Path(a.model).name, "distil_iteration": str(best[2]),
              "distil_expert": f"rollout({a.base}) H={a.horizon} R={a.futures} "
                               f"{a.neighbourhood} k_se={a.k_se}"
                               + (" anchor=actor" if a.anchor == "actor" else "")})
    res = evaluate_policy(sc, ActorPolicy(actor, sc, algo), a.eval_episodes, 0)
    exported = None
    try:
        path = export_actor(actor, out / "actor.onnx", sc, m)
        exported = evaluate_policy(sc, OnnxPolicy(path, sc), a.eval_episodes, 0)
    except (ValueError, NotImplementedError) as e:
        log(f"no ONNX export: {e}")
    warm_res = evaluate_policy(sc, OnnxPolicy(a.model, sc), a.eval_episodes, 0)
    base = evaluate_policy(sc, make_policy(a.base, sc, lr_), a.eval_episodes, 0)
    report = {"command": "python -m training.distil " + " ".join(
                  sys.argv[1:] if argv is None else argv),
              "J": res["J"], "J_se": res["J_se"], "evaluated": "torch actor",
              "onnx": None if exported is None else {
                  "J": exported["J"], "J_se": exported["J_se"], **paired(exported, base)},
              "kept_iteration": best[2], "judge": a.judge,
              "history": history,
              "vs_base": {"policy": a.base, "J": base["J"], "J_se": base["J_se"],
                          **paired(res, base)},
              "vs_warm_start": {"J": warm_res["J"], "J_se": warm_res["J_se"],
                                **paired(res, warm_res)},
              "episode_J": np.asarray(res["episode_J"]).tolist()}
    (out / "distil.json").write_text(json.dumps(report, indent=1) + "\n")
    log(f"EVAL ({a.eval_episodes} episodes): distilled {res['J']:.2f} ± {res['J_se']:.2f}; "
        f"{a.base} {base['J']:.2f}, paired {report['vs_base']['diff']:+.2f} ± "
        f"{report['vs_base']['diff_se']:.2f}; warm start {warm_res['J']:.2f}, paired "
        f"{report['vs_warm_start']['diff']:+.2f} ± {report['vs_warm_start']['diff_se']:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
