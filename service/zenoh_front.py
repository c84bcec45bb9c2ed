"""The zenoh front (SPEC §5): the same controllers as HTTP, over pub/sub and a queryable.

Per-device keys. In: ``wncs/{plant}/csi`` (``slot``, ``csi``: opens slot t, closes slot
t−1), ``wncs/{plant}/sensor/{m}`` (``slot`` it was sent in, ``value``),
``wncs/{plant}/ack/{n}`` (``slot`` of the command). Out: ``wncs/{plant}/schedule``
(the /step reply) and ``wncs/{plant}/actuator/{n}/cmd`` (``slot``, ``u``).
Aggregated frames, beside them: in ``wncs/{plant}/uplink`` (the /step body: one
message a slot), out ``wncs/{plant}/downlink`` (the reply), each in JSON or the binary
layout of :mod:`service.zenoh_frames`, named by the message's zenoh encoding; a slot
stepped by an uplink is answered on the downlink only, one stepped by per-device
messages on the per-device keys only. The queryable ``wncs/{plant}/step`` takes the
/step body (JSON, or the binary uplink) and answers the reply in the same form (an
error reply ``{"status", "detail"}`` for 404/409/422, JSON). Every key is in
``openapi/asyncapi.yaml`` (a test holds the two together).

zenoh callbacks run on zenoh's threads and only enqueue; one slot task on the
event loop drains the queue, so controllers are only touched from the loop
(as by the HTTP routes). A callback wakes the slot task only when the queue was
empty, and the task takes everything queued at once: a slot's packets and CSI,
which the simulator publishes back to back, cost one wake-up of the loop, not one
each. The slots that the CSI messages of one drain close are stepped together
(:func:`service.controller.step_batch`: one actor run for the plants of a model).
Late, duplicate, malformed and unscheduled messages are dropped and counted,
never fatal.

Sharded (:mod:`service.cluster`), the front also carries the failover: every reply,
downlink frame and actuator command carries the plant's ``epoch`` (a binary downlink in
its zenoh attachment, the epoch in decimal), each plant's snapshot goes to its standby
every ``state.every`` stepped slots, a standby takes a plant over when its owner's token
vanishes (:meth:`ZenohFront.take_over`), and an owner superseded by a higher epoch steps
down (:meth:`ZenohFront.step_down`).

Who may connect and what each peer may put, query or subscribe to is zenoh's to enforce
(user/password, TLS, access control: :mod:`service.zenoh_security` builds the config and
refuses an open zenoh beside an HTTP token at start).
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import threading
import time
from typing import Annotated

import zenoh
from pydantic import AllowInfNan, BaseModel, ConfigDict, Strict, ValidationError

from .config import ZenohSettings
from .controller import BATCH_MAX_WAIT_NS, step_batch
from .errors import BadInputError, PlantNotFoundError, SlotConflictError
from .schemas import (
    Gain,
    Measurement,
    PlantConfig,
    Slot,
    StepBody,
    StepRequest,
    parse_step,
    step_of,
)
from .supervisor import without_shm
from .zenoh_frames import DOWNLINK_BINARY, UPLINK_BINARY, FrameError, encode_downlink, uplink_parts
from .zenoh_security import service_config

log = logging.getLogger("service.zenoh")

Finite = Annotated[float, Strict(), AllowInfNan(False)]

# The keys of SPEC §5 that the front takes, publishes and answers (openapi/asyncapi.yaml
# documents each; tests/test_zenoh_frames.py holds the two together).
INPUT_KEYS = ("wncs/{plant}/csi", "wncs/{plant}/sensor/{m}", "wncs/{plant}/ack/{n}",
              "wncs/{plant}/uplink")
OUTPUT_KEYS = ("wncs/{plant}/schedule", "wncs/{plant}/actuator/{n}/cmd",
               "wncs/{plant}/downlink")
QUERYABLE_KEYS = ("wncs/{plant}/step",)
SUBSCRIBED = "wncs/*/**"  # every input through one subscriber (see start)
_INPUTS = frozenset(k.split("/")[2] for k in INPUT_KEYS)
_CLOSING = frozenset(("csi", "uplink"))  # the keys whose message closes a slot
_ENC_JSON = zenoh.Encoding.APPLICATION_JSON
_ENC_DOWN = zenoh.Encoding(DOWNLINK_BINARY)


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class CsiMsg(_Msg):
    """``wncs/{plant}/csi``: the CSI of slot ``slot``, which it opens (closing the one before)."""

    slot: Slot
    csi: list[list[Gain]]


class SensorMsg(_Msg):
    """``wncs/{plant}/sensor/{m}``: sensor m's packet, sent in slot ``slot``."""

    slot: Slot
    value: Finite


