"""Task-frame products and Gaussian mixture regression (GMR), the paper's eqs. (2)-(7), on manifolds.

:func:`global_mixture` maps every component into the world by the current frames and multiplies across frames;
:func:`regression` and :func:`condition` condition the mixture on the input parts and collapse it (eq. 7, with the
spread of the means). The NumPy reference of the compiled tick; notes in ``docs/design/tick.md``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.special import logsumexp

from teleassist.gaussian import log_density_from_residuals, precision_cholesky, product
from teleassist.spaces import StateSpace

Array = NDArray[np.float64]
MEAN_TOL = 1e-24  # squared norm of a Karcher-mean step (rad^2) at which eq. (7)'s mean has converged
#: Most Gauss-Newton steps of the frames' product on S^3: the iteration converges linearly when the frames disagree
#: (20 steps left 1e-4 rad on random, disagreeing frames; 100 converge), and stops as soon as a step is below tol.
FRAMES_PRODUCT_ITER = 100


def global_mixture(
    space: StateSpace,
    means: ArrayLike,
    covariances: ArrayLike,
    frame_poses: ArrayLike,
) -> tuple[Array, Array]:
    """Map local components into the world and multiply them across frames.

    .. math::
        \\mu_i^{(j)\\prime} = A_j \\mu_i^{(j)} + b_j, \\quad
        \\Sigma_i^{(j)\\prime} = T_j \\Sigma_i^{(j)} T_j^T, \\quad
        \\mathcal N(\\mu_i, \\Sigma_i) \\propto \\prod_j \\mathcal N(\\mu_i^{(j)\\prime}, \\Sigma_i^{(j)\\prime})

    with ``T_j`` the frame's action on tangent vectors (:meth:`StateSpace.tangent_frame_matrix`).

    Parameters
    ----------
    means : array-like of shape (n_frames, n_components, n_ambient)
    covariances : array-like of shape (n_frames, n_components, n_tangent, n_tangent)
    frame_poses : array-like of shape (n_frames, n_ambient)

    Returns
    -------
    means : array of shape (n_components, n_ambient)
    covariances : array of shape (n_components, n_tangent, n_tangent)
    """
    means = np.asarray(means, dtype=float)
    covariances = np.asarray(covariances, dtype=float)
    A, b = space.frame_from_pose(np.asarray(frame_poses, dtype=float))  # (P, n, n), (P, n)
    T = space.tangent_frame_matrix(A)  # (P, d, d)
    mu = space.from_local(means, A[:, None], b[:, None])  # (P, K, n)
    cov = T[:, None] @ covariances @ np.swapaxes(T, -1, -2)[:, None]  # (P, K, d, d)
    if means.shape[0] == 1:
        return mu[0], cov[0]
    return product(space, mu, cov, n_iter=FRAMES_PRODUCT_ITER)


@dataclass(frozen=True)
class Regression:
    """The parts of a mixture's components that GMR needs for one input/output split (precomputed once).

    Attributes
    ----------
    in_space, out_space : StateSpace
    log_weights : array of shape (n_components,)
    mean_in : array of shape (n_components, n_ambient_in)
    mean_out : array of shape (n_components, n_ambient_out)
    prec_chol_in : array of shape (n_components, n_tangent_in, n_tangent_in)
        Factors of the input precisions, for the responsibilities (6).
    coef : array of shape (n_components, n_tangent_out, n_tangent_in)
        ``Sigma^OI Sigma^I^-1`` (4).
    cov_out : array of shape (n_components, n_tangent_out, n_tangent_out)
        ``Sigma^O - Sigma^OI Sigma^I^-1 Sigma^IO`` (5), at ``mean_out``.
    """

    in_space: StateSpace
    out_space: StateSpace
    log_weights: Array
    mean_in: Array
    mean_out: Array
    prec_chol_in: Array
    coef: Array
    cov_out: Array


def regression(
    space: StateSpace,
    weights: ArrayLike,
    means: ArrayLike,
    covariances: ArrayLike,
    in_parts: tuple[str, ...] | list[str],
    out_parts: tuple[str, ...] | list[str],
) -> Regression:
    """Split a mixture into input and output blocks (2) and precompute eqs. (4)-(6)'s fixed factors.

    Parameters
    ----------
    weights : array-like of shape (n_components,)
    means : array-like of shape (n_components, n_ambient)
    covariances : array-like of shape (n_components, n_tangent, n_tangent)
    in_parts, out_parts : sequences of part names of ``space``, disjoint
    """
    if set(in_parts) & set(out_parts):
        raise ValueError(f"input and output parts overlap: {sorted(set(in_parts) & set(out_parts))}")
    means = np.asarray(means, dtype=float)
    cov = np.asarray(covariances, dtype=float)
    ai, ao = space.ambient_indices(in_parts), space.ambient_indices(out_parts)
    ti, to = space.tangent_indices(in_parts), space.tangent_indices(out_parts)
    s_ii = cov[:, ti[:, None], ti]
    s_oi = cov[:, to[:, None], ti]
    s_oo = cov[:, to[:, None], to]
    prec_chol_in = precision_cholesky(s_ii, "input block of a component covariance")
    coef = np.swapaxes(np.linalg.solve(s_ii, np.swapaxes(s_oi, -1, -2)), -1, -2)  # S_OI S_II^-1, S_II symmetric
    cov_out = s_oo - coef @ np.swapaxes(s_oi, -1, -2)
    return Regression(
        in_space=space.subspace(in_parts),
        out_space=space.subspace(out_parts),
        log_weights=np.log(np.asarray(weights, dtype=float)),
        mean_in=means[:, ai],
        mean_out=means[:, ao],
        prec_chol_in=prec_chol_in,
        coef=coef,
        cov_out=0.5 * (cov_out + np.swapaxes(cov_out, -1, -2)),
    )


@dataclass(frozen=True)
class GMRResult:
    """Eq. (3): the conditional mixture; and eq. (7): its single-Gaussian approximation.

    Attributes
    ----------
    resp : array of shape (n_queries, n_components)
        ``h_i(x)``, eq. (6).
    means : array of shape (n_queries, n_components, n_ambient_out)
        Conditional component means, eq. (4).
    covariances : array of shape (n_queries, n_components, n_tangent_out, n_tangent_out)
        Conditional component covariances, eq. (5), each in the tangent space at its own mean.
    mean : array of shape (n_queries, n_ambient_out)
    covariance : array of shape (n_queries, n_tangent_out, n_tangent_out)
        In the tangent space at ``mean``; includes the spread-of-means term.
    """

    resp: Array
    means: Array
    covariances: Array
    mean: Array
    covariance: Array


def condition(reg: Regression, x_in: ArrayLike, *, n_mean_iter: int = 20) -> GMRResult:
    """GMR for a batch of inputs, eqs. (3)-(7).

    Parameters
    ----------
    reg : Regression
        From :func:`regression`.
    x_in : array-like of shape (n_queries, n_ambient_in)
    n_mean_iter : int
        Most Gauss-Newton iterations of the Karcher mean in (7); they stop once every step's squared norm is
        below ``MEAN_TOL`` (one is exact on Euclidean outputs).
    """
    x_in = np.asarray(x_in, dtype=float)
    r = reg.in_space.log(reg.mean_in[None, :, :], x_in[:, None, :])  # (n, K, d_in)
    log_prob = log_density_from_residuals(np.swapaxes(r, 0, 1), reg.prec_chol_in).T  # (n, K)
    weighted = log_prob + reg.log_weights
    resp = np.exp(weighted - logsumexp(weighted, axis=1, keepdims=True))
    v = np.einsum("koi,nki->nko", reg.coef, r)  # (n, K, d_out), eq. (4) in the tangent space at mean_out
    means = reg.out_space.exp(reg.mean_out[None], v)
    J = reg.out_space.transport_out(v)
    covs = J @ reg.cov_out[None] @ np.swapaxes(J, -1, -2)
    mean, covariance = collapse(reg.out_space, resp, means, covs, n_mean_iter=n_mean_iter)
    return GMRResult(resp, means, covs, mean, covariance)


def collapse(
    space: StateSpace, resp: Array, means: Array, covariances: Array, *, n_mean_iter: int = 20
) -> tuple[Array, Array]:
    """Moment-match a batch of mixtures by one Gaussian each, eq. (7), with the spread-of-means term.

    Parameters
    ----------
    resp : array of shape (n_queries, n_components)
    means : array of shape (n_queries, n_components, n_ambient)
    covariances : array of shape (n_queries, n_components, n_tangent, n_tangent)
    """
    n = resp.shape[0]
    mean = means[np.arange(n), np.argmax(resp, axis=1)]
    n_iter = 1 if space.is_euclidean else n_mean_iter
    for _ in range(n_iter):
        d = space.log(mean[:, None, :], means)  # (n, K, d)
        step = np.einsum("nk,nkd->nd", resp, d)
        mean = space.exp(mean, step)
        if np.max(np.sum(step * step, axis=-1)) < MEAN_TOL:
            break
    d = space.log(mean[:, None, :], means)
    dbar = np.einsum("nk,nkd->nd", resp, d)
    J = space.transport(d)
    moved = J @ covariances @ np.swapaxes(J, -1, -2)
    cov = np.einsum("nk,nkij->nij", resp, moved + d[..., :, None] * d[..., None, :])
    cov -= dbar[:, :, None] * dbar[:, None, :]
    return mean, 0.5 * (cov + np.swapaxes(cov, -1, -2))


def gmr(
    space: StateSpace,
    weights: ArrayLike,
    means: ArrayLike,
    covariances: ArrayLike,
    in_parts: tuple[str, ...] | list[str],
    out_parts: tuple[str, ...] | list[str],
    x_in: ArrayLike,
) -> GMRResult:
    """One-call GMR (eqs. (2)-(7)) on a mixture; see :func:`regression` and :func:`condition`.

    ``x_in`` may be a single input of shape ``(n_ambient_in,)``; the result then keeps a leading query axis of 1.
    """
    x_in = np.atleast_2d(np.asarray(x_in, dtype=float))
    return condition(regression(space, weights, means, covariances, in_parts, out_parts), x_in)


def predict_world(task: Any, frame_poses: ArrayLike, x: ArrayLike) -> tuple[Array, Array]:
    """A task model's prediction at input ``x`` with its frames at ``frame_poses`` (:meth:`TaskModel.predict`).

    Disjoint parts: GMR on the frames' product. Overlapping parts (a virtual fixture): the components are weighed by
    their input marginal at ``x`` (eq. 6) and keep their output marginals, collapsed by eq. (7).
    """
    space = task.space
    frame_poses = np.asarray(frame_poses, dtype=float)
    if frame_poses.shape != (task.n_frames, space.n_ambient):
        raise ValueError(
            f"frame_poses: expected shape ({task.n_frames}, {space.n_ambient}) (frames {list(task.frame_names)}), "
            f"got {frame_poses.shape}"
        )
    in_space = space.subspace(task.input_parts)
    x = np.asarray(x, dtype=float)
    if x.ndim not in (1, 2) or x.shape[-1] != in_space.n_ambient:
        raise ValueError(
            f"x: expected shape ({in_space.n_ambient},) or (n_queries, {in_space.n_ambient}) for the input parts "
            f"{list(task.input_parts)}, got {x.shape}"
        )
    x = in_space.check_states(np.atleast_2d(x), what="x")
    mu, cov = global_mixture(space, task.means, task.covariances, frame_poses)
    if not set(task.input_parts) & set(task.output_parts):
        result = gmr(space, task.weights, mu, cov, task.input_parts, task.output_parts, x)
        return result.mean, result.covariance
    ai, ao = space.ambient_indices(task.input_parts), space.ambient_indices(task.output_parts)
    ti, to = space.tangent_indices(task.input_parts), space.tangent_indices(task.output_parts)
    r = in_space.log(mu[None, :, ai], x[:, None, :])  # (n, K, d_in)
    log_prob = log_density_from_residuals(np.swapaxes(r, 0, 1), precision_cholesky(cov[:, ti[:, None], ti])).T
    weighted = log_prob + np.log(task.weights)
    resp = np.exp(weighted - logsumexp(weighted, axis=1, keepdims=True))
    n = x.shape[0]
    means = np.broadcast_to(mu[None, :, ao], (n, *mu[:, ao].shape))
    covs = np.broadcast_to(cov[None][:, :, to[:, None], to], (n, cov.shape[0], len(to), len(to)))
    return collapse(space.subspace(task.output_parts), resp, means, covs)
