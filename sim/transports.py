"""Ways to reach the edge controller: in-process, HTTP (lean keep-alive client), zenoh.

Every transport has ``create(plant_id, spec)`` (PUT /v1/plants/{id}), ``step(plant_id,
body, deadline_s) -> reply dict``, ``drops(plant_ids)`` (what the service dropped, from
its Prometheus counters) and ``close()``. A failure raises; the harness counts a
failed step as a missed slot.
"""

from __future__ import annotations

import collections
import http.client
import json
import os
import threading
import time
from dataclasses import dataclass
from urllib.parse import urlparse

from service.zenoh_frames import (
    DOWNLINK_BINARY,
    JSON,
    UPLINK_BINARY,
    FrameError,
    decode_downlink,
    encode_uplink,
)


class TransportError(RuntimeError):
    """The service did not answer, or answered with an error status."""


# The service's per-plant counters of dropped input, by the reason reported for them.
REQUEST_DROPS = {"wncs_conflicts_total": "conflict",  # 409: an older slot, another body
                 "wncs_rejected_total": "rejected"}  # 422: a body that does not fit
ZENOH_DROPS = "wncs_zenoh_dropped_total"  # label reason: late, duplicate, malformed, ...


def parse_drops(text: str, plant_ids, requests: bool = True) -> dict[str, int]:
    """Dropped input of ``plant_ids`` by reason, from a Prometheus text exposition.

    zenoh drops count under their own ``reason`` label; with ``requests`` the refused
    step requests too (``conflict``, ``rejected``). A zenoh front that steps a plant
    and sees it refused counts the message as ``malformed`` itself, so a zenoh run
    leaves ``requests`` off rather than count that message twice.
    """
    from prometheus_client.parser import text_string_to_metric_families

    plants = set(plant_ids)
    out: dict[str, int] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            if sample.labels.get("plant") not in plants:
                continue
            if sample.name == ZENOH_DROPS:
                reason = sample.labels.get("reason", "?")
            elif requests and sample.name in REQUEST_DROPS:
                reason = REQUEST_DROPS[sample.name]
            else:
                continue
            out[reason] = out.get(reason, 0) + int(sample.value)
    return out


def _same_again(first: dict, again: dict) -> None:
    """A repeated request must get the identical reply (SPEC §5 slot semantics)."""
    if again != first:
        raise TransportError("a repeated request got another reply")


