"""Safety across processes: kill the fusion mid-run and the arm holds; restart it and assistance resumes.

Router, arm-simulation, model-training (with the shipped planar model active) and assistance-fusion run as
separate processes; this test is the operator (it publishes commands) and watches the arm over Zenoh.
"""

from __future__ import annotations

import os
import secrets
import shutil
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
from conftest import poll_until

from teleassist.keys import Keys
from teleassist.messages import ArmState, OperatorCommand, Reference, StatusCode
from teleassist.transport import LatestSlot, ZenohOptions, publisher_latest, subscribe_latest, zenoh_config
from teleassist_services.launcher import ProcessGroup, wait_ready
from teleassist_services.stack import MODULES, StackSettings, service_commands

pytestmark = pytest.mark.slow
ROOT = Path(__file__).resolve().parents[2]


def test_killed_fusion_means_the_arm_holds_and_a_restart_recovers_the_model(tmp_path, free_port_factory) -> None:
    models = tmp_path / "models"
    shutil.copytree(ROOT / "models", models)
    settings = StackSettings(
        router_endpoint=f"tcp/127.0.0.1:{free_port_factory()}", api_port=free_port_factory(),
        models_dir=str(models), data_dir=str(tmp_path / "demonstrations"), console=None,
    )
    commands = service_commands(settings)
    keys = Keys(settings.namespace)
    env = {"TELEASSIST_API_TOKEN": secrets.token_urlsafe(24)}
    with ProcessGroup(tmp_path / "logs", env=env) as group:
        processes = {name: group.start(name, MODULES[name], argv) for name, argv in commands.items()}
        wait_ready(group, settings.router_endpoint, keys, [n for n in commands if n != "zenoh-router"],
                   f"http://127.0.0.1:{settings.api_port}", timeout_s=90)
        options = ZenohOptions(mode="client", connect=(settings.router_endpoint,), multicast_scouting=False)
        with zenoh.open(zenoh_config(options)) as session:
            states: LatestSlot[ArmState] = LatestSlot(ArmState)
            references: LatestSlot[Reference] = LatestSlot(Reference)
            subs = [subscribe_latest(session, keys.arm_state, ArmState, states),
                    subscribe_latest(session, keys.reference, Reference, references)]
            publisher = publisher_latest(session, keys.operator_command)
            poll_until(lambda: states.peek() is not None, 20, "the arm's state")
            start = np.array(states.peek()[0].pose)
            stop = threading.Event()

            def operate() -> None:  # the operator moves slowly along x1 at 0.05 m/s
                seq, t0 = 0, time.monotonic()
                while not stop.is_set():
                    pose = start + np.array([0.05 * (time.monotonic() - t0), 0.0, 0.0])
                    publisher.put(OperatorCommand(seq=seq, space="planar", pose=pose, covariance=np.eye(3) * 1e-2,
                                                  enabled=True, source="test").encode())
                    seq += 1
                    time.sleep(0.01)

            operator = threading.Thread(target=operate, daemon=True)
            operator.start()
            try:
                poll_until(lambda: references.peek() is not None and references.peek()[0].model_id == "planar-ndt",
                           30, "assisted references with the shipped model")
                poll_until(lambda: np.linalg.norm(states.peek()[0].velocity[:2]) > 0.02, 10, "the arm moving")

                # Kill the fusion: no reference arrives; the arm's watchdog holds within the timeout.
                os.killpg(processes["assistance-fusion"].popen.pid, signal.SIGKILL)
                processes["assistance-fusion"].popen.wait(timeout=10)
                killed_at = time.monotonic()
                poll_until(lambda: states.peek()[0].status == StatusCode.STALE_REFERENCE,
                           2.0, "the arm to report a stale reference")
                assert time.monotonic() - killed_at < 0.5
                time.sleep(1.5)  # decelerate to rest
                resting = np.array(states.peek()[0].pose)
                speed = np.linalg.norm(states.peek()[0].velocity[:2])
                assert speed < 1e-3, f"still moving at {speed} m/s after the fusion died"
                time.sleep(0.5)
                drift = np.linalg.norm(np.array(states.peek()[0].pose)[:2] - resting[:2])
                assert drift < 1e-4, f"drifted {drift} m while holding"

                # Restart it: it recovers the active model from model-training (REST) and assistance resumes.
                references.clear()
                group.processes.remove(processes["assistance-fusion"])
                group.start("assistance-fusion", MODULES["assistance-fusion"], commands["assistance-fusion"])
                poll_until(lambda: references.peek() is not None and references.peek()[0].model_id == "planar-ndt",
                           60, "references with the recovered model after the restart")
                poll_until(lambda: states.peek()[0].status != StatusCode.STALE_REFERENCE, 5, "tracking again")
            finally:
                stop.set()
                operator.join(timeout=2)
                for s in subs:
                    s.undeclare()
