"""Aggregated zenoh frames (SPEC §5): the codecs, the front's uplink and downlink, and the
AsyncAPI document (openapi/asyncapi.yaml) held against the front."""

from __future__ import annotations

import json
import queue
import re
import struct
import time

import jsonschema_rs
import numpy as np
import pytest
import yaml
import zenoh
from hypothesis import given
from hypothesis import strategies as st
from service_helpers import ROOT, csi_rows, outcome

from service import zenoh_front
from service.cluster import CLUSTER_KEYS
from service.zenoh_frames import (
    DOWNLINK_BINARY,
    JSON,
    UPLINK_BINARY,
    FrameError,
    decode_downlink,
    decode_uplink,
    encode_downlink,
    encode_uplink,
    uplink_json,
)

D, L, M, N = 10, 5, 5, 5
DOC = yaml.safe_load((ROOT / "openapi" / "asyncapi.yaml").read_text())
OPENAPI = json.loads((ROOT / "openapi" / "openapi.json").read_text())


# --------------------------------------------------------------------------- the document
def _pointer(doc, pointer: str):
    node = doc
    for part in pointer.strip("/").split("/"):
        node = node[part.replace("~1", "/").replace("~0", "~")]
    return node


def inline(node, here=DOC):
    """``node`` with every $ref replaced by what it names (this document, or a pointer
    into openapi.json beside it, whose own refs are then read in openapi.json)."""
    if isinstance(node, dict):
        if "$ref" in node:
            file, _, pointer = node["$ref"].partition("#")
            doc = {"": here, "openapi.json": OPENAPI}[file]
            return inline(_pointer(doc, pointer), doc)
        return {k: inline(v, here) for k, v in node.items()}
    if isinstance(node, list):
        return [inline(v, here) for v in node]
    return node


def channel_of(key: str):
    """The document's channel (name, object) whose address ``key`` is an instance of."""
    for name, ch in DOC["channels"].items():
        pattern = re.sub(r"\\\{[a-z_]+\\\}", "[^/]+", re.escape(ch["address"]))
        if re.fullmatch(pattern, key):
            return name, inline(ch)
    return None, None


def message_for(channel: dict, content_type: str) -> dict:
    found = [m for m in channel["messages"].values()
             if m.get("contentType", DOC["defaultContentType"]) == content_type]
    assert len(found) >= 1, f"no message of {content_type} on {channel['address']}"
    return found[0]


def validate(schema: dict, instance) -> None:
    errors = [str(e).splitlines()[0] for e in
              jsonschema_rs.validator_for(schema).iter_errors(instance)]
    assert not errors, errors


_TYPES = {"u8": "B", "u16": "H", "u32": "I", "u64": "Q", "i16": "h", "f64": "d"}


def read_layout(message: dict, buf: bytes) -> dict:
    """The fields of a binary frame read by the message's documented ``x-layout`` alone."""
    layout = message["x-layout"]
    assert layout["byte-order"] == "little-endian"
    out, off = {}, 0
    for f in layout["fields"]:
        code = _TYPES[f["type"]]
        if "count" in f:
            n = eval(f["count"], {"__builtins__": {}}, dict(out))  # noqa: S307 - the doc's arithmetic
            out[f["name"]] = list(struct.unpack_from(f"<{n}{code}", buf, off))
        else:
            n = 1
            out[f["name"]] = struct.unpack_from(f"<{code}", buf, off)[0]
        off += n * struct.calcsize(code)
    assert off == len(buf), f"the layout covers {off} of {len(buf)} bytes"
    return out


def uplink_by_doc(buf: bytes) -> dict:
    """The /step body of a binary uplink, read by the document's layout."""
    f = read_layout(DOC["components"]["messages"]["uplinkBinary"], buf)
    cols = f["L"]
    return {"slot": f["slot"],
            "csi": [f["csi"][d * cols:(d + 1) * cols] for d in range(f["D"])],
            "measurements": [{"sensor": m, "value": v}
                             for m, v in zip(f["sensors"], f["values"], strict=True)],
            "acks": f["acks"]}


