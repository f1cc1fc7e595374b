"""The console's twin of the arm (:class:`teleassist.twin.Twin`): fed by the command loop, its model fetched over REST.

The twin assists with the model the robot site's fusion reports active (``FusionStatus``), fetched from
model-training, and with the last task frames received. It also measures itself: the arm state stamped ``s`` did what
the commands of time ``s - L`` asked for (``L`` the commands' transit: a reference's stamp less the time its command
was put), so it is compared with where the twin was at ``s - L`` and with what the console showed of the arm then.
"""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from typing import Any

import numpy as np

from teleassist.assist import warm_up
from teleassist.messages import ArmState, FusionStatus, Reference, TaskFrames
from teleassist.model_file import ModelFormatError, task_model_from_json
from teleassist.robots.registry import make_robot
from teleassist.spaces import pose_distances
from teleassist.training_client import TrainingApiError, TrainingClient
from teleassist.transport import Counters
from teleassist.twin import Twin

__all__ = ["TWIN_COUNTERS", "TwinRunner", "twin_runner"]

logger = logging.getLogger("teleassist.operator_console.twin")

FOLLOW_PERIOD_S = 0.1  # released: the twin is put where the arm is at most this often (inverse kinematics)
RETRY_S = 5.0  # a model that could not be fetched is asked for again after this long
HISTORY_S = 10.0  # how far back the twin's poses are kept, to meet the arm states that come back
SENT_KEPT = 2000  # put times of the last commands kept, to time the references that name them
TWIN_COUNTERS = ("twin_steps", "twin_models", "twin_fetch_errors", "twin_compared")


