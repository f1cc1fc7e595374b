"""Seeded synthetic demonstrations of the paper's two tasks (planar and pose NDT) and of a two-frame plugging task.

Pure functions of the ``np.random.Generator`` passed in, sampled at ``rate_hz`` and smoothed by a Gaussian low-pass
filter; the tasks and the near/far weighting ``w(d)`` are described in docs/design/synthetic.md.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.ndimage import gaussian_filter1d

from teleassist import quaternion as quat
from teleassist.demonstrations import Demonstration, make_demonstration
from teleassist.spaces import PLANAR, POSE, wrap_angle

__all__ = [
    "ndt_probe_orientation",
    "planar_ndt_demonstrations",
    "plug_demonstrations",
    "pose_ndt_demonstrations",
    "smooth_noise",
]

Array = NDArray[np.float64]

PLANAR_NDT_LOCAL_ANGLE = -math.pi / 2  # rad; the probe points at the line: local angle of its direction
IDENTITY_POSE = (0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)  # (p, q) of the world frame
#: The plug's goal in the socket frame: 0.02 m along the socket axis (m) ...
PLUG_GOAL_POSITION = np.array([0.0, 0.0, 0.02])
PLUG_GOAL_POSITION.setflags(write=False)
#: ... with its z axis along -z of the socket, pointing into it, its x axis the socket's: ``Exp(pi e_x)``.
PLUG_GOAL_ORIENTATION = np.array([0.0, 1.0, 0.0, 0.0])
PLUG_GOAL_ORIENTATION.setflags(write=False)


def smooth_noise(rng: np.random.Generator, n_samples: int, n_features: int = 1,
                 smoothing_s: float = 0.2, rate_hz: float = 100.0) -> Array:
    """Zero-mean, unit-variance smooth noise of shape ``(n_samples, n_features)``.

    White Gaussian noise filtered along time by a Gaussian kernel of standard deviation ``smoothing_s`` (s),
    then shifted and scaled so that each column has mean 0 and standard deviation 1 exactly.
    """
    white = rng.standard_normal((n_samples, n_features))
    out = gaussian_filter1d(white, sigma=max(smoothing_s * rate_hz, 1e-3), axis=0, mode="reflect")
    out -= out.mean(axis=0)
    std = out.std(axis=0)
    return out / np.where(std > 0.0, std, 1.0)


def ndt_probe_orientation(tilt_rad: float = math.pi / 4) -> Array:
    """Orientation ``(w, x, y, z)`` of the NDT probe in the surface frame, meeting the surface at ``tilt_rad``.

    The probe points along its own ``z`` axis. Starting from the surface frame, it is first flipped by ``pi``
    about the surface ``x`` axis (so that its ``z`` axis points into the surface, along ``-n``), then tilted by
    ``tilt_rad`` about its own ``x`` axis:

    .. math:: q^* = \\mathrm{Exp}(\\pi e_x) \\otimes \\mathrm{Exp}(\\mathrm{tilt}\\, e_x)
              = \\mathrm{Exp}((\\pi + \\mathrm{tilt}) e_x)

    For 45 degrees the probe axis in the surface frame is ``(0, sin 45, -cos 45)``: 45 degrees from the inward
    normal ``-e_z``, leaning towards ``+y``. Returned canonical (``w >= 0``): ``Exp(-(3 pi / 4) e_x)``.
    """
    flip = quat.from_rotvec(np.array([math.pi, 0.0, 0.0]))
    tilt = quat.from_rotvec(np.array([tilt_rad, 0.0, 0.0]))
    return quat.canonical(quat.multiply(flip, tilt))


def _smoothstep(x: Array, lo: float, hi: float) -> Array:
    u = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _min_jerk(n: int) -> Array:
    """Minimum-jerk profile from 0 to 1 over ``n`` samples (both ends excluded)."""
    s = np.arange(1, n + 1) / (n + 1)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def _squash(x: Array, lo: float, hi: float) -> Array:
    """Map R smoothly into the open interval ``(lo, hi)``, the identity near its middle."""
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return mid + half * np.tanh((x - mid) / half)


def _random_rotation(rng: np.random.Generator, max_angle: float) -> Array:
    """A unit quaternion about a uniformly random axis by an angle uniform in ``[0, max_angle]`` (rad)."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return quat.from_rotvec(axis * rng.uniform(0.0, max_angle))


