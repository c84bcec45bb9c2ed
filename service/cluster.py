"""Scale-out: which instance owns a plant, who owns what now, and the HTTP answer for a
plant owned elsewhere (docs/service.md, Scale-out).

The rule (:func:`owner_by_rule`): a plant named in ``cluster.assign`` belongs to the
instance named there; any other plant to the instance of highest rendezvous weight,
the first 8 bytes of SHA-256 over ``instance + "\\0" + plant`` read as a big-endian
integer (ties, never seen, to the smaller name). Adding or removing an instance moves
only the plants that it gains or had. With no ``cluster.instances`` the one instance
owns every plant and nothing here touches zenoh.

Discovery is zenoh's: an instance declares the liveliness token
``wncs/@owner/{plant}/{instance}/{epoch}`` for each plant it serves and
``wncs/@instance/{instance}`` for itself, and answers the query
``wncs/@instance/{instance}`` with its HTTP address. ``@owner`` and ``@instance`` are
verbatim chunks: no wildcard matches them (``wncs/**`` does not), so the plants' key
space, its subscribers and ACL rules never see these keys, and the keys must be named
as they are. :class:`Cluster` keeps the view from a liveliness subscriber (its callback
only updates a dict) and :class:`ClusterRedirect` answers 307 for a plant that another
instance holds.

Fenced failover: an instance named in another's ``cluster.standby_for`` keeps the latest
snapshot of each of that instance's plants, which the owner publishes on
``wncs/@state/{owner}/{plant}`` every ``state.every`` stepped slots (the snapshot of
:mod:`service.persistence`, with its ``epoch`` and ``owner``; a zenoh delete when the plant
is deleted). When the owner's token of a plant vanishes, :attr:`Cluster.on_lost` is called
on the event loop and the front takes the plant over from the snapshot at the snapshot's
epoch + 1. An owner that sees a token of a higher epoch for one of its plants (or of the
same epoch from an instance of a smaller name) is superseded (:attr:`Cluster.on_superseded`)
and steps down. Replies and commands carry the epoch (:meth:`Cluster.stamp`); unsharded,
nothing carries one. Imports nothing of the simulator.
"""

from __future__ import annotations

import asyncio
import hashlib
import json
import logging
import re
import threading
from pathlib import Path
from urllib.parse import parse_qs

from .config import Settings
from .persistence import atomic_write
from .schemas import PLANT_ID

log = logging.getLogger("service.cluster")

OWNER_KEY = "wncs/@owner/{plant}/{instance}/{epoch}"
INSTANCE_KEY = "wncs/@instance/{instance}"
STATE_KEY = "wncs/@state/{instance}/{plant}"
RETIRED = "retired"  # the epoch chunk of the token that says a plant was deleted
RETIRED_S = 10.0  # how long that token stays (the standbys have long seen it by then)
STANDBY_DIR = "standby"  # {state.dir}/standby/{owner}/{plant}.json: a standby's snapshots
CLUSTER_KEYS = (OWNER_KEY, INSTANCE_KEY, STATE_KEY)  # in openapi/asyncapi.yaml, both ways
_PLANT = re.compile(PLANT_ID)


class ClusterError(ValueError):
    """A scale-out setting that cannot work; the message names the fix."""


def weight(instance: str, plant_id: str) -> int:
    """The rendezvous weight of ``plant_id`` on ``instance``."""
    digest = hashlib.sha256(f"{instance}\0{plant_id}".encode()).digest()
    return int.from_bytes(digest[:8], "big")


def owner_by_rule(plant_id: str, instances, assign=None) -> str:
    """The instance that owns ``plant_id``: ``assign``'s, else the highest weight."""
    if assign and plant_id in assign:
        return assign[plant_id]
    return max(sorted(instances), key=lambda i: weight(i, plant_id))


def default_url(host: str, port: int) -> str:
    import socket

    if host in ("", "0.0.0.0", "::"):
        host = socket.getfqdn()
    return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"


