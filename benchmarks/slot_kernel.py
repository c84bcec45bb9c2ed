"""The compiled slot kernels (wncs/kernels.py) against the numpy functions they replace.

Every figure beside the unit of the step-latency goals, timed in this process in blocks
between the others (one onnxruntime run, B = 1, one intra-op thread, of the fixed
95→300→200→100→55 MLP, ``benchmarks.actor_cost.unit_mlp``):

(a) each kernel and its numpy reference on the same inputs, called in turn: the mKF slot
    (update and predict, with P = R Rᵀ and the costs), the prediction alone, κ(G), the
    schedule-aware gain, and the one-plant schedule of sa_aoi; at L5-N5-M5 and L20-N20-M20;
(b) the whole in-process step, ``InprocService.step`` (request dict in, reply dict out),
    with the kernels and on the numpy references (the fallback where numba is missing),
    two plants stepped in turn in one process on the same simulated radio draws: gca at
    L5-N5-M5 and L20-N20-M20, sa_aoi+sa_lqr and round_robin+lqr at L5-N5-M5; p50, p99;
(c) the first step after start: a fresh process per path, the service built, one plant
    created, its first step timed against the p50 of its steps 900–1000;
(d) what the kernel step still spends: a cProfile of the kernel path (tottime per step).

    python -m benchmarks.slot_kernel [--quick] [--md docs/results/slot-kernel.md]
"""

from __future__ import annotations

import argparse
import cProfile
import gc
import json
import os
import platform
import pstats
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.actor_cost import session as ort_session
from benchmarks.actor_cost import unit_mlp
from service.inproc import InprocService
from sim.env import EVAL, PlantRadio
from sim.harness import parse_reply, play_slot
from sim.paths import scenario_path
from wncs import estimator, kernels
from wncs.mappings import success_weights
from wncs.policies import Observation
from wncs.scenario import load
from wncs.slot import OnePlant, kappa

ROOT = Path(__file__).resolve().parents[1]
ns = time.perf_counter_ns
# (policy, scenario, goal of the step's p50 in units, or None)
STEPS = (("gca", "L5-N5-M5", 4.0), ("sa_aoi+sa_lqr", "L5-N5-M5", 2.0),
         ("round_robin+lqr", "L5-N5-M5", None), ("gca", "L20-N20-M20", 12.0))


def stats(a) -> dict:
    a = np.asarray(a, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "n": int(a.size)}


class Unit:
    """The unit MLP; its p50 over every block of the run, and per block."""

    def __init__(self):
        self.sess = ort_session(unit_mlp())
        rng = np.random.default_rng(0)
        self.feeds = [{"x": rng.standard_normal((1, 95)).astype(np.float32)}
                      for _ in range(16)]
        self.blocks: list[np.ndarray] = []

    def block(self, runs: int = 300) -> float:
        t = np.empty(runs)
        for i in range(runs + 30):
            f = self.feeds[i % 16]
            t0 = ns()
            self.sess.run(None, f)
            if i >= 30:
                t[i - 30] = (ns() - t0) / 1e3
        self.blocks.append(t)
        return float(np.median(t))

    def summary(self) -> dict:
        meds = [float(np.median(t)) for t in self.blocks]
        return {**stats(np.concatenate(self.blocks)), "block_p50_min": min(meds),
                "block_p50_max": max(meds)}


def timed_pair(fa, fb, n: int) -> tuple[dict, dict]:
    """fa and fb called in turn n times (after a warm-up): their µs stats."""
    for _ in range(50):
        fa(), fb()
    ta, tb = np.empty(n), np.empty(n)
    for i in range(n):
        t0 = ns()
        fa()
        t1 = ns()
        fb()
        t2 = ns()
        ta[i], tb[i] = (t1 - t0) / 1e3, (t2 - t1) / 1e3
    return stats(ta), stats(tb)


