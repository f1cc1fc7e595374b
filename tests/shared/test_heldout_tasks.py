"""Tests of teleassist.heldout_tasks: seeded held-out tasks, their ground truth and the independent scorer."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

import teleassist
from teleassist import heldout_tasks as ht
from teleassist import quaternion as quat
from teleassist.demonstrations import local_data
from teleassist.spaces import POSE, wrap_angle
from teleassist.tpgmm import TPGMM

# Small versions of every kind, so that the whole file stays fast.
SMALL = {
    "surface": ht.TaskSpec("surface-small", "surface", 4, "low", 20.0, seed=11, n_tests=3, n_queries=10),
    "valve": ht.TaskSpec("valve-small", "valve", 4, "low", 60.0, seed=12, n_tests=3, n_queries=10),
    "slot": ht.TaskSpec("slot-small", "slot", 3, "low", 30.0, seed=13, n_tests=3, n_queries=10),
    "planar-wrap": ht.TaskSpec("wrap-small", "planar-wrap", 4, "high", 0.0, seed=14, n_tests=3, n_queries=10),
}
KINDS = sorted(SMALL)


@pytest.fixture(scope="module")
def tasks() -> dict[str, ht.HeldoutTask]:
    return {kind: ht.make_task(spec) for kind, spec in SMALL.items()}


def positions(task: ht.HeldoutTask, X: np.ndarray) -> np.ndarray:
    return X[:, :3] if task.space is POSE else X[:, :2]


def output_errors_deg(task: ht.HeldoutTask, X: np.ndarray, truth: np.ndarray) -> np.ndarray:
    if task.space is POSE:
        return np.degrees(quat.angle_between(X[:, 3:], truth))
    return np.degrees(np.abs(wrap_angle(X[:, 2] - truth[:, 0])))


# ---- the generator ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kind", KINDS)
def test_same_seed_same_task_other_seed_other_task(kind: str, tasks: dict) -> None:
    a, b = tasks[kind], ht.make_task(SMALL[kind])
    other = ht.make_task(dataclasses.replace(SMALL[kind], seed=SMALL[kind].seed + 100))
    assert len(a.demos) == len(b.demos) == SMALL[kind].n_demos
    for da, db in zip(a.demos, b.demos, strict=True):
        np.testing.assert_array_equal(da.X, db.X)
        np.testing.assert_array_equal(da.t, db.t)
        for f in a.frame_names:
            np.testing.assert_array_equal(da.frames[f], db.frames[f])
    np.testing.assert_array_equal(a.test_frame_poses, b.test_frame_poses)
    np.testing.assert_array_equal(a.test_queries, b.test_queries)
    assert not np.array_equal(a.demos[0].X[:50], other.demos[0].X[:50])
    assert not np.array_equal(a.test_frame_poses, other.test_frame_poses)


@pytest.mark.parametrize("kind", KINDS)
def test_sampled_at_100_hz_with_varying_durations(kind: str, tasks: dict) -> None:
    task = tasks[kind]
    for demo in task.demos:
        np.testing.assert_allclose(np.diff(demo.t), 0.01, rtol=1e-9)
        # smooth, as a person moves: no position step above 2 cm per sample (2 m/s)
        assert np.max(np.linalg.norm(np.diff(positions(task, demo.X), axis=0), axis=1)) < 0.02
    assert len({d.n_samples for d in task.demos}) > 1


@pytest.mark.parametrize("kind", KINDS)
def test_demonstrations_obey_their_constraint_in_the_zones(kind: str, tasks: dict) -> None:
    task = tasks[kind]
    ori_std_deg = ht.NOISE_LEVELS[task.spec.noise][0]
    counts = np.zeros(len(task.zones), dtype=int)
    for demo, poses in zip(task.demos, task.training_frame_poses(), strict=True):
        truth, inside = task.required_output(poses, positions(task, demo.X))
        errors = output_errors_deg(task, demo.X[inside], truth[inside])
        # the noise is smooth Gaussian noise of ori_std_deg per axis: 5 standard deviations of a 3-D norm
        assert errors.max() < 5.0 * ori_std_deg * math.sqrt(3.0 if task.space is POSE else 1.0)
        assert np.all(np.isnan(truth[~inside]))
        for z, zone in enumerate(task.zones):
            local = task.local_positions(poses, positions(task, demo.X), zone.frame)
            counts[z] += np.all((local >= zone.lower) & (local <= zone.upper), axis=1).sum()
    assert np.all(counts >= 20 * len(task.demos))  # every zone is demonstrated (>= 0.2 s per demonstration)
    # and outside the zones the tool is free: far from them its output differs widely from the constraint's
    if task.spec.kind in ("surface", "planar-wrap"):
        demo, poses = task.demos[0], task.training_frame_poses()[0]
        far = task.local_positions(poses, positions(task, demo.X), 0)[:, -1] > 0.2
        zone = task.zones[0]
        if task.space is POSE:
            constrained = np.broadcast_to(quat.multiply(poses[0, 3:], zone.output), (far.sum(), 4))
        else:
            constrained = np.full((far.sum(), 1), poses[0, 2] + zone.output[0])
        assert np.median(output_errors_deg(task, demo.X[far], constrained)) > 10.0


@pytest.mark.parametrize("angle_deg", [20.0, 60.0, 90.0])  # the three surface angles of the benchmark
def test_surface_tool_meets_the_surface_at_its_angle(angle_deg: float) -> None:
    task = ht.make_task(dataclasses.replace(SMALL["surface"], angle_deg=angle_deg))
    for demo, poses in zip(task.demos, task.training_frame_poses(), strict=True):
        _, inside = task.required_output(poses, demo.X[:, :3])
        # independent geometry: the angle between the tool's z axis and the surface plane (normal = frame z axis)
        axis = quat.matrix_from_quaternion(demo.X[inside, 3:])[:, :, 2]
        normal = quat.matrix_from_quaternion(poses[0, 3:])[:, 2]
        mean_axis = axis.mean(axis=0) / np.linalg.norm(axis.mean(axis=0))  # the noise averages out (no bias at 90)
        to_plane = np.degrees(np.arcsin(np.clip(-mean_axis @ normal, -1.0, 1.0)))  # > 0: pointing into the surface
        np.testing.assert_allclose(to_plane, angle_deg, atol=0.3)


@pytest.mark.parametrize("kind", KINDS)
def test_frames_move_between_demonstrations_and_tests_use_unseen_poses(kind: str, tasks: dict) -> None:
    task = tasks[kind]
    n_pos = 3 if task.space is POSE else 2
    train = task.training_frame_poses()  # (n_demos, n_frames, n_ambient)
    for demo in task.demos:  # fixed within a demonstration
        for f in task.frame_names:
            assert np.all(demo.frames[f] == demo.frames[f][0])
    for j in range(len(task.frame_names)):
        p = train[:, j, :n_pos]
        gaps = np.linalg.norm(p[:, None] - p[None], axis=-1)[np.triu_indices(len(p), 1)]
        assert gaps.min() > 1e-3  # every frame is somewhere else in every demonstration
        rot = train[:, j, n_pos:]
        if task.space is POSE:
            angles = quat.angle_between(rot[:, None], rot[None])[np.triu_indices(len(p), 1)]
        else:
            angles = np.abs(wrap_angle(rot[:, None, 0] - rot[None, :, 0]))[np.triu_indices(len(p), 1)]
        assert angles.min() > 1e-3
    lo, hi = train[..., :n_pos].min(axis=0), train[..., :n_pos].max(axis=0)  # (n_frames, n_pos)
    for poses in task.test_frame_poses:
        # at least one frame lies outside the box of all its training positions: a region no demonstration used
        outside = np.any((poses[:, :n_pos] < lo) | (poses[:, :n_pos] > hi), axis=1)
        assert outside.any()
        assert np.min(np.max(np.abs(train - poses[None]), axis=(1, 2))) > 1e-3


def test_the_variant_suite_differs_from_the_benchmark() -> None:
    default = {(s.kind, s.n_demos, s.seed) for s in ht.default_suite()}
    variants = ht.variant_suite()
    assert not default & {(s.kind, s.n_demos, s.seed) for s in variants}
    assert not {s.seed for s in ht.default_suite()} & {s.seed for s in variants}  # no demonstrations in common
    assert len({s.name for s in variants}) == len(variants)
    for spec in variants:
        task = ht.make_task(dataclasses.replace(spec, n_tests=1, n_queries=2))
        assert len(task.demos) == spec.n_demos


def test_planar_wrap_crosses_pi(tasks: dict) -> None:
    task = tasks["planar-wrap"]
    local_near = []
    for demo, poses in zip(task.demos, task.training_frame_poses(), strict=True):
        _, inside = task.required_output(poses, demo.X[:, :2])
        local_near.append(wrap_angle(demo.X[inside, 2] - poses[0, 2]))
    local_near = np.concatenate(local_near)
    assert np.any(local_near > 3.0) and np.any(local_near < -3.0)  # both sides of +-pi in the frame


@pytest.mark.parametrize(
    ("change", "message"),
    [
        ({"kind": "spiral"}, "kind: expected one of"),  # unknown kind
        ({"noise": "medium"}, "noise: expected one of"),  # unknown noise level
        ({"n_demos": 2}, r"n_demos: expected an int in 3\.\.20"),  # too few demonstrations
        ({"n_demos": 21}, r"n_demos: expected an int in 3\.\.20"),  # too many
        ({"n_tests": 0}, "n_tests and n_queries must be >= 1"),  # no test conditions
    ],
)
def test_invalid_specs_are_refused(change: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        ht.make_task(dataclasses.replace(SMALL["surface"], **change))


# ---- the scorer ---------------------------------------------------------------------------------------------------
def truth_predictor(task: ht.HeldoutTask, offset_rad: float = 0.0, flip: bool = False):
    """Predicts the required output, turned by ``offset_rad`` (about the tool's x axis, or added to the angle)."""

    def predict(poses: np.ndarray, x: np.ndarray):
        truth, _ = task.required_output(poses, x)
        if task.space is POSE:
            mean = quat.multiply(truth, quat.from_rotvec(np.array([offset_rad, 0.0, 0.0])))
            mean = -mean if flip else mean  # the same rotations
        else:
            mean = wrap_angle(truth + offset_rad)
        d = 3 if task.space is POSE else 1
        return mean, np.zeros((len(x), d, d))

    return predict


@pytest.mark.parametrize("kind", KINDS)
def test_scorer_is_zero_for_the_truth_and_measures_a_known_offset(kind: str, tasks: dict) -> None:
    task = tasks[kind]
    errors = ht.orientation_errors_deg(task, truth_predictor(task))
    assert errors.shape == task.test_queries.shape[:2]
    assert errors.max() < 1e-5
    assert ht.orientation_errors_deg(task, truth_predictor(task, flip=True)).max() < 1e-5
    offset = ht.orientation_errors_deg(task, truth_predictor(task, math.radians(7.0)))
    np.testing.assert_allclose(offset, 7.0, atol=1e-6)
    # near +-pi: an offset that wraps the angle is still 7 degrees, not 353
    result = ht.score(task, truth_predictor(task, -math.radians(7.0)),
                      None if task.goal is None else (task.space, *_goal_mixture(task, 0.0)))
    assert result.orientation_deg == pytest.approx(7.0, abs=1e-6)


def _goal_mixture(task: ht.HeldoutTask, shift_m: float) -> tuple:
    """Two components: one at the goal (shifted by ``shift_m`` along the goal frame's x), tight in the goal's frame and
    broad in the others, and one 0.3 m away."""
    n_frames, K = len(task.frame_names), 2
    means = np.zeros((n_frames, K, 7))
    means[..., 3] = 1.0
    cov = np.tile(np.eye(6), (n_frames, K, 1, 1)) * 1e2
    g = task.goal.frame
    means[g, 0, :3] = task.goal.position + np.array([shift_m, 0.0, 0.0])
    means[g, 0, 3:] = task.goal.orientation
    means[g, 1, :3] = task.goal.position + np.array([0.0, 0.0, 0.3])
    cov[g] = np.eye(6) * 1e-6
    return np.array([0.5, 0.5]), means, cov


@pytest.mark.parametrize("kind", ["valve", "slot"])
def test_goal_error_of_a_known_mixture(kind: str, tasks: dict) -> None:
    task = tasks[kind]
    np.testing.assert_allclose(ht.goal_errors_mm(task, POSE, *_goal_mixture(task, 0.0)), 0.0, atol=1e-3)
    np.testing.assert_allclose(ht.goal_errors_mm(task, POSE, *_goal_mixture(task, 0.004)), 4.0, atol=1e-3)
    with pytest.raises(ValueError, match="has a goal: pass mixture"):
        ht.score(task, truth_predictor(task))


def test_goal_pose_is_the_local_goal_through_the_frame(tasks: dict) -> None:
    task = tasks["valve"]
    poses = task.test_frame_poses[0]
    goal = task.goal_pose(poses)
    R = quat.matrix_from_quaternion(poses[1, 3:])
    np.testing.assert_allclose(R.T @ (goal[:3] - poses[1, :3]), task.goal.position, atol=1e-12)
    with pytest.raises(ValueError, match="has no goal"):
        tasks["surface"].goal_pose(poses)


# ---- k-means++ on a two-frame task, and the defaults ----------------------------------------------------------------
VALVE = ht.TaskSpec("valve-10", "valve", 10, "low", 60.0, seed=3, n_tests=4, n_queries=20)


@pytest.fixture(scope="module")
def valve() -> ht.HeldoutTask:
    return ht.make_task(VALVE)


def _fit_score(task: ht.HeldoutTask, model: TPGMM) -> ht.Score:
    params = (model.weights_, model.means_, model.covariances_)
    predict = ht.mixture_predictor(task.space, *params, task.inputs, task.outputs)
    return ht.score(task, predict, (task.space, *params))


def test_kmeans_groups_a_two_frame_task_by_frame_pose(valve: ht.HeldoutTask) -> None:
    X, phase, groups = local_data(valve.demos, valve.frame_names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        timed = TPGMM(POSE, 5, init_params="time").fit(X, phase)
        kmeans = [TPGMM(POSE, 5, init_params="kmeans++", random_state=s).fit(X, phase) for s in range(3)]
    t_score = _fit_score(valve, timed)
    assert t_score.orientation_deg < 2.0 and t_score.goal_mm < 2.0
    k_scores = [_fit_score(valve, m) for m in kmeans]
    # every k-means++ start is much worse on the unseen frame poses ...
    assert min(s.goal_mm for s in k_scores) > 10.0 * t_score.goal_mm
    assert min(s.orientation_deg for s in k_scores) > 3.0 * t_score.orientation_deg
    # ... because some of its components are fed mostly by one demonstration (grouped by where the frames were)
    def top_share(model: TPGMM) -> float:
        resp = model.predict_proba(X)  # (n_samples, K)
        per_demo = np.stack([resp[groups == g].sum(axis=0) for g in range(len(valve.demos))])  # (n_demos, K)
        return float(np.max(per_demo.max(axis=0) / per_demo.sum(axis=0)))

    assert top_share(timed) < 0.3
    assert max(top_share(m) for m in kmeans) > 0.5


@pytest.mark.skipif(not hasattr(teleassist, "fit"), reason="teleassist.fit is not available yet")
def test_defaults_generalise_on_the_two_frame_task(valve: ht.HeldoutTask) -> None:
    X, phase, _ = local_data(valve.demos, valve.frame_names)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        oracle = _fit_score(valve, TPGMM(POSE, 5, init_params="time").fit(X, phase))
        for state in (0, 1):
            model = teleassist.fit(list(valve.demos), frames=valve.frame_names, inputs=valve.inputs,
                                   outputs=valve.outputs, random_state=state)
            result = ht.score(valve, model.predict, (model.space, model.weights, model.means, model.covariances))
            assert result.orientation_deg < max(1.5 * oracle.orientation_deg, 1.0)
            assert result.goal_mm < 2.0
