"""Field property tests: random traffic as the field makes it, through the in-process service.

Hypothesis draws a run of field events for a plant at 5×5×5 and 20×20×20, for every
deployable policy: outages (slots stepped with no packets at all, or with no sensor
packets while the actuators acknowledge), gaps in the slot numbers, loss bursts,
replays of the same body, conflicting bodies and older slots (409), duplicates and
malformed items (422). The plant must answer every slot without an exception other
than the documented 4xx ones, with no non-finite number in any reply or state, leave
its state unchanged on a refusal, count no step error, and after every outage come
back to the estimation cost Tr(QP) of an undisturbed plant of the same policy (within
3 s of slots at 10 ms).

The radio is a stand-in of the test: CSI drawn per slot over the shipped gain levels,
a scheduled packet gets through when its channel's gain is at least 1e-7 (SPEC §2:
success probability 1 in float64) unless a loss burst drops it; the true plant
x(t+1) = clip(A x + B u_rx + w) gives the measurements. The recovery slots use the
same draws (common random numbers) for the disturbed and the undisturbed plant.
"""

from __future__ import annotations

import functools
import json
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, Phase, given, note, settings
from hypothesis import strategies as st
from prometheus_client import generate_latest
from pydantic import ValidationError
from service_helpers import deployable as shared_deployable

from service.config import PACKAGE_ROOT
from service.errors import BadInputError, SlotConflictError
from service.inproc import InprocService
from wncs.scenario import load

ROOT = PACKAGE_ROOT
SHIPPED = sorted(p.stem for p in (ROOT / "scenarios").glob("*.json"))
REFUSED = (BadInputError, SlotConflictError, ValidationError)  # 422, 409, 422
GOOD_GAIN = 1e-7  # gains ≥ 1e-7 decode with probability 1 in float64 (SPEC §2)
WARMUP = 50  # slots of normal traffic before the field happens
# after a disturbance the plant has RECOVERY slots (3 s at 10 ms) to bring its median Tr(QP)
# over SPAN slots within RECOVERED× that of an undisturbed plant over the same slots
RECOVERY, SPAN, RECOVERED = 300, 50, 2.0
FAST_SCALES = ("L5-N5-M5", "L20-N20-M20")  # the other shipped scales run with the slow tests


@functools.cache
def scenario(name):
    return load(ROOT / "scenarios" / f"{name}.json")


@functools.cache
def deployable(name) -> list[str]:
    return shared_deployable(scenario(name))


def _finite(obj) -> bool:
    if isinstance(obj, float):
        return math.isfinite(obj)
    if isinstance(obj, dict):
        return all(_finite(v) for v in obj.values())
    if isinstance(obj, list | tuple):
        return all(_finite(v) for v in obj)
    return True


def step_errors(svc) -> dict:
    text = generate_latest(svc.metrics.registry).decode()
    return {line.rsplit(" ", 1)[0]: float(line.rsplit(" ", 1)[1]) for line in text.splitlines()
            if line.startswith("wncs_step_errors_total{")}


