"""The slot path's cost against the unit, one run; writes docs/results/step-latency.md and .json.

    python -m benchmarks.step_latency [--quick] [--server uvicorn|granian]
        [--out docs/results/step-latency.md]

The unit: one onnxruntime run (B = 1, one intra-op thread) of a fixed 95→300→200→100→55
MLP (``benchmarks.actor_cost.unit_mlp``), timed in this process in blocks between the
other measurements; every figure is shown beside it as × unit.

(a) In process: ``InprocService.step`` (the request dict in, the reply dict out) of one
    plant driven by the simulator's radio (``sim.env.PlantRadio``: the plant, its channels
    and packets; not timed), with the shipped actors: gca at L5-N5-M5 and L20-N20-M20,
    sa_aoi+sa_lqr and round_robin+lqr at L5-N5-M5; p50, p99 and the first step. Then 16 gca
    plants stepped together in groups of B = 1, 4 and 16 (``step_batch``, as the fronts
    step the requests of one event-loop iteration): the CPU per plant-step of each B. Then
    the same gca step and the unit paced at the 10 ms slot (a step, idle, a unit call half a
    slot later, idle): what the idle time between slots does to each.
(b) Service CPU per plant-slot at L5-N5-M5, gca: a service process (``python -m service
    --zenoh``; ``sim.service_proc``) stepped in lock-step rounds of 16 plants a form (every
    plant's slot sent, every reply awaited) over HTTP (16 keep-alive connections), zenoh
    aggregated frames (``--frames aggregated``, JSON and binary) and zenoh per-device
    messages, the forms taking turns window by window. The service's CPU is the sum of its
    threads' run time (/proc/PID/task/*/schedstat) over a window's plant-slots; p50 and
    p99 over the windows. Then 16 free-running HTTP connections (each sends its next slot
    when its reply is in), the service's CPU over the steps it answered.
(c) What one plant sees paced at its slot (one request, then idle until the next 10 ms
    slot, as a device network sends): the POST /step round trip against the floor, a
    plain ASGI app (``benchmarks.floor_app``) on the same server stack (same server,
    settings and event loop), driven by the same client in the same run, half a slot apart;
    then both back to back. The client: one blocking keep-alive socket, TCP_NODELAY.

The capacity goals (plants at 10 ms) are ``python -m sim load``'s.
"""

from __future__ import annotations

import argparse
import asyncio
import gc
import json
import os
import platform
import resource
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.actor_cost import session as ort_session
from benchmarks.actor_cost import unit_mlp
from benchmarks.floor_app import FloorProcess
from benchmarks.zenoh_frames import Loop
from service.inproc import InprocService
from sim.paths import scenario_path
from sim.service_proc import ServiceProcess, free_port
from sim.transports import ZenohAuth, ZenohTransport, add_zenoh_options
from wncs.scenario import load

ROOT = Path(__file__).resolve().parents[1]
SLOT_S = 0.010
ns = time.perf_counter_ns

# (what, scenario, policy, goal of p50 in units or None)
INPROC = (("gca", "L5-N5-M5", "gca", 4.0),
          ("gca", "L20-N20-M20", "gca", 12.0),
          ("sa_aoi+sa_lqr", "L5-N5-M5", "sa_aoi+sa_lqr", 2.0),
          ("round_robin+lqr", "L5-N5-M5", "round_robin+lqr", None))
GOAL_ZENOH_US, GOAL_HTTP_US = 100.0, 150.0
GOAL_PACED_P50, GOAL_PACED_P99 = 2.0, 4.0


def stats(a) -> dict:
    a = np.asarray(a, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "n": int(a.size)}


def sleep_until(t: float) -> None:
    left = t - time.perf_counter()
    if left > 0:
        time.sleep(left)


# --------------------------------------------------------------------------- the unit
class Unit:
    """The unit MLP, timed in blocks; its p50 is over every block of the run."""

    def __init__(self):
        self.sess = ort_session(unit_mlp())
        rng = np.random.default_rng(0)
        self.feeds = [{"x": rng.standard_normal((1, 95)).astype(np.float32)}
                      for _ in range(16)]
        self.blocks: list[tuple[str, np.ndarray]] = []

    def once(self, i: int = 0) -> float:
        """One run, µs."""
        f = self.feeds[i % len(self.feeds)]
        t0 = ns()
        self.sess.run(None, f)
        return (ns() - t0) / 1e3

    def block(self, label: str, runs: int) -> float:
        for i in range(50):
            self.once(i)
        t = np.array([self.once(i) for i in range(runs)])
        self.blocks.append((label, t))
        return float(np.median(t))

    def summary(self) -> dict:
        allt = np.concatenate([t for _, t in self.blocks])
        meds = [float(np.median(t)) for _, t in self.blocks]
        return {**stats(allt), "block_p50_min": min(meds), "block_p50_max": max(meds),
                "blocks": {k: float(np.median(t)) for k, t in self.blocks}}


# --------------------------------------------------------------------------- plants
Radios = Loop  # n simulated plants with their channels (benchmarks/zenoh_frames.py)


# --------------------------------------------------------------------------- (a) in-process
def switches() -> int:
    """Involuntary context switches of this thread so far (the scheduler took the CPU)."""
    return resource.getrusage(resource.RUSAGE_THREAD).ru_nivcsw


def quiet(us: list[float], taken: list[bool]) -> dict:
    """p50 / p99 of the samples during which the scheduler did not take the CPU away, and
    the share it did."""
    q = [x for x, t in zip(us, taken, strict=True) if not t]
    return {"quiet_p50": float(np.percentile(q, 50)) if q else float("nan"),
            "quiet_p99": float(np.percentile(q, 99)) if q else float("nan"),
            "preempted": sum(taken) / max(len(taken), 1)}


