"""Policy runtime: the GCA actor on onnxruntime, the fallback, and the loss rates.

``gca`` runs the exported actor (SPEC §3 interface) and turns its output into an
assignment outside the graph: weights ``a_com ⊙ κ(G)`` in float64, MBGM
(:func:`wncs.matching.assign`, pairs with weight ≤ 1e-6 dropped), and the
commands ``a_ctrl`` for the scheduled actuators only; with κ = success all of it in one
compiled call where the slot kernels are (:class:`wncs.slot.GcaMatch`). When the model is
missing, corrupt, built for another scenario or raises, the plant answers with
its scenario's fallback and says so (``fallback: true``); the service keeps serving.

The fallback is the best policy that needs no model, as the evaluation measured it:
the ``fallback`` entry stored beside the scenario's loss rates (``python -m sim
loss-rates`` writes both), else :data:`FALLBACK_POLICY`. Loss rates that are not
stored (a new or inline scenario) are estimated here, in the background
(:class:`Calibrator`); until they are ready a loss-aware policy answers as its
design for no losses (:func:`interim_policy`).

This module must not import torch or the simulator.
"""

from __future__ import annotations

import hashlib
import itertools
import json
import logging
import math
import multiprocessing
import os
import queue
import signal
import sys
import threading
import time
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from wncs import calibration
from wncs.calibration import DEFAULT_FALLBACK, FALLBACKS
from wncs.lqr import SubsetGain, dlqr
from wncs.mappings import KNOWLEDGE, knowledge
from wncs.matching import DROP_BELOW, assign
from wncs.modelmeta import ModelMismatchError, check_model_metadata
from wncs.policies import (
    REFERENCE,
    Observation,
    Policy,
    PolicyError,
    SubsetController,
    ValueOfInformation,
    make_policy,
    make_scheduler,
)
from wncs.scenario import Scenario
from wncs.slot import GcaMatch

log = logging.getLogger("service.runtime")

FALLBACK_POLICY = DEFAULT_FALLBACK
"""The fallback of a scenario whose evaluation chose none (one nobody has measured)."""
SAFE_POLICY = "none"
"""The name of the last-resort decision: nothing scheduled, no commands."""
INTERIM = "[E=0]"
"""Suffix of a schedule-aware policy designed for no losses (its loss rates pending)."""
REQUIRED_INPUTS = ("x_hat", "P", "u_prev", "csi")
OPTIONAL_INPUTS = ("aoi",)
OUTPUTS = ("a_com", "a_ctrl")


class ModelUnavailableError(RuntimeError):
    """The model cannot serve this scenario; ``reason`` is one of missing, corrupt,
    mismatched, failing."""

    def __init__(self, reason: str, message: str):
        self.reason = reason
        super().__init__(message)


# --------------------------------------------------------------------------- loss rates


def read_calibration(path: Path, scenario: Scenario) -> dict | None:
    """The stored entry of this scenario: ``{scenario_hash, seed, episodes, rates,
    fallback}``.

    The file maps scenario names to entries; an entry counts only when its hash is
    the scenario's content hash (rates estimated for another plant are not reused).
    """
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict):
        return None
    h = scenario.content_hash()
    entries = [data.get(scenario.name)] + [v for k, v in data.items() if k != scenario.name]
    for entry in entries:
        if isinstance(entry, dict) and entry.get("scenario_hash") == h:
            return entry
    return None


def read_loss_rates(path: Path, scenario: Scenario) -> dict | None:
    """Stored actuator loss rates ``{scheduler: [E_0..E_{N−1}]}`` for this scenario."""
    entry = read_calibration(path, scenario)
    rates = None if entry is None else entry.get("rates")
    return rates if isinstance(rates, dict) else None


def fallback_name(entry: dict | None) -> str:
    """The fallback the stored entry names (``fallback.policy``), else :data:`FALLBACK_POLICY`."""
    fb = entry.get("fallback") if isinstance(entry, dict) else None
    name = fb.get("policy") if isinstance(fb, dict) else None
    return name if name in FALLBACKS else FALLBACK_POLICY


def rates_scheduler(name: str) -> str | None:
    """The scheduler whose loss rates policy ``name`` is designed with (None: needs none).

    ``X+modified_lqr`` uses X's; the schedule-aware references use sa_aoi's (SPEC §3).
    """
    sched, _, ctrl = name.partition("+")
    if ctrl == "modified_lqr":
        return sched
    if ctrl == "sa_lqr":
        return "sa_aoi"
    return None


