"""One assistance tick: task frames -> GMR -> fusion with the operator -> LQR gains (Pinocchio's Model/Data split).

:class:`AssistModel` is built once per task model and chooses the tick's functions for its kind; each consumer
owns an :class:`AssistData`. :func:`assist_tick` reads the first and writes the second. Which function runs each
step at run time, and its NumPy reference, is in ``docs/design/tick.md``. Inputs are validated where they enter.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from functools import partial
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from teleassist import _tick_kernels as _k
from teleassist.fusion import fuse, fuse_mixture
from teleassist.gmr import FRAMES_PRODUCT_ITER, MEAN_TOL, Regression, condition, global_mixture, regression
from teleassist.spaces import StateSpace

Array = NDArray[np.float64]
WARM_ITER = 8  # most Newton steps of a warm-started frames' product before it falls back to the full iteration
WARM_TOL = 1e-22  # squared bound (m^2, rad^2) on the error left by a warm-started frames' product (1e-11)
PRODUCT_TOL = 1e-24  # squared norm of a Gauss-Newton step of the planar frames' product (gaussian.product's tol)
FIXTURE_WARM_STEP = 0.05  # a fixture's product with the operator starts from the last tick's when neither the
# component's mean nor the operator's moved more than this since (largest coordinate: m, quaternion units)
FUSE_TOL = 1e-24  # squared norm (rad^2) of the Gauss-Newton step at which the S^3 fusion has converged
_KIND_OF = {"R": _k.KIND_R, "S1": _k.KIND_S1, "S3": _k.KIND_S3}  # of a single output part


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
        A frame that moved less than this (largest coordinate of the pose, in m, rad or quaternion units) since
        the world mixture was last computed reuses it.
    """

    dt_s: float = 1e-3
    control_cost: float = 1e-2
    min_variance: float = 1e-5
    frame_tolerance: float = 1e-6


