"""Tests of teleassist.fusion (eqs. 8-9) against the closed form with explicit inverses, the scalar authority,
the geodesic on S^3, and the paper's planar task (Figs. 2-3) as numbers."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from helpers import assert_quaternion_equal, random_quaternions, random_spd, rot2, rotation, wrap, wxyz
from scipy.spatial.transform import Rotation, Slerp

from teleassist.fusion import fuse
from teleassist.gmr import global_mixture, gmr
from teleassist.spaces import PLANAR, POSE, euclidean
from teleassist.tpgmm import TPGMM, ConvergenceWarning

ANGLE = PLANAR.subspace(["angle"])
ORIENTATION = POSE.subspace(["orientation"])


def closed_form(mu_O, S_O, mu_T, S_T):
    """Eqs. (8)-(9) with explicit inverses, and the authority diag(S_hat S_O^-1) clipped to [0, 1]."""
    P_O, P_T = np.linalg.inv(S_O), np.linalg.inv(S_T)
    S = np.linalg.inv(P_O + P_T)
    return S @ (P_O @ mu_O + P_T @ mu_T), S, np.clip(np.diag(S @ P_O), 0.0, 1.0)


# ---- closed form ---------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "n_features",
    [
        1,  # scalar
        3,  # planar-sized
        6,  # pose-sized
    ],
)
def test_euclidean_fusion_against_closed_form(rng, n_features):
    space = euclidean(n_features)
    mu_O, mu_T = rng.normal(size=(2, n_features))
    S_O = random_spd(rng, n_features, min_eigenvalue=1e-4, max_eigenvalue=1.0)
    S_T = random_spd(rng, n_features, min_eigenvalue=1e-3, max_eigenvalue=0.1)
    out = fuse(space, mu_O, S_O, mu_T, S_T)
    mu, S, authority = closed_form(mu_O, S_O, mu_T, S_T)
    np.testing.assert_allclose(out.mean, mu, rtol=0, atol=1e-12)
    np.testing.assert_allclose(out.covariance, S, rtol=0, atol=1e-13)
    np.testing.assert_allclose(out.authority, authority, rtol=0, atol=1e-12)
    assert out.mean.shape == (n_features,) and out.authority.shape == (n_features,)


@pytest.mark.parametrize(
    ("model_angle", "operator_angle"),
    [
        (-np.pi / 2, -np.pi / 2 + 0.4),  # away from the cut: the linear closed form
        (np.pi - 0.1, -np.pi + 0.2),  # across the cut: closed form on the unwrapped angles
    ],
)
def test_planar_fusion_against_closed_form(rng, model_angle, operator_angle):
    mu_O = np.array([0.2, 0.1, model_angle])
    mu_T = np.array([0.25, 0.0, operator_angle])
    S_O = random_spd(rng, 3, min_eigenvalue=1e-3, max_eigenvalue=0.3)
    S_T = 1e-2 * np.eye(3)
    out = fuse(PLANAR, mu_O, S_O, mu_T, S_T)
    unwrapped = mu_T.copy()
    unwrapped[2] = model_angle + wrap(operator_angle - model_angle)
    mu, S, authority = closed_form(mu_O, S_O, unwrapped, S_T)
    np.testing.assert_allclose(out.mean[:2], mu[:2], atol=1e-12)
    assert abs(wrap(out.mean[2] - mu[2])) < 1e-12
    assert -np.pi <= out.mean[2] < np.pi
    np.testing.assert_allclose(out.covariance, S, atol=1e-13)
    np.testing.assert_allclose(out.authority, authority, atol=1e-12)


@pytest.mark.parametrize(
    ("s_O", "s_T"),
    [
        (1.0, 1.0),  # equal weights: one half
        (1e-2, 1e-2 / 3),  # operator three times as confident
        (0.3, 1e-2),  # far from the task: model wide
        (4e-4, 1e-2),  # near the task: model tight
    ],
)
def test_scalar_authority(s_O, s_T):
    out = fuse(ANGLE, [-np.pi / 2], [[s_O]], [0.0], [[s_T]])
    np.testing.assert_allclose(out.authority, [s_T / (s_O + s_T)], rtol=1e-12)
    np.testing.assert_allclose(out.covariance, [[s_O * s_T / (s_O + s_T)]], rtol=1e-12)
    np.testing.assert_allclose(out.mean, [-np.pi / 2 * s_T / (s_O + s_T)], rtol=1e-12)


@pytest.mark.parametrize(
    ("s_O", "follows"),
    [
        (1e-9, "model"),  # tiny model variance: the model dominates
        (1e6, "operator"),  # huge model variance: the operator dominates
    ],
)
def test_dominance(rng, s_O, follows):
    mu_O = np.array([1.0, -1.0, 0.5])
    mu_T = np.array([0.0, 0.5, -0.5])
    out = fuse(euclidean(3), mu_O, s_O * np.eye(3), mu_T, 1e-2 * np.eye(3))
    target = mu_O if follows == "model" else mu_T
    np.testing.assert_allclose(out.mean, target, atol=1e-6)
    np.testing.assert_allclose(out.authority, 1.0 if follows == "model" else 0.0, atol=1e-6)


def test_authority_is_within_unit_interval_with_correlations(rng):
    for _ in range(20):
        S_O = random_spd(rng, 4, min_eigenvalue=1e-4, max_eigenvalue=10.0)
        S_T = random_spd(rng, 4, min_eigenvalue=1e-4, max_eigenvalue=10.0)
        out = fuse(euclidean(4), np.zeros(4), S_O, np.ones(4), S_T)
        assert np.all((out.authority >= 0.0) & (out.authority <= 1.0))
        np.testing.assert_allclose(out.authority, closed_form(np.zeros(4), S_O, np.ones(4), S_T)[2], atol=1e-12)


# ---- orientations --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("rotvec", "s_O", "s_T"),
    [
        ([0.05, 0.0, 0.0], 0.01, 0.01),  # nearby, equal weights: the midpoint
        ([0.1, -0.2, 0.05], 0.01, 0.04),  # model four times as confident
        ([0.0, 0.8, 0.4], 0.05, 0.01),  # 0.9 rad apart, operator confident
    ],
)
@pytest.mark.parametrize("operator_sign", [1.0, -1.0], ids=["q", "-q"])  # the operator's sign does not matter
def test_s3_fusion_lies_on_the_geodesic_in_the_precision_ratio(rng, rotvec, s_O, s_T, operator_sign):
    q_O = random_quaternions(rng)
    q_T = wxyz(rotation(q_O) * Rotation.from_rotvec(rotvec))
    out = fuse(ORIENTATION, q_O, s_O * np.eye(3), operator_sign * q_T, s_T * np.eye(3))
    fraction = s_O / (s_O + s_T)  # towards the operator
    expected = wxyz(Slerp([0.0, 1.0], rotation(np.stack([q_O, q_T])))([fraction])[0])
    assert_quaternion_equal(out.mean, expected, atol=1e-10)
    # Along the geodesic the authority is exactly the scalar one; across it the transports between tangent
    # spaces change it at second order in the separation.
    theta2 = float(np.sum(np.square(rotvec)))
    np.testing.assert_allclose(out.authority, s_T / (s_O + s_T), atol=0.1 * theta2)
    axis = np.asarray(rotvec) / np.sqrt(theta2)
    T = ORIENTATION.transport(ORIENTATION.log(out.mean, q_O))
    along = axis @ out.covariance @ (T @ np.eye(3) / s_O @ T.T) @ axis
    np.testing.assert_allclose(along, s_T / (s_O + s_T), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(out.mean), 1.0, atol=1e-14)
    # Exact authority: diag(S_hat G^T S_O^-1 G) with G the Jacobian of the model residual log_{q_O}(x) at the
    # fused mean, by central differences with scipy.
    h = 1e-6
    G = np.empty((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        plus = (rotation(q_O).inv() * rotation(out.mean) * Rotation.from_rotvec(d)).as_rotvec()
        minus = (rotation(q_O).inv() * rotation(out.mean) * Rotation.from_rotvec(-d)).as_rotvec()
        G[:, i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(out.authority, np.diag(out.covariance @ G.T @ G / s_O), atol=1e-8)


def test_pose_fusion_position_is_the_closed_form(rng):
    q = random_quaternions(rng)
    mu_O = np.concatenate((rng.normal(size=3), q))
    mu_T = np.concatenate((rng.normal(size=3), wxyz(rotation(q) * Rotation.from_rotvec([0.0, 0.1, 0.0]))))
    S_O = np.zeros((6, 6))
    S_O[:3, :3] = random_spd(rng, 3)
    S_O[3:, 3:] = 0.02 * np.eye(3)
    S_T = 1e-2 * np.eye(6)
    out = fuse(POSE, mu_O, S_O, mu_T, S_T)
    mu_p, S_p, a_p = closed_form(mu_O[:3], S_O[:3, :3], mu_T[:3], S_T[:3, :3])
    np.testing.assert_allclose(out.mean[:3], mu_p, atol=1e-12)
    np.testing.assert_allclose(out.covariance[:3, :3], S_p, atol=1e-12)
    np.testing.assert_allclose(out.authority[:3], a_p, atol=1e-12)
    # Orientation 0.1 rad apart about y: exactly 1/3 along y, 1/3 + O(0.1^2) across.
    np.testing.assert_allclose(out.authority[4], 1.0 / 3.0, atol=1e-9)
    np.testing.assert_allclose(out.authority[3:], 1.0 / 3.0, atol=1e-3)


# ---- the planar task of the paper (Section IV, Figs. 2-3) as numbers ----------------------------------------
LINE = np.array([0.4, -0.3, -0.2])  # the line (task frame) in the world: position in m, angle in rad


@pytest.fixture(scope="module")
def planar_task():
    """K = 2 TP-GMM on synthetic local data near (y in [0, 0.1]) and far (y in [0.4, 0.8]) from a line."""
    rng = np.random.default_rng(20160101)
    n = 400
    near = np.column_stack((rng.uniform(-1, 1, n), rng.uniform(0.0, 0.1, n), -np.pi / 2 + 0.02 * rng.normal(size=n)))
    far = np.column_stack((rng.uniform(-1, 1, n), rng.uniform(0.4, 0.8, n), -np.pi / 2 + rng.uniform(-1, 1, n)))
    X_local = np.concatenate((near, far))
    with warnings.catch_warnings():
        warnings.simplefilter("error", ConvergenceWarning)
        model = TPGMM(PLANAR, 2, random_state=0).fit(X_local[None])
    means, covs = global_mixture(PLANAR, model.means_, model.covariances_, LINE[None])
    return model, means, covs


def _world(local_xy):
    return rot2(LINE[2]) @ np.asarray(local_xy) + LINE[:2]


def _predict(planar_task, local_xy):
    model, means, covs = planar_task
    res = gmr(PLANAR, model.weights_, means, covs, ["position"], ["angle"], _world(local_xy)[None])
    return res.mean[0, 0], np.sqrt(res.covariance[0, 0, 0])


def test_planar_task_model(planar_task):
    model, _, _ = planar_task
    near = int(np.argmin(model.means_[0, :, 1]))
    np.testing.assert_allclose(model.weights_, 0.5, atol=0.01)
    np.testing.assert_allclose(model.means_[0, near, 1:], [0.05, -np.pi / 2], atol=0.01)
    np.testing.assert_allclose(np.sqrt(model.covariances_[0, near, 2, 2]), 0.02, rtol=0.15)
    np.testing.assert_allclose(np.sqrt(model.covariances_[0, 1 - near, 2, 2]), 1 / np.sqrt(3), rtol=0.1)


@pytest.mark.parametrize(
    "local_xy",
    [
        (0.0, 0.05),  # on the line's centre
        (0.7, 0.02),  # near the line, off centre
        (-0.5, 0.09),  # near the edge of the near band
    ],
)
def test_planar_task_gmr_near_the_line(planar_task, local_xy):
    mean, std = _predict(planar_task, local_xy)
    assert abs(wrap(mean - (-np.pi / 2 + LINE[2]))) < 0.02  # perpendicular to the line, in the world
    assert std < 0.05


@pytest.mark.parametrize(
    "local_xy",
    [
        (0.0, 0.6),  # middle of the far band
        (-0.8, 0.45),  # far band, near its inner edge
        (0.5, 0.75),  # far band, outer edge
    ],
)
def test_planar_task_gmr_far_from_the_line(planar_task, local_xy):
    _, std = _predict(planar_task, local_xy)
    assert std > 0.3


@pytest.mark.parametrize(
    ("local_xy", "follows"),
    [
        ((0.0, 0.05), "model"),  # near: the robot aligns the probe with the line's perpendicular
        ((0.6, 0.03), "model"),  # near, elsewhere along the line
        ((0.0, 0.6), "operator"),  # far: the operator's angle is kept
        ((-0.7, 0.75), "operator"),  # far, elsewhere
    ],
)
def test_planar_task_fusion(planar_task, local_xy, follows):
    """Operator holds the probe at a constant world angle with covariance 1e-2 (the reference demo)."""
    operator_angle = 0.3
    mean, std = _predict(planar_task, local_xy)
    out = fuse(ANGLE, [mean], [[std**2]], [operator_angle], [[1e-2]])
    if follows == "model":
        assert out.authority[0] > 0.9
        assert abs(wrap(out.mean[0] - mean)) < 0.2 * abs(wrap(operator_angle - mean))
    else:
        assert out.authority[0] < 0.05
        assert abs(wrap(out.mean[0] - operator_angle)) < 0.05 * abs(wrap(operator_angle - mean))
    np.testing.assert_allclose(out.authority[0], 1e-2 / (std**2 + 1e-2), rtol=1e-10)


# ---- the operator and a learned mixture (virtual fixtures) ----------------------------------------------------
def test_mixture_fusion_is_the_posterior_by_brute_force(rng):
    """On a grid: N(x | cmd, S_T) * sum_k pi_k N(x | mu_k, S_k), normalised; its mean and covariance are the
    collapsed posterior's (eq. 7 moment matching is exact for the posterior mixture)."""
    from scipy.stats import multivariate_normal

    from teleassist.fusion import fuse_mixture

    space = euclidean(2)
    weights = np.array([0.3, 0.5, 0.2])
    means = rng.normal(size=(3, 2)) * 0.5
    covs = random_spd(rng, 2, 3, min_eigenvalue=0.02, max_eigenvalue=0.2)
    cmd, cov_op = np.array([0.2, -0.1]), np.array([[0.08, 0.02], [0.02, 0.05]])
    g = np.linspace(-3.0, 3.0, 601)
    X = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    density = multivariate_normal(cmd, cov_op).pdf(X) * sum(
        w * multivariate_normal(m, c).pdf(X) for w, m, c in zip(weights, means, covs, strict=True))
    density /= density.sum()
    mean = density @ X
    cov = (X - mean).T @ ((X - mean) * density[:, None])
    got = fuse_mixture(space, weights, means, covs, ["x0", "x1"], cmd, cov_op)
    np.testing.assert_allclose(got.mean, mean, atol=1e-6)
    np.testing.assert_allclose(got.covariance, cov, atol=1e-6)
    evidence = weights * np.array([multivariate_normal(m, c + cov_op).pdf(cmd) for m, c in zip(means, covs,
                                                                                                   strict=True)])
    np.testing.assert_allclose(got.weights, evidence / evidence.sum(), rtol=1e-10)
    np.testing.assert_allclose(got.authority, np.clip(1.0 - np.diag(cov @ np.linalg.inv(cov_op)), 0, 1), atol=1e-5)


