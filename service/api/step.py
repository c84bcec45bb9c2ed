"""POST /step and POST /v1/plants/{plant_id}/step: the slot path.

The body is parsed by pydantic straight from the raw bytes
(``model_validate_json``), several times faster than FastAPI's json-module
parse at 20×20×20, and the reply is written once and replayed as bytes.

:func:`handle_step` is the whole route: token, parse, step, error mapping. The
FastAPI routes below call it and carry the OpenAPI contract; :class:`StepFastPath`,
an ASGI middleware, calls the same function before FastAPI's routing and
dependency machinery, which cost about as much as the controller step itself
(≈ 100 µs a request measured here).
"""

from __future__ import annotations

import hmac
import json
import logging
import re
import time
from typing import Annotated

from fastapi import APIRouter, Path, Request, Response
from pydantic import ValidationError

from ..errors import BadInputError, PlantNotFoundError, SlotConflictError
from ..schemas import PLANT_ID, StepReply, StepRequest
from .deps import Services, services_of

log = logging.getLogger("service.api")
router = APIRouter(tags=["step"])
_PLANT = re.compile(PLANT_ID)
_JSON = [(b"content-type", b"application/json")]

_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/StepRequest"}}},
    }
}
_RESPONSES = {
    200: {"model": StepReply, "description": "The assignment and commands of the slot."},
    401: {"description": "Missing or wrong bearer token."},
    404: {"description": "No such plant."},
    409: {"description": "The slot was answered with another body, or is older."},
    413: {"description": "Request too large."},
    422: {"description": "Bad input; the controller state is unchanged."},
}


def validation_errors(e: ValidationError) -> list[dict]:
    return [
        {"loc": ["body", *err["loc"]], "msg": err["msg"], "type": err["type"]}
        for err in e.errors(include_url=False, include_context=False, include_input=False)
    ]


def _error(status: int, detail) -> tuple[int, bytes, list]:
    headers = list(_JSON)
    if status == 401:
        headers.append((b"www-authenticate", b"Bearer"))
    return status, json.dumps({"detail": detail}).encode(), headers


def handle_step(svc: Services, plant_id: str, raw: bytes, authorization: bytes | None,
                t_recv: int) -> tuple[int, bytes, list]:
    """(status, body, headers) of one step request; never raises for a client error."""
    token = svc.settings.security.token
    if token is not None:
        scheme, _, value = (authorization or b"").partition(b" ")
        if scheme.lower() != b"bearer" or not hmac.compare_digest(
            value, token.get_secret_value().encode()
        ):
            return _error(401, "missing or wrong bearer token")
    try:
        ctl = svc.plants.get(plant_id)
        try:
            req = StepRequest.model_validate_json(raw)
        except ValidationError as e:
            svc.metrics.rejected.labels(plant_id).inc()
            return _error(422, validation_errors(e))
        body, stepped = ctl.step(req, raw, t_recv)
    except BadInputError as e:
        return _error(422, e.detail())
    except SlotConflictError as e:
        return _error(409, str(e))
    except PlantNotFoundError as e:
        return _error(404, str(e))
    if stepped and svc.store is not None:
        svc.store.stepped(ctl)
    return 200, body, _JSON


async def _route(plant_id: str, request: Request) -> Response:
    t_recv = time.perf_counter_ns()
    svc = services_of(request)
    raw = await request.body()
    status, body, headers = handle_step(svc, plant_id, raw,
                                        request.headers.get("authorization", "").encode(),
                                        t_recv)
    return Response(body, status_code=status,
                    headers={k.decode(): v.decode() for k, v in headers})


@router.post("/step", summary="Step the default plant", openapi_extra=_BODY,
             responses=_RESPONSES, response_class=Response)
async def step_default(request: Request) -> Response:
    return await _route("default", request)


@router.post("/v1/plants/{plant_id}/step", summary="Step a plant", openapi_extra=_BODY,
             responses=_RESPONSES, response_class=Response)
async def step_plant(
    plant_id: Annotated[str, Path(pattern=PLANT_ID)], request: Request
) -> Response:
    return await _route(plant_id, request)


class StepFastPath:
    """ASGI middleware: the two step routes straight to :func:`handle_step`.

    Everything else, and a step path with a plant id that does not match the
    pattern, goes on to FastAPI. Sits inside the body-size limit.
    """

    def __init__(self, app, root):
        self.app = app
        self.root = root  # the FastAPI app, whose state holds the services

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http" or scope["method"] != "POST":
            return await self.app(scope, receive, send)
        path = scope["path"]
        if path == "/step":
            plant_id = "default"
        elif path.startswith("/v1/plants/") and path.endswith("/step"):
            plant_id = path[len("/v1/plants/"):-len("/step")]
            if not _PLANT.match(plant_id):
                return await self.app(scope, receive, send)
        else:
            return await self.app(scope, receive, send)
        svc = getattr(self.root.state, "svc", None)
        if svc is None:
            return await self.app(scope, receive, send)
        t_recv = time.perf_counter_ns()
        chunks = []
        while True:
            msg = await receive()
            if msg["type"] != "http.request":
                return  # the client went away
            chunks.append(msg.get("body", b""))
            if not msg.get("more_body", False):
                break
        raw = chunks[0] if len(chunks) == 1 else b"".join(chunks)
        auth = None
        for k, v in scope["headers"]:
            if k == b"authorization":
                auth = v
        try:
            status, body, headers = handle_step(svc, plant_id, raw, auth, t_recv)
        except Exception:  # the same answer as FastAPI's handler: no internals
            log.exception("internal error on POST %s", path)
            status, body, headers = _error(500, "internal error")
        await send({"type": "http.response.start", "status": status,
                    "headers": [*headers, (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