def in_process(unit: Unit, name: str, policy: str, n: int, unit_runs: int,
               warm: int = 100) -> dict:
    """The plant's steps between two blocks of the unit (warm, back to back: the unit of
    this config); each step followed by one unit run too, timed apart (the unit right after
    a step, its caches taken by the step)."""
    sc = load(scenario_path(name))
    svc = InprocService()
    summary = svc.create("p", {"scenario": name, "policy": policy, "seed": 0})
    if not svc.wait_ready("p", 120):
        raise RuntimeError(f"{policy} at {name} was not ready")
    radios = Radios(sc, 1)
    before = unit.block(f"before {policy} {name}", unit_runs)
    gc.collect()
    gc.freeze()  # as the service does after start-up (service/app.py)
    lat, taken, unit_us, unit_taken, fallback, stages = [], [], [], [], 0, []
    for i in range(warm + n):
        body = radios.bodies()[0]
        v0 = switches()
        t0 = ns()
        rep = svc.step("p", body)
        t1 = ns()
        v1 = switches()
        u = unit.once(i)
        lat.append((t1 - t0) / 1e3)
        taken.append(v1 != v0)
        unit_us.append(u)
        unit_taken.append(switches() != v1)
        fallback += bool(rep["fallback"])
        if i >= warm:
            stages.append(rep["timing_us"])
        radios.close([rep])
    gc.unfreeze()
    after = unit.block(f"after {policy} {name}", unit_runs)
    warm_unit = float(np.median(np.concatenate([t for _, t in unit.blocks[-2:]])))
    if fallback:
        raise RuntimeError(f"{policy} at {name}: {fallback} steps answered by the fallback")
    return {"what": f"{policy}", "scenario": name, "answering": summary["answering"],
            "first_us": lat[0], **stats(lat[warm:]), **quiet(lat[warm:], taken[warm:]),
            "unit": {"p50": warm_unit, "before": before, "after": after},
            "unit_after_step": {**stats(unit_us[warm:]),
                                **quiet(unit_us[warm:], unit_taken[warm:])},
            "stages_us": stage_p50(stages), "svc": svc, "radios": radios}


BATCHES = (1, 4, 16)


def in_process_batch(unit: Unit, name: str = "L5-N5-M5", plants: int = 16,
                     rounds: int = 150) -> dict:
    """``plants`` gca plants stepped together in groups of B (service.controller.step_batch,
    what the fronts do with the requests of one event-loop iteration), the sizes taking
    turns round by round on the same plants: this thread's CPU per plant-step for each B
    (bodies parsed, replies written and decoded outside the timed part)."""
    from service.controller import step_batch
    from service.schemas import step_of

    svc = InprocService()
    ids = [f"b{i}" for i in range(plants)]
    for pid in ids:
        svc.create(pid, {"scenario": name, "policy": "gca", "seed": 0})
    ctls = [svc.plants.get(pid) for pid in ids]
    radios = Radios(load(scenario_path(name)), plants, seed=3)
    dec = json.JSONDecoder()
    cpu: dict[int, list[float]] = {B: [] for B in BATCHES}
    before = unit.block(f"before batches {name}", 300)
    gc.collect()
    gc.freeze()
    for r in range(rounds + 10):
        B = BATCHES[r % len(BATCHES)]
        reqs = [step_of(b) for b in radios.bodies()]
        replies, ns_ = [], 0
        for k in range(0, plants, B):
            items = [(c, q, None, None) for c, q in zip(ctls[k:k + B], reqs[k:k + B],
                                                         strict=True)]
            t0 = time.thread_time_ns()
            out = step_batch(items)
            ns_ += time.thread_time_ns() - t0
            replies += [dec.decode(o[0].decode()) for o in out]
        radios.close(replies)
        if r >= 10:
            cpu[B].append(ns_ / plants / 1e3)
    gc.unfreeze()
    after = unit.block(f"after batches {name}", 300)
    per = {B: float(np.median(v)) for B, v in cpu.items()}
    return {"scenario": name, "plants": plants, "rounds": rounds, "cpu_us": per,
            "unit": {"p50": float(np.median(np.concatenate([t for _, t in unit.blocks[-2:]]))),
                     "before": before, "after": after}}


def stage_p50(timings: list[dict]) -> dict:
    """Median of each stage of the replies' ``timing_us``."""
    return {k: float(np.median([t[k] for t in timings])) for k in timings[0]} if timings else {}


def in_process_paced(unit: Unit, r: dict, slots: int) -> dict:
    """The plant of ``r`` stepped once a slot, the unit run half a slot later."""
    svc, radios = r["svc"], r["radios"]
    step_us, unit_us, stages = [], [], []
    gc.collect()
    gc.freeze()
    t = time.perf_counter() + SLOT_S
    for i in range(slots):
        body = radios.bodies()[0]
        sleep_until(t)
        t0 = ns()
        rep = svc.step("p", body)
        step_us.append((ns() - t0) / 1e3)
        stages.append(rep["timing_us"])
        radios.close([rep])
        sleep_until(t + SLOT_S / 2)
        unit_us.append(unit.once(i))
        t += SLOT_S
    gc.unfreeze()
    return {"step": stats(step_us), "unit": stats(unit_us), "stages_us": stage_p50(stages)}


