"""The FastAPI app: routers, error mapping, request size limit, and the lifespan that
builds (and closes) the model sessions, the plants, the state store and the zenoh front.

Nothing heavy happens at import time; :func:`create_app` only wires routes.
"""

from __future__ import annotations

import gc
import inspect
import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.routing import Match

from . import __version__
from .api import ops, plants, replies, step
from .api.deps import Services
from .cluster import Cluster, ClusterRedirect, document_redirects
from .config import Settings, get_settings
from .controller import Plants
from .errors import BadInputError, PlantNotFoundError, SlotConflictError
from .metrics import Metrics
from .persistence import StateStore
from .runtime import ModelStore
from .schemas import PlantConfig, StepRequest

log = logging.getLogger("service")


def _settings_of(app: FastAPI) -> Settings:
    return app.dependency_overrides.get(get_settings, get_settings)()


def build_services(settings: Settings) -> Services:
    """Models, plants (the default one included) and restored state; no network."""
    metrics = Metrics()
    models = ModelStore(
        settings.model.intra_op_threads,
        on_unavailable=lambda reason: metrics.fallback_events.labels(reason).inc(),
    )
    registry = Plants(
        scenarios_dir=settings.scenarios_dir, models_dir=settings.models_dir,
        model_default=settings.model.default, loss_rates_file=settings.model.loss_rates,
        models=models, metrics=metrics, slot_ms=settings.slot.slot_ms,
        kernels=settings.kernels, kernel_cache=settings.kernel_cache,
    )
    cluster = Cluster(settings, metrics)
    default = None
    if cluster.owns("default"):  # sharded, the plant default lives on one instance
        default_cfg = PlantConfig(scenario=settings.scenario, policy=settings.policy,
                                  seed=settings.seed)
        default = registry.put("default", default_cfg, model_path=settings.model.path)
    # the slot path run once before the service is ready (its first slot as its thousandth)
    registry.warm_up(settings.scenario, settings.policy, settings.model.path)
    svc = Services(settings=settings, metrics=metrics, models=models, plants=registry,
                   cluster=cluster)
    svc.batcher = step.StepBatcher(svc)
    if settings.state.dir is not None:
        svc.store = StateStore(settings.state.dir, settings.state.every, metrics)
        svc.store.annotate = cluster.annotate  # sharded: the epoch and owner go with it
        _restore(svc, default)
    st = None if default is None else default.model
    svc.info["model"] = (
        None if st is None else {"loaded": st.actor is not None, "reason": st.reason}
    )
    return svc


def _restore(svc: Services, default) -> None:
    for snap in svc.store.load_all():
        plant_id = snap["plant"]
        owner = snap.get("owner")  # sharded: who wrote it (a takeover's owner included)
        if svc.cluster.sharded and (owner not in (None, svc.cluster.name) or (
                owner is None and not svc.cluster.owns(plant_id))):
            log.info("state of plant %s left to instance %s", plant_id,
                     owner or svc.cluster.rule_owner(plant_id))
            continue
        try:
            cfg = PlantConfig.model_validate(snap["config"])
            if plant_id == "default" and default is not None:
                # the operator's settings choose the default plant; its state is kept
                # only when it is the same plant
                if (cfg.scenario, cfg.policy, cfg.seed) != (
                    default.config.scenario, default.config.policy, default.config.seed
                ):
                    log.warning("state of plant 'default' is for another configuration; "
                                "starting it fresh")
                    continue
                ctl = default
            else:
                ctl = svc.plants.put(plant_id, cfg)
            if snap.get("scenario_hash") != ctl.sc.content_hash():
                log.warning("state of plant %s was for another scenario; starting fresh",
                            plant_id)
                continue
            ctl.restore(snap)
            if svc.cluster.sharded:
                svc.cluster.epochs[plant_id] = int(snap.get("epoch", 0))
            log.info("restored plant %s at slot %s", plant_id, ctl.slot)
        except (BadInputError, KeyError, TypeError, ValueError) as e:
            log.error("cannot restore plant %s: %s", plant_id, e)


@asynccontextmanager
async def lifespan(app: FastAPI):
    settings = _settings_of(app)
    svc = build_services(settings)
    if settings.zenoh.enabled:
        from .zenoh_front import ZenohFront

        svc.zenoh = ZenohFront(settings.zenoh, svc)
        await svc.zenoh.start()
    # What start-up made lives as long as the process: keep it out of the cyclic garbage
    # collector's full collections, which otherwise walk it all (about 26 ms over the
    # ~95,000 objects here, more than a slot) at moments nobody chooses.
    gc.collect()
    gc.freeze()
    svc.ready = True
    app.state.svc = svc
    if "default" in svc.plants:
        log.info("serving %d plant(s); default: %s with %s", len(svc.plants.plants),
                 svc.plants.get("default").sc.name, svc.plants.get("default").answering)
    else:
        log.info("serving %d plant(s) as instance %s of %s", len(svc.plants.plants),
                 svc.cluster.name, ", ".join(svc.cluster.instances))
    try:
        yield
    finally:
        gc.unfreeze()  # collectable again once the process (or a test's app) is done
        svc.ready = False
        if svc.zenoh is not None:
            await svc.zenoh.stop()
        if svc.store is not None:
            svc.store.save_all_now(svc.plants.plants.values())
        svc.models.close()
        app.state.svc = None


