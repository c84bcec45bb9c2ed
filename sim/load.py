"""Load test: ramp the number of plants against one service until deadlines go.

Each plant has its own id, devices, random streams and connection. Plants are
spread over worker processes; in a worker, a few plants share a slot phase
and one batched radio (each plant still draws from its own episode's
streams, so its trajectory is the one ``sim run`` gives that episode), and the
groups' phases are spread evenly over the period, as independent plants'
clocks are. Over HTTP each plant has a raw keep-alive HTTP/1.1 connection; over
zenoh every device publishes or subscribes on its own key, or (``frames="aggregated"``)
each plant's gateway publishes one uplink frame a slot and takes the downlink frame, in
JSON or binary (a plant is created over HTTP first). The generator is kept lean so that
it is not what saturates: a worker wakes once per group and slot, request bodies are
written as text, replies are read with plain Python, and HTTP replies are timed by the
kernel's receive timestamp (the latency is the service's and the network's, not the
generator's). A step counts as a deadline miss when its reply comes later than
the slot budget or says ``deadline_met: false``. The capacity is the largest
plant count whose misses stay at or below 0.1 % and whose p99 latency stays
within the slot. A stage's plants are deleted from the service once its figures
are taken. A stage runs at least ``min_steps`` plant-slots (10,000 by
default: 0.1 % is then ten late replies; over 300 slots of two plants it would be
one, and one stall of the machine fails any stage that short). Loopback only;
every stage is bounded in slots and time.
"""

from __future__ import annotations

import collections
import gc
import json
import multiprocessing as mp
import os
import resource
import signal
import socket
import struct
import sys
import time

import numpy as np

MISS_LIMIT = 0.001
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux; absent: read time instead
_TIMESPEC = struct.Struct("qq")
_ANC = socket.CMSG_SPACE(_TIMESPEC.size)


def cpu_seconds(pid: int | None = None) -> float:
    """User + system CPU seconds of a process (this one when pid is None)."""
    if pid is None:
        r = resource.getrusage(resource.RUSAGE_SELF)
        return r.ru_utime + r.ru_stime
    try:
        with open(f"/proc/{pid}/stat") as f:
            parts = f.read().rsplit(")", 1)[1].split()
        return (int(parts[11]) + int(parts[12])) / os.sysconf("SC_CLK_TCK")
    except OSError:
        return float("nan")


# A worker's plants share slot phases (and a batched radio per phase): up to PER_PHASE
# plants a phase, over HTTP in as many as PHASES phases. More phases spread the requests
# more evenly over the slot; fewer cost the generator fewer wake-ups and radio calls.
# Over zenoh, groups are always PER_PHASE strong: spread thinner, they cost the
# generator and the service more (zenoh batches less) for no better tail.
PER_PHASE = 4
PHASES = 4
LATE_WAKE = 0.1  # of a slot: a generator this late re-times the group's slots


class _Slotted:
    """Plants of one worker that share a slot phase: one batched radio, their bodies as text.

    Each plant keeps its own random streams (episode ``ep`` of ``seed``), so its
    trajectory is the one ``sim run`` gives that episode; the radio's work for a
    slot is done once for the group, when its next slot opens.
    """

    def __init__(self, sc, seed, plants, phase):
        from .env import EVAL, PlantRadio

        self.sc = sc
        self.n = len(plants)
        self.ids = [pid for _, pid in plants]
        self.radio = PlantRadio(sc, self.n)
        self.radio.reset(seed, [ep for ep, _ in plants], EVAL)
        self.phase = phase
        self.s = -1  # the slot open now
        self.level = [repr(float(g)) for g in sc.gains]  # JSON text of each gain level
        self.chans = np.full((self.n, sc.D), -1)
        self.u = np.zeros((self.n, sc.N))
        self.meas = [[] for _ in range(self.n)]
        self.acks = [[] for _ in range(self.n)]

    def csi_texts(self) -> list[str]:
        """G(t) of every plant as JSON text (each gain exactly as json.dumps writes it)."""
        level, L = self.level, self.sc.L
        out = []
        for h in self.radio.h.reshape(self.n, -1).tolist():
            cells = [level[k] for k in h]
            out.append("[[" + "], [".join([", ".join(cells[a:a + L])
                                           for a in range(0, len(cells), L)]) + "]]")
        return out

    def bodies(self, s: int) -> list[bytes]:
        """The step bodies of slot s: G(s) and what got through in slot s−1."""
        out = []
        for csi, meas, acks in zip(self.csi_texts(), self.meas, self.acks, strict=True):
            m = ", ".join([f'{{"sensor": {x["sensor"]}, "value": {x["value"]!r}}}' for x in meas])
            out.append(f'{{"slot": {s}, "csi": {csi}, "measurements": [{m}], "acks": '
                       f'[{", ".join(map(str, acks))}]}}'.encode())
        return out

    def frames(self, s: int) -> list[bytes]:
        """The binary uplink frames of slot s (:mod:`service.zenoh_frames`): the same
        bodies as :meth:`bodies`, floats as float64."""
        from service.zenoh_frames import encode_uplink

        return [encode_uplink(s, G, meas, acks)
                for G, meas, acks in zip(self.radio.csi, self.meas, self.acks, strict=True)]

    def take(self, i: int, chans, u) -> None:
        self.chans[i] = chans
        self.u[i] = u

    def close_slot(self) -> None:
        """Play the slot under the replies taken (a plant without one: nobody sends)."""
        from wncs.matching import from_channels

        from .harness import play_slot

        u_rx, self.meas, self.acks = play_slot(self.radio, from_channels(self.chans, self.sc.L),
                                               self.u)
        self.radio.advance(u_rx)
        self.chans.fill(-1)
        self.u.fill(0.0)


