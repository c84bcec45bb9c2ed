"""Scale-out: the sharding rule, instances on one zenoh router, discovery, redirects and
``--workers`` (docs/service.md, Scale-out).

The rule is checked against an independent computation of rendezvous hashing and by its
properties; three instances (in-process apps, a router session) on loopback show that
each plant is created on its owner, that zenoh delivers a plant's traffic to its owner
only, that every instance lists every plant with its owner and that a request for a plant
owned elsewhere is redirected there. The slow tests start ``python -m service router``,
three ``python -m service`` instances and ``--workers 2`` as processes.
"""

from __future__ import annotations

import hashlib
import http.client
import json
import os
import signal
import subprocess
import sys
from urllib.parse import urlparse

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st
from pydantic import ValidationError
from service_helpers import ROOT, csi_rows, free_port, make_app
from service_helpers import http_ready as _ready
from service_helpers import stop_processes as _stop
from service_helpers import wait_until as _wait

from service.cluster import Cluster, ClusterError, owner_by_rule, plant_of
from service.config import Settings
from service.supervisor import router_config, worker_argv
from sim.transports import zenoh_config

NAMES = ("a", "b", "c")
POLICY = "aoi_greedy+lqr"  # no model: the instances start fast
D, L = 10, 5


def _hrw(plant, instances):
    """Rendezvous hashing written out: the instance whose sha256(instance NUL plant) has the
    largest leading 64 bits."""
    best, best_w = None, -1
    for inst in instances:
        h = hashlib.sha256(inst.encode() + b"\x00" + plant.encode()).hexdigest()
        w = int(h[:16], 16)
        if w > best_w or (w == best_w and inst < best):
            best, best_w = inst, w
    return best


# ------------------------------------------------------------------ the rule
def test_the_rule_is_rendezvous_hashing_with_the_explicit_map_first():
    plants = [f"plant{i}" for i in range(300)] + ["default", "line2"]
    owners = [owner_by_rule(p, NAMES) for p in plants]
    assert owners == [_hrw(p, NAMES) for p in plants]
    counts = {n: owners.count(n) for n in NAMES}
    assert sum(counts.values()) == len(plants) and all(70 <= c <= 130 for c in counts.values())
    assert owner_by_rule("plant0", NAMES, {"plant0": "c", "x": "a"}) == "c"
    assert owner_by_rule("plant1", NAMES, {"plant0": "c"}) == _hrw("plant1", NAMES)
    # the order in which the instances are named does not matter
    assert [owner_by_rule(p, ("c", "a", "b")) for p in plants] == owners


@settings(max_examples=200, deadline=None)
@given(plant=st.from_regex(r"[A-Za-z0-9_-][A-Za-z0-9_.-]{0,20}", fullmatch=True),
       names=st.lists(st.from_regex(r"[a-z][a-z0-9]{0,6}", fullmatch=True), min_size=2,
                      max_size=6, unique=True))
def test_removing_an_instance_moves_only_its_plants(plant, names):
    owner = owner_by_rule(plant, names)
    assert owner in names
    for gone in names:
        rest = [n for n in names if n != gone]
        if gone != owner:
            assert owner_by_rule(plant, rest) == owner
        else:
            assert owner_by_rule(plant, rest) == _hrw(plant, rest)


def test_cluster_settings_refuse_what_cannot_work():
    with pytest.raises(ValidationError, match="not one of"):
        Settings(cluster={"instance": "d", "instances": list(NAMES)})
    with pytest.raises(ValidationError, match="twice"):
        Settings(cluster={"instance": "a", "instances": ["a", "a"]})
    with pytest.raises(ValidationError, match="gives plant"):
        Settings(cluster={"instance": "a", "instances": ["a", "b"], "assign": {"p": "z"}})
    with pytest.raises(ValidationError, match="letters"):
        Settings(cluster={"instance": "a", "instances": ["a", "@b"]})
    with pytest.raises(ValueError, match="zenoh"):  # sharding needs the zenoh network
        Cluster(Settings(cluster={"instance": "a", "instances": ["a", "b"]}))
    single = Cluster(Settings())
    assert not single.sharded and single.owns("anything") and single.url == \
        "http://127.0.0.1:8000"


