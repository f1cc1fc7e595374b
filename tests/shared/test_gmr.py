"""Tests of teleassist.gmr (eqs. 2-7 and the product across frames) against brute-force conditioning, the gmr
package (``from gmr import GMM``) and hand-made frame transforms."""

from __future__ import annotations

import numpy as np
import pytest
from gmr import GMM
from helpers import (
    assert_quaternion_equal,
    block_diag,
    gaussian_product_by_hand,
    random_quaternions,
    random_spd,
    rot2,
    rotation,
    wrap,
    wxyz,
)
from scipy.spatial.transform import Rotation, Slerp
from scipy.stats import multivariate_normal

from teleassist.gmr import condition, global_mixture, gmr, regression
from teleassist.spaces import PLANAR, POSE, euclidean

EUC5 = euclidean(5)

# Input/output splits of euclidean(5), as coordinate indices.
SPLITS = [
    ([0], [1, 2, 3, 4]),  # one input, four outputs
    ([0, 1], [2, 3, 4]),  # leading inputs
    ([1, 3], [0, 2, 4]),  # interleaved
    ([4, 0], [1, 2, 3]),  # inputs in non-increasing order
    ([0, 1, 2, 3], [4]),  # one output
]
SPLIT_IDS = ["1-in", "2-in-leading", "2-in-interleaved", "2-in-unordered", "1-out"]


def names(idx) -> list[str]:
    return [f"x{i}" for i in idx]


def condition_by_hand(mean, cov, i_in, i_out, x):
    """Textbook conditioning of one Gaussian with explicit inverses."""
    S_ii = cov[np.ix_(i_in, i_in)]
    S_oi = cov[np.ix_(i_out, i_in)]
    S_oo = cov[np.ix_(i_out, i_out)]
    inv = np.linalg.inv(S_ii)
    return mean[i_out] + S_oi @ inv @ (x - mean[i_in]), S_oo - S_oi @ inv @ S_oi.T


def mixture_by_hand(weights, means, covs, i_in, i_out, x):
    """Conditional mixture (3)-(6) and its exact mean and covariance (7), from scipy densities."""
    log_h = np.array(
        [
            np.log(w) + multivariate_normal(m[i_in], S[np.ix_(i_in, i_in)]).logpdf(x)
            for w, m, S in zip(weights, means, covs, strict=True)
        ]
    )
    h = np.exp(log_h - log_h.max())
    h /= h.sum()
    parts = [condition_by_hand(m, S, i_in, i_out, x) for m, S in zip(means, covs, strict=True)]
    mu_k = np.array([p[0] for p in parts])
    S_k = np.array([p[1] for p in parts])
    mu = h @ mu_k
    S = np.einsum("k,kij->ij", h, S_k + np.einsum("ki,kj->kij", mu_k, mu_k)) - np.outer(mu, mu)
    return h, mu_k, S_k, mu, S


@pytest.fixture
def mixture(rng):
    K = 3
    weights = rng.dirichlet(np.ones(K) * 2)
    means = 1.5 * rng.normal(size=(K, 5))
    covs = random_spd(rng, 5, K, min_eigenvalue=0.1, max_eigenvalue=2.0)
    return weights, means, covs


# ---- Euclidean GMR against references ------------------------------------------------------------------------
@pytest.mark.parametrize(("i_in", "i_out"), SPLITS, ids=SPLIT_IDS)
def test_single_gaussian_against_brute_force_conditioning(rng, i_in, i_out):
    mean = rng.normal(size=5)
    cov = random_spd(rng, 5)
    x = rng.normal(size=(6, len(i_in)))
    res = gmr(EUC5, [1.0], mean[None], cov[None], names(i_in), names(i_out), x)
    for n in range(len(x)):
        mu, S = condition_by_hand(mean, cov, i_in, i_out, x[n])
        np.testing.assert_allclose(res.mean[n], mu, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.covariance[n], S, rtol=0, atol=1e-12)
        np.testing.assert_allclose(res.covariances[n, 0], S, rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.resp, 1.0, atol=0)