def _n(duration_s: float, rate_hz: float, what: str) -> int:
    n = round(duration_s * rate_hz)
    if n < 2:
        raise ValueError(f"{what}: {duration_s} s at {rate_hz} Hz gives fewer than 2 samples")
    return n


def _check(n_demos: int, rate_hz: float) -> None:
    if isinstance(n_demos, bool) or not isinstance(n_demos, int) or n_demos < 1:
        raise ValueError(f"n_demos: expected an int >= 1, got {n_demos!r}")
    if not rate_hz > 0.0:
        raise ValueError(f"rate_hz: must be > 0, got {rate_hz!r}")


def _band(value: tuple[float, float], what: str) -> tuple[float, float]:
    lo, hi = (float(v) for v in value)
    if not lo < hi:
        raise ValueError(f"{what}: expected (low, high) with low < high, got {value!r}")
    return lo, hi


def _strata(rng: np.random.Generator, n: int) -> Array:
    """``n`` numbers in ``[0, 1)``, one uniform in each of the ``n`` equal strata, in random order.

    Per-demonstration offsets drawn this way cover their range with any number of demonstrations, so that a
    small set is not by chance all alike (plain uniform draws left the far-from-surface spread of 8 planar
    demonstrations below 0.3 rad for some seeds).
    """
    return (rng.permutation(n) + rng.random(n)) / n


def _mix_signs(rng: np.random.Generator, q: Array) -> Array:
    """Negate a random half of the quaternions (the same rotations): data need not be canonical."""
    return np.where(rng.random((len(q), 1)) < 0.5, -q, q)


