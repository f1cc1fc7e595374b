"""REST schemas of the model-training service: what the API accepts, what it returns, and what it stores.

Every schema is strict and closed: an unknown field or a value of the wrong type is a 422 naming the field.
``...Create`` / ``...Update`` are accepted, ``...Public`` returned, ``...Record`` stored (docs/rest.md).
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from teleassist import training
from teleassist.model_file import MAX_COMPONENTS, MAX_FRAMES

__all__ = [
    "DEMONSTRATION_ID_PATTERN",
    "JOB_ID_PATTERN",
    "MAX_JOB_DEMONSTRATIONS",
    "MODEL_ID_REGEX",
    "NAMESPACE_REGEX",
    "ActiveModelPublic",
    "ActiveModelRecord",
    "ActiveModelUpdate",
    "DemonstrationDocument",
    "DemonstrationFileForm",
    "DemonstrationPublic",
    "DemonstrationsPublic",
    "ErrorMessage",
    "HealthPublic",
    "ModelPublic",
    "ModelsPublic",
    "TaskModelDocument",
    "TrainingJobAccepted",
    "TrainingJobCreate",
    "TrainingJobPublic",
    "TrainingResultPublic",
]

#: Identifiers the service gives demonstrations and training jobs: 32 lower-case hex digits (a UUID4).
DEMONSTRATION_ID_PATTERN = r"^[0-9a-f]{32}$"
JOB_ID_PATTERN = r"^[0-9a-f]{32}$"
#: Model ids as in ``teleassist.model_file.MODEL_ID_PATTERN``, not starting with ``.``.
MODEL_ID_REGEX = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}$"
#: Robot namespaces accepted in URLs (a subset of what ``teleassist.keys.Keys`` allows).
NAMESPACE_REGEX = r"^[A-Za-z0-9_-][A-Za-z0-9_.-]{0,63}$"
FRAME_NAME_REGEX = r"^[A-Za-z0-9_-]{1,64}$"
PART_NAME_REGEX = r"^[A-Za-z0-9_]{1,32}$"
SHA256_REGEX = r"^[0-9a-f]{64}$"
MAX_JOB_DEMONSTRATIONS = 256
MAX_VERSION = 2**31 - 1  # as in docs/model-format.md

ModelId = Annotated[str, Field(pattern=MODEL_ID_REGEX, examples=["planar-ndt"])]
DemonstrationId = Annotated[str, Field(pattern=DEMONSTRATION_ID_PATTERN)]
FrameName = Annotated[str, Field(pattern=FRAME_NAME_REGEX, examples=["surface"])]
PartName = Annotated[str, Field(pattern=PART_NAME_REGEX, examples=["position"])]
Version = Annotated[int, Field(ge=1, le=MAX_VERSION)]
NComponents = Annotated[int, Field(ge=1, le=MAX_COMPONENTS)]
FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]


class Schema(BaseModel):
    """Base of every schema: strict types, no unknown fields."""

    model_config = ConfigDict(extra="forbid", strict=True)


# ---- accepted -------------------------------------------------------------------------------------------------------
class TrainingJobCreate(Schema):
    """A request to train a new version of a task model from stored demonstrations."""

    model_id: ModelId = Field(description="the model to train a new version of (version = latest + 1)")
    demonstrations: Annotated[list[DemonstrationId], Field(min_length=1, max_length=MAX_JOB_DEMONSTRATIONS)] = Field(
        description="ids of stored demonstrations, all in one state space"
    )
    frames: Annotated[list[FrameName], Field(min_length=1, max_length=MAX_FRAMES)] = Field(
        description="task frames to learn in, each present in every demonstration"
    )
    input_parts: Annotated[list[PartName], Field(min_length=1, max_length=32)] = Field(
        description="parts of the state space GMR conditions on, e.g. ['position']"
    )
    output_parts: Annotated[list[PartName], Field(min_length=1, max_length=32)] = Field(
        description="parts GMR predicts, e.g. ['angle'] or ['orientation']; parts also in input_parts make a "
        "virtual fixture (e.g. ['position'] -> ['position', 'orientation']: the components weighed at the measured "
        "position pull the tool to where the demonstrations were)"
    )
    n_components: NComponents | None = Field(
        default=None, description="number of Gaussian components K; null: choose among n_components_candidates"
    )
    n_components_candidates: Annotated[list[NComponents], Field(min_length=1, max_length=16)] = Field(
        default=list(training.DEFAULT_CANDIDATES),
        description="candidate K when n_components is null; the range extends by itself (by 2) while the best K "
        "sits at its top, up to max_components",
    )
    max_components: NComponents = Field(
        default=training.DEFAULT_MAX_COMPONENTS, description="the largest K the automatic range reaches"
    )
    criterion: Literal["bic", "heldout"] = Field(
        default="heldout",
        description="how candidates (K x initialisation x start) are scored: 'heldout', the log-likelihood of "
        "demonstrations left out of the fit (leave one out up to 10 demonstrations, 10 folds beyond), the best "
        "candidate chosen; or 'bic', the lowest BIC on all samples "
        "(consecutive samples are correlated, so BIC tends to the largest K)",
    )
    reg_covar: Annotated[float, Field(ge=0.0, le=1.0, allow_inf_nan=False)] = Field(
        default=training.DEFAULT_REG_COVAR, description="variance added to every covariance diagonal, in m^2 and rad^2 "
        "(rotation vector: 4x a variance on quaternion components)"
    )
    init_params: Literal["kmeans++", "time", "time-end", "motion"] | Annotated[
        list[Literal["kmeans++", "time", "time-end", "motion"]], Field(min_length=1, max_length=4)
    ] = Field(
        default=list(training.DEFAULT_INIT_PARAMS),
        description="EM initialisations tried for every K: 'time' (an equal split of each demonstration's phase, "
        "one start), 'time-end' (a time split whose last part is half as long, for a goal or hold at the end; one "
        "start), 'motion' (each demonstration cut where its speed changes regime; one start) and 'kmeans++' "
        "(n_init seeds on the frame-stacked data)",
    )
    n_init: Annotated[int, Field(ge=1, le=16)] = Field(
        default=training.DEFAULT_N_INIT, description="k-means++ starts per K (seeds random_state, random_state+1, ...)"
    )
    random_state: Annotated[int, Field(ge=0, le=2**32 - 1)] = Field(default=0, description="seed of the fit")
    background_weight: Annotated[float, Field(ge=0.0, lt=1.0, allow_inf_nan=False)] = Field(
        default=training.DEFAULT_BACKGROUND_WEIGHT,
        description="prior of a wide non-assistive component appended after EM (the data's Gaussian, 3 times "
        "wider), so that assistance fades far from the demonstrations; 0: none",
    )

    @field_validator("demonstrations", "frames", "input_parts", "output_parts", "n_components_candidates",
                     "init_params")
    @classmethod
    def _unique(cls, value: list | str, info: ValidationInfo) -> list | str:
        if isinstance(value, str):  # one initialisation named alone
            return value
        what = {"demonstrations": "demonstration ids", "frames": "frame names", "n_components_candidates":
                "candidates", "init_params": "initialisations"}.get(info.field_name, "part names")
        duplicates = sorted({v for v in value if value.count(v) > 1})
        if duplicates:
            raise ValueError(f"{what} must be unique; {duplicates[0]!r} appears more than once")
        return value


class DemonstrationFileForm(BaseModel):
    """The fields beside the file of a ``multipart/form-data`` upload (form values arrive as text).

    A CSV table takes ``space`` and ``name``; a recording takes ``tool``, one ``frame.<name>`` field per task frame
    (not listed here: the route collects them) and the rest, which are the arguments of
    ``teleassist.recordings.demonstrations_from_recording``; a JSON or msgpack document takes none.
    """

    model_config = ConfigDict(extra="forbid")

    space: Annotated[str, Field(pattern=r"^(planar|pose|euclidean-[1-9][0-9]?)$")] | None = Field(
        default=None, description="CSV: the table's state space; recording: 'pose' (default) or 'planar'")
    name: Annotated[str, Field(max_length=256)] | None = Field(
        default=None, description="CSV: the demonstration's name; recording: the names' prefix (default the file's)")
    tool: Annotated[str, Field(min_length=1, max_length=256)] | None = Field(
        default=None, description="recording: the tool's PoseStamped / TransformStamped topic or tf frame")
    parent: Annotated[str, Field(min_length=1, max_length=256)] | None = Field(
        default=None, description="recording: the frame every pose is expressed in (default 'world')")
    start: FiniteFloat | None = Field(default=None, description="recording: s from the tool's first stamp")
    end: FiniteFloat | None = Field(default=None, description="recording: s from the tool's first stamp")
    rate_hz: Annotated[float, Field(gt=0.0, allow_inf_nan=False)] | None = Field(
        default=None, description="recording: resample at this rate in Hz (default: the tool's stamps)")
    split_gap_s: Annotated[float, Field(gt=0.0, allow_inf_nan=False)] | None = Field(
        default=None, description="recording: a longer gap (s) ends a demonstration (default 0.5)")


class ActiveModelUpdate(Schema):
    """Make a stored model the active one of a robot namespace."""

    model_id: ModelId
    version: Version | None = Field(default=None, description="null: the latest version at the time of the request")


# ---- returned -------------------------------------------------------------------------------------------------------
class ErrorMessage(Schema):
    """An error other than a validation error (401, 403, 404, 409, 413, 415, 503)."""

    detail: str


class DemonstrationPublic(Schema):
    """A stored demonstration."""

    id: DemonstrationId
    name: str
    space: str
    n_samples: int
    frames: list[str]
    duration_s: float = Field(description="t[-1] - t[0], in s")


class DemonstrationsPublic(Schema):
    data: list[DemonstrationPublic]
    count: int


class DemonstrationDocument(Schema):
    """A demonstration document (``teleassist-demonstration``, format_version 1) as JSON.

    Units: time in s, positions in m, angles in rad, quaternions ``(w, x, y, z)``; tool states and frame poses
    in the world frame. Uploaded as JSON or msgpack (same map), or as CSV (see ``teleassist.demonstration_io``).
    """

    format: Literal["teleassist-demonstration"]
    format_version: Annotated[int, Field(ge=1, le=1)]
    name: str = ""
    space: Annotated[str, Field(pattern=r"^(planar|pose|euclidean-[1-9][0-9]?)$")]
    t: list[FiniteFloat] = Field(description="time stamps in s, strictly increasing, shape (n_samples,)")
    X: list[list[FiniteFloat]] = Field(description="tool states, shape (n_samples, n_ambient)")
    frames: dict[str, list[list[FiniteFloat]]] = Field(description="frame poses, each (n_samples, n_ambient)")
    metadata: dict[str, Any] = Field(default_factory=dict)


class TrainingJobAccepted(Schema):
    id: str
    status: Literal["queued", "running", "succeeded", "failed"]


class FitWarning(Schema):
    code: Literal["few_demonstrations", "k_at_cap", "single_demonstration_component", "near_singular_component",
                  "not_converged"]
    message: str


class TrainingResultPublic(Schema):
    """What a successful training produced."""

    n_components: int
    criterion: Literal["fixed", "bic", "heldout"] = Field(description="'fixed': n_components was given")
    log_likelihood: float = Field(description="average log-likelihood per sample of the final fit")
    bic: float = Field(description="BIC of the final fit on all samples (lower is better)")
    n_iter: int
    converged: bool
    n_samples: int
    scores: dict[str, float] | None = Field(
        default=None, description="criterion value per candidate K, its best start (BIC: lower is better; heldout: "
        "higher)"
    )
    warnings: list[FitWarning] = Field(
        default_factory=list, description="what to know before trusting the model; the console asks before "
        "activating a model with warnings"
    )
    report: dict[str, Any] | None = Field(
        default=None, description="the fit report: every candidate's score, the chosen one and why, the support of "
        "each component (docs/training.md)"
    )


class TrainingJobPublic(Schema):
    id: str
    status: Literal["queued", "running", "succeeded", "failed"]
    progress: Annotated[float, Field(ge=0.0, le=1.0)]
    message: str
    model_id: str
    model_version: int | None = Field(description="the version written, once succeeded")
    result: TrainingResultPublic | None
    created_at: str
    started_at: str | None
    finished_at: str | None


class ModelPublic(Schema):
    """The latest version of a stored task model."""

    model_id: str
    version: int = Field(description="latest version")
    versions: list[int]
    sha256: str
    space: str
    frames: list[str]
    input_parts: list[str]
    output_parts: list[str]
    n_components: int
    created_at: str | None


class ModelsPublic(Schema):
    data: list[ModelPublic]
    count: int


class SpacePart(Schema):
    kind: Literal["R", "S1", "S3"]
    name: str
    size: int


class SpaceDocument(Schema):
    name: str
    parts: list[SpacePart]


class TaskModelDocument(Schema):
    """A task-model file (``teleassist-task-model``, format_version 1; see ``docs/model-format.md``)."""

    covariances: list[list[list[list[float]]]] = Field(description=(
        "per frame and component, on the tangent space: m^2 for positions, rad^2 on the rotation vector for "
        "orientations (a variance s on quaternion vector components, the paper's convention, is 4 s here; "
        "docs/conventions.md)"))
    format: Literal["teleassist-task-model"]
    format_version: int
    frame_names: list[str]
    input_parts: list[str]
    means: list[list[list[float]]]
    model_id: str
    n_ambient: int
    n_components: int
    n_frames: int
    n_tangent: int
    output_parts: list[str]
    sha256: Annotated[str, Field(pattern=SHA256_REGEX)]
    space: SpaceDocument
    training: dict[str, Any]
    version: int
    weights: list[float]


class ActiveModelPublic(Schema):
    """The active model of a robot namespace (all null when none: the fusion passes the operator through)."""

    namespace: str
    model_id: str | None
    version: int | None
    sha256: str | None


class HealthPublic(Schema):
    status: Literal["ok"]
    service: str
    uptime_s: float
    n_models: int
    n_demonstrations: int
    jobs: dict[str, int]


# ---- stored ---------------------------------------------------------------------------------------------------------
class ActiveModelRecord(Schema):
    """One entry of ``<models_dir>/active.json``: ``{namespace: {"model_id": ..., "version": ...}}``."""

    model_id: ModelId
    version: Version