@dataclass(frozen=True)
class AssistModel:
    """Everything a tick needs that depends only on the task model and the settings.

    The three steps that differ between model kinds are chosen once, by :meth:`build`:

    - ``world_mixture(model, data, frame_poses) -> (means, covariances)``: the frames' product, compiled and
      warm-started from ``data``'s previous product in the pose space, compiled in the planar space,
      :func:`teleassist.gmr.global_mixture` otherwise;
    - ``prepare(model, data, means, covariances)``: when a frame moved, the world mixture's factors (GMR's
      regression, or a virtual fixture's output marginals);
    - ``fuse(model, data, state, command, command_covariance)``: every tick, GMR and the product with the
      operator into ``data``'s ``model_*`` and ``fused_*``; compiled for Euclidean inputs and an R^n, S^1, S^3 or
      whole-pose output (a fixture: a whole pose), :func:`~teleassist.gmr.condition` and
      :func:`~teleassist.fusion.fuse` (:func:`~teleassist.fusion.fuse_mixture`) otherwise.
    """

    task: TaskModelLike
    config: AssistConfig
    out_space: StateSpace
    in_ambient: Array
    in_tangent: Array
    out_ambient: Array
    out_tangent: Array
    other_tangent: Array
    out_block: tuple[Array, Array]
    other_block: tuple[Array, Array]
    rotation_slices: tuple[tuple[slice, slice], ...]
    world_mixture: Callable[..., tuple[Array, Array]]
    prepare: Callable[..., None]
    fuse: Callable[..., None]
    local_means: Array
    local_covariances: Array
    local_precisions: Array
    n_mean_iter: int = 20
    n_fuse_iter: int = 20

    @classmethod
    def build(cls, task: TaskModelLike, config: AssistConfig | None = None) -> AssistModel:
        space = task.space
        out_tangent = space.tangent_indices(task.output_parts)
        others = np.setdiff1d(np.arange(space.n_tangent), out_tangent)
        out_space = space.subspace(task.output_parts)
        parts = tuple((p.kind, p.n_ambient) for p in out_space.parts)
        kind = _KIND_OF[parts[0][0]] if len(parts) == 1 else _k.KIND_POSE if parts == (("R", 3), ("S3", 4)) else None
        compiled = kind is not None and all(space.parts[space.part_names.index(p)].kind == "R"
                                            for p in task.input_parts)
        gate_parts = tuple(p for p in task.input_parts if p in task.output_parts)
        if not gate_parts and compiled:
            prepare, fuse_step = _prepare_regression_compiled, partial(_fuse_gmr_compiled, kind)
        elif not gate_parts:
            prepare, fuse_step = _prepare_regression, _fuse_gmr
        elif compiled and kind == _k.KIND_POSE:
            gate = out_space.tangent_indices(gate_parts)
            prepare, fuse_step = _prepare_fixture, partial(_fuse_fixture_compiled, gate)
        else:
            prepare, fuse_step = _prepare_fixture, partial(_fuse_fixture, gate_parts)
        return cls(
            task=task,
            config=config or AssistConfig(),
            out_space=out_space,
            in_ambient=space.ambient_indices(task.input_parts),
            in_tangent=space.tangent_indices(task.input_parts),
            out_ambient=space.ambient_indices(task.output_parts),
            out_tangent=out_tangent,
            other_tangent=others,
            out_block=np.ix_(out_tangent, out_tangent),
            other_block=np.ix_(others, others),
            rotation_slices=tuple(
                (space.ambient_slice(p.name), space.tangent_slice(p.name)) for p in space.parts if p.kind == "S3"
            ),
            world_mixture=_WORLD_MIXTURE.get(space.name, _world_mixture),
            prepare=prepare,
            fuse=fuse_step,
            local_means=np.ascontiguousarray(task.means, dtype=float),
            local_covariances=np.ascontiguousarray(task.covariances, dtype=float),
            local_precisions=np.ascontiguousarray(np.linalg.inv(task.covariances)),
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
    bases: Array | None = None  # the pose frames' product: the last means, (n_components, 7), and the Newton
    newton: Array | None = None  # matrices of their warm start, (n_components, 6, 6)
    fixture_last: Array | None = None  # a fixture's component means and products, and the operator's mean, at the
    # last tick (n_components + 1, 2, 7): the warm start of its products with the operator
    n_mixture_updates: int = 0
    n_cold_products: int = 0  # components whose frames' product ran the full Gauss-Newton (no warm start)
    n_cold_fixture_products: int = 0  # a fixture's products with the operator that started from the component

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
    """Recompute the world mixture and its factors when a frame moved (``model.world_mixture``, ``model.prepare``)."""
    if data.frame_poses is not None and _k.max_abs_difference(data.frame_poses, frame_poses) <= \
            model.config.frame_tolerance:
        return
    means, covs = model.world_mixture(model, data, frame_poses)
    model.prepare(model, data, means, covs)
    data.frame_poses = np.array(frame_poses, dtype=float)
    data.n_mixture_updates += 1


def _world_mixture(model: AssistModel, data: AssistData, frame_poses: Array) -> tuple[Array, Array]:
    return global_mixture(model.task.space, model.task.means, model.task.covariances, frame_poses)


def _world_mixture_compiled(model: AssistModel, data: AssistData, frame_poses: Array) -> tuple[Array, Array]:
    """The pose frames' product (:func:`teleassist._tick_kernels.frames_product_kernel`), warm-started from the
    last one."""
    warm = data.bases is not None
    if not warm:
        data.bases, data.newton = np.empty(model.local_means.shape[1:]), np.empty((model.local_means.shape[1], 6, 6))
    means, covs = np.empty(model.local_means.shape[1:]), np.empty(model.local_covariances.shape[1:])
    data.n_cold_products += _k.frames_product_kernel(
        model.local_means, model.local_covariances, model.local_precisions, np.ascontiguousarray(frame_poses),
        FRAMES_PRODUCT_ITER, MEAN_TOL, WARM_ITER, WARM_TOL, warm, data.bases, data.newton, means, covs)
    return means, covs


def _world_mixture_planar(model: AssistModel, data: AssistData, frame_poses: Array) -> tuple[Array, Array]:
    """The planar frames' product (:func:`teleassist._tick_kernels.planar_frames_product_kernel`)."""
    means, covs = np.empty(model.local_means.shape[1:]), np.empty(model.local_covariances.shape[1:])
    _k.planar_frames_product_kernel(model.local_means, model.local_covariances, model.local_precisions,
                                    np.ascontiguousarray(frame_poses), FRAMES_PRODUCT_ITER, PRODUCT_TOL, means, covs)
    return means, covs


_WORLD_MIXTURE = {"pose": _world_mixture_compiled, "planar": _world_mixture_planar}  # the compiled frames' products


def _prepare_regression(model: AssistModel, data: AssistData, means: Array, covs: Array) -> None:
    """GMR's fixed factors for the world mixture (eqs. (4)-(6)) and the responsibilities' log normalisers."""
    task = model.task
    reg = regression(task.space, task.weights, means, covs, task.input_parts, task.output_parts)
    data.reg = reg
    d_in = reg.prec_chol_in.shape[-1]
    data.log_norm = (
        reg.log_weights
        + np.sum(np.log(np.diagonal(reg.prec_chol_in, axis1=-2, axis2=-1)), axis=-1)
        - 0.5 * d_in * np.log(2.0 * np.pi)
    )
    data.coef = np.ascontiguousarray(reg.coef)


def _prepare_regression_compiled(model: AssistModel, data: AssistData, means: Array, covs: Array) -> None:
    """:func:`_prepare_regression` compiled (:func:`teleassist._tick_kernels.regression_kernel`), in place."""
    if data.reg is None:
        task = model.task
        data.reg = regression(task.space, task.weights, means, covs, task.input_parts, task.output_parts)
        data.log_norm, data.coef = np.empty(len(task.weights)), np.empty(data.reg.coef.shape)
    reg = data.reg
    _k.regression_kernel(reg.log_weights, means, covs, model.in_ambient, model.in_tangent, model.out_ambient,
                         model.out_tangent, reg.mean_in, reg.mean_out, reg.prec_chol_in,
                         data.log_norm, data.coef, reg.cov_out)


def _prepare_fixture(model: AssistModel, data: AssistData, means: Array, covs: Array) -> None:
    """A fixture's world mixture over the output parts: log weights, means, covariances and their inverses."""
    ot = model.out_tangent
    out_covs = np.ascontiguousarray(covs[:, ot[:, None], ot])
    out_precs = np.empty_like(out_covs)
    _k.spd_inverse_many(out_covs, out_precs)
    data.mixture = (np.log(model.task.weights), np.ascontiguousarray(means[:, model.out_ambient]), out_covs,
                    out_precs)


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
    model.fuse(model, data, state, command, command_covariance)
    _k.assemble_kernel(command, model.out_ambient, model.out_tangent, model.other_tangent, data.fused_mean,
                       data.fused_authority, data.fused_precision, data.operator_other_precision, data.reference,
                       data.authority, data.precision)
    _gains(model, data)


def _fuse_gmr_compiled(kind: int, model: AssistModel, data: AssistData, state: Array, command: Array,
                       command_covariance: Array) -> None:
    """GMR (eqs. (3)-(7)) and the product with the operator (8)-(9), compiled (twins of :func:`_fuse_gmr`)."""
    reg = data.reg
    _k.predict_kernel(
        kind, state[model.in_ambient], reg.mean_in, reg.prec_chol_in, data.log_norm, data.coef, reg.mean_out,
        reg.cov_out, model.n_mean_iter, data.model_mean, data.model_covariance,
    )
    _k.fuse_kernel(
        kind, data.model_mean, data.model_covariance, command[model.out_ambient], data.operator_out_precision,
        model.n_fuse_iter, FUSE_TOL, data.fused_mean, data.fused_precision, data.fused_authority,
    )


def _fuse_gmr(model: AssistModel, data: AssistData, state: Array, command: Array, command_covariance: Array) -> None:
    """GMR (:func:`teleassist.gmr.condition`) and the product with the operator (:func:`teleassist.fusion.fuse`)."""
    g = condition(data.reg, state[model.in_ambient][None, :], n_mean_iter=model.n_mean_iter)
    data.model_mean[:], data.model_covariance[:] = g.mean[0], g.covariance[0]
    fused = fuse(model.out_space, g.mean[0], g.covariance[0], command[model.out_ambient],
                 command_covariance[model.out_block])
    data.fused_mean[:] = fused.mean
    data.fused_precision[:] = np.linalg.inv(fused.covariance)
    data.fused_authority[:] = fused.authority


def _fuse_fixture_compiled(gate: Array, model: AssistModel, data: AssistData, state: Array, command: Array,
                           command_covariance: Array) -> None:
    """The operator's Gaussian fused with a whole pose mixture, its components weighed on the tangent coordinates
    ``gate`` (the compiled twin of :func:`_fuse_fixture`)."""
    log_weights, means, covs, precs = data.mixture
    if data.fixture_last is None:
        data.fixture_last = np.full((len(means) + 1, 2, 7), np.inf)
    data.n_cold_fixture_products += _k.fixture_kernel(
        gate, log_weights, means, covs, precs, command[model.out_ambient], command_covariance[model.out_block],
        data.operator_out_precision, model.n_mean_iter, model.n_fuse_iter, FUSE_TOL, FIXTURE_WARM_STEP,
        data.fixture_last, data.fused_mean, data.fused_precision, data.fused_authority, data.model_mean,
        data.model_covariance,
    )


def _fuse_fixture(gate_parts: tuple[str, ...], model: AssistModel, data: AssistData, state: Array, command: Array,
                  command_covariance: Array) -> None:
    """The operator's Gaussian fused with the whole world mixture (:func:`teleassist.fusion.fuse_mixture`)."""
    log_weights, means, covs, _ = data.mixture
    fused = fuse_mixture(model.out_space, np.exp(log_weights), means, covs, gate_parts, command[model.out_ambient],
                         command_covariance[model.out_block], n_mean_iter=model.n_mean_iter)
    data.model_mean[:], data.model_covariance[:] = fused.model_mean, fused.model_covariance
    data.fused_mean[:] = fused.mean
    data.fused_precision[:] = np.linalg.inv(fused.covariance)
    data.fused_authority[:] = fused.authority


def _operator_precision(model: AssistModel, data: AssistData, command_covariance: Array) -> None:
    """Inverses of the operator's covariance blocks, recomputed only when the covariance changes."""
    if data.operator_covariance is not None and \
            _k.max_abs_difference(data.operator_covariance, command_covariance) == 0.0:
        return
    data.operator_covariance = np.array(command_covariance, dtype=float)
    data.operator_out_precision = np.linalg.inv(command_covariance[model.out_block])
    data.operator_other_precision = np.linalg.inv(command_covariance[model.other_block]) \
        if len(model.other_tangent) else np.zeros((0, 0))


def _gains(model: AssistModel, data: AssistData) -> None:
    """LQR gains of ``data.precision`` (body frame of the reference), then rotated into the world frame."""
    c = model.config
    _k.gains_kernel(data.precision, c.control_cost, c.dt_s, 1.0 / c.min_variance, data.stiffness, data.damping)
    for sa, st in model.rotation_slices:
        _k.rotate_block_kernel(data.reference[sa], st.start, data.stiffness, data.damping)


WARM_UP_VARIANCE = 1e-2  # operator variance of the warm-up tick, in m^2 / rad^2 (its result is discarded)


def identity_state(space: StateSpace) -> Array:
    """The identity element of ``space``: zeros, with ``(1, 0, 0, 0)`` for every quaternion part.

    Returns
    -------
    x : ndarray of shape (n_ambient,)
    """
    x = np.zeros(space.n_ambient)
    for part in space.parts:
        if part.kind == "S3":
            x[space.ambient_slice(part.name).start] = 1.0
    return x



@dataclass(frozen=True)
class _WarmUpTask:
    """One component at the identity, one frame: a task model that exercises every compiled kernel of a tick
    (``fixture``: the whole state as output, a virtual fixture's kernels)."""

    space: StateSpace
    fixture: bool = False
    model_id: str = "warm-up"
    version: int = 1
    frame_names: tuple[str, ...] = ("warm-up",)

    @property
    def input_parts(self) -> tuple[str, ...]:
        return self.space.part_names[:1]

    @property
    def output_parts(self) -> tuple[str, ...]:
        return self.space.part_names if self.fixture else self.space.part_names[1:2]

    @property
    def weights(self) -> Array:
        return np.ones(1)

    @property
    def means(self) -> Array:
        return identity_state(self.space)[None, None, :]

    @property
    def covariances(self) -> Array:
        return np.eye(self.space.n_tangent)[None, None, :, :] * WARM_UP_VARIANCE


def warm_up(space: StateSpace, config: AssistConfig | None = None) -> None:
    """Run one assistance tick on a one-component model of ``space`` (two parts or more), and on a fixture model
    too in the pose space: every compiled kernel of :func:`assist_tick` is then loaded (or compiled), off the
    caller's control loop."""
    x = identity_state(space)
    for fixture in (False, True) if space.name == "pose" else (False,):
        model = AssistModel.build(_WarmUpTask(space, fixture), config or AssistConfig())
        assist_tick(model, AssistData.for_model(model), x[None, :], x, x,
                    np.eye(space.n_tangent) * WARM_UP_VARIANCE)


@dataclass(frozen=True)
class PassthroughTask:
    """A task description without components, for :func:`passthrough_tick` only.

    :meth:`AssistModel.build <teleassist.assist.AssistModel.build>` needs an input/output split to lay out its
    buffers; passthrough uses none of it (only the gain table and the rotation of the orientation blocks), so the
    first part stands for both. Never given to :func:`~teleassist.assist.assist_tick`.
    """

    space: StateSpace
    model_id: str = ""
    version: int = 0
    frame_names: tuple[str, ...] = ()
    weights: Array = field(default_factory=lambda: np.zeros(0))
    means: Array = field(default_factory=lambda: np.zeros((0, 0, 0)))
    covariances: Array = field(default_factory=lambda: np.zeros((0, 0, 0, 0)))

    @property
    def input_parts(self) -> tuple[str, ...]:
        return self.space.part_names[:1]

    @property
    def output_parts(self) -> tuple[str, ...]:
        return self.space.part_names[:1]


def passthrough_tick(model: AssistModel, data: AssistData, command: Array, command_covariance: Array) -> None:
    """No learned model: the reference is the operator's command with gains from the operator's covariance."""
    data.reference[:] = command
    data.authority[:] = 0.0
    data.precision[:] = np.linalg.inv(command_covariance)
    data.precision += data.precision.T
    data.precision *= 0.5
    _gains(model, data)


