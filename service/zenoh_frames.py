"""Aggregated zenoh frames (SPEC §5): one message a slot each way, in JSON or binary.

``wncs/{plant}/uplink`` carries the ``/step`` body (the CSI of slot t and the packets
of slot t−1, what a radio gateway forwards); ``wncs/{plant}/downlink`` the reply. Each
message names its form by its zenoh encoding:

- :data:`JSON` (``application/json``, or no encoding): the HTTP bodies, floats written
  with ``repr`` so that they read back exactly;
- :data:`UPLINK_BINARY` and :data:`DOWNLINK_BINARY`: the little-endian layouts below,
  floats as IEEE float64 (exact by construction).

Uplink, ``application/octet-stream;wncs/uplink/v1`` (16 + 8·D·L + 10·n_meas + 2·n_acks
bytes; D = M+N rows, sensors first)::

    offset  type              field
    0       u64               slot (0 … 2**63 − 1)
    8       u16               D, the CSI rows
    10      u16               L, the CSI columns (channels)
    12      u16               n_meas, the sensor packets of slot t−1
    14      u16               n_acks, the ACKs of slot t−1's commands
    16      f64[D·L]          csi, row-major (finite, > 0)
    …       f64[n_meas]       the measurements' values (finite)
    …       u16[n_meas]       the measurements' sensors, in the order of the values
    …       u16[n_acks]       the acknowledged actuators

Downlink, ``application/octet-stream;wncs/downlink/v1`` (56 + 8·C + 2·(M+N) + P bytes)::

    offset  type              field
    0       u64               slot
    8       u64               missed_slots
    16      f64               estimate.state_cost
    24      f64               estimate.estimation_cost
    32      u32[4]            timing_us: estimator, policy, matching, total
    48      u16               M
    50      u16               N
    52      u16               C, the commands: one per actuator with a channel
    54      u8                flags: bit 0 fallback, bit 1 diverged, bit 2 deadline_met
    55      u8                P, the length of the policy's name
    56      f64[C]            u of each actuator with a channel, in actuator order
    …       i16[M+N]          sensor_channels then actuator_channels, −1 for null
    …       u8[P]             policy, UTF-8

A frame whose length is not the one its header gives, or whose floats are not finite
where the JSON body refuses them, is refused with :class:`FrameError`. Only the
structure is checked here; what needs the plant (shapes, scheduled devices, duplicates)
is the controller's, as for HTTP. No zenoh, pydantic or controller import: the
simulator and the load generator encode and decode with the same functions.
"""

from __future__ import annotations

import json
import struct

import numpy as np

JSON = "application/json"
UPLINK_BINARY = "application/octet-stream;wncs/uplink/v1"
DOWNLINK_BINARY = "application/octet-stream;wncs/downlink/v1"
SLOT_MAX = 2**63 - 1

_UP = struct.Struct("<QHHHH")
_DOWN = struct.Struct("<QQddIIIIHHHBB")
_FALLBACK, _DIVERGED, _MET = 1, 2, 4


class FrameError(ValueError):
    """A binary frame that does not follow its layout; the message says where."""


def is_binary(encoding: str | None, binary: str) -> bool:
    """Whether a message of zenoh encoding ``encoding`` is in the binary layout ``binary``
    (anything else, no encoding included, is read as JSON)."""
    return encoding == binary


# --------------------------------------------------------------------------- uplink


def encode_uplink(slot: int, csi, measurements=(), acks=()) -> bytes:
    """The binary uplink of a ``/step`` body's fields (``csi`` (D, L) nested lists or an
    array; ``measurements`` of ``{"sensor", "value"}``)."""
    G = np.ascontiguousarray(csi, dtype="<f8")
    if G.ndim != 2:
        raise FrameError(f"csi must be (D, L), not of shape {G.shape}")
    D, L = G.shape
    nm, na = len(measurements), len(acks)
    try:
        return b"".join((
            _UP.pack(slot, D, L, nm, na), G.tobytes(),
            struct.pack(f"<{nm}d{nm}H{na}H", *[m["value"] for m in measurements],
                        *[m["sensor"] for m in measurements], *acks),
        ))
    except struct.error as e:  # an index or size outside its field
        raise FrameError(f"uplink field out of range: {e}") from None


