"""The main job end to end: `teleassist demo --scenario planar-ndt` through the real services (paper Figs. 2-3).

Four services and a router run as separate processes; demonstrations are recorded by teleoperation, uploaded over
REST, trained, and the paper's operator is run with and without assistance. The numbers, not the pictures, are
checked: near the line the assisted probe is perpendicular far better than the unassisted one, and far from it the
assisted probe follows the operator.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from teleassist.demonstration_io import demonstration_from_json
from teleassist.model_file import load_task_model

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("planar-demo")
    result = subprocess.run(
        [sys.executable, "-m", "teleassist_services.cli", "demo", "--scenario", "planar-ndt", "--out", str(out),
         "--n-demos", "4", "--seed", "3"],
        capture_output=True, text=True, timeout=600,
    )
    assert result.returncode == 0, f"demo failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    return out


def test_demo_writes_the_report(report: Path) -> None:
    for name in ("metrics.json", "summary.txt", "model.json", "runs/assisted.npz", "runs/unassisted.npz"):
        assert (report / name).is_file(), name
    assert len(list(report.glob("*.png"))) >= 4
    assert len(list((report / "demonstrations").glob("*.json"))) == 4


def test_demonstrations_were_recorded_by_teleoperation(report: Path) -> None:
    for path in sorted((report / "demonstrations").glob("*.json")):
        demo = demonstration_from_json(path.read_bytes())
        assert demo.space.name == "planar"
        assert demo.n_samples > 300  # ~5 s at 100 Hz
        assert demo.metadata["recorded_by"] == "operator-console"
        assert "surface" in demo.frames


def test_the_learned_model_is_perpendicular_near_the_line(report: Path) -> None:
    model = load_task_model(report / "model.json")
    # Two learned components and the wide background one appended last (docs/training.md).
    assert len(model.weights) == 3 and "background" in model.training
    local_angles = model.means[0, :2, 2]
    distances = model.means[0, :2, 1]
    near = int(np.argmin(distances))
    assert abs(math.remainder(local_angles[near] + math.pi / 2, 2 * math.pi)) < 0.05
    assert model.covariances[0, near, 2, 2] < 0.1**2  # rad^2
    far = 1 - near
    assert model.covariances[0, far, 2, 2] > 10 * model.covariances[0, near, 2, 2]


def test_assistance_helps_near_and_follows_the_operator_far(report: Path) -> None:
    metrics = json.loads((report / "metrics.json").read_text())
    runs = {name: metrics[name] for name in ("unassisted", "assisted")}
    near_assisted = runs["assisted"]["near"]["angle_error_rms_rad"]
    near_unassisted = runs["unassisted"]["near"]["angle_error_rms_rad"]
    assert near_unassisted > 0.5  # the operator holds 0.8 rad off the perpendicular
    assert near_assisted < 0.15
    assert near_assisted < 0.25 * near_unassisted
    assert runs["assisted"]["far"]["deviation_from_operator_rms_rad"] < 0.15
    assert metrics["comparison"]["assistance_helps_near"]
    assert metrics["comparison"]["operator_followed_far"]
