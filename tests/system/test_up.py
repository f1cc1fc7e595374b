"""`teleassist up` as a user runs it: every service as a local process, the scenario's shipped model active, and a
SIGTERM (or Ctrl-C) stops them all - none is left running."""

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


def test_up_starts_the_plug_scenario_with_its_model_and_sigterm_stops_everything(tmp_path: Path) -> None:
    models = tmp_path / "models"
    shutil.copytree(REPO / "models", models, ignore=shutil.ignore_patterns("active.json"))
    (models / "active.json").write_text('{"lab": {"model_id": "planar-ndt", "version": 1}}')  # another setup
    router_port, api_port = _free_port(), _free_port()
    up = subprocess.Popen(
        [sys.executable, "-m", "services.cli", "up", "--scenario", "plug", "--no-console", "--namespace", "lab",
         "--router-port", str(router_port), "--api-port", str(api_port), "--workdir", str(tmp_path / "up"),
         "--models-dir", str(models)],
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
        assert any("teleassist is up (plug)" in line for line in lines), "".join(lines[-30:])
        token = (tmp_path / "up" / "api-token").read_text()  # made by `teleassist up`: reads need it too
        active = httpx.get(f"http://127.0.0.1:{api_port}/api/v1/robots/lab/active-model", timeout=10.0,
                           headers={"Authorization": f"Bearer {token}"}).json()
        assert (active["model_id"], active["version"]) == ("plug", 1)  # the planar model could not drive Baxter
        assert len(_services_of(router_port)) == 4  # router, arm-simulation, assistance-fusion, model-training
        up.send_signal(signal.SIGTERM)
        assert up.wait(timeout=60.0) == 0
        deadline = time.monotonic() + 10.0
        while _services_of(router_port) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _services_of(router_port) == []
    finally:
        if up.poll() is None:
            up.kill()
        for pid in _services_of(router_port):
            os.kill(pid, signal.SIGKILL)
