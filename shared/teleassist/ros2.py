"""ROS 2 over rmw_zenoh: key expressions, liveliness tokens, the sample attachment, CDR messages and poses.

Pure functions (no I/O); types, type hashes and CDR come from rosbags' ROS 2 Jazzy typestore. The conventions
are rmw_zenoh's (docs/design.md of github.com/ros2/rmw_zenoh); docs/ros2.md describes them with the units, frames
and quaternion order at this edge (ROS ``(x, y, z, w)``, teleassist ``(w, x, y, z)``).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore
from rosbags.typesys.store import Typestore

from teleassist import quaternion as quat

__all__ = [
    "ATTACHMENT_SIZE",
    "GID_SIZE",
    "MESSAGE_TYPES",
    "Attachment",
    "QoS",
    "attachment_from_bytes",
    "bytes_from_attachment",
    "checked_pose",
    "dds_type_name",
    "decode",
    "encode",
    "entity_token",
    "float64_multi_array",
    "fully_qualified_name",
    "joint_state",
    "mangle_name",
    "node_token",
    "ns_from_ros_time",
    "pose_from_ros_pose",
    "pose_from_ros_transform",
    "pose_stamped",
    "qos_key",
    "ros_pose_from_pose",
    "ros_time_from_ns",
    "ros_transform_from_pose",
    "status_string",
    "tf_message",
    "topic_key",
    "transform_stamped",
    "twist_stamped",
    "twist_step",
    "type_hash",
    "typestore",
]

Array = NDArray[np.float64]

#: The messages teleassist exchanges with ROS 2 (status travels as std_msgs/msg/String holding JSON).
MESSAGE_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/TwistStamped",
    "geometry_msgs/msg/TransformStamped",
    "tf2_msgs/msg/TFMessage",
    "sensor_msgs/msg/JointState",
    "std_msgs/msg/Float64MultiArray",
    "std_msgs/msg/String",
)
GID_SIZE = 16  # bytes, RMW_GID_STORAGE_SIZE
ATTACHMENT_SIZE = 8 + 8 + 1 + GID_SIZE  # bytes
_ATTACHMENT = struct.Struct("<qqB")  # sequence number, source time stamp (ns since the UNIX epoch), GID length
_ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")  # node, publisher, subscription, service server, service client


@cache
def typestore() -> Typestore:
    """rosbags' ROS 2 Jazzy typestore (built once)."""
    return get_typestore(Stores.ROS2_JAZZY)


# ---- names and key expressions ------------------------------------------------------------------------------------
def dds_type_name(msgtype: str) -> str:
    """``pkg/msg/Type`` -> ``pkg::msg::dds_::Type_``, the type name as declared in DDS for CDR."""
    package, kind, name = msgtype.split("/")
    return f"{package}::{kind}::dds_::{name}_"


def type_hash(msgtype: str) -> str:
    """The REP-2016 type hash ``RIHS01_<sha256 hex>`` of ``msgtype`` (rosbags' Jazzy type descriptions)."""
    return typestore().hash_rihs01(msgtype)


def mangle_name(name: str) -> str:
    """Every ``/`` replaced by ``%`` (how names sit in one chunk of a liveliness token)."""
    return name.replace("/", "%")


def fully_qualified_name(name: str, namespace: str = "/") -> str:
    """``name`` expanded in ``namespace`` (``chatter`` in ``/robot1`` -> ``/robot1/chatter``); ``~`` is unsupported."""
    if name.startswith("~"):
        raise ValueError(f"name: private names ({name!r}) are not supported; give the full name")
    if name.startswith("/"):
        return name
    return f"{namespace.rstrip('/')}/{name}"


def topic_key(topic: str, msgtype: str, domain_id: int = 0, namespace: str = "/") -> str:
    """The key expression of a topic: ``<domain_id>/<fully qualified name>/<DDS type name>/<type hash>``.

    The name's leading and trailing ``/`` are stripped, as rmw_zenoh's ``TopicInfo`` does:
    ``topic_key("chatter", "std_msgs/msg/String")`` is ``0/chatter/std_msgs::msg::dds_::String_/RIHS01_df66...``.
    """
    name = fully_qualified_name(topic, namespace).strip("/")
    return f"{domain_id}/{name}/{dds_type_name(msgtype)}/{type_hash(msgtype)}"


