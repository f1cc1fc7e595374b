"""What the fusion loop holds between ticks, and the model hand-over from the loader thread.

- :class:`LoadedModel`: a validated task model with its :class:`~teleassist.assist.AssistModel` /
  :class:`~teleassist.assist.AssistData` pair, built and warmed off the tick thread by :func:`load_model`.
- :class:`ModelHandover`: the one-slot channel that carries a :class:`ModelUpdate` from the loader thread to the
  loop, which swaps it in between two ticks (a tick sees the old model or the new one, never a part).
- :func:`passthrough_pair`: the model/data pair of :func:`~teleassist.assist.passthrough_tick` (no learned
  model: the operator's command with the LQR gains of its own covariance, paper eq. (10) with the operator's
  Gaussian alone) for a state space.
- :class:`RejectLog`: the last rejected model, shown as ``MODEL_ERROR`` for a while.
- :class:`WakingSlot`: a one-slot input hand-over that also starts a tick, so that a new operator command is fused
  as soon as it arrives instead of at the next tick boundary.
- :class:`RateBound`: the token bucket that caps how often arriving inputs may wake the loop.
"""

from __future__ import annotations

import hashlib
import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import TypeVar

import numpy as np
from numpy.typing import NDArray

from teleassist.assist import (
    WARM_UP_VARIANCE,
    AssistConfig,
    AssistData,
    AssistModel,
    PassthroughTask,
    assist_tick,
    identity_state,
    passthrough_tick,
    warm_up,
)
from teleassist.freshness import CommandInterpolator
from teleassist.messages import ActiveModel, Message
from teleassist.model_file import ModelFormatError, TaskModel, task_model_from_json
from teleassist.spaces import StateSpace, pose_distances
from teleassist.transport import LatestSlot

__all__ = [
    "LoadedModel",
    "ModelHandover",
    "ModelUpdate",
    "PassthroughPair",
    "RateBound",
    "RejectLog",
    "WakingSlot",
    "identity_state",
    "load_model",
    "passthrough_pair",
    "state_jump",
    "warm_kernels",
]

Array = NDArray[np.float64]
M = TypeVar("M", bound=Message)



def state_jump(space: str, a: Array, b: Array) -> float:
    """How far apart two tool states of ``space`` are: the larger of the position distance (m) and the rotation
    angle (rad) between them (:func:`teleassist.spaces.pose_distances`)."""
    return max(pose_distances(space, a, b))


@dataclass(frozen=True)
class PassthroughPair:
    """The model/data pair of :func:`~teleassist.assist.passthrough_tick` for one state space."""

    model: AssistModel
    data: AssistData


def passthrough_pair(space: StateSpace, config: AssistConfig) -> PassthroughPair:
    """Build the passthrough model/data pair of ``space`` and run one tick to load the compiled kernels."""
    model = AssistModel.build(PassthroughTask(space), config)
    data = AssistData.for_model(model)
    passthrough_tick(model, data, identity_state(space), np.eye(space.n_tangent) * WARM_UP_VARIANCE)
    return PassthroughPair(model, data)


def warm_kernels(space: StateSpace, config: AssistConfig) -> None:
    """:func:`teleassist.assist.warm_up` and one interpolated command: every compiled kernel of a fusion tick.

    The compiled kernels are compiled (or loaded from numba's disk cache) on their first call in a process, holding
    the interpreter lock meanwhile (seconds when the cache is cold); doing it at start-up keeps that out of the
    loop.
    """
    warm_up(space, config)
    x = identity_state(space)
    interpolator = CommandInterpolator(1.0)  # and the commands' interpolation (one kernel for every space)
    interpolator.command(space, x, 0, 0.0)
    interpolator.command(space, x, 10**8, 0.0)
    interpolator.step(0.05)


@dataclass(frozen=True)
class LoadedModel:
    """A task model ready for the tick.

    Attributes
    ----------
    task : TaskModel
        The validated model.
    model : AssistModel
        Built once from ``task``, never modified.
    data : AssistData
        The loop's own tick buffers.
    frame_poses : ndarray of shape (n_frames, n_ambient)
        The loop's buffer for the task frames' poses in ``task.frame_names`` order.
    sha256 : str
        SHA-256 of the model document (hex).
    origin : str
        How it arrived: ``"put"`` or ``"query"``.
    """

    task: TaskModel
    model: AssistModel
    data: AssistData
    frame_poses: Array
    sha256: str
    origin: str

    @property
    def model_id(self) -> str:
        return self.task.model_id

    @property
    def version(self) -> int:
        return int(self.task.version)

    @property
    def space_name(self) -> str:
        return self.task.space.name


