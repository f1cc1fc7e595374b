"""A torque-controlled arm from any URDF, simulated with Pinocchio: :class:`UrdfArm` and the built-in arms :data:`ARMS`.

The tool follows the reference under a task-space impedance (the reference's unit-mass gains scaled by the damped
task inertia), with gravity compensation and a null-space posture toward home; the plant is ABA and semi-implicit
Euler. Equations, frames, limits, singularity handling and the built-ins: docs/design/urdf-arm.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from os.path import join

import numpy as np
import pinocchio as pin
from numba import njit

from teleassist import _rotation_kernels as _rot
from teleassist.robots import MODES, FrameTargetResult, StepReport
from teleassist.robots.baxter import _apply_velocity_impulse, _scale_into_limits
from teleassist.robots.impedance import critically_damped_gains

__all__ = ["ARMS", "ArmSpec", "UrdfArm", "builtin_urdf_path"]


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
        Damping of the inverse kinematics of :meth:`place_tool` (m and rad).
    urdf_path : str, optional
        The URDF ``model`` was read from (:meth:`from_urdf` sets it; the console draws its meshes).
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
        urdf_path: str | None = None,
    ) -> None:
        self.model = model
        self.urdf_path = urdf_path
        self.tool_frame = tool_frame
        self.inertia_damping = inertia_damping
        self.hold_frequency = hold_frequency
        self.null_stiffness = null_stiffness
        self.null_damping = null_damping
        self.singular_condition = singular_condition
        self.ik_damping = ik_damping
        for name in ("inertia_damping", "hold_frequency", "singular_condition", "ik_damping"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive finite number, got {value!r}")
        for name in ("null_stiffness", "null_damping"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a non-negative finite number, got {value!r}")
        self.tool_frame_id = _frame_id(model, tool_frame, "tool")
        nv = model.nv
        # Bounded joints (one coordinate, finite limits): the plant stops them there. Continuous joints (cos, sin)
        # and the unbounded ones turn freely.
        bounded = [(model.joints[j].idx_q, model.joints[j].idx_v) for j in range(1, model.njoints)
                   if model.joints[j].nq == 1 and math.isfinite(model.lowerPositionLimit[model.joints[j].idx_q])
                   and math.isfinite(model.upperPositionLimit[model.joints[j].idx_q])]
        self._bounded_q = np.array([b[0] for b in bounded], dtype=int)
        self._bounded_v = np.array([b[1] for b in bounded], dtype=int)
        self.lower = model.lowerPositionLimit[self._bounded_q].copy()  # in rad (m), bounded joints only
        self.upper = model.upperPositionLimit[self._bounded_q].copy()
        self.velocity_limit = np.where(model.velocityLimit > 0, model.velocityLimit, np.inf)  # in rad/s; 0: none
        self.effort_limit = np.where(model.effortLimit > 0, model.effortLimit, np.inf)  # in N m
        self.joint_damping = model.damping.copy()  # viscous, in N m s/rad, applied by the plant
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
        self._data = model.createData()  # controller and kinematics
        # The plant's viscous damping is implicit (semi-implicit Euler with damping explicit is unstable once
        # dt B > 2 M_ii, as on light wrists): (M + dt B) (v' - v) / dt = tau - h - B v, i.e. ABA on a copy of the
        # model whose armature holds dt B; the controller inverts the same dynamics (docs/design/urdf-arm.md).
        self._plant_model = model.copy()
        self._plant_dt = 0.0
        self._plant_data = self._plant_model.createData()  # forward dynamics
        self._ik_data = model.createData()
        self._hold_stiffness, self._hold_damping = critically_damped_gains(hold_frequency, 6)
        # State.
        self._q = self.q_home.copy()
        self._v = np.zeros(nv)
        self._previous_q = np.empty(model.nq)
        self._hold_pose = np.empty(7)
        self._hold_latched = False
        self._wrench = np.zeros(6)  # external wrench at the tool, world: force (N) then torque (N m)
        self._surface = np.empty(7)
        # Kinematics at the current state, refreshed after every change of q.
        self._jacobian = np.zeros((6, nv))  # tool, LOCAL_WORLD_ALIGNED (the binding's array, replaced each tick)
        self._placement = np.eye(4)  # tool2world, homogeneous
        self._tool_velocity = np.empty(6)
        # Per-tick buffers.
        self._tau = np.zeros(nv)
        self._tau_plant = np.empty(nv)
        self._jjt = np.empty((6, 6))
        self._jminv = np.empty((6, nv))
        self._square = np.empty((2, 6, 6))
        self._vectors = np.empty((3, 6))
        self._q_delta = np.empty(nv)
        self._qdd = np.empty(nv)
        self._update_kinematics()
        #: Default pose of the ``"surface"`` frame: world-aligned, 0.15 m below the tool at home.
        self.default_surface_pose = np.array([*(self._placement[:3, 3] - [0.0, 0.0, 0.15]), 1.0, 0.0, 0.0, 0.0])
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
        full = pin.buildModelFromUrdf(path)
        if locked_joints:
            unknown = [name for name in locked_joints if not full.existJointName(name)]
            if unknown:
                raise ValueError(f"unknown locked joints {unknown}: not in {path}")
            reference = np.clip(pin.neutral(full), full.lowerPositionLimit, full.upperPositionLimit)
            full = pin.buildReducedModel(full, [full.getJointId(name) for name in locked_joints], reference)
        if base_frame is not None:
            _rebase(full, base_frame)
        return cls(full, tool_frame, home, urdf_path=path, **kwargs)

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
        if q.shape != (self.model.nq,) or not np.all(np.isfinite(q)):
            raise ValueError(f"q must be a finite array of shape ({self.model.nq},), got shape {q.shape}")
        self._q[:] = pin.normalize(self.model, q)
        self._q[self._bounded_q] = np.clip(self._q[self._bounded_q], self.lower, self.upper)
        self._v[:] = 0.0 if v is None else v
        self._hold_latched = False
        self._update_kinematics()

    def joint_positions(self) -> np.ndarray:
        """Configuration, shape (nq,) (a continuous joint as its (cos, sin))."""
        return self._q.copy()

    def joint_velocities(self) -> np.ndarray:
        """Joint velocities, shape (nv,), in rad/s."""
        return self._v.copy()

    def tool_pose(self) -> np.ndarray:
        """Tool pose in the world, shape (7,): position (m) then quaternion (w, x, y, z), ``w >= 0``."""
        return _pose(self._placement[:3, 3], self._placement[:3, :3])

    def tool_velocity(self) -> np.ndarray:
        """Tool velocity, shape (6,): linear velocity of its origin (m/s) then angular velocity (rad/s), world."""
        return self._tool_velocity.copy()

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
        return pin.computeGeneralizedGravity(self.model, self._ik_data, self._q).copy()

    def mass_matrix(self) -> np.ndarray:
        """Joint-space inertia ``M(q)`` at the current configuration, shape (nv, nv)."""
        return pin.crba(self.model, self._ik_data, self._q).copy()

    def energy(self) -> float:
        """Kinetic plus potential energy at the current state (Pinocchio's own functions), in J."""
        kinetic = pin.computeKineticEnergy(self.model, self._ik_data, self._q, self._v)
        return kinetic + pin.computePotentialEnergy(self.model, self._ik_data, self._q)

    def jacobian_condition(self) -> float:
        """Condition number of the tool's 6 x nv world-aligned Jacobian, ``sqrt(eig_max / eig_min)`` of ``J J^T``."""
        return _condition(self._jacobian, self._jjt)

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
                tool, rotation @ _matrix(home[3:]), self.q_home.copy())
            if position_error <= 1e-4 and orientation_error <= 1e-3:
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
        q, n_iter, position_error, orientation_error = self._solve_ik(pose[:3], _matrix(pose[3:]), self._q.copy())
        if position_error > 1e-4 or orientation_error > 1e-3:
            message = (f"inverse kinematics did not converge in {n_iter} iterations (remaining error "
                       f"{position_error:.4f} m, {orientation_error:.4f} rad): the pose is probably out of reach")
            return FrameTargetResult(False, position_error, orientation_error, n_iter, message)
        self.set_state(q)
        return FrameTargetResult(True, position_error, orientation_error, n_iter)

    def _solve_ik(
        self, position: np.ndarray, rotation: np.ndarray, q: np.ndarray, max_iter: int = 300
    ) -> tuple[np.ndarray, int, float, float]:
        """``dq = J^T (J J^T + mu^2 I)^{-1} e`` from ``q``, steps capped at 0.2 rad, bounded joints clipped."""
        model, data = self.model, self._ik_data
        error = np.empty(6)
        position_error = orientation_error = math.inf
        n_iter = 0
        for n_iter in range(max_iter + 1):
            pin.computeJointJacobians(model, data, q)
            pin.updateFramePlacements(model, data)
            placement = data.oMf[self.tool_frame_id]
            error[:3] = position - placement.translation
            error[3:] = pin.log3(rotation @ placement.rotation.T)
            position_error, orientation_error = float(np.linalg.norm(error[:3])), float(np.linalg.norm(error[3:]))
            if (position_error <= 1e-4 and orientation_error <= 1e-3) or n_iter == max_iter:
                break
            J = pin.getFrameJacobian(model, data, self.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
            dq = J.T @ np.linalg.solve(J @ J.T + self.ik_damping**2 * np.eye(6), error)
            step = float(np.linalg.norm(dq))
            if step > 0.2:
                dq *= 0.2 / step
            q = pin.integrate(model, q, dq)
            q[self._bounded_q] = np.clip(q[self._bounded_q], self.lower, self.upper)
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
        """One tick: the controller at the current state, then ABA and semi-implicit Euler (inputs trusted).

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
            ``undone`` when the step failed numerically or gave a non-finite state: the arm is then back where it
            was, at rest.
        """
        applied = self._applied_mode(mode, reference_pose)
        self._previous_q[:] = self._q
        if dt != self._plant_dt:
            self._set_dt(dt)
        try:
            report = self._step(dt, applied, reference_pose, stiffness, damping)
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            return self._undo(applied)
        if not self._finite:
            return self._undo(applied)
        return report

    def step_torque(self, dt: float, tau: np.ndarray) -> StepReport:
        """Advance the plant alone under joint torques ``tau`` of shape (nv,) (N m; clipped to the effort limits)."""
        self._tau[:] = tau
        if dt != self._plant_dt:
            self._set_dt(dt)
        return self._integrate(dt, "torque", self.jacobian_condition(), False)

    def _set_dt(self, dt: float) -> None:
        self._plant_model.armature = self.model.armature + dt * self.joint_damping
        self._plant_dt = dt

    def _undo(self, applied: str) -> StepReport:
        self._q[:] = self._previous_q
        self._v[:] = 0.0
        self._tau[:] = 0.0
        self._update_kinematics()
        return StepReport(mode=applied, undone=True)

    def _step(
        self,
        dt: float,
        applied: str,
        reference_pose: np.ndarray | None,
        stiffness: np.ndarray | None,
        damping: np.ndarray | None,
    ) -> StepReport:
        model, data, q, v, tau = self._plant_model, self._data, self._q, self._v, self._tau
        if applied == "free":
            tau[:] = pin.computeGeneralizedGravity(model, data, q)
            return self._integrate(dt, applied, self.jacobian_condition(), False)
        if applied == "hold":
            target, K, D = self._hold_pose, self._hold_stiffness, self._hold_damping
        else:
            target = reference_pose
            K = self._hold_stiffness if stiffness is None else stiffness
            D = self._hold_damping if damping is None else damping
        minv = pin.computeMinverse(model, data, q)
        if self._linear:
            np.subtract(self.q_home, q, out=self._q_delta)
        else:
            self._q_delta[:] = pin.difference(model, q, self.q_home)
        qdd = self._qdd
        condition = _task_acceleration(self._jacobian, minv, self._placement, target, self._tool_velocity, K, D,
                                       self._q_delta, v, self.null_stiffness, self.null_damping,
                                       self.inertia_damping, self._jjt, self._jminv, self._square, self._vectors,
                                       qdd)
        scaled = False
        if _add_damping(pin.rnea(model, data, q, v, qdd), self.joint_damping, v, self.effort_limit, tau):
            # Scale the control torque M qddot as a whole (keeping the direction of qddot) into the limits on top
            # of the compensation C qdot + g + B qdot, instead of the plant's joint-by-joint clipping.
            compensation = pin.nonLinearEffects(model, data, q, v) + self.joint_damping * v
            control = tau - compensation
            scaled = _scale_into_limits(control, compensation, self.effort_limit)
            np.add(compensation, control, out=tau)
        return self._integrate(dt, applied, condition, scaled)

    def _integrate(self, dt: float, applied: str, condition: float, effort_scaled: bool) -> StepReport:
        """Effort limits, ABA, semi-implicit Euler, velocity limits, plastic stops at the position limits."""
        model, q, v = self.model, self._q, self._v
        effort_limited = _plant_torque(self._tau, self.effort_limit, self.joint_damping, v, self._jacobian,
                                       self._wrench, self._tau_plant) or effort_scaled
        ddq = pin.aba(self._plant_model, self._plant_data, q, v, self._tau_plant)
        velocity_limited, crossing = _advance(v, ddq, dt, self.velocity_limit, q, self._bounded_q, self._bounded_v,
                                              self.lower, self.upper, self._linear)
        stopped = None
        if crossing or not self._linear:  # else _advance has moved q already
            stopped = self._land_on_joint_limits(dt) if crossing else None
            if self._linear:
                q += dt * v
            else:
                q[:] = pin.integrate(model, q, dt * v)
            _clip_bounded(q, self._bounded_q, self.lower, self.upper)
        if stopped is not None:
            minv, active = stopped
            _apply_velocity_impulse(v, minv, active, np.zeros(active.size))  # plastic: they stay there
        self._update_kinematics()
        return StepReport(applied, effort_limited, stopped is not None, velocity_limited,
                          condition > self.singular_condition, condition)

    def _land_on_joint_limits(self, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Joints whose step would leave their limits get the velocity that lands them there, by the impulse of
        least kinetic-energy change (Gauss's principle, as Baxter's plant); returns ``M^{-1}`` and their indices."""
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
        return minv, bv[np.flatnonzero(crossing)]

    def _update_kinematics(self) -> None:
        model, data = self.model, self._data
        pin.computeJointJacobians(model, data, self._q)
        self._placement[:] = pin.updateFramePlacement(model, data, self.tool_frame_id).homogeneous
        self._jacobian = pin.getFrameJacobian(model, data, self.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
        self._finite = _tool_velocity(self._jacobian, self._v, self._tool_velocity, self._q, self._placement)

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
@njit(cache=True)
def _dot(a, b) -> float:
    """``a @ b`` of two 1-D arrays of any strides (numba's ``np.dot`` wants contiguous ones)."""
    acc = 0.0
    for k in range(a.size):
        acc += a[k] * b[k]
    return acc


@njit(cache=True)
def _condition(J: np.ndarray, jjt: np.ndarray) -> float:
    """``sqrt(eig_max / eig_min)`` of ``J J^T`` (``jjt`` is scratch, (6, 6)); inf when ``J`` loses rank."""
    for i in range(6):
        for j in range(6):
            jjt[i, j] = _dot(J[i], J[j])
    eigenvalues = np.linalg.eigvalsh(jjt)
    if not eigenvalues[0] > 0.0:
        return math.inf
    return math.sqrt(eigenvalues[-1] / eigenvalues[0])


@njit(cache=True)
def _task_acceleration(J, minv, placement, target, tool_velocity, K, D, q_delta, v, kp, kd, lam, jjt, jminv, square,
                       vectors, qdd) -> float:
    """The commanded joint acceleration (docs/design/urdf-arm.md, eqs. 1-4), into ``qdd`` (nv,); returns the tool
    Jacobian's condition number (:func:`_condition`, ``jjt`` its scratch), computed first.

    ``e = (p_ref - p, log(q_ref conj(q)))``, ``a = K e - D J v``, ``a0 = k_p0 (q_home - q) - k_d0 v``,
    ``f = (A^2 + lambda^2 I)^{-1} A (a - J a0)`` with ``A = J M^{-1} J^T`` (:func:`impedance.damped_task_inertia`),
    ``qdd = a0 + M^{-1} J^T f``. ``jminv`` (6, nv), ``square`` (2, 6, 6) and ``vectors`` (3, 6) are scratch.
    """
    condition = _condition(J, jjt)
    n = J.shape[1]
    e, r, f = vectors[0], vectors[1], vectors[2]
    for i in range(3):
        e[i] = target[i] - placement[i, 3]
    tw, tx, ty, tz = _rot.quaternion_of_matrix(placement)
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
    for i in range(6):  # r: the task acceleration a, then a - J a0
        r[i] = _dot(K[i], e) - _dot(D[i], tool_velocity)
    for k in range(n):
        qdd[k] = kp * q_delta[k] - kd * v[k]  # a0
    for i in range(6):
        r[i] -= _dot(J[i], qdd)
        for k in range(n):
            jminv[i, k] = _dot(J[i], minv[:, k])
    A, A2 = square[0], square[1]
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
        qdd[k] += _dot(jminv[:, k], f)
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
def _add_damping(tau_id, damping, v, limit, tau) -> bool:
    """``tau = tau_id + B v`` (the plant's damping compensated); whether a joint is over its effort limit."""
    over = False
    for k in range(tau.size):
        tau[k] = tau_id[k] + damping[k] * v[k]
        if not math.isfinite(tau[k]):
            raise FloatingPointError("the commanded torque is not finite")
        over |= abs(tau[k]) > limit[k]
    return over


@njit(cache=True)
def _plant_torque(tau, limit, damping, v, J, wrench, tau_plant) -> bool:
    """Clip ``tau`` into the effort limits; ``tau_plant = tau - B v + J^T w``. Whether a torque was clipped."""
    clipped = False
    for k in range(tau.size):
        if not abs(tau[k]) <= limit[k]:
            clipped = True
            tau[k] = min(max(tau[k], -limit[k]), limit[k])
        tau_plant[k] = tau[k] - damping[k] * v[k] + _dot(J[:, k], wrench)
    return clipped


@njit(cache=True)
def _advance(v, ddq, dt, limit, q, bounded_q, bounded_v, lower, upper, linear):
    """``v += dt ddq``, clipped into the velocity limits; then, unless a bounded joint would cross a position limit
    or the configuration has continuous joints, ``q += dt v``. Returns whether clipped, and whether crossing."""
    clipped = False
    for k in range(v.size):
        v[k] += dt * ddq[k]
        if not abs(v[k]) <= limit[k]:
            clipped = True
            v[k] = min(max(v[k], -limit[k]), limit[k])
    crossing = False
    for i in range(bounded_q.size):
        predicted = q[bounded_q[i]] + dt * v[bounded_v[i]]
        crossing |= predicted < lower[i] or predicted > upper[i]
    if linear and not crossing:
        q += dt * v
        _clip_bounded(q, bounded_q, lower, upper)
    return clipped, crossing


@njit(cache=True)
def _clip_bounded(q, bounded_q, lower, upper) -> None:
    """Bounded joints into their limits (round-off only: the crossing joints landed on their limits)."""
    for i in range(bounded_q.size):
        k = bounded_q[i]
        q[k] = min(max(q[k], lower[i]), upper[i])


@njit(cache=True)
def _tool_velocity(J, v, out, q, placement) -> bool:
    """``out = J v``; whether the state (``q``, ``v``, the placement and ``J``) is finite."""
    for i in range(6):
        out[i] = _dot(J[i], v)
    finite = np.isfinite(q).all() and np.isfinite(v).all() and np.isfinite(out).all()
    return bool(finite and np.isfinite(placement).all())
