"""Capacity of ``python -m service --workers 2`` against one instance under a load ramp,
the generator's CPU beside it: one run.

    python -m benchmarks.scale_capacity [--policy gca] [--start 2] [--step 2]
        [--max-plants 40] [--out docs/results/scale-out.md]

(its section of docs/results/scale-out.md, the rest of that page left as it is)

For each configuration in turn, one service on this machine and the ramp of
``python -m sim load`` (:func:`sim.load.stage`, stage by stage, its rule: a stage holds
when at most 0.1 % of the replies are late or missing and the p99 is within the slot) over
zenoh (``--frames``: aggregated JSON frames by default, or per-device messages), the
plants created over HTTP (the 307s followed to their
owners) and driven by key:

- ``1``: ``python -m service --zenoh --listen …``, one process, one event loop;
- ``2``: ``python -m service --workers 2 --listen …``: the supervisor with the zenoh router
  the generator connects to, and two worker instances, zenoh clients of it.

The service's CPU of a stage is the user + system time of the whole process tree (the
supervisor, its router and the workers: /proc/PID/stat of each) over the stage, beside the
generator's own CPU (its worker processes). The two configurations share the machine with
the generator: on 2 cores, a second worker competes with it for the same cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

from sim.load import MISS_LIMIT, stage
from sim.paths import scenario_path
from sim.service_proc import free_port, with_parent

ROOT = Path(__file__).resolve().parents[1]


def _tree(pid: int) -> list[int]:
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            with open(f"/proc/{p}/task/{p}/children") as f:
                todo += [int(x) for x in f.read().split()]
        except OSError:
            continue
    return out


def tree_cpu_s(pid: int) -> float:
    """User + system CPU seconds of ``pid`` and every live process under it."""
    total = 0.0
    for p in _tree(pid):
        try:
            with open(f"/proc/{p}/stat") as f:
                parts = f.read().rsplit(")", 1)[1].split()
            total += (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
        except (OSError, IndexError, ValueError):
            continue
    return total


def _ready(port: int) -> bool:
    import http.client

    try:
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=2)
        c.request("GET", "/readyz")
        ok = c.getresponse().status == 200
        c.close()
        return ok
    except OSError:
        return False


def start(workers: int, port: int, zport: int, policy: str) -> subprocess.Popen:
    args = ["--host", "127.0.0.1", "--port", str(port), "--policy", policy,
            "--listen", f"tcp/127.0.0.1:{zport}", "--log-level", "warning"]
    args += ["--workers", str(workers)] if workers > 1 else ["--zenoh"]
    proc = subprocess.Popen(with_parent([sys.executable, "-m", "service", *args]), cwd=ROOT,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    end = time.monotonic() + 180
    while time.monotonic() < end:
        if all(_ready(port + i) for i in range(workers)):
            time.sleep(1.0)  # the workers' declarations reach the router
            return proc
        if proc.poll() is not None:
            raise RuntimeError(f"the service exited with status {proc.returncode}")
        time.sleep(0.5)
    proc.kill()
    raise RuntimeError("the service was not ready within 180 s")


def ramp(workers: int, policy: str, start_n: int, step: int, max_plants: int, slots: int,
         min_steps: int, slot_ms: float, gen_workers: int, budget_s: float,
         frames: str = "aggregated", all_stages: bool = False) -> dict:
    port, zport = free_port(), free_port()
    while any(not _port_free(port + i) for i in range(workers)):
        port = free_port()
    proc = start(workers, port, zport, policy)
    stages, capacity, n, offset = [], 0, start_n, 0
    t_end = time.perf_counter() + budget_s
    ended = "max_plants"
    try:
        while n <= max_plants:
            if time.perf_counter() >= t_end:
                ended = "budget"
                break
            n_slots = max(slots, -(-min_steps // n))
            c0 = tree_cpu_s(proc.pid)
            st = stage("127.0.0.1", port, n, scenario_path("L5-N5-M5"), policy, 0, n_slots,
                       slot_ms, gen_workers, None, None, offset,
                       f"tcp/127.0.0.1:{zport}", None, frames)
            st["service_cpu_s"] = tree_cpu_s(proc.pid) - c0
            offset += n
            st["held"] = ok = (st["miss_rate"] <= MISS_LIMIT
                               and (st["p99_ms"] or 1e9) <= slot_ms)
            stages.append(st)
            print(f"workers {workers}: {n} plants, misses {100 * st['miss_rate']:.2f} %, "
                  f"p99 {st['p99_ms'] or float('nan'):.2f} ms, service CPU "
                  f"{st['service_cpu_s']:.1f} s, generator CPU {st['client_cpu_s']:.1f} s "
                  f"{'held' if ok else 'FAILED'}", flush=True)
            if not ok and ended != "failed":
                ended = "failed"
                if not all_stages:
                    break
            if ok and ended != "failed":
                capacity = n
            n += step
    finally:
        proc.terminate()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
    return {"workers": workers, "capacity": capacity, "ended": ended, "stages": stages}


def _port_free(port: int) -> bool:
    import socket

    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
            return True
        except OSError:
            return False


def report(res: dict) -> str:
    a = res["args"]
    lines = [
        "# Scale-out: capacity of `--workers 2` against one instance",
        "",
        f"`{res['command']}` ({res['machine']}; {res['when']}; commit {res['commit']}; "
        f"load average before the run {res['loadavg']}). Policy `{a['policy']}`, "
        f"L5-N5-M5, {a['slot_ms']} ms slots, zenoh {a['frames']} frames (JSON), the ramp of "
        f"`python -m sim load` with {a['gen_workers']} generator processes: a stage holds "
        f"when at most {100 * MISS_LIMIT:.1f} % of the replies are late or missing and "
        "the p99 is within the slot. Service CPU: the whole process tree (supervisor, "
        "router, workers); generator CPU: its processes.",
        "",
        "| workers | capacity (plants) | ended |",
        "|---|---|---|",
    ]
    for r in res["runs"]:
        lines.append(f"| {r['workers']} | {r['capacity']} | {r['ended']} |")
    lines += [
        "",
        "| workers | plants | slots | misses % | p50 ms | p99 ms | service CPU per "
        "plant-slot (µs) | generator CPU per plant-slot (µs) | stalls (worst ms) | held |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|---|",
    ]
    for r in res["runs"]:
        for s in r["stages"]:
            lines.append(
                f"| {r['workers']} | {s['plants']} | {s['slots']} | "
                f"{100 * s['miss_rate']:.2f} | {s['p50_ms'] or float('nan'):.2f} | "
                f"{s['p99_ms'] or float('nan'):.2f} | "
                f"{1e6 * s['service_cpu_s'] / s['steps']:.0f} | "
                f"{1e6 * s['client_cpu_s'] / s['steps']:.0f} | "
                f"{s['stalls']} ({s['worst_stall_ms'] or 0:.1f}) | "
                f"{'yes' if s['held'] else 'no'} |")
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--policy", default="gca")
    p.add_argument("--start", type=int, default=2)
    p.add_argument("--step", type=int, default=2)
    p.add_argument("--max-plants", type=int, default=40)
    p.add_argument("--slots", type=int, default=300, help="slots a stage, at least")
    p.add_argument("--min-steps", type=int, default=3000, help="plant-slots a stage, at least")
    p.add_argument("--slot-ms", type=float, default=10.0)
    p.add_argument("--gen-workers", type=int, default=2, help="load-generator processes")
    p.add_argument("--frames", choices=["per-device", "aggregated"], default="aggregated",
                   help="zenoh: every device on its own key, or one uplink and one downlink "
                   "frame a slot (JSON)")
    p.add_argument("--budget-s", type=float, default=240.0, help="a ramp's time budget")
    p.add_argument("--all-stages", action="store_true",
                   help="run every stage up to --max-plants, past the first that fails (the "
                   "capacity is still the last that held before it)")
    p.add_argument("--out", default=None, help="write the report (.md) and .json here")
    a = p.parse_args(argv)
    cmd = "python -m benchmarks.scale_capacity " + " ".join(
        f"--{k.replace('_', '-')}" + ("" if v is True else f" {v}")
        for k, v in vars(a).items() if v is not None and v is not False)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip() or None
    res = {"command": cmd, "args": vars(a), "commit": commit,
           "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "loadavg": " ".join(f"{x:.1f}" for x in os.getloadavg()),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
           f"{platform.python_version()}"}
    res["runs"] = [ramp(w, a.policy, a.start, a.step, a.max_plants, a.slots, a.min_steps,
                        a.slot_ms, a.gen_workers, a.budget_s, a.frames, a.all_stages)
                   for w in (1, 2)]
    text = report(res)
    print(text)
    if a.out:
        write(Path(a.out), text, res)
    return 0


SECTION = "## Capacity of `--workers 2` against one instance"


def write(out: Path, text: str, res: dict) -> None:
    """The report as the section ``SECTION (… ms slots)`` of ``out``: what stands before
    the first such section is kept (docs/results/scale-out.md's figures are
    benchmarks/scale_out.py's), and so are the sections of other slot lengths; its JSON
    beside it as ``{stem}-capacity-{slot}ms.json``."""
    out.parent.mkdir(parents=True, exist_ok=True)
    slot = f"{res['args']['slot_ms']:g}"
    title = f"{SECTION} ({slot} ms slots)"
    old = out.read_text() if out.exists() else ""
    head, *parts = old.split(SECTION)
    keep = [SECTION + p for p in parts if not p.startswith(f" ({slot} ms slots)")]
    body = text.replace("# Scale-out: capacity of `--workers 2` against one instance",
                        title, 1)
    out.write_text((head.rstrip() + "\n\n" if head.strip() else "")
                   + "".join(k.rstrip() + "\n\n" for k in keep) + body)
    out.with_name(f"{out.stem}-capacity-{slot}ms.json").write_text(
        json.dumps(res, indent=1) + "\n")
if __name__ == "__main__":
    raise SystemExit(main())
