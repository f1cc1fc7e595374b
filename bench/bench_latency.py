"""Cross-process latency of the control path against raw Zenoh, on loopback through a Python Zenoh router.

Run: python bench/bench_latency.py          (two 60 s runs at 1 kHz, about 4 minutes; ``--help`` for the knobs)
     python bench/bench_latency.py --duration-s 10 --no-planar        (the pose run alone, shorter)

Goals (PASS/FAIL printed per run): command -> reference p50 at most the raw round trip over the same two hops
+ 100 us, p99 at most 1 ms, 0 overruns (fusion and arm); state -> torque applied p50 at most one arm tick + 100 us
and p99 at most one arm tick + 1 ms. Every command sent counts: one answered only by the reference of a later
command (the fusion coalesced it) counts until that reference, one never answered as infinitely late.

Every process is ``python -m ...`` with ``OPENBLAS_NUM_THREADS=1`` (``teleassist_services.launcher.ProcessGroup``; each
one
stopped in ``finally``), and every session, this one included, is configured like the local stack
(``teleassist_services.stack``): peer mode, multicast scouting off, connected to a Python Zenoh router
(``python -m teleassist_services.zenoh_router``) on a loopback port (``--router-port``, ``--api-port``: free ones by
default). Peers learn about each other from the router and then link directly, as in the local stack (the table
says how many links this process had); ``--mode client`` sends everything through the router instead.

Measured, in one run:

1. raw Zenoh, with only the router and an echo process (this file, ``--child echo``) running: payloads the size of a
   pose-space ``OperatorCommand`` and of a pose-space ``Reference``, published at 1 kHz on the command key and
   echoed by the echo process's subscriber callback on the reference key, with the same QoS as the services
   (``publisher_latest``) and the same kind of subscriber (a plain callback, which zenoh-python runs on a Python
   thread of its own). One-way latency two ways: half the round trip (``perf_counter`` of this process), and
   ``time.time_ns()`` stamps written by the sender and read by the receiver (one clock, one machine). The
   round trip "command-sized out, reference-sized back" crosses the same two hops as command -> reference. This
   process stamps every arrival on Zenoh's network thread (:class:`Recorder`), for the raw rows as for the others;
2. the services (assistance-fusion at 1 kHz, woken by each command, and arm-simulation) with a TP-GMM (K = 2)
   trained here from ``teleassist.synthetic``: the planar model on ``--robot planar`` (``--no-planar`` skips
   it), the pose model on ``--robot baxter`` (or, if Baxter cannot keep 1 kHz here, still arm states from a
   feeder process, this file with ``--child feeder``), with the task frame moving every millisecond (published
   by the feeder: a 2 mm circle and a 0.05 rad turn at 0.5 Hz).
   Commands at 1 kHz: command -> the first ``Reference`` naming it or a later command (``command_seq``), split
   with the time stamps into command -> fusion publish and fusion publish -> here; reference -> the first
   ``ArmState`` naming it (``reference_seq``), as seen here and by the stamps (fusion publish -> arm state built),
   which includes the wait for the arm's next 1 ms tick (the arm's own counters give its mean, and the mean
   without it); state -> torque applied: an ``ArmState``'s stamp -> the stamp of the first ``ArmState`` whose
   tick applied a reference computed from it or a later state (``state_seq``), both on the arm's clock;
3. commands fused (distinct ``command_seq`` among the references) against commands sent and accepted, references
   received against those the fusion numbered, and the fusion's health counters over the run: ticks per second
   (input-driven and at the deadline), overruns, wakes delayed by the rate bound, time in ticks; the arm's ticks
   per second and overruns; the CPU time of every process (and of its busiest threads) while the commands were
   sent;
4. optionally (``--fixed-tick``) the planar run again with the fusion on its fixed tick (``--no-wake-on-input``);
5. the raw round trip again once the services are stopped, to see how far the machine drifted meanwhile;
6. the headline: command -> reference minus the raw round trip over the same two hops (before and after), at p50
   (target: at most 100 us added), and the floor: the raw round trip with the fusion's work for one pose command
   (decode, tick, encode) done inline in the echo's callback (``--child echo-work``), what any Python fusion on
   this transport costs at least.

The machine is shared and noisy: compare the rows of one run, not runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import math
import os
import secrets
import signal
import socket
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import httpx
import numpy as np
import zenoh

from teleassist.assist import AssistConfig, AssistData, AssistModel, assist_tick
from teleassist.demonstrations import local_data
from teleassist.keys import Keys
from teleassist.messages import (
    ArmState,
    FusionStatus,
    Health,
    OperatorCommand,
    Reference,
    TaskFrames,
)
from teleassist.model_file import TaskModel, task_model_to_json
from teleassist.spaces import PLANAR, POSE, StateSpace
from teleassist.synthetic import planar_ndt_demonstrations, pose_ndt_demonstrations
from teleassist.timing import poll_until
from teleassist.tpgmm import TPGMM
from teleassist.transport import (
    ZenohOptions,
    publisher_latest,
    query_latest,
    zenoh_config,
)
from teleassist_services.launcher import ProcessGroup

logger = logging.getLogger("bench_latency")

REPO = Path(__file__).resolve().parents[1]  # on the children's PYTHONPATH: the echo runs as `-m bench.bench_latency`

RATE_HZ = 1000.0  # command rate, and the services' rate
START_TIMEOUT_S = 120.0  # services load numba's compiled kernels at start-up: slow on a busy machine
WAIT_S = 60.0  # bound of the other waits (the machine may be busy)
DRAIN_S = 0.2  # after the last message, time for the replies still in flight
PING = struct.Struct("<qqI")  # seq, sender's time.time_ns(), size of the echo's reply
PONG = struct.Struct("<qqqq")  # seq, sender's time.time_ns(), echo's time.time_ns() at arrival, and before put
MIN_ARM_RATE = 0.95  # Baxter keeps up if it steps at least this share of 1 kHz, without an overrun
ADDED_P50_US = 100.0  # goal: the services add at most this to the raw round trip at p50 ...
P99_US = 1000.0  # ... and command -> reference stays under this at p99 (over the arm's tick for state -> torque)


# ---------------------------------------------------------------------------------------------------------------
# Plumbing
# ---------------------------------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return int(sock.getsockname()[1])


def zenoh_options(endpoint: str, mode: str) -> ZenohOptions:
    """The options of every session here: those of the local stack's services (``mode`` "peer")."""
    return ZenohOptions(mode=mode, connect=(endpoint,), multicast_scouting=False)