class _Conn:
    """One plant's keep-alive HTTP/1.1 connection: requests written whole, replies parsed
    from the bytes as they come (Content-Length framing, as the service answers)."""

    __slots__ = ("addr", "sock", "buf", "head", "out")

    def __init__(self, host, port, head: bytes):
        self.addr = (host, port)
        self.head = head  # request line and headers up to "Content-Length: "
        self.sock = None
        self.buf = b""
        self.out = collections.deque()  # (slot, time sent) of the requests not answered

    def open(self):
        self.sock = socket.create_connection(self.addr, timeout=5.0)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.buf = b""
        self.out.clear()

    def paced(self):
        """Non-blocking, with the kernel's receive time of what is read."""
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)

    def reopen(self):
        self.close()
        try:
            self.open()
            self.paced()
        except OSError:
            self.close()

    def close(self):
        if self.sock is not None:
            self.sock.close()
            self.sock = None
        self.out.clear()

    def send(self, slot: int, body: bytes) -> bool:
        """Send a step request (False when the connection is gone: it is made anew)."""
        if self.sock is None:
            self.reopen()
            return False
        try:
            self.sock.sendall(self.head + b"%d\r\n\r\n" % len(body) + body)
        except OSError:
            self.reopen()
            return False
        self.out.append((slot, time.time()))
        return True

    def read(self) -> list[tuple[int, bytes, float]]:
        """(status, payload, time received) of the replies completed by what has come."""
        if self.sock is None:
            return []
        got = []
        while len(got) < len(self.out):  # no more replies are owed: no read to find that
            try:
                data, anc, _, _ = self.sock.recvmsg(65536, _ANC)
            except BlockingIOError:
                return got
            if not data:
                raise ConnectionResetError("the service closed the connection")
            t_rx = time.time()
            for level, kind, raw in anc:
                if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack_from(raw)
                    t_rx = sec + nsec * 1e-9
            got += [(status, payload, t_rx) for status, payload in self.replies(data)]
        return got

    def replies(self, data: bytes) -> list[tuple[int, bytes]]:
        """(status, payload) of every reply that ``data`` completes."""
        buf = self.buf + data
        out = []
        while True:
            i = buf.find(b"\r\n\r\n")
            if i < 0:
                break
            head = buf[:i].lower()
            length = 0
            j = head.find(b"\r\ncontent-length:")
            if j >= 0:
                e = head.find(b"\r\n", j + 2)
                length = int(head[j + 17:e if e >= 0 else i])
            if len(buf) < i + 4 + length:
                break
            out.append((int(head[9:12]), buf[i + 4:i + 4 + length]))
            buf = buf[i + 4 + length:]
        self.buf = buf
        return out

    def call(self, body: bytes) -> tuple[int, bytes]:
        """A blocking request (plant creation, before the paced loop)."""
        self.sock.sendall(self.head + b"%d\r\n\r\n" % len(body) + body)
        while True:
            data = self.sock.recv(65536)
            if not data:
                raise ConnectionError("the service closed the connection")
            got = self.replies(data)
            if got:
                return got[0]


