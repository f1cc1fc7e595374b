"""The per-tick assistance (assist.py) against its readable twin and against independent compositions."""

from __future__ import annotations

import dataclasses
import functools
import types

import numpy as np
import pytest

from teleassist import assist
from teleassist import quaternion as quat
from teleassist.assist import AssistConfig, AssistData, AssistModel, assist_tick, passthrough_tick
from teleassist.fusion import fuse, fuse_mixture
from teleassist.gmr import condition, global_mixture, regression
from teleassist.lqr import scalar_gains, tracking_gains_exact
from teleassist.spaces import PLANAR, POSE, StateSpace


def random_pose(space: StateSpace, rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    shape = () if n is None else (n,)
    if space is POSE:
        return np.concatenate([rng.normal(size=(*shape, 3)) * 0.3, quat.from_rotvec(rng.normal(size=(*shape, 3)))],
                              axis=-1)
    return np.concatenate([rng.normal(size=(*shape, 2)) * 0.3, rng.uniform(-np.pi, np.pi, size=(*shape, 1))],
                          axis=-1)


def random_task(space: StateSpace, n_components: int, n_frames: int, rng: np.random.Generator,
                output_parts: tuple[str, ...] | None = None):
    d = space.n_tangent
    means = random_pose(space, rng, n_frames * n_components).reshape(n_frames, n_components, -1)
    A = rng.normal(size=(n_frames, n_components, d, d)) * 0.3
    covs = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(d)
    return types.SimpleNamespace(
        model_id="m", version=1, space=space, frame_names=tuple(f"f{j}" for j in range(n_frames)),
        input_parts=("position",), output_parts=output_parts or (space.parts[1].name,),
        weights=rng.dirichlet(np.ones(n_components)), means=means, covariances=covs,
    )


FIXTURE = ("position", "orientation")  # the plug task's virtual fixture: the operator and the whole mixture
CASES = [
    (PLANAR, 2, 1, None),  # the paper's planar task
    (PLANAR, 3, 2, None),  # a two-frame planar task
    (POSE, 2, 1, None),  # the paper's Baxter task
    (POSE, 5, 2, None),  # a two-frame pose task
    (POSE, 2, 2, FIXTURE),  # the plug task
    (POSE, 4, 1, FIXTURE),
]
CASE_IDS = ["planar", "planar-2-frames", "pose", "pose-2-frames", "plug-fixture", "fixture-4"]


@pytest.mark.parametrize(("space", "n_components", "n_frames", "outputs"), CASES, ids=CASE_IDS)
def test_compiled_tick_equals_the_numpy_twin(space, n_components, n_frames, outputs, rng) -> None:
    """The compiled path chosen for every shipped kind against the NumPy reference (gmr.py, fusion.py)."""
    task = random_task(space, n_components, n_frames, rng, outputs)
    gain_tol = 1e-7
    fast = AssistModel.build(task)
    numpy_fuse = functools.partial(assist._fuse_fixture, ("position",)) if outputs else assist._fuse_gmr
    numpy_prepare = assist._prepare_fixture if outputs else assist._prepare_regression
    slow = dataclasses.replace(fast, world_mixture=assist._world_mixture, prepare=numpy_prepare, fuse=numpy_fuse)
    assert fast.fuse.func in (assist._fuse_gmr_compiled, assist._fuse_fixture_compiled)
    assert fast.world_mixture is (assist._world_mixture_compiled if space is POSE else assist._world_mixture_planar)
    d_fast, d_slow = AssistData.for_model(fast), AssistData.for_model(slow)
    frames = random_pose(space, rng, n_frames)
    for _ in range(5):
        state, command = random_pose(space, rng), random_pose(space, rng)
        cov = np.eye(space.n_tangent) * 10 ** rng.uniform(-3, 0)
        assist_tick(fast, d_fast, frames, state, command, cov)
        assist_tick(slow, d_slow, frames, state, command, cov)
        np.testing.assert_allclose(d_fast.reference, d_slow.reference, atol=1e-9)
        np.testing.assert_allclose(d_fast.model_covariance, d_slow.model_covariance, atol=1e-9)
        np.testing.assert_allclose(d_fast.stiffness, d_slow.stiffness, rtol=gain_tol, atol=gain_tol)
        np.testing.assert_allclose(d_fast.damping, d_slow.damping, rtol=gain_tol, atol=gain_tol)
        np.testing.assert_allclose(d_fast.authority, d_slow.authority, atol=1e-8)


@pytest.mark.parametrize(("space", "n_components", "n_frames", "outputs"),
                         [*CASES, (PLANAR, 3, 1, ("position", "angle"))],  # a planar fixture: the NumPy path
                         ids=[*CASE_IDS, "planar-fixture"])
def test_tick_equals_an_independent_composition(space, n_components, n_frames, outputs, rng) -> None:
    """frames product -> GMR -> fusion -> scipy's DARE -> world frame, composed here step by step."""
    task = random_task(space, n_components, n_frames, rng, outputs)
    config = AssistConfig(min_variance=1e-12)  # no saturation: compare with the exact DARE
    model = AssistModel.build(task, config)
    data = AssistData.for_model(model)
    frames = random_pose(space, rng, n_frames)
    state, command = random_pose(space, rng), random_pose(space, rng)
    cov = np.diag(rng.uniform(1e-3, 1e-1, space.n_tangent))
    assist_tick(model, data, frames, state, command, cov)

    means, covs = global_mixture(space, task.means, task.covariances, frames)
    out = space.tangent_indices(task.output_parts)
    sub = space.subspace(task.output_parts)
    if outputs is None:
        g = condition(regression(space, task.weights, means, covs, task.input_parts, task.output_parts),
                      state[None, space.ambient_indices(task.input_parts)])
        fused = fuse(sub, g.mean[0], g.covariance[0], command[space.ambient_indices(task.output_parts)],
                     cov[np.ix_(out, out)])
    else:  # a fixture: the operator's Gaussian and the whole mixture, weighed by the commanded position
        fused = fuse_mixture(sub, task.weights, means[:, space.ambient_indices(task.output_parts)],
                             covs[:, out[:, None], out], ["position"], command, cov)
    reference = command.copy()
    reference[space.ambient_indices(task.output_parts)] = fused.mean
    precision = np.linalg.inv(cov)
    precision[out, :] = 0.0
    precision[:, out] = 0.0
    precision[np.ix_(out, out)] = np.linalg.inv(fused.covariance)
    kp, kd = tracking_gains_exact(precision, config.control_cost, config.dt_s)
    if space is POSE:  # body frame of the reference -> world frame
        rot = np.eye(6)
        rot[3:, 3:] = quat.matrix_from_quaternion(reference[3:])
        kp, kd = rot @ kp @ rot.T, rot @ kd @ rot.T
    np.testing.assert_allclose(data.reference, reference, atol=1e-9)
    np.testing.assert_allclose(data.stiffness, kp, rtol=1e-6, atol=1e-6 * np.abs(kp).max())
    np.testing.assert_allclose(data.damping, kd, rtol=1e-6, atol=1e-6 * np.abs(kd).max())
    np.testing.assert_allclose(data.authority[out], fused.authority, atol=1e-8)
    assert np.all(data.authority[np.setdiff1d(np.arange(space.n_tangent), out)] == 0.0)


@pytest.mark.parametrize("n_frames", [1, 2, 3])
def test_the_compiled_frames_product_is_global_mixture(n_frames, rng) -> None:
    from teleassist import _tick_kernels

    task = random_task(POSE, 4, n_frames, rng)
    frames = random_pose(POSE, rng, n_frames)
    frames[:, 3:] *= -1.0  # either sign of the frames' quaternions
    means, covs = np.empty((4, 7)), np.empty((4, 6, 6))
    _tick_kernels.frames_product_kernel(np.ascontiguousarray(task.means), np.ascontiguousarray(task.covariances),
                                        np.linalg.inv(task.covariances), frames, 100, 1e-24, 8, 1e-22, False,
                                        np.empty((4, 7)), np.empty((4, 6, 6)), means, covs)
    ref_means, ref_covs = global_mixture(POSE, task.means, task.covariances, frames)
    np.testing.assert_allclose(means[:, :3], ref_means[:, :3], atol=1e-10)
    for k in range(4):
        assert quat.angle_between(means[k, 3:], ref_means[k, 3:]) < 1e-9
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-8, atol=1e-10)


