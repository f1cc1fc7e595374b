"""The NDT task on a Franka Panda end to end: `teleassist demo --scenario ndt --robot panda` through the services.

The Panda from its URDF (example-robot-data) in Pinocchio at 1 kHz, the surface fixed in its workspace;
demonstrations recorded by teleoperating it, trained over REST, and the paper's operator (the probe pointing
straight down) run with and without assistance: near the surface the assisted probe meets it at 45 degrees, far from
it the operator leads. The figures are checked again here from the recorded runs, with scipy and the Panda's own
kinematics, not with the report's code.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytestmark = pytest.mark.slow

NEAR_M, FAR_M = 0.05, 0.25  # heights above the surface of the report's near and far bands (teleassist.metrics)


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("panda-demo")
    result = subprocess.run(
        [sys.executable, "-m", "teleassist_services.cli", "demo", "--scenario", "ndt", "--robot", "panda", "--out",
         str(out),
         "--n-demos", "4", "--seed", "0"],
        capture_output=True, text=True, timeout=900,
    )
    assert result.returncode == 0, f"demo failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    return out


def _run(report: Path, name: str) -> dict[str, np.ndarray]:
    with np.load(report / "runs" / f"{name}.npz") as data:
        return {k: np.array(data[k]) for k in data.files}


def _rotation(q_wxyz: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q_wxyz)[..., [1, 2, 3, 0]])  # scipy is scalar last


def _in_surface_frame(run: dict[str, np.ndarray], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The probe's height above the surface and the angle of its axis (tool z) to the surface normal, in deg, at
    ``times`` (the states interpolated)."""
    surface = _rotation(run["surface"][3:])
    heights = surface.inv().apply(run["state"][:, :3] - run["surface"][:3])[:, 2]
    cosine = _rotation(run["state"][:, 3:]).apply([0.0, 0.0, 1.0]) @ -surface.apply([0.0, 0.0, 1.0])
    angles = np.degrees(np.arccos(np.clip(cosine, -1.0, 1.0)))
    return np.interp(times, run["t_state"], heights), np.interp(times, run["t_state"], angles)


def test_the_report_has_the_papers_figures_and_names_the_panda(report: Path) -> None:
    for name in ("fig4_training_data.png", "fig4_model.png", "fig5_orientation.png", "fig5_position.png"):
        assert (report / name).stat().st_size > 10_000, name
    metrics = json.loads((report / "metrics.json").read_text())
    assert (metrics["scenario"], metrics["robot"], metrics["space"]) == ("ndt", "panda", "pose")
    assert metrics["n_demonstrations"] == 4
    assert "ndt (pose, panda)" in (report / "summary.txt").read_text()


def test_the_surface_is_where_the_panda_reaches_and_so_is_the_probe(report: Path) -> None:
    import pinocchio as pin

    from teleassist.robots.urdf_arm import ARMS, builtin_urdf_path

    model = pin.buildModelFromUrdf(builtin_urdf_path("panda"))
    data = model.createData()
    q = pin.neutral(model)
    q[:7] = ARMS["panda"].home
    pin.framesForwardKinematics(model, data, q)
    tool_home = data.oMf[model.getFrameId("panda_hand_tcp")].translation
    shoulder = data.oMi[model.getJointId("panda_joint2")].translation
    for name in ("unassisted", "assisted"):
        run = _run(report, name)
        # the surface is drawn within 0.1 m (per axis) and 15 degrees of 0.15 m below the tool at home
        assert np.all(np.abs(run["surface"][:3] - (tool_home - [0.0, 0.0, 0.15])) <= 0.1 + 1e-9)
        assert _rotation(run["surface"][3:]).magnitude() <= np.radians(15.0) + 1e-9
        # every tool position within the Panda's reach from its shoulder (0.855 m by Franka's datasheet)
        assert np.linalg.norm(run["state"][:, :3] - shoulder, axis=1).max() < 0.855


def test_the_probe_meets_the_surface_at_45_degrees_only_with_assistance(report: Path) -> None:
    metrics = json.loads((report / "metrics.json").read_text())
    unassisted, assisted = metrics["unassisted"]["near"], metrics["assisted"]["near"]
    # The fused orientation is the product of the model's (45 degrees) and the operator's (pointing down): with the
    # model's authority about the tilt axis near the surface at about 0.87 (4 demonstrations, their near
    # orientations within +-2 degrees), the probe meets the surface at about 0.87 * 45 = 39 degrees (Baxter's
    # demonstrations are tighter: over 40)
    assert unassisted["angle_error_rms_deg"] > 30  # the operator keeps the probe pointing straight down
    assert assisted["angle_error_rms_deg"] < min(10.0, 0.3 * unassisted["angle_error_rms_deg"])
    assert 35 < assisted["probe_normal_angle_mean_deg"] < 50
    assert metrics["comparison"]["assistance_helps_near"]
    assert metrics["comparison"]["operator_followed_far"]
    assert metrics["assisted"]["tracking"]["position_error_rms_m"] < 0.05
    for name, low, high in (("unassisted", 0.0, 16.0), ("assisted", 35.0, 50.0)):  # 16: the surface tilts <= 15
        run = _run(report, name)
        heights, angles = _in_surface_frame(run, run["t_state"])
        near = heights < NEAR_M
        assert near.sum() > 20, name  # the paper's operator goes down to 1 cm
        assert low <= angles[near].mean() <= high, name
        assert angles[near].mean() == pytest.approx(metrics[name]["near"]["probe_normal_angle_mean_deg"], abs=0.5)


def test_the_model_takes_the_orientation_near_the_surface_and_leaves_it_to_the_operator_far_from_it(
        report: Path) -> None:
    for name in ("unassisted", "assisted"):
        run = _run(report, name)
        heights, _ = _in_surface_frame(run, run["t_reference"])
        orientation = run["authority"][:, 3:].mean(axis=1)
        position = run["authority"][:, :3]
        assert np.all(position == 0.0), name  # the model outputs the orientation only
        if name == "unassisted":
            assert np.all(run["authority"] == 0.0)  # no model
        else:
            assert orientation[heights < NEAR_M].mean() > 0.8
            assert orientation[heights > FAR_M].mean() < 0.2
