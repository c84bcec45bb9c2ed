"""sim.rollout: the rollout expert's matching, its two simulation engines, and its
known answers (the base neighbourhood is the base policy; a run is a function of the seed)."""

import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from sim.env import BatchedEnv
from sim.evaluate import evaluate_policy, loss_rates_for
from sim.paths import ROOT
from sim.rollout import BASES, RolloutPolicy, match_channels
from wncs.policies import make_policy
from wncs.scenario import load


@pytest.fixture(scope="module")
def l5():
    sc = load(ROOT / "scenarios" / "L5-N5-M5.json")
    return sc, loss_rates_for(sc)[0]


@pytest.mark.parametrize("shape", [(10, 5), (12, 4), (6, 6), (40, 20)])
def test_matching_has_the_optimal_weight(shape):
    rng = np.random.default_rng(sum(shape))
    n = 60
    # the schedulers' weights: a device weight times a success that is 0, tiny or 1
    succ = rng.choice([0.0, 7e-6, 1.0], size=(n,) + shape)
    W = rng.exponential(size=(n, shape[0], 1)) * succ
    W[: n // 2] = rng.random((n // 2,) + shape)  # and generic ones
    ch = match_channels(W)
    for i in range(n):
        w = np.where(W[i] > 1e-6, W[i], 0.0)
        r, c = linear_sum_assignment(w, maximize=True)
        used = ch[i][ch[i] >= 0]
        assert len(set(used.tolist())) == used.size  # one device per channel
        got = sum(W[i, d, ch[i, d]] for d in range(shape[0]) if ch[i, d] >= 0)
        assert got == pytest.approx(w[r, c].sum(), rel=1e-12, abs=1e-15)
        assert all(W[i, d, ch[i, d]] > 1e-6 for d in range(shape[0]) if ch[i, d] >= 0)


def _state_after(sc, lr, base, slots=25, B=3):
    env = BatchedEnv(sc, B, 100)
    pol = make_policy(base, sc, lr)
    obs = env.reset(0, np.arange(B))
    pol.reset(env.policy_rngs())
    for _ in range(slots):
        D, u = pol.act(obs)
        obs, info, _ = env.step(D, u)
        pol.observe(D, info["delivered"])
    return obs


@pytest.mark.parametrize("base", BASES)
def test_numba_engine_equals_numpy_reference(l5, base):
    sc, lr = l5
    obs = _state_after(sc, lr, base)
    H, R, B = 4, 3, obs.x_hat.shape[0]
    rng = np.random.default_rng(7)
    dr = {"z0": rng.standard_normal((B, R, sc.K)),
          "w": rng.standard_normal((B, H + 1, R, sc.K)),
          "v": rng.standard_normal((B, H + 1, R, sc.M)),
          "pk": rng.random((B, H + 1, R, sc.D)), "chn": rng.random((B, H + 1, R, sc.D, sc.L))}
    totals = []
    for engine in ("numpy", "numba"):
        ro = RolloutPolicy(sc, lr, base=base, horizon=H, futures=R, neighbourhood="toggle",
                           engine=engine)
        ro.reset([np.random.default_rng(b) for b in range(B)])
        D0, _ = ro.base.act(obs)
        cands = ro.candidates(obs, D0)
        owner = np.repeat(np.arange(B), [len(c) for c in cands])
        sim = ro._simulate_numpy if engine == "numpy" else ro._simulate_numba
        totals.append(sim(obs, np.arange(B), owner, np.concatenate(cands), dr, H, True))
    assert totals[0].size > 3 * R  # more candidates than the base alone
    np.testing.assert_allclose(totals[1], totals[0], rtol=1e-9)


def test_base_neighbourhood_is_the_base_policy(l5):
    sc, lr = l5
    base = evaluate_policy(sc, make_policy("voi+sa_lqr", sc, lr), 3)
    ro = evaluate_policy(sc, RolloutPolicy(sc, lr, neighbourhood="base"), 3)
    assert ro["episode_J"] == base["episode_J"]


def test_a_bar_no_candidate_can_pass_keeps_the_base(l5):
    sc, lr = l5
    base = evaluate_policy(sc, make_policy("alt_aoi+sa_lqr", sc, lr), 2)
    pol = RolloutPolicy(sc, lr, base="alt_aoi+sa_lqr", horizon=2, futures=4,
                        neighbourhood="toggle", k_se=np.inf)
    ro = evaluate_policy(sc, pol, 2)
    assert ro["episode_J"] == base["episode_J"]
    assert pol.stats["changed"] == 0


def test_same_seed_same_run(l5):
    sc, lr = l5

    def run():
        pol = RolloutPolicy(sc, lr, horizon=2, futures=4, neighbourhood="toggle", k_se=0.0)
        return evaluate_policy(sc, pol, 2)["episode_J"], pol.stats["changed"]

    (a, ca), (b, cb) = run(), run()
    assert a == b and ca == cb and ca > 0


def test_reported_gain_clears_the_bar_where_the_base_is_replaced(l5):
    """A changed decision's estimated gain is above k_se of its standard errors (its score
    mean + k_se·se was below 0); a kept one reports 0."""
    sc, lr = l5
    pol = RolloutPolicy(sc, lr, horizon=2, futures=4, neighbourhood="toggle", k_se=1.0)
    env = BatchedEnv(sc, 3, 100)
    obs = env.reset(0, np.arange(3))
    pol.reset(env.policy_rngs())
    changed = 0
    for _ in range(12):
        D, u = pol.act(obs)
        ch = (D != pol.last_base).any(axis=(1, 2))
        changed += int(ch.sum())
        assert np.all(pol.last_gain[ch] > pol.last_gain_se[ch])
        assert np.all(pol.last_gain[~ch] == 0.0) and np.all(pol.last_gain_se[~ch] == 0.0)
        obs, info, _ = env.step(D, u)
        pol.observe(D, info["delivered"])
    assert changed > 0


def test_anchored_candidates_around_the_base_match_todays_and_others_never_lose(l5):
    """Anchored at the base's own matching and weights the candidates, their scores and the
    decision are today's; anchored at another matching (a max-weight matching of random
    weights), that matching is candidate 0, and the decision is it or a candidate whose
    estimated cost difference to it, plus k_se standard errors, is below 0."""
    sc, lr = l5
    kw = dict(base="alt_aoi+sa_lqr", horizon=2, futures=4, neighbourhood="toggle", k_se=1.0)
    today, anchored, other = (RolloutPolicy(sc, lr, **kw) for _ in range(3))
    B = 3
    env = BatchedEnv(sc, B, 100)
    obs = env.reset(0, np.arange(B))
    for p in (today, anchored, other):
        p.reset([np.random.default_rng(b) for b in range(B)])
    gen = np.random.default_rng(11)
    moved = changed = 0
    for _ in range(10):
        D, u = today.act(obs)
        Da, ua = anchored.act(obs, anchor=today.last_base,
                              anchor_weights=anchored.base_weights(obs))
        assert (Da == D).all() and np.array_equal(ua, u)
        for (c1, m1, s1), (c2, m2, s2) in zip(today.last_candidates,
                                              anchored.last_candidates, strict=True):
            assert np.array_equal(c1, c2) and np.array_equal(m1, m2) and np.array_equal(s1, s2)
        Wr = gen.random((B, sc.D, sc.L)) * other.base_weights(obs).clip(0.0, 1.0)
        ch = match_channels(Wr)
        A = np.zeros((B, sc.D, sc.L), dtype=bool)
        for b in range(B):
            idx = np.flatnonzero(ch[b] >= 0)
            A[b, idx, ch[b, idx]] = True
        Do, uo = other.act(obs, anchor=A, anchor_weights=Wr)
        assert (other.last_anchor == A).all() and (other.last_base == today.last_base).all()
        for b, (c, m, s) in enumerate(other.last_candidates):
            assert np.array_equal(c[0], ch[b]) and m[0] == 0.0 and s[0] == 0.0
            got = np.where(Do[b].any(axis=1), Do[b].argmax(axis=1), -1)
            k = int(np.flatnonzero((c == got).all(axis=1))[0])  # the decision is a candidate
            if k:
                assert m[k] + s[k] < 0.0 and other.last_gain[b] == pytest.approx(-m[k])
                changed += 1
            moved += int(not np.array_equal(ch[b], today.last_candidates[b][0][0]))
        mask = Do[:, sc.M:].any(axis=2)
        np.testing.assert_allclose(uo, np.where(mask, other.gain(obs.x_hat, mask), 0.0))
        obs, info, _ = env.step(D, u)
        for p in (today, anchored, other):
            p.observe(D, info["delivered"])
    assert moved > 10 and changed > 0  # the anchor is not the base's, and is improved on
