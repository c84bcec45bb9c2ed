"""Scale-out: service CPU per plant-slot with 1, 2 and 4 instances under one zenoh router,
and the router's CPU per routed message: one run.

    python -m benchmarks.scale_out [--plants 8] [--windows 12] [--rounds 20]
        [--out docs/results/scale-out.md]

One router (``python -m service router``) and three clusters on it: 1, 2 and 4 instances
(``python -m service --instances …``, zenoh clients of the router), each serving
``--plants`` plants of L5-N5-M5 with the policy ``gca``, created through the cluster's
first instance (the 307s followed) and driven over the router by key, in aggregated JSON
frames, in lock-step rounds (every plant's uplink sent, then every downlink awaited). The
clusters take turns window by window, so that all see the same machine. One sample a
window: the CPU of the cluster's instances (the sum of their threads' run time,
/proc/PID/task/*/schedstat) over its plant-slots, and the router's CPU over the messages it
routed (one uplink and one downlink a plant-slot). Beside it, the driver's own CPU (this
process: the simulated radios and its zenoh session) per plant-slot. Loopback, one machine:
the driver, the router and the instances share its cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.zenoh_frames import Loop, service_threads_ns, stats
from service.cluster import owner_by_rule
from sim.paths import scenario_path
from sim.service_proc import ServiceProcess, free_port, with_parent
from sim.transports import ZenohTransport
from wncs.scenario import load

ROOT = Path(__file__).resolve().parents[1]
SIZES = (1, 2, 4)


def _cpu_ns(pids) -> int:
    return sum(sum(service_threads_ns(p).values()) for p in pids)


def _router(port: int) -> subprocess.Popen:
    proc = subprocess.Popen(
        with_parent([sys.executable, "-m", "service", "router", "--listen",
                     f"tcp/127.0.0.1:{port}"]),
        cwd=ROOT, env={**os.environ, "WNCS_LOG_LEVEL": "warning"})
    end = time.monotonic() + 30
    while time.monotonic() < end:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            return proc
        except OSError:
            time.sleep(0.1)
    proc.kill()
    raise RuntimeError("the router did not listen within 30 s")


def run(plants: int, windows: int, rounds: int, policy: str = "gca",
        name: str = "L5-N5-M5") -> dict:
    sc = load(scenario_path(name))
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    router = _router(zport)
    services: list[ServiceProcess] = []
    try:
        clusters = []
        for n in SIZES:
            names = [f"c{n}-{i}" for i in range(n)]
            procs = []
            for inst in names:
                svc = ServiceProcess(free_port(), [
                    "--mode", "client", "--connect", endpoint, "--instance", inst,
                    "--instances", ",".join(names)], env={"WNCS_LOG_LEVEL": "warning"})
                svc.start(timeout_s=120)
                services.append(svc)
                procs.append(svc)
            tr = ZenohTransport(endpoint, create_url=procs[0].url, frames="aggregated",
                                encoding="json")
            ids = [f"n{n}_p{i}" for i in range(plants)]
            for pid in ids:
                tr.create(pid, {"scenario": sc.name, "policy": policy, "seed": 0}, sc.M,
                          sc.N, settle_s=0.0)
            spread = {inst: sum(owner_by_rule(p, names) == inst for p in ids) for inst in names}
            clusters.append({"n": n, "procs": procs, "tr": tr, "ids": ids, "loop": Loop(sc, plants),
                             "spread": spread, "cpu": [], "router": [], "driver": [],
                             "round_ms": [], "missed": 0})
        time.sleep(1.0)  # the declarations reach the router

        def window(c, record: bool):
            tr, ids, loop = c["tr"], c["ids"], c["loop"]
            pids = [p.proc.pid for p in c["procs"]]
            s0, r0, d0 = _cpu_ns(pids), _cpu_ns([router.pid]), time.process_time_ns()
            for _ in range(rounds):
                t0 = time.perf_counter()
                for pid, body in zip(ids, loop.bodies(), strict=True):
                    tr.send(pid, body)
                replies = []
                for pid in ids:
                    try:
                        replies.append(tr.receive(pid, loop.s, 2.0))
                    except Exception:  # a lost downlink: nothing scheduled in that slot
                        c["missed"] += record
                        replies.append({"slot": loop.s, "sensor_channels": [None] * sc.M,
                                        "actuator_channels": [None] * sc.N, "commands": []})
                if record:
                    c["round_ms"].append((time.perf_counter() - t0) * 1e3)
                loop.close(replies)
            if record:
                slots = rounds * len(ids)
                c["cpu"].append((_cpu_ns(pids) - s0) / slots / 1e3)
                c["router"].append((_cpu_ns([router.pid]) - r0) / (2 * slots) / 1e3)
                c["driver"].append((time.process_time_ns() - d0) / slots / 1e3)

        for c in clusters:  # warm-up: the plants' first slots, the caches
            window(c, False)
        # what an instance costs doing nothing (zenoh's own threads, the event loop)
        every = [p.proc.pid for c in clusters for p in c["procs"]]
        i0, t0 = _cpu_ns(every), time.perf_counter()
        time.sleep(3.0)
        idle = (_cpu_ns(every) - i0) / len(every) / (time.perf_counter() - t0) / 1e3
        for w in range(windows):
            for c in clusters[w % 3:] + clusters[:w % 3]:
                window(c, True)
        for c in clusters:
            c["tr"].close()
    finally:
        for svc in services:
            svc.stop()
        router.terminate()
        router.wait(30)
    out = {"idle_cpu_us_per_instance_s": idle}
    base = float(np.median(clusters[0]["cpu"]))
    for c in clusters:
        med = float(np.median(c["cpu"]))
        out[str(c["n"])] = {
            "service_cpu_us": stats(c["cpu"]), "router_cpu_us_per_msg": stats(c["router"]),
            "driver_cpu_us": stats(c["driver"]), "round_ms": stats(c["round_ms"]),
            "plant_slots_per_cpu_s": 1e6 / med, "efficiency": base / med,
            "missed": c["missed"], "spread": c["spread"]}
    return out


def report(res: dict) -> str:
    a = res["args"]
    lines = [
        "# Scale-out: instances under one zenoh router",
        "",
        f"`{res['command']}` ({res['machine']}; {res['when']}). {a['plants']} plants of "
        f"L5-N5-M5 (`{a['policy']}`) a cluster, {a['windows']} windows of {a['rounds']} lock-step "
        "rounds each, the clusters taking turns; aggregated JSON frames over one router "
        "on loopback. Medians over the windows (p99 beside).",
        "",
        "| instances | plants per instance | service CPU per plant-slot (µs) | plant-slots "
        "per service CPU-second | efficiency against 1 | router CPU per message (µs) | "
        "driver CPU per plant-slot (µs) | round (ms) | missed |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for n, r in res["clusters"].items():
        if not n.isdigit():
            continue
        s, rt, d, rd = (r["service_cpu_us"], r["router_cpu_us_per_msg"], r["driver_cpu_us"],
                        r["round_ms"])
        lines.append(
            f"| {n} | {', '.join(str(v) for v in r['spread'].values())} | "
            f"{s['p50']:.0f} (p99 {s['p99']:.0f}) | {r['plant_slots_per_cpu_s']:.0f} | "
            f"{r['efficiency']:.2f} | {rt['p50']:.1f} (p99 {rt['p99']:.1f}) | "
            f"{d['p50']:.0f} | {rd['p50']:.1f} | {r['missed']} |")
    worst = min(r["efficiency"] for n, r in res["clusters"].items() if n.isdigit())
    idle = res["clusters"]["idle_cpu_us_per_instance_s"]
    lines += [
        "",
        f"The issue's goal, efficiency within 10 % of one instance: "
        f"{'met' if worst >= 0.9 else 'not met'} (lowest {worst:.2f}). Two causes are not "
        "told apart by this run: an instance steps the slots that one drain of its queue "
        "closes together (one actor run for their plants, one wake-up of its loop), so "
        "fewer plants an instance means smaller batches; and on a machine with fewer "
        f"cores ({os.cpu_count()}) than instances, router and driver, the processes "
        "take turns on the cores and run cache-cold. "
        f"An idle instance used {idle:.0f} µs of CPU a second.",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=8, help="plants a cluster")
    p.add_argument("--windows", type=int, default=12, help="windows a cluster")
    p.add_argument("--rounds", type=int, default=20, help="rounds a window")
    p.add_argument("--policy", default="gca", help="the plants' policy")
    p.add_argument("--out", default=None, help="write the report (.md) and .json here")
    a = p.parse_args(argv)
    cmd = "python -m benchmarks.scale_out " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if v is not None)
    res = {"command": cmd, "args": vars(a),
           "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
           f"{platform.python_version()}"}
    res["clusters"] = run(a.plants, a.windows, a.rounds, a.policy)
    text = report(res)
    print(text)
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(text)
        out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