# --------------------------------------------------------------------------- (a) kernels
def kernel_rows(name: str, k, unit: Unit, n: int) -> list[dict]:
    sc = load(scenario_path(name))
    rng = np.random.default_rng(0)
    fast = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W, kernels=k)
    ref = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    Q = np.ascontiguousarray(sc.Q)
    x = rng.standard_normal(sc.K)
    R = ref.factor(np.eye(sc.K) * 3.0)
    y, u = rng.standard_normal(sc.M), rng.standard_normal(sc.N)
    received = rng.random(sc.M) < 0.8
    G = 10.0 ** rng.integers(-9, -1, size=(sc.D, sc.L)).astype(np.float64)
    aoi = rng.integers(0, 20, size=sc.D)
    P = ref.cov(R)
    from sim.calibrate import load_loss_rates
    from wncs.policies import make_policy

    pol = make_policy("sa_aoi+sa_lqr", sc, load_loss_rates(sc))
    one_k, one_n = OnePlant(pol, k), OnePlant(pol, None)
    obs = Observation(t=np.array([0]), x_hat=x[None], P=P[None], u_prev=u[None], csi=G[None],
                      aoi=aoi[None])
    D = one_n.schedule(0, x, P, u, G, aoi)

    def batched(obs):  # what the step ran before: Policy.act's parts on a batch of one
        Db = pol.scheduler.schedule(obs)
        scheduled = Db[:, sc.M:].any(axis=2)
        return np.where(scheduled, pol.controller.control(obs, scheduled), 0.0)

    rows = []
    cases = [
        ("mKF slot: update + predict, P and costs (LoopFilter.step_prior)",
         lambda: fast.step_prior(x, R, y, received, u, Q),
         lambda: ref.step_prior(x, R, y, received, u, Q)),
        ("mKF prediction alone (LoopFilter.predict)",
         lambda: fast.predict(x, R, u), lambda: ref.predict(x, R, u)),
        ("κ(G) = 1 − ε(γ) (wncs.slot.kappa / wncs.mappings.success_weights)",
         lambda: kappa("success", sc, G, k), lambda: success_weights(sc, G)),
        ("schedule-aware gain over the scheduled actuators",
         lambda: one_k.control(x, D), lambda: one_n.control(x, D)),
        ("sa_aoi schedule, one plant (κ, weights, MBGM)",
         lambda: one_k.schedule(0, x, P, u, G, aoi), lambda: one_n.schedule(0, x, P, u, G, aoi)),
        ("sa_aoi+sa_lqr decision: one-plant kernels against the batched policy, B = 1",
         lambda: one_k.control(x, one_k.schedule(0, x, P, u, G, aoi)), lambda: batched(obs)),
    ]
    for what, fa, fb in cases:
        u_before = unit.block()
        a, b = timed_pair(fa, fb, n)
        u_after = unit.block()
        unit_us = 0.5 * (u_before + u_after)
        rows.append({"scenario": name, "what": what, "kernel": a, "numpy": b,
                     "unit_us": unit_us})
    return rows


