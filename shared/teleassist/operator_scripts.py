"""Scripted operators: command trajectories relative to the current task frame (pure functions).

The operator-console service plays one of these at a fixed rate when no person is at the controls:

- ``expert``: how a skilled operator performs the task, used to record demonstrations by teleoperation, as in
  the paper's data collection. It is one demonstration of :mod:`teleassist.synthetic` drawn for the surface pose
  the simulation currently shows. In the ``pose`` space (the Baxter mock-up) the expert moves at half the
  generator's speed and approaches in 1.5 s instead of 0.8 s (:data:`EXPERT_POSE_TIME_SCALE`,
  :data:`EXPERT_POSE_APPROACH_S`): at the generator's own pace the probe turns at up to 4 rad/s and moves at up to
  0.9 m/s, beyond what Baxter's shoulder and elbow joints (1.5 rad/s) can follow (about 0.5 m/s and 1 rad/s at
  the probe); played slower the right arm tracks it within a few centimetres.
- ``paper``: the reproduction of the paper's Figs. 2 (right) and 3 (planar) and 5 (pose): the operator moves towards
  the surface and away from it while moving along it, and holds a constant orientation that is *not* the task's.

A script is a pair ``(t, commands)``: times in s from its start and command poses in the world frame.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist import quaternion as quat
from teleassist.spaces import PLANAR, POSE, StateSpace, wrap_angle
from teleassist.synthetic import planar_ndt_demonstrations, pose_ndt_demonstrations

Array = NDArray[np.float64]

SCRIPTS = ("expert", "paper")

PAPER_PLANAR_ANGLE_OFFSET = 0.8  # rad; the operator's constant angle, relative to pointing at the line
PAPER_DISTANCE_FAR = 0.7  # m from the surface at the ends of the paper run (planar)
PAPER_DISTANCE_NEAR = 0.02  # m at its middle
PAPER_POSE_HEIGHT_FAR = 0.35  # m above the surface at the ends of the paper run (pose)
PAPER_POSE_HEIGHT_NEAR = 0.01  # m at its middle
EXPERT_POSE_TIME_SCALE = 2.0  # the pose expert's demonstration lasts this many times the generator's
EXPERT_POSE_APPROACH_S = 1.5  # s (generator time) of the pose expert's approach; the generator's default is 0.8 s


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
    """``expert`` or ``paper`` by name."""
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
