"""Training-job records on disk, so that a job's outcome outlives a restart of the service.

One JSON document per job, ``<data_dir>/training-jobs/<job id>.json``, written atomically when the job is queued,
starts and finishes, and read back with pydantic at start-up: a job still queued or running comes back failed, a
file that is not a valid record is skipped with a warning. The format is in docs/rest.md.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Literal

from pydantic import ConfigDict, TypeAdapter, ValidationError, with_config

from teleassist.model_file import write_atomically

from .jobs import Job, utc_now

logger = logging.getLogger(__name__)

FORMAT = "teleassist-training-job"
FORMAT_VERSION = 2
RESTARTED = "the service restarted before the job finished"


class RecordError(ValueError):
    """A file that is not a valid training-job record; the message says why."""


@with_config(ConfigDict(strict=True, extra="forbid"))
@dataclass
class _Record(Job):
    """The stored document: a :class:`Job` and the format's name and version."""

    format: Literal["teleassist-training-job"] = field(kw_only=True)
    format_version: Literal[2] = field(kw_only=True)


_RECORD = TypeAdapter(_Record)
_JOB_FIELDS = [f.name for f in fields(Job)]


def job_document(job: Job) -> bytes:
    """The record of ``job`` as JSON."""
    record = _Record(**{name: getattr(job, name) for name in _JOB_FIELDS}, format=FORMAT, format_version=FORMAT_VERSION)
    return _RECORD.dump_json(record)


def job_from_document(data: bytes) -> Job:
    """Parse and check a record; raises :class:`RecordError` naming the field."""
    try:
        record = _RECORD.validate_json(data)
    except ValidationError as exc:
        errors = exc.errors(include_url=False, include_input=False)
        if any(e["type"] == "json_invalid" for e in errors):
            raise RecordError(f"not JSON: {errors[0]['msg']}") from None
        if any(e["loc"][:1] in (("format",), ("format_version",)) for e in errors):
            raise RecordError(f"not a {FORMAT} record of version {FORMAT_VERSION}") from None
        where = [".".join(map(str, e["loc"])) for e in errors]
        raise RecordError("; ".join(f"field {w!r}: {e['msg']}" if w else e["msg"] for w, e in zip(where, errors,
                                                                                             strict=True))) from None
    return Job(**{name: getattr(record, name) for name in _JOB_FIELDS})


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
