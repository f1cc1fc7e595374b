"""The paper's two-armed Baxter mock-up (SSRR 2016, Sec. V), simulated with Pinocchio: :class:`Baxter` and its model.

Baxter is a :class:`~teleassist.robots.urdf_arm.UrdfArm` whose tool is the probe on the right arm; the left arm
carries the ``surface`` (or ``socket``) task frame. What it adds (the frames, the shoulder springs, the left arm, the
saturation, the reach checks): docs/design/baxter.md and docs/design/urdf-arm.md.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from teleassist import quaternion as quat
from teleassist.operator_scripts import PLUG_START_HIGH, PLUG_START_LOW, paper_script
from teleassist.robots import FrameTargetResult, StepReport
from teleassist.robots.impedance import damped_task_inertia
from teleassist.robots.urdf_arm import ArmSpec, UrdfArm, _check, _checked_pose, builtin_urdf_path
from teleassist.spaces import POSE
from teleassist.synthetic import PLUG_GOAL_ORIENTATION, PLUG_GOAL_POSITION, ndt_probe_orientation

__all__ = [
    "ARM_JOINT_SUFFIXES",
    "BAXTER",
    "NOMINAL_SURFACE_ORIENTATION",
    "PROBE_ROTATION_IN_GRIPPER",
    "SURFACE_ROTATION_IN_GRIPPER",
    "Baxter",
    "BaxterModel",
    "ReachReport",
    "arm_clearance",
    "baxter_urdf_path",
    "build_baxter_model",
    "probe_reach_poses",
    "shoulder_spring_torque",
]

logger = logging.getLogger(__name__)

#: Joint names of one arm, proximal to distal, after ``left_`` or ``right_``.
ARM_JOINT_SUFFIXES = ("s0", "s1", "e0", "e1", "w0", "w1", "w2")

_LOCKED_JOINTS = (
    "head_pan",
    "l_gripper_l_finger_joint",
    "l_gripper_r_finger_joint",
    "r_gripper_l_finger_joint",
    "r_gripper_r_finger_joint",
)
_RIGHT_HOME = (0.7, -1.2, 0.0, 2.0, 0.0, 0.8, 0.0)  # in rad
_MIRROR = (-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0)  # right -> left joint signs
#: Baxter as an arm: example-robot-data's URDF, the head and fingers locked, the arms' home (left then right, rad,
#: mirrored), its tool the ``"probe"`` frame that :func:`build_baxter_model` adds to the right gripper.
BAXTER = ArmSpec("baxter", "probe", _LOCKED_JOINTS,
                 tuple(s * a for s, a in zip(_MIRROR, _RIGHT_HOME, strict=True)) + _RIGHT_HOME)
_LEFT = slice(0, 7)
_RIGHT = slice(7, 14)
_RIGHT_V = np.arange(7, 14)  # the tool joints
#: The tasks a :class:`Baxter` is set up for, and the name of the frame the left arm carries in each.
TASKS = ("ndt", "plug")
CARRIED_FRAME = {"ndt": "surface", "plug": "socket"}
#: The plug task's fixed frame: the robot's base link at the world origin (w, x, y, z).
BASE_POSE = np.array([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
BASE_POSE.setflags(write=False)
_SHOULDER_S1 = (1, 8)  # indices of left_s1 and right_s1

#: ``R_probe2gripper``: the probe's z axis is the gripper's (it points where the gripper points) and its x axis is
#: the gripper's -x, i.e. ``Rz(pi)``. At home the probe frame is then within 6 degrees of
#: :data:`teleassist.operator_scripts.DOWNWARD_ORIENTATION` (z down, x forward) instead of 180 degrees of wrist
#: roll (``w2``, limited to +-175 degrees) away from it.
PROBE_ROTATION_IN_GRIPPER = np.diag([-1.0, -1.0, 1.0])

#: ``R_surface2gripper``: the surface normal (z) is the gripper's -z, the surface x axis the gripper's -x, i.e.
#: ``Ry(pi)``. With the left gripper pointing down, as at home, the normal points up, to the side the probe works
#: from, and the surface frame is within 6 degrees of the world's axes.
SURFACE_ROTATION_IN_GRIPPER = np.diag([-1.0, 1.0, -1.0])

#: Nominal orientation (w, x, y, z) of the surface: world-aligned, normal up (``pose_ndt_demonstrations``' default).
NOMINAL_SURFACE_ORIENTATION = np.array([1.0, 0.0, 0.0, 0.0])


#: Reach check of :meth:`Baxter.probe_reach`: local positions of the task poses (m), and the far tilts.
REACH_ALONG = 0.15  # m, half side of the checked square along the surface
REACH_HEIGHTS = (0.0, 0.2, 0.4)  # m above the surface
REACH_FAR_HEIGHT = 0.32  # m, where the far tilts are checked
REACH_FAR_TILT_DEG = 25.0  # deg, about the probe's x and y axes, from the task orientation
_REACH_MARGIN = 0.05  # rad inside the joint limits
_REACH_MAX_ITER = 150
_REACH_POSITION_TOLERANCE = 1e-3  # m
_REACH_ORIENTATION_TOLERANCE = 5e-3  # rad
_CLEARANCE_JOINTS = ("e1", "w0", "w1", "w2")  # the chain's points, then the gripper (and the probe on the right)


@dataclass(frozen=True, slots=True)
class ReachReport:
    """Outcome of :meth:`Baxter.probe_reach`.

    Attributes
    ----------
    success : bool
        Every probe pose was reached, well conditioned and clear of the left arm.
    failed_pose : str
        Label of the first pose that failed (:func:`probe_reach_poses`), empty on success.
    worst_condition : float
        Largest probe Jacobian condition number over the poses solved.
    worst_clearance : float
        Smallest arm clearance over the poses solved, in m.
    message : str
        Why it failed, empty on success.
    """

    success: bool
    failed_pose: str
    worst_condition: float
    worst_clearance: float
    message: str


def probe_reach_poses(surface_pose: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    """The probe poses a surface must allow: the paper script's path and the expert demonstrations' envelope.

    In order (so that each is near the previous one):

    - ``"paper t=..."``: every second of :func:`teleassist.operator_scripts.paper_script` (along ``x`` within
      +-0.12 m, heights 0.35 m to 0.01 m and back, :data:`~teleassist.operator_scripts.DOWNWARD_ORIENTATION`);
    - ``"task x,y,h"``: the task orientation ``q_s * q*`` (:func:`teleassist.synthetic.ndt_probe_orientation`,
      45 degrees to the surface) at the corners ``(+-REACH_ALONG, +-REACH_ALONG)`` of the patch, at each height
      of :data:`REACH_HEIGHTS`;
    - ``"far tilt ..."``: ``q_s * q* * Exp(+-theta e)`` about the probe's x and y axes, ``theta =
      REACH_FAR_TILT_DEG``, at :data:`REACH_FAR_HEIGHT` above the surface origin (the expert's orientation
      spread far from the surface).

    Parameters
    ----------
    surface_pose : array-like of shape (7,)
        Surface frame in the world, position (m) and quaternion (w, x, y, z).

    Returns
    -------
    poses : ndarray of shape (n_poses, 7)
        Probe poses in the world, quaternions (w, x, y, z).
    labels : tuple of str
    """
    surface_pose = np.asarray(surface_pose, dtype=float)
    position, orientation = surface_pose[:3], quat.normalize(surface_pose[3:])
    rotation = quat.matrix_from_quaternion(orientation)
    t, commands = paper_script(POSE, np.concatenate((position, orientation)))
    rows = [commands[i] for i in range(0, len(t), 100)]
    labels = [f"paper t={t[i]:.0f} s" for i in range(0, len(t), 100)]
    task = quat.multiply(orientation, ndt_probe_orientation())
    corners = ((-1.0, -1.0), (1.0, -1.0), (1.0, 1.0), (-1.0, 1.0))
    for height in REACH_HEIGHTS:
        for sx, sy in corners:
            local = np.array([sx * REACH_ALONG, sy * REACH_ALONG, height])
            rows.append(np.concatenate((position + rotation @ local, task)))
            labels.append(f"task {local[0]:+.2f},{local[1]:+.2f},{height:.2f}")
    theta = math.radians(REACH_FAR_TILT_DEG)
    far = position + rotation @ np.array([0.0, 0.0, REACH_FAR_HEIGHT])
    for axis, name in ((np.array([1.0, 0.0, 0.0]), "x"), (np.array([0.0, 1.0, 0.0]), "y")):
        for sign in (1.0, -1.0):
            rows.append(np.concatenate((far, quat.multiply(task, quat.from_rotvec(sign * theta * axis)))))
            labels.append(f"far tilt {sign * REACH_FAR_TILT_DEG:+.0f} deg about probe {name}")
    return np.array(rows), tuple(labels)


def plug_reach_poses(socket_pose: np.ndarray) -> tuple[np.ndarray, tuple[str, ...]]:
    """The plug poses a socket must allow: the start box's corners, the way down, the pre-insertion and goal poses.

    The plug holds the goal orientation ``q_s * q_goal`` (:data:`teleassist.synthetic.PLUG_GOAL_ORIENTATION`)
    throughout: at the eight corners of the start box
    (:data:`teleassist.operator_scripts.PLUG_START_LOW` .. ``PLUG_START_HIGH``, world), then 0.15 m and 0.05 m
    above the goal along the socket's axis, then at the goal (:data:`teleassist.synthetic.PLUG_GOAL_POSITION`).

    Parameters
    ----------
    socket_pose : array-like of shape (7,)
        Socket frame in the world, position (m) and quaternion (w, x, y, z).

    Returns
    -------
    poses : ndarray of shape (n_poses, 7)
    labels : tuple of str
    """
    socket_pose = np.asarray(socket_pose, dtype=float)
    position, orientation = socket_pose[:3], quat.normalize(socket_pose[3:])
    rotation = quat.matrix_from_quaternion(orientation)
    goal_q = quat.multiply(orientation, PLUG_GOAL_ORIENTATION)
    goal_p = position + rotation @ PLUG_GOAL_POSITION
    low, high = np.asarray(PLUG_START_LOW), np.asarray(PLUG_START_HIGH)
    rows, labels = [], []
    for corner in ((0, 0, 1), (1, 0, 1), (1, 1, 1), (0, 1, 1), (0, 1, 0), (1, 1, 0), (1, 0, 0), (0, 0, 0)):
        point = np.where(np.array(corner) == 1, high, low)
        rows.append(np.concatenate((point, goal_q)))
        labels.append(f"start corner {np.round(point, 2).tolist()}")
    for height in (0.15, 0.05, 0.0):
        rows.append(np.concatenate((goal_p + rotation @ np.array([0.0, 0.0, height]), goal_q)))
        labels.append("goal" if height == 0.0 else f"{height:.2f} m above the goal")
    return np.array(rows), tuple(labels)


def arm_clearance(model: BaxterModel, data: pin.Data, q: np.ndarray) -> float:
    """Smallest distance between the centre lines of the two arms' forearms, wrists and hands, in m.

    Each arm is the polyline through its ``e1``, ``w0``, ``w1`` and ``w2`` joint origins and its gripper frame;
    the right one continues to the probe tip. The distance is the minimum over all segment pairs (closest points
    of two segments, clamped). Baxter's forearm and hand are about 0.1 m across, so centre lines nearer than
    0.12 m or so mean the arms touch; it is a coarse check against obvious collisions, not a collision model.

    Parameters
    ----------
    model : BaxterModel
    data : pinocchio.Data
        Scratch data of ``model.model`` (overwritten by forward kinematics).
    q : ndarray of shape (14,)
        Configuration, in rad.

    Returns
    -------
    clearance : float
    """
    pin.framesForwardKinematics(model.model, data, q)
    chains = []
    for side, frame in (("left", "left_gripper"), ("right", "right_gripper")):
        points = [data.oMi[model.model.getJointId(f"{side}_{joint}")].translation.copy() for joint in _CLEARANCE_JOINTS]
        points.append(data.oMf[model.model.getFrameId(frame)].translation.copy())
        if side == "right":
            points.append(data.oMf[model.probe_frame_id].translation.copy())
        chains.append(points)
    left, right = chains
    return min(
        _segment_distance(left[i], left[i + 1], right[j], right[j + 1])
        for i in range(len(left) - 1)
        for j in range(len(right) - 1)
    )


def _segment_distance(a0: np.ndarray, a1: np.ndarray, b0: np.ndarray, b1: np.ndarray) -> float:
    """Distance between the segments ``[a0, a1]`` and ``[b0, b1]`` (closest points, clamped to the segments)."""
    u, v, w = a1 - a0, b1 - b0, a0 - b0
    a, b, c, d, e = u @ u, u @ v, v @ v, u @ w, v @ w
    denominator = a * c - b * b
    s = 0.0 if denominator < 1e-12 else min(1.0, max(0.0, (b * e - c * d) / denominator))
    t = (b * s + e) / c if c > 1e-12 else 0.0
    if t < 0.0 or t > 1.0:  # clamp t, then recompute s for it
        t = min(1.0, max(0.0, t))
        s = min(1.0, max(0.0, (b * t - d) / a)) if a > 1e-12 else 0.0
    return float(np.linalg.norm(w + s * u - t * v))


def shoulder_spring_torque(model: BaxterModel, q: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Torques of the shoulder springs at ``q`` (module notes), into ``out`` of shape (14,), in N m.

    .. math:: \\tau_{s1} = a \\cos(q_{s1}) + b \\sin(q_{s1}), \\quad \\text{zero on the other joints}.
    """
    out[:] = 0.0
    for (a, b), index in zip(model.spring_coefficients, _SHOULDER_S1, strict=True):
        out[index] = a * math.cos(q[index]) + b * math.sin(q[index])
    return out