# --------------------------------------------------------------------------- (b) the step
def paired_steps(policy: str, name: str, n: int, unit: Unit, warm: int = 100) -> dict:
    """The same plant on the kernels and on the numpy references, stepped in turn."""
    sc = load(scenario_path(name))
    svcs = {"kernel": InprocService(), "numpy": InprocService()}
    svcs["numpy"].plants.kernels = None  # as where numba is missing
    radios = {}
    for label, svc in svcs.items():
        svc.create("p", {"scenario": name, "policy": policy, "seed": 0})
        if not svc.wait_ready("p", 120):
            raise RuntimeError(f"{policy} at {name} was not ready")
        radio = PlantRadio(sc, 1)
        radio.reset(0, np.arange(1), EVAL)
        radios[label] = [radio, [], [], 0]
    lat = {k: [] for k in svcs}
    fb = dict.fromkeys(svcs, 0)
    gc.collect()
    gc.freeze()  # as the service does after start-up (service/app.py)
    block = max(50, n // 8)
    units = []
    for i in range(warm + n):
        if i % block == 0:
            units.append(unit.block(200))
        for label in (("kernel", "numpy") if i % 2 == 0 else ("numpy", "kernel")):
            radio, meas, acks, s = radios[label]
            body = {"slot": s, "csi": radio.csi[0].tolist(), "measurements": meas,
                    "acks": acks}
            t0 = ns()
            rep = svcs[label].step("p", body)
            dt = (ns() - t0) / 1e3
            if i >= warm:
                lat[label].append(dt)
            fb[label] += bool(rep["fallback"])
            Dm, u, _ = parse_reply(rep, s, sc)
            u_rx, m2, a2 = play_slot(radio, Dm[None], u[None])
            radio.advance(u_rx)
            radios[label] = [radio, m2[0], a2[0], s + 1]
    gc.unfreeze()
    if any(fb.values()):
        raise RuntimeError(f"{policy} at {name}: steps answered by the fallback {fb}")
    out = {"policy": policy, "scenario": name, "unit_us": float(np.median(units))}
    for label in svcs:
        out[label] = stats(lat[label])
    out["svc"] = svcs["kernel"]
    out["radio"] = radios["kernel"]
    return out


def profile_kernel(r: dict, steps: int, top: int = 14) -> list[tuple[str, float]]:
    """cProfile of ``steps`` more kernel-path steps of the plant of ``r``: the functions
    with the most time of their own, µs per step (profiled, so inflated)."""
    svc, (radio, meas, acks, s) = r["svc"], r["radio"]
    sc = svc.plants.get("p").sc
    pr = cProfile.Profile()
    for _ in range(steps):
        body = {"slot": s, "csi": radio.csi[0].tolist(), "measurements": meas, "acks": acks}
        pr.enable()
        rep = svc.step("p", body)
        pr.disable()
        Dm, u, _ = parse_reply(rep, s, sc)
        u_rx, m2, a2 = play_slot(radio, Dm[None], u[None])
        radio.advance(u_rx)
        meas, acks, s = m2[0], a2[0], s + 1
    st = pstats.Stats(pr)
    rows = []
    for (file, line, fn), (_cc, _nc, tt, _ct, _callers) in st.stats.items():
        where = f"{Path(file).name}:{line}({fn})" if line else fn
        rows.append((where, tt / steps * 1e6))
    rows.sort(key=lambda t: -t[1])
    total = sum(t for _, t in rows)
    return [("(all, profiled)", total)] + rows[:top]


# --------------------------------------------------------------------------- (c) first step
_FIRST = r"""
import json, sys, time
import numpy as np
t0 = time.perf_counter()
from service.inproc import InprocService
from sim.env import EVAL, PlantRadio
from sim.harness import parse_reply, play_slot
from wncs import kernels
from wncs.scenario import load
from sim.paths import scenario_path
name, policy = sys.argv[1], sys.argv[2]
svc = InprocService()
if sys.argv[3] == "numpy":
    svc.plants.kernels = None
svc.create("p", {"scenario": name, "policy": policy, "seed": 0})
svc.wait_ready("p", 120)
start_s = time.perf_counter() - t0
sc = load(scenario_path(name))
radio = PlantRadio(sc, 1); radio.reset(0, np.arange(1), EVAL)
meas, acks, lat = [], [], []
for s in range(1001):
    body = {"slot": s, "csi": radio.csi[0].tolist(), "measurements": meas, "acks": acks}
    t = time.perf_counter_ns()
    rep = svc.step("p", body)
    lat.append((time.perf_counter_ns() - t) / 1e3)
    D, u, _ = parse_reply(rep, s, sc)
    u_rx, m2, a2 = play_slot(radio, D[None], u[None]); radio.advance(u_rx)
    meas, acks = m2[0], a2[0]
print(json.dumps({"first": lat[0], "second": lat[1], "p50_900": float(np.median(lat[900:])),
                  "p99_100": float(np.percentile(lat[100:], 99)),
                  "start_s": start_s, "kernels": kernels.status()}))
"""


def first_steps(name: str, policy: str, path: str) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("WNCS_")}
    p = subprocess.run([sys.executable, "-c", _FIRST, name, policy, path], cwd=ROOT, env=env,
                       capture_output=True, text=True, timeout=600)
    if p.returncode != 0:
        raise RuntimeError(p.stderr[-2000:])
    return {"scenario": name, "policy": policy, "path": path,
            **json.loads(p.stdout.strip().splitlines()[-1])}


# --------------------------------------------------------------------------- report
def machine() -> str:
    try:
        cpu = next(line.split(":", 1)[1].strip() for line in open("/proc/cpuinfo")
                   if line.startswith("model name"))
    except (OSError, StopIteration):
        cpu = platform.processor() or "unknown CPU"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return f"{cpu}, {os.cpu_count()} CPUs, load average {load:.1f} at the start"


