"""The assistance-fusion service: operator command + arm state + task frames + task model -> reference.

One tick per new ``OperatorCommand`` (bounded) and otherwise every ``1 / rate_hz`` s (:class:`FusionLoop`): take the
newest inputs, decide what the arm may do (hold, passthrough or :func:`teleassist.assist.assist_tick`, paper eqs.
(3)-(10)) and publish a ``Reference``; :class:`ModelLoader` fetches announced models. Details: docs/design/services.md.
"""

from __future__ import annotations

import logging
import math
import re
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

import numpy as np
import zenoh
from pydantic import Field, field_validator, model_validator

from teleassist.assist import AssistConfig, AssistData, assist_tick, passthrough_tick
from teleassist.freshness import CommandInterpolator, Freshness, LatencyEstimate, command_age_s, judge, transit_s
from teleassist.keys import Keys
from teleassist.messages import (
    ActiveModel,
    ArmState,
    FusionStatus,
    Health,
    MessageError,
    OperatorCommand,
    Reference,
    StatusCode,
    TaskFrames,
    space_dims,
    status_text,
)
from teleassist.model_file import MAX_DIMENSION
from teleassist.service_kit import ServiceRuntime, ServiceSettings, setting
from teleassist.spaces import space_from_name
from teleassist.transport import (
    Counters,
    LatestSlot,
    ZenohOptions,
    publisher_latest,
    subscribe_latest,
)
from teleassist_services.assistance_fusion.model_source import (
    ActiveRecord,
    ModelFetchError,
    ModelSource,
    check_announcement,
    check_document,
)
from teleassist_services.assistance_fusion.state import (
    LoadedModel,
    ModelHandover,
    ModelUpdate,
    PassthroughPair,
    RateBound,
    RejectLog,
    WakingSlot,
    load_model,
    passthrough_pair,
    state_jump,
    warm_kernels,
)

__all__ = ["SERVICE", "Config", "FusionLoop", "ModelLoader", "main"]

logger = logging.getLogger(__name__)

SERVICE = "assistance-fusion"
MAX_LAG_PERIODS = 5  # a loop further behind than this many periods skips ahead and counts an overrun
TICK_ERROR_LOG_PERIOD_S = 1.0  # at most one log line per this period about failing ticks
LOOP_STALL_S = 1.0  # health says "error" when the loop has not ticked for this long
PREWARMED_SPACES = ("planar", "pose")  # passthrough pairs built before the loop starts
WAKE_BURST = 2  # input-driven ticks allowed back to back (the token bucket's size)
INPUT_DEADLINE_PERIODS = 1.5  # after a tick a command started, the next deadline tick is this many periods later
REPEAT_MIN_PERIODS = 0.5  # a reference computed from the same inputs is put again only this many periods after
MAX_WAIT_S = 0.05  # longest single wait of the loop, in s: it looks at its stop event at least this often
MAX_ANNOUNCEMENT_SKEW_S = 60.0  # an ActiveModel stamped further in the future than this (wall clock) is refused
LATENCY_TIME_CONSTANT_S = 1.0  # time constant of the filter of the commands' transit times (the link's latency)

_TOKEN_CHARS = re.compile(r"[\x21-\x7e]+")  # what an HTTP header carries unchanged

# Statuses under which the health is "ok"; every other one is "degraded" with its text.
_HEALTHY = (StatusCode.NO_WARNING, StatusCode.NO_MODEL, StatusCode.OPERATOR_PAUSED)

# Counter of the ticks that hold, per status.
_HOLD_COUNTERS = {
    StatusCode.STALE_COMMAND: "stale_command_ticks",
    StatusCode.OPERATOR_PAUSED: "paused_ticks",
    StatusCode.HOLDING: "error_hold_ticks",
    StatusCode.STATE_DISCONTINUITY: "discontinuity_hold_ticks",
}

LOOP_COUNTERS = (
    "ticks",
    "input_ticks",  # ticks started by an arriving operator command
    "deadline_ticks",  # ticks at the period: no command started one within it (or the loop was late)
    "rate_limited_wakes",  # commands the rate bound left to the next deadline tick (coalesced meanwhile)
    "commands_used",  # distinct operator commands taken by a tick
    "commands_fused",  # distinct operator commands named by a published reference
    "references",
    "overruns",
    "stale_state_ticks",
    "stale_command_ticks",
    "late_command_ticks",  # holds because the command is older than max_command_age_s at its source
    "future_command_ticks",  # holds because the command is stamped further ahead than clock_skew_s
    "paused_ticks",
    "passthrough_ticks",
    "model_error_ticks",
    "assist_ticks",
    "unchanged_ticks",  # assisted ticks with the inputs of the previous reference: it is not computed again
    "repeats_skipped",  # ticks that put nothing: the same reference went out less than REPEAT_MIN_PERIODS before
    "tick_errors",
    "error_hold_ticks",
    "state_discontinuities",  # arm states that jumped from the previous one, or came from another boot of the arm
    "discontinuity_hold_ticks",
    "models_received",
    "models_loaded",
    "models_cleared",
    "models_rejected",
    "models_unchanged",
    "models_stale",
    "models_unverified",
    "models_fetch_failed",
    "models_digest_mismatch",
    "model_queries",
    "model_query_answers",
    "model_callback_errors",
    "status_messages",
)


_POSITIVE = {"gt": 0.0, "allow_inf_nan": False}


