"""Contract tests of the HTTP service (SPEC §5): slot semantics, bad input, fallback, security."""

from __future__ import annotations

import json

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import ROOT, csi_rows, dumps, make_app, outcome

from wncs import estimator
from wncs.scenario import load

SC = load(ROOT / "scenarios/L5-N5-M5.json")
D, L, M, N, K = SC.D, SC.L, SC.M, SC.N, SC.K


@pytest.fixture
def client():
    with TestClient(make_app(policy="aoi_greedy+lqr")) as c:
        yield c


def state(c, plant="default"):
    r = c.get(f"/v1/plants/{plant}/state")
    assert r.status_code == 200
    return r.json()


def step(c, body, plant=None, **kw):
    url = "/step" if plant is None else f"/v1/plants/{plant}/step"
    return c.post(url, content=body if isinstance(body, bytes) else dumps(body), **kw)


# --------------------------------------------------------------------------- happy path


def test_first_step_any_slot_and_reply_shape(client):
    assert state(client)["slot"] is None
    csi = csi_rows(np.random.default_rng(0), D, L)
    r = step(client, {"slot": 41, "csi": csi})
    assert r.status_code == 200
    rep = r.json()
    assert rep["slot"] == 41 and rep["missed_slots"] == 0
    assert len(rep["sensor_channels"]) == M and len(rep["actuator_channels"]) == N
    chans = [c for c in rep["sensor_channels"] + rep["actuator_channels"] if c is not None]
    assert len(chans) == len(set(chans)) <= L
    sched = {n for n, c in enumerate(rep["actuator_channels"]) if c is not None}
    assert {c["actuator"] for c in rep["commands"]} == sched
    assert rep["policy"] == "aoi_greedy+lqr" and rep["fallback"] is False
    assert set(rep["timing_us"]) == {"estimator", "policy", "matching", "total"}
    assert rep["deadline_met"] is True
    st = state(client)
    assert st["slot"] == 41 and st["last_reply"] == rep
    assert st["x_hat"] == [0.0] * K  # x̂(0) = 0, P(0) = 0
    assert st["scheduler"]["aoi"] == [0] * D


