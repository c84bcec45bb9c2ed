"""zenoh aggregated frames against per-device messages, and binary against JSON: one run.

    python benchmarks/zenoh_frames.py [--plants 8] [--windows 30] [--rounds 20]
        [--out docs/results/zenoh-frames.md]

Every figure comes from the same run, with the policy ``gca`` (the shipped actors).

(a) Codec: µs per message to encode and to decode, median and p99, at L5-N5-M5 and
    L20-N20-M20, over the bodies and replies of a 200-slot in-process episode. Uplink:
    the client writes the body (``json.dumps``, or ``encode_uplink``), the service reads
    it (``StepRequest.model_validate_json`` as HTTP does, or the binary layout into the
    same request). Downlink: the service writes nothing more for JSON (the controller's
    reply bytes go out as they are) and ``encode_downlink(json.loads(reply))`` for
    binary; the client reads it (``json.loads``, or ``decode_downlink``).
(b) In-process, per plant-slot, batches of ``--plants`` plants at L5-N5-M5: the
    controller's ``step_batch`` alone (requests parsed beforehand), against the front's
    whole drain (``ZenohFront._drain``: parsing, slot bookkeeping, ``step_batch``,
    writing what it publishes; the zenoh publish itself stubbed) of the same slot in
    each form. Thread CPU time.
(c) A service process (``python -m service --zenoh``), ``--plants`` plants in each form,
    stepped in lock-step rounds (every plant's slot sent, then every reply awaited), the
    three forms taking turns window by window (``--rounds`` rounds a window, so that all
    see the same machine). The service's CPU in a window (the sum of its threads'
    run time, /proc/PID/task/*/schedstat, ns) over its plant-slots is one sample; the
    median and p99 are over the windows of a form. Beside it: the in-service time the
    replies report (``timing_us.total``, from the zenoh callback to the reply written)
    and the client's round trip of a round. Loopback, one machine: the client's work
    competes for the same cores.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
from prometheus_client.parser import text_string_to_metric_families

from service.app import build_services
from service.config import Settings
from service.controller import step_batch
from service.runtime import GCAPolicy
from service.schemas import PlantConfig, StepRequest
from service.zenoh_frames import (
    DOWNLINK_BINARY,
    UPLINK_BINARY,
    decode_downlink,
    encode_downlink,
    encode_uplink,
)
from service.zenoh_front import ZenohFront, _request
from sim.env import EVAL, PlantRadio
from sim.harness import parse_reply, play_slot
from sim.paths import scenario_path
from sim.service_proc import ServiceProcess, free_port
from sim.transports import HttpTransport, ZenohTransport
from wncs.scenario import load

ROOT = Path(__file__).resolve().parents[1]
FORMS = (("per-device", "json"), ("aggregated", "json"), ("aggregated", "binary"))
LABEL = {FORMS[0]: "per-device (JSON)", FORMS[1]: "aggregated JSON",
         FORMS[2]: "aggregated binary"}


def stats(a) -> dict:
    a = np.asarray(a, dtype=float)
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "n": int(a.size)}


class Loop:
    """``n`` plants and their radios, stepped by whatever answers their bodies."""

    def __init__(self, sc, n: int, seed: int = 0):
        self.sc = sc
        self.radio = PlantRadio(sc, n)
        self.radio.reset(seed, np.arange(n), EVAL)
        self.meas = [[] for _ in range(n)]
        self.acks = [[] for _ in range(n)]
        self.s = 0

    def bodies(self) -> list[dict]:
        return [{"slot": self.s, "csi": G.tolist(), "measurements": m, "acks": a}
                for G, m, a in zip(self.radio.csi, self.meas, self.acks, strict=True)]

    def close(self, replies: list[dict]) -> None:
        sc = self.sc
        D = np.zeros((len(replies), sc.D, sc.L), dtype=bool)
        u = np.zeros((len(replies), sc.N))
        for i, rep in enumerate(replies):
            D[i], u[i], _ = parse_reply(rep, self.s, sc)
        u_rx, self.meas, self.acks = play_slot(self.radio, D, u)
        self.radio.advance(u_rx)
        self.s += 1


def gca_services(prefix: str, name: str, n: int):
    svc = build_services(Settings())
    for i in range(n):
        svc.plants.put(f"{prefix}{i}", PlantConfig(scenario=name, policy="gca"))
    ctl = svc.plants.get(f"{prefix}0")
    if not isinstance(ctl.policy, GCAPolicy):
        raise RuntimeError(f"gca did not load its actor for {name}")
    return svc


# --------------------------------------------------------------------------- (a) codecs
def codec(name: str, slots: int = 200, repeats: int = 5) -> dict:
    sc = load(scenario_path(name))
    svc = gca_services("c", name, 1)
    ctl = svc.plants.get("c0")
    loop = Loop(sc, 1)
    pairs = []
    for _ in range(slots):
        body = loop.bodies()[0]
        raw = json.dumps(body).encode()
        reply, _ = ctl.step(StepRequest.model_validate_json(raw), raw)
        loop.close([json.loads(reply)])
        pairs.append((body, reply))
    t = time.perf_counter_ns
    rows = {k: {"encode": [], "decode": [], "bytes": []}
            for k in ("uplink JSON", "uplink binary", "downlink JSON", "downlink binary")}
    for _ in range(repeats):
        for body, reply in pairs:
            t0 = t()
            text = json.dumps(body).encode()
            t1 = t()
            _request(text, False)
            t2 = t()
            frame = encode_uplink(body["slot"], body["csi"], body["measurements"], body["acks"])
            t3 = t()
            _request(frame, True)
            t4 = t()
            json.loads(reply)
            t5 = t()
            down = encode_downlink(json.loads(reply))
            t6 = t()
            decode_downlink(down)
            t7 = t()
            for k, e, d, size in (("uplink JSON", t1 - t0, t2 - t1, len(text)),
                                  ("uplink binary", t3 - t2, t4 - t3, len(frame)),
                                  ("downlink JSON", 0, t5 - t4, len(reply)),
                                  ("downlink binary", t6 - t5, t7 - t6, len(down))):
                r = rows[k]
                r["encode"].append(e / 1e3)
                r["decode"].append(d / 1e3)
                r["bytes"].append(size)
    out = {}
    for k, r in rows.items():
        both = np.asarray(r["encode"]) + np.asarray(r["decode"])
        out[k] = {"encode_us": stats(r["encode"]), "decode_us": stats(r["decode"]),
                  "total_us": stats(both), "bytes": float(np.mean(r["bytes"]))}
    return out


# --------------------------------------------------------------------------- (b) in-process
def _items(form, prefix, bodies, t_ns) -> list:
    items = []
    for i, b in enumerate(bodies):
        p, s = f"{prefix}{i}", b["slot"]
        if form[0] == "per-device":
            items += [("sample", f"wncs/{p}/sensor/{m['sensor']}",
                       json.dumps({"slot": s - 1, "value": m["value"]}).encode(), None, t_ns)
                      for m in b["measurements"]]
            items += [("sample", f"wncs/{p}/ack/{n}", json.dumps({"slot": s - 1}).encode(),
                       None, t_ns) for n in b["acks"]]
            items.append(("sample", f"wncs/{p}/csi",
                          json.dumps({"slot": s, "csi": b["csi"]}).encode(), None, t_ns))
        elif form[1] == "binary":
            items.append(("sample", f"wncs/{p}/uplink", encode_uplink(
                s, b["csi"], b["measurements"], b["acks"]), UPLINK_BINARY, t_ns))
        else:
            items.append(("sample", f"wncs/{p}/uplink", json.dumps(b).encode(),
                          "application/json", t_ns))
    return items


def in_process(n: int, rounds: int, name: str = "L5-N5-M5") -> dict:
    sc = load(scenario_path(name))
    ref = gca_services("r", name, n)
    ref_ctls = [ref.plants.get(f"r{i}") for i in range(n)]
    ref_loop = Loop(sc, n)
    fronts = {}
    for k, form in enumerate(FORMS):
        svc = gca_services(f"f{k}_", name, n)
        fr = ZenohFront(svc.settings.zenoh, svc)
        got = []
        fr._publish = lambda key, payload, encoding=None, got=got: got.append(
            (key, payload, encoding))
        fronts[form] = (fr, got, Loop(sc, n), f"f{k}_")
    alone = gca_services("a", name, n)
    alone_ctls = [alone.plants.get(f"a{i}") for i in range(n)]
    alone_loop = Loop(sc, n)
    cpu = time.thread_time_ns
    out = {"step_batch, one plant at a time": [], "step_batch": []} | {LABEL[f]: []
                                                                       for f in FORMS}
    for r in range(rounds):
        bodies = ref_loop.bodies()
        raws = [json.dumps(b).encode() for b in bodies]
        reqs = [StepRequest.model_validate_json(x) for x in raws]
        t0 = cpu()
        res = step_batch([(c, q, x, time.perf_counter_ns())
                          for c, q, x in zip(ref_ctls, reqs, raws, strict=True)])
        t1 = cpu()
        ref_loop.close([json.loads(b) for b, _ in res])
        if r:  # the first round builds what the plants keep
            out["step_batch"].append((t1 - t0) / n / 1e3)
        got_alone = []
        for c, b in zip(alone_ctls, alone_loop.bodies(), strict=True):
            x = json.dumps(b).encode()
            q = StepRequest.model_validate_json(x)
            t0 = cpu()
            (body, _), = step_batch([(c, q, x, time.perf_counter_ns())])
            t1 = cpu()
            got_alone.append(json.loads(body))
            if r:
                out["step_batch, one plant at a time"].append((t1 - t0) / 1e3)
        alone_loop.close(got_alone)
        for form, (fr, got, loop, prefix) in fronts.items():
            items = _items(form, prefix, loop.bodies(), time.perf_counter_ns())
            got.clear()
            t0 = cpu()
            fr._drain(items)
            t1 = cpu()
            if r:
                out[LABEL[form]].append((t1 - t0) / n / 1e3)
            replies = {}
            for key, payload, enc in got:
                plant, what = key.split("/")[1], key.split("/")[2]
                if what in ("schedule", "downlink"):
                    replies[plant] = (decode_downlink(payload) if enc is not None
                                      and str(enc) == DOWNLINK_BINARY else json.loads(payload))
            loop.close([replies[f"{prefix}{i}"] for i in range(n)])
    return {k: stats(v) for k, v in out.items()}


# --------------------------------------------------------------------------- (c) over zenoh
def service_threads_ns(pid: int) -> dict[str, int]:
    """Run time (ns) of a process's threads so far, summed by thread name."""
    out: dict[str, int] = {}
    for t in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{t}/schedstat") as f:
                ns = int(f.read().split()[0])
            with open(f"/proc/{pid}/task/{t}/comm") as f:
                name = f.read().strip()
        except (OSError, ValueError, IndexError):  # a thread that just ended
            continue
        out[name] = out.get(name, 0) + ns
    return out


