"""``python -m services.operator_console``: play a scripted operator (optionally recording and uploading it), or
serve the operator's web page with ``--web``.

Examples::

    python -m services.operator_console --script expert --record demo-1 --upload-url http://127.0.0.1:8000
    python -m services.operator_console --web --web-port 8080 --api-url http://127.0.0.1:8000
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys

from services.operator_console.service import Config, main
from teleassist.keys import DEFAULT_NAMESPACE
from teleassist.operator_scripts import SCRIPTS
from teleassist.transport import add_zenoh_arguments, zenoh_options_from_args

ROBOTS = ("auto", "planar", "baxter")  # as services.operator_console.scene.ROBOTS (not imported: viser is heavy)


def parse(argv: list[str] | None = None) -> Config:
    env = os.environ
    parser = argparse.ArgumentParser(prog="teleassist serve operator-console", description=__doc__)
    parser.add_argument("--namespace", default=env.get("TELEASSIST_NAMESPACE", DEFAULT_NAMESPACE))
    parser.add_argument("--script", choices=[*SCRIPTS, "file"], default=None,
                        help="scripted operator (default paper; not with --web)")
    parser.add_argument("--trajectory", help='JSON file {"t": [...], "commands": [[...], ...]} (script "file")')
    parser.add_argument("--frame", default="surface", help="task frame the scripts are relative to")
    parser.add_argument("--rate-hz", type=float, default=100.0)
    parser.add_argument("--position-variance", type=float, default=1e-2, help="m^2 (the operator's weight)")
    parser.add_argument("--orientation-variance", type=float, default=1e-2, help="rad^2")
    parser.add_argument("--script-duration-s", type=float, default=8.0)
    parser.add_argument("--transition-s", type=float, default=1.5)
    parser.add_argument("--settle-s", type=float, default=0.5)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--record", metavar="NAME", help="record the session as a demonstration named NAME")
    parser.add_argument("--record-rate-hz", type=float, default=100.0)
    parser.add_argument("--upload-url", "--api-url", dest="upload_url", default=env.get("TELEASSIST_API_URL"),
                        help="model-training base URL, e.g. http://127.0.0.1:8000 (env TELEASSIST_API_URL); the API "
                             "token comes from TELEASSIST_API_TOKEN")
    parser.add_argument("--output", help="also write the recorded demonstration to this JSON file")
    parser.add_argument("--wait-s", type=float, default=10.0)
    parser.add_argument("--repeat", action="store_true", help="play the script again and again")
    parser.add_argument("--duration-s", type=float, default=_env_float(env, "TELEASSIST_DURATION_S"),
                        help="run this long, then exit 0 (env TELEASSIST_DURATION_S)")
    web = parser.add_argument_group("web mode")
    web.add_argument("--web", action="store_true", default=env.get("TELEASSIST_WEB", "") in ("1", "true", "yes"),
                     help="serve the operator's page (3D view, jogging, assistance, models, recording) instead of "
                          "playing a script (env TELEASSIST_WEB=1)")
    web.add_argument("--web-host", default=env.get("TELEASSIST_WEB_HOST", "127.0.0.1"),
                     help="address the page is served on (env TELEASSIST_WEB_HOST; %(default)s)")
    web.add_argument("--web-port", type=int, default=int(env.get("TELEASSIST_WEB_PORT", "8080")),
                     help="port of the page (env TELEASSIST_WEB_PORT; %(default)s)")
    web.add_argument("--robot", choices=ROBOTS, default=env.get("TELEASSIST_ROBOT", "auto"),
                     help="3D view: auto picks it from the arm's state (env TELEASSIST_ROBOT; %(default)s)")
    web.add_argument("--linear-speed", type=float, default=0.1, help="jog speed at full deflection, m/s")
    web.add_argument("--angular-speed", type=float, default=0.5, help="jog speed at full deflection, rad/s")
    web.add_argument("--max-lead", type=float, default=0.25,
                     help="largest distance of the command's position from the arm's, m (0: no leash)")
    web.add_argument("--state-timeout-s", type=float, default=0.5,
                     help="an older arm state is stale: the dead-man is ignored")
    web.add_argument("--input-timeout-s", type=float, default=0.5,
                     help="a page's input older than this counts as a released dead-man")
    parser.add_argument("--log-level", default=env.get("TELEASSIST_LOG_LEVEL", "INFO"))
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    for name in ("rate_hz", "position_variance", "orientation_variance", "record_rate_hz", "state_timeout_s",
                 "input_timeout_s"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) > 0):
            parser.error(f"--{name.replace('_', '-')} must be positive")
    for name in ("linear_speed", "angular_speed", "max_lead"):
        if not (math.isfinite(getattr(args, name)) and getattr(args, name) >= 0):
            parser.error(f"--{name.replace('_', '-')} must be non-negative")
    if args.duration_s is not None and not (math.isfinite(args.duration_s) and args.duration_s >= 0):
        parser.error("--duration-s must be non-negative")
    if not 0 <= args.web_port <= 65535:
        parser.error(f"--web-port must be in 0..65535, got {args.web_port}")
    if args.web and args.script is not None:
        parser.error("--web and --script exclude each other: the page's operator is a person")
    if args.web and args.record:
        parser.error("--record is for scripted runs; on the page, record with its Record button")
    return Config(
        zenoh=zenoh_options_from_args(args), namespace=args.namespace, script=args.script or "paper",
        trajectory=args.trajectory, frame=args.frame, rate_hz=args.rate_hz,
        position_variance=args.position_variance, orientation_variance=args.orientation_variance,
        script_duration_s=args.script_duration_s, transition_s=args.transition_s, settle_s=args.settle_s,
        seed=args.seed, record=args.record, record_rate_hz=args.record_rate_hz, upload_url=args.upload_url,
        api_token=env.get("TELEASSIST_API_TOKEN"), output=args.output, wait_s=args.wait_s, repeat=args.repeat,
        duration_s=args.duration_s, web=args.web, web_host=args.web_host, web_port=args.web_port, robot=args.robot,
        linear_speed=args.linear_speed, angular_speed=args.angular_speed, max_lead=args.max_lead or None,
        state_timeout_s=args.state_timeout_s, input_timeout_s=args.input_timeout_s,
    )


def _env_float(env, name: str) -> float | None:
    value = env.get(name)
    return float(value) if value else None


def run(argv: list[str] | None = None) -> int:
    return main(parse(argv))


if __name__ == "__main__":
    sys.exit(run())
