"""Rotation maths for the compiled kernels (numba): the twins of :mod:`teleassist.quaternion` and ``wrap_angle``.

Quaternions are ``(w, x, y, z)``, Hamilton product; ``tests/shared/test_quaternion.py`` holds each function to its
NumPy twin. The kernels inline these functions, and numba's disk cache does not see edits made here: after
changing this file, delete ``shared/teleassist/__pycache__/*.nb[ic]`` (``docs/design/tick.md``).
"""

from __future__ import annotations

import math

from numba import njit

TWO_PI = 2.0 * math.pi
SMALL_ANGLE = 1e-8  # rad; below this |vector part| the logarithm is 2 v / |w| (as quaternion.to_rotvec)
_HALF_PI = 0.5 * math.pi
_QUARTER_PI = 0.25 * math.pi
_TAN_3PI_8 = 2.41421356237309504880
_HALF_PI_LOW = 6.123233995736765886130e-17  # pi / 2 - float(pi / 2)


@njit(cache=True, inline="always")
def wrap(a: float) -> float:
    """:func:`teleassist.spaces.wrap_angle` of one angle: into ``[-pi, pi)``, a rounded-up ``pi`` mapped to ``-pi``."""
    w = (a + math.pi) % TWO_PI - math.pi
    return -math.pi if w >= math.pi else w


@njit(cache=True, inline="always")
def atan2_nonneg(y: float, x: float) -> float:
    """``atan2(y, x)`` in ``[0, pi/2]`` for ``y, x >= 0``, not both zero (Cephes ``atan``, within 2 ulp).

    The ratio is reduced to ``|t| <= tan(pi/8)``: ``atan(y/x)`` up to 0.66, ``pi/4 + atan((y - x)/(y + x))`` up to
    tan(3 pi / 8), ``pi/2 - atan(x/y)`` above; then ``atan(t) = t + t z P(z) / Q(z)`` with ``z = t^2``, and the
    low-order bits of pi/2 are added back. The cases are selections, not branches, so that a loop over samples
    compiles to vector instructions (the C library's ``atan2`` is called one sample at a time). Moshier, S. L.,
    "Methods and programs for mathematical functions", Ellis Horwood, 1989.
    """
    hi = y > _TAN_3PI_8 * x
    lo = y <= 0.66 * x
    num = -x if hi else (y if lo else y - x)
    den = y if hi else (x if lo else y + x)
    base = _HALF_PI if hi else (0.0 if lo else _QUARTER_PI)
    low = _HALF_PI_LOW if hi else (0.0 if lo else 0.5 * _HALF_PI_LOW)
    t = num / den
    z = t * t
    p = (
        (((-8.750608600031904122785e-1 * z - 1.615753718733365076637e1) * z - 7.500855792314704667340e1) * z
         - 1.228866684490136173410e2) * z
        - 6.485021904942025371773e1
    )
    q = (
        ((((z + 2.485846490142306297962e1) * z + 1.650270098316988542046e2) * z + 4.328810604912902668951e2) * z
         + 4.853903996359136964868e2) * z
        + 1.945506571482613964425e2
    )
    return base + ((t * (z * p / q) + t) + low)


@njit(cache=True, inline="always")
def log_rel(bw: float, bx: float, by: float, bz: float, qw: float, qx: float, qy: float, qz: float):
    """Rotation vector of ``conj(b) * q``, sign-aware (:func:`teleassist.quaternion.to_rotvec`), as a tuple.

    ``sign(w) 2 atan2(|v|, |w|) / |v|`` times the vector part ``v`` of the product, ``2 v / |w|`` for tiny
    ``|v|``; the small-angle case is a selection, not a branch.
    """
    bx, by, bz = -bx, -by, -bz
    w = bw * qw - bx * qx - by * qy - bz * qz
    x = bw * qx + bx * qw + by * qz - bz * qy
    y = bw * qy - bx * qz + by * qw + bz * qx
    z = bw * qz + bx * qy - by * qx + bz * qw
    s = math.sqrt(x * x + y * y + z * z)
    aw = abs(w)
    big = s >= SMALL_ANGLE
    scale = 2.0 * atan2_nonneg(s, aw) / (s if big else 1.0) if big else 2.0 / (aw if aw != 0.0 else 1.0)
    scale = -scale if w < 0.0 else scale
    return scale * x, scale * y, scale * z


