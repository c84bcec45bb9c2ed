"""Scale-out: service CPU per plant-slot with 1, 2 and 4 instances under zenoh routers,
and the router's CPU per routed message: one run.

    python -m benchmarks.scale_out [--plants 8] [--plants-per-instance K] [--windows 12]
        [--rounds 20] [--batch-window SHARE] [--slot-ms MS] [--out docs/results/scale-out.md]

Clusters of 1, 2 and 4 instances, each under a router of its own (``python -m service
router``; an instance refuses to join a network where instances shard by other names),
the instances ``python -m service --instances …``, zenoh clients of it. Two tables: a
fixed total (``--plants`` plants over each cluster: what splitting one fleet costs) and,
with ``--plants-per-instance K``, a fixed share (K, 2K and 4K plants over 1, 2 and 4
instances: how a site grows); a configuration in both is one cluster. Plants of L5-N5-M5
with the policy ``gca``, created through the cluster's first instance (the 307s followed)
and driven over the router by key, in aggregated JSON frames, in lock-step rounds (every
plant's uplink encoded, then all published back to back, as a slot's devices send at its
start, then every downlink awaited). The clusters take turns window by window, so that all
see the same machine. One sample a window: the CPU of the cluster's
instances (the sum of their threads' run time, /proc/PID/task/*/schedstat) over its
plant-slots, and the router's CPU over the messages it routed (one uplink and one downlink
a plant-slot). Each table's efficiency is against its own 1-instance cluster of the same
run. Beside it, the driver's own CPU (this process: the simulated radios and its zenoh
session) per plant-slot, the instances' CPU by thread (Python's, zenoh's), their
wake-ups, the slots they stepped together (``wncs_step_batch_size``), and what an idle
instance costs. ``--batch-window`` starts the instances with that batch window (a share
of the plants' slot budget: an instance waits for the uplinks of its other active plants
to step them together) and ``--slot-ms`` gives the plants that budget. Loopback, one
machine: the driver, the routers and the instances share its cores.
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
from service.controller import BATCH_MAX_WAIT_NS
from sim.load import _steal_ms
from sim.paths import scenario_path
from sim.service_proc import ServiceProcess, free_port, with_parent
from sim.transports import ZenohTransport
from wncs.scenario import load

ROOT = Path(__file__).resolve().parents[1]
SIZES = (1, 2, 4)


def _cpu_ns(pids) -> int:
    return sum(sum(service_threads_ns(p).values()) for p in pids)


def _rusage_s(pids) -> float:
    """User + system CPU seconds of the processes (their rusage, /proc/PID/stat)."""
    total = 0.0
    for pid in pids:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        total += (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    return total


def _threads(pids) -> dict[str, int]:
    """Run time (ns) of the processes' threads, summed by role: ``loop`` (the Python
    threads: the event loop's, with the slot path and HTTP, and those zenoh's Python binding
    runs the callbacks on, with their hand-over), ``zenoh`` (zenoh's
    runtime: net, rx, tx, app, acc threads) and ``other``."""
    out = {"loop": 0, "zenoh": 0, "other": 0}
    for pid in pids:
        for name, ns in service_threads_ns(pid).items():
            role = ("loop" if name == "python" else "zenoh"
                    if name.split("-")[0] in ("net", "rx", "tx", "app", "acc") else "other")
            out[role] += ns
    return out


def _wakeups(pids) -> int:
    """Voluntary context switches of the processes' threads so far (each a wake-up)."""
    n = 0
    for pid in pids:
        for t in os.listdir(f"/proc/{pid}/task"):
            try:
                with open(f"/proc/{pid}/task/{t}/status") as f:
                    n += int(f.read().split("voluntary_ctxt_switches:")[1].split()[0])
            except (OSError, IndexError, ValueError):
                continue
    return n


def _batches(urls) -> tuple[float, float]:
    """(sum, count) of wncs_step_batch_size over the instances' /metrics."""
    import httpx

    total = count = 0.0
    for url in urls:
        for line in httpx.get(url + "/metrics", timeout=10).text.splitlines():
            if line.startswith("wncs_step_batch_size_sum"):
                total += float(line.split()[-1])
            elif line.startswith("wncs_step_batch_size_count"):
                count += float(line.split()[-1])
    return total, count


def _replicates_text(a: dict) -> str:
    r = a.get("replicates") or 1
    if r == 1:
        return ""
    return (f"{r} clusters a configuration (each with processes and a router of its own, "
            "their windows pooled), each cluster ")