def test_estimator_matches_wncs_across_slots(client):
    rng = np.random.default_rng(1)
    x = np.zeros((1, K))
    P = np.zeros((1, K, K))
    rep = step(client, {"slot": 0, "csi": csi_rows(rng, D, L, -8, 0)}).json()
    u_prev = np.zeros(N)
    for s in range(1, 6):
        meas, acks = outcome(rep, delivered=lambda kind, i: i % 2 == 0)
        y = np.zeros(M)
        rec = np.zeros(M, dtype=bool)
        for mm in meas:
            y[mm["sensor"]] = mm["value"]
            rec[mm["sensor"]] = True
        u_tx = np.zeros(N)
        for c in rep["commands"]:
            u_tx[c["actuator"]] = c["u"]
        u_rx = np.where(np.isin(np.arange(N), acks), u_tx, 0.0)
        x, P = estimator.step(x, P, y[None], rec[None], u_rx[None],
                              SC.A, SC.B, SC.C, SC.V, SC.W)
        rep = step(client, {"slot": s, "csi": csi_rows(rng, D, L, -8, 0),
                            "measurements": meas, "acks": acks}).json()
        st = state(client)
        np.testing.assert_allclose(st["x_hat"], x[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(st["P"], P[0], rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(st["u_prev"], u_rx, rtol=0, atol=0)
        assert rep["estimate"]["estimation_cost"] == pytest.approx(np.trace(P[0]), rel=1e-12)
        u_prev = u_rx
    assert st["t"] == 5 and np.shape(u_prev) == (N,)


def test_same_slot_same_body_replays_identical_reply(client):
    csi = csi_rows(np.random.default_rng(2), D, L)
    first = step(client, {"slot": 3, "csi": csi})
    before = state(client)
    again = step(client, {"slot": 3, "csi": csi})
    assert again.status_code == 200 and again.content == first.content
    # the same content with other whitespace is the same body
    spaced = json.dumps({"slot": 3, "csi": csi}, indent=2).encode()
    assert step(client, spaced).content == first.content
    assert state(client) == before


def test_same_slot_other_body_and_older_slot_conflict(client):
    rng = np.random.default_rng(3)
    step(client, {"slot": 3, "csi": csi_rows(rng, D, L)})
    step(client, {"slot": 4, "csi": csi_rows(rng, D, L)})
    before = state(client)
    r = step(client, {"slot": 4, "csi": csi_rows(rng, D, L)})
    assert r.status_code == 409 and "another body" in r.json()["detail"]
    r = step(client, {"slot": 2, "csi": csi_rows(rng, D, L)})
    assert r.status_code == 409 and "older" in r.json()["detail"]
    assert state(client) == before


def test_gap_counts_missed_slots_and_propagates(client):
    rng = np.random.default_rng(4)
    step(client, {"slot": 10, "csi": csi_rows(rng, D, L)})
    rep = step(client, {"slot": 11, "csi": csi_rows(rng, D, L)}).json()
    before = state(client)
    r = step(client, {"slot": 14, "csi": csi_rows(rng, D, L)})
    assert r.status_code == 200 and r.json()["missed_slots"] == 2
    x = np.asarray(before["x_hat"])[None]
    P = np.asarray(before["P"])[None]
    zero = np.zeros((1, N))
    for _ in range(3):  # slot 11's outcome never came, slots 12, 13 had no decision
        x, P = estimator.predict(x, P, SC.A, SC.B, zero, SC.W)
    st = state(client)
    np.testing.assert_allclose(st["x_hat"], x[0], rtol=1e-12)
    np.testing.assert_allclose(st["P"], P[0], rtol=1e-12)
    assert st["u_prev"] == [0.0] * N and st["t"] == before["t"] + 3
    aoi_before = np.asarray(before["scheduler"]["aoi"])
    assert st["scheduler"]["aoi"] == (aoi_before + 3).tolist()
    # after a gap nothing was scheduled in slot s−1, so a packet from it is bad input
    meas, _ = outcome(rep)
    r = step(client, {"slot": 16, "csi": csi_rows(rng, D, L), "measurements": meas[:1]})
    assert r.status_code == 422


def _bad_bodies():
    ok = [[1e-7] * L for _ in range(D)]
    rows = [row[:] for row in ok]
    rows[2] = [1e-7] * (L - 1)
    zero = [row[:] for row in ok]
    zero[3][1] = 0.0
    neg = [row[:] for row in ok]
    neg[0][4] = -1e-3
    return [
        ("rows", {"csi": ok[:-1]}, ["body", "csi"]),
        ("row-length", {"csi": rows}, ["body", "csi", 2]),
        ("zero-gain", {"csi": zero}, ["body", "csi", 3, 1]),
        ("negative-gain", {"csi": neg}, ["body", "csi", 0, 4]),
        ("nan", b'{"slot": 2, "csi": [[NaN]]}', ["body", "csi", 0, 0]),
        ("inf", b'{"slot": 2, "csi": [[1e999]]}', ["body", "csi", 0, 0]),
        ("string-gain", {"csi": [["1e-7"] * L] * D}, ["body", "csi", 0, 0]),
        ("unknown-field", {"csi": ok, "extra": 1}, ["body", "extra"]),
        ("negative-slot", {"slot": -1, "csi": ok}, ["body", "slot"]),
        ("missing-csi", {}, ["body", "csi"]),
        ("sensor-range", {"csi": ok, "measurements": [{"sensor": M, "value": 1.0}]},
         ["body", "measurements", 0, "sensor"]),
        ("sensor-dup", {"csi": ok, "measurements": "DUP"}, ["body", "measurements", 1, "sensor"]),
        ("sensor-unscheduled", {"csi": ok, "measurements": "UNSCHED"},
         ["body", "measurements", 0, "sensor"]),
        ("measurement-nan-value", b'{"slot": 2, "csi": [], "measurements": '
         b'[{"sensor": 0, "value": NaN}]}', ["body", "measurements", 0, "value"]),
        ("ack-range", {"csi": ok, "acks": [N]}, ["body", "acks", 0]),
        ("ack-dup", {"csi": ok, "acks": "DUP"}, ["body", "acks", 1]),
        ("ack-unscheduled", {"csi": ok, "acks": "UNSCHED"}, ["body", "acks", 0]),
        ("not-json", b'{"slot": 2,', ["body"]),
    ]


@pytest.mark.parametrize("name,body,loc", _bad_bodies(), ids=[b[0] for b in _bad_bodies()])
def test_bad_input_names_field_and_leaves_state(name, body, loc):
    # round_robin makes the slot-1 schedule known: devices 1..5 at t = 1
    with TestClient(make_app(policy="round_robin+lqr")) as c:
        rng = np.random.default_rng(5)
        step(c, {"slot": 0, "csi": csi_rows(rng, D, L)})
        rep = step(c, {"slot": 1, "csi": csi_rows(rng, D, L)}).json()
        sent_s = [m for m, ch in enumerate(rep["sensor_channels"]) if ch is not None]
        sent_a = [n for n, ch in enumerate(rep["actuator_channels"]) if ch is not None]
        unsent_s = [m for m in range(M) if m not in sent_s]
        unsent_a = [n for n in range(N) if n not in sent_a]
        if isinstance(body, dict):
            body = {"slot": 2, **body}
            if body.get("measurements") == "DUP":
                body["measurements"] = [{"sensor": sent_s[0], "value": 1.0}] * 2
            if body.get("measurements") == "UNSCHED":
                body["measurements"] = [{"sensor": unsent_s[0], "value": 1.0}]
            if body.get("acks") == "DUP":
                body["acks"] = [sent_a[0]] * 2
            if body.get("acks") == "UNSCHED":
                body["acks"] = [unsent_a[0]]
        before = state(c)
        r = step(c, body)
        assert r.status_code == 422, r.text
        detail = r.json()["detail"]
        assert detail[0]["loc"] == loc, detail
        assert "Traceback" not in r.text and "input" not in detail[0]
        assert state(c) == before
        # the controller still steps normally afterwards
        assert step(c, {"slot": 2, "csi": csi_rows(rng, D, L)}).status_code == 200


def test_first_step_after_reset_carries_no_packets(client):
    rng = np.random.default_rng(6)
    step(client, {"slot": 0, "csi": csi_rows(rng, D, L)})
    r = client.post("/v1/plants/default/reset")
    assert r.status_code == 200 and r.json()["slot"] is None
    r = step(client, {"slot": 7, "csi": csi_rows(rng, D, L), "acks": [0]})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "acks", 0]
    assert step(client, {"slot": 7, "csi": csi_rows(rng, D, L)}).status_code == 200


# --------------------------------------------------------------------------- plants


def test_put_plant_replaces_and_resets(client):
    r = client.put("/v1/plants/p1", json={"scenario": "L4-N5-M6", "policy": "sa_aoi+sa_lqr",
                                          "slot_ms": 5})
    assert r.status_code == 200, r.text
    info = r.json()
    assert (info["M"], info["N"], info["L"], info["slot_ms"]) == (6, 5, 4, 5.0)
    sc = load(ROOT / "scenarios/L4-N5-M6.json")
    rng = np.random.default_rng(7)
    assert step(client, {"slot": 5, "csi": csi_rows(rng, sc.D, sc.L)}, plant="p1").is_success
    assert state(client, "p1")["slot"] == 5
    x0 = [1.0, 2.0, 3.0, 4.0, 5.0]
    r = client.put("/v1/plants/p1", json={"scenario": "L4-N5-M6", "policy": "random+lqr",
                                          "seed": 3, "x0": x0})
    assert r.status_code == 200
    st = state(client, "p1")
    assert st["slot"] is None and st["x_hat"] == x0
    inline = json.loads((ROOT / "scenarios/L5-N5-M5.json").read_text())
    r = client.put("/v1/plants/inline", json={"scenario": inline, "policy": "aoi_greedy+lqr"})
    assert r.status_code == 200 and r.json()["scenario_hash"] == SC.content_hash()
    inline["A"] = inline["A"][:-1]
    r = client.put("/v1/plants/inline", json={"scenario": inline})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "scenario", "A"]
    assert client.get("/v1/plants/inline").json()["policy"] == "aoi_greedy+lqr"


@pytest.mark.parametrize("body,loc", [
    ({"policy": "nope+lqr"}, ["body", "policy"]),
    ({"policy": "oracle"}, ["body", "policy"]),
    ({"scenario": "missing"}, ["body", "scenario"]),
    ({"scenario": "../etc/passwd"}, ["body", "scenario"]),
    ({"policy": "gca", "model": "../x.onnx"}, ["body", "model"]),
    ({"policy": "aoi_greedy+lqr", "model": "a.onnx"}, ["body", "model"]),
    ({"x0": [0.0, 1.0]}, ["body", "x0"]),
    ({"P0": [[1.0, 2.0], [0.0, 1.0]]}, ["body", "P0"]),
    ({"slot_ms": -1}, ["body", "slot_ms"]),
    ({"colour": "red"}, ["body", "colour"]),
])
def test_put_bad_config(client, body, loc):
    r = client.put("/v1/plants/p2", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == loc
    assert client.get("/v1/plants/p2").status_code == 404


def test_unknown_plant_and_bad_plant_id(client):
    assert step(client, {"slot": 0, "csi": []}, plant="ghost").status_code == 404
    assert client.get("/v1/plants/ghost/state").status_code == 404
    assert client.put("/v1/plants/bad%20id", json={}).status_code == 422


def test_loss_aware_policies_read_stored_rates(client):
    for pol in ("aoi_greedy+modified_lqr", "sa_aoi+sa_lqr", "round_robin+modified_lqr"):
        r = client.put("/v1/plants/la", json={"policy": pol})
        assert r.status_code == 200, r.text
        rep = step(client, {"slot": 0, "csi": csi_rows(np.random.default_rng(8), D, L)},
                   plant="la")
        assert rep.json()["policy"] == pol


# --------------------------------------------------------------------------- operations


def test_health_ready_metrics_and_model(tmp_path):
    # policy gca with an empty model directory: the fallback answers
    with TestClient(make_app(model={"dir": tmp_path})) as c:
        assert c.get("/healthz").json() == {"status": "ok"}
        r = c.get("/readyz")
        assert r.status_code == 200 and r.json()["ready"] is True
        m = c.get("/v1/model").json()
        assert m["loaded"] is False and m["fallback"] is True and "not found" in m["reason"]
        rep = step(c, {"slot": 0, "csi": csi_rows(np.random.default_rng(9), D, L)}).json()
        # the scenario's stored fallback (models/loss_rates.json)
        assert rep["policy"] == "voi+sa_lqr" and rep["fallback"] is True
        text = c.get("/metrics").text
        for name in ("wncs_steps_total{plant=\"default\"} 1.0",
                     "wncs_fallback_steps_total{plant=\"default\"} 1.0",
                     "wncs_fallbacks_total{reason=\"missing\"} 1.0",
                     "wncs_fallback_active{plant=\"default\"} 1.0",
                     "wncs_stage_seconds_bucket", "wncs_deadline_misses_total"):
            assert name in text, name


def test_bearer_token_on_mutating_endpoints():
    with TestClient(make_app(policy="aoi_greedy+lqr", security={"token": "s3cret"})) as c:
        body = {"slot": 0, "csi": csi_rows(np.random.default_rng(10), D, L)}
        for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "s3cret"}):
            assert step(c, body, headers=headers).status_code == 401
            assert c.put("/v1/plants/x", json={}, headers=headers).status_code == 401
            assert c.post("/v1/plants/default/reset", headers=headers).status_code == 401
        assert state(c)["slot"] is None  # reads need no token
        good = {"Authorization": "Bearer s3cret"}
        assert step(c, body, headers=good).status_code == 200
        assert c.put("/v1/plants/x", json={"policy": "aoi_greedy+lqr"},
                     headers=good).status_code == 200
        assert c.post("/v1/plants/default/reset", headers=good).status_code == 200


