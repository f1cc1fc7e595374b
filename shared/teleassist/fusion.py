"""Fusing the operator's command with the learned behaviour: the paper's eqs. (8)-(11).

:func:`fuse` is the product of the learned and the operator's Gaussians; :func:`fuse_mixture` the posterior of the
operator's Gaussian and a learned mixture (virtual fixtures), collapsed by eq. (7). The NumPy reference of the
compiled tick; the derivation is in ``docs/design/tick.md``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist.gaussian import log_density_from_residuals, precision_cholesky, product
from teleassist.gmr import collapse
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


@dataclass(frozen=True)
class FusedMixture(Fused):
    """:func:`fuse_mixture`'s result: the collapsed posterior (``mean``, ``covariance``, ``authority``), the
    components' posterior weights, and the learned mixture collapsed with those weights (the model's share).

    Attributes
    ----------
    weights : array of shape (n_components,)
        ``w_k``, summing to 1.
    model_mean : array of shape (n_ambient,)
    model_covariance : array of shape (n_tangent, n_tangent)
    """

    weights: Array
    model_mean: Array
    model_covariance: Array


def fuse_mixture(
    space: StateSpace,
    weights: ArrayLike,
    means: ArrayLike,
    covariances: ArrayLike,
    gate_parts: tuple[str, ...] | list[str],
    operator_mean: ArrayLike,
    operator_covariance: ArrayLike,
    *,
    n_mean_iter: int = 20,
) -> FusedMixture:
    """Posterior of the operator's Gaussian and a learned mixture (``docs/design/tick.md``), collapsed by eq. (7).

    Parameters
    ----------
    space : StateSpace
        The commanded parts' space (e.g. the whole pose).
    weights : array-like of shape (n_components,)
    means : array-like of shape (n_components, n_ambient)
    covariances : array-like of shape (n_components, n_tangent, n_tangent)
    gate_parts : sequence of str
        Parts of ``space`` on which the evidence ``w_k`` is evaluated.
    operator_mean : array-like of shape (n_ambient,)
    operator_covariance : array-like of shape (n_tangent, n_tangent)

    Returns
    -------
    FusedMixture
        ``authority`` is ``1 - diag(Sigma_hat Sigma_T^-1)`` (``Sigma_T^-1`` carried to the fused mean): the share
        of every degree of freedom that is not the operator's; with one component it is :func:`fuse`'s.
    """
    weights = np.asarray(weights, dtype=float)
    means = np.asarray(means, dtype=float)
    covs = np.asarray(covariances, dtype=float)
    op_mean = np.asarray(operator_mean, dtype=float)
    op_cov = np.asarray(operator_covariance, dtype=float)
    gi = space.tangent_indices(gate_parts)
    residuals = space.log(means, np.broadcast_to(op_mean, means.shape))[:, gi]  # (K, d_gate), at each mean
    gate_cov = covs[:, gi[:, None], gi] + op_cov[gi[:, None], gi]
    log_w = np.log(weights) + log_density_from_residuals(residuals[:, None, :],
                                                         precision_cholesky(gate_cov, "gate covariance"))[:, 0]
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    pair_means = np.stack([means, np.broadcast_to(op_mean, means.shape)])
    pair_covs = np.stack([covs, np.broadcast_to(op_cov, covs.shape)])
    fused_means, fused_covs = product(space, pair_means, pair_covs)  # (K, n_ambient), (K, d, d)
    mean, cov = collapse(space, w[None], fused_means[None], fused_covs[None], n_mean_iter=n_mean_iter)
    model_mean, model_cov = collapse(space, w[None], means[None], covs[None], n_mean_iter=n_mean_iter)
    T = space.transport(space.log(mean[0], op_mean))
    op_precision = T @ np.linalg.inv(op_cov) @ T.T  # the operator's precision at the fused mean
    authority = np.clip(1.0 - np.diag(cov[0] @ op_precision), 0.0, 1.0)
    return FusedMixture(mean[0], cov[0], authority, w, model_mean[0], model_cov[0])
