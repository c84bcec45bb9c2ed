"""training.distil's targets and fit, and the ``follow`` control output it trains."""

from __future__ import annotations

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from sim.calibrate import load_loss_rates  # noqa: E402
from sim.paths import scenario_path  # noqa: E402
from training import distil, embedding  # noqa: E402
from training.algos import obs_tensors  # noqa: E402
from training.distil import (  # noqa: E402
    candidate_scores,
    candidate_width,
    collect,
    com_logits,
    confident_labels,
    cost_loss,
    cost_targets,
    fit,
    pad_candidates,
    pair_targets,
    with_control,
)
from training.policies import Actor  # noqa: E402
from wncs.lqr import SubsetGain, modified_lqr  # noqa: E402
from wncs.policies import Observation  # noqa: E402
from wncs.scenario import load  # noqa: E402

SC = load(scenario_path("L5-N5-M5"))
HID = (32, 32)


def states(n, seed=0):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((n, SC.K, SC.K))
    aoi = rng.integers(0, 12, size=(n, SC.D))
    aoi[:, SC.M:] = rng.integers(0, 2, size=(n, SC.N))
    return Observation(t=np.zeros(n, dtype=np.int64), x_hat=3.0 * rng.standard_normal((n, SC.K)),
                       P=G @ np.swapaxes(G, 1, 2) + np.eye(SC.K),
                       u_prev=rng.standard_normal((n, SC.N)),
                       csi=np.asarray(SC.gains)[rng.integers(0, SC.H, size=(n, SC.D, SC.L))],
                       aoi=aoi)


def actor(control, seed=0):
    torch.manual_seed(seed)
    sol = modified_lqr(SC.A, SC.B, SC.Q, SC.R, SC.beta, load_loss_rates(SC)["sa_aoi"])
    gain = SubsetGain(SC.A, SC.B, SC.R, sol.S, SC.beta)
    radio = (10.0 ** ((SC.p_max_dbm - SC.noise_dbm) / 10.0), SC.rate, SC.blocklength)
    return Actor(SC.K, SC.M, SC.N, SC.L, com=(SC.D, SC.L), control_output=control,
                 hidden=HID, use_aoi=True, radio=radio, com_prior="alt",
                 subset=(gain.G, gain.H), g_scale=np.ones((SC.N, SC.K))), gain


def test_pair_targets_known_answer():
    kap = np.array([[[0.9, 0.2], [0.7, 0.6], [0.1, 0.3]]])
    D_e = np.zeros((1, 3, 2), dtype=bool)
    D_e[0, 0, 0] = D_e[0, 2, 1] = True  # device 2 on a channel it cannot use: still scheduled
    tgt, w = pair_targets(D_e, kap)
    assert tgt.tolist() == [[[1, 0], [0, 0], [0, 0]]]
    assert w.tolist() == [[[1, 0], [1, 1], [0, 0]]]


def test_confident_labels_keep_the_expert_only_past_min_z_standard_errors():
    M, N, L = 1, 2, 2
    expert = np.zeros((3, M + N, L), dtype=bool)
    base = np.zeros_like(expert)
    expert[:, 1, 0] = True  # the expert schedules actuator 0 ...
    base[:, 2, 1] = True  # ... where the base schedules actuator 1
    data = {"expert": expert, "base": base, "mask": np.zeros((3, N), dtype=bool),
            "gain": np.array([5.0, 1.0, 0.0]), "gain_se": np.array([1.0, 1.0, 0.0])}
    D, act = confident_labels(data, 2.0)
    assert (D[0] == expert[0]).all() and (D[1] == base[1]).all()
    assert (D[2] == expert[2]).all()  # 0 ≥ 2·0: the expert kept the base (no change)
    assert act.tolist() == [[True, False], [False, True], [True, False]]


