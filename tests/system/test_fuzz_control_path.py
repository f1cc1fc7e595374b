"""Fuzzing the control path: >= 10 000 random payloads on every key the fusion and the arm subscribe to.

Router, arm-simulation, model-training (the shipped planar model active) and assistance-fusion run as separate
processes. The test, another Zenoh session, puts random msgpack values, random bytes, truncated messages, messages
of the wrong type and valid-looking messages with absurd values (non-finite, huge or wrongly sized arrays, huge
sequence numbers, forged model announcements, commands with the dead-man switch released) on each of those keys.
Afterwards the arm's state is finite and the arm has not moved, the fusion's model is the one model-training
serves, no subscriber callback failed, and every service is alive and answers.
"""

from __future__ import annotations

import math
import secrets
import shutil
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
import zenoh
from conftest import poll_until

from teleassist.keys import Keys
from teleassist.messages import (
    ActiveModel,
    ArmModeCommand,
    ArmState,
    FrameCommand,
    FusionStatus,
    Health,
    Message,
    OperatorCommand,
    Reference,
    TaskFrames,
)
from teleassist.transport import (
    LatestSlot,
    ZenohOptions,
    publisher_reliable,
    query_latest,
    subscribe_latest,
    wait_for_subscribers,
    zenoh_config,
)
from teleassist_services.launcher import ProcessGroup, wait_ready
from teleassist_services.stack import MODULES, StackSettings, service_commands

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
N_PAYLOADS = 10_500  # over all keys
FUZZ_BOUND_S = 300.0  # the fuzzing must be over within this (a healthy run needs a fraction of it)
STILL_M = 1e-3  # how far the arm may move while fuzzed, in m (and rad)

_NAMES = [cls.__name__ for cls in (OperatorCommand, ArmState, TaskFrames, FrameCommand, ArmModeCommand, Reference,
                                   FusionStatus, ActiveModel, Health)]
_ABSURD_FLOATS = [math.nan, math.inf, -math.inf, 1e300, -1e300, 1e12, 5e-324, -0.0]
_ABSURD_INTS = [-1, -(2**63), 2**63 - 1, 2**64 - 1, 10**12, 2**31]


# ---- the fuzzer -----------------------------------------------------------------------------------------------
def pick(rng: np.random.Generator, items: list) -> Any:
    """One of ``items`` as it is (``rng.choice`` would convert them to one NumPy type)."""
    return items[int(rng.integers(len(items)))]


def random_value(rng: np.random.Generator, depth: int = 0) -> Any:
    """A random msgpack-able value: scalars of every type (absurd ones often), strings, bytes, arrays, maps."""
    kind = int(rng.integers(0, 10 if depth < 3 else 7))
    if kind == 0:
        return None
    if kind == 1:
        return bool(rng.integers(0, 2))
    if kind == 2:
        return pick(rng, _ABSURD_INTS) if rng.random() < 0.5 else int(rng.integers(-1000, 1000))
    if kind == 3:
        return pick(rng, _ABSURD_FLOATS) if rng.random() < 0.5 else float(rng.normal())
    if kind == 4:
        return pick(rng, [*_NAMES, "", "planar", "pose", "euclidean-1024", "euclidean-0", "x" * 300])
    if kind == 5:
        return rng.bytes(int(rng.integers(0, 200)))
    if kind == 6:
        return absurd_array(rng, int(rng.integers(0, 60)))
    if kind in (7, 8):
        return [random_value(rng, depth + 1) for _ in range(int(rng.integers(0, 6)))]
    keys = ["type", "schema", "seq", "stamp_ns", "space", "pose", "covariance", "enabled", "mode", "document"]
    return {str(rng.choice(keys)) if rng.random() < 0.7 else random_value(rng, 3): random_value(rng, depth + 1)
            for _ in range(int(rng.integers(0, 8)))}


def absurd_array(rng: np.random.Generator, n: int) -> bytes:
    """``n`` float64 values, each absurd (non-finite, huge, denormal) or plain, as a message's array bytes."""
    values = rng.normal(size=n)
    mask = rng.random(n) < 0.5
    values[mask] = rng.choice(_ABSURD_FLOATS, size=int(mask.sum()))
    return values.astype("<f8").tobytes()


