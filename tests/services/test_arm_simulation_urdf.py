"""The arm-simulation service with URDF arms (a built-in by name, and any URDF by path), run for real at 1 kHz.

As tests/services/test_arm_simulation.py (whose harness this uses): the service's ``main`` in a thread, this test
as its peers over real Zenoh. The fixed point of the impedance is the reference; a stale one holds the latched pose.
"""

from __future__ import annotations

import re

import numpy as np
import pytest
from test_arm_simulation import ReferenceStream, start_arm  # noqa: F401  (start_arm: the fixture)

from teleassist.messages import ArmState, StatusCode, TaskFrames
from teleassist.robots.urdf_arm import ARMS, builtin_urdf_path
from teleassist_services.arm_simulation.__main__ import parse_args

K_TRACK = 100.0 * np.eye(6)  # 1/s^2, critically damped with D_TRACK (omega = 10 rad/s)
D_TRACK = 20.0 * np.eye(6)  # 1/s
OFFSET = np.array([0.02, -0.02, 0.01])  # in m: 3 cm from the tool at home

UR5 = {"robot": "urdf", "urdf": builtin_urdf_path("ur5"), "tool_frame": "tool0", "home": ARMS["ur5"].home}
ROBOTS = [
    ({"robot": "panda"}, 7),  # a built-in arm by name
    (UR5, 6),  # any URDF by path: example-robot-data's UR5, home given
]


def errors(state: ArmState, target: np.ndarray) -> tuple[float, float]:
    """Position error (m) and rotation angle (rad) of a pose state against ``target``."""
    dot = min(1.0, abs(float(state.pose[3:] @ target[3:])))
    return float(np.linalg.norm(state.pose[:3] - target[:3])), 2.0 * float(np.arccos(dot))


def test_the_generic_urdf_arm_from_the_command_line():
    argv = ["--robot", "urdf", "--urdf", UR5["urdf"], "--tool-frame", "tool0",
            "--home", ",".join(map(str, UR5["home"])), "--locked-joints", "a,b", "--locked-joints", "c"]
    config = parse_args(argv, environ={})
    assert (config.robot, config.urdf, config.tool_frame, config.base_frame) == ("urdf", UR5["urdf"], "tool0", None)
    assert config.home == UR5["home"] and config.locked_joints == ("a", "b", "c")


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--robot", "urdf", "--tool-frame", "tool0"], r"--robot urdf needs --urdf PATH and --tool-frame NAME"),
        (["--robot", "panda", "--tool-frame", "x"], r"--tool-frame, .* are for --robot urdf, not panda"),  # built-in
        (["--robot", "panda", "--surface", "0.3,0,0.3,2,0,0,0"], r"surface quaternion .* must have unit norm"),
    ],
)
def test_urdf_settings_errors_exit_with_a_usage_message(argv, match, capsys):
    with pytest.raises(SystemExit, match="2"):
        parse_args(argv, environ={})
    assert re.search(match, capsys.readouterr().err)


@pytest.mark.parametrize(("settings", "n_q"), ROBOTS)
def test_tracks_a_reference_3_cm_away_and_holds_on_a_stale_one(start_arm, settings, n_q):  # noqa: F811
    arm = start_arm(state_rate_hz=200.0, **settings)
    home = arm.first_state
    assert home.space == "pose" and home.joint_positions.shape == (n_q,)
    frames: TaskFrames = arm.frames.wait_for(lambda f: True, "the first TaskFrames", start=0)
    assert frames.space == "pose" and frames.names == ["surface"]
    # The surface's default: world-aligned, 0.15 m below the tool at home (the arm rests there).
    np.testing.assert_allclose(frames.poses[0], [*(home.pose[:3] - [0.0, 0.0, 0.15]), 1.0, 0.0, 0.0, 0.0],
                               atol=1e-4)

    target = home.pose.copy()
    target[:3] += OFFSET
    stream = ReferenceStream(arm, target, K_TRACK, D_TRACK, space="pose")
    try:
        converged = arm.states.wait_for(
            lambda s: s.reference_seq >= 0 and errors(s, target)[0] < 2e-3 and errors(s, target)[1] < 0.01,
            "the tool within 2 mm and 0.01 rad of the reference")
        settled = arm.states.wait_for(lambda s: errors(s, target)[0] < 1e-4, "the tool within 0.1 mm")
    finally:
        stream.stop()
    assert converged.mode == "track" and converged.status == StatusCode.NO_WARNING
    assert settled.status == StatusCode.NO_WARNING

    stale = arm.states.wait_for(lambda s: s.status == StatusCode.STALE_REFERENCE, "status STALE_REFERENCE")
    rest = arm.states.collect(0.3)
    assert rest and all(s.status == StatusCode.STALE_REFERENCE for s in rest), "the status must stay stale"
    drift = max(float(np.linalg.norm(s.pose[:3] - stale.pose[:3])) for s in rest)
    assert drift < 1e-3, f"the arm moved {drift} m while holding on a stale reference"
    health = arm.health()
    assert health.detail.startswith(f"{settings['robot']} robot at 1000 Hz")
    counters = health.counters
    assert counters["stale_ticks"] > 0 and counters["references_rejected"] == 0
    assert counters["effort_limited_ticks"] == counters["joint_bound_ticks"] == counters["steps_undone"] == 0
    arm.stop()