@njit(cache=True)
def log_into(base, q, out) -> None:
    """``out[:3]`` = the rotation vector of ``conj(base) * q`` (:func:`log_rel` on arrays)."""
    out[0], out[1], out[2] = log_rel(base[0], base[1], base[2], base[3], q[0], q[1], q[2], q[3])


@njit(cache=True)
def multiply(a, b, out) -> None:
    """Hamilton product ``a * b`` into ``out`` (:func:`teleassist.quaternion.multiply`)."""
    w1, x1, y1, z1 = a[0], a[1], a[2], a[3]
    w2, x2, y2, z2 = b[0], b[1], b[2], b[3]
    out[0] = w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2
    out[1] = w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2
    out[2] = w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2
    out[3] = w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2


@njit(cache=True)
def exp_into(v, out) -> None:
    """The unit quaternion of the rotation vector ``v`` into ``out`` (:func:`teleassist.quaternion.from_rotvec`)."""
    theta = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
    scale = 0.5 - theta * theta / 48.0 if theta < SMALL_ANGLE else math.sin(0.5 * theta) / theta
    out[0] = math.cos(0.5 * theta)
    out[1] = scale * v[0]
    out[2] = scale * v[1]
    out[3] = scale * v[2]


@njit(cache=True)
def right_jacobian_into(v, inverse: bool, out) -> None:
    """``J_r(v)`` or its inverse into ``out`` (3, 3) (:func:`teleassist.quaternion.right_jacobian`,
    :func:`~teleassist.quaternion.right_jacobian_inverse`): ``I - a K + b K^2``, ``K = [v]_x``, entry by entry."""
    x, y, z = v[0], v[1], v[2]
    theta2 = x * x + y * y + z * z
    theta = math.sqrt(theta2)
    if inverse:
        a = -0.5  # J^-1 = I + K/2 + b K^2
        if theta < 1e-4:
            b = 1.0 / 12.0 + theta2 / 720.0
        else:
            b = 1.0 / theta2 - (1.0 + math.cos(theta)) / (2.0 * theta * math.sin(theta))
    elif theta < 1e-4:
        a = 0.5 - theta2 / 24.0
        b = 1.0 / 6.0 - theta2 / 120.0
    else:
        a = (1.0 - math.cos(theta)) / theta2
        b = (theta - math.sin(theta)) / (theta2 * theta)
    # K = [[0, -z, y], [z, 0, -x], [-y, x, 0]]; K^2 = v v^T - theta^2 I
    out[0, 0] = 1.0 + b * (x * x - theta2)
    out[1, 1] = 1.0 + b * (y * y - theta2)
    out[2, 2] = 1.0 + b * (z * z - theta2)
    out[0, 1] = a * z + b * x * y
    out[1, 0] = -a * z + b * x * y
    out[0, 2] = -a * y + b * x * z
    out[2, 0] = a * y + b * x * z
    out[1, 2] = a * x + b * y * z
    out[2, 1] = -a * x + b * y * z


@njit(cache=True)
def matrix_into(q, out, start: int) -> None:
    """``R(q)`` of a unit ``q`` into ``out[start:start+3, start:start+3]`` (the other entries are left alone)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    a, b, c = start, start + 1, start + 2
    out[a, a], out[a, b], out[a, c] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    out[b, a], out[b, b], out[b, c] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    out[c, a], out[c, b], out[c, c] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)


@njit(cache=True)
def quaternion_of_matrix(placement):
    """(w, x, y, z), ``w >= 0``, of the rotation in ``placement[:3, :3]`` (a 3x3 rotation or a 4x4 placement;
    Shepperd's method)."""
    r = placement
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    if trace >= max(r[0, 0], r[1, 1], r[2, 2]):
        s = 2.0 * math.sqrt(1.0 + trace)
        w, x, y, z = 0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
    elif r[0, 0] >= r[1, 1] and r[0, 0] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + 2.0 * r[0, 0] - trace)
        w, x, y, z = (r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
    elif r[1, 1] >= r[2, 2]:
        s = 2.0 * math.sqrt(1.0 + 2.0 * r[1, 1] - trace)
        w, x, y, z = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + 2.0 * r[2, 2] - trace)
        w, x, y, z = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s
    norm = math.sqrt(w * w + x * x + y * y + z * z) * (1.0 if w >= 0.0 else -1.0)
    return w / norm, x / norm, y / norm, z / norm
