"""Dependencies of the routes: the service state, and the bearer-token checks.

Every endpoint but ``/healthz`` needs a token: reads take the read-only token (``TELEASSIST_API_READ_TOKEN``, if
set) or the API token, changes take the API token only.
"""

from __future__ import annotations

import secrets
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Annotated

from fastapi import Depends, HTTPException, Request, Security, status
from fastapi.exceptions import RequestValidationError
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from ..config import Settings
from ..runner import JobRunner
from ..schemas import ErrorMessage
from ..store import Store

__all__ = [
    "AUTH_RESPONSES",
    "READ_AUTH_RESPONSES",
    "Authorized",
    "JobsDep",
    "ReadAuthorized",
    "ServiceState",
    "SettingsDep",
    "StateDep",
    "StoreDep",
    "error_responses",
    "require_read_token",
    "require_token",
    "unprocessable",
]


@dataclass(frozen=True)
class ServiceState:
    """What the routes share: settings, store and job runner (``app.state.service``)."""

    settings: Settings
    store: Store
    jobs: JobRunner
    started_monotonic: float = field(default_factory=time.monotonic)


def get_state(request: Request) -> ServiceState:
    return request.app.state.service


StateDep = Annotated[ServiceState, Depends(get_state)]


def get_settings(state: StateDep) -> Settings:
    return state.settings


def get_store(state: StateDep) -> Store:
    return state.store


def get_jobs(state: StateDep) -> JobRunner:
    return state.jobs


SettingsDep = Annotated[Settings, Depends(get_settings)]
StoreDep = Annotated[Store, Depends(get_store)]
JobsDep = Annotated[JobRunner, Depends(get_jobs)]

# auto_error=False: a missing or non-Bearer header comes through as None and is answered here, with one message.
_bearer = HTTPBearer(
    auto_error=False,
    scheme_name="APIToken",
    description="The service's API token (TELEASSIST_API_TOKEN), or for reads its read-only token "
                "(TELEASSIST_API_READ_TOKEN), as 'Authorization: Bearer <token>'.",
)


def _given_token(credentials: HTTPAuthorizationCredentials | None) -> bytes:
    """The bearer token's bytes; 401 when the header is missing or malformed."""
    if credentials is None or not credentials.credentials or " " in credentials.credentials:
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "missing or malformed Authorization header; send 'Authorization: Bearer <API token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )
    # Header values arrive decoded as latin-1; encoding back gives the bytes that were sent.
    return credentials.credentials.encode("latin-1", errors="replace")


def _authorize(settings: Settings, credentials: HTTPAuthorizationCredentials | None, change: bool) -> None:
    given = _given_token(credentials)
    read = settings.read_token_bytes
    is_write = secrets.compare_digest(given, settings.token_bytes)
    # Compared even when unset (against the write token again), so that the time taken does not say whether one is.
    is_read = secrets.compare_digest(given, read if read is not None else settings.token_bytes) and read is not None
    if is_write or (is_read and not change):
        return
    if is_read:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "the read-only token (TELEASSIST_API_READ_TOKEN) cannot change anything; use the API token",
        )
    raise HTTPException(status.HTTP_403_FORBIDDEN, "wrong API token")


def require_token(
    settings: SettingsDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]
) -> None:
    """Let a change through only with ``Authorization: Bearer <the API token>``.

    Raises
    ------
    HTTPException
        401 when the header is missing or malformed, 403 when the token is wrong or is the read-only token. The
        comparisons take the same time whatever the token (:func:`secrets.compare_digest`).
    """
    _authorize(settings, credentials, change=True)


def require_read_token(
    settings: SettingsDep, credentials: Annotated[HTTPAuthorizationCredentials | None, Security(_bearer)]
) -> None:
    """Let a read through with ``Authorization: Bearer <the API token or the read-only token>``.

    Raises
    ------
    HTTPException
        401 when the header is missing or malformed, 403 when the token is neither.
    """
    _authorize(settings, credentials, change=False)


Authorized = Depends(require_token)
ReadAuthorized = Depends(require_read_token)


def unprocessable(loc: Sequence[str | int], message: str, kind: str = "value_error") -> RequestValidationError:
    """A 422 in FastAPI's own shape, ``{"detail": [{"loc": [...], "msg": ..., "type": ...}]}``."""
    return RequestValidationError([{"loc": tuple(loc), "msg": message, "type": kind}])


def error_responses(*codes: int) -> dict[int | str, dict]:
    """OpenAPI ``responses`` entries for the given non-validation error codes."""
    text = {
        401: "missing or malformed Authorization header",
        403: "wrong API token (or, for a change, the read-only token)",
        404: "not found",
        409: "conflict with the current state",
        413: "request body larger than the limit",
        415: "unsupported Content-Type",
        503: "training queue full or service stopping",
    }
    out: dict[int | str, dict] = {}
    for code in codes:
        if code == 413:
            out[code] = {"description": text[code], "content": {"text/plain": {"schema": {"type": "string"}}}}
        else:
            out[code] = {"description": text[code], "model": ErrorMessage}
    return out


AUTH_RESPONSES = error_responses(401, 403, 413)
READ_AUTH_RESPONSES = error_responses(401, 403)
