"""The HTTP contract fuzzed (SPEC §5 "Failure model", STYLE.md item 15).

schemathesis generates requests from openapi/openapi.json, sends them to the app in
process (ASGI; the app's lifespan runs once) and runs every check it has on each reply:
no server error; only documented status codes; bodies, content types and headers as
documented; schema-valid requests accepted and schema-invalid ones refused; ``Allow`` on
405 and OPTIONS; the bearer token enforced where the contract asks for it. All phases:
the examples, the coverage of each bound, random fuzzing, and stateful sequences along
the links it infers (PUT a plant, then GET, step, reset, DELETE it).

Two limits of a schema, each handled where it arises rather than by turning a check off:

- Which scenario files exist is the deployment's, not the contract's (a name pattern):
  the fuzz draws scenario names from the test service's directory (:func:`_deployment`).
- Some requests are refused for what only the plant knows: the CSI's M+N rows of L gains,
  which devices were scheduled in the slot before, an inline scenario's consistency,
  x0 / P0 of the scenario's K, a loss-aware design that does not converge for this
  plant. :func:`plant_dependent` names each such refusal by the field at fault; only
  those are not held against positive_data_acceptance, and every other check still runs
  on them. The step path's accepted requests are fuzzed apart, against a plant whose
  shape the test knows (:func:`test_steps_of_a_known_plant_follow_the_contract`).

`make test` runs about a minute of it with a fixed seed; the slow marker runs more.
"""

from __future__ import annotations

import copy
import json

import hypothesis
import numpy as np
import pytest
import schemathesis
from hypothesis import HealthCheck
from hypothesis import strategies as st
from schemathesis.specs.openapi.checks import positive_data_acceptance
from service_helpers import ROOT, make_app

from service.schemas import POLICIES
from wncs.policies import policy_names
from wncs.scenario import load

OPENAPI = ROOT / "openapi" / "openapi.json"
TOKEN = "contract-fuzz-token"
AUTH = {"Authorization": f"Bearer {TOKEN}"}
SCENARIOS = sorted(p.stem for p in (ROOT / "scenarios").glob("*.json"))
SC = load(ROOT / "scenarios" / "L5-N5-M5.json")
CI = hypothesis.settings(deadline=None, derandomize=True, database=None, print_blob=True,
                         suppress_health_check=[HealthCheck.too_slow,
                                                HealthCheck.data_too_large,
                                                HealthCheck.filter_too_much])


def _deployment(raw: dict) -> dict:
    """The contract narrowed to what the test service has: its scenario files, by name
    (a name that the pattern allows and no file has is refused, 422, as documented)."""
    raw = copy.deepcopy(raw)
    ref = raw["components"]["schemas"]["PlantConfig"]["properties"]["scenario"]["anyOf"]
    assert ref[0]["type"] == "string" and "pattern" in ref[0], ref
    ref[0] = {"type": "string", "enum": SCENARIOS + [f"{s}.json" for s in SCENARIOS]}
    return raw


def plant_dependent(case, response) -> str | None:
    """Why a schema-valid request was refused for what only the plant knows, or None.

    Only the controller's refusals (``value_error``, after the schema's own checks passed)
    at the fields whose bounds are the plant's: a 422 for a type or a range the schema
    states is never excused, nor is a gain <= 0 (the schema says > 0).
    """
    if response.status_code != 422:
        return None
    try:
        first = response.json()["detail"][0]
        loc, msg, kind = first["loc"], first["msg"], first["type"]
    except (ValueError, KeyError, TypeError, IndexError):
        return None
    if kind != "value_error":
        return None
    if case.path.endswith("/step"):
        if loc[:2] == ["body", "csi"] and len(loc) <= 3:
            return "the CSI has M+N rows of L gains, the plant's sizes"
        if loc[:2] in (["body", "measurements"], ["body", "acks"]):
            return "packets come from devices in range and scheduled in the slot before"
        return None
    if case.method == "PUT":
        inline = isinstance(case.body, dict) and isinstance(case.body.get("scenario"), dict)
        if inline and loc[:2] == ["body", "scenario"]:
            return "an inline scenario is a consistent plant (shapes, PSD, stochastic rows)"
        if loc in (["body", "x0"], ["body", "P0"]):
            return "x0 / P0 have the scenario's K (P0 symmetric PSD)"
        if loc == ["body", "policy"] and ("loss rates" in msg or "not converged" in msg):
            return "a loss-aware design exists for this plant's loss rates"
    return None


