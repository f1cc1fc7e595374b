"""Demonstrations from ROS recordings: ROS 1 bags, rosbag2 folders or storage files (sqlite3, MCAP), MCAP files.

:func:`demonstrations_from_recording` reads the tool's and the task frames' poses (PoseStamped or TransformStamped
topics, or tf frames), resamples them onto one clock and splits them into demonstrations. Reading is a thin shell
over rosbags' AnyReader; the rest is pure numpy. docs/ros2.md gives the rules.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from rosbags.serde import SerdeError

from teleassist import quaternion as quat
from teleassist.demonstrations import Demonstration, check_frame_name, make_demonstration
from teleassist.ros2 import ns_from_ros_time, pose_from_ros_pose, pose_from_ros_transform, typestore
from teleassist.spaces import space_from_name

__all__ = ["POSE_TYPES", "TF_TOPICS", "RecordingError", "demonstrations_from_recording"]

Array = NDArray[np.float64]

POSE_TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TransformStamped")
TF_TOPICS = ("/tf", "/tf_static")
_TF_TYPE = "tf2_msgs/msg/TFMessage"
_MAX_CHAIN = 32  # tf links followed from a frame to the parent before giving up (a cycle)


class RecordingError(ValueError):
    """A recording that cannot give demonstrations; the message names the file, topic, frame or field."""


@dataclass(frozen=True)
class _Series:
    """Poses ``(p, q)`` (q scalar first) of one source in ``frame``, at strictly increasing stamps."""

    what: str  # "topic '/x'" or "tf frame 'x'", for messages
    frame: str  # the frame the poses are in (header.frame_id)
    t_ns: NDArray[np.int64]
    poses: Array  # (n, 7)
    static: bool = False  # a /tf_static link: one pose, at every time


def demonstrations_from_recording(
    path: str | Path,
    space: str = "pose",
    tool: str = "",
    frames: Mapping[str, str] | None = None,
    *,
    parent: str = "world",
    start: float | None = None,
    end: float | None = None,
    intervals: Sequence[tuple[float, float]] | None = None,
    rate_hz: float | None = None,
    split_gap_s: float = 0.5,
    name: str = "",
) -> list[Demonstration]:
    """Demonstrations of the tool's poses with the task frames' poses, all in ``parent``, from one recording.

    Parameters
    ----------
    path : str or Path
        A ROS 1 ``.bag``, a rosbag2 folder (sqlite3 or MCAP storage), a rosbag2 sqlite3 file (``.db3``, read
        without its folder's metadata.yaml) or a ROS 2 ``.mcap`` file (plain, or a rosbag2 folder's storage file).
    space : {"pose", "planar"}
        ``pose``: ``(p, q)`` with q scalar first; ``planar``: ``(x, y, yaw)`` of the same poses (yaw about z).
    tool : str
        A topic (geometry_msgs/msg/PoseStamped or TransformStamped) or a tf child frame.
    frames : mapping of str to str
        Task frame name -> topic or tf child frame, e.g. ``{"surface": "/surface_pose"}``.
    parent : str, default="world"
        The frame every pose is expressed in. A topic's poses must be in ``parent`` or in a tf frame; tf frames
        are followed link by link (each link interpolated at the clock's times, /tf_static links constant).
    start, end : float, optional
        Keep ``[start, end]``, in s from the tool's first stamp (the recording's time origin).
    intervals : sequence of (float, float), optional
        Explicit demonstrations, in s from the same origin; gaps still cut them.
    rate_hz : float, optional
        Resample every source onto a uniform clock at this rate (Hz); by default the clock is the tool's stamps.
    split_gap_s : float, default=0.5
        A gap longer than this (s) between two stamps of any moving source ends one demonstration.
    name : str
        Prefix of the demonstrations' names (``<name>-<index>``; default the recording's file name).

    Returns
    -------
    list of Demonstration
        ``t`` in s from the time origin; ``metadata`` holds the sources, the parent and the origin in ns.

    Raises
    ------
    RecordingError
        Naming the missing topic or frame, the bad type or field, or what cannot be read.
    """
    path = Path(path)
    if space not in ("pose", "planar"):
        raise RecordingError(f"space: expected 'pose' or 'planar', got {space!r}")
    if not tool:
        raise RecordingError("tool: give a topic or a tf frame for the tool's pose")
    if not frames:
        raise RecordingError("frames: give at least one task frame, e.g. {'surface': '/surface_pose'}")
    try:
        for frame_name in frames:
            check_frame_name(frame_name, "frames")
    except ValueError as exc:
        raise RecordingError(str(exc)) from None
    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0):
        raise RecordingError(f"rate_hz: expected a positive number of Hz, got {rate_hz!r}")
    if not (math.isfinite(split_gap_s) and split_gap_s > 0):
        raise RecordingError(f"split_gap_s: expected a positive number of s, got {split_gap_s!r}")
    sources = {"tool": tool, **{f"frames[{k!r}]": v for k, v in frames.items()}}
    topics, messages = _read(path, [s for s in sources.values() if s.startswith("/")])
    tf = _tf_links(topics, messages)
    series = {what: _series(what, source, topics, messages, tf) for what, source in sources.items()}
    chains = {what: _chain(s, parent, tf) for what, s in series.items()}
    moving = [s for chain in chains.values() for s in chain if not s.static]
    if not moving:
        raise RecordingError("nothing moves: the tool and every frame come from /tf_static; a demonstration needs "
                             "the tool's poses over time")
    origin_ns = int(series["tool"].t_ns[0])
    segments = _segments(moving, origin_ns, start, end, intervals, split_gap_s)
    st = space_from_name(space)
    prefix = name or path.name
    demos = []
    for lo_ns, hi_ns in segments:
        if rate_hz is None:
            t_tool = series["tool"].t_ns
            clock = t_tool[(t_tool >= lo_ns) & (t_tool <= hi_ns)]
        else:
            step_ns = 1e9 / rate_hz
            clock = lo_ns + np.round(np.arange(0.0, hi_ns - lo_ns + 0.5, step_ns)).astype(np.int64)
        if clock.shape[0] < 2:
            continue
        states = {what: _states(space, _evaluate(chain, clock)) for what, chain in chains.items()}
        t = (clock - origin_ns) / 1e9
        metadata = {"recording": path.name, "tool": tool, "frame_sources": dict(frames), "parent": parent,
                    "stamp_origin_ns": origin_ns}
        demos.append(make_demonstration(
            st, t, states.pop("tool"), {k: states[f"frames[{k!r}]"] for k in frames},
            f"{prefix}-{len(demos)}", metadata, canonical_signs=False))
    if not demos:
        raise RecordingError(
            f"{path}: no demonstration of 2 samples or more in the chosen time range; check start/end/intervals "
            f"(s from the tool's first stamp) and split_gap_s ({split_gap_s} s)")
    return demos


# ---- reading ------------------------------------------------------------------------------------------------------
def _read(path: Path, wanted: list[str]) -> tuple[dict[str, str], dict[str, list[Any]]]:
    """The recording's topics (name -> message type) and the decoded messages of ``wanted`` and of the tf topics."""
    if not path.exists():
        raise RecordingError(f"{path}: no such file or folder")
    try:
        if path.is_dir() or path.suffix in (".bag", ".db3", ".mcap"):
            return _read_rosbags(path, wanted)
    except RecordingError:
        raise
    except (OSError, EOFError, IndexError, ValueError, struct.error, SerdeError) as exc:  # a corrupt payload, say
        raise RecordingError(f"{path}: cannot be read ({type(exc).__name__}: {exc}); is it complete?") from None
    raise RecordingError(f"{path}: expected a ROS 1 .bag, a rosbag2 folder or a .mcap file (or a rosbag2 .db3 file)")