def _http_worker(host, port, plant_ids, sc, policy, seed, slots, slot_ms, t0, token, phases):
    """Plants of one worker over HTTP, one keep-alive connection each, paced at the slot.

    The worker wakes once per group and slot: slot s of a group opens at
    t0 + (s + phase)·T (re-timed when this loop wakes late, see :func:`_next_open`),
    which is also slot s−1's deadline. It then reads what the
    connections hold — each reply timed by the kernel's receive timestamp, so the
    latency is the service's and the network's, not this loop's — plays slot s−1
    from the replies in time (a plant without one missed it: its devices stay
    silent), and sends every plant's request for slot s. A request goes out on time
    even when the last reply is late (HTTP/1.1 pipelining); the late reply is timed
    and dropped when it comes.
    """
    import json

    from .harness import ReplyError, reply_channels

    slot_s = slot_ms / 1e3
    auth = f"Authorization: Bearer {token}\r\n" if token else ""

    def head(method, path):
        return (f"{method} {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
                f"{auth}Content-Length: ").encode()

    spec = json.dumps({"scenario": sc.name, "policy": policy, "seed": seed,
                       "slot_ms": slot_ms}).encode()
    groups = _phase_groups(plant_ids, phases, sc, seed)
    for g in groups:
        g.conns = []
        for pid in g.ids:
            c = _Conn(host, port, head("PUT", f"/v1/plants/{pid}"))
            c.open()
            status, payload = c.call(spec)
            if status >= 400:
                raise RuntimeError(f"HTTP {status}: {payload[:200]!r}")
            c.head = head("POST", f"/v1/plants/{pid}/step")
            c.paced()
            g.conns.append(c)
    lat, misses, errors = [], 0, 0

    def gather(g):
        """Take the replies in; returns the plants that answered the open slot in time."""
        nonlocal errors, misses
        for i, c in enumerate(g.conns):
            try:
                got = c.read()
            except OSError:  # the connection is gone: its slots are missed, then a new one
                errors += 1
                c.reopen()
                continue
            for status, payload, t_rx in got:
                slot, t_tx = c.out.popleft()
                dt = t_rx - t_tx
                lat.append(dt * 1e3)
                if slot != g.s:
                    continue  # the late reply of a slot already closed (counted then)
                try:
                    if status >= 400:
                        raise ReplyError(f"HTTP {status}")
                    rep = json.loads(payload)
                    chans, u, _ = reply_channels(rep, slot, sc.M, sc.N, sc.L)
                except ValueError:  # refused, not JSON, or a reply that does not fit
                    errors += 1
                    continue
                missed, used = _judged(dt, slot_s, rep)
                misses += missed
                if used:
                    g.take(i, chans, u)
            if c.out and c.out[-1][0] == g.s:  # no reply by the deadline: missed
                misses += 1

    for g in _paced(groups, t0, slot_s, slots):
        if g.s >= 0:
            gather(g)
            g.close_slot()
        g.s += 1
        if g.s >= slots:
            continue
        for c, body in zip(g.conns, g.bodies(g.s), strict=True):
            if len(c.out) >= 2:  # hopelessly behind: the slot is missed, not an error
                misses += 1
            elif not c.send(g.s, body):  # no link
                errors += 1
    for g in groups:
        for c in g.conns:
            c.close()
    return lat, misses, errors


def _judged(dt: float, slot_s: float, rep: dict) -> tuple[int, bool]:
    """(misses, applied) of a reply ``dt`` seconds after its request: after the deadline it
    is missed and nobody acts on it; in time but over the service's own budget
    (``deadline_met`` false) it is missed and applied."""
    if dt > slot_s:
        return 1, False
    return (0 if rep.get("deadline_met", True) else 1), True


def _paced(groups, t0: float, slot_s: float, slots: int):
    """Each group when its next slot opens, in time order, sleeping until then. The
    caller closes slot ``g.s`` (when ≥ 0), advances ``g.s`` and, below ``slots``, sends
    that slot; the group's next opening is then set by :func:`_next_open`."""
    due = [t0 + g.phase * slot_s for g in groups]
    inf = float("inf")
    while True:
        j = min(range(len(groups)), key=due.__getitem__)
        if due[j] == inf:
            return
        wait = due[j] - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        g = groups[j]
        yield g
        due[j] = inf if g.s >= slots else _next_open(due[j], slot_s)


