"""The twin of the arm (teleassist.twin): its closed loop settles where the paper's product of Gaussians says, checked
with gmr's NumPy GMR and the NumPy product, at a frame pose no demonstration used; following, bounds, refusals."""

from __future__ import annotations

import numpy as np
import pytest

from teleassist.fusion import fuse
from teleassist.model_file import load_task_model
from teleassist.paths import shipped_models_dir
from teleassist.robots.registry import make_robot
from teleassist.spaces import PLANAR, POSE, pose_distances, wrap_angle
from teleassist.twin import Twin

PLANAR_MODEL = shipped_models_dir() / "planar-ndt" / "v1.json"
SURFACE = np.array([0.25, 0.1, np.pi / 2 + 0.3])  # turned and moved from the demonstrations' surface


def near_surface_command(task) -> np.ndarray:
    """The world pose of the component with the tightest angle (the one at the surface), its angle turned 0.4 rad."""
    k = int(np.argmin(task.covariances[0][:, 2, 2]))
    world = PLANAR.from_local(task.means[0, k][None], *PLANAR.frame_from_pose(SURFACE))[0]
    world[2] = wrap_angle(world[2] + 0.4)
    return world


def test_the_twin_settles_at_the_product_of_the_model_and_the_operator() -> None:
    task = load_task_model(PLANAR_MODEL)
    twin = Twin(make_robot("planar"))
    twin.set_model(task)
    twin.set_frames(["surface"], SURFACE[None])
    command, covariance = near_surface_command(task), np.eye(3) * 1e-2
    assert twin.follow(command)
    for _ in range(300):  # 3 s, as the console's loop calls it: 10 ms at a time
        assert twin.advance(0.01, command, covariance) == 10
    assert twin.status == "assisted by planar-ndt v1" and twin.n_steps == 3000
    # Independent: gmr's GMR at the twin's position (NumPy, not the compiled tick) and the NumPy product, eq. (8)-(9)
    mean, cov = task.predict(SURFACE[None], twin.pose[:2])
    expected = fuse(PLANAR.subspace(["angle"]), mean[0], cov[0], command[2:], covariance[2:, 2:])
    assert expected.authority[0] > 0.9  # near the surface: the model holds the angle
    assert abs(wrap_angle(twin.pose[2] - expected.mean[0])) < np.radians(0.05)
    np.testing.assert_allclose(twin.pose[:2], command[:2], atol=1e-4)  # the operator's position
    np.testing.assert_allclose(twin.authority, [0.0, 0.0, expected.authority[0]], atol=1e-6)


def test_without_frames_or_model_the_operator_command_passes_through() -> None:
    task = load_task_model(PLANAR_MODEL)
    twin = Twin(make_robot("planar"))
    twin.set_model(task)
    twin.set_frames(["start"], np.zeros((1, 3)))  # not the model's frame
    command = near_surface_command(task)
    twin.follow(command - [0.0, 0.0, 0.2])
    for _ in range(300):
        twin.advance(0.01, command, np.eye(3) * 1e-2)
    assert "task frames ['surface'] not known yet" in twin.status
    assert max(pose_distances("planar", twin.pose, command)) < 1e-4 and np.all(twin.authority == 0.0)
    twin.set_model(None)
    twin.advance(0.01, command, np.eye(3) * 1e-2)
    assert twin.status.startswith("no task model")


def test_advance_keeps_the_remainder_and_bounds_a_late_call() -> None:
    twin = Twin(make_robot("planar"), max_steps=50)
    command = twin.pose.copy()
    assert twin.advance(0.0105, command, np.eye(3) * 1e-2) == 10
    assert twin.advance(0.0005, command, np.eye(3) * 1e-2) == 1  # 0.5 ms left over + 0.5 ms
    assert twin.advance(10.0, command, np.eye(3) * 1e-2) == 50  # a stalled caller: 50 steps, nothing owed
    assert twin.advance(0.0, command, np.eye(3) * 1e-2) == 0


def test_follow_places_an_arm_tool_and_refuses_what_it_cannot_reach() -> None:
    arm = make_robot("panda")
    twin = Twin(arm)
    target = POSE.exp(arm.tool_pose(), np.array([0.03, -0.02, 0.04, 0.1, -0.05, 0.2]))
    assert twin.follow(target)
    position, angle = pose_distances("pose", twin.pose, target)
    assert position < 1e-3 and angle < 1e-2
    assert not twin.follow(target)  # already there: nothing to do
    before = twin.pose.copy()
    assert not twin.follow(np.array([5.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0]))  # 5 m away: out of reach
    np.testing.assert_array_equal(twin.pose, before)


def test_refusals() -> None:
    twin = Twin(make_robot("planar"))
    with pytest.raises(ValueError, match="is for state space 'pose', the twin's arm moves in 'planar'"):
        twin.set_model(load_task_model(shipped_models_dir() / "baxter-ndt" / "v1.json"))
    with pytest.raises(ValueError, match="frame poses must be 1 finite poses of size 3"):
        twin.set_frames(["surface"], np.array([[0.0, np.nan, 0.0]]))
    with pytest.raises(ValueError, match="dt_s must be a positive number"):
        Twin(make_robot("planar"), dt_s=0.0)
