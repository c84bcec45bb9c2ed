"""Controller state survives restarts: graceful (lifespan) and kill -9 (subprocess)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient
from service_helpers import csi_rows, free_port, make_app, outcome

ROOT = Path(__file__).resolve().parents[1]
D, L = 10, 5


def _no_timing(rep):
    return {k: v for k, v in rep.items() if k not in ("timing_us", "deadline_met")}


def _drive(post, slots, rng, delivered=lambda kind, i: (i + kind.count("s")) % 3 != 0,
           bodies=None):
    """Step slots in order with the outcome of every previous reply; returns the replies."""
    reps = []
    rep = None
    for s in slots:
        meas, acks = outcome(rep, delivered) if rep is not None else ([], [])
        body = {"slot": s, "csi": csi_rows(rng, D, L), "measurements": meas, "acks": acks}
        r = post(body)
        if bodies is not None:
            bodies.append((body, r.content))
        assert r.status_code == 200, r.text
        rep = r.json()
        reps.append(rep)
    return reps


def test_graceful_restart_restores_everything(tmp_path):
    cfg = dict(policy="persistent+lqr", seed=5, state={"dir": tmp_path, "every": 3})
    rng_a, rng_b = np.random.default_rng(1), np.random.default_rng(1)
    # reference: one uninterrupted run of 12 slots
    with TestClient(make_app(policy="persistent+lqr", seed=5)) as c:
        ref = _drive(lambda b: c.post("/step", json=b), range(12), rng_a)
    with TestClient(make_app(**cfg)) as c:
        c.put("/v1/plants/other", json={"policy": "aoi_greedy+lqr"})
        bodies = []
        first = _drive(lambda b: c.post("/step", json=b), range(7), rng_b, bodies=bodies)
        before = c.get("/v1/plants/default/state").json()
    files = sorted(p.name for p in tmp_path.iterdir())
    assert files == ["default.json", "other.json"]
    with TestClient(make_app(**cfg)) as c:
        after = c.get("/v1/plants/default/state").json()
        assert after == before
        assert c.get("/v1/plants/other").json()["policy"] == "aoi_greedy+lqr"
        assert "holders" in after["scheduler"]
        # the last slot, same body: the identical reply, also after the restart
        assert c.post("/step", json=bodies[-1][0]).content == bodies[-1][1]
        assert c.get("/v1/plants/default/state").json() == before
        # continues exactly like the uninterrupted run, random scheduler stream included
        rest = []
        rep = first[-1]
        for s in range(7, 12):
            meas, acks = outcome(rep, lambda kind, i: (i + kind.count("s")) % 3 != 0)
            r = c.post("/step", json={"slot": s, "csi": csi_rows(rng_b, D, L),
                                      "measurements": meas, "acks": acks})
            rep = r.json()
            rest.append(rep)
    assert [_no_timing(r) for r in first + rest] == [_no_timing(r) for r in ref]


def _start(port, state_dir, every):
    env = {k: v for k, v in os.environ.items() if not k.startswith("WNCS_")}
    cmd = [sys.executable, "-m", "service", "--port", str(port), "--policy", "persistent+lqr",
           "--seed", "3", "--state-dir", str(state_dir), "--state-every", str(every),
           "--log-level", "warning"]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"http://127.0.0.1:{port}/readyz", timeout=0.5).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(proc.stderr.read().decode()[-2000:])
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("service did not become ready")


def test_kill_9_loses_at_most_s_slots(tmp_path):
    port, every = free_port(), 4
    proc = _start(port, tmp_path, every)
    url = f"http://127.0.0.1:{port}"
    states = {}
    try:
        with httpx.Client(base_url=url) as h:
            rng = np.random.default_rng(2)

            def post(body):
                r = h.post("/step", json=body)
                states[body["slot"]] = h.get("/v1/plants/default/state").json()
                return r

            # stepped as fast as the client can (no pacing), killed right after slot 10:
            # the slot-7 snapshot (the 8th step) must already be durable
            _drive(post, range(11), rng)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    files = list(tmp_path.iterdir())
    assert [p.name for p in files] == ["default.json"]  # no torn temporary file left
    json.loads(files[0].read_text())
    proc = _start(port, tmp_path, every)
    try:
        with httpx.Client(base_url=url) as h:
            st = h.get("/v1/plants/default/state").json()
            assert 10 - every <= st["slot"] <= 10 and st["slot"] == 7
            assert st == states[st["slot"]]
            # a later slot after the restart is a gap: the lost slots propagate
            r = h.post("/step", json={"slot": 12, "csi": csi_rows(rng, D, L)})
            assert r.status_code == 200 and r.json()["missed_slots"] == 11 - st["slot"]
        proc.send_signal(signal.SIGTERM)  # graceful: the exact last slot is written
        proc.wait(timeout=20)
        snap = json.loads((tmp_path / "default.json").read_text())
        assert snap["state"]["slot"] == 12
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)


def test_delete_removes_the_plant_its_state_file_and_metrics(tmp_path):
    """DELETE: the plant answers 404 afterwards, its series leave /metrics, its state file
    goes and a restart does not bring it back; the default plant and unknown ids are
    refused; with a token set, DELETE needs it."""
    cfg = dict(policy="aoi_greedy+lqr", state={"dir": tmp_path, "every": 1},
               security={"token": "s3cret"})
    auth = {"Authorization": "Bearer s3cret"}
    rng = np.random.default_rng(4)
    with TestClient(make_app(**cfg)) as c:
        for pid in ("gone", "kept"):
            assert c.put(f"/v1/plants/{pid}", json={"policy": "aoi_greedy+lqr"},
                         headers=auth).status_code == 200
            _drive(lambda b, pid=pid: c.post(f"/v1/plants/{pid}/step", json=b, headers=auth),
                   range(3), rng)
        assert (tmp_path / "gone.json").is_file()
        assert 'plant="gone"' in c.get("/metrics").text
        assert c.delete("/v1/plants/gone").status_code == 401
        r = c.delete("/v1/plants/gone", headers=auth)
        assert r.status_code == 204 and r.content == b""
        assert not (tmp_path / "gone.json").exists()
        assert c.get("/v1/plants/gone/state").status_code == 404
        body = {"slot": 3, "csi": csi_rows(rng, D, L)}
        assert c.post("/v1/plants/gone/step", json=body, headers=auth).status_code == 404
        text = c.get("/metrics").text
        assert 'plant="gone"' not in text and 'plant="kept"' in text
        assert c.delete("/v1/plants/gone", headers=auth).status_code == 404
        r = c.delete("/v1/plants/default", headers=auth)
        assert r.status_code == 409 and "PUT /v1/plants/default" in r.json()["detail"]
        assert c.get("/v1/plants/default").status_code == 200
        # the other plant goes on as before
        assert c.get("/v1/plants/kept/state").json()["slot"] == 2
        # a plant of the same id can be made again, from its prior
        assert c.put("/v1/plants/gone", json={"policy": "aoi_greedy+lqr"},
                     headers=auth).status_code == 200
        assert c.get("/v1/plants/gone/state").json()["slot"] is None
        assert c.delete("/v1/plants/gone", headers=auth).status_code == 204
    assert sorted(p.name for p in tmp_path.iterdir()) == ["default.json", "kept.json"]
    with TestClient(make_app(**cfg)) as c:
        assert c.get("/v1/plants/gone").status_code == 404
        assert c.get("/v1/plants/kept/state").json()["slot"] == 2


@pytest.mark.parametrize("make", ["file", "under_file"])
def test_unusable_state_dir_refused_at_start_in_one_line(tmp_path, make):
    """A state directory that cannot be made or written is refused at start with one line
    naming it and the fix, exit status 2, no traceback (later failures are the writer's)."""
    blocker = tmp_path / "blocker"
    blocker.write_text("not a directory")
    target = blocker if make == "file" else blocker / "state"
    p = subprocess.run([sys.executable, "-m", "service", "--port", "0", "--state-dir",
                        str(target)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2, (p.returncode, p.stderr[-2000:])
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: state directory "), p.stderr
    assert str(target) in lines[0] and "--state-dir" in lines[0], lines
    assert "Traceback" not in p.stderr
