"""One assistance tick: task frames -> GMR -> fusion with the operator -> LQR gains.

Pinocchio's Model/Data split: :class:`AssistModel` holds everything that depends only on the learned task model
and the controller settings (built once when a model loads, never modified, shared by every consumer);
:class:`AssistData` holds what one consumer's ticks compute (its own copy each). :func:`assist_tick` reads the
first and writes the second:

1. the frames' product (ICRA 2017 eqs. (8)-(9)) gives a world mixture, recomputed only when a frame moves;
2. GMR (paper eqs. (3)-(7)) predicts the output parts (e.g. the orientation) from the input parts of the
   *measured* tool state (e.g. its position);
3. the product with the operator's Gaussian (8)-(9) gives the reference for the output parts; the other parts
   follow the operator's command. A *virtual fixture* (output parts that include the input parts, e.g. position
   -> position and orientation) skips step 2: the operator's Gaussian is fused with the whole world mixture
   (:func:`teleassist.fusion.fuse_mixture`, the components weighed by the command's input parts);
4. the discrete infinite-horizon LQR of :mod:`teleassist.lqr` turns the reference's precision into full
   stiffness and damping matrices, expressed in the world frame (``docs/conventions.md``).

Inputs are validated where they enter the process (message decoding, model loading), not here.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from teleassist import _tick_kernels as _k
from teleassist.fusion import fuse, fuse_mixture
from teleassist.gmr import FRAMES_PRODUCT_ITER, MEAN_TOL, Regression, condition, global_mixture, regression
from teleassist.spaces import StateSpace

Array = NDArray[np.float64]
FUSE_TOL = 1e-24  # squared norm (rad^2) of the Gauss-Newton step at which the S^3 fusion has converged


class TaskModelLike(Protocol):
    """What :class:`AssistModel` reads from a task model (see :class:`teleassist.model_file.TaskModel`)."""

    model_id: str
    version: int
    space: StateSpace
    frame_names: tuple[str, ...]
    input_parts: tuple[str, ...]
    output_parts: tuple[str, ...]
    weights: Array
    means: Array
    covariances: Array


@dataclass(frozen=True)
class AssistConfig:
    """Controller settings of the assistance.

    Attributes
    ----------
    dt_s : float
        Period of the controller that applies the gains (the arm's control period), in s.
    control_cost : float
        ``r`` of ``R = r I`` in the LQR, in s^4 times the tangent units squared (reference demonstrations: 1e-2).
    min_variance : float
        Floor of every eigenvalue of the reference covariance, in squared tangent units (m^2, rad^2); it bounds the
        stiffness the arm is ever asked for (``kp <= kp(1 / (min_variance r))``).
    frame_tolerance : float
        A frame that moved less than this (in m and rad, largest tangent coordinate) since the world mixture was
        last computed reuses it.
    """

    dt_s: float = 1e-3
    control_cost: float = 1e-2
    min_variance: float = 1e-5
    frame_tolerance: float = 1e-6


@dataclass(frozen=True)
class AssistModel:
    """Everything a tick needs that depends only on the task model and the settings."""

    task: TaskModelLike
    config: AssistConfig
    out_space: StateSpace
    in_ambient: Array
    out_ambient: Array
    out_tangent: Array
    other_tangent: Array
    rotation_slices: tuple[tuple[slice, slice], ...]
    fast: bool
    kind: int
    fixture: bool
    pose_frames: bool  # the frames' product is compiled (the pose space)
    local_means: Array
    local_covariances: Array
    gate_parts: tuple[str, ...]  # a fixture's parts that weigh its components: the input parts
    gate: Array  # their tangent indices in the output parts
    out_block: tuple[Array, Array]
    other_block: tuple[Array, Array]
    n_mean_iter: int = 20
    n_fuse_iter: int = 20

    @classmethod
    def build(cls, task: TaskModelLike, config: AssistConfig | None = None) -> AssistModel:
        config = config or AssistConfig()
        space = task.space
        out_tangent = space.tangent_indices(task.output_parts)
        others = np.setdiff1d(np.arange(space.n_tangent), out_tangent)
        rotations = tuple(
            (space.ambient_slice(p.name), space.tangent_slice(p.name)) for p in space.parts if p.kind == "S3"
        )
        out_space = space.subspace(task.output_parts)
        out_kinds = tuple((p.kind, p.n_ambient) for p in out_space.parts)
        euclidean_in = all(space.parts[space.part_names.index(p)].kind == "R" for p in task.input_parts)
        fixture = bool(set(task.input_parts) & set(task.output_parts))
        gate_parts = tuple(p for p in task.input_parts if p in task.output_parts)
        if len(out_kinds) == 1:
            kind = {"R": _k.KIND_R, "S1": _k.KIND_S1, "S3": _k.KIND_S3}[out_kinds[0][0]]
        elif out_kinds == (("R", 3), ("S3", 4)):
            kind = _k.KIND_POSE  # a whole pose, e.g. the plug task's fixture
        else:
            kind = -1
        return cls(
            task=task,
            config=config,
            out_space=out_space,
            in_ambient=space.ambient_indices(task.input_parts),
            out_ambient=space.ambient_indices(task.output_parts),
            out_tangent=out_tangent,
            other_tangent=others,
            rotation_slices=rotations,
            fast=euclidean_in and kind >= 0 and (kind == _k.KIND_POSE or not fixture),
            kind=kind,
            fixture=fixture,
            pose_frames=space.name == "pose",
            local_means=np.ascontiguousarray(task.means, dtype=float),
            local_covariances=np.ascontiguousarray(task.covariances, dtype=float),
            gate_parts=gate_parts,
            gate=out_space.tangent_indices(gate_parts) if fixture else np.zeros(0, dtype=np.int64),
            out_block=np.ix_(out_tangent, out_tangent),
            other_block=np.ix_(others, others),
        )


@dataclass
class AssistData:
    """Per-consumer tick state and outputs (allocated once by :meth:`for_model`).

    Attributes
    ----------
    reference : array of shape (n_ambient,)
        The fused reference pose.
    stiffness, damping : arrays of shape (n_tangent, n_tangent)
        LQR gains in 1/s^2 and 1/s, world frame.
    authority : array of shape (n_tangent,)
        Share of the learned model per tangent degree of freedom (0 where the operator alone commands).
    model_mean, model_covariance : GMR's prediction for the output parts (eq. 7), world frame.
    """

    reference: Array
    stiffness: Array
    damping: Array
    authority: Array
    precision: Array
    model_mean: Array
    model_covariance: Array
    fused_mean: Array
    fused_precision: Array
    fused_authority: Array
    frame_poses: Array | None = None
    reg: Regression | None = None
    mixture: tuple[Array, Array, Array, Array] | None = None  # a fixture's world mixture: log weights, means,
    # covariances and their inverses
    log_norm: Array | None = None
    operator_covariance: Array | None = None
    operator_out_precision: Array | None = None
    operator_other_precision: Array | None = None
    coef: Array | None = None
    n_mixture_updates: int = 0

    @classmethod
    def for_model(cls, model: AssistModel) -> AssistData:
        space = model.task.space
        n, d = space.n_tangent, space.n_tangent
        return cls(
            reference=np.zeros(space.n_ambient),
            stiffness=np.zeros((n, d)),
            damping=np.zeros((n, d)),
            authority=np.zeros(d),
            precision=np.zeros((d, d)),
            model_mean=np.zeros(model.out_space.n_ambient),
            model_covariance=np.zeros((model.out_space.n_tangent,) * 2),
            fused_mean=np.zeros(model.out_space.n_ambient),
            fused_precision=np.zeros((model.out_space.n_tangent,) * 2),
            fused_authority=np.zeros(model.out_space.n_tangent),
        )


def update_mixture(model: AssistModel, data: AssistData, frame_poses: Array) -> None:
    """Recompute the world mixture and its regression factors when a frame moved (eqs. (4)-(6) precomputed)."""
    space = model.task.space
    if data.frame_poses is not None and (data.reg is not None or data.mixture is not None):
        if np.array_equal(data.frame_poses, frame_poses):
            return
        moved = np.max(np.abs(space.log(data.frame_poses, frame_poses)))
        if moved <= model.config.frame_tolerance:
            return
    if model.pose_frames:
        means, covs = np.empty(model.task.means.shape[1:]), np.empty(model.task.covariances.shape[1:])
        _k.frames_product_kernel(model.local_means, model.local_covariances, np.ascontiguousarray(frame_poses),
                                 FRAMES_PRODUCT_ITER, MEAN_TOL, means, covs)
    else:
        means, covs = global_mixture(space, model.task.means, model.task.covariances, frame_poses)
    data.frame_poses = np.array(frame_poses, dtype=float)
    data.n_mixture_updates += 1
    if model.fixture:
        oi, ot = model.out_ambient, model.out_tangent
        out_covs = np.ascontiguousarray(covs[:, ot[:, None], ot])
        data.mixture = (np.log(model.task.weights), np.ascontiguousarray(means[:, oi]), out_covs,
                        np.linalg.inv(out_covs))
        return
    reg = regression(space, model.task.weights, means, covs, model.task.input_parts, model.task.output_parts)
    data.reg = reg
    d_in = reg.prec_chol_in.shape[-1]
    data.log_norm = (
        reg.log_weights
        + np.sum(np.log(np.diagonal(reg.prec_chol_in, axis1=-2, axis2=-1)), axis=-1)
        - 0.5 * d_in * np.log(2.0 * np.pi)
    )
    data.coef = np.ascontiguousarray(reg.coef)


def predict(model: AssistModel, data: AssistData, x_in: Array) -> tuple[Array, Array]:
    """GMR, eqs. (3)-(7), for one input on the cached world mixture: the output mean and covariance.

    The compiled twin of :func:`teleassist.gmr.condition` (a test holds them together) for Euclidean inputs and one
    output part or a whole ``(position, orientation)`` pose; :func:`~teleassist.gmr.condition` itself for other
    splits.
    """
    reg = data.reg
    if not model.fast:
        g = condition(reg, x_in[None, :], n_mean_iter=model.n_mean_iter)
        return g.mean[0], g.covariance[0]
    mean = np.empty(model.out_space.n_ambient)
    cov = np.empty((model.out_space.n_tangent,) * 2)
    _k.predict_kernel(
        model.kind, x_in, reg.mean_in, reg.prec_chol_in, data.log_norm, data.coef, reg.mean_out, reg.cov_out,
        model.n_mean_iter, mean, cov,
    )
    return mean, cov


def assist_tick(
    model: AssistModel,
    data: AssistData,
    frame_poses: Array,
    state: Array,
    command: Array,
    command_covariance: Array,
) -> None:
    """Compute the assisted reference for one tick into ``data``.

    Parameters
    ----------
    frame_poses : array of shape (n_frames, n_ambient)
        Current poses of the model's task frames, in ``model.task.frame_names`` order.
    state : array of shape (n_ambient,)
        Measured tool state; its input parts are GMR's input.
    command : array of shape (n_ambient,)
        The operator's command (mean of the operator's Gaussian).
    command_covariance : array of shape (n_tangent, n_tangent)
        The operator's covariance (the inverse weight of the operator's input).
    """
    update_mixture(model, data, frame_poses)
    _operator_precision(model, data, command_covariance)
    oi, ot = model.out_ambient, model.out_tangent
    reg = data.reg
    if model.fixture:
        _fixture(model, data, command[oi], command_covariance[model.out_block])
    elif model.fast:
        _k.predict_kernel(
            model.kind, state[model.in_ambient], reg.mean_in, reg.prec_chol_in, data.log_norm, data.coef,
            reg.mean_out, reg.cov_out, model.n_mean_iter, data.model_mean, data.model_covariance,
        )
        _k.fuse_kernel(
            model.kind, data.model_mean, data.model_covariance, command[oi], data.operator_out_precision,
            model.n_fuse_iter, FUSE_TOL, data.fused_mean, data.fused_precision, data.fused_authority,
        )
    else:
        g = condition(reg, state[model.in_ambient][None, :], n_mean_iter=model.n_mean_iter)
        data.model_mean[:], data.model_covariance[:] = g.mean[0], g.covariance[0]
        fused = fuse(model.out_space, g.mean[0], g.covariance[0], command[oi], command_covariance[model.out_block])
        data.fused_mean[:] = fused.mean
        data.fused_precision[:] = np.linalg.inv(fused.covariance)
        data.fused_authority[:] = fused.authority
    data.reference[:] = command
    data.reference[oi] = data.fused_mean
    data.authority[:] = 0.0
    data.authority[ot] = data.fused_authority
    data.precision[:] = 0.0
    data.precision[model.out_block] = data.fused_precision
    if len(model.other_tangent):
        data.precision[model.other_block] = data.operator_other_precision
    _gains(model, data)


def _fixture(model: AssistModel, data: AssistData, command: Array, command_covariance: Array) -> None:
    """The operator's Gaussian fused with the whole world mixture (:func:`teleassist.fusion.fuse_mixture`)."""
    log_weights, means, covs, precs = data.mixture
    if model.fast:
        _k.fixture_kernel(
            model.gate, log_weights, means, covs, precs, command, command_covariance, data.operator_out_precision,
            model.n_mean_iter, model.n_fuse_iter, FUSE_TOL, data.fused_mean, data.fused_precision,
            data.fused_authority, data.model_mean, data.model_covariance,
        )
        return
    fused = fuse_mixture(model.out_space, np.exp(log_weights), means, covs, model.gate_parts, command,
                         command_covariance, n_mean_iter=model.n_mean_iter)
    data.model_mean[:], data.model_covariance[:] = fused.model_mean, fused.model_covariance
    data.fused_mean[:] = fused.mean
    data.fused_precision[:] = np.linalg.inv(fused.covariance)
    data.fused_authority[:] = fused.authority