@pytest.mark.parametrize(("i_in", "i_out"), SPLITS, ids=SPLIT_IDS)
def test_mixture_against_gmr_package(rng, mixture, i_in, i_out):
    weights, means, covs = mixture
    X = rng.normal(size=(8, len(i_in))) * 1.5
    res = gmr(EUC5, weights, means, covs, names(i_in), names(i_out), X)
    ref = GMM(n_components=3, priors=weights, means=means, covariances=covs)
    np.testing.assert_allclose(res.mean, ref.predict(np.array(i_in), X), rtol=0, atol=1e-10)
    for n in range(len(X)):
        cond = ref.condition(np.array(i_in), X[n])
        np.testing.assert_allclose(res.resp[n], cond.priors, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.means[n], cond.means, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.covariances[n], cond.covariances, rtol=0, atol=1e-10)
        mvn = cond.to_mvn()
        np.testing.assert_allclose(res.mean[n], mvn.mean, rtol=0, atol=1e-10)
        np.testing.assert_allclose(res.covariance[n], mvn.covariance, rtol=0, atol=1e-10)


@pytest.mark.parametrize(("i_in", "i_out"), SPLITS[:3], ids=SPLIT_IDS[:3])
def test_mixture_against_brute_force_with_the_spread_of_means(rng, mixture, i_in, i_out):
    weights, means, covs = mixture
    X = rng.normal(size=(5, len(i_in)))
    res = gmr(EUC5, weights, means, covs, names(i_in), names(i_out), X)
    for n in range(len(X)):
        h, mu_k, S_k, mu, S = mixture_by_hand(weights, means, covs, i_in, i_out, X[n])
        np.testing.assert_allclose(res.resp[n], h, atol=1e-12)
        np.testing.assert_allclose(res.means[n], mu_k, atol=1e-12)
        np.testing.assert_allclose(res.covariances[n], S_k, atol=1e-12)
        np.testing.assert_allclose(res.mean[n], mu, atol=1e-12)
        np.testing.assert_allclose(res.covariance[n], S, atol=1e-12)


def test_single_gaussian_covariance_includes_the_spread_of_means():
    """Two equally likely components with outputs +-1 at the query: the variance is S + 1, not S."""
    means = np.array([[0.0, -1.0], [0.0, 1.0]])
    covs = np.stack([np.diag([1.0, 0.04])] * 2)
    res = gmr(euclidean(2), [0.5, 0.5], means, covs, ["x0"], ["x1"], [[0.0]])
    np.testing.assert_allclose(res.resp, [[0.5, 0.5]], atol=1e-15)
    np.testing.assert_allclose(res.mean, [[0.0]], atol=1e-15)
    np.testing.assert_allclose(res.covariance, [[[0.04 + 1.0]]], rtol=1e-14)
    # Monte Carlo of the conditional mixture agrees (fixed seed, 2e5 draws: std error of the variance ~0.004).
    draws = np.random.default_rng(1).choice([-1.0, 1.0], size=200_000) + 0.2 * np.random.default_rng(2).normal(
        size=200_000
    )
    np.testing.assert_allclose(draws.var(), res.covariance[0, 0, 0], rtol=0.02)


def test_batched_equals_looped(rng, mixture):
    weights, means, covs = mixture
    reg = regression(EUC5, weights, means, covs, ["x0", "x2"], ["x1", "x3", "x4"])
    X = rng.normal(size=(20, 2))
    batch = condition(reg, X)
    for n in range(len(X)):
        one = condition(reg, X[n : n + 1])
        for field in ("resp", "means", "covariances", "mean", "covariance"):
            np.testing.assert_allclose(getattr(batch, field)[n], getattr(one, field)[0], rtol=0, atol=1e-14)
    single = gmr(EUC5, weights, means, covs, ["x0", "x2"], ["x1", "x3", "x4"], X[3])  # 1-D query
    assert single.mean.shape == (1, 3)
    np.testing.assert_allclose(single.mean[0], batch.mean[3], atol=1e-14)


def test_far_query_stays_finite(mixture):
    """Responsibilities come from log-sum-exp: a query 1e3 standard deviations out still gives a mixture."""
    weights, means, covs = mixture
    res = gmr(EUC5, weights, means, covs, ["x0", "x1"], ["x2", "x3", "x4"], [[1e3, -1e3]])
    assert np.all(np.isfinite(res.resp)) and np.all(np.isfinite(res.mean)) and np.all(np.isfinite(res.covariance))
    np.testing.assert_allclose(res.resp.sum(), 1.0, atol=1e-12)