def load_model(message: ActiveModel, config: AssistConfig, origin: str = "put") -> LoadedModel:
    """Validate an announced model document, build its tick pair and warm the compiled kernels.

    The expensive part of a model switch (validation, the model part of the Model/Data split, the first call of
    each compiled kernel) happens here, on the loader thread. The warm-up tick runs on a throw-away
    :class:`~teleassist.assist.AssistData` at the identity frames, with the first component's mean as the state
    and the command.

    Parameters
    ----------
    message : ActiveModel
        A decoded announcement with a non-empty ``document``.
    config : AssistConfig
        The controller settings of the assistance.
    origin : str, default="put"

    Returns
    -------
    loaded : LoadedModel

    Raises
    ------
    ModelFormatError
        If the document is not a valid model file, or does not match the announcement's ``model_id`` /
        ``model_version``.
    """
    task = task_model_from_json(message.document)
    if message.model_id and message.model_id != task.model_id:
        raise ModelFormatError(
            f"ActiveModel.model_id {message.model_id!r} does not match the document's model_id {task.model_id!r}"
        )
    if message.model_version and message.model_version != task.version:
        raise ModelFormatError(
            f"ActiveModel.model_version {message.model_version} does not match the document's version "
            f"{task.version}"
        )
    model = AssistModel.build(task, config)
    space = task.space
    frames = np.tile(identity_state(space), (task.n_frames, 1))
    state = np.array(task.means[0, 0], dtype=float)
    assist_tick(
        model, AssistData.for_model(model), frames, state, state, np.eye(space.n_tangent) * WARM_UP_VARIANCE
    )
    return LoadedModel(
        task=task,
        model=model,
        data=AssistData.for_model(model),
        frame_poses=np.zeros((task.n_frames, space.n_ambient)),
        sha256=hashlib.sha256(message.document).hexdigest(),
        origin=origin,
    )


@dataclass(frozen=True)
class ModelUpdate:
    """What the loader hands over: a ready model, or ``loaded=None`` for "no active model"."""

    loaded: LoadedModel | None
    origin: str


class ModelHandover:
    """One-slot, thread-safe channel from the loader thread to the loop; the newest update wins."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._item: ModelUpdate | None = None
        self.n_replaced_ = 0

    def put(self, update: ModelUpdate) -> None:
        """Offer ``update``, replacing one the loop has not taken yet."""
        with self._lock:
            if self._item is not None:
                self.n_replaced_ += 1
            self._item = update

    def take(self) -> ModelUpdate | None:
        """The pending update, emptying the slot; None if there is none."""
        with self._lock:
            item, self._item = self._item, None
        return item


class RejectLog:
    """The last rejected model announcement, with the receiver's monotonic time of the rejection."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._last: tuple[str, float] | None = None

    def record(self, text: str, now: float) -> None:
        with self._lock:
            self._last = (text, now)

    def recent(self, now: float, window_s: float) -> str | None:
        """The text of a rejection less than ``window_s`` old, else None."""
        with self._lock:
            last = self._last
        if last is None or now - last[1] > window_s:
            return None
        return last[0]


# ---------------------------------------------------------------------------------------------------------------
# Waking the loop when an input arrives
# ---------------------------------------------------------------------------------------------------------------


class WakingSlot(LatestSlot[M]):
    """A :class:`~teleassist.transport.LatestSlot` that calls :attr:`on_kept` whenever it keeps a message.

    The fusion sets :attr:`on_kept` to its loop's ``tick_on_input``: a kept command is fused at once on the thread
    it arrived on. Rejected, duplicate and out-of-order messages call nothing.

    Parameters
    ----------
    message_cls : type of Message
    **kwargs
        Passed to :class:`~teleassist.transport.LatestSlot` (``validate``, ``ordered``, ``counters``, ``clock``).
    """

    def __init__(self, message_cls: type[M], **kwargs: object) -> None:
        super().__init__(message_cls, **kwargs)  # type: ignore[arg-type]
        self.on_kept: Callable[[], object] | None = None

    def offer(self, payload: bytes, stream: str = "", sender: str = "") -> bool:
        """:meth:`LatestSlot.offer <teleassist.transport.LatestSlot.offer>`, then :attr:`on_kept` if kept."""
        kept = super().offer(payload, stream, sender)
        on_kept = self.on_kept
        if kept and on_kept is not None:
            on_kept()
        return kept


class RateBound:
    """Token bucket bounding the rate of input-driven ticks: ``burst`` at once, ``rate_hz`` on average.

    Every tick takes a token (none below zero); an input-driven tick waits until one is there, and the inputs
    that arrive meanwhile are coalesced by the one-slot hand-overs (the newest wins). Over any interval of
    length ``T`` at most ``burst + rate_hz * T`` ticks find a token. Pure bookkeeping on the caller's clock,
    not thread-safe (the loop's own).

    Parameters
    ----------
    rate_hz : float
        Refill rate, in tokens per s (> 0).
    burst : int, default=2
        Bucket size: ticks allowed back to back after a quiet spell (>= 1).
    now : float, default=0.0
        Clock reading (s) at which the bucket is full.
    """

    #: A token count within this of a whole token counts as whole (refills accumulate rounding errors).
    TOLERANCE = 1e-9

    def __init__(self, rate_hz: float, burst: int = 2, now: float = 0.0) -> None:
        if isinstance(rate_hz, bool) or not isinstance(rate_hz, int | float) or not math.isfinite(rate_hz) \
                or rate_hz <= 0:
            raise ValueError(f"rate_hz must be a positive finite number, got {rate_hz!r}")
        if type(burst) is not int or burst < 1:
            raise ValueError(f"burst must be an int >= 1, got {burst!r}")
        self.rate_hz = rate_hz
        self.burst = burst
        self._tokens = float(burst)
        self._t = now

    def _refill(self, now: float) -> None:
        if now > self._t:
            self._tokens = min(float(self.burst), self._tokens + (now - self._t) * self.rate_hz)
            self._t = now

    def delay_s(self, now: float) -> float:
        """Time (s) from ``now`` until a token is there; 0.0 if one is there now."""
        self._refill(now)
        missing = 1.0 - self._tokens
        return 0.0 if missing <= self.TOLERANCE else missing / self.rate_hz

    def consume(self, now: float) -> None:
        """Take a token for a tick at ``now`` (the count stays >= 0)."""
        self._refill(now)
        self._tokens = max(0.0, self._tokens - 1.0)
