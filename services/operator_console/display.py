"""What the console's page plots: continuous orientation curves (pure functions, no I/O).

The paper's Fig. 5 plots the tool's orientation in axis-angle form over time. A rotation vector taken with the
canonical sign (``w >= 0``, angle in ``[0, pi]``) jumps from ``+pi u`` to ``-pi u`` when the rotation passes
half a turn, which a probe pointing down (a half turn about ``x``, :data:`teleassist.operator_scripts.
DOWNWARD_ORIENTATION`) does all the time. :class:`ContinuousOrientation` therefore keeps each stream's
quaternion on the hemisphere of its previous sample and takes the angle in ``[0, 2 pi)``, and unwraps planar angles,
so that each curve is continuous.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist.spaces import StateSpace, wrap_angle

__all__ = ["ContinuousOrientation", "continuous_rotvec", "dof_labels", "unwrap_angle"]

Array = NDArray[np.float64]


def continuous_rotvec(q: ArrayLike, previous: ArrayLike | None = None) -> tuple[Array, Array]:
    """Rotation vector of ``q`` with the sign of ``q`` nearest to ``previous``.

    Parameters
    ----------
    q : array-like of shape (4,)
        Unit quaternion ``(w, x, y, z)``.
    previous : array-like of shape (4,), optional
        The previous sample of the same stream (as returned here); None takes ``w >= 0``.

    Returns
    -------
    rotvec : ndarray of shape (3,)
        ``angle * axis`` with ``angle = 2 atan2(|u|, w)`` in ``[0, 2 pi]``, in rad.
    q : ndarray of shape (4,)
        The signed quaternion used, to pass as ``previous`` next time.
    """
    q = np.array(q, dtype=float)
    if previous is None:
        if q[0] < 0.0:
            q = -q
    elif float(np.dot(q, previous)) < 0.0:
        q = -q
    u = q[1:]
    s = float(np.linalg.norm(u))
    if s < 1e-12:
        return 2.0 * u / q[0], q
    return (2.0 * math.atan2(s, q[0]) / s) * u, q


def unwrap_angle(angle: float, previous: float | None = None) -> float:
    """``angle`` shifted by a multiple of ``2 pi`` to be within ``pi`` of ``previous`` (None: unchanged)."""
    if previous is None:
        return float(angle)
    return float(previous + wrap_angle(angle - previous))


class ContinuousOrientation:
    """Per-stream continuity of orientation curves (not thread-safe: one owner).

    Parameters
    ----------
    space : StateSpace
        ``planar`` plots the angle, ``pose`` the rotation vector; other spaces have no orientation.
    """

    def __init__(self, space: StateSpace) -> None:
        self.space = space
        self._previous: dict[str, object] = {}

    def __call__(self, stream: str, pose: ArrayLike) -> list[float]:
        """The orientation of ``pose`` to plot, continuous with the previous call on ``stream``.

        Returns
        -------
        values : list of float
            ``[angle]`` (rad) in the planar space, ``[rx, ry, rz]`` (rad) in the pose space, ``[]`` otherwise.
        """
        pose = np.asarray(pose, dtype=float)
        if self.space.name == "planar":
            value = unwrap_angle(float(pose[2]), self._previous.get(stream))  # type: ignore[arg-type]
            self._previous[stream] = value
            return [value]
        if self.space.name == "pose":
            rotvec, q = continuous_rotvec(pose[3:7], self._previous.get(stream))  # type: ignore[arg-type]
            self._previous[stream] = q
            return rotvec.tolist()
        return []


def dof_labels(space: StateSpace) -> list[str]:
    """Names of the tangent degrees of freedom, for authority bars and plots.

    ``["x", "y", "angle"]`` (planar), ``["x", "y", "z", "rx", "ry", "rz"]`` (pose), ``["x0", ...]`` otherwise.
    """
    if space.name == "planar":
        return ["x", "y", "angle"]
    if space.name == "pose":
        return ["x", "y", "z", "rx", "ry", "rz"]
    return [f"x{i}" for i in range(space.n_tangent)]
