"""Tests of the planar probe against analytic solutions, the exact discrete recurrence and scipy's ODE solver."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from teleassist.robots import FrameTargetResult, Robot, StepReport, make_robot
from teleassist.robots.impedance import wrap_angle
from teleassist.robots.planar_probe import PlanarProbe

DT = 1e-3  # in s


def _euler_matrix(stiffness: np.ndarray, damping: np.ndarray, dt: float) -> np.ndarray:
    """Transition of the error state ``(x - r, v)`` under semi-implicit Euler, written from the scheme itself:
    ``v' = v + dt (-K (x - r) - D v)`` then ``x' = x + dt v'`` (D includes the viscous term ``c / m``)."""
    n = stiffness.shape[0]
    eye = np.eye(n)
    velocity_row = np.hstack([-dt * stiffness, eye - dt * damping])
    position_row = np.hstack([eye, np.zeros((n, n))]) + dt * velocity_row
    return np.vstack([position_row, velocity_row])


def _run(probe: PlanarProbe, n_steps: int, **step_kwargs) -> tuple[np.ndarray, np.ndarray, list[StepReport]]:
    poses, velocities, reports = [], [], []
    for _ in range(n_steps):
        reports.append(probe.step(DT, **step_kwargs))
        poses.append(probe.tool_pose())
        velocities.append(probe.tool_velocity())
    return np.array(poses), np.array(velocities), reports


def test_satisfies_the_robot_protocol():
    probe = make_robot("planar")
    assert isinstance(probe, PlanarProbe)
    assert isinstance(probe, Robot)
    assert (probe.space, probe.n_amb, probe.n_tan) == ("planar", 3, 3)


@pytest.mark.parametrize(
    ("axis", "inertia_name", "damping_name"),
    [
        (0, "mass", "linear_damping"),  # translation along x1: m = 1 kg
        (2, "inertia", "angular_damping"),  # rotation: I = 0.01 kg m^2
    ],
)
def test_step_response_matches_the_exact_discrete_solution_and_the_ode(axis, inertia_name, damping_name):
    probe = PlanarProbe()
    k, d, target = 25.0, 6.0, 0.2  # 1/s^2, 1/s (under-damped), m or rad
    reference = np.zeros(3)
    reference[axis] = target
    poses, velocities, reports = _run(
        probe, 3000, reference_pose=reference, stiffness=k * np.eye(3), damping=d * np.eye(3)
    )
    assert not any(r.effort_limited or r.velocity_limited for r in reports)
    others = [i for i in range(3) if i != axis]
    np.testing.assert_array_equal(poses[:, others], 0.0)

    # Exact discrete solution of the scheme: s_n = A^n s_0 on the error state (x - r, v).
    viscous = getattr(probe, damping_name) / getattr(probe, inertia_name)  # in 1/s
    A = _euler_matrix(np.array([[k]]), np.array([[d + viscous]]), DT)
    n = np.arange(1, 3001)
    expected = np.array([np.linalg.matrix_power(A, i) @ np.array([-target, 0.0]) for i in n])
    np.testing.assert_allclose(poses[:, axis] - target, expected[:, 0], rtol=0, atol=1e-12)
    np.testing.assert_allclose(velocities[:, axis], expected[:, 1], rtol=0, atol=1e-12)

    # The continuous mass-spring-damper: the first-order scheme stays within O(dt) of it.
    solution = solve_ivp(
        lambda t, s: [s[1], k * (target - s[0]) - (d + viscous) * s[1]],
        (0.0, 3.0),
        [0.0, 0.0],
        t_eval=n * DT,
        rtol=1e-10,
        atol=1e-12,
    )
    np.testing.assert_allclose(poses[:, axis], solution.y[0], rtol=0, atol=2e-3 * target)
    assert abs(poses[-1, axis] - target) < 1e-4


