"""The robot registry against the robots themselves: every entry builds, and its space and frames are the robot's."""

from __future__ import annotations

import math
import re

import numpy as np
import pytest

from teleassist.robots import ROBOT_NAMES, Robot, make_robot
from teleassist.robots.registry import _ARMS, REGISTRY, robot_entry
from teleassist.robots.urdf_arm import ARMS, builtin_urdf_path

UR5 = {"path": builtin_urdf_path("ur5"), "tool_frame": "tool0", "home": ARMS["ur5"].home}


@pytest.fixture(scope="module")
def robots() -> dict[str, Robot]:
    return {name: make_robot(name, **(UR5 if REGISTRY[name].needs_urdf else {})) for name in ROBOT_NAMES}


@pytest.mark.parametrize("name", ROBOT_NAMES)
def test_every_entry_builds_and_agrees_with_its_robot(robots, name):
    entry, robot = REGISTRY[name], robots[name]
    assert isinstance(robot, Robot) and entry.name == name
    assert (robot.space, robot.n_amb) == (entry.space, entry.n_amb)
    poses = robot.frame_poses()
    assert tuple(poses) == entry.frames and entry.carried_frame in entry.frames
    assert all(pose.shape == (entry.n_amb,) for pose in poses.values())
    assert entry.surface_problem(poses[entry.carried_frame]) is None  # the robot's own default passes the check
    assert entry.drawing in ("planar", "baxter", "urdf")  # the keys the console's 3D view maps to a drawing
    assert robot.tool_pose().shape == (entry.n_amb,)


def test_the_built_in_arms_are_all_registered():
    assert tuple(ARMS) == _ARMS
    assert [n for n in ROBOT_NAMES if REGISTRY[n].drawing == "urdf" and not REGISTRY[n].needs_urdf] == list(ARMS)


def test_the_generic_urdf_entry_builds_the_same_arm_as_the_built_in():
    generic, builtin = make_robot("urdf", **UR5), make_robot("ur5")
    np.testing.assert_allclose(generic.tool_pose(), builtin.tool_pose(), atol=1e-12)
    assert generic.jacobian_condition() == pytest.approx(builtin.jacobian_condition(), rel=1e-12)


@pytest.mark.parametrize("name", ["ur10", "", "Planar"])  # unknown, empty, wrong case
def test_unknown_names_get_an_error_listing_the_names(name):
    listed = ", ".join(map(repr, ROBOT_NAMES))
    for call in (robot_entry, make_robot):
        with pytest.raises(ValueError, match=f"unknown robot {name!r}: expected one of {listed}".replace("(", r"\(")):
            call(name)


@pytest.mark.parametrize(
    ("name", "values", "match"),
    [
        ("planar", (0.1, 0.2, 0.3), None),  # a planar pose
        ("planar", (0.1, 0.2), r"surface for the planar robot must be 3 finite numbers \(x, y, angle\)"),  # short
        ("planar", (0.1, 0.2, math.nan), r"3 finite numbers"),  # NaN
        ("panda", (0.3, 0.0, 0.3, 1.0, 0.0, 0.0, 0.0), None),  # a pose
        ("panda", (0.3, 0.0, 0.3), r"surface for the panda robot must be 7 finite numbers \(x, y, z, qw"),  # planar
        ("baxter", (0.6, 0.3, 0.0, 2.0, 0.0, 0.0, 0.0), r"surface quaternion \(qw, qx, qy, qz\) must have unit"),
        ("baxter-plug", (0.6, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0), r"unit norm"),  # every pose robot checks the norm
        ("urdf", (0.6, 0.3, 0.0, 0.0, 0.6, 0.0, 0.8), None),  # unit, not identity
    ],
)
def test_the_surface_check_comes_from_the_space(name, values, match):
    problem = robot_entry(name).surface_problem(values)
    if match is None:
        assert problem is None
    else:
        assert problem is not None and re.search(match, problem)


def test_teleassist_robots_lists_every_robot_with_its_condition_at_home(robots, capsys):
    from teleassist_services.cli import main

    assert main(["robots"]) == 0
    lines = {line.split()[0]: line for line in capsys.readouterr().out.splitlines()}
    assert list(lines) == list(ROBOT_NAMES)
    for name, robot in robots.items():
        entry = REGISTRY[name]
        assert f" {entry.space} " in lines[name] and ",".join(entry.frames) in lines[name]
        if hasattr(robot, "jacobian_condition") and not entry.needs_urdf:
            assert f"condition {robot.jacobian_condition():.1f} at home" in lines[name]
    assert lines["panda"].endswith("7 DOF, condition 8.2 at home")  # docs/design/urdf-arm.md, the built-ins


@pytest.mark.parametrize("name", [n for n in ROBOT_NAMES if REGISTRY[n].drawing == "urdf"])
def test_a_urdf_arms_default_surface_is_within_reach(robots, name):
    # The tool reaches the point 0.1 m along the surface's normal with its home orientation (inverse kinematics).
    arm = robots[name]
    surface, home = arm.frame_poses()["surface"], arm.tool_pose()
    assert surface[0] ** 2 + surface[1] ** 2 > 0.1**2  # in m: out in front of the base's axis, not on it
    tool = np.concatenate((surface[:3] + np.array([0.0, 0.0, 0.1]), home[3:]))
    try:
        assert arm.place_tool(tool).success
    finally:
        arm.reset()


