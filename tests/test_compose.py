"""deploy/compose.yaml (docs/service.md, Scale-out): one zenoh router, instances a and b
standing by for each other, the simulator harness driving 40 plants by key through the
router, Prometheus scraping both instances (deploy/prometheus.yml), and the Dockerfile's
``sim`` stage.

Without a Docker engine and compose: the file is read and every command checked against
the CLI it runs (the service's flags parsed into its settings, the simulator's flags in
``python -m sim run --help``), the addresses against each other. Slow: the same topology
as processes on loopback, each process the compose service's command with its host names
and ports mapped to loopback ones (fewer plants and slots, unpaced), and the trajectory of
the run compared with the in-process one of the same seed.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from urllib.parse import urlparse

import pytest
import yaml
from service_helpers import ROOT, free_port
from test_scale_out import _get, _ready, _stop, _wait

from service.__main__ import settings_from
from service.cluster import owner_by_rule

COMPOSE = ROOT / "deploy" / "compose.yaml"
PROMETHEUS = ROOT / "deploy" / "prometheus.yml"
INSTANCES = {"instance-a": "a", "instance-b": "b"}
POLICY = "aoi_greedy+lqr"  # no model: the instances start fast (slow test)


def _services():
    return yaml.safe_load(COMPOSE.read_text())["services"]


def _image_env() -> dict[str, str]:
    """The runtime image's ENV (the Dockerfile's runtime stage), as the containers see it."""
    text = (ROOT / "Dockerfile").read_text()
    block = re.search(r"^ENV (.*?)(?=^\S)", text.split("AS runtime", 1)[1], re.S | re.M)
    env = {}
    for k, v in re.findall(r"(\w+)=('[^']*'|\S+)", block.group(1)):
        env[k] = v.strip("'")
    return env


def _settings(svc: dict, monkeypatch):
    """The settings an instance's container starts with: image ENV, compose environment,
    then its flags."""
    cmd = svc["command"]
    assert cmd[:3] == ["python", "-m", "service"]
    for k in [k for k in os.environ if k.startswith("WNCS_")]:
        monkeypatch.delenv(k)
    for k, v in {**_image_env(), **svc.get("environment", {})}.items():
        monkeypatch.setenv(k, str(v))
    return settings_from(cmd[3:])


def _flag(cmd, name):
    return cmd[cmd.index(name) + 1]


def _defaults(text: str) -> str:
    """``text`` with each ``${VAR:-default}`` of the compose file at its default."""
    return re.sub(r"\$\{\w+:-([^}]*)\}", r"\1", text)


def test_the_topology_and_its_commands(monkeypatch):
    services = _services()
    assert set(services) == {"router", "instance-a", "instance-b", "sim", "prometheus"}
    router = services["router"]["command"]
    assert router[:4] == ["python", "-m", "service", "router"]
    rs = _settings({"command": ["python", "-m", "service", *router[4:]]}, monkeypatch)
    zport = urlparse(rs.zenoh.listen[0].replace("tcp/", "tcp://")).port
    host_ports = set()
    for name, inst in INSTANCES.items():
        svc = services[name]
        s = _settings(svc, monkeypatch)
        other = next(i for i in INSTANCES.values() if i != inst)
        assert s.cluster.instance == inst and tuple(s.cluster.instances) == ("a", "b")
        assert list(s.cluster.standby_for) == [other]  # a and b stand by for each other
        assert s.zenoh.enabled and s.zenoh.mode == "client" and s.zenoh.listen == []
        assert s.zenoh.connect == [f"tcp/router:{zport}"]
        assert s.cluster.url == f"http://{name}:{s.port}"  # reachable on the network
        assert svc["depends_on"]["router"]["condition"] == "service_healthy"
        (mapping,) = svc["ports"]
        host, hport, cport = _defaults(mapping).split(":")
        assert host == "127.0.0.1" and int(cport) == s.port
        host_ports.add(int(hport))
    assert len(host_ports) == 2
    # the simulator: 40 plants by key through the router, created through an instance
    sim = services["sim"]
    cmd = sim["command"]
    assert cmd[:4] == ["python", "-m", "sim", "run"]
    assert _flag(cmd, "--transport") == "zenoh" and _flag(cmd, "--plants") == "40"
    assert _flag(cmd, "--connect") == f"tcp/router:{zport}"
    assert _flag(cmd, "--url") in {f"http://{n}:8000" for n in INSTANCES}
    assert sim["build"]["target"] == "sim"
    help_text = subprocess.run([sys.executable, "-m", "sim", "run", "--help"], cwd=ROOT,
                               capture_output=True, text=True, timeout=120).stdout
    for flag in (a for a in cmd[4:] if a.startswith("--")):
        assert re.search(rf"\[{re.escape(flag)}[\] ]", help_text), flag
    assert {"instance-a", "instance-b"} <= set(sim["depends_on"])
    # Prometheus scrapes both instances' /metrics
    prom = yaml.safe_load(PROMETHEUS.read_text())
    (job,) = prom["scrape_configs"]
    assert job.get("metrics_path", "/metrics") == "/metrics"
    targets = {t for c in job["static_configs"] for t in c["targets"]}
    assert targets == {f"{n}:8000" for n in INSTANCES}
    assert any("prometheus.yml" in v for v in services["prometheus"]["volumes"])


def test_the_dockerfile_sim_stage_leaves_the_default_image_the_runtime_one():
    stages = re.findall(r"^FROM (\S+)(?: AS (\S+))?\s*$", (ROOT / "Dockerfile").read_text(),
                        re.M)
    names = [n for _, n in stages]
    assert "runtime" in names and ("runtime", "sim") in stages
    assert stages[-1] == ("runtime", "")  # docker build . (and docker-smoke): the runtime
    tail = (ROOT / "Dockerfile").read_text().rsplit("\nFROM runtime\n", 1)[1]
    assert not re.search(r"^[A-Z]", tail, re.M)  # nothing added to it
    sim_stage = (ROOT / "Dockerfile").read_text().split("FROM runtime AS sim", 1)[1]
    assert re.search(r"^COPY sim sim$", sim_stage, re.M)


def _local(arg: str, hosts: dict[str, str]) -> str:
    for old, new in hosts.items():
        arg = arg.replace(old, new)
    return arg


@pytest.mark.slow
def test_the_compose_topology_as_processes(tmp_path):
    """The compose services' commands as processes: router, a and b standing by for each
    other, ``sim run`` of 4 plants over zenoh by key; both instances serve plants, each the
    one the rule gives it, and the trajectory is the in-process one of the same seed."""
    services = _services()
    zport = free_port()
    ports = {n: free_port() for n in INSTANCES}
    hosts = {"tcp/router:7447": f"tcp/127.0.0.1:{zport}",
             "tcp/0.0.0.0:7447": f"tcp/127.0.0.1:{zport}", "0.0.0.0": "127.0.0.1",
             **{f"http://{n}:8000": f"http://127.0.0.1:{ports[n]}" for n in INSTANCES}}
    base = {**{k: v for k, v in os.environ.items() if not k.startswith("WNCS_")},
            **_image_env(), "WNCS_ROOT": str(ROOT), "WNCS_LOG_LEVEL": "warning"}
    log = open(tmp_path / "log", "wb")
    procs = []

    def start(name, extra=(), env=()):
        svc = services[name]
        cmd = [_local(a, hosts) for a in svc["command"]]
        assert cmd[:2] == ["python", "-m"]
        procs.append(subprocess.Popen(
            [sys.executable, *cmd[1:], *extra], stdout=log, stderr=subprocess.STDOUT,
            cwd=ROOT, env={**base, **{k: str(v) for k, v in svc.get("environment", {})
                                      .items()}, **dict(env)}))

    common = ["--plants", "4", "--slots", "40", "--no-pacing", "--policy", POLICY,
              "--seed", "3"]
    try:
        start("router")
        for name in INSTANCES:
            # the port is the host's; the policy of the default plant one without a model
            start(name, ["--port", str(ports[name]), "--policy", POLICY],
                  {"WNCS_STATE__DIR": str(tmp_path / name)})
        _wait(lambda: all(_ready(p) for p in ports.values()), 90, "instances ready")
        sim = [_local(a, hosts) for a in services["sim"]["command"]]
        out = subprocess.run([sys.executable, *sim[1:], *common], capture_output=True,
                             text=True, cwd=ROOT, timeout=300,
                             env={**base, "WNCS_LOG_LEVEL": "warning"})
        assert out.returncode == 0, out.stderr[-3000:]
        listed = json.loads(_get(ports["instance-b"], "/v1/plants")[2])["plants"]
    finally:
        _stop(procs)
        log.close()
    want = {f"plant{i}": owner_by_rule(f"plant{i}", ("a", "b")) for i in range(4)}
    assert {e["plant"]: e["owner"] for e in listed if e["plant"] != "default"} == want
    assert set(want.values()) == {"a", "b"}  # both instances serve plants
    ref = subprocess.run([sys.executable, "-m", "sim", "run", "--transport", "inproc",
                          *common, "--json"], capture_output=True, text=True, cwd=ROOT,
                         timeout=300)
    assert ref.returncode == 0, ref.stderr[-3000:]
    got, exp = json.loads(out.stdout), json.loads(ref.stdout)
    assert got["J_true"] == exp["J_true"] and got["J_est"] == exp["J_est"]


def test_every_copy_source_is_in_the_build_context():
    """Each ``COPY`` (not ``--from``) of every Dockerfile stage names a path that
    .dockerignore leaves in the context: the classic builder builds every stage, so one
    excluded source fails ``docker build .`` for the runtime image too."""
    ignored = {line.strip().rstrip("/") for line in
               (ROOT / ".dockerignore").read_text().splitlines()
               if line.strip() and not line.startswith("#") and not line.startswith("!")}
    sources = []
    for line in (ROOT / "Dockerfile").read_text().splitlines():
        words = line.split()
        if not words or words[0] != "COPY" or any(w.startswith("--from") for w in words):
            continue
        args = [w for w in words[1:] if not w.startswith("--")]
        sources += [re.sub(r"\[.*?\]", "", s).split("/")[0] for s in args[:-1]]
    assert "sim" in sources and "wncs" in sources, sources
    excluded = sorted(s for s in sources if s in ignored)
    assert excluded == [], f"COPY sources excluded by .dockerignore: {excluded}"


# ------------------------------------------------------------------ under Docker compose
LOCAL_BASE = "wncs-local-base:bookworm-py311"  # what scripts/docker-smoke makes offline


def _run(args, timeout=600, env=None, check=True):
    out = subprocess.run(args, capture_output=True, text=True, timeout=timeout, cwd=ROOT,
                         env=env)
    if check and out.returncode != 0:
        raise AssertionError(f"{' '.join(args)}: {out.returncode}\n{out.stderr[-3000:]}")
    return out


def _engine() -> str | None:
    """Why no Docker engine answers here, or None when one does."""
    from shutil import which

    if which("docker") is None:
        return "no docker CLI"
    try:
        if _run(["docker", "info"], timeout=60, check=False).returncode != 0:
            return "no Docker engine answers (docker info)"
    except subprocess.TimeoutExpired:
        return "docker info did not answer"
    return None


def _compose() -> list[str]:
    """The compose CLI: the v2 plugin, else Debian's docker-compose (installed with
    apt-get when this runs as root and neither is there)."""
    from shutil import which

    if _run(["docker", "compose", "version"], timeout=60, check=False).returncode == 0:
        return ["docker", "compose"]
    if which("docker-compose") is None and os.geteuid() == 0 and which("apt-get"):
        _run(["apt-get", "install", "-y", "--no-install-recommends", "docker-compose"],
             timeout=900, env={**os.environ, "DEBIAN_FRONTEND": "noninteractive"})
    if which("docker-compose") is None:
        pytest.fail("a Docker engine answers but no compose CLI can be had (docker compose, "
                    "docker-compose)")
    return ["docker-compose"]


def _has_image(tag: str) -> bool:
    return _run(["docker", "image", "inspect", tag], timeout=60, check=False).returncode == 0


def _base_image() -> str:
    """python:3.11-slim when present or pullable, else the local bookworm base that
    scripts/docker-smoke makes (made by it when missing)."""
    for tag in ("python:3.11-slim", LOCAL_BASE):
        if _has_image(tag):
            return tag
    if _run(["docker", "pull", "python:3.11-slim"], timeout=300, check=False).returncode == 0:
        return "python:3.11-slim"
    _run(["bash", "scripts/docker-smoke", "wncs-edge:smoke"], timeout=1500,
         env={**os.environ, "KEEP_ENGINE": "1"})
    assert _has_image(LOCAL_BASE), "scripts/docker-smoke made no local base"
    return LOCAL_BASE


def _prometheus_image(base: str, tmp_path) -> str:
    """prom/prometheus when present or pullable, else an image of Debian's prometheus
    binary on ``base`` (the package fetched by apt-get, which reaches Debian's mirror)."""
    tag = "prom/prometheus"
    if _has_image(tag) or _run(["docker", "pull", tag], timeout=300,
                               check=False).returncode == 0:
        return tag
    tag = "wncs-prometheus:debian"
    if _has_image(tag):
        return tag
    ctx = tmp_path / "prometheus"
    ctx.mkdir()
    _run(["apt-get", "download", "prometheus"], timeout=600, env={**os.environ})
    deb = next(ROOT.glob("prometheus_*.deb"))
    try:
        _run(["dpkg-deb", "-x", str(deb), str(ctx / "root")], timeout=120)
    finally:
        deb.unlink()
    (ctx / "Dockerfile").write_text(
        f"FROM {base}\nCOPY root/usr/bin/prometheus /bin/prometheus\n"
        "WORKDIR /tmp\nENTRYPOINT [\"/bin/prometheus\"]\n")
    _run(["docker", "build", "-q", "-t", tag, str(ctx)], timeout=600)
    return tag


@pytest.mark.slow
def test_the_compose_file_under_docker_compose(tmp_path):
    """deploy/compose.yaml itself, where a Docker engine answers: the router, both
    instances, the simulator driving 40 plants and Prometheus up; every plant listed with
    the owner the rule gives it and stepping; Prometheus scraping both instances; instance a
    killed, b serves its plants at epoch 1 (a takeover on its /metrics)."""
    import httpx

    why = _engine()
    if why is not None:
        pytest.skip(why)
    compose = _compose()
    base = _base_image()
    ports = {"WNCS_A_PORT": free_port(), "WNCS_B_PORT": free_port(),
             "WNCS_PROMETHEUS_PORT": free_port()}
    env = {**os.environ, "BASE_IMAGE": base,
           "PROMETHEUS_IMAGE": _prometheus_image(base, tmp_path),
           **{k: str(v) for k, v in ports.items()}}
    project = f"wncs-compose-test-{os.getpid()}"
    cmd = [*compose, "-p", project, "-f", str(COMPOSE)]
    a = f"http://127.0.0.1:{ports['WNCS_A_PORT']}"
    b = f"http://127.0.0.1:{ports['WNCS_B_PORT']}"
    prom = f"http://127.0.0.1:{ports['WNCS_PROMETHEUS_PORT']}"

    def get(url):
        try:
            r = httpx.get(url, timeout=5)
            return r.json() if r.status_code == 200 else None
        except (httpx.HTTPError, ValueError):
            return None

    def plants(url):
        body = get(url + "/v1/plants")
        return {} if body is None else {e["plant"]: e["owner"] for e in body["plants"]
                                        if e["plant"] != "default"}

    _run([*cmd, "build"], timeout=1500, env=env)
    try:
        _run([*cmd, "up", "-d", "--no-build"], timeout=600, env=env)
        want = {f"plant{i}": owner_by_rule(f"plant{i}", ("a", "b")) for i in range(40)}
        _wait(lambda: plants(b) == want, 300, "the 40 plants listed with their owners")
        assert set(want.values()) == {"a", "b"}
        pa = next(p for p, o in want.items() if o == "a")

        def slot():
            st = get(f"{a}/v1/plants/{pa}/state")
            return -1 if st is None or st["slot"] is None else st["slot"]

        first = _wait(lambda: slot() + 1, 120, "the plants' first slot") - 1
        _wait(lambda: slot() > first, 60, "the plants stepping")

        def scraped():
            body = get(f"{prom}/api/v1/query?query=up")
            ups = [] if body is None else body["data"]["result"]
            return len(ups) == 2 and all(u["value"][1] == "1" for u in ups)

        _wait(scraped, 120, "Prometheus scraping both instances")
        _run([*cmd, "kill", "-s", "KILL", "instance-a"], timeout=120, env=env)
        _wait(lambda: plants(b) == dict.fromkeys(want, "b"), 120, "b serving every plant")
        st = get(f"{b}/v1/plants/{pa}/state")
        assert st is not None and st["plant"] == pa
        text = httpx.get(f"{b}/metrics", timeout=5).text
        assert re.search(rf'^wncs_plant_takeovers_total{{plant="{pa}"}} 1\.0$', text, re.M)
        assert re.search(rf'^wncs_plant_epoch{{plant="{pa}"}} 1\.0$', text, re.M)
    finally:
        logs = _run([*cmd, "logs", "--no-color", "--tail", "50"], timeout=120, env=env,
                    check=False)
        (tmp_path / "compose.log").write_text(logs.stdout + logs.stderr)
        _run([*cmd, "down", "-v", "--remove-orphans"], timeout=300, env=env, check=False)
