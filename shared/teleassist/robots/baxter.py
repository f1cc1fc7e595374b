"""The paper's two-armed Baxter mock-up (SSRR 2016, Sec. V), simulated with Pinocchio.

The right arm holds the NDT probe and tracks the fused reference under a task-space impedance; the left arm's
gripper carries the ``"surface"`` task frame and holds a joint target reached by inverse kinematics.

Model
-----
The URDF is the one ``example_robot_data.load("baxter")`` reads (nq = nv = 19: ``head_pan``, 7 joints per arm,
2 fingers per arm), built here as a kinematic/dynamic model only (``pin.buildModelFromUrdf``, about 10 ms instead of
the loader's seconds spent on meshes). The head and the four finger joints are locked at zero with
``pin.buildReducedModel``: 14 joints remain, ``left_s0 ... left_w2`` (indices 0-6) then ``right_s0 ... right_w2``
(7-13). ABA on the reduced model costs about 6 us against 8 to 9 us on the full one (measured here). The URDF's joint
damping (0.7 N m s/rad), position, velocity (1.5 to 4.0 rad/s) and effort (15 to 50 N m) limits are used as they are.

Two frames are added: ``"probe"``, fixed on ``right_gripper`` at ``probe_offset`` along its z axis (the tool), and
``"surface"``, fixed on ``left_gripper`` (identity placement), the task frame.

Home
----
The zero configuration is nearly singular (condition number of the 6x7 world-aligned gripper Jacobian 90.3, measured
here). The home used instead, arms mirrored (s0, e0, w0, w2 change sign),

    right = (0.7, -1.2, 0.0, 2.0, 0.0, 0.8, 0.0),  left = (-0.7, -1.2, 0.0, 2.0, 0.0, 0.8, 0.0)  # in rad

puts the probe about 0.57 m in front of the torso, 0.30 m to the right, pointing down, with condition numbers 9.7
(probe Jacobian) and 9.0 (gripper Jacobian) for each arm, and the gravity torque at ``s1`` at 28 of its 50 N m
(Baxter's real ``s1`` has a gravity-assist spring that this URDF does not model; a more stretched pose leaves
little effort for control).

Right-arm controller (``"track"`` and ``"hold"``)
--------------------------------------------------
With ``J`` the 6x7 ``LOCAL_WORLD_ALIGNED`` Jacobian of the probe (linear velocity of its origin, then the angular
velocity, both in world axes), ``M`` the arm's joint inertia, ``e`` the world tangent error (``p_ref - p`` and the
rotation vector of ``R_ref R^T``, i.e. of ``q_ref * conj(q)``) and ``a = K e - D J qdot``:

.. math::

    \\tau = J^T \\Lambda a + C(q, \\dot q) \\dot q + g(q) + B \\dot q + N^T M a_0, \\qquad
    a_0 = k_{p,0} (q_{home} - q) - k_{d,0} \\dot q, \\qquad
    N^T = I - J^T \\bar J^T, \\quad \\bar J = M^{-1} J^T \\Lambda,

so ``N^T M a_0 = M a_0 - J^T \\Lambda J a_0``: the posture acceleration acts only in the null space of the task
(dynamically consistent), and ``M^{-1}`` is needed only inside ``Lambda``. ``B qdot`` compensates the joint viscous
damping ``B`` (known to the controller), so that the probe behaves as the unit-mass double integrator the LQR gains
were computed for; without it the URDF's 0.7 N m s/rad on wrist inertias of 0.04 kg m^2 adds about 17 1/s of
damping and the 10 rad/s hold response is several times slower. The Coriolis and centrifugal torques
``C qdot`` (``pin.nonLinearEffects`` minus gravity) are compensated as well: up to 2.2 N m at half the velocity
limits (measured at home), against the wrists' 15 N m. ``Lambda`` is the damped least-squares
task inertia :func:`~teleassist.robots.impedance.damped_task_inertia` of ``J M^{-1} J^T`` with ``inertia_damping``.
At home the eigenvalues of ``J M^{-1} J^T`` are 0.088 to 0.26 (translation-dominated) and 12.6 to 24.6
(rotation-dominated), so the default ``lambda = 0.01`` changes the inertia by at most 1.3 % there, and bounds it by
``1 / (2 lambda) = 50`` where the arm loses a direction. The torques are clipped to the effort limits.

``"free"``: ``tau = g(q)`` on the right arm (plus the external wrench at the probe, ``J^T w``, as a hand would).

Left arm
--------
A gravity-compensated joint PD, ``tau = C qdot + g(q) + M (k_p (q_set - q) - k_d qdot)``, with ``q_set`` moving
toward the joint target at ``left_max_speed``; :meth:`Baxter.set_frame_target` sets the target by damped
least-squares inverse kinematics from the current configuration.

Plant
-----
Forward dynamics by ABA, ``qddot = aba(q, qdot, tau - b qdot + tau_ext)``, semi-implicit Euler; the velocity is
clipped to its limit, and a joint that would cross a position limit lands on it and stops there (a plastic,
momentum-consistent impulse: the other joints feel the reaction).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from os.path import join

import numpy as np
import pinocchio as pin
from scipy.linalg.lapack import dsyevd

from teleassist.robots import MODES, FrameTargetResult, StepReport
from teleassist.robots.impedance import critically_damped_gains, damped_task_inertia, impedance_acceleration

__all__ = ["ARM_JOINT_SUFFIXES", "Baxter", "BaxterModel", "baxter_urdf_path", "build_baxter_model"]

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
_MIRROR = np.array([-1.0, 1.0, -1.0, 1.0, -1.0, 1.0, -1.0])  # right -> left joint signs
_LEFT = slice(0, 7)
_RIGHT = slice(7, 14)
_FRAME_NAMES = ("surface",)


def baxter_urdf_path() -> str:
    """Path of the Baxter URDF shipped with ``example-robot-data`` (the file ``example_robot_data.load`` reads)."""
    from example_robot_data.robots_loader import BaxterLoader, getModelPath

    subpath = join(BaxterLoader.path, BaxterLoader.urdf_subpath, BaxterLoader.urdf_filename)
    return join(getModelPath(subpath), subpath)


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
    """

    model: pin.Model
    full_model: pin.Model
    full_index: np.ndarray
    joint_names: tuple[str, ...]
    probe_frame_id: int
    surface_frame_id: int
    probe_offset: float
    q_home: np.ndarray
    lower: np.ndarray
    upper: np.ndarray
    velocity_limit: np.ndarray
    effort_limit: np.ndarray
    joint_damping: np.ndarray


