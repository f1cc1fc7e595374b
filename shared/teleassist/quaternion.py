"""Unit quaternions and the rotation group, scalar first.

Conventions (see ``docs/conventions.md``): a quaternion is ``(w, x, y, z)``, the product is Hamilton's and
``q`` rotates body coordinates into the parent frame. ``q`` and ``-q`` are the same rotation; every function
here that returns a rotation vector or compares rotations is sign-aware.

All functions broadcast over leading dimensions: ``q`` has shape ``(..., 4)``, rotation vectors ``(..., 3)``.

References
----------
Sola, J., Deray, J. and Atchuthan, D. "A micro Lie theory for state estimation in robotics", arXiv:1812.01537.
Zeestraten, M. J. A. et al. "An approach for imitation learning on Riemannian manifolds", RA-L 2(3), 2017,
doi:10.1109/LRA.2017.2657001.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

_SMALL_ANGLE = 1e-8  # rad; below this, series expansions replace the closed forms


def multiply(q1: ArrayLike, q2: ArrayLike) -> Array:
    """Hamilton product ``q1 * q2`` of arrays of shape ``(..., 4)``."""
    q1 = np.asarray(q1, dtype=float)
    q2 = np.asarray(q2, dtype=float)
    w1, x1, y1, z1 = np.moveaxis(q1, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(q2, -1, 0)
    return np.stack(
        (
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ),
        axis=-1,
    )


def conjugate(q: ArrayLike) -> Array:
    """Conjugate ``(w, -x, -y, -z)``, the inverse of a unit quaternion."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def normalize(q: ArrayLike) -> Array:
    """Scale to unit norm. Raises ``ValueError`` for a zero quaternion."""
    q = np.asarray(q, dtype=float)
    norm = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(norm < 1e-12):
        raise ValueError("cannot normalise a zero quaternion")
    return q / norm


def canonical(q: ArrayLike) -> Array:
    """The representative of ``+-q`` with a non-negative scalar part."""
    q = np.asarray(q, dtype=float)
    return np.where(q[..., :1] < 0.0, -q, q)


def left_matrix(q: ArrayLike) -> Array:
    """Left-multiplication matrix ``E(q)`` with ``q * e = E(q) e``, shape ``(..., 4, 4)``.

    For a unit ``q`` it is orthogonal, ``E(q)^{-1} = E(q)^T = E(conj q)``. It is the orientation block of a task
    frame's ``A_j`` in eq. (1).

    .. math::
        E(q) = \\begin{bmatrix} w & -x & -y & -z \\\\ x & w & -z & y \\\\ y & z & w & -x \\\\ z & -y & x & w
        \\end{bmatrix}
    """
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack(
        (
            np.stack((w, -x, -y, -z), axis=-1),
            np.stack((x, w, -z, y), axis=-1),
            np.stack((y, z, w, -x), axis=-1),
            np.stack((z, -y, x, w), axis=-1),
        ),
        axis=-2,
    )


def from_rotvec(v: ArrayLike) -> Array:
    """Exponential map: the unit quaternion of the rotation vector ``v`` (angle times axis, rad).

    .. math:: \\mathrm{Exp}(v) = (\\cos(\\theta/2), \\sin(\\theta/2) v / \\theta), \\quad \\theta = |v|
    """
    v = np.asarray(v, dtype=float)
    theta = np.linalg.norm(v, axis=-1, keepdims=True)
    half = 0.5 * theta
    small = theta < _SMALL_ANGLE
    # sin(theta/2)/theta -> 1/2 - theta^2/48 for small angles
    scale = np.where(small, 0.5 - theta**2 / 48.0, np.sin(half) / np.where(small, 1.0, theta))
    return np.concatenate((np.cos(half), scale * v), axis=-1)