def interim_policy(name: str, scenario: Scenario) -> Policy:
    """What a loss-aware policy runs while its loss rates are estimated: its design for
    E = 0. ``X+modified_lqr`` is then ``X+lqr`` (the recursion from E = 0 is the DARE);
    a schedule-aware reference keeps its scheduler and takes the subset gain of the DARE
    S, named ``<name>[E=0]``. Raises PolicyError for a name :func:`make_policy` refuses.
    """
    sched, _, ctrl = name.partition("+")
    if ctrl == "modified_lqr":
        return make_policy(f"{sched}+lqr", scenario)
    if name not in REFERENCE or ctrl != "sa_lqr":
        return make_policy(name, scenario)  # raises with make_policy's own reason
    sc = scenario
    _, S = dlqr(sc.A, sc.B, sc.Q, sc.R, sc.beta)
    scheduler = ValueOfInformation(sc, S) if sched == "voi" else make_scheduler(sched, sc)
    gain = SubsetGain(sc.A, sc.B, sc.R, S, sc.beta)
    return Policy(name + INTERIM, sc, scheduler, SubsetController(gain),
                  info={"loss_rates": [0.0] * sc.N})


_POOL: ProcessPoolExecutor | None = None
_POOL_LOCK = threading.Lock()
_POOL_FAILED = False


def _estimator_init(parent: int) -> None:
    """In the loss-rate process: the lowest CPU priority, and gone with the service. On
    Linux the kernel sends it SIGKILL when the service dies, by ``kill -9`` too (tied to
    the thread that starts it: the calibrator's, which lives as long as the process)."""
    os.nice(19)
    if sys.platform.startswith("linux"):
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:  # the service died before that was asked for
        os._exit(0)


def _pool() -> ProcessPoolExecutor | None:
    """The one child process of this service that estimates loss rates and designs
    policies, at the lowest CPU priority, ended with the service however it ends; None
    where no child process can be started."""
    global _POOL, _POOL_FAILED
    with _POOL_LOCK:
        if _POOL is None and not _POOL_FAILED:
            try:
                # spawn: a fresh interpreter (no copy of this process's threads or sessions);
                # nice 19: the slots of this process go first when the CPUs are busy
                _POOL = ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"),
                                            initializer=_estimator_init,
                                            initargs=(os.getpid(),))
            except (OSError, ValueError) as e:
                _POOL_FAILED = True
                log.warning("no child process for loss rates (%s); estimating them on a "
                            "thread of this process", e)
        return _POOL


class CalibrationBusyError(RuntimeError):
    """The loss-rate queue holds as many scenarios as it takes; the plant's stand-ins answer
    (its ``loss_rates`` says so) until it is created again."""