def test_follow_commands_sa_lqr_over_the_marked_actuators_and_exports(tmp_path):
    """With a trained-looking scheduling branch (random output layer) the ``follow``
    output is sa_lqr over the actuators with a_com > ½ on a usable channel, and the ONNX
    graph computes the same mask and commands (export_actor checks them)."""
    from training.export import export_actor

    net, gain = actor("follow")
    with torch.no_grad():
        net.com_branch[-1].weight.normal_(0.0, 3.0)
        net.com_branch[-1].bias.normal_(0.0, 10.0)
    o = states(300, seed=3)
    with torch.no_grad():
        a_com, a_ctrl = net(**obs_tensors(o, True))
    kap = embedding.kappa(SC, o.csi)
    marked = ((a_com.double().numpy()[:, SC.M:] > 0.5) & (kap[:, SC.M:] > 0.5)).any(axis=2)
    owed = o.aoi[:, SC.M:] > 0.5
    assert (marked != owed).any(axis=1).mean() > 0.2  # the branch departs from the turns
    u = a_ctrl.double().numpy()
    ref = gain(o.x_hat, marked)
    np.testing.assert_allclose(np.where(marked, u, 0.0), ref, rtol=1e-3,
                               atol=1e-3 * np.abs(ref).max())
    assert np.all(u[~marked] == 0.0)  # no gain residual at the start: nothing off the set
    export_actor(net, tmp_path / "f.onnx", SC, {"algo": "gca", "mapping": "gca",
                                                "knowledge": "success"})


def test_follow_from_an_alt_prior_start_is_the_turns_control():
    """At the prior (zero correction) the marked actuators are the turns: the warm start
    switched to ``follow`` commands exactly as it did."""
    turns, _ = actor("turns", seed=1)
    follow = with_control(turns, "follow")
    t = obs_tensors(states(400, seed=5), True)
    with torch.no_grad():
        a1, u1 = turns(**t)
        a2, u2 = follow(**t)
    assert torch.equal(a1, a2) and torch.equal(u1, u2)
    assert torch.equal(follow.follow_mask(a2, t["csi"]), turns.turn_mask(t["csi"], t["aoi"]))
    with pytest.raises(ValueError, match="cannot switch"):
        with_control(actor("turns")[0], "gain")


def fitted(seed, steps):
    net, gain = actor("follow", seed=2)
    o = states(64, seed=7)
    kap = embedding.kappa(SC, o.csi)
    D_e = np.zeros((64, SC.D, SC.L), dtype=bool)
    # the expert schedules actuator 0 on its best channel where it is usable but not owed
    n0 = SC.M
    out = (o.aoi[:, n0] == 0) & (kap[:, n0].max(axis=1) > 0.5)
    D_e[out, n0, kap[out, n0].argmax(axis=1)] = True
    data = {"x_hat": o.x_hat, "P": o.P, "u_prev": o.u_prev, "csi": o.csi, "aoi": o.aoi,
            "expert": D_e, "mask": D_e[:, SC.M:].any(axis=2),
            "target": np.zeros_like(kap)}
    fit(net, data, gain, SC, steps=steps, lr=2e-2, batch=64, seed=seed, loss_kind="pairs")
    return net, o, out


@pytest.mark.slow
def test_pairs_fit_lifts_an_out_of_turn_actuator_past_the_threshold():
    net, o, out = fitted(seed=0, steps=100)
    assert out.sum() > 10
    with torch.no_grad():
        lg = com_logits(net, **obs_tensors(o, True)).numpy()
    # prior logit of a waiting actuator: logit(10⁻⁸) ≈ −18.4; now above ½ where scheduled
    assert np.median(lg[out, SC.M].max(axis=1)) > 0.0


def test_pairs_fit_is_a_function_of_its_seed():
    a, b, c = (fitted(seed=s, steps=5)[0] for s in (1, 1, 2))
    for p1, p2 in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p1, p2)
    assert any(not torch.equal(p1, p3) for p1, p3 in zip(a.parameters(), c.parameters(),
                                                          strict=True))


def test_cost_targets_softmin_in_units_of_the_slots_se():
    inf = np.inf
    diff = np.array([[0.0, -2.0, 1.0, inf],  # the base, two candidates, padding
                     [0.0, inf, inf, inf],  # only the base: nothing to rank
                     [0.0, -1.0, 3.0, inf]])
    se = np.array([[0.0, 1.0, 3.0, 0.0], [0.0, 0.0, 0.0, 0.0], [0.0, 0.0, 0.0, 0.0]])
    q, w = cost_targets(diff, se, tau=0.5)
    # slot 0: s = median(1, 3) = 2, τ·s = 1 → q ∝ e^{0}, e^{2}, e^{−1}, 0
    e = np.exp([0.0, 2.0, -1.0])
    np.testing.assert_allclose(q[0], np.append(e / e.sum(), 0.0))
    assert w.tolist() == [1.0, 0.0, 0.0]  # slot 2: s = 0, no noise scale to rank on
    np.testing.assert_allclose(q.sum(axis=1), 1.0)


