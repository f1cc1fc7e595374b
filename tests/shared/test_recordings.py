"""teleassist.recordings on recordings written here by the real libraries: rosbags' rosbag2 (sqlite3 and MCAP
storage) and ROS 1 writers, and mcap + mcap-ros2-support's writer for plain MCAP; interpolation checked against
scipy's Slerp, tf chains against scipy's Rotation."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import assert_quaternion_equal, rotation
from mcap_ros2.writer import Writer as McapWriter
from rosbags.rosbag1 import Writer as Bag1Writer
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Bag2Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Slerp

from teleassist import ros2
from teleassist.recordings import RecordingError, demonstrations_from_recording
from teleassist.synthetic import pose_ndt_demonstrations

T0_NS = 1_700_000_000_000_000_000  # the recordings' first stamp (ns since the epoch)
GAP_S = 2.0  # between two demonstrations in a recording
POSE_TOPICS = {"/tool_pose": "tool", "/surface_pose": "surface"}


@pytest.fixture(scope="module")
def source():
    """Two synthetic pose-task demonstrations, as stamps (ns) and poses of the tool and of the surface frame."""
    demos = pose_ndt_demonstrations(np.random.default_rng(0), n_demos=2, rate_hz=50.0)
    stamps, offset = [], T0_NS
    for demo in demos:
        stamps.append(offset + np.round((demo.t - demo.t[0]) * 1e9).astype(np.int64))
        offset = int(stamps[-1][-1]) + int(GAP_S * 1e9)
    return demos, stamps


def _pose_messages(source):
    """(topic, stamp_ns, PoseStamped) of both topics, in time order, in the ROS 2 Jazzy types."""
    demos, stamps = source
    out = []
    for demo, t_ns in zip(demos, stamps, strict=True):
        for i, stamp in enumerate(t_ns):
            out.append(("/tool_pose", int(stamp), ros2.pose_stamped(demo.X[i], int(stamp), "world")))
            out.append(("/surface_pose", int(stamp), ros2.pose_stamped(demo.frames["surface"][i], int(stamp),
                                                                        "world")))
    return out


def write_rosbag2(path, messages, storage=StoragePlugin.SQLITE3, types=None):
    ts = ros2.typestore()
    with Bag2Writer(path, version=9, storage_plugin=storage) as writer:
        connections = {}
        for topic, msgtype in (types or {}).items():
            connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
        for topic, stamp, msg in messages:
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msg.__msgtype__, typestore=ts)
            writer.write(connections[topic], stamp, ros2.encode(msg))
    return path


def write_rosbag1(path, messages):
    """A ROS 1 bag: the same messages in Noetic's types (Header with seq)."""
    ts = get_typestore(Stores.ROS1_NOETIC)
    T = ts.types
    with Bag1Writer(path) as writer:
        connections = {}
        for topic, stamp, msg in messages:
            msgtype = msg.__msgtype__
            if topic not in connections:
                connections[topic] = writer.add_connection(topic, msgtype, typestore=ts)
            p, q = msg.pose.position, msg.pose.orientation
            ros1 = T[msgtype](
                header=T["std_msgs/msg/Header"](seq=0, stamp=T["builtin_interfaces/msg/Time"](
                    sec=msg.header.stamp.sec, nanosec=msg.header.stamp.nanosec), frame_id=msg.header.frame_id),
                pose=T["geometry_msgs/msg/Pose"](
                    position=T["geometry_msgs/msg/Point"](x=p.x, y=p.y, z=p.z),
                    orientation=T["geometry_msgs/msg/Quaternion"](x=q.x, y=q.y, z=q.z, w=q.w)))
            writer.write(connections[topic], stamp, bytes(ts.serialize_ros1(ros1, msgtype)))
    return path


def _as_dict(value):
    if hasattr(value, "__dataclass_fields__"):
        return {k: _as_dict(getattr(value, k)) for k in value.__dataclass_fields__}
    if isinstance(value, list):
        return [_as_dict(v) for v in value]
    return value


