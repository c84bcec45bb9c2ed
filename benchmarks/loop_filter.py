"""The one-loop mKF of the slot path: covariance form against square-root form, same run.

    python benchmarks/loop_filter.py [--scenarios L5-N5-M5 L20-N20-M20] [--episodes 100]
                                     [--policies sa_aoi+sa_lqr aoi_greedy+lqr]
    python benchmarks/loop_filter.py --margin

Timing. The received sets are those of evaluation episodes of a policy (the sensor rows
that arrived in each slot of 100 episodes of 100 slots, seed 0): ``sa_aoi+sa_lqr``
repeats few sets (its schedule alternates), ``aoi_greedy+lqr`` many, so that most slots
meet a set not seen before. Each episode starts at the prior P(0) = 0, as a plant does.
Every slot is stepped by each variant in turn (the order alternating from slot to slot,
so that all see the same machine), each on its own estimate; per-call wall times give
the median and p99 in µs, and the ratio of medians against the covariance form
``CovarianceLoopFilter.step`` of the same run (both keep what each received set needs).
Rows:

- ``sqrt step``: ``LoopFilter.step`` (one LAPACK dgeqrf of the stacked pre-array and a
  dtrtrs for the gain, the pre-array's constant part and the rows of each received set
  kept); ``sqrt step + cov``: the same and P = R Rᵀ, which the slot path also needs.
- ``numpy qr``: the same pre-array through ``numpy.linalg.qr(mode="r")`` and a
  triangular solve by scipy.
- ``update + predict``: ``LoopFilter.update`` then ``LoopFilter.predict`` (two QRs).
- ``dtpqrt``: LAPACK's triangular-pentagonal QR, which skips the known zeros of the
  pre-array ([V^½ 0; 0 W^½] triangular, on top of the K rows of [C_r R  A R]).
- ``sqrt, no set kept``: ``LoopFilter.step`` with its received sets forgotten before
  each slot (every slot makes C_r, V_rr^½ and [C_r; A] anew).
- ``sqrt, saturated``: a slot of a 10,000-slot sensor outage, beyond the bound (SVD).

Margin (``--margin``). The largest Tr(P) and |x̂|∞ that normal evaluation episodes reach
(100 episodes of 100 slots, seed 0, every policy that needs no model, at every shipped
scale), against the bounds of ``wncs.estimator`` (P_MAX on P's eigenvalues, X_MAX on x̂).
"""

from __future__ import annotations

import argparse
import os
import platform
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the service runs

import numpy as np  # noqa: E402
from scipy.linalg import lapack, solve_triangular  # noqa: E402

from sim.env import EVAL, BatchedEnv, run_policy  # noqa: E402
from sim.evaluate import loss_rates_for  # noqa: E402
from sim.paths import SCENARIOS  # noqa: E402
from wncs import estimator  # noqa: E402
from wncs.policies import NotConvergedError, make_policy, policy_names  # noqa: E402
from wncs.scenario import load  # noqa: E402


def arrivals(sc, episodes, policy="sa_aoi+sa_lqr", seed=0):
    """Received sensor rows per slot of evaluation episodes: (episodes, 100, M) bool."""
    lr, _ = loss_rates_for(sc)
    env = BatchedEnv(sc, episodes, 100)
    out = run_policy(env, make_policy(policy, sc, lr), seed, np.arange(episodes), EVAL)
    return np.swapaxes(out["delivered"][:, :, : sc.M], 0, 1)


# ------------------------------------------------------------------ variants (measured)


def numpy_qr_step(f, x_hat, R, y, received, u_rx):
    """LoopFilter.step's pre-array through numpy.linalg.qr and scipy's triangular solve."""
    rows = f._rows(received)
    m, K = rows.m, f.K
    Z = f._pre[m].copy()
    Z[:m, :m] = rows.Lv
    Z[:, m:m + K] = rows.CA @ R
    L = np.linalg.qr(Z.T, mode="r").T
    x_next = f.A @ x_hat + f.B @ u_rx
    if m:
        z = solve_triangular(L[:m, :m], y[rows.r] - rows.Cr @ x_hat, lower=True,
                             check_finite=False)
        x_next += L[m:, :m] @ z
    return x_next, np.tril(L[m:, m:]), False


