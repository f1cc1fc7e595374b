"""assistance-fusion, run for real (``main`` in a thread, or ``python -m`` in a subprocess) over real Zenoh.

The test plays the other peers: it publishes operator commands, arm states, task frames and model announcements
from a feeder thread, and subscribes to the references and statuses the service publishes. Expected gains come
from scipy's discrete Riccati solver; the assisted references are checked against the paper's behaviour
(perpendicular to the line near it, the operator's angle far from it) and against a direct in-test
``assist_tick`` on the same inputs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import os
import re
import signal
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
import scipy.linalg
import zenoh
from conftest import poll_until

from teleassist.assist import AssistConfig, AssistData, AssistModel, assist_tick
from teleassist.keys import Keys
from teleassist.messages import (
    ActiveModel,
    ArmState,
    FusionStatus,
    Health,
    Message,
    MessageError,
    OperatorCommand,
    Reference,
    StatusCode,
    TaskFrames,
)
from teleassist.model_file import TaskModel, task_model_from_json, task_model_to_json
from teleassist.spaces import PLANAR, wrap_angle
from teleassist.tpgmm import TPGMM
from teleassist.transport import (
    Counters,
    LatestSlot,
    ZenohOptions,
    publisher_latest,
    publisher_reliable,
    query_latest,
    wait_for_subscribers,
)
from teleassist_services.assistance_fusion import SERVICE, Config, main
from teleassist_services.assistance_fusion.__main__ import parse_args
from teleassist_services.assistance_fusion.model_source import ActiveRecord, check_announcement, check_document
from teleassist_services.assistance_fusion.service import LOOP_COUNTERS, MAX_LAG_PERIODS, WAKE_BURST, FusionLoop
from teleassist_services.assistance_fusion.state import (
    ModelHandover,
    ModelUpdate,
    RateBound,
    RejectLog,
    WakingSlot,
    load_model,
    state_jump,
)
from teleassist_services.model_training.config import Config as TrainingConfig
from teleassist_services.model_training.config import Settings as TrainingSettings
from teleassist_services.model_training.service import main as training_main

WAIT_S = 30.0  # bound of every wait; a healthy run needs a fraction of it
# Bound of the wait for the service's start-up, which loads the compiled kernels from numba's disk cache; after a
# change of the library the cache is stale and they compile again, which takes tens of seconds on a busy machine.
START_WAIT_S = 180.0
RATE_HZ = 500.0  # service tick rate in these tests
FEED_PERIOD_S = 0.01  # period of the test's command / state / frames streams
DT_S, CONTROL_COST, MIN_VARIANCE = 1e-3, 1e-2, 1e-5
LINE_POSE = np.array([0.2, -0.1, 0.4])  # the "line" task frame in the world: x, y (m), angle (rad)
REPO = Path(__file__).resolve().parents[2]
TOKEN = "fusion-test-token-4f1c9a7e2b"  # model-training's API token in these tests
AUTH = {"Authorization": f"Bearer {TOKEN}"}


# ---------------------------------------------------------------------------------------------------------------
# Independent references
# ---------------------------------------------------------------------------------------------------------------


def dlqr_gains(variance: float) -> tuple[float, float]:
    """kp, kd of the unit-mass double integrator at DT_S with Q = diag(1 / variance, 0), R = CONTROL_COST (scipy)."""
    A = np.array([[1.0, DT_S], [0.0, 1.0]])
    B = np.array([[0.5 * DT_S**2], [DT_S]])
    Q = np.diag([1.0 / variance, 0.0])
    R = np.array([[CONTROL_COST]])
    X = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A)
    return float(K[0, 0]), float(K[0, 1])


def diagonal_gains(variances: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    gains = [dlqr_gains(v) for v in variances]
    return np.diag([g[0] for g in gains]), np.diag([g[1] for g in gains])


def to_world(local: tuple[float, float, float]) -> np.ndarray:
    """A planar state given in the line frame, in the world frame (eq. 1 inverted)."""
    c, s = math.cos(LINE_POSE[2]), math.sin(LINE_POSE[2])
    x, y, a = local
    return np.array([LINE_POSE[0] + c * x - s * y, LINE_POSE[1] + s * x + c * y, wrap_angle(LINE_POSE[2] + a)])


# ---------------------------------------------------------------------------------------------------------------
# A task model: fitted on synthetic planar data, serialised as a model file
# ---------------------------------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def line_model() -> tuple[TaskModel, bytes]:
    """Near the line (y in [0, 0.1]) the angle is -pi/2 +- 0.02 rad; far from it (y in [0.4, 0.8]) it is anything."""
    rng = np.random.default_rng(0)
    n = 300
    near = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(0.0, 0.1, n), -np.pi / 2 + rng.normal(0, 0.02, n)])
    far = np.column_stack([rng.uniform(-0.3, 0.3, n), rng.uniform(0.4, 0.8, n), -np.pi / 2 + rng.uniform(-1, 1, n)])
    X = np.concatenate([near, far])[None]  # (n_frames=1, n_samples, 3), in the line frame
    gmm = TPGMM(PLANAR, n_components=2, random_state=0).fit(X)
    near_component = int(np.argmin(gmm.means_[0, :, 1]))
    assert gmm.covariances_[0, near_component, 2, 2] < 1e-3, "EM should find the near-line component"
    task = TaskModel(
        model_id="line-scan", version=3, space=PLANAR, frame_names=("line",), input_parts=("position",),
        output_parts=("angle",), weights=gmm.weights_, means=gmm.means_, covariances=gmm.covariances_,
        training={"n_samples": 2 * n, "source": "synthetic"},
    )
    return task, task_model_to_json(task)


def announcement(task: TaskModel, document: bytes) -> ActiveModel:
    return ActiveModel.from_document(task.model_id, task.version, document)


# ---------------------------------------------------------------------------------------------------------------
# The test's peers
# ---------------------------------------------------------------------------------------------------------------


class Collector:
    """Decodes every message on a key into a list (Zenoh callback thread)."""

    def __init__(self, session: zenoh.Session, key: str, message_cls: type[Message]) -> None:
        self.message_cls = message_cls
        self._lock = threading.Lock()
        self.items: list[Any] = []
        self.n_bad = 0
        self._subscriber = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            message = self.message_cls.decode(sample.payload.to_bytes())
        except MessageError:
            self.n_bad += 1
            return
        with self._lock:
            self.items.append(message)

    def __len__(self) -> int:
        with self._lock:
            return len(self.items)

    def since(self, start: int) -> list[Any]:
        with self._lock:
            return self.items[start:]

    def wait_for(self, predicate: Callable[[Any], bool], what: str, start: int = 0, timeout_s: float = WAIT_S) -> Any:
        """The first message from index ``start`` on that satisfies ``predicate``."""
        checked = [start]

        def find() -> Any:
            items = self.since(checked[0])
            for item in items:
                if predicate(item):
                    return item
            checked[0] += len(items)
            return None

        return poll_until(find, timeout_s, what)


class Feeder:
    """Publishes the current operator command, arm state and task frames every FEED_PERIOD_S, like the peers."""

    STREAMS = ("command", "state", "frames")

    def __init__(self, session: zenoh.Session, keys: Keys) -> None:
        self._publishers = {
            "command": publisher_latest(session, keys.operator_command),
            "state": publisher_latest(session, keys.arm_state),
            "frames": publisher_latest(session, keys.task_frames),
        }
        self._lock = threading.Lock()
        self._current: dict[str, Message | None] = dict.fromkeys(self.STREAMS)
        self._next_seq = dict.fromkeys(self.STREAMS, 0)
        self.sent: dict[str, dict[int, Message]] = {name: {} for name in self.STREAMS}
        self.stamp_offset_ns = 0  # added to the commands' stamp_ns: a command stamped in the past or the future
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="test-feeder", daemon=True)
        self._thread.start()

    def set(self, stream: str, template: Message | None) -> int:
        """Publish ``template`` (None: stop the stream) from now on; returns the seq of its first message."""
        with self._lock:
            self._current[stream] = template
            return self._next_seq[stream]

    def last_seq(self, stream: str) -> int:
        with self._lock:
            return self._next_seq[stream] - 1

    def _run(self) -> None:
        next_t = time.monotonic()
        while not self._stop.is_set():
            with self._lock:
                for stream, template in self._current.items():
                    if template is None:
                        continue
                    seq = self._next_seq[stream]
                    offset = self.stamp_offset_ns if stream == "command" else 0
                    message = dataclasses.replace(template, seq=seq, stamp_ns=time.time_ns() + offset)
                    self._publishers[stream].put(message.encode())
                    self.sent[stream][seq] = message
                    self._next_seq[stream] = seq + 1
            next_t += FEED_PERIOD_S
            time.sleep(max(0.0, next_t - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)


@dataclasses.dataclass
class Harness:
    session: zenoh.Session
    keys: Keys
    config: Config
    feeder: Feeder
    references: Collector
    statuses: Collector
    training: Training | None = None

    def status(self, predicate: Callable[[FusionStatus], bool], what: str) -> FusionStatus:
        return self.statuses.wait_for(predicate, what, start=max(0, len(self.statuses) - 1))

    def reference(self, predicate: Callable[[Reference], bool], what: str) -> Reference:
        return self.references.wait_for(predicate, what, start=len(self.references))

    def health(self) -> Health:
        health = query_latest(self.session, self.keys.health(SERVICE), Health, timeout_s=2.0)
        assert health is not None, "the service's health queryable did not answer"
        return health


class Training:
    """model-training, run for real (``main`` in a thread: REST on uvicorn, announcements on Zenoh)."""

    def __init__(self, root: Path, port: int, zenoh_port: int, namespace: str, models: dict[tuple[str, int], bytes],
                 active: str | None) -> None:
        models_dir = root / "models"
        for (model_id, version), document in models.items():
            (models_dir / model_id).mkdir(parents=True, exist_ok=True)
            (models_dir / model_id / f"v{version}.json").write_bytes(document)
        models_dir.mkdir(parents=True, exist_ok=True)
        self.url = f"http://127.0.0.1:{port}"
        self.namespace = namespace
        settings = TrainingSettings(
            api_token=TOKEN, namespace=namespace, host="127.0.0.1", port=port, models_dir=models_dir,
            data_dir=root / "data", default_active_model=active,
        )
        zenoh_options = ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{zenoh_port}",), multicast_scouting=False)
        self._stop, self._result = threading.Event(), {}
        self._thread = threading.Thread(
            target=lambda: self._result.setdefault("exit_code", training_main(
                TrainingConfig(settings=settings, zenoh=zenoh_options), stop=self._stop)),
            name="model-training", daemon=True,
        )
        self._thread.start()
        poll_until(self._up, START_WAIT_S, "model-training's REST API")

    def _up(self) -> bool:
        try:
            return httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    def activate(self, model_id: str, version: int | None = None) -> None:
        response = httpx.put(f"{self.url}/api/v1/robots/{self.namespace}/active-model", headers=AUTH,
                             json={"model_id": model_id, "version": version}, timeout=10.0)
        assert response.status_code == 200, response.text

    def clear(self) -> None:
        response = httpx.delete(f"{self.url}/api/v1/robots/{self.namespace}/active-model", headers=AUTH, timeout=10.0)
        assert response.status_code == 204, response.text

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(15.0)
        assert not self._thread.is_alive(), "model-training did not stop within 15 s"
        assert self._result.get("exit_code") == 0


@pytest.fixture
def fusion(zenoh_session_factory, free_port_factory, tmp_path) -> Iterator[Callable[..., Harness]]:
    """``start(before=None, models=None, active=None, **config)``: a listening test session, model-training (when
    ``models``, ``{(model_id, version): document}``, is given; ``active``: its default active model) and the
    service, both connected to the session."""
    running: list[tuple[threading.Event, threading.Thread, Feeder, dict]] = []
    trainings: list[Training] = []

    def start(before: Callable[[zenoh.Session, Keys], None] | None = None,
              models: dict[tuple[str, int], bytes] | None = None, active: str | None = None,
              **overrides: Any) -> Harness:
        port = free_port_factory()
        session = zenoh_session_factory(listen=[port])
        keys = Keys(f"fusion-{port}")
        if before is not None:
            before(session, keys)
        training = None
        if models is not None:
            training = Training(tmp_path / f"training-{port}", free_port_factory(), port, keys.namespace, models,
                                active)
            trainings.append(training)
        # The feeder teleports the arm state between poses on purpose: the jump bound is lifted unless a test sets it.
        # The tests compare each reference with the command it names: commands are used as they arrive (no
        # interpolation), and judged by their arrival only (this process runs the service and its peers: on a loaded
        # machine a command can take 0.4 s to reach the service's callback), unless a test sets these.
        settings = dict(rate_hz=RATE_HZ, control_dt_s=DT_S, control_cost=CONTROL_COST, min_variance=MIN_VARIANCE,
                        state_jump_m=1e3, command_interval_max_s=0.0, max_command_age_s=60.0)
        if training is not None:
            settings.update(api_url=training.url, api_token=TOKEN)
        settings.update(overrides)
        config = Config(
            namespace=keys.namespace,
            zenoh=ZenohOptions(mode="peer", connect=(f"tcp/127.0.0.1:{port}",), multicast_scouting=False),
            **settings,
        )
        references = Collector(session, keys.reference, Reference)
        statuses = Collector(session, keys.fusion_status, FusionStatus)
        stop, result = threading.Event(), {}
        thread = threading.Thread(target=lambda: result.setdefault("exit_code", main(config, stop)), daemon=True)
        thread.start()
        feeder = Feeder(session, keys)
        running.append((stop, thread, feeder, result))
        statuses.wait_for(lambda s: True, "the service's first FusionStatus", timeout_s=START_WAIT_S)
        return Harness(session, keys, config, feeder, references, statuses, training)

    yield start
    for stop, thread, feeder, result in running:
        feeder.close()
        stop.set()
        thread.join(15.0)
        assert not thread.is_alive(), "the service did not stop within 15 s"
        assert result.get("exit_code") == 0
    for training in trainings:
        if training._thread.is_alive():
            training.stop()


def command(pose, variances=(1e-2, 1e-2, 1e-2), enabled: bool = True) -> OperatorCommand:
    return OperatorCommand("planar", np.array(pose, dtype=float), np.diag(variances), enabled=enabled, source="test")


def arm_state(pose, boot_id: str = "") -> ArmState:
    return ArmState("planar", np.array(pose, dtype=float), np.zeros(3), boot_id=boot_id)


def line_frames(names=("start", "line")) -> TaskFrames:
    poses = {"start": np.array([-0.5, 0.3, 0.0]), "line": LINE_POSE}
    return TaskFrames("planar", list(names), np.stack([poses[n] for n in names]))


# ---------------------------------------------------------------------------------------------------------------
# Tests
# ---------------------------------------------------------------------------------------------------------------


def test_without_a_model_the_command_goes_through_with_its_own_gains(fusion):
    h = fusion()
    variances = np.array([1e-2, 4e-2, 2.5e-3])
    h.feeder.set("state", arm_state([0.1, 0.2, 0.0]))
    first = h.feeder.set("command", command([0.3, -0.2, 1.0], variances))
    ref = h.reference(lambda r: r.command_seq >= first and r.state_seq >= 0, "a reference from the commands")

    sent = h.feeder.sent["command"][ref.command_seq]
    assert ref.status == StatusCode.NO_MODEL
    assert ref.space == "planar"
    np.testing.assert_array_equal(ref.pose, sent.pose)
    np.testing.assert_array_equal(ref.authority, np.zeros(3))
    kp, kd = diagonal_gains(variances)
    np.testing.assert_allclose(ref.stiffness, kp, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(ref.damping, kd, rtol=1e-6, atol=1e-9)
    assert (ref.model_id, ref.model_version) == ("", 0)
    assert ref.state_seq in h.feeder.sent["state"]
    status = h.status(lambda s: s.status == StatusCode.NO_MODEL, "status NO_MODEL")
    assert status.model_id == ""
    health = h.health()
    assert health.service == SERVICE and health.status == "ok", health

    # An arm in another state space: another arm, held as a discontinuity until the operator engages again; then
    # the command passes through, and the status says why.
    h.feeder.set("state", ArmState("pose", np.array([0, 0, 0, 1.0, 0, 0, 0]), np.zeros(6)))
    status = h.status(lambda s: s.status == StatusCode.STATE_DISCONTINUITY, "the discontinuity status")
    assert "state space changed from 'planar' to 'pose'" in status.status_text, status.status_text
    ref = h.reference(lambda r: r.status == StatusCode.STATE_DISCONTINUITY, "a hold in the arm's space")
    assert ref.space == "pose"
    np.testing.assert_array_equal(ref.pose, [0, 0, 0, 1.0, 0, 0, 0])
    first = h.feeder.set("command", command([0.3, -0.2, 1.0], variances, enabled=False))
    h.reference(lambda r: r.command_seq >= first and r.status == StatusCode.OPERATOR_PAUSED, "the release")
    h.feeder.set("command", command([0.3, -0.2, 1.0], variances))
    status = h.status(lambda s: "differs from the arm state space" in s.status_text, "the space mismatch status")
    assert status.status == StatusCode.NO_MODEL
    assert "'planar'" in status.status_text and "'pose'" in status.status_text


def test_stale_or_paused_command_holds_the_latched_pose(fusion):
    h = fusion()
    p0, p1, pc = [0.1, 0.2, 0.3], [0.15, 0.25, 0.35], [0.5, -0.5, -1.0]
    hold_kp, hold_kd = diagonal_gains(np.full(3, h.config.hold_variance))
    h.feeder.set("state", arm_state(p0))
    h.feeder.set("command", command(pc))
    h.reference(lambda r: r.status == StatusCode.NO_MODEL, "the passthrough reference")

    # The dead-man switch released: hold where the arm is, authority 0.
    h.feeder.set("command", command(pc, enabled=False))
    ref = h.reference(lambda r: r.status == StatusCode.OPERATOR_PAUSED, "an OPERATOR_PAUSED reference")
    np.testing.assert_array_equal(ref.pose, p0)
    np.testing.assert_allclose(ref.stiffness, hold_kp, rtol=1e-6)
    np.testing.assert_allclose(ref.damping, hold_kd, rtol=1e-6)
    np.testing.assert_array_equal(ref.authority, np.zeros(3))
    assert h.health().status == "ok"  # a pause is normal operation

    # Pressed again: the operator's command resumes.
    first = h.feeder.set("command", command(pc))
    ref = h.reference(lambda r: r.status == StatusCode.NO_MODEL and r.command_seq >= first, "resumed passthrough")
    np.testing.assert_array_equal(ref.pose, pc)

    # The commands stop: within the timeout (plus the ticks of a catch-up) the references switch to the hold.
    start = len(h.references)
    h.feeder.set("command", None)
    last = h.feeder.last_seq("command")
    held = h.reference(lambda r: r.status == StatusCode.STALE_COMMAND, "a STALE_COMMAND reference")
    np.testing.assert_array_equal(held.pose, p0)
    np.testing.assert_allclose(held.stiffness, hold_kp, rtol=1e-6)
    np.testing.assert_array_equal(held.authority, np.zeros(3))
    assert held.command_seq == last
    after_last = [r for r in h.references.since(start) if r.command_seq == last and r.status == StatusCode.NO_MODEL]
    # At most one per deadline tick of the timeout, and one per arm state arriving meanwhile (a new input of the
    # next tick), and those of a catch-up.
    n_states = math.ceil(h.config.command_timeout_s / FEED_PERIOD_S) + 1
    assert len(after_last) <= math.ceil(h.config.command_timeout_s * RATE_HZ) + n_states + MAX_LAG_PERIODS + 2

    # The arm moves while the command is stale: the reference stays at the latched pose.
    first_state = h.feeder.set("state", arm_state(p1))
    ref = h.reference(lambda r: r.state_seq >= first_state, "a hold reference from the moved arm state")
    assert ref.status == StatusCode.STALE_COMMAND
    np.testing.assert_array_equal(ref.pose, p0)
    health = h.health()
    assert health.status == "degraded" and "STALE_COMMAND" in health.detail, health

    # No arm state either: no reference at all, and the status says why.
    h.feeder.set("state", None)
    first = h.status(lambda s: s.status == StatusCode.STALE_STATE, "status STALE_STATE")
    n = len(h.statuses)
    later = h.statuses.wait_for(lambda s: s.status == StatusCode.STALE_STATE, "a second STALE_STATE status", n)
    assert later.counters["references"] == first.counters["references"]
    assert later.counters["stale_state_ticks"] > first.counters["stale_state_ticks"]

    # Everything back: the operator's command goes through again.
    h.feeder.set("state", arm_state(p1))
    first = h.feeder.set("command", command(pc))
    ref = h.reference(lambda r: r.status == StatusCode.NO_MODEL and r.command_seq >= first, "passthrough again")
    np.testing.assert_array_equal(ref.pose, pc)


def test_a_command_older_than_max_age_is_not_executed_as_fresh(fusion):
    """Commands arriving steadily (fresh by arrival, T_rx) but stamped 2 s in the past hold the arm (T_age);
    stamped in the future beyond the skew bound they hold it too; stamped now they go through."""
    h = fusion(max_command_age_s=0.5, clock_skew_s=0.05)
    p0, pc = [0.1, 0.2, 0.3], [0.5, -0.5, -1.0]
    h.feeder.set("state", arm_state(p0))
    h.feeder.stamp_offset_ns = -2_000_000_000
    first = h.feeder.set("command", command(pc))
    ref = h.reference(lambda r: r.command_seq >= first + 5, "references while the commands are 2 s late")
    assert ref.status == StatusCode.STALE_COMMAND
    np.testing.assert_array_equal(ref.pose, p0)  # held where the arm is, not at the late command
    np.testing.assert_array_equal(ref.authority, np.zeros(3))
    status = h.status(lambda s: s.counters.get("late_command_ticks", 0) > 0, "late_command_ticks counted")
    assert status.status == StatusCode.STALE_COMMAND
    assert "left its source up to 2.0" in status.status_text, status.status_text
    # the latency estimate: 2 s plus the few ms of the local path
    assert 2.0e6 <= status.counters["command_latency_us"] < 2.2e6, status.counters
    assert not [r for r in h.references.since(0) if r.command_seq >= first and r.status != StatusCode.STALE_COMMAND]

    h.feeder.stamp_offset_ns = 0  # the link recovered: the commands are fresh again
    resumed = h.feeder.last_seq("command") + 1
    ref = h.reference(lambda r: r.command_seq >= resumed and r.status == StatusCode.NO_MODEL, "the resume")
    np.testing.assert_array_equal(ref.pose, pc)

    h.feeder.stamp_offset_ns = 200_000_000  # the operator's clock 0.2 s ahead: the age cannot be trusted
    ahead = h.feeder.last_seq("command") + 1
    ref = h.reference(lambda r: r.command_seq >= ahead + 2, "references of commands stamped ahead")
    assert ref.status == StatusCode.STALE_COMMAND
    status = h.status(lambda s: s.counters.get("future_command_ticks", 0) > 0, "future_command_ticks counted")
    assert "ahead of this site's clock" in status.status_text, status.status_text


def test_commands_at_50_hz_are_interpolated_at_the_tick_rate(fusion):
    """A ramp of commands 20 ms apart: the references between them step by a fraction of a command's step, and
    move on the straight line between the commands (passthrough: the reference is the interpolated command)."""
    h = fusion(rate_hz=1000.0, command_interval_max_s=0.1)
    h.feeder.set("state", arm_state([0.0, 0.0, 0.0]))
    publisher = publisher_latest(h.session, h.keys.operator_command)
    step_m, period_s, n = 1e-3, 0.02, 60  # 5 cm/s along x
    start = len(h.references)
    next_t = time.monotonic()
    for k in range(n):
        publisher.put(OperatorCommand("planar", np.array([k * step_m, 0.0, 0.0]), np.diag([1e-2] * 3), seq=k,
                                      source="test").encode())
        next_t += period_s
        time.sleep(max(0.0, next_t - time.monotonic()))
    h.reference(lambda r: r.command_seq == n - 1 and r.pose[0] == (n - 1) * step_m, "the last command's knot")
    refs = [r for r in h.references.since(start) if r.status == StatusCode.NO_MODEL and r.command_seq >= 1]
    x = np.array([r.pose[0] for r in refs])
    np.testing.assert_array_equal(np.array([r.pose[1:] for r in refs]), 0.0)  # on the line between commands
    assert np.all(np.diff(x) >= -1e-12), "the interpolation went backwards"
    # Used as they arrive, every reference would be at a command; interpolated, they lie between commands too (at
    # 1 kHz about 19 in 20; on a loaded machine the loop may tick only a few times per command: the bounded step is
    # checked on a hand-driven clock, below).
    off_knots = np.abs(x / step_m - np.round(x / step_m)) > 1e-6
    assert np.count_nonzero(off_knots) >= n // 4, (np.count_nonzero(off_knots), x.size)
    publisher.undeclare()


def test_interpolation_and_age_on_a_hand_driven_clock():
    """The loop itself (no network), at 1 kHz on a hand-driven clock, commands 20 ms apart (50 Hz) in
    passthrough: the references step by a twentieth of a command's step and pass exactly through every command; a
    command stamped 2 s before this site's clock holds, with its age in the status."""
    config = Config(rate_hz=1000.0, command_interval_max_s=0.1, max_command_age_s=0.5, clock_skew_s=0.01)
    t = [100.0]
    wall0_ns = 1_800_000_000_000_000_000  # this site's wall clock at t = 0

    def clock() -> float:
        return t[0]

    def wall_clock() -> int:
        return wall0_ns + round(t[0] * 1e9)

    commands, states, frames = (LatestSlot(cls, clock=clock) for cls in (OperatorCommand, ArmState, TaskFrames))
    references: list[Reference] = []
    loop = FusionLoop(config, commands, states, frames, ModelHandover(), RejectLog(), Counters(LOOP_COUNTERS),
                      lambda payload: references.append(Reference.decode(payload)), lambda payload: None,
                      clock=clock, wall_clock=wall_clock)
    rng = np.random.default_rng(3)
    n, latency_s = 10, 0.3
    poses = np.cumsum(rng.uniform(-0.01, 0.01, (n, 3)), axis=0)
    knots = []
    for k in range(n):
        t_k = 100.0 + 0.02 * k
        t[0] = t_k
        states.offer(dataclasses.replace(arm_state([0.0, 0.0, 0.0]), seq=k).encode())
        stamp_ns = wall_clock() - round(latency_s * 1e9)  # made 0.3 s ago at the operator site, same clock
        commands.offer(dataclasses.replace(command(poses[k]), seq=k, stamp_ns=stamp_ns).encode())
        for i in range(20):
            t[0] = t_k + i * 1e-3
            loop.tick(t[0])
        t[0] = t_k + 0.02
        loop.tick(t[0])  # the knot: just before the next command
        knots.append(references[-1].pose)
    assert all(r.status == StatusCode.NO_MODEL for r in references)
    np.testing.assert_array_equal(knots, poses)
    x = np.array([r.pose for r in references])
    steps = np.abs(np.diff(x, axis=0))
    assert np.all(steps <= np.abs(np.diff(poses, axis=0)).max(axis=0) / 20 + 1e-12)
    counts = loop.counter_snapshot()
    assert abs(counts["command_latency_us"] - 300_000) <= 1, counts

    # Stamped 2 s ago: held at the arm, with the age in the status (2 s + 5 ms in the slot + 10 ms of skew bound).
    t[0] += 0.005
    commands.offer(dataclasses.replace(command(poses[-1]), seq=n, stamp_ns=wall_clock() - 2_000_000_000).encode())
    t[0] += 0.005
    loop.tick(t[0])
    assert references[-1].status == StatusCode.STALE_COMMAND
    np.testing.assert_array_equal(references[-1].pose, [0.0, 0.0, 0.0])
    code, text = loop.display_status(t[0])
    assert code == StatusCode.STALE_COMMAND
    assert "left its source up to 2.015 s ago (max_command_age_s 0.5 s" in text, text
    assert loop.counter_snapshot()["late_command_ticks"] == 1