def _next_open(due: float, slot_s: float) -> float:
    """When a group's next slot opens (and the one just sent closes): a slot after this
    one opened, or, when this loop woke late (a busy machine), a slot after the requests
    went out, so that the service is not charged for the generator's delay."""
    now = time.perf_counter()
    return now + slot_s if now - due > LATE_WAKE * slot_s else due + slot_s


def _phase_groups(plant_ids, phases, sc, seed):
    """The worker's plants in groups of at most PER_PHASE with one phase each."""
    by_phase: dict[float, list] = {}
    for pl, ph in zip(plant_ids, phases, strict=True):
        by_phase.setdefault(ph, []).append(pl)
    groups = []
    for ph, members in sorted(by_phase.items()):
        for a in range(0, len(members), PER_PHASE):
            part = members[a:a + PER_PHASE]
            groups.append(_Slotted(sc, seed, part, ph))
    return groups


def _zenoh_worker(connect, url, plant_ids, sc, policy, seed, slots, slot_ms, t0, phases,
                  token=None, auth=None, frames="per-device", encoding="json"):
    """Plants of one worker over zenoh: every device on its own key, or one uplink and
    one downlink frame a plant and slot, paced at the slot.

    The main thread only wakes to open slots: the transport's callbacks gather the
    schedules and commands, and a group's slot s is played from what had come when
    slot s+1 opens (later is missed: the actuators apply nothing).
    """
    from .harness import ReplyError, reply_channels
    from .transports import ZenohTransport

    tr = ZenohTransport(connect, create_url=url, token=token, auth=auth, frames=frames,
                        encoding=encoding)
    for _, pid in plant_ids:
        tr.create(pid, {"scenario": sc.name, "policy": policy, "seed": seed,
                        "slot_ms": slot_ms}, sc.M, sc.N, settle_s=0.0)
    time.sleep(0.2)  # let the declarations reach the router
    slot_s = slot_ms / 1e3
    t0 = max(t0, time.perf_counter() + 0.1)
    groups = _phase_groups(plant_ids, phases, sc, seed)
    lat, misses, errors = [], 0, 0
    for g in groups:
        g.sent = [0.0] * g.n
    for g in _paced(groups, t0, slot_s, slots):
        if g.s >= 0:  # close slot s with what has come by now
            for i, pid in enumerate(g.ids):
                got = tr.collect(pid, g.s)
                if got is None:
                    misses += 1
                    continue
                rep, t_done = got
                try:
                    chans, u, _ = reply_channels(rep, g.s, sc.M, sc.N, sc.L)
                except ReplyError:
                    errors += 1
                    continue
                dt = t_done - g.sent[i]
                lat.append(dt * 1e3)
                missed, used = _judged(dt, slot_s, rep)
                misses += missed
                if used:
                    g.take(i, chans, u)
            g.close_slot()
        g.s += 1
        if g.s >= slots:
            continue
        if tr.aggregated:
            payloads = g.frames(g.s) if encoding == "binary" else g.bodies(g.s)
            for i, (pid, payload) in enumerate(zip(g.ids, payloads, strict=True)):
                g.sent[i] = time.perf_counter()
                tr.send_frame(pid, payload)
            continue
        for i, (pid, csi, meas, acks) in enumerate(zip(g.ids, g.csi_texts(), g.meas, g.acks,
                                                        strict=True)):
            g.sent[i] = time.perf_counter()
            tr.send_text(pid, g.s, csi, meas, acks)
    tr.close()
    return lat, misses, errors


_SCENARIOS: dict = {}  # loaded once in the parent; forked workers find them here


def _prepare(scenario_path, connect) -> None:
    """Imports and the scenario, in the parent: each worker forks with them done."""
    from wncs import matching  # noqa: F401
    from wncs.scenario import load

    from . import env, harness, transports  # noqa: F401

    if connect:
        import zenoh  # noqa: F401
    if scenario_path not in _SCENARIOS:
        _SCENARIOS[scenario_path] = load(scenario_path)