def test_which_requests_name_a_plant():
    def scope(method, path, qs=b""):
        return {"method": method, "path": path, "query_string": qs}

    assert plant_of(scope("POST", "/step")) == "default"
    assert plant_of(scope("GET", "/step")) is None  # no such route: 405 here
    assert plant_of(scope("PUT", "/v1/plants/p1")) == "p1"
    assert plant_of(scope("POST", "/v1/plants/p1/step")) == "p1"
    assert plant_of(scope("GET", "/v1/plants/p1/state")) == "p1"
    assert plant_of(scope("POST", "/v1/plants/p1/reset")) == "p1"
    assert plant_of(scope("GET", "/v1/plants")) is None
    assert plant_of(scope("GET", "/v1/model", b"plant=p2")) == "p2"
    assert plant_of(scope("GET", "/v1/model")) == "default"
    assert plant_of(scope("GET", "/v1/plants/..bad")) is None  # 422 here


def test_workers_get_the_flags_the_supervisor_does_not_set():
    argv = ["--workers", "2", "--port=9000", "--listen", "tcp/0.0.0.0:7447", "--policy", "x",
            "--zenoh", "--connect", "tcp/r:7447", "--state-dir", "/s", "--instance=e",
            "--mode", "peer"]
    assert worker_argv(argv) == ["--policy", "x", "--state-dir", "/s"]


def test_the_router_takes_the_security_settings(tmp_path):
    users = tmp_path / "users"
    users.write_text("svc:secret\n")
    conf, warnings = router_config(Settings(zenoh={"listen": ["tcp/127.0.0.1:7999"]}))
    assert json.loads(conf.get_json("mode")) == "router"
    assert warnings and "without authentication" in warnings[0]
    conf, warnings = router_config(Settings(zenoh={"listen": ["tcp/127.0.0.1:7999"],
                                                   "users": str(users)}))
    assert json.loads(conf.get_json("transport/auth/usrpwd/dictionary_file")) == str(users)
    assert warnings == []


# ------------------------------------------------------------------ three instances
def _router(port):
    conf, _ = router_config(Settings(zenoh={"listen": [f"tcp/127.0.0.1:{port}"]}))
    return zenoh.open(conf)


def _instance(name, router_port, **extra):
    return make_app(policy=POLICY, cluster={"instance": name, "instances": list(NAMES),
                                            "url": f"http://{name}.test:80"},
                    zenoh={"enabled": True, "mode": "client",
                           "connect": [f"tcp/127.0.0.1:{router_port}"]}, **extra)





@pytest.fixture
def cluster():
    port = free_port()
    router = _router(port)
    clients = {}
    try:
        for n in NAMES:
            clients[n] = TestClient(_instance(n, port)).__enter__()
        yield port, clients
    finally:
        for c in clients.values():
            c.__exit__(None, None, None)
        router.close()


def _follow(clients, method, path, **kw):
    """The request on instance a, and again on the instance a 307 names (at most once)."""
    r = clients["a"].request(method, path, follow_redirects=False, **kw)
    if r.status_code != 307:
        return "a", r
    loc = urlparse(r.headers["location"])
    owner = loc.hostname.split(".")[0]
    assert loc.path == path
    r2 = clients[owner].request(method, path + (f"?{loc.query}" if loc.query else ""),
                                follow_redirects=False, **kw)
    assert r2.status_code != 307  # one hop: the owner serves its plant
    return owner, r2