class Config(ServiceSettings):
    """Settings of the assistance-fusion service: ``python -m teleassist_services.assistance_fusion --help`` lists them.

    ``state_jump_m``: a larger step between consecutive arm states (position in m, orientation in rad) than the
    arm's reported speed covers, or a new ``ArmState.boot_id``, is a restarted arm: the fusion holds
    (``STATE_DISCONTINUITY``) until the operator lets go and engages again. Default 0.25: at 0.05 a fast move
    whose states arrived late counted as one (0.074). ``api_token`` is never shown in ``repr`` or logs.
    """

    namespace: str = setting("default", "robot namespace of the keys")
    zenoh: ZenohOptions = Field(default_factory=ZenohOptions)
    rate_hz: float = setting(1000.0, "tick rate, in Hz", **_POSITIVE)
    state_timeout_s: float = setting(0.1, "arm state age beyond which no reference is sent, in s", **_POSITIVE)
    command_timeout_s: float = setting(0.1, "T_rx: the arm holds when no operator command arrived for this long "
                                       "(receiver's clock), in s", **_POSITIVE)
    max_command_age_s: float = setting(
        0.5, "T_age: the arm holds when the newest operator command left its source (its stamp_ns, plus "
        "--clock-skew-s) longer ago than this, in s; set it above the link's one-way latency", **_POSITIVE)
    clock_skew_s: float = setting(0.05, "bound of the skew between the operator site's clock and this one, in s "
                                  "(a command stamped further ahead holds the arm)", ge=0.0, allow_inf_nan=False)
    command_interval_max_s: float = setting(
        0.1, "longest interval between two operator commands (source stamps) interpolated at the tick rate, "
        "in s (0: commands are used as they arrive)", ge=0.0, allow_inf_nan=False)
    command_extrapolation_s: float = setting(
        0.0, "how long past the newest command its interpolation goes on along the last segment, in s",
        ge=0.0, allow_inf_nan=False)
    frames_timeout_s: float = setting(0.5, "task frames age beyond which the model is not used, in s", **_POSITIVE)
    state_jump_m: float = setting(0.25, "largest step between consecutive arm states (m, rad): beyond, hold",
                                  **_POSITIVE)
    hold_variance: float = setting(1e-3, "variance of the hold covariance, in m^2 / rad^2", **_POSITIVE)
    control_dt_s: float = setting(1e-3, "period of the arm's controller that applies the gains, in s", **_POSITIVE)
    control_cost: float = setting(1e-2, "r of the LQR's R = r I", **_POSITIVE)
    min_variance: float = setting(1e-5, "floor of the reference covariance's eigenvalues, in m^2 / rad^2",
                                  **_POSITIVE)
    api_url: str | None = setting(
        None, "model-training's base URL, where announced task models are fetched from, e.g. http://127.0.0.1:8000 "
        "(without it every model is refused); the bearer token comes from TELEASSIST_API_READ_TOKEN, else "
        "TELEASSIST_API_TOKEN")
    api_token: str | None = setting(None, flag=False, env=("TELEASSIST_API_READ_TOKEN", "TELEASSIST_API_TOKEN"),
                                    repr=False)
    model_query_period_s: float = setting(1.0, "period of the request to model-training till it answers, s",
                                          **_POSITIVE)
    model_query_timeout_s: float = setting(5.0, "timeout of one request to model-training, in s", **_POSITIVE)
    model_error_display_s: float = setting(2.0, "how long a rejected model shows as MODEL_ERROR, in s", ge=0.0,
                                           allow_inf_nan=False)
    status_rate_hz: float = setting(10.0, "rate of FusionStatus messages, in Hz", **_POSITIVE)
    wake_on_input: bool = setting(True, "tick only every 1 / --rate-hz s, not as soon as an operator command "
                                  "arrives (an environment value of 0 does the same)")
    max_rate_factor: float = setting(2.0, "bound of the input-driven tick rate, as a multiple of --rate-hz (>= 1)",
                                     ge=1.0, allow_inf_nan=False)
    duration_s: float | None = setting(None, "run for this long, then exit 0, in s",
                                       default_text="until SIGINT/SIGTERM", ge=0.0, allow_inf_nan=False)

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str) -> str:
        Keys(value)  # raises ValueError for a namespace that is not a key chunk
        return value

    @field_validator("api_url")
    @classmethod
    def _api_url(cls, value: str | None) -> str | None:
        parts = urlsplit(value) if value is not None else None
        if parts is not None and (parts.scheme not in ("http", "https") or not parts.hostname or parts.query
                                  or parts.fragment):
            raise ValueError(f"api_url must be an http(s) base URL such as http://127.0.0.1:8000, got {value!r}")
        return value

    @field_validator("api_token")
    @classmethod
    def _api_token(cls, value: str | None) -> str | None:
        if value is not None and not _TOKEN_CHARS.fullmatch(value):
            raise ValueError("api_token must be visible ASCII characters without spaces (the token is not shown)")
        return value

    @model_validator(mode="after")
    def _check(self) -> Config:
        if self.hold_variance < self.min_variance:
            raise ValueError(
                f"hold_variance ({self.hold_variance}) is below min_variance ({self.min_variance}): the hold would "
                "ask for more stiffness than any reference; raise hold_variance or lower min_variance"
            )
        return self

    @property
    def assist_config(self) -> AssistConfig:
        """The controller settings handed to :meth:`teleassist.assist.AssistModel.build`."""
        return AssistConfig(dt_s=self.control_dt_s, control_cost=self.control_cost, min_variance=self.min_variance)


def _check_space_size(message: OperatorCommand | ArmState | TaskFrames) -> None:
    """LatestSlot hook: refuse state spaces no task model can have (they would make a tick arbitrarily slow)."""
    n_ambient, _ = space_dims(message.space)
    if n_ambient > MAX_DIMENSION:
        raise ValueError(
            f"{type(message).__name__}.space: {message.space!r} has {n_ambient} dimensions, more than the "
            f"{MAX_DIMENSION} a task model may have"
        )


def _model_name(loaded: LoadedModel) -> str:
    return f"task model {loaded.model_id} v{loaded.version}"


def _all_finite(*arrays: np.ndarray) -> bool:
    """Whether every value of ``arrays`` is finite (counts of the finite values: quicker than ``isfinite().all()``)."""
    return all(np.count_nonzero(np.isfinite(array)) == array.size for array in arrays)


@dataclass
class _Latch:
    """The hold reference: the arm pose latched when the command went stale, and its hold gains."""

    space: str
    data: AssistData


# ---------------------------------------------------------------------------------------------------------------
# The model loader
# ---------------------------------------------------------------------------------------------------------------


