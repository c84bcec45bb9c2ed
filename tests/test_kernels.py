"""The compiled slot kernels (wncs.kernels) against the numpy functions they replace.

Each kernel over many shapes (K, M, N, L up to 24), received sets, outages and the
estimator's bounds; the one-plant decisions (wncs.slot) against Policy.act; the service
stepping the same replies on the kernels and on the numpy references; and a cache that
is missing, read-only or stale, or numba that cannot be imported, never failing a start.
"""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from wncs import estimator, kernels
from wncs.lqr import SubsetGain, dlqr
from wncs.mappings import success_weights
from wncs.policies import NotConvergedError, Observation, make_policy, policy_names
from wncs.scenario import load
from wncs.slot import OnePlant, kappa

ROOT = Path(__file__).resolve().parents[1]
SC5 = load(ROOT / "scenarios" / "L5-N5-M5.json")
SC20 = load(ROOT / "scenarios" / "L20-N20-M20.json")
SLOW_OK = settings(max_examples=60, deadline=None,
                   suppress_health_check=[HealthCheck.too_slow])


@pytest.fixture(scope="module")
def kern():
    """The compiled kernels (compiled here in memory when the process has none)."""
    k = kernels.warm(kernels.DEFAULT_CACHE)
    if k is None:
        pytest.fail(f"numba kernels did not compile: {kernels.status()}")
    return k


def system(rng, K, M, N, correlated_v=False, singular_w=False):
    A = rng.standard_normal((K, K)) / np.sqrt(K) * 1.05
    B = rng.standard_normal((K, N))
    C = rng.standard_normal((M, K))
    if correlated_v:
        F = rng.standard_normal((M, M))
        V = F @ F.T + 0.1 * np.eye(M)
    else:
        V = np.diag(rng.uniform(0.1, 3.0, M))
    F = rng.standard_normal((K, K if not singular_w else max(1, K // 2)))
    W = F @ F.T + (0 if singular_w else 0.1) * np.eye(K)
    return A, B, C, V, W


def close(a, b, scale=1.0, rtol=1e-9):
    np.testing.assert_allclose(a, b, rtol=rtol, atol=rtol * max(1.0, scale))


sizes = st.tuples(st.integers(1, 24), st.integers(1, 24), st.integers(1, 24))


# ---------------------------------------------------------------------------- the mKF


@SLOW_OK
@given(kmn=sizes, seed=st.integers(0, 2**32 - 1), p=st.floats(0.0, 1.0),
       scale=st.sampled_from([0.0, 1e-6, 1.0, 1e3, 1e8, 1e11, 1e13]),
       correlated=st.booleans(), singular_w=st.booleans(), lower=st.booleans())
def test_sqrt_slot_equals_the_loop_filter(kern, kmn, seed, p, scale, correlated, singular_w, lower):
    """One slot on the kernel and on LAPACK's QR, from any factor (lower or not, zero, near
    and beyond the bound): the same x̂(t+1), P(t+1) and diverged flag, then 30 slots on."""
    Kd, M, N = kmn
    rng = np.random.default_rng(seed)
    A, B, C, V, W = system(rng, Kd, M, N, correlated, singular_w)
    ref = estimator.LoopFilter(A, B, C, V, W)
    fast = estimator.LoopFilter(A, B, C, V, W, kernels=kern)
    x = rng.standard_normal(Kd) * max(1.0, np.sqrt(scale))
    R = rng.standard_normal((Kd, Kd)) * np.sqrt(scale) / np.sqrt(Kd)
    if lower:
        R = np.tril(R)
    Q = np.eye(Kd) * rng.uniform(0.5, 2.0)
    xr, Rr, xf, Rf = x, R, x, R
    for t in range(30):
        received = rng.random(M) < p
        y = rng.standard_normal(M) * 3
        u = rng.standard_normal(N)
        x0, R0 = xr, Rr
        xr, Rr, dr = ref.step(xr, Rr, y, received, u)
        xf, Rf, Pf, sc, ec, df = fast.step_prior(xf, Rf, y, received, u, Q)
        assert dr == df, t
        Pr = ref.cov(Rr)
        s = np.abs(Pr).max()
        # rounding is relative to the prior's spread as well as the result's (the update
        # of a prior of 1e24 onto a posterior of 1 loses what float64 cannot carry)
        s0 = max(1.0, np.abs(ref.cov(R0)).max())
        close(xf, xr, np.abs(xr).max() + np.abs(x0).max() + np.sqrt(max(s, s0)))
        np.testing.assert_allclose(Pf, Pr, rtol=1e-9, atol=1e-13 * np.sqrt(s0 * max(1.0, s)))
        np.testing.assert_array_equal(Pf, Pf.T)
        np.testing.assert_array_equal(Rf, np.tril(Rf))
        # the costs of the kernel's own x̂(t+1), P(t+1) (those are held equal above)
        np.testing.assert_allclose(ec, np.trace(Q @ Pf), rtol=1e-12, atol=1e-300)
        np.testing.assert_allclose(sc, xf @ Q @ xf, rtol=1e-12, atol=1e-300)
        # from here on both carry the same state (no drift of rounding across slots)
        xf, Rf = xr, Rr


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), big=st.booleans(), length=st.integers(1, 400))
def test_outage_and_recovery_on_the_kernel(kern, seed, big, length):
    """A sensor outage through the bound and back (the shipped scenarios, as the service
    runs them): the kernel's trajectory equals the reference's, diverged flags included."""
    sc = SC20 if big else SC5
    rng = np.random.default_rng(seed)
    ref = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    fast = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W, kernels=kern)
    x, R = np.zeros(sc.K), np.zeros((sc.K, sc.K))
    for t in range(length + 60):
        received = (rng.random(sc.M) < 0.7) & (t < 20 or t >= 20 + length)
        y, u = rng.standard_normal(sc.M), rng.standard_normal(sc.N)
        if t % 3 == 0:
            xr, Rr, dr = ref.predict(x, R, u)
            xf, Rf, df = fast.predict(x, R, u)
        else:
            xr, Rr, dr = ref.step(x, R, y, received, u)
            xf, Rf, df = fast.step(x, R, y, received, u)
        assert dr == df, t
        s = np.abs(ref.cov(Rr)).max()
        s0 = max(1.0, np.abs(ref.cov(R)).max())
        close(xf, xr, np.abs(xr).max() + np.abs(x).max() + np.sqrt(max(s, s0)))
        np.testing.assert_allclose(fast.cov(Rf), ref.cov(Rr), rtol=1e-9,
                                   atol=1e-13 * np.sqrt(s0 * max(1.0, s)))
        assert np.isfinite(xf).all() and np.isfinite(Rf).all()
        x, R = xr, Rr


