"""UrdfArm against independent references: hand-derived dynamics, Pinocchio's own energies, Hooke's law."""

from __future__ import annotations

import math

import numpy as np
import pinocchio as pin
import pytest

from teleassist.robots import Robot
from teleassist.robots.impedance import damped_task_inertia, impedance_acceleration
from teleassist.robots.urdf_arm import ARMS, UrdfArm, _task_acceleration, builtin_urdf_path

DT = 1e-3  # in s
K_TRACK, D_TRACK = 400.0 * np.eye(6), 40.0 * np.eye(6)  # omega = 20 rad/s, critically damped (unit mass)


@pytest.fixture(scope="module")
def arms() -> dict[str, UrdfArm]:
    return {name: UrdfArm.from_name(name) for name in ARMS}


def _run(arm: UrdfArm, seconds: float, *args, **kwargs):
    return [arm.step(DT, *args, **kwargs) for _ in range(round(seconds / DT))]


@pytest.mark.parametrize("name", list(ARMS))
def test_every_builtin_loads_with_its_home_inside_the_limits_and_well_conditioned(arms, name):
    arm = arms[name]
    arm.reset()
    assert isinstance(arm, Robot)
    q = arm.q_home[arm._bounded_q]
    assert np.all(q - arm.lower >= 0.3) and np.all(arm.upper - q >= 0.3)  # in rad, clear of every limit
    assert arm.jacobian_condition() < 20.0  # singular_condition is 40
    assert np.all(np.abs(arm.gravity_torque()) < 0.8 * arm.effort_limit)  # the motors hold the arm at home
    # The condition number against numpy's SVD of an independent Jacobian.
    model, data = arm.model, arm.model.createData()
    pin.computeJointJacobians(model, data, arm.q_home)
    J = pin.getFrameJacobian(model, data, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
    assert arm.jacobian_condition() == pytest.approx(np.linalg.cond(J), rel=1e-6)


@pytest.mark.parametrize("name", list(ARMS))
def test_free_mode_compensates_gravity_and_the_arm_stays_still(arms, name):
    arm = arms[name]
    arm.reset()
    start = arm.tool_pose()
    reports = _run(arm, 1.0, mode="free")
    assert np.linalg.norm(arm.tool_pose()[:3] - start[:3]) < 1e-6  # in m, over 1 s
    assert all(r.mode == "free" and not (r.effort_limited or r.joint_limited or r.undone) for r in reports)


@pytest.mark.parametrize("name", ["panda", "ur5", "xarm7", "kinova"])  # kinova: continuous joints
def test_the_impedance_converges_to_a_target_5_cm_away(arms, name):
    arm = arms[name]
    arm.reset()
    target = arm.tool_pose()
    target[:3] += [0.03, -0.03, 0.0283]  # 5 cm
    reports = _run(arm, 2.0, target, K_TRACK, D_TRACK)
    assert np.linalg.norm(arm.tool_pose()[:3] - target[:3]) < 1e-3  # in m
    assert not any(r.effort_limited or r.joint_limited or r.near_singular or r.undone for r in reports)
    error_rotation = pin.Quaternion(*arm.tool_pose()[3:]).conjugate() * pin.Quaternion(*target[3:])
    assert pin.log3(error_rotation.toRotationMatrix()) == pytest.approx(np.zeros(3), abs=1e-3)  # in rad


@pytest.mark.parametrize("name", ["panda", "ur5"])
def test_the_steady_wrench_against_an_external_force_is_hookes(arms, name):
    # At rest, J^T (Lambda K e) balances J^T f: the unit-mass stiffness K times the task inertia Lambda, computed
    # here independently as (J M^-1 J^T)^-1 from a fresh Pinocchio data at the final configuration.
    arm = arms[name]
    arm.reset()
    target = arm.tool_pose()
    force = np.array([3.0, -2.0, 4.0, 0.0, 0.0, 0.0])  # in N, N m
    arm.apply_external_wrench(force)
    _run(arm, 3.0, target, K_TRACK, D_TRACK)
    arm.apply_external_wrench(np.zeros(6))
    model, data, q = arm.model, arm.model.createData(), arm.joint_positions()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    J = pin.getFrameJacobian(model, data, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
    task_inertia = np.linalg.inv(J @ np.linalg.inv(pin.crba(model, data, q)) @ J.T)
    placement = data.oMf[arm.tool_frame_id]
    error = np.concatenate((target[:3] - placement.translation,
                            pin.log3(pin.Quaternion(*target[3:]).toRotationMatrix() @ placement.rotation.T)))
    assert np.linalg.norm(arm.tool_velocity()) < 1e-6
    assert np.linalg.norm(error[:3]) > 1e-3  # the force moved the tool
    wrench = task_inertia @ (K_TRACK @ error)
    assert np.linalg.norm(wrench + force) < 0.01 * np.linalg.norm(force)


@pytest.mark.parametrize("name", ["panda", "kinova"])  # 7 joints; 6 joints, 3 of them continuous
def test_the_compiled_task_acceleration_matches_its_numpy_reference(arms, name, rng):
    arm = arms[name]
    model, data = arm.model, arm.model.createData()
    q = pin.randomConfiguration(model, pin.neutral(model) - 1.0, pin.neutral(model) + 1.0)
    v = rng.normal(size=model.nv)
    pin.computeJointJacobians(model, data, q)
    placement = pin.updateFramePlacement(model, data, arm.tool_frame_id)
    J = pin.getFrameJacobian(model, data, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
    minv = pin.computeMinverse(model, data, q)
    target_rotation = placement.rotation @ pin.exp3(rng.normal(size=3) * 0.3)
    quaternion = pin.Quaternion(target_rotation)
    target = np.r_[placement.translation + rng.normal(size=3) * 0.05, quaternion.w, quaternion.x, quaternion.y,
                   quaternion.z]
    A = rng.normal(size=(6, 6))
    K, D = A @ A.T, np.diag(rng.uniform(1.0, 40.0, 6))
    q_delta = pin.difference(model, q, arm.q_home)
    joint, task, squares = np.zeros((11, model.nv)), np.zeros((7, 6)), np.zeros((3, 6, 6))  # countdown 0
    squares[1] = np.eye(6)  # no previous eigenvectors
    joint[0], joint[1], joint[2] = q_delta, 25.0, 10.0  # q_home - q, the posture gains
    condition = _task_acceleration(J, minv, placement.rotation, placement.translation, target, v, K, D, arm.q_home, q,
                                   False, 0.01, joint, task, squares, np.empty((6, model.nv)))
    qdd, tool_velocity = joint[4], task[4]
    np.testing.assert_allclose(tool_velocity, J @ v, rtol=1e-12, atol=1e-12)
    error = np.r_[target[:3] - placement.translation, pin.log3(target_rotation @ placement.rotation.T)]
    accel = impedance_acceleration(error, J @ v, K, D, out=np.empty(6))
    posture = 25.0 * q_delta - 10.0 * v
    inertia = damped_task_inertia(J @ minv @ J.T, 0.01, out=np.empty((6, 6)))
    # A^2 + lambda^2 I has a condition number up to ~1e8 here: two Cholesky solves agree to ~1e-8 relative.
    np.testing.assert_allclose(qdd, posture + minv @ J.T @ inertia @ (accel - J @ posture), rtol=1e-7, atol=1e-9)
    assert condition == pytest.approx(np.linalg.cond(J), rel=1e-9)


@pytest.mark.parametrize("name", ["panda", "kinova"])
def test_the_forward_dynamics_is_pinocchios_aba(arms, name, rng):
    """The plant reuses the controller's M^-1 and inverse dynamics; one tick must equal ABA on the plant's model
    (armature + dt B, the implicit damping) under the torque it applied, the damping and the external wrench."""
    arm = arms[name]
    model = arm.model
    plant = model.copy()
    plant.armature = model.armature + DT * arm.joint_damping
    wrench = np.array([2.0, -1.0, 3.0, 0.1, -0.2, 0.1])  # in N, N m
    for step in ("torque", "track"):
        arm.reset()
        q0 = pin.integrate(model, arm.q_home, rng.uniform(-0.1, 0.1, model.nv))
        v0 = rng.uniform(-0.2, 0.2, model.nv)
        arm.set_state(q0, v0)
        arm.apply_external_wrench(wrench)
        target = arm.tool_pose()
        target[:3] += [0.01, -0.02, 0.01]
        if step == "torque":
            arm.step_torque(DT, arm.gravity_torque() + rng.uniform(-1.0, 1.0, model.nv))
        else:
            assert not arm.step(DT, target, K_TRACK, D_TRACK).effort_limited
        J = pin.computeFrameJacobian(model, model.createData(), q0, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
        tau = arm.commanded_effort() - arm.joint_damping * v0 + J.T @ wrench
        expected = v0 + DT * pin.aba(plant, plant.createData(), q0, v0, tau)
        np.testing.assert_allclose(arm.joint_velocities(), expected, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(arm.joint_positions(), pin.integrate(model, q0, DT * expected), atol=1e-12)
    arm.apply_external_wrench(np.zeros(6))


def test_torques_never_exceed_the_effort_limits(arms):
    arm = arms["panda"]
    arm.reset()
    target = arm.tool_pose()
    target[:3] += [0.15, 0.1, -0.1]
    limited = 0
    for _ in range(1000):
        report = arm.step(DT, target, 1e4 * np.eye(6), 200.0 * np.eye(6))
        assert np.all(np.abs(arm.commanded_effort()) <= arm.effort_limit * (1 + 1e-12))
        limited += report.effort_limited
    assert limited > 0


def test_joints_stop_at_their_position_limits(arms):
    arm = arms["panda"]
    arm.reset()
    push = np.zeros(7)
    push[3] = 20.0  # in N m, the elbow toward its upper limit (-0.07 rad)
    reports = []
    for _ in range(2000):
        reports.append(arm.step_torque(DT, arm.gravity_torque() + push))
        assert np.all(arm.joint_positions()[arm._bounded_q] <= arm.upper)
        assert np.all(arm.joint_positions()[arm._bounded_q] >= arm.lower)
    assert any(r.joint_limited for r in reports)
    assert arm.joint_positions()[3] == pytest.approx(arm.upper[3])
    assert arm.joint_velocities()[3] == pytest.approx(0.0, abs=1e-9)


def test_near_a_singular_pose_the_step_stays_finite_and_is_flagged(arms):
    arm = arms["ur5"]
    q = arm.q_home.copy()
    q[4] = 0.0  # wrist_2 at zero: the wrist_1 and wrist_3 axes align
    arm.set_state(q)
    target = arm.tool_pose()
    target[:3] += [0.0, 0.02, 0.0]
    reports = _run(arm, 0.5, target, K_TRACK, D_TRACK)
    assert reports[0].near_singular and reports[0].condition_number > arm.singular_condition
    assert all(math.isfinite(r.condition_number) or r.near_singular for r in reports)
    assert not any(r.undone for r in reports)
    assert np.all(np.isfinite(arm.joint_positions())) and np.all(np.abs(arm.joint_velocities()) <= arm.velocity_limit)


@pytest.mark.parametrize(
    "reference, gain",
    [
        (np.array([np.nan, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), 400.0),  # a non-finite reference
        (None, 1e308),  # a gain that overflows on a 2 m error
    ],
)
def test_a_non_finite_step_is_undone(arms, reference, gain):
    arm = arms["panda"]
    arm.reset()
    _run(arm, 0.01, mode="hold")
    before = arm.joint_positions()
    if reference is None:
        reference = arm.tool_pose()
        reference[0] += 2.0
    report = arm.step(DT, reference, gain * np.eye(6), gain * np.eye(6))
    assert report.undone
    assert np.array_equal(arm.joint_positions(), before) and not arm.joint_velocities().any()
    assert np.all(np.isfinite(arm.tool_pose()))
    assert not arm.step(DT, mode="hold").undone  # and the arm holds on


def test_hold_latches_the_pose_on_entering_hold(arms):
    arm = arms["panda"]
    arm.reset()
    target = arm.tool_pose()
    target[:3] += [0.02, 0.0, 0.0]
    _run(arm, 0.1, target, K_TRACK, D_TRACK)
    latched = arm.tool_pose()
    assert _run(arm, 0.5, None)[0].mode == "hold"  # track without a reference holds
    assert np.linalg.norm(arm.tool_pose()[:3] - latched[:3]) < 2e-3


def test_energy_is_conserved_without_control_and_damping():
    # UR5 has no joint damping; velocity limits raised so that nothing but gravity acts over the fall, from a pose
    # whose fall (about 100 J) stays clear of the joint limits. Semi-implicit Euler is symplectic: its energy error
    # stays bounded, of order dt (0.8 % of the energy exchanged here; 1.1 % from the home pose, which whips faster).
    model = pin.buildModelFromUrdf(builtin_urdf_path("ur5"))
    model.velocityLimit[:] = 1e3
    arm = UrdfArm(model, "tool0", (0.0, -1.0, 0.5, -1.0, -1.57, 0.0))
    start = arm.energy()
    energies, kinetic = [], []
    for _ in range(1000):
        report = arm.step_torque(DT, np.zeros(6))
        assert not (report.joint_limited or report.velocity_limited)
        energies.append(arm.energy())
        kinetic.append(pin.computeKineticEnergy(model, model.createData(), arm.joint_positions(),
                                                arm.joint_velocities()))
    assert max(kinetic) > 1.0  # in J: the arm really fell
    assert max(abs(e - start) for e in energies) < 0.01 * max(kinetic)


TWO_LINK = """<?xml version="1.0"?>
<robot name="two_link">
  <link name="world_link"/>
  <link name="base"/>
  <joint name="mount" type="fixed">
    <parent link="world_link"/><child link="base"/><origin xyz="0.1 0.2 0.3" rpy="0 0 {yaw}"/>
  </joint>
  <link name="link1">
    <inertial><origin xyz="{c1} 0 0"/><mass value="{m1}"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="{i1}" iyz="0" izz="0.01"/></inertial>
  </link>
  <link name="link2">
    <inertial><origin xyz="{c2} 0 0"/><mass value="{m2}"/>
      <inertia ixx="0.01" ixy="0" ixz="0" iyy="{i2}" iyz="0" izz="0.01"/></inertial>
  </link>
  <link name="tip"/>
  <joint name="shoulder" type="revolute">
    <parent link="base"/><child link="link1"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="10"/>
  </joint>
  <joint name="elbow" type="revolute">
    <parent link="link1"/><child link="link2"/><origin xyz="{l1} 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-3" upper="3" effort="100" velocity="10"/>
  </joint>
  <joint name="tool" type="fixed"><parent link="link2"/><child link="tip"/><origin xyz="{l2} 0 0"/></joint>
</robot>
"""
M1, M2, L1, L2, C1, C2, I1, I2 = 2.0, 1.5, 0.5, 0.4, 0.25, 0.2, 0.03, 0.02  # kg, m, kg m^2
G = 9.81  # in m/s^2


def _hand_dynamics(q1: float, q2: float) -> tuple[np.ndarray, np.ndarray]:
    """Mass matrix and gravity of the 2-link arm turning about y (x along the links at zero, z up).

    The centres of mass are at ``c_i`` along the links; a rotation ``q`` about y sends x to ``(cos q, 0, -sin q)``,
    so their heights are ``-c1 sin q1`` and ``-l1 sin q1 - c2 sin(q1 + q2)``, and ``g = dV/dq`` of
    ``V = m1 G z1 + m2 G z2``.
    """
    c = math.cos(q2)
    m11 = I1 + I2 + M1 * C1**2 + M2 * (L1**2 + C2**2 + 2 * L1 * C2 * c)
    m12 = I2 + M2 * (C2**2 + L1 * C2 * c)
    mass = np.array([[m11, m12], [m12, I2 + M2 * C2**2]])
    g2 = -M2 * G * C2 * math.cos(q1 + q2)
    gravity = np.array([-M1 * G * C1 * math.cos(q1) - M2 * G * L1 * math.cos(q1) + g2, g2])
    return mass, gravity


def _two_link(tmp_path, yaw: float = 0.0, **kwargs) -> UrdfArm:
    path = tmp_path / "two_link.urdf"
    path.write_text(TWO_LINK.format(m1=M1, m2=M2, l1=L1, l2=L2, c1=C1, c2=C2, i1=I1, i2=I2, yaw=yaw))
    return UrdfArm.from_urdf(str(path), "tip", **kwargs)


@pytest.mark.parametrize("q", [(0.0, 0.0), (0.7, -1.2), (-2.0, 2.5)])  # straight, bent, folded back
def test_a_urdf_two_link_arm_matches_its_hand_derived_dynamics(tmp_path, q):
    arm = _two_link(tmp_path, home=(0.0, 0.5))
    arm.set_state(np.array(q))
    mass, gravity = _hand_dynamics(*q)
    np.testing.assert_allclose(arm.mass_matrix(), mass, rtol=0, atol=1e-9)
    np.testing.assert_allclose(arm.gravity_torque(), gravity, rtol=0, atol=1e-9)
    arm.step_torque(DT, np.zeros(2))  # one tick from rest: v = -dt M^-1 g
    np.testing.assert_allclose(arm.joint_velocities(), -DT * np.linalg.solve(mass, gravity), rtol=0, atol=1e-9)


def test_a_base_frame_becomes_the_world(tmp_path):
    yaw = 0.6
    arm = _two_link(tmp_path, yaw=yaw, base_frame="base", home=(0.3, 0.5))
    root = _two_link(tmp_path, yaw=yaw, home=(0.3, 0.5))
    base2root = pin.SE3(pin.utils.rpyToMatrix(0.0, 0.0, yaw), np.array([0.1, 0.2, 0.3]))
    tool2root = base2root * pin.XYZQUATToSE3(np.r_[arm.tool_pose()[:3], arm.tool_pose()[[4, 5, 6, 3]]])
    np.testing.assert_allclose(tool2root.translation, root.tool_pose()[:3], atol=1e-12)
    np.testing.assert_allclose(arm.gravity_torque(), root.gravity_torque(), atol=1e-12)  # gravity turned along


@pytest.mark.parametrize(
    "build, match",
    [
        (lambda p: UrdfArm.from_name("nao"), "unknown arm 'nao': expected one of 'panda'"),  # not built in
        (lambda p: _two_link(p, home=(0.0, 5.0)), r"home \[0.0, 5.0\] is outside the joint limits"),  # beyond 3 rad
        (lambda p: _two_link(p, home=(0.0,)), "home must be 2 finite joint angles"),  # one angle short
        (lambda p: _two_link(p, locked_joints=("wrist",)), r"unknown locked joints \['wrist'\]"),  # no such joint
        (lambda p: _two_link(p, base_frame="link2"), "base frame 'link2' moves with a joint"),  # not fixed
    ],
)
def test_construction_errors_say_what_is_wrong(tmp_path, build, match):
    with pytest.raises(ValueError, match=match):
        build(tmp_path)


def test_an_unknown_tool_frame_is_refused(tmp_path):
    path = tmp_path / "two_link.urdf"
    path.write_text(TWO_LINK.format(m1=M1, m2=M2, l1=L1, l2=L2, c1=C1, c2=C2, i1=I1, i2=I2, yaw=0.0))
    with pytest.raises(ValueError, match="unknown tool frame 'flange'"):
        UrdfArm.from_urdf(str(path), "flange")


@pytest.mark.parametrize("text", ["<robot name='broken'><link name='base'>", "not xml at all", ""])
def test_a_urdf_that_does_not_parse_is_refused(tmp_path, text):
    path = tmp_path / "broken.urdf"
    path.write_text(text)
    with pytest.raises(ValueError, match=r"cannot read the URDF '.*broken.urdf': .* not contain a valid URDF"):
        UrdfArm.from_urdf(str(path), "tool")
    with pytest.raises(ValueError, match=r"cannot read the URDF '.*missing.urdf': no such file"):
        UrdfArm.from_urdf(str(tmp_path / "missing.urdf"), "tool")


def test_place_tool_and_the_surface_frame(arms):
    arm = arms["panda"]
    arm.reset()
    pose = arm.tool_pose()
    pose[:3] += [0.05, 0.05, -0.05]
    result = arm.place_tool(pose)
    assert result.success and np.linalg.norm(arm.tool_pose()[:3] - pose[:3]) < 1e-4
    surface = arm.random_reachable_surface_pose(np.random.default_rng(0))
    assert arm.set_frame_target("surface", surface).success
    np.testing.assert_allclose(arm.frame_poses()["surface"], surface)
    with pytest.raises(KeyError, match="unknown task frame 'socket'"):
        arm.set_frame_target("socket", surface)


def test_the_condition_number_is_reported_every_tenth_tick_and_after_a_placement():
    from teleassist.robots.urdf_arm import CONDITION_EVERY

    arm = UrdfArm.from_name("ur5")
    K, D = 400.0 * np.eye(6), 40.0 * np.eye(6)
    target = arm.tool_pose()
    target[:3] += [0.0, 0.0, 0.3]  # the arm moves: its condition number changes
    reports = [arm.step(1e-3, target, K, D, "track") for _ in range(3 * CONDITION_EVERY)]
    values = [r.condition_number for r in reports]
    for start in range(0, len(values), CONDITION_EVERY):  # constant within each window, new at its start
        assert len(set(values[start:start + CONDITION_EVERY])) == 1, values
    assert values[0] != values[CONDITION_EVERY] != values[2 * CONDITION_EVERY]
    arm.set_state(arm.q_home)
    assert arm.step(1e-3, None, mode="hold").condition_number == pytest.approx(arm.jacobian_condition(), rel=1e-9)
