"""Training jobs: check a request against the stored demonstrations, then fit in one background worker thread.

The fit itself is a short sequence of library calls, shared with ``scripts/train_shipped_models.py`` through
:func:`fit_task_model` and :func:`build_task_model`:

1. :func:`teleassist.demonstrations.local_data`: the demonstrations seen from each task frame (eq. 1);
2. if K is not given, :func:`teleassist.tpgmm.select_n_components` scores each candidate (BIC, or the
   log-likelihood of held-out demonstrations);
3. :class:`teleassist.tpgmm.TPGMM` fits the chosen K by EM;
4. :class:`teleassist.model_file.TaskModel` holds the result with its training metadata, and the store writes
   it as the next version of the model.

Training never runs in the web server's event loop: :class:`JobRunner` owns one worker thread and runs one job
at a time, in submission order. Jobs live in memory only (a restart forgets them; the models they wrote stay).
"""

from __future__ import annotations

import importlib.metadata
import logging
import math
import queue
import threading
import uuid
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from typing import TYPE_CHECKING, Any

import numpy as np

from teleassist.background import BACKGROUND_SPREAD, with_background
from teleassist.demonstrations import Demonstration, local_data
from teleassist.model_file import TaskModel
from teleassist.spaces import StateSpace, space_from_name
from teleassist.tpgmm import TPGMM, select_n_components

from .schemas import TrainingJobCreate
from .store import NotFoundError, Store

if TYPE_CHECKING:
    from .job_records import JobRecords

__all__ = [
    "Job",
    "JobRunner",
    "QueueFullError",
    "TrainingFit",
    "TrainingParams",
    "TrainingPlan",
    "TrainingRequestError",
    "build_task_model",
    "fit_task_model",
    "library_version",
    "plan_training",
    "utc_now",
]

logger = logging.getLogger(__name__)

#: Reports progress in [0, 1] with a short message.
ProgressFn = Callable[[float, str], None]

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


# ---- the fit ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class TrainingParams:
    """Hyper-parameters of one training (see :class:`~services.model_training.schemas.TrainingJobCreate`).

    Attributes
    ----------
    frames : tuple of str
        Task frames, in the order of the model's first axis.
    input_parts, output_parts : tuple of str
        GMR's input/output split.
    n_components : int or None
        K; None chooses it among ``n_components_candidates`` by ``criterion``.
    n_components_candidates : tuple of int
    criterion : {"bic", "heldout"}
    reg_covar : float
        Variance added to every covariance diagonal, in m^2 / rad^2.
    init_params : {"kmeans++", "time"}
    random_state : int
    background_weight : float
        Prior of the wide non-assistive component appended after EM (:mod:`teleassist.background`); 0: none.
    """

    frames: tuple[str, ...]
    input_parts: tuple[str, ...]
    output_parts: tuple[str, ...]
    n_components: int | None = None
    n_components_candidates: tuple[int, ...] = (1, 2, 3, 4, 5)
    criterion: str = "bic"
    reg_covar: float = 1e-6
    init_params: str = "kmeans++"
    random_state: int = 0
    background_weight: float = 0.0


@dataclass(frozen=True)
class TrainingFit:
    """The outcome of :func:`fit_task_model`.

    Attributes
    ----------
    space : StateSpace
    n_components : int
    criterion : {"fixed", "bic", "heldout"}
        How K was chosen ("fixed": it was given).
    scores : dict of int to float or None
        Criterion value per candidate K.
    log_likelihood : float
        Average log-likelihood per sample at the end of EM.
    bic : float
        BIC of the fit on all samples.
    n_iter : int
    converged : bool
    n_samples : int
        Samples of all demonstrations together.
    weights, means, covariances : ndarray
        The model's parameters: the fitted TP-GMM's, with the background component appended last if
        ``background_weight`` asked for one (``n_components + 1`` components then).
    """

    space: StateSpace
    n_components: int
    criterion: str
    scores: dict[int, float] | None
    log_likelihood: float
    bic: float
    n_iter: int
    converged: bool
    n_samples: int
    weights: np.ndarray
    means: np.ndarray
    covariances: np.ndarray


