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

import numpy as np
from scipy.linalg.lapack import dposv

__all__ = [
    "clip_norm",
    "critically_damped_gains",
    "damped_task_inertia",
    "impedance_acceleration",
    "wrap_angle",
]


def wrap_angle(angle: float) -> float:
    """Wrap an angle to ``[-pi, pi)``.

    Parameters
    ----------
    angle : float
        Angle in rad.

    Returns
    -------
    wrapped : float
        ``angle + 2 pi k`` in ``[-pi, pi)``, the S^1 tangent convention of ``docs/conventions.md``.
    """
    wrapped = (angle + math.pi) % (2.0 * math.pi) - math.pi
    # The modulo of a tiny negative number rounds up to 2 pi: keep the interval half-open.
    return wrapped - 2.0 * math.pi if wrapped >= math.pi else wrapped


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
    norm = math.sqrt(float(vector @ vector))
    if norm > max_norm:
        vector *= max_norm / norm
        return True
    return False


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
