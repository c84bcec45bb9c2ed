"""Step latency of the edge controller; writes docs/results/step-latency.md.

(a) the in-process step (controller.step: estimator + policy + matching and the
    bookkeeping around them) at L5-N5-M5 and L20-N20-M20, beside the floors of its
    parts (wncs.estimator.LoopFilter.step, the onnxruntime actor, wncs.matching.assign) measured
    in the same run;
(b) POST /step over loopback, one keep-alive connection, sequential;
(c) steps/s with 16 concurrent keep-alive connections (one plant each) from a lean
    asyncio client whose CPU time is reported beside;
(d) the zenoh queryable ``wncs/{plant}/step`` round trip.

The actor is the shipped one (``models/gca-<scenario>.onnx``), or with
``--actor synthetic`` a GCA-shaped network with random weights (two branches, hidden
300, 200, 100 with LayerNorm, the cascade; no AoI or κ̂ inputs), written with the
``onnx`` helper API.

    python benchmarks/step_latency.py [--quick] [--actor shipped|synthetic]
        [--out docs/results/step-latency.md]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.controller import Plants, step_batch  # noqa: E402
from service.metrics import Metrics  # noqa: E402
from service.runtime import GCAPolicy, ModelStore  # noqa: E402
from service.schemas import PlantConfig, StepRequest  # noqa: E402
from sim.load import cpu_seconds  # noqa: E402
from sim.transports import ZenohAuth, add_zenoh_options, zenoh_config  # noqa: E402
from wncs import estimator  # noqa: E402
from wncs.mappings import success_weights  # noqa: E402
from wncs.matching import assign  # noqa: E402
from wncs.policies import Observation  # noqa: E402
from wncs.scenario import load  # noqa: E402

HIDDEN = (300, 200, 100)


# --------------------------------------------------------------------------- the actor


def gca_shaped_actor(path: Path, sc, seed: int = 0) -> None:
    """A random-weight actor with the GCA architecture and the SPEC §3 interface."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    rng = np.random.default_rng(seed)
    K, N, Dn, L = sc.K, sc.N, sc.D, sc.L
    S = K + K * K + N + Dn * L
    inits, nodes = [], []

    def const(name, arr):
        inits.append(numpy_helper.from_array(np.asarray(arr, dtype=np.float32), name))
        return name

    def i64(name, arr):
        inits.append(numpy_helper.from_array(np.asarray(arr, dtype=np.int64), name))
        return name

    def mlp(prefix, x, n_in, n_out, final):
        for i, h in enumerate(HIDDEN):
            w = const(f"{prefix}W{i}", rng.normal(0, 1 / np.sqrt(n_in), (n_in, h)))
            b = const(f"{prefix}b{i}", np.zeros(h))
            g = const(f"{prefix}g{i}", np.ones(h))
            be = const(f"{prefix}be{i}", np.zeros(h))
            nodes.append(helper.make_node("MatMul", [x, w], [f"{prefix}m{i}"]))
            nodes.append(helper.make_node("Add", [f"{prefix}m{i}", b], [f"{prefix}a{i}"]))
            nodes.append(helper.make_node("LayerNormalization", [f"{prefix}a{i}", g, be],
                                          [f"{prefix}n{i}"], axis=-1))
            nodes.append(helper.make_node("Relu", [f"{prefix}n{i}"], [f"{prefix}r{i}"]))
            x, n_in = f"{prefix}r{i}", h
        w = const(f"{prefix}Wo", rng.normal(0, 1 / np.sqrt(n_in), (n_in, n_out)))
        nodes.append(helper.make_node("MatMul", [x, w], [f"{prefix}mo"]))
        nodes.append(helper.make_node(final, [f"{prefix}mo"], [f"{prefix}out"]))
        return f"{prefix}out"

    nodes += [
        helper.make_node("Reshape", ["P", i64("shpP", [-1, K * K])], ["Pf"]),
        helper.make_node("Log", ["csi"], ["lncsi"]),
        helper.make_node("Mul", ["lncsi", const("inv_ln10", 1 / np.log(10))], ["log10csi"]),
        helper.make_node("Reshape", ["log10csi", i64("shpG", [-1, Dn * L])], ["Gf"]),
        helper.make_node("Concat", ["x_hat", "Pf", "u_prev", "Gf"], ["s"], axis=1),
    ]
    com = mlp("s_", "s", S, Dn * L, "Sigmoid")
    nodes.append(helper.make_node("Reshape", [com, i64("shpC", [-1, Dn, L])], ["a_com"]))
    nodes.append(helper.make_node("Concat", ["s", com], ["sc"], axis=1))
    ctrl = mlp("c_", "sc", S + Dn * L, N, "Identity")
    nodes.append(helper.make_node("Identity", [ctrl], ["a_ctrl"]))
    f = TensorProto.FLOAT
    graph = helper.make_graph(
        nodes, "gca_actor",
        [helper.make_tensor_value_info("x_hat", f, ["B", K]),
         helper.make_tensor_value_info("P", f, ["B", K, K]),
         helper.make_tensor_value_info("u_prev", f, ["B", N]),
         helper.make_tensor_value_info("csi", f, ["B", Dn, L])],
        [helper.make_tensor_value_info("a_com", f, ["B", Dn, L]),
         helper.make_tensor_value_info("a_ctrl", f, ["B", N])],
        inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    for k, v in {"knowledge": "success", "scenario_hash": sc.content_hash(),
                 "scenario": sc.name, "K": str(K), "M": str(sc.M), "N": str(N), "L": str(L),
                 "note": "benchmark: random weights"}.items():
        p = model.metadata_props.add()
        p.key, p.value = k, v
    onnx.checker.check_model(model)
    path.write_bytes(model.SerializeToString())


# --------------------------------------------------------------------------- helpers


def pct(a, q):
    return float(np.percentile(np.asarray(a), q))


def csi_draw(rng, sc):
    return 10.0 ** rng.integers(-9, -1, size=(sc.D, sc.L))


def outcome(reply: dict, rng, y=None) -> tuple[list, list]:
    """Packets of the replied slot that arrive (80 %); values N(0, 1) around ``y``, when
    given (y = C x̂: keeps a plant's estimate bounded however long it runs)."""
    y = np.zeros(len(reply["sensor_channels"])) if y is None else y
    meas = [{"sensor": m, "value": float(y[m] + rng.normal())}
            for m, c in enumerate(reply["sensor_channels"]) if c is not None and rng.random() < .8]
    acks = [n for n, c in enumerate(reply["actuator_channels"])
            if c is not None and rng.random() < .8]
    return meas, acks


# --------------------------------------------------------------------------- (a) in-process


def gca_plants(name: str, model_dir: Path, n: int) -> list:
    """``n`` gca plants of scenario ``name`` in a registry of their own (one shared actor)."""
    plants = Plants(scenarios_dir=ROOT / "scenarios", models_dir=model_dir,
                    model_default="gca-{scenario}.onnx", loss_rates_file="none.json",
                    models=ModelStore(1), metrics=Metrics())
    ctls = [plants.put(f"b{i}", PlantConfig(scenario=name, policy="gca")) for i in range(n)]
    if not all(isinstance(c.policy, GCAPolicy) for c in ctls):
        raise RuntimeError(f"the actor for {name} did not load from {model_dir}")
    return ctls


def in_process(name: str, n: int, model_dir: Path, synthetic: bool = True) -> dict:
    sc = load(ROOT / "scenarios" / f"{name}.json")
    if synthetic:
        gca_shaped_actor(model_dir / f"gca-{name}.onnx", sc)
    ctl = gca_plants(name, model_dir, 1)[0]
    actor = ctl.policy.actor
    filt = estimator.LoopFilter(sc.A, sc.B, sc.C, sc.V, sc.W)
    rng = np.random.default_rng(0)
    step_us, parse_us, est_us, act_us, match_us = [], [], [], [], []
    inside = []  # the step's own stage timings (reply timing_us)
    rep = None
    for s in range(n + 200):
        if s % 100 == 0 and rep is not None:  # episodes of 100 slots, as in training: the
            ctl.reset()  # measurements are not a plant's, so an estimate may drift away
            rep = None
        meas, acks = outcome(rep, rng, sc.C @ ctl.x_hat[0]) if rep else ([], [])
        raw = json.dumps({"slot": s, "csi": csi_draw(rng, sc).tolist(),
                          "measurements": meas, "acks": acks}).encode()
        t0 = time.perf_counter_ns()
        req = StepRequest.model_validate_json(raw)
        t1 = time.perf_counter_ns()
        body, _ = ctl.step(req, raw, t1)
        t2 = time.perf_counter_ns()
        rep = json.loads(body)
        # the parts alone, on the same inputs, in the same run
        received = np.zeros((1, sc.M), dtype=bool)
        received[0, [m["sensor"] for m in meas]] = True
        y = np.zeros((1, sc.M))
        x, P, u, R = ctl.x_hat.copy(), ctl.P.copy(), ctl.u_prev.copy(), ctl.R.copy()
        t3 = time.perf_counter_ns()
        filt.cov(filt.step(x[0], R, y[0], received[0], u[0])[1])  # the step forms P too
        t4 = time.perf_counter_ns()
        obs = Observation(t=np.array([0]), x_hat=x, P=P, u_prev=u,
                          csi=np.asarray(req.csi)[None], aoi=ctl.aoi)
        a_com, _ = actor.run(obs)
        t5 = time.perf_counter_ns()
        assign(a_com[0] * success_weights(sc, obs.csi[0]))
        t6 = time.perf_counter_ns()
        if s >= 200:
            tu = rep["timing_us"]
            inside.append((tu["estimator"], tu["policy"], tu["matching"]))
            parse_us.append((t1 - t0) / 1e3)
            step_us.append((t2 - t1) / 1e3)
            est_us.append((t4 - t3) / 1e3)
            act_us.append((t5 - t4) / 1e3)
            match_us.append((t6 - t5) / 1e3)
    floor = pct(est_us, 50) + pct(act_us, 50) + pct(match_us, 50)
    return {
        "scenario": name, "n": n,
        "step_p50": pct(step_us, 50), "step_p99": pct(step_us, 99),
        "parse_p50": pct(parse_us, 50), "parse_p99": pct(parse_us, 99),
        "est_p50": pct(est_us, 50), "act_p50": pct(act_us, 50), "match_p50": pct(match_us, 50),
        "floor": floor, "ratio": pct(step_us, 50) / floor,
        "inside_est_p50": pct([x[0] for x in inside], 50),
        "inside_pol_p50": pct([x[1] for x in inside], 50),
        "inside_match_p50": pct([x[2] for x in inside], 50),
    }


def in_process_batch(name: str, rounds: int, model_dir: Path, synthetic: bool,
                     plants_n: int = 16) -> dict:
    """µs per plant-step of ``plants_n`` plants stepped together (controller.step_batch)
    and, in the same run and on the same requests, one by one (controller.step)."""
    sc = load(ROOT / "scenarios" / f"{name}.json")
    if synthetic:
        gca_shaped_actor(model_dir / f"gca-{name}.onnx", sc)
    regs = []
    for _ in range(2):
        regs.append(gca_plants(name, model_dir, plants_n))
    rng = np.random.default_rng(4)
    reps = [[None] * plants_n for _ in range(2)]
    batch_us, alone_us = [], []
    for s in range(rounds + 20):
        if s % 100 == 0:
            for ctls in regs:
                for c in ctls:
                    c.reset()
            reps = [[None] * plants_n for _ in range(2)]
        csi = [csi_draw(rng, sc).tolist() for _ in range(plants_n)]
        for k, ctls in enumerate(regs):
            items = []
            for i, c in enumerate(ctls):
                rep = reps[k][i]
                meas, acks = outcome(rep, np.random.default_rng(s * 1000 + i),
                                     sc.C @ c.x_hat[0]) if rep else ([], [])
                raw = json.dumps({"slot": s % 100, "csi": csi[i], "measurements": meas,
                                  "acks": acks}).encode()
                items.append((c, StepRequest.model_validate_json(raw), raw, None))
            t0 = time.perf_counter_ns()
            if k == 0:
                out = step_batch(items)
            else:
                out = [c.step(req, raw) for c, req, raw, _ in items]
            dt = (time.perf_counter_ns() - t0) / 1e3 / plants_n
            reps[k] = [json.loads(o[0]) for o in out]
            if s >= 20:
                (batch_us if k == 0 else alone_us).append(dt)
    return {"scenario": name, "plants": plants_n, "rounds": rounds,
            "batch_p50": pct(batch_us, 50), "alone_p50": pct(alone_us, 50),
            "ratio": pct(alone_us, 50) / pct(batch_us, 50)}


# --------------------------------------------------------------------------- servers


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_service(model_dir: Path, port: int, zenoh_port: int | None = None,
                  batch: bool = True, auth: ZenohAuth | None = None):
    env = {k: v for k, v in os.environ.items() if not k.startswith("WNCS_")}
    env["WNCS_MODEL__DIR"] = str(model_dir)
    cmd = [sys.executable, "-m", "service", "--port", str(port), "--policy", "gca",
           "--log-level", "warning", "--batch" if batch else "--no-batch"]
    if zenoh_port is not None:
        auth = auth or ZenohAuth()
        cmd += ["--listen", f"{auth.scheme}/127.0.0.1:{zenoh_port}", *auth.service_args()]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env)
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5) as s:
                s.sendall(b"GET /readyz HTTP/1.1\r\nHost: x\r\n\r\n")
                if b" 200 " in s.recv(1024):
                    return proc
        except OSError:
            pass
        time.sleep(0.1)
    proc.kill()
    raise RuntimeError("service did not start")


