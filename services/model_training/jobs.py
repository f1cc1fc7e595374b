"""What a training job is: its hyper-parameters, its checked plan and its state, and how a request becomes a plan.

:func:`plan_training` checks a request against the stored demonstrations; :func:`fit_task_model` is
:func:`teleassist.fit` with the service's metadata. The queue that runs jobs is :mod:`.runner`, their records on
disk :mod:`.job_records`.
"""

from __future__ import annotations

import importlib.metadata
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

from pydantic import Field

from teleassist import training
from teleassist.demonstrations import Demonstration
from teleassist.model_file import TaskModel
from teleassist.spaces import space_from_name

from .schemas import JOB_ID_PATTERN, TrainingJobCreate
from .store import NotFoundError, Store

__all__ = [
    "Job",
    "JobStatus",
    "TrainingParams",
    "TrainingPlan",
    "TrainingRequestError",
    "fit_params",
    "fit_task_model",
    "library_version",
    "plan_training",
    "utc_now",
]

TRAINER = "teleassist model-training"

JobStatus = Literal["queued", "running", "succeeded", "failed"]


def utc_now() -> str:
    """The current time in ISO 8601, UTC, to the second (``2025-01-01T00:00:00Z``)."""
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def library_version() -> str:
    """Version of the installed ``teleassist`` distribution."""
    try:
        return importlib.metadata.version("teleassist")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


# The field annotations below are also the stored record's checks (:mod:`.job_records` reads it with pydantic).
@dataclass(frozen=True)
class TrainingParams:
    """Hyper-parameters of one training, as :func:`teleassist.fit` takes them (see
    :class:`~teleassist_services.model_training.schemas.TrainingJobCreate` for their meaning)."""

    frames: tuple[str, ...]
    input_parts: tuple[str, ...]
    output_parts: tuple[str, ...]
    n_components: int | None = None
    n_components_candidates: tuple[int, ...] = training.DEFAULT_CANDIDATES
    criterion: str = "heldout"
    reg_covar: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = training.DEFAULT_REG_COVAR
    init_params: tuple[str, ...] = training.DEFAULT_INIT_PARAMS
    n_init: int = training.DEFAULT_N_INIT
    max_components: int = training.DEFAULT_MAX_COMPONENTS
    random_state: int = 0
    background_weight: Annotated[float, Field(ge=0.0, lt=1.0)] = training.DEFAULT_BACKGROUND_WEIGHT


def fit_params(params: TrainingParams) -> dict[str, Any]:
    """The keyword arguments of :func:`teleassist.fit` for ``params``."""
    return {
        "frames": params.frames, "inputs": params.input_parts, "outputs": params.output_parts,
        "n_components": params.n_components, "candidates": params.n_components_candidates,
        "criterion": params.criterion, "reg_covar": params.reg_covar, "init_params": params.init_params,
        "n_init": params.n_init, "max_components": params.max_components, "random_state": params.random_state,
        "background_weight": params.background_weight,
    }


def fit_task_model(
    demos: Sequence[Demonstration], params: TrainingParams, model_id: str, version: int,
    demonstrations: Sequence[dict[str, Any]], *, progress: training.ProgressFn | None = None,
    created_at: str | None = None, extra: dict[str, Any] | None = None,
) -> TaskModel:
    """:func:`teleassist.fit` with the service's training metadata (trainer, demonstrations used, time)."""
    meta = {
        "trainer": TRAINER,
        "demonstrations": [dict(d) for d in demonstrations],
        "library_version": library_version(),
        "created_at": created_at if created_at is not None else utc_now(),
        **(extra or {}),
    }
    return training.fit(demos, **fit_params(params), model_id=model_id, version=version, training=meta,
                        progress=progress)


@dataclass(frozen=True)
class TrainingPlan:
    """A checked training request."""

    model_id: str
    demonstration_ids: tuple[str, ...]
    params: TrainingParams
    space: str
    n_samples: int


