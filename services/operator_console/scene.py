"""The console's 3D view: a viser scene drawn from the newest ``ArmState`` / ``TaskFrames`` / command / reference.

:class:`PlanarScene` (the plane and three probes) or :class:`PoseScene` (the arm's meshes, frames and axes), chosen
by the robot's registry entry or the arm's state space, redrawn at ``rate_hz`` by :class:`SceneUpdater`; see
docs/design/console-scene.md.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import viser

from teleassist.robots import ROBOT_NAMES
from teleassist.robots.registry import REGISTRY
from teleassist_services.operator_console.teleop import SceneView

__all__ = ["ROBOTS", "PlanarScene", "PoseScene", "SceneUpdater", "urdf_visual_model"]

logger = logging.getLogger("teleassist.operator_console.scene")

#: Values of the console's ``--robot`` option: ``auto`` or a robot of the registry.
ROBOTS = ("auto", *ROBOT_NAMES)

ARM_COLOR = (255, 140, 0)
COMMAND_COLOR = (40, 110, 255)
REFERENCE_COLOR = (30, 170, 70)
TWIN_COLOR = (170, 70, 210)  # the twin of the arm (--twin): where the assistance takes the tool now
SURFACE_COLOR = (90, 90, 110)
IDENTITY = (1.0, 0.0, 0.0, 0.0)
_Y_QUARTER = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)  # rotates z onto x


#: A node is moved only when its pose changed by more than this (m, and the quaternion's components), so that a
#: robot at rest (whose simulated state still jitters by micrometres) sends nothing and costs the page no frames.
POSITION_STEP = 2e-4  # in m
ORIENTATION_STEP = 5e-4  # in quaternion components, about 0.06 deg
JOINT_STEP = 2e-4  # in rad


def _about_z(angle: float) -> np.ndarray:
    return np.array([math.cos(angle / 2), 0.0, 0.0, math.sin(angle / 2)])


def _add_lights(server: viser.ViserServer, prefix: str) -> None:
    """Soft light from everywhere: the view has no environment map (see ``web._start_viser``)."""
    server.scene.add_light_hemisphere(f"{prefix}/sky", sky_color=(255, 255, 255), ground_color=(150, 150, 160),
                                      intensity=1.6)
    server.scene.add_light_ambient(f"{prefix}/ambient", intensity=0.6)


def _place(handle, position: np.ndarray, wxyz: np.ndarray) -> None:
    """Move ``handle`` to ``(position, wxyz)`` unless it is already there (within the steps above)."""
    position = np.asarray(position, dtype=float)
    wxyz = np.asarray(wxyz, dtype=float)
    if np.dot(wxyz, handle.wxyz) < 0.0:
        wxyz = -wxyz  # the same rotation; compare like with like
    if np.max(np.abs(position - handle.position)) > POSITION_STEP:
        handle.position = position
    if np.max(np.abs(wxyz - handle.wxyz)) > ORIENTATION_STEP:
        handle.wxyz = wxyz


class PlanarScene:
    """The planar probe task, in the plane z = 0 (docs/design/console-scene.md)."""

    kind = "planar"
    probe_length = 0.16  # in m
    probe_radius = 0.018  # in m

    def __init__(self, server: viser.ViserServer) -> None:
        self.server = server
        scene = server.scene
        server.initial_camera.position = (0.0, -0.62, 1.05)
        server.initial_camera.look_at = (0.0, 0.04, 0.0)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        _add_lights(server, "/planar/lights")
        scene.add_grid("/planar/grid", width=1.4, height=1.4, cell_size=0.1, section_size=0.5, plane="xy")
        scene.add_frame("/planar/world", axes_length=0.08, axes_radius=0.004)
        self.surface = scene.add_frame("/planar/surface", show_axes=True, axes_length=0.1, axes_radius=0.005,
                                       visible=False)
        scene.add_box("/planar/surface/wall", color=SURFACE_COLOR, dimensions=(1.4, 0.012, 0.05),
                      position=(0.0, -0.006, 0.025))
        scene.add_label("/planar/surface/label", "surface", position=(0.0, -0.03, 0.06))
        self.probes = {
            "arm": self._probe("arm", ARM_COLOR, None, self.probe_radius, 0.0),
            # The command and the reference: thinner, on top of the arm's body, so that all three stay visible
            # when they coincide.
            "command": self._probe("command", COMMAND_COLOR, 0.7, 0.45 * self.probe_radius, 2.2 * self.probe_radius),
            "reference": self._probe("reference", REFERENCE_COLOR, 0.7, 0.3 * self.probe_radius,
                                     3.2 * self.probe_radius),
            "twin": self._probe("twin", TWIN_COLOR, 0.5, 0.8 * self.probe_radius, 0.0),
        }

    def _probe(self, name: str, color: tuple[int, int, int], opacity: float | None, radius: float,
               lift: float) -> viser.FrameHandle:
        scene = self.server.scene
        root = scene.add_frame(f"/planar/{name}", show_axes=False, visible=False)
        length = self.probe_length
        height = radius + lift
        scene.add_cylinder(f"/planar/{name}/body", radius=radius, height=length, color=color, opacity=opacity,
                           wxyz=_Y_QUARTER, position=(-length / 2 - radius, 0.0, height))
        scene.add_icosphere(f"/planar/{name}/tip", radius=radius, color=color, opacity=opacity,
                            position=(-radius, 0.0, height))
        return root

    def update(self, view: SceneView) -> None:
        surface = view.frames.get("surface")
        self.surface.visible = surface is not None
        if surface is not None:
            _place(self.surface, np.array([surface[0], surface[1], 0.0]), _about_z(float(surface[2])))
        for name, pose in (("arm", view.arm_pose), ("command", view.command_pose),
                           ("reference", view.reference_pose), ("twin", view.twin_pose)):
            handle = self.probes[name]
            handle.visible = pose is not None and pose.shape == (3,)
            if handle.visible:
                _place(handle, np.array([pose[0], pose[1], 0.0]), _about_z(float(pose[2])))

    def status(self) -> dict:
        return {"scene": self.kind, "meshes": "none"}

    def remove(self) -> None:
        self.server.scene.reset()


class PoseScene:
    """The pose-space task: the arm's meshes (when available), frames, probe, command and reference.

    ``meshes`` names the robot whose meshes are loaded (its registry entry draws ``"baxter"`` or ``"urdf"``);
    None: frames and probes only. ``robot_kwargs`` go to its factory (``"urdf"``: the file and frames of
    :meth:`~teleassist.robots.urdf_arm.UrdfArm.from_urdf`).
    """

    kind = "pose"
    probe_length = 0.10  # in m, the probe body behind its tip along -z

    def __init__(self, server: viser.ViserServer, meshes: str | None, robot_kwargs: dict | None = None) -> None:
        self.server = server
        self._robot_kwargs = dict(robot_kwargs or {})
        scene = server.scene
        server.initial_camera.position = (1.6, -1.15, 0.5)
        server.initial_camera.look_at = (0.5, -0.05, -0.05)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        _add_lights(server, "/pose/lights")
        scene.add_grid("/pose/grid", width=3.0, height=3.0, cell_size=0.25, section_size=1.0, plane="xy",
                       position=(0.0, 0.0, -0.93))
        scene.add_frame("/pose/world", axes_length=0.15, axes_radius=0.006)
        self.frames: dict[str, viser.FrameHandle] = {}
        self.probes = {
            "arm": self._probe("arm", ARM_COLOR, None, 0.08),
            "command": self._probe("command", COMMAND_COLOR, 0.45, 0.06),
            "reference": self._probe("reference", REFERENCE_COLOR, 0.35, 0.06),
            "twin": self._probe("twin", TWIN_COLOR, 0.5, 0.07),
        }
        self._meshes_state = "none"
        self._q_shown: np.ndarray | None = None
        self._viz = None
        self._q_full: Callable[[np.ndarray], np.ndarray] | None = None
        self._n_q = 0  # the joint count the meshes are drawn from
        self._name = meshes
        self._lock = threading.Lock()
        if meshes is not None:
            self._meshes_state = "loading"
            threading.Thread(target=self._load_meshes, args=(meshes,), name="operator-console-meshes",
                             daemon=True).start()

    def _probe(self, name: str, color, opacity: float | None, axes: float) -> viser.FrameHandle:
        scene = self.server.scene
        root = scene.add_frame(f"/pose/{name}", show_axes=True, axes_length=axes, axes_radius=axes / 16,
                               visible=False)
        scene.add_cylinder(f"/pose/{name}/body", radius=0.01, height=self.probe_length, color=color,
                           opacity=opacity, position=(0.0, 0.0, -self.probe_length / 2))
        scene.add_icosphere(f"/pose/{name}/tip", radius=0.012, color=color, opacity=opacity)
        return root

    def _frame(self, name: str) -> viser.FrameHandle:
        handle = self.frames.get(name)
        if handle is None:
            scene = self.server.scene
            handle = scene.add_frame(f"/pose/frames/{name}", axes_length=0.12, axes_radius=0.006)
            if name == "surface":
                scene.add_box(f"/pose/frames/{name}/plate", color=SURFACE_COLOR, dimensions=(0.3, 0.3, 0.006),
                              opacity=0.6, position=(0.0, 0.0, -0.003))
            scene.add_label(f"/pose/frames/{name}/label", name, position=(0.0, 0.0, 0.03))
            self.frames[name] = handle
        return handle

    def _load_meshes(self, name: str) -> None:
        """Build the robot's model and visual geometry and load the meshes into the scene (seconds)."""
        t0 = time.monotonic()
        try:
            import pinocchio as pin
            from pinocchio.visualize import ViserVisualizer

            if REGISTRY[name].drawing == "baxter":
                from teleassist.robots.baxter import baxter_urdf_path, build_baxter_model

                baxter = build_baxter_model()
                model, path, index = baxter.full_model, baxter_urdf_path(), baxter.full_index
            else:
                arm = REGISTRY[name].factory(**self._robot_kwargs)
                model, path, index = arm.model, arm.urdf_path, slice(None)
            visual = urdf_visual_model(model, path)
            viz = ViserVisualizer(model, pin.GeometryModel(), visual)
            viz.initViewer(viewer=self.server)
            viz.loadViewerModel(rootNodeName=f"/pose/{name}")
            q_neutral = pin.neutral(model)

            def q_full(q: np.ndarray) -> np.ndarray:
                full = q_neutral.copy()
                full[index] = q
                return full

            with self._lock:
                self._viz, self._q_full, self._meshes_state = viz, q_full, "ready"
                self._n_q = len(q_neutral[index])
            logger.info("%s's meshes loaded (%d visuals) in %.1f s", name, visual.ngeoms, time.monotonic() - t0)
        except Exception:  # the view goes on without meshes; the page says so
            logger.exception("could not load %s's meshes: the 3D view shows frames only", name)
            with self._lock:
                self._meshes_state = "failed"

    def update(self, view: SceneView) -> None:
        for name, pose in view.frames.items():
            if pose.shape == (7,):
                _place(self._frame(name), pose[:3], pose[3:])
        for name, handle in self.frames.items():
            handle.visible = name in view.frames
        for name, pose in (("arm", view.arm_pose), ("command", view.command_pose),
                           ("reference", view.reference_pose), ("twin", view.twin_pose)):
            handle = self.probes[name]
            handle.visible = pose is not None and pose.shape == (7,)
            if handle.visible:
                _place(handle, pose[:3], pose[3:])
        with self._lock:
            viz, q_full = self._viz, self._q_full
        q = view.joint_positions
        if viz is not None and q_full is not None and q is not None and q.shape == (self._n_q,) and (
                self._q_shown is None or np.max(np.abs(q - self._q_shown)) > JOINT_STEP):
            viz.display(q_full(q))
            self._q_shown = q.copy()

    def status(self) -> dict:
        with self._lock:
            return {"scene": self._name or self.kind, "meshes": self._meshes_state}

    def remove(self) -> None:
        self.server.scene.reset()


