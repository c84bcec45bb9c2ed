"""Fenced failover (docs/service.md, Scale-out): a standby keeps the owner's replicated
snapshots, takes a plant over when the owner's token vanishes, raises its epoch, and the
actuators refuse the older epoch's commands; a superseded owner steps down.

In-process: a router session and two instances (a owns the plants, b stands by for a) on
loopback, the simulator's zenoh transport as the plant's devices and actuators. Slow:
``python -m service router`` and two instance processes, the owner killed (``kill -9``)
or stopped and continued (SIGSTOP/SIGCONT, a partition of its session). Takeovers are
counted in slots of a driver that waits for each slot's reply (or a timeout), never in
seconds.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient
from service_helpers import ROOT, csi_rows, free_port, make_app, wait_until
from service_helpers import http_ready as _ready
from service_helpers import stop_processes as _stop

from service.cluster import OWNER_KEY, STATE_KEY
from service.config import Settings
from service.supervisor import router_config
from service.zenoh_front import _cmd
from sim.transports import TransportError, ZenohTransport, zenoh_config

POLICY = "aoi_greedy+lqr"  # no model: the instances start fast
M, N, D, L = 5, 5, 10, 5
S = 4  # state every S slots: the most a takeover may lose
SPEC = {"scenario": "L5-N5-M5", "policy": POLICY}
WAIT_S = 0.5  # a slot without its reply within this is lost (the driver's slot period)


def _wait(cond, timeout=20.0, what="condition"):
    return wait_until(cond, timeout, what)





def _router(port):
    conf, _ = router_config(Settings(zenoh={"listen": [f"tcp/127.0.0.1:{port}"]}))
    return zenoh.open(conf)


def _instance(name, port, **cluster):
    return make_app(policy=POLICY, state={"every": S},
                    cluster={"instance": name, "instances": ["a", "b"],
                             "url": f"http://{name}.test:80", "assign": {"p1": "a", "p2": "a"},
                             **cluster},
                    zenoh={"enabled": True, "mode": "client",
                           "connect": [f"tcp/127.0.0.1:{port}"]})


class Driver:
    """The plants' devices and actuators: one slot at a time, CSI only (every packet of
    the slot before lost, which is legal), each slot's applied commands noted."""

    def __init__(self, port, plants):
        self.t = ZenohTransport(f"tcp/127.0.0.1:{port}")
        self.rng = np.random.default_rng(7)
        self.plants = plants
        self.applied = {p: {} for p in plants}  # slot -> (epoch, commands)
        for p in plants:
            self.t.create(p, SPEC, M, N, settle_s=0)

    def slot(self, p, s, wait=WAIT_S):
        """The reply the actuators acted on in slot s, or None (none within ``wait``)."""
        body = {"slot": s, "csi": csi_rows(self.rng, D, L), "measurements": [], "acks": []}
        try:
            reply = self.t.step(p, body, wait)
        except TransportError:
            return None
        got = (reply.get("epoch", 0), reply["commands"])
        # no slot is acted on twice with different decisions
        assert self.applied[p].setdefault(s, got) == got, (p, s)
        return reply

    def close(self):
        self.t.close()


@pytest.fixture
def pair():
    port = free_port()
    router = _router(port)
    apps = {}
    try:
        apps["a"] = TestClient(_instance("a", port)).__enter__()
        apps["b"] = TestClient(_instance("b", port, standby_for=["a"])).__enter__()
        yield port, apps
    finally:
        for c in apps.values():
            try:
                c.__exit__(None, None, None)
            except Exception:  # a's session closed by the test
                pass
        router.close()


def _replicas(app):
    return app.app.state.svc.cluster.replicas()


def test_standby_settings_name_another_instance():
    with pytest.raises(ValueError, match="STANDBY_FOR"):
        Settings(cluster={"instance": "a", "instances": ["a", "b"], "standby_for": ["a"]})
    with pytest.raises(ValueError, match="STANDBY_FOR"):
        Settings(cluster={"instance": "a", "instances": ["a", "b"], "standby_for": ["z"]})
    assert Settings(cluster={"instance": "b", "instances": ["a", "b"],
                             "standby_for": ["a"]}).cluster.standby_for == ["a"]


