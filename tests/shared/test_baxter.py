"""Tests of the simulated Baxter on real Pinocchio, against pytransform3d's URDF kinematics, hand-composed joint
placements, finite differences and the closed-form damped least-squares inverse."""

from __future__ import annotations

import math

import example_robot_data
import numpy as np
import pinocchio as pin
import pytest
from pytransform3d.urdf import UrdfTransformManager
from scipy.spatial.transform import Rotation

from teleassist.robots import Robot, make_robot
from teleassist.robots.baxter import Baxter, BaxterModel, baxter_urdf_path, build_baxter_model
from teleassist.robots.impedance import damped_task_inertia

DT = 1e-3  # in s
LEFT, RIGHT = slice(0, 7), slice(7, 14)


@pytest.fixture(scope="module")
def baxter_model() -> BaxterModel:
    return build_baxter_model()


@pytest.fixture
def baxter(baxter_model: BaxterModel) -> Baxter:
    return Baxter(baxter_model)


@pytest.fixture(scope="module")
def urdf_tree() -> UrdfTransformManager:
    tree = UrdfTransformManager()
    with open(baxter_urdf_path()) as urdf:
        tree.load_urdf(urdf.read())
    return tree


def _rotation_angle(rotation_a: np.ndarray, rotation_b: np.ndarray) -> float:
    """Angle of ``R_a R_b^T``, in rad (numpy only)."""
    cosine = (np.trace(rotation_a @ rotation_b.T) - 1.0) / 2.0
    return math.acos(min(1.0, max(-1.0, cosine)))


def _quaternion_angle(quaternion_a: np.ndarray, quaternion_b: np.ndarray) -> float:
    """Sign-aware angle between two (w, x, y, z) unit quaternions, in rad."""
    return 2.0 * math.acos(min(1.0, abs(float(quaternion_a @ quaternion_b))))


def _compose(quaternion_a: np.ndarray, quaternion_b: np.ndarray) -> np.ndarray:
    """Hamilton product of (w, x, y, z) quaternions."""
    w1, x1, y1, z1 = quaternion_a
    w2, x2, y2, z2 = quaternion_b
    return np.array(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ]
    )


def _offset_pose(pose: np.ndarray, translation: np.ndarray, rotation_vector: np.ndarray) -> np.ndarray:
    """``pose`` moved by a world translation and rotated by a world rotation vector (left-multiplied)."""
    target = pose.copy()
    target[:3] += translation
    delta = Rotation.from_rotvec(rotation_vector).as_quat(scalar_first=True)
    target[3:] = _compose(delta, pose[3:])
    return target


# -- model ---------------------------------------------------------------------------------------------------


def test_model_is_the_example_robot_data_baxter_reduced_to_both_arms(baxter_model):
    loaded = example_robot_data.load("baxter").model
    full = baxter_model.full_model
    assert (loaded.nq, loaded.nv) == (19, 19) == (full.nq, full.nv)
    assert list(loaded.names) == list(full.names)
    for i in range(loaded.njoints):
        assert loaded.jointPlacements[i].isApprox(full.jointPlacements[i], 1e-12)
        np.testing.assert_allclose(loaded.inertias[i].toDynamicParameters(), full.inertias[i].toDynamicParameters())

    reduced = baxter_model.model
    assert (reduced.nq, reduced.nv) == (14, 14)
    sides = ("left", "right")
    assert baxter_model.joint_names == tuple(
        f"{side}_{joint}" for side in sides for joint in ("s0", "s1", "e0", "e1", "w0", "w1", "w2")
    )
    np.testing.assert_array_equal(baxter_model.velocity_limit, [1.5] * 4 + [4.0] * 3 + [1.5] * 4 + [4.0] * 3)
    np.testing.assert_array_equal(baxter_model.effort_limit, [50.0] * 4 + [15.0] * 3 + [50.0] * 4 + [15.0] * 3)
    assert np.all(baxter_model.lower < baxter_model.q_home) and np.all(baxter_model.q_home < baxter_model.upper)


