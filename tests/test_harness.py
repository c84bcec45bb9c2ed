"""The simulator harness: same trajectory through every transport, faults, failures."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import httpx
import numpy as np
import pytest

from service.errors import SlotConflictError
from sim.calibrate import load_loss_rates
from sim.env import BatchedEnv, run_policy
from sim.faults import Faults
from sim.harness import Harness, ReplyError, parse_reply, summary
from sim.paths import default_scenario_path
from sim.service_proc import ServiceProcess, free_port
from sim.transports import HttpTransport, InprocTransport, ZenohTransport, parse_drops
from wncs.policies import make_policy
from wncs.scenario import load

POLICY = "sa_aoi+sa_lqr"
SLOTS = 200


@pytest.fixture(scope="module")
def sc():
    return load(default_scenario_path())


def _harness(sc, transport, slots=SLOTS, faults=None, plants=1):
    """(runs, report) of one lock-step run."""
    h = Harness(sc, transport, n_plants=plants, seed=0, pacing=False, faults=faults)
    for pid in h.ids:
        transport.create(pid, {"scenario": sc.name, "policy": POLICY, "seed": 0})
    runs = h.run(slots)
    transport.close()
    return runs, summary(runs, slots, h.dropped, h.dropped_note)


def _harness_run(sc, transport, slots=SLOTS, faults=None, plants=1):
    return _harness(sc, transport, slots, faults, plants)[0]


@pytest.fixture(scope="module")
def reference(sc):
    """The same policy and seed in the batched environment (no service at all)."""
    env = BatchedEnv(sc, 1, horizon=SLOTS)
    out = run_policy(env, make_policy(POLICY, sc, load_loss_rates(sc)), 0, [0])
    return out


@pytest.fixture(scope="module")
def inproc_runs(sc):
    return _harness_run(sc, InprocTransport())


def test_inproc_equals_batched_environment(reference, inproc_runs):
    r = inproc_runs[0]
    np.testing.assert_allclose(r.true_cost, reference["true_cost"][0], rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(r.est_cost, reference["cost"][0], rtol=1e-12, atol=1e-12)
    assert r.missed == 0


@pytest.fixture(scope="module")
def service():
    with ServiceProcess(free_port()) as svc:
        yield svc


def test_http_equals_inproc(sc, service, inproc_runs):
    runs, rep = _harness(sc, HttpTransport(service.url))
    assert runs[0].missed == 0
    assert rep["dropped"] == 0 and rep["dropped_by_reason"] == {} and rep["missed_slots"] == 0
    assert runs[0].true_cost == inproc_runs[0].true_cost
    assert runs[0].est_cost == inproc_runs[0].est_cost


@pytest.fixture(scope="module")
def zenoh_service():
    zport = free_port()
    with ServiceProcess(free_port(), ["--zenoh", "--listen", f"tcp/127.0.0.1:{zport}"]) as svc:
        yield svc, f"tcp/127.0.0.1:{zport}"


def _zenoh_run(sc, svc, endpoint, slots=SLOTS, faults=None, frames="per-device",
               encoding="json"):
    tr = ZenohTransport(endpoint, create_url=svc.url, lockstep_timeout_s=2.0, frames=frames,
                        encoding=encoding)
    h = Harness(sc, tr, n_plants=1, seed=0, pacing=False, faults=faults)
    tr.create("plant0", {"scenario": sc.name, "policy": POLICY, "seed": 0}, sc.M, sc.N)
    runs = h.run(slots)
    tr.close()
    return runs, summary(runs, slots, h.dropped, h.dropped_note)


FORMS = [("per-device", "json"), ("aggregated", "json"), ("aggregated", "binary")]


@pytest.mark.parametrize("frames, encoding", FORMS)
def test_zenoh_equals_inproc(sc, zenoh_service, inproc_runs, frames, encoding):
    """Per-device messages and uplink/downlink frames in JSON and binary: in lock-step, the
    same seed gives the trajectory of inproc (and so of HTTP), every float equal."""
    runs, rep = _zenoh_run(sc, *zenoh_service, frames=frames, encoding=encoding)
    assert runs[0].missed == 0, runs[0].errors[:3]
    assert rep["dropped"] == 0, rep["dropped_by_reason"]
    assert runs[0].true_cost == inproc_runs[0].true_cost
    assert runs[0].est_cost == inproc_runs[0].est_cost


@pytest.mark.parametrize("frames, encoding", [FORMS[0], FORMS[2]])
def test_zenoh_duplicates_and_late_messages_never_hang(sc, zenoh_service, frames, encoding):
    """Duplicated and late messages (aggregated: a frame sent twice, the last slot's frame
    again after this one's) are dropped and counted; every slot is answered."""
    faults = Faults(duplicate=0.3, reorder=0.3, seed=1)
    runs, rep = _zenoh_run(sc, *zenoh_service, slots=60, faults=faults, frames=frames,
                           encoding=encoding)
    assert faults.counts["duplicated"] > 0 and faults.counts["reordered"] > 0
    assert len(runs[0].true_cost) == 60 and runs[0].missed == 0
    svc, _ = zenoh_service
    metrics = HttpTransport(svc.url)
    metrics.headers["Accept"] = "text/plain"
    c = metrics._conn()
    c.request("GET", "/metrics")
    text = c.getresponse().read().decode()
    dropped = {}
    for line in text.splitlines():
        if line.startswith('wncs_zenoh_dropped_total{') and 'plant="plant0"' in line:
            reason = line.split('reason="')[1].split('"')[0]
            dropped[reason] = float(line.rsplit(" ", 1)[1])
    assert dropped.get("duplicate", 0) > 0 and dropped.get("late", 0) > 0, dropped
    # the report counts this run's drops (the service's counters only grow), not missed slots
    by = rep["dropped_by_reason"]
    assert by["duplicate"] > 0 and by["late"] > 0 and rep["missed_slots"] == 0
    assert rep["dropped"] == sum(by.values()) and all(by[k] <= dropped[k] for k in by)
    if frames == "aggregated":  # one frame a slot: each fault is one dropped frame
        assert by == {"duplicate": faults.counts["duplicated"],
                      "late": faults.counts["reordered"]}


def test_run_refuses_binary_per_device_messages():
    p = _cli("run", "--transport", "zenoh", "--frames", "per-device", "--encoding", "binary",
             "--slots", "1")
    assert p.returncode == 2 and "--frames aggregated" in p.stderr
    assert "Traceback" not in p.stderr


METRICS = """\
# TYPE wncs_conflicts_total counter
wncs_conflicts_total{plant="plant0"} 2.0
wncs_conflicts_total{plant="other"} 7.0
# TYPE wncs_rejected_total counter
wncs_rejected_total{plant="plant1"} 1.0
# TYPE wncs_replays_total counter
wncs_replays_total{plant="plant0"} 5.0
# TYPE wncs_zenoh_dropped_total counter
wncs_zenoh_dropped_total{plant="plant0",reason="late"} 3.0
wncs_zenoh_dropped_total{plant="plant1",reason="late"} 1.0
wncs_zenoh_dropped_total{plant="plant1",reason="duplicate"} 4.0
wncs_zenoh_dropped_total{plant="?",reason="unknown_plant"} 9.0
"""


def test_parse_drops_sums_the_run_plants_by_reason():
    ids = ["plant0", "plant1"]
    assert parse_drops(METRICS, ids) == {"conflict": 2, "rejected": 1, "late": 4,
                                         "duplicate": 4}
    # over zenoh a refused step is already counted as a malformed message
    assert parse_drops(METRICS, ids, requests=False) == {"late": 4, "duplicate": 4}
    assert parse_drops(METRICS, ["plant9"]) == {}


def test_inproc_reports_the_controller_refusals_of_the_run_only(sc):
    tr = InprocTransport()
    tr.create("plant0", {"scenario": sc.name, "policy": POLICY, "seed": 0})
    csi = np.full((sc.D, sc.L), 1e-7).tolist()
    tr.step("plant0", {"slot": 5, "csi": csi}, 0.01)
    for slot in (3, 5):  # an older slot; the same slot with another body
        with pytest.raises(SlotConflictError):
            tr.step("plant0", {"slot": slot, "csi": np.full((sc.D, sc.L), 2e-7).tolist()},
                    0.01)
    assert tr.drops(["plant0"]) == {"conflict": 2} and tr.drops(["plant1"]) == {}
    h = Harness(sc, tr, n_plants=1, seed=0, pacing=False)
    tr.create("plant0", {"scenario": sc.name, "policy": POLICY, "seed": 0})
    runs = h.run(5)
    rep = summary(runs, 5, h.dropped, h.dropped_note)
    assert rep["dropped"] == 0 and rep["dropped_note"] is None and rep["missed_slots"] == 0


def test_plants_have_their_own_radios(sc, service):
    runs = _harness_run(sc, HttpTransport(service.url), slots=30, plants=2)
    assert runs[0].true_cost != runs[1].true_cost


def test_faults_are_reproducible_and_counted(sc):
    a = Faults(drop=0.2, duplicate=0.1, seed=3)
    b = Faults(drop=0.2, duplicate=0.1, seed=3)
    ra = _harness_run(sc, InprocTransport(), slots=80, faults=a)
    rb = _harness_run(sc, InprocTransport(), slots=80, faults=b)
    assert ra[0].true_cost == rb[0].true_cost
    assert a.counts == b.counts and a.counts["dropped"] > 0 and a.counts["duplicated"] > 0
    # a repeated request is answered identically: no error recorded
    assert not ra[0].errors


def test_faults_refuse_bad_probability():
    with pytest.raises(ValueError, match="drop"):
        Faults(drop=1.5)


def test_parse_reply_refuses_garbage(sc):
    good = {"slot": 3, "sensor_channels": [0, None, None, None, None],
            "actuator_channels": [None, 1, None, None, None],
            "commands": [{"actuator": 1, "u": 0.5}],
            "estimate": {"state_cost": 1.0, "estimation_cost": 2.0}}
    D, u, j = parse_reply(good, 3, sc)
    assert D[0, 0] and D[sc.M + 1, 1] and u[1] == 0.5 and j == 3.0
    with pytest.raises(ReplyError, match="slot"):
        parse_reply(good, 4, sc)
    bad = {**good, "actuator_channels": [0, None, None, None, None]}
    with pytest.raises(ReplyError, match="one channel"):
        parse_reply(bad, 3, sc)
    with pytest.raises(ReplyError, match="no channel"):
        parse_reply({**good, "commands": [{"actuator": 0, "u": 1.0}]}, 3, sc)
    with pytest.raises(ReplyError, match="malformed"):
        parse_reply({"slot": 3}, 3, sc)


class _Garbage(BaseHTTPRequestHandler):
    def do_PUT(self):  # noqa: N802 - the http.server API
        self._send(b'{"plant": "x"}')

    def do_POST(self):  # noqa: N802
        self._send(b"this is not json")

    def _send(self, body):
        self.rfile.read(int(self.headers.get("Content-Length", 0)))
        self.send_response(200)
        self.send_header("Content-Length", str(len(body)))
        self.end_headers()
        self.wfile.write(body)

    def log_message(self, *a):
        pass


def _cli(*args, timeout=60):
    return subprocess.run([sys.executable, "-m", "sim", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_garbage_service_reports_every_slot_and_exits_nonzero(sc):
    srv = HTTPServer(("127.0.0.1", 0), _Garbage)
    t = threading.Thread(target=srv.serve_forever, daemon=True)
    t.start()
    try:
        p = _cli("run", "--transport", "http", "--url", f"http://127.0.0.1:{srv.server_port}",
                 "--policy", POLICY, "--slots", "5", "--no-pacing", "--json")
    finally:
        srv.shutdown()
    assert p.returncode == 1
    rep = json.loads(p.stdout)
    assert rep["missed_slots"] == 5 and len(rep["errors"]) == 5
    # it has no /metrics: the drops are unknown, and the report says why
    assert rep["dropped"] is None and "/metrics" in rep["dropped_note"]
    assert "Traceback" not in p.stderr


def test_service_down_exits_nonzero_without_traceback():
    p = _cli("run", "--transport", "http", "--url", f"http://127.0.0.1:{free_port()}",
             "--policy", POLICY, "--slots", "5", "--no-pacing")
    assert p.returncode == 1
    assert "cannot create the plants" in p.stderr
    assert "Traceback" not in p.stderr


def test_summary_percentiles(sc, inproc_runs):
    rep = summary(inproc_runs, SLOTS)
    lat = rep["latency_ms"]
    assert lat["p50"] <= lat["p95"] <= lat["p99"] <= lat["max"]
    assert rep["missed_slots"] == 0 and rep["J_true"] > 0


@pytest.mark.slow
def test_restart_mid_run_restores_state(sc, tmp_path):
    """``kill -9`` of the service before slot 35 and a restart from its state directory
    (written every S stepped slots), as ``sim run --spawn --restart-at`` does: the plant
    resumes at the slot of its state file, which is at most S answered slots behind the
    kill whatever the machine's speed (the step after a snapshot waits until it is
    durable), and the run goes on with at most the one refusal the gap asks for."""
    S, KILL = 10, 35
    state = tmp_path / "state"
    on_disk = {}

    class Recorded(ServiceProcess):
        """Reads the state file between the kill and the restart."""

        def restart(self, kill=True):
            self.stop(kill=kill)
            on_disk["slot"] = json.loads((state / "plant0.json").read_text())["state"]["slot"]
            self.start()

    with Recorded(free_port(), ["--state-dir", str(state), "--state-every", str(S)]) as svc:
        tr = HttpTransport(svc.url)
        h = Harness(sc, tr, n_plants=1, seed=0, slot_ms=10.0, pacing=True)
        h.service, h.restart_at = svc, KILL
        tr.create("plant0", {"scenario": sc.name, "policy": POLICY, "seed": 0, "slot_ms": 10.0})
        runs = h.run(60)
        after = tr.state("plant0")
        tr.close()
    assert len(h.events) == 1
    restored = int(h.events[0].split("restored plant0 at slot ")[1].split()[0])
    assert restored == on_disk["slot"]  # the new process starts from the file
    errors = dict(runs[0].errors)
    answered = [s for s in range(KILL) if s not in errors]
    # at most S slots lost: no more than S answered slots after the one on disk, and the
    # file is of a slot that was sent (a step times out on the client, not in the service)
    assert restored <= KILL - 1 and sum(1 for s in answered if s > restored) <= S, (
        restored, answered[-12:])
    # after the restart: the slots step on; a refusal only for the first slot, whose
    # packets are of a slot the restored plant did not schedule (a gap since restored)
    refused = {s: m for s, m in errors.items() if " HTTP 4" in m}
    assert not any(" HTTP 5" in m for m in errors.values()), errors
    assert set(refused) <= ({KILL} if restored < KILL - 1 else set()), refused
    assert after["slot"] == 59 and runs[0].fallbacks == 0
    assert h.dropped_note is None and sum(h.dropped.values()) == len(refused)


# --------------------------------------------------------------------------- load generator


def test_load_bodies_are_the_harness_bodies_as_text(sc):
    """The generator's JSON text reads back as the body the harness sends, floats exact."""
    from sim.env import EVAL, PlantRadio
    from sim.harness import play_slot
    from sim.load import _Slotted
    from wncs.matching import from_channels

    g = _Slotted(sc, 0, [(3, "a"), (7, "b")], 0.0)
    ref = PlantRadio(sc, 2)
    ref.reset(0, [3, 7], EVAL)
    rng = np.random.default_rng(0)
    meas, acks = [[], []], [[], []]
    for s in range(25):
        texts = [json.loads(b) for b in g.bodies(s)]
        csi = ref.csi
        for i in range(2):
            want = {"slot": s, "csi": csi[i].tolist(), "measurements": meas[i], "acks": acks[i]}
            assert texts[i] == want
        assert g.csi_texts()[0] == json.dumps(csi[0].tolist())
        chans = np.full((2, sc.D), -1)
        for i in range(2):  # a random assignment, one device per channel
            dev = rng.permutation(sc.D)[:sc.L]
            chans[i, dev] = np.arange(sc.L)
        u = rng.standard_normal((2, sc.N))
        for i in range(2):
            g.take(i, chans[i], u[i])
        g.close_slot()
        u_rx, meas, acks = play_slot(ref, from_channels(chans, sc.L), u)
        ref.advance(u_rx)
        np.testing.assert_array_equal(g.radio.x, ref.x)
        np.testing.assert_array_equal(g.radio.h, ref.h)


def test_load_groups_keep_each_plant_episode(sc):
    """A plant's streams are its own episode's, whatever group it lands in."""
    from sim.load import _phase_groups

    plants = [(10 + i, f"p{i}") for i in range(6)]
    groups = _phase_groups(plants, [0.0] * 5 + [0.5], sc, 4)
    assert [g.ids for g in groups] == [["p0", "p1", "p2", "p3"], ["p4"], ["p5"]]
    assert [g.phase for g in groups] == [0.0, 0.0, 0.5]
    alone = BatchedEnv(sc, 1)
    alone.reset(4, [15])
    np.testing.assert_array_equal(groups[2].radio.h[0], alone.h[0])


def test_load_connection_frames_replies_split_and_pipelined():
    from sim.load import _Conn

    c = _Conn("127.0.0.1", 1, b"")
    one = b'HTTP/1.1 200 OK\r\ncontent-type: application/json\r\nContent-Length: 8\r\n\r\n{"a": 1}'
    two = b"HTTP/1.1 409 Conflict\r\nContent-Length: 2\r\n\r\n{}"
    data = one + two
    assert c.replies(data[:30]) == []
    assert c.replies(data[30:len(one) + 5]) == [(200, b'{"a": 1}')]
    assert c.replies(data[len(one) + 5:]) == [(409, b"{}")]
    assert c.buf == b""


def test_reply_channels_matches_parse_reply(sc):
    from sim.harness import reply_channels

    rep = {"slot": 3, "sensor_channels": [0, None, 4, None, None],
           "actuator_channels": [None, 1, None, 2, None],
           "commands": [{"actuator": 1, "u": 0.5}, {"actuator": 3, "u": -1.25}],
           "estimate": {"state_cost": 1.0, "estimation_cost": 2.0}}
    chans, u, j = reply_channels(rep, 3, sc.M, sc.N, sc.L)
    assert chans == [0, -1, 4, -1, -1, -1, 1, -1, 2, -1] and u == [0, 0.5, 0, -1.25, 0]
    D, uu, jj = parse_reply(rep, 3, sc)
    assert D.sum() == 4 and D[2, 4] and D[sc.M + 3, 2] and list(uu) == u and jj == j == 3.0
    with pytest.raises(ReplyError, match="out of range"):
        reply_channels({**rep, "sensor_channels": [5, None, None, None, None]}, 3, sc.M, sc.N,
                       sc.L)
    with pytest.raises(ReplyError, match="out of range"):
        reply_channels({**rep, "sensor_channels": [-2, None, None, None, None]}, 3, sc.M,
                       sc.N, sc.L)


def test_load_stage_over_http_and_zenoh(zenoh_service):
    """A short paced stage through each transport: every step answered, the CPU reported.
    (A CLI run: the workers are forked, and this process has zenoh sessions open.)"""
    svc, endpoint = zenoh_service
    for transport, frames in (("http", []), ("zenoh", []),
                              ("zenoh", ["--frames", "aggregated", "--encoding", "binary"])):
        p = _cli("load", "--transport", transport, "--url", svc.url, "--connect", endpoint,
                 "--policy", POLICY, "--slots", "40", "--min-steps", "0", "--start", "5",
                 "--max-plants", "5", "--workers", "2", "--service-pid", str(svc.proc.pid),
                 "--json", *frames, timeout=120)
        assert p.returncode == 0, p.stderr
        st = json.loads(p.stdout)["stages"][0]
        assert st["steps"] == 200 and st["errors"] == 0, (transport, frames, st)
        # how many slots missed their deadline is the machine's (benchmarks measure it); the
        # stage reports a rate and a latency either way
        assert 0.0 <= st["miss_rate"] <= 1.0, (transport, frames, st)
        assert math.isfinite(st["p50_ms"]) and st["p50_ms"] > 0.0, (transport, frames, st)
        assert st["client_cpu_s"] > 0 and st["service_cpu_s"] > 0, st
        # the stall probe reported, and the hypervisor's steal was read
        assert st["stalls"] is not None and st["steal_ms"] is not None, st
        # the stage's plants were deleted afterwards
        assert st["undeleted"] == 0, st
        assert httpx.get(f"{svc.url}/v1/plants/load0").status_code == 404


def _stage_result(n, slots=10, miss=0.0, stall=0.0, steal=None) -> dict:
    """What :func:`sim.load.stage` returns, for ramps run on scripted stages."""
    return {"plants": n, "slots": slots, "steps": slots * n, "miss_rate": miss, "errors": 0,
            "p50_ms": 1.0, "p99_ms": 2.0, "steps_per_s": 1.0, "client_cpu_s": 0.0,
            "service_cpu_s": None, "wall_s": 1.0, "stalls": int(stall > 0),
            "worst_stall_ms": stall, "steal_ms": steal}


def _scripted_ramp(monkeypatch, script, what):
    """``ramp`` over scripted stages: ``script`` maps a plant count to what each attempt
    at that size gives, ``(miss rate, value)``, the value going to ``what`` ("stall" or
    "steal"). Returns ``run(**kwargs)`` (the ramp from 4 plants in steps of 2) and the
    list of plant counts the stages were called with."""
    from sim import load as ld

    calls = []

    def fake_stage(host, port, n, *a, **k):
        calls.append(n)
        miss, value = script[n].pop(0)
        return _stage_result(n, miss=miss, **{what: value})

    monkeypatch.setattr(ld, "stage", fake_stage)

    def run(**kw):
        return ld.ramp("http://127.0.0.1:1", "x", "gca", 0, 10, 10.0, 4, 2, 20, 1,
                       log=lambda *_: None, **kw)

    return run, calls


def test_ramp_runs_a_stalled_stage_once_more(monkeypatch):
    """A stage that failed while the machine stalled for the slot less the p99 (8 ms here)
    runs again once; a failure without such a stall, or a second one, ends the ramp."""
    script = {  # plants → what each attempt at that size gives (miss rate, worst stall ms)
        4: [(0.0, 0.0)], 6: [(0.01, 12.0), (0.0, 0.0)], 8: [(0.01, 15.0), (0.01, 15.0)],
    }
    run, calls = _scripted_ramp(monkeypatch, script, "stall")
    res = run()
    assert calls == [4, 6, 6, 8, 8]
    assert res["capacity"] == 6
    assert [s["rerun"] for s in res["stages"]] == [False, True, False, True, False]
    calls.clear()
    script.update({4: [(0.01, 3.0)]})
    assert run()["capacity"] == 0
    assert calls == [4]
    calls.clear()
    script.update({4: [(0.01, 30.0)]})
    assert run(rerun_stalled=False)["capacity"] == 0
    assert calls == [4]


def test_ramp_runs_a_stage_with_steal_once_more(monkeypatch):
    """A failed stage during which the hypervisor took CPU time (steal) runs again once,
    however short the probe's stalls were; without steal it ends the ramp."""
    script = {4: [(0.01, 10.0), (0.0, 0.0)], 6: [(0.01, 10.0), (0.01, 10.0)],
              8: [(0.01, 0.0)]}
    run, calls = _scripted_ramp(monkeypatch, script, "steal")
    res = run()
    assert calls == [4, 4, 6, 6] and res["capacity"] == 4
    assert [s["rerun"] for s in res["stages"]] == [True, False, True, False]
    calls.clear()
    script.update({4: [(0.0, 0.0)], 6: [(0.01, 0.0)]})
    assert run()["capacity"] == 4
    assert calls == [4, 6]


def test_ramp_stages_run_at_least_min_steps_and_say_why_they_ended(monkeypatch):
    """A stage of n plants runs max(slots, ⌈min_steps / n⌉) slots; the ramp reports whether
    a failed stage, --max-plants or the time budget ended it."""
    from sim import load as ld

    seen = []

    def fake_stage(host, port, n, scenario, policy, seed, slots, *a, **k):
        seen.append((n, slots))
        return _stage_result(n, slots, miss=0.01 if n >= 8 else 0.0)

    monkeypatch.setattr(ld, "stage", fake_stage)
    res = ld.ramp("http://127.0.0.1:1", "x", "gca", 0, 300, 10.0, 3, 2, 20, 1,
                  log=lambda *_: None, min_steps=10_000)
    assert seen == [(3, 3334), (5, 2000), (7, 1429), (9, 1112)]
    assert res["capacity"] == 7 and res["ended"] == "failed" and res["min_steps"] == 10_000
    seen.clear()
    res = ld.ramp("http://127.0.0.1:1", "x", "gca", 0, 300, 10.0, 2, 2, 6, 1,
                  log=lambda *_: None, min_steps=100)
    assert seen == [(2, 300), (4, 300), (6, 300)]
    assert res["capacity"] == 6 and res["ended"] == "max_plants"
    seen.clear()
    res = ld.ramp("http://127.0.0.1:1", "x", "gca", 0, 300, 10.0, 2, 2, 6, 1,
                  log=lambda *_: None, budget_s=0.0)
    assert seen == [] and res["capacity"] == 0 and res["ended"] == "budget"