def downlink_by_doc(buf: bytes) -> dict:
    """The step reply of a binary downlink, read by the document's layout."""
    f = read_layout(DOC["components"]["messages"]["downlinkBinary"], buf)
    ch = [None if c < 0 else c for c in f["channels"]]
    act = ch[f["M"]:]
    scheduled = [n for n, c in enumerate(act) if c is not None]
    return {
        "slot": f["slot"], "sensor_channels": ch[:f["M"]], "actuator_channels": act,
        "commands": [{"actuator": n, "u": u} for n, u in zip(scheduled, f["u"], strict=True)],
        "policy": bytes(f["policy"]).decode(), "fallback": bool(f["flags"] & 1),
        "diverged": bool(f["flags"] & 2),
        "estimate": {"state_cost": f["state_cost"], "estimation_cost": f["estimation_cost"]},
        "timing_us": {"estimator": f["t_estimator"], "policy": f["t_policy"],
                      "matching": f["t_matching"], "total": f["t_total"]},
        "deadline_met": bool(f["flags"] & 4), "missed_slots": f["missed_slots"],
    }


def test_the_documents_keys_are_the_fronts():
    """Every key the front takes, publishes or answers is a channel of the document, and
    every channel is one of them; receive operations are the front's inputs and the
    queryable, send operations its outputs; its one subscriber and its queryable cover
    exactly those keys."""
    channels = {ch["address"] for ch in DOC["channels"].values()}
    front = set(zenoh_front.INPUT_KEYS + zenoh_front.OUTPUT_KEYS + zenoh_front.QUERYABLE_KEYS)
    # the scale-out keys, which each instance both sends and receives
    cluster = set(CLUSTER_KEYS)
    assert channels == front | cluster
    by_action: dict[str, set] = {"receive": set(), "send": set()}
    for op in inline(DOC["operations"]).values():
        if op["channel"]["address"] in cluster:
            by_action.setdefault("cluster " + op["action"], set()).add(
                op["channel"]["address"])
            continue
        by_action[op["action"]].add(op["channel"]["address"])
    assert by_action["cluster send"] == by_action["cluster receive"] == cluster
    assert by_action["receive"] == set(zenoh_front.INPUT_KEYS + zenoh_front.QUERYABLE_KEYS)
    assert by_action["send"] == set(zenoh_front.OUTPUT_KEYS)
    sub = zenoh.KeyExpr(zenoh_front.SUBSCRIBED)
    for key in zenoh_front.INPUT_KEYS:
        assert sub.includes(zenoh.KeyExpr(re.sub(r"\{[a-z_]+\}", "*", key))), key
    # every parameter of an address is declared on its channel
    for ch in DOC["channels"].values():
        assert set(re.findall(r"\{([a-z_]+)\}", ch["address"])) == set(ch["parameters"])


def test_the_documents_per_device_schemas_are_the_fronts_models():
    """The JSON schemas of csi, sensor and ack are those the front validates with (less
    titles and descriptions); the uplink and the replies are openapi.json's."""
    def bare(node):
        if isinstance(node, dict):
            return {k: bare(v) for k, v in node.items() if k not in ("title", "description")}
        return [bare(v) for v in node] if isinstance(node, list) else node

    msgs = inline(DOC["components"]["messages"])
    for name, model in (("csi", zenoh_front.CsiMsg), ("sensor", zenoh_front.SensorMsg),
                        ("ack", zenoh_front.AckMsg)):
        assert bare(msgs[name]["payload"]) == bare(model.model_json_schema()), name
    assert msgs["uplinkJson"]["payload"] == inline(OPENAPI["components"]["schemas"]
                                                   ["StepRequest"], OPENAPI)
    assert msgs["stepReply"]["payload"] == inline(OPENAPI["components"]["schemas"]
                                                  ["StepReply"], OPENAPI)
    assert msgs["uplinkBinary"]["contentType"] == UPLINK_BINARY
    assert msgs["downlinkBinary"]["contentType"] == DOWNLINK_BINARY


# --------------------------------------------------------------------------- the codecs
_floats = st.floats(allow_nan=False, allow_infinity=False)
_gains = st.floats(min_value=5e-324, allow_nan=False, allow_infinity=False)


@st.composite
def bodies(draw):
    rows = draw(st.integers(2, 8))
    cols = draw(st.integers(1, 6))
    csi = draw(st.lists(st.lists(_gains, min_size=cols, max_size=cols), min_size=rows,
                        max_size=rows))
    sensors = draw(st.lists(st.integers(0, 65535), max_size=6, unique=True))
    meas = [{"sensor": m, "value": draw(_floats)} for m in sensors]
    acks = draw(st.lists(st.integers(0, 65535), max_size=6, unique=True))
    return {"slot": draw(st.integers(0, 2**63 - 1)), "csi": csi, "measurements": meas,
            "acks": acks}