def _read_rosbags(path: Path, wanted: list[str]) -> tuple[dict[str, str], dict[str, list[Any]]]:
    from rosbags.highlevel import AnyReader, AnyReaderError

    try:
        with AnyReader([path], default_typestore=typestore()) as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            keep = _keep(topics, wanted)
            messages: dict[str, list[Any]] = {t: [] for t in keep}
            connections = [c for c in reader.connections if c.topic in keep]
            for connection, _, raw in reader.messages(connections=connections):
                messages[connection.topic].append(reader.deserialize(raw, connection.msgtype))
    except AnyReaderError as exc:
        raise RecordingError(f"{path}: cannot be read ({exc}); is it a complete ROS 1 bag, rosbag2 folder or "
                             "storage file?") from None
    return topics, messages


def _keep(topics: dict[str, str], wanted: list[str]) -> set[str]:
    """The topics to decode: the wanted ones the recording has, and tf's when it is there."""
    return {t for t in [*wanted, *TF_TOPICS] if t in topics}


# ---- sources ------------------------------------------------------------------------------------------------------
def _tf_links(topics: dict[str, str], messages: dict[str, list[Any]]) -> dict[str, _Series]:
    """Every tf child frame -> its link (poses in its parent frame); /tf_static links keep their last pose."""
    stamps: dict[str, list[int]] = {}
    poses: dict[str, list[Array]] = {}
    parents: dict[str, str] = {}
    static: dict[str, bool] = {}
    for topic in TF_TOPICS:
        if topic not in messages:
            continue
        if topics[topic] != _TF_TYPE:
            raise RecordingError(f"topic {topic!r}: type {topics[topic]} is not supported; expected {_TF_TYPE}")
        for i, msg in enumerate(messages[topic]):
            for transform in msg.transforms:
                child, frame = transform.child_frame_id.lstrip("/"), transform.header.frame_id.lstrip("/")
                if parents.setdefault(child, frame) != frame or static.setdefault(child, topic == "/tf_static") != (
                        topic == "/tf_static"):
                    raise RecordingError(
                        f"tf frame {child!r}: published with parent {parents[child]!r} and with {frame!r} (message "
                        f"{i} of {topic!r}), or on both /tf and /tf_static; one parent and one topic per frame")
                stamps.setdefault(child, []).append(ns_from_ros_time(transform.header.stamp))
                poses.setdefault(child, []).append(pose_from_ros_transform(transform.transform))
    links = {}
    for child in stamps:
        if static[child]:
            link = _make_series(f"tf frame {child!r}", parents[child], stamps[child][-1:], poses[child][-1:])
            links[child] = _Series(link.what, link.frame, link.t_ns, link.poses, static=True)
        else:
            links[child] = _make_series(f"tf frame {child!r}", parents[child], stamps[child], poses[child])
    return links