@dataclass(frozen=True)
class QoS:
    """A resolved ROS 2 QoS profile, the rmw enum values; the defaults are rmw_zenoh's (its ``qos.cpp``).

    reliability: 1 reliable, 2 best effort; durability: 1 transient local, 2 volatile; history: 1 keep last,
    2 keep all; liveliness: 1 automatic, 3 manual by topic. Durations are ``(sec, nsec)``; the default,
    ``RMW_DURATION_INFINITE``, is ``(9223372036, 854775807)``.
    """

    reliability: int = 1
    durability: int = 2
    history: int = 1
    depth: int = 42
    deadline: tuple[int, int] = (9223372036, 854775807)
    lifespan: tuple[int, int] = (9223372036, 854775807)
    liveliness: int = 1
    liveliness_lease_duration: tuple[int, int] = (9223372036, 854775807)


def qos_key(qos: QoS) -> str:
    """rmw_zenoh's compact QoS chunk (``qos_to_keyexpr``): fields equal to the default are left empty.

    ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:<liveliness>,<lease s>,<ns>``;
    a keep-last subscription of depth 10 is ``::,10:,:,:,,``.
    """
    default = QoS()

    def f(name: str, i: int | None = None) -> str:
        value, ref = getattr(qos, name), getattr(default, name)
        if i is not None:
            value, ref = value[i], ref[i]
        return "" if value == ref else str(value)

    return (f"{f('reliability')}:{f('durability')}:{f('history')},{f('depth')}:{f('deadline', 0)},{f('deadline', 1)}"
            f":{f('lifespan', 0)},{f('lifespan', 1)}:{f('liveliness')},{f('liveliness_lease_duration', 0)},"
            f"{f('liveliness_lease_duration', 1)}")


def node_token(domain_id: int, zid: str, node_id: int, node_name: str, namespace: str = "/",
               enclave: str = "/") -> str:
    """The liveliness token of a node:
    ``@ros2_lv/<domain_id>/<zid>/<node_id>/<node_id>/NN/<mangled enclave>/<mangled namespace>/<node_name>``.

    ``zid`` is the Zenoh session id as text (``str(session.zid())``); the default enclave and namespace ``/``
    both mangle to ``%``.
    """
    return (f"@ros2_lv/{domain_id}/{zid}/{node_id}/{node_id}/NN/{mangle_name(enclave)}/{mangle_name(namespace)}/"
            f"{mangle_name(node_name)}")


def entity_token(kind: str, domain_id: int, zid: str, node_id: int, entity_id: int, node_name: str, topic: str,
                 msgtype: str, qos: QoS | None = None, namespace: str = "/", enclave: str = "/") -> str:
    """The liveliness token of a publisher (``MP``), subscription (``MS``), service server (``SS``) or client (``SC``).

    ``.../<entity_id>/<kind>/<enclave>/<namespace>/<node_name>/<mangled fully qualified name>/<DDS type name>/
    <type hash>/<qos>``, all after the node's ``@ros2_lv/<domain_id>/<zid>/<node_id>``.
    """
    if kind not in _ENTITY_KINDS[1:]:
        raise ValueError(f"kind: expected one of {list(_ENTITY_KINDS[1:])}, got {kind!r}")
    name = mangle_name(fully_qualified_name(topic, namespace))
    return (f"@ros2_lv/{domain_id}/{zid}/{node_id}/{entity_id}/{kind}/{mangle_name(enclave)}/"
            f"{mangle_name(namespace)}/{mangle_name(node_name)}/{name}/{dds_type_name(msgtype)}/"
            f"{type_hash(msgtype)}/{qos_key(qos or QoS())}")


# ---- the attachment of every sample -------------------------------------------------------------------------------
@dataclass(frozen=True)
class Attachment:
    """What rmw_zenoh attaches to each put: a sequence number, the source time stamp and the publisher's GID."""

    sequence_number: int
    source_timestamp_ns: int  # ns since the UNIX epoch
    source_gid: bytes  # GID_SIZE bytes


def bytes_from_attachment(attachment: Attachment) -> bytes:
    """int64 LE sequence number, int64 LE time stamp (ns), one byte 16 (the GID's length), the 16 GID bytes."""
    if len(attachment.source_gid) != GID_SIZE:
        raise ValueError(f"source_gid: expected {GID_SIZE} bytes, got {len(attachment.source_gid)}")
    return _ATTACHMENT.pack(attachment.sequence_number, attachment.source_timestamp_ns, GID_SIZE) + bytes(
        attachment.source_gid)


