"""Tests of teleassist.spaces: log/exp maps, task frames (eq. 1), tangent actions, means and validation.

References are scipy's Rotation (scalar first), hand-built frame matrices and exact linear algebra.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import (
    assert_quaternion_equal,
    block_diag,
    left_matrix_by_hand,
    random_quaternions,
    random_spd,
    random_states,
    rot2,
    rotation,
    wrap,
    wxyz,
)
from scipy.spatial.transform import Rotation

from teleassist.spaces import PLANAR, POSE, Part, StateSpace, euclidean, space_from_name, wrap_angle

EUC4 = euclidean(4)
SPACES = {"planar": PLANAR, "pose": POSE, "euclidean-4": EUC4}


def log_by_hand(space_name: str, base: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Tangent coordinates of ``x`` at ``base`` (one pair), from the conventions, with scipy for S^3."""
    if space_name == "planar":
        d = x - base
        return np.array([d[0], d[1], np.angle(np.exp(1j * d[2]))])
    if space_name == "pose":
        return np.concatenate((x[:3] - base[:3], (rotation(base[3:]).inv() * rotation(x[3:])).as_rotvec()))
    return x - base


def small_tangent(rng: np.random.Generator, space, n: int, scale: float = 1.0) -> np.ndarray:
    """Tangent vectors inside the injectivity radius (|angle| < pi, |rotvec| < pi)."""
    v = rng.normal(size=(n, space.n_tangent)) * scale
    if space is PLANAR:
        v[:, 2] = rng.uniform(-3.0, 3.0, size=n)
    if space is POSE:
        r = v[:, 3:]
        norms = np.linalg.norm(r, axis=1, keepdims=True)
        v[:, 3:] = r / norms * rng.uniform(0.0, 3.1, size=(n, 1))
    return v


# ---- layout --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("space", "n_ambient", "n_tangent"),
    [
        (PLANAR, 3, 3),  # R^2 x S^1
        (POSE, 7, 6),  # R^3 x S^3
        (EUC4, 4, 4),  # R^4 as four 1-D parts
    ],
)
def test_sizes(space, n_ambient, n_tangent):
    assert space.n_ambient == n_ambient
    assert space.n_tangent == n_tangent
    assert space_from_name(space.name) == space


