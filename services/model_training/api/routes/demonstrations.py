"""``/api/v1/demonstrations``: upload (JSON, msgpack or CSV), list, fetch and delete demonstrations.

``/api/v1/demonstrations/files`` takes one file as ``multipart/form-data``: a demonstration document or table,
or a ROS recording (.bag, .mcap, .db3) with its topic mapping as form fields (docs/rest.md, docs/ros2.md).
"""

from __future__ import annotations

import logging
import re
import shutil
import tempfile
from pathlib import Path as FilePath
from pathlib import PurePosixPath
from typing import IO, Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import UploadFile

from teleassist.demonstration_io import (
    DemonstrationFormatError,
    Limits,
    demonstration_from_csv,
    demonstration_from_json,
    demonstration_from_msgpack,
)
from teleassist.demonstrations import Demonstration, check_frame_name
from teleassist.recordings import RecordingError, demonstrations_from_recording

from ...schemas import (
    DEMONSTRATION_ID_PATTERN,
    DemonstrationDocument,
    DemonstrationFileForm,
    DemonstrationPublic,
    DemonstrationsPublic,
    ErrorMessage,
)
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
            "text/csv (with ?space=...&name=...), or POST a file as multipart/form-data to "
            "/api/v1/demonstrations/files",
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


# ---- multipart/form-data: one file ---------------------------------------------------------------------------------
#: Recording kinds by suffix, with the first bytes that identify them when the file name does not say.
RECORDING_MAGIC = {".bag": b"#ROSBAG V2.0\n", ".mcap": b"\x89MCAP0\r\n", ".db3": b"SQLite format 3\x00"}
_FRAME_FIELD = "frame."
_FILE_FORM = DemonstrationFileForm.model_json_schema()
_FILE_FORM["properties"] = {
    "file": {"type": "string", "format": "binary", "description": "a .json, .msgpack or .csv demonstration, or a "
             "ROS 1 .bag, an MCAP file (.mcap, plain or a rosbag2 bag's storage file) or a rosbag2 .db3 file"},
    **_FILE_FORM["properties"],
}
_FILE_FORM["required"] = ["file"]
_FILE_FORM["patternProperties"] = {r"^frame\.[A-Za-z0-9_-]{1,64}$": {
    "type": "string", "description": "recording: a task frame's topic or tf frame, e.g. frame.surface=/surface_pose"}}
_FILE_BODY = {
    "requestBody": {
        "required": True,
        "description": "One file (field 'file'), as a browser's file input sends it, and the fields its kind takes.",
        "content": {"multipart/form-data": {"schema": _FILE_FORM}},
    }
}
_VALIDATION_RESPONSE = {"description": "Validation Error", "content": {
    "application/json": {"schema": {"$ref": "#/components/schemas/HTTPValidationError"}}}}


def _file_kind(upload: UploadFile, head: bytes) -> str:
    """'json', 'msgpack', 'csv' or a recording suffix, from the file name, its content type or its first bytes."""
    suffix = PurePosixPath(upload.filename or "").suffix.lower()
    media_type = (upload.content_type or "").partition(";")[0].strip().lower()
    for kind, magic in RECORDING_MAGIC.items():
        if suffix == kind or head.startswith(magic):
            return kind
    for kind, types in (("json", JSON_TYPES), ("msgpack", MSGPACK_TYPES), ("csv", CSV_TYPES)):
        if suffix == f".{kind}" or media_type in types:
            return kind
    raise HTTPException(
        status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
        f"file {upload.filename!r} ({upload.content_type}): not a demonstration (.json, .msgpack, .csv) or a "
        f"recording ({', '.join(RECORDING_MAGIC)})")


def _refuse_fields(given: list[str], allowed: set[str], kind: str) -> None:
    extra = [name for name in given if name not in allowed]
    if extra:
        raise unprocessable(("body", extra[0]), f"a {kind} file takes {sorted(allowed) or 'no other fields'}; "
                            f"got {extra}")


def _from_document(kind: str, data: bytes, form: DemonstrationFileForm, limits: Limits) -> list[Demonstration]:
    if kind == "csv":
        if form.space is None:
            raise unprocessable(("body", "space"), "a CSV file needs the field space ('planar', 'pose' or "
                                "'euclidean-<n>'); the table does not say it")
        return [demonstration_from_csv(data, form.space, form.name or "", limits)]
    return [(demonstration_from_json if kind == "json" else demonstration_from_msgpack)(data, limits)]