def test_the_view_of_the_tokens_goes_by_epoch():
    """Who holds a plant: the highest epoch, then the smaller name; an instance's older
    token that goes after its newer one came leaves the newer; a standby hears of a plant
    lost only when no token of it is left and it has the plant's snapshot."""
    from service.cluster import Cluster

    c = Cluster(Settings(zenoh={"enabled": True}, cluster={
        "instance": "b", "instances": ["a", "b", "c"], "standby_for": ["a"]}))
    lost, over = [], []
    c.on_lost, c.on_superseded = lost.append, over.append
    c._notify = lambda fn, plant: fn(plant)  # no event loop here: at once
    c.connected = lambda: True  # as though its router were there
    snap = {"plant": "p", "owner": "a", "epoch": 0, "state": {}, "config": {}}
    key = lambda i, e: OWNER_KEY.format(plant="p", instance=i, epoch=e)  # noqa: E731
    c._token(key("a", 0), True)
    c._token(key("c", 0), True)
    assert c.holder("p") == "a"  # same epoch: the smaller name
    c._token(key("c", 2), True)
    c._token(key("c", 0), False)  # c's older token goes after its newer one came
    assert c.holder("p") == "c" and c.held() == [("p", "c")]
    c._token(key("c", 2), False)
    c._token(key("a", 0), False)
    assert c.holder("p") is None and lost == []  # no snapshot of p: nothing to take over
    c._replicas["p"] = dict(snap)
    c._token(key("a", 0), True)
    c._token(key("a", 0), False)
    assert lost == ["p"]
    # a deleted plant: its owner's 'retired' token comes before its token goes
    c._replicas["p"] = dict(snap)
    c._token(key("a", 0), True)
    c._token(key("a", "retired"), True)
    c._token(key("a", 0), False)
    assert lost == ["p"] and c.replicas() == [] and c.holder("p") is None
    # b serves q at epoch 1: a's epoch-0 token is no threat, c's epoch 2 is; a at epoch 1
    # is (the same epoch, a smaller name)
    c.epochs["q"] = 1
    for inst, e in (("a", 0), ("c", 2), ("a", 1)):
        c._token(OWNER_KEY.format(plant="q", instance=inst, epoch=e), True)
    assert over == ["q", "q"] and c.superseded("q") == "c"


def test_unsharded_replies_and_commands_carry_no_epoch():
    assert _cmd(3, -2.5) == b'{"slot": 3, "u": -2.5}'
    assert json.loads(_cmd(3, -2.5, 2)) == {"slot": 3, "u": -2.5, "epoch": 2}
    with TestClient(make_app(policy=POLICY)) as c:
        body = {"slot": 0, "csi": csi_rows(np.random.default_rng(0), D, L)}
        r = c.post("/step", json=body)
        assert r.status_code == 200 and "epoch" not in r.json()


def test_kill_of_the_owner_the_standby_continues_within_3_slots(pair):
    port, apps = pair
    a, b = apps["a"], apps["b"]
    for p in ("p1", "p2"):
        assert a.put(f"/v1/plants/{p}", json=SPEC).status_code == 200
    _wait(lambda: set(_replicas(b)) >= {"p1", "p2"}, what="the creation snapshots on b")
    drv = Driver(port, ["p1", "p2"])
    try:
        last = {}
        for s in range(10, 10 + 3 * S + 1):  # a few snapshots, and slots since the last
            for p in drv.plants:
                r = drv.slot(p, s)
                assert r is not None and r["epoch"] == 0
                last[p] = s
        # the owner goes: its session ends as a killed process's does (its tokens vanish)
        a_front = a.app.state.svc.zenoh
        a_front._cluster._session = None  # nothing undeclared by hand: zenoh's own end
        a_front.session.close()
        first, answered = {}, {}
        for s in range(last["p1"] + 1, last["p1"] + 10):
            for p in drv.plants:
                # a reply the taker's first steps make late (a loaded machine) still counts:
                # the slot it answers is the first it stepped
                r = drv.slot(p, s, wait=4 * WAIT_S)
                if r is not None:
                    first.setdefault(p, (s, r))
                    answered[p] = s
            if len(first) == 2:
                break
        for p in drv.plants:
            s, r = first[p]
            assert s - last[p] <= 3, (p, s, last[p])  # within 3 slots
            assert r["epoch"] == 1
            # resumed from the last snapshot: the slots the old owner answered since it
            # (fewer than S) are lost, with the slots that had no owner
            restored = s - r["missed_slots"] - 1
            assert 0 <= last[p] - restored < S, (p, last[p], restored)
            assert b.get(f"/v1/plants/{p}/state").json()["slot"] == answered[p]
        # b announces the plants now, and answers them on HTTP
        b_cluster = b.app.state.svc.cluster
        # (and a's default plant, replicated and taken over as well)
        assert b_cluster.epochs == {"p1": 1, "p2": 1, "default": 1}
        for p in drv.plants:
            r = b.post(f"/v1/plants/{p}/step", json={
                "slot": answered[p] + 1, "csi": csi_rows(np.random.default_rng(1), D, L)})
            assert r.status_code == 200 and r.json()["epoch"] == 1
        assert drv.t.fenced("p1") == 0
    finally:
        drv.close()


