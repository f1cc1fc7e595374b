"""Held-out tasks for judging training: seeded demonstrations with a known constraint, and an independent scorer.

The tasks (``surface-<angle>``, ``valve``, ``slot``, ``planar-wrap``) differ on purpose from the shipped ones;
their ground truth, test conditions and :func:`score` are described in docs/design/heldout-tasks.md.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from teleassist import quaternion as quat
from teleassist.demonstrations import Demonstration, make_demonstration
from teleassist.gmr import condition, global_mixture, gmr, regression
from teleassist.spaces import PLANAR, POSE, StateSpace, wrap_angle
from teleassist.synthetic import smooth_noise

__all__ = [
    "NOISE_LEVELS",
    "PLANAR_WRAP_LOCAL_ANGLE",
    "SURFACE_NEAR_M",
    "Goal",
    "HeldoutTask",
    "Score",
    "TaskSpec",
    "Zone",
    "default_suite",
    "goal_errors_mm",
    "make_task",
    "mixture_predictor",
    "orientation_errors_deg",
    "quick_suite",
    "score",
    "surface_tool_orientation",
    "variant_suite",
]

Array = NDArray[np.float64]
Predict = Callable[[Array, Array], tuple[Array, Array]]

RATE_HZ = 100.0
#: Noise of each level: orientation noise per axis (deg, smooth over 0.05 s) and position noise (m, over 0.1 s).
NOISE_LEVELS: dict[str, tuple[float, float]] = {"low": (0.5, 0.001), "high": (2.0, 0.003)}
#: The surface constraint holds up to this height above the surface (m); the strokes stay within (0.006, 0.034).
SURFACE_NEAR_M = 0.04
SURFACE_FAR_BAND = (0.18, 0.30)  # m; where the operator holds the tool freely
SURFACE_PATCH_M = 0.08  # half-width of the scored patch along the surface (m); the strokes span +-0.1
#: Local angle (rad) of the planar tool near the edge: 3 degrees short of pi, so that the noise wraps it.
PLANAR_WRAP_LOCAL_ANGLE = math.pi - math.radians(3.0)
PLANAR_NEAR_M = 0.05
PLANAR_FAR_BAND = (0.25, 0.45)
IDENTITY_Q = np.array([1.0, 0.0, 0.0, 0.0])
FACING_ROBOT_Q = quat.from_rotvec(np.array([0.0, -math.pi / 2, 0.0]))  # a frame whose z axis points along -x world


@dataclass(frozen=True)
class TaskSpec:
    """What to generate: a task ``kind`` with its parameters.

    Parameters
    ----------
    name : str
    kind : {"surface", "valve", "slot", "planar-wrap"}
    n_demos : int
        3 to 20.
    noise : {"low", "high"}
        See :data:`NOISE_LEVELS`.
    angle_deg : float
        ``surface``: the angle between the tool axis and the surface (90: perpendicular); ``valve``/``slot``: the
        roll of the tool about its axis at the goal (deg); unused by ``planar-wrap``.
    seed : int
    n_tests : int
        Test frame configurations.
    n_queries : int
        Test queries per zone and configuration.
    """

    name: str
    kind: str
    n_demos: int
    noise: str = "low"
    angle_deg: float = 60.0
    seed: int = 0
    n_tests: int = 8
    n_queries: int = 40


@dataclass(frozen=True)
class Zone:
    """Where a constraint applies: local positions in ``[lower, upper]`` of frame ``frame`` (m), and the output
    there, fixed in that frame (``pose``: a unit quaternion ``(w, x, y, z)``; ``planar``: an angle, shape (1,))."""

    frame: int
    lower: Array
    upper: Array
    output: Array


@dataclass(frozen=True)
class Goal:
    """The pose the tool ends at, fixed in frame ``frame``: ``position`` (m) and ``orientation`` ``(w, x, y, z)``."""

    frame: int
    position: Array
    orientation: Array


@dataclass(frozen=True, eq=False)
class HeldoutTask:
    """A generated task: demonstrations, test conditions and the ground truth.

    Attributes
    ----------
    spec : TaskSpec
    space : StateSpace
    frame_names : tuple of str
    inputs, outputs : tuple of str
        The parts GMR conditions on and predicts (``("position",)`` -> ``("orientation",)`` or ``("angle",)``).
    demos : tuple of Demonstration
    zones : tuple of Zone
    goal : Goal or None
    test_frame_poses : ndarray of shape (n_tests, n_frames, n_ambient)
        Frame poses, in ``frame_names`` order, that no demonstration used.
    test_queries : ndarray of shape (n_tests, n_queries_total, n_position)
        World positions in the zones at each test configuration.
    """

    spec: TaskSpec
    space: StateSpace
    frame_names: tuple[str, ...]
    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    demos: tuple[Demonstration, ...]
    zones: tuple[Zone, ...]
    goal: Goal | None
    test_frame_poses: Array
    test_queries: Array
    metadata: dict = field(default_factory=dict)

    @property
    def name(self) -> str:
        return self.spec.name

    def training_frame_poses(self) -> Array:
        """The frame poses of every demonstration (they are fixed within one), shape (n_demos, n_frames, n_ambient)."""
        return np.stack([np.stack([d.frames[f][0] for f in self.frame_names]) for d in self.demos])

    def local_positions(self, frame_poses: ArrayLike, x: ArrayLike, frame: int) -> Array:
        """World positions ``x`` (n, n_position) seen from frame ``frame`` of ``frame_poses``, eq. (1)."""
        pose = np.asarray(frame_poses, dtype=float)[frame]
        x = np.atleast_2d(np.asarray(x, dtype=float))
        p, R = _position_rotation(self.space, pose)
        return (x - p) @ R

    def required_output(self, frame_poses: ArrayLike, x: ArrayLike) -> tuple[Array, Array]:
        """The output the constraint requires at world positions ``x``, and which of them are in a zone.

        Parameters
        ----------
        frame_poses : array-like of shape (n_frames, n_ambient)
        x : array-like of shape (n_queries, n_position)

        Returns
        -------
        output : ndarray of shape (n_queries, n_output)
            World orientation ``q_frame * q_zone`` (canonical) or angle ``angle_frame + angle_zone`` (wrapped); NaN
            outside every zone.
        inside : ndarray of bool, shape (n_queries,)
        """
        frame_poses = np.asarray(frame_poses, dtype=float)
        x = np.atleast_2d(np.asarray(x, dtype=float))
        n_out = 4 if self.space is POSE else 1
        out = np.full((len(x), n_out), np.nan)
        inside = np.zeros(len(x), dtype=bool)
        for zone in self.zones:
            local = self.local_positions(frame_poses, x, zone.frame)
            hit = np.all((local >= zone.lower) & (local <= zone.upper), axis=1) & ~inside
            pose = frame_poses[zone.frame]
            if self.space is POSE:
                out[hit] = quat.canonical(quat.multiply(pose[3:], zone.output))
            else:
                out[hit] = wrap_angle(pose[2] + zone.output)
            inside |= hit
        return out, inside

    def goal_pose(self, frame_poses: ArrayLike) -> Array:
        """The true goal ``(p, q)`` in the world for ``frame_poses`` (goal tasks only)."""
        if self.goal is None:
            raise ValueError(f"task {self.name!r} has no goal")
        pose = np.asarray(frame_poses, dtype=float)[self.goal.frame]
        return np.concatenate((pose[:3] + quat.matrix_from_quaternion(pose[3:]) @ self.goal.position,
                               quat.canonical(quat.multiply(pose[3:], self.goal.orientation))))


# ---- geometry helpers ---------------------------------------------------------------------------------------------
def _position_rotation(space: StateSpace, pose: Array) -> tuple[Array, Array]:
    if space is POSE:
        return pose[:3], quat.matrix_from_quaternion(quat.normalize(pose[3:]))
    c, s = math.cos(pose[2]), math.sin(pose[2])
    return pose[:2], np.array([[c, -s], [s, c]])


def surface_tool_orientation(angle_deg: float, roll_deg: float = 30.0) -> Array:
    """The tool's orientation ``(w, x, y, z)`` in the surface frame when held at ``angle_deg`` to the surface.

    The tool points along its own ``z`` axis. ``Exp(pi e_x)`` points it into the surface (along ``-n``);
    ``Exp((90 - angle) e_y)`` about its own ``y`` axis tilts it away from the normal, so that its axis makes
    ``angle_deg`` with the surface plane; ``Exp(roll e_z)`` first turns it about the surface normal by ``roll_deg``:

    .. math:: q^* = \\mathrm{Exp}(\\mathrm{roll}\\, e_z) \\otimes \\mathrm{Exp}(\\pi e_x) \\otimes
              \\mathrm{Exp}((\\pi/2 - \\mathrm{angle})\\, e_y)
    """
    q = quat.multiply(quat.from_rotvec(np.array([0.0, 0.0, math.radians(roll_deg)])),
                      quat.from_rotvec(np.array([math.pi, 0.0, 0.0])))
    q = quat.multiply(q, quat.from_rotvec(np.array([0.0, math.radians(90.0 - angle_deg), 0.0])))
    return quat.canonical(q)


def _grasp_orientation(roll_deg: float) -> Array:
    """Tool pointing along ``-z`` of the frame (into it), rolled by ``roll_deg`` about its axis."""
    return quat.canonical(quat.multiply(quat.from_rotvec(np.array([math.pi, 0.0, 0.0])),
                                        quat.from_rotvec(np.array([0.0, 0.0, math.radians(roll_deg)]))))


def _random_rotation(rng: np.random.Generator, max_angle: float) -> Array:
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    return quat.from_rotvec(axis * rng.uniform(0.0, max_angle))


def _min_jerk(n: int) -> Array:
    """Minimum-jerk profile from 0 to 1 over ``n`` samples, both ends included."""
    s = np.linspace(0.0, 1.0, n)
    return s**3 * (10.0 - 15.0 * s + 6.0 * s**2)


def _squash(x: Array, lo: float, hi: float) -> Array:
    mid, half = 0.5 * (lo + hi), 0.5 * (hi - lo)
    return mid + half * np.tanh((x - mid) / half)


def _smoothstep(x: Array, lo: float, hi: float) -> Array:
    u = np.clip((x - lo) / (hi - lo), 0.0, 1.0)
    return u * u * (3.0 - 2.0 * u)


def _samples(rng: np.random.Generator, lo_s: float, hi_s: float) -> int:
    """A phase of random duration in ``[lo_s, hi_s]`` s, in samples at :data:`RATE_HZ`."""
    return max(round(rng.uniform(lo_s, hi_s) * RATE_HZ), 3)


def _move(a: Array, b: Array, n: int) -> Array:
    return a + (b - a) * _min_jerk(n)[:, None]


def _envelope(s: Array) -> Array:
    """``4 s (1 - s)`` as a column: free excursions grow from a move's start and fade out at its end."""
    return (4.0 * s * (1.0 - s))[:, None]