class Field:
    """One plant driven through :class:`InprocService` by a stand-in radio and true plant."""

    def __init__(self, svc: InprocService, pid: str, name: str, policy: str, seed: int):
        self.svc, self.pid = svc, pid
        self.sc = sc = scenario(name)
        svc.create(pid, {"scenario": name, "policy": policy, "seed": seed})
        self.rng = np.random.default_rng(seed)
        self.Lw, self.Lv = np.linalg.cholesky(sc.W), np.linalg.cholesky(sc.V)
        self.x = np.zeros(sc.K)
        self.slot = -1  # the last answered slot
        self.rep = self.G = self.body = None
        self.est_costs: list[float] = []

    def _draws(self, rng):
        sc = self.sc
        return (10.0 ** rng.integers(-10, 0, (sc.D, sc.L)), rng.random(sc.D),
                rng.standard_normal(sc.K), rng.standard_normal(sc.M))

    def next_body(self, rng=None, p_loss=0.0, sensors=True, acks=True, gap=0):
        """The request of the next slot (and the true plant's move through the last one)."""
        sc = self.sc
        rng = self.rng if rng is None else rng
        csi, u_pk, w, v = self._draws(rng)
        meas, acked, u_rx = [], [], np.zeros(sc.N)
        if self.rep is not None and gap == 0:
            y = sc.C @ self.x + self.Lv @ v
            for m, ch in enumerate(self.rep["sensor_channels"]):
                if (ch is not None and sensors and self.G[m, ch] >= GOOD_GAIN
                        and u_pk[m] >= p_loss):
                    meas.append({"sensor": m, "value": float(y[m])})
            cmds = {c["actuator"]: c["u"] for c in self.rep["commands"]}
            for n, ch in enumerate(self.rep["actuator_channels"]):
                if (ch is not None and acks and self.G[sc.M + n, ch] >= GOOD_GAIN
                        and u_pk[sc.M + n] >= p_loss):
                    acked.append(n)
                    u_rx[n] = cmds.get(n, 0.0)
        body = {"slot": self.slot + 1 + gap, "csi": csi.tolist(), "measurements": meas,
                "acks": acked}
        return body, csi, (u_rx, w, gap)

    def _move(self, move):
        """x(t+1) = clip(A x + B u_rx + w), then the lost slots of a gap with u_rx = 0."""
        sc = self.sc
        u_rx, w, gap = move
        if self.rep is not None:
            self.x = np.clip(sc.A @ self.x + sc.B @ u_rx + self.Lw @ w, -sc.x_max, sc.x_max)
            for _ in range(gap):
                w = self.rng.standard_normal(sc.K)
                self.x = np.clip(sc.A @ self.x + self.Lw @ w, -sc.x_max, sc.x_max)

    def step(self, **kw):
        body, csi, move = self.next_body(**kw)
        rep = self.svc.step(self.pid, body)
        assert rep["slot"] == body["slot"] and rep["missed_slots"] == kw.get("gap", 0)
        assert _finite(rep), rep
        assert rep["estimate"]["estimation_cost"] >= 0.0, rep  # Tr(QP) of a PSD P
        self._move(move)
        self.rep, self.G, self.body, self.slot = rep, csi, body, body["slot"]
        self.est_costs.append(rep["estimate"]["estimation_cost"])
        return rep

    def state(self) -> str:
        """The plant's state (JSON), checked: finite, P symmetric positive semi-definite."""
        st_ = self.svc.state(self.pid)
        assert _finite(st_)
        P = np.asarray(st_["P"])
        np.testing.assert_allclose(P, P.T, rtol=1e-12, atol=0.0)
        ev = np.linalg.eigvalsh(P)
        assert ev.min() >= -1e-9 * max(1.0, abs(ev).max()), f"P not PSD: eigenvalues {ev}"
        return json.dumps(st_, sort_keys=True)

    def refused(self, body) -> None:
        """A request that must be refused (409 or 422) and leave the plant as it was."""
        before = self.state()
        with pytest.raises(REFUSED):
            self.svc.step(self.pid, body)
        assert self.state() == before

    def recovery(self, phase_seed: int, stop=None) -> list[float]:
        """Up to RECOVERY slots of normal traffic on draws of their own (the same for every
        plant: common random numbers); Tr(QP) of each. ``stop(costs)`` ends it early."""
        costs = []
        for k in range(RECOVERY):
            costs.append(self.step(rng=np.random.default_rng([phase_seed, k]))
                         ["estimate"]["estimation_cost"])
            if stop is not None and stop(costs):
                break
        return costs


@functools.cache
def undisturbed(name: str, policy: str, phase_seed: int) -> tuple:
    """Tr(QP) of a plant that saw no disturbance, over the recovery draws (after a warm-up)."""
    f = Field(InprocService(), "ref", name, policy, 0)
    for _ in range(WARMUP):
        f.step()
    return tuple(f.recovery(phase_seed))


def assert_recovered(f: Field, name: str, policy: str, phase_seed: int = 99) -> None:
    """Within RECOVERY slots the median Tr(QP) over the last SPAN slots comes within
    RECOVERED× that of the undisturbed plant over the same slots (same draws)."""
    ref = np.asarray(undisturbed(name, policy, phase_seed))

    def back(costs):
        k = len(costs)
        return k >= SPAN and np.median(costs[-SPAN:]) <= RECOVERED * np.median(ref[k - SPAN:k])

    costs = f.recovery(phase_seed, back)
    assert back(costs), (
        f"{policy} at {name}: median Tr(QP) {np.median(costs[-SPAN:]):.4g} over the last "
        f"{SPAN} of {RECOVERY} slots after the disturbance, against "
        f"{np.median(ref[-SPAN:]):.4g} undisturbed (same draws)")


# --------------------------------------------------------------------------- events