class AckMsg(_Msg):
    """``wncs/{plant}/ack/{n}``: actuator n got its command of slot ``slot``."""

    slot: Slot


class _Pending:
    """Packets of the open slot of one plant, waiting for the next CSI."""

    __slots__ = ("slot", "meas", "acks", "_sent", "_of")

    def __init__(self, slot):
        self.slot = slot
        self.meas: dict[int, float] = {}
        self.acks: set[int] = set()
        self._sent: list[bool] = []
        self._of = None

    def sent(self, D_prev) -> list[bool]:  # noqa: N803 - the controller's name
        """Which devices had a channel in the open slot (read once per assignment)."""
        if self._of is not D_prev:
            self._sent, self._of = D_prev.any(axis=1).tolist(), D_prev
        return self._sent


class ZenohFront:
    def __init__(self, settings: ZenohSettings, services):
        self.settings = settings
        self.svc = services
        self.session = None
        self.running = False
        self._decl = []
        self._pub: dict[str, object] = {}
        self._pending: dict[str, _Pending] = {}
        self._task = None
        # what the callbacks handed over, under _lock; _armed: the slot task was woken
        self._inbox: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._armed = False
        # per plant under _lock: messages in the inbox, and those refused since the last
        # drain (a full queue, the plant's share full, or over the body limit)
        self._queued: dict[str, int] = {}
        self._queued_bytes = 0
        self._overflow: dict[str, int] = {}
        self._oversize: dict[str, int] = {}
        # a message is at most what HTTP takes as a body (the same /step bodies)
        self._max_bytes = (math.inf if services is None
                           else services.settings.security.max_body_bytes)
        self._wake: asyncio.Event | None = None
        # the batch window (slot.batch_window): each plant's latest slot-closing message
        # (a CSI or an uplink) by its receipt, and, while the slot task waits for a batch,
        # the active plants whose closing has not come yet (under _lock); _full is set
        # when the last of them comes
        self._last_close: dict[str, int] = {}
        # the window's share of the budget, read once (the settings do not change)
        self._share = 0.0 if services is None else services.settings.slot.batch_window
        self._expect: set[str] | None = None
        self._full: asyncio.Event | None = None
        # the plants with a closing in the inbox, and the receipt of its first (under _lock)
        self._closing_in: set[str] = set()
        self._first_close: int | None = None
        self._loop = None
        self._events = None  # the transport events listener (zenoh_sessions metric)
        self._refused: dict[str, int] = {}  # slots refused in a row, per plant (logged once)
        self._failures = 0  # messages that failed in a row (a bug: logged once a run)
        self._checks: set = set()  # the takeovers waiting for their reachability check
        self._cuts = 0  # this session's links that closed (zenoh's thread counts)
        # sharded (service.cluster): the subscriber and queryable of each plant it owns
        self._cluster = None
        self._own: dict[str, list] = {}

    # ------------------------------------------------------------------ life cycle
    async def start(self):
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._full = asyncio.Event()
        # the whole settings (the HTTP token too) for the start check, which may refuse
        conf, warnings = service_config(
            self.svc.settings.model_copy(update={"zenoh": self.settings}))
        without_shm(conf, self.settings.config)
        for w in warnings:
            log.warning("%s", w)
        # zenoh's own log (refused handshakes, ACL denials) on stdout when RUST_LOG asks
        zenoh.try_init_log_from_env()
        self.session = await asyncio.to_thread(zenoh.open, conf)
        s = self.session
        # what the service sees of who connects: sessions that authenticated and passed
        # the handshake (refused peers and what the ACL drops stay inside zenoh)
        self._events = s.info.declare_transport_events_listener(self._on_transport)
        # One subscriber for all inputs: zenoh runs each subscriber's callback on its
        # own thread, so separate csi / sensor / ack subscribers would lose the order
        # the simulator publishes in (all of slot t−1's packets before slot t's CSI).
        cluster = self.svc.cluster
        if cluster is not None and cluster.sharded:
            # only the plants it owns, so that zenoh routes each plant's traffic to its
            # owner alone; each plant's inputs still come through one subscriber
            try:
                cluster.start(s, self._loop)
            except Exception:  # refused: nothing of this instance stays on the network
                await asyncio.to_thread(s.close)
                self.session = None
                raise
            self._cluster = cluster
            cluster.on_lost = self._lost
            cluster.on_superseded = self.step_down
            cluster.on_heard = self._replicate_now
            self._resume(cluster)
        else:
            self._decl = [
                s.declare_subscriber(SUBSCRIBED, self._on_sample,
                                     allowed_origin=zenoh.Locality.REMOTE),
                s.declare_queryable(QUERYABLE_KEYS[0].replace("{plant}", "*"), self._on_query),
            ]
        self._task = asyncio.create_task(self._slot_task(), name="zenoh-slot-task")
        self.running = True
        log.info("zenoh %s up (listen %s, connect %s)", self.settings.mode,
                 self.settings.listen, self.settings.connect)

    async def stop(self):
        self.running = False
        for check in list(self._checks):  # the takeover checks waiting on the network
            check.cancel()
        if self._task is not None:
            self._task.cancel()
            try:
                await self._task
            except asyncio.CancelledError:
                pass
        if self._cluster is not None:
            self._cluster.stop()  # the tokens first: nobody sends to a leaving owner
        for d in self._decl + [d for ds in self._own.values() for d in ds] \
                + list(self._pub.values()):
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._decl, self._pub, self._own = [], {}, {}
        if self._events is not None:
            try:
                self._events.undeclare()
            except Exception:  # already gone with the session
                pass
            self._events = None
        if self.session is not None:
            await asyncio.to_thread(self.session.close)
            self.session = None

    # ------------------------------------------------------------------ zenoh threads
    def _on_transport(self, event):
        opened = event.kind == zenoh.SampleKind.PUT
        try:
            router = event.transport.whatami == zenoh.WhatAmI.ROUTER
        except Exception:  # the event without its transport: count it
            router = True
        if router:
            # a standby's takeover check sees a router link of its go or come back: the
            # owners' tokens it saw go were then the link's, not the owners'
            self._cuts += 1
        self.svc.metrics.zenoh_sessions.labels("opened" if opened else "closed").inc()

    def _on_sample(self, sample):
        key = str(sample.key_expr)
        # an uplink's form is its encoding (read here: the sample is not kept)
        self._hand_over(("sample", key, sample.payload.to_bytes(),
                         str(sample.encoding) if key.endswith("/uplink") else None,
                         time.perf_counter_ns()))

    def _on_query(self, query):
        payload = query.payload
        self._hand_over(("query", str(query.key_expr),
                         b"" if payload is None else payload.to_bytes(), query,
                         time.perf_counter_ns()))

    def _hand_over(self, item):
        """Queue a message for the slot task. Bounded: at most ``queue_size`` messages and
        ``queue_bytes`` bytes in all, ``plant_queue_size`` of one plant (a flood of one
        plant's keys cannot crowd out the others'); a payload over the HTTP body limit is
        not queued (malformed). The refused are counted per plant by the slot task."""
        key, n_bytes = item[1], len(item[2])
        parts = key.split("/", 2)
        plant = parts[1] if len(parts) > 1 else "?"
        z = self.settings
        wake = None
        with self._lock:
            queued = self._queued.get(plant, 0)
            if n_bytes > self._max_bytes:
                _tally(self._oversize, plant)
            elif (len(self._inbox) >= z.queue_size or queued >= z.plant_queue_size
                    or self._queued_bytes + n_bytes > z.queue_bytes):
                _tally(self._overflow, plant)
            else:
                self._inbox.append(item)
                self._queued[plant] = queued + 1
                self._queued_bytes += n_bytes
                if (self._share > 0 and item[0] == "sample" and len(parts) == 3
                        and parts[2] in _CLOSING):  # receipts kept only with a window
                    self._last_close[plant] = item[-1]
                    self._closing_in.add(plant)
                    if self._first_close is None:
                        self._first_close = item[-1]
                    if self._expect:
                        self._expect.discard(plant)
                        if not self._expect:
                            wake = self._full  # the batch the slot task waits for is full
            if wake is None:
                if self._armed:
                    return
                self._armed = True
                wake = self._wake
        try:
            self._loop.call_soon_threadsafe(wake.set)
        except RuntimeError:  # the loop closed while zenoh still delivered (shutdown)
            pass

    # ------------------------------------------------------------------ slot task
    async def _slot_task(self):
        while True:
            await self._wake.wait()
            self._wake.clear()
            try:
                await self._gather()
            except Exception:  # a bug in the wait must not stop the slot task: no wait
                self._failed("the batch window's wait")
            with self._lock:
                items = list(self._inbox)
                self._inbox.clear()
                self._closing_in, self._first_close = set(), None
                self._queued.clear()
                self._queued_bytes = 0
                overflow, self._overflow = self._overflow, {}
                oversize, self._oversize = self._oversize, {}
                self._armed = False
            for plant, n in overflow.items():
                self._drop(plant, "overflow", n)
            for plant, n in oversize.items():
                self._drop(plant, "malformed", n)
            self._drain(items)

    async def _gather(self) -> None:
        """With a batch window (``slot.batch_window`` > 0), wait for the slot-closing
        messages (CSI, uplinks) of the other active plants to share the batch.

        An active plant is one of this instance whose closing came within its last two
        slot budgets. The wait counts from the receipt of the oldest closing in the inbox
        and lasts the window's share of the shortest budget among the active plants,
        5 ms at most; it ends at once when every active plant has a closing in the inbox
        (a lone plant, or a fleet whose messages came in one burst, never waits out the
        window). The wait counts in each reply's ``timing_us.total``, as over HTTP.
        """
        share = self._share
        if share <= 0:
            return
        plants = self.svc.plants.plants
        with self._lock:
            first = self._first_close
            if first is None:
                return
            now = time.perf_counter_ns()
            expect, budget_ms = set(), math.inf
            for pid, t in list(self._last_close.items()):
                ctl = plants.get(pid)
                if ctl is None or now - t > 2e6 * ctl.slot_ms:
                    del self._last_close[pid]
                    continue
                budget_ms = min(budget_ms, ctl.slot_ms)
                expect.add(pid)
            expect -= self._closing_in
            if not expect:
                return
            delay = (first + min(share * budget_ms * 1e6, BATCH_MAX_WAIT_NS) - now) / 1e9
            if delay <= 0:
                return
            self._expect = expect
            self._full.clear()
        try:
            await asyncio.wait_for(self._full.wait(), delay)
        except TimeoutError:
            pass
        finally:
            with self._lock:
                self._expect = None

    def _drain(self, items) -> None:
        """Handle what the callbacks handed over, in order."""
        # the slots that CSI messages close wait here and are stepped together
        # (controller.step_batch: one actor run for the plants of a model); anything
        # else for one of those plants, and every query, first steps them, so each
        # plant still sees its messages in the order they came
        closing: list = []
        waiting: set[str] = set()
        for kind, key, payload, extra, t_recv in items:
            try:
                plant = key.split("/", 2)[1] if key.count("/") >= 2 else ""
                if closing and (kind == "query" or plant in waiting):
                    batch, closing, waiting = closing, [], set()
                    self._step_closing(batch)
                if kind == "query":
                    self._handle_query(key, payload, extra, t_recv)
                    continue
                job = self._handle_sample(key, payload, t_recv, extra)
                if job is not None:
                    closing.append(job)
                    waiting.add(job[0])
            except Exception:  # one bad message must not stop the front
                self._failed(key)
            else:
                self._failed_ok()
        if closing:
            try:
                self._step_closing(closing)
            except Exception:  # as above: the front goes on
                self._failed(f"the slot close of {len(closing)} plants")

    def _failed(self, what: str) -> None:
        """A message that hit a bug: counted (``wncs_zenoh_dropped_total``, reason
        ``error``); the traceback logged once per run of failures, not once a message."""
        key = what.split("/")
        self._drop(key[1] if len(key) > 2 else "?", "error")
        if self._failures == 0:
            log.exception("zenoh message on %s failed (the failures that follow are "
                          "counted, not logged, until a message succeeds)", what)
        self._failures += 1

    def _failed_ok(self) -> None:
        if self._failures:
            if self._failures > 1:
                log.warning("zenoh messages handled again, after %d failed",
                            self._failures)
            self._failures = 0

    def _drop(self, plant, reason, n=1):
        label = plant if plant in self.svc.plants else "?"
        self.svc.metrics.zenoh_dropped.labels(label, reason).inc(n)

    def _handle_sample(self, key, payload, t_recv, encoding=None):
        parts = key.split("/")
        if len(parts) < 3:  # wncs/{plant} alone: the subscriber's ** matches it too
            return self._drop(parts[-1], "malformed")
        plant, what = parts[1], parts[2]
        if what not in _INPUTS:
            return None  # outputs of this or another controller
        if plant not in self.svc.plants:
            return self._drop(plant, "unknown_plant")
        ctl = self.svc.plants.get(plant)
        if what == "uplink":
            if len(parts) != 3:
                return self._drop(plant, "malformed")
            return self._uplink(plant, ctl, payload, encoding, t_recv)
        try:
            if what == "csi" and len(parts) == 3:
                msg = CsiMsg.model_validate_json(payload)
            elif what == "sensor" and len(parts) == 4:
                msg = SensorMsg.model_validate_json(payload)
                idx = int(parts[3])
            elif what == "ack" and len(parts) == 4:
                msg = AckMsg.model_validate_json(payload)
                idx = int(parts[3])
            else:
                return self._drop(plant, "malformed")
        except (ValidationError, ValueError):
            return self._drop(plant, "malformed")
        pend = self._pending.get(plant)
        if pend is None or pend.slot != ctl.slot:
            pend = self._pending[plant] = _Pending(ctl.slot)
        if what == "csi":
            return self._closing(plant, ctl, pend, msg, t_recv)
        # a packet of slot msg.slot: only the open slot (the last answered) accepts it
        if ctl.slot is None or msg.slot < ctl.slot:
            return self._drop(plant, "late")
        if msg.slot > ctl.slot:
            return self._drop(plant, "malformed")
        sc = ctl.sc
        if what == "sensor":
            if not 0 <= idx < sc.M or not pend.sent(ctl.D_prev)[idx]:
                return self._drop(plant, "unscheduled")
            if idx in pend.meas:
                return self._drop(plant, "duplicate")
            pend.meas[idx] = msg.value
        else:
            if not 0 <= idx < sc.N or not pend.sent(ctl.D_prev)[sc.M + idx]:
                return self._drop(plant, "unscheduled")
            if idx in pend.acks:
                return self._drop(plant, "duplicate")
            pend.acks.add(idx)

    def _closing(self, plant, ctl, pend, msg: CsiMsg, t_recv: int):
        """The step that the CSI of slot s asks for, ``(plant, controller, request, t_recv)``,
        or None when the message is dropped."""
        s = msg.slot
        if ctl.slot is not None and s <= ctl.slot:
            self._drop(plant, "duplicate" if s == ctl.slot else "late")
            return None
        if ctl.slot is not None and s == ctl.slot + 1:
            meas = [Measurement.model_construct(sensor=m, value=v)
                    for m, v in sorted(pend.meas.items())]
            acks = sorted(pend.acks)
        else:
            # first slot, or a gap: slot s−1 scheduled nothing; what waited is late
            lost = len(pend.meas) + len(pend.acks)
            if lost:
                self._drop(plant, "late", lost)
            meas, acks = [], []
        req = StepRequest.model_construct(slot=s, csi=msg.csi, measurements=meas, acks=acks)
        return plant, ctl, req, None, t_recv, None

    def _uplink(self, plant, ctl, payload: bytes, encoding, t_recv: int):
        """The step an uplink frame asks for, as :meth:`_closing`; the slot semantics of
        HTTP, the refusals dropped and counted: an older slot is ``late``, the open one
        again ``duplicate`` (whatever its body: nothing changes), a frame that does not
        parse ``malformed`` (and so, once stepped, one the plant refuses)."""
        binary = encoding == UPLINK_BINARY
        try:
            req = _request(payload, binary)
        except (ValidationError, FrameError):
            return self._drop(plant, "malformed")
        if ctl.slot is not None and req.slot <= ctl.slot:
            return self._drop(plant, "duplicate" if req.slot == ctl.slot else "late")
        pend = self._pending.get(plant)
        if pend is not None and (pend.meas or pend.acks):
            # per-device packets of the open slot: the frame closes it without them
            self._drop(plant, "late", len(pend.meas) + len(pend.acks))
            self._pending[plant] = _Pending(ctl.slot)
        return plant, ctl, req, payload, t_recv, "binary" if binary else "json"

    def _step_closing(self, closing: list) -> None:
        """Step the slots of :meth:`_closing` together; publish each plant's schedule and
        commands."""
        self.svc.metrics.batch_size.observe(len(closing))
        results = step_batch([(ctl, req, raw, t_recv) for _, ctl, req, raw, t_recv, _ in closing])
        for (plant, ctl, req, _, _, form), res in zip(closing, results, strict=True):
            if isinstance(res, (BadInputError, SlotConflictError)):
                # once per run of refusals: a flood of refused frames is counted, not logged
                n = self._refused.get(plant, 0)
                if n == 0:
                    log.warning("plant %s slot %d over zenoh refused: %s (the refusals that "
                                "follow it are counted, not logged)", plant, req.slot, res)
                self._refused[plant] = n + 1
                self._drop(plant, "malformed")
                continue
            if isinstance(res, Exception):
                log.error("zenoh step of plant %s failed", plant, exc_info=res)
                continue
            n = self._refused.pop(plant, 0)
            if n > 1:
                log.warning("plant %s stepped over zenoh again, after %d refused slots",
                            plant, n)
            self._published(plant, ctl, req.slot, *res, form)

    def _published(self, plant, ctl, s, body, stepped, form=None):
        pend = self._pending[plant] = _Pending(ctl.slot)
        if self.svc.store is not None and stepped:
            self.svc.store.stepped(ctl)
        cluster, epoch = self._cluster, None
        if cluster is not None:
            if stepped:
                cluster.replicate(ctl)
            body = cluster.stamp(plant, body)
            epoch = cluster.epochs.get(plant, 0)
        if form is not None:  # an uplink's slot: the reply on the downlink, in its form
            if form == "binary":
                self._publish(f"wncs/{plant}/downlink", encode_downlink(json.loads(body)),
                              _ENC_DOWN, None if epoch is None else str(epoch).encode())
            else:
                self._publish(f"wncs/{plant}/downlink", body)
            return
        self._publish(f"wncs/{plant}/schedule", body)
        sc = ctl.sc
        sent = pend.sent(ctl.D_prev)  # also what the slot's packets are checked against
        for n in range(sc.N):
            if sent[sc.M + n]:
                self._publish(f"wncs/{plant}/actuator/{n}/cmd",
                              _cmd(s, ctl.u_prev_tx[n], epoch))

    def claim(self, plant_id: str, epoch: int | None = None) -> None:
        """Sharded: subscribe to a plant this instance now owns, answer its step queries,
        and announce it (the token last, once its traffic has somewhere to go); its
        snapshot goes to its standby."""
        if self._cluster is None or self.session is None:
            return
        s = self.session
        if plant_id not in self._own:
            self._own[plant_id] = [
                s.declare_subscriber(f"wncs/{plant_id}/**", self._on_sample,
                                     allowed_origin=zenoh.Locality.REMOTE),
                s.declare_queryable(QUERYABLE_KEYS[0].format(plant=plant_id), self._on_query),
            ]
        self._cluster.claim(plant_id, epoch)
        if plant_id in self.svc.plants:
            self._cluster.replicate(self.svc.plants.get(plant_id), now=True)

    def _resume(self, cluster) -> None:
        """At start, sharded: claim the plants restored from the state directory, and take
        over those whose snapshot this standby kept while nobody serves them. A plant that
        another instance holds at a higher epoch is not claimed (it was taken over while
        this instance was away); one of which a standby's snapshot is newer than the state
        file (this instance's plant taken over, and its taker gone since) resumes from that
        snapshot; one nobody holds resumes at the epoch rule's (Cluster.resume_epoch)."""
        for plant_id in list(self.svc.plants.plants):
            if cluster.superseded(plant_id) is not None:
                self.step_down(plant_id)  # taken over while this instance was away
                continue
            rep = cluster.replica_info(plant_id)
            own = cluster.epochs.get(plant_id, 0)
            if rep is not None and rep[1] > own and cluster.holder(plant_id) is None:
                log.warning("plant %s: the snapshot of instance %s (epoch %d) is newer than "
                            "this instance's state file (epoch %d): resumed from it",
                            plant_id, rep[0], rep[1], own)
                self.forget(plant_id, retire=False)
                self.svc.plants.delete(plant_id)
                self.take_over(plant_id)
                continue
            cluster.drop_replica(plant_id)
            self.claim(plant_id, None if cluster.holder(plant_id) is not None
                       else cluster.resume_epoch(plant_id, own))
        for plant_id in cluster.replicas():
            if plant_id in self.svc.plants or cluster.holder(plant_id) is not None:
                continue
            rep = cluster.replica_info(plant_id)
            if rep is not None and rep[0] in cluster.alive:
                # its owner answers and does not serve it: deleted, or handed on
                cluster.drop_replica(plant_id)
            else:
                self.take_over(plant_id)  # its owner went while this standby was away

    def _lost(self, plant_id: str) -> None:
        """The owner's token of a plant this instance stands by for went: taken over once
        the router is known to still hold this instance's own token and no router link of
        this instance went or came meanwhile (a router that stops undeclares every token
        first, and a restarted one knows only the tokens declared again since: neither is
        an owner's failure)."""
        task = asyncio.create_task(self._confirm_lost(plant_id, self._cuts))
        self._checks.add(task)
        task.add_done_callback(self._checks.discard)

    async def _confirm_lost(self, plant_id: str, cuts: int) -> None:
        cluster = self._cluster
        # a router that stops closes its links one after another: the owners' first, this
        # instance's a few milliseconds later
        await asyncio.sleep(self.svc.settings.cluster.takeover_settle_ms / 1e3)
        for _ in range(LOST_PROBES):
            if cluster is None or plant_id in self.svc.plants or not cluster.connected() \
                    or self._cuts != cuts:
                break
            if await asyncio.to_thread(cluster.reachable):
                if self._cuts == cuts:
                    return self.take_over(plant_id)
                break
        # the router's answer can miss a probe; a router that stops has closed its links
        # by now: no link of this instance gone meanwhile and nobody holds the plant, the
        # owner is gone
        await asyncio.sleep(LOST_GRACE_S)
        if cluster is not None and self._cuts == cuts and cluster.connected() \
                and cluster.holder(plant_id) is None:
            return self.take_over(plant_id)
        log.warning("the token of plant %s went while this instance was cut off from the "
                    "network: taken over only if its owner is not back %.0f s after this "
                    "instance is", plant_id, self.svc.settings.cluster.rejoin_grace_s)
        await self._after_rejoin(plant_id)

    async def _after_rejoin(self, plant_id: str) -> None:
        """A plant whose owner's token went while this standby was cut off: once this
        instance has been back on the network for ``cluster.rejoin_grace_s`` (the owner's
        session has reconnected by then if it lives: zenoh retries at most every 4 s) and
        nobody holds the plant, taken over if the owner's instance token is gone too; an
        owner that lives and does not serve it deleted it or handed it on (the snapshot
        goes)."""
        cluster = self._cluster
        back_since = None
        while self.running and cluster is not None and cluster is self._cluster:
            await asyncio.sleep(REJOIN_POLL_S)
            if plant_id in self.svc.plants or cluster.holder(plant_id) is not None:
                return  # its owner, or another instance, serves it again
            if not cluster.connected():
                back_since = None
                continue
            now = time.monotonic()
            back_since = now if back_since is None else back_since
            if now - back_since < self.svc.settings.cluster.rejoin_grace_s:
                continue
            if not await asyncio.to_thread(cluster.reachable):
                back_since = None
                continue
            rep = cluster.replica_info(plant_id)
            if rep is None:
                return  # no snapshot left to resume from (the plant was deleted)
            if await asyncio.to_thread(cluster.lives, rep[0]):
                if cluster.holder(plant_id) is None:
                    log.warning("plant %s: its owner %s is back and does not serve it: "
                                "its snapshot is dropped", plant_id, rep[0])
                    cluster.drop_replica(plant_id)
                return
            log.warning("plant %s: its owner %s did not come back with the network: "
                        "taken over", plant_id, rep[0])
            return self.take_over(plant_id)

    def take_over(self, plant_id: str) -> None:
        """A standby's takeover of ``plant_id``, whose owner's token vanished: the plant
        built from its latest replicated snapshot, at that snapshot's epoch + 1, claimed
        (token, subscriber, queryable). The next slot it gets is a gap from the snapshot's
        slot: the slots since are lost, as after a restart."""
        cluster = self._cluster
        if cluster is None or plant_id in self.svc.plants:
            return
        holder = cluster.holder(plant_id)
        if holder is not None or not cluster.connected():
            log.info("plant %s not taken over: %s", plant_id, "this instance is cut off"
                     if holder is None else f"instance {holder} serves it")
            return
        snap = cluster.replica(plant_id)
        if snap is None:
            log.info("plant %s not taken over: no snapshot of it", plant_id)
            return
        # above every epoch seen of the plant: the actuators may have heard any of them
        epoch = max(int(snap.get("epoch", 0)), cluster.seen.get(plant_id, 0)) + 1
        try:
            ctl = self.svc.plants.put(plant_id, PlantConfig.model_validate(snap["config"]))
            if snap.get("scenario_hash") != ctl.sc.content_hash():
                self.svc.plants.delete(plant_id)
                log.error("the replicated state of plant %s is for another scenario: not "
                          "taken over", plant_id)
                return
            ctl.restore(snap)
        except Exception:  # a snapshot that does not build: nothing half made stays
            log.exception("cannot take over plant %s", plant_id)
            if plant_id in self.svc.plants:
                self.svc.plants.delete(plant_id)
            return
        self.claim(plant_id, epoch)
        if self.svc.store is not None:
            self.svc.store.save(ctl)
        log.warning("took over plant %s from instance %s at slot %s (epoch %d)", plant_id,
                    snap.get("owner"), ctl.slot, epoch)

    def _replicate_now(self, plant_id: str) -> None:
        """A standby now hears ``plant_id``'s state key: its snapshot goes at once."""
        if self._cluster is not None and plant_id in self.svc.plants:
            self._cluster.replicate(self.svc.plants.get(plant_id), now=True)

    def step_down(self, plant_id: str) -> None:
        """``plant_id`` is served by another instance at a higher epoch: stop serving it
        (no more commands, the token gone; HTTP answers 307 to the new owner)."""
        cluster = self._cluster
        if cluster is None or plant_id not in self.svc.plants:
            return
        other = cluster.superseded(plant_id)
        if other is None:
            return
        log.warning("plant %s is served by instance %s at a higher epoch: this instance "
                    "(epoch %d) steps down", plant_id, other, cluster.epochs.get(plant_id, 0))
        if self.svc.store is not None:
            # its state file records the epoch that superseded it: restarted when nobody
            # holds the plant, this instance resumes above it (Cluster.resume_epoch)
            self.svc.store.save(self.svc.plants.get(plant_id))
        self.forget(plant_id, retire=False)
        self.svc.plants.delete(plant_id)

    def forget(self, plant_id: str, retire: bool = True) -> None:
        """A deleted plant: its open slot and its publishers go (its messages are then
        dropped as for an unknown plant; sharded, they are no longer routed here, and its
        standby drops its snapshot unless ``retire`` is false: a step-down)."""
        if self._cluster is not None:
            if retire:
                self._cluster.retire(plant_id)
            else:
                self._cluster.release(plant_id)
            for d in self._own.pop(plant_id, ()):
                try:
                    d.undeclare()
                except Exception:  # the session may be closing
                    pass
        self._pending.pop(plant_id, None)
        self._refused.pop(plant_id, None)
        prefix = f"wncs/{plant_id}/"
        for key in [k for k in self._pub if k.startswith(prefix)]:
            try:
                self._pub.pop(key).undeclare()
            except Exception:  # the session may be closing
                pass

    def _publish(self, key, payload: bytes, encoding=None, attachment=None):
        pub = self._pub.get(key)
        if pub is None:
            pub = self._pub[key] = self.session.declare_publisher(key, encoding=_ENC_JSON)
        if encoding is None:
            pub.put(payload)
        elif attachment is None:
            pub.put(payload, encoding=encoding)
        else:
            pub.put(payload, encoding=encoding, attachment=attachment)

    def _handle_query(self, key, payload, query, t_recv):
        parts = key.split("/")
        try:
            if len(parts) != 3:
                raise PlantNotFoundError(key)
            ctl = self.svc.plants.get(parts[1])
            enc = query.encoding
            binary = enc is not None and str(enc) == UPLINK_BINARY
            try:
                req = _request(payload, binary)
            except FrameError as e:
                return self._reply_err(query, 422, [{"loc": ["body"], "msg": str(e),
                                                     "type": "frame"}])
            except ValidationError as e:
                errs = e.errors(include_url=False, include_context=False, include_input=False)
                detail = [{"loc": ["body", *err["loc"]], "msg": err["msg"], "type": err["type"]}
                          for err in errs]
                return self._reply_err(query, 422, detail)
            body, stepped = ctl.step(req, payload, t_recv)
            if stepped:
                self._pending[parts[1]] = _Pending(ctl.slot)
                if self.svc.store is not None:
                    self.svc.store.stepped(ctl)
            attachment = None
            if self._cluster is not None:
                if stepped:
                    self._cluster.replicate(ctl)
                body = self._cluster.stamp(parts[1], body)
                attachment = str(self._cluster.epochs.get(parts[1], 0)).encode()
            if binary and attachment is not None:
                query.reply(query.key_expr, encode_downlink(json.loads(body)),
                            encoding=_ENC_DOWN, attachment=attachment)
            elif binary:
                query.reply(query.key_expr, encode_downlink(json.loads(body)),
                            encoding=_ENC_DOWN)
            else:
                query.reply(query.key_expr, body, encoding=_ENC_JSON)
        except BadInputError as e:
            self._reply_err(query, 422, e.detail())
        except SlotConflictError as e:
            self._reply_err(query, 409, str(e))
        except PlantNotFoundError as e:
            self._reply_err(query, 404, str(e))
        finally:
            query.drop()

    @staticmethod
    def _reply_err(query, status, detail):
        query.reply_err(json.dumps({"status": status, "detail": detail}).encode(),
                        encoding=_ENC_JSON)