def attachment_from_bytes(data: bytes) -> Attachment:
    """Inverse of :func:`bytes_from_attachment`; ``ValueError`` naming the field for a malformed attachment."""
    data = bytes(data)
    if len(data) != ATTACHMENT_SIZE:
        raise ValueError(f"attachment: expected {ATTACHMENT_SIZE} bytes, got {len(data)}")
    sequence_number, stamp_ns, gid_size = _ATTACHMENT.unpack_from(data)
    if gid_size != GID_SIZE:
        raise ValueError(f"attachment: source_gid length byte is {gid_size}, expected {GID_SIZE}")
    return Attachment(sequence_number, stamp_ns, data[_ATTACHMENT.size:])


# ---- CDR ------------------------------------------------------------------------------------------------------------
def encode(msg: Any) -> bytes:
    """CDR bytes (little-endian, with the 4-byte encapsulation header) of a rosbags message."""
    return bytes(typestore().serialize_cdr(msg, msg.__msgtype__))


def decode(data: bytes, msgtype: str) -> Any:
    """The rosbags message of ``msgtype`` in CDR ``data``; ``ValueError`` if the bytes do not hold one."""
    try:
        return typestore().deserialize_cdr(data, msgtype)
    except (SerdeError, IndexError, KeyError, TypeError, ValueError, struct.error) as exc:
        raise ValueError(f"payload: not a CDR {msgtype} ({type(exc).__name__}: {exc})") from None


def _msg(msgtype: str, **fields: Any) -> Any:
    return typestore().types[msgtype](**fields)


def ros_time_from_ns(stamp_ns: int) -> Any:
    """builtin_interfaces/msg/Time of ``stamp_ns`` ns since the epoch (``nanosec`` in ``[0, 1e9)``)."""
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    return _msg("builtin_interfaces/msg/Time", sec=sec, nanosec=nanosec)


def ns_from_ros_time(stamp: Any) -> int:
    """ns since the epoch of a builtin_interfaces/msg/Time (or anything with ``sec`` and ``nanosec``)."""
    return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)


def _header(stamp_ns: int, frame_id: str) -> Any:
    return _msg("std_msgs/msg/Header", stamp=ros_time_from_ns(stamp_ns), frame_id=frame_id)


def ros_pose_from_pose(pose: ArrayLike) -> Any:
    """geometry_msgs/msg/Pose of a teleassist pose ``(px, py, pz, qw, qx, qy, qz)`` (m; quaternion scalar first)."""
    p = np.asarray(pose, dtype=float)
    x, y, z, w = (float(v) for v in quat.xyzw_from_wxyz(p[3:7]))
    return _msg("geometry_msgs/msg/Pose",
                position=_msg("geometry_msgs/msg/Point", x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=_msg("geometry_msgs/msg/Quaternion", x=x, y=y, z=z, w=w))


def pose_from_ros_pose(pose: Any) -> Array:
    """A teleassist pose ``(px, py, pz, qw, qx, qy, qz)`` from a geometry_msgs/msg/Pose (ROS ``x, y, z, w``)."""
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y, p.z, q.w, q.x, q.y, q.z], dtype=float)


def ros_transform_from_pose(pose: ArrayLike) -> Any:
    """geometry_msgs/msg/Transform (translation, rotation) of a teleassist pose."""
    ros = ros_pose_from_pose(pose)
    p = ros.position
    return _msg("geometry_msgs/msg/Transform", translation=_msg("geometry_msgs/msg/Vector3", x=p.x, y=p.y, z=p.z),
                rotation=ros.orientation)


def pose_from_ros_transform(transform: Any) -> Array:
    """A teleassist pose from a geometry_msgs/msg/Transform."""
    p, q = transform.translation, transform.rotation
    return np.array([p.x, p.y, p.z, q.w, q.x, q.y, q.z], dtype=float)


def pose_stamped(pose: ArrayLike, stamp_ns: int, frame_id: str) -> Any:
    """geometry_msgs/msg/PoseStamped: ``pose`` (teleassist order) in ``frame_id`` at ``stamp_ns``."""
    return _msg("geometry_msgs/msg/PoseStamped", header=_header(stamp_ns, frame_id), pose=ros_pose_from_pose(pose))


def transform_stamped(pose: ArrayLike, stamp_ns: int, frame_id: str, child_frame_id: str) -> Any:
    """geometry_msgs/msg/TransformStamped: the pose of ``child_frame_id`` in ``frame_id`` (tf's convention)."""
    return _msg("geometry_msgs/msg/TransformStamped", header=_header(stamp_ns, frame_id),
                child_frame_id=child_frame_id, transform=ros_transform_from_pose(pose))