def test_a_superseded_owner_steps_down_and_its_commands_are_fenced(pair):
    port, apps = pair
    a, b = apps["a"], apps["b"]
    assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
    _wait(lambda: "p1" in _replicas(b), what="the creation snapshot on b")
    drv = Driver(port, ["p1"])
    try:
        for s in range(0, S + 2):
            assert drv.slot("p1", s)["epoch"] == 0
        # a partition as b sees it: a's token gone from b's view (a goes on serving)
        b_cluster = b.app.state.svc.cluster
        b_cluster._token(OWNER_KEY.format(plant="p1", instance="a", epoch=0), False)
        _wait(lambda: b_cluster.epochs.get("p1") == 1, what="b took p1 over")
        # a sees b's token of a higher epoch and steps down: no token, no plant, 307
        a_svc = a.app.state.svc
        _wait(lambda: "p1" not in a_svc.plants, what="a stepped down")
        assert "p1" not in a_svc.cluster.epochs
        r = a.get("/v1/plants/p1/state", follow_redirects=False)
        assert r.status_code == 307 and r.headers["location"] == \
            "http://b.test:80/v1/plants/p1/state"
        got = []
        for s in range(S + 2, S + 8):
            r = drv.slot("p1", s)
            if r is not None:
                got.append(r)
        assert got and all(r["epoch"] == 1 for r in got)
        # the old owner's commands and schedule for the next slot, published on its own
        # session after the takeover (a stale owner whose outputs come late): the
        # actuators apply b's, not a's
        s = S + 8
        before = drv.t.fenced("p1")
        a_front = a_svc.zenoh
        a_front._publish("wncs/p1/schedule", json.dumps({
            "slot": s, "sensor_channels": [None] * M, "actuator_channels": [0] + [None] * 4,
            "commands": [{"actuator": 0, "u": 99.0}], "epoch": 0}).encode())
        a_front._publish("wncs/p1/actuator/0/cmd", _cmd(s, 99.0, 0))
        _wait(lambda: drv.t.fenced("p1") >= before + 2, what="the stale messages fenced")
        r = drv.slot("p1", s)
        assert r is not None and r["epoch"] == 1
        assert all(c["u"] != 99.0 for c in r["commands"])
    finally:
        drv.close()


def test_binary_downlinks_and_step_replies_carry_the_epoch(pair):
    """The binary layout has no epoch field: a sharded service sends it as the message's
    zenoh attachment (the simulator's gateway reads it); the JSON step reply has it."""
    from service.zenoh_frames import UPLINK_BINARY, decode_downlink, encode_uplink

    port, apps = pair
    a = apps["a"]
    assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
    t = ZenohTransport(f"tcp/127.0.0.1:{port}", frames="aggregated", encoding="binary")
    rng = np.random.default_rng(4)
    try:
        t.create("p1", SPEC, M, N)
        r = t.step("p1", {"slot": 0, "csi": csi_rows(rng, D, L), "measurements": [],
                          "acks": []}, 5.0)
        assert r["slot"] == 0 and r["epoch"] == 0
        q = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
        try:
            rep, = q.get("wncs/p1/step", payload=encode_uplink(1, csi_rows(rng, D, L)),
                         encoding=zenoh.Encoding(UPLINK_BINARY), timeout=5.0)
            assert decode_downlink(rep.ok.payload.to_bytes())["slot"] == 1
            assert rep.ok.attachment.to_bytes() == b"0"
            rep, = q.get("wncs/p1/step", payload=json.dumps(
                {"slot": 2, "csi": csi_rows(rng, D, L)}).encode(), timeout=5.0)
            assert json.loads(rep.ok.payload.to_bytes())["epoch"] == 0
        finally:
            q.close()
    finally:
        t.close()


