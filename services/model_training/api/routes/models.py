"""``/api/v1/models``: the stored task models and their versions."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response, status

from ...schemas import MAX_VERSION, MODEL_ID_REGEX, ModelPublic, ModelsPublic, TaskModelDocument
from ...store import ModelRecord, NotFoundError, StoreError
from ..deps import AUTH_RESPONSES, Authorized, StoreDep, error_responses

router = APIRouter(prefix="/models", tags=["models"])

ModelIdPath = Annotated[str, Path(pattern=MODEL_ID_REGEX, description="model id")]
VersionPath = Annotated[int, Path(ge=1, le=MAX_VERSION, description="version, from 1")]

_DOCUMENT = {200: {"description": "the model file (docs/model-format.md)", "model": TaskModelDocument}}


def _public(record: ModelRecord, versions: list[int]) -> ModelPublic:
    model = record.model
    return ModelPublic(
        model_id=model.model_id,
        version=model.version,
        versions=versions,
        sha256=record.sha256,
        space=model.space.name,
        frames=list(model.frame_names),
        input_parts=list(model.input_parts),
        output_parts=list(model.output_parts),
        n_components=model.n_components,
        created_at=record.created_at,
    )


def _document(record: ModelRecord) -> Response:
    return Response(content=record.document, media_type="application/json")


@router.get("", summary="List the stored models (latest versions)")
def list_models(store: StoreDep) -> ModelsPublic:
    data = []
    for model_id in store.model_ids():
        try:
            data.append(_public(store.model(model_id), store.versions(model_id)))
        except NotFoundError:  # deleted meanwhile
            continue
    return ModelsPublic(data=data, count=len(data))


@router.get(
    "/{model_id}",
    response_class=Response,
    responses={**_DOCUMENT, **error_responses(404)},
    summary="The latest version of a model, as its file",
)
def get_model(model_id: ModelIdPath, store: StoreDep) -> Response:
    return _document(store.model(model_id))


@router.get(
    "/{model_id}/versions/{version}",
    response_class=Response,
    responses={**_DOCUMENT, **error_responses(404)},
    summary="One version of a model, as its file",
)
def get_model_version(model_id: ModelIdPath, version: VersionPath, store: StoreDep) -> Response:
    return _document(store.model(model_id, version))


@router.delete(
    "/{model_id}",
    status_code=status.HTTP_204_NO_CONTENT,
    dependencies=[Authorized],
    responses={**AUTH_RESPONSES, **error_responses(404, 409)},
    summary="Delete every version of a model (refused while it is active)",
)
def delete_model(model_id: ModelIdPath, store: StoreDep) -> Response:
    store.delete_model(model_id)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.get(
    "/{model_id}/versions/{version}/plot.png",
    response_class=Response,
    responses={200: {"content": {"image/png": {}}, "description": "the figure"}, **error_responses(404)},
    summary="A figure of one version over its demonstrations: its Gaussians in every task frame, its authority "
    "along the data",
)
def get_model_plot(model_id: ModelIdPath, version: VersionPath, store: StoreDep) -> Response:
    from ...plot import model_png  # matplotlib: imported on the first figure, not at start-up

    model = store.model(model_id, version).model
    ids = [d.get("id") for d in model.training.get("demonstrations", []) if isinstance(d, dict)]
    demos = []
    for demo_id in ids:
        if not isinstance(demo_id, str):
            continue  # a model trained outside the service (the shipped ones) names no stored demonstration
        try:
            demos.extend(store.load_demonstrations([demo_id]))
        except StoreError:
            continue  # deleted or damaged since: drawn without it
    return Response(content=model_png(model, demos), media_type="image/png")
