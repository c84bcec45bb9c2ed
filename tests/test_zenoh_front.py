"""The zenoh front with two sessions over tcp/127.0.0.1 (multicast scouting off)."""

from __future__ import annotations

import asyncio
import collections
import json
import queue
import time

import numpy as np
from service_helpers import comparable, csi_rows, outcome

D, L, M, N = 10, 5, 5, 5


def _query(session, plant, body: bytes):
    replies = list(session.get(f"wncs/{plant}/step", payload=body, timeout=5.0))
    assert len(replies) == 1
    r = replies[0]
    if r.ok is not None:
        return 200, r.ok.payload.to_bytes()
    err = json.loads(r.err.payload.to_bytes())
    return err["status"], err["detail"]


def test_queryable_step_matches_http_contract(front):
    client, session = front
    rng = np.random.default_rng(0)
    body = json.dumps({"slot": 4, "csi": csi_rows(rng, D, L)}).encode()
    status, reply = _query(session, "default", body)
    assert status == 200
    rep = json.loads(reply)
    assert rep["slot"] == 4 and rep["policy"] == "aoi_greedy+lqr"
    assert _query(session, "default", body) == (200, reply)  # replay, identical bytes
    other = json.dumps({"slot": 4, "csi": csi_rows(rng, D, L)}).encode()
    assert _query(session, "default", other)[0] == 409
    status, detail = _query(session, "default", b'{"slot": 5, "csi": [[1e-7]]}')
    assert status == 422 and detail[0]["loc"] == ["body", "csi"]
    assert _query(session, "ghost", body)[0] == 404
    assert client.get("/v1/plants/default/state").json()["last_reply"] == rep
    assert client.get("/readyz").json()["zenoh"] is True


def test_pubsub_slots_match_http_twin(front):
    client, session = front
    client.put("/v1/plants/twin", json={"policy": "aoi_greedy+lqr"})
    schedules: queue.Queue = queue.Queue()
    cmds: queue.Queue = queue.Queue()
    subs = [
        session.declare_subscriber("wncs/default/schedule",
                                   lambda s: schedules.put(s.payload.to_bytes())),
        session.declare_subscriber("wncs/default/actuator/*/cmd",
                                   lambda s: cmds.put((str(s.key_expr),
                                                       json.loads(s.payload.to_bytes())))),
    ]
    time.sleep(0.3)  # subscriptions propagate to the service's session
    rng = np.random.default_rng(1)
    rep = None
    for s in range(6):
        csi = csi_rows(rng, D, L, -8, 0)
        meas, acks = outcome(rep, lambda kind, i: i != 1) if rep else ([], [])
        if rep is not None:
            for mm in meas:
                session.put(f"wncs/default/sensor/{mm['sensor']}",
                            json.dumps({"slot": s - 1, "value": mm["value"]}))
            for n in acks:
                session.put(f"wncs/default/ack/{n}", json.dumps({"slot": s - 1}))
            if meas:  # a duplicate, a late and a malformed packet: dropped, counted
                session.put(f"wncs/default/sensor/{meas[0]['sensor']}",
                            json.dumps({"slot": s - 1, "value": 9.0}))
                session.put(f"wncs/default/sensor/{meas[0]['sensor']}",
                            json.dumps({"slot": s - 2, "value": 9.0}))
                session.put("wncs/default/sensor/0", b"not json")
        session.put("wncs/default/csi", json.dumps({"slot": s, "csi": csi}))
        got = schedules.get(timeout=5)
        rep = json.loads(got)
        twin = client.post("/v1/plants/twin/step",
                           json={"slot": s, "csi": csi, "measurements": meas, "acks": acks})
        strip = ("timing_us", "deadline_met")
        assert {k: v for k, v in rep.items() if k not in strip} == {
            k: v for k, v in twin.json().items() if k not in strip}
        want = {(f"wncs/default/actuator/{c['actuator']}/cmd", s, c["u"])
                for c in rep["commands"]}
        have = set()
        for _ in range(len(want)):
            key, cmd = cmds.get(timeout=5)
            have.add((key, cmd["slot"], cmd["u"]))
        assert have == want  # floats read back exactly
    a = client.get("/v1/plants/default/state").json()
    b = client.get("/v1/plants/twin/state").json()
    for k in ("slot", "x_hat", "P", "u_prev", "scheduler"):
        assert a[k] == b[k], k
    # a CSI for a closed slot is late, a repeat of the open one a duplicate
    session.put("wncs/default/csi", json.dumps({"slot": 2, "csi": csi}))
    session.put("wncs/default/csi", json.dumps({"slot": 5, "csi": csi}))
    session.put("wncs/ghost/csi", json.dumps({"slot": 5, "csi": csi}))
    time.sleep(0.3)
    for sub in subs:
        sub.undeclare()
    text = client.get("/metrics").text
    late = _metric(text, 'wncs_zenoh_dropped_total{plant="default",reason="late"}')
    dup = _metric(text, 'wncs_zenoh_dropped_total{plant="default",reason="duplicate"}')
    bad = _metric(text, 'wncs_zenoh_dropped_total{plant="default",reason="malformed"}')
    assert late >= 4 and dup >= 5 and bad >= 4
    assert _metric(text, 'wncs_zenoh_dropped_total{plant="?",reason="unknown_plant"}') == 1
    assert client.get("/v1/plants/default/state").json()["slot"] == 5


