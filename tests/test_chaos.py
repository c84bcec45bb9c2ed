"""Chaos under paced load (slow): the service killed with SIGKILL and restarted from its state
directory, the devices' zenoh router killed and restarted; and a short soak. And the soak
itself killed: nothing it started outlives it.

The runs are :mod:`sim.soak`'s; these tests judge their figures. Waits are bounded for
liveness only (far beyond the time they take); nothing here asserts a speed.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sim.paths import default_scenario_path
from sim.soak import kill_restart, relay_restart
from wncs.scenario import load

EVERY = 10  # the service persists every S slots


@pytest.fixture(scope="module")
def sc():
    return load(default_scenario_path())


def _no_server_errors(totals):
    assert not any(s.startswith("5") for s in totals["non_2xx"]), totals["non_2xx"]


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_kill_9_restart_resumes_every_plant_at_its_slot(sc, tmp_path, transport):
    res = kill_restart(transport, sc, tmp_path, plants=3, every=EVERY, log=print)
    print(json.dumps({p: {k: v for k, v in r.items() if k != "answered"}
                      for p, r in res["plants"].items()}, indent=1),
          f"down {res['down_s']:.2f} s")
    for p, r in res["plants"].items():
        answered, restored = r["answered"], r["restored"]
        assert len(answered) > EVERY, (p, r)
        # at most S slots lost: the state on disk is at least the slot of the (S+1)-th last
        # answered step (the service may have stepped one more than was answered); slots
        # that were lost before the kill (gaps: no request, so no step) do not count
        assert answered[-1 - EVERY] <= restored <= r["last_sent"], (p, restored, answered[-12:])
        assert sum(1 for s in answered if s > restored) <= EVERY, (p, restored, answered[-12:])
        # the new process continues from that slot: its first reply counts the gap from it
        first = r["first_after"]
        assert first["slot"] > r["last_sent"], (p, first)
        assert first["slot"] - 1 - first["missed_slots"] == restored, (p, first, restored)
        # and keeps stepping: no plant wedged, no request refused after the restart
        assert r["answered_after"] >= 100, (p, r)
        assert r["non_2xx_after"] == [], (p, r["non_2xx_after"])
    _no_server_errors(res["totals"])
    assert res["log_errors"] == [], res["log_errors"][:5]


@pytest.mark.slow
def test_zenoh_relay_restart_resumes_traffic_and_no_plant_wedges(sc, tmp_path):
    res = relay_restart(sc, tmp_path, plants=3, down_slots=100, log=print)
    print(json.dumps(res["plants"], indent=1), f"relay down {res['down_s']:.2f} s")
    for p, r in res["plants"].items():
        # every plant steps again once the relay is back, and keeps stepping
        assert r["answered_after"] >= 100, (p, r)
        # the outage cost slots (the relay was down for 100 of them), counted per plant
        assert r["lost"] >= 1, (p, r)
        assert not any("reply does not fit" in f for _, f in r["failures"]), (p, r)
    # the service went on serving every plant through it, without an error in its log
    for p in res["plants"]:
        assert res["state_slots"][p] is not None, res["state_slots"]
    assert res["totals"]["non_2xx"] == {} and res["log_errors"] == [], res


def _soak_cli(tmp_path, transport):
    out = tmp_path / f"soak-{transport}.md"
    p = subprocess.run([sys.executable, "-m", "sim", "soak", "--transport", transport,
                        "--plants", "2", "--minutes", str(20 / 60), "--slot-ms", "10",
                        "--workers", "1", "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout), out


@pytest.mark.slow
@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_short_soak_reports_every_figure_and_nothing_errored(tmp_path, transport):
    rep, out = _soak_cli(tmp_path, transport)
    assert rep["transport"] == transport and rep["plants"] == 2
    # 2 plants × 20 s of 10 ms slots, every one opened
    assert rep["steps"] == 2 * 2000, rep["steps"]
    assert rep["errors"] == 0, (rep["non_2xx"], rep["exceptions"], rep["unsent"])
    assert rep["service_log_errors"] == 0, rep["service_log_excerpt"]
    assert rep["undeleted"] == 0
    assert rep["service_step_errors"] in (None, {}), rep["service_step_errors"]
    # the counts add up: a lost slot is an opened one without a usable reply
    assert rep["lost_slots"] == rep["steps"] - rep["answered"]
    assert 0 <= rep["deadline_misses"] <= rep["steps"]
    # how many slots a busy machine costs is the report's to say; the plants were served
    assert rep["answered"] > 0 and rep["latency_ms"]["p50"] is not None
    rss = rep["rss_kb"]
    assert rss["after_warmup"] > 0 and rss["end"] > 0 and rss["growth_kb"] is not None
    assert rep["steal_ms"] is not None and rep["service_cpu_s"] > 0
    fw, lw = rep["first_window"], rep["last_window"]
    # after a warm-up of a tenth of the run, a quarter of the rest in whole seconds (up to
    # the last slot: a generator that woke late re-timed its slots, the run took longer)
    end = lw["to_s"]
    span = (end - 2) // 4
    assert end >= 20 and rep["warmup_s"] == 2.0 and (fw["from_s"], fw["to_s"]) == (2, 2 + span)
    assert lw["from_s"] == end - span and fw["steps"] > 0 and lw["steps"] > 0
    assert rep["p99_drift_ms"] == pytest.approx(lw["p99_ms"] - fw["p99_ms"])
    assert len(rep["series"]) >= 20 and sum(w["steps"] for w in rep["series"]) == rep["steps"]
    # the report: the JSON keeps the command, date and commit; the Markdown renders it
    doc = json.loads(out.with_suffix(".json").read_text())[f"{transport}-2"]
    assert doc["command"].startswith("python -m sim soak --transport " + transport)
    assert doc["date"] and "commit" in doc["git"] and doc["steps"] == rep["steps"]
    # the date and the code are those of the run's start, not of the report's writing
    assert (doc["date"], doc["git"]) == (rep["date"], rep["git"])
    assert doc["date_is"] == "start"
    text = out.read_text()
    assert f"## {transport.upper()}: 2 plants" in text and "p99 drift" in text
    assert "Run started " in text


# --------------------------------------------------------------------------- no orphans


def _children() -> dict[int, list[int]]:
    """ppid → pids of every process now (from /proc)."""
    out: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            # the command name is in parentheses and may hold spaces: split after it
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        out.setdefault(ppid, []).append(int(d.name))
    return out


def _tree(pid: int) -> dict[int, str]:
    """The descendants of ``pid`` and their command lines."""
    kids, out, todo = _children(), {}, [pid]
    while todo:
        for c in kids.get(todo.pop(), []):
            try:
                out[c] = (Path(f"/proc/{c}/cmdline").read_bytes()
                          .replace(b"\0", b" ").decode(errors="replace"))
            except OSError:
                continue
            todo.append(c)
    return out


def _alive(pid: int) -> bool:
    """Running (a zombie is not: nobody may be there to reap an orphan in a container)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (OSError, IndexError):
        return False