# --------------------------------------------------------------------------- the client
class LeanHTTP:
    """One keep-alive HTTP/1.1 connection; just enough of the protocol for /step."""

    def __init__(self, port: int):
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.f = self.sock.makefile("rb")

    def send(self, method: bytes, path: bytes, body: bytes = b"") -> None:
        self.sock.sendall(b"%s %s HTTP/1.1\r\nHost: b\r\nContent-Type: application/json\r\n"
                          b"Content-Length: %d\r\n\r\n%s" % (method, path, len(body), body))

    def read(self) -> tuple[int, bytes]:
        line = self.f.readline()
        if not line:
            raise ConnectionError("the server closed the connection")
        status = int(line.split()[1])
        length = 0
        while True:
            line = self.f.readline()
            if line in (b"\r\n", b""):
                break
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        return status, self.f.read(length)

    def request(self, method: bytes, path: bytes, body: bytes = b"") -> tuple[int, bytes]:
        self.send(method, path, body)
        return self.read()

    def ok(self, method: bytes, path: bytes, body: bytes = b"") -> bytes:
        st, reply = self.request(method, path, body)
        if st != 200:
            raise RuntimeError(f"{method.decode()} {path.decode()}: {st} {reply[:300]!r}")
        return reply

    def close(self) -> None:
        self.f.close()
        self.sock.close()


def put_plants(port: int, ids, scenario: str, policy: str = "gca") -> None:
    c = LeanHTTP(port)
    spec = json.dumps({"scenario": scenario, "policy": policy, "seed": 0}).encode()
    for pid in ids:
        c.ok(b"PUT", b"/v1/plants/" + pid.encode(), spec)
    c.close()


def process_ns(pid: int) -> int:
    """Run time (ns) of a process's threads so far."""
    total = 0
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{t}/schedstat") as f:
                total += int(f.read().split()[0])
        except (OSError, ValueError, IndexError):  # a thread that just ended
            continue
    return total


def batches(port: int) -> tuple[float, float]:
    """(requests stepped, batches) of the service so far, from its /metrics."""
    c = LeanHTTP(port)
    text = c.ok(b"GET", b"/metrics").decode()
    c.close()
    total = count = 0.0
    for line in text.splitlines():
        if line.startswith("wncs_step_batch_size_sum"):
            total = float(line.split()[-1])
        elif line.startswith("wncs_step_batch_size_count"):
            count = float(line.split()[-1])
    return total, count


# --------------------------------------------------------------------------- (b) CPU
class HttpForm:
    """Lock-step rounds over HTTP: one keep-alive connection a plant."""

    def __init__(self, port: int, ids: list[str]):
        self.port, self.conns = port, []
        self.paths = [b"/v1/plants/%s/step" % p.encode() for p in ids]

    def begin(self) -> None:
        """New connections (the server closes those idle past its keep-alive timeout)."""
        self.close()
        self.conns = [LeanHTTP(self.port) for _ in self.paths]
        time.sleep(0.05)  # accepted before the window's CPU is read

    def round(self, bodies: list[dict]) -> list[dict]:
        for c, path, b in zip(self.conns, self.paths, bodies, strict=True):
            c.send(b"POST", path, json.dumps(b).encode())
        out = []
        for c in self.conns:
            st, reply = c.read()
            if st != 200:
                raise RuntimeError(f"step: {st} {reply[:300]!r}")
            out.append(json.loads(reply))
        return out

    def close(self) -> None:
        for c in self.conns:
            c.close()


class ZenohForm:
    def __init__(self, endpoint: str, url: str, ids: list[str], sc, frames: str, encoding: str,
                 auth: ZenohAuth):
        self.tr = ZenohTransport(endpoint, create_url=url, frames=frames, encoding=encoding,
                                 auth=auth)
        self.ids, self.sc, self.missed = ids, sc, 0
        for pid in ids:
            self.tr.create(pid, {"scenario": sc.name, "policy": "gca", "seed": 0}, sc.M, sc.N,
                           settle_s=0.0)

    def round(self, bodies: list[dict]) -> list[dict]:
        for pid, b in zip(self.ids, bodies, strict=True):
            self.tr.send(pid, b)
        out = []
        for pid, b in zip(self.ids, bodies, strict=True):
            try:
                out.append(self.tr.receive(pid, b["slot"], 2.0))
            except Exception:  # a lost reply: nobody transmits in that slot
                self.missed += 1
                out.append({"slot": b["slot"], "sensor_channels": [None] * self.sc.M,
                            "actuator_channels": [None] * self.sc.N, "commands": []})
        return out

    def begin(self) -> None:
        pass

    def close(self) -> None:
        self.tr.close()


FORMS = ("HTTP", "zenoh aggregated JSON", "zenoh aggregated binary", "zenoh per-device")


