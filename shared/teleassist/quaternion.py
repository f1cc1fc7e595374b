"""Unit quaternions ``(w, x, y, z)``, Hamilton product, ``q`` rotating body into parent (``docs/conventions.md``).

``q`` and ``-q`` are the same rotation: functions returning rotation vectors or comparing rotations are sign-aware.
All broadcast over leading dimensions; the compiled twins are :mod:`teleassist._rotation_kernels`. Jacobians: Sola
et al., "A micro Lie theory for state estimation in robotics", arXiv:1812.01537.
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


def matrix_from_quaternion(q: ArrayLike, out: Array | None = None) -> Array:
    """Rotation matrix ``R(q)`` of shape ``(..., 3, 3)``, into ``out`` if given; ``q`` is normalised here.

    ``q`` need not be canonical (``q`` and ``-q`` give the same matrix) nor of unit norm, but must not be zero.
    """
    q = np.asarray(q, dtype=float)
    out = np.empty((*q.shape[:-1], 3, 3)) if out is None else out
    w, x, y, z = np.moveaxis(q, -1, 0)
    s = 2.0 / (w * w + x * x + y * y + z * z)
    out[..., 0, 0] = 1.0 - s * (y * y + z * z)
    out[..., 0, 1] = s * (x * y - w * z)
    out[..., 0, 2] = s * (x * z + w * y)
    out[..., 1, 0] = s * (x * y + w * z)
    out[..., 1, 1] = 1.0 - s * (x * x + z * z)
    out[..., 1, 2] = s * (y * z - w * x)
    out[..., 2, 0] = s * (x * z - w * y)
    out[..., 2, 1] = s * (y * z + w * x)
    out[..., 2, 2] = 1.0 - s * (x * x + y * y)
    return out


def quaternion_from_matrix(R: ArrayLike, out: Array | None = None) -> Array:
    """Canonical unit quaternion (``w >= 0``) of rotation matrices ``(..., 3, 3)``, into ``out`` if given.

    Shepperd's method: ``4 q q^T`` is linear in the entries of ``R``; its row with the largest diagonal entry (one
    of ``4 w^2 = 1 + trace``, ``4 x^2 = 1 + 2 R_00 - trace``, ...) is ``4 q_i q`` with ``|q_i| >= 1/2``, which
    normalised is ``+-q``, well conditioned.
    """
    R = np.asarray(R, dtype=float)
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = np.moveaxis(R, (-2, -1), (0, 1))
    trace = r00 + r11 + r22
    M = np.empty((*R.shape[:-2], 4, 4))  # 4 q q^T
    M[..., 0, 0], M[..., 1, 1] = 1.0 + trace, 1.0 + 2.0 * r00 - trace
    M[..., 2, 2], M[..., 3, 3] = 1.0 + 2.0 * r11 - trace, 1.0 + 2.0 * r22 - trace
    M[..., 0, 1] = M[..., 1, 0] = r21 - r12
    M[..., 0, 2] = M[..., 2, 0] = r02 - r20
    M[..., 0, 3] = M[..., 3, 0] = r10 - r01
    M[..., 1, 2] = M[..., 2, 1] = r01 + r10
    M[..., 1, 3] = M[..., 3, 1] = r02 + r20
    M[..., 2, 3] = M[..., 3, 2] = r12 + r21
    best = np.argmax(np.diagonal(M, axis1=-2, axis2=-1), axis=-1)
    q = np.take_along_axis(M, best[..., None, None], axis=-2)[..., 0, :]
    q /= np.copysign(np.sqrt(np.sum(q * q, axis=-1, keepdims=True)), q[..., :1])  # unit norm, w >= 0
    if out is None:
        return q
    out[...] = q
    return out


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