@pytest.mark.parametrize("n_frames", [1, 2, 3])
def test_the_compiled_planar_frames_product_is_global_mixture(n_frames, rng) -> None:
    """Frames anywhere on the circle (angles near +-pi too), every tick moving: the planar kernel against
    gmr.global_mixture."""
    task = random_task(PLANAR, 4, n_frames, rng)
    model = AssistModel.build(task)
    data = AssistData.for_model(model)
    frames = random_pose(PLANAR, rng, n_frames)
    frames[0, 2] = np.pi - 1e-3  # the world angles wrap at +-pi
    for _ in range(20):
        frames = PLANAR.exp(frames, rng.normal(size=(n_frames, 3)) * 1e-3)
        means, covs = model.world_mixture(model, data, frames)
        ref_means, ref_covs = global_mixture(PLANAR, task.means, task.covariances, frames)
        np.testing.assert_allclose(PLANAR.log(ref_means, means), 0.0, atol=1e-9)
        np.testing.assert_allclose(covs, ref_covs, rtol=1e-9, atol=1e-9 * np.abs(ref_covs).max())


def test_passthrough_follows_the_operator_with_its_own_gains(rng) -> None:
    model = AssistModel.build(random_task(POSE, 2, 1, rng), AssistConfig(min_variance=1e-12))
    data = AssistData.for_model(model)
    command = random_pose(POSE, rng)
    cov = np.eye(6) * 1e-2
    passthrough_tick(model, data, command, cov)
    np.testing.assert_array_equal(data.reference, command)
    kp, kd = tracking_gains_exact(np.linalg.inv(cov), 1e-2, 1e-3)
    np.testing.assert_allclose(data.stiffness, kp, rtol=1e-8, atol=1e-10)  # isotropic: rotation changes nothing
    np.testing.assert_allclose(data.damping, kd, rtol=1e-8, atol=1e-10)
    assert not data.authority.any()