class HttpTransport:
    """Plain ``http.client`` keep-alive connection: far leaner than a full client library."""

    def __init__(self, url: str = "http://127.0.0.1:8000", timeout_s: float = 2.0,
                 token: str | None = None):
        u = urlparse(url)
        self.host, self.port = u.hostname or "127.0.0.1", u.port or 80
        self.timeout_s = timeout_s
        self.headers = {"Content-Type": "application/json", "Connection": "keep-alive"}
        if token:
            self.headers["Authorization"] = f"Bearer {token}"
        self._local = threading.local()

    def _conn(self):
        c = getattr(self._local, "conn", None)
        if c is None:
            c = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
            self._local.conn = c
        return c

    def request(self, method: str, path: str, body: dict | None = None):
        data = None if body is None else json.dumps(body).encode()
        for attempt in (0, 1):  # one reconnect when a kept-alive connection went stale
            c = self._conn()
            try:
                c.request(method, path, body=data, headers=self.headers)
                r = c.getresponse()
                raw = r.read()
                break
            except (OSError, http.client.HTTPException) as e:
                c.close()
                self._local.conn = None
                if attempt:
                    raise TransportError(f"{method} {path}: {type(e).__name__}: {e}") from None
        if r.status == 307 and r.getheader("Location"):
            r, raw = self._redirected(method, path, r.getheader("Location"), data)
        try:
            payload = json.loads(raw) if raw else None
        except ValueError:
            raise TransportError(f"{method} {path}: HTTP {r.status}, body is not JSON") from None
        if r.status >= 400:
            detail = payload.get("detail") if isinstance(payload, dict) else payload
            raise TransportError(f"{method} {path}: HTTP {r.status}: {detail}")
        return payload

    def _redirected(self, method: str, path: str, location: str, data):
        """The same request to the instance that serves the plant (a sharded service
        answers 307 for a plant of another instance), on a connection of its own."""
        u = urlparse(location)
        c = http.client.HTTPConnection(u.hostname or self.host, u.port or 80,
                                       timeout=self.timeout_s)
        try:
            c.request(method, u.path + (f"?{u.query}" if u.query else ""), body=data,
                      headers=self.headers)
            r = c.getresponse()
            return r, r.read()
        except (OSError, http.client.HTTPException) as e:
            raise TransportError(f"{method} {path} at {location}: {type(e).__name__}: "
                                 f"{e}") from None
        finally:
            c.close()

    def metrics_text(self) -> str:
        """``GET /metrics`` (Prometheus text), on its own short-lived connection."""
        c = http.client.HTTPConnection(self.host, self.port, timeout=self.timeout_s)
        headers = {"Accept": "text/plain"}
        if "Authorization" in self.headers:  # a service with a read token
            headers["Authorization"] = self.headers["Authorization"]
        try:
            c.request("GET", "/metrics", headers=headers)
            r = c.getresponse()
            raw = r.read()
        except (OSError, http.client.HTTPException) as e:
            raise TransportError(f"GET /metrics: {type(e).__name__}: {e}") from None
        finally:
            c.close()
        if r.status != 200:
            raise TransportError(f"GET /metrics: HTTP {r.status}")
        return raw.decode("utf-8", "replace")

    def drops(self, plant_ids) -> dict[str, int]:
        return parse_drops(self.metrics_text(), plant_ids)

    def create(self, plant_id: str, spec: dict):
        return self.request("PUT", f"/v1/plants/{plant_id}", spec)

    def step(self, plant_id: str, body: dict, deadline_s: float, duplicate=False, late=False):
        reply = self.request("POST", f"/v1/plants/{plant_id}/step", body)
        if duplicate:
            _same_again(reply, self.request("POST", f"/v1/plants/{plant_id}/step", body))
        return reply

    def state(self, plant_id: str) -> dict:
        return self.request("GET", f"/v1/plants/{plant_id}/state")

    def close(self):
        c = getattr(self._local, "conn", None)
        if c is not None:
            c.close()


class InprocTransport:
    """Calls the service's controller core directly (no network), for reference runs."""

    def __init__(self, service=None):
        from service.inproc import InprocService

        self.svc = service or InprocService()

    def create(self, plant_id: str, spec: dict):
        return self.svc.create(plant_id, spec)

    def step(self, plant_id: str, body: dict, deadline_s: float, duplicate=False, late=False):
        reply = self.svc.step(plant_id, body)
        if duplicate:
            _same_again(reply, self.svc.step(plant_id, body))
        return reply

    def state(self, plant_id: str) -> dict:
        return self.svc.state(plant_id)

    def drops(self, plant_ids) -> dict[str, int]:
        """The in-process controllers' refusals (no network, so nothing late in transit)."""
        from prometheus_client import generate_latest

        return parse_drops(generate_latest(self.svc.metrics.registry).decode(), plant_ids)

    def close(self):
        pass