def fit_task_model(
    demos: Sequence[Demonstration], params: TrainingParams, progress: ProgressFn | None = None
) -> TrainingFit:
    """Fit a TP-GMM to demonstrations: local data (eq. 1), optional choice of K, then EM.

    Parameters
    ----------
    demos : sequence of Demonstration
        All in one state space, each with every frame of ``params.frames``.
    params : TrainingParams
    progress : callable, optional
        ``progress(fraction, message)``, called between the fits; it may raise to abandon the training.

    Returns
    -------
    TrainingFit

    Raises
    ------
    ValueError
        From the library (e.g. more components than samples), or if the fit's scores are not finite.
    """
    report = progress if progress is not None else (lambda fraction, message: None)
    space = demos[0].space
    X_local, phase, groups = local_data(demos, params.frames)  # (n_frames, n_samples, n_ambient)
    n_samples = X_local.shape[1]
    fit_params: dict[str, Any] = {
        "reg_covar": params.reg_covar,
        "init_params": params.init_params,
        "random_state": params.random_state,
    }
    report(0.05, f"{len(demos)} demonstrations, {n_samples} samples, {len(params.frames)} frames")
    scores: dict[int, float] | None = None
    if params.n_components is not None:
        n_components, criterion = params.n_components, "fixed"
    else:
        criterion = params.criterion
        scores = {}
        candidates = params.n_components_candidates
        for i, k in enumerate(candidates):
            _, score = select_n_components(
                space, X_local, [k], criterion=criterion, groups=groups, phase=phase, **fit_params
            )
            scores[k] = float(score[k])
            report(0.05 + 0.8 * (i + 1) / len(candidates), f"K={k}: {criterion} {scores[k]:.6g}")
        # BIC: lower is better; held-out log-likelihood: higher is better (as select_n_components)
        pick = min if criterion == "bic" else max
        n_components = pick(scores, key=scores.__getitem__)
    estimator = TPGMM(space, n_components, **fit_params).fit(X_local, phase)
    bic = estimator.bic(X_local)
    parameters = (estimator.weights_, estimator.means_, estimator.covariances_)
    if params.background_weight > 0.0:
        parameters = with_background(space, X_local, *parameters, weight=params.background_weight,
                                     reg_covar=params.reg_covar)
    fit = TrainingFit(
        space=space,
        n_components=int(n_components),
        criterion=criterion,
        scores=scores,
        log_likelihood=float(estimator.report_.log_likelihood),
        bic=float(bic),
        n_iter=int(estimator.n_iter_),
        converged=bool(estimator.converged_),
        n_samples=int(n_samples),
        weights=np.asarray(parameters[0]),
        means=np.asarray(parameters[1]),
        covariances=np.asarray(parameters[2]),
    )
    numbers = [fit.log_likelihood, fit.bic, *(scores or {}).values()]
    if not all(math.isfinite(v) for v in numbers):
        raise ValueError(
            f"the fit gave non-finite scores (log-likelihood {fit.log_likelihood}, BIC {fit.bic}); "
            "increase reg_covar or decrease n_components"
        )
    report(0.9, f"fitted K={fit.n_components} in {fit.n_iter} EM iterations")
    return fit