def write_mcap(path, messages):
    """A plain ROS 2 MCAP file written by mcap-ros2-support (messages as dicts, schemas from the .msg text)."""
    with path.open("wb") as f:
        writer = McapWriter(f)
        schemas = {}
        for topic, stamp, msg in messages:
            msgtype = msg.__msgtype__
            if msgtype not in schemas:
                schemas[msgtype] = writer.register_msgdef(msgtype, ros2.typestore().generate_msgdef(
                    msgtype, ros_version=2)[0])
            writer.write_message(topic, schemas[msgtype], _as_dict(msg), log_time=stamp, publish_time=stamp)
        writer.finish()
    return path


def _check_equal_to_source(demos, source):
    expected, stamps = source
    assert len(demos) == len(expected)
    for demo, ref, t_ns in zip(demos, expected, stamps, strict=True):
        np.testing.assert_allclose(demo.t, (t_ns - T0_NS) / 1e9, rtol=0, atol=1e-12)
        np.testing.assert_allclose(demo.X[:, :3], ref.X[:, :3], rtol=0, atol=1e-12)
        assert_quaternion_equal(demo.X[:, 3:], ref.X[:, 3:], atol=1e-12)
        np.testing.assert_allclose(demo.frames["surface"][:, :3], ref.frames["surface"][:, :3], rtol=0, atol=1e-12)
        assert_quaternion_equal(demo.frames["surface"][:, 3:], ref.frames["surface"][:, 3:], atol=1e-12)
        assert demo.metadata["stamp_origin_ns"] == T0_NS


@pytest.mark.parametrize("kind", [
    "rosbag2-sqlite3",  # a rosbag2 folder with sqlite3 storage
    "rosbag2-mcap",  # a rosbag2 folder with MCAP storage
    "rosbag1",  # a ROS 1 .bag
    "mcap",  # a plain ROS 2 .mcap file
])
def test_pose_topics_read_back_equal_to_the_source(tmp_path, source, kind):
    messages = _pose_messages(source)
    if kind == "rosbag2-sqlite3":
        path = write_rosbag2(tmp_path / "bag", messages)
    elif kind == "rosbag2-mcap":
        path = write_rosbag2(tmp_path / "bag", messages, StoragePlugin.MCAP)
    elif kind == "rosbag1":
        path = write_rosbag1(tmp_path / "demo.bag", messages)
    else:
        path = write_mcap(tmp_path / "demo.mcap", messages)
    demos = demonstrations_from_recording(path, "pose", tool="/tool_pose", frames={"surface": "/surface_pose"})
    _check_equal_to_source(demos, source)
    assert [d.name for d in demos] == [f"{path.name}-0", f"{path.name}-1"]


def test_explicit_intervals_and_start_end(tmp_path, source):
    path = write_rosbag2(tmp_path / "bag", _pose_messages(source))
    frames = {"surface": "/surface_pose"}
    first = demonstrations_from_recording(path, tool="/tool_pose", frames=frames, start=0.5, end=1.5)
    assert len(first) == 1 and first[0].t[0] >= 0.5 and first[0].t[-1] <= 1.5
    both = demonstrations_from_recording(path, tool="/tool_pose", frames=frames, intervals=[(0.0, 1.0), (1.0, 2.0)])
    assert [(d.t[0], d.t[-1]) for d in both] == [(0.0, 1.0), (1.0, 2.0)]
    whole = demonstrations_from_recording(path, tool="/tool_pose", frames=frames, split_gap_s=10.0)
    assert len(whole) == 1  # the gap between the two is shorter than 10 s


def test_resampling_interpolates_linearly_and_by_slerp(tmp_path, source):
    path = write_mcap(tmp_path / "demo.mcap", _pose_messages(source))
    demos = demonstrations_from_recording(path, tool="/tool_pose", frames={"surface": "/surface_pose"}, rate_hz=33.0)
    ref, t_ns = source[0][0], source[1][0]
    t_ref = (t_ns - T0_NS) / 1e9
    demo = demos[0]
    np.testing.assert_allclose(np.diff(demo.t), 1 / 33.0, atol=1e-9)
    for j in range(3):
        np.testing.assert_allclose(demo.X[:, j], np.interp(demo.t, t_ref, ref.X[:, j]), rtol=0, atol=1e-12)
    slerp = Slerp(t_ref, rotation(ref.X[:, 3:]))
    assert_quaternion_equal(demo.X[:, 3:], slerp(demo.t).as_quat(scalar_first=True), atol=1e-9)