@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), x_scale=st.floats(0.0, 1e300),
       y_scale=st.floats(0.0, 1e300), r_scale=st.floats(0.0, 1e300), nan=st.booleans())
def test_absurd_inputs_take_the_reference_bounded_path(kern, seed, x_scale, y_scale, r_scale, nan):
    """Inputs far beyond the bounds (overflow, NaN in a received row): where the kernel's
    arithmetic overflows it hands the slot to the reference (the reference's result, bit
    for bit); where only a bound acts both hold the same estimate at it. Held at the bound,
    P's eigenvectors come from a P of up to 1e600 in exact arithmetic: equal to 1e-6 of
    the bound."""
    sc = SC5
    rng = np.random.default_rng(seed)
    ref = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    fast = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W, kernels=kern)
    x = rng.standard_normal(5) * x_scale
    y = rng.standard_normal(5) * y_scale
    if nan:
        y[0] = np.nan
    R = np.tril(rng.standard_normal((5, 5))) * r_scale
    received = rng.random(5) < 0.6
    u = rng.standard_normal(5)
    xr, Rr, dr = ref.step(x, R, y, received, u)
    xf, Rf, df = fast.step(x, R, y, received, u)
    assert dr == df
    s = np.abs(ref.cov(Rr)).max()
    # rounding relative to the prior: P = R Rᵀ of entries up to r_scale² (when finite)
    with np.errstate(over="ignore"):
        s0 = float(min(np.abs(R).max() ** 2 * 5, 1e300))
    close(xf, xr, np.abs(xr).max() + np.sqrt(max(s, s0)))
    np.testing.assert_allclose(fast.cov(Rf), ref.cov(Rr), rtol=1e-9,
                               atol=1e-9 * max(1.0, s) + 1e-13 * s0)
    assert np.isfinite(xf).all() and np.isfinite(Rf).all()


