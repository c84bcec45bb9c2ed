"""Stepping plants together (service.controller.step_batch, the HTTP StepBatcher) answers
what stepping them one by one answers."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import ROOT, comparable, csi_rows, make_app, outcome

from service.controller import Plants, step_batch
from service.errors import BadInputError, SlotConflictError
from service.metrics import Metrics
from service.runtime import GCAPolicy, ModelStore
from service.schemas import PlantConfig, StepRequest
from wncs.scenario import load

SCEN = "L5-N5-M5"
SC = load(ROOT / "scenarios" / f"{SCEN}.json")
POLICIES = ["gca", "gca", "gca", "sa_aoi+sa_lqr", "gca"]


def registry():
    plants = Plants(scenarios_dir=ROOT / "scenarios", models_dir=ROOT / "models",
                    model_default="gca-{scenario}.onnx", loss_rates_file="loss_rates.json",
                    models=ModelStore(1), metrics=Metrics())
    for i, pol in enumerate(POLICIES):
        plants.put(f"p{i}", PlantConfig(scenario=SCEN, policy=pol, seed=i))
    return plants


def test_batch_equals_one_by_one():
    """Replies, estimates and scheduler memory of a batch equal those of one-by-one steps,
    with replays, refusals and a plant named twice in the same batch."""
    one, many = registry(), registry()
    assert isinstance(one.get("p0").policy, GCAPolicy), "the shipped actor did not load"
    rng = np.random.default_rng(0)
    last = {}
    n_batched_gca = 0
    for s in range(40):
        items = []
        for i in range(len(POLICIES)):
            pid = f"p{i}"
            meas, acks = outcome(last[pid], value=rng.normal()) if pid in last else ([], [])
            body = {"slot": s, "csi": csi_rows(rng, SC.D, SC.L), "measurements": meas,
                    "acks": acks}
            items.append((pid, body))
        if s == 7:  # p1 out of range (422), p2 an older slot after this one (409 below)
            items[1] = ("p1", {**items[1][1], "acks": [SC.N]})
        if s % 10 == 5 and s > 0:  # p0 replayed: the same slot and body once more
            items.append(("p0", items[0][1]))
        raws = [(pid, json.dumps(b).encode()) for pid, b in items]
        if s == 12:  # p3 older slot
            raws.append(("p3", json.dumps({"slot": 3, "csi": csi_rows(rng, SC.D, SC.L)})
                         .encode()))
        expect = []
        for pid, raw in raws:
            try:
                expect.append(one.get(pid).step(StepRequest.model_validate_json(raw), raw))
            except (BadInputError, SlotConflictError) as e:
                expect.append(e)
        got = step_batch([(many.get(pid), StepRequest.model_validate_json(raw), raw, None)
                          for pid, raw in raws])
        for (pid, _), e, g in zip(raws, expect, got, strict=True):
            if isinstance(e, Exception):
                assert type(g) is type(e) and str(g) == str(e)
                continue
            assert not isinstance(g, Exception), g
            assert g[1] == e[1]
            ge, ee = comparable(g[0]), comparable(e[0])
            assert ge.keys() == ee.keys()
            for k in ee:
                if k == "commands":
                    assert [c["actuator"] for c in ge[k]] == [c["actuator"] for c in ee[k]]
                    np.testing.assert_allclose([c["u"] for c in ge[k]],
                                               [c["u"] for c in ee[k]], rtol=1e-5, atol=1e-6)
                elif k == "estimate":
                    np.testing.assert_allclose(list(ge[k].values()), list(ee[k].values()),
                                               rtol=1e-5)
                else:
                    assert ge[k] == ee[k], (s, pid, k)
            if e[1]:
                last[pid] = ee
        n_batched_gca += sum(1 for pid, _ in items if POLICIES[int(pid[1:])] == "gca")
        for i in range(len(POLICIES)):
            a, b = one.get(f"p{i}").state(), many.get(f"p{i}").state()
            assert a["slot"] == b["slot"] and a["scheduler"] == b["scheduler"]
            np.testing.assert_allclose(a["x_hat"], b["x_hat"], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(a["P"], b["P"], rtol=1e-9, atol=1e-12)
    assert n_batched_gca > 100


def test_batch_with_failing_actor_falls_back_per_plant(monkeypatch):
    """A batched actor run that raises: each plant decides alone, where the fallback answers."""
    plants = registry()
    actor = plants.get("p0").policy.actor
    monkeypatch.setattr(actor, "run", lambda obs: (_ for _ in ()).throw(RuntimeError("boom")))
    rng = np.random.default_rng(1)
    items = []
    for i in range(len(POLICIES)):
        raw = json.dumps({"slot": 0, "csi": csi_rows(rng, SC.D, SC.L)}).encode()
        items.append((plants.get(f"p{i}"), StepRequest.model_validate_json(raw), raw, None))
    got = step_batch(items)
    for i, (body, stepped) in enumerate(got):
        rep = json.loads(body)
        assert stepped
        assert rep["fallback"] is (POLICIES[i] == "gca")
        assert rep["policy"] == ("voi+sa_lqr" if POLICIES[i] == "gca" else POLICIES[i])


@pytest.mark.parametrize("batch", [True, False])
def test_concurrent_http_requests_are_batched_and_answered(batch):
    """Requests of several clients at once all get their own plant's reply (HTTP); with
    batching off every request is stepped alone."""
    app = make_app(slot={"batch": batch})
    n = 8
    with TestClient(app) as client:
        for i in range(n):
            r = client.put(f"/v1/plants/c{i}", json={"scenario": SCEN, "policy": "gca"})
            assert r.status_code in (200, 201), r.text
        rng = np.random.default_rng(2)
        bodies = [{"slot": 0, "csi": csi_rows(rng, SC.D, SC.L)} for _ in range(n)]
        replies: dict[int, dict] = {}

        def go(i):
            r = client.post(f"/v1/plants/c{i}/step", json=bodies[i])
            replies[i] = (r.status_code, r.json())

        threads = [threading.Thread(target=go, args=(i,)) for i in range(n)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        svc = app.state.svc
        for i in range(n):
            status, rep = replies[i]
            assert status == 200 and rep["slot"] == 0
            assert client.get(f"/v1/plants/c{i}/state").json()["slot"] == 0
        count = svc.metrics.batch_size.collect()[0]
        total = {s.name: s.value for s in count.samples}
        assert total["wncs_step_batch_size_count"] >= 1
        assert total["wncs_step_batch_size_sum"] == n
        if not batch:
            assert total["wncs_step_batch_size_count"] == n


@pytest.mark.parametrize("bad", ["token", "plant", "json"])
def test_refusals_in_a_batch_leave_the_others(bad):
    from service.api.step import handle_steps

    app = make_app(security={"token": "t0p"})
    with TestClient(app):
        svc = app.state.svc
        svc.plants.put("q", PlantConfig(scenario=SCEN, policy="gca"))
        rng = np.random.default_rng(3)
        good = json.dumps({"slot": 0, "csi": csi_rows(rng, SC.D, SC.L)}).encode()
        ok = ("q", good, b"Bearer t0p", 0)
        wrong = {"token": ("default", good, b"Bearer nope", 0),
                 "plant": ("nobody", good, b"Bearer t0p", 0),
                 "json": ("default", b"{not json", b"Bearer t0p", 0)}[bad]
        out = handle_steps(svc, [wrong, ok])
        assert out[0][0] == {"token": 401, "plant": 404, "json": 422}[bad]
        assert out[1][0] == 200 and json.loads(out[1][1])["slot"] == 0