def _slerp(q0: Array, q1: Array, s: Array) -> Array:
    step = quat.to_rotvec(quat.multiply(quat.conjugate(q0), q1))
    return quat.multiply(q0, quat.from_rotvec(s[:, None] * step))


@dataclass(frozen=True)
class _Region:
    """Frame poses: a position box (m) and an orientation ``nominal * Exp(yaw e_z) * (tilt up to tilt_deg)``."""

    box: tuple[tuple[float, float], ...]
    test_box: tuple[tuple[float, float], ...]
    nominal: Array = field(default_factory=lambda: IDENTITY_Q.copy())
    tilt_deg: float = 20.0
    yaw_deg: float = 0.0

    def draw(self, rng: np.random.Generator, test: bool) -> Array:
        box = np.array(self.test_box if test else self.box, dtype=float)
        p = rng.uniform(box[:, 0], box[:, 1])
        yaw = quat.from_rotvec(np.array([0.0, 0.0, math.radians(rng.uniform(-self.yaw_deg, self.yaw_deg))]))
        q = quat.multiply(quat.multiply(self.nominal, yaw), _random_rotation(rng, math.radians(self.tilt_deg)))
        return np.concatenate((p, quat.canonical(q)))


# ---- the tasks --------------------------------------------------------------------------------------------------
def make_task(spec: TaskSpec) -> HeldoutTask:
    """Generate the task ``spec`` describes; the same spec gives the same task, bit for bit.

    Raises
    ------
    ValueError
        For an unknown kind or noise level, or a number of demonstrations outside 3..20.
    """
    if spec.kind not in _KINDS:
        raise ValueError(f"kind: expected one of {sorted(_KINDS)}, got {spec.kind!r}")
    if spec.noise not in NOISE_LEVELS:
        raise ValueError(f"noise: expected one of {sorted(NOISE_LEVELS)}, got {spec.noise!r}")
    if isinstance(spec.n_demos, bool) or not isinstance(spec.n_demos, int) or not 3 <= spec.n_demos <= 20:
        raise ValueError(f"n_demos: expected an int in 3..20, got {spec.n_demos!r}")
    if spec.n_tests < 1 or spec.n_queries < 1:
        raise ValueError(f"n_tests and n_queries must be >= 1, got {spec.n_tests} and {spec.n_queries}")
    demo_rng, test_rng = np.random.default_rng(spec.seed).spawn(2)
    return _KINDS[spec.kind](spec, demo_rng, test_rng)


