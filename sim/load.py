"""Load test: ramp the number of plants against one service until deadlines go.

Each plant has its own id, devices and radio. Plants are spread over worker
processes; each worker drives its plants with asyncio over raw keep-alive
HTTP/1.1 connections (one per plant), or over zenoh with one publisher per
device (a plant is created over HTTP first), paced at the slot period; the
plants' slot phases are spread evenly over the period, as independent plants'
clocks are (over zenoh, one phase per worker). A step
counts as a deadline miss when its reply comes later than the slot budget or
says ``deadline_met: false``. The capacity is the largest plant
count whose misses stay at or below 0.1 % and whose p99 latency stays within
the slot. Loopback only; every stage is bounded in slots and time.
"""

from __future__ import annotations

import asyncio
import json
import multiprocessing as mp
import os
import resource
import time

import numpy as np

MISS_LIMIT = 0.001


def _cpu_s(pid: int | None = None) -> float:
    """User + system CPU seconds of a process (this one when pid is None)."""
    if pid is None:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return float("nan")


async def _http_plant(host, port, pid, sc, seed, episode, slots, slot_s, t0, out, token,
                      phase=0.0):
    from .env import EVAL, PlantRadio
    from .harness import parse_reply, play_slot

    radio = PlantRadio(sc, 1)
    radio.reset(seed, [episode], EVAL)
    reader, writer = await asyncio.open_connection(host, port)
    auth = f"Authorization: Bearer {token}\r\n" if token else ""

    async def call(method, path, body):
        data = json.dumps(body).encode()
        writer.write(f"{method} {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: "
                     f"application/json\r\n{auth}Content-Length: {len(data)}\r\n\r\n".encode()
                     + data)
        status = int((await reader.readline()).split()[1])
        length = 0
        while True:
            line = await reader.readline()
            if line in (b"\r\n", b""):
                break
            k, _, v = line.decode().partition(":")
            if k.lower() == "content-length":
                length = int(v)
        payload = await reader.readexactly(length)
        if status >= 400:
            raise RuntimeError(f"HTTP {status}: {payload[:200]!r}")
        return json.loads(payload)

    await call("PUT", f"/v1/plants/{pid}", {"scenario": sc.name, "policy": out["policy"],
                                            "seed": seed, "slot_ms": slot_s * 1e3})
    meas, acks = [], []
    lat = []
    misses = errors = 0
    t0 += phase * slot_s  # plants' slots are not aligned with each other
    for s in range(slots):
        wait = t0 + s * slot_s - time.perf_counter()
        if wait > 0:
            await asyncio.sleep(wait)
        body = {"slot": s, "csi": radio.csi[0].tolist(), "measurements": meas, "acks": acks}
        ts = time.perf_counter()
        D = np.zeros((1, sc.D, sc.L), dtype=bool)
        u = np.zeros((1, sc.N))
        try:
            rep = await call("POST", f"/v1/plants/{pid}/step", body)
        except Exception:  # the connection is unusable: a missed slot, then a new one
            errors += 1
            writer.close()
            reader, writer = await asyncio.open_connection(host, port)
            rep = None
        try:
            if rep is None:
                raise ValueError("no reply")
            dt = time.perf_counter() - ts
            D[0], u[0], _ = parse_reply(rep, s, sc)
        except ValueError:  # no reply, or one that does not fit the plant
            D[0], u[0] = False, 0.0
        else:
            lat.append(dt * 1e3)
            if dt > slot_s or not rep.get("deadline_met", True):
                misses += 1
        u_rx, (meas,), (acks,) = play_slot(radio, D, u)
        radio.advance(u_rx)
    writer.close()
    return lat, misses, errors


def _zenoh_worker(connect, url, plant_ids, sc, policy, seed, slots, slot_ms, t0):
    """Plants of one worker over zenoh: every device on its own key, paced at the slot."""
    from .env import EVAL, PlantRadio
    from .harness import parse_reply, play_slot
    from .transports import ZenohTransport

    tr = ZenohTransport(connect, create_url=url)
    n = len(plant_ids)
    radio = PlantRadio(sc, n)
    radio.reset(seed, [ep for ep, _ in plant_ids], EVAL)
    for _, pid in plant_ids:
        tr.create(pid, {"scenario": sc.name, "policy": policy, "seed": seed,
                        "slot_ms": slot_ms}, sc.M, sc.N)
    slot_s = slot_ms / 1e3
    t0 = max(t0, time.perf_counter() + 0.1)
    meas = [[] for _ in range(n)]
    acks = [[] for _ in range(n)]
    lat, misses, errors = [], 0, 0
    for s in range(slots):
        start = t0 + s * slot_s
        wait = start - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        csi = radio.csi
        sent = []
        for i, (_, pid) in enumerate(plant_ids):
            tr.send(pid, {"slot": s, "csi": csi[i].tolist(), "measurements": meas[i],
                          "acks": acks[i]})
            sent.append(time.perf_counter())
        D = np.zeros((n, sc.D, sc.L), dtype=bool)
        u = np.zeros((n, sc.N))
        for i, (_, pid) in enumerate(plant_ids):
            try:
                rep = tr.receive(pid, s, max(0.0, start + slot_s - time.perf_counter()))
                D[i], u[i], _ = parse_reply(rep, s, sc)
            except Exception:
                misses += 1
                D[i], u[i] = False, 0.0
                continue
            lat.append((time.perf_counter() - sent[i]) * 1e3)
            if not rep.get("deadline_met", True):
                misses += 1
        u_rx, meas, acks = play_slot(radio, D, u)
        radio.advance(u_rx)
    tr.close()
    return lat, misses, errors