@pytest.mark.parametrize(
    ("in_parts", "out_parts", "covs", "match"),
    [
        (["x0", "x1"], ["x1", "x2"], None, r"input and output parts overlap: \['x1'\]"),  # shared part
        (
            ["x0", "x1"],
            ["x2"],
            np.array([[[1.0, 2.0, 0], [2.0, 1.0, 0], [0, 0, 1.0]]]),
            r"input block of a component covariance is not positive definite",
        ),  # indefinite input block
        (["x9"], ["x1"], None, r"state space 'euclidean-3' has no part 'x9'"),  # unknown part
    ],
)
def test_regression_errors(in_parts, out_parts, covs, match):
    covs = np.eye(3)[None] if covs is None else covs
    with pytest.raises(ValueError, match=match):
        regression(euclidean(3), [1.0], np.zeros((1, 3)), covs, in_parts, out_parts)


def test_regression_singular_input_block_has_a_clear_message():
    with pytest.raises(ValueError, match=r"input block of a component covariance is not positive definite"):
        regression(euclidean(3), [1.0], np.zeros((1, 3)), np.zeros((1, 3, 3)), ["x0"], ["x1"])


# ---- global mixture: frames and products ---------------------------------------------------------------------
def _pose_frame(pose):
    R = rotation(pose[3:]).as_matrix()
    return R, block_diag(R, np.eye(3))


def test_global_mixture_one_frame_pose(rng):
    K = 3
    means = np.concatenate((rng.normal(size=(K, 3)), random_quaternions(rng, K)), axis=1)[None]
    covs = random_spd(rng, 6, K)[None]
    frame = np.concatenate((rng.normal(size=3), random_quaternions(rng)))[None]
    mu, cov = global_mixture(POSE, means, covs, frame)
    R, T = _pose_frame(frame[0])
    for k in range(K):
        np.testing.assert_allclose(mu[k, :3], R @ means[0, k, :3] + frame[0, :3], atol=1e-12)
        assert_quaternion_equal(mu[k, 3:], wxyz(rotation(frame[0, 3:]) * rotation(means[0, k, 3:])), atol=1e-12)
        np.testing.assert_allclose(cov[k], T @ covs[0, k] @ T.T, atol=1e-12)


def test_global_mixture_one_frame_planar(rng):
    K = 2
    means = np.column_stack((rng.normal(size=(K, 2)), rng.uniform(-np.pi, np.pi, K)))[None]
    covs = random_spd(rng, 3, K)[None]
    frame = np.array([[0.5, -1.0, 2.8]])
    mu, cov = global_mixture(PLANAR, means, covs, frame)
    A = block_diag(rot2(2.8), 1.0)
    for k in range(K):
        ref = A @ means[0, k] + frame[0]
        np.testing.assert_allclose(mu[k, :2], ref[:2], atol=1e-12)
        np.testing.assert_allclose(mu[k, 2], wrap(ref[2]), atol=1e-12)
        np.testing.assert_allclose(cov[k], A @ covs[0, k] @ A.T, atol=1e-12)


def test_global_mixture_two_frames_euclidean(rng):
    K, P = 2, 2
    means = rng.normal(size=(P, K, 3))
    covs = random_spd(rng, 3, P * K).reshape(P, K, 3, 3)
    frames = rng.normal(size=(P, 3))
    mu, cov = global_mixture(euclidean(3), means, covs, frames)
    for k in range(K):
        mu_ref, S_ref = gaussian_product_by_hand(means[:, k] + frames, covs[:, k])
        np.testing.assert_allclose(mu[k], mu_ref, atol=1e-12)
        np.testing.assert_allclose(cov[k], S_ref, atol=1e-12)