# ---- Section IV: planar NDT -----------------------------------------------------------------------------------------
def planar_ndt_demonstrations(
    rng: np.random.Generator,
    n_demos: int = 8,
    *,
    surface_pose: ArrayLike | None = None,
    surface_position_range: float = 0.5,
    surface_angle_range: float = 0.6,
    near_band: tuple[float, float] = (0.0, 0.1),
    far_band: tuple[float, float] = (0.4, 0.8),
    near_angle_std: float = 0.02,
    far_angle_spread: float = 1.0,
    far_duration_s: float = 2.0,
    approach_duration_s: float = 1.0,
    scan_duration_s: float = 2.0,
    scan_length: tuple[float, float] = (0.3, 0.6),
    rate_hz: float = 100.0,
) -> list[Demonstration]:
    """Planar NDT demonstrations (Section IV, Fig. 2) in the ``planar`` space with one frame, ``surface``.

    The surface is a line; its frame has ``x1`` along the line and ``x2`` along its normal, towards the side the
    probe works from. Each demonstration has three phases, all in the surface frame:

    1. far (``far_duration_s``): the probe wanders at a distance in ``far_band`` (around a random centre,
       ~0.1 m along and ~0.05 m across), its angle deviating from the task angle by ``far_angle_spread *
       tanh(.)`` of a random per-demonstration offset within +-0.8 spread (stratified, see below) plus a smooth
       wobble (0.35 spread);
    2. approach (``approach_duration_s``): a minimum-jerk move to the start of the scan;
    3. scan (``scan_duration_s``): a minimum-jerk sweep along the line over a random length in ``scan_length``
       at a distance in ``near_band``, pointing at the line.

    The local angle is ``-pi/2 + w(d) * deviation + noise`` (docs/design/synthetic.md), with ``w`` rising from 0 at
    ``near_band[1]`` to 1 at ``far_band[0]`` and a smooth noise of std ``near_angle_std``. Pointing at the line
    means a probe angle equal to the frame angle - pi/2.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_demos : int, default=8
    surface_pose : array-like of shape (3,), optional
        A fixed ``(x, y, angle)`` (m, m, rad) for every demonstration; by default each demonstration draws
        ``x, y`` uniformly in ``[-surface_position_range, surface_position_range]`` (m) and the angle in
        ``[-surface_angle_range, surface_angle_range]`` (rad).
    surface_position_range, surface_angle_range : float
    near_band, far_band : (float, float)
        Distances to the line in m.
    near_angle_std : float
        Standard deviation of the angle noise in rad (0.02).
    far_angle_spread : float
        Largest deviation from the task angle far from the line, in rad (1.0).
    far_duration_s, approach_duration_s, scan_duration_s : float
        Phase durations in s.
    scan_length : (float, float)
        Range of the scan length along the line, in m.
    rate_hz : float
        Sampling rate; time stamps start at 0 s.

    Returns
    -------
    list of Demonstration
        Named ``planar-ndt-00``, ...; the surface pose repeated for every sample. With the defaults each has
        500 samples (200 far, 100 approach, 200 near).
    """
    _check(n_demos, rate_hz)
    near_lo, near_hi = _band(near_band, "near_band")
    far_lo, far_hi = _band(far_band, "far_band")
    if not near_hi < far_lo:
        raise ValueError(f"near_band must end before far_band starts, got {near_band} and {far_band}")
    n_far = _n(far_duration_s, rate_hz, "far_duration_s")
    n_app = _n(approach_duration_s, rate_hz, "approach_duration_s")
    n_scan = _n(scan_duration_s, rate_hz, "scan_duration_s")
    n = n_far + n_app + n_scan
    t = np.arange(n) / rate_hz
    strata = _strata(rng, n_demos)
    demos = []
    for i in range(n_demos):
        if surface_pose is None:
            pose = np.array([*rng.uniform(-surface_position_range, surface_position_range, 2),
                             rng.uniform(-surface_angle_range, surface_angle_range)])
        else:
            pose = np.asarray(surface_pose, dtype=float).reshape(3)
        # far: wander around a centre in the far band
        centre = np.array([rng.uniform(-0.2, 0.2), rng.uniform(far_lo + 0.25 * (far_hi - far_lo),
                                                                far_hi - 0.25 * (far_hi - far_lo))])
        far = centre + smooth_noise(rng, n_far, 2, 0.3, rate_hz) * np.array([0.1, 0.05])
        far[:, 1] = _squash(far[:, 1], far_lo, far_hi)
        # scan: sweep along the line in the near band
        x_start = rng.uniform(-0.3, 0.3)
        length = rng.uniform(*scan_length) * rng.choice([-1.0, 1.0])
        scan = np.empty((n_scan, 2))
        s = np.concatenate(([0.0], _min_jerk(n_scan - 2), [1.0]))
        scan[:, 0] = x_start + length * s
        scan[:, 1] = _squash(0.5 * (near_lo + near_hi) + 0.3 * (near_hi - near_lo)
                             * smooth_noise(rng, n_scan, 1, 0.2, rate_hz)[:, 0], near_lo, near_hi)
        # approach: minimum jerk from the last far sample to the first scan sample
        approach = far[-1] + (scan[0] - far[-1]) * _min_jerk(n_app)[:, None]
        local_pos = np.concatenate((far, approach, scan))
        distance = local_pos[:, 1]
        offset = (-0.8 + 1.6 * strata[i]) * far_angle_spread
        wobble = 0.35 * far_angle_spread * smooth_noise(rng, n, 1, 0.5, rate_hz)[:, 0]
        deviation = far_angle_spread * np.tanh((offset + wobble) / far_angle_spread)
        local_angle = (PLANAR_NDT_LOCAL_ANGLE + _smoothstep(distance, near_hi, far_lo) * deviation
                       + near_angle_std * smooth_noise(rng, n, 1, 0.05, rate_hz)[:, 0])
        c, s_ = math.cos(pose[2]), math.sin(pose[2])
        R = np.array([[c, -s_], [s_, c]])
        X = np.column_stack((pose[:2] + local_pos @ R.T, wrap_angle(pose[2] + local_angle)))
        demos.append(make_demonstration(
            PLANAR, t, X, {"surface": pose}, f"planar-ndt-{i:02d}",
            {"generator": "teleassist.synthetic.planar_ndt_demonstrations", "index": i, "task": "planar-ndt",
             "local_angle_target": PLANAR_NDT_LOCAL_ANGLE},
        ))
    return demos


