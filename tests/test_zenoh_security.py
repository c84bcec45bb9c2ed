"""zenoh security (SPEC §5 Security): the start check, the settings and, with real zenoh
sessions on loopback over TCP and TLS, the shipped ACL template (deploy/zenoh-acl.json5).

Certificates and passwords are made at test time (tests/zenoh_pki.py); multicast scouting
is off and every port is a free one. The rows of the threat model in docs/service.md
(Security) name the tests here that cover them.
"""

from __future__ import annotations

import json
import os
import queue
import secrets
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
import zenoh
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from service_helpers import csi_rows, make_app, outcome
from zenoh_pki import CA, credentials

from service.__main__ import settings_from
from service.config import PACKAGE_ROOT, Settings
from service.zenoh_security import ZenohSecurityError, client_config, posture, service_config
from sim.harness import Harness
from sim.service_proc import ServiceProcess, free_port
from sim.transports import (
    HttpTransport,
    TransportError,
    ZenohAuth,
    ZenohTransport,
    parse_drops,
    zenoh_config,
)
from wncs.scenario import load

ACL = PACKAGE_ROOT / "deploy" / "zenoh-acl.json5"
TOKEN = "t0ken-of-the-tests"
POLICY = "sa_aoi+sa_lqr"
D, L = 10, 5
USERS = ("controller", "gateway-default", "gateway-line2", "guest")  # guest: in no policy


# ----------------------------------------------------------------------- the start check
def _settings(token=TOKEN, **zenoh_settings) -> Settings:
    return Settings(security={"token": token}, zenoh={"enabled": True, **zenoh_settings})


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    """A users file, credentials, a CA with the service's certificate, the ACL template."""
    root = tmp_path_factory.mktemp("zenoh-files")
    users, creds = credentials(root, {u: secrets.token_hex(8) for u in USERS})
    ca = CA(root / "ca")
    cert, key = ca.issue("wncs-service")
    return {"users": users, "creds": creds, "ca": ca.pem, "cert": cert, "key": key, "root": root}


@pytest.mark.parametrize("zen, where", [
    ({"listen": ["tcp/127.0.0.1:7447"]}, "tcp/127.0.0.1:7447"),
    ({}, "tcp/[::]:0"),  # a zenoh peer listens even when told nothing
    ({"mode": "client", "connect": ["tcp/127.0.0.1:7447"]}, "tcp/127.0.0.1:7447"),
])
def test_token_beside_an_open_zenoh_is_refused_with_the_fix(zen, where):
    with pytest.raises(ZenohSecurityError) as e:
        service_config(_settings(**zen))
    msg = str(e.value)
    assert "\n" not in msg and where in msg and "--zenoh-insecure" in msg
    assert ("WNCS_ZENOH__CREDENTIALS" if "connect" in zen else "WNCS_ZENOH__USERS") in msg
    # asked for explicitly: it starts, with a warning that says what is open
    conf, warnings = service_config(_settings(insecure=True, **zen))
    assert any("WNCS_ZENOH__INSECURE" in w and where in w for w in warnings)
    # no HTTP token: nothing is guarded, nothing to refuse
    assert service_config(_settings(token=None, **zen))[1] == []


