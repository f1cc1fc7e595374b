"""The operator console without a browser: its scripted mode and its web mode's command loop over real Zenoh,
and the pure parts of the web mode (jogging, plot continuity, input ownership, settings).

The test plays the arm: a perfect tracker whose ``ArmState`` is the newest ``OperatorCommand`` it received (and a
``TaskFrames`` with a fixed surface), on a peer session listening on a free loopback port. Numbers are checked
against analytic facts (the paper script's geometry, ``v dt`` per jog tick, the leash radius) and against scipy's
rotations; the recorded demonstration is checked against what model-training (run for real) stored.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import zenoh
from conftest import poll_until
from scipy.spatial.transform import Rotation

from teleassist import operator_scripts
from teleassist import quaternion as quat
from teleassist.demonstration_io import demonstration_from_json
from teleassist.keys import Keys
from teleassist.messages import ArmState, MessageError, OperatorCommand, TaskFrames
from teleassist.spaces import PLANAR, POSE, euclidean, wrap_angle
from teleassist.transport import ZenohOptions, publisher_latest
from teleassist_services.operator_console.__main__ import parse
from teleassist_services.operator_console.display import (
    ContinuousOrientation,
    continuous_rotvec,
    dof_labels,
    unwrap_angle,
)
from teleassist_services.operator_console.jog import JogIntegrator, JogSettings, jog_step, leash, velocity_from_twist
from teleassist_services.operator_console.service import Config, main
from teleassist_services.operator_console.teleop import ConsoleError, InputBoard, OperatorSettings, Teleop
from teleassist_services.operator_console.training_client import training_parts

WAIT_S = 20.0  # bound of every wait; reached only when something is broken
REPO = Path(__file__).resolve().parents[2]
SURFACE = np.array([0.05, 0.1, 0.3])  # planar surface line: x, y (m), angle (rad)
ARM_START = np.array([-0.2, 0.5, 1.0])  # the arm's planar pose before the console moves it
TOKEN = "test-operator-console-token-5f2c9a"


class FollowerArm:
    """The test's arm: publishes ``ArmState`` = the newest command's pose (a perfect tracker) and ``TaskFrames``.

    Parameters
    ----------
    follow : bool
        Track the commands; False keeps the arm where it starts.
    """

    def __init__(self, session: zenoh.Session, keys: Keys, space: str, start: np.ndarray, surface: np.ndarray,
                 follow: bool = True, rate_hz: float = 200.0) -> None:
        self.space, self.follow, self.period = space, follow, 1.0 / rate_hz
        self.surface = np.asarray(surface, dtype=float)
        self._lock = threading.Lock()
        self.pose = np.asarray(start, dtype=float).copy()
        self.commands: list[OperatorCommand] = []
        self.n_bad = 0
        self._state_pub = publisher_latest(session, keys.arm_state)
        self._frames_pub = publisher_latest(session, keys.task_frames)
        self._sub = session.declare_subscriber(keys.operator_command, self._on_command)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-arm", daemon=True)
        self._thread.start()

    def _on_command(self, sample: zenoh.Sample) -> None:
        try:
            command = OperatorCommand.decode(sample.payload.to_bytes())
        except MessageError:
            self.n_bad += 1
            return
        with self._lock:
            self.commands.append(command)
            if self.follow:
                self.pose = np.array(command.pose)

    def received(self) -> list[OperatorCommand]:
        with self._lock:
            return list(self.commands)

    def _run(self) -> None:
        seq, next_t = 0, time.monotonic()
        n_tangent = 3 if self.space == "planar" else 6
        while not self._stop.is_set():
            with self._lock:
                pose = self.pose.copy()
            self._state_pub.put(ArmState(self.space, pose, np.zeros(n_tangent), seq=seq).encode())
            if seq % 4 == 0:
                self._frames_pub.put(TaskFrames(self.space, ["surface"], self.surface[None], seq=seq // 4).encode())
            seq += 1
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self) -> None:
        """Stop publishing (the arm goes down)."""
        self._stop.set()
        self._thread.join(5.0)


@pytest.fixture
def zenoh_hub(zenoh_session_factory, free_port_factory) -> tuple[zenoh.Session, int]:
    """A listening peer session (the test's) and its port, for the console to connect to."""
    port = free_port_factory()
    return zenoh_session_factory(listen=[port]), port


def console_config(port: int, namespace: str, **overrides: Any) -> Config:
    zenoh_options = ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
    return Config(zenoh=zenoh_options, namespace=namespace, **overrides)


@pytest.fixture
def run_console() -> Iterator[Callable[[Config], tuple[threading.Thread, list[int], threading.Event]]]:
    """``run_console(config)``: the console's ``main`` in a thread; returns (thread, [exit code], stop event)."""
    running = []

    def start(config: Config):
        stop, result = threading.Event(), []
        thread = threading.Thread(target=lambda: result.append(main(config, stop=stop)), daemon=True)
        thread.start()
        running.append((thread, stop))
        return thread, result, stop

    yield start
    for thread, stop in running:
        stop.set()
        thread.join(WAIT_S)


def local_planar(pose: np.ndarray, surface: np.ndarray) -> np.ndarray:
    """A planar state in the surface line's frame (eq. 1): rotate the offset by -angle, subtract the angle."""
    c, s = math.cos(surface[2]), math.sin(surface[2])
    dx, dy = pose[0] - surface[0], pose[1] - surface[1]
    return np.array([c * dx + s * dy, -s * dx + c * dy, wrap_angle(pose[2] - surface[2])])


# ------------------------------------------------------------------------------------------------------------------
# Scripted mode
# ------------------------------------------------------------------------------------------------------------------


def test_paper_script_moves_from_the_arm_then_follows_the_papers_geometry(zenoh_hub, run_console):
    session, port = zenoh_hub
    keys = Keys("console-paper")
    arm = FollowerArm(session, keys, "planar", ARM_START, SURFACE)
    try:
        thread, result, _ = run_console(console_config(
            port, keys.namespace, script="paper", script_duration_s=1.0, transition_s=0.3, settle_s=0.2,
            position_variance=4e-3, orientation_variance=2e-2))
        thread.join(WAIT_S)
        assert result == [0], "the console should exit 0 at the end of its script"
    finally:
        arm.stop()
    commands = arm.received()
    assert arm.n_bad == 0
    assert [c.seq for c in commands] == list(range(len(commands))), "sequence numbers 0, 1, 2, ... without gaps"
    enabled = [c for c in commands if c.enabled]
    released = commands[len(enabled):]
    assert all(c.enabled for c in commands[: len(enabled)]), "enabled commands first, then the release"
    assert len(released) == 5 and not any(c.enabled for c in released)
    np.testing.assert_array_equal(released[-1].pose, enabled[-1].pose)  # released where it ended: the fusion holds
    for c in commands:
        assert c.space == "planar" and c.source == "paper"
        np.testing.assert_array_equal(c.covariance, np.diag([4e-3, 4e-3, 2e-2]))
    # The transition starts at the arm (the raised cosine is 0 at t = 0) ...
    np.testing.assert_allclose(enabled[0].pose, ARM_START, atol=2e-3)
    # ... and the script (Fig. 2 right): a constant angle 0.8 rad off pointing at the line, local x from -0.4 m to
    # 0.4 m, the distance from 0.7 m down to 0.02 m and back.
    angle = wrap_angle(SURFACE[2] - math.pi / 2 + operator_scripts.PAPER_PLANAR_ANGLE_OFFSET)
    script = [c for c in enabled if abs(wrap_angle(c.pose[2] - angle)) < 1e-12]
    assert len(script) > len(enabled) // 2, "most enabled commands belong to the script (constant angle)"
    local = np.array([local_planar(c.pose, SURFACE) for c in script])
    assert np.all(np.abs(local[:, 0]) <= 0.4 + 1e-9)
    assert np.all((local[:, 1] >= operator_scripts.PAPER_DISTANCE_NEAR - 1e-9)
                  & (local[:, 1] <= operator_scripts.PAPER_DISTANCE_FAR + 1e-9))
    assert np.all(np.diff(local[:, 0]) >= -1e-12), "the probe moves along the line in one direction"
    assert local[:, 1].min() < 0.1, "the run comes close to the line in the middle"
    np.testing.assert_allclose(local[-1, :2], [0.4, operator_scripts.PAPER_DISTANCE_FAR], atol=1e-9)


def test_expert_recording_is_uploaded_to_model_training(zenoh_hub, run_console, tmp_path, free_port_factory):
    session, port = zenoh_hub
    keys = Keys("console-record")
    api_port = free_port_factory()
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "TELEASSIST_API_TOKEN": TOKEN}
    training = subprocess.Popen(
        [sys.executable, "-m", "teleassist_services.model_training", "--namespace", keys.namespace, "--port",
         str(api_port),
         "--models-dir", str(tmp_path / "models"), "--data-dir", str(tmp_path / "data"),
         "--connect", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--log-level", "WARNING"],
        cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
    )
    arm = FollowerArm(session, keys, "planar", ARM_START, SURFACE)
    try:
        api = f"http://127.0.0.1:{api_port}"

        def up() -> bool:
            try:
                return httpx.get(f"{api}/healthz", timeout=1.0).status_code == 200
            except httpx.HTTPError:
                assert training.poll() is None, f"model-training exited: {training.stderr.read().decode()[-2000:]}"
                return False

        poll_until(up, 60.0, "model-training's /healthz")
        output = tmp_path / "demo.json"
        thread, result, _ = run_console(console_config(
            port, keys.namespace, script="expert", seed=3, transition_s=0.2, settle_s=0.1, record="expert-3",
            record_rate_hz=50.0, upload_url=api, api_token=TOKEN, output=str(output)))
        thread.join(WAIT_S + 10)
        assert result == [0], "the console should record, upload and exit 0"
        stored = httpx.get(f"{api}/api/v1/demonstrations", timeout=5.0,
                           headers={"Authorization": f"Bearer {TOKEN}"}).json()["data"]  # reads need it too
    finally:
        arm.stop()
        training.terminate()
        training.wait(10)
    demo = demonstration_from_json(output.read_bytes())
    assert [(d["name"], d["n_samples"], d["space"]) for d in stored] == [("expert-3", demo.n_samples, "planar")]
    assert demo.metadata["script"] == "expert" and demo.metadata["task_frame"] == "surface"
    assert demo.n_samples > 100 and np.all(np.diff(demo.t) > 0)
    np.testing.assert_array_equal(demo.frames["surface"], np.tile(SURFACE, (demo.n_samples, 1)))
    # The arm followed the commands exactly, so every recorded state is one of the commands the console sent.
    sent = np.array([c.pose for c in arm.received()])
    nearest = np.min(np.linalg.norm(sent[None, :, :2] - demo.X[:, None, :2], axis=2), axis=1)
    assert nearest.max() < 1e-12
    # And the expert demonstration ends near the line, pointing at it (the synthetic expert's task).
    end = local_planar(demo.X[-1], SURFACE)
    assert abs(end[1]) < 0.1


def test_no_arm_state_is_exit_code_2(zenoh_hub, run_console, caplog):
    _, port = zenoh_hub
    thread, result, _ = run_console(console_config(port, "console-nobody", script="paper", wait_s=0.3))
    thread.join(WAIT_S)
    assert result == [2]
    assert any("no arm state and task frames" in r.getMessage() for r in caplog.records)


# ------------------------------------------------------------------------------------------------------------------
# Command line
# ------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("argv", "match"), [
    (["--web", "--script", "paper"], "--web and --script exclude each other"),  # a person or a script, not both
    (["--web", "--record", "x"], "--record is for scripted runs"),  # the page records with its own button
    (["--web-port", "70000"], r"argument --web-port: Input should be less than or equal to 65535"),  # not a port
    (["--linear-speed", "-1"], "argument --linear-speed: Input should be greater than or equal to 0"),  # magnitude
    (["--input-timeout-s", "0"], "argument --input-timeout-s: Input should be greater than 0"),  # never engages
    (["--script", "dance"], "argument --script: invalid choice: 'dance'"),  # no such script
    (["--web", "--robot", "urdf"], "--robot urdf needs --urdf PATH and --tool-frame NAME"),  # which file?
    (["--web", "--robot", "panda", "--urdf", "a.urdf"], "are for --robot urdf, not panda"),  # a file for a built-in
])
def test_command_line_errors(argv, match, capsys):
    with pytest.raises(SystemExit, match="2"):
        parse(argv)
    assert __import__("re").search(match, capsys.readouterr().err)


