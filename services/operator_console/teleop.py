"""The web console's teleoperation loop: the browser's jog input in, ``OperatorCommand`` out, at a fixed rate.

:class:`Teleop` owns the command (the dead-man and clutch, jogging, recordings); :class:`InputBoard` holds each
browser's input and who has control; :class:`OperatorSettings` what the operator tunes. How the loop decides and
what the page reads: ``docs/design/operator-console.md``.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import zenoh

from teleassist.demonstration_io import demonstration_to_json
from teleassist.demonstrations import Demonstration
from teleassist.keys import SERVICES, Keys
from teleassist.messages import (
    ArmState,
    FusionStatus,
    Health,
    OperatorCommand,
    Reference,
    StatusCode,
    TaskFrames,
    status_text,
)
from teleassist.recorder import DemonstrationRecorder
from teleassist.spaces import StateSpace, space_from_name
from teleassist.transport import Counters, LatestSlot, declare_health, publisher_latest, subscribe_latest
from teleassist_services.operator_console.display import ContinuousOrientation, dof_labels
from teleassist_services.operator_console.jog import ROTATION_FRAMES, JogIntegrator, JogSettings
from teleassist_services.operator_console.twin import TWIN_COUNTERS, TwinRunner

__all__ = [
    "ConsoleError",
    "InputBoard",
    "OperatorInput",
    "OperatorSettings",
    "SceneView",
    "Teleop",
]

logger = logging.getLogger("teleassist.operator_console.teleop")

SERVICE_NAME = "operator-console"
SOURCE = "operator-console-web"

#: A loop behind its deadline by more than this many periods skips ahead (and counts an overrun).
OVERRUN_PERIODS = 5

#: FusionStatus comes at 10 Hz by default: older than this it is shown as stale, in s.
FUSION_STATUS_TIMEOUT_S = 1.0

#: TaskFrames come at 100 Hz by default: older than this they are shown as stale, in s.
FRAMES_TIMEOUT_S = 1.0

#: Bounds of the operator's variance settings, in m^2 and rad^2.
VARIANCE_RANGE = (1e-6, 10.0)

COUNTER_NAMES = ("ticks", "overruns", "commands", "engagements", "input_rejected", "recorded_samples", *TWIN_COUNTERS)


class ConsoleError(ValueError):
    """A request from the page that cannot be done now; the message says why (shown to the operator)."""


@dataclass(frozen=True)
class OperatorInput:
    """One browser's latest input.

    Parameters
    ----------
    twist : ndarray of shape (6,)
        Jog deflections ``(vx, vy, vz, wx, wy, wz)`` in ``[-1, 1]``.
    deadman : bool
        The dead-man switch is held.
    fine : bool
        Fine (slow) jogging.
    source : str
        Input device: ``"keyboard"``, ``"gamepad"``, ``"pointer"``, ...
    received : float
        Arrival time on the console's monotonic clock, in s.
    """

    twist: np.ndarray
    deadman: bool
    fine: bool
    source: str
    received: float


class InputBoard:
    """The latest input of every connected browser; one of them at a time has control.

    A browser takes control when it presses the dead-man while no other browser holds it, and keeps it until it
    releases the dead-man, disconnects or goes silent for ``timeout_s``. The others' input is ignored meanwhile.

    Parameters
    ----------
    timeout_s : float
        Input older than this counts as released, in s.
    clock : callable, default=time.monotonic
    """

    def __init__(self, timeout_s: float, clock: Callable[[], float] = time.monotonic) -> None:
        self.timeout_s = timeout_s
        self.clock = clock
        self._lock = threading.Lock()
        self._inputs: dict[str, OperatorInput] = {}
        self._owner: str | None = None

    def update(self, client: str, twist: Any, deadman: Any, fine: Any = False, source: Any = "") -> None:
        """Store ``client``'s input.

        Raises
        ------
        ConsoleError
            If ``twist`` is not 6 finite numbers or ``deadman`` / ``fine`` are not booleans.
        """
        try:
            values = np.asarray(twist, dtype=float)
        except (TypeError, ValueError):
            raise ConsoleError(f"twist must be 6 numbers in [-1, 1], got {twist!r}") from None
        if values.shape != (6,) or not np.isfinite(values).all():
            raise ConsoleError(f"twist must be 6 finite numbers in [-1, 1], got {twist!r}")
        if not isinstance(deadman, bool) or not isinstance(fine, bool):
            raise ConsoleError(f"deadman and fine must be booleans, got {deadman!r} and {fine!r}")
        item = OperatorInput(np.clip(values, -1.0, 1.0), deadman, fine, str(source)[:32], self.clock())
        with self._lock:
            self._inputs[client] = item

    def remove(self, client: str) -> None:
        """Forget ``client`` (its websocket closed)."""
        with self._lock:
            self._inputs.pop(client, None)
            if self._owner == client:
                self._owner = None

    def release(self, client: str) -> None:
        """Mark ``client``'s dead-man as released (the page's pause button) until its next input."""
        with self._lock:
            item = self._inputs.get(client)
            if item is not None:
                self._inputs[client] = replace(item, deadman=False, twist=np.zeros(6))
            if self._owner == client:
                self._owner = None

    def effective(self, now: float | None = None) -> tuple[OperatorInput | None, str | None]:
        """The input in control now and its client, or ``(None, None)`` when nobody holds the dead-man."""
        now = self.clock() if now is None else now
        with self._lock:
            def holding(client: str | None) -> bool:
                item = self._inputs.get(client) if client is not None else None
                return item is not None and item.deadman and now - item.received <= self.timeout_s

            if not holding(self._owner):
                self._owner = next((c for c in self._inputs if holding(c)), None)
            if self._owner is None:
                return None, None
            return self._inputs[self._owner], self._owner

    def owner(self) -> str | None:
        with self._lock:
            return self._owner

    def latest(self, client: str) -> OperatorInput | None:
        with self._lock:
            return self._inputs.get(client)


@dataclass(frozen=True)
class OperatorSettings:
    """What the operator tunes on the page: the jog speeds and the operator's Gaussian.

    Parameters
    ----------
    jog : JogSettings
    position_variance : float
        Variance of the operator's Gaussian per position coordinate, in m^2 (the inverse of the operator's
        weight in the product of Gaussians, paper eq. 8).
    orientation_variance : float
        Per orientation coordinate, in rad^2.
    """

    jog: JogSettings = field(default_factory=JogSettings)
    position_variance: float = 1e-2  # in m^2
    orientation_variance: float = 1e-2  # in rad^2

    def __post_init__(self) -> None:
        low, high = VARIANCE_RANGE
        for name in ("position_variance", "orientation_variance"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and low <= value <= high):
                raise ValueError(f"{name} must be a number in [{low:g}, {high:g}], got {value!r}")

    def covariance(self, space: StateSpace) -> np.ndarray:
        """Diagonal covariance of the operator's Gaussian in tangent coordinates, shape (n_tangent, n_tangent)."""
        variances = []
        for part in space.parts:
            v = self.position_variance if part.kind == "R" else self.orientation_variance
            variances += [v] * part.n_tangent
        return np.diag(variances)

    def to_dict(self) -> dict:
        return {
            "linear_speed": self.jog.linear_speed, "angular_speed": self.jog.angular_speed,
            "fine_scale": self.jog.fine_scale, "rotation_frame": self.jog.rotation_frame,
            "max_lead": self.jog.max_lead, "position_variance": self.position_variance,
            "orientation_variance": self.orientation_variance,
        }

    def updated(self, changes: dict) -> OperatorSettings:
        """A copy with ``changes`` (keys of :meth:`to_dict`) applied.

        Raises
        ------
        ConsoleError
            For an unknown key or an invalid value.
        """
        jog_keys = {"linear_speed", "angular_speed", "fine_scale", "rotation_frame", "max_lead"}
        own_keys = {"position_variance", "orientation_variance"}
        unknown = sorted(set(changes) - jog_keys - own_keys)
        if unknown:
            raise ConsoleError(f"unknown setting {unknown[0]!r}; settings are {sorted(jog_keys | own_keys)}")
        for key, value in changes.items():
            if key == "rotation_frame":
                if value not in ROTATION_FRAMES:
                    raise ConsoleError(f"rotation_frame must be one of {list(ROTATION_FRAMES)}, got {value!r}")
            elif not (value is None and key == "max_lead") and (isinstance(value, bool)
                                                                 or not isinstance(value, int | float)):
                raise ConsoleError(f"{key} must be a number, got {value!r}")
        try:
            jog = replace(self.jog, **{k: v for k, v in changes.items() if k in jog_keys})
            return replace(self, jog=jog, **{k: float(v) for k, v in changes.items() if k in own_keys})
        except ValueError as exc:
            raise ConsoleError(str(exc)) from None


