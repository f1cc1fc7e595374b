"""The two-frame plug task (frames ``base`` and ``socket``) closed at the library level on Baxter, without Zenoh.

An expert (:func:`teleassist.operator_scripts.plug_expert_script`) plugs in on eight random sockets carried by the
left arm, teleoperating the right arm at 1 kHz; the poses recorded at 100 Hz make the demonstrations; a TP-GMM
(K = 3: approach, insertion, hold; frames base and socket) is fitted and used as a virtual fixture, position ->
(position, orientation): the operator's Gaussian fused with the whole mixture (:func:`teleassist.fusion.
fuse_mixture`). An imprecise operator (:func:`teleassist.operator_scripts.plug_operator_script`, aiming
2 cm and 12 degrees off) then plugs into two sockets not seen in training, without and with assistance. Errors are
computed here with scipy's rotations from the socket pose, independently of :mod:`teleassist.metrics`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from teleassist import assist
from teleassist.assist import AssistConfig, AssistData, AssistModel, assist_tick, passthrough_tick
from teleassist.demonstrations import local_data, make_demonstration
from teleassist.lqr import tracking_gains
from teleassist.metrics import plug_comparison, plug_metrics
from teleassist.model_file import TaskModel
from teleassist.operator_scripts import (
    PLUG_OPERATOR_ORIENTATION_ERROR_DEG,
    PLUG_OPERATOR_POSITION_ERROR,
    plug_expert_script,
    plug_operator_script,
    sample,
)
from teleassist.robots import make_robot
from teleassist.robots.baxter import BASE_POSE, Baxter, plug_reach_poses
from teleassist.spaces import POSE
from teleassist.tpgmm import TPGMM

DT = 1e-3
RECORD_EVERY = 10
OPERATOR_COVARIANCE = np.diag([4e-4] * 3 + [1e-2] * 3)  # m^2, rad^2: the plug demo's operator
CONTROL_COST = 1e-2
N_DEMOS = 8
N_TEST = 2
FIXTURE = ("position", "orientation")


def _rotation(q: np.ndarray) -> Rotation:
    return Rotation.from_quat(np.asarray(q), scalar_first=True)


def _goal(socket: np.ndarray) -> tuple[np.ndarray, Rotation]:
    """The goal by hand: 2 cm along the socket axis, the plug's z axis into the socket (Exp(pi e_x))."""
    r = _rotation(socket[3:])
    return socket[:3] + r.apply([0.0, 0.0, 0.02]), r * Rotation.from_rotvec([math.pi, 0.0, 0.0])


@dataclass
class Run:
    t: np.ndarray
    states: np.ndarray
    commands: np.ndarray
    sockets: np.ndarray


def _drive(baxter: Baxter, t_script: np.ndarray, commands: np.ndarray, control) -> Run:
    """Play a script at 1 kHz; the arm starts at rest at its first pose where the right arm reaches it exactly (a
    few of the expert's tilted starts it does not: it then starts where it is and catches up)."""
    baxter.place_probe(commands[0])
    rows = []
    for k in range(round(t_script[-1] / DT) + 1):
        command = sample(t_script, commands, POSE, k * DT)
        reference, stiffness, damping = control(command)
        if k % RECORD_EVERY == 0:
            rows.append((k * DT, baxter.tool_pose(), command, baxter.frame_poses()["socket"]))
        baxter.step(DT, reference, stiffness, damping)
    return Run(*(np.array(c) for c in zip(*rows, strict=True)))


@dataclass
class Scenario:
    task: TaskModel
    training: list[np.ndarray]
    tests: list[np.ndarray]
    runs: list[dict[str, Run]]


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    baxter = make_robot("baxter-plug")
    rng = np.random.default_rng(0)
    sockets = [baxter.random_reachable_surface_pose(rng) for _ in range(N_DEMOS + N_TEST)]
    kp, kd = tracking_gains(np.linalg.inv(OPERATOR_COVARIANCE), CONTROL_COST, DT,
                            min_variance=AssistConfig().min_variance)
    demos = []
    for i, socket in enumerate(sockets[:N_DEMOS]):
        assert baxter.place_frame("socket", socket).success
        run = _drive(baxter, *plug_expert_script(socket, rng), lambda c: (c, kp, kd))
        base = np.tile(baxter.frame_poses()["base"], (len(run.t), 1))
        demos.append(make_demonstration(POSE, run.t, run.states, {"base": base, "socket": run.sockets}, f"plug-{i}"))
    X, phase, _ = local_data(demos, ["base", "socket"])
    gmm = TPGMM(POSE, n_components=3, init_params="time", random_state=0).fit(X, phase)
    task = TaskModel("plug-test", 1, POSE, ("base", "socket"), ("position",), FIXTURE, gmm.weights_, gmm.means_,
                     gmm.covariances_)
    model = AssistModel.build(task, AssistConfig(dt_s=DT, control_cost=CONTROL_COST))
    assert model.fuse.func is assist._fuse_fixture_compiled  # the compiled pose fixture
    data = AssistData.for_model(model)
    runs = []
    for socket in sockets[N_DEMOS:]:
        assert baxter.place_frame("socket", socket).success
        frames = np.stack([baxter.frame_poses()["base"], baxter.frame_poses()["socket"]])
        script = plug_operator_script(socket, np.random.default_rng(1))

        def unassisted(command):
            passthrough_tick(model, data, command, OPERATOR_COVARIANCE)
            return data.reference, data.stiffness, data.damping

        def assisted(command, frames=frames):
            assist_tick(model, data, frames, baxter.tool_pose(), command, OPERATOR_COVARIANCE)
            return data.reference, data.stiffness, data.damping

        runs.append({"unassisted": _drive(baxter, *script, unassisted), "assisted": _drive(baxter, *script, assisted)})
    return Scenario(task, sockets[:N_DEMOS], sockets[N_DEMOS:], runs)