def test_full_world_frame_gains_act_as_matrices():
    # Stiffness 100 1/s^2 along the 30-degree direction and 4 1/s^2 across it, coupled damping.
    c, s = math.cos(math.pi / 6), math.sin(math.pi / 6)
    R = np.array([[c, -s], [s, c]])
    K2 = R @ np.diag([100.0, 4.0]) @ R.T
    D2 = R @ np.diag([20.0, 4.0]) @ R.T
    K = np.zeros((3, 3))
    D = np.zeros((3, 3))
    K[:2, :2], D[:2, :2] = K2, D2
    K[2, 2], D[2, 2] = 1.0, 2.0
    probe = PlanarProbe()
    reference = np.array([0.1, -0.05, 0.0])
    poses, velocities, _ = _run(probe, 1500, reference_pose=reference, stiffness=K, damping=D)

    A = _euler_matrix(K2, D2 + probe.linear_damping / probe.mass * np.eye(2), DT)
    state = np.array([-0.1, 0.05, 0.0, 0.0])
    for i in range(1500):
        state = A @ state
        np.testing.assert_allclose(poses[i, :2] - reference[:2], state[:2], rtol=0, atol=1e-12)
        np.testing.assert_allclose(velocities[i, :2], state[2:], rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    ("angle", "expected"),
    [
        (0.0, 0.0),  # unchanged
        (math.pi, -math.pi),  # the interval is half-open: pi maps to -pi
        (-math.pi, -math.pi),  # lower end kept
        (3 * math.pi / 2, -math.pi / 2),  # one turn down
        (-7.0, -7.0 + 2 * math.pi),  # one turn up
        (-1e-17, -1e-17),  # a tiny negative angle must not round up to pi
        (100.0, math.atan2(math.sin(100.0), math.cos(100.0))),  # many turns
    ],
)
def test_wrap_angle(angle, expected):
    wrapped = wrap_angle(angle)
    assert -math.pi <= wrapped < math.pi
    assert wrapped == pytest.approx(expected, abs=1e-12)


def test_angle_error_wraps_through_pi_the_short_way():
    probe = PlanarProbe()
    probe.set_state([0.0, 0.0, math.pi - 0.1])
    reference = np.array([0.0, 0.0, -math.pi + 0.1])  # 0.2 rad ahead through +pi, 2 pi - 0.2 the long way
    K = np.diag([0.0, 0.0, 25.0])
    D = np.diag([0.0, 0.0, 10.0])
    poses, _, reports = _run(probe, 3000, reference_pose=reference, stiffness=K, damping=D)
    assert not any(r.effort_limited for r in reports)
    angles = poses[:, 2]
    assert np.all((angles >= -math.pi) & (angles < math.pi))
    unwrapped = np.unwrap(np.r_[math.pi - 0.1, angles])
    assert np.all(np.diff(unwrapped) >= -1e-12)  # critically damped: turns one way only, through +pi
    assert unwrapped[-1] == pytest.approx(math.pi + 0.1, abs=1e-4)
    assert probe.commanded_effort()[2] == pytest.approx(0.0, abs=1e-4)


def test_hold_decelerates_to_rest_and_does_not_drift():
    probe = PlanarProbe()
    start = np.array([0.1, -0.2, 3.0])
    v0 = np.array([0.5, -0.3, 2.0])
    probe.set_state(start, v0)
    probe.hold()
    # Critically damped gains plus the body's own viscous damping: poles at -3.6 and -6.9 1/s; 8 s to rest.
    _, velocities, reports = _run(probe, 8000, mode="hold")
    assert all(r.mode == "hold" for r in reports)
    assert not any(r.effort_limited or r.velocity_limited for r in reports)
    speeds = np.linalg.norm(velocities[:, :2], axis=1)
    assert speeds.max() <= np.linalg.norm(v0[:2])  # never faster than at the start
    assert np.linalg.norm(probe.tool_velocity()) < 1e-8
    settled = probe.tool_pose()
    np.testing.assert_allclose(settled, start, atol=1e-8)  # back on the latched pose
    _run(probe, 5000, mode="hold")
    np.testing.assert_allclose(probe.tool_pose(), settled, rtol=0, atol=1e-11)


def test_track_without_reference_holds_the_pose_on_entry():
    probe = PlanarProbe()
    probe.set_state([0.2, 0.1, -1.0], [0.0, 0.0, 0.0])
    report = probe.step(DT, None, mode="track")
    assert report.mode == "hold"
    _run(probe, 500, reference_pose=None)
    np.testing.assert_allclose(probe.tool_pose(), [0.2, 0.1, -1.0], atol=1e-15)