@dataclass(frozen=True)
class SceneView:
    """What the 3D view draws, copied from the newest messages (None: not received or stale)."""

    space: str | None
    arm_pose: np.ndarray | None
    joint_positions: np.ndarray | None
    frames: dict[str, np.ndarray]
    command_pose: np.ndarray | None
    engaged: bool
    reference_pose: np.ndarray | None
    twin_pose: np.ndarray | None = None


class Teleop:
    """The web console's Zenoh side and its command loop.

    Parameters
    ----------
    keys : Keys
    rate_hz : float
        Command rate.
    settings : OperatorSettings
        Initial settings.
    state_timeout_s : float
        An arm state older than this is stale: the operator cannot be engaged, in s.
    input_timeout_s : float
        A browser's input older than this counts as a released dead-man, in s.
    record_rate_hz : float
        Sample rate of recordings.
    frame : str
        The task frame recordings are meant for (metadata).
    """

    def __init__(
        self,
        keys: Keys,
        *,
        rate_hz: float = 100.0,
        settings: OperatorSettings | None = None,
        state_timeout_s: float = 0.5,
        input_timeout_s: float = 0.5,
        record_rate_hz: float = 100.0,
        frame: str = "surface",
    ) -> None:
        self.keys = keys
        self.rate_hz = rate_hz
        self.state_timeout_s = state_timeout_s
        self.record_rate_hz = record_rate_hz
        self.frame = frame
        self.inputs = InputBoard(input_timeout_s)
        self.counters = Counters(COUNTER_NAMES)
        self.states: LatestSlot[ArmState] = LatestSlot(ArmState)
        self.task_frames: LatestSlot[TaskFrames] = LatestSlot(TaskFrames)
        self.fusion: LatestSlot[FusionStatus] = LatestSlot(FusionStatus)
        self.references: LatestSlot[Reference] = LatestSlot(Reference)
        self.started = time.monotonic()
        self._lock = threading.Lock()
        self._settings = settings or OperatorSettings()
        self._alive: dict[str, bool] = dict.fromkeys(SERVICES, False)
        self._alive[SERVICE_NAME] = True
        # Written by the loop, read by snapshot() / scene_view(), under _lock.
        self._space: StateSpace | None = None
        self._command: np.ndarray | None = None
        self._command_seq = -1
        self._engaged = False
        self._reason = "waiting for the arm's state"
        self._recording: DemonstrationRecorder | None = None
        self._recording_started = 0.0  # monotonic, in s
        self._last_demo: Demonstration | None = None
        self._last_demo_document: bytes | None = None
        self._uploaded: dict | None = None
        self._plot: ContinuousOrientation | None = None
        self._plot_lock = threading.Lock()
        self.viewer_status: Callable[[], dict] = lambda: {"scene": "none", "meshes": "none", "clients": 0}
        self.twin: TwinRunner | None = None  # the arm's twin (--twin), run by the loop

    # -- operator requests (any thread) ---------------------------------------------------------------------------
    @property
    def settings(self) -> OperatorSettings:
        with self._lock:
            return self._settings

    def update_settings(self, changes: dict) -> OperatorSettings:
        """Apply the page's changes; raises :class:`ConsoleError` for an invalid one (nothing changes then)."""
        with self._lock:
            self._settings = self._settings.updated(changes)
            return self._settings

    def start_recording(self, name: str) -> dict:
        """Start recording a demonstration called ``name``.

        Raises
        ------
        ConsoleError
            If a recording runs already, the name is empty or too long, or there is no fresh arm state.
        """
        name = str(name).strip()
        if not name or len(name) > 128:
            raise ConsoleError("the recording needs a name of 1 to 128 characters")
        state = self._fresh_state(time.monotonic())
        if state is None:
            raise ConsoleError("cannot record: no fresh arm state (is arm-simulation running?)")
        with self._lock:
            if self._recording is not None:
                raise ConsoleError(f"the recording {self._recording.name!r} is still running: stop it first")
            self._recording = DemonstrationRecorder(name, space_from_name(state.space), self.record_rate_hz)
            self._recording_started = time.monotonic()
        logger.info("recording %r started", name)
        return self.recording_status()

    def stop_recording(self) -> dict:
        """Stop the recording and build its demonstration (kept for :meth:`pending_upload`).

        Raises
        ------
        ConsoleError
            If no recording runs, or it holds fewer than 2 samples (nothing is kept then).
        """
        with self._lock:
            recording, self._recording = self._recording, None
        if recording is None:
            raise ConsoleError("no recording is running")
        try:
            demo = recording.demonstration({"recorded_by": SERVICE_NAME, "source": "teleoperation",
                                            "task_frame": self.frame})
        except ValueError as exc:
            raise ConsoleError(f"the recording {recording.name!r} is not a valid demonstration: {exc}") from None
        document = demonstration_to_json(demo)
        with self._lock:
            self._last_demo, self._last_demo_document, self._uploaded = demo, document, None
        logger.info("recording %r stopped: %d samples, %.2f s", demo.name, demo.n_samples, demo.duration)
        return self.recording_status()

    def pending_upload(self) -> tuple[Demonstration, bytes]:
        """The last stopped recording and its JSON document; raises :class:`ConsoleError` if there is none."""
        with self._lock:
            if self._last_demo is None or self._last_demo_document is None:
                raise ConsoleError("no stopped recording to upload: record one first")
            return self._last_demo, self._last_demo_document

    def mark_uploaded(self, public: dict) -> None:
        with self._lock:
            self._uploaded = public

    def recording_status(self) -> dict:
        with self._lock:
            rec, demo, uploaded = self._recording, self._last_demo, self._uploaded
            now = time.monotonic()
            return {
                "active": rec is not None,
                "name": rec.name if rec else None,
                "n_samples": rec.n_samples if rec else 0,
                "duration_s": (now - self._recording_started) if rec else 0.0,
                "last": None if demo is None else {
                    "name": demo.name, "space": demo.space.name, "n_samples": demo.n_samples,
                    "duration_s": demo.duration, "frames": list(demo.frame_names),
                },
                "uploaded": uploaded,
            }

    # -- liveliness -----------------------------------------------------------------------------------------------
    def on_liveliness(self, sample: zenoh.Sample) -> None:
        """Liveliness subscriber callback: a service's token appeared or went away."""
        try:
            service = self.keys.service_from_key(str(sample.key_expr))
            if service is not None:
                with self._lock:
                    self._alive[service] = sample.kind == zenoh.SampleKind.PUT
        except Exception:  # never raise in a Zenoh callback
            logger.exception("liveliness callback failed")

    # -- the loop -------------------------------------------------------------------------------------------------
    def _fresh_state(self, now: float) -> ArmState | None:
        item = self.states.peek()
        if item is None or now - item[1] > self.state_timeout_s:
            return None
        return item[0]

    def health(self) -> Health:
        with self._lock:
            detail = self._reason
        counters = self.counters.snapshot()
        if self.twin is not None:
            counters |= self.twin.health_counters()
        return Health(service=SERVICE_NAME, status="ok", detail=detail, uptime_s=time.monotonic() - self.started,
                      counters=counters)

    def run(self, session: zenoh.Session, stop: threading.Event) -> None:
        """Declare the subscriptions and the publisher, and run the loop until ``stop`` is set."""
        subs = [
            subscribe_latest(session, self.keys.arm_state, ArmState, self.states),
            subscribe_latest(session, self.keys.task_frames, TaskFrames, self.task_frames),
            subscribe_latest(session, self.keys.fusion_status, FusionStatus, self.fusion),
            subscribe_latest(session, self.keys.reference, Reference, self.references),
        ]
        alive = session.liveliness().declare_subscriber(self.keys.alive_any, self.on_liveliness, history=True)
        publisher = publisher_latest(session, self.keys.operator_command)
        try:
            with declare_health(session, self.keys, SERVICE_NAME, self.health):
                self._loop(publisher, stop)
        finally:
            alive.undeclare()
            for s in subs:
                s.undeclare()
            publisher.undeclare()

    def _loop(self, publisher: zenoh.Publisher, stop: threading.Event) -> None:
        dt = 1.0 / self.rate_hz
        jog: JogIntegrator | None = None
        seq = 0
        next_t = time.monotonic()
        while not stop.is_set():
            now = time.monotonic()
            state = self._fresh_state(now)
            given, _ = self.inputs.effective(now)
            settings = self.settings
            if state is not None and (jog is None or jog.space.name != state.space):
                jog = JogIntegrator(space_from_name(state.space), state.pose)
                with self._plot_lock:
                    self._plot = ContinuousOrientation(jog.space)
                with self._lock:
                    self._space = jog.space
            engaged = state is not None and given is not None
            if jog is not None:
                if engaged and not self._engaged:
                    jog.reset(state.pose)  # the clutch: start from where the arm is
                    self.counters.increment("engagements")
                if engaged:
                    jog.step(given.twist, dt, settings.jog, fine=given.fine, anchor=state.pose)
                elif state is not None:
                    jog.reset(state.pose)  # released: the command follows the arm
                publisher.put(OperatorCommand(
                    seq=seq, space=jog.space.name, pose=jog.pose_, covariance=settings.covariance(jog.space),
                    enabled=engaged, source=SOURCE,
                ).encode())
                self.counters.increment("commands")
                seq += 1
                if self.twin is not None:
                    frames, fusion, ref = self.task_frames.peek(), self.fusion.peek(), self.references.peek()
                    self.twin.on_tick(now, state, frames and frames[0], fusion and fusion[0], engaged, jog.pose_,
                                      settings.covariance(jog.space), seq - 1, ref and ref[0])
            if state is None:
                reason = "no arm state: the dead-man is ignored (is arm-simulation running?)"
            elif given is None:
                reason = "dead-man released: the fusion holds the arm"
            else:
                reason = f"engaged ({given.source or 'input'})"
            with self._lock:
                self._engaged = engaged
                self._reason = reason
                self._command = None if jog is None else jog.pose_.copy()
                self._command_seq = seq - 1
                # Under the lock: stop_recording() must not build the demonstration in the middle of a sample.
                if self._recording is not None and state is not None:
                    frames = self.task_frames.peek()
                    if self._recording.offer(now - self._recording_started, state,
                                             None if frames is None else frames[0]):
                        self.counters.increment("recorded_samples")
            self.counters.increment("ticks")
            next_t += dt
            late = time.monotonic() - next_t
            if late > OVERRUN_PERIODS * dt:
                self.counters.increment("overruns")
                next_t = time.monotonic()
            stop.wait(max(0.0, next_t - time.monotonic()))

    # -- what the page and the 3D view read -----------------------------------------------------------------------
    def scene_view(self) -> SceneView:
        now = time.monotonic()
        state = self._fresh_state(now)
        frames = self.task_frames.peek()
        reference = self.references.peek()
        with self._lock:
            command = None if self._command is None else self._command.copy()
            engaged = self._engaged
            space = self._space
        frame_poses = {}
        if frames is not None and now - frames[1] <= FRAMES_TIMEOUT_S:
            frame_poses = {n: np.array(p) for n, p in zip(frames[0].names, frames[0].poses, strict=True)}
        ref_pose = None
        if reference is not None and now - reference[1] <= self.state_timeout_s:
            ref_pose = np.array(reference[0].pose)
        return SceneView(
            space=None if space is None else space.name,
            arm_pose=None if state is None else np.array(state.pose),
            joint_positions=None if state is None else np.array(state.joint_positions),
            frames=frame_poses,
            command_pose=command,
            engaged=engaged,
            reference_pose=ref_pose,
            twin_pose=None if self.twin is None else self.twin.pose(),
        )

    def snapshot(self, client: str | None = None) -> dict:
        """The console's state for the page, as JSON-ready values (see ``static/console.js``)."""
        now = time.monotonic()
        state_item = self.states.peek()
        frames_item = self.task_frames.peek()
        fusion_item = self.fusion.peek()
        ref_item = self.references.peek()
        with self._lock:
            space = self._space
            command = None if self._command is None else self._command.copy()
            command_seq = self._command_seq
            engaged = self._engaged
            reason = self._reason
            settings = self._settings
            alive = dict(self._alive)
        owner = self.inputs.owner()
        mine = self.inputs.latest(client) if client is not None else None
        with self._plot_lock:
            plot = self._plot
            arm = _arm_view(state_item, now, self.state_timeout_s, space, plot)
            reference = _reference_view(ref_item, now, self.state_timeout_s, space, plot)
            command_view = None
            if command is not None and space is not None and command.shape == (space.n_ambient,):
                command_view = {"pose": command.tolist(), "enabled": engaged, "seq": command_seq,
                                **_plot_values(space, plot, "command", command)}
        frames = None
        if frames_item is not None:
            message, received = frames_item
            frames = {"names": list(message.names), "poses": message.poses.tolist(), "age_s": now - received,
                      "fresh": now - received <= FRAMES_TIMEOUT_S}
        fusion = None
        if fusion_item is not None:
            message, received = fusion_item
            fusion = {"status": int(message.status), "status_name": _status_name(message.status),
                      "status_text": message.status_text or status_text(message.status),
                      "model_id": message.model_id, "model_version": message.model_version,
                      "age_s": now - received, "fresh": now - received <= FUSION_STATUS_TIMEOUT_S}
        return {
            "t": now - self.started,
            "namespace": self.keys.namespace,
            "space": None if space is None else space.name,
            "dof_labels": [] if space is None else dof_labels(space),
            "arm": arm,
            "frames": frames,
            "command": command_view,
            "reference": reference,
            "fusion": fusion,
            "operator": {
                "engaged": engaged, "reason": reason, "has_control": owner is not None and owner == client,
                "other_has_control": owner is not None and owner != client,
                "input_age_s": None if mine is None else now - mine.received,
            },
            "settings": settings.to_dict(),
            "recording": self.recording_status(),
            "services": alive,
            "notices": _notices(arm, fusion, reference, engaged, reason, alive),
            "viewer": self.viewer_status(),
            "twin": None if self.twin is None else self.twin.view(),
        }