@given(k=st.integers(1, 24), seed=st.integers(0, 2**32 - 1))
def test_cov_costs_equal_numpy(kern, k, seed):
    rng = np.random.default_rng(seed)
    R = np.tril(rng.standard_normal((k, k)))
    x, Q = rng.standard_normal(k), np.diag(rng.uniform(0.1, 2, k))
    P, c = np.empty((k, k)), np.empty(2)
    kern.cov_costs(R, x, Q, P, c)
    np.testing.assert_array_equal(P, P.T)
    close(P, R @ R.T, np.abs(P).max(), rtol=1e-13)
    close(c[0], x @ Q @ x, c[0], rtol=1e-13)
    close(c[1], np.trace(Q @ P), c[1], rtol=1e-13)


# ---------------------------------------------------------------------------- the radio


@pytest.mark.filterwarnings("ignore:divide by zero:RuntimeWarning")  # 1 + γ = 1 in numpy
@given(d=st.integers(1, 44), l=st.integers(1, 24), seed=st.integers(0, 2**32 - 1),
       lo=st.integers(-300, -1), hi=st.integers(-8, 3))
def test_success_equals_success_weights(kern, d, l, seed, lo, hi):
    """κ(G) on the kernel (math.erf / erfc as scipy's ndtr) against scipy's ndtr, gains
    from 1e-300 to 1e3 (dense around the step between 1e-8 and 1e-7)."""
    rng = np.random.default_rng(seed)
    G = 10.0 ** rng.uniform(min(lo, hi), hi, size=(d, l))
    for sc in (SC5, SC20):
        ref = success_weights(sc, G)
        got = kappa("success", sc, G, kern)
        # in the tail Φ(z) carries the rounding of z times z² (z ≈ −25 at 1e-135)
        rtol = 1e-14 * (1.0 - np.log(np.maximum(ref, 1e-300)))
        assert (np.abs(got - ref) <= rtol * ref + 1e-300).all()
        assert ((got == 1.0) == (ref == 1.0)).all()  # a usable channel is a tie in both
        np.testing.assert_array_equal(kappa("success", sc, G), ref)


# ---------------------------------------------------------------------------- matching


def _weights(rng, d, l, kind):
    """Weights of one kind: distinct floats, or ties by the dozen (small integers, 0/1, a
    threshold's neighbours), as κ = 1 and a_com = 0 make them."""
    if kind == 0:
        return rng.random((d, l))
    if kind == 1:
        return rng.integers(0, 3, (d, l)).astype(np.float64)
    if kind == 2:
        return np.where(rng.random((d, l)) < 0.5, 1.0, rng.random((d, l)))
    return rng.integers(0, 2, (d, l)) * 1e-6 + rng.integers(0, 2, (d, l)) * 1e-7


def _kernel_assign(kern, w, drop):
    n = 4 * max(w.shape)
    D, ch = np.empty(w.shape, dtype=bool), np.empty(w.shape[0], dtype=np.int64)
    ok = kern.assign(w, drop, np.empty(n), np.empty(n, dtype=np.int64), np.empty(n, dtype=bool),
                     D, ch)
    return ok, D, ch


@given(d=st.integers(1, 44), l=st.integers(1, 24), seed=st.integers(0, 2**32 - 1),
       kind=st.integers(0, 3), drop=st.sampled_from([1e-6, 0.0, -np.inf]))
def test_assign_equals_scipy(kern, d, l, seed, kind, drop):
    """The kernel's matching is scipy's: the same assignment, ties included (both run the
    same solver in the same order), the same pairs dropped, and the channels of D."""
    from wncs.matching import assign, channel_of

    w = _weights(np.random.default_rng(seed), d, l, kind)
    ok, D, ch = _kernel_assign(kern, w, drop)
    assert ok
    np.testing.assert_array_equal(D, assign(w, drop))
    np.testing.assert_array_equal(ch, channel_of(D))


