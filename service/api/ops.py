"""GET /v1/model, /healthz, /readyz, /metrics."""

from __future__ import annotations

import asyncio

from fastapi import APIRouter, Query, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from ..schemas import PLANT_ID, ModelInfo
from . import replies
from .deps import READ_OPENAPI, ReadTokenDep, ServicesDep

router = APIRouter(tags=["operations"])


@router.get("/v1/model", summary="The model a plant runs (default plant unless named)",
            openapi_extra=READ_OPENAPI,
            responses={**replies.NOT_FOUND, **replies.STARTING, **replies.UNAUTHORIZED,
                       **replies.invalid("The plant id is not one.")})
async def model_info(svc: ServicesDep, _read: ReadTokenDep,
                     plant: str = Query("default", pattern=PLANT_ID)) -> ModelInfo:
    ctl = svc.plants.get(plant)
    st = ctl.model
    actor = None if st is None else st.actor
    return ModelInfo(
        plant=plant, policy=ctl.config.policy,
        path=None if st is None or st.path is None else st.path.name,
        loaded=actor is not None, fallback=ctl.policy is None,
        reason=None if st is None else st.message,
        knowledge=None if actor is None else actor.knowledge,
        inputs=[] if actor is None else actor.input_names,
        sha256=None if actor is None else actor.sha256,
        metadata={} if st is None else st.metadata,
    )


@router.get("/healthz", summary="Liveness")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz", summary="Readiness: plants built, model loaded or fallen back, zenoh up",
            responses={503: {"description": "Not ready (or starting)."}})
async def readyz(svc: ServicesDep):
    zenoh_ok = svc.zenoh is None or svc.zenoh.running
    ready = svc.ready and zenoh_ok
    body = {
        "ready": ready,
        "plants": len(svc.plants.plants),
        "model": svc.info.get("model"),
        "zenoh": None if svc.zenoh is None else zenoh_ok,
    }
    return JSONResponse(body, status_code=200 if ready else 503)


@router.get("/metrics", summary="Prometheus metrics", response_class=Response,
            openapi_extra=READ_OPENAPI,
            responses={200: {"content": {CONTENT_TYPE_LATEST.split(";")[0]: {
                "schema": {"type": "string"}}}}, **replies.STARTING, **replies.UNAUTHORIZED})
async def metrics(svc: ServicesDep, _read: ReadTokenDep) -> Response:
    # rendered off the event loop: with many plants it takes tens of milliseconds (about
    # 100 ms at 200 plants here), which would hold every plant's step for that long; in a
    # thread the interpreter hands the loop back every switch interval
    text = await asyncio.to_thread(generate_latest, svc.metrics.registry)
    return Response(text, media_type=CONTENT_TYPE_LATEST)