def test_home_forward_kinematics_matches_pytransform3d(baxter, baxter_model, urdf_tree):
    for name, value in zip(baxter_model.joint_names, baxter.joint_positions(), strict=True):
        urdf_tree.set_joint(name, value)
    data = baxter._data
    model = baxter_model.model
    for frame in ("left_gripper", "right_gripper"):
        gripper2base = urdf_tree.get_transform(frame, "base")
        placement = data.oMf[model.getFrameId(frame)]
        np.testing.assert_allclose(placement.translation, gripper2base[:3, 3], atol=1e-9)
        np.testing.assert_allclose(placement.rotation, gripper2base[:3, :3], atol=1e-9)

    # The probe is 0.10 m along the right gripper's z axis, with its x axis along the gripper's -x (Rz(pi)).
    gripper2base = urdf_tree.get_transform("right_gripper", "base")
    probe = baxter.tool_pose()
    np.testing.assert_allclose(probe[:3], gripper2base[:3, 3] + 0.10 * gripper2base[:3, 2], atol=1e-9)
    probe2base = gripper2base[:3, :3] @ np.diag([-1.0, -1.0, 1.0])
    expected_q = Rotation.from_matrix(probe2base).as_quat(scalar_first=True)
    assert _quaternion_angle(probe[3:], expected_q) < 1e-8
    assert probe[3] >= 0.0
    # The surface is the left gripper turned by Ry(pi) (normal = the gripper's -z), 0.30 m along its -y axis.
    surface = baxter.frame_poses()["surface"]
    gripper2base = urdf_tree.get_transform("left_gripper", "base")
    np.testing.assert_allclose(surface[:3], gripper2base[:3, 3] - 0.30 * gripper2base[:3, 1], atol=1e-9)
    surface2base = gripper2base[:3, :3] @ np.diag([-1.0, 1.0, -1.0])
    expected_q = Rotation.from_matrix(surface2base).as_quat(scalar_first=True)
    assert _quaternion_angle(surface[3:], expected_q) < 1e-8
    # At home the probe points down with its x axis forward, and the surface normal points up, 6 degrees at most
    # from the world's axes (DOWNWARD_ORIENTATION and the world-aligned nominal surface).
    assert np.degrees(_rotation_angle(probe2base, np.diag([1.0, -1.0, -1.0]))) < 6.0
    assert np.degrees(_rotation_angle(surface2base, np.eye(3))) < 6.0


def test_home_forward_kinematics_matches_hand_composed_joint_placements(baxter, baxter_model):
    """Compose the full model's joint placements with revolute-z rotations written out (no Pinocchio algorithm)."""
    full = baxter_model.full_model
    q_full = baxter.full_configuration()
    assert q_full.shape == (19,)
    transforms = [np.eye(4)]
    for i in range(1, full.njoints):
        assert full.joints[i].shortname() in ("JointModelRZ", "JointModelPY")
        placement = np.eye(4)
        placement[:3, :3] = full.jointPlacements[i].rotation
        placement[:3, 3] = full.jointPlacements[i].translation
        motion = np.eye(4)
        angle = q_full[full.joints[i].idx_q]
        if full.joints[i].shortname() == "JointModelRZ":
            c, s = math.cos(angle), math.sin(angle)
            motion[:2, :2] = [[c, -s], [s, c]]
        else:
            motion[1, 3] = angle
        transforms.append(transforms[full.parents[i]] @ placement @ motion)
    expected_frames = {}
    for frame in ("right_gripper", "left_gripper"):
        frame_id = full.getFrameId(frame)
        frame_placement = full.frames[frame_id].placement
        local = np.eye(4)
        local[:3, :3], local[:3, 3] = frame_placement.rotation, frame_placement.translation
        expected = transforms[full.frames[frame_id].parentJoint] @ local
        actual = baxter._data.oMf[baxter_model.model.getFrameId(frame)]
        np.testing.assert_allclose(actual.translation, expected[:3, 3], atol=1e-9)
        np.testing.assert_allclose(actual.rotation, expected[:3, :3], atol=1e-9)
        expected_frames[frame] = expected
    # The task frames are fixed placements on the grippers, composed by hand.
    probe2gripper, surface2gripper = np.eye(4), np.eye(4)
    probe2gripper[:3, :3], probe2gripper[:3, 3] = np.diag([-1.0, -1.0, 1.0]), [0.0, 0.0, 0.10]
    surface2gripper[:3, :3], surface2gripper[:3, 3] = np.diag([-1.0, 1.0, -1.0]), [0.0, -0.30, 0.0]
    for frame_id, gripper, placement in (
        (baxter_model.probe_frame_id, "right_gripper", probe2gripper),
        (baxter_model.surface_frame_id, "left_gripper", surface2gripper),
    ):
        expected = expected_frames[gripper] @ placement
        np.testing.assert_allclose(baxter._data.oMf[frame_id].translation, expected[:3, 3], atol=1e-9)
        np.testing.assert_allclose(baxter._data.oMf[frame_id].rotation, expected[:3, :3], atol=1e-9)


