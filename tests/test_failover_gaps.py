"""Failover beyond one takeover (docs/service.md, Scale-out): a standby's snapshots kept in
its state directory (a restarted standby still takes over), the epoch rule of an owner that
comes back when its plant's taker is gone too, the standby rule of ``--workers``, refused
and late snapshots, a router restart under a sharded cluster (once, flapping, and for
good), and one log line per run of failing zenoh messages.

In-process, as tests/test_failover.py: a router session and instances a (owner) and b
(standby for a) on loopback, the simulator's zenoh transport as the plants' devices and
actuators, slots counted, never seconds.
"""

from __future__ import annotations

import json
import logging
import time

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient
from service_helpers import csi_rows, free_port, make_app
from test_failover import (
    POLICY,
    SPEC,
    D,
    Driver,
    L,
    S,
    _replicas,
    _router,
    _wait,
)
from test_failover import pair as _pair

from service.cluster import STANDBY_DIR, STATE_KEY, Cluster
from service.config import Settings
from service.supervisor import StandbyRuleError, standby_of, take_standby
from sim.transports import zenoh_config


def _inst(name, port, dirs=None, standby=(), assign=None, **cluster):
    state = {"every": S}
    if dirs is not None:
        state["dir"] = str(dirs[name])
    return make_app(policy=POLICY, state=state,
                    cluster={"instance": name, "instances": ["a", "b"],
                             "url": f"http://{name}.test:80",
                             "assign": assign or {"p1": "a"}, "standby_for": list(standby),
                             **cluster},
                    zenoh={"enabled": True, "mode": "client",
                           "connect": [f"tcp/127.0.0.1:{port}"]})


def _made(xs):
    """``xs`` without the service's default plant (a's by the rule, replicated to b and
    taken over with the plants a test makes)."""
    if isinstance(xs, dict):
        return {k: v for k, v in xs.items() if k != "default"}
    return type(xs)(x for x in xs if x != "default")


def _die(client):
    """The instance's session ends as a killed process's does (nothing undeclared by
    hand), then its app is closed."""
    front = client.app.state.svc.zenoh
    front._cluster._session = None
    front.session.close()
    try:
        client.__exit__(None, None, None)
    except Exception:  # its session is gone already
        pass


def _dropped(client, reason, plant="?"):
    v = client.app.state.svc.metrics.registry.get_sample_value(
        "wncs_zenoh_dropped_total", {"plant": plant, "reason": reason})
    return 0 if v is None else v


def _step(client, p, s, rng):
    r = client.post(f"/v1/plants/{p}/step", json={"slot": s, "csi": csi_rows(rng, D, L)})
    assert r.status_code == 200, r.text
    return r.json()


# ------------------------------------------------------------------ (a) durable snapshots
def test_a_restarted_standby_takes_over_from_its_state_directory(tmp_path):
    """b keeps a's snapshots in b/standby/a/; b restarts while a runs, then a goes while
    b is up again: b takes p1 over from the file it read at start, before a's next one."""
    port = free_port()
    router = _router(port)
    dirs = {n: tmp_path / n for n in "ab"}
    try:
        a = TestClient(_inst("a", port)).__enter__()
        rng = np.random.default_rng(1)
        with TestClient(_inst("b", port, dirs, standby=["a"])) as b:
            assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
            for s in range(S):
                _step(a, "p1", s, rng)
            path = dirs["b"] / STANDBY_DIR / "a" / "p1.json"
            _wait(lambda: path.exists() and
                  json.loads(path.read_text())["state"]["slot"] == S - 1,
                  what="a's snapshot of slot S-1 in b's state directory")
            kept = json.loads(path.read_text())
        assert kept == {**a.app.state.svc.plants.get("p1").snapshot(), "epoch": 0,
                        "owner": "a", "seen": 0}
        assert not (dirs["b"] / "p1.json").exists()  # not b's plant: not its state file
        b = TestClient(_inst("b", port, dirs, standby=["a"])).__enter__()
        try:
            assert "p1" in _replicas(b) and "p1" not in b.app.state.svc.plants
            _die(a)  # no snapshot of a reaches the new b before a goes
            _wait(lambda: b.app.state.svc.cluster.epochs.get("p1") == 1, what="b took p1")
            st = b.get("/v1/plants/p1/state").json()
            assert st["slot"] == S - 1
            assert not path.exists()  # taken: b's own state file has the plant now
            assert b.app.state.svc.store.flush()
            assert json.loads((dirs["b"] / "p1.json").read_text())["owner"] == "b"
        finally:
            b.__exit__(None, None, None)
    finally:
        router.close()