# ---- Section V: NDT with full poses ----------------------------------------------------------------------------------
def pose_ndt_demonstrations(
    rng: np.random.Generator,
    n_demos: int = 8,
    *,
    surface_pose: ArrayLike | None = None,
    surface_box: tuple[tuple[float, float], ...] = ((0.6, 0.9), (-0.3, 0.1), (0.0, 0.3)),
    surface_orientation: ArrayLike = (1.0, 0.0, 0.0, 0.0),
    surface_tilt_max_deg: float = 30.0,
    probe_tilt_deg: float = 45.0,
    near_band: tuple[float, float] = (0.0, 0.05),
    far_band: tuple[float, float] = (0.25, 0.4),
    near_orientation_std_deg: float = 1.0,
    far_orientation_spread_deg: float = 40.0,
    far_duration_s: float = 2.0,
    approach_duration_s: float = 0.8,
    scan_duration_s: float = 2.0,
    scan_half_width: float = 0.15,
    mix_signs: bool = True,
    rate_hz: float = 100.0,
) -> list[Demonstration]:
    """NDT demonstrations with full poses (Section V, Fig. 4) in the ``pose`` space with one frame, ``surface``.

    The surface frame has its ``z`` axis along the surface normal. Each demonstration (in the surface frame):

    1. far (``far_duration_s``): the probe wanders at a height in ``far_band`` (~0.08 m along the surface,
       ~0.03 m in height) with an orientation ``q* Exp(delta)``, ``delta`` a rotation vector about a random axis
       with a norm up to ``far_orientation_spread_deg`` (stratified across demonstrations) plus a smooth wobble
       (0.3 of the spread per axis);
    2. approach (``approach_duration_s``): a minimum-jerk move down to the scan start;
    3. scan (``scan_duration_s``): a minimum-jerk sweep between two random points within
       ``+-scan_half_width`` along the surface, at a height in ``near_band``.

    The local orientation is ``q* Exp(w(h) delta + epsilon)`` with ``q* = ndt_probe_orientation(probe_tilt)``
    (45 degrees to the surface), ``w`` rising from 0 at ``near_band[1]`` to 1 at ``far_band[0]`` and ``epsilon`` a
    smooth body-frame noise of ``near_orientation_std_deg`` per axis.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_demos : int, default=8
    surface_pose : array-like of shape (7,), optional
        A fixed ``(p, q)`` for every demonstration. By default the position is uniform in ``surface_box`` (m,
        world frame) and the orientation is ``surface_orientation`` rotated about a random axis by up to
        ``surface_tilt_max_deg``.
    surface_box : ((x0, x1), (y0, y1), (z0, z1))
    surface_orientation : array-like of shape (4,)
        Nominal ``(w, x, y, z)``.
    surface_tilt_max_deg, probe_tilt_deg : float
    near_band, far_band : (float, float)
        Heights above the surface along its normal, in m.
    near_orientation_std_deg, far_orientation_spread_deg : float
    far_duration_s, approach_duration_s, scan_duration_s : float
    scan_half_width : float
        In m.
    mix_signs : bool, default=True
        Negate a random half of the state quaternions, and the frame quaternion of a random half of the
        demonstrations (``q`` and ``-q`` are the same rotation; a learner must not care). The signs come from a
        separate stream, so the rotations are the same with or without mixing.
    rate_hz : float

    Returns
    -------
    list of Demonstration
        Named ``pose-ndt-00``, ...; quaternions stored with the signs generated (not canonicalised).
    """
    _check(n_demos, rate_hz)
    near_lo, near_hi = _band(near_band, "near_band")
    far_lo, far_hi = _band(far_band, "far_band")
    if not near_hi < far_lo:
        raise ValueError(f"near_band must end before far_band starts, got {near_band} and {far_band}")
    box = np.array([_band(b, "surface_box") for b in surface_box])
    if box.shape != (3, 2):
        raise ValueError(f"surface_box: expected three (low, high) pairs, got {surface_box!r}")
    nominal = quat.normalize(np.asarray(surface_orientation, dtype=float))
    target = ndt_probe_orientation(math.radians(probe_tilt_deg))
    n_far = _n(far_duration_s, rate_hz, "far_duration_s")
    n_app = _n(approach_duration_s, rate_hz, "approach_duration_s")
    n_scan = _n(scan_duration_s, rate_hz, "scan_duration_s")
    n = n_far + n_app + n_scan
    t = np.arange(n) / rate_hz
    spread = math.radians(far_orientation_spread_deg)
    sign_rng = np.random.default_rng(rng.integers(2**63))  # drawn either way: mix_signs leaves the rest unchanged
    strata = _strata(rng, n_demos)
    demos = []
    for i in range(n_demos):
        if surface_pose is None:
            p_f = rng.uniform(box[:, 0], box[:, 1])
            q_f = quat.multiply(nominal, _random_rotation(rng, math.radians(surface_tilt_max_deg)))
        else:
            pose = np.asarray(surface_pose, dtype=float).reshape(7)
            p_f, q_f = pose[:3], quat.normalize(pose[3:])
        centre = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1),
                           rng.uniform(far_lo + 0.2 * (far_hi - far_lo), far_hi - 0.2 * (far_hi - far_lo))])
        far = centre + smooth_noise(rng, n_far, 3, 0.3, rate_hz) * np.array([0.08, 0.08, 0.03])
        far[:, 2] = _squash(far[:, 2], far_lo, far_hi)
        ends = rng.uniform(-scan_half_width, scan_half_width, (2, 2))
        s = np.concatenate(([0.0], _min_jerk(n_scan - 2), [1.0]))[:, None]
        scan = np.empty((n_scan, 3))
        scan[:, :2] = ends[0] + (ends[1] - ends[0]) * s
        scan[:, 2] = _squash(0.5 * (near_lo + near_hi) + 0.3 * (near_hi - near_lo)
                             * smooth_noise(rng, n_scan, 1, 0.2, rate_hz)[:, 0], near_lo, near_hi)
        approach = far[-1] + (scan[0] - far[-1]) * _min_jerk(n_app)[:, None]
        local_pos = np.concatenate((far, approach, scan))
        axis = rng.standard_normal(3)
        offset = axis / np.linalg.norm(axis) * strata[i] * spread
        deviation = offset + 0.3 * spread * smooth_noise(rng, n, 3, 0.5, rate_hz)
        noise = math.radians(near_orientation_std_deg) * smooth_noise(rng, n, 3, 0.05, rate_hz)
        w = _smoothstep(local_pos[:, 2], near_hi, far_lo)[:, None]
        local_q = quat.multiply(target, quat.from_rotvec(w * deviation + noise))
        X = np.column_stack((p_f + local_pos @ quat.matrix_from_quaternion(q_f).T, quat.multiply(q_f, local_q)))
        frame = np.concatenate((p_f, q_f))
        if mix_signs:
            X[:, 3:] = _mix_signs(sign_rng, X[:, 3:])
            if sign_rng.random() < 0.5:
                frame[3:] *= -1.0
        demos.append(make_demonstration(
            POSE, t, X, {"surface": frame}, f"pose-ndt-{i:02d}",
            {"generator": "teleassist.synthetic.pose_ndt_demonstrations", "index": i, "task": "pose-ndt",
             "local_orientation_target": target.tolist(), "probe_tilt_deg": probe_tilt_deg},
            canonical_signs=False,
        ))
    return demos