def test_command_line_web_flags_and_environment(monkeypatch):
    monkeypatch.setenv("TELEASSIST_WEB_PORT", "9123")
    monkeypatch.setenv("TELEASSIST_API_URL", "http://127.0.0.1:8000")
    monkeypatch.setenv("TELEASSIST_API_TOKEN", TOKEN)
    config = parse(["--web", "--web-host", "0.0.0.0", "--robot", "baxter", "--max-lead", "0", "--duration-s", "3"])
    assert (config.web, config.web_host, config.web_port, config.robot) == (True, "0.0.0.0", 9123, "baxter")
    assert (config.upload_url, config.api_token, config.max_lead, config.duration_s) == (
        "http://127.0.0.1:8000", TOKEN, None, 3.0)
    scripted = parse(["--api-url", "http://h:1", "--script", "expert"])
    assert (scripted.web, scripted.script, scripted.upload_url) == (False, "expert", "http://h:1")
    assert parse([]).script == "paper"


# ------------------------------------------------------------------------------------------------------------------
# Web mode's loop over Zenoh, fed directly (no browser)
# ------------------------------------------------------------------------------------------------------------------


def test_teleop_integrates_the_jog_clutches_leashes_and_releases(zenoh_hub):
    session, port = zenoh_hub
    keys = Keys("console-teleop")
    arm = FollowerArm(session, keys, "planar", ARM_START, SURFACE, follow=False)
    settings = OperatorSettings(JogSettings(linear_speed=0.2, angular_speed=1.0, max_lead=0.05),
                                position_variance=1e-3, orientation_variance=1e-1)
    teleop = Teleop(keys, rate_hz=100.0, settings=settings, input_timeout_s=0.3)
    stop = threading.Event()
    with zenoh.open(_config(port)) as console_session:
        loop = threading.Thread(target=teleop.run, args=(console_session, stop), daemon=True)
        loop.start()
        try:
            # Not engaged: the command is the arm's pose, released.
            first = poll_until(lambda: [c for c in arm.received() if c.source], WAIT_S, "the first command")[0]
            assert not first.enabled
            np.testing.assert_array_equal(first.pose, ARM_START)
            np.testing.assert_array_equal(first.covariance, np.diag([1e-3, 1e-3, 1e-1]))
            with pytest.raises(ConsoleError, match="twist must be 6 finite numbers"):
                teleop.inputs.update("page", [1.0, 0.0], True)
            # Hold +x with the dead-man, refreshing the input like a page does.
            start = len(arm.received())
            feeding = threading.Event()

            def feed() -> None:
                while not feeding.is_set():
                    teleop.inputs.update("page", [1.0, 0.0, 0.0, 0.0, 0.0, 0.0], True, False, "keyboard")
                    feeding.wait(0.05)

            feeder = threading.Thread(target=feed, daemon=True)
            feeder.start()
            poll_until(lambda: any(c.enabled and c.pose[0] >= ARM_START[0] + 0.05 for c in arm.received()[start:]),
                       WAIT_S, "the command to reach the leash")
            feeding.set()
            feeder.join()
            poll_until(lambda: not arm.received()[-1].enabled, WAIT_S, "the release after the input timeout")
        finally:
            stop.set()
            loop.join(WAIT_S)
            arm.stop()
    commands = arm.received()[start:]
    engaged = [c for c in commands if c.enabled]
    x = np.array([c.pose[0] for c in engaged])
    # The clutch: the first engaged command is the arm's pose plus one step; then v dt per tick up to the leash.
    assert x[0] == pytest.approx(ARM_START[0] + 0.2 * 0.01, abs=1e-12)
    steps = np.diff(x)
    moving = steps[x[1:] < ARM_START[0] + 0.05 - 1e-12]
    np.testing.assert_allclose(moving, 0.2 * 0.01, rtol=1e-9)
    assert x.max() == pytest.approx(ARM_START[0] + 0.05, abs=1e-12), "the leash holds the lead at 0.05 m"
    for c in engaged:
        assert c.pose[1] == ARM_START[1] and c.pose[2] == ARM_START[2], "only x was jogged"
    after = commands[len(commands) - 1]
    np.testing.assert_array_equal(after.pose, ARM_START)  # released: the command follows the arm again
    snapshot = teleop.snapshot()
    assert snapshot["space"] == "planar" and snapshot["dof_labels"] == ["x", "y", "angle"]
    assert snapshot["operator"]["engaged"] is False
    assert snapshot["arm"] is not None and snapshot["arm"]["position"] == ARM_START[:2].tolist()


