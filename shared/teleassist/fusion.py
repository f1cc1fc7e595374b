"""Fusing the operator's command with the learned behaviour: the paper's eqs. (8)-(11).

The operator's command is a Gaussian ``N(mu_T, Sigma_T)`` whose covariance is the (inverse) weight of the
operator's input; GMR gives the learned behaviour ``N(mu_O, Sigma_O)``. Their product

.. math::
    \\hat\\Sigma = \\big(\\Sigma_O^{-1} + \\Sigma_T^{-1}\\big)^{-1}, \\quad
    \\hat\\mu = \\hat\\Sigma \\big(\\Sigma_O^{-1} \\mu_O + \\Sigma_T^{-1} \\mu_T\\big)       \\qquad (8), (9)

is the minimiser of the sum of the two squared Mahalanobis distances (10)-(11). Far from the task the model's
covariance is large and the operator dominates; near it the model's covariance is small and the model dominates.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist.gaussian import product
from teleassist.spaces import StateSpace

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Fused:
    """The fused Gaussian and who commands each degree of freedom.

    Attributes
    ----------
    mean : array of shape (n_ambient,)
    covariance : array of shape (n_tangent, n_tangent)
        In the tangent space at ``mean``.
    authority : array of shape (n_tangent,)
        Share of the learned model per tangent degree of freedom, in ``[0, 1]``: the diagonal of
        ``Sigma_hat Sigma_O^{-1}`` (for scalar variances ``s_T / (s_O + s_T)``); the operator has the rest.
    """

    mean: Array
    covariance: Array
    authority: Array


def fuse(
    space: StateSpace,
    model_mean: ArrayLike,
    model_covariance: ArrayLike,
    operator_mean: ArrayLike,
    operator_covariance: ArrayLike,
) -> Fused:
    """Product of the learned Gaussian and the operator's Gaussian, eqs. (8)-(9), on ``space``.

    Parameters
    ----------
    model_mean, operator_mean : array-like of shape (n_ambient,)
    model_covariance, operator_covariance : array-like of shape (n_tangent, n_tangent)
        Symmetric positive definite, each in the tangent space at its own mean.
    """
    means = np.stack([np.asarray(model_mean, dtype=float), np.asarray(operator_mean, dtype=float)])
    covs = np.stack([np.asarray(model_covariance, dtype=float), np.asarray(operator_covariance, dtype=float)])
    mean, cov = product(space, means, covs)
    T = space.transport(space.log(mean, means[0]))
    model_precision = T @ np.linalg.inv(covs[0]) @ T.T  # the model's precision at the fused mean
    authority = np.clip(np.diag(cov @ model_precision), 0.0, 1.0)
    return Fused(mean, cov, authority)