def test_effort_and_velocity_limits_hold_all_along():
    probe = PlanarProbe()
    reference = np.array([3.0, -4.0, 3.0])
    K, D = 1e4 * np.eye(3), 200.0 * np.eye(3)
    flags = set()
    for _ in range(3000):
        report = probe.step(DT, reference, K, D)
        effort, velocity = probe.commanded_effort(), probe.tool_velocity()
        assert np.linalg.norm(effort[:2]) <= probe.max_force * (1 + 1e-12)
        assert abs(effort[2]) <= probe.max_torque
        assert np.linalg.norm(velocity[:2]) <= probe.max_speed * (1 + 1e-12)
        assert abs(velocity[2]) <= probe.max_angular_speed
        flags |= {name for name in ("effort_limited", "velocity_limited") if getattr(report, name)}
    assert flags == {"effort_limited", "velocity_limited"}
    # The clipped force keeps its direction: toward the target.
    direction = reference[:2] - probe.tool_pose()[:2]
    assert probe.tool_velocity()[:2] @ direction > 0


def test_free_mode_applies_only_the_external_wrench():
    probe = PlanarProbe()
    wrench = np.array([2.0, -1.0, 0.05])  # N, N, N m
    probe.apply_external_wrench(wrench)
    report = probe.step(DT, np.array([1.0, 1.0, 1.0]), 100 * np.eye(3), 20 * np.eye(3), mode="free")
    assert report.mode == "free"
    np.testing.assert_allclose(probe.tool_velocity(), DT * wrench / [probe.mass, probe.mass, probe.inertia])
    np.testing.assert_array_equal(probe.commanded_effort(), 0.0)
    # Without a push, only the viscous damping acts: v_n = v_0 (1 - dt c / m)^n.
    probe.apply_external_wrench(np.zeros(3))
    v1 = probe.tool_velocity()
    _run(probe, 1000, mode="free")
    linear_decay = 1 - DT * probe.linear_damping / probe.mass
    decay = np.array([linear_decay, linear_decay, 1 - DT * probe.angular_damping / probe.inertia])
    np.testing.assert_allclose(probe.tool_velocity(), v1 * decay**1000, rtol=1e-12)


def test_unknown_mode_is_rejected():
    with pytest.raises(ValueError, match=r"unknown mode 'servo': expected one of 'track', 'hold', 'free'"):
        PlanarProbe().step(DT, None, mode="servo")


def test_surface_frame_is_set_directly_and_sampled_in_the_workspace():
    probe = PlanarProbe()
    np.testing.assert_allclose(probe.frame_poses()["surface"], [0.3, 0.0, math.pi / 2])
    result = probe.set_frame_target("surface", np.array([0.4, -0.1, 4.0]))
    assert result == FrameTargetResult(success=True)
    np.testing.assert_allclose(probe.frame_poses()["surface"], [0.4, -0.1, 4.0 - 2 * math.pi])
    with pytest.raises(KeyError, match=r"unknown task frame 'probe': the planar probe carries surface"):
        probe.set_frame_target("probe", np.zeros(3))
    with pytest.raises(ValueError, match=r"pose must be a finite \(x, y, angle\) of shape \(3,\)"):
        probe.set_frame_target("surface", np.zeros(4))

    poses = np.array([probe.random_reachable_surface_pose(np.random.default_rng(seed)) for seed in range(200)])
    assert np.all((poses[:, :2] >= -0.5) & (poses[:, :2] <= 0.5))
    assert np.all((poses[:, 2] >= -math.pi) & (poses[:, 2] < math.pi))
    np.testing.assert_array_equal(poses[7], probe.random_reachable_surface_pose(np.random.default_rng(7)))
    probe.reset()
    np.testing.assert_allclose(probe.frame_poses()["surface"], [0.3, 0.0, math.pi / 2])


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"mass": 0.0}, r"mass must be a positive finite number, got 0.0"),  # zero mass
        ({"inertia": -1.0}, r"inertia must be a positive finite number, got -1.0"),  # negative inertia
        ({"max_force": math.inf}, r"max_force must be a positive finite number, got inf"),  # unbounded force
        ({"linear_damping": -0.1}, r"linear_damping must be a non-negative finite number"),  # negative damping
        ({"home_pose": (0.0, 0.0)}, r"home_pose must be a finite \(x, y, angle\) of shape \(3,\)"),  # 2-D pose
        ({"workspace_low": (1.0, 0.0)}, r"workspace_low and workspace_high must be two \(x, y\) corners"),  # low > high
    ],
)
def test_invalid_parameters_are_rejected(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PlanarProbe(**kwargs)
