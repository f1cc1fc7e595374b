"""Tests of teleassist.metrics on analytic cases, with the geometry rebuilt by hand or with scipy.

Runs are built in the surface frame and moved into the world with rotation matrices written out here (planar) or
scipy's ``Rotation`` (pose), independently of ``teleassist.spaces``.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from helpers import assert_quaternion_equal, rot2, rotation, wrap, wxyz
from scipy.spatial.transform import Rotation, Slerp

from teleassist import quaternion as quat
from teleassist.metrics import (
    NDT_PROBE_TARGET,
    comparison,
    continuous_rotvecs,
    held_states,
    interpolate_states,
    planar_ndt_metrics,
    pose_ndt_metrics,
    tracking_error,
)
from teleassist.spaces import PLANAR, POSE

N = 400
T = np.linspace(0.0, 4.0, N)  # s


# ---- planar runs built by hand ------------------------------------------------------------------------------------
def planar_world(surface, local):
    """World states of local ``(x1, x2, angle)`` rows seen from the planar frame ``surface``."""
    surface = np.asarray(surface, dtype=float)
    pos = surface[:2] + local[:, :2] @ rot2(surface[2]).T
    return np.column_stack((pos, wrap(local[:, 2] + surface[2])))


def planar_local_path():
    """x1 from -0.5 to 0.5 m, x2 from 0.6 m down to 0.02 m and back (half the samples near, a third far)."""
    s = np.linspace(0.0, 1.0, N)
    x2 = 0.02 + 0.58 * np.abs(2.0 * s - 1.0) ** 1.5
    return np.column_stack((-0.5 + s, x2, np.zeros(N)))


SURFACES = [
    np.array([0.0, 0.0, 0.0]),  # the world frame
    np.array([0.3, -0.4, 2.9]),  # near +pi: world angles of the task wrap around
    np.array([-1.0, 0.5, -1.2]),
]


@pytest.mark.parametrize("surface", SURFACES)
def test_planar_pointing_exactly_at_the_line_has_zero_near_error(surface):
    local = planar_local_path()
    local[:, 2] = -math.pi / 2
    X = planar_world(surface, local)
    m = planar_ndt_metrics(surface, T, X, T, X)
    assert m["near"]["n_samples"] == int(np.sum(local[:, 1] < 0.1)) > 0
    assert m["far"]["n_samples"] == int(np.sum(local[:, 1] > 0.4)) > 0
    assert m["n_samples"] == N
    for part, key in (("near", "angle_error_rms_rad"), ("near", "angle_error_max_rad"),
                      ("near", "angle_error_mean_rad"), ("far", "deviation_from_operator_rms_rad")):
        assert m[part][key] == pytest.approx(0.0, abs=1e-12), key
    assert m["position_error_max_m"] == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("surface", SURFACES)
@pytest.mark.parametrize("offset", [0.3, -0.3])
def test_planar_constant_offset_gives_its_rms_and_signed_mean(surface, offset):
    local = planar_local_path()
    local[:, 2] = -math.pi / 2 + offset
    X = planar_world(surface, local)
    m = planar_ndt_metrics(surface, T, X, T, X)
    assert m["near"]["angle_error_rms_rad"] == pytest.approx(0.3, abs=1e-12)
    assert m["near"]["angle_error_max_rad"] == pytest.approx(0.3, abs=1e-12)
    assert m["near"]["angle_error_mean_rad"] == pytest.approx(offset, abs=1e-12)
    assert m["near"]["angle_error_rms_deg"] == pytest.approx(math.degrees(0.3), abs=1e-10)
    assert m["near"]["deviation_from_operator_rms_rad"] == pytest.approx(0.0, abs=1e-12)


def test_planar_far_deviation_equals_a_known_offset_with_commands_on_another_clock():
    surface = SURFACES[1]
    local = planar_local_path()
    # the operator turns at a constant rate through +-pi (the world angle wraps); the probe lags by 0.2 rad
    local[:, 2] = np.linspace(-2.0, 2.5, N)
    U_fine = planar_world(surface, local)
    X = U_fine.copy()
    X[:, 2] = wrap(U_fine[:, 2] - 0.2)
    # commands at a tenth of the rate, exactly on the same straight lines: interpolation must reproduce them
    t_cmd, U = T[::10], U_fine[::10]
    last = (len(T) - 1) // 10 * 10
    keep = T[last] >= T  # after the last command it is held; compare only where it is interpolated
    m = planar_ndt_metrics(surface, T[keep], X[keep], t_cmd, U)
    assert m["far"]["deviation_from_operator_rms_rad"] == pytest.approx(0.2, abs=1e-9)
    assert m["far"]["deviation_from_operator_max_rad"] == pytest.approx(0.2, abs=1e-9)
    # positions are piecewise linear between the commands, the path is not: the error is the chord's sagitta
    assert m["position_error_max_m"] < 2e-3


def test_planar_far_only_run_has_no_near_statistics_and_stays_json_serialisable():
    local = planar_local_path()
    local[:, 1] += 1.0  # everything beyond 1 m
    X = planar_world(SURFACES[0], local)
    m = planar_ndt_metrics(SURFACES[0], T, X, T, X)
    assert m["near"]["n_samples"] == 0 and m["far"]["n_samples"] == N
    assert m["near"]["angle_error_rms_rad"] is None and m["near"]["angle_error_mean_deg"] is None
    assert m["near"]["deviation_from_operator_rms_rad"] is None
    json.dumps(m, allow_nan=False)


def test_planar_thresholds_are_parameters():
    local = planar_local_path()
    X = planar_world(SURFACES[2], local)
    m = planar_ndt_metrics(SURFACES[2], T, X, T, X, near=0.2, far=0.3)
    assert m["near"]["n_samples"] == int(np.sum(local[:, 1] < 0.2))
    assert m["far"]["n_samples"] == int(np.sum(local[:, 1] > 0.3))
    assert (m["near"]["threshold_m"], m["far"]["threshold_m"]) == (0.2, 0.3)


# ---- pose runs built with scipy -----------------------------------------------------------------------------------
SURFACE_ROTATION = Rotation.from_rotvec([0.3, -0.5, 0.2])
POSE_SURFACE = np.concatenate(([0.7, -0.1, 0.2], wxyz(SURFACE_ROTATION)))
# the probe points along its z axis: flipped into the surface (pi about x), then tilted 45 degrees about its x
TARGET_ROTATION = Rotation.from_rotvec([math.pi, 0.0, 0.0]) * Rotation.from_rotvec([math.pi / 4, 0.0, 0.0])


def pose_world(local_p, local_rot: Rotation):
    p = POSE_SURFACE[:3] + SURFACE_ROTATION.apply(local_p)
    return np.column_stack((p, wxyz(SURFACE_ROTATION * local_rot)))


def pose_local_path():
    s = np.linspace(0.0, 1.0, N)
    return np.column_stack((0.2 * s - 0.1, np.zeros(N), 0.01 + 0.34 * np.abs(2.0 * s - 1.0)))


def test_target_is_the_45_degree_probe_orientation():
    assert_quaternion_equal(NDT_PROBE_TARGET, wxyz(TARGET_ROTATION))
    axis = TARGET_ROTATION.apply([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axis, [0.0, math.sqrt(0.5), -math.sqrt(0.5)], atol=1e-15)


def test_pose_at_the_target_orientation_is_at_45_degrees_with_zero_error():
    p = pose_local_path()
    X = pose_world(p, Rotation.concatenate([TARGET_ROTATION] * N))
    m = pose_ndt_metrics(POSE_SURFACE, T, X, T, X)
    assert m["near"]["n_samples"] == int(np.sum(p[:, 2] < 0.05)) > 0
    assert m["far"]["n_samples"] == int(np.sum(p[:, 2] > 0.25)) > 0
    assert m["near"]["angle_error_max_rad"] == pytest.approx(0.0, abs=1e-7)
    for key in ("probe_normal_angle_mean_deg", "probe_normal_angle_min_deg", "probe_normal_angle_max_deg"):
        assert m["near"][key] == pytest.approx(45.0, abs=1e-9), key


def test_pose_spin_about_the_normal_keeps_45_degrees_and_is_an_orientation_error():
    # Exp(phi n) q*: the probe axis keeps its angle to the normal; the orientation is off by phi
    phi = np.linspace(-0.6, 0.6, N)
    spin = Rotation.from_rotvec(np.outer(phi, [0.0, 0.0, 1.0]))
    p = pose_local_path()
    X = pose_world(p, spin * TARGET_ROTATION)
    m = pose_ndt_metrics(POSE_SURFACE, T, X, T, X)
    near = p[:, 2] < 0.05
    assert m["near"]["angle_error_rms_rad"] == pytest.approx(math.sqrt(np.mean(phi[near] ** 2)), abs=1e-9)
    assert m["near"]["angle_error_max_rad"] == pytest.approx(np.max(np.abs(phi[near])), abs=1e-9)
    assert m["near"]["probe_normal_angle_min_deg"] == pytest.approx(45.0, abs=1e-9)
    assert m["near"]["probe_normal_angle_max_deg"] == pytest.approx(45.0, abs=1e-9)


def test_pose_tilt_towards_the_normal_changes_the_probe_angle():
    # a further tilt by delta about the probe's own x axis brings its axis to 45 + delta degrees from -n
    delta = math.radians(10.0)
    X = pose_world(pose_local_path(), Rotation.concatenate([TARGET_ROTATION * Rotation.from_rotvec([delta, 0, 0])]
                                                           * N))
    m = pose_ndt_metrics(POSE_SURFACE, T, X, T, X)
    assert m["near"]["probe_normal_angle_mean_deg"] == pytest.approx(55.0, abs=1e-9)
    assert m["near"]["angle_error_rms_deg"] == pytest.approx(10.0, abs=1e-9)


def test_pose_far_deviation_equals_a_known_offset_and_sign_flips_change_nothing():
    rng = np.random.default_rng(7)
    p = pose_local_path()
    command_rot = Rotation.from_rotvec([math.pi, 0.0, 0.0])  # the paper script's "downward" orientation
    U = np.column_stack((POSE_SURFACE[:3] + SURFACE_ROTATION.apply(p), np.tile(wxyz(command_rot), (N, 1))))
    X = U.copy()
    X[:, 3:] = wxyz(command_rot * Rotation.from_rotvec([0.0, 0.25, 0.0]))  # 0.25 rad off, in the body frame
    m = pose_ndt_metrics(POSE_SURFACE, T, X, T, U)
    assert m["far"]["deviation_from_operator_rms_rad"] == pytest.approx(0.25, abs=1e-12)
    assert m["far"]["deviation_from_operator_max_rad"] == pytest.approx(0.25, abs=1e-12)
    assert m["near"]["deviation_from_operator_rms_rad"] == pytest.approx(0.25, abs=1e-12)
    assert m["position_error_max_m"] == 0.0
    # q and -q: flip random rows of the states and the commands, and the surface's quaternion
    flip = lambda A: np.where(rng.random((len(A), 1)) < 0.5, -1.0, 1.0) * A  # noqa: E731
    X2, U2, S2 = X.copy(), U.copy(), POSE_SURFACE.copy()
    X2[:, 3:], U2[:, 3:], S2[3:] = flip(X[:, 3:]), flip(U[:, 3:]), -POSE_SURFACE[3:]
    m2 = pose_ndt_metrics(S2, T, X2, T, U2)
    assert m2.keys() == m.keys()
    for part in ("near", "far"):
        assert m2[part] == pytest.approx(m[part], abs=1e-12), part
    assert m2["position_error_max_m"] == m["position_error_max_m"]


def test_pose_target_is_a_parameter():
    tilt = math.radians(30.0)
    target_rot = Rotation.from_rotvec([math.pi + tilt, 0.0, 0.0])
    X = pose_world(pose_local_path(), Rotation.concatenate([target_rot] * N))
    m = pose_ndt_metrics(POSE_SURFACE, T, X, T, X, target=-wxyz(target_rot))  # either sign
    assert m["near"]["angle_error_max_rad"] == pytest.approx(0.0, abs=1e-7)
    assert m["near"]["probe_normal_angle_mean_deg"] == pytest.approx(30.0, abs=1e-9)


# ---- resampling ---------------------------------------------------------------------------------------------------
def test_interpolate_states_matches_scipy_slerp_and_linear_positions():
    rng = np.random.default_rng(1)
    t_src = np.sort(rng.uniform(0.0, 2.0, 12))
    rots = Rotation.from_rotvec(rng.normal(scale=0.8, size=(12, 3)))
    X_src = np.column_stack((rng.normal(size=(12, 3)), wxyz(rots) * rng.choice([-1.0, 1.0], (12, 1))))
    t_q = np.linspace(t_src[0], t_src[-1], 50)
    got = interpolate_states(POSE, t_src, X_src, t_q)
    want = Slerp(t_src, rots)(t_q)
    assert_quaternion_equal(got[:, 3:], wxyz(want), atol=1e-10)
    for k in range(3):
        np.testing.assert_allclose(got[:, k], np.interp(t_q, t_src, X_src[:, k]), rtol=0, atol=1e-12)
    # held before the first and after the last sample
    ends = interpolate_states(POSE, t_src, X_src, np.array([t_src[0] - 1.0, t_src[-1] + 1.0]))
    np.testing.assert_allclose(ends[:, :3], X_src[[0, -1], :3])
    assert_quaternion_equal(ends[:, 3:], X_src[[0, -1], 3:])


def test_interpolate_angles_along_the_shorter_arc():
    X_src = np.array([[0.0, 0.0, 3.0], [1.0, 0.0, -3.0]])  # 0.28 rad apart across +-pi
    got = interpolate_states(PLANAR, np.array([0.0, 1.0]), X_src, np.array([0.5]))
    np.testing.assert_allclose(got[0], [0.5, 0.0, -math.pi], atol=1e-12)


def test_held_states_is_a_zero_order_hold():
    t_src = np.array([1.0, 2.0, 3.0])
    X_src = np.array([[10.0], [20.0], [30.0]])
    states, active = held_states(t_src, X_src, np.array([0.5, 1.0, 1.5, 2.999, 3.0, 9.0]))
    np.testing.assert_array_equal(active, [False, True, True, True, True, True])
    np.testing.assert_array_equal(states[:, 0], [10.0, 10.0, 20.0, 30.0, 30.0])


def test_continuous_rotvecs_crosses_pi_without_jumping():
    angles = np.linspace(0.8 * math.pi, 1.3 * math.pi, 60)  # about one fixed axis, through pi
    axis = np.array([1.0, 2.0, -0.5]) / np.linalg.norm([1.0, 2.0, -0.5])
    q = wxyz(Rotation.from_rotvec(np.outer(angles, axis)))
    q[::3] *= -1.0
    v = continuous_rotvecs(q)
    np.testing.assert_allclose(v, np.outer(angles, axis), atol=1e-9)
    assert_quaternion_equal(quat.from_rotvec(v), q, atol=1e-12)  # the same rotations
    principal = quat.to_rotvec(q)
    assert np.max(np.linalg.norm(np.diff(principal, axis=0), axis=1)) > 5.0  # which jump


# ---- reference tracking -------------------------------------------------------------------------------------------
def test_tracking_error_against_a_brute_force_hold():
    rng = np.random.default_rng(2)
    t_ref = np.arange(0.05, 2.0, 0.1)  # 10 Hz, starting after the first state
    rots = Rotation.from_rotvec(rng.normal(scale=0.5, size=(len(t_ref), 3)))
    refs = np.column_stack((rng.normal(size=(len(t_ref), 3)), wxyz(rots)))
    t = np.arange(0.0, 2.0, 0.01)
    states = np.empty((len(t), 7))
    pos_err, ang_err = [], []
    for n, tn in enumerate(t):
        active = [k for k in range(len(t_ref)) if t_ref[k] <= tn]
        k = active[-1] if active else 0
        d = rng.normal(size=3) * 0.01
        w = rng.normal(size=3) * 0.05
        states[n, :3] = refs[k, :3] + d
        states[n, 3:] = wxyz(rots[k] * Rotation.from_rotvec(w)) * rng.choice([-1.0, 1.0])
        if active:
            pos_err.append(np.linalg.norm(d))
            ang_err.append(np.linalg.norm(w))
    m = tracking_error(t, states, t_ref, refs, "pose")
    assert m["n_samples"] == len(pos_err) == int(np.sum(t >= t_ref[0]))
    assert m["position_error_rms_m"] == pytest.approx(math.sqrt(np.mean(np.square(pos_err))), rel=1e-12)
    assert m["position_error_max_m"] == pytest.approx(max(pos_err), rel=1e-12)
    assert m["orientation_error_rms_rad"] == pytest.approx(math.sqrt(np.mean(np.square(ang_err))), rel=1e-9)
    assert m["orientation_error_max_deg"] == pytest.approx(math.degrees(max(ang_err)), rel=1e-9)


def test_tracking_error_planar_wraps_angles():
    t = np.array([0.0, 1.0])
    refs = np.array([[0.0, 0.0, 3.1], [0.0, 0.0, 3.1]])
    states = np.array([[0.003, 0.004, -3.1], [0.0, 0.0, 3.1]])  # 2 pi - 6.2 rad away across +-pi
    m = tracking_error(t, states, t, refs, PLANAR)
    assert m["n_samples"] == 2
    assert m["position_error_max_m"] == pytest.approx(0.005, abs=1e-15)
    assert m["orientation_error_max_rad"] == pytest.approx(2.0 * math.pi - 6.2, abs=1e-12)


def test_tracking_error_before_any_reference_measures_nothing():
    m = tracking_error(np.array([0.0, 0.1]), np.zeros((2, 3)), np.array([1.0]), np.zeros((1, 3)), "planar")
    assert m["n_samples"] == 0 and m["position_error_rms_m"] is None and m["orientation_error_max_deg"] is None


# ---- comparison ---------------------------------------------------------------------------------------------------
def run_metrics(near, far, space="planar"):
    return {"space": space, "near": {"angle_error_rms_rad": near}, "far": {"deviation_from_operator_rms_rad": far}}


@pytest.mark.parametrize(
    ("unassisted", "assisted", "helps", "followed"),
    [
        (run_metrics(0.8, 0.0), run_metrics(0.02, 0.05), True, True),  # the paper's behaviour
        (run_metrics(0.8, 0.01), run_metrics(0.5, 0.05), False, True),  # helps, but not by half
        (run_metrics(0.8, 0.1), run_metrics(0.1, 0.19), True, True),  # far: within 2x the unassisted 0.1 rad
        (run_metrics(0.8, 0.1), run_metrics(0.1, 0.21), True, False),  # far: beyond 2x and beyond 0.15 rad
        (run_metrics(0.8, 0.01), run_metrics(0.1, 0.16), True, False),  # far: beyond the 0.15 rad floor
        (run_metrics(None, None), run_metrics(None, None), False, False),  # no near or far samples at all
    ],
)
def test_comparison_verdicts(unassisted, assisted, helps, followed):
    c = comparison(unassisted, assisted)
    assert c["assistance_helps_near"] is helps
    assert c["operator_followed_far"] is followed
    json.dumps(c, allow_nan=False)


def test_comparison_ratios():
    c = comparison(run_metrics(0.8, 0.0), run_metrics(0.2, 0.05))
    assert c["near_error_ratio"] == pytest.approx(0.25)
    assert c["far_deviation_ratio"] is None  # unassisted deviation exactly 0
    c = comparison(run_metrics(0.8, 0.1), run_metrics(0.2, 0.05))
    assert c["far_deviation_ratio"] == pytest.approx(0.5)
    assert c["unassisted_near_error_rms_rad"] == 0.8 and c["assisted_far_deviation_rms_rad"] == 0.05


# ---- errors -------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"surface": np.zeros(7)}, r"surface: expected a 'planar' pose of shape \(3,\), got shape \(7,\)"),
        ({"t": T[::-1]}, r"t: times must not decrease"),
        ({"t": T[:-1]}, rf"states: {N} states for the {N - 1} times of t; they must match"),
        ({"states": np.zeros((N, 2))}, r"states: expected shape \(n_samples, 3\)"),
        ({"commands": np.full((N, 3), np.nan)}, r"commands: contains NaN or infinite values"),
        ({"t_cmd": np.zeros((N, 1))}, r"t_cmd: expected a non-empty array of shape \(n_samples,\)"),
        ({"near": 0.5, "far": 0.4}, r"expected 0 < near <= far \(m\), got near=0.5, far=0.4"),
        ({"near": 0.0}, r"expected 0 < near <= far"),
    ],
)
def test_planar_metrics_refuse_bad_inputs(kwargs, match):
    X = planar_world(SURFACES[0], planar_local_path())
    args = {"surface": SURFACES[0], "t": T, "states": X, "t_cmd": T, "commands": X} | kwargs
    with pytest.raises(ValueError, match=match):
        planar_ndt_metrics(**args)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"target": np.array([1.0, 0.0, 0.0])}, r"target: expected a unit quaternion"),
        ({"target": np.array([2.0, 0.0, 0.0, 0.0])}, r"target: expected a unit quaternion"),
        ({"states": np.tile([0.0, 0, 0, 2.0, 0, 0, 0], (N, 1))}, r"states: part 'orientation' must hold unit "
                                                                  r"quaternions"),
        ({"surface": np.array([0.0, 0, 0, 0, 0, 0, 0])}, r"surface: part 'orientation' must hold unit"),
    ],
)
def test_pose_metrics_refuse_bad_inputs(kwargs, match):
    X = pose_world(pose_local_path(), Rotation.concatenate([TARGET_ROTATION] * N))
    args = {"surface": POSE_SURFACE, "t": T, "states": X, "t_cmd": T, "commands": X} | kwargs
    with pytest.raises(ValueError, match=match):
        pose_ndt_metrics(**args)


def test_tracking_error_and_comparison_refuse_bad_inputs():
    with pytest.raises(ValueError, match=r"unknown state space 'spherical'"):
        tracking_error(T, np.zeros((N, 3)), T, np.zeros((N, 3)), "spherical")
    with pytest.raises(ValueError, match=r"refs: expected shape \(n_samples, 3\)"):
        tracking_error(T, np.zeros((N, 3)), T, np.zeros((N, 7)), "planar")
    with pytest.raises(ValueError, match=r"assisted: not a result of planar_ndt_metrics or pose_ndt_metrics "
                                         r"\(needs 'space', near.angle_error_rms_rad and far.deviation_from_op"):
        comparison(run_metrics(0.1, 0.1), {"space": "planar", "near": {"angle_error_rms_rad": 0.1}})
    with pytest.raises(ValueError, match=r"different spaces: unassisted 'planar', assisted 'pose'"):
        comparison(run_metrics(0.1, 0.1), run_metrics(0.1, 0.1, "pose"))


def test_rotation_helper_agrees_with_library():
    # the scipy helpers used above and the library agree on scalar-first quaternions
    q = wxyz(SURFACE_ROTATION)
    np.testing.assert_allclose(quat.matrix_from_quaternion(q), rotation(q).as_matrix(), atol=1e-15)