def _test_conditions(
    space: StateSpace, regions: Sequence[_Region], zones: Sequence[Zone], spec: TaskSpec, rng: np.random.Generator
) -> tuple[Array, Array]:
    poses = np.stack([np.stack([r.draw(rng, test=True) for r in regions]) for _ in range(spec.n_tests)])
    n_pos = 3 if space is POSE else 2
    queries = np.empty((spec.n_tests, spec.n_queries * len(zones), n_pos))
    for t in range(spec.n_tests):
        rows = []
        for zone in zones:
            local = rng.uniform(zone.lower, zone.upper, (spec.n_queries, n_pos))
            p, R = _position_rotation(space, poses[t, zone.frame])
            rows.append(p + local @ R.T)
        queries[t] = np.concatenate(rows)
    return poses, queries


def _metadata(spec: TaskSpec, index: int) -> dict:
    return {"generator": "teleassist.heldout_tasks", "task": spec.name, "kind": spec.kind, "index": index,
            "noise": spec.noise, "seed": spec.seed}


def _surface_task(spec: TaskSpec, rng: np.random.Generator, test_rng: np.random.Generator) -> HeldoutTask:
    q_star = surface_tool_orientation(spec.angle_deg)
    ori_std, pos_std = NOISE_LEVELS[spec.noise]
    region = _Region(box=((0.5, 0.8), (-0.3, 0.0), (0.0, 0.25)), test_box=((0.5, 0.8), (0.0, 0.2), (0.0, 0.25)),
                     tilt_deg=35.0, yaw_deg=180.0)
    far_lo, far_hi = SURFACE_FAR_BAND
    spread = math.radians(50.0)
    strata = (rng.permutation(spec.n_demos) + rng.random(spec.n_demos)) / spec.n_demos
    demos = []
    for i in range(spec.n_demos):
        frame = region.draw(rng, test=False)
        n_far, n_app = _samples(rng, 1.2, 2.0), _samples(rng, 0.7, 1.1)
        n_near, n_ret = _samples(rng, 1.5, 2.5), _samples(rng, 0.5, 0.9)
        n = n_far + n_app + n_near + n_ret
        centre = np.array([*rng.uniform(-0.1, 0.1, 2), rng.uniform(far_lo + 0.03, far_hi - 0.03)])
        far = centre + smooth_noise(rng, n_far, 3, 0.3, RATE_HZ) * np.array([0.06, 0.06, 0.025])
        far[:, 2] = _squash(far[:, 2], far_lo, far_hi)
        # a curved stroke near the surface: a quadratic Bezier through three random points, minimum-jerk timing
        a, b, c = rng.uniform(-0.1, 0.1, (3, 2))
        s = _min_jerk(n_near)[:, None]
        near = np.empty((n_near, 3))
        near[:, :2] = (1 - s) ** 2 * a + 2 * s * (1 - s) * b + s**2 * c
        near[:, 2] = _squash(0.02 + 0.008 * smooth_noise(rng, n_near, 1, 0.2, RATE_HZ)[:, 0], 0.006, 0.034)
        approach = _move(far[-1], near[0], n_app + 2)[1:-1]
        lift = np.array([*(near[-1, :2] + rng.uniform(-0.05, 0.05, 2)), rng.uniform(far_lo, far_hi)])
        retreat = _move(near[-1], lift, n_ret + 1)[1:]
        local = np.concatenate((far, approach, near, retreat))
        local += pos_std * smooth_noise(rng, n, 3, 0.1, RATE_HZ) * np.array([1.0, 1.0, 0.3])
        local[:, 2] = np.maximum(local[:, 2], 0.003)
        axis = rng.standard_normal(3)
        deviation = (axis / np.linalg.norm(axis) * (0.3 + 0.7 * strata[i]) * spread
                     + 0.3 * spread * smooth_noise(rng, n, 3, 0.5, RATE_HZ))
        noise = math.radians(ori_std) * smooth_noise(rng, n, 3, 0.05, RATE_HZ)
        w = _smoothstep(local[:, 2], SURFACE_NEAR_M, far_lo)[:, None]
        local_q = quat.multiply(q_star, quat.from_rotvec(w * deviation + noise))
        R = quat.matrix_from_quaternion(frame[3:])
        X = np.column_stack((frame[:3] + local @ R.T, quat.canonical(quat.multiply(frame[3:], local_q))))
        demos.append(make_demonstration(POSE, np.arange(n) / RATE_HZ, X, {"surface": frame},
                                        f"{spec.name}-{i:02d}", _metadata(spec, i)))
    zones = (Zone(0, np.array([-SURFACE_PATCH_M, -SURFACE_PATCH_M, 0.008]),
                  np.array([SURFACE_PATCH_M, SURFACE_PATCH_M, 0.032]), q_star),)
    poses, queries = _test_conditions(POSE, [region], zones, spec, test_rng)
    return HeldoutTask(spec, POSE, ("surface",), ("position",), ("orientation",), tuple(demos), zones, None,
                       poses, queries, {"required_local_orientation": q_star.tolist()})


