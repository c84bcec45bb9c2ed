"""The actor through IOBinding (service.runtime.OnnxActor): buffers per batch size, outputs
fresh per call, each plant of a batch its own rows, the plant-by-plant feed (PlantRows);
InprocService's body and reply reading."""

from __future__ import annotations

import json

import numpy as np
import pytest
from pydantic import ValidationError
from service_helpers import ROOT, comparable, csi_rows, outcome

from service.controller import Plants, step_batch
from service.inproc import InprocService
from service.metrics import Metrics
from service.runtime import GCAPolicy, ModelStore, OnnxActor, PlantRows
from service.schemas import PlantConfig, StepRequest
from wncs.policies import Observation
from wncs.scenario import load

SCEN = "L5-N5-M5"
SC = load(ROOT / "scenarios" / f"{SCEN}.json")


@pytest.fixture(scope="module")
def actor():
    return OnnxActor(ROOT / "models" / f"gca-{SCEN}.onnx", SC)


def observation(rng, B):
    L = rng.normal(size=(B, SC.K, SC.K))
    return Observation(
        t=np.arange(B), x_hat=rng.normal(size=(B, SC.K)),
        P=L @ L.transpose(0, 2, 1) + np.eye(SC.K), u_prev=rng.normal(size=(B, SC.N)),
        csi=10.0 ** rng.integers(-10, 0, size=(B, SC.D, SC.L)).astype(float),
        aoi=rng.integers(0, 20, size=(B, SC.D)))


def plain(actor, obs):
    """The same graph through session.run on fresh float32 feeds (no binding)."""
    feeds = {"x_hat": obs.x_hat, "P": obs.P, "u_prev": obs.u_prev, "csi": obs.csi}
    if actor.has_aoi:
        feeds["aoi"] = obs.aoi
    a_com, a_ctrl = actor.session.run(["a_com", "a_ctrl"],
                                      {k: v.astype(np.float32) for k, v in feeds.items()})
    return a_com.astype(np.float64), a_ctrl.astype(np.float64)


# ------------------------------------------------------------------ plant by plant
# The actor fed plant by plant (PlantRows, as step_batch feeds it): the same outputs, bit
# for bit, as the stacked Observation of the same plants and as session.run on fresh
# float32 feeds, for every batch size and after other sizes.
def plants(rng, B):
    """B plants' (x_hat, P, u_prev, csi, aoi), each array of its own (as the controllers
    hold them), float64 and int64."""
    out = []
    for _ in range(B):
        L = rng.normal(size=(SC.K, SC.K))
        out.append((rng.normal(size=SC.K), L @ L.T + np.eye(SC.K), rng.normal(size=SC.N),
                    10.0 ** rng.uniform(-10, 0, size=(SC.D, SC.L)),
                    rng.integers(0, 20, size=SC.D)))
    return out


def stacked(rows):
    x, P, u, G, a = (np.stack(c) for c in zip(*rows, strict=True))
    return Observation(t=np.arange(len(rows)), x_hat=x, P=P, u_prev=u, csi=G, aoi=a)


def test_rows_equal_the_stacked_observation_bit_for_bit(actor):
    rng = np.random.default_rng(7)
    for B in [1, 3, 2, 9, 3, 1, 17, 5]:  # sizes again after others: buffers reused
        rows = plants(rng, B)
        r_com, r_ctrl = actor.run(PlantRows(rows))
        o_com, o_ctrl = actor.run(stacked(rows))
        assert r_com.shape == (B, SC.D, SC.L) and r_ctrl.shape == (B, SC.N)
        np.testing.assert_array_equal(r_com, o_com)
        np.testing.assert_array_equal(r_ctrl, o_ctrl)
        # and what onnxruntime answers on float32 feeds made apart from both
        p_com, p_ctrl = plain(actor, stacked(rows))
        np.testing.assert_array_equal(r_com, p_com)
        np.testing.assert_array_equal(r_ctrl, p_ctrl)