def run_events(f: Field, events) -> None:
    sc = f.sc
    for ev in events:
        kind = ev[0]
        if kind == "normal":
            for _ in range(ev[1]):
                f.step()
        elif kind == "burst":  # each scheduled packet lost with probability p
            for _ in range(ev[1]):
                f.step(p_loss=ev[2])
        elif kind == "silent":  # slots stepped with no measurements and no ACKs
            for _ in range(ev[1]):
                f.step(sensors=False, acks=False)
        elif kind == "sensor_outage":  # no sensor packets, actuators acknowledged
            for _ in range(ev[1]):
                f.step(sensors=False)
        elif kind == "gap":  # slot numbers jump: the lost slots are propagated
            f.step(gap=ev[1])
        elif kind == "replay":
            before = f.state()
            assert f.svc.step(f.pid, f.body) == f.rep
            assert f.state() == before
        elif kind == "conflict":  # the same slot with another body
            body, _, _ = f.next_body()
            f.refused({**body, "slot": f.slot})
        elif kind == "older":
            body, _, _ = f.next_body()
            f.refused({**body, "slot": f.slot - 1})
        elif kind == "bad":
            body, _, _ = f.next_body()
            bad = malformed(ev[1], body, f.rep, sc)
            f.refused(bad)
        else:
            raise AssertionError(kind)
        f.state()  # finite after every event


def malformed(kind: str, body: dict, rep: dict, sc) -> dict:
    b = json.loads(json.dumps(body))
    scheduled_s = [m for m, c in enumerate(rep["sensor_channels"]) if c is not None]
    idle_s = [m for m, c in enumerate(rep["sensor_channels"]) if c is None]
    idle_a = [n for n, c in enumerate(rep["actuator_channels"]) if c is None]
    scheduled_a = [n for n, c in enumerate(rep["actuator_channels"]) if c is not None]
    if kind == "dup_sensor" and scheduled_s:
        m = scheduled_s[0]
        b["measurements"] = [{"sensor": m, "value": 0.5}, {"sensor": m, "value": 0.5}]
    elif kind == "dup_ack" and scheduled_a:
        b["acks"] = [scheduled_a[0], scheduled_a[0]]
    elif kind == "unscheduled_sensor" and idle_s:
        b["measurements"] = [{"sensor": idle_s[0], "value": 0.5}]
    elif kind == "unscheduled_ack" and idle_a:
        b["acks"] = [idle_a[0]]
    elif kind == "sensor_range":
        b["measurements"] = [{"sensor": sc.M, "value": 0.5}]
    elif kind == "ack_range":
        b["acks"] = [sc.N]
    elif kind == "csi_cols":
        b["csi"] = [row[:-1] for row in b["csi"]]
    elif kind == "gain_zero":
        b["csi"][sc.D - 1][0] = 0.0
    elif kind == "nan":
        b["measurements"] = [{"sensor": 0, "value": float("nan")}]
    elif kind == "unknown_field":
        b["colour"] = "red"
    else:  # csi_rows, and the kinds above when nothing fits them
        b["csi"] = b["csi"][:-1]
    return b


BAD = ["dup_sensor", "dup_ack", "unscheduled_sensor", "unscheduled_ack", "sensor_range",
       "ack_range", "csi_rows", "csi_cols", "gain_zero", "nan", "unknown_field"]


def events(outage_max: int, n_max: int):
    outage = st.integers(0, outage_max)
    event = st.one_of(
        st.tuples(st.just("normal"), st.integers(1, 30)),
        st.tuples(st.just("burst"), st.integers(1, 60), st.floats(0.3, 1.0)),
        st.tuples(st.just("silent"), outage),
        st.tuples(st.just("sensor_outage"), outage),
        st.tuples(st.just("gap"), st.integers(0, 10_000)),
        st.tuples(st.just("replay")),
        st.tuples(st.just("conflict")),
        st.tuples(st.just("older")),
        st.tuples(st.just("bad"), st.sampled_from(BAD)),
    )
    return st.lists(event, min_size=1, max_size=n_max)


# a failing run is reported as drawn: shrinking it would replay thousands of slots
NO_SHRINK = (Phase.explicit, Phase.reuse, Phase.generate)
FIELD_CASES = [(name, p) for name in FAST_SCALES for p in deployable(name)]


def _field(name, policy, evs, seed):
    note(f"{name} {policy} seed={seed} events={evs}")
    svc = InprocService()
    f = Field(svc, "p", name, policy, seed)
    for _ in range(WARMUP):  # a plant in its normal regime before the field happens
        f.step()
    run_events(f, evs)
    assert step_errors(svc) == {}
    assert_recovered(f, name, policy)


