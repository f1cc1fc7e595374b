"""Scripted operators: command trajectories relative to the current task frame (pure functions).

The operator console plays one (``expert``, ``paper``, ``plug-expert``, ``plug-operator``) when no person is at the
controls; a script is ``(t, commands)``, times in s and world-frame poses. The scripts are in docs/design/synthetic.md.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist import quaternion as quat
from teleassist.spaces import PLANAR, POSE, StateSpace, wrap_angle
from teleassist.synthetic import (
    PLUG_GOAL_ORIENTATION,
    planar_ndt_demonstrations,
    plug_demonstrations,
    plug_goal_pose,
    pose_ndt_demonstrations,
    smooth_noise,
)

Array = NDArray[np.float64]

SCRIPTS = ("expert", "paper", "plug-expert", "plug-operator")

PAPER_PLANAR_ANGLE_OFFSET = 0.8  # rad; the operator's constant angle, relative to pointing at the line
PAPER_DISTANCE_FAR = 0.7  # m from the surface at the ends of the paper run (planar)
PAPER_DISTANCE_NEAR = 0.02  # m at its middle
PAPER_POSE_HEIGHT_FAR = 0.35  # m above the surface at the ends of the paper run (pose)
PAPER_POSE_HEIGHT_NEAR = 0.01  # m at its middle
EXPERT_POSE_TIME_SCALE = 2.0  # the pose expert's demonstration lasts this many times the generator's
EXPERT_POSE_APPROACH_S = 1.5  # s (generator time) of the pose expert's approach; the generator's default is 0.8 s
#: World box (m) where the plug's approach starts: above the socket boxes, in front of Baxter's right arm.
PLUG_START_LOW = (0.45, -0.45, -0.05)
PLUG_START_HIGH = (0.70, -0.20, 0.10)
PLUG_START_ORIENTATION_SPREAD_DEG = 30.0  # the expert's start orientations, around the goal's
PLUG_APPROACH_S = 3.0  # s of the expert's approach to the pre-insertion pose
PLUG_INSERTION_S = 1.5  # s of the expert's insertion (the imprecise operator approaches in both together)
PLUG_HOLD_S = 1.5  # s at the goal
#: The plug expert's settings of :func:`~teleassist.synthetic.plug_demonstrations` (socket pose aside).
PLUG_EXPERT = {
    "start_box": tuple(zip(PLUG_START_LOW, PLUG_START_HIGH, strict=True)),
    "start_orientation_spread_deg": PLUG_START_ORIENTATION_SPREAD_DEG,
    "approach_duration_s": PLUG_APPROACH_S, "insertion_duration_s": PLUG_INSERTION_S, "hold_duration_s": PLUG_HOLD_S,
    "wobble_position": 0.05, "wobble_orientation_deg": 12.0, "goal_position_std": 0.002,
    "goal_orientation_std_deg": 1.0,
}
PLUG_OPERATOR_POSITION_ERROR = 0.02  # m, where the imprecise operator aims, across the socket axis
PLUG_OPERATOR_ORIENTATION_ERROR_DEG = 12.0  # deg, about the socket's x axis


def expert_script(space: StateSpace, surface_pose: ArrayLike, rng: np.random.Generator) -> tuple[Array, Array]:
    """An expert's demonstration of the NDT task for this surface pose (planar or pose space).

    Planar: one :func:`~teleassist.synthetic.planar_ndt_demonstrations` at 100 Hz. Pose: one
    :func:`~teleassist.synthetic.pose_ndt_demonstrations` with an approach of :data:`EXPERT_POSE_APPROACH_S`,
    played :data:`EXPERT_POSE_TIME_SCALE` times slower (its 100 samples per second of generator time are then
    50 per second: :func:`sample` interpolates between them); the path and the orientations are the generator's.

    Returns
    -------
    t : ndarray of shape (n_samples,)
        Times in s from the start.
    commands : ndarray of shape (n_samples, n_ambient)
        Tool poses in the world frame.
    """
    surface_pose = np.asarray(surface_pose, dtype=float)
    if space.name == PLANAR.name:
        demo = planar_ndt_demonstrations(rng, 1, surface_pose=surface_pose)[0]
        return np.array(demo.t), np.array(demo.X)
    if space.name == POSE.name:
        demo = pose_ndt_demonstrations(
            rng, 1, surface_pose=surface_pose, mix_signs=False, approach_duration_s=EXPERT_POSE_APPROACH_S
        )[0]
        return EXPERT_POSE_TIME_SCALE * np.array(demo.t), np.array(demo.X)
    raise ValueError(f"no expert script for state space {space.name!r}; expected 'planar' or 'pose'")


def plug_expert_script(socket_pose: ArrayLike, rng: np.random.Generator) -> tuple[Array, Array]:
    """An expert plugging into the socket at ``socket_pose`` (pose space, world frame).

    One :func:`~teleassist.synthetic.plug_demonstrations` for this socket: from a start drawn in
    :data:`PLUG_START_LOW` .. :data:`PLUG_START_HIGH` (orientation within
    :data:`PLUG_START_ORIENTATION_SPREAD_DEG` of the goal's), a free approach of :data:`PLUG_APPROACH_S` with
    5 cm and 12 degree excursions to a pre-insertion pose 6 cm above the goal, missed by about 1.5 cm and 5
    degrees, the insertion (:data:`PLUG_INSERTION_S`) that corrects it, then :data:`PLUG_HOLD_S` at the goal.
    """
    demo = plug_demonstrations(rng, 1, socket_pose=socket_pose, mix_signs=False, **PLUG_EXPERT)[0]
    return np.array(demo.t), np.array(demo.X)


def plug_operator_script(
    socket_pose: ArrayLike, rng: np.random.Generator, *, rate_hz: float = 100.0
) -> tuple[Array, Array]:
    """An imprecise operator plugging in: the reproduction run of the plug task (pose space, world frame).

    From the centre of the start box, with the goal orientation tilted 20 degrees about the socket's y axis, a
    minimum-jerk approach of :data:`PLUG_APPROACH_S` + :data:`PLUG_INSERTION_S` to a pose
    :data:`PLUG_OPERATOR_POSITION_ERROR` across the
    socket axis (direction ``(0.6, -0.8, 0)`` in the socket frame) and
    :data:`PLUG_OPERATOR_ORIENTATION_ERROR_DEG` about the socket's x axis off the goal, then :data:`PLUG_HOLD_S`
    there; a smooth tremor of 2 mm and 0.5 degree (``rng``) on top.
    """
    socket_pose = np.asarray(socket_pose, dtype=float)
    goal = plug_goal_pose(socket_pose)
    R_s = quat.matrix_from_quaternion(quat.normalize(socket_pose[3:]))
    aim = goal.copy()
    aim[:3] += R_s @ (PLUG_OPERATOR_POSITION_ERROR * np.array([0.6, -0.8, 0.0]))
    tilt = quat.from_rotvec(math.radians(PLUG_OPERATOR_ORIENTATION_ERROR_DEG) * np.array([1.0, 0.0, 0.0]))
    aim[3:] = quat.multiply(quat.normalize(socket_pose[3:]), quat.multiply(tilt, PLUG_GOAL_ORIENTATION))
    start = np.concatenate((0.5 * (np.asarray(PLUG_START_LOW) + np.asarray(PLUG_START_HIGH)),
                            quat.multiply(goal[3:], quat.from_rotvec(np.radians([0.0, 20.0, 0.0])))))
    n_app, n_hold = round((PLUG_APPROACH_S + PLUG_INSERTION_S) * rate_hz), round(PLUG_HOLD_S * rate_hz)
    s = np.concatenate((np.linspace(0.0, 1.0, n_app), np.ones(n_hold)))
    s = s**3 * (10.0 - 15.0 * s + 6.0 * s**2)
    step = POSE.log(start, aim)
    commands = np.stack([POSE.exp(start, si * step) for si in s])
    tremor = smooth_noise(rng, len(s), 6, 0.1, rate_hz) * np.array([0.002] * 3 + [math.radians(0.5)] * 3)
    commands = np.stack([POSE.exp(c, d) for c, d in zip(commands, tremor, strict=True)])
    return np.arange(len(s)) / rate_hz, commands


def _towards_and_away(n: int) -> Array:
    """0 at both ends, 1 in the middle, smooth (a raised cosine), shape (n,)."""
    s = np.linspace(0.0, 1.0, n)
    return 0.5 * (1.0 - np.cos(2.0 * math.pi * s))


def paper_script(
    space: StateSpace, surface_pose: ArrayLike, *, duration_s: float = 8.0, rate_hz: float = 100.0
) -> tuple[Array, Array]:
    """The paper's reproduction run: towards the surface and away while moving along it, constant orientation.

    Planar (Fig. 2 right, Fig. 3): in the surface frame ``x1`` goes from -0.4 m to 0.4 m while the distance
    ``x2`` goes from ``PAPER_DISTANCE_FAR`` to ``PAPER_DISTANCE_NEAR`` and back; the angle is constant in the world,
    ``PAPER_PLANAR_ANGLE_OFFSET`` away from pointing at the line.

    Pose (Fig. 5): in the surface frame the probe moves along ``x`` from -0.12 m to 0.12 m while its height goes
    from ``PAPER_POSE_HEIGHT_FAR`` to ``PAPER_POSE_HEIGHT_NEAR`` and back; the orientation is constant, pointing
    straight down in the world (the end effector aligned with the horizontal plane).
    """
    surface_pose = np.asarray(surface_pose, dtype=float)
    n = max(2, round(duration_s * rate_hz) + 1)
    t = np.arange(n) / rate_hz
    along = np.linspace(-1.0, 1.0, n)
    closeness = _towards_and_away(n)
    A, b = space.frame_from_pose(surface_pose)
    if space.name == PLANAR.name:
        local = np.zeros((n, 3))
        local[:, 0] = 0.4 * along
        local[:, 1] = PAPER_DISTANCE_FAR + (PAPER_DISTANCE_NEAR - PAPER_DISTANCE_FAR) * closeness
        commands = space.from_local(local, A, b)
        commands[:, 2] = wrap_angle(surface_pose[2] - math.pi / 2 + PAPER_PLANAR_ANGLE_OFFSET)
        return t, commands
    if space.name == POSE.name:
        local = np.zeros((n, 7))
        local[:, 0] = 0.12 * along
        local[:, 2] = PAPER_POSE_HEIGHT_FAR + (PAPER_POSE_HEIGHT_NEAR - PAPER_POSE_HEIGHT_FAR) * closeness
        local[:, 3] = 1.0
        commands = space.from_local(local, A, b)
        commands[:, 3:] = DOWNWARD_ORIENTATION
        return t, commands
    raise ValueError(f"no paper script for state space {space.name!r}; expected 'planar' or 'pose'")


DOWNWARD_ORIENTATION = quat.from_rotvec(np.array([math.pi, 0.0, 0.0]))
"""Tool z axis pointing down in the world, its x axis along the world x axis: the end effector horizontal."""


def script(
    name: str, space: StateSpace, surface_pose: ArrayLike, rng: np.random.Generator, **kwargs: float
) -> tuple[Array, Array]:
    """A script of :data:`SCRIPTS` by name; the plug scripts take the socket pose as ``surface_pose``."""
    if name in ("plug-expert", "plug-operator"):
        if space.name != POSE.name:
            raise ValueError(f"script {name!r} is for the pose space, not {space.name!r}")
        return (plug_expert_script if name == "plug-expert" else plug_operator_script)(surface_pose, rng)
    if name == "expert":
        return expert_script(space, surface_pose, rng)
    if name == "paper":
        return paper_script(space, surface_pose, **kwargs)
    raise ValueError(f"unknown script {name!r}; expected one of {list(SCRIPTS)}")


def load_trajectory(t: ArrayLike, commands: ArrayLike, space: StateSpace) -> tuple[Array, Array]:
    """Validate a user-given trajectory: strictly increasing times from 0 s, states of ``space``."""
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or len(t) < 2 or not np.all(np.isfinite(t)) or not np.all(np.diff(t) > 0):
        raise ValueError("trajectory times must be a finite, strictly increasing 1-D array of at least 2 samples")
    X = space.check_states(commands, what="trajectory commands")
    if len(X) != len(t):
        raise ValueError(f"trajectory has {len(t)} times but {len(X)} commands")
    return t - t[0], X


def sample(t: Array, commands: Array, space: StateSpace, time_s: float) -> Array:
    """The command at ``time_s`` (held after the end), interpolated along the geodesic between samples."""
    if time_s <= t[0]:
        return commands[0].copy()
    if time_s >= t[-1]:
        return commands[-1].copy()
    i = int(np.searchsorted(t, time_s, side="right")) - 1
    alpha = (time_s - t[i]) / (t[i + 1] - t[i])
    return space.exp(commands[i], alpha * space.log(commands[i], commands[i + 1]))
