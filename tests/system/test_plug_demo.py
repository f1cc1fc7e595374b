"""The two-frame plug task end to end: `teleassist demo --scenario plug` through the real services.

Baxter in Pinocchio at 1 kHz publishes two task frames, the fixed ``base`` and the ``socket`` its left arm
carries; an expert plugs in on random sockets by teleoperation, recorded by the operator console and uploaded;
model-training learns the virtual fixture (position -> position, orientation) over REST; an imprecise operator
then plugs into two sockets not seen in training, with and without assistance, through assistance-fusion.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("plug-demo")
    result = subprocess.run(
        [sys.executable, "-m", "teleassist_services.cli", "demo", "--scenario", "plug", "--out", str(out), "--seed",
         "0"],
        capture_output=True, text=True, timeout=1200,
    )
    assert result.returncode == 0, f"demo failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    return out


def test_the_report_has_its_figures_and_the_model_is_a_two_frame_fixture(report: Path) -> None:
    for name in ("plug_model.png", "plug_runs.png"):
        assert (report / name).stat().st_size > 10_000, name
    metrics = json.loads((report / "metrics.json").read_text())
    model = metrics["model"]
    assert model["frame_names"] == ["base", "socket"]
    assert (model["input_parts"], model["output_parts"]) == (["position"], ["position", "orientation"])
    assert metrics["n_demonstrations"] == 8


def test_assistance_plugs_in_on_sockets_not_seen_in_training(report: Path) -> None:
    metrics = json.loads((report / "metrics.json").read_text())
    training = [json.loads(p.read_text())["frames"]["socket"][0] for p in sorted(
        (report / "demonstrations").glob("*.json"))]
    assert len(metrics["tests"]) == 2
    for test in metrics["tests"]:
        socket = np.array(test["socket"])
        assert min(np.linalg.norm(socket[:3] - np.array(s)[:3]) for s in training) > 0.005  # unseen
        u, a = test["unassisted"]["final"], test["assisted"]["final"]
        assert u["position_error_mean_m"] > 0.015 and u["orientation_error_mean_deg"] > 8.0  # the operator's aim
        assert a["position_error_mean_m"] < 0.01 and a["orientation_error_mean_deg"] < 3.0
        assert test["comparison"]["assistance_helps_final"] and test["comparison"]["approach_free"]
    assert metrics["comparison"]["assistance_helps_final"] and metrics["comparison"]["approach_free"]
