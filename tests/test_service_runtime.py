"""The gca runtime against the SPEC §3 ONNX interface, and its fallback."""

from __future__ import annotations

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import ROOT, csi_rows, make_app, outcome, tiny_actor

from service.runtime import FALLBACK_POLICY, ModelUnavailableError, OnnxActor, read_loss_rates
from wncs.mappings import success_weights
from wncs.matching import assign, split
from wncs.scenario import load

SC = load(ROOT / "scenarios/L5-N5-M5.json")
D, L, M, N, K = SC.D, SC.L, SC.M, SC.N, SC.K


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
        assert rep["policy"] == FALLBACK_POLICY and rep["fallback"] is True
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
        assert rep["fallback"] is True and rep["policy"] == FALLBACK_POLICY
        # packets of the fallback's schedule are accepted in the next slot
        meas, acks = outcome(rep)
        r = c.post("/step", json={"slot": 2, "csi": csi_rows(rng, D, L),
                                  "measurements": meas, "acks": acks})
        assert r.status_code == 200, r.text
        assert 'wncs_fallbacks_total{reason="failing"} 2.0' in c.get("/metrics").text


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
