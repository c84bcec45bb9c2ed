"""The modified Kalman filter (SPEC §2) against a textbook filter written here, the
square-root one-loop filter against it and against 400-bit arithmetic, through outages."""

from __future__ import annotations

import mpmath
import numpy as np
import pytest
from conftest import SCENARIOS, random_spd
from hypothesis import example, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from wncs import estimator
from wncs import scenario as scn
from wncs.lqr import dlqr


def textbook_update(x, P, y, C, V):
    """Kalman measurement update, loop form, plain inverse, standard (not Joseph) form."""
    K_dim = P.shape[0]
    if C.shape[0] == 0:
        return x.copy(), P.copy()
    S = C @ P @ C.T + V
    Kg = P @ C.T @ np.linalg.inv(S)
    x_new = x + Kg @ (y - C @ x)
    P_new = (np.eye(K_dim) - Kg @ C) @ P
    return x_new, P_new


def textbook_predict(x, P, A, B, u, W):
    return A @ x + B @ u, A @ P @ A.T + W


def system(seed, K=4, M=3, N=2, stable=False):
    rng = np.random.default_rng(seed)
    A = rng.standard_normal((K, K)) / np.sqrt(K)
    if stable:
        A *= 0.9 / max(abs(np.linalg.eigvals(A)))
    B = rng.standard_normal((K, N))
    C = rng.standard_normal((M, K))
    W = random_spd(rng, K, 0.5)
    V = random_spd(rng, M, 0.7)  # correlated measurement noise: V_rr is a real sub-block
    return rng, A, B, C, W, V


def batch(a):
    return np.asarray(a)[None]