def baxter_urdf_path() -> str:
    """Path of the Baxter URDF shipped with ``example-robot-data`` (the file ``example_robot_data.load`` reads)."""
    return builtin_urdf_path(BAXTER.robot)


@dataclass(frozen=True, eq=False)
class BaxterModel:
    """Everything that depends only on the robot: built once by :func:`build_baxter_model`, never modified.

    Several :class:`Baxter` instances can share one model; each owns its own ``pin.Data``.

    Attributes
    ----------
    model : pinocchio.Model
        Reduced model, nq = nv = 14 (left arm then right arm), with the ``probe`` and ``surface`` frames.
    full_model : pinocchio.Model
        The URDF's 19-DOF model (for viewers).
    full_index : ndarray of shape (14,)
        Index in the full configuration of each reduced coordinate.
    joint_names : tuple of str
        The 14 joint names, in configuration order.
    probe_frame_id, surface_frame_id : int
        Frame indices in ``model``.
    probe_offset : float
        Probe tip along the right gripper's z axis, in m.
    surface_offset : float
        Distance of the surface origin from the left gripper, along the surface's -y axis, in m.
    q_home : ndarray of shape (14,)
        Home configuration, in rad.
    lower, upper : ndarray of shape (14,)
        Position limits, in rad.
    velocity_limit : ndarray of shape (14,)
        In rad/s.
    effort_limit : ndarray of shape (14,)
        In N m.
    joint_damping : ndarray of shape (14,)
        Viscous joint damping, in N m s/rad.
    spring_coefficients : ndarray of shape (2, 2)
        ``(a, b)`` of the shoulder springs' torque ``a cos(s1) + b sin(s1)`` (N m) on ``left_s1`` and
        ``right_s1`` (:func:`shoulder_spring_torque`); zeros without springs.
    """

    model: pin.Model
    full_model: pin.Model
    full_index: np.ndarray
    joint_names: tuple[str, ...]
    probe_frame_id: int
    surface_frame_id: int
    probe_offset: float
    surface_offset: float
    q_home: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    velocity_limit: np.ndarray
    effort_limit: np.ndarray
    joint_damping: np.ndarray
    spring_coefficients: np.ndarray