def _worker(args):
    (host, port, plant_ids, scenario_path, policy, seed, slots, slot_ms, t0, token,
     connect, phases, zenoh_auth, frames, encoding) = args
    from wncs.scenario import load

    sc = _SCENARIOS.get(scenario_path) or load(scenario_path)
    # forked with the parent's handlers (sim.service_proc.stopped_on_signals): the pool's
    # SIGTERM ends a worker at once
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    gc.freeze()  # what the parent built stays out of the collector's way
    c0 = cpu_seconds()
    if connect:
        try:
            lat, misses, errors = _zenoh_worker(connect, f"http://{host}:{port}", plant_ids,
                                                sc, policy, seed, slots, slot_ms, t0, phases,
                                                token, zenoh_auth, frames, encoding)
        except (OSError, RuntimeError, ValueError) as e:  # no session, or no plants: all missed
            print(f"load worker: {e}", file=sys.stderr)
            lat, misses, errors = [], 0, slots * len(plant_ids)
    else:
        try:
            lat, misses, errors = _http_worker(host, port, plant_ids, sc, policy, seed, slots,
                                               slot_ms, t0, token, phases)
        except (OSError, RuntimeError):  # the plants could not be created: all missed
            lat, misses, errors = [], 0, slots * len(plant_ids)
    return lat, misses, errors, cpu_seconds() - c0


STALL_MS = 5.0  # a probe's 1 ms sleep that overran by more than this counts as a stall


def _stall_probe(stop, out) -> None:
    """Sleep 1 ms at a time until ``stop`` is set; report how often the machine woke this
    process more than STALL_MS late, and the worst (what no service can answer through).
    The probe may run on any CPU: a stall of one CPU while another is free goes unseen
    here (the steal column of :func:`stage` counts the hypervisor's share)."""
    n, worst = 0, 0.0
    parent = os.getppid()
    while not stop.is_set() and os.getppid() == parent:  # nor outlive a killed parent
        t = time.perf_counter()
        time.sleep(0.001)
        late = (time.perf_counter() - t - 0.001) * 1e3
        if late > STALL_MS:
            n += 1
            worst = max(worst, late)
    out.put((n, worst))


def _delete_plants(host, port, plant_ids, token=None) -> int:
    """DELETE a stage's plants from the service once its figures are taken, so that a ramp
    leaves the service as it found it; returns how many could not be deleted."""
    auth = f"Authorization: Bearer {token}\r\n" if token else ""
    c = _Conn(host, port, b"")
    try:
        c.open()
    except OSError:
        return len(plant_ids)
    failed = 0
    try:
        for k, pid in enumerate(plant_ids):
            c.head = (f"DELETE /v1/plants/{pid} HTTP/1.1\r\nHost: {host}\r\n{auth}"
                      "Content-Length: ").encode()
            try:
                status, _ = c.call(b"")
            except OSError:  # the service went away: the rest stay
                return failed + len(plant_ids) - k
            failed += status not in (204, 404)
    finally:
        c.close()
    return failed