class LeanHTTP:
    """One keep-alive HTTP/1.1 connection; just enough of the protocol for /step."""

    def __init__(self, port):
        self.sock = socket.create_connection(("127.0.0.1", port))
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.f = self.sock.makefile("rb")

    def request(self, method: bytes, path: bytes, body: bytes = b"") -> tuple[int, bytes]:
        self.sock.sendall(b"%s %s HTTP/1.1\r\nHost: b\r\nContent-Type: application/json\r\n"
                          b"Content-Length: %d\r\n\r\n%s" % (method, path, len(body), body))
        status = int(self.f.readline().split()[1])
        length = 0
        while True:
            line = self.f.readline()
            if line in (b"\r\n", b""):
                break
            if line[:15].lower() == b"content-length:":
                length = int(line[15:])
        return status, self.f.read(length)


def next_body(s: int, rep, rng, sc) -> bytes:
    """The /step body of slot s, carrying what the previous reply scheduled."""
    meas, acks = outcome(rep, rng) if rep else ([], [])
    return json.dumps({"slot": s, "csi": csi_draw(rng, sc).tolist(),
                       "measurements": meas, "acks": acks}).encode()


def http_sequential(port: int, n: int, sc) -> dict:
    c = LeanHTTP(port)
    rng = np.random.default_rng(1)
    lat = []
    rep = None
    for s in range(n + 200):
        body = next_body(s, rep, rng, sc)
        t0 = time.perf_counter_ns()
        status, reply = c.request(b"POST", b"/step", body)
        t1 = time.perf_counter_ns()
        if status != 200:
            raise RuntimeError(reply.decode())
        rep = json.loads(reply)
        if s >= 200:
            lat.append((t1 - t0) / 1e3)
    return {"n": n, "p50": pct(lat, 50), "p99": pct(lat, 99), "max": max(lat)}