class ModelLoader:
    """Fetches announced task models from model-training's REST API on its own thread, and hands them to the loop.

    An ``ActiveModel`` announcement is a hint, never the model: only its ``model_id``, ``model_version``,
    ``sha256`` and ``stamp_ns`` are read (a document it carries is ignored). The subscriber callback
    (:meth:`on_sample`) decodes it and puts it in a one-slot inbox (the newest wins). The thread then

    1. ignores it if it is older (``stamp_ns``) than the announcement of the current model (``models_stale``),
       and refuses one stamped more than :data:`MAX_ANNOUNCEMENT_SKEW_S` in the future;
    2. asks model-training which model is active for the namespace and refuses the announcement if it names
       another one (``models_unverified``): a forged announcement, or one overtaken by a newer change;
    3. fetches that version's file, checks its SHA-256 against the digest (``models_digest_mismatch``), validates
       it (:func:`load_model`), builds and warms the model and puts the result in ``handover``; "no active model"
       (model-training's answer as well as the announcement's) clears it.

    A failed request (``models_fetch_failed``) or any refusal keeps the current model, is counted, logged and
    shown as ``MODEL_ERROR`` in the status for a while. Until model-training has answered once, and again after a
    failed request, the thread asks it for the active model every ``config.model_query_period_s`` and applies its
    answer: a restarted fusion recovers the model, and one that missed a change (model-training was restarting)
    catches up.

    Parameters
    ----------
    session : zenoh.Session
    keys : Keys
    config : Config
    handover : ModelHandover
        Where ready models go.
    rejects : RejectLog
        Where rejected announcements are recorded.
    counters : Counters
        ``models_received``, ``models_rejected``, ``models_unchanged``, ``models_stale``, ``models_unverified``,
        ``models_fetch_failed``, ``models_digest_mismatch``, ``model_queries``, ``model_query_answers``,
        ``model_callback_errors``.
    source : ModelSource, optional
        The REST client; by default one for ``config.api_url`` (None without one: every model is refused).
    """

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        config: Config,
        handover: ModelHandover,
        rejects: RejectLog,
        counters: Counters,
        source: ModelSource | None = None,
    ) -> None:
        self.session = session
        self.keys = keys
        self.config = config
        self.handover = handover
        self.rejects = rejects
        self.counters = counters
        if source is None and config.api_url is not None:
            source = ModelSource(config.api_url, config.api_token, keys.namespace, config.model_query_timeout_s)
        self.source = source
        self._assist_config = config.assist_config
        self._cond = threading.Condition()
        self._inbox: tuple[ActiveModel, str] | None = None
        self._answered = False
        self._n_puts = 0
        self._stopping = False
        self._active_sha: str | None = None  # model handed over last ("" = no model, None = nothing yet)
        self._current_stamp_ns = -(2**63)  # stamp_ns of the announcement of the current model
        self._n_query_failures = 0
        self._thread = threading.Thread(target=self._run, name="fusion-model-loader", daemon=True)

    # ---- Zenoh thread ---------------------------------------------------------------------------------------
    def on_sample(self, sample: zenoh.Sample) -> None:
        """Subscriber callback: decode the announcement and hand it to the loader thread. Never raises."""
        try:
            if sample.kind != zenoh.SampleKind.PUT:
                return
            self.offer(sample.payload.to_bytes(), "put")
        except Exception:  # Zenoh would print and swallow it: count it instead
            self.counters.increment("model_callback_errors")
            logger.exception("unexpected error in the ActiveModel subscriber callback")

    def offer(self, payload: bytes, origin: str = "put") -> bool:
        """Decode ``payload`` and put it in the inbox; a bad payload is counted and recorded as a reject."""
        self.counters.increment("models_received")
        try:
            message = ActiveModel.decode(payload)
        except MessageError as exc:
            self._reject(f"rejected an ActiveModel announcement: {exc}")
            return False
        with self._cond:
            self._inbox = (message, origin)
            self._n_puts += 1
            self._cond.notify()
        return True

    # ---- life cycle -----------------------------------------------------------------------------------------
    def start(self) -> None:
        if self.source is None:
            logger.warning("no model-training URL (--api-url / TELEASSIST_API_URL): every announced task model will "
                           "be refused, operator input is passed through")
        self._thread.start()

    def stop(self, timeout_s: float | None = None) -> None:
        """Stop the thread (waits for a request or a model build in progress)."""
        with self._cond:
            self._stopping = True
            self._cond.notify()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        if self.source is not None and not self._thread.is_alive():
            self.source.close()

    # ---- loader thread --------------------------------------------------------------------------------------
    def _run(self) -> None:
        next_query = time.monotonic()
        while True:
            with self._cond:
                while not self._stopping and self._inbox is None:
                    if self._answered or self.source is None:
                        self._cond.wait()
                        continue
                    wait_s = next_query - time.monotonic()
                    if wait_s <= 0.0:
                        break
                    self._cond.wait(wait_s)
                if self._stopping:
                    return
                item, self._inbox = self._inbox, None
                n_puts = self._n_puts
            if item is not None:
                self._announced(*item)
                continue
            next_query = time.monotonic() + self.config.model_query_period_s
            active = self._query()
            if active is None:
                continue
            with self._cond:
                if self._n_puts != n_puts:
                    continue  # an announcement arrived during the query: it is handled next
            self.counters.increment("model_query_answers")
            if self._apply(active, "query"):
                with self._cond:
                    self._answered = True

    def _query(self) -> ActiveRecord | None:
        """model-training's active model, or None (logged) if it cannot be asked."""
        self.counters.increment("model_queries")
        assert self.source is not None
        try:
            active = self.source.active()
        except ModelFetchError as exc:
            self._n_query_failures += 1
            level = logging.WARNING if self._n_query_failures in (1, 10, 100) else logging.DEBUG
            logger.log(level, "cannot ask model-training for the active model (%d failures): %s",
                       self._n_query_failures, exc)
            return None
        self._n_query_failures = 0
        return active

    def _announced(self, message: ActiveModel, origin: str) -> None:
        name = f"{message.model_id or 'no model'!r} v{message.model_version}"
        if message.stamp_ns < self._current_stamp_ns:
            self.counters.increment("models_stale")
            logger.info("ignored the announcement of %s: older than the current model's", name)
            return
        if message.stamp_ns > time.time_ns() + int(MAX_ANNOUNCEMENT_SKEW_S * 1e9):
            self._reject(f"refused the announcement of {name}: stamped more than {MAX_ANNOUNCEMENT_SKEW_S:g} s in "
                         "the future")
            return
        if self.source is None:
            self._reject(f"refused the announcement of {name}: no model-training URL to fetch models from "
                         "(--api-url)")
            return
        try:
            active = self.source.active()
        except ModelFetchError as exc:
            self._fetch_failed(f"could not check the announcement of {name} with model-training: {exc}")
            return
        problem = check_announcement(message, active)
        if problem is not None:
            self.counters.increment("models_unverified")
            self._reject(f"refused: {problem}")
            return
        if self._apply(active, origin):
            self._current_stamp_ns = message.stamp_ns
            with self._cond:
                self._answered = True

    def _apply(self, active: ActiveRecord, origin: str) -> bool:
        """Make model-training's active model the fusion's; whether it is now (False: refused, counted)."""
        if not active.model_id:
            if self._active_sha == "":
                self.counters.increment("models_unchanged")
                return True
            self._active_sha = ""
            self.handover.put(ModelUpdate(None, origin))
            logger.info("no active task model (%s)", origin)
            return True
        name = f"task model {active.model_id!r} v{active.version}"
        if active.sha256 == self._active_sha:
            self.counters.increment("models_unchanged")
            logger.debug("%s unchanged (%s)", name, origin)
            return True
        assert self.source is not None
        t0 = time.perf_counter()
        try:
            document = self.source.document(active.model_id, active.version)
        except ModelFetchError as exc:
            self._fetch_failed(f"could not fetch {name}: {exc}")
            return False
        problem = check_document(document, active.sha256)
        if problem is not None:
            self.counters.increment("models_digest_mismatch")
            self._reject(f"rejected {name} ({origin}): {problem}")
            return False
        try:
            loaded = load_model(ActiveModel(active.model_id, active.version, active.sha256, document),
                                self._assist_config, origin)
        except Exception as exc:  # ModelFormatError, or anything the build or the warm-up tick raised
            self._reject(f"rejected {name} ({origin}): {type(exc).__name__}: {exc}")
            return False
        self._active_sha = active.sha256
        self.handover.put(ModelUpdate(loaded, origin))
        logger.info(
            "task model %s v%d (%s, %s, frames %s, %d components) fetched and ready in %.1f ms",
            loaded.model_id, loaded.version, active.sha256[:12], origin, list(loaded.task.frame_names),
            loaded.task.n_components, 1e3 * (time.perf_counter() - t0),
        )
        return True

    def _fetch_failed(self, text: str) -> None:
        self.counters.increment("models_fetch_failed")
        self._reject(text)
        with self._cond:
            self._answered = False  # ask model-training again every period until it answers

    def _reject(self, text: str) -> None:
        self.counters.increment("models_rejected")
        self.rejects.record(text, time.monotonic())
        logger.warning("%s; the current model stays active", text)