class Calibrator:
    """Loss rates the service estimates itself, for scenarios with none stored, and the
    policies designed with them.

    :func:`wncs.calibration.loss_rates` on the calibration streams of
    :data:`wncs.calibration.SEED`, as ``python -m sim loss-rates`` stores them (so a
    shipped scenario gets the stored numbers again). Jobs run one at a time, from a
    daemon thread that waits for a child process at nice 19 (:func:`_pool`): the
    estimation shares neither the interpreter lock nor, on a busy machine, the CPU with
    the slots (``benchmarks/calibration_load.py``). Where no child process can be
    started it runs on that thread in small steps with a pause between them, so that a
    slot waits for the interpreter lock at most one step. Each (scenario, scheduler) is
    estimated once per process.

    However many plants clients create, this is one child process and one job at a time,
    and at most ``max_waiting`` scenarios wait for their turn (the jobs of a scenario that
    already waits join it: its rates are estimated once, its plants' designs after).
    A job for one more scenario is refused at once (:class:`CalibrationBusyError`), and a
    job whose plant was replaced or deleted before its turn is cancelled (its future).
    """

    GROUP = 5  # episodes per step on the thread
    PAUSE_S = 5e-5  # between steps: the lock goes to whichever thread waits for it
    MAX_WAITING = 8  # scenarios waiting for their loss rates, beside the one being estimated

    def __init__(self, seed: int = calibration.SEED, episodes: int = calibration.EPISODES,
                 on_done=None, processes: bool = True, max_waiting: int = MAX_WAITING):
        self.seed = seed
        self.episodes = episodes
        self.on_done = on_done  # callback(result: "ok" | "failed" | "refused", seconds)
        self.processes = processes
        self.max_waiting = max_waiting
        self._rates: dict[tuple[str, str], list] = {}
        self._lock = threading.Lock()
        self._jobs: queue.SimpleQueue = queue.SimpleQueue()
        self._waiting: dict[str, set[Future]] = {}  # under _lock: queued jobs by scenario
        self._thread: threading.Thread | None = None

    def known(self, scenario: Scenario) -> dict:
        """The rates estimated so far for this scenario ``{scheduler: E}``."""
        h = scenario.content_hash()
        with self._lock:
            return {s: E for (hh, s), E in self._rates.items() if hh == h}

    def rates(self, scenario: Scenario, scheduler: str) -> list:
        """E of ``scheduler`` (estimated now unless known): call it from a job."""
        key = (scenario.content_hash(), scheduler)
        with self._lock:
            E = self._rates.get(key)
        if E is None:
            pause = self.PAUSE_S
            E = self._call(
                calibration.loss_rates, (scenario, scheduler, self.seed, self.episodes),
                lambda: calibration.loss_rates(scenario, scheduler, self.seed, self.episodes,
                                               group=self.GROUP,
                                               between=lambda: time.sleep(pause))).tolist()
            with self._lock:
                self._rates[key] = E
        return E

    def design(self, name: str, scenario: Scenario, rates: dict):
        """:func:`make_policy` of ``name`` with ``rates`` (raises PolicyError): from a job."""
        return self._call(make_policy, (name, scenario, rates),
                          lambda: make_policy(name, scenario, rates))

    def _call(self, fn, args, here):
        pool = _pool() if self.processes else None
        if pool is not None:
            try:
                return pool.submit(fn, *args).result()
            except BrokenProcessPool as e:
                global _POOL, _POOL_FAILED
                with _POOL_LOCK:
                    _POOL, _POOL_FAILED = None, True
                log.warning("the loss-rate process failed (%s); estimating on a thread of "
                            "this process from now on", e)
        return here()

    def waiting(self) -> int:
        """Scenarios whose jobs wait for their turn."""
        with self._lock:
            return len(self._waiting)

    def submit(self, fn, scenario: str | None = None) -> Future:
        """Run ``fn()`` on the worker thread; its result or exception in the future.
        ``scenario`` (its content hash) counts the job against :attr:`max_waiting`: a job
        of one scenario more than that is refused (the future fails with
        :class:`CalibrationBusyError`), unless its scenario already waits."""
        fut: Future = Future()
        with self._lock:
            if scenario is not None:
                if scenario not in self._waiting and len(self._waiting) >= self.max_waiting:
                    fut.set_exception(CalibrationBusyError(
                        f"{len(self._waiting)} scenarios already wait for their loss rates "
                        "(the most this service queues); create the plant again later"))
                    refused = True
                else:
                    self._waiting.setdefault(scenario, set()).add(fut)
                    fut.add_done_callback(lambda f: self._left(scenario, f))  # cancelled
                    refused = False
                if refused:
                    if self.on_done is not None:
                        self.on_done("refused", 0.0)
                    return fut
            self._jobs.put((fn, fut, scenario))
            if self._thread is None:
                self._thread = threading.Thread(target=self._work, name="loss-rates",
                                                daemon=True)
                self._thread.start()
        return fut

    def _left(self, scenario: str, fut: Future) -> None:
        """``fut`` no longer waits (its turn came, or it was cancelled)."""
        with self._lock:
            futs = self._waiting.get(scenario)
            if futs is not None:
                futs.discard(fut)
                if not futs:
                    del self._waiting[scenario]

    def _work(self) -> None:
        while True:
            fn, fut, scenario = self._jobs.get()
            if scenario is not None:
                self._left(scenario, fut)
            if not fut.set_running_or_notify_cancel():
                continue
            t0 = time.perf_counter()
            try:
                fut.set_result(fn())
                result = "ok"
            except BaseException as e:  # the future carries it to the plant
                fut.set_exception(e)
                result = "failed"
            if self.on_done is not None:
                self.on_done(result, time.perf_counter() - t0)


# --------------------------------------------------------------------------- the actor


