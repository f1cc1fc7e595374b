"""Tests of teleassist.quaternion against scipy's Rotation, pytransform3d and finite differences, and of its compiled
twins (teleassist._rotation_kernels) against it."""

from __future__ import annotations

import numpy as np
import pytest
import pytransform3d.rotations as pr
from helpers import assert_quaternion_equal, random_quaternions, rotation, wxyz
from scipy.spatial.transform import Rotation, Slerp

from teleassist import _rotation_kernels as _r
from teleassist import quaternion as quat
from teleassist.spaces import wrap_angle

AXIS = np.array([2.0, -1.0, 2.0]) / 3.0  # a unit axis not aligned with any coordinate axis

# Rotation vectors covering the branches of the closed forms and their series expansions.
ROTVEC_CASES = [
    np.zeros(3),  # identity
    1e-12 * AXIS,  # far below the series threshold
    5e-9 * AXIS,  # just below the 1e-8 series threshold of from_rotvec / to_rotvec
    2e-8 * AXIS,  # just above it
    1e-4 * AXIS,  # the 1e-4 threshold of the Jacobians' series
    0.3 * AXIS,  # generic small rotation
    2.5 * AXIS,  # generic large rotation
    (np.pi - 1e-6) * AXIS,  # near pi
    (np.pi - 1e-10) * AXIS,  # very near pi: scalar part ~ 5e-11
    np.array([np.pi, 0.0, 0.0]),  # exactly pi about x (scalar part 6e-17)
]
ROTVEC_IDS = ["zero", "1e-12", "5e-9", "2e-8", "1e-4", "0.3", "2.5", "pi-1e-6", "pi-1e-10", "pi-x"]


# ---- conversions at the edges --------------------------------------------------------------------------------
def test_wxyz_xyzw_against_scipy_scalar_first(rng):
    r = Rotation.random(20, random_state=1)
    q_xyzw = r.as_quat()  # scipy's default order is scalar last
    np.testing.assert_array_equal(quat.wxyz_from_xyzw(q_xyzw), r.as_quat(scalar_first=True))
    np.testing.assert_array_equal(quat.xyzw_from_wxyz(r.as_quat(scalar_first=True)), q_xyzw)
    np.testing.assert_array_equal(pr.quaternion_wxyz_from_xyzw(q_xyzw[0]), quat.wxyz_from_xyzw(q_xyzw[0]))


# ---- product, conjugate, matrices ----------------------------------------------------------------------------
@pytest.mark.parametrize(
    "case",
    [
        "random",  # two batches of uniform rotations
        "negated",  # second factor is -q: the product flips sign only
        "inverse",  # q * conj(q) = identity
        "near-pi",  # both factors rotate by almost pi
    ],
)
def test_multiply_against_scipy_and_pytransform3d(rng, case):
    q1 = random_quaternions(rng, 50)
    q2 = random_quaternions(rng, 50)
    if case == "negated":
        q2 = -q1
    elif case == "inverse":
        q2 = quat.conjugate(q1)
    elif case == "near-pi":
        axes = rng.normal(size=(2, 50, 3))
        axes /= np.linalg.norm(axes, axis=-1, keepdims=True)
        q1 = wxyz(Rotation.from_rotvec((np.pi - 1e-7) * axes[0]))
        q2 = wxyz(Rotation.from_rotvec((np.pi - 1e-7) * axes[1]))
    got = quat.multiply(q1, q2)
    assert_quaternion_equal(got, wxyz(rotation(q1) * rotation(q2)), atol=1e-14)
    # pytransform3d's Hamilton product is exact and sign-preserving: no sign freedom allowed here.
    expected = np.stack([pr.concatenate_quaternions(a, b) for a, b in zip(q1, q2, strict=True)])
    np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15)


def test_multiply_broadcasts(rng):
    q1 = random_quaternions(rng, 6).reshape(2, 3, 4)
    q2 = random_quaternions(rng)
    got = quat.multiply(q1, q2)
    assert got.shape == (2, 3, 4)
    np.testing.assert_allclose(got[1, 2], quat.multiply(q1[1, 2], q2), atol=1e-15)