def test_request_size_limit():
    with TestClient(make_app(policy="aoi_greedy+lqr", security={"max_body_bytes": 2048})) as c:
        big = {"slot": 0, "csi": [[1e-7] * 100] * 10}
        r = step(c, big)
        assert r.status_code == 413 and "2048" in r.json()["detail"]

        def chunks():
            yield b'{"slot": 0, "csi": ['
            for _ in range(200):
                yield b"[1e-7, 1e-7, 1e-7, 1e-7, 1e-7],"
            yield b"[1e-7]]}"

        assert c.post("/step", content=chunks()).status_code == 413
        assert state(c)["slot"] is None


def test_internal_error_has_no_stack_trace(monkeypatch):
    from service.controller import PlantController

    def boom(self, *a, **k):
        raise RuntimeError("secret internals /srv/x.py line 3")

    app = make_app(policy="aoi_greedy+lqr")
    with TestClient(app, raise_server_exceptions=False) as c:
        monkeypatch.setattr(PlantController, "begin", boom)  # every step path starts here
        r = step(c, {"slot": 0, "csi": csi_rows(np.random.default_rng(11), D, L)})
        assert r.status_code == 500
        assert r.json() == {"detail": "internal error"}
        assert "Traceback" not in r.text and "secret" not in r.text