def uplink_parts(buf: bytes):
    """``(slot, csi, sensors, values, acks)`` of a binary uplink: csi as nested lists
    (D, L), the rest as lists. Raises :class:`FrameError`."""
    n = len(buf)
    if n < _UP.size:
        raise FrameError(f"uplink frame of {n} bytes: the header alone is {_UP.size}")
    slot, D, L, nm, na = _UP.unpack_from(buf)
    cells = D * L
    want = _UP.size + 8 * (cells + nm) + 2 * (nm + na)
    if n != want:
        raise FrameError(f"uplink frame of {n} bytes; its header (D={D}, L={L}, "
                         f"{nm} measurements, {na} acks) says {want}")
    if slot > SLOT_MAX:
        raise FrameError(f"slot {slot} is beyond 2**63 - 1")
    floats = np.frombuffer(buf, "<f8", cells + nm, _UP.size)
    if not np.isfinite(floats).all():
        at = int(np.flatnonzero(~np.isfinite(floats))[0])
        raise FrameError(f"csi gain {at // L, at % L} is not finite" if at < cells
                         else f"measurement {at - cells} is not finite")
    idx = struct.unpack_from(f"<{nm + na}H", buf, _UP.size + 8 * (cells + nm))
    return (slot, floats[:cells].reshape(D, L).tolist(), list(idx[:nm]),
            floats[cells:].tolist(), list(idx[nm:]))


def decode_uplink(buf: bytes) -> dict:
    """The ``/step`` body of a binary uplink (what ``json.loads`` gives of its JSON form)."""
    slot, csi, sensors, values, acks = uplink_parts(buf)
    return {"slot": slot, "csi": csi,
            "measurements": [{"sensor": m, "value": v}
                             for m, v in zip(sensors, values, strict=True)],
            "acks": acks}


def uplink_json(slot: int, csi, measurements=(), acks=()) -> bytes:
    """The JSON uplink (the ``/step`` body), floats as ``repr`` writes them."""
    return json.dumps({"slot": slot, "csi": np.asarray(csi, dtype=float).tolist(),
                       "measurements": list(measurements), "acks": list(acks)}).encode()


# --------------------------------------------------------------------------- downlink


def encode_downlink(reply: dict) -> bytes:
    """The binary downlink of a step reply (the dict of its JSON)."""
    sc, ac = reply["sensor_channels"], reply["actuator_channels"]
    scheduled = [n for n, c in enumerate(ac) if c is not None]
    cmds = reply["commands"]
    if [c["actuator"] for c in cmds] != scheduled:
        raise FrameError("the commands must be one per actuator with a channel, in order")
    est, tm = reply["estimate"], reply["timing_us"]
    name = reply["policy"].encode()
    flags = ((_FALLBACK if reply["fallback"] else 0) | (_DIVERGED if reply.get("diverged")
                                                         else 0)
             | (_MET if reply["deadline_met"] else 0))
    chans = [-1 if c is None else c for c in sc] + [-1 if c is None else c for c in ac]
    try:
        return b"".join((
            _DOWN.pack(reply["slot"], reply["missed_slots"], est["state_cost"],
                       est["estimation_cost"], tm["estimator"], tm["policy"], tm["matching"],
                       tm["total"], len(sc), len(ac), len(cmds), flags, len(name)),
            struct.pack(f"<{len(cmds)}d{len(chans)}h", *[c["u"] for c in cmds], *chans),
            name,
        ))
    except struct.error as e:
        raise FrameError(f"downlink field out of range: {e}") from None


def decode_downlink(buf: bytes) -> dict:
    """The step reply of a binary downlink, as ``json.loads`` gives its JSON form."""
    n = len(buf)
    if n < _DOWN.size:
        raise FrameError(f"downlink frame of {n} bytes: the header alone is {_DOWN.size}")
    (slot, missed, state_cost, est_cost, t_est, t_pol, t_match, t_total, M, N, C, flags,
     plen) = _DOWN.unpack_from(buf)
    want = _DOWN.size + 8 * C + 2 * (M + N) + plen
    if n != want:
        raise FrameError(f"downlink frame of {n} bytes; its header (M={M}, N={N}, "
                         f"{C} commands, a name of {plen}) says {want}")
    u = struct.unpack_from(f"<{C}d", buf, _DOWN.size)
    chans = struct.unpack_from(f"<{M + N}h", buf, _DOWN.size + 8 * C)
    scheduled = [a for a, c in enumerate(chans[M:]) if c >= 0]
    if len(scheduled) != C:
        raise FrameError(f"{C} commands for {len(scheduled)} actuators with a channel")
    try:
        policy = buf[n - plen:].decode() if plen else ""
    except UnicodeDecodeError:
        raise FrameError("the policy's name is not UTF-8") from None
    return {
        "slot": slot,
        "sensor_channels": [None if c < 0 else c for c in chans[:M]],
        "actuator_channels": [None if c < 0 else c for c in chans[M:]],
        "commands": [{"actuator": a, "u": v} for a, v in zip(scheduled, u, strict=True)],
        "policy": policy, "fallback": bool(flags & _FALLBACK),
        "diverged": bool(flags & _DIVERGED),
        "estimate": {"state_cost": state_cost, "estimation_cost": est_cost},
        "timing_us": {"estimator": t_est, "policy": t_pol, "matching": t_match,
                      "total": t_total},
        "deadline_met": bool(flags & _MET), "missed_slots": missed,
    }