def _operator_precision(model: AssistModel, data: AssistData, command_covariance: Array) -> None:
    """Inverses of the operator's covariance blocks, recomputed only when the covariance changes."""
    if data.operator_covariance is not None and np.array_equal(data.operator_covariance, command_covariance):
        return
    data.operator_covariance = np.array(command_covariance, dtype=float)
    data.operator_out_precision = np.linalg.inv(command_covariance[model.out_block])
    if len(model.other_tangent):
        data.operator_other_precision = np.linalg.inv(command_covariance[model.other_block])


def _gains(model: AssistModel, data: AssistData) -> None:
    """LQR gains of ``data.precision`` (body frame of the reference), then rotated into the world frame."""
    c = model.config
    _k.gains_kernel(data.precision, c.control_cost, c.dt_s, 1.0 / c.min_variance, data.stiffness, data.damping)
    for sa, st in model.rotation_slices:
        _k.rotate_block_kernel(data.reference[sa], st.start, data.stiffness, data.damping)


def passthrough_tick(model: AssistModel, data: AssistData, command: Array, command_covariance: Array) -> None:
    """No learned model: the reference is the operator's command with gains from the operator's covariance."""
    data.reference[:] = command
    data.authority[:] = 0.0
    data.precision[:] = np.linalg.inv(command_covariance)
    data.precision += data.precision.T
    data.precision *= 0.5
    _gains(model, data)