def _metric(text, name):
    for line in text.splitlines():
        if line.startswith(name):
            return float(line.split()[-1])
    return 0.0


def _schedules(session, plant):
    """A queue of the plant's published schedules (parsed) and its subscriber, declared."""
    schedules: queue.Queue = queue.Queue()
    sub = session.declare_subscriber(f"wncs/{plant}/schedule",
                                     lambda s: schedules.put(json.loads(s.payload.to_bytes())))
    time.sleep(0.3)  # the subscription propagates to the service's session
    return schedules, sub


def test_pubsub_gap_and_unscheduled_packets(front):
    client, session = front
    schedules, sub = _schedules(session, "default")
    rng = np.random.default_rng(2)
    session.put("wncs/default/csi", json.dumps({"slot": 1, "csi": csi_rows(rng, D, L)}))
    rep = schedules.get(timeout=5)
    idle = [n for n, ch in enumerate(rep["actuator_channels"]) if ch is None]
    busy = [m for m, ch in enumerate(rep["sensor_channels"]) if ch is not None]
    session.put(f"wncs/default/ack/{idle[0]}", json.dumps({"slot": 1}))
    session.put(f"wncs/default/sensor/{busy[0]}", json.dumps({"slot": 1, "value": 1.0}))
    # slot 2 never opens: slot 1's packet waits in vain and is dropped as late
    session.put("wncs/default/csi", json.dumps({"slot": 3, "csi": csi_rows(rng, D, L)}))
    rep = schedules.get(timeout=5)
    sub.undeclare()
    assert rep["slot"] == 3 and rep["missed_slots"] == 1
    st = client.get("/v1/plants/default/state").json()
    assert st["slot"] == 3 and st["t"] == 2
    text = client.get("/metrics").text
    assert _metric(text, 'wncs_zenoh_dropped_total{plant="default",reason="unscheduled"}') == 1
    assert _metric(text, 'wncs_zenoh_dropped_total{plant="default",reason="late"}') == 1


def test_callbacks_only_enqueue_and_wake_the_slot_task_once_per_batch():
    """Messages that come while the slot task has not run yet share one wake-up; a full
    queue refuses (and the slot task counts) the overflow."""
    from service.config import ZenohSettings
    from service.zenoh_front import ZenohFront

    class Loop:
        calls = 0

        def call_soon_threadsafe(self, fn, *args):
            Loop.calls += 1

    front = ZenohFront(ZenohSettings(enabled=True, queue_size=3), services=None)
    front._loop = Loop()
    front._wake = asyncio.Event()
    for m in range(4):
        front._hand_over(("sample", f"wncs/p/sensor/{m}", b"{}", None, 0))
    assert Loop.calls == 1
    assert [item[1] for item in front._inbox] == [f"wncs/p/sensor/{m}" for m in range(3)]
    assert front._overflow == {"p": 1}