def page(res: dict, command: str) -> str:
    u = res["unit"]
    out = ["# Slot kernels: compiled (numba) against the numpy references", "",
           f"`{command}`", "",
           f"Machine: {res['machine']}. numba {res['numba']}, numpy {np.__version__}. "
           f"Kernels: {res['kernels']['kernels']} ({res['kernels']['source']}).", "",
           f"The unit — one onnxruntime run (B = 1, one intra-op thread) of the fixed "
           f"95→300→200→100→55 MLP — timed in blocks between the measurements below: "
           f"p50 {u['p50']:.1f} µs, p99 {u['p99']:.1f} µs (block medians "
           f"{u['block_p50_min']:.1f}–{u['block_p50_max']:.1f} µs).", "",
           "## (a) Each kernel against its numpy reference (µs, same inputs, called in turn)",
           "", "| scenario | what | kernel p50 | kernel p99 | numpy p50 | numpy p99 | "
           "numpy / kernel | kernel / unit |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for r in res["kernels_rows"]:
        a, b = r["kernel"], r["numpy"]
        out.append(f"| {r['scenario']} | {r['what']} | {a['p50']:.1f} | {a['p99']:.1f} | "
                   f"{b['p50']:.1f} | {b['p99']:.1f} | {b['p50'] / a['p50']:.1f} | "
                   f"{a['p50'] / r['unit_us']:.2f} |")
    out += ["", "The last row per scale: the schedule and commands of sa_aoi+sa_lqr on the "
            "one-plant path with the kernels (kernel column) against the batched policy on "
            "a batch of one, as the step ran it before (numpy column).", "",
            "## (b) The whole step, `InprocService.step` (µs): kernels against the numpy "
            "references, in turn in one process", "",
            "The request dict in, the reply dict out; one plant each, stepped in turn on "
            "their own simulated radio with the same seed; p50 and p99 over the steps after "
            "a warm-up of 100; the unit: the median of its blocks during the run.", "",
            "| policy | scenario | kernel p50 | kernel p99 | p99 / p50 | numpy p50 | numpy p99 "
            "| numpy / kernel | unit | kernel × unit | goal | n |",
            "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|"]
    for r in res["steps"]:
        a, b = r["kernel"], r["numpy"]
        x = a["p50"] / r["unit_us"]
        goal = "" if r["goal"] is None else (
            f"≤ {r['goal']:.0f}×: {'met' if x <= r['goal'] else 'missed'}")
        out.append(f"| {r['policy']} | {r['scenario']} | {a['p50']:.0f} | {a['p99']:.0f} | "
                   f"{a['p99'] / a['p50']:.2f} | {b['p50']:.0f} | {b['p99']:.0f} | "
                   f"{b['p50'] / a['p50']:.2f} | {r['unit_us']:.1f} | {x:.1f} | {goal} | "
                   f"{a['n']} |")
    out += ["", "## (c) The first step after start (µs; a fresh process each)", "",
            "| policy | scenario | path | start (s) | first | second | p50 of steps 900–1000 "
            "| p99 of steps 100–1000 | first / p50 | first ≤ p99 |",
            "|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in res["first"]:
        out.append(f"| {r['policy']} | {r['scenario']} | {r['path']} | {r['start_s']:.1f} | "
                   f"{r['first']:.0f} | {r['second']:.0f} | {r['p50_900']:.0f} | "
                   f"{r['p99_100']:.0f} | {r['first'] / r['p50_900']:.1f} | "
                   f"{'yes' if r['first'] <= r['p99_100'] else 'no'} |")
    out += ["", "Start: from the interpreter to the plant ready (imports, the kernels loaded "
            "from their cache or compiled, the actor loaded). The first step is the plant's "
            "first after create (no packets to close), with the code of a step not yet run "
            "in the process (the numpy path's first step pays the same).", "",
            "## (d) Where the kernel step's time goes (cProfile, µs of own time per step)", ""]
    for key, rows in res["profiles"].items():
        out += [f"**{key}**", "", "| function | µs / step |", "|---|---:|"]
        out += [f"| {w} | {t:.1f} |" for w, t in rows]
        out.append("")
    return "\n".join(out) + "\n"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer calls (a smoke run)")
    ap.add_argument("--md", type=Path, default=None, help="write the page here")
    a = ap.parse_args(argv)
    n_k, n_s = (300, 400) if a.quick else (3000, 3000)
    command = "python -m benchmarks.slot_kernel" + (" --quick" if a.quick else "") + (
        f" --md {a.md}" if a.md else "")
    mach = machine()
    k = kernels.warm(os.environ.get("WNCS_KERNEL_CACHE") or kernels.DEFAULT_CACHE)
    if k is None:
        raise SystemExit(f"the kernels did not compile: {kernels.status()}")
    import numba

    unit = Unit()
    res = {"machine": mach, "numba": numba.__version__, "kernels": kernels.status(),
           "kernels_rows": [], "steps": [], "first": [], "profiles": {}}
    for name in ("L5-N5-M5", "L20-N20-M20"):
        res["kernels_rows"] += kernel_rows(name, k, unit, n_k)
    for policy, name, goal in STEPS:
        r = paired_steps(policy, name, n_s, unit)
        r["goal"] = goal
        res["profiles"][f"{policy} at {name}"] = profile_kernel(r, 300 if a.quick else 2000)
        del r["svc"], r["radio"]
        res["steps"].append(r)
        print(f"{policy} {name}: kernel p50 {r['kernel']['p50']:.0f} µs, numpy "
              f"{r['numpy']['p50']:.0f} µs, unit {r['unit_us']:.1f} µs", file=sys.stderr)
    for policy, name in (("gca", "L5-N5-M5"), ("sa_aoi+sa_lqr", "L5-N5-M5")):
        for path in ("kernel", "numpy"):
            res["first"].append(first_steps(name, policy, path))
    res["unit"] = unit.summary()
    text = page(res, command)
    print(text)
    if a.md:
        a.md.write_text(text)
        a.md.with_suffix(".json").write_text(json.dumps(res, indent=1, default=str) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