class Cluster:
    """This instance's place in the cluster: the rule, and the view of the tokens."""

    def __init__(self, settings: Settings, metrics=None):
        c = settings.cluster
        self.metrics = metrics  # service.metrics.Metrics: takeovers, step-downs, epochs
        self.name = c.instance
        self.instances = tuple(c.instances) or (c.instance,)
        self.assign = dict(c.assign)
        self.sharded = c.sharded
        self.url = c.url or default_url(settings.host, settings.port)
        if self.sharded and not settings.zenoh.enabled:
            raise ClusterError("WNCS_CLUSTER__INSTANCES shards the plants over zenoh, which "
                               "is off: join the instances' network with --connect (a router) "
                               "or --listen (WNCS_ZENOH__ENABLED)")
        self.standby_for = frozenset(c.standby_for)
        self.every = settings.state.every
        self._lock = threading.Lock()
        # plant -> {instance: epoch} of the tokens the other instances declare
        self._held: dict[str, dict[str, int]] = {}
        self._urls: dict[str, str] = {self.name: self.url}
        self._tokens: dict[str, tuple[int, object]] = {}  # plant -> (epoch, token)
        self._retired: dict[str, object] = {}  # plant -> its 'retired' token (deleted)
        self.epochs: dict[str, int] = {}  # the epoch of each plant this instance serves
        # plant -> the highest epoch this instance has seen of it: in a token, a replicated
        # snapshot, its own claims and state file (the epoch rule: docs/service.md)
        self.seen: dict[str, int] = {}
        self.alive: set[str] = set()  # the instances that answered at start
        self.mode = settings.zenoh.mode
        # standby, under _lock: the latest valid snapshot of each plant (parsed), what came
        # and waits for the replica thread (plant -> (owner, bytes, or None: a delete)),
        # and the plant that thread is reading now
        self._replicas: dict[str, dict] = {}
        self._incoming: dict[str, tuple[str, bytes | None]] = {}
        self._reading: str | None = None
        self._cv = threading.Condition(self._lock)
        self._closing = False
        self._thread: threading.Thread | None = None
        self._bad = 0  # refused snapshots of the current run of refusals (logged once)
        self._disk_failed = 0
        self._replica_dir = (Path(settings.state.dir) / STANDBY_DIR
                             if settings.state.dir is not None and self.standby_for else None)
        self._state_dir = None if settings.state.dir is None else Path(settings.state.dir)
        self._since: dict[str, int] = {}
        self._pubs: dict[str, object] = {}
        self._heard: dict[str, bool] = {}  # plant -> its state key has a subscriber
        self._listeners: dict[str, object] = {}  # plant -> the matching listener of _pubs'
        self._decl: list = []
        self._session = None
        self._loop = None
        # called on the event loop with the plant's id (set by the zenoh front)
        self.on_lost = None  # the owner of a plant this instance stands by for went
        self.on_heard = None  # a standby now hears the state key of a plant served here
        self.on_superseded = None  # another instance serves one of ours at a higher epoch
        # what every instance of one cluster must agree on, compared at start
        self.rule = hashlib.sha256(json.dumps(
            {"instances": sorted(self.instances), "assign": sorted(self.assign.items())}
        ).encode()).hexdigest()[:16]

    # ------------------------------------------------------------------ the rule
    def rule_owner(self, plant_id: str) -> str:
        return owner_by_rule(plant_id, self.instances, self.assign)

    def owns(self, plant_id: str) -> bool:
        """Whether the rule gives ``plant_id`` to this instance (always, unsharded)."""
        return not self.sharded or self.rule_owner(plant_id) == self.name

    # ------------------------------------------------------------------ zenoh
    def start(self, session, loop=None) -> None:
        """Announce this instance and follow the others' plant tokens (sharded only).

        Refuses (:class:`ClusterError`) when an instance of the same name already answers
        on the network, or one that shards by other instances or assignments: either
        would put a plant on two instances, or send its requests back and forth."""
        self._session = session
        self._loop = loop
        for info in self._infos(INSTANCE_KEY.format(instance="*")):
            self.alive.add(info["instance"])
            if info["instance"] == self.name:
                raise ClusterError(f"an instance named {self.name} already answers on the "
                                   f"zenoh network ({info['url']}): give each instance its "
                                   "own WNCS_CLUSTER__INSTANCE (--instance)")
            if info.get("rule") != self.rule:
                raise ClusterError(f"instance {info['instance']} ({info['url']}) shards over "
                                   "other instances or assignments: start every instance with "
                                   "the same WNCS_CLUSTER__INSTANCES and WNCS_CLUSTER__ASSIGN")
        live = session.liveliness()
        key = INSTANCE_KEY.format(instance=self.name)
        owners = OWNER_KEY.format(plant="*", instance="*", epoch="*")
        # the tokens already out, before this instance claims anything: a plant that
        # another instance took over while this one was away is not claimed again
        for reply in live.get(owners, timeout=1.0):
            if reply.ok is not None:
                self._token(str(reply.ok.key_expr), True, notify=False)
        self._seen_in_files()
        if self.standby_for:
            self._load_replicas()
            self._closing = False
            self._thread = threading.Thread(target=self._replica_thread,
                                            name="standby-replicas", daemon=True)
            self._thread.start()
        self._decl = [
            session.declare_queryable(key, self._on_info),
            live.declare_subscriber(owners, self._on_token, history=True),
            *[session.declare_subscriber(STATE_KEY.format(instance=i, plant="*"),
                                         self._on_replica) for i in sorted(self.standby_for)],
            live.declare_token(key),
        ]

    def stop(self) -> None:
        for d in [*(t for _, t in self._tokens.values()), *self._retired.values(),
                  *self._listeners.values(), *self._pubs.values(), *reversed(self._decl)]:
            try:
                d.undeclare()
            except Exception:  # already gone with the session
                pass
        self._tokens, self._pubs, self._decl, self._session = {}, {}, [], None
        self._retired, self._listeners, self._heard = {}, {}, {}
        if self._thread is not None:  # what came is written before the thread ends
            with self._cv:
                self._closing = True
                self._cv.notify_all()
            self._thread.join(timeout=10)
            self._thread = None

    def claim(self, plant_id: str, epoch: int | None = None) -> None:
        """Declare this instance the owner of ``plant_id`` at ``epoch`` (default: the one
        it has; idempotent)."""
        if self._session is None:
            return
        epoch = self.epochs.get(plant_id, 0) if epoch is None else epoch
        gone = self._retired.pop(plant_id, None)  # created again after a delete
        if gone is not None:
            _undeclare(gone)
        old = self._tokens.get(plant_id)
        if self.metrics is not None and self.sharded:
            if epoch > self.epochs.get(plant_id, 0):  # a higher epoch than it had: taken over
                self.metrics.takeovers.labels(plant_id).inc()
            self.metrics.epoch.labels(plant_id).set(epoch)
        self.epochs[plant_id] = epoch
        self._see(plant_id, epoch)
        if old is not None and old[0] == epoch:
            return
        key = OWNER_KEY.format(plant=plant_id, instance=self.name, epoch=epoch)
        self._tokens[plant_id] = (epoch, self._session.liveliness().declare_token(key))
        if old is not None:
            _undeclare(old[1])

    def release(self, plant_id: str) -> None:
        """No longer announce ``plant_id`` (deleted, or served by another instance now)."""
        if self.metrics is not None and plant_id in self.epochs:
            if self.superseded(plant_id) is not None:  # another serves it: a step-down
                self.metrics.stepdowns.labels(plant_id).inc()
            self.metrics.epoch.remove_by_labels({"plant": plant_id})
        old = self._tokens.pop(plant_id, None)
        self.epochs.pop(plant_id, None)
        self._since.pop(plant_id, None)
        pub = self._pubs.pop(plant_id, None)
        self._heard.pop(plant_id, None)
        listener = self._listeners.pop(plant_id, None)
        if listener is not None:
            _undeclare(listener)
        if pub is not None:
            _undeclare(pub)
        if old is not None:
            _undeclare(old[1])

    def retire(self, plant_id: str) -> None:
        """A deleted plant: its standby drops its snapshot, so that the end of its token is
        not read as a failure. The token ``wncs/@owner/{plant}/{instance}/retired`` is
        declared before the plant's token goes: tokens of one session reach a liveliness
        subscriber in the order they were declared and undeclared, which a put on the
        state key (also sent, a zenoh delete) does not promise beside them."""
        if self._session is not None and self.sharded and plant_id in self._tokens:
            try:
                self._session.delete(STATE_KEY.format(instance=self.name, plant=plant_id))
                tok = self._session.liveliness().declare_token(
                    OWNER_KEY.format(plant=plant_id, instance=self.name, epoch=RETIRED))
            except Exception:  # the session may be closing
                tok = None
            if tok is not None:
                old = self._retired.pop(plant_id, None)
                if old is not None:
                    _undeclare(old)
                self._retired[plant_id] = tok
                if self._loop is not None:
                    self._loop.call_later(RETIRED_S, self._unretire, plant_id, tok)
        self.release(plant_id)

    def _unretire(self, plant_id: str, tok) -> None:
        if self._retired.get(plant_id) is tok:
            del self._retired[plant_id]
            _undeclare(tok)

    # ------------------------------------------------------------------ failover
    def replicate(self, ctl, now: bool = False) -> None:
        """Called after every stepped slot of a plant this instance serves (``now``: after
        create and reset): every ``state.every`` slots its snapshot goes to its standby."""
        if self._session is None or not self.sharded:
            return
        n = self._since.get(ctl.id, 0) + 1
        if n < self.every and not now:
            self._since[ctl.id] = n
            return
        self._since[ctl.id] = 0
        try:
            pub = self._pubs.get(ctl.id)
            if pub is None:
                pub = self._pubs[ctl.id] = self._session.declare_publisher(
                    STATE_KEY.format(instance=self.name, plant=ctl.id))
                # whether any standby (or other subscriber) hears the key, kept up to date
                # by zenoh: a snapshot nobody would get is not taken
                self._listeners[ctl.id] = pub.declare_matching_listener(
                    lambda st, pid=ctl.id: self._matching(pid, st.matching))
                self._heard.setdefault(ctl.id, pub.matching_status.matching)
            if not self._heard.get(ctl.id, True):
                return
            pub.put(json.dumps(self.annotate(ctl.snapshot())).encode())
        except Exception:  # a snapshot not sent must not cost the slot's reply
            log.exception("cannot replicate the state of plant %s", ctl.id)

    def _matching(self, plant_id: str, matching: bool) -> None:
        # zenoh's thread: a subscriber of the plant's state key came (a standby started, or
        # zenoh learnt of it after the publisher's first snapshot, which it then skipped):
        # the snapshot goes at once, not S slots later
        heard, self._heard[plant_id] = self._heard.get(plant_id), matching
        if matching and not heard:
            self._notify(self.on_heard, plant_id)

    def annotate(self, snap: dict) -> dict:
        """A snapshot with this instance's epoch of its plant, its name, and the highest
        epoch it has seen of the plant (sharded)."""
        if self.sharded:
            plant = snap.get("plant")
            snap["epoch"] = epoch = self.epochs.get(plant, 0)
            snap["owner"] = self.name
            snap["seen"] = max(epoch, self.seen.get(plant, 0))
        return snap

    def resume_epoch(self, plant_id: str, epoch: int) -> int:
        """The epoch at which this instance serves ``plant_id`` that it held at ``epoch``
        (its state file's, a snapshot's) while nobody else holds it: ``epoch`` itself
        unless a higher one has been seen, else the highest seen + 1, so that the actuators,
        which may have heard that epoch, take its commands."""
        top = self.seen.get(plant_id, 0)
        return epoch if top <= epoch else top + 1

    def connected(self) -> bool:
        """Whether this instance still reaches the network: as a client, a router. A
        client that lost its router sees every other instance's token go at once; that is
        not a failure of the owners (peers: always true, a lost peer may be the owner)."""
        if self._session is None:
            return False
        if self.mode != "client":
            return True
        try:
            return bool(list(self._session.info.routers_zid()))
        except Exception:  # the session is closing
            return False

    def reachable(self) -> bool:
        """Whether this instance's router still holds its token (blocks, briefly: run it off
        the event loop). A router that stops undeclares every token it routed before its
        links close, so a standby sees the owners' tokens go while it still looks
        connected; asked then, the router no longer answers for this instance's own token.
        A client's liveliness query for its own token is answered by its session and once
        more by its router (eclipse-zenoh 1.x, tested in tests/test_failover_gaps.py)."""
        if not self.connected():
            return False
        if self.mode != "client":
            return True
        try:
            replies = self._session.liveliness().get(
                INSTANCE_KEY.format(instance=self.name), timeout=1.0)
            return sum(r.ok is not None for r in replies) >= 2
        except Exception:  # the session is closing
            return False

    def lives(self, instance: str) -> bool:
        """Whether ``instance``'s own token is on the network now (blocks up to a second:
        run it off the event loop)."""
        if self._session is None:
            return False
        try:
            return any(r.ok is not None for r in self._session.liveliness().get(
                INSTANCE_KEY.format(instance=instance), timeout=1.0))
        except Exception:  # the session is closing
            return False

    def _see(self, plant_id: str, epoch: int) -> None:
        if epoch > self.seen.get(plant_id, -1):
            self.seen[plant_id] = epoch

    def _seen_in_files(self) -> None:
        """The highest epoch the state files of the plants restored here have seen (a
        file written at a step-down records the epoch that superseded it)."""
        if self._state_dir is None:
            return
        for plant in list(self.epochs):
            try:
                snap = json.loads((self._state_dir / f"{plant}.json").read_text())
                self._see(plant, max(int(snap.get("seen", 0)), self.epochs[plant]))
            except (OSError, ValueError, TypeError, AttributeError):
                self._see(plant, self.epochs[plant])

    def stamp(self, plant_id: str, body: bytes) -> bytes:
        """A reply (compact JSON, as the controller writes it) with the plant's epoch;
        unsharded, the reply as it is."""
        if not self.sharded:
            return body
        return b'%s,"epoch":%d}' % (body[:-1], self.epochs.get(plant_id, 0))

    def replica(self, plant_id: str) -> dict | None:
        """The latest snapshot of ``plant_id`` this standby has, taken out (or None): one
        that came and waits to be read is read first, so a takeover resumes from the
        newest; its file goes too (the taker writes its own)."""
        with self._cv:
            while self._reading == plant_id:  # the replica thread is reading that plant's
                self._cv.wait(1.0)
            job = self._incoming.pop(plant_id, None)
            if job is not None:
                self._take_in(plant_id, *job)
            snap = self._replicas.pop(plant_id, None)
        if snap is not None:
            self._unlink(snap.get("owner"), plant_id)
        return snap

    def replicas(self) -> list[str]:
        """The plants this standby has a snapshot of (read, or come and waiting)."""
        with self._lock:
            return sorted(set(self._replicas) | {p for p, (_, raw) in self._incoming.items()
                                                 if raw is not None})

    def replica_info(self, plant_id: str) -> tuple[str, int] | None:
        """(owner, epoch) of the snapshot of ``plant_id`` this standby keeps, or None."""
        with self._lock:
            snap = self._replicas.get(plant_id)
            return None if snap is None else (snap["owner"], snap["epoch"])

    def drop_replica(self, plant_id: str) -> None:
        with self._lock:
            snap = self._replicas.pop(plant_id, None)
            self._incoming.pop(plant_id, None)
        if snap is not None:
            self._unlink(snap["owner"], plant_id)

    # -- the standby's snapshots: kept in memory and in {state.dir}/standby/{owner}/
    @staticmethod
    def _parse(plant_id: str, owner: str, raw: bytes) -> dict:
        """The snapshot in ``raw`` from ``owner``'s state key of ``plant_id``; ValueError
        (saying why) when it is not one."""
        snap = json.loads(raw)
        if not isinstance(snap, dict) or not isinstance(snap.get("state"), dict) \
                or not isinstance(snap.get("config"), dict):
            raise ValueError("not a plant snapshot")
        if snap.get("plant") != plant_id or snap.get("owner") != owner:
            raise ValueError(f"it names plant {snap.get('plant')!r} of {snap.get('owner')!r}")
        epoch = snap.get("epoch")
        if type(epoch) is not int or epoch < 0:
            raise ValueError(f"epoch {epoch!r} is not a count")
        return snap

    def _take_in(self, plant_id: str, owner: str, raw: bytes | None, snap=None) -> bool:
        """Keep what came on ``owner``'s state key of ``plant_id`` (under _lock): a delete
        drops the snapshot; a snapshot that is not one, or older than what this instance
        knows of the plant (it serves it at that epoch or above, or keeps a newer one), is
        counted (``wncs_zenoh_dropped_total``: malformed, late) and the one before kept.
        True when the file is to be written (or removed, a delete)."""
        if raw is None:
            self._replicas.pop(plant_id, None)
            return True
        try:
            if snap is None:
                snap = self._parse(plant_id, owner, raw)
        except (ValueError, TypeError) as e:
            self._refuse(plant_id, "malformed", f"the replicated state of plant {plant_id} "
                         f"from instance {owner} is not a snapshot ({e})")
            return False
        epoch, kept = snap["epoch"], self._replicas.get(plant_id)
        if self.epochs.get(plant_id, -1) >= epoch or (kept is not None and kept["epoch"] > epoch):
            self._refuse(plant_id, "late", f"the replicated state of plant {plant_id} from "
                         f"instance {owner} is of epoch {epoch}, older than this instance's")
            return False
        if self._bad:
            log.warning("replicated snapshots taken again, after %d refused", self._bad)
            self._bad = 0
        self._replicas[plant_id] = snap
        self._see(plant_id, epoch)
        return True

    def _refuse(self, plant_id: str, reason: str, why: str) -> None:
        if self._bad == 0:
            log.error("%s: ignored (the snapshots refused after it are counted, not "
                      "logged)", why)
        self._bad += 1
        if self.metrics is not None:
            self.metrics.zenoh_dropped.labels(
                plant_id if plant_id in self.epochs else "?", reason).inc()

    def _replica_thread(self) -> None:
        """Reads what came on the state keys (off zenoh's threads and the event loop) and
        writes each kept snapshot to the state directory, atomically, as the owner does."""
        while True:
            with self._cv:
                while not self._incoming and not self._closing:
                    self._cv.wait()
                if not self._incoming:
                    return
                plant_id = next(iter(self._incoming))
                owner, raw = self._incoming.pop(plant_id)
                self._reading = plant_id
            snap, bad = None, None
            if raw is not None:
                try:
                    snap = self._parse(plant_id, owner, raw)
                except (ValueError, TypeError):
                    bad = True  # refused (counted and logged) in _take_in
            with self._cv:
                newer = plant_id in self._incoming
                write = not newer and self._take_in(plant_id, owner, raw, None if bad else snap)
                self._reading = None
                self._cv.notify_all()
            if write:
                self._persist(plant_id, owner, raw)

    def _path(self, owner: str, plant_id: str) -> Path:
        return self._replica_dir / owner / f"{plant_id}.json"

    def _persist(self, plant_id: str, owner: str, raw: bytes | None) -> None:
        if self._replica_dir is None:
            return
        try:
            if raw is None:
                self._path(owner, plant_id).unlink(missing_ok=True)
            else:
                self._path(owner, plant_id).parent.mkdir(parents=True, exist_ok=True)
                atomic_write(self._path(owner, plant_id), raw)
        except OSError as e:
            if self.metrics is not None:
                self.metrics.state_writes.labels("error").inc()
            if self._disk_failed == 0:
                log.error("cannot write the replicated state of plant %s to %s: %s (kept "
                          "in memory; the next snapshot is tried again)", plant_id,
                          self._replica_dir, e)
            self._disk_failed += 1
            return
        if self._disk_failed:
            log.warning("replicated state written again to %s, after %d failed",
                        self._replica_dir, self._disk_failed)
            self._disk_failed = 0

    def _unlink(self, owner, plant_id: str) -> None:
        if self._replica_dir is None or not isinstance(owner, str):
            return
        try:
            self._path(owner, plant_id).unlink(missing_ok=True)
        except OSError as e:
            log.error("cannot remove the replicated state of plant %s: %s", plant_id, e)

    def _load_replicas(self) -> None:
        """The snapshots a standby kept in its state directory before it stopped."""
        if self._replica_dir is None:
            return
        for owner in sorted(self.standby_for):
            for path in sorted((self._replica_dir / owner).glob("*.json")):
                try:
                    raw = path.read_bytes()
                    snap = self._parse(path.stem, owner, raw)
                except (OSError, ValueError, TypeError) as e:
                    log.error("skipping the replicated state file %s/%s: %s", owner,
                              path.name, e)
                    continue
                with self._lock:
                    kept = self._take_in(path.stem, owner, raw, snap)
                if not kept:  # older than what this instance serves: of no more use
                    self._unlink(owner, path.stem)

    def superseded(self, plant_id: str, epoch: int | None = None) -> str | None:
        """The instance that serves ``plant_id`` over this one's claim at ``epoch``
        (default: this instance's): a higher epoch, or the same from a smaller name."""
        epoch = self.epochs.get(plant_id, 0) if epoch is None else epoch
        with self._lock:
            holders = dict(self._held.get(plant_id, {}))
        over = [(e, i) for i, e in holders.items() if e > epoch or (e == epoch and i < self.name)]
        return min(over, key=lambda x: (-x[0], x[1]))[1] if over else None

    def _notify(self, fn, plant_id: str) -> None:
        if fn is None or self._loop is None:
            return
        try:
            self._loop.call_soon_threadsafe(fn, plant_id)
        except RuntimeError:  # the loop closed while zenoh still delivered (shutdown)
            pass

    def _on_replica(self, sample) -> None:
        # zenoh's thread: the bytes handed to the replica thread as they came
        import zenoh

        parts = str(sample.key_expr).split("/")
        if len(parts) != 4 or parts[2] not in self.standby_for:
            return
        raw = None if sample.kind == zenoh.SampleKind.DELETE else sample.payload.to_bytes()
        with self._cv:
            self._incoming[parts[3]] = (parts[2], raw)
            if raw is None:
                self._replicas.pop(parts[3], None)
            self._cv.notify_all()

    def _on_info(self, query) -> None:
        # answered on zenoh's thread: two constant strings, no controller touched
        try:
            query.reply(query.key_expr, json.dumps(
                {"instance": self.name, "url": self.url, "rule": self.rule}))
        finally:
            query.drop()

    def _on_token(self, sample) -> None:
        import zenoh

        self._token(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)

    def _token(self, key: str, put: bool, notify: bool = True) -> None:
        parts = key.split("/")
        if len(parts) != 5:
            return
        plant, instance = parts[2], parts[3]
        if instance == self.name:
            return
        if parts[4] == RETIRED:  # the plant was deleted: nothing to take over
            if put and instance in self.standby_for:
                with self._cv:
                    self._replicas.pop(plant, None)
                    self._incoming[plant] = (instance, None)  # its file goes too
                    self._cv.notify_all()
            return
        try:
            epoch = int(parts[4])
        except ValueError:
            return
        with self._lock:
            holders = self._held.setdefault(plant, {})
            if put:
                holders[instance] = epoch
                self._see(plant, epoch)
            elif holders.get(instance) == epoch:  # not a newer token of the same instance
                del holders[instance]
            gone = not holders
            if gone:
                del self._held[plant]
            lost = gone and not put and instance in self.standby_for
            standby = lost and (
                plant in self._replicas or self._incoming.get(plant, (0, None))[1] is not None)
        if not notify:
            return
        if lost and not standby:
            log.warning("the token of plant %s of instance %s went and this standby has no "
                        "snapshot of it: not taken over", plant, instance)
        if put and plant in self.epochs and self.superseded(plant) is not None:
            self._notify(self.on_superseded, plant)
        elif standby:  # checked there: cut off from the network, it is no owner's failure
            self._notify(self.on_lost, plant)

    # ------------------------------------------------------------------ the view
    def holder(self, plant_id: str) -> str | None:
        """Another instance that announces ``plant_id`` (of the highest epoch, then the
        first by name), or None."""
        with self._lock:
            holders = self._held.get(plant_id)
            if not holders:
                return None
            top = max(holders.values())
            return min(i for i, e in holders.items() if e == top)

    def held(self) -> list[tuple[str, str]]:
        """Every (plant, instance) the other instances announce (the holder of each)."""
        with self._lock:
            plants = list(self._held)
        return sorted((p, i) for p in plants if (i := self.holder(p)) is not None)

    async def url_of(self, instance: str) -> str | None:
        """The HTTP address of ``instance`` (asked once over zenoh, then remembered)."""
        url = self._urls.get(instance)
        if url is None and self._session is not None:
            await asyncio.to_thread(self._ask_urls, INSTANCE_KEY.format(instance=instance))
            url = self._urls.get(instance)
        return url

    def _ask_urls(self, key: str) -> None:
        for info in self._infos(key):
            if info["instance"] != self.name:
                self._urls[info["instance"]] = info["url"]

    def _infos(self, key: str, timeout: float = 1.0) -> list[dict]:
        """The answers of the instances' queryables on ``key``."""
        out = []
        for reply in self._session.get(key, timeout=timeout):
            if reply.ok is None:
                continue
            try:
                info = json.loads(reply.ok.payload.to_bytes())
                out.append({"instance": str(info["instance"]), "url": str(info["url"]),
                            "rule": info.get("rule")})
            except (ValueError, KeyError, TypeError):
                log.warning("instance info on %s is not one", reply.ok.key_expr)
        return out

    async def listing(self, local) -> list[dict]:
        """Every plant, its owner and the owner's HTTP address: ``local`` (this instance's
        plants) and what the other instances announce."""
        pairs = [(p, self.name) for p in local] + self.held()
        if any(i not in self._urls for _, i in pairs) and self._session is not None:
            await asyncio.to_thread(self._ask_urls, INSTANCE_KEY.format(instance="*"))
        return [{"plant": p, "owner": i, "url": self._urls.get(i)} for p, i in sorted(pairs)]