def test_the_inbox_is_bounded_per_plant_in_messages_and_bytes():
    """A flood of one plant's keys fills its share of the inbox, not the inbox: another
    plant's messages are still queued; a flood of made-up plant names, or of payloads over
    the body limit, adds bounded counts; the drain takes the counts and frees the shares."""
    import types

    from service.config import ZenohSettings
    from service.zenoh_front import _TALLIED, ZenohFront

    class Loop:
        def call_soon_threadsafe(self, fn, *args):
            pass

    svc = types.SimpleNamespace(settings=types.SimpleNamespace(
        security=types.SimpleNamespace(max_body_bytes=1024),
        slot=types.SimpleNamespace(batch_window=0.0)))
    front = ZenohFront(ZenohSettings(enabled=True, queue_size=500, plant_queue_size=100,
                                     queue_bytes=20_000), services=svc)
    front._loop, front._wake = Loop(), asyncio.Event()
    for k in range(100_000):
        front._hand_over(("sample", f"wncs/flood/sensor/{k % 5}", b"x" * 10, None, 0))
    front._hand_over(("sample", "wncs/other/csi", b"{}", None, 0))
    front._hand_over(("query", "wncs/other/step", b"{}", None, 0))
    assert [i[1] for i in front._inbox].count("wncs/other/csi") == 1
    assert len(front._inbox) == 102 and front._overflow == {"flood": 100_000 - 100}
    for k in range(10_000):  # made-up plants: one message each fits, their counts stay few
        front._hand_over(("sample", f"wncs/made-up-{k}/csi", b"y" * 50, None, 0))
    assert len(front._inbox) <= 500 and front._queued_bytes <= 20_000
    assert len(front._overflow) <= _TALLIED + 1 and "?" in front._overflow
    front._hand_over(("sample", "wncs/other/uplink", b"z" * 1025, None, 0))  # over the limit
    assert front._oversize == {"other": 1}
    # the drain: every refusal counted once, by plant and reason, the shares free again
    accepted, dropped = len(front._inbox), []
    front._drop = lambda plant, reason, n=1: dropped.append((plant, reason, n))
    front._drain = lambda items: None
    front._wake.set()
    task_loop = asyncio.new_event_loop()
    try:
        task = task_loop.create_task(front._slot_task())
        task_loop.run_until_complete(asyncio.sleep(0.05))
        task.cancel()
    finally:
        task_loop.close()
    assert ("flood", "overflow", 100_000 - 100) in dropped and ("other", "malformed", 1) in dropped
    assert sum(n for _, _, n in dropped) == 100_000 + 2 + 10_000 + 1 - accepted
    assert front._inbox == collections.deque() and front._queued == {}
    assert front._queued_bytes == 0 and front._overflow == {} and front._oversize == {}


def test_command_payload_is_what_json_writes():
    from service.zenoh_front import _cmd

    for u in (-2.7, 0.1 + 0.2, 1e-300, 5e20, np.float64(3.25), 0.0, float("inf")):
        assert _cmd(17, u) == json.dumps({"slot": 17, "u": float(u)}).encode()


def test_drain_steps_the_closed_slots_together_and_keeps_each_plants_order():
    """One drain with the CSI of four gca plants: one batch, the replies of one-by-one steps;
    a packet that comes after its plant's CSI in the same drain is late, as it would be
    one message at a time."""
    from service.app import build_services
    from service.config import Settings
    from service.schemas import PlantConfig, StepRequest
    from service.zenoh_front import ZenohFront

    def services():
        svc = build_services(Settings())
        for i in range(4):
            svc.plants.put(f"g{i}", PlantConfig(scenario="L5-N5-M5", policy="gca"))
        return svc

    svc, ref = services(), services()
    fr = ZenohFront(svc.settings.zenoh, svc)
    published = []
    fr._publish = lambda key, payload: published.append((key, payload))
    rng = np.random.default_rng(5)
    t = time.perf_counter_ns()

    last = {}
    for s in range(3):
        items, bodies = [], {}
        for i in range(4):
            p = f"g{i}"
            meas, acks = outcome(last[p]) if p in last else ([], [])
            for m in meas:
                items.append(("sample", f"wncs/{p}/sensor/{m['sensor']}",
                              json.dumps({"slot": s - 1, "value": m["value"]}).encode(), None, t))
            for n in acks:
                items.append(("sample", f"wncs/{p}/ack/{n}",
                              json.dumps({"slot": s - 1}).encode(), None, t))
            csi = csi_rows(rng, D, L)
            items.append(("sample", f"wncs/{p}/csi", json.dumps({"slot": s, "csi": csi})
                          .encode(), None, t))
            bodies[p] = {"slot": s, "csi": csi, "measurements": meas, "acks": acks}
        late = None
        if s == 2:  # g0's sensor packet of slot 1 again, after g0's CSI of slot 2: late
            late = ("sample", "wncs/g0/sensor/0", json.dumps({"slot": 1, "value": 0.5})
                    .encode(), None, t)
            items.insert(items.index(next(x for x in items if x[1] == "wncs/g0/csi")) + 1,
                         late)
        published.clear()
        before = svc.metrics.batch_size.collect()[0].samples
        fr._drain(items)
        after = svc.metrics.batch_size.collect()[0].samples
        n_batches = ({x.name: x.value for x in after}["wncs_step_batch_size_count"]
                     - {x.name: x.value for x in before}["wncs_step_batch_size_count"])
        assert n_batches == (2 if late else 1)  # the late packet splits the drain once
        schedules = {k.split("/")[1]: v for k, v in published if k.endswith("/schedule")}
        assert sorted(schedules) == [f"g{i}" for i in range(4)]
        for p, body in bodies.items():
            raw = json.dumps(body).encode()
            want, _ = ref.plants.get(p).step(StepRequest.model_validate_json(raw), raw)
            got = comparable(schedules[p])
            assert got["sensor_channels"] == comparable(want)["sensor_channels"]
            assert got["actuator_channels"] == comparable(want)["actuator_channels"]
            last[p] = got
        if late:
            dropped = {(x.labels["plant"], x.labels["reason"]): x.value
                       for x in svc.metrics.zenoh_dropped.collect()[0].samples
                       if x.name.endswith("_total")}
            assert dropped.get(("g0", "late")) == 1


