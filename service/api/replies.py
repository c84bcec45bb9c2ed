"""What the HTTP edge answers when it refuses: one map from the domain errors to status
codes, one encoding of the error body, and the OpenAPI entry of each status.

The slot path (:mod:`service.api.step`, bytes in and out) and FastAPI's exception
handlers (:mod:`service.app`) both answer through :func:`refusal` and :func:`error`,
so a refusal reads the same on every route.
"""

from __future__ import annotations

import json

from ..errors import BadInputError, PlantNotFoundError, SlotConflictError
from ..schemas import Error

JSON = [(b"content-type", b"application/json")]


def refusal(e: Exception) -> tuple[int, object] | None:
    """(status, detail) of a domain error; None for anything else (an internal error)."""
    if isinstance(e, BadInputError):
        return 422, e.detail()
    if isinstance(e, SlotConflictError):
        return 409, str(e)
    if isinstance(e, PlantNotFoundError):
        return 404, str(e)
    return None


def error(status: int, detail, headers: dict[str, str] | None = None
          ) -> tuple[int, bytes, list[tuple[bytes, bytes]]]:
    """(status, body, raw headers) of ``{"detail": detail}``."""
    raw = list(JSON)
    if status == 401:
        raw.append((b"www-authenticate", b"Bearer"))
    for k, v in (headers or {}).items():
        if k.lower() not in ("content-type", "content-length", "www-authenticate"):
            raw.append((k.lower().encode("latin-1"), v.encode("latin-1")))
    return status, json.dumps({"detail": detail}).encode(), raw


def _entry(description: str) -> dict:
    return {"model": Error, "description": description}


UNAUTHORIZED = {401: {**_entry("Missing or wrong bearer token (when the service has one)."),
                      "headers": {"WWW-Authenticate": {"schema": {"type": "string"},
                                                       "description": "Bearer"}}}}
NOT_FOUND = {404: _entry("No such plant.")}
TOO_LARGE = {413: _entry("Request body over the service's limit "
                         "(security.max_body_bytes).")}
STARTING = {503: _entry("The service is starting.")}


def invalid(description: str) -> dict:
    return {422: _entry(description)}


def conflict(description: str) -> dict:
    return {409: _entry(description)}
