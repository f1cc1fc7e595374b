"""Discrete infinite-horizon LQR tracking gains for unit-mass double integrators (AURO 2019, eqs. (6)-(7)).

In the precision's eigenbasis the DARE splits into scalar problems with a closed form (:func:`scalar_gains`);
the model, the derivation and the limits are in ``docs/design/lqr.md``. Gains are in 1/s^2 and 1/s, in the frame
of the precision. :func:`tracking_gains_exact` (scipy's DARE) is the reference for tests and benchmarks.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

SYMMETRY_RTOL = 1e-6  # largest accepted max|P - P^T| / max|P| for a precision
NEGATIVE_EIGENVALUE_RTOL = 1e-8  # largest accepted -min(eig) / max|eig| (round-off), clipped to 0 afterwards


# ---- validation (public entry points only) -------------------------------------------------------------------
def _check_dt(dt: float) -> float:
    if not (isinstance(dt, int | float | np.floating | np.integer) and math.isfinite(dt) and dt > 0):
        raise ValueError(f"dt must be a positive finite controller period in s, got {dt!r}.")
    return float(dt)


def _check_r(r: float) -> float:
    if not (isinstance(r, int | float | np.floating | np.integer) and math.isfinite(r) and r > 0):
        raise ValueError(
            f"r (the control cost weight, R = r I) must be positive and finite, got {r!r}. "
            "The reference demonstration uses r = 1e-2."
        )
    return float(r)


def _check_s(s: ArrayLike) -> Array:
    s = np.asarray(s, dtype=float)
    if not np.all(np.isfinite(s)):
        raise ValueError("s (precision / r) contains NaN or infinite values: check the precision and r.")
    if s.size and s.min() < 0:
        raise ValueError(f"s (precision / r) must be >= 0, got a minimum of {s.min():.6g}.")
    return s


def _check_precision(precision: ArrayLike, name: str = "precision") -> Array:
    P = np.asarray(precision, dtype=float)
    if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] == 0:
        raise ValueError(f"{name} must be a square 2-D array of shape (n_dofs, n_dofs), got shape {P.shape}.")
    if not np.all(np.isfinite(P)):
        raise ValueError(
            f"{name} contains NaN or infinite values: check the fused covariance it was computed from."
        )
    scale = np.abs(P).max()
    asym = np.abs(P - P.T).max()
    if asym > SYMMETRY_RTOL * scale:
        raise ValueError(
            f"{name} is not symmetric: max |P - P^T| = {asym:.3g} exceeds {SYMMETRY_RTOL:g} * max |P| = "
            f"{SYMMETRY_RTOL * scale:.3g}. Symmetrise it (0.5 * (P + P.T)) or check how it was computed."
        )
    return P


def _check_psd(lam: Array, name: str = "precision") -> None:
    top = np.abs(lam).max()
    if lam.min() < -NEGATIVE_EIGENVALUE_RTOL * top:
        raise ValueError(
            f"{name} is not positive semidefinite: smallest eigenvalue {lam.min():.6g} is below "
            f"-{NEGATIVE_EIGENVALUE_RTOL:g} * max |eigenvalue| = {-NEGATIVE_EIGENVALUE_RTOL * top:.3g}. "
            "Pass the inverse of a covariance."
        )


def _check_out(out: Array | None, n_dofs: int, name: str) -> Array:
    if out is None:
        return np.empty((n_dofs, n_dofs))
    if not isinstance(out, np.ndarray) or out.shape != (n_dofs, n_dofs) or out.dtype != np.float64:
        got = f"{out.dtype} array of shape {out.shape}" if isinstance(out, np.ndarray) else type(out).__name__
        raise ValueError(f"{name} must be a float64 array of shape ({n_dofs}, {n_dofs}), got {got}.")
    if not out.flags.writeable:
        raise ValueError(f"{name} must be writeable.")
    return out


# ---- scalar problem ------------------------------------------------------------------------------------------
def _scalar_gains(s: Array, dt: float) -> tuple[Array, Array]:
    """Unchecked :func:`scalar_gains`."""
    sqrt_s = np.sqrt(s)
    t = sqrt_s * (0.5 * dt * dt)
    root = np.sqrt(t) * np.sqrt(t + 4.0)  # sqrt(t (t + 4)) without overflow of t^2
    den = (t + 2.0) + root
    kp = 2.0 * sqrt_s / den
    kd = (2.0 / dt) * (t + root) / den
    return kp, kd


def scalar_gains(s: ArrayLike, dt: float) -> tuple[Array, Array]:
    """Exact discrete LQR gains of the scalar double-integrator problem (closed form, vectorised).

    The problem is ``A2 = [[1, dt], [0, 1]]``, ``B2 = [[dt^2/2], [dt]]``, ``Q2 = diag(s, 0)``, ``R2 = 1``;
    the gain ``[kp, kd]`` minimises ``sum_k s x_k^2 + u_k^2`` with ``u = -kp x - kd xdot``:

    .. math::

        t = \\sqrt{s}\\, \\Delta t^2 / 2, \\quad g = \\frac{2}{2 + t + \\sqrt{t (t + 4)}}, \\quad
        k_p = \\sqrt{s}\\, g, \\quad k_d = \\frac{2 (1 - g)}{\\Delta t}.

    The derivation (spectral factorisation of the return-difference equation) is in ``docs/design/lqr.md``.
    The closed-loop poles are the roots of ``z^2 - (4 g - 1 - g^2) z + g^2``.

    Parameters
    ----------
    s : array-like of shape (n_dofs,) or any shape
        State cost over control cost, ``lam / r`` (in 1/s^4), ``>= 0``. ``s = 0`` gives zero gains.
    dt : float
        Controller period, in s.

    Returns
    -------
    kp : ndarray of the shape of ``s``
        Stiffness, in 1/s^2. Increasing in ``s``, from ``sqrt(s)`` (small ``s``) to ``2 / dt^2``.
    kd : ndarray of the shape of ``s``
        Damping, in 1/s. Increasing in ``s``, from ``sqrt(2 sqrt(s))`` (small ``s``) to ``2 / dt``.

    Raises
    ------
    ValueError
        If ``dt`` is not positive and finite, or ``s`` is negative or not finite.
    """
    dt = _check_dt(dt)
    return _scalar_gains(_check_s(s), dt)


def continuous_gains(s: ArrayLike) -> tuple[Array, Array]:
    """Continuous-time LQR gains ``(sqrt(s), sqrt(2 sqrt(s)))`` of the double integrator: a known trap.

    These solve the continuous algebraic Riccati equation for ``A = [[0, 1], [0, 0]]``, ``B = [[0], [1]]``,
    ``Q = diag(s, 0)``, ``R = 1``. Applied at a controller period ``dt`` they destabilise the sampled loop once
    ``s >= 4 / dt^4`` (``kd dt >= 2``), e.g. a variance of 1e-8 with ``r = 1e-2`` at ``dt = 1e-2``. They are
    kept only as the reference that shows why :func:`scalar_gains` must be used; they are the ``dt -> 0`` limit of
    the discrete gains.

    Parameters
    ----------
    s : array-like of any shape
        State cost over control cost, ``>= 0``.

    Returns
    -------
    kp, kd : ndarray of the shape of ``s``
        In 1/s^2 and 1/s.
    """
    s = _check_s(s)
    kp = np.sqrt(s)
    return kp, np.sqrt(2.0 * kp)


# ---- full tracking gains -------------------------------------------------------------------------------------
def tracking_gains(
    precision: ArrayLike,
    r: float,
    dt: float,
    *,
    min_variance: float = 0.0,
    out_kp: Array | None = None,
    out_kd: Array | None = None,
) -> tuple[Array, Array]:
    """Discrete infinite-horizon LQR stiffness and damping for tracking a Gaussian (AURO eqs. (6)-(7)).

    One symmetric eigendecomposition of the precision, the closed-form scalar gains and a reassembly:

    .. math::

        \\Lambda = V \\operatorname{diag}(\\lambda) V^T, \\quad
        K_p = V \\operatorname{diag}(k_p(\\lambda / r)) V^T, \\quad K_d = V \\operatorname{diag}(k_d(\\lambda / r)) V^T,

    equal to the gains of the DARE of the full ``2 n_dofs``-state system (:func:`tracking_gains_exact`). The
    control is ``u = Kp (mu - x) - Kd xdot``, an acceleration. The compiled twin that runs every tick is
    ``teleassist._tick_kernels.gains_kernel``.

    Parameters
    ----------
    precision : array-like of shape (n_dofs, n_dofs)
        Symmetric positive semidefinite precision (inverse fused covariance, paper eq. (8)), in the units of the
        tangent coordinates to the power -2. An asymmetry within ``SYMMETRY_RTOL`` is accepted and the lower
        triangle is used. Eigenvalues that are negative by round-off (down to ``-NEGATIVE_EIGENVALUE_RTOL``
        times the largest) are clipped to 0.
    r : float
        Control cost weight, ``R = r I`` (the reference demonstration uses 1e-2).
    dt : float
        Controller period, in s.
    min_variance : float, default=0.0
        Floor of the covariance's eigenvalues, in squared tangent units: eigenvalues of ``precision`` above
        ``1 / min_variance`` are clipped to it, which bounds the stiffness by ``kp(1 / (min_variance r))``.
        0 clips nothing.
    out_kp, out_kd : ndarray of shape (n_dofs, n_dofs), optional
        Float64 output arrays, written in place and returned.

    Returns
    -------
    Kp : ndarray of shape (n_dofs, n_dofs)
        Symmetric stiffness, in 1/s^2, in the frame of ``precision``.
    Kd : ndarray of shape (n_dofs, n_dofs)
        Symmetric damping, in 1/s.

    Raises
    ------
    ValueError
        If ``precision`` is not square, not finite, not symmetric within ``SYMMETRY_RTOL`` or not positive
        semidefinite; if ``r`` or ``dt`` is not positive and finite; if ``min_variance`` is negative or not
        finite; or if an output array has the wrong shape, dtype or aliases the other.
    """
    P = _check_precision(precision)
    r = _check_r(r)
    dt = _check_dt(dt)
    if not (isinstance(min_variance, int | float | np.floating | np.integer) and math.isfinite(min_variance)
            and min_variance >= 0):
        raise ValueError(f"min_variance must be >= 0 and finite (in squared tangent units), got {min_variance!r}.")
    n = P.shape[0]
    out_kp = _check_out(out_kp, n, "out_kp")
    out_kd = _check_out(out_kd, n, "out_kd")
    if np.shares_memory(out_kp, out_kd):
        raise ValueError("out_kp and out_kd must not share memory.")
    lam, V = np.linalg.eigh(P)
    _check_psd(lam)
    np.clip(lam, 0.0, 1.0 / min_variance if min_variance > 0 else np.inf, out=lam)
    kp, kd = _scalar_gains(lam / r, dt)
    # V diag(k) V^T = W W^T with W = V diag(sqrt(k)): a W @ W.T product is exactly symmetric.
    W = V * np.sqrt(kp)
    np.matmul(W, W.T, out=out_kp)
    W = V * np.sqrt(kd)
    np.matmul(W, W.T, out=out_kd)
    return out_kp, out_kd


def double_integrator(n_dofs: int, dt: float) -> tuple[Array, Array]:
    """Zero-order-hold discretisation of ``n_dofs`` unit-mass double integrators, ``x = [position; velocity]``.

    Returns
    -------
    A : ndarray of shape (2 n_dofs, 2 n_dofs)
        ``[[I, dt I], [0, I]]``.
    B : ndarray of shape (2 n_dofs, n_dofs)
        ``[[dt^2 / 2 I], [dt I]]``.
    """
    dt = _check_dt(dt)
    eye = np.eye(n_dofs)
    A = np.block([[eye, dt * eye], [np.zeros((n_dofs, n_dofs)), eye]])
    B = np.vstack([0.5 * dt * dt * eye, dt * eye])
    return A, B


def tracking_gains_exact(precision: ArrayLike, r: float, dt: float) -> tuple[Array, Array]:
    """Reference gains from :func:`scipy.linalg.solve_discrete_are` on the full ``2 n_dofs``-state system.

    .. math::

        X = A^T X A - A^T X B (R + B^T X B)^{-1} B^T X A + Q, \\qquad
        [K_p, K_d] = (R + B^T X B)^{-1} B^T X A,

    with ``A, B`` from :func:`double_integrator`, ``Q = blkdiag(precision, 0)``, ``R = r I``. About 1-2 ms per
    call for ``n_dofs`` of 3 to 6 (``bench/bench_lqr.py``): a reference for tests and benchmarks, not for the
    control loop.

    Parameters
    ----------
    precision : array-like of shape (n_dofs, n_dofs)
        Symmetric (the lower triangle is used, as in :func:`tracking_gains`) and positive definite: with a zero
        eigenvalue the undamped double integrator along it is not detectable and the stabilising Riccati solution
        does not exist (use :func:`tracking_gains`).
    r : float
        Control cost weight, ``R = r I``.
    dt : float
        Controller period, in s.

    Returns
    -------
    Kp, Kd : ndarray of shape (n_dofs, n_dofs)
        In 1/s^2 and 1/s.

    Raises
    ------
    ValueError
        On the inputs :func:`tracking_gains` rejects, on a non-positive ``dt``, or if ``precision`` is not
        positive definite.
    """
    P = _check_precision(precision)
    r = _check_r(r)
    dt = _check_dt(dt)
    lam = np.linalg.eigvalsh(P)
    if lam.min() <= 0:
        raise ValueError(
            f"tracking_gains_exact needs a positive definite precision (smallest eigenvalue {lam.min():.6g}): "
            "without it the stabilising Riccati solution does not exist. Use tracking_gains."
        )
    n = P.shape[0]
    A, B = double_integrator(n, dt)
    P = np.tril(P) + np.tril(P, -1).T  # the lower triangle, as np.linalg.eigh reads it
    Q = scipy.linalg.block_diag(P, np.zeros((n, n)))
    R = r * np.eye(n)
    X = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    return K[:, :n], K[:, n:]


def closed_loop_spectral_radius(Kp: ArrayLike, Kd: ArrayLike, dt: float) -> float:
    """Spectral radius of the sampled closed loop ``A - B [Kp, Kd]`` (stable if below 1).

    Parameters
    ----------
    Kp, Kd : array-like of shape (n_dofs, n_dofs)
        Stiffness (1/s^2) and damping (1/s); need not be symmetric.
    dt : float
        Controller period, in s.

    Returns
    -------
    float
        ``max |eig(A - B [Kp, Kd])|`` with ``A, B`` from :func:`double_integrator`.
    """
    dt = _check_dt(dt)
    Kp = np.asarray(Kp, dtype=float)
    Kd = np.asarray(Kd, dtype=float)
    if Kp.ndim != 2 or Kp.shape[0] != Kp.shape[1] or Kp.shape != Kd.shape or Kp.shape[0] == 0:
        raise ValueError(
            f"Kp and Kd must be square arrays of the same shape (n_dofs, n_dofs), got {Kp.shape} and {Kd.shape}."
        )
    if not (np.all(np.isfinite(Kp)) and np.all(np.isfinite(Kd))):
        raise ValueError("Kp and Kd must be finite.")
    A, B = double_integrator(Kp.shape[0], dt)
    return float(np.abs(np.linalg.eigvals(A - B @ np.hstack([Kp, Kd]))).max())