def test_authenticated_zenoh_starts_and_warns_about_what_is_left_open(files):
    tcp = {"listen": ["tcp/127.0.0.1:7447"]}
    conf, warnings = service_config(_settings(users=files["users"], **tcp))
    assert posture(conf)["authenticated"]
    text = " ".join(warnings)
    assert "WNCS_ZENOH__ACL" in text and "not encrypted" in text
    assert "WNCS_SECURITY__READ_TOKEN" in text
    tls = dict(listen=["tls/127.0.0.1:7447"], tls_cert=files["cert"], tls_key=files["key"],
               acl=ACL)
    s = _settings(users=files["users"], **tls)
    s.security.read_token = s.security.token
    assert service_config(s)[1] == []
    # mutual TLS authenticates on tls/ endpoints only: a tcp/ one beside them is refused
    mtls = dict(tls, tls_ca=files["ca"], mtls=True)
    assert posture(service_config(_settings(**mtls))[0])["authenticated"]
    with pytest.raises(ZenohSecurityError, match="tcp/127.0.0.1:7448"):
        service_config(_settings(**{**mtls, "listen": tls["listen"] + ["tcp/127.0.0.1:7448"]}))
    # a client of a router, with credentials of its own
    conf, _ = service_config(_settings(mode="client", connect=["tcp/127.0.0.1:7447"],
                                       credentials=files["creds"]["controller"]))
    assert posture(conf)["authenticated"]
    # the template ACL reaches zenoh's config as zenoh parsed it
    acl = json.loads(service_config(_settings(users=files["users"], acl=ACL, **tcp))[0]
                     .get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"


def test_settings_that_cannot_work_say_which_and_why(files, tmp_path):
    bad_acl = tmp_path / "acl.json5"
    bad_acl.write_text('{access_control: {enabled: true, rules: [{id: "r", messages: '
                       '["write"], key_exprs: ["wncs/**"], permission: "allow"}]}}')
    bad_creds = tmp_path / "creds"
    bad_creds.write_text("no colon here\n")
    tls = {"listen": ["tls/127.0.0.1:7447"]}
    cases = [
        ({"tls_cert": files["cert"]}, "WNCS_ZENOH__TLS_KEY"),
        ({"mtls": True, "users": files["users"]}, "WNCS_ZENOH__TLS_CA"),
        ({**tls, "users": files["users"]}, "without a certificate"),
        ({"users": tmp_path / "missing"}, "WNCS_ZENOH__USERS"),
        ({"users": files["users"], "acl": bad_acl}, "WNCS_ZENOH__ACL"),
        ({"credentials": bad_creds, "users": files["users"]}, "user:password"),
    ]
    for zen, fix in cases:
        with pytest.raises(ZenohSecurityError, match=fix):
            service_config(_settings(**zen))
    with pytest.raises(ZenohSecurityError, match="tls/HOST:PORT"):
        client_config(["tcp/127.0.0.1:7447"], ca=files["ca"])
    with pytest.raises(ValueError, match="--zenoh-cert"):
        ZenohAuth(ca=str(files["ca"])).service_args()  # a TLS listener needs a certificate


def test_settings_from_the_environment_and_flags(files, monkeypatch):
    monkeypatch.setenv("WNCS_ZENOH__USERS", str(files["users"]))
    monkeypatch.setenv("WNCS_ZENOH__TLS_CA", str(files["ca"]))
    monkeypatch.setenv("WNCS_SECURITY__READ_TOKEN", "r")
    s = settings_from(["--listen", "tls/127.0.0.1:7447", "--zenoh-cert", str(files["cert"]),
                       "--zenoh-key", str(files["key"]), "--zenoh-mtls", "--zenoh-acl",
                       str(ACL), "--zenoh-insecure"])
    z = s.zenoh
    assert z.enabled and z.users == files["users"] and z.tls_ca == files["ca"]
    assert (z.tls_cert, z.tls_key, z.mtls, z.acl, z.insecure) == (
        files["cert"], files["key"], True, ACL, True)
    assert s.security.read_token.get_secret_value() == "r"


def test_python_m_service_refuses_with_one_line_and_status_2():
    env = {k: v for k, v in os.environ.items() if not k.startswith("WNCS_")}
    env["WNCS_SECURITY__TOKEN"] = TOKEN
    p = subprocess.run([sys.executable, "-m", "service", "--port", str(free_port()),
                        "--listen", f"tcp/127.0.0.1:{free_port()}"],
                       capture_output=True, text=True, env=env, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: zenoh accepts peers without "
                                                   "authentication")
    # the harness's service process says why it did not come up
    with pytest.raises(RuntimeError, match="WNCS_ZENOH__USERS"):
        ServiceProcess(free_port(), ["--listen", f"tcp/127.0.0.1:{free_port()}"],
                       env={"WNCS_SECURITY__TOKEN": TOKEN}).start()


def test_the_template_gives_no_peer_the_service_outputs_and_step_to_controllers_only():
    """Read as zenoh parsed it: no rule lets a peer put on schedule, downlink or cmd, or
    declare a queryable; queries go to the controller subjects alone."""
    acl = json.loads(zenoh.Config.from_file(str(ACL)).get_json("access_control"))
    assert acl["enabled"] and acl["default_permission"] == "deny"
    rules = {r["id"]: r for r in acl["rules"]}
    subjects = {s["id"]: s for s in acl["subjects"]}
    outputs = [zenoh.KeyExpr(k) for k in ("wncs/p/schedule", "wncs/p/downlink",
                                          "wncs/p/actuator/0/cmd", "wncs/p/step")]
    cluster = [zenoh.KeyExpr(k) for k in ("wncs/@owner/p/a/0", "wncs/@instance/a",
                                          "wncs/@state/a/p")]
    for pol in acl["policies"]:
        names = {n for s in pol["subjects"] for n in
                 (subjects[s].get("usernames") or []) +
                 (subjects[s].get("cert_common_names") or [])}
        if names == {"instance"}:  # a sharded service's own instances (Scale-out)
            continue
        for rid in pol["rules"]:
            # the scale-out keys are the instances' alone
            assert not any(zenoh.KeyExpr(k).intersects(c) for k in rules[rid]["key_exprs"]
                           for c in cluster), rid
            r = rules[rid]
            ingress = "ingress" in (r.get("flows") or ["ingress", "egress"])
            if not ingress or r["permission"] != "allow":
                continue
            keys = [zenoh.KeyExpr(k) for k in r["key_exprs"]]
            if "put" in r["messages"]:
                assert not any(k.intersects(o) for k in keys for o in outputs), rid
            assert "declare_queryable" not in r["messages"] and "reply" not in r["messages"]
            if "query" in r["messages"]:
                names = {n for s in pol["subjects"] for n in
                         (subjects[s].get("usernames") or []) +
                         (subjects[s].get("cert_common_names") or [])}
                assert names == {"controller"}, pol


# ----------------------------------------------------------------------- live sessions
@dataclass
class Bench:
    """A secured service process and the identities that may or may not reach it."""

    url: str
    endpoint: str
    auth: dict[str, ZenohAuth]  # who: what they present
    http: HttpTransport
    svc: ServiceProcess = field(repr=False)

    def open(self, who: str):
        return zenoh.open(zenoh_config(self.endpoint, auth=self.auth[who]))


def _bench(kind: str, root: Path):
    """``kind``: tcp (user/password), tls (TLS + user/password), mtls (certificates)."""
    passwords = {u: secrets.token_hex(8) for u in USERS}
    users, creds = credentials(root / "users", passwords)
    wrong = root / "wrong.credentials"
    wrong.write_text("gateway-line2:not-its-password\n")
    ca = CA(root / "ca")
    cert, key = ca.issue("wncs-service")
    zport = free_port()
    args = ["--token", TOKEN, "--policy", POLICY, "--zenoh-acl", str(ACL)]
    if kind == "tcp":
        endpoint = f"tcp/127.0.0.1:{zport}"
        args += ["--zenoh-users", str(users)]
        auth = {u: ZenohAuth(credentials=str(f)) for u, f in creds.items()}
        auth["anonymous"], auth["wrong"] = ZenohAuth(), ZenohAuth(credentials=str(wrong))
    elif kind == "tls":
        endpoint = f"tls/127.0.0.1:{zport}"
        args += ["--zenoh-users", str(users), "--zenoh-cert", str(cert), "--zenoh-key",
                 str(key)]
        auth = {u: ZenohAuth(credentials=str(f), ca=str(ca.pem)) for u, f in creds.items()}
        auth["anonymous"] = ZenohAuth(ca=str(ca.pem))
        auth["wrong"] = ZenohAuth(credentials=str(wrong), ca=str(ca.pem))
    else:
        endpoint = f"tls/127.0.0.1:{zport}"
        args += ["--zenoh-ca", str(ca.pem), "--zenoh-cert", str(cert), "--zenoh-key", str(key),
                 "--zenoh-mtls"]
        auth = {}
        for u in USERS:
            c, k = ca.issue(u)
            auth[u] = ZenohAuth(ca=str(ca.pem), cert=str(c), key=str(k))
        auth["anonymous"] = ZenohAuth(ca=str(ca.pem))  # no certificate of its own
        rogue = CA(root / "rogue", "someone else's CA")  # the right name, the wrong CA
        c, k = rogue.issue("gateway-line2")
        auth["wrong"] = ZenohAuth(ca=str(ca.pem), cert=str(c), key=str(k))
    svc = ServiceProcess(free_port(), args + ["--listen", endpoint],
                         env={"WNCS_LOG_LEVEL": "warning"}, log_path=str(root / "service.log"))
    svc.env = {k: v for k, v in svc.env.items()
               if not k.startswith("WNCS_") or k == "WNCS_LOG_LEVEL"}
    svc.start()
    return Bench(svc.url, endpoint, auth, HttpTransport(svc.url, token=TOKEN), svc)


@pytest.fixture(scope="module", params=["tcp", "tls", pytest.param("mtls", marks=pytest.mark.slow)])
def bench(request, tmp_path_factory):
    b = _bench(request.param, tmp_path_factory.mktemp(f"bench-{request.param}"))
    try:
        yield b
    finally:
        b.svc.stop()


def _families(text: str) -> dict:
    out = {}
    for fam in text_string_to_metric_families(text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def _sessions(fams, event) -> float:
    return fams.get(("wncs_zenoh_sessions_total", (("event", event),)), 0.0)


def _of_plant(fams, plant) -> dict:
    return {k: v for k, v in fams.items() if ("plant", plant) in k[1]}


def _listen(session, key, into):
    return session.declare_subscriber(key, lambda s: into.put((str(s.key_expr),
                                                               json.loads(s.payload.to_bytes()))))


def _attack(session, rep0, csis, heard: list):
    """Everything a peer could try on plant line2 at open slot 0: listen to its outputs,
    put slot 0's packets and slot 1's CSI and uplink frame, spoof its outputs, then step
    slot 2 over the queryable. Returns the step replies it got and its subscribers."""
    subs = [session.declare_subscriber(k, lambda s: heard.append(str(s.key_expr)),
                                       allowed_origin=zenoh.Locality.REMOTE)
            for k in ("wncs/line2/schedule", "wncs/line2/downlink",
                      "wncs/line2/actuator/*/cmd", "wncs/**")]
    time.sleep(0.3)  # the declarations travel (or are refused)
    meas, acks = outcome(rep0)
    for m in meas:
        session.put(f"wncs/line2/sensor/{m['sensor']}", json.dumps({"slot": 0, "value": 9.0}))
    for n in acks:
        session.put(f"wncs/line2/ack/{n}", json.dumps({"slot": 0}))
    session.put("wncs/line2/csi", json.dumps({"slot": 1, "csi": csis[0]}))
    session.put("wncs/line2/uplink", json.dumps({"slot": 1, "csi": csis[0],
                                                 "measurements": [], "acks": []}))
    session.put("wncs/line2/actuator/0/cmd", json.dumps({"slot": 0, "u": 1e6}))
    session.put("wncs/line2/schedule", json.dumps({"slot": 0, "commands": []}))
    time.sleep(0.3)
    body = json.dumps({"slot": 2, "csi": csis[1], "measurements": [], "acks": []})
    return list(session.get("wncs/line2/step", payload=body, timeout=0.5)), subs


def test_unauthorised_peers_can_neither_step_nor_inject_nor_read(bench):
    """Anonymous and wrong credentials: no session. A user in no policy, and the gateway of
    plant default going for plant line2: connected, yet every step, packet and command of
    line2 is refused. line2's state does not move; the service counts the two sessions
    that authenticated and nothing else; the authorised gateway is served meanwhile."""
    http = bench.http
    http.create("line2", {"scenario": "L5-N5-M5", "policy": POLICY, "seed": 0})
    rng = np.random.default_rng(7)
    gw = bench.open("gateway-line2")
    sched, cmds = queue.Queue(), queue.Queue()
    keep = [_listen(gw, "wncs/line2/schedule", sched),
            _listen(gw, "wncs/line2/actuator/*/cmd", cmds)]
    time.sleep(0.3)
    csi0 = csi_rows(rng, D, L)
    gw.put("wncs/line2/csi", json.dumps({"slot": 0, "csi": csi0}))
    _, rep0 = sched.get(timeout=5)
    assert rep0["slot"] == 0
    state0 = http.state("line2")
    before = _families(http.metrics_text())
    csi1 = csi_rows(rng, D, L)

    refused, attackers = [], {}
    for who in ("anonymous", "wrong", "guest", "gateway-default"):
        try:
            s = bench.open(who)
        except zenoh.ZError:
            refused.append(who)
            continue
        heard: list = []
        replies, subs = _attack(s, rep0, (csi1, csi_rows(rng, D, L)), heard)
        attackers[who] = (s, heard, replies)
        keep += subs
    assert refused == ["anonymous", "wrong"]
    assert sorted(attackers) == ["gateway-default", "guest"]
    time.sleep(0.5)
    assert all(replies == [] for _, _, replies in attackers.values())
    assert http.state("line2") == state0  # neither a step nor a packet got in
    after = _families(http.metrics_text())
    assert _of_plant(after, "line2") == _of_plant(before, "line2")  # nothing seen, nothing dropped
    assert _sessions(after, "opened") - _sessions(before, "opened") == 2
    assert cmds.qsize() == len(rep0["commands"])  # no spoofed command came to the actuators
    assert sched.empty()

    # the authorised gateway closes slot 0 with its packets: it gets schedule and commands
    meas, acks = outcome(rep0)
    for m in meas:
        gw.put(f"wncs/line2/sensor/{m['sensor']}", json.dumps({"slot": 0, "value": m["value"]}))
    for n in acks:
        gw.put(f"wncs/line2/ack/{n}", json.dumps({"slot": 0}))
    gw.put("wncs/line2/csi", json.dumps({"slot": 1, "csi": csi1}))
    _, rep1 = sched.get(timeout=5)
    assert rep1["slot"] == 1 and http.state("line2")["slot"] == 1
    want = {(f"wncs/line2/actuator/{c['actuator']}/cmd", 1, c["u"]) for c in rep1["commands"]}
    got = set()
    while len(got) < len(want) + len(rep0["commands"]):
        key, c = cmds.get(timeout=5)
        got.add((key, c["slot"], c["u"]))
    assert want <= got and all(c[1] in (0, 1) for c in got) and all(c[2] != 1e6 for c in got)
    # the controller steps line2 over the queryable; the attackers heard none of it
    ctl = bench.open("controller")
    body = json.dumps({"slot": 2, "csi": csi_rows(rng, D, L)})
    replies = list(ctl.get("wncs/line2/step", payload=body, timeout=5))
    assert len(replies) == 1 and json.loads(replies[0].ok.payload.to_bytes())["slot"] == 2
    time.sleep(0.3)
    assert {who: heard for who, (_, heard, _) in attackers.items()} == {
        "gateway-default": [], "guest": []}
    for s in [gw, ctl] + [a[0] for a in attackers.values()]:
        s.close()
    del keep


def test_an_open_front_lets_anyone_step_inject_and_read():
    """The control of the test above: without authentication and ACL the same attacks by
    an anonymous peer all succeed (what issue 14 found), so that test can fail."""
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    with TestClient(make_app(policy=POLICY, zenoh={"enabled": True,
                                                   "listen": [endpoint]})) as client:
        client.put("/v1/plants/line2", json={"policy": POLICY})
        rng = np.random.default_rng(7)
        s = zenoh.open(zenoh_config(endpoint))
        sched = queue.Queue()
        keep = _listen(s, "wncs/line2/schedule", sched)
        time.sleep(0.3)
        s.put("wncs/line2/csi", json.dumps({"slot": 0, "csi": csi_rows(rng, D, L)}))
        _, rep0 = sched.get(timeout=5)
        heard: list = []
        replies, subs = _attack(s, rep0, (csi_rows(rng, D, L), csi_rows(rng, D, L)), heard)
        assert len(replies) == 1 and replies[0].ok is not None  # it stepped slot 2
        assert client.get("/v1/plants/line2/state").json()["slot"] == 2
        # its CSI closed slot 1, whose schedule it heard; and the commands, when any
        assert "wncs/line2/schedule" in heard
        s.close()
        del keep, subs


class QueryTransport:
    """A controller: each slot one query on ``wncs/{plant}/step``; plants made over HTTP."""

    def __init__(self, endpoint: str, auth: ZenohAuth, http: HttpTransport):
        self.session = zenoh.open(zenoh_config(endpoint, auth=auth))
        self.http = http

    def create(self, plant_id, spec):
        return self.http.create(plant_id, spec)

    def step(self, plant_id, body, deadline_s, duplicate=False, late=False):
        replies = list(self.session.get(f"wncs/{plant_id}/step", payload=json.dumps(body),
                                        timeout=5.0))
        if len(replies) != 1 or replies[0].ok is None:
            raise TransportError(f"slot {body['slot']}: no step reply")
        return json.loads(replies[0].ok.payload.to_bytes())

    def drops(self, plant_ids):
        return parse_drops(self.http.metrics_text(), plant_ids)

    def close(self):
        self.session.close()


def test_authorised_device_and_controller_trajectories_equal_http(bench):
    """Over the secured front, the gateway of line2 (pub/sub, every device on its key) and
    the controller (the queryable) drive the same seed to HTTP's trajectory."""
    sc = load(PACKAGE_ROOT / "scenarios" / "L5-N5-M5.json")
    spec = {"scenario": sc.name, "policy": POLICY, "seed": 0}
    slots = 60

    def run(tr, plant, zenoh_create=False):
        h = Harness(sc, tr, n_plants=1, seed=0, pacing=False)
        h.ids = [plant]
        if zenoh_create:
            tr.create(plant, spec, sc.M, sc.N)
        else:
            tr.create(plant, spec)
        runs = h.run(slots)
        tr.close()
        assert runs[0].missed == 0, runs[0].errors[:3]
        assert h.dropped == {}, h.dropped
        return runs[0]

    ref = run(HttpTransport(bench.url, token=TOKEN), "twin")
    dev = run(ZenohTransport(bench.endpoint, create_url=bench.url, token=TOKEN,
                             auth=bench.auth["gateway-line2"], lockstep_timeout_s=5.0),
              "line2", zenoh_create=True)
    ctl = run(QueryTransport(bench.endpoint, bench.auth["controller"], bench.http), "line2")
    assert dev.true_cost == ref.true_cost and dev.est_cost == ref.est_cost
    assert ctl.true_cost == ref.true_cost and ctl.est_cost == ref.est_cost


def test_a_client_refused_by_the_service_says_so(bench):
    with pytest.raises(TransportError, match="refused the credentials or certificate"):
        ZenohTransport(bench.endpoint, auth=bench.auth["anonymous"])


# ----------------------------------------------------------------------- HTTP reads
READS = ("/v1/plants/default/state", "/v1/plants/default", "/v1/model", "/metrics")


def test_a_read_token_guards_state_configuration_model_and_metrics():
    """With WNCS_SECURITY__READ_TOKEN the reads need it (or the token); liveness and
    readiness stay open; the read token does not write. Without one, reads are open."""
    app = make_app(policy=POLICY, security={"token": TOKEN, "read_token": "r34d"})
    with TestClient(app) as c:
        for path in READS:
            for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": "r34d"}):
                r = c.get(path, headers=headers)
                assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", path
            for token in ("r34d", TOKEN):
                assert c.get(path, headers={"Authorization": f"Bearer {token}"}) \
                    .status_code == 200, path
        assert c.get("/healthz").status_code == 200 and c.get("/readyz").status_code == 200
        reader = {"Authorization": "Bearer r34d"}
        assert c.put("/v1/plants/x", json={}, headers=reader).status_code == 401
        assert c.post("/step", json={"slot": 0, "csi": [[1e-7] * L] * D},
                      headers=reader).status_code == 401
    with TestClient(make_app(policy=POLICY, security={"token": TOKEN})) as c:
        assert all(c.get(path).status_code == 200 for path in READS)
