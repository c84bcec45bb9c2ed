"""The HTTP batching window (service.api.step.StepBatcher, ``slot.batch_window``): requests
within the window share a batch, none waits past its share of its plant's budget, and the
replies are those without the window."""

from __future__ import annotations

import asyncio
import json
import threading

import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import ROOT, comparable, csi_rows, make_app, outcome

from service.api import step as step_api
from service.api.step import MAX_BATCH, StepBatcher
from service.schemas import PlantConfig
from wncs.scenario import load

SCEN = "L5-N5-M5"
SC = load(ROOT / "scenarios" / f"{SCEN}.json")
BUDGET_MS = 60_000.0  # a window of seconds (with the cap lifted, below)


def batches(svc) -> tuple[float, float]:
    """(requests, batches) counted by wncs_step_batch_size so far."""
    fam = svc.metrics.batch_size.collect()[0]
    total = {s.name: s.value for s in fam.samples}
    return total["wncs_step_batch_size_sum"], total["wncs_step_batch_size_count"]


def body(rng, s=0) -> bytes:
    return json.dumps({"slot": s, "csi": csi_rows(rng, SC.D, SC.L)}).encode()


@pytest.fixture
def svc(monkeypatch):
    """Services of a started app with plants a, b, c of a long budget (beside default); no
    cap on the wait, so that nothing here runs because its window ended."""
    monkeypatch.setattr(step_api, "MAX_WAIT_NS", 10**15)
    app = make_app(slot={"batch_window": 0.1})
    with TestClient(app):
        s = app.state.svc
        for pid in "abc":
            s.plants.put(pid, PlantConfig(scenario=SCEN, policy="gca", seed=1,
                                          slot_ms=BUDGET_MS))
        yield s


async def settle():
    for _ in range(5):
        await asyncio.sleep(0)


def batcher(svc, active="abc") -> StepBatcher:
    """A batcher that has just seen a step of each plant of ``active`` (they may join)."""
    b = StepBatcher(svc)
    b._last.update({pid: b.clock() for pid in active})
    return b


def fire(b: StepBatcher) -> None:
    """What the open batch's timer does when it comes due."""
    b._timer.cancel()
    b._run()


def test_requests_within_the_window_share_one_batch(svc):
    rng = np.random.default_rng(0)

    async def go():
        b = batcher(svc)
        loop = asyncio.get_running_loop()
        raws = [body(rng), body(rng)]
        t0 = b.clock()
        tasks = [asyncio.create_task(b.step(pid, raw, None, t0))
                 for pid, raw in zip("ab", raws, strict=True)]
        await settle()
        assert not any(t.done() for t in tasks)  # waiting in the open batch
        assert batches(svc) == (0, 0)
        # due at the first request's receipt + its share of its plant's budget, no later
        window_s = 0.1 * BUDGET_MS / 1e3
        assert b._timer.when() - loop.time() <= window_s
        assert b._close_ns - t0 <= window_s * 1e9
        fire(b)
        return [await t for t in tasks]

    out = asyncio.run(go())
    assert [st for st, _, _ in out] == [200, 200]
    assert [json.loads(r)["slot"] for _, r, _ in out] == [0, 0]
    assert batches(svc) == (2, 1)


def test_a_lone_request_is_answered_when_its_window_ends(svc):
    """The timer is set for the request's own share of its plant's budget; the batch runs on
    it and on nothing else (no request joins)."""
    rng = np.random.default_rng(1)
    svc.plants.put("short", PlantConfig(scenario=SCEN, policy="gca", slot_ms=BUDGET_MS / 2))

    async def go():
        b = batcher(svc)
        loop = asyncio.get_running_loop()
        t = asyncio.create_task(b.step("a", body(rng), None, b.clock()))
        await settle()
        first = b._close_ns
        assert not t.done() and b._timer.when() - loop.time() <= 0.1 * BUDGET_MS / 1e3
        # a plant of a shorter budget pulls the batch forward to its own window
        t_short = b.clock()
        u = asyncio.create_task(b.step("short", body(rng), None, t_short))
        await settle()
        assert b._close_ns < first and b._close_ns <= t_short + 0.1 * BUDGET_MS / 2 * 1e6
        assert not (t.done() or u.done())
        fire(b)
        return await asyncio.gather(t, u)

    out = asyncio.run(go())
    assert [st for st, _, _ in out] == [200, 200]
    assert batches(svc) == (2, 1)