def test_a_model_assists_near_the_line_and_the_operator_leads_far_from_it(fusion, line_model):
    task, document = line_model
    h = fusion(models={(task.model_id, task.version): document})
    h.training.activate(task.model_id)  # model-training announces it; the fusion fetches it over REST
    h.status(lambda s: s.model_id == task.model_id, "the model to become active")

    reference_model = AssistModel.build(
        task_model_from_json(document), AssistConfig(dt_s=DT_S, control_cost=CONTROL_COST, min_variance=MIN_VARIANCE)
    )
    perpendicular = wrap_angle(-np.pi / 2 + LINE_POSE[2])
    h.feeder.set("frames", line_frames(("start", "line")))  # the model's frame is second: it must be picked by name
    h.feeder.set("state", arm_state(to_world((0.0, 0.05, 0.0))))
    h.feeder.set("command", command(to_world((0.0, 0.05, 0.0))))
    h.reference(lambda r: r.status == StatusCode.NO_WARNING, "a first assisted reference")
    for name, local_y in (("near", 0.05), ("far", 0.6)):
        state_pose = to_world((0.05, local_y, 0.0))
        operator_pose = state_pose.copy()
        operator_pose[2] = wrap_angle(perpendicular + 0.8)  # the operator points 0.8 rad off the perpendicular
        first_state = h.feeder.set("state", arm_state(state_pose))
        first = h.feeder.set("command", command(operator_pose))
        ref = h.reference(
            lambda r, c=first, s=first_state: r.command_seq >= c and r.state_seq >= s,
            f"a reference {name} the line",
        )
        assert ref.status == StatusCode.NO_WARNING, name
        assert (ref.model_id, ref.model_version) == (task.model_id, task.version)
        np.testing.assert_array_equal(ref.pose[:2], operator_pose[:2])  # the position follows the operator
        np.testing.assert_array_equal(ref.authority[:2], [0.0, 0.0])
        if name == "near":
            assert abs(wrap_angle(ref.pose[2] - perpendicular)) < 0.1, ref.pose
            assert ref.authority[2] > 0.9, ref.authority
        else:
            assert abs(wrap_angle(ref.pose[2] - operator_pose[2])) < 0.1, ref.pose
            assert ref.authority[2] < 0.1, ref.authority

        # The same numbers as a direct tick on the inputs the reference names.
        sent_command = h.feeder.sent["command"][ref.command_seq]
        sent_state = h.feeder.sent["state"][ref.state_seq]
        data = AssistData.for_model(reference_model)
        assist_tick(reference_model, data, LINE_POSE[None, :], sent_state.pose, sent_command.pose,
                    sent_command.covariance)
        np.testing.assert_allclose(ref.pose, data.reference, rtol=0, atol=1e-9)
        np.testing.assert_allclose(ref.stiffness, data.stiffness, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ref.damping, data.damping, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(ref.authority, data.authority, rtol=0, atol=1e-9)

    # The model's frame disappears from TaskFrames: passthrough, and the status names the frame.
    h.feeder.set("frames", line_frames(("start",)))
    status = h.status(lambda s: s.status == StatusCode.MODEL_ERROR, "status MODEL_ERROR for the missing frame")
    assert "'line'" in status.status_text and "missing" in status.status_text
    ref = h.reference(lambda r: r.status == StatusCode.MODEL_ERROR, "a MODEL_ERROR reference")
    np.testing.assert_array_equal(ref.pose, h.feeder.sent["command"][ref.command_seq].pose)
    np.testing.assert_array_equal(ref.authority, np.zeros(3))
    assert ref.model_id == ""

    # A forged "no active model" announcement changes nothing: model-training says line-scan is active.
    models = publisher_reliable(h.session, h.keys.active_model)
    assert wait_for_subscribers(models), "the service's ActiveModel subscriber did not match"
    cleared = h.status(lambda s: True, "a status").counters["models_cleared"]  # at start-up: none active yet
    models.put(ActiveModel().encode())
    status = h.status(lambda s: s.counters["models_unverified"] == 1, "the forged clearing to be refused")
    assert (status.model_id, status.counters["models_cleared"]) == (task.model_id, cleared)

    # Cleared in model-training: no active model any more.
    h.training.clear()
    status = h.status(lambda s: s.model_id == "" and s.status == StatusCode.NO_MODEL, "the model to be cleared")
    assert status.counters["models_cleared"] == cleared + 1
    assert status.counters["models_loaded"] == 1


def crafted(task: TaskModel) -> bytes:
    """The same model id and version as ``task``, with the angle of every component turned by 1 rad: a valid model
    file (its own sha256 matches) that model-training never stored."""
    means = task.means.copy()
    means[..., 2] += 1.0
    return task_model_to_json(dataclasses.replace(task, means=means))


def test_forged_announcements_and_bad_commands_are_counted_and_the_model_stays(fusion, line_model):
    task, document = line_model
    other = dataclasses.replace(task, version=4)
    h = fusion(models={(task.model_id, 3): document, (task.model_id, 4): task_model_to_json(other)},
               active=task.model_id, model_error_display_s=60.0)
    h.training.activate(task.model_id, 3)
    h.status(lambda s: (s.model_id, s.model_version) == (task.model_id, 3), "line-scan v3 to become active")
    h.feeder.set("frames", line_frames())
    h.feeder.set("state", arm_state(to_world((0.0, 0.05, 0.0))))
    h.feeder.set("command", command(to_world((0.0, 0.05, 0.0))))
    h.reference(lambda r: r.status == StatusCode.NO_WARNING, "an assisted reference")
    loaded_before = h.status(lambda s: True, "a status").counters["models_loaded"]

    models = publisher_reliable(h.session, h.keys.active_model)
    assert wait_for_subscribers(models), "the service's ActiveModel subscriber did not match"
    forged = crafted(task)
    forgeries = [  # one at a time: the loader keeps only the newest announcement it has not started on
        (ActiveModel.from_document(task.model_id, 3, forged).encode(), "models_unverified", 1, "a crafted model"),
        (ActiveModel(task.model_id, 3, "0" * 64).encode(), "models_unverified", 2, "a digest REST does not serve"),
        (announcement(other, task_model_to_json(other)).encode(), "models_unverified", 3, "a stored, inactive one"),
        (b"\x00 not msgpack", "models_rejected", 4, "an undecodable announcement"),
    ]
    for payload, counter, n, what in forgeries:
        models.put(payload)
        status = h.status(lambda s, c=counter, n=n: s.counters[c] == n, f"{what} to be refused")
        assert (status.model_id, status.model_version) == (task.model_id, 3), what
    assert status.status == StatusCode.MODEL_ERROR and status.counters["models_loaded"] == loaded_before
    assert status.counters["models_digest_mismatch"] == status.counters["models_fetch_failed"] == 0
    ref = h.reference(lambda r: True, "a reference after the forgeries")
    assert (ref.status, ref.model_id, ref.model_version) == (StatusCode.NO_WARNING, task.model_id, 3)
    # The reference is line-scan v3's, not the crafted model's: a direct tick on the inputs it names.
    reference_model = AssistModel.build(task, AssistConfig(dt_s=DT_S, control_cost=CONTROL_COST,
                                                           min_variance=MIN_VARIANCE))
    data = AssistData.for_model(reference_model)
    sent_command, sent_state = h.feeder.sent["command"][ref.command_seq], h.feeder.sent["state"][ref.state_seq]
    assist_tick(reference_model, data, LINE_POSE[None, :], sent_state.pose, sent_command.pose,
                sent_command.covariance)
    np.testing.assert_allclose(ref.pose, data.reference, rtol=0, atol=1e-9)

    garbage = publisher_reliable(h.session, h.keys.operator_command)
    garbage.put(b"\xc1")  # never valid msgpack
    garbage.put(Reference("planar", np.zeros(3), np.eye(3), np.eye(3), np.zeros(3)).encode())  # the wrong message
    big = OperatorCommand("euclidean-1", np.zeros(1), np.eye(1)).encode()  # then a space larger than any model's,
    garbage.put(big.replace(b"\xabeuclidean-1", b"\xadeuclidean-100"))  # by hand: encode refuses it too
    late = dataclasses.replace(command([0.9, 0.9, 0.0]), seq=h.feeder.last_seq("command") - 3)  # out of order
    garbage.put(late.encode())
    h.status(lambda s: s.counters["commands_rejected"] == 3, "three rejected commands")
    h.status(lambda s: s.counters["commands_out_of_order"] == 1, "one out-of-order command")
    before = h.status(lambda s: True, "a status").counters["ticks"]
    ref = h.reference(lambda r: r.status == StatusCode.NO_WARNING, "an assisted reference after the garbage")
    assert ref.model_id == task.model_id
    assert not any(r.pose[0] == 0.9 for r in h.references.since(0)), "the out-of-order command was used"
    health = h.health()
    assert health.counters["commands_rejected"] == 3 and health.counters["models_rejected"] == 4, health.counters
    assert health.counters["ticks"] > before and health.counters["tick_errors"] == 0
    assert health.status == "degraded" and "MODEL_ERROR" in health.detail, health

    # model-training gone: a genuine-looking announcement of v4 cannot be fetched; v3 stays, the failure shows.
    h.training.stop()
    models.put(announcement(other, task_model_to_json(other)).encode())
    status = h.status(lambda s: s.counters["models_fetch_failed"] >= 1, "the failed request to be counted")
    assert (status.model_id, status.model_version, status.status) == (task.model_id, 3, StatusCode.MODEL_ERROR)
    assert "could not check" in status.status_text and TOKEN not in status.status_text, status.status_text
    ref = h.reference(lambda r: True, "a reference without model-training")
    assert (ref.status, ref.model_id, ref.model_version) == (StatusCode.NO_WARNING, task.model_id, 3)


def test_the_announcement_checks_are_exact(line_model):
    task, document = line_model
    digest = hashlib.sha256(document).hexdigest()
    active = ActiveRecord(task.model_id, task.version, digest)
    assert check_announcement(announcement(task, document), active) is None
    assert check_announcement(ActiveModel(task.model_id, task.version, digest.upper()), active) is None
    for forged in (ActiveModel(task.model_id, task.version + 1, digest), ActiveModel("other", task.version, digest),
                   ActiveModel(task.model_id, task.version, "0" * 64), ActiveModel()):
        assert "is not model-training's active model (line-scan v3)" in check_announcement(forged, active)
    assert check_announcement(ActiveModel(), ActiveRecord()) is None
    assert check_document(document, digest) is None
    assert "digest mismatch" in check_document(crafted(task), digest)


def test_recovers_the_active_model_from_model_training_at_start_up(fusion, line_model):
    task, document = line_model
    h = fusion(models={(task.model_id, task.version): document}, active=task.model_id, model_query_period_s=0.05)
    status = h.status(lambda s: s.model_id == task.model_id, "the model recovered from model-training")
    assert status.model_version == task.version
    assert status.counters["model_query_answers"] >= 1
    assert status.counters["models_loaded"] == 1
    n = len(h.statuses)
    later = h.statuses.wait_for(lambda s: True, "five more statuses", n + 4)  # 10 query periods later
    assert later.counters["model_queries"] == status.counters["model_queries"]  # answered: no more queries
    h.feeder.set("frames", line_frames())
    h.feeder.set("state", arm_state(to_world((0.0, 0.05, 0.0))))
    h.feeder.set("command", command(to_world((0.0, 0.05, 0.0))))
    ref = h.reference(lambda r: r.status == StatusCode.NO_WARNING, "an assisted reference")
    assert ref.model_id == task.model_id


def test_without_model_training_no_announced_model_is_used(fusion, line_model):
    task, document = line_model
    h = fusion(model_error_display_s=60.0)  # no api_url
    h.feeder.set("state", arm_state([0.1, 0.2, 0.0]))
    h.feeder.set("command", command([0.1, 0.2, 0.0]))
    models = publisher_reliable(h.session, h.keys.active_model)
    assert wait_for_subscribers(models), "the service's ActiveModel subscriber did not match"
    models.put(announcement(task, document).encode())
    status = h.status(lambda s: s.counters["models_rejected"] == 1 and s.status == StatusCode.MODEL_ERROR,
                      "the announcement to be refused")
    assert status.model_id == "" and "no model-training URL" in status.status_text, status.status_text
    ref = h.reference(lambda r: True, "a reference")
    assert (ref.status, ref.model_id) == (StatusCode.NO_MODEL, "")


ANGLE = math.pi - 0.01  # the arm's angle in the discontinuity tests: a smooth step crosses the wrap-around


@pytest.mark.parametrize(
    ("after", "why"),
    [
        (arm_state([0.45, 0.2, ANGLE], boot_id="boot-1"), "jumped by 0.35"),  # the position jumps 0.35 m
        (arm_state([0.1, 0.2, ANGLE], boot_id="boot-2"), "restarted (boot id boot-1 -> boot-2)"),  # another boot
        (arm_state([0.1, 0.2, 0.0], boot_id="boot-1"), "jumped by 3.13"),  # the angle jumps 3.13 rad
    ],
)
def test_a_discontinuity_of_the_arm_state_holds_until_the_operator_engages_again(fusion, after, why):
    h = fusion(state_jump_m=0.05)
    before = arm_state([0.1, 0.2, ANGLE], boot_id="boot-1")
    h.feeder.set("state", before)
    first = h.feeder.set("command", command([0.12, 0.2, ANGLE]))
    h.reference(lambda r: r.status == StatusCode.NO_MODEL and r.command_seq >= first, "passthrough")
    # Smooth motion, across the angle's wrap-around too, is no discontinuity; nor is a step the arm's speed covers.
    fast = ArmState("planar", np.array([0.2, 0.2, ANGLE]), np.array([60.0, 0.0, 0.0]), boot_id="boot-1")
    for state in (arm_state([0.11, 0.2, -ANGLE], boot_id="boot-1"), before, fast, before):
        first_state = h.feeder.set("state", state)
        h.reference(lambda r, s=first_state: r.state_seq >= s and r.status == StatusCode.NO_MODEL, "a smooth step")
    assert h.status(lambda s: True, "a status").counters["state_discontinuities"] == 0

    first_state = h.feeder.set("state", after)
    held = h.reference(lambda r: r.status == StatusCode.STATE_DISCONTINUITY, "a hold after the discontinuity")
    assert held.state_seq >= first_state
    np.testing.assert_array_equal(held.pose, after.pose)  # where the new arm is, not where the old one was
    np.testing.assert_array_equal(held.authority, np.zeros(3))
    status = h.status(lambda s: s.status == StatusCode.STATE_DISCONTINUITY, "status STATE_DISCONTINUITY")
    assert why in status.status_text and "engage again" in status.status_text, status.status_text
    assert status.counters["state_discontinuities"] == 1
    # The operator keeps the dead-man switch pressed: still held, whatever the command says.
    first = h.feeder.set("command", command([0.4, 0.25, 0.2]))
    start = len(h.references)
    h.reference(lambda r: r.command_seq >= first + 20, "20 more commands")
    later = h.references.since(start)
    assert later and {r.status for r in later} == {StatusCode.STATE_DISCONTINUITY}
    assert all(np.array_equal(r.pose, after.pose) for r in later)
    assert h.health().status == "degraded"

    # Let go, then engage again: the operator's command goes through.
    first = h.feeder.set("command", command([0.4, 0.25, 0.2], enabled=False))
    h.reference(lambda r: r.status == StatusCode.OPERATOR_PAUSED and r.command_seq >= first, "the release")
    first = h.feeder.set("command", command([0.42, 0.25, 0.2]))
    ref = h.reference(lambda r: r.status == StatusCode.NO_MODEL and r.command_seq >= first, "passthrough once more")
    np.testing.assert_array_equal(ref.pose, [0.42, 0.25, 0.2])
    assert h.status(lambda s: True, "a status").counters["state_discontinuities"] == 1


def test_state_jump_measures_positions_and_rotations():
    assert state_jump("planar", np.array([0.0, 0.0, math.pi - 0.01]), np.array([0.03, 0.04, -math.pi + 0.01])) \
        == pytest.approx(0.05)
    q = np.array([math.cos(0.2), 0.0, 0.0, math.sin(0.2)])  # 0.4 rad about z
    assert state_jump("pose", np.r_[0.0, 0, 0, 1, 0, 0, 0], np.r_[0.01, 0, 0, q]) == pytest.approx(0.4)
    assert state_jump("pose", np.r_[0.0, 0, 0, 1, 0, 0, 0], np.r_[0.0, 0, 0, -1, 0, 0, 0]) == 0.0  # the same rotation
    assert state_jump("euclidean-2", np.array([0.0, 0.0]), np.array([3.0, 4.0])) == 5.0


# ---------------------------------------------------------------------------------------------------------------
# Event-driven ticks
# ---------------------------------------------------------------------------------------------------------------


def counts_between(before: Health, after: Health, *names: str) -> dict[str, int]:
    return {name: after.counters[name] - before.counters[name] for name in names}


def send_one_by_one(h: Harness, n_commands: int) -> tuple[list[Reference], Health, Health]:
    """One arm state, then ``n_commands`` commands, each sent when the reference naming the previous one arrived.

    Returns the references from the first command on, and the service's health before and after.
    """
    states = publisher_latest(h.session, h.keys.arm_state)
    commands = publisher_latest(h.session, h.keys.operator_command)
    assert wait_for_subscribers(states) and wait_for_subscribers(commands), "the service's subscribers did not match"
    states.put(arm_state([0.1, 0.2, 0.0]).encode())
    h.reference(lambda r: r.state_seq == 0, "a hold reference from the arm state")
    before = h.health()
    start = len(h.references)
    for n in range(n_commands):
        index = len(h.references)
        commands.put(dataclasses.replace(command([0.3, -0.2, 0.01 * n]), seq=n).encode())
        h.references.wait_for(lambda r, n=n: r.command_seq == n, f"a reference with command_seq {n}", index)
    after = h.health()
    return h.references.since(start), before, after


def test_a_command_is_fused_when_it_arrives_not_at_the_next_tick(fusion):
    # 10 Hz: a loop that fused commands only at its ticks would need a tick per command sent one by one. The rate
    # bound is lifted so that only the wake-up is under test (the bound has its own tests below).
    n_commands = 20
    h = fusion(rate_hz=10.0, max_rate_factor=1000.0, state_timeout_s=60.0, command_timeout_s=60.0)
    references, before, after = send_one_by_one(h, n_commands)

    counts = counts_between(before, after, "deadline_ticks", "input_ticks", "commands_used", "commands_accepted",
                            "commands_fused", "command_to_reference_us_total")
    assert counts["commands_accepted"] == counts["commands_used"] == counts["commands_fused"] == n_commands, counts
    assert counts["command_to_reference_us_total"] > 0, counts
    assert counts["deadline_ticks"] < n_commands, counts  # so most were fused by a tick their arrival started
    assert counts["input_ticks"] >= n_commands - counts["deadline_ticks"], counts
    assert after.counters["ticks"] == after.counters["input_ticks"] + after.counters["deadline_ticks"]
    # In order: each command's references follow those of the one before, and every command has one.
    seqs = [r.seq for r in references]
    assert seqs == sorted(seqs) and len(set(seqs)) == len(seqs)
    command_seqs = [r.command_seq for r in references]  # -1: a hold at a deadline before the first command
    assert command_seqs == sorted(command_seqs) and set(command_seqs) - {-1} == set(range(n_commands))
    assert all(r.status == StatusCode.NO_MODEL for r in references if r.command_seq >= 0)


def test_arm_states_refresh_their_slot_but_only_commands_start_ticks(fusion):
    # 5 Hz: a burst of arm states between two deadline ticks starts no tick of its own (it would delay a command
    # arriving meanwhile); the next command's tick fuses the newest of them.
    n_states = 200
    h = fusion(rate_hz=5.0, max_rate_factor=1000.0, state_timeout_s=60.0, command_timeout_s=60.0)
    states = publisher_latest(h.session, h.keys.arm_state)
    commands = publisher_latest(h.session, h.keys.operator_command)
    assert wait_for_subscribers(states) and wait_for_subscribers(commands), "the service's subscribers did not match"
    states.put(arm_state([0.1, 0.2, 0.0]).encode())
    h.reference(lambda r: r.state_seq == 0, "a hold reference from the first arm state")
    before = h.health()
    for n in range(1, n_states + 1):
        states.put(dataclasses.replace(arm_state([0.1, 0.2, 0.0]), seq=n).encode())
    middle = poll_until(
        lambda: (health := h.health()).counters["states_accepted"] == before.counters["states_accepted"] + n_states
        and health,
        WAIT_S,
        f"the service to accept the {n_states} arm states",
    )
    index = len(h.references)
    commands.put(command([0.3, -0.2, 0.0]).encode())
    fused = h.references.wait_for(lambda r: r.command_seq == 0, "the reference naming the command", index)
    after = h.health()

    assert counts_between(before, middle, "input_ticks") == {"input_ticks": 0}
    assert fused.state_seq == n_states  # the newest arm state
    assert counts_between(middle, after, "input_ticks")["input_ticks"] <= 1
    assert after.counters["ticks"] == after.counters["input_ticks"] + after.counters["deadline_ticks"]


def test_without_wake_on_input_commands_wait_for_the_tick(fusion):
    # The same exchange on the fixed 10 Hz tick: every command needs a tick of its own, and no input starts one.
    n_commands = 3
    h = fusion(rate_hz=10.0, wake_on_input=False, state_timeout_s=60.0, command_timeout_s=60.0)
    _, before, after = send_one_by_one(h, n_commands)
    counts = counts_between(before, after, "deadline_ticks", "input_ticks", "commands_used")
    assert counts["commands_used"] == n_commands, counts
    assert counts["deadline_ticks"] >= n_commands, counts
    assert after.counters["input_ticks"] == 0, after.counters


def test_a_flood_of_commands_is_coalesced_and_the_loop_keeps_going(fusion):
    n_commands = 3000
    h = fusion(rate_hz=50.0, state_timeout_s=60.0, command_timeout_s=60.0)
    states = publisher_latest(h.session, h.keys.arm_state)
    commands = publisher_latest(h.session, h.keys.operator_command)
    assert wait_for_subscribers(states) and wait_for_subscribers(commands), "the service's subscribers did not match"
    states.put(arm_state([0.1, 0.2, 0.0]).encode())
    h.reference(lambda r: r.state_seq == 0, "a hold reference from the arm state")
    before = h.health()
    start = len(h.references)
    payloads = [dataclasses.replace(command([0.3, -0.2, 0.0]), seq=n).encode() for n in range(n_commands)]
    for payload in payloads:  # as fast as this process can put them
        commands.put(payload)
    last = h.references.wait_for(lambda r: r.command_seq == n_commands - 1, "the last command's reference", start)
    assert last.status == StatusCode.NO_MODEL
    n_status = len(h.statuses)
    h.statuses.wait_for(lambda s: True, "statuses after the flood", n_status + 1)
    after = h.health()

    counts = counts_between(before, after, "commands_accepted", "commands_used", "rate_limited_wakes", "input_ticks")
    assert 0 < counts["commands_accepted"] <= n_commands
    # The bound (100 input ticks per s) coalesced the flood: far fewer commands fused than arrived.
    assert counts["rate_limited_wakes"] > 0, counts
    assert counts["commands_used"] < counts["commands_accepted"] / 2, counts
    fused = {r.command_seq for r in h.references.since(start) if r.command_seq >= 0}
    assert len(fused) <= after.counters["commands_fused"] - before.counters["commands_fused"] \
        <= counts["commands_used"], counts
    assert after.status == "ok" and after.counters["tick_errors"] == 0, after


def test_a_tick_with_nothing_new_recomputes_nothing_and_sends_it_again_at_the_next_deadline(line_model):
    # The loop itself on a hand-driven clock (no network): inputs offered to its slots, references captured.
    task, document = line_model
    config = Config(rate_hz=RATE_HZ, control_dt_s=DT_S, control_cost=CONTROL_COST, min_variance=MIN_VARIANCE,
                    state_jump_m=1e3)  # the arm state below is teleported
    period = 1.0 / RATE_HZ
    t = [100.0]

    def clock() -> float:
        return t[0]

    commands, states, frames = (LatestSlot(cls, clock=clock) for cls in (OperatorCommand, ArmState, TaskFrames))
    handover = ModelHandover()
    handover.put(ModelUpdate(load_model(announcement(task, document), config.assist_config), "put"))
    references: list[Reference] = []
    loop = FusionLoop(config, commands, states, frames, handover, RejectLog(), Counters(LOOP_COUNTERS),
                      lambda payload: references.append(Reference.decode(payload)), lambda payload: None, clock=clock)
    sent_state, sent_command = arm_state(to_world((0.05, 0.05, 0.0))), command(to_world((0.05, 0.05, 1.0)))
    frames.offer(line_frames().encode())
    states.offer(sent_state.encode())
    commands.offer(sent_command.encode())

    loop.tick(t[0])
    assert [r.status for r in references] == [StatusCode.NO_WARNING]
    for dt in (0.01, 0.2, 0.45):  # ticks just after the put (a catch-up): nothing new, nothing put
        loop.tick(t[0] + dt * period)
    assert len(references) == 1
    loop.tick(t[0] + period)  # the next deadline tick: the same reference again
    first, again = references
    assert again.seq == first.seq + 1 and (again.command_seq, again.state_seq) == (first.command_seq, 0)
    for name in ("pose", "stiffness", "damping", "authority"):
        np.testing.assert_array_equal(getattr(again, name), getattr(first, name))
    counts = loop.counter_snapshot()
    assert (counts["assist_ticks"], counts["unchanged_ticks"], counts["repeats_skipped"]) == (5, 4, 3), counts

    # A new arm state is a new input: the next tick computes again, on that state (a direct tick on fresh buffers
    # is the reference).
    t[0] += 1.5 * period
    moved = dataclasses.replace(arm_state(to_world((0.05, 0.3, 0.0))), seq=1)
    states.offer(moved.encode())
    loop.tick(t[0])
    assert len(references) == 3 and references[-1].state_seq == 1
    assert loop.counter_snapshot()["unchanged_ticks"] == 4
    model = AssistModel.build(task_model_from_json(document), config.assist_config)
    data = AssistData.for_model(model)
    assist_tick(model, data, LINE_POSE[None, :], moved.pose, sent_command.pose, sent_command.covariance)
    np.testing.assert_allclose(references[-1].pose, data.reference, rtol=0, atol=1e-12)
    np.testing.assert_allclose(references[-1].stiffness, data.stiffness, rtol=1e-12, atol=0)
    np.testing.assert_allclose(references[-1].damping, data.damping, rtol=1e-12, atol=0)


def test_waking_slot_starts_a_tick_only_for_kept_messages():
    slot = WakingSlot(OperatorCommand)
    calls: list[int] = []
    assert slot.offer(dataclasses.replace(command([0, 0, 0]), seq=3).encode())  # nothing to call yet: kept
    slot.on_kept = lambda: calls.append(len(calls))
    assert not slot.offer(b"\xc1")  # not msgpack: rejected
    assert calls == []
    assert slot.offer(dataclasses.replace(command([0, 0, 0]), seq=5).encode())
    assert calls == [0]
    assert not slot.offer(dataclasses.replace(command([0, 0, 0]), seq=5).encode())  # a duplicate
    assert not slot.offer(dataclasses.replace(command([0, 0, 0]), seq=4).encode())  # out of order
    assert calls == [0]
    assert slot.counters["accepted"] == 2 and slot.counters["rejected"] == 1
    assert slot.take()[0].seq == 5


def ticks_of_a_flood(bound: RateBound, request_times: np.ndarray) -> np.ndarray:
    """Times at which a request finds a token (a request without one is dropped, as a coalesced input)."""
    ticks = []
    for t in request_times:
        if bound.delay_s(t) == 0.0:
            bound.consume(t)
            ticks.append(t)
    return np.array(ticks)


def test_rate_bound_lets_a_burst_through_then_the_rate():
    rate_hz, burst = 100.0, 3
    bound = RateBound(rate_hz, burst, now=0.0)
    assert len(ticks_of_a_flood(bound, np.zeros(1000))) == burst  # all at one instant: the burst only
    assert bound.delay_s(0.0) == pytest.approx(1.0 / rate_hz)
    assert bound.delay_s(0.5 / rate_hz) == pytest.approx(0.5 / rate_hz)
    assert bound.delay_s(1.0 / rate_hz) == 0.0

    # Waiting exactly the delay each time: ticks one period apart after the burst.
    bound, t, times = RateBound(rate_hz, burst, now=0.0), 0.0, []
    for _ in range(50):
        t += bound.delay_s(t)
        bound.consume(t)
        times.append(t)
    np.testing.assert_allclose(np.diff(times[burst - 1:]), 1.0 / rate_hz, rtol=1e-9)
    np.testing.assert_array_equal(times[:burst], np.zeros(burst))


def test_rate_bound_holds_over_every_window_of_a_flood(rng):
    rate_hz, burst, duration_s = 200.0, 2, 2.0
    request_times = np.sort(rng.uniform(0.0, duration_s, 40_000))  # 20 kHz of requests
    ticks = ticks_of_a_flood(RateBound(rate_hz, burst, now=0.0), request_times)
    # Brute force over every window [ticks[i], ticks[j]]: at most burst + rate * length ticks.
    i, j = np.triu_indices(len(ticks))
    assert np.all(j - i + 1 <= burst + rate_hz * (ticks[j] - ticks[i]) + 1e-6)
    # And the bucket wastes nothing while requests keep coming (the gaps between requests are ~50 us).
    assert len(ticks) >= rate_hz * duration_s - 1


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"rate_hz": 0.0}, "rate_hz must be a positive finite number"),  # no rate
        ({"rate_hz": float("inf")}, "rate_hz must be a positive finite number"),  # no bound
        ({"rate_hz": 10.0, "burst": 0}, "burst must be an int >= 1"),  # never a tick
        ({"rate_hz": 10.0, "burst": 1.5}, "burst must be an int >= 1"),  # not a count
    ],
)
def test_rate_bound_refuses_invalid_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        RateBound(**kwargs)


