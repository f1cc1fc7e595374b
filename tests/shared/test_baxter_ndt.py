"""The paper's Baxter NDT scenario (SSRR 2016, Sec. V, Figs. 4-5) closed at the library level, without Zenoh.

The frame conventions, the shoulder springs and the joint saturation of :mod:`teleassist.robots.baxter` are checked
against independent references (hand-composed placements, the potential energy, scipy's least squares, the
unsaturated operational-space law written out). Then the whole scenario runs once (module fixture): an expert
(:func:`teleassist.operator_scripts.expert_script`) teleoperates the right arm at 1 kHz on three random surfaces,
the probe and surface poses recorded at 100 Hz make the demonstrations, a TP-GMM (K = 2, frame ``surface``,
position -> orientation) is fitted on their local data (eq. 1), and the paper's operator
(:func:`teleassist.operator_scripts.paper_script`: down to the surface and back up while moving along it, the
probe pointing straight down) runs twice on a fourth surface, without and with assistance (eqs. 2-9 and the LQR).
The errors are computed here with scipy's rotations, not with the library's quaternions.
"""

from __future__ import annotations

import logging
import math
import time
from dataclasses import dataclass

import numpy as np
import pinocchio as pin
import pytest
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from teleassist.assist import AssistConfig, AssistData, AssistModel, assist_tick, passthrough_tick
from teleassist.demonstrations import local_data, make_demonstration
from teleassist.lqr import tracking_gains
from teleassist.model_file import TaskModel
from teleassist.operator_scripts import (
    DOWNWARD_ORIENTATION,
    EXPERT_POSE_APPROACH_S,
    EXPERT_POSE_TIME_SCALE,
    expert_script,
    paper_script,
    sample,
)
from teleassist.robots.baxter import (
    Baxter,
    BaxterModel,
    arm_clearance,
    build_baxter_model,
    probe_reach_poses,
    shoulder_spring_torque,
)
from teleassist.spaces import PLANAR, POSE
from teleassist.synthetic import ndt_probe_orientation, planar_ndt_demonstrations, pose_ndt_demonstrations
from teleassist.tpgmm import TPGMM

logger = logging.getLogger(__name__)

DT = 1e-3  # s: the arm simulation's 1 kHz
RECORD_EVERY = 10  # ticks: demonstrations and runs are recorded at 100 Hz
OPERATOR_COVARIANCE = 1e-2 * np.eye(6)  # the operator's Gaussian (m^2, rad^2)
CONTROL_COST = 1e-2  # r of the LQR
N_DEMOS = 3
SEED = 0
LEFT, RIGHT = slice(0, 7), slice(7, 14)
TASK_ROTATION = Rotation.from_quat(ndt_probe_orientation(), scalar_first=True)  # 45 degrees to the surface


def _rotation(quaternions: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(quaternions), scalar_first=True)


def _angle_deg(a: Rotation, b: Rotation) -> np.ndarray:
    """Geodesic angle between rotations, in degrees (scipy only)."""
    return np.degrees((a * b.inv()).magnitude())


@pytest.fixture(scope="module")
def baxter_model() -> BaxterModel:
    return build_baxter_model()


# -- conventions -------------------------------------------------------------------------------------------


def test_surface_normal_points_up_and_the_probe_down_at_home(baxter_model):
    baxter = Baxter(baxter_model)
    surface = _rotation(baxter.frame_poses()["surface"][3:])
    normal = surface.apply([0.0, 0.0, 1.0])
    assert normal[2] > math.cos(math.radians(6.0))  # the side the probe works from is up
    probe = _rotation(baxter.tool_pose()[3:])
    assert _angle_deg(probe, _rotation(DOWNWARD_ORIENTATION)) < 6.0  # home is the paper's operator orientation
    # A probe at the task orientation above the surface points into it at 45 degrees.
    axis = (surface * TASK_ROTATION).apply([0.0, 0.0, 1.0])
    assert math.degrees(math.acos(-axis @ normal)) == pytest.approx(45.0, abs=1e-9)
    # The scanned patch lies between the arms, 0.30 m to the right of the left hand.
    left_hand = baxter._data.oMf[baxter_model.model.getFrameId("left_gripper")].translation
    origin = baxter.frame_poses()["surface"][:3]
    assert abs(origin[1]) < 0.01 and left_hand[1] - origin[1] == pytest.approx(0.30, abs=0.01)