async def _client(port, plant, bodies, seconds, counts, i):
    r, w = await asyncio.open_connection("127.0.0.1", port)
    w.get_extra_info("socket").setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    head = b"POST /v1/plants/%s/step HTTP/1.1\r\nHost: b\r\nContent-Type: application/json\r\n" \
        % plant.encode()
    reset = b"POST /v1/plants/%s/reset HTTP/1.1\r\nHost: b\r\nContent-Length: 0\r\n\r\n" \
        % plant.encode()

    async def answer():
        hdr = await r.readuntil(b"\r\n\r\n")
        if not hdr.startswith(b"HTTP/1.1 200"):
            raise RuntimeError(hdr.decode())
        i0 = hdr.lower().index(b"content-length:") + 15
        await r.readexactly(int(hdr[i0:hdr.index(b"\r\n", i0)]))

    end = time.perf_counter() + seconds
    s = 0
    while time.perf_counter() < end:
        if s and s % 200 == 0:
            # no packets ever arrive here, so x̂ and P grow without bound: start over
            # before the actor's float32 inputs overflow (the fallback would answer)
            w.write(reset)
            await answer()
        body = b'{"slot":%d,"csi":%s}' % (s, bodies[s % len(bodies)])
        w.write(b"%sContent-Length: %d\r\n\r\n%s" % (head, len(body), body))
        await answer()
        s += 1
    counts[i] = s
    w.close()