def positive_data_acceptance_but_plant(ctx, response, case):
    """schemathesis' positive_data_acceptance, except the refusals of :func:`plant_dependent`."""
    __tracebackhide__ = True
    try:
        return positive_data_acceptance(ctx, response, case)
    except AssertionError:  # schemathesis' failures are AssertionErrors
        if plant_dependent(case, response) is None:
            raise
    return None


def _schema(max_examples: int):
    config = schemathesis.Config.from_dict({
        "cache": {"enabled": False},  # nothing written into the working tree
        "generation": {"max-examples": max_examples, "deterministic": True,
                       "database": "none", "mode": "all"},
        # every check; this one through positive_data_acceptance_but_plant
        "checks": {"positive_data_acceptance": {"enabled": False}},
        "headers": AUTH,
    })
    schema = schemathesis.openapi.from_dict(_deployment(json.loads(OPENAPI.read_text())),
                                            config=config)
    schema.app = APP
    return schema


# the default plant: gca with the shipped model; both tokens set, so that the contract's
# bearer scheme is enforced on every route that names it (reads take the token too)
APP = make_app(security={"token": TOKEN, "read_token": "contract-fuzz-read-token"})
FUZZ, FUZZ_SLOW = 40, 300  # examples per operation in the fuzzing phase
SCHEMA = _schema(FUZZ)
SCHEMA_SLOW = _schema(FUZZ_SLOW)


@pytest.fixture(scope="module", autouse=True)
def _app_lifespan():
    # schemathesis starts APP's lifespan at its first request and keeps it; end it with
    # the module (the lifespan froze the collector's generations until its shutdown)
    yield
    from schemathesis.python.asgi import shutdown_lifespans

    shutdown_lifespans()


def _checked(case):
    case.call_and_validate(additional_checks=[positive_data_acceptance_but_plant])


@SCHEMA.parametrize()
@hypothesis.settings(CI, max_examples=FUZZ)
def test_contract(case):
    _checked(case)


@pytest.mark.slow
@SCHEMA_SLOW.parametrize()
@hypothesis.settings(CI, max_examples=FUZZ_SLOW)
def test_contract_long(case):
    _checked(case)


def _stateful(schema):
    class Stateful(schema.as_state_machine()):
        def validate_response(self, response, case, additional_checks=None, **kwargs):
            super().validate_response(response, case, additional_checks=[
                positive_data_acceptance_but_plant, *(additional_checks or [])], **kwargs)

    return Stateful


def test_contract_stateful():
    _stateful(SCHEMA).run(settings=hypothesis.settings(CI, max_examples=30,
                                                       stateful_step_count=8))


@pytest.mark.slow
def test_contract_stateful_long():
    _stateful(SCHEMA_SLOW).run(settings=hypothesis.settings(CI, max_examples=200,
                                                            stateful_step_count=12))


# --------------------------------------------------------------------------- accepted steps


def _step_body(draw, slot: int, last: dict | None) -> dict:
    """A request valid for the L5-N5-M5 plant: the CSI of its shape, packets only of the
    devices the last reply scheduled; integers sometimes spelled as floats."""
    gains = st.floats(1e-12, 1.0, allow_nan=False, allow_infinity=False)
    csi = draw(st.lists(st.lists(gains, min_size=SC.L, max_size=SC.L),
                        min_size=SC.D, max_size=SC.D))
    body: dict = {"slot": draw(st.sampled_from([slot, float(slot)])), "csi": csi}
    if last is not None:
        sent_s = [m for m, ch in enumerate(last["sensor_channels"]) if ch is not None]
        sent_a = [n for n, ch in enumerate(last["actuator_channels"]) if ch is not None]
        got_s = draw(st.lists(st.sampled_from(sent_s), unique=True)) if sent_s else []
        values = st.floats(-1e6, 1e6, allow_nan=False, allow_infinity=False)
        body["measurements"] = [{"sensor": m, "value": draw(values)} for m in got_s]
        body["acks"] = draw(st.lists(st.sampled_from(sent_a), unique=True)) if sent_a else []
    return body