def test_a_deleted_plant_is_not_taken_over(pair):
    port, apps = pair
    a, b = apps["a"], apps["b"]
    assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
    _wait(lambda: "p1" in _replicas(b), what="the creation snapshot on b")
    assert a.delete("/v1/plants/p1").status_code == 204
    _wait(lambda: "p1" not in _replicas(b), what="the snapshot dropped")
    time.sleep(0.3)  # time for a wrong takeover to happen, if the token's end were one
    assert "p1" not in b.app.state.svc.plants
    assert b.get("/v1/plants/p1").status_code == 404


def test_replicated_snapshots_are_the_persisted_ones_with_epoch_and_owner(pair, tmp_path):
    port, apps = pair
    a = apps["a"]
    assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
    got = []
    spy = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
    sub = spy.declare_subscriber(STATE_KEY.format(instance="a", plant="p1"),
                                 lambda smp: got.append(json.loads(smp.payload.to_bytes())))
    try:
        time.sleep(0.3)
        rng = np.random.default_rng(2)
        for s in range(2 * S):
            r = a.post("/v1/plants/p1/step", json={"slot": s, "csi": csi_rows(rng, D, L)})
            assert r.status_code == 200 and r.json()["epoch"] == 0
        _wait(lambda: len(got) >= 2, what="two snapshots")
    finally:
        sub.undeclare()
        spy.close()
    assert [g["state"]["slot"] for g in got[:2]] == [S - 1, 2 * S - 1]  # every S slots
    ctl = a.app.state.svc.plants.get("p1")
    want = ctl.snapshot()
    assert got[1] == {**want, "epoch": 0, "owner": "a", "seen": 0}


def test_state_files_keep_the_epoch_and_a_returning_owner_does_not_claim(tmp_path):
    """b takes p1 over and writes it to its state directory with its epoch and its name;
    restarted, b serves p1 again at that epoch though the rule gives p1 to a; a, restarted
    from its own older file while b holds p1, does not claim it (a 307 to b)."""
    port = free_port()
    router = _router(port)
    dirs = {n: tmp_path / n for n in "ab"}

    def inst(n):
        return make_app(policy=POLICY, state={"every": S, "dir": str(dirs[n])},
                        cluster={"instance": n, "instances": ["a", "b"],
                                 "url": f"http://{n}.test:80", "assign": {"p1": "a"},
                                 "standby_for": ["a"] if n == "b" else []},
                        zenoh={"enabled": True, "mode": "client",
                               "connect": [f"tcp/127.0.0.1:{port}"]})
    try:
        a = TestClient(inst("a")).__enter__()
        with TestClient(inst("b")) as b:
            assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
            rng = np.random.default_rng(5)
            for s in range(S + 1):
                assert a.post("/v1/plants/p1/step",
                              json={"slot": s, "csi": csi_rows(rng, D, L)}).status_code == 200
            _wait(lambda: "p1" in _replicas(b), what="p1's snapshot on b")
            a_front = a.app.state.svc.zenoh
            a_front._cluster._session = None  # a's session ends, nothing undeclared by hand
            a_front.session.close()
            _wait(lambda: b.app.state.svc.cluster.epochs.get("p1") == 1, what="b took p1")
            assert b.app.state.svc.store.flush()
            saved = json.loads((dirs["b"] / "p1.json").read_text())
            assert (saved["epoch"], saved["owner"], saved["state"]["slot"]) == (1, "b", S - 1)
            try:
                a.__exit__(None, None, None)
            except Exception:  # its session is gone already
                pass
        assert json.loads((dirs["a"] / "p1.json").read_text())["epoch"] == 0
        with TestClient(inst("b")) as b:
            assert b.app.state.svc.cluster.epochs["p1"] == 1
            r = b.post("/v1/plants/p1/step", json={"slot": S + 5, "csi": csi_rows(rng, D, L)})
            assert r.status_code == 200 and r.json()["epoch"] == 1
            with TestClient(inst("a")) as a:
                assert "p1" not in a.app.state.svc.plants
                r = a.get("/v1/plants/p1/state", follow_redirects=False)
                assert r.status_code == 307 and r.headers["location"].startswith("http://b.")
    finally:
        router.close()