def test_three_instances_shard_list_redirect_and_route(cluster):
    port, clients = cluster
    plants = [f"p{i}" for i in range(9)]
    owner = {p: owner_by_rule(p, NAMES) for p in [*plants, "default"]}
    assert len(set(owner.values())) == 3  # these ids land on every instance
    # the plant default exists on its owner only
    for n, c in clients.items():
        assert ("default" in c.app.state.svc.plants) == (owner["default"] == n)
    # every plant created through instance a lands on its owner
    for p in plants:
        who, r = _follow(clients, "PUT", f"/v1/plants/{p}",
                         json={"scenario": "L5-N5-M5", "policy": POLICY})
        assert r.status_code == 200 and who == owner[p], (p, who, r.text)
    for n, c in clients.items():
        assert sorted(c.app.state.svc.plants.plants) == sorted(
            p for p, o in owner.items() if o == n)

    # every instance lists every plant, its owner and the owner's address
    want = [{"plant": p, "owner": o, "url": f"http://{o}.test:80"}
            for p, o in sorted(owner.items())]
    for n, c in clients.items():
        _wait(lambda c=c: c.get("/v1/plants").json()["plants"] == want, what=f"listing on {n}")
        assert c.get("/v1/plants").json()["instance"] == n

    # a plant owned elsewhere: 307 to the owner (path and query kept); nobody's: 404
    for p, o in owner.items():
        for n, c in clients.items():
            for method, path in (("GET", f"/v1/plants/{p}/state"), ("GET", f"/v1/plants/{p}"),
                                 ("POST", f"/v1/plants/{p}/reset")):
                r = c.request(method, path, follow_redirects=False)
                if n == o:
                    assert r.status_code == 200, (n, path)
                else:
                    assert r.status_code == 307, (n, path, r.text)
                    assert r.headers["location"] == f"http://{o}.test:80{path}"
            if n != o:
                r = c.get("/v1/model", params={"plant": p}, follow_redirects=False)
                assert r.headers["location"] == f"http://{o}.test:80/v1/model?plant={p}"
    body = {"slot": 0, "csi": csi_rows(np.random.default_rng(0), D, L)}
    for n, c in clients.items():
        r = c.post("/step", json=body, follow_redirects=False)
        if n == owner["default"]:
            assert r.status_code == 200
        else:
            assert r.status_code == 307
            assert r.headers["location"] == f"http://{owner['default']}.test:80/step"
        assert c.get("/v1/plants/nobody/state").status_code == 404

    # zenoh routes each plant's traffic to its owner only
    seen = {n: [] for n in NAMES}
    for n, c in clients.items():
        front = c.app.state.svc.zenoh
        front._hand_over = (lambda item, n=n, orig=front._hand_over:
                            (seen[n].append(item[1]), orig(item))[1])
    dev = zenoh.open(_client_conf(port))
    try:
        rng = np.random.default_rng(1)
        for p in plants:
            dev.put(f"wncs/{p}/uplink", json.dumps(
                {"slot": 3, "csi": csi_rows(rng, D, L)}).encode())
        for p in plants:
            replies = list(dev.get(f"wncs/{p}/step", payload=json.dumps(
                {"slot": 3, "csi": csi_rows(rng, D, L)}).encode(), timeout=5.0))
            assert len(replies) == 1  # one queryable answers: the owner's
        for p in plants:
            c = clients[owner[p]]
            _wait(lambda c=c, p=p: c.get(f"/v1/plants/{p}/state").json()["slot"] == 3,
                  what=f"{p} stepped over zenoh")
    finally:
        dev.close()
    for n in NAMES:
        keys = {k.split("/")[1] for k in seen[n]}
        assert keys == {p for p in plants if owner[p] == n}, (n, seen[n])

    # a deleted plant is no longer listed anywhere
    gone = plants[0]
    who, r = _follow(clients, "DELETE", f"/v1/plants/{gone}")
    assert r.status_code == 204 and who == owner[gone]
    for n, c in clients.items():
        _wait(lambda c=c: gone not in {e["plant"] for e in c.get("/v1/plants").json()["plants"]},
              what=f"{gone} unlisted on {n}")
        assert c.get(f"/v1/plants/{gone}").status_code == 404


