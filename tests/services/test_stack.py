"""teleassist_services.stack and the launcher's flags: which robot runs which scenario, and the robot's flags reaching
the arm
simulation and the console (parsed by their own command lines)."""

from __future__ import annotations

import pytest

from teleassist_services.arm_simulation.__main__ import parse_args as parse_arm
from teleassist_services.cli import main as cli
from teleassist_services.operator_console.__main__ import parse as parse_console
from teleassist_services.stack import StackSettings, UrdfSource, scenario_robots, service_commands


def test_a_robot_runs_the_scenarios_of_its_space_and_frames():
    assert scenario_robots("planar-ndt") == ("planar",)
    assert scenario_robots("ndt") == ("baxter", "panda", "ur5", "xarm7", "kinova", "z1", "bravo7", "urdf")
    assert scenario_robots("baxter-ndt") == scenario_robots("ndt")
    assert scenario_robots("plug") == ("baxter-plug",)


def test_the_scenario_runs_on_the_robot_asked_for_and_the_console_draws_it():
    commands = service_commands(StackSettings(scenario="ndt", robot="panda"))
    assert parse_arm(commands["arm-simulation"]).robot == "panda"
    assert parse_console(commands["operator-console"]).robot == "panda"
    default = service_commands(StackSettings(scenario="baxter-ndt"))
    assert parse_arm(default["arm-simulation"]).robot == "baxter"
    assert "--robot" not in default["operator-console"]  # the view picks it from the arm's state, as compose's


def test_across_the_link_the_console_runs_a_twin_and_the_robot_router_thins_the_link():
    operator = service_commands(StackSettings(scenario="ndt", site="operator", api_url="http://robot:8001"))
    console = parse_console(operator["operator-console"])
    assert console.twin and console.robot == "baxter" and console.upload_url == "http://robot:8001"
    scripted = service_commands(StackSettings(scenario="ndt", robot="panda", site="operator", console="paper"))
    assert (parse_console(scripted["operator-console"]).robot, parse_console(scripted["operator-console"]).twin) \
        == ("panda", True)
    assert "--twin" not in service_commands(StackSettings(scenario="ndt"))["operator-console"]  # one site: no link
    robot = service_commands(StackSettings(site="robot", link_listen="tls/10.0.0.2:7447", link_interface="eth1",
                                           link_state_hz=20.0))
    router = robot["zenoh-router"]
    assert router[router.index("--link-interface") + 1] == "eth1" and "tls/10.0.0.2:7447" in router
    assert router[router.index("--link-state-hz") + 1] == "20"
    assert "--link-interface" not in service_commands(StackSettings(site="robot"))["zenoh-router"]


def test_a_urdf_reaches_the_arm_and_the_console_with_its_frames(tmp_path):
    urdf = UrdfSource(str(tmp_path / "arm.urdf"), "tool0", "base_link", ("finger_1", "finger_2"), (-0.5, 1.0, 0.25))
    commands = service_commands(StackSettings(scenario="ndt", robot="urdf", urdf=urdf))
    arm, console = parse_arm(commands["arm-simulation"]), parse_console(commands["operator-console"])
    assert (arm.robot, arm.urdf, arm.tool_frame, arm.base_frame, arm.locked_joints, arm.home) == (
        "urdf", urdf.path, "tool0", "base_link", ("finger_1", "finger_2"), (-0.5, 1.0, 0.25))
    assert console.robot == "urdf" and console.urdf_arm == urdf.kwargs() == {
        "path": urdf.path, "tool_frame": "tool0", "base_frame": "base_link", "locked_joints": ("finger_1", "finger_2"),
        "home": (-0.5, 1.0, 0.25)}


@pytest.mark.parametrize(("settings", "match"), [
    (StackSettings(scenario="plug", robot="panda"),  # no socket frame
     r"robot 'panda' does not run scenario 'plug' \(its task frames differ\); robots that do: baxter-plug"),
    (StackSettings(scenario="baxter-ndt", robot="panda"),  # the old name is Baxter's
     r"scenario 'baxter-ndt' is 'ndt' on Baxter: use --scenario ndt --robot panda"),
    (StackSettings(scenario="ndt", robot="urdf"), r"robot 'urdf' needs the arm's URDF"),  # which file?
    (StackSettings(scenario="ndt", robot="mars"),  # not registered
     r"unknown robot 'mars': expected one of 'planar', 'baxter'"),
    (StackSettings(scenario="wipe"), r"unknown scenario 'wipe'"),
])
def test_service_commands_refuse_a_robot_that_does_not_run_the_scenario(settings, match):
    with pytest.raises(ValueError, match=match):
        service_commands(settings)


@pytest.mark.parametrize(("argv", "message"), [
    (["--scenario", "plug", "--robot", "ur5"], "robot 'ur5' does not run scenario 'plug'"),  # no socket frame
    (["--scenario", "ndt", "--robot", "urdf"], "--robot urdf needs --urdf PATH and --tool-frame NAME"),  # no file
    (["--scenario", "ndt", "--robot", "panda", "--urdf", "a.urdf"], "--urdf is for --robot urdf, not panda"),
    (["--scenario", "ndt", "--tool-frame", "t"], "--tool-frame is for --robot urdf, not baxter"),  # the default
    (["--scenario", "ndt", "--robot", "urdf", "--urdf", "a.urdf", "--tool-frame", "t", "--home", "x"],
     "--home must be joint angles Q1,Q2,... in rad, got 'x'"),  # not numbers
])
def test_demo_and_up_refuse_bad_robot_flags_before_starting_anything(argv, message, caplog, tmp_path):
    for command in ("demo", "up"):
        caplog.clear()
        assert cli([command, *argv, "--out" if command == "demo" else "--workdir", str(tmp_path)]) == 2
        assert message in caplog.text, command