def child_flags(namespace: str, endpoint: str, mode: str) -> list[str]:
    """The flags of a service (or of this file as a child) joining the router at ``endpoint``."""
    return ["--namespace", namespace, "--connect", endpoint, "--mode", mode, "--no-multicast-scouting",
            "--log-level", "WARNING"]


class Recorder:
    """Subscriber callback: the arrival (perf_counter_ns, time_ns) and payload of every sample, nothing else.

    :meth:`subscribe` runs it on Zenoh's network thread (``indirect=False``), so that the arrival is stamped when the
    sample reaches this process, not when a Python callback thread gets to it: the measuring end is the same for
    the raw rows and the services rows, and adds no thread hand-over of its own to either.
    """

    def __init__(self) -> None:
        self.items: list[tuple[int, int, bytes]] = []

    def on_sample(self, sample: zenoh.Sample) -> None:
        self.items.append((time.perf_counter_ns(), time.time_ns(), sample.payload.to_bytes()))

    def subscribe(self, session: zenoh.Session, key: str) -> zenoh.Subscriber:
        return session.declare_subscriber(key, zenoh.handlers.Callback(self.on_sample, indirect=False))

    def take(self) -> list[tuple[int, int, bytes]]:
        items, self.items = self.items, []
        return items


def stop_child(group: ProcessGroup, name: str) -> None:
    """Stop the child ``name`` (SIGTERM, then SIGKILL after 20 s: exiting is slow on a busy machine), forget it."""
    for process in list(group.processes):
        if process.name == name:
            group.stop_one(process, timeout_s=20.0)
            group.processes.remove(process)


def health(session: zenoh.Session, keys: Keys, service: str) -> Health | None:
    return query_latest(session, keys.health(service), Health, timeout_s=1.0)


def wait_healthy(session: zenoh.Session, keys: Keys, service: str, group: ProcessGroup) -> Health:
    def answer() -> Health | None:
        dead = group.dead()
        if dead:
            raise RuntimeError(f"{dead[0].name} exited with {dead[0].popen.returncode}:\n{group.tail(dead[0])}")
        return health(session, keys, service)

    return poll_until(answer, START_TIMEOUT_S, f"{service}'s health reply")  # type: ignore[return-value]


def paced_put(publisher: zenoh.Publisher, payloads: Callable[[int], bytes], n: int,
              rate_hz: float = RATE_HZ) -> tuple[np.ndarray, np.ndarray, int]:
    """Put ``payloads(i)`` for i < n at ``rate_hz``, paced by deadlines.

    Returns
    -------
    sent_perf_ns, sent_wall_ns : ndarray of shape (n,)
        perf_counter_ns and time_ns just before each put.
    n_late : int
        Times the sender fell more than five periods behind and skipped ahead.
    """
    period_ns = round(1e9 / rate_hz)
    sent_perf, sent_wall = np.zeros(n, dtype=np.int64), np.zeros(n, dtype=np.int64)
    n_late = 0
    next_t = time.perf_counter_ns()
    for i in range(n):
        now = time.perf_counter_ns()
        if now < next_t:
            time.sleep((next_t - now) * 1e-9)
        payload = payloads(i)
        sent_wall[i] = time.time_ns()
        sent_perf[i] = time.perf_counter_ns()
        publisher.put(payload)
        next_t += period_ns
        if time.perf_counter_ns() - next_t > 5 * period_ns:
            n_late += 1
            next_t = time.perf_counter_ns()
    return sent_perf, sent_wall, n_late


CLOCK_TICKS_PER_S = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> dict[str, float]:
    """CPU time (user + system) of process ``pid`` so far, in s, per kind of thread; empty if it is gone.

    The kinds: ``"main"`` (the main thread: a service's loop), ``"python"`` (other threads Python or a library
    started) and Zenoh's runtime threads by name without their number (``"rx"``: receive and subscriber callbacks,
    ``"tx"``, ``"net"``, ``"acc"``, ...).
    """
    seconds: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return seconds
    for tid in tids:
        try:
            stat = Path(f"/proc/{pid}/task/{tid}/stat").read_text()
        except OSError:
            continue  # the thread ended
        name, rest = stat[stat.index("(") + 1:stat.rindex(")")], stat[stat.rindex(")") + 1:].split()
        kind = "main" if tid == str(pid) else name.rstrip("0123456789").rstrip("-_") or name
        seconds[kind] = seconds.get(kind, 0.0) + (int(rest[11]) + int(rest[12])) / CLOCK_TICKS_PER_S  # utime, stime
    return seconds


def cpu_snapshot(group: ProcessGroup) -> dict[str, dict[str, float]]:
    """:func:`cpu_seconds` of every child of ``group`` and of this process (``"bench"``)."""
    snapshot = {process.name: cpu_seconds(process.popen.pid) for process in group.processes}
    snapshot["bench"] = cpu_seconds(os.getpid())
    return snapshot


def cpu_text(before: dict[str, dict[str, float]], after: dict[str, dict[str, float]], window_s: float) -> str:
    """Each process's share of one core between two snapshots, with its three busiest kinds of thread."""
    parts = []
    for name, threads in after.items():
        used = {kind: seconds - before.get(name, {}).get(kind, 0.0) for kind, seconds in threads.items()}
        busiest = sorted(used.items(), key=lambda item: -item[1])[:3]
        detail = ", ".join(f"{kind} {100.0 * seconds / window_s:.0f}" for kind, seconds in busiest if seconds > 0)
        parts.append(f"{name} {100.0 * sum(used.values()) / window_s:.0f} ({detail})")
    return "; ".join(parts)


def percentiles_us(values_ns: Sequence[float] | np.ndarray) -> tuple[float, float, int]:
    """p50 and p99 in us (a value at or above it: ``inf`` counts as the latest), and the number of values."""
    values = np.asarray(values_ns, dtype=float)
    if values.size == 0:
        return math.nan, math.nan, 0
    p50, p99 = np.percentile(values, [50, 99], method="higher")
    return float(p50) * 1e-3, float(p99) * 1e-3, int(values.size)