@given(d=st.integers(1, 5), l=st.integers(1, 5), seed=st.integers(0, 2**32 - 1),
       kind=st.integers(0, 3))
def test_assign_is_a_maximum_weight_matching(kern, d, l, seed, kind):
    """Against brute force over every matching of a small problem: a valid matching of the
    largest total weight (before the drop)."""
    import itertools

    w = _weights(np.random.default_rng(seed), d, l, kind)
    ok, D, _ = _kernel_assign(kern, w, -np.inf)
    assert ok
    assert (D.sum(axis=0) <= 1).all() and (D.sum(axis=1) <= 1).all()
    assert D.sum() == min(d, l)
    if d >= l:
        best = max(sum(w[rows[c], c] for c in range(l))
                   for rows in itertools.permutations(range(d), l))
    else:
        best = max(sum(w[r, cols[r]] for r in range(d))
                   for cols in itertools.permutations(range(l), d))
    assert w[D].sum() == pytest.approx(best, rel=1e-12, abs=1e-300)


def test_assign_refuses_weights_that_are_not_finite(kern):
    """NaN or ±inf: the kernel says so and the matcher answers what the reference does
    (scipy raises, or leaves a pair of −inf out)."""
    from wncs.matching import assign
    from wncs.slot import Matcher

    for bad in (np.nan, np.inf, -np.inf):
        w = np.random.default_rng(0).random((4, 3))
        w[2, 1] = bad
        assert not _kernel_assign(kern, w, 1e-6)[0]
        try:
            ref = assign(w)
        except ValueError:
            with pytest.raises(ValueError):
                Matcher(4, 3, kern)(w)
        else:
            np.testing.assert_array_equal(Matcher(4, 3, kern)(w), ref)


@given(sc=st.sampled_from([SC5, SC20]), seed=st.integers(0, 2**32 - 1),
       zeros=st.floats(0.0, 0.5))
def test_gca_match_equals_the_reference(kern, sc, seed, zeros):
    """What follows the actor in one call (κ, a_com ⊙ κ, MBGM, the drop, the commands)
    against GCAPolicy.match's numpy steps: the same assignment and commands, channels as D's."""
    from wncs.matching import DROP_BELOW, assign
    from wncs.slot import GcaMatch

    rng = np.random.default_rng(seed)
    G = 10.0 ** rng.uniform(-10, 0, size=(sc.D, sc.L))
    a_com = np.where(rng.random((sc.D, sc.L)) < zeros, 0.0, rng.random((sc.D, sc.L)))
    a_ctrl = rng.standard_normal(sc.N) * 3
    D_ref = assign(a_com * success_weights(sc, G), DROP_BELOW)
    u_ref = np.where(D_ref[sc.M:].any(axis=1), a_ctrl, 0.0)
    bad = a_ctrl.copy()
    bad[0] = np.nan
    for k in (kern, None):
        D, u = GcaMatch(sc, k)(a_com, a_ctrl, G)
        np.testing.assert_array_equal(D, D_ref)
        np.testing.assert_array_equal(u, u_ref)
        D, u = GcaMatch(sc, k)(a_com, bad, G)  # returned as they are: the caller checks
        np.testing.assert_array_equal(u, np.where(D_ref[sc.M:].any(axis=1), bad, 0.0))


# ---------------------------------------------------------------------------- control


@given(n=st.integers(1, 24), k=st.integers(1, 24), seed=st.integers(0, 2**32 - 1),
       p=st.floats(0.0, 1.0))
def test_subset_gain_equals_the_numpy_solve(kern, n, k, seed, p):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((k, k)) / np.sqrt(k)
    B = rng.standard_normal((k, n))
    F = rng.standard_normal((k, k))
    S = F @ F.T + np.eye(k)
    R = np.diag(rng.uniform(0.1, 3, n))
    gain = SubsetGain(A, B, R, S, 0.99)
    for _ in range(5):
        mask = rng.random(n) < p
        x = rng.standard_normal(k) * 10
        u = np.empty(n)
        ok = kern.subset_gain(np.ascontiguousarray(gain.G), np.ascontiguousarray(gain.H), x,
                           mask, np.empty((n, n + 1)), u)
        assert ok
        ref = gain(x[None], mask[None])[0]
        np.testing.assert_allclose(u, ref, rtol=1e-9, atol=1e-9 * max(1.0, np.abs(ref).max()))
        assert (u[~mask] == 0).all()