class BodyLimit:
    """Refuses request bodies over ``limit`` bytes with 413 (declared or streamed)."""

    def __init__(self, app, limit_of):
        self.app = app
        self.limit_of = limit_of

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        limit = self.limit_of()
        for k, v in scope["headers"]:
            if k == b"content-length":
                try:
                    n = int(v)
                except ValueError:
                    n = limit + 1
                if n > limit:
                    return await _too_large(send, limit)
                return await self.app(scope, receive, send)
        seen = 0

        async def limited():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _TooLargeError
            return msg

        try:
            await self.app(scope, limited, send)
        except _TooLargeError:
            await _too_large(send, limit)


class _TooLargeError(Exception):
    pass


async def _too_large(send, limit):
    status, body, headers = replies.error(413, f"request body over {limit} bytes")
    await send({"type": "http.response.start", "status": status,
                "headers": [*headers, (b"content-length", str(len(body)).encode())]})
    await send({"type": "http.response.body", "body": body})


def _reply(status: int, detail, headers: dict | None = None) -> Response:
    status, body, raw = replies.error(status, detail, headers)
    return Response(body, status_code=status,
                    headers={k.decode("latin-1"): v.decode("latin-1") for k, v in raw})


def allowed_methods(routes, scope) -> str:
    """The ``Allow`` header of a path: the methods of every route that matches it (Starlette
    names only the first route's, and each method here is a route of its own)."""
    methods = {"OPTIONS"}
    for route in routes:
        if route.matches(scope)[0] != Match.NONE:
            methods |= route.methods
    return ", ".join(sorted(methods))


def _install_handlers(app: FastAPI, routers) -> None:
    # the routes themselves: FastAPI may wrap an included router in an object of its own
    routes = [r for r in app.router.routes if getattr(r, "methods", None)]
    routes += [r for router in routers for r in router.routes if getattr(r, "methods", None)]

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, e: RequestValidationError):
        detail = [
            {"loc": list(err.get("loc", ())), "msg": err.get("msg", ""),
             "type": err.get("type", "value_error")}
            for err in e.errors()
        ]
        return _reply(422, detail)

    async def _domain(request: Request, e: Exception):
        return _reply(*replies.refusal(e))

    for kind in (BadInputError, SlotConflictError, PlantNotFoundError):
        app.add_exception_handler(kind, _domain)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, e: StarletteHTTPException):
        headers = getattr(e, "headers", None)
        if e.status_code == 405:
            allow = allowed_methods(routes, request.scope)
            if request.method == "OPTIONS":  # what the path supports, asked for
                return Response(status_code=204, headers={"Allow": allow})
            headers = {**(headers or {}), "Allow": allow}
        elif e.status_code == 400 and isinstance(e.__cause__, ValueError):
            # a body FastAPI could not decode (not UTF-8): bad input, as on the slot path
            return _reply(422, [{"loc": ["body"], "msg": "the body is not JSON (UTF-8)",
                                 "type": "json_invalid"}])
        return _reply(e.status_code, e.detail, headers)

    @app.exception_handler(Exception)
    async def _internal(request: Request, e: Exception):
        log.exception("internal error on %s %s", request.method, request.url.path)
        return _reply(500, "internal error")


def _no_telemetry() -> dict:
    """FastAPI's own OpenTelemetry instrumentation, off where this FastAPI has it: with it
    on, every request asks the OpenTelemetry providers whether any is configured, which
    costs the slot path microseconds for nothing (the service's metrics are /metrics)."""
    if "telemetry" not in inspect.signature(FastAPI.__init__).parameters:
        return {}
    return {"telemetry": {"tracing": False, "metrics": False, "logs": False,
                          "operation_spans": False}}


def create_app() -> FastAPI:
    app = FastAPI(
        title="wncs-edge",
        version=__version__,
        summary="Edge controller for wireless networked control systems: mKF, GCA-DRL "
        "codesign, max-weight channel matching.",
        lifespan=lifespan,
        **_no_telemetry(),
    )
    routers = (step.router, plants.router, ops.router)
    for router in routers:
        app.include_router(router)
    _install_handlers(app, routers)
    default_limit = Settings.model_fields["security"].default_factory().max_body_bytes

    def limit_of():
        svc = getattr(app.state, "svc", None)
        return default_limit if svc is None else svc.settings.security.max_body_bytes

    # added first = inner: the size limit wraps the step fast path
    app.add_middleware(step.StepFastPath, root=app)
    app.add_middleware(BodyLimit, limit_of=limit_of)
    app.add_middleware(ClusterRedirect, root=app)  # outermost: a redirect reads no body

    def openapi():
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, summary=app.summary,
                                 routes=app.routes)
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            req = StepRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            comps.update(req.pop("$defs", {}))
            comps["StepRequest"] = req
            app.openapi_schema = document_redirects(schema)
        return app.openapi_schema

    app.openapi = openapi
    return app


app = create_app()