class Table:
    """Rows of (what, p50 us, p99 us, n) and free-text lines, printed at the end."""

    def __init__(self) -> None:
        self.lines: list[str] = []
        self.headlines: list[str] = []

    def section(self, title: str) -> None:
        self.lines.append("")
        self.lines.append(title)

    def row(self, what: str, values_ns: Sequence[float] | np.ndarray) -> tuple[float, float, int]:
        p50, p99, n = percentiles_us(values_ns)
        top = float(np.max(values_ns)) * 1e-3 if n else math.nan
        self.lines.append(f"  {what:80s} {p50:9.1f} {p99:9.1f} {top:9.1f} {n:7d}")
        return p50, p99, n

    def text(self, line: str) -> None:
        self.lines.append(f"  {line}")

    def print(self) -> None:
        print(f"{'':82s} {'p50 us':>9s} {'p99 us':>9s} {'max us':>9s} {'n':>7s}")
        for line in self.lines:
            print(line)
        print()
        print("HEADLINE: services minus raw Zenoh over the same two hops, at p50; p99 (goal: +100 us, 1 ms)")
        for line in self.headlines:
            print(f"  {line}")


# ---------------------------------------------------------------------------------------------------------------
# The echo process (raw Zenoh)
# ---------------------------------------------------------------------------------------------------------------


def echo_main(endpoint: str, namespace: str, mode: str, work: bool = False) -> int:
    """Echo every ping on ``keys.operator_command`` as a pong of the size the ping asks for on ``keys.reference``.

    With ``work`` (``--child echo-work``), the callback first does what the fusion does for a command, inline: it
    decodes a pose ``OperatorCommand`` (a stored one of the ping's size), runs the assistance tick of the pose
    model (K = 2) and encodes the ``Reference``; the pong is sent after that. This is the floor of any fusion
    written in Python on this transport: no thread hand-over, no other input, no loop.
    """
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    keys = Keys(namespace)
    fuse = fusion_work() if work else None
    with zenoh.open(zenoh_config(zenoh_options(endpoint, mode))) as session:
        publisher = publisher_latest(session, keys.reference)
        reply = bytearray(1 << 16)

        def on_ping(sample: zenoh.Sample) -> None:
            received_ns = time.time_ns()
            seq, sent_ns, size = PING.unpack_from(sample.payload.to_bytes())
            if fuse is not None:
                fuse(seq)
            PONG.pack_into(reply, 0, seq, sent_ns, received_ns, time.time_ns())
            publisher.put(bytes(reply[:size]))

        subscriber = session.declare_subscriber(keys.operator_command, on_ping)
        stop.wait()
        subscriber.undeclare()
        publisher.undeclare()
    return 0


def fusion_work() -> Callable[[int], bytes]:
    """``fuse(seq)``: decode a pose command, one assistance tick of the pose model, encode the reference."""
    task = train_model(POSE)
    model = AssistModel.build(task, AssistConfig())
    data = AssistData.for_model(model)
    frames = np.array([[0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]])
    payload = command_payloads("pose", np.array([0.0, 0.0, 0.05, 1.0, 0.0, 0.0, 0.0]), 1, 0)[0]

    def fuse(seq: int) -> bytes:
        command = OperatorCommand.decode(payload)
        assist_tick(model, data, frames, command.pose, command.pose, command.covariance)
        return Reference("pose", data.reference, data.stiffness, data.damping, data.authority,
                         model_id=task.model_id, model_version=task.version, command_seq=seq, state_seq=seq,
                         seq=seq).encode()

    fuse(0)  # the compiled kernels' first call
    return fuse


def raw_round_trips(
    session: zenoh.Session, keys: Keys, ping_size: int, pong_size: int, n: int
) -> dict[str, np.ndarray]:
    """``n`` pings of ``ping_size`` bytes at 1 kHz, echoed as ``pong_size`` bytes; latencies in ns."""
    publisher = publisher_latest(session, keys.operator_command)
    recorder = Recorder()
    subscriber = recorder.subscribe(session, keys.reference)
    try:
        buffer = bytearray(max(ping_size, PING.size))

        def ping(i: int) -> bytes:
            PING.pack_into(buffer, 0, i, time.time_ns(), pong_size)
            return bytes(buffer)

        poll_until(lambda: publisher.matching_status.matching, START_TIMEOUT_S, "the echo's subscriber")
        n_warm = 300
        for _ in range(50):  # until the echo's replies come through
            paced_put(publisher, ping, n_warm)
            time.sleep(DRAIN_S)
            if recorder.take():
                break
        else:
            raise RuntimeError("the echo process never replied")
        sent_perf, _, _ = paced_put(publisher, ping, n)
        time.sleep(DRAIN_S)
        pongs = recorder.take()
    finally:
        subscriber.undeclare()
        publisher.undeclare()
    round_trip, forward, back = np.full(n, np.inf), np.full(n, np.inf), np.full(n, np.inf)  # inf: lost
    for arrived_perf, arrived_ns, payload in pongs:
        seq, sent_ns, echo_received_ns, echo_sent_ns = PONG.unpack_from(payload)
        if len(payload) != pong_size or not 0 <= seq < n or math.isfinite(round_trip[seq]):
            continue  # a warm-up ping's late reply
        round_trip[seq] = arrived_perf - sent_perf[seq]
        forward[seq] = echo_received_ns - sent_ns
        back[seq] = arrived_ns - echo_sent_ns
    return {"round_trip": round_trip, "forward": forward, "back": back}


FEED_TOOL = np.array([0.75, 0.0, 0.15, 1.0, 0.0, 0.0, 0.0])  # pose of the fed arm state: x y z (m), w x y z
FEED_SURFACE = np.array([0.75, 0.0, 0.1, 1.0, 0.0, 0.0, 0.0])  # pose of the fed "surface" task frame
FRAME_RADIUS_M = 0.002  # the fed surface frame runs a circle of this radius (m) ...
FRAME_ANGLE_RAD = 0.05  # ... and turns about its z axis by up to this angle (rad), at FRAME_HZ
FRAME_HZ = 0.5


def moving_frame(surface: np.ndarray, t_s: float) -> np.ndarray:
    """The pose of ``surface`` (x y z, w x y z) moved at time ``t_s``: a new pose every millisecond."""
    phase = 2 * math.pi * FRAME_HZ * t_s
    pose = np.array(surface, dtype=float)
    pose[0] += FRAME_RADIUS_M * math.sin(phase)
    pose[1] += FRAME_RADIUS_M * (1 - math.cos(phase))
    half = 0.5 * FRAME_ANGLE_RAD * math.sin(phase)
    turn = np.array([math.cos(half), 0.0, 0.0, math.sin(half)])
    w, x, y, z = pose[3:]
    tw, _, _, tz = turn
    pose[3:] = [w * tw - z * tz, x * tw + y * tz, y * tw - x * tz, w * tz + z * tw]  # q (x) turn (Hamilton)
    return pose


