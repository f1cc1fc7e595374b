"""End to end over ROS 2: an independent rmw_zenoh client (zenoh-ros2-sdk) drives the assisted Baxter stack.

Router, arm-simulation (Baxter), model-training (the shipped baxter-ndt model active), assistance-fusion and
ros2-bridge run as processes. The client subscribes to the bridge's reference and authority topics and publishes
a TwistStamped; the bridge turns it into operator commands, and the reference comes back moving, with authority.
zenoh-ros2-sdk reads its message definitions from a folder written here from rosbags' (it would clone them from
GitHub otherwise) and computes the type hashes itself.
"""

from __future__ import annotations

import os
import secrets
import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import poll_until
from rosbags.typesys import Stores, get_typestore

from teleassist.keys import Keys
from teleassist.messages import FusionStatus
from teleassist.transport import LatestSlot, ZenohOptions, subscribe_latest, zenoh_config
from teleassist_services.launcher import ProcessGroup, wait_ready
from teleassist_services.stack import MODULES, StackSettings, service_commands

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]
TYPES = ("geometry_msgs/msg/PoseStamped", "geometry_msgs/msg/TwistStamped", "std_msgs/msg/Float64MultiArray")


def write_message_definitions(folder: Path) -> None:
    """``<folder>/<pkg>/msg/<Type>.msg`` for TYPES and their dependencies, split from rosbags' definitions."""
    store = get_typestore(Stores.ROS2_JAZZY)
    separator = "=" * 80 + "\n"
    for msgtype in TYPES:
        own, *dependencies = store.generate_msgdef(msgtype, ros_version=2)[0].split(separator)
        pkg, _, name = msgtype.split("/")
        definitions = {(pkg, name): own}
        for section in dependencies:
            head, _, body = section.partition("\n")
            dep_pkg, dep_name = head.removeprefix("MSG: ").split("/")
            definitions[dep_pkg, dep_name] = body
        for (p, n), text in definitions.items():
            path = folder / p / "msg" / f"{n}.msg"
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)




def test_a_ros2_client_drives_the_assisted_arm_through_the_bridge(tmp_path, free_port_factory, monkeypatch) -> None:
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models", models)
    port = free_port_factory()
    settings = StackSettings(
        scenario="baxter-ndt", router_endpoint=f"tcp/127.0.0.1:{port}", api_port=free_port_factory(),
        models_dir=str(models), data_dir=str(tmp_path / "demonstrations"), console=None, ros2=True,
    )
    commands = service_commands(settings)
    env = {"TELEASSIST_API_TOKEN": secrets.token_urlsafe(24)}
    write_message_definitions(tmp_path / "messages")
    monkeypatch.setenv("ZENOH_ROS2_SDK_CACHE", str(tmp_path / "sdk-cache"))  # nothing is cloned: asserted below
    monkeypatch.setenv("ZENOH_CONFIG_OVERRIDE", 'listen/endpoints=[];scouting/multicast/enabled=false')
    import zenoh_ros2_sdk as sdk

    sdk.get_registry(str(tmp_path / "messages"))
    with ProcessGroup(tmp_path / "logs", env=env) as group:
        for name, argv in commands.items():
            group.start(name, MODULES[name], argv)
        wait_ready(group, settings.router_endpoint, Keys(settings.namespace),
                   [n for n in commands if n != "zenoh-router"], f"http://127.0.0.1:{settings.api_port}",
                   timeout_s=240)
        options = ZenohOptions(mode="client", connect=(settings.router_endpoint,), multicast_scouting=False)
        with zenoh.open(zenoh_config(options)) as session:  # the fusion has loaded the model: assistance can start
            status: LatestSlot[FusionStatus] = LatestSlot(FusionStatus)
            subscribe_latest(session, Keys(settings.namespace).fusion_status, FusionStatus, status)
            poll_until(lambda: status.peek() is not None and status.peek()[0].model_id == "baxter-ndt", 60,
                       "the fusion to load the shipped model")
        references, authorities = [], []
        lock = threading.Lock()

        def keep(into: list):
            def callback(msg) -> None:
                with lock:
                    into.append(msg)
            return callback

        subscribers = [
            sdk.ROS2Subscriber("/teleassist/reference", "geometry_msgs/msg/PoseStamped", keep(references),
                               router_ip="127.0.0.1", router_port=port),
            sdk.ROS2Subscriber("/teleassist/authority", "std_msgs/msg/Float64MultiArray", keep(authorities),
                               router_ip="127.0.0.1", router_port=port),
        ]
        publisher = sdk.ROS2Publisher("/teleassist/command_twist", "geometry_msgs/msg/TwistStamped",
                                      router_ip="127.0.0.1", router_port=port)
        types = publisher.session_mgr.store.types
        try:
            poll_until(lambda: references, 10, "the fusion's hold references on the ROS topic")
            with lock:
                start = references[-1].pose.position.x

            def twist(vx: float):
                now = time.time_ns()
                header = types["std_msgs/msg/Header"](
                    stamp=types["builtin_interfaces/msg/Time"](sec=now // 10**9, nanosec=now % 10**9),
                    frame_id="world")
                vector = types["geometry_msgs/msg/Vector3"]
                return {"header": header, "twist": types["geometry_msgs/msg/Twist"](
                    linear=vector(x=vx, y=0.0, z=0.0), angular=vector(x=0.0, y=0.0, z=0.0))}

            t0 = time.monotonic()
            while time.monotonic() - t0 < 4.0:  # 2 cm/s along x for 4 s, at 50 Hz
                publisher.publish(**twist(0.02))
                time.sleep(0.02)
            with lock:
                x = references[-1].pose.position.x
                authority = np.array([msg.data for msg in authorities])
            assert references[-1].header.frame_id == "world"
            assert x - start > 0.02, (start, x)  # the reference follows the operator's 8 cm
            assert authority.shape[1] == 6 and authority.max() > 0.05, authority.max(axis=0)
        finally:
            publisher.close()
            for subscriber in subscribers:
                subscriber.close()
            sdk.ZenohSession.get_instance().close()
        assert not group.dead(), [p.name for p in group.dead()]
    assert not os.path.exists(tmp_path / "sdk-cache")  # the SDK read the local definitions only