def test_conjugate_is_inverse_and_does_not_alias(rng):
    q = random_quaternions(rng, 10)
    q_copy = q.copy()
    c = quat.conjugate(q)
    np.testing.assert_array_equal(q, q_copy)  # input untouched
    assert_quaternion_equal(quat.multiply(q, c), np.tile([1.0, 0, 0, 0], (10, 1)), atol=1e-15)
    assert_quaternion_equal(c, wxyz(rotation(q).inv()), atol=1e-15)


def test_left_matrix_is_left_multiplication_and_orthogonal(rng):
    q = random_quaternions(rng, 8)
    e = random_quaternions(rng, 8)
    E = quat.left_matrix(q)
    assert E.shape == (8, 4, 4)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", E, e), quat.multiply(q, e), atol=1e-15)
    np.testing.assert_allclose(E @ np.swapaxes(E, -1, -2), np.broadcast_to(np.eye(4), E.shape), atol=1e-15)
    np.testing.assert_allclose(quat.left_matrix(quat.conjugate(q)), np.swapaxes(E, -1, -2), atol=0)


def test_matrix_from_quaternion_against_scipy(rng):
    q = random_quaternions(rng, 100)
    R = quat.matrix_from_quaternion(q)
    np.testing.assert_allclose(R, rotation(q).as_matrix(), atol=1e-15)
    np.testing.assert_allclose(quat.matrix_from_quaternion(-q), R, atol=0)  # q and -q: one rotation
    v = rng.normal(size=3)
    np.testing.assert_allclose(R[0] @ v, pr.q_prod_vector(q[0], v), atol=1e-14)  # v_parent = R(q) v_body


@pytest.mark.parametrize(
    "rotvec",
    [
        np.zeros(3),  # identity: trace pivot
        np.array([np.pi, 0.0, 0.0]),  # pi about x: the x pivot
        np.array([0.0, np.pi, 0.0]),  # pi about y: the y pivot
        np.array([0.0, 0.0, np.pi]),  # pi about z: the z pivot
        (np.pi - 1e-9) * AXIS,  # near pi about an oblique axis
        np.pi / np.sqrt(2.0) * np.array([1.0, 1.0, 0.0]),  # pi about the xy diagonal: tied pivots
        0.5 * AXIS,  # generic
    ],
)
def test_quaternion_from_matrix_special_cases(rotvec):
    r = Rotation.from_rotvec(rotvec)
    q = quat.quaternion_from_matrix(r.as_matrix())
    assert q[0] >= 0.0
    assert_quaternion_equal(q, wxyz(r), atol=1e-15)


def test_quaternion_from_matrix_random_batch_is_canonical(rng):
    r = Rotation.random(2000, random_state=7)
    q = quat.quaternion_from_matrix(r.as_matrix().reshape(40, 50, 3, 3))
    assert q.shape == (40, 50, 4)
    assert np.all(q[..., 0] >= 0.0)
    assert_quaternion_equal(q.reshape(-1, 4), wxyz(r), atol=1e-15)


def test_normalize_and_canonical(rng):
    q = 3.0 * random_quaternions(rng, 5)
    np.testing.assert_allclose(np.linalg.norm(quat.normalize(q), axis=1), 1.0, atol=1e-15)
    c = quat.canonical(-np.abs(q))
    assert np.all(c[:, 0] >= 0)
    np.testing.assert_array_equal(c, np.abs(q))
    with pytest.raises(ValueError, match="cannot normalise a zero quaternion"):
        quat.normalize([[1.0, 0, 0, 0], [0.0, 0, 0, 0]])


def test_skew_is_cross_product(rng):
    v, u = rng.normal(size=(2, 5, 3))
    np.testing.assert_allclose(np.einsum("nij,nj->ni", quat.skew(v), u), np.cross(v, u), atol=1e-15)


# ---- exponential and logarithmic maps ------------------------------------------------------------------------
@pytest.mark.parametrize("rotvec", ROTVEC_CASES, ids=ROTVEC_IDS)
def test_from_rotvec_against_scipy(rotvec):
    q = quat.from_rotvec(rotvec)
    np.testing.assert_allclose(np.linalg.norm(q), 1.0, atol=1e-15)
    # For angles <= pi both use the scalar-non-negative representative: compare exactly, not up to sign.
    np.testing.assert_allclose(q, wxyz(Rotation.from_rotvec(rotvec)), rtol=0, atol=1e-15)
    assert_quaternion_equal(q, pr.quaternion_from_compact_axis_angle(rotvec), atol=1e-15)