def over_zenoh(n: int, windows: int, rounds: int, name: str = "L5-N5-M5") -> dict:
    sc = load(scenario_path(name))
    zport = free_port()
    endpoint = f"tcp/127.0.0.1:{zport}"
    res = {LABEL[f]: {"cpu": [], "in_service": [], "round_ms": [], "missed": 0,
                      "batches": [0.0, 0.0], "threads": {}} for f in FORMS}
    with ServiceProcess(free_port(), ["--zenoh", "--listen", endpoint],
                        env={"WNCS_LOG_LEVEL": "warning"}) as svc:
        drives = []
        for k, form in enumerate(FORMS):
            tr = ZenohTransport(endpoint, create_url=svc.url, frames=form[0],
                                encoding=form[1])
            ids = [f"z{k}_{i}" for i in range(n)]
            for pid in ids:
                tr.create(pid, {"scenario": sc.name, "policy": "gca", "seed": 0}, sc.M, sc.N,
                          settle_s=0.0)
            drives.append((form, tr, ids, Loop(sc, n)))
        time.sleep(0.5)  # the declarations reach the service

        metrics = HttpTransport(svc.url)

        def batches() -> tuple[float, float]:
            """(step requests stepped, batches) of the service so far."""
            fam = {s.name: s.value for f in text_string_to_metric_families(
                metrics.metrics_text()) for s in f.samples}
            return fam["wncs_step_batch_size_sum"], fam["wncs_step_batch_size_count"]

        def window(form, tr, ids, loop, record):
            r = res[LABEL[form]]
            b0 = batches() if record else (0.0, 0.0)
            c0 = service_threads_ns(svc.proc.pid)
            for _ in range(rounds):
                t0 = time.perf_counter()
                bodies = loop.bodies()
                for pid, body in zip(ids, bodies, strict=True):
                    tr.send(pid, body)
                replies = []
                for pid in ids:
                    try:
                        replies.append(tr.receive(pid, loop.s, 2.0))
                    except Exception:  # a lost reply: nobody sends in that slot
                        r["missed"] += record
                        replies.append({"slot": loop.s, "sensor_channels": [None] * sc.M,
                                        "actuator_channels": [None] * sc.N, "commands": []})
                if record:
                    r["round_ms"].append((time.perf_counter() - t0) * 1e3)
                    r["in_service"] += [rep["timing_us"]["total"] for rep in replies
                                        if "timing_us" in rep]
                loop.close(replies)
            if record:
                c1 = service_threads_ns(svc.proc.pid)
                per = {k: (v - c0.get(k, 0)) / (rounds * n) / 1e3 for k, v in c1.items()}
                r["cpu"].append(sum(per.values()))
                for k, v in per.items():
                    r["threads"].setdefault(k, []).append(v)
                b1 = batches()
                r["batches"][0] += b1[0] - b0[0]
                r["batches"][1] += b1[1] - b0[1]

        for form, tr, ids, loop in drives:  # warm-up: the plants' first slots, the caches
            window(form, tr, ids, loop, False)
        for w in range(windows):
            for form, tr, ids, loop in drives[w % 3:] + drives[:w % 3]:
                window(form, tr, ids, loop, True)
        drops = drives[0][1].drops([pid for _, _, ids, _ in drives for pid in ids])
        for _, tr, _, _ in drives:
            tr.close()
    out = {}
    for k, r in res.items():
        out[k] = {"service_cpu_us": stats(r["cpu"]), "in_service_us": stats(r["in_service"]),
                  "round_ms": stats(r["round_ms"]), "missed": r["missed"],
                  "mean_batch": r["batches"][0] / max(r["batches"][1], 1.0),
                  "threads_us": {k: float(np.median(v)) for k, v in r["threads"].items()}}
    out["dropped"] = drops
    return out