def test_cli_flags_override_environment(monkeypatch):
    from service.__main__ import settings_from

    monkeypatch.setenv("WNCS_PORT", "9100")
    monkeypatch.setenv("WNCS_ZENOH__CONNECT", '["tcp/10.0.0.1:7447"]')
    monkeypatch.setenv("WNCS_SECURITY__TOKEN", "from-env")
    s = settings_from(["--scenario", "L4-N5-M6", "--listen", "tcp/127.0.0.1:7448",
                       "--state-every", "7"])
    assert s.port == 9100 and s.scenario == "L4-N5-M6"
    assert s.zenoh.enabled and s.zenoh.listen == ["tcp/127.0.0.1:7448"]
    assert s.zenoh.connect == ["tcp/10.0.0.1:7447"]
    assert s.state.every == 7 and s.security.token.get_secret_value() == "from-env"


def test_a_bad_setting_refuses_the_start_in_one_line_naming_its_variable(monkeypatch, capsys):
    from service.__main__ import main, settings_from

    monkeypatch.setenv("WNCS_KERNELS", "bogus")
    monkeypatch.setenv("WNCS_SLOT__BATCH_WINDOW", "0.9")
    assert main(["--port", "0"]) == 2
    err = capsys.readouterr().err.splitlines()
    assert err == ["error: WNCS_KERNELS: Input should be 'numba' or 'numpy' (got 'bogus')",
                   "error: WNCS_SLOT__BATCH_WINDOW: Input should be less than or equal to "
                   "0.5 (got '0.9')"], err
    monkeypatch.setenv("WNCS_KERNELS", "numpy")
    monkeypatch.setenv("WNCS_KERNEL_CACHE", "/nonexistent/cache")
    monkeypatch.delenv("WNCS_SLOT__BATCH_WINDOW")
    s = settings_from([])
    assert s.kernels == "numpy" and str(s.kernel_cache) == "/nonexistent/cache"


