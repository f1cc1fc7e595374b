"""``teleassist_services.launcher.wait_ready``: it says which service is still starting, and what that service last
logged.

A real Zenoh router (``python -m teleassist_services.zenoh_router``) and two stub services: one that declares its
liveliness token at once, one that logs a line and then never does (a service still compiling its kernels).
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest
from conftest import poll_until

from teleassist.keys import Keys
from teleassist_services.launcher import ProcessGroup, wait_ready

REPO = Path(__file__).resolve().parents[2]
KEYS = Keys("wait-ready")

STUB = '''
import sys, time
name, endpoint, up = sys.argv[1], sys.argv[2], sys.argv[3] == "up"
print(f"{name}: loading the compiled kernels", flush=True)
import zenoh
from teleassist.keys import Keys
from teleassist.transport import ZenohOptions, zenoh_config
with zenoh.open(zenoh_config(ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False))) as s:
    token = s.liveliness().declare_token(Keys("wait-ready").alive(name)) if up else None
    while True:
        time.sleep(0.05)
'''


@pytest.mark.slow
def test_the_wait_names_the_service_still_starting_with_its_last_log_line(
    tmp_path: Path, free_port: int, caplog: pytest.LogCaptureFixture
) -> None:
    (tmp_path / "stub_service.py").write_text(STUB)
    endpoint = f"tcp/127.0.0.1:{free_port}"
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO / "shared"), str(REPO)])}
    with ProcessGroup(tmp_path / "logs", env=env) as group:
        group.start("zenoh-router", "teleassist_services.zenoh_router", ["--listen", endpoint, "--log-level",
                                                                         "WARNING"])
        group.start("arm-simulation", "stub_service", ["arm-simulation", endpoint, "up"])
        group.start("assistance-fusion", "stub_service", ["assistance-fusion", endpoint, "never"])
        wait_ready(group, endpoint, KEYS, ["arm-simulation"], None, timeout_s=60.0)  # the machine may be busy
        poll_until(lambda: "loading" in group.tail(group.processes[-1]), 60.0, "the stub's first line")
        with caplog.at_level(logging.INFO, logger="teleassist.launcher"), \
                pytest.raises(RuntimeError, match=r"not up after 10 s: assistance-fusion \(\d+ s since its start; "
                              r"its log: assistance-fusion: loading the compiled kernels\)"):
            wait_ready(group, endpoint, KEYS, ["arm-simulation", "assistance-fusion"], None, timeout_s=10.0,
                       report_every_s=1.0)
    progress = [r.getMessage() for r in caplog.records if "still starting" in r.getMessage()]
    assert progress, caplog.text
    assert all("assistance-fusion" in line and "arm-simulation" not in line for line in progress), progress


@pytest.mark.slow
def test_the_wait_reports_when_each_service_came_up(
    tmp_path: Path, free_port: int, caplog: pytest.LogCaptureFixture
) -> None:
    (tmp_path / "stub_service.py").write_text(STUB)
    endpoint = f"tcp/127.0.0.1:{free_port}"
    env = {"PYTHONPATH": os.pathsep.join([str(tmp_path), str(REPO / "shared"), str(REPO)])}
    with ProcessGroup(tmp_path / "logs", env=env) as group:
        group.start("zenoh-router", "teleassist_services.zenoh_router", ["--listen", endpoint, "--log-level",
                                                                         "WARNING"])
        group.start("arm-simulation", "stub_service", ["arm-simulation", endpoint, "up"])
        with caplog.at_level(logging.INFO, logger="teleassist.launcher"):
            wait_ready(group, endpoint, KEYS, ["arm-simulation"], None, timeout_s=60.0)
    assert any(r.getMessage().startswith("every service up after") and "arm-simulation" in r.getMessage()
               for r in caplog.records), caplog.text