def test_mixture_fusion_gates_on_the_chosen_parts(rng):
    """The evidence comes from the gating parts only; the products and the collapse use every part."""
    from scipy.stats import norm

    from teleassist.fusion import fuse_mixture

    space = euclidean(2)
    weights = np.array([0.6, 0.4])
    means = np.array([[0.0, 5.0], [1.0, -5.0]])
    covs = np.array([np.diag([0.1, 0.01]), np.diag([0.2, 0.01])])
    cmd, cov_op = np.array([0.3, 0.0]), np.diag([0.05, 0.05])
    got = fuse_mixture(space, weights, means, covs, ["x0"], cmd, cov_op)
    evidence = weights * norm(means[:, 0], np.sqrt(covs[:, 0, 0] + 0.05)).pdf(0.3)  # x1 does not count
    np.testing.assert_allclose(got.weights, evidence / evidence.sum(), rtol=1e-10)


def test_mixture_fusion_of_one_component_is_the_product(rng):
    from teleassist.fusion import fuse_mixture

    for space, mean, cmd in ((euclidean(3), rng.normal(size=3), rng.normal(size=3)),
                             (POSE, np.concatenate((rng.normal(size=3), random_quaternions(rng))),
                              np.concatenate((rng.normal(size=3), random_quaternions(rng))))):
        cov, cov_op = random_spd(rng, space.n_tangent), random_spd(rng, space.n_tangent)
        one = fuse(space, mean, cov, cmd, cov_op)
        got = fuse_mixture(space, [1.0], mean[None], cov[None], [space.part_names[0]], cmd, cov_op)
        np.testing.assert_allclose(got.mean, one.mean, atol=1e-9)
        np.testing.assert_allclose(got.covariance, one.covariance, atol=1e-9)
        np.testing.assert_allclose(got.authority, one.authority, atol=1e-8)
        np.testing.assert_allclose(got.model_covariance, cov, atol=1e-12)
