"""The controllers without a network: what the simulator's in-process transport calls.

Same plants, policies, fallback and slot semantics as the HTTP and zenoh fronts
(it is the same :class:`~service.controller.Plants`); requests and replies are
plain dicts with the HTTP field names. A step's body is read as the fronts read it
(:func:`~service.schemas.step_of`: msgspec, and pydantic for the 422 of a body msgspec
refuses); its reply, the controller's JSON, is decoded by msgspec.
"""

from __future__ import annotations

import json

import msgspec

from .config import Settings
from .controller import Plants
from .metrics import Metrics
from .runtime import ModelStore
from .schemas import PlantConfig, step_of

_REPLY = msgspec.json.Decoder()


class InprocService:
    def __init__(self, settings: Settings | None = None):
        s = settings or Settings()
        self.metrics = Metrics()
        self.plants = Plants(
            scenarios_dir=s.scenarios_dir, models_dir=s.models_dir,
            model_default=s.model.default, loss_rates_file=s.model.loss_rates,
            models=ModelStore(s.model.intra_op_threads), metrics=self.metrics,
            slot_ms=s.slot.slot_ms, kernels=s.kernels,
            kernel_cache=s.kernel_cache,
        )
        # the slot path run once before the first plant (its first step as its thousandth)
        self.plants.warm_up(s.scenario, s.policy, s.model.path)

    def create(self, plant_id: str, spec: dict) -> dict:
        """PUT /v1/plants/{plant_id}; raises BadInputError or pydantic.ValidationError."""
        return self.plants.put(plant_id, PlantConfig.model_validate(spec)).summary()

    def wait_ready(self, plant_id: str, timeout: float | None = None) -> bool:
        """Wait until the plant's loss rates (estimated in the background for a scenario
        without stored ones) are ready and its own policy answers; False on timeout. A
        run that waits before its first step is reproducible from its seed."""
        return self.plants.get(plant_id).wait_ready(timeout)

    def reset(self, plant_id: str) -> None:
        self.plants.get(plant_id).reset()

    def step(self, plant_id: str, body: dict) -> dict:
        """POST /v1/plants/{plant_id}/step; raises like the HTTP route would answer 4xx."""
        reply, _ = self.plants.get(plant_id).step(step_of(body))
        try:
            return _REPLY.decode(reply)
        except msgspec.DecodeError:  # NaN or Infinity, as json.dumps writes them
            return json.loads(reply)

    def state(self, plant_id: str) -> dict:
        return self.plants.get(plant_id).state()
