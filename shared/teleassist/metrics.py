"""Metrics of an NDT run: does the probe meet the task constraint near the surface and follow the operator far from it?

Pure functions for the planar and pose NDT tasks and the plug task, one run or an assisted run against an unassisted
one; what each measures, the near/far split and the error conventions are in docs/design/metrics.md.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist import quaternion as quat
from teleassist.spaces import PLANAR, POSE, StateSpace, space_from_name, wrap_angle
from teleassist.synthetic import PLANAR_NDT_LOCAL_ANGLE, ndt_probe_orientation, plug_goal_pose

__all__ = [
    "FOLLOW_FAR_FACTOR",
    "FOLLOW_FAR_FLOOR_RAD",
    "HELPS_NEAR_RATIO",
    "NDT_PROBE_TARGET",
    "PLANAR_FAR_M",
    "PLANAR_NEAR_M",
    "PLANAR_TASK_ANGLE",
    "PLUG_APPROACH_M",
    "PLUG_FINAL_S",
    "PLUG_FREE_FLOOR_M",
    "POSE_FAR_M",
    "POSE_NEAR_M",
    "comparison",
    "continuous_rotvecs",
    "held_states",
    "interpolate_states",
    "planar_ndt_metrics",
    "plug_comparison",
    "plug_metrics",
    "pose_ndt_metrics",
    "tracking_error",
]

Array = NDArray[np.float64]

PLANAR_TASK_ANGLE = PLANAR_NDT_LOCAL_ANGLE  # rad, in the surface frame: the probe points at the line
NDT_PROBE_TARGET = ndt_probe_orientation()  # (w, x, y, z) in the surface frame: 45 degrees to the surface
NDT_PROBE_TARGET.setflags(write=False)

PLANAR_NEAR_M = 0.1  # m; planar samples closer to the line than this are "near" (the demonstrations' near band)
PLANAR_FAR_M = 0.4  # m; planar samples farther than this are "far" (the start of the demonstrations' far band)
POSE_NEAR_M = 0.05  # m; pose samples lower above the surface than this are "near"
POSE_FAR_M = 0.25  # m; pose samples higher than this are "far"

HELPS_NEAR_RATIO = 0.5  # assistance helps near the surface if it at least halves the near error (RMS)
FOLLOW_FAR_FLOOR_RAD = 0.15  # rad; far from the surface the assisted probe may deviate this much from the operator
FOLLOW_FAR_FACTOR = 2.0  # ... or this many times the unassisted deviation, whichever is larger
PLUG_FINAL_S = 0.5  # s; the plug's final error is averaged over the last this many seconds of the script
PLUG_APPROACH_M = 0.1  # m; plug samples farther than this from the goal are the approach
PLUG_FREE_FLOOR_M = 0.03  # m; during the approach the assisted arm may deviate this much from the operator ...


# ---- statistics ---------------------------------------------------------------------------------------------------
def _rms(x: Array) -> float | None:
    return float(np.sqrt(np.mean(np.square(x)))) if x.size else None


def _max_abs(x: Array) -> float | None:
    return float(np.max(np.abs(x))) if x.size else None


def _mean(x: Array) -> float | None:
    return float(np.mean(x)) if x.size else None


def _min(x: Array) -> float | None:
    return float(np.min(x)) if x.size else None


def _max(x: Array) -> float | None:
    return float(np.max(x)) if x.size else None


def _deg(value: float | None) -> float | None:
    return None if value is None else math.degrees(value)


def _ratio(num: float | None, den: float | None) -> float | None:
    if num is None or den is None or den == 0.0:
        return None
    return num / den


def _angle_stats(prefix: str, err: Array, *, signed: bool = False) -> dict:
    """RMS and largest absolute value of angles ``err`` (rad), in rad and degrees; the mean too if ``signed``."""
    rms, largest = _rms(err), _max_abs(err)
    out = {
        f"{prefix}_rms_rad": rms,
        f"{prefix}_max_rad": largest,
        f"{prefix}_rms_deg": _deg(rms),
        f"{prefix}_max_deg": _deg(largest),
    }
    if signed:
        mean = _mean(err)
        out[f"{prefix}_mean_rad"] = mean
        out[f"{prefix}_mean_deg"] = _deg(mean)
    return out


# ---- validation ---------------------------------------------------------------------------------------------------
def _space(space: StateSpace | str) -> StateSpace:
    return space if isinstance(space, StateSpace) else space_from_name(str(space))


def _times(t: ArrayLike, what: str) -> Array:
    t = np.asarray(t, dtype=float)
    if t.ndim != 1 or t.size == 0:
        raise ValueError(f"{what}: expected a non-empty array of shape (n_samples,), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError(f"{what}: contains NaN or infinite values")
    if np.any(np.diff(t) < 0.0):
        i = int(np.argmax(np.diff(t) < 0.0))
        raise ValueError(f"{what}: times must not decrease, but {what}[{i + 1}] = {t[i + 1]!r} < {what}[{i}] = "
                         f"{t[i]!r}")
    return t


def _stream(space: StateSpace, t: ArrayLike, X: ArrayLike, t_what: str, x_what: str) -> tuple[Array, Array]:
    t = _times(t, t_what)
    X = space.check_states(X, what=x_what)
    if len(X) != len(t):
        raise ValueError(f"{x_what}: {len(X)} states for the {len(t)} times of {t_what}; they must match")
    return t, X


def _surface(space: StateSpace, surface: ArrayLike) -> tuple[Array, Array]:
    surface = np.asarray(surface, dtype=float)
    if surface.shape != (space.n_ambient,):
        raise ValueError(f"surface: expected a {space.name!r} pose of shape ({space.n_ambient},), got shape "
                         f"{surface.shape}")
    return space.frame_from_pose(space.check_states(surface[None], what="surface")[0])


def _bands(near: float, far: float) -> None:
    if not (math.isfinite(near) and math.isfinite(far) and 0.0 < near <= far):
        raise ValueError(f"near and far: expected 0 < near <= far (m), got near={near!r}, far={far!r}")


# ---- resampling ---------------------------------------------------------------------------------------------------
def interpolate_states(space: StateSpace, t_src: Array, X_src: Array, t_query: Array) -> Array:
    """States of a stream at other times, interpolated along the geodesic between neighbouring samples.

    .. math:: x(t) = \\mathrm{Exp}_{x_i}\\big(\\alpha \\, \\mathrm{Log}_{x_i}(x_{i+1})\\big), \\quad
              \\alpha = \\frac{t - t_i}{t_{i+1} - t_i}, \\quad t_i \\le t < t_{i+1}

    (linear for positions, along the shorter arc for angles, slerp for quaternions). Before the first sample and
    after the last one the end states are held.

    Parameters
    ----------
    space : StateSpace
    t_src : array of shape (n_samples,)
        Non-decreasing times in s.
    X_src : array of shape (n_samples, n_ambient)
    t_query : array of shape (n_queries,)

    Returns
    -------
    array of shape (n_queries, n_ambient)
        Canonical states.
    """
    t_src = np.asarray(t_src, dtype=float)
    X_src = np.asarray(X_src, dtype=float)
    t_query = np.asarray(t_query, dtype=float)
    if len(t_src) == 1:
        return space.canonicalize(np.repeat(X_src, len(t_query), axis=0))
    # i is the last sample at or before t (side="right"), so t[i] <= t < t[i + 1] and the step is positive.
    i = np.clip(np.searchsorted(t_src, t_query, side="right") - 1, 0, len(t_src) - 2)
    alpha = np.clip((t_query - t_src[i]) / (t_src[i + 1] - t_src[i]), 0.0, 1.0)
    step = space.log(X_src[i], X_src[i + 1])
    return space.exp(X_src[i], alpha[:, None] * step)


def held_states(t_src: Array, X_src: Array, t_query: Array) -> tuple[Array, Array]:
    """The sample of a stream that is active at each query time (zero-order hold), for a stream of references.

    Parameters
    ----------
    t_src : array of shape (n_samples,)
        Non-decreasing times in s.
    X_src : array of shape (n_samples, n_ambient)
    t_query : array of shape (n_queries,)

    Returns
    -------
    states : array of shape (n_active, n_ambient)
        For every query at or after ``t_src[0]``, the last sample with ``t_src <= t``.
    active : bool array of shape (n_queries,)
        Which queries have a sample (those before the first sample have none).
    """
    i = np.searchsorted(np.asarray(t_src, dtype=float), np.asarray(t_query, dtype=float), side="right") - 1
    active = i >= 0
    return np.asarray(X_src, dtype=float)[i[active]], active


# ---- Section IV: planar NDT ---------------------------------------------------------------------------------------
def planar_ndt_metrics(
    surface: ArrayLike,
    t: ArrayLike,
    states: ArrayLike,
    t_cmd: ArrayLike,
    commands: ArrayLike,
    near: float = PLANAR_NEAR_M,
    far: float = PLANAR_FAR_M,
) -> dict:
    """Near and far behaviour of a planar NDT run (Section IV, Figs. 2 right and 3).

    In the surface frame (eq. 1), with ``x2`` the local distance to the line,

    - near (``x2 < near``): the angle error to the task angle (pointing at the line, local angle ``-pi/2``),
      ``e_n = wrap(x3_n^(surface) + pi/2)``;
    - far (``x2 > far``): the deviation of the measured angle from the operator's commanded angle at the same
      time, ``d_n = wrap(x3_n - u3(t_n))``, with the commands interpolated to the state times
      (:func:`interpolate_states`).

    Parameters
    ----------
    surface : array-like of shape (3,)
        The line's frame ``(x, y, angle)`` (m, m, rad) during the run; local ``x1`` runs along the line, ``x2``
        along its normal towards the probe's side.
    t : array-like of shape (n_samples,)
        Times of the measured states in s, non-decreasing.
    states : array-like of shape (n_samples, 3)
        Measured probe states ``(x1, x2, angle)`` in the world frame.
    t_cmd : array-like of shape (n_commands,)
        Times of the operator's commands in s, on the same clock as ``t``.
    commands : array-like of shape (n_commands, 3)
        The operator's commands in the world frame.
    near, far : float, default=0.1, 0.4
        Distance thresholds in m, ``0 < near <= far``.

    Returns
    -------
    dict
        - ``space`` (``"planar"``) and ``n_samples``;
        - ``near``: ``threshold_m``, ``n_samples``, ``angle_error_{rms,max,mean}_{rad,deg}`` (``mean`` is signed)
          and ``deviation_from_operator_rms_rad`` (how far the probe was from the operator's angle there);
        - ``far``: ``threshold_m``, ``n_samples`` and ``deviation_from_operator_{rms,max}_{rad,deg}``;
        - ``position_error_{rms,max}_m``: the distance between measured and commanded positions, all samples.

        Statistics of an empty set are ``None``.
    """
    _bands(near, far)
    A, b = _surface(PLANAR, surface)
    t, X = _stream(PLANAR, t, states, "t", "states")
    t_cmd, U = _stream(PLANAR, t_cmd, commands, "t_cmd", "commands")
    U_at = interpolate_states(PLANAR, t_cmd, U, t)
    local = PLANAR.to_local(X, A, b)
    distance = local[:, 1]
    is_near, is_far = distance < near, distance > far
    angle_error = wrap_angle(local[:, 2] - PLANAR_TASK_ANGLE)
    command_deviation = wrap_angle(X[:, 2] - U_at[:, 2])
    position_error = np.linalg.norm(X[:, :2] - U_at[:, :2], axis=1)
    return {
        "space": PLANAR.name,
        "n_samples": len(t),
        "near": {
            "threshold_m": float(near),
            "n_samples": int(is_near.sum()),
            **_angle_stats("angle_error", angle_error[is_near], signed=True),
            "deviation_from_operator_rms_rad": _rms(command_deviation[is_near]),
        },
        "far": {
            "threshold_m": float(far),
            "n_samples": int(is_far.sum()),
            **_angle_stats("deviation_from_operator", command_deviation[is_far]),
        },
        "position_error_rms_m": _rms(position_error),
        "position_error_max_m": _max_abs(position_error),
    }


# ---- Section V: NDT with full poses -------------------------------------------------------------------------------
def pose_ndt_metrics(
    surface: ArrayLike,
    t: ArrayLike,
    states: ArrayLike,
    t_cmd: ArrayLike,
    commands: ArrayLike,
    near: float = POSE_NEAR_M,
    far: float = POSE_FAR_M,
    target: ArrayLike = NDT_PROBE_TARGET,
) -> dict:
    """Near and far behaviour of an NDT run with full poses (Section V, Fig. 5).

    In the surface frame (eq. 1: local position ``R_s^T (p - p_s)``, local orientation ``conj(q_s) * q``), with the
    height ``h`` the local ``z`` (along the surface normal),

    - near (``h < near``): the angle between the probe's local orientation and the task orientation ``q*``
      (``target``), :math:`\\theta_n = 2 \\operatorname{atan2}(|v|, |w|)` of ``conj(q*) * q_n^(surface)``
      (sign-aware); and the angle between the probe axis (its ``z`` axis) and the inward surface normal ``-n``,
      :math:`\\beta_n = \\arccos(-z_n \\cdot n)`, 45 degrees for the default target;
    - far (``h > far``): the angle between the measured orientation and the operator's commanded orientation at
      the same time (commands slerped to the state times, :func:`interpolate_states`).

    Parameters
    ----------
    surface : array-like of shape (7,)
        The surface frame ``(p, q)`` during the run (m, unit quaternion ``(w, x, y, z)``), its ``z`` axis the
        surface normal.
    t : array-like of shape (n_samples,)
        Times of the measured states in s, non-decreasing.
    states : array-like of shape (n_samples, 7)
        Measured tool poses in the world frame; the probe points along the tool's ``z`` axis.
    t_cmd : array-like of shape (n_commands,)
        Times of the operator's commands in s, on the same clock as ``t``.
    commands : array-like of shape (n_commands, 7)
        The operator's commands in the world frame.
    near, far : float, default=0.05, 0.25
        Height thresholds in m, ``0 < near <= far``.
    target : array-like of shape (4,), default=NDT_PROBE_TARGET
        Task orientation of the probe in the surface frame (either sign).

    Returns
    -------
    dict
        - ``space`` (``"pose"``) and ``n_samples``;
        - ``near``: ``threshold_m``, ``n_samples``, ``angle_error_{rms,max}_{rad,deg}`` (to the target),
          ``probe_normal_angle_{mean,min,max}_deg`` and ``deviation_from_operator_rms_rad``;
        - ``far``: ``threshold_m``, ``n_samples`` and ``deviation_from_operator_{rms,max}_{rad,deg}``;
        - ``position_error_{rms,max}_m``: ``|p - p_cmd|`` over all samples.

        Statistics of an empty set are ``None``.
    """
    _bands(near, far)
    A, b = _surface(POSE, surface)
    target = np.asarray(target, dtype=float)
    if target.shape != (4,) or not np.all(np.isfinite(target)) or abs(np.linalg.norm(target) - 1.0) > 1e-6:
        raise ValueError(f"target: expected a unit quaternion (w, x, y, z) of shape (4,), got {target!r}")
    t, X = _stream(POSE, t, states, "t", "states")
    t_cmd, U = _stream(POSE, t_cmd, commands, "t_cmd", "commands")
    U_at = interpolate_states(POSE, t_cmd, U, t)
    local = POSE.to_local(X, A, b)
    height = local[:, 2]
    is_near, is_far = height < near, height > far
    angle_error = quat.angle_between(local[:, 3:], target)
    probe_axis = quat.matrix_from_quaternion(local[:, 3:])[:, :, 2]  # tool z in the surface frame
    probe_normal = np.arccos(np.clip(-probe_axis[:, 2], -1.0, 1.0))  # angle to the inward normal -e_z
    command_deviation = quat.angle_between(X[:, 3:], U_at[:, 3:])
    position_error = np.linalg.norm(X[:, :3] - U_at[:, :3], axis=1)
    near_normal_deg = np.degrees(probe_normal[is_near])
    return {
        "space": POSE.name,
        "n_samples": len(t),
        "near": {
            "threshold_m": float(near),
            "n_samples": int(is_near.sum()),
            **_angle_stats("angle_error", angle_error[is_near]),
            "probe_normal_angle_mean_deg": _mean(near_normal_deg),
            "probe_normal_angle_min_deg": _min(near_normal_deg),
            "probe_normal_angle_max_deg": _max(near_normal_deg),
            "deviation_from_operator_rms_rad": _rms(command_deviation[is_near]),
        },
        "far": {
            "threshold_m": float(far),
            "n_samples": int(is_far.sum()),
            **_angle_stats("deviation_from_operator", command_deviation[is_far]),
        },
        "position_error_rms_m": _rms(position_error),
        "position_error_max_m": _max_abs(position_error),
    }


# ---- reference tracking -------------------------------------------------------------------------------------------
def tracking_error(
    t: ArrayLike, states: ArrayLike, t_ref: ArrayLike, refs: ArrayLike, space: StateSpace | str
) -> dict:
    """How closely the measured state follows the reference that is active at each state time.

    The reference active at ``t_n`` is the last one sent at or before it (zero-order hold, :func:`held_states`);
    states before the first reference are not counted. The position error is ``|p_n - p_ref|`` (m) and the
    orientation error the geodesic angle (rad): ``|wrap(x3 - x3_ref)|`` on S^1, the sign-aware
    :func:`teleassist.quaternion.angle_between` on S^3.

    Parameters
    ----------
    t : array-like of shape (n_samples,)
        Times of the measured states in s, non-decreasing.
    states : array-like of shape (n_samples, n_ambient)
    t_ref : array-like of shape (n_refs,)
        Times of the references in s, on the same clock, non-decreasing.
    refs : array-like of shape (n_refs, n_ambient)
        The fused references (eqs. 8-9), in the world frame.
    space : StateSpace or str
        ``planar`` or ``pose`` (a space with a ``position`` part and at most one rotation part).

    Returns
    -------
    dict
        ``n_samples`` (the states counted), ``position_error_{rms,max}_m`` and
        ``orientation_error_{rms,max}_{rad,deg}``; ``None`` where there is nothing to measure.
    """
    space = _space(space)
    t, X = _stream(space, t, states, "t", "states")
    t_ref, R = _stream(space, t_ref, refs, "t_ref", "refs")
    R_at, active = held_states(t_ref, R, t)
    X = X[active]
    out: dict = {"n_samples": int(active.sum())}
    position = [p for p in space.parts if p.kind == "R"]
    rotation = [p for p in space.parts if p.kind != "R"]
    if len(rotation) > 1:
        raise ValueError(f"space {space.name!r} has {len(rotation)} rotation parts; tracking_error takes at most one")
    if position:
        idx = space.ambient_indices([p.name for p in position])
        err = np.linalg.norm(X[:, idx] - R_at[:, idx], axis=1)
        out["position_error_rms_m"] = _rms(err)
        out["position_error_max_m"] = _max_abs(err)
    if rotation:
        sa = space.ambient_slice(rotation[0].name)
        if rotation[0].kind == "S1":
            err = np.abs(wrap_angle(X[:, sa.start] - R_at[:, sa.start]))
        else:
            err = quat.angle_between(X[:, sa], R_at[:, sa])
        out.update(_angle_stats("orientation_error", err))
    return out


# ---- assisted versus unassisted -----------------------------------------------------------------------------------
def comparison(unassisted: dict, assisted: dict) -> dict:
    """Compare two runs of the same script, without and with assistance.

    Parameters
    ----------
    unassisted, assisted : dict
        Results of :func:`planar_ndt_metrics` or :func:`pose_ndt_metrics` for the two runs (same space).

    Returns
    -------
    dict
        - ``space``;
        - ``near_error_ratio``: assisted / unassisted near angle error (RMS); below 1 the assistance helped;
        - ``far_deviation_ratio``: assisted / unassisted far deviation from the operator (RMS), ``None`` when the
          unassisted deviation is exactly 0;
        - ``assistance_helps_near``: the assisted near error is below ``HELPS_NEAR_RATIO`` (0.5) times the
          unassisted one;
        - ``operator_followed_far``: the assisted far deviation is below
          ``max(FOLLOW_FAR_FLOOR_RAD, FOLLOW_FAR_FACTOR * unassisted)`` (0.15 rad, 2x);
        - the four RMS values compared, in rad, under ``{unassisted,assisted}_{near_error,far_deviation}_rms_rad``.
        A verdict is ``False`` when a run has no near (or far) samples.
    """
    for name, run in (("unassisted", unassisted), ("assisted", assisted)):
        ok = (isinstance(run.get("near"), dict) and "angle_error_rms_rad" in run["near"]
              and isinstance(run.get("far"), dict) and "deviation_from_operator_rms_rad" in run["far"])
        if "space" not in run or not ok:
            raise ValueError(f"{name}: not a result of planar_ndt_metrics or pose_ndt_metrics (needs 'space', "
                             "near.angle_error_rms_rad and far.deviation_from_operator_rms_rad)")
    if unassisted["space"] != assisted["space"]:
        raise ValueError(f"the runs are in different spaces: unassisted {unassisted['space']!r}, assisted "
                         f"{assisted['space']!r}")
    u_near, a_near = unassisted["near"]["angle_error_rms_rad"], assisted["near"]["angle_error_rms_rad"]
    u_far = unassisted["far"]["deviation_from_operator_rms_rad"]
    a_far = assisted["far"]["deviation_from_operator_rms_rad"]
    helps = u_near is not None and a_near is not None and a_near < HELPS_NEAR_RATIO * u_near
    followed = u_far is not None and a_far is not None and a_far < max(FOLLOW_FAR_FLOOR_RAD, FOLLOW_FAR_FACTOR * u_far)
    return {
        "space": assisted["space"],
        "unassisted_near_error_rms_rad": u_near,
        "assisted_near_error_rms_rad": a_near,
        "unassisted_far_deviation_rms_rad": u_far,
        "assisted_far_deviation_rms_rad": a_far,
        "near_error_ratio": _ratio(a_near, u_near),
        "far_deviation_ratio": _ratio(a_far, u_far),
        "assistance_helps_near": bool(helps),
        "operator_followed_far": bool(followed),
    }


# ---- the plug task ------------------------------------------------------------------------------------------------
def plug_metrics(
    socket: ArrayLike,
    t: ArrayLike,
    states: ArrayLike,
    t_cmd: ArrayLike,
    commands: ArrayLike,
    final_s: float = PLUG_FINAL_S,
    approach: float = PLUG_APPROACH_M,
    approach_after_s: float = 0.0,
) -> dict:
    """Final error at the socket and freedom during the approach of one plug run (pose space).

    With the goal ``g`` of :func:`teleassist.synthetic.plug_goal_pose` for the socket:

    - final: the states of the last ``final_s`` seconds before the operator's last command, their position error
      ``|p - p_g|`` and orientation error (sign-aware geodesic angle to ``q_g``), mean and max; the same for the
      operator's commands over that window (where the operator aimed);
    - approach: the states farther than ``approach`` from the goal and at least ``approach_after_s`` after the
      operator's first command (a console's transition to its script's start is not the operator's approach), the
      distance of the arm from the operator's command at the same time (commands slerped,
      :func:`interpolate_states`) and the angle between them, RMS.

    Parameters
    ----------
    socket : array-like of shape (7,)
        The socket frame ``(p, q)`` during the run.
    t, states, t_cmd, commands
        As :func:`pose_ndt_metrics`: measured tool poses and the operator's commands, world frame, one clock.
    final_s : float, default=0.5
    approach : float, default=0.1
        In m.
    approach_after_s : float, default=0.0

    Returns
    -------
    dict
        ``space``, ``n_samples``, ``goal`` (7 numbers), ``final`` (``window_s``, ``n_samples``,
        ``position_error_{mean,max}_m``, ``orientation_error_{mean,max}_deg``,
        ``operator_position_error_mean_m``, ``operator_orientation_error_mean_deg``) and ``approach``
        (``threshold_m``, ``n_samples``, ``deviation_from_operator_rms_m``,
        ``orientation_deviation_from_operator_rms_deg``). Statistics of an empty set are ``None``.
    """
    if not (np.isfinite(final_s) and final_s > 0 and np.isfinite(approach) and approach > 0):
        raise ValueError(f"final_s and approach must be positive, got {final_s!r} and {approach!r}")
    if not (np.isfinite(approach_after_s) and approach_after_s >= 0):
        raise ValueError(f"approach_after_s must be >= 0, got {approach_after_s!r}")
    socket = np.asarray(socket, dtype=float)
    if socket.shape != (7,) or not np.all(np.isfinite(socket)) or np.linalg.norm(socket[3:]) < 1e-9:
        raise ValueError(f"socket: expected a finite (p, q) of shape (7,), got {socket!r}")
    goal = plug_goal_pose(socket)
    t, X = _stream(POSE, t, states, "t", "states")
    t_cmd, U = _stream(POSE, t_cmd, commands, "t_cmd", "commands")
    final = t >= t_cmd[-1] - final_s
    final &= t <= t_cmd[-1]
    final_cmd = t_cmd >= t_cmd[-1] - final_s
    pos_err = np.linalg.norm(X[:, :3] - goal[:3], axis=1)
    ori_err = np.degrees(quat.angle_between(X[:, 3:], goal[3:]))
    U_at = interpolate_states(POSE, t_cmd, U, t)
    is_approach = (pos_err > approach) & (t >= t_cmd[0] + approach_after_s)
    deviation = np.linalg.norm(X[:, :3] - U_at[:, :3], axis=1)
    angle_deviation = np.degrees(quat.angle_between(X[:, 3:], U_at[:, 3:]))
    return {
        "space": POSE.name,
        "n_samples": len(t),
        "goal": goal.tolist(),
        "final": {
            "window_s": float(final_s),
            "n_samples": int(final.sum()),
            "position_error_mean_m": _mean(pos_err[final]),
            "position_error_max_m": _max(pos_err[final]),
            "orientation_error_mean_deg": _mean(ori_err[final]),
            "orientation_error_max_deg": _max(ori_err[final]),
            "operator_position_error_mean_m": _mean(np.linalg.norm(U[final_cmd, :3] - goal[:3], axis=1)),
            "operator_orientation_error_mean_deg": _mean(np.degrees(quat.angle_between(U[final_cmd, 3:], goal[3:]))),
        },
        "approach": {
            "threshold_m": float(approach),
            "n_samples": int(is_approach.sum()),
            "deviation_from_operator_rms_m": _rms(deviation[is_approach]),
            "orientation_deviation_from_operator_rms_deg": _rms(angle_deviation[is_approach]),
        },
    }


def plug_comparison(unassisted: dict, assisted: dict) -> dict:
    """Compare two plug runs of the same operator script, without and with assistance (:func:`plug_metrics`).

    Returns
    -------
    dict
        ``final_position_error_ratio`` and ``final_orientation_error_ratio`` (assisted / unassisted, means over the
        final window); ``assistance_helps_final``: both below ``HELPS_NEAR_RATIO`` (0.5);
        ``approach_deviation_ratio``; ``approach_free``: the assisted approach deviation from the operator is below
        ``max(PLUG_FREE_FLOOR_M, FOLLOW_FAR_FACTOR * unassisted)`` (0.03 m, 2x); and the values compared. A verdict
        is ``False`` when a value is missing.
    """
    for name, run in (("unassisted", unassisted), ("assisted", assisted)):
        if not (isinstance(run.get("final"), dict) and isinstance(run.get("approach"), dict)):
            raise ValueError(f"{name}: not a result of plug_metrics (needs 'final' and 'approach')")
    u_p, a_p = unassisted["final"]["position_error_mean_m"], assisted["final"]["position_error_mean_m"]
    u_o, a_o = unassisted["final"]["orientation_error_mean_deg"], assisted["final"]["orientation_error_mean_deg"]
    u_d = unassisted["approach"]["deviation_from_operator_rms_m"]
    a_d = assisted["approach"]["deviation_from_operator_rms_m"]
    known = all(v is not None for v in (u_p, a_p, u_o, a_o))
    helps = known and a_p < HELPS_NEAR_RATIO * u_p and a_o < HELPS_NEAR_RATIO * u_o
    free = u_d is not None and a_d is not None and a_d < max(PLUG_FREE_FLOOR_M, FOLLOW_FAR_FACTOR * u_d)
    return {
        "space": POSE.name,
        "unassisted_final_position_error_m": u_p,
        "assisted_final_position_error_m": a_p,
        "unassisted_final_orientation_error_deg": u_o,
        "assisted_final_orientation_error_deg": a_o,
        "unassisted_approach_deviation_rms_m": u_d,
        "assisted_approach_deviation_rms_m": a_d,
        "final_position_error_ratio": _ratio(a_p, u_p),
        "final_orientation_error_ratio": _ratio(a_o, u_o),
        "approach_deviation_ratio": _ratio(a_d, u_d),
        "assistance_helps_final": bool(helps),
        "approach_free": bool(free),
    }


# ---- plotting aid -------------------------------------------------------------------------------------------------
def continuous_rotvecs(q: ArrayLike, start: ArrayLike | None = None) -> Array:
    """Rotation vectors (rad) of a sequence of orientations, without the jumps of the principal log map.

    The principal rotation vector ``theta u`` (``theta`` in ``[0, pi]``, :func:`teleassist.quaternion.to_rotvec`)
    jumps to ``-theta u`` when a path crosses a rotation by ``pi``. The same rotation is also ``(theta - 2 pi) u``;
    at each sample this picks whichever of the two is nearer the previous pick, so that a smooth path of rotations
    gives a continuous curve (as the axis-angle plots of Fig. 5 need).

    Parameters
    ----------
    q : array-like of shape (n_samples, 4)
        Unit quaternions ``(w, x, y, z)``, either sign.
    start : array-like of shape (3,), optional
        The first sample picks the representation nearer this vector (default: its principal one); give several
        sequences the same ``start`` to plot them consistently.

    Returns
    -------
    array of shape (n_samples, 3)
    """
    v = quat.to_rotvec(np.asarray(q, dtype=float))
    theta = np.linalg.norm(v, axis=1, keepdims=True)
    alt = v - 2.0 * np.pi * v / np.where(theta > 0.0, theta, 1.0)
    alt[theta[:, 0] == 0.0] = v[theta[:, 0] == 0.0]
    out = np.empty_like(v)
    prev = v[0] if start is None else np.asarray(start, dtype=float)
    for n in range(len(v)):
        prev = v[n] if np.sum((v[n] - prev) ** 2) <= np.sum((alt[n] - prev) ** 2) else alt[n]
        out[n] = prev
    return out