def _worker(args):
    (host, port, plant_ids, scenario_path, policy, seed, slots, slot_ms, t0, token,
     connect, phases) = args
    from wncs.scenario import load

    sc = load(scenario_path)
    c0 = _cpu_s()
    if connect:
        lat, misses, errors = _zenoh_worker(connect, f"http://{host}:{port}", plant_ids, sc,
                                            policy, seed, slots, slot_ms,
                                            t0 + phases[0] * slot_ms / 1e3)
        return lat, misses, errors, _cpu_s() - c0

    async def main():
        out = {"policy": policy}
        tasks = [_http_plant(host, port, pid, sc, seed, ep, slots, slot_ms / 1e3, t0, out, token,
                             phase) for (ep, pid), phase in zip(plant_ids, phases, strict=True)]
        return await asyncio.gather(*tasks, return_exceptions=True)

    res = asyncio.run(main())
    lat, misses, errors = [], 0, 0
    for r in res:
        if isinstance(r, BaseException):
            errors += slots
            continue
        lat += r[0]
        misses += r[1]
        errors += r[2]
    return lat, misses, errors, _cpu_s() - c0


def stage(host, port, n_plants, scenario_path, policy, seed, slots, slot_ms, workers,
          service_pid=None, token=None, offset=0, connect=None):
    """Run one load stage of ``n_plants`` plants for ``slots`` slots; returns its figures."""
    workers = max(1, min(workers, n_plants))
    groups = [[] for _ in range(workers)]
    phases = [[] for _ in range(workers)]
    for i in range(n_plants):
        groups[i % workers].append((offset + i, f"load{offset + i}"))
        # slot phases spread evenly over the period (zenoh: one phase per worker)
        phases[i % workers].append(i / n_plants if connect is None else (i % workers) / workers)
    t0 = time.perf_counter() + 0.5 + 0.02 * n_plants  # time for every plant to be created
    svc0 = _cpu_s(service_pid) if service_pid else float("nan")
    w0 = time.perf_counter()
    ctx = mp.get_context("fork")
    with ctx.Pool(workers) as pool:
        res = pool.map(_worker, [(host, port, g, scenario_path, policy, seed, slots, slot_ms,
                                  t0, token, connect, ph) for g, ph in zip(groups, phases,
                                                                           strict=True)])
    wall = time.perf_counter() - w0
    lat = np.concatenate([np.asarray(r[0]) for r in res]) if res else np.array([])
    steps = n_plants * slots
    misses = sum(r[1] for r in res) + sum(r[2] for r in res)
    return {
        "plants": n_plants, "slots": slots, "steps": steps,
        "miss_rate": misses / steps,
        "errors": int(sum(r[2] for r in res)),
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "steps_per_s": steps / wall,
        "client_cpu_s": float(sum(r[3] for r in res)),
        "service_cpu_s": _cpu_s(service_pid) - svc0 if service_pid else None,
        "wall_s": wall,
    }


def ramp(url: str, scenario_path: str, policy: str, seed: int, slots: int, slot_ms: float,
         start: int, step: int, max_plants: int, workers: int, service_pid=None, token=None,
         budget_s: float = 300.0, log=print, connect: str | None = None):
    """Stages of growing size until a stage fails; the capacity is the last one that held."""
    from urllib.parse import urlparse

    u = urlparse(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    stages, capacity, n, offset = [], 0, start, 0
    t_end = time.perf_counter() + budget_s
    while n <= max_plants and time.perf_counter() < t_end:
        st = stage(host, port, n, scenario_path, policy, seed, slots, slot_ms, workers,
                   service_pid, token, offset, connect)
        offset += n
        ok = st["miss_rate"] <= MISS_LIMIT and (st["p99_ms"] or 1e9) <= slot_ms
        st["held"] = ok
        stages.append(st)
        log(f"{n:>4} plants: misses {100 * st['miss_rate']:.2f} %, p50 {st['p50_ms']:.2f} ms, "
            f"p99 {st['p99_ms']:.2f} ms, {st['steps_per_s']:.0f} steps/s, client CPU "
            f"{st['client_cpu_s']:.1f} s, service CPU "
            f"{st['service_cpu_s'] if st['service_cpu_s'] is not None else float('nan'):.1f} s "
            f"{'held' if ok else 'FAILED'}")
        if not ok:
            break
        capacity = n
        n += step
    return {"capacity": capacity, "stages": stages}


def write_report(res: dict, path: str, command: str) -> None:
    """The stages of a ramp as a Markdown table (``path``) and JSON (``.json`` beside it)."""
    import platform
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {"command": command, **res}
    p.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [f"# Load test over {res['transport']}", "", f"Command: `{command}`", "",
             f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; "
             f"service and load generator on the same machine, loopback. Policy "
             f"`{res['policy']}`, scenario {res['scenario']}, {res['slot_ms']} ms slots.", "",
             f"**Capacity: {res['capacity']} plants** (misses ≤ {100 * MISS_LIMIT:.1f} % and "
             "p99 ≤ the slot).", "",
             "| plants | steps | misses % | p50 ms | p99 ms | steps/s | client CPU s | "
             "service CPU s | wall s | held |", "|" + "---:|" * 9 + "---|"]
    for s in res["stages"]:
        svc = "—" if s["service_cpu_s"] is None else f"{s['service_cpu_s']:.1f}"
        lines.append(f"| {s['plants']} | {s['steps']} | {100 * s['miss_rate']:.2f} | "
                     f"{s['p50_ms']:.2f} | {s['p99_ms']:.2f} | {s['steps_per_s']:.0f} | "
                     f"{s['client_cpu_s']:.1f} | {svc} | {s['wall_s']:.1f} | "
                     f"{'yes' if s['held'] else 'no'} |")
    p.write_text("\n".join(lines) + "\n")