@pytest.mark.parametrize("rotvec", ROTVEC_CASES, ids=ROTVEC_IDS)
@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["q", "-q"])  # both signs give one rotation vector
def test_to_rotvec_against_scipy_sign_aware(rotvec, sign):
    q = sign * wxyz(Rotation.from_rotvec(rotvec))
    got = quat.to_rotvec(q)
    if np.linalg.norm(rotvec) > np.pi - 1e-9:
        # At (almost) pi, v and -v are one rotation and the rounding of w decides the sign: compare rotations.
        np.testing.assert_allclose(np.linalg.norm(got), np.linalg.norm(rotvec), rtol=1e-14)
        assert_quaternion_equal(wxyz(Rotation.from_rotvec(got)), q, atol=1e-15)
    else:
        np.testing.assert_allclose(got, rotvec, rtol=1e-13, atol=1e-300)
        np.testing.assert_allclose(got, Rotation.from_quat(q, scalar_first=True).as_rotvec(), rtol=1e-13, atol=1e-300)


def test_to_rotvec_relative_accuracy_at_tiny_angles():
    """atan2 keeps full relative accuracy where arccos(w) would return 0 for 1e-9 rad."""
    for angle in (1e-15, 1e-11, 3e-9, 1e-7):
        v = angle * AXIS
        np.testing.assert_allclose(quat.to_rotvec(quat.from_rotvec(v)), v, rtol=1e-15)


def test_to_rotvec_q_and_minus_q_batch(rng):
    q = random_quaternions(rng, 500)
    np.testing.assert_allclose(quat.to_rotvec(q), quat.to_rotvec(-q), atol=0)
    v = quat.to_rotvec(q)
    assert np.all(np.linalg.norm(v, axis=1) <= np.pi + 1e-15)
    np.testing.assert_allclose(v, rotation(q).as_rotvec(), atol=1e-13)
    np.testing.assert_allclose(v, np.stack([pr.compact_axis_angle_from_quaternion(x) for x in q]), atol=1e-13)


def test_rotvec_rows_equals_to_rotvec(rng):
    q = random_quaternions(rng, 30).reshape(2, 15, 4)
    q[0, 0] = [1.0, 0, 0, 0]  # identity
    q[0, 1] = [-1.0, 1e-10, 0, 0]  # tiny angle stored with a negative scalar
    rows = np.moveaxis(q, -1, -2)  # (2, 4, 15)
    got = quat.rotvec_rows(rows[:, 0, :], rows[:, 1:, :])
    np.testing.assert_allclose(np.moveaxis(got, -1, -2), quat.to_rotvec(q), rtol=1e-15, atol=0)