def test_rows_of_other_plants_leave_nothing_behind(actor):
    """A row written for a plant is that plant's only: a batch after a different one of
    the same size answers as that batch alone would (fresh buffers: one at a time)."""
    rng = np.random.default_rng(8)
    a, b = plants(rng, 4), plants(rng, 4)
    alone = [actor.run(PlantRows([r])) for r in b]
    actor.run(PlantRows(a))
    com, ctrl = actor.run(PlantRows(b))
    for k, (c1, u1) in enumerate(alone):
        np.testing.assert_allclose(com[k], c1[0], rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(ctrl[k], u1[0], rtol=1e-5, atol=1e-6)


def test_rows_of_the_wrong_shape_are_refused(actor):
    rng = np.random.default_rng(9)
    rows = plants(rng, 2)
    rows[1] = (rows[1][0][:-1], *rows[1][1:])  # x_hat one entry short
    with pytest.raises(ValueError):
        actor.run(PlantRows(rows))


def test_bound_run_equals_session_run_for_any_batch_size(actor):
    """Each call, whatever B came before, answers what session.run answers on its inputs."""
    rng = np.random.default_rng(0)
    for B in (1, 3, 1, 2, 3, 1, 7, 2, 1):
        obs = observation(rng, B)
        a_com, a_ctrl = actor.run(obs)
        r_com, r_ctrl = plain(actor, obs)
        assert a_com.shape == (B, SC.D, SC.L) and a_ctrl.shape == (B, SC.N)
        assert a_com.dtype == np.float64 and a_ctrl.dtype == np.float64
        np.testing.assert_array_equal(a_com, r_com)
        np.testing.assert_array_equal(a_ctrl, r_ctrl)


def test_outputs_are_fresh_per_call(actor):
    """What a caller keeps is not overwritten by the next call of the same size."""
    rng = np.random.default_rng(1)
    for B in (1, 4):
        o1, o2 = observation(rng, B), observation(rng, B)
        c1, u1 = actor.run(o1)
        kept = c1.copy(), u1.copy()
        c2, u2 = actor.run(o2)
        assert not np.array_equal(c1, c2) and not np.array_equal(u1, u2)
        np.testing.assert_array_equal(c1, kept[0])
        np.testing.assert_array_equal(u1, kept[1])
        for a in (c1, u1):
            for b in (c2, u2):
                assert not np.shares_memory(a, b)


def test_batch_sizes_kept_are_bounded(actor):
    rng = np.random.default_rng(2)
    for B in range(2, 2 + 20):
        actor.run(observation(rng, B))
    assert 1 in actor._binds and len(actor._binds) <= 17
    obs = observation(rng, 1)
    np.testing.assert_array_equal(actor.run(obs)[0], plain(actor, obs)[0])


def test_non_finite_output_raises(actor, monkeypatch):
    obs = observation(np.random.default_rng(3), 2)
    actor.run(obs)  # bound
    run = actor.session.run_with_iobinding

    def poisoned(io):
        run(io)
        actor._binds[2].out[5] = np.nan

    monkeypatch.setattr(actor.session, "run_with_iobinding", poisoned)
    with pytest.raises(Exception, match="not finite"):
        actor.run(obs)


def registry(seeds):
    plants = Plants(scenarios_dir=ROOT / "scenarios", models_dir=ROOT / "models",
                    model_default="gca-{scenario}.onnx", loss_rates_file="loss_rates.json",
                    models=ModelStore(1), metrics=Metrics())
    for i, seed in enumerate(seeds):
        plants.put(f"p{i}", PlantConfig(scenario=SCEN, policy="gca", seed=seed))
    return plants


def test_two_plants_in_a_batch_get_their_own_actor_rows(monkeypatch):
    """Two plants stepped together and one by one: the rows each plant decided on are what
    the actor answers on that plant's own observation alone, still after later runs, and
    the replies are those of the one-by-one steps."""
    one, many = registry([3, 4]), registry([3, 4])
    assert all(isinstance(many.get(p).policy, GCAPolicy) for p in ("p0", "p1"))
    actor = many.get("p0").policy.actor
    assert many.get("p1").policy.actor is actor  # one session: one batched run
    seen = []
    for pid in ("p0", "p1"):
        ctl = many.get(pid)
        decide_actor = ctl.decide_actor

        def record(op, a_com, a_ctrl, *args, _pid=pid, _f=decide_actor, **kw):
            seen.append((_pid, op.observation(), a_com, a_ctrl))
            return _f(op, a_com, a_ctrl, *args, **kw)

        monkeypatch.setattr(ctl, "decide_actor", record)
    rng = np.random.default_rng(5)
    last: dict = {}
    n_distinct = 0
    for s in range(12):
        raws = []
        for pid in ("p0", "p1"):
            meas, acks = outcome(last[pid], value=rng.normal()) if pid in last else ([], [])
            raws.append((pid, json.dumps({"slot": s, "csi": csi_rows(rng, SC.D, SC.L),
                                          "measurements": meas, "acks": acks}).encode()))
        seen.clear()
        got = step_batch([(many.get(pid), StepRequest.model_validate_json(raw), raw, None)
                          for pid, raw in raws])
        assert [p for p, *_ in seen] == ["p0", "p1"]
        for _pid, obs, a_com, a_ctrl in seen:  # after the batch and each other's rows
            r_com, r_ctrl = actor.run(obs)
            np.testing.assert_allclose(a_com, r_com[0], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(a_ctrl, r_ctrl[0], rtol=1e-5, atol=1e-6)
        n_distinct += not np.allclose(seen[0][2], seen[1][2])
        for (pid, raw), g in zip(raws, got, strict=True):
            e = one.get(pid).step(StepRequest.model_validate_json(raw), raw)
            ge, ee = comparable(g[0]), comparable(e[0])
            assert not ge["fallback"]
            assert ge["sensor_channels"] == ee["sensor_channels"]
            assert ge["actuator_channels"] == ee["actuator_channels"]
            np.testing.assert_allclose([c["u"] for c in ge["commands"]],
                                       [c["u"] for c in ee["commands"]], rtol=1e-5, atol=1e-6)
            last[pid] = ee
    assert n_distinct >= 10  # the two plants' rows differ: a swap or a shared row would show


def test_inproc_reads_bodies_as_the_fronts_do():
    """Replies equal the controller's JSON decoded by json; refused bodies raise pydantic's
    ValidationError with the errors StepRequest names (the 422's)."""
    svc, ref = InprocService(), registry([7])
    svc.create("p0", {"scenario": SCEN, "policy": "gca", "seed": 7})
    rng = np.random.default_rng(8)
    rep = None
    for s in range(6):
        meas, acks = outcome(rep) if rep else ([], [])
        body = {"slot": s, "csi": csi_rows(rng, SC.D, SC.L), "measurements": meas,
                "acks": acks}
        rep = svc.step("p0", body)
        want = json.loads(ref.get("p0").step(StepRequest.model_validate(body))[0])
        for r in (rep, want):
            r.pop("timing_us"), r.pop("deadline_met")
        assert rep == want
    bad = [{"slot": 6, "csi": [[1e-3] * SC.L] * SC.D, "extra": 1},
           {"slot": -1, "csi": [[1e-3] * SC.L] * SC.D},
           {"slot": 6, "csi": [[float("nan")] * SC.L] * SC.D},
           {"slot": "6", "csi": [[1e-3] * SC.L] * SC.D},
           {"slot": 6, "csi": [[1e-3] * SC.L] * SC.D, "measurements": [{"sensor": 0}]}]
    for body in bad:
        with pytest.raises(ValidationError) as got:
            svc.step("p0", body)
        with pytest.raises(ValidationError) as want:
            StepRequest.model_validate(body)
        assert got.value.errors() == want.value.errors()
    # a spelling msgspec refuses and pydantic takes: an index written 0.0
    meas, acks = outcome(rep)
    body = {"slot": 6, "csi": csi_rows(rng, SC.D, SC.L),
            "measurements": [{**m, "sensor": float(m["sensor"])} for m in meas], "acks": acks}
    assert svc.step("p0", body)["slot"] == 6
