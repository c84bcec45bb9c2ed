"""The scheduler rules of SPEC §3, exactly, and the policy interface."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.optimize import linear_sum_assignment

from sim.env import BatchedEnv, run_policy
from wncs import scenario as scn
from wncs.channel import success_table
from wncs.cost import aoi_next
from wncs.lqr import dlqr
from wncs.matching import assign, channel_of, from_channels, is_valid
from wncs.policies import (
    AlternatingAoI,
    AoIGreedy,
    CSIGreedy,
    Observation,
    Persistent,
    PolicyError,
    RandomScheduler,
    RoundRobin,
    SuccessAwareAoI,
    make_policy,
    make_scheduler,
    policy_names,
)

GAINS = np.array([10.0**e for e in range(-10, 0)])


@pytest.fixture(scope="module")
def sc():
    """M = 3 sensors, N = 2 actuators (D = 5 devices), L = 3 channels, K = 2."""
    return scn.generate(2, 3, 2, 3, seed=8)


def obs_for(sc, csi, aoi=None, t=0):
    csi = np.asarray(csi, dtype=np.float64)
    if csi.ndim == 2:
        csi = csi[None]
    Bt = csi.shape[0]
    aoi = np.zeros((Bt, sc.D), dtype=np.int64) if aoi is None else np.asarray(aoi)
    if aoi.ndim == 1:
        aoi = aoi[None]
    t = np.broadcast_to(np.asarray(t, dtype=np.int64), (Bt,)).copy()
    return Observation(t=t, x_hat=np.zeros((Bt, sc.K)), P=np.zeros((Bt, sc.K, sc.K)),
                       u_prev=np.zeros((Bt, sc.N)), csi=csi, aoi=aoi)


def ones_csi(sc, Bt=1):
    return np.full((Bt, sc.D, sc.L), 1e-5)


# --------------------------------------------------------------------------- round robin


def test_round_robin_rule_wraps(sc):
    rr = RoundRobin(sc)
    Dn, L = sc.D, sc.L
    for t in range(3 * Dn + 1):
        Dm = rr.schedule(obs_for(sc, ones_csi(sc), t=t))[0]
        assert is_valid(Dm) and Dm.sum() == L
        for l in range(L):
            assert Dm[(t + l) % Dn, l]
    # explicit wrap: at t = D − 1 channel 1 goes back to device 0
    Dm = rr.schedule(obs_for(sc, ones_csi(sc), t=Dn - 1))[0]
    np.testing.assert_array_equal(channel_of(Dm), [1, 2, -1, -1, 0])


def test_round_robin_shifts_by_one_per_slot(sc):
    rr = RoundRobin(sc)
    prev = None
    for t in range(2 * sc.D):
        Dm = rr.schedule(obs_for(sc, ones_csi(sc), t=t))[0]
        if prev is not None:
            # what device d had at t−1, device d+1 has at t
            np.testing.assert_array_equal(np.roll(prev, 1, axis=0), Dm)
        prev = Dm


def test_round_robin_batched_per_plant_slot(sc):
    rr = RoundRobin(sc)
    ts = np.array([0, 4, 7])
    Db = rr.schedule(obs_for(sc, ones_csi(sc, 3), aoi=np.zeros((3, sc.D), int), t=ts))
    for b, t in enumerate(ts):
        np.testing.assert_array_equal(Db[b], rr.schedule(obs_for(sc, ones_csi(sc), t=t))[0])


def test_round_robin_ignores_csi(sc):
    rr = RoundRobin(sc)
    rng = np.random.default_rng(0)
    csi = GAINS[rng.integers(0, 10, (1, sc.D, sc.L))]
    np.testing.assert_array_equal(rr.schedule(obs_for(sc, csi, t=3)),
                                  rr.schedule(obs_for(sc, ones_csi(sc), t=3)))


# --------------------------------------------------------------------------- persistent


def make_persistent(sc, seeds):
    p = Persistent(sc)
    p.reset([np.random.default_rng(s) for s in seeds])
    return p


def holders(Dm):
    """Device holding each channel, (L,)."""
    return Dm.argmax(axis=0)


def test_persistent_initial_random_permutation(sc):
    for s in range(20):
        p = make_persistent(sc, [s])
        Dm = p.schedule(obs_for(sc, ones_csi(sc)))[0]
        assert is_valid(Dm) and Dm.sum() == sc.L
        expected = np.random.default_rng(s).permutation(sc.D)[: sc.L]
        np.testing.assert_array_equal(holders(Dm), expected)


def test_persistent_failed_holder_keeps_channel_whatever_csi(sc):
    p = make_persistent(sc, [3])
    rng = np.random.default_rng(0)
    D0 = p.schedule(obs_for(sc, ones_csi(sc)))
    for _ in range(10):
        p.observe(D0, np.zeros((1, sc.D), dtype=bool))
        csi = GAINS[rng.integers(0, 10, (1, sc.D, sc.L))]
        np.testing.assert_array_equal(p.schedule(obs_for(sc, csi)), D0)


def test_persistent_partial_success(sc):
    p = make_persistent(sc, [5])
    D0 = p.schedule(obs_for(sc, ones_csi(sc)))
    h0 = holders(D0[0])
    delivered = np.zeros((1, sc.D), dtype=bool)
    delivered[0, h0[1]] = True  # only the holder of channel 1 got through
    p.observe(D0, delivered)
    h1 = holders(p.schedule(obs_for(sc, ones_csi(sc)))[0])
    assert h1[0] == h0[0] and h1[2] == h0[2]
    assert h1[1] not in h0  # a device holding none, not the one just released


def test_persistent_hand_over_excludes_holders_and_released():
    # D = 5, L = 2: holders [0, 1], non-holders {2, 3, 4}; both deliver
    sc = scn.generate(2, 3, 2, 2, seed=1)
    seen = set()
    for s in range(300):
        p = make_persistent(sc, [s])
        p.holders = np.array([[0, 1]])
        D0 = from_channels(np.array([[0, 1, -1, -1, -1]]), 2)
        p.observe(D0, np.array([[True, True, False, False, False]]))
        h = p.holders[0]
        assert h[0] != h[1]
        assert set(h) <= {2, 3, 4}, h  # never a released device while others are free
        seen.add(tuple(h))
    assert len(seen) == 6  # every ordered pair of the three free devices occurs


def test_persistent_hand_over_uniform():
    # D = 10, L = 2: one success hands channel 0 to one of the 8 devices holding none
    sc = scn.generate(2, 5, 5, 2, seed=1)
    counts = np.zeros(sc.D)
    trials = 4000
    for s in range(trials):
        p = make_persistent(sc, [s])
        p.holders = np.array([[0, 1]])
        delivered = np.zeros((1, sc.D), dtype=bool)
        delivered[0, 0] = True
        p.observe(from_channels(np.array([[0, 1] + [-1] * 8]), 2), delivered)
        assert p.holders[0, 1] == 1
        counts[p.holders[0, 0]] += 1
    assert counts[0] == 0 and counts[1] == 0
    np.testing.assert_allclose(counts[2:] / trials, 1 / 8, atol=0.025)


def test_persistent_fallback_when_no_fresh_device():
    # D = 4, L = 3: holders [0, 1, 2], free {3}; holders of channels 0 and 1 deliver.
    # Channel 0 → 3 (the only fresh device). Channel 1: nobody fresh is left, so a
    # device is drawn among all holding none, i.e. the released 0 or 1.
    sc = scn.generate(2, 2, 2, 3, seed=1)
    seen = set()
    for s in range(200):
        p = make_persistent(sc, [s])
        p.holders = np.array([[0, 1, 2]])
        D0 = from_channels(np.array([[0, 1, 2, -1]]), 3)
        p.observe(D0, np.array([[True, True, False, False]]))
        h = p.holders[0]
        assert h[0] == 3 and h[2] == 2
        assert h[1] in (0, 1)
        seen.add(int(h[1]))
    assert seen == {0, 1}


def test_persistent_in_episode_keeps_until_success(default_scenario):
    """On the real environment: a channel changes hands exactly after its holder succeeds."""
    sc = default_scenario
    F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    pol = make_policy("persistent+lqr", sc)
    env = BatchedEnv(sc, 4)
    rec = []
    run_policy(env, pol, seed=3, on_slot=lambda t, D, u, info: rec.append(
        (D.copy(), info["delivered"].copy())))
    changes = 0
    for (D, dlv), (D_next, _) in zip(rec, rec[1:], strict=False):
        for b in range(env.B):
            h, h_next = holders(D[b]), holders(D_next[b])
            assert is_valid(D[b]) and D[b].sum() == sc.L
            for l in range(sc.L):
                if dlv[b, h[l]]:
                    # D = 10, L = 5: a fresh device always exists, so the channel moves on
                    assert h_next[l] != h[l]
                    assert h_next[l] not in h
                    changes += 1
                else:
                    assert h_next[l] == h[l]
    assert changes > 0


def test_persistent_memory_round_trip(sc):
    p = make_persistent(sc, [1, 2])
    p.schedule(obs_for(sc, ones_csi(sc, 2), aoi=np.zeros((2, sc.D), int)))
    mem = p.memory(1)
    q = make_persistent(sc, [7, 8])
    q.restore(1, mem)
    assert q.memory(1) == mem


# --------------------------------------------------------------------------- AoI-greedy


def aoi_greedy_reference(aoi, csi, L):
    order = sorted(range(len(aoi)), key=lambda d: (-aoi[d], d))[:L]
    free = list(range(L))
    ch = [-1] * len(aoi)
    for d in order:
        best = max(free, key=lambda l: (csi[d][l], -l))  # highest gain, ties lower l
        ch[d] = best
        free.remove(best)
    return ch


def test_aoi_greedy_hand_example(sc):
    # AoI: device 1 and 2 tie at 5 (device 1 first), then device 0 (2)
    aoi = np.array([2, 5, 5, 0, 1])
    csi = np.full((sc.D, sc.L), 1e-9)
    csi[1] = [1e-3, 1e-2, 1e-4]  # best: channel 1
    csi[2] = [1e-5, 1e-2, 1e-3]  # best channel 1 is taken → channel 2
    csi[0] = [1e-6, 1e-1, 1e-1]  # channels 1, 2 taken → channel 0
    csi[3] = [1e-1, 1e-1, 1e-1]  # AoI 0: not reached
    Dm = AoIGreedy(sc).schedule(obs_for(sc, csi, aoi))[0]
    np.testing.assert_array_equal(channel_of(Dm), [0, 1, 2, -1, -1])


def test_aoi_greedy_ties_in_gain_go_to_lower_channel(sc):
    aoi = np.array([0, 0, 0, 0, 9])
    csi = np.full((sc.D, sc.L), 1e-4)
    Dm = AoIGreedy(sc).schedule(obs_for(sc, csi, aoi))[0]
    # device 4 first takes channel 0 (all tie), then devices 0, 1 (ties: lower index)
    np.testing.assert_array_equal(channel_of(Dm), [1, 2, -1, -1, 0])


def test_aoi_greedy_uses_all_channels_even_bad_ones(sc):
    csi = np.full((sc.D, sc.L), 1e-10)
    Dm = AoIGreedy(sc).schedule(obs_for(sc, csi))[0]
    assert Dm.sum() == sc.L and is_valid(Dm)


@given(
    aoi=arrays(np.int64, (4, 5), elements=st.integers(0, 3)),
    hidx=arrays(np.int64, (4, 5, 3), elements=st.integers(7, 9)),
)
def test_aoi_greedy_matches_reference(sc, aoi, hidx):
    csi = GAINS[hidx]  # three gain levels: ties everywhere
    Db = AoIGreedy(sc).schedule(obs_for(sc, csi, aoi))
    for b in range(4):
        ref = aoi_greedy_reference(aoi[b].tolist(), csi[b].tolist(), sc.L)
        np.testing.assert_array_equal(channel_of(Db[b]), ref)


def test_aoi_update_rule():
    aoi = np.array([[0, 3, 7]])
    np.testing.assert_array_equal(aoi_next(aoi, np.array([[False, True, False]])), [[1, 0, 8]])


def test_aoi_in_environment(default_scenario):
    sc = default_scenario
    env = BatchedEnv(sc, 2)
    obs = env.reset(seed=1)
    pol = make_policy("aoi_greedy+lqr", sc)
    pol.reset(env.policy_rngs())
    aoi = np.zeros((2, sc.D), dtype=int)
    np.testing.assert_array_equal(obs.aoi, aoi)
    for _ in range(30):
        D, u = pol.act(obs)
        obs, info, _ = env.step(D, u)
        aoi = np.where(info["delivered"], 0, aoi + 1)
        np.testing.assert_array_equal(obs.aoi, aoi)


# --------------------------------------------------------------------------- CSI-greedy


@given(hidx=arrays(np.int64, (3, 5, 3), elements=st.integers(0, 9)))
def test_csi_greedy_is_linear_sum_assignment(sc, hidx):
    csi = GAINS[hidx]
    Db = CSIGreedy(sc).schedule(obs_for(sc, csi))
    for b in range(3):
        r, c = linear_sum_assignment(csi[b], maximize=True)
        ref = np.zeros((sc.D, sc.L), dtype=bool)
        ref[r, c] = True
        # all L pairs kept, even at gain 1e-10
        assert Db[b].sum() == sc.L and is_valid(Db[b])
        assert csi[b][Db[b]].sum() == csi[b][ref].sum()
        np.testing.assert_array_equal(Db[b], ref)


def test_csi_greedy_keeps_pairs_with_tiny_gain(sc):
    Dm = CSIGreedy(sc).schedule(obs_for(sc, np.full((sc.D, sc.L), 1e-10)))[0]
    assert Dm.sum() == sc.L


def test_csi_greedy_optimal_brute_force(sc):
    rng = np.random.default_rng(2)
    csi = GAINS[rng.integers(0, 10, (sc.D, sc.L))]
    Dm = CSIGreedy(sc).schedule(obs_for(sc, csi))[0]
    best = max(sum(csi[d, l] for l, d in enumerate(p))
               for p in itertools.permutations(range(sc.D), sc.L))
    assert csi[Dm].sum() == pytest.approx(best, rel=1e-12)


# --------------------------------------------------------------------------- random


def test_random_uses_l_distinct_devices(sc):
    rs = RandomScheduler(sc)
    rs.reset([np.random.default_rng(s) for s in range(3)])
    counts = np.zeros(sc.D)
    for _ in range(300):
        Db = rs.schedule(obs_for(sc, ones_csi(sc, 3), aoi=np.zeros((3, sc.D), int)))
        for Dm in Db:
            assert is_valid(Dm) and Dm.sum() == sc.L
            counts += Dm.any(axis=1)
    # each device is picked with probability L / D
    np.testing.assert_allclose(counts / 900, sc.L / sc.D, atol=0.06)


def test_random_is_permutation_of_policy_stream(sc):
    rs = RandomScheduler(sc)
    rs.reset([np.random.default_rng(42)])
    ref = np.random.default_rng(42)
    for _ in range(5):
        Dm = rs.schedule(obs_for(sc, ones_csi(sc)))[0]
        np.testing.assert_array_equal(holders(Dm), ref.permutation(sc.D)[: sc.L])


# --------------------------------------------------------------------------- sa_aoi


def test_sa_aoi_weights(sc):
    rng = np.random.default_rng(3)
    for _ in range(20):
        hidx = rng.integers(0, 10, (sc.D, sc.L))
        csi = GAINS[hidx]
        aoi = rng.integers(0, 6, sc.D)
        succ = success_table(GAINS, 23.0, -60.0, 2.0, 200)[hidx]
        w = (aoi[:, None] + 1.0) * succ
        Dm = SuccessAwareAoI(sc).schedule(obs_for(sc, csi, aoi))[0]
        np.testing.assert_array_equal(Dm, assign(w))
        assert np.all(w[Dm] > 1e-6)
        best = max(sum(w[d, l] for l, d in enumerate(p) if d is not None)
                   for p in itertools.product([None, *range(sc.D)], repeat=sc.L)
                   if len({d for d in p if d is not None}) == sum(d is not None for d in p))
        assert w[Dm].sum() == pytest.approx(best, abs=1e-6 * sc.L)


def test_sa_aoi_drops_hopeless_pairs(sc):
    csi = np.full((sc.D, sc.L), 1e-9)  # success 3.8e-209: dropped
    csi[4, 2] = 1e-7
    csi[0, 0] = 1e-8  # success 7e-6, times AoI + 1 = 1: above 1e-6, kept
    Dm = SuccessAwareAoI(sc).schedule(obs_for(sc, csi, np.zeros(sc.D, int)))[0]
    np.testing.assert_array_equal(channel_of(Dm), [0, -1, -1, -1, 2])


def test_sa_aoi_prefers_older_device(sc):
    csi = np.full((sc.D, sc.L), 1e-10)
    csi[1, 0] = csi[3, 0] = 1e-5  # two devices compete for the only good channel
    aoi = np.array([0, 1, 0, 4, 0])
    Dm = SuccessAwareAoI(sc).schedule(obs_for(sc, csi, aoi))[0]
    np.testing.assert_array_equal(channel_of(Dm), [-1, -1, -1, 0, -1])


def _brute_best(w, L):
    return max(sum(w[d, l] for l, d in enumerate(p) if d is not None)
               for p in itertools.product([None, *range(w.shape[0])], repeat=L)
               if len({d for d in p if d is not None}) == sum(d is not None for d in p))


def test_alt_aoi_is_the_max_weight_matching_of_its_weights(sc):
    rng = np.random.default_rng(5)
    succ_t = success_table(GAINS, 23.0, -60.0, 2.0, 200)
    for _ in range(20):
        hidx = rng.integers(0, 10, (sc.D, sc.L))
        aoi = rng.integers(0, 4, sc.D)
        w_dev = np.where(np.arange(sc.D) < sc.M, aoi + 1.0,
                         np.where(aoi > 0, 1e3 + aoi, 0.0))
        w = w_dev[:, None] * succ_t[hidx]
        Dm = AlternatingAoI(sc).schedule(obs_for(sc, GAINS[hidx], aoi))[0]
        np.testing.assert_array_equal(Dm, assign(w))
        assert w[Dm].sum() == pytest.approx(_brute_best(w, sc.L), abs=1e-6 * sc.L)
        # an actuator acknowledged in the last slot (AoI 0) waits
        assert not Dm[sc.M:][aoi[sc.M:] == 0].any()


def test_alt_aoi_schedules_the_predicted_actuators_when_channels_suffice(sc):
    """Owed actuators with a usable channel all get one when they have distinct good channels;
    sensors never displace them, whatever their AoI."""
    csi = np.full((sc.D, sc.L), 1e-10)
    csi[sc.M + 0, 0] = csi[sc.M + 1, 1] = 1e-5  # each actuator has its own good channel
    csi[:sc.M, :] = 1e-5  # every sensor could use every channel
    aoi = np.array([50, 60, 70, 1, 2])  # sensors far older than the actuators
    sch = AlternatingAoI(sc)
    o = obs_for(sc, csi, aoi)
    Dm = sch.schedule(o)[0]
    kap = success_table(GAINS, 23.0, -60.0, 2.0, 200)[np.searchsorted(GAINS, csi)]
    pred = sch.predicted_actuators(aoi[None], kap[None])[0]
    np.testing.assert_array_equal(pred, [True, True])
    np.testing.assert_array_equal(Dm[sc.M:].any(axis=1), pred)
    np.testing.assert_array_equal(channel_of(Dm)[sc.M:], [0, 1])
    assert channel_of(Dm)[:sc.M].tolist().count(2) == 1  # the last channel to the oldest...
    assert channel_of(Dm)[2] == 2  # ...sensor (AoI 70)


# --------------------------------------------------------------------------- policies


def test_policy_names_and_construction(default_scenario):
    from sim.calibrate import load_loss_rates

    sc = default_scenario
    names = policy_names()
    for s in ("round_robin", "persistent", "aoi_greedy", "csi_greedy", "random"):
        for c in ("lqr", "modified_lqr"):
            assert f"{s}+{c}" in names
    assert {"sa_aoi+sa_lqr", "voi+sa_lqr", "alt_aoi+sa_lqr", "oracle"} <= set(names)
    rates = load_loss_rates(sc)
    assert rates is not None, "models/loss_rates.json is stale for the default scenario"
    for n in names:
        try:
            make_policy(n, sc, rates)
        except PolicyError as e:  # a design that does not converge is reported, not hidden
            assert "not converged" in str(e)
    with pytest.raises(PolicyError):
        make_policy("nonsense+lqr", sc)
    with pytest.raises(PolicyError):
        make_scheduler("nonsense", sc)


def test_lqr_commands_only_to_scheduled_actuators(sc):
    F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    pol = make_policy("round_robin+lqr", sc)
    pol.reset([np.random.default_rng(0)])
    rng = np.random.default_rng(1)
    for t in range(2 * sc.D):
        obs = obs_for(sc, ones_csi(sc), t=t)
        obs.x_hat = rng.standard_normal((1, sc.K))
        D, u = pol.act(obs)
        sched = D[0, sc.M:].any(axis=1)
        np.testing.assert_allclose(u[0][sched], (-F @ obs.x_hat[0])[sched], rtol=1e-12)
        assert np.all(u[0][~sched] == 0.0)


def test_sa_lqr_uses_subset_gain(sc):
    from wncs.lqr import modified_lqr

    E = [0.2, 0.4]
    pol = make_policy("sa_aoi+sa_lqr", sc, {"sa_aoi": E})
    S = modified_lqr(sc.A, sc.B, sc.Q, sc.R, sc.beta, np.array(E)).S
    pol.reset([np.random.default_rng(0)])
    csi = np.full((sc.D, sc.L), 1e-10)
    csi[3, 1] = 1e-5  # only actuator 0 (device 3) can be scheduled
    obs = obs_for(sc, csi)
    obs.x_hat = np.array([[0.7, -1.3]])
    D, u = pol.act(obs)
    np.testing.assert_array_equal(channel_of(D[0]), [-1, -1, -1, 1, -1])
    b = sc.B[:, [0]]
    u0 = -sc.beta * np.linalg.solve(sc.R[:1, :1] + sc.beta * b.T @ S @ b,
                                    b.T @ S @ sc.A @ obs.x_hat[0])
    np.testing.assert_allclose(u[0], [u0[0], 0.0], rtol=1e-10)