def http_concurrent(port: int, sc, conns: int = 16, seconds: float = 5.0) -> dict:
    c = LeanHTTP(port)
    for i in range(conns):
        st, msg = c.request(b"PUT", b"/v1/plants/c%d" % i, b'{"policy": "gca"}')
        if st != 200:
            raise RuntimeError(msg.decode())
    rng = np.random.default_rng(2)
    bodies = [json.dumps(csi_draw(rng, sc).tolist()).encode() for _ in range(64)]
    counts = [0] * conns

    async def main():
        await asyncio.gather(*(_client(port, f"c{i}", bodies, seconds, counts, i)
                               for i in range(conns)))

    cpu0 = time.process_time()
    t0 = time.perf_counter()
    asyncio.run(main())
    wall = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    total = sum(counts)
    return {"conns": conns, "steps": total, "wall_s": wall, "steps_per_s": total / wall,
            "client_cpu_share": cpu / wall, "client_us_per_step": cpu / total * 1e6}


def batch_counts(port: int) -> tuple[float, float]:
    """(sum, count) of the service's step batch-size histogram."""
    st, text = LeanHTTP(port).request(b"GET", b"/metrics")
    total = count = 0.0
    for line in text.decode().splitlines():
        if line.startswith("wncs_step_batch_size_sum"):
            total = float(line.split()[-1])
        elif line.startswith("wncs_step_batch_size_count"):
            count = float(line.split()[-1])
    return total, count