# ---------------------------------------------------------------------------- one plant


def _loss_rates(sc):
    from sim.calibrate import load_loss_rates

    return load_loss_rates(sc)


@pytest.mark.parametrize("sc", [SC5, SC20], ids=["L5", "L20"])
def test_one_plant_decides_as_policy_act(kern, sc):
    """Every policy's one-plant decision (kernels on and off) equals Policy.act with B = 1:
    the same assignment, the same commands to rounding. (A loss-aware design that does not
    converge at this scale is no policy of it: make_policy refuses it.)"""
    rates = _loss_rates(sc)
    built = 0
    for name in policy_names():
        try:
            pols = [make_policy(name, sc, rates) for _ in range(3)]
        except NotConvergedError:
            continue
        built += 1
        _decides_as_act(sc, pols, kern)
    assert built >= len(policy_names()) - 6


def _decides_as_act(sc, pols, kern):
    rng = np.random.default_rng(0)
    for p in pols:
        p.reset([np.random.default_rng(5)])
    ref = pols[2]
    ones = [OnePlant(pols[0], kern), OnePlant(pols[1], None)]
    for t in range(30):
        P = rng.standard_normal((sc.K, sc.K))
        P = P @ P.T
        x = rng.standard_normal(sc.K) * 5
        u_prev = rng.standard_normal(sc.N)
        G = 10.0 ** rng.integers(-10, 0, size=(sc.D, sc.L)).astype(np.float64)
        aoi = rng.integers(0, 30, size=sc.D)
        obs = Observation(t=np.array([t]), x_hat=x[None], P=P[None], u_prev=u_prev[None],
                          csi=G[None], aoi=aoi[None])
        D_ref, u_ref = ref.act(obs)
        for one in ones:
            D = one.schedule(t, x, P, u_prev, G, aoi)
            u = one.control(x, D)
            np.testing.assert_array_equal(D, D_ref[0], err_msg=ref.name)
            np.testing.assert_allclose(u, u_ref[0], rtol=1e-9, atol=1e-9, err_msg=ref.name)
        delivered = rng.random((1, sc.D)) < 0.5
        for p in pols:
            p.observe(D_ref, delivered)


def test_gca_kappa_kinds_equal_knowledge(kern):
    from wncs.mappings import knowledge

    G = 10.0 ** np.random.default_rng(1).uniform(-12, 0, size=(SC5.D, SC5.L))
    for kind in ("success", "gain", "log-gain", "none"):
        np.testing.assert_allclose(kappa(kind, SC5, G, kern), knowledge(kind, SC5, G[None])[0],
                                   rtol=1e-13, atol=0)


# ---------------------------------------------------------------------------- the service


def _run_service(kernel_on: bool, policy: str, scenario: str, slots: int, gap_at=()):
    from service.controller import Plants
    from service.metrics import Metrics
    from service.runtime import ModelStore
    from service.schemas import PlantConfig, StepRequest

    plants = Plants(scenarios_dir=ROOT / "scenarios", models_dir=ROOT / "models",
                    model_default="gca-{scenario}.onnx", loss_rates_file="loss_rates.json",
                    models=ModelStore(1), metrics=Metrics())
    if not kernel_on:
        plants.kernels = None  # the numpy references, as where numba is missing
    ctl = plants.put("p", PlantConfig(scenario=scenario, policy=policy, seed=3))
    assert ctl.wait_ready(120)
    sc = ctl.sc
    rng = np.random.default_rng(11)
    replies, states, rep, s = [], [], None, 0
    for i in range(slots):
        s += 1 + (7 if i in gap_at else 0)
        meas, acks = [], []
        if rep is not None and i not in gap_at:
            y = 3.0 * rng.standard_normal(sc.M)  # the same inputs whatever the estimate
            meas = [{"sensor": m, "value": float(y[m])}
                    for m, c in enumerate(rep["sensor_channels"])
                    if c is not None and rng.random() < 0.8]
            acks = [n for n, c in enumerate(rep["actuator_channels"])
                    if c is not None and rng.random() < 0.8]
        else:
            rng.random(2)
        body = {"slot": s, "csi": (10.0 ** rng.integers(-9, -1, size=(sc.D, sc.L))).tolist(),
                "measurements": meas, "acks": acks}
        raw, _ = ctl.step(StepRequest.model_validate(body))
        rep = json.loads(raw)
        replies.append(rep)
        states.append(ctl.state())
    return replies, states