@given(bodies())
def test_uplink_frames_read_back_exactly(body):
    """Binary and JSON give back the same body, every float to the bit, and the document's
    layout reads the binary frame the same way."""
    frame = encode_uplink(body["slot"], body["csi"], body["measurements"], body["acks"])
    assert decode_uplink(frame) == body
    assert uplink_by_doc(frame) == body
    text = uplink_json(body["slot"], body["csi"], body["measurements"], body["acks"])
    assert json.loads(text) == body
    validate(inline(DOC["components"]["messages"]["uplinkJson"]["payload"]), json.loads(text))


@st.composite
def replies(draw):
    m = draw(st.integers(1, 8))
    n = draw(st.integers(1, 8))
    chans = st.one_of(st.none(), st.integers(0, 32767))
    sc = draw(st.lists(chans, min_size=m, max_size=m))
    ac = draw(st.lists(chans, min_size=n, max_size=n))
    u32 = st.integers(0, 2**32 - 1)
    return {
        "slot": draw(st.integers(0, 2**63 - 1)), "sensor_channels": sc,
        "actuator_channels": ac,
        "commands": [{"actuator": a, "u": draw(_floats)} for a, c in enumerate(ac)
                     if c is not None],
        "policy": draw(st.text(max_size=40).filter(lambda t: len(t.encode()) < 256)),
        "fallback": draw(st.booleans()), "diverged": draw(st.booleans()),
        "estimate": {"state_cost": draw(_floats), "estimation_cost": draw(_floats)},
        "timing_us": {k: draw(u32) for k in ("estimator", "policy", "matching", "total")},
        "deadline_met": draw(st.booleans()), "missed_slots": draw(st.integers(0, 2**63)),
    }


@given(replies())
def test_downlink_frames_read_back_exactly(reply):
    frame = encode_downlink(reply)
    assert decode_downlink(frame) == reply
    assert list(decode_downlink(frame)) == list(reply)  # the JSON reply's key order
    assert downlink_by_doc(frame) == reply


def test_the_layouts_known_answers():
    """Bytes written out by hand from the layout (IEEE 754: 1.0 = 0x3FF0…, −0.5 = 0xBFE0…)."""
    up = bytes.fromhex("0100000000000000" "0200" "0100" "0100" "0100"
                       "000000000000f03f" "0000000000000040" "000000000000e0bf" "0100" "0000")
    body = {"slot": 1, "csi": [[1.0], [2.0]], "measurements": [{"sensor": 1, "value": -0.5}],
            "acks": [0]}
    assert encode_uplink(1, [[1.0], [2.0]], body["measurements"], [0]) == up
    assert decode_uplink(up) == body
    down = bytes.fromhex("0300000000000000" "0000000000000000" "000000000000f03f"
                         "0000000000000040" "01000000" "02000000" "03000000" "04000000"
                         "0100" "0200" "0100" "04" "03" "000000000000e0bf" "ffff" "ffff"
                         "0000" "676361")
    reply = {"slot": 3, "sensor_channels": [None], "actuator_channels": [None, 0],
             "commands": [{"actuator": 1, "u": -0.5}], "policy": "gca", "fallback": False,
             "diverged": False, "estimate": {"state_cost": 1.0, "estimation_cost": 2.0},
             "timing_us": {"estimator": 1, "policy": 2, "matching": 3, "total": 4},
             "deadline_met": True, "missed_slots": 0}
    assert encode_downlink(reply) == down
    assert decode_downlink(down) == reply


def test_frames_off_their_layout_are_refused():
    good = encode_uplink(4, [[1e-7, 2e-7], [3e-7, 4e-7]], [{"sensor": 0, "value": 0.5}], [1])
    for bad in (b"", good[:15], good[:-1], good + b"\0",
                encode_uplink(4, [[1e-7, float("nan")], [3e-7, 4e-7]]),
                encode_uplink(4, [[1e-7, 2e-7], [3e-7, 4e-7]], [{"sensor": 0,
                                                                 "value": float("inf")}]),
                struct.pack("<QHHHH", 2**63, 1, 1, 0, 0) + struct.pack("<d", 1.0)):
        with pytest.raises(FrameError):
            decode_uplink(bad)
    with pytest.raises(FrameError):  # an index a u16 cannot hold
        encode_uplink(0, [[1.0]], [{"sensor": 70000, "value": 0.0}])
    reply = decode_downlink(bytes.fromhex(
        "0300000000000000" "0000000000000000" "000000000000f03f" "0000000000000040"
        "01000000" "02000000" "03000000" "04000000" "0100" "0200" "0100" "04" "03"
        "000000000000e0bf" "ffff" "ffff" "0000" "676361"))
    frame = encode_downlink(reply)
    for bad in (frame[:-1], frame + b"x", frame[:20],
                frame[:52] + struct.pack("<H", 2) + frame[54:]):  # 2 commands, 1 channel
        with pytest.raises(FrameError):
            decode_downlink(bad)
    with pytest.raises(FrameError):  # commands that are not one per scheduled actuator
        encode_downlink({**reply, "commands": []})