def to_rotvec(q: ArrayLike) -> Array:
    """Logarithmic map: the rotation vector (rad) of ``q``, sign-aware (``q`` and ``-q`` give the same vector).

    The angle is in ``[0, pi]``; it is computed with ``atan2`` of the vector and scalar parts, which stays
    accurate near zero and near ``pi``, unlike ``arccos`` of the scalar part. Flipping the sign of ``q`` when
    ``w < 0`` is folded into the scale factor: ``sign(w) * 2 atan2(|u|, |w|) / |u|``.
    """
    q = np.asarray(q, dtype=float)
    w = q[..., :1]
    u = q[..., 1:]
    s = np.sqrt(np.sum(u * u, axis=-1, keepdims=True))
    aw = np.abs(w)
    sign = np.where(w < 0.0, -1.0, 1.0)
    small = s < _SMALL_ANGLE
    # 2 atan2(s, |w|) / s -> 2 / |w| for small angles
    scale = np.where(small, 2.0 / np.where(aw == 0.0, 1.0, aw), 2.0 * np.arctan2(s, aw) / np.where(small, 1.0, s))
    return (sign * scale) * u


def rotvec_rows(w: Array, u: Array) -> Array:
    """:func:`to_rotvec` for quaternions stored by rows: scalars ``(..., N)`` and vectors ``(..., 3, N)``.

    Returns rotation vectors of shape ``(..., 3, N)``; the layout suits batched matrix products over samples.
    """
    s = np.sqrt(np.einsum("...in,...in->...n", u, u))
    aw = np.abs(w)
    small = s < _SMALL_ANGLE
    scale = np.where(small, 2.0 / np.where(aw == 0.0, 1.0, aw), 2.0 * np.arctan2(s, aw) / np.where(small, 1.0, s))
    scale = np.copysign(scale, w)
    return u * scale[..., None, :]


def matrix_from_quaternion(q: ArrayLike) -> Array:
    """Rotation matrix ``R(q)`` of shape ``(..., 3, 3)``; ``q`` need not be canonical."""
    w, x, y, z = np.moveaxis(np.asarray(q, dtype=float), -1, 0)
    return np.stack(
        (
            np.stack((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)), axis=-1),
            np.stack((2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)), axis=-1),
            np.stack((2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)), axis=-1),
        ),
        axis=-2,
    )


def quaternion_from_matrix(R: ArrayLike) -> Array:
    """Canonical unit quaternion of rotation matrices ``(..., 3, 3)`` (Shepperd's method, numerically safe)."""
    R = np.asarray(R, dtype=float)
    m00, m11, m22 = R[..., 0, 0], R[..., 1, 1], R[..., 2, 2]
    trace = m00 + m11 + m22
    # Four candidate solutions; pick the one with the largest pivot for each matrix.
    cands = np.stack(
        (
            np.stack((1 + trace, R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                      R[..., 1, 0] - R[..., 0, 1]), axis=-1),
            np.stack((R[..., 2, 1] - R[..., 1, 2], 1 + m00 - m11 - m22, R[..., 0, 1] + R[..., 1, 0],
                      R[..., 0, 2] + R[..., 2, 0]), axis=-1),
            np.stack((R[..., 0, 2] - R[..., 2, 0], R[..., 0, 1] + R[..., 1, 0], 1 - m00 + m11 - m22,
                      R[..., 1, 2] + R[..., 2, 1]), axis=-1),
            np.stack((R[..., 1, 0] - R[..., 0, 1], R[..., 0, 2] + R[..., 2, 0], R[..., 1, 2] + R[..., 2, 1],
                      1 - m00 - m11 + m22), axis=-1),
        ),
        axis=-2,
    )
    pivots = np.stack((1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22), axis=-1)
    best = np.argmax(pivots, axis=-1)
    q = np.take_along_axis(cands, best[..., None, None], axis=-2)[..., 0, :]
    return canonical(normalize(q))