def test_default_rate_bound_is_twice_the_rate():
    config = Config()
    assert config.wake_on_input and config.max_rate_factor == 2.0 and WAKE_BURST == 2


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--rate-hz", "0"], "argument --rate-hz: Input should be greater than 0, got '0'"),  # no rate
        (["--hold-variance", "1e-7"], "hold_variance .* is below min_variance"),  # a hold stiffer than any reference
        (["--namespace", "a/b"], "namespace 'a/b' contains '/'"),  # not a key chunk
        (["--max-rate-factor", "0.5"], r"--max-rate-factor: Input should be greater than or equal to 1"),  # too slow
        (["--api-url", "ftp://host"], "api_url must be an http"),  # not HTTP
        (["--api-url", "http://"], "api_url must be an http"),  # no host
        (["--state-jump-m", "0"], "argument --state-jump-m: Input should be greater than 0"),  # no jump allowed
        (["--duration-s", "inf"], "argument --duration-s: Input should be a finite number"),  # endless
    ],
)
def test_invalid_settings_are_refused(argv, match, capsys):
    with pytest.raises(SystemExit, match="2"):
        parse_args(argv, environ={})
    assert re.search(match, capsys.readouterr().err)


def test_invalid_wake_on_input_environment_is_refused(capsys):
    with pytest.raises(SystemExit, match="2"):
        parse_args([], environ={"TELEASSIST_WAKE_ON_INPUT": "maybe"})
    assert "TELEASSIST_WAKE_ON_INPUT: Input should be a valid boolean" in capsys.readouterr().err