def test_the_base_frame_is_fixed_and_the_socket_is_carried():
    baxter = make_robot("baxter-plug")
    frames = baxter.frame_poses()
    assert list(frames) == ["base", "socket"]
    np.testing.assert_array_equal(frames["base"], BASE_POSE)
    socket = np.array([0.58, -0.02, -0.2, 1.0, 0.0, 0.0, 0.0])
    assert baxter.place_frame("socket", socket).success
    np.testing.assert_allclose(baxter.frame_poses()["socket"][:3], socket[:3], atol=2e-4)
    np.testing.assert_array_equal(baxter.frame_poses()["base"], BASE_POSE)
    with pytest.raises(KeyError, match=r"unknown task frame 'base' \('base' is fixed\): the left arm carries"):
        baxter.set_frame_target("base", socket)
    with pytest.raises(ValueError, match=r"task must be one of 'ndt', 'plug', got 'weld'"):
        Baxter(baxter.model, task="weld")


def test_plug_reach_poses_end_at_the_goal():
    socket = np.array([0.6, 0.0, -0.2, *Rotation.from_rotvec([0.1, -0.2, 0.05]).as_quat(scalar_first=True)])
    poses, labels = plug_reach_poses(socket)
    assert len(poses) == len(labels) == 11 and labels[-1] == "goal"
    p, r = _goal(socket)
    np.testing.assert_allclose(poses[-1, :3], p, atol=1e-12)
    assert (_rotation(poses[-1, 3:]) * r.inv()).magnitude() < 1e-9


def test_the_operator_script_aims_off_the_goal():
    socket = np.array([0.6, 0.0, -0.2, 1.0, 0.0, 0.0, 0.0])
    t, commands = plug_operator_script(socket, np.random.default_rng(0))
    p, r = _goal(socket)
    end = commands[t >= t[-1] - 0.5]
    error = np.linalg.norm(end[:, :3] - p, axis=1)
    assert np.all(np.abs(error - PLUG_OPERATOR_POSITION_ERROR) < 0.005)
    angle = np.degrees((_rotation(end[:, 3:]) * r.inv()).magnitude())
    assert np.all(np.abs(angle - PLUG_OPERATOR_ORIENTATION_ERROR_DEG) < 2.0)


def test_the_model_is_free_in_the_approach_and_tight_at_the_socket(scenario):
    """In the socket frame, one component sits at the goal with millimetre and degree spreads; the other is wide."""
    heights = scenario.task.means[1, :, 2]
    goal, approach = int(np.argmin(heights)), int(np.argmax(heights))
    assert abs(heights[goal] - 0.02) < 0.01 and heights[approach] > 0.1
    goal_std = np.sqrt(np.diag(scenario.task.covariances[1, goal]))
    approach_std = np.sqrt(np.diag(scenario.task.covariances[1, approach]))
    assert np.all(goal_std[:3] < 0.015) and np.all(np.degrees(goal_std[3:]) < 5.0)
    assert np.all(approach_std[:3] > 0.03)


def test_assistance_plugs_in_on_sockets_not_seen_in_training(scenario):
    for socket in scenario.tests:
        assert min(np.linalg.norm(socket[:3] - s[:3]) for s in scenario.training) > 0.005
    for socket, runs in zip(scenario.tests, scenario.runs, strict=True):
        p_goal, r_goal = _goal(socket)
        final = {}
        for name, run in runs.items():
            end = run.t >= run.t[-1] - 0.5
            position = np.linalg.norm(run.states[end, :3] - p_goal, axis=1).mean()
            angle = np.degrees((_rotation(run.states[end, 3:]) * r_goal.inv()).magnitude()).mean()
            final[name] = (position, angle)
        (pu, au), (pa, aa) = final["unassisted"], final["assisted"]
        assert pu > 0.015 and au > 10.0  # the operator's aim, followed
        assert pa < 0.5 * pu and pa < 0.01, final  # within a centimetre of the goal
        assert aa < 0.3 * au and aa < 3.0, final
        # The library's metrics agree with the errors computed here.
        metrics = {n: plug_metrics(socket, r.t, r.states, r.t, r.commands) for n, r in runs.items()}
        assert metrics["assisted"]["final"]["position_error_mean_m"] == pytest.approx(pa, rel=0.05)
        verdict = plug_comparison(metrics["unassisted"], metrics["assisted"])
        assert verdict["assistance_helps_final"] and verdict["approach_free"], verdict


def test_the_approach_follows_the_operator(scenario):
    """Far from the socket (more than 0.1 m) the assisted arm stays within a few centimetres of the operator."""
    for socket, runs in zip(scenario.tests, scenario.runs, strict=True):
        p_goal, _ = _goal(socket)
        run = runs["assisted"]
        far = np.linalg.norm(run.states[:, :3] - p_goal, axis=1) > 0.1
        assert far.sum() > 100
        deviation = np.linalg.norm(run.states[far, :3] - run.commands[far, :3], axis=1)
        assert math.sqrt(np.mean(deviation**2)) < 0.03