class TwinRunner:
    """Runs a :class:`~teleassist.twin.Twin` from the console's loop (one thread) and shows it (any thread).

    Parameters
    ----------
    robot : str
        The arm's name (:func:`teleassist.robots.registry.make_robot`); ``robot_kwargs`` its arguments.
    client : TrainingClient or None
        Where the model files come from; None: the twin passes the operator's command through.
    counters : Counters
        Gets :data:`TWIN_COUNTERS`.
    """

    def __init__(self, robot: str, client: TrainingClient | None, counters: Counters,
                 robot_kwargs: dict[str, Any] | None = None) -> None:
        self.twin = Twin(make_robot(robot, **(robot_kwargs or {})))
        # The compiled kernels load (or compile) here, before the loop: their first call would stall it
        warm_up(self.twin.space, self.twin.config)
        pose = self.twin.pose
        self.twin.advance(self.twin.dt_s, pose, np.eye(self.twin.space.n_tangent))
        self.twin.robot.reset()
        self.client = client
        self.counters = counters
        self._lock = threading.Lock()
        self._loaded: tuple[str, int] = ("", 0)
        self._fetching = False
        self._failed_at = -math.inf
        self._error = ""
        self._frames: TaskFrames | None = None
        self._last_t: float | None = None
        self._last_follow = -math.inf
        self._engaged = False
        self._history: collections.deque[tuple[int, np.ndarray]] = collections.deque()  # (wall ns, twin pose)
        self._shown: collections.deque[tuple[int, np.ndarray]] = collections.deque()  # (wall ns, arm pose shown)
        self._last_state: ArmState | None = None
        self._lead_ns: int | None = None  # the commands' transit: the newest reference's stamp less its command's put
        self._sent: collections.OrderedDict[int, int] = collections.OrderedDict()  # command seq -> wall ns put
        self._last_reference: Reference | None = None
        self._errors: collections.deque[tuple[int, float, float]] = collections.deque()  # (ns, twin, delayed)

    # -- the loop's side -----------------------------------------------------------------------------------------
    def on_tick(self, now: float, state: ArmState | None, frames: TaskFrames | None, fusion: FusionStatus | None,
                engaged: bool, command: np.ndarray | None, covariance: np.ndarray, command_seq: int = -1,
                reference: Reference | None = None) -> None:
        """One tick of the console's loop at ``now`` (monotonic, s), just after it put command ``command_seq``:
        follow or run, then compare (``reference``: the newest one from the fusion)."""
        self._model_from(fusion)
        with self._lock:
            self._transit(command_seq, reference)
            twin = self.twin
            if frames is not None and frames is not self._frames and frames.space == twin.space.name:
                self._frames = frames
                twin.set_frames(frames.names, frames.poses)
            dt = 0.0 if self._last_t is None else now - self._last_t
            self._last_t = now
            if state is not None and state.space == twin.space.name:
                if not engaged or command is None:
                    if now - self._last_follow >= FOLLOW_PERIOD_S or self._engaged:
                        twin.follow(state.pose)
                        self._last_follow = now
                elif command.shape == (twin.space.n_ambient,):
                    if not self._engaged:
                        twin.follow(state.pose)  # engaging: start from where the arm is
                    self.counters.increment("twin_steps", twin.advance(dt, command, covariance))
            self._engaged = engaged
            self._compare(state)

    def _transit(self, command_seq: int, reference: Reference | None) -> None:
        """Note when command ``command_seq`` was put; a new reference naming a noted command gives the transit."""
        if command_seq >= 0:
            self._sent[command_seq] = time.time_ns()
            while len(self._sent) > SENT_KEPT:
                self._sent.popitem(last=False)
        if reference is None or reference is self._last_reference:
            return
        self._last_reference = reference
        sent = self._sent.get(reference.command_seq)
        if sent is not None and 0 <= reference.stamp_ns - sent < HISTORY_S * 1e9:
            self._lead_ns = reference.stamp_ns - sent

    def _compare(self, state: ArmState | None) -> None:
        """Record the twin's pose now, and meet the arm state that came back with the twin's pose, and the arm state
        shown, when the commands it answers were made."""
        wall = time.time_ns()
        self._history.append((wall, self.twin.pose.copy()))
        for kept in (self._history, self._shown):
            while len(kept) > 1 and kept[0][0] < wall - HISTORY_S * 1e9:
                kept.popleft()
        if state is None or state is self._last_state or state.space != self.twin.space.name:
            return
        self._last_state = state
        self._shown.append((wall, np.array(state.pose)))  # what the console shows of the arm from now on
        if self._lead_ns is None:  # no reference named a command of this console yet
            return
        commanded_ns = state.stamp_ns - self._lead_ns  # when the commands this state answers were made
        while len(self._shown) > 1 and self._shown[1][0] <= commanded_ns:
            self._shown.popleft()
        twin_then = _at(self._history, commanded_ns)
        shown_then = _at(self._shown, commanded_ns)
        if twin_then is None or shown_then is None or not self._engaged:
            return
        space = self.twin.space.name
        self._errors.append((wall, pose_distances(space, twin_then, state.pose)[0],
                             pose_distances(space, shown_then, state.pose)[0]))
        while self._errors and self._errors[0][0] < wall - HISTORY_S * 1e9:
            self._errors.popleft()
        self.counters.increment("twin_compared")

    def ready(self, fusion: FusionStatus | None) -> bool:
        """Whether the twin assists with the model ``fusion`` reports active (its fetch started if need be)."""
        if fusion is None:
            return False
        self._model_from(fusion)
        with self._lock:
            return self._loaded == (fusion.model_id, int(fusion.model_version))

    def _model_from(self, fusion: FusionStatus | None) -> None:
        if fusion is None:
            return
        wanted = (fusion.model_id, int(fusion.model_version))
        with self._lock:
            if wanted == self._loaded or self._fetching:
                return
            if wanted[0] == "":
                self.twin.set_model(None)
                self._loaded, self._error = wanted, ""
                return
            if self.client is None or time.monotonic() - self._failed_at < RETRY_S:
                return
            self._fetching = True
        threading.Thread(target=self._fetch, args=(wanted,), name="operator-console-twin-model", daemon=True).start()

    def _fetch(self, wanted: tuple[str, int]) -> None:
        error = ""
        task = prepared = None
        try:
            task = task_model_from_json(self.client.model_document(*wanted))
            prepared = self.twin.prepare(task)  # off the loop and its lock: the first tick's set-up
        except (TrainingApiError, ModelFormatError, OSError) as exc:
            error = f"could not fetch {wanted[0]} v{wanted[1]} for the twin: {exc}"
        except ValueError as exc:
            error = f"the twin cannot use {wanted[0]} v{wanted[1]}: {exc}"
        with self._lock:
            self._fetching = False
            if prepared is not None:
                self.twin.set_model(task, prepared)
                self._loaded = wanted
                self.counters.increment("twin_models")
                logger.info("twin: assisting with %s v%d", *wanted)
            if error:
                self._failed_at = time.monotonic()
                self.counters.increment("twin_fetch_errors")
                logger.warning("%s", error)
            self._error = error

    # -- the page's side -----------------------------------------------------------------------------------------
    def errors(self) -> tuple[float, float, int] | None:
        """RMS position error (m) of the twin and of the arm state shown, when the commands were made, against
        the arm when it did what they asked, over the last :data:`HISTORY_S` of engaged time, and how many arm
        states that is; None before any."""
        with self._lock:
            if not self._errors:
                return None
            values = np.array([(t, d) for _, t, d in self._errors])
        twin, delayed = np.sqrt(np.mean(values**2, axis=0))
        return float(twin), float(delayed), len(values)

    def health_counters(self) -> dict[str, int]:
        """:meth:`errors` for the console's ``Health``: RMS errors in um (-1 before any)."""
        errors = self.errors()
        if errors is None:
            return {"twin_error_um_rms": -1, "delayed_error_um_rms": -1}
        return {"twin_error_um_rms": round(1e6 * errors[0]), "delayed_error_um_rms": round(1e6 * errors[1])}

    def view(self) -> dict:
        """The twin for the page: its pose, what it assists with, and how well it predicts the arm."""
        errors = self.errors()
        with self._lock:
            twin = self.twin
            return {
                "pose": twin.pose.tolist(), "status": self._error or twin.status, "engaged": self._engaged,
                "model": {"model_id": self._loaded[0], "version": self._loaded[1]} if self._loaded[0] else None,
                "error_m": None if errors is None else {"twin": errors[0], "delayed": errors[1], "n": errors[2]},
            }

    def pose(self) -> np.ndarray:
        with self._lock:
            return self.twin.pose.copy()


def _at(history: collections.deque[tuple[int, np.ndarray]], t_ns: int) -> np.ndarray | None:
    """The newest entry of ``history`` (oldest first) at or before ``t_ns``; None if all are later (searched from
    the newest: ``t_ns`` is a link's delay back)."""
    for t, pose in reversed(history):
        if t <= t_ns:
            return pose
    return None


def twin_runner(config: Any, counters: Counters) -> TwinRunner | None:
    """The twin of the console's ``config`` (``--twin``), its models from ``--api-url``; None without ``--twin``."""
    if not config.twin:
        return None
    client = TrainingClient(config.upload_url, config.api_token, config.namespace) if config.upload_url else None
    if client is None:
        logger.warning("--twin without --api-url: the twin passes the operator's command through (no model)")
    return TwinRunner(config.robot, client, counters, config.urdf_arm if config.robot == "urdf" else None)