def test_tf_chain_with_static_frame(tmp_path):
    """world -> base (moving) -> probe (moving) and world -> surface (/tf_static); the tool is the probe."""
    rng = np.random.default_rng(3)
    n = 40
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * 20_000_000
    base = np.column_stack((rng.normal(size=(n, 3)), rotation(rng.normal(size=(n, 4))).as_quat(scalar_first=True)))
    probe = np.column_stack((rng.normal(size=(n, 3)), rotation(rng.normal(size=(n, 4))).as_quat(scalar_first=True)))
    surface = np.array([0.7, -0.1, 0.05, np.cos(0.2), 0.0, 0.0, np.sin(0.2)])
    messages = [("/tf_static", T0_NS, ros2.tf_message([ros2.transform_stamped(surface, T0_NS, "world", "surface")]))]
    for i in range(n):
        stamp = int(t_ns[i])
        messages.append(("/tf", stamp, ros2.tf_message([ros2.transform_stamped(base[i], stamp, "world", "base"),
                                                        ros2.transform_stamped(probe[i], stamp, "base", "probe")])))
        messages.append(("/probe_in_base", stamp, ros2.pose_stamped(probe[i], stamp, "base")))  # the same, a topic
    path = write_rosbag2(tmp_path / "bag", messages, StoragePlugin.MCAP)
    (demo,) = demonstrations_from_recording(path, tool="probe", frames={"surface": "surface"})
    R_base = rotation(base[:, 3:])
    expected_p = base[:, :3] + R_base.apply(probe[:, :3])
    expected_q = (R_base * rotation(probe[:, 3:])).as_quat(scalar_first=True)
    np.testing.assert_allclose(demo.X[:, :3], expected_p, rtol=0, atol=1e-12)
    assert_quaternion_equal(demo.X[:, 3:], expected_q, atol=1e-12)
    np.testing.assert_allclose(demo.frames["surface"], np.broadcast_to(surface, (n, 7)), rtol=0, atol=1e-15)
    (from_topic,) = demonstrations_from_recording(path, tool="/probe_in_base", frames={"surface": "surface"})
    np.testing.assert_array_equal(from_topic.X, demo.X)  # a topic's poses in a tf frame are composed the same way
    with pytest.raises(RecordingError, match="no tf path to the parent frame 'map'"):
        demonstrations_from_recording(path, tool="probe", frames={"surface": "surface"}, parent="map")


def test_planar_space_takes_x_y_and_yaw(tmp_path):
    n = 30
    t_ns = T0_NS + np.arange(n, dtype=np.int64) * 10_000_000
    yaw = np.linspace(-3.0, 3.0, n)
    xy = np.column_stack((np.linspace(0, 1, n), np.linspace(1, 0, n)))
    tool = np.column_stack((xy, np.zeros(n), np.cos(yaw / 2), np.zeros(n), np.zeros(n), np.sin(yaw / 2)))
    messages = []
    for i in range(n):
        messages.append(("/tool_pose", int(t_ns[i]), ros2.pose_stamped(tool[i], int(t_ns[i]), "world")))
        messages.append(("/surface_pose", int(t_ns[i]), ros2.pose_stamped([0, 0, 0, 1, 0, 0, 0], int(t_ns[i]),
                                                                           "world")))
    path = write_mcap(tmp_path / "planar.mcap", messages)
    (demo,) = demonstrations_from_recording(path, "planar", tool="/tool_pose", frames={"surface": "/surface_pose"})
    np.testing.assert_allclose(demo.X, np.column_stack((xy, yaw)), rtol=0, atol=1e-12)


