"""Chaos and soak: paced traffic that outlives the service's faults, and a long run that
shows leaks and drift.

- :func:`drive` runs plants paced at the slot over HTTP or zenoh and tallies what
  became of every slot, per second of the run (and, for the chaos runs, per plant
  and slot). Whatever the far side does — a refused connection, a session without
  its router, an error reply — is counted, never fatal: the driver keeps opening
  slots at the pace of the plants.
- :class:`Relay` is a zenoh router in a process of its own, the hop the devices
  reach the service through; it can be killed and started again on its endpoint.
- :func:`kill_restart` (``kill -9`` of the service under load, restart from its
  state directory) and :func:`relay_restart` (the devices' zenoh router killed and
  started again) are the chaos runs of ``tests/test_chaos.py``; they return their
  figures and leave the judging to the caller.
- :func:`soak` is ``python -m sim soak``: many plants for many minutes, with the
  service's resident memory, CPU and the hypervisor's steal sampled beside the
  traffic; :func:`write_report` renders it into ``docs/results/soak.md``.

The load generator's pieces (batched radio per slot phase, raw keep-alive HTTP/1.1,
pacing) are :mod:`sim.load`'s. Loopback only.
"""

from __future__ import annotations

import json
import math
import multiprocessing as mp
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from urllib.parse import urlparse

import numpy as np

from .load import (
    PER_PHASE,
    _Conn,
    _delete_plants,
    _paced,
    _phase_groups,
    _prepare,
    _steal_ms,
    cpu_seconds,
)
from .service_proc import ServiceProcess, free_port, with_parent
from .transports import HttpTransport, parse_drops

COUNTS = ("opened", "sent", "answered", "over_budget", "late", "service_missed", "fallbacks")
KINDS = ("non_2xx", "exceptions", "unsent")
RETRY_MS = 100  # zenoh: how soon a lost router or peer is tried again (zenoh's own: 1 s to 4 s)
BEHIND = "behind (two requests owed)"  # a slot not sent: lost to latency, not an error


# --------------------------------------------------------------------------- tally


def _empty_bucket() -> dict:
    return {"lat": [], **dict.fromkeys(COUNTS, 0), **{k: {} for k in KINDS}}