def test_shoulder_springs_hold_the_home_shaped_arm_at_any_shoulder_angle(baxter_model):
    """Against the potential energy: the spring torque at s1 is dV/ds1 of the arm in its home shape."""
    model, data = baxter_model.model, baxter_model.model.createData()
    out = np.empty(14)
    for s1 in np.linspace(-2.0, 1.0, 7):  # rad
        q = baxter_model.q_home.copy()
        q[[1, 8]] = s1
        eps = 1e-6
        gradient = np.empty(14)
        for i in range(14):
            step = np.zeros(14)
            step[i] = eps
            energy_up = pin.computePotentialEnergy(model, data, q + step)
            energy_down = pin.computePotentialEnergy(model, data, q - step)
            gradient[i] = (energy_up - energy_down) / (2 * eps)
        spring = shoulder_spring_torque(baxter_model, q, out)
        np.testing.assert_allclose(spring[[1, 8]], gradient[[1, 8]], atol=1e-6)
        assert np.all(spring[[0, 2, 3, 4, 5, 6, 7, 9, 10, 11, 12, 13]] == 0.0)
    unsprung = build_baxter_model(shoulder_springs=False)
    np.testing.assert_array_equal(shoulder_spring_torque(unsprung, baxter_model.q_home, out), 0.0)


def test_unsaturated_control_is_the_operational_space_law(baxter_model):
    """Away from every bound, the torque is tau = J^T Lambda (a - J a0) + M a0 + C qdot + g - spring + B qdot."""
    baxter = Baxter(baxter_model)
    rng = np.random.default_rng(1)
    q = baxter_model.q_home.copy()
    q[RIGHT] += rng.uniform(-0.2, 0.2, 7)
    v = np.zeros(14)
    v[RIGHT] = rng.uniform(-0.2, 0.2, 7)
    baxter.set_state(q, v)
    target = baxter.tool_pose()
    target[:3] += [0.01, -0.02, 0.015]
    K, D = 100.0 * np.eye(6), 14.0 * np.eye(6)
    report = baxter.step(DT, target, K, D)
    assert not (report.velocity_limited or report.joint_limited or report.effort_limited)

    model, data = baxter_model.model, baxter_model.model.createData()
    pin.computeJointJacobians(model, data, q)
    pin.updateFramePlacements(model, data)
    placement = data.oMf[baxter_model.probe_frame_id]
    J = pin.getFrameJacobian(model, data, baxter_model.probe_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, RIGHT]
    M = pin.crba(model, data, q)[RIGHT, RIGHT]
    M += DT * np.diag(baxter_model.joint_damping[RIGHT])  # the plant's implicit damping, which the control inverts
    error = np.concatenate((target[:3] - placement.translation,
                            (_rotation(target[3:]) * Rotation.from_matrix(placement.rotation).inv()).as_rotvec()))
    a = K @ error - D @ (J @ v[RIGHT])
    Minv = np.linalg.inv(M)
    A = J @ Minv @ J.T
    Lambda = np.linalg.solve(A @ A + baxter.inertia_damping**2 * np.eye(6), A)
    a0 = baxter.null_stiffness * (baxter_model.q_home[RIGHT] - q[RIGHT]) - baxter.null_damping * v[RIGHT]
    h = pin.rnea(model, data, q, v, np.zeros(14))[RIGHT]  # C qdot + g
    spring = shoulder_spring_torque(baxter_model, q, np.empty(14))[RIGHT]
    expected = J.T @ Lambda @ (a - J @ a0) + M @ a0 + h - spring + baxter_model.joint_damping[RIGHT] * v[RIGHT]
    np.testing.assert_allclose(baxter.commanded_effort()[RIGHT], expected, rtol=1e-9, atol=1e-9)


