"""Request and reply bodies of the HTTP and zenoh fronts (SPEC §5).

Structure (types, ranges, unknown fields, NaN/inf) is checked here on the raw body;
the checks that need the plant (shapes, index ranges, devices that
were scheduled) live in :mod:`service.controller`. The JSON Schema of each body
says what the server accepts (schemathesis holds the two together,
``tests/test_contract.py``); a bound that the service enforces further in (gains
> 0, distinct ACKs) is written into the schema beside the type.

The slot path parses a ``/step`` body with :func:`parse_step`: msgspec into
:class:`StepBody`, and, where msgspec refuses, pydantic's :class:`StepRequest`, which
names every field at fault in the 422 and is the schema of the OpenAPI document. Both
accept the same bodies (``tests/test_step_parse.py``).
"""

from __future__ import annotations

import math
from typing import Annotated, Any, Literal

import msgspec
from pydantic import (
    AllowInfNan,
    BaseModel,
    ConfigDict,
    Field,
    PlainValidator,
    Strict,
    WithJsonSchema,
)
from pydantic_core import core_schema

from wncs.policies import policy_names

PLANT_ID = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$"
FILE_NAME = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}$"
"""A model or scenario file's name (letters, digits, -_., no path): what the controller
looks up in its model and scenario directories."""
SCENARIO_REF = (r"^(?:(?:[\s\S]*[/\\])?[A-Za-z0-9_][A-Za-z0-9_.-]{0,127}\.json"
                r"|[A-Za-z0-9_][A-Za-z0-9_.-]{0,127})$")
"""A scenario's name, or a path to its file whose directories are ignored
(``scenarios/L5-N5-M5.json`` is ``L5-N5-M5``), as the controller reads it."""
SLOT_MAX = 2**63 - 1  # slots are counted in 64-bit integers (numpy, the zenoh front)
POLICIES = ("gca", *(p for p in policy_names() if p != "oracle"))
"""What a plant can run: the trained actor and every policy that needs no training;
``oracle`` is the no-contention floor, not a policy."""

Finite = Annotated[float, Strict(), AllowInfNan(False)]
Gain = Annotated[Finite, WithJsonSchema({"type": "number", "exclusiveMinimum": 0})]


class Whole:
    """An integer as JSON reads one: ``17`` or ``17.0``, never ``"17"`` or ``true``.

    JSON Schema's ``integer`` is the number, whatever its spelling, so a client that
    writes floats is served; pydantic's strict int refuses ``17.0`` and its lax int
    takes strings. A JSON integer matches the int branch exactly (about 10-25 ns more
    than a StrictInt); the float branch serves the rest.
    """

    def __init__(self, ge: int | None = 0, le: int | None = None):
        self.ge, self.le = ge, le

    def __get_pydantic_core_schema__(self, source, handler):
        # a float bound at or inside le (float(2**63 - 1) rounds up to 2**63)
        fle = None if self.le is None else float(self.le)
        if fle is not None and fle > self.le:
            fle = math.nextafter(fle, -math.inf)
        if self.le is not None:
            what = f"an integer in {self.ge}..{self.le}"
        else:
            what = "an integer" if self.ge is None else f"an integer >= {self.ge}"
        return core_schema.union_schema(
            [core_schema.int_schema(strict=True, ge=self.ge, le=self.le),
             core_schema.no_info_after_validator_function(
                 int, core_schema.float_schema(strict=True, allow_inf_nan=False, ge=self.ge,
                                               le=fle, multiple_of=1.0))],
            custom_error_type="integer",
            custom_error_message=f"Input should be {what}",
        )

    def __get_pydantic_json_schema__(self, schema, handler):
        out: dict[str, Any] = {"type": "integer"}
        if self.ge is not None:
            out["minimum"] = self.ge
        if self.le is not None:
            out["maximum"] = self.le
        return out


Index = Annotated[int, Whole()]
Slot = Annotated[int, Whole(0, SLOT_MAX)]

