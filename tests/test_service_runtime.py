"""The gca runtime against the SPEC §3 ONNX interface, and its fallback."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient
from prometheus_client import generate_latest
from service_helpers import ROOT, csi_rows, deployable, make_app, outcome, tiny_actor

from service.controller import Plants, step_batch
from service.errors import BadInputError, SlotConflictError
from service.metrics import Metrics
from service.runtime import (
    FALLBACK_POLICY,
    SAFE_POLICY,
    Calibrator,
    GCAPolicy,
    ModelStore,
    ModelUnavailableError,
    OnnxActor,
    fallback_name,
    read_calibration,
    read_loss_rates,
)
from service.schemas import PlantConfig, StepRequest
from wncs.calibration import FALLBACKS, deliveries, loss_rates
from wncs.mappings import success_weights
from wncs.matching import assign, split
from wncs.policies import LOSS_AWARE_SCHEDULERS, PolicyError, make_policy
from wncs.scenario import load

SC = load(ROOT / "scenarios/L5-N5-M5.json")
D, L, M, N, K = SC.D, SC.L, SC.M, SC.N, SC.K
# the scenario's fallback as the stored evaluation chose it (voi+sa_lqr at L5-N5-M5)
FALLBACK = fallback_name(read_calibration(ROOT / "models/loss_rates.json", SC))


def _sigmoid(z):
    return 1.0 / (1.0 + np.exp(-z.astype(np.float64)))


def _kappa(kind, csi):
    csi = np.asarray(csi)
    return {"success": lambda: success_weights(SC, csi[None])[0], "gain": lambda: csi,
            "log-gain": lambda: np.log10(csi) + 11.0, "none": lambda: np.ones_like(csi)}[kind]()


@pytest.mark.parametrize("kind", ["success", "gain", "log-gain", "none"])
def test_gca_reply_is_matching_of_weighted_actor_output(tmp_path, kind):
    logit, F = tiny_actor(tmp_path / "gca-L5-N5-M5.onnx", SC, knowledge=kind, seed=1)
    with TestClient(make_app(model={"dir": tmp_path})) as c:
        info = c.get("/v1/model").json()
        assert info["loaded"] and info["knowledge"] == kind and not info["fallback"]
        rng = np.random.default_rng(2)
        rep = None
        for s in range(4):
            csi = csi_rows(rng, D, L, -9, -3)
            meas, acks = outcome(rep) if rep else ([], [])
            rep = c.post("/step", json={"slot": s, "csi": csi, "measurements": meas,
                                        "acks": acks}).json()
            x_hat = np.asarray(c.get("/v1/plants/default/state").json()["x_hat"])
            # a_com ⊙ κ(G) in float64, MBGM, pairs ≤ 1e-6 dropped
            a_com = _sigmoid(logit.astype(np.float32)).astype(np.float32).astype(np.float64)
            Dm = assign(a_com * _kappa(kind, csi))
            sens, acts = split(Dm, M)
            assert rep["policy"] == "gca" and rep["fallback"] is False
            assert rep["sensor_channels"] == sens and rep["actuator_channels"] == acts
            u = (x_hat.astype(np.float32) @ F).astype(np.float64)
            cmds = {cm["actuator"]: cm["u"] for cm in rep["commands"]}
            assert set(cmds) == {n for n, ch in enumerate(acts) if ch is not None}
            for n, val in cmds.items():
                assert val == pytest.approx(u[n], rel=1e-5, abs=1e-6)


def test_gca_with_aoi_input(tmp_path):
    tiny_actor(tmp_path / "gca-L5-N5-M5.onnx", SC, aoi=True)
    with TestClient(make_app(model={"dir": tmp_path})) as c:
        assert "aoi" in c.get("/v1/model").json()["inputs"]
        r = c.post("/step", json={"slot": 0, "csi": csi_rows(np.random.default_rng(3), D, L)})
        assert r.json()["fallback"] is False


@pytest.mark.parametrize("case,reason", [
    ("missing", "missing"),
    ("corrupt", "corrupt"),
    ("hash", "mismatched"),
    ("no-hash", "mismatched"),
    ("shape", "mismatched"),
    ("knowledge", "mismatched"),
    ("mapping", "mismatched"),
])
def test_fallback_on_unusable_model(tmp_path, case, reason):
    path = tmp_path / "gca-L5-N5-M5.onnx"
    if case == "corrupt":
        path.write_bytes(b"\x08\x07this is not an onnx file")
    elif case == "hash":
        tiny_actor(path, SC, scenario_hash="0" * 64)
    elif case == "no-hash":
        tiny_actor(path, SC, scenario_hash="")
    elif case == "shape":
        tiny_actor(path, SC, bad_shape=True)
    elif case == "knowledge":
        tiny_actor(path, SC, knowledge="raw")
    elif case == "mapping":
        tiny_actor(path, SC, mapping="prio")
    with TestClient(make_app(model={"dir": tmp_path})) as c:
        info = c.get("/v1/model").json()
        assert info["loaded"] is False and info["fallback"] is True and info["reason"]
        r = c.post("/step", json={"slot": 0, "csi": csi_rows(np.random.default_rng(4), D, L)})
        assert r.status_code == 200
        rep = r.json()
        assert rep["policy"] == FALLBACK and rep["fallback"] is True
        assert f'wncs_fallbacks_total{{reason="{reason}"}} 1.0' in c.get("/metrics").text
        assert c.get("/v1/plants/default/state").json()["fallback"] is True


def test_fallback_when_model_raises_at_run_time(tmp_path):
    tiny_actor(tmp_path / "gca-L5-N5-M5.onnx", SC)
    with TestClient(make_app(model={"dir": tmp_path})) as c:
        rng = np.random.default_rng(5)
        assert c.post("/step", json={"slot": 0, "csi": csi_rows(rng, D, L)}).json()[
            "fallback"] is False
        ctl = c.app.state.svc.plants.get("default")

        def broken(*args, **kwargs):
            raise RuntimeError("onnxruntime: kernel failed")

        ctl.policy.actor.session.run = broken
        ctl.policy.actor.session.run_with_iobinding = broken
        rep = c.post("/step", json={"slot": 1, "csi": csi_rows(rng, D, L)}).json()
        assert rep["fallback"] is True and rep["policy"] == FALLBACK
        # packets of the fallback's schedule are accepted in the next slot
        meas, acks = outcome(rep)
        r = c.post("/step", json={"slot": 2, "csi": csi_rows(rng, D, L),
                                  "measurements": meas, "acks": acks})
        assert r.status_code == 200, r.text
        text = c.get("/metrics").text
        assert 'wncs_fallbacks_total{reason="failing"} 2.0' in text
        assert 'wncs_step_errors_total{plant="default",stage="policy"} 2.0' in text


def test_actor_rejects_missing_file(tmp_path):
    with pytest.raises(ModelUnavailableError) as e:
        OnnxActor(tmp_path / "none.onnx", SC)
    assert e.value.reason == "missing"


def test_loss_rates_need_matching_hash(tmp_path):
    rates = read_loss_rates(ROOT / "models/loss_rates.json", SC)
    assert set(rates) >= {"aoi_greedy", "sa_aoi"} and len(rates["sa_aoi"]) == N
    other = load(ROOT / "scenarios/L4-N5-M6.json")
    p = tmp_path / "lr.json"
    p.write_text('{"L4-N5-M6": {"scenario_hash": "x", "rates": {"aoi_greedy": [0, 0, 0, 0, 0]}}}')
    assert read_loss_rates(p, other) is None
    assert read_loss_rates(tmp_path / "absent.json", other) is None


def test_service_does_not_import_torch_or_sim():
    import subprocess
    import sys

    code = ("import sys, service.app, service.runtime, service.zenoh_front; "
            "bad = [m for m in sys.modules if m.split('.')[0] in ('torch', 'sim', 'training')]; "
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr


def test_actor_bound_single_plant_path_equals_batched_run(tmp_path):
    from wncs.policies import Observation

    tiny_actor(tmp_path / "a.onnx", SC, aoi=True, seed=3)
    actor = OnnxActor(tmp_path / "a.onnx", SC)
    rng = np.random.default_rng(6)
    obs = Observation(t=np.zeros(2, dtype=np.int64), x_hat=rng.normal(size=(2, K)),
                      P=np.stack([np.eye(K)] * 2), u_prev=rng.normal(size=(2, N)),
                      csi=10.0 ** rng.integers(-9, -1, (2, D, L)),
                      aoi=rng.integers(0, 5, (2, D)))
    a_com, a_ctrl = actor.run(obs)
    for b in range(2):
        one = Observation(t=obs.t[b:b + 1], x_hat=obs.x_hat[b:b + 1], P=obs.P[b:b + 1],
                          u_prev=obs.u_prev[b:b + 1], csi=obs.csi[b:b + 1],
                          aoi=obs.aoi[b:b + 1])
        c1, u1 = actor.run(one)
        np.testing.assert_array_equal(c1[0], a_com[b])
        np.testing.assert_array_equal(u1[0], a_ctrl[b])


# --------------------------------------------------------------------------- the fallback


SHIPPED = sorted(p.stem for p in (ROOT / "scenarios").glob("*.json"))


@pytest.mark.parametrize("name", SHIPPED)
def test_stored_fallback_is_the_best_model_free_row_of_table3(name):
    """The fallback beside each shipped scenario's loss rates is the schedule-aware row of
    the evaluation (docs/results/table3.json) with the lowest J."""
    sc = load(ROOT / "scenarios" / f"{name}.json")
    entry = read_calibration(ROOT / "models/loss_rates.json", sc)
    table = json.loads((ROOT / "docs/results/table3.json").read_text())[name]
    best = min(FALLBACKS, key=lambda p: table[p]["J"])
    assert fallback_name(entry) == entry["fallback"]["policy"] == best
    for p in FALLBACKS:  # the same evaluation (100 EVAL episodes, seed 0) as the table
        assert entry["fallback"]["J"][p] == pytest.approx(table[p]["J"], rel=1e-9)


def test_fallback_of_an_unmeasured_scenario_is_sa_aoi():
    assert fallback_name(None) == FALLBACK_POLICY == "sa_aoi+sa_lqr"
    assert fallback_name({"fallback": {"policy": "csi_greedy+lqr"}}) == "sa_aoi+sa_lqr"


def _stored_equal(names):
    for name in names:
        sc = load(ROOT / "scenarios" / f"{name}.json")
        stored = read_loss_rates(ROOT / "models/loss_rates.json", sc)
        for s in LOSS_AWARE_SCHEDULERS:
            # the same seed gives the stored file's numbers to the last bit
            assert loss_rates(sc, s).tolist() == stored[s], (name, s)


def test_wncs_loss_rates_reproduce_the_stored_file():
    _stored_equal(["L4-N5-M6", "L5-N5-M5"])


@pytest.mark.slow
def test_wncs_loss_rates_reproduce_the_stored_file_at_every_scale():
    _stored_equal(SHIPPED)


@pytest.mark.parametrize("sched", ["round_robin", "persistent", "random", "sa_aoi"])
def test_wncs_loss_rates_equal_the_simulated_plant(small_scenario, sched):
    """Independent reference: the full simulator (plant, estimator, LQR commands) on the
    same calibration streams delivers the same packets; episodes grouped or not."""
    from sim.env import CALIBRATION, BatchedEnv, run_policy
    from wncs.lqr import dlqr
    from wncs.policies import LinearController, Policy, make_scheduler

    sc = small_scenario
    F, _ = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    pol = Policy(sched, sc, make_scheduler(sched, sc), LinearController(F))
    out = run_policy(BatchedEnv(sc, 7, horizon=60), pol, 3, purpose=CALIBRATION)
    for group in (None, 3, 1):
        got = deliveries(sc, sched, 3, episodes=7, slots=60, group=group)
        np.testing.assert_array_equal(got, out["delivered"])


# --------------------------------------------------------------------------- fault injection


DEPLOYABLE = deployable(SC)
STAGES = ["estimator", "estimator+predict", "observe", "policy", "policy-nan", "matching",
          "reply", "fallback"]


@pytest.fixture(scope="module")
def registry():
    """One registry for the module: the actor's session and the fallbacks are shared."""
    return Plants(scenarios_dir=ROOT / "scenarios", models_dir=ROOT / "models",
                  model_default="gca-{scenario}.onnx", loss_rates_file="loss_rates.json",
                  models=ModelStore(1), metrics=Metrics())


