"""A torque-controlled arm from any URDF, simulated with Pinocchio: :class:`UrdfArm` and the built-in arms :data:`ARMS`.

The tool follows the reference under a task-space impedance (the reference's unit-mass gains scaled by the damped
task inertia), with gravity compensation and a null-space posture toward home; the plant is ABA and semi-implicit
Euler. Equations, frames, limits, singularity handling and the built-ins: docs/design/urdf-arm.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from os.path import isfile, join

import numpy as np
import pinocchio as pin
from numba import njit

from teleassist import _rotation_kernels as _rot
from teleassist.robots import MODES, FrameTargetResult, StepReport
from teleassist.robots.impedance import critically_damped_gains

__all__ = ["ARMS", "ArmSpec", "UrdfArm", "builtin_urdf_path", "load_model"]


@dataclass(frozen=True, slots=True)
class ArmSpec:
    """A built-in arm: which example-robot-data URDF, its tool frame, the joints locked away and the home.

    Attributes
    ----------
    robot : str
        Key of ``example_robot_data.robots_loader.ROBOTS``.
    tool_frame : str
        Frame the impedance acts on.
    locked_joints : tuple of str
        Joints removed from the model (fingers), locked at zero (clipped into their limits).
    home : tuple of float
        Home joint angles, one per velocity coordinate (rad; a continuous joint's angle from its neutral).
    """

    robot: str
    tool_frame: str
    locked_joints: tuple[str, ...]
    home: tuple[float, ...]


#: The tool Jacobian's condition number (the ``near_singular`` status) is computed every this many ticks (10 ms at
#: 1 kHz) and after every :meth:`UrdfArm.set_state`; the controller's damping does not depend on it.
CONDITION_EVERY = 10

#: The built-in arms; homes are well inside the limits and conditioned (docs/design/urdf-arm.md, the figures).
ARMS: dict[str, ArmSpec] = {
    "panda": ArmSpec("panda", "panda_hand_tcp", ("panda_finger_joint1", "panda_finger_joint2"),
                     (0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785)),
    "ur5": ArmSpec("ur5", "tool0", (), (0.0, -1.3, 1.6, -1.9, -1.57, 0.0)),
    "xarm7": ArmSpec("xarm7", "link_eef", (), (0.0, -0.4, 0.0, 1.0, 0.0, 1.4, 0.0)),
    "kinova": ArmSpec("kinova", "j2s6s200_end_effector", (), (0.0, 2.9, 1.3, -2.1, 1.4, 0.0)),
    "z1": ArmSpec("z1", "gripperStator", ("jointGripper",), (0.0, 1.3, -1.2, -0.3, 0.0, 0.0)),
    "bravo7": ArmSpec("bravo7_no_ee", "contact_point", (), (0.0, 2.9, 1.3, 0.0, 0.5, 0.0)),
}


def builtin_urdf_path(robot: str) -> str:
    """Path of the URDF that ``example_robot_data.load(robot)`` reads."""
    from example_robot_data.robots_loader import ROBOTS, getModelPath

    loader = ROBOTS[robot]
    subpath = join(loader.path, loader.urdf_subpath, loader.urdf_filename)
    return join(getModelPath(subpath), subpath)


def _rebase(model: pin.Model, base_frame: str) -> None:
    """Make ``base_frame`` (fixed to the universe) the world, in place: root placements and gravity move into it."""
    frame_id = _frame_id(model, base_frame, "base")
    data = model.createData()
    pin.framesForwardKinematics(model, data, pin.neutral(model))
    if model.frames[frame_id].parentJoint != 0:
        raise ValueError(f"base frame {base_frame!r} moves with a joint: choose a link fixed to the URDF's root")
    world2base = data.oMf[frame_id].inverse()
    for j in range(1, model.njoints):
        if model.parents[j] == 0:
            model.jointPlacements[j] = world2base * model.jointPlacements[j]
    for frame in model.frames:
        if frame.parentJoint == 0:
            frame.placement = world2base * frame.placement
    model.gravity.linear = world2base.rotation @ model.gravity.linear


def _frame_id(model: pin.Model, name: str, role: str) -> int:
    """Index of the frame ``name``, a link's first (the URDF gives a link and its joint the same name at times)."""
    for frame_type in (pin.BODY, pin.OP_FRAME, pin.FIXED_JOINT, pin.JOINT):
        if model.existFrame(name, frame_type):
            return model.getFrameId(name, frame_type)
    raise ValueError(f"unknown {role} frame {name!r}: expected one of the URDF's links or joints")


class UrdfArm:
    """A fixed-base arm from a URDF under a task-space impedance at its tool frame.

    Build it with :meth:`from_urdf` or :meth:`from_name`. The world is the URDF's root (or ``base_frame``).

    Parameters
    ----------
    model : pinocchio.Model
        The arm (fingers locked away); kept, never modified.
    tool_frame : str
        Frame the impedance acts on and :meth:`tool_pose` reports.
    home : array-like of shape (nv,), optional
        Home joint angles, in rad (m for a prismatic joint); the middle of the position limits by default.
    inertia_damping : float, default=0.01
        ``lambda`` of the damped least-squares task inertia (units of ``J M^{-1} J^T``).
    hold_frequency : float, default=10.0
        ``omega`` of the critically damped hold gains ``K = omega^2 I``, ``D = 2 omega I``, in rad/s.
    null_stiffness : float, default=25.0
        Posture acceleration gain toward home in the null space, in 1/s^2.
    null_damping : float, default=10.0
        In 1/s.
    singular_condition : float, default=40.0
        Tool Jacobian condition number above which a tick reports ``near_singular``.
    ik_damping : float, default=0.02
        Damping of the damped least-squares inverse kinematics (m and rad).
    ik_max_iter : int, default=300
        Iteration budget of the inverse kinematics.
    ik_position_tolerance, ik_orientation_tolerance : float, default=1e-4 and 1e-3
        Its convergence thresholds, in m and rad.
    urdf_path : str, optional
        The URDF ``model`` was read from (:meth:`from_urdf` sets it; the console draws its meshes).
    tool_joints : array-like of int, optional
        Velocity indices of the joints that move the tool (all by default); the others only follow the posture
        law, and the report's limit flags are the tool joints' (Baxter: the right arm's).
    """

    space = "pose"
    n_amb = 7
    n_tan = 6

    def __init__(
        self,
        model: pin.Model,
        tool_frame: str,
        home: np.ndarray | tuple[float, ...] | None = None,
        *,
        inertia_damping: float = 0.01,
        hold_frequency: float = 10.0,
        null_stiffness: float = 25.0,
        null_damping: float = 10.0,
        singular_condition: float = 40.0,
        ik_damping: float = 0.02,
        ik_max_iter: int = 300,
        ik_position_tolerance: float = 1e-4,
        ik_orientation_tolerance: float = 1e-3,
        urdf_path: str | None = None,
        tool_joints: np.ndarray | None = None,
    ) -> None:
        self.model = model
        self._pin_model = model
        self.urdf_path = urdf_path
        self.tool_frame = tool_frame
        self.inertia_damping = inertia_damping
        self.hold_frequency = hold_frequency
        self.null_stiffness = null_stiffness
        self.null_damping = null_damping
        self.singular_condition = singular_condition
        self.ik_damping = ik_damping
        self.ik_max_iter = ik_max_iter
        self.ik_position_tolerance = ik_position_tolerance
        self.ik_orientation_tolerance = ik_orientation_tolerance
        for name in ("inertia_damping", "hold_frequency", "singular_condition", "ik_damping",
                     "ik_position_tolerance", "ik_orientation_tolerance"):
            _check(name, getattr(self, name), 0.0, strict=True)
        for name in ("null_stiffness", "null_damping"):
            _check(name, getattr(self, name), 0.0, strict=False)
        if not (isinstance(ik_max_iter, int) and ik_max_iter >= 1):
            raise ValueError(f"ik_max_iter must be a positive integer, got {ik_max_iter!r}")
        self.tool_frame_id = _frame_id(model, tool_frame, "tool")
        nv = model.nv
        self._tool_v = np.arange(nv) if tool_joints is None else np.asarray(tool_joints, dtype=int)
        self._reported = np.zeros(nv, dtype=bool)
        self._reported[self._tool_v] = True
        # Bounded joints (one coordinate, finite limits): the plant stops them there. Continuous joints (cos, sin)
        # and the unbounded ones turn freely.
        bounded = [(model.joints[j].idx_q, model.joints[j].idx_v) for j in range(1, model.njoints)
                   if model.joints[j].nq == 1 and math.isfinite(model.lowerPositionLimit[model.joints[j].idx_q])
                   and math.isfinite(model.upperPositionLimit[model.joints[j].idx_q])]
        self._bounded = np.array(bounded, dtype=np.int64).reshape(-1, 2).T.copy()  # (2, n_bounded): q, v indices
        self._bounded_q, self._bounded_v = self._bounded
        self._limits = np.array([model.lowerPositionLimit[self._bounded_q], model.upperPositionLimit[self._bounded_q]])
        self.lower, self.upper = self._limits  # in rad (m), bounded joints only
        # Every per-joint vector the kernels use, one row each (numba's dispatch costs per argument).
        self._joint = np.zeros((11, nv))
        (self._q_delta, self._posture_stiffness, self._posture_damping, self._a0, self._qdd, self._ddq,
         self._tau_plant, self._passive, self.joint_damping, self.effort_limit, self.velocity_limit) = self._joint
        self.joint_damping[:] = model.damping  # viscous, in N m s/rad, applied by the plant
        self.effort_limit[:] = np.where(model.effortLimit > 0, model.effortLimit, np.inf)  # in N m; 0: none
        self.velocity_limit[:] = np.where(model.velocityLimit > 0, model.velocityLimit, np.inf)  # in rad/s
        if home is None:
            angles = np.zeros(nv)
            angles[self._bounded_v] = 0.5 * (self.lower + self.upper)
        else:
            angles = np.asarray(home, dtype=float).reshape(-1)
            if angles.shape != (nv,) or not np.all(np.isfinite(angles)):
                raise ValueError(f"home must be {nv} finite joint angles, got {home!r}")
        self.q_home = pin.integrate(model, pin.neutral(model), angles)
        if np.any(self.q_home[self._bounded_q] < self.lower) or np.any(self.q_home[self._bounded_q] > self.upper):
            raise ValueError(f"home {angles.tolist()} is outside the joint limits {self.lower} .. {self.upper}")
        self._linear = nv == model.nq  # q + dt v is the integration (no continuous joint)
        # The plant's viscous damping is implicit (semi-implicit Euler with damping explicit is unstable once
        # dt B > 2 M_ii, as on light wrists): (M + dt B) (v' - v) / dt = tau - h - B v, i.e. the dynamics of a
        # copy of the model whose armature holds dt B; the controller inverts the same dynamics
        # (docs/design/urdf-arm.md).
        self._plant_model = model.copy()
        self._plant_dt = 0.0
        self._data = self._plant_model.createData()  # controller, plant and kinematics
        # The tool placement, live views of the data's (updated by each kinematics call).
        self._tool_placement = self._data.oMf[self.tool_frame_id]
        self._tool_translation, self._tool_rotation = self._tool_placement.translation, self._tool_placement.rotation
        self._ik_data = model.createData()  # inverse kinematics, energies and the rare paths
        self._hold_stiffness, self._hold_damping = critically_damped_gains(hold_frequency, 6)
        # The posture law a0 = k_p (q_target - q) - k_d v, per joint (a joint-space PD for the non-tool joints).
        self._posture_target = self.q_home.copy()
        self._posture_stiffness[:] = null_stiffness  # in 1/s^2
        self._posture_damping[:] = null_damping  # in 1/s
        # self._passive: torques the plant adds and the controller knows (Baxter's springs), in N m; zero here.
        # State.
        self._q = self.q_home.copy()
        self._v = np.zeros(nv)
        self._previous_q = np.empty(model.nq)
        self._hold_pose = np.empty(7)
        self._hold_latched = False
        # Per-tick 6-vectors: the error e, the task acceleration a, a - J a0, the force f, the tool velocity J v
        # and the external wrench at the tool (world: force (N) then torque (N m)).
        self._task = np.zeros((7, 6))  # row 6: the condition number's countdown and last value (_task_acceleration)
        self._tool_velocity, self._wrench = self._task[4], self._task[5]
        self._surface = np.empty(7)
        # Kinematics at the current state, refreshed after every change of q.
        self._jacobian = np.zeros((6, nv))  # tool, LOCAL_WORLD_ALIGNED (the binding's array, replaced each tick)
        self._tau = np.zeros(nv)  # the commanded torque
        self._squares = np.zeros((3, 6, 6))  # J J^T's eigenvectors (1, kept between ticks) and scratch (0, 2)
        self._squares[1] = np.eye(6)
        self._jminv = np.empty((6, nv))  # scratch: J M^-1
        self._update_kinematics()
        #: Default pose of the ``"surface"`` frame: world-aligned, 0.15 m below the tool at home.
        self.default_surface_pose = np.array([*(self._tool_translation - [0.0, 0.0, 0.15]), 1.0, 0.0, 0.0, 0.0])
        self.reset()

    @classmethod
    def from_urdf(
        cls,
        path: str,
        tool_frame: str,
        base_frame: str | None = None,
        locked_joints: tuple[str, ...] | list[str] = (),
        home: np.ndarray | tuple[float, ...] | None = None,
        **kwargs: float,
    ) -> UrdfArm:
        """Build an arm from a URDF file.

        Parameters
        ----------
        path : str
            The URDF (meshes are not read).
        tool_frame : str
            Link or joint frame the impedance acts on.
        base_frame : str, optional
            A link fixed to the URDF's root that becomes the world (poses, gains and gravity are expressed in it).
        locked_joints : sequence of str
            Joints removed from the model (fingers), locked at zero clipped into their limits.
        home : array-like of shape (nv,), optional
            Home joint angles of the remaining joints, in rad (see :class:`UrdfArm`).
        **kwargs
            The controller's settings (:class:`UrdfArm`).
        """
        return cls(load_model(path, locked_joints, base_frame), tool_frame, home, urdf_path=path, **kwargs)

    @classmethod
    def from_name(cls, name: str, **kwargs: float) -> UrdfArm:
        """Build one of the built-in arms of :data:`ARMS` (``"panda"``, ``"ur5"``, ...)."""
        if name not in ARMS:
            raise ValueError(f"unknown arm {name!r}: expected one of {', '.join(map(repr, ARMS))}, or use from_urdf")
        spec = ARMS[name]
        return cls.from_urdf(builtin_urdf_path(spec.robot), spec.tool_frame, None, spec.locked_joints, spec.home,
                             **kwargs)

    # -- state -----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Return to home at rest, with no external wrench and the surface at its default pose."""
        self.set_state(self.q_home)
        self._wrench[:] = 0.0
        self._surface[:] = self.default_surface_pose

    def set_state(self, q: np.ndarray, v: np.ndarray | None = None) -> None:
        """Place the arm: ``q`` of shape (nq,) (clipped into the limits), ``v`` of shape (nv,) (zero if omitted)."""
        q = np.asarray(q, dtype=float)
        if q.shape != (self._pin_model.nq,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite array of shape ({self._pin_model.nq},), got shape {q.shape}")
        self._q[:] = pin.normalize(self._pin_model, q)
        self._q[self._bounded_q] = np.clip(self._q[self._bounded_q], self.lower, self.upper)
        self._v[:] = 0.0 if v is None else v
        self._hold_latched = False
        self._task[6, 0] = 0.0  # the next tick computes the condition number
        self._update_kinematics()

    def joint_positions(self) -> np.ndarray:
        """Configuration, shape (nq,) (a continuous joint as its (cos, sin))."""
        return self._q.copy()

    def joint_velocities(self) -> np.ndarray:
        """Joint velocities, shape (nv,), in rad/s."""
        return self._v.copy()

    def tool_pose(self) -> np.ndarray:
        """Tool pose in the world, shape (7,): position (m) then quaternion (w, x, y, z), ``w >= 0``."""
        return _pose(self._tool_translation, self._tool_rotation)

    def tool_velocity(self) -> np.ndarray:
        """Tool velocity, shape (6,): linear velocity of its origin (m/s) then angular velocity (rad/s), world."""
        return self._jacobian @ self._v

    def tool_jacobian(self) -> np.ndarray:
        """The tool's world-aligned Jacobian at the current state, shape (6, nv)."""
        return self._jacobian.copy()

    def apply_external_wrench(self, wrench: np.ndarray) -> None:
        """Set the external wrench at the tool origin, shape (6,): force (N) then torque (N m), world axes."""
        self._wrench[:] = wrench

    def commanded_effort(self) -> np.ndarray:
        """Joint torques commanded at the last tick, after clipping to the effort limits, shape (nv,), in N m."""
        return self._tau.copy()

    def gravity_torque(self) -> np.ndarray:
        """Generalised gravity ``g(q)`` at the current configuration, shape (nv,), in N m."""
        return pin.computeGeneralizedGravity(self._pin_model, self._ik_data, self._q).copy()

    def mass_matrix(self) -> np.ndarray:
        """Joint-space inertia ``M(q)`` at the current configuration, shape (nv, nv)."""
        return pin.crba(self._pin_model, self._ik_data, self._q).copy()

    def energy(self) -> float:
        """Kinetic plus potential energy at the current state (Pinocchio's own functions), in J."""
        kinetic = pin.computeKineticEnergy(self._pin_model, self._ik_data, self._q, self._v)
        return kinetic + pin.computePotentialEnergy(self._pin_model, self._ik_data, self._q)

    def jacobian_condition(self) -> float:
        """Condition number of the tool's 6 x nv world-aligned Jacobian, ``sqrt(eig_max / eig_min)`` of ``J J^T``."""
        return _condition(self._jacobian, self._squares)

    # -- task frames -----------------------------------------------------------------------------------------
    def frame_poses(self) -> dict[str, np.ndarray]:
        """The ``"surface"`` task frame, fixed in the world (set directly), shape (7,), q as (w, x, y, z)."""
        return {"surface": self._surface.copy()}

    def set_frame_target(self, name: str, pose: np.ndarray) -> FrameTargetResult:
        """Put the ``"surface"`` frame at ``pose`` (position in m, quaternion (w, x, y, z), normalised here)."""
        if name != "surface":
            raise KeyError(f"unknown task frame {name!r}: the arm's world carries 'surface'")
        pose = _checked_pose(pose)
        self._surface[:3] = pose[:3]
        self._surface[3:] = pose[3:] / np.linalg.norm(pose[3:])
        return FrameTargetResult(True)

    place_frame = set_frame_target

    def random_reachable_surface_pose(self, rng: np.random.Generator, max_tries: int = 100) -> np.ndarray:
        """A surface pose within 0.1 m and 15 degrees of the default, whose point 0.1 m along the normal the tool
        reaches (:meth:`place_tool`'s inverse kinematics, keeping the home orientation turned with the surface)."""
        home = self.tool_pose()
        for _ in range(max_tries):
            axis = rng.standard_normal(3)
            rotation = pin.exp3(axis / np.linalg.norm(axis) * rng.uniform(0.0, math.radians(15.0)))
            position = self.default_surface_pose[:3] + rng.uniform(-0.1, 0.1, 3)
            tool = position + rotation[:, 2] * 0.1
            _, _, position_error, orientation_error = self._solve_ik(
                self.tool_frame_id, tool, rotation @ _matrix(home[3:]), self.q_home.copy())
            if self._converged(position_error, orientation_error):
                return _pose(position, rotation)
        raise RuntimeError(f"no reachable surface pose in {max_tries} draws around {self.default_surface_pose}")

    def place_tool(self, pose: np.ndarray) -> FrameTargetResult:
        """Put the arm at once, at rest, with the tool at ``pose`` (damped least-squares IK from the current state).

        Parameters
        ----------
        pose : array-like of shape (7,)
            Tool position (m) and quaternion (w, x, y, z) in the world.

        Returns
        -------
        result : FrameTargetResult
            On failure nothing moves.
        """
        pose = _checked_pose(pose)
        q, n_iter, position_error, orientation_error = self._solve_ik(
            self.tool_frame_id, pose[:3], _matrix(pose[3:]), self._q.copy(), self._tool_v)
        if not self._converged(position_error, orientation_error):
            message = (f"inverse kinematics did not converge in {n_iter} iterations (remaining error "
                       f"{position_error:.4f} m, {orientation_error:.4f} rad): the pose is probably out of reach")
            return FrameTargetResult(False, position_error, orientation_error, n_iter, message)
        v = self._v.copy()
        v[self._tool_v] = 0.0
        self.set_state(q, v)
        return FrameTargetResult(True, position_error, orientation_error, n_iter)

    def _converged(self, position_error: float, orientation_error: float) -> bool:
        return position_error <= self.ik_position_tolerance and orientation_error <= self.ik_orientation_tolerance

    def _solve_ik(
        self,
        frame_id: int,
        position: np.ndarray,
        rotation: np.ndarray,
        q: np.ndarray,
        joints: np.ndarray | slice | None = None,
        low: np.ndarray | None = None,
        high: np.ndarray | None = None,
        max_iter: int | None = None,
    ) -> tuple[np.ndarray, int, float, float]:
        """Damped least-squares inverse kinematics of one frame, moving the velocity coordinates ``joints`` only.

        ``dq = J^T (J J^T + mu^2 I)^{-1} e`` from ``q`` (``e`` the world tangent error, ``mu = ik_damping``), steps
        capped at 0.2 rad, the configuration clipped into ``[low, high]`` (shape (nq,); the joint limits by
        default). Returns the configuration, the iterations used and the remaining position (m) and orientation
        (rad) errors. Uses ``self._ik_data`` only.
        """
        model, data = self._pin_model, self._ik_data
        joints = slice(None) if joints is None else joints
        if low is None:
            low, high = np.full(model.nq, -np.inf), np.full(model.nq, np.inf)
            low[self._bounded_q], high[self._bounded_q] = self.lower, self.upper
        np.clip(q, low, high, out=q)
        error, dq = np.empty(6), np.zeros(model.nv)
        max_iter = self.ik_max_iter if max_iter is None else max_iter
        position_error = orientation_error = math.inf
        n_iter = 0
        for n_iter in range(max_iter + 1):
            pin.computeJointJacobians(model, data, q)
            placement = pin.updateFramePlacement(model, data, frame_id)
            error[:3] = position - placement.translation
            error[3:] = pin.log3(rotation @ placement.rotation.T)
            position_error, orientation_error = float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:]))
            if self._converged(position_error, orientation_error) or n_iter == max_iter:
                break
            J = pin.getFrameJacobian(model, data, frame_id, pin.LOCAL_WORLD_ALIGNED)[:, joints]
            dq[joints] = J.T @ np.linalg.solve(J @ J.T + self.ik_damping**2 * np.eye(6), error)
            step = float(np.linalg.norm(dq))
            if step > 0.2:  # in rad: keeps the linearisation valid far from the target
                dq *= 0.2 / step
            q = np.clip(pin.integrate(model, q, dq), low, high)
        return q, n_iter, position_error, orientation_error

    # -- control ---------------------------------------------------------------------------------------------
    def hold(self) -> None:
        """Latch the current tool pose as the ``"hold"`` target (kept until a tick in another mode)."""
        self._hold_pose[:] = self.tool_pose()
        self._hold_latched = True

    def step(
        self,
        dt: float,
        reference_pose: np.ndarray | None = None,
        stiffness: np.ndarray | None = None,
        damping: np.ndarray | None = None,
        mode: str = "track",
    ) -> StepReport:
        """One tick: the controller at the current state, then the forward dynamics and semi-implicit Euler (inputs
        trusted).

        Parameters
        ----------
        dt : float
            Tick length, in s.
        reference_pose : ndarray of shape (7,) or None
            Tool target, position (m) and quaternion (w, x, y, z); ``None`` in ``"track"`` mode holds instead.
        stiffness : ndarray of shape (6, 6) or None
            ``K`` in 1/s^2, world frame, linear then angular; ``None`` uses the hold gains.
        damping : ndarray of shape (6, 6) or None
            ``D`` in 1/s, world frame; ``None`` uses the hold gains.
        mode : {"track", "hold", "free"}
            See :mod:`teleassist.robots`.

        Returns
        -------
        report : StepReport
            Limit flags of the tool joints. ``undone`` when the step failed numerically or gave a non-finite state:
            the arm is then back where it was, at rest.
        """
        if mode == "track" and reference_pose is not None:  # the common case, without a call
            self._hold_latched = False
            applied, target = "track", reference_pose
            K = self._hold_stiffness if stiffness is None else stiffness
            D = self._hold_damping if damping is None else damping
        else:
            applied = self._applied_mode(mode, reference_pose)
            target, K, D = self._hold_pose, self._hold_stiffness, self._hold_damping
        model, data, q, v = self._plant_model, self._data, self._q, self._v
        self._previous_q[:] = q
        if dt != self._plant_dt:
            self._set_dt(dt)
        self._before_tick(dt, True)
        try:
            minv = pin.computeMinverse(model, data, q)
            if not self._linear:
                self._q_delta[:] = pin.difference(model, q, self._posture_target)
            if applied == "free":
                return self._free(dt, minv)
            condition = _task_acceleration(self._jacobian, minv, self._tool_rotation, self._tool_translation, target,
                                           v, K, D, self._posture_target, q, self._linear, self.inertia_damping,
                                           self._joint, self._task, self._squares, self._jminv)
            velocity_bound, position_bound = self._bound_acceleration(dt, minv)
            rnea = pin.rnea(model, data, q, v, self._qdd)  # (M + dt B) qdd + C v + g
            flags = _plant(self._tau, False, rnea, v, self._jacobian, minv, dt, q, self._bounded, self._limits,
                           self._linear, self._joint, self._task, self._reported)
            if flags & (_OVER | _CROSSING | _NONFINITE) or not self._linear:
                return self._integrate(dt, applied, condition, minv, rnea, False, velocity_bound, position_bound,
                                       flags)
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            return self._undo(applied)
        self._update_kinematics()
        return StepReport(applied, flags & _EFFORT != 0, position_bound, flags & _VELOCITY != 0 or velocity_bound,
                          condition > self.singular_condition, condition)

    def step_torque(self, dt: float, tau: np.ndarray) -> StepReport:
        """Advance the plant alone under joint torques ``tau`` of shape (nv,) (N m; clipped to the effort limits)."""
        self._previous_q[:] = self._q
        if dt != self._plant_dt:
            self._set_dt(dt)
        self._before_tick(dt, False)
        self._tau[:] = tau
        self._qdd[:] = 0.0
        minv = pin.computeMinverse(self._plant_model, self._data, self._q)
        rnea = pin.rnea(self._plant_model, self._data, self._q, self._v, self._qdd)
        return self._integrate(dt, "torque", self.jacobian_condition(), minv, rnea, True)

    def _before_tick(self, dt: float, controlled: bool) -> None:
        """Update the passive torques and the posture targets for this tick (none here; Baxter's springs)."""

    def _bound_acceleration(self, dt: float, minv: np.ndarray) -> tuple[bool, bool]:
        """Bound the commanded ``self._qdd`` in place (none here; Baxter's saturation in the null space); returns
        whether a velocity and whether a position bound acted."""
        return False, False

    def _set_dt(self, dt: float) -> None:
        self._plant_model.armature = self._pin_model.armature + dt * self.joint_damping
        self._plant_dt = dt

    def _undo(self, applied: str) -> StepReport:
        self._q[:] = self._previous_q
        self._v[:] = 0.0
        self._tau[:] = 0.0
        self._update_kinematics()
        return StepReport(mode=applied, undone=True)

    def _free(self, dt: float, minv: np.ndarray) -> StepReport:
        """``"free"``: gravity only on the tool joints, the posture law on the others."""
        model, q, v, qdd = self._plant_model, self._q, self._v, self._qdd
        condition = self.jacobian_condition()
        _posture(self._posture_target, q, v, self._joint, self._linear)
        qdd[:] = self._a0
        qdd[self._tool_v] = 0.0
        rnea = pin.rnea(model, self._data, q, v, qdd)
        np.add(rnea, self.joint_damping * v - self._passive, out=self._tau)
        gravity = pin.computeGeneralizedGravity(model, self._ik_data, q)
        self._tau[self._tool_v] = (gravity - self._passive)[self._tool_v]
        return self._integrate(dt, "free", condition, minv, rnea, True)

    def _integrate(
        self,
        dt: float,
        applied: str,
        condition: float,
        minv: np.ndarray,
        rnea: np.ndarray,
        tau_given: bool,
        velocity_bound: bool = False,
        position_bound: bool = False,
        flags: int | None = None,
    ) -> StepReport:
        """Effort limits, the forward dynamics ``qdd + M^{-1} (tau_plant - rnea(q, v, qdd))`` (exact, from the
        controller's ``M^{-1}`` and inverse dynamics: no ABA), semi-implicit Euler, velocity limits, plastic stops
        at the position limits. ``tau_given``: ``self._tau`` holds the torque, else it is ``rnea + B v - passive``;
        ``flags``: :func:`_plant` ran already (:meth:`step`), these are its flags."""
        args = (rnea, self._v, self._jacobian, minv, dt, self._q, self._bounded, self._limits, self._linear,
                self._joint, self._task, self._reported)
        if flags is None:
            flags = _plant(self._tau, tau_given, *args)
        scaled = False
        if flags & _OVER:
            # Scale the control torque as a whole (keeping the direction of qdd) into the limits on top of the
            # compensation C v + g + B v - passive, instead of the plant's joint-by-joint clipping.
            compensation = (pin.nonLinearEffects(self._plant_model, self._ik_data, self._q, self._v)
                            + self.joint_damping * self._v - self._passive)
            control = (self._tau - compensation)[self._tool_v]
            scaled = _scale_into_limits(control, compensation[self._tool_v], self.effort_limit[self._tool_v])
            self._tau[self._tool_v] = compensation[self._tool_v] + control
            flags = _plant(self._tau, True, *args)
        if flags & _CROSSING or not self._linear:  # else _plant has moved q already
            stopped = self._land_on_joint_limits(dt) if flags & _CROSSING else None
            if self._linear:
                self._q += dt * self._v
            else:
                self._q[:] = pin.integrate(self._pin_model, self._q, dt * self._v)
            _clip_bounded(self._q, self._bounded_q, self.lower, self.upper)
            if stopped is not None:
                stopped_minv, active = stopped
                _apply_velocity_impulse(self._v, stopped_minv, active, np.zeros(active.size))  # plastic: they stay
                position_bound |= bool(self._reported[active].any())
                over = np.abs(self._v) > self.velocity_limit  # the reaction of the stop on the other joints
                if over.any():
                    np.clip(self._v, -self.velocity_limit, self.velocity_limit, out=self._v)
                    velocity_bound |= bool(self._reported[over].any())
            if not (np.isfinite(self._q).all() and np.isfinite(self._v).all()):
                return self._undo(applied)
        if flags & _NONFINITE:
            return self._undo(applied)
        self._update_kinematics()
        return StepReport(applied, bool(flags & _EFFORT) or scaled, position_bound,
                          bool(flags & _VELOCITY) or velocity_bound, condition > self.singular_condition, condition)

    def _land_on_joint_limits(self, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Joints whose step would leave their limits get the velocity that lands them there, by the impulse of
        least kinetic-energy change (Gauss's principle, :func:`_apply_velocity_impulse`), so that the coupled
        joints feel the reaction of the stop; returns ``M^{-1}`` and their indices. Merely zeroing their velocity
        is not momentum-consistent and can inject energy. Joints pushed over a limit by the impulse join them."""
        q, v, bv = self._q[self._bounded_q], self._v, self._bounded_v
        predicted = q + dt * v[bv]
        crossing = (predicted < self.lower) | (predicted > self.upper)
        if not crossing.any():
            return None
        minv = pin.computeMinverse(self._plant_model, self._ik_data, self._q)  # the plant's M + dt B
        limit = np.where(predicted < self.lower, self.lower, self.upper)
        for _ in range(bv.size):
            active = np.flatnonzero(crossing)
            _apply_velocity_impulse(v, minv, bv[active], (limit[active] - q[active]) / dt)
            predicted = q + dt * v[bv]
            newly = ((predicted < self.lower) | (predicted > self.upper)) & ~crossing
            if not newly.any():
                break
            limit = np.where(newly, np.where(predicted < self.lower, self.lower, self.upper), limit)
            crossing |= newly
        np.clip(v, -self.velocity_limit, self.velocity_limit, out=v)
        return minv, bv[np.flatnonzero(crossing)]

    def _update_kinematics(self) -> None:
        """The tool's Jacobian and placement at ``q`` (one Pinocchio call: the tool's chain only)."""
        self._jacobian = pin.computeFrameJacobian(self._plant_model, self._data, self._q, self.tool_frame_id,
                                                  pin.LOCAL_WORLD_ALIGNED)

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


def load_model(path: str, locked_joints: tuple[str, ...] | list[str] = (), base_frame: str | None = None) -> pin.Model:
    """The URDF's kinematic and dynamic model (meshes not read), ``locked_joints`` removed (locked at zero clipped
    into their limits) and ``base_frame`` made the world (:func:`_rebase`).

    Raises
    ------
    ValueError
        If the file does not parse as a URDF, or a locked joint is not in it.
    """
    if not isfile(path):
        raise ValueError(f"cannot read the URDF {path!r}: no such file")
    try:
        full = pin.buildModelFromUrdf(path)
    except (RuntimeError, ValueError, OSError) as error:
        raise ValueError(f"cannot read the URDF {path!r}: {error}") from error
    if locked_joints:
        unknown = [name for name in locked_joints if not full.existJointName(name)]
        if unknown:
            raise ValueError(f"unknown locked joints {unknown}: not in {path}")
        reference = np.clip(pin.neutral(full), full.lowerPositionLimit, full.upperPositionLimit)
        full = pin.buildReducedModel(full, [full.getJointId(name) for name in locked_joints], reference)
    if base_frame is not None:
        _rebase(full, base_frame)
    return full


def _check(name: str, value: object, low: float, *, strict: bool) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and (value > low if strict else value >= low)):
        kind = "a positive" if strict else "a non-negative"
        raise ValueError(f"{name} must be {kind} finite number, got {value!r}")


def _apply_velocity_impulse(v: np.ndarray, minv: np.ndarray, active: np.ndarray, wanted: np.ndarray) -> None:
    """Set ``v[active] = wanted`` by the impulse of least kinetic-energy change, in place.

    Gauss's principle, ``min (v' - v)^T M (v' - v)`` subject to ``v'_A = v_A^*``, gives

    .. math:: v' = v + M^{-1}_{:,A} (M^{-1}_{AA})^{-1} (v_A^* - v_A).
    """
    impulse = np.linalg.solve(minv[np.ix_(active, active)], wanted - v[active])
    v += minv[:, active] @ impulse
    v[active] = wanted  # exact, against round-off


def _scale_into_limits(control: np.ndarray, compensation: np.ndarray, limit: np.ndarray) -> bool:
    """Scale ``control`` in place by the largest ``alpha`` in [0, 1] with ``|compensation + alpha control| <= limit``.

    Joints whose compensation alone is beyond the limit are left out (nothing the control can do helps them; the
    plant clips them). Returns whether ``control`` was scaled down.
    """
    total = compensation + control
    if not np.any(np.abs(total) > limit):
        return False
    alpha = 1.0
    for c, h, bound in zip(control.tolist(), compensation.tolist(), limit.tolist(), strict=True):
        if abs(h + c) <= bound or abs(h) > bound:
            continue
        alpha = min(alpha, ((bound if c > 0.0 else -bound) - h) / c)  # in [0, 1): |h| <= bound < |h + c|
    control *= alpha
    return True


def _checked_pose(pose: np.ndarray) -> np.ndarray:
    pose = np.asarray(pose, dtype=float)
    if pose.shape != (7,) or not np.all(np.isfinite(pose)) or np.linalg.norm(pose[3:]) < 1e-9:
        raise ValueError(f"pose must be a finite (p, q) of shape (7,) with a non-zero quaternion, got {pose!r}")
    return pose


def _pose(position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
    """``(p, q)`` of shape (7,), q as (w, x, y, z) with ``w >= 0``, of a position and a rotation matrix."""
    x, y, z, w = pin.Quaternion(rotation).coeffs()
    sign = 1.0 if w >= 0.0 else -1.0
    return np.array([*position, sign * w, sign * x, sign * y, sign * z])


def _matrix(quaternion: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """Rotation matrix of a (w, x, y, z) quaternion (normalised here), Hamilton convention."""
    w, x, y, z = (float(c) for c in quaternion)
    out = np.empty((3, 3)) if out is None else out
    out[:] = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
    return out


# -- compiled per-tick kernels (numba, ``cache=True``): unchecked, every output preallocated by the caller ------
_EFFORT, _VELOCITY, _CROSSING, _OVER, _NONFINITE = 1, 2, 4, 8, 16  # the flags of :func:`_plant`


@njit(cache=True)
def _dot(a, b) -> float:
    """``a @ b`` of two 1-D arrays of any strides (numba's ``np.dot`` wants contiguous ones)."""
    acc = 0.0
    for k in range(a.size):
        acc += a[k] * b[k]
    return acc


@njit(cache=True)
def _condition(J: np.ndarray, squares: np.ndarray) -> float:
    """``sqrt(eig_max / eig_min)`` of ``S = J J^T``; inf when ``J`` loses rank.

    The eigenvalues come from cyclic Jacobi rotations on ``V^T S V``, ``V`` (``squares[1]``, orthogonal) the
    eigenvectors found at the previous call: between two ticks they barely turn, ``V^T S V`` is then nearly
    diagonal and Jacobi, quadratically convergent there, needs one or two sweeps (a 6x6 LAPACK ``syevd`` costs
    more than the rest of the controller). A sweep ends the loop once every off-diagonal ``|B_pq|`` is below
    ``1e-15 sqrt(B_pp B_qq)``, which gives each eigenvalue to about that relative accuracy (Demmel and Veselic,
    SIAM J. Matrix Anal. Appl. 13(4), 1992, doi:10.1137/0613074). ``squares[0]`` and ``squares[2]`` are scratch.
    """
    S, V, B = squares[0], squares[1], squares[2]
    for i in range(6):
        for j in range(6):
            S[i, j] = _dot(J[i], J[j])
    for i in range(6):  # B = S V, then V^T B into S's upper triangle, then B = V^T S V (symmetric)
        for j in range(6):
            B[i, j] = _dot(S[i], V[:, j])
    for i in range(6):
        for j in range(i, 6):
            S[i, j] = _dot(V[:, i], B[:, j])
    for i in range(6):
        for j in range(i, 6):
            B[i, j] = B[j, i] = S[i, j]
    for _ in range(30):
        rotated = False
        for p in range(5):
            for q in range(p + 1, 6):
                bpq = B[p, q]
                if abs(bpq) <= 1e-15 * math.sqrt(abs(B[p, p] * B[q, q])) or bpq == 0.0:
                    continue
                rotated = True
                theta = (B[q, q] - B[p, p]) / (2.0 * bpq)
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                sn = t * c
                for k in range(6):  # columns p, q of B, then rows
                    bkp, bkq = B[k, p], B[k, q]
                    B[k, p], B[k, q] = c * bkp - sn * bkq, sn * bkp + c * bkq
                for k in range(6):
                    bpk, bqk = B[p, k], B[q, k]
                    B[p, k], B[q, k] = c * bpk - sn * bqk, sn * bpk + c * bqk
                B[p, q] = B[q, p] = 0.0
                for k in range(6):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p], V[k, q] = c * vkp - sn * vkq, sn * vkp + c * vkq
        if not rotated:
            break
    low, high = B[0, 0], B[0, 0]
    for i in range(1, 6):
        low, high = min(low, B[i, i]), max(high, B[i, i])
    if not low > 0.0:
        return math.inf
    return math.sqrt(high / low)


@njit(cache=True)
def _posture(target, q, v, joint, linear) -> None:
    """``a0 = k_p (q_target - q) - k_d v`` per joint, into ``joint[3]`` (``joint`` the rows of
    :attr:`UrdfArm._joint`); ``joint[0]`` is ``q_target - q`` unless the configuration has continuous joints (then
    the caller's ``pin.difference``)."""
    q_delta, kp, kd, a0 = joint[0], joint[1], joint[2], joint[3]
    for k in range(v.size):
        if linear:
            q_delta[k] = target[k] - q[k]
        a0[k] = kp[k] * q_delta[k] - kd[k] * v[k]


@njit(cache=True)
def _task_acceleration(J, minv, R, p, target, v, K, D, posture_target, q, linear, lam, joint, task, squares,
                       jminv) -> float:
    """The commanded joint acceleration (docs/design/urdf-arm.md, eqs. 1-4), into ``qdd = joint[4]``; returns the
    tool Jacobian's condition number (:func:`_condition`), computed first on every :data:`CONDITION_EVERY`-th tick
    (``task[6] = (countdown, last value)``; it is only reported, nothing here depends on it). ``(R, p)`` is the tool
    placement.

    ``e = (p_ref - p, log(q_ref conj(q)))``, ``a = K e - D J v`` (``task[4] = J v``, ``task[1] = a``),
    ``a0 = k_p (q_target - q) - k_d v`` (:func:`_posture`, ``joint[3]``),
    ``f = (A^2 + lambda^2 I)^{-1} A (a - J a0)`` with ``A = J M^{-1} J^T`` (:func:`impedance.damped_task_inertia`),
    ``qdd = a0 + M^{-1} J^T f``. ``squares`` (3, 6, 6) and ``jminv`` (6, nv) are scratch.
    """
    countdown = task[6]
    countdown[0] -= 1.0
    if countdown[0] <= 0.0:
        countdown[1] = _condition(J, squares)
        countdown[0] = CONDITION_EVERY
    condition = countdown[1]
    n = J.shape[1]
    e, a, r, f, tool_velocity = task[0], task[1], task[2], task[3], task[4]
    a0, qdd = joint[3], joint[4]
    for i in range(6):
        tool_velocity[i] = _dot(J[i], v)
    for i in range(3):
        e[i] = target[i] - p[i]
    tw, tx, ty, tz = _rot.quaternion_of_matrix(R)
    norm = math.sqrt(target[3] ** 2 + target[4] ** 2 + target[5] ** 2 + target[6] ** 2)
    rw, rx, ry, rz = target[3] / norm, target[4] / norm, target[5] / norm, target[6] / norm
    # q_ref * conj(q_tool), Hamilton, (w, x, y, z); its rotation vector the short way round.
    w = rw * tw + rx * tx + ry * ty + rz * tz
    x = -rw * tx + rx * tw - ry * tz + rz * ty
    y = -rw * ty + rx * tz + ry * tw - rz * tx
    z = -rw * tz - rx * ty + ry * tx + rz * tw
    s = math.sqrt(x * x + y * y + z * z)
    scale = 2.0 / abs(w) if s < 1e-12 else 2.0 * math.atan2(s, abs(w)) / s
    if w < 0.0:
        scale = -scale
    e[3], e[4], e[5] = scale * x, scale * y, scale * z
    _posture(posture_target, q, v, joint, linear)
    for i in range(6):  # a, then r = a - J a0
        a[i] = _dot(K[i], e) - _dot(D[i], tool_velocity)
        r[i] = a[i] - _dot(J[i], a0)
        for k in range(n):
            jminv[i, k] = _dot(J[i], minv[:, k])
    A, A2 = squares[0], squares[2]
    for i in range(6):
        for j in range(6):
            A[i, j] = _dot(jminv[i], J[j])
    for i in range(6):
        for j in range(6):
            A2[i, j] = _dot(A[i], A[:, j]) + (lam * lam if i == j else 0.0)
    for i in range(6):
        f[i] = _dot(A[i], r)
    _cholesky_solve(A2, f)
    for k in range(n):
        qdd[k] = a0[k] + _dot(jminv[:, k], f)
    return condition


@njit(cache=True)
def _cholesky_solve(A, b):
    """Solve ``A x = b`` in place (``b`` becomes ``x``, ``A`` its Cholesky factor) for symmetric positive definite A."""
    n = A.shape[0]
    for j in range(n):
        d = A[j, j] - _dot(A[j, :j], A[j, :j])
        if not d > 0.0:  # also NaN
            raise FloatingPointError("damped task inertia: Cholesky failed, the inverse inertia is not finite")
        A[j, j] = math.sqrt(d)
        for i in range(j + 1, n):
            A[i, j] = (A[i, j] - _dot(A[i, :j], A[j, :j])) / A[j, j]
    for i in range(n):
        b[i] = (b[i] - _dot(A[i, :i], b[:i])) / A[i, i]
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for k in range(i + 1, n):
            acc -= A[k, i] * b[k]
        b[i] = acc / A[i, i]


@njit(cache=True)
def _plant(tau, tau_given, rnea, v, J, minv, dt, q, bounded, limits, linear, joint, task, reported) -> int:
    """The plant's tick after the controller's, as flags (``_EFFORT | _VELOCITY | _CROSSING | _NONFINITE``, the
    first two for the ``reported`` joints).

    Unless ``tau_given``, ``tau = rnea + B v - passive`` (the controller's torque; ``rnea = rnea(q, v, qdd)`` of the
    plant's model), and if a reported joint is then over its effort limit it returns ``_OVER`` at once, the state
    untouched (the caller scales the torque and comes back with it). Then ``tau`` is clipped into the limits, the
    forward dynamics is ``ddq = qdd + M^{-1} (tau - B v + passive + J^T w - rnea)`` (the plant's ``M^{-1}``: exactly
    ABA's result, since ``rnea - M qdd`` is ``C v + g``), ``v += dt ddq`` clipped into the velocity limits, and
    unless a bounded joint would cross a position limit or the configuration has continuous joints, ``q += dt v``.
    ``joint`` and ``task`` are the rows of :attr:`UrdfArm._joint` and :attr:`UrdfArm._task`.
    """
    qdd, ddq, tau_plant, passive, damping, limit, velocity_limit = (joint[4], joint[5], joint[6], joint[7], joint[8],
                                                                     joint[9], joint[10])
    wrench, bounded_q, bounded_v, lower, upper = task[5], bounded[0], bounded[1], limits[0], limits[1]
    flags = 0
    n = v.size
    if not tau_given:
        over = False
        for k in range(n):
            tau[k] = rnea[k] + damping[k] * v[k] - passive[k]
            if not math.isfinite(tau[k]):
                raise FloatingPointError("the commanded torque is not finite")
            over |= reported[k] and abs(tau[k]) > limit[k]
        if over:
            return _OVER
    for k in range(n):
        if not abs(tau[k]) <= limit[k]:
            if reported[k]:
                flags |= _EFFORT
            tau[k] = min(max(tau[k], -limit[k]), limit[k])
        tau_plant[k] = tau[k] - damping[k] * v[k] + passive[k] + _dot(J[:, k], wrench) - rnea[k]
    for k in range(n):
        ddq[k] = qdd[k] + _dot(minv[:, k], tau_plant)  # M^{-1} is symmetric
        v[k] += dt * ddq[k]
        if not abs(v[k]) <= velocity_limit[k]:
            if reported[k]:
                flags |= _VELOCITY
            v[k] = min(max(v[k], -velocity_limit[k]), velocity_limit[k])
    for i in range(bounded_q.size):
        predicted = q[bounded_q[i]] + dt * v[bounded_v[i]]
        if predicted < lower[i] or predicted > upper[i]:
            flags |= _CROSSING
    if linear and not flags & _CROSSING:
        for k in range(n):
            q[k] += dt * v[k]
        _clip_bounded(q, bounded_q, lower, upper)
    if not (np.isfinite(q).all() and np.isfinite(v).all()):
        flags |= _NONFINITE
    return flags


@njit(cache=True)
def _clip_bounded(q, bounded_q, lower, upper) -> None:
    """Bounded joints into their limits (round-off only: the crossing joints landed on their limits)."""
    for i in range(bounded_q.size):
        k = bounded_q[i]
        q[k] = min(max(q[k], lower[i]), upper[i])
