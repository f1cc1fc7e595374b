"""The robot registry: one :class:`RobotEntry` per simulated robot, the one place that switches on robot names.

:func:`make_robot`, the arm-simulation service's ``--robot`` choices and surface check, ``teleassist robots`` and
the console's 3D view all read :data:`REGISTRY`; adding a robot is one module plus one entry (docs/design/robots.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from teleassist.robots import Robot

__all__ = ["REGISTRY", "ROBOT_NAMES", "RobotEntry", "make_robot", "robot_entry"]


def _planar(**kwargs: Any) -> Robot:
    from teleassist.robots.planar_probe import PlanarProbe

    return PlanarProbe(**kwargs)


def _baxter(task: str) -> Callable[..., Robot]:
    def build(**kwargs: Any) -> Robot:
        from teleassist.robots.baxter import Baxter  # imports Pinocchio only when asked for

        return Baxter(task=task, **kwargs)

    return build


def _arm(name: str) -> Callable[..., Robot]:
    def build(**kwargs: Any) -> Robot:
        from teleassist.robots.urdf_arm import UrdfArm

        return UrdfArm.from_name(name, **kwargs)

    return build


def _urdf(**kwargs: Any) -> Robot:
    from teleassist.robots.urdf_arm import UrdfArm

    return UrdfArm.from_urdf(**kwargs)


@dataclass(frozen=True, slots=True)
class RobotEntry:
    """One simulated robot.

    Attributes
    ----------
    name : str
        The ``--robot`` value.
    space : {"planar", "pose"}
        Its state space (``docs/conventions.md``): the tool pose, references and task frames live in it.
    frames : tuple of str
        The task frames it publishes, in order.
    carried_frame : str
        The frame ``--surface`` places (Baxter's left arm carries it; the others set it directly).
    factory : callable
        ``factory(**kwargs) -> Robot``.
    drawing : {"planar", "baxter", "urdf"}
        How the console draws it: the plane and probes, Baxter's meshes, or the arm's URDF meshes.
    default_surface : tuple of float, optional
        The carried frame's pose when ``--surface`` is not given, passed to the factory as ``surface_kwarg``;
        None: the robot's own default.
    surface_kwarg : str, optional
        The factory's argument that sets the carried frame's default (kept by ``reset``).
    needs_urdf : bool
        The factory needs ``path`` and ``tool_frame`` (the generic URDF arm).
    """

    name: str
    space: str
    frames: tuple[str, ...]
    carried_frame: str
    factory: Callable[..., Robot]
    drawing: str
    default_surface: tuple[float, ...] | None = None
    surface_kwarg: str | None = None
    needs_urdf: bool = False

    @property
    def n_amb(self) -> int:
        """Ambient size of a pose of this space (3 or 7)."""
        return 3 if self.space == "planar" else 7

    def surface_problem(self, values: Sequence[float]) -> str | None:
        """Why ``values`` is not a pose of the carried frame (None if it is): the count, finiteness and, for the
        ``pose`` space, a unit quaternion (within 1e-3)."""
        what = "x, y, angle" if self.space == "planar" else "x, y, z, qw, qx, qy, qz"
        if len(values) != self.n_amb or not all(math.isfinite(v) for v in values):
            return (f"surface for the {self.name} robot must be {self.n_amb} finite numbers ({what}), "
                    f"got {tuple(values)!r}")
        if self.space == "pose" and not abs(math.hypot(*values[3:]) - 1.0) <= 1e-3:
            return f"surface quaternion (qw, qx, qy, qz) must have unit norm (within 1e-3), got {tuple(values[3:])!r}"
        return None


_ARMS = ("panda", "ur5", "xarm7", "kinova", "z1", "bravo7")  # teleassist.robots.urdf_arm.ARMS (a test checks)

#: Every robot, by name.
REGISTRY: dict[str, RobotEntry] = {
    entry.name: entry
    for entry in (
        RobotEntry("planar", "planar", ("surface",), "surface", _planar, "planar", (0.0, 0.0, 0.0), "surface_pose"),
        RobotEntry("baxter", "pose", ("surface",), "surface", _baxter("ndt"), "baxter"),
        RobotEntry("baxter-plug", "pose", ("base", "socket"), "socket", _baxter("plug"), "baxter"),
        *(RobotEntry(name, "pose", ("surface",), "surface", _arm(name), "urdf") for name in _ARMS),
        RobotEntry("urdf", "pose", ("surface",), "surface", _urdf, "urdf", needs_urdf=True),
    )
}

#: The names accepted by :func:`make_robot`.
ROBOT_NAMES = tuple(REGISTRY)


def robot_entry(name: str) -> RobotEntry:
    """The entry of ``name``; raises ValueError listing the names if there is none."""
    entry = REGISTRY.get(name)
    if entry is None:
        raise ValueError(f"unknown robot {name!r}: expected one of {', '.join(map(repr, ROBOT_NAMES))}")
    return entry


def make_robot(name: str, **kwargs: Any) -> Robot:
    """Build a simulated robot by name (:data:`ROBOT_NAMES`); ``kwargs`` go to its factory.

    ``"urdf"`` takes :meth:`~teleassist.robots.urdf_arm.UrdfArm.from_urdf`'s ``path``, ``tool_frame``,
    ``base_frame``, ``locked_joints`` and ``home``. Raises ValueError for an unknown name.
    """
    return robot_entry(name).factory(**kwargs)
