"""teleassist.ros2 against rmw_zenoh's design document, rosidl's published type hashes, Zenoh's own serializer
and an independent CDR implementation (mcap-ros2-support's dynamic serializer)."""

from __future__ import annotations

import numpy as np
import pytest
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from zenoh.ext import Int64, z_serialize

from teleassist import ros2

DESIGN = "https://github.com/ros2/rmw_zenoh/blob/2feea92b2e423b74ae2a4c0171c56ac851db45af/docs/design.md"
HPM = "https://github.com/hpmicro/hpm_sdk/blob/a52d08d1e9d28026c61f497eceb81f53a6786c35/middleware/microros/kilted/include"

# RIHS01 hashes as published: rmw_zenoh's design document (std_msgs/String, Jazzy) and rosidl_generator_c's output
# (the ``*__description.c`` / ``*__struct.h`` it generates, here as shipped in micro-ROS builds; the definitions of
# these types are the same in Jazzy and Kilted, and rosbags' Jazzy and Kilted stores agree, checked below).
PUBLISHED_HASHES = {
    # DESIGN, "Topic and Service name mapping to Zenoh key expressions"
    "std_msgs/msg/String": "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18",
    # HPM/geometry_msgs/geometry_msgs/msg/detail/pose_stamped__description.c
    "geometry_msgs/msg/PoseStamped": "RIHS01_10f3786d7d40fd2b54367835614bff85d4ad3b5dab62bf8bca0cc232d73b4cd8",
    # HPM/geometry_msgs/geometry_msgs/msg/detail/twist_stamped__description.c
    "geometry_msgs/msg/TwistStamped": "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64",
    # HPM/geometry_msgs/geometry_msgs/msg/detail/transform_stamped__description.c
    "geometry_msgs/msg/TransformStamped": "RIHS01_0a241f87d04668d94099cbb5ba11691d5ad32c2f29682e4eb5653424bd275206",
    # https://github.com/micro-ROS/micro_ros_arduino, src/tf2_msgs/msg/detail/tf_message__struct.h (TYPE_HASH)
    "tf2_msgs/msg/TFMessage": "RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087",
    # HPM/sensor_msgs/sensor_msgs/msg/detail/joint_state__description.c
    "sensor_msgs/msg/JointState": "RIHS01_a13ee3a330e346c9d87b5aa18d24e11690752bd33a0350f11c5882bc9179260e",
    # HPM/std_msgs/std_msgs/msg/detail/float64_multi_array__description.c
    "std_msgs/msg/Float64MultiArray": "RIHS01_1025ddc6b9552d191f89ef1a8d2f60f3d373e28b283d8891ddcc974e8c55397f",
}

STRING_HASH = PUBLISHED_HASHES["std_msgs/msg/String"]


@pytest.mark.parametrize("msgtype", ros2.MESSAGE_TYPES)
def test_type_hash_equals_the_published_value(msgtype):
    assert ros2.type_hash(msgtype) == PUBLISHED_HASHES[msgtype]


def test_jazzy_and_kilted_type_descriptions_agree_for_the_types_used():
    from rosbags.typesys import Stores, get_typestore

    kilted = get_typestore(Stores.ROS2_KILTED)
    assert all(kilted.hash_rihs01(t) == ros2.type_hash(t) for t in ros2.MESSAGE_TYPES)


@pytest.mark.parametrize(("args", "expected"), [
    # DESIGN: "chatter topic (with ROS_DOMAIN_ID=0 by default)"
    (("chatter", "std_msgs/msg/String"), f"0/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"),
    # DESIGN: "chatter topic, using /robot1 as a namespace"
    (("chatter", "std_msgs/msg/String", 0, "/robot1"), f"0/robot1/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"),
    # an absolute name ignores the namespace, a trailing slash is stripped
    (("/chatter/", "std_msgs/msg/String", 3, "/robot1"), f"3/chatter/std_msgs::msg::dds_::String_/{STRING_HASH}"),
])
def test_topic_key_equals_the_design_examples(args, expected):
    assert ros2.topic_key(*args) == expected


def test_dds_type_name():
    assert ros2.dds_type_name("geometry_msgs/msg/PoseStamped") == "geometry_msgs::msg::dds_::PoseStamped_"
    assert ros2.dds_type_name("example_interfaces/srv/AddTwoInts") == "example_interfaces::srv::dds_::AddTwoInts_"


def test_private_names_are_refused():
    with pytest.raises(ValueError, match="private names"):
        ros2.topic_key("~/pose", "geometry_msgs/msg/PoseStamped")


def test_liveliness_tokens_equal_the_design_examples():
    # DESIGN, "Graph Cache": the listener node, its subscription and the talker's publisher (depth 10 and 7).
    assert ros2.node_token(2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, "listener") == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener")
    assert ros2.entity_token("MS", 2, "aac3178e146ba6f1fc6e6a4085e77f21", 0, 10, "listener", "chatter",
                             "std_msgs/msg/String", ros2.QoS(depth=10)) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING_HASH}/::,10:,:,:,,")
    assert ros2.entity_token("MP", 2, "8b20917502ee955ac4476e0266340d5c", 0, 10, "talker", "/chatter",
                             "std_msgs/msg/String", ros2.QoS(depth=7)) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/std_msgs::msg::dds_::String_/"
        f"{STRING_HASH}/::,7:,:,:,,")


@pytest.mark.parametrize(("qos", "expected"), [
    (ros2.QoS(), "::,:,:,:,,"),  # all rmw_zenoh defaults
    (ros2.QoS(reliability=2, depth=1), "2::,1:,:,:,,"),  # best effort, depth 1 (a sensor stream)
    (ros2.QoS(durability=1, depth=1), ":1:,1:,:,:,,"),  # transient local (as /tf_static is published)
    (ros2.QoS(history=2, deadline=(1, 500)), "::2,:1,500:,:,,"),  # keep all, a deadline of 1 s 500 ns
])
def test_qos_key(qos, expected):
    assert ros2.qos_key(qos) == expected


