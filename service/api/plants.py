"""PUT and DELETE /v1/plants/{plant_id}, GET …, POST …/reset, GET …/state."""

from __future__ import annotations

import gc
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Response

from ..schemas import PLANT_ID, PlantConfig, PlantState, PlantSummary
from .deps import ServicesDep, TokenDep

router = APIRouter(prefix="/v1/plants", tags=["plants"])
PlantId = Annotated[str, Path(pattern=PLANT_ID, description="Plant id (letters, digits, -_.)")]


@router.put("/{plant_id}", summary="Create or replace a plant (replacing resets it)",
            responses={401: {"description": "Missing or wrong bearer token."},
                       422: {"description": "Bad scenario, policy or prior."}})
async def put_plant(plant_id: PlantId, config: PlantConfig, svc: ServicesDep,
                    _auth: TokenDep) -> PlantSummary:
    ctl = svc.plants.put(plant_id, config)
    if svc.store is not None:
        svc.store.save(ctl)
    # the plant lives until replaced: like start-up's objects (app.lifespan), keep what
    # is alive now out of the full collections that would walk it at every one of them
    gc.freeze()
    return PlantSummary(**ctl.summary())


@router.delete("/{plant_id}", summary="Delete a plant, its state file and its metrics",
               status_code=204, response_class=Response,
               responses={204: {"description": "Deleted."},
                          401: {"description": "Missing or wrong bearer token."},
                          404: {"description": "No such plant."},
                          409: {"description": "The default plant cannot be deleted."}})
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


@router.get("/{plant_id}", summary="A plant's configuration")
async def get_plant(plant_id: PlantId, svc: ServicesDep) -> PlantSummary:
    return PlantSummary(**svc.plants.get(plant_id).summary())


@router.post("/{plant_id}/reset", summary="Reset a plant to its prior",
             responses={401: {"description": "Missing or wrong bearer token."}})
async def reset_plant(plant_id: PlantId, svc: ServicesDep, _auth: TokenDep) -> PlantState:
    ctl = svc.plants.get(plant_id)
    ctl.reset()
    if svc.store is not None:
        svc.store.save(ctl)
    return PlantState(**ctl.state())


@router.get("/{plant_id}/state", summary="Estimator, slot and scheduler state")
async def plant_state(plant_id: PlantId, svc: ServicesDep) -> PlantState:
    return PlantState(**svc.plants.get(plant_id).state())