# ------------------------------------------------------------------ the ACL template
@pytest.mark.parametrize("instance_rules", [True, False])
def test_a_cluster_behind_the_template_acl(tmp_path, instance_rules):
    """A router that applies deploy/zenoh-acl.json5, instances that authenticate as
    ``instance``: each sees the other's tokens (listing, redirect), the standby gets the
    owner's snapshots, and a simulator's uplink reaches the owner. Without the template's
    instance policy none of it does."""
    acl = json.loads(zenoh.Config.from_file(str(ROOT / "deploy" / "zenoh-acl.json5"))
                     .get_json("access_control"))
    if not instance_rules:
        acl["policies"] = [p for p in acl["policies"] if p["id"] != "instance"]
    (tmp_path / "acl.json5").write_text(json.dumps({"access_control": acl}))
    (tmp_path / "users").write_text("instance:i-pw\nsimulator:s-pw\n")
    (tmp_path / "instance").write_text("instance:i-pw\n")
    (tmp_path / "simulator").write_text("simulator:s-pw\n")
    port = free_port()
    router = zenoh.open(router_config(Settings(zenoh={
        "listen": [f"tcp/127.0.0.1:{port}"], "users": str(tmp_path / "users"),
        "acl": str(tmp_path / "acl.json5")}))[0])
    zconf = {"enabled": True, "mode": "client", "connect": [f"tcp/127.0.0.1:{port}"],
             "credentials": str(tmp_path / "instance")}
    apps = [make_app(policy=POLICY, state={"every": S}, zenoh=zconf, cluster={
        "instance": n, "instances": ["a", "b"], "url": f"http://{n}.test:80",
        "assign": {"p1": "a"}, "standby_for": [] if n == "a" else ["a"]}) for n in "ab"]
    try:
        with TestClient(apps[0]) as a, TestClient(apps[1]) as b:
            assert a.put("/v1/plants/p1", json=SPEC).status_code == 200

            def seen():
                listed = {e["plant"]: e["owner"] for e in b.get("/v1/plants").json()["plants"]}
                return listed.get("p1") == "a" and "p1" in _replicas(b)

            if not instance_rules:
                time.sleep(2.0)  # what would have come by now has not
                assert not seen()
                assert b.get("/v1/plants/p1", follow_redirects=False).status_code == 404
                return
            _wait(seen, what="a's plant and its snapshot seen on b")
            r = b.get("/v1/plants/p1/state", follow_redirects=False)
            assert r.status_code == 307 and r.headers["location"].startswith("http://a.test")
            from sim.transports import ZenohAuth

            dev = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}", auth=ZenohAuth(
                credentials=str(tmp_path / "simulator"))))
            try:
                time.sleep(0.3)
                dev.put("wncs/p1/uplink", json.dumps(
                    {"slot": 5, "csi": csi_rows(np.random.default_rng(3), D, L)}).encode())
                _wait(lambda: a.get("/v1/plants/p1/state").json()["slot"] == 5,
                      what="the uplink stepped on a")
            finally:
                dev.close()
    finally:
        router.close()


# ------------------------------------------------------------------ processes
def _service(args, log):
    return subprocess.Popen([sys.executable, "-m", "service", *args], stdout=log,
                            stderr=subprocess.STDOUT, cwd=ROOT,
                            env={**os.environ, "WNCS_LOG_LEVEL": "warning"})


def _http(port, method, path, body=None):
    import http.client

    c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
    try:
        c.request(method, path, body=None if body is None else json.dumps(body),
                  headers={"Content-Type": "application/json"})
        r = c.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        c.close()