def test_namespaced_tokens_mangle_every_slash():
    token = ros2.entity_token("MP", 0, "ab", 1, 4, "assist", "pose", "geometry_msgs/msg/PoseStamped",
                              namespace="/robot1/arm")
    assert token.split("/")[6:10] == ["%", "%robot1%arm", "assist", "%robot1%arm%pose"]


def test_entity_kind_is_checked():
    with pytest.raises(ValueError, match="kind: expected one of"):
        ros2.entity_token("NN", 0, "ab", 0, 1, "n", "t", "std_msgs/msg/String")


def test_attachment_layout_equals_zenohs_serializer():
    # The design document (Publishers): int64 LE sequence number, int64 LE time stamp, the GID's length in one
    # byte, the 16 GID bytes; rmw_zenoh writes it with zenoh::ext::Serializer, whose Python twin is z_serialize.
    gid = bytes(range(16))
    attachment = ros2.Attachment(sequence_number=42, source_timestamp_ns=1_700_000_000_123_456_789, source_gid=gid)
    data = ros2.bytes_from_attachment(attachment)
    assert data == z_serialize((Int64(42), Int64(1_700_000_000_123_456_789), gid)).to_bytes()
    assert len(data) == ros2.ATTACHMENT_SIZE == 33
    assert data[:8] == (42).to_bytes(8, "little") and data[16] == 16
    assert ros2.attachment_from_bytes(data) == attachment


@pytest.mark.parametrize(("data", "match"), [
    (b"\x00" * 32, "expected 33 bytes, got 32"),  # truncated
    (b"\x00" * 16 + b"\x08" + b"\x00" * 16, "length byte is 8"),  # wrong GID length
])
def test_malformed_attachment_is_refused(data, match):
    with pytest.raises(ValueError, match=match):
        ros2.attachment_from_bytes(data)


def test_short_gid_is_refused():
    with pytest.raises(ValueError, match="source_gid: expected 16 bytes"):
        ros2.bytes_from_attachment(ros2.Attachment(1, 2, b"\x01"))


POSE = np.array([0.5, -0.25, 1.125, 0.5, 0.5, -0.5, 0.5])  # (p, q) in teleassist order


def _messages():
    stamp = 1_700_000_000_250_000_000
    return [
        ros2.pose_stamped(POSE, stamp, "world"),
        ros2.twist_stamped([0.1, 0.0, -0.2], [0.0, 0.3, 0.0], stamp, "tool"),
        ros2.transform_stamped(POSE, stamp, "world", "probe"),
        ros2.tf_message([ros2.transform_stamped(POSE, stamp, "world", "probe"),
                         ros2.transform_stamped([0, 0, 0.1, 1, 0, 0, 0], stamp + 1, "probe", "tip")]),
        ros2.joint_state(["s0", "s1"], [0.1, -0.2], [0.0, 1.0], [2.0, 3.0], stamp),
        ros2.float64_multi_array(np.arange(6.0).reshape(2, 3)),
        ros2.status_string('{"state": "assisting"}'),
    ]


def _as_plain(value):
    """A message (rosbags dataclass or mcap-ros2 SimpleNamespace) as nested dicts and lists of floats."""
    if isinstance(value, np.ndarray | list | tuple):
        return [_as_plain(v) for v in value]
    names = getattr(value, "__dataclass_fields__", None) or getattr(value, "__slots__", None)
    if names:
        return {k: _as_plain(getattr(value, k)) for k in names if not k.startswith("_")}
    return value.item() if isinstance(value, np.generic) else value


@pytest.mark.parametrize("msg", _messages(), ids=lambda m: m.__msgtype__)
def test_cdr_round_trips_through_an_independent_serializer(msg):
    msgtype = msg.__msgtype__
    msgdef, _ = ros2.typestore().generate_msgdef(msgtype, ros_version=2)
    data = ros2.encode(msg)
    decoded = generate_dynamic(msgtype, msgdef)[msgtype](data)
    assert _as_plain(decoded) == _as_plain(msg)
    assert serialize_dynamic(msgtype, msgdef)[msgtype](decoded) == data  # the same bytes both ways
    assert _as_plain(ros2.decode(data, msgtype)) == _as_plain(msg)


def test_decode_refuses_a_truncated_payload():
    data = ros2.encode(ros2.pose_stamped(POSE, 0, "world"))
    with pytest.raises(ValueError, match="not a CDR geometry_msgs/msg/PoseStamped"):
        ros2.decode(data[:20], "geometry_msgs/msg/PoseStamped")


def test_pose_conversions_reorder_the_quaternion():
    ros_pose = ros2.ros_pose_from_pose(POSE)
    assert (ros_pose.orientation.x, ros_pose.orientation.y, ros_pose.orientation.z, ros_pose.orientation.w) == (
        0.5, -0.5, 0.5, 0.5)
    np.testing.assert_array_equal(ros2.pose_from_ros_pose(ros_pose), POSE)
    np.testing.assert_array_equal(ros2.pose_from_ros_transform(ros2.ros_transform_from_pose(POSE)), POSE)


@pytest.mark.parametrize("stamp_ns", [0, 1, 999_999_999, 1_700_000_000_123_456_789, -1])
def test_time_round_trip(stamp_ns):
    stamp = ros2.ros_time_from_ns(stamp_ns)
    assert 0 <= stamp.nanosec < 1_000_000_000
    assert ros2.ns_from_ros_time(stamp) == stamp_ns