def _steal_text(res: dict) -> str:
    if res.get("steal_ms") is None:
        return ""
    return (f"; hypervisor steal {res['steal_ms']:.0f} ms of CPU over the run's "
            f"{res['wall_s']:.0f} s on {os.cpu_count()} CPUs (/proc/stat)")


def _loadavg() -> str:
    return " ".join(f"{x:.1f}" for x in os.getloadavg())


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


def _configs(plants: int, per_instance: int | None) -> list[tuple[int, int]]:
    """(instances, plants) of every cluster: the fixed total (``plants`` over 1, 2 and 4
    instances), then, with ``per_instance``, the fixed plants per instance (1, 2 and 4
    times it); a configuration in both is one cluster."""
    out = [(n, plants) for n in SIZES]
    if per_instance:
        out += [(n, per_instance * n) for n in SIZES]
    return list(dict.fromkeys(out))


def _key(n: int, plants: int) -> str:
    return f"{n}x{plants}"


def run(plants: int, windows: int, rounds: int, policy: str = "gca",
        name: str = "L5-N5-M5", per_instance: int | None = None,
        batch_windows: tuple[float, ...] = (0.0,), slot_ms: float | None = None,
        replicates: int = 1) -> dict:
    """The clusters' figures: those of the first batch window, and, with more than one,
    each window's under ``by_window`` (the clusters of every window take turns in one run;
    a window's clusters have the instance names, plant ids and so the spread of the
    first's, each under a router of its own)."""
    sc = load(scenario_path(name))
    services: list[ServiceProcess] = []
    routers: list[subprocess.Popen] = []
    try:
        clusters = []
        for bw, (n, n_plants), rep in ((bw, c, r) for bw in batch_windows
                                       for c in _configs(plants, per_instance)
                                       for r in range(replicates)):
            # a router a cluster: an instance refuses to join a network where instances
            # of another rule answer
            zport = free_port()
            endpoint = f"tcp/127.0.0.1:{zport}"
            routers.append(_router(zport))
            router = routers[-1]
            names = [f"c{n}x{n_plants}-{i}" for i in range(n)]
            procs = []
            for inst in names:
                svc = ServiceProcess(free_port(), [
                    "--mode", "client", "--connect", endpoint, "--instance", inst,
                    "--instances", ",".join(names), "--batch-window", str(bw)],
                    env={"WNCS_LOG_LEVEL": "warning"})
                svc.start(timeout_s=120)
                services.append(svc)
                procs.append(svc)
            tr = ZenohTransport(endpoint, create_url=procs[0].url, frames="aggregated",
                                encoding="json")
            ids = [f"n{n}x{n_plants}_p{i}" for i in range(n_plants)]
            body = {"scenario": sc.name, "policy": policy, "seed": 0}
            if slot_ms is not None:
                body["slot_ms"] = slot_ms
            for pid in ids:
                tr.create(pid, body, sc.M, sc.N, settle_s=0.0)
            spread = {inst: sum(owner_by_rule(p, names) == inst for p in ids) for inst in names}
            clusters.append({"n": n, "plants": n_plants, "procs": procs, "window": bw,
                             "replicate": rep,
                             "router": router.pid, "tr": tr,
                             "ids": ids, "loop": Loop(sc, n_plants),
                             "spread": spread, "cpu": [], "routing": [], "driver": [],
                             "round_ms": [], "missed": 0, "roles": [], "wakeups": [],
                             "rusage": [],
                             "batches": (0.0, 0.0)})
        time.sleep(1.0)  # the declarations reach the router

        def window(c, record: bool):
            tr, ids, loop = c["tr"], c["ids"], c["loop"]
            pids = [p.proc.pid for p in c["procs"]]
            th0, w0, u0 = _threads(pids), _wakeups(pids), _rusage_s(pids)
            s0, r0, d0 = _cpu_ns(pids), _cpu_ns([c["router"]]), time.process_time_ns()
            for _ in range(rounds):
                t0 = time.perf_counter()
                # a slot's uplinks leave together, as a slot's devices send at its start:
                # encoded first, then published back to back
                frames = [tr.frame(body) for body in loop.bodies()]
                for pid, payload in zip(ids, frames, strict=True):
                    tr.send_frame(pid, payload)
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
                c["routing"].append((_cpu_ns([c["router"]]) - r0) / (2 * slots) / 1e3)
                c["driver"].append((time.process_time_ns() - d0) / slots / 1e3)
                c["rusage"].append((_rusage_s(pids) - u0) / slots * 1e6)
                th1 = _threads(pids)
                c["roles"].append({k: (th1[k] - th0[k]) / slots / 1e3 for k in th1})
                c["wakeups"].append((_wakeups(pids) - w0) / slots)

        for c in clusters:  # warm-up: the plants' first slots, the caches
            window(c, False)
        # what an instance costs doing nothing (zenoh's own threads, the event loop)
        every = [p.proc.pid for c in clusters for p in c["procs"]]
        i0, iw0, t0 = _threads(every), _wakeups(every), time.perf_counter()
        time.sleep(3.0)
        dt = time.perf_counter() - t0
        i1 = _threads(every)
        idle_roles = {k: (i1[k] - i0[k]) / len(every) / dt / 1e3 for k in i1}
        idle = sum(idle_roles.values())
        idle_wakeups = (_wakeups(every) - iw0) / len(every) / dt
        b0 = [_batches([p.url for p in c["procs"]]) for c in clusters]
        for w in range(windows):
            k = w % len(clusters)
            for c in clusters[k:] + clusters[:k]:
                window(c, True)
        for c, before in zip(clusters, b0, strict=True):
            after = _batches([p.url for p in c["procs"]])
            c["batches"] = (after[0] - before[0], after[1] - before[1])
            c["tr"].close()
    finally:
        for svc in services:
            svc.stop()
        for router in routers:
            router.terminate()
            router.wait(30)
    by_window = {}
    for bw in batch_windows:
        by_window[f"{bw:g}"] = _figures([c for c in clusters if c["window"] == bw], plants,
                                        per_instance)
        by_window[f"{bw:g}"].update({
            "idle_cpu_us_per_instance_s": idle, "idle_roles_us_per_instance_s": idle_roles,
            "idle_wakeups_per_instance_s": idle_wakeups})
    out = dict(by_window[f"{batch_windows[0]:g}"])
    if len(batch_windows) > 1:
        out["by_window"] = by_window
    return out