def test_cost_loss_and_its_gradient_by_hand():
    """Two devices, two channels; candidates: device 0 on channel 0 (the base), device 1
    on channel 1, both, neither, and a padding row. Score = the sum of the logits on the
    candidate's pairs; ∂loss/∂logit(d, l) = Σ_c (p_c − q_c)·[candidate c puts d on l]."""
    lg = torch.tensor([[[0.5, -1.0], [2.0, 0.3]]], dtype=torch.float64, requires_grad=True)
    cand = np.array([[[0, -1], [-1, 1], [0, 1], [-1, -1], [-1, -1]]])
    valid = np.array([[True, True, True, True, False]])
    q = np.array([[0.1, 0.6, 0.2, 0.1, 0.0]])
    loss = cost_loss(lg, cand, q, np.ones(1), valid)
    s = np.array([0.5, 0.3, 0.8, 0.0])
    p = np.exp(s) / np.exp(s).sum()
    assert float(loss.detach()) == pytest.approx(-(q[0, :4] * np.log(p)).sum(), rel=1e-12)
    loss.backward()
    g = p - q[0, :4]
    expect = np.array([[g[0] + g[2], 0.0], [0.0, g[1] + g[2]]])
    np.testing.assert_allclose(lg.grad.numpy()[0], expect, rtol=1e-12, atol=1e-15)
    # a slot of weight 0 adds nothing
    two = cost_loss(lg.detach().expand(2, -1, -1), np.repeat(cand, 2, 0),
                    np.repeat(q, 2, 0), np.array([1.0, 0.0]), np.repeat(valid, 2, 0))
    assert float(two) == pytest.approx(float(loss.detach()), rel=1e-12)


def test_pad_candidates_keeps_the_base_first_and_marks_the_padding():
    last = [(np.array([[0, -1, 1]]), np.zeros(1), np.zeros(1)),
            (np.array([[0, -1, 1], [1, 0, -1]]), np.array([0.0, -3.0]), np.array([0.0, 1.5]))]
    ch, diff, se = pad_candidates(last, candidate_width("toggle", 3))
    assert ch.shape == (2, 4, 3) and (ch[0, 1:] == -1).all()
    assert diff[0].tolist() == [0.0, np.inf, np.inf, np.inf]
    assert diff[1, :2].tolist() == [0.0, -3.0] and se[1, 1] == 1.5


def cost_fitted(seed, steps):
    """The ``cost`` fit on states where candidate 1 (actuator 0 on its best usable channel,
    out of its turn) is estimated 4 se better than the base (nothing) and candidate 2
    (sensor 0 on channel 0) 4 se worse."""
    net, gain = actor("follow", seed=2)
    n = 64
    o = states(n, seed=7)
    kap = embedding.kappa(SC, o.csi)
    a0 = SC.M
    cand = np.full((n, 1 + SC.D, SC.D), -1, dtype=np.int16)
    cand[:, 1, a0] = kap[:, a0].argmax(axis=1)
    cand[:, 2, 0] = 0
    diff = np.full((n, 1 + SC.D), np.inf)
    diff[:, :3] = [0.0, -4.0, 4.0]
    se = np.zeros_like(diff)
    se[:, 1:3] = 1.0
    D_e = np.zeros((n, SC.D, SC.L), dtype=bool)
    D_e[np.arange(n), a0, cand[:, 1, a0]] = True
    data = {"x_hat": o.x_hat, "P": o.P, "u_prev": o.u_prev, "csi": o.csi, "aoi": o.aoi,
            "expert": D_e, "mask": D_e[:, SC.M:].any(axis=2), "target": np.zeros_like(kap),
            "cand": cand, "cand_diff": diff, "cand_se": se}
    fit(net, data, gain, SC, steps=steps, lr=2e-2, batch=64, seed=seed, loss_kind="cost",
        tau=1.0)
    return net, o, cand