def service_cpu(svc: ServiceProcess, endpoint: str, sc, plants: int, windows: int,
                rounds: int, auth: ZenohAuth) -> dict:
    forms = {}
    for k, label in enumerate(FORMS):
        ids = [f"f{k}x{i}" for i in range(plants)]
        if label == "HTTP":
            put_plants(svc.port, ids, sc.name)
            form = HttpForm(svc.port, ids)
        else:
            frames = "per-device" if "per-device" in label else "aggregated"
            form = ZenohForm(endpoint, svc.url, ids, sc, frames,
                             "binary" if "binary" in label else "json", auth)
        forms[label] = (form, Radios(sc, plants, seed=k))
    time.sleep(0.5)  # the zenoh declarations reach the service
    res = {label: {"cpu": [], "in_service": [], "batches": [0.0, 0.0]} for label in FORMS}
    pid = svc.proc.pid

    def window(label: str, record: bool) -> None:
        form, radios = forms[label]
        r = res[label]
        form.begin()
        b0 = batches(svc.port)
        c0 = process_ns(pid)
        for _ in range(rounds):
            replies = form.round(radios.bodies())
            if record:
                r["in_service"] += [x["timing_us"]["total"] for x in replies if "timing_us" in x]
            radios.close(replies)
        c1 = process_ns(pid)
        b1 = batches(svc.port)
        if record:
            r["cpu"].append((c1 - c0) / (rounds * plants) / 1e3)
            r["batches"][0] += b1[0] - b0[0]
            r["batches"][1] += b1[1] - b0[1]

    for label in FORMS:  # warm-up: the plants' first slots
        window(label, False)
    for w in range(windows):
        for label in FORMS[w % len(FORMS):] + FORMS[:w % len(FORMS)]:
            window(label, True)
    out = {}
    for label in FORMS:
        form, _ = forms[label]
        r = res[label]
        out[label] = {"cpu_us": stats(r["cpu"]), "in_service_us": stats(r["in_service"]),
                      "mean_batch": r["batches"][0] / max(r["batches"][1], 1.0),
                      "missed": getattr(form, "missed", 0)}
        form.close()
    return out


class LeanBodies:
    """A plant's /step bodies made with little client CPU: CSI from a pool drawn once, and
    80 % of the packets the last reply scheduled, measurements N(0, 1) (a plant at rest)."""

    def __init__(self, csis: list[bytes], seed: int):
        self.csis, self.rng = csis, np.random.default_rng(seed)
        self.s, self.meas, self.acks = 0, b"", b""

    def next(self) -> bytes:
        body = b'{"slot":%d,"csi":%s,"measurements":[%s],"acks":[%s]}' % (
            self.s, self.csis[self.s % len(self.csis)], self.meas, self.acks)
        self.s += 1
        return body

    def answered(self, reply: bytes) -> None:
        rep, rng = json.loads(reply), self.rng
        self.meas = ",".join(f'{{"sensor":{m},"value":{rng.normal():.6f}}}'
                             for m, c in enumerate(rep["sensor_channels"])
                             if c is not None and rng.random() < .8).encode()
        self.acks = ",".join(str(n) for n, c in enumerate(rep["actuator_channels"])
                             if c is not None and rng.random() < .8).encode()


def csi_pool(sc, n: int = 64, seed: int = 2) -> list[bytes]:
    rng = np.random.default_rng(seed)
    return [json.dumps((10.0 ** rng.uniform(-9, -1, size=(sc.D, sc.L))).tolist()).encode()
            for _ in range(n)]


async def _free_client(port: int, plant: str, csis: list[bytes], seconds: float, counts,
                       i: int) -> None:
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    head = b"POST /v1/plants/%s/step HTTP/1.1\r\nHost: b\r\nContent-Type: application/json\r\n" \
        % plant.encode()
    bodies = LeanBodies(csis, i)
    end = time.perf_counter() + seconds
    while time.perf_counter() < end:
        body = bodies.next()
        w.write(b"%sContent-Length: %d\r\n\r\n%s" % (head, len(body), body))
        hdr = await r.readuntil(b"\r\n\r\n")
        if not hdr.startswith(b"HTTP/1.1 200"):
            raise RuntimeError(hdr.decode())
        i0 = hdr.lower().index(b"content-length:") + 15
        bodies.answered(await r.readexactly(int(hdr[i0:hdr.index(b"\r\n", i0)])))
    counts[i] = bodies.s
    w.close()


def http_free(svc: ServiceProcess, sc, conns: int, seconds: float, prefix: str = "free") -> dict:
    """``conns`` connections, one plant each, each sending its next slot when its reply is
    in, for ``seconds``; the service's CPU over the steps it answered."""
    ids = [f"{prefix}{i}" for i in range(conns)]
    put_plants(svc.port, ids, sc.name)
    csis = csi_pool(sc)
    counts = [0] * conns

    async def main():
        await asyncio.gather(*(_free_client(svc.port, pid, csis, seconds, counts, i)
                               for i, pid in enumerate(ids)))

    b0 = batches(svc.port)
    c0, cpu0, t0 = process_ns(svc.proc.pid), time.process_time(), time.perf_counter()
    asyncio.run(main())
    wall = time.perf_counter() - t0
    c1, cpu1 = process_ns(svc.proc.pid), time.process_time()
    b1 = batches(svc.port)
    steps = sum(counts)
    return {"conns": conns, "steps": steps, "wall_s": wall, "steps_per_s": steps / wall,
            "server_us_per_step": (c1 - c0) / steps / 1e3,
            "server_cpu_share": (c1 - c0) / 1e9 / wall,
            "client_us_per_step": (cpu1 - cpu0) / steps * 1e6,
            "mean_batch": (b1[0] - b0[0]) / max(b1[1] - b0[1], 1.0)}