def test_environment_fallbacks():
    env = {"TELEASSIST_RATE_HZ": "250", "TELEASSIST_NAMESPACE": "left-arm", "TELEASSIST_ZENOH_MODE": "client"}
    config = parse_args(["--command-timeout-s", "0.05"], environ=env)
    assert (config.rate_hz, config.namespace, config.command_timeout_s, config.zenoh.mode) == (
        250.0, "left-arm", 0.05, "client",
    )
    assert config.duration_s is None and config.state_timeout_s == 0.1
    assert config.wake_on_input and config.max_rate_factor == 2.0

    config = parse_args([], environ={"TELEASSIST_WAKE_ON_INPUT": "0", "TELEASSIST_MAX_RATE_FACTOR": "3"})
    assert (config.wake_on_input, config.max_rate_factor) == (False, 3.0)
    assert not parse_args(["--no-wake-on-input"], environ={}).wake_on_input
    assert parse_args([], environ={}) == Config()  # the defaults are Config's own


def test_model_training_url_and_token_from_the_environment(capsys):
    env = {"TELEASSIST_API_URL": "http://training:8000", "TELEASSIST_API_TOKEN": "write-token-0123456789"}
    config = parse_args([], environ=env)
    assert (config.api_url, config.api_token) == ("http://training:8000", "write-token-0123456789")
    assert "write-token" not in repr(config)
    env["TELEASSIST_API_READ_TOKEN"] = "read-token-0123456789"  # a read token wins
    config = parse_args(["--api-url", "https://x:1"], environ=env)
    assert (config.api_url, config.api_token) == ("https://x:1", "read-token-0123456789")
    config = parse_args([], environ={})
    assert (config.api_url, config.api_token) == (None, None)
    with pytest.raises(SystemExit, match="2"):
        parse_args([], environ={"TELEASSIST_API_TOKEN": "has a secret space"})
    err = capsys.readouterr().err
    assert "api_token must be visible ASCII" in err and "secret" not in err
    with pytest.raises(ValueError, match=r"api_token must be visible ASCII") as info:
        Config(api_token="has a secret space")
    assert "secret" not in str(info.value)