def _undeclare(d) -> None:
    try:
        d.undeclare()
    except Exception:  # the session may be closing
        pass


# ---------------------------------------------------------------------- HTTP
# The routes that name a plant, with the methods they have: a request for a plant that
# another instance holds is redirected there; anything else (another method, a plant id
# that is not one, a plant nobody holds) is answered here (405, 422, 404).
REDIRECTED = (
    ("/step", ("POST",)),
    ("/v1/plants/{plant_id}", ("PUT", "GET", "DELETE")),
    ("/v1/plants/{plant_id}/step", ("POST",)),
    ("/v1/plants/{plant_id}/reset", ("POST",)),
    ("/v1/plants/{plant_id}/state", ("GET",)),
    ("/v1/model", ("GET",)),
)
_ROUTES = [(re.compile("^" + path.replace("{plant_id}", "(?P<plant>[^/]+)") + "$"),
            frozenset(methods)) for path, methods in REDIRECTED]


def plant_of(scope) -> str | None:
    """The plant a request names, or None for a request this module leaves alone."""
    path, method = scope["path"], scope["method"]
    for pattern, methods in _ROUTES:
        m = pattern.match(path)
        if m is None:
            continue
        if method not in methods:
            return None
        if "plant" in m.groupdict():
            plant = m["plant"]
        elif path == "/step":
            plant = "default"
        else:  # /v1/model?plant=
            plant = parse_qs(scope.get("query_string", b"").decode("latin-1")).get(
                "plant", ["default"])[-1]
        return plant if _PLANT.match(plant) else None
    return None