# -- every registered arm: gravity compensation, the closed loop's stiffness, limits ---------------------------
DT = 1e-3  # in s
ARM_NAMES = [name for name in ROBOT_NAMES if REGISTRY[name].space == "pose"]  # Baxter's, the URDF arms, "urdf"


def _limits(arm):
    """Position (bounded joints), velocity and effort limits of a URDF arm or Baxter, as (q indices, lo, hi, v, e)."""
    return arm._bounded_q, arm.lower, arm.upper, arm.velocity_limit, arm.effort_limit


@pytest.mark.parametrize("name", ARM_NAMES)
def test_gravity_compensation_holds_every_arm_still_at_home(robots, name):
    arm = robots[name]
    arm.reset()
    start = arm.tool_pose()
    for _ in range(2000):  # 2 s
        report = arm.step(DT, None, mode="free")
        assert not (report.undone or report.effort_limited or report.joint_limited)
    assert np.linalg.norm(arm.tool_pose()[:3] - start[:3]) < 1e-4  # in m: 0.1 mm


@pytest.mark.parametrize("name", ARM_NAMES)
def test_the_closed_loop_stiffness_is_the_reference_along_each_axis(robots, name):
    """A steady wrench w at the tool against a fixed reference: at rest the impedance balances it, K e = -A w with
    A = J M^-1 J^T computed here from a fresh Pinocchio data at the final configuration (M that of the plant, which
    adds dt B: its damping is implicit), so the measured stiffness along axis i is -(A w)_i / e_i."""
    import pinocchio as pin

    arm = robots[name]
    stiffness = np.array([300.0, 400.0, 500.0, 60.0, 80.0, 100.0])  # in 1/s^2, a different one per axis
    K, D = np.diag(stiffness), np.diag(2.0 * np.sqrt(stiffness))  # critically damped (unit mass)
    model = arm._pin_model
    joints = arm._tool_v
    arm.reset()
    data = model.createData()
    J = pin.computeFrameJacobian(model, data, arm.joint_positions(), arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
    J = J[:, joints]
    mobility = J @ np.linalg.solve(pin.crba(model, data, arm.joint_positions())[np.ix_(joints, joints)], J.T)
    # Pushes sized for a small displacement along their axis at home (1 mm, 0.01 rad: the linear regime), whatever
    # the arm's inertia: K_ii e_i = -(A w)_i. (Baxter's probe under a 5 mm one along z, 12.7 N, never settles.)
    push = stiffness * np.array([1e-3, 1e-3, 1e-3, 0.01, 0.01, 0.01]) / np.diag(mobility)  # in N, N m
    for axis in range(6):
        arm.reset()
        target = arm.tool_pose()
        wrench = np.zeros(6)
        wrench[axis] = push[axis]
        arm.apply_external_wrench(wrench)
        for _ in range(4000):  # 4 s
            arm.step(DT, target, K, D)
        arm.apply_external_wrench(np.zeros(6))
        q = arm.joint_positions()
        data = model.createData()
        pin.computeJointJacobians(model, data, q)
        placement = pin.updateFramePlacement(model, data, arm.tool_frame_id)
        J = pin.getFrameJacobian(model, data, arm.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, joints]
        M = pin.crba(model, data, q)[np.ix_(joints, joints)] + DT * np.diag(arm.joint_damping[joints])
        rotation = pin.Quaternion(*target[3:]).toRotationMatrix()
        error = np.concatenate((target[:3] - placement.translation, pin.log3(rotation @ placement.rotation.T)))
        assert np.linalg.norm(arm.tool_velocity()) < 1e-4, "not at rest"  # in m/s and rad/s
        measured = -(J @ np.linalg.solve(M, J.T @ wrench))[axis] / error[axis]
        assert measured == pytest.approx(stiffness[axis], rel=0.1), f"axis {axis}"


@pytest.mark.parametrize("name", ARM_NAMES)
def test_limits_hold_under_a_reference_far_outside_the_workspace(robots, name):
    arm = robots[name]
    arm.reset()
    target = arm.tool_pose()
    target[:3] += [2.0, -1.5, 1.0]  # about 2.7 m away
    bounded, lower, upper, velocity_limit, effort_limit = _limits(arm)
    limited = False
    for _ in range(2000):  # 2 s
        report = arm.step(DT, target, 400.0 * np.eye(6), 40.0 * np.eye(6))
        q, v = arm.joint_positions(), arm.joint_velocities()
        assert not report.undone and np.all(np.isfinite(q)) and np.all(np.isfinite(v))
        assert np.all(q[bounded] >= lower) and np.all(q[bounded] <= upper)
        assert np.all(np.abs(v) <= velocity_limit)
        assert np.all(np.abs(arm.commanded_effort()) <= effort_limit * (1 + 1e-12))
        limited |= report.effort_limited or report.joint_limited or report.velocity_limited
    assert limited  # it ran into a limit, and said so
    assert np.linalg.norm(target[:3] - arm.tool_pose()[:3]) < 2.7  # and reached toward the target