def test_the_variance_floor_bounds_the_stiffness(rng) -> None:
    task = random_task(PLANAR, 2, 1, rng)
    task.covariances = task.covariances * 1e-9  # a model that is almost certain
    config = AssistConfig(min_variance=1e-4)
    model = AssistModel.build(task, config)
    data = AssistData.for_model(model)
    assist_tick(model, data, random_pose(PLANAR, rng, 1), random_pose(PLANAR, rng), random_pose(PLANAR, rng),
                np.eye(3) * 1e-9)
    kp_max, _ = scalar_gains(np.array([1.0 / (config.min_variance * config.control_cost)]), config.dt_s)
    assert np.linalg.eigvalsh(data.stiffness).max() <= kp_max[0] * (1 + 1e-6)


@pytest.mark.parametrize(("space", "outputs"), [(PLANAR, None), (POSE, FIXTURE)], ids=["gmr", "fixture"])
def test_the_world_mixture_is_recomputed_only_when_a_frame_moves(space, outputs, rng) -> None:
    model = AssistModel.build(random_task(space, 2, 1, rng, outputs))
    data = AssistData.for_model(model)
    frames, state, command, cov = random_pose(space, rng, 1), random_pose(space, rng), random_pose(space, rng), \
        np.eye(space.n_tangent) * 1e-2
    for _ in range(3):
        assist_tick(model, data, frames, state, command, cov)
    assert data.n_mixture_updates == 1
    assist_tick(model, data, frames + 1e-9, state, command, cov)  # below frame_tolerance
    assert data.n_mixture_updates == 1
    assist_tick(model, data, frames + 1e-3, state, command, cov)
    assert data.n_mixture_updates == 2


def test_rotating_the_whole_scene_rotates_the_reference_and_its_gains(rng) -> None:
    """Frames, state and command moved by one rigid motion: the reference moves with them (pose task)."""
    task = random_task(POSE, 2, 1, rng)
    model = AssistModel.build(task)
    a, b = AssistData.for_model(model), AssistData.for_model(model)
    frames, state, command = random_pose(POSE, rng, 1), random_pose(POSE, rng), random_pose(POSE, rng)
    cov = np.eye(6) * 1e-2
    motion = random_pose(POSE, rng)
    A, bb = POSE.frame_from_pose(motion)
    moved = [POSE.from_local(x, A, bb) for x in (frames, state, command)]
    assist_tick(model, a, frames, state, command, cov)
    assist_tick(model, b, *moved, cov)
    np.testing.assert_allclose(POSE.log(POSE.from_local(a.reference, A, bb), b.reference), 0.0, atol=1e-8)
    rot = np.kron(np.eye(2), quat.matrix_from_quaternion(motion[3:]))
    np.testing.assert_allclose(b.stiffness, rot @ a.stiffness @ rot.T, rtol=1e-6, atol=1e-6 * a.stiffness.max())
    np.testing.assert_allclose(b.authority, a.authority, atol=1e-8)


def consistent_task(n_components: int, n_frames: int, rng: np.random.Generator, output_parts=None):
    """A pose task whose frames see the same world components (as a TP-GMM learned from data), up to 0.2 rad."""
    task = random_task(POSE, n_components, n_frames, rng, output_parts)
    world, frames = random_pose(POSE, rng, n_components), random_pose(POSE, rng, n_frames)
    for j in range(n_frames):
        A, b = POSE.frame_from_pose(frames[j])
        task.means[j] = POSE.exp(POSE.to_local(world, A, b), rng.normal(size=(n_components, 6)) * 0.2)
    return task, frames


def trajectory(frames: np.ndarray, n_ticks: int, rng: np.random.Generator, step: float = 1e-3) -> list[np.ndarray]:
    """Frames moving every tick by ``step`` (m and rad) in directions that turn slowly."""
    out, velocity = [frames], rng.normal(size=(len(frames), 6))
    for _ in range(n_ticks):
        velocity += 0.3 * rng.normal(size=velocity.shape)
        out.append(POSE.exp(out[-1], step * velocity / np.linalg.norm(velocity, axis=1, keepdims=True)))
    return out