def _wait(cond, timeout_s, what):
    """A bound for liveness only, far beyond the time it takes."""
    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout_s:.0f} s: {what}")
        time.sleep(0.1)


@pytest.mark.parametrize("how", [
    "SIGTERM to the soak",
    pytest.param("SIGTERM to every soak process (pkill -f)", marks=pytest.mark.slow),
    pytest.param("SIGINT to its group", marks=pytest.mark.slow),
    pytest.param("SIGKILL to the soak", marks=pytest.mark.slow)])
def test_killed_soak_leaves_no_service_or_worker_behind(tmp_path, how):
    """``python -m sim soak`` killed mid-run: the service it started and its load workers
    go with it, however it was killed (a SIGKILL too: the service asked the kernel for a
    SIGTERM when its parent dies, and the workers stop once their parent is gone)."""
    p = subprocess.Popen(
        [sys.executable, "-m", "sim", "soak", "--plants", "2", "--minutes", "10",
         "--slot-ms", "10", "--workers", "1", "--policy", "sa_aoi+sa_lqr"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, start_new_session=True)
    try:
        # the workers fork once the service is ready: then everything the soak starts runs
        def up():
            tree = _tree(p.pid)
            service = [c for c, cmd in tree.items() if " -m service " in cmd]
            workers = [c for c, cmd in tree.items() if " -m sim soak " in cmd]
            return (service and workers and tree) or p.poll() is not None
        _wait(up, 120, "the soak's service and workers running")
        assert p.poll() is None, p.stderr.read().decode()[-2000:]
        time.sleep(1.0)  # some slots stepped
        tree = _tree(p.pid)
        assert any(" -m service " in c for c in tree.values()), tree
        if how == "SIGTERM to the soak":
            os.kill(p.pid, signal.SIGTERM)
        elif how.startswith("SIGTERM to every"):
            for pid in [p.pid, *(c for c, cmd in tree.items() if " -m sim soak " in cmd)]:
                os.kill(pid, signal.SIGTERM)
        elif how.startswith("SIGINT"):
            os.killpg(p.pid, signal.SIGINT)
        else:
            os.kill(p.pid, signal.SIGKILL)
        p.wait(60)
        _wait(lambda: not any(map(_alive, tree)), 60,
              f"every process the soak started gone: {[tree[c] for c in tree if _alive(c)]}")
        if how != "SIGKILL to the soak":  # it ended by its own exit, not the kernel's kill
            assert p.returncode in (1, 130, 128 + signal.SIGTERM, -signal.SIGINT), p.returncode
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@pytest.mark.slow
def test_soak_over_zenoh_secured_by_credentials_and_mutual_tls(tmp_path):
    """``sim soak --transport zenoh`` with the security options of ``sim run``/``load``: the
    service it starts takes them (the credentials its one user, the certificate its own,
    mutual TLS), the devices present them, and the slots are served."""
    from zenoh_pki import CA, credentials

    _, creds = credentials(tmp_path / "users", {"device": "s3cret-of-the-soak"})
    ca = CA(tmp_path / "ca")
    cert, key = ca.issue("wncs-service")
    out = tmp_path / "soak.md"
    p = subprocess.run(
        [sys.executable, "-m", "sim", "soak", "--transport", "zenoh", "--plants", "1",
         "--minutes", str(4 / 60), "--slot-ms", "10", "--workers", "1",
         "--policy", "sa_aoi+sa_lqr", "--zenoh-credentials", str(creds["device"]),
         "--zenoh-ca", str(ca.pem), "--zenoh-cert", str(cert), "--zenoh-key", str(key),
         "--json", "--out", str(out)], capture_output=True, text=True, timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    rep = json.loads(p.stdout)
    assert rep["errors"] == 0 and rep["answered"] > 0, rep
    assert rep["service_log_errors"] == 0, rep["service_log_excerpt"]
    doc = json.loads(out.with_suffix(".json").read_text())["zenoh-1"]
    for flag in ("credentials", "ca", "cert", "key"):  # named, the machine's paths not
        assert f"--zenoh-{flag} FILE" in doc["command"], doc["command"]
    text = out.read_text()
    assert not any(str(f) in text for f in (creds["device"], ca.pem, cert, key)), text


def test_soak_refuses_zenoh_options_that_cannot_secure_its_service(tmp_path):
    ca = tmp_path / "ca.pem"
    ca.write_text("not read: the options are refused first")
    p = subprocess.run([sys.executable, "-m", "sim", "soak", "--transport", "zenoh",
                        "--zenoh-ca", str(ca), "--minutes", "0.1"],
                       capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "--zenoh-cert" in p.stderr, p.stderr


def test_a_killed_service_leaves_no_loss_rate_process_behind():
    """``kill -9`` of a service whose loss-rate process runs (started by a plant of an
    inline scenario): that process, and multiprocessing's helper beside it, go too."""
    import httpx

    from sim.service_proc import ServiceProcess, free_port
    from wncs import scenario as scn

    inline = scn.generate(3, 3, 2, 3, seed=11, bad_bias=1.5).to_dict()
    svc = ServiceProcess(free_port())
    svc.start()
    try:
        r = httpx.put(f"{svc.url}/v1/plants/own", json={"scenario": inline,
                                                        "policy": "sa_aoi+sa_lqr"}, timeout=30)
        assert r.status_code == 200 and r.json()["loss_rates"] == "estimating", r.text
        _wait(lambda: any("multiprocessing" in c for c in _tree(svc.proc.pid).values()), 60,
              "the loss-rate process running")
        tree = _tree(svc.proc.pid)
        svc.stop(kill=True)
        _wait(lambda: not any(map(_alive, tree)), 60,
              f"the service's children gone: {[tree[c] for c in tree if _alive(c)]}")
    finally:
        svc.stop()


def _killed(argv, ready, how):
    """Start ``python -m sim …argv``, wait until ``ready(tree)``, kill it ``how``; returns the
    processes it had started, once every one of them is gone (a liveness bound)."""
    p = subprocess.Popen([sys.executable, "-m", "sim", *argv], stdout=subprocess.DEVNULL,
                         stderr=subprocess.PIPE, start_new_session=True)
    try:
        _wait(lambda: ready(_tree(p.pid)) or p.poll() is not None, 120, f"{argv[0]} running")
        assert p.poll() is None, p.stderr.read().decode()[-2000:]
        time.sleep(1.0)
        tree = _tree(p.pid)
        os.kill(p.pid, signal.SIGKILL if how == "SIGKILL" else signal.SIGTERM)
        p.wait(60)
        _wait(lambda: not any(map(_alive, tree)), 60,
              f"every process {argv[0]} started gone: {[tree[c] for c in tree if _alive(c)]}")
        return tree
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()


@pytest.mark.parametrize("how", ["SIGTERM", pytest.param("SIGKILL", marks=pytest.mark.slow)])
def test_killed_run_with_its_own_service_leaves_nothing_behind(how):
    """``sim run --spawn`` killed mid-run: its service goes, and (SIGTERM) its state
    directory, the run's own, too."""
    from sim.service_proc import free_port

    tree = _killed(["run", "--spawn", str(free_port()), "--slots", "100000", "--policy",
                    "round_robin+lqr"],
                   lambda t: any(" -m service " in c for c in t.values()), how)
    cmd = next(c for c in tree.values() if " -m service " in c).split()
    state = Path(cmd[cmd.index("--state-dir") + 1])
    if how == "SIGTERM":
        assert not state.exists(), state
    else:  # nothing could remove it: the test does
        shutil.rmtree(state, ignore_errors=True)


@pytest.mark.parametrize("how", ["SIGTERM", pytest.param("SIGKILL", marks=pytest.mark.slow)])
def test_killed_load_leaves_no_worker_or_probe_behind(how):
    """``sim load`` killed during a stage: its forked load workers and stall probe go (the
    probe once its parent is gone: it looped for good before)."""
    from sim.service_proc import ServiceProcess, free_port

    with ServiceProcess(free_port()) as svc:
        _killed(["load", "--url", svc.url, "--policy", "round_robin+lqr", "--slots", "300",
                 "--min-steps", "0", "--start", "2", "--max-plants", "2", "--workers", "2"],
                lambda t: sum(" -m sim load " in c for c in t.values()) >= 3, how)