_STEP_EXAMPLE = {
    "slot": 17,
    "csi": [[1e-7, 1e-9, 1e-3, 1e-10, 1e-8]] * 10,
    "measurements": [{"sensor": 2, "value": 0.41}],
    "acks": [0, 3],
}
_REPLY_EXAMPLE = {
    "slot": 17,
    "sensor_channels": [1, None, None, 4, None],
    "actuator_channels": [None, 0, 2, None, 3],
    "commands": [
        {"actuator": 1, "u": -2.7},
        {"actuator": 2, "u": 0.35},
        {"actuator": 4, "u": 1.2},
    ],
    "policy": "gca",
    "fallback": False,
    "diverged": False,
    "estimate": {"state_cost": 3.1, "estimation_cost": 5.2},
    "timing_us": {"estimator": 41, "policy": 25, "matching": 9, "total": 90},
    "deadline_met": True,
    "missed_slots": 0,
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Measurement(_Strict):
    sensor: Index = Field(description="Sensor index m, 0..M-1, scheduled in slot s−1.")
    value: Finite = Field(description="y_m of the previous slot.")


class StepRequest(_Strict):
    """What happened in slot s−1 and the CSI of slot s."""

    model_config = ConfigDict(json_schema_extra={"examples": [_STEP_EXAMPLE]})

    slot: Slot
    csi: Annotated[list[list[Gain]], WithJsonSchema({
        "type": "array", "minItems": 2,
        "items": {"type": "array", "minItems": 1,
                  "items": {"type": "number", "exclusiveMinimum": 0}},
    })] = Field(description="(M+N) rows × L linear gains, finite and > 0; sensors first.")
    measurements: list[Measurement] = Field(
        default_factory=list,
        description="Sensor packets of slot s−1 that arrived, one per sensor.",
    )
    acks: list[Index] = Field(
        default_factory=list, json_schema_extra={"uniqueItems": True},
        description="Actuators whose slot s−1 command arrived (distinct, scheduled in s−1).",
    )


    def __eq__(self, other):
        # a replay parsed on the fast path against a request restored or built here
        if isinstance(other, StepBody):
            return StepBody.of(self) == other
        return super().__eq__(other)


_DBL_MAX = 1.7976931348623157e308
_FastFinite = Annotated[float, msgspec.Meta(ge=-_DBL_MAX, le=_DBL_MAX)]  # refuses inf, NaN
_FastIndex = Annotated[int, msgspec.Meta(ge=0)]


class MeasurementBody(msgspec.Struct, forbid_unknown_fields=True):
    """A :class:`Measurement` on the fast path."""

    sensor: _FastIndex
    value: _FastFinite


class StepBody(msgspec.Struct, forbid_unknown_fields=True):
    """A :class:`StepRequest` on the fast path: the same fields, read the same way by the
    controller; equal to another (or to a StepRequest) with the same content."""

    slot: Annotated[int, msgspec.Meta(ge=0, le=SLOT_MAX)]
    csi: list[list[_FastFinite]]
    measurements: list[MeasurementBody] = []
    acks: list[_FastIndex] = []

    def __eq__(self, other):
        if isinstance(other, StepRequest):
            other = StepBody.of(other)
        if not isinstance(other, StepBody):
            return NotImplemented
        return (self.slot == other.slot and self.csi == other.csi
                and self.measurements == other.measurements and self.acks == other.acks)

    def model_dump(self) -> dict:
        """The body as StepRequest.model_dump writes it (a snapshot's ``last_request``)."""
        return msgspec.to_builtins(self)

    @classmethod
    def of(cls, req: StepRequest) -> StepBody:
        return cls(req.slot, req.csi,
                   [MeasurementBody(m.sensor, m.value) for m in req.measurements],
                   list(req.acks))


_STEP_JSON = msgspec.json.Decoder(StepBody)


def parse_step(raw: bytes) -> StepBody:
    """The /step body of ``raw`` (JSON bytes).

    msgspec parses what it accepts; anything it refuses goes to pydantic, which either
    raises the ValidationError of the 422 or accepts a spelling msgspec does not (an
    index written ``17.0``).

    Raises
    ------
    pydantic.ValidationError
        The body is not a /step body.
    """
    try:
        return _STEP_JSON.decode(raw)
    except (msgspec.ValidationError, msgspec.DecodeError):
        return StepBody.of(StepRequest.model_validate_json(raw))


def step_of(body: dict) -> StepBody:
    """The /step body of a dict (what ``json.loads`` gives of one), as :func:`parse_step`."""
    try:
        return msgspec.convert(body, StepBody)
    except msgspec.ValidationError:
        return StepBody.of(StepRequest.model_validate(body))


class Command(BaseModel):
    actuator: int
    u: float


class Estimate(BaseModel):
    state_cost: float = Field(description="x̂ᵀQx̂ of the slot's prior.")
    estimation_cost: float = Field(description="Tr(QP) of the slot's prior.")


class Timing(BaseModel):
    estimator: int
    policy: int
    matching: int
    total: int


class StepReply(BaseModel):
    """The assignment and the commands of slot s."""

    model_config = ConfigDict(json_schema_extra={"examples": [_REPLY_EXAMPLE]})

    slot: int
    sensor_channels: list[int | None]
    actuator_channels: list[int | None]
    commands: list[Command]
    policy: str = Field(description="The policy that decided this slot: the plant's, or the "
                        "fallback's name (e.g. 'sa_aoi+sa_lqr') when fallback is true.")
    fallback: bool
    diverged: bool = Field(False, description="True while the plant's estimator is "
                           "saturated (its uncertainty past what float64 carries).")
    estimate: Estimate
    timing_us: Timing
    deadline_met: bool
    missed_slots: int
    epoch: int = Field(0, ge=0, description="Scale-out: the plant's epoch, raised by every "
                       "takeover of the plant by a standby (actuators apply the commands of "
                       "the highest epoch they have seen). Absent from a service that is not "
                       "sharded, which is epoch 0.")


class InlineScenario(_Strict):
    """An inline scenario: the format of a shipped scenario file.

    Only described here (the OpenAPI component ``InlineScenario``): the service validates the
    object with :func:`wncs.scenario.from_dict`, which also checks what JSON Schema
    cannot say: the shapes that K, M, N, L fix, W, V, Q, R symmetric PSD (V, R
    definite), L ≤ M+N, strictly ascending gains, stochastic transition rows.
    """

    version: Literal[1]
    name: str = Field(min_length=1)
    seed: Annotated[int, Whole(None)] | None = None
    recipe: dict[str, Any] | None = Field(
        None, description="How the file was drawn; `eig_range` [lo, hi] bounds A's "
        "eigenvalues (real).")
    K: Annotated[int, Whole(1)]
    M: Annotated[int, Whole(1)]
    N: Annotated[int, Whole(1)]
    L: Annotated[int, Whole(1)]
    A: list[list[Finite]] = Field(description="K×K")
    B: list[list[Finite]] = Field(description="K×N")
    C: list[list[Finite]] = Field(description="M×K")
    W: list[list[Finite]] = Field(description="K×K, symmetric PSD")
    V: list[list[Finite]] = Field(description="M×M, symmetric positive definite")
    Q: list[list[Finite]] = Field(description="K×K, symmetric PSD")
    R: list[list[Finite]] = Field(description="N×N, symmetric positive definite")
    gains: list[Gain] = Field(min_length=2, description="H gain levels, strictly ascending.")
    transitions: list[list[list[list[Annotated[Finite, Field(ge=0, le=1)]]]]] = Field(
        description="(M+N)×L×H×H Markov transition matrices (rows sum to 1).")
    p_max_dbm: Finite
    noise_dbm: Finite
    rate: Annotated[Finite, Field(gt=0)]
    blocklength: Annotated[int, Whole(1)]
    x_max: Annotated[Finite, Field(gt=0)]
    beta: Annotated[Finite, Field(gt=0, le=1)]
    slot_ms: Annotated[Finite, Field(gt=0)]


_SCENARIO_INTS = ("version", "K", "M", "N", "L", "blocklength", "seed")
ScenarioName = Annotated[str, Field(pattern=SCENARIO_REF)]


def _scenario_ref(v):
    """A name or an object, passed on as it came: the controller looks the name up and
    checks the object (wncs.scenario.from_dict), naming the field at fault."""
    if isinstance(v, str):
        return v
    if not isinstance(v, dict):
        raise ValueError("scenario must be a scenario's name or a scenario object")
    if any(isinstance(v.get(k), float) for k in _SCENARIO_INTS):
        # JSON's 5.0 is the integer 5 (as the schema reads it); wncs.scenario takes ints
        v = {k: int(x) if k in _SCENARIO_INTS and isinstance(x, float) and x.is_integer()
             else x for k, x in v.items()}
    return v


class PlantConfig(_Strict):
    """Creates or replaces a plant (replacing resets it)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"scenario": "L5-N5-M5", "policy": "aoi_greedy+lqr", "seed": 0}],
            # a model file is for the trained actor only (the controller says so with 422)
            "if": {"required": ["policy"], "properties": {"policy": {"not": {"const": "gca"}}}},
            "then": {"properties": {"model": {"type": "null"}}},
        }
    )

    scenario: Annotated[str | dict[str, Any], PlainValidator(
        _scenario_ref, json_schema_input_type=ScenarioName | InlineScenario)] = Field(
        "L5-N5-M5", description="A scenario's name in the service's scenario directory "
        "(the shipped ones: L5-N5-M5, L10-N10-M10, …), or an inline scenario object."
    )
    policy: Literal[POLICIES] = Field(
        "gca", description="'gca' (the trained actor) or a benchmark / reference policy."
    )
    model: Annotated[str, Field(pattern=FILE_NAME)] | None = Field(
        None, description="Model file name in the service's model directory (policy gca "
        "only; default: the scenario's shipped model)."
    )
    seed: Annotated[int, Whole()] = Field(0, description="Seed of the randomised schedulers' "
                                          "stream (any non-negative integer).")
    slot_ms: Annotated[float, Strict(), Field(gt=0), AllowInfNan(False)] | None = Field(
        None, description="Slot budget; default: the scenario's slot_ms."
    )
    x0: list[Finite] | None = Field(None, description="Prior x̂ at the first slot (K).")
    P0: list[list[Finite]] | None = Field(
        None, description="Prior P at the first slot (K×K, symmetric PSD)."
    )


class PlantSummary(BaseModel):
    plant: str
    scenario: str
    scenario_hash: str
    policy: str
    fallback: bool = Field(description="True when the plant's own policy does not answer now.")
    fallback_reason: str | None = Field(description="Why not (missing, corrupt, mismatched, "
                                        "failing, or loss rates not ready).")
    answering: str = Field(description="The policy that answers the next slot.")
    fallback_policy: str = Field(description="The plant's fallback: the best model-free "
                                 "policy stored for its scenario, else sa_aoi+sa_lqr.")
    loss_rates: str | None = Field(description="stored, estimating, estimated, 'failed: …', "
                                   "or null where the policy needs none.")
    slot_ms: float
    K: int
    M: int
    N: int
    L: int


class PlantState(BaseModel):
    plant: str
    slot: int | None = Field(description="Last answered slot; null before the first step.")
    t: int = Field(description="Slots since create/reset.")
    x_hat: list[float] = Field(description="x̂(slot), the prior the last reply was decided from.")
    P: list[list[float]]
    u_prev: list[float] = Field(description="u_rx(slot−1).")
    diverged: bool = Field(False, description="True while the estimator is held at its "
                           "bound (docs/model.md, estimator numerics).")
    policy: str
    fallback: bool
    last_reply: StepReply | None
    scheduler: dict[str, Any] = Field(description="Scheduler memory: AoI, holders, ….")


class ModelInfo(BaseModel):
    plant: str
    policy: str
    path: str | None
    loaded: bool
    fallback: bool
    reason: str | None
    knowledge: str | None
    inputs: list[str]
    sha256: str | None
    metadata: dict[str, str]


class ErrorItem(BaseModel):
    loc: list[str | int] = Field(description="Where: 'body', 'path' or 'query', then the field.")
    msg: str
    type: str


class Error(BaseModel):
    """Every refusal: a sentence, or the fields at fault (422)."""

    detail: str | list[ErrorItem]
