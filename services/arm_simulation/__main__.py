"""``python -m services.arm_simulation``: simulate the arm at a fixed rate and publish its state and task frames.

Every option falls back to an environment variable ``TELEASSIST_<OPTION>`` (``TELEASSIST_RATE_HZ``,
``TELEASSIST_ROBOT``, ...) when not given; the Zenoh flags to those of :func:`teleassist.transport.add_zenoh_arguments`.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import sys
from collections.abc import Mapping

from services.arm_simulation.service import Config, main
from teleassist.keys import DEFAULT_NAMESPACE
from teleassist.messages import ARM_MODES
from teleassist.robots import ROBOT_NAMES
from teleassist.transport import add_zenoh_arguments, zenoh_options_from_args

__all__ = ["build_parser", "config_from_args", "parse_args", "run"]

LOG_LEVELS = ("DEBUG", "INFO", "WARNING", "ERROR", "CRITICAL")


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}") from None
    if not (math.isfinite(value) and value > 0):
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return value


def _non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}") from None
    if not (math.isfinite(value) and value >= 0):
        raise argparse.ArgumentTypeError(f"expected a non-negative number, got {text!r}")
    return value


def _surface(text: str) -> tuple[float, ...] | str:
    """``"random"``, or comma-separated numbers (their count is checked against the robot by :class:`Config`)."""
    text = text.strip()
    if text == "random":
        return text
    try:
        return tuple(float(part) for part in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 'random' or comma-separated numbers such as 0.3,0,1.57, got {text!r}"
        ) from None


def build_parser(environ: Mapping[str, str] | None = None) -> argparse.ArgumentParser:
    """The command line, with defaults from ``environ`` (default ``os.environ``)."""
    env = os.environ if environ is None else environ
    parser = argparse.ArgumentParser(
        prog="teleassist serve arm-simulation",
        description=__doc__.splitlines()[0].split(": ", 1)[1],
    )
    parser.add_argument(
        "--namespace",
        default=env.get("TELEASSIST_NAMESPACE", DEFAULT_NAMESPACE),
        help="robot namespace of every key (env TELEASSIST_NAMESPACE; %(default)s)",
    )
    parser.add_argument(
        "--robot",
        choices=ROBOT_NAMES,
        default=env.get("TELEASSIST_ROBOT", "planar"),
        help="simulated robot (env TELEASSIST_ROBOT; %(default)s)",
    )
    parser.add_argument(
        "--rate-hz",
        type=_positive_float,
        default=env.get("TELEASSIST_RATE_HZ", "1000"),
        help="simulation rate, one robot step per tick (env TELEASSIST_RATE_HZ; %(default)s)",
    )
    parser.add_argument(
        "--state-rate-hz",
        type=_positive_float,
        default=env.get("TELEASSIST_STATE_RATE_HZ"),
        help="ArmState rate, a whole number of ticks apart (env TELEASSIST_STATE_RATE_HZ; default: every tick)",
    )
    parser.add_argument(
        "--frames-rate-hz",
        type=_positive_float,
        default=env.get("TELEASSIST_FRAMES_RATE_HZ", "100"),
        help="TaskFrames rate (env TELEASSIST_FRAMES_RATE_HZ; %(default)s)",
    )
    parser.add_argument(
        "--reference-timeout-s",
        type=_positive_float,
        default=env.get("TELEASSIST_REFERENCE_TIMEOUT_S", "0.1"),
        help="a reference older than this is stale and the arm holds (env TELEASSIST_REFERENCE_TIMEOUT_S; %(default)s)",
    )
    parser.add_argument(
        "--surface",
        type=_surface,
        default=env.get("TELEASSIST_SURFACE"),
        metavar="POSE",
        help="initial surface frame: planar X,Y,ANGLE (m, m, rad; default 0,0,0), baxter X,Y,Z,QW,QX,QY,QZ "
        "(default: the left arm's home), or 'random' (seeded by --seed); write --surface=-0.1,0,0 for a "
        "leading minus (env TELEASSIST_SURFACE)",
    )
    parser.add_argument(
        "--seed",
        type=int,
        default=env.get("TELEASSIST_SEED", "0"),
        help="seed of --surface random (env TELEASSIST_SEED; %(default)s)",
    )
    parser.add_argument(
        "--initial-mode",
        choices=ARM_MODES,
        default=env.get("TELEASSIST_INITIAL_MODE", "track"),
        help="mode before the first ArmModeCommand (env TELEASSIST_INITIAL_MODE; %(default)s)",
    )
    parser.add_argument(
        "--halt-condition",
        type=_positive_float,
        default=env.get("TELEASSIST_HALT_CONDITION", "1000"),
        help="tool-Jacobian condition number reported as HALT_FOR_SINGULARITY (env TELEASSIST_HALT_CONDITION; "
        "%(default)s)",
    )
    for flag, default, text in (
        ("--max-linear-stiffness", "2e4", "largest translational stiffness of a reference accepted, in 1/s^2"),
        ("--max-angular-stiffness", "2e4", "largest rotational stiffness of a reference accepted, in 1/s^2"),
        ("--max-linear-damping", "500", "largest translational damping of a reference accepted, in 1/s"),
        ("--max-angular-damping", "500", "largest rotational damping of a reference accepted, in 1/s"),
        ("--max-target-distance-m", "0.5", "a reference further than this from the tool is refused, in m"),
        ("--resume-speed-m-s", "0.05", "speed of the approach to the reference after a hold, in m/s"),
        ("--resume-angular-speed-rad-s", "0.5", "angular speed of that approach, in rad/s"),
    ):
        env_name = "TELEASSIST_" + flag[2:].upper().replace("-", "_")
        parser.add_argument(
            flag,
            type=_positive_float,
            default=env.get(env_name, default),
            help=f"{text} (env {env_name}; %(default)s)",
        )
    parser.add_argument(
        "--duration-s",
        type=_non_negative_float,
        default=env.get("TELEASSIST_DURATION_S"),
        help="run this long, then exit 0 (env TELEASSIST_DURATION_S; default: until SIGINT/SIGTERM)",
    )
    parser.add_argument(
        "--log-level",
        type=str.upper,
        choices=LOG_LEVELS,
        default=env.get("TELEASSIST_LOG_LEVEL", "INFO"),
        help="(env TELEASSIST_LOG_LEVEL; %(default)s)",
    )
    add_zenoh_arguments(parser)
    return parser


def config_from_args(args: argparse.Namespace, environ: Mapping[str, str] | None = None) -> Config:
    """The :class:`Config` of parsed arguments.

    Raises
    ------
    ValueError
        If the values do not make a valid configuration (e.g. a surface pose of the wrong length).
    """
    surface = args.surface
    return Config(
        zenoh=zenoh_options_from_args(args, environ),
        namespace=args.namespace,
        robot=args.robot,
        rate_hz=args.rate_hz,
        state_rate_hz=args.state_rate_hz,
        frames_rate_hz=args.frames_rate_hz,
        reference_timeout_s=args.reference_timeout_s,
        surface=None if surface == "random" else surface,
        random_surface=surface == "random",
        seed=args.seed,
        initial_mode=args.initial_mode,
        halt_condition=args.halt_condition,
        max_linear_stiffness=args.max_linear_stiffness,
        max_angular_stiffness=args.max_angular_stiffness,
        max_linear_damping=args.max_linear_damping,
        max_angular_damping=args.max_angular_damping,
        max_target_distance_m=args.max_target_distance_m,
        resume_speed_m_s=args.resume_speed_m_s,
        resume_angular_speed_rad_s=args.resume_angular_speed_rad_s,
        duration_s=args.duration_s,
    )


def parse_args(argv: list[str] | None = None, environ: Mapping[str, str] | None = None) -> tuple[Config, str]:
    """Parse the command line into a :class:`Config` and a log level; exit 2 with a usage message on errors."""
    parser = build_parser(environ)
    args = parser.parse_args(argv)
    try:
        config = config_from_args(args, environ)
    except ValueError as exc:
        parser.error(str(exc))
    return config, args.log_level


def run(argv: list[str] | None = None) -> int:
    """Parse ``argv`` (default ``sys.argv[1:]``), configure logging and run :func:`main`."""
    config, log_level = parse_args(argv)
    logging.basicConfig(level=log_level, format="%(asctime)s %(name)s %(levelname)s %(message)s")
    return main(config)


if __name__ == "__main__":
    sys.exit(run())