def feeder_main(endpoint: str, namespace: str, mode: str, surface: np.ndarray | None, states: bool) -> int:
    """Publish the ``surface`` frame moving (:func:`moving_frame`) and, with ``states``, a still pose-space
    ``ArmState``, both at 1 kHz, paced by deadlines."""
    stop = threading.Event()
    for s in (signal.SIGINT, signal.SIGTERM):
        signal.signal(s, lambda *_: stop.set())
    keys = Keys(namespace)
    surface = FEED_SURFACE if surface is None else surface
    state = ArmState("pose", FEED_TOOL, np.zeros(6))
    with zenoh.open(zenoh_config(zenoh_options(endpoint, mode))) as session:
        states_pub = publisher_latest(session, keys.arm_state) if states else None
        frame_publisher = publisher_latest(session, keys.task_frames)
        period, t0, i = 1.0 / RATE_HZ, time.monotonic(), 0
        next_t = t0
        while not stop.is_set():
            if states_pub is not None:
                states_pub.put(dataclasses.replace(state, seq=i, stamp_ns=time.time_ns()).encode())
            frames = TaskFrames("pose", ["surface"], moving_frame(surface, i * period)[None, :], seq=i,
                                stamp_ns=time.time_ns())
            frame_publisher.put(frames.encode())
            i += 1
            next_t += period
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -5 * period:
                next_t = time.monotonic()
        if states_pub is not None:
            states_pub.undeclare()
        frame_publisher.undeclare()
    return 0


# ---------------------------------------------------------------------------------------------------------------
# Task models
# ---------------------------------------------------------------------------------------------------------------


def train_model(space: StateSpace) -> TaskModel:
    """K = 2 TP-GMM on eight seeded synthetic NDT demonstrations, frame ``surface`` (eq. 1 local data)."""
    if space is PLANAR:
        demos, output, model_id = planar_ndt_demonstrations(np.random.default_rng(0), 8), "angle", "bench-planar"
    else:
        demos, output, model_id = pose_ndt_demonstrations(np.random.default_rng(0), 8), "orientation", "bench-pose"
    X_local, phase, _ = local_data(demos, ["surface"])
    gmm = TPGMM(space, n_components=2, random_state=0).fit(X_local, phase)
    return TaskModel(
        model_id=model_id, version=1, space=space, frame_names=("surface",), input_parts=("position",),
        output_parts=(output,), weights=gmm.weights_, means=gmm.means_, covariances=gmm.covariances_,
        training={"source": "bench/bench_latency.py", "n_samples": int(X_local.shape[1])},
    )


def activate(api_url: str, token: str, keys: Keys, task: TaskModel, statuses: list[FusionStatus]) -> None:
    """Make ``task`` the active model in model-training (REST) and wait until the fusion says it is active."""

    def up() -> bool:
        try:
            return httpx.get(f"{api_url}/healthz", timeout=2.0).status_code == 200
        except httpx.HTTPError:
            return False

    poll_until(up, WAIT_S, "model-training's REST API")
    response = httpx.put(f"{api_url}/api/v1/robots/{keys.namespace}/active-model", timeout=10.0,
                         headers={"Authorization": f"Bearer {token}"}, json={"model_id": task.model_id})
    response.raise_for_status()
    poll_until(lambda: any(s.model_id == task.model_id for s in statuses[-3:]), WAIT_S, f"{task.model_id} to be active")


# ---------------------------------------------------------------------------------------------------------------
# Services runs
# ---------------------------------------------------------------------------------------------------------------


@dataclasses.dataclass
class ServicesRun:
    """What one services run measured (latencies in ns; ``inf`` for what was never answered)."""

    label: str
    n_sent: int
    command_to_reference: np.ndarray  # every command sent: -> the first reference naming it or a later command
    command_to_publish: np.ndarray  # the same, to the fusion's Reference stamp (time_ns)
    publish_to_here: np.ndarray
    n_named: int  # commands named by a reference (the others were answered by a later command's, or not at all)
    n_unanswered: int  # commands no reference answered
    reference_to_state: np.ndarray
    reference_to_state_stamps: np.ndarray
    state_to_torque: np.ndarray  # every arm state: its stamp -> the stamp of the state built by the tick that
    # applied a reference computed from it or a later state (ArmState stamps: the arm's clock)
    state_to_reference: np.ndarray  # arm state stamp -> the fusion's stamp of the first Reference computed from it
    n_states_unanswered: int
    fusion_counts: dict[str, int]
    arm_counts: dict[str, int] | None
    duration_s: float
    n_late: int
    cpu: str  # each process's share of a core while the commands were sent (cpu_text)
    n_references: int  # distinct references received here
    n_references_numbered: int  # references the fusion numbered from the first to the last of those


@dataclasses.dataclass
class RunResult:
    """A services run's headline figures, in us, and whether the fusion kept 1 kHz."""

    label: str
    p50_us: float
    p99_us: float
    n_unanswered: int
    overruns: int
    state_p50_us: float
    state_p99_us: float


def first_answers(asked: np.ndarray, answers: list[tuple[int, int, int]]) -> tuple[np.ndarray, np.ndarray]:
    """For every question ``asked[i]`` (increasing numbers), the first answer naming it or a later one.

    ``answers`` are ``(number named, arrival, stamp)`` in arrival order. Returns the arrival and the stamp of each
    question's answer, ``inf`` where none came.
    """
    arrival = np.full(asked.size, np.inf)
    stamp = np.full(asked.size, np.inf)
    done = 0  # questions before this index are answered
    for named, arrived, stamped in answers:
        end = int(np.searchsorted(asked, named, side="right"))
        if end > done:
            arrival[done:end], stamp[done:end] = arrived, stamped
            done = end
    return arrival, stamp


def command_payloads(space: str, start_pose: np.ndarray, n: int, first_seq: int) -> list[bytes]:
    """``n`` encoded commands with seq ``first_seq, ...``: a slow 1 cm circle around ``start_pose``."""
    if space == "planar":
        covariance = np.diag([1e-3, 1e-3, 1e-2])
    else:
        covariance = np.diag([1e-4, 1e-4, 1e-4, 1e-2, 1e-2, 1e-2])
    payloads = []
    for i in range(n):
        phase = 2 * math.pi * 0.5 * i / RATE_HZ
        pose = np.array(start_pose, dtype=float)
        pose[0] += 0.01 * math.sin(phase)
        pose[1] += 0.01 * (1 - math.cos(phase))
        message = OperatorCommand(space, pose, covariance, source="bench", seq=first_seq + i)
        payloads.append(message.encode())
    return payloads