def test_a_standby_started_after_its_owner_went_takes_over_at_start(tmp_path):
    """While b is away, a deletes p2: b, started again, finds a answering without p2 and
    drops its file. While b is away again, a goes: b, started, finds no token of p1 and
    no instance a, and takes p1 over from its file."""
    port = free_port()
    router = _router(port)
    dirs = {n: tmp_path / n for n in "ab"}
    both = {"p1": "a", "p2": "a"}
    files = dirs["b"] / STANDBY_DIR / "a"
    try:
        a = TestClient(_inst("a", port, assign=both)).__enter__()
        with TestClient(_inst("b", port, dirs, standby=["a"], assign=both)) as b:
            for p in ("p1", "p2"):
                assert a.put(f"/v1/plants/{p}", json=SPEC).status_code == 200
            _wait(lambda: _made({f.stem for f in files.glob("*.json")}) == {"p1", "p2"},
                  what="the snapshots in b's state directory")
        assert a.delete("/v1/plants/p2").status_code == 204  # while b is away
        with TestClient(_inst("b", port, dirs, standby=["a"], assign=both)) as b:
            assert _made(_replicas(b)) == ["p1"] and not b.app.state.svc.plants.plants
            assert _made({f.stem for f in files.glob("*.json")}) == {"p1"}
        _die(a)
        with TestClient(_inst("b", port, dirs, standby=["a"], assign=both)) as b:
            assert _made(b.app.state.svc.cluster.epochs) == {"p1": 1}
            assert b.get("/v1/plants/p1/state").json()["plant"] == "p1"
            assert "p2" not in b.app.state.svc.plants
    finally:
        router.close()


# ------------------------------------------------------------------ (b) the epoch rule
@pytest.mark.parametrize("mutual", [False, True])
def test_an_owner_back_after_its_taker_went_resumes_above_every_epoch_seen(tmp_path, mutual):
    """a is partitioned, b takes p1 over (epoch 1) and the actuators hear it; a steps down;
    then b goes too. a restarted resumes p1 at epoch 2, which the actuators take: from its
    own state file (which its step-down wrote with the epoch that superseded it), or, when
    it stands by for b, from b's newer snapshot in its state directory."""
    port = free_port()
    router = _router(port)
    dirs = {n: tmp_path / n for n in "ab"}
    a_standby = ["b"] if mutual else []
    drv = None
    try:
        a = TestClient(_inst("a", port, dirs, standby=a_standby)).__enter__()
        b = TestClient(_inst("b", port, standby=["a"])).__enter__()
        assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
        _wait(lambda: "p1" in _replicas(b), what="the creation snapshot on b")
        drv = Driver(port, ["p1"])
        for s in range(S + 1):
            assert drv.slot("p1", s)["epoch"] == 0
        b_cl = b.app.state.svc.cluster
        b_cl._token("wncs/@owner/p1/a/0", False)  # a partition, as b sees it
        _wait(lambda: b_cl.epochs.get("p1") == 1, what="b took p1 over")
        _wait(lambda: "p1" not in a.app.state.svc.plants, what="a stepped down")
        last = None
        for s in range(S + 1, 3 * S + 4):
            r = drv.slot("p1", s)
            if r is not None:
                assert r["epoch"] == 1
                last = s
        assert last is not None
        assert a.app.state.svc.store.flush()
        own = json.loads((dirs["a"] / "p1.json").read_text())
        assert (own["epoch"], own["seen"], own["owner"]) == (0, 1, "a")
        if mutual:
            path = dirs["a"] / STANDBY_DIR / "b" / "p1.json"
            ctl = b.app.state.svc.plants.get("p1")
            newest = ctl.slot
            b_cl.replicate(ctl, now=True)  # the driver is done: nothing steps it meanwhile
            _wait(lambda: path.exists() and
                  json.loads(path.read_text())["state"]["slot"] == newest,
                  what="b's latest snapshot of p1 in a's state directory")
            assert json.loads(path.read_text())["epoch"] == 1
        a.__exit__(None, None, None)
        b.__exit__(None, None, None)  # b goes too (its tokens with it)
        with TestClient(_inst("a", port, dirs, standby=a_standby)) as a:
            assert a.app.state.svc.cluster.epochs["p1"] == 2
            st = a.get("/v1/plants/p1/state").json()
            assert st["slot"] == (newest if mutual else own["state"]["slot"])
            fenced = drv.t.fenced("p1")
            got = None
            for s in range(last + 1, last + 6):
                got = got or drv.slot("p1", s)
            assert got is not None and got["epoch"] == 2  # applied: above the 1 they heard
            assert drv.t.fenced("p1") == fenced
    finally:
        if drv is not None:
            drv.close()
        router.close()


