"""The /step body's two parsers agree: msgspec (the fast path) accepts only what pydantic's
StepRequest accepts, with the same content, and parse_step refuses exactly as pydantic
does, with the same error items (the 422 of the HTTP and zenoh fronts)."""

from __future__ import annotations

import json
import math

import msgspec
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from pydantic import ValidationError

from service.schemas import (
    SLOT_MAX,
    MeasurementBody,
    StepBody,
    StepRequest,
    parse_step,
    step_of,
)

FAST = msgspec.json.Decoder(StepBody)


def _errors(e: ValidationError) -> list:
    return e.errors(include_url=False, include_context=False, include_input=False)


def _pydantic(raw):
    try:
        return StepRequest.model_validate_json(raw).model_dump(), None
    except ValidationError as e:
        return None, _errors(e)


def _ours(raw):
    try:
        return parse_step(raw).model_dump(), None
    except ValidationError as e:
        return None, _errors(e)


# numbers and near-misses as JSON spells them
_ints = st.one_of(st.integers(-3, 30), st.sampled_from([SLOT_MAX, SLOT_MAX + 1, -1, 2**64,
                                                        10**30, -(10**30)]))
_floats = st.one_of(st.floats(allow_nan=True, allow_infinity=True),
                    st.sampled_from([0.0, -0.0, 17.0, 17.5, 1e-320, 1e308, 9.3e18,
                                     float(2**63), 1e400]))
_junk = st.one_of(st.booleans(), st.none(), st.text(max_size=3), st.just([]), st.just({}))
_number = st.one_of(_ints, _floats)
_scalar = st.one_of(_number, _junk)
_key = st.sampled_from(["x", "Slot", "sensors", "values"])


_FAULTS = (None, "slot", "csi", "row", "gain", "measurements", "measurement", "sensor",
           "value", "measurement_key", "measurement_missing", "acks", "ack", "extra",
           "missing", "body")


@st.composite
def _body(draw):
    """A valid body with at most one fault in it (or none: the first choice)."""
    body = {"slot": draw(st.integers(0, 100)),
            "csi": draw(st.lists(st.lists(st.floats(1e-12, 1.0), max_size=4), max_size=4)),
            "measurements": [{"sensor": draw(st.integers(0, 6)), "value": draw(st.floats(-5, 5))}
                             for _ in range(draw(st.integers(0, 3)))],
            "acks": draw(st.lists(st.integers(0, 6), max_size=3))}
    fault = draw(st.sampled_from(_FAULTS))
    bad = draw(st.one_of(_scalar, st.integers(-3, -1)))
    meas, csi = body["measurements"], body["csi"]
    if fault in ("slot", "csi", "measurements", "acks"):
        body[fault] = bad
    elif fault == "row" and csi:
        csi[draw(st.integers(0, len(csi) - 1))] = bad
    elif fault == "gain" and csi and csi[0]:
        csi[0][draw(st.integers(0, len(csi[0]) - 1))] = bad
    elif fault == "measurement" and meas:
        meas[draw(st.integers(0, len(meas) - 1))] = bad
    elif fault in ("sensor", "value") and meas:
        meas[-1][fault] = bad
    elif fault == "measurement_key" and meas:
        meas[0][draw(_key)] = bad
    elif fault == "measurement_missing" and meas:
        del meas[0][draw(st.sampled_from(["sensor", "value"]))]
    elif fault == "ack" and body["acks"]:
        body["acks"][0] = bad
    elif fault == "extra":
        body[draw(_key)] = bad
    elif fault == "missing":
        del body[draw(st.sampled_from(sorted(body)))]
    elif fault == "body":
        return bad
    return body


@st.composite
def _raw(draw):
    raw = json.dumps(draw(_body())).encode()  # NaN, Infinity as Python writes them
    how = draw(st.sampled_from(["as is", "compact", "cut", "byte"]))
    if how == "cut" and raw:  # cut, or a byte that is not UTF-8, or trailing junk
        raw = raw[: draw(st.integers(0, len(raw) - 1))]
    elif how == "byte":
        at = draw(st.integers(0, len(raw)))
        raw = raw[:at] + draw(st.sampled_from([b"\xff", b"\xc3", b"\x00", b" x", b"}"])) + raw[at:]
    elif how == "compact":
        raw = raw.replace(b", ", b",").replace(b": ", b":")
    return raw