class OnnxActor:
    """One onnxruntime session of an exported actor, checked against a scenario."""

    def __init__(self, path: Path, scenario: Scenario, intra_op_threads: int = 1):
        import onnxruntime as ort

        self.path = Path(path)
        try:
            blob = self.path.read_bytes()
        except FileNotFoundError:
            raise ModelUnavailableError(
                "missing", f"model file {self.path.name} not found") from None
        except OSError as e:
            raise ModelUnavailableError("missing", f"cannot read {self.path.name}: {e}") from None
        self.sha256 = hashlib.sha256(blob).hexdigest()
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = intra_op_threads
        opts.inter_op_num_threads = 1
        opts.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
        opts.log_severity_level = 3
        try:
            self.session = ort.InferenceSession(
                blob, sess_options=opts, providers=["CPUExecutionProvider"]
            )
        except Exception as e:  # onnxruntime raises its own exception types
            raise ModelUnavailableError(
                "corrupt", f"{self.path.name} is not a loadable ONNX model: "
                f"{str(e).splitlines()[0][:200]}") from None
        self.metadata = dict(self.session.get_modelmeta().custom_metadata_map)
        self._check(scenario)
        self.sc = scenario
        self.knowledge = self.metadata.get("knowledge", "success")
        self._bind()
        # The first run of each batch size allocates; do it now so that no slot pays for
        # it (B = 1, then every size whose binding is kept)
        try:
            for B in (1, *range(2, MAX_BINDINGS + 2)):
                self.run(_probe(scenario, B))
            self.run(_probe(scenario))
        except Exception as e:
            if isinstance(e, ModelUnavailableError):
                raise
            raise ModelUnavailableError("failing", f"{self.path.name} fails on a probe input: "
                                   f"{str(e).splitlines()[0][:200]}") from None

    def _check(self, sc: Scenario):
        ins = {i.name: i for i in self.session.get_inputs()}
        outs = {o.name: o for o in self.session.get_outputs()}
        missing = [n for n in REQUIRED_INPUTS if n not in ins]
        extra = [n for n in ins if n not in REQUIRED_INPUTS + OPTIONAL_INPUTS]
        if missing or extra:
            raise ModelUnavailableError(
                "mismatched", f"model inputs {sorted(ins)}: expected {list(REQUIRED_INPUTS)}"
                f" (+ optional {list(OPTIONAL_INPUTS)})")
        if any(n not in outs for n in OUTPUTS):
            raise ModelUnavailableError(
                "mismatched", f"model outputs {sorted(outs)}: expected {list(OUTPUTS)}")
        want = {
            "x_hat": (sc.K,), "P": (sc.K, sc.K), "u_prev": (sc.N,), "csi": (sc.D, sc.L),
            "aoi": (sc.D,), "a_com": (sc.D, sc.L), "a_ctrl": (sc.N,),
        }
        for name, arg in list(ins.items()) + list(outs.items()):
            dims = list(arg.shape)[1:]  # leading batch axis B
            for got, exp in zip(dims, want[name], strict=False):
                if isinstance(got, int) and got != exp:
                    raise ModelUnavailableError(
                        "mismatched", f"model {name} has shape {arg.shape}, scenario "
                        f"'{sc.name}' needs [B, {', '.join(map(str, want[name]))}]")
            if len(dims) != len(want[name]):
                raise ModelUnavailableError("mismatched", f"model {name} has rank {len(arg.shape)}")
        try:
            check_model_metadata(self.metadata, sc, self.path.name)
        except ModelMismatchError as e:
            raise ModelUnavailableError("mismatched", str(e)) from None
        mapping = self.metadata.get("mapping", "gca")
        if mapping != "gca":
            raise ModelUnavailableError(
                "mismatched", f"model mapping '{mapping}': policy gca runs MBGM actors "
                "(mapping 'gca') only")
        kappa = self.metadata.get("knowledge", "success")
        if kappa not in KNOWLEDGE:
            raise ModelUnavailableError(
                "mismatched", f"model metadata knowledge '{kappa}' not one of {KNOWLEDGE}")
        self.has_aoi = "aoi" in ins
        self.input_names = list(ins)

    def _bind(self):
        """IOBinding buffers per batch size B (:class:`_Binding`), made on a size's first
        call and reused after; B = 1 (one plant's slot) bound now."""
        self._lock = threading.Lock()  # one session may serve plants of several threads
        self._binds: dict[int, _Binding] = {}
        self._one = self._binding(1)

    def _binding(self, B: int) -> _Binding:
        """The buffers of batch size B (call under the lock); at most :data:`MAX_BINDINGS`
        sizes kept besides B = 1, the least recently used given up first."""
        b = self._binds.pop(B, None)
        if b is None:
            if len(self._binds) > MAX_BINDINGS:
                del self._binds[next(k for k in self._binds if k != 1)]
            b = _Binding(self.session, self.sc, B, self.has_aoi)
        self._binds[B] = b
        return b

    def run(self, obs: Observation | PlantRows):
        """a_com (B, M+N, L) and a_ctrl (B, N) in float64, fresh arrays of each call;
        raises on a failing graph (onnxruntime refuses outputs of other shapes than the
        bound ones) or outputs that are not finite. ``obs``: an :class:`Observation`, or
        :class:`PlantRows` (each plant's row written into the bound buffers: the same
        inputs, without stacking them first)."""
        if not isinstance(obs, PlantRows):
            aoi = obs.aoi if obs.aoi is not None else itertools.repeat(None, len(obs.x_hat))
            obs = PlantRows(zip(obs.x_hat, obs.P, obs.u_prev, obs.csi, aoi, strict=True))
        B = len(obs)
        with self._lock:
            b = self._one if B == 1 else self._binding(B)
            # float64 → float32 as astype rounds, row by row into the bound buffers
            aoi = b.aoi
            for k, (x_hat, P, u_prev, csi, a) in enumerate(obs):
                b.x_hat[k] = x_hat
                b.P[k] = P
                b.u_prev[k] = u_prev
                b.csi[k] = csi
                if aoi is not None:
                    aoi[k] = a
            self.session.run_with_iobinding(b.io)
            # one float64 copy of both outputs leaves the lock: the buffers are the next call's
            out = b.out.astype(np.float64)
        if not math.isfinite(float(out.sum())):  # finite exactly when every entry is
            raise ModelUnavailableError("failing", "model output is not finite")
        return out[: b.n_com].reshape(b.com_shape), out[b.n_com :].reshape(b.ctrl_shape)


