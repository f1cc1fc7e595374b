"""The FastAPI application of the model-training service: OpenAPI at ``/openapi.json``, Swagger UI at ``/docs``
and ReDoc at ``/redoc``, their assets served locally (``fastapi-offline``), so the docs work offline.
"""

from __future__ import annotations

from collections.abc import Awaitable, Callable

from fastapi import APIRouter, FastAPI, Request, status
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline

from ..config import Settings
from ..jobs import library_version
from ..runner import JobRunner
from ..store import ConflictError, NotFoundError, Store
from .deps import READ_AUTH_RESPONSES, ReadAuthorized, ServiceState
from .routes import demonstrations, health, jobs, models, robots

__all__ = ["API_PREFIX", "create_app"]

API_PREFIX = "/api/v1"

DESCRIPTION = """
Demonstrations in, task models out: upload demonstrations (JSON, msgpack or CSV), train TP-GMM task models from
them in the background, and choose which model assists which robot namespace. Every change of an active model is
announced on Zenoh (`ActiveModel` on `teleassist/<namespace>/model/active`).

Every endpoint but the health check needs `Authorization: Bearer <token>`: reads (GET) take the read-only token
(`TELEASSIST_API_READ_TOKEN`, if one is set) or the API token; changes (POST, PUT, DELETE) take the API token
(`TELEASSIST_API_TOKEN`) only. Units: s, m, rad; quaternions
`(w, x, y, z)`.
"""


async def _validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
    """422 with ``loc``, ``msg`` and ``type`` of each error, as FastAPI's own handler, without ``input``.

    FastAPI's handler echoes the offending input: a NaN in it cannot be written as JSON (a 500 instead of a
    422), and a rejected body of megabytes would be sent back whole.
    """
    errors = [{"loc": list(e.get("loc", ())), "msg": str(e.get("msg", "")), "type": str(e.get("type", ""))}
              for e in exc.errors()]
    return JSONResponse(status_code=status.HTTP_422_UNPROCESSABLE_CONTENT, content={"detail": jsonable_encoder(errors)})


def _store_error(status_code: int) -> Callable[[Request, Exception], Awaitable[JSONResponse]]:
    """A handler answering ``status_code`` with the store's message: 404 for NotFoundError, 409 for ConflictError."""

    async def handler(request: Request, exc: Exception) -> JSONResponse:
        return JSONResponse(status_code=status_code, content={"detail": str(exc)})

    return handler


def create_app(settings: Settings, store: Store, jobs_runner: JobRunner) -> FastAPI:
    """Build the application around a loaded store and a (started) job runner.

    Parameters
    ----------
    settings : Settings
        ``max_body_size`` (413 beyond it) and the API token are taken from here.
    store : Store
    jobs_runner : JobRunner

    Returns
    -------
    app : FastAPI
    """
    app = FastAPIOffline(  # /docs and /redoc with their assets served from the package, no CDN
        title="teleassist model-training",
        version=library_version(),
        description=DESCRIPTION,
        swagger_ui_parameters={"validatorUrl": None},  # no badge from Swagger's online validator
        max_body_size=settings.max_body_size,
    )
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(NotFoundError, _store_error(status.HTTP_404_NOT_FOUND))
    app.add_exception_handler(ConflictError, _store_error(status.HTTP_409_CONFLICT))
    app.state.service = ServiceState(settings=settings, store=store, jobs=jobs_runner)
    api = APIRouter(prefix=API_PREFIX)
    for module in (demonstrations, jobs, models, robots):
        # Every route reads or changes stored data: a token for all (changes check theirs on top).
        api.include_router(module.router, dependencies=[ReadAuthorized], responses=READ_AUTH_RESPONSES)
    api.include_router(health.router)
    app.include_router(api)
    # The usual root path for container health checks; the same handler, not in the schema twice.
    app.add_api_route("/healthz", health.healthz, methods=["GET"], include_in_schema=False)
    return app