def _raise(*a, **k):
    raise RuntimeError("injected")


def _body(slot, rng, rep):
    meas, acks = outcome(rep, value=float(rng.normal())) if rep is not None else ([], [])
    raw = json.dumps({"slot": slot, "csi": csi_rows(rng, D, L, -9, -2), "measurements": meas,
                      "acks": acks}).encode()
    return StepRequest.model_validate_json(raw), raw


def _inject(monkeypatch, ctl, stage):
    """Make ``stage`` of plant ``ctl`` raise; returns the stages expected to count."""
    pol = ctl.policy
    gca = isinstance(pol, GCAPolicy)
    if stage == "estimator":
        monkeypatch.setattr(ctl.filter, "step", _raise)
        monkeypatch.setattr(ctl.filter, "step_prior", _raise)
        return {"estimator"}
    if stage == "estimator+predict":
        monkeypatch.setattr(ctl.filter, "step", _raise)
        monkeypatch.setattr(ctl.filter, "step_prior", _raise)
        monkeypatch.setattr(ctl.filter, "predict", _raise)
        return {"estimator"}
    if stage == "observe":
        monkeypatch.setattr(pol, "observe", _raise)
        return {"observe"}
    if stage == "policy-nan":  # commands that are not finite count as the policy failing
        one = np.zeros((D, L), dtype=bool)
        one[M, 0] = True  # actuator 0 on channel 0: its command goes out
        if gca:
            monkeypatch.setattr(pol, "match", lambda *a: (one, np.full(N, np.nan), 0))
        else:  # the slot path's decider of the policy (wncs.slot.OnePlant)
            monkeypatch.setattr(ctl.one_plant(pol), "schedule", lambda *a: one)
            monkeypatch.setattr(ctl.one_plant(pol), "control",
                                lambda x_hat, D: np.full(N, np.inf))
        return {"policy"}
    if stage in ("policy", "fallback"):
        if gca:
            monkeypatch.setattr(pol.actor, "run", _raise)
        else:
            monkeypatch.setattr(ctl.one_plant(pol), "control", _raise)
        if stage == "fallback":
            monkeypatch.setattr(ctl.one_plant(ctl.fallback), "schedule", _raise)
            return {"policy", "fallback"}
        return {"policy"}
    if stage == "matching":
        if gca:
            monkeypatch.setattr(pol, "match", _raise)
        else:
            monkeypatch.setattr(ctl.one_plant(pol), "schedule", _raise)
        return {"matching"}
    if stage == "reply":
        import service.controller as controller

        real = controller._reply_json

        def reply(*a, **k):  # the reply of the plant's own decision (fallback false)
            if not a[5]:
                raise ValueError("injected")
            return real(*a, **k)

        monkeypatch.setattr(controller, "_reply_json", reply)
        return {"reply"}
    raise AssertionError(stage)