def _series(what: str, source: str, topics: dict[str, str], messages: dict[str, list[Any]],
            tf: dict[str, _Series]) -> _Series:
    """The poses of one source: a pose topic of the recording, or a tf child frame."""
    if source in topics and source not in TF_TOPICS:
        msgtype = topics[source]
        if msgtype not in POSE_TYPES:
            raise RecordingError(f"{what}: topic {source!r} has type {msgtype}; expected one of {list(POSE_TYPES)}")
        msgs = messages[source]
        if not msgs:
            raise RecordingError(f"{what}: topic {source!r} has no messages")
        frame_ids = {m.header.frame_id.lstrip("/") for m in msgs}
        if len(frame_ids) != 1 or "" in frame_ids:
            raise RecordingError(f"{what}: topic {source!r}: header.frame_id is {sorted(frame_ids)}; expected one "
                                 "non-empty frame for all messages")
        get = pose_from_ros_pose if msgtype == POSE_TYPES[0] else pose_from_ros_transform
        poses = [get(m.pose if msgtype == POSE_TYPES[0] else m.transform) for m in msgs]
        return _make_series(f"topic {source!r}", frame_ids.pop(),
                            [ns_from_ros_time(m.header.stamp) for m in msgs], poses)
    frame = source.lstrip("/")
    if frame in tf:
        return tf[frame]
    pose_topics = sorted(t for t, m in topics.items() if m in POSE_TYPES)
    raise RecordingError(
        f"{what}: {source!r} is neither a pose topic of the recording ({pose_topics}) nor a tf child frame "
        f"({sorted(tf) if tf else 'the recording has no /tf or /tf_static'})")


def _make_series(what: str, frame: str, stamps: list[int], poses: list[Array]) -> _Series:
    t_ns = np.asarray(stamps, dtype=np.int64)
    P = np.asarray(poses, dtype=float).reshape(-1, 7)
    bad = ~np.all(np.isfinite(P), axis=1)
    if np.any(bad):
        raise RecordingError(f"{what}: message {int(np.argmax(bad))} has a NaN or infinite position or orientation")
    norms = np.linalg.norm(P[:, 3:], axis=1)
    off = np.abs(norms - 1.0) > 1e-3
    if np.any(off):
        i = int(np.argmax(off))
        raise RecordingError(f"{what}: message {i} has an orientation of norm {norms[i]:.6g}; expected a unit "
                             "quaternion")
    P[:, 3:] /= norms[:, None]
    steps = np.diff(t_ns)
    if np.any(steps <= 0):
        i = int(np.argmax(steps <= 0)) + 1
        raise RecordingError(
            f"{what}: header stamps must be strictly increasing; message {i} is stamped {t_ns[i] / 1e9:.9f} s, "
            f"message {i - 1} {t_ns[i - 1] / 1e9:.9f} s (re-stamp or sort the recording)")
    return _Series(what, frame, t_ns, P)