def test_all_sensors_equal_textbook_filter():
    rng, A, B, C, W, V = system(0)
    K, M, N = A.shape[0], C.shape[0], B.shape[1]
    x = np.zeros(K)
    xh, P = rng.standard_normal(K), random_spd(rng, K)  # non-trivial prior
    xr, Pr = xh.copy(), P.copy()
    Lw, Lv = np.linalg.cholesky(W), np.linalg.cholesky(V)
    all_rx = np.ones((1, M), dtype=bool)
    for _ in range(60):
        y = C @ x + Lv @ rng.standard_normal(M)
        u = rng.standard_normal(N)
        xb, Pb = estimator.step(batch(xh), batch(P), batch(y), all_rx, batch(u),
                                A, B, C, V, W)
        xh, P = xb[0], Pb[0]
        xr, Pr = textbook_predict(*textbook_update(xr, Pr, y, C, V), A, B, u, W)
        np.testing.assert_allclose(xh, xr, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(P, Pr, rtol=1e-9, atol=1e-9)
        x = A @ x + B @ u + Lw @ rng.standard_normal(K)


def test_update_alone_equals_textbook_update():
    rng, A, B, C, W, V = system(1)
    K, M = A.shape[0], C.shape[0]
    x, P, y = rng.standard_normal(K), random_spd(rng, K), rng.standard_normal(M)
    xe, Pe = estimator.update(batch(x), batch(P), batch(y), np.ones((1, M), bool), C, V)
    xr, Pr = textbook_update(x, P, y, C, V)
    np.testing.assert_allclose(xe[0], xr, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(Pe[0], Pr, rtol=1e-10, atol=1e-12)
    # the update reduces uncertainty
    assert np.trace(Pe[0]) < np.trace(P)


def test_no_sensor_is_pure_prediction():
    rng, A, B, C, W, V = system(2)
    K, M, N = A.shape[0], C.shape[0], B.shape[1]
    xh, P = rng.standard_normal(K), random_spd(rng, K)
    none = np.zeros((1, M), dtype=bool)
    for _ in range(30):
        y = 1e3 * rng.standard_normal(M)  # garbage that must be ignored
        u = rng.standard_normal(N)
        xe, Pe = estimator.update(batch(xh), batch(P), batch(y), none, C, V)
        np.testing.assert_array_equal(xe[0], xh)
        np.testing.assert_array_equal(Pe[0], P)
        xb, Pb = estimator.step(batch(xh), batch(P), batch(y), none, batch(u), A, B, C, V, W)
        np.testing.assert_allclose(xb[0], A @ xh + B @ u, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(Pb[0], A @ P @ A.T + W, rtol=1e-13, atol=1e-13)
        xh, P = xb[0], Pb[0]


def test_zero_prior_first_slot():
    """x̂(0) = 0, P(0) = 0: the first update cannot move x̂, and P(1) = W."""
    _, A, B, C, W, V = system(3)
    K, M, N = A.shape[0], C.shape[0], B.shape[1]
    y = np.ones((1, M))
    xb, Pb = estimator.step(np.zeros((1, K)), np.zeros((1, K, K)), y, np.ones((1, M), bool),
                            np.zeros((1, N)), A, B, C, V, W)
    np.testing.assert_allclose(xb[0], 0.0, atol=1e-15)
    np.testing.assert_allclose(Pb[0], W, atol=1e-15)


def test_subset_equals_textbook_on_reduced_rows():
    rng, A, B, C, W, V = system(4, K=4, M=4)
    K, M = A.shape[0], C.shape[0]
    for _ in range(30):
        r = rng.random(M) < 0.5
        x, P, y = rng.standard_normal(K), random_spd(rng, K), rng.standard_normal(M)
        xe, Pe = estimator.update(batch(x), batch(P), batch(y), batch(r), C, V)
        idx = np.flatnonzero(r)
        xr, Pr = textbook_update(x, P, y[idx], C[idx], V[np.ix_(idx, idx)])
        np.testing.assert_allclose(xe[0], xr, rtol=1e-10, atol=1e-11, err_msg=str(r))
        np.testing.assert_allclose(Pe[0], Pr, rtol=1e-10, atol=1e-11, err_msg=str(r))


def test_missing_rows_measurements_ignored():
    rng, A, B, C, W, V = system(5, M=4)
    K = A.shape[0]
    r = np.array([[True, False, True, False]])
    x, P, y = rng.standard_normal(K), random_spd(rng, K), rng.standard_normal(4)
    y2 = y.copy()
    y2[[1, 3]] = [1e6, -1e6]
    a = estimator.update(batch(x), batch(P), batch(y), r, C, V)
    b = estimator.update(batch(x), batch(P), batch(y2), r, C, V)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])


def test_batch_rows_independent():
    rng, A, B, C, W, V = system(6, M=3)
    K, M, N = A.shape[0], C.shape[0], B.shape[1]
    Bt = 6
    xs = rng.standard_normal((Bt, K))
    Ps = np.stack([random_spd(rng, K) for _ in range(Bt)])
    ys = rng.standard_normal((Bt, M))
    us = rng.standard_normal((Bt, N))
    rs = np.array([[1, 1, 1], [0, 0, 0], [1, 0, 0], [0, 1, 1], [1, 0, 1], [0, 0, 1]], bool)
    xb, Pb = estimator.step(xs, Ps, ys, rs, us, A, B, C, V, W)
    for b in range(Bt):
        idx = np.flatnonzero(rs[b])
        xr, Pr = textbook_predict(
            *textbook_update(xs[b], Ps[b], ys[b, idx], C[idx], V[np.ix_(idx, idx)]),
            A, B, us[b], W)
        np.testing.assert_allclose(xb[b], xr, rtol=1e-10, atol=1e-11)
        np.testing.assert_allclose(Pb[b], Pr, rtol=1e-10, atol=1e-11)


@given(
    seed=st.integers(0, 2**16),
    masks=arrays(np.bool_, (120, 5)),
)
def test_long_run_random_arrivals_matches_textbook_and_stays_psd(seed, masks):
    """Unstable plant of a generated scenario (eigenvalues in (1.0, 1.1)), 120 slots."""
    sc = scn.generate(4, 5, 2, 3, seed=seed % 7)
    rng = np.random.default_rng(seed)
    K, M, N = sc.K, sc.M, sc.N
    xh, P = np.zeros((1, K)), np.zeros((1, K, K))
    xr, Pr = np.zeros(K), np.zeros((K, K))
    x = np.zeros(K)
    for t in range(masks.shape[0]):
        y = sc.C @ x + rng.standard_normal(M)
        u = 0.1 * rng.standard_normal(N)
        r = masks[t]
        xh, P = estimator.step(xh, P, y[None], r[None], u[None], sc.A, sc.B, sc.C, sc.V, sc.W)
        idx = np.flatnonzero(r)
        xr, Pr = textbook_predict(
            *textbook_update(xr, Pr, y[idx], sc.C[idx], sc.V[np.ix_(idx, idx)]),
            sc.A, sc.B, u, sc.W)
        Pt = P[0]
        assert np.array_equal(Pt, Pt.T)  # symmetrised exactly
        ev = np.linalg.eigvalsh(Pt)
        assert ev.min() >= -1e-9 * max(1.0, ev.max())
        # the prior includes W: at least W's smallest eigenvalue
        assert ev.min() >= 1.0 - 1e-7 * max(1.0, ev.max())
        scale = max(1.0, np.abs(Pr).max())
        np.testing.assert_allclose(Pt, Pr, rtol=1e-7, atol=1e-9 * scale)
        np.testing.assert_allclose(xh[0], xr, rtol=1e-7,
                                   atol=1e-8 * max(1.0, np.abs(xr).max()))
        x = sc.A @ x + sc.B @ u + rng.standard_normal(K)


@given(seed=st.integers(0, 2**16), p=st.floats(0.0, 1.0))
def test_covariance_psd_batched_episode(seed, p):
    """An episode (100 slots), 8 plants with Bernoulli(p) arrivals: P stays symmetric PSD
    to a tolerance relative to its current size."""
    sc = scn.generate(3, 3, 2, 3, seed=3)
    rng = np.random.default_rng(seed)
    Bt, K, M, N = 8, sc.K, sc.M, sc.N
    xh, P = np.zeros((Bt, K)), np.zeros((Bt, K, K))
    for _ in range(100):
        r = rng.random((Bt, M)) < p
        y = rng.standard_normal((Bt, M))
        xh, P = estimator.step(xh, P, y, r, np.zeros((Bt, N)), sc.A, sc.B, sc.C, sc.V, sc.W)
        assert np.array_equal(P, np.swapaxes(P, 1, 2))
        ev = np.linalg.eigvalsh(P)
        assert np.all(np.isfinite(ev))
        assert np.all(ev.min(axis=1) >= -1e-9 * np.maximum(1.0, ev.max(axis=1)))


@given(seed=st.integers(0, 2**16), p=st.floats(0.0, 1.0))
def test_covariance_psd_batched_long_run(seed, p):
    """400 slots of an unstable plant. After long outages ‖P‖ reaches 1e20 and more, where
    float64 cannot resolve eigenvalues below eps·‖P‖; the tolerance is relative to the
    largest P the plant has carried, whose rounding error an update inherits."""
    sc = scn.generate(3, 3, 2, 3, seed=3)
    rng = np.random.default_rng(seed)
    Bt, K, M, N = 8, sc.K, sc.M, sc.N
    xh, P = np.zeros((Bt, K)), np.zeros((Bt, K, K))
    carried = np.ones(Bt)
    for _ in range(400):
        r = rng.random((Bt, M)) < p
        y = rng.standard_normal((Bt, M))
        xh, P = estimator.step(xh, P, y, r, np.zeros((Bt, N)), sc.A, sc.B, sc.C, sc.V, sc.W)
        assert np.array_equal(P, np.swapaxes(P, 1, 2))
        ev = np.linalg.eigvalsh(P)
        assert np.all(np.isfinite(ev))
        carried = np.maximum(carried, ev.max(axis=1))
        assert np.all(ev.min(axis=1) >= -1e-12 * carried)


def test_stable_full_arrival_converges_to_riccati():
    """With every sensor every slot, P converges to the filter's DARE solution."""
    from scipy.linalg import solve_discrete_are

    _, A, B, C, W, V = system(7, stable=False)
    K, M, N = A.shape[0], C.shape[0], B.shape[1]
    xh, P = np.zeros((1, K)), np.zeros((1, K, K))
    for _ in range(500):
        xh, P = estimator.step(xh, P, np.zeros((1, M)), np.ones((1, M), bool),
                               np.zeros((1, N)), A, B, C, V, W)
    P_inf = solve_discrete_are(A.T, C.T, W, V)  # the prior covariance at steady state
    np.testing.assert_allclose(P[0], P_inf, rtol=1e-8, atol=1e-10)


# ---------------------------------------------------------------- one loop, covariance form


@given(seed=st.integers(0, 2**16), masks=arrays(bool, (40, 3)))
def test_covariance_loop_filter_equals_textbook_and_batched_filter(seed, masks):
    """CovarianceLoopFilter (the reference of the one-loop filter) against the textbook
    filter on the received rows and against the batched functions, over a run of random
    arrival patterns."""
    rng, A, B, C, W, V = system(seed, stable=True)
    K, N = A.shape[0], B.shape[1]
    f = estimator.CovarianceLoopFilter(A, B, C, V, W)
    x, P = rng.standard_normal(K), random_spd(rng, K)
    xt, Pt = x.copy(), P.copy()
    xb, Pb = x[None].copy(), P[None].copy()
    for mask in masks:
        y = rng.standard_normal(C.shape[0])
        u = rng.standard_normal(N)
        x, P = f.step(x, P, y, mask, u)
        r = np.flatnonzero(mask)
        xt, Pt = textbook_update(xt, Pt, y[r], C[r], V[np.ix_(r, r)])
        xt, Pt = textbook_predict(xt, Pt, A, B, u, W)
        xb, Pb = estimator.step(xb, Pb, y[None], mask[None], u[None], A, B, C, V, W)
        np.testing.assert_allclose(x, xt, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(P, Pt, rtol=1e-8, atol=1e-8)
        np.testing.assert_allclose(x, xb[0], rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(P, Pb[0], rtol=1e-10, atol=1e-10)
        np.testing.assert_array_equal(P, P.T)


def test_covariance_loop_filter_no_row_is_prediction_and_general_solve_when_not_pd():
    rng, A, B, C, W, V = system(3)
    f = estimator.CovarianceLoopFilter(A, B, C, V, W)
    x, P = rng.standard_normal(4), random_spd(rng, 4)
    u = rng.standard_normal(2)
    none = np.zeros(3, dtype=bool)
    np.testing.assert_array_equal(f.step(x, P, np.full(3, np.nan), none, u)[0],
                                  f.predict(x, P, u)[0])
    # V indefinite: S = C P Cᵀ + V is not positive definite, Cholesky fails, solve answers
    Vbad = -4.0 * np.eye(3)
    g = estimator.CovarianceLoopFilter(A, B, C, Vbad, W)
    y = rng.standard_normal(3)
    allr = np.ones(3, dtype=bool)
    xg, Pg = g.update(x, P, y, allr)
    xt, Pt = textbook_update(x, P, y, C, Vbad)
    np.testing.assert_allclose(xg, xt, rtol=1e-8, atol=1e-8)


# ------------------------------------------------------------- one loop, square-root form

SC5 = scn.load(SCENARIOS / "L5-N5-M5.json")
SC20 = scn.load(SCENARIOS / "L20-N20-M20.json")
SHIPPED = sorted(SCENARIOS.glob("*.json"))


def assert_psd(P, tol=1e-12):
    """Finite, exactly symmetric, eigenvalues ≥ −tol · the largest."""
    assert np.isfinite(P).all()
    np.testing.assert_array_equal(P, P.T)
    ev = np.linalg.eigvalsh(P)
    assert ev.min() >= -tol * max(1.0, ev.max()), (ev.min(), ev.max())


def assert_bounded(f, x, R, Q):
    """What the actor and the cost read stays finite, also as float32."""
    P = f.cov(R)
    assert np.isfinite(x).all() and np.isfinite(R).all()
    assert np.abs(x).max() <= estimator.X_MAX
    assert np.isfinite(x.astype(np.float32)).all() and np.isfinite(P.astype(np.float32)).all()
    assert np.abs(P).max() < 1e30  # float32 ends at 3.4e38
    assert np.isfinite(x @ Q @ x) and np.isfinite(np.trace(Q @ P))
    assert_psd(P)
    assert np.linalg.eigvalsh(P).max() <= estimator.P_MAX * (1 + 1e-9)


@given(seed=st.integers(0, 2**16), masks=arrays(bool, (40, 3)))
def test_sqrt_loop_filter_equals_textbook_filter(seed, masks):
    """LoopFilter on random systems (correlated V, random W, a non-trivial prior) against the
    textbook filter on the received rows and the covariance-form reference."""
    rng, A, B, C, W, V = system(seed, stable=True)
    K, M, N = A.shape[0], C.shape[0], B.shape[1]
    f = estimator.LoopFilter(A, B, C, V, W)
    g = estimator.CovarianceLoopFilter(A, B, C, V, W)
    x, P = rng.standard_normal(K), random_spd(rng, K)
    R = f.factor(P)
    xt, Pt, xc, Pc = x.copy(), P.copy(), x.copy(), P.copy()
    for mask in masks:
        y, u = rng.standard_normal(M), rng.standard_normal(N)
        x, R, diverged = f.step(x, R, y, mask, u)
        r = np.flatnonzero(mask)
        xt, Pt = textbook_predict(*textbook_update(xt, Pt, y[r], C[r], V[np.ix_(r, r)]),
                                  A, B, u, W)
        xc, Pc = g.step(xc, Pc, y, mask, u)
        assert not diverged
        np.testing.assert_array_equal(R, np.tril(R))
        P = f.cov(R)
        np.testing.assert_allclose(P, Pt, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(x, xt, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(P, Pc, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(x, xc, rtol=1e-11, atol=1e-13)


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_sqrt_loop_filter_equals_textbook_on_shipped_scenarios(path):
    """From the usual start P(0) = 0, 100 slots of a plant under random arrivals (a rate
    drawn per slot): the textbook filter of SPEC §2, to rounding."""
    sc = scn.load(path)
    K, M, N = sc.K, sc.M, sc.N
    f = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    rng = np.random.default_rng(13)
    x, R = np.zeros(K), f.factor(np.zeros((K, K)))
    xt, Pt, x_true = np.zeros(K), np.zeros((K, K)), np.zeros(K)
    for _ in range(100):
        y = sc.C @ x_true + rng.standard_normal(M)
        u = rng.standard_normal(N)
        mask = rng.random(M) < rng.uniform(0.0, 1.0)
        x, R, diverged = f.step(x, R, y, mask, u)
        r = np.flatnonzero(mask)
        xt, Pt = textbook_predict(
            *textbook_update(xt, Pt, y[r], sc.C[r], sc.V[np.ix_(r, r)]), sc.A, sc.B, u, sc.W)
        assert not diverged
        scale = max(1.0, np.abs(Pt).max())
        np.testing.assert_allclose(f.cov(R), Pt, rtol=1e-9, atol=1e-12 * scale)
        np.testing.assert_allclose(x, xt, rtol=1e-9, atol=1e-12 * max(1.0, np.abs(xt).max()))
        x_true = np.clip(sc.A @ x_true + sc.B @ u + rng.standard_normal(K), -100, 100)


def test_sqrt_update_and_predict_alone_and_step_is_both():
    rng, A, B, C, W, V = system(8, K=5, M=4, N=2)
    f = estimator.LoopFilter(A, B, C, V, W)
    for _ in range(30):
        mask = rng.random(4) < 0.6
        x, P, y, u = rng.standard_normal(5), random_spd(rng, 5), rng.standard_normal(4), \
            rng.standard_normal(2)
        R = f.factor(P)
        xe, Re = f.update(x, R, y, mask)
        r = np.flatnonzero(mask)
        xr, Pr = textbook_update(x, P, y[r], C[r], V[np.ix_(r, r)])
        np.testing.assert_allclose(xe, xr, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(f.cov(Re), Pr, rtol=1e-11, atol=1e-12)
        xn, Rn, diverged = f.predict(xe, Re, u)
        xp, Pp = textbook_predict(xr, Pr, A, B, u, W)
        assert not diverged
        np.testing.assert_allclose(xn, xp, rtol=1e-11, atol=1e-12)
        np.testing.assert_allclose(f.cov(Rn), Pp, rtol=1e-11, atol=1e-12)
        xs, Rs, _ = f.step(x, R, y, mask, u)
        np.testing.assert_allclose(xs, xn, rtol=1e-12, atol=1e-13)
        np.testing.assert_allclose(f.cov(Rs), f.cov(Rn), rtol=1e-12, atol=1e-13)
    none = np.zeros(4, dtype=bool)
    xe, Re = f.update(x, R, np.full(4, np.nan), none)
    assert xe is x and Re is R
    # rows not received may hold anything
    y2 = y.copy()
    y2[~mask] = np.nan
    np.testing.assert_array_equal(f.step(x, R, y, mask, u)[0], f.step(x, R, y2, mask, u)[0])


def test_sqrt_zero_prior_first_slot():
    """x̂(0) = 0, P(0) = 0: factor(0) = 0, the first update cannot move x̂, and P(1) = W."""
    _, A, B, C, W, V = system(3)
    f = estimator.LoopFilter(A, B, C, V, W)
    R0 = f.factor(np.zeros((4, 4)))
    np.testing.assert_array_equal(R0, 0.0)
    u = np.array([0.5, -1.0])
    x1, R1, diverged = f.step(np.zeros(4), R0, np.ones(3), np.ones(3, dtype=bool), u)
    np.testing.assert_allclose(x1, B @ u, atol=1e-15)
    np.testing.assert_allclose(f.cov(R1), W, atol=1e-14)
    assert not diverged


def test_sqrt_mask_sets_beyond_the_kept_ones():
    """More received sets than are kept (the oldest go): the same results."""
    rng, A, B, C, W, V = system(9, K=4, M=6, N=2, stable=True)
    f = estimator.LoopFilter(A, B, C, V, W)
    f._MAX_SETS = 3
    g = estimator.CovarianceLoopFilter(A, B, C, V, W)
    x, R, xc, Pc = np.zeros(4), np.zeros((4, 4)), np.zeros(4), np.zeros((4, 4))
    for _ in range(80):
        mask = rng.random(6) < 0.5
        y, u = rng.standard_normal(6), rng.standard_normal(2)
        x, R, _ = f.step(x, R, y, mask, u)
        xc, Pc = g.step(xc, Pc, y, mask, u)
        np.testing.assert_allclose(f.cov(R), Pc, rtol=1e-11, atol=1e-13)
        np.testing.assert_allclose(x, xc, rtol=1e-11, atol=1e-13)
    assert len(f._sets) <= 3


def mp_filter(sc, ys, masks, us, prec=400):
    """The covariance recursion of SPEC §2 in 400-bit arithmetic (mpmath)."""
    K = sc.K

    def mat(a):
        return mpmath.matrix(np.atleast_2d(a).tolist())

    out = []
    with mpmath.workprec(prec):
        A, B, W = mat(sc.A), mat(sc.B), mat(sc.W)
        x, P = mpmath.matrix(K, 1), mpmath.matrix(K, K)
        for y, mask, u in zip(ys, masks, us, strict=True):
            r = np.flatnonzero(mask)
            if r.size:
                Cr, Vr = mat(sc.C[r]), mat(sc.V[np.ix_(r, r)])
                Kg = P * Cr.T * mpmath.inverse(Cr * P * Cr.T + Vr)
                x = x + Kg * (mpmath.matrix(y[r].tolist()) - Cr * x)
                P = (mpmath.eye(K) - Kg * Cr) * P
            x = A * x + B * mpmath.matrix(u.tolist())
            P = A * P * A.T + W
            out.append((np.array(x.tolist(), dtype=float)[:, 0],
                        np.array(P.tolist(), dtype=float)))
    return out


def test_sensor_outage_covariance_form_fails_square_root_form_holds():
    """L5-N5-M5, 250 slots without sensor packets (P grows to about 1e22), then packets:
    the covariance form turns indefinite and is wrong by orders of magnitude; the
    square-root form stays PSD and matches the recursion computed in 400-bit arithmetic."""
    sc = SC5
    rng = np.random.default_rng(2)
    T, start, length = 312, 50, 250
    masks = rng.random((T, sc.M)) < 0.5
    masks[start:start + length] = False
    ys, us = 10 * rng.standard_normal((T, sc.M)), rng.standard_normal((T, sc.N))
    ref = mp_filter(sc, ys, masks, us)
    f = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    g = estimator.CovarianceLoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    x, R = np.zeros(sc.K), np.zeros((sc.K, sc.K))
    xc, Pc = np.zeros(sc.K), np.zeros((sc.K, sc.K))
    err_sqrt, err_cov, ev_cov = [], [], []
    for t in range(T):
        x, R, diverged = f.step(x, R, ys[t], masks[t], us[t])
        xc, Pc = g.step(xc, Pc, ys[t], masks[t], us[t])
        assert not diverged
        if t >= start + length:
            x_ref, P_ref = ref[t]
            P = f.cov(R)
            assert_psd(P)
            n = np.linalg.norm(P_ref)
            err_sqrt.append(np.linalg.norm(P - P_ref) / n)
            err_cov.append(np.linalg.norm(Pc - P_ref) / n)
            ev = np.linalg.eigvalsh(Pc)
            ev_cov.append(ev.min() / ev.max())
            np.testing.assert_allclose(x, x_ref, rtol=1e-4, atol=1e-4)
    assert max(err_sqrt) < 1e-5, err_sqrt
    assert max(err_cov) > 1.0, err_cov  # the reference is off by more than P itself
    assert min(ev_cov) < -1e-6, ev_cov  # and indefinite


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_300_slot_sensor_outage_at_every_shipped_scale(path):
    """The field case: 300 slots without sensor packets (actuators acknowledged, u = −F x̂),
    then packets again. Finite, PSD, bounded throughout; Tr(QP) back to the undisturbed
    run's."""
    sc = scn.load(path)
    rec = run_outage(sc, start=40, length=300, recover=200, p=0.7, seed=1)
    np.testing.assert_allclose(rec["trace"][1][-50:], rec["trace"][0][-50:], rtol=1e-9)
    assert not rec["diverged"][1][-100:].any()


def run_outage(sc, start, length, recover, p, seed, acks=True, check_every=1):
    """Two closed-loop runs (u = −F x̂ of each run's own estimate) on common random
    numbers: undisturbed, and with no sensor packet in slots [start, start + length)
    (and, unless ``acks``, no actuator either: u_rx = 0). Returns per-slot Tr(QP),
    diverged flags and the slot at which a bound first acts by the unbounded prediction
    (covariance form)."""
    F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    f = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    T = start + length + recover
    rng = np.random.default_rng(seed)
    masks = rng.random((T, sc.M)) < p
    v = rng.standard_normal((T, sc.M))
    w = rng.standard_normal((T, sc.K))
    out = {"trace": [], "diverged": [], "x_hat": []}
    for disturbed in (False, True):
        x, R, x_true = np.zeros(sc.K), np.zeros((sc.K, sc.K)), np.zeros(sc.K)
        trace, flags = np.empty(T), np.empty(T, dtype=bool)
        for t in range(T):
            if disturbed and t == start:
                x_start, P_start = x, f.cov(R)
            out_now = disturbed and start <= t < start + length
            mask = masks[t] & (not out_now)
            u = -F @ x if acks or not out_now else np.zeros(sc.N)
            x, R, flags[t] = f.step(x, R, sc.C @ x_true + v[t], mask, u)
            P = f.cov(R)
            trace[t] = np.trace(sc.Q @ P)
            if t % check_every == 0 or t >= start + length:
                assert_bounded(f, x, R, sc.Q)
            x_true = np.clip(sc.A @ x_true + sc.B @ u + w[t], -sc.x_max, sc.x_max)
        out["trace"].append(trace)
        out["diverged"].append(flags)
        out["x_hat"].append(x)
    # the slot whose prediction first has an eigenvalue of P above P_MAX or a component of
    # x̂ beyond X_MAX, unbounded
    onset, x, P = None, x_start, P_start
    for t in range(start, start + length):
        P = sc.A @ P @ sc.A.T + sc.W
        x = sc.A @ x - sc.B @ (F @ x) if acks else sc.A @ x
        if (np.linalg.eigvalsh(0.5 * (P + P.T)).max() > estimator.P_MAX
                or np.abs(x).max() > estimator.X_MAX):
            onset = t
            break
    out["onset"] = onset
    return out


def check_outage(sc, length, p, seed, acks=True):
    start, recover = 40, 200
    rec = run_outage(sc, start, length, recover, p, seed, acks=acks, check_every=7)
    (tr0, tr1), (dv0, dv1) = rec["trace"], rec["diverged"]
    end = start + length
    assert not dv0.any()
    np.testing.assert_array_equal(tr1[:start], tr0[:start])
    onset = rec["onset"]
    if onset is None:
        assert not dv1[:end].any()
    else:  # off before the bound acts, on from then until packets return
        assert not dv1[:onset - 1].any()
        assert dv1[onset + 1:end].all()
    # recovery: the Riccati recursion forgets its start geometrically (measured: to 1e-15
    # within 150 slots at p = 0.5, 20×20×20); the outage left Tr(QP) up to 1e25
    assert not dv1[end + recover // 2:].any()
    np.testing.assert_allclose(tr1[-20:], tr0[-20:], rtol=1e-9)
    if acks:  # the loop too is back on the undisturbed run (measured: to 1e-10 or closer)
        x0, x1 = rec["x_hat"]
        np.testing.assert_allclose(x1, x0, rtol=1e-6, atol=1e-6)
    # without acknowledgements the controller's first commands after the outage act on a
    # prior of about 1e12 and drive the true state into its clip, which the model does not
    # know; the covariance form does the same there, so x̂ is not compared


@settings(max_examples=3)
@given(length=st.integers(0, 10_000), p=st.floats(0.5, 1.0), seed=st.integers(0, 2**16),
       acks=st.booleans())
@example(length=10_000, p=0.5, seed=0, acks=False)
def test_outage_of_any_length_then_recovery_5x5x5(length, p, seed, acks):
    """Sensors silent for 0–10,000 slots (actuators acknowledged or silent too), then
    packets at rate p: bounded throughout, diverged exactly while a bound acts, Tr(QP)
    back to the undisturbed run's."""
    check_outage(SC5, length, p, seed, acks)


@pytest.mark.slow
@settings(max_examples=3)
@given(length=st.integers(0, 10_000), p=st.floats(0.5, 1.0), seed=st.integers(0, 2**16),
       acks=st.booleans())
@example(length=10_000, p=0.5, seed=0, acks=False)
def test_outage_of_any_length_then_recovery_20x20x20(length, p, seed, acks):
    """Sensors silent for 0–10,000 slots (actuators acknowledged or silent too), then
    packets at rate p: bounded throughout, diverged exactly while a bound acts, Tr(QP)
    back to the undisturbed run's."""
    check_outage(SC20, length, p, seed, acks)


@pytest.mark.slow
@settings(max_examples=40)
@given(length=st.integers(0, 10_000), p=st.floats(0.5, 1.0), seed=st.integers(0, 2**16),
       acks=st.booleans(), big=st.booleans())
def test_outage_of_any_length_then_recovery_many(length, p, seed, acks, big):
    check_outage(SC20 if big else SC5, length, p, seed, acks)


huge = st.floats(-1e308, 1e308, allow_nan=False)


# beyond about 1e150 an input overflows on the fast path before the bounded path answers
@pytest.mark.filterwarnings("ignore:overflow encountered:RuntimeWarning")
@pytest.mark.filterwarnings("ignore:invalid value encountered:RuntimeWarning")
@given(x=arrays(np.float64, 5, elements=huge), y=arrays(np.float64, 5, elements=huge),
       u=arrays(np.float64, 5, elements=huge), r_scale=st.floats(0.0, 1e300),
       mask=arrays(bool, 5), seed=st.integers(0, 2**16))
def test_absurd_inputs_never_give_inf_or_nan(x, y, u, r_scale, mask, seed):
    """Huge finite inputs (inputs are checked finite at the edge, not for size): every
    output finite and within the bounds, also as float32; then normal traffic brings the
    plant back (diverged off)."""
    sc = SC5
    f = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    rng = np.random.default_rng(seed)
    R = r_scale * np.tril(rng.standard_normal((5, 5)))
    x1, R1, diverged = f.step(x, R, y, mask, u)
    assert_bounded(f, x1, R1, sc.Q)
    xe, Re = f.update(x, R, y, mask)
    if mask.any():
        assert_bounded(f, xe, Re, sc.Q)
    else:  # no row: unchanged, as it came
        assert xe is x and Re is R
    xp, Rp, _ = f.predict(x, R, u)
    assert_bounded(f, xp, Rp, sc.Q)
    if (np.abs(x1).max() >= estimator.X_MAX
            or np.linalg.eigvalsh(f.cov(R1)).max() >= estimator.P_MAX * (1 - 1e-9)):
        assert diverged  # on a bound
    # normal traffic: the estimate forgets its start, as a filter started at the prior does
    g = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    x_ref, R_ref, x_true = np.zeros(5), np.zeros((5, 5)), np.zeros(5)
    for t in range(100):
        u = -F @ x_ref
        y = sc.C @ x_true + rng.standard_normal(5)
        x1, R1, diverged = f.step(x1, R1, y, np.ones(5, dtype=bool), u)
        x_ref, R_ref, _ = g.step(x_ref, R_ref, y, np.ones(5, dtype=bool), u)
        if t % 10 == 0:
            assert_bounded(f, x1, R1, sc.Q)
        x_true = np.clip(sc.A @ x_true + sc.B @ u + rng.standard_normal(5), -100, 100)
    assert not diverged
    np.testing.assert_allclose(x1, x_ref, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(f.cov(R1), g.cov(R_ref), rtol=1e-9, atol=1e-9)


def test_nan_in_a_received_row_reads_as_zero_and_says_so():
    sc = SC5
    f = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    x, R = np.ones(5), np.eye(5)
    y = np.ones(5)
    y_nan = y.copy()
    y_nan[2] = np.nan
    x1, R1, diverged = f.step(x, R, y_nan, np.ones(5, dtype=bool), np.zeros(5))
    assert diverged
    assert_bounded(f, x1, R1, sc.Q)
    y0 = y.copy()
    y0[2] = 0.0
    np.testing.assert_allclose(x1, f.step(x, R, y0, np.ones(5, dtype=bool), np.zeros(5))[0])


@given(K=st.integers(1, 20), rank=st.integers(0, 20), log_scale=st.floats(-8, 11),
       seed=st.integers(0, 2**16))
def test_factor_then_cov_round_trips(K, rank, log_scale, seed):
    """factor(P) is lower triangular with R Rᵀ = P for PSD P, singular included; for P
    positive definite it is the Cholesky factor."""
    rng = np.random.default_rng(seed)
    rank = min(rank, K)
    G = 10.0 ** log_scale * rng.standard_normal((K, rank))
    P = G @ G.T
    R = estimator.factor(P)
    np.testing.assert_array_equal(R, np.tril(R))
    assert (np.diagonal(R) >= 0).all()
    norm = np.linalg.norm(P, 2)
    np.testing.assert_allclose(estimator.cov(R), P, rtol=0, atol=1e-13 * K * norm)
    if rank == 0:
        np.testing.assert_array_equal(R, 0.0)
    P_pd = P + 10.0 ** (2 * log_scale) * np.eye(K)  # condition number ≤ 1 + ‖G/scale‖²
    np.testing.assert_allclose(estimator.factor(P_pd), np.linalg.cholesky(P_pd),
                               rtol=1e-8, atol=1e-10 * np.sqrt(np.linalg.norm(P_pd, 2)))
    # the batched form, and the method of the filter
    Rb = estimator.factor(np.stack([P, P_pd]))
    np.testing.assert_allclose(estimator.cov(Rb)[1], P_pd, rtol=1e-12,
                               atol=1e-13 * K * np.linalg.norm(P_pd, 2))
    f = estimator.LoopFilter(np.eye(K), np.zeros((K, 1)), np.eye(K), np.eye(K), np.eye(K))
    np.testing.assert_array_equal(f.factor(P), R)
    np.testing.assert_array_equal(f.cov(R), estimator.cov(R))


def test_bound_keeps_eigenvectors_and_the_estimate_in_its_prior():
    """Beyond the bound: P's eigenvectors and its eigenvalues below the bound are kept, those
    above are held at P_MAX, and x̂'s component along each held eigenvector shrinks with
    its standard deviation, so that x̂ᵀP⁻¹x̂ is unchanged."""
    rng = np.random.default_rng(4)
    K = 6
    U = np.linalg.qr(rng.standard_normal((K, K)))[0]
    # standard deviations; x̂ of size 1e15 resolves 0.2, so the small ones are 1e6 here
    s = np.array([1e15, 3e13, 1e9, 1e8, 1e7, 1e6])
    R = np.linalg.qr((U * s).T, mode="r").T  # R Rᵀ = U diag(s)² Uᵀ, lower
    x = U @ (s * rng.standard_normal(K))
    # A = I, W = 0: the prediction is the identity, only the bound acts
    f = estimator.LoopFilter(np.eye(K), np.zeros((K, 1)), np.eye(K), np.eye(K), np.zeros((K, K)))
    x1, R1, diverged = f.predict(x, R, np.zeros(1))
    assert diverged
    held = np.minimum(s, np.sqrt(estimator.P_MAX))
    # R1 R1ᵀ = U diag(held)² Uᵀ, read on the factor, which resolves what P = R Rᵀ cannot
    # (its rounding is 1e-16 of 1e24)
    np.testing.assert_allclose(np.linalg.norm(U.T @ R1, axis=1), held, rtol=1e-9, atol=1e-3)
    np.testing.assert_allclose(np.linalg.svd(R1, compute_uv=False), held, rtol=1e-9, atol=1e-3)
    P1 = f.cov(R1)
    np.testing.assert_allclose(U.T @ x1, (U.T @ x) * held / s, rtol=1e-9, atol=1.0)
    z, z1 = (U.T @ x) / s, (U.T @ x1) / held
    np.testing.assert_allclose(z1 @ z1, z @ z, rtol=1e-5)
    # within the bound nothing changes
    x2, R2, diverged = f.predict(x1, R1, np.zeros(1))
    assert not diverged
    np.testing.assert_array_equal(x2, x1)
    np.testing.assert_allclose(f.cov(R2), P1, rtol=1e-12, atol=1e-12 * estimator.P_MAX)


def test_factor_holds_eigenvalues_at_the_bound_and_refuses_nan():
    P = np.diag([1e30, 1.0, 0.0])
    np.testing.assert_allclose(estimator.cov(estimator.factor(P)),
                               np.diag([estimator.P_MAX, 1.0, 0.0]), rtol=1e-12)
    with pytest.raises(ValueError, match="NaN or inf"):
        estimator.factor(np.full((2, 2), np.nan))


@given(seed=st.integers(0, 2**16), p=st.floats(0.0, 1.0))
def test_batched_sqrt_step_equals_loop_filter(seed, p):
    """sqrt_step on 6 plants (correlated V) against LoopFilter.step plant by plant and
    against the batched covariance functions; one plant far beyond the bound."""
    rng, A, B, C, W, V = system(seed, K=4, M=3, N=2, stable=True)
    f = estimator.LoopFilter(A, B, C, V, W)
    Bt = 6
    x = rng.standard_normal((Bt, 4))
    P = np.stack([random_spd(rng, 4) for _ in range(Bt)])
    R = estimator.factor(P)
    R[5] *= 1e20
    for _ in range(20):
        mask = rng.random((Bt, 3)) < p
        y, u = rng.standard_normal((Bt, 3)), rng.standard_normal((Bt, 2))
        xb, Rb, db = estimator.sqrt_step(x, R, y, mask, u, A, B, C, V, W)
        xc, Pc = estimator.step(x[:5], estimator.cov(R[:5]), y[:5], mask[:5], u[:5],
                                A, B, C, V, W)
        for b in range(Bt):
            x1, R1, d1 = f.step(x[b], R[b], y[b], mask[b], u[b])
            assert db[b] == d1
            # rounding in the factor is relative to the prior's (up to 1e12 for the plant
            # beyond the bound), in P to that times the posterior's
            scale = np.sqrt(max(1.0, np.abs(f.cov(R[b])).max()) * max(1.0, np.abs(f.cov(R1)).max()))
            np.testing.assert_allclose(xb[b], x1, rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(estimator.cov(Rb[b]), f.cov(R1), rtol=1e-9,
                                       atol=1e-13 * scale)
        np.testing.assert_allclose(xb[:5], xc, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(estimator.cov(Rb[:5]), Pc, rtol=1e-9, atol=1e-10)
        x, R = xb, Rb
