"""The ``teleassist`` command (what it writes goes to the per-user data directory unless a flag names a folder):
    teleassist serve <service> [flags]   one service in the foreground (flags: teleassist serve <service> -h)
    teleassist up [--scenario S]         every service as a local process, until Ctrl-C (--site: one site's)
    teleassist demo [--scenario S]       record demonstrations by teleoperation, train, assist; write a report
                    [--robot R]          ... on another robot that runs S (teleassist robots; --robot urdf --urdf PATH)
    teleassist certs --out DIR           a CA, per-service certificates and logins, the router's configuration
    teleassist import RECORDING [flags]  demonstrations from a ROS bag / MCAP file (teleassist import -h)
    teleassist record --out FILE.mcap    the session's streams to an MCAP file (teleassist record -h)
    teleassist link --upstream HOST:PORT a TCP relay that emulates a slow, lossy link (teleassist link -h)
    teleassist robots                    the simulated robots: space, frames, DOF, tool-Jacobian condition at home"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import secrets
import sys
import time
from pathlib import Path

from teleassist.paths import user_data_dir
from teleassist_services.stack import (
    MODULES,
    SCENARIOS,
    SITES,
    StackSettings,
    UrdfSource,
    scenario_robot,
    scenario_robots,
    service_commands,
)

logger = logging.getLogger("teleassist")


def _serve(name: str, argv: list[str]) -> int:
    if name not in MODULES:
        sys.stderr.write(f"unknown service {name!r}; expected one of {sorted(MODULES)}\n")
        return 2
    return importlib.import_module(f"{MODULES[name]}.__main__").run(argv)


def api_token(workdir: Path, reuse: bool = False) -> str:
    """The REST token from TELEASSIST_API_TOKEN, else (``reuse``) the one saved in ``workdir``, else a new random one
    saved there (mode 600)."""
    token = os.environ.get("TELEASSIST_API_TOKEN")
    if token:
        return token
    if reuse and (workdir / "api-token").is_file():
        return (workdir / "api-token").read_text().strip()
    token = secrets.token_urlsafe(24)
    workdir.mkdir(parents=True, exist_ok=True)
    path = workdir / "api-token"
    path.write_text(token)
    path.chmod(0o600)
    return token


def _add_robot_flags(parser: argparse.ArgumentParser) -> None:
    """``--robot`` and, for ``--robot urdf``, the arm's file and frames (arm-simulation's flags of the same names)."""
    parser.add_argument("--robot", default=None, help="the simulated robot (teleassist robots lists which runs which "
                        "scenario; default: the scenario's)")
    parser.add_argument("--urdf", default=None, metavar="PATH", help="--robot urdf: the arm's URDF file")
    parser.add_argument("--tool-frame", default=None, metavar="NAME", help="--robot urdf: the tool's link or joint")
    parser.add_argument("--base-frame", default=None, metavar="NAME", help="--robot urdf: the world's link")
    parser.add_argument("--locked-joints", default="", metavar="A,B", help="--robot urdf: joints locked at zero")
    parser.add_argument("--home", default=None, metavar="Q1,Q2,...", help="--robot urdf: home joint angles, in rad "
                        "(write --home=-0.1,... for a leading minus)")


def _robot(args: argparse.Namespace) -> tuple[str | None, UrdfSource | None]:
    """The ``--robot`` flags as the stack takes them; raises ValueError naming the flag that is wrong."""
    scenario_robot(args.scenario, args.robot)
    urdf_flags = [f for f in ("urdf", "tool_frame", "base_frame", "home") if getattr(args, f) is not None]
    urdf_flags += ["locked_joints"] if args.locked_joints else []
    if args.robot != "urdf":
        if urdf_flags:
            raise ValueError(f"--{urdf_flags[0].replace('_', '-')} is for --robot urdf, not "
                             f"{args.robot or SCENARIOS[args.scenario][0]}")
        return args.robot, None
    if args.urdf is None or args.tool_frame is None:
        raise ValueError("--robot urdf needs --urdf PATH and --tool-frame NAME")
    try:
        home = None if args.home is None else tuple(float(v) for v in args.home.split(","))
    except ValueError:
        raise ValueError(f"--home must be joint angles Q1,Q2,... in rad, got {args.home!r}") from None
    locked = tuple(j.strip() for j in args.locked_joints.split(",") if j.strip())
    return "urdf", UrdfSource(str(Path(args.urdf).resolve()), args.tool_frame, args.base_frame, locked, home)


def _up(args: argparse.Namespace) -> int:
    from teleassist.keys import Keys
    from teleassist.security import LAUNCHER
    from teleassist_services.launcher import (
        ProcessGroup,
        Supervisor,
        check_ports_free,
        interrupt_on_sigterm,
        keep_stopping,
        wait_ready,
    )
    from teleassist_services.zenoh_router.credentials import client_options, ensure_credentials

    try:
        robot, urdf = _robot(args)
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    interrupt_on_sigterm()
    site = SITES[args.site]
    if args.site == "operator" and args.peer_router is None:
        logger.error("--site operator needs --peer-router ENDPOINT: the robot site's router (or a link to it)")
        return 2
    ports = {"--router-port": args.router_port}
    if "model-training" in site:
        ports["--api-port"] = args.api_port
    if not args.no_console and "operator-console" in site:
        ports["--web-port"] = args.web_port
    try:
        check_ports_free(ports)  # before anything starts: a readiness check could see another stack
    except RuntimeError as exc:
        logger.error("%s", exc)
        return 1
    workdir = Path(args.workdir) if args.workdir else user_data_dir() / "up"
    router_endpoint = f"tcp/127.0.0.1:{args.router_port}"  # loopback only: no TLS needed, logins still are
    security = workdir / "security"  # one folder for both sites when they share a machine (and a --workdir)
    sites = {} if args.site == "all" else {"operator_site": SITES["operator"],
                                           "peer_router": args.peer_router if args.site == "operator" else None}
    if args.site != "robot" and (args.link_listen or args.link_interface):
        logger.error("--link-listen and --link-interface are the robot site's (--site robot)")
        return 2
    listen = [router_endpoint, *([args.link_listen] if args.link_listen else [])]
    try:
        ensure_credentials(security, Keys(args.namespace), listen, **sites)
    except ValueError as exc:  # e.g. a link endpoint off loopback without TLS
        logger.error("%s", exc)
        return 2
    api_url = args.api_url or f"http://127.0.0.1:{args.api_port}"
    settings = StackSettings(
        scenario=args.scenario, robot=robot, urdf=urdf, namespace=args.namespace,
        router_endpoint=router_endpoint, api_port=args.api_port,
        models_dir=args.models_dir, data_dir=args.data_dir, api_url=api_url,
        console=None if args.no_console else "web", web_port=args.web_port, security_dir=str(security.resolve()),
        ros2=args.ros2,
        site=args.site, link_listen=args.link_listen, link_interface=args.link_interface,
        link_state_hz=args.link_state_hz,
    )
    token = api_token(workdir, reuse=args.site == "operator")  # the robot site's model-training checks it
    commands = service_commands(settings)
    with ProcessGroup(workdir / "logs", env={"TELEASSIST_API_TOKEN": token, "TELEASSIST_API_URL": api_url}) as group:
        try:
            for name, argv in commands.items():  # the operator's router logs apart from the robot's
                group.start("operator-router" if args.site == "operator" and name == "zenoh-router" else name,
                            MODULES[name], argv)
            wait_ready(group, settings.router_endpoint, Keys(args.namespace),
                       [n for n in commands if n != "zenoh-router"], api_url,
                       zenoh_options=client_options(security, LAUNCHER, settings.router_endpoint))
            is_active, active = _active_model(api_url, args.namespace, token)
        except RuntimeError as exc:
            keep_stopping()
            logger.error("%s", exc)
            return 1
        except KeyboardInterrupt:
            keep_stopping()
            logger.info("stopping before the services were up")
            return 130
        console = f"operator console http://127.0.0.1:{args.web_port}/ , " if "operator-console" in commands else ""
        (logger.info if is_active else logger.warning)(  # not "up" while nothing can assist the operator
            "teleassist %s (%s%s): %s; %sREST %s/docs (token in %s or $TELEASSIST_API_TOKEN), Zenoh router %s, logs in "
            "%s. Ctrl-C (or SIGTERM) stops everything.", "is up" if is_active else "started", args.scenario,
            "" if args.site == "all" else f", {args.site} site", active,
            console, api_url, workdir / "api-token", settings.router_endpoint, workdir / "logs")
        supervisor = Supervisor(group)  # a service that exits is started again, with backoff
        try:
            while True:
                supervisor.poll()
                time.sleep(0.1)
        except KeyboardInterrupt:
            keep_stopping()
            logger.info("stopping (a second Ctrl-C kills what is left)")
    return 0


def _active_model(api_url: str, namespace: str, token: str) -> tuple[bool, str]:
    """Whether model-training serves (and announces) an active model for ``namespace``, and what to say of it."""
    import httpx

    try:
        reply = httpx.get(f"{api_url}/api/v1/robots/{namespace}/active-model", timeout=10.0,
                          headers={"Authorization": f"Bearer {token}"})
        reply.raise_for_status()
        body = reply.json()
    except (httpx.HTTPError, ValueError) as exc:
        return False, f"active model unknown ({exc})"
    if body["model_id"] is None:
        return False, f"no active model (no assistance: train one, or PUT /api/v1/robots/{namespace}/active-model)"
    return True, f"active model {body['model_id']} v{body['version']}"


def _certs(args: argparse.Namespace) -> int:
    from teleassist.keys import Keys
    from teleassist_services.zenoh_router.credentials import write_security

    try:
        paths = [write_security(args.out, Keys(args.namespace), args.listen or ["tls/0.0.0.0:7447"], hosts=args.host,
                                mount_dir=args.mount_dir, mtls=args.mtls, rotate=args.rotate and not peer,
                                operator_site=SITES["operator"], peer_router=peer)
                 for peer in (None, args.peer_router)]  # the robot's (or single) router, then the operator's
    except (ValueError, RuntimeError) as exc:
        logger.error("%s", exc)
        return 2
    logger.info("credentials and certificates in %s (mode 600; give each host only its own folders); router "
                "configurations %s (robot site or single stack), %s (operator site)", args.out, *paths)
    return 0


def _robots() -> int:
    from teleassist.robots.registry import REGISTRY

    runs = {name: [s for s in SCENARIOS if s != "baxter-ndt" and name in scenario_robots(s)] for name in REGISTRY}
    for entry in REGISTRY.values():
        robot = None if entry.needs_urdf else entry.factory()
        dof = "--urdf PATH --tool-frame NAME" if robot is None else (
            f"{len(getattr(robot, 'joint_velocities', robot.tool_velocity)())} DOF, condition "
            f"{getattr(robot, 'jacobian_condition', lambda: 1.0)():.1f} at home")
        sys.stdout.write(f"{entry.name:12} {entry.space:7} frames {','.join(entry.frames):12} scenarios "
                         f"{','.join(runs[entry.name]):11} {dof}\n")
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    if argv[:1] == ["serve"]:
        if len(argv) < 2:
            sys.stderr.write(f"usage: teleassist serve <service> [flags]; services: {sorted(MODULES)}\n")
            return 2
        return _serve(argv[1], argv[2:])
    if argv[:1] == ["import"]:
        return importlib.import_module("teleassist_services.recording_import").run(argv[1:])
    if argv[:1] == ["record"]:
        return importlib.import_module("teleassist_services.session_recorder").run(argv[1:])
    if argv[:1] == ["link"]:
        return importlib.import_module("teleassist_services.link_emulator").run(argv[1:])
    parser = argparse.ArgumentParser(prog="teleassist", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("serve", help="run one service (teleassist serve <service> -h)")
    sub.add_parser("import", help="demonstrations from a ROS recording (teleassist import -h)")
    sub.add_parser("record", help="the session's streams to an MCAP file (teleassist record -h)")
    sub.add_parser("link", help="a TCP relay that emulates a slow, lossy link (teleassist link -h)")
    sub.add_parser("robots", help="list the simulated robots (--robot of arm-simulation)")
    up = sub.add_parser("up", help="start every service locally until Ctrl-C")
    up.add_argument("--scenario", choices=sorted(SCENARIOS), default="planar-ndt")
    _add_robot_flags(up)
    up.add_argument("--namespace", default="default")
    up.add_argument("--router-port", type=int, default=7447)
    up.add_argument("--api-port", type=int, default=8000)
    up.add_argument("--models-dir", default=None, help="model-training's task models (default: its own, per user)")
    up.add_argument("--data-dir", default=None, help="model-training's demonstrations (default: its own, per user)")
    up.add_argument("--workdir", default=None, help=f"logs, API token, logins (default {user_data_dir() / 'up'})")
    up.add_argument("--web-port", type=int, default=8080, help="the operator's page")
    up.add_argument("--no-console", action="store_true", help="do not start the operator console")
    up.add_argument("--ros2", action="store_true", help="also start ros2-bridge: ROS 2 over rmw_zenoh (docs/ros2.md)")
    up.add_argument("--site", choices=sorted(SITES), default="all",
                    help="one site's router and services (docs/sites.md; default all: one router, every service)")
    up.add_argument("--peer-router", default=None, metavar="ENDPOINT",
                    help="--site operator: the robot site's router, e.g. tcp/127.0.0.1:7448 (a link to it)")
    up.add_argument("--api-url", default=None,
                    help="model-training's REST as the operator site reaches it (default http://127.0.0.1:API_PORT)")
    up.add_argument("--link-listen", default=None, metavar="ENDPOINT",
                    help="--site robot: where the operator's router connects, e.g. tls/10.0.0.2:7447 (off loopback: "
                         "TLS, after teleassist certs --out WORKDIR/security)")
    up.add_argument("--link-interface", default=None, metavar="NAME",
                    help="--site robot: the link's network interface (the one holding --link-listen's address): the "
                         "arm state and the references cross it at --link-state-hz")
    up.add_argument("--link-state-hz", type=float, default=50.0, metavar="HZ",
                    help="their rate across the link (default 50)")
    demo = sub.add_parser("demo", help="the end-to-end demonstration: record, train, assist, report")
    demo.add_argument("--scenario", choices=sorted(SCENARIOS), default="planar-ndt")
    _add_robot_flags(demo)
    demo.add_argument("--out", default=None, help=f"report folder (default {user_data_dir() / 'reports'}/<scenario>)")
    demo.add_argument("--n-demos", type=int, default=None,
                      help="demonstrations to record (default 6; 8 for the plug task, whose sockets vary more)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--link-latency", type=float, nargs="+", default=None, metavar="S",
                      help="run the operator at its own site, across a link of this one-way delay (several: one "
                           "set of runs each; docs/sites.md)")
    demo.add_argument("--link-jitter", type=float, default=0.0, metavar="S", help="the link's jitter, in s")
    demo.add_argument("--link-rate", type=float, default=None, metavar="HZ",
                      help="the operator's command rate across the link (default the console's, 100 Hz)")
    certs = sub.add_parser("certs", help="make a CA, per-service certificates and logins, the router's config")
    certs.add_argument("--out", required=True, help="output folder (one sub-folder per service, router, CA)")
    certs.add_argument("--namespace", default="default", help="robot namespace the access-control list grants")
    certs.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help="router endpoint (repeatable; default tls/0.0.0.0:7447; non-loopback ones must be tls/)")
    certs.add_argument("--host", action="append", default=[], metavar="NAME",
                       help="extra DNS name or IP address for the router's certificate (repeatable)")
    certs.add_argument("--mount-dir", default=None,
                       help="where the router sees its folder, e.g. /config in docker-compose (default: here)")
    certs.add_argument("--mtls", action="store_true",
                       help="identify services by their certificate (mutual TLS) instead of user/password")
    certs.add_argument("--rotate", action="store_true", help="new passwords and certificates (the CA is kept)")
    certs.add_argument("--peer-router", default="tls/zenoh:7447", metavar="ENDPOINT",
                       help="the robot's router as the operator's router connects to it (default compose's "
                            "tls/zenoh:7447; docs/sites.md)")
    args = parser.parse_args(argv)
    if args.command == "up":
        return _up(args)
    if args.command == "certs":
        return _certs(args)
    if args.command == "robots":
        return _robots()
    from teleassist_services.demo.run import run_demo
    from teleassist_services.launcher import interrupt_on_sigterm

    try:
        robot, urdf = _robot(args)
    except ValueError as exc:
        logger.error("%s", exc)
        return 2
    interrupt_on_sigterm()  # a stopped demo stops its services too
    name = args.scenario if robot is None else f"{args.scenario}-{robot}"
    out = Path(args.out) if args.out else user_data_dir() / "reports" / name
    if args.link_latency is not None:
        from teleassist_services.demo.link_run import run_link_demo

        if robot is not None:
            logger.error("--link-latency runs a scenario on its own robot; --robot is not taken with it")
            return 2
        return run_link_demo(args.scenario, out, args.link_latency, jitter_s=args.link_jitter,
                             rate_hz=args.link_rate, n_demos=args.n_demos, seed=args.seed)
    return run_demo(args.scenario, out, n_demos=args.n_demos, seed=args.seed, robot=robot, urdf=urdf)


if __name__ == "__main__":
    sys.exit(main())