def test_the_batch_runs_at_once_when_no_other_plant_can_join(svc):
    """Every active plant in the batch (default, never stepped, is not waited for): it runs
    without waiting for the timer; so do a lone plant's request, a request after the
    others have been idle for two of their budgets, and a request for an unknown plant."""
    rng = np.random.default_rng(2)

    async def go():
        b = batcher(svc)
        tasks = [asyncio.create_task(b.step(pid, body(rng), None, b.clock()))
                 for pid in "abc"]
        out = await asyncio.wait_for(asyncio.gather(*tasks), 30)
        lone = StepBatcher(svc)  # nothing seen yet: no plant is due
        out.append(await asyncio.wait_for(lone.step("a", body(rng, 1), None, lone.clock()), 30))
        idle = StepBatcher(svc)
        idle._last.update({pid: idle.clock() - int(2.01e6 * BUDGET_MS) for pid in "ac"})
        out.append(await asyncio.wait_for(idle.step("b", body(rng, 1), None, idle.clock()), 30))
        assert idle._last.keys() == {"b"}  # the idle ones forgotten
        ghost = await asyncio.wait_for(b.step("ghost", body(rng), None, b.clock()), 30)
        return out, ghost

    out, ghost = asyncio.run(go())
    assert [st for st, _, _ in out] == [200] * 5
    assert batches(svc) == (5, 3)
    assert ghost[0] == 404


def test_a_full_batch_runs_at_once(svc, monkeypatch):
    monkeypatch.setattr(step_api, "MAX_BATCH", 2)
    rng = np.random.default_rng(3)

    async def go():
        b = batcher(svc)
        tasks = [asyncio.create_task(b.step(pid, body(rng), None, b.clock())) for pid in "ab"]
        out = await asyncio.wait_for(asyncio.gather(*tasks), 30)
        c = asyncio.create_task(b.step("c", body(rng), None, b.clock()))
        await settle()
        assert not c.done()  # the next batch is open, waiting
        fire(b)
        return [*out, await c]

    out = asyncio.run(go())
    assert [st for st, _, _ in out] == [200] * 3
    assert batches(svc) == (3, 2)
    assert MAX_BATCH == 16


def test_window_zero_is_one_loop_iteration(svc):
    """Window 0: no timer; the requests of one iteration run as one batch at the next."""
    svc.settings.slot.batch_window = 0.0
    rng = np.random.default_rng(4)

    async def go():
        b = batcher(svc)
        tasks = [asyncio.create_task(b.step(pid, body(rng), None, b.clock())) for pid in "ab"]
        out = await asyncio.wait_for(asyncio.gather(*tasks), 30)
        assert b._close_ns is None
        later = await asyncio.wait_for(b.step("c", body(rng), None, b.clock()), 30)
        return [*out, later]

    out = asyncio.run(go())
    assert [st for st, _, _ in out] == [200] * 3
    assert batches(svc) == (3, 2)


