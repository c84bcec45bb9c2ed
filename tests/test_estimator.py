"""The modified Kalman filter (SPEC §2) against a textbook filter written here."""

from __future__ import annotations

import numpy as np
from conftest import random_spd
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from wncs import estimator
from wncs import scenario as scn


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


# ---------------------------------------------------------------------------- one loop


@given(seed=st.integers(0, 2**16), masks=arrays(bool, (40, 3)))
def test_loop_filter_equals_textbook_and_batched_filter(seed, masks):
    """LoopFilter (the service's slot path) against the textbook filter on the received rows
    and against the batched functions, over a run of random arrival patterns."""
    rng, A, B, C, W, V = system(seed, stable=True)
    K, N = A.shape[0], B.shape[1]
    f = estimator.LoopFilter(A, B, C, V, W)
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


def test_loop_filter_no_row_is_prediction_and_general_solve_when_not_pd():
    rng, A, B, C, W, V = system(3)
    f = estimator.LoopFilter(A, B, C, V, W)
    x, P = rng.standard_normal(4), random_spd(rng, 4)
    u = rng.standard_normal(2)
    none = np.zeros(3, dtype=bool)
    np.testing.assert_array_equal(f.step(x, P, np.full(3, np.nan), none, u)[0],
                                  f.predict(x, P, u)[0])
    # V indefinite: S = C P Cᵀ + V is not positive definite, Cholesky fails, solve answers
    Vbad = -4.0 * np.eye(3)
    g = estimator.LoopFilter(A, B, C, Vbad, W)
    y = rng.standard_normal(3)
    allr = np.ones(3, dtype=bool)
    xg, Pg = g.update(x, P, y, allr)
    xt, Pt = textbook_update(x, P, y, C, Vbad)
    np.testing.assert_allclose(xg, xt, rtol=1e-8, atol=1e-8)
