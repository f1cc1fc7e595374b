"""The one definition of how the services are started together, locally and in docker-compose.

:func:`service_commands` gives each service's command line (module and flags). The local launcher
(:mod:`teleassist_services.launcher`) runs exactly these as processes; ``docker-compose.yml`` runs the same modules
with the
same flags in containers, and a test holds the two together. :data:`SITES` splits them between the operator's
site and the robot's, each with its own router (docs/sites.md).
"""

from __future__ import annotations

from dataclasses import dataclass

SCENARIOS = {
    # scenario: (default robot, default shipped model); the model lives in the task frames, so it fits any robot
    # that runs the scenario
    "planar-ndt": ("planar", "planar-ndt"),
    "ndt": ("baxter", "baxter-ndt"),
    "baxter-ndt": ("baxter", "baxter-ndt"),  # the first name of "ndt" on Baxter, kept
    "plug": ("baxter-plug", "plug"),
}

#: A scenario's name for what it does, the same on every robot (``baxter-ndt`` is ``ndt``).
TASK_OF_SCENARIO = {"planar-ndt": "planar-ndt", "ndt": "ndt", "baxter-ndt": "ndt", "plug": "plug"}


def scenario_robots(scenario: str) -> tuple[str, ...]:
    """The registered robots that run ``scenario``: those with its default robot's space and task frames."""
    from teleassist.robots.registry import REGISTRY

    default = REGISTRY[SCENARIOS[scenario][0]]
    return tuple(name for name, entry in REGISTRY.items()
                 if (entry.space, entry.frames) == (default.space, default.frames))


def scenario_robot(scenario: str, robot: str | None) -> str:
    """The robot ``scenario`` runs on: ``robot``, checked against :func:`scenario_robots`, or its default."""
    if scenario not in SCENARIOS:
        raise ValueError(f"unknown scenario {scenario!r}; expected one of {sorted(SCENARIOS)}")
    if robot is None:
        return SCENARIOS[scenario][0]
    if scenario == "baxter-ndt" and robot != "baxter":
        raise ValueError(f"scenario 'baxter-ndt' is 'ndt' on Baxter: use --scenario ndt --robot {robot}")
    from teleassist.robots.registry import robot_entry

    robot_entry(robot)  # a name that is not registered: the error lists the names
    robots = scenario_robots(scenario)
    if robot not in robots:
        raise ValueError(f"robot {robot!r} does not run scenario {scenario!r} (its task frames differ); robots that "
                         f"do: {', '.join(robots)}")
    return robot


@dataclass(frozen=True)
class UrdfSource:
    """``--robot urdf``'s arm: arm-simulation steps it, the console draws its meshes from the same file."""

    path: str
    tool_frame: str
    base_frame: str | None = None
    locked_joints: tuple[str, ...] = ()
    home: tuple[float, ...] | None = None  # in rad

    def kwargs(self) -> dict:
        """The same as ``make_robot("urdf", **kwargs)`` takes it."""
        return {"path": self.path, "tool_frame": self.tool_frame, "base_frame": self.base_frame,
                "locked_joints": self.locked_joints, "home": self.home}

    def flags(self) -> list[str]:
        """The services' ``--urdf ... --tool-frame ...`` flags."""
        flags = ["--urdf", self.path, "--tool-frame", self.tool_frame]
        flags += ["--base-frame", self.base_frame] if self.base_frame is not None else []
        flags += ["--locked-joints", ",".join(self.locked_joints)] if self.locked_joints else []
        flags += [f"--home={','.join(map(repr, self.home))}"] if self.home is not None else []  # may start with -
        return flags

MODULES = {
    "zenoh-router": "teleassist_services.zenoh_router",
    "arm-simulation": "teleassist_services.arm_simulation",
    "assistance-fusion": "teleassist_services.assistance_fusion",
    "model-training": "teleassist_services.model_training",
    "operator-console": "teleassist_services.operator_console",
    "ros2-bridge": "teleassist_services.ros2_bridge",
}

#: Site -> its services (each site also runs a router; "all" is the single stack, one router). The optional
#: ros2-bridge (``StackSettings.ros2``) runs beside the robot: at the robot site, or in the single stack.
SITES = {
    "operator": ("operator-console",),
    "robot": ("arm-simulation", "assistance-fusion", "model-training"),
    "all": ("arm-simulation", "assistance-fusion", "model-training", "operator-console"),
}


