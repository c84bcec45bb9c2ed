"""Loss rates estimated by the service at PUT: how long, and what it costs the other plants.

(a) The time of one estimation (``wncs.calibration.loss_rates``, sa_aoi, 50 episodes of
    100 slots) at L5-N5-M5 and L20-N20-M20: in this process, all episodes side by side
    without pauses (what ``python -m sim loss-rates`` runs); as the service's
    :class:`service.runtime.Calibrator` runs it (in its child process at nice 19, started
    before the timing); and as the Calibrator runs it where it has no child process (on a
    thread, groups of episodes with a pause between steps).
(b) The in-process step of another plant (``PlantController.step``, L20-N20-M20,
    sa_aoi+sa_lqr) paced at one request per millisecond: idle, and beside L20-N20-M20
    estimations back to back in each of those three ways; all in the same run, their
    medians and p99 and the ratios against idle.

    python benchmarks/calibration_load.py [--seconds 4] [--out docs/results/calibration-load.md]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import threading
import time
from pathlib import Path

import numpy as np

from service.controller import Plants
from service.metrics import Metrics
from service.runtime import Calibrator, ModelStore
from service.schemas import PlantConfig, StepRequest
from wncs.calibration import loss_rates
from wncs.scenario import load

ROOT = Path(__file__).resolve().parents[1]


def pct(v, q):
    return float(np.percentile(np.asarray(v), q))


def estimation_times(name: str, repeats: int) -> dict:
    sc = load(ROOT / "scenarios" / f"{name}.json")
    out = {"scenario": name, "repeats": repeats}
    ways = {"plain_s": lambda: loss_rates(sc, "sa_aoi"),
            "process_s": lambda: Calibrator().rates(sc, "sa_aoi"),
            "thread_s": lambda: Calibrator(processes=False).rates(sc, "sa_aoi")}
    for key, fn in ways.items():
        ts = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t0)
        out[key] = float(np.median(ts))
    return out


def _plant():
    plants = Plants(scenarios_dir=ROOT / "scenarios", models_dir=ROOT / "models",
                    model_default="gca-{scenario}.onnx", loss_rates_file="loss_rates.json",
                    models=ModelStore(1), metrics=Metrics())
    return plants.put("p", PlantConfig(scenario="L20-N20-M20", policy="sa_aoi+sa_lqr"))


def _steps(ctl, seconds: float, rng) -> list[float]:
    """Step times (µs) of ``ctl``, one request a millisecond for ``seconds``."""
    sc = ctl.sc
    out, rep, s = [], None, 0
    t_end = time.perf_counter() + seconds
    while time.perf_counter() < t_end:
        if s % 100 == 0:
            ctl.reset()
            rep = None
        meas = [] if rep is None else [
            {"sensor": m, "value": float(rng.normal())}
            for m, c in enumerate(rep["sensor_channels"]) if c is not None]
        acks = [] if rep is None else [
            n for n, c in enumerate(rep["actuator_channels"]) if c is not None]
        raw = json.dumps({"slot": s % 100, "csi": (10.0 ** rng.integers(-9, -2, (sc.D, sc.L)))
                          .tolist(), "measurements": meas, "acks": acks}).encode()
        req = StepRequest.model_validate_json(raw)
        t0 = time.perf_counter_ns()
        body, _ = ctl.step(req, raw)
        out.append((time.perf_counter_ns() - t0) / 1e3)
        rep = json.loads(body)
        s += 1
        time.sleep(1e-3)
    return out


def disturbance(seconds: float) -> dict:
    ctl = _plant()
    sc20 = load(ROOT / "scenarios" / "L20-N20-M20.json")
    rng = np.random.default_rng(0)
    _steps(ctl, 0.5, rng)  # warm-up
    rows = {}
    for mode in ("idle", "child process", "thread, paced", "thread, no pauses"):
        stop = threading.Event()
        runs = []

        def work(mode=mode, stop=stop, runs=runs):
            while not stop.is_set():
                t0 = time.perf_counter()
                if mode == "child process":
                    Calibrator().rates(sc20, "sa_aoi")
                elif mode == "thread, paced":
                    Calibrator(processes=False).rates(sc20, "sa_aoi")
                else:
                    loss_rates(sc20, "sa_aoi")
                runs.append(time.perf_counter() - t0)

        th = None
        if mode != "idle":
            th = threading.Thread(target=work, daemon=True)
            th.start()
            time.sleep(0.05)
        v = _steps(ctl, seconds, rng)
        if th is not None:
            stop.set()
            th.join()
        rows[mode] = {"n": len(v), "p50_us": pct(v, 50), "p99_us": pct(v, 99),
                      "max_us": float(max(v)), "estimations": len(runs)}
    for mode in rows:
        rows[mode]["p50_ratio"] = rows[mode]["p50_us"] / rows["idle"]["p50_us"]
        rows[mode]["p99_ratio"] = rows[mode]["p99_us"] / rows["idle"]["p99_us"]
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", type=Path, default=ROOT / "docs/results/calibration-load.md")
    args = ap.parse_args(argv)
    load0 = os.getloadavg()[0]
    Calibrator().rates(load(ROOT / "scenarios" / "L4-N5-M6.json"), "round_robin")  # start it
    times = [estimation_times(n, args.repeats) for n in ("L5-N5-M5", "L20-N20-M20")]
    dist = disturbance(args.seconds)
    load1 = os.getloadavg()[0]
    lines = [
        "# Loss rates estimated at PUT", "",
        f"Command: `python benchmarks/calibration_load.py --seconds {args.seconds:g} "
        f"--repeats {args.repeats}`; {platform.machine()}, Python "
        f"{platform.python_version()}, {os.cpu_count()} cores, load average "
        f"{load0:.1f} at the start and {load1:.1f} at the end (other work shared the "
        "machine: idle figures are not those of an idle machine).", "",
        "(a) One estimation of sa_aoi's loss rates (50 episodes × 100 slots), median of "
        f"{args.repeats}:", "",
        "| scenario | here, all episodes at once | the Calibrator's child process (nice 19) "
        "| the Calibrator on a thread (paced) |",
        "|---|---:|---:|---:|",
    ]
    for t in times:
        lines.append(f"| {t['scenario']} | {t['plain_s']:.2f} s | {t['process_s']:.2f} s | "
                     f"{t['thread_s']:.2f} s |")
    lines += [
        "", "(b) Step of another plant (L20-N20-M20, sa_aoi+sa_lqr, in-process "
        "`PlantController.step`, one request a millisecond) while L20-N20-M20 "
        "estimations run back to back:", "",
        "| beside | steps | p50 µs | p99 µs | max µs | p50 / idle | p99 / idle |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for mode, r in dist.items():
        lines.append(f"| {mode} | {r['n']} | {r['p50_us']:.0f} | {r['p99_us']:.0f} | "
                     f"{r['max_us']:.0f} | {r['p50_ratio']:.2f} | {r['p99_ratio']:.2f} |")
    text = "\n".join(lines) + "\n"
    args.out.write_text(text)
    args.out.with_suffix(".json").write_text(
        json.dumps({"estimation": times, "steps": dist, "load": [load0, load1]}, indent=1)
        + "\n")
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