@given(st.binary(max_size=200))
def test_any_bytes_decode_or_raise_frame_error(buf):
    for decode in (decode_uplink, decode_downlink):
        try:
            decode(buf)
        except FrameError:
            pass


# --------------------------------------------------------------------------- the front, live
class Heard:
    """Everything the service publishes on ``wncs/**``: (key, encoding, payload)."""

    def __init__(self, session):
        self.q: queue.Queue = queue.Queue()
        self.sub = session.declare_subscriber(
            "wncs/**", lambda s: self.q.put((str(s.key_expr), str(s.encoding),
                                             s.payload.to_bytes())),
            allowed_origin=zenoh.Locality.REMOTE)
        self.all: list = []  # every message, in the order it came
        self._unclaimed: list = []
        time.sleep(0.3)  # the subscription reaches the service

    def next(self, key: str, timeout=5.0):
        """(encoding, payload) of the first message on ``key`` not taken yet."""
        end = time.monotonic() + timeout
        while True:
            for i, (k, enc, payload) in enumerate(self._unclaimed):
                if k == key:
                    del self._unclaimed[i]
                    return enc, payload
            got = self.q.get(timeout=max(0.01, end - time.monotonic()))
            self.all.append(got)
            self._unclaimed.append(got)

    def settle(self, wait=0.3):
        time.sleep(wait)
        while not self.q.empty():
            self.all.append(self.q.get())


def _metric(text, name):
    for line in text.splitlines():
        if line.startswith(name):
            return float(line.split()[-1])
    return 0.0


def _reply(enc: str, payload: bytes) -> dict:
    return decode_downlink(payload) if enc == DOWNLINK_BINARY else json.loads(payload)


def test_uplink_frames_step_like_http_in_both_encodings(front):
    """Plants fed JSON and binary uplinks answer on their downlinks, in the uplink's form,
    exactly what an HTTP twin answers, slot after slot; their states are the twin's. A
    repeat of the open slot, an older slot, frames that do not parse and one the plant
    refuses are dropped and counted, and change nothing."""
    client, session = front
    for p in ("fj", "fb", "twin"):
        client.put(f"/v1/plants/{p}", json={"policy": "aoi_greedy+lqr"})
    heard = Heard(session)
    binary_enc = zenoh.Encoding(UPLINK_BINARY)
    rng = np.random.default_rng(4)
    rep = None
    for s in range(6):
        csi = csi_rows(rng, D, L, -8, 0)
        meas, acks = outcome(rep, lambda kind, i: i != 2) if rep else ([], [])
        body = {"slot": s, "csi": csi, "measurements": meas, "acks": acks}
        session.put("wncs/fj/uplink", json.dumps(body), encoding=zenoh.Encoding.APPLICATION_JSON)
        session.put("wncs/fb/uplink", encode_uplink(s, csi, meas, acks), encoding=binary_enc)
        enc_j, got_j = heard.next("wncs/fj/downlink")
        enc_b, got_b = heard.next("wncs/fb/downlink")
        assert (enc_j, enc_b) == (JSON, DOWNLINK_BINARY)
        twin = client.post("/v1/plants/twin/step", json=body).json()
        strip = ("timing_us", "deadline_met")
        want = {k: v for k, v in twin.items() if k not in strip}
        for got in (json.loads(got_j), decode_downlink(got_b)):
            assert {k: v for k, v in got.items() if k not in strip} == want
        rep = json.loads(got_j)
    states = [client.get(f"/v1/plants/{p}/state").json() for p in ("fj", "fb", "twin")]
    for k in ("slot", "x_hat", "P", "u_prev", "scheduler"):
        assert states[0][k] == states[1][k] == states[2][k], k
    before = client.get("/metrics").text
    last = {"slot": 5, "csi": csi, "measurements": meas, "acks": acks}
    session.put("wncs/fb/uplink", encode_uplink(5, csi, meas, acks), encoding=binary_enc)
    session.put("wncs/fj/uplink", json.dumps({**last, "csi": csi_rows(rng, D, L)}))  # 5 again
    session.put("wncs/fj/uplink", json.dumps({**last, "slot": 3}))  # older
    session.put("wncs/fj/uplink", b"{not json")
    session.put("wncs/fb/uplink", encode_uplink(6, csi)[:-3], encoding=binary_enc)
    session.put("wncs/fb/uplink", json.dumps({**last, "slot": 6}), encoding=binary_enc)
    unscheduled = [m for m, c in enumerate(rep["sensor_channels"]) if c is None][0]
    session.put("wncs/fj/uplink", json.dumps({"slot": 6, "csi": csi, "acks": [],
                                              "measurements": [{"sensor": unscheduled,
                                                                "value": 1.0}]}))
    session.put("wncs/ghost/uplink", json.dumps({**last, "slot": 6}))
    heard.settle()
    text = client.get("/metrics").text

    def grew(plant, reason):
        name = f'wncs_zenoh_dropped_total{{plant="{plant}",reason="{reason}"}}'
        return _metric(text, name) - _metric(before, name)

    assert grew("fb", "duplicate") == 1 and grew("fj", "duplicate") == 1
    assert grew("fj", "late") == 1
    assert grew("fj", "malformed") == 2 and grew("fb", "malformed") == 2
    assert grew("?", "unknown_plant") == 1
    assert [k for k, _, _ in heard.all if k.endswith("/downlink")] == \
        ["wncs/fj/downlink", "wncs/fb/downlink"] * 6  # none of the refused got an answer
    for p in ("fj", "fb"):
        st_ = client.get(f"/v1/plants/{p}/state").json()
        assert st_["slot"] == 5 and st_["x_hat"] == states[2]["x_hat"]