def test_home_is_well_conditioned_unlike_the_zero_pose(baxter, baxter_model):
    model, data = baxter_model.model, baxter_model.model.createData()

    def conditions(q: np.ndarray) -> list[float]:
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        out = []
        for frame, columns in (("left_gripper", LEFT), ("right_gripper", RIGHT), ("probe", RIGHT)):
            J = pin.getFrameJacobian(model, data, model.getFrameId(frame), pin.LOCAL_WORLD_ALIGNED)[:, columns]
            out.append(np.linalg.cond(J))
        return out

    assert all(c > 80 for c in conditions(np.zeros(14)))  # measured 90.3
    home = conditions(baxter_model.q_home)
    assert all(c < 15 for c in home)  # measured 9.0, 9.0 and 9.7
    assert baxter.jacobian_condition() == pytest.approx(home[2], rel=1e-9)


def test_tool_velocity_is_the_world_frame_finite_difference(baxter, baxter_model, rng):
    v = rng.uniform(-0.5, 0.5, 14)
    baxter.set_state(baxter_model.q_home, v)
    velocity = baxter.tool_velocity()
    eps = 1e-7  # in s
    other = Baxter(baxter_model)
    other.set_state(baxter_model.q_home + eps * v)
    before, after = baxter.tool_pose(), other.tool_pose()
    np.testing.assert_allclose(velocity[:3], (after[:3] - before[:3]) / eps, atol=1e-5)
    # Angular velocity in world axes: q(t + eps) = exp(omega eps / 2) * q(t).
    delta = _compose(after[3:], before[3:] * [1, -1, -1, -1])
    omega = Rotation.from_quat(delta, scalar_first=True).as_rotvec() / eps
    np.testing.assert_allclose(velocity[3:], omega, atol=1e-5)


def test_gravity_torque_is_the_gradient_of_the_potential_energy(baxter, baxter_model, rng):
    model, data = baxter_model.model, baxter_model.model.createData()
    q = np.clip(baxter_model.q_home + rng.uniform(-0.5, 0.5, 14), baxter_model.lower, baxter_model.upper)
    baxter.set_state(q)
    eps = 1e-6
    gradient = np.empty(14)
    for i in range(14):
        step = np.zeros(14)
        step[i] = eps
        energy_up = pin.computePotentialEnergy(model, data, q + step)
        energy_down = pin.computePotentialEnergy(model, data, q - step)
        gradient[i] = (energy_up - energy_down) / (2 * eps)
    np.testing.assert_allclose(baxter.gravity_torque(), gradient, atol=1e-6)


# -- dynamics and control ------------------------------------------------------------------------------------


def test_gravity_compensation_alone_keeps_both_arms_still(baxter, baxter_model, rng):
    q = np.clip(baxter_model.q_home + rng.uniform(-0.4, 0.4, 14), baxter_model.lower, baxter_model.upper)
    baxter.set_state(q)
    probe0, surface0 = baxter.tool_pose(), baxter.frame_poses()["surface"]
    for _ in range(2000):  # 2 s; the shoulder springs carry part of the load
        report = baxter.step_torque(DT, baxter.gravity_torque() - baxter.spring_torque())
        assert not (report.effort_limited or report.joint_limited)
    assert np.linalg.norm(baxter.tool_pose()[:3] - probe0[:3]) < 1e-3
    assert np.linalg.norm(baxter.frame_poses()["surface"][:3] - surface0[:3]) < 1e-3
    # Without compensation the same arms fall.
    baxter.set_state(q)
    for _ in range(200):
        baxter.step_torque(DT, np.zeros(14))
    assert np.linalg.norm(baxter.tool_pose()[:3] - probe0[:3]) > 1e-2