def tf_message(transforms: list[Any]) -> Any:
    """tf2_msgs/msg/TFMessage of TransformStamped messages."""
    return _msg("tf2_msgs/msg/TFMessage", transforms=list(transforms))


def twist_stamped(linear: ArrayLike, angular: ArrayLike, stamp_ns: int, frame_id: str) -> Any:
    """geometry_msgs/msg/TwistStamped: ``linear`` in m/s and ``angular`` in rad/s, both in ``frame_id``."""
    v, w = (np.asarray(a, dtype=float) for a in (linear, angular))

    def vec(a: Array) -> Any:
        return _msg("geometry_msgs/msg/Vector3", x=float(a[0]), y=float(a[1]), z=float(a[2]))

    return _msg("geometry_msgs/msg/TwistStamped", header=_header(stamp_ns, frame_id),
                twist=_msg("geometry_msgs/msg/Twist", linear=vec(v), angular=vec(w)))


def joint_state(names: list[str], position: ArrayLike, velocity: ArrayLike, effort: ArrayLike,
                stamp_ns: int, frame_id: str = "") -> Any:
    """sensor_msgs/msg/JointState (rad or m, rad/s or m/s, N m or N; one entry per joint name)."""
    arrays = [np.asarray(a, dtype=np.float64).reshape(-1) for a in (position, velocity, effort)]
    return _msg("sensor_msgs/msg/JointState", header=_header(stamp_ns, frame_id), name=list(names),
                position=arrays[0], velocity=arrays[1], effort=arrays[2])


def float64_multi_array(values: ArrayLike) -> Any:
    """std_msgs/msg/Float64MultiArray of ``values`` (row-major, one dimension per axis, labels empty)."""
    a = np.asarray(values, dtype=np.float64)
    strides = np.cumprod(a.shape[::-1])[::-1] if a.ndim else []
    dims = [_msg("std_msgs/msg/MultiArrayDimension", label="", size=int(n), stride=int(s))
            for n, s in zip(a.shape, strides, strict=True)]
    return _msg("std_msgs/msg/Float64MultiArray", layout=_msg("std_msgs/msg/MultiArrayLayout", dim=dims,
                                                              data_offset=0), data=a.reshape(-1))


def status_string(text: str) -> Any:
    """std_msgs/msg/String (status travels as JSON text)."""
    return _msg("std_msgs/msg/String", data=text)


# ---- checks and integration at the edge ---------------------------------------------------------------------------
def checked_pose(pose: ArrayLike, tolerance: float = 1e-3) -> Array:
    """``pose`` ``(px, py, pz, qw, qx, qy, qz)`` with its quaternion normalised.

    Raises
    ------
    ValueError
        If a value is not finite, or the quaternion's norm is further than ``tolerance`` from 1.
    """
    p = np.array(pose, dtype=float).reshape(7)
    if not np.all(np.isfinite(p)):
        raise ValueError(f"pose: expected finite numbers, got {p.tolist()}")
    norm = float(np.linalg.norm(p[3:]))
    if abs(norm - 1.0) > tolerance:
        raise ValueError(f"pose: the quaternion's norm is {norm:.6g}, expected 1 within {tolerance:g}")
    p[3:] /= norm
    return p


def twist_step(pose: ArrayLike, linear: ArrayLike, angular: ArrayLike, dt: float, tool_axes: bool = False) -> Array:
    """``pose`` moved by a constant twist for ``dt`` s: ``p + v dt`` and ``Exp(w dt) q`` (Hamilton, scalar first).

    ``linear`` (m/s) and ``angular`` (rad/s) are along the world axes, or with ``tool_axes`` along the tool's own
    (``p + R(q) v dt`` and ``q Exp(w dt)``), MoveIt Servo's planning-frame and end-effector-frame commands.
    """
    p = np.array(pose, dtype=float)
    v, w = (np.asarray(a, dtype=float) * dt for a in (linear, angular))
    rotation = quat.from_rotvec(w)
    if tool_axes:
        p[:3] += quat.matrix_from_quaternion(p[3:]) @ v
        q = quat.multiply(p[3:], rotation)
    else:
        p[:3] += v
        q = quat.multiply(rotation, p[3:])
    p[3:] = q / np.linalg.norm(q)
    return p