# --------------------------------------------------------------------------- report
def report(res: dict) -> str:
    a = res["args"]
    lines = ["# zenoh aggregated frames, per-device messages, JSON and binary", "",
             f"Command: `{res['command']}`", "", res["machine"] + ", one run; policy `gca` "
             "(the shipped actors). Medians and p99; ratios against the JSON form of the "
             "same run.", "",
             "## (a) Codec, µs per message", "",
             "Uplink: the client's encode, the service's decode into the step request. "
             "Downlink: the service's encode (JSON: none, the controller's reply bytes go "
             "out as written), the client's decode.", "",
             "| scenario | message | bytes | encode p50 | decode p50 | encode + decode p50 | "
             "p99 | × JSON |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for name, rows in res["codec"].items():
        for k, r in rows.items():
            base = rows[k.replace("binary", "JSON")]["total_us"]["p50"]
            lines.append(f"| {name} | {k} | {r['bytes']:.0f} | {r['encode_us']['p50']:.1f} | "
                         f"{r['decode_us']['p50']:.1f} | {r['total_us']['p50']:.1f} | "
                         f"{r['total_us']['p99']:.1f} | "
                         f"{r['total_us']['p50'] / base if base else float('nan'):.2f} |")
    b = res["in_process"]
    lines += ["", f"## (b) In-process, µs of thread CPU per plant-slot (L5-N5-M5, batches of "
              f"{a['plants']})", "",
              "`step_batch` alone: the controller (requests parsed beforehand), the batch "
              "of all plants, and each plant alone (a batch of one). The forms: "
              "the front's whole drain of the slot (parse, slot bookkeeping, `step_batch`, "
              "the payloads it publishes written; the zenoh publish stubbed).", "",
              "| work | p50 | p99 | p50 − step_batch |", "|---|---:|---:|---:|"]
    sb = b["step_batch"]["p50"]
    for k, r in b.items():
        diff = "" if k.startswith("step_batch") else f"{r['p50'] - sb:.0f}"
        lines.append(f"| {k} | {r['p50']:.0f} | {r['p99']:.0f} | {diff} |")
    z = res["zenoh"]
    lines += ["", f"## (c) Service CPU per plant-slot over zenoh (L5-N5-M5, {a['plants']} "
              f"plants a form, lock-step rounds, {a['windows']} windows of {a['rounds']} "
              "rounds a form, the forms taking turns)", "",
              "Mean batch: the plants stepped together by one drain of the front's queue "
              "(one actor run), from `wncs_step_batch_size`.", "",
              "| form | service CPU µs p50 | p99 | × per-device | mean batch | in-service µs "
              "p50 | p99 | round ms p50 | p99 | missed |",
              "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|"]
    base = z[LABEL[FORMS[0]]]["service_cpu_us"]["p50"]
    for f in FORMS:
        r = z[LABEL[f]]
        lines.append(f"| {LABEL[f]} | {r['service_cpu_us']['p50']:.0f} | "
                     f"{r['service_cpu_us']['p99']:.0f} | "
                     f"{r['service_cpu_us']['p50'] / base:.2f} | {r['mean_batch']:.1f} | "
                     f"{r['in_service_us']['p50']:.0f} | {r['in_service_us']['p99']:.0f} | "
                     f"{r['round_ms']['p50']:.2f} | {r['round_ms']['p99']:.2f} | "
                     f"{r['missed']} |")
    lines += ["", f"Dropped by the service during (c): {z['dropped'] or 'none'}.", "",
              "Where the service's CPU goes: µs per plant-slot by thread (median over the "
              "windows; the Python thread runs the event loop, the front and the "
              "controllers, the others are zenoh's runtime and onnxruntime's).", ""]
    names = sorted({k for f in FORMS for k in z[LABEL[f]]["threads_us"]},
                   key=lambda k: -z[LABEL[FORMS[0]]]["threads_us"].get(k, 0.0))
    names = [k for k in names if max(z[LABEL[f]]["threads_us"].get(k, 0.0) for f in FORMS)
             >= 1.0]
    lines += ["| thread | " + " | ".join(LABEL[f] for f in FORMS) + " |",
              "|---|" + "---:|" * len(FORMS)]
    for k in names:
        lines.append(f"| {k} | " + " | ".join(
            f"{z[LABEL[f]]['threads_us'].get(k, 0.0):.0f}" for f in FORMS) + " |")
    lines.append("")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--plants", type=int, default=8, help="plants a form (a batch)")
    p.add_argument("--windows", type=int, default=30, help="(c) windows a form")
    p.add_argument("--rounds", type=int, default=20, help="(c) rounds a window")
    p.add_argument("--inproc-rounds", type=int, default=300, help="(b) rounds")
    p.add_argument("--out", default=None, help="write the report (.md) and .json here")
    a = p.parse_args(argv)
    cmd = "python benchmarks/zenoh_frames.py " + " ".join(
        f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if v is not None)
    res = {"command": cmd, "args": vars(a),
           "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
           f"{platform.python_version()}"}
    res["codec"] = {name: codec(name) for name in ("L5-N5-M5", "L20-N20-M20")}
    print(json.dumps(res["codec"]), flush=True)
    res["in_process"] = in_process(a.plants, a.inproc_rounds)
    print(json.dumps(res["in_process"]), flush=True)
    res["zenoh"] = over_zenoh(a.plants, a.windows, a.rounds)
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