# --------------------------------------------------------------------------- (c) paced
def paced(svc_port: int, floor_port: int, sc, slots: int, back_to_back: int,
          plant: str = "paced") -> dict:
    """One plant paced at its slot on the service, the floor half a slot later, one client;
    then both back to back, alternately."""
    put_plants(svc_port, [plant], sc.name)
    step_c, floor_c = LeanHTTP(svc_port), LeanHTTP(floor_port)
    path = b"/v1/plants/%s/step" % plant.encode()
    radios = Radios(sc, 1, seed=7)
    out = {k: [] for k in ("step", "floor", "in_service", "b2b_step", "b2b_floor",
                           "b2b_in_service")}
    stages = {"": [], "b2b_": []}
    first = None
    t = time.perf_counter() + SLOT_S
    for i in range(1 + slots + back_to_back):
        body = json.dumps(radios.bodies()[0]).encode()  # made in the idle time
        pacing = i <= slots
        if pacing:
            sleep_until(t)
        t0 = ns()
        step_c.send(b"POST", path, body)
        st, reply = step_c.read()
        t1 = ns()
        if st != 200:
            raise RuntimeError(f"step: {st} {reply[:300]!r}")
        rep = json.loads(reply)
        radios.close([rep])
        if pacing:
            sleep_until(t + SLOT_S / 2)
        t2 = ns()
        floor_c.send(b"POST", b"/step", body)
        floor_c.read()
        t3 = ns()
        if first is None:
            first = (t1 - t0) / 1e3
        else:
            pre = "" if pacing else "b2b_"
            out[pre + "step"].append((t1 - t0) / 1e3)
            out[pre + "floor"].append((t3 - t2) / 1e3)
            out[pre + "in_service"].append(rep["timing_us"]["total"])
            stages[pre].append(rep["timing_us"])
        t += SLOT_S
    step_c.close()
    floor_c.close()
    res = {k: stats(v) for k, v in out.items()}
    res["first_us"] = first
    res["stages_us"], res["b2b_stages_us"] = stage_p50(stages[""]), stage_p50(stages["b2b_"])
    return res


# --------------------------------------------------------------------------- report
def verdict(value: float, goal: float) -> str:
    return f"{'met' if value <= goal else 'missed'} (≤ {goal:g})"