def test_global_mixture_two_frames_planar(rng):
    """Angles chosen away from the cut, so the product is the linear closed form on the angles."""
    K, P = 2, 2
    means = np.column_stack((rng.normal(size=(P * K, 2)), rng.uniform(-0.5, 0.5, P * K))).reshape(P, K, 3)
    covs = random_spd(rng, 3, P * K, max_eigenvalue=0.5).reshape(P, K, 3, 3)
    frames = np.array([[0.0, 1.0, 0.3], [1.0, -0.5, -0.4]])
    mu, cov = global_mixture(PLANAR, means, covs, frames)
    for k in range(K):
        A = [block_diag(rot2(f[2]), 1.0) for f in frames]
        world_means = [A[j] @ means[j, k] + frames[j] for j in range(P)]
        world_covs = [A[j] @ covs[j, k] @ A[j].T for j in range(P)]
        mu_ref, S_ref = gaussian_product_by_hand(world_means, world_covs)
        np.testing.assert_allclose(mu[k], mu_ref, atol=1e-12)
        np.testing.assert_allclose(cov[k], S_ref, atol=1e-12)


def test_global_mixture_two_frames_pose_by_parts(rng):
    """Block-diagonal covariances with isotropic orientation blocks: the position is the Euclidean product of the
    rotated Gaussians and the orientation is on the geodesic in the precision ratio."""
    P = 2
    q_local = random_quaternions(rng, P)
    frames = np.concatenate((rng.normal(size=(P, 3)), random_quaternions(rng, P)), axis=1)
    # Local orientations chosen so that the world orientations are 0.4 rad apart.
    q_world_0 = random_quaternions(rng)
    q_world = [q_world_0, wxyz(rotation(q_world_0) * Rotation.from_rotvec([0.1, 0.3, -0.2]))]
    q_local = np.stack([wxyz(rotation(frames[j, 3:]).inv() * rotation(q_world[j])) for j in range(P)])
    means = np.concatenate((rng.normal(size=(P, 3)), q_local), axis=1)[:, None]  # (P, 1, 7)
    Sp = random_spd(rng, 3, P)
    s_rot = [0.01, 0.04]
    covs = np.stack([block_diag(Sp[j], s_rot[j] * np.eye(3)) for j in range(P)])[:, None]
    mu, cov = global_mixture(POSE, means, covs, frames)
    R = [rotation(f[3:]).as_matrix() for f in frames]
    mu_p, S_p = gaussian_product_by_hand(
        [R[j] @ means[j, 0, :3] + frames[j, :3] for j in range(P)], [R[j] @ Sp[j] @ R[j].T for j in range(P)]
    )
    np.testing.assert_allclose(mu[0, :3], mu_p, atol=1e-10)
    np.testing.assert_allclose(cov[0, :3, :3], S_p, atol=1e-10)
    expected = wxyz(Slerp([0.0, 1.0], rotation(np.stack(q_world)))([s_rot[0] / sum(s_rot)])[0])
    assert_quaternion_equal(mu[0, 3:], expected, atol=1e-9)


def test_global_mixture_is_equivariant_to_a_rigid_motion(rng):
    """Moving every frame by g moves the product of every component by g (position covariance rotated)."""
    P, K = 2, 3
    means = np.concatenate((rng.normal(size=(P * K, 3)), random_quaternions(rng, P * K)), axis=1).reshape(P, K, 7)
    # Nearby local orientations keep every product well inside the injectivity radius.
    means[..., 3:] = wxyz(Rotation.from_rotvec(0.3 * rng.normal(size=(P * K, 3)))).reshape(P, K, 4)
    covs = random_spd(rng, 6, P * K, min_eigenvalue=0.01, max_eigenvalue=0.3).reshape(P, K, 6, 6)
    frames = np.concatenate((rng.normal(size=(P, 3)), random_quaternions(rng, P)), axis=1)
    frames[1, 3:] = wxyz(rotation(frames[0, 3:]) * Rotation.from_rotvec([0.2, -0.1, 0.3]))
    g, t = Rotation.from_rotvec([1.0, -0.5, 2.0]), np.array([0.3, -2.0, 1.0])
    moved = np.column_stack((g.apply(frames[:, :3]) + t, wxyz(g * rotation(frames[:, 3:]))))
    mu, cov = global_mixture(POSE, means, covs, frames)
    mu_m, cov_m = global_mixture(POSE, means, covs, moved)
    np.testing.assert_allclose(mu_m[:, :3], g.apply(mu[:, :3]) + t, atol=1e-10)
    assert_quaternion_equal(mu_m[:, 3:], wxyz(g * rotation(mu[:, 3:])), atol=1e-10)
    T = block_diag(g.as_matrix(), np.eye(3))
    np.testing.assert_allclose(cov_m, T @ cov @ T.T, atol=1e-10)