# Insertion geometry, in the frame of the part the tool goes into (its z axis facing the tool): the goal sits
# GOAL_DEPTH_M out along z, the straight final move starts PRE_HEIGHT_M above it, and the constraint holds in a
# corridor of half-width CORRIDOR_M up to CORRIDOR_TOP_M above the goal.
GOAL_DEPTH_M = 0.03
PRE_HEIGHT_M = 0.13
CORRIDOR_M = 0.008
CORRIDOR_TOP_M = 0.09


def _insertion(rng: np.random.Generator, frame: Array, q_goal_local: Array, p_from: Array, q_from: Array,
               n_app: int, n_ins: int, n_hold: int, ori_std: float, pos_std: float) -> tuple[Array, Array]:
    """Approach from ``(p_from, q_from)`` to the pre-insertion pose of ``frame``, go straight in, hold.

    Returns world positions (n, 3) and orientations (n, 4), ``n = n_app + n_ins + n_hold`` (the first sample is the
    first step after ``p_from``). The orientation reaches the goal's at the end of the approach and keeps it.
    """
    p_f, R_f = frame[:3], quat.matrix_from_quaternion(frame[3:])
    q_goal = quat.multiply(frame[3:], q_goal_local)
    p_goal = p_f + R_f @ np.array([0.0, 0.0, GOAL_DEPTH_M])
    p_pre = p_f + R_f @ np.array([*(0.003 * rng.standard_normal(2)), GOAL_DEPTH_M + PRE_HEIGHT_M])
    s1 = _min_jerk(n_app + 1)[1:]
    fade = _envelope(s1)
    pos_app = _move(p_from, p_pre, n_app + 1)[1:] + fade * 0.04 * smooth_noise(rng, n_app, 3, 0.4, RATE_HZ)
    rot_app = quat.multiply(_slerp(q_from, q_goal, s1),
                            quat.from_rotvec(fade * math.radians(10.0) * smooth_noise(rng, n_app, 3, 0.4, RATE_HZ)))
    pos_ins = _move(p_pre, p_goal, n_ins + 1)[1:]
    pos = np.concatenate((pos_app, pos_ins, np.repeat(p_goal[None], n_hold, axis=0)))
    rot = np.concatenate((rot_app, np.repeat(q_goal[None], n_ins + n_hold, axis=0)))
    n = len(pos)
    pos = pos + pos_std * smooth_noise(rng, n, 3, 0.1, RATE_HZ)
    rot = quat.multiply(rot, quat.from_rotvec(math.radians(ori_std) * smooth_noise(rng, n, 3, 0.05, RATE_HZ)))
    return pos, rot


