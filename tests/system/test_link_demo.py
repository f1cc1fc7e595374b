"""The paper's Section V with the operator across a slow link: `teleassist demo --link-latency 2.0`.

The robot site (its router, arm-simulation, assistance-fusion, model-training) and the operator site (its router,
the scripted operator) joined by the link emulator, 2 s each way. The fusion holds the constraint at the robot
site, so the assisted probe still meets the surface at 45 degrees; a cut of the link makes the arm hold on the
fusion's command watchdog and, once the operator's commands are back, resume on the arm's bounded ramp.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from teleassist.messages import StatusCode
from teleassist_services.arm_simulation.service import Config as ArmConfig
from teleassist_services.assistance_fusion.service import Config as FusionConfig
from teleassist_services.demo.link_run import cut_metrics, tool_speed

LATENCY_S = 2.0


@pytest.fixture(scope="module")
def report(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("link-demo")
    result = subprocess.run(
        [sys.executable, "-m", "teleassist_services.cli", "demo", "--scenario", "baxter-ndt", "--out", str(out),
         "--n-demos", "4", "--seed", "0", "--link-latency", str(LATENCY_S)],
        capture_output=True, text=True, timeout=1200,
    )
    assert result.returncode == 0, f"demo failed:\n{result.stdout[-3000:]}\n{result.stderr[-5000:]}"
    return out


@pytest.mark.slow
def test_the_report_has_the_papers_figures_and_the_link_figures(report: Path) -> None:
    for name in ("fig5_orientation.png", "fig5_position.png", "fig_link_cut.png"):
        assert (report / name).stat().st_size > 10_000, name
    link = json.loads((report / "link.json").read_text())
    assert link["profile"]["delay_s"] == LATENCY_S
    delay = link["one_way_delay_of_arm_state_s"]  # measured at the operator site, from the arm's stamp
    assert LATENCY_S - 0.02 < delay["mean"] < LATENCY_S + 0.3
    assert link["link_bytes_per_s"]["robot_to_operator"] > 0


@pytest.mark.slow
def test_the_assistance_holds_the_constraint_across_a_2_s_link(report: Path) -> None:
    metrics = json.loads((report / "metrics.json").read_text())
    assert metrics["assisted"]["near"]["angle_error_rms_deg"] < 3.0
    assert metrics["unassisted"]["near"]["angle_error_rms_deg"] > 3.0  # the operator points straight down
    assert metrics["comparison"]["operator_followed_far"]


@pytest.mark.slow
def test_the_twin_at_the_operator_site_predicts_the_arm(report: Path) -> None:
    # The arm does 2 s later what the operator asks now, and the operator sees it 2 s after that: the late state
    # shown when a command is made is a round trip (4 s of the motion) behind what the command will make the arm do.
    # The console's twin, fed the command at once, shows that much sooner (its own simulated arm, the same model).
    twin = json.loads((report / "link.json").read_text())["twin_position_error_rms_m"]
    for run in ("unassisted", "assisted"):
        assert twin[run]["n_states"] > 100, twin
        assert twin[run]["twin"] < 0.2 * twin[run]["delayed"], twin
        assert twin[run]["twin"] < 0.02, twin


@pytest.mark.slow
def test_a_cut_holds_the_arm_within_the_watchdog(report: Path) -> None:
    cut = json.loads((report / "link.json").read_text())["cut"]
    timeout_s = FusionConfig.model_fields["command_timeout_s"].default
    # The relay resets the connections at the cut: the last command reached the robot then, and the fusion's
    # watchdog holds one timeout later (plus a tick and the loaded machine's scheduling).
    assert cut["hold_after_s"] < timeout_s + 0.1
    # Until then the arm goes on at its pace, then it stops where the fusion latched it (within 1 cm).
    assert cut["drift_m"] < cut["max_speed_before_m_s"] * (timeout_s + 0.1) + 0.01
    # Commands come back only once the routers reconnected across the link (about six one-way delays).
    assert cut["resumed_after_s"] > 2 * LATENCY_S


@pytest.mark.slow
def test_after_a_cut_the_arm_resumes_at_bounded_speed(report: Path) -> None:
    cut = json.loads((report / "link.json").read_text())["cut"]
    # Back from the hold the arm approaches the operator's command on its ramp, then follows the operator's
    # own pace: nothing faster than both, with the finite differences' noise.
    resume_m_s = ArmConfig.model_fields["resume_speed_m_s"].default
    assert cut["max_speed_resume_m_s"] < 1.5 * max(resume_m_s, cut["max_speed_before_m_s"])


def test_cut_metrics_of_an_arm_that_moves_holds_and_resumes():
    """An analytic run at 250 Hz: 0.05 m/s along x, a cut at 4 s for 2 s (the hold 0.1 s later: the arm stops
    there), the commands back 1 s after the cut, then 0.1 m/s along y."""
    t = np.arange(0.0, 12.0, 0.004)
    hold, resume = 4.1, 7.0
    x = 0.05 * np.minimum(t, hold)
    y = 0.1 * np.clip(t - resume, 0.0, None)
    p = np.stack([x, y, np.zeros_like(t)], axis=1)
    t_mid, speed = tool_speed(t, p, window_s=0.1)
    steady = (t_mid < hold - 0.1) | (t_mid > resume + 0.1)
    np.testing.assert_allclose(speed[steady & (t_mid < hold)], 0.05, rtol=1e-6)
    np.testing.assert_allclose(speed[steady & (t_mid > resume)], 0.1, rtol=1e-6)
    t_ref = t.copy()
    status = np.where((t_ref >= hold) & (t_ref < resume), int(StatusCode.STALE_COMMAND), int(StatusCode.NO_WARNING))
    t_command = t[(t < 4.0) | (t >= resume)]
    got = cut_metrics(t, p, t_ref, status, t_command, 4.0, 6.0)
    assert got["hold_after_s"] == pytest.approx(0.1, abs=0.004)
    assert got["resumed_after_s"] == pytest.approx(1.0, abs=0.004)
    assert got["drift_m"] == pytest.approx(0.05 * 0.1, abs=1e-4)  # what it moved before the hold
    assert got["max_speed_before_m_s"] == pytest.approx(0.05, rel=1e-6)
    assert got["max_speed_after_m_s"] == pytest.approx(0.1, rel=1e-6)
    assert got["max_speed_resume_m_s"] == pytest.approx(0.1, rel=1e-6)
