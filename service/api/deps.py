"""Typed dependencies of the routers: the process's services and the bearer token check."""

from __future__ import annotations

import hmac
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPBearer
from pydantic import SecretStr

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
    cluster: Any = None  # service.cluster.Cluster: who owns which plant
    ready: bool = False
    info: dict = field(default_factory=dict)


def services_of(request: Request) -> Services:
    svc = getattr(request.app.state, "svc", None)
    if svc is None:
        raise HTTPException(503, "service is starting")
    return svc


def authorized(token: SecretStr | None, authorization: bytes | None) -> bool:
    """Whether ``Authorization: <authorization>`` passes a service with ``token``: none set,
    or ``Bearer <token>`` (compared in constant time). The one check of every guarded
    route, the slot path's included."""
    if token is None:
        return True
    scheme, _, value = (authorization or b"").partition(b" ")
    return scheme.lower() == b"bearer" and hmac.compare_digest(
        value, token.get_secret_value().encode())


async def get_services(request: Request) -> Services:
    return services_of(request)


ServicesDep = Annotated[Services, Depends(get_services)]

# Declares the scheme in the OpenAPI file only (auto_error off): the check is authorized()
bearer = HTTPBearer(auto_error=False, scheme_name="bearer",
                    description="The service's token (security.token) on every route that "
                    "changes a plant or steps it, and the read token (security.read_token, or "
                    "the token) on the reads of a plant, the model and the metrics; each is "
                    "checked only when the service has it.")
SECURITY = [{"bearer": []}]
# the reads need a token only where the service has a read token: the scheme is optional
# there ({} is "no credentials"), so a service without one agrees with its contract
READ_OPENAPI = {"security": [{}]}


async def require_token(request: Request, svc: ServicesDep,
                        _scheme: Annotated[Any, Depends(bearer)]) -> None:
    """Mutating endpoints need ``Authorization: Bearer <token>`` when a token is set."""
    auth = request.headers.get("authorization")
    if not authorized(svc.settings.security.token,
                      None if auth is None else auth.encode("latin-1")):
        raise HTTPException(401, "missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


TokenDep = Annotated[None, Depends(require_token)]


async def require_read_token(request: Request, svc: ServicesDep,
                             _scheme: Annotated[Any, Depends(bearer)]) -> None:
    """Reads of a plant's state and configuration, the model and the metrics need
    ``Authorization: Bearer <read token>`` (or the token) when a read token is set: the
    state carries the last reply, commands included."""
    sec = svc.settings.security
    if sec.read_token is None:
        return
    auth = request.headers.get("authorization")
    raw = None if auth is None else auth.encode("latin-1")
    if not (authorized(sec.read_token, raw)
            or (sec.token is not None and authorized(sec.token, raw))):
        raise HTTPException(401, "missing or wrong bearer token",
                            headers={"WWW-Authenticate": "Bearer"})


ReadTokenDep = Annotated[None, Depends(require_read_token)]
