"""The paper's Section V end to end: `teleassist demo --scenario baxter-ndt` through the real services.

Baxter in Pinocchio at 1 kHz, the left arm carrying the surface frame, the right arm holding the probe;
demonstrations recorded by teleoperation, trained over REST, and the paper's operator (a constant downward
orientation) run with and without assistance (Fig. 5): near the surface the assisted probe meets it at 45 degrees.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("baxter-demo")
    result = subprocess.run(
        [sys.executable, "-m", "teleassist_services.cli", "demo", "--scenario", "baxter-ndt", "--out", str(out),
         "--n-demos", "4", "--seed", "0"],
        capture_output=True, text=True, timeout=900,
    )
    assert result.returncode == 0, f"demo failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    return out


def test_the_report_has_the_papers_figures(report: Path) -> None:
    for name in ("fig4_training_data.png", "fig4_model.png", "fig5_orientation.png", "fig5_position.png"):
        assert (report / name).stat().st_size > 10_000, name


def test_the_probe_meets_the_surface_at_45_degrees_only_with_assistance(report: Path) -> None:
    metrics = json.loads((report / "metrics.json").read_text())
    unassisted, assisted = metrics["unassisted"]["near"], metrics["assisted"]["near"]
    assert unassisted["angle_error_rms_deg"] > 30  # the operator keeps the probe pointing straight down
    assert assisted["angle_error_rms_deg"] < 5
    assert 40 < assisted["probe_normal_angle_mean_deg"] < 50
    assert metrics["comparison"]["assistance_helps_near"]
    assert metrics["comparison"]["operator_followed_far"]
    assert metrics["assisted"]["tracking"]["position_error_rms_m"] < 0.05