def _config(port: int) -> zenoh.Config:
    from teleassist.transport import zenoh_config

    return zenoh_config(ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False))


def test_teleop_records_a_demonstration_from_the_arms_states(zenoh_hub):
    session, port = zenoh_hub
    keys = Keys("console-teleop-record")
    teleop = Teleop(keys, rate_hz=100.0, record_rate_hz=50.0)
    with pytest.raises(ConsoleError, match="no fresh arm state"):
        teleop.start_recording("early")
    arm = FollowerArm(session, keys, "planar", ARM_START, SURFACE, follow=False)
    stop = threading.Event()
    with zenoh.open(_config(port)) as console_session:
        loop = threading.Thread(target=teleop.run, args=(console_session, stop), daemon=True)
        loop.start()
        try:
            poll_until(lambda: teleop.snapshot()["arm"] is not None, WAIT_S, "the arm's state at the console")
            with pytest.raises(ConsoleError, match="needs a name"):
                teleop.start_recording("  ")
            with pytest.raises(ConsoleError, match="no recording is running"):
                teleop.stop_recording()
            with pytest.raises(ConsoleError, match="no stopped recording to upload"):
                teleop.pending_upload()
            teleop.start_recording("session-1")
            with pytest.raises(ConsoleError, match="still running"):
                teleop.start_recording("session-2")
            poll_until(lambda: teleop.recording_status()["n_samples"] >= 20, WAIT_S, "20 recorded samples")
            status = teleop.stop_recording()
        finally:
            stop.set()
            loop.join(WAIT_S)
            arm.stop()
    demo, document = teleop.pending_upload()
    assert status["last"]["n_samples"] == demo.n_samples >= 20 and status["uploaded"] is None
    assert demo.name == "session-1" and demo.metadata["source"] == "teleoperation"
    np.testing.assert_array_equal(demo.X, np.tile(ARM_START, (demo.n_samples, 1)))
    np.testing.assert_array_equal(demo.frames["surface"], np.tile(SURFACE, (demo.n_samples, 1)))
    assert demonstration_from_json(document).n_samples == demo.n_samples
    assert np.all(np.diff(demo.t) > 0)
    assert demo.n_samples - 1 <= 50.0 * demo.duration + 0.5, "on a 50 Hz grid (a sample may be half a period early)"