def _floats(text: str | None, default: str) -> np.ndarray:
    return np.array([float(v) for v in (text or default).split()])


def _mesh_path(filename: str, urdf_path: str) -> str:
    """A URDF mesh's file: ``package://<package>/<path>`` found in a folder above the URDF (as ROS resolves it when
    the packages share a root), else relative to the URDF's folder; "" if there is none."""
    here = Path(urdf_path).resolve().parent
    relative = filename.removeprefix("package://").removeprefix("file://")
    if not filename.startswith("package://"):
        return str(here / relative)
    package, _, inside = relative.partition("/")
    for folder in (here, *here.parents):
        for candidate in (folder / relative, folder / inside if folder.name == package else None):
            if candidate is not None and candidate.is_file():
                return str(candidate)
    return ""


def urdf_visual_model(model, urdf_path: str):
    """A URDF's visual geometry for ``model`` (built from it), with the meshes referenced by path only.

    ``pin.buildGeomFromUrdf`` would also load every mesh into a collision structure (seconds, holding the
    interpreter lock, so that the command loop would stall meanwhile); the viewer only needs each visual's link,
    placement, mesh file, scale and colour, and loads the meshes itself (``ViserVisualizer``, through trimesh and
    pycollada for ``.DAE`` files). Boxes, cylinders and spheres become coal shapes. Links ``model`` lacks (e.g.
    removed with their joints) are left out.

    Parameters
    ----------
    model : pinocchio.Model
        Built from ``urdf_path`` (Baxter's 19-DOF :attr:`~teleassist.robots.baxter.BaxterModel.full_model`, a
        :class:`~teleassist.robots.urdf_arm.UrdfArm`'s reduced model).
    urdf_path : str

    Returns
    -------
    visual_model : pinocchio.GeometryModel
    """
    import xml.etree.ElementTree as ET

    import coal
    import pinocchio as pin

    root = ET.parse(urdf_path).getroot()
    colours = {m.get("name"): _floats(m.find("color").get("rgba"), "0.9 0.9 0.9 1")
               for m in root.findall("material") if m.find("color") is not None}
    geometry = pin.GeometryModel()
    for link in root.findall("link"):
        name = link.get("name")
        if not model.existFrame(name):
            continue
        frame_id = model.getFrameId(name)
        frame = model.frames[frame_id]
        for i, visual in enumerate(link.findall("visual")):
            origin = visual.find("origin")
            xyz = _floats(None if origin is None else origin.get("xyz"), "0 0 0")
            rpy = _floats(None if origin is None else origin.get("rpy"), "0 0 0")
            placement = frame.placement * pin.SE3(pin.rpy.rpyToMatrix(*rpy), xyz)
            shape = visual.find("geometry")[0]
            path, scale = "", np.ones(3)
            if shape.tag == "mesh":
                path = _mesh_path(shape.get("filename"), urdf_path)
                scale = _floats(shape.get("scale"), "1 1 1")
                geom = coal.BVHModelOBBRSS()  # empty: the viewer reads the mesh from path
            elif shape.tag == "box":
                geom = coal.Box(*_floats(shape.get("size"), "0 0 0"))
            elif shape.tag == "cylinder":
                geom = coal.Cylinder(float(shape.get("radius")), float(shape.get("length")))
            elif shape.tag == "sphere":
                geom = coal.Sphere(float(shape.get("radius")))
            else:
                continue
            material = visual.find("material")
            colour = colours.get(None if material is None else material.get("name"), np.array([0.9, 0.9, 0.9, 1.0]))
            if material is not None and material.find("color") is not None:
                colour = _floats(material.find("color").get("rgba"), "0.9 0.9 0.9 1")
            obj = pin.GeometryObject(f"{name}_{i}", frame.parentJoint, frame_id, placement, geom, path, scale)
            obj.meshColor = colour
            geometry.addGeometryObject(obj)
    return geometry