def _corridor(frame: int, q_goal_local: Array) -> Zone:
    return Zone(frame, np.array([-CORRIDOR_M, -CORRIDOR_M, GOAL_DEPTH_M]),
                np.array([CORRIDOR_M, CORRIDOR_M, GOAL_DEPTH_M + CORRIDOR_TOP_M]), q_goal_local)


_BASE = _Region(box=((-0.06, 0.06), (-0.06, 0.06), (0.0, 0.0)), test_box=((0.06, 0.12), (-0.06, 0.06), (0.0, 0.0)),
                tilt_deg=0.0, yaw_deg=25.0)
_START_BOX = np.array([(0.15, 0.3), (-0.15, 0.15), (0.25, 0.45)])  # in the base frame (m)


def _start(rng: np.random.Generator, base: Array, q_nominal: Array) -> tuple[Array, Array]:
    p = base[:3] + quat.matrix_from_quaternion(base[3:]) @ rng.uniform(_START_BOX[:, 0], _START_BOX[:, 1])
    q = quat.multiply(quat.multiply(base[3:], q_nominal), _random_rotation(rng, math.radians(40.0)))
    return p, q


def _valve_task(spec: TaskSpec, rng: np.random.Generator, test_rng: np.random.Generator) -> HeldoutTask:
    ori_std, pos_std = NOISE_LEVELS[spec.noise]
    valve = _Region(box=((0.55, 0.75), (-0.25, 0.05), (0.15, 0.4)), test_box=((0.55, 0.75), (0.05, 0.25), (0.15, 0.4)),
                    nominal=FACING_ROBOT_Q, tilt_deg=30.0)
    q_grasp = _grasp_orientation(spec.angle_deg)
    demos = []
    for i in range(spec.n_demos):
        base, frame = _BASE.draw(rng, test=False), valve.draw(rng, test=False)
        p0, q0 = _start(rng, base, quat.multiply(FACING_ROBOT_Q, q_grasp))
        n_app, n_ins, n_hold = _samples(rng, 2.0, 3.0), _samples(rng, 0.8, 1.2), _samples(rng, 0.8, 1.2)
        pos, rot = _insertion(rng, frame, q_grasp, p0, q0, n_app, n_ins, n_hold, ori_std, pos_std)
        X = np.column_stack((np.concatenate((p0[None], pos)), quat.canonical(np.concatenate((q0[None], rot)))))
        demos.append(make_demonstration(POSE, np.arange(len(X)) / RATE_HZ, X, {"base": base, "valve": frame},
                                        f"{spec.name}-{i:02d}", _metadata(spec, i)))
    zones = (_corridor(1, q_grasp),)
    poses, queries = _test_conditions(POSE, [_BASE, valve], zones, spec, test_rng)
    goal = Goal(1, np.array([0.0, 0.0, GOAL_DEPTH_M]), q_grasp)
    return HeldoutTask(spec, POSE, ("base", "valve"), ("position",), ("orientation",), tuple(demos), zones, goal,
                       poses, queries)