# ---- plugging: two frames --------------------------------------------------------------------------------------------
def plug_goal_pose(socket_pose: ArrayLike) -> Array:
    """The plug's goal ``(p, q)`` in the world for a socket at ``socket_pose`` (:data:`PLUG_GOAL_POSITION`,
    :data:`PLUG_GOAL_ORIENTATION` composed with the socket frame; ``w >= 0``)."""
    socket_pose = np.asarray(socket_pose, dtype=float)
    q_s = quat.normalize(socket_pose[3:])
    return np.concatenate((socket_pose[:3] + quat.matrix_from_quaternion(q_s) @ PLUG_GOAL_POSITION,
                           quat.canonical(quat.multiply(q_s, PLUG_GOAL_ORIENTATION))))


def plug_demonstrations(
    rng: np.random.Generator,
    n_demos: int = 8,
    *,
    socket_box: tuple[tuple[float, float], ...] = ((0.5, 0.8), (-0.3, 0.3), (0.1, 0.4)),
    socket_pose: ArrayLike | None = None,
    socket_orientation: ArrayLike | None = None,
    socket_tilt_max_deg: float = 30.0,
    goal_position: ArrayLike = PLUG_GOAL_POSITION,
    goal_orientation: ArrayLike | None = None,
    start_box: tuple[tuple[float, float], ...] = ((0.2, 0.45), (-0.4, 0.4), (0.3, 0.6)),
    start_orientation_spread_deg: float = 60.0,
    approach_duration_s: float = 3.0,
    insertion_duration_s: float = 1.0,
    hold_duration_s: float = 0.5,
    wobble_position: float = 0.05,
    wobble_orientation_deg: float = 15.0,
    pre_insertion_height: float = 0.06,
    pre_insertion_spread: float = 0.015,
    pre_insertion_orientation_spread_deg: float = 5.0,
    goal_position_std: float = 0.001,
    goal_orientation_std_deg: float = 0.5,
    mix_signs: bool = True,
    rate_hz: float = 100.0,
) -> list[Demonstration]:
    """Plugging demonstrations in the ``pose`` space with two frames, ``base`` and ``socket``.

    ``base`` is the world frame (identity pose at the origin). ``socket`` is ``socket_pose`` if given, else drawn
    per demonstration: position uniform in ``socket_box`` (m), orientation ``socket_orientation`` rotated about a
    random axis by up to ``socket_tilt_max_deg``. The plug starts at a random pose (position uniform in
    ``start_box``, orientation within ``start_orientation_spread_deg`` of the goal's), then, as a person plugs in,

    1. approach (``approach_duration_s``): to a pre-insertion pose ``pre_insertion_height`` above the goal along
       the socket axis, missed by a lateral offset (normal, ``pre_insertion_spread`` m per socket axis ``x``,
       ``y``) and a tilt (``pre_insertion_orientation_spread_deg`` per axis); position by minimum jerk,
       orientation by geodesic interpolation, with free smooth excursions (``wobble_position`` m,
       ``wobble_orientation_deg`` per axis) that fade out as ``1 - s`` of the minimum-jerk phase ``s``;
    2. insertion (``insertion_duration_s``): the offset and the tilt corrected while going down to the goal, by
       minimum jerk;
    3. hold (``hold_duration_s``): at the goal, with a smooth noise of ``goal_position_std`` m and
       ``goal_orientation_std_deg`` per axis (faded in over the insertion).

    The goal is fixed in the socket frame: ``goal_position`` (m) and ``goal_orientation``. The insertion makes the
    demonstrations converge from a neighbourhood of the socket (a few centimetres) rather than along one line, so
    that a model learns how far around the socket the task's constraint holds.

    Parameters
    ----------
    rng : numpy.random.Generator
    n_demos : int, default=8
    socket_box, start_box : ((x0, x1), (y0, y1), (z0, z1))
    socket_pose : array-like of shape (7,), optional
        One socket pose (p, q) for every demonstration (a scripted expert at the socket the robot shows).
    socket_orientation : array-like of shape (4,), optional
        Nominal ``(w, x, y, z)``; by default ``Exp(-pi/2 e_y)``, the socket's ``z`` axis facing ``-x`` (the
        robot).
    socket_tilt_max_deg : float
    goal_position : array-like of shape (3,)
        Default :data:`PLUG_GOAL_POSITION`.
    goal_orientation : array-like of shape (4,), optional
        By default :data:`PLUG_GOAL_ORIENTATION`, ``Exp(pi e_x)``: the plug's ``z`` axis along ``-z`` of the socket,
        pointing into it.
    start_orientation_spread_deg, wobble_position, wobble_orientation_deg : float
    approach_duration_s, insertion_duration_s, hold_duration_s : float
    pre_insertion_height, pre_insertion_spread, pre_insertion_orientation_spread_deg : float
    goal_position_std, goal_orientation_std_deg : float
    mix_signs : bool, default=True
        As in :func:`pose_ndt_demonstrations`.
    rate_hz : float

    Returns
    -------
    list of Demonstration
        Named ``plug-00``, ...
    """
    _check(n_demos, rate_hz)
    socket_box_ = np.array([_band(b, "socket_box") for b in socket_box])
    start_box_ = np.array([_band(b, "start_box") for b in start_box])
    nominal = (quat.from_rotvec(np.array([0.0, -math.pi / 2, 0.0])) if socket_orientation is None
               else quat.normalize(np.asarray(socket_orientation, dtype=float)))
    goal_p = np.asarray(goal_position, dtype=float).reshape(3)
    goal_q = (PLUG_GOAL_ORIENTATION.copy() if goal_orientation is None
              else quat.normalize(np.asarray(goal_orientation, dtype=float)))
    fixed_socket = None
    if socket_pose is not None:
        fixed_socket = np.asarray(socket_pose, dtype=float)
        if fixed_socket.shape != (7,) or not np.all(np.isfinite(fixed_socket)):
            raise ValueError(f"socket_pose must be a finite (p, q) of shape (7,), got {socket_pose!r}")
    goal_q = quat.canonical(goal_q)
    n_app = _n(approach_duration_s, rate_hz, "approach_duration_s")
    n_ins = _n(insertion_duration_s, rate_hz, "insertion_duration_s")
    n_hold = _n(hold_duration_s, rate_hz, "hold_duration_s")
    n = n_app + n_ins + n_hold
    t = np.arange(n) / rate_hz
    base = np.array(IDENTITY_POSE)
    sign_rng = np.random.default_rng(rng.integers(2**63))  # drawn either way: mix_signs leaves the rest unchanged
    demos = []
    for i in range(n_demos):
        if fixed_socket is None:
            p_s = rng.uniform(socket_box_[:, 0], socket_box_[:, 1])
            q_s = quat.multiply(nominal, _random_rotation(rng, math.radians(socket_tilt_max_deg)))
        else:
            p_s, q_s = fixed_socket[:3], quat.normalize(fixed_socket[3:])
        R_s = quat.matrix_from_quaternion(q_s)
        p_goal = p_s + R_s @ goal_p
        q_goal = quat.multiply(q_s, goal_q)
        offset = np.array([*(pre_insertion_spread * rng.standard_normal(2)), pre_insertion_height])
        p_pre = p_goal + R_s @ offset
        q_pre = quat.multiply(q_goal, quat.from_rotvec(
            math.radians(pre_insertion_orientation_spread_deg) * rng.standard_normal(3)))
        p0 = rng.uniform(start_box_[:, 0], start_box_[:, 1])
        q0 = quat.multiply(q_goal, _random_rotation(rng, math.radians(start_orientation_spread_deg)))
        # phases: s1 (minimum jerk 0 -> 1) over the approach, s2 over the insertion, then the hold. The free
        # excursions fade out as (1 - s1); the holding noise fades in as s2: the trajectory stays smooth.
        s1 = np.concatenate(([0.0], _min_jerk(n_app - 1), np.ones(n_ins + n_hold)))[:, None]
        s2 = np.concatenate((np.zeros(n_app), _min_jerk(n_ins), np.ones(n_hold)))[:, None]
        pos = (p0 + (p_pre - p0) * s1 + (p_goal - p_pre) * s2
               + (1.0 - s1) * wobble_position * smooth_noise(rng, n, 3, 0.4, rate_hz)
               + s2 * goal_position_std * smooth_noise(rng, n, 3, 0.05, rate_hz))
        step_app = quat.to_rotvec(quat.multiply(quat.conjugate(q0), q_pre))
        step_ins = quat.to_rotvec(quat.multiply(quat.conjugate(q_pre), q_goal))
        excursion = ((1.0 - s1) * math.radians(wobble_orientation_deg) * smooth_noise(rng, n, 3, 0.4, rate_hz)
                     + s2 * math.radians(goal_orientation_std_deg) * smooth_noise(rng, n, 3, 0.05, rate_hz))
        rot = quat.multiply(quat.multiply(quat.multiply(q0, quat.from_rotvec(s1 * step_app)),
                                          quat.from_rotvec(s2 * step_ins)), quat.from_rotvec(excursion))
        socket = np.concatenate((p_s, q_s))
        if mix_signs:
            rot = _mix_signs(sign_rng, rot)
            if sign_rng.random() < 0.5:
                socket[3:] *= -1.0
        demos.append(make_demonstration(
            POSE, t, np.column_stack((pos, rot)), {"base": base, "socket": socket}, f"plug-{i:02d}",
            {"generator": "teleassist.synthetic.plug_demonstrations", "index": i, "task": "plug",
             "goal_position_in_socket": goal_p.tolist(), "goal_orientation_in_socket": goal_q.tolist()},
            canonical_signs=False,
        ))
    return demos