@pytest.mark.parametrize("policy,scenario", [
    ("sa_aoi+sa_lqr", "L5-N5-M5"), ("gca", "L5-N5-M5"), ("alt_aoi+sa_lqr", "L5-N5-M5"),
    ("aoi_greedy+lqr", "L5-N5-M5"), ("persistent+lqr", "L5-N5-M5"),
    ("alt_aoi+sa_lqr", "L20-N20-M20"), ("gca", "L20-N20-M20")])
def test_service_replies_equal_on_kernels_and_on_the_numpy_fallback(kern, policy, scenario):
    """The same plant, seed and requests (gaps included) with the kernels and with numba
    switched off: the same schedules, commands, estimates and states (floats to rounding;
    the timings are the machine's).

    Not voi+sa_lqr over a trajectory: its weights v_d·κ tie exactly across the channels
    of a device where κ = 1, so a change in the last bits of P picks another of the
    optimal matchings (both paths decide alike from the same P:
    test_one_plant_decides_as_policy_act)."""
    fast, fs = _run_service(True, policy, scenario, 150, gap_at=(40, 41, 90))
    slow, ss = _run_service(False, policy, scenario, 150, gap_at=(40, 41, 90))
    for a, b in zip(fast, slow, strict=True):
        for key in ("slot", "sensor_channels", "actuator_channels", "policy", "fallback",
                    "diverged", "missed_slots"):
            assert a[key] == b[key], (key, a, b)
        assert [c["actuator"] for c in a["commands"]] == [c["actuator"] for c in b["commands"]]
        np.testing.assert_allclose([c["u"] for c in a["commands"]],
                                   [c["u"] for c in b["commands"]], rtol=1e-8, atol=1e-9)
        for key in ("state_cost", "estimation_cost"):
            np.testing.assert_allclose(a["estimate"][key], b["estimate"][key], rtol=1e-9)
    for a, b in zip(fs, ss, strict=True):
        np.testing.assert_allclose(a["x_hat"], b["x_hat"], rtol=1e-8, atol=1e-9)
        np.testing.assert_allclose(a["P"], b["P"], rtol=1e-8, atol=1e-9)
        assert a["scheduler"] == b["scheduler"]


# ---------------------------------------------------------------------------- start-up

_RO_SHIM = """
import builtins, os, sys, tempfile
ro = os.path.abspath(sys.argv[1])
def _inside(p):
    return os.path.abspath(os.fspath(p)).startswith(ro)
_open = builtins.open
def guarded(file, mode="r", *a, **k):
    if isinstance(file, (str, bytes, os.PathLike)) and any(c in mode for c in "wax+") \\
            and _inside(file):
        raise PermissionError(13, "Read-only file system", os.fspath(file))
    return _open(file, mode, *a, **k)
builtins.open = guarded
_mk = os.makedirs
def makedirs(p, *a, **k):
    if _inside(p) and not os.path.isdir(p):
        raise PermissionError(13, "Read-only file system", os.fspath(p))
    return _mk(p, *a, **k)
os.makedirs = makedirs
_tf = tempfile.TemporaryFile
def temporary(*a, dir=None, **k):
    if dir is not None and _inside(dir):
        raise PermissionError(13, "Read-only file system", os.fspath(dir))
    return _tf(*a, dir=dir, **k)
tempfile.TemporaryFile = temporary
"""