class ClusterRedirect:
    """ASGI middleware (outermost): 307 to the owner for a plant another instance holds,
    and for a ``PUT`` of a new plant that the rule gives to another instance."""

    def __init__(self, app, root):
        self.app = app
        self.root = root  # the FastAPI app, whose state holds the services

    async def __call__(self, scope, receive, send):
        svc = getattr(self.root.state, "svc", None) if scope["type"] == "http" else None
        cluster = None if svc is None else svc.cluster
        if cluster is None or not cluster.sharded:
            return await self.app(scope, receive, send)
        plant = plant_of(scope)
        if plant is None or plant in svc.plants:
            return await self.app(scope, receive, send)
        owner = cluster.holder(plant)
        if owner is None and scope["method"] == "PUT" and not cluster.owns(plant):
            owner = cluster.rule_owner(plant)  # a new plant goes where the rule puts it
        if owner is None:
            return await self.app(scope, receive, send)  # nobody holds it: 404 here
        url = await cluster.url_of(owner)
        if url is None:
            return await _answer(send, 503, f"plant {plant} belongs to instance {owner}, "
                                 "which does not answer over zenoh", [])
        location = url.rstrip("/") + scope.get("raw_path", scope["path"].encode()).decode(
            "latin-1")
        if scope.get("query_string"):
            location += "?" + scope["query_string"].decode("latin-1")
        await _answer(send, 307, f"plant {plant} is served by instance {owner}",
                      [(b"location", location.encode("latin-1"))])


async def _answer(send, status: int, detail: str, headers: list) -> None:
    body = json.dumps({"detail": detail}).encode()
    await send({"type": "http.response.start", "status": status,
                "headers": [(b"content-type", b"application/json"), *headers,
                            (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def document_redirects(schema: dict) -> dict:
    """The 307 (and the 503 of an owner that does not answer) of every redirected
    operation, in the OpenAPI schema."""
    for path, methods in REDIRECTED:
        ops = schema.get("paths", {}).get(path, {})
        for method in methods:
            op = ops.get(method.lower())
            if op is None:
                continue
            responses = op.setdefault("responses", {})
            responses["307"] = {
                "description": "The plant is served by another instance (scale-out): the "
                "same request to the owner, at Location.",
                "headers": {"Location": {"schema": {"type": "string"},
                                         "description": "The same path on the owner."}},
                "content": {"application/json": {
                    "schema": {"$ref": "#/components/schemas/Error"}}},
            }
            responses.setdefault("503", {
                "description": "The service is starting, or the plant's owner does not "
                "answer.", "content": {"application/json": {
                    "schema": {"$ref": "#/components/schemas/Error"}}}})
    return schema