@pytest.fixture
def processes(tmp_path):
    """A router and instances a (owner of p1, p2) and b (standby for a) as processes,
    with a zenoh lease of 1 s (a stopped session ends that soon)."""
    conf = tmp_path / "zenoh.json5"
    conf.write_text('{ transport: { link: { tx: { lease: 1000, keep_alive: 4 } } } }')
    zport = free_port()
    ports = {"a": free_port(), "b": free_port()}
    log = open(tmp_path / "log", "wb")
    procs = {"router": _service(["router", "--listen", f"tcp/127.0.0.1:{zport}",
                                 "--config", str(conf)], log)}
    try:
        for n, extra in (("a", []), ("b", ["--standby-for", "a"])):
            procs[n] = _service(
                ["--host", "127.0.0.1", "--port", str(ports[n]), "--policy", POLICY,
                 "--mode", "client", "--connect", f"tcp/127.0.0.1:{zport}", "--config",
                 str(conf), "--instance", n, "--instances", "a,b", "--assign", "p1=a",
                 "--assign", "p2=a", "--state-every", str(S), *extra], log)
        _wait(lambda: all(_ready(p) for p in ports.values()), 90, "instances ready")
        for p in ("p1", "p2"):
            assert _http(ports["a"], "PUT", f"/v1/plants/{p}", SPEC)[0] == 200
        time.sleep(0.5)  # the creation snapshots reach b
        yield zport, ports, procs
    finally:
        _stop(list(procs.values()))
        log.close()


@pytest.mark.slow
def test_kill_9_of_the_owner_process(processes):
    zport, ports, procs = processes
    drv = Driver(zport, ["p1", "p2"])
    try:
        last = {}
        for s in range(3 * S + 2):
            for p in drv.plants:
                assert drv.slot(p, s)["epoch"] == 0
                last[p] = s
        procs["a"].kill()
        procs["a"].wait()
        first = {}
        for s in range(last["p1"] + 1, last["p1"] + 12):
            for p in drv.plants:
                r = drv.slot(p, s)
                if r is not None and p not in first:
                    first[p] = (s, r)
            if len(first) == 2:
                break
        for p in drv.plants:
            s, r = first[p]
            assert s - last[p] <= 3 and r["epoch"] == 1, (p, s, last[p])
            assert r["missed_slots"] <= S + 3 - 1  # at most S slots of state lost
        status, _, body = _http(ports["b"], "GET", "/v1/plants")
        owners = {e["plant"]: e["owner"] for e in json.loads(body)["plants"]}
        assert owners["p1"] == owners["p2"] == "b"
    finally:
        drv.close()


@pytest.mark.slow
def test_a_stopped_and_continued_owner_is_fenced_and_steps_down(processes):
    zport, ports, procs = processes
    drv = Driver(zport, ["p1"])
    try:
        for s in range(S + 2):
            assert drv.slot("p1", s)["epoch"] == 0
        os.kill(procs["a"].pid, signal.SIGSTOP)  # a partition: a's session goes silent
        took = None
        for s in range(S + 2, S + 42):  # the lease ends the session; b takes p1 over
            r = drv.slot("p1", s)
            if r is not None:
                took = s
                assert r["epoch"] == 1
                break
        assert took is not None
        for s in range(took + 1, took + 4):
            assert drv.slot("p1", s)["epoch"] == 1
        os.kill(procs["a"].pid, signal.SIGCONT)  # the partition heals
        # a sees b's token of epoch 1 and steps down: its HTTP answer is a 307 to b
        _wait(lambda: _http(ports["a"], "GET", "/v1/plants/p1/state")[0] == 307, 60,
              "a stepped down")
        loc = _http(ports["a"], "GET", "/v1/plants/p1/state")[1]["location"]
        assert loc == f"http://127.0.0.1:{ports['b']}/v1/plants/p1/state"
        for s in range(took + 4, took + 9):  # the actuators go on with b's commands only
            r = drv.slot("p1", s)
            assert r is not None and r["epoch"] == 1
        # every slot the actuators acted on after the takeover is of epoch 1
        assert all(e == 1 for t, (e, _) in drv.applied["p1"].items() if t >= took)
    finally:
        drv.close()