# ------------------------------------------------------------------------------------------------------------------
# Pure parts: jogging, plots, input ownership, settings
# ------------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("space", "expected"), [
    (PLANAR, [0.1 * 0.5, 0.1 * -1.0, 0.5 * 0.25]),  # planar takes vx, vy and wz
    (POSE, [0.1 * 0.5, 0.1 * -1.0, 0.1 * 0.2, 0.5 * 0.1, 0.5 * -0.3, 0.5 * 0.25]),  # pose takes all six
    (euclidean(2), [0.1 * 0.5, 0.1 * -1.0]),  # a Euclidean space takes the first n translations
])
def test_velocity_from_twist_maps_axes_to_the_space_and_clips(space, expected):
    twist = [0.5, -3.0, 0.2, 0.1, -0.3, 0.25]  # -3 is clipped to -1
    np.testing.assert_allclose(velocity_from_twist(space, twist, JogSettings()), expected)
    np.testing.assert_allclose(velocity_from_twist(space, twist, JogSettings(fine_scale=0.5), fine=True),
                               0.5 * np.array(expected))


def test_planar_jog_is_v_dt_per_step_and_wraps_the_angle():
    jog = JogIntegrator(PLANAR, [0.0, 0.0, 3.0])
    settings = JogSettings(linear_speed=0.2, angular_speed=1.0, max_lead=None)
    for _ in range(30):
        jog.step([1.0, -0.5, 0.0, 0.0, 0.0, 1.0], 0.01, settings)
    np.testing.assert_allclose(jog.pose_[:2], [30 * 0.2 * 0.01, -30 * 0.1 * 0.01], rtol=1e-12)
    assert jog.pose_[2] == pytest.approx(3.3 - 2 * math.pi, abs=1e-12), "3.0 + 0.3 rad wraps past pi"