def test_free_mode_is_gravity_compensated_and_moves_under_a_push(baxter, baxter_model):
    probe0, surface0 = baxter.tool_pose(), baxter.frame_poses()["surface"]
    for _ in range(2000):
        report = baxter.step(DT, None, mode="free")
    assert report.mode == "free"
    assert np.linalg.norm(baxter.tool_pose()[:3] - probe0[:3]) < 1e-3
    assert np.linalg.norm(baxter.frame_poses()["surface"][:3] - surface0[:3]) < 1e-3

    # From rest, one tick under a wrench w at the probe gives the joint velocity dt M^-1 J^T w (gravity cancelled).
    baxter.reset()
    wrench = np.array([0.0, 2.0, 5.0, 0.0, 0.0, 0.2])  # N, N m
    baxter.apply_external_wrench(wrench)
    model, data = baxter_model.model, baxter_model.model.createData()
    pin.computeJointJacobians(model, data, baxter_model.q_home)
    J = pin.getFrameJacobian(model, data, baxter_model.probe_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, RIGHT]
    M = pin.crba(model, data, baxter_model.q_home)[RIGHT, RIGHT]
    M += DT * np.diag(baxter_model.joint_damping[RIGHT])  # the plant's damping is implicit: (M + dt B) dv = dt tau
    baxter.step(DT, None, mode="free")
    np.testing.assert_allclose(baxter.joint_velocities()[RIGHT], DT * np.linalg.solve(M, J.T @ wrench), rtol=1e-9)
    np.testing.assert_allclose(baxter.joint_velocities()[LEFT], 0.0, atol=1e-12)
    start = baxter.tool_pose()[:3]
    for _ in range(300):
        baxter.step(DT, None, mode="free")
    assert (baxter.tool_pose()[:3] - start) @ wrench[:3] > 0.01  # moved along the push


def test_impedance_reaches_a_reachable_target_within_limits(baxter, baxter_model):
    start = baxter.tool_pose()
    target = _offset_pose(start, np.array([0.05, 0.06, 0.08]), np.deg2rad(20.0) * np.array([0.6, 0.0, 0.8]))
    K, D = 100.0 * np.eye(6), 20.0 * np.eye(6)
    for _ in range(3000):  # 3 s
        report = baxter.step(DT, target, K, D, mode="track")
        assert report.mode == "track"
        assert not (report.effort_limited or report.joint_limited or report.near_singular)
        q = baxter.joint_positions()
        assert np.all(q >= baxter_model.lower) and np.all(q <= baxter_model.upper)
        assert np.all(np.abs(baxter.commanded_effort()) <= baxter_model.effort_limit)
        assert np.all(np.abs(baxter.joint_velocities()) <= baxter_model.velocity_limit)
    pose = baxter.tool_pose()
    assert np.linalg.norm(pose[:3] - target[:3]) < 5e-3
    assert np.degrees(_quaternion_angle(pose[3:], target[3:])) < 1.0
    assert np.linalg.norm(baxter.tool_velocity()) < 1e-3


def test_a_reference_and_its_negated_quaternion_give_the_same_motion(baxter, baxter_model):
    other = Baxter(baxter_model)
    target = _offset_pose(baxter.tool_pose(), np.array([0.02, 0.0, 0.03]), np.array([0.0, 0.3, 0.0]))
    flipped = target.copy()
    flipped[3:] *= -1.0
    K, D = 100.0 * np.eye(6), 20.0 * np.eye(6)
    for _ in range(200):
        baxter.step(DT, target, K, D)
        other.step(DT, flipped, K, D)
    np.testing.assert_allclose(baxter.joint_positions(), other.joint_positions(), rtol=0, atol=1e-12)


def test_effort_limits_clip_a_stiff_command(baxter, baxter_model):
    target = _offset_pose(baxter.tool_pose(), np.array([0.0, 0.0, 0.1]), np.zeros(3))
    limited = False
    for _ in range(300):
        report = baxter.step(DT, target, 1e4 * np.eye(6), 200.0 * np.eye(6))
        assert np.all(np.abs(baxter.commanded_effort()) <= baxter_model.effort_limit)
        limited |= report.effort_limited
    assert limited


