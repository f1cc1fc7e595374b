"""Tests of teleassist.tpgmm: EM against scikit-learn, invariances, model selection and degenerate data."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from helpers import assert_quaternion_equal, random_quaternions, random_spd, rot2, rotation, wrap, wxyz
from scipy.spatial.transform import Rotation
from scipy.special import logsumexp
from scipy.stats import multivariate_normal
from sklearn.exceptions import ConvergenceWarning as SklearnConvergenceWarning
from sklearn.mixture import GaussianMixture

from teleassist import _em_kernels
from teleassist.spaces import PLANAR, POSE, Part, StateSpace, euclidean
from teleassist.tpgmm import TPGMM, ConvergenceWarning, n_parameters, select_n_components

# Position, a heading, one orientation, a scalar and a second orientation: every part kind, and runs to merge.
MIXED = StateSpace(
    "mixed", (Part("p", "R", 2), Part("a", "S1"), Part("q", "S3"), Part("s", "R"), Part("r", "S3"))
)


def blobs(rng: np.random.Generator, centres, scales, n_per: int) -> np.ndarray:
    """Samples of well-separated Gaussian blobs, shape (n_blobs * n_per, n_features)."""
    return np.concatenate([c + s * rng.normal(size=(n_per, len(c))) for c, s in zip(centres, scales, strict=True)])


def fit_quietly(model: TPGMM, X, phase=None) -> TPGMM:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        return model.fit(X, phase)


def assert_model_finite(model: TPGMM) -> None:
    for name in ("weights_", "means_", "covariances_", "precisions_cholesky_"):
        assert np.all(np.isfinite(getattr(model, name))), name
    assert np.isfinite(model.lower_bound_)
    assert np.all(np.linalg.eigvalsh(model.covariances_) > 0)


def planar_two_cluster_data(rng, n=300):
    """Planar local data: near a line (tight angle) and far from it (spread angle), ~paper Fig. 2."""
    near = np.column_stack((rng.uniform(-1, 1, n), rng.uniform(0.0, 0.1, n), -np.pi / 2 + 0.02 * rng.normal(size=n)))
    far = np.column_stack((rng.uniform(-1, 1, n), rng.uniform(0.4, 0.8, n), -np.pi / 2 + rng.uniform(-1, 1, n)))
    return np.concatenate((near, far))


def pose_two_cluster_data(rng, n=200):
    lab = np.repeat([0.0, 1.0], n)[:, None]
    q = wxyz(Rotation.from_rotvec(0.15 * rng.normal(size=(2 * n, 3)) + lab * np.array([0.0, 0.0, 1.5])))
    q *= rng.choice([-1.0, 1.0], size=(2 * n, 1))
    p = 0.05 * rng.normal(size=(2 * n, 3)) + lab * np.array([0.4, 0.0, 0.0])
    return np.column_stack((p, q))


# ---- against scikit-learn ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n_features", "n_components", "max_iter"),
    [
        (1, 2, 1),  # scalar data, a single EM iteration
        (2, 3, 10),  # a few iterations, still moving
        (3, 3, 40),  # to (near) convergence
        (5, 2, 25),  # higher dimension
    ],
)
def test_euclidean_em_matches_sklearn(rng, n_features, n_components, max_iter):
    centres = [3.0 * rng.normal(size=n_features) for _ in range(3)]
    X = blobs(rng, centres, [1.0, 0.5, 1.5], 80)
    weights_init = rng.dirichlet(np.ones(n_components))
    means_init = X[rng.choice(len(X), n_components, replace=False)]
    covariances_init = random_spd(rng, n_features, n_components, min_eigenvalue=0.3, max_eigenvalue=3.0)
    reg_covar = 1e-6
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SklearnConvergenceWarning)
        sk = GaussianMixture(
            n_components,
            covariance_type="full",
            tol=0.0,
            max_iter=max_iter,
            reg_covar=reg_covar,
            weights_init=weights_init,
            means_init=means_init,
            precisions_init=np.linalg.inv(covariances_init),
            init_params="random_from_data",
            random_state=0,
        ).fit(X)
    model = TPGMM(
        euclidean(n_features),
        n_components,
        reg_covar=reg_covar,
        tol=0.0,
        max_iter=max_iter,
        min_iter=0,
        weights_init=weights_init,
        means_init=means_init[None],
        covariances_init=covariances_init[None],
    )
    with pytest.warns(ConvergenceWarning, match=f"EM did not converge in {max_iter} iterations"):
        model.fit(X[None])
    np.testing.assert_allclose(model.means_[0], sk.means_, rtol=0, atol=1e-10)
    np.testing.assert_allclose(model.covariances_[0], sk.covariances_, rtol=0, atol=1e-10)
    np.testing.assert_allclose(model.weights_, sk.weights_, rtol=0, atol=1e-10)
    np.testing.assert_allclose(model.lower_bound_, sk.lower_bound_, rtol=1e-12)
    np.testing.assert_allclose(model.report_.history, sk.lower_bounds_, rtol=1e-12)
    assert model.n_iter_ == sk.n_iter_ == max_iter
    np.testing.assert_allclose(model.predict_proba(X[None]), sk.predict_proba(X), atol=1e-9)
    np.testing.assert_allclose(model.score_samples(X[None]), sk.score_samples(X), rtol=1e-10)


def test_score_samples_and_bic_against_scipy(rng):
    X = blobs(rng, [np.zeros(2), np.array([4.0, 0.0])], [1.0, 0.5], 100)
    model = fit_quietly(TPGMM(euclidean(2), 2, random_state=0), X[None])
    comp = np.column_stack(
        [
            np.log(model.weights_[k]) + multivariate_normal(model.means_[0, k], model.covariances_[0, k]).logpdf(X)
            for k in range(2)
        ]
    )
    ll = logsumexp(comp, axis=1)
    np.testing.assert_allclose(model.score_samples(X[None]), ll, rtol=1e-12)
    np.testing.assert_allclose(model.score(X[None]), ll.mean(), rtol=1e-12)
    p = (2 - 1) + 2 * 1 * (2 + 3)
    assert model.n_parameters() == p
    np.testing.assert_allclose(model.bic(X[None]), -2 * ll.sum() + p * np.log(len(X)), rtol=1e-12)


def test_two_frame_em_against_hand_written_em(rng):
    """TP-GMM EM (AURO 2019, Appendix I) written out with scipy densities: responsibilities shared across frames,
    one Gaussian per component and frame."""
    P, K, N, D = 2, 2, 120, 2
    X = np.stack([blobs(rng, [np.zeros(D), np.array([3.0, 1.0])], [0.6, 0.4], N // 2) + j for j in range(P)])
    X[1] += 0.3 * rng.normal(size=(N, D))  # the second frame sees the data differently
    w = np.array([0.4, 0.6])
    mu = X[:, rng.choice(N, K, replace=False)]  # (P, K, D)
    S = np.broadcast_to(np.eye(D), (P, K, D, D)).copy()
    n_iter, reg = 4, 1e-6
    model = TPGMM(
        euclidean(D),
        K,
        reg_covar=reg,
        tol=0.0,
        max_iter=n_iter,
        min_iter=0,
        weights_init=w,
        means_init=mu,
        covariances_init=S,
    )
    with pytest.warns(ConvergenceWarning):
        model.fit(X)
    history = []
    for _ in range(n_iter):
        # log pi_k + sum_j log N(X^(j) | mu_k^(j), S_k^(j)): the frames multiply the densities
        log_p = np.log(w) + np.column_stack(
            [sum(multivariate_normal(mu[j, k], S[j, k]).logpdf(X[j]) for j in range(P)) for k in range(K)]
        )
        history.append(logsumexp(log_p, axis=1).mean())
        h = np.exp(log_p - logsumexp(log_p, axis=1, keepdims=True))
        nk = h.sum(axis=0)
        w = nk / N
        mu = np.einsum("nk,pnd->pkd", h, X) / nk[None, :, None]
        diff = X[:, None, :, :] - mu[:, :, None, :]  # (P, K, N, D)
        S = np.einsum("nk,pkni,pknj->pkij", h, diff, diff) / nk[None, :, None, None] + reg * np.eye(D)
    np.testing.assert_allclose(model.weights_, w, atol=1e-10)
    np.testing.assert_allclose(model.means_, mu, atol=1e-10)
    np.testing.assert_allclose(model.covariances_, S, atol=1e-10)
    np.testing.assert_allclose(model.report_.history, history, rtol=1e-12)


def test_pose_em_iteration_against_scipy(rng):
    """One EM iteration on poses: E-step densities of scipy rotation-vector residuals, M-step mean by one
    Gauss-Newton step mu Exp(sum_n w_n log(mu, x_n)) and covariance of the residuals at the new mean."""
    X = pose_two_cluster_data(rng, 60)
    K = 2
    w = np.array([0.5, 0.5])
    mu = X[[0, -1]].copy()
    S = np.stack([block_diag_pose(0.01, 0.05)] * K)

    def residuals(m):
        return np.column_stack((X[:, :3] - m[:3], (rotation(m[3:]).inv() * rotation(X[:, 3:])).as_rotvec()))

    model = TPGMM(
        POSE, K, reg_covar=1e-6, max_iter=1, min_iter=0, weights_init=w, means_init=mu[None], covariances_init=S[None]
    )
    with pytest.warns(ConvergenceWarning):
        model.fit(X[None])
    log_p = np.log(w) + np.column_stack(
        [multivariate_normal(np.zeros(6), S[k]).logpdf(residuals(mu[k])) for k in range(K)]
    )
    h = np.exp(log_p - logsumexp(log_p, axis=1, keepdims=True))
    for k in range(K):
        wk = h[:, k] / h[:, k].sum()
        step = wk @ residuals(mu[k])
        new = np.concatenate((mu[k, :3] + step[:3], wxyz(rotation(mu[k, 3:]) * Rotation.from_rotvec(step[3:]))))
        np.testing.assert_allclose(model.means_[0, k, :3], new[:3], atol=1e-12)
        assert_quaternion_equal(model.means_[0, k, 3:], new[3:], atol=1e-12)
        r = residuals(new)
        np.testing.assert_allclose(model.covariances_[0, k], (r * wk[:, None]).T @ r + 1e-6 * np.eye(6), atol=1e-12)
    np.testing.assert_allclose(model.weights_, h.mean(axis=0), atol=1e-12)


def block_diag_pose(s_position: float, s_orientation: float) -> np.ndarray:
    return np.diag([s_position] * 3 + [s_orientation] * 3)


# ---- the compiled passes against independent computations ---------------------------------------------------
def residuals_by_hand(space: StateSpace, mean: np.ndarray, X: np.ndarray) -> np.ndarray:
    """``log_mean(X)`` of shape (n_samples, n_tangent): differences, wrapped angles, scipy rotation vectors."""
    cols = []
    for part in space.parts:
        sa = space.ambient_slice(part.name)
        if part.kind == "R":
            cols.append(X[:, sa] - mean[sa])
        elif part.kind == "S1":
            cols.append(wrap(X[:, sa] - mean[sa]))
        else:
            cols.append((rotation(mean[sa]).inv() * rotation(X[:, sa])).as_rotvec())
    return np.concatenate(cols, axis=1)


def random_states_of(space: StateSpace, rng: np.random.Generator, n: int) -> np.ndarray:
    """Samples of ``space``: normal Euclidean parts, uniform angles, uniform quaternions with random signs."""
    cols = []
    for part in space.parts:
        if part.kind == "R":
            cols.append(rng.normal(size=(n, part.size)))
        elif part.kind == "S1":
            cols.append(rng.uniform(-np.pi, np.pi, size=(n, 1)))
        else:
            cols.append(random_quaternions(rng, n))
    return space.canonicalize(np.concatenate(cols, axis=1))


@pytest.mark.parametrize(
    "space",
    [
        POSE,  # position + quaternion, the benchmark's space
        PLANAR,  # angles: residuals wrap across the cut
        euclidean(3),  # plain vectors (three parts merged into one segment)
        MIXED,  # every part kind, two quaternions
        euclidean(10),  # more than 8 tangent dimensions: the general quadratic form
    ],
    ids=lambda s: s.name,
)
def test_kernels_against_scipy(rng, space):
    """Every pass against residuals built with scipy rotations and densities from scipy.stats, over 2.5 blocks
    of samples (block boundaries, and a partial last block of odd length)."""
    P, K, N, d = 2, 3, 2 * _em_kernels.BLOCK_SIZE + 67, space.n_tangent
    X = np.stack([random_states_of(space, rng, N) for _ in range(P)])
    means = np.stack([random_states_of(space, rng, K) for _ in range(P)])
    X[:, 7] = means[:, 0]  # zero residual: the small-angle case of the S^3 logarithm
    X[:, 8] = space.exp(means[:, 1], 1e-9 * rng.normal(size=(P, d)))  # a residual below its threshold 1e-8
    cov = random_spd(rng, d, P * K, min_eigenvalue=0.2, max_eigenvalue=2.0).reshape(P, K, d, d)
    weights = rng.dirichlet(np.ones(K))
    resp_given = rng.dirichlet(np.ones(K), size=N).T  # (K, N)
    r = np.stack([[residuals_by_hand(space, means[p, k], X[p]) for k in range(K)] for p in range(P)])  # (P,K,N,d)
    log_p = np.log(weights) + np.stack(
        [sum(multivariate_normal(np.zeros(d), cov[p, k]).logpdf(r[p, k]) for p in range(P)) for k in range(K)],
        axis=1,
    )  # (N, K)
    log_norm = logsumexp(log_p, axis=1)
    h = np.exp(log_p - log_norm[:, None])

    XT = np.ascontiguousarray(X.transpose(0, 2, 1))
    U = np.ascontiguousarray(np.linalg.inv(np.linalg.cholesky(cov)).transpose(0, 1, 3, 2))
    log_const = np.log(np.diagonal(U, axis1=-2, axis2=-1)).sum(axis=-1) - 0.5 * d * np.log(2 * np.pi)
    parts = _em_kernels.part_table(space)
    out = np.empty((N, K))
    _em_kernels.weighted_log_prob_kernel(XT, means, U, log_const, np.log(weights), parts, out)
    np.testing.assert_allclose(out, log_p, rtol=1e-12, atol=1e-12)
    resp, got_norm, first = np.empty((K, N)), np.empty(N), np.empty((P, K, d))
    _em_kernels.e_step_kernel(XT, means, U, log_const, np.log(weights), parts, resp, got_norm, first)
    np.testing.assert_allclose(got_norm, log_norm, rtol=1e-12)
    np.testing.assert_allclose(resp, h.T, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(first, np.einsum("nk,pknd->pkd", h, r), rtol=1e-11, atol=1e-12)
    _em_kernels.first_moments_kernel(XT, means, resp_given, parts, first)
    np.testing.assert_allclose(first, np.einsum("kn,pknd->pkd", resp_given, r), rtol=1e-11, atol=1e-12)
    second = np.empty((P, K, d, d))
    _em_kernels.second_moments_kernel(XT, means, resp_given, parts, second)
    np.testing.assert_allclose(second, np.einsum("kn,pkni,pknj->pkij", resp_given, r, r), rtol=1e-11, atol=1e-12)
    np.testing.assert_array_equal(second, np.swapaxes(second, -1, -2))


@pytest.mark.parametrize(
    "n_tangent",
    [
        1,  # a single dimension
        3,  # planar
        6,  # pose
        8,  # the largest written-out size
    ],
)
def test_written_out_quadratic_form_gives_the_same_bits(rng, n_tangent):
    nb = _em_kernels.BLOCK_SIZE
    r = np.zeros((8, nb))
    r[:n_tangent] = rng.normal(size=(n_tangent, nb))
    U = np.zeros((8, 8))
    U[:n_tangent, :n_tangent] = np.triu(rng.normal(size=(n_tangent, n_tangent)))
    q_general, q_written = np.empty(nb), np.empty(nb)
    _em_kernels._quad_form(r, U, n_tangent, nb - 3, np.empty(nb), q_general)
    _em_kernels._quad_form_8(r, U, nb - 3, q_written)
    np.testing.assert_array_equal(q_written[: nb - 3], q_general[: nb - 3])
    np.testing.assert_allclose(q_general[: nb - 3], np.sum((r.T @ U) ** 2, axis=1)[: nb - 3], rtol=1e-13)


@pytest.mark.parametrize(
    ("space", "expected"),
    [
        (euclidean(7), [[0, 0, 0, 7]]),  # seven R^1 parts: one segment
        (POSE, [[0, 0, 0, 3], [2, 3, 3, 3]]),  # R^3, then S^3 (4 ambient, 3 tangent)
        (PLANAR, [[0, 0, 0, 2], [1, 2, 2, 1]]),  # R^2, then S^1
        (MIXED, [[0, 0, 0, 2], [1, 2, 2, 1], [2, 3, 3, 3], [0, 7, 6, 1], [2, 8, 7, 3]]),  # S^3 parts never merge
    ],
    ids=lambda x: x.name if isinstance(x, StateSpace) else "",
)
def test_part_table(space, expected):
    np.testing.assert_array_equal(_em_kernels.part_table(space), expected)


def test_two_frame_pose_em_against_hand_written_em(rng):
    """Three EM iterations on poses seen from two frames, with two Gauss-Newton steps of the means per M-step,
    written out with scipy rotations and densities (N spans several blocks of the compiled passes)."""
    P, K, N, n_iter, n_mean_iter, reg = 2, 2, 300, 3, 2, 1e-6
    X = np.stack([pose_two_cluster_data(rng, N // 2) for _ in range(P)])
    w = np.array([0.45, 0.55])
    mu = X[:, [0, -1]].copy()  # (P, K, 7)
    S = np.broadcast_to(block_diag_pose(0.01, 0.05), (P, K, 6, 6)).copy()
    model = TPGMM(
        POSE, K, reg_covar=reg, tol=0.0, max_iter=n_iter, min_iter=0, n_mean_iter=n_mean_iter,
        weights_init=w, means_init=mu, covariances_init=S,
    )
    with pytest.warns(ConvergenceWarning):
        model.fit(X)
    history = []
    for _ in range(n_iter):
        log_p = np.log(w) + np.column_stack(
            [
                sum(
                    multivariate_normal(np.zeros(6), S[j, k]).logpdf(residuals_by_hand(POSE, mu[j, k], X[j]))
                    for j in range(P)
                )
                for k in range(K)
            ]
        )
        history.append(logsumexp(log_p, axis=1).mean())
        h = np.exp(log_p - logsumexp(log_p, axis=1, keepdims=True))
        w = h.sum(axis=0) / N
        for j in range(P):
            for k in range(K):
                wk = h[:, k] / h[:, k].sum()
                for _ in range(n_mean_iter):
                    step = wk @ residuals_by_hand(POSE, mu[j, k], X[j])
                    mu[j, k, :3] += step[:3]
                    mu[j, k, 3:] = wxyz(rotation(mu[j, k, 3:]) * Rotation.from_rotvec(step[3:]))
                r = residuals_by_hand(POSE, mu[j, k], X[j])
                S[j, k] = (r * wk[:, None]).T @ r + reg * np.eye(6)
    np.testing.assert_allclose(model.weights_, w, atol=1e-12)
    np.testing.assert_allclose(model.means_[..., :3], mu[..., :3], atol=1e-12)
    assert_quaternion_equal(model.means_[..., 3:], mu[..., 3:], atol=1e-12)
    np.testing.assert_allclose(model.covariances_, S, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(model.report_.history, history, rtol=1e-12)


@pytest.mark.parametrize(
    "method",
    [
        "score_samples",  # per-sample log-likelihood
        "predict_proba",  # responsibilities
    ],
)
def test_scoring_data_must_have_the_model_frames(rng, method):
    X = np.stack([pose_two_cluster_data(rng, 40)] * 2)
    model = fit_quietly(TPGMM(POSE, 2, random_state=0), X)
    with pytest.raises(ValueError, match=r"X: the model has 2 frames, got data seen from 1"):
        getattr(model, method)(X[:1])


# ---- the log-likelihood never decreases ----------------------------------------------------------------------
@pytest.mark.parametrize(
    "seed",
    [
        0,  # k-means++ seed: one initialisation
        1,  # another
        2,  # and another
    ],
)
def test_history_never_decreases_euclidean(rng, seed):
    X = blobs(rng, [np.zeros(3), np.array([3.0, 0, 0]), np.array([0, 3.0, 1.0])], [1.0, 0.7, 0.4], 100)
    model = TPGMM(euclidean(3), 4, random_state=seed, tol=1e-10, max_iter=300).fit(X[None])
    h = np.array(model.report_.history)
    assert len(h) >= 5
    assert np.all(np.diff(h) >= -1e-12 * np.abs(h[1:]))


@pytest.mark.parametrize(
    ("space", "data"),
    [
        (PLANAR, planar_two_cluster_data),  # angles around -pi/2, one tight and one wide cluster
        (POSE, pose_two_cluster_data),  # two orientation clusters 1.5 rad apart, random quaternion signs
    ],
)
@pytest.mark.parametrize(
    "seed",
    [
        0,  # k-means++ seed: one initialisation
        1,  # another
        2,  # and another
    ],
)
def test_history_never_decreases_on_manifolds(rng, space, data, seed):
    X = data(rng)
    model = fit_quietly(TPGMM(space, 2, random_state=seed, tol=1e-9, max_iter=200), X[None])
    h = np.array(model.report_.history)
    # Generalised EM with Gauss-Newton means: non-decreasing up to a tiny tolerance.
    assert np.all(np.diff(h) >= -1e-8), np.diff(h).min()
    assert_model_finite(model)


# ---- recovering known parameters -----------------------------------------------------------------------------
def test_recovers_known_mixture(rng):
    weights = np.array([0.5, 0.3, 0.2])
    means = np.array([[0.0, 0.0], [5.0, 1.0], [1.0, 6.0]])
    covs = np.array([[[1.0, 0.3], [0.3, 0.5]], [[0.4, -0.1], [-0.1, 0.8]], [[0.3, 0.0], [0.0, 1.2]]])
    n = 20000
    labels = rng.choice(3, size=n, p=weights)
    X = np.empty((n, 2))
    for k in range(3):
        X[labels == k] = rng.multivariate_normal(means[k], covs[k], size=int(np.sum(labels == k)))
    model = TPGMM(euclidean(2), 3, random_state=0, tol=1e-8, max_iter=500).fit(X[None])
    order = [int(np.argmin(np.linalg.norm(model.means_[0] - m, axis=1))) for m in means]
    assert sorted(order) == [0, 1, 2]
    np.testing.assert_allclose(model.weights_[order], weights, atol=0.015)
    np.testing.assert_allclose(model.means_[0, order], means, atol=0.05)
    np.testing.assert_allclose(model.covariances_[0, order], covs, atol=0.06)
    assert model.converged_


def test_recovers_planar_angles_across_the_cut(rng):
    n = 1000
    a = np.concatenate((np.pi - 0.02 + 0.05 * rng.normal(size=n), 0.5 + 0.1 * rng.normal(size=n)))
    pos = np.concatenate((rng.normal(size=(n, 2)) * 0.1, rng.normal(size=(n, 2)) * 0.1 + [1.0, 0.0]))
    X = np.column_stack((pos, np.angle(np.exp(1j * a))))
    model = fit_quietly(TPGMM(PLANAR, 2, random_state=0), X[None])
    k = int(np.argmax(np.cos(model.means_[0, :, 2] - np.pi)))
    assert abs(np.angle(np.exp(1j * (model.means_[0, k, 2] - (np.pi - 0.02))))) < 0.01
    np.testing.assert_allclose(np.sqrt(model.covariances_[0, k, 2, 2]), 0.05, rtol=0.1)  # not ~pi: no wrap


# ---- invariances with two frames -----------------------------------------------------------------------------
def _local_data(space, X_world: np.ndarray, frames: np.ndarray) -> np.ndarray:
    out = []
    for pose in frames:
        A, b = space.frame_from_pose(pose)
        out.append(space.to_local(X_world, A, b))
    return np.stack(out)


def _move_planar(X: np.ndarray, angle: float, t: np.ndarray) -> np.ndarray:
    return np.column_stack((X[:, :2] @ rot2(angle).T + t, X[:, 2] + angle))


def _move_pose(X: np.ndarray, g: Rotation, t: np.ndarray) -> np.ndarray:
    return np.column_stack((g.apply(X[:, :3]) + t, wxyz(g * rotation(X[:, 3:]))))


@pytest.mark.parametrize(
    "space_name",
    [
        "planar",  # a planar rigid motion: rotation by 2 rad and a translation
        "pose",  # a spatial rigid motion
    ],
)
def test_moving_demonstrations_and_frames_together_leaves_the_model_unchanged(rng, space_name):
    n = 240
    if space_name == "planar":
        space = PLANAR
        frames = np.array([[0.0, 0.0, 0.3], [1.0, 0.5, -1.0]])
        X = np.column_stack((rng.normal(size=(n, 2)), rng.uniform(-np.pi, np.pi, n)))
        X[: n // 2, :2] = frames[0, :2] + 0.1 * rng.normal(size=(n // 2, 2))
        X[: n // 2, 2] = frames[0, 2] - np.pi / 2 + 0.05 * rng.normal(size=n // 2)
        X_moved = _move_planar(X, 2.0, np.array([3.0, -1.0]))
        frames_moved = _move_planar(frames, 2.0, np.array([3.0, -1.0]))
    else:
        space = POSE
        frames = np.concatenate((rng.normal(size=(2, 3)), random_quaternions(rng, 2)), axis=1)
        X = np.concatenate((rng.normal(size=(n, 3)), random_quaternions(rng, n)), axis=1)
        X[: n // 2, :3] = frames[0, :3] + 0.05 * rng.normal(size=(n // 2, 3))
        X[: n // 2, 3:] = wxyz(rotation(frames[0, 3:]) * Rotation.from_rotvec(0.1 * rng.normal(size=(n // 2, 3))))
        g = Rotation.from_rotvec([0.4, -2.0, 1.0])
        X_moved = _move_pose(X, g, np.array([0.5, 2.0, -1.0]))
        frames_moved = _move_pose(frames, g, np.array([0.5, 2.0, -1.0]))
    local = _local_data(space, X, frames)
    local_moved = _local_data(space, X_moved, frames_moved)
    np.testing.assert_allclose(local_moved, local, atol=1e-11)
    a = fit_quietly(TPGMM(space, 3, random_state=5), local)
    b = fit_quietly(TPGMM(space, 3, random_state=5), local_moved)
    np.testing.assert_allclose(b.means_, a.means_, atol=1e-8)
    np.testing.assert_allclose(b.covariances_, a.covariances_, atol=1e-8)
    np.testing.assert_allclose(b.weights_, a.weights_, atol=1e-10)


def test_quaternion_signs_in_the_data_do_not_change_the_model(rng):
    X = np.stack([pose_two_cluster_data(rng), pose_two_cluster_data(rng)])  # two frames
    flipped = X.copy()
    mask = rng.uniform(size=X.shape[:2]) < 0.5
    flipped[..., 3:][mask] *= -1.0
    a = fit_quietly(TPGMM(POSE, 2, random_state=1), X)
    b = fit_quietly(TPGMM(POSE, 2, random_state=1), flipped)
    np.testing.assert_allclose(b.means_, a.means_, atol=1e-12)
    np.testing.assert_allclose(b.covariances_, a.covariances_, atol=1e-12)
    assert np.all(a.means_[..., 3] >= 0)  # canonical means
    np.testing.assert_allclose(np.linalg.norm(a.means_[..., 3:], axis=-1), 1.0, atol=1e-12)


# ---- BIC and model selection ---------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n_components", "n_frames", "n_tangent", "expected"),
    [
        (1, 1, 1, 0 + 1 * (1 + 1)),  # a single 1-D Gaussian: mean and variance
        (2, 1, 3, 1 + 2 * (3 + 6)),  # planar GMM
        (3, 2, 6, 2 + 3 * 2 * (6 + 21)),  # pose TP-GMM: D is the tangent size 6, not the ambient 7
        (5, 3, 14, 4 + 5 * 3 * (14 + 105)),  # 14-D data, three frames
    ],
)
def test_n_parameters(n_components, n_frames, n_tangent, expected):
    assert n_parameters(n_components, n_frames, n_tangent) == expected


def test_model_n_parameters_uses_the_tangent_dimension(rng):
    X = np.stack([pose_two_cluster_data(rng, 50)] * 2)
    model = fit_quietly(TPGMM(POSE, 2, random_state=0), X)
    assert model.n_parameters() == 1 + 2 * 2 * (6 + 21)


def test_select_n_components_bic(rng):
    centres = [np.array([0.0, 0.0]), np.array([6.0, 0.0]), np.array([0.0, 6.0])]
    X = blobs(rng, centres, [0.5, 0.5, 0.5], 150)[None]
    best, scores = select_n_components(euclidean(2), X, [1, 2, 3, 4, 5], criterion="bic", random_state=0)
    assert best == 3
    assert set(scores) == {1, 2, 3, 4, 5}
    for k in (1, 3):
        model = fit_quietly(TPGMM(euclidean(2), k, random_state=0), X)
        np.testing.assert_allclose(scores[k], model.bic(X), rtol=1e-12)
    assert best == min(scores, key=scores.get)


def test_select_n_components_heldout(rng):
    centres = [np.array([0.0, 0.0]), np.array([6.0, 0.0]), np.array([0.0, 6.0])]
    n_demos = 4
    X = np.concatenate([blobs(rng, centres, [0.5, 0.5, 0.5], 40) for _ in range(n_demos)])[None]
    groups = np.repeat(np.arange(n_demos), 120)
    best, scores = select_n_components(euclidean(2), X, [1, 2, 3], criterion="heldout", groups=groups, random_state=0)
    assert best == 3
    assert best == max(scores, key=scores.get)
    # by hand for K = 2: leave one demonstration out at a time
    total = 0.0
    for g in range(n_demos):
        model = fit_quietly(TPGMM(euclidean(2), 2, random_state=0), X[:, groups != g])
        total += model.score_samples(X[:, groups == g]).sum()
    np.testing.assert_allclose(scores[2], total / X.shape[1], rtol=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (dict(criterion="aic"), r"criterion must be 'bic' or 'heldout', got 'aic'"),  # unknown criterion
        (dict(criterion="heldout"), r"criterion='heldout' needs the demonstration index"),  # no groups
        (dict(criterion="heldout", groups=np.zeros(30)), r"needs at least two demonstrations"),  # one group
    ],
)
def test_select_n_components_errors(rng, kwargs, match):
    with pytest.raises(ValueError, match=match):
        select_n_components(euclidean(2), rng.normal(size=(1, 30, 2)), [1, 2], **kwargs)


def test_select_n_components_heldout_accepts_a_list_phase(rng):
    X = rng.normal(size=(1, 60, 2))
    groups = np.repeat([0, 1, 2], 20)
    phase = np.tile(np.linspace(0.0, 1.0, 20), 3)
    kw = dict(criterion="heldout", groups=groups, init_params="time", max_iter=20, min_iter=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        from_array = select_n_components(euclidean(2), X, [1, 2], phase=phase, **kw)
        from_list = select_n_components(euclidean(2), X, [1, 2], phase=list(phase), **kw)
    assert from_list == from_array


# ---- initialisation ------------------------------------------------------------------------------------------
def test_init_params_time_splits_each_demonstration_by_phase(rng):
    """Two demonstrations going from A to B: phase halves give components at A and B (sklearn from the same
    hand-made start agrees)."""
    t = np.linspace(0.0, 1.0, 100)
    # Overlapping halves (1 apart, std 0.5), so that the first EM iteration depends on the start.
    demo = np.column_stack((np.where(t < 0.5, 0.0, 1.0), np.zeros(100))) + 0.5 * rng.normal(size=(100, 2))
    demo2 = np.column_stack((np.where(t < 0.5, 0.0, 1.0), np.ones(100))) + 0.5 * rng.normal(size=(100, 2))
    X = np.concatenate((demo, demo2))
    phase = np.concatenate((t, t))
    a = TPGMM(euclidean(2), 2, init_params="time", random_state=0, max_iter=1, min_iter=0, tol=0.0)
    b = TPGMM(euclidean(2), 2, init_params="time", random_state=99, max_iter=1, min_iter=0, tol=0.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ConvergenceWarning)
        a.fit(X[None], phase)
        b.fit(X[None], phase)
    np.testing.assert_array_equal(a.means_, b.means_)  # deterministic: no k-means
    assert a.means_[0, 0, 0] < 0.5 < a.means_[0, 1, 0]  # component 0 = first half of every demo
    labels = (phase >= 0.5).astype(int)
    w0 = np.bincount(labels) / len(X)
    m0 = np.stack([X[labels == k].mean(axis=0) for k in range(2)])
    c0 = np.stack([np.cov(X[labels == k].T, bias=True) + 1e-6 * np.eye(2) for k in range(2)])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", SklearnConvergenceWarning)
        sk = GaussianMixture(
            2,
            tol=0.0,
            max_iter=1,
            reg_covar=1e-6,
            weights_init=w0,
            means_init=m0,
            precisions_init=np.linalg.inv(c0),
            init_params="random_from_data",
        ).fit(X)
    np.testing.assert_allclose(a.means_[0], sk.means_, atol=1e-8)
    np.testing.assert_allclose(a.covariances_[0], sk.covariances_, atol=1e-8)
    np.testing.assert_allclose(a.weights_, sk.weights_, atol=1e-8)


@pytest.mark.parametrize(
    ("phase", "match"),
    [
        (None, r"init_params='time' needs the phase of every sample"),  # no phase
        (np.zeros(7), r"phase: expected shape \(20,\), got \(7,\)"),  # wrong length
    ],
)
def test_init_params_time_errors(rng, phase, match):
    with pytest.raises(ValueError, match=match):
        TPGMM(euclidean(2), 2, init_params="time").fit(rng.normal(size=(1, 20, 2)), phase)


def test_kmeans_init_is_reproducible(rng):
    X = blobs(rng, [np.zeros(2), np.array([3.0, 3.0])], [1.0, 1.0], 100)[None]
    a = fit_quietly(TPGMM(euclidean(2), 2, random_state=3), X)
    b = fit_quietly(TPGMM(euclidean(2), 2, random_state=3), X)
    np.testing.assert_array_equal(a.means_, b.means_)
    np.testing.assert_array_equal(a.covariances_, b.covariances_)


# ---- convergence ---------------------------------------------------------------------------------------------
def test_convergence_warning_when_max_iter_is_too_small(rng):
    X = blobs(rng, [np.zeros(2), np.array([3.0, 0.0]), np.array([0.0, 3.0])], [1.0, 1.0, 1.0], 100)[None]
    with pytest.warns(ConvergenceWarning, match=r"EM did not converge in 2 iterations.*increasing max_iter"):
        model = TPGMM(euclidean(2), 3, max_iter=2, min_iter=0, random_state=0).fit(X)
    assert not model.converged_
    assert model.n_iter_ == 2
    assert not model.report_.converged


def test_converges_without_warning(rng):
    X = blobs(rng, [np.zeros(2), np.array([8.0, 0.0])], [0.5, 0.5], 100)[None]
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        model = TPGMM(euclidean(2), 2, random_state=0).fit(X)
    assert model.converged_
    assert model.n_iter_ < 100
    assert model.report_.n_iter == model.n_iter_
    h = model.report_.history
    assert abs(h[-1] - h[-2]) < model.tol


# ---- degenerate data and bad input ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "case",
    [
        "constant-dimension",  # one coordinate never moves
        "constant-dimension-no-reg",  # ... with reg_covar = 0: the eigenvalue floor keeps it finite
        "fewer-samples-than-dimensions",  # 4 samples in R^6
        "duplicated-points",  # every sample repeated: components collapse onto points
        "n_components-equals-n_samples",  # K = N
        "far-initialisation-14d",  # 14-D data, means_init 1e3 away: the E-step must run in the log domain
    ],
)
def test_degenerate_data_gives_a_finite_model(rng, case):
    init = {}
    if case.startswith("constant-dimension"):
        X = rng.normal(size=(100, 3))
        X[:, 1] = 2.0
        space, K = euclidean(3), 2
        reg = 0.0 if case.endswith("no-reg") else 1e-6
    elif case == "fewer-samples-than-dimensions":
        X, space, K, reg = rng.normal(size=(4, 6)), euclidean(6), 1, 1e-6
    elif case == "duplicated-points":
        X, space, K, reg = np.repeat(rng.normal(size=(5, 2)), 10, axis=0), euclidean(2), 3, 1e-6
    elif case == "n_components-equals-n_samples":
        X, space, K, reg = rng.normal(size=(4, 2)), euclidean(2), 4, 1e-6
    else:
        X, space, K, reg = rng.normal(size=(200, 14)), euclidean(14), 2, 1e-6
        init = dict(
            weights_init=np.array([0.5, 0.5]),
            means_init=1e3 + rng.normal(size=(1, 2, 14)),
            covariances_init=np.broadcast_to(np.eye(14), (1, 2, 14, 14)).copy(),
        )
    model = fit_quietly(TPGMM(space, K, reg_covar=reg, random_state=0, **init), X[None])
    assert_model_finite(model)
    np.testing.assert_allclose(model.weights_.sum(), 1.0, atol=1e-12)
    if case == "constant-dimension":
        np.testing.assert_allclose(model.covariances_[0, :, 1, 1], 1e-6, rtol=1e-6)
        np.testing.assert_allclose(model.means_[0, :, 1], 2.0, atol=1e-12)
    if case == "constant-dimension-no-reg":
        assert np.all(np.linalg.eigvalsh(model.covariances_) >= model.min_eigenvalue * (1 - 1e-6))
    if case == "fewer-samples-than-dimensions":
        np.testing.assert_allclose(model.means_[0, 0], X.mean(axis=0), atol=1e-12)
        np.testing.assert_allclose(model.covariances_[0, 0], np.cov(X.T, bias=True) + 1e-6 * np.eye(6), atol=1e-9)
    if case == "far-initialisation-14d":
        # An EM identity: the weighted component means reproduce the data mean (a component that lost every
        # sample keeps its far mean with a weight ~1e-16, as in scikit-learn).
        np.testing.assert_allclose(model.weights_ @ model.means_[0], X.mean(axis=0), atol=1e-9)
        assert np.max(model.weights_) > 1 - 1e-9


@pytest.mark.parametrize(
    ("space", "X", "match"),
    [
        (euclidean(3), np.zeros((10, 3)), r"X: expected shape \(n_frames, n_samples, 3\).*got \(10, 3\)"),  # 2-D
        (euclidean(3), np.zeros((1, 10, 4)), r"expected shape \(n_frames, n_samples, 3\).*got \(1, 10, 4\)"),  # D
        (POSE, np.zeros((1, 10, 6)), r"for state space 'pose', got \(1, 10, 6\)"),  # ambient vs tangent size
        (euclidean(2), np.zeros((1, 1, 2)), r"need at least one frame and two samples, got shape \(1, 1, 2\)"),  # N=1
        (euclidean(2), np.zeros((0, 5, 2)), r"need at least one frame and two samples"),  # no frames
        (euclidean(2), np.array([[[0.0, 1.0], [np.nan, 0.0], [1.0, 1.0]]]), r"X\[frame 0\]: contains NaN"),  # NaN
        (
            euclidean(2),
            np.array([[[0.0, 1.0], [2.0, 0.0]], [[0.0, np.inf], [1.0, 1.0]]]),
            r"X\[frame 1\]: "
            r"contains NaN or infinite",
        ),  # inf in the second frame
        (POSE, np.zeros((1, 5, 7)), r"X\[frame 0\]: part 'orientation' must hold unit quaternions"),  # zero q
    ],
)
def test_bad_data_errors(space, X, match):
    with pytest.raises(ValueError, match=match):
        TPGMM(space, 1).fit(X)


@pytest.mark.parametrize(
    ("params", "match"),
    [
        (dict(n_components=0), r"n_components must be a positive integer, got 0"),  # zero
        (dict(n_components=2.5), r"n_components must be a positive integer, got 2\.5"),  # not an integer
        (dict(n_components=11), r"n_components=11 exceeds n_samples=10; record more samples"),  # K > N
        (dict(reg_covar=-1e-3), r"reg_covar must be a finite non-negative variance"),  # negative
        (dict(reg_covar=np.nan), r"reg_covar must be a finite non-negative variance, got nan"),  # NaN
        (dict(min_eigenvalue=0.0), r"min_eigenvalue must be positive, got 0\.0"),  # zero floor
        (dict(max_iter=0), r"max_iter must be an integer >= 1, got 0"),  # no iterations
        (dict(min_iter=-1), r"min_iter must be an integer >= 0, got -1"),  # negative minimum
        (dict(tol=-1.0), r"tol must be finite and non-negative, got -1\.0"),  # negative tolerance
        (dict(init_params="random"), r"init_params must be 'kmeans\+\+' or 'time', got 'random'"),  # unknown
    ],
)
def test_bad_hyper_parameters(rng, params, match):
    params = {"n_components": 2, **params}
    with pytest.raises(ValueError, match=match):
        TPGMM(euclidean(2), **params).fit(rng.normal(size=(1, 10, 2)))


@pytest.mark.parametrize(
    ("params", "match"),
    [
        (dict(n_mean_iter=0), r"n_mean_iter"),  # no mean update at all: both components stay at the global mean
        (dict(tol=np.nan), r"tol"),  # NaN passes 'tol < 0' and EM can never converge
        (dict(max_iter=20.5), r"max_iter"),  # passes the range checks, then range() raises a bare TypeError
    ],
)
def test_hyper_parameters_checked_beyond_their_ranges(rng, params, match):
    X = planar_two_cluster_data(rng, 50)[None]
    with pytest.raises(ValueError, match=match):
        fit_quietly(TPGMM(PLANAR, 2, random_state=0, **params), X)


@pytest.mark.parametrize(
    ("init", "match"),
    [
        (
            dict(weights_init=[0.5, 0.5], means_init=np.zeros((2, 2)), covariances_init=np.ones((1, 2, 2, 2))),
            r"initial parameters: expected shapes",
        ),  # means without the frame axis
        (
            dict(weights_init=[1.0], means_init=np.zeros((1, 2, 2)), covariances_init=np.ones((1, 2, 2, 2))),
            r"initial parameters: expected shapes \(\(2,\), \(1, 2, 2\), \(1, 2, 2, 2\)\)",
        ),  # one weight for two
        (
            dict(weights_init=[0.5, 0.5], means_init=np.zeros((1, 2, 2)), covariances_init=np.zeros((1, 2, 2, 2))),
            r"covariances_init is not positive definite",
        ),  # singular initial covariances
    ],
)
def test_bad_initial_parameters(rng, init, match):
    with pytest.raises(ValueError, match=match):
        TPGMM(euclidean(2), 2, **init).fit(rng.normal(size=(1, 10, 2)))


@pytest.mark.parametrize(
    "method",
    [
        "score",  # average log-likelihood
        "score_samples",  # per-sample log-likelihood
        "predict_proba",  # responsibilities
        "n_parameters",  # needs n_frames_ from a fit
    ],
)
def test_unfitted_model_raises(rng, method):
    model = TPGMM(euclidean(2), 2)
    args = () if method == "n_parameters" else (rng.normal(size=(1, 5, 2)),)
    with pytest.raises(RuntimeError, match=r"this TPGMM is not fitted yet; call fit\(X\) first"):
        getattr(model, method)(*args)


def test_constructor_stores_arguments_unchanged():
    model = TPGMM(PLANAR, 3, reg_covar=1e-4, tol=1e-3, init_params="time", random_state=7)
    assert (model.space, model.n_components, model.reg_covar, model.tol) == (PLANAR, 3, 1e-4, 1e-3)
    assert (model.init_params, model.random_state) == ("time", 7)
    assert not hasattr(model, "weights_")


def test_min_iter_above_max_iter_is_capped(rng):
    X = planar_two_cluster_data(rng, 50)[None]
    model = fit_quietly(TPGMM(PLANAR, 2, random_state=0, max_iter=3, min_iter=4, tol=1e9), X)
    assert model.n_iter_ == 3 and model.converged_  # ran min(min_iter, max_iter) iterations, then converged