def build_baxter_model(probe_offset: float = 0.10) -> BaxterModel:
    """Build the reduced Baxter model with its probe and surface frames.

    Parameters
    ----------
    probe_offset : float, default=0.10
        Distance of the probe tip from the right gripper frame along the gripper's z axis, in m.

    Returns
    -------
    model : BaxterModel
    """
    if not (math.isfinite(probe_offset) and 0.0 <= probe_offset <= 0.5):
        raise ValueError(f"probe_offset must be in [0, 0.5] m, got {probe_offset!r}")
    full_model = pin.buildModelFromUrdf(baxter_urdf_path())
    locked = [full_model.getJointId(name) for name in _LOCKED_JOINTS]
    model = pin.buildReducedModel(full_model, locked, pin.neutral(full_model))

    joint_names = tuple(model.names[i] for i in range(1, model.njoints))
    expected = tuple(f"{side}_{s}" for side in ("left", "right") for s in ARM_JOINT_SUFFIXES)
    if joint_names != expected or model.nq != 14 or model.nv != 14:
        raise RuntimeError(f"unexpected Baxter joints {joint_names}: expected {expected} (URDF changed?)")
    full_index = np.array([full_model.joints[full_model.getJointId(n)].idx_q for n in joint_names])

    right_gripper = model.getFrameId("right_gripper")
    left_gripper = model.getFrameId("left_gripper")
    probe_placement = model.frames[right_gripper].placement * pin.SE3(np.eye(3), np.array([0.0, 0.0, probe_offset]))
    probe_frame_id = model.addFrame(
        pin.Frame("probe", model.frames[right_gripper].parentJoint, right_gripper, probe_placement, pin.OP_FRAME)
    )
    surface_frame_id = model.addFrame(
        pin.Frame(
            "surface",
            model.frames[left_gripper].parentJoint,
            left_gripper,
            model.frames[left_gripper].placement,
            pin.OP_FRAME,
        )
    )
    right_home = np.array(_RIGHT_HOME)
    q_home = np.concatenate([_MIRROR * right_home, right_home])
    return BaxterModel(
        model=model,
        full_model=full_model,
        full_index=full_index,
        joint_names=joint_names,
        probe_frame_id=probe_frame_id,
        surface_frame_id=surface_frame_id,
        probe_offset=probe_offset,
        q_home=q_home,
        lower=model.lowerPositionLimit.copy(),
        upper=model.upperPositionLimit.copy(),
        velocity_limit=model.velocityLimit.copy(),
        effort_limit=model.effortLimit.copy(),
        joint_damping=model.damping.copy(),
    )