def report(res: dict) -> str:
    u = res["unit"]["p50"]
    U = res["unit"]
    lines = [
        "# Step latency against the unit",
        "",
        f"Command: `{res['command']}`",
        "",
        f"{res['when']}, {res['machine']}, commit {res['commit']}; load average before the "
        f"run {res['load']}. HTTP server: {res['server']}. One run: every figure below is "
        "from it, and × unit is against the unit measured in it.",
        "",
        f"**The unit** (one onnxruntime run, B = 1, one intra-op thread, of a fixed "
        f"95→300→200→100→55 MLP): p50 {u:.1f} µs, p99 {U['p99']:.1f} µs over "
        f"{U['n']} runs, back to back in {len(U['blocks'])} blocks between the other "
        f"measurements (block medians {U['block_p50_min']:.1f}–{U['block_p50_max']:.1f} µs). "
        "Each in-process config is against the two blocks just before and after it, the "
        "other figures against this p50.",
        "",
        "## Goals",
        "",
        "| goal | measured | × unit | verdict | what bounds it (missed) |",
        "|---|---:|---:|---|---|",
    ]
    for g in res["goals"]:
        xu = "" if g.get("units") is None else f"{g['units']:.1f}"
        bound = g.get("bound", "") if g["verdict"].startswith("missed") else ""
        lines.append(f"| {g['goal']} | {g['measured']} | {xu} | {g['verdict']} | {bound} |")
    lines += ["", "Capacity at 10 ms (plants over HTTP and zenoh) is measured by "
              "`python -m sim load` (docs/results/load-*.md), not here.", "",
              "## (a) In-process step, `InprocService.step` (µs)", "",
              "The request dict in, the reply dict out; one plant driven by the simulator's "
              "radio (not timed), shipped actors. First: the plant's first step in this "
              "process (its actor's first run included); p50 and p99 over the steps after "
              "100 of warm-up. Unit p50: the blocks just before and after the config; unit "
              "after a step: one unit run right after each step, timed apart (its caches "
              "taken by the step). Unpreempted: the "
              "steps during which the scheduler did not take the CPU away (no involuntary "
              "context switch of this thread, `getrusage`); preempted: the share it did.", "",
              "| policy | scenario | answering | p50 | unit p50 | × unit | unit after a step "
              "p50 | p99 | p99 / p50 | unpreempted p50 / p99 | preempted | first | first / p50 "
              "| stages p50: estimator / policy / matching / total | n |",
              "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---|---:|"]
    for r in res["inproc"]:
        ru = r["unit"]["p50"]
        lines.append(f"| {r['what']} | {r['scenario']} | {r['answering']} | {r['p50']:.0f} | "
                     f"{ru:.1f} | {r['p50'] / ru:.1f} | {r['unit_after_step']['p50']:.1f} | "
                     f"{r['p99']:.0f} | "
                     f"{r['p99'] / r['p50']:.2f} | {r['quiet_p50']:.0f} / "
                     f"{r['quiet_p99']:.0f} | {r['preempted']:.1%} | "
                     f"{r['first_us']:.0f} | {r['first_us'] / r['p50']:.1f} | "
                     f"{_stages(r['stages_us'])} | {r['n']} |")
    lines += ["", "Stages: the reply's own `timing_us` (µs, as the controller timed them)."]
    bt = res["inproc_batch"]
    one = bt["cpu_us"][1]
    lines += ["", f"Stepped together ({bt['plants']} gca plants at {bt['scenario']}, "
              "`service.controller.step_batch` on groups of B, the sizes taking turns on "
              f"the same plants, {bt['rounds']} rounds; this thread's CPU per plant-step, "
              "the bodies parsed and the replies decoded outside it; unit p50 beside it "
              f"{bt['unit']['p50']:.1f} µs):", "",
              "| B | CPU per plant-step (µs) | × unit | one by one / B |", "|---:|---:|---:|---:|",
              *[f"| {B} | {v:.0f} | {v / bt['unit']['p50']:.1f} | {one / v:.2f} |"
                for B, v in bt["cpu_us"].items()]]
    p = res["inproc_paced"]
    g0 = res["inproc"][0]
    lines += ["", "Paced at 10 ms (gca, L5-N5-M5: one step a slot, the unit half a slot "
              "later, idle between), against the back-to-back figures above:", "",
              "| | paced p50 | paced p99 | back to back p50 | paced / back to back |",
              "|---|---:|---:|---:|---:|",
              f"| step | {p['step']['p50']:.0f} | {p['step']['p99']:.0f} | {g0['p50']:.0f} | "
              f"{p['step']['p50'] / g0['p50']:.2f} |",
              f"| unit | {p['unit']['p50']:.1f} | {p['unit']['p99']:.1f} | "
              f"{g0['unit']['p50']:.1f} | {p['unit']['p50'] / g0['unit']['p50']:.2f} |", "",
              f"Stages p50 paced: {_stages(p['stages_us'])}; back to back: "
              f"{_stages(g0['stages_us'])} (estimator / policy / matching / total, µs)."]
    c = res["cpu"]
    a = res["args"]
    lines += ["", "## (b) Service CPU per plant-slot (µs, L5-N5-M5, gca)", "",
              f"Lock-step rounds of {a['plants']} plants a form, {a['windows']} windows of "
              f"{a['rounds']} rounds a form, the forms taking turns; the service's CPU (all "
              "its threads, the front not in use included: one process serves HTTP and "
              "zenoh) over a window's plant-slots. Mean batch: plants stepped by one "
              "actor run (`wncs_step_batch_size`). In service: the replies' "
              "`timing_us.total`.", "",
              "| form | CPU p50 | × unit | CPU p99 | mean batch | in service p50 | p99 | "
              "missed |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
    for label in FORMS:
        r = c[label]
        lines.append(f"| {label} | {r['cpu_us']['p50']:.0f} | {r['cpu_us']['p50'] / u:.1f} | "
                     f"{r['cpu_us']['p99']:.0f} | {r['mean_batch']:.1f} | "
                     f"{r['in_service_us']['p50']:.0f} | {r['in_service_us']['p99']:.0f} | "
                     f"{r['missed']} |")
    f = res["http_free"]
    lines += ["", f"{f['conns']} free-running HTTP connections (each sends its next slot when "
              f"its reply is in; 80 % of the scheduled packets arrive): {f['steps_per_s']:.0f} "
              f"steps/s over {f['wall_s']:.1f} s, service CPU {f['server_us_per_step']:.0f} µs "
              f"a step ({f['server_us_per_step'] / u:.1f} × unit; share of a core "
              f"{f['server_cpu_share']:.2f}), mean batch {f['mean_batch']:.1f}; the client "
              f"{f['client_us_per_step']:.0f} µs a step on the same cores."]
    q = res["paced"]
    lines += ["", "## (c) One plant paced at its 10 ms slot: POST /step against the floor (µs)",
              "", "The floor: a plain ASGI app on the same server stack "
              f"({res['server']}, same settings), answering {a['floor_bytes']} bytes to any "
              "request; the same client (one blocking keep-alive socket, TCP_NODELAY) sends "
              "the plant's slot to the service and the same body to the floor half a slot "
              "later; then both back to back, alternately. In service: the reply's "
              "`timing_us.total` (request received to reply written).", "",
              "| | step p50 | step p99 | floor p50 | floor p99 | p50 / floor | p99 / floor | "
              "in service p50 | step − floor − in service, p50 | n |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for label, pre in (("paced", ""), ("back to back", "b2b_")):
        s, fl, ins = q[pre + "step"], q[pre + "floor"], q[pre + "in_service"]
        lines.append(f"| {label} | {s['p50']:.0f} | {s['p99']:.0f} | {fl['p50']:.0f} | "
                     f"{fl['p99']:.0f} | {s['p50'] / fl['p50']:.2f} | {s['p99'] / fl['p99']:.2f} | "
                     f"{ins['p50']:.0f} | {s['p50'] - fl['p50'] - ins['p50']:.0f} | {s['n']} |")
    lines += ["", f"Stages in the service p50, paced: {_stages(q['stages_us'])}; back to back: "
              f"{_stages(q['b2b_stages_us'])} (estimator / policy / matching / total, µs). "
              f"The plant's first step over HTTP: {q['first_us']:.0f} µs."]
    lines += ["", "## What bounds the figures (from the measurements above)", "",
              *[f"- {x}" for x in reading(res)]]
    if res.get("notes"):
        lines += ["", "## Notes", "", *[f"- {x}" for x in res["notes"]]]
    lines.append("")
    return "\n".join(lines)


def reading(res: dict) -> list[str]:
    """What the run's own figures say about where the time goes (computed, not written)."""
    g0, p, q = res["inproc"][0], res["inproc_paced"], res["paced"]
    st_p, st_b = p["stages_us"], g0["stages_us"]
    gap = q["step"]["p50"] - q["floor"]["p50"]
    out = [
        f"Idle slots: paced at 10 ms, the unit itself (no I/O, nothing allocated) runs "
        f"{p['unit']['p50'] / g0['unit']['p50']:.1f}× its back-to-back time "
        f"({p['unit']['p50']:.0f} against {g0['unit']['p50']:.0f} µs), and the in-process gca "
        f"step {p['step']['p50'] / g0['p50']:.1f}× ({p['step']['p50']:.0f} against "
        f"{g0['p50']:.0f} µs), every stage with it (estimator {st_b.get('estimator', 0):.0f} → "
        f"{st_p.get('estimator', 0):.0f}, policy {st_b.get('policy', 0):.0f} → "
        f"{st_p.get('policy', 0):.0f}, matching {st_b.get('matching', 0):.0f} → "
        f"{st_p.get('matching', 0):.0f} µs). The same idle slows the fixed code of the unit: "
        "the slowdown is the machine's state after 10 ms idle (caches, core), which the step "
        "meets too. A unit run right after a step (its caches taken by the step) costs "
        + ", ".join(f"{r['unit_after_step']['p50'] / r['unit']['p50']:.1f}× (beside "
                    f"{r['what']} at {r['scenario']})" for r in res["inproc"][:3])
        + " the warm unit.",
        f"Paced over HTTP, the /step round trip is {gap:.0f} µs over the floor's at p50; "
        f"{q['in_service']['p50']:.0f} µs of the round trip is inside the service (request "
        f"received to reply written; {q['b2b_in_service']['p50']:.0f} µs back to back), "
        f"{q['step']['p50'] - q['floor']['p50'] - q['in_service']['p50']:.0f} µs neither "
        "(outside the service's own timer and beyond what the floor's round trip takes).",
        "Preemption: the share of in-process steps during which the scheduler took the CPU "
        "away was " + ", ".join(f"{r['preempted']:.0%} ({r['what']} at {r['scenario']})"
                                for r in res["inproc"][:3])
        + f" (load average {res['load']} before the run); the p99 of the steps it did not "
        "is " + ", ".join(f"{r['quiet_p99'] / r['quiet_p50']:.2f}×" for r in res["inproc"][:3])
        + " their p50.",
    ]
    return out


def _stages(st: dict) -> str:
    return " / ".join(f"{st.get(k, float('nan')):.0f}"
                      for k in ("estimator", "policy", "matching", "total"))


def _inproc_bound(r: dict) -> str:
    """Where one in-process config's p50 goes, by the stages its replies timed."""
    st, ru = r["stages_us"], r["unit"]["p50"]
    e, p, m, t = (st.get(k, float("nan")) for k in ("estimator", "policy", "matching", "total"))
    who = "the actor" if r["what"] == "gca" else "the controller"
    return (f"policy stage ({who}) {p:.0f} µs = {p / ru:.1f}× unit alone; estimator {e:.0f}, "
            f"matching {m:.0f}; the checks and the step's bookkeeping {t - e - p - m:.0f}; "
            f"after the step's timer (the reply written, the slot committed) and the dicts in "
            f"and out {r['p50'] - t:.0f} µs")


def goals(res: dict) -> list[dict]:
    u = res["unit"]["p50"]
    out = []
    for (what, name, _, goal), r in zip(INPROC, res["inproc"], strict=True):
        if goal is not None:
            x = r["p50"] / r["unit"]["p50"]
            out.append({"goal": f"in-process p50, {what} at {name}: ≤ {goal:g}× unit",
                        "measured": f"{r['p50']:.0f} µs (unit beside it "
                        f"{r['unit']['p50']:.1f}; unpreempted steps {r['quiet_p50']:.0f} µs, "
                        f"{r['quiet_p50'] / r['unit']['p50']:.1f}×)", "units": x,
                        "verdict": verdict(x, goal), "bound": _inproc_bound(r)})
    for r in res["inproc"][:3]:
        x = r["p99"] / r["p50"]
        out.append({"goal": f"in-process p99 ≤ 2× p50, {r['what']} at {r['scenario']}",
                    "measured": f"p99 {r['p99']:.0f} µs, {x:.2f}× p50 (unpreempted steps: "
                    f"{r['quiet_p99'] / r['quiet_p50']:.2f}×)", "units": None,
                    "verdict": verdict(x, 2.0),
                    "bound": f"the scheduler took the CPU away during {r['preempted']:.1%} of "
                    f"the steps (load average {res['load']} before the run); the steps it did "
                    f"not: p99 {r['quiet_p99'] / r['quiet_p50']:.2f}× p50"})
    for r in res["inproc"][:3]:
        out.append({"goal": f"first step as fast as the thousandth, {r['what']} at "
                    f"{r['scenario']} (read: ≤ the p99 of the unpreempted steps)",
                    "measured": f"{r['first_us']:.0f} µs, {r['first_us'] / r['p50']:.1f}× p50, "
                    f"against {r['quiet_p99']:.0f}", "units": None,
                    "verdict": "met" if r["first_us"] <= r["quiet_p99"] else "missed",
                    "bound": f"{r['first_us'] - r['p50']:.0f} µs over p50, in the plant's first "
                    "step after its creation (the warm-up before it stepped the default "
                    "scenario's gca and its fallback: the interpreter's code, the kernels' and "
                    "the actor's first calls)"})
    g0 = res["inproc"][0]
    bt = res.get("inproc_batch")
    front = (f"the controller's own CPU per plant-step {bt['cpu_us'][4]:.0f} µs at B = 4 and "
             f"{bt['cpu_us'][16]:.0f} at B = 16 ((a), stepped together), the rest the front, "
             "the server stack and the event loop" if bt else "")
    for label in ("zenoh aggregated JSON", "zenoh aggregated binary"):
        x = res["cpu"][label]["cpu_us"]["p50"]
        out.append({"goal": f"service CPU per plant-slot, {label} (lock-step, "
                    f"{res['args']['plants']} plants): ≤ {GOAL_ZENOH_US:g} µs",
                    "measured": f"{x:.0f} µs", "units": x / u,
                    "verdict": verdict(x, GOAL_ZENOH_US),
                    "bound": f"mean batch {res['cpu'][label]['mean_batch']:.1f}; {front}"})
    x = res["http_free"]["server_us_per_step"]
    out.append({"goal": f"service CPU per plant-slot, HTTP, {res['http_free']['conns']} "
                f"free-running connections: ≤ {GOAL_HTTP_US:g} µs",
                "measured": f"{x:.0f} µs", "units": x / u, "verdict": verdict(x, GOAL_HTTP_US),
                "bound": f"mean batch {res['http_free']['mean_batch']:.1f}; {front}"})
    x = res["cpu"]["HTTP"]["cpu_us"]["p50"]
    out.append({"goal": f"the same, HTTP lock-step ({res['args']['plants']} connections): "
                f"≤ {GOAL_HTTP_US:g} µs", "measured": f"{x:.0f} µs", "units": x / u,
                "verdict": verdict(x, GOAL_HTTP_US),
                "bound": f"mean batch {res['cpu']['HTTP']['mean_batch']:.1f}; {front}"})
    q = res["paced"]
    x = q["step"]["p50"] / q["floor"]["p50"]
    out.append({"goal": f"paced /step round trip p50 ≤ {GOAL_PACED_P50:g}× the floor's",
                "measured": f"{q['step']['p50']:.0f} µs against {q['floor']['p50']:.0f}: "
                f"{x:.2f}×", "units": q["step"]["p50"] / u,
                "verdict": verdict(x, GOAL_PACED_P50),
                "bound": f"in the service {q['in_service']['p50']:.0f} µs of it (stages "
                f"{_stages(q['stages_us'])}), outside it and the floor "
                f"{q['step']['p50'] - q['floor']['p50'] - q['in_service']['p50']:.0f} µs; "
                "paced, the in-process step runs "
                f"{res['inproc_paced']['step']['p50'] / g0['p50']:.1f}× its back-to-back time"})
    x = q["step"]["p99"] / q["floor"]["p99"]
    out.append({"goal": f"paced /step round trip p99 ≤ {GOAL_PACED_P99:g}× the floor's",
                "measured": f"{q['step']['p99']:.0f} µs against {q['floor']['p99']:.0f}: "
                f"{x:.2f}×", "units": q["step"]["p99"] / u,
                "verdict": verdict(x, GOAL_PACED_P99)})
    return out


def commit() -> str:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "describe", "--always", "--dirty"],
                             capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a short run (a smoke test)")
    p.add_argument("--server", choices=["uvicorn", "granian"],
                   help="HTTP server of the service and the floor (default: the service's)")
    p.add_argument("--plants", type=int, default=16, help="(b) plants a form")
    p.add_argument("--floor-bytes", type=int, default=400, help="(c) the floor's reply size")
    p.add_argument("--out", type=Path, default=None,
                   help="write the report here (.md) and the figures beside it (.json)")
    p.add_argument("--note", action="append", default=[], help="a line for the Notes")
    add_zenoh_options(p, service=True)  # (b) over a service secured with these files
    a = p.parse_args(argv)
    auth = ZenohAuth.from_args(a)
    q = a.quick
    a.windows, a.rounds = (4, 10) if q else (20, 20)
    n, paced_slots, b2b = (300, 200, 200) if q else (3000, 2000, 1000)
    cmd = "python -m benchmarks.step_latency" + (" --quick" if q else "") + (
        f" --server {a.server}" if a.server else "") + (f" --out {a.out}" if a.out else "")
    from service.config import Settings

    server = a.server or Settings().server
    res = {"command": cmd, "args": {k: str(v) if isinstance(v, Path) else v
                                    for k, v in vars(a).items()},
           "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
           f"{platform.python_version()}", "commit": commit(),
           "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
           "server": {"uvicorn": "uvicorn (httptools, uvloop)",
                      "granian": "granian (embedded, uvloop)"}[server],
           "notes": a.note}
    unit = Unit()
    unit_runs = 300 if q else 2000
    unit.block("start", unit_runs)
    res["inproc"] = []
    for _, name, policy, _ in INPROC:
        r = in_process(unit, name, policy, n, unit_runs)
        res["inproc"].append(r)
        print({k: v for k, v in r.items() if k not in ("svc", "radios")}, flush=True)
    res["inproc_batch"] = in_process_batch(unit, rounds=30 if q else 150)
    print(res["inproc_batch"], flush=True)
    res["inproc_paced"] = in_process_paced(unit, res["inproc"][0], paced_slots // 4)
    print(res["inproc_paced"], flush=True)
    for r in res["inproc"]:
        del r["svc"], r["radios"]
    gc.collect()
    sc = load(scenario_path("L5-N5-M5"))
    env = {"WNCS_LOG_LEVEL": "warning"}
    server_args = ["--server", server]
    endpoint = f"{auth.scheme}/127.0.0.1:{free_port()}"
    with ServiceProcess(free_port(), ["--zenoh", "--listen", endpoint, *auth.service_args(),
                                      *server_args], env=env) as svc, \
            FloorProcess(free_port(), [*server_args, "--reply-bytes", str(a.floor_bytes)],
                         env=env) as floor:
        res["paced"] = paced(svc.port, floor.port, sc, paced_slots, b2b)
        print(res["paced"], flush=True)
        unit.block("after (c)", unit_runs)
        res["cpu"] = service_cpu(svc, endpoint, sc, a.plants, a.windows, a.rounds, auth)
        print(json.dumps(res["cpu"]), flush=True)
        res["http_free"] = http_free(svc, sc, 16, 3.0 if q else 8.0)
        print(res["http_free"], flush=True)
    unit.block("end", unit_runs)
    res["unit"] = unit.summary()
    res["goals"] = goals(res)
    text = report(res)
    print(text)
    if a.out:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text(text)
        a.out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {a.out} and {a.out.with_suffix('.json')}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
