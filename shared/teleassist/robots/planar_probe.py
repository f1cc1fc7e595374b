"""The planar NDT probe of the paper's running example (SSRR 2016, Sec. IV), simulated as a rigid body.

A body ``(x1, x2, angle)`` in the horizontal plane under the reference's impedance, integrated by semi-implicit
Euler, with a line ``surface`` task frame; the dynamics are in docs/design/robots.md.
"""

from __future__ import annotations

import math

import numpy as np

from teleassist.robots import MODES, FrameTargetResult, StepReport
from teleassist.robots.impedance import clip_norm, critically_damped_gains, impedance_acceleration, wrap_angle

__all__ = ["PlanarProbe"]

_FRAME_NAMES = ("surface",)


class PlanarProbe:
    """Rigid-body planar probe under impedance control.

    Parameters
    ----------
    mass : float, default=1.0
        In kg.
    inertia : float, default=0.01
        Rotational inertia about the vertical axis, in kg m^2.
    linear_damping : float, default=0.5
        Viscous damping of the translation, in N s/m.
    angular_damping : float, default=0.005
        Viscous damping of the rotation, in N m s/rad.
    max_force : float, default=50.0
        Bound on the norm of the commanded planar force, in N (the force is scaled down, keeping its direction).
    max_torque : float, default=5.0
        Bound on the commanded torque, in N m.
    max_speed : float, default=1.0
        Bound on the norm of the linear velocity, in m/s.
    max_angular_speed : float, default=6.0
        Bound on the angular speed, in rad/s.
    hold_frequency : float, default=5.0
        Natural frequency ``omega`` of the critically damped ``"hold"`` gains ``K = omega^2 I`` (1/s^2),
        ``D = 2 omega I`` (1/s), in rad/s. At 1 m/s the hold stops within about ``1 / omega = 0.2`` m and asks for
        ``2 omega m = 10`` N.
    home_pose : array-like of shape (3,), default=(0, 0, 0)
        Tool pose after :meth:`reset`, in (m, m, rad).
    surface_pose : array-like of shape (3,), default=(0.3, 0, pi/2)
        Default pose of the ``"surface"`` line, in (m, m, rad).
    workspace_low, workspace_high : array-like of shape (2,), default=(-0.5, -0.5) and (0.5, 0.5)
        Box, in m, from which :meth:`random_reachable_surface_pose` draws line positions.
    """

    space = "planar"
    n_amb = 3
    n_tan = 3

    def __init__(
        self,
        *,
        mass: float = 1.0,
        inertia: float = 0.01,
        linear_damping: float = 0.5,
        angular_damping: float = 0.005,
        max_force: float = 50.0,
        max_torque: float = 5.0,
        max_speed: float = 1.0,
        max_angular_speed: float = 6.0,
        hold_frequency: float = 5.0,
        home_pose: tuple[float, float, float] | np.ndarray = (0.0, 0.0, 0.0),
        surface_pose: tuple[float, float, float] | np.ndarray = (0.3, 0.0, math.pi / 2),
        workspace_low: tuple[float, float] | np.ndarray = (-0.5, -0.5),
        workspace_high: tuple[float, float] | np.ndarray = (0.5, 0.5),
    ) -> None:
        self.mass = mass
        self.inertia = inertia
        self.linear_damping = linear_damping
        self.angular_damping = angular_damping
        self.max_force = max_force
        self.max_torque = max_torque
        self.max_speed = max_speed
        self.max_angular_speed = max_angular_speed
        self.hold_frequency = hold_frequency
        self.home_pose = home_pose
        self.surface_pose = surface_pose
        self.workspace_low = workspace_low
        self.workspace_high = workspace_high
        for name in (
            "mass",
            "inertia",
            "max_force",
            "max_torque",
            "max_speed",
            "max_angular_speed",
            "hold_frequency",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("linear_damping", "angular_damping"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
        self._home = _pose3("home_pose", home_pose)
        self._default_surface = _pose3("surface_pose", surface_pose)
        self._low = np.asarray(workspace_low, dtype=float).reshape(-1)
        self._high = np.asarray(workspace_high, dtype=float).reshape(-1)
        if self._low.shape != (2,) or self._high.shape != (2,) or not np.all(self._low < self._high):
            raise ValueError(
                "workspace_low and workspace_high must be two (x, y) corners with low < high, "
                f"got {workspace_low!r} and {workspace_high!r}"
            )

        self._inertia_diag = np.array([mass, mass, inertia])  # Lambda, in kg, kg, kg m^2
        self._damping_diag = np.array([linear_damping, linear_damping, angular_damping])
        self._hold_stiffness, self._hold_damping = critically_damped_gains(hold_frequency, 3)
        # State and per-tick buffers, allocated once.
        self._pose = np.empty(3)
        self._velocity = np.empty(3)
        self._external = np.empty(3)
        self._surface = np.empty(3)
        self._hold_pose = np.empty(3)
        self._hold_latched = False
        self._error = np.empty(3)
        self._accel = np.empty(3)
        self._effort = np.zeros(3)
        self._previous_pose = np.empty(3)
        self.reset()

    # -- state -----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Return to ``home_pose`` at rest, with no external wrench and the surface at its default pose."""
        self._pose[:] = self._home
        self._velocity[:] = 0.0
        self._external[:] = 0.0
        self._surface[:] = self._default_surface
        self._hold_latched = False

    def set_state(self, pose: np.ndarray, velocity: np.ndarray | None = None) -> None:
        """Place the body (scripted scenes and tests).

        Parameters
        ----------
        pose : array-like of shape (3,)
            ``(x1, x2, angle)`` in (m, m, rad); the angle is wrapped.
        velocity : array-like of shape (3,), optional
            World-frame velocity in (m/s, m/s, rad/s); zero if omitted.
        """
        self._pose[:] = _pose3("pose", pose)
        self._velocity[:] = 0.0 if velocity is None else velocity
        self._hold_latched = False

    def tool_pose(self) -> np.ndarray:
        """Tool pose ``(x1, x2, angle)``, shape (3,), in (m, m, rad), angle in ``[-pi, pi)``."""
        return self._pose.copy()

    def tool_velocity(self) -> np.ndarray:
        """World-frame tool velocity, shape (3,), in (m/s, m/s, rad/s)."""
        return self._velocity.copy()

    def joint_positions(self) -> np.ndarray:
        """The body's coordinates ``(x1, x2, angle)``, shape (3,)."""
        return self._pose.copy()

    def commanded_effort(self) -> np.ndarray:
        """Force and torque commanded at the last tick, after clipping, shape (3,), in (N, N, N m)."""
        return self._effort.copy()

    def apply_external_wrench(self, wrench: np.ndarray) -> None:
        """Set the external force and torque on the body, kept until changed.

        Parameters
        ----------
        wrench : array-like of shape (3,)
            ``(f1, f2, torque)`` in (N, N, N m), world frame.
        """
        self._external[:] = wrench

    # -- task frames -----------------------------------------------------------------------------------------
    def frame_poses(self) -> dict[str, np.ndarray]:
        """The carried task frame, ``{"surface": (x, y, angle)}``, each of shape (3,)."""
        return {"surface": self._surface.copy()}

    def place_tool(self, pose: np.ndarray) -> FrameTargetResult:
        """Put the body, at rest, at ``pose`` (:meth:`set_state`: the probe is its own tool)."""
        self.set_state(pose)
        return FrameTargetResult(success=True)

    def set_frame_target(self, name: str, pose: np.ndarray) -> FrameTargetResult:
        """Set a carried frame directly (the line has no dynamics).

        Parameters
        ----------
        name : str
            ``"surface"``.
        pose : array-like of shape (3,)
            ``(x, y, angle)`` in (m, m, rad); the angle is wrapped.

        Returns
        -------
        result : FrameTargetResult
            Always a success with zero error.

        Raises
        ------
        KeyError
            If ``name`` is not a carried frame.
        """
        if name not in _FRAME_NAMES:
            raise KeyError(f"unknown task frame {name!r}: the planar probe carries {', '.join(_FRAME_NAMES)}")
        self._surface[:] = _pose3("pose", pose)
        return FrameTargetResult(success=True)

    def random_reachable_surface_pose(self, rng: np.random.Generator) -> np.ndarray:
        """A surface line drawn uniformly in the workspace box, with a uniform angle in ``[-pi, pi)``.

        Parameters
        ----------
        rng : numpy.random.Generator
            Seeded generator.

        Returns
        -------
        pose : ndarray of shape (3,)
            ``(x, y, angle)`` in (m, m, rad).
        """
        position = rng.uniform(self._low, self._high)
        return np.array([position[0], position[1], rng.uniform(-math.pi, math.pi)])

    # -- control ---------------------------------------------------------------------------------------------
    def hold(self) -> None:
        """Latch the current pose as the ``"hold"`` target (kept until a tick in another mode)."""
        self._hold_pose[:] = self._pose
        self._hold_latched = True

    def step(
        self,
        dt: float,
        reference_pose: np.ndarray | None = None,
        stiffness: np.ndarray | None = None,
        damping: np.ndarray | None = None,
        mode: str = "track",
    ) -> StepReport:
        """Advance by one tick of semi-implicit Euler.

        Inputs are trusted (validate them where they enter, at message decode).

        Parameters
        ----------
        dt : float
            Tick length, in s.
        reference_pose : ndarray of shape (3,) or None
            Target ``(x1, x2, angle)``; ``None`` in ``"track"`` mode holds instead.
        stiffness : ndarray of shape (3, 3) or None
            ``K`` in 1/s^2, world frame; ``None`` uses the hold gains.
        damping : ndarray of shape (3, 3) or None
            ``D`` in 1/s, world frame; ``None`` uses the hold gains.
        mode : {"track", "hold", "free"}
            See :mod:`teleassist.robots`. ``"free"`` applies no control force (no gravity in the plane).

        Returns
        -------
        report : StepReport
            ``effort_limited`` and ``velocity_limited`` flags; the probe has no joint limits nor singularities.
            ``undone`` when the force or the new state was not finite: the body then stays where it was, at rest.
        """
        applied = self._applied_mode(mode, reference_pose)
        self._previous_pose[:] = self._pose
        effort = self._effort
        if applied == "free":
            effort[:] = 0.0
        else:
            if applied == "hold":
                target, K, D = self._hold_pose, self._hold_stiffness, self._hold_damping
            else:
                target = reference_pose
                K = self._hold_stiffness if stiffness is None else stiffness
                D = self._hold_damping if damping is None else damping
            error = self._error
            error[0] = target[0] - self._pose[0]
            error[1] = target[1] - self._pose[1]
            error[2] = wrap_angle(target[2] - self._pose[2])
            impedance_acceleration(error, self._velocity, K, D, out=self._accel)
            np.multiply(self._inertia_diag, self._accel, out=effort)
        if not (math.isfinite(effort[0]) and math.isfinite(effort[1]) and math.isfinite(effort[2])):
            return self._undo(applied)  # e.g. K e overflowing: no force can be applied, nothing moves
        effort_limited = clip_norm(effort[:2], self.max_force)
        if not abs(effort[2]) <= self.max_torque:
            effort[2] = math.copysign(self.max_torque, effort[2])
            effort_limited = True

        # Semi-implicit Euler: the velocity first (forces at x_k, v_k), then the position with the new velocity.
        accel = self._accel
        np.multiply(self._damping_diag, self._velocity, out=accel)
        np.subtract(effort, accel, out=accel)
        accel += self._external
        accel /= self._inertia_diag
        accel *= dt
        self._velocity += accel
        velocity_limited = clip_norm(self._velocity[:2], self.max_speed)
        if abs(self._velocity[2]) > self.max_angular_speed:
            self._velocity[2] = math.copysign(self.max_angular_speed, self._velocity[2])
            velocity_limited = True
        self._pose[0] += dt * self._velocity[0]
        self._pose[1] += dt * self._velocity[1]
        self._pose[2] = wrap_angle(self._pose[2] + dt * self._velocity[2])
        if not (np.isfinite(self._pose).all() and np.isfinite(self._velocity).all()):
            self._pose[:] = self._previous_pose
            return self._undo(applied)
        return StepReport(mode=applied, effort_limited=effort_limited, velocity_limited=velocity_limited)

    def _undo(self, applied: str) -> StepReport:
        """Keep the pose of the start of the tick, at rest, with no effort: a non-finite step never lands."""
        self._velocity[:] = 0.0
        self._effort[:] = 0.0
        return StepReport(mode=applied, undone=True)

    def _applied_mode(self, mode: str, reference_pose: np.ndarray | None) -> str:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}: expected one of {', '.join(map(repr, MODES))}")
        if mode == "track" and reference_pose is None:
            mode = "hold"
        if mode == "hold":
            if not self._hold_latched:
                self.hold()
        else:
            self._hold_latched = False
        return mode


def _pose3(name: str, pose: np.ndarray | tuple[float, float, float]) -> np.ndarray:
    """Validate a planar pose and wrap its angle."""
    array = np.asarray(pose, dtype=float)
    if array.shape != (3,) or not np.all(np.isfinite(array)):
        raise ValueError(f"{name} must be a finite (x, y, angle) of shape (3,), got {pose!r}")
    array = array.copy()
    array[2] = wrap_angle(array[2])
    return array