@dataclass(frozen=True)
class ZenohAuth:
    """What a client presents to a secured zenoh service: files only, no secret inline.

    ``credentials``: ``user:password`` on one line (zenoh user/password authentication);
    ``ca``: the CA certificate the service's certificate is checked against (tls/
    endpoints); ``cert``, ``key``: this client's certificate for mutual TLS; ``config``: a
    zenoh JSON5 file applied first. ``acl``: for a service that the command starts itself
    (``sim demo``, the benchmarks), its access control file.
    """

    credentials: str | None = None
    ca: str | None = None
    cert: str | None = None
    key: str | None = None
    config: str | None = None
    acl: str | None = None

    @classmethod
    def from_args(cls, args) -> ZenohAuth:
        """From the options of :func:`add_zenoh_options`."""
        return cls(**{f: getattr(args, f"zenoh_{f}", None)
                      for f in ("credentials", "ca", "cert", "key", "config", "acl")})

    @property
    def tls(self) -> bool:
        return self.ca is not None or self.cert is not None

    @property
    def scheme(self) -> str:
        """The link protocol of endpoints to a service secured so: ``tls`` or ``tcp``."""
        return "tls" if self.tls else "tcp"

    def client_fields(self) -> dict:
        return {"credentials": self.credentials, "ca": self.ca, "cert": self.cert,
                "key": self.key, "config": self.config}

    def service_args(self) -> list[str]:
        """Flags of a loopback ``python -m service`` that these options get into: the
        credentials as its one user, the certificate as its own (with mutual TLS: the
        client presents the same one), the ACL."""
        if self.tls and (self.cert is None or self.ca is None):
            raise ValueError("a service started here needs --zenoh-ca, --zenoh-cert and "
                             "--zenoh-key for its TLS listener (one certificate for both ends)")
        out = []
        for flag, v in (("--zenoh-users", self.credentials), ("--zenoh-ca", self.ca),
                        ("--zenoh-cert", self.cert), ("--zenoh-key", self.key),
                        ("--zenoh-acl", self.acl)):
            if v is not None:
                out += [flag, os.path.abspath(v)]  # the service may run elsewhere
        if self.cert is not None:
            out.append("--zenoh-mtls")
        return out


def add_zenoh_options(parser, service: bool = False) -> None:
    """The zenoh security options every client shares (``sim run``, ``sim load``, ``sim
    demo``, the benchmarks); ``service``: the command may start its own service, which then
    takes an ACL too."""
    g = parser.add_argument_group("zenoh security", "files only: no secret on the command line")
    g.add_argument("--zenoh-credentials", metavar="FILE",
                   help="'user:password' on one line (zenoh user/password authentication)")
    g.add_argument("--zenoh-ca", metavar="FILE",
                   help="CA certificate (PEM) that the service's certificate is checked "
                   "against; endpoints are then tls/")
    g.add_argument("--zenoh-cert", metavar="FILE",
                   help="this client's certificate (PEM), for mutual TLS")
    g.add_argument("--zenoh-key", metavar="FILE", help="its private key (PEM)")
    g.add_argument("--zenoh-config", metavar="FILE", help="a zenoh JSON5 config applied first")
    if service:
        g.add_argument("--zenoh-acl", metavar="FILE",
                       help="the access control file of the service started here")


def zenoh_config(connect: str | None, mode: str = "client", auth: ZenohAuth | None = None):
    """A zenoh config that reaches ``connect`` only (multicast scouting off), presenting
    ``auth``."""
    from service.zenoh_security import client_config

    fields = auth.client_fields() if auth is not None else {}
    return client_config([connect] if connect else [], mode, **fields)


FRAMES = ("per-device", "aggregated")
ENCODINGS = ("json", "binary")


def check_frames(frames: str, encoding: str) -> None:
    """Refuse a combination of ``--frames`` and ``--encoding`` that has no meaning."""
    if frames not in FRAMES:
        raise ValueError(f"--frames must be one of {', '.join(FRAMES)}, not {frames!r}")
    if encoding not in ENCODINGS:
        raise ValueError(f"--encoding must be one of {', '.join(ENCODINGS)}, not {encoding!r}")
    if frames == "per-device" and encoding != "json":
        raise ValueError("--encoding binary is for --frames aggregated (per-device messages "
                         "are JSON)")


def add_frames_options(parser) -> None:
    """``--frames`` and ``--encoding``: how a zenoh client carries a slot (SPEC §5)."""
    parser.add_argument("--frames", choices=FRAMES, default="per-device",
                        help="zenoh: every device on its own key, or one uplink and one "
                        "downlink frame a slot (what a radio gateway forwards)")
    parser.add_argument("--encoding", choices=ENCODINGS, default="json",
                        help="zenoh aggregated frames: JSON or the binary layout of "
                        "service.zenoh_frames")