def two_qr_step(f, x_hat, R, y, received, u_rx):
    return f.predict(*f.update(x_hat, R, y, received), u_rx)


def dtpqrt_step(f, x_hat, R, y, received, u_rx):
    """The triangular block [V_rr^½ 0; 0 W^½] (transposed: upper) on top of the K dense rows
    [(C_r R)ᵀ (A R)ᵀ]: LAPACK dtpqrt works on the pentagon only."""
    rows = f._rows(received)
    m, K = rows.m, f.K
    n = m + K
    T = np.zeros((n, n))  # lower, row-major: its transpose is the upper n×n block
    T[:m, :m] = rows.Lv
    T[m:, m:] = f.Lw
    a, _, _, info = lapack.dtpqrt(0, min(n, 8), T.T, np.dot(rows.CA, R).T, overwrite_a=1,
                                  overwrite_b=1)
    L = a.T
    x_next = f.A @ x_hat + f.B @ u_rx
    if m:
        z, _ = lapack.dtrtrs(a[:m, :m], y[rows.r] - rows.Cr @ x_hat, trans=1)
        x_next += L[m:, :m] @ z
    return x_next, np.tril(L[m:, m:]), False


def no_set_kept_step(f, x_hat, R, y, received, u_rx):
    f._sets.clear()
    return f.step(x_hat, R, y, received, u_rx)


def time_scenario(name, episodes, policy):
    sc = load(SCENARIOS / f"{name}.json")
    K, M, N = sc.K, sc.M, sc.N
    masks = arrivals(sc, episodes, policy)
    rng = np.random.default_rng(0)
    old = estimator.CovarianceLoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    f = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    g = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)  # forgets its sets

    def with_cov(x, R, y, r, u):
        out = f.step(x, R, y, r, u)
        f.cov(out[1])
        return out

    variants = {
        "covariance (old)": (lambda x, P, y, r, u: old.step(x, P, y, r, u) + (False,), "P"),
        "sqrt step": (f.step, "R"),
        "sqrt step + cov": (with_cov, "R"),
        "numpy qr": (lambda *a: numpy_qr_step(f, *a), "R"),
        "update + predict": (lambda *a: two_qr_step(f, *a), "R"),
        "dtpqrt": (lambda *a: dtpqrt_step(f, *a), "R"),
        "sqrt, no set kept": (lambda *a: no_set_kept_step(g, *a), "R"),
    }
    names = list(variants)
    times = {k: [] for k in names}
    for e in range(masks.shape[0]):
        states = {k: [np.zeros(K), np.zeros((K, K))] for k in names}
        ys = 3.0 * rng.standard_normal((100, M))
        us = rng.standard_normal((100, N))
        for t in range(100):
            order = names if (e * 100 + t) % 2 == 0 else names[::-1]
            for k in order:
                fn, _ = variants[k]
                st = states[k]
                t0 = time.perf_counter_ns()
                x, S, _ = fn(st[0], st[1], ys[t], masks[e, t], us[t])
                t1 = time.perf_counter_ns()
                st[0], st[1] = x, S
                if e > 0 or t >= 20:  # the first slots fill the caches
                    times[k].append((t1 - t0) / 1e3)
    # a slot of a long outage, beyond the bound
    x, R = np.ones(K), np.eye(K)
    none = np.zeros(M, dtype=bool)
    u = np.zeros(N)
    for _ in range(400):
        x, R, d = f.step(x, R, None, none, u)
    sat = []
    for _ in range(2000):
        t0 = time.perf_counter_ns()
        x, R, d = f.step(x, R, None, none, u)
        sat.append((time.perf_counter_ns() - t0) / 1e3)
    times["sqrt, saturated"] = sat
    n_sets = len({m.tobytes() for m in masks.reshape(-1, M)})
    base = np.median(times["covariance (old)"])
    print(f"\n{name} (K = {K}, M = {M}), received rows of {policy}: {masks.shape[0] * 100} "
          f"slots, {n_sets} received sets, mean {masks.sum(axis=2).mean():.2f} rows per slot")
    print("| variant | median µs | p99 µs | median / covariance |\n|---|---:|---:|---:|")
    for k, v in times.items():
        v = np.asarray(v)
        print(f"| {k} | {np.median(v):.1f} | {np.percentile(v, 99):.1f} | "
              f"{np.median(v) / base:.2f} |")