def concurrent_on(proc, port: int, sc, seconds: float) -> dict:
    """(c) against a running service, with its CPU share and mean batch size."""
    b0 = batch_counts(port)
    cpu0, t0 = cpu_seconds(proc.pid), time.perf_counter()
    res = http_concurrent(port, sc, seconds=seconds)
    cpu = cpu_seconds(proc.pid) - cpu0
    res["server_cpu_share"] = cpu / (time.perf_counter() - t0)
    res["server_us_per_step"] = cpu / res["steps"] * 1e6
    b1 = batch_counts(port)
    res["mean_batch"] = (b1[0] - b0[0]) / (b1[1] - b0[1]) if b1[1] > b0[1] else 1.0
    return res


def zenoh_queryable(port: int, zport: int, n: int, sc, auth: ZenohAuth | None = None) -> dict:
    import zenoh

    st, msg = LeanHTTP(port).request(b"PUT", b"/v1/plants/z", b'{"policy": "gca"}')
    if st != 200:
        raise RuntimeError(msg.decode())

    auth = auth or ZenohAuth()
    session = zenoh.open(zenoh_config(f"{auth.scheme}/127.0.0.1:{zport}", mode="peer",
                                      auth=auth))
    try:
        for _ in range(100):
            if list(session.get("wncs/none/step", payload=b"{}", timeout=1.0)):
                break
            time.sleep(0.05)
        rng = np.random.default_rng(3)
        lat, inside = [], []
        rep = None
        for s in range(n + 200):
            body = next_body(s, rep, rng, sc)
            t0 = time.perf_counter_ns()
            replies = list(session.get("wncs/z/step", payload=body, timeout=5.0))
            t1 = time.perf_counter_ns()
            if not replies or replies[0].ok is None:
                raise RuntimeError("zenoh step failed: " + (
                    replies[0].err.payload.to_string() if replies else "no reply"))
            rep = json.loads(replies[0].ok.payload.to_bytes())
            if s >= 200:
                lat.append((t1 - t0) / 1e3)
                inside.append(rep["timing_us"]["total"])  # callback to reply, in the service
        return {"n": n, "secured": auth.service_args() != [], "scheme": auth.scheme,
                "p50": pct(lat, 50), "p99": pct(lat, 99), "max": max(lat),
                "service_p50": pct(inside, 50),
                "outside_p50": pct(np.subtract(lat, inside), 50)}
    finally:
        session.close()


# --------------------------------------------------------------------------- report