def _from_recording(file: IO[bytes], filename: str, suffix: str, frames: dict[str, str],
                    form: DemonstrationFileForm) -> list[Demonstration]:
    """Copy the upload to a temporary folder (the readers take paths), read it there, remove it."""
    name = re.sub(r"[^A-Za-z0-9._-]", "_", PurePosixPath(filename.replace("\\", "/")).name)[-128:].lstrip(".")
    name = name if name.lower().endswith(suffix) else f"{name or 'recording'}{suffix}"
    with tempfile.TemporaryDirectory(prefix="teleassist-upload-") as folder:
        path = FilePath(folder) / name
        with path.open("wb") as out:
            shutil.copyfileobj(file, out, 1 << 20)
        try:
            return demonstrations_from_recording(path, frames=frames, **form.model_dump(exclude_unset=True))
        except RecordingError as exc:  # named as uploaded, not by the temporary folder
            raise RecordingError(str(exc).replace(f"{folder}/", "")) from None


@router.post(
    "/files",
    status_code=status.HTTP_201_CREATED,
    dependencies=[Authorized],
    openapi_extra=_FILE_BODY,
    responses={**AUTH_RESPONSES, **error_responses(415), 400: {"description": "malformed multipart body",
               "model": ErrorMessage}, 422: _VALIDATION_RESPONSE},
    summary="Upload a file: a demonstration or a ROS recording",
)
async def upload_demonstration_file(request: Request, store: StoreDep, settings: SettingsDep) -> DemonstrationsPublic:
    """Store every demonstration of one file: 201 with them all, or nothing (422 naming the field, topic or frame)."""
    media_type = request.headers.get("content-type", "").partition(";")[0].strip().lower()
    if media_type != "multipart/form-data":
        raise HTTPException(
            status.HTTP_415_UNSUPPORTED_MEDIA_TYPE,
            f"Content-Type {media_type!r}: send multipart/form-data with the file in the field 'file'")
    # Beyond max_body_size reading the body raises and the client gets 413; files spool to disk beyond 1 MiB.
    async with request.form(max_files=1, max_fields=64, max_part_size=64 * 1024) as fields:
        upload = fields.get("file")
        if not isinstance(upload, UploadFile):
            raise unprocessable(("body", "file"), "expected a file in the field 'file'")
        values = {k: v for k, v in fields.multi_items() if k != "file"}
        frames = {k[len(_FRAME_FIELD):]: v for k, v in values.items() if k.startswith(_FRAME_FIELD)}
        for frame in frames:
            try:
                check_frame_name(frame, _FRAME_FIELD + frame)
            except ValueError as exc:
                raise unprocessable(("body", _FRAME_FIELD + frame), str(exc)) from None
        try:
            form = DemonstrationFileForm.model_validate({k: v for k, v in values.items()
                                                         if not k.startswith(_FRAME_FIELD)})
        except ValidationError as exc:
            raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]) from None
        kind = _file_kind(upload, await upload.read(16))
        await upload.seek(0)
        try:
            if kind in RECORDING_MAGIC:
                demos = await run_in_threadpool(_from_recording, upload.file, upload.filename or "", kind, frames,
                                                form)
            else:
                _refuse_fields(sorted(values), {"space", "name"} if kind == "csv" else set(), kind)
                data = await upload.read()  # no larger than max_body_size
                demos = await run_in_threadpool(_from_document, kind, data, form,
                                                Limits(max_bytes=settings.max_body_size))
        except (DemonstrationFormatError, RecordingError) as exc:
            message = str(exc)
            field = _field_of(message)
            field = re.sub(r"^frames\['(.*)'\]$", rf"{_FRAME_FIELD}\1", field) if field else "file"
            raise unprocessable(("body", field), message) from None
    records = [await run_in_threadpool(store.add_demonstration, demo) for demo in demos]
    return DemonstrationsPublic(data=[_public(r) for r in records], count=len(records))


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
    store.delete_demonstration(demonstration_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