MAX_BINDINGS = 16
"""Batch sizes beyond B = 1 whose bound buffers an actor keeps."""


class PlantRows(list):
    """The actor's input of B plants as one ``(x_hat, P, u_prev, csi, aoi)`` a plant (the
    rows of an :class:`Observation`, whose ``t`` the actor does not take):
    :meth:`OnnxActor.run` copies each row into its bound buffers, so a batch of plants is
    not stacked into arrays of its own first (the fixed cost of a small batch)."""


class _Binding:
    """One batch size's IOBinding: float32 input buffers, and both outputs in one float32
    buffer (a_com's B·(M+N)·L entries, then a_ctrl's B·N), bound once."""

    def __init__(self, session, sc: Scenario, B: int, has_aoi: bool):
        self.x_hat = np.zeros((B, sc.K), np.float32)
        self.P = np.zeros((B, sc.K, sc.K), np.float32)
        self.u_prev = np.zeros((B, sc.N), np.float32)
        self.csi = np.zeros((B, sc.D, sc.L), np.float32)
        self.aoi = np.zeros((B, sc.D), np.float32) if has_aoi else None
        self.com_shape, self.ctrl_shape = (B, sc.D, sc.L), (B, sc.N)
        self.n_com = B * sc.D * sc.L
        self.out = np.zeros(self.n_com + B * sc.N, np.float32)
        io = session.io_binding()
        for name in REQUIRED_INPUTS + (OPTIONAL_INPUTS if has_aoi else ()):
            io.bind_cpu_input(name, getattr(self, name))
        a_com = self.out[: self.n_com]
        a_ctrl = self.out[self.n_com :]
        io.bind_output("a_com", "cpu", 0, np.float32, list(self.com_shape), a_com.ctypes.data)
        io.bind_output("a_ctrl", "cpu", 0, np.float32, list(self.ctrl_shape),
                       a_ctrl.ctypes.data)
        self.io = io


def _probe(sc: Scenario, B: int = 1) -> Observation:
    return Observation(
        t=np.zeros(B, dtype=np.int64), x_hat=np.zeros((B, sc.K)),
        P=np.repeat(np.eye(sc.K)[None], B, axis=0), u_prev=np.zeros((B, sc.N)),
        csi=np.full((B, sc.D, sc.L), 1e-7), aoi=np.zeros((B, sc.D), dtype=np.int64),
    )


class _NoScheduler:
    """GCA keeps no scheduler memory beyond the AoI that the controller keeps."""

    randomised = False

    def reset(self, rngs):
        pass

    def observe(self, D, delivered):
        pass

    def memory(self, b):
        return {}

    def restore(self, b, memory):
        pass


