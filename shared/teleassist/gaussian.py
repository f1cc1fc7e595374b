"""Gaussians on state spaces: log-densities, conditioning and products in precision form.

A Gaussian on a :class:`~teleassist.spaces.StateSpace` has a mean on the manifold (``(n_ambient,)``) and a
covariance in the tangent space at the mean (``(n_tangent, n_tangent)``, docs/conventions.md); on Euclidean
spaces every function here reduces to the textbook formula.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist.spaces import StateSpace

Array = NDArray[np.float64]
LOG_2PI = float(np.log(2.0 * np.pi))


def precision_cholesky(covariances: ArrayLike, what: str = "covariance") -> Array:
    """Upper factors ``U`` with ``precision = U U^T`` of covariances ``(..., d, d)``.

    The log-density is then ``-0.5 (d log 2 pi + |r U|^2) + sum log diag U``, with no explicit inverse (the
    convention of scikit-learn's ``precisions_cholesky_``).
    """
    cov = np.asarray(covariances, dtype=float)
    try:
        L = np.linalg.cholesky(cov)
    except np.linalg.LinAlgError:
        raise ValueError(
            f"{what} is not positive definite; increase reg_covar or check the data for constant dimensions"
        ) from None
    # inv(L) is lower triangular and inv(L)^T inv(L) = cov^{-1}, so U = inv(L)^T.
    return np.swapaxes(np.linalg.inv(L), -1, -2)


def log_density_from_residuals(residuals: Array, prec_chol: Array) -> Array:
    """``log N(r | 0, S)`` for residuals ``(..., n, d)`` and factors ``(..., d, d)``; returns ``(..., n)``."""
    d = residuals.shape[-1]
    y = residuals @ prec_chol
    log_det = np.sum(np.log(np.diagonal(prec_chol, axis1=-2, axis2=-1)), axis=-1)
    return -0.5 * (d * LOG_2PI + np.sum(y * y, axis=-1)) + log_det[..., None]


def log_density(space: StateSpace, X: ArrayLike, mean: ArrayLike, covariance: ArrayLike) -> Array:
    """``log N(x | mean, covariance)`` on ``space`` for states ``X`` of shape ``(n_samples, n_ambient)``.

    The residual is ``log_mean(x)``, the tangent vector of ``x`` at the mean.
    """
    r = space.log(np.asarray(mean, dtype=float), np.asarray(X, dtype=float))
    return log_density_from_residuals(r, precision_cholesky(covariance))


def product(
    space: StateSpace,
    means: ArrayLike,
    covariances: ArrayLike,
    *,
    n_iter: int = 20,
    tol: float = 1e-24,
) -> tuple[Array, Array]:
    """Product of ``M`` Gaussians on ``space``, in precision form.

    .. math::
        \\hat\\Sigma = \\Big(\\sum_m \\Sigma_m^{-1}\\Big)^{-1}, \\quad
        \\hat\\mu = \\hat\\Sigma \\sum_m \\Sigma_m^{-1} \\mu_m

    (the paper's eqs. (8)-(9); ICRA 2017 eqs. (8)-(9) across frames). On a manifold each Gaussian's residual
    ``e_m(x) = log_{mu_m}(x)`` lives in the tangent space at its own mean, and the product is the maximiser of
    ``-sum_m e_m^T Sigma_m^{-1} e_m / 2``, found by Gauss-Newton at a base point ``b`` (first the first mean): with
    ``d_m = log_b(mu_m)`` and ``x = exp(b, delta)``, ``e_m ~ -d_m + G_m delta`` where ``G_m = T_m^T`` and
    ``T_m`` is :meth:`StateSpace.transport` of ``d_m`` (``J_r(d_m)^{-1}`` on S^3), so that

    .. math::
        H = \\sum_m T_m \\Sigma_m^{-1} T_m^T, \\quad \\delta = H^{-1} \\sum_m T_m \\Sigma_m^{-1} T_m^T d_m

    (``T_m^T d_m = d_m``). The step repeats until its squared norm is below ``tol``; ``H^{-1}`` at the optimum
    is the covariance (Laplace). Euclidean spaces converge in one step.

    Parameters
    ----------
    means : array of shape (n_gaussians, ..., n_ambient)
        Leading axis: the Gaussians to multiply; further axes: independent products computed together.
    covariances : array of shape (n_gaussians, ..., n_tangent, n_tangent)
        Symmetric positive definite; singular ones are not allowed (use a small variance instead of zero).

    Returns
    -------
    mean : array of shape (..., n_ambient)
    covariance : array of shape (..., n_tangent, n_tangent)
    """
    means = np.asarray(means, dtype=float)
    own_precisions = np.linalg.inv(np.asarray(covariances, dtype=float))
    base = means[0]
    n_rounds = 1 if space.is_euclidean else n_iter
    for _ in range(n_rounds):
        offsets = space.log(base[None], means)  # d_m, (M, ..., d)
        T = space.transport(offsets)  # (M, ..., d, d)
        precisions = T @ own_precisions @ np.swapaxes(T, -1, -2)  # G^T Lambda G with G = T^T
        lam = precisions.sum(axis=0)
        eta = np.einsum("m...ij,m...j->...i", precisions, offsets)
        cov = np.linalg.inv(lam)
        step = np.einsum("...ij,...j->...i", cov, eta)
        base = space.exp(base, step)
        if np.max(np.sum(step * step, axis=-1)) < tol:
            break
    return base, 0.5 * (cov + np.swapaxes(cov, -1, -2))