@pytest.mark.parametrize("name,policy", FIELD_CASES)
@settings(max_examples=2, deadline=None, phases=NO_SHRINK,
          suppress_health_check=[HealthCheck.too_slow])
@given(evs=events(outage_max=200, n_max=5), seed=st.integers(0, 2**31 - 1))
def test_field_traffic(name, policy, evs, seed):
    _field(name, policy, evs, seed)


@pytest.mark.slow
@pytest.mark.parametrize("name,policy", FIELD_CASES)
@settings(max_examples=5, deadline=None, phases=NO_SHRINK,
          suppress_health_check=[HealthCheck.too_slow])
@given(evs=events(outage_max=10_000, n_max=4), seed=st.integers(0, 2**31 - 1))
def test_field_traffic_long_outages(name, policy, evs, seed):
    _field(name, policy, evs, seed)


# --------------------------------------------------------------------------- issue 13, bullet 1

OUTAGE_CASES = [pytest.param(name, p, marks=() if name in FAST_SCALES else pytest.mark.slow)
                for name in SHIPPED for p in deployable(name)]


@pytest.mark.parametrize("name,policy", OUTAGE_CASES)
def test_300_slots_without_sensor_packets_then_packets_again(name, policy):
    """300 slots (3 s at 10 ms) in which no sensor packet arrives while the actuators are
    acknowledged as usual, then the packets again: no error, and the estimate recovers."""
    svc = InprocService()
    f = Field(svc, "p", name, policy, 0)
    for _ in range(WARMUP):
        f.step()
    for _ in range(300):
        f.step(sensors=False)
    f.state()
    assert step_errors(svc) == {}
    f.step()  # the first packets again
    f.state()
    assert_recovered(f, name, policy)
    assert step_errors(svc) == {}


@pytest.mark.parametrize("name", ["L5-N5-M5", "L20-N20-M20"])
def test_a_gap_of_2_62_slots_is_answered_in_its_slot_and_the_plant_recovers(name):
    """One request 2⁶² slots after the last: answered at once (the gap is propagated until
    the estimator's bound has held, the rest counted), finite, `diverged` while the bound
    holds, and normal traffic brings the estimate back: `diverged` off, Tr(QP) recovered."""
    from service.controller import GAP_HELD, GAP_MAX

    svc = InprocService()
    f = Field(svc, "p", name, "sa_aoi+sa_lqr", 0)
    for _ in range(WARMUP):
        f.step()
    calls = []
    real = svc.plants.get("p").filter.predict
    svc.plants.get("p").filter.predict = lambda *a: calls.append(1) or real(*a)
    body, csi, _ = f.next_body(gap=2**62)  # the true plant is not moved through 2⁶² slots
    rep = svc.step("p", body)
    assert rep["missed_slots"] == 2**62 and _finite(rep)
    f.rep, f.G, f.body, f.slot = rep, csi, body, body["slot"]
    assert rep["diverged"] is True and svc.state("p")["diverged"] is True
    assert GAP_HELD <= len(calls) <= GAP_MAX  # stopped where the bound held, not at 2⁶²
    f.state()
    assert_recovered(f, name, "sa_aoi+sa_lqr")
    assert f.rep["diverged"] is False and svc.state("p")["diverged"] is False
    assert step_errors(svc) == {}


# --------------------------------------------------------------------------- the disk fails


def _counter(svc, name: str, **labels) -> float:
    """One sample of the service's metrics (0 when it has not been counted)."""
    want = name + "{" + ",".join(f'{k}="{v}"' for k, v in labels.items()) + "}"
    for line in generate_latest(svc.metrics.registry).decode().splitlines():
        if line.rsplit(" ", 1)[0] == want:
            return float(line.rsplit(" ", 1)[1])
    return 0.0


def _stepper(client, plant="default", seed=0):
    """Steps ``plant`` over HTTP through the next slot (CSI only): asserts every one is
    answered; returns the slot stepped."""
    from service_helpers import csi_rows

    rng, slot = np.random.default_rng(seed), [-1]

    def step():
        slot[0] += 1
        r = client.post(f"/v1/plants/{plant}/step",
                        json={"slot": slot[0], "csi": csi_rows(rng, 10, 5)})
        assert r.status_code == 200, r.text
        return slot[0]
    return step


def _saved_slot(path):
    return json.loads(path.read_text())["state"]["slot"]