def test_saturation_keeps_the_arm_within_its_limits_and_it_recovers(baxter_model):
    """An unreachable, stiff, rotated reference: the controller stops the joints at its own bounds (flagged) below
    the URDF's velocity limits, so the plant never has to clip one, the elbow stays bent, and the arm comes back
    when the reference does."""
    baxter = Baxter(baxter_model)
    start = baxter.tool_pose()
    target = start.copy()
    target[:3] += [0.6, 0.3, 0.3]  # out of reach
    target[3:] = (Rotation.from_rotvec([0.0, 1.2, 0.0]) * _rotation(start[3:])).as_quat(scalar_first=True)
    K, D = 400.0 * np.eye(6), 40.0 * np.eye(6)
    flags = np.zeros(2, dtype=int)
    bound = (baxter.velocity_margin + 0.01) * baxter_model.velocity_limit[RIGHT]  # rad/s
    for _ in range(2000):
        report = baxter.step(DT, target, K, D)
        flags += (report.velocity_limited, report.joint_limited)
        v, q = baxter.joint_velocities()[RIGHT], baxter.joint_positions()[RIGHT]
        assert np.all(np.abs(v) <= bound), v
        assert q[3] >= baxter.elbow_min - 0.01  # rad: e1, never straight
        assert np.all(q >= baxter_model.lower[RIGHT]) and np.all(q <= baxter_model.upper[RIGHT])
    assert flags[0] > 0 and flags[1] > 0  # it saturated, and said so
    # Back to the start: the arm returns and settles.
    for _ in range(4000):
        baxter.step(DT, start, 100.0 * np.eye(6), 20.0 * np.eye(6))
    pose = baxter.tool_pose()
    assert np.linalg.norm(pose[:3] - start[:3]) < 2e-3
    assert _angle_deg(_rotation(pose[3:]), _rotation(start[3:])) < 0.5
    assert np.abs(baxter.joint_velocities()).max() < 1e-2


def test_place_frame_and_place_probe_put_the_arms_at_rest(baxter_model):
    baxter = Baxter(baxter_model)
    surface = np.array([0.58, -0.02, -0.2, 1.0, 0.0, 0.0, 0.0])
    assert baxter.place_frame("surface", surface).success
    got = baxter.frame_poses()["surface"]
    np.testing.assert_allclose(got[:3], surface[:3], atol=2e-4)
    assert _angle_deg(_rotation(got[3:]), _rotation(surface[3:])) < 0.1
    probe = np.concatenate((surface[:3] + np.array([0.0, 0.0, 0.2]), (_rotation(surface[3:]) * TASK_ROTATION).as_quat(
        scalar_first=True)))
    assert baxter.place_probe(probe).success
    np.testing.assert_allclose(baxter.tool_pose()[:3], probe[:3], atol=2e-4)
    assert np.all(baxter.joint_velocities() == 0.0)
    np.testing.assert_allclose(baxter.frame_poses()["surface"][:3], surface[:3], atol=2e-4)  # left arm kept
    result = baxter.place_probe(np.array([2.0, -1.5, 0.5, 1.0, 0.0, 0.0, 0.0]))
    assert not result.success and "out of the right arm's reach" in result.message
    with pytest.raises(ValueError, match=r"pose must be a finite \(p, q\) of shape \(7,\)"):
        baxter.place_probe(np.zeros(7))


# -- reachable surfaces ------------------------------------------------------------------------------------