def wxyz_from_xyzw(q: ArrayLike) -> Array:
    """Reorder ``(x, y, z, w)`` (ROS, scipy's default) into teleassist's ``(w, x, y, z)``."""
    q = np.asarray(q, dtype=float)
    return np.concatenate((q[..., 3:], q[..., :3]), axis=-1)


def xyzw_from_wxyz(q: ArrayLike) -> Array:
    """Reorder teleassist's ``(w, x, y, z)`` into ``(x, y, z, w)`` (ROS, scipy's default)."""
    q = np.asarray(q, dtype=float)
    return np.concatenate((q[..., 1:], q[..., :1]), axis=-1)


def angle_between(q1: ArrayLike, q2: ArrayLike) -> Array:
    """Rotation angle (rad, in ``[0, pi]``) of ``conj(q1) * q2``, sign-aware."""
    rel = multiply(conjugate(q1), q2)
    return 2.0 * np.arctan2(np.linalg.norm(rel[..., 1:], axis=-1), np.abs(rel[..., 0]))


def skew(v: ArrayLike) -> Array:
    """Skew-symmetric matrices ``[v]_x`` of shape ``(..., 3, 3)`` with ``[v]_x u = v x u``."""
    x, y, z = np.moveaxis(np.asarray(v, dtype=float), -1, 0)
    zero = np.zeros_like(x)
    return np.stack(
        (np.stack((zero, -z, y), axis=-1), np.stack((z, zero, -x), axis=-1), np.stack((-y, x, zero), axis=-1)),
        axis=-2,
    )


def right_jacobian(v: ArrayLike) -> Array:
    """Right Jacobian ``J_r(v)`` of SO(3), ``Exp(v + d) ~ Exp(v) Exp(J_r(v) d)``, shape ``(..., 3, 3)``.

    .. math:: J_r(v) = I - \\frac{1 - \\cos\\theta}{\\theta^2} [v]_\\times
              + \\frac{\\theta - \\sin\\theta}{\\theta^3} [v]_\\times^2
    """
    v = np.asarray(v, dtype=float)
    theta2 = np.sum(v * v, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / safe**2)
    b = np.where(small, 1.0 / 6.0 - theta2 / 120.0, (safe - np.sin(safe)) / safe**3)
    K = skew(v)
    return np.eye(3) - a * K + b * (K @ K)


def right_jacobian_inverse(v: ArrayLike) -> Array:
    """Inverse right Jacobian ``J_r(v)^{-1}``: ``Exp(v) Exp(d) ~ Exp(v + J_r(v)^{-1} d)``, shape ``(..., 3, 3)``.

    .. math:: J_r^{-1}(v) = I + \\tfrac12 [v]_\\times
              + \\Big(\\frac{1}{\\theta^2} - \\frac{1 + \\cos\\theta}{2 \\theta \\sin\\theta}\\Big) [v]_\\times^2
    """
    v = np.asarray(v, dtype=float)
    theta2 = np.sum(v * v, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    safe = np.where(small, 1.0, theta)
    c = np.where(small, 1.0 / 12.0 + theta2 / 720.0,
                 1.0 / safe**2 - (1.0 + np.cos(safe)) / (2.0 * safe * np.sin(safe)))
    K = skew(v)
    return np.eye(3) + 0.5 * K + c * (K @ K)


def mean(q: ArrayLike, weights: ArrayLike | None = None) -> Array:
    """Weighted rotation average of ``q`` (``(n, 4)``), sign-aware (Markley's eigenvector method).

    The principal eigenvector of ``sum_n w_n q_n q_n^T`` is invariant to the sign of each ``q_n``. It is the
    chordal L2 mean; :meth:`teleassist.spaces.StateSpace.mean` refines it to the geodesic (Karcher) mean.
    """
    q = np.asarray(q, dtype=float)
    w = np.ones(len(q)) if weights is None else np.asarray(weights, dtype=float)
    M = np.einsum("n,ni,nj->ij", w, q, q)
    _, vecs = np.linalg.eigh(M)
    return canonical(vecs[:, -1])
