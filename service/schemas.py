"""Request and reply bodies of the HTTP and zenoh fronts (SPEC §5).

Structure (types, unknown fields, NaN/inf) is checked here by pydantic on the
raw body; the checks that need the plant (shapes, index ranges, devices that
were scheduled) live in :mod:`service.controller`.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AllowInfNan, BaseModel, ConfigDict, Field, Strict, StrictInt

PLANT_ID = r"^[A-Za-z0-9_][A-Za-z0-9_.-]{0,63}$"
Finite = Annotated[float, Strict(), AllowInfNan(False)]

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
    "estimate": {"state_cost": 3.1, "estimation_cost": 5.2},
    "timing_us": {"estimator": 41, "policy": 25, "matching": 9, "total": 90},
    "deadline_met": True,
    "missed_slots": 0,
}


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class Measurement(_Strict):
    sensor: StrictInt = Field(description="Sensor index m, 0..M-1.")
    value: Finite = Field(description="y_m of the previous slot.")


class StepRequest(_Strict):
    """What happened in slot s−1 and the CSI of slot s."""

    model_config = ConfigDict(json_schema_extra={"examples": [_STEP_EXAMPLE]})

    slot: StrictInt = Field(ge=0)
    csi: list[list[Finite]] = Field(
        description="(M+N) rows × L linear gains, finite and > 0; sensors first."
    )
    measurements: list[Measurement] = Field(
        default_factory=list, description="Sensor packets of slot s−1 that arrived."
    )
    acks: list[StrictInt] = Field(
        default_factory=list, description="Actuators whose slot s−1 command arrived."
    )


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
    policy: str
    fallback: bool
    estimate: Estimate
    timing_us: Timing
    deadline_met: bool
    missed_slots: int


class PlantConfig(_Strict):
    """Creates or replaces a plant (replacing resets it)."""

    model_config = ConfigDict(
        json_schema_extra={
            "examples": [{"scenario": "L5-N5-M5", "policy": "aoi_greedy+lqr", "seed": 0}]
        }
    )

    scenario: str | dict[str, Any] = Field(
        "L5-N5-M5", description="A shipped scenario's name or an inline scenario object."
    )
    policy: str = Field("gca", description="'gca' or a benchmark / reference policy name.")
    model: str | None = Field(
        None, description="Model file name in the service's model directory (policy gca)."
    )
    seed: StrictInt = Field(0, description="Seed of the randomised schedulers' stream.")
    slot_ms: Annotated[float, Field(gt=0, allow_inf_nan=False)] | None = Field(
        None, description="Slot budget; default: the scenario's slot_ms."
    )
    x0: list[Finite] | None = Field(None, description="Prior x̂ at the first slot (K).")
    P0: list[list[Finite]] | None = Field(None, description="Prior P at the first slot (K×K).")


class PlantSummary(BaseModel):
    plant: str
    scenario: str
    scenario_hash: str
    policy: str
    fallback: bool
    fallback_reason: str | None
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
