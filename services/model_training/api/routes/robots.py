"""``/api/v1/robots/{namespace}/active-model``: which model assists which robot.

Every change is announced on Zenoh (``ActiveModel`` on the namespace's ``model/active`` key) by the store's
listener that the service registers; see ``services/model_training/service.py``.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response, status

from ...schemas import NAMESPACE_REGEX, ActiveModelPublic, ActiveModelUpdate
from ...store import ModelRecord, NotFoundError
from ..deps import AUTH_RESPONSES, Authorized, StoreDep, unprocessable

router = APIRouter(prefix="/robots", tags=["robots"])

NamespacePath = Annotated[str, Path(pattern=NAMESPACE_REGEX, description="robot namespace, e.g. 'default'")]


def _public(namespace: str, record: ModelRecord | None) -> ActiveModelPublic:
    if record is None:
        return ActiveModelPublic(namespace=namespace, model_id=None, version=None, sha256=None)
    return ActiveModelPublic(namespace=namespace, model_id=record.model_id, version=record.version,
                             sha256=record.sha256)


@router.get("/{namespace}/active-model", summary="The active model of a robot namespace")
def get_active_model(namespace: NamespacePath, store: StoreDep) -> ActiveModelPublic:
    """All fields but the namespace are null when no model is active (the fusion passes the operator through)."""
    return _public(namespace, store.active(namespace))


@router.put(
    "/{namespace}/active-model",
    dependencies=[Authorized],
    responses=AUTH_RESPONSES,
    summary="Switch the active model of a robot namespace",
)
def put_active_model(namespace: NamespacePath, body: ActiveModelUpdate, store: StoreDep) -> ActiveModelPublic:
    """Activate a stored model (``version`` null: its latest version now; later trainings do not change it)."""
    try:
        versions = store.versions(body.model_id)
    except NotFoundError:
        raise unprocessable(("body", "model_id"), f"no model with id {body.model_id!r}; list them with "
                            "GET /api/v1/models") from None
    if body.version is not None and body.version not in versions:
        raise unprocessable(("body", "version"), f"model {body.model_id!r} has no version {body.version}; it has "
                            f"{versions}")
    try:
        record = store.set_active(namespace, body.model_id, body.version)
    except NotFoundError as exc:  # deleted meanwhile
        raise unprocessable(("body", "model_id"), str(exc)) from None
    return _public(namespace, record)


@router.delete(
    "/{namespace}/active-model",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses=AUTH_RESPONSES,
    summary="Clear the active model of a robot namespace",
)
def delete_active_model(namespace: NamespacePath, store: StoreDep) -> Response:
    """Afterwards the fusion of that namespace passes the operator's commands through."""
    store.clear_active(namespace)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