def test_the_resume_epoch_rule():
    c = Cluster(Settings(zenoh={"enabled": True}, cluster={"instance": "a",
                                                           "instances": ["a", "b"]}))
    assert c.resume_epoch("p", 0) == 0  # nothing higher seen: as it was
    c._token("wncs/@owner/p/b/3", True)
    c._token("wncs/@owner/p/b/3", False)
    assert c.seen["p"] == 3 and c.holder("p") is None
    assert c.resume_epoch("p", 0) == 4 and c.resume_epoch("p", 3) == 3
    assert c.resume_epoch("p", 5) == 5


# ------------------------------------------------------------------ (c) --workers' rule
def test_the_workers_standby_rule():
    names = ["w-0", "w-1", "w-2"]
    assert standby_of("next", names) == {"w-0": ["w-1"], "w-1": ["w-2"], "w-2": ["w-0"]}
    assert standby_of(None, names) == {n: [] for n in names}
    assert standby_of("0=1, 1=w-0,2=0,2=1", names) == {
        "w-0": ["w-1"], "w-1": ["w-0"], "w-2": ["w-0", "w-1"]}
    for bad in ("0=0", "3=1", "w-0", "x=1", "0=1,1"):
        with pytest.raises(StandbyRuleError):
            standby_of(bad, names)
    with pytest.raises(StandbyRuleError, match="2 or more"):
        standby_of("next", ["w-0"])
    env = {"WNCS_CLUSTER__STANDBY_FOR": '["0=1"]', "OTHER": "x"}
    assert take_standby(["--port", "1", "--standby-for", "next", "-q"], env) == (
        ["--port", "1", "-q"], "next")
    assert "WNCS_CLUSTER__STANDBY_FOR" not in env  # the workers do not inherit it
    env = {"WNCS_CLUSTER__STANDBY_FOR": '["0=1", "1=0"]'}
    assert take_standby(["--workers=2"], env) == (["--workers=2"], "0=1,1=0")
    assert take_standby(["--standby-for=1=0"], {}) == ([], "1=0")


# ------------------------------------------------------------------ (e) snapshots refused
pair = _pair  # the fixture: an instance and its standby behind one router


def test_a_malformed_snapshot_is_counted_and_ignored(pair):
    port, apps = pair
    a, b = apps["a"], apps["b"]
    assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
    _wait(lambda: "p1" in _replicas(b), what="the creation snapshot on b")
    good = a.app.state.svc.cluster.annotate(a.app.state.svc.plants.get("p1").snapshot())
    bad = [b"not json", b"[1, 2]", json.dumps({"plant": "p1"}).encode(),
           json.dumps({**good, "plant": "p9"}).encode(),
           json.dumps({**good, "owner": "b"}).encode(),
           json.dumps({**good, "epoch": -1}).encode(),
           json.dumps({**good, "epoch": "1"}).encode()]
    spy = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
    try:
        time.sleep(0.3)
        for i, raw in enumerate(bad, 1):  # one at a time: unread ones give way to the next
            spy.put(STATE_KEY.format(instance="a", plant="p1"), raw)
            _wait(lambda i=i: _dropped(b, "malformed") == i, what="the refusal counted")
    finally:
        spy.close()
    assert b.app.state.svc.cluster.replica_info("p1") == ("a", 0)  # the good one kept
    rng = np.random.default_rng(3)
    for s in range(S):  # the next snapshot is taken again
        _step(a, "p1", s, rng)
    cl = b.app.state.svc.cluster
    _wait(lambda: cl._replicas.get("p1", {}).get("state", {}).get("slot") == S - 1,
          what="a's next snapshot on b")
    _die(a)
    _wait(lambda: cl.epochs.get("p1") == 1, what="b took p1 over")
    assert b.get("/v1/plants/p1/state").json()["slot"] == S - 1


