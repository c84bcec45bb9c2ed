"""The plant + radio stand-in, the batched environment and the Gymnasium environment."""

from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import sim  # noqa: F401  (registers wncs/Codesign-v0)
from sim import env as env_mod
from sim.env import BatchedEnv, CodesignEnv, PlantStreams, run_policy
from wncs import estimator
from wncs import plant as plant_mod
from wncs import scenario as scn
from wncs.lqr import dlqr
from wncs.policies import make_policy

# gymnasium's advice on unbounded / unnormalised Boxes, not errors
ADVICE = ("recommend using a symmetric and normalized space", "is probably too")


@pytest.fixture(scope="module")
def sc(default_scenario):
    return default_scenario


def weighted_scenario(sc, seed=0):
    """The same scenario with non-identity SPD Q and R (for the cost checks)."""
    rng = np.random.default_rng(seed)
    d = sc.to_dict()
    X = rng.standard_normal((sc.K, sc.K))
    d["Q"] = (X @ X.T / sc.K + 0.5 * np.eye(sc.K)).tolist()
    Y = rng.standard_normal((sc.N, sc.N))
    d["R"] = (Y @ Y.T / sc.N + 0.5 * np.eye(sc.N)).tolist()
    return scn.from_dict(d)


# --------------------------------------------------------------------------- gymnasium


def test_check_env_passes_registered():
    e = gym.make("wncs/Codesign-v0").unwrapped
    assert isinstance(e, CodesignEnv)
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        check_env(e, skip_render_check=True)
    other = [str(w.message) for w in rec if not any(a in str(w.message) for a in ADVICE)]
    assert not other, other


@pytest.mark.filterwarnings("ignore:.*(recommend using a symmetric|is probably too)")
def test_check_env_passes_direct(small_scenario):
    check_env(CodesignEnv(small_scenario, horizon=10), skip_render_check=True)


def test_gym_reset_step_contract(sc):
    e = CodesignEnv(sc, horizon=5)
    obs, info = e.reset(seed=0)
    assert e.observation_space.contains(obs)
    assert info["episode"] == 0
    for k in range(5):
        a = e.action_space.sample()
        obs, reward, terminated, truncated, info = e.step(a)
        assert e.observation_space.contains(obs)
        assert isinstance(reward, float) and reward == -info["cost"]
        assert terminated is False
        assert truncated is (k == 4)
        assert info["assignment"].shape == (sc.D, sc.L)
        assert not np.any(info["delivered"] & ~info["assignment"].any(axis=1))


def test_gym_assignment_matrix_kept_and_reset_episodes(sc):
    e = CodesignEnv(sc, horizon=3)
    e.reset(seed=5, options={"episode": 2})
    Dm = np.zeros((sc.D, sc.L), dtype=np.float32)
    for l in range(sc.L):
        Dm[2 * l, l] = 1.0
    _, _, _, _, info = e.step({"weights": Dm, "u": np.zeros(sc.N, np.float32)})
    np.testing.assert_array_equal(info["assignment"], Dm.astype(bool))
    # zero weights: nothing assigned, nothing delivered
    _, _, _, _, info = e.step({"weights": np.zeros_like(Dm), "u": np.ones(sc.N, np.float32)})
    assert not info["assignment"].any() and not info["delivered"].any()
    assert np.all(info["u_rx"] == 0.0) and np.all(info["success_prob"] == 0.0)
    # a reset without a seed moves on to the next episode
    _, info = e.reset()
    assert info["episode"] == 3


def test_gym_matches_batched_env(sc):
    """The Gymnasium env with seed s, episode e is the batched env's plant (s, e)."""
    e = CodesignEnv(sc, horizon=100)
    obs, _ = e.reset(seed=4, options={"episode": 7})
    env = BatchedEnv(sc, 1)
    bobs = env.reset(4, [7])
    rng = np.random.default_rng(0)
    for _ in range(40):
        w = rng.random((sc.D, sc.L)).astype(np.float32)
        u = rng.standard_normal(sc.N).astype(np.float32)
        obs, r, _, _, info = e.step({"weights": w, "u": u})
        bobs, binfo, _ = env.step(info["assignment"][None], u.astype(np.float64)[None])
        assert r == -binfo["cost"][0]
        np.testing.assert_array_equal(info["delivered"], binfo["delivered"][0])
        np.testing.assert_array_equal(obs["x_hat"], bobs.x_hat[0].astype(np.float32))
        np.testing.assert_array_equal(obs["csi"], bobs.csi[0].astype(np.float32))


# --------------------------------------------------------------------------- reproducibility


