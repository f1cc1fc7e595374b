"""Infinite-horizon discrete LQR tracking gains for unit-mass double integrators.

Every tangent degree of freedom is a unit-mass double integrator, state ``x = [position; velocity]``, input
``u = acceleration``, sampled with a zero-order hold at the controller period ``dt`` (in s):

.. math::

    A = \\begin{bmatrix} I & \\Delta t\\, I \\\\ 0 & I \\end{bmatrix}, \\quad
    B = \\begin{bmatrix} \\tfrac{\\Delta t^2}{2} I \\\\ \\Delta t\\, I \\end{bmatrix}, \\quad
    Q = \\begin{bmatrix} \\Lambda & 0 \\\\ 0 & 0 \\end{bmatrix}, \\quad R = r I,

with ``Lambda`` (``precision``) the inverse of the fused covariance of the paper's eq. (8). The infinite-horizon
controller tracks the fused mean of eq. (9), ``u = Kp (mu - x) - Kd xdot`` (AURO 2019, eqs. (6)-(7) and
Appendix III), with ``[Kp, Kd] = (R + B^T X B)^{-1} B^T X A`` and ``X`` the stabilising solution of the discrete
algebraic Riccati equation (DARE).

The discrete equation matters: continuous-time gains (:func:`continuous_gains`) applied at ``dt`` destabilise the
sampled loop once a variance drops below ``dt^4 / (4 r)`` (2.5e-7 at ``dt = 1e-2``, 2.5e-11 at ``dt = 1e-3``, with
``r = 1e-2``; spectral radius 7.26 at a variance of 1e-8 and ``dt = 1e-2``), while the discrete gains are
stabilising for every precision (0.38 there).

Decoupling. ``A`` and ``B`` act identically on every degree of freedom and ``R = r I``, so in the eigenbasis of the
precision, ``Lambda = V diag(lam) V^T``, the problem splits into scalar problems with
``A2 = [[1, dt], [0, 1]]``, ``B2 = [[dt^2/2], [dt]]``, ``Q2 = diag(s, 0)``, ``R2 = 1`` and ``s = lam / r``:

.. math::

    K_p = V \\operatorname{diag}(k_p(\\lambda / r)) V^T, \\qquad K_d = V \\operatorname{diag}(k_d(\\lambda / r)) V^T.

Scalar closed form (derived here, checked against scipy and a 50-digit Riccati solver in the tests). The LQ
closed-loop poles are the stable roots of the return-difference equation ``a(z) a(1/z) + s b(z) b(1/z) = 0``
with ``b(z) / a(z) = dt^2/2 (z + 1) / (z - 1)^2`` the position transfer function. Writing the closed-loop
characteristic polynomial ``z^2 + a1 z + a0`` and ``g = sqrt(a0)``, evaluating the spectral factorisation at
``z = 1, -1, i`` gives ``g + 1/g = 2 + t`` with the single dimensionless variable

.. math::

    t = \\sqrt{s}\\, \\Delta t^2 / 2, \\qquad g = \\frac{2}{2 + t + \\sqrt{t (t + 4)}}, \\qquad
    k_p = \\sqrt{s}\\, g, \\qquad k_d = \\frac{2 (1 - g)}{\\Delta t}
        = \\frac{2}{\\Delta t} \\frac{t + \\sqrt{t (t + 4)}}{2 + t + \\sqrt{t (t + 4)}},

and the closed-loop poles are the roots of ``z^2 - (4 g - 1 - g^2) z + g^2``. Every operation adds positive
numbers, so the formula is accurate to a few ulps for all ``s >= 0`` (no cancellation). Limits:

- ``s -> 0`` (``t -> 0``): ``g = 1 - sqrt(t) + t/2 - O(t^{3/2})``, so ``kp -> sqrt(s)`` and
  ``kd -> sqrt(2 sqrt(s))``: the continuous-time gains, with relative corrections ``-s^{1/4} dt / sqrt(2)``
  (``kp``) and half of it (``kd``).
- ``s -> inf`` (``t -> inf``): ``g ~ 1 / (t + 2)``, so ``kp -> 2 / dt^2`` and ``kd -> 2 / dt``: the discrete
  deadbeat limit for the position (the next position is the target), with closed-loop poles ``{0, -1}``: the velocity
  then rings at the Nyquist frequency. The spectral radius is smallest, ``3 - 2 sqrt(2) = 0.172`` (critical
  damping), at ``t = 4`` (a variance of ``dt^4 / (64 r)``, 1.6e-8 at ``dt = 1e-2``, ``r = 1e-2``) and tends to 1
  from below as ``t`` grows (0.92 at a variance of 1e-10 there): very small variances make a ringing loop.

Notation: ``n_dofs`` is the number of tangent degrees of freedom. Gains are in 1/s^2 (``Kp``) and 1/s (``Kd``), an
acceleration per unit of error (``docs/conventions.md``), expressed in the frame of ``precision``.

References
----------
Havoutis, I. and Calinon, S. "Learning assistive teleoperation behaviors from demonstration", SSRR 2016, Sec. IV.
Havoutis, I. and Calinon, S. "Learning from demonstration for semi-autonomous teleoperation", Autonomous Robots
43(3), 2019, doi:10.1007/s10514-018-9745-2, eqs. (6)-(7) and Appendix III.
Åström, K. J. and Wittenmark, B. "Computer-Controlled Systems", 3rd ed., Prentice Hall, 1997 (sampled double
integrator, LQ control and spectral factorisation).
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray

Array = NDArray[np.float64]

SYMMETRY_RTOL = 1e-6  # largest accepted max|P - P^T| / max|P| for a precision
NEGATIVE_EIGENVALUE_RTOL = 1e-8  # largest accepted -min(eig) / max|eig| (round-off), clipped to 0 afterwards
SMALL_S_MAX_T = 1e-4  # largest t = sqrt(s_min) dt^2 / 2 at which the table's small-s series is used
SATURATION_T = 1e8  # default top of the table: t at which kp, kd are within 2 / t of their limits
_POWERS = np.arange(4.0)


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

    The derivation (spectral factorisation of the return-difference equation) is in the module docstring.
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


# ---- the gain table ------------------------------------------------------------------------------------------
class GainTable:
    """Scalar gains ``kp(s), kd(s)`` at one ``dt``, interpolated in ``log s`` for the per-tick path.

    Built once (the model part of the Model/Data split) and never modified; its arrays are read-only and the
    table can be shared by every consumer. Between ``s_min`` and ``s_max`` the log-gains are interpolated by a
    cubic Hermite polynomial on uniform knots in ``x = ln s``, with the exact values and the exact slopes

    .. math::

        \\frac{d \\ln k_p}{d \\ln s} = \\frac{1}{2}\\left(1 - \\sqrt{\\frac{t}{t + 4}}\\right), \\qquad
        \\frac{d \\ln k_d}{d \\ln s} = \\frac{1}{4 + t + \\sqrt{t (t + 4)}},

    so the relative error is about 5e-9 with the default 16 knots per decade (7e-8 with 8; the tests check 1e-6).

    - Below ``s_min`` the small-``s`` series of the closed form is used (``r = sqrt(t)``):
      ``kp = sqrt(s) (1 - r + r^2 / 2)``, ``kd = (2 / dt) r (1 - r / 2 + r^2 / 8)``, i.e. ``kp ~ sqrt(s)`` and
      ``kd ~ sqrt(2 sqrt(s))`` (the continuous-time gains) with relative errors ``r^3 / 8`` and ``O(r^4)``. It is
      exact at ``s = 0`` (zero gains). The table requires ``t(s_min) <= SMALL_S_MAX_T`` (1e-4).
    - Above ``s_max`` the gains are clamped to their values at ``s_max``: they saturate towards the discrete deadbeat
      limit ``kp -> 2 / dt^2``, ``kd -> 2 / dt`` (relative distance about ``2 / t`` and ``1 / t``). With the
      default ``s_max`` (``t = SATURATION_T = 1e8``) the clamp is within 2e-8 of the exact gains for every larger
      ``s``; with a smaller ``s_max`` the clamped gains are those of ``s_max``: stabilising, but below the exact ones.

    Parameters
    ----------
    dt : float
        Controller period, in s.
    s_min : float, default=1e-12
        Bottom of the interpolated range (``s = lam / r`` in 1/s^4).
    s_max : float or None, default=None
        Top of the interpolated range; ``None`` chooses ``s`` at ``t = 1e8``, i.e. ``(2e8 / dt^2)^2``.
    knots_per_decade : int, default=16
        Density of the interpolation knots.

    Attributes
    ----------
    log_s_min_, log_s_max_ : float
        Ends of the interpolated range in ``ln s``.
    n_knots_ : int
        Number of knots.
    coef_ : ndarray of shape (n_knots_ - 1, 4, 2)
        Per-interval polynomial coefficients (constant to cubic, middle index) in the local coordinate
        ``u = z - floor(z) in [0, 1]``, ``z = (ln s - log_s_min_) / step``, for ``ln kp`` (last index 0) and
        ``ln kd`` (last index 1); read-only.
    kp_max_, kd_max_ : float
        The interpolated gains at ``s_max``, returned for every larger ``s`` (in 1/s^2 and 1/s).
    """

    def __init__(
        self,
        dt: float,
        s_min: float = 1e-12,
        s_max: float | None = None,
        knots_per_decade: int = 16,
    ) -> None:
        self.dt = dt
        self.s_min = s_min
        self.s_max = s_max
        self.knots_per_decade = knots_per_decade

        dt = _check_dt(dt)
        if not (isinstance(s_min, int | float | np.floating) and math.isfinite(s_min) and s_min > 0):
            raise ValueError(f"s_min must be positive and finite, got {s_min!r}.")
        t_min = math.sqrt(s_min) * 0.5 * dt * dt
        if t_min > SMALL_S_MAX_T:
            raise ValueError(
                f"s_min={s_min:g} is too large for dt={dt:g}: the small-s series below the table needs "
                f"sqrt(s_min) dt^2 / 2 <= {SMALL_S_MAX_T:g}, got {t_min:.3g}. Decrease s_min."
            )
        top = (2.0 * SATURATION_T / (dt * dt)) ** 2 if s_max is None else s_max
        if not (isinstance(top, int | float | np.floating) and math.isfinite(top) and top > s_min):
            raise ValueError(f"s_max must be finite and larger than s_min={s_min:g}, got {s_max!r}.")
        if not (isinstance(knots_per_decade, int | np.integer) and knots_per_decade >= 1):
            raise ValueError(f"knots_per_decade must be a positive integer, got {knots_per_decade!r}.")

        self._dt = dt
        self._s_min = float(s_min)
        self._s_max = float(top)
        self.log_s_min_ = math.log(self._s_min)
        self.log_s_max_ = math.log(self._s_max)
        decades = (self.log_s_max_ - self.log_s_min_) / math.log(10.0)
        self.n_knots_ = max(2, math.ceil(decades * knots_per_decade) + 1)
        step = (self.log_s_max_ - self.log_s_min_) / (self.n_knots_ - 1)
        self._inv_step = 1.0 / step
        self._offset = self.log_s_min_ * self._inv_step

        x = np.linspace(self.log_s_min_, self.log_s_max_, self.n_knots_)
        x[-1] = self.log_s_max_
        s = np.exp(x)
        s[0], s[-1] = self._s_min, self._s_max
        kp, kd = _scalar_gains(s, dt)
        t = np.sqrt(s) * (0.5 * dt * dt)
        root = np.sqrt(t) * np.sqrt(t + 4.0)
        y = np.stack([np.log(kp), np.log(kd)], axis=-1)  # (n_knots, 2)
        m = np.stack([0.5 * (1.0 - np.sqrt(t / (t + 4.0))), 1.0 / (4.0 + t + root)], axis=-1) * step
        y0, y1, m0, m1 = y[:-1], y[1:], m[:-1], m[1:]
        coef = np.stack([y0, m0, 3.0 * (y1 - y0) - 2.0 * m0 - m1, 2.0 * (y0 - y1) + m0 + m1], axis=1)
        coef.setflags(write=False)
        self.coef_ = coef  # (n_knots - 1, 4, 2)
        self._coef_by_gain = np.ascontiguousarray(coef.transpose(0, 2, 1))  # (n_knots - 1, 2, 4), for matmul
        self._coef_by_gain.setflags(write=False)
        self._half_dt2 = 0.5 * dt * dt
        kp_max, kd_max = self._lookup(np.array([self._s_max]))  # what every s >= s_max returns
        self.kp_max_ = float(kp_max[0])
        self.kd_max_ = float(kd_max[0])

    def __repr__(self) -> str:
        return (
            f"GainTable(dt={self.dt!r}, s_min={self.s_min!r}, s_max={self.s_max!r}, "
            f"knots_per_decade={self.knots_per_decade!r})"
        )

    def lookup(self, s: ArrayLike) -> tuple[Array, Array]:
        """Interpolated ``kp(s), kd(s)``.

        Parameters
        ----------
        s : array-like of shape (n_dofs,)
            ``lam / r`` (in 1/s^4), ``>= 0``.

        Returns
        -------
        kp, kd : ndarray of shape (n_dofs,)
            In 1/s^2 and 1/s; relative error vs :func:`scalar_gains` below 1e-6 up to ``s_max``.
        """
        s = _check_s(s)
        if s.size == 0:
            return np.empty(s.shape), np.empty(s.shape)
        kp, kd = self._lookup(np.atleast_1d(s).ravel())
        return kp.reshape(s.shape), kd.reshape(s.shape)

    def _lookup(self, s: Array) -> tuple[Array, Array]:
        """Unchecked :meth:`lookup` of a 1-D ``s`` (finite, ``>= 0``)."""
        # few, in-place ufunc calls: on arrays of n_dofs elements the call overhead (~1 us each) dominates
        z = np.maximum(s, self._s_min)
        np.minimum(z, self._s_max, out=z)
        np.log(z, out=z)
        z *= self._inv_step
        z -= self._offset  # z = (ln s - ln s_min) / step, the knot coordinate
        i = z.astype(np.intp)
        np.minimum(i, self.n_knots_ - 2, out=i)
        z -= i  # local coordinate u in [0, 1]
        powers = z[:, None] ** _POWERS  # (n, 4): 1, u, u^2, u^3
        y = np.matmul(self._coef_by_gain.take(i, axis=0), powers[:, :, None])  # (n, 2, 1)
        np.exp(y, out=y)
        kp, kd = y[:, 0, 0], y[:, 1, 0]
        if s.min() < self._s_min:
            low = s < self._s_min
            sl = s[low]
            sqrt_s = np.sqrt(sl)
            rt = np.sqrt(sqrt_s * self._half_dt2)
            kp[low] = sqrt_s * (1.0 - rt + 0.5 * rt * rt)
            kd[low] = (2.0 / self._dt) * rt * (1.0 - 0.5 * rt + 0.125 * rt * rt)
        return kp, kd


# ---- full tracking gains -------------------------------------------------------------------------------------
def _tracking_gains(
    precision: Array, r: float, table: GainTable, out_kp: Array, out_kd: Array
) -> tuple[Array, Array]:
    """Unchecked :func:`tracking_gains` for the per-tick path.

    ``precision`` finite and symmetric (only its lower triangle is read), ``r > 0``, ``out_kp`` and ``out_kd``
    distinct float64 ``(n_dofs, n_dofs)`` arrays. Negative eigenvalues are clipped to 0 without a check.
    """
    lam, V = np.linalg.eigh(precision)
    return _gains_from_eigh(lam, V, r, table, out_kp, out_kd)


def _gains_from_eigh(
    lam: Array, V: Array, r: float, table: GainTable, out_kp: Array, out_kd: Array
) -> tuple[Array, Array]:
    """Gains from ``precision = V diag(lam) V^T``; ``lam`` and ``V`` are overwritten."""
    np.maximum(lam, 0.0, out=lam)
    lam *= 1.0 / r
    kp, kd = table._lookup(lam)
    # V diag(k) V^T = W W^T with W = V diag(sqrt(k)): a W @ W.T product is exactly symmetric.
    np.sqrt(kp, out=kp)
    np.sqrt(kd, out=kd)
    W = V * kp
    np.matmul(W, W.T, out=out_kp)
    np.multiply(V, kd, out=V)
    np.matmul(V, V.T, out=out_kd)
    return out_kp, out_kd


def tracking_gains(
    precision: ArrayLike,
    r: float,
    table: GainTable,
    out_kp: Array | None = None,
    out_kd: Array | None = None,
) -> tuple[Array, Array]:
    """Discrete infinite-horizon LQR stiffness and damping for tracking a Gaussian (AURO eqs. (6)-(7)).

    One symmetric eigendecomposition of the precision, a table lookup of the scalar gains and a reassembly:

    .. math::

        \\Lambda = V \\operatorname{diag}(\\lambda) V^T, \\quad
        K_p = V \\operatorname{diag}(k_p(\\lambda / r)) V^T, \\quad K_d = V \\operatorname{diag}(k_d(\\lambda / r)) V^T,

    equal to the gains of the DARE of the full ``2 n_dofs``-state system (:func:`tracking_gains_exact`). The
    control is ``u = Kp (mu - x) - Kd xdot``, an acceleration.

    Accuracy: the table adds a relative error of about 5e-9. A backward-stable ``eigh`` perturbs every eigenvalue
    by up to ``eps ||P||``; as ``kd ~ lam^{1/4}`` for small ``lam``, the norm-wise error of ``Kd`` grows like
    ``eps cond(P)^{3/4}``: about 1e-7 at ``cond(P) = 1e12`` (variances 1e-10 to 1e2), 4e-6 at 1e14.

    Parameters
    ----------
    precision : array-like of shape (n_dofs, n_dofs)
        Symmetric positive semidefinite precision (inverse fused covariance, paper eq. (8)), in the units of the
        tangent coordinates to the power -2. An asymmetry within ``SYMMETRY_RTOL`` is accepted and the lower
        triangle is used. Eigenvalues that are negative by round-off (down to ``-NEGATIVE_EIGENVALUE_RTOL``
        times the largest) are clipped to 0.
    r : float
        Control cost weight, ``R = r I`` (the reference demonstration uses 1e-2).
    table : GainTable
        Built for the controller period.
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
        semidefinite; if ``r`` is not positive and finite; if ``table`` is not a :class:`GainTable`; or if an
        output array has the wrong shape, dtype or aliases the other.

    See Also
    --------
    _tracking_gains : the unchecked version for the per-tick path, once inputs are validated.
    """
    P = _check_precision(precision)
    r = _check_r(r)
    if not isinstance(table, GainTable):
        raise ValueError(f"table must be a GainTable built for the controller period, got {type(table).__name__}.")
    n = P.shape[0]
    out_kp = _check_out(out_kp, n, "out_kp")
    out_kd = _check_out(out_kd, n, "out_kd")
    if np.shares_memory(out_kp, out_kd):
        raise ValueError("out_kp and out_kd must not share memory.")
    lam, V = np.linalg.eigh(P)
    _check_psd(lam)
    return _gains_from_eigh(lam, V, r, table, out_kp, out_kd)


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