def test_a_snapshot_of_the_old_owner_after_the_takeover_is_late(pair):
    """A snapshot of a's that comes after b took p1 over (a stale owner's, late on the
    network) is counted late and kept nowhere: b serves on from its own state."""
    port, apps = pair
    a, b = apps["a"], apps["b"]
    assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
    _wait(lambda: "p1" in _replicas(b), what="the creation snapshot on b")
    stale = json.dumps(a.app.state.svc.cluster.annotate(
        a.app.state.svc.plants.get("p1").snapshot())).encode()
    _die(a)
    cl = b.app.state.svc.cluster
    _wait(lambda: cl.epochs.get("p1") == 1, what="b took p1 over")
    rng = np.random.default_rng(4)
    for s in range(3):
        assert _step(b, "p1", s, rng)["epoch"] == 1
    spy = zenoh.open(zenoh_config(f"tcp/127.0.0.1:{port}"))
    try:
        time.sleep(0.3)
        spy.put(STATE_KEY.format(instance="a", plant="p1"), stale)
        _wait(lambda: _dropped(b, "late", "p1") == 1, what="the stale snapshot counted")
    finally:
        spy.close()
    assert _replicas(b) == [] and cl.epochs["p1"] == 1
    assert b.get("/v1/plants/p1/state").json()["slot"] == 2


def test_a_takeover_resumes_from_a_snapshot_not_read_yet():
    """A snapshot that came just before the owner's token went, still waiting for the
    replica thread, is the one a takeover resumes from (read then)."""
    c = Cluster(Settings(zenoh={"enabled": True}, cluster={
        "instance": "b", "instances": ["a", "b"], "standby_for": ["a"]}))

    class Sample:  # what zenoh hands the callback
        def __init__(self, raw):
            self.key_expr = STATE_KEY.format(instance="a", plant="p")
            self.kind = zenoh.SampleKind.PUT
            self.payload = zenoh.ZBytes(raw)

    snap = {"plant": "p", "owner": "a", "epoch": 0, "state": {"slot": 3}, "config": {}}
    c._on_replica(Sample(json.dumps(snap).encode()))  # no thread runs: nothing read
    c._on_replica(Sample(json.dumps({**snap, "state": {"slot": 7}}).encode()))
    assert c.replicas() == ["p"]
    assert c.replica("p")["state"] == {"slot": 7} and c.replicas() == []
    c._on_replica(Sample(b"{"))
    assert c.replica("p") is None  # refused when read; nothing else kept


# ------------------------------------------------------------------ a standby that comes later
def test_a_standby_started_after_the_plant_was_made_gets_its_snapshot_without_a_step():
    """The owner's snapshot goes as soon as a standby hears the plant's state key, not S
    stepped slots later: a standby started after the plant was created (or heard by zenoh
    after the create's snapshot, which found nobody) keeps it before any slot is stepped,
    and takes it over when the owner dies."""
    port = free_port()
    router = _router(port)
    a = TestClient(_inst("a", port)).__enter__()
    try:
        assert a.put("/v1/plants/p1", json=SPEC).status_code == 200
        with TestClient(_inst("b", port, standby=["a"])) as b:
            _wait(lambda: "p1" in _replicas(b), what="p1's snapshot on b")
            _die(a)
            _wait(lambda: b.app.state.svc.cluster.epochs.get("p1") == 1,
                  what="p1 taken over by b at epoch 1")
    finally:
        try:
            a.__exit__(None, None, None)
        except Exception:  # closed by _die
            pass
        router.close()


# ------------------------------------------------------------------ the router restarts
def _stepping(port, a, b):
    """p1 on a, p2 on b, p1's snapshot on b, and both stepped 3 slots at epoch 0 by the
    devices' driver (returned)."""
    for p, owner in (("p1", a), ("p2", b)):
        assert owner.put(f"/v1/plants/{p}", json=SPEC).status_code == 200
    _wait(lambda: "p1" in _replicas(b), what="p1's snapshot on b")
    drv = Driver(port, ["p1", "p2"])
    for s in range(3):
        for p in drv.plants:
            assert drv.slot(p, s)["epoch"] == 0
    return drv


def _answered_again(drv, first, bound):
    """Slot by slot from ``first``, at most ``bound`` slots, until both plants are answered
    again: each plant's first reply (its slot, the reply), and every reply on the way."""
    back, replies = {}, []
    for s in range(first, first + bound):
        for p in drv.plants:
            r = drv.slot(p, s)
            if r is not None:
                back.setdefault(p, (s, r))
                replies.append(r)
        if len(back) == 2:
            break
    return back, replies


def _steps_on(drv, last, epochs):
    """Three more slots after ``last``: every plant answered at its epoch in ``epochs``."""
    for s in range(last + 1, last + 4):
        for p in drv.plants:
            r = drv.slot(p, s)
            assert r is not None and r["epoch"] == epochs[p]


