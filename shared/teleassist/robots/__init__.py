"""Simulated robots stepped by the arm-simulation service (pure computation, no transport).

:class:`Robot` is the interface every robot shares (the planar probe, Baxter, any URDF arm); its ``step`` and modes
are described in docs/design/robots.md. :func:`make_robot` builds one by name from :mod:`teleassist.robots.registry`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "MODES",
    "ROBOT_NAMES",
    "FrameTargetResult",
    "Robot",
    "StepReport",
    "make_robot",
]

#: The control modes accepted by :meth:`Robot.step`.
MODES = ("track", "hold", "free")

class StepReport(NamedTuple):
    """What happened during one simulation tick, for MoveIt-Servo-like status codes.

    Immutable; a named tuple rather than a frozen dataclass because a robot makes one every tick (0.3 us instead
    of 1.2 us).

    Attributes
    ----------
    mode : str
        The mode actually applied (``"hold"`` when ``"track"`` was asked without a reference).
    effort_limited : bool
        A commanded force, torque or joint torque of the tool (for Baxter: the right arm) was clipped to its limit.
    joint_limited : bool
        A joint of the tool arm reached a position limit (stopped there, its velocity into the limit zeroed).
    velocity_limited : bool
        A velocity of the tool (arm) was clipped to its limit.
    near_singular : bool
        The tool Jacobian's condition number exceeds the robot's threshold.
    condition_number : float
        Condition number of the tool Jacobian at the start of the tick (1.0 for the planar probe).
    undone : bool
        The step gave a non-finite state (or a numerical failure): it was undone, the robot is where it was before
        the tick, at rest, and nothing non-finite entered its state.
    """

    mode: str
    effort_limited: bool = False
    joint_limited: bool = False
    velocity_limited: bool = False
    near_singular: bool = False
    condition_number: float = 1.0
    undone: bool = False


@dataclass(frozen=True, slots=True)
class FrameTargetResult:
    """Outcome of :meth:`Robot.set_frame_target`.

    Attributes
    ----------
    success : bool
        The target was accepted (and, for an arm, inverse kinematics converged). On failure the frame keeps its
        previous target.
    position_error : float
        Remaining position error of the solution, in m.
    orientation_error : float
        Remaining orientation error of the solution, in rad.
    n_iter : int
        Inverse-kinematics iterations used (0 when the frame is set directly).
    message : str
        Empty on success, otherwise why and what to do.
    """

    success: bool
    position_error: float = 0.0
    orientation_error: float = 0.0
    n_iter: int = 0
    message: str = ""


@runtime_checkable
class Robot(Protocol):
    """The interface the arm-simulation service steps at 1 kHz.

    Attributes
    ----------
    space : str
        ``"planar"`` or ``"pose"`` (``docs/conventions.md``, state spaces).
    n_amb : int
        Ambient size of a tool pose (3 or 7).
    n_tan : int
        Tangent size (3 or 6): the shape of velocities, wrenches, stiffness and damping.
    """

    space: str
    n_amb: int
    n_tan: int

    def tool_pose(self) -> np.ndarray:
        """Tool pose in the world, shape (n_amb,): ``(x1, x2, angle)`` or ``(p, q)`` with q as (w, x, y, z)."""
        ...

    def tool_velocity(self) -> np.ndarray:
        """World-frame tool velocity, shape (n_tan,); pose: linear (m/s) then angular (rad/s)."""
        ...

    def joint_positions(self) -> np.ndarray:
        """Generalised coordinates, shape (n_q,) (planar: the 3 coordinates of the body)."""
        ...

    def step(
        self,
        dt: float,
        reference_pose: np.ndarray | None = None,
        stiffness: np.ndarray | None = None,
        damping: np.ndarray | None = None,
        mode: str = "track",
    ) -> StepReport:
        """Advance the simulation by ``dt`` seconds under the given reference and mode."""
        ...

    def hold(self) -> None:
        """Latch the current tool pose as the target of ``"hold"`` mode."""
        ...

    def frame_poses(self) -> dict[str, np.ndarray]:
        """Current poses of the task frames the robot carries, each of shape (n_amb,)."""
        ...

    def set_frame_target(self, name: str, pose: np.ndarray) -> FrameTargetResult:
        """Move a carried task frame towards ``pose`` (shape (n_amb,))."""
        ...

    def place_tool(self, pose: np.ndarray) -> FrameTargetResult:
        """Put the arm at once, at rest, with the tool at ``pose`` (shape (n_amb,)); on failure nothing moves."""
        ...

    def random_reachable_surface_pose(self, rng: np.random.Generator) -> np.ndarray:
        """A random reachable pose of the ``surface`` frame, shape (n_amb,)."""
        ...

    def apply_external_wrench(self, wrench: np.ndarray) -> None:
        """Set the world-frame external wrench on the tool, shape (n_tan,), kept until changed."""
        ...

    def reset(self) -> None:
        """Return to the home state: at rest, no external wrench, frames at their defaults."""
        ...


from teleassist.robots.registry import ROBOT_NAMES, make_robot  # noqa: E402  (the registry needs Robot)