@dataclass
class Job:
    """A training job. The runner hands out copies (:meth:`JobRunner.get`); only its worker changes the original."""

    id: Annotated[str, Field(pattern=JOB_ID_PATTERN)]
    plan: TrainingPlan
    status: JobStatus = "queued"
    progress: Annotated[float, Field(ge=0.0, le=1.0)] = 0.0
    message: str = "queued"
    model_version: int | None = None
    result: dict[str, Any] | None = None
    created_at: str = field(default_factory=utc_now)
    started_at: str | None = None
    finished_at: str | None = None

    @property
    def model_id(self) -> str:
        return self.plan.model_id


# ---- checking a request -------------------------------------------------------------------------------------------
class TrainingRequestError(ValueError):
    """A training request that cannot be run; ``loc`` is the offending field's path in the body."""

    def __init__(self, loc: tuple[str | int, ...], message: str) -> None:
        super().__init__(message)
        self.loc = loc


def plan_training(store: Store, request: TrainingJobCreate, max_training_samples: int) -> TrainingPlan:
    """Check ``request`` against the stored demonstrations; nothing is stored or queued here.

    Raises
    ------
    TrainingRequestError
        Naming the field: unknown demonstration ids, mixed state spaces, frames missing from a demonstration,
        parts not in the space, too many samples, more components than samples, ``heldout`` with one
        demonstration.
    """
    records = []
    for i, demo_id in enumerate(request.demonstrations):
        try:
            records.append(store.demonstration(demo_id))
        except NotFoundError:
            raise TrainingRequestError(
                ("demonstrations", i),
                f"no demonstration with id {demo_id!r}; upload it first (POST /api/v1/demonstrations) or list the "
                "stored ones (GET /api/v1/demonstrations)",
            ) from None
    first = records[0]
    for i, record in enumerate(records[1:], start=1):
        if record.space != first.space:
            raise TrainingRequestError(
                ("demonstrations", i),
                f"demonstration {record.id} ({record.name!r}) is in state space {record.space!r}, demonstration "
                f"{first.id} ({first.name!r}) in {first.space!r}; one model learns in one state space",
            )
    for j, frame in enumerate(request.frames):
        for record in records:
            if frame not in record.frames:
                raise TrainingRequestError(
                    ("frames", j),
                    f"frame {frame!r} is missing from demonstration {record.id} ({record.name!r}), whose frames "
                    f"are {list(record.frames)}",
                )
    space = first.space
    part_names = space_from_name(space).part_names
    for key in ("input_parts", "output_parts"):
        for k, part in enumerate(getattr(request, key)):
            if part not in part_names:
                raise TrainingRequestError(
                    (key, k), f"{part!r} is not a part of state space {space!r}; its parts are {list(part_names)}"
                )
    n_samples = sum(r.n_samples for r in records)
    if n_samples > max_training_samples:
        raise TrainingRequestError(
            ("demonstrations",),
            f"the demonstrations hold {n_samples} samples together, more than the limit of {max_training_samples}; "
            "train on fewer or shorter demonstrations",
        )
    if request.n_components is not None:
        if request.n_components > n_samples:
            raise TrainingRequestError(
                ("n_components",), f"{request.n_components} components for {n_samples} samples; use fewer components"
            )
    else:
        too_many = [k for k in request.n_components_candidates if k > n_samples]
        if too_many:
            raise TrainingRequestError(
                ("n_components_candidates",), f"candidate {too_many[0]} exceeds the {n_samples} samples"
            )
        if max(request.n_components_candidates) > request.max_components:
            raise TrainingRequestError(
                ("n_components_candidates",),
                f"candidate {max(request.n_components_candidates)} exceeds max_components={request.max_components}",
            )
    given = request.model_dump(include={f.name for f in fields(TrainingParams)})
    given["init_params"] = [request.init_params] if isinstance(request.init_params, str) else request.init_params
    params = TrainingParams(**{k: tuple(v) if isinstance(v, list) else v for k, v in given.items()})
    return TrainingPlan(request.model_id, tuple(request.demonstrations), params, space, n_samples)