def trajectory(sc, name, seed, B=3, episodes=None, loss_rates=None):
    pol = make_policy(name, sc, loss_rates)
    env = BatchedEnv(sc, B)
    states = []

    def on_slot(t, D, u, info):
        states.append((env.h.copy(), env.x.copy(), env.x_hat.copy(), D.copy(), u.copy()))

    out = run_policy(env, pol, seed, episodes=episodes, on_slot=on_slot)
    return out, states


@pytest.mark.parametrize("name", ["random+lqr", "persistent+lqr", "aoi_greedy+lqr"])
def test_same_seed_same_trajectory(sc, name):
    a, sa = trajectory(sc, name, seed=11)
    b, sb = trajectory(sc, name, seed=11)
    for k in ("cost", "state", "estimation", "control", "true_cost", "delivered", "assigned"):
        np.testing.assert_array_equal(a[k], b[k])
    for x, y in zip(sa, sb, strict=True):
        for u, v in zip(x, y, strict=True):
            np.testing.assert_array_equal(u, v)
    c, _ = trajectory(sc, name, seed=12)
    assert not np.array_equal(a["cost"], c["cost"])


def test_gym_same_seed_same_trajectory(sc):
    runs = []
    for _ in range(2):
        e = CodesignEnv(sc, horizon=30)
        obs, _ = e.reset(seed=9)
        e.action_space.seed(3)
        rows = [obs]
        for _ in range(30):
            obs, r, _, _, info = e.step(e.action_space.sample())
            rows.append((obs, r, info["delivered"], info["gain_state"]))
        runs.append(rows)
    def same(a, b):
        if isinstance(a, dict):
            assert a.keys() == b.keys()
            for k in a:
                same(a[k], b[k])
        elif isinstance(a, tuple):
            for u, v in zip(a, b, strict=True):
                same(u, v)
        else:
            np.testing.assert_array_equal(a, b)

    for x, y in zip(*runs, strict=True):
        same(x, y)


class Recorder:
    """Spies on the true plant's process and measurement noise and on the draws."""

    def __init__(self, monkeypatch):
        self.w, self.v, self.packet = [], [], []
        step, measure, chunk = plant_mod.step, plant_mod.measure, PlantStreams.chunk
        rec = self

        def spy_step(x, u_rx, w, A, B, x_max):
            rec.w.append(np.array(w))
            return step(x, u_rx, w, A, B, x_max)

        def spy_measure(x, v, C):
            rec.v.append(np.array(v))
            return measure(x, v, C)

        def spy_chunk(self_):
            c = chunk(self_)
            rec.packet.append(c["packet"].copy())
            return c

        monkeypatch.setattr(env_mod.plant, "step", spy_step)
        monkeypatch.setattr(env_mod.plant, "measure", spy_measure)
        monkeypatch.setattr(PlantStreams, "chunk", spy_chunk)


@pytest.mark.parametrize("pair", [("round_robin+lqr", "aoi_greedy+lqr"),
                                  ("random+lqr", "persistent+lqr"),
                                  ("csi_greedy+lqr", "oracle")])
def test_common_random_numbers(sc, monkeypatch, pair):
    """Two policies under one seed face the same channels, noises and packet draws."""
    recs, outs, hs = [], [], []
    for name in pair:
        rec = Recorder(monkeypatch)
        out, states = trajectory(sc, name, seed=2, B=3)
        recs.append(rec)
        outs.append(out)
        hs.append(np.stack([s[0] for s in states]))
        monkeypatch.undo()
    a, b = recs
    np.testing.assert_array_equal(hs[0], hs[1])  # channel states G(t), every slot
    for k in ("w", "v", "packet"):
        assert len(getattr(a, k)) == len(getattr(b, k)) > 0
        for x, y in zip(getattr(a, k), getattr(b, k), strict=True):
            np.testing.assert_array_equal(x, y)
    # the policies really differ
    assert not np.array_equal(outs[0]["assigned"], outs[1]["assigned"])


