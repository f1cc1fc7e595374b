"""Training-job records on disk, so that a job's outcome outlives a restart of the service.

One JSON document per job, ``<data_dir>/training-jobs/<job id>.json``, written atomically (temporary file,
``fsync``, ``os.replace``) when the job is queued, starts and finishes; progress in between lives in memory only.
At start-up the records are read back: a job that was queued or running when the service stopped is recorded as
failed ("the service restarted before the job finished"), since its worker is gone; a file that is not a valid
record is logged and skipped, never fatal. Records of jobs the runner forgets (beyond ``max_kept`` finished ones)
are deleted.

Document (``format`` ``teleassist-training-job``, ``format_version`` 2)::

    {"format": "teleassist-training-job", "format_version": 2, "id": "<32 hex>",
     "status": "queued|running|succeeded|failed", "progress": 0..1, "message": str,
     "model_version": int|null, "result": object|null,
     "created_at": str, "started_at": str|null, "finished_at": str|null,
     "plan": {"model_id": str, "demonstration_ids": [str], "space": str, "n_samples": int,
              "params": {"frames": [str], "input_parts": [str], "output_parts": [str],
                         "n_components": int|null, "n_components_candidates": [int], "criterion": str,
                         "reg_covar": float, "init_params": [str], "n_init": int,
                         "max_components": int, "random_state": int,
                         "background_weight": float}}}
"""

from __future__ import annotations

import contextlib
import json
import logging
import math
import re
from dataclasses import asdict
from pathlib import Path
from typing import Any

from teleassist.model_file import write_atomically

from .jobs import Job, TrainingParams, TrainingPlan, utc_now

logger = logging.getLogger(__name__)

FORMAT = "teleassist-training-job"
FORMAT_VERSION = 2
STATUSES = ("queued", "running", "succeeded", "failed")
RESTARTED = "the service restarted before the job finished"
_JOB_ID = re.compile(r"[0-9a-f]{32}")


class RecordError(ValueError):
    """A file that is not a valid training-job record; the message says why."""


def job_document(job: Job) -> bytes:
    """The record of ``job`` (see the module docstring)."""
    plan = job.plan
    document = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "id": job.id, "status": job.status,
        "progress": job.progress, "message": job.message, "model_version": job.model_version,
        "result": job.result, "created_at": job.created_at, "started_at": job.started_at,
        "finished_at": job.finished_at,
        "plan": {"model_id": plan.model_id, "demonstration_ids": list(plan.demonstration_ids), "space": plan.space,
                 "n_samples": plan.n_samples, "params": asdict(plan.params)},
    }
    return json.dumps(document, allow_nan=False, sort_keys=True).encode()


def _field(mapping: dict[str, Any], name: str, kinds: tuple[type, ...], *, optional: bool = False) -> Any:
    if name not in mapping:
        raise RecordError(f"missing field {name!r}")
    value = mapping[name]
    if value is None and optional:
        return None
    if (isinstance(value, bool) and bool not in kinds) or not isinstance(value, kinds):
        raise RecordError(f"field {name!r} must be {' or '.join(k.__name__ for k in kinds)}, got {value!r}")
    return value


def _strings(mapping: dict[str, Any], name: str) -> tuple[str, ...]:
    values = _field(mapping, name, (list,))
    if not all(isinstance(v, str) for v in values):
        raise RecordError(f"field {name!r} must be a list of strings")
    return tuple(values)


def job_from_document(data: bytes) -> Job:
    """Parse and check a record; raises :class:`RecordError` naming the field."""
    try:
        document = json.loads(data)
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise RecordError(f"not JSON: {exc}") from None
    if not isinstance(document, dict):
        raise RecordError("the record must be a JSON object")
    if document.get("format") != FORMAT or document.get("format_version") != FORMAT_VERSION:
        raise RecordError(f"not a {FORMAT} record of version {FORMAT_VERSION}")
    job_id = _field(document, "id", (str,))
    if not _JOB_ID.fullmatch(job_id):
        raise RecordError(f"field 'id' must be 32 lowercase hex digits, got {job_id!r}")
    status = _field(document, "status", (str,))
    if status not in STATUSES:
        raise RecordError(f"field 'status' must be one of {list(STATUSES)}, got {status!r}")
    progress = float(_field(document, "progress", (int, float)))
    if not 0.0 <= progress <= 1.0:
        raise RecordError(f"field 'progress' must be in [0, 1], got {progress}")
    plan = _field(document, "plan", (dict,))
    params = _field(plan, "params", (dict,))
    n_components = _field(params, "n_components", (int,), optional=True)
    candidates = _field(params, "n_components_candidates", (list,))
    if not all(isinstance(k, int) and not isinstance(k, bool) for k in candidates):
        raise RecordError("field 'n_components_candidates' must be a list of integers")
    reg_covar = float(_field(params, "reg_covar", (int, float)))
    background_weight = float(_field(params, "background_weight", (int, float)))
    if not (math.isfinite(reg_covar) and 0.0 <= background_weight < 1.0):
        raise RecordError("fields 'reg_covar' and 'background_weight' must be finite, the weight in [0, 1)")
    result = _field(document, "result", (dict,), optional=True)
    return Job(
        id=job_id,
        plan=TrainingPlan(
            model_id=_field(plan, "model_id", (str,)),
            demonstration_ids=_strings(plan, "demonstration_ids"),
            params=TrainingParams(
                frames=_strings(params, "frames"), input_parts=_strings(params, "input_parts"),
                output_parts=_strings(params, "output_parts"), n_components=n_components,
                n_components_candidates=tuple(candidates), criterion=_field(params, "criterion", (str,)),
                reg_covar=reg_covar, init_params=_strings(params, "init_params"),
                n_init=_field(params, "n_init", (int,)), max_components=_field(params, "max_components", (int,)),
                random_state=_field(params, "random_state", (int,)),
                background_weight=background_weight,
            ),
            space=_field(plan, "space", (str,)),
            n_samples=_field(plan, "n_samples", (int,)),
        ),
        status=status,
        progress=progress,
        message=_field(document, "message", (str,)),
        model_version=_field(document, "model_version", (int,), optional=True),
        result=result,
        created_at=_field(document, "created_at", (str,)),
        started_at=_field(document, "started_at", (str,), optional=True),
        finished_at=_field(document, "finished_at", (str,), optional=True),
    )


class JobRecords:
    """The record files of one directory.

    Parameters
    ----------
    directory : path
        Created if missing.
    """

    def __init__(self, directory: str | Path) -> None:
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)

    def path(self, job_id: str) -> Path:
        return self.directory / f"{job_id}.json"

    def write(self, job: Job) -> None:
        """Record ``job`` (atomically); a failed write is logged, the job goes on."""
        try:
            write_atomically(self.path(job.id), job_document(job))
        except (OSError, ValueError) as exc:
            logger.warning("could not record training job %s: %s", job.id, exc)

    def delete(self, job_id: str) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path(job_id).unlink()

    def load(self) -> list[Job]:
        """Every valid record, oldest first; unfinished jobs come back failed (and are recorded so)."""
        jobs = []
        for path in sorted(self.directory.glob("*.json")):
            try:
                job = job_from_document(path.read_bytes())
                if path.stem != job.id:
                    raise RecordError(f"the file name does not match the job id {job.id!r}")
            except (OSError, RecordError) as exc:
                logger.warning("skipping training-job record %s: %s", path, exc)
                continue
            if job.status in ("queued", "running"):
                job.status, job.message, job.finished_at = "failed", RESTARTED, utc_now()
                self.write(job)
            jobs.append(job)
        jobs.sort(key=lambda job: job.created_at)
        return jobs