@pytest.mark.parametrize("restarts", [1, 3])
def test_a_router_restart_the_plants_keep_stepping_on_their_owners(restarts):
    """The router goes and comes back on its address (once, or three times in a row, each
    return before the standby's grace for rejoining is over): every instance's session (and
    the devices') reconnects, the plants step on at epoch 0 on their owners after each
    return, and the standby, cut off with everybody else each time, took nothing over."""
    port = free_port()
    router = _router(port)
    drv = None
    try:
        with TestClient(_inst("a", port, assign={"p1": "a", "p2": "b"})) as a, \
                TestClient(_inst("b", port, standby=["a"],
                                 assign={"p1": "a", "p2": "b"})) as b:
            drv = _stepping(port, a, b)
            first = 3
            for _ in range(restarts):
                router.close()
                router = _router(port)
                back, replies = _answered_again(drv, first, 197)
                assert set(back) == {"p1", "p2"}
                assert all(r["epoch"] == 0 for r in replies)
                first = max(s for s, _ in back.values()) + 1
            _steps_on(drv, first - 1, {"p1": 0, "p2": 0})
            assert "p1" in a.app.state.svc.plants and "p1" not in b.app.state.svc.plants
            assert _made(b.app.state.svc.cluster.epochs) == {"p2": 0}
    finally:
        if drv is not None:
            drv.close()
        router.close()


def test_an_owner_gone_while_the_router_was_down_is_taken_over_once_the_standby_is_back():
    """The router goes, the owner dies while it is away, the router comes back: the standby,
    cut off when the owner's token went, takes the plant over once it is back on the
    network for the grace and the owner's instance token is not, at epoch 1, resuming from
    its snapshot; the plant it owns itself steps on at epoch 0."""
    port = free_port()
    router = _router(port)
    drv = None
    a = TestClient(_inst("a", port, assign={"p1": "a", "p2": "b"})).__enter__()
    try:
        # the owner is dead: the test need not wait the default grace
        with TestClient(_inst("b", port, standby=["a"], assign={"p1": "a", "p2": "b"},
                              rejoin_grace_s=1.0)) as b:
            drv = _stepping(port, a, b)
            router.close()
            _die(a)
            router = _router(port)
            back = {p: (s, r["epoch"]) for p, (s, r) in _answered_again(drv, 3, 397)[0].items()}
            assert back.get("p1", (0, None))[1] == 1 and back.get("p2", (0, None))[1] == 0, back
            svc = b.app.state.svc
            assert "p1" in svc.plants and _made(svc.cluster.epochs) == {"p1": 1, "p2": 0}
            _steps_on(drv, max(s for s, _ in back.values()), {p: e for p, (_, e) in back.items()})
    finally:
        if drv is not None:
            drv.close()
        router.close()


def test_a_router_that_never_returns_the_owner_steps_on_and_the_standby_takes_nothing():
    """The router goes for good: the owner still answers its plant's steps over HTTP at
    epoch 0, slot after slot, and the standby, cut off, takes nothing over however long it
    waits (three times its grace for rejoining)."""
    port = free_port()
    router = _router(port)
    drv = None
    try:
        with TestClient(_inst("a", port, assign={"p1": "a", "p2": "b"})) as a, \
                TestClient(_inst("b", port, standby=["a"], assign={"p1": "a", "p2": "b"},
                                 rejoin_grace_s=0.5)) as b:
            drv = _stepping(port, a, b)
            drv.close()
            drv = None
            router.close()
            rng = np.random.default_rng(3)
            end = time.monotonic() + 3 * 0.5 + 1.0
            s = 3
            while time.monotonic() < end or s < 13:
                r = _step(a, "p1", s, rng)
                assert r["slot"] == s and r["epoch"] == 0 and not r["fallback"]
                s += 1
                time.sleep(0.05)
            assert "p1" not in b.app.state.svc.plants
            assert _made(b.app.state.svc.cluster.epochs) == {"p2": 0}
    finally:
        if drv is not None:
            drv.close()
        router.close()