def test_deadline_miss_is_reported_and_counted(client):
    client.put("/v1/plants/tight", json={"policy": "aoi_greedy+lqr", "slot_ms": 1e-6})
    rep = step(client, {"slot": 0, "csi": csi_rows(np.random.default_rng(12), D, L)},
               plant="tight").json()
    assert rep["deadline_met"] is False
    assert 'wncs_deadline_misses_total{plant="tight"} 1.0' in client.get("/metrics").text


def test_inproc_service_matches_http(client):
    from service.inproc import InprocService

    inproc = InprocService()
    assert inproc.create("p", {"scenario": "scenarios/L5-N5-M5.json",
                               "policy": "aoi_greedy+lqr"})["M"] == M
    rng = np.random.default_rng(13)
    rep = None
    for s in range(5):
        meas, acks = outcome(rep) if rep else ([], [])
        body = {"slot": s, "csi": csi_rows(rng, D, L), "measurements": meas, "acks": acks}
        rep = inproc.step("p", body)
        http = step(client, body).json()
        strip = ("timing_us", "deadline_met")
        assert {k: v for k, v in rep.items() if k not in strip} == {
            k: v for k, v in http.items() if k not in strip}
    assert inproc.state("p")["x_hat"] == state(client)["x_hat"]


def test_fastapi_routes_answer_like_the_fast_path():
    """The step routes behind the fast-path middleware give the same answers."""
    from service.api.step import StepFastPath

    def run(app):
        out = []
        with TestClient(app) as c:
            rng = np.random.default_rng(14)
            body = {"slot": 0, "csi": csi_rows(rng, D, L)}
            auth = {"Authorization": "Bearer t"}
            out.append(step(c, body).status_code)  # no token
            r = step(c, body, headers=auth)
            out.append((r.status_code, {k: v for k, v in r.json().items() if k != "timing_us"}))
            out.append(step(c, body, headers=auth).content == r.content)
            r = step(c, {"slot": 0, "csi": csi_rows(rng, D, L)}, headers=auth)
            out.append((r.status_code, r.json()))
            r = step(c, {"slot": 1, "csi": [[1e-7]]}, headers=auth)
            out.append((r.status_code, r.json()))
            r = step(c, {"slot": 1, "csi": []}, plant="ghost", headers=auth)
            out.append((r.status_code, r.json()))
            out.append(step(c, {}, plant="bad id", headers=auth).status_code)
        return out

    fast = make_app(policy="aoi_greedy+lqr", security={"token": "t"})
    routes = make_app(policy="aoi_greedy+lqr", security={"token": "t"})
    routes.user_middleware = [m for m in routes.user_middleware if m.cls is not StepFastPath]
    a, b = run(fast), run(routes)
    assert a == b
    assert [x if isinstance(x, int | bool) else x[0] for x in a] == [401, 200, True, 409, 422,
                                                                        404, 422]