def build_baxter_model(
    probe_offset: float = 0.10, surface_offset: float = 0.30, shoulder_springs: bool = True
) -> BaxterModel:
    """Build the reduced Baxter model with its probe and surface frames (module notes, "Frames").

    Parameters
    ----------
    probe_offset : float, default=0.10
        Distance of the probe tip from the right gripper frame along the gripper's z axis, in m.
    surface_offset : float, default=0.30
        Distance of the surface origin from the left gripper frame along the surface's ``-y`` axis, in m: the
        left hand holds the tray by its edge and the scanned patch lies this far towards the right arm.
    shoulder_springs : bool, default=True
        Model the gravity-assist springs of the ``s1`` joints (module notes, "Shoulder springs").

    Returns
    -------
    model : BaxterModel
    """
    if not (math.isfinite(probe_offset) and 0.0 <= probe_offset <= 0.5):
        raise ValueError(f"probe_offset must be in [0, 0.5] m, got {probe_offset!r}")
    if not (math.isfinite(surface_offset) and 0.0 <= surface_offset <= 0.5):
        raise ValueError(f"surface_offset must be in [0, 0.5] m, got {surface_offset!r}")
    full_model = pin.buildModelFromUrdf(baxter_urdf_path())
    locked = [full_model.getJointId(name) for name in BAXTER.locked_joints]
    model = pin.buildReducedModel(full_model, locked, pin.neutral(full_model))

    joint_names = tuple(model.names[i] for i in range(1, model.njoints))
    expected = tuple(f"{side}_{s}" for side in ("left", "right") for s in ARM_JOINT_SUFFIXES)
    if joint_names != expected or model.nq != 14 or model.nv != 14:
        raise RuntimeError(f"unexpected Baxter joints {joint_names}: expected {expected} (URDF changed?)")
    full_index = np.array([full_model.joints[full_model.getJointId(n)].idx_q for n in joint_names])

    right_gripper = model.getFrameId("right_gripper")
    left_gripper = model.getFrameId("left_gripper")
    probe2gripper = pin.SE3(PROBE_ROTATION_IN_GRIPPER, np.array([0.0, 0.0, probe_offset]))
    probe_placement = model.frames[right_gripper].placement * probe2gripper
    probe_frame_id = model.addFrame(
        pin.Frame("probe", model.frames[right_gripper].parentJoint, right_gripper, probe_placement, pin.OP_FRAME)
    )
    # The offset is along the surface's -y axis: R_sg (0, -d, 0) in the gripper's axes.
    surface2gripper = pin.SE3(SURFACE_ROTATION_IN_GRIPPER, SURFACE_ROTATION_IN_GRIPPER @ [0.0, -surface_offset, 0.0])
    surface_placement = model.frames[left_gripper].placement * surface2gripper
    surface_frame_id = model.addFrame(
        pin.Frame("surface", model.frames[left_gripper].parentJoint, left_gripper, surface_placement, pin.OP_FRAME)
    )
    q_home = np.array(BAXTER.home)
    springs = np.zeros((2, 2))
    if shoulder_springs:
        data = model.createData()
        for row, index in enumerate(_SHOULDER_S1):
            # g_s1 with the rest of the arm at home is exactly a cos(s1) + b sin(s1) (a rigid body turning about
            # a horizontal axis): the torque that holds the arm, which the spring supplies. Three angles fix it.
            angles = np.array([-1.0, 0.0, 0.5])  # in rad
            rows = []
            for angle in angles:
                q = q_home.copy()
                q[index] = angle
                rows.append(pin.computeGeneralizedGravity(model, data, q)[index])
            basis = np.column_stack((np.cos(angles), np.sin(angles)))
            springs[row] = np.linalg.lstsq(basis, np.array(rows), rcond=None)[0]

    return BaxterModel(
        model=model,
        full_model=full_model,
        full_index=full_index,
        joint_names=joint_names,
        probe_frame_id=probe_frame_id,
        surface_frame_id=surface_frame_id,
        probe_offset=probe_offset,
        surface_offset=surface_offset,
        q_home=q_home,
        lower=model.lowerPositionLimit.copy(),
        upper=model.upperPositionLimit.copy(),
        velocity_limit=model.velocityLimit.copy(),
        effort_limit=model.effortLimit.copy(),
        joint_damping=model.damping.copy(),
        spring_coefficients=springs,
    )


