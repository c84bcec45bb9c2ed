"""POST /step and POST /v1/plants/{plant_id}/step: the slot path.

The body is parsed straight from the raw bytes by msgspec
(:func:`service.schemas.parse_step`), pydantic writing the 422 of a body that msgspec
refuses (``benchmarks/step_parse.py`` measures the two), and the reply is written
once and replayed as bytes.

:func:`handle_steps` is the whole route: token, parse, step, error mapping, for
the requests that :class:`StepBatcher` gathered from one event-loop iteration
(under load, one actor run serves them all). The FastAPI routes below go through
it and carry the OpenAPI contract; :class:`StepFastPath`, an ASGI middleware,
reaches it before FastAPI's routing and dependency machinery, which cost about as
much as the controller step itself (≈ 100 µs a request measured here).
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
from typing import Annotated

from fastapi import APIRouter, Path, Request, Response
from pydantic import ValidationError

from ..controller import BATCH_MAX_WAIT_NS, step_batch
from ..errors import PlantNotFoundError
from ..schemas import PLANT_ID, StepReply, parse_step
from . import replies
from .deps import SECURITY, Services, authorized, services_of

log = logging.getLogger("service.api")
router = APIRouter(tags=["step"])
_PLANT = re.compile(PLANT_ID)
_JSON = replies.JSON
_error = replies.error

_OPENAPI = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/StepRequest"}}},
    },
    # the route checks the token itself (handle_steps), not through FastAPI's dependency
    "security": SECURITY,
}
_RESPONSES = {
    200: {"model": StepReply, "description": "The assignment and commands of the slot."},
    **replies.UNAUTHORIZED,
    **replies.conflict("The slot was answered with another body, or is older."),
    **replies.TOO_LARGE,
    **replies.invalid("Bad input (named in detail: shapes, NaN/inf, gains <= 0, indices, "
                      "duplicates, packets from devices not scheduled in slot s−1, unknown "
                      "fields, a plant id that is not one); the controller state is unchanged."),
    **replies.STARTING,
}


def validation_errors(e: ValidationError) -> list[dict]:
    return [
        {"loc": ["body", *err["loc"]], "msg": err["msg"], "type": err["type"]}
        for err in e.errors(include_url=False, include_context=False, include_input=False)
    ]


def _outcome(svc: Services, plant_id: str, ctl, result) -> tuple[int, bytes, list]:
    if isinstance(result, Exception):
        refused = replies.refusal(result)
        if refused is not None:
            return _error(*refused)
        log.error("internal error stepping plant %s", plant_id, exc_info=result)
        return _error(500, "internal error")
    body, stepped = result
    if stepped and svc.store is not None:
        svc.store.stepped(ctl)
    cluster = svc.cluster
    if cluster is not None and cluster.sharded:  # the epoch, and the standby's snapshot
        if stepped:
            cluster.replicate(ctl)
        body = cluster.stamp(plant_id, body)
    return 200, body, _JSON


def handle_steps(svc: Services, requests) -> list[tuple[int, bytes, list]]:
    """(status, body, headers) of each ``(plant_id, raw, authorization, t_recv)``, in order;
    the valid ones are stepped together (:func:`service.controller.step_batch`). Never
    raises for a client error."""
    out: list = [None] * len(requests)
    batch, where = [], []
    token = svc.settings.security.token
    for i, (plant_id, raw, authorization, t_recv) in enumerate(requests):
        if not authorized(token, authorization):
            out[i] = _error(401, "missing or wrong bearer token")
            continue
        try:
            ctl = svc.plants.get(plant_id)
        except PlantNotFoundError as e:
            out[i] = _error(*replies.refusal(e))
            continue
        try:
            req = parse_step(raw)
        except ValidationError as e:
            svc.metrics.rejected.labels(plant_id).inc()
            out[i] = _error(422, validation_errors(e))
            continue
        batch.append((ctl, req, raw, t_recv))
        where.append(i)
    results = step_batch(batch)
    for i, (ctl, *_), result in zip(where, batch, results, strict=True):
        out[i] = _outcome(svc, requests[i][0], ctl, result)
    if batch:
        svc.metrics.batch_size.observe(len(batch))
    return out


def handle_step(svc: Services, plant_id: str, raw: bytes, authorization: bytes | None,
                t_recv: int) -> tuple[int, bytes, list]:
    """(status, body, headers) of one step request; never raises for a client error."""
    return handle_steps(svc, [(plant_id, raw, authorization, t_recv)])[0]


MAX_BATCH = 16
"""The most requests one batch holds; a request beyond it opens the next batch."""
MAX_WAIT_NS = BATCH_MAX_WAIT_NS
"""The longest a request waits for its batch, whatever its plant's budget (5 ms)."""


