"""Training: partial gradient, cascade, embedding, smoke run → export → ONNX, resume, refusals."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

torch = pytest.importorskip("torch")
pytest.importorskip("onnxruntime")

from sim.calibrate import load_loss_rates  # noqa: E402
from sim.env import BatchedEnv, run_policy  # noqa: E402
from sim.onnx_policy import ModelMismatchError, OnnxPolicy  # noqa: E402
from sim.paths import scenario_path  # noqa: E402
from training import embedding  # noqa: E402
from training.algorithm import TD3  # noqa: E402
from training.config import TrainConfig, improved  # noqa: E402
from training.policies import Actor, TwinCritic  # noqa: E402
from training.train import ConfigMismatchError, Trainer, obs_tensors  # noqa: E402
from wncs.matching import is_valid  # noqa: E402
from wncs.policies import Observation, SuccessAwareAoI  # noqa: E402
from wncs.scenario import from_dict, load  # noqa: E402

SC = load(scenario_path("L5-N5-M5"))
HID = (32, 32)


def random_states(sc, n, seed=0):
    rng = np.random.default_rng(seed)
    G = rng.standard_normal((n, sc.K, sc.K))
    return Observation(
        t=np.zeros(n, dtype=np.int64),
        x_hat=3.0 * rng.standard_normal((n, sc.K)),
        P=G @ np.swapaxes(G, 1, 2) + np.eye(sc.K),
        u_prev=rng.standard_normal((n, sc.N)),
        csi=np.asarray(sc.gains)[rng.integers(0, sc.H, size=(n, sc.D, sc.L))],
        aoi=rng.integers(0, 12, size=(n, sc.D)),
    )


def batch_of(sc, n, seed=0):
    o = random_states(sc, n, seed)
    kap = embedding.kappa(sc, o.csi)
    s = {"x_hat": o.x_hat, "P": o.P, "u_prev": o.u_prev, "csi": o.csi, "aoi": o.aoi, "kap": kap}
    b = {k: torch.as_tensor(v, dtype=torch.float32) for k, v in s.items()}
    return b


def make_td3(partial=True, cascade=True):
    cfg = TrainConfig(hidden=HID, partial_gradient=partial, cascade=cascade, aoi=True)
    actor = Actor(SC.K, SC.M, SC.N, SC.L, com=(SC.D, SC.L), control_output="linear",
                  cascade=cascade, hidden=HID, use_aoi=True)
    critic = TwinCritic(SC.K, SC.M, SC.N, SC.L, n_com=SC.D * SC.L, hidden=HID, use_aoi=True)
    return TD3(actor, critic, cfg, SC, mapping="gca")


class Recording(torch.nn.Module):
    """Wraps an actor and keeps its last a_ctrl with its gradient."""

    def __init__(self, actor):
        super().__init__()
        self.inner = actor
        self.use_aoi, self.n_com, self.n_ctrl = actor.use_aoi, actor.n_com, actor.n_ctrl

    def forward(self, *a, **k):
        a_com, a_ctrl = self.inner(*a, **k)
        a_ctrl.retain_grad()
        self.a_com, self.a_ctrl = a_com, a_ctrl
        return a_com, a_ctrl


@pytest.mark.parametrize("partial", [True, False])
def test_partial_gradient_masks_unscheduled_actuators(partial):
    td3 = make_td3(partial=partial)
    rec = Recording(td3.actor)
    td3.actor = rec
    batch = batch_of(SC, 64)
    td3.actor_loss(batch, bc_weight=0.0).backward()
    mask = td3.actuator_mask(rec.a_com, batch).numpy() > 0.5
    g = rec.a_ctrl.grad.numpy()
    assert (~mask).any() and mask.any()
    if partial:
        assert np.all(g[~mask] == 0.0)  # exactly zero, not small
        assert np.abs(g[mask]).max() > 0
    else:
        assert np.abs(g[~mask]).max() > 0


@pytest.mark.parametrize("cascade", [True, False])
def test_cascade_carries_the_control_loss_into_the_scheduling_branch(cascade):
    actor = Actor(SC.K, SC.M, SC.N, SC.L, com=(SC.D, SC.L), control_output="linear",
                  cascade=cascade, hidden=HID, use_aoi=True)
    s = obs_tensors(random_states(SC, 16), True)
    _, a_ctrl = actor(**s)
    (a_ctrl**2).sum().backward()
    g = [p.grad for p in actor.com_branch.parameters()]
    total = sum(float(x.abs().sum()) for x in g if x is not None)
    assert (total > 0) == cascade


def test_sa_aoi_target_reproduces_the_heuristic_matching():
    o = random_states(SC, 200, seed=3)
    a = embedding.sa_aoi_target(o.aoi)[:, :, None] * np.ones((1, 1, SC.L))
    D = embedding.gca_assign(a, embedding.kappa(SC, o.csi))
    Dh = SuccessAwareAoI(SC).schedule(o)
    # the same optimum (ties may be broken differently after rescaling)
    w = (o.aoi[:, :, None] + 1.0) * embedding.kappa(SC, o.csi)
    np.testing.assert_allclose((w * D).sum(axis=(1, 2)), (w * Dh).sum(axis=(1, 2)), rtol=1e-9)


def test_baseline_mappings_known_answers():
    from wncs import mappings

    w = np.array([[[0.9, 0.2], [0.8, 0.6], [0.1, 0.4]]])
    np.testing.assert_array_equal(mappings.threshold_mapping(w)[0],
                                  [[True, False], [False, True], [False, False]])
    # channel 0 → device ⌊0.5·4⌋−1 = 1, channel 1 → ⌊0.55·4⌋−1 = 1 taken → idle
    np.testing.assert_array_equal(mappings.rounded_mapping(np.array([[0.5, 0.55]]), 3)[0],
                                  [[False, False], [True, False], [False, False]])
    p = np.array([[0.1, 0.9, 0.5]])
    csi = np.array([[[1e-3, 1e-5], [1e-2, 1e-1], [1e-4, 1e-6]]])
    np.testing.assert_array_equal(mappings.priority_allocation(p, csi)[0],
                                  [[False, False], [False, True], [True, False]])


def smoke_config(**kw):
    base = improved(episodes=4, n_envs=2, horizon=50, hidden=HID, bc_episodes=2,
                    bc_pretrain_steps=20, critic_pretrain_steps=10, learning_starts=60,
                    batch_size=32, updates_per_step=1.0, eval_every=2, val_episodes=3,
                    eval_episodes=4, checkpoint_every=2)
    return replace(base, **kw)


@pytest.fixture(scope="module")
def smoke_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("smoke")
    tr = Trainer(smoke_config(), out, progress=False)
    report = tr.run()
    return out, tr, report


def test_smoke_training_exports_an_onnx_policy_that_matches_torch(smoke_run):
    import onnxruntime as ort

    out, tr, report = smoke_run
    for f in ("actor.onnx", "curve.csv", "curve.png", "checkpoint.pt", "eval.json"):
        assert (out / f).exists(), f
    assert np.isfinite(report["J"]) and report["updates"] > 0
    sess = ort.InferenceSession(str(out / "actor.onnx"), providers=["CPUExecutionProvider"])
    meta = sess.get_modelmeta().custom_metadata_map
    assert meta["scenario_hash"] == SC.content_hash() and meta["knowledge"] == "success"
    assert {i.name for i in sess.get_inputs()} == {"x_hat", "P", "u_prev", "csi", "aoi"}
    o = random_states(SC, 1000, seed=5)
    feeds = {k: np.asarray(getattr(o, k), dtype=np.float32)
             for k in ("x_hat", "P", "u_prev", "csi", "aoi")}
    a_com, a_ctrl = sess.run(["a_com", "a_ctrl"], feeds)
    with torch.no_grad():
        t_com, t_ctrl = tr.actor(**{k: torch.from_numpy(v) for k, v in feeds.items()})
    assert np.abs(a_com - t_com.numpy()).max() <= 1e-5
    assert np.abs(a_ctrl - t_ctrl.numpy()).max() <= 1e-5
    assert a_com.shape == (1000, SC.D, SC.L) and a_ctrl.shape == (1000, SC.N)


def test_onnx_policy_acts_within_the_constraints(smoke_run):
    out, _, _ = smoke_run
    pol = OnnxPolicy(out / "actor.onnx", SC)
    o = random_states(SC, 300, seed=9)
    D, u = pol.act(o)
    assert D.shape == (300, SC.D, SC.L) and all(is_valid(d) for d in D)
    assert np.all(u[~D[:, SC.M:].any(axis=2)] == 0.0) and np.all(np.isfinite(u))
    res = run_policy(BatchedEnv(SC, 3), pol, seed=0, slots=20)
    assert np.all(np.isfinite(res["cost"]))


def test_resume_continues_from_the_checkpoint_step(smoke_run, tmp_path):
    out, tr, _ = smoke_run
    ck = torch.load(out / "checkpoint.pt", weights_only=False)
    assert ck["round"] == 2
    tr2 = Trainer(smoke_config(episodes=6), out, progress=False)
    tr2.restore(out / "checkpoint.pt")
    assert tr2.round == 2 and tr2.td3.n_updates == ck["td3"]["n_updates"]
    costs, _, losses = tr2.play_round()
    assert tr2.td3.n_updates > ck["td3"]["n_updates"] and losses
    tr3 = Trainer(smoke_config(episodes=6, eval_episodes=2), tmp_path, progress=False)
    (tmp_path / "checkpoint.pt").write_bytes((out / "checkpoint.pt").read_bytes())
    rep = tr3.run(resume=True)
    assert [r["episode"] for r in tr3.rows] == [2, 4, 6]
    assert rep["episodes_trained"] == 6  # whole rounds of n_envs plants


def _other_scenario_same_sizes():
    d = json.loads(scenario_path("L5-N5-M5").read_text())
    d["A"][0][0] += 1e-3
    return from_dict(d)


def test_a_run_directory_in_use_is_refused(tmp_path):
    import fcntl

    from training.train import RunInUseError

    with open(tmp_path / "run.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(RunInUseError, match="in use by another training run"):
            Trainer(smoke_config(), tmp_path, progress=False).run()


def test_a_mismatched_scenario_is_refused(smoke_run):
    out, tr, _ = smoke_run
    with pytest.raises(ModelMismatchError, match="hash") as e:
        OnnxPolicy(out / "actor.onnx", _other_scenario_same_sizes())
    assert "\n" not in str(e.value)
    with pytest.raises(ModelMismatchError, match="M = 5.*M = 6") as e:
        OnnxPolicy(out / "actor.onnx", load(scenario_path("L4-N5-M6")))
    assert "\n" not in str(e.value)
    other = Trainer(smoke_config(scenario="L4-N5-M6"), out / "other", progress=False)
    with pytest.raises(ConfigMismatchError):
        other.restore(out / "checkpoint.pt")


def test_onnx_policy_imports_no_torch():
    code = "import sys, sim.onnx_policy; sys.exit('torch' in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


def test_loss_rates_present_for_the_default_scenario():
    assert load_loss_rates(SC) is not None


@pytest.mark.slow
@pytest.mark.parametrize("algo,kw", [
    ("td3_ctrl", {"scheduler": "aoi_greedy", "control_output": "linear", "cascade": False}),
    ("td3_prio", {"controller": "lqr"}),
    ("td3_prio", {"controller": "td3"}),
    ("single_td3", {"mapping": "round"}),
    ("single_td3", {"mapping": "thresh"}),
    ("single_td3", {"mapping": "prio"}),
])
def test_baselines_train_and_export(algo, kw, tmp_path):
    cfg = smoke_config(algo=algo, bc_episodes=0, bc_pretrain_steps=0, critic_pretrain_steps=0,
                       bc_weight=0.0, eval_every=0, **kw)
    rep = Trainer(cfg, tmp_path, progress=False).run()
    assert rep["updates"] > 0 and (tmp_path / "actor.onnx").exists()
    pol = OnnxPolicy(tmp_path / "actor.onnx", SC)
    D, u = pol.act(random_states(SC, 50))
    assert all(is_valid(d) for d in D)


def test_export_with_voi_and_kappa_features_matches_torch(tmp_path):
    import onnxruntime as ort

    from training.export import export_actor
    from wncs.lqr import dlqr

    _, S = dlqr(SC.A, SC.B, SC.Q, SC.R, SC.beta)
    radio = (10.0 ** ((SC.p_max_dbm - SC.noise_dbm) / 10.0), SC.rate, SC.blocklength)
    voi = {"C": SC.C, "S": S, "V": SC.V, "B": SC.B, "A": SC.A, "R": SC.R}
    actor = Actor(SC.K, SC.M, SC.N, SC.L, com=(SC.D, SC.L), control_output="gain",
                  hidden=HID, use_aoi=True, radio=radio, voi=voi, F=np.ones((SC.N, SC.K)))
    torch.nn.init.normal_(actor.ctrl_branch[-1].weight, std=0.1)
    path = export_actor(actor, tmp_path / "a.onnx", SC, {"algo": "gca", "mapping": "gca",
                                                         "knowledge": "success"})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    o = random_states(SC, 1000, seed=11)
    feeds = {k: np.asarray(getattr(o, k), dtype=np.float32)
             for k in ("x_hat", "P", "u_prev", "csi", "aoi")}
    a_com, a_ctrl = sess.run(["a_com", "a_ctrl"], feeds)
    with torch.no_grad():
        t_com, t_ctrl = actor(**{k: torch.from_numpy(v) for k, v in feeds.items()})
    assert np.abs(a_com - t_com.numpy()).max() <= 1e-5
    assert np.abs(a_ctrl - t_ctrl.numpy()).max() <= 1e-5


def test_divergence_stops_and_keeps_the_last_good_checkpoint(smoke_run, tmp_path, capsys):
    from training.algorithm import DivergedError

    out, _, _ = smoke_run
    (tmp_path / "checkpoint.pt").write_bytes((out / "checkpoint.pt").read_bytes())
    tr = Trainer(smoke_config(episodes=8), tmp_path, progress=False)

    def nan_loss(batch):
        return torch.tensor(float("nan")), torch.zeros(1)

    tr.td3.critic_loss = nan_loss
    with pytest.raises(DivergedError):
        tr.run(resume=True)
    assert "diverged" in capsys.readouterr().err
    assert torch.load(tmp_path / "checkpoint.pt", weights_only=False)["round"] == 2


@pytest.mark.parametrize("prior", ["voi", "aoi"])
def test_com_prior_starts_at_the_teachers_matching_and_exports(prior, tmp_path):
    import onnxruntime as ort

    from training.export import export_actor
    from wncs.lqr import dlqr
    from wncs.policies import ValueOfInformation

    _, S = dlqr(SC.A, SC.B, SC.Q, SC.R, SC.beta)
    voi = {"C": SC.C, "S": S, "V": SC.V, "B": SC.B, "A": SC.A, "R": SC.R}
    actor = Actor(SC.K, SC.M, SC.N, SC.L, com=(SC.D, SC.L), control_output="gain",
                  hidden=HID, use_aoi=True, voi=voi, com_prior=prior)
    o = random_states(SC, 400, seed=3)
    o.x_hat *= 0.3  # keep the value spread within the prior's [1e-6, 1] clip
    with torch.no_grad():
        a_com, _ = actor(**obs_tensors(o, True))
    D = embedding.gca_assign(a_com.double().numpy(), embedding.kappa(SC, o.csi))
    kap = embedding.kappa(SC, o.csi)
    if prior == "voi":
        teacher = ValueOfInformation(SC, S)
        w = (teacher.values(o) + 1e-3)[:, :, None] * kap
    else:
        teacher = SuccessAwareAoI(SC)
        w = (o.aoi + 1.0)[:, :, None] * kap
    T = teacher.schedule(o)
    # the teacher's matching weight is reached (equal-weight matchings differ only in ties)
    np.testing.assert_allclose((w * D).sum(axis=(1, 2)), (w * T).sum(axis=(1, 2)), rtol=1e-5)
    assert np.mean([np.array_equal(a, b) for a, b in zip(D, T, strict=True)]) > 0.2
    path = export_actor(actor, tmp_path / "a.onnx", SC, {"algo": "gca", "mapping": "gca",
                                                         "knowledge": "success"})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {k: np.asarray(getattr(o, k), dtype=np.float32)
             for k in ("x_hat", "P", "u_prev", "csi", "aoi")}
    np.testing.assert_allclose(sess.run(["a_com"], feeds)[0], a_com.numpy(), rtol=1e-5,
                               atol=1e-6)
    with pytest.raises(ValueError, match="needs the voi feature"):
        Actor(SC.K, SC.M, SC.N, SC.L, com=(SC.D, SC.L), hidden=HID, com_prior="voi")


def test_alt_prior_and_turns_control_start_at_alt_aoi_and_export(tmp_path):
    """The untrained actor with the alt_aoi prior reproduces alt_aoi's matching, and its
    'turns' control equals sa_lqr over the matched actuators whenever they are the
    predicted ones (owed a command, usable channel); ONNX agrees with torch."""
    import onnxruntime as ort

    from training.export import export_actor
    from wncs.lqr import SubsetGain, modified_lqr
    from wncs.policies import AlternatingAoI

    lr = load_loss_rates(SC)
    sol = modified_lqr(SC.A, SC.B, SC.Q, SC.R, SC.beta, lr["sa_aoi"])
    gain = SubsetGain(SC.A, SC.B, SC.R, sol.S, SC.beta)
    radio = (10.0 ** ((SC.p_max_dbm - SC.noise_dbm) / 10.0), SC.rate, SC.blocklength)
    actor = Actor(SC.K, SC.M, SC.N, SC.L, com=(SC.D, SC.L), control_output="turns",
                  hidden=HID, use_aoi=True, radio=radio, com_prior="alt",
                  subset=(gain.G, gain.H), g_scale=np.ones((SC.N, SC.K)))
    o = random_states(SC, 400, seed=4)
    o.aoi[:, SC.M:] = np.random.default_rng(1).integers(0, 2, size=(400, SC.N))
    with torch.no_grad():
        a_com, a_ctrl = actor(**obs_tensors(o, True))
    kap = embedding.kappa(SC, o.csi)
    D = embedding.gca_assign(a_com.double().numpy(), kap)
    alt = AlternatingAoI(SC)
    T = alt.schedule(o)
    w = alt.device_weights(o.aoi)[:, :, None] * kap
    np.testing.assert_allclose((w * D).sum(axis=(1, 2)), (w * T).sum(axis=(1, 2)), rtol=1e-5)
    sched = D[:, SC.M:].any(axis=2)
    pred = alt.predicted_actuators(o.aoi, kap)
    same = (sched == pred).all(axis=1)
    assert same.mean() > 0.5
    u_ref = gain(o.x_hat, sched)
    np.testing.assert_allclose(np.where(sched, a_ctrl.double().numpy(), 0.0)[same],
                               u_ref[same], rtol=1e-3, atol=1e-3 * np.abs(u_ref).max())
    path = export_actor(actor, tmp_path / "a.onnx", SC, {"algo": "gca", "mapping": "gca",
                                                         "knowledge": "success"})
    sess = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    feeds = {k: np.asarray(getattr(o, k), dtype=np.float32)
             for k in ("x_hat", "P", "u_prev", "csi", "aoi")}
    a_com_o, a_ctrl_o = sess.run(["a_com", "a_ctrl"], feeds)
    np.testing.assert_allclose(a_com_o, a_com.numpy(), rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(a_ctrl_o, a_ctrl.numpy(), rtol=1e-4,
                               atol=1e-4 * np.abs(a_ctrl.numpy()).max())


@pytest.mark.slow
def test_auto_teacher_is_the_better_heuristic_on_held_out_train_episodes(tmp_path):
    from training.train import TEACHERS, choose_teacher

    lr = load_loss_rates(SC)
    t, J = choose_teacher(SC, lr, seed=0, episodes=8)
    assert set(J) == {"sa_aoi", "voi"} and J[t] == min(J.values())
    assert choose_teacher(SC, lr, seed=0, episodes=8) == (t, J)
    t3, J3 = choose_teacher(SC, lr, seed=0, episodes=8, teachers=TEACHERS)
    assert set(J3) == set(TEACHERS) and J3[t3] == min(J3.values())
    assert {k: J3[k] for k in J} == J  # the same held-out episodes for every candidate
    # judged by the warm start: alt_aoi's is the heuristic itself, the others' are blind
    from wncs.lqr import modified_lqr

    F = modified_lqr(SC.A, SC.B, SC.Q, SC.R, SC.beta, lr["sa_aoi"]).F
    tw, Jw = choose_teacher(SC, lr, seed=0, episodes=8, teachers=TEACHERS, F_blind=F)
    assert Jw["alt_aoi"] == J3["alt_aoi"] and Jw[tw] == min(Jw.values())
    assert Jw["sa_aoi"] != J3["sa_aoi"] and Jw["voi"] != J3["voi"]
    tr = Trainer(smoke_config(teacher="auto", com_prior=True, voi_feature=True, episodes=4,
                              bc_early_stop=10, eval_every=0), tmp_path, progress=False)
    assert tr.teacher in ("sa_aoi", "voi") and tr.actor.com_prior == \
        {"voi": "voi", "sa_aoi": "aoi"}[tr.teacher]
    tr.run()
    log = (tmp_path / "train.log").read_text()
    # validated before cloning and after each 10 of the 20 steps; the best one is kept
    assert "behaviour cloning step 10:" in log and "behaviour cloning step 20:" in log
    assert "behaviour cloning keeps step" in log


# ---------------------------------------------------------------------- the config and its CLI
def test_command_line_is_generated_from_the_config_with_its_docstrings():
    from dataclasses import fields

    from training.config import field_docs
    from training.train import build_parser, config_from_args, parse_args

    docs = field_docs()
    names = [f.name for f in fields(TrainConfig)]
    assert set(docs) == set(names) and all(docs.values())  # every field documented
    options = {a.dest: a for a in build_parser()._actions}
    for name in names:
        a = options[name]
        assert a.option_strings[0] == "--" + name.replace("_", "-")
        assert a.help.startswith(docs[name].replace("%", "%%")) and a.default is None
    argv = ["--out", "x", "--hidden", "32", "16", "--teachers", "voi", "alt_aoi",
            "--no-cascade", "--bc-log", "--no-layernorm", "--actor-lr", "1e-4", "--n-envs", "3"]
    cfg = config_from_args(parse_args(argv))
    assert cfg.hidden == (32, 16) and cfg.teachers == ("voi", "alt_aoi")
    assert (cfg.cascade, cfg.bc_log, cfg.layernorm) == (False, True, False)
    assert cfg.actor_lr == 1e-4 and cfg.n_envs == 3
    with pytest.raises(SystemExit):
        parse_args(["--out", "x", "--teacher", "oracle"])


def test_a_bare_command_trains_the_shipped_actors_recipe():
    from sim.paths import MODELS
    from training.config import TEACHERS
    from training.train import config_from_args, parse_args

    cfg = config_from_args(parse_args(["--scenario", "mine.json", "--out", "x"]))
    assert cfg == TrainConfig(scenario="mine.json")
    assert (cfg.voi_feature, cfg.bc_log, cfg.com_prior, cfg.bc_pretrain_steps,
            cfg.bc_early_stop, cfg.teacher, cfg.teachers) == (True, True, True, 12000, 2000,
                                                              "auto", TEACHERS)
    import onnx

    by_command = 0
    for path in sorted(MODELS.glob("gca-*.onnx")):
        meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
        stored = json.loads(meta["config"])
        if stored.get("teachers") != list(TEACHERS):
            continue  # an actor of an earlier recipe (its config says which)
        by_command += 1
        same = ("scenario", "episodes", "threads")
        assert {k: v for k, v in stored.items() if k not in same} == \
            {k: v for k, v in cfg.to_dict().items() if k not in same}, path.name
    assert by_command >= 5


def test_presets_name_the_recipes_and_the_baselines_keep_theirs():
    from training.config import TrainConfig as C
    from training.config import paper_faithful, shipped
    from training.train import config_from_args, parse_args

    def cli(*argv):
        return config_from_args(parse_args([*argv, "--out", "x"]))

    assert cli("--preset", "shipped") == shipped() == C()
    paper = cli("--preset", "paper")
    assert paper == paper_faithful()
    assert (paper.aoi, paper.control_output, paper.bc_episodes, paper.actor_lr, paper.n_envs,
            paper.batch_size, paper.exploration_noise) == (False, "linear", 0, 1e-3, 16, 64,
                                                           0.1**0.5)
    vanilla = cli("--preset", "paper", "--algo", "td3_ctrl")
    assert (vanilla.layernorm, vanilla.cascade) == (False, False)
    assert cli("--preset", "paper", "--algo", "td3_ctrl", "--layernorm").layernorm is True
    imp = cli("--preset", "improved")
    assert imp == improved() and (imp.teacher, imp.bc_pretrain_steps, imp.com_prior,
                                  imp.voi_feature) == ("sa_aoi", 8000, False, False)
    for preset in ("shipped", "improved"):  # the DRL baselines have no warm start
        b = cli("--preset", preset, "--algo", "td3_prio")
        assert b == improved(algo="td3_prio")
        assert (b.bc_episodes, b.bc_pretrain_steps, b.critic_pretrain_steps, b.bc_weight) == \
            (0, 0, 0, 0.0)


def test_a_stored_config_reads_a_field_it_predates_as_it_ran():
    stored = improved(teacher="voi", voi_feature=True, bc_log=True).to_dict()
    for k in ("com_prior", "teachers", "bc_early_stop"):  # fields added after such runs
        del stored[k]
    cfg = TrainConfig.from_dict(stored)
    assert (cfg.com_prior, cfg.teachers, cfg.bc_early_stop) == (False, ("sa_aoi", "voi"), 0)
    assert cfg.teacher == "voi" and cfg.hidden == (300, 200, 100)


@pytest.mark.parametrize("algo,kw,name,mapping,shape", [
    ("gca", {}, "gca", "gca", (SC.D, SC.L)),
    ("td3_ctrl", {"scheduler": "round_robin"}, "round_robin+td3_ctrl", "fixed:round_robin",
     None),
    ("td3_prio", {"controller": "lqr"}, "td3_prio+lqr", "prio", (SC.D,)),
    ("td3_prio", {"controller": "td3"}, "td3_prio+td3_ctrl", "prio", (SC.D,)),
    ("single_td3", {"mapping": "round"}, "single_td3_round", "round", (SC.L,)),
    ("single_td3", {"mapping": "thresh"}, "single_td3_thresh", "thresh", (SC.D, SC.L)),
    ("single_td3", {"mapping": "prio"}, "single_td3_prio", "prio", (SC.D,)),
])
def test_each_algorithm_names_its_policy_mapping_and_scheduling_head(algo, kw, name, mapping,
                                                                       shape):
    from training.algos import make_algorithm

    a = make_algorithm(TrainConfig(algo=algo, **kw))
    assert a.name == algo and a.policy_name() == name and a.mapping_meta() == mapping
    assert a.com_shape(SC) == shape and a.shared_trunk == (algo == "single_td3")
    assert a.clones_teacher == (algo == "gca")
    assert (a.scheduler(SC) is not None) == (algo == "td3_ctrl")


def test_the_builder_gives_each_algorithm_its_base_gain_and_control_output():
    from training.algos import make_algorithm
    from training.builder import base_gains, gain_bound
    from wncs.lqr import dlqr, modified_lqr

    lr = load_loss_rates(SC)
    A, B, Q, R, beta = SC.A, SC.B, SC.Q, SC.R, SC.beta

    def gains(**kw):
        algo = make_algorithm(TrainConfig(**{"control_output": "gain", "com_prior": True, **kw}))
        return algo, base_gains(SC, algo, lr)

    algo, g = gains()
    sa = modified_lqr(A, B, Q, R, beta, lr["sa_aoi"])
    np.testing.assert_allclose(g.F, sa.F)
    np.testing.assert_allclose(g.S, sa.S)
    np.testing.assert_allclose(g.g_scale, gain_bound(g.subset_gain, sa.F))
    assert algo.control_output("voi") == "gain" and algo.control_output("alt_aoi") == "turns"
    assert algo.com_prior("voi") == "voi" and algo.com_prior("sa_aoi") == "aoi"
    _, g = gains(algo="td3_ctrl", scheduler="round_robin")
    np.testing.assert_allclose(g.F, modified_lqr(A, B, Q, R, beta, lr["round_robin"]).F)
    algo, g = gains(algo="td3_prio", controller="lqr")
    np.testing.assert_allclose(g.F, dlqr(A, B, Q, R, beta)[0])
    np.testing.assert_allclose(g.S, sa.S)  # the cloning target stays sa_lqr's
    assert algo.control_output("voi") == "fixed" and algo.com_prior("voi") is None
    _, g = gains(algo="td3_prio", controller="modified_lqr")
    np.testing.assert_allclose(g.F, modified_lqr(A, B, Q, R, beta, lr["aoi_greedy"]).F)
    # the bound covers every subset's gain: 1.5 × the largest deviation, plus 5 % of max |F|
    G, H = g.subset_gain.G, g.subset_gain.H
    for m in ([True] * SC.N, [True, False] * (SC.N // 2) + [True] * (SC.N % 2)):
        m = np.array(m)
        Fm = np.linalg.solve(G[np.ix_(m, m)], H[m])
        assert np.all(np.abs(Fm - g.F[m]) * 1.5 <= g.g_scale[m] + 1e-12)


def test_distil_targets_push_only_where_the_expert_disagrees():
    from training.distil import PUSH, expert_targets

    M, L = 2, 2
    a = np.full((1, 4, L), 0.3)
    D_s = np.zeros((1, 4, L), dtype=bool)
    D_e = np.zeros((1, 4, L), dtype=bool)
    D_s[0, 0, 0] = D_e[0, 0, 1] = True  # device 0 in both (another channel: agreed)
    D_s[0, 1, 1] = True  # sensor 1: the actor's, not the expert's
    D_e[0, 3, 0] = True  # actuator 1: the expert's, not the actor's
    tgt, mask = expert_targets(a, D_s, D_e, M)
    np.testing.assert_allclose(tgt[0, 0], a[0, 0])
    np.testing.assert_allclose(tgt[0, 1], a[0, 1] / PUSH)
    np.testing.assert_allclose(tgt[0, 2], a[0, 2])
    np.testing.assert_allclose(tgt[0, 3], np.minimum(a[0, 3] * PUSH, 1.0))
    assert mask.tolist() == [[False, True]]
