"""``python -m services.operator_console``: play a scripted operator, optionally record and upload it."""

from __future__ import annotations

import argparse
import logging
import os
import sys

from services.operator_console.service import Config, main
from teleassist.keys import DEFAULT_NAMESPACE
from teleassist.operator_scripts import SCRIPTS
from teleassist.transport import add_zenoh_arguments, zenoh_options_from_args


def parse(argv: list[str] | None = None) -> Config:
    env = os.environ
    parser = argparse.ArgumentParser(prog="teleassist serve operator-console", description=__doc__)
    parser.add_argument("--namespace", default=env.get("TELEASSIST_NAMESPACE", DEFAULT_NAMESPACE))
    parser.add_argument("--script", choices=[*SCRIPTS, "file"], default="paper")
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
    parser.add_argument("--upload-url", default=env.get("TELEASSIST_API_URL"),
                        help="model-training base URL (env TELEASSIST_API_URL)")
    parser.add_argument("--output", help="also write the recorded demonstration to this JSON file")
    parser.add_argument("--wait-s", type=float, default=10.0)
    parser.add_argument("--repeat", action="store_true", help="play the script again and again")
    parser.add_argument("--log-level", default=env.get("TELEASSIST_LOG_LEVEL", "INFO"))
    add_zenoh_arguments(parser)
    args = parser.parse_args(argv)
    logging.basicConfig(level=args.log_level.upper(), format="%(asctime)s %(name)s %(levelname)s %(message)s")
    for name in ("rate_hz", "position_variance", "orientation_variance", "record_rate_hz"):
        if not getattr(args, name) > 0:
            parser.error(f"--{name.replace('_', '-')} must be positive")
    return Config(
        zenoh=zenoh_options_from_args(args), namespace=args.namespace, script=args.script,
        trajectory=args.trajectory, frame=args.frame, rate_hz=args.rate_hz,
        position_variance=args.position_variance, orientation_variance=args.orientation_variance,
        script_duration_s=args.script_duration_s, transition_s=args.transition_s, settle_s=args.settle_s,
        seed=args.seed, record=args.record, record_rate_hz=args.record_rate_hz, upload_url=args.upload_url,
        api_token=env.get("TELEASSIST_API_TOKEN"), output=args.output, wait_s=args.wait_s, repeat=args.repeat,
    )


def run(argv: list[str] | None = None) -> int:
    return main(parse(argv))


if __name__ == "__main__":
    sys.exit(run())