def test_a_deleted_plant_is_unknown_to_the_zenoh_front(front):
    """After DELETE, the plant's publishers are gone and its messages are dropped as for an
    unknown plant; a plant made again under the same id starts from its first slot."""
    client, session = front
    client.put("/v1/plants/temp", json={"policy": "aoi_greedy+lqr"})
    schedules, sub = _schedules(session, "temp")
    rng = np.random.default_rng(3)
    session.put("wncs/temp/csi", json.dumps({"slot": 0, "csi": csi_rows(rng, D, L)}))
    assert schedules.get(timeout=5)["slot"] == 0
    front_ = client.app.state.svc.zenoh
    assert any(k.startswith("wncs/temp/") for k in front_._pub)
    assert client.delete("/v1/plants/temp").status_code == 204
    assert not any(k.startswith("wncs/temp/") for k in front_._pub)
    assert "temp" not in front_._pending
    session.put("wncs/temp/csi", json.dumps({"slot": 1, "csi": csi_rows(rng, D, L)}))
    time.sleep(0.3)
    text = client.get("/metrics").text
    assert _metric(text, 'wncs_zenoh_dropped_total{plant="?",reason="unknown_plant"}') == 1
    assert schedules.empty()
    client.put("/v1/plants/temp", json={"policy": "aoi_greedy+lqr"})
    session.put("wncs/temp/csi", json.dumps({"slot": 7, "csi": csi_rows(rng, D, L)}))
    assert schedules.get(timeout=5)["slot"] == 7
    sub.undeclare()