def test_indices_and_subspace():
    np.testing.assert_array_equal(POSE.ambient_indices(["orientation", "position"]), [3, 4, 5, 6, 0, 1, 2])
    np.testing.assert_array_equal(POSE.tangent_indices(["orientation"]), [3, 4, 5])
    sub = POSE.subspace(["orientation"])
    assert (sub.n_ambient, sub.n_tangent) == (4, 3)
    assert StateSpace.from_dict(POSE.to_dict()) == POSE


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: POSE.ambient_slice("angle"), r"state space 'pose' has no part 'angle'; its parts are"),  # no part
        (lambda: POSE.subspace([]), r"sub-space parts must be distinct and non-empty"),  # empty
        (lambda: POSE.subspace(["position", "position"]), r"sub-space parts must be distinct"),  # repeated
        (lambda: euclidean(0), r"n_features must be >= 1, got 0"),  # empty Euclidean space
        (lambda: space_from_name("spherical"), r"unknown state space 'spherical'"),  # unknown name
        (lambda: space_from_name("euclidean-x"), r"unknown state space 'euclidean-x'"),  # malformed dimension
        (
            lambda: StateSpace.from_dict({"name": "s", "parts": [{"name": "a", "kind": "S2", "size": 1}]}),
            r"invalid state-space part",
        ),  # unknown kind
        (
            lambda: StateSpace.from_dict({"name": "s", "parts": [{"name": "a", "kind": "S1", "size": 2}]}),
            r"invalid state-space part",
        ),  # S^1 of size 2
    ],
)
def test_layout_errors(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ---- log / exp -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", list(SPACES))
def test_log_against_hand_reference(rng, name):
    space = SPACES[name]
    base = random_states(rng, name, 40)
    X = random_states(rng, name, 40)
    got = space.log(base, X)
    expected = np.stack([log_by_hand(name, b, x) for b, x in zip(base, X, strict=True)])
    np.testing.assert_allclose(got, expected, atol=1e-12)


@pytest.mark.parametrize("name", list(SPACES))
def test_exp_inverts_log_and_log_inverts_exp(rng, name):
    space = SPACES[name]
    base = random_states(rng, name, 50)
    v = small_tangent(rng, space, 50)
    x = space.exp(base, v)
    np.testing.assert_allclose(space.log(base, x), v, atol=1e-11)
    X = random_states(rng, name, 50)
    back = space.exp(base, space.log(base, X))
    if name == "pose":
        np.testing.assert_allclose(back[:, :3], X[:, :3], atol=1e-12)
        assert_quaternion_equal(back[:, 3:], X[:, 3:], atol=1e-12)
        assert np.all(back[:, 3] >= 0.0)  # exp returns canonical quaternions
    else:
        np.testing.assert_allclose(
            back, X if name != "planar" else np.column_stack((X[:, :2], wrap(X[:, 2]))), atol=1e-12
        )


def test_pose_log_is_body_frame_and_sign_aware(rng):
    base = random_states(rng, "pose", 10)
    X = random_states(rng, "pose", 10)
    flipped = X.copy()
    flipped[:, 3:] *= -1.0
    np.testing.assert_allclose(POSE.log(base, flipped), POSE.log(base, X), atol=1e-15)
    base_flipped = base.copy()
    base_flipped[:, 3:] *= -1.0
    np.testing.assert_allclose(POSE.log(base_flipped, X), POSE.log(base, X), atol=1e-15)
    # body frame: x = base * Exp(v), not Exp(v) * base
    v = np.array([0.0, 0.0, 0.0, 0.3, 0.0, 0.0])
    x = POSE.exp(base[0], v)
    assert_quaternion_equal(x[3:], wxyz(rotation(base[0, 3:]) * Rotation.from_rotvec([0.3, 0, 0])), atol=1e-15)


@pytest.mark.parametrize(
    ("base_angle", "x_angle", "expected"),
    [
        (np.pi - 0.01, -np.pi + 0.02, 0.03),  # crossing +pi upwards
        (-np.pi + 0.01, np.pi - 0.02, -0.03),  # crossing -pi downwards
        (3.0, -3.0, 2 * np.pi - 6.0),  # both near the cut, short way across
        (0.0, np.pi, -np.pi),  # exactly opposite: [-pi, pi) picks -pi
        (0.5, 0.5 + 4 * np.pi, 0.0),  # several turns
    ],
)
def test_angle_wrap_near_pi(base_angle, x_angle, expected):
    got = PLANAR.log([0.0, 0.0, base_angle], [0.0, 0.0, x_angle])
    np.testing.assert_allclose(got, [0.0, 0.0, expected], atol=1e-12)
    back = PLANAR.exp([0.0, 0.0, base_angle], got)
    np.testing.assert_allclose(np.cos(back[2] - x_angle), 1.0, atol=1e-15)
    assert -np.pi <= back[2] < np.pi


def test_wrap_angle_range():
    a = np.array([-np.pi, np.pi, 3 * np.pi, -3 * np.pi - 1e-3, 0.0, 7.0])
    got = wrap_angle(a)
    assert np.all((got >= -np.pi) & (got < np.pi))
    np.testing.assert_allclose(np.exp(1j * got), np.exp(1j * a), atol=1e-14)
    np.testing.assert_allclose(got, wrap(a), atol=1e-15)


@pytest.mark.parametrize("name", list(SPACES))
def test_log_many_equals_log_broadcast(rng, name):
    space = SPACES[name]
    bases = random_states(rng, name, 2 * 3).reshape(2, 3, -1)  # (n_frames, n_components, n_ambient)
    X = random_states(rng, name, 2 * 11).reshape(2, 11, -1)  # (n_frames, n_samples, n_ambient)
    got = space.log_many(bases, X)
    assert got.shape == (2, 3, space.n_tangent, 11)
    expected = space.log(bases[:, :, None, :], X[:, None, :, :])  # (2, 3, 11, n_tangent)
    np.testing.assert_allclose(got, np.swapaxes(expected, -1, -2), atol=1e-13)
    # also without leading axes
    np.testing.assert_allclose(space.log_many(bases[0], X[0]), got[0], atol=1e-13)


@pytest.mark.parametrize(
    "sign_pattern",
    [
        "positive",  # canonical samples
        "alternating",  # every other sample stored as -q
    ],
)
def test_log_many_pose_is_sign_aware(rng, sign_pattern):
    bases = random_states(rng, "pose", 3)
    X = random_states(rng, "pose", 12)
    Y = X.copy()
    if sign_pattern == "alternating":
        Y[::2, 3:] *= -1.0
    np.testing.assert_allclose(POSE.log_many(bases, Y), POSE.log_many(bases, X), atol=1e-15)


# ---- transport -------------------------------------------------------------------------------------------------
def test_transport_blocks(rng):
    v = small_tangent(rng, POSE, 1)[0]
    J = POSE.transport(v)
    Jout = POSE.transport_out(v)
    np.testing.assert_allclose(J[:3, :3], np.eye(3), atol=0)
    np.testing.assert_allclose(J[:3, 3:], 0.0, atol=0)
    np.testing.assert_allclose(J @ Jout, np.eye(6), atol=1e-12)
    np.testing.assert_allclose(PLANAR.transport(np.ones((5, 3))), np.broadcast_to(np.eye(3), (5, 3, 3)), atol=0)


def test_transport_carries_perturbations(rng):
    """A tangent perturbation d at exp(mu, v) is ``J d`` at mu, to first order (checked with scipy)."""
    mu = random_states(rng, "pose")
    v = np.array([0.1, -0.2, 0.3, 0.4, -0.9, 0.6])
    d = 1e-6 * rng.normal(size=6)
    J = POSE.transport(v)
    y = POSE.exp(mu, v)
    moved = POSE.exp(y, d)
    np.testing.assert_allclose(POSE.log(mu, moved) - v, J @ d, atol=1e-11)


# ---- task frames, eq. (1) ------------------------------------------------------------------------------------
def frame_by_hand(name: str, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    if name == "planar":
        return block_diag(rot2(pose[2]), 1.0), pose.copy()
    if name == "pose":
        R = rotation(pose[3:]).as_matrix()
        return block_diag(R, left_matrix_by_hand(pose[3:])), np.concatenate((pose[:3], np.zeros(4)))
    return np.eye(len(pose)), pose.copy()


def to_local_by_hand(name: str, x: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Eq. (1) from hand-built A, b, then wrap / canonicalise; orientation cross-checked against scipy."""
    A, b = frame_by_hand(name, pose)
    local = np.linalg.solve(A, x - b)
    if name == "planar":
        local[2] = wrap(local[2])
    if name == "pose":
        expected_q = wxyz(rotation(pose[3:]).inv() * rotation(x[3:]))
        assert_quaternion_equal(local[3:], expected_q, atol=1e-12)
        np.testing.assert_allclose(local[:3], rotation(pose[3:]).inv().apply(x[:3] - pose[:3]), atol=1e-12)
        local[3:] *= np.sign(local[3]) if local[3] != 0 else 1.0
    return local


@pytest.mark.parametrize("name", list(SPACES))
def test_frame_from_pose_against_hand_built(rng, name):
    space = SPACES[name]
    poses = random_states(rng, name, 4)
    A, b = space.frame_from_pose(poses)
    assert A.shape == (4, space.n_ambient, space.n_ambient)
    for j in range(4):
        A_ref, b_ref = frame_by_hand(name, poses[j])
        np.testing.assert_allclose(A[j], A_ref, atol=1e-15)
        np.testing.assert_allclose(b[j], b_ref, atol=0)


@pytest.mark.parametrize("name", list(SPACES))
def test_to_local_from_local_round_trip_and_eq1(rng, name):
    space = SPACES[name]
    pose = random_states(rng, name)
    X = random_states(rng, name, 25)
    A, b = space.frame_from_pose(pose)
    local = space.to_local(X, A, b)
    expected = np.stack([to_local_by_hand(name, x, pose) for x in X])
    np.testing.assert_allclose(local, expected, atol=1e-12)
    back = space.from_local(local, A, b)
    if name == "pose":
        np.testing.assert_allclose(back[:, :3], X[:, :3], atol=1e-12)
        assert_quaternion_equal(back[:, 3:], X[:, 3:], atol=1e-12)
    elif name == "planar":
        np.testing.assert_allclose(back, np.column_stack((X[:, :2], wrap(X[:, 2]))), atol=1e-12)
    else:
        np.testing.assert_allclose(back, X, atol=1e-12)


def test_surface_whose_perpendicular_is_near_pi(rng):
    """A line whose perpendicular points at ~pi in the world: the world angles straddle the cut."""
    frame = np.array([0.3, -0.2, -np.pi / 2 - 0.01])  # local -pi/2 maps to pi - 0.01 in the world
    A, b = PLANAR.frame_from_pose(frame)
    n = 200
    local = np.column_stack((rng.uniform(-1, 1, n), rng.uniform(0, 0.1, n), -np.pi / 2 + 0.05 * rng.normal(size=n)))
    world = PLANAR.from_local(local, A, b)
    assert np.any(world[:, 2] > 3.0) and np.any(world[:, 2] < -3.0)  # the data really straddles +-pi
    np.testing.assert_allclose(PLANAR.to_local(world, A, b), local, atol=1e-12)
    mean = PLANAR.mean(world)
    circular = np.angle(np.mean(np.exp(1j * world[:, 2])))
    assert abs(np.angle(np.exp(1j * (mean[2] - circular)))) < 1e-4
    assert abs(np.angle(np.exp(1j * (mean[2] - (np.pi - 0.01))))) < 0.02  # not ~0, the naive mean
    assert abs(np.mean(world[:, 2])) < 1.5  # the trap this test guards against


# ---- the frame's action on tangent vectors -------------------------------------------------------------------
@pytest.mark.parametrize(
    "name",
    [
        "planar",  # blkdiag(R(angle), 1)
        "pose",  # blkdiag(R(q), I3)
        "euclidean-4",  # identity: a Euclidean frame only translates
    ],
)
def test_tangent_frame_matrix_is_exact_on_log(rng, name):
    """log_{A mu + b}(A x + b) = T log_mu(x): a frame acts linearly on tangent vectors, as blkdiag(R, I)."""
    space = SPACES[name]
    pose = random_states(rng, name)
    A, b = space.frame_from_pose(pose)
    T = space.tangent_frame_matrix(A)
    if name == "planar":
        np.testing.assert_allclose(T, block_diag(rot2(pose[2]), 1.0), atol=1e-15)
    elif name == "pose":
        np.testing.assert_allclose(T, block_diag(rotation(pose[3:]).as_matrix(), np.eye(3)), atol=1e-15)
    else:
        np.testing.assert_allclose(T, np.eye(4), atol=0)
    mu = random_states(rng, name)
    X = space.exp(mu, small_tangent(rng, space, 30, scale=0.5))
    got = space.log(space.from_local(mu, A, b), space.from_local(X, A, b))
    np.testing.assert_allclose(got, space.log(mu, X) @ T.T, atol=1e-11)


@pytest.mark.parametrize(
    "name",
    [
        "planar",  # position covariance rotated, angle variance unchanged
        "pose",  # position covariance rotated, orientation covariance unchanged (body-frame tangent)
    ],
)
def test_covariance_mapped_by_tangent_frame_matrix_monte_carlo(rng, name):
    """A local covariance S maps to T S T^T: compare with the sample covariance of transformed samples."""
    space = SPACES[name]
    mu_local = random_states(rng, name)
    S = random_spd(rng, space.n_tangent, min_eigenvalue=1e-3, max_eigenvalue=0.05)
    e = rng.multivariate_normal(np.zeros(space.n_tangent), S, size=20000)
    X_local = space.exp(mu_local, e)
    pose = random_states(rng, name)
    A, b = space.frame_from_pose(pose)
    T = space.tangent_frame_matrix(A)
    mu_world = space.from_local(mu_local, A, b)
    r_world = space.log(mu_world, space.from_local(X_local, A, b))
    empirical = r_world.T @ r_world / len(r_world)
    # Exact identity for the samples drawn ...
    np.testing.assert_allclose(empirical, T @ (e.T @ e / len(e)) @ T.T, atol=1e-12)
    # ... and agreement with the population covariance within the Monte Carlo error (~ S / sqrt(n)).
    np.testing.assert_allclose(empirical, T @ S @ T.T, atol=5 * 0.05 / np.sqrt(20000))


# ---- means ---------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("spread", "tol"),
    [
        (0.01, 1e-6),  # tight: Karcher and chordal means agree to O(spread^3)
        (0.05, 5e-5),  # small spread
    ],
)
def test_pose_mean_against_scipy_rotation_mean(rng, spread, tol):
    n = 300
    true = random_quaternions(rng)
    R = rotation(true) * Rotation.from_rotvec(spread * rng.normal(size=(n, 3)))
    X = np.column_stack((rng.normal(size=(n, 3)), wxyz(R) * rng.choice([-1.0, 1.0], size=(n, 1))))
    m = POSE.mean(X)
    np.testing.assert_allclose(m[:3], X[:, :3].mean(axis=0), atol=1e-14)
    assert (rotation(m[3:]).inv() * R.mean()).magnitude() < tol
    # Karcher property, checked with scipy: the body-frame residuals average to zero at the mean.
    np.testing.assert_allclose((rotation(m[3:]).inv() * R).as_rotvec().mean(axis=0), 0.0, atol=1e-10)


def test_weighted_pose_mean_karcher_property(rng):
    n = 50
    R = Rotation.from_rotvec(0.4 * rng.normal(size=(n, 3)))
    X = np.column_stack((rng.normal(size=(n, 3)), wxyz(R)))
    w = rng.uniform(0.0, 1.0, size=n)
    m = POSE.mean(X, w, n_iter=50)
    np.testing.assert_allclose(m[:3], w @ X[:, :3] / w.sum(), atol=1e-14)
    np.testing.assert_allclose(w @ (rotation(m[3:]).inv() * R).as_rotvec() / w.sum(), 0.0, atol=1e-8)


def test_pose_mean_tol_is_a_step_length(rng):
    n = 50
    R = Rotation.from_rotvec(0.4 * rng.normal(size=(n, 3)))
    X = np.column_stack((rng.normal(size=(n, 3)), wxyz(R)))
    w = rng.uniform(0.0, 1.0, size=n)
    m = POSE.mean(X, w, n_iter=50, tol=1e-12)
    np.testing.assert_allclose(w @ (rotation(m[3:]).inv() * R).as_rotvec() / w.sum(), 0.0, atol=1e-11)


def test_euclidean_mean_is_arithmetic(rng):
    X = rng.normal(size=(40, 4)) + 10.0
    w = rng.uniform(size=40)
    np.testing.assert_allclose(EUC4.mean(X), X.mean(axis=0), rtol=1e-15)
    np.testing.assert_allclose(EUC4.mean(X, w), np.average(X, axis=0, weights=w), rtol=1e-14)


def test_planar_mean_across_the_cut(rng):
    angles = np.pi - 0.05 + 0.1 * rng.normal(size=100)
    X = np.column_stack((rng.normal(size=(100, 2)), wrap(angles)))
    m = PLANAR.mean(X)
    # Karcher on S^1: wrapped residuals average to zero; close to the unwrapped arithmetic mean
    np.testing.assert_allclose(np.mean(wrap(X[:, 2] - m[2])), 0.0, atol=1e-12)
    np.testing.assert_allclose(wrap(m[2] - angles.mean()), 0.0, atol=1e-12)


# ---- validation ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("space", "X", "match"),
    [
        (POSE, np.zeros((5, 6)), r"X: expected shape \(n_samples, 7\) for state space 'pose', got \(5, 6\)"),  # D
        (POSE, np.zeros(7), r"expected shape \(n_samples, 7\).*got \(7,\)"),  # a single 1-D state
        (PLANAR, np.zeros((2, 3, 3)), r"expected shape \(n_samples, 3\).*got \(2, 3, 3\)"),  # 3-D
        (PLANAR, [[0.0, np.nan, 0.0]], r"X: contains NaN or infinite values"),  # NaN
        (EUC4, [[0.0, 0.0, np.inf, 0.0]], r"contains NaN or infinite values"),  # inf
        (
            POSE,
            [[0, 0, 0, 1.01, 0, 0, 0]],
            r"part 'orientation' must hold unit quaternions.*largest norm error is 0\.01 \(tolerance",
        ),  # norm 1.01: not a unit quaternion
        (POSE, [[0, 0, 0, 0, 0, 0, 0]], r"must hold unit quaternions \(w, x, y, z\)"),  # zero quaternion
    ],
)
def test_check_states_errors(space, X, match):
    with pytest.raises(ValueError, match=match):
        space.check_states(X)


def test_check_states_names_the_array():
    with pytest.raises(ValueError, match=r"^demos: contains NaN"):
        PLANAR.check_states([[0.0, 0.0, np.nan]], what="demos")


def test_check_states_canonicalises(rng):
    X = random_states(rng, "pose", 20)
    X[:, 3:] *= 1.0 + 1e-5  # slightly off unit norm, within tolerance
    out = POSE.check_states(X)
    assert np.all(out[:, 3] >= 0.0)
    np.testing.assert_allclose(np.linalg.norm(out[:, 3:], axis=1), 1.0, atol=1e-15)
    assert_quaternion_equal(out[:, 3:], X[:, 3:] / (1.0 + 1e-5), atol=1e-15)
    P = PLANAR.check_states([[0.0, 0.0, 4.0]])
    np.testing.assert_allclose(P, [[0.0, 0.0, 4.0 - 2 * np.pi]], atol=1e-15)


def test_custom_space_with_extra_euclidean_part(rng):
    """A part that is not the position is translated by a frame, not rotated."""
    space = StateSpace("tool", (Part("position", "R", 3), Part("orientation", "S3"), Part("gripper", "R", 1)))
    pose = np.concatenate((random_states(rng, "pose"), [0.02]))
    A, b = space.frame_from_pose(pose)
    R = rotation(pose[3:7]).as_matrix()
    np.testing.assert_allclose(A, block_diag(R, left_matrix_by_hand(pose[3:7]), 1.0), atol=1e-15)
    np.testing.assert_allclose(b, np.concatenate((pose[:3], np.zeros(4), [0.02])), atol=0)