def test_cost_fit_ranks_the_cheapest_candidate_first_and_is_a_function_of_its_seed():
    net, o, cand = cost_fitted(seed=1, steps=60)
    with torch.no_grad():
        sc = candidate_scores(com_logits(net, **obs_tensors(o, True)), cand[:, :3]).numpy()
    assert (sc.argmax(axis=1) == 1).mean() > 0.9
    a, b = cost_fitted(seed=3, steps=3)[0], cost_fitted(seed=3, steps=3)[0]
    for p1, p2 in zip(a.parameters(), b.parameters(), strict=True):
        assert torch.equal(p1, p2)


def test_collect_anchored_at_the_actor_ranks_the_actors_own_matching():
    """With ``anchor="actor"`` candidate 0 of every labelled state is the actor's own
    matching there (its max-weight matching of κ ⊙ a_com), recorded as the reference of
    the expert's gains, and the expert's choice is never estimated worse than it; with
    ``"base"`` candidate 0 is alt_aoi's matching, which the random-branch actor departs
    from."""
    from sim.rollout import RolloutPolicy
    from training.algos import ActorPolicy, make_algorithm
    from training.config import TrainConfig

    net, _ = actor("follow", seed=4)
    with torch.no_grad():  # a scheduling branch that departs from the alt prior
        net.com_branch[-1].weight.normal_(0.0, 3.0)
        net.com_branch[-1].bias.normal_(0.0, 10.0)
    algo = make_algorithm(TrainConfig(algo="gca"))
    lr = load_loss_rates(SC)
    out = {}
    for anchor in ("actor", "base"):
        expert = RolloutPolicy(SC, lr, base="alt_aoi+sa_lqr", horizon=1, futures=4,
                               neighbourhood="toggle")
        out[anchor] = collect(net, algo, expert, SC, 0, np.arange(1), expert_acts=True,
                              anchor=anchor)
    for anchor, data in out.items():
        o = Observation(t=np.zeros(len(data["x_hat"]), dtype=np.int64),
                        **{k: data[k] for k in ("x_hat", "P", "u_prev", "csi", "aoi")})
        D_s, _ = ActorPolicy(net, SC, algo).act(o)
        ch_s = np.where(D_s.any(axis=2), D_s.argmax(axis=2), -1)
        ch0 = data["cand"][:, 0]
        assert (data["cand_diff"][:, 0] == 0).all()
        ch_e = np.where(data["expert"].any(axis=2), data["expert"].argmax(axis=2), -1)
        hit = (data["cand"] == ch_e[:, None]).all(axis=2)  # the choice is a candidate ...
        assert hit.any(axis=1).all()
        k = hit.argmax(axis=1)  # ... of estimated difference ≤ 0 to candidate 0
        assert (data["cand_diff"][np.arange(len(k)), k] <= 0).all()
        if anchor == "actor":
            assert (ch0 == ch_s).all() and (data["base"] == D_s).all()
            assert (k > 0).any()
        else:
            assert (ch0 != ch_s).any(axis=1).mean() > 0.2


@pytest.mark.parametrize("tau", [0.0, -1.0, float("nan")])
def test_a_temperature_not_above_zero_is_refused(tau, tmp_path, capsys):
    diff = np.array([[0.0, -1.0, 2.0]])
    se = np.array([[0.0, 0.5, 0.5]])
    with pytest.raises(ValueError, match="tau must be above 0"):
        cost_targets(diff, se, tau)
    with pytest.raises(SystemExit) as e:
        distil.main(["--model", "m.onnx", "--out", str(tmp_path / "d"), "--tau", str(tau)])
    assert e.value.code == 2 and "--tau must be above 0" in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_a_run_is_resumed_only_on_the_episodes_it_was_judged_on(tmp_path, capsys):
    out = tmp_path / "d"
    out.mkdir()
    torch.save({"judge": "val"}, out / "state.pt")  # what a run judged on val leaves
    with pytest.raises(SystemExit) as e:
        distil.main(["--model", "models/gca-L10-N10-M10.onnx", "--out", str(out),
                     "--resume"])
    assert e.value.code == 2 and "resume it with --judge val" in capsys.readouterr().err
    torch.save({}, out / "state.pt")  # a state from before --judge was judged on val
    with pytest.raises(SystemExit):
        distil.main(["--model", "models/gca-L10-N10-M10.onnx", "--out", str(out),
                     "--resume", "--judge", "fresh"])