# ------------------------------------------------------------------------------ margin


def margin():
    print("| scenario | max Tr(P) | policy | max abs x̂ | policy | Tr(P), no packet in 100 "
          "slots |\n|---|---:|---|---:|---|---:|")
    worst_p, worst_x, onset = 0.0, 0.0, []
    for path in sorted(SCENARIOS.glob("*.json")):
        sc = load(path)
        lr, _ = loss_rates_for(sc)
        top_p, top_x = (0.0, ""), (0.0, "")
        for name in policy_names():
            try:
                pol = make_policy(name, sc, lr)
            except NotConvergedError:
                continue
            env = BatchedEnv(sc, 100, 100)
            top = [0.0, 0.0]

            def on_slot(t, D, u, info, env=env, top=top):
                top[0] = max(top[0], float(np.trace(env.P, axis1=1, axis2=2).max()))
                top[1] = max(top[1], float(np.abs(env.x_hat).max()))

            run_policy(env, pol, 0, np.arange(100), EVAL, on_slot=on_slot)
            top_p = max(top_p, (top[0], name))
            top_x = max(top_x, (top[1], name))
        worst_p, worst_x = max(worst_p, top_p[0]), max(worst_x, top_x[0])
        # the worst a 100-slot episode can do: no sensor packet at all
        P = np.zeros((sc.K, sc.K))
        for _ in range(100):
            P = sc.A @ P @ sc.A.T + sc.W
        print(f"| {sc.name} | {top_p[0]:.3g} | {top_p[1]} | {top_x[0]:.3g} | {top_x[1]} | "
              f"{np.trace(P):.3g} |")
        onset.append((sc.name, _slots_to_bound(sc)))
    print("\nslots without sensor packets, from the steady state of full reception, until "
          "P's largest eigenvalue passes P_MAX: "
          + ", ".join(f"{name} {n}" for name, n in onset))
    print(f"largest Tr(P) {worst_p:.3g}: P_MAX = {estimator.P_MAX:.0e} is "
          f"{estimator.P_MAX / worst_p:.1e} times larger; largest |x̂| {worst_x:.3g}: "
          f"X_MAX = {estimator.X_MAX:.0e} is {estimator.X_MAX / worst_x:.1e} times larger")


def _slots_to_bound(sc):
    from scipy.linalg import solve_discrete_are

    P = solve_discrete_are(sc.A.T, sc.C.T, sc.W, sc.V)  # prior, every sensor every slot
    n = 0
    while np.linalg.eigvalsh(P).max() <= estimator.P_MAX:
        P = sc.A @ P @ sc.A.T + sc.W
        P = 0.5 * (P + P.T)
        n += 1
    return n


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenarios", nargs="+", default=["L5-N5-M5", "L20-N20-M20"])
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--policies", nargs="+", default=["sa_aoi+sa_lqr", "aoi_greedy+lqr"])
    p.add_argument("--margin", action="store_true", help="Tr(P) of normal episodes vs bound")
    a = p.parse_args(argv)
    print(f"python {platform.python_version()}, numpy {np.__version__}, "
          f"{platform.processor() or platform.machine()}, OPENBLAS_NUM_THREADS="
          f"{os.environ.get('OPENBLAS_NUM_THREADS')}")
    if a.margin:
        margin()
        return 0
    for name in a.scenarios:
        for policy in a.policies:
            time_scenario(name, a.episodes, policy)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