LOST_PROBES = 3  # reachability probes before a standby waits LOST_GRACE_S instead
LOST_GRACE_S = 0.5
REJOIN_POLL_S = 0.5  # how often a standby cut off from the network looks again
_TALLIED = 1024  # plant names counted apart between two drains; the rest count as '?'


def _tally(counts: dict, plant: str) -> None:
    """Count one refused message of ``plant`` (a flood of made-up plant names adds no
    more than _TALLIED keys)."""
    if plant not in counts and len(counts) >= _TALLIED:
        plant = "?"
    counts[plant] = counts.get(plant, 0) + 1


def _request(payload: bytes, binary: bool) -> StepBody:
    """The /step body of an uplink or a query: JSON parsed as HTTP parses it
    (:func:`service.schemas.parse_step`), or the binary layout
    (:func:`service.zenoh_frames.uplink_parts`) given the same checks as JSON."""
    if not binary:
        return parse_step(payload)
    s, csi, sensors, values, acks = uplink_parts(payload)
    return step_of(
        {"slot": s, "csi": csi, "acks": acks,
         "measurements": [{"sensor": m, "value": v} for m, v in zip(sensors, values, strict=True)]})


def _cmd(slot: int, u, epoch: int | None = None) -> bytes:
    """The actuator command's payload, as ``json.dumps({"slot", "u"})`` writes it (with
    ``"epoch"`` after them, sharded)."""
    u = float(u)
    if epoch is not None:
        return json.dumps({"slot": slot, "u": u, "epoch": epoch}).encode()
    if math.isfinite(u):
        return f'{{"slot": {slot}, "u": {u!r}}}'.encode()
    return json.dumps({"slot": slot, "u": u}).encode()

