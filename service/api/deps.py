"""Typed dependencies of the routers: the process's services and the bearer token check."""

from __future__ import annotations

import hmac
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request

from ..config import Settings
from ..controller import Plants
from ..metrics import Metrics
from ..persistence import StateStore
from ..runtime import ModelStore


@dataclass
class Services:
    """What ``lifespan`` builds and the routers use."""

    settings: Settings
    metrics: Metrics
    models: ModelStore
    plants: Plants
    store: StateStore | None = None
    zenoh: Any = None
    batcher: Any = None  # service.api.step.StepBatcher, made with the services
    ready: bool = False
    info: dict = field(default_factory=dict)


def services_of(request: Request) -> Services:
    svc = getattr(request.app.state, "svc", None)
    if svc is None:
        raise HTTPException(503, "service is starting")
    return svc


def check_token(request: Request, svc: Services) -> None:
    """Mutating endpoints need ``Authorization: Bearer <token>`` when a token is set."""
    token = svc.settings.security.token
    if token is None:
        return
    got = request.headers.get("authorization", "")
    scheme, _, value = got.partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(
        value.encode(), token.get_secret_value().encode()
    ):
        raise HTTPException(401, "missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


async def get_services(request: Request) -> Services:
    return services_of(request)


ServicesDep = Annotated[Services, Depends(get_services)]


async def require_token(request: Request, svc: ServicesDep) -> None:
    check_token(request, svc)


TokenDep = Annotated[None, Depends(require_token)]