def counter_deltas(before: Health | None, after: Health | None) -> dict[str, int]:
    if before is None or after is None:
        return {}
    return {k: after.counters[k] - before.counters.get(k, 0) for k in after.counters if k != "tick_us_max"}


def services_run(
    label: str, session: zenoh.Session, keys: Keys, space: str, n: int, first_seq: int, arm: bool,
    group: ProcessGroup,
) -> ServicesRun:
    """Commands at 1 kHz around the arm's current pose; what came back, and the services' counters."""
    references, states = Recorder(), Recorder()
    subscribers = [references.subscribe(session, keys.reference), states.subscribe(session, keys.arm_state)]
    publisher = publisher_latest(session, keys.operator_command)
    try:
        poll_until(lambda: publisher.matching_status.matching, WAIT_S, "the fusion's command subscriber")
        first = poll_until(lambda: states.items, START_TIMEOUT_S, "an arm state")[-1]  # type: ignore[index]
        start_pose = ArmState.decode(first[2]).pose
        n_warm = 500
        warm = command_payloads(space, start_pose, n_warm, first_seq)
        paced_put(publisher, warm.__getitem__, n_warm)
        time.sleep(DRAIN_S)
        references.take()
        states.take()
        payloads = command_payloads(space, start_pose, n, first_seq + n_warm)
        arm_before = health(session, keys, "arm-simulation") if arm else None
        fusion_before = health(session, keys, "assistance-fusion")
        t0 = time.perf_counter()  # the counters' window: from this reply to the next one
        cpu_before, cpu_t0 = cpu_snapshot(group), time.perf_counter()
        sent_perf, sent_wall, n_late = paced_put(publisher, payloads.__getitem__, n)
        time.sleep(DRAIN_S)
        cpu_after, cpu_window_s = cpu_snapshot(group), time.perf_counter() - cpu_t0
        fusion_after = health(session, keys, "assistance-fusion")
        duration_s = time.perf_counter() - t0
        arm_after = health(session, keys, "arm-simulation") if arm else None
        got_references, got_states = references.take(), states.take()
    finally:
        publisher.undeclare()
        for subscriber in subscribers:
            subscriber.undeclare()

    first_seq_measured = first_seq + n_warm
    asked = np.arange(first_seq_measured, first_seq_measured + n)
    references: dict[int, Reference] = {}  # seq -> reference
    reference_arrival: dict[int, tuple[int, int]] = {}  # reference seq -> (arrival perf, stamp)
    by_command: list[tuple[int, int, int]] = []  # (command_seq, arrival perf, stamp), in arrival order
    named: set[int] = set()
    hop = []  # the fusion's Reference stamp -> arrival here, time_ns
    for arrived_perf, arrived_ns, payload in got_references:
        reference = Reference.decode(payload)
        if reference.seq in references:
            continue
        references[reference.seq] = reference
        reference_arrival[reference.seq] = (arrived_perf, reference.stamp_ns)
        hop.append(arrived_ns - reference.stamp_ns)
        if reference.command_seq >= 0:
            by_command.append((reference.command_seq, arrived_perf, reference.stamp_ns))
            named.add(reference.command_seq)
    answer_perf, answer_stamp = first_answers(asked, by_command)
    reference_seqs = sorted(reference_arrival)
    to_state, to_state_stamps, seen = [], [], set()
    decoded = [(arrived_perf, ArmState.decode(payload)) for arrived_perf, _, payload in got_states]
    state_stamps: dict[int, int] = {}
    applied: list[tuple[int, int, int]] = []  # (state seq the applied reference was computed from, -, stamp)
    to_reference: list[tuple[int, int, int]] = []  # (state_seq, -, the reference's stamp), in stamp order
    for reference in sorted(references.values(), key=lambda r: r.stamp_ns):
        to_reference.append((reference.state_seq, 0, reference.stamp_ns))
    for arrived_perf, state in decoded:
        state_stamps.setdefault(state.seq, state.stamp_ns)
        r = state.reference_seq
        if r in references:
            applied.append((references[r].state_seq, 0, state.stamp_ns))
        if r in seen or r not in reference_arrival:
            continue
        seen.add(r)
        reference_perf, reference_stamp = reference_arrival[r]
        to_state.append(arrived_perf - reference_perf)
        to_state_stamps.append(state.stamp_ns - reference_stamp)
    state_to_torque, state_to_reference, n_states_unanswered = np.array([]), np.array([]), 0
    if arm and state_stamps:
        state_seqs = np.array(sorted(state_stamps))
        last_asked = state_seqs[state_seqs < state_seqs[-1] - round(DRAIN_S * RATE_HZ)]  # not those sent at the end
        stamps = np.array([state_stamps[q] for q in last_asked], dtype=float)
        _, torque_stamp = first_answers(last_asked, applied)
        _, reference_stamp = first_answers(last_asked, to_reference)
        state_to_torque, state_to_reference = torque_stamp - stamps, reference_stamp - stamps
        n_states_unanswered = int(np.count_nonzero(np.isinf(torque_stamp)))
    return ServicesRun(
        label=label,
        n_sent=n,
        command_to_reference=answer_perf - sent_perf,
        command_to_publish=answer_stamp - sent_wall,
        publish_to_here=np.array(hop),
        n_named=len(named & set(asked.tolist())),
        n_unanswered=int(np.count_nonzero(np.isinf(answer_perf))),
        reference_to_state=np.array(to_state),
        reference_to_state_stamps=np.array(to_state_stamps),
        state_to_torque=state_to_torque,
        state_to_reference=state_to_reference,
        n_states_unanswered=n_states_unanswered,
        fusion_counts=counter_deltas(fusion_before, fusion_after),
        arm_counts=counter_deltas(arm_before, arm_after) if arm else None,
        duration_s=duration_s,
        n_late=n_late,
        cpu=cpu_text(cpu_before, cpu_after, cpu_window_s),
        n_references=len(reference_seqs),
        n_references_numbered=reference_seqs[-1] - reference_seqs[0] + 1 if reference_seqs else 0,
    )