class Tally:
    """What became of the slots a driver opened, by the second of the run they opened in.

    Per bucket: ``opened`` (plant-slots), ``sent`` (requests out), ``answered`` (a
    usable reply by the deadline), ``over_budget`` (in time, ``deadline_met: false``),
    ``late`` (a 2xx reply after the deadline; over zenoh a schedule that came after it,
    with the commands it announces, up to 50 slots late), ``service_missed`` (the
    replies' ``missed_slots``: slots the service counted lost in gaps), ``fallbacks``,
    the latencies of every 2xx reply (ms), and by kind ``non_2xx`` (status),
    ``exceptions`` (a lost connection, a reply that does not fit) and ``unsent`` (no
    connection; or :data:`BEHIND`, two requests of the plant still unanswered).

    A lost slot is one opened without a usable reply: ``opened − answered``. Errors
    are the non-2xx replies, the exceptions and the slots unsent for want of a
    connection (a slot unsent for being behind is lost to latency, as a late reply).

    With ``plant_ids`` the driver also notes per plant every 2xx reply
    ``(slot, send time, missed_slots, in time)`` and every failure ``(slot, kind)``;
    the chaos runs read them while the driver runs (appends only).
    """

    def __init__(self, t0: float, bucket_s: float = 1.0, plant_ids=None):
        self.t0, self.bucket_s = t0, bucket_s
        self.buckets: dict[int, dict] = {}
        self.slot_time: list[float] = []  # when each slot opened (the first group to open it)
        self.last_open = -1
        self.replies = None if plant_ids is None else {p: [] for p in plant_ids}
        self.failures = None if plant_ids is None else {p: [] for p in plant_ids}
        self.examples: dict[str, list] = {}  # status → the first non-2xx replies' bodies

    def _bucket(self, s: int) -> dict:
        i = int((self.slot_time[s] - self.t0) // self.bucket_s)
        b = self.buckets.get(i)
        if b is None:
            b = self.buckets[i] = _empty_bucket()
        return b

    def open(self, s: int, t: float, n: int) -> None:
        if s == len(self.slot_time):
            self.slot_time.append(t)
        self._bucket(s)["opened"] += n
        self.last_open = max(self.last_open, s)

    def count(self, s: int, key: str, n: int = 1) -> None:
        self._bucket(s)[key] += n

    def fail(self, pid: str, s: int, kind: str, what: str) -> None:
        d = self._bucket(s)[kind]
        d[what] = d.get(what, 0) + 1
        if self.failures is not None:
            self.failures[pid].append((s, f"{kind}: {what}"))

    def reply(self, pid: str, s: int, t_tx: float, dt_s: float, rep: dict,
              in_time: bool) -> None:
        b = self._bucket(s)
        b["lat"].append(dt_s * 1e3)
        missed = int(rep.get("missed_slots") or 0)
        b["service_missed"] += missed
        b["fallbacks"] += bool(rep.get("fallback"))
        if in_time:
            b["answered"] += 1
            b["over_budget"] += not rep.get("deadline_met", True)
        else:
            b["late"] += 1
        if self.replies is not None:
            self.replies[pid].append((s, t_tx, missed, in_time))

    def packed(self) -> dict:
        """The buckets with their latencies as float32 arrays (to send between processes)."""
        return {i: {**b, "lat": np.asarray(b["lat"], dtype=np.float32)}
                for i, b in self.buckets.items()}

    def lost_between(self, pid: str, a: float, b: float) -> int:
        """Slots of ``pid`` opened in perf_counter time [a, b) without a usable reply."""
        got = {r[0] for r in self.replies[pid] if r[3]}
        return sum(1 for s, t in enumerate(list(self.slot_time)) if a <= t < b and s not in got)


def merge_buckets(parts) -> dict[int, dict]:
    """The buckets of several drivers (as :meth:`Tally.packed`) added up."""
    out: dict[int, dict] = {}
    for part in parts:
        for i, b in part.items():
            o = out.setdefault(i, _empty_bucket())
            o["lat"].append(np.asarray(b["lat"], dtype=np.float32))
            for k in COUNTS:
                o[k] += b[k]
            for k in KINDS:
                for what, n in b[k].items():
                    o[k][what] = o[k].get(what, 0) + n
    for o in out.values():
        o["lat"] = np.concatenate(o["lat"]) if o["lat"] else np.zeros(0, np.float32)
    return out


def totals(buckets: dict) -> dict:
    """Every count of :func:`merge_buckets`' buckets over the run, and the lost slots."""
    out = {k: sum(b[k] for b in buckets.values()) for k in COUNTS}
    for k in KINDS:
        d: dict = {}
        for b in buckets.values():
            for what, n in b[k].items():
                d[what] = d.get(what, 0) + n
        out[k] = d
    out["lost"] = out["opened"] - out["answered"]
    out["deadline_misses"] = out["sent"] - out["answered"] + out["over_budget"]
    out["errors"] = sum(sum(out[k].values()) for k in KINDS) - out["unsent"].get(BEHIND, 0)
    return out


# --------------------------------------------------------------------------- the driver


def zenoh_retry_config(path: Path, retry_ms: int = RETRY_MS) -> Path:
    """A zenoh JSON5 file (the service's ``--config``, the devices' ``zenoh_config``): a
    lost router or peer is tried again every ``retry_ms``, not after zenoh's 1 s to 4 s."""
    Path(path).write_text(json.dumps({"connect": {"retry": {
        "period_init_ms": retry_ms, "period_max_ms": retry_ms, "period_increase_factor": 1}}}))
    return Path(path)


def drive(transport: str, sc, plants, slots: int, slot_ms: float, t0: float, tally: Tally, *,
          url: str, spec: dict, connect: str | None = None, token: str | None = None,
          phases=None, zenoh_config: str | None = None, zenoh_auth=None,
          stop: threading.Event | None = None, created: threading.Event | None = None) -> None:
    """Create ``plants`` (``(episode, plant id)`` pairs) with ``spec`` and run them paced at
    ``slot_ms`` from ``t0`` (perf_counter) for ``slots`` slots, or until ``stop`` is set.

    Over HTTP each plant steps on its own keep-alive connection, made anew (at most once
    a slot) when it is gone; over zenoh every device has its own key on a client session
    of ``connect`` (``zenoh_config``: a JSON5 file applied first, such as
    :func:`zenoh_retry_config`'s; ``zenoh_auth``: the :class:`sim.transports.ZenohAuth`
    it presents to a secured service). ``created`` is set once the plants exist. What
    became of every slot goes into ``tally``.
    """
    from .harness import ReplyError, reply_channels

    slot_s = slot_ms / 1e3
    groups = _phase_groups(plants, phases or [0.0] * len(plants), sc, spec.get("seed", 0))
    tr = None
    if transport == "zenoh":
        from dataclasses import replace

        from .transports import ZenohAuth, ZenohTransport

        auth = zenoh_auth
        if zenoh_config:
            auth = replace(auth or ZenohAuth(), config=str(zenoh_config))
        tr = ZenohTransport(connect, create_url=url, token=token, auth=auth)
        for _, pid in plants:
            tr.create(pid, spec, sc.M, sc.N, settle_s=0.0)
        time.sleep(0.3)  # the declarations reach the router
        for g in groups:
            g.sent = [0.0] * g.n
    else:
        http = HttpTransport(url, token=token)
        for _, pid in plants:
            http.create(pid, spec)
        http.close()
        u = urlparse(url)
        auth = f"Authorization: Bearer {token}\r\n" if token else ""
        for g in groups:
            g.conns = []
            for pid in g.ids:
                c = _Conn(u.hostname, u.port, (
                    f"POST /v1/plants/{pid}/step HTTP/1.1\r\nHost: {u.hostname}\r\n"
                    f"Content-Type: application/json\r\n{auth}Content-Length: ").encode())
                c.open()
                c.paced()
                g.conns.append(c)
    if created is not None:
        created.set()
    # the kernel stamps HTTP replies in wall-clock time; the tally keeps perf_counter
    wall_off = time.time() - time.perf_counter()

    def take(g, i, s, t_tx, dt, rep):
        try:
            chans, u, j_est = reply_channels(rep, s, sc.M, sc.N, sc.L)
        except ReplyError as e:
            tally.fail(g.ids[i], s, "exceptions", f"reply does not fit: {e}"[:80])
            return
        if not (math.isfinite(j_est) and all(map(math.isfinite, u))):
            # SPEC §5: never inf or NaN; a plant fed one would carry it into every packet
            tally.fail(g.ids[i], s, "exceptions", "non-finite number in the reply")
            return
        in_time = s == g.s and dt <= slot_s
        tally.reply(g.ids[i], s, t_tx, dt, rep, in_time)
        if in_time:
            g.take(i, chans, u)

    def close_http(g):
        for i, c in enumerate(g.conns):
            try:
                got = c.read()
            except OSError as e:  # the service went away: a new connection next slot
                tally.fail(g.ids[i], g.s, "exceptions", f"connection lost ({type(e).__name__})")
                c.close()
                continue
            for status, payload, t_rx in got:
                s, t_tx = c.out.popleft()
                if status >= 300:
                    tally.fail(g.ids[i], s, "non_2xx", str(status))
                    ex = tally.examples.setdefault(str(status), [])
                    if len(ex) < 3:
                        ex.append(f"{g.ids[i]} slot {s}: "
                                  f"{payload[:400].decode('utf-8', 'replace')}")
                    continue
                try:
                    rep = json.loads(payload)
                except ValueError:
                    tally.fail(g.ids[i], s, "exceptions", "reply is not JSON")
                    continue
                take(g, i, s, t_tx - wall_off, t_rx - t_tx, rep)

    sent_at = {}  # zenoh: (plant, slot) → send time, for schedules that come late

    def close_zenoh(g):
        for i, pid in enumerate(g.ids):
            # schedules of closed slots that came since (late), then the slot closing now;
            # a late one is the transport's until a later slot's schedule is taken
            st = tr._plants[pid]
            tr._sort(st)
            for s in sorted(k for k in st["schedule"] if isinstance(k, int) and k < g.s):
                got = tr._take(st, s)
                t_tx = sent_at.get((pid, s))
                if got is not None and t_tx is not None:
                    take(g, i, s, t_tx, got[1] - t_tx, got[0])
            got = tr.collect(pid, g.s)
            if got is not None:
                rep, t_done = got
                take(g, i, g.s, g.sent[i], t_done - g.sent[i], rep)
            sent_at.pop((pid, g.s - 50), None)

    def send_http(g):
        for i, (c, body) in enumerate(zip(g.conns, g.bodies(g.s), strict=True)):
            if len(c.out) >= 2:
                tally.fail(g.ids[i], g.s, "unsent", BEHIND)
            elif c.send(g.s, body):
                tally.count(g.s, "sent")
            else:
                tally.fail(g.ids[i], g.s, "unsent", "no connection")

    def send_zenoh(g):
        for i, (pid, csi, meas, acks) in enumerate(zip(g.ids, g.csi_texts(), g.meas, g.acks,
                                                        strict=True)):
            g.sent[i] = sent_at[pid, g.s] = time.perf_counter()
            try:
                tr.send_text(pid, g.s, csi, meas, acks)
                tally.count(g.s, "sent")
            except Exception as e:  # a session that cannot publish: the slot is lost
                tally.fail(pid, g.s, "exceptions", f"publish failed ({type(e).__name__})")

    try:
        for g in _paced(groups, max(t0, time.perf_counter()), slot_s, slots):
            if stop is not None and stop.is_set():
                break
            if g.s >= 0:
                (close_zenoh if tr is not None else close_http)(g)
                g.close_slot()
            g.s += 1
            if g.s >= slots:
                continue
            tally.open(g.s, time.perf_counter(), g.n)
            (send_zenoh if tr is not None else send_http)(g)
    finally:
        if tr is not None:
            tr.close()
        else:
            for g in groups:
                for c in g.conns:
                    c.close()


class Driver:
    """:func:`drive` on a thread of this process, for the chaos runs: start, watch, stop."""

    def __init__(self, transport, sc, plant_ids, slot_ms, *, url, spec, connect=None,
                 zenoh_config=None, max_s: float = 600.0):
        self.stop_ev, self.created = threading.Event(), threading.Event()
        self.tally = Tally(time.perf_counter() + 0.5, plant_ids=plant_ids)
        self.error: BaseException | None = None
        plants = list(enumerate(plant_ids))
        slots = int(max_s * 1e3 / slot_ms)

        def run():
            try:
                drive(transport, sc, plants, slots, slot_ms, self.tally.t0, self.tally,
                      url=url, spec=spec, connect=connect, zenoh_config=zenoh_config,
                      stop=self.stop_ev, created=self.created)
            except BaseException as e:  # reported by start, wait_for and stop
                self.error = e
                self.created.set()

        self.thread = threading.Thread(target=run, name="chaos-driver", daemon=True)

    def start(self) -> Driver:
        self.thread.start()
        self.created.wait(60)
        if self.error is not None:
            raise RuntimeError(f"the driver failed: {self.error!r}") from self.error
        return self

    def wait_for(self, cond, timeout_s: float, what: str) -> None:
        """Wait until ``cond()``. A driver that stopped, or ``timeout_s`` passed (a bound
        for liveness, far beyond the time it takes), raises."""
        end = time.monotonic() + timeout_s
        while not cond():
            if self.error is not None or not self.thread.is_alive():
                raise RuntimeError(f"the driver stopped while waiting for {what}: "
                                   f"{self.error!r}")
            if time.monotonic() > end:
                raise TimeoutError(f"not within {timeout_s:.0f} s: {what}")
            time.sleep(0.02)

    def replies_from(self, t: float) -> dict[str, list]:
        """Per plant, the replies to slots sent at or after ``t`` (perf_counter)."""
        return {p: [r for r in list(v) if r[1] >= t] for p, v in self.tally.replies.items()}

    def answered_from(self, t: float) -> int:
        """The fewest usable replies any plant had to slots sent at or after ``t``."""
        return min(sum(1 for r in v if r[3]) for v in self.replies_from(t).values())

    def stop(self) -> None:
        self.stop_ev.set()
        self.thread.join(30)
        if self.error is not None:
            raise RuntimeError(f"the driver failed: {self.error!r}") from self.error


# --------------------------------------------------------------------------- the relay


class Relay:
    """A zenoh router in a child process, listening on ``endpoint`` (the devices' hop)."""

    def __init__(self, endpoint: str):
        self.endpoint = endpoint
        self.proc: subprocess.Popen | None = None

    def start(self, timeout_s: float = 30.0) -> float:
        """Start it and wait until it listens; returns that moment (perf_counter)."""
        self.proc = subprocess.Popen(with_parent([sys.executable, "-m", "sim.soak", "--relay",
                                                  self.endpoint]),
                                     stdout=subprocess.PIPE, stderr=subprocess.DEVNULL)
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout_s)
        line = self.proc.stdout.readline() if ready else b""
        if line.strip() != b"ready":
            self.kill()
            raise RuntimeError(f"the zenoh relay on {self.endpoint} did not come up")
        return time.perf_counter()

    def kill(self) -> None:
        """SIGKILL: the router vanishes without closing anything."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(10)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.kill()


def _relay_main(endpoint: str) -> int:
    import zenoh

    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM, signal.SIGINT})
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    session = zenoh.open(conf)
    print("ready", flush=True)
    signal.sigwait({signal.SIGTERM, signal.SIGINT})
    session.close()
    return 0


# --------------------------------------------------------------------------- chaos runs


def log_errors(path, keep: int = 100) -> tuple[int, list[str]]:
    """How many records of a service log report an error (ERROR or CRITICAL, or a traceback
    outside a record), and the first ``keep`` of them, each with the lines that follow it
    up to the next record (its traceback). Read line by line: a log may be large."""
    n, out, cur, in_error = 0, [], None, False
    try:
        with open(path, errors="replace") as f:
            for ln in f:
                ln = ln.rstrip("\n")
                record = ln[:4].isdigit() and ln[4:5] == "-"  # '2026-…': a logger record
                # a traceback belongs to the error record before it; after any other line
                # it is an error of its own (an exception nobody logged)
                if record or (ln.startswith("Traceback") and not in_error):
                    if cur is not None and len(out) < keep:
                        out.append("\n".join(cur))
                    in_error = not record or " ERROR " in ln or " CRITICAL " in ln
                    n += in_error
                    cur = [ln] if in_error and len(out) < keep else None
                elif cur is not None:
                    cur.append(ln)
    except OSError:
        return 0, []
    if cur is not None and len(out) < keep:
        out.append("\n".join(cur))
    return n, out


def _distinct(records: list[str], n: int = 3, tail: int = 12) -> list[str]:
    """The first ``n`` records that end differently, each cut to its last ``tail`` lines
    (where a traceback names the error)."""
    seen, out = set(), []
    for r in records:
        # file names from the package (or site-packages) on, not where it is installed
        lines = re.sub(r'File "[^"]*?/((?:site-packages|service|sim|wncs)/)', r'File "\1',
                       r).splitlines()
        if lines[-1] in seen:
            continue
        seen.add(lines[-1])
        out.append("\n".join(lines[:1] + (["  …"] if len(lines) > tail + 1 else [])
                             + lines[1:][-tail:]))
        if len(out) == n:
            break
    return out


def _spec(sc, policy, seed, slot_ms) -> dict:
    return {"scenario": sc.name, "policy": policy, "seed": seed, "slot_ms": slot_ms}


def kill_restart(transport: str, sc, workdir: Path, *, plants: int = 3, slot_ms: float = 10.0,
                 every: int = 10, kill_after: int = 150, policy: str = "sa_aoi+sa_lqr",
                 seed: int = 0, after: int = 100, log=lambda *_: None) -> dict:
    """``kill -9`` the service under paced load and start it again from its state directory
    while the driver goes on; returns, per plant, the slots that matter.

    Per plant: ``answered`` (slots of the 2xx replies to requests sent before the kill,
    in order), ``last_sent`` (the last slot opened before the kill), ``restored`` (the
    slot in the plant's state file after the kill: what the new process starts from),
    ``first_after`` (slot and ``missed_slots`` of the first reply from the new process),
    ``answered_after`` (its usable replies), ``lost`` (slots opened without a usable
    reply from the kill until the service was ready again), ``non_2xx_after`` and the
    first ``failures`` around the kill. Also ``down_s`` and the new process's log
    errors. The service persists every ``every`` slots; the driver runs until every
    plant has ``after`` usable replies from the new process.
    """
    state = workdir / "state"
    args = ["--state-dir", str(state), "--state-every", str(every)]
    connect, conf = None, None
    if transport == "zenoh":
        connect = f"tcp/127.0.0.1:{free_port()}"
        args += ["--zenoh", "--listen", connect]
        conf = zenoh_retry_config(workdir / "zenoh.json5")
    ids = [f"chaos{i}" for i in range(plants)]
    svc = ServiceProcess(free_port(), args, log_path=str(workdir / "service-1.log"))
    svc.start()
    drv = None
    try:
        drv = Driver(transport, sc, ids, slot_ms, url=svc.url, connect=connect,
                     zenoh_config=conf, spec=_spec(sc, policy, seed, slot_ms)).start()
        drv.wait_for(lambda: drv.answered_from(0.0) >= kill_after, 120,
                     f"{kill_after} usable replies per plant")
        svc.stop(kill=True)
        t_kill = time.perf_counter()
        last_sent = drv.tally.last_open
        before = {p: [r[0] for r in v if r[1] < t_kill]
                  for p, v in drv.replies_from(0.0).items()}
        restored = {p: json.loads((state / f"{p}.json").read_text())["state"]["slot"]
                    for p in ids}
        log(f"killed with slot {last_sent} open; state files at {restored}")
        svc.log_path = str(workdir / "service-2.log")
        svc.start()
        t_back = time.perf_counter()
        drv.wait_for(lambda: drv.answered_from(t_back) >= after, 120,
                     f"{after} usable replies per plant from the restarted service")
        drv.stop()
        out = {"plants": {}, "down_s": t_back - t_kill, "every": every,
               "log_errors": log_errors(workdir / "service-2.log")[1],
               "totals": totals(merge_buckets([drv.tally.packed()]))}
        for p in ids:
            new = [r for r in drv.tally.replies[p] if r[1] >= t_kill]
            out["plants"][p] = {
                "answered": before[p], "last_sent": last_sent, "restored": restored[p],
                "first_after": {"slot": new[0][0], "missed_slots": new[0][2]},
                "answered_after": sum(1 for r in new if r[3]),
                "lost": drv.tally.lost_between(p, t_kill, t_back),
                "non_2xx_after": [f for f in drv.tally.failures[p]
                                  if f[0] > last_sent and f[1].startswith("non_2xx")],
                "failures": [f for f in drv.tally.failures[p] if f[0] >= last_sent - 2][:5],
            }
        return out
    finally:
        if drv is not None:
            drv.stop_ev.set()
        svc.stop()


def relay_restart(sc, workdir: Path, *, plants: int = 3, slot_ms: float = 10.0,
                  down_slots: int = 100, kill_after: int = 150, policy: str = "sa_aoi+sa_lqr",
                  seed: int = 0, after: int = 100, log=lambda *_: None) -> dict:
    """Devices → zenoh relay → service; kill the relay under paced load, keep it down for
    ``down_slots`` slots, start it again on its endpoint; the driver goes on throughout.
    Both the devices' sessions and the service's try a lost router again every
    :data:`RETRY_MS`.

    Per plant: ``resume_s`` (from the relay listening again to the send time of the
    first slot with a usable reply), ``lost`` (slots opened without a usable reply from
    the kill to that one), ``answered_after`` (usable replies after the relay came
    back), the first ``failures``; also ``down_s``, the service's log errors and the
    plants' ``state_slots`` read over HTTP at the end (every plant still served).
    """
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    relay = Relay(endpoint)
    relay.start()
    conf = zenoh_retry_config(workdir / "zenoh.json5")
    svc = ServiceProcess(free_port(), ["--zenoh", "--connect", endpoint, "--config", str(conf)],
                         log_path=str(workdir / "service.log"))
    drv = None
    try:
        svc.start()
        ids = [f"relay{i}" for i in range(plants)]
        drv = Driver("zenoh", sc, ids, slot_ms, url=svc.url, connect=endpoint,
                     zenoh_config=conf, spec=_spec(sc, policy, seed, slot_ms)).start()
        drv.wait_for(lambda: drv.answered_from(0.0) >= kill_after, 120,
                     f"{kill_after} usable replies per plant")
        relay.kill()
        t_kill = time.perf_counter()
        s_kill = drv.tally.last_open
        drv.wait_for(lambda: drv.tally.last_open >= s_kill + down_slots, 120,
                     f"{down_slots} slots with the relay down")
        t_back = relay.start()
        log(f"relay killed with slot {s_kill} open, back with slot {drv.tally.last_open}")
        drv.wait_for(lambda: drv.answered_from(t_back) >= after, 120,
                     f"{after} usable replies per plant after the relay came back")
        drv.stop()
        http = HttpTransport(svc.url)
        out = {"plants": {}, "down_s": t_back - t_kill,
               "log_errors": log_errors(workdir / "service.log")[1],
               "state_slots": {p: http.state(p).get("slot") for p in ids},
               "totals": totals(merge_buckets([drv.tally.packed()]))}
        for p in ids:
            new = [r for r in drv.tally.replies[p] if r[1] >= t_back and r[3]]
            out["plants"][p] = {
                "resume_s": new[0][1] - t_back,
                "lost": drv.tally.lost_between(p, t_kill, new[0][1]),
                "answered_after": len(new),
                "failures": drv.tally.failures[p][:5],
            }
        return out
    finally:
        if drv is not None:
            drv.stop_ev.set()
        svc.stop()
        relay.stop()


# --------------------------------------------------------------------------- soak


def _rss_kb(pid: int) -> int | None:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1])
    except OSError:
        pass
    return None


def _loadavg() -> float | None:
    """The machine's 1-minute load average (runnable processes, all of them)."""
    try:
        with open("/proc/loadavg") as f:
            return float(f.read().split()[0])
    except (OSError, ValueError, IndexError):
        return None


class ParentGone:
    """The ``stop`` of a forked worker's :func:`drive`: set once the process that forked it
    has gone (killed, even with SIGKILL), so that no traffic outlives the soak."""

    def __init__(self):
        self.ppid = os.getppid()

    def is_set(self) -> bool:
        return os.getppid() != self.ppid


def _soak_worker(args):
    (transport, url, connect, plants, phases, scenario_path, spec, slots, slot_ms, t0, token,
     zenoh_auth) = args
    from .load import _SCENARIOS

    # forked with the parent's handlers: the pool's SIGTERM ends a worker at once
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    sc = _SCENARIOS[scenario_path]
    tally = Tally(t0)
    c0 = cpu_seconds()
    drive(transport, sc, plants, slots, slot_ms, t0, tally, url=url, spec=spec,
          connect=connect, token=token, phases=phases, zenoh_auth=zenoh_auth,
          stop=ParentGone())
    return tally.packed(), cpu_seconds() - c0, tally.examples


def _pct(a, q):
    return float(np.percentile(a, q)) if len(a) else None


def window(buckets: dict, a: float, b: float) -> dict:
    """Figures of the slots opened in seconds [a, b) of the run (1 s buckets)."""
    sel = {i: x for i, x in buckets.items() if a <= i < b}
    lat = np.concatenate([x["lat"] for x in sel.values()]) if sel else np.zeros(0)
    t = totals(sel)
    if not math.isfinite(b):  # open-ended: to the end of the last second with a slot
        b = max(sel, default=a - 1) + 1
    return {"from_s": a, "to_s": b, "steps": t["opened"], "p50_ms": _pct(lat, 50),
            "p99_ms": _pct(lat, 99), "max_ms": float(lat.max()) if lat.size else None,
            "lost": t["lost"], "deadline_misses": t["deadline_misses"], "errors": t["errors"]}


def _slope(t, y) -> float | None:
    """Least-squares slope of y over t."""
    if len(t) < 3:
        return None
    return float(np.polyfit(np.asarray(t, float), np.asarray(y, float), 1)[0])


def _metric_sums(text: str, plant_ids, prefix: str) -> dict | None:
    """Counters named ``prefix*`` of ``plant_ids``, summed by their other labels; None when
    the service exports no such family."""
    from prometheus_client.parser import text_string_to_metric_families

    plants, found, out = set(plant_ids), False, {}
    for fam in text_string_to_metric_families(text):
        if not fam.name.startswith(prefix):
            continue
        found = True
        for smp in fam.samples:
            if smp.labels.get("plant") in plants and not smp.name.endswith("_created"):
                key = ",".join(f"{k}={v}" for k, v in sorted(smp.labels.items())
                               if k != "plant") or "all"
                out[key] = out.get(key, 0) + int(smp.value)
    return out if found else None


def soak(transport: str, plants: int, minutes: float, slot_ms: float, scenario_path: str,
         policy: str = "gca", seed: int = 0, url: str | None = None,
         connect: str | None = None, service_pid: int | None = None, workers: int = 2,
         warmup_s: float | None = None, sample_s: float = 5.0, state_every: int = 100,
         token: str | None = None, service_log: str | None = None, zenoh_auth=None,
         log=print) -> dict:
    """Paced traffic of ``plants`` plants for ``minutes`` against the service at ``url``
    (``service_pid`` for its memory and CPU) or, without ``url``, one started here with a
    state directory written every ``state_every`` slots (0: none), its log read for errors
    (and kept at ``service_log``). Over zenoh the devices present ``zenoh_auth``
    (:class:`sim.transports.ZenohAuth`); a service started here is secured by it (its
    credentials the one user, its certificate the service's, its ACL), as ``sim demo``
    does. The service started here is stopped however the soak ends (an exception,
    SIGINT, or SIGTERM under :func:`sim.service_proc.stopped_on_signals`).

    Returns the figures described in docs/simulator.md ("Chaos and soak").
    """
    from wncs.scenario import load

    duration = minutes * 60.0
    warmup = min(60.0, duration / 10) if warmup_s is None else warmup_s
    if not 0 <= warmup < duration:
        raise ValueError(f"the warm-up ({warmup:g} s) must be shorter than the run "
                         f"({duration:g} s)")
    sc = load(scenario_path)
    # the code that runs is the code of the start: the tree may change during a long run
    started = {"date": _utc_now(), "date_is": "start", "git": _git()}
    svc, tmp, log_path = None, None, None
    if url is None:
        tmp = tempfile.TemporaryDirectory(prefix="wncs-soak-")
        args = ["--state-dir", os.path.join(tmp.name, "state"), "--state-every",
                str(state_every)] if state_every else []
        if transport == "zenoh":
            secured = zenoh_auth.service_args() if zenoh_auth is not None else []
            scheme = zenoh_auth.scheme if zenoh_auth is not None else "tcp"
            connect = f"{scheme}/127.0.0.1:{free_port()}"
            args += ["--zenoh", "--listen", connect, *secured]
        log_path = os.path.join(tmp.name, "service.log")
        svc = ServiceProcess(free_port(), args, log_path=log_path)
    try:
        if svc is not None:
            svc.start()
            url, service_pid = svc.url, svc.proc.pid
        raw = _traffic(transport, plants, duration, slot_ms, sc, scenario_path,
                       _spec(sc, policy, seed, slot_ms), url, connect, service_pid, workers,
                       sample_s, token, log, zenoh_auth)
        n_errs, errs = log_errors(log_path) if log_path else (None, None)
    finally:
        if svc is not None:
            svc.stop()
            if service_log and os.path.exists(log_path):
                shutil.copyfile(log_path, service_log)
        if tmp is not None:
            tmp.cleanup()
    res = figures(raw, duration, warmup)
    res.update({"transport": transport, "plants": plants, "minutes": minutes,
                "slot_ms": slot_ms, "scenario": sc.name, "policy": policy, "seed": seed,
                "workers": raw["workers"], "warmup_s": warmup,
                "service": "started by the soak" if svc is not None else "given (--url)",
                "state_every": (state_every or None) if svc is not None else None,
                "service_log_errors": n_errs,
                "service_log_excerpt": None if errs is None else _distinct(errs),
                **started})
    return res


def _traffic(transport, n, duration, slot_ms, sc, scenario_path, spec, url, connect,
             service_pid, workers, sample_s, token, log, zenoh_auth=None) -> dict:
    """Run the soak's traffic in forked workers and sample the service beside it."""
    slots = int(math.ceil(duration * 1e3 / slot_ms))
    ids = [f"soak{i}" for i in range(n)]
    workers = max(1, min(workers, n))
    share = [[] for _ in range(workers)]
    for i, pid in enumerate(ids):
        share[i % workers].append((i, pid))
    # groups of PER_PHASE plants in a worker, every group's phase its own, spread evenly
    per_worker = -(-len(share[0]) // PER_PHASE)
    phases = [[((k // PER_PHASE) * workers + w) / (per_worker * workers)
               for k in range(len(g))] for w, g in enumerate(share)]
    metrics = HttpTransport(url, token=token)
    http_drops = transport == "http"
    drops0 = parse_drops(metrics.metrics_text(), ids, requests=http_drops)
    _prepare(scenario_path, None)  # workers fork with the imports and the scenario done
    t0 = time.perf_counter() + 2.0 + 0.05 * n  # every plant is created by then
    cpu0 = cpu_seconds(service_pid) if service_pid else None
    steal0 = _steal_ms()
    samples = []

    def sample():
        st = _steal_ms()
        samples.append({
            "t_s": time.perf_counter() - t0,
            "rss_kb": _rss_kb(service_pid) if service_pid else None,
            "service_cpu_s": cpu_seconds(service_pid) - cpu0 if service_pid else None,
            "steal_ms": None if st is None or steal0 is None else st - steal0,
            "loadavg": _loadavg()})

    with mp.get_context("fork").Pool(workers) as pool:
        res = pool.map_async(_soak_worker, [
            (transport, url, connect, plants, ph, scenario_path, spec, slots, slot_ms, t0,
             token, zenoh_auth) for plants, ph in zip(share, phases, strict=True)])
        k = 0
        while not res.ready():
            res.wait(max(0.0, t0 + k * sample_s - time.perf_counter()))
            if res.ready():
                break
            sample()
            if k and k % max(1, round(60 / sample_s)) == 0:
                s = samples[-1]
                log(f"{s['t_s'] / 60:5.1f} min: service RSS {(s['rss_kb'] or 0) / 1024:.1f} "
                    f"MiB, CPU {s['service_cpu_s'] or 0:.0f} s, steal {s['steal_ms'] or 0:.0f} ms")
            k += 1
        parts = res.get()
    sample()
    text = metrics.metrics_text()
    drops1 = parse_drops(text, ids, requests=http_drops)
    u = urlparse(url)
    examples: dict[str, list] = {}
    for _, _, ex in parts:
        for status, bodies in ex.items():
            examples.setdefault(status, []).extend(bodies)
    return {"buckets": merge_buckets([p for p, _, _ in parts]), "samples": samples,
            "client_cpu_s": sum(c for _, c, _ in parts), "workers": workers,
            "non_2xx_examples": {k: v[:3] for k, v in sorted(examples.items())},
            "dropped": {r: m - drops0.get(r, 0) for r, m in drops1.items()
                        if m - drops0.get(r, 0)},
            "step_errors": _metric_sums(text, ids, "wncs_step_errors"),
            "undeleted": _delete_plants(u.hostname, u.port, ids, token)}


def figures(raw: dict, duration: float, warmup: float) -> dict:
    """The soak's report from :func:`_traffic`'s buckets and samples."""
    buckets, samples = raw["buckets"], raw["samples"]
    t = totals(buckets)
    lat = np.concatenate([b["lat"] for b in buckets.values()]) if buckets else np.zeros(0)
    # whole seconds (the buckets'): five minutes, or a quarter of what follows the warm-up
    # up to the last slot (a driver that woke late re-timed its slots: the run took longer)
    start = math.ceil(warmup)
    end_s = max(math.ceil(duration), max(buckets, default=0) + 1)
    span = max(1, min(300, (end_s - start) // 4))
    first = window(buckets, start, start + span)
    last = window(buckets, end_s - span, math.inf)  # with what a late driver opened after
    post = [s for s in samples if s["t_s"] >= warmup and s["rss_kb"] is not None]
    rss0 = post[0]["rss_kb"] if post else None
    rss1 = post[-1]["rss_kb"] if post else None
    series_s = 60 if duration >= 1200 else max(1, round(duration / 20))
    series = []
    n_series = math.ceil(end_s / series_s)
    for j in range(n_series):
        w = window(buckets, j * series_s, (j + 1) * series_s if j < n_series - 1 else math.inf)
        at = [s for s in samples if s["t_s"] <= (j + 1) * series_s]
        w["rss_kb"] = at[-1]["rss_kb"] if at else None
        w["steal_ms"] = at[-1]["steal_ms"] if at else None
        w["loadavg"] = at[-1].get("loadavg") if at else None
        series.append(w)
    end = samples[-1] if samples else {}
    la = [s["loadavg"] for s in samples if s.get("loadavg") is not None]
    return {
        "wall_s": end.get("t_s"), "steps": t["opened"], "sent": t["sent"],
        "answered": t["answered"], "lost_slots": t["lost"], "late_replies": t["late"],
        "deadline_misses": t["deadline_misses"], "over_budget": t["over_budget"],
        "miss_rate": t["deadline_misses"] / max(1, t["opened"]),
        "errors": t["errors"], "non_2xx": t["non_2xx"], "exceptions": t["exceptions"],
        "unsent": t["unsent"], "non_2xx_examples": raw["non_2xx_examples"],
        "service_missed_slots": t["service_missed"],
        "fallback_replies": t["fallbacks"], "service_dropped": raw["dropped"],
        "service_step_errors": raw["step_errors"],
        "latency_ms": {"p50": _pct(lat, 50), "p99": _pct(lat, 99), "p999": _pct(lat, 99.9),
                       "max": float(lat.max()) if lat.size else None},
        "first_window": first, "last_window": last,
        "p99_drift_ms": None if first["p99_ms"] is None or last["p99_ms"] is None
        else last["p99_ms"] - first["p99_ms"],
        "rss_kb": {"after_warmup": rss0, "end": rss1,
                   "max": max((s["rss_kb"] for s in post), default=None),
                   "growth_kb": None if rss0 is None else rss1 - rss0,
                   "slope_kb_per_min": _slope([s["t_s"] / 60 for s in post],
                                              [s["rss_kb"] for s in post])},
        "service_cpu_s": end.get("service_cpu_s"), "client_cpu_s": raw["client_cpu_s"],
        "steal_ms": end.get("steal_ms"), "undeleted": raw["undeleted"],
        "loadavg": {"mean": float(np.mean(la)) if la else None,
                    "max": max(la) if la else None},
        "series_s": series_s, "series": series,
    }


# --------------------------------------------------------------------------- report


def _git() -> dict:
    from .paths import ROOT

    def run(*a):
        try:
            return subprocess.run(["git", *a], cwd=ROOT, capture_output=True, text=True,
                                  timeout=10).stdout
        except (OSError, subprocess.SubprocessError):
            return ""

    changed = [ln[3:] for ln in run("status", "--porcelain", "--", "service", "wncs", "sim",
                                    "models", "scenarios").splitlines() if ln[:2] != "??"]
    return {"commit": run("rev-parse", "HEAD").strip() or None, "uncommitted": changed}


def _utc_now() -> str:
    import datetime

    return datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")


def _f(v, fmt="{:.2f}", none="—"):
    return none if v is None else fmt.format(v)


def _mib(kb, fmt="{:.1f}"):
    return _f(None if kb is None else kb / 1024, fmt)


def _render(r: dict) -> list[str]:
    rss, fw, lw = r["rss_kb"], r["first_window"], r["last_window"]
    git = r.get("git") or {}
    dirty = git.get("uncommitted") or []
    lat = r["latency_ms"]
    steps = max(1, r["steps"])
    dur = r["minutes"] * 60

    def when(a, b):  # a window's bounds, in minutes for a long run, seconds for a short one
        return f"{a / 60:g}–{b / 60:g} min" if dur >= 600 else f"{a:g}–{b:g} s"
    step_err = r["service_step_errors"]
    lines = [
        f"## {r['transport'].upper()}: {r['plants']} plants, {r['minutes']:g} minutes, "
        f"{r['slot_ms']:g} ms slots", "",
        f"Command: `{r['command']}`", "",
        f"Run {'started ' if r.get('date_is') == 'start' else ''}{r['date']} on commit "
        f"`{(git.get('commit') or 'unknown')[:12]}`"
        + (f" with uncommitted changes in {', '.join(dirty)}" if dirty else "")
        + f"; {r['machine']}. Policy `{r['policy']}`, scenario {r['scenario']}, service "
        f"{r['service']}"
        + (f" (state written every {r['state_every']} slots)" if r.get("state_every")
           else " (no state directory)" if r["service"] == "started by the soak" else "")
        + f", {r['workers']} load-generator processes, warm-up {r['warmup_s']:g} s.", "",
        "| figure | value |", "|---|---:|",
        f"| plant-slots | {r['steps']:,} |",
        f"| errors (non-2xx, exceptions, unsent) | {r['errors']} |",
        f"| lost slots (no usable reply by the deadline) | {r['lost_slots']:,} "
        f"({100 * r['lost_slots'] / steps:.3f} %) |",
        f"| late replies | {r['late_replies']:,} |",
        f"| deadline misses | {r['deadline_misses']:,} ({100 * r['miss_rate']:.3f} %) |",
        f"| slots the service counted lost (`missed_slots`) | {r['service_missed_slots']:,} |",
        f"| fallback replies | {r['fallback_replies']:,} |",
        f"| service drops by reason | {r['service_dropped'] or 'none'} |",
        "| service step errors | " + ("not exported" if step_err is None
                                      else str(step_err or "none")) + " |",
        f"| service log errors | {_f(r['service_log_errors'], '{}', 'not read')} |",
        f"| latency p50 / p99 / p99.9 / max ms | {_f(lat['p50'])} / {_f(lat['p99'])} / "
        f"{_f(lat['p999'])} / {_f(lat['max'])} |",
        f"| p99 ms, first window ({when(fw['from_s'], fw['to_s'])}) | {_f(fw['p99_ms'])} |",
        f"| p99 ms, last window ({when(lw['from_s'], lw['to_s'])}) | {_f(lw['p99_ms'])} |",
        f"| p99 drift ms | {_f(r['p99_drift_ms'], '{:+.2f}')} |",
        f"| service RSS MiB after warm-up / end / max | {_mib(rss['after_warmup'])} / "
        f"{_mib(rss['end'])} / {_mib(rss['max'])} |",
        f"| service RSS growth MiB (fitted slope, MiB/min) | "
        f"{_mib(rss['growth_kb'], '{:+.2f}')} ({_mib(rss['slope_kb_per_min'], '{:+.3f}')}) |",
        f"| CPU s: service / load generator | {_f(r['service_cpu_s'], '{:.0f}')} / "
        f"{_f(r['client_cpu_s'], '{:.0f}')} |",
        f"| hypervisor steal ms (all CPUs) | {_f(r['steal_ms'], '{:.0f}')} |",
        f"| machine load average (1 min), mean / max | {_f(r['loadavg']['mean'])} / "
        f"{_f(r['loadavg']['max'])} |", ""]
    if r.get("non_2xx_examples"):
        lines += ["Error replies (the first of each status):", "", "```",
                  *[b for v in r["non_2xx_examples"].values() for b in v], "```", ""]
    if r.get("service_log_excerpt"):
        lines += ["Service log errors (the first that end differently, tracebacks cut to "
                  "their end):", "", "```", *r["service_log_excerpt"], "```", ""]
    unit = 60 if r["series_s"] >= 60 else 1
    lines += [f"Per {r['series_s']:g} s (RSS, steal since the start and the load average at "
              "the end of each):", "",
              f"| from {'min' if unit == 60 else 's'} | steps | lost | misses | p50 ms | "
              "p99 ms | max ms | RSS MiB | steal ms | load |", "|" + "---:|" * 10]
    for w in r["series"]:
        lines.append(f"| {w['from_s'] / unit:g} | {w['steps']} | {w['lost']} | "
                     f"{w['deadline_misses']} | {_f(w['p50_ms'])} | {_f(w['p99_ms'])} | "
                     f"{_f(w['max_ms'])} | {_mib(w['rss_kb'])} | "
                     f"{_f(w['steal_ms'], '{:.0f}')} | {_f(w.get('loadavg'), '{:.1f}')} |")
    return lines + [""]


def write_report(res: dict, path: str, command: str) -> dict:
    """Put this run into ``path``'s JSON (``.json`` beside it, one entry per transport and
    plant count, ``"http-20"``) and render every entry into ``path`` (Markdown); returns the
    entry."""
    import platform

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    jp = p.with_suffix(".json")
    try:
        doc = json.loads(jp.read_text())
    except (OSError, ValueError):
        doc = {}
    if not isinstance(doc, dict):
        doc = {}
    entry = {"command": command, "date": _utc_now(), "git": _git(),
             "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
                        f"{platform.python_version()}; service and load generator on the "
                        "same machine, loopback", **res}
    doc[f"{res['transport']}-{res['plants']}"] = entry
    jp.write_text(json.dumps(doc, indent=1) + "\n")
    lines = ["# Soak", "",
             "Paced traffic of many plants against one service for many minutes "
             "(`python -m sim soak`; docs/simulator.md, \"Chaos and soak\", says what each "
             "figure counts): the service's resident memory after the warm-up against the "
             "end, the p99 latency of the first window after the warm-up against the last, "
             "errors, lost slots and deadline misses, and the hypervisor's steal over the "
             "run.", ""]
    for k in sorted(doc):
        lines += _render(doc[k])
    p.write_text("\n".join(lines))
    return entry


# --------------------------------------------------------------------------- command line


def add_parser(sub) -> None:
    """``python -m sim soak`` on the simulator's subcommands."""
    from .transports import add_zenoh_options

    sk = sub.add_parser("soak", help="paced traffic for many minutes: memory, p99 drift, errors")
    sk.add_argument("--transport", choices=["http", "zenoh"], default="http")
    sk.add_argument("--plants", type=int, default=20)
    sk.add_argument("--minutes", type=float, default=20.0)
    sk.add_argument("--slot-ms", type=float, default=10.0)
    sk.add_argument("--scenario", default="L5-N5-M5")
    sk.add_argument("--policy", default="gca")
    sk.add_argument("--seed", type=int, default=0)
    sk.add_argument("--url", default=None,
                    help="a running service (default: start one here, with a state directory)")
    sk.add_argument("--connect", default="tcp/127.0.0.1:7447",
                    help="with --url and zenoh: the service's zenoh endpoint")
    sk.add_argument("--service-pid", type=int, default=None,
                    help="with --url: the service's pid, for its memory and CPU")
    sk.add_argument("--token", default=None, help="bearer token of the service")
    sk.add_argument("--workers", type=int, default=2, help="load-generator processes")
    sk.add_argument("--warmup-s", type=float, default=None,
                    help="memory and the first window count from here (default: 60 s, or a "
                    "tenth of a shorter run)")
    sk.add_argument("--state-every", type=int, default=100,
                    help="the service started here persists state every S slots (0: no "
                    "state directory)")
    sk.add_argument("--service-log", default=None,
                    help="keep the log of the service started here in this file")
    sk.add_argument("--out", default=None,
                    help="add the run to this Markdown report (and the .json beside it)")
    sk.add_argument("--json", action="store_true", help="print the figures as one object")
    add_zenoh_options(sk, service=True)
    sk.set_defaults(fn=cmd_soak)


def _command(args) -> str:
    """The soak command line as run (for the report), without the machine's pid."""
    out = ["python -m sim soak", f"--transport {args.transport}", f"--plants {args.plants}",
           f"--minutes {args.minutes:g}", f"--slot-ms {args.slot_ms:g}",
           f"--scenario {args.scenario}", f"--policy {args.policy}", f"--seed {args.seed}",
           f"--workers {args.workers}"]
    if args.url:
        out.append(f"--url {args.url}")
        if args.transport == "zenoh":
            out.append(f"--connect {args.connect}")
        if args.service_pid is not None:
            out.append("--service-pid PID")
    else:
        out.append(f"--state-every {args.state_every}")
    if args.warmup_s is not None:
        out.append(f"--warmup-s {args.warmup_s:g}")
    # which protections the zenoh traffic went through (the files' names are the machine's)
    out += [f"--zenoh-{f} FILE" for f in ("credentials", "ca", "cert", "key", "config", "acl")
            if getattr(args, f"zenoh_{f}", None)]
    if args.out:
        out.append(f"--out {args.out}")
    return " ".join(out)


def cmd_soak(args) -> int:
    """Run the soak; exit status 1 when anything errored (or the service could not start)."""
    from wncs.scenario import load

    from .paths import scenario_path
    from .transports import ZenohAuth

    path = str(scenario_path(args.scenario))
    load(path)  # refuse a bad scenario before any traffic
    if args.url is None and args.service_pid is not None:
        print("error: --service-pid goes with --url (a service started here is known)",
              file=sys.stderr)
        return 2
    quiet = args.json
    auth = ZenohAuth.from_args(args)
    if args.transport == "zenoh" and args.url is None:
        try:
            auth.service_args()  # refuse options that cannot secure a service started here
        except ValueError as e:
            print(f"error: {e}", file=sys.stderr)
            return 2
    elif args.url is not None and auth.acl is not None:
        print("error: --zenoh-acl is for the service started here (not with --url)",
              file=sys.stderr)
        return 2
    try:
        res = soak(args.transport, args.plants, args.minutes, args.slot_ms, path,
                   policy=args.policy, seed=args.seed, url=args.url,
                   connect=args.connect if args.url and args.transport == "zenoh" else None,
                   service_pid=args.service_pid, workers=args.workers,
                   warmup_s=args.warmup_s, state_every=args.state_every, token=args.token,
                   service_log=args.service_log,
                   zenoh_auth=auth if args.transport == "zenoh" else None,
                   log=(lambda *_: None) if quiet else print)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (RuntimeError, OSError) as e:  # no service to reach, or none started
        print(f"error: {e}", file=sys.stderr)
        return 1
    if args.out:
        res = write_report(res, args.out, _command(args))
    if quiet:
        print(json.dumps(res))
    else:
        rss, lat = res["rss_kb"], res["latency_ms"]
        print(f"{args.transport}: {res['plants']} plants × {res['minutes']:g} min, "
              f"{res['steps']:,} plant-slots; errors {res['errors']}, lost slots "
              f"{res['lost_slots']:,}, deadline misses {res['deadline_misses']:,} "
              f"({100 * res['miss_rate']:.3f} %)")
        print(f"  latency ms p50 {_f(lat['p50'])} p99 {_f(lat['p99'])}; p99 drift "
              f"{_f(res['p99_drift_ms'], '{:+.2f}')} ms; service RSS growth "
              f"{_mib(rss['growth_kb'], '{:+.2f}')} MiB; steal {_f(res['steal_ms'], '{:.0f}')}"
              " ms")
    return 1 if res["errors"] else 0


if __name__ == "__main__":
    if len(sys.argv) == 3 and sys.argv[1] == "--relay":
        sys.exit(_relay_main(sys.argv[2]))
    print("usage: python -m sim.soak --relay ENDPOINT (a zenoh router; the soak itself is "
          "python -m sim soak)", file=sys.stderr)
    sys.exit(2)