def _status_name(status: int) -> str:
    try:
        return StatusCode(int(status)).name
    except ValueError:
        return f"STATUS_{int(status)}"


def _plot_values(space: StateSpace, plot: ContinuousOrientation | None, stream: str, pose: np.ndarray) -> dict:
    position = [float(v) for part in space.parts if part.kind == "R" for v in pose[space.ambient_slice(part.name)]]
    orientation = plot(stream, pose) if plot is not None and plot.space.name == space.name else []
    return {"position": position, "orientation": orientation}


def _arm_view(item, now: float, timeout_s: float, space: StateSpace | None, plot) -> dict | None:
    if item is None:
        return None
    message, received = item
    view = {
        "pose": message.pose.tolist(), "mode": message.mode, "status": int(message.status),
        "status_name": _status_name(message.status),
        "status_text": message.status_text or status_text(message.status), "age_s": now - received,
        "fresh": now - received <= timeout_s, "space": message.space,
        "n_joints": int(message.joint_positions.shape[0]),
    }
    if space is not None and message.space == space.name:
        view.update(_plot_values(space, plot, "arm", message.pose))
    return view


def _reference_view(item, now: float, timeout_s: float, space: StateSpace | None, plot) -> dict | None:
    if item is None:
        return None
    message, received = item
    view = {
        "pose": message.pose.tolist(), "authority": message.authority.tolist(), "model_id": message.model_id,
        "model_version": message.model_version, "status": int(message.status),
        "status_name": _status_name(message.status), "status_text": status_text(message.status),
        "age_s": now - received, "fresh": now - received <= timeout_s,
    }
    if space is not None and message.space == space.name:
        view.update(_plot_values(space, plot, "reference", message.pose))
    return view