@dataclass(frozen=True)
class StackSettings:
    """Where the services find each other and their files."""

    scenario: str = "planar-ndt"
    robot: str | None = None  # arm-simulation's robot (scenario_robots); None: the scenario's default
    urdf: UrdfSource | None = None  # the arm of robot "urdf"
    namespace: str = "default"
    router_endpoint: str = "tcp/127.0.0.1:7447"  # the router listens here; every service connects to it
    api_host: str = "127.0.0.1"
    api_port: int = 8000
    models_dir: str | None = None  # None: model-training's own stores (teleassist.paths), shipped models included
    data_dir: str | None = None
    default_model: bool = True  # start with the scenario's shipped model active
    console: str | None = "web"  # "web": the operator's page; a script name ("paper"): a scripted operator; None
    web_host: str = "127.0.0.1"
    web_port: int = 8080
    api_url: str | None = None  # how the console and the fusion reach model-training (http://127.0.0.1:<api_port>)
    seed: int = 0
    ros2: bool = False  # also start ros2-bridge (ROS 2 over rmw_zenoh, docs/ros2.md)
    # Folder of `teleassist certs` as the services see it: each service logs in with <dir>/<name>/credentials,
    # checks a tls/ router against <dir>/<name>/ca.pem; the router reads <router_config>. None: no login (tests).
    security_dir: str | None = None
    router_config: str | None = None  # the router's JSON5 file (default <security_dir>/<router>/router.json5)
    site: str = "all"  # which services (SITES); the operator's router reads <security_dir>/operator-router/
    # The robot site's router: also listens on link_listen, for the operator's router, and the arm state and the
    # references leave through link_interface (the interface holding link_listen's address) at link_state_hz
    link_listen: str | None = None
    link_interface: str | None = None
    link_state_hz: float = 50.0


def service_commands(settings: StackSettings) -> dict[str, list[str]]:
    """Service name -> argv after ``python -m <module>`` (see :data:`MODULES`), router first, for ``settings.site``."""
    robot = scenario_robot(settings.scenario, settings.robot)
    if (robot == "urdf") != (settings.urdf is not None):
        raise ValueError("robot 'urdf' needs the arm's URDF (and only it takes one): give --urdf PATH --tool-frame "
                         "NAME with --robot urdf")
    robot_flags = ["--robot", robot, *(settings.urdf.flags() if settings.urdf is not None else [])]
    if settings.site not in SITES:
        raise ValueError(f"unknown site {settings.site!r}; expected one of {sorted(SITES)}")
    model = SCENARIOS[settings.scenario][1]
    base = ["--namespace", settings.namespace, "--mode", "client", "--connect", settings.router_endpoint,
            "--no-multicast-scouting"]
    commons = {name: [*base, *_security_flags(settings, name)] for name in MODULES}
    common = commons["arm-simulation"]
    training = [*commons["model-training"], "--host", settings.api_host, "--port", str(settings.api_port)]
    training += ["--models-dir", settings.models_dir] if settings.models_dir is not None else []
    training += ["--data-dir", settings.data_dir] if settings.data_dir is not None else []
    if settings.default_model:
        training += ["--default-active-model", model]
    api_url = settings.api_url or f"http://127.0.0.1:{settings.api_port}"
    router = ["--listen", settings.router_endpoint]
    folder = "operator-router" if settings.site == "operator" else "router"
    router_config = settings.router_config or (
        f"{settings.security_dir}/{folder}/router.json5" if settings.security_dir is not None else None)
    if router_config is not None:
        router += ["--config", router_config]
    if settings.site == "robot":
        router += ["--listen", settings.link_listen] if settings.link_listen is not None else []
        router += (["--link-interface", settings.link_interface, "--link-state-hz", f"{settings.link_state_hz:g}"]
                   if settings.link_interface is not None else [])
    commands = {
        "zenoh-router": router,
        "arm-simulation": [*common, *robot_flags, "--seed", str(settings.seed)],
        "assistance-fusion": [*commons["assistance-fusion"], "--api-url", api_url],
        "model-training": training,
    }
    console = commons["operator-console"]
    if settings.console == "web":
        commands["operator-console"] = [*console, "--web", "--web-host", settings.web_host,
                                        "--web-port", str(settings.web_port), "--api-url", api_url]
        # a named robot is drawn as such (a URDF from its file); otherwise the view picks it from the arm's state
        commands["operator-console"] += robot_flags if settings.robot is not None else []
    elif settings.console is not None:
        commands["operator-console"] = [*console, "--script", settings.console, "--repeat"]
    if settings.site == "operator" and "operator-console" in commands:
        # across the link: the console runs a twin of the arm (the robot site's robot) under the same model
        argv = commands["operator-console"]
        argv += ["--twin", *(robot_flags if "--robot" not in argv else [])]
        argv += ["--api-url", api_url] if "--api-url" not in argv else []
    if settings.ros2:
        commands["ros2-bridge"] = commons["ros2-bridge"]
    here = {"zenoh-router", *SITES[settings.site], *(("ros2-bridge",) if settings.site != "operator" else ())}
    return {name: argv for name, argv in commands.items() if name in here}


def _security_flags(settings: StackSettings, subject: str) -> list[str]:
    """``subject``'s login (a file path, never the password) and, for a tls/ router, the CA to check it with."""
    if settings.security_dir is None:
        return []
    flags = ["--credentials", f"{settings.security_dir}/{subject}/credentials"]
    if settings.router_endpoint.startswith(("tls/", "quic/")):
        flags += ["--tls-root-ca", f"{settings.security_dir}/{subject}/ca.pem"]
    return flags