class Baxter:
    """Two-armed Baxter: impedance-controlled probe on the right arm, surface frame on the left.

    Parameters
    ----------
    model : BaxterModel, optional
        Shared robot model; built with :func:`build_baxter_model` if omitted.
    inertia_damping : float, default=0.01
        ``lambda`` of the damped least-squares task inertia (units of ``J M^{-1} J^T``: 1/kg for translation,
        1/(kg m^2) for rotation); see the module notes for the figures behind the default.
    hold_frequency : float, default=10.0
        ``omega`` of the critically damped ``"hold"`` gains ``K = omega^2 I`` (1/s^2), ``D = 2 omega I`` (1/s),
        in rad/s. These also serve in ``"track"`` when no gains are given.
    null_stiffness : float, default=25.0
        ``k_p0`` of the null-space posture acceleration toward ``q_home``, in 1/s^2.
    null_damping : float, default=10.0
        ``k_d0``, in 1/s.
    left_stiffness : float, default=100.0
        Joint PD stiffness of the left arm (acceleration gain, scaled by its joint inertia), in 1/s^2.
    left_damping : float, default=20.0
        Joint PD damping of the left arm, in 1/s.
    left_max_speed : float, default=0.5
        Speed at which the left arm's set point moves toward its joint target, in rad/s.
    singular_condition : float, default=40.0
        Condition number of the probe Jacobian above which a tick reports ``near_singular``.
    ik_damping : float, default=0.02
        Damping of the damped least-squares inverse kinematics (m and rad: the 6x7 Jacobian's units).
    ik_max_iter : int, default=300
        Iteration budget of the inverse kinematics.
    ik_position_tolerance : float, default=1e-4
        Convergence threshold on the position error, in m.
    ik_orientation_tolerance : float, default=1e-3
        Convergence threshold on the orientation error, in rad.
    surface_low, surface_high : array-like of shape (3,), default=(0.5, -0.2, -0.3) and (0.75, 0.2, 0.1)
        World box, in m, where :meth:`random_reachable_surface_pose` places the surface origin: in front of the
        robot, between the arms, where the right arm can also put the probe 10 cm above it with the home
        orientation (pointing down; 99 of 100 draws, measured by inverse kinematics). The draws around the left
        arm's home reach down to about z = -0.16 m only.
    """

    space = "pose"
    n_amb = 7
    n_tan = 6

    def __init__(
        self,
        model: BaxterModel | None = None,
        *,
        inertia_damping: float = 0.01,
        hold_frequency: float = 10.0,
        null_stiffness: float = 25.0,
        null_damping: float = 10.0,
        left_stiffness: float = 100.0,
        left_damping: float = 20.0,
        left_max_speed: float = 0.5,
        singular_condition: float = 40.0,
        ik_damping: float = 0.02,
        ik_max_iter: int = 300,
        ik_position_tolerance: float = 1e-4,
        ik_orientation_tolerance: float = 1e-3,
        surface_low: tuple[float, float, float] | np.ndarray = (0.5, -0.2, -0.3),
        surface_high: tuple[float, float, float] | np.ndarray = (0.75, 0.2, 0.1),
    ) -> None:
        self.model = build_baxter_model() if model is None else model
        self.inertia_damping = inertia_damping
        self.hold_frequency = hold_frequency
        self.null_stiffness = null_stiffness
        self.null_damping = null_damping
        self.left_stiffness = left_stiffness
        self.left_damping = left_damping
        self.left_max_speed = left_max_speed
        self.singular_condition = singular_condition
        self.ik_damping = ik_damping
        self.ik_max_iter = ik_max_iter
        self.ik_position_tolerance = ik_position_tolerance
        self.ik_orientation_tolerance = ik_orientation_tolerance
        self.surface_low = surface_low
        self.surface_high = surface_high
        for name in (
            "inertia_damping",
            "hold_frequency",
            "left_max_speed",
            "singular_condition",
            "ik_damping",
            "ik_position_tolerance",
            "ik_orientation_tolerance",
        ):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("null_stiffness", "null_damping", "left_stiffness", "left_damping"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
        if not (isinstance(ik_max_iter, int) and ik_max_iter >= 1):
            raise ValueError(f"ik_max_iter must be a positive integer, got {ik_max_iter!r}")
        self._box_low = np.asarray(surface_low, dtype=float).reshape(-1)
        self._box_high = np.asarray(surface_high, dtype=float).reshape(-1)
        if self._box_low.shape != (3,) or self._box_high.shape != (3,) or not np.all(self._box_low < self._box_high):
            raise ValueError(
                f"surface_low and surface_high must be two (x, y, z) corners with low < high, "
                f"got {surface_low!r} and {surface_high!r}"
            )

        m = self.model
        self._pin_model = m.model
        self._data = m.model.createData()  # simulation and controller
        self._ik_data = m.model.createData()  # inverse kinematics and sampling, never touches the simulation
        self._hold_stiffness, self._hold_damping = critically_damped_gains(hold_frequency, 6)
        # State.
        self._q = np.empty(14)
        self._v = np.empty(14)
        self._left_goal = np.empty(7)  # joint target set by IK
        self._left_set = np.empty(7)  # set point slewing toward the goal
        self._hold_pose = np.empty(7)
        self._hold_rotation = np.empty((3, 3))
        self._hold_latched = False
        self._wrench = np.zeros(6)  # external wrench at the probe, world frame: force (N) then torque (N m)
        # Kinematics at the current state, refreshed after every change of q.
        self._jacobian = np.zeros((6, 7))  # probe, LOCAL_WORLD_ALIGNED, right-arm columns
        self._position = np.empty(3)
        self._rotation = np.empty((3, 3))
        self._tool_velocity = np.empty(6)
        # Per-tick buffers.
        self._tau = np.zeros(14)
        self._tau_plant = np.empty(14)
        self._error = np.empty(6)
        self._accel = np.empty(6)
        self._force = np.empty(6)
        self._inertia = np.empty((6, 6))
        self._jjt = np.empty((6, 6))
        self._posture = np.empty(7)
        self._reference_rotation = np.empty((3, 3))
        self.reset()

    # -- state -----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Return to ``q_home`` at rest, with no external wrench and the left arm holding its home."""
        self.set_state(self.model.q_home)
        self._wrench[:] = 0.0

    def set_state(self, q: np.ndarray, v: np.ndarray | None = None) -> None:
        """Place the robot (scripted scenes and tests); the left arm then holds its new configuration.

        Parameters
        ----------
        q : array-like of shape (14,)
            Joint positions (left arm then right arm), in rad; clipped into the position limits.
        v : array-like of shape (14,), optional
            Joint velocities, in rad/s; zero if omitted.
        """
        q = np.asarray(q, dtype=float)
        if q.shape != (14,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite array of shape (14,), got shape {q.shape}")
        np.clip(q, self.model.lower, self.model.upper, out=self._q)
        self._v[:] = 0.0 if v is None else v
        self._left_goal[:] = self._q[_LEFT]
        self._left_set[:] = self._q[_LEFT]
        self._hold_latched = False
        self._update_kinematics()

    def joint_positions(self) -> np.ndarray:
        """Joint positions, shape (14,), in rad: ``left_s0 ... left_w2, right_s0 ... right_w2``."""
        return self._q.copy()

    def joint_velocities(self) -> np.ndarray:
        """Joint velocities, shape (14,), in rad/s."""
        return self._v.copy()

    def full_configuration(self) -> np.ndarray:
        """The configuration of the URDF's 19-DOF model (head and fingers at zero), shape (19,), for viewers."""
        q_full = pin.neutral(self.model.full_model)
        q_full[self.model.full_index] = self._q
        return q_full

    def tool_pose(self) -> np.ndarray:
        """Probe pose in the world, shape (7,): position (m) then quaternion (w, x, y, z), ``w >= 0``."""
        pose = np.empty(7)
        pose[:3] = self._position
        _quaternion_from_matrix(self._rotation, out=pose[3:])
        return pose

    def tool_velocity(self) -> np.ndarray:
        """Probe velocity, shape (6,): linear velocity of its origin (m/s) then angular velocity (rad/s), world."""
        return self._tool_velocity.copy()

    def apply_external_wrench(self, wrench: np.ndarray) -> None:
        """Set the external wrench at the probe, kept until changed (a hand pushing the tool).

        Parameters
        ----------
        wrench : array-like of shape (6,)
            Force (N) then torque (N m), world axes, applied at the probe origin; enters as ``J^T w``.
        """
        self._wrench[:] = wrench

    def commanded_effort(self) -> np.ndarray:
        """Joint torques commanded at the last tick, after clipping to the effort limits, shape (14,), in N m."""
        return self._tau.copy()

    def gravity_torque(self) -> np.ndarray:
        """Generalised gravity ``g(q)`` at the current configuration, shape (14,), in N m."""
        return pin.computeGeneralizedGravity(self._pin_model, self._data, self._q).copy()

    def jacobian_condition(self) -> float:
        """Condition number of the probe's 6x7 world-aligned Jacobian at the current configuration.

        Computed as ``sqrt(eig_max / eig_min)`` of ``J J^T`` (symmetric eigenvalues through LAPACK, a third of the
        cost of an SVD from numpy); squaring loses nothing that matters below a condition number of about 1e6.
        """
        np.matmul(self._jacobian, self._jacobian.T, out=self._jjt)
        eigenvalues, _, info = dsyevd(self._jjt, compute_v=0)
        if info != 0 or eigenvalues[0] <= 0.0:
            return math.inf
        return math.sqrt(eigenvalues[-1] / eigenvalues[0])

    # -- task frames -----------------------------------------------------------------------------------------
    def frame_poses(self) -> dict[str, np.ndarray]:
        """The carried task frame, ``{"surface": (p, q)}``: the left gripper pose, shape (7,), q as (w, x, y, z)."""
        placement = self._data.oMf[self.model.surface_frame_id]
        pose = np.empty(7)
        pose[:3] = placement.translation
        _quaternion_from_matrix(placement.rotation, out=pose[3:])
        return {"surface": pose}

    def set_frame_target(self, name: str, pose: np.ndarray) -> FrameTargetResult:
        """Send the left arm to put the ``surface`` frame at ``pose``, by damped least-squares inverse kinematics.

        The iteration starts from the current configuration and only moves the left arm:

        .. math::

            \\Delta q = J^T (J J^T + \\mu^2 I)^{-1} e, \\qquad q \\leftarrow \\operatorname{clip}(q + \\Delta q)

        with ``J`` the surface frame's 6x7 world-aligned Jacobian, ``e`` the world tangent error (position, then
        the rotation vector of ``R_target R^T``), ``mu = ik_damping``, the step norm capped at 0.2 rad and
        ``q`` clipped into the joint limits. On success the joint target is replaced and the arm moves there
        under its PD at ``left_max_speed``; on failure the target is unchanged.

        Parameters
        ----------
        name : str
            ``"surface"``.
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
        if name not in _FRAME_NAMES:
            raise KeyError(f"unknown task frame {name!r}: Baxter carries {', '.join(_FRAME_NAMES)}")
        pose = np.asarray(pose, dtype=float)
        if pose.shape != (7,) or not np.all(np.isfinite(pose)) or np.linalg.norm(pose[3:]) < 1e-9:
            raise ValueError(f"pose must be a finite (p, q) of shape (7,) with a non-zero quaternion, got {pose!r}")
        target_rotation = _matrix_from_quaternion(pose[3:], out=np.empty((3, 3)))
        q, n_iter, position_error, orientation_error = self._solve_left_ik(pose[:3], target_rotation)
        if position_error <= self.ik_position_tolerance and orientation_error <= self.ik_orientation_tolerance:
            self._left_goal[:] = q[_LEFT]
            return FrameTargetResult(True, position_error, orientation_error, n_iter)
        message = (
            f"inverse kinematics did not converge in {n_iter} iterations (remaining error {position_error:.4f} m, "
            f"{orientation_error:.4f} rad): the pose is probably out of the left arm's reach or joint limits; "
            "choose a pose nearer the robot, e.g. from random_reachable_surface_pose"
        )
        logger.info("surface target rejected: %s", message)
        return FrameTargetResult(False, position_error, orientation_error, n_iter, message)

    def random_reachable_surface_pose(self, rng: np.random.Generator, max_tries: int = 1000) -> np.ndarray:
        """A random surface pose that the left arm can reach, in front of the robot.

        Draws left-arm configurations uniformly within 0.6 rad of home (clipped 0.05 rad inside the limits) and
        keeps the first whose surface frame lies in the ``surface_low``/``surface_high`` box with a gripper
        Jacobian condition number below 20: reachable by construction, and well conditioned for the IK.

        Parameters
        ----------
        rng : numpy.random.Generator
            Seeded generator.
        max_tries : int, default=1000
            Draw budget.

        Returns
        -------
        pose : ndarray of shape (7,)
            Position (m) and quaternion (w, x, y, z), ``w >= 0``.

        Raises
        ------
        RuntimeError
            If no draw falls in the box (a box out of reach).
        """
        m = self.model
        model, data = self._pin_model, self._ik_data
        q = m.q_home.copy()
        low = m.lower[_LEFT] + 0.05
        high = m.upper[_LEFT] - 0.05
        for _ in range(max_tries):
            q[_LEFT] = np.clip(m.q_home[_LEFT] + rng.uniform(-0.6, 0.6, 7), low, high)
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
            placement = data.oMf[m.surface_frame_id]
            p = placement.translation
            if np.any(p < self._box_low) or np.any(p > self._box_high):
                continue
            J = pin.getFrameJacobian(model, data, m.surface_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, _LEFT]
            if np.linalg.cond(J) > 20.0:
                continue
            pose = np.empty(7)
            pose[:3] = p
            _quaternion_from_matrix(placement.rotation, out=pose[3:])
            return pose
        raise RuntimeError(
            f"no reachable surface pose in the box {self._box_low} .. {self._box_high} after {max_tries} draws: "
            "move the box nearer the left arm's home"
        )

    def _solve_left_ik(self, position: np.ndarray, rotation: np.ndarray) -> tuple[np.ndarray, int, float, float]:
        m = self.model
        model, data = self._pin_model, self._ik_data
        q = self._q.copy()
        low, high = m.lower[_LEFT], m.upper[_LEFT]
        error = np.empty(6)
        mu2 = self.ik_damping**2
        position_error = orientation_error = math.inf
        n_iter = 0
        for n_iter in range(self.ik_max_iter + 1):
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
            placement = data.oMf[m.surface_frame_id]
            error[:3] = position - placement.translation
            error[3:] = pin.log3(rotation @ placement.rotation.T)
            position_error = float(np.linalg.norm(error[:3]))
            orientation_error = float(np.linalg.norm(error[3:]))
            if position_error <= self.ik_position_tolerance and orientation_error <= self.ik_orientation_tolerance:
                break
            if n_iter == self.ik_max_iter:
                break
            J = pin.getFrameJacobian(model, data, m.surface_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, _LEFT]
            JJt = J @ J.T
            JJt.flat[::7] += mu2
            dq = J.T @ np.linalg.solve(JJt, error)
            step = float(np.linalg.norm(dq))
            if step > 0.2:  # in rad: keeps the linearisation valid far from the target
                dq *= 0.2 / step
            q[_LEFT] = np.clip(q[_LEFT] + dq, low, high)
        return q, n_iter, position_error, orientation_error

    # -- control ---------------------------------------------------------------------------------------------
    def hold(self) -> None:
        """Latch the current probe pose as the ``"hold"`` target (kept until a tick in another mode)."""
        self._hold_pose[:3] = self._position
        self._hold_rotation[:] = self._rotation
        self._hold_latched = True

    def step(
        self,
        dt: float,
        reference_pose: np.ndarray | None = None,
        stiffness: np.ndarray | None = None,
        damping: np.ndarray | None = None,
        mode: str = "track",
    ) -> StepReport:
        """One 1-kHz tick: controllers at the current state, then ABA and semi-implicit Euler.

        Inputs are trusted (validate them where they enter, at message decode).

        Parameters
        ----------
        dt : float
            Tick length, in s.
        reference_pose : ndarray of shape (7,) or None
            Probe target, position (m) and quaternion (w, x, y, z); ``None`` in ``"track"`` mode holds instead.
        stiffness : ndarray of shape (6, 6) or None
            ``K`` in 1/s^2, world frame, linear then angular; ``None`` uses the hold gains.
        damping : ndarray of shape (6, 6) or None
            ``D`` in 1/s, world frame; ``None`` uses the hold gains.
        mode : {"track", "hold", "free"}
            See :mod:`teleassist.robots`.

        Returns
        -------
        report : StepReport
            Effort, joint-position and velocity limit flags of the right (tool) arm, whose status the service
            publishes, and the probe Jacobian's condition at the start of the tick. The left arm's limits are
            enforced the same way but not reported.
        """
        applied = self._applied_mode(mode, reference_pose)
        condition = self.jacobian_condition()
        model, data, tau = self._pin_model, self._data, self._tau
        q = self._q
        tau[:] = pin.nonLinearEffects(model, data, q, self._v)  # C(q, qdot) qdot + g(q), both arms
        if applied == "free":
            tau[_RIGHT] = pin.computeGeneralizedGravity(model, data, q)[_RIGHT]
        inertia_matrix = pin.crba(model, data, q)  # symmetric (the binding fills both triangles)
        if applied != "free":
            if applied == "hold":
                target_position, target_rotation = self._hold_pose[:3], self._hold_rotation
                K, D = self._hold_stiffness, self._hold_damping
            else:
                target_position = reference_pose[:3]
                target_rotation = _matrix_from_quaternion(reference_pose[3:], out=self._reference_rotation)
                K = self._hold_stiffness if stiffness is None else stiffness
                D = self._hold_damping if damping is None else damping
            self._right_impedance(target_position, target_rotation, K, D, inertia_matrix[_RIGHT, _RIGHT])
        self._left_pd(dt, inertia_matrix[_LEFT, _LEFT])
        return self._integrate(dt, applied, condition)

    def step_torque(self, dt: float, tau: np.ndarray) -> StepReport:
        """Advance the plant alone under given joint torques (no controller; for tests and custom controllers).

        Parameters
        ----------
        dt : float
            Tick length, in s.
        tau : array-like of shape (14,)
            Joint torques, in N m; clipped to the effort limits.

        Returns
        -------
        report : StepReport
            With ``mode="torque"``.
        """
        self._tau[:] = tau
        return self._integrate(dt, "torque", self.jacobian_condition())

    def _right_impedance(
        self,
        target_position: np.ndarray,
        target_rotation: np.ndarray,
        K: np.ndarray,
        D: np.ndarray,
        inertia_matrix: np.ndarray,
    ) -> None:
        """Add ``J^T Lambda (a - J a0) + M a0 + B qdot`` to the right-arm torques (the module's control law)."""
        model, data = self._pin_model, self._data
        q, v, J = self._q, self._v, self._jacobian
        error = self._error
        error[:3] = target_position - self._position
        error[3:] = pin.log3(target_rotation @ self._rotation.T)  # world rotation vector of q_ref * conj(q)
        impedance_acceleration(error, self._tool_velocity, K, D, out=self._accel)

        minv = pin.computeMinverse(model, data, q)[_RIGHT, _RIGHT]
        damped_task_inertia(J @ minv @ J.T, self.inertia_damping, out=self._inertia)
        posture = self._posture  # a0, in rad/s^2
        np.subtract(self.model.q_home[_RIGHT], q[_RIGHT], out=posture)
        posture *= self.null_stiffness
        posture -= self.null_damping * v[_RIGHT]

        # J^T Lambda (a - J a0) + M a0: the task wrench plus the posture torque projected by N^T.
        self._accel -= J @ posture
        np.matmul(self._inertia, self._accel, out=self._force)
        self._tau[_RIGHT] += J.T @ self._force + inertia_matrix @ posture + self.model.joint_damping[_RIGHT] * v[_RIGHT]

    def _left_pd(self, dt: float, inertia_matrix: np.ndarray) -> None:
        """Add ``M (k_p (q_set - q) - k_d qdot)`` to the left-arm torques, after slewing ``q_set`` to the goal."""
        step = self.left_max_speed * dt
        self._left_set += np.clip(self._left_goal - self._left_set, -step, step)
        q, v = self._q[_LEFT], self._v[_LEFT]
        accel = self.left_stiffness * (self._left_set - q) - self.left_damping * v
        self._tau[_LEFT] += inertia_matrix @ accel

    def _integrate(self, dt: float, applied: str, condition: float) -> StepReport:
        """Effort limits on ``self._tau``, ABA and semi-implicit Euler, the velocity and position limits, then the
        kinematics at the new state. The report's limit flags are the right (tool) arm's."""
        m = self.model
        q, v, tau_plant = self._q, self._v, self._tau_plant
        effort_limited = _clip_arms(self._tau, m.effort_limit)
        np.multiply(m.joint_damping, v, out=tau_plant)
        np.subtract(self._tau, tau_plant, out=tau_plant)
        if self._wrench.any():
            tau_plant[_RIGHT] += self._jacobian.T @ self._wrench
        ddq = pin.aba(self._pin_model, self._data, q, v, tau_plant)
        v += dt * ddq
        velocity_limited = _clip_arms(v, m.velocity_limit)
        stopped = self._land_on_joint_limits(dt)
        if stopped is not None:
            velocity_limited |= _clip_arms(v, m.velocity_limit)
        q += dt * v  # all joints revolute with bounded range: integrate(q, v dt) is the plain sum
        np.clip(q, m.lower, m.upper, out=q)  # round-off only: the joints that would cross landed on the limit
        if stopped is not None:
            minv, active = stopped
            _apply_velocity_impulse(v, minv, active, np.zeros(active.size))  # plastic: they stay there
            velocity_limited |= _clip_arms(v, m.velocity_limit)
        joint_limited = stopped is not None and bool(np.any(stopped[1] >= _RIGHT.start))
        self._update_kinematics()
        return StepReport(
            mode=applied,
            effort_limited=effort_limited,
            joint_limited=joint_limited,
            velocity_limited=velocity_limited,
            near_singular=condition > self.singular_condition,
            condition_number=condition,
        )

    def _land_on_joint_limits(self, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Plastic stop at the position limits, momentum-consistent.

        The joints ``A`` whose step ``q + dt v`` would leave the limits get the velocity ``v_A* = (limit_A - q_A)
        / dt`` that lands them on the limit (and zero after the step, in :meth:`_integrate`), through the impulse
        of Gauss's principle (:func:`_apply_velocity_impulse`), so that the coupled joints feel the reaction of the
        stop. Merely zeroing ``v_A`` is not momentum-consistent and can inject energy: it made the arm flail
        against its limits after an out-of-reach target. Joints pushed over a limit by the impulse join ``A``.

        Returns
        -------
        stopped : tuple of (ndarray of shape (14, 14), ndarray of shape (n_active,)) or None
            ``M^{-1}`` and the indices ``A``, or None when no joint reaches a limit.
        """
        m = self.model
        q, v = self._q, self._v
        predicted = q + dt * v
        crossing = (predicted < m.lower) | (predicted > m.upper)
        if not crossing.any():
            return None
        minv = pin.computeMinverse(self._pin_model, self._data, q)
        limit = np.where(predicted < m.lower, m.lower, m.upper)
        for _ in range(14):
            active = np.flatnonzero(crossing)
            _apply_velocity_impulse(v, minv, active, (limit[active] - q[active]) / dt)
            predicted = q + dt * v
            newly = ((predicted < m.lower) | (predicted > m.upper)) & ~crossing
            if not newly.any():
                break
            limit = np.where(newly, np.where(predicted < m.lower, m.lower, m.upper), limit)
            crossing |= newly
        return minv, np.flatnonzero(crossing)

    def _update_kinematics(self) -> None:
        model, data, m = self._pin_model, self._data, self.model
        pin.computeJointJacobians(model, data, self._q)
        pin.updateFramePlacements(model, data)
        placement = data.oMf[m.probe_frame_id]
        self._position[:] = placement.translation
        self._rotation[:] = placement.rotation
        self._jacobian[:] = pin.getFrameJacobian(model, data, m.probe_frame_id, pin.LOCAL_WORLD_ALIGNED)[:, _RIGHT]
        np.matmul(self._jacobian, self._v[_RIGHT], out=self._tool_velocity)

    def _applied_mode(self, mode: str, reference_pose: np.ndarray | None) -> str:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}: expected one of {', '.join(map(repr, MODES))}")
        if mode == "track" and reference_pose is None:
            mode = "hold"
        if mode == "hold":
            if not self._hold_latched:
                self.hold()
        else:
            self._hold_latched = False
        return mode


def _apply_velocity_impulse(v: np.ndarray, minv: np.ndarray, active: np.ndarray, wanted: np.ndarray) -> None:
    """Set ``v[active] = wanted`` by the impulse of least kinetic-energy change, in place.

    Gauss's principle, ``min (v' - v)^T M (v' - v)`` subject to ``v'_A = v_A^*``, gives

    .. math:: v' = v + M^{-1}_{:,A} (M^{-1}_{AA})^{-1} (v_A^* - v_A).
    """
    impulse = np.linalg.solve(minv[np.ix_(active, active)], wanted - v[active])
    v += minv[:, active] @ impulse
    v[active] = wanted  # exact, against round-off


def _clip_arms(values: np.ndarray, bound: np.ndarray) -> bool:
    """Clip ``values`` (14,) into ``[-bound, bound]`` in place; return whether a right-arm entry was clipped."""
    if not np.any(np.abs(values) > bound):
        return False
    right_clipped = bool(np.any(np.abs(values[_RIGHT]) > bound[_RIGHT]))
    np.clip(values, -bound, bound, out=values)
    return right_clipped


def _matrix_from_quaternion(quaternion: np.ndarray, out: np.ndarray) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised here), Hamilton convention, into ``out`` (3, 3)."""
    w, x, y, z = quaternion
    s = 2.0 / (w * w + x * x + y * y + z * z)
    out[0, 0] = 1.0 - s * (y * y + z * z)
    out[0, 1] = s * (x * y - w * z)
    out[0, 2] = s * (x * z + w * y)
    out[1, 0] = s * (x * y + w * z)
    out[1, 1] = 1.0 - s * (x * x + z * z)
    out[1, 2] = s * (y * z - w * x)
    out[2, 0] = s * (x * z - w * y)
    out[2, 1] = s * (y * z + w * x)
    out[2, 2] = 1.0 - s * (x * x + y * y)
    return out


def _quaternion_from_matrix(rotation: np.ndarray, out: np.ndarray) -> np.ndarray:
    """(w, x, y, z) unit quaternion of a rotation matrix, with ``w >= 0``, into ``out`` (4,).

    Shepperd's method: take the square root of the largest of ``1 + trace`` and ``1 + 2 R_ii - trace`` (all equal
    to four times a squared component), so that the division that gives the other components is well conditioned.
    """
    r = rotation
    trace = r[0, 0] + r[1, 1] + r[2, 2]
    i = int(np.argmax((trace, r[0, 0], r[1, 1], r[2, 2])))
    if i == 0:
        s = 2.0 * math.sqrt(1.0 + trace)  # s = 4 w
        out[0] = 0.25 * s
        out[1] = (r[2, 1] - r[1, 2]) / s
        out[2] = (r[0, 2] - r[2, 0]) / s
        out[3] = (r[1, 0] - r[0, 1]) / s
    elif i == 1:
        s = 2.0 * math.sqrt(1.0 + 2.0 * r[0, 0] - trace)  # s = 4 x
        out[0] = (r[2, 1] - r[1, 2]) / s
        out[1] = 0.25 * s
        out[2] = (r[0, 1] + r[1, 0]) / s
        out[3] = (r[0, 2] + r[2, 0]) / s
    elif i == 2:
        s = 2.0 * math.sqrt(1.0 + 2.0 * r[1, 1] - trace)  # s = 4 y
        out[0] = (r[0, 2] - r[2, 0]) / s
        out[1] = (r[0, 1] + r[1, 0]) / s
        out[2] = 0.25 * s
        out[3] = (r[1, 2] + r[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(1.0 + 2.0 * r[2, 2] - trace)  # s = 4 z
        out[0] = (r[1, 0] - r[0, 1]) / s
        out[1] = (r[0, 2] + r[2, 0]) / s
        out[2] = (r[1, 2] + r[2, 1]) / s
        out[3] = 0.25 * s
    out /= math.sqrt(float(out @ out))
    if out[0] < 0.0:
        out *= -1.0
    return out