def _notices(arm, fusion, reference, engaged: bool, reason: str, alive: dict[str, bool]) -> list[dict]:
    """What the operator must know now, most important first: ``{"level": "error"|"warning"|"info", "text"}``."""
    notices = []
    if arm is None:
        notices.append({"level": "error", "text": "no arm state received yet: is arm-simulation running?"})
    elif not arm["fresh"]:
        notices.append({"level": "error", "text": f"no arm state for {arm['age_s']:.1f} s: arm-simulation is down "
                        "or unreachable"})
    elif arm["status"] != StatusCode.NO_WARNING:
        notices.append({"level": "warning", "text": f"arm: {arm['status_text']}"})
    if fusion is None:
        notices.append({"level": "error", "text": "no fusion status received yet: is assistance-fusion running?"})
    elif not fusion["fresh"]:
        notices.append({"level": "error", "text": f"no fusion status for {fusion['age_s']:.1f} s: "
                        "assistance-fusion is down or unreachable"})
    elif fusion["status"] not in (StatusCode.NO_WARNING, StatusCode.OPERATOR_PAUSED):
        notices.append({"level": "warning", "text": f"fusion: {fusion['status_text']}"})
    if reference is not None and reference["fresh"] and not reference["model_id"] and engaged:
        notices.append({"level": "info", "text": "no task model: the operator's command is passed through"})
    if not engaged:
        notices.append({"level": "info", "text": reason})
    for service, up in alive.items():
        if not up and service != SERVICE_NAME:
            notices.append({"level": "info", "text": f"{service} is not up (no liveliness token)"})
    return notices
