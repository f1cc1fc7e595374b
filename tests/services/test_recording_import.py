"""``teleassist import`` as a real process: a rosbag2 recording written by rosbags in, demonstration files out (read
back with teleassist.load_demonstrations), and an upload to a real model-training service over HTTP."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest
from rosbags.rosbag2 import Writer

import teleassist
from teleassist import ros2
from teleassist.recordings import demonstrations_from_recording
from teleassist_services.cli import main

ROOT = Path(__file__).resolve().parents[2]
TOKEN = "import-test-token-0123456789"
T0_NS = 1_700_000_000_000_000_000
WAIT_S = 60.0  # bound on the service's start-up; a healthy start needs a few seconds


@pytest.fixture
def bag(tmp_path: Path) -> Path:
    """Two demonstrations (a 2 s gap between them) of a tool moving over a fixed surface, 50 Hz."""
    path = tmp_path / "session"
    ts = ros2.typestore()
    surface = [0.7, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]
    with Writer(path, version=9) as writer:
        tool_c = writer.add_connection("/tool_pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        surface_c = writer.add_connection("/surface_pose", "geometry_msgs/msg/PoseStamped", typestore=ts)
        for k in range(2):
            for i in range(50):
                stamp = T0_NS + k * 3_000_000_000 + i * 20_000_000
                angle = 0.01 * i
                tool = [0.7 + 0.002 * i, 0.1 * k, 0.2, np.cos(angle), np.sin(angle), 0.0, 0.0]
                writer.write(tool_c, stamp, ros2.encode(ros2.pose_stamped(tool, stamp, "world")))
                writer.write(surface_c, stamp, ros2.encode(ros2.pose_stamped(surface, stamp, "world")))
    return path


def _import(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "teleassist_services.cli", "import", *args], cwd=ROOT,
                          capture_output=True,
                          text=True, timeout=120, env={**os.environ, **(env or {})})


def test_import_writes_files_that_load_back(tmp_path: Path, bag: Path) -> None:
    out = tmp_path / "demos"
    result = _import(str(bag), "--space", "pose", "--tool", "/tool_pose", "--frame", "surface=/surface_pose",
                     "--out", str(out))
    assert result.returncode == 0, result.stderr
    loaded = teleassist.load_demonstrations(out)
    expected = demonstrations_from_recording(bag, tool="/tool_pose", frames={"surface": "/surface_pose"})
    assert [d.name for d in loaded] == ["session-0", "session-1"]
    for got, ref in zip(loaded, expected, strict=True):
        np.testing.assert_array_equal(got.t, ref.t)
        np.testing.assert_array_equal(got.X, ref.X)
        np.testing.assert_array_equal(got.frames["surface"], ref.frames["surface"])
        assert got.metadata == ref.metadata


@pytest.mark.parametrize(("args", "match"), [
    # a topic the bag does not have: the library's message, exit code 2
    (["--tool", "/nope", "--frame", "surface=/surface_pose"], "'/nope' is neither a pose topic"),
    # a malformed --frame: argparse's usage error, exit code 2
    (["--tool", "/tool_pose", "--frame", "surface"], "expected NAME=SOURCE"),
    # an invalid frame name
    (["--tool", "/tool_pose", "--frame", "sur.face=/surface_pose"], "is not a valid frame name"),
    # an upload without the token in the environment
    (["--tool", "/tool_pose", "--frame", "surface=/surface_pose", "--upload", "http://127.0.0.1:9", "--token-env",
      "TELEASSIST_NO_SUCH_TOKEN"], "$TELEASSIST_NO_SUCH_TOKEN"),
])
def test_import_errors_exit_2_with_the_reason(tmp_path: Path, bag: Path, args: list[str], match: str,
                                              capsys: pytest.CaptureFixture, caplog: pytest.LogCaptureFixture) -> None:
    try:
        code = main(["import", str(bag), *args, "--out", str(tmp_path / "demos")])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    assert code == 2
    assert match in capsys.readouterr().err + caplog.text
    assert not (tmp_path / "demos").exists()


@pytest.mark.slow
def test_upload_to_model_training(tmp_path: Path, bag: Path, free_port_factory) -> None:
    http_port, zenoh_port = free_port_factory(), free_port_factory()
    url = f"http://127.0.0.1:{http_port}"
    log_path = tmp_path / "model-training.log"
    with open(log_path, "wb") as log:
        service = subprocess.Popen(
            [sys.executable, "-m", "teleassist_services.model_training", "--port", str(http_port), "--models-dir",
             str(tmp_path / "models"), "--data-dir", str(tmp_path / "data"), "--listen",
             f"tcp/127.0.0.1:{zenoh_port}", "--no-multicast-scouting"],
            cwd=ROOT, env={**os.environ, "TELEASSIST_API_TOKEN": TOKEN, "OPENBLAS_NUM_THREADS": "1"},
            stdout=log, stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + WAIT_S
        while True:
            assert service.poll() is None, log_path.read_text()
            try:
                if httpx.get(f"{url}/healthz", timeout=1.0).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            assert time.monotonic() < deadline, f"model-training did not start:\n{log_path.read_text()}"
            time.sleep(0.05)
        common = [str(bag), "--tool", "/tool_pose", "--frame", "surface=/surface_pose", "--upload", url]
        refused = _import(*common, "--out", str(tmp_path / "a"), "--token-env", "WRONG_TOKEN",
                          env={"WRONG_TOKEN": "not-the-token"})
        assert refused.returncode == 4 and "HTTP 403" in refused.stderr
        result = _import(*common, "--out", str(tmp_path / "b"), "--token-env", "IMPORT_TOKEN",
                         env={"IMPORT_TOKEN": TOKEN})
        assert result.returncode == 0, result.stderr
        listed = httpx.get(f"{url}/api/v1/demonstrations", headers={"Authorization": f"Bearer {TOKEN}"}).json()
        assert sorted(d["name"] for d in listed["data"]) == ["session-0", "session-1"]
    finally:
        service.send_signal(signal.SIGTERM)
        try:
            service.wait(20)
        except subprocess.TimeoutExpired:
            service.kill()
            service.wait()
