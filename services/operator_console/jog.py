"""Velocity-style jogging of the operator's pose command: pure functions, no I/O.

A jog twist (six deflections in ``[-1, 1]`` of the world axes) becomes a velocity and moves the command pose by one
period, on each part's manifold; a leash keeps the commanded position within ``max_lead`` of the arm's. The
integration rules: ``docs/design/operator-console.md``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist import quaternion as quat
from teleassist.spaces import StateSpace, wrap_angle

__all__ = ["ROTATION_FRAMES", "TWIST_AXES", "JogIntegrator", "JogSettings", "jog_step", "leash", "velocity_from_twist"]

Array = NDArray[np.float64]

#: The six jog axes, in the order the browser sends them: translation then rotation, world axes.
TWIST_AXES = ("x", "y", "z", "rx", "ry", "rz")

#: Axes about which an orientation is jogged.
ROTATION_FRAMES = ("world", "tool")


@dataclass(frozen=True)
class JogSettings:
    """The operator's speed scales.

    Parameters
    ----------
    linear_speed : float, default=0.1
        Translation speed at full deflection, in m/s.
    angular_speed : float, default=0.5
        Rotation speed at full deflection, in rad/s.
    fine_scale : float, default=0.25
        Factor applied to both speeds while "fine" is held (Shift), in (0, 1].
    rotation_frame : {"world", "tool"}, default="world"
        Axes of the orientation jog (pose space only).
    max_lead : float or None, default=0.25
        Largest distance of the commanded position from the arm's, in m; None: no leash.
    """

    linear_speed: float = 0.1  # in m/s
    angular_speed: float = 0.5  # in rad/s
    fine_scale: float = 0.25
    rotation_frame: str = "world"
    max_lead: float | None = 0.25  # in m

    def __post_init__(self) -> None:
        for name in ("linear_speed", "angular_speed"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
        if not (isinstance(self.fine_scale, int | float) and 0 < self.fine_scale <= 1):
            raise ValueError(f"fine_scale must be in (0, 1], got {self.fine_scale!r}")
        if self.rotation_frame not in ROTATION_FRAMES:
            raise ValueError(f"rotation_frame must be one of {ROTATION_FRAMES}, got {self.rotation_frame!r}")
        if self.max_lead is not None and not (
            isinstance(self.max_lead, int | float) and math.isfinite(self.max_lead) and self.max_lead > 0
        ):
            raise ValueError(f"max_lead must be a positive finite number or None, got {self.max_lead!r}")


def velocity_from_twist(space: StateSpace, twist: ArrayLike, settings: JogSettings, *, fine: bool = False) -> Array:
    """The tangent velocity of a jog twist in ``space``.

    Parameters
    ----------
    space : StateSpace
        ``planar`` takes ``(vx, vy, wz)``, ``pose`` all six axes, ``euclidean-<n>`` the first ``n`` axes
        (``n <= 6``; further coordinates get 0).
    twist : array-like of shape (6,)
        Deflections ``(vx, vy, vz, wx, wy, wz)``; each is clipped to ``[-1, 1]``.
    settings : JogSettings
    fine : bool, default=False
        Scale the speeds by ``settings.fine_scale``.

    Returns
    -------
    velocity : ndarray of shape (n_tangent,)
        m/s for R coordinates, rad/s for S1 and S3 ones.
    """
    twist = np.clip(np.asarray(twist, dtype=float).reshape(6), -1.0, 1.0)
    scale = settings.fine_scale if fine else 1.0
    linear = settings.linear_speed * scale
    angular = settings.angular_speed * scale
    if space.name == "planar":
        return np.array([linear * twist[0], linear * twist[1], angular * twist[5]])
    if space.name == "pose":
        return np.concatenate([linear * twist[:3], angular * twist[3:]])
    velocity = np.zeros(space.n_tangent)
    n = min(space.n_tangent, 6)
    velocity[:n] = linear * twist[:n]
    return velocity


def jog_step(
    space: StateSpace, pose: ArrayLike, velocity: ArrayLike, dt: float, rotation_frame: str = "world"
) -> Array:
    """Integrate a command pose by one period of a constant tangent velocity.

    Parameters
    ----------
    space : StateSpace
    pose : array-like of shape (n_ambient,)
    velocity : array-like of shape (n_tangent,)
        From :func:`velocity_from_twist`.
    dt : float
        Period, in s.
    rotation_frame : {"world", "tool"}, default="world"
        ``Exp(w dt) * q`` or ``q * Exp(w dt)`` for an S3 part.

    Returns
    -------
    pose : ndarray of shape (n_ambient,)
        A new array; quaternions renormalised (their sign is kept, so a sequence of steps stays continuous).
    """
    pose = np.array(pose, dtype=float)
    step = np.asarray(velocity, dtype=float) * dt
    for part in space.parts:
        a, t = space.ambient_slice(part.name), space.tangent_slice(part.name)
        if part.kind == "R":
            pose[a] += step[t]
        elif part.kind == "S1":
            pose[a] = wrap_angle(pose[a] + step[t])
        else:
            rotation = quat.from_rotvec(step[t])
            q = quat.multiply(rotation, pose[a]) if rotation_frame == "world" else quat.multiply(pose[a], rotation)
            pose[a] = q / np.linalg.norm(q)
    return pose


def leash(space: StateSpace, pose: ArrayLike, anchor: ArrayLike, max_lead: float) -> Array:
    """Pull the position (all R coordinates together) of ``pose`` to within ``max_lead`` of ``anchor``'s.

    Parameters
    ----------
    space : StateSpace
    pose, anchor : array-like of shape (n_ambient,)
        The command and the arm's state.
    max_lead : float
        In m.

    Returns
    -------
    pose : ndarray of shape (n_ambient,)
        ``pose`` unchanged if close enough, else its position moved along the line to the anchor's onto the
        sphere of radius ``max_lead``; other parts unchanged.
    """
    pose = np.array(pose, dtype=float)
    anchor = np.asarray(anchor, dtype=float)
    linear = [part.name for part in space.parts if part.kind == "R"]
    if not linear:
        return pose
    index = space.ambient_indices(linear)
    lead = pose[index] - anchor[index]
    distance = float(np.linalg.norm(lead))
    if distance > max_lead:
        pose[index] = anchor[index] + lead * (max_lead / distance)
    return pose


class JogIntegrator:
    """The operator's command pose, integrated from jog twists.

    Parameters
    ----------
    space : StateSpace
    pose : array-like of shape (n_ambient,)
        Initial command, usually the arm's pose.

    Attributes
    ----------
    pose_ : ndarray of shape (n_ambient,)
        The current command.
    """

    def __init__(self, space: StateSpace, pose: ArrayLike) -> None:
        self.space = space
        self.pose_ = space.check_states(np.asarray(pose, dtype=float).reshape(1, -1), what="pose")[0]

    def reset(self, pose: ArrayLike) -> Array:
        """Put the command at ``pose`` (the clutch: the arm's pose when the dead-man is pressed).

        Returns
        -------
        pose : ndarray of shape (n_ambient,)
            ``pose_``, a copy of ``pose``.
        """
        self.pose_ = np.array(pose, dtype=float)
        return self.pose_

    def step(
        self,
        twist: ArrayLike,
        dt: float,
        settings: JogSettings,
        *,
        fine: bool = False,
        anchor: ArrayLike | None = None,
    ) -> Array:
        """Advance the command by one period.

        Parameters
        ----------
        twist : array-like of shape (6,)
            Jog deflections, see :func:`velocity_from_twist`.
        dt : float
            In s.
        settings : JogSettings
        fine : bool, default=False
        anchor : array-like of shape (n_ambient,), optional
            The arm's pose, for the leash (``settings.max_lead``).

        Returns
        -------
        pose : ndarray of shape (n_ambient,)
            ``pose_``, updated.
        """
        velocity = velocity_from_twist(self.space, twist, settings, fine=fine)
        pose = jog_step(self.space, self.pose_, velocity, dt, settings.rotation_frame)
        if anchor is not None and settings.max_lead is not None:
            pose = leash(self.space, pose, anchor, settings.max_lead)
        self.pose_ = pose
        return pose