def _until(cond, timeout_s, what):
    """A bound for liveness only, far beyond the time it takes."""
    import time

    end = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"not within {timeout_s:.0f} s: {what}")
        time.sleep(0.02)


def test_state_dir_gone_mid_run_the_plants_step_on_and_writes_resume(tmp_path, caplog):
    """The state directory turned into a file under a running service: every slot is still
    answered, the failed writes are counted and logged once for the run of failures; a
    plant created meanwhile gets its file, and the stepping one a current one, once the
    directory can be made again."""
    from fastapi.testclient import TestClient
    from service_helpers import make_app

    d = tmp_path / "state"
    with TestClient(make_app(policy="round_robin+lqr", state={"dir": str(d), "every": 2})) as c:
        svc, step = c.app.state.svc, _stepper(c)
        store = svc.store
        for _ in range(10):
            s = step()
        assert store.flush() and _saved_slot(d / "default.json") == s == 9
        d.rename(tmp_path / "moved")
        d.write_text("a file where the state directory was")
        caplog.clear()
        with caplog.at_level("WARNING", logger="service.persistence"):
            for _ in range(20):
                step()
            assert c.put("/v1/plants/idle", json={"policy": "round_robin+lqr"}).status_code == 200
            assert store.flush()
            failed = _counter(svc, "wncs_state_writes_total", result="error")
            assert failed >= 11  # 10 snapshots of default and the new plant's, at least
            errors = [r for r in caplog.records if r.levelname == "ERROR"]
            assert len(errors) == 1 and "cannot write state" in errors[0].getMessage(), errors
            d.unlink()  # the disk comes back (the directory is made again)
            for _ in range(2):
                s = step()
            assert store.flush()
            assert _saved_slot(d / "default.json") == s == 31
            # the plant that only failed is written too, without a step of its own
            _until(lambda: (d / "idle.json").exists(), 30, "the failed snapshot tried again")
        back = [r for r in caplog.records if "succeed again" in r.getMessage()]
        assert len(back) == 1, [r.getMessage() for r in caplog.records]
        assert [r.levelname for r in caplog.records].count("ERROR") == 1
        assert _counter(svc, "wncs_state_writes_total", result="error") == failed
        assert not list(d.glob(".*.tmp"))


def test_a_full_disk_leaves_no_temporary_file_and_the_plants_step_on(tmp_path, monkeypatch):
    """ENOSPC at the fsync: the write fails, the temporary file is removed; the writer goes
    on (a snapshot that is no JSON does not stop it either)."""
    import errno
    import os

    from service import persistence
    from service.persistence import StateStore, atomic_write

    real_fsync = os.fsync

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(persistence.os, "fsync", full)
    with pytest.raises(OSError):
        atomic_write(tmp_path / "p.json", b"{}")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr(persistence.os, "fsync", real_fsync)

    class Ctl:
        def __init__(self, id, snap):
            self.id, self.snap = id, snap

        def snapshot(self):
            return self.snap

    store = StateStore(tmp_path / "s", every=1)
    store.save(Ctl("bad", {"plant": "bad", "state": {}, "x": object()}))  # not JSON
    store.save(Ctl("good", {"plant": "good", "state": {"slot": 3}}))
    assert store.flush() and store._thread.is_alive()
    assert _saved_slot(tmp_path / "s" / "good.json") == 3
    assert not (tmp_path / "s" / "bad.json").exists()
    store.close()


def test_a_hung_disk_costs_the_slots_one_wait_and_holds_one_snapshot_a_plant(monkeypatch,
                                                                            tmp_path):
    """A write that does not return: the step after the next snapshot waits WAIT_S once
    (counted ``late``), then the slots go on without waiting; the writer holds the newest
    snapshot of each plant (the older ones counted ``superseded``), not a queue; when the
    disk returns the newest state is written."""
    import threading

    from fastapi.testclient import TestClient
    from service_helpers import make_app

    from service import persistence

    release, real = threading.Event(), persistence.atomic_write

    def hung(path, data):
        release.wait()
        real(path, data)

    d = tmp_path / "state"
    with TestClient(make_app(policy="round_robin+lqr", state={"dir": str(d), "every": 1})) as c:
        svc, step = c.app.state.svc, _stepper(c)
        step()
        assert svc.store.flush()
        monkeypatch.setattr(persistence, "WAIT_S", 0.2)
        monkeypatch.setattr(persistence, "atomic_write", hung)
        for _ in range(40):
            s = step()
        assert _counter(svc, "wncs_state_writes_total", result="late") == 1
        assert len(svc.store._todo) <= 1  # the plant's newest snapshot, no queue
        assert _counter(svc, "wncs_state_writes_total", result="superseded") >= 30
        release.set()
        assert svc.store.flush(30)
        assert _saved_slot(d / "default.json") == s