def _steal_ms() -> float | None:
    """CPU time the hypervisor gave to others, summed over CPUs (/proc/stat), ms."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) * 1e3 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


def stage(host, port, n_plants, scenario_path, policy, seed, slots, slot_ms, workers,
          service_pid=None, token=None, offset=0, connect=None, zenoh_auth=None,
          frames="per-device", encoding="json"):
    """Run one load stage of ``n_plants`` plants for ``slots`` slots; returns its figures
    (over zenoh, ``frames`` and ``encoding`` as :class:`sim.transports.ZenohTransport`)."""
    workers = max(1, min(workers, n_plants))
    groups = [[] for _ in range(workers)]
    for i in range(n_plants):
        groups[i % workers].append((offset + i, f"load{offset + i}"))
    # over HTTP, the fewest plants a phase that keep a worker within PHASES phases (at
    # most PER_PHASE a phase beyond that); the phases of all workers' groups are spread
    # evenly over the period, interleaved across workers
    per_phase = PER_PHASE if connect else min(PER_PHASE, -(-len(groups[0]) // PHASES))
    per_worker = -(-len(groups[0]) // per_phase)
    phases = [[((k // per_phase) * workers + w) / (per_worker * workers) for k in range(len(g))]
              for w, g in enumerate(groups)]
    _prepare(scenario_path, connect)
    # forked workers start with the imports done; this process must not have a zenoh
    # session open (zenoh's runtime does not survive a fork)
    t0 = time.perf_counter() + 0.5 + 0.02 * n_plants  # time for every plant to be created
    svc0 = cpu_seconds(service_pid) if service_pid else float("nan")
    w0 = time.perf_counter()
    ctx = mp.get_context("fork")
    stop, found = ctx.Event(), ctx.Queue()
    probe = ctx.Process(target=_stall_probe, args=(stop, found), daemon=True)
    probe.start()
    steal0 = _steal_ms()
    try:
        with ctx.Pool(workers) as pool:
            res = pool.map(_worker, [(host, port, g, scenario_path, policy, seed, slots,
                                      slot_ms, t0, token, connect, ph, zenoh_auth, frames,
                                      encoding)
                                     for g, ph in zip(groups, phases, strict=True)])
    finally:
        stop.set()
    steal1 = _steal_ms()
    try:
        stalls, worst = found.get(timeout=5.0)
    except Exception:  # the probe died: say so rather than guess
        stalls, worst = None, None
    probe.join(timeout=1.0)
    wall = time.perf_counter() - w0
    service_cpu = cpu_seconds(service_pid) - svc0 if service_pid else None
    undeleted = _delete_plants(host, port, [pid for g in groups for _, pid in g], token)
    lat = np.concatenate([np.asarray(r[0]) for r in res]) if res else np.array([])
    steps = n_plants * slots
    misses = sum(r[1] for r in res) + sum(r[2] for r in res)
    return {
        "plants": n_plants, "slots": slots, "steps": steps,
        "miss_rate": misses / steps,
        "errors": int(sum(r[2] for r in res)),
        "p50_ms": float(np.percentile(lat, 50)) if lat.size else None,
        "p99_ms": float(np.percentile(lat, 99)) if lat.size else None,
        "steps_per_s": steps / wall,
        "client_cpu_s": float(sum(r[3] for r in res)),
        "service_cpu_s": service_cpu,
        "wall_s": wall,
        "stalls": stalls, "worst_stall_ms": worst,
        "steal_ms": None if steal0 is None or steal1 is None else steal1 - steal0,
        "undeleted": undeleted,
    }


def _ms(v) -> str:
    return "—" if v is None else f"{v:.0f}"


def ramp(url: str, scenario_path: str, policy: str, seed: int, slots: int, slot_ms: float,
         start: int, step: int, max_plants: int, workers: int, service_pid=None, token=None,
         budget_s: float = 300.0, log=print, connect: str | None = None,
         rerun_stalled: bool = True, min_steps: int = 0, zenoh_auth=None,
         frames: str = "per-device", encoding: str = "json"):
    """Stages of growing size until a stage fails; the capacity is the last one that held.

    A stage of ``n`` plants runs ``max(slots, ⌈min_steps / n⌉)`` slots. The result says
    why the ramp ``ended``: ``failed`` (a stage did not hold), ``max_plants`` or
    ``budget`` (``budget_s`` ran out before the next stage; the capacity is then a
    lower bound).

    With ``rerun_stalled`` a stage that failed while the machine was not all the service's
    runs once more at the same size (both are reported): the stall probe saw it hold
    processes for at least the slot less the stage's p99 (enough to push a reply at the
    p99 past the deadline), or the hypervisor took CPU time (steal; it comes in 10 ms
    ticks, a slot: a CPU taken from the service that long costs every plant in flight
    its slot, while the probe may run on the other CPU and see nothing).
    """
    from urllib.parse import urlparse

    u = urlparse(url)
    host, port = u.hostname or "127.0.0.1", u.port or 80
    stages, capacity, n, offset = [], 0, start, 0
    t_end = time.perf_counter() + budget_s
    rerun, ended = False, "max_plants"
    while n <= max_plants:
        if time.perf_counter() >= t_end:
            ended = "budget"
            break
        n_slots = max(slots, -(-min_steps // n))
        st = stage(host, port, n, scenario_path, policy, seed, n_slots, slot_ms, workers,
                   service_pid, token, offset, connect, zenoh_auth, frames, encoding)
        offset += n
        ok = st["miss_rate"] <= MISS_LIMIT and (st["p99_ms"] or 1e9) <= slot_ms
        st["held"] = ok
        # a stage that failed while the machine held processes long enough to push a reply
        # at the stage's p99 past the deadline, or gave a CPU to another guest, measured
        # the machine: it runs once more (both are reported)
        stalled = ((st.get("worst_stall_ms") or 0.0)
                   >= slot_ms - min(st["p99_ms"] or 0.0, slot_ms)
                   or (st.get("steal_ms") or 0.0) > 0.0)
        st["rerun"] = bool(not ok and not rerun and rerun_stalled and stalled)
        stages.append(st)
        log(f"{n:>4} plants, {n_slots} slots: misses {100 * st['miss_rate']:.2f} %, "
            f"p50 {st['p50_ms'] or float('nan'):.2f} ms, "
            f"p99 {st['p99_ms'] or float('nan'):.2f} ms, "
            f"{st['steps_per_s']:.0f} steps/s, client CPU {st['client_cpu_s']:.1f} s, service CPU "
            f"{st['service_cpu_s'] if st['service_cpu_s'] is not None else float('nan'):.1f} s, "
            f"stalls > {STALL_MS:.0f} ms {st['stalls']} (worst {st['worst_stall_ms'] or 0:.1f}),"
            f" steal {_ms(st.get('steal_ms'))} ms "
            f"{'held' if ok else 'FAILED'}{' (machine stall: once more)' if st['rerun'] else ''}")
        if st["rerun"]:
            rerun = True
            continue
        if not ok:
            ended = "failed"
            break
        capacity, rerun = n, False
        n += step
    return {"capacity": capacity, "stages": stages, "ended": ended,
            "min_steps": min_steps}


_ENDED = {"failed": ".", "max_plants": ": every stage up to --max-plants held.",
          "budget": ": the time budget ended the ramp first, so this is a lower bound."}


def write_report(res: dict, path: str, command: str) -> None:
    """The stages of a ramp as a Markdown table (``path``) and JSON (``.json`` beside it)."""
    import platform
    from pathlib import Path

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    doc = {"command": command, **res}
    p.with_suffix(".json").write_text(json.dumps(doc, indent=1) + "\n")
    lines = [f"# Load test over {res['transport']}", "", f"Command: `{command}`", "",
             f"{platform.machine()}, {os.cpu_count()} CPUs, Python {platform.python_version()}; "
             f"service and load generator on the same machine, loopback. Policy "
             f"`{res['policy']}`, scenario {res['scenario']}, {res['slot_ms']} ms slots.", "",
             f"**Capacity: {res['capacity']} plants** (misses ≤ {100 * MISS_LIMIT:.1f} % and "
             f"p99 ≤ the slot){_ENDED[res.get('ended', 'failed')]}", "",
             f"Every stage ran at least {res.get('min_steps', 0):,} plant-slots.", "",
             f"Stalls: how often a probe process sleeping 1 ms at a time woke more than "
             f"{STALL_MS:.0f} ms late during the stage, and the worst (ms): the machine holding "
             "every process, which shows in the misses of any service. Steal: the CPU time "
             "the hypervisor gave to other guests during the stage, over all CPUs "
             "(/proc/stat, in 10 ms ticks): a CPU taken from the service while the probe ran "
             "on the other shows there, not as a stall. A stage that failed "
             "with a stall of at least the slot less its p99, or with steal, is run once "
             "more at the same size.", "",
             "| plants | slots | steps | misses % | p50 ms | p99 ms | steps/s | client CPU s | "
             "service CPU s | wall s | stalls (worst ms) | steal ms | held |",
             "|" + "---:|" * 12 + "---|"]
    for s in res["stages"]:
        svc = "—" if s["service_cpu_s"] is None else f"{s['service_cpu_s']:.1f}"
        stall = ("—" if s.get("stalls") is None
                 else f"{s['stalls']} ({s['worst_stall_ms']:.1f})" if s["stalls"] else "0")
        steal = "—" if s.get("steal_ms") is None else f"{s['steal_ms']:.0f}"
        held = "yes" if s["held"] else "no, run again (stall)" if s.get("rerun") \
            else "no"
        lines.append(f"| {s['plants']} | {s['slots']} | {s['steps']} | "
                     f"{100 * s['miss_rate']:.2f} | {s['p50_ms'] or float('nan'):.2f} | "
                     f"{s['p99_ms'] or float('nan'):.2f} | "
                     f"{s['steps_per_s']:.0f} | "
                     f"{s['client_cpu_s']:.1f} | {svc} | {s['wall_s']:.1f} | {stall} | "
                     f"{steal} | {held} |")
    p.write_text("\n".join(lines) + "\n")
