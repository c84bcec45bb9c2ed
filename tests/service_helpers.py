"""Helpers shared by the service tests and the latency benchmark (not a test module)."""

from __future__ import annotations

import contextlib
import http.client
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import numpy as np

from service.app import create_app
from service.config import PACKAGE_ROOT, Settings, get_settings
from sim.service_proc import free_port

ROOT = PACKAGE_ROOT


def deployable(sc) -> list[str]:
    """The policies a plant of ``sc`` can run: the baselines and references whose design
    converges with the stored loss rates (persistent+modified_lqr does not at any
    shipped scale), and gca."""
    from service.runtime import read_loss_rates
    from wncs.policies import BENCHMARKS, PolicyError, make_policy

    rates = read_loss_rates(ROOT / "models/loss_rates.json", sc)
    out = []
    for name in [*BENCHMARKS, "sa_aoi+sa_lqr", "voi+sa_lqr", "alt_aoi+sa_lqr"]:
        try:
            make_policy(name, sc, rates)
            out.append(name)
        except PolicyError:
            pass
    return [*out, "gca"]


def make_app(**overrides):
    """A fresh app whose settings are ``Settings(**overrides)`` (lifespan not run yet)."""
    settings = Settings(**overrides)
    app = create_app()
    app.dependency_overrides[get_settings] = lambda: settings
    return app


def csi_rows(rng, D, L, lo=-10, hi=0):
    """Random CSI (D, L) over the shipped gain levels 1e-10 … 1e-1."""
    return (10.0 ** rng.integers(lo, hi, size=(D, L))).tolist()


def outcome(reply: dict, delivered=lambda kind, i: True, value=0.25):
    """Measurements and ACKs of every scheduled device of ``reply`` that ``delivered``."""
    meas = [
        {"sensor": m, "value": value + 0.01 * m}
        for m, ch in enumerate(reply["sensor_channels"])
        if ch is not None and delivered("sensor", m)
    ]
    acks = [
        n for n, ch in enumerate(reply["actuator_channels"])
        if ch is not None and delivered("actuator", n)
    ]
    return meas, acks


def tiny_actor(path: Path, scenario, *, knowledge="success", scenario_hash=None,
               aoi=False, seed=0, bad_shape=False, logit=None, F=None, mapping="gca"):
    """Write a tiny actor with the SPEC §3 ONNX interface.

    ``a_com = sigmoid(logit + 0·csi)`` with a fixed (M+N)×L logit, ``a_ctrl = x_hat @ F``.
    Returns (logit, F) so a test can compute the expected reply.
    """
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    sc = scenario
    rng = np.random.default_rng(seed)
    D = sc.D + (1 if bad_shape else 0)
    logit = rng.normal(0, 2, (D, sc.L)).astype(np.float32) if logit is None else logit
    F = rng.normal(0, 1, (sc.K, sc.N)).astype(np.float32) if F is None else F
    inputs = [
        helper.make_tensor_value_info("x_hat", TensorProto.FLOAT, ["B", sc.K]),
        helper.make_tensor_value_info("P", TensorProto.FLOAT, ["B", sc.K, sc.K]),
        helper.make_tensor_value_info("u_prev", TensorProto.FLOAT, ["B", sc.N]),
        helper.make_tensor_value_info("csi", TensorProto.FLOAT, ["B", D, sc.L]),
    ]
    if aoi:
        inputs.append(helper.make_tensor_value_info("aoi", TensorProto.FLOAT, ["B", sc.D]))
    outputs = [
        helper.make_tensor_value_info("a_com", TensorProto.FLOAT, ["B", D, sc.L]),
        helper.make_tensor_value_info("a_ctrl", TensorProto.FLOAT, ["B", sc.N]),
    ]
    inits = [
        numpy_helper.from_array(logit, "logit"),
        numpy_helper.from_array(F, "F"),
        numpy_helper.from_array(np.zeros((), np.float32), "zero"),
    ]
    nodes = [
        helper.make_node("Mul", ["csi", "zero"], ["csi0"]),
        helper.make_node("Add", ["csi0", "logit"], ["z"]),
        helper.make_node("Sigmoid", ["z"], ["a_com"]),
        helper.make_node("MatMul", ["x_hat", "F"], ["a_ctrl"]),
    ]
    graph = helper.make_graph(nodes, "tiny_actor", inputs, outputs, inits)
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 9
    meta = {"knowledge": knowledge,
            "scenario_hash": scenario.content_hash() if scenario_hash is None else scenario_hash,
            "scenario": scenario.name, "mapping": mapping,
            "K": sc.K, "M": sc.M, "N": sc.N, "L": sc.L}  # as training.export writes them
    for k, v in meta.items():
        p = model.metadata_props.add()
        p.key, p.value = k, str(v)
    onnx.checker.check_model(model)
    Path(path).write_bytes(model.SerializeToString())
    return logit, F


def dumps(obj) -> bytes:
    return json.dumps(obj).encode()


def comparable(body: bytes) -> dict:
    """A step reply without what depends on the clock (``timing_us``, ``deadline_met``)."""
    rep = json.loads(body)
    rep.pop("timing_us")
    rep.pop("deadline_met")
    return rep


def wait_connected(session, timeout=10.0):
    """Until the service's queryable answers ``session`` (the two sessions have met)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if list(session.get("wncs/ghost/step", payload=b"{}", timeout=1.0)):
            return
        time.sleep(0.05)
    raise RuntimeError("zenoh sessions did not connect")


@contextlib.contextmanager
def zenoh_front(policy="aoi_greedy+lqr", zenoh=None, **overrides):
    """(TestClient, zenoh peer session): an app with the zenoh front listening on a free
    loopback port (``zenoh``: more of its settings), and a session connected to it. The
    tests' ``front`` fixture (conftest) is this with the defaults."""
    import zenoh as z
    from fastapi.testclient import TestClient

    from sim.transports import zenoh_config

    port = free_port()
    app = make_app(policy=policy, zenoh={"enabled": True,
                                         "listen": [f"tcp/127.0.0.1:{port}"], **(zenoh or {})},
                   **overrides)
    with TestClient(app) as client:
        session = z.open(zenoh_config(f"tcp/127.0.0.1:{port}", mode="peer"))
        try:
            wait_connected(session)
            yield client, session
        finally:
            session.close()


def wait_until(cond, timeout=15.0, what="condition"):
    """``cond()``'s first truthy value, polled every 50 ms; AssertionError after ``timeout``
    seconds (a bound for liveness, not a speed)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        out = cond()
        if out:
            return out
        time.sleep(0.05)
    raise AssertionError(f"{what}: not within {timeout:.0f} s")


def http_ready(port) -> bool:
    """Whether the service on ``port`` of loopback answers /readyz with ready."""
    c = http.client.HTTPConnection("127.0.0.1", port, timeout=2.0)
    try:
        c.request("GET", "/readyz")
        r = c.getresponse()
        return r.status == 200 and bool(json.loads(r.read()).get("ready"))
    except (OSError, ValueError, http.client.HTTPException):
        return False
    finally:
        c.close()


def stop_processes(procs, timeout=30.0) -> None:
    """SIGTERM every process still running (SIGCONT first: one may have been stopped),
    then wait for each, SIGKILL after ``timeout`` seconds."""
    for p in procs:
        if p.poll() is None:
            try:
                os.kill(p.pid, signal.SIGCONT)
            except ProcessLookupError:
                pass
            p.send_signal(signal.SIGTERM)
    for p in procs:
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
