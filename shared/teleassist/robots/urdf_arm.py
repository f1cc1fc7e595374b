"""A torque-controlled arm from any URDF, simulated with Pinocchio: :class:`UrdfArm` and the built-in arms :data:`ARMS`.

The tool follows the reference under a task-space impedance (the reference's unit-mass gains scaled by the damped
task inertia), with gravity compensation and a null-space posture toward home; the plant is ABA and semi-implicit
Euler. Equations, frames, limits, singularity handling and the built-ins: docs/design/urdf-arm.md.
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
from teleassist.robots.baxter import _apply_velocity_impulse, _scale_into_limits
from teleassist.robots.impedance import critically_damped_gains, damped_task_inertia, impedance_acceleration

__all__ = ["ARMS", "ArmSpec", "UrdfArm", "builtin_urdf_path"]

logger = logging.getLogger(__name__)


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
    ) -> None:
        self.model = model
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
        self._hold_position = np.empty(3)
        self._hold_rotation = np.empty((3, 3))
        self._hold_latched = False
        self._wrench = np.zeros(6)  # external wrench at the tool, world: force (N) then torque (N m)
        self._surface = np.empty(7)
        # Kinematics at the current state, refreshed after every change of q.
        self._jacobian = np.zeros((6, nv))  # tool, LOCAL_WORLD_ALIGNED
        self._position = np.empty(3)
        self._rotation = np.empty((3, 3))
        self._tool_velocity = np.empty(6)
        # Per-tick buffers.
        self._tau = np.zeros(nv)
        self._tau_plant = np.empty(nv)
        self._error = np.empty(6)
        self._accel = np.empty(6)
        self._force = np.empty(6)
        self._inertia = np.empty((6, 6))
        self._jjt = np.empty((6, 6))
        self._jminv = np.empty((6, nv))
        self._posture = np.empty(nv)
        self._qdd = np.empty(nv)
        self._reference_rotation = np.empty((3, 3))
        self.reset()
        home_pose = self.tool_pose()
        self.default_surface_pose = np.array([*(home_pose[:3] - [0.0, 0.0, 0.15]), 1.0, 0.0, 0.0, 0.0])
        self._surface[:] = self.default_surface_pose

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
        return cls(full, tool_frame, home, **kwargs)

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
        if hasattr(self, "default_surface_pose"):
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
        return _pose(self._position, self._rotation)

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
        np.matmul(self._jacobian, self._jacobian.T, out=self._jjt)
        eigenvalues, _, info = dsyevd(self._jjt, compute_v=0)
        if info != 0 or eigenvalues[0] <= 0.0:
            return math.inf
        return math.sqrt(eigenvalues[-1] / eigenvalues[0])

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
        self._hold_position[:] = self._position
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
            with np.errstate(all="ignore"):  # overflows end in a non-finite state, undone below
                report = self._step(dt, applied, reference_pose, stiffness, damping)
        except (FloatingPointError, np.linalg.LinAlgError, ValueError):
            return self._undo(applied)
        if not (np.isfinite(self._q).all() and np.isfinite(self._v).all() and np.isfinite(self._position).all()):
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
        condition = self.jacobian_condition()
        model, data, q, v, tau = self._plant_model, self._data, self._q, self._v, self._tau
        if applied == "free":
            tau[:] = pin.computeGeneralizedGravity(model, data, q)
            return self._integrate(dt, applied, condition, False)
        if applied == "hold":
            target_position, target_rotation = self._hold_position, self._hold_rotation
            K, D = self._hold_stiffness, self._hold_damping
        else:
            target_position = reference_pose[:3]
            target_rotation = _matrix(reference_pose[3:], out=self._reference_rotation)
            K = self._hold_stiffness if stiffness is None else stiffness
            D = self._hold_damping if damping is None else damping
        J, error = self._jacobian, self._error
        np.subtract(target_position, self._position, out=error[:3])
        error[3:] = pin.log3(target_rotation @ self._rotation.T)  # world rotation vector of q_ref * conj(q)
        accel = impedance_acceleration(error, self._tool_velocity, K, D, out=self._accel)
        minv = pin.computeMinverse(model, data, q)
        np.matmul(J, minv, out=self._jminv)
        damped_task_inertia(self._jminv @ J.T, self.inertia_damping, out=self._inertia)
        posture = self._posture  # a0 = k_p0 (q_home - q) - k_d0 v, in rad/s^2
        posture[:] = pin.difference(model, q, self.q_home)
        posture *= self.null_stiffness
        posture -= self.null_damping * v
        # qddot = a0 + M^-1 J^T Lambda (a - J a0), and tau = M qddot + C qdot + g by inverse dynamics.
        np.matmul(self._inertia, accel - J @ posture, out=self._force)
        qdd = self._qdd
        np.matmul(self._force, self._jminv, out=qdd)  # (M^-1 J^T f)^T = f^T J M^-1, M^-1 symmetric
        qdd += posture
        tau[:] = pin.rnea(model, data, q, v, qdd)
        tau += self.joint_damping * v  # the plant's viscous damping, compensated
        scaled = False
        if np.any(np.abs(tau) > self.effort_limit):
            # Scale the control torque M qddot as a whole (keeping the direction of qddot) into the limits on top
            # of the compensation C qdot + g + B qdot, instead of the plant's joint-by-joint clipping.
            compensation = pin.nonLinearEffects(model, data, q, v) + self.joint_damping * v
            control = tau - compensation
            scaled = _scale_into_limits(control, compensation, self.effort_limit)
            np.add(compensation, control, out=tau)
        return self._integrate(dt, applied, condition, scaled)

    def _integrate(self, dt: float, applied: str, condition: float, effort_scaled: bool) -> StepReport:
        """Effort limits, ABA, semi-implicit Euler, velocity limits, plastic stops at the position limits."""
        model, q, v, tau, tau_plant = self.model, self._q, self._v, self._tau, self._tau_plant
        effort_limited = effort_scaled or not bool(np.all(np.abs(tau) <= self.effort_limit))
        if effort_limited:
            np.clip(tau, -self.effort_limit, self.effort_limit, out=tau)
        np.multiply(self.joint_damping, v, out=tau_plant)
        np.subtract(tau, tau_plant, out=tau_plant)
        if self._wrench.any():
            tau_plant += self._jacobian.T @ self._wrench
        v += dt * pin.aba(self._plant_model, self._plant_data, q, v, tau_plant)
        velocity_limited = not bool(np.all(np.abs(v) <= self.velocity_limit))
        if velocity_limited:
            np.clip(v, -self.velocity_limit, self.velocity_limit, out=v)
        stopped = self._land_on_joint_limits(dt)
        if self._linear:
            q += dt * v
        else:
            q[:] = pin.integrate(model, q, dt * v)
        bq = self._bounded_q
        q[bq] = np.clip(q[bq], self.lower, self.upper)  # round-off only: the crossing joints landed on the limit
        if stopped is not None:
            minv, active = stopped
            _apply_velocity_impulse(v, minv, active, np.zeros(active.size))  # plastic: they stay there
        self._update_kinematics()
        return StepReport(
            mode=applied,
            effort_limited=effort_limited,
            joint_limited=stopped is not None,
            velocity_limited=velocity_limited,
            near_singular=condition > self.singular_condition,
            condition_number=condition,
        )

    def _land_on_joint_limits(self, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Joints whose step would leave their limits get the velocity that lands them there, by the impulse of
        least kinetic-energy change (Gauss's principle, as Baxter's plant); returns ``M^{-1}`` and their indices."""
        q, v, bv = self._q[self._bounded_q], self._v, self._bounded_v
        predicted = q + dt * v[bv]
        crossing = (predicted < self.lower) | (predicted > self.upper)
        if not crossing.any():
            return None
        minv = pin.computeMinverse(self.model, self._ik_data, self._q)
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
        pin.updateFramePlacements(model, data)
        placement = data.oMf[self.tool_frame_id]
        self._position[:] = placement.translation
        self._rotation[:] = placement.rotation
        self._jacobian[:] = pin.getFrameJacobian(model, data, self.tool_frame_id, pin.LOCAL_WORLD_ALIGNED)
        np.matmul(self._jacobian, self._v, out=self._tool_velocity)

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
