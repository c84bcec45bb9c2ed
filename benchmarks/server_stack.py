"""The service's app on uvicorn (httptools, uvloop) and on granian (embedded, uvloop): one run.

    python -m benchmarks.server_stack [--quick] [--repeats 2] [--seconds 6]
        [--out docs/results/server-stack.md]

The stacks take turns (uvicorn, granian, uvicorn, granian, … ``--repeats`` times each);
each turn starts a service process (``python -m service --server S``, L5-N5-M5, gca, the
shipped actor; ``sim.service_proc``) and the floor on the same stack
(``benchmarks.floor_app --server S``, a plain ASGI app), then measures, at L5-N5-M5 with gca:

(1) one keep-alive connection, back to back, for ``--seconds``: steps/s, the round trip
    p50 and p99, the service's CPU per step (all its threads, /proc/PID/task/*/schedstat);
(2) 16 free-running connections, one plant each, for ``--seconds``: steps/s, the service's
    CPU per step, the mean batch (``benchmarks.step_latency.http_free``);
(3) one plant paced at its 10 ms slot against the floor on the same stack, the same
    client, half a slot apart (``benchmarks.step_latency.paced``).

The client (bodies: a CSI pool drawn once, 80 % of the scheduled packets) runs on the
same cores; its CPU per step is reported beside.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path

import numpy as np

from benchmarks.floor_app import FloorProcess
from benchmarks.step_latency import (
    LeanBodies,
    LeanHTTP,
    commit,
    csi_pool,
    http_free,
    ns,
    paced,
    process_ns,
    put_plants,
    stats,
)
from service.config import Settings
from sim.paths import scenario_path
from sim.service_proc import ServiceProcess, free_port
from wncs.scenario import load

STACKS = {"uvicorn": "uvicorn (httptools, uvloop)", "granian": "granian (embedded, uvloop)"}


def http_one(svc: ServiceProcess, sc, seconds: float, plant: str = "one") -> dict:
    put_plants(svc.port, [plant], sc.name)
    c = LeanHTTP(svc.port)
    path = b"/v1/plants/%s/step" % plant.encode()
    bodies = LeanBodies(csi_pool(sc), 0)
    for _ in range(50):  # warm-up: the plant's first slots
        bodies.answered(c.ok(b"POST", path, bodies.next()))
    lat = []
    c0, cpu0, t0 = process_ns(svc.proc.pid), time.process_time(), time.perf_counter()
    end = t0 + seconds
    while time.perf_counter() < end:
        b = bodies.next()
        t = ns()
        c.send(b"POST", path, b)
        st, reply = c.read()
        lat.append((ns() - t) / 1e3)
        if st != 200:
            raise RuntimeError(f"step: {st} {reply[:300]!r}")
        bodies.answered(reply)
    wall = time.perf_counter() - t0
    c1, cpu1 = process_ns(svc.proc.pid), time.process_time()
    c.close()
    return {"steps": len(lat), "steps_per_s": len(lat) / wall, **stats(lat),
            "server_us_per_step": (c1 - c0) / len(lat) / 1e3,
            "client_us_per_step": (cpu1 - cpu0) / len(lat) * 1e6}


def turn(stack: str, k: int, seconds: float, slots: int, b2b: int) -> dict:
    sc = load(scenario_path("L5-N5-M5"))
    env = {"WNCS_LOG_LEVEL": "warning"}
    args = ["--server", stack]
    with ServiceProcess(free_port(), args, env=env) as svc, \
            FloorProcess(free_port(), args, env=env) as floor:
        out = {"stack": stack, "turn": k}
        out["one"] = http_one(svc, sc, seconds)
        print(stack, "one", out["one"], flush=True)
        out["sixteen"] = http_free(svc, sc, 16, seconds)
        print(stack, "sixteen", out["sixteen"], flush=True)
        out["paced"] = paced(svc.port, floor.port, sc, slots, b2b)
        print(stack, "paced", {k: v for k, v in out["paced"].items()}, flush=True)
    return out


def med(rows, f) -> float:
    return float(np.median([f(r) for r in rows]))


FIGS = (
    ("1 connection: steps/s", lambda r: r["one"]["steps_per_s"], "{:.0f}", True),
    ("1 connection: round trip p50 µs", lambda r: r["one"]["p50"], "{:.0f}", False),
    ("1 connection: round trip p99 µs", lambda r: r["one"]["p99"], "{:.0f}", False),
    ("1 connection: service CPU µs a step", lambda r: r["one"]["server_us_per_step"],
     "{:.0f}", False),
    ("16 connections: steps/s", lambda r: r["sixteen"]["steps_per_s"], "{:.0f}", True),
    ("16 connections: service CPU µs a step", lambda r: r["sixteen"]["server_us_per_step"],
     "{:.0f}", False),
    ("16 connections: mean batch", lambda r: r["sixteen"]["mean_batch"], "{:.1f}", None),
    ("paced: /step p50 µs", lambda r: r["paced"]["step"]["p50"], "{:.0f}", False),
    ("paced: /step p99 µs", lambda r: r["paced"]["step"]["p99"], "{:.0f}", False),
    ("paced: floor p50 µs", lambda r: r["paced"]["floor"]["p50"], "{:.0f}", False),
    ("paced: floor p99 µs", lambda r: r["paced"]["floor"]["p99"], "{:.0f}", False),
    ("paced: /step p50 / floor p50",
     lambda r: r["paced"]["step"]["p50"] / r["paced"]["floor"]["p50"], "{:.2f}", None),
    ("paced: /step p99 / floor p99",
     lambda r: r["paced"]["step"]["p99"] / r["paced"]["floor"]["p99"], "{:.2f}", None),
    ("back to back: /step p50 µs", lambda r: r["paced"]["b2b_step"]["p50"], "{:.0f}", False),
    ("back to back: floor p50 µs", lambda r: r["paced"]["b2b_floor"]["p50"], "{:.0f}", False),
    ("client CPU µs a step (1 connection)", lambda r: r["one"]["client_us_per_step"],
     "{:.0f}", None),
)


def report(res: dict) -> str:
    rows = res["turns"]
    by = {s: [r for r in rows if r["stack"] == s] for s in STACKS}
    lines = ["# HTTP server stack: uvicorn against granian", "",
             f"Command: `{res['command']}`", "",
             f"{res['when']}, {res['machine']}, commit {res['commit']}; load average before "
             f"the run {res['load']}. The stacks took turns ({', '.join(r['stack'] for r in rows)}"
             "), each a fresh service process (L5-N5-M5, gca, the shipped actor) and the floor "
             "(a plain ASGI app) on the same stack; the client ran on the same 2 cores. "
             "Median over a stack's turns; each turn's figure in brackets. Granian / uvicorn "
             "below 1 is granian ahead for times and CPU, above 1 for steps/s.", "",
             "| figure | uvicorn | granian | granian / uvicorn |", "|---|---:|---:|---:|"]
    for name, f, fmt, _ in FIGS:
        cells = []
        for s in STACKS:
            each = ", ".join(fmt.format(f(r)) for r in by[s])
            cells.append(f"{fmt.format(med(by[s], f))} ({each})")
        ratio = med(by["granian"], f) / med(by["uvicorn"], f)
        lines.append(f"| {name} | {cells[0]} | {cells[1]} | {ratio:.2f} |")
    pairs = list(zip(by["uvicorn"], by["granian"], strict=False))

    def each(f) -> str:
        return ", ".join(f"{f(g) / f(u):.2f}" for u, g in pairs)

    share = ", ".join(f"{u['sixteen']['server_cpu_share']:.2f} / "
                      f"{g['sixteen']['server_cpu_share']:.2f}" for u, g in pairs)
    lines += ["", "Turn by turn (granian / uvicorn of the same turn): service CPU a step "
              f"{each(lambda r: r['one']['server_us_per_step'])} at 1 connection and "
              f"{each(lambda r: r['sixteen']['server_us_per_step'])} at 16; steps/s at 16 "
              f"connections {each(lambda r: r['sixteen']['steps_per_s'])}, with the service "
              f"taking {share} of a core (uvicorn / granian); paced /step p50 "
              f"{each(lambda r: r['paced']['step']['p50'])}, floor p50 "
              f"{each(lambda r: r['paced']['floor']['p50'])}.", "",
              f"The service's default server (`service/config.py`) at this run: "
              f"{res['default']}; the other is `--server` (`WNCS_SERVER`).", ""]
    if res.get("notes"):
        lines += ["## Notes", "", *[f"- {x}" for x in res["notes"]], ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="a short run (a smoke test)")
    p.add_argument("--repeats", type=int, default=2, help="turns of each stack")
    p.add_argument("--seconds", type=float, default=6.0, help="(1) and (2), each")
    p.add_argument("--slots", type=int, default=1000, help="(3) paced slots")
    p.add_argument("--out", type=Path, default=None,
                   help="write the report here (.md) and the figures beside it (.json)")
    p.add_argument("--note", action="append", default=[], help="a line for the Notes")
    a = p.parse_args(argv)
    if a.quick:
        a.repeats, a.seconds, a.slots = 1, 2.0, 200
    cmd = "python -m benchmarks.server_stack" + (" --quick" if a.quick else (
        f" --repeats {a.repeats} --seconds {a.seconds:g} --slots {a.slots}")) + (
        f" --out {a.out}" if a.out else "")
    res = {"command": cmd, "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
           f"{platform.python_version()}", "commit": commit(),
           "load": " ".join(f"{x:.2f}" for x in os.getloadavg()), "notes": a.note,
           "turns": [], "default": Settings().server}
    for k in range(a.repeats):
        for stack in STACKS:
            res["turns"].append(turn(stack, k, a.seconds, a.slots, a.slots // 2))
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