def report_run(table: Table, run: ServicesRun, raw_p50_us: float) -> RunResult:
    """Add ``run``'s rows and its PASS/FAIL lines to ``table``; its headline figures."""
    table.section(f"{run.label}: {run.n_sent} commands at 1 kHz ({run.duration_s:.0f} s)")
    p50, p99, _ = table.row("command -> reference naming it or a later command, here -> here",
                            run.command_to_reference)
    table.row("  command put -> fusion's Reference stamp (time_ns)", run.command_to_publish)
    table.row("  fusion's Reference stamp -> arrival here (time_ns)", run.publish_to_here)
    if run.arm_counts is not None:
        table.row("reference -> arm state (reference_seq), arrivals here", run.reference_to_state)
        table.row("  fusion's Reference stamp -> arm's ArmState stamp (time_ns)", run.reference_to_state_stamps)
        state_p50, state_p99, _ = table.row(
            "arm state -> state of the arm tick that applied a reference from it (torque applied)",
            run.state_to_torque)
        table.row("  arm state stamp -> fusion's stamp of the first Reference from it (time_ns)",
                  run.state_to_reference)
        table.text(f"arm states: {run.state_to_torque.size} measured, {run.n_states_unanswered} never answered "
                   "(in the rows, as infinitely late)")
    else:
        state_p50 = state_p99 = math.nan
        table.text("state -> torque: n/a (the fed arm states name no reference)")
    f = run.fusion_counts
    dt = run.duration_s
    accepted = f.get("commands_accepted", 0)
    table.text(
        f"commands: {run.n_sent} sent ({run.n_late} sender catch-ups), {accepted} accepted by the fusion, "
        f"{f.get('commands_used', 0)} taken by a tick, {run.n_named} named by a reference here, "
        f"{run.n_sent - run.n_named - run.n_unanswered} answered by a later command's reference (coalesced), "
        f"{run.n_unanswered} never answered ({100.0 * run.n_unanswered / run.n_sent:.2f} %, in the rows above as "
        "infinitely late)"
    )
    table.text(f"references: {run.n_references} received here of the {run.n_references_numbered} the fusion numbered "
               f"meanwhile ({run.n_references_numbered - run.n_references} lost on the way)")
    fused = f.get("commands_fused", 0)
    if fused:
        table.text(f"in the fusion, command callback -> put of the first reference naming it: mean "
                   f"{f.get('command_to_reference_us_total', 0) / fused:.0f} us over {fused} commands")
    table.text(
        f"fusion: {f.get('ticks', 0) / dt:.0f} ticks/s ({f.get('input_ticks', 0) / dt:.0f} input-driven, "
        f"{f.get('deadline_ticks', 0) / dt:.0f} at the deadline), {f.get('overruns', 0)} overruns, "
        f"{f.get('rate_limited_wakes', 0)} wakes delayed by the rate bound, "
        f"{1e-4 * f.get('tick_us_total', 0) / dt:.1f} % of a core in ticks"
    )
    holds = sum(f.get(name, 0) for name in ("stale_command_ticks", "paused_ticks", "error_hold_ticks"))
    table.text(
        f"fusion ticks by outcome: {f.get('assist_ticks', 0)} assisted ({f.get('unchanged_ticks', 0)} of them with "
        f"nothing new: not recomputed), {f.get('passthrough_ticks', 0)} passthrough ({f.get('model_error_ticks', 0)} "
        f"for a model error), {holds} holds, {f.get('stale_state_ticks', 0)} without a fresh arm state; "
        f"{f.get('repeats_skipped', 0)} repeats not put"
    )
    if run.arm_counts is not None:
        a = run.arm_counts
        table.text(f"arm: {a.get('ticks', 0) / dt:.0f} ticks/s, {a.get('overruns', 0)} overruns, "
                   f"{a.get('skipped_ticks', 0)} skipped ticks")
        applied, reflected = a.get("references_applied", 0), a.get("references_reflected", 0)
        if applied and reflected:
            wait_us = a.get("reference_wait_us_total", 0) / applied
            state_us = a.get("reference_to_state_us_total", 0) / reflected
            table.text(
                f"in the arm, reference callback -> start of the 1 ms tick applying it (the wait for the tick): mean "
                f"{wait_us:.0f} us over {applied} references; -> put of the first state naming it: mean "
                f"{state_us:.0f} us over {reflected}, so {state_us - wait_us:.0f} us excluding the wait"
            )
    table.text(f"CPU while the commands were sent, % of one core (busiest threads): {run.cpu}")
    ticks_per_s = f.get("ticks", 0) / dt
    overruns = f.get("overruns", 0) + (run.arm_counts or {}).get("overruns", 0)
    table.text(f"fusion sustains 1 kHz: {'yes' if ticks_per_s >= MIN_ARM_RATE * RATE_HZ and not overruns else 'no'} "
               f"({ticks_per_s:.0f} ticks/s, {overruns} overruns in the fusion and the arm)")
    verdict(table, f"command -> reference p50 {p50:.0f} us <= raw round trip {raw_p50_us:.0f} + {ADDED_P50_US:.0f} us",
            p50 <= raw_p50_us + ADDED_P50_US)
    verdict(table, f"command -> reference p99 {p99:.0f} us <= {P99_US:.0f} us", p99 <= P99_US)
    verdict(table, f"overruns {overruns} == 0", overruns == 0)
    if run.arm_counts is not None:
        period_us = 1e6 / RATE_HZ
        verdict(table, f"state -> torque applied p50 {state_p50:.0f} us <= one arm tick {period_us:.0f} + "
                f"{ADDED_P50_US:.0f} us", state_p50 <= period_us + ADDED_P50_US)
        verdict(table, f"state -> torque applied p99 {state_p99:.0f} us <= one arm tick + {P99_US:.0f} us",
                state_p99 <= period_us + P99_US)
    return RunResult(run.label, p50, p99, run.n_unanswered, overruns, state_p50, state_p99)


def verdict(table: Table, what: str, ok: bool) -> None:
    table.text(f"{'PASS' if ok else 'FAIL'}: {what}")


def first_arm_pose(session: zenoh.Session, keys: Keys) -> np.ndarray:
    """The pose of the next ``ArmState``."""
    recorder = Recorder()
    subscriber = recorder.subscribe(session, keys.arm_state)
    try:
        first = poll_until(lambda: recorder.items, WAIT_S, "an arm state")[0]  # type: ignore[index]
    finally:
        subscriber.undeclare()
    return ArmState.decode(first[2]).pose


def arm_keeps_up(session: zenoh.Session, keys: Keys, window_s: float = 1.0) -> tuple[bool, str]:
    before = health(session, keys, "arm-simulation")
    t0 = time.perf_counter()
    time.sleep(window_s)
    after = health(session, keys, "arm-simulation")
    dt = time.perf_counter() - t0
    if before is None or after is None:
        return False, "no health reply"
    d = counter_deltas(before, after)
    rate = d["ticks"] / dt
    ok = rate >= MIN_ARM_RATE * RATE_HZ and d["overruns"] == 0
    return ok, f"{rate:.0f} steps/s, {d['overruns']} overruns over {dt:.1f} s"


