"""`teleassist up` as a user runs it: every service as a local process, the scenario's shipped model active, and a
SIGTERM (or Ctrl-C) stops them all - none is left running. Security is on: each service logs in to the loopback
router with its own password, the router refuses sessions without one, the services listen on no Zenoh port, and no
password reaches a log."""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest
import zenoh

from teleassist.keys import Keys
from teleassist.messages import ArmState, FusionStatus
from teleassist.security import LAUNCHER, RECORDER, SUBJECTS
from teleassist.transport import ZenohOptions, read_credentials, zenoh_config
from teleassist_services.zenoh_router.credentials import client_options

pytestmark = pytest.mark.slow

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _services_of(router_port: int) -> list[int]:
    """PIDs of the processes whose command line names this stack's router endpoint."""
    pids = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if f"tcp/127.0.0.1:{router_port}" in cmdline and "services." in cmdline:
            pids.append(int(entry.name))
    return pids


def _module_of(pid: int) -> str:
    argv = (Path("/proc") / str(pid) / "cmdline").read_bytes().split(b"\0")
    return argv[argv.index(b"-m") + 1].decode()


def _session(options: ZenohOptions) -> zenoh.Session:
    config = zenoh_config(options)
    config.insert_json5("connect/timeout_ms", "2000")
    return zenoh.open(config)


def _check_security(workdir: Path, router_port: int, api_port: int, listening_ports) -> None:
    """The stack of ``teleassist up`` admits only its logins, and its services open no Zenoh port."""
    security = workdir / "security"
    files = [p for p in security.rglob("*") if p.is_file()]
    assert files and all(p.stat().st_mode & 0o077 == 0 for p in files)  # nobody else may read them
    endpoint = f"tcp/127.0.0.1:{router_port}"
    with pytest.raises(zenoh.ZError, match=r"Unable to connect"):
        _session(ZenohOptions(mode="client", connect=(endpoint,), multicast_scouting=False))
    with _session(client_options(security, LAUNCHER, endpoint)) as launcher:
        alive = {str(r.ok.key_expr) for r in launcher.liveliness().get(Keys("lab").alive_any, timeout=5.0) if r.ok}
    assert alive == {Keys("lab").alive(s) for s in ("arm-simulation", "assistance-fusion", "model-training")}
    # The chain runs through the ACL: the fusion has the active model (queried from model-training) and the arm
    # state, the arm applies the fusion's references (a hold: there is no operator).
    keys = Keys("lab")
    states: list[ArmState] = []
    statuses: list[FusionStatus] = []
    with _session(client_options(security, RECORDER, endpoint)) as recorder:
        subscribers = [recorder.declare_subscriber(keys.arm_state, lambda s: states.append(
                           ArmState.decode(s.payload.to_bytes()))),
                       recorder.declare_subscriber(keys.fusion_status, lambda s: statuses.append(
                           FusionStatus.decode(s.payload.to_bytes())))]
        deadline = time.monotonic() + 30.0
        while not (any(s.reference_seq >= 0 for s in states) and any(s.model_id == "plug" for s in statuses)):
            assert time.monotonic() < deadline, (states[-1:], statuses[-1:])
            time.sleep(0.05)
        del subscribers
    ports = {_module_of(pid): listening_ports(pid) for pid in _services_of(router_port)}
    assert ports == {"teleassist_services.zenoh_router": {router_port}, "teleassist_services.arm_simulation": set(),
                     "teleassist_services.assistance_fusion": set(), "teleassist_services.model_training": {api_port}}
    passwords = [read_credentials(security / s / "credentials")[1] for s in SUBJECTS]
    logs = [p.read_text(errors="replace") for p in (workdir / "logs").rglob("*") if p.is_file()]
    assert logs and not any(pw in log for pw in passwords for log in logs)


def test_up_starts_the_plug_scenario_with_its_model_and_sigterm_stops_everything(
    tmp_path: Path, listening_ports
) -> None:
    models = tmp_path / "models"
    shutil.copytree(REPO / "models", models, ignore=shutil.ignore_patterns("active.json"))
    (models / "active.json").write_text('{"lab": {"model_id": "planar-ndt", "version": 1}}')  # another setup
    router_port, api_port = _free_port(), _free_port()
    up = subprocess.Popen(
        [sys.executable, "-m", "teleassist_services.cli", "up", "--scenario", "plug", "--no-console", "--namespace",
         "lab",
         "--router-port", str(router_port), "--api-port", str(api_port), "--workdir", str(tmp_path / "up"),
         "--models-dir", str(models), "--data-dir", str(tmp_path / "demonstrations")],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        env={**os.environ, "OPENBLAS_NUM_THREADS": "1"},
    )
    try:
        lines = []
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            line = up.stdout.readline()
            lines.append(line)
            if "teleassist is up (plug)" in line or up.poll() is not None:
                break
        assert any("teleassist is up (plug)" in line for line in lines), "".join([ln for ln in lines if ln][-30:])
        token = (tmp_path / "up" / "api-token").read_text()  # made by `teleassist up`: reads need it too
        active = httpx.get(f"http://127.0.0.1:{api_port}/api/v1/robots/lab/active-model", timeout=10.0,
                           headers={"Authorization": f"Bearer {token}"}).json()
        assert (active["model_id"], active["version"]) == ("plug", 1)  # the planar model could not drive Baxter
        assert len(_services_of(router_port)) == 4  # router, arm-simulation, assistance-fusion, model-training
        _check_security(tmp_path / "up", router_port, api_port, listening_ports)
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60.0) == 0
        passwords = [read_credentials(tmp_path / "up" / "security" / s / "credentials")[1] for s in SUBJECTS]
        output = "".join(lines) + up.stdout.read()
        assert not any(pw in output for pw in passwords)
        deadline = time.monotonic() + 10.0
        while _services_of(router_port) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _services_of(router_port) == []
    finally:
        if up.poll() is None:
            up.kill()
        for pid in _services_of(router_port):
            os.kill(pid, signal.SIGKILL)
