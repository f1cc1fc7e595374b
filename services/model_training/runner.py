"""The training queue: jobs run one at a time, in submission order, in one worker thread off the event loop.

A job's progress lives in memory; its record (:mod:`.job_records`) is written when it is queued, starts and
finishes. :meth:`JobRunner.stop` abandons the running fit at its next progress report and fails the queued jobs.
"""

from __future__ import annotations

import contextlib
import logging
import queue
import threading
import uuid
from collections import OrderedDict
from dataclasses import replace
from typing import Any

from .job_records import JobRecords
from .jobs import Job, TrainingPlan, fit_task_model, utc_now
from .store import NotFoundError, Store

__all__ = ["JobRunner", "QueueFullError"]

logger = logging.getLogger(__name__)


class QueueFullError(RuntimeError):
    """Too many jobs are waiting."""


class _StoppedError(Exception):
    """Raised through a fit's progress callback when the runner stops."""


class JobRunner:
    """Runs training jobs one at a time in a worker thread.

    Parameters
    ----------
    store : Store
        Where demonstrations are read and models written.
    max_queued : int, default=16
        Jobs waiting at most; :meth:`submit` raises :class:`QueueFullError` beyond.
    max_kept : int, default=256
        Finished jobs remembered (the oldest are forgotten first).
    records : JobRecords, optional
        Where jobs are recorded when queued, started and finished, and read back from at construction (jobs of an
        earlier run, the unfinished ones as failed): without it, jobs are forgotten when the process ends.
    """

    def __init__(
        self, store: Store, *, max_queued: int = 16, max_kept: int = 256, records: JobRecords | None = None
    ) -> None:
        self.store = store
        self.max_queued = max_queued
        self.max_kept = max_kept
        self.records = records
        self._lock = threading.Lock()
        self._jobs: OrderedDict[str, Job] = OrderedDict()
        self._queue: queue.Queue[Job | None] = queue.Queue()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._counts = {"submitted": 0, "succeeded": 0, "failed": 0}
        if records is not None:
            for job in records.load():
                self._jobs[job.id] = job
            with self._lock:
                self._prune()

    def start(self) -> JobRunner:
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="model-training-worker", daemon=True)
            self._thread.start()
        return self

    def stop(self, timeout_s: float = 10.0) -> bool:
        """Stop the worker: the running fit is abandoned at its next progress report, queued jobs fail.

        Returns
        -------
        stopped : bool
            False if the worker was still busy after ``timeout_s`` (it is a daemon thread and dies with the
            process; an unfinished model write leaves only a temporary file, which the store skips).
        """
        self._stop.set()
        self._queue.put(None)
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            logger.warning("the training worker is still busy after %.1f s; abandoning it", timeout_s)
            return False
        return True

    @property
    def alive(self) -> bool:
        """Whether the worker thread runs (False before :meth:`start` and after :meth:`stop`)."""
        return self._thread is not None and self._thread.is_alive()

    # ---- API ------------------------------------------------------------------------------------------------
    def submit(self, plan: TrainingPlan) -> Job:
        """Queue a checked training; return a copy of the new job."""
        with self._lock:
            if self._stop.is_set():
                raise QueueFullError("the service is stopping; no new training jobs are accepted")
            queued = sum(1 for job in self._jobs.values() if job.status == "queued")
            if queued >= self.max_queued:
                raise QueueFullError(
                    f"{queued} training jobs are already waiting (the limit); retry when one has finished"
                )
            job = Job(uuid.uuid4().hex, plan)
            self._jobs[job.id] = job
            self._counts["submitted"] += 1
            self._prune()
            snapshot = replace(job)
        if self.records is not None:
            self.records.write(snapshot)
        self._queue.put(job)
        logger.info("training job %s queued: %s from %d demonstrations", job.id, plan.model_id,
                    len(plan.demonstration_ids))
        return snapshot

    def get(self, job_id: str) -> Job:
        """A copy of job ``job_id``; raises :class:`NotFoundError`."""
        with self._lock:
            job = self._jobs.get(job_id)
            if job is None:
                raise NotFoundError(
                    f"no training job with id {job_id!r} (the {self.max_kept} most recent finished jobs are kept)"
                )
            return replace(job)

    def counts(self) -> dict[str, int]:
        with self._lock:
            counts = dict(self._counts)
            for status in ("queued", "running"):
                counts[status] = sum(1 for job in self._jobs.values() if job.status == status)
        return counts

    # ---- worker ---------------------------------------------------------------------------------------------
    def _prune(self) -> None:
        finished = [job_id for job_id, job in self._jobs.items() if job.status in ("succeeded", "failed")]
        for job_id in finished[: max(0, len(self._jobs) - self.max_kept)]:
            del self._jobs[job_id]
            if self.records is not None:
                self.records.delete(job_id)

    def _update(self, job: Job, *, record: bool = False, **changes: Any) -> None:
        with self._lock:
            for key, value in changes.items():
                setattr(job, key, value)
            snapshot = replace(job)
        if record and self.records is not None:
            self.records.write(snapshot)

    def _work(self) -> None:
        job = self._queue.get()
        while job is not None and not self._stop.is_set():
            self._run(job)
            job = self._queue.get()
        with contextlib.suppress(queue.Empty):  # stopped: fail the job taken and whatever is still queued
            while True:
                if job is not None:
                    self._update(job, record=True, status="failed", message="the service stopped before the job "
                                 "ran", finished_at=utc_now())
                job = self._queue.get_nowait()

    def _run(self, job: Job) -> None:
        plan = job.plan
        self._update(job, record=True, status="running", started_at=utc_now(), message="loading demonstrations",
                     progress=0.0)

        def progress(fraction: float, message: str) -> None:
            if self._stop.is_set():
                raise _StoppedError("the service stopped during the training")
            self._update(job, progress=float(min(max(fraction, 0.0), 1.0)), message=message)

        try:
            demos = self.store.load_demonstrations(list(plan.demonstration_ids))
            pairs = zip(plan.demonstration_ids, demos, strict=True)
            used = [{"id": demo_id, "name": demo.name} for demo_id, demo in pairs]
            fitted = fit_task_model(demos, plan.params, plan.model_id, 1, used, progress=progress,
                                    extra={"job_id": job.id})
            progress(0.97, "writing the model")
            record = self.store.add_model_version(plan.model_id, lambda version: replace(fitted, version=version))
        except _StoppedError as exc:
            self._finish(job, "failed", str(exc))
            return
        except Exception as exc:  # the worker must survive any failure of one job; the job reports it
            logger.warning("training job %s (%s) failed: %s", job.id, plan.model_id, exc,
                           exc_info=not isinstance(exc, ValueError))
            self._finish(job, "failed", f"{type(exc).__name__}: {exc}")
            return
        report = fitted.training["report"]
        result = {
            "n_components": report["chosen"]["n_components"],
            "criterion": report["criterion"],
            "log_likelihood": report["log_likelihood"],
            "bic": report["bic"],
            "n_iter": report["n_iter"],
            "converged": report["converged"],
            "n_samples": report["n_samples"],
            "scores": fitted.training["n_components_selection"].get("scores"),
            "warnings": report["warnings"],
            "report": report,
        }
        warned = "; ".join(w["message"] for w in report["warnings"])
        message = (f"trained {plan.model_id} v{record.version}: K={result['n_components']} ({report['reason']})"
                   + (f"; warnings: {warned}" if warned else ""))
        self._finish(job, "succeeded", message, model_version=record.version, result=result, progress=1.0)
        logger.info("training job %s: %s", job.id, message)

    def _finish(self, job: Job, status: str, message: str, **changes: Any) -> None:
        with self._lock:
            job.status = status
            job.message = message
            job.finished_at = utc_now()
            for key, value in changes.items():
                setattr(job, key, value)
            self._counts[status] += 1
            self._prune()
            snapshot = replace(job) if job.id in self._jobs else None
        if self.records is not None and snapshot is not None:
            self.records.write(snapshot)
