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
    from services.cli import main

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