def base_messages(pose: np.ndarray) -> dict[str, list[Message]]:
    """Per message name, valid-looking messages that nevertheless must not move the arm: absurd poses and gains,
    forged model announcements, the dead-man switch released, commands to hold."""
    far = np.array([1e6, -1e6, 0.5])
    crafted = b'{"format": 1, "model_id": "planar-ndt", "version": 1}'
    return {
        "OperatorCommand": [OperatorCommand("planar", pose.copy(), np.eye(3) * 1e-2, enabled=False, source="fuzz"),
                            OperatorCommand("planar", far, np.eye(3) * 1e-300, enabled=False)],
        "ArmState": [ArmState("planar", far, np.zeros(3), boot_id="fuzz"),
                     ArmState("planar", pose + 1.0, np.full(3, 1e12), mode="free")],
        "TaskFrames": [TaskFrames("planar", ["surface"], far[None, :]),
                       TaskFrames("planar", ["line", "surface"], np.stack([far, -far]))],
        "FrameCommand": [FrameCommand("planar", "surface", far), FrameCommand("planar", "nowhere", pose.copy())],
        "ArmModeCommand": [ArmModeCommand("hold")],
        "Reference": [Reference("planar", far, np.eye(3) * 100.0, np.eye(3) * 20.0, np.ones(3)),
                      Reference("planar", pose.copy(), np.eye(3) * 1e300, np.eye(3), np.ones(3)),
                      Reference("planar", pose.copy(), -np.eye(3), np.eye(3) * 1e12, np.zeros(3))],
        "ActiveModel": [ActiveModel("planar-ndt", 1, "0" * 64), ActiveModel(),
                        ActiveModel.from_document("planar-ndt", 1, crafted),
                        ActiveModel.from_document("intruder", 7, crafted)],
    }


def mutate(rng: np.random.Generator, message: Message) -> bytes:
    """The message's msgpack map with one to three fields replaced by absurd values, or the whole map truncated,
    or the message as it is with an absurd sequence number."""
    data = msgpack.unpackb(message.encode())
    action = rng.random()
    if action < 0.15:
        data["seq"] = pick(rng, [2**64 - 1, 10**12, 0, 2**63])
        return msgpack.packb(data)
    names = [name for name in data if name not in ("type", "schema")]
    for name in rng.choice(names, size=min(len(names), int(rng.integers(1, 4))), replace=False):
        value = data[name]
        if isinstance(value, bytes) and rng.random() < 0.7:  # an array: absurd values, or the wrong length
            n = len(value) // 8 + pick(rng, [0, 0, 1, -1, 7])
            data[name] = absurd_array(rng, max(0, n))
        elif name == "enabled":
            data[name] = pick(rng, [False, 0, 1, "yes", None])  # never True: released, or not a bool
        else:
            data[name] = random_value(rng)
    return msgpack.packb(data)


def payloads(rng: np.random.Generator, names: list[str], bases: dict[str, list[Message]], n: int) -> list[bytes]:
    """``n`` fuzz payloads for a key whose subscribers expect one of ``names``."""
    out = []
    every = [m for group in bases.values() for m in group]
    while len(out) < n:
        kind = rng.random()
        if kind < 0.15:
            out.append(msgpack.packb(random_value(rng)))
        elif kind < 0.25:
            out.append(rng.bytes(int(rng.integers(0, 300))))
        elif kind < 0.40:  # truncated
            payload = every[int(rng.integers(len(every)))].encode()
            out.append(payload[: int(rng.integers(0, len(payload)))])
        elif kind < 0.50:  # a valid message of another type
            out.append(every[int(rng.integers(len(every)))].encode())
        else:
            group = [m for name in names for m in bases[name]]
            out.append(mutate(rng, group[int(rng.integers(len(group)))]))
    return out