def test_what_the_front_publishes_and_answers_is_documented(front):
    """Per-device slots, uplink frames in both encodings and queries in both: every key
    the service publishes on is a send channel of the document and each send channel is
    used; every payload fits its channel's message of that content type (JSON by its
    schema, binary by its layout, then the schema of the reply it carries); the queries'
    replies and errors fit the step channel's."""
    client, session = front
    client.put("/v1/plants/pd", json={"policy": "aoi_greedy+lqr"})
    client.put("/v1/plants/ag", json={"policy": "aoi_greedy+lqr"})
    heard = Heard(session)
    channels = inline(DOC["channels"])
    rng = np.random.default_rng(6)
    sent = []  # what this test puts, held against the document too
    rep_pd = rep_ag = None
    for s in range(4):
        now = []
        meas, acks = outcome(rep_pd) if rep_pd else ([], [])
        now += [(f"wncs/pd/sensor/{m['sensor']}", JSON,
                 json.dumps({"slot": s - 1, "value": m["value"]}).encode()) for m in meas]
        now += [(f"wncs/pd/ack/{n}", JSON, json.dumps({"slot": s - 1}).encode()) for n in acks]
        now.append(("wncs/pd/csi", JSON,
                    json.dumps({"slot": s, "csi": csi_rows(rng, D, L)}).encode()))
        meas, acks = outcome(rep_ag) if rep_ag else ([], [])
        csi = csi_rows(rng, D, L)
        now.append(("wncs/ag/uplink", UPLINK_BINARY, encode_uplink(s, csi, meas, acks))
                   if s % 2 else ("wncs/ag/uplink", JSON, uplink_json(s, csi, meas, acks)))
        for key, enc, payload in now:
            session.put(key, payload, encoding=zenoh.Encoding(enc))
        sent += now
        rep_pd = json.loads(heard.next("wncs/pd/schedule")[1])
        rep_ag = _reply(*heard.next("wncs/ag/downlink"))
    heard.settle()
    published = heard.all
    # what was sent: on receive channels, each payload fitting its message
    for key, enc, payload in sent:
        name, ch = channel_of(key)
        assert name in ("csi", "sensor", "ack", "uplink"), key
        msg = message_for(ch, enc)
        if enc == UPLINK_BINARY:
            validate(inline(DOC["components"]["messages"]["uplinkJson"]["payload"]),
                     uplink_by_doc(payload))
        else:
            validate(msg["payload"], json.loads(payload))
    # what was published: on send channels, all of them used, each payload fitting
    used = set()
    for key, enc, payload in published:
        name, ch = channel_of(key)
        assert name in ("schedule", "actuatorCommand", "downlink"), key
        used.add(name)
        msg = message_for(ch, enc)
        if enc == DOWNLINK_BINARY:
            reply = downlink_by_doc(payload)
            assert reply == decode_downlink(payload)
            validate(channels["downlink"]["messages"]["downlinkJson"]["payload"], reply)
        else:
            assert enc == JSON
            validate(msg["payload"], json.loads(payload))
    assert used == {"schedule", "actuatorCommand", "downlink"}
    encs = {enc for key, enc, _ in published if key.endswith("/downlink")}
    assert encs == {JSON, DOWNLINK_BINARY}
    # the queryable: replies in the query's form, errors as documented
    step = channels["step"]["messages"]
    body = {"slot": 9, "csi": csi_rows(rng, D, L), "measurements": [], "acks": []}
    r = list(session.get("wncs/pd/step", payload=uplink_json(**body), timeout=5.0))[0]
    assert str(r.ok.encoding) == JSON
    validate(step["reply"]["payload"], json.loads(r.ok.payload.to_bytes()))
    body["slot"] = 10
    r = list(session.get("wncs/pd/step", payload=encode_uplink(**body),
                         encoding=zenoh.Encoding(UPLINK_BINARY), timeout=5.0))[0]
    assert str(r.ok.encoding) == step["replyBinary"]["contentType"]
    validate(step["reply"]["payload"], downlink_by_doc(r.ok.payload.to_bytes()))
    for plant, payload, enc, status in (
            ("ghost", uplink_json(**body), JSON, 404),
            ("pd", uplink_json(**{**body, "slot": 3}), JSON, 409),
            ("pd", b'{"slot": 11, "csi": [[1e-7]]}', JSON, 422),
            ("pd", encode_uplink(**body)[:-1], UPLINK_BINARY, 422)):
        r = list(session.get(f"wncs/{plant}/step", payload=payload,
                             encoding=zenoh.Encoding(enc), timeout=5.0))[0]
        err = json.loads(r.err.payload.to_bytes())
        assert str(r.err.encoding) == JSON and err["status"] == status
        validate(step["error"]["payload"], err)