# ------------------------------------------------------------------ _drain's log
def test_failing_zenoh_messages_are_logged_once_per_run_and_all_counted(caplog):
    with TestClient(make_app(policy=POLICY, zenoh={"enabled": True, "mode": "peer",
                                                   "listen": [f"tcp/127.0.0.1:{free_port()}"]})
                    ) as c:
        front = c.app.state.svc.zenoh
        real = front._handle_sample

        def broken(key, *args):
            if key.endswith("/boom"):
                raise RuntimeError("a bug")
            return real(key, *args)

        front._handle_sample = broken
        boom = [("sample", "wncs/default/boom", b"{}", None, 0)] * 5
        fine = [("sample", "wncs/default/ack/0", b'{"slot": 0}', None, 0)]
        with caplog.at_level(logging.WARNING, logger="service.zenoh"):
            front._drain(boom)
            front._drain(boom + fine + boom[:2])
        errors = [r for r in caplog.records if r.levelno == logging.ERROR]
        assert len(errors) == 2 and all(r.exc_info for r in errors)
        assert any("after 10 failed" in r.getMessage() for r in caplog.records)
        assert _dropped(c, "error", "default") == 12


# ------------------------------------------------------------------ --workers, processes
@pytest.mark.slow
def test_workers_with_the_next_rule_take_a_killed_workers_plants_over(tmp_path):
    """``--workers 3 --standby-for next``: each worker is started with the one standby
    the rule gives it; worker 1 killed (``kill -9``), its plants go on at worker 0 (which
    stands by for it) at epoch 1, and the supervisor starts worker 1 again, which does not
    claim them back, while the other workers run on."""
    import os
    import signal
    import subprocess
    import sys
    from http.client import HTTPConnection

    from service_helpers import ROOT, http_ready
    from service_helpers import stop_processes as _stop
    from test_scale_out import _children

    from service.cluster import owner_by_rule

    def req(port, method, path, body=None):
        c = HTTPConnection("127.0.0.1", port, timeout=10)
        try:
            c.request(method, path, body=None if body is None else json.dumps(body),
                      headers={"Content-Type": "application/json"})
            r = c.getresponse()
            return r.status, r.read()
        finally:
            c.close()

    port = free_port()
    names = ["main-0", "main-1", "main-2"]
    log = open(tmp_path / "log", "wb")
    sup = subprocess.Popen(
        [sys.executable, "-m", "service", "--workers", "3", "--standby-for", "next",
         "--host", "127.0.0.1", "--port", str(port), "--policy", POLICY, "--state-every",
         str(S), "--listen", f"tcp/127.0.0.1:{free_port()}"], stdout=log,
        stderr=subprocess.STDOUT, cwd=ROOT, env={**os.environ, "WNCS_LOG_LEVEL": "warning"})
    try:
        _wait(lambda: all(http_ready(port + i) for i in range(3)), 90, "workers ready")
        kids = {}
        for pid in _children(sup.pid):
            with open(f"/proc/{pid}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
            kids[argv[argv.index(b"--instance") + 1].decode()] = (pid, argv)
        standby = {n: a[a.index(b"--standby-for") + 1].decode() for n, (_, a) in kids.items()}
        assert standby == {"main-0": "main-1", "main-1": "main-2", "main-2": "main-0"}
        plants = [f"w{i}" for i in range(9)]
        of1 = [p for p in plants if owner_by_rule(p, names) == "main-1"]
        assert of1
        for p in plants:
            owner = names.index(owner_by_rule(p, names))
            assert req(port + owner, "PUT", f"/v1/plants/{p}", SPEC)[0] == 200
        time.sleep(0.5)  # the creation snapshots reach the standbys
        os.kill(kids["main-1"][0], signal.SIGKILL)

        def owners():
            st, body = req(port, "GET", "/v1/plants")
            return {e["plant"]: e["owner"] for e in json.loads(body)["plants"]} if st == 200 \
                else {}

        seen = {}

        def on_0():
            seen.update(owners())
            return all(seen.get(p) == "main-0" for p in of1)

        try:
            _wait(on_0, 60, "main-1's plants on main-0")
        except AssertionError as e:
            raise AssertionError(f"{e}: {sorted(of1)} of main-1, last listed {seen}") from None
        for p in of1:
            st, body = req(port, "GET", f"/v1/plants/{p}/state")
            assert st == 200 and json.loads(body)["plant"] == p
        _wait(lambda: http_ready(port + 1), 90, "main-1 started again")
        assert sup.poll() is None
        got = owners()
        assert all(got[p] == "main-0" for p in of1)  # not claimed back at a lower epoch
        assert {got[p] for p in plants if p not in of1} <= {"main-0", "main-2"}
        sup.send_signal(signal.SIGTERM)
        sup.wait(60)
        assert sup.returncode == 0, (tmp_path / "log").read_text()[-3000:]
    finally:
        _stop([sup])
        log.close()