def report(res: dict) -> str:
    lines = [
        "# Step latency",
        "",
        f"Measured {res['when']} by `python benchmarks/step_latency.py"
        f"{' --quick' if res['quick'] else ''}"
        f"{' --actor synthetic' if res.get('actor') == 'synthetic' else ''}` on {res['machine']}"
        f" (load average before the run: {res['load']}; other jobs shared the CPUs). "
        "HTTP server: uvicorn with the "
        f"`{res['http_impl']}` HTTP implementation and the `{res['loop']}` event loop, one "
        "process. "
        + ("The actor is GCA-shaped (hidden 300, 200, 100, LayerNorm, the cascade) with "
           "random weights" if res.get("actor") == "synthetic" else
           "The actors are the shipped `models/gca-<scenario>.onnx`")
        + "; onnxruntime with one intra-op thread.",
        "",
        "## (a) In-process step (µs)",
        "",
        "`controller.step` on a parsed request: close slot s−1 (mKF update + predict), run "
        "the actor, κ ⊙ a_com and the matching, build the reply. The floor is the sum of "
        "the parts' medians measured in the same run on the same inputs, each alone and "
        "warm; \"inside\" are the same stages as the step itself timed them (its reply's "
        "`timing_us`; policy = actor, matching = κ ⊙ a_com and MBGM).",
        "",
        "| scenario | step p50 | step p99 | estimator p50 (inside) | actor p50 (inside) "
        "| matching p50 (inside) | floor | p50 / floor | body parse p50 / p99 |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for r in res["inproc"]:
        lines.append(
            f"| {r['scenario']} | {r['step_p50']:.0f} | {r['step_p99']:.0f} | "
            f"{r['est_p50']:.0f} ({r['inside_est_p50']:.0f}) | "
            f"{r['act_p50']:.0f} ({r['inside_pol_p50']:.0f}) | "
            f"{r['match_p50']:.0f} ({r['inside_match_p50']:.0f}) | "
            f"{r['floor']:.0f} | {r['ratio']:.2f} | {r['parse_p50']:.0f} / "
            f"{r['parse_p99']:.0f} |")
    if res.get("inproc_batch"):
        lines += [
            "",
            "## (a′) In-process, plants stepped together (µs per plant-step)",
            "",
            "`controller.step_batch` over 16 plants of one scenario and model (what the HTTP "
            "front does with the requests of one event-loop iteration) against "
            "`controller.step` on each of them, on the same requests in the same run.",
            "",
            "| scenario | plants | together p50 | one by one p50 | one by one / together |",
            "|---|---|---|---|---|",
        ]
        for r in res["inproc_batch"]:
            lines.append(f"| {r['scenario']} | {r['plants']} | {r['batch_p50']:.0f} | "
                         f"{r['alone_p50']:.0f} | {r['ratio']:.2f} |")
    h, c, z = res["http"], res["concurrent"], res.get("zenoh")
    c1 = res.get("concurrent_alone")
    lines += [
        "",
        "## (b) POST /step, one keep-alive connection, sequential (µs, L5-N5-M5)",
        "",
        "| n | p50 | p99 | max |", "|---|---|---|---|",
        f"| {h['n']} | {h['p50']:.0f} | {h['p99']:.0f} | {h['max']:.0f} |",
        "",
        f"## (c) {c['conns']} concurrent connections (L5-N5-M5, one plant each)",
        "",
        "Batched: the service as shipped, stepping together the requests that arrive in "
        "one event-loop iteration (one actor run for them all); alone: the same service "
        "with `--no-batch`, measured after it in the same run (the baseline).",
        "",
        "| service | steps/s | steps | wall s | mean batch | server CPU share "
        "| server µs per step | client CPU share | client µs per step |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for label, r in (("batched", c), ("alone (`--no-batch`)", c1)):
        if r is None:
            continue
        lines.append(
            f"| {label} | {r['steps_per_s']:.0f} | {r['steps']} | {r['wall_s']:.1f} | "
            f"{r.get('mean_batch', 1.0):.1f} | {r.get('server_cpu_share', float('nan')):.2f} | "
            f"{r.get('server_us_per_step', float('nan')):.0f} | "
            f"{r['client_cpu_share']:.2f} | {r['client_us_per_step']:.0f} |")
    if c1:
        lines += ["", f"Batched / alone: {c['steps_per_s'] / c1['steps_per_s']:.2f}× the "
                  "steps per second."]
    if z:
        lines += [
            "",
            "## (d) zenoh queryable `wncs/{plant}/step` round trip (µs, L5-N5-M5)",
            "",
            "\"In the service\" is the reply's `timing_us.total` (from the zenoh callback to "
            "the reply written); \"outside\" the round trip less it (zenoh's threads, the "
            "hand-over to the event loop, the network both ways)."
            + (f" Over {z['scheme']}/ with the zenoh security options given (user/password, "
               "TLS, ACL as set)." if z.get("secured") else ""),
            "",
            "| n | p50 | p99 | max | in the service p50 | outside p50 |",
            "|---|---|---|---|---|---|",
            f"| {z['n']} | {z['p50']:.0f} | {z['p99']:.0f} | {z['max']:.0f} | "
            f"{z.get('service_p50', float('nan')):.0f} | "
            f"{z.get('outside_p50', float('nan')):.0f} |",
        ]
    lines += ["", "Targets (issue 4, 2-core machine): in-process p50 ≤ 1.5× floor, p99 ≤ 250 µs "
              "(5×5×5) / 700 µs (20×20×20); HTTP p50 ≤ 1 ms, p99 ≤ 2 ms; ≥ 2,500 steps/s "
              "concurrent; zenoh p99 ≤ 1.5 ms.", ""]
    if res.get("notes"):
        lines += ["## Notes", "", *res["notes"], ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer samples (smoke run)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "step-latency.md")
    p.add_argument("--json", type=Path, help="also write the raw figures here")
    p.add_argument("--skip-zenoh", action="store_true")
    p.add_argument("--note", action="append", default=[], help="a line for the Notes section")
    p.add_argument("--actor", choices=["shipped", "synthetic"], default="shipped",
                   help="the shipped models/gca-<scenario>.onnx, or a random GCA-shaped one")
    add_zenoh_options(p, service=True)  # (d) over a service secured with these files
    a = p.parse_args(argv)
    auth = ZenohAuth.from_args(a)
    n = 500 if a.quick else 3000
    res = {
        "when": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "quick": a.quick,
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
        f"{platform.python_version()}",
        "load": " ".join(f"{x:.2f}" for x in os.getloadavg()),
        "http_impl": "httptools" if _has("httptools") else "h11",
        "loop": "uvloop" if _has("uvloop") else "asyncio",
        "inproc": [], "notes": [f"- {n}" for n in a.note], "actor": a.actor,
    }
    synthetic = a.actor == "synthetic"
    with tempfile.TemporaryDirectory() as tmp:
        model_dir = Path(tmp) if synthetic else ROOT / "models"
        for name in ("L5-N5-M5", "L20-N20-M20"):
            res["inproc"].append(in_process(name, n, model_dir, synthetic))
            print(res["inproc"][-1], flush=True)
        res["inproc_batch"] = []
        for name in ("L5-N5-M5", "L20-N20-M20"):
            res["inproc_batch"].append(
                in_process_batch(name, n // 10, model_dir, synthetic))
            print(res["inproc_batch"][-1], flush=True)
        sc = load(ROOT / "scenarios" / "L5-N5-M5.json")
        port = free_port()
        zport = None if a.skip_zenoh else free_port()
        proc = start_service(model_dir, port, zport, auth=auth)
        try:
            res["http"] = http_sequential(port, n, sc)
            print(res["http"], flush=True)
            res["concurrent"] = concurrent_on(proc, port, sc, 3.0 if a.quick else 8.0)
            print(res["concurrent"], flush=True)
            if zport is not None:
                res["zenoh"] = zenoh_queryable(port, zport, n, sc, auth)
                print(res["zenoh"], flush=True)
        finally:
            proc.terminate()
            proc.wait(timeout=20)
        # the baseline of (c) in the same run: the same service stepping each request alone
        port = free_port()
        proc = start_service(model_dir, port, None, batch=False)
        try:
            res["concurrent_alone"] = concurrent_on(proc, port, sc, 3.0 if a.quick else 8.0)
            print(res["concurrent_alone"], flush=True)
        finally:
            proc.terminate()
            proc.wait(timeout=20)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(report(res))
    if a.json:
        a.json.write_text(json.dumps(res, indent=1))
    print(f"wrote {a.out}")
    return 0


def _has(mod: str) -> bool:
    import importlib.util

    return importlib.util.find_spec(mod) is not None


if __name__ == "__main__":
    sys.exit(main())