_SAMPLES = ("cpu", "routing", "driver", "round_ms", "roles", "wakeups", "rusage")


def _pooled(clusters: list) -> list:
    """The replicates of a configuration (its own processes and router each) as one
    cluster: their windows' samples together, their counts summed."""
    by_key: dict = {}
    for c in clusters:
        key = _key(c["n"], c["plants"])
        if key not in by_key:
            by_key[key] = {**c, **{k: list(c[k]) for k in _SAMPLES}}
            continue
        p = by_key[key]
        for k in _SAMPLES:
            p[k].extend(c[k])
        p["missed"] += c["missed"]
        p["batches"] = tuple(a + b for a, b in zip(p["batches"], c["batches"], strict=True))
    return list(by_key.values())


def _figures(clusters: list, plants: int, per_instance: int | None) -> dict:
    """The runs (by cluster) and tables of one batch window's clusters."""
    out = {"runs": {}, "tables": {}}
    for c in _pooled(clusters):
        med = float(np.median(c["cpu"]))
        bsum, bcount = c["batches"]
        out["runs"][_key(c["n"], c["plants"])] = {
            "instances": c["n"], "plants": c["plants"],
            "service_cpu_us": stats(c["cpu"]), "router_cpu_us_per_msg": stats(c["routing"]),
            "driver_cpu_us": stats(c["driver"]), "round_ms": stats(c["round_ms"]),
            "plant_slots_per_cpu_s": 1e6 / med,
            "rusage_cpu_us": stats(c["rusage"]),
            "missed": c["missed"], "spread": c["spread"],
            "roles_us": {k: float(np.median([r[k] for r in c["roles"]]))
                         for k in ("loop", "zenoh", "other")},
            "wakeups_per_plant_slot": float(np.median(c["wakeups"])),
            "mean_batch": bsum / bcount if bcount else None}
    tables = {"fixed_total": [(n, plants) for n in SIZES]}
    if per_instance:
        tables["fixed_per_instance"] = [(n, per_instance * n) for n in SIZES]
    for t, rows in tables.items():
        out["tables"][t] = efficiency(out["runs"], [_key(*r) for r in rows])
    return out


