"""Task-parameterized Gaussian mixture model (TP-GMM) learned by expectation-maximisation: :class:`TPGMM`.

Responsibilities are shared across the frames (eq. 1), the E-step runs in the log domain and the means are Karcher
means; the EM equations, the two compiled passes and the references are in docs/design/tpgmm.md.
"""

from __future__ import annotations

import logging
import warnings
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.cluster.vq import kmeans2
from scipy.special import logsumexp

from teleassist import _em_kernels as _k
from teleassist.gaussian import LOG_2PI, precision_cholesky
from teleassist.spaces import StateSpace

Array = NDArray[np.float64]
logger = logging.getLogger(__name__)


class ConvergenceWarning(UserWarning):
    """EM stopped at ``max_iter`` before the log-likelihood gain fell below ``tol``."""


def _tangent_major(X: Array) -> Array:
    """The data as the EM kernels read it, (n_frames, n_ambient, n_samples): each coordinate contiguous."""
    return np.ascontiguousarray(np.swapaxes(X, 1, 2))


def n_parameters(n_components: int, n_frames: int, n_tangent: int) -> int:
    """Free parameters of a full-covariance TP-GMM: ``(K - 1) + K P (D + D (D + 1) / 2)``."""
    return (n_components - 1) + n_components * n_frames * (n_tangent + n_tangent * (n_tangent + 1) // 2)


@dataclass(frozen=True)
class FitReport:
    """What a fit did: iterations, the average log-likelihood per sample, and whether it converged."""

    n_iter: int
    log_likelihood: float
    converged: bool
    history: tuple[float, ...]


class TPGMM:
    """TP-GMM estimated by EM on a state space.

    Parameters
    ----------
    space : StateSpace
        The space of the samples (the same in every frame).
    n_components : int, default=2
        Number of Gaussian components K.
    reg_covar : float, default=1e-6
        Variance added to the diagonal of every covariance after each M-step, in squared tangent units (m^2, rad^2).
    min_eigenvalue : float, default=1e-9
        Floor of every covariance eigenvalue after regularisation (same units); guards against components that
        collapse onto fewer samples than dimensions.
    max_iter, min_iter : int, default=100, 5
        Bounds on EM iterations (``min_iter`` is capped at ``max_iter``).
    tol : float, default=1e-5
        Stop when the gain of the average log-likelihood per sample is below this.
    init_params : {"kmeans++", "time"}, default="kmeans++"
        k-means++ on the frame-stacked tangent data (one labelling shared by all frames, so components correspond
        across frames), or an equal split of each demonstration's phase.
    n_mean_iter : int, default=1
        Gauss-Newton iterations of the Karcher mean in each M-step. One is exact on Euclidean parts; on
        manifolds one step per M-step makes a generalised EM whose means keep converging across iterations.
    weights_init, means_init, covariances_init : arrays, optional
        Start from these parameters instead (shapes as the fitted attributes); used to compare with other EM codes.
    random_state : int or numpy.random.Generator, optional

    Attributes
    ----------
    weights_ : array of shape (n_components,)
    means_ : array of shape (n_frames, n_components, n_ambient)
        Component means in each frame, on the manifold.
    covariances_ : array of shape (n_frames, n_components, n_tangent, n_tangent)
        Covariances in the tangent space at each mean (in frame ``j``).
    precisions_cholesky_ : array like ``covariances_``
    converged_ : bool
    n_iter_ : int
    lower_bound_ : float
        Average log-likelihood per sample at the last E-step.
    report_ : FitReport
    """

    def __init__(
        self,
        space: StateSpace,
        n_components: int = 2,
        *,
        reg_covar: float = 1e-6,
        min_eigenvalue: float = 1e-9,
        max_iter: int = 100,
        min_iter: int = 5,
        tol: float = 1e-5,
        init_params: str = "kmeans++",
        n_mean_iter: int = 1,
        weights_init: ArrayLike | None = None,
        means_init: ArrayLike | None = None,
        covariances_init: ArrayLike | None = None,
        random_state: int | np.random.Generator | None = None,
    ) -> None:
        self.space = space
        self.n_components = n_components
        self.reg_covar = reg_covar
        self.min_eigenvalue = min_eigenvalue
        self.max_iter = max_iter
        self.min_iter = min_iter
        self.tol = tol
        self.init_params = init_params
        self.n_mean_iter = n_mean_iter
        self.weights_init = weights_init
        self.means_init = means_init
        self.covariances_init = covariances_init
        self.random_state = random_state

    # ---- validation ---------------------------------------------------------------------------------------
    def _check_params(self, n_samples: int) -> None:
        if not isinstance(self.n_components, int | np.integer) or self.n_components < 1:
            raise ValueError(f"n_components must be a positive integer, got {self.n_components!r}")
        if self.n_components > n_samples:
            raise ValueError(
                f"n_components={self.n_components} exceeds n_samples={n_samples}; record more samples or "
                "decrease n_components"
            )
        if not (np.isfinite(self.reg_covar) and self.reg_covar >= 0):
            raise ValueError(f"reg_covar must be a finite non-negative variance, got {self.reg_covar!r}")
        if not (np.isfinite(self.min_eigenvalue) and self.min_eigenvalue > 0):
            raise ValueError(f"min_eigenvalue must be positive, got {self.min_eigenvalue!r}")
        for name in ("max_iter", "min_iter", "n_mean_iter"):
            value = getattr(self, name)
            if not isinstance(value, int | np.integer) or value < (0 if name == "min_iter" else 1):
                raise ValueError(
                    f"{name} must be an integer >= {0 if name == 'min_iter' else 1}, got {value!r}"
                )
        if not (np.isfinite(self.tol) and self.tol >= 0):
            raise ValueError(f"tol must be finite and non-negative, got {self.tol}")
        if self.init_params not in ("kmeans++", "time"):
            raise ValueError(f"init_params must be 'kmeans++' or 'time', got {self.init_params!r}")

    def _check_data(self, X: ArrayLike) -> Array:
        X = np.asarray(X, dtype=float)
        if X.ndim != 3 or X.shape[2] != self.space.n_ambient:
            raise ValueError(
                f"X: expected shape (n_frames, n_samples, {self.space.n_ambient}) for state space "
                f"{self.space.name!r}, got {X.shape}"
            )
        if X.shape[0] < 1 or X.shape[1] < 2:
            raise ValueError(f"X: need at least one frame and two samples, got shape {X.shape}")
        return np.stack([self.space.check_states(Xj, what=f"X[frame {j}]") for j, Xj in enumerate(X)])

    # ---- EM -----------------------------------------------------------------------------------------------
    def fit(self, X: ArrayLike, phase: ArrayLike | None = None) -> TPGMM:
        """Estimate the model from local data.

        Parameters
        ----------
        X : array-like of shape (n_frames, n_samples, n_ambient)
            Every sample seen from every frame, eq. (1) (see :func:`teleassist.demonstrations.local_data`).
        phase : array-like of shape (n_samples,), optional
            Phase in ``[0, 1]`` of each sample within its demonstration; required by ``init_params="time"``.

        Returns
        -------
        self
        """
        X = self._check_data(X)
        n_frames, n_samples, _ = X.shape
        self._check_params(n_samples)
        self.n_frames_ = n_frames
        XT = _tangent_major(X)
        self._initialize(X, XT, phase)
        history: list[float] = []
        self.converged_ = False
        for n_iter in range(1, self.max_iter + 1):
            log_norm, resp, first = self._e_step(XT)
            history.append(float(np.mean(log_norm)))
            self._m_step(XT, resp, first)
            if n_iter >= max(min(self.min_iter, self.max_iter), 2) and abs(history[-1] - history[-2]) < self.tol:
                self.converged_ = True
                break
        self.n_iter_ = n_iter
        self.lower_bound_ = history[-1]
        self.report_ = FitReport(n_iter, history[-1], self.converged_, tuple(history))
        if not self.converged_:
            warnings.warn(
                f"EM did not converge in {self.max_iter} iterations (last gain "
                f"{history[-1] - history[-2] if len(history) > 1 else float('nan'):.3g}); try increasing max_iter "
                "or tol, decreasing n_components, or increasing reg_covar",
                ConvergenceWarning,
                stacklevel=2,
            )
        return self

    def _initialize(self, X: Array, XT: Array, phase: ArrayLike | None) -> None:
        P, N, _ = X.shape
        K = self.n_components
        if self.means_init is not None:
            self.weights_ = np.asarray(self.weights_init, dtype=float).copy()
            self.means_ = np.asarray(self.means_init, dtype=float).copy()
            self.covariances_ = np.asarray(self.covariances_init, dtype=float).copy()
            expected = ((K,), (P, K, self.space.n_ambient), (P, K, self.space.n_tangent, self.space.n_tangent))
            got = (self.weights_.shape, self.means_.shape, self.covariances_.shape)
            if got != expected:
                raise ValueError(f"initial parameters: expected shapes {expected}, got {got}")
            self.precisions_cholesky_ = precision_cholesky(self.covariances_, "covariances_init")
            return
        if self.init_params == "time":
            if phase is None:
                raise ValueError("init_params='time' needs the phase of every sample (fit(X, phase=...))")
            phase = np.asarray(phase, dtype=float)
            if phase.shape != (N,):
                raise ValueError(f"phase: expected shape ({N},), got {phase.shape}")
            labels = np.minimum((np.clip(phase, 0.0, 1.0) * K).astype(int), K - 1)
        frame_means = np.stack([self.space.mean(Xj, n_iter=3) for Xj in X])  # (P, n_ambient)
        if self.init_params != "time":
            labels = self._kmeans_labels(X, frame_means)
        resp = np.zeros((K, N))  # component-major, as the kernels read it
        resp[labels, np.arange(N)] = 1.0
        # Empty clusters get a sliver of every sample, so the first M-step stays defined.
        resp += 1e-10
        resp /= resp.sum(axis=0, keepdims=True)
        self.means_ = frame_means[:, None, :].repeat(K, axis=1)
        self._m_step(XT, resp)

    def _kmeans_labels(self, X: Array, frame_means: Array) -> Array:
        """k-means++ on the frame-stacked tangent data at each frame's mean, whitened per coordinate.

        One labelling of the stacked data initialises every frame, so that component ``i`` is the same group
        of samples in every frame.
        """
        rng = np.random.default_rng(self.random_state)
        Z = np.concatenate(
            [self.space.log_many(m[None], Xj)[0].T for m, Xj in zip(frame_means, X, strict=True)], axis=1
        )
        scale = Z.std(axis=0)
        Z = Z / np.where(scale > 1e-12, scale, 1.0)
        _, labels = kmeans2(Z, self.n_components, minit="++", seed=rng)
        return labels

    def _density_terms(self) -> tuple[Array, Array, Array]:
        """What the E-step needs besides the means: the factors ``U`` of ``precisions_cholesky_`` (C-contiguous),
        ``log_const = sum log diag U - d log(2 pi) / 2`` of shape (n_frames, n_components), and ``log pi``."""
        U = np.ascontiguousarray(self.precisions_cholesky_, dtype=float)
        d = U.shape[-1]
        log_const = np.sum(np.log(np.diagonal(U, axis1=-2, axis2=-1)), axis=-1) - 0.5 * d * LOG_2PI
        return U, log_const, np.log(self.weights_)

    def _estimate_weighted_log_prob(self, XT: Array) -> Array:
        """``log pi_i + sum_j log N(X^(j) | mu_i^(j), Sigma_i^(j))``, shape (n_samples, n_components).

        ``XT`` is the data tangent-major, (n_frames, n_ambient, n_samples) (:func:`_tangent_major`).
        """
        U, log_const, log_weights = self._density_terms()
        out = np.empty((XT.shape[2], self.n_components))
        _k.weighted_log_prob_kernel(
            XT, np.ascontiguousarray(self.means_), U, log_const, log_weights, _k.part_table(self.space), out
        )
        return out

    def _e_step(self, XT: Array) -> tuple[Array, Array, Array]:
        """Responsibilities and the first moments of the residuals at the current means, in one pass.

        Returns
        -------
        log_norm : array of shape (n_samples,)
            ``log sum_i pi_i prod_j N(X_n^(j) | mu_i^(j), Sigma_i^(j))``, by log-sum-exp.
        resp : array of shape (n_components, n_samples)
            ``h_{n,i}``, component-major.
        first : array of shape (n_frames, n_components, n_tangent)
            ``sum_n h_{n,i} log_{mu_i^(j)}(X_n^(j))``: the M-step's first Gauss-Newton step of the means.
        """
        U, log_const, log_weights = self._density_terms()
        P, _, N = XT.shape
        K, d = self.n_components, self.space.n_tangent
        log_norm, resp, first = np.empty(N), np.empty((K, N)), np.empty((P, K, d))
        _k.e_step_kernel(
            XT, np.ascontiguousarray(self.means_), U, log_const, log_weights, _k.part_table(self.space),
            resp, log_norm, first,
        )
        return log_norm, resp, first

    def _m_step(self, XT: Array, resp: Array, first: Array | None = None) -> None:
        """Update weights, means and covariances from the responsibilities ``resp`` (n_components, n_samples).

        ``first`` are the first moments of the residuals at the current means (the E-step leaves them behind),
        shape (n_frames, n_components, n_tangent). The mean update is the Gauss-Newton step of the weighted
        Karcher mean, ``mu <- exp(mu, sum_n w_n log_mu(x_n))`` with ``w = h / sum_n h`` (exact in one step on
        Euclidean parts), and the covariance the weighted scatter of the residuals at the new means.
        """
        N = XT.shape[2]
        d = self.space.n_tangent
        parts = _k.part_table(self.space)
        nk = resp.sum(axis=1) + 10 * np.finfo(float).eps  # (K,)
        self.weights_ = nk / N
        n_mean_iter = 1 if self.space.is_euclidean else self.n_mean_iter
        for i in range(n_mean_iter):
            if first is None or i > 0:
                first = np.empty((XT.shape[0], self.n_components, d))
                _k.first_moments_kernel(XT, np.ascontiguousarray(self.means_), resp, parts, first)
            self.means_ = self.space.exp(self.means_, first / nk[:, None])
        second = np.empty((XT.shape[0], self.n_components, d, d))
        _k.second_moments_kernel(XT, np.ascontiguousarray(self.means_), resp, parts, second)
        cov = second / nk[:, None, None] + self.reg_covar * np.eye(d)  # (P, K, d, d)
        self.covariances_ = self._floor_eigenvalues(cov)
        self.precisions_cholesky_ = precision_cholesky(self.covariances_)

    def _floor_eigenvalues(self, cov: Array) -> Array:
        vals, vecs = np.linalg.eigh(cov)
        if np.all(vals >= self.min_eigenvalue):
            return cov
        vals = np.maximum(vals, self.min_eigenvalue)
        return (vecs * vals[..., None, :]) @ np.swapaxes(vecs, -1, -2)

    # ---- scoring ------------------------------------------------------------------------------------------
    def _check_fitted(self) -> None:
        if not hasattr(self, "weights_"):
            raise RuntimeError("this TPGMM is not fitted yet; call fit(X) first")

    def _check_scoring_data(self, X: ArrayLike) -> Array:
        self._check_fitted()
        X = self._check_data(X)
        if X.shape[0] != self.means_.shape[0]:
            raise ValueError(
                f"X: the model has {self.means_.shape[0]} frames, got data seen from {X.shape[0]}; pass "
                "X of shape (n_frames, n_samples, n_ambient) with the frames the model was fitted with"
            )
        return _tangent_major(X)

    def score_samples(self, X: ArrayLike) -> Array:
        """Log-likelihood of each sample, shape (n_samples,); ``X`` of shape (n_frames, n_samples, n_ambient)."""
        return logsumexp(self._estimate_weighted_log_prob(self._check_scoring_data(X)), axis=1)

    def score(self, X: ArrayLike) -> float:
        """Average log-likelihood per sample."""
        return float(np.mean(self.score_samples(X)))

    def predict_proba(self, X: ArrayLike) -> Array:
        """Responsibilities ``h_{n,i}``, shape (n_samples, n_components)."""
        weighted = self._estimate_weighted_log_prob(self._check_scoring_data(X))
        return np.exp(weighted - logsumexp(weighted, axis=1, keepdims=True))

    def n_parameters(self) -> int:
        self._check_fitted()
        return n_parameters(self.n_components, self.n_frames_, self.space.n_tangent)

    def bic(self, X: ArrayLike) -> float:
        """Bayesian information criterion ``-2 log L + n_parameters log N`` (lower is better).

        Consecutive teleoperation samples are strongly correlated, so BIC over-counts the evidence and tends to
        pick the largest K offered; :func:`select_n_components` also offers cross-validation by demonstration.
        """
        X = np.asarray(X, dtype=float)
        n = X.shape[1]
        return float(-2.0 * self.score(X) * n + self.n_parameters() * np.log(n))


def select_n_components(
    space: StateSpace,
    X: ArrayLike,
    candidates: list[int] | range,
    *,
    criterion: str = "bic",
    groups: ArrayLike | None = None,
    phase: ArrayLike | None = None,
    **params,
) -> tuple[int, dict[int, float]]:
    """Choose K among ``candidates``.

    Parameters
    ----------
    criterion : {"bic", "heldout"}
        ``"bic"``: lowest BIC on all data. ``"heldout"``: highest average log-likelihood of held-out
        demonstrations, leaving one demonstration (``groups``) out at a time; robust to correlated samples.
    groups : array-like of shape (n_samples,), optional
        Demonstration index of each sample (required by ``"heldout"``).

    Returns
    -------
    best : int
    scores : dict
        Criterion value per candidate (BIC: lower is better; heldout: higher is better).
    """
    X = np.asarray(X, dtype=float)
    phase = None if phase is None else np.asarray(phase, dtype=float)
    scores: dict[int, float] = {}
    if criterion == "bic":
        for k in candidates:
            model = TPGMM(space, int(k), **params).fit(X, phase)
            scores[int(k)] = model.bic(X)
        return min(scores, key=scores.__getitem__), scores
    if criterion != "heldout":
        raise ValueError(f"criterion must be 'bic' or 'heldout', got {criterion!r}")
    if groups is None:
        raise ValueError("criterion='heldout' needs the demonstration index of each sample (groups=...)")
    groups = np.asarray(groups)
    ids = np.unique(groups)
    if len(ids) < 2:
        raise ValueError("criterion='heldout' needs at least two demonstrations")
    for k in candidates:
        total, count = 0.0, 0
        for g in ids:
            train, test = groups != g, groups == g
            model = TPGMM(space, int(k), **params).fit(X[:, train], None if phase is None else phase[train])
            total += model.score_samples(X[:, test]).sum()
            count += int(test.sum())
        scores[int(k)] = total / count
    return max(scores, key=scores.__getitem__), scores