def test_random_surfaces_are_held_by_the_left_arm_and_reachable_by_the_right(baxter_model):
    """Box, tilt, left-arm reach, and the probe envelope solved again by scipy's bounded least squares."""
    baxter = Baxter(baxter_model)
    rng = np.random.default_rng(3)
    model, data = baxter_model.model, baxter_model.model.createData()
    lower = baxter_model.lower[RIGHT].copy()
    lower[3] = baxter.elbow_min
    upper = baxter_model.upper[RIGHT]

    def residual(x: np.ndarray, pose: np.ndarray, q: np.ndarray) -> np.ndarray:
        q = q.copy()
        q[RIGHT] = x
        pin.framesForwardKinematics(model, data, q)
        placement = data.oMf[baxter_model.probe_frame_id]
        rotation = _rotation(pose[3:]) * Rotation.from_matrix(placement.rotation).inv()
        return np.concatenate((pose[:3] - placement.translation, rotation.as_rotvec()))

    def jacobian(x: np.ndarray, pose: np.ndarray, q: np.ndarray) -> np.ndarray:
        """Minus the world-aligned probe Jacobian: exact for the position, first order for the rotation."""
        q = q.copy()
        q[RIGHT] = x
        pin.computeJointJacobians(model, data, q)
        pin.updateFramePlacements(model, data)
        return -pin.getFrameJacobian(model, data, baxter_model.probe_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, RIGHT]

    for _ in range(1):
        surface = baxter.random_reachable_surface_pose(rng)
        assert np.all(surface[:3] >= baxter.surface_low) and np.all(surface[:3] <= baxter.surface_high)
        assert _angle_deg(_rotation(surface[3:]), Rotation.identity()) <= 30.0 + 1e-9
        result = baxter.place_frame("surface", surface)
        assert result.success, result.message
        q = baxter_model.q_home.copy()
        q[LEFT] = baxter.joint_positions()[LEFT]
        poses, labels = probe_reach_poses(surface)
        assert len(poses) == len(labels) == 9 + 12 + 4
        x = baxter_model.q_home[RIGHT].copy()
        for pose, label in zip(poses, labels, strict=True):
            fit = least_squares(residual, x, jac=jacobian, bounds=(lower, upper), args=(pose, q))
            assert np.linalg.norm(fit.fun[:3]) < 1e-3 and np.linalg.norm(fit.fun[3:]) < 5e-3, label
            x = fit.x
            q_solved = q.copy()
            q_solved[RIGHT] = x
            assert arm_clearance(baxter_model, data, q_solved) > 0.1, label  # no obvious collision


def test_a_surface_the_right_arm_cannot_scan_is_rejected(baxter_model):
    baxter = Baxter(baxter_model)
    far = np.array([0.85, -0.15, -0.05, 1.0, 0.0, 0.0, 0.0])  # the left arm holds it, the probe cannot scan it
    report = baxter.probe_reach(far)
    assert not report.success and report.failed_pose and report.message
    with pytest.raises(RuntimeError, match=r"no surface pose in the box .* was reachable by both arms"):
        Baxter(baxter_model, surface_low=(0.9, 0.3, 0.2), surface_high=(1.0, 0.4, 0.3)).random_reachable_surface_pose(
            np.random.default_rng(0), max_tries=5)


# -- the operator scripts ----------------------------------------------------------------------------------


