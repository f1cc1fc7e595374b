"""``/api/v1/training-jobs``: queue a training, and follow it."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Response, status

from ...jobs import Job, TrainingRequestError, plan_training
from ...runner import QueueFullError
from ...schemas import (
    JOB_ID_PATTERN,
    TrainingJobAccepted,
    TrainingJobCreate,
    TrainingJobPublic,
    TrainingResultPublic,
)
from ..deps import AUTH_RESPONSES, Authorized, JobsDep, SettingsDep, StoreDep, error_responses, unprocessable

router = APIRouter(prefix="/training-jobs", tags=["training"])

JobIdPath = Annotated[str, Path(pattern=JOB_ID_PATTERN, description="32 hex digits")]


def _public(job: Job) -> TrainingJobPublic:
    return TrainingJobPublic(
        id=job.id,
        status=job.status,
        progress=job.progress,
        message=job.message,
        model_id=job.model_id,
        model_version=job.model_version,
        result=None if job.result is None else TrainingResultPublic(**job.result),
        created_at=job.created_at,
        started_at=job.started_at,
        finished_at=job.finished_at,
    )


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    dependencies=[Authorized],
    responses={**AUTH_RESPONSES, **error_responses(503)},
    summary="Train a new version of a task model",
)
def create_training_job(
    body: TrainingJobCreate, response: Response, store: StoreDep, jobs: JobsDep, settings: SettingsDep
) -> TrainingJobAccepted:
    """Check the request against the stored demonstrations and queue it; poll the job for the outcome.

    The model gets version = its latest version + 1 once the job succeeds.
    """
    try:
        plan = plan_training(store, body, settings.max_training_samples)
    except TrainingRequestError as exc:
        raise unprocessable(("body", *exc.loc), str(exc)) from None
    try:
        job = jobs.submit(plan)
    except QueueFullError as exc:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, str(exc), headers={"Retry-After": "10"}) from None
    response.headers["Location"] = f"/api/v1/training-jobs/{job.id}"
    return TrainingJobAccepted(id=job.id, status=job.status)


@router.get("/{job_id}", responses=error_responses(404), summary="Status of a training job")
def get_training_job(job_id: JobIdPath, jobs: JobsDep) -> TrainingJobPublic:
    return _public(jobs.get(job_id))