def _client_conf(port):
    return zenoh_config(f"tcp/127.0.0.1:{port}", mode="client")


def test_an_instance_refuses_a_taken_name_and_another_rule():
    port = free_port()
    router = _router(port)
    try:
        with TestClient(_instance("a", port)):
            twin = TestClient(_instance("a", port))
            with pytest.raises(ClusterError, match="already answers"):
                twin.__enter__()
            other = make_app(policy=POLICY, cluster={"instance": "b", "instances": ["a", "b"]},
                             zenoh={"enabled": True, "mode": "client",
                                    "connect": [f"tcp/127.0.0.1:{port}"]})
            with pytest.raises(ClusterError, match="shards over other instances"):
                TestClient(other).__enter__()
            # the refused left nothing on the network: b of the same rule starts
            with TestClient(_instance("b", port)) as b:
                assert b.get("/readyz").status_code == 200
    finally:
        router.close()


def test_a_single_instance_owns_every_plant():
    with TestClient(make_app(policy=POLICY)) as c:
        c.put("/v1/plants/line2", json={"scenario": "L5-N5-M5", "policy": POLICY})
        got = c.get("/v1/plants").json()
        assert got == {"instance": "main", "plants": [
            {"plant": "default", "owner": "main", "url": "http://127.0.0.1:8000"},
            {"plant": "line2", "owner": "main", "url": "http://127.0.0.1:8000"}]}
        assert c.get("/v1/plants/ghost", follow_redirects=False).status_code == 404


# ------------------------------------------------------------------ processes
def _get(port, path, timeout=2.0):
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
    try:
        c.request("GET", path)
        r = c.getresponse()
        return r.status, dict(r.getheaders()), r.read()
    finally:
        c.close()


def _service(args, log):
    return subprocess.Popen([sys.executable, "-m", "service", *args], stdout=log,
                            stderr=subprocess.STDOUT, cwd=ROOT,
                            env={**os.environ, "WNCS_LOG_LEVEL": "warning"})


@pytest.mark.slow
def test_router_and_three_instance_processes(tmp_path):
    zport = free_port()
    ports = {n: free_port() for n in NAMES}
    log = open(tmp_path / "log", "wb")
    procs = [_service(["router", "--listen", f"tcp/127.0.0.1:{zport}"], log)]
    try:
        for n in NAMES:
            procs.append(_service(
                ["--host", "127.0.0.1", "--port", str(ports[n]), "--policy", POLICY,
                 "--mode", "client", "--connect", f"tcp/127.0.0.1:{zport}",
                 "--instance", n, "--instances", ",".join(NAMES), "--assign", "fixed=c"], log))
        _wait(lambda: all(_ready(p) for p in ports.values()), 90, "instances ready")
        owner = {p: owner_by_rule(p, NAMES, {"fixed": "c"})
                 for p in ("default", "fixed", "q1", "q2", "q3", "q4")}
        for p in owner:
            if p == "default":
                continue
            port = ports["a"]
            for _ in range(2):  # the redirect, followed by hand
                c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
                c.request("PUT", f"/v1/plants/{p}", body=json.dumps(
                    {"scenario": "L5-N5-M5", "policy": POLICY}),
                    headers={"Content-Type": "application/json"})
                r = c.getresponse()
                r.read()
                c.close()
                if r.status != 307:
                    break
                port = urlparse(r.getheader("Location")).port
            assert r.status == 200 and port == ports[owner[p]], (p, r.status, port)
        want = [{"plant": p, "owner": o, "url": f"http://127.0.0.1:{ports[o]}"}
                for p, o in sorted(owner.items())]
        for n in NAMES:
            _wait(lambda n=n: json.loads(_get(ports[n], "/v1/plants")[2])["plants"] == want,
                  what=f"listing on {n}")
        status, headers, _ = _get(ports["a"] if owner["q1"] != "a" else ports["b"],
                                  "/v1/plants/q1/state")
        assert status == 307 and headers["location"] == \
            f"http://127.0.0.1:{ports[owner['q1']]}/v1/plants/q1/state"
        # an instance stopped: its plants are no longer listed (their tokens went)
        victim = owner["q1"]
        p = procs[1 + NAMES.index(victim)]
        _stop([p])
        assert p.returncode in (0, -signal.SIGTERM)  # uvicorn ends by the signal it caught
        other = next(n for n in NAMES if n != victim)
        _wait(lambda: all(e["owner"] != victim for e in
                          json.loads(_get(ports[other], "/v1/plants")[2])["plants"]),
              what="the stopped instance's plants unlisted")
        assert _get(ports[other], "/v1/plants/q1/state")[0] == 404
    finally:
        _stop(procs)
        log.close()
    assert all(p.returncode in (0, -signal.SIGTERM) for p in procs), \
        (tmp_path / "log").read_text()[-3000:]


