"""ros2-bridge: teleassist's key space <-> ROS 2 over rmw_zenoh (CDR on rmw_zenoh's keys), no ROS installation.

In: the operator's PoseStamped or TwistStamped (integrated here, with the console's dead-man) -> OperatorCommand;
with ``--robot-state-from-ros``, the tool and task frames from /tf or PoseStamped topics -> ArmState, TaskFrames.
Out: each Reference -> PoseStamped, stiffness, damping (6x6) and authority; a JSON status. Topics, frames, units
and QoS: docs/ros2.md, section "The bridge".
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh
from pydantic import Field, field_validator

from teleassist import ros2
from teleassist.keys import DEFAULT_NAMESPACE, Keys
from teleassist.messages import ArmState, Health, OperatorCommand, Reference, StatusCode, TaskFrames
from teleassist.service_kit import ServiceRuntime, ServiceSettings, setting
from teleassist.transport import Counters, LatestSlot, ZenohOptions, declare_health, publisher_latest, subscribe_latest

__all__ = ["QOS", "SERVICE", "Bridge", "Config", "main"]

logger = logging.getLogger(__name__)

SERVICE = "ros2-bridge"
#: The QoS of every publisher and subscription: reliable, volatile, keep last 10 (rmw_zenoh's default otherwise).
QOS = ros2.QoS(depth=10)
#: A reject of the same kind is logged at most once per this period, in s (all are counted).
LOG_PERIOD_S = 1.0
_POSITIVE = {"gt": 0.0, "allow_inf_nan": False}


def _topic(default: str, text: str) -> Any:
    return setting(default, f"ROS topic of {text}", metavar="TOPIC")


class Config(ServiceSettings):
    """Settings of the bridge: ``python -m teleassist_services.ros2_bridge --help`` lists them with their help.

    A source (``--tool-source``, ``--frame NAME=SOURCE``) starting with ``/`` is a PoseStamped topic, any other a tf
    child frame whose parent is ``--world-frame`` on ``--tf-topic``.
    """

    zenoh: ZenohOptions = Field(default_factory=ZenohOptions)
    namespace: str = setting(DEFAULT_NAMESPACE, "robot namespace of every teleassist key")
    domain_id: int = setting(0, "ROS_DOMAIN_ID", env=("ROS_DOMAIN_ID", "TELEASSIST_DOMAIN_ID"), ge=0, le=232)
    ros_namespace: str = setting("/", "the ROS node's namespace")
    node_name: str = setting("teleassist_bridge", "the ROS node's name")
    world_frame: str = setting("world", "frame id of every pose in and out (the controller's base frame)")
    tool_frame: str = setting("tool0", "frame id of a TwistStamped along the tool's own axes")
    command_pose_topic: str = _topic("teleassist/command_pose", "the operator's PoseStamped (absolute pose)")
    command_twist_topic: str = _topic("teleassist/command_twist", "the operator's TwistStamped (velocity)")
    reference_topic: str = _topic("teleassist/reference", "the assisted reference (PoseStamped)")
    stiffness_topic: str = _topic("teleassist/stiffness", "the reference's 6x6 stiffness (Float64MultiArray)")
    damping_topic: str = _topic("teleassist/damping", "the reference's 6x6 damping (Float64MultiArray)")
    authority_topic: str = _topic("teleassist/authority", "the model's authority per DOF (Float64MultiArray)")
    status_topic: str = _topic("teleassist/status", "the bridge's status (String, JSON)")
    robot_state_from_ros: bool = setting(False, "take the arm's state and task frames from ROS (a real robot, "
                                         "instead of arm-simulation)")
    tf_topic: str = _topic("/tf", "the tf links (TFMessage)")
    tool_source: str = setting("tool0", "the tool: tf child frame or /PoseStamped topic", metavar="SOURCE")
    frame: tuple[str, ...] = setting(("surface=surface",), "task frame NAME=SOURCE (tf child frame or /topic); "
                                     "repeatable", metavar="NAME=SOURCE")
    joint_states_topic: str = _topic("/joint_states", "the JointState whose positions go into ArmState")
    rate_hz: float = setting(100.0, "rate of the OperatorCommand (and ArmState) puts, in Hz", le=1000.0,
                             **_POSITIVE)
    status_rate_hz: float = setting(2.0, "rate of the status puts, in Hz", **_POSITIVE)
    input_timeout_s: float = setting(0.1, "a ROS command older than this is a released dead-man, in s "
                                     "(MoveIt Servo's incoming_command_timeout)", **_POSITIVE)
    max_input_rate_hz: float = setting(1000.0, "ROS messages arriving faster than this on one topic are dropped, "
                                       "in Hz", **_POSITIVE)
    quaternion_tolerance: float = setting(1e-3, "largest |norm - 1| of an input quaternion", **_POSITIVE)
    max_speed_m_s: float = setting(1.0, "largest linear speed of a TwistStamped accepted, in m/s", **_POSITIVE)
    max_angular_speed_rad_s: float = setting(3.0, "largest angular speed of a TwistStamped accepted, in rad/s",
                                             **_POSITIVE)
    max_lead_m: float = setting(0.25, "the twist's command is kept this close to the arm's position, in m",
                                **_POSITIVE)
    position_variance: float = setting(1e-2, "the operator's variance per position coordinate, in m^2 (the "
                                       "console's default)", **_POSITIVE)
    orientation_variance: float = setting(1e-2, "per orientation coordinate, in rad^2", **_POSITIVE)
    mass_kg: float = setting(1.0, "the stiffness and damping are scaled by this mass (teleassist's are per unit "
                             "mass), in kg", **_POSITIVE)
    inertia_kg_m2: float = setting(1.0, "their rotational part by this inertia, in kg m^2", **_POSITIVE)
    duration_s: float | None = setting(None, "run this long, then exit 0, in s", default_text="until SIGINT/SIGTERM",
                                       ge=0.0, allow_inf_nan=False)

    @field_validator("namespace")
    @classmethod
    def _namespace(cls, value: str) -> str:
        Keys(value)
        return value

    @field_validator("frame")
    @classmethod
    def _frames(cls, value: tuple[str, ...]) -> tuple[str, ...]:
        parts = [item.partition("=") for item in value]
        if any(not name or not sep or not source for name, sep, source in parts):
            raise ValueError("expected NAME=SOURCE such as surface=surface_link")
        return value

    @property
    def frame_sources(self) -> dict[str, str]:
        """Task frame name -> its source."""
        return dict(item.split("=", 1) for item in self.frame)


class _RosPublisher:
    """A ROS publisher: its key, liveliness token, GID and the rmw_zenoh attachment on every put."""

    def __init__(self, bridge: Bridge, session: zenoh.Session, topic: str, msgtype: str) -> None:
        token = bridge.token("MP", topic, msgtype)
        self.gid = hashlib.blake2b(token.encode(), digest_size=ros2.GID_SIZE).digest()  # stable per publisher
        self.token = session.liveliness().declare_token(token)
        self.publisher = session.declare_publisher(bridge.key(topic, msgtype))
        self.seq = 0

    def put(self, msg: Any) -> None:
        attachment = ros2.Attachment(self.seq, time.time_ns(), self.gid)
        self.publisher.put(ros2.encode(msg), attachment=ros2.bytes_from_attachment(attachment))
        self.seq += 1

    def undeclare(self) -> None:
        self.publisher.undeclare()
        self.token.undeclare()


class Bridge:
    """The bridge's state: the newest ROS inputs (set by Zenoh callbacks), the command integrator and the loop."""

    def __init__(self, config: Config, clock: Callable[[], float] = time.monotonic) -> None:
        self.config = config
        self.keys = Keys(config.namespace)
        self.clock = clock
        self.counters = Counters()
        self.references: LatestSlot[Reference] = LatestSlot(Reference)
        self.states: LatestSlot[ArmState] = LatestSlot(ArmState)
        self._lock = threading.Lock()
        self._inputs: dict[str, tuple[Any, float]] = {}  # kind -> (value, receive time), newest only
        self._last_received: dict[str, float] = {}
        self._last_logged: dict[str, float] = {}
        self._zid = ""
        self._entity_ids = 0
        self.command: np.ndarray | None = None  # the integrated (or given) pose command
        self.engaged = False
        self.reason = "no ROS command received yet"
        self._tool: tuple[np.ndarray, float] | None = None
        self._frames: dict[str, np.ndarray] = {}
        self._joints = np.zeros(0)
        variances = [config.position_variance] * 3 + [config.orientation_variance] * 3
        self.covariance = np.diag(variances)
        self.gain_scale = np.diag([config.mass_kg] * 3 + [config.inertia_kg_m2] * 3)

    # -- names ------------------------------------------------------------------------------------------------------
    def key(self, topic: str, msgtype: str) -> str:
        return ros2.topic_key(topic, msgtype, self.config.domain_id, self.config.ros_namespace)

    def token(self, kind: str, topic: str, msgtype: str) -> str:
        cfg = self.config
        self._entity_ids += 1
        return ros2.entity_token(kind, cfg.domain_id, self._zid, 0, self._entity_ids, cfg.node_name, topic, msgtype,
                                 QOS, cfg.ros_namespace)

    # -- ROS inputs (Zenoh threads: decode, validate, hand over) -----------------------------------------------------
    def reject(self, kind: str, text: str) -> None:
        """Count a bad ROS input under ``rejected_<kind>`` and log it, at most once per LOG_PERIOD_S per kind."""
        self.counters.increment(f"rejected_{kind}")
        now = self.clock()
        if now - self._last_logged.get(kind, -math.inf) >= LOG_PERIOD_S:
            self._last_logged[kind] = now
            logger.warning("dropped a ROS %s input (%d so far): %s", kind, self.counters[f"rejected_{kind}"], text)

    def on_ros(self, kind: str, msgtype: str, parse: Callable[[Any], Any]) -> Callable[[zenoh.Sample], None]:
        """A subscriber callback: CDR -> ``parse(msg)`` (raising ValueError) -> the newest ``kind`` input."""

        def callback(sample: zenoh.Sample) -> None:
            now = self.clock()
            self.counters.increment(f"received_{kind}")
            if now - self._last_received.get(kind, -math.inf) < 1.0 / self.config.max_input_rate_hz:
                self.reject(kind, f"faster than {self.config.max_input_rate_hz:g} Hz")
                return
            self._last_received[kind] = now
            try:
                value = parse(ros2.decode(bytes(sample.payload), msgtype))
            except (ValueError, AttributeError, TypeError) as exc:
                self.reject(kind, str(exc))
                return
            if value is not None:
                with self._lock:
                    if isinstance(value, dict) and kind in self._inputs:  # tf links of several messages
                        value = {**self._inputs[kind][0], **value}
                    self._inputs[kind] = (value, now)
        return callback

    def _frame_id(self, header: Any, *expected: str) -> None:
        if header.frame_id not in expected:
            raise ValueError(f"header.frame_id: expected {' or '.join(map(repr, expected))}, got {header.frame_id!r}")

    def _pose(self, msg: Any) -> tuple[np.ndarray, int]:
        self._frame_id(msg.header, self.config.world_frame)
        pose = ros2.checked_pose(ros2.pose_from_ros_pose(msg.pose), self.config.quaternion_tolerance)
        return pose, ros2.ns_from_ros_time(msg.header.stamp)

    def _twist(self, msg: Any) -> tuple[np.ndarray, np.ndarray, bool, int]:
        cfg = self.config
        self._frame_id(msg.header, cfg.world_frame, cfg.tool_frame)
        t = msg.twist
        v = np.array([t.linear.x, t.linear.y, t.linear.z])
        w = np.array([t.angular.x, t.angular.y, t.angular.z])
        if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
            raise ValueError(f"twist: expected finite numbers, got {v.tolist()} {w.tolist()}")
        if np.linalg.norm(v) > cfg.max_speed_m_s or np.linalg.norm(w) > cfg.max_angular_speed_rad_s:
            raise ValueError(f"twist: speed {np.linalg.norm(v):.3g} m/s, {np.linalg.norm(w):.3g} rad/s above "
                             f"{cfg.max_speed_m_s:g} m/s, {cfg.max_angular_speed_rad_s:g} rad/s")
        return v, w, msg.header.frame_id == cfg.tool_frame, ros2.ns_from_ros_time(msg.header.stamp)

    def _tf(self, msg: Any) -> dict[str, np.ndarray] | None:
        """The poses of the wanted tf child frames whose parent is the world frame (other links are ignored)."""
        wanted = {self.config.tool_source, *self.config.frame_sources.values()}
        found = {}
        for link in msg.transforms:
            if link.header.frame_id == self.config.world_frame and link.child_frame_id in wanted:
                found[link.child_frame_id] = ros2.checked_pose(ros2.pose_from_ros_transform(link.transform),
                                                               self.config.quaternion_tolerance)
        return found or None

    def _joint_state(self, msg: Any) -> np.ndarray:
        q = np.asarray(msg.position, dtype=float)
        if not np.all(np.isfinite(q)) or len(q) != len(msg.name):
            raise ValueError(f"position: expected {len(msg.name)} finite numbers, got {q.tolist()}")
        return q

    def take(self, kind: str) -> tuple[Any, float] | None:
        with self._lock:
            return self._inputs.pop(kind, None)

    def peek(self, kind: str) -> tuple[Any, float] | None:
        with self._lock:
            return self._inputs.get(kind)

    # -- one tick ---------------------------------------------------------------------------------------------------
    def arm_pose(self, now: float) -> np.ndarray | None:
        """The arm's tool pose if fresh: from ROS, or from arm-simulation's ArmState."""
        if self.config.robot_state_from_ros:
            tool = self._tool
            return tool[0] if tool is not None and now - tool[1] <= self.config.input_timeout_s else None
        item = self.states.peek()
        if item is None or item[0].space != "pose" or now - item[1] > self.config.input_timeout_s:
            return None
        return item[0].pose

    def command_message(self, now: float, dt: float) -> OperatorCommand | None:
        """The OperatorCommand of this tick (``enabled`` False once the ROS stream stopped), None before any."""
        cfg = self.config
        items = {kind: self.peek(kind) for kind in ("pose", "twist")}
        fresh = [(item[1], kind, item[0]) for kind, item in items.items()
                 if item is not None and now - item[1] <= cfg.input_timeout_s]
        kind, stamp_ns = None, time.time_ns()
        if fresh:
            _, kind, value = max(fresh, key=lambda f: f[0])  # the newer stream drives
            arm = self.arm_pose(now)
            if kind == "pose":
                self.command, stamp_ns = value
            elif arm is None:
                kind, self.reason = None, "twist received but no fresh arm state to start from"
            else:
                v, w, tool_axes, stamp_ns = value
                if not self.engaged or self.command is None:
                    self.command = arm.copy()  # the clutch: start from where the arm is
                    self.counters.increment("engagements")
                pose = ros2.twist_step(self.command, v, w, dt, tool_axes)
                lead = pose[:3] - arm[:3]
                distance = float(np.linalg.norm(lead))
                if distance > cfg.max_lead_m:
                    pose[:3] = arm[:3] + lead * (cfg.max_lead_m / distance)
                self.command = pose
        engaged = kind is not None
        if engaged:
            self.reason = f"engaged ({kind})"
        elif self.command is not None and self.engaged:
            self.reason = "ROS command stream stopped: dead-man released, the fusion holds"
        self.engaged = engaged
        if self.command is None:
            return None
        return OperatorCommand("pose", self.command, self.covariance, enabled=engaged, source="ros2-bridge",
                               stamp_ns=stamp_ns)

    def absorb_state(self) -> None:
        """Fold the newest ROS tool pose, task frames and joints into the bridge's robot state."""
        cfg = self.config
        sources = {cfg.tool_source: "tool", **{s: n for n, s in cfg.frame_sources.items()}}
        found: dict[str, tuple[np.ndarray, float]] = {}
        tf = self.take("tf")
        if tf is not None:
            found.update((source, (pose, tf[1])) for source, pose in tf[0].items())
        for source in sources:
            item = self.take(f"pose:{source}")
            if item is not None:
                found[source] = (item[0][0], item[1])
        for source, (pose, t) in found.items():
            name = sources.get(source)
            if name == "tool":
                self._tool = (pose, t)
            elif name is not None:
                self._frames[name] = pose
        joints = self.take("joints")
        if joints is not None:
            self._joints = joints[0]

    def reference_messages(self, reference: Reference) -> list[tuple[str, Any]]:
        """(topic, ROS message) of a pose-space Reference: the pose, the scaled gains, the authority."""
        cfg = self.config
        return [
            (cfg.reference_topic, ros2.pose_stamped(reference.pose, reference.stamp_ns, cfg.world_frame)),
            (cfg.stiffness_topic, ros2.float64_multi_array(self.gain_scale @ reference.stiffness)),
            (cfg.damping_topic, ros2.float64_multi_array(self.gain_scale @ reference.damping)),
            (cfg.authority_topic, ros2.float64_multi_array(reference.authority)),
        ]

    def status(self) -> dict[str, Any]:
        item = self.references.peek()
        reference = None if item is None else item[0]
        return {"engaged": self.engaged, "reason": self.reason,
                "reference_seq": -1 if reference is None else reference.seq,
                "reference_status": None if reference is None else StatusCode(reference.status).name,
                "counters": self.counters.snapshot()}

    def health(self) -> Health:
        return Health(service=SERVICE, detail=self.reason, counters=self.counters.snapshot())

    # -- wiring and the loop ----------------------------------------------------------------------------------------
    def run(self, session: zenoh.Session, stop: threading.Event) -> int:
        cfg, keys = self.config, self.keys
        self._zid = str(session.info.zid())
        declared: list[Any] = [session.liveliness().declare_token(
            ros2.node_token(cfg.domain_id, self._zid, 0, cfg.node_name, cfg.ros_namespace))]

        def subscribe(topic: str, msgtype: str, kind: str, parse: Callable[[Any], Any]) -> None:
            declared.append(session.liveliness().declare_token(self.token("MS", topic, msgtype)))
            declared.append(session.declare_subscriber(self.key(topic, msgtype), self.on_ros(kind, msgtype, parse)))

        subscribe(cfg.command_pose_topic, "geometry_msgs/msg/PoseStamped", "pose", self._pose)
        subscribe(cfg.command_twist_topic, "geometry_msgs/msg/TwistStamped", "twist", self._twist)
        ros_out = {topic: _RosPublisher(self, session, topic, msgtype) for topic, msgtype in (
            (cfg.reference_topic, "geometry_msgs/msg/PoseStamped"),
            (cfg.stiffness_topic, "std_msgs/msg/Float64MultiArray"),
            (cfg.damping_topic, "std_msgs/msg/Float64MultiArray"),
            (cfg.authority_topic, "std_msgs/msg/Float64MultiArray"),
            (cfg.status_topic, "std_msgs/msg/String"))}
        declared += [subscribe_latest(session, keys.reference, Reference, self.references)]
        state_out = frames_out = None
        if cfg.robot_state_from_ros:
            subscribe(cfg.tf_topic, "tf2_msgs/msg/TFMessage", "tf", self._tf)
            for source in {cfg.tool_source, *cfg.frame_sources.values()}:
                if source.startswith("/"):
                    subscribe(source, "geometry_msgs/msg/PoseStamped", f"pose:{source}", self._pose)
            subscribe(cfg.joint_states_topic, "sensor_msgs/msg/JointState", "joints", self._joint_state)
            state_out = publisher_latest(session, keys.arm_state)
            frames_out = publisher_latest(session, keys.task_frames)
            declared += [state_out, frames_out]
        else:
            declared.append(subscribe_latest(session, keys.arm_state, ArmState, self.states))
        command_out = publisher_latest(session, keys.operator_command)
        declared += [command_out, *ros_out.values()]
        logger.info("%s: ROS domain %d, node %s%s, zid %s; commands from %s / %s, references to %s", SERVICE,
                    cfg.domain_id, cfg.ros_namespace, cfg.node_name, self._zid, cfg.command_pose_topic,
                    cfg.command_twist_topic, cfg.reference_topic)
        try:
            with declare_health(session, keys, SERVICE, self.health):
                self._loop(stop, command_out, state_out, frames_out, ros_out)
        finally:
            for item in reversed(declared):
                item.undeclare()
        logger.info("stopped: %s", self.counters.snapshot())
        return 0

    def _loop(self, stop: threading.Event, command_out: Any, state_out: Any, frames_out: Any,
              ros_out: dict[str, _RosPublisher]) -> None:
        cfg, dt = self.config, 1.0 / self.config.rate_hz
        next_t = next_status = self.clock()
        seq = frames_seq = state_seq = 0
        last_reference: Reference | None = None
        while not stop.is_set():
            now = self.clock()
            if cfg.robot_state_from_ros:
                self.absorb_state()
                arm = self.arm_pose(now)
                if arm is not None:
                    state_out.put(ArmState("pose", arm, np.zeros(6), joint_positions=self._joints,
                                           status_text="from ROS", seq=state_seq).encode())
                    state_seq += 1
                if arm is not None and len(self._frames) == len(cfg.frame_sources):
                    names = list(cfg.frame_sources)
                    frames_out.put(TaskFrames("pose", names, np.stack([self._frames[n] for n in names]),
                                              seq=frames_seq).encode())
                    frames_seq += 1
            command = self.command_message(now, dt)
            if command is not None:
                command.seq = seq
                command_out.put(command.encode())
                self.counters.increment("commands")
                seq += 1
            item = self.references.peek()
            if item is not None and item[0] is not last_reference:
                last_reference = item[0]
                if item[0].space != "pose":
                    self.reject("reference", f"space {item[0].space!r}: the bridge carries 'pose' only")
                else:
                    for topic, msg in self.reference_messages(item[0]):
                        ros_out[topic].put(msg)
                    self.counters.increment("references")
            if now >= next_status:
                next_status = now + 1.0 / cfg.status_rate_hz
                ros_out[cfg.status_topic].put(ros2.status_string(json.dumps(self.status())))
            next_t += dt
            delay = next_t - self.clock()
            if delay < -20 * dt:
                next_t = self.clock()  # far behind: skip ahead
            stop.wait(max(0.0, delay))


def main(config: Config, stop: threading.Event | None = None) -> int:
    """Run the bridge until ``stop`` is set, ``config.duration_s`` elapsed, or SIGINT/SIGTERM; returns 0."""
    with ServiceRuntime(config.zenoh, stop, duration_s=config.duration_s) as runtime:
        return Bridge(config).run(runtime.session, runtime.stop)