SLOT_ENTRY_M = 0.06  # the slot runs along the guide's z axis from +SLOT_ENTRY_M to SLOT_EXIT_M (m)
SLOT_EXIT_M = -0.03


def _slot_task(spec: TaskSpec, rng: np.random.Generator, test_rng: np.random.Generator) -> HeldoutTask:
    ori_std, pos_std = NOISE_LEVELS[spec.noise]
    guide = _Region(box=((0.3, 0.38), (-0.12, 0.04), (0.2, 0.32)), test_box=((0.3, 0.38), (0.04, 0.12), (0.2, 0.32)),
                    nominal=FACING_ROBOT_Q, tilt_deg=15.0)
    socket = _Region(box=((0.62, 0.74), (-0.15, 0.05), (0.15, 0.3)), test_box=((0.62, 0.74), (0.05, 0.18), (0.15, 0.3)),
                     nominal=FACING_ROBOT_Q, tilt_deg=20.0)
    q_slot = _grasp_orientation(90.0)
    q_goal = _grasp_orientation(spec.angle_deg)
    demos = []
    for i in range(spec.n_demos):
        base, g, s = _BASE.draw(rng, test=False), guide.draw(rng, test=False), socket.draw(rng, test=False)
        p0, q0 = _start(rng, base, quat.multiply(FACING_ROBOT_Q, q_slot))
        R_g = quat.matrix_from_quaternion(g[3:])
        q_s = quat.multiply(g[3:], q_slot)
        p_entry = g[:3] + R_g @ np.array([*(0.002 * rng.standard_normal(2)), SLOT_ENTRY_M + 0.02])
        p_exit = g[:3] + R_g @ np.array([0.0, 0.0, SLOT_EXIT_M])
        n_app, n_slot = _samples(rng, 1.5, 2.2), _samples(rng, 0.6, 0.9)
        s1 = _min_jerk(n_app + 1)[1:]
        fade = _envelope(s1)
        pos = [_move(p0, p_entry, n_app + 1)[1:] + fade * 0.04 * smooth_noise(rng, n_app, 3, 0.4, RATE_HZ),
               _move(p_entry, p_exit, n_slot + 1)[1:]]
        rot = [_slerp(q0, q_s, s1), np.repeat(q_s[None], n_slot, axis=0)]
        n = n_app + n_slot
        noise = math.radians(ori_std) * smooth_noise(rng, n, 3, 0.05, RATE_HZ)
        first_pos = np.concatenate(pos) + pos_std * smooth_noise(rng, n, 3, 0.1, RATE_HZ)
        first_rot = quat.multiply(np.concatenate(rot), quat.from_rotvec(noise))
        n_tr, n_ins, n_hold = _samples(rng, 1.4, 2.0), _samples(rng, 0.7, 1.0), _samples(rng, 0.8, 1.2)
        pos2, rot2 = _insertion(rng, s, q_goal, p_exit, q_s, n_tr, n_ins, n_hold, ori_std, pos_std)
        P = np.concatenate((p0[None], first_pos, pos2))
        Q = quat.canonical(np.concatenate((q0[None], first_rot, rot2)))
        demos.append(make_demonstration(POSE, np.arange(len(P)) / RATE_HZ, np.column_stack((P, Q)),
                                        {"base": base, "guide": g, "socket": s}, f"{spec.name}-{i:02d}",
                                        _metadata(spec, i)))
    zones = (Zone(1, np.array([-CORRIDOR_M, -CORRIDOR_M, SLOT_EXIT_M + 0.005]),
                  np.array([CORRIDOR_M, CORRIDOR_M, SLOT_ENTRY_M]), q_slot),
             _corridor(2, q_goal))
    poses, queries = _test_conditions(POSE, [_BASE, guide, socket], zones, spec, test_rng)
    goal = Goal(2, np.array([0.0, 0.0, GOAL_DEPTH_M]), q_goal)
    return HeldoutTask(spec, POSE, ("base", "guide", "socket"), ("position",), ("orientation",), tuple(demos),
                       zones, goal, poses, queries)


@dataclass(frozen=True)
class _PlanarRegion:
    box: tuple[tuple[float, float], ...]
    test_box: tuple[tuple[float, float], ...]

    def draw(self, rng: np.random.Generator, test: bool) -> Array:
        box = np.array(self.test_box if test else self.box, dtype=float)
        return np.array([*rng.uniform(box[:, 0], box[:, 1]), rng.uniform(-math.pi, math.pi)])