def _errors(registry, plant):
    text = generate_latest(registry.metrics.registry).decode()
    out = {}
    for line in text.splitlines():
        if line.startswith("wncs_step_errors_total{") and f'plant="{plant}"' in line:
            out[line.split('stage="')[1].split('"')[0]] = float(line.rsplit(" ", 1)[1])
    return out


@pytest.mark.parametrize("batched", [False, True])
@pytest.mark.parametrize("stage", STAGES)
@pytest.mark.parametrize("policy", DEPLOYABLE)
def test_a_stage_that_raises_is_answered_and_the_next_slot_steps(registry, monkeypatch, policy,
                                                                 stage, batched):
    pid = f"f-{policy}-{stage}-{batched}"
    ctl = registry.put(pid, PlantConfig(policy=policy, seed=3))
    partner = registry.put(pid + "-b", PlantConfig(policy=policy, seed=4))
    if policy == "gca":
        assert isinstance(ctl.policy, GCAPolicy), "the shipped actor did not load"
    rng = np.random.default_rng(abs(hash(pid)) % 2**32)
    reps = {ctl: None, partner: None}

    def step_(c, slot, batch):
        req, raw = _body(slot, rng, reps[c])
        if not batch:
            return c.step(req, raw), (req, raw)
        other = _body(slot, rng, reps[partner]) if c is ctl else None
        items = [(c, req, raw, None)] + ([(partner, *other, None)] if other else [])
        res = step_batch(items)
        assert not any(isinstance(r, Exception) for r in res), res
        if other:
            reps[partner] = json.loads(res[1][0])
        return res[0], (req, raw)

    for s in range(3):
        (body, _), _ = step_(ctl, s, batched)
        reps[ctl] = json.loads(body)
    before = ctl.x_hat.copy(), ctl.R.copy(), ctl.u_prev_tx.copy()
    acked_prev = ctl.D_prev.copy()
    expect = _inject(monkeypatch, ctl, stage)
    (body, stepped), (req, raw) = step_(ctl, 3, batched)
    rep = json.loads(body)
    assert stepped and rep["fallback"] is True
    assert rep["policy"] == (SAFE_POLICY if stage == "fallback" else FALLBACK)
    if stage == "fallback":  # the last resort: nothing scheduled, no commands
        assert rep["sensor_channels"] == [None] * M and rep["actuator_channels"] == [None] * N
        assert rep["commands"] == []
    assert np.isfinite([rep["estimate"]["state_cost"], rep["estimate"]["estimation_cost"]]).all()
    # the best estimate left: predict only when the update raised, the prior when both did
    x_prev, R_prev, u_tx = before
    P_prev = R_prev @ R_prev.T
    acks = req.acks
    u1 = np.where(np.isin(np.arange(N), acks), u_tx, 0.0)
    ref = type(ctl.filter)(SC.A, SC.B, SC.C, SC.V, SC.W)
    if stage == "estimator":
        want = ref.predict(x_prev, R_prev, u1)
        np.testing.assert_allclose(ctl.x_hat, want[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(ctl.P, ref.cov(want[1]), rtol=1e-12, atol=1e-12)
    elif stage == "estimator+predict":
        np.testing.assert_array_equal(ctl.x_hat, x_prev)
        np.testing.assert_allclose(ctl.P, P_prev, rtol=1e-14, atol=0)
    else:
        y = np.zeros(M)
        received = np.zeros(M, dtype=bool)
        for m in req.measurements:
            y[m.sensor], received[m.sensor] = m.value, True
        want = ref.step(x_prev, R_prev, y, received, u1)
        np.testing.assert_allclose(ctl.x_hat, want[0], rtol=1e-12, atol=1e-12)
    assert acked_prev.shape == (D, L)
    assert set(_errors(registry, pid)) == expect
    assert all(v == 1.0 for v in _errors(registry, pid).values())
    # the answered slot replays byte for byte (HTTP and zenoh replay the same way)
    assert ctl.step(req, raw) == (body, False)
    monkeypatch.undo()
    reps[ctl] = rep
    (nxt, stepped), _ = step_(ctl, 4, batched)
    nxt = reps[ctl] = json.loads(nxt)
    assert stepped and nxt["policy"] == policy and nxt["fallback"] is False
    (nxt2, _), _ = step_(ctl, 5, batched)
    assert json.loads(nxt2)["policy"] == policy
    assert set(_errors(registry, pid)) == expect  # nothing more counted
    for c in (ctl, partner):
        registry.delete(c.id)


def test_a_run_of_failures_is_logged_once(registry, monkeypatch, caplog):
    """Failing slots 2–5 and 8 are one run (it ends after RUN_ENDS_AFTER clean slots): one
    line when it starts, one when it has ended; every failing slot is counted."""
    from service.controller import RUN_ENDS_AFTER

    ctl = registry.put("log-once", PlantConfig(policy="aoi_greedy+lqr"))
    rng = np.random.default_rng(7)
    rep = None
    failing = {2, 3, 4, 5, 8}
    for s in range(9 + RUN_ENDS_AFTER + 1):
        if s in failing:
            monkeypatch.setattr(ctl.one_plant(ctl.policy), "control", _raise)
        with caplog.at_level("WARNING", logger="service.controller"):
            req, raw = _body(s, rng, rep)
            rep = json.loads(ctl.step(req, raw)[0])
        monkeypatch.undo()
        assert rep["fallback"] is (s in failing)
        msgs = [r.getMessage() for r in caplog.records if "log-once" in r.getMessage()]
        assert len(msgs) == (0 if s < 2 else 1 if s < 8 + RUN_ENDS_AFTER else 2), (s, msgs)
    assert "policy raised" in msgs[0] and "failed in 5 slot(s)" in msgs[1]
    assert _errors(registry, "log-once") == {"policy": 5.0}
    registry.delete("log-once")


def test_bad_input_and_conflicts_stay_refused_while_a_stage_fails(registry, monkeypatch):
    ctl = registry.put("refused", PlantConfig(policy="sa_aoi+sa_lqr"))
    rng = np.random.default_rng(8)
    req, raw = _body(0, rng, None)
    rep = json.loads(ctl.step(req, raw)[0])
    monkeypatch.setattr(ctl.filter, "step", _raise)
    monkeypatch.setattr(ctl.filter, "step_prior", _raise)
    before = json.dumps(ctl.state())
    bad = StepRequest.model_validate({"slot": 1, "csi": csi_rows(rng, D, L), "acks": [N]})
    with pytest.raises(BadInputError):
        ctl.step(bad)
    with pytest.raises(SlotConflictError):
        ctl.step(_body(0, rng, None)[0])
    assert json.dumps(ctl.state()) == before
    assert _errors(registry, "refused") == {}
    req, raw = _body(1, rng, rep)
    assert json.loads(ctl.step(req, raw)[0])["fallback"] is True
    registry.delete("refused")


# --------------------------------------------------------------------------- loss rates at PUT


class GatedCalibrator(Calibrator):
    """Holds every estimation until ``gate`` is set."""

    def __init__(self):
        super().__init__()
        self.gate = threading.Event()

    def rates(self, scenario, scheduler):
        assert self.gate.wait(60)
        return super().rates(scenario, scheduler)


LOSS_AWARE = ["sa_aoi+sa_lqr", "voi+sa_lqr", "alt_aoi+sa_lqr", "round_robin+modified_lqr",
              "random+modified_lqr", "aoi_greedy+modified_lqr", "gca"]


def _new_plants(tmp_path, cal):
    return Plants(scenarios_dir=ROOT / "scenarios", models_dir=tmp_path,
                  model_default="gca-{scenario}.onnx", loss_rates_file="loss_rates.json",
                  models=ModelStore(1), metrics=Metrics(), calibrator=cal)


@pytest.mark.parametrize("policy", LOSS_AWARE)
def test_a_new_scenario_gets_its_loss_rates_in_the_background(small_scenario, policy, tmp_path):
    """A scenario nobody calibrated: the plant is created at once, answers with the design
    for no losses until its loss rates are estimated, then with its own policy (and the
    sa_aoi+sa_lqr fallback) designed with the rates wncs.calibration gives."""
    sc = small_scenario
    cal = GatedCalibrator()
    plants = _new_plants(tmp_path, cal)
    cfg = PlantConfig(scenario=sc.to_dict(), policy=policy, seed=2)
    ctl = plants.put("new", cfg)
    sched = policy.split("+")[0] if "modified" in policy else "sa_aoi"
    interim = (f"{sched}+lqr" if "modified" in policy else
               f"{policy}[E=0]" if policy != "gca" else "sa_aoi+sa_lqr[E=0]")
    summ = ctl.summary()
    assert summ["fallback"] is True and summ["answering"] == interim
    assert summ["loss_rates"] == "estimating" and summ["fallback_reason"]
    assert summ["fallback_policy"] == "sa_aoi+sa_lqr[E=0]"
    rng = np.random.default_rng(1)
    rep = None
    for s in range(3):
        req, raw = _body_for(sc, s, rng, rep)
        rep = json.loads(ctl.step(req, raw)[0])
        assert rep["policy"] == interim and rep["fallback"] is True
    assert ctl.state()["policy"] == interim
    cal.gate.set()
    ctl.pending.result(timeout=120)
    designed = policy if policy != "gca" else "sa_aoi+sa_lqr"  # gca has no model here
    for s in range(3, 6):  # the slot that finds the job done still answers as before
        req, raw = _body_for(sc, s, rng, rep)
        rep = json.loads(ctl.step(req, raw)[0])
        assert rep["policy"] == (interim if s == 3 else designed), s
        assert rep["fallback"] is (s == 3 or policy == "gca")
    summ = ctl.summary()
    assert summ["answering"] == designed
    assert summ["loss_rates"] == "estimated" and summ["fallback_policy"] == "sa_aoi+sa_lqr"
    E = {s: loss_rates(sc, s).tolist() for s in {sched, "sa_aoi"}}
    assert ctl.fallback.info["loss_rates"] == E["sa_aoi"]
    if policy != "gca":
        assert ctl.policy.info["loss_rates"] == E[sched]
        want = make_policy(policy, sc, E)
        np.testing.assert_array_equal(ctl.policy.info["loss_rates"], want.info["loss_rates"])
    # the next plant of this scenario is designed at once
    again = plants.put("again", cfg)
    assert again.pending is None and again.summary()["loss_rates"] == "estimated"
    assert again.summary()["fallback"] is (policy == "gca")


def test_a_design_that_fails_in_the_background_keeps_the_stand_in(small_scenario, tmp_path):
    """persistent+modified_lqr does not converge for this plant's estimated loss rates: the
    stand-in (persistent+lqr) keeps answering, with its scheduler memory, and says why."""
    sc = small_scenario
    plants = _new_plants(tmp_path, Calibrator())
    ctl = plants.put("p", PlantConfig(scenario=sc.to_dict(), policy="persistent+modified_lqr"))
    assert isinstance(ctl.pending.result(timeout=120)[2], PolicyError)
    rng = np.random.default_rng(2)
    rep = None
    for s in range(4):
        req, raw = _body_for(sc, s, rng, rep)
        rep = json.loads(ctl.step(req, raw)[0])
        assert rep["policy"] == "persistent+lqr" and rep["fallback"] is True
    summ = ctl.summary()
    assert summ["loss_rates"].startswith("failed: ") and "not converged" in summ["loss_rates"]
    assert summ["answering"] == "persistent+lqr" and summ["fallback"] is True
    assert summ["fallback_policy"] == "sa_aoi+sa_lqr"  # its design converged
    assert ctl.state()["scheduler"]["holders"] is not None


def _body_for(sc, slot, rng, rep):
    meas, acks = outcome(rep, value=float(rng.normal())) if rep is not None else ([], [])
    raw = json.dumps({"slot": slot, "csi": csi_rows(rng, sc.D, sc.L, -9, -2),
                      "measurements": meas, "acks": acks}).encode()
    return StepRequest.model_validate_json(raw), raw


def test_shipped_scenarios_need_no_estimation(registry):
    for policy in ("sa_aoi+sa_lqr", "round_robin+modified_lqr", "gca"):
        ctl = registry.put("stored", PlantConfig(scenario="L20-N20-M20", policy=policy))
        assert ctl.pending is None and ctl.summary()["loss_rates"] == "stored"
        assert ctl.fallback.name == "alt_aoi+sa_lqr" == ctl.summary()["fallback_policy"]
    registry.delete("stored")


def test_inproc_wait_ready_makes_a_new_scenario_reproducible(small_scenario):
    """Waiting before the first step: the plant's own policy answers from slot 0, and two
    services give the same replies from the same seed."""
    from service.inproc import InprocService

    replies = []
    for _ in range(2):
        svc = InprocService()
        summ = svc.create("n", {"scenario": small_scenario.to_dict(), "policy": "voi+sa_lqr"})
        assert summ["loss_rates"] in ("estimating", "estimated")
        assert svc.wait_ready("n", timeout=120)
        rng = np.random.default_rng(3)
        rep, got = None, []
        for s in range(5):
            req, raw = _body_for(small_scenario, s, rng, rep)
            rep = svc.step("n", json.loads(raw))
            assert rep["policy"] == "voi+sa_lqr" and rep["fallback"] is False
            rep.pop("timing_us"), rep.pop("deadline_met")
            got.append(rep)
        replies.append(got)
    assert replies[0] == replies[1]


def test_calibrator_in_a_child_process_or_on_a_thread_gives_the_same_rates(small_scenario):
    sc = small_scenario
    want = loss_rates(sc, "persistent").tolist()
    assert Calibrator().rates(sc, "persistent") == want
    assert Calibrator(processes=False).rates(sc, "persistent") == want
    pol = Calibrator().design("persistent+lqr", sc, {})
    assert pol.name == "persistent+lqr" and pol.scheduler.randomised


def _stepped_replies(svc, policy: str, slots: int = 40) -> list[dict]:
    svc.create("w", {"scenario": "L5-N5-M5", "policy": policy, "seed": 5})
    assert svc.wait_ready("w", 120)
    rng = np.random.default_rng(9)
    out, rep = [], None
    for s in range(slots):
        meas, acks = outcome(rep, value=float(rng.normal())) if rep is not None else ([], [])
        rep = svc.step("w", {"slot": s, "csi": csi_rows(rng, D, L, -9, -2),
                             "measurements": meas, "acks": acks})
        out.append({k: v for k, v in rep.items() if k != "timing_us"})
    return out


@pytest.mark.parametrize("policy", ["gca", "voi+sa_lqr"])
def test_the_warm_up_leaves_no_plant_no_series_and_no_trace_in_the_replies(monkeypatch, policy):
    """The throwaway plants of the start's warm-up are gone (registry, /metrics), and a plant
    stepped after it answers exactly what it answers in a process without it."""
    from service.inproc import InprocService

    warm = InprocService()
    assert not any(p.startswith(Plants.WARM_ID) for p in warm.plants.plants)
    text = generate_latest(warm.metrics.registry).decode()
    assert Plants.WARM_ID not in text
    got = _stepped_replies(warm, policy)
    monkeypatch.setattr(Plants, "warm_up", lambda self, *a, **k: None)
    assert got == _stepped_replies(InprocService(), policy)
    assert Plants.WARM_ID not in generate_latest(warm.metrics.registry).decode()


def test_the_warm_up_runs_every_batch_size_the_actor_keeps():
    """Each batch size the actor keeps bound (B = 1..17) has run once before the first slot."""
    from service.inproc import InprocService
    from service.runtime import MAX_BINDINGS

    svc = InprocService()
    svc.create("a", {"scenario": "L5-N5-M5", "policy": "gca", "seed": 0})
    actor = svc.plants.get("a").policy.actor
    assert sorted(actor._binds) == list(range(1, MAX_BINDINGS + 2))