def _case(schema, plant: str, body):
    op = schema["/v1/plants/{plant_id}/step"]["POST"]
    return op.Case(path_parameters={"plant_id": plant}, body=body, headers=AUTH,
                   media_type="application/json")


@st.composite
def _runs(draw):
    # persistent+modified_lqr has no design for the shipped plants' loss rates (422)
    policy = draw(st.sampled_from([p for p in POLICIES if p != "persistent+modified_lqr"]))
    # a gap's lost slots are propagated one by one by the estimator: kept short here
    moves = draw(st.lists(st.sampled_from(["next", "next", "next", "gap", "again", "older"]),
                          min_size=3, max_size=12))
    return policy, draw(st.integers(0, 2**40)), moves, draw(st.data())


@hypothesis.given(_runs())
@hypothesis.settings(CI, max_examples=25)
def test_steps_of_a_known_plant_follow_the_contract(run):
    """Valid steps of a plant whose shape the test knows: every reply is the contract's
    (status documented, body of the StepReply schema, headers); the next slot and a gap
    are served, the same body again gets the same reply, an older slot 409."""
    policy, seed, moves, data = run
    put = SCHEMA["/v1/plants/{plant_id}"]["PUT"].Case(
        path_parameters={"plant_id": "known"}, headers=AUTH, media_type="application/json",
        body={"scenario": SC.name, "policy": policy, "seed": seed})
    assert put.call_and_validate().status_code == 200
    slot, last, last_body = seed, None, None
    for move in moves:
        if last is not None and move == "again":
            r = _case(SCHEMA, "known", last_body).call_and_validate()
            assert r.status_code == 200 and r.json() == last
        elif last is not None and move == "older" and slot > 0:
            body = {"slot": slot - 1, "csi": [[1e-3] * SC.L] * SC.D}
            assert _case(SCHEMA, "known", body).call_and_validate().status_code == 409
        else:
            gap = last is not None and move == "gap"
            if last is not None:
                slot += data.draw(st.integers(2, 50)) if gap else 1
            # after a gap (or at the first step) nothing was scheduled in slot s−1
            body = _step_body(data.draw, slot, None if gap else last)
            r = _case(SCHEMA, "known", body).call_and_validate()
            assert r.status_code == 200, r.text
            last, last_body = r.json(), body
            assert last["slot"] == slot and isinstance(last["policy"], str)


# --------------------------------------------------------------------------- the enumerations


def test_policies_are_the_deployable_ones():
    raw = json.loads(OPENAPI.read_text())
    enum = raw["components"]["schemas"]["PlantConfig"]["properties"]["policy"]["enum"]
    assert set(enum) == {"gca"} | set(policy_names()) - {"oracle"}


def test_inline_scenario_schema_lists_the_file_format():
    from wncs import scenario

    comp = json.loads(OPENAPI.read_text())["components"]["schemas"]["InlineScenario"]
    assert set(comp["properties"]) == set(scenario._REQUIRED) | set(scenario._OPTIONAL)
    assert set(comp["required"]) == set(scenario._REQUIRED)


# --------------------------------------------------------------------------- known answers


@pytest.fixture(scope="module")
def client():
    from fastapi.testclient import TestClient

    with TestClient(make_app(policy="round_robin+lqr")) as c:
        yield c


def _csi():
    return [[1e-3] * SC.L for _ in range(SC.D)]