def _alive(pid):
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:  # a zombie of ours is not alive
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _children(pid):
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


@pytest.mark.slow
@pytest.mark.parametrize("how", ["SIGTERM", "SIGKILL"])
def test_workers_start_shard_and_stop_with_their_supervisor(tmp_path, how):
    port = free_port()
    log = open(tmp_path / "log", "wb")
    sup = _service(["--workers", "2", "--host", "127.0.0.1", "--port", str(port),
                    "--policy", POLICY, "--listen", f"tcp/127.0.0.1:{free_port()}"], log)
    try:
        _wait(lambda: _ready(port) and _ready(port + 1), 90, "workers ready")
        kids = _children(sup.pid)
        assert len(kids) == 2
        names = ("main-0", "main-1")
        url = {"main-0": f"http://127.0.0.1:{port}", "main-1": f"http://127.0.0.1:{port + 1}"}
        want = [{"plant": "default", "owner": owner_by_rule("default", names),
                 "url": url[owner_by_rule("default", names)]}]
        for p in (port, port + 1):
            _wait(lambda p=p: json.loads(_get(p, "/v1/plants")[2])["plants"] == want,
                  what="default listed")
        sup.send_signal(getattr(signal, how))
        sup.wait(60)
        _wait(lambda: not any(_alive(k) for k in kids), 60, "workers gone")
        if how == "SIGTERM":
            assert sup.returncode == 0, (tmp_path / "log").read_text()[-3000:]
    finally:
        _stop([sup])
        for k in _children(sup.pid) if sup.poll() is None else []:
            os.kill(k, signal.SIGKILL)
        log.close()


@pytest.mark.slow
def test_the_simulator_drives_plants_of_both_workers_by_key(tmp_path):
    """``sim run`` over zenoh against ``--workers 2``: the plants are created through one
    worker (the 307s followed), their traffic goes by key to whichever worker owns each,
    and the trajectory is the in-process one of the same seed."""
    port, zport = free_port(), free_port()
    log = open(tmp_path / "log", "wb")
    sup = _service(["--workers", "2", "--host", "127.0.0.1", "--port", str(port),
                    "--policy", POLICY, "--listen", f"tcp/127.0.0.1:{zport}"], log)
    common = ["--plants", "4", "--slots", "40", "--no-pacing", "--policy", POLICY,
              "--seed", "3", "--json"]
    try:
        _wait(lambda: _ready(port) and _ready(port + 1), 90, "workers ready")
        out = subprocess.run(
            [sys.executable, "-m", "sim", "run", "--transport", "zenoh", "--connect",
             f"tcp/127.0.0.1:{zport}", "--url", f"http://127.0.0.1:{port}", *common],
            capture_output=True, text=True, cwd=ROOT, timeout=300)
        assert out.returncode == 0, out.stderr[-3000:]
        listed = json.loads(_get(port + 1, "/v1/plants")[2])["plants"]
    finally:
        _stop([sup])
        log.close()
    names = ("main-0", "main-1")
    assert {e["plant"]: e["owner"] for e in listed if e["plant"] != "default"} == {
        f"plant{i}": owner_by_rule(f"plant{i}", names) for i in range(4)}
    assert {e["owner"] for e in listed} == set(names)  # both workers serve plants
    ref = subprocess.run([sys.executable, "-m", "sim", "run", "--transport", "inproc",
                          *common], capture_output=True, text=True, cwd=ROOT, timeout=300)
    assert ref.returncode == 0, ref.stderr[-3000:]
    got, want = json.loads(out.stdout), json.loads(ref.stdout)
    assert got["J_true"] == want["J_true"] and got["J_est"] == want["J_est"]