@settings(max_examples=1500, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(_raw())
def test_same_acceptance_and_same_errors(raw):
    want, want_err = _pydantic(raw)
    got, got_err = _ours(raw)
    assert got_err == want_err
    assert got == want
    try:
        fast = FAST.decode(raw)
    except (msgspec.ValidationError, msgspec.DecodeError):
        return
    assert want is not None, "msgspec accepted a body pydantic refuses"
    assert fast.model_dump() == want


@settings(max_examples=400, deadline=None)
@given(_body())
def test_dict_path_agrees(body):
    try:
        want = StepRequest.model_validate(body).model_dump()
    except ValidationError as e:
        with pytest.raises(ValidationError) as got:
            step_of(body)
        assert _errors(got.value) == _errors(e)
        return
    assert step_of(body).model_dump() == want


@given(st.integers(0, SLOT_MAX), st.lists(st.lists(st.floats(1e-12, 1.0), min_size=1,
                                                   max_size=5), min_size=2, max_size=6),
       st.lists(st.tuples(st.integers(0, 9), st.floats(-1e6, 1e6)), max_size=4),
       st.lists(st.integers(0, 9), max_size=4))
def test_valid_bodies_take_the_fast_path(slot, csi, meas, acks):
    body = {"slot": slot, "csi": csi, "acks": acks,
            "measurements": [{"sensor": m, "value": v} for m, v in meas]}
    raw = json.dumps(body).encode()
    fast = FAST.decode(raw)  # no fallback for a body written as the clients write it
    assert fast.model_dump() == StepRequest.model_validate_json(raw).model_dump() == body
    # replays compare equal, whichever parser or a snapshot built the last request
    pyd = StepRequest.model_validate_json(raw)
    assert fast == pyd and pyd == fast and fast == parse_step(raw)
    assert StepRequest.model_validate(fast.model_dump()) == fast
    other = StepBody(slot, csi, [MeasurementBody(m, v) for m, v in meas], [*acks, 99])
    assert other != fast and other != pyd and pyd != other


_SLOT_MSG = f"Input should be an integer in 0..{SLOT_MAX}"


@pytest.mark.parametrize("raw, loc, msg", [
    (b'{"slot": 1, "csi": [], "extra": 0}', ("extra",), "Extra inputs are not permitted"),
    (b'{"slot": "17", "csi": []}', ("slot",), _SLOT_MSG),
    (b'{"slot": true, "csi": []}', ("slot",), _SLOT_MSG),
    (b'{"slot": %d, "csi": []}' % (SLOT_MAX + 1), ("slot",), _SLOT_MSG),
    (b'{"slot": 1, "csi": [[NaN]]}', ("csi", 0, 0), "Input should be a finite number"),
    (b'{"slot": 1, "csi": [[1e400]]}', ("csi", 0, 0), "Input should be a finite number"),
    (b'{"slot": 1, "csi": [], "acks": [-1]}', ("acks", 0), "Input should be an integer >= 0"),
])
def test_known_refusals(raw, loc, msg):
    with pytest.raises(ValidationError) as e:
        parse_step(raw)
    assert [(x["loc"], x["msg"]) for x in _errors(e.value)] == [(loc, msg)]


def test_integral_floats_are_integers():
    b = parse_step(b'{"slot": 17.0, "csi": [[1]], "measurements": [{"sensor": 2.0, '
                   b'"value": 3}], "acks": [1.0]}')
    assert b.model_dump() == {"slot": 17, "csi": [[1.0]], "acks": [1],
                              "measurements": [{"sensor": 2, "value": 3.0}]}
    assert type(b.slot) is int and type(b.acks[0]) is int and not math.isnan(b.csi[0][0])
