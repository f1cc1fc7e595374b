"""arm-simulation: steps a simulated robot at a fixed rate and publishes its state and task frames.

One loop owns the robot: each tick takes the newest mode, frame and reference commands, steps the robot by one
period (holding without a fresh, accepted reference) and publishes ArmState and TaskFrames. The tick, the checks
of a reference, the resume ramp and the status codes: docs/design/services.md.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import zenoh
from pydantic import Field, field_validator, model_validator

from teleassist.keys import DEFAULT_NAMESPACE, Keys
from teleassist.messages import (
    ARM_MODES,
    ArmModeCommand,
    ArmState,
    FrameCommand,
    Health,
    Reference,
    StatusCode,
    TaskFrames,
    status_text,
)
from teleassist.robots import ROBOT_NAMES, Robot, StepReport, make_robot
from teleassist.robots.impedance import GainBounds, approach_pose, carry_pose, gain_problem, n_linear
from teleassist.robots.registry import robot_entry
from teleassist.service_kit import ServiceRuntime, UrdfArmSettings, setting
from teleassist.spaces import pose_distances, space_from_name
from teleassist.transport import (
    Counters,
    LatestSlot,
    ZenohOptions,
    declare_health,
    publisher_latest,
    subscribe_latest,
)

__all__ = [
    "COUNTER_NAMES",
    "OVERRUN_PERIODS",
    "SERVICE",
    "ArmSimulation",
    "Config",
    "arm_status",
    "build_robot",
    "main",
]

logger = logging.getLogger(__name__)

SERVICE = "arm-simulation"

#: A loop behind its deadline by up to this many periods steps the ticks it owes back to back; further behind, it
#: skips ahead (and counts an overrun).
OVERRUN_PERIODS = 20

#: Interval of the DEBUG log line with the counters, in s.
LOG_PERIOD_S = 5.0

#: A health reply says "degraded" for this long after an overrun, in s.
DEGRADED_AFTER_OVERRUN_S = 5.0

#: Pre-roll at start-up until the carried frames reach their initial targets: tolerance (norm of the tangent
#: error, m and rad) and budget of simulated time (s).
SETTLE_TOLERANCE = 1e-4
SETTLE_MAX_S = 10.0

#: A ``FrameCommand`` that puts a task frame further than this from the world origin is refused, in m.
MAX_FRAME_DISTANCE_M = 10.0
#: A new reference further from the tracked pose than the resume speeds cover in this time is approached on the
#: ramp (10 mm and 0.1 rad at the default speeds; the fusion's references step by about 1 mm at the operator's rate).
REFERENCE_JUMP_S = 0.2

#: Loop counters, all reported by the health queryable (with the hand-over counters of the three subscriptions,
#: prefixed ``references_``, ``mode_commands_`` and ``frame_commands_``: ``received``, ``accepted``,
#: ``rejected``, ``duplicates``, ``out_of_order``, ``restarts``, ``ignored``, ``callback_errors``).
COUNTER_NAMES = (
    "ticks",  # robot steps
    "overruns",  # times the loop fell more than OVERRUN_PERIODS behind and skipped ahead
    "skipped_ticks",  # periods skipped by those overruns (simulated time lost against the wall clock)
    "catch_up_ticks",  # ticks stepped back to back, without a publish of their own, by a loop that woke late
    "track_ticks",  # steps with a fresh reference
    "references_applied",  # distinct references applied (at least one step each)
    "references_reflected",  # applied references named by a published ArmState (the first one after the step)
    "reference_wait_us_total",  # sum over references_applied: arrival -> start of the tick that first applies it
    "reference_to_state_us_total",  # sum over references_reflected: arrival -> put of the first state naming it
    "references_wrong_space",  # rejected because their space is not the robot's (also in references_rejected)
    "references_refused_stiffness",  # K not symmetric PSD or above its bounds (also in references_rejected)
    "references_refused_damping",  # D likewise (also in references_rejected)
    "references_refused_far",  # target too far from the tool (also in references_rejected)
    "refused_ticks",  # steps held in "track" mode because a reference was refused or a step undone lately
    "steps_undone",  # robot steps that gave a non-finite state and were undone
    "ramp_ticks",  # tracking steps on the ramp from a hold toward the reference
    "reference_jumps",  # new references too far from the tracked pose: approached on the ramp
    "stale_ticks",  # steps held in "track" mode because the last reference was stale
    "no_reference_ticks",  # steps held in "track" mode before any valid reference
    "hold_ticks",  # steps in commanded "hold" mode
    "free_ticks",  # steps in "free" mode
    "effort_limited_ticks",
    "joint_bound_ticks",
    "near_singular_ticks",
    "mode_changes",
    "frame_commands_applied",
    "frame_commands_failed",  # accepted but refused by the robot (e.g. out of reach)
    "frame_commands_unknown_frame",  # also in frame_commands_rejected
    "frame_commands_wrong_space",  # also in frame_commands_rejected
    "frame_commands_far",  # a frame further than MAX_FRAME_DISTANCE_M from the origin (also in frame_commands_rejected)
    "states_published",
    "frames_published",
    "publish_errors",
)


_POSITIVE = {"gt": 0.0, "allow_inf_nan": False}


def _bound(default: float, text: str) -> Any:
    return setting(default, text, **_POSITIVE)


class Config(UrdfArmSettings):
    """Settings of the arm simulation: ``python -m teleassist_services.arm_simulation --help`` lists them with their
    help.

    ``surface`` is ``(x, y, angle)`` for a planar robot, ``(x, y, z, qw, qx, qy, qz)`` for a pose robot (None:
    the robot's default); ``--surface random`` sets ``random_surface`` instead. ``state_rate_hz`` and
    ``frames_rate_hz`` are rounded to a whole number of ticks. ``--robot urdf`` reads ``--urdf`` and
    ``--tool-frame`` (and the optional ``--base-frame``, ``--locked-joints``, ``--home``).
    """

    zenoh: ZenohOptions = Field(default_factory=ZenohOptions)
    namespace: str = setting(DEFAULT_NAMESPACE, "robot namespace of every key")
    robot: Literal[ROBOT_NAMES] = setting("planar", "simulated robot (teleassist robots lists them)")
    rate_hz: float = setting(1000.0, "simulation rate, one robot step per tick, in Hz", **_POSITIVE)
    state_rate_hz: float | None = setting(None, "ArmState rate, a whole number of ticks apart, in Hz",
                                          default_text="every tick", **_POSITIVE)
    frames_rate_hz: float = setting(100.0, "TaskFrames rate, in Hz", **_POSITIVE)
    reference_timeout_s: float = setting(0.1, "a reference older than this is stale and the arm holds, in s",
                                         **_POSITIVE)
    surface: tuple[float, ...] | None = setting(
        None, "initial surface frame: planar X,Y,ANGLE (m, m, rad; default 0,0,0), baxter X,Y,Z,QW,QX,QY,QZ "
        "(default: the left arm's home; a URDF arm: 0.15 m below the tool at home), or 'random' (seeded by "
        "--seed); write --surface=-0.1,0,0 for a leading minus", metavar="POSE")
    random_surface: bool = setting(False, flag=False, env=False)
    seed: int = setting(0, "seed of --surface random")
    initial_mode: Literal[ARM_MODES] = setting("track", "mode before the first ArmModeCommand")
    halt_condition: float = setting(1000.0, "tool-Jacobian condition number reported as HALT_FOR_SINGULARITY",
                                    **_POSITIVE)
    max_linear_stiffness: float = _bound(2e4, "largest translational stiffness of a reference accepted, in 1/s^2")
    max_angular_stiffness: float = _bound(2e4, "largest rotational stiffness of a reference accepted, in 1/s^2")
    max_linear_damping: float = _bound(500, "largest translational damping of a reference accepted, in 1/s")
    max_angular_damping: float = _bound(500, "largest rotational damping of a reference accepted, in 1/s")
    max_target_distance_m: float = _bound(0.5, "a reference further than this from the tool is refused, in m")
    resume_speed_m_s: float = _bound(0.05, "speed of the approach to the reference after a hold, in m/s")
    resume_angular_speed_rad_s: float = _bound(0.5, "angular speed of that approach, in rad/s")
    duration_s: float | None = setting(None, "run this long, then exit 0, in s", default_text="until SIGINT/SIGTERM",
                                       ge=0.0, allow_inf_nan=False)

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str) -> str:
        Keys(value)  # raises ValueError naming the problem
        return value

    @model_validator(mode="before")
    @classmethod
    def _random(cls, data: Any) -> Any:
        surface = data.get("surface") if isinstance(data, dict) else None
        if not isinstance(surface, str):
            return data
        if surface.strip() == "random":
            return {**data, "surface": None, "random_surface": True}
        try:
            return {**data, "surface": tuple(float(part) for part in surface.split(","))}
        except ValueError:
            raise ValueError(f"surface: expected 'random' or comma-separated numbers such as 0.3,0,1.57, got "
                             f"{surface!r}") from None

    @model_validator(mode="after")
    def _check(self) -> Config:
        for name in ("state_rate_hz", "frames_rate_hz"):
            value = getattr(self, name)
            if value is not None and value > self.rate_hz:
                raise ValueError(
                    f"{name} must not exceed rate_hz = {self.rate_hz:g} (one message per tick at most), got {value:g}"
                )
        entry = robot_entry(self.robot)
        problem = self.urdf_problem(self.robot, entry.needs_urdf)
        if problem is not None:
            raise ValueError(problem)
        if self.surface is not None:
            if self.random_surface:
                raise ValueError("give either surface or random_surface, not both")
            problem = entry.surface_problem(self.surface)
            if problem is not None:
                raise ValueError(problem)
        return self

    @property
    def gain_bounds(self) -> GainBounds:
        """The bounds on a reference's gains."""
        return GainBounds(self.max_linear_stiffness, self.max_angular_stiffness, self.max_linear_damping,
                          self.max_angular_damping)


def _every(rate_hz: float, stream_rate_hz: float | None) -> int:
    """Ticks between two messages of a stream published at ``stream_rate_hz`` by a loop at ``rate_hz``."""
    if stream_rate_hz is None:
        return 1
    return max(1, round(rate_hz / stream_rate_hz))


# ---------------------------------------------------------------------------------------------------------
# The robot
# ---------------------------------------------------------------------------------------------------------


def build_robot(config: Config) -> Robot:
    """The configured robot (its registry entry's factory), its carried frame at the initial ``surface`` pose
    (pre-rolled there in ``"hold"``).

    Parameters
    ----------
    config : Config

    Returns
    -------
    robot : Robot
        At rest, its tool where the robot's home puts it.

    Raises
    ------
    ValueError
        If the robot refuses the initial surface pose (e.g. out of the left arm's reach).
    """
    entry = robot_entry(config.robot)
    kwargs: dict[str, Any] = dict(config.urdf_arm or {}) if entry.needs_urdf else {}
    target = None if config.surface is None else np.array(config.surface)
    if entry.surface_kwarg is not None:  # the robot's default: reset() keeps it
        kwargs[entry.surface_kwarg] = entry.default_surface if target is None else target
        target = None
    robot = make_robot(config.robot, **kwargs)
    if config.random_surface:
        target = robot.random_reachable_surface_pose(np.random.default_rng(config.seed))
    if target is not None:
        result = robot.set_frame_target(entry.carried_frame, target)
        if not result.success:
            raise ValueError(
                f"the {config.robot} robot refused the initial surface pose {target.tolist()}: {result.message}"
            )
        _settle_frame(robot, entry.carried_frame, target, 1.0 / config.rate_hz)
    return robot


def _settle_frame(robot: Robot, name: str, target: np.ndarray, dt: float) -> None:
    """Step the robot in ``"hold"`` until the frame ``name`` is at ``target`` (a frame carried by an arm moves
    there under the arm's controller), within :data:`SETTLE_TOLERANCE` and :data:`SETTLE_MAX_S` of simulation."""
    space = space_from_name(robot.space)
    robot.hold()
    n_steps = 0
    while True:
        error = float(np.linalg.norm(space.log(target, robot.frame_poses()[name])))
        if error <= SETTLE_TOLERANCE:
            break
        if n_steps * dt >= SETTLE_MAX_S:
            logger.warning(
                "the %r frame is still %.2g (m, rad) from its initial pose after %.0f s of simulation",
                name,
                error,
                SETTLE_MAX_S,
            )
            return
        robot.step(dt, mode="hold")
        n_steps += 1
    if n_steps:
        logger.info("the %r frame reached its initial pose after %.3f s of simulation", name, n_steps * dt)


# ---------------------------------------------------------------------------------------------------------
# The service
# ---------------------------------------------------------------------------------------------------------


def arm_status(
    mode: str,
    report: StepReport,
    *,
    fresh_reference: bool,
    had_reference: bool,
    halt_condition: float,
    refused: bool = False,
) -> StatusCode:
    """The status code of one tick, in the order of precedence of the module notes.

    Parameters
    ----------
    mode : {"track", "hold", "free"}
        Commanded mode.
    report : StepReport
        What the robot's step reported.
    fresh_reference : bool
        A fresh reference was applied (only meaningful in ``"track"`` mode).
    had_reference : bool
        A valid reference was ever received.
    halt_condition : float
        Condition number from which the tool Jacobian counts as singular (``HALT_FOR_SINGULARITY``).
    refused : bool, default=False
        A reference was refused, or a step undone, lately: the arm holds for it.

    Returns
    -------
    status : StatusCode
    """
    if mode == "track" and (refused or report.undone):
        return StatusCode.REFERENCE_REFUSED
    if mode == "track" and not fresh_reference:
        return StatusCode.STALE_REFERENCE if had_reference else StatusCode.HOLDING
    if mode == "hold":
        return StatusCode.HOLDING
    if report.condition_number >= halt_condition:
        return StatusCode.HALT_FOR_SINGULARITY
    if report.joint_limited or report.velocity_limited:
        return StatusCode.JOINT_BOUND
    if report.effort_limited:
        return StatusCode.EFFORT_LIMIT
    if report.near_singular:
        return StatusCode.DECELERATE_FOR_APPROACHING_SINGULARITY
    return StatusCode.NO_WARNING


class ArmSimulation:
    """The loop's state and the wiring: hand-over slots in, robot step, state and frames out.

    Parameters
    ----------
    config : Config
    robot : Robot
        The simulated robot (:func:`build_robot`); owned by the loop from now on.
    clock : callable, default=time.monotonic
        Monotonic clock, in s (the reference watchdog and the pacing).

    Attributes
    ----------
    dt : float
        Tick length, in s.
    state_every, frames_every : int
        Ticks between two ``ArmState`` / ``TaskFrames`` messages.
    frame_names : tuple of str
        The carried task frames.
    mode : str
        Commanded mode.
    status : StatusCode
        Status of the last tick.
    reference_seq : int
        ``seq`` of the last reference applied, -1 if none.
    boot_id : str
        ``ArmState.boot_id`` of this run (random, new at every start).
    counters : Counters
        :data:`COUNTER_NAMES`.
    """

    def __init__(self, config: Config, robot: Robot, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.robot = robot
        self.clock = clock
        self.keys = Keys(config.namespace)
        self.dt = 1.0 / config.rate_hz
        self.state_every = _every(config.rate_hz, config.state_rate_hz)
        self.frames_every = _every(config.rate_hz, config.frames_rate_hz)
        self.frame_names = tuple(robot.frame_poses())
        self.counters = Counters(COUNTER_NAMES)
        self.references: LatestSlot[Reference] = LatestSlot(Reference, validate=self._check_reference, clock=clock)
        self.mode_commands: LatestSlot[ArmModeCommand] = LatestSlot(ArmModeCommand, clock=clock)
        self.frame_commands: LatestSlot[FrameCommand] = LatestSlot(
            FrameCommand, validate=self._check_frame_command, clock=clock
        )
        self.mode = config.initial_mode
        self.status = StatusCode.HOLDING
        self.reference_seq = -1
        self.boot_id = secrets.token_hex(8)  # new at every start: receivers of the state see a restart
        self._applied_mode: str | None = None  # mode given to robot.step at the last tick
        self._applied_reference: Reference | None = None
        self._unreflected_t: float | None = None  # arrival of the newest applied reference no state named yet
        self._last_reference: tuple[Reference, float] | None = None  # newest valid one seen, fresh or not
        self._report: StepReport | None = None
        self._tick_time = 0.0
        self._frames_moved = True  # publish the frames at the first tick
        self._state_seq = 0
        self._frames_seq = 0
        self._n_ticks = 0
        self._last_overrun = -math.inf
        self._started = clock()
        self._gain_bounds = config.gain_bounds
        self._n_linear = n_linear(robot.space)
        self._tool_pose = robot.tool_pose()  # of the last tick, for the distance check on the Zenoh thread
        self._refused: tuple[str, float] | None = None  # why and when (clock) the last reference was refused
        self._undone_reference: Reference | None = None  # the reference whose step was undone: never again
        self._ramping = False  # the tracked pose is on its way from the hold to the reference
        self._tracked = np.empty(robot.n_amb)  # the pose last given to robot.step
        self._ramp_target = np.empty(robot.n_amb)  # the reference the ramp's last step approached
        self._ramp_target_set = False
        self._ramp_linear = config.resume_speed_m_s * self.dt  # longest ramp step, in m
        self._ramp_angular = config.resume_angular_speed_rad_s * self.dt  # in rad
        self._jump_linear = config.resume_speed_m_s * REFERENCE_JUMP_S  # a larger step of a new reference ramps
        self._jump_angular = config.resume_angular_speed_rad_s * REFERENCE_JUMP_S

    def _jumps(self, target: np.ndarray) -> bool:
        """Whether ``target`` lies further from the tracked pose than the resume speeds cover in REFERENCE_JUMP_S."""
        return self._jumps_from(self._tracked, target)

    def _jumps_from(self, pose: np.ndarray, target: np.ndarray) -> bool:
        linear, angular = pose_distances(self.robot.space, pose, target)
        return linear > self._jump_linear or angular > self._jump_angular

    # -- validation hooks, run by the slots on Zenoh's threads (raise ValueError to reject and count) ---------
    def _check_reference(self, message: Reference) -> None:
        if message.space != self.robot.space:
            self.counters.increment("references_wrong_space")
            raise ValueError(
                f"Reference.space: expected {self.robot.space!r} (the {self.config.robot} robot's space), "
                f"got {message.space!r}"
            )
        bounds, n_lin = self._gain_bounds, self._n_linear
        for name, matrix, max_linear, max_angular, unit in (
            ("stiffness", message.stiffness, bounds.max_linear_stiffness, bounds.max_angular_stiffness, "1/s^2"),
            ("damping", message.damping, bounds.max_linear_damping, bounds.max_angular_damping, "1/s"),
        ):
            problem = gain_problem(name, matrix, n_lin, max_linear, max_angular, unit, bounds.rtol)
            if problem is not None:
                self._refuse(f"references_refused_{name}", f"Reference.{problem}", message)
        offset = message.pose[:n_lin] - self._tool_pose[:n_lin]
        distance = math.sqrt(float(offset @ offset))
        if not distance <= self.config.max_target_distance_m:
            self._refuse(
                "references_refused_far",
                f"Reference.pose: target {distance:.3f} m from the tool, further than max_target_distance_m = "
                f"{self.config.max_target_distance_m:g} m",
                message,
            )

    def _refuse(self, counter: str, text: str, message: Reference) -> None:
        """Count and record a refused reference (the arm holds for it), then raise to reject it."""
        self.counters.increment(counter)
        self._refused = (f"reference seq {message.seq} refused: {text}", self.clock())
        raise ValueError(text)

    def _check_frame_command(self, message: FrameCommand) -> None:
        if message.space != self.robot.space:
            self.counters.increment("frame_commands_wrong_space")
            raise ValueError(
                f"FrameCommand.space: expected {self.robot.space!r} (the {self.config.robot} robot's space), "
                f"got {message.space!r}"
            )
        if message.name not in self.frame_names:
            self.counters.increment("frame_commands_unknown_frame")
            raise ValueError(
                f"FrameCommand.name: expected one of {', '.join(map(repr, self.frame_names))}, got {message.name!r}"
            )
        n_position = 2 if message.space == "planar" else 3 if message.space == "pose" else len(message.pose)
        distance = float(np.linalg.norm(message.pose[:n_position]))
        if not distance <= MAX_FRAME_DISTANCE_M:
            self.counters.increment("frame_commands_far")
            raise ValueError(
                f"FrameCommand.pose: the frame {distance:.3g} m from the world origin, further than "
                f"{MAX_FRAME_DISTANCE_M:g} m"
            )

    # -- one tick ----------------------------------------------------------------------------------------------
    def tick(self, now: float) -> None:
        """Commands, reference watchdog, one robot step and the status; no I/O.

        Parameters
        ----------
        now : float
            ``clock()`` at the start of the tick, in s.
        """
        counters, robot = self.counters, self.robot
        self._tick_time = now
        item = self.mode_commands.take()
        if item is not None and item[0].mode != self.mode:
            logger.info("mode %s -> %s (ArmModeCommand seq %d)", self.mode, item[0].mode, item[0].seq)
            self.mode = item[0].mode
            counters.increment("mode_changes")
        frame_item = self.frame_commands.take()
        if frame_item is not None:
            self._move_frame(frame_item[0])

        mode = self.mode
        reference = None
        refused = False
        if mode == "track":
            self._last_reference = self.references.peek()
            if self._last_reference is not None and now - self._last_reference[1] <= self.config.reference_timeout_s:
                reference = self._last_reference[0]
            refusal = self._refused
            if refusal is not None and now - refusal[1] <= self.config.reference_timeout_s:
                refused = True
            if reference is not None and reference is self._undone_reference:
                refused = True
            if refused:
                reference = None
        applied = mode if reference is not None or mode != "track" else "hold"
        if applied == "hold" and self._applied_mode != "hold":
            robot.hold()  # latch the pose at the transition
        if applied == "track" and self._applied_mode != "track":
            self._ramping = True  # leaving a hold (or starting): approach the reference at the resume speed
            self._ramp_target_set = False
            self._tracked[:] = robot.tool_pose()
        self._applied_mode = applied

        if reference is not None:
            target = reference.pose
            if not self._ramping and reference is not self._applied_reference and self._jumps(target):
                # The new reference jumped: approach it from where the tool is, which a soft hold may have let
                # sag away from the tracked pose (from there the new, stiffer gains would snap it back).
                self._ramping = True
                self._ramp_target_set = False
                self._tracked[:] = robot.tool_pose()
                counters.increment("reference_jumps")
            if self._ramping:
                if self._ramp_target_set and not self._jumps_from(self._ramp_target, target):
                    # the reference's own motion passes through; the offset shrinks (a jump is approached instead)
                    carry_pose(robot.space, self._tracked, self._ramp_target, target, out=self._tracked)
                self._ramping = not approach_pose(
                    robot.space, self._tracked, target, self._ramp_linear, self._ramp_angular, out=self._tracked
                )
                self._ramp_target[:] = target
                self._ramp_target_set = self._ramping
                target = self._tracked
                counters.increment("ramp_ticks")
            else:
                self._tracked[:] = target
            with np.errstate(over="ignore", invalid="ignore"):  # an overflow is undone by the robot, not raised
                report = robot.step(self.dt, target, reference.stiffness, reference.damping, mode="track")
            if report.undone:
                self._undo(reference, now)
            if reference is not self._applied_reference:
                self._applied_reference = reference
                self.reference_seq = reference.seq
                arrived = self._last_reference[1]
                self._unreflected_t = arrived
                counters.increment("references_applied")
                counters.increment("reference_wait_us_total", int(1e6 * (now - arrived)))
            counters.increment("track_ticks")
        else:
            report = robot.step(self.dt, mode=applied)
            if report.undone:
                counters.increment("steps_undone")
                logger.warning("a %s step gave a non-finite state: undone", applied)
            if mode == "track":
                if refused:
                    counters.increment("refused_ticks")
                else:
                    counters.increment("stale_ticks" if self._last_reference is not None else "no_reference_ticks")
            else:
                counters.increment("hold_ticks" if mode == "hold" else "free_ticks")
        self._report = report
        self._count_limits(report)
        self.status = arm_status(
            mode,
            report,
            fresh_reference=reference is not None,
            had_reference=self._last_reference is not None,
            halt_condition=self.config.halt_condition,
            refused=refused,
        )
        counters.increment("ticks")
        self._n_ticks += 1

    def _undo(self, reference: Reference, now: float) -> None:
        """A step under ``reference`` was undone by the robot: hold, and never apply that reference again."""
        self.counters.increment("steps_undone")
        self._undone_reference = reference
        self._refused = (f"reference seq {reference.seq} gave a non-finite step: undone, holding", now)
        self.robot.hold()
        self._applied_mode = "hold"  # the next tracking tick ramps from here
        logger.warning("reference seq %d gave a non-finite step: undone, holding", reference.seq)

    def _move_frame(self, command: FrameCommand) -> None:
        result = self.robot.set_frame_target(command.name, command.pose)
        if result.success:
            self.counters.increment("frame_commands_applied")
            self._frames_moved = True
            logger.info("frame %r -> %s (FrameCommand seq %d)", command.name, command.pose.tolist(), command.seq)
        else:
            self.counters.increment("frame_commands_failed")
            logger.warning("frame %r not moved to %s: %s", command.name, command.pose.tolist(), result.message)

    def _count_limits(self, report: StepReport) -> None:
        counters = self.counters
        if report.effort_limited:
            counters.increment("effort_limited_ticks")
        if report.joint_limited or report.velocity_limited:
            counters.increment("joint_bound_ticks")
        if report.near_singular:
            counters.increment("near_singular_ticks")

    def status_text(self) -> str:
        """Human-readable detail of the last tick's status."""
        status, report = self.status, self._report
        if status == StatusCode.REFERENCE_REFUSED and self._refused is not None:
            text = f"holding: {self._refused[0]}"
        elif status == StatusCode.STALE_REFERENCE and self._last_reference is not None:
            message, recv_time = self._last_reference
            text = (
                f"holding: no fresh reference (seq {message.seq} arrived {self._tick_time - recv_time:.3f} s ago, "
                f"timeout {self.config.reference_timeout_s:g} s)"
            )
        elif status == StatusCode.HOLDING:
            text = "holding: no reference received yet" if self.mode == "track" else "holding: mode 'hold'"
        elif status == StatusCode.NO_WARNING:
            if self.mode == "track":
                text = f"tracking reference seq {self.reference_seq}"
                if self._ramping:
                    text += (
                        f" (resuming at {self.config.resume_speed_m_s:g} m/s, "
                        f"{self.config.resume_angular_speed_rad_s:g} rad/s)"
                    )
            else:
                text = "free: gravity compensation only"
        else:
            text = status_text(status)
        if report is not None and status in (
            StatusCode.STALE_REFERENCE, StatusCode.HOLDING, StatusCode.REFERENCE_REFUSED
        ):
            limits = [
                name
                for name, flag in (
                    ("effort limited", report.effort_limited),
                    ("at a joint bound", report.joint_limited or report.velocity_limited),
                    ("near a singularity", report.near_singular),
                )
                if flag
            ]
            if limits:
                text += "; " + ", ".join(limits)
        if report is not None and report.near_singular:
            text += f" (condition number {report.condition_number:.1f})"
        return text

    # -- messages ------------------------------------------------------------------------------------------------
    def state_message(self) -> ArmState:
        """The ``ArmState`` of the last tick, with the next sequence number."""
        robot = self.robot
        pose = robot.tool_pose()
        self._tool_pose = pose  # one assignment: the Zenoh thread's distance check reads a whole array
        message = ArmState(
            robot.space,
            pose,
            robot.tool_velocity(),
            mode=self.mode,
            status=self.status,
            status_text=self.status_text(),
            reference_seq=self.reference_seq,
            joint_positions=robot.joint_positions(),
            boot_id=self.boot_id,
            seq=self._state_seq,
        )
        self._state_seq += 1
        return message

    def frames_message(self) -> TaskFrames:
        """The ``TaskFrames`` of the last tick, with the next sequence number."""
        poses = self.robot.frame_poses()
        names = list(poses)
        message = TaskFrames(self.robot.space, names, np.stack([poses[n] for n in names]), seq=self._frames_seq)
        self._frames_seq += 1
        return message

    def counter_snapshot(self) -> dict[str, int]:
        """The loop counters and the three subscriptions' hand-over counters (prefixed)."""
        counts = self.counters.snapshot()
        for prefix, slot in (
            ("references", self.references),
            ("mode_commands", self.mode_commands),
            ("frame_commands", self.frame_commands),
        ):
            for name, value in slot.counters.snapshot().items():
                counts[f"{prefix}_{name}"] = value
        return counts

    def health(self) -> Health:
        """The reply of the health queryable (runs on a Zenoh thread: reads, never writes, the loop's state)."""
        now = self.clock()
        # Read before the counters (the loop counts an overrun before it stamps it): zero overruns means "ok".
        recent_overrun = now - self._last_overrun < DEGRADED_AFTER_OVERRUN_S
        status = self.status
        detail = f"{self.config.robot} robot at {self.config.rate_hz:g} Hz, mode {self.mode}, status {status.name}"
        if recent_overrun:
            detail += f"; the loop fell behind less than {DEGRADED_AFTER_OVERRUN_S:g} s ago"
        return Health(
            service=SERVICE,
            status="degraded" if recent_overrun else "ok",
            detail=detail,
            uptime_s=max(0.0, now - self._started),
            counters=self.counter_snapshot(),
        )

    # -- wiring and the paced loop -----------------------------------------------------------------------------
    def run(self, session: zenoh.Session, stop: threading.Event, duration_s: float | None = None) -> int:
        """Declare everything on ``session`` and run the loop until ``stop`` is set or ``duration_s`` elapsed.

        Returns
        -------
        exit_code : int
            0.
        """
        keys = self.keys
        subscribers = [
            subscribe_latest(session, keys.reference, Reference, self.references),
            subscribe_latest(session, keys.arm_mode, ArmModeCommand, self.mode_commands),
            subscribe_latest(session, keys.frame_command, FrameCommand, self.frame_commands),
        ]
        state_publisher = publisher_latest(session, keys.arm_state)
        frames_publisher = publisher_latest(session, keys.task_frames, priority=zenoh.Priority.INTERACTIVE_HIGH)
        try:
            with declare_health(session, keys, SERVICE, self.health):
                self._log_start(session)
                self._loop(stop, duration_s, state_publisher, frames_publisher)
        finally:
            for subscriber in subscribers:
                subscriber.undeclare()
            state_publisher.undeclare()
            frames_publisher.undeclare()
        logger.info("stopped after %d ticks: %s", self._n_ticks, self.counter_snapshot())
        return 0

    def _log_start(self, session: zenoh.Session) -> None:
        options = self.config.zenoh
        logger.info(
            "%s: %s robot (space %s, frames %s) at %g Hz; zenoh %s, zid %s, listen %s, connect %s",
            SERVICE,
            self.config.robot,
            self.robot.space,
            ", ".join(self.frame_names),
            self.config.rate_hz,
            options.mode or "(from the configuration file)",
            session.info.zid(),
            list(options.listen) or "-",
            list(options.connect) or "-",
        )
        keys = self.keys
        logger.info(
            "publishing %s (every %d ticks) and %s (every %d ticks); subscribed to %s, %s, %s; health %s, alive %s",
            keys.arm_state,
            self.state_every,
            keys.task_frames,
            self.frames_every,
            keys.reference,
            keys.arm_mode,
            keys.frame_command,
            keys.health(SERVICE),
            keys.alive(SERVICE),
        )

    def _loop(
        self,
        stop: threading.Event,
        duration_s: float | None,
        state_publisher: zenoh.Publisher,
        frames_publisher: zenoh.Publisher,
    ) -> None:
        clock, dt, counters = self.clock, self.dt, self.counters
        max_lag = OVERRUN_PERIODS * dt
        start = clock()
        end = math.inf if duration_s is None else start + duration_s
        next_t = start  # deadline of the next tick
        next_log = start + LOG_PERIOD_S
        index = 0
        while not stop.is_set():
            now = clock()
            if now >= end:
                break
            lag = now - next_t
            if lag > max_lag:
                behind, skipped = lag, int(lag / dt)
                next_t += skipped * dt  # skip ahead, keeping the phase of the deadlines
                lag -= skipped * dt
                counters.increment("skipped_ticks", skipped)  # first: a snapshot never sees the overrun alone
                counters.increment("overruns")
                self._last_overrun = now
                level = logging.WARNING if counters["overruns"] == 1 else logging.DEBUG
                logger.log(
                    level,
                    "loop %.1f ms behind: skipped %d ticks (overrun %d)",
                    behind * 1e3,
                    skipped,
                    counters["overruns"],
                )

            # Every tick whose deadline has passed is stepped now; the messages go out once, after the last.
            due = 1 + int(lag / dt) if lag > 0.0 else 1
            for k in range(due):
                self.tick(now if k == 0 else clock())
            if due > 1:
                counters.increment("catch_up_ticks", due - 1)
            first, index = index, index + due
            if self._owes(first, index, self.state_every) and self._put(
                state_publisher, self.state_message(), "states_published"
            ):
                self._reflected()
            if self._frames_moved or self._owes(first, index, self.frames_every):
                self._frames_moved = False
                self._put(frames_publisher, self.frames_message(), "frames_published")
            if now >= next_log:
                next_log = now + LOG_PERIOD_S
                logger.debug("counters: %s", self.counter_snapshot())

            next_t += due * dt
            delay = next_t - clock()
            if delay > 0.0:
                time.sleep(delay)

    @staticmethod
    def _owes(first: int, end: int, every: int) -> bool:
        """Whether ticks ``first .. end - 1`` hold one whose index is a multiple of ``every`` (a publish is due)."""
        return (end - 1) // every != (first - 1) // every

    def _put(self, publisher: zenoh.Publisher, message: ArmState | TaskFrames, counter: str) -> bool:
        try:
            publisher.put(message.encode())
        except zenoh.ZError as exc:
            self.counters.increment("publish_errors")
            level = logging.WARNING if self.counters["publish_errors"] == 1 else logging.DEBUG
            logger.log(level, "could not publish a %s: %s", type(message).__name__, exc)
            return False
        self.counters.increment(counter)
        return True

    def _reflected(self) -> None:
        """After an ``ArmState`` went out: count the time since its reference arrived, if it is the first naming it."""
        if self._unreflected_t is not None:
            self.counters.increment("reference_to_state_us_total", int(1e6 * (self.clock() - self._unreflected_t)))
            self.counters.increment("references_reflected")
            self._unreflected_t = None


def main(config: Config, stop: threading.Event | None = None) -> int:
    """Run the arm simulation until ``stop`` is set, ``config.duration_s`` elapsed, or SIGINT/SIGTERM.

    Returns 0 after a clean stop, 1 if the robot refused the initial surface pose. Set ``stop`` to stop it from
    another thread (no signal handler is installed there).
    """
    try:
        robot = build_robot(config)
    except ValueError as exc:
        logger.error("%s", exc)
        return 1
    with ServiceRuntime(config.zenoh, stop) as runtime:
        return ArmSimulation(config, robot).run(runtime.session, runtime.stop, config.duration_s)