def test_joint_limit_stops_the_joint_and_takes_kinetic_energy_out(baxter, baxter_model, rng):
    model, data = baxter_model.model, baxter_model.model.createData()
    q = baxter_model.q_home.copy()
    v = rng.uniform(-0.3, 0.3, 14)
    q[11] = baxter_model.upper[11] - 1e-4  # right_e1 just below its upper limit
    v[11] = 1.0  # moving into it, in rad/s
    baxter.set_state(q, v)
    kinetic0 = 0.5 * v @ pin.crba(model, data, q) @ v
    report = baxter.step_torque(DT, baxter.gravity_torque() - baxter.spring_torque())
    assert report.joint_limited
    assert baxter.joint_positions()[11] == baxter_model.upper[11]
    assert baxter.joint_velocities()[11] == 0.0
    q1, v1 = baxter.joint_positions(), baxter.joint_velocities()
    kinetic1 = 0.5 * v1 @ pin.crba(model, data, q1) @ v1
    assert kinetic1 < kinetic0  # a plastic stop takes energy out, never puts it in
    # The coupled joints of the right arm feel the reaction of the stop.
    assert np.abs(v1[RIGHT] - v[RIGHT])[[0, 1, 2, 3]].max() > 1e-3
    for _ in range(100):  # stays at the limit while pushed into it
        report = baxter.step_torque(DT, baxter.gravity_torque() - baxter.spring_torque() + 5.0 * (np.arange(14) == 11))
        assert baxter.joint_positions()[11] == baxter_model.upper[11]
    assert report.joint_limited


def test_hold_without_reference_comes_to_rest_and_stays(baxter, baxter_model, rng):
    baxter.set_state(baxter_model.q_home, rng.uniform(-0.3, 0.3, 14))
    baxter.hold()
    latched = baxter.tool_pose()
    for _ in range(3000):
        report = baxter.step(DT, None, mode="hold")
        assert not (report.effort_limited or report.joint_limited)
    assert report.mode == "hold"
    assert np.linalg.norm(baxter.tool_velocity()) < 1e-4
    assert np.abs(baxter.joint_velocities()).max() < 1e-3
    assert np.linalg.norm(baxter.tool_pose()[:3] - latched[:3]) < 1e-3
    rest = baxter.tool_pose()
    for _ in range(2000):
        baxter.step(DT, None, mode="track")  # no reference: holds
    assert np.linalg.norm(baxter.tool_pose()[:3] - rest[:3]) < 1e-5
    assert _quaternion_angle(baxter.tool_pose()[3:], rest[3:]) < 1e-4


def test_an_unreachable_target_does_not_run_away(baxter, baxter_model):
    start = baxter.tool_pose()
    target = start.copy()
    target[:3] = [1.8, -1.6, 0.9]  # about 2.4 m away: out of reach
    distance0 = np.linalg.norm(target[:3] - start[:3])
    for _ in range(3000):
        baxter.step(DT, target, 100.0 * np.eye(6), 20.0 * np.eye(6))
        q, v = baxter.joint_positions(), baxter.joint_velocities()
        assert np.all(np.isfinite(q)) and np.all(np.isfinite(v))
        assert np.all(q >= baxter_model.lower) and np.all(q <= baxter_model.upper)
        assert np.all(np.abs(v) <= baxter_model.velocity_limit)
        assert np.all(np.abs(baxter.commanded_effort()) <= baxter_model.effort_limit)
    assert np.linalg.norm(target[:3] - baxter.tool_pose()[:3]) < distance0  # reached toward it
    for _ in range(5000):  # reference gone: settles (measured: below 1e-4 rad/s within 5 s for five such targets)
        baxter.step(DT, None)
    assert np.abs(baxter.joint_velocities()).max() < 1e-3