def build_task_model(
    fit: TrainingFit,
    params: TrainingParams,
    model_id: str,
    version: int,
    demonstrations: Sequence[dict[str, Any]],
    *,
    created_at: str | None = None,
    extra: dict[str, Any] | None = None,
) -> TaskModel:
    """The :class:`TaskModel` of a fit, with its training metadata.

    Parameters
    ----------
    fit : TrainingFit
    params : TrainingParams
    model_id : str
    version : int
    demonstrations : sequence of dict
        One ``{"id": ..., "name": ...}`` per demonstration used, in order.
    created_at : str, optional
        ISO 8601 UTC time stamp; now by default.
    extra : dict, optional
        More metadata (e.g. the job id, the generator of synthetic demonstrations).

    Returns
    -------
    TaskModel

    Raises
    ------
    teleassist.model_file.ModelFormatError
        If the result is not a valid model (e.g. a covariance that is not positive definite).
    """
    selection: dict[str, Any] = {"criterion": fit.criterion}
    if fit.scores is not None:
        selection["candidates"] = list(fit.scores)
        selection["scores"] = {str(k): v for k, v in fit.scores.items()}
    training: dict[str, Any] = {
        "trainer": TRAINER,
        "demonstrations": [dict(d) for d in demonstrations],
        "n_samples": fit.n_samples,
        "n_components": fit.n_components,
        "n_components_selection": selection,
        "bic": fit.bic,
        "log_likelihood": fit.log_likelihood,
        "n_iter": fit.n_iter,
        "converged": fit.converged,
        "reg_covar": params.reg_covar,
        "init_params": params.init_params,
        "random_state": params.random_state,
        "library_version": library_version(),
        **({"background": {"weight": params.background_weight, "spread": BACKGROUND_SPREAD}}
           if params.background_weight > 0.0 else {}),
        "created_at": created_at if created_at is not None else utc_now(),
    }
    training.update(extra or {})
    return TaskModel(
        model_id=model_id,
        version=version,
        space=fit.space,
        frame_names=tuple(params.frames),
        input_parts=tuple(params.input_parts),
        output_parts=tuple(params.output_parts),
        weights=fit.weights,
        means=fit.means,
        covariances=fit.covariances,
        training=training,
    )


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
        if request.criterion == "heldout" and len(records) < 2:
            raise TrainingRequestError(
                ("criterion",),
                "'heldout' leaves one demonstration out at a time and needs at least two; use 'bic' or add "
                "demonstrations",
            )
    params = TrainingParams(
        frames=tuple(request.frames),
        input_parts=tuple(request.input_parts),
        output_parts=tuple(request.output_parts),
        n_components=request.n_components,
        n_components_candidates=tuple(request.n_components_candidates),
        criterion=request.criterion,
        reg_covar=request.reg_covar,
        init_params=request.init_params,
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
            fit = fit_task_model(demos, plan.params, progress)
            progress(0.95, "writing the model")
            pairs = zip(plan.demonstration_ids, demos, strict=True)
            used = [{"id": demo_id, "name": demo.name} for demo_id, demo in pairs]
            record = self.store.add_model_version(
                plan.model_id,
                lambda version: build_task_model(fit, plan.params, plan.model_id, version, used,
                                                 extra={"job_id": job.id}),
            )
        except _StoppedError as exc:
            self._finish(job, "failed", str(exc))
            return
        except Exception as exc:  # the worker must survive any failure of one job; the job reports it
            logger.warning("training job %s (%s) failed: %s", job.id, plan.model_id, exc,
                           exc_info=not isinstance(exc, ValueError))
            self._finish(job, "failed", f"{type(exc).__name__}: {exc}")
            return
        result = {
            "n_components": fit.n_components,
            "criterion": fit.criterion,
            "log_likelihood": fit.log_likelihood,
            "bic": fit.bic,
            "n_iter": fit.n_iter,
            "converged": fit.converged,
            "n_samples": fit.n_samples,
            "scores": None if fit.scores is None else {str(k): v for k, v in fit.scores.items()},
        }
        note = "" if fit.converged else (
            f"; EM did not converge in {fit.n_iter} iterations (try a larger reg_covar or fewer components)"
        )
        message = (f"trained {plan.model_id} v{record.version}: K={fit.n_components} ({fit.criterion}), "
                   f"BIC {fit.bic:.6g}{note}")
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
