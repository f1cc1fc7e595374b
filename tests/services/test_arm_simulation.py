"""The arm-simulation service, run for real (its ``main`` in a thread, or ``python -m`` in a subprocess), with this
test as the other peers over real Zenoh: a peer session listening on a free loopback port, multicast scouting off.

Numbers are checked against analytic facts: the fixed point of the impedance is the reference, a hold keeps the
latched pose, a frame set directly is where it was put, counts of rejected messages are exact.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import poll_until

from teleassist.keys import Keys
from teleassist.messages import (
    ArmModeCommand,
    ArmState,
    FrameCommand,
    Health,
    Reference,
    StatusCode,
    TaskFrames,
)
from teleassist.robots import StepReport, make_robot
from teleassist.robots.impedance import wrap_angle
from teleassist.transport import (
    ZenohOptions,
    publisher_latest,
    publisher_reliable,
    query_latest,
    wait_for_subscribers,
)
from teleassist_services.arm_simulation.__main__ import parse_args
from teleassist_services.arm_simulation.service import (
    OVERRUN_PERIODS,
    SERVICE,
    ArmSimulation,
    Config,
    arm_status,
    build_robot,
    main,
)

WAIT_S = 5.0  # bound of every wait on the network or the loop; reached only when something is broken
START_S = 15.0  # bound of the wait for the first state (Zenoh session, Baxter model)
REPO = Path(__file__).resolve().parents[2]
try:
    import teleassist.robots.baxter  # noqa: F401

    HAS_BAXTER = True
except ImportError:  # the Baxter robot (Pinocchio, example-robot-data) is optional for these tests
    HAS_BAXTER = False

K_TRACK = 100.0 * np.eye(3)  # 1/s^2, critically damped with D_TRACK (omega = 10 rad/s)
D_TRACK = 20.0 * np.eye(3)  # 1/s


class Collector:
    """Decodes every message on a key into a list of ``(receive time, message)``."""

    def __init__(self, session: zenoh.Session, key: str, message_cls):
        self.message_cls = message_cls
        self.items: list[tuple[float, object]] = []
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self.subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = self.message_cls.decode(sample.payload.to_bytes())
        except ValueError as exc:
            self.errors.append(str(exc))
            return
        with self._lock:
            self.items.append((time.monotonic(), message))

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)

    def since(self, index: int) -> list:
        with self._lock:
            return [message for _, message in self.items[index:]]

    def latest(self):
        with self._lock:
            return self.items[-1][1] if self.items else None

    def wait_for(self, predicate: Callable, what: str, timeout_s: float = WAIT_S, start: int | None = None):
        """The first message from ``start`` (default: now) on that satisfies ``predicate``."""
        position = len(self) if start is None else start

        def find():
            nonlocal position
            new = self.since(position)
            for i, message in enumerate(new):
                if predicate(message):
                    position += i
                    return message
            position += len(new)
            return None

        return poll_until(find, timeout_s, what)

    def collect(self, duration_s: float) -> list:
        """The messages received during the next ``duration_s`` of wall time."""
        start = len(self)
        time.sleep(duration_s)
        return self.since(start)


class Harness:
    """One arm-simulation service in a thread and this test as its peers."""

    def __init__(self, session: zenoh.Session, port: int, **overrides):
        self.session = session
        self.port = port
        self.keys = Keys(f"test-{port}")
        self.states = Collector(session, self.keys.arm_state, ArmState)
        self.frames = Collector(session, self.keys.task_frames, TaskFrames)
        options = ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False)
        settings = {"duration_s": 60.0, **overrides}  # the duration only bounds a test that forgets to stop
        self.config = Config(zenoh=options, namespace=self.keys.namespace, **settings)
        self.stop_event = threading.Event()
        self.result: list[int] = []
        self.thread = threading.Thread(
            target=lambda: self.result.append(main(self.config, self.stop_event)), name="arm-simulation"
        )
        self.thread.start()
        self.first_state = self.states.wait_for(lambda s: True, "the first ArmState", START_S, start=0)
        self.reference_publisher = publisher_latest(session, self.keys.reference)
        self.mode_publisher = publisher_reliable(session, self.keys.arm_mode)
        self.frame_publisher = publisher_reliable(session, self.keys.frame_command)
        for publisher in (self.reference_publisher, self.mode_publisher, self.frame_publisher):
            assert wait_for_subscribers(publisher, WAIT_S), "the service's subscribers never matched"
        self._mode_seq = 0
        self._frame_seq = 0

    def health(self) -> Health:
        reply = query_latest(self.session, self.keys.health(SERVICE), Health, timeout_s=WAIT_S)
        assert reply is not None, "no health reply from the service"
        return reply

    def wait_counter(self, name: str, value: int) -> dict[str, int]:
        counters: dict[str, int] = {}

        def reached():
            nonlocal counters
            counters = self.health().counters
            return counters.get(name) == value

        poll_until(reached, WAIT_S, f"health counter {name} == {value} (last counters {counters})")
        return counters

    def send_mode(self, mode: str) -> None:
        self.mode_publisher.put(ArmModeCommand(mode, seq=self._mode_seq).encode())
        self._mode_seq += 1

    def send_frame(self, space: str, name: str, pose) -> None:
        self.frame_publisher.put(FrameCommand(space, name, np.asarray(pose, dtype=float), seq=self._frame_seq).encode())
        self._frame_seq += 1

    def stop(self) -> int:
        self.stop_event.set()
        self.thread.join(WAIT_S)
        assert not self.thread.is_alive(), "the service did not stop within 5 s of its stop event"
        assert self.result == [0]
        return self.result[0]


class ReferenceStream:
    """Publishes the same reference at ``rate_hz`` from a thread, with increasing ``seq``, until stopped."""

    def __init__(self, harness: Harness, pose, stiffness, damping, space: str = "planar", rate_hz: float = 200.0):
        self.publisher = harness.reference_publisher
        n_tangent = stiffness.shape[0]
        self.reference = Reference(space, np.asarray(pose, dtype=float), stiffness, damping, np.ones(n_tangent))
        self.period = 1.0 / rate_hz
        self.last_seq = -1
        self.last_put = math.nan
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="reference-stream")
        self._thread.start()

    def _run(self) -> None:
        next_t = time.monotonic()
        seq = 0
        while not self._stop.is_set():
            self.reference.seq = seq
            self.reference.stamp_ns = time.time_ns()
            self.publisher.put(self.reference.encode())
            self.last_put = time.monotonic()
            self.last_seq = seq
            seq += 1
            next_t += self.period
            self._stop.wait(max(0.0, next_t - time.monotonic()))

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(WAIT_S)


@pytest.fixture
def start_arm(zenoh_session_factory, free_port_factory):
    """``start_arm(**config)``: a running service connected to a fresh listening test session."""
    harnesses: list[Harness] = []

    def start(**overrides) -> Harness:
        port = free_port_factory()
        session = zenoh_session_factory(listen=[port])
        harness = Harness(session, port, **overrides)
        harnesses.append(harness)
        return harness

    yield start
    for harness in harnesses:
        harness.stop_event.set()
        harness.thread.join(WAIT_S)


def planar_error(state: ArmState, target) -> tuple[float, float]:
    """Position error (m) and wrapped angle error (rad) of a planar state against ``target``."""
    position = float(np.linalg.norm(state.pose[:2] - np.asarray(target[:2])))
    return position, abs(wrap_angle(float(state.pose[2] - target[2])))


def speed(state: ArmState) -> float:
    return float(np.linalg.norm(state.velocity))


# ------------------------------------------------------------------------------------------------------------
# Configuration and command line
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"robot": "ur10"}, r"robot\s+Input should be 'planar', 'baxter'"),  # unknown robot
        ({"rate_hz": 0.0}, r"rate_hz\s+Input should be greater than 0"),  # no rate
        ({"state_rate_hz": 2000.0}, r"state_rate_hz must not exceed rate_hz = 1000"),  # faster than the loop
        ({"reference_timeout_s": -1.0}, r"reference_timeout_s\s+Input should be greater than 0"),  # negative timeout
        ({"duration_s": math.inf}, r"duration_s\s+Input should be a finite number"),  # endless duration
        ({"initial_mode": "servo"}, r"initial_mode\s+Input should be 'track', 'free' or 'hold'"),  # bad mode
        ({"surface": (0.1, 0.2)}, r"surface for the planar robot must be 3 finite numbers \(x, y, angle\)"),  # short
        ({"surface": (0.1, 0.2, math.nan)}, r"surface for the planar robot must be 3 finite numbers"),  # NaN
        (
            {"robot": "baxter", "surface": (0.6, 0.3, 0.0, 2.0, 0.0, 0.0, 0.0)},
            r"surface quaternion \(qw, qx, qy, qz\) must have unit norm",
        ),  # non-unit quaternion
        ({"surface": (0.0, 0.0, 0.0), "random_surface": True}, r"either surface or random_surface, not both"),
        ({"namespace": "a/b"}, r"namespace 'a/b' contains '/'"),  # not a key chunk
    ],
)
def test_config_rejects_invalid_settings(settings, match):
    with pytest.raises(ValueError, match=match):
        Config(**settings)


def test_command_line_flags_and_environment_fallbacks():
    config = parse_args(
        [
            "--robot",
            "planar",
            "--rate-hz",
            "500",
            "--state-rate-hz",
            "250",
            "--surface=-0.1,0.2,0.3",
            "--connect",
            "tcp/127.0.0.1:7447",
            "--no-multicast-scouting",
            "--log-level",
            "debug",
        ],
        environ={},
    )
    assert (config.robot, config.rate_hz, config.state_rate_hz, config.frames_rate_hz) == ("planar", 500, 250, 100)
    assert config.surface == (-0.1, 0.2, 0.3) and not config.random_surface
    assert config.zenoh.connect == ("tcp/127.0.0.1:7447",) and config.zenoh.multicast_scouting is False
    assert (config.reference_timeout_s, config.duration_s, config.seed, config.log_level) == (0.1, None, 0, "DEBUG")

    environ = {
        "TELEASSIST_NAMESPACE": "left-arm",
        "TELEASSIST_RATE_HZ": "250",
        "TELEASSIST_REFERENCE_TIMEOUT_S": "0.05",
        "TELEASSIST_SURFACE": "random",
        "TELEASSIST_SEED": "7",
        "TELEASSIST_DURATION_S": "2.5",
        "TELEASSIST_ZENOH_MODE": "client",
        "TELEASSIST_RANDOM_SURFACE": "0",  # not a setting of its own: --surface random sets it
    }
    config = parse_args([], environ=environ)
    assert (config.namespace, config.rate_hz, config.reference_timeout_s) == ("left-arm", 250, 0.05)
    assert (config.surface, config.random_surface, config.seed, config.duration_s) == (None, True, 7, 2.5)
    assert (config.zenoh.mode, config.log_level) == ("client", "INFO")
    # A flag wins over the environment.
    config = parse_args(["--rate-hz", "100"], environ=environ)
    assert config.rate_hz == 100
    # The defaults are Config's own (nothing to keep in sync).
    assert parse_args([], environ={}) == Config()


@pytest.mark.parametrize(
    ("argv", "environ", "match"),
    [
        (["--rate-hz", "-5"], {}, r"argument --rate-hz: Input should be greater than 0, got '-5'"),  # negative rate
        (["--rate-hz", "fast"], {}, r"argument --rate-hz: Input should be a valid number"),  # not a number
        ([], {"TELEASSIST_RATE_HZ": "0"}, r"TELEASSIST_RATE_HZ: Input should be greater than 0, got '0'"),  # env
        (["--surface", "0,zero,0"], {}, r"expected 'random' or comma-separated numbers"),  # not numbers
        (["--surface", "1,2"], {}, r"surface for the planar robot must be 3 finite numbers"),  # wrong length
        (["--robot", "ur10"], {}, r"argument --robot: invalid choice: 'ur10'"),  # unknown robot
        (["--mode", "client", "--listen", "tcp/0.0.0.0:1"], {}, r"a Zenoh client only connects"),  # Zenoh flags
    ],
)
def test_command_line_errors_exit_with_a_usage_message(argv, environ, match, capsys):
    with pytest.raises(SystemExit, match="2"):
        parse_args(argv, environ=environ)
    assert _search(match, capsys.readouterr().err)


def _search(pattern: str, text: str) -> bool:
    import re

    if re.search(pattern, text) is None:
        pytest.fail(f"{pattern!r} not found in {text!r}")
    return True


def test_random_surface_is_the_robots_seeded_draw():
    robot = build_robot(Config(random_surface=True, seed=11))
    expected = make_robot("planar").random_reachable_surface_pose(np.random.default_rng(11))
    np.testing.assert_array_equal(robot.frame_poses()["surface"], expected)


_OK = StepReport(mode="track")
_ALL = StepReport("track", effort_limited=True, joint_limited=True, near_singular=True, condition_number=5e3)


@pytest.mark.parametrize(
    ("mode", "report", "fresh", "had", "expected"),
    [
        ("track", _OK, True, True, StatusCode.NO_WARNING),  # tracking, nothing to say
        ("track", StepReport("hold"), False, True, StatusCode.STALE_REFERENCE),  # had one, none fresh
        ("track", StepReport("hold"), False, False, StatusCode.HOLDING),  # never had one
        ("track", StepReport("hold", effort_limited=True), False, True, StatusCode.STALE_REFERENCE),  # stale first
        ("hold", StepReport("hold", effort_limited=True), False, True, StatusCode.HOLDING),  # commanded hold first
        ("track", _ALL, True, True, StatusCode.HALT_FOR_SINGULARITY),  # condition number 5e3 >= 1e3
        ("track", StepReport("track", joint_limited=True, effort_limited=True), True, True, StatusCode.JOINT_BOUND),
        ("track", StepReport("track", velocity_limited=True), True, True, StatusCode.JOINT_BOUND),  # speed limit
        ("track", StepReport("track", effort_limited=True, near_singular=True), True, True, StatusCode.EFFORT_LIMIT),
        (
            "track",
            StepReport("track", near_singular=True, condition_number=50.0),
            True,
            True,
            StatusCode.DECELERATE_FOR_APPROACHING_SINGULARITY,
        ),  # above the robot's threshold, below halt_condition
        ("free", StepReport("free", effort_limited=True), False, True, StatusCode.EFFORT_LIMIT),  # free: limits only
        ("free", StepReport("free"), False, False, StatusCode.NO_WARNING),  # free, no reference needed
    ],
)
def test_status_precedence(mode, report, fresh, had, expected):
    status = arm_status(mode, report, fresh_reference=fresh, had_reference=had, halt_condition=1e3)
    assert status == expected


# ------------------------------------------------------------------------------------------------------------
# Planar probe over Zenoh
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("state_rate_hz", "every"),
    [
        (None, 1),  # default: every tick of the 1 kHz loop
        (250.0, 4),  # one state every 4 ticks
    ],
)
def test_publishes_state_and_frames_at_the_configured_rates(start_arm, state_rate_hz, every):
    arm = start_arm(state_rate_hz=state_rate_hz, frames_rate_hz=100.0)
    window_s = 0.5
    start_frames = len(arm.frames)
    states = arm.states.collect(window_s)
    frames = arm.frames.since(start_frames)
    expected_states = window_s * 1000.0 / every
    assert len(states) >= 0.3 * expected_states, f"{len(states)} states in {window_s} s, expected ~{expected_states}"
    assert len(frames) >= 0.3 * window_s * 100.0, f"{len(frames)} frames in {window_s} s, expected ~50"
    seqs = [s.seq for s in states]
    assert seqs == sorted(set(seqs)), "state sequence numbers must increase"
    assert all(f.names == ["surface"] and f.space == "planar" and f.poses.shape == (1, 3) for f in frames)

    counters = arm.health().counters
    ticks = counters["ticks"]
    # Published at ticks 0, every, 2 every, ..., but once for the ticks a late loop steps back to back; the
    # snapshot may fall between a tick and its put.
    late = counters["catch_up_ticks"]
    assert 0 <= math.ceil(ticks / every) - counters["states_published"] <= 1 + late, counters
    assert 0 <= math.ceil(ticks / 10) - counters["frames_published"] <= 1 + late, counters
    if every == 1:  # one state per wake-up of the loop
        assert 0 <= ticks - late - counters["states_published"] <= 1, counters
    assert counters["publish_errors"] == 0 and not arm.states.errors and not arm.frames.errors
    assert arm.stop() == 0


def test_every_start_has_its_own_boot_id(start_arm):
    first, second = start_arm(), start_arm()
    boot_ids = {first.first_state.boot_id, second.first_state.boot_id}
    assert len(boot_ids) == 2 and all(len(b) == 16 for b in boot_ids), boot_ids
    later = first.states.wait_for(lambda s: s.seq > first.first_state.seq + 5, "more states")
    assert later.boot_id == first.first_state.boot_id  # one run, one boot id


def test_holds_still_without_a_reference_and_reports_holding(start_arm):
    arm = start_arm(surface=(0.1, -0.2, 0.3))
    assert arm.first_state.space == "planar" and arm.first_state.mode == "track"
    states = arm.states.collect(0.5)
    assert len(states) >= 100, f"only {len(states)} states in 0.5 s"
    poses = np.array([s.pose for s in states])
    drift = float(np.max(np.linalg.norm(poses - poses[0], axis=1)))
    assert drift < 1e-6, f"drifted {drift} m while holding"
    assert max(speed(s) for s in states) < 1e-9
    assert {s.status for s in states} == {StatusCode.HOLDING}
    assert {s.reference_seq for s in states} == {-1}
    assert states[-1].status_text == "holding: no reference received yet"
    np.testing.assert_array_equal(states[-1].joint_positions, states[-1].pose)  # the probe's coordinates

    frames = arm.frames.wait_for(lambda f: True, "a TaskFrames message")
    np.testing.assert_allclose(frames.poses[0], [0.1, -0.2, 0.3], rtol=0, atol=1e-12)  # set directly (angle wrapped)

    health = arm.health()
    counters = health.counters
    assert health.service == SERVICE
    # "degraded" only after an overrun (a loaded machine may cause one; it is not a failure here).
    assert health.status == "ok" or (health.status == "degraded" and counters["overruns"] > 0)
    assert "planar robot at 1000 Hz, mode track, status HOLDING" in health.detail
    assert abs(counters["no_reference_ticks"] - counters["ticks"]) <= 1, counters
    assert counters["track_ticks"] == counters["references_applied"] == counters["stale_ticks"] == 0
    arm.stop()


def test_tracks_a_reference_stream_to_its_pose(start_arm):
    arm = start_arm()
    target = np.array([0.15, -0.1, 0.5])  # m, m, rad: 20 N, 0.5 N m and 0.7 m/s at most, inside every limit
    stream = ReferenceStream(arm, target, K_TRACK, D_TRACK)
    try:
        converged = arm.states.wait_for(
            lambda s: s.reference_seq >= 0 and planar_error(s, target)[0] < 1e-3 and planar_error(s, target)[1] < 0.01,
            "the probe within 1 mm and 0.01 rad of the reference",
        )
        # The fixed point of a = K e - D v is the reference itself: keep tracking until almost exact.
        settled = arm.states.wait_for(lambda s: max(planar_error(s, target)) < 1e-6, "the probe at the reference")
    finally:
        stream.stop()
    assert converged.status == StatusCode.NO_WARNING and converged.mode == "track"
    assert converged.status_text == f"tracking reference seq {converged.reference_seq}"
    assert 0 <= converged.reference_seq <= settled.reference_seq <= stream.last_seq
    counters = arm.health().counters
    assert counters["references_applied"] >= 1 and counters["references_rejected"] == 0
    # The applied sequence numbers only go up.
    applied = [s.reference_seq for s in arm.states.since(0)]
    assert applied == sorted(applied)
    assert counters["effort_limited_ticks"] == counters["joint_bound_ticks"] == 0
    arm.stop()


def test_another_session_cannot_capture_the_reference_stream(start_arm, zenoh_session_factory):
    # The stream's owner tracks its target; a second session sends valid references elsewhere, one with a seq jump
    # of 1e12: they are dropped as foreign while the owner's keep coming, and the owner's stream goes on.
    arm = start_arm()
    target = np.array([0.15, -0.1, 0.5])
    stream = ReferenceStream(arm, target, K_TRACK, D_TRACK)
    intruder = publisher_latest(zenoh_session_factory(connect=[arm.port]), arm.keys.reference)
    try:
        assert wait_for_subscribers(intruder, WAIT_S)
        arm.states.wait_for(lambda s: s.reference_seq >= 0, "the owner's references applied")
        elsewhere = Reference("planar", np.array([0.1, 0.1, 0.5]), K_TRACK, D_TRACK, np.ones(3))
        for seq in (stream.last_seq + 10**12, 0, stream.last_seq + 1, 10**12 + 1):
            elsewhere.seq = seq
            intruder.put(elsewhere.encode())
        counters = arm.wait_counter("references_foreign", 4)
        settled = arm.states.wait_for(lambda s: max(planar_error(s, target)) < 1e-3, "the probe at the owner's target")
        assert settled.reference_seq > 0 and counters["references_takeovers"] == 0
    finally:
        stream.stop()
    assert max(s.reference_seq for s in arm.states.since(0)) <= stream.last_seq  # only the owner's were applied
    arm.stop()


MAX_CATCH_UP_STEPS = 25  # more than the arm's OVERRUN_PERIODS: beyond that it skips ahead instead


def test_a_reference_is_applied_by_the_next_tick_and_named_by_the_state_after_it(start_arm):
    # References sent one at a time, each once a state named the one before. The first state naming reference k
    # must be exactly one physics step (a few when the loop woke late and caught up), with reference k, from the
    # state published just before it (an independent planar probe replays the steps), and the arm counts one wait
    # and one reflection per reference. The resume ramp (tested in test_control_path_safety.py) is made faster than
    # any of these steps: the targets are tracked as sent.
    arm = start_arm(resume_speed_m_s=1e3, resume_angular_speed_rad_s=1e3)
    dt = 1.0 / arm.config.rate_hz
    replay = make_robot("planar")
    n_references, n_replayed = 12, 0
    for k in range(n_references):
        target = np.array([0.01 * (k + 1), -0.005 * k, 0.02 * k])  # m, m, rad: a new target each time
        reference = Reference("planar", target, K_TRACK, D_TRACK, np.ones(3), seq=k)
        start = len(arm.states)
        arm.reference_publisher.put(reference.encode())
        first = arm.states.wait_for(lambda s, k=k: s.reference_seq == k, f"a state naming reference {k}", start=start)
        before = [s for s in arm.states.since(0) if s.seq == first.seq - 1]
        assert all(s.reference_seq == k - 1 for s in before), f"the state just before the first naming {k}"
        if before:  # the state just before may have been dropped on the way (DROP congestion control)
            # One step, or a few back to back if the loop woke late and caught up (all with reference k).
            replay.set_state(before[0].pose, before[0].velocity)
            for _ in range(MAX_CATCH_UP_STEPS):
                replay.step(dt, target, K_TRACK, D_TRACK, mode="track")
                if np.array_equal(first.pose, replay.tool_pose()):
                    break
            np.testing.assert_allclose(first.pose, replay.tool_pose(), rtol=0, atol=1e-15)
            np.testing.assert_allclose(first.velocity, replay.tool_velocity(), rtol=0, atol=1e-15)
            n_replayed += 1
    assert n_replayed >= n_references // 2, f"only {n_replayed} consecutive state pairs on loopback"
    counters = arm.health().counters
    assert counters["references_applied"] == counters["references_reflected"] == n_references, counters
    # Both sums run from the same arrivals; the state is put after its tick started.
    assert 0 <= counters["reference_wait_us_total"] <= counters["reference_to_state_us_total"], counters
    arm.stop()


FAST_RESUME = {"resume_speed_m_s": 1e3, "resume_angular_speed_rad_s": 1e3}  # no ramp worth the name


def test_limits_met_while_tracking_are_reported(start_arm):
    arm = start_arm(state_rate_hz=500.0, **FAST_RESUME)
    # 1e4 1/s^2 on 0.4 m asks for 4 kN against the 50 N bound; then the 1 m/s speed bound is reached.
    stream = ReferenceStream(arm, [0.4, 0.0, 0.0], 1e4 * np.eye(3), 10.0 * np.eye(3))
    try:
        effort = arm.states.wait_for(lambda s: s.status == StatusCode.EFFORT_LIMIT, "status EFFORT_LIMIT")
        bound = arm.states.wait_for(lambda s: s.status == StatusCode.JOINT_BOUND, "status JOINT_BOUND")
    finally:
        stream.stop()
    assert effort.status_text == "joint efforts saturated" and effort.reference_seq >= 0
    assert bound.status_text == "a joint is at its position or velocity limit"
    assert speed(bound) == pytest.approx(1.0, abs=1e-12)  # clipped to max_speed
    counters = arm.health().counters
    assert counters["effort_limited_ticks"] > 0 and counters["joint_bound_ticks"] > 0
    arm.stop()


def test_stale_reference_holds_the_pose_latched_at_the_timeout(start_arm):
    arm = start_arm(state_rate_hz=500.0, **FAST_RESUME)
    target = np.array([0.2, 0.0, 0.0])
    stiffness, damping = 25.0 * np.eye(3), 10.0 * np.eye(3)  # omega = 5 rad/s: at most 0.37 m/s
    stream = ReferenceStream(arm, target, stiffness, damping)
    moving = arm.states.wait_for(lambda s: s.reference_seq >= 0 and speed(s) > 0.1, "the probe moving")
    stream.stop()
    stopped_at = stream.last_put
    stale = arm.states.wait_for(lambda s: s.status == StatusCode.STALE_REFERENCE, "status STALE_REFERENCE")
    seen_stale_after_s = time.monotonic() - stopped_at  # informative: about the 0.1 s timeout
    assert stale.mode == "track" and stale.reference_seq == stream.last_seq
    assert stale.status_text.startswith(f"holding: no fresh reference (seq {stream.last_seq} arrived")
    assert stale.status_text.endswith("timeout 0.1 s)")
    assert speed(stale) > 0.01, "the probe should still be moving when the reference goes stale"

    # At rest: below 1e-3 m/s for 50 states in a row (the speed also crosses zero where the hold turns back).
    slow_run = []

    def at_rest(state: ArmState) -> bool:
        slow_run.append(speed(state) < 1e-3)
        return len(slow_run) >= 50 and all(slow_run[-50:])

    rest = arm.states.wait_for(at_rest, "the probe at rest", start=0)
    after = arm.states.collect(0.2)
    states = [*arm.states.since(0)]
    i_stale = next(i for i, s in enumerate(states) if s is stale)
    excursion = max(float(np.linalg.norm(s.pose[:2] - stale.pose[:2])) for s in states[i_stale:])
    assert excursion < 0.1, f"ran {excursion} m away from where the reference went stale"
    # The hold target is the pose latched at the transition, one step before the first stale state.
    assert np.linalg.norm(rest.pose[:2] - stale.pose[:2]) < 2e-3
    assert planar_error(rest, target)[0] > 0.01, "a stale reference must not be tracked"
    assert all(s.status == StatusCode.STALE_REFERENCE for s in states[i_stale:]), "the status must stay stale"
    poses = np.array([s.pose for s in after])
    assert float(np.max(np.linalg.norm(poses - poses[0], axis=1))) < 1e-3 * 0.2 + 1e-9  # at rest: v < 1e-3
    assert moving.status == StatusCode.NO_WARNING
    counters = arm.health().counters
    assert counters["stale_ticks"] > 0 and counters["references_rejected"] == 0
    # Each accepted reference is applied unless a newer one replaced it within the same tick.
    assert 1 <= counters["references_applied"] <= counters["references_accepted"] <= stream.last_seq + 1
    print(f"STALE_REFERENCE seen {seen_stale_after_s * 1e3:.0f} ms after the last reference (timeout 100 ms)")
    arm.stop()


def test_frame_commands_move_the_surface_and_bad_ones_are_counted(start_arm):
    arm = start_arm()
    arm.send_frame("planar", "surface", [0.2, 0.1, -0.5])
    moved = arm.frames.wait_for(
        lambda f: np.allclose(f.poses[0], [0.2, 0.1, -0.5], rtol=0, atol=1e-12), "the surface at the commanded pose"
    )
    assert moved.names == ["surface"]
    arm.send_frame("planar", "start", [0.5, 0.5, 0.0])  # unknown frame
    arm.send_frame("pose", "surface", [0.3, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])  # wrong space
    arm.send_frame("planar", "surface", [1e300, 0.0, 0.0])  # far away
    counters = arm.wait_counter("frame_commands_rejected", 3)
    assert counters["frame_commands_unknown_frame"] == counters["frame_commands_wrong_space"] == 1
    assert counters["frame_commands_far"] == 1
    assert counters["frame_commands_applied"] == 1 and counters["frame_commands_received"] == 4
    frames = arm.frames.collect(0.05)
    assert frames and all(np.allclose(f.poses[0], [0.2, 0.1, -0.5], rtol=0, atol=1e-12) for f in frames)
    arm.stop()


def test_garbage_and_wrong_space_references_are_counted_and_dropped(start_arm):
    arm = start_arm()
    garbage = arm.session.declare_publisher(arm.keys.reference, congestion_control=zenoh.CongestionControl.BLOCK)
    wait_for_subscribers(garbage, WAIT_S)
    payloads = [
        b"",  # empty
        b"\xc1\xc1\xc1",  # not msgpack
        msgpack.packb([1, 2, 3]),  # not a map
        msgpack.packb({"type": "Reference", "schema": 1, "seq": 0, "stamp_ns": 0}),  # missing fields
        ArmModeCommand("hold").encode(),  # another message type
    ]
    for payload in payloads:
        garbage.put(payload)
    before = arm.wait_counter("references_rejected", len(payloads))
    arm.states.collect(0.05)
    counters = arm.health().counters
    assert counters["ticks"] > before["ticks"], "the loop stopped after garbage"
    assert counters["references_accepted"] == counters["references_applied"] == 0
    assert counters["references_wrong_space"] == 0

    pose_reference = Reference(
        "pose", np.array([0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]), np.eye(6), np.eye(6), np.ones(6), seq=0
    )
    arm.reference_publisher.put(pose_reference.encode())
    counters = arm.wait_counter("references_rejected", len(payloads) + 1)
    assert counters["references_wrong_space"] == 1 and counters["references_applied"] == 0
    states = arm.states.collect(0.1)
    assert states and {s.status for s in states} == {StatusCode.HOLDING}
    assert {s.reference_seq for s in states} == {-1}
    assert max(float(np.linalg.norm(s.pose - arm.first_state.pose)) for s in states) < 1e-9
    garbage.undeclare()
    arm.stop()


def test_mode_commands_hold_free_and_track(start_arm):
    arm = start_arm(state_rate_hz=500.0)
    target = np.array([0.1, 0.05, 0.0])
    arm.send_mode("hold")
    arm.states.wait_for(lambda s: s.mode == "hold", "mode hold")
    stream = ReferenceStream(arm, target, K_TRACK, D_TRACK)
    try:
        held = arm.states.collect(0.3)
        assert held and {s.status for s in held} == {StatusCode.HOLDING}
        assert {s.status_text for s in held} == {"holding: mode 'hold'"}
        assert max(float(np.linalg.norm(s.pose - arm.first_state.pose)) for s in held) < 1e-9, "hold must not track"
        assert {s.reference_seq for s in held} == {-1}

        arm.send_mode("free")
        free = arm.states.wait_for(lambda s: s.mode == "free", "mode free")
        assert free.status == StatusCode.NO_WARNING and free.status_text == "free: gravity compensation only"
        resting = arm.states.collect(0.1)
        assert max(float(np.linalg.norm(s.pose - arm.first_state.pose)) for s in resting) < 1e-9  # no force

        arm.send_mode("track")
        arm.states.wait_for(lambda s: s.mode == "track" and planar_error(s, target)[0] < 1e-3, "tracking again")
    finally:
        stream.stop()
    counters = arm.health().counters
    assert counters["mode_changes"] == 3 and counters["mode_commands_accepted"] == 3
    assert counters["hold_ticks"] > 0 and counters["free_ticks"] > 0 and counters["track_ticks"] > 0
    arm.stop()


def test_a_loop_that_wakes_late_steps_the_ticks_it_owes_and_keeps_to_the_wall_clock(zenoh_session_factory):
    # The loop's clock jumps 12 periods once, as if the process had not run for 12 ms: the loop steps those ticks
    # back to back (published once), so every period of the run is simulated; no tick is skipped.
    session = zenoh_session_factory()
    config = Config(namespace="test-catch-up", duration_s=0.5)
    jump = {"calls": 0}

    def clock() -> float:
        jump["calls"] += 1
        return time.monotonic() + (0.012 if jump["calls"] > 200 else 0.0)

    arm = ArmSimulation(config, build_robot(config), clock=clock)
    arm.run(session, threading.Event(), config.duration_s)
    counters = arm.counter_snapshot()
    assert counters["catch_up_ticks"] >= 12, counters
    if counters["overruns"] == 0:  # a loaded machine may also skip ahead; the books balance either way
        assert counters["skipped_ticks"] == 0, counters
    # Every period of the 0.5 s on the loop's clock is a tick or a skipped tick (a late last wake-up may end the
    # run a few periods early).
    assert 495 <= counters["ticks"] + counters["skipped_ticks"] <= 500, counters
    assert counters["states_published"] < counters["ticks"], counters


def test_a_loop_that_cannot_keep_up_skips_ahead_and_counts_overruns(start_arm):
    # 500 kHz leaves 2 us per tick, less than one step costs here: catching up never ends, so the loop falls
    # behind by more than OVERRUN_PERIODS, skips ahead, and keeps publishing.
    arm = start_arm(rate_hz=500_000.0, state_rate_hz=1000.0)
    counters = poll_until(lambda: (c := arm.health().counters)["overruns"] > 0 and c, WAIT_S, "an overrun")
    assert counters["skipped_ticks"] >= OVERRUN_PERIODS * counters["overruns"], counters
    health = arm.health()
    assert health.status == "degraded" and "the loop fell behind less than 5 s ago" in health.detail
    before = len(arm.states)
    poll_until(lambda: len(arm.states) >= before + 2, WAIT_S, "states after the overrun (the loop kept publishing)")
    arm.stop()


def test_runs_for_its_duration_then_returns_zero(start_arm):
    arm = start_arm(duration_s=0.5, state_rate_hz=100.0)
    arm.thread.join(WAIT_S)
    assert not arm.thread.is_alive() and arm.result == [0]
    assert len(arm.states) >= 10


def test_python_dash_m_serves_until_sigterm(zenoh_session_factory, free_port):
    keys = Keys(f"test-{free_port}")
    session = zenoh_session_factory(listen=[free_port])
    states = Collector(session, keys.arm_state, ArmState)
    alive: list[zenoh.SampleKind] = []
    liveliness = session.liveliness().declare_subscriber(
        keys.alive(SERVICE), lambda sample: alive.append(sample.kind), history=True
    )
    command = [
        sys.executable,
        "-m",
        "teleassist_services.arm_simulation",
        "--namespace",
        keys.namespace,
        "--rate-hz",
        "500",
        "--state-rate-hz",
        "100",
        "--surface=0.3,0,1.5",
        "--connect",
        f"tcp/127.0.0.1:{free_port}",
        "--no-multicast-scouting",
    ]
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join((str(REPO / "shared"), str(REPO)))}
    process = subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        state = states.wait_for(lambda s: True, "a state from the subprocess", START_S, start=0)
        assert state.space == "planar" and state.status == StatusCode.HOLDING
        poll_until(lambda: zenoh.SampleKind.PUT in alive, WAIT_S, "the service's liveliness token")
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=WAIT_S)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr
    poll_until(lambda: zenoh.SampleKind.DELETE in alive, WAIT_S, "the liveliness token to vanish")
    assert f"publishing {keys.arm_state}" in stderr and "stopped after" in stderr
    liveliness.undeclare()


# ------------------------------------------------------------------------------------------------------------
# Baxter
# ------------------------------------------------------------------------------------------------------------


@pytest.mark.skipif(not HAS_BAXTER, reason="teleassist.robots.baxter does not import")
def test_baxter_holds_still_and_tracks_a_pose_reference(start_arm):
    arm = start_arm(robot="baxter", state_rate_hz=200.0, random_surface=True, seed=3)
    first = arm.first_state
    assert first.space == "pose" and first.pose.shape == (7,) and first.joint_positions.shape == (14,)
    assert abs(np.linalg.norm(first.pose[3:]) - 1.0) < 1e-9
    states = arm.states.collect(1.0)
    assert len(states) >= 50, f"only {len(states)} states in 1 s"
    positions = np.array([s.pose[:3] for s in states])
    drift = float(np.max(np.linalg.norm(positions - positions[0], axis=1)))
    assert drift < 1e-3, f"the probe drifted {drift} m in 1 s without a reference"
    assert {s.status for s in states} == {StatusCode.HOLDING}

    frames = arm.frames.wait_for(lambda f: True, "a TaskFrames message")
    assert frames.space == "pose" and frames.names == ["surface"] and frames.poses.shape == (1, 7)
    from teleassist.robots.baxter import Baxter

    expected = Baxter().random_reachable_surface_pose(np.random.default_rng(3))  # reached before the loop starts
    assert np.linalg.norm(frames.poses[0, :3] - expected[:3]) < 1e-3
    assert abs(abs(float(frames.poses[0, 3:] @ expected[3:])) - 1.0) < 1e-6

    target = states[-1].pose.copy()
    target[:3] += [0.0, 0.0, 0.02]  # 2 cm up, same orientation
    stream = ReferenceStream(arm, target, 100.0 * np.eye(6), 20.0 * np.eye(6), space="pose")
    try:
        reached = arm.states.wait_for(
            lambda s: s.reference_seq >= 0 and np.linalg.norm(s.pose[:3] - target[:3]) < 1e-3, "the probe 2 cm up"
        )
    finally:
        stream.stop()
    assert abs(abs(float(reached.pose[3:] @ target[3:])) - 1.0) < 1e-4  # orientation kept
    assert arm.health().counters["references_wrong_space"] == 0
    arm.stop()


@pytest.mark.skipif(not HAS_BAXTER, reason="teleassist.robots.baxter does not import")
def test_baxter_refuses_an_unreachable_surface():
    config = Config(robot="baxter", surface=(3.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match=r"the baxter robot refused the initial surface pose .*out of the left arm"):
        build_robot(config)
    assert main(config) == 1


# ------------------------------------------------------------------------------------------------------------
# References that must not take over: refused at arrival, undone steps, bounded resume
# ------------------------------------------------------------------------------------------------------------


def _all_finite_states(states: list[ArmState]) -> bool:
    return all(np.isfinite(s.pose).all() and np.isfinite(s.velocity).all() for s in states)


@pytest.mark.parametrize(
    ("stiffness", "damping", "counter", "match"),
    [
        (1e308 * np.eye(3), 1e308 * np.eye(3), "references_refused_stiffness", "above the bound 20000 1/s\\^2"),
        (np.array([[100.0, 50.0, 0.0], [0.0, 100.0, 0.0], [0.0, 0.0, 100.0]]), D_TRACK,
         "references_refused_stiffness", "stiffness is not symmetric"),
        (-100.0 * np.eye(3), D_TRACK, "references_refused_stiffness", "not positive semi-definite"),
        (K_TRACK, np.diag([20.0, 20.0, -1.0]), "references_refused_damping", "damping is not positive semi-definite"),
        (K_TRACK, 1e4 * np.eye(3), "references_refused_damping", "damping of the translational coordinates"),
    ],
    ids=["1e308", "asymmetric", "negative", "negative-damping", "damping-too-large"],
)
def test_dangerous_gains_are_refused_and_the_arm_holds_finite(start_arm, stiffness, damping, counter, match):
    arm = start_arm(state_rate_hz=500.0)
    target = arm.first_state.pose + np.array([0.05, 0.0, 0.0])
    stream = ReferenceStream(arm, target, stiffness, damping)
    try:
        refused = arm.states.wait_for(lambda s: s.status == StatusCode.REFERENCE_REFUSED, "status REFERENCE_REFUSED")
        states = arm.states.collect(0.3)
    finally:
        stream.stop()
    assert _search(match, refused.status_text), refused.status_text
    assert refused.status_text.startswith("holding: reference seq ")
    counters = arm.health().counters
    assert counters[counter] >= 1 and counters["references_accepted"] == counters["references_applied"] == 0
    assert counters["references_rejected"] == counters[counter] and counters["refused_ticks"] > 0
    states = [*arm.states.since(0)]
    assert _all_finite_states(states)
    moved = max(float(np.linalg.norm(s.pose - arm.first_state.pose)) for s in states)
    assert moved < 1e-9, f"a refused reference moved the arm {moved} m"
    assert {s.status for s in states if s.seq > refused.seq} <= {StatusCode.REFERENCE_REFUSED}
    arm.stop()


def test_a_far_target_is_refused(start_arm):
    arm = start_arm(max_target_distance_m=0.2)
    far = arm.first_state.pose + np.array([0.0, 0.25, 0.0])  # 0.25 m away, the bound is 0.2 m
    stream = ReferenceStream(arm, far, K_TRACK, D_TRACK)
    try:
        refused = arm.states.wait_for(lambda s: s.status == StatusCode.REFERENCE_REFUSED, "status REFERENCE_REFUSED")
    finally:
        stream.stop()
    assert "target 0.250 m from the tool, further than max_target_distance_m = 0.2 m" in refused.status_text
    counters = arm.health().counters
    assert counters["references_refused_far"] >= 1 and counters["references_applied"] == 0
    assert max(float(np.linalg.norm(s.pose - arm.first_state.pose)) for s in arm.states.since(0)) < 1e-9
    arm.stop()


def test_a_step_that_would_be_non_finite_is_undone_and_the_arm_holds(start_arm):
    # Bounds as loose as floats allow: 1e308 gains pass the checks, K e overflows on a 2 m error (no ramp), and the
    # probe undoes the step.
    loose = {name: 1.7e308 for name in ("max_linear_stiffness", "max_angular_stiffness", "max_linear_damping",
                                        "max_angular_damping")}
    arm = start_arm(state_rate_hz=500.0, max_target_distance_m=10.0, **loose, **FAST_RESUME)
    far = arm.first_state.pose + np.array([2.0, 0.0, 0.0])
    target = arm.first_state.pose + np.array([0.05, 0.0, 0.0])
    stream = ReferenceStream(arm, far, 1e308 * np.eye(3), 1e308 * np.eye(3))
    try:
        undone = arm.states.wait_for(lambda s: "gave a non-finite step" in s.status_text, "an undone step")
        later = arm.states.collect(0.3)
    finally:
        stream.stop()
    assert undone.status == StatusCode.REFERENCE_REFUSED
    counters = arm.health().counters
    assert counters["steps_undone"] >= 1 and counters["references_rejected"] == 0
    states = [*arm.states.since(0)]
    assert _all_finite_states(states) and later
    # Each new reference gets one finite (clipped) step on its way before the overflowing one is undone: a few
    # 50 N ticks of 1 ms, 0.05 mm each, per reference timeout.
    assert max(float(np.linalg.norm(s.pose - arm.first_state.pose)) for s in states) < 2e-3

    # A sane reference afterwards is tracked again (after the hold, at the resume speed).
    stream = ReferenceStream(arm, target, K_TRACK, D_TRACK)
    try:
        arm.states.wait_for(lambda s: planar_error(s, target)[0] < 1e-3, "tracking a sane reference again")
    finally:
        stream.stop()
    arm.stop()


def test_a_reference_stream_that_jumps_is_approached_at_the_resume_speed_and_small_steps_are_followed(start_arm):
    # No freeze: the stream goes on and its reference jumps 0.1 m at once (a fusion leaving its own hold, whose
    # references sat at the tool). Then the reference moves 1 mm per reference (an operator at 0.2 m/s): followed
    # without the ramp.
    resume_speed = 0.05  # m/s, the default
    arm = start_arm(state_rate_hz=500.0)
    start = arm.first_state.pose.copy()
    stream = ReferenceStream(arm, start, K_TRACK, D_TRACK)
    try:
        arm.states.wait_for(lambda s: s.status == StatusCode.NO_WARNING and "resuming" not in s.status_text,
                            "tracking, off the start-up ramp")
        first_index = len(arm.states)
        target = start + np.array([0.1, 0.0, 0.0])
        stream.reference.pose[:] = target
        arm.states.wait_for(lambda s: planar_error(s, target)[0] < 1e-3, "the probe at the new reference", 10.0)
        states = arm.states.since(first_index)
        reported = max(float(np.linalg.norm(s.velocity[:2])) for s in states)
        assert reported <= resume_speed * 1.001, f"the arm reported {reported:.4f} m/s after the jump"
        jumps = arm.health().counters["reference_jumps"]
        assert jumps >= 1
        for _ in range(100):  # 0.2 m/s in 1 mm steps at the stream's 200 Hz
            stream.reference.pose[0] += 1e-3
            time.sleep(0.005)
        goal = stream.reference.pose.copy()
        arm.states.wait_for(lambda s: planar_error(s, goal)[0] < 2e-3, "the probe following the steps", 10.0)
        assert arm.health().counters["reference_jumps"] == jumps, "small steps of the reference were ramped"
    finally:
        stream.stop()
    arm.stop()


def test_a_jump_is_approached_from_where_the_tool_is_not_from_a_target_it_lags(start_arm):
    # A soft reference 4 cm away: the start-up ramp brings the tracked pose there in 0.8 s, the tool stays far behind
    # (K = 0.05 1/s^2). Then the reference jumps 2 cm further with stiff gains (a fusion leaving a soft hold): the
    # tool is approached at the resume speed from where it is, not snapped to the lagged target.
    resume_speed = 0.05  # m/s, the default
    arm = start_arm(state_rate_hz=500.0)
    start = arm.first_state.pose.copy()
    stream = ReferenceStream(arm, start + np.array([0.04, 0.0, 0.0]), 0.05 * np.eye(3), 0.5 * np.eye(3))
    try:
        arm.states.wait_for(lambda s: s.status == StatusCode.NO_WARNING and "resuming" not in s.status_text,
                            "tracking, off the start-up ramp", 10.0)
        lag = planar_error(arm.states.latest(), stream.reference.pose)[0]
        assert lag > 0.02, f"the soft reference should leave the tool behind, lag {lag:.4f} m"
        first_index = len(arm.states)
        target = start + np.array([0.06, 0.0, 0.0])
        stream.reference.stiffness[:], stream.reference.damping[:] = K_TRACK, D_TRACK
        stream.reference.pose[:] = target
        arm.states.wait_for(lambda s: planar_error(s, target)[0] < 1e-3, "the probe at the new reference", 10.0)
        reported = max(float(np.linalg.norm(s.velocity[:2])) for s in arm.states.since(first_index))
        assert reported <= 1.2 * resume_speed, f"the arm reported {reported:.4f} m/s after the jump"
        assert arm.health().counters["reference_jumps"] >= 1
    finally:
        stream.stop()
    arm.stop()


def test_the_resume_ramp_ends_on_a_reference_that_moves_faster_than_the_resume_speed(start_arm):
    # After a freeze the stream comes back 0.03 m away and moving at 0.1 m/s, twice the resume speed: the ramp
    # carries its pose along with the reference and closes only the offset, so it ends (a ramp that chased the
    # moving reference at the resume speed would never catch it).
    arm = start_arm(state_rate_hz=500.0)
    start = arm.first_state.pose.copy()
    stream = ReferenceStream(arm, start, K_TRACK, D_TRACK)
    arm.states.wait_for(lambda s: s.status == StatusCode.NO_WARNING, "tracking")
    stream.stop()
    arm.states.wait_for(lambda s: s.status == StatusCode.STALE_REFERENCE, "holding after the freeze")
    moving = start + np.array([0.03, 0.0, 0.0])
    stream = ReferenceStream(arm, moving, K_TRACK, D_TRACK)
    try:
        arm.states.wait_for(lambda s: "resuming" in s.status_text, "the resume ramp")
        t0 = time.monotonic()
        ended = None
        y0 = float(moving[1])
        while time.monotonic() - t0 < 3.0:
            stream.reference.pose[1] = y0 + 0.1 * (time.monotonic() - t0)
            state = arm.states.latest()
            if state is not None and state.status == StatusCode.NO_WARNING and "resuming" not in state.status_text:
                ended = time.monotonic() - t0
                break
            time.sleep(0.005)
    finally:
        stream.stop()
    assert ended is not None, "the ramp never ended on a reference moving at 0.1 m/s"
    arm.stop()


def test_a_jump_of_the_reference_during_the_resume_ramp_is_approached_not_carried(start_arm):
    # After a freeze the stream comes back 3 cm away (the ramp begins), then jumps 5 cm further mid-ramp, as a fusion
    # that holds again and resumes would: the ramp carries the reference's own motion, not a jump.
    resume_speed = 0.05  # m/s, the default
    arm = start_arm(state_rate_hz=500.0)
    start = arm.first_state.pose.copy()
    stream = ReferenceStream(arm, start, K_TRACK, D_TRACK)
    arm.states.wait_for(lambda s: s.status == StatusCode.NO_WARNING, "tracking")
    stream.stop()
    arm.states.wait_for(lambda s: s.status == StatusCode.STALE_REFERENCE, "holding after the freeze")
    stream = ReferenceStream(arm, start + np.array([0.03, 0.0, 0.0]), K_TRACK, D_TRACK)
    try:
        arm.states.wait_for(lambda s: "resuming" in s.status_text, "the resume ramp")
        first_index = len(arm.states)
        target = start + np.array([0.08, 0.0, 0.0])
        stream.reference.pose[:] = target
        arm.states.wait_for(lambda s: planar_error(s, target)[0] < 1e-3, "the probe at the new reference", 10.0)
        reported = max(float(np.linalg.norm(s.velocity[:2])) for s in arm.states.since(first_index))
        assert reported <= 1.2 * resume_speed, f"the arm reported {reported:.4f} m/s after the jump"
    finally:
        stream.stop()
    arm.stop()


def test_resume_after_a_freeze_of_the_reference_stream_is_speed_bounded(start_arm):
    # The stream freezes (the arm holds), then comes back 0.1 m further, as when the operator moved meanwhile.
    # Without the ramp the stiff gains would race there (K e = 100 * 0.1 m/s^2: about 0.5 m/s within 0.1 s).
    resume_speed = 0.05  # m/s, the default
    arm = start_arm(state_rate_hz=500.0)
    start = arm.first_state.pose.copy()
    stream = ReferenceStream(arm, start, K_TRACK, D_TRACK)
    arm.states.wait_for(lambda s: s.status == StatusCode.NO_WARNING, "tracking")
    stream.stop()
    arm.states.wait_for(lambda s: s.status == StatusCode.STALE_REFERENCE, "holding after the freeze")
    arm.states.collect(0.3)
    target = start + np.array([0.1, 0.0, 0.0])
    stream = ReferenceStream(arm, target, K_TRACK, D_TRACK)
    first_index = len(arm.states)
    try:
        ramping = arm.states.wait_for(lambda s: "resuming at 0.05 m/s" in s.status_text, "the resume ramp")
        arm.states.wait_for(lambda s: planar_error(s, target)[0] < 1e-3, "the probe at the new reference", 10.0)
    finally:
        stream.stop()
    assert ramping.status == StatusCode.NO_WARNING
    states = [s for s in arm.states.since(first_index)]
    # The speed from the published poses and their time stamps, over windows of >= 50 ms (a loop that woke late
    # publishes once after several ticks: single pairs of states jitter), and the arm's own reported velocity.
    speeds = []
    j = 0
    for b in states:
        while j < len(states) and b.stamp_ns - states[j].stamp_ns >= 50_000_000:
            j += 1
        if j > 0:
            a = states[j - 1]
            speeds.append(float(np.linalg.norm(b.pose[:2] - a.pose[:2])) / ((b.stamp_ns - a.stamp_ns) * 1e-9))
    fastest = max(speeds)
    assert fastest <= resume_speed * 1.15, f"resumed at {fastest:.3f} m/s, the bound is {resume_speed} m/s"
    assert fastest > 0.5 * resume_speed  # it did move at about the ramp's speed
    reported = max(float(np.linalg.norm(s.velocity[:2])) for s in states)
    assert reported <= resume_speed * 1.001, f"the arm reported {reported:.4f} m/s"
    assert arm.health().counters["ramp_ticks"] > 0
    print(f"resume speed {fastest * 1e3:.1f} mm/s (bound {resume_speed * 1e3:.0f} mm/s)")
    arm.stop()