def test_integers_as_json_reads_them(client):
    """17.0 is the integer 17 (JSON Schema's reading); "17", true and 17.5 are not."""
    assert client.put("/v1/plants/w", json={"policy": "round_robin+lqr", "seed": 3.0}
                      ).status_code == 200
    r = client.post("/v1/plants/w/step", content=b'{"slot": 17.0, "csi": %s}'
                    % json.dumps(_csi()).encode())
    assert r.status_code == 200 and r.json()["slot"] == 17 and b'"slot":17,' in r.content
    for bad in (b'"18"', b"true", b"18.5", b"-1", b"9223372036854775808", b"1e300"):
        r = client.post("/v1/plants/w/step", content=b'{"slot": %s, "csi": %s}'
                        % (bad, json.dumps(_csi()).encode()))
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "slot"], bad
    assert client.get("/v1/plants/w/state").json()["slot"] == 17


@pytest.mark.parametrize("body,loc", [
    ({"seed": -1877}, ["body", "seed"]),  # reached numpy and answered 500 before
    ({"seed": "1"}, ["body", "seed"]),
    ({"policy": "td3_prio+lqr"}, ["body", "policy"]),
    ({"policy": "gca", "model": "dir/x.onnx"}, ["body", "model"]),
    ({"slot_ms": "5"}, ["body", "slot_ms"]),
    ({"scenario": 5}, ["body", "scenario"]),
])
def test_put_refusals_come_from_the_schema(client, body, loc):
    r = client.put("/v1/plants/p", json=body)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == loc, r.text


def test_inline_scenario_whole_numbers_and_no_lqr_design(client):
    inline = json.loads((ROOT / "scenarios" / "L5-N5-M5.json").read_text())
    for k in ("K", "M", "N", "L", "blocklength", "version"):
        inline[k] = float(inline[k])
    r = client.put("/v1/plants/i", json={"scenario": inline, "policy": "round_robin+lqr"})
    assert r.status_code == 200 and r.json()["scenario_hash"] == SC.content_hash(), r.text
    # accepted by wncs.scenario, but (A, B) is not stabilisable: no LQR exists (was a 500)
    inline["A"] = (2.0 * np.eye(SC.K)).tolist()
    inline["B"] = np.zeros((SC.K, SC.N)).tolist()
    inline.pop("recipe", None)
    r = client.put("/v1/plants/i2", json={"scenario": inline, "policy": "round_robin+lqr"})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "scenario"]
    assert client.get("/v1/plants/i2").status_code == 404


def test_body_that_is_not_utf8_is_bad_input(client):
    for url in ("/v1/plants/u", "/step"):
        method = client.put if url != "/step" else client.post
        r = method(url, content=b'S\xff\xfe"', headers={"content-type": "application/json"})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"][0] == "body", r.text


@pytest.mark.parametrize("path,methods", [
    ("/v1/plants/default", "DELETE, GET, OPTIONS, PUT"),
    ("/v1/plants/default/step", "OPTIONS, POST"),
    ("/step", "OPTIONS, POST"),
    ("/healthz", "GET, OPTIONS"),
])
def test_allow_lists_every_method_of_the_path(client, path, methods):
    r = client.options(path)
    assert r.status_code == 204 and r.headers["allow"] == methods
    r = client.request("PATCH", path)
    assert r.status_code == 405 and r.headers["allow"] == methods
    assert r.json() == {"detail": "Method Not Allowed"}


def test_reply_model_takes_diverged_and_any_policy_name():
    from service.schemas import StepReply

    rep = copy.deepcopy(StepReply.model_config["json_schema_extra"]["examples"][0])
    rep.pop("diverged")
    assert StepReply.model_validate(rep).diverged is False  # before the controller emits it
    rep.update(policy="sa_aoi+sa_lqr", fallback=True, diverged=True)
    assert StepReply.model_validate(rep).policy == "sa_aoi+sa_lqr"
    comp = json.loads(OPENAPI.read_text())["components"]["schemas"]["StepReply"]
    assert comp["properties"]["diverged"]["type"] == "boolean"
    assert "diverged" not in comp["required"] and comp["properties"]["policy"]["type"] == "string"
