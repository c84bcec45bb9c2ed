"""GET /v1/plants; PUT and DELETE /v1/plants/{plant_id}, GET …, POST …/reset, GET …/state."""

from __future__ import annotations

import gc
from typing import Annotated

import numpy as np
from fastapi import APIRouter, HTTPException, Path, Response
from pydantic import BaseModel, Field

from ..errors import BadInputError
from ..schemas import PLANT_ID, PlantConfig, PlantState, PlantSummary
from . import replies
from .deps import READ_OPENAPI, ReadTokenDep, ServicesDep, TokenDep

router = APIRouter(prefix="/v1/plants", tags=["plants"])
PlantId = Annotated[str, Path(pattern=PLANT_ID, description="Plant id (letters, digits, -_.)")]
_BAD_ID = replies.invalid("The plant id is not one (letters, digits, -_., at most 64).")


class PlantOwner(BaseModel):
    plant: str = Field(description="Plant id.")
    owner: str = Field(description="The instance that serves it (cluster.instance).")
    url: str | None = Field(description="The owner's HTTP address; null when it does not "
                            "answer over zenoh.")


class PlantList(BaseModel):
    instance: str = Field(description="The instance that answered.")
    plants: list[PlantOwner] = Field(description="Every plant of every instance, by id.")


@router.get("", summary="Every plant, the instance that serves it and its HTTP address",
            openapi_extra=READ_OPENAPI,
            responses={**replies.STARTING, **replies.UNAUTHORIZED})
async def list_plants(svc: ServicesDep, _read: ReadTokenDep) -> PlantList:
    plants = await svc.cluster.listing(list(svc.plants.plants))
    return PlantList(instance=svc.cluster.name, plants=[PlantOwner(**p) for p in plants])


@router.put("/{plant_id}", summary="Create or replace a plant (replacing resets it)",
            responses={**replies.UNAUTHORIZED, **replies.TOO_LARGE, **replies.STARTING,
                       **replies.invalid(
                           "Bad plant id or body, named in detail: an unknown scenario name, "
                           "an inline scenario that is not a consistent plant, a model with a "
                           "policy other than gca, a loss-aware policy whose design does not "
                           "converge for this plant or lacks its loss rates, a plant without "
                           "an LQR design, x0 / P0 not of the scenario's K (P0 symmetric PSD)."
                       )})
async def put_plant(plant_id: PlantId, config: PlantConfig, svc: ServicesDep,
                    _auth: TokenDep) -> PlantSummary:
    try:
        ctl = svc.plants.put(plant_id, config)
    except np.linalg.LinAlgError as e:
        # a scenario that from_dict accepts can still have no LQR design (A, B not
        # stabilisable): the request's plant is at fault, not the service
        raise BadInputError("scenario", f"no LQR design for this plant ({e}): is (A, B) "
                            "stabilisable?") from None
    if svc.store is not None:
        svc.store.save(ctl)
    if svc.zenoh is not None:  # sharded: subscribe to it and announce it
        svc.zenoh.claim(plant_id)
    # the plant lives until replaced: like start-up's objects (app.lifespan), keep what
    # is alive now out of the full collections that would walk it at every one of them
    gc.freeze()
    return PlantSummary(**ctl.summary())


@router.delete("/{plant_id}", summary="Delete a plant, its state file and its metrics",
               status_code=204, response_class=Response,
               responses={204: {"description": "Deleted."}, **replies.UNAUTHORIZED,
                          **replies.NOT_FOUND,
                          **replies.conflict("The default plant cannot be deleted."),
                          **_BAD_ID, **replies.STARTING})
async def delete_plant(plant_id: PlantId, svc: ServicesDep, _auth: TokenDep) -> Response:
    if plant_id == "default":
        raise HTTPException(409, "the default plant serves POST /step and comes from the "
                                 "service's settings: replace it with PUT /v1/plants/default")
    svc.plants.delete(plant_id)
    if svc.zenoh is not None:
        svc.zenoh.forget(plant_id)
    if svc.store is not None:
        svc.store.forget(plant_id)
    return Response(status_code=204)


@router.get("/{plant_id}", summary="A plant's configuration",
            openapi_extra=READ_OPENAPI,
            responses={**replies.NOT_FOUND, **_BAD_ID, **replies.STARTING,
                       **replies.UNAUTHORIZED})
async def get_plant(plant_id: PlantId, svc: ServicesDep, _read: ReadTokenDep) -> PlantSummary:
    return PlantSummary(**svc.plants.get(plant_id).summary())


# exclude_unset on the state: its last_reply is the reply as it was sent (no default added)
@router.post("/{plant_id}/reset", summary="Reset a plant to its prior",
             response_model_exclude_unset=True,
             responses={**replies.UNAUTHORIZED, **replies.NOT_FOUND, **_BAD_ID,
                        **replies.STARTING})
async def reset_plant(plant_id: PlantId, svc: ServicesDep, _auth: TokenDep) -> PlantState:
    ctl = svc.plants.get(plant_id)
    ctl.reset()
    if svc.store is not None:
        svc.store.save(ctl)
    if svc.zenoh is not None:  # sharded: the standby's snapshot too
        svc.zenoh.claim(plant_id)
    return PlantState(**ctl.state())


@router.get("/{plant_id}/state", summary="Estimator, slot and scheduler state",
            response_model_exclude_unset=True,
            openapi_extra=READ_OPENAPI,
            responses={**replies.NOT_FOUND, **_BAD_ID, **replies.STARTING,
                       **replies.UNAUTHORIZED})
async def plant_state(plant_id: PlantId, svc: ServicesDep, _read: ReadTokenDep) -> PlantState:
    return PlantState(**svc.plants.get(plant_id).state())