# ---- manifold outputs ----------------------------------------------------------------------------------------
def test_planar_output_near_pi_has_no_wrap_artefacts(rng):
    """GMR on angles around +-pi equals Euclidean GMR on the same model rotated by pi (angles near 0)."""
    K = 3
    means = np.column_stack((rng.normal(size=(K, 2)) * 0.5, [np.pi - 0.05, -np.pi + 0.1, np.pi - 0.2]))
    covs = random_spd(rng, 3, K, min_eigenvalue=1e-3, max_eigenvalue=0.05)
    weights = np.array([0.3, 0.3, 0.4])
    X = rng.normal(size=(50, 2)) * 0.5
    res = gmr(PLANAR, weights, means, covs, ["position"], ["angle"], X)
    shifted = means.copy()
    shifted[:, 2] = wrap(means[:, 2] - np.pi)  # now in (-0.3, 0.2)
    ref = gmr(euclidean(3), weights, shifted, covs, ["x0", "x1"], ["x2"], X)
    np.testing.assert_allclose(res.resp, ref.resp, atol=1e-12)
    np.testing.assert_allclose(np.cos(res.mean[:, 0] - (ref.mean[:, 0] + np.pi)), 1.0, atol=1e-20)
    np.testing.assert_allclose(wrap(res.mean[:, 0] - ref.mean[:, 0] - np.pi), 0.0, atol=1e-12)
    np.testing.assert_allclose(res.covariance, ref.covariance, atol=1e-12)
    assert np.any(res.mean > 0) and np.any(res.mean < 0)  # the outputs really straddle the cut
    assert np.all(np.abs(wrap(res.mean - np.pi)) < 1.2)  # around +-pi, never the opposite side
    assert np.all((res.mean >= -np.pi) & (res.mean < np.pi))
    assert np.all(res.covariance[:, 0, 0] < 0.5)