# ------------------------------------------------------------- the loss-rate estimator busy


def _child_pids() -> set[int]:
    import os
    from pathlib import Path

    me, out = os.getpid(), set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            ppid = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            if ppid == me:
                out.add(int(d.name))
        except (OSError, IndexError, ValueError):
            continue
    return out


@pytest.mark.parametrize("n", [100, pytest.param(1000, marks=pytest.mark.slow)])
def test_many_new_scenarios_queue_a_bounded_few_estimations_and_every_plant_answers(n):
    """A client creates n plants (1,000 in the slow run), each of its own inline scenario,
    while the estimator
    is busy: at most ``max_waiting`` scenarios wait, the rest are refused at once and say so
    (``loss_rates: failed: …``), no more than one child process is started, and every
    plant answers its slots with its stand-in meanwhile. A replaced or deleted plant gives
    its turn up; the waiting ones are estimated when the estimator is free, and a refused
    plant created again then gets its rates too."""
    import threading

    from wncs import scenario as scn

    base = scn.generate(3, 3, 2, 3, seed=11, bad_bias=1.5).to_dict()
    svc = InprocService()
    cal = svc.plants.calibrator
    before = _child_pids()
    gate = threading.Event()
    busy = cal.submit(gate.wait)  # the estimator is busy with someone else's job

    def spec(k):  # the seed is part of the content: every k is a scenario of its own
        return {"scenario": {**base, "seed": 1000 + k}, "policy": "sa_aoi+sa_lqr"}

    rng = np.random.default_rng(3)
    csi = lambda: (10.0 ** rng.integers(-8, 0, size=(5, 3))).tolist()  # noqa: E731
    summaries = {}
    for k in range(n):
        summaries[k] = svc.create(f"p{k}", spec(k))
        assert cal.waiting() <= cal.max_waiting
    waiting = [k for k, s in summaries.items() if s["loss_rates"] == "estimating"]
    refused = [k for k, s in summaries.items() if s["loss_rates"].startswith("failed: ")]
    assert waiting == list(range(cal.max_waiting)) and len(refused) == n - cal.max_waiting
    assert "already wait for their loss rates" in summaries[refused[0]]["loss_rates"]
    assert all(summaries[k]["fallback"] and summaries[k]["fallback_reason"] ==
               "loss rates not ready" for k in refused)
    for k in range(n):  # every plant answers, with its stand-in, and says so
        rep = svc.step(f"p{k}", {"slot": 0, "csi": csi()})
        assert rep["fallback"] is True and rep["policy"] != "sa_aoi+sa_lqr", rep
        assert _finite(rep)
    assert _counter(svc, "wncs_loss_rate_estimates_total", result="refused") == len(refused)
    # a replaced and a deleted plant give up their turn: two more scenarios may wait
    svc.create("p0", {"scenario": "L5-N5-M5", "policy": "round_robin+lqr"})
    svc.plants.delete("p1")
    assert cal.waiting() == cal.max_waiting - 2
    for k in refused[:2]:
        assert svc.create(f"p{k}", spec(k))["loss_rates"] == "estimating"
    assert svc.create(f"p{refused[2]}", spec(refused[2]))["loss_rates"].startswith("failed: ")
    gate.set()
    busy.result(timeout=10)
    ready = [*waiting[2:], *refused[:2]]
    for k in ready:  # a liveness bound: each is a small scenario
        assert svc.wait_ready(f"p{k}", timeout=120), k
        rep = svc.step(f"p{k}", {"slot": 1, "csi": csi()})
        assert rep["policy"] == "sa_aoi+sa_lqr" and rep["fallback"] is False, rep
    assert cal.waiting() == 0
    # one estimation process however many scenarios (multiprocessing may add its
    # resource tracker); none of the refused ones started anything
    assert len(_child_pids() - before) <= 2, _child_pids() - before
    k = refused[3]  # refused earlier; created again now that the queue is free
    assert svc.create(f"p{k}", spec(k))["loss_rates"] == "estimating"
    assert svc.wait_ready(f"p{k}", timeout=120)
    assert svc.plants.get(f"p{k}").summary()["loss_rates"] == "estimated"