_START = """
import json, sys
{shim}
from service.config import Settings
from service.inproc import InprocService
from wncs import kernels
svc = InprocService(Settings())
svc.create("p", {{"scenario": "L5-N5-M5", "policy": "sa_aoi+sa_lqr"}})
svc.wait_ready("p", 120)
rep = svc.step("p", {{"slot": 0, "csi": [[1e-7] * 5] * 10}})
rep = svc.step("p", {{"slot": 1, "csi": [[1e-7] * 5] * 10}})
print(json.dumps({{"status": kernels.status(), "slot": rep["slot"]}}))
"""


def _start(env: dict, shim: str = "", argv=()) -> dict:
    e = {k: v for k, v in os.environ.items() if not k.startswith("WNCS_")} | env
    p = subprocess.run([sys.executable, "-c", _START.format(shim=shim), *argv], cwd=ROOT,
                       env=e, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-3000:]
    out = json.loads(p.stdout.strip().splitlines()[-1])
    assert out["slot"] == 1
    return out["status"]


def test_a_cache_written_once_is_read_where_read_only(tmp_path):
    """A cache written by one start is read by the next even where the directory is
    read-only (the image's case), and the start steps."""
    cache = tmp_path / "cache"
    st = _start({"WNCS_KERNEL_CACHE": str(cache)})
    assert st["kernels"] == "numba"
    assert any(cache.rglob("*.nbi"))
    st = _start({"WNCS_KERNEL_CACHE": str(cache)}, _RO_SHIM, [str(cache)])
    assert st == {"kernels": "numba", "source": "cache", "reason": None}


@pytest.mark.slow
def test_a_stale_or_missing_cache_or_numba_never_fails_the_start(tmp_path):
    """A read-only directory without a fresh cache, and one that cannot exist, compile in
    memory and write nothing; WNCS_KERNELS=numpy and a numba that cannot be imported run
    the numpy references. Every start steps."""
    cache = tmp_path / "cache"
    assert _start({"WNCS_KERNEL_CACHE": str(cache)})["kernels"] == "numba"
    # read-only, stale (another numba wrote the index): compiled in memory, nothing written
    for idx in cache.rglob("*.nbi"):
        idx.write_bytes(pickle.dumps("0.0.0"))
    before = sorted((p.name, p.stat().st_size) for p in cache.rglob("*"))
    st = _start({"WNCS_KERNEL_CACHE": str(cache)}, _RO_SHIM, [str(cache)])
    assert st["kernels"] == "numba" and st["source"] == "compiled"
    assert sorted((p.name, p.stat().st_size) for p in cache.rglob("*")) == before
    # a directory that cannot exist (under a file)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    st = _start({"WNCS_KERNEL_CACHE": str(blocker / "cache")})
    assert st["kernels"] == "numba" and st["source"] == "compiled" and st["reason"]
    # switched off, and numba missing
    assert _start({"WNCS_KERNELS": "numpy"})["kernels"] == "numpy"
    st = _start({}, "sys.modules['numba'] = None")
    assert st["kernels"] == "numpy" and "numba cannot be imported" in st["reason"]


def test_no_kernel_compiles_on_a_call(kern):
    """The compiled kernels take their one signature and refuse any other rather than
    compiling on a slot path."""
    with pytest.raises(TypeError):
        kern.cov_costs(np.eye(3, dtype=np.float32), np.zeros(3), np.eye(3), np.empty((3, 3)),
                    np.empty(2))
    assert all(len(getattr(kern, n).signatures) == 1 for n in kernels.SIGNATURES)


def test_the_loop_filter_without_kernels_is_the_reference():
    A, B, C, V, W = system(np.random.default_rng(0), 4, 3, 2)
    f = estimator.LoopFilter(A, B, C, V, W)
    assert f.kernels is None
    F, _ = dlqr(A, B, np.eye(4), np.eye(2), 0.99)
    x, R = np.ones(4), np.eye(4)
    x1, R1, _ = f.step(x, R, np.ones(3), np.ones(3, dtype=bool), -F @ x)
    x2, R2, P2, s, e, _ = f.step_prior(x, R, np.ones(3), np.ones(3, dtype=bool), -F @ x,
                                       np.eye(4))
    np.testing.assert_array_equal(x1, x2)
    np.testing.assert_array_equal(R1, R2)
    np.testing.assert_array_equal(P2, f.cov(R1))
    assert e == np.trace(P2) and s == x1 @ x1
