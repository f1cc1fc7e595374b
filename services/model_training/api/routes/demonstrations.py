"""``/api/v1/demonstrations``: upload (JSON, msgpack or CSV), list, fetch and delete demonstrations."""

from __future__ import annotations

import logging
import re
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from starlette.concurrency import run_in_threadpool

from teleassist.demonstration_io import (
    DemonstrationFormatError,
    Limits,
    demonstration_from_csv,
    demonstration_from_json,
    demonstration_from_msgpack,
)
from teleassist.demonstrations import Demonstration

from ...schemas import DEMONSTRATION_ID_PATTERN, DemonstrationDocument, DemonstrationPublic, DemonstrationsPublic
from ...store import DemonstrationRecord, NotFoundError, StoreError
from ..deps import AUTH_RESPONSES, Authorized, SettingsDep, StoreDep, error_responses, unprocessable

logger = logging.getLogger(__name__)

router = APIRouter(prefix="/demonstrations", tags=["demonstrations"])

JSON_TYPES = ("application/json",)
MSGPACK_TYPES = ("application/msgpack", "application/x-msgpack", "application/vnd.msgpack")
CSV_TYPES = ("text/csv",)
SPACE_REGEX = r"^(planar|pose|euclidean-[1-9][0-9]?)$"
_FIELD = re.compile(r"[A-Za-z_][A-Za-z0-9_]{0,63}(\[[^\]]{1,80}\])?")

_document_schema = DemonstrationDocument.model_json_schema()
_CSV_EXAMPLE = (
    "t,x1,x2,angle,surface.x1,surface.x2,surface.angle\n"
    "0.0,0.1,0.5,-1.2,0.0,0.0,0.0\n"
    "0.01,0.1,0.49,-1.25,0.0,0.0,0.0\n"
)
_UPLOAD_BODY = {
    "requestBody": {
        "required": True,
        "description": (
            "A demonstration document as JSON or msgpack (the same map; in msgpack an array may also be "
            "{shape, dtype: '<f8', data: bin}), or a CSV table with a header row (t, the state columns of the "
            "space and '<frame>.<column>' per frame) with the query parameters space and name."
        ),
        "content": {
            "application/json": {"schema": _document_schema},
            "application/msgpack": {"schema": _document_schema},
            "text/csv": {"schema": {"type": "string"}, "example": _CSV_EXAMPLE},
        },
    }
}

DemonstrationIdPath = Annotated[str, Path(pattern=DEMONSTRATION_ID_PATTERN, description="32 hex digits")]


def _public(record: DemonstrationRecord) -> DemonstrationPublic:
    return DemonstrationPublic(
        id=record.id,
        name=record.name,
        space=record.space,
        n_samples=record.n_samples,
        frames=list(record.frames),
        duration_s=record.duration_s,
    )


def _field_of(message: str) -> str | None:
    """The field a library error message starts with (``"X: expected ..."`` gives ``"X"``)."""
    head, sep, _ = message.partition(":")
    return head if sep and _FIELD.fullmatch(head) else None


def _parse(media_type: str, body: bytes, space: str | None, name: str | None, limits: Limits) -> Demonstration:
    if media_type in CSV_TYPES:
        if space is None:
            raise unprocessable(("query", "space"), "a CSV upload needs the query parameter space "
                                "('planar', 'pose' or 'euclidean-<n>'); the table does not say it")
        return demonstration_from_csv(body, space, name or "", limits)
    for key, value in (("space", space), ("name", name)):
        if value is not None:
            raise unprocessable(("query", key), f"the query parameter {key} is only for CSV uploads; a JSON or "
                                "msgpack document holds its own space and name")
    if media_type in JSON_TYPES:
        return demonstration_from_json(body, limits)
    return demonstration_from_msgpack(body, limits)


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    openapi_extra=_UPLOAD_BODY,
    responses={**AUTH_RESPONSES, **error_responses(415)},
    summary="Upload a demonstration",
)
async def upload_demonstration(
    request: Request,
    store: StoreDep,
    settings: SettingsDep,
    space: Annotated[str | None, Query(pattern=SPACE_REGEX, description="state space of a CSV table")] = None,
    name: Annotated[str | None, Query(max_length=256, description="name of a CSV demonstration")] = None,
) -> DemonstrationPublic:
    """Validate and store a demonstration; nothing is stored if anything is wrong (422 naming the field)."""
    content_type = request.headers.get("content-type", "")
    media_type, _, params = content_type.partition(";")
    media_type = media_type.strip().lower()
    if media_type not in JSON_TYPES + MSGPACK_TYPES + CSV_TYPES:
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"Content-Type {content_type!r} is not supported; send application/json, application/msgpack or "
            "text/csv (with ?space=...&name=...)",
        )
    charset = next((p.split("=", 1)[1].strip().strip('"').lower() for p in params.split(";") if
                    p.strip().lower().startswith("charset=")), "utf-8")
    if charset not in ("utf-8", "utf8"):
        raise HTTPException(status.HTTP_415_UNSUPPORTED_MEDIA_TYPE, f"charset {charset!r}: only UTF-8 is accepted")
    body = await request.body()  # beyond max_body_size this raises and the client gets 413
    limits = Limits(max_bytes=settings.max_body_size)
    try:
        demo = await run_in_threadpool(_parse, media_type, body, space, name, limits)
    except DemonstrationFormatError as exc:
        message = str(exc)
        field = _field_of(message)
        raise unprocessable(("body", field) if field else ("body",), message) from None
    record = await run_in_threadpool(store.add_demonstration, demo)
    return _public(record)


@router.get("", summary="List the stored demonstrations")
def list_demonstrations(store: StoreDep) -> DemonstrationsPublic:
    data = [_public(r) for r in store.demonstrations()]
    return DemonstrationsPublic(data=data, count=len(data))


@router.get(
    "/{demonstration_id}",
    response_class=Response,
    responses={
        200: {"description": "the stored document", "model": DemonstrationDocument},
        **error_responses(404),
    },
    summary="Fetch a demonstration document",
)
def get_demonstration(demonstration_id: DemonstrationIdPath, store: StoreDep) -> Response:
    """The stored document (JSON, arrays as nested lists; states canonical: wrapped angles, ``w >= 0``)."""
    try:
        data = store.demonstration_document(demonstration_id)
    except NotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    except StoreError as exc:  # the file changed on disk since it was validated: never served
        logger.error("%s", exc)
        raise HTTPException(status.HTTP_500_INTERNAL_SERVER_ERROR, str(exc)) from None
    return Response(content=data, media_type="application/json")


@router.delete(
    "/{demonstration_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses={**AUTH_RESPONSES, **error_responses(404)},
    summary="Delete a demonstration",
)
def delete_demonstration(demonstration_id: DemonstrationIdPath, store: StoreDep) -> Response:
    try:
        store.delete_demonstration(demonstration_id)
    except NotFoundError as exc:
        raise HTTPException(status.HTTP_404_NOT_FOUND, str(exc)) from None
    return Response(status_code=status.HTTP_204_NO_CONTENT)