def test_packet_success_drawn_from_epsilon(sc, monkeypatch):
    """delivered = scheduled and u < 1 − ε(γ) of the assigned channel's state, with one
    packet uniform per device per slot, scheduled or not."""
    from sim.env import CHUNK

    rec = Recorder(monkeypatch)
    Bt = 8
    env = BatchedEnv(sc, Bt)
    pol = make_policy("random+lqr", sc)
    obs = env.reset(seed=3)
    pol.reset(env.policy_rngs())
    n_sched = 0
    for t in range(60):
        h = env.h.copy()
        D, u = pol.act(obs)
        obs, info, _ = env.step(D, u)
        base = (t // CHUNK) * Bt
        packet = np.stack([rec.packet[base + b][t % CHUNK] for b in range(Bt)])
        assert packet.shape == (Bt, sc.D)
        has = D.any(axis=2)
        ch = D.argmax(axis=2)
        p = np.where(has, sc.success[np.take_along_axis(h, ch[..., None], 2)[..., 0]], 0.0)
        np.testing.assert_array_equal(info["success_prob"], p)
        np.testing.assert_array_equal(info["delivered"], packet < p)
        assert not np.any(info["delivered"] & ~has)
        n_sched += has.sum()
    assert n_sched == 60 * 8 * sc.L


def test_channel_chain_statistics(sc):
    """Observed transitions of G agree with the scenario's transition matrices."""
    env = BatchedEnv(sc, 64)
    env.reset(seed=1)
    D = np.zeros((64, sc.D, sc.L), dtype=bool)
    u = np.zeros((64, sc.N))
    obs_count = np.zeros(3)
    exp_count = np.zeros(3)
    var = np.zeros(3)
    Dl = np.arange(sc.D)[:, None]
    Ll = np.arange(sc.L)[None, :]
    # G(0) from the stationary law: mean state index
    from wncs.channel import stationary

    pi = stationary(sc.transitions)
    h0_mean = (pi * np.arange(sc.H)).sum(-1)  # (D, L)
    diff0 = env.h.mean(axis=0) - h0_mean
    assert abs(diff0.mean()) < 0.15
    for _ in range(100):
        h = env.h.copy()
        env.step(D, u)
        h2 = env.h
        move = np.sign(h2 - h) + 1  # 0 down, 1 stay, 2 up
        T = sc.transitions[Dl, Ll, h]  # (B, D, L, H)
        hp = np.clip(h[..., None] + np.array([-1, 0, 1]), 0, sc.H - 1)
        probs = np.take_along_axis(T, hp, axis=-1)  # Pr of going to h−1, h, h+1
        at_lo, at_hi = h == 0, h == sc.H - 1
        probs[..., 0] = np.where(at_lo, 0.0, probs[..., 0])
        probs[..., 2] = np.where(at_hi, 0.0, probs[..., 2])
        probs[..., 1] = 1.0 - probs[..., 0] - probs[..., 2]
        assert np.all(np.abs(h2 - h) <= 1)  # birth-death: one step at most
        for k in range(3):
            obs_count[k] += (move == k).sum()
            exp_count[k] += probs[..., k].sum()
            var[k] += (probs[..., k] * (1 - probs[..., k])).sum()
    z = (obs_count - exp_count) / np.sqrt(var)
    assert np.all(np.abs(z) < 5), z


# --------------------------------------------------------------------------- batched = single


@pytest.mark.parametrize("name", ["random+lqr", "persistent+lqr", "aoi_greedy+lqr",
                                  "sa_aoi+sa_lqr", "round_robin+modified_lqr"])
def test_batched_equals_single_plants(sc, name):
    N = sc.N
    rates = {"sa_aoi": [0.3] * N, "round_robin": [0.5] * N}
    episodes = [5, 0, 9, 2]
    out, states = trajectory(sc, name, seed=6, B=4, episodes=episodes, loss_rates=rates)
    for b, e in enumerate(episodes):
        one, one_states = trajectory(sc, name, seed=6, B=1, episodes=[e], loss_rates=rates)
        for k in ("cost", "state", "estimation", "control", "true_cost"):
            np.testing.assert_allclose(out[k][b], one[k][0], rtol=1e-12, atol=1e-12,
                                       err_msg=f"{k}, plant {b}")
        np.testing.assert_array_equal(out["delivered"][:, b], one["delivered"][:, 0])
        np.testing.assert_array_equal(out["assigned"][:, b], one["assigned"][:, 0])
        for s_b, s_1 in zip(states, one_states, strict=True):
            np.testing.assert_array_equal(s_b[0][b], s_1[0][0])  # channel states
            np.testing.assert_array_equal(s_b[3][b], s_1[3][0])  # assignment
            np.testing.assert_allclose(s_b[1][b], s_1[1][0], rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(s_b[2][b], s_1[2][0], rtol=1e-12, atol=1e-12)


def test_batched_default_episodes_are_indices(sc):
    a = BatchedEnv(sc, 3)
    a.reset(seed=1)
    b = BatchedEnv(sc, 3)
    b.reset(seed=1, episodes=[0, 1, 2])
    np.testing.assert_array_equal(a.h, b.h)
    with pytest.raises(ValueError):
        b.reset(seed=1, episodes=[0, 1])


# --------------------------------------------------------------------------- one slot


def test_one_step_cost_parts_direct(sc):
    scw = weighted_scenario(sc)
    env = BatchedEnv(scw, 4)
    pol = make_policy("aoi_greedy+lqr", scw)
    obs = env.reset(seed=8)
    pol.reset(env.policy_rngs())
    Q, R = scw.Q, scw.R
    for t in range(40):
        xh, P, x = env.x_hat.copy(), env.P.copy(), env.x.copy()
        D, u = pol.act(obs)
        obs, info, _ = env.step(D, u)
        acked = info["delivered"][:, scw.M:]
        for b in range(4):
            u_rx = np.where(acked[b], u[b], 0.0)
            np.testing.assert_array_equal(info["u_rx"][b], u_rx)
            st = float(xh[b] @ Q @ xh[b])
            es = float(np.trace(Q @ P[b]))
            co = float(u_rx @ R @ u_rx)
            assert info["state"][b] == pytest.approx(st, rel=1e-12, abs=1e-12)
            assert info["estimation"][b] == pytest.approx(es, rel=1e-12, abs=1e-12)
            assert info["control"][b] == pytest.approx(co, rel=1e-12, abs=1e-12)
            assert info["cost"][b] == pytest.approx(st + es + co, rel=1e-12, abs=1e-12)
            tc = float(x[b] @ Q @ x[b] + u_rx @ R @ u_rx)
            assert info["true_cost"][b] == pytest.approx(tc, rel=1e-12, abs=1e-12)
        if t == 0:
            # prior x̂(0) = 0, P(0) = 0
            assert np.all(info["state"] == 0.0) and np.all(info["estimation"] == 0.0)
            assert np.all(info["true_cost"] == info["control"])


def test_second_slot_estimation_cost_is_trace_qw(sc):
    env = BatchedEnv(sc, 2)
    env.reset(seed=0)
    D = np.zeros((2, sc.D, sc.L), dtype=bool)
    u = np.zeros((2, sc.N))
    env.step(D, u)
    _, info, _ = env.step(D, u)
    np.testing.assert_allclose(info["estimation"], np.trace(sc.Q @ sc.W), rtol=1e-14)


def test_slot_order_plant_and_estimator(sc, monkeypatch):
    """One slot: y(t) = C x(t) + v(t); mKF update on received rows, predict with u_rx(t);
    x(t+1) = clip(A x + B u_rx + w)."""
    rec = Recorder(monkeypatch)
    env = BatchedEnv(sc, 3)
    pol = make_policy("random+lqr", sc)
    obs = env.reset(seed=4)
    pol.reset(env.policy_rngs())
    for _ in range(25):
        x, xh, P = env.x.copy(), env.x_hat.copy(), env.P.copy()
        D, u = pol.act(obs)
        obs, info, _ = env.step(D, u)
        w, v = rec.w[-1], rec.v[-1]
        u_rx = info["u_rx"]
        np.testing.assert_allclose(env.x, np.clip(x @ sc.A.T + u_rx @ sc.B.T + w,
                                                  -sc.x_max, sc.x_max), rtol=1e-14)
        y = x @ sc.C.T + v
        xr, Pr = estimator.step(xh, P, y, info["delivered"][:, : sc.M], u_rx,
                                sc.A, sc.B, sc.C, sc.V, sc.W)
        np.testing.assert_array_equal(env.x_hat, xr)
        np.testing.assert_array_equal(env.P, Pr)
        np.testing.assert_array_equal(obs.u_prev, u_rx)


def test_truncation_after_horizon(sc):
    env = BatchedEnv(sc, 2, horizon=7)
    env.reset(seed=0)
    D = np.zeros((2, sc.D, sc.L), dtype=bool)
    flags = [env.step(D, np.zeros((2, sc.N)))[2] for _ in range(7)]
    assert flags == [False] * 6 + [True]


# --------------------------------------------------------------------------- oracle


def test_oracle_delivers_everything(sc):
    F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    env = BatchedEnv(sc, 4)
    pol = make_policy("oracle", sc)
    rec = []
    out = run_policy(env, pol, seed=1, on_slot=lambda t, D, u, info: rec.append((u, info)))
    assert out["delivered"].all()
    P = np.zeros((sc.K, sc.K))
    for u, info in rec:
        np.testing.assert_array_equal(info["u_rx"], u)  # every command applied
        # estimation cost follows the full-arrival Riccati recursion, noise-free
        np.testing.assert_allclose(info["estimation"], np.trace(sc.Q @ P), rtol=1e-9)
        S = sc.C @ P @ sc.C.T + sc.V
        Kg = P @ sc.C.T @ np.linalg.inv(S)
        P = sc.A @ (P - Kg @ sc.C @ P) @ sc.A.T + sc.W
    # the floor: no scheduler gets a lower estimation cost in any slot
    other = run_policy(BatchedEnv(sc, 4), make_policy("aoi_greedy+lqr", sc), seed=1)
    assert np.all(out["estimation"] <= other["estimation"] * (1 + 1e-9) + 1e-9)
    assert out["estimation"].mean() < other["estimation"].mean()