def efficiency(runs: dict, keys: list[str]) -> dict:
    """A table's rows (run keys, the first of 1 instance) with the efficiency of each
    against the first: its plant-slots per service CPU-second over the first's, by the
    threads' run time and by rusage (medians over the windows)."""
    base, base_ru = (runs[keys[0]]["service_cpu_us"]["p50"],
                     runs[keys[0]]["rusage_cpu_us"]["p50"])
    return {"rows": keys,
            "efficiency": [base / runs[k]["service_cpu_us"]["p50"] for k in keys],
            "rusage_efficiency": [base_ru / runs[k]["rusage_cpu_us"]["p50"] for k in keys]}


def _row(r: dict, eff: float) -> str:
    s, rt, d, rd = (r["service_cpu_us"], r["router_cpu_us_per_msg"], r["driver_cpu_us"],
                    r["round_ms"])
    return (f"| {r['instances']} | {r['plants']} | "
            f"{', '.join(str(v) for v in r['spread'].values())} | "
            f"{s['p50']:.0f} (p99 {s['p99']:.0f}) | {r['plant_slots_per_cpu_s']:.0f} | "
            f"{eff:.2f} | {rt['p50']:.1f} (p99 {rt['p99']:.1f}) | "
            f"{d['p50']:.0f} | {rd['p50']:.1f} | {r['missed']} |")


_HEAD = ("| instances | plants | plants per instance | service CPU per plant-slot (µs) | "
         "plant-slots per service CPU-second | efficiency against 1 | router CPU per "
         "message (µs) | driver CPU per plant-slot (µs) | round (ms) | missed |\n"
         "|---|---|---|---|---|---|---|---|---|---|")


def _goal(table: dict, runs: dict) -> str:
    """Whether each cluster of more than one instance keeps the efficiency within 10 %."""
    parts = [f"{'met' if e >= 0.9 else 'not met'} with {runs[k]['instances']} instances "
             f"({e:.2f})" for k, e in zip(table["rows"], table["efficiency"], strict=True)
             if runs[k]["instances"] > 1]
    return ", ".join(parts)


def _shares(text: str) -> tuple[float, ...]:
    out = tuple(float(x) for x in text.split(","))
    if not out or any(not 0 <= x <= 0.5 for x in out) or len(set(out)) != len(out):
        raise argparse.ArgumentTypeError(f"{text!r}: distinct shares in [0, 0.5], by commas")
    return out


def _primary(a: dict) -> float:
    bw = a.get("batch_window") or 0.0
    return float(bw[0] if isinstance(bw, (list, tuple)) else bw)


def _window_text(a: dict) -> str:
    share, ms = _primary(a), a.get("slot_ms")
    budget = f"{ms:g} ms slot budget" if ms else "the scenario's slot budget"
    if share <= 0:
        return f"the instances without a batch window (each drain of the queue a batch), {budget}"
    wait_ms = min(share * (ms or load(scenario_path("L5-N5-M5")).slot_ms),
                  BATCH_MAX_WAIT_NS / 1e6)
    return (f"the instances with a batch window of {share:g} of the plants' {budget} (an "
            f"instance waits for the uplinks of its other active plants, {wait_ms:g} ms at "
            "most)")