def test_a_flood_of_one_plants_keys_costs_the_other_plants_nothing(caplog):
    """Thousands of malformed, late, duplicate and oversized messages on one plant's csi,
    sensor, ack and uplink keys, from a session of their own, beside two plants stepping
    over zenoh in lock-step. In bursts that fit the plant's share of the inbox every junk
    message is counted by its reason and every valid slot of the flooded plant is
    answered; flooded beyond its share, the other plant still answers every slot, the
    flood is counted as overflow of the flooded plant alone, the inbox stays within its
    bounds, and the flooded plant steps again once the flood ends."""
    import threading

    import zenoh
    from service_helpers import wait_connected, zenoh_front

    from sim.transports import zenoh_config

    share, limit = 200, 4096
    with zenoh_front(zenoh={"plant_queue_size": share},
                     security={"max_body_bytes": limit}) as (client, session):
        assert client.put("/v1/plants/calm", json={"policy": "aoi_greedy+lqr"}).status_code == 200
        svc = client.app.state.svc
        front = svc.zenoh
        heard: queue.Queue = queue.Queue()
        sub = session.declare_subscriber(
            "wncs/*/schedule", lambda smp: heard.put(
                (str(smp.key_expr).split("/")[1], json.loads(smp.payload.to_bytes())["slot"])))
        attacker = zenoh.open(zenoh_config(svc.settings.zenoh.listen[0], mode="peer"))
        wait_connected(attacker)  # its messages reach the service from the first one on
        time.sleep(0.3)  # the subscription reaches the service
        rng = np.random.default_rng(7)
        slot = {"default": -1, "calm": -1}

        def send(plant):
            slot[plant] += 1
            session.put(f"wncs/{plant}/csi",
                        json.dumps({"slot": slot[plant], "csi": csi_rows(rng, D, L, -8, 0)}))

        def answered(plants, timeout=10.0):
            """Wait for each plant's schedule of its last slot sent (a liveness bound)."""
            want, got = {p: slot[p] for p in plants}, set()
            end = time.monotonic() + timeout
            while len(got) < len(want) and time.monotonic() < end:
                try:
                    p, s = heard.get(timeout=max(0.01, end - time.monotonic()))
                except queue.Empty:
                    break
                if want.get(p) == s:
                    got.add(p)
            return got

        def dropped(plant):
            text = client.get("/metrics").text
            return {r: _metric(text, f'wncs_zenoh_dropped_total{{plant="{plant}",'
                                     f'reason="{r}"}}')
                    for r in ("malformed", "late", "duplicate", "unscheduled", "overflow")}

        for _ in range(3):
            send("default"), send("calm")
            assert answered(["default", "calm"]) == {"default", "calm"}
        csi = csi_rows(rng, D, L, -8, 0)
        junk = [  # (key, payload, reason), whatever the open slot is by then
            ("wncs/default/csi", b"not json", "malformed"),
            ("wncs/default/csi", json.dumps({"slot": 0, "csi": csi}).encode(), "late"),
            ("wncs/default/csi", json.dumps({"slot": 1, "csi": [[1e-7]]}).encode(), "late"),
            ("wncs/default/sensor/0", json.dumps({"slot": 0, "value": 1.0}).encode(), "late"),
            ("wncs/default/sensor/99", b'{"slot": 1, "value": NaN}', "malformed"),
            ("wncs/default/ack/x", b"{}", "malformed"),
            ("wncs/default/ack/1/extra", b'{"slot": 1}', "malformed"),
            ("wncs/default/uplink", b"\x00\x01\x02", "malformed"),
            ("wncs/default/uplink", json.dumps({"slot": 1, "csi": csi}).encode(), "late"),
            ("wncs/default/uplink", b"{" + b" " * limit + b"}", "malformed"),  # over the limit
            ("wncs/default", b"{}", "malformed"),  # no key of the front's
            # parses, and the plant refuses it (CSI of another shape): nothing changes
            ("wncs/default/uplink", json.dumps({"slot": 2**62, "csi": [[1e-7]]}).encode(),
             "malformed"),
        ]
        # bursts within the share: each message counted by its reason, every slot answered
        base, want = dropped("default"), {}
        caplog.clear()
        for _ in range(10):
            for k in range(150):
                key, payload, reason = junk[k % len(junk)]
                attacker.put(key, payload)
                want[reason] = want.get(reason, 0) + 1
            total = {r: base[r] + want.get(r, 0) for r in base}
            end = time.monotonic() + 30
            while dropped("default") != total and time.monotonic() < end:
                time.sleep(0.05)
            assert dropped("default") == total, (dropped("default"), total)
            send("default"), send("calm")
            assert answered(["default", "calm"]) == {"default", "calm"}
        # the refused frames are counted, and logged once per run of them (a burst)
        logged = [r for r in caplog.records if "over zenoh refused" in r.getMessage()]
        assert 1 <= len(logged) <= 10 < want["malformed"], (len(logged), want)
        # a flood beyond the share, sent as fast as the attacker can
        done, peak = threading.Event(), [0, 0]

        def flood():
            for k in range(20_000):
                key, payload, _ = junk[k % len(junk)]
                attacker.put(key, payload)
            done.set()

        flooder = threading.Thread(target=flood)
        flooder.start()
        calm_slots = 0
        while not done.is_set() or calm_slots < 10:
            peak[0] = max(peak[0], len(front._inbox))
            peak[1] = max(peak[1], front._queued.get("default", 0))
            send("default"), send("calm")
            got = answered(["calm"])
            assert got == {"calm"}, f"calm lost slot {slot['calm']} to the flood"
            calm_slots += 1
        flooder.join()
        assert peak[0] <= svc.settings.zenoh.queue_size and peak[1] <= share, peak
        # the flood drained (a liveness bound): nothing queued and no message refused for
        # 0.5 s; an empty inbox alone can be a gap before the last of the flood arrives
        end, last, quiet_since = time.monotonic() + 30, None, time.monotonic()
        while time.monotonic() < end:
            now = dropped("default")
            if front._inbox or now != last:
                last, quiet_since = now, time.monotonic()
            elif time.monotonic() - quiet_since >= 0.5:
                break
            time.sleep(0.05)
        calm_drops, after = dropped("calm"), dropped("default")
        assert all(v == 0 for v in calm_drops.values()), calm_drops
        assert after["overflow"] > 0, after
        for _ in range(5):  # the flood is over: the flooded plant steps every slot again
            send("default")
            assert answered(["default"]) == {"default"}
        state = client.get("/v1/plants/default/state").json()
        assert state["slot"] == slot["default"] and _finite(state)
        sub.undeclare()
        attacker.close()


def _finite(obj) -> bool:
    if isinstance(obj, float):
        return np.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, list):
        return all(_finite(v) for v in obj)
    return True
