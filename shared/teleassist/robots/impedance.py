"""Impedance math shared by the simulated robots.

A reference from the assistance fusion carries LQR gains for a unit-mass double integrator per tangent degree of
freedom (``docs/conventions.md``, "Stiffness and damping in a reference"): a stiffness ``K`` in 1/s^2 and a
damping ``D`` in 1/s, both ``(n_tan, n_tan)`` and expressed in the world frame. A robot turns them into a commanded
task acceleration and scales it by its own task-space inertia ``Lambda``:

.. math::

    a = K e - D v, \\qquad f = \\Lambda a,

with ``e`` the world-frame tangent error from the tool to the reference and ``v`` the world-frame tool velocity.
This is the feedback ``u = K_p (\\mu - x) - K_v \\dot x`` of the paper's infinite-horizon LQR tracking of the
fused reference (eqs. 8-9; SSRR 2016, Sec. IV) applied to a real inertia.

The functions here are unchecked inner functions (the callers validate once) and write into ``out`` so that the
1 kHz tick allocates nothing.

References
----------
.. [1] I. Havoutis and S. Calinon, "Learning assistive teleoperation behaviors from demonstration", IEEE SSRR 2016,
   doi:10.1109/SSRR.2016.7784298.
.. [2] O. Khatib, "A unified approach for motion and force control of robot manipulators: The operational space
   formulation", IEEE Journal on Robotics and Automation 3(1), 1987, doi:10.1109/JRA.1987.1087068.
.. [3] C. W. Wampler, "Manipulator inverse kinematic solutions based on vector formulations and damped
   least-squares methods", IEEE Trans. SMC 16(1), 1986, doi:10.1109/TSMC.1986.289285.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv

from teleassist import quaternion as quat
from teleassist.spaces import wrap_angle

__all__ = [
    "GainBounds",
    "approach_pose",
    "clip_norm",
    "critically_damped_gains",
    "damped_task_inertia",
    "gain_problem",
    "impedance_acceleration",
    "n_linear",
    "wrap_angle",  # teleassist.spaces.wrap_angle, re-exported for the robots
]


def impedance_acceleration(
    error: np.ndarray, velocity: np.ndarray, stiffness: np.ndarray, damping: np.ndarray, out: np.ndarray
) -> np.ndarray:
    """Commanded task acceleration of the unit-mass impedance, ``a = K e - D v``.

    Parameters
    ----------
    error : ndarray of shape (n_tan,)
        World-frame tangent error from the tool to the reference (m, rad).
    velocity : ndarray of shape (n_tan,)
        World-frame tool velocity (m/s, rad/s).
    stiffness : ndarray of shape (n_tan, n_tan)
        ``K`` in 1/s^2, world frame.
    damping : ndarray of shape (n_tan, n_tan)
        ``D`` in 1/s, world frame.
    out : ndarray of shape (n_tan,)
        Written in place and returned; must not alias ``error`` or ``velocity``.

    Returns
    -------
    out : ndarray of shape (n_tan,)
        Acceleration in m/s^2 and rad/s^2.

    Notes
    -----
    .. math:: a = K e - D v
    """
    np.matmul(stiffness, error, out=out)
    out -= damping @ velocity
    return out


def damped_task_inertia(inverse_inertia: np.ndarray, damping: float, out: np.ndarray) -> np.ndarray:
    """Task-space inertia by damped least squares, robust near singularities.

    The operational-space inertia is ``Lambda = (J M^{-1} J^T)^{-1}`` [2]_; near a singularity ``J M^{-1} J^T``
    loses rank and the plain inverse blows up. The damped least-squares inverse [3]_ of the symmetric
    positive semi-definite matrix ``A = J M^{-1} J^T``,

    .. math:: \\Lambda_\\lambda = (A^2 + \\lambda^2 I)^{-1} A,

    maps each eigenvalue ``s`` of ``A`` to ``s / (s^2 + lambda^2)``: about ``1 / s`` while ``s >> lambda`` and
    smoothly down to zero in a direction that the arm cannot move, so that no large wrench is ever requested along
    it. ``A`` commutes with ``A^2 + lambda^2 I``, so the result is symmetric. The error against the exact inverse is
    the factor ``s^2 / (s^2 + lambda^2)`` on the inertia of each direction: below 1 % once ``s > 10 lambda``.

    Parameters
    ----------
    inverse_inertia : ndarray of shape (n_tan, n_tan)
        ``A = J M^{-1} J^T``, symmetric positive semi-definite (1/kg, 1/(kg m), 1/(kg m^2) blocks).
    damping : float
        ``lambda``, in the units of ``A``; a declared hyper-parameter of the robot, never a silent fallback.
    out : ndarray of shape (n_tan, n_tan)
        Written in place and returned.

    Returns
    -------
    out : ndarray of shape (n_tan, n_tan)
        ``Lambda_lambda``.
    """
    regularised = inverse_inertia @ inverse_inertia
    regularised.flat[:: regularised.shape[0] + 1] += damping * damping
    # A^2 + lambda^2 I is symmetric positive definite by construction (eigenvalues >= lambda^2): one Cholesky
    # solve, called through LAPACK directly (a quarter of numpy.linalg.solve's overhead on a 6x6).
    _, solution, info = dposv(regularised, inverse_inertia)
    if info != 0:
        raise FloatingPointError(
            f"damped task inertia: Cholesky solve failed (LAPACK info {info}); the inverse inertia is not finite"
        )
    out[:] = solution
    return out


def clip_norm(vector: np.ndarray, max_norm: float) -> bool:
    """Scale ``vector`` in place so that its Euclidean norm is at most ``max_norm`` (direction kept).

    Parameters
    ----------
    vector : ndarray of shape (n,)
        Modified in place.
    max_norm : float
        Bound on the norm, same unit as ``vector``.

    Returns
    -------
    clipped : bool
        Whether the vector was scaled down.
    """
    norm = math.hypot(*vector.tolist())  # no overflow for large finite entries, unlike sqrt(v @ v)
    if norm <= max_norm:  # False for a NaN norm: ``nan > max_norm`` would let it through
        return False
    if math.isfinite(norm):
        vector *= max_norm / norm
    else:  # a NaN or an infinite entry has no direction to keep: nothing is commanded
        vector[:] = 0.0
    return True


def critically_damped_gains(natural_frequency: float, n_tan: int) -> tuple[np.ndarray, np.ndarray]:
    """Isotropic critically damped unit-mass gains, ``K = omega^2 I`` and ``D = 2 omega I``.

    Parameters
    ----------
    natural_frequency : float
        ``omega`` in rad/s.
    n_tan : int
        Tangent dimension.

    Returns
    -------
    stiffness : ndarray of shape (n_tan, n_tan)
        In 1/s^2.
    damping : ndarray of shape (n_tan, n_tan)
        In 1/s.
    """
    eye = np.eye(n_tan)
    return natural_frequency**2 * eye, 2.0 * natural_frequency * eye


def n_linear(space: str) -> int:
    """How many leading tangent coordinates of ``space`` are translations (m): 2 for ``planar``, 3 for ``pose``.

    The others are rotations (rad): the angle of ``planar``, the rotation vector of ``pose``.
    """
    if space == "planar":
        return 2
    if space == "pose":
        return 3
    raise ValueError(f"unknown robot space {space!r}: expected 'planar' or 'pose'")


@dataclass(frozen=True, slots=True)
class GainBounds:
    """What a reference's unit-mass gains may be (``docs/conventions.md``) for the arm to accept it.

    Attributes
    ----------
    max_linear_stiffness, max_angular_stiffness : float
        Bound on each diagonal entry of ``K`` of the translational / rotational coordinates, in 1/s^2.
    max_linear_damping, max_angular_damping : float
        The same for ``D``, in 1/s.
    rtol : float
        Relative tolerance of the symmetry and positive semi-definiteness checks (of the largest entry).

    Notes
    -----
    A symmetric positive semi-definite matrix has ``|K_ij| <= sqrt(K_ii K_jj)``: bounding its diagonal bounds every
    entry, so the coupling terms need no bound of their own.
    """

    max_linear_stiffness: float = 2e4  # in 1/s^2
    max_angular_stiffness: float = 2e4  # in 1/s^2
    max_linear_damping: float = 500.0  # in 1/s
    max_angular_damping: float = 500.0  # in 1/s
    rtol: float = 1e-9


def gain_problem(
    name: str, matrix: np.ndarray, n_lin: int, max_linear: float, max_angular: float, unit: str, rtol: float
) -> str | None:
    """Why a gain matrix is unacceptable, or None: not finite, not symmetric, not PSD, or a diagonal too large.

    Parameters
    ----------
    name : str
        ``"stiffness"`` or ``"damping"``, for the message.
    matrix : ndarray of shape (n_tan, n_tan)
    n_lin : int
        Leading translational coordinates (:func:`n_linear`).
    max_linear, max_angular : float
        Bounds on the diagonal entries of the translational and rotational coordinates, in ``unit``.
    unit : str
        ``"1/s^2"`` or ``"1/s"``.
    rtol : float
        Relative tolerance (of the largest absolute entry) of the symmetry and eigenvalue checks.

    Returns
    -------
    problem : str or None
    """
    if not np.all(np.isfinite(matrix)):
        return f"{name} has non-finite entries"
    with np.errstate(over="ignore", invalid="ignore"):  # entries near the float range: an inf is a refusal
        return _gain_problem(name, matrix, n_lin, max_linear, max_angular, unit, rtol)


def _gain_problem(
    name: str, matrix: np.ndarray, n_lin: int, max_linear: float, max_angular: float, unit: str, rtol: float
) -> str | None:
    scale = float(np.max(np.abs(matrix))) if matrix.size else 0.0
    tol = rtol * max(1.0, scale)
    asymmetry = float(np.max(np.abs(matrix - matrix.T))) if matrix.size else 0.0
    if not asymmetry <= tol:
        return f"{name} is not symmetric (largest |K - K^T| entry {asymmetry:.3g})"
    diagonal = np.diagonal(matrix)
    for part, values, bound in (("translational", diagonal[:n_lin], max_linear),
                                ("rotational", diagonal[n_lin:], max_angular)):
        if values.size and float(values.max()) > bound:
            largest = float(values.max())
            return f"{name} of the {part} coordinates is {largest:.3g} {unit}, above the bound {bound:g} {unit}"
    smallest = float(np.linalg.eigvalsh(matrix)[0]) if matrix.size else 0.0  # symmetric within tol: one triangle
    if not smallest >= -tol:
        return f"{name} is not positive semi-definite (smallest eigenvalue {smallest:.3g} {unit})"
    return None


def approach_pose(
    space: str, current: np.ndarray, target: np.ndarray, max_linear: float, max_angular: float, out: np.ndarray
) -> bool:
    """Move ``current`` toward ``target`` by at most ``max_linear`` (m) and ``max_angular`` (rad); write ``out``.

    The translation moves along the straight line; the rotation along the geodesic (planar: the angle the short way
    round; pose: the world-frame rotation vector of ``target * conj(current)``, scaled down to ``max_angular``).

    Parameters
    ----------
    space : {"planar", "pose"}
    current, target : ndarray of shape (n_amb,)
        ``(x1, x2, angle)`` or ``(p, q)`` with q as (w, x, y, z).
    max_linear, max_angular : float
        Longest step, in m and rad (a speed times a tick).
    out : ndarray of shape (n_amb,)
        Written in place; may alias ``current``.

    Returns
    -------
    reached : bool
        Whether ``out`` is ``target`` (the remaining distance was within both steps).
    """
    n_lin = n_linear(space)
    delta = target[:n_lin] - current[:n_lin]
    distance = math.sqrt(float(delta @ delta))
    reached = distance <= max_linear
    if space == "planar":
        turn = wrap_angle(float(target[2] - current[2]))
        angle_reached = abs(turn) <= max_angular
        new_angle = float(target[2]) if angle_reached else wrap_angle(
            float(current[2]) + math.copysign(max_angular, turn)
        )
    else:
        rotvec = quat.to_rotvec(quat.multiply(target[3:], quat.conjugate(current[3:])))
        angle = float(np.linalg.norm(rotvec))
        angle_reached = angle <= max_angular
        new_q = target[3:] if angle_reached else quat.multiply(
            quat.from_rotvec(rotvec * (max_angular / angle)), current[3:]
        )
    if reached:
        out[:n_lin] = target[:n_lin]
    else:
        out[:n_lin] = current[:n_lin] + delta * (max_linear / distance)
    if space == "planar":
        out[2] = new_angle
    else:
        out[3:] = new_q
    return reached and angle_reached


def carry_pose(space: str, pose: np.ndarray, moved_from: np.ndarray, moved_to: np.ndarray, out: np.ndarray) -> None:
    """Apply to ``pose`` the motion of a reference from ``moved_from`` to ``moved_to``; write ``out``.

    The translation is added; the rotation (planar: the angle the short way round; pose: the world-frame rotation
    ``moved_to * conj(moved_from)``) is applied on the left. A ramp that carries its pose with the reference and
    then :func:`approach_pose` s it closes its offset from a moving reference at a bounded speed, while the
    reference's own motion passes through.

    Parameters
    ----------
    space : {"planar", "pose"}
    pose, moved_from, moved_to : ndarray of shape (n_amb,)
    out : ndarray of shape (n_amb,)
        Written in place; may alias ``pose``.
    """
    n_lin = n_linear(space)
    out[:n_lin] = pose[:n_lin] + (moved_to[:n_lin] - moved_from[:n_lin])
    if space == "planar":
        out[2] = wrap_angle(float(pose[2]) + wrap_angle(float(moved_to[2] - moved_from[2])))
    else:
        out[3:] = quat.multiply(quat.multiply(moved_to[3:], quat.conjugate(moved_from[3:])), pose[3:])