class ZenohTransport:
    """A plant's slots over zenoh on the SPEC §5 keys, per device or in aggregated frames.

    Per device (``frames="per-device"``): the access point publishes
    ``wncs/{plant}/csi``; every sensor publishes its packet on
    ``wncs/{plant}/sensor/{m}`` and every actuator its ACK on ``wncs/{plant}/ack/{n}``
    (all of slot t−1's packets before slot t's CSI); the simulator listens on
    ``wncs/{plant}/schedule`` and every actuator on ``wncs/{plant}/actuator/{n}/cmd``.
    A schedule, or an actuator's command, that has not arrived by the deadline counts
    as missed: that actuator applies nothing.

    Aggregated (``frames="aggregated"``): a gateway publishes the slot's ``/step`` body
    on ``wncs/{plant}/uplink`` and hands the reply of ``wncs/{plant}/downlink`` to the
    devices, in JSON or the binary layout (``encoding``) of
    :mod:`service.zenoh_frames`; a downlink that has not arrived by the deadline is a
    missed slot. Plants are created over HTTP (``create_url``).

    Fencing (a sharded service's failover): a plant's actuators, and the gateway or the
    simulator reading the schedule or the downlink, apply only messages of the highest
    ``epoch`` they have seen (a message without one is epoch 0; a binary downlink carries
    it in its zenoh attachment). An older epoch's message is dropped and counted in
    :meth:`fenced`: a stale owner of the plant cannot drive an actuator once the one
    that took it over has been heard.
    """

    def __init__(self, connect: str = "tcp/127.0.0.1:7447", create_url: str | None = None,
                 lockstep_timeout_s: float | None = None, token: str | None = None,
                 auth: ZenohAuth | None = None, frames: str = "per-device",
                 encoding: str = "json"):
        import zenoh

        check_frames(frames, encoding)
        self.frames, self.encoding = frames, encoding
        self.aggregated = frames == "aggregated"
        self.zenoh = zenoh
        conf = zenoh_config(connect, auth=auth)
        try:
            self.session = zenoh.open(conf)
        except zenoh.ZError as e:
            raise TransportError(f"no zenoh session with {connect} (nothing listens there, or "
                                 f"it refused the credentials or certificate): {e}") from None
        self.http = HttpTransport(create_url, token=token) if create_url else None
        self.lockstep_timeout_s = lockstep_timeout_s
        self._plants = {}

    def create(self, plant_id: str, spec: dict, M: int, N: int, settle_s: float = 0.2):
        """Create the plant over HTTP (when ``create_url`` is set) and open its device keys
        (then wait ``settle_s`` for the declarations to reach the router)."""
        out = self.http.create(plant_id, spec) if self.http else None
        self._open(plant_id, N, M)
        if settle_s:
            time.sleep(settle_s)
        return out

    def state(self, plant_id: str) -> dict:
        if self.http is None:
            raise TransportError("plant state needs the service's HTTP address")
        return self.http.state(plant_id)

    def drops(self, plant_ids) -> dict[str, int]:
        if self.http is None:
            raise TransportError("no service HTTP address to read /metrics from")
        return parse_drops(self.http.metrics_text(), plant_ids, requests=False)

    def _open(self, plant_id, N, M):
        z = self.session
        # the callbacks only note what came and when; it is read on the caller's thread
        st = {"cond": threading.Condition(), "inbox": collections.deque(), "waiting": False,
              "schedule": {}, "cmd": {}, "pub": {}, "frames": self.aggregated, "last": None,
              "epoch": 0, "fenced": 0}
        key = f"wncs/{plant_id}"
        cond, inbox, now = st["cond"], st["inbox"], time.perf_counter

        def on_sample(n):  # n: the actuator of a command, None for the schedule
            def cb(sample):
                inbox.append((now(), n, sample.payload.to_bytes()))
                if st["waiting"]:
                    with cond:
                        cond.notify_all()
            return cb

        if self.aggregated:
            def on_frame(sample):  # the downlink, its form named by its encoding
                att = sample.attachment
                inbox.append((now(), str(sample.encoding), sample.payload.to_bytes(),
                              None if att is None else att.to_bytes()))
                if st["waiting"]:
                    with cond:
                        cond.notify_all()

            st["subs"] = [z.declare_subscriber(f"{key}/downlink", _direct(on_frame))]
            enc = UPLINK_BINARY if self.encoding == "binary" else JSON
            st["pub"]["uplink"] = z.declare_publisher(f"{key}/uplink",
                                                      encoding=self.zenoh.Encoding(enc))
            self._plants[plant_id] = st
            return
        st["subs"] = [z.declare_subscriber(f"{key}/schedule", _direct(on_sample(None)))]
        st["subs"] += [z.declare_subscriber(f"{key}/actuator/{n}/cmd", _direct(on_sample(n)))
                       for n in range(N)]
        st["pub"]["csi"] = z.declare_publisher(f"{key}/csi")
        st["pub"]["sensor"] = [z.declare_publisher(f"{key}/sensor/{m}") for m in range(M)]
        st["pub"]["ack"] = [z.declare_publisher(f"{key}/ack/{n}") for n in range(N)]
        self._plants[plant_id] = st

    def step(self, plant_id: str, body: dict, deadline_s: float, duplicate=False, late=False):
        self.send(plant_id, body, duplicate, late)
        return self.receive(plant_id, body["slot"], self.lockstep_timeout_s or deadline_s)

    def frame(self, body: dict) -> bytes:
        """The uplink frame of a ``/step`` body in this transport's encoding."""
        if self.encoding == "binary":
            return encode_uplink(body["slot"], body["csi"], body["measurements"], body["acks"])
        return json.dumps(body).encode()

    def send(self, plant_id: str, body: dict, duplicate=False, late=False):
        """Publish slot s−1's packets and slot s's CSI (every device on its own key), or
        the slot's uplink frame. Aggregated, ``late`` sends the last slot's frame again
        after this one (a frame for a closed slot)."""
        st = self._plants[plant_id]
        if st["frames"]:
            payload = self.frame(body)
            pub = st["pub"]["uplink"]
            for _ in range(2 if duplicate else 1):
                pub.put(payload)
            if late and st["last"] is not None:
                pub.put(st["last"])
            st["last"] = payload
            return
        s = body["slot"]
        times = 2 if duplicate else 1
        csi = json.dumps({"slot": s, "csi": body["csi"]})
        if late:  # the slot's packets come after the CSI that closed their slot
            st["pub"]["csi"].put(csi)
        for m in body["measurements"]:
            msg = json.dumps({"slot": s - 1, "value": m["value"]})
            for _ in range(times):
                st["pub"]["sensor"][m["sensor"]].put(msg)
        for n in body["acks"]:
            for _ in range(times):
                st["pub"]["ack"][n].put(json.dumps({"slot": s - 1}))
        if not late:
            for _ in range(times):
                st["pub"]["csi"].put(csi)

    def send_text(self, plant_id: str, s: int, csi: str, measurements, acks):
        """:meth:`send` for a load generator: the CSI already JSON text, no faults."""
        pub = self._plants[plant_id]["pub"]
        sensor, ack = pub["sensor"], pub["ack"]
        for m in measurements:
            sensor[m["sensor"]].put(f'{{"slot": {s - 1}, "value": {m["value"]!r}}}')
        if acks:
            msg = f'{{"slot": {s - 1}}}'
            for n in acks:
                ack[n].put(msg)
        pub["csi"].put(f'{{"slot": {s}, "csi": {csi}}}')

    def send_frame(self, plant_id: str, payload: bytes) -> None:
        """:meth:`send` for a load generator: the uplink frame already encoded."""
        self._plants[plant_id]["pub"]["uplink"].put(payload)

    @staticmethod
    def _sort(st) -> None:
        """File what the callbacks noted by slot: schedules (or downlink frames), and
        commands by actuator."""
        inbox, schedules, cmds = st["inbox"], st["schedule"], st["cmd"]
        if st["frames"]:
            while inbox:
                t, enc, payload, att = inbox.popleft()
                try:
                    if enc == DOWNLINK_BINARY:
                        msg = decode_downlink(payload)
                        if att is not None:
                            msg["epoch"] = int(att)
                    else:
                        msg = json.loads(payload)
                    if _fenced(st, msg):
                        continue
                    schedules[msg["slot"]] = (msg, t)
                except (ValueError, FrameError, KeyError, TypeError, AttributeError):
                    continue  # not a frame of ours: ignored
            return
        while inbox:
            t, n, payload = inbox.popleft()
            try:
                msg = json.loads(payload)
                slot = msg.get("slot")
                if _fenced(st, msg):
                    continue
                if n is None:
                    schedules[slot] = (msg, t)
                else:
                    cmds.setdefault(slot, {})[n] = (float(msg["u"]), t)
            except (ValueError, AttributeError, KeyError, TypeError):
                continue  # not a message of ours: ignored

    @staticmethod
    def _take(st, s: int):
        """Slot s's schedule with the commands the actuators got and the time the last of
        them came, once the schedule and every command it announces are in; else None."""
        got = st["schedule"].get(s)
        if got is None:
            return None
        sched, t_done = got
        if st["frames"]:  # the gateway hands each actuator its command of the frame
            for old in [k for k in st["schedule"] if not isinstance(k, int) or k <= s]:
                del st["schedule"][old]
            return sched, t_done
        cmds = st["cmd"].get(s, {})
        try:
            need = [c["actuator"] for c in sched.get("commands", ())]
            if not all(n in cmds for n in need):
                return None
            t_done = max([t_done] + [cmds[n][1] for n in need])
        except (TypeError, KeyError, AttributeError):
            pass  # a schedule that does not parse: the harness reports it
        for d in (st["schedule"], st["cmd"]):
            for old in [k for k in d if not isinstance(k, int) or k <= s]:
                del d[old]
        # actuators act on the commands they received on their own keys
        sched = dict(sched)
        sched["commands"] = [{"actuator": n, "u": u} for n, (u, _) in sorted(cmds.items())]
        return sched, t_done

    def fenced(self, plant_id: str) -> int:
        """Messages of ``plant_id`` dropped for an epoch older than one already seen."""
        st = self._plants[plant_id]
        with st["cond"]:
            self._sort(st)
        return st["fenced"]

    def collect(self, plant_id: str, s: int):
        """(reply, the time its last part came) of slot s if it is all in, else None."""
        st = self._plants[plant_id]
        self._sort(st)
        return self._take(st, s)

    def receive(self, plant_id: str, s: int, wait: float):
        """The schedule of slot s with the commands the actuators got, within ``wait`` s."""
        st = self._plants[plant_id]
        end = time.perf_counter() + wait
        with st["cond"]:
            st["waiting"] = True
            try:
                while True:
                    self._sort(st)
                    got = self._take(st, s)
                    if got is not None:
                        return got[0]
                    left = end - time.perf_counter()
                    if left <= 0:
                        raise TransportError(f"slot {s}: no schedule and commands within "
                                             f"{wait * 1e3:.1f} ms")
                    st["cond"].wait(left)
            finally:
                st["waiting"] = False

    def close(self):
        for st in self._plants.values():
            for s in st["subs"]:
                s.undeclare()
        self.session.close()


def _fenced(st, msg) -> bool:
    """Whether the plant's actuators refuse ``msg`` (a command, the schedule or the
    downlink) for an epoch older than the highest they have seen (counted); else notes
    its epoch. The simulated actuators of a plant share what they have seen: an actuator
    that has had no command of the new owner yet refuses the old one's too."""
    epoch = msg.get("epoch", 0)
    if not isinstance(epoch, int):
        raise TypeError("epoch")
    if epoch < st["epoch"]:
        st["fenced"] += 1
        return True
    st["epoch"] = epoch
    return False


def _direct(callback):
    """A zenoh callback run on the thread that received the sample: zenoh-python's
    default hands every sample to a Python thread of its subscriber first, a thread
    switch per message that costs more than these callbacks (which only take a lock)."""
    import zenoh

    try:
        return zenoh.handlers.Callback(callback, indirect=False)
    except (AttributeError, TypeError):  # a zenoh without the option
        return callback
