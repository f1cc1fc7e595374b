"""ros2-bridge against real Zenoh peers: ROS commands in, teleassist commands out, references back out as ROS.

The ROS side of each test is a plain Zenoh session putting and reading CDR on rmw_zenoh's keys; the outputs are
decoded with mcap-ros2-support's decoder (hand-written schemas), independently of rosbags.
"""

from __future__ import annotations

import json
import re
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
import zenoh
from conftest import poll_until
from mcap_ros2._dynamic import generate_dynamic
from scipy.spatial.transform import Rotation

from teleassist import ros2
from teleassist.keys import Keys
from teleassist.messages import ArmState, Health, OperatorCommand, Reference, TaskFrames
from teleassist.service_kit import parse_settings
from teleassist.transport import LatestSlot, ZenohOptions, query_latest, subscribe_latest, zenoh_config
from teleassist_services.ros2_bridge.service import QOS, SERVICE, Config, main
from teleassist_services.zenoh_router.credentials import client_options, write_security

KEYS = Keys()
POSE_STAMPED = """std_msgs/Header header
geometry_msgs/Pose pose
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: geometry_msgs/Pose
geometry_msgs/Point position
geometry_msgs/Quaternion orientation
================================================================================
MSG: geometry_msgs/Point
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
FLOAT64_MULTI_ARRAY = """std_msgs/MultiArrayLayout layout
float64[] data
================================================================================
MSG: std_msgs/MultiArrayLayout
std_msgs/MultiArrayDimension[] dim
uint32 data_offset
================================================================================
MSG: std_msgs/MultiArrayDimension
string label
uint32 size
uint32 stride
"""
DECODE = {**generate_dynamic("geometry_msgs/msg/PoseStamped", POSE_STAMPED),
          **generate_dynamic("std_msgs/msg/Float64MultiArray", FLOAT64_MULTI_ARRAY),
          **generate_dynamic("std_msgs/msg/String", "string data\n")}




@pytest.fixture
def bridge(request, free_port: int, zenoh_session_factory) -> Iterator[tuple[Config, zenoh.Session]]:
    """The bridge listening on a free port (peer, no multicast) in a thread, and a peer session connected to it."""
    options = ZenohOptions(mode="peer", listen=(f"tcp/127.0.0.1:{free_port}",), multicast_scouting=False)
    config = Config(zenoh=options, rate_hz=100.0, status_rate_hz=20.0, **getattr(request, "param", {}))
    stop = threading.Event()
    thread = threading.Thread(target=main, args=(config, stop), daemon=True)
    thread.start()
    time.sleep(0.3)
    session = zenoh_session_factory(connect=[free_port])
    poll_until(lambda: query_latest(session, KEYS.health(SERVICE), Health, 0.3) is not None, 5, "the bridge")
    yield config, session
    stop.set()
    thread.join(5)


def ros_put(session: zenoh.Session, topic: str, msg) -> None:
    session.put(ros2.topic_key(topic, msg.__msgtype__), ros2.encode(msg))


def commands(session: zenoh.Session) -> LatestSlot[OperatorCommand]:
    slot: LatestSlot[OperatorCommand] = LatestSlot(OperatorCommand)
    subscribe_latest(session, KEYS.operator_command, OperatorCommand, slot)
    return slot


def test_a_pose_stamped_becomes_an_operator_command_with_its_pose_and_stamp(bridge) -> None:
    config, session = bridge
    slot = commands(session)
    q_xyzw = Rotation.from_euler("xyz", [0.3, -0.2, 1.1]).as_quat()  # scipy's order is ROS's: (x, y, z, w)
    pose = np.array([0.4, -0.1, 0.9, q_xyzw[3], *q_xyzw[:3]])  # teleassist's: (w, x, y, z)
    stamp_ns = 1_700_000_000_123_456_789
    for _ in range(20):
        ros_put(session, config.command_pose_topic, ros2.pose_stamped(pose, stamp_ns, "world"))
        time.sleep(0.01)
    poll_until(lambda: slot.peek() is not None and slot.peek()[0].enabled, 2, "an enabled OperatorCommand")
    command = slot.peek()[0]
    np.testing.assert_allclose(command.pose, pose, atol=1e-12)
    assert command.stamp_ns == stamp_ns
    assert command.space == "pose"
    np.testing.assert_array_equal(command.covariance, np.eye(6) * 1e-2)  # the console's default
    # The stream stops: the dead-man is released (the fusion holds), the pose is kept.
    poll_until(lambda: not slot.peek()[0].enabled, 1, "enabled=False after the stream stopped")
    np.testing.assert_allclose(slot.peek()[0].pose, pose, atol=1e-12)


def test_a_reference_goes_out_as_pose_stamped_and_6x6_gains_with_the_attachment(bridge) -> None:
    config, session = bridge
    received: dict[str, list[zenoh.Sample]] = {}
    for topic, msgtype in ((config.reference_topic, "geometry_msgs/msg/PoseStamped"),
                           (config.stiffness_topic, "std_msgs/msg/Float64MultiArray"),
                           (config.damping_topic, "std_msgs/msg/Float64MultiArray"),
                           (config.authority_topic, "std_msgs/msg/Float64MultiArray")):
        session.declare_subscriber(ros2.topic_key(topic, msgtype), received.setdefault(topic, []).append)
    time.sleep(0.3)
    q = Rotation.from_rotvec([0.1, 0.2, -0.3]).as_quat()
    pose = np.array([0.5, 0.2, 1.0, q[3], q[0], q[1], q[2]])
    rng = np.random.default_rng(0)
    a = rng.normal(size=(6, 6))
    stiffness, damping = a @ a.T + np.eye(6), np.diag(np.arange(1.0, 7.0))
    authority = np.array([0.0, 0.1, 0.2, 0.7, 0.9, 1.0])
    reference = Reference("pose", pose, stiffness, damping, authority, seq=3, stamp_ns=1_700_000_001_000_000_000)
    before = time.time_ns()
    session.put(KEYS.reference, reference.encode())
    poll_until(lambda: all(received.values()), 2, "the four ROS messages")
    out = DECODE["geometry_msgs/msg/PoseStamped"](bytes(received[config.reference_topic][0].payload))
    assert out.header.frame_id == "world"
    assert (out.header.stamp.sec, out.header.stamp.nanosec) == (1_700_000_001, 0)
    o = out.pose.orientation
    np.testing.assert_allclose([out.pose.position.x, out.pose.position.y, out.pose.position.z, o.x, o.y, o.z, o.w],
                               [*pose[:3], *q], atol=1e-15)
    for topic, expected in ((config.stiffness_topic, stiffness), (config.damping_topic, damping)):
        gains = DECODE["std_msgs/msg/Float64MultiArray"](bytes(received[topic][0].payload))
        assert [(d.size, d.stride) for d in gains.layout.dim] == [(6, 36), (6, 6)]  # row-major 6x6
        np.testing.assert_array_equal(np.reshape(gains.data, (6, 6)), expected)  # mass and inertia 1
    got = DECODE["std_msgs/msg/Float64MultiArray"](bytes(received[config.authority_topic][0].payload))
    np.testing.assert_array_equal(got.data, authority)
    attachment = ros2.attachment_from_bytes(bytes(received[config.reference_topic][0].attachment))
    assert attachment.sequence_number == 0
    assert before <= attachment.source_timestamp_ns <= time.time_ns()
    assert len(attachment.source_gid) == ros2.GID_SIZE


def test_liveliness_tokens_list_the_node_and_every_endpoint(bridge) -> None:
    config, session = bridge
    replies = session.liveliness().get("@ros2_lv/0/**", timeout=2.0)
    tokens = {str(reply.ok.key_expr) for reply in replies if reply.ok is not None}
    zid = tokens and next(iter(tokens)).split("/")[2]
    ros_in = [(config.command_pose_topic, "geometry_msgs/msg/PoseStamped"),
              (config.command_twist_topic, "geometry_msgs/msg/TwistStamped")]
    ros_out = [(config.reference_topic, "geometry_msgs/msg/PoseStamped"),
               (config.stiffness_topic, "std_msgs/msg/Float64MultiArray"),
               (config.damping_topic, "std_msgs/msg/Float64MultiArray"),
               (config.authority_topic, "std_msgs/msg/Float64MultiArray"),
               (config.status_topic, "std_msgs/msg/String")]
    expected = {ros2.node_token(0, zid, 0, "teleassist_bridge")}
    for entity_id, (kind, (topic, msgtype)) in enumerate([*(("MS", e) for e in ros_in),
                                                          *(("MP", e) for e in ros_out)], start=1):
        expected.add(ros2.entity_token(kind, 0, zid, 0, entity_id, "teleassist_bridge", topic, msgtype, QOS))
    assert tokens == expected
    assert "@ros2_lv/0/" + zid + "/0/1/MS/%/%/teleassist_bridge/%teleassist%command_pose/" in "".join(tokens)


def test_the_status_is_json_on_a_string_topic(bridge) -> None:
    config, session = bridge
    received: list[zenoh.Sample] = []
    session.declare_subscriber(ros2.topic_key(config.status_topic, "std_msgs/msg/String"), received.append)
    poll_until(lambda: received, 2, "a status")
    status = json.loads(DECODE["std_msgs/msg/String"](bytes(received[-1].payload)).data)
    assert status == {"engaged": False, "reason": "no ROS command received yet", "reference_seq": -1,
                      "reference_status": None, "counters": {}}


def arm_state_publisher(session: zenoh.Session, pose: np.ndarray, stop: threading.Event) -> threading.Thread:
    def run() -> None:
        seq = 0
        while not stop.is_set():
            session.put(KEYS.arm_state, ArmState("pose", pose, np.zeros(6), seq=seq).encode())
            seq += 1
            time.sleep(0.01)
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    return thread


def test_a_twist_is_integrated_from_the_arm_and_a_stopped_stream_releases_the_dead_man(bridge) -> None:
    config, session = bridge
    slot = commands(session)
    arm = np.array([0.3, 0.0, 0.8, 1.0, 0.0, 0.0, 0.0])
    stop = threading.Event()
    arm_state_publisher(session, arm, stop)
    try:
        time.sleep(0.2)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 0.5:  # 0.1 m/s along x and 0.4 rad/s about z, world axes, for 0.5 s
            ros_put(session, config.command_twist_topic,
                    ros2.twist_stamped([0.1, 0.0, 0.0], [0.0, 0.0, 0.4], time.time_ns(), "world"))
            time.sleep(0.01)
        moved = slot.peek()[0]
        assert moved.enabled
        poll_until(lambda: not slot.peek()[0].enabled, 1, "enabled=False after the twists stopped")
        held = slot.peek()[0].pose
        time.sleep(0.1)
        np.testing.assert_array_equal(slot.peek()[0].pose, held)  # nothing integrated after the stop
    finally:
        stop.set()
    dx = held[0] - arm[0]
    assert 0.035 < dx < 0.065, dx  # 0.05 m at 100 Hz, within the loop's timing
    np.testing.assert_allclose(held[1:3], arm[1:3], atol=1e-12)
    yaw = Rotation.from_quat([*held[4:], held[3]]).as_rotvec()
    np.testing.assert_allclose(yaw[:2], 0.0, atol=1e-12)
    assert yaw[2] == pytest.approx(4.0 * dx, rel=1e-9)  # rotation and translation integrated on the same ticks


@pytest.mark.parametrize("tool_axes", [False, True])  # world axes (planning frame), the tool's own axes
def test_twist_step_matches_scipy(tool_axes: bool) -> None:
    q = Rotation.from_rotvec([0.2, -0.5, 0.9])
    pose = np.array([0.1, 0.2, 0.3, q.as_quat()[3], *q.as_quat()[:3]])
    v, w, dt = np.array([0.2, -0.1, 0.05]), np.array([0.3, 0.1, -0.6]), 0.01
    out = ros2.twist_step(pose, v, w, dt, tool_axes)
    step = Rotation.from_rotvec(w * dt)
    expected_q = (q * step) if tool_axes else (step * q)
    expected_p = pose[:3] + (q.apply(v) if tool_axes else v) * dt
    np.testing.assert_allclose(out[:3], expected_p, atol=1e-15)
    got = Rotation.from_quat([*out[4:], out[3]])
    assert (got.inv() * expected_q).magnitude() < 1e-12


@pytest.mark.parametrize("pose, match", [
    ([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, np.nan], "finite"),  # a NaN
    ([0.0, 0.0, 0.0, 1.1, 0.0, 0.0, 0.0], "norm is 1.1"),  # not a unit quaternion
])
def test_checked_pose_refuses(pose, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        ros2.checked_pose(pose)


def test_checked_pose_normalises_within_the_tolerance() -> None:
    np.testing.assert_allclose(ros2.checked_pose([1, 2, 3, 1.0005, 0, 0, 0]), [1, 2, 3, 1, 0, 0, 0])


@pytest.mark.parametrize("bridge", [{"max_input_rate_hz": 20.0}], indirect=True)
def test_invalid_inputs_are_counted_and_dropped(bridge) -> None:
    config, session = bridge
    slot = commands(session)
    bad_quaternion = ros2.pose_stamped([0, 0, 0, 1, 0, 0, 0], 0, "world")
    bad_quaternion.pose.orientation.w = 2.0
    bad_value = ros2.pose_stamped([0, 0, 0, 1, 0, 0, 0], 0, "world")
    bad_value.pose.position.x = float("inf")
    for msg in (bad_quaternion, bad_value, ros2.pose_stamped([0, 0, 0, 1, 0, 0, 0], 0, "map")):
        ros_put(session, config.command_pose_topic, msg)
        time.sleep(0.08)
    session.put(ros2.topic_key(config.command_pose_topic, "geometry_msgs/msg/PoseStamped"), b"\x00\x01garbage")
    ros_put(session, config.command_twist_topic, ros2.twist_stamped([5.0, 0, 0], [0, 0, 0], 0, "world"))  # too fast
    time.sleep(0.08)
    ros_put(session, config.command_twist_topic, ros2.twist_stamped([0.1, 0, 0], [0, 0, 0], 0, "base_link"))
    time.sleep(0.08)
    for _ in range(2):  # back to back: faster than max_input_rate_hz (the second one; no arm state for the first)
        ros_put(session, config.command_twist_topic, ros2.twist_stamped([0.1, 0, 0], [0, 0, 0], 0, "world"))

    def counters() -> dict[str, int]:
        health = query_latest(session, KEYS.health(SERVICE), Health, 1.0)
        return {} if health is None else health.counters

    poll_until(lambda: counters().get("rejected_pose") == 4 and counters().get("rejected_twist") == 3, 2,
               "the rejects counted")
    assert counters()["received_pose"] == 4
    time.sleep(0.05)
    assert slot.peek() is None  # nothing valid came in: no command was published


@pytest.mark.parametrize("bridge", [{"robot_state_from_ros": True, "frame": ("surface=surface", "start=/start_pose")}],
                         indirect=True)
def test_the_robot_state_comes_from_tf_pose_topics_and_joint_states(bridge) -> None:
    _, session = bridge
    states: LatestSlot[ArmState] = LatestSlot(ArmState)
    frames: LatestSlot[TaskFrames] = LatestSlot(TaskFrames)
    subscribe_latest(session, KEYS.arm_state, ArmState, states)
    subscribe_latest(session, KEYS.task_frames, TaskFrames, frames)
    time.sleep(0.2)
    q = Rotation.from_rotvec([0.0, 0.4, 0.0]).as_quat()
    tool = np.array([0.5, 0.1, 0.7, q[3], *q[:3]])
    surface = np.array([0.6, 0.0, 0.2, 1.0, 0.0, 0.0, 0.0])
    start = np.array([0.3, 0.3, 0.5, 0.0, 1.0, 0.0, 0.0])
    for _ in range(10):
        now = time.time_ns()
        ros_put(session, "/tf", ros2.tf_message([
            ros2.transform_stamped(tool, now, "world", "tool0"),
            ros2.transform_stamped(surface, now, "world", "surface"),
            ros2.transform_stamped(start, now, "base_link", "tool0"),  # another parent: ignored
        ]))
        ros_put(session, "/start_pose", ros2.pose_stamped(start, now, "world"))
        ros_put(session, "/joint_states", ros2.joint_state(["a", "b"], [0.1, -0.2], [0, 0], [0, 0], now))
        time.sleep(0.02)
    poll_until(lambda: frames.peek() is not None and states.peek() is not None, 2, "ArmState and TaskFrames")
    state = states.peek()[0]
    np.testing.assert_allclose(state.pose, tool, atol=1e-12)
    np.testing.assert_array_equal(state.joint_positions, [0.1, -0.2])
    got = frames.peek()[0]
    assert got.names == ["surface", "start"]
    np.testing.assert_allclose(got.poses, [surface, start], atol=1e-12)


def test_under_the_routers_acl_the_bridge_logs_in_and_carries_ros_traffic(tmp_path, free_port) -> None:
    """A router with logins and the access-control list: the bridge's grants cover its teleassist and ROS keys."""
    endpoint = f"tcp/127.0.0.1:{free_port}"
    router = zenoh.open(zenoh.Config.from_file(str(write_security(tmp_path, KEYS, [endpoint], certificates=False))))
    stop = threading.Event()
    config = Config(zenoh=client_options(tmp_path, "ros2-bridge", endpoint))
    thread = threading.Thread(target=main, args=(config, stop), daemon=True)
    # The ROS node: the ACL has no subject for the robot's nodes; this one borrows the bridge's login.
    ros_node = zenoh.open(zenoh_config(client_options(tmp_path, "ros2-bridge", endpoint)))
    fusion = zenoh.open(zenoh_config(client_options(tmp_path, "assistance-fusion", endpoint)))
    try:
        slot = commands(fusion)
        thread.start()
        pose = np.array([0.1, 0.2, 0.3, 0.0, 0.0, 0.0, 1.0])
        poll_until(lambda: len([r for r in router.liveliness().get("@ros2_lv/0/**", timeout=0.5)
                                if r.ok is not None]) == 8, 5, "the bridge's 8 tokens at the router")
        deadline = time.monotonic() + 5
        while slot.peek() is None and time.monotonic() < deadline:
            ros_put(ros_node, config.command_pose_topic, ros2.pose_stamped(pose, time.time_ns(), "world"))
            time.sleep(0.01)
        assert slot.peek() is not None, "no OperatorCommand reached the fusion's login"
        np.testing.assert_array_equal(slot.peek()[0].pose, pose)
    finally:
        stop.set()
        thread.join(5)
        for session in (ros_node, fusion, router):
            session.close()


@pytest.mark.parametrize("argv, match", [
    (["--frame", "surface"], r"argument --frame: expected NAME=SOURCE"),  # no source
    (["--domain-id", "300"], r"argument --domain-id: Input should be less than or equal to 232"),  # out of range
    (["--rate-hz", "5000"], r"argument --rate-hz: Input should be less than or equal to 1000"),  # too fast
])
def test_bad_settings_exit_with_the_flag_named(argv: list[str], match: str, capsys) -> None:
    with pytest.raises(SystemExit):
        parse_settings(Config, argv, environ={})
    assert re.search(match, capsys.readouterr().err)


def test_the_domain_comes_from_ros_domain_id() -> None:
    assert parse_settings(Config, [], environ={"ROS_DOMAIN_ID": "7"}).domain_id == 7