# ---------------------------------------------------------------------------------------------------------------
# The benchmark
# ---------------------------------------------------------------------------------------------------------------


def main(args: argparse.Namespace) -> int:
    table = Table()
    endpoint = f"tcp/127.0.0.1:{args.router_port or free_port()}"
    namespace = f"bench-{os.getpid()}"
    keys, raw_keys = Keys(namespace), Keys(f"{namespace}-raw")
    log_dir = Path(tempfile.mkdtemp(prefix="bench-latency-"))
    # The children run this tree's services and library (also when the installed teleassist is another tree's).
    token = secrets.token_urlsafe(24)
    api_url = f"http://127.0.0.1:{args.api_port or free_port()}"
    group = ProcessGroup(log_dir, env={"PYTHONPATH": os.pathsep.join([str(REPO), str(REPO / "shared")]),
                                       "TELEASSIST_API_TOKEN": token})
    load = os.getloadavg()
    command_size = len(command_payloads("pose", np.array([0, 0, 0, 1.0, 0, 0, 0]), 1, 0)[0])
    reference_size = len(Reference("pose", np.array([0, 0, 0, 1.0, 0, 0, 0]), np.eye(6), np.eye(6), np.zeros(6),
                                   model_id="bench-pose", model_version=1, command_seq=10**6,
                                   state_seq=10**6, seq=10**6).encode())
    t_start = time.perf_counter()
    try:
        group.start("zenoh-router", "teleassist_services.zenoh_router", ["--listen", endpoint, "--log-level",
                                                                         "WARNING"])
        group.start("echo", "bench.bench_latency",
                    ["--child", "echo", *child_flags(raw_keys.namespace, endpoint, args.mode)])
        models = {"planar": train_model(PLANAR), "pose": train_model(POSE)}  # while the children start
        for task in models.values():  # model-training serves them; the fusion fetches them from there
            (log_dir / "models" / task.model_id).mkdir(parents=True)
            (log_dir / "models" / task.model_id / f"v{task.version}.json").write_bytes(task_model_to_json(task))
        group.start("model-training", "teleassist_services.model_training",
                    [*child_flags(namespace, endpoint, args.mode), "--port", api_url.rsplit(":", 1)[1],
                     "--models-dir", str(log_dir / "models"), "--data-dir", str(log_dir / "data")])
        deadline = time.monotonic() + START_TIMEOUT_S
        while True:
            try:
                session = zenoh.open(zenoh_config(zenoh_options(endpoint, args.mode)))
                break
            except zenoh.ZError:
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.2)
        with session:
            # ---- 1. raw Zenoh -------------------------------------------------------------------------------
            table.section(f"raw Zenoh, router + echo process only, {args.n_raw} messages at 1 kHz per row "
                          f"(OperatorCommand {command_size} B, Reference {reference_size} B)")
            raw = raw_round_trips(session, raw_keys, command_size, command_size, args.n_raw)
            half = raw["round_trip"] / 2
            table.row("one-way OperatorCommand size: half the round trip", half)
            table.row("one-way OperatorCommand size: time_ns stamps, here -> echo", raw["forward"])
            raw = raw_round_trips(session, raw_keys, reference_size, reference_size, args.n_raw)
            table.row("one-way Reference size: half the round trip", raw["round_trip"] / 2)
            table.row("one-way Reference size: time_ns stamps, echo -> here", raw["back"])
            raw = raw_round_trips(session, raw_keys, command_size, reference_size, args.n_raw)
            raw_p50_us, _, _ = table.row("round trip, command size out, reference size back (raw twin)",
                                         raw["round_trip"])
            n_lost = int(np.count_nonzero(np.isinf(raw["round_trip"])))
            table.text(f"{n_lost} of {args.n_raw} pings lost (in the rows as infinitely late); Zenoh mode {args.mode}: "
                       "this session has "
                       f"{len(session.info.peers_zid())} direct peer link(s) and {len(session.info.routers_zid())} "
                       "router(s)")
            stop_child(group, "echo")
            group.start("echo-work", "bench.bench_latency",
                        ["--child", "echo-work", *child_flags(raw_keys.namespace, endpoint, args.mode)])
            raw = raw_round_trips(session, raw_keys, command_size, reference_size, args.n_raw)
            work_p50_us, _, _ = table.row("  the same, the fusion's work inline in the echo's callback (floor)",
                                          raw["round_trip"])
            table.text("  (decode a pose OperatorCommand, the pose model's tick, encode the Reference: no services)")
            stop_child(group, "echo-work")

            # ---- 2. services ----------------------------------------------------------------------------------
            results: list[RunResult] = []
            n = round(args.duration_s * RATE_HZ)
            statuses: list[FusionStatus] = []
            status_sub = session.declare_subscriber(
                keys.fusion_status, lambda s: statuses.append(FusionStatus.decode(s.payload.to_bytes())))
            flags = child_flags(namespace, endpoint, args.mode)
            # The commands are encoded before the run (stamp_ns: the encode time): judge them by arrival only.
            fusion_flags = [*flags, "--api-url", api_url, "--max-command-age-s", "3600"]
            group.start("assistance-fusion", "teleassist_services.assistance_fusion", fusion_flags)
            wait_healthy(session, keys, "assistance-fusion", group)
            seq = 0
            if args.planar:
                group.start("arm-simulation", "teleassist_services.arm_simulation", [*flags, "--robot", "planar"])
                wait_healthy(session, keys, "arm-simulation", group)
                activate(api_url, token, keys, models["planar"], statuses)
                run = services_run("planar model, arm-simulation --robot planar", session, keys, "planar", n,
                                   seq, arm=True, group=group)
                results.append(report_run(table, run, raw_p50_us))
                seq += n + 1000
            if args.planar and args.fixed_tick:
                stop_child(group, "assistance-fusion")
                group.start("assistance-fusion-fixed", "teleassist_services.assistance_fusion",
                            [*fusion_flags, "--no-wake-on-input"])
                wait_healthy(session, keys, "assistance-fusion", group)
                activate(api_url, token, keys, models["planar"], statuses)
                run = services_run("planar model, fusion on its fixed tick (--no-wake-on-input)", session, keys,
                                   "planar", n, seq, arm=True, group=group)
                results.append(report_run(table, run, raw_p50_us))
                seq += n + 1000
                stop_child(group, "assistance-fusion-fixed")
                group.start("assistance-fusion", "teleassist_services.assistance_fusion", fusion_flags)
                wait_healthy(session, keys, "assistance-fusion", group)
            stop_child(group, "arm-simulation")
            arm_mode = args.pose_arm
            if arm_mode in ("auto", "baxter"):  # its own frames once (the feeder's move, every millisecond)
                group.start("arm-simulation-baxter", "teleassist_services.arm_simulation",
                            [*flags, "--robot", "baxter", "--frames-rate-hz", "0.001"])
                wait_healthy(session, keys, "arm-simulation", group)
                ok, text = arm_keeps_up(session, keys)
                table.section(f"Baxter in arm-simulation: {text}")
                if not ok and arm_mode == "auto":
                    table.text("not at 1 kHz here: still arm states from a feeder process (this file) instead")
                    stop_child(group, "arm-simulation-baxter")
                    arm_mode = "feeder"
                else:
                    arm_mode = "baxter"
            feeder = ["--child", "feeder", *flags]
            if arm_mode == "baxter":  # the surface 5 cm below the tool, as in the synthetic demonstrations
                tool = first_arm_pose(session, keys)
                surface = np.concatenate([tool[:3] - [0.0, 0.0, 0.05], tool[3:]])
                feeder += ["--surface", ",".join(f"{v:.6f}" for v in surface), "--no-states"]
            group.start("feeder", "bench.bench_latency", feeder)
            activate(api_url, token, keys, models["pose"], statuses)
            label = "pose model, frames moving every 1 ms, " + (
                "arm-simulation --robot baxter" if arm_mode == "baxter" else "still arm states from a feeder process")
            run = services_run(label, session, keys, "pose", n, seq, arm=arm_mode == "baxter", group=group)
            results.append(report_run(table, run, raw_p50_us))
            status_sub.undeclare()

            # ---- 3. raw Zenoh again, the services stopped: how much the machine drifted meanwhile ------------------
            for name in [process.name for process in group.processes if process.name != "zenoh-router"]:
                stop_child(group, name)
            group.start("echo-again", "bench.bench_latency",
                        ["--child", "echo", *child_flags(raw_keys.namespace, endpoint, args.mode)])
            table.section("raw Zenoh again after the services runs, router + echo process only")
            raw = raw_round_trips(session, raw_keys, command_size, reference_size, args.n_raw)
            raw_after_p50_us, _, _ = table.row("round trip, command size out, reference size back (raw twin)",
                                               raw["round_trip"])
            for result in results:
                ok = (result.p50_us <= raw_p50_us + ADDED_P50_US and result.p99_us <= P99_US
                      and result.overruns == 0)
                state = "" if math.isnan(result.state_p50_us) else (
                    f"; state -> torque applied p50 {result.state_p50_us:.0f} / p99 {result.state_p99_us:.0f} us")
                table.headlines.append(
                    f"{'PASS' if ok else 'FAIL'} {result.label}: command -> reference p50 {result.p50_us:.0f} us "
                    f"against the raw round trip's {raw_p50_us:.0f} us before / {raw_after_p50_us:.0f} us after: "
                    f"{result.p50_us - raw_p50_us:+.0f} / {result.p50_us - raw_after_p50_us:+.0f} us; p99 "
                    f"{result.p99_us:.0f} us; {result.n_unanswered} unanswered, {result.overruns} overruns{state}"
                )
            table.headlines.append(
                "floor: the fusion's work alone, inline in the raw echo's callback, adds "
                f"{work_p50_us - raw_p50_us:+.0f} us at p50 ({work_p50_us:.0f} us round trip); the services' excess "
                "over it is the fusion process's own cost (its other inputs' callbacks, the loop's lock and the "
                "interpreter lock, the scheduler)"
            )
    finally:
        group.stop_all()
        print(f"bench_latency: {time.perf_counter() - t_start:.0f} s; 1-minute load average {load[0]:.1f} at the "
              f"start, {os.getloadavg()[0]:.1f} at the end, on {os.cpu_count()} CPUs; logs in {log_dir}")
        table.print()
    return 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration-s", type=float, default=60.0, help="length of each services run, in s "
                        "(commands at 1 kHz)")
    parser.add_argument("--router-port", type=int, default=0, help="the Zenoh router's port (0: a free one)")
    parser.add_argument("--api-port", type=int, default=0, help="model-training's REST port (0: a free one)")
    parser.add_argument("--planar", action=argparse.BooleanOptionalAction, default=True,
                        help="also run the planar model (before the pose model)")
    parser.add_argument("--n-raw", type=int, default=2000, help="pings per raw Zenoh row (at 1 kHz)")
    parser.add_argument("--fixed-tick", action=argparse.BooleanOptionalAction, default=False,
                        help="also run the planar case with the fusion on its fixed tick")
    parser.add_argument("--pose-arm", choices=("auto", "baxter", "feeder"), default="auto",
                        help="who publishes the arm states of the pose run (auto: Baxter if it keeps 1 kHz)")
    parser.add_argument("--mode", choices=("peer", "client"), default="peer",
                        help="Zenoh mode of every session: peer (as the local stack: peers may link directly) or "
                        "client (everything through the router)")
    # this file as a child
    parser.add_argument("--child", choices=("echo", "echo-work", "feeder"), help=argparse.SUPPRESS)
    parser.add_argument("--connect", help=argparse.SUPPRESS)  # the child's flags (child_flags)
    parser.add_argument("--namespace", help=argparse.SUPPRESS)
    parser.add_argument("--no-multicast-scouting", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--log-level", default="WARNING", help=argparse.SUPPRESS)
    parser.add_argument("--surface", help=argparse.SUPPRESS)  # the feeder's: x,y,z,qw,qx,qy,qz
    parser.add_argument("--states", action=argparse.BooleanOptionalAction, default=True, help=argparse.SUPPRESS)
    return parser.parse_args(argv)


if __name__ == "__main__":
    arguments = parse_args()
    if arguments.child is not None:
        if arguments.child == "feeder":
            surface = None if arguments.surface is None else np.array([float(v) for v in arguments.surface.split(",")])
            sys.exit(feeder_main(arguments.connect, arguments.namespace, arguments.mode, surface, arguments.states))
        sys.exit(echo_main(arguments.connect, arguments.namespace, arguments.mode, arguments.child == "echo-work"))
    logging.basicConfig(level=logging.WARNING)
    sys.exit(main(arguments))