class GCAPolicy:
    """The GCA-DRL codesign policy on an :class:`OnnxActor` (SPEC §3)."""

    name = "gca"
    no_contention = False

    def __init__(self, actor: OnnxActor, kernels=None):
        self.actor = actor
        self.sc = actor.sc
        self.scheduler = _NoScheduler()
        self.randomised = False
        # κ = success: κ(G) ⊙ a_com, MBGM and the commands in one call (one plant's work
        # arrays: a policy object serves one plant)
        self._fused = GcaMatch(actor.sc, kernels) if actor.knowledge == "success" else None

    @property
    def fused(self) -> bool:
        """Whether :meth:`match` computes κ(G) itself (then the caller passes none)."""
        return self._fused is not None

    def reset(self, rngs):
        pass

    def observe(self, D, delivered):
        pass

    def decide(self, obs: Observation):
        """(D, u, policy_ns, matching_ns) for one plant (B = 1)."""
        t0 = time.perf_counter_ns()
        a_com, a_ctrl = self.actor.run(obs)
        t1 = time.perf_counter_ns()
        D, u, m_ns = self.match(a_com[0], a_ctrl[0], obs.csi[0])
        return D, u, t1 - t0, m_ns

    def match(self, a_com, a_ctrl, csi, kappa=None):
        """(D, u, matching_ns) of one plant from its actor output a_com (M+N, L), a_ctrl (N,);
        ``kappa`` is κ(G) (M+N, L) when the caller computed it (for several plants at once)."""
        t1 = time.perf_counter_ns()
        if kappa is None and self._fused is not None:
            D, u = self._fused(a_com, a_ctrl, csi)
            return D, u, time.perf_counter_ns() - t1
        if kappa is None:
            kappa = knowledge(self.actor.knowledge, self.sc, csi)
        # a_com ⊙ κ(G) in float64, then MBGM; pairs with weight ≤ 1e-6 dropped
        w = a_com * kappa
        D = assign(w, DROP_BELOW)
        t2 = time.perf_counter_ns()
        scheduled = D[self.sc.M :].any(axis=1)
        u = np.where(scheduled, a_ctrl, 0.0)
        return D, u, t2 - t1


# --------------------------------------------------------------------------- model store


@dataclass
class ModelStatus:
    path: Path | None
    actor: OnnxActor | None = None
    reason: str | None = None
    message: str | None = None
    metadata: dict = field(default_factory=dict)


class ModelStore:
    """Loads each (model file, scenario) pair once and shares the session between plants."""

    def __init__(self, intra_op_threads: int = 1, on_unavailable=None):
        self.threads = intra_op_threads
        self._cache: dict[tuple, ModelStatus] = {}
        self.on_unavailable = on_unavailable

    def get(self, path: Path, scenario: Scenario) -> ModelStatus:
        try:
            mtime = path.stat().st_mtime_ns
        except OSError:
            mtime = None
        key = (str(path), mtime, scenario.content_hash())
        st = self._cache.get(key)
        if st is None:
            st = ModelStatus(path=path)
            try:
                st.actor = OnnxActor(path, scenario, self.threads)
                st.metadata = st.actor.metadata
                log.info("model %s loaded for scenario %s (knowledge %s)", path.name,
                         scenario.name, st.actor.knowledge)
            except ModelUnavailableError as e:
                st.reason, st.message = e.reason, str(e)
                log.warning("model unavailable (%s): %s; plants answer with their "
                            "fallback", e.reason, e)
                if self.on_unavailable is not None:
                    self.on_unavailable(e.reason)
            self._cache[key] = st
        return st

    def close(self):
        self._cache.clear()


def build_policy(name: str, scenario: Scenario, loss_rates: dict | None):
    """A baseline / reference policy by name (raises wncs.policies.PolicyError)."""
    return make_policy(name, scenario, loss_rates)


def fallback_policy(scenario: Scenario, name: str = FALLBACK_POLICY,
                    loss_rates: dict | None = None):
    """The fallback ``name`` designed with ``loss_rates``; its E = 0 design
    (:func:`interim_policy`) when they lack sa_aoi's."""
    if loss_rates and rates_scheduler(name) in loss_rates:
        try:
            return make_policy(name, scenario, loss_rates)
        except PolicyError as e:  # not converged: the E = 0 design still runs
            log.warning("fallback %s for scenario %s: %s; its E = 0 design answers",
                        name, scenario.name, e)
    return interim_policy(name, scenario)
