"""Service CPU per step of the service code in a directory (another commit's worktree, say),
over HTTP, free-running or paced; the client and the interpreter are this tree's.

    git worktree add /tmp/wt-SHA SHA
    python -m benchmarks.service_cpu_at /tmp/wt-SHA [--conns 16] [--seconds 6] [--reps 3]
        [--paced-ms 10] [--windows 0,0.05 [--out docs/results/batch-window.md]]

Starts ``python -m service`` in that directory (``PYTHONPATH`` = it), creates ``--conns``
gca plants of L5-N5-M5 and drives each over its own keep-alive connection: free-running
(each plant sends its next slot when its reply is in) or, with ``--paced-ms``, one request
a slot per plant with the plants' phases spread evenly over the slot, as ``sim load``
sends them. The bodies are those of ``benchmarks.step_latency``'s free-running client
(CSI from a fixed pool, 80 % of the scheduled packets delivered). Reports the service's
CPU (all its threads, /proc/PID/task/*/schedstat) per answered step in each repetition,
their median, the steps per second and the mean batch (``wncs_step_batch_size``), and
what the plants saw: the round trip's p50 and p99 at the client, the replies'
``timing_us.total`` p99 and the replies with ``deadline_met`` false. Only requests that
every version since the first service answers are used (PUT a plant, /readyz, /metrics,
POST /v1/plants/{id}/step).

``--windows`` starts one service per HTTP batching window (``--batch-window``, a share of
the plant's slot budget; a service that knows the flag) and runs the repetitions
interleaved, every window once in each, so that the windows share the machine's state;
``--out`` writes them as a Markdown page and its JSON.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np

SCENARIO, D, L, SLOT_MS = "L5-N5-M5", 10, 5, 10.0


def _request(port: int, method: bytes, path: bytes, body: bytes = b"") -> tuple[int, bytes]:
    with socket.create_connection(("127.0.0.1", port)) as s:
        s.sendall(b"%s %s HTTP/1.1\r\nHost: b\r\nContent-Type: application/json\r\n"
                  b"Content-Length: %d\r\nConnection: close\r\n\r\n%s"
                  % (method, path, len(body), body))
        data = b""
        while chunk := s.recv(65536):
            data += chunk
    head, _, rest = data.partition(b"\r\n\r\n")
    return int(head.split()[1]), rest


def _cpu_ns(pid: int) -> int:
    total = 0
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{t}/schedstat") as f:
                total += int(f.read().split()[0])
        except (OSError, ValueError, IndexError):
            continue
    return total


def _batches(port: int) -> tuple[float, float]:
    _, text = _request(port, b"GET", b"/metrics")
    total = count = 0.0
    for line in text.decode().splitlines():
        if line.startswith("wncs_step_batch_size_sum"):
            total = float(line.split()[-1])
        elif line.startswith("wncs_step_batch_size_count"):
            count = float(line.split()[-1])
    return total, count


async def _client(port, plant, i, conns, csis, seconds, paced_s, counts, seen):
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    head = (b"POST /v1/plants/%s/step HTTP/1.1\r\nHost: b\r\nContent-Type: application/json\r\n"
            % plant.encode())
    rng = np.random.default_rng(i)
    s, meas, acks = 0, b"", b""
    start = time.perf_counter()
    nxt = start + paced_s * i / conns
    while time.perf_counter() < start + seconds:
        if paced_s:
            dt = nxt - time.perf_counter()
            if dt > 0:
                await asyncio.sleep(dt)
            nxt += paced_s
        body = b'{"slot":%d,"csi":%s,"measurements":[%s],"acks":[%s]}' % (
            s, csis[s % len(csis)], meas, acks)
        s += 1
        t_send = time.perf_counter()
        w.write(b"%sContent-Length: %d\r\n\r\n%s" % (head, len(body), body))
        hdr = await r.readuntil(b"\r\n\r\n")
        if not hdr.startswith(b"HTTP/1.1 200"):
            raise RuntimeError(hdr.decode(errors="replace"))
        k = hdr.lower().index(b"content-length:") + 15
        rep = json.loads(await r.readexactly(int(hdr[k:hdr.index(b"\r\n", k)])))
        seen.append((time.perf_counter() - t_send, rep["timing_us"]["total"],
                     rep["deadline_met"]))
        meas = ",".join(f'{{"sensor":{m},"value":{rng.normal():.6f}}}'
                        for m, c in enumerate(rep["sensor_channels"])
                        if c is not None and rng.random() < .8).encode()
        acks = ",".join(str(n) for n, c in enumerate(rep["actuator_channels"])
                        if c is not None and rng.random() < .8).encode()
    counts[i] = s
    w.close()


def _start(tree: str, port: int, flags: list[str]) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=tree, OPENBLAS_NUM_THREADS="1")
    proc = subprocess.Popen([sys.executable, "-m", "service", "--port", str(port),
                             "--log-level", "warning", *flags], cwd=tree, env=env)
    for _ in range(3000):
        try:
            if _request(port, b"GET", b"/readyz")[0] == 200:
                return proc
        except OSError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError(f"the service in {tree} did not get ready")


def _stop(proc: subprocess.Popen) -> None:
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(30)
    except subprocess.TimeoutExpired:
        proc.kill()


def _csis() -> list[bytes]:
    rng = np.random.default_rng(2)
    return [json.dumps((10.0 ** rng.uniform(-9, -1, size=(D, L))).tolist()).encode()
            for _ in range(64)]


def _rep(proc, port, tag, conns, csis, seconds, paced_ms) -> dict:
    """One repetition: ``conns`` fresh plants driven for ``seconds``."""
    ids = [f"cpu{tag}x{i}" for i in range(conns)]
    spec = json.dumps({"scenario": SCENARIO, "policy": "gca", "seed": 0}).encode()
    for pid in ids:
        st, body = _request(port, b"PUT", b"/v1/plants/" + pid.encode(), spec)
        if st not in (200, 201):
            raise RuntimeError(f"PUT {pid}: {st} {body[:200]!r}")
    counts = [0] * conns
    seen: list = []
    b0, c0, t0 = _batches(port), _cpu_ns(proc.pid), time.perf_counter()

    async def main():
        await asyncio.gather(*(
            _client(port, pid, i, conns, csis, seconds, (paced_ms or 0.0) / 1e3, counts,
                    seen) for i, pid in enumerate(ids)))

    asyncio.run(main())
    wall, c1, b1 = time.perf_counter() - t0, _cpu_ns(proc.pid), _batches(port)
    steps = sum(counts)
    rtt = np.array([x[0] for x in seen]) * 1e6
    total = np.array([x[1] for x in seen], dtype=float)
    return {"cpu_us_per_step": (c1 - c0) / steps / 1e3,
            "steps_per_s": steps / wall,
            "mean_batch": (b1[0] - b0[0]) / max(b1[1] - b0[1], 1.0),
            "rtt_p50_us": float(np.percentile(rtt, 50)),
            "rtt_p99_us": float(np.percentile(rtt, 99)),
            "total_p99_us": float(np.percentile(total, 99)),
            "missed": sum(1 for x in seen if not x[2]), "replies": len(seen)}


def measure(tree: str, port: int, conns: int, seconds: float, reps: int,
            paced_ms: float | None) -> dict:
    proc = _start(tree, port, [])
    try:
        csis = _csis()
        runs = [_rep(proc, port, rep, conns, csis, seconds, paced_ms) for rep in range(reps)]
    finally:
        _stop(proc)
    cpu = [r["cpu_us_per_step"] for r in runs]
    return {"tree": tree, "conns": conns, "paced_ms": paced_ms, "runs": runs,
            "cpu_us_per_step_median": float(np.median(cpu))}


def measure_windows(tree: str, port: int, conns: int, seconds: float, reps: int,
                    paced_ms: float | None, windows: list[float]) -> dict:
    """Every window's service started at once, the repetitions interleaved (window after
    window in each, the order turned in every other), one result per window."""
    procs = []
    try:
        for k, w in enumerate(windows):
            procs.append(_start(tree, port + k, ["--batch-window", repr(w)]))
        csis = _csis()
        runs: list[list] = [[] for _ in windows]
        for rep in range(reps):
            order = list(range(len(windows)))
            for k in (order if rep % 2 == 0 else order[::-1]):
                runs[k].append(_rep(procs[k], port + k, rep, conns, csis, seconds, paced_ms))
    finally:
        for proc in procs:
            _stop(proc)
    out = []
    for w, rs in zip(windows, runs, strict=True):
        row = {"window": w, "runs": rs}
        for key in ("cpu_us_per_step", "steps_per_s", "mean_batch", "rtt_p50_us",
                    "rtt_p99_us", "total_p99_us"):
            row[key] = float(np.median([r[key] for r in rs]))
        row["missed"] = sum(r["missed"] for r in rs)
        row["replies"] = sum(r["replies"] for r in rs)
        out.append(row)
    return {"tree": tree, "conns": conns, "paced_ms": paced_ms, "seconds": seconds,
            "reps": reps, "windows": out}


def markdown(results: list[dict], command: str) -> str:
    """The page of one or more ``measure_windows`` results."""
    when = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip() or "unknown"
    load = os.getloadavg()
    lines = [
        "# HTTP batching window: service CPU per step under paced load", "",
        f"Written by `benchmarks/service_cpu_at.py` on {when} (commit {commit}, load "
        f"average {load[0]:.1f} when it ended):", "", "    " + command, "",
    ]
    lines += textwrap.wrap(
        "Each window's service (`--batch-window`, a share of the plant's slot budget) runs "
        "beside the others; the repetitions are interleaved, every window once in each, "
        "so the ratios between windows are what the run measures. Each plant sends one "
        "request a slot, the plants' phases spread evenly over the slot (as `sim load`); "
        "L5-N5-M5, policy `gca`, fresh plants every repetition. CPU: the service's threads "
        "per answered step; the round trip is the client's; `total` is the replies' "
        "`timing_us.total` (from receipt, what `deadline_met` counts against the plants' "
        "10 ms budget). Medians over the repetitions, the misses summed.", width=90)
    lines.append("")
    for res in results:
        base = res["windows"][0]["cpu_us_per_step"]
        lines += [
            f"## {res['conns']} plants paced at {res['paced_ms']:g} ms "
            f"({res['reps']} × {res['seconds']:g} s a window)", "",
            "| window (share of the budget) | wait at most (µs) | service CPU µs a step | "
            "vs window 0 | mean batch | steps/s | round trip p50 / p99 µs | "
            "total p99 µs | replies late |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for row in res["windows"]:
            cpus = ", ".join(f"{r['cpu_us_per_step']:.0f}" for r in row["runs"])
            lines.append(
                f"| {row['window']:g} | {min(row['window'] * SLOT_MS * 1e3, 5000):.0f} | "
                f"{row['cpu_us_per_step']:.0f} ({cpus}) | "
                f"{row['cpu_us_per_step'] / base:.2f} | {row['mean_batch']:.2f} | "
                f"{row['steps_per_s']:.0f} | {row['rtt_p50_us']:.0f} / "
                f"{row['rtt_p99_us']:.0f} | {row['total_p99_us']:.0f} | "
                f"{row['missed']} of {row['replies']} |")
        lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("tree", help="the directory whose service code runs")
    p.add_argument("--port", type=int, default=8415)
    p.add_argument("--conns", type=int, default=16)
    p.add_argument("--seconds", type=float, default=6.0)
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--paced-ms", type=float, default=None)
    p.add_argument("--windows", help="HTTP batching windows to compare, comma-separated "
                   "shares of the slot budget (one service each, runs interleaved)")
    p.add_argument("--conns-list", help="with --windows: several plant counts, "
                   "comma-separated, one after the other (overrides --conns)")
    p.add_argument("--out", help="with --windows: write the Markdown page here (and the "
                   "figures as JSON beside it)")
    a = p.parse_args(argv)
    if not a.windows:
        print(json.dumps(measure(a.tree, a.port, a.conns, a.seconds, a.reps, a.paced_ms)))
        return 0
    windows = [float(x) for x in a.windows.split(",")]
    conns = [int(x) for x in a.conns_list.split(",")] if a.conns_list else [a.conns]
    results = []
    for n in conns:
        results.append(measure_windows(a.tree, a.port, n, a.seconds, a.reps, a.paced_ms,
                                       windows))
        print(json.dumps(results[-1]), flush=True)
    if a.out:
        command = "python -m benchmarks.service_cpu_at " + " ".join(
            x for x in (argv if argv is not None else sys.argv[1:]) if x)
        with open(a.out, "w") as f:
            f.write(markdown(results, command) + "\n")
        with open(os.path.splitext(a.out)[0] + ".json", "w") as f:
            json.dump({"command": command, "results": results}, f, indent=1)
            f.write("\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