# ---- bad recordings -----------------------------------------------------------------------------------------------
def _bag_with(tmp_path, extra=(), types=None, stamps_reversed=False):
    n = 5
    messages = []
    for i in range(n):
        stamp = T0_NS + (n - i if stamps_reversed else i) * 10_000_000
        messages.append(("/tool_pose", T0_NS + i, ros2.pose_stamped([0, 0, i, 1, 0, 0, 0], stamp, "world")))
        messages.append(("/surface_pose", T0_NS + i, ros2.pose_stamped([0, 0, 0, 1, 0, 0, 0], stamp, "world")))
    return write_rosbag2(tmp_path / "bag", [*messages, *extra], types=types)


@pytest.mark.parametrize(("kwargs", "match"), [
    # a topic the recording does not have
    ({"tool": "/nope"}, r"tool: '/nope' is neither a pose topic of the recording "
                        r"\(\['/idle', '/surface_pose', '/tool_pose'\]\) nor a tf child frame"),
    # a tf frame when the recording has no tf
    ({"frames": {"surface": "table"}}, r"frames\['surface'\]: 'table' is neither .*the recording has no /tf"),
    # a topic of a type that carries no pose
    ({"tool": "/status"}, r"tool: topic '/status' has type std_msgs/msg/String; expected one of"),
    # a topic with no messages
    ({"tool": "/idle"}, r"tool: topic '/idle' has no messages"),
    # bad arguments
    ({"space": "joint"}, r"space: expected 'pose' or 'planar'"),
    ({"rate_hz": 0.0}, r"rate_hz: expected a positive number of Hz"),
    ({"frames": {"sur.face": "/surface_pose"}}, r"frames: 'sur.face' is not a valid frame name"),
    ({"start": 10.0}, r"no demonstration of 2 samples or more"),
])
def test_bad_sources_are_named(tmp_path, kwargs, match):
    path = _bag_with(tmp_path, extra=[("/status", T0_NS, ros2.status_string("ok"))],
                     types={"/idle": "geometry_msgs/msg/PoseStamped"})
    args = {"tool": "/tool_pose", "frames": {"surface": "/surface_pose"}, **kwargs}
    with pytest.raises(RecordingError, match=match):
        demonstrations_from_recording(path, **args)


def test_out_of_order_stamps_are_refused(tmp_path):
    path = _bag_with(tmp_path, stamps_reversed=True)
    with pytest.raises(RecordingError, match=r"topic '/tool_pose': header stamps must be strictly increasing; "
                                             r"message 1"):
        demonstrations_from_recording(path, tool="/tool_pose", frames={"surface": "/surface_pose"})


def test_empty_recording(tmp_path):
    path = write_rosbag2(tmp_path / "bag", [])
    with pytest.raises(RecordingError, match=r"tool: '/tool_pose' is neither a pose topic of the recording \(\[\]\)"):
        demonstrations_from_recording(path, tool="/tool_pose", frames={"surface": "/surface_pose"})


def test_non_unit_quaternion_is_named(tmp_path):
    bad = [("/tool_pose", T0_NS + 99, ros2.pose_stamped([0, 0, 0, 0, 0, 0, 0], T0_NS + 10**9, "world"))]
    path = _bag_with(tmp_path, extra=bad)
    with pytest.raises(RecordingError, match=r"topic '/tool_pose': message 5 has an orientation of norm 0"):
        demonstrations_from_recording(path, tool="/tool_pose", frames={"surface": "/surface_pose"})


@pytest.mark.parametrize("kind", ["mcap", "rosbag1"])
def test_truncated_file_is_refused(tmp_path, source, kind):
    messages = _pose_messages(source)
    path = (write_mcap(tmp_path / "demo.mcap", messages) if kind == "mcap"
            else write_rosbag1(tmp_path / "demo.bag", messages))
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match="cannot be read"):
        demonstrations_from_recording(path, tool="/tool_pose", frames={"surface": "/surface_pose"})


def test_missing_file_and_unknown_format(tmp_path):
    with pytest.raises(RecordingError, match="no such file or folder"):
        demonstrations_from_recording(tmp_path / "none.bag", tool="/a", frames={"s": "/b"})
    (tmp_path / "x.csv").write_text("t\n")
    with pytest.raises(RecordingError, match=r"expected a ROS 1 \.bag, a rosbag2 folder or a \.mcap file"):
        demonstrations_from_recording(tmp_path / "x.csv", tool="/a", frames={"s": "/b"})
