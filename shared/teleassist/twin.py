"""The operator site's twin of the arm: a simulated arm under the same assistance, fed the operator's commands at once.

Across a slow link the real arm's state comes back late; the twin shows now where the assistance takes the tool
(docs/sites.md, "The twin"). Simulation and maths only: the operator console feeds it and draws it.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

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
)
from teleassist.model_file import TaskModel
from teleassist.robots import Robot
from teleassist.spaces import pose_distances, space_from_name

__all__ = ["Twin"]

Array = NDArray[np.float64]


class Twin:
    """A simulated arm that runs the fusion's tick on the operator's commands, beside the real, delayed arm.

    While the operator is not engaged the twin's tool is put where the real arm is (:meth:`follow`); while engaged
    it runs on its own (:meth:`advance`): every ``dt_s`` the assistance of the task model (paper eqs. (1)-(11),
    :func:`~teleassist.assist.assist_tick`) at the twin's own tool pose, with the last known task frames, and a
    step of the arm under the reference and gains it gives, as the robot site's fusion and arm do.

    Parameters
    ----------
    robot : Robot
        The simulated arm (the same robot as the real one: :func:`teleassist.robots.registry.make_robot`).
    config : AssistConfig, optional
        The assistance's controller settings (the robot site's fusion's; its defaults by default).
    dt_s : float, default=1e-3
        Step of the twin, in s (the fusion's and the arm's period).
    max_steps : int, default=200
        Most steps one :meth:`advance` takes (a stalled caller does not make the next call arbitrarily long).
    follow_tolerance : float, default=1e-3
        :meth:`follow` moves the twin only when it is further than this from the real arm (m and rad).
    """

    def __init__(self, robot: Robot, config: AssistConfig | None = None, dt_s: float = 1e-3, max_steps: int = 200,
                 follow_tolerance: float = 1e-3) -> None:
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a positive number of seconds, got {dt_s!r}")
        if type(max_steps) is not int or max_steps < 1:
            raise ValueError(f"max_steps must be an int >= 1, got {max_steps!r}")
        self.robot = robot
        self.space = space_from_name(robot.space)
        self.config = config or AssistConfig()
        self.dt_s = dt_s
        self.max_steps = max_steps
        self.follow_tolerance = follow_tolerance
        passthrough = AssistModel.build(PassthroughTask(self.space), self.config)
        self._passthrough = (passthrough, AssistData.for_model(passthrough))
        self._assist: tuple[AssistModel, AssistData] | None = None
        self._task: TaskModel | None = None
        self._frame_poses: Array | None = None  # in the model's frame order
        self._frames: tuple[tuple[str, ...], Array] | None = None
        self._carry_s = 0.0
        self.status = "no task model: the operator's command as it is"
        self.authority: Array = np.zeros(self.space.n_tangent)
        self.reference: Array = robot.tool_pose()
        self.n_steps = 0

    # -- inputs ----------------------------------------------------------------------------------------------------
    @property
    def task(self) -> TaskModel | None:
        """The task model the twin assists with (None: the operator's command passes through)."""
        return self._task

    def prepare(self, task: TaskModel) -> tuple[AssistModel, AssistData]:
        """Build the tick of ``task`` and run it once (its first tick's set-up, off the caller's loop); changes
        nothing of the twin, so another thread may call it. Raises ValueError for a model of another space."""
        if task.space.name != self.space.name:
            raise ValueError(f"task model {task.model_id!r} is for state space {task.space.name!r}, the twin's arm "
                             f"moves in {self.space.name!r}")
        model = AssistModel.build(task, self.config)
        data = AssistData.for_model(model)
        x = np.array(task.means[0, 0], dtype=float)  # with the frames at the identity, the first component
        frames = np.tile(identity_state(self.space), (task.n_frames, 1))
        assist_tick(model, data, frames, x, x, np.eye(self.space.n_tangent) * WARM_UP_VARIANCE)
        return model, data

    def set_model(self, task: TaskModel | None, prepared: tuple[AssistModel, AssistData] | None = None) -> None:
        """Assist with ``task`` from now on (None: no model), with its :meth:`prepare` if done already."""
        self._assist = None if task is None else prepared or self.prepare(task)
        self._task = task
        self._reorder()

    def set_frames(self, names: Sequence[str], poses: Array) -> None:
        """The task frames' last known poses, shape (n_frames, n_ambient), named ``names``."""
        poses = np.array(poses, dtype=float)
        if poses.shape != (len(names), self.space.n_ambient) or not np.all(np.isfinite(poses)):
            raise ValueError(f"frame poses must be {len(names)} finite poses of size {self.space.n_ambient}, got "
                             f"shape {poses.shape}")
        self._frames = (tuple(names), poses)
        self._reorder()

    def _reorder(self) -> None:
        task, frames = self._task, self._frames
        self._frame_poses = None
        if task is None or frames is None:
            return
        index = {name: i for i, name in enumerate(frames[0])}
        if all(name in index for name in task.frame_names):
            self._frame_poses = np.ascontiguousarray(frames[1][[index[name] for name in task.frame_names]])

    # -- motion ----------------------------------------------------------------------------------------------------
    def follow(self, pose: Array) -> bool:
        """Put the twin's tool, at rest, where the real arm's is (``pose``, shape (n_ambient,)), if it is further
        than ``follow_tolerance``; whether it moved. An unreachable pose leaves it where it is."""
        pose = np.asarray(pose, dtype=float)
        if max(pose_distances(self.space.name, self.robot.tool_pose(), pose)) <= self.follow_tolerance:
            return False
        result = self.robot.place_tool(pose)
        self._carry_s = 0.0
        self.reference = self.robot.tool_pose()
        self.authority[:] = 0.0
        return result.success

    def advance(self, duration_s: float, command: Array, covariance: Array) -> int:
        """Run ``duration_s`` of the fusion and the arm on the operator's ``command`` (shape (n_ambient,)) and its
        ``covariance`` (shape (n_tangent, n_tangent)); the number of steps taken (at most ``max_steps``)."""
        self._carry_s += max(0.0, duration_s)
        n = min(self.max_steps, int(self._carry_s / self.dt_s + 1e-9))
        self._carry_s = 0.0 if n == self.max_steps else self._carry_s - n * self.dt_s
        if n == 0:
            return 0
        command = np.asarray(command, dtype=float)
        covariance = np.asarray(covariance, dtype=float)
        assist = self._assist if self._frame_poses is not None else None
        if assist is None and self._task is not None:
            self.status = (f"task frames {list(self._task.frame_names)} not known yet: the operator's command as it "
                           "is")
        elif assist is not None:
            self.status = f"assisted by {self._task.model_id} v{self._task.version}"
        else:
            self.status = "no task model: the operator's command as it is"
        for _ in range(n):
            if assist is not None:
                model, data = assist
                assist_tick(model, data, self._frame_poses, self.robot.tool_pose(), command, covariance)
            else:
                model, data = self._passthrough
                passthrough_tick(model, data, command, covariance)
            self.robot.step(self.dt_s, data.reference, data.stiffness, data.damping)
        self.reference = data.reference.copy()
        self.authority = data.authority.copy()
        self.n_steps += n
        return n

    @property
    def pose(self) -> Array:
        """The twin's tool pose, shape (n_ambient,)."""
        return self.robot.tool_pose()