def test_reply_writer_equals_json_dumps():
    from service.controller import _reply_json

    u = np.array([-2.7, 0.0, 1e-300, 123456.789, -0.1])
    sens, acts = [1, None, 0, None, 4], [None, 2, None, 3, None]
    body = _reply_json(17, sens, acts, u, "sa_aoi+sa_lqr", False, 3.1, 5.2e-17,
                       (41, 25, 9, 90), True, 2)
    want = {
        "slot": 17, "sensor_channels": sens, "actuator_channels": acts,
        "commands": [{"actuator": 1, "u": 0.0}, {"actuator": 3, "u": 123456.789}],
        "policy": "sa_aoi+sa_lqr", "fallback": False, "diverged": False,
        "estimate": {"state_cost": 3.1, "estimation_cost": 5.2e-17},
        "timing_us": {"estimator": 41, "policy": 25, "matching": 9, "total": 90},
        "deadline_met": True, "missed_slots": 2,
    }
    assert body == json.dumps(want, separators=(",", ":")).encode()


def test_failing_scheduler_is_answered_by_the_fallback():
    """A policy that raises does not stop the plant (SPEC §5 failure model): the fallback
    answers the slot (counted), the answered slot replays, and the next slot is the
    plant's own policy again."""
    app = make_app(policy="persistent+lqr", seed=4)
    with TestClient(app) as c:
        rng = np.random.default_rng(15)
        rep = step(c, {"slot": 0, "csi": csi_rows(rng, D, L)}).json()
        meas, acks = outcome(rep)
        body = {"slot": 1, "csi": csi_rows(rng, D, L), "measurements": meas, "acks": acks}
        sched = c.app.state.svc.plants.get("default").policy.scheduler
        real = sched.schedule
        sched.schedule = lambda obs: (_ for _ in ()).throw(RuntimeError("boom"))
        r = step(c, body)
        assert r.status_code == 200 and r.json()["fallback"] is True
        assert r.json()["policy"] == "voi+sa_lqr"
        assert step(c, body).content == r.content  # the answered slot replays
        sched.schedule = real
        meas, acks = outcome(r.json())
        nxt = step(c, {"slot": 2, "csi": csi_rows(rng, D, L), "measurements": meas,
                       "acks": acks})
        assert nxt.status_code == 200
        assert nxt.json()["policy"] == "persistent+lqr" and nxt.json()["fallback"] is False
        assert 'wncs_step_errors_total{plant="default",stage="matching"} 1.0' in \
            c.get("/metrics").text


def test_split_equals_wncs_split():
    from service.controller import _split
    from wncs.matching import assign, split

    rng = np.random.default_rng(16)
    for _ in range(20):
        Dm = assign(rng.random((D, L)) * (rng.random((D, L)) > 0.4))
        assert _split(Dm, M) == split(Dm, M)


def test_startup_objects_are_out_of_full_collections():
    """After start-up the long-lived objects are frozen: a full collection does not walk
    them (it took longer than a slot)."""
    import gc

    app = make_app()
    with TestClient(app):
        assert gc.get_freeze_count() > 10_000