def test_runs_as_a_module_and_stops_cleanly_on_sigterm(zenoh_session_factory, free_port):
    session = zenoh_session_factory(listen=[free_port])
    keys = Keys(f"fusion-cli-{free_port}")
    statuses = Collector(session, keys.fusion_status, FusionStatus)
    env = dict(os.environ, OPENBLAS_NUM_THREADS="1", PYTHONPATH=os.pathsep.join((str(REPO / "shared"), str(REPO))))
    process = subprocess.Popen(
        [sys.executable, "-m", "teleassist_services.assistance_fusion", "--namespace", keys.namespace, "--rate-hz",
         "200",
         "--no-multicast-scouting", "--connect", f"tcp/127.0.0.1:{free_port}", "--log-level", "WARNING"],
        cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
    )
    try:
        poll_until(lambda: len(statuses) or process.poll() is not None,
                   START_WAIT_S, "the subprocess's first FusionStatus")
        assert process.poll() is None, process.communicate()[1].decode(errors="replace")
        assert statuses.since(0)[0].status == StatusCode.STALE_STATE
        health = query_latest(session, keys.health(SERVICE), Health, timeout_s=2.0)
        assert health is not None and health.status == "degraded" and "no arm state" in health.detail, health
        process.send_signal(signal.SIGTERM)
        _, stderr = process.communicate(timeout=10.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, stderr.decode(errors="replace")