def _planar_wrap_task(spec: TaskSpec, rng: np.random.Generator, test_rng: np.random.Generator) -> HeldoutTask:
    ori_std, pos_std = NOISE_LEVELS[spec.noise]
    region = _PlanarRegion(box=((-0.4, 0.0), (-0.3, 0.3)), test_box=((0.0, 0.3), (-0.3, 0.3)))
    far_lo, far_hi = PLANAR_FAR_BAND
    strata = (rng.permutation(spec.n_demos) + rng.random(spec.n_demos)) / spec.n_demos
    demos = []
    for i in range(spec.n_demos):
        frame = region.draw(rng, test=False)
        n_far, n_app = _samples(rng, 1.2, 2.0), _samples(rng, 0.7, 1.1)
        n_near, n_ret = _samples(rng, 1.5, 2.5), _samples(rng, 0.5, 0.9)
        n = n_far + n_app + n_near + n_ret
        centre = np.array([rng.uniform(-0.15, 0.15), rng.uniform(far_lo + 0.05, far_hi - 0.05)])
        far = centre + smooth_noise(rng, n_far, 2, 0.3, RATE_HZ) * np.array([0.08, 0.04])
        far[:, 1] = _squash(far[:, 1], far_lo, far_hi)
        ends = rng.uniform(-0.2, 0.2, 2)
        near = np.empty((n_near, 2))
        near[:, 0] = _move(ends[:1], ends[1:], n_near)[:, 0]
        near[:, 1] = _squash(0.025 + 0.01 * smooth_noise(rng, n_near, 1, 0.2, RATE_HZ)[:, 0], 0.008, 0.042)
        approach = _move(far[-1], near[0], n_app + 2)[1:-1]
        lift = np.array([near[-1, 0] + rng.uniform(-0.05, 0.05), rng.uniform(far_lo, far_hi)])
        retreat = _move(near[-1], lift, n_ret + 1)[1:]
        local = np.concatenate((far, approach, near, retreat))
        local += pos_std * smooth_noise(rng, n, 2, 0.1, RATE_HZ) * np.array([1.0, 0.3])
        local[:, 1] = np.maximum(local[:, 1], 0.003)
        offset = (-1.0 + 2.0 * strata[i]) * 1.0
        deviation = np.tanh(offset + 0.4 * smooth_noise(rng, n, 1, 0.5, RATE_HZ)[:, 0])
        w = _smoothstep(local[:, 1], PLANAR_NEAR_M, far_lo)
        angle = (PLANAR_WRAP_LOCAL_ANGLE + w * deviation
                 + math.radians(ori_std) * smooth_noise(rng, n, 1, 0.05, RATE_HZ)[:, 0])
        p, R = _position_rotation(PLANAR, frame)
        X = np.column_stack((p + local @ R.T, wrap_angle(frame[2] + angle)))
        demos.append(make_demonstration(PLANAR, np.arange(n) / RATE_HZ, X, {"edge": frame},
                                        f"{spec.name}-{i:02d}", _metadata(spec, i)))
    zones = (Zone(0, np.array([-0.15, 0.01]), np.array([0.15, 0.04]), np.array([PLANAR_WRAP_LOCAL_ANGLE])),)
    poses, queries = _test_conditions(PLANAR, [region], zones, spec, test_rng)  # type: ignore[list-item]
    return HeldoutTask(spec, PLANAR, ("edge",), ("position",), ("angle",), tuple(demos), zones, None, poses, queries)


_KINDS: dict[str, Callable[[TaskSpec, np.random.Generator, np.random.Generator], HeldoutTask]] = {
    "surface": _surface_task,
    "valve": _valve_task,
    "slot": _slot_task,
    "planar-wrap": _planar_wrap_task,
}


def default_suite(seed: int = 0) -> list[TaskSpec]:
    """The benchmark's tasks: three surface angles, two valve sizes, the three-frame slot and the angle wrap."""
    return [
        TaskSpec("surface-20deg", "surface", 3, "low", 20.0, seed),
        TaskSpec("surface-60deg", "surface", 8, "high", 60.0, seed + 1),
        TaskSpec("surface-90deg", "surface", 12, "low", 90.0, seed + 2),
        TaskSpec("valve-10", "valve", 10, "low", 60.0, seed + 3),
        TaskSpec("valve-20", "valve", 20, "high", 60.0, seed + 4),
        TaskSpec("slot-14", "slot", 14, "low", 30.0, seed + 5),
        TaskSpec("planar-wrap-6", "planar-wrap", 6, "high", 0.0, seed + 6),
    ]


def variant_suite(seed: int = 0) -> list[TaskSpec]:
    """Other demonstration counts, angles, noise levels and seeds than :func:`default_suite` (not used to choose
    the defaults' parameters): valves with 6, 8 and 14 demonstrations, the slot with 10, a surface with 5."""
    return [
        TaskSpec("valve-6", "valve", 6, "low", 45.0, seed + 13),
        TaskSpec("valve-8", "valve", 8, "high", 75.0, seed + 23),
        TaskSpec("valve-14", "valve", 14, "low", 60.0, seed + 33),
        TaskSpec("slot-10", "slot", 10, "high", 30.0, seed + 15),
        TaskSpec("surface-45deg-5", "surface", 5, "low", 45.0, seed + 31),
    ]


