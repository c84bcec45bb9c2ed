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