def test_the_acl_lets_a_plants_gateway_use_frames_and_no_one_else(tmp_path):
    """deploy/zenoh-acl.json5 on a service with user/password: line2's gateway puts uplink
    frames and receives the downlinks (binary and JSON); the gateway of another plant
    cannot step line2 with a frame, and a user in no policy hears none of its downlinks."""
    from test_zenoh_security import POLICY, _bench

    bench = _bench("tcp", tmp_path)
    sessions = []
    try:
        bench.http.create("line2", {"scenario": "L5-N5-M5", "policy": POLICY, "seed": 0})
        gw, other, guest = (bench.open(who) for who in ("gateway-line2", "gateway-default",
                                                        "guest"))
        sessions += [gw, other, guest]
        down: queue.Queue = queue.Queue()
        overheard: list = []
        subs = [gw.declare_subscriber("wncs/line2/downlink", lambda s: down.put(
                    (str(s.encoding), s.payload.to_bytes()))),
                guest.declare_subscriber("wncs/line2/downlink",
                                         lambda s: overheard.append(str(s.key_expr)))]
        time.sleep(0.3)
        rng = np.random.default_rng(8)
        binary = zenoh.Encoding(UPLINK_BINARY)
        other.put("wncs/line2/uplink", encode_uplink(0, csi_rows(rng, D, L)), encoding=binary)
        time.sleep(0.3)
        assert bench.http.state("line2")["slot"] is None and down.empty()
        gw.put("wncs/line2/uplink", encode_uplink(0, csi_rows(rng, D, L)), encoding=binary)
        enc, payload = down.get(timeout=5)
        rep = decode_downlink(payload)
        assert enc == DOWNLINK_BINARY and rep["slot"] == 0
        meas, acks = outcome(rep)
        gw.put("wncs/line2/uplink", uplink_json(1, csi_rows(rng, D, L), meas, acks))
        enc, payload = down.get(timeout=5)
        assert enc == JSON and json.loads(payload)["slot"] == 1
        assert bench.http.state("line2")["slot"] == 1
        time.sleep(0.3)
        assert overheard == []
        del subs
    finally:
        for s in sessions:
            s.close()
        bench.svc.stop()