def quick_suite(seed: int = 0) -> list[TaskSpec]:
    """A small subset for a quick run: the three-demonstration surface, the ten-demonstration valve, the angle wrap."""
    return [
        TaskSpec("surface-20deg", "surface", 3, "low", 20.0, seed),
        TaskSpec("valve-10", "valve", 10, "low", 60.0, seed + 3),
        TaskSpec("planar-wrap-6", "planar-wrap", 6, "high", 0.0, seed + 6),
    ]


# ---- the scorer ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Score:
    """A model's errors on a task's test conditions.

    Attributes
    ----------
    orientation_deg : float
        Median geodesic angle (deg) between the prediction and the required output over all test queries.
    orientation_p90_deg : float
        Its 90th percentile.
    goal_mm : float or None
        Median over the test configurations of the goal component's distance from the true goal (mm); None for
        tasks without a goal.
    """

    orientation_deg: float
    orientation_p90_deg: float
    goal_mm: float | None


def orientation_errors_deg(task: HeldoutTask, predict: Predict) -> Array:
    """Angles (deg) between ``predict(frame_poses, x)[0]`` and the required output, shape (n_tests, n_queries).

    ``predict`` takes the frame poses (n_frames, n_ambient), in ``task.frame_names`` order, and the query
    positions (n_queries, n_position), and returns the mean (n_queries, n_output) first (as ``TaskModel.predict``).
    """
    errors = np.empty(task.test_queries.shape[:2])
    for t, (poses, x) in enumerate(zip(task.test_frame_poses, task.test_queries, strict=True)):
        truth, inside = task.required_output(poses, x)
        if not np.all(inside):
            raise ValueError(f"task {task.name!r}: a test query lies outside every zone")  # a generator bug
        mean = np.asarray(predict(poses, x)[0], dtype=float).reshape(len(x), -1)
        if task.space is POSE:
            errors[t] = np.degrees(quat.angle_between(quat.normalize(mean), truth))
        else:
            errors[t] = np.degrees(np.abs(wrap_angle(mean[:, 0] - truth[:, 0])))
    return errors


def goal_errors_mm(task: HeldoutTask, space: StateSpace, weights: ArrayLike, means: ArrayLike,
                   covariances: ArrayLike) -> Array:
    """Distance (mm) of the goal component's mean from the true goal at each test configuration, shape (n_tests,).

    ``weights`` (n_components,), ``means`` (n_frames, n_components, n_ambient) and ``covariances``
    (n_frames, n_components, n_tangent, n_tangent) are the TP-GMM's, frames in ``task.frame_names`` order (a
    ``TaskModel``'s fields). The goal component is the one with the highest responsibility on the position marginal
    at the true goal position (docs/design/heldout-tasks.md).
    """
    if task.goal is None:
        raise ValueError(f"task {task.name!r} has no goal")
    out = np.empty(len(task.test_frame_poses))
    for t, poses in enumerate(task.test_frame_poses):
        mu, cov = global_mixture(space, means, covariances, poses)
        goal = task.goal_pose(poses)
        reg = regression(space, weights, mu, cov, ("position",), ("orientation",))
        resp = condition(reg, goal[None, :3]).resp[0]
        out[t] = 1e3 * np.linalg.norm(mu[int(np.argmax(resp)), :3] - goal[:3])
    return out


def score(task: HeldoutTask, predict: Predict, mixture: tuple[StateSpace, Array, Array, Array] | None = None) -> Score:
    """Score a model on ``task``: the orientation errors, and for goal tasks the goal error.

    Parameters
    ----------
    task : HeldoutTask
    predict : callable
        ``predict(frame_poses, x) -> (mean, covariance)``, e.g. ``TaskModel.predict``.
    mixture : (space, weights, means, covariances), optional
        The TP-GMM, for the goal error; required for goal tasks.
    """
    err = orientation_errors_deg(task, predict)
    goal = None
    if task.goal is not None:
        if mixture is None:
            raise ValueError(f"task {task.name!r} has a goal: pass mixture=(space, weights, means, covariances)")
        goal = float(np.median(goal_errors_mm(task, *mixture)))
    return Score(float(np.median(err)), float(np.percentile(err, 90)), goal)


def mixture_predictor(space: StateSpace, weights: ArrayLike, means: ArrayLike, covariances: ArrayLike,
                      inputs: Sequence[str], outputs: Sequence[str]) -> Predict:
    """``predict(frame_poses, x) -> (mean, covariance)`` of a TP-GMM by the frames' product and GMR (eqs. 2-9)."""
    weights = np.asarray(weights, dtype=float)

    def predict(frame_poses: Array, x: Array) -> tuple[Array, Array]:
        mu, cov = global_mixture(space, means, covariances, frame_poses)
        result = gmr(space, weights, mu, cov, tuple(inputs), tuple(outputs), np.atleast_2d(x))
        return result.mean, result.covariance

    return predict