def _chain(series: _Series, parent: str, tf: dict[str, _Series]) -> list[_Series]:
    """The links from ``parent`` down to ``series`` (outermost first): the pose in ``parent`` is their product."""
    chain = [series]
    while chain[0].frame != parent:
        link = tf.get(chain[0].frame)
        if link is None or len(chain) > _MAX_CHAIN:
            path = " -> ".join([*(s.what for s in reversed(chain)), repr(chain[0].frame)])
            raise RecordingError(f"{series.what}: no tf path to the parent frame {parent!r} ({path}, which has no "
                                 f"tf parent); tf child frames: {sorted(tf)}")
        chain.insert(0, link)
    return chain


# ---- clock, interpolation, states ---------------------------------------------------------------------------------
def _segments(moving: list[_Series], origin_ns: int, start: float | None, end: float | None,
              intervals: Sequence[tuple[float, float]] | None, split_gap_s: float) -> list[tuple[int, int]]:
    """Time ranges (ns) where every moving source has samples around, cut at every gap longer than split_gap_s."""
    lo = max(int(s.t_ns[0]) for s in moving)
    hi = min(int(s.t_ns[-1]) for s in moving)
    if lo > hi:
        spans = ", ".join(f"{s.what}: {(s.t_ns[0] - origin_ns) / 1e9:.3f} to {(s.t_ns[-1] - origin_ns) / 1e9:.3f} s"
                          for s in moving)
        raise RecordingError(f"the sources do not overlap in time ({spans})")
    lo = lo if start is None else max(lo, origin_ns + _ns(start, "start"))
    hi = hi if end is None else min(hi, origin_ns + _ns(end, "end"))
    windows = [(lo, hi)] if intervals is None else [
        (max(lo, origin_ns + _ns(a, "intervals")), min(hi, origin_ns + _ns(b, "intervals"))) for a, b in intervals]
    gap_ns = split_gap_s * 1e9
    gaps = sorted((int(s.t_ns[i]), int(s.t_ns[i + 1])) for s in moving
                  for i in np.flatnonzero(np.diff(s.t_ns) > gap_ns))
    segments = []
    for w0, w1 in windows:
        cursor = w0
        for g0, g1 in gaps:
            if g1 <= cursor or g0 >= w1:
                continue
            if g0 > cursor:
                segments.append((cursor, g0))
            cursor = max(cursor, g1)
        if cursor < w1:
            segments.append((cursor, w1))
    return segments


def _ns(value: float, what: str) -> int:
    if not (isinstance(value, int | float) and math.isfinite(value)):
        raise RecordingError(f"{what}: expected a finite time in s, got {value!r}")
    return round(value * 1e9)


def _evaluate(chain: list[_Series], clock: NDArray[np.int64]) -> Array:
    """The product of the chain's links, each interpolated at ``clock`` (ns): poses of shape (n, 7)."""
    out = None
    for link in chain:
        P = np.broadcast_to(link.poses[0], (clock.shape[0], 7)) if link.static else _interpolate(link, clock)
        out = P if out is None else _compose(out, P)
    return out


def _interpolate(series: _Series, clock: NDArray[np.int64]) -> Array:
    """Positions linearly, orientations by slerp (shortest arc), between the stamps around each clock time."""
    t = series.t_ns
    if t.shape[0] == 1:
        return np.broadcast_to(series.poses[0], (clock.shape[0], 7)).copy()
    i = np.clip(np.searchsorted(t, clock, side="right") - 1, 0, t.shape[0] - 2)
    u = ((clock - t[i]) / (t[i + 1] - t[i]))[:, None]
    P0, P1 = series.poses[i], series.poses[i + 1]
    q0 = P0[:, 3:]
    delta = quat.to_rotvec(quat.multiply(quat.conjugate(q0), P1[:, 3:]))  # sign-aware: the shortest arc
    q = quat.multiply(q0, quat.from_rotvec(u * delta))
    return np.concatenate(((1.0 - u) * P0[:, :3] + u * P1[:, :3], q), axis=1)


def _compose(A: Array, B: Array) -> Array:
    """Poses ``A * B`` (B expressed in A's frame), row by row."""
    p = A[:, :3] + np.einsum("nij,nj->ni", quat.matrix_from_quaternion(A[:, 3:]), B[:, :3])
    return np.concatenate((p, quat.multiply(A[:, 3:], B[:, 3:])), axis=1)


def _states(space: str, poses: Array) -> Array:
    if space == "pose":
        return poses
    w, x, y, z = poses[:, 3:].T
    yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))  # rad, about z
    return np.column_stack((poses[:, 0], poses[:, 1], yaw))