@pytest.mark.parametrize("frame", ["world", "tool"])
def test_pose_jog_rotates_about_world_or_tool_axes_as_scipy_does(frame, rng):
    q0 = quat.normalize(rng.normal(size=4))
    w = np.array([0.3, -0.2, 0.5])  # rad/s
    pose = np.concatenate([[0.1, 0.2, 0.3], q0])
    for _ in range(100):
        pose = jog_step(POSE, pose, np.concatenate([[0.0, 0.0, 0.0], w]), 0.01, frame)
    delta = Rotation.from_rotvec(w * 1.0)
    start = Rotation.from_quat(quat.xyzw_from_wxyz(q0))
    expected = (delta * start) if frame == "world" else (start * delta)
    got = Rotation.from_quat(quat.xyzw_from_wxyz(pose[3:]))
    assert (got.inv() * expected).magnitude() < 1e-10
    np.testing.assert_array_equal(pose[:3], [0.1, 0.2, 0.3])


def test_leash_projects_the_position_onto_the_sphere_and_leaves_orientation():
    anchor = np.array([1.0, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0])
    far = np.array([1.3, 2.4, 3.0, 0.0, 1.0, 0.0, 0.0])  # 0.5 m away
    pulled = leash(POSE, far, anchor, 0.1)
    np.testing.assert_allclose(pulled[:3], anchor[:3] + 0.1 * np.array([0.6, 0.8, 0.0]), rtol=1e-12)
    np.testing.assert_array_equal(pulled[3:], far[3:])
    near = np.array([1.05, 2.0, 3.0, 1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(leash(POSE, near, anchor, 0.1), near)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"linear_speed": -0.1}, "linear_speed must be a non-negative finite number"),  # negative speed
    ({"angular_speed": math.inf}, "angular_speed must be a non-negative finite number"),  # infinite speed
    ({"fine_scale": 0.0}, r"fine_scale must be in \(0, 1\]"),  # fine that stops the jog
    ({"rotation_frame": "camera"}, "rotation_frame must be one of"),  # unknown frame
    ({"max_lead": 0.0}, "max_lead must be a positive finite number or None"),  # a leash of zero length
])
def test_jog_settings_are_validated(kwargs, match):
    with pytest.raises(ValueError, match=match):
        JogSettings(**kwargs)