def report(res: dict) -> str:
    a = res["args"]
    c = res["clusters"]
    runs, tables = c["runs"], c["tables"]
    fixed, weak = tables["fixed_total"], tables.get("fixed_per_instance")
    lines = [
        "# Scale-out: instances under zenoh routers",
        "",
        f"`{res['command']}` ({res['machine']}; {res['when']}; commit {res.get('commit')}; "
        f"load average before the run {res.get('loadavg', '?')}, after it "
        f"{res.get('loadavg_after', '?')}{_steal_text(res)}). "
        f"Plants of L5-N5-M5 (`{a['policy']}`), "
        f"{_replicates_text(a)}{a['windows']} windows of {a['rounds']} lock-step rounds "
        "each (a round's uplinks encoded, then published back to back), the clusters "
        "taking turns window by window; aggregated JSON frames over one router a cluster, "
        "on loopback; "
        f"{_window_text(a)}. Medians over the windows (p99 beside). Service "
        "CPU: the run time of the instances' own threads (/proc/PID/task/*/schedstat). "
        "The efficiency of a row: its plant-slots per service CPU-second over those of the "
        "table's 1-instance row, both from this run.",
        "",
        f"## A fixed total: {a['plants']} plants split over 1, 2 and 4 instances",
        "",
        "What splitting one fleet over more instances costs.",
        "",
        _HEAD,
    ]
    for k, eff in zip(fixed["rows"], fixed["efficiency"], strict=True):
        lines.append(_row(runs[k], eff))
    if weak is not None:
        shared = [k for k in weak["rows"] if k in fixed["rows"]]
        lines += [
            "",
            f"## A fixed share: {a['plants_per_instance']} plants per instance, 1, 2 and 4 "
            "instances",
            "",
            "How a site grows: an instance added with every "
            f"{a['plants_per_instance']} plants.",
            "",
            _HEAD,
        ]
        for k, eff in zip(weak["rows"], weak["efficiency"], strict=True):
            lines.append(_row(runs[k], eff))
        if shared:
            lines += ["", "A configuration in both tables ("
                      + ", ".join(f"{runs[k]['instances']} instances of "
                                  f"{runs[k]['plants']} plants" for k in shared)
                      + (") is one cluster, measured once." if (a.get("replicates") or 1) == 1
                         else ") is one configuration, its clusters measured once.")]
    keys = list(runs)
    lines += [
        "",
        "## Where the CPU goes",
        "",
        "The same CPU by the instances' rusage (user + system time, /proc/PID/stat, in "
        "clock ticks), and where the service CPU of a plant-slot goes (medians over the "
        "windows): the Python threads (the event loop's, with the slot path, and those the "
        "zenoh binding runs the callbacks on, with their hand-over) and zenoh's own "
        "threads; the instances' wake-ups (voluntary context switches, all "
        "threads) per plant-slot; and the mean number of slots stepped together (one actor "
        "run for them: `wncs_step_batch_size`). Efficiency by rusage: against the 1-instance "
        "row of the same table (fixed total / fixed share).",
        "",
        "| instances | plants | by rusage (µs) | efficiency by rusage | Python threads (µs) | "
        "zenoh threads (µs) | wake-ups per plant-slot | slots stepped together |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for k in keys:
        r = runs[k]
        ro = r["roles_us"]
        mb = r.get("mean_batch")
        effs = [f"{t['rusage_efficiency'][t['rows'].index(k)]:.2f}"
                for t in (fixed, weak) if t is not None and k in t["rows"]]
        lines.append(f"| {r['instances']} | {r['plants']} | {r['rusage_cpu_us']['p50']:.0f} | "
                     f"{' / '.join(effs)} | {ro['loop']:.0f} | {ro['zenoh']:.0f} | "
                     f"{r['wakeups_per_plant_slot']:.2f} | "
                     f"{'–' if mb is None else f'{mb:.1f}'} |")
    idle, roles = c["idle_cpu_us_per_instance_s"], c["idle_roles_us_per_instance_s"]
    # the cost of a plant-slot as a + b / batch, fitted through the clusters: b is what
    # one batch costs whatever its size (the actor's run, the loop's wake-up)
    xs = [1.0 / runs[k]["mean_batch"] for k in keys if runs[k].get("mean_batch")]
    ys = [runs[k]["service_cpu_us"]["p50"] for k in keys if runs[k].get("mean_batch")]
    fit = ""
    if len(xs) >= 2 and max(xs) > min(xs):
        b, a0 = np.polyfit(xs, ys, 1)
        fit = (f" Fitted through the {len(xs)} configurations, a plant-slot costs {a0:.0f} µs plus "
               f"{b:.0f} µs a batch shared by the slots stepped together.")
        if not _primary(a):
            fit += (" The driver sends every plant's uplink at once, and a drain of an "
                    "instance's queue holds what came while it stepped the drain before: "
                    "fewer uplinks when it serves fewer of the plants, and fewer when its "
                    "plants' uplinks are spread over a longer burst of other instances' (a "
                    "fixed share of more instances).")
    goal = ["The issue's goal, efficiency within 10 % of one instance:"]
    if weak is not None:
        goal.append(f"with a fixed share of {a['plants_per_instance']} plants per instance, "
                    f"{_goal(weak, runs)};")
    goal.append(f"with a fixed total of {a['plants']} plants, {_goal(fixed, runs)}.")
    lines += [
        "",
        " ".join(goal) + fit
        + f" An idle instance used {idle:.0f} µs of CPU a second ({roles['loop']:.0f} on its "
        f"Python threads, {roles['zenoh']:.0f} on zenoh's threads; "
        f"{c['idle_wakeups_per_instance_s']:.1f} wake-ups a second). On a machine with "
        f"fewer cores ({os.cpu_count()}) than instances, router and driver, the processes "
        "also take turns on the cores.",
        "",
    ]
    if "by_window" in c:
        lines += _windows_section(c["by_window"], _primary(a))
    return "\n".join(lines)


def _windows_section(by_window: dict, first: float) -> list[str]:
    """Each configuration under every batch window of the run, against the first's."""
    base = by_window[f"{first:g}"]["runs"]
    lines = [
        "## The batch windows side by side",
        "",
        "The same configurations (instance names, plant ids, spread) under each batch window "
        f"of this run, the clusters of all windows taking turns; the ratio is the service "
        f"CPU per plant-slot over that of window {first:g}.",
        "",
        "| window | instances | plants | service CPU per plant-slot (µs) | against window "
        f"{first:g} | slots stepped together | round (ms) | missed |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for w, fig in by_window.items():
        for k, r in fig["runs"].items():
            mb = r.get("mean_batch")
            lines.append(
                f"| {w} | {r['instances']} | {r['plants']} | {r['service_cpu_us']['p50']:.0f} | "
                f"{r['service_cpu_us']['p50'] / base[k]['service_cpu_us']['p50']:.2f} | "
                f"{'–' if mb is None else f'{mb:.1f}'} | {r['round_ms']['p50']:.1f} | "
                f"{r['missed']} |")
    lines.append("")
    for w, fig in by_window.items():
        t = fig["tables"]
        goal = [f"Window {w}, efficiency within 10 % of one instance:"]
        if "fixed_per_instance" in t:
            goal.append(f"with the fixed share, {_goal(t['fixed_per_instance'], fig['runs'])};")
        goal.append(f"with the fixed total, {_goal(t['fixed_total'], fig['runs'])}.")
        lines += [" ".join(goal), ""]
    return lines


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=8, help="plants a cluster")
    p.add_argument("--windows", type=int, default=12, help="windows a cluster")
    p.add_argument("--rounds", type=int, default=20, help="rounds a window")
    p.add_argument("--plants-per-instance", type=int, default=None,
                   help="also clusters of this many plants per instance (1, 2 and 4 times "
                   "it over 1, 2 and 4 instances), as their own table")
    p.add_argument("--policy", default="gca", help="the plants' policy")
    p.add_argument("--batch-window", type=_shares, default=(0.0,),
                   help="the instances' batch window, a share of the plants' slot budget "
                   "(default 0: each drain of the queue is a batch); a comma list runs the "
                   "clusters of each window in the same run, the first's tables the page's, "
                   "the others beside them")
    p.add_argument("--slot-ms", type=float, default=None,
                   help="the plants' slot budget (default: the scenario's)")
    p.add_argument("--replicates", type=int, default=1,
                   help="clusters a configuration, each with processes and a router of its "
                   "own, their windows pooled (what one set of processes happens to cost "
                   "averaged out)")
    p.add_argument("--out", default=None, help="write the report (.md) and .json here")
    a = p.parse_args(argv)
    if a.replicates < 1:
        p.error("--replicates must be at least 1")
    cmd = "python -m benchmarks.scale_out " + " ".join(
        f"--{k.replace('_', '-')} {','.join(f'{x:g}' for x in v) if isinstance(v, tuple) else v}"
        for k, v in vars(a).items() if v is not None)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT,
                            capture_output=True, text=True).stdout.strip() or None
    res = {"command": cmd, "args": vars(a), "commit": commit,
           "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "loadavg": _loadavg(),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
           f"{platform.python_version()}"}
    steal0, t0 = _steal_ms(), time.perf_counter()
    res["clusters"] = run(a.plants, a.windows, a.rounds, a.policy,
                          per_instance=a.plants_per_instance,
                          batch_windows=a.batch_window, slot_ms=a.slot_ms,
                          replicates=a.replicates)
    steal1 = _steal_ms()
    res["loadavg_after"] = _loadavg()
    res["wall_s"] = time.perf_counter() - t0
    res["steal_ms"] = None if steal0 is None or steal1 is None else steal1 - steal0
    text = report(res)
    print(text)
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        from benchmarks.scale_capacity import SECTION

        if out.exists() and SECTION in out.read_text():  # benchmarks.scale_capacity's part
            text = text.rstrip() + "\n\n" + SECTION + out.read_text().split(SECTION, 1)[1]
        out.write_text(text)
        out.with_suffix(".json").write_text(json.dumps(res, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
