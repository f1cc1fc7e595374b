"""Tests of teleassist.gaussian against scipy.stats, explicit inverses and brute-force minimisation."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    assert_quaternion_equal,
    gaussian_product_by_hand,
    random_quaternions,
    random_spd,
    random_states,
    rotation,
    wrap,
    wxyz,
)
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import multivariate_normal

from teleassist.gaussian import (
    log_density,
    log_density_from_residuals,
    precision_cholesky,
    product,
)
from teleassist.spaces import PLANAR, POSE, Part, StateSpace, euclidean

S3 = StateSpace("s3", (Part("orientation", "S3"),))


# ---- densities -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n_features", "min_eig", "max_eig"),
    [
        (1, 0.5, 0.5),  # scalar
        (3, 0.05, 2.0),  # well conditioned
        (6, 1e-6, 1.0),  # condition number 1e6
    ],
)
def test_log_density_against_scipy(rng, n_features, min_eig, max_eig):
    space = euclidean(n_features)
    cov = random_spd(rng, n_features, min_eigenvalue=min_eig, max_eigenvalue=max_eig)
    mean = rng.normal(size=n_features)
    X = rng.multivariate_normal(mean, cov, size=50)
    expected = multivariate_normal(mean, cov).logpdf(X)
    np.testing.assert_allclose(log_density(space, X, mean, cov), np.atleast_1d(expected), rtol=1e-10, atol=1e-10)


def test_log_density_planar_uses_the_wrapped_residual(rng):
    cov = random_spd(rng, 3, min_eigenvalue=1e-3, max_eigenvalue=0.1)
    mean = np.array([0.1, 0.2, np.pi - 0.02])
    X = np.array([[0.1, 0.25, -np.pi + 0.03], [0.0, 0.2, np.pi - 0.1], [0.2, 0.1, -np.pi + 0.2]])
    r = X - mean
    r[:, 2] = wrap(r[:, 2])
    expected = multivariate_normal(np.zeros(3), cov).logpdf(r)
    np.testing.assert_allclose(log_density(PLANAR, X, mean, cov), expected, rtol=1e-12)


def test_log_density_pose_against_scipy_rotvec_residual(rng):
    cov = random_spd(rng, 6, min_eigenvalue=1e-3, max_eigenvalue=0.1)
    mean = random_states(rng, "pose")
    X = random_states(rng, "pose", 20)
    r = np.column_stack((X[:, :3] - mean[:3], (rotation(mean[3:]).inv() * rotation(X[:, 3:])).as_rotvec()))
    expected = multivariate_normal(np.zeros(6), cov).logpdf(r)
    np.testing.assert_allclose(log_density(POSE, X, mean, cov), expected, rtol=1e-12)
    X[:, 3:] *= -1.0  # sign-aware
    np.testing.assert_allclose(log_density(POSE, X, mean, cov), expected, rtol=1e-12)


def test_precision_cholesky_identity(rng):
    cov = random_spd(rng, 5, 7, min_eigenvalue=1e-4)
    U = precision_cholesky(cov)
    assert U.shape == (7, 5, 5)
    np.testing.assert_allclose(np.tril(U, -1), 0.0, atol=1e-14)  # upper triangular
    np.testing.assert_allclose(U @ np.swapaxes(U, -1, -2), np.linalg.inv(cov), rtol=1e-9, atol=1e-9)
    assert np.all(np.diagonal(U, axis1=-2, axis2=-1) > 0)


@pytest.mark.parametrize(
    ("cov", "what"),
    [
        (np.diag([1.0, 0.0]), "covariance"),  # singular
        (np.array([[1.0, 2.0], [2.0, 1.0]]), "covariance"),  # indefinite
        (-np.eye(3), "covariances_init"),  # negative definite, named by the caller
    ],
)
def test_precision_cholesky_rejects_non_positive_definite(cov, what):
    with pytest.raises(ValueError, match=rf"^{what} is not positive definite; increase reg_covar"):
        precision_cholesky(cov, what)


def test_log_density_from_residuals_is_scipys(rng):
    r = rng.normal(size=(3, 10, 4))
    U = precision_cholesky(random_spd(rng, 4, 3))
    a = log_density_from_residuals(r, U)
    for k in range(3):
        cov = np.linalg.inv(U[k] @ U[k].T)
        np.testing.assert_allclose(a[k], multivariate_normal(np.zeros(4), cov).logpdf(r[k]), rtol=1e-10)


# ---- products ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("n_gaussians", "n_features"),
    [
        (1, 3),  # a single Gaussian is returned unchanged
        (2, 1),  # scalar pair
        (2, 4),  # the fusion case
        (3, 3),  # three frames
        (5, 2),  # many factors
    ],
)
def test_euclidean_product_against_explicit_inverses(rng, n_gaussians, n_features):
    means = rng.normal(size=(n_gaussians, n_features)) * 3.0
    covs = random_spd(rng, n_features, n_gaussians)
    mean, cov = product(euclidean(n_features), means, covs)
    mu_ref, S_ref = gaussian_product_by_hand(means, covs)
    np.testing.assert_allclose(mean, mu_ref, rtol=1e-11, atol=1e-12)
    np.testing.assert_allclose(cov, S_ref, rtol=1e-11, atol=1e-13)
    np.testing.assert_array_equal(cov, cov.T)


@pytest.mark.parametrize(
    "case",
    [
        "diagonal",  # axis-aligned 1e-10 variances
        "rotated",  # a 1e-10 variance along a random direction
        "both-tiny",  # every variance 1e-10
    ],
)
def test_product_of_near_singular_covariances(rng, case):
    V, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    if case == "diagonal":
        covs = np.stack([np.diag([1e-10, 1.0, 2.0]), np.diag([1.0, 1e-10, 1e-10])])
    elif case == "rotated":
        covs = np.stack([V @ np.diag([1e-10, 1.0, 2.0]) @ V.T, np.diag([0.5, 1.0, 1e-10])])
    else:
        covs = np.stack([1e-10 * np.eye(3), 3e-10 * np.eye(3)])
    means = rng.normal(size=(2, 3))
    mean, cov = product(euclidean(3), means, covs)
    assert np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))
    mu_ref, S_ref = gaussian_product_by_hand(means, covs)
    np.testing.assert_allclose(mean, mu_ref, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(cov, S_ref, rtol=1e-5, atol=1e-15)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    # The product is no wider than either factor along its tight direction.
    if case == "diagonal":
        assert cov[0, 0] <= 1e-10 and cov[1, 1] <= 1e-10 and cov[2, 2] <= 1e-10


@pytest.mark.parametrize(
    "second_sign",
    [
        1.0,  # same quaternion
        -1.0,  # the same rotation stored as -q: the trap
    ],
)
def test_s3_product_with_the_same_mean_is_precision_weighted(rng, second_sign):
    q = random_quaternions(rng, random_signs=False)
    covs = np.stack([random_spd(rng, 3, min_eigenvalue=1e-3, max_eigenvalue=0.1) for _ in range(2)])
    mean, cov = product(S3, np.stack([q, second_sign * q]), covs)
    assert_quaternion_equal(mean, q, atol=1e-14)
    np.testing.assert_allclose(cov, np.linalg.inv(np.linalg.inv(covs[0]) + np.linalg.inv(covs[1])), rtol=1e-10)


def test_s3_product_of_isotropic_gaussians_is_on_the_geodesic(rng):
    q1 = random_quaternions(rng)
    q2 = wxyz(rotation(q1) * Rotation.from_rotvec([0.5, -0.3, 0.2]))
    s1, s2 = 0.02, 0.06
    mean, _ = product(S3, np.stack([q1, q2]), np.stack([s1 * np.eye(3), s2 * np.eye(3)]), n_iter=20)
    expected = wxyz(Slerp([0.0, 1.0], rotation(np.stack([q1, q2])))([s1 / (s1 + s2)])[0])
    assert_quaternion_equal(mean, expected, atol=1e-7)


@pytest.mark.parametrize(
    "separation",
    [
        0.01,  # nearby means
        0.05,  # a few degrees apart
        0.5,  # far apart: the transport between tangent spaces matters
    ],
)
def test_s3_product_of_anisotropic_gaussians_against_brute_force(rng, separation):
    """The product maximises -sum_m |log_{mu_m}(q)|^2_{S_m^{-1}} / 2 (docstring): compare with BFGS on that cost
    (scipy's Exp/Log), check its gradient vanishes there, and check the covariance is the inverse Gauss-Newton
    Hessian built from finite-difference Jacobians of the residuals."""
    q1 = random_quaternions(rng)
    q2 = wxyz(rotation(q1) * Rotation.from_rotvec(separation * np.array([0.6, 0.8, 0.0])))
    covs = np.stack([np.diag([0.01, 0.04, 0.02]), np.diag([0.05, 0.01, 0.03])])
    precisions = np.linalg.inv(covs)

    def residuals(q: Rotation) -> list[np.ndarray]:
        return [(rotation(mu).inv() * q).as_rotvec() for mu in (q1, q2)]

    def cost_at(q: Rotation) -> float:
        return sum(r @ P @ r for r, P in zip(residuals(q), precisions, strict=True))

    best = minimize(
        lambda d: cost_at(rotation(q1) * Rotation.from_rotvec(d)), np.zeros(3), method="BFGS", options={"gtol": 1e-13}
    ).x
    expected = rotation(q1) * Rotation.from_rotvec(best)
    mean, cov = product(S3, np.stack([q1, -q2]), covs, n_iter=30)
    assert (rotation(mean).inv() * expected).magnitude() < 1e-7
    # Stationarity and Gauss-Newton Hessian at the returned mean, by central differences in its tangent space.
    h = 1e-6
    grad = np.empty(3)
    G = np.empty((2, 3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        plus, minus = rotation(mean) * Rotation.from_rotvec(d), rotation(mean) * Rotation.from_rotvec(-d)
        grad[i] = (cost_at(plus) - cost_at(minus)) / (2 * h)
        G[:, :, i] = (np.array(residuals(plus)) - np.array(residuals(minus))) / (2 * h)
    np.testing.assert_allclose(grad, 0.0, atol=1e-7)
    H = sum(Gm.T @ P @ Gm for Gm, P in zip(G, precisions, strict=True))
    np.testing.assert_allclose(cov, np.linalg.inv(H), rtol=1e-6, atol=1e-10)


@pytest.mark.parametrize(
    ("angles", "variances", "expected"),
    [
        ((np.pi - 0.1, -np.pi + 0.1), (0.01, 0.01), -np.pi),  # symmetric across the cut: exactly at pi
        ((np.pi - 0.1, -np.pi + 0.1), (0.01, 0.03), np.pi - 0.05),  # 3:1 precision: a quarter of the way
        ((-np.pi + 0.05, np.pi - 0.15), (0.04, 0.01), np.pi - 0.11),  # the other way round
    ],
)
def test_planar_product_across_the_wrap(rng, angles, variances, expected):
    means = np.array([[0.0, 1.0, angles[0]], [1.0, 0.0, angles[1]]])
    covs = np.stack([v * np.eye(3) for v in variances])
    mean, cov = product(PLANAR, means, covs)
    assert abs(wrap(mean[2] - expected)) < 1e-12  # the angle in between, not the opposite side (~0)
    assert -np.pi <= mean[2] < np.pi
    w = np.array([1 / variances[0], 1 / variances[1]])
    np.testing.assert_allclose(mean[:2], w @ means[:, :2] / w.sum(), atol=1e-14)
    np.testing.assert_allclose(cov, np.eye(3) / w.sum(), rtol=1e-12)


def test_pose_product_matches_parts(rng):
    """Position part: the Euclidean closed form; orientation part: on the geodesic (isotropic blocks)."""
    q1 = random_quaternions(rng)
    q2 = wxyz(rotation(q1) * Rotation.from_rotvec([0.0, 0.2, 0.1]))
    means = np.stack([np.concatenate((rng.normal(size=3), q1)), np.concatenate((rng.normal(size=3), q2))])
    Sp = random_spd(rng, 3, 2)
    covs = np.zeros((2, 6, 6))
    covs[:, :3, :3] = Sp
    covs[0, 3:, 3:] = 0.01 * np.eye(3)
    covs[1, 3:, 3:] = 0.03 * np.eye(3)
    mean, cov = product(POSE, means, covs, n_iter=20)
    mu_p, S_p = gaussian_product_by_hand(means[:, :3], Sp)
    np.testing.assert_allclose(mean[:3], mu_p, atol=1e-12)
    np.testing.assert_allclose(cov[:3, :3], S_p, atol=1e-12)
    np.testing.assert_allclose(cov[:3, 3:], 0.0, atol=1e-14)
    expected = wxyz(Slerp([0.0, 1.0], rotation(np.stack([q1, q2])))([0.25])[0])
    assert_quaternion_equal(mean[3:], expected, atol=1e-7)