def test_planar_input_angle_across_the_cut(rng):
    """Angle as input: a query at -pi + 0.01 is close to a component whose input angle is pi - 0.01."""
    means = np.array([[1.0, 2.0, np.pi - 0.01], [-1.0, -2.0, 0.0]])
    covs = np.stack([block_diag(0.1 * np.eye(2), 0.01)] * 2)
    covs[:, 0, 2] = covs[:, 2, 0] = 0.02  # angle input correlated with x
    res = gmr(PLANAR, [0.5, 0.5], means, covs, ["angle"], ["position"], [[-np.pi + 0.01]])
    np.testing.assert_allclose(res.resp[0], [1.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(res.mean[0], [1.0 + 0.02 / 0.01 * 0.02, 2.0], atol=1e-12)


@pytest.mark.parametrize(
    "sign_of_means",
    [
        1.0,  # canonical component orientations
        -1.0,  # the same rotations stored as -q
    ],
)
def test_pose_orientation_output_single_gaussian_against_scipy(rng, sign_of_means):
    """K = 1, input position, output orientation: mean = mu_q Exp(S_oi S_ii^-1 (x - mu_p)) and covariance
    J S J^T with J the Jacobian of the tangent at the new mean (finite differences with scipy)."""
    mu = np.concatenate((rng.normal(size=3), random_quaternions(rng, random_signs=False)))
    cov = random_spd(rng, 6, min_eigenvalue=0.01, max_eigenvalue=0.2)
    x = mu[:3] + np.array([0.3, -0.2, 0.4])
    mu_in = mu.copy()
    mu_in[3:] *= sign_of_means
    res = gmr(POSE, [1.0], mu_in[None], cov[None], ["position"], ["orientation"], x[None])
    coef = cov[3:, :3] @ np.linalg.inv(cov[:3, :3])
    v = coef @ (x - mu[:3])
    expected = rotation(mu[3:]) * Rotation.from_rotvec(v)
    assert_quaternion_equal(res.mean[0], wxyz(expected), atol=1e-12)
    assert res.mean[0, 0] >= 0.0
    np.testing.assert_allclose(np.linalg.norm(res.mean[0]), 1.0, atol=1e-14)
    S = cov[3:, 3:] - coef @ cov[:3, 3:]
    h = 1e-6
    J = np.empty((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        plus = (Rotation.from_rotvec(v).inv() * Rotation.from_rotvec(v + d)).as_rotvec()
        minus = (Rotation.from_rotvec(v).inv() * Rotation.from_rotvec(v - d)).as_rotvec()
        J[:, i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(res.covariance[0], J @ S @ J.T, atol=1e-9)


def test_pose_orientation_output_mixture_is_unit_and_sign_invariant(rng):
    K = 3
    means = np.concatenate((rng.normal(size=(K, 3)), random_quaternions(rng, K)), axis=1)
    means[:, 3:] = wxyz(Rotation.from_rotvec([[0.0, 0.0, 0.0], [0.0, 0.4, 0.0], [0.3, 0.0, 0.2]]))
    covs = random_spd(rng, 6, K, min_eigenvalue=0.01, max_eigenvalue=0.3)
    weights = np.array([0.2, 0.5, 0.3])
    X = rng.normal(size=(30, 3))
    res = gmr(POSE, weights, means, covs, ["position"], ["orientation"], X)
    np.testing.assert_allclose(np.linalg.norm(res.mean, axis=1), 1.0, atol=1e-14)
    np.testing.assert_allclose(np.linalg.norm(res.means, axis=-1), 1.0, atol=1e-14)
    assert np.all(res.mean[:, 0] >= 0)
    flipped = means.copy()
    flipped[[0, 2], 3:] *= -1.0
    res_f = gmr(POSE, weights, flipped, covs, ["position"], ["orientation"], X)
    np.testing.assert_allclose(res_f.mean, res.mean, atol=1e-13)
    np.testing.assert_allclose(res_f.covariance, res.covariance, atol=1e-13)
    # The collapsed mean is the responsibility-weighted Karcher mean of the component means (checked with scipy).
    for n in range(0, 30, 7):
        r = (rotation(res.mean[n]).inv() * rotation(res.means[n])).as_rotvec()
        np.testing.assert_allclose(res.resp[n] @ r, 0.0, atol=1e-9)
    eig = np.linalg.eigvalsh(res.covariance)
    assert np.all(eig > 0)


def test_pose_orientation_input_is_sign_invariant(rng):
    K = 2
    means = np.concatenate((rng.normal(size=(K, 3)), wxyz(Rotation.from_rotvec([[0, 0, 0], [0, 0, 1.0]]))), axis=1)
    covs = random_spd(rng, 6, K, min_eigenvalue=0.01, max_eigenvalue=0.3)
    Q = wxyz(Rotation.from_rotvec(0.5 * rng.normal(size=(10, 3))))
    a = gmr(POSE, [0.5, 0.5], means, covs, ["orientation"], ["position"], Q)
    b = gmr(POSE, [0.5, 0.5], means, covs, ["orientation"], ["position"], -Q)
    np.testing.assert_allclose(b.mean, a.mean, atol=1e-14)
    np.testing.assert_allclose(b.resp, a.resp, atol=1e-14)
    # against the textbook formula for the Euclidean output, with scipy's log for the input residual
    n = 4
    log_h = []
    mu_k = []
    for k in range(K):
        r = (rotation(means[k, 3:]).inv() * rotation(Q[n])).as_rotvec()
        S = covs[k]
        log_h.append(np.log(0.5) + multivariate_normal(np.zeros(3), S[3:, 3:]).logpdf(r))
        mu_k.append(means[k, :3] + S[:3, 3:] @ np.linalg.inv(S[3:, 3:]) @ r)
    h = np.exp(np.array(log_h) - max(log_h))
    h /= h.sum()
    np.testing.assert_allclose(a.resp[n], h, atol=1e-12)
    np.testing.assert_allclose(a.mean[n], h @ np.array(mu_k), atol=1e-12)