@pytest.mark.slow
def test_workers_behind_an_authenticating_router(tmp_path):
    """``--workers 2`` with user/password on the router and an HTTP token: the workers join
    with the service's credentials, and a PUT through the wrong worker lands on its owner
    with the token sent again."""
    (tmp_path / "users").write_text("svc:s3cret\n")
    (tmp_path / "cred").write_text("svc:s3cret\n")
    port = free_port()
    log = open(tmp_path / "log", "wb")
    sup = _service(["--workers", "2", "--host", "127.0.0.1", "--port", str(port),
                    "--policy", POLICY, "--listen", f"tcp/127.0.0.1:{free_port()}",
                    "--zenoh-users", str(tmp_path / "users"),
                    "--zenoh-credentials", str(tmp_path / "cred"), "--token", "tok"], log)
    names = ("main-0", "main-1")
    plant = next(p for p in (f"plant{i}" for i in range(10))
                 if owner_by_rule(p, names) == "main-1")
    try:
        _wait(lambda: _ready(port) and _ready(port + 1), 90, "workers ready")
        headers = {"Content-Type": "application/json", "Authorization": "Bearer tok"}
        body = json.dumps({"scenario": "L5-N5-M5", "policy": POLICY})
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=10)
        c.request("PUT", f"/v1/plants/{plant}", body=body, headers=headers)
        r = c.getresponse()
        r.read()
        c.close()
        assert r.status == 307
        assert r.getheader("Location") == f"http://127.0.0.1:{port + 1}/v1/plants/{plant}"
        c = http.client.HTTPConnection("127.0.0.1", port + 1, timeout=10)
        c.request("PUT", f"/v1/plants/{plant}", body=body,
                  headers={"Content-Type": "application/json"})  # no token: refused
        assert c.getresponse().status == 401
        c.close()
        c = http.client.HTTPConnection("127.0.0.1", port + 1, timeout=10)
        c.request("PUT", f"/v1/plants/{plant}", body=body, headers=headers)
        assert c.getresponse().status == 200
        c.close()
        _wait(lambda: {e["plant"]: e["owner"] for e in json.loads(
            _get(port, "/v1/plants")[2])["plants"]}.get(plant) == "main-1",
              what="the plant listed on the other worker")
    finally:
        _stop([sup])
        log.close()
    assert sup.returncode == 0, (tmp_path / "log").read_text()[-3000:]


def test_zenoh_shared_memory_is_off_unless_the_config_file_names_it(tmp_path):
    from service.supervisor import without_shm

    conf = zenoh.Config()
    without_shm(conf)
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    conf, _ = router_config(Settings(zenoh={"listen": ["tcp/127.0.0.1:7999"]}))
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is False
    own = tmp_path / "z.json5"
    own.write_text('{ transport: { shared_memory: { enabled: true } } }')
    conf = zenoh.Config.from_file(str(own))
    without_shm(conf, own)
    assert json.loads(conf.get_json("transport/shared_memory/enabled")) is True