def test_expert_script_is_the_synthetic_demonstration_slowed_down_for_baxter():
    surface = np.array([0.58, -0.02, -0.2, 1.0, 0.0, 0.0, 0.0])
    t, commands = expert_script(POSE, surface, np.random.default_rng(5))
    demo = pose_ndt_demonstrations(np.random.default_rng(5), 1, surface_pose=surface, mix_signs=False,
                                   approach_duration_s=EXPERT_POSE_APPROACH_S)[0]
    np.testing.assert_allclose(t, EXPERT_POSE_TIME_SCALE * demo.t, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(commands, demo.X)
    speed = np.linalg.norm(np.diff(commands[:, :3], axis=0), axis=1) / np.diff(t)
    assert speed.max() < 0.5  # m/s: what Baxter's 1.5 rad/s shoulder joints allow at the probe
    # planar: unchanged, the generator's own demonstration
    t, commands = expert_script(PLANAR, np.array([0.1, 0.2, 0.3]), np.random.default_rng(5))
    demo = planar_ndt_demonstrations(np.random.default_rng(5), 1, surface_pose=np.array([0.1, 0.2, 0.3]))[0]
    np.testing.assert_array_equal(t, demo.t)
    np.testing.assert_array_equal(commands, demo.X)


# -- the scenario ------------------------------------------------------------------------------------------


@dataclass
class Run:
    """One run of the right arm, recorded at 100 Hz."""

    t: np.ndarray  # s
    states: np.ndarray  # (n, 7) measured probe poses
    references: np.ndarray  # (n, 7) references sent to the arm
    commands: np.ndarray  # (n, 7) the operator's commands
    surface: np.ndarray  # (n, 7) surface poses
    n_ticks: int
    flags: dict[str, int]

    def local(self) -> tuple[np.ndarray, Rotation]:
        """Heights above the surface (m) and probe orientations in the surface frame (eq. 1, with scipy)."""
        surface = _rotation(self.surface[:, 3:])
        heights = surface.inv().apply(self.states[:, :3] - self.surface[:, :3])[:, 2]
        return heights, surface.inv() * _rotation(self.states[:, 3:])

    def tracking_error(self) -> np.ndarray:
        """Distance between the probe and the reference it was given, in m."""
        return np.linalg.norm(self.states[:, :3] - self.references[:, :3], axis=1)


def _drive(baxter: Baxter, t_script: np.ndarray, commands: np.ndarray, control) -> Run:
    """Play a script at 1 kHz from its first pose (the arm placed there at rest): control(command) -> gains."""
    assert baxter.place_probe(commands[0]).success
    n_ticks = round(t_script[-1] / DT) + 1
    rows = []
    flags = dict(effort_limited=0, joint_limited=0, velocity_limited=0, near_singular=0)
    for k in range(n_ticks):
        command = sample(t_script, commands, POSE, k * DT)
        reference, stiffness, damping = control(command)
        if k % RECORD_EVERY == 0:
            rows.append((k * DT, baxter.tool_pose(), reference.copy(), command, baxter.frame_poses()["surface"]))
        report = baxter.step(DT, reference, stiffness, damping)
        for name in flags:
            flags[name] += getattr(report, name)
    t, states, references, commands_, surfaces = (np.array(column) for column in zip(*rows, strict=True))
    return Run(t, states, references, commands_, surfaces, n_ticks, flags)


@dataclass
class Scenario:
    demos: list[Run]
    task: TaskModel
    test_surface: np.ndarray
    training_surfaces: list[np.ndarray]
    unassisted: Run
    assisted: Run
    passthrough_gains_match: bool
    wall_s: float


@pytest.fixture(scope="module")
def scenario(baxter_model) -> Scenario:
    return run_scenario(baxter_model)


def run_scenario(baxter_model: BaxterModel) -> Scenario:
    """Record the demonstrations, fit the model and run the paper's operator without and with it."""
    wall = time.perf_counter()
    baxter = Baxter(baxter_model)
    rng = np.random.default_rng(SEED)
    surfaces = [baxter.random_reachable_surface_pose(rng) for _ in range(N_DEMOS + 1)]
    training_surfaces, test_surface = surfaces[:N_DEMOS], surfaces[N_DEMOS]

    # Demonstrations: no model, the reference is the operator's command, gains from the operator's covariance.
    stiffness, damping = tracking_gains(np.linalg.inv(OPERATOR_COVARIANCE), CONTROL_COST, DT,
                                        min_variance=AssistConfig().min_variance)
    demos, recorded = [], []
    for i, surface in enumerate(training_surfaces):
        assert baxter.place_frame("surface", surface).success
        t_script, commands = expert_script(POSE, surface, rng)
        run = _drive(baxter, t_script, commands, lambda command: (command, stiffness, damping))
        demos.append(run)
        recorded.append(make_demonstration(POSE, run.t, run.states, {"surface": run.surface}, f"expert-{i}"))

    # TP-GMM (K = 2: near and far) on the local data; the time split initialises one component per phase.
    X_local, phase, _ = local_data(recorded, ["surface"])
    gmm = TPGMM(POSE, n_components=2, init_params="time", random_state=0).fit(X_local, phase)
    task = TaskModel("baxter-ndt-test", 1, POSE, ("surface",), ("position",), ("orientation",),
                     gmm.weights_, gmm.means_, gmm.covariances_)
    model = AssistModel.build(task, AssistConfig(dt_s=DT, control_cost=CONTROL_COST))
    data = AssistData.for_model(model)

    assert baxter.place_frame("surface", test_surface).success
    frames = test_surface[None, :]
    t_script, commands = paper_script(POSE, test_surface)
    match = []

    def unassisted(command: np.ndarray):
        passthrough_tick(model, data, command, OPERATOR_COVARIANCE)
        match.append(np.allclose(data.stiffness, stiffness, atol=1e-9) and np.allclose(data.damping, damping,
                                                                                          atol=1e-9))
        return data.reference, data.stiffness, data.damping

    def assisted(command: np.ndarray):
        assist_tick(model, data, frames, baxter.tool_pose(), command, OPERATOR_COVARIANCE)
        return data.reference, data.stiffness, data.damping

    runs = [_drive(baxter, t_script, commands, control) for control in (unassisted, assisted)]
    wall = time.perf_counter() - wall
    logger.info("Baxter NDT scenario: %.1f s of wall time for %d ticks", wall,
                sum(r.n_ticks for r in demos) + sum(r.n_ticks for r in runs))
    return Scenario(demos, task, test_surface, training_surfaces, runs[0], runs[1], all(match), wall)


def test_scenario_tests_on_a_surface_not_in_training(scenario):
    for surface in scenario.training_surfaces:
        assert np.linalg.norm(surface[:3] - scenario.test_surface[:3]) > 0.01
    assert scenario.passthrough_gains_match  # passthrough_tick gives the demonstrations' gains


def test_the_expert_is_tracked_and_the_model_learns_near_and_far(scenario):
    for run in scenario.demos:
        error = run.tracking_error()
        assert math.sqrt(np.mean(error**2)) < 0.04, f"demonstration tracking RMS {np.sqrt(np.mean(error**2)):.3f} m"
        for name, count in run.flags.items():
            assert count < 0.2 * run.n_ticks, f"{name} in {count} of {run.n_ticks} ticks"
    heights = scenario.task.means[0, :, 2]
    near, far = int(np.argmin(heights)), int(np.argmax(heights))
    assert heights[near] < 0.05 < 0.25 < heights[far]
    task_std = np.degrees(np.sqrt(np.diag(scenario.task.covariances[0, near])[3:]))
    far_std = np.degrees(np.sqrt(np.diag(scenario.task.covariances[0, far])[3:]))
    assert np.all(task_std < 3.0) and np.all(far_std > 8.0)  # Fig. 4(c): tight near, wide far
    mean_near = _rotation(scenario.task.means[0, near, 3:])
    assert _angle_deg(mean_near, TASK_ROTATION) < 3.0


def test_near_the_surface_the_assisted_probe_takes_the_task_orientation(scenario):
    """Fig. 5: near the surface the probe turns to 45 degrees; unassisted it keeps the operator's orientation."""
    heights_a, local_a = scenario.assisted.local()
    heights_u, local_u = scenario.unassisted.local()
    near_a, near_u = heights_a < 0.05, heights_u < 0.05
    assert near_a.sum() > 100 and near_u.sum() > 100  # about 1.8 s near the surface in each run
    error_a = _angle_deg(local_a[near_a], TASK_ROTATION)
    error_u = _angle_deg(local_u[near_u], TASK_ROTATION)
    assert np.sqrt(np.mean(error_a**2)) < 5.0 and error_a.max() < 7.0
    assert np.sqrt(np.mean(error_u**2)) > 40.0  # the operator's straight-down probe: 45 degrees off
    assert heights_a.min() > 0.0 and heights_u.min() > 0.0  # the probe stays above the surface


def test_far_from_the_surface_the_assisted_probe_follows_the_operator(scenario):
    """Fig. 5: far from the surface the operator's orientation is followed; what remains is the learned far
    component's pull, whose spread three demonstrations estimate only roughly (a few to ten degrees)."""
    for run, bound in ((scenario.unassisted, 2.0), (scenario.assisted, 12.0)):
        heights, _ = run.local()
        far = heights > 0.25
        assert far.sum() > 200
        deviation = _angle_deg(_rotation(run.states[far, 3:]), _rotation(run.commands[far, 3:]))
        assert np.sqrt(np.mean(deviation**2)) < bound
    heights, _ = scenario.assisted.local()
    near = heights < 0.05
    correction_near = _angle_deg(_rotation(scenario.assisted.states[near, 3:]),
                                 _rotation(scenario.assisted.commands[near, 3:]))
    assert np.mean(correction_near) > 40.0  # near, the model overrides the operator by the 45 degrees


def test_the_arm_tracks_the_fused_reference_within_its_limits(scenario):
    for run in (scenario.unassisted, scenario.assisted):
        error = run.tracking_error()
        assert math.sqrt(np.mean(error**2)) < 0.03, f"tracking RMS {math.sqrt(np.mean(error**2)):.3f} m"
        assert error.max() < 0.15
        for name, count in run.flags.items():
            assert count < 0.15 * run.n_ticks, f"{name} in {count} of {run.n_ticks} ticks"
    assert all(count == 0 for count in scenario.unassisted.flags.values())