@pytest.mark.parametrize(("n_components", "n_frames", "outputs"),
                         [(5, 2, None),  # a two-frame pose task
                          (20, 3, None),  # many components, three frames
                          (3, 2, FIXTURE)],  # the plug task's fixture
                         ids=["K5-P2", "K20-P3", "plug-fixture"])
def test_the_tick_with_moving_frames_equals_the_numpy_twin(n_components, n_frames, outputs, rng) -> None:
    """Every frame moves every tick (1 mm / 1 mrad): the warm-started frames' product agrees with
    gmr.global_mixture's full iteration to 1e-9 at every tick, and the tick with its NumPy twin."""
    task, frames = consistent_task(n_components, n_frames, rng, outputs)
    fast = AssistModel.build(task)
    numpy_fuse = functools.partial(assist._fuse_fixture, ("position",)) if outputs else assist._fuse_gmr
    numpy_prepare = assist._prepare_fixture if outputs else assist._prepare_regression
    slow = dataclasses.replace(fast, world_mixture=assist._world_mixture, prepare=numpy_prepare, fuse=numpy_fuse)
    d_fast, d_slow = AssistData.for_model(fast), AssistData.for_model(slow)
    state, command, cov = random_pose(POSE, rng), random_pose(POSE, rng), np.eye(6) * 1e-2
    for poses in trajectory(frames, 60, rng):
        assist_tick(fast, d_fast, poses, state, command, cov)
        assist_tick(slow, d_slow, poses, state, command, cov)
        means, covs = fast.world_mixture(fast, d_fast, poses)
        ref_means, ref_covs = global_mixture(POSE, task.means, task.covariances, poses)
        np.testing.assert_allclose(POSE.log(ref_means, means), 0.0, atol=1e-9)
        np.testing.assert_allclose(covs, ref_covs, rtol=1e-9, atol=1e-9 * np.abs(ref_covs).max())
        np.testing.assert_allclose(d_fast.reference, d_slow.reference, atol=1e-9)
        np.testing.assert_allclose(d_fast.stiffness, d_slow.stiffness, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(d_fast.authority, d_slow.authority, atol=1e-8)
    assert d_fast.n_mixture_updates == 61
    assert d_fast.n_cold_products == n_components  # the first tick only: every later one is warm-started
    assert d_fast.n_cold_fixture_products == (n_components if outputs else 0)  # a fixture's: likewise


def test_the_warm_started_fixture_follows_a_moving_operator_as_the_numpy_twin(rng) -> None:
    """A fixture's products with the operator start from the last tick's: the operator moving 1 mm / 1 mrad per
    tick, and jumping at tick 30, gives the NumPy twin's tick every time; only the first and the jump start cold."""
    task, frames = consistent_task(3, 2, rng, FIXTURE)
    fast = AssistModel.build(task)
    slow = dataclasses.replace(fast, world_mixture=assist._world_mixture, prepare=assist._prepare_fixture,
                               fuse=functools.partial(assist._fuse_fixture, ("position",)))
    d_fast, d_slow = AssistData.for_model(fast), AssistData.for_model(slow)
    command, cov = fast.world_mixture(fast, AssistData.for_model(fast), frames)[0][-1], np.eye(6) * 1e-3
    velocity = rng.normal(size=6)
    velocity *= 1e-3 / np.linalg.norm(velocity)
    for i in range(40):
        command = POSE.exp(command, velocity if i != 30 else rng.normal(size=6) * 0.5)
        assist_tick(fast, d_fast, frames, command, command, cov)
        assist_tick(slow, d_slow, frames, command, command, cov)
        np.testing.assert_allclose(d_fast.reference, d_slow.reference, atol=1e-9)
        np.testing.assert_allclose(d_fast.stiffness, d_slow.stiffness, rtol=1e-7, atol=1e-7)
        np.testing.assert_allclose(d_fast.authority, d_slow.authority, atol=1e-8)
    assert d_fast.n_cold_fixture_products == 3 + 3  # the first tick's and the jump's


def test_a_large_jump_of_the_frames_falls_back_to_the_full_iteration(rng) -> None:
    task, frames = consistent_task(5, 2, rng)
    model = AssistModel.build(task)
    data = AssistData.for_model(model)
    model.world_mixture(model, data, frames)
    jumped = POSE.exp(frames, rng.normal(size=(2, 6)))  # about a radian and a metre
    means, covs = model.world_mixture(model, data, jumped)
    ref_means, ref_covs = global_mixture(POSE, task.means, task.covariances, jumped)
    assert data.n_cold_products > 5
    np.testing.assert_allclose(POSE.log(ref_means, means), 0.0, atol=1e-9)
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-9, atol=1e-9 * np.abs(ref_covs).max())