# ---------------------------------------------------------------------------------------------------------------
# The loop
# ---------------------------------------------------------------------------------------------------------------


class FusionLoop:
    """The tick state and the per-tick decision; owned by one thread.

    Parameters
    ----------
    config : Config
    commands, states, frames : LatestSlot
        The one-slot inputs.
    handover : ModelHandover
        Ready models from the loader thread.
    rejects : RejectLog
        Rejected models (shown as ``MODEL_ERROR`` for ``config.model_error_display_s``).
    counters : Counters
        The loop's counters (:data:`LOOP_COUNTERS`).
    put_reference, put_status : callable
        ``put(payload: bytes)`` of the reference and status publishers.
    clock : callable, default=time.monotonic
        The receiver's clock of the slots' receive times, in s.
    Commands start a tick of their own through :meth:`tick_on_input` (the :class:`~.state.WakingSlot` of
    ``commands`` calls it); without it the loop ticks only every ``1 / config.rate_hz`` s.
    wall_clock : callable, default=time.time_ns
        This site's wall clock, in ns since the Unix epoch: the commands' ``stamp_ns`` are compared with it.
    """

    def __init__(
        self,
        config: Config,
        commands: LatestSlot[OperatorCommand],
        states: LatestSlot[ArmState],
        frames: LatestSlot[TaskFrames],
        handover: ModelHandover,
        rejects: RejectLog,
        counters: Counters,
        put_reference: Callable[[bytes], Any],
        put_status: Callable[[bytes], Any],
        clock: Callable[[], float] = time.monotonic,
        wall_clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.config = config
        self.commands = commands
        self.states = states
        self.frames = frames
        self.handover = handover
        self.rejects = rejects
        self.counters = counters
        self.put_reference = put_reference
        self.put_status = put_status
        self.clock = clock
        self._lock = threading.Lock()  # one tick at a time: the loop's deadline ticks, the commands' own ticks
        self._running = False  # commands start ticks only while run() paces the loop
        self._period = 1.0 / config.rate_hz
        self._bound = RateBound(config.max_rate_factor * config.rate_hz, WAKE_BURST, now=clock())
        self._next_t = clock()  # the next deadline tick
        self._next_status = self._next_t
        self.wall_clock = wall_clock
        self._interpolator = CommandInterpolator(config.command_interval_max_s, config.command_extrapolation_s)
        self._latency = LatencyEstimate(LATENCY_TIME_CONSTANT_S)
        self._transit = 0.0  # the newest command's transit time (the link's latency plus the clock skew), in s
        self._assist_config = config.assist_config
        self._passthrough: dict[str, PassthroughPair] = {}
        self._hold_covariance: dict[str, np.ndarray] = {}
        self._command: tuple[OperatorCommand, float] | None = None
        self._state: tuple[ArmState, float] | None = None
        self._frames: tuple[TaskFrames, float] | None = None
        self._loaded: LoadedModel | None = None
        self._model_ident: tuple[str, int, str] = ("", 0, "")  # the loaded model's id, version and status text
        self._rows_for: tuple[TaskFrames, LoadedModel] | None = None  # inputs of the last frame reordering
        self._rows_problem: str | None = None
        self._latch: _Latch | None = None
        self._discontinuity: str | None = None  # why the fusion holds until the operator re-engages
        self._repeat_s = REPEAT_MIN_PERIODS / config.rate_hz
        self._published: tuple[object, ...] | None = None  # the inputs (by identity) of the last reference put
        self._last_put_t = -math.inf
        self._reference_seq = 0
        self._status_seq = 0
        self._status: tuple[int, str] = (StatusCode.STALE_STATE, "starting: no arm state received yet")
        self._last_tick_t: float | None = None
        self._started_t = clock()
        self._next_error_log_t = -math.inf
        self._suppressed_errors = 0
        self._tick_us_max = 0
        self._tick_us_total = 0
        self._unfused_command_t: float | None = None  # arrival of the newest command no reference named yet
        self._command_to_reference_us = 0

    # ---- set-up ---------------------------------------------------------------------------------------------
    def prewarm(self, spaces: tuple[str, ...] = PREWARMED_SPACES) -> None:
        """Build the passthrough pairs of ``spaces`` and run one assistance tick in each, before the first tick.

        The first call of each compiled kernel in a process loads it from numba's disk cache (or compiles it
        after a library change): done here, it delays the start-up instead of a tick or the first model switch.
        """
        t0 = time.perf_counter()
        logger.info("loading the compiled kernels for %s (numba compiles them if its cache is cold: a minute or "
                    "more; scripts/warm_numba_cache.py fills it at install)", list(spaces))
        for name in spaces:
            self._passthrough_pair(name)
            warm_kernels(space_from_name(name), self._assist_config)
        logger.info("kernels ready for %s in %.2f s", list(spaces), time.perf_counter() - t0)

    def _passthrough_pair(self, space: str) -> PassthroughPair:
        pair = self._passthrough.get(space)
        if pair is None:
            pair = passthrough_pair(space_from_name(space), self._assist_config)
            self._passthrough[space] = pair
            self._hold_covariance[space] = np.eye(pair.model.task.space.n_tangent) * self.config.hold_variance
        return pair

    # ---- the tick -------------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """One tick at ``now`` (receiver's monotonic clock, s). Never raises."""
        t0 = time.perf_counter()
        self.counters.increment("ticks")
        self._last_tick_t = now
        try:
            self._take_inputs()
            self._swap_model()
            self._decide(now)
        except Exception as exc:  # a bug or a numerical failure: hold, count, log (rate-limited)
            self._tick_failed(exc, now)
        tick_us = int(1e6 * (time.perf_counter() - t0))
        self._tick_us_total += tick_us
        if tick_us > self._tick_us_max:
            self._tick_us_max = tick_us

    def _take_inputs(self) -> None:
        item = self.commands.take()
        if item is not None:
            self._command = item
            self._unfused_command_t = item[1]
            self.counters.increment("commands_used")
            self._took_command(*item)
        item = self.states.take()
        if item is not None:
            previous = self._state
            if previous is not None:
                self._check_continuity(previous, item)
            self._state = item
        item = self.frames.take()
        if item is not None:
            self._frames = item

    def _took_command(self, command: OperatorCommand, received_t: float) -> None:
        """Time a new command (its transit, the latency estimate) and start its interpolation segment."""
        # the transit at its arrival: the wall clocks' difference now, less the time it waited in the slot
        self._transit = transit_s(command.stamp_ns, self.wall_clock()) - (self.clock() - received_t)
        self._latency.update(self._transit, received_t)
        self._interpolator.command(space_from_name(command.space), command.pose, command.stamp_ns, received_t)

    def _swap_model(self) -> None:
        update = self.handover.take()
        if update is None:
            return
        loaded = self._loaded = update.loaded
        self._rows_for = None
        if loaded is None:
            self.counters.increment("models_cleared")
            logger.info("task model cleared (%s): operator input passed through", update.origin)
        else:
            self._model_ident = (loaded.model_id, loaded.version, f"assisting with {loaded.model_id} v{loaded.version}")
            self.counters.increment("models_loaded")
            logger.info("task model %s v%d active (%s)", loaded.model_id, loaded.version, update.origin)

    def _check_continuity(self, previous_item: tuple[ArmState, float], item: tuple[ArmState, float]) -> None:
        """Latch a discontinuity if the state of ``item`` does not follow the previous one: another boot of the arm,
        or a jump of more than ``state_jump_m`` beyond what the arm's speed covers between their arrivals (twice the
        larger of the two speeds: a state that arrives late after a fast move is no discontinuity)."""
        previous, state = previous_item[0], item[0]
        if state.boot_id != previous.boot_id:
            why = f"the arm restarted (boot id {previous.boot_id or '-'} -> {state.boot_id or '-'})"
        elif state.space != previous.space:
            why = f"the arm's state space changed from {previous.space!r} to {state.space!r}"
        else:
            jump = state_jump(state.space, previous.pose, state.pose)
            if jump <= self.config.state_jump_m:
                return
            speed = max(math.sqrt(float(previous.velocity @ previous.velocity)),
                        math.sqrt(float(state.velocity @ state.velocity)))
            allowed = self.config.state_jump_m + 2.0 * speed * max(0.0, item[1] - previous_item[1])
            if jump <= allowed:
                return
            why = f"the arm's state jumped by {jump:.3g} (more than {allowed:.3g})"
        self.counters.increment("state_discontinuities")
        self._latch = None  # hold where the arm is now, not where the previous one was
        self._discontinuity = f"holding: {why}; release and engage again to go on"
        logger.warning("%s", self._discontinuity)

    def _decide(self, now: float) -> None:
        cfg = self.config
        if self._state is None:
            self._no_reference("no arm state received yet")
            return
        state, state_t = self._state
        age = now - state_t
        if age > cfg.state_timeout_s:
            self._no_reference(f"arm state is {age:.3f} s old (timeout {cfg.state_timeout_s} s)")
            return
        if self._discontinuity is not None:
            item = self._command
            if item is None or now - item[1] > cfg.command_timeout_s or not item[0].enabled:
                self._discontinuity = None  # the operator let go: the next engagement starts from here
            else:
                self._hold(state, StatusCode.STATE_DISCONTINUITY, self._discontinuity, item[0].seq)
                return
        if self._command is None:
            self._hold(state, StatusCode.STALE_COMMAND, "no operator command received yet", -1)
            return
        command, command_t = self._command
        verdict = judge(self._transit, command_t, now, timeout_s=cfg.command_timeout_s,
                        max_age_s=cfg.max_command_age_s, skew_bound_s=cfg.clock_skew_s)
        if verdict != Freshness.FRESH:
            self._hold(state, StatusCode.STALE_COMMAND, self._stale_text(verdict, command_t, now), command.seq)
            if verdict == Freshness.LATE:
                self.counters.increment("late_command_ticks")
            elif verdict == Freshness.FUTURE:
                self.counters.increment("future_command_ticks")
            return
        if not command.enabled:
            self._hold(state, StatusCode.OPERATOR_PAUSED, status_text(StatusCode.OPERATOR_PAUSED), command.seq)
            return
        self._latch = None
        if self._interpolator.step(now):
            self._published = None  # the commanded pose moved along its segment: a new reference
        pose = self._interpolator.pose_
        assert pose is not None  # a command was taken
        loaded = self._loaded
        if command.space != state.space:
            code = StatusCode.NO_MODEL if loaded is None else StatusCode.MODEL_ERROR
            self._pass(command, pose, state, code,
                       f"operator command space {command.space!r} differs from the arm state space {state.space!r}: "
                       "operator input passed through")
            return
        if loaded is None:
            self._pass(command, pose, state, StatusCode.NO_MODEL, status_text(StatusCode.NO_MODEL))
            return
        problem = self._model_problem(loaded, command, now)
        if problem is not None:
            self._pass(command, pose, state, StatusCode.MODEL_ERROR, problem + ": operator input passed through")
            return
        data = loaded.data
        inputs = ("assist", loaded, self._command, self._state, self._frames)
        if self._same_inputs(inputs):
            # A deadline tick with nothing new: ``data`` still holds this reference (assist_tick is a function of
            # these inputs alone), so it is not computed again.
            self.counters.increment("unchanged_ticks")
        else:
            assist_tick(loaded.model, data, loaded.frame_poses, state.pose, pose, command.covariance)
            if not _all_finite(data.reference, data.stiffness, data.damping):
                raise FloatingPointError(f"task model {loaded.model_id!r} gave a non-finite reference or gains")
        self.counters.increment("assist_ticks")
        model_id, version, text = self._model_ident
        self._set_status(StatusCode.NO_WARNING, text)
        self._publish(command.space, data, model_id, version, StatusCode.NO_WARNING, command.seq, state.seq, inputs)

    def _model_problem(self, loaded: LoadedModel, command: OperatorCommand, now: float) -> str | None:
        """Why the model cannot be used this tick, or None; fills ``loaded.frame_poses`` in the model's order."""
        if loaded.space_name != command.space:
            return f"{_model_name(loaded)} is for state space {loaded.space_name!r}, the operator commands " \
                f"{command.space!r}"
        if self._frames is None:
            return f"no TaskFrames received yet ({_model_name(loaded)} needs {list(loaded.task.frame_names)})"
        frames, frames_t = self._frames
        age = now - frames_t
        if age > self.config.frames_timeout_s:
            return f"TaskFrames are {age:.3f} s old (timeout {self.config.frames_timeout_s} s)"
        rows_for = self._rows_for
        if rows_for is None or rows_for[0] is not frames or rows_for[1] is not loaded:
            self._rows_for = (frames, loaded)
            self._rows_problem = self._reorder_frames(frames, loaded)
        return self._rows_problem

    @staticmethod
    def _reorder_frames(frames: TaskFrames, loaded: LoadedModel) -> str | None:
        if frames.space == loaded.space_name and tuple(frames.names) == loaded.task.frame_names:
            loaded.frame_poses[...] = frames.poses  # the model's order already (the usual case): no look-up
            return None
        name = _model_name(loaded)
        if frames.space != loaded.space_name:
            return f"TaskFrames are in state space {frames.space!r}, {name} in {loaded.space_name!r}"
        index = {frame: i for i, frame in enumerate(frames.names)}
        missing = [frame for frame in loaded.task.frame_names if frame not in index]
        if missing:
            return f"task frame {missing[0]!r} of {name} is missing from TaskFrames (it has {list(frames.names)})"
        rows = [index[frame] for frame in loaded.task.frame_names]
        np.take(frames.poses, rows, axis=0, out=loaded.frame_poses)
        return None

    def _stale_text(self, verdict: Freshness, received_t: float, now: float) -> str:
        cfg = self.config
        if verdict == Freshness.SILENT:
            return f"operator command is {now - received_t:.3f} s old (timeout {cfg.command_timeout_s} s)"
        if verdict == Freshness.FUTURE:
            return (f"operator command is stamped {-self._transit:.3f} s ahead of this site's clock, more than "
                    f"clock_skew_s ({cfg.clock_skew_s} s): synchronise the sites' clocks")
        age = command_age_s(self._transit, received_t, now, cfg.clock_skew_s)
        return (f"operator command left its source up to {age:.3f} s ago (max_command_age_s "
                f"{cfg.max_command_age_s} s; link latency about {self._latency.latency_s_:.3f} s)")

    def _pass(self, command: OperatorCommand, pose: np.ndarray, state: ArmState, code: StatusCode, text: str) -> None:
        pair = self._passthrough_pair(command.space)
        passthrough_tick(pair.model, pair.data, pose, command.covariance)
        self.counters.increment("passthrough_ticks")
        if code == StatusCode.MODEL_ERROR:
            self.counters.increment("model_error_ticks")
        self._set_status(code, text)
        inputs = ("pass", pair, code, self._command, self._state)
        self._publish(command.space, pair.data, "", 0, code, command.seq, state.seq, inputs)

    def _hold(self, state: ArmState, code: StatusCode, text: str, command_seq: int) -> None:
        latch = self._latch
        if latch is None or latch.space != state.space:
            pair = self._passthrough_pair(state.space)
            data = AssistData.for_model(pair.model)
            passthrough_tick(pair.model, data, state.pose, self._hold_covariance[state.space])
            latch = self._latch = _Latch(state.space, data)
            logger.info("holding at %s (%s)", np.array2string(state.pose, precision=4), text)
        self.counters.increment(_HOLD_COUNTERS[code])
        self._set_status(code, text)
        inputs = ("hold", latch, code, self._command, self._state)
        self._publish(state.space, latch.data, "", 0, code, command_seq, state.seq, inputs)

    def _no_reference(self, text: str) -> None:
        self._latch = None  # the arm holds by its own watchdog; hold again where it is once the state is back
        self._published = None
        self.counters.increment("stale_state_ticks")
        self._set_status(StatusCode.STALE_STATE, text)

    def _tick_failed(self, exc: Exception, now: float) -> None:
        self._published = None  # the failed computation may have written the buffers of the last reference
        self.counters.increment("tick_errors")
        if now >= self._next_error_log_t:
            suppressed = f" ({self._suppressed_errors} more since the last report)" if self._suppressed_errors else ""
            logger.error("tick failed, holding%s: %s: %s", suppressed, type(exc).__name__, exc, exc_info=exc)
            self._next_error_log_t = now + TICK_ERROR_LOG_PERIOD_S
            self._suppressed_errors = 0
        else:
            self._suppressed_errors += 1
        text = f"tick failed ({type(exc).__name__}: {exc}): holding"
        try:
            if self._state is None or now - self._state[1] > self.config.state_timeout_s:
                self._no_reference(text)
                return
            state = self._state[0]
            command_seq = self._command[0].seq if self._command is not None else -1
            self._hold(state, StatusCode.HOLDING, text, command_seq)
        except Exception:  # the hold itself failed: publish nothing, the arm's watchdog holds
            logger.debug("hold after a failed tick failed too", exc_info=True)
            self._set_status(StatusCode.HOLDING, text)

    def _set_status(self, code: StatusCode, text: str) -> None:
        if self._status[0] != code:
            logger.info("status %s: %s", code.name, text)
        self._status = (code, text)

    def _same_inputs(self, inputs: tuple[object, ...]) -> bool:
        """Whether ``inputs`` are, object for object, those of the last reference put."""
        published = self._published
        return published is not None and len(published) == len(inputs) and all(
            a is b for a, b in zip(published, inputs, strict=True))

    def _publish(
        self, space: str, data: AssistData, model_id: str, model_version: int, code: StatusCode, command_seq: int,
        state_seq: int, inputs: tuple[object, ...],
    ) -> None:
        """Put the reference in ``data``, computed from ``inputs``, unless the same one went out just before.

        A deadline tick that finds nothing new sends the same reference again (the protocol's minimum rate), but
        not within :data:`REPEAT_MIN_PERIODS` periods of the last put: the ticks a late loop catches up with, back
        to back, put it once.
        """
        now = self._last_tick_t
        if self._same_inputs(inputs) and now - self._last_put_t < self._repeat_s:
            self.counters.increment("repeats_skipped")
            return
        self._published, self._last_put_t = inputs, now
        # The Reference wraps the tick buffers (no copy); encoding copies their bytes into the payload.
        payload = Reference(
            space, data.reference, data.stiffness, data.damping, data.authority, model_id=model_id,
            model_version=model_version, status=code, command_seq=command_seq, state_seq=state_seq,
            seq=self._reference_seq, stamp_ns=time.time_ns(),
        ).encode()
        if self._unfused_command_t is not None and command_seq >= 0:
            self._command_to_reference_us += int(1e6 * (self.clock() - self._unfused_command_t))
            self._unfused_command_t = None
            self.counters.increment("commands_fused")
        self.put_reference(payload)
        self._reference_seq += 1
        self.counters.increment("references")

    # ---- status and health ----------------------------------------------------------------------------------
    def counter_snapshot(self) -> dict[str, int]:
        """The loop's counters and the inputs' (prefixed ``commands_``, ``states_``, ``frames_``)."""
        counts = self.counters.snapshot()
        for prefix, slot in (("commands", self.commands), ("states", self.states), ("frames", self.frames)):
            for name, value in slot.counters.snapshot().items():
                counts[f"{prefix}_{name}"] = value
        counts["tick_us_max"] = self._tick_us_max
        counts["tick_us_total"] = self._tick_us_total
        counts["command_to_reference_us_total"] = self._command_to_reference_us
        latency = self._latency.latency_s_
        counts["command_latency_us"] = int(1e6 * latency) if latency is not None else -1
        counts["command_transit_us"] = int(1e6 * self._transit)
        counts["models_replaced_before_use"] = self.handover.n_replaced_
        return counts

    def display_status(self, now: float) -> tuple[int, str]:
        """The status to show: the tick's, or ``MODEL_ERROR`` for a recent model reject if the tick is fine."""
        code, text = self._status
        if code in (StatusCode.NO_WARNING, StatusCode.NO_MODEL):
            reject = self.rejects.recent(now, self.config.model_error_display_s)
            if reject is not None:
                return StatusCode.MODEL_ERROR, reject
        return code, text

    def publish_status(self, now: float) -> None:
        """Publish a ``FusionStatus``.

        Its ``tick_us_max`` counter is the longest tick since the previous status, ``tick_us_total`` the time spent
        in ticks since the start, ``command_to_reference_us_total`` the sum over the ``commands_fused`` of the
        time from a command's arrival (its subscriber callback) to the put of the first reference naming it, all
        in us.
        """
        code, text = self.display_status(now)
        loaded = self._loaded
        message = FusionStatus(
            code, status_text=text, model_id=loaded.model_id if loaded else "",
            model_version=loaded.version if loaded else 0, counters=self.counter_snapshot(),
            seq=self._status_seq, stamp_ns=time.time_ns(),
        )
        self.put_status(message.encode())
        self._status_seq += 1
        self.counters.increment("status_messages")
        self._tick_us_max = 0

    def health(self) -> Health:
        """The service's ``Health`` (called on a Zenoh thread; reads the status the last tick set)."""
        now = self.clock()
        code, text = self.display_status(now)
        last = self._last_tick_t
        if last is None or now - last > LOOP_STALL_S:
            status, detail = "error", "the fusion loop is not ticking"
        elif code in _HEALTHY:
            status, detail = "ok", text
        else:
            status, detail = "degraded", f"{StatusCode(code).name}: {text}"
        return Health(SERVICE, status=status, detail=detail, uptime_s=max(0.0, now - self._started_t),
                      counters=self.counter_snapshot())

    # ---- pacing ---------------------------------------------------------------------------------------------
    def run(self, stop: threading.Event, deadline: float | None = None) -> None:
        """Tick every period, and when a command arrives, until ``stop`` is set or ``deadline`` (monotonic, s).

        The deadline ticks run on this thread, paced by ``next_t += period``; a command starts a tick at once on
        its own thread (:meth:`tick_on_input`), which moves the next deadline :data:`INPUT_DEADLINE_PERIODS`
        periods after it. A loop more than :data:`MAX_LAG_PERIODS` periods late skips ahead and counts an
        overrun.
        """
        debug_period = 10.0
        with self._lock:
            self._next_t = self._next_status = self.clock()
            next_debug = self._next_t + debug_period
            self._running = True
        try:
            while not stop.is_set():
                now = self.clock()
                if deadline is not None and now >= deadline:
                    break
                wait_s = self._next_t - now
                if wait_s > 0.0:
                    time.sleep(min(wait_s, MAX_WAIT_S))
                    continue  # look at stop, the deadline and a deadline a command's tick moved
                with self._lock:
                    now = self.clock()
                    if now < self._next_t:
                        continue  # a command's tick moved the deadline meanwhile
                    self._paced_tick(now, by_input=False)
                if now >= next_debug:
                    logger.debug("counters: %s", self.counter_snapshot())
                    next_debug = now + debug_period
        finally:
            with self._lock:
                self._running = False

    def tick_on_input(self) -> None:
        """Tick at once on the calling thread (the command's subscriber callback), if the rate bound lets it.

        Fusing on the thread the command arrived on spares it the hand-over to the loop's thread. Commands that
        come faster than the bound (:class:`~.state.RateBound`, ``max_rate_factor * rate_hz`` on average, bursts
        of :data:`WAKE_BURST`) are left to the next deadline tick, which takes the newest of them. Waits while
        another tick runs; does nothing unless :meth:`run` is pacing the loop.
        """
        with self._lock:
            if not self._running:
                return
            now = self.clock()
            if self._bound.delay_s(now) > 0.0:
                self.counters.increment("rate_limited_wakes")
                return
            self._paced_tick(now, by_input=True)

    def _paced_tick(self, now: float, by_input: bool) -> None:
        """A tick of :meth:`run` or :meth:`tick_on_input` (lock held): tick, status, the next deadline."""
        period = self._period
        self.tick(now)
        self._bound.consume(now)
        self.counters.increment("input_ticks" if by_input else "deadline_ticks")
        if now >= self._next_status:
            try:
                self.publish_status(now)
            except Exception:  # e.g. a Zenoh error while the session closes: the loop goes on
                logger.warning("could not publish the FusionStatus", exc_info=True)
            status_period = 1.0 / self.config.status_rate_hz
            self._next_status += status_period
            if self._next_status < now:
                self._next_status = now + status_period
        self._next_t = now + INPUT_DEADLINE_PERIODS * period if by_input else self._next_t + period
        if self.clock() - self._next_t > MAX_LAG_PERIODS * period:
            self.counters.increment("overruns")
            self._next_t = self.clock()


# ---------------------------------------------------------------------------------------------------------------
# Wiring
# ---------------------------------------------------------------------------------------------------------------


def main(config: Config, stop: threading.Event | None = None) -> int:
    """Run the service until ``stop`` is set, ``config.duration_s`` passes, or SIGINT/SIGTERM (main thread).

    Returns 0 after a clean stop. Set ``stop`` to stop it from another thread (e.g. a test running ``main``).
    """
    with ServiceRuntime(config.zenoh, stop) as runtime:
        _serve(runtime, Keys(config.namespace), config)
    logger.info("%s stopped", SERVICE)
    return 0


def _serve(runtime: ServiceRuntime, keys: Keys, config: Config) -> None:
    session, stop = runtime.session, runtime.stop
    counters = Counters(LOOP_COUNTERS)
    if config.wake_on_input:
        commands: LatestSlot[OperatorCommand] = WakingSlot(OperatorCommand, validate=_check_space_size)
    else:
        commands = LatestSlot(OperatorCommand, validate=_check_space_size)
    states = LatestSlot(ArmState, validate=_check_space_size)  # never wakes the loop: the next tick takes it
    frames = LatestSlot(TaskFrames, validate=_check_space_size)
    handover = ModelHandover()
    rejects = RejectLog()
    reference_pub = publisher_latest(session, keys.reference)
    status_pub = publisher_latest(session, keys.fusion_status, priority=zenoh.Priority.INTERACTIVE_HIGH)
    loop = FusionLoop(config, commands, states, frames, handover, rejects, counters, reference_pub.put,
                      status_pub.put)
    if isinstance(commands, WakingSlot):
        commands.on_kept = loop.tick_on_input
    loop.prewarm()
    loader = ModelLoader(session, keys, config, handover, rejects, counters)
    subscribers = [
        subscribe_latest(session, keys.operator_command, OperatorCommand, commands),
        subscribe_latest(session, keys.arm_state, ArmState, states),
        subscribe_latest(session, keys.task_frames, TaskFrames, frames),
        session.declare_subscriber(keys.active_model, loader.on_sample),
    ]
    logger.info(
        "%s: zenoh mode %s, listen %s, connect %s; subscribes %s, %s, %s, %s; publishes %s, %s; %.0f Hz, %s, "
        "timeouts state %.3f s, command %.3f s (silence) and %.3f s (age, clock skew up to %.3f s), frames %.3f s; "
        "commands interpolated over intervals up to %.3f s; task models from %s",
        SERVICE, config.zenoh.mode, list(config.zenoh.listen), list(config.zenoh.connect), keys.operator_command,
        keys.arm_state, keys.task_frames, keys.active_model, keys.reference, keys.fusion_status, config.rate_hz,
        f"woken by commands up to {config.max_rate_factor:g}x" if config.wake_on_input
        else "not woken by inputs", config.state_timeout_s, config.command_timeout_s, config.max_command_age_s,
        config.clock_skew_s, config.frames_timeout_s, config.command_interval_max_s,
        config.api_url or "nowhere (no --api-url)",
    )
    loader.start()
    deadline = None if config.duration_s is None else time.monotonic() + config.duration_s
    try:
        runtime.declare_health(keys, SERVICE, loop.health)
        loop.run(stop, deadline)
    finally:
        loader.stop(timeout_s=2 * config.model_query_timeout_s + 5.0)
        for subscriber in subscribers:
            subscriber.undeclare()
        reference_pub.undeclare()
        status_pub.undeclare()
        logger.info("%s: final counters %s", SERVICE, loop.counter_snapshot())