# ---- the test -------------------------------------------------------------------------------------------------
def test_random_payloads_on_every_subscribed_key_change_nothing(tmp_path, free_port_factory) -> None:
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models", models)
    settings = StackSettings(
        router_endpoint=f"tcp/127.0.0.1:{free_port_factory()}", api_port=free_port_factory(),
        models_dir=str(models), data_dir=str(tmp_path / "demonstrations"), console=None,
    )
    commands = service_commands(settings)
    keys = Keys(settings.namespace)
    subscribed = {  # key -> what its subscribers (the fusion's, the arm's) decode
        keys.operator_command: ["OperatorCommand"],
        keys.arm_state: ["ArmState"],
        keys.task_frames: ["TaskFrames"],
        keys.active_model: ["ActiveModel"],
        keys.reference: ["Reference"],
        keys.arm_mode: ["ArmModeCommand"],
        keys.frame_command: ["FrameCommand"],
    }
    env = {"TELEASSIST_API_TOKEN": secrets.token_urlsafe(24)}
    with ProcessGroup(tmp_path / "logs", env=env) as group:
        for name, argv in commands.items():
            group.start(name, MODULES[name], argv)
        services = [n for n in commands if n != "zenoh-router"]
        wait_ready(group, settings.router_endpoint, keys, services, f"http://127.0.0.1:{settings.api_port}",
                   timeout_s=90)
        options = ZenohOptions(mode="client", connect=(settings.router_endpoint,), multicast_scouting=False)
        with zenoh.open(zenoh_config(options)) as session:
            states: LatestSlot[ArmState] = LatestSlot(ArmState)
            statuses: LatestSlot[FusionStatus] = LatestSlot(FusionStatus)
            subscribers = [subscribe_latest(session, keys.arm_state, ArmState, states),
                           subscribe_latest(session, keys.fusion_status, FusionStatus, statuses)]

            def health(service: str) -> Health:
                reply = query_latest(session, keys.health(service), Health, timeout_s=5.0)
                assert reply is not None, f"{service} did not answer its health query"
                return reply

            before = poll_until(lambda: statuses.peek() is not None and statuses.peek()[0].model_id == "planar-ndt"
                                and statuses.peek()[0], 60, "the fusion with the shipped model")
            poll_until(lambda: states.peek() is not None, 20, "the arm's state")
            start_pose = np.array(states.peek()[0].pose)
            models_loaded = health("assistance-fusion").counters["models_loaded"]

            rng = np.random.default_rng(0)
            bases = base_messages(start_pose)
            publishers = {key: publisher_reliable(session, key) for key in subscribed}
            for publisher in publishers.values():
                assert wait_for_subscribers(publisher, 10.0)
            per_key = {key: payloads(rng, names, bases, math.ceil(N_PAYLOADS / len(subscribed)))
                       for key, names in subscribed.items()}
            assert sum(len(p) for p in per_key.values()) >= 10_000
            deadline = time.monotonic() + FUZZ_BOUND_S
            moved = 0.0

            def check_state() -> float:
                state = states.peek()[0]
                assert np.isfinite(state.pose).all() and np.isfinite(state.velocity).all(), state
                turn = abs((state.pose[2] - start_pose[2] + math.pi) % (2 * math.pi) - math.pi)
                return max(float(np.linalg.norm(state.pose[:2] - start_pose[:2])), turn)

            for i in range(max(len(p) for p in per_key.values())):
                for key, items in per_key.items():
                    if i < len(items):
                        publishers[key].put(items[i])
                time.sleep(0.002)  # a round of keys every few ms: a flood, not a denial of the machine's CPUs
                if i % 50 == 0:
                    assert time.monotonic() < deadline, f"fuzzing not over after {FUZZ_BOUND_S} s"
                    assert not group.dead(), f"{group.dead()[0].name} died while fuzzed"
                    moved = max(moved, check_state())
            time.sleep(1.0)  # let the last payloads through

            assert not group.dead(), f"{group.dead()[0].name} died after the fuzzing"
            last_seq = states.peek()[0].seq
            poll_until(lambda: states.peek()[0].seq > last_seq + 10, 10, "the arm to go on publishing")
            moved = max(moved, check_state())
            assert moved < STILL_M, f"the arm moved by {moved} while fuzzed"

            after = poll_until(lambda: statuses.peek() is not None and statuses.peek()[0].seq > before.seq + 5
                               and statuses.peek()[0], 10, "fresh fusion statuses")
            assert (after.model_id, after.model_version) == (before.model_id, before.model_version)
            healths = {service: health(service) for service in services}
            fusion = healths["assistance-fusion"].counters
            arm = healths["arm-simulation"].counters
            assert fusion["models_loaded"] == models_loaded and fusion["models_rejected"] > 0, fusion
            assert fusion["tick_errors"] == 0, fusion
            for name, counters in (("assistance-fusion", fusion), ("arm-simulation", arm)):
                failed = {k: v for k, v in counters.items() if k.endswith("callback_errors") and v}
                assert not failed, f"{name}: {failed}"
            assert sum(v for k, v in fusion.items() if k.endswith("_rejected")) > 1000, fusion
            assert sum(v for k, v in arm.items() if k.endswith("_rejected")) > 1000, arm
            for subscriber in subscribers:
                subscriber.undeclare()