def test_a_failing_batch_and_a_cancelled_client_leave_no_one_waiting(svc, monkeypatch):
    rng = np.random.default_rng(5)

    def boom(*_a, **_k):
        raise RuntimeError("boom")

    async def go():
        b = batcher(svc)
        gone = asyncio.create_task(b.step("a", body(rng), None, b.clock()))
        stays = asyncio.create_task(b.step("b", body(rng), None, b.clock()))
        await settle()
        gone.cancel()
        await settle()
        fire(b)  # the cancelled request is still stepped (its slot is committed)
        ok = await stays
        monkeypatch.setattr(step_api, "handle_steps", boom)
        t = asyncio.create_task(b.step("c", body(rng), None, b.clock()))
        await settle()
        fire(b)
        return ok, await asyncio.wait_for(t, 30)

    ok, failed = asyncio.run(go())
    assert ok[0] == 200 and failed[0] == 500
    assert json.loads(failed[1]) == {"detail": "internal error"}
    assert svc.plants.get("a").state()["slot"] == 0


def run_plants(window: float, n_plants=4, slots=12):
    """Replies of ``n_plants`` gca plants stepped over HTTP, each slot's requests sent at
    once from threads, with the measurements and ACKs their previous reply scheduled."""
    app = make_app(slot={"batch_window": window})
    out: dict[str, list] = {}
    with TestClient(app) as client:
        ids = [f"w{i}" for i in range(n_plants)]
        for i, pid in enumerate(ids):
            r = client.put(f"/v1/plants/{pid}", json={"scenario": SCEN, "policy": "gca",
                                                      "seed": i})
            assert r.status_code in (200, 201), r.text
        rng = np.random.default_rng(6)
        last: dict[str, dict] = {}
        for s in range(slots):
            bodies = {}
            for pid in ids:
                meas, acks = outcome(last[pid], value=rng.normal()) if pid in last else ([], [])
                bodies[pid] = {"slot": s, "csi": csi_rows(rng, SC.D, SC.L),
                               "measurements": meas, "acks": acks}
            got: dict[str, bytes] = {}

            def post(pid, bodies=bodies, got=got):
                r = client.post(f"/v1/plants/{pid}/step", json=bodies[pid])
                assert r.status_code == 200, r.text
                got[pid] = r.content

            threads = [threading.Thread(target=post, args=(pid,)) for pid in ids]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
            for pid in ids:
                last[pid] = comparable(got[pid])
                out.setdefault(pid, []).append(last[pid])
        n, count = batches(app.state.svc)
    return out, n, count


def test_replies_equal_with_and_without_the_window():
    """Same seeds, same requests: the same trajectory (the actor's float32 rounding apart,
    B = 1 against a batch)."""
    plain, n0, c0 = run_plants(0.0)
    windowed, n1, c1 = run_plants(0.5)
    assert n0 == n1 == 4 * 12 and c0 >= 1 and c1 >= 1
    for pid, reps in plain.items():
        for a, b in zip(reps, windowed[pid], strict=True):
            assert a.keys() == b.keys()
            for k in a:
                if k == "commands":
                    assert [c["actuator"] for c in a[k]] == [c["actuator"] for c in b[k]]
                    np.testing.assert_allclose([c["u"] for c in a[k]], [c["u"] for c in b[k]],
                                               rtol=1e-5, atol=1e-6)
                elif k == "estimate":
                    np.testing.assert_allclose(list(a[k].values()), list(b[k].values()),
                                               rtol=1e-5)
                else:
                    assert a[k] == b[k], (pid, k)


def test_no_request_waits_past_the_cap(svc, monkeypatch):
    """A plant of a budget of hours: its request waits MAX_WAIT_NS, not a share of it."""
    monkeypatch.setattr(step_api, "MAX_WAIT_NS", 2_000_000)
    svc.plants.put("slow", PlantConfig(scenario=SCEN, policy="gca", slot_ms=1e10))
    rng = np.random.default_rng(7)

    async def go():
        b = batcher(svc)
        t_recv = b.clock()
        t = asyncio.create_task(b.step("slow", body(rng), None, t_recv))
        await asyncio.sleep(0)
        assert b._close_ns == t_recv + 2_000_000
        return await asyncio.wait_for(t, 30)  # the real 2 ms timer

    assert asyncio.run(go())[0] == 200
    assert batches(svc) == (1, 1)