def test_rotation_vector_stays_continuous_through_half_a_turn():
    plot = ContinuousOrientation(POSE)
    angles = np.linspace(0.0, 1.5 * math.pi, 200)  # about x, through pi
    values = []
    for i, a in enumerate(angles):
        q = quat.from_rotvec(np.array([a, 0.0, 0.0]))
        q = -q if i % 3 == 0 else q  # q and -q are the same rotation
        values.append(plot("arm", np.concatenate([[0.0, 0.0, 0.0], q])))
    np.testing.assert_allclose(np.array(values)[:, 0], angles, atol=1e-9)
    np.testing.assert_allclose(np.array(values)[:, 1:], 0.0, atol=1e-12)
    rotvec, q = continuous_rotvec([1.0, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(rotvec, [0.0, 0.0, 0.0])
    assert unwrap_angle(-3.1, 3.1) == pytest.approx(2 * math.pi - 3.1)
    planar = ContinuousOrientation(PLANAR)
    assert [planar("a", [0, 0, a])[0] for a in (3.0, -3.0, -2.0)] == pytest.approx(
        [3.0, 2 * math.pi - 3.0, 2 * math.pi - 2.0])
    assert dof_labels(POSE) == ["x", "y", "z", "rx", "ry", "rz"]


def test_input_board_gives_control_to_one_page_at_a_time():
    now = [0.0]
    board = InputBoard(timeout_s=0.5, clock=lambda: now[0])
    twist = [1.0, 0.0, 0.0, 0.0, 0.0, 0.0]
    assert board.effective() == (None, None)
    board.update("a", twist, False)
    board.update("b", [0.0, 2.0, 0.0, 0.0, 0.0, 0.0], True, True, "gamepad")
    item, owner = board.effective()
    assert owner == "b" and item.fine and item.source == "gamepad"
    np.testing.assert_array_equal(item.twist, [0.0, 1.0, 0.0, 0.0, 0.0, 0.0])  # clipped to [-1, 1]
    board.update("a", twist, True)
    assert board.effective()[1] == "b", "b keeps control while it holds the dead-man"
    now[0] = 0.4
    board.update("a", twist, True)
    now[0] = 0.6  # b silent for 0.6 s > timeout: a takes over
    assert board.effective()[1] == "a"
    board.release("a")
    assert board.effective() == (None, None)
    board.update("a", twist, True)
    board.remove("a")
    assert board.effective() == (None, None)
    with pytest.raises(ConsoleError, match="deadman and fine must be booleans"):
        board.update("a", twist, "yes")


def test_operator_settings_updates_are_validated():
    settings = OperatorSettings()
    changed = settings.updated({"linear_speed": 0.3, "position_variance": 1e-4, "rotation_frame": "tool"})
    assert (changed.jog.linear_speed, changed.position_variance, changed.jog.rotation_frame) == (0.3, 1e-4, "tool")
    np.testing.assert_array_equal(changed.covariance(POSE), np.diag([1e-4] * 3 + [1e-2] * 3))
    for changes, match in [
        ({"colour": 1}, "unknown setting 'colour'"),
        ({"linear_speed": "fast"}, "linear_speed must be a number"),
        ({"position_variance": 0.0}, r"position_variance must be a number in \[1e-06, 10\]"),
        ({"rotation_frame": "camera"}, "rotation_frame must be one of"),
    ]:
        with pytest.raises(ConsoleError, match=match):
            settings.updated(changes)


def test_training_parts_follow_the_scenario():
    assert training_parts("planar") == (["position"], ["angle"])
    assert training_parts("pose") == (["position"], ["orientation"])
    with pytest.raises(ValueError, match="no teleoperation task is defined in state space 'euclidean-3'"):
        training_parts("euclidean-3")


def test_cli_help_runs_without_the_web_dependencies_loaded():
    code = ("import sys; from teleassist_services.operator_console.__main__ import parse; "
            "parse(['--script', 'paper']); "
            "print(json.dumps(['viser' in sys.modules, 'uvicorn' in sys.modules]))")
    out = subprocess.run([sys.executable, "-c", "import json; " + code], cwd=REPO, capture_output=True, text=True,
                         check=True, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"})
    assert json.loads(out.stdout) == [False, False], "the scripted mode must not import the web stack"


@pytest.mark.parametrize("name", ["baxter", "panda"])  # Baxter's full model; a UrdfArm's, fingers locked
def test_urdf_visual_model_matches_pinocchios_urdf_parser(name):
    pin = pytest.importorskip("pinocchio")
    from teleassist.robots import make_robot
    from teleassist.robots.baxter import baxter_urdf_path, build_baxter_model
    from teleassist_services.operator_console.scene import urdf_visual_model

    if name == "baxter":
        model, path = build_baxter_model().full_model, baxter_urdf_path()
    else:
        arm = make_robot(name)
        model, path = arm.model, arm.urdf_path
    ours = {g.name: g for g in urdf_visual_model(model, path).geometryObjects}
    share = next(str(p.parent) for p in Path(path).resolve().parents if p.name == "example-robot-data")
    reference = pin.buildGeomFromUrdf(model, path, pin.GeometryType.VISUAL, package_dirs=[share])
    assert sorted(ours) == sorted(g.name for g in reference.geometryObjects)
    for theirs in reference.geometryObjects:
        mine = ours[theirs.name]
        assert (mine.parentJoint, mine.parentFrame) == (theirs.parentJoint, theirs.parentFrame), theirs.name
        np.testing.assert_allclose(mine.placement.homogeneous, theirs.placement.homogeneous, atol=1e-12)
        np.testing.assert_allclose(mine.meshScale, theirs.meshScale)
        np.testing.assert_allclose(mine.meshColor, theirs.meshColor, atol=1e-7)
        if theirs.meshPath.lower().endswith(".dae"):
            assert os.path.realpath(mine.meshPath) == os.path.realpath(theirs.meshPath)
            assert os.path.exists(mine.meshPath)
        else:
            assert type(mine.geometry) is type(theirs.geometry), theirs.name


def test_the_3d_view_draws_a_urdf_arm_by_its_registry_name(free_port):
    pytest.importorskip("pinocchio")
    import viser

    from teleassist.robots import make_robot
    from teleassist_services.operator_console.scene import SceneUpdater
    from teleassist_services.operator_console.teleop import SceneView

    arm = make_robot("panda")
    server = viser.ViserServer(host="127.0.0.1", port=free_port, verbose=False)
    updater = SceneUpdater(server, lambda: SceneView("pose", arm.tool_pose(), arm.joint_positions(),
                                                     arm.frame_poses(), None, False, None), robot="panda")
    stop = threading.Event()
    thread = threading.Thread(target=updater.run, args=(stop,))
    thread.start()
    try:
        poll_until(lambda: updater.status()["meshes"] != "loading", 60.0, "panda's meshes loaded")
        poll_until(lambda: updater._scene._q_shown is not None, 5.0, "the arm drawn at its joints")
    finally:
        stop.set()
        thread.join(5.0)
        server.stop()
    assert updater.status()["scene"] == "panda" and updater.status()["meshes"] == "ready" and updater.errors == 0
    np.testing.assert_array_equal(updater._scene._q_shown, arm.joint_positions())


WEB_TOKEN = "test-console-sign-in-token-5c2a"


@pytest.mark.filterwarnings("ignore:Using .httpx. with .starlette.testclient. is deprecated")
def test_web_app_refuses_other_sites_hosts_and_bodies():
    from starlette.testclient import TestClient
    from starlette.websockets import WebSocketDisconnect

    from teleassist_services.operator_console.web import WebOptions, allowed_hosts_for, create_app

    assert allowed_hosts_for("127.0.0.1") == allowed_hosts_for("localhost")
    assert allowed_hosts_for("0.0.0.0") == ("*",)
    teleop = Teleop(Keys("console-web-guards"))
    app = create_app(teleop, None, WebOptions(viser_port=9, sign_in_token=WEB_TOKEN,
                                              allowed_hosts=allowed_hosts_for("127.0.0.1")))
    client = TestClient(app, base_url="http://127.0.0.1:8080")
    page = client.get("/")
    assert page.status_code == 200 and 'src="/static/console.js"' in page.text
    assert client.get("/static/console.js").status_code == 200
    assert "viser" in client.get("/viewer/").text.lower()
    assert client.post("/api/session", json={"token": WEB_TOKEN}).status_code == 200
    snapshot = client.get("/api/status").json()
    assert snapshot["arm"] is None and snapshot["space"] is None
    assert any("no arm state received yet" in n["text"] for n in snapshot["notices"])
    # A page of another site may not drive the console, nor a name that resolves here by DNS rebinding.
    other = {"Origin": "http://evil.example:8080"}
    refused = client.post("/api/recording/start", json={"name": "x"}, headers=other)
    assert refused.status_code == 403 and refused.json()["detail"] == "cross-origin request refused"
    assert TestClient(app, base_url="http://evil.example:8080").get("/").status_code == 400
    for path, headers, reason in (("/ws", other, "cross-origin websocket refused"),
                                  ("/viewer/ws?token=wrong", {}, "the 3D view needs the token of the console's page")):
        with pytest.raises(WebSocketDisconnect) as closed, client.websocket_connect(f"ws://127.0.0.1:8080{path}",
                                                                                    headers=headers):
            pass
        assert (closed.value.code, closed.value.reason) == (1008, reason)
    # Bodies must be JSON (a cross-site form cannot send it without a preflight).
    form = client.post("/api/recording/start", content=b"name=x",
                       headers={"Content-Type": "application/x-www-form-urlencoded"})
    assert form.status_code == 415 and "application/json" in form.json()["detail"]
    no_arm = client.post("/api/recording/start", json={"name": "x"})
    assert no_arm.status_code == 409 and "no fresh arm state" in no_arm.json()["detail"]
    no_api = client.get("/api/models")
    assert no_api.status_code == 503 and "--api-url" in no_api.json()["detail"]
    # The page's own websocket: a hello with the 3D view's token, then the state, and errors for bad input.
    with client.websocket_connect("ws://127.0.0.1:8080/ws", headers={"Origin": "http://127.0.0.1:8080"}) as ws:
        hello = ws.receive_json()
        assert hello["type"] == "hello" and len(hello["viewer_token"]) >= 16
        assert ws.receive_json()["type"] == "state"
        ws.send_text('{"type": "input", "twist": [0, 0], "deadman": true}')
        replies = [ws.receive_json() for _ in range(3)]
        assert {"type": "error", "text": "twist must be 6 finite numbers in [-1, 1], got [0, 0]"} in replies
        ws.send_text('{"type": "settings", "changes": {"linear_speed": 0.05}}')
        ws.send_text('{"type": "input", "twist": [0, 0, 0, 0, 0, 1], "deadman": true, "source": "keyboard"}')
        poll_until(lambda: teleop.settings.jog.linear_speed == 0.05 and teleop.inputs.latest(hello["client"]),
                   WAIT_S, "the settings and the input to arrive")
        item = teleop.inputs.latest(hello["client"])
        assert item.deadman and item.source == "keyboard" and item.twist.tolist() == [0, 0, 0, 0, 0, 1]
        assert teleop.inputs.effective()[1] == hello["client"]
    poll_until(lambda: teleop.inputs.latest(hello["client"]) is None, WAIT_S, "the closed page's input to be dropped")
    assert teleop.inputs.effective() == (None, None)


_ARM_URDF = """<?xml version="1.0"?>
<robot name="three_link">
  <material name="grey"><color rgba="0.5 0.5 0.5 1"/></material>
  <link name="base">
    <inertial><mass value="2"/><inertia ixx="0.01" iyy="0.01" izz="0.01" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.05"/><geometry><box size="0.2 0.2 0.1"/></geometry><material name="grey"/></visual>
  </link>
  <joint name="j1" type="revolute"><parent link="base"/><child link="upper"/><origin xyz="0 0 0.1"/>
    <axis xyz="0 0 1"/><limit lower="-2" upper="2" effort="50" velocity="2"/></joint>
  <link name="upper">
    <inertial><origin xyz="0 0 0.15"/><mass value="1"/>
      <inertia ixx="0.01" iyy="0.01" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.15"/><geometry><cylinder radius="0.04" length="0.3"/></geometry></visual>
  </link>
  <joint name="j2" type="revolute"><parent link="upper"/><child link="fore"/><origin xyz="0 0 0.3"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="50" velocity="2"/></joint>
  <link name="fore">
    <inertial><origin xyz="0 0 0.1"/><mass value="0.5"/>
      <inertia ixx="0.005" iyy="0.005" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><origin xyz="0 0 0.1"/><geometry><mesh filename="meshes/fore.stl" scale="0.5 0.5 0.5"/></geometry>
    </visual>
  </link>
  <joint name="j3" type="revolute"><parent link="fore"/><child link="hand"/><origin xyz="0 0 0.25"/>
    <axis xyz="0 1 0"/><limit lower="-2" upper="2" effort="20" velocity="2"/></joint>
  <link name="hand">
    <inertial><mass value="0.2"/><inertia ixx="0.001" iyy="0.001" izz="0.001" ixy="0" ixz="0" iyz="0"/></inertial>
    <visual><geometry><sphere radius="0.03"/></geometry></visual>
  </link>
  <joint name="tool_joint" type="fixed"><parent link="hand"/><child link="tool"/><origin xyz="0 0 0.1"/></joint>
  <link name="tool"/>
</robot>
"""


def test_the_3d_view_draws_a_urdf_from_its_path_with_the_frames_and_the_tool(tmp_path, free_port):
    """`--robot urdf --urdf PATH`: the arm's own file, a relative mesh beside it, drawn where its kinematics put it."""
    pytest.importorskip("pinocchio")
    import viser

    from teleassist.robots import make_robot
    from teleassist.robots.urdf_arm import builtin_urdf_path
    from teleassist_services.operator_console.scene import SceneUpdater
    from teleassist_services.operator_console.teleop import SceneView

    (tmp_path / "meshes").mkdir()
    panda = Path(builtin_urdf_path("panda")).parents[1]
    (tmp_path / "meshes" / "fore.stl").write_bytes((panda / "meshes" / "collision" / "link1.stl").read_bytes())
    (tmp_path / "arm.urdf").write_text(_ARM_URDF)
    urdf_arm = {"path": str(tmp_path / "arm.urdf"), "tool_frame": "tool"}
    arm = make_robot("urdf", **urdf_arm)
    q = np.array([0.3, 0.5, -0.4])
    arm.set_state(q)
    surface = np.array([0.3, 0.1, 0.2, 1.0, 0.0, 0.0, 0.0])
    view = SceneView("pose", arm.tool_pose(), q, {"surface": surface}, None, False, None)
    server = viser.ViserServer(host="127.0.0.1", port=free_port, verbose=False)
    updater = SceneUpdater(server, lambda: view, robot="urdf", urdf_arm=urdf_arm)
    stop = threading.Event()
    thread = threading.Thread(target=updater.run, args=(stop,))
    thread.start()
    try:
        poll_until(lambda: updater.status()["meshes"] != "loading", 60.0, "the arm's meshes loaded")
        poll_until(lambda: updater._scene._q_shown is not None, 5.0, "the arm drawn at its joints")
    finally:
        stop.set()
        thread.join(5.0)
        server.stop()
    assert updater.status() == {"scene": "urdf", "meshes": "ready", "clients": 0} and updater.errors == 0
    nodes = updater._scene._viz.frames
    assert sorted(n.rsplit("/", 1)[-1] for n in nodes if "/visual/" in n) == ["base_0", "fore_0", "hand_0", "upper_0"]
    # the forearm's mesh, by hand: j2 at (0, 0, 0.4), the visual 0.1 m along the forearm turned by q2 about y, then q1
    # about z
    c1, s1 = math.cos(q[0]), math.sin(q[0])
    expected = np.array([0.1 * math.sin(q[1]) * c1, 0.1 * math.sin(q[1]) * s1, 0.4 + 0.1 * math.cos(q[1])])
    fore = next(h for n, h in nodes.items() if n.endswith("/visual/fore_0"))
    np.testing.assert_allclose(fore.position, expected, atol=1e-9)
    # the tool and the task frame where the messages put them
    np.testing.assert_allclose(updater._scene.probes["arm"].position, arm.tool_pose()[:3], atol=2e-4)
    np.testing.assert_allclose(updater._scene.frames["surface"].position, surface[:3], atol=2e-4)
    assert updater._scene.frames["surface"].visible and updater._scene.probes["arm"].visible


def test_the_urdf_flags_reach_the_3d_view():
    config = parse(["--web", "--robot", "urdf", "--urdf", "arm.urdf", "--tool-frame", "tool", "--locked-joints",
                    "f1,f2", "--home=-0.1,0.2"])
    assert config.urdf_arm == {"path": "arm.urdf", "tool_frame": "tool", "base_frame": None,
                               "locked_joints": ("f1", "f2"), "home": (-0.1, 0.2)}
