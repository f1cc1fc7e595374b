"""Training jobs: check a request against the stored demonstrations, then fit in one background worker thread.

The fit is the library's :func:`teleassist.fit` (held-out model selection, restarts, the fit report); this module
plans requests and runs them one at a time, in submission order, off the web server's event loop.
"""

from __future__ import annotations

import importlib.metadata
import logging
import queue
import threading
import uuid
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

from teleassist import training
from teleassist.demonstrations import Demonstration
from teleassist.model_file import TaskModel
from teleassist.spaces import space_from_name

from .schemas import TrainingJobCreate
from .store import NotFoundError, Store

if TYPE_CHECKING:
    from .job_records import JobRecords

__all__ = [
    "Job",
    "JobRunner",
    "QueueFullError",
    "TrainingParams",
    "TrainingPlan",
    "TrainingRequestError",
    "fit_params",
    "library_version",
    "plan_training",
    "utc_now",
]

logger = logging.getLogger(__name__)

TRAINER = "teleassist model-training"


def utc_now() -> str:
    """The current time in ISO 8601, UTC, to the second (``2025-01-01T00:00:00Z``)."""
    return datetime.now(UTC).isoformat(timespec="seconds").replace("+00:00", "Z")


def library_version() -> str:
    """Version of the installed ``teleassist`` distribution."""
    try:
        return importlib.metadata.version("teleassist")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


@dataclass(frozen=True)
class TrainingParams:
    """Hyper-parameters of one training, as :func:`teleassist.fit` takes them (see
    :class:`~services.model_training.schemas.TrainingJobCreate` for their meaning)."""

    frames: tuple[str, ...]
    input_parts: tuple[str, ...]
    output_parts: tuple[str, ...]
    n_components: int | None = None
    n_components_candidates: tuple[int, ...] = training.DEFAULT_CANDIDATES
    criterion: str = "heldout"
    reg_covar: float = training.DEFAULT_REG_COVAR
    init_params: tuple[str, ...] = training.DEFAULT_INIT_PARAMS
    n_init: int = training.DEFAULT_N_INIT
    max_components: int = training.DEFAULT_MAX_COMPONENTS
    random_state: int = 0
    background_weight: float = training.DEFAULT_BACKGROUND_WEIGHT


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


# ---- checking a request -------------------------------------------------------------------------------------------
class TrainingRequestError(ValueError):
    """A training request that cannot be run; ``loc`` is the offending field's path in the body."""

    def __init__(self, loc: tuple[str | int, ...], message: str) -> None:
        super().__init__(message)
        self.loc = loc


@dataclass(frozen=True)
class TrainingPlan:
    """A checked training request."""

    model_id: str
    demonstration_ids: tuple[str, ...]
    params: TrainingParams
    space: str
    n_samples: int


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
    part_names = _part_names(space)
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
    params = TrainingParams(
        frames=tuple(request.frames),
        input_parts=tuple(request.input_parts),
        output_parts=tuple(request.output_parts),
        n_components=request.n_components,
        n_components_candidates=tuple(request.n_components_candidates),
        criterion=request.criterion,
        reg_covar=request.reg_covar,
        init_params=(request.init_params,) if isinstance(request.init_params, str) else tuple(request.init_params),
        n_init=request.n_init,
        max_components=request.max_components,
        random_state=request.random_state,
        background_weight=request.background_weight,
    )
    return TrainingPlan(request.model_id, tuple(request.demonstrations), params, space, n_samples)


def _part_names(space_name: str) -> tuple[str, ...]:
    return space_from_name(space_name).part_names


# ---- the runner ---------------------------------------------------------------------------------------------------
class QueueFullError(RuntimeError):
    """Too many jobs are waiting."""


class _StoppedError(Exception):
    """Raised through a fit's progress callback when the runner stops."""


@dataclass
class Job:
    """A training job. The runner hands out copies (:meth:`JobRunner.get`); only its worker changes the original."""

    id: str
    plan: TrainingPlan
    status: str = "queued"  # queued | running | succeeded | failed
    progress: float = 0.0
    message: str = "queued"
    model_version: int | None = None
    result: dict[str, Any] | None = None
    created_at: str = field(default_factory=utc_now)
    started_at: str | None = None
    finished_at: str | None = None

    @property
    def model_id(self) -> str:
        return self.plan.model_id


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
        while True:
            job = self._queue.get()
            if job is None:
                break
            if self._stop.is_set():
                self._update(job, record=True, status="failed", message="the service stopped before the job ran",
                             finished_at=utc_now())
                continue
            self._run(job)
        # fail whatever is still queued
        while True:
            try:
                job = self._queue.get_nowait()
            except queue.Empty:
                break
            if job is not None:
                self._update(job, record=True, status="failed", message="the service stopped before the job ran",
                             finished_at=utc_now())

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