class StepBatcher:
    """Steps together the requests that arrive within a short window.

    A request that finds no batch open opens one; its handler waits for the batch. The
    batch runs when the first of its requests has waited ``slot.batch_window`` of its
    plant's slot budget, :data:`MAX_WAIT_NS` at most (each request's wait counts from its
    receipt, ``t_recv``, as its ``deadline_met`` does), or at once when every active plant
    (one that sent a step within its last two slot budgets) has a request in it (no other
    request is due soon: a lone paced plant never waits), when it holds :data:`MAX_BATCH`,
    or when a request for an unknown plant arrives (its 404 does not wait). With a window
    of 0 the batch runs as the next callback of the loop, after the other connections
    that were readable at the same moment have read their requests. Paced plants, whose
    requests are spread over the slot, share actor runs through the window (one actor run
    for the batch; its cost hardly grows with the batch, ``benchmarks/step_latency.py``,
    (a′) and (c); ``benchmarks/service_cpu_at.py --windows`` measures the window).
    """

    clock = staticmethod(time.perf_counter_ns)

    def __init__(self, svc: Services):
        self.svc = svc
        self._pending: list = []
        self._last: dict[str, int] = {}  # each plant's latest receipt (t_recv)
        self._expect: set[str] = set()  # active plants with no request in the open batch
        self._close_ns: int | None = None  # when the open batch's timer fires
        self._timer = None  # its handle (call_later or call_soon)

    async def step(self, plant_id: str, raw: bytes, authorization: bytes | None,
                   t_recv: int) -> tuple[int, bytes, list]:
        slot = self.svc.settings.slot
        if not slot.batch:
            return handle_step(self.svc, plant_id, raw, authorization, t_recv)
        loop = asyncio.get_running_loop()
        fut = loop.create_future()
        self._pending.append(((plant_id, raw, authorization, t_recv), fut))
        if slot.batch_window <= 0:
            if len(self._pending) == 1:
                self._timer = loop.call_soon(self._run)
        else:
            self._arm(loop, plant_id, t_recv, slot.batch_window)
        return await fut

    def _arm(self, loop, plant_id: str, t_recv: int, share: float) -> None:
        plants = self.svc.plants.plants
        ctl = plants.get(plant_id)
        if ctl is not None:
            self._last[plant_id] = t_recv
        if self._close_ns == 0:
            return  # already due at once
        if len(self._pending) == 1:
            self._expect = self._active(plants, t_recv)
        self._expect.discard(plant_id)
        if ctl is None or len(self._pending) >= MAX_BATCH or not self._expect:
            close_ns = 0
        else:
            close_ns = t_recv + min(int(share * ctl.slot_ms * 1e6), MAX_WAIT_NS)
            if self._close_ns is not None and close_ns >= self._close_ns:
                return
        if self._timer is not None:
            self._timer.cancel()
        self._close_ns = close_ns
        delay = (close_ns - self.clock()) / 1e9
        self._timer = (loop.call_later(delay, self._run) if close_ns and delay > 0
                       else loop.call_soon(self._run))

    def _active(self, plants: dict, now: int) -> set[str]:
        """The plants that sent a step within their last two slot budgets (paced plants,
        whose next request may come within the window); the others are forgotten."""
        active = set()
        for pid, t in list(self._last.items()):
            ctl = plants.get(pid)
            if ctl is not None and now - t <= 2e6 * ctl.slot_ms:
                active.add(pid)
            else:
                del self._last[pid]
        return active

    def _run(self) -> None:
        batch, self._pending = self._pending, []
        self._expect, self._close_ns = set(), None
        if self._timer is not None:
            self._timer.cancel()  # run early: by call_soon while a timer was set
            self._timer = None
        if not batch:
            return
        try:
            results = handle_steps(self.svc, [req for req, _ in batch])
        except Exception:  # never leave a request waiting
            log.exception("internal error stepping a batch of %d", len(batch))
            results = [_error(500, "internal error")] * len(batch)
        for (_, fut), res in zip(batch, results, strict=True):
            if not fut.done():
                fut.set_result(res)


async def _route(plant_id: str, request: Request) -> Response:
    t_recv = time.perf_counter_ns()
    svc = services_of(request)
    raw = await request.body()
    status, body, headers = await svc.batcher.step(
        plant_id, raw, request.headers.get("authorization", "").encode(), t_recv)
    return Response(body, status_code=status,
                    headers={k.decode(): v.decode() for k, v in headers})


@router.post("/step", summary="Step the default plant", openapi_extra=_OPENAPI,
             responses=_RESPONSES, response_class=Response)
async def step_default(request: Request) -> Response:
    return await _route("default", request)


@router.post("/v1/plants/{plant_id}/step", summary="Step a plant", openapi_extra=_OPENAPI,
             responses={**_RESPONSES, **replies.NOT_FOUND}, response_class=Response)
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
            status, body, headers = await svc.batcher.step(plant_id, raw, auth, t_recv)
        except Exception:  # the same answer as FastAPI's handler: no internals
            log.exception("internal error on POST %s", path)
            status, body, headers = _error(500, "internal error")
        await send({"type": "http.response.start", "status": status,
                    "headers": [*headers, (b"content-length", str(len(body)).encode())]})
        await send({"type": "http.response.body", "body": body})