class Baxter(UrdfArm):
    """Two-armed Baxter: a :class:`~teleassist.robots.urdf_arm.UrdfArm` whose tool is the probe on the right arm,
    with the left arm carrying the surface (or socket) frame under a joint PD.

    Parameters
    ----------
    model : BaxterModel, optional
        Shared robot model; built with :func:`build_baxter_model` if omitted.
    inertia_damping, hold_frequency, null_stiffness, null_damping, singular_condition, ik_damping, ik_max_iter, \
ik_position_tolerance, ik_orientation_tolerance
        The right arm's task-space controller and the inverse kinematics, as :class:`UrdfArm`'s (module notes
        for the figures behind ``inertia_damping``).
    left_stiffness : float, default=100.0
        Joint PD stiffness of the left arm (acceleration gain, scaled by its joint inertia), in 1/s^2.
    left_damping : float, default=20.0
        Joint PD damping of the left arm, in 1/s.
    left_max_speed : float, default=0.5
        Speed at which the left arm's set point moves toward its joint target, in rad/s.
    velocity_margin : float, default=0.95
        Fraction of each right-arm joint's velocity limit that the controller keeps to (module notes).
    velocity_time_constant : float, default=0.02
        Time in which the controller brings a joint back within its velocity bound, in s (at least one tick).
    joint_braking : float, default=5.0
        Deceleration at which a right-arm joint can always stop at its position limit, in rad/s^2.
    elbow_min : float, default=0.3
        Smallest angle of the right elbow ``e1`` the controller allows, in rad (the arm is singular straight).
    gravity_margin : float, default=0.8
        Largest share of an effort limit that gravity (less the springs) may take at a pose
        :meth:`probe_reach` accepts.
    surface_low, surface_high : array-like of shape (3,), default=(0.5, -0.15, -0.3) and (0.65, 0.1, -0.1)
        World box, in m, where :meth:`random_reachable_surface_pose` places the surface origin: in front of the
        robot, between the arms and below the shoulders, where the right arm can scan the surface (module notes,
        "Surfaces both arms can work with"; about one draw in six passes the reach check).
    surface_tilt_max_deg : float, default=30.0
        Largest angle between a drawn surface orientation and :data:`NOMINAL_SURFACE_ORIENTATION`, in degrees.
    min_arm_clearance : float, default=0.12
        Smallest distance between the centre lines of the two arms' forearms and hands (:func:`arm_clearance`) at
        a pose :meth:`probe_reach` accepts, in m.
    task : {"ndt", "plug"}, default="ndt"
        ``"ndt"``: the left arm carries the ``"surface"`` frame and the reach check is :func:`probe_reach_poses`;
        ``"plug"``: it carries the ``"socket"`` frame (the same tray), a fixed ``"base"`` frame is published too
        (:data:`BASE_POSE`) and the reach check is :func:`plug_reach_poses`.
    """

    def __init__(
        self,
        model: BaxterModel | None = None,
        *,
        left_stiffness: float = 100.0,
        left_damping: float = 20.0,
        left_max_speed: float = 0.5,
        surface_low: tuple[float, float, float] | np.ndarray = (0.5, -0.15, -0.3),
        surface_high: tuple[float, float, float] | np.ndarray = (0.65, 0.1, -0.1),
        velocity_margin: float = 0.95,
        velocity_time_constant: float = 0.02,
        joint_braking: float = 5.0,
        elbow_min: float = 0.3,
        gravity_margin: float = 0.8,
        surface_tilt_max_deg: float = 30.0,
        min_arm_clearance: float = 0.12,
        task: str = "ndt",
        **kwargs: float,
    ) -> None:
        if task not in TASKS:
            raise ValueError(f"task must be one of {', '.join(map(repr, TASKS))}, got {task!r}")
        self.task = task
        self.carried_frame = CARRIED_FRAME[task]
        self.left_stiffness = left_stiffness
        self.left_damping = left_damping
        self.left_max_speed = left_max_speed
        self.surface_low = surface_low
        self.surface_high = surface_high
        self.velocity_margin = velocity_margin
        self.velocity_time_constant = velocity_time_constant
        self.joint_braking = joint_braking
        self.elbow_min = elbow_min
        self.gravity_margin = gravity_margin
        self.surface_tilt_max_deg = surface_tilt_max_deg
        self.min_arm_clearance = min_arm_clearance
        for name in ("left_max_speed", "min_arm_clearance", "joint_braking", "velocity_time_constant"):
            _check(name, getattr(self, name), 0.0, strict=True)
        for name in ("left_stiffness", "left_damping", "elbow_min"):
            _check(name, getattr(self, name), 0.0, strict=False)
        for name in ("velocity_margin", "gravity_margin"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and 0.0 < value <= 1.0):
                raise ValueError(f"{name} must be in (0, 1], got {value!r}")
        if not (isinstance(surface_tilt_max_deg, int | float) and 0.0 <= surface_tilt_max_deg <= 90.0):
            raise ValueError(f"surface_tilt_max_deg must be in [0, 90] degrees, got {surface_tilt_max_deg!r}")
        self._box_low = np.asarray(surface_low, dtype=float).reshape(-1)
        self._box_high = np.asarray(surface_high, dtype=float).reshape(-1)
        if self._box_low.shape != (3,) or self._box_high.shape != (3,) or not np.all(self._box_low < self._box_high):
            raise ValueError(
                f"surface_low and surface_high must be two (x, y, z) corners with low < high, "
                f"got {surface_low!r} and {surface_high!r}"
            )
        baxter = build_baxter_model() if model is None else model
        self._left_goal = np.empty(7)  # the left arm's joint target, set by IK; its set point slews toward it
        self._previous_left_set = np.empty(7)
        self._spring_coefficients = tuple(tuple(float(c) for c in row) for row in baxter.spring_coefficients)
        self._surface_frame_id = baxter.surface_frame_id
        super().__init__(baxter.model, "probe", baxter.q_home, urdf_path=baxter_urdf_path(), tool_joints=_RIGHT_V,
                         **kwargs)
        self.model = baxter
        self._posture_stiffness[_LEFT] = left_stiffness
        self._posture_damping[_LEFT] = left_damping
        # The controller's lower joint bounds of the right arm: the URDF's, except that the elbow stays bent.
        self._control_lower = baxter.lower[_RIGHT].copy()
        self._control_lower[3] = max(self._control_lower[3], elbow_min)

    # -- state -----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Return to ``q_home`` at rest, with no external wrench and the left arm holding its home."""
        self.set_state(self.q_home)
        self._wrench[:] = 0.0

    def set_state(self, q: np.ndarray, v: np.ndarray | None = None) -> None:
        """Place the robot, ``q`` and ``v`` of shape (14,) (left arm then right arm; rad, clipped into the limits,
        and rad/s, zero if omitted); the left arm then holds its new configuration."""
        super().set_state(q, v)
        self._left_goal[:] = self._q[_LEFT]
        self._posture_target[_LEFT] = self._q[_LEFT]

    def full_configuration(self) -> np.ndarray:
        """The configuration of the URDF's 19-DOF model (head and fingers at zero), shape (19,), for viewers."""
        q_full = pin.neutral(self.model.full_model)
        q_full[self.model.full_index] = self._q
        return q_full

    def spring_torque(self) -> np.ndarray:
        """Torques of the shoulder springs at the current configuration, shape (14,), in N m (zero but at ``s1``)."""
        return shoulder_spring_torque(self.model, self._q, np.empty(14))

    # -- task frames -----------------------------------------------------------------------------------------
    def frame_poses(self) -> dict[str, np.ndarray]:
        """The task frames, each of shape (7,), q as (w, x, y, z): ``{"surface": ...}`` or ``{"base", "socket"}``.

        The tray the left hand holds (module notes, "Frames"): its z axis the surface normal, pointing to the
        side the probe works from (up when the left gripper points down), its origin 0.30 m from the hand. The
        plug task adds the fixed ``"base"`` frame first.
        """
        placement = self._data.oMf[self._surface_frame_id]
        pose = np.empty(7)
        pose[:3] = placement.translation
        quat.quaternion_from_matrix(placement.rotation, out=pose[3:])
        if self.task == "plug":
            return {"base": BASE_POSE.copy(), "socket": pose}
        return {"surface": pose}

    def set_frame_target(self, name: str, pose: np.ndarray) -> FrameTargetResult:
        """Send the left arm to put the carried frame at ``pose``, by damped least-squares inverse kinematics
        (:meth:`UrdfArm._solve_ik`) of the left arm from the current configuration, within its joint limits.

        On success the joint target is replaced and the arm moves there under its PD at ``left_max_speed``; on
        failure the target is unchanged.

        Parameters
        ----------
        name : str
            The carried frame, ``"surface"`` (or ``"socket"`` for the plug task).
        pose : array-like of shape (7,)
            Target position (m) and quaternion (w, x, y, z) in the world; the quaternion is normalised.

        Returns
        -------
        result : FrameTargetResult

        Raises
        ------
        KeyError
            If ``name`` is not a carried frame.
        ValueError
            If ``pose`` is not a finite (7,) array with a non-zero quaternion.
        """
        if name != self.carried_frame:
            fixed = " ('base' is fixed)" if self.task == "plug" and name == "base" else ""
            raise KeyError(f"unknown task frame {name!r}{fixed}: the left arm carries {self.carried_frame!r}")
        pose = _checked_pose(pose)
        q, n_iter, position_error, orientation_error = self._solve_arm_ik(
            self._surface_frame_id, _LEFT, pose, self._q.copy())
        if self._converged(position_error, orientation_error):
            self._left_goal[:] = q[_LEFT]
            return FrameTargetResult(True, position_error, orientation_error, n_iter)
        message = (
            f"inverse kinematics did not converge in {n_iter} iterations (remaining error {position_error:.4f} m, "
            f"{orientation_error:.4f} rad): the pose is probably out of the left arm's reach or joint limits; "
            "choose a pose nearer the robot, e.g. from random_reachable_surface_pose"
        )
        logger.info("surface target rejected: %s", message)
        return FrameTargetResult(False, position_error, orientation_error, n_iter, message)

    def place_frame(self, name: str, pose: np.ndarray) -> FrameTargetResult:
        """Put the left arm at once, at rest, where :meth:`set_frame_target` would send it (scripted scenes, tests);
        on failure nothing moves."""
        result = self.set_frame_target(name, pose)
        if result.success:
            q, v = self._q.copy(), self._v.copy()
            q[_LEFT], v[_LEFT] = self._left_goal, 0.0
            self.set_state(q, v)
        return result

    def place_probe(self, pose: np.ndarray) -> FrameTargetResult:
        """Put the right arm at once, at rest, with the probe at ``pose`` (position in m, quaternion (w, x, y, z),
        world), by its inverse kinematics within the controller's joint bounds; the left arm keeps its state and
        its target. On failure nothing moves."""
        pose = _checked_pose(pose)
        q, n_iter, position_error, orientation_error = self._solve_arm_ik(
            self.tool_frame_id, _RIGHT, pose, self._q.copy())
        if not self._converged(position_error, orientation_error):
            message = (
                f"inverse kinematics did not converge in {n_iter} iterations (remaining error {position_error:.4f} "
                f"m, {orientation_error:.4f} rad): the pose is probably out of the right arm's reach"
            )
            return FrameTargetResult(False, position_error, orientation_error, n_iter, message)
        v = self._v.copy()
        v[_RIGHT] = 0.0
        left_goal = self._left_goal.copy()
        self.set_state(q, v)
        self._left_goal[:] = left_goal  # the left arm keeps going where it was sent
        return FrameTargetResult(True, position_error, orientation_error, n_iter)

    place_tool = place_probe

    def random_reachable_surface_pose(self, rng: np.random.Generator, max_tries: int = 200) -> np.ndarray:
        """A random surface pose that both arms can work with: the left arm holds it, the right arm scans it.

        Each draw puts the surface origin uniformly in the ``surface_low``/``surface_high`` box and rotates
        :data:`NOMINAL_SURFACE_ORIENTATION` about a uniformly random axis by an angle uniform in
        ``[0, surface_tilt_max_deg]`` (as :func:`teleassist.synthetic.pose_ndt_demonstrations` draws its frames).
        A draw is kept when

        1. the left arm reaches it (:meth:`set_frame_target`'s inverse kinematics from home, joints 0.05 rad
           inside their limits, gripper Jacobian condition number below 20), and
        2. :meth:`probe_reach` accepts it: the right arm reaches every probe pose of :func:`probe_reach_poses`
           (the paper script's path and the expert's envelope) and keeps clear of the left arm.

        Parameters
        ----------
        rng : numpy.random.Generator
            Seeded generator; the result depends only on it and the constructor's settings.
        max_tries : int, default=200
            Draw budget.

        Returns
        -------
        pose : ndarray of shape (7,)
            Position (m) and quaternion (w, x, y, z), ``w >= 0``, of the ``"surface"`` frame in the world.

        Raises
        ------
        RuntimeError
            If no draw is accepted (a box or a tilt out of reach).
        """
        model, data = self._pin_model, self._ik_data
        max_tilt = math.radians(self.surface_tilt_max_deg)
        nominal = quat.matrix_from_quaternion(NOMINAL_SURFACE_ORIENTATION, out=np.empty((3, 3)))
        for _ in range(max_tries):
            position = rng.uniform(self._box_low, self._box_high)
            axis = rng.standard_normal(3)
            tilt = rng.uniform(0.0, max_tilt)
            pose = np.empty(7)
            pose[:3] = position
            quat.quaternion_from_matrix(nominal @ pin.exp3(axis / np.linalg.norm(axis) * tilt), out=pose[3:])
            q, _, position_error, orientation_error = self._solve_arm_ik(
                self._surface_frame_id, _LEFT, pose, self.q_home.copy(), margin=_REACH_MARGIN)
            if not self._converged(position_error, orientation_error):
                continue
            pin.computeJointJacobians(model, data, q)
            J = pin.getFrameJacobian(model, data, self._surface_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, _LEFT]
            if np.linalg.cond(J) > 20.0:
                continue
            if self.probe_reach(pose, q[_LEFT]).success:
                return pose
        raise RuntimeError(
            f"no surface pose in the box {self._box_low} .. {self._box_high} tilted up to "
            f"{self.surface_tilt_max_deg} degrees was reachable by both arms after {max_tries} draws: "
            "move the box nearer the robot's home or lower surface_tilt_max_deg"
        )

    def probe_reach(self, surface_pose: np.ndarray, left_joints: np.ndarray | None = None) -> ReachReport:
        """Whether the right arm can put the probe at every pose of :func:`probe_reach_poses` for this surface
        (:func:`plug_reach_poses` for the plug task).

        The poses are solved in order by damped least-squares inverse kinematics of the right arm (the solver of
        :meth:`set_frame_target`), each from the previous solution, as the impedance controller moves through
        them (from home when that fails), with joints kept 0.05 rad inside their limits. A pose counts as reached
        when the solution is within 1 mm and 0.3 degree, its probe Jacobian condition number is below
        ``singular_condition``, the right arm's motors hold gravity (less the shoulder spring) within
        ``gravity_margin`` of their effort limits, and the centre lines of the two forearms, wrists and hands (the
        probe included) stay ``min_arm_clearance`` apart (:func:`arm_clearance`). The right elbow is kept at
        ``elbow_min`` or more, as the controller keeps it.

        Parameters
        ----------
        surface_pose : array-like of shape (7,)
            Surface frame in the world, position (m) and quaternion (w, x, y, z).
        left_joints : array-like of shape (7,), optional
            Left-arm configuration holding the surface (rad), for the clearance; by default solved by inverse
            kinematics from home.

        Returns
        -------
        report : ReachReport
        """
        m, model, data = self.model, self._pin_model, self._ik_data
        surface_pose = np.asarray(surface_pose, dtype=float)
        q = m.q_home.copy()
        if left_joints is None:
            q, _, _, _ = self._solve_arm_ik(self._surface_frame_id, _LEFT, surface_pose, q, margin=_REACH_MARGIN)
        else:
            q[_LEFT] = left_joints
        poses, labels = (plug_reach_poses if self.task == "plug" else probe_reach_poses)(surface_pose)
        worst_condition, worst_clearance = 0.0, math.inf
        start = q.copy()
        for pose, label in zip(poses, labels, strict=True):
            for q_start in (start, q):  # warm start, then from home (q keeps the home right arm)
                solution, _, position_error, orientation_error = self._solve_arm_ik(
                    self.tool_frame_id, _RIGHT, pose, q_start.copy(), margin=_REACH_MARGIN, max_iter=_REACH_MAX_ITER)
                if position_error <= _REACH_POSITION_TOLERANCE and orientation_error <= _REACH_ORIENTATION_TOLERANCE:
                    break
            else:
                return ReachReport(False, label, worst_condition, worst_clearance, "out of the right arm's reach")
            pin.computeJointJacobians(model, data, solution)
            J = pin.getFrameJacobian(model, data, self.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, _RIGHT]
            condition = float(np.linalg.cond(J))
            clearance = arm_clearance(m, data, solution)
            gravity = (pin.computeGeneralizedGravity(model, data, solution)
                       - shoulder_spring_torque(m, solution, np.empty(14)))[_RIGHT]  # what the motors hold
            worst_condition = max(worst_condition, condition)
            worst_clearance = min(worst_clearance, clearance)
            if condition > self.singular_condition:
                return ReachReport(False, label, worst_condition, worst_clearance, "near a singularity")
            if np.any(np.abs(gravity) > self.gravity_margin * m.effort_limit[_RIGHT]):
                return ReachReport(False, label, worst_condition, worst_clearance, "gravity beyond the motors' margin")
            if clearance < self.min_arm_clearance:
                return ReachReport(False, label, worst_condition, worst_clearance, "too close to the left arm")
            start = solution
        return ReachReport(True, "", worst_condition, worst_clearance, "")

    def _solve_arm_ik(
        self, frame_id: int, arm: slice, pose: np.ndarray, q: np.ndarray, *, margin: float = 0.0,
        max_iter: int | None = None,
    ) -> tuple[np.ndarray, int, float, float]:
        """:meth:`UrdfArm._solve_ik` of one frame on one arm, its joints ``margin`` (rad) inside their limits (the
        right arm's elbow at ``elbow_min`` or more)."""
        low, high = self.model.lower.copy(), self.model.upper.copy()
        if arm == _RIGHT:
            low[_RIGHT] = self._control_lower
        low[arm] += margin
        high[arm] -= margin
        rotation = quat.matrix_from_quaternion(pose[3:], out=np.empty((3, 3)))
        return self._solve_ik(frame_id, pose[:3], rotation, q, arm, low, high, max_iter)

    # -- control ---------------------------------------------------------------------------------------------
    def _before_tick(self, dt: float, controlled: bool) -> None:
        """The springs at this tick's configuration; under control, the left set point slews toward its goal."""
        for (a, b), index in zip(self._spring_coefficients, _SHOULDER_S1, strict=True):
            angle = float(self._q[index])
            self._passive[index] = a * math.cos(angle) + b * math.sin(angle)
        if controlled:
            left_set = self._posture_target[_LEFT]
            self._previous_left_set[:] = left_set
            step = self.left_max_speed * dt
            left_set += np.clip(self._left_goal - left_set, -step, step)

    def _undo(self, applied: str) -> StepReport:
        self._posture_target[_LEFT] = self._previous_left_set
        return super()._undo(applied)

    def _bound_acceleration(self, dt: float, minv: np.ndarray) -> tuple[bool, bool]:
        """Saturation in the null space (module notes): keep the right arm's joints within their bounds.

        ``self._qdd`` is modified in place. Each joint gets the acceleration interval that keeps its next
        velocity within ``[v_lo, v_hi]``,

        .. math::

            v_{hi} = \\min(\\rho v_{max}, \\sqrt{2 b (q_{max} - q)}), \\quad
            v_{lo} = \\max(-\\rho v_{max}, -\\sqrt{2 b (q - q_{min})}), \\quad
            \\ddot q \\in [(v_{lo} - \\dot q) / T, (v_{hi} - \\dot q) / T],

        (``rho = velocity_margin``, ``b = joint_braking``: a joint can always stop at its position limit by
        decelerating at ``b``; ``T = max(dt, velocity_time_constant)``: a joint over its bound returns to it in
        about ``T``, with torques that a one-tick correction would not get within the effort limits). While a
        joint leaves its interval, the one furthest out is fixed at its bound and the others are solved again for
        the task with the inertia-weighted damped inverse of their own columns,

        .. math::

            \\ddot q_F = a_{0,F} + M_{FF}^{-1} J_F^T \\Lambda_F (a - J_S \\ddot q_S - J_F a_{0,F}),

        so that a saturated joint is neither pushed through its bound by the task nor by the posture, and the
        remaining joints do what they can for the task (Flacco, De Luca and Khatib's saturation in the null
        space, at the acceleration level). Returns whether a velocity and whether a position bound acted.
        """
        m = self.model
        q, v, qdd = self._q[_RIGHT], self._v[_RIGHT], self._qdd[_RIGHT]
        v_max = self.velocity_margin * m.velocity_limit[_RIGHT]
        brake = 2.0 * self.joint_braking
        v_hi = np.minimum(v_max, np.sqrt(brake * np.maximum(m.upper[_RIGHT] - q, 0.0)))
        v_lo = np.maximum(-v_max, -np.sqrt(brake * np.maximum(q - self._control_lower, 0.0)))
        rate = 1.0 / max(dt, self.velocity_time_constant)  # in 1/s
        a_hi = (v_hi - v) * rate
        a_lo = (v_lo - v) * rate
        excess = np.maximum(qdd - a_hi, a_lo - qdd)
        if not np.any(excess > 0.0):
            return False, False
        accel, posture = self._task[1], self._a0[_RIGHT]
        inertia_matrix = pin.crba(self._plant_model, self._ik_data, self._q)[_RIGHT, _RIGHT]  # M + dt B
        free = np.ones(7, dtype=bool)
        velocity_bound = position_bound = False
        J = self._jacobian[:, _RIGHT]
        for _ in range(7):
            i = int(np.argmax(np.where(free, excess, -np.inf)))
            if excess[i] <= 0.0:
                break
            high = qdd[i] > a_hi[i]
            qdd[i] = a_hi[i] if high else a_lo[i]
            if (v_hi[i] < v_max[i]) if high else (v_lo[i] > -v_max[i]):
                position_bound = True
            else:
                velocity_bound = True
            free[i] = False
            if not free.any():
                break
            fixed = ~free
            J_free = J[:, free]
            minv_free = np.linalg.inv(inertia_matrix[np.ix_(free, free)])
            inertia = damped_task_inertia(J_free @ minv_free @ J_free.T, self.inertia_damping, out=np.empty((6, 6)))
            residual = accel - J[:, fixed] @ qdd[fixed] - J_free @ posture[free]
            qdd[free] = posture[free] + minv_free @ (J_free.T @ (inertia @ residual))
            excess = np.maximum(qdd - a_hi, a_lo - qdd)
        return velocity_bound, position_bound

    def _update_kinematics(self) -> None:
        """Every frame's placement (the surface's, the viewers'), the probe's Jacobian and placement."""
        model, data, probe = self._plant_model, self._data, self.tool_frame_id
        pin.computeJointJacobians(model, data, self._q)
        pin.updateFramePlacements(model, data)
        self._jacobian = pin.getFrameJacobian(model, data, probe, pin.LOCAL_WORLD_ALIGNED)