@pytest.mark.parametrize(
    "angle",
    [
        0.0,  # identical rotations
        1e-9,  # tiny: arccos(|w|) would lose it entirely
        1.0,  # generic
        np.pi - 1e-8,  # almost opposite
    ],
)
def test_angle_between_against_scipy(rng, angle):
    q1 = random_quaternions(rng, 20)
    axes = rng.normal(size=(20, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    q2 = wxyz(rotation(q1) * Rotation.from_rotvec(angle * axes)) * rng.choice([-1.0, 1.0], size=(20, 1))
    got = quat.angle_between(q1, q2)
    np.testing.assert_allclose(got, angle, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(got, (rotation(q1).inv() * rotation(q2)).magnitude(), rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(quat.angle_between(q1, -q2), got, atol=0)


# ---- Jacobians -------------------------------------------------------------------------------------------------
JACOBIAN_ANGLES = [
    0.0,  # identity: the series branch at zero
    1e-6,  # inside the series branch
    0.99e-4,  # just below the 1e-4 switch
    1.01e-4,  # just above it: the closed form with cancellation
    1e-2,  # small
    0.7,  # generic
    2.0,  # large
    3.0,  # near pi
    np.pi - 1e-4,  # very near pi: sin(theta) small in the inverse
]


def _log_scipy(r: Rotation) -> np.ndarray:
    return r.as_rotvec()


@pytest.mark.parametrize("angle", JACOBIAN_ANGLES)
def test_right_jacobian_finite_differences(angle):
    """``Exp(v + d) = Exp(v) Exp(J_r(v) d)`` to first order, with Exp/Log from scipy (central differences)."""
    v = angle * AXIS
    J = quat.right_jacobian(v)
    h = 1e-6
    numeric = np.empty((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        base_inv = Rotation.from_rotvec(v).inv()
        plus = _log_scipy(base_inv * Rotation.from_rotvec(v + d))
        minus = _log_scipy(base_inv * Rotation.from_rotvec(v - d))
        numeric[:, i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(J, numeric, atol=1e-8)
    # pytransform3d's left Jacobian: J_l(v) = J_r(-v) = J_r(v)^T
    np.testing.assert_allclose(J, pr.left_jacobian_SO3(-v), atol=1e-13)
    np.testing.assert_allclose(J, pr.left_jacobian_SO3(v).T, atol=1e-13)


@pytest.mark.parametrize("angle", JACOBIAN_ANGLES)
def test_right_jacobian_inverse_finite_differences(angle):
    """``Exp(v) Exp(d) = Exp(v + J_r(v)^{-1} d)`` to first order, with Exp/Log from scipy."""
    v = angle * AXIS
    Jinv = quat.right_jacobian_inverse(v)
    h = 1e-6
    numeric = np.empty((3, 3))
    for i in range(3):
        d = np.zeros(3)
        d[i] = h
        plus = _log_scipy(Rotation.from_rotvec(v) * Rotation.from_rotvec(d))
        minus = _log_scipy(Rotation.from_rotvec(v) * Rotation.from_rotvec(-d))
        numeric[:, i] = (plus - minus) / (2 * h)
    np.testing.assert_allclose(Jinv, numeric, atol=1e-7)
    np.testing.assert_allclose(Jinv @ quat.right_jacobian(v), np.eye(3), atol=1e-12)
    np.testing.assert_allclose(Jinv, pr.left_jacobian_SO3_inv(-v), atol=1e-12)


def test_jacobians_broadcast(rng):
    v = rng.normal(size=(4, 5, 3))
    J = quat.right_jacobian(v)
    Jinv = quat.right_jacobian_inverse(v)
    assert J.shape == Jinv.shape == (4, 5, 3, 3)
    np.testing.assert_allclose(J[2, 3], quat.right_jacobian(v[2, 3]), atol=0)
    np.testing.assert_allclose(Jinv @ J, np.broadcast_to(np.eye(3), J.shape), atol=1e-12)


# ---- Markley mean ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "spread",
    [
        0.01,  # tight cluster
        0.2,  # moderate spread
    ],
)
def test_markley_mean_with_random_signs(rng, spread):
    n = 200
    true = random_quaternions(rng)
    samples = wxyz(rotation(true) * Rotation.from_rotvec(spread * rng.normal(size=(n, 3))))
    signs = rng.permutation(np.repeat([-1.0, 1.0], n // 2))[:, None]  # half the samples stored as -q
    flipped = signs * samples
    got = quat.mean(flipped)
    assert got[0] >= 0.0
    assert_quaternion_equal(got, quat.mean(samples), atol=1e-12)  # sign-invariant
    # scipy's Rotation.mean is the same chordal L2 mean.
    assert_quaternion_equal(got, wxyz(rotation(flipped).mean()), atol=1e-10)
    assert quat.angle_between(got, true) < 4 * spread / np.sqrt(n) + 1e-9
    # The documented trap: averaging components without sign care lands far from the truth (the +q and -q
    # halves cancel and what is left is a tangent direction, ~90 degrees away in S^3, ~180 as a rotation).
    naive = flipped.mean(axis=0)
    naive /= np.linalg.norm(naive)
    assert (rotation(naive).inv() * rotation(true)).magnitude() > 2.0


def test_markley_mean_weighted_against_scipy(rng):
    q = wxyz(Rotation.from_rotvec(0.4 * rng.normal(size=(30, 3)))) * rng.choice([-1.0, 1.0], size=(30, 1))
    w = rng.uniform(0.1, 2.0, size=30)
    assert_quaternion_equal(quat.mean(q, w), wxyz(rotation(q).mean(weights=w)), atol=1e-10)
    # weights are relative: scaling them changes nothing
    assert_quaternion_equal(quat.mean(q, 7.0 * w), quat.mean(q, w), atol=1e-12)


def test_markley_mean_of_two_is_the_slerp_midpoint(rng):
    q1 = random_quaternions(rng)
    q2 = wxyz(rotation(q1) * Rotation.from_rotvec([0.0, 1.2, 0.0]))
    mid = wxyz(Slerp([0.0, 1.0], rotation(np.stack([q1, q2])))([0.5])[0])
    assert_quaternion_equal(quat.mean(np.stack([q1, -q2])), mid, atol=1e-12)


# ---- the compiled twins (teleassist._rotation_kernels) -------------------------------------------------------
@pytest.mark.parametrize("rotvec", ROTVEC_CASES, ids=ROTVEC_IDS)
@pytest.mark.parametrize("sign", [1.0, -1.0], ids=["q", "-q"])
def test_compiled_rotation_maths_equal_quaternion_py(rotvec, sign, rng):
    base = quat.from_rotvec(rng.normal(size=3))
    q = sign * quat.multiply(base, quat.from_rotvec(rotvec))
    got = np.empty(3)
    _r.log_into(base, q, got)
    np.testing.assert_allclose(got, quat.to_rotvec(quat.multiply(quat.conjugate(base), q)), rtol=1e-12, atol=1e-15)
    e, m = np.empty(4), np.empty(4)
    _r.exp_into(rotvec, e)
    np.testing.assert_allclose(e, quat.from_rotvec(rotvec), rtol=0, atol=1e-15)
    _r.multiply(base, q, m)
    np.testing.assert_allclose(m, quat.multiply(base, q), rtol=0, atol=1e-15)
    J = np.empty((3, 3))
    for inverse, ref in ((False, quat.right_jacobian), (True, quat.right_jacobian_inverse)):
        if inverse and np.linalg.norm(rotvec) > 3.0:
            continue  # J_r^-1 is singular at pi
        _r.right_jacobian_into(rotvec, inverse, J)
        np.testing.assert_allclose(J, ref(rotvec), rtol=1e-12, atol=1e-14)
    R = np.full((5, 5), 7.0)
    _r.matrix_into(q, R, 1)
    np.testing.assert_allclose(R[1:4, 1:4], quat.matrix_from_quaternion(q), rtol=0, atol=1e-15)
    assert np.all(np.delete(np.delete(R, [1, 2, 3], 0), [1, 2, 3], 1) == 7.0)  # the rest left alone


@pytest.mark.parametrize(
    "angle",
    [
        0.0,  # unchanged
        np.pi,  # the interval is half-open: pi maps to -pi
        -np.pi,  # lower end kept
        -np.pi - 4e-16,  # the modulo rounds up to 2 pi: mapped to -pi, not pi
        3 * np.pi / 2,  # one turn down
        -7.0,  # one turn up
        -1e-17,  # a tiny negative angle stays near 0
        100.0,  # many turns
    ],
)
def test_compiled_wrap_equals_wrap_angle(angle):
    assert _r.wrap(angle) == float(wrap_angle(angle))
    assert -np.pi <= _r.wrap(angle) < np.pi


def test_atan2_nonneg_against_numpy(rng):
    """The rational arctangent of the S^3 logarithm, within 2 ulp of numpy's (in extended precision where the
    platform has it), over every range-reduction case and its boundaries."""
    y = np.concatenate(
        (
            np.abs(rng.normal(size=2000)),
            rng.uniform(0.0, 1e-6, 200),  # tiny angles
            [0.0, 1.0, 0.66, np.nextafter(0.66, 1.0), 2.41421356237309504880, 2.4142135623730954, 1.0, 1e-300],
        )
    )
    x = np.concatenate((np.abs(rng.normal(size=2000)), np.ones(200), [1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0]))
    got = np.array([_r.atan2_nonneg(a, b) for a, b in zip(y, x, strict=True)])
    ref = np.arctan2(y.astype(np.longdouble), x.astype(np.longdouble))
    err_ulp = np.abs(got - ref) / np.spacing(np.maximum(ref.astype(float), np.finfo(float).tiny))
    assert np.max(err_ulp) <= 2.0, np.max(err_ulp)
    assert got[-8] == 0.0 and got[-7] == np.float64(np.pi / 2)