def test_left_arm_ik_reaches_a_sampled_reachable_pose(baxter, rng):
    pose = baxter.random_reachable_surface_pose(rng)
    assert np.all(pose[:3] >= [0.5, -0.15, -0.3]) and np.all(pose[:3] <= [0.65, 0.1, -0.1])
    assert pose[3] >= 0 and np.linalg.norm(pose[3:]) == pytest.approx(1.0)
    right_before = baxter.joint_positions()[RIGHT]
    result = baxter.set_frame_target("surface", pose)
    assert result.success, result.message
    assert result.position_error < 1e-4 and result.orientation_error < 1e-3
    for _ in range(4000):  # set point at 0.5 rad/s, then the PD settles
        baxter.step(DT, None, mode="hold")
    surface = baxter.frame_poses()["surface"]
    assert np.linalg.norm(surface[:3] - pose[:3]) < 1e-3
    assert np.degrees(_quaternion_angle(surface[3:], pose[3:])) < 0.1
    np.testing.assert_allclose(baxter.joint_positions()[RIGHT], right_before, atol=1e-3)  # the probe held


def test_left_arm_ik_reports_an_unreachable_pose(baxter):
    left_before = baxter.joint_positions()[LEFT]
    result = baxter.set_frame_target("surface", np.array([1.5, 1.5, 0.5, 1.0, 0.0, 0.0, 0.0]))
    assert not result.success
    assert result.position_error > 0.1
    assert "out of the left arm's reach" in result.message
    for _ in range(200):
        baxter.step(DT, None)
    np.testing.assert_allclose(baxter.joint_positions()[LEFT], left_before, atol=1e-6)  # target unchanged


def test_invalid_inputs_are_rejected(baxter):
    with pytest.raises(KeyError, match=r"unknown task frame 'probe': the left arm carries 'surface'"):
        baxter.set_frame_target("probe", np.r_[0.6, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    with pytest.raises(ValueError, match=r"pose must be a finite \(p, q\) of shape \(7,\) with a non-zero quaternion"):
        baxter.set_frame_target("surface", np.zeros(7))
    with pytest.raises(ValueError, match=r"unknown mode 'servo': expected one of 'track', 'hold', 'free'"):
        baxter.step(DT, None, mode="servo")
    with pytest.raises(ValueError, match=r"q must be a finite array of shape \(14,\), got shape \(19,\)"):
        baxter.set_state(np.zeros(19))
    with pytest.raises(ValueError, match=r"inertia_damping must be a positive finite number, got 0.0"):
        Baxter(inertia_damping=0.0)
    with pytest.raises(ValueError, match=r"probe_offset must be in \[0, 0.5\] m, got -0.1"):
        build_baxter_model(probe_offset=-0.1)


def test_satisfies_the_robot_protocol(baxter_model):
    robot = make_robot("baxter", model=baxter_model)
    assert isinstance(robot, Baxter)
    assert isinstance(robot, Robot)
    assert (robot.space, robot.n_amb, robot.n_tan) == ("pose", 7, 6)
    assert robot.tool_pose().shape == (7,) and robot.tool_velocity().shape == (6,)
    assert robot.joint_positions().shape == (14,)


# -- damped least squares --------------------------------------------------------------------------------------


def test_damped_task_inertia_matches_its_eigen_form_and_the_inverse_away_from_singularity(rng):
    basis, _ = np.linalg.qr(rng.normal(size=(6, 6)))
    eigenvalues = np.array([1e-6, 0.05, 0.2, 1.0, 12.0, 25.0])  # one direction nearly lost
    inverse_inertia = basis @ np.diag(eigenvalues) @ basis.T
    damping = 0.01
    out = np.empty((6, 6))
    damped_task_inertia(inverse_inertia, damping, out=out)
    expected = basis @ np.diag(eigenvalues / (eigenvalues**2 + damping**2)) @ basis.T
    np.testing.assert_allclose(out, expected, rtol=0, atol=1e-9)
    assert np.linalg.eigvalsh(out).max() <= 1 / (2 * damping) + 1e-9  # bounded by 1 / (2 lambda)

    regular = basis @ np.diag([*eigenvalues[1:].tolist(), 3.0]) @ basis.T
    damped_task_inertia(regular, 1e-4, out=out)
    np.testing.assert_allclose(out, np.linalg.inv(regular), rtol=1e-4, atol=1e-6)