class SceneUpdater:
    """Owns the viser scene: builds the scene for the arm's space and redraws it at ``rate_hz``.

    Parameters
    ----------
    server : viser.ViserServer
    view : callable
        ``view() -> SceneView`` (:meth:`Teleop.scene_view`).
    robot : {"auto"} or a name of :data:`ROBOTS`, default="auto"
        ``auto`` picks the scene from the first arm state (Baxter's meshes when it carries 14 joints); a robot's
        name builds the scene its registry entry draws at once (loading its meshes at start-up; ``urdf`` from
        ``urdf_arm``'s file).
    rate_hz : float, default=30.0
    urdf_arm : dict, optional
        ``robot="urdf"``: the arm as ``make_robot("urdf", **urdf_arm)`` builds it (``path``, ``tool_frame`` and
        the optional ``base_frame``, ``locked_joints``, ``home``), the same as arm-simulation's.
    """

    def __init__(self, server: viser.ViserServer, view: Callable[[], SceneView], robot: str = "auto",
                 rate_hz: float = 30.0, urdf_arm: dict | None = None) -> None:
        if robot not in ROBOTS:
            raise ValueError(f"robot must be one of {ROBOTS}, got {robot!r}")
        if (urdf_arm is not None) != (robot != "auto" and REGISTRY[robot].needs_urdf):
            raise ValueError(f"urdf_arm (the arm's file and frames) is for robot 'urdf' and needed by it, got robot "
                             f"{robot!r} and urdf_arm={urdf_arm!r}")
        self.server = server
        self.view = view
        self.robot = robot
        self.rate_hz = rate_hz
        self._scene: PlanarScene | PoseScene | None = None
        self._lock = threading.Lock()
        self.errors = 0
        drawing = None if robot == "auto" else REGISTRY[robot].drawing
        if drawing == "planar":
            self._scene = PlanarScene(server)
        elif drawing is not None:
            self._scene = PoseScene(server, meshes=robot, robot_kwargs=urdf_arm)

    def status(self) -> dict:
        with self._lock:
            scene = self._scene
        out = scene.status() if scene is not None else {"scene": "none", "meshes": "none"}
        out["clients"] = len(self.server.get_clients())
        return out

    def _scene_for(self, view: SceneView) -> PlanarScene | PoseScene | None:
        scene = self._scene
        if view.space is None or (scene is not None and self.robot != "auto"):
            return scene
        wanted = {"planar": "planar", "pose": "pose"}.get(view.space)
        if wanted is None or (scene is not None and scene.kind == wanted):
            return scene
        if scene is not None:
            scene.remove()
        logger.info("3D view: %s scene", wanted)
        if wanted == "planar":
            return PlanarScene(self.server)
        baxter = view.joint_positions is not None and view.joint_positions.shape == (14,)
        return PoseScene(self.server, meshes="baxter" if baxter else None)

    def run(self, stop: threading.Event) -> None:
        """Redraw until ``stop`` is set (a thread's target)."""
        period = 1.0 / self.rate_hz
        next_t = time.monotonic()
        while not stop.is_set():
            try:
                view = self.view()
                scene = self._scene_for(view)
                with self._lock:
                    self._scene = scene
                if scene is not None:
                    with self.server.atomic():
                        scene.update(view)
            except Exception:  # keep drawing; a broken frame must not stop the view
                self.errors += 1
                if self.errors == 1:
                    logger.exception("3D view update failed")
            next_t += period
            if next_t < time.monotonic() - 5 * period:
                next_t = time.monotonic()
            stop.wait(max(0.0, next_t - time.monotonic()))
